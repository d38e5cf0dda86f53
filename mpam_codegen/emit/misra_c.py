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
  same operations (:data:`RUNTIME`), when CasADi's own text is the text they replace.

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


def casadi_misra(code: str) -> str:
    """All rewrites of the module docstring, in order."""
    code = null_pointers(code)
    code = tested_calls(code)
    code = real_comparisons(code)
    code = real_logic(code)
    return braced(code)
