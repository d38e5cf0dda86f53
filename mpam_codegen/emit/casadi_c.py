"""CasADi's CodeGenerator output, cleaned, and exact C literals.

The templates (``templates/*.j2``, rendered by :mod:`mpam_codegen.emit.render`)
write every line of C the generator owns; CasADi's generated internals are the
one block of C they insert as text, cleaned here.

What the cleanup does to CasADi's output, and why:

* drops CasADi's public API around each function (``_work``, ``_n_in``,
  ``_sparsity_in``, ``_checkout``, ...): the wrapper knows the sizes at
  generation time, and unused code costs AVR flash;
* makes every remaining symbol ``static``: the only external symbols of a
  scene are ``<name>_forward`` and ``<name>_inverse``, so several scenes link
  into one firmware;
* drops static definitions nothing references (CasADi's sparsity patterns of
  the dropped API), so the code is warning-free under -Wall -Wextra;
* in float scenes, rewrites math calls to their float versions with a cast
  (``sqrt(x)`` -> ``(float)sqrtf(x)``: avr-libc's ``sqrtf`` is a macro for the
  double function) and double literals to float literals (``2.5e+00`` ->
  ``2.5e+00f``), so -Wdouble-promotion holds and no double arithmetic is left.

CasADi's "How to prefix internal symbols" block is kept: its internals
(``casadi_f0``, ``casadi_sq``, ...) are macros for ``CASADI_PREFIX(f0)``, ...,
so a file that holds several blocks (the end-effector's) names each block's
internals by defining ``CASADI_CODEGEN_PREFIX`` and ``CODEGEN_PREFIX`` before it
(:func:`casadi_aliases` lists the macros to undefine after it).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .misra_c import casadi_misra

MATH_FUNCS = ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "sqrt", "exp",
              "log", "log10", "pow", "fabs", "floor", "ceil", "fmin", "fmax", "fmod", "copysign", "erf",
              "round", "trunc", "hypot", "cbrt", "log1p", "expm1", "asinh", "acosh", "atanh")

_API_SUFFIXES = ("checkout", "release", "incref", "decref", "n_in", "n_out", "default_in", "name_in",
                 "name_out", "sparsity_in", "sparsity_out", "work", "work_bytes", "alloc_mem", "init_mem",
                 "free_mem")


@dataclass
class Item:
    """One top-level piece of C text: a preprocessor line, a definition, a comment."""

    text: str
    name: str | None = None  # symbol it defines, if any
    is_function: bool = False


_DEF_RE = re.compile(
    r"^(?:static\s+)?(?:const\s+)?(?:struct\s+\w+\s*\*?\s*|[A-Za-z_][\w\s\*]*?[\s\*])"
    r"(?P<name>[A-Za-z_]\w*)\s*(?P<kind>\(|\[|=|;)", re.S)


def split_items(code: str) -> list[Item]:
    """Split C text into top-level items by tracking braces (CasADi's output is regular)."""
    items: list[Item] = []
    buf: list[str] = []
    depth = 0
    for line in code.splitlines(keepends=True):
        stripped = line.strip()
        if depth == 0 and not buf:
            if not stripped:
                items.append(Item(line))
                continue
            if stripped.startswith("#") or (stripped.startswith("/*") and stripped.endswith("*/")):
                items.append(Item(line))
                continue
        buf.append(line)
        depth += line.count("{") - line.count("}")
        if depth == 0 and (stripped.endswith("}") or stripped.endswith(";") or stripped.endswith("};")):
            text = "".join(buf)
            buf = []
            m = _DEF_RE.match(text.lstrip())
            name = m.group("name") if m else None
            is_fn = bool(m and m.group("kind") == "(" and "{" in text)
            if text.lstrip().startswith("struct ") and "{" in text.split("\n")[0]:
                sm = re.match(r"\s*struct\s+(\w+)", text)
                name, is_fn = (sm.group(1) if sm else None), False
            items.append(Item(text, name, is_fn))
    if buf:
        items.append(Item("".join(buf)))
    return items


def clean_casadi(code: str, prefix: str, keep: set[str], external_refs: str, real: str) -> str:
    """Post-process CodeGenerator output as the module docstring says."""
    items = split_items(code)
    api = re.compile(rf"^(?:{re.escape(prefix)}_casadi_(?:version|int_size|real_size)|\w+_(?:{'|'.join(_API_SUFFIXES)}))$")
    kept: list[Item] = []
    for it in items:
        if it.name and it.is_function and api.match(it.name) and it.name not in keep:
            continue
        kept.append(it)
    # drop static definitions nothing references, until nothing changes
    changed = True
    while changed:
        changed = False
        text_all = "".join(i.text for i in kept) + external_refs
        for it in list(kept):
            if it.name and (it.is_function or "=" in it.text or "[" in it.text.split("\n")[0]):
                if it.name in keep:
                    continue
                uses = len(re.findall(rf"\b{re.escape(it.name)}\b", text_all))
                own = len(re.findall(rf"\b{re.escape(it.name)}\b", it.text))
                # a #define CASADI_PREFIX alias counts as one use
                alias = len(re.findall(rf"#define\s+{re.escape(it.name)}\b", text_all))
                if uses - own - alias <= 0:
                    kept.remove(it)
                    changed = True
    out = []
    for it in kept:
        t = it.text
        if it.name and (it.is_function or re.match(r"\s*(const\s+)?casadi_\w+\s+\w+\[", t)):
            if not t.lstrip().startswith("static"):
                t = "static " + t.lstrip()
            if it.is_function:
                t = _void_unused_params(t)
        out.append(t)
    code = "".join(out)
    # drop the aliases of symbols that are gone
    lines = []
    for line in code.splitlines(keepends=True):
        m = re.match(r"#define\s+(casadi_\w+)\s+CASADI_PREFIX\(\w+\)", line)
        if m:
            body = code.replace(line, "")
            if not re.search(rf"\b{m.group(1)}\b", body):
                continue
        lines.append(line)
    code = "".join(lines)
    code = re.sub(r"\n{3,}", "\n\n", code)
    code = casadi_misra(code)
    if real == "float":
        code = to_float(code)
    return code


_PARAM_RE = re.compile(r"\(([^()]*)\)\s*\{", re.S)


def _void_unused_params(fn: str) -> str:
    """Insert ``(void)x;`` for parameters the body never uses (-Wunused-parameter)."""
    m = _PARAM_RE.search(fn)
    if not m:
        return fn
    params = [p.strip() for p in m.group(1).split(",") if p.strip() and p.strip() != "void"]
    names = []
    for p in params:
        nm = re.search(r"(\w+)\s*(\[\s*\])?$", p)
        if nm:
            names.append(nm.group(1))
    body = fn[m.end():]
    unused = [n for n in names if not re.search(rf"\b{n}\b", body)]
    if not unused:
        return fn
    ins = "\n  " + " ".join(f"(void){n};" for n in unused)
    return fn[: m.end()] + ins + fn[m.end():]


_FLOAT_LIT = re.compile(r"(?<![\w.])((?:\d+\.\d*|\.\d+)(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")
_MATH_CALL = re.compile(rf"(?<![\w.])({'|'.join(MATH_FUNCS)})\s*\(")


def to_float(code: str) -> str:
    """Float functions with a cast, float literals (see the module docstring)."""
    out = []
    for line in code.splitlines(keepends=True):
        if line.lstrip().startswith("#include"):
            out.append(line)
            continue
        # leave comments alone
        parts = re.split(r"(/\*.*?\*/)", line)
        for i, part in enumerate(parts):
            if part.startswith("/*"):
                continue
            part = _MATH_CALL.sub(lambda m: f"(float){m.group(1)}f(", part)
            part = _FLOAT_LIT.sub(lambda m: m.group(1) + "f", part)
            parts[i] = part
        out.append("".join(parts))
    return "".join(out)


def casadi_code(functions: list[ca.Function], prefix: str, real: str, wrapper_refs: str) -> str:
    """Generate and clean the internals for ``functions`` (their names are kept, made static)."""
    cg = ca.CodeGenerator(f"{prefix}_internal", {
        "with_header": False, "casadi_real": "float" if real == "float" else "double", "casadi_int": "int",
        "verbose": False, "with_export": False, "main": False, "mex": False, "with_mem": False,
        "cpp": False, "prefix": "",
    })
    for f in functions:
        cg.add(f)
    raw = cg.dump()
    # the wrapper defines casadi_real / casadi_int and includes math.h itself
    raw = re.sub(r"#ifndef casadi_real\n#define casadi_real \w+\n#endif\n", "", raw)
    raw = re.sub(r"#ifndef casadi_int\n#define casadi_int \w+\n#endif\n", "", raw)
    raw = raw.replace("#include <math.h>\n", "")
    # no file-scope identifier that begins with "_" (C99 7.1.3; clang -Wreserved-identifier)
    raw = raw.replace("_CASADI_NAMESPACE_CONCAT", "CASADI_NAMESPACE_CONCAT2")
    raw = raw.replace("#define CASADI_PREFIX(ID) _ ## ID", f"#define CASADI_PREFIX(ID) {prefix}_cs_ ## ID")
    keep = {f.name() for f in functions}
    return clean_casadi(raw, f"{prefix}_internal", keep, wrapper_refs, real)


def c_literal(x: float, real: str) -> str:
    """An exact C literal of the real type."""

    if real == "float":
        v = float(np.float32(x))
        if np.isinf(np.float32(x)):
            raise ValueError(f"{x} does not fit a float")
        s = repr(v)
        if "e" not in s and "." not in s:
            s += ".0"
        return s + "f"
    s = repr(float(x))
    if "e" not in s and "." not in s:
        s += ".0"
    return s


_ALIAS = re.compile(r"^#define\s+(casadi_\w+)\s+CASADI_PREFIX\(\w+\)\s*$", re.M)


def casadi_aliases(code: str) -> tuple[str, ...]:
    """The ``casadi_*`` macros cleaned CasADi code defines through ``CASADI_PREFIX`` (in order)."""
    return tuple(_ALIAS.findall(code))
