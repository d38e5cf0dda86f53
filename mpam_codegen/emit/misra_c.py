"""MISRA C:2012 rewrites of CasADi's generated C (issue 15; docs/misra.md).

CasADi's CodeGenerator writes compact C (``if (res[0]!=0) res[0][0]=a2;``). :func:`casadi_misra`
rewrites it, without changing what it computes, so that cppcheck's MISRA addon finds no mandatory
or required rule broken in it:

* every body of ``if``, ``else``, ``for``, ``while`` and ``do`` a compound statement (rule 15.6);
* pointers compared with and assigned ``NULL``, not ``0`` (rule 11.9), and tested explicitly
  (``if (res[0])`` -> ``if (res[0] != NULL)``, ``arg[0] ? ... : 0`` -> ``(arg[0] != NULL) ? ... : 0.0``:
  rule 14.4 and the real-typed zero of rule 10.3);
* a status returned by a call tested against 0 (rule 14.4);
* a comparison stored in a real variable written as the real it is (``a=(b<=c);`` ->
  ``a=((b<=c) ? 1.0 : 0.0);``, exactly the value C converts it to: rule 10.3), and CasADi's logic
  on reals likewise (``a=(b?c:0);``, ``a=(!b);``, ``a=(b&&c);``: each real tested against zero
  by ``>=``/``<=``, so that a NaN stays true as in C; :func:`real_logic`);
* CasADi's runtime helpers that the generic tier's rootfinder needs, written out again in the
  same operations (:data:`RUNTIME`), when CasADi's own text is the text they replace, and its
  element copies without dead pointer steps (:func:`copies`).

The float rewrite of :mod:`mpam_codegen.emit.casadi_c` runs afterwards (``0.0`` -> ``0.0f``).
"""
from __future__ import annotations

import re

# --------------------------------------------------------------------------- compound statements
_KEYWORDS = ("if", "for", "while", "do", "else")


def _skip_ws(s: str, i: int) -> int:
    n = len(s)
    while i < n:
        if s[i].isspace():
            i += 1
        elif s.startswith("/*", i):
            j = s.find("*/", i + 2)
            i = n if j < 0 else j + 2
        elif s.startswith("//", i):
            j = s.find("\n", i)
            i = n if j < 0 else j + 1
        elif s[i] == "#" and (i == 0 or s.rfind("\n", 0, i) == -1 or s[s.rfind("\n", 0, i) + 1:i].strip() == ""):
            j = s.find("\n", i)
            while j > 0 and s[j - 1] == "\\":
                j = s.find("\n", j + 1)
            i = n if j < 0 else j + 1
        else:
            break
    return i


def _match(s: str, i: int) -> int:
    """Index after the bracket group that opens at s[i]."""
    pairs = {"(": ")", "[": "]", "{": "}"}
    stack = [pairs[s[i]]]
    i += 1
    while stack:
        c = s[i]
        if c in "\"'":
            q = c
            i += 1
            while s[i] != q:
                i += 2 if s[i] == "\\" else 1
        elif s.startswith("/*", i):
            i = s.find("*/", i + 2) + 1
        elif c in pairs:
            stack.append(pairs[c])
        elif c == stack[-1]:
            stack.pop()
        i += 1
    return i


def _word_at(s: str, i: int) -> str:
    m = re.match(r"[A-Za-z_]\w*", s[i:])
    return m.group(0) if m else ""


def _statement(s: str, i: int, out: list[str]) -> int:
    """Copy one statement starting at s[i] (after whitespace) into out, bracing control bodies."""
    w = _word_at(s, i)
    if s[i] == "{":
        j = _match(s, i)
        out.append("{")
        _block(s, i + 1, j - 1, out)
        out.append("}")
        return j
    if w in ("if", "for", "while"):
        k = _skip_ws(s, i + len(w))
        j = _match(s, k)
        out.append(s[i:j])
        i = _body(s, j, out)
        if w == "if":
            k = _skip_ws(s, i)
            if _word_at(s, k) == "else":
                out.append(s[i:k] + "else")
                i = k + 4
                k2 = _skip_ws(s, i)
                if _word_at(s, k2) == "if":
                    out.append(s[i:k2])
                    return _statement(s, k2, out)
                i = _body(s, i, out)
        return i
    if w == "do":
        out.append("do")
        i = _body(s, i + 2, out)
        k = _skip_ws(s, i)
        j = s.index(";", _match(s, _skip_ws(s, k + 5))) + 1
        out.append(s[i:j])
        return j
    # a simple statement: to its ';' outside brackets
    j = i
    while s[j] != ";":
        j = _match(s, j) if s[j] in "([{" else j + 1
    out.append(s[i:j + 1])
    return j + 1


def _body(s: str, i: int, out: list[str]) -> int:
    """The body after a control head ending at s[i]: braced if it is not a compound statement."""
    k = _skip_ws(s, i)
    if s[k] == "{":
        out.append(s[i:k])
        return _statement(s, k, out)
    out.append(" {" + (s[i:k] if "\n" in s[i:k] else " "))
    j = _statement(s, k, out)
    out.append(" }")
    return j


def _block(s: str, i: int, end: int, out: list[str]) -> None:
    """Copy s[i:end] (statements and declarations of a block) into out."""
    while True:
        k = _skip_ws(s, i)
        if k >= end:
            out.append(s[i:end])
            return
        out.append(s[i:k])
        i = _statement(s, k, out)


def braced(code: str) -> str:
    """``code`` with every body of if/else/for/while/do inside each function a compound statement."""
    out: list[str] = []
    i = 0
    # functions: a top-level "{" after ")" opens a body; struct/array initialisers are copied as is
    depth_start = 0
    n = len(code)
    while i < n:
        j = code.find("{", i)
        if j < 0:
            out.append(code[i:])
            break
        head = code[depth_start:j].rstrip()
        end = _match(code, j)
        if head.endswith(")"):
            out.append(code[i:j + 1])
            _block(code, j + 1, end - 1, out)
            out.append("}")
        else:
            out.append(code[i:end])
        i = depth_start = end
    return "".join(out)


# --------------------------------------------------------------------------- pointers, booleans
_PTR = r"(?:res|arg|res1|arg1|res2|arg2)\[\d+\]"


def null_pointers(code: str) -> str:
    code = re.sub(rf"\b({_PTR})\s*!=\s*0\b", r"\1!=NULL", code)
    code = re.sub(rf"\b({_PTR})\s*==\s*0\b", r"\1==NULL", code)
    code = re.sub(rf"\b({_PTR})\s*=\s*0\s*;", r"\1=NULL;", code)
    code = re.sub(rf"\bif \(({_PTR})\)", r"if (\1!=NULL)", code)
    code = re.sub(rf"=\s*({_PTR})\s*\?\s*({_PTR}\[\d+\])\s*:\s*0\s*;", r"=(\1!=NULL) ? \2 : 0.0;", code)
    return code


def tested_calls(code: str) -> str:
    """``if (f(...))`` -> ``if (f(...) != 0)`` for CasADi's int-returning calls."""
    return re.sub(r"\bif \((casadi_\w+\((?:[^()]|\([^()]*\))*\))\)", r"if (\1 != 0)", code)


_REALVAR = r"[aw]\d+"


def real_comparisons(code: str) -> str:
    return re.sub(rf"^(\s*)({_REALVAR})(\s*)=\s*\(({_REALVAR})\s*(<=|<|>=|>|==|!=)\s*({_REALVAR})\);",
                  r"\1\2\3=((\4\5\6) ? 1.0 : 0.0);", code, flags=re.M)


def _zero(v: str) -> str:
    """``v`` is zero, as an essentially Boolean test without == on reals (clang's -Wfloat-equal): true
    for +-0 only, false for NaN (C's truth of a NaN is true)."""
    return f"(({v}>=0.0) && ({v}<=0.0))"


def real_logic(code: str) -> str:
    """CasADi's logic on reals (``a=(b?c:0);``, ``a=(!b);``, ``a=(b&&c);``, ``a=(b||c);``) with each real
    tested explicitly and the result the real C converts it to (rules 10.3 and 14.4):
    ``b ? c : 0`` is ``b == 0 ? 0.0 : c``, ``!b`` is ``b == 0 ? 1.0 : 0.0``, and so on."""
    v = _REALVAR
    code = re.sub(rf"^(\s*)({v})(\s*)=\s*\(({v})\s*\?\s*({v})\s*:\s*0\s*\);",
                  lambda m: f"{m[1]}{m[2]}{m[3]}=({_zero(m[4])} ? 0.0 : {m[5]});", code, flags=re.M)
    code = re.sub(rf"^(\s*)({v})(\s*)=\s*\(\s*!\s*({v})\s*\);",
                  lambda m: f"{m[1]}{m[2]}{m[3]}=({_zero(m[4])} ? 1.0 : 0.0);", code, flags=re.M)
    code = re.sub(rf"^(\s*)({v})(\s*)=\s*\(({v})\s*&&\s*({v})\s*\);",
                  lambda m: f"{m[1]}{m[2]}{m[3]}=(({_zero(m[4])} || {_zero(m[5])}) ? 0.0 : 1.0);", code, flags=re.M)
    code = re.sub(rf"^(\s*)({v})(\s*)=\s*\(({v})\s*\|\|\s*({v})\s*\);",
                  lambda m: f"{m[1]}{m[2]}{m[3]}=(({_zero(m[4])} && {_zero(m[5])}) ? 0.0 : 1.0);", code, flags=re.M)
    return code


# --------------------------------------------------------------------------- CasADi's runtime helpers
#: helper -> (CasADi's text, the same operations written for MISRA C:2012): pointers tested against
#: NULL and ints against 0 (14.4), real zeros and constants as reals (10.3, 10.4: the value C converts
#: the int to), a real tested against 0 by >=/<= (a NaN stays "nonzero", as in C; clang's
#: -Wfloat-equal), a pointer stepped by indexing (10.3), the const struct's pointers read by a
#: non-const parameter (11.8: the pointed-to arrays were never const), a local declared in the
#: smallest block that uses it (cppcheck's variableScope).  Each pair applies only where
#: CasADi's text is exactly the text it replaces (another CasADi version: left as it is).
RUNTIME: dict[str, list[tuple[str, str]]] = {
    "copy": [("  if (y) {\n    if (x) {", "  if (y != NULL) {\n    if (x != NULL) {"),
             ("  casadi_int i;\n  if (y != NULL) {\n", "  if (y != NULL) {\n    casadi_int i;\n")],
    "clear": [("  if (x) {\n    for (i=0; i<n; ++i) *x++ = 0;", "  if (x != NULL) {\n    for (i=0; i<n; ++i) *x++ = 0.0;"),
              ("  casadi_int i;\n  if (x != NULL) {\n", "  if (x != NULL) {\n    casadi_int i;\n")],
    "norm_inf": [("  casadi_real ret = 0;", "  casadi_real ret = 0.0;")],
    "if_else": [("{ return c!=0 ? x : y;}", "{ return ((c>=0.0) && (c<=0.0)) ? y : x;}")],
    "house": [("  sigma=0;", "  sigma=0.0;"),
              ("  sigma_is_zero = sigma==0;", "  sigma_is_zero = ((sigma>=0.0) && (sigma<=0.0)) ? 1.0 : 0.0;"),
              ("  v0_nonpos = v0<=0;", "  v0_nonpos = (v0<=0.0) ? 1.0 : 0.0;"),
              ("casadi_if_else(sigma_is_zero, 1,", "casadi_if_else(sigma_is_zero, 1.0,"),
              ("casadi_if_else(sigma_is_zero, 2*v0_nonpos, -1/(s*v[0]));",
               "casadi_if_else(sigma_is_zero, 2.0*v0_nonpos, -1.0/(s*v[0]));")],
    "qr": [("   for (r=0; r<nrow; ++r) x[r] = 0;", "   for (r=0; r<nrow; ++r) x[r] = 0.0;"),
           ("       alpha = 0;", "       alpha = 0.0;"),
           ("       x[r] = 0;", "       x[r] = 0.0;"),
           ("       x[v_row[k]] = 0;", "       x[v_row[k]] = 0.0;")],
    "qr_mv": [("    c = tr ? c1 : ncol-1-c1;", "    c = (tr != 0) ? c1 : ncol-1-c1;"),
              ("    alpha=0;", "    alpha=0.0;"),
              ("  casadi_int ncol, c, c1, k;\n  casadi_real alpha;\n", "  casadi_int ncol, c1, k;\n"),
              ("    c = (tr != 0) ? c1 : ncol-1-c1;\n    alpha=0.0;",
               "    casadi_int c = (tr != 0) ? c1 : ncol-1-c1;\n    casadi_real alpha = 0.0;")],
    "qr_trs": [("  if (tr) {", "  if (tr != 0) {")],
    "qr_solve": [("    if (tr) {", "    if (tr != 0) {"),
                 ("      for (c=0; c<nrow_ext; ++c) w[c] = 0;", "      for (c=0; c<nrow_ext; ++c) w[c] = 0.0;"),
                 ("    x += ncol;", "    x = &x[ncol];")],
    "newton": [("static int casadi_newton(const struct casadi_newton_mem* m) {",
                "static int casadi_newton(struct casadi_newton_mem* m) {"),
               ("    if (m->abstol>0 && ", "    if (m->abstol>0.0 && "),
               ("    if (m->abstol_step>0 && ", "    if (m->abstol_step>0.0 && ")],
    "densify": [("  if (!y) return;", "  if (y == NULL) return;"),
                ("  if (!x) return;", "  if (x == NULL) return;"),
                ("  if (tr) {", "  if (tr != 0) {"),
                ("CASADI_CAST(casadi_real, *x++)", "*x++"),
                ("CASADI_CAST(casadi_real, *x++)", "*x++"),
                ("      y += nrow_x;", "      y = &y[nrow_x];")],
    "axpy": [("  if (!x || !y) return;", "  if ((x == NULL) || (y == NULL)) return;")],
}


def _function_span(code: str, name: str) -> tuple[int, int] | None:
    m = re.search(rf"^static [^;{{]*?\bcasadi_{name}\(", code, re.M)
    if not m:
        return None
    j = code.index("{", m.end())
    return m.start(), _match(code, j)


def runtime(code: str) -> str:
    """CasADi's runtime helpers rewritten by :data:`RUNTIME`; CASADI_CAST dropped when nothing uses it."""
    for name, pairs in RUNTIME.items():
        span = _function_span(code, name)
        if span is None:
            continue
        a, b = span
        body = code[a:b]
        for old, new in pairs:
            if old in body:
                body = body.replace(old, new, 1)
        code = code[:a] + body + code[b:]
    if "CASADI_CAST(" not in code.replace("#define CASADI_CAST(x,y)", ""):
        code = code.replace("#define CASADI_CAST(x,y) ((x) y)\n", "")
    return code


_ONE = re.compile(r"for \(rr=\(&(w\d+)\), cs=(w\d+)\+(\d+); cs!=\2\+(\d+); cs\+=1\) \*rr\+\+ = \*cs;")
_MANY = re.compile(r"for \(rr=(w\d+)\+(\d+), cs=(w\d+); rr!=\1\+(\d+); rr\+=1\) \*rr = \*cs\+\+;")


def _reset_next(code: str, i: int, var: str) -> bool:
    """The next use of ``var`` after code[i] assigns it (its value after a copy loop is dead)."""
    m = re.compile(rf"\b{var}\b\s*(=?)(=?)").search(code, i)
    return m is None or (m.group(1) == "=" and m.group(2) == "")


def copies(code: str) -> str:
    """CasADi's element copies whose pointer steps are dead afterwards (rule 2.2): one element
    ``for (rr=(&wA), cs=wB+k; cs!=wB+k+1; cs+=1) *rr++ = *cs;`` as ``wA = wB[k];``, several
    ``for (rr=wA+j, cs=wB; rr!=wA+n; rr+=1) *rr = *cs++;`` (n <= 8) element by element."""
    out, i = [], 0
    for m in _ONE.finditer(code):
        if int(m[4]) != int(m[3]) + 1 or not (_reset_next(code, m.end(), "rr") and _reset_next(code, m.end(), "cs")):
            continue
        out += [code[i:m.start()], f"{m[1]} = {m[2]}[{m[3]}];"]
        i = m.end()
    code = "".join(out) + code[i:]
    out, i = [], 0
    for m in _MANY.finditer(code):
        j0, n = int(m[2]), int(m[4]) - int(m[2])
        if not 0 < n <= 8 or not (_reset_next(code, m.end(), "rr") and _reset_next(code, m.end(), "cs")):
            continue
        out += [code[i:m.start()], " ".join(f"{m[1]}[{j0 + t}] = {m[3]}[{t}];" for t in range(n))]
        i = m.end()
    return _unused_pointers_dropped("".join(out) + code[i:])


def _unused_pointers_dropped(code: str) -> str:
    """CasADi's copy pointers rr and cs no longer declared in a function that does not use them."""
    out, i = [], 0
    for m in re.finditer(r"^static int casadi_f\d+\([^)]*\)\s*\{", code, re.M):
        if m.start() < i:
            continue
        end = _match(code, m.end() - 1)
        body = code[m.start():end]
        for var in ("rr", "cs"):
            if len(re.findall(rf"\b{var}\b", body)) == 1:
                body = re.sub(rf", \*{var}\b(?=[,;])", "", body, count=1)
                body = re.sub(rf"(?<=[\s,])\*{var}, ", "", body, count=1)
        out += [code[i:m.start()], body]
        i = end
    return "".join(out) + code[i:]


def casadi_misra(code: str) -> str:
    """All rewrites of the module docstring, in order."""
    code = runtime(code)
    code = copies(code)
    code = null_pointers(code)
    code = tested_calls(code)
    code = real_comparisons(code)
    code = real_logic(code)
    return braced(code)
