"""Fixed-point programs: straight-line int32 arithmetic with one static exponent per value.

A value v is held as a raw int32 r with v = r * 2^e, where the exponent e of every
value is fixed at build time from an interval bound of that value (interval
arithmetic over the inputs' ranges), so that |r| < 2^30.  The operations are

* ``add``: both operands shifted to the result's exponent (exact but for the
  right shifts, which floor), added modulo 2^32 (the bound guarantees the sum fits);
* ``mul``: the high 32 bits of the 64-bit product (``mulhi``), result exponent
  ea + eb + 32, no shift.  On the AVR it is inline assembly that skips the byte
  products below bit 24 of the 64-bit product, so it returns floor(ab / 2^32) or one
  less; the portable C and :func:`mulhi` compute exactly the same (docs/effector.md);
* ``mul16``: the product of the high halves, (ra >> 16) (rb >> 16), same exponent
  rule, 15 significant bits: for quantities that only steer an iteration (the
  Newton Hessian of the inverse), four times cheaper than ``mul`` on the AVR;
* multiplication by a constant (``mulc``): a power of two only changes the
  exponent (no code), other constants are a ``mul`` by the constant's 31-bit raw;
* ``lin``: a linear form, its terms grouped by the mantissa of their coefficient
  (coefficients that differ by a power of two share one multiplication) and the
  products memoised, so that 120-degree phases cost one multiplication per form;
* ``sqrt`` and ``recip`` through float (the AVR's sqrtf and division);
* inputs (raw from the caller, or converted from float with exponent arithmetic:
  exact truncation) and outputs (to float: the raw converted and its exponent
  field adjusted, or to a raw of a given exponent).

This module only builds programs (data) and evaluates them in Python bit for bit
as the C does (numpy int64), so the error of the generated code is measured on
dense grids at build time without a compiler; :mod:`mpam_codegen.emit.fixpoint`
writes the C.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np

#: computed values keep |raw| < 2^RAW_BITS (one bit of headroom below int32)
RAW_BITS = 30
#: constants used as multipliers carry 31 bits
CONST_BITS = 31
#: relative slack on interval bounds before the exponent is chosen (rounding of the raws)
SLACK = 2.0 ** -20


def exponent_for(bound: float, bits: int = RAW_BITS) -> int:
    """The smallest e with bound * (1 + SLACK) < 2^(bits + e)."""
    if not (bound > 0) or not math.isfinite(bound):
        if bound == 0:
            return -200
        raise ValueError(f"bound {bound!r} is not a positive finite number")
    b = bound * (1 + SLACK) + 1e-300
    e = math.frexp(b)[1] - bits  # b < 2^frexp_exp
    return e


@dataclass(eq=False)
class Node:
    kind: str  # in, const, zero, add, neg, mul, mul16, scale, sqrt, recip
    args: tuple
    lo: float
    hi: float
    e: int
    id: int = -1
    value: float = 0.0  # const
    raw_const: int = 0  # mulc: the constant's raw (exponent args[1])
    name: str = ""  # in: the input's name
    shift: tuple = ()  # add: the operands' shifts (right if > 0, left if < 0)
    k: int = 0  # scale: 2^k; mul: the high half taken k bits lower (renormalized); mul16: shifted left

    @property
    def bound(self) -> float:
        return max(abs(self.lo), abs(self.hi))

    @property
    def virtual(self) -> bool:
        """No code of its own: a scale by 2^k reuses its operand's raw."""
        return self.kind == "scale"

    def __repr__(self) -> str:
        return f"<{self.kind} #{self.id} [{self.lo:.3g}, {self.hi:.3g}] e={self.e}>"


#: a mul takes the high half at most this many bits lower (the assembly shifts its 40-bit sum)
MAX_POST = 7


def _range(vals: np.ndarray, h: float, x: Node) -> tuple[float, float]:
    """A safe interval of a smooth function sampled at spacing h: the samples' range widened by the
    largest change between neighbours and a relative margin."""
    step = float(np.max(np.abs(np.diff(vals)))) if len(vals) > 1 else 0.0
    span = float(np.max(np.abs(vals))) if len(vals) else 0.0
    pad = step + 1e-9 * span + 1e-300
    return float(np.min(vals)) - pad, float(np.max(vals)) + pad


def _mul_kind(low) -> str:
    if low is True or low == 16:
        return "mul16"
    if low == 24:
        return "mul24"
    return "mul"


def _renormalized(n: Node) -> Node:
    """A product whose raw bound lies below 2^RAW_BITS by k bits is taken k bits lower (mul: bits
    32 - k .. 63 - k of the product, more bits kept; mul16: shifted left): every value keeps about
    RAW_BITS significant bits, whatever chain of products it comes from."""
    if n.bound > 0:
        k = min(n.e - exponent_for(n.bound), MAX_POST)
        if k > 0:
            n.k, n.e = k, n.e - k
    return n


def const_raw(c: float, bits: int) -> tuple[int, int]:
    """(e, raw) with raw = round(c / 2^e) the most precise that keeps |raw| < 2^bits."""
    e = exponent_for(abs(c), bits)
    raw = int(round(c / 2.0 ** e))
    if abs(raw) >= 2 ** bits:
        e += 1
        raw = int(round(c / 2.0 ** e))
    return e, raw


def _imul(alo, ahi, blo, bhi):
    c = (alo * blo, alo * bhi, ahi * blo, ahi * bhi)
    return min(c), max(c)


def mantissa(c: float) -> tuple[float, int]:
    """c = m 2^k with 1 <= |m| < 2 (m keeps the sign)."""
    m, k = math.frexp(c)  # 0.5 <= |m| < 1
    return m * 2.0, k - 1


@dataclass
class Output:
    name: str
    node: Node
    kind: str  # "float" (to the real type) or "raw" (an int32 at exponent e)
    e: int


class Program:
    """A straight-line fixed-point program (nodes in evaluation order)."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: list[Node] = []
        self.inputs: dict[str, Node] = {}
        self.outputs: list[Output] = []
        self._memo: dict = {}
        self.zero = self._add_node(Node("zero", (), 0.0, 0.0, -200))

    # ------------------------------------------------------------------ building
    def _add_node(self, n: Node) -> Node:
        n.id = len(self.nodes)
        self.nodes.append(n)
        return n

    def input(self, name: str, lo: float, hi: float, e: int | None = None) -> Node:
        """An input with its interval; its exponent from the interval unless given (raw inputs)."""
        if name in self.inputs:
            raise ValueError(f"input {name!r} twice")
        if e is None:
            e = exponent_for(max(abs(lo), abs(hi)))
        n = self._add_node(Node("in", (), float(lo), float(hi), e, name=name))
        self.inputs[name] = n
        return n

    def const(self, c: float) -> Node:
        c = float(c)
        if c == 0:
            return self.zero
        key = ("const", c)
        if key not in self._memo:
            self._memo[key] = self._add_node(Node("const", (), c, c, const_raw(c, RAW_BITS)[0], value=c))
        return self._memo[key]

    def scale(self, a: Node, k: int) -> Node:
        """a * 2^k: no code, the exponent changes."""
        if k == 0 or a is self.zero:
            return a
        if a.kind == "const":
            return self.const(a.value * 2.0 ** k)
        if a.kind == "scale":
            return self.scale(a.args[0], a.k + k)
        lo, hi = a.lo * 2.0 ** k, a.hi * 2.0 ** k
        return self._add_node(Node("scale", (a,), lo, hi, a.e + k, k=k))

    def coarsen(self, a: Node, k: int) -> Node:
        """a with its raw shifted right by k bits (exponent + k): headroom for sums that must be exact."""
        if k <= 0 or a is self.zero:
            return a
        return self._add_node(Node("shr", (a,), a.lo, a.hi, a.e + k, k=k))

    def neg(self, a: Node) -> Node:
        if a is self.zero:
            return a
        if a.kind == "const":
            return self.const(-a.value)
        if a.kind == "neg":
            return a.args[0]
        if a.kind == "scale":
            return self.scale(self.neg(a.args[0]), a.k)
        key = ("neg", a.id)
        if key not in self._memo:
            self._memo[key] = self._add_node(Node("neg", (a,), -a.hi, -a.lo, a.e))
        return self._memo[key]

    def add(self, a: Node, b: Node, clip: tuple | None = None) -> Node:
        """a + b; ``clip``: a tighter interval the caller knows holds the sum (interval arithmetic
        overestimates correlated terms, and every bit it overestimates is a bit of precision lost)."""
        if a is self.zero:
            return b
        if b is self.zero:
            return a
        if a.kind == "const" and b.kind == "const":
            return self.const(a.value + b.value)
        if a.kind == "const":
            a, b = b, a
        lo, hi = a.lo + b.lo, a.hi + b.hi
        if clip is not None:
            lo, hi = max(lo, clip[0]), min(hi, clip[1])
        if lo == hi == 0:
            return self.zero
        e_need = exponent_for(max(abs(lo), abs(hi)))
        fit = [exponent_for(x.bound, RAW_BITS + 1) for x in (a, b) if x.kind != "const"]
        fine = min(x.e for x in (a, b) if x.kind != "const")
        er = max([e_need, fine] + fit)
        sh = tuple(er - x.e if x.kind != "const" else 0 for x in (a, b))
        return self._add_node(Node("add", (a, b), lo, hi, er, shift=sh))

    def sub(self, a: Node, b: Node) -> Node:
        return self.add(a, self.neg(b))

    def sum(self, terms: Iterable[Node]) -> Node:
        acc = self.zero
        for t in terms:
            acc = self.add(acc, t)
        return acc

    def mul(self, a: Node, b: Node, low=False, clip: tuple | None = None) -> Node:
        """a * b (``mulhi``); ``low``: True (or 16) the 16-bit product of the high halves, 24 the product
        of the operands' top 24 bits (``mul24``)."""
        if a is self.zero or b is self.zero:
            return self.zero
        if a.kind == "const":
            return self.mulc(b, a.value, low)
        if b.kind == "const":
            return self.mulc(a, b.value, low)
        # powers of two pulled out of scale nodes: the product of the raws is the same
        ka = a.k if a.kind == "scale" else 0
        kb = b.k if b.kind == "scale" else 0
        if ka or kb:
            return self.scale(self.mul(a.args[0] if ka else a, b.args[0] if kb else b, low), ka + kb)
        if b.id < a.id:
            a, b = b, a
        kind = _mul_kind(low)
        key = (kind, a.id, b.id)
        if key not in self._memo:
            lo, hi = _imul(a.lo, a.hi, b.lo, b.hi)
            if a is b:
                lo = max(lo, 0.0)
            if clip is not None:
                lo, hi = max(lo, clip[0]), min(hi, clip[1])
            self._memo[key] = self._add_node(_renormalized(Node(kind, (a, b), lo, hi, a.e + b.e + 32)))
        return self._memo[key]

    def mulc(self, a: Node, c: float, low: bool = False) -> Node:
        c = float(c)
        if c == 0 or a is self.zero:
            return self.zero
        if a.kind == "const":
            return self.const(a.value * c)
        m, k = mantissa(c)
        if abs(m) == 1.0:
            r = self.scale(a, k)
            return self.neg(r) if m < 0 else r
        if a.kind == "scale":
            return self.scale(self.mulc(a.args[0], c, low), a.k)
        if a.kind == "neg":
            return self.mulc(a.args[0], -c, low)
        if m < 0:  # products memoised by the mantissa's magnitude: sign and 2^k are free
            return self.neg(self.mulc(a, -c, low))
        if k != 0:
            return self.scale(self.mulc(a, m, low), k)
        kind = _mul_kind(low)
        key = ("c" + kind, a.id, c)
        if key not in self._memo:
            if kind == "mul16":  # a 16-bit constant: the C multiplies (ra >> 16) by it
                e16, r16 = const_raw(c, 15)
                ec, raw = e16 - 16, r16 * 65536
            elif kind == "mul24":  # the constant's top 24 bits are used
                e24, r24 = const_raw(c, 23)
                ec, raw = e24 - 8, r24 * 256
            else:
                ec, raw = const_raw(c, CONST_BITS)
            lo, hi = _imul(a.lo, a.hi, c, c)
            n = Node(kind, (a, ("c", ec)), lo, hi, a.e + ec + 32, raw_const=raw)
            self._memo[key] = self._add_node(_renormalized(n))
        return self._memo[key]

    def lin(self, terms: Sequence[tuple[float, Node]], const: float = 0.0, low: bool = False) -> Node:
        """sum c_j x_j + const; terms whose |c| differ by a power of two share one multiplication."""
        groups: dict[float, list[tuple[int, int, Node]]] = {}
        for c, x in terms:
            if c == 0 or x is self.zero:
                continue
            m, k = mantissa(c)
            groups.setdefault(abs(m), []).append((1 if m > 0 else -1, k, x))
        acc = self.const(const)
        for am in sorted(groups):
            g = groups[am]
            if len(g) == 1:
                sgn, k, x = g[0]
                t = self.mulc(x, sgn * am * 2.0 ** k, low)
            else:
                # the terms scaled up to the smallest power (exact when the inputs have headroom:
                # 2 dl1 - dl2 - dl3 is 0 for equal dl)
                kmin = min(k for _, k, _ in g)
                inner = self.zero
                for sgn, k, x in g:
                    xs = self.scale(x, k - kmin)
                    inner = self.add(inner, xs if sgn > 0 else self.neg(xs))
                t = self.mulc(inner, am * 2.0 ** kmin, low)
            acc = self.add(acc, t)
        return acc

    def poly(self, x: Node, coefs: Sequence[float], low=False) -> Node:
        """sum coefs[k] x^k by Horner (coefs low order first).  Each partial sum's interval is its range
        over x's interval, sampled densely with a margin (interval Horner would grow with the degree)."""
        n = len(coefs) - 1
        while n > 0 and coefs[n] == 0:
            n -= 1
        xs = np.linspace(x.lo, x.hi, 4097)
        h = (x.hi - x.lo) / 4096
        v = self.const(coefs[n])
        part = np.full_like(xs, coefs[n])
        for k in range(n - 1, -1, -1):
            prod = part * xs
            nxt = prod + coefs[k]
            part = nxt
            v = self.add(self.mul(v, x, low, clip=_range(prod, h, x)), self.const(coefs[k]), clip=_range(nxt, h, x))
        return v

    def sqrt(self, a: Node) -> Node:
        lo, hi = math.sqrt(max(a.lo, 0.0)), math.sqrt(max(a.hi, 0.0))
        return self._add_node(Node("sqrt", (a,), lo, hi, exponent_for(hi)))

    def recip(self, a: Node, lo: float) -> Node:
        """1 / a for a >= lo > 0 (the caller guarantees the lower bound)."""
        if not lo > 0:
            raise ValueError("recip needs a positive lower bound")
        return self._add_node(Node("recip", (a,), 1.0 / a.hi if a.hi > 0 else 1.0 / lo, 1.0 / lo,
                                   exponent_for(1.0 / lo)))

    def output(self, name: str, node: Node, kind: str = "float", e: int | None = None) -> Output:
        if kind == "raw" and e is None:
            e = node.e
        o = Output(name, node, kind, node.e if e is None else e)
        self.outputs.append(o)
        return o

    # ------------------------------------------------------------------ analysis
    def live(self) -> list[Node]:
        """The nodes the outputs need, in evaluation order."""
        need = set()
        stack = [o.node for o in self.outputs]
        while stack:
            n = stack.pop()
            if n.id in need:
                continue
            need.add(n.id)
            stack.extend(a for a in n.args if isinstance(a, Node))
        return [n for n in self.nodes if n.id in need]

    def counts(self) -> dict[str, int]:
        """Operations the C performs (shifts by a multiple of 8 bits are byte moves, counted apart)."""
        c = {"mul": 0, "mul24": 0, "mul16": 0, "add": 0, "shift": 0, "neg": 0, "sqrt": 0, "recip": 0}
        for n in self.live():
            if n.kind in ("mul", "mul24", "mul16", "neg", "sqrt", "recip"):
                c[n.kind] += 1
            elif n.kind == "add":
                c["add"] += 1
                c["shift"] += sum(1 for s in n.shift if s)
        return c

    # ---------------------------------------------------------------- evaluation
    def evaluate(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Bit-exact evaluation of the C (raw int64 arrays for raw inputs; outputs: float32 or raw)."""
        vals: dict[int, np.ndarray] = {}
        shape = np.shape(next(iter(inputs.values()))) if inputs else ()
        for n in self.live():
            if n.kind == "in":
                vals[n.id] = np.asarray(inputs[n.name], np.int64)
            elif n.kind == "zero":
                vals[n.id] = np.zeros(shape, np.int64)
            elif n.kind == "const":
                vals[n.id] = np.full(shape, int(round(n.value / 2.0 ** n.e)), np.int64)
            elif n.kind == "scale":
                vals[n.id] = vals[n.args[0].id]
            elif n.kind == "neg":
                vals[n.id] = -vals[n.args[0].id]
            elif n.kind == "shr":
                vals[n.id] = vals[n.args[0].id] >> n.k
            elif n.kind == "add":
                acc = np.zeros(shape, np.int64)
                for x, s in zip(n.args, n.shift):
                    if x.kind == "const":
                        r = np.full(shape, int(round(x.value / 2.0 ** n.e)), np.int64)
                    else:
                        r = vals[x.id]
                        r = (r >> s) if s > 0 else (r << -s)
                    acc = acc + r
                vals[n.id] = _wrap32(acc, n)
            elif n.kind in ("mul", "mul16", "mul24"):
                a = vals[n.args[0].id]
                if isinstance(n.args[1], Node):
                    b = vals[n.args[1].id]
                else:
                    b = np.full(shape, n.raw_const, np.int64)
                _check_unsigned(n, a, b)
                if n.kind == "mul":
                    vals[n.id] = mulhi(a, b, n.k)
                elif n.kind == "mul24":
                    vals[n.id] = mul24(a, b, n.k)
                else:
                    vals[n.id] = mul16(a, b) << n.k
            elif n.kind in ("sqrt", "recip"):
                a = n.args[0]
                x = to_float(vals[a.id], a.e)
                with np.errstate(divide="ignore", invalid="ignore"):
                    y = np.sqrt(x) if n.kind == "sqrt" else np.float32(1.0) / x
                vals[n.id] = from_float(y, n.e)
            else:
                raise AssertionError(n.kind)
            _check_raw(vals[n.id], n)
        out = {}
        for o in self.outputs:
            r = vals[o.node.id]
            if o.kind == "float":
                out[o.name] = to_float(r, o.node.e)
            else:
                out[o.name] = shift_to(r, o.node.e, o.e)
        return out

    def evaluate_exact(self, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The same graph in double (no rounding of the raws): the algorithm's own error."""
        vals: dict[int, np.ndarray] = {}
        for n in self.live():
            if n.kind == "in":
                vals[n.id] = np.asarray(inputs[n.name], float)
            elif n.kind == "zero":
                vals[n.id] = 0.0
            elif n.kind == "const":
                vals[n.id] = n.value
            elif n.kind == "scale":
                vals[n.id] = vals[n.args[0].id] * 2.0 ** n.k
            elif n.kind in ("neg", "shr"):
                vals[n.id] = -vals[n.args[0].id] if n.kind == "neg" else vals[n.args[0].id]
            elif n.kind == "add":
                vals[n.id] = sum(x.value if x.kind == "const" else vals[x.id] for x in n.args)
            elif n.kind in ("mul", "mul16", "mul24"):
                a = vals[n.args[0].id]
                b = vals[n.args[1].id] if isinstance(n.args[1], Node) else n.raw_const * 2.0 ** n.args[1][1]
                vals[n.id] = a * b
            elif n.kind == "sqrt":
                vals[n.id] = np.sqrt(vals[n.args[0].id])
            elif n.kind == "recip":
                vals[n.id] = 1.0 / vals[n.args[0].id]
        return {o.name: np.asarray(vals[o.node.id], float) * np.ones(1) for o in self.outputs}


# ============================================================================ primitives
def _wrap32(x: np.ndarray, n: Node) -> np.ndarray:
    return x


#: an operand whose interval starts at least this far (relative to its bound) above 0 is multiplied as
#: unsigned on the AVR (no sign correction)
UNSIGNED_MARGIN = 2.0 ** -12


def is_unsigned(x) -> bool:
    """True for a product operand the AVR helpers treat as >= 0 (no sign correction)."""
    if isinstance(x, Node):
        return x.lo > UNSIGNED_MARGIN * x.bound
    return x >= 0


def _check_unsigned(n: Node, a: np.ndarray, b: np.ndarray) -> None:
    if n.kind == "mul16":
        return
    ops = [(n.args[0], a)] + ([(n.args[1], b)] if isinstance(n.args[1], Node) else [])
    for x, r in ops:
        if is_unsigned(x) and r.size and np.min(r) < 0:
            raise OverflowError(f"operand {x!r} of {n!r} is negative although its interval says >= 0")


def _check_raw(r: np.ndarray, n: Node) -> None:
    if r.size and (np.max(np.abs(r)) >= 2 ** 31):
        raise OverflowError(f"fixed-point overflow at {n!r}: raw {int(np.max(np.abs(r)))} (a bound is wrong)")


def _bytes(x: np.ndarray):
    u = x & 0xFFFFFFFF
    return [(u >> (8 * i)) & 0xFF for i in range(4)]


def mulhi(a: np.ndarray, b: np.ndarray, k: int = 0) -> np.ndarray:
    """The AVR's truncated high product: floor((a b - dropped) / 2^32), dropped = the byte products
    a_i b_j with i + j <= 1 and the low bytes of those with i + j = 2 (all unsigned bytes)."""
    a = np.asarray(a, np.int64)
    b = np.asarray(b, np.int64)
    A, B = _bytes(a), _bytes(b)
    dropped = (A[0] * B[0] + ((A[0] * B[1] + A[1] * B[0]) << 8)
               + (((A[0] * B[2]) & 0xFF) + ((A[1] * B[1]) & 0xFF) + ((A[2] * B[0]) & 0xFF)) * 65536)
    return (a * b - dropped) >> (32 - k)


def mul24(a: np.ndarray, b: np.ndarray, k: int = 0) -> np.ndarray:
    """The AVR's 24-bit product: A = a >> 8, B = b >> 8 (their top 24 bits), floor((A B - A0 B0) / 2^(16 - k))
    with A0, B0 their low bytes (the one byte product left out)."""
    A = np.asarray(a, np.int64) >> 8
    B = np.asarray(b, np.int64) >> 8
    d = (A & 0xFF) * (B & 0xFF)
    return (A * B - d) >> (16 - k)


def mul16(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (np.asarray(a, np.int64) >> 16) * (np.asarray(b, np.int64) >> 16)


def shift_to(r: np.ndarray, e_from: int, e_to: int) -> np.ndarray:
    s = e_to - e_from
    return (r >> s) if s >= 0 else (r << -s)


def to_float(r: np.ndarray, e: int) -> np.ndarray:
    """(float) raw, then the exponent field moved by e (exact scaling; 0 stays 0)."""
    return np.ldexp(np.asarray(r, np.int64).astype(np.float32), e).astype(np.float32)


def from_float(x: np.ndarray, e: int) -> np.ndarray:
    """The raw of a float at exponent e: x 2^-e truncated toward zero (exact scaling)."""
    x = np.asarray(x, np.float32).astype(np.float64)
    return np.trunc(np.ldexp(x, -e)).astype(np.int64)


__all__ = ["Program", "Node", "Output", "exponent_for", "mantissa", "mulhi", "mul24", "mul16", "to_float", "from_float",
           "shift_to", "RAW_BITS"]
