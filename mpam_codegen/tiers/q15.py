"""The ``q15`` tier: 16-bit fixed point, piecewise-linear tables in a 16-bit pressure code (docs/q15.md).

A ``real = "q15"`` scene's C takes a ``uint16_t`` code, ``p = p_min + code (p_max - p_min) / 65535``
(code 0 is p_min, 65535 is p_max), and returns every field as an ``int16_t``, value = raw x SCALE,
one scale per field.  Nothing in its C is a float.

The code range is cut where the stage changes (``CODE_C``, the first code in contact) into one
**segment** per stage.  On a segment starting at code ``lo``, with pieces of ``h = 2^s`` codes,
every field is a continuous piecewise-linear function of the code::

    u = code - lo;  i = u >> s;  f = u & (h - 1)
    a = T[i];  b = T[i + 1];  d = b - a                        (int16, |d| <= 32767)
    y = a + ((d * f + h / 2) >> s)                              (d * f in int32)

``T`` is a table of int16 knots in program memory (AVR).  A field that is constant over a segment
(P_o before contact, dl/dP before contact) is that constant, without a table.

The knots are the least-squares fit of that interpolant to the double model at *every* code of
the segment, rounded to integers (monotone fields are kept monotone), and :func:`emulate`
computes, with numpy integers, exactly what the C computes: the tier chooses each segment's
piece width by it, and the tests hold the C to it bit for bit.  The scales are float32 numbers
(exact C literals) with max |y| over the range = 32760 LSB.

The **range analysis** (:class:`Ranges`, one per segment and field) is data: the bounds of every
intermediate of the formula above over every code, checked against the C types they live in
(:func:`check_ranges`, which the tier runs on what it builds; docs/q15.md gives the argument).

Piece widths: ``tier = "q15"`` takes per segment the widest pieces, at most 2^8 codes (the
index and fraction are then the code's two bytes), whose emulated error meets ``max_error``;
``q15:S`` forces 2^S codes in every segment (the benchmark's trade-off curve).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..physics.model import Model
from ..spec import FIELDS, Scene, SceneError
from .base import Tier, _stage0_fun

#: The codes: a uint16_t.
CODES = 65536
CODE_MAX = CODES - 1
#: max |y| of a field over its range, in LSB (the rest of int16 is headroom for the fit).
FULL_SCALE = 32760
INT16_MAX = 32767
INT32_MAX = 2**31 - 1
#: Piece widths 2^s the tier may use; ``q15`` tries the widest first, at most 2^8.
SHIFTS = (10, 9, 8, 7, 6, 5, 4, 3)
AUTO_MAX_SHIFT = 8
#: Largest total table size (bytes of flash); the AVR reads tables from the low 64 KiB.
MAX_TABLE_BYTES = 32768


@dataclass(frozen=True)
class Ranges:
    """Bounds of the intermediates of one field on one segment, over every code of the segment."""

    knot_min: int
    knot_max: int
    diff_max: int  # max |T[i+1] - T[i]| over the pieces used: int16 (and the AVR's 16-bit int)
    prod_max: int  # max |d f + h/2|: int32
    out_min: int  # the outputs: between two knots, so within [knot_min, knot_max]
    out_max: int
    index_max: int  # largest i + 1 read; the table has index_max + 1 entries

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("knot_min", "knot_max", "diff_max", "prod_max", "out_min", "out_max",
                                              "index_max")}


@dataclass(frozen=True)
class Q15Segment:
    """One stage's codes [lo, hi], pieces of 2^shift codes; per field a knot table or a constant."""

    stage: int
    lo: int
    hi: int
    shift: int
    tables: tuple[tuple[str, tuple[int, ...]], ...]  # (field, knots); a single knot is a constant
    ranges: tuple[tuple[str, Ranges], ...] = ()

    def table(self, name: str) -> tuple[int, ...]:
        return dict(self.tables)[name]

    def is_const(self, name: str) -> bool:
        return len(self.table(name)) == 1

    def range_of(self, name: str) -> Ranges:
        return dict(self.ranges)[name]

    @property
    def table_bytes(self) -> int:
        return sum(2 * len(t) for _, t in self.tables if len(t) > 1)


@dataclass(frozen=True)
class Q15Field:
    name: str
    scale: float  # SI units per LSB, a float32 number
    max_abs: float  # max |y| over the codes (double model)


def code_pressures(scene: Scene, codes=None) -> np.ndarray:
    """p = p_min + code (p_max - p_min) / 65535 in double: the pressure a code stands for."""
    codes = np.arange(CODES) if codes is None else np.asarray(codes)
    lo, hi = scene.range.p_min, scene.range.p_max
    return lo + codes.astype(np.float64) * ((hi - lo) / CODE_MAX)


def contact_code(scene: Scene, model: Model) -> int:
    """The first code in contact (p(code) >= P_c); 65536 when no code is, 0 when all are."""
    if not model.has_contact:
        return CODES
    p = code_pressures(scene)
    return int(np.searchsorted(p >= model.const.P_c, True)) if (p >= model.const.P_c).any() else CODES


def _scale(max_abs: float) -> float:
    """The float32 scale with max_abs = FULL_SCALE LSB (rounded up, so max_abs <= FULL_SCALE LSB)."""
    if max_abs == 0:
        return 1.0
    s = np.float32(max_abs / FULL_SCALE)
    while float(s) * FULL_SCALE < max_abs:
        s = np.nextafter(s, np.float32(np.inf))
    return float(s)


def _tridiagonal(lower, diag, upper, rhs) -> np.ndarray:
    """Thomas algorithm (the normal equations of the hat basis are tridiagonal and positive definite)."""
    n = len(diag)
    c, d = np.zeros(n), np.zeros(n)
    c[0], d[0] = upper[0] / diag[0], rhs[0] / diag[0]
    for i in range(1, n):
        m = diag[i] - lower[i] * c[i - 1]
        c[i] = upper[i] / m if i < n - 1 else 0.0
        d[i] = (rhs[i] - lower[i] * d[i - 1]) / m
    x = np.zeros(n)
    x[-1] = d[-1]
    for i in range(n - 2, -1, -1):
        x[i] = d[i] - c[i] * x[i + 1]
    return x


def fit_knots(y: np.ndarray, shift: int) -> np.ndarray:
    """Least-squares knots (real, in LSB) of the piecewise-linear interpolant to ``y`` at codes 0..n-1."""
    n = len(y)
    h = 1 << shift
    u = np.arange(n)
    i = u >> shift
    t = (u & (h - 1)) / h
    J = int(i[-1])
    nk = J + 2
    diag = np.bincount(i, (1 - t) ** 2, nk) + np.bincount(i + 1, t**2, nk)
    off = np.bincount(i, t * (1 - t), nk)  # between knot i and i + 1
    rhs = np.bincount(i, (1 - t) * y, nk) + np.bincount(i + 1, t * y, nk)
    used = diag > 0
    if not used[-1]:  # the last piece holds only its first code: its end knot is never weighted
        m = nk - 1
        x = _tridiagonal(np.concatenate([[0], off[:m - 1]]), diag[:m], np.concatenate([off[:m - 1], [0]]), rhs[:m])
        return np.concatenate([x, x[-1:]])
    return _tridiagonal(np.concatenate([[0], off[:-1]]), diag, off.copy(), rhs)


def _interp(T: np.ndarray, u: np.ndarray, shift: int) -> np.ndarray:
    """The C's interpolation at offsets u of a segment (numpy int64, exact)."""
    i = u >> shift
    f = u & ((1 << shift) - 1)
    a, b = T[i], T[i + 1]
    return a + (((b - a) * f + (1 << (shift - 1))) >> shift)


def refine_knots(T: np.ndarray, y: np.ndarray, shift: int, monotone: int = 0, passes: int = 4) -> np.ndarray:
    """Integer knots nearer the minimax: move single knots by one LSB while that lowers the largest error
    of the two pieces around them (so the largest error overall never rises).  ``monotone`` +1 / -1
    keeps the knots non-decreasing / non-increasing."""
    T = np.array(T, np.int64)
    h = 1 << shift
    n = len(y)
    u_all = np.arange(n)
    for _ in range(passes):
        changed = False
        for j in range(len(T)):
            lo, hi = max(0, (j - 1) * h), min(n, (j + 1) * h)
            if lo >= hi:
                continue
            u = u_all[lo:hi]
            best = float(np.max(np.abs(_interp(T, u, shift) - y[lo:hi])))
            for step in (-1, 1):
                v = T[j] + step
                if abs(v) > INT16_MAX:
                    continue
                if monotone > 0 and ((j > 0 and v < T[j - 1]) or (j + 1 < len(T) and v > T[j + 1])):
                    continue
                if monotone < 0 and ((j > 0 and v > T[j - 1]) or (j + 1 < len(T) and v < T[j + 1])):
                    continue
                old = T[j]
                T[j] = v
                e = float(np.max(np.abs(_interp(T, u, shift) - y[lo:hi])))
                if e < best - 1e-9:
                    best, changed = e, True
                else:
                    T[j] = old
        if not changed:
            break
    return T


def emulate_segment(seg: Q15Segment, name: str, codes: np.ndarray) -> np.ndarray:
    """What the C computes for one field at codes of one segment (numpy int64, exact)."""
    T = np.asarray(seg.table(name), np.int64)
    if len(T) == 1:
        return np.full(len(codes), T[0], np.int64)
    u = np.asarray(codes, np.int64) - seg.lo
    i = u >> seg.shift
    f = u & ((1 << seg.shift) - 1)
    a, b = T[i], T[i + 1]
    return a + (((b - a) * f + (1 << (seg.shift - 1))) >> seg.shift)


def emulate(tier: "Q15Tier", codes=None) -> dict[str, np.ndarray]:
    """Every field's raw output (and ``stage``) at ``codes`` (default: all 65,536), as the C computes it."""
    codes = np.arange(CODES) if codes is None else np.asarray(codes, np.int64)
    out = {k: np.zeros(len(codes), np.int64) for k in tier.fields}
    out["stage"] = np.zeros(len(codes), np.int8)
    for seg in tier.segments:
        sel = (codes >= seg.lo) & (codes <= seg.hi)
        if not sel.any():
            continue
        for k in tier.fields:
            out[k][sel] = emulate_segment(seg, k, codes[sel])
        out["stage"][sel] = seg.stage
    return out


def segment_ranges(seg: Q15Segment, name: str) -> Ranges:
    """The range analysis of one field on one segment: every intermediate over every code."""
    T = np.asarray(seg.table(name), np.int64)
    codes = np.arange(seg.lo, seg.hi + 1, dtype=np.int64)
    if len(T) == 1:
        return Ranges(int(T[0]), int(T[0]), 0, 0, int(T[0]), int(T[0]), 0)
    u = codes - seg.lo
    i = u >> seg.shift
    f = u & ((1 << seg.shift) - 1)
    d = T[i + 1] - T[i]
    prod = d * f + (1 << (seg.shift - 1))
    y = emulate_segment(seg, name, codes)
    return Ranges(int(T.min()), int(T.max()), int(np.abs(d).max()), int(np.abs(prod).max()), int(y.min()),
                  int(y.max()), int(i.max()) + 1)


def check_ranges(tier: "Q15Tier") -> None:
    """Every intermediate fits its C type (raise ValueError naming the first that does not)."""
    for seg in tier.segments:
        for name, r in seg.ranges:
            where = f"q15 stage {seg.stage}, {name}"
            if not -INT16_MAX <= r.knot_min <= r.knot_max <= INT16_MAX:
                raise ValueError(f"{where}: knots [{r.knot_min}, {r.knot_max}] outside int16")
            if r.diff_max > INT16_MAX:
                raise ValueError(f"{where}: a knot difference of {r.diff_max} overflows int16")
            if r.prod_max > INT32_MAX:
                raise ValueError(f"{where}: d f + h/2 reaches {r.prod_max}, beyond int32")
            if not r.knot_min <= r.out_min <= r.out_max <= r.knot_max:
                raise ValueError(f"{where}: outputs [{r.out_min}, {r.out_max}] leave the knots' range")
            if r.index_max >= len(seg.table(name)) and len(seg.table(name)) > 1:
                raise ValueError(f"{where}: index {r.index_max} beyond the table")


class Q15Tier(Tier):
    """The ``q15`` tier's data: fields with their scales, one segment per stage (see the module)."""

    q15_fields: tuple = ()
    segments: tuple = ()
    code_c: int = CODES

    def describe(self) -> str:
        segs = "; ".join(f"stage {s.stage}: codes {s.lo}-{s.hi}, pieces of {1 << s.shift} codes" for s in self.segments)
        return (f"{self.name} (16-bit fixed point: int16 outputs, piecewise-linear tables in the uint16 code, "
                f"int16 x int16 -> int32 interpolation; {segs}; tables in program memory on the AVR)")

    def label(self) -> str:
        return self.name

    @property
    def table_bytes(self) -> int:
        return sum(s.table_bytes for s in self.segments)

    def scale(self, name: str) -> float:
        return next(f.scale for f in self.q15_fields if f.name == name)


def _segment(stage: int, lo: int, hi: int, shift: int, values: dict, fields, scales) -> Q15Segment:
    tables = []
    for k in fields:
        y = values[k] / scales[k]  # LSB
        if np.all(y == y[0]) or np.ptp(y) < 1e-9:
            tables.append((k, (int(np.rint(y[0])),)))
            continue
        x = fit_knots(y, shift)
        T = np.clip(np.rint(x), -INT16_MAX, INT16_MAX).astype(np.int64)
        dy = np.diff(y)
        mono = 1 if np.all(dy >= 0) else (-1 if np.all(dy <= 0) else 0)
        if mono > 0:  # keep a monotone field monotone (rounding and the end knots)
            T = np.maximum.accumulate(T)
        elif mono < 0:
            T = np.minimum.accumulate(T)
        T = refine_knots(T, y, shift, mono)
        if np.all(T == T[0]):  # rounds to one value: a constant, no table
            T = T[:1]
        tables.append((k, tuple(int(v) for v in T)))
    seg = Q15Segment(stage, lo, hi, shift, tuple(tables))
    return Q15Segment(stage, lo, hi, shift, seg.tables, tuple((k, segment_ranges(seg, k)) for k in fields))


def _errors(seg: Q15Segment, values: dict, fields, scales, max_abs) -> dict[str, float]:
    codes = np.arange(seg.lo, seg.hi + 1)
    out = {}
    for k in fields:
        y = emulate_segment(seg, k, codes) * scales[k]
        out[k] = float(np.max(np.abs(y - values[k])) / max_abs[k]) if max_abs[k] > 0 else float(np.max(np.abs(y)))
    return out


def q15_tier(scene: Scene, model: Model, shift: int | None = None) -> Q15Tier:
    """Fit the tables of a q15 build; ``shift`` forces the piece width 2^shift (``q15:S``)."""
    if scene.target.real != "q15":
        raise SceneError(f"{scene.source}: the q15 tier needs [target] real = \"q15\"")
    fields = scene.outputs.fields
    codes = np.arange(CODES)
    p = code_pressures(scene)
    code_c = contact_code(scene, model)
    values = {k: np.empty(CODES) for k in FIELDS}
    stage0 = _stage0_fun(model, scene.name, FIELDS)
    bounds = [(0, 0, code_c - 1), (1, code_c, CODE_MAX)]
    bounds = [(s, lo, hi) for s, lo, hi in bounds if hi >= lo]
    for stage, lo, hi in bounds:
        if stage == 0:
            res = stage0.map(hi - lo + 1)(p[lo:hi + 1][None, :])
            for k, r in zip(FIELDS, res):
                values[k][lo:hi + 1] = np.asarray(r).ravel()
        else:
            r = model.forward(p[lo:hi + 1])
            for k in FIELDS:
                values[k][lo:hi + 1] = r[k]
    max_abs = {k: float(np.max(np.abs(values[k]))) for k in fields}
    tries = (shift,) if shift is not None else tuple(s for s in SHIFTS if s <= AUTO_MAX_SHIFT)
    # The last knot of a segment lies up to a piece beyond its last code (extrapolated by the fit):
    # the scale leaves room for every knot any tried width can give, so none is clipped.
    reach = dict(max_abs)
    for stage, lo, hi in bounds:
        for s in tries:
            for k in fields:
                v = values[k][lo:hi + 1]
                if np.ptp(v) > 0:
                    reach[k] = max(reach[k], float(np.max(np.abs(fit_knots(v, s)))))
    scales = {k: _scale(reach[k]) for k in fields}
    budget = scene.target.max_error * (1 - 1e-3)  # the rest covers double model vs the mpmath reference
    segments, errs = [], {k: 0.0 for k in fields}
    for stage, lo, hi in bounds:
        vals = {k: values[k][lo:hi + 1] for k in fields}
        seg = e = None
        for s in tries:
            seg = _segment(stage, lo, hi, s, vals, fields, scales)
            e = _errors(seg, vals, fields, scales, max_abs)
            if max(e.values()) <= budget:
                break
        segments.append(seg)
        errs = {k: max(errs[k], e[k]) for k in fields}
    q15f = tuple(Q15Field(k, scales[k], max_abs[k]) for k in fields)
    name = "q15" if shift is None else f"q15:{shift}"
    tier = Q15Tier(name, fields, _stage0_fun(model, scene.name, fields), None, None,
                   {"emulated_errors": errs, "code_c": code_c})
    tier.q15_fields, tier.segments, tier.code_c = q15f, tuple(segments), code_c
    check_ranges(tier)
    if tier.table_bytes > MAX_TABLE_BYTES:
        raise ValueError(f"{scene.source}: the q15 tables of {name} need {tier.table_bytes:,} bytes, more than "
                         f"{MAX_TABLE_BYTES:,}; use wider pieces or a float build")
    if shift is None and max(errs.values()) > budget:
        worst = max(errs, key=errs.get)
        raise ValueError(f"{scene.source}: [target] max_error = {scene.target.max_error:g} is out of reach for the q15 "
                         f"tier: pieces of {1 << min(tries)} codes still give {errs[worst]:.2g} on {worst}; widen "
                         "max_error or use a float build")
    return tier


# --------------------------------------------------------------------------- the inverse

@dataclass(frozen=True)
class InversePiece:
    """One stage of the q15 inverse: its codes, its dl range (raw) and whether dl rises with the code."""

    stage: int
    lo: int
    hi: int
    dl_min: int
    dl_max: int
    rising: bool


@dataclass(frozen=True)
class Q15Inverse:
    dl_min: int  # DL_MIN_RAW, DL_MAX_RAW: the raw dl the forward reaches over all codes
    dl_max: int
    code_at_min: int  # the lowest code giving dl_min / dl_max (UNREACHABLE answers)
    code_at_max: int
    pieces: tuple[InversePiece, ...] = field(default_factory=tuple)


def inverse_data(tier: Q15Tier) -> Q15Inverse:
    """The facts of ``<name>_inverse``: per stage, its codes and the raw dl it reaches (monotone in the code)."""
    dl = emulate(tier)["dl"]
    pieces = []
    for seg in tier.segments:
        y = dl[seg.lo:seg.hi + 1]
        dy = np.diff(y)
        rising = bool(np.all(dy >= 0))
        if not (rising or np.all(dy <= 0)):
            raise ValueError(f"q15 stage {seg.stage}: dl is not monotone in the code: no bisection inverse")
        if len(y) > 1 and y[-1] == y[0]:
            rising = True
        pieces.append(InversePiece(seg.stage, seg.lo, seg.hi, int(y.min()), int(y.max()), rising))
    lo, hi = int(dl.min()), int(dl.max())
    return Q15Inverse(lo, hi, int(np.argmax(dl == lo)), int(np.argmax(dl == hi)), tuple(pieces))


def emulate_inverse(tier: Q15Tier, inv: Q15Inverse, targets) -> tuple[np.ndarray, np.ndarray]:
    """(status, code) of ``<name>_inverse`` at raw dl ``targets``, as the C computes them (the template's
    bisection: in the first piece whose dl range holds the target, the lowest code whose dl is at or past
    it, or the code before it when that is nearer; ties go to the lower code)."""
    dl = emulate(tier)["dl"]
    t = np.asarray(targets, np.int64)
    status = np.zeros(len(t), np.int64)
    code = np.zeros(len(t), np.int64)
    for n, x in enumerate(t):
        if x < inv.dl_min or x > inv.dl_max:
            status[n] = 4
            code[n] = inv.code_at_min if x < inv.dl_min else inv.code_at_max
            continue
        piece = next((pc for pc in inv.pieces if pc.dl_min <= x <= pc.dl_max), inv.pieces[-1])
        y = dl[piece.lo:piece.hi + 1]
        past = (y >= x) if piece.rising else (y <= x)
        k = int(np.argmax(past)) if past.any() else len(y) - 1
        if k > 0 and abs(int(y[k - 1]) - int(x)) <= abs(int(y[k]) - int(x)):
            k -= 1
        code[n] = piece.lo + k
    return status, code
