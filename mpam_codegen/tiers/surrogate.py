"""The ``surrogate`` tier's contact stage: piecewise polynomials fitted over the scene's own range.

Stage 1 covers [P_C, p_max] (P_C as the C has it: P_c rounded up to the real type; or p_min when
that is above; the kink at P_c is where stage 0 ends).  For each field the interval is cut into
K equal pieces; on each, with u in [0, 1) the local coordinate, the field is a polynomial of
degree n, fitted to the mpmath reference:

* every field is fitted on its own, the derivatives ddl_dp and dbeta_dp too (a fit of the
  reference's derivative, not the derivative of the value's fit: the emitted value then could
  not also meet its neighbour to an ulp at every knot, see docs/verify.md);
* the pieces meet: each starts with exactly the value the previous one ends with *as the C
  evaluates it* (its coefficients rounded to the real type, Horner in the real type at u = 1)
  and ends on the reference's value at its right knot, the rest of the polynomial a least-squares
  fit to the reference at Chebyshev points of the piece; so there is no jump at any knot and the
  rounding does not accumulate from piece to piece.  The first piece starts from stage 0's own
  emitted value just below P_C plus the reference's change to P_C (when the pipeline gives it),
  so the emitted code neither jumps nor turns at P_C.

K and n are chosen at build time, cheapest first by an AVR cost estimate, such that the fit's
own normalized error (checked against the double model on a dense grid, 20,001 points) stays
below a quarter of the scene's max_error (the rest is left for float rounding).  The
coefficients are then computed from the mpmath reference and emitted as a table that lives in
program memory on the AVR.

A narrower range buys fewer pieces: the fit only has to hold where the
controller will ask (the C clamps to the range).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev as cheb

from ..physics import reference
from ..physics.model import Model, round_up
from ..spec import Scene
from .base import Tier, _stage0_fun, stage0_top
from .newton import newton_tier

#: value field -> its derivative field
DERIV = {"dl": "ddl_dp", "beta": "dbeta_dp"}
VALUE_OF = {v: k for k, v in DERIV.items()}
#: AVR cycle estimates (simavr, avr-gcc 5.4) for choosing K and n
COST = {"mul": 155, "add": 100, "piece": 700, "lpm": 12}
SAFETY = 0.25
K_CHOICES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256)
N_CHOICES = (2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12)
#: largest table per field on the AVR (bytes of flash)
MAX_TABLE_BYTES = 6144


@dataclass(frozen=True)
class PiecewiseFit:
    field: str  # the value field
    deriv: str | None  # its derivative field, when fitted through it
    K: int
    n: int
    a: float  # interval start (Pa)
    b: float  # interval end (Pa)
    coef: tuple[tuple[float, ...], ...]  # per piece, monomial coefficients in x in [0, 1), low order first

    @property
    def scale(self) -> float:
        """K / (b - a): pressure to piece coordinate."""
        return self.K / (self.b - self.a)

    def evaluate(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(value, d value / dP) in double, as the C computes them."""
        y = (np.asarray(p, float) - self.a) * self.scale
        k = np.clip(y.astype(int), 0, self.K - 1)
        u = y - k
        c = np.array(self.coef)[k]  # (N, n+1)
        v = c[:, -1].copy()
        d = np.zeros_like(v)
        for i in range(self.n - 1, -1, -1):
            d = d * u + v
            v = v * u + c[:, i]
        return v, d * self.scale


def _nodes01(m: int) -> np.ndarray:
    """m Chebyshev points in (0, 1), ascending."""
    return (1 - np.cos(np.pi * (np.arange(m) + 0.5) / m)) / 2


_P = np.polynomial.Polynomial


def _bubbles(n: int) -> list:
    """The free part of a piece: u (1-u) T_k(2u-1), k < n - 1 (zero at both ends)."""
    w = _P([0, 1]) * _P([1, -1])
    return [w * np.polynomial.Chebyshev.basis(k, domain=[0, 1]).convert(kind=_P) for k in range(n - 1)]


def _piece(n: int, c0: float, F1: float, u, data) -> np.ndarray:
    """Monomial coefficients in u of one piece of degree n: V(0) = c0 exactly, V(1) = F1, and
    u (1-u) Q(u) fitted by least squares to ``data`` at the points ``u``."""
    base = _P([c0, F1 - c0])
    bs = _bubbles(n)
    poly = base
    if bs:
        q, *_ = np.linalg.lstsq(np.column_stack([b(u) for b in bs]), np.asarray(data, float) - base(u), rcond=None)
        for qk, b in zip(q, bs):
            poly = poly + qk * b
    c = np.zeros(n + 1)
    c[: len(poly.coef)] = poly.coef[: n + 1]
    c[0] = c0
    return c


def _horner_real(row, u, ft):
    """The value of one piece in the real type ``ft``, exactly as the emitted C computes it."""
    u = ft(u)
    n = len(row) - 1
    v = ft(row[n])
    for i in range(n - 1, -1, -1):
        v = ft(v * u + ft(row[i]))
    return v


def _samples(K: int, n: int, a: float, b: float, fld: str, values):
    """Knot values and interior data (Chebyshev points) of every piece, from ``values(pressures)``."""
    h = (b - a) / K
    u = _nodes01(n + 3)
    knots = a + np.arange(K + 1) * h
    inner = np.concatenate([a + (j + u) * h for j in range(K)])
    r = values(np.concatenate([knots, inner]))
    F = np.asarray(r[fld][: K + 1], float)
    data = np.asarray(r[fld][K + 1:], float).reshape(K, len(u))
    return u, F, data


def _fit_pieces(K: int, n: int, a: float, b: float, fld: str, values, real: str | None = None,
                start: float | None = None) -> list[np.ndarray]:
    """Monomial coefficients (in u in [0, 1)) per piece.

    ``real`` None: in double, neighbours sharing the reference's value at each knot (for choosing K
    and n).  ``real`` "float" / "double": rounded to the real type piece by piece from the first,
    each starting exactly where the previous one ends in the emitted arithmetic (see the module's
    doc).  ``start``: the first piece's value (default: the reference at a).
    """
    u, F, data = _samples(K, n, a, b, fld, values)
    ft = {"float": np.float32, "double": np.float64}.get(real)
    c0 = F[0] if start is None else start
    if ft is not None:
        c0 = float(ft(c0))
    out = []
    for j in range(K):
        c = _piece(n, c0, F[j + 1], u, data[j])
        if ft is None:
            out.append(c)
            c0 = F[j + 1]
            continue
        row = np.array([float(ft(x)) for x in c])
        row[0] = c0
        out.append(row)
        c0 = float(_horner_real(row, 1.0, ft))
    return out


def _errors(cs, K, n, a, b, fld, dense, ref) -> float:
    """The fit's own normalized error on the dense grid."""
    h = (b - a) / K
    y = (dense - a) / h
    k = np.clip(y.astype(int), 0, K - 1)
    u = y - k
    C = np.array(cs)[k]
    val = C[:, n].copy()
    for i in range(n - 1, -1, -1):
        val = val * u + C[:, i]
    return reference.normalized_error(val, ref[fld])


def _cost(K: int, n: int, deriv: bool) -> float:
    steps = (2 * n - 1) if deriv else n
    return steps * (COST["mul"] + COST["add"]) + (n + 1) * COST["lpm"]


def plan(scene: Scene, model: Model) -> list[tuple[str, str | None]]:
    """The fields the contact stage fits, each on its own: the scene's, and dl for the inverse's search."""
    want = list(scene.outputs.fields)
    if scene.outputs.inverse and "dl" not in want:
        want.append("dl")
    return [(f, None) for f in ("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp") if f in want]


def interval(scene: Scene, model: Model) -> tuple[float, float]:
    """The contact stage's interval: from P_C as the C has it (P_c rounded up to the real type: the
    first piece starts at u = 0 exactly there) or p_min, to p_max."""
    c = model.const
    real = scene.target.real
    pc = float(round_up(c.P_c, np.float32)) if real == "float" else c.P_c
    lo = float(np.float32(scene.range.p_min)) if real == "float" else scene.range.p_min
    return max(pc, lo), scene.range.p_max


def fit_scene(scene: Scene, model: Model, budget: float | None = None,
              start: dict | None = None) -> list[PiecewiseFit]:
    """Choose K, n per field and fit the coefficients from the mpmath reference.

    ``start``: per field, the value its first piece starts from
    (:func:`mpam_codegen.check.accuracy.contact_start`); default the reference at P_C.
    """
    a, b = interval(scene, model)
    if not (model.has_contact and b > a):
        return []
    budget = (scene.target.max_error if budget is None else budget) * SAFETY
    real_bytes = 4 if scene.target.real == "float" else 8
    dense = np.linspace(a, b, 20001)
    ref_dense = model.forward(dense)
    fits = []
    for fld, _ in plan(scene, model):
        best = None
        for n in N_CHOICES:
            for K in K_CHOICES:
                if K * (n + 1) * real_bytes > MAX_TABLE_BYTES:
                    break
                if best is not None and _cost(K, n, False) >= best[0]:
                    continue
                cs = _fit_pieces(K, n, a, b, fld, model.forward)
                if _errors(cs, K, n, a, b, fld, dense, ref_dense) <= budget:
                    best = (_cost(K, n, False), K, n)
                    break
        if best is None:
            raise ValueError(
                f"{scene.source}: [target] max_error = {scene.target.max_error:g} is out of reach for the surrogate "
                f"tier's {fld}: no K <= {K_CHOICES[-1]} pieces of degree n <= {N_CHOICES[-1]} within "
                f"{MAX_TABLE_BYTES} bytes of table meets it; use tier = \"newton\"")
        _, K, n = best
        # final coefficients from the high-precision reference, rounded piece by piece
        cs = _fit_pieces(K, n, a, b, fld, lambda ps: reference.forward(model.act, ps), scene.target.real,
                         (start or {}).get(fld))
        fits.append(PiecewiseFit(fld, None, K, n, a, b, tuple(tuple(float(x) for x in row) for row in cs)))
    return fits


def fit_through_derivative(scene: Scene, model: Model, budget: float | None = None) -> PiecewiseFit | None:
    """dl on the contact stage as K uniform pieces of degree n fitted through ddl_dp: each piece is the
    integral of a Chebyshev fit of ddl_dp, pinned to dl at its midpoint, so that the piece's derivative
    is the Jacobian's ddl_dp to the same budget.

    The fixed-point end-effector (tiers/effector_rt.py) evaluates dl and ddl_dp from one table this way
    (one Horner scheme gives both).  The actuator's own surrogate fits dl and ddl_dp as separate tables
    whose pieces meet exactly at every knot (this module's doc): there the derivative of the dl table is
    not a Jacobian to max_error.  The pieces here meet within the budget, not exactly; the end-effector
    has no per-float monotonicity contract (docs/verify.md).  None without a contact stage.
    """
    a, b = interval(scene, model)
    if not (model.has_contact and b > a):
        return None
    budget = (scene.target.max_error if budget is None else budget) * SAFETY
    real_bytes = 4 if scene.target.real == "float" else 8
    dense = np.linspace(a, b, 20001)
    ref = model.forward(dense)

    def pieces(K, n, values):
        h = (b - a) / K
        xs = np.cos(np.pi * (np.arange(n) + 0.5) / n)[::-1]
        ps = np.concatenate([a + (j + (xs + 1) / 2) * h for j in range(K)] + [a + (np.arange(K) + 0.5) * h])
        r = values(ps)
        dv = np.asarray(r["ddl_dp"][: K * n], float).reshape(K, n)
        mids = np.asarray(r["dl"][K * n:], float)
        out = []
        for j in range(K):
            cv = cheb.chebint(cheb.chebfit(xs, dv[j] * h / 2, n - 1))
            cv[0] += mids[j] - cheb.chebval(0.0, cv)
            out.append(cv)
        return out

    def error(cs, K):
        h = (b - a) / K
        y = (dense - a) / h
        k = np.clip(y.astype(int), 0, K - 1)
        u = 2 * (y - k) - 1
        val, der = np.empty_like(dense), np.empty_like(dense)
        for j in range(K):
            sel = k == j
            val[sel] = cheb.chebval(u[sel], cs[j])
            der[sel] = cheb.chebval(u[sel], cheb.chebder(cs[j])) * 2 / h
        return max(reference.normalized_error(val, ref["dl"]), reference.normalized_error(der, ref["ddl_dp"]))

    best = None
    for n in N_CHOICES:
        for K in K_CHOICES:
            if K * (n + 1) * real_bytes > MAX_TABLE_BYTES:
                break
            if best is not None and _cost(K, n, True) >= best[0]:
                continue
            if error(pieces(K, n, model.forward), K) <= budget:
                best = (_cost(K, n, True), K, n)
                break
    if best is None:
        raise ValueError(
            f"{scene.source}: [target] max_error = {scene.target.max_error:g} is out of reach for the fixed-point "
            f"end-effector's dl + ddl_dp: no K <= {K_CHOICES[-1]} pieces of degree n <= {N_CHOICES[-1]}")
    _, K, n = best
    cs = pieces(K, n, lambda ps: reference.forward(model.act, ps))
    mono = []
    for cv in cs:
        # Chebyshev in t in [-1, 1] -> monomials in x = (t + 1) / 2 in [0, 1)
        pm = np.polynomial.Polynomial(cheb.cheb2poly(cv))(np.polynomial.Polynomial([-1.0, 2.0])).coef
        pm = np.concatenate([pm, np.zeros(n + 1 - len(pm))])
        mono.append(tuple(float(x) for x in pm))
    return PiecewiseFit("dl", "ddl_dp", K, n, a, b, tuple(mono))


class SurrogateTier(Tier):
    """The ``surrogate`` tier's data: stage 0 and the inverse as CasADi functions, stage 1 as ``s1_fits``."""

    def describe(self) -> str:
        pieces = ", ".join(f"{f.field} {f.K} pieces x degree {f.n}" for f in self.s1_fits or [])
        return f"{self.name} (contact stage: {pieces}; coefficients in program memory on the AVR)"


def surrogate_tier(scene: Scene, model: Model, start: dict | None = None) -> Tier:
    """Stage 0 closed form, stage 1 piecewise polynomials (this module), inverse explicit."""
    base = newton_tier(scene, model, iters=0) if model.has_contact else None
    s0 = _stage0_fun(model, scene.name, scene.outputs.fields, scene.target.real, stage0_top(scene, model))
    fits = fit_scene(scene, model, start=start)
    info = {"pieces": {f.field: (f.K, f.n) for f in fits}}
    return SurrogateTier("surrogate", scene.outputs.fields, s0, None, base.inv1 if base else None, info, fits)


# ============================================================================ inverse surrogate
def _cheb_pieces(K: int, n: int, a: float, b: float, fld: str, values) -> list[np.ndarray]:
    """Chebyshev coefficients (in u in [-1, 1]) per piece, each interpolating ``values`` at the
    piece's n + 1 Chebyshev points (the end-effector's inverse surrogate p(dl), tiers/effector_rt.py:
    its pieces need not meet exactly; the effector's round trip is what the build measures)."""
    h = (b - a) / K
    xs = np.cos(np.pi * (np.arange(n + 1) + 0.5) / (n + 1))[::-1]
    f = values(np.concatenate([a + (j + (xs + 1) / 2) * h for j in range(K)]))[fld].reshape(K, n + 1)
    return [cheb.chebfit(xs, f[j], n) for j in range(K)]


def _inv_cost(K: int, n: int) -> float:
    return n * (COST["mul"] + COST["add"]) + (n + 1) * COST["lpm"]


def fit_inverse(scene: Scene, model: Model, budget: float | None = None) -> PiecewiseFit | None:
    """p(dl) on the contact branch as K uniform pieces in dl of degree n (field "p", the interval
    [dl(p_max), dl(max(P_c, p_min))]), the cheapest (K, n) by the cost estimate whose round trip
    |dl(p_fit(dl)) - dl| stays within SAFETY * max_error of max |dl| on a dense grid (double model).

    The branch is monotone (MODEL.md section 5), so p(dl) is smooth there; the data are the explicit
    inverse (dl -> beta -> P_i, exact in double).  None when the range never reaches contact.
    """
    c = model.const
    a_p = max(c.P_c, scene.range.p_min)
    b_p = scene.range.p_max
    if not (model.has_contact and b_p > a_p):
        return None
    d = model.forward(np.array([a_p, b_p]))["dl"]
    lo, hi = float(min(d)), float(max(d))
    budget = (scene.target.max_error if budget is None else budget) * SAFETY
    scale = float(np.max(np.abs(model.forward(np.linspace(scene.range.p_min, b_p, 201))["dl"])))
    dense = np.linspace(lo, hi, 20001)

    def p_of(dls):
        p = model.inverse(np.asarray(dls, float))
        p = np.where(np.isfinite(p), p, a_p)
        return {"p": np.clip(p, a_p, b_p)}

    real_bytes = 4 if scene.target.real == "float" else 8
    best = None
    for n in N_CHOICES:
        for K in K_CHOICES:
            if K * (n + 1) * real_bytes > MAX_TABLE_BYTES:
                break
            if best is not None and _inv_cost(K, n) >= best[0]:
                continue
            cs = _cheb_pieces(K, n, lo, hi, "p", p_of)
            h = (hi - lo) / K
            y = (dense - lo) / h
            k = np.clip(y.astype(int), 0, K - 1)
            u = 2 * (y - k) - 1
            pf = np.empty_like(dense)
            for j in range(K):
                sel = k == j
                pf[sel] = cheb.chebval(u[sel], cs[j])
            back = model.forward(np.clip(pf, a_p, b_p))["dl"]
            if float(np.max(np.abs(back - dense))) / scale <= budget:
                best = (_inv_cost(K, n), K, n, cs)
                break
    if best is None:
        raise ValueError(f"{scene.source}: [target] max_error = {scene.target.max_error:g} is out of reach for the "
                         f"inverse surrogate p(dl): no K <= {K_CHOICES[-1]} pieces of degree n <= {N_CHOICES[-1]}")
    _, K, n, cs = best
    mono = []
    for cv in cs:
        pm = np.polynomial.Polynomial(cheb.cheb2poly(cv))(np.polynomial.Polynomial([-1.0, 2.0])).coef
        pm = np.concatenate([pm, np.zeros(n + 1 - len(pm))])
        mono.append(tuple(float(x) for x in pm))
    return PiecewiseFit("p", None, K, n, lo, hi, tuple(mono))
