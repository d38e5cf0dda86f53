"""C statements of a fixed-point program (:mod:`mpam_codegen.tiers.fixpoint`).

:func:`statements` turns a :class:`~mpam_codegen.tiers.fixpoint.Program` into the body of a C
function: one ``int32_t`` per value, the helpers of ``templates/fixpoint.c.j2`` (prefix ``P``)
for products and conversions, the inputs read from the C expressions given, the outputs
written to the lvalues given.  The Python evaluation of the same program
(:meth:`Program.evaluate`) is bit-exact with it.
"""
from __future__ import annotations

from typing import Mapping

from mpam_codegen.tiers.fixpoint import Node, Program, is_unsigned


def _int(v: int) -> str:
    """An int32 literal (the most negative one written as an expression)."""
    v = int(v)
    if v < -(2 ** 31) + 1 or v >= 2 ** 31:
        raise OverflowError(f"raw {v} does not fit int32")
    return f"{v}L" if v >= 0 else f"(-{-v}L)"


def _lit(v: int) -> str:
    """An int32 literal without a suffix, for an int32_t initialised or assigned (C gives a decimal
    constant the first of int and long it fits; an explicit long is rule 10.3's wider type)."""
    v = int(v)
    if v < -(2 ** 31) + 1 or v >= 2 ** 31:
        raise OverflowError(f"raw {v} does not fit int32")
    return f"{v}" if v >= 0 else f"(-{-v})"


def statements(prog: Program, P: str, inputs: Mapping[str, str], outputs: Mapping[str, str],
               var: str = "v", indent: str = "    ") -> list[str]:
    """The C lines computing ``prog``: ``inputs[name]`` is the C expression of an input's raw (or,
    for a float input, ``P + "from_float(x, e)"`` is applied when the name maps to ``("float", expr)``);
    ``outputs[name]`` the lvalue an output is stored to."""
    names: dict[int, str] = {}
    lines: list[str] = []

    def ref(n: Node) -> str:
        while n.kind == "scale":
            n = n.args[0]
        return names[n.id]

    def shifted(r: str, s: int) -> str:
        """r * 2^-s: whole bytes, then the remaining bits, by the helpers of fixpoint.c.j2 (no signed
        shifts in C: MISRA C:2012 rule 10.1)."""
        if s == 0:
            return r
        q, b = divmod(abs(s), 8)
        if q > 3:
            raise ValueError(f"shift by {s} bits of an int32")
        op = "asr" if s > 0 else "shl"
        x = f"{P}{op}{8 * q}({r})" if q else r
        return f"{P}{op}{b}({x})" if b else x

    fold = _folds(prog)

    def use(x: Node, s: int) -> str:
        return shifted(ref(x), s - fold.get(_base(x).id, 0))

    def operand(x: Node, s: int, e_at: int) -> str:
        if x.kind == "const":
            return _int(round(x.value / 2.0 ** e_at))
        return use(x, s)

    # each output is written as soon as its value exists: fewer int32 values stay live (the
    # AVR then spills fewer of them to the stack)
    pending: dict[int, list] = {}
    for o in prog.outputs:
        base = o.node
        while base.kind == "scale":
            base = base.args[0]
        pending.setdefault(base.id, []).append(o)

    def emit_outputs(nid: int) -> None:
        for o in pending.pop(nid, []):
            lhs = outputs[o.name]
            node = o.node
            if node.kind == "zero":
                lines.append(f"{indent}{lhs} = 0;")
                continue
            r = ref(node)
            if o.kind == "float":
                lines.append(f"{indent}{lhs} = {P}to_float({r}, {node.e});")
            else:
                lines.append(f"{indent}{lhs} = {use(node, o.e - node.e)};")

    by_ref = set()  # nodes read by reference (consts in sums are literals instead)
    for n in prog.live():
        for i, x in enumerate(n.args):
            if isinstance(x, Node) and not (n.kind == "add" and x.kind == "const"):
                while x.kind == "scale":
                    x = x.args[0]
                by_ref.add(x.id)
    for n in prog.live():
        if n.kind == "scale":
            continue
        v = f"{var}{n.id}"
        if n.kind == "in":
            src = inputs[n.name]
            if isinstance(src, tuple):
                kind, expr = src
                assert kind == "float"
                src = f"{P}from_float({expr}, {n.e})"
            code = src
        elif n.kind == "zero":
            emit_outputs(n.id)
            continue
        elif n.kind == "const":
            if n.id not in by_ref and n.id not in pending:
                continue  # only ever added: written as a literal at the sum's exponent
            code = _lit(round(n.value / 2.0 ** n.e))
        elif n.kind == "neg":
            code = f"-{ref(n.args[0])}"
        elif n.kind == "shr":
            code = use(n.args[0], n.k)
        elif n.kind == "add":
            a, b = (operand(x, s, n.e) for x, s in zip(n.args, n.shift))
            code = f"{P}add({a}, {b})"
        elif n.kind in ("mul", "mul16", "mul24"):
            k = n.k - fold.get(n.id, 0)
            if n.kind == "mul":
                fn = f"{P}mul{k}{_signs(n)}"
            elif n.kind == "mul24":
                fn = f"{P}mul24_{k}{_signs(n)}"
            else:
                fn = f"{P}mul16" + (f"_{k}" if k else "")
            a = ref(n.args[0])
            b = ref(n.args[1]) if isinstance(n.args[1], Node) else _int(n.raw_const)
            code = f"{fn}({a}, {b})"
        elif n.kind == "sqrt":
            a = n.args[0]
            code = f"{P}from_float(sqrtf({P}to_float({ref(a)}, {a.e})), {n.e})"
        elif n.kind == "recip":
            a = n.args[0]
            code = f"{P}from_float(1.0f / {P}to_float({ref(a)}, {a.e}), {n.e})"
        else:
            raise AssertionError(n.kind)
        names[n.id] = v
        lines.append(f"{indent}int32_t {v} = {code};")
        emit_outputs(n.id)
    for nid in list(pending):  # outputs of the zero node
        emit_outputs(nid)
    return lines


def _base(x: Node) -> Node:
    while x.kind == "scale":
        x = x.args[0]
    return x


def _folds(prog: Program) -> dict[int, int]:
    """Node id -> the bits f of a product's post shift k folded into its uses.

    When every use of a product shifts it right anyway, the product shifts left by k - f only and
    each use right by s - f, f = min(k, s over the uses).  Each use sees the same integer
    (floor(floor(x / 2^a) / 2^b) = floor(x / 2^(a + b)); the helpers' dropped low products do not
    depend on k), so the Python evaluation is unchanged; on the AVR 9 cycles per folded bit.
    """
    uses: dict[int, list[int]] = {}
    for n in prog.live():
        if n.kind == "scale":
            continue
        if n.kind == "add":
            for x, s_ in zip(n.args, n.shift):
                if isinstance(x, Node) and x.kind != "const":
                    uses.setdefault(_base(x).id, []).append(s_)
        elif n.kind == "shr":
            uses.setdefault(_base(n.args[0]).id, []).append(n.k)
        else:
            for x in n.args:
                if isinstance(x, Node):
                    uses.setdefault(_base(x).id, []).append(0)
    for o in prog.outputs:
        if o.node.kind != "zero":
            uses.setdefault(_base(o.node).id, []).append(0 if o.kind == "float" else o.e - o.node.e)
    fold: dict[int, int] = {}
    for n in prog.live():
        if n.kind in ("mul", "mul16", "mul24") and n.k > 0 and uses.get(n.id):
            f = min(n.k, min(uses[n.id]))
            if f > 0:
                fold[n.id] = f
    return fold


def _signs(n: Node) -> str:
    """"s" for an operand that may be negative (its sign is corrected), "u" for one known >= 0 (its
    interval starts clearly above 0: a value at 0 may round to -1)."""
    a = n.args[0]
    b = n.args[1]
    ub = is_unsigned(n.raw_const) if not isinstance(b, Node) else is_unsigned(b)
    return ("u" if is_unsigned(a) else "s") + ("u" if ub else "s")


def variants(progs) -> tuple[list, list, list[int]]:
    """The mul and mul24 helpers (post shift k, which operands may be negative) and the mul16 post shifts
    the programs use (the template emits those)."""
    ks, ks24, ks16 = set(), set(), set()
    for prog in progs:
        fold = _folds(prog)
        for n in prog.live():
            if n.kind in ("mul", "mul24"):
                sg = _signs(n)
                (ks if n.kind == "mul" else ks24).add((n.k - fold.get(n.id, 0), sg[0] == "s", sg[1] == "s"))
            elif n.kind == "mul16":
                ks16.add(n.k - fold.get(n.id, 0))
    return sorted(ks), sorted(ks24), sorted(ks16)


__all__ = ["statements", "variants"]
