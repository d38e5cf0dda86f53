"""The end-effector in real time on an 8-bit MCU: fits and fixed-point programs (docs/effector.md).

A float effector scene whose actuators use the ``surrogate`` tier is generated as
fixed-point code (:mod:`mpam_codegen.tiers.fixpoint`): float in, float out, int32 inside.

Forward.  Each MPAM's dl (and ddl_dp) is its surrogate's piecewise polynomial,
evaluated in fixed point from the same coefficients (the piece index is the top
byte of one multiplication, no float-to-int conversion); stage 0 is dl = l0 eps0 p.
The kinematics uses, with c = (cx, cy) = -(2/3) sum_j l_j (cos phi_j, sin phi_j)
for phases 120 degrees apart (the general M for others) and w = c / d, u = |w|^2,

    x = s H(u) w_x,   y = s H(u) w_y,   z = s S(u),
    H(u) = (1 - cos sqrt u) / u,   S(u) = sin sqrt u / sqrt u,

with H and S replaced by polynomials fitted over the scene's [0, u_max] at build time
(:func:`kinematic_fits`, the degree the smallest whose tip and Jacobian errors stay
within an eighth of max_error).  No division, no trigonometric call, no square root.
The Jacobian is the chain rule written out (g_j = M1j w_x + M2j w_y, ...), the
products shared between the columns.

Inverse.  The constant-curvature arc through the target without atan2:
psi / sin psi as a polynomial g(v) in v = 1 - cos psi = 1 - z / |t| (:func:`arc_fit`),
s = |t| g, w = 2 g (x, y) / |t|, then l_j = s - d (w . e_j): one square root and one
reciprocal (float).  The target is reachable when the three dl lie in their boxes
(within REACH tolerance); each dl becomes a pressure through the MPAM's inverse
surrogate p(dl) (:func:`mpam_codegen.tiers.surrogate.fit_inverse`), in fixed point.
An unreachable target starts a bounded projected Newton iteration on |tip(dl) - t|^2
(exact Hessian, in (s, w) and mapped to dl) from the better of the clamped closed
form and the nearest of the box's eight corners (whose tips are constants).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial import chebyshev as cheb

from mpam_codegen.physics import effector as ef
from mpam_codegen.tiers import fixpoint as fx
from mpam_codegen.tiers.surrogate import PiecewiseFit, fit_through_derivative

#: fraction of max_error each fit (kinematics, arc) may use
FIT_SHARE = 0.125
#: u and v ranges are widened by this factor before fitting (the bound is the box's, rounded)
RANGE_MARGIN = 1.02
MAX_DEGREE = 16


# ============================================================================ exact functions
def _series(u: np.ndarray, off: int, deriv: int = 0, terms: int = 40) -> np.ndarray:
    """d^deriv/du^deriv of sum (-u)^k / (2k + off)!  (off 2: H, off 1: S), in double."""
    u = np.asarray(u, float)
    out = np.zeros_like(u)
    for k in range(deriv, terms):
        c = (-1) ** k / math.factorial(2 * k + off) * math.perm(k, deriv)
        out = out + c * u ** (k - deriv)
    return out


def H_exact(u, deriv: int = 0):
    return _series(u, 2, deriv)


def S_exact(u, deriv: int = 0):
    return _series(u, 1, deriv)


def _cheb_monomials(f, lo: float, hi: float, n: int) -> np.ndarray:
    """Monomial coefficients (in the variable itself, low order first) of the degree-n Chebyshev
    interpolant of f on [lo, hi]."""
    xs = np.cos(np.pi * (np.arange(n + 1) + 0.5) / (n + 1))
    ts = lo + (xs + 1) * (hi - lo) / 2
    c = cheb.chebfit(xs, f(ts), n)
    # t in [-1, 1] -> the variable: t = (2 v - lo - hi) / (hi - lo)
    p = np.polynomial.Polynomial(cheb.cheb2poly(c))
    q = p(np.polynomial.Polynomial([-(lo + hi) / (hi - lo), 2.0 / (hi - lo)]))
    coef = np.zeros(n + 1)
    coef[: len(q.coef)] = q.coef
    return coef


#: a fit is evaluated in x = 2 v / hi - 1 (on [-1, 1]) instead of v when its monomials in v would cancel
#: by more than this factor (high degrees over a wide range)
CANCEL_MAX = 16.0


def _fit_in(f, hi: float, n: int) -> tuple[np.ndarray, bool]:
    """Degree-n Chebyshev fit of f on [0, hi]: (monomial coefficients, normalized), the variable v or,
    when its monomials would cancel, x = 2 v / hi - 1."""
    c = _cheb_monomials(f, 0.0, hi, n)
    vs = np.linspace(0.0, hi, 257)
    peak = max(float(np.max(np.abs(_polyval(c, vs)))), 1e-300)
    if sum(abs(a) * hi ** k for k, a in enumerate(c)) <= CANCEL_MAX * peak:
        return c, False
    return _cheb_monomials(lambda x: f((x + 1) * hi / 2), -1.0, 1.0, n), True


def _polyval(c, x):
    acc = np.zeros_like(np.asarray(x, float)) + c[-1]
    for a in c[-2::-1]:
        acc = acc * x + a
    return acc


def _dcoef(c) -> np.ndarray:
    return np.array([k * c[k] for k in range(1, len(c))]) if len(c) > 1 else np.zeros(1)


# ============================================================================ kinematics fits
@dataclass(frozen=True)
class KinFits:
    """H(u), S(u) as polynomials on [0, u_hi] (monomials, low order first) in u or, when ``norm``, in
    x = 2 u / u_hi - 1."""

    u_hi: float
    h: tuple[float, ...]
    s: tuple[float, ...]
    errors: dict = field(default_factory=dict)  # the fits' own tip / J errors (double), normalized
    norm: bool = False

    @property
    def dxdu(self) -> float:
        return 2.0 / self.u_hi if self.norm else 1.0

    def _d(self, c, order):
        for _ in range(order):
            c = _dcoef(c) * self.dxdu
        return tuple(float(x) for x in c)

    @property
    def dh(self):
        return self._d(self.h, 1)

    @property
    def ds(self):
        return self._d(self.s, 1)

    @property
    def d2h(self):
        return self._d(self.h, 2)

    @property
    def d2s(self):
        return self._d(self.s, 2)

    def x_of(self, u):
        return 2.0 * u / self.u_hi - 1.0 if self.norm else u

    def var(self, prog: fx.Program, u: fx.Node, low=False) -> fx.Node:
        """The polynomials' variable as a node of prog."""
        if not self.norm:
            return u
        return prog.add(prog.mulc(u, 2.0 / self.u_hi, low), prog.const(-1.0), clip=(-1.0 - 1e-6, 1.0 + 1e-6))

    def describe(self) -> str:
        var = f"x = 2 u / {self.u_hi:.4g} - 1" if self.norm else "u = theta^2"
        return (f"polynomials in {var} on u in [0, {self.u_hi:.4g}]: H of degree {len(self.h) - 1}, "
                f"S of degree {len(self.s) - 1} (Chebyshev fits)")


def _box_samples(m: ef.EffectorModel, n: int = 11) -> np.ndarray:
    axes = [np.linspace(m.dl_lo[j], m.dl_hi[j], n) for j in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _q_of_dl(m: ef.EffectorModel, dl: np.ndarray) -> np.ndarray:
    g = m.geo
    M, c0 = np.array(g.M), np.array(g.c0)
    return c0[None, :] + dl @ M.T


def _tip_K(m: ef.EffectorModel, dl: np.ndarray, H, S, dH, dS):
    """Tip (N, 3) and K = d tip / d dl (N, 3, 3) with the given H, S functions of u."""
    q = _q_of_dl(m, dl)
    s, wx, wy = q[:, 0], q[:, 1], q[:, 2]
    u = wx * wx + wy * wy
    h, sv, hp, sp = H(u), S(u), dH(u), dS(u)
    tip = np.stack([s * h * wx, s * h * wy, s * sv], axis=1)
    D = np.empty((len(dl), 3, 3))
    D[:, 0] = np.stack([h * wx, s * (h + 2 * hp * wx * wx), s * 2 * hp * wx * wy], axis=1)
    D[:, 1] = np.stack([h * wy, s * 2 * hp * wx * wy, s * (h + 2 * hp * wy * wy)], axis=1)
    D[:, 2] = np.stack([sv, s * 2 * sp * wx, s * 2 * sp * wy], axis=1)
    K = D @ np.array(m.geo.M)
    return tip, K


def kinematic_fits(m: ef.EffectorModel, max_error: float) -> KinFits:
    """The lowest degrees of H and S whose tip (by D) and K (by max |K|) errors over the box
    stay within FIT_SHARE * max_error (double, against the exact series)."""
    u_hi = (m.theta_max * RANGE_MARGIN) ** 2 + 1e-12
    dl = _box_samples(m)
    ex_tip, ex_K = _tip_K(m, dl, H_exact, S_exact, lambda u: H_exact(u, 1), lambda u: S_exact(u, 1))
    rest = _tip_K(m, np.array([m.dl_hi]), H_exact, S_exact, lambda u: H_exact(u, 1),
                  lambda u: S_exact(u, 1))[0][0]
    D = max(float(np.max(np.linalg.norm(ex_tip - rest, axis=1))), 1e-30)
    Kmax = float(np.max(np.abs(ex_K)))
    tol = FIT_SHARE * max_error

    def errs(h, s, norm):
        k = KinFits(u_hi, tuple(h), tuple(s), {}, norm)
        tip, K = _tip_K(m, dl, lambda u: _polyval(h, k.x_of(u)), lambda u: _polyval(s, k.x_of(u)),
                        lambda u: _polyval(np.array(k.dh), k.x_of(u)), lambda u: _polyval(np.array(k.ds), k.x_of(u)))
        return (float(np.max(np.abs(tip - ex_tip))) / D, float(np.max(np.abs(K - ex_K))) / Kmax)

    # one variable for both (u or the normalized x): the one the higher-degree reference fits want
    norm = _fit_in(H_exact, u_hi, MAX_DEGREE)[1] or _fit_in(S_exact, u_hi, MAX_DEGREE)[1]

    def fit(f, n):
        if norm:
            return _cheb_monomials(lambda x: f((x + 1) * u_hi / 2), -1.0, 1.0, n)
        return _cheb_monomials(f, 0.0, u_hi, n)

    chosen = {}
    for key, f in (("h", H_exact), ("s", S_exact)):
        for n in range(1, MAX_DEGREE + 1):
            c = fit(f, n)
            h = c if key == "h" else fit(H_exact, MAX_DEGREE)
            s = c if key == "s" else fit(S_exact, MAX_DEGREE)
            et, eK = errs(h, s, norm)
            if et <= tol and eK <= tol:
                chosen[key] = c
                break
        else:
            raise ValueError(f"{m.eff.source}: the kinematics fit of {key.upper()}(u) on [0, {u_hi:.4g}] needs "
                             f"more than degree {MAX_DEGREE} for max_error = {max_error:g}")
    et, eK = errs(chosen["h"], chosen["s"], norm)
    return KinFits(u_hi, tuple(float(x) for x in chosen["h"]), tuple(float(x) for x in chosen["s"]),
                   {"tip": et, "K": eK}, norm)


# ============================================================================ arc fit (inverse)
def g_exact(v):
    """psi / sin psi as a function of v = 1 - cos psi (the series near 0)."""
    v = np.asarray(v, float)
    with np.errstate(invalid="ignore", divide="ignore"):
        psi = np.arccos(np.clip(1 - v, -1, 1))
        r = psi / np.sqrt(np.maximum(v * (2 - v), 1e-300))
    small = v < 1e-4
    r = np.where(small, 1 + v / 3 + 2 * v * v / 15, r)  # psi/sin psi = 1 + v/3 + 2v^2/15 + ...
    return r


@dataclass(frozen=True)
class ArcFit:
    """g(v) = psi / sin psi, v = 1 - cos psi on [0, v_hi] (monomials in v, or when ``norm`` in
    x = 2 v / v_hi - 1)."""

    v_hi: float
    psi_hi: float
    g: tuple[float, ...]
    error: float
    norm: bool = False

    def var(self, prog: fx.Program, v: fx.Node) -> fx.Node:
        if not self.norm:
            return v
        return prog.add(prog.mulc(v, 2.0 / self.v_hi), prog.const(-1.0), clip=(-1.0 - 1e-5, 1.0 + 1e-5))

    def describe(self) -> str:
        var = f"x = 2 v / {self.v_hi:.4g} - 1" if self.norm else "v = 1 - cos psi"
        return f"psi / sin psi as a polynomial of degree {len(self.g) - 1} in {var} (v in [0, {self.v_hi:.4g}])"


def arc_fit(m: ef.EffectorModel, max_error: float) -> ArcFit:
    """Covers twice the largest reachable half angle (the unreachable targets' step towards the arc
    uses it too), at most 0.9 pi; relative error within FIT_SHARE * max_error * D / l_max."""
    psi_hi = min(m.theta_max * RANGE_MARGIN, 0.9 * math.pi)
    v_hi = 1 - math.cos(psi_hi)
    ext = ef.workspace_extent(m)
    tol = FIT_SHARE * max_error * ext["displacement_max"] / (4 * m.l_max)
    v = np.linspace(0, v_hi, 4001)
    ref = g_exact(v)
    for n in range(1, MAX_DEGREE + 1):
        c, norm = _fit_in(g_exact, v_hi, n)
        x = 2 * v / v_hi - 1 if norm else v
        e = float(np.max(np.abs(_polyval(c, x) - ref) / ref))
        if e <= tol:
            return ArcFit(v_hi, psi_hi, tuple(float(x_) for x_ in c), e, norm)
    raise ValueError(f"{m.eff.source}: the inverse's arc fit needs more than degree {MAX_DEGREE}")


# ============================================================================ programs
@dataclass
class PieceIndex:
    """Integer constants of a uniform piece index: y = mulhi(x_raw - a_raw, s_raw), k = y >> f."""

    a_raw: int
    s_raw: int
    f: int
    K: int

    def split(self, x_raw: np.ndarray):
        y = fx.mulhi(np.asarray(x_raw, np.int64) - self.a_raw, np.full(np.shape(x_raw), self.s_raw, np.int64))
        y = np.maximum(y, 0)
        k = y >> self.f
        u = (y & ((1 << self.f) - 1)) << (31 - self.f)
        over = k >= self.K
        k = np.where(over, self.K - 1, k)
        u = np.where(over, 2 ** 31 - 1, u)
        return k, u


def piece_index(a: float, b: float, K: int, e_x: int) -> PieceIndex:
    """y = (x - a) K / (b - a) with f fraction bits, from x's raw at exponent e_x."""
    scale = K / (b - a)
    f = 30 - max(1, math.ceil(math.log2(K + 1)))
    # s_raw = scale 2^(f + e_x + 32) must stay below 2^31
    while f > 8 and scale * 2.0 ** (f + e_x + 32) >= 2 ** 31 - 1:
        f -= 1
    s_raw = int(round(scale * 2.0 ** (f + e_x + 32)))
    a_raw = int(math.floor(a / 2.0 ** e_x))
    return PieceIndex(a_raw, s_raw, f, K)


@dataclass
class ActuatorRt:
    """One distinct MPAM's fixed-point forward (and inverse) data."""

    k: int  # index of the distinct actuator
    e_p: int  # exponent of the pressure raw
    pc_raw: int  # stage 1 iff p_raw >= pc_raw
    fit: PiecewiseFit
    index: PieceIndex
    col_e: tuple[int, ...]  # exponent of each coefficient column
    table: np.ndarray  # (K, n + 1) int64 raws
    s1: fx.Program
    s0: fx.Program
    e_dl: int
    e_ddl: int | None
    dl_lo: float
    dl_hi: float
    ddl_lo: float = 0.0
    ddl_hi: float = 0.0
    # inverse (p of dl)
    inv: "ActuatorInvRt | None" = None


@dataclass
class ActuatorInvRt:
    fit: PiecewiseFit  # field "p", over dl
    index: PieceIndex
    col_e: tuple[int, ...]
    table: np.ndarray
    s1: fx.Program  # (u, c_i) -> p raw
    s0_lo_raw: int  # stage 0 iff s0_lo_raw <= dl_raw <= s0_hi_raw: p = dl k_inv
    s0_hi_raw: int
    s0: fx.Program | None  # dl -> p raw (None: nu = 0.5, p = p_lo)
    e_pout: int
    p_lo: float  # the stage-1 clamp interval
    p_hi: float
    p0_hi: float  # stage 0 clamp: [p_min, min(P_c, p_max)]
    p_min: float


def _table(fit: PiecewiseFit) -> tuple[tuple[int, ...], np.ndarray]:
    c = np.array(fit.coef, float)  # (K, n + 1)
    col_e = tuple(fx.exponent_for(max(float(np.max(np.abs(c[:, i]))), 1e-300)) for i in range(c.shape[1]))
    raw = np.stack([np.round(c[:, i] / 2.0 ** col_e[i]) for i in range(c.shape[1])], axis=1).astype(np.int64)
    return col_e, raw


def _horner_inputs(prog: fx.Program, col_e, raw) -> list[fx.Node]:
    cols = []
    for i, e in enumerate(col_e):
        vals = raw[:, i] * 2.0 ** e
        cols.append(prog.input(f"c{i}", float(vals.min()), float(vals.max()), e))
    return cols


def _horner(prog: fx.Program, u: fx.Node, cols: list[fx.Node], deriv: bool, low=False):
    """value (and d value / du) of sum c_i u^i, the template's joint scheme."""
    n = len(cols) - 1
    v = cols[n]
    d = None
    if deriv and n >= 1:
        d = v
        v = prog.add(prog.mul(v, u, low), cols[n - 1])
        for i in range(n - 2, -1, -1):
            d = prog.add(prog.mul(d, u, low), v)
            v = prog.add(prog.mul(v, u, low), cols[i])
    else:
        for i in range(n - 1, -1, -1):
            v = prog.add(prog.mul(v, u, low), cols[i])
    return v, d


def actuator_rt(k: int, model, fit: PiecewiseFit, p_min: float, p_max: float, jacobian: bool) -> ActuatorRt:
    """The fixed-point forward of one MPAM from its surrogate fit of dl (and ddl_dp)."""
    e_p = fx.exponent_for(max(abs(p_min), abs(p_max)))
    pc_float = float(np.float32(fit.a))
    if pc_float < fit.a:
        pc_float = float(np.nextafter(np.float32(fit.a), np.float32(np.inf)))
    pc_raw = int(math.ceil(pc_float / 2.0 ** e_p))
    index = piece_index(fit.a, fit.b, fit.K, e_p)
    col_e, table = _table(fit)
    # stage 1
    s1 = fx.Program("s1")
    u = s1.input("u", 0.0, 1.0, -31)
    cols = _horner_inputs(s1, col_e, table)
    v, d = _horner(s1, u, cols, deriv=jacobian)
    ddl = s1.mulc(d, fit.scale) if jacobian else None
    # stage 0: dl = l0 eps0 p
    s0 = fx.Program("s0")
    c = model.const
    k0 = model.act.l0 * c.eps0
    p0hi = min(fit.a, p_max)
    pr = s0.input("p", p_min, p0hi, e_p)
    dl0 = s0.mulc(pr, k0)
    ddl0 = s0.const(k0) if jacobian else None
    r = model.forward(np.array([p_min, fit.a, p_max]))
    dl_lo = float(min(r["dl"].min(), dl0.lo))
    dl_hi = float(max(r["dl"].max(), dl0.hi))
    # two bits of headroom: the kinematics' linear forms (2 dl1 - dl2 - dl3, ...) are then exact
    e_dl = max(v.e, dl0.e, fx.exponent_for(max(abs(dl_lo), abs(dl_hi))))
    s1.output("dl", v, "raw", e_dl)
    s0.output("dl", dl0, "raw", e_dl)
    e_ddl = None
    ddl_lo = ddl_hi = 0.0
    if jacobian:
        ddl_lo, ddl_hi = min(ddl.lo, ddl0.lo), max(ddl.hi, ddl0.hi)
        e_ddl = max(ddl.e, ddl0.e if ddl0.kind != "zero" else -200, fx.exponent_for(max(abs(ddl_lo), abs(ddl_hi))))
        s1.output("ddl", ddl, "raw", e_ddl)
        s0.output("ddl", ddl0, "raw", e_ddl)
    return ActuatorRt(k, e_p, pc_raw, fit, index, col_e, table, s1, s0, e_dl, e_ddl, dl_lo, dl_hi, ddl_lo, ddl_hi)


def actuator_inverse_rt(model, fit: PiecewiseFit, e_dl: int, p_min: float, p_max: float,
                        s0_lo: float, s0_hi: float) -> ActuatorInvRt:
    """p(dl) in fixed point: stage 0 p = dl / (l0 eps0) on [s0_lo, s0_hi], else the fit."""
    index = piece_index(fit.a, fit.b, fit.K, e_dl)
    col_e, table = _table(fit)
    s1 = fx.Program("inv_s1")
    u = s1.input("u", 0.0, 1.0, -31)
    cols = _horner_inputs(s1, col_e, table)
    v, _ = _horner(s1, u, cols, deriv=False)
    c = model.const
    k0 = model.act.l0 * c.eps0
    p0_hi = min(c.P_c, p_max)
    s0 = None
    e_out = max(v.e, fx.exponent_for(max(abs(p_min), abs(p_max))))
    if k0 > 0:
        s0 = fx.Program("inv_s0")
        d = s0.input("dl", min(s0_lo, 0.0), s0_hi, e_dl)
        p0 = s0.mulc(d, 1.0 / k0)
        e_out = max(e_out, p0.e)
        s0.output("p", p0, "raw", e_out)
    s1.output("p", v, "raw", e_out)
    lo_raw = int(math.floor(s0_lo / 2.0 ** e_dl))
    hi_raw = int(math.floor(s0_hi / 2.0 ** e_dl))
    return ActuatorInvRt(fit, index, col_e, table, s1, lo_raw, hi_raw, s0, e_out, max(c.P_c, p_min), p_max,
                         p0_hi, p_min)


def _q_nodes(prog: fx.Program, m: ef.EffectorModel, dl):
    g = m.geo
    return [prog.lin([(g.M[i][j], dl[j]) for j in range(3)], g.c0[i]) for i in range(3)]


@dataclass
class KinematicsRt:
    prog: fx.Program
    jacobian: bool


def kinematics_rt(m: ef.EffectorModel, kf: KinFits, acts: list[ActuatorRt], jacobian: bool) -> KinematicsRt:
    """(dl_j, ddl_j raws) -> tip, J, dl (floats)."""
    g = m.geo
    prog = fx.Program("kin")
    dl, ddl = [], []
    for j in range(3):
        a = acts[m.index[j]]
        dl.append(prog.input(f"dl{j}", a.dl_lo, a.dl_hi, a.e_dl))
        if jacobian:
            ddl.append(prog.input(f"ddl{j}", a.ddl_lo, a.ddl_hi, a.e_ddl))
    # two bits of headroom: the linear forms (2 dl1 - dl2 - dl3, ...) are then exact, and equal
    # pressures give x = y = 0 exactly
    s, wx, wy = _q_nodes(prog, m, [prog.coarsen(d, 2) for d in dl])
    u = prog.add(prog.mul(wx, wx), prog.mul(wy, wy))
    u.hi = min(u.hi, kf.u_hi)  # the true range (the interval of wx^2 + wy^2 over the hexagon's bounding box is wider)
    xu = kf.var(prog, u)
    H = prog.poly(xu, kf.h)
    S = prog.poly(xu, kf.s)
    A = prog.mul(s, H)
    x, y, z = prog.mul(A, wx), prog.mul(A, wy), prog.mul(s, S)
    for name, node in (("x", x), ("y", y), ("z", z)):
        prog.output(name, node)
    if jacobian:
        M = dict(low=24)  # the Jacobian's products in 24 bits (its budget allows; docs/effector.md)
        Hp = prog.poly(xu, kf.dh, **M)
        Sp = prog.poly(xu, kf.ds, **M)
        B = prog.scale(prog.mul(s, Hp, **M), 1)
        C = prog.scale(prog.mul(s, Sp, **M), 1)
        for j in range(3):
            gj = prog.lin([(g.M[1][j], wx), (g.M[2][j], wy)], low=24)
            dA = prog.add(prog.mulc(H, g.M[0][j], **M), prog.mul(B, gj, **M))
            Kx = prog.add(prog.mul(dA, wx, **M), prog.mulc(A, g.M[1][j], **M))
            Ky = prog.add(prog.mul(dA, wy, **M), prog.mulc(A, g.M[2][j], **M))
            Kz = prog.add(prog.mulc(S, g.M[0][j], **M), prog.mul(C, gj, **M))
            for i, Kij in enumerate((Kx, Ky, Kz)):
                prog.output(f"J{i}{j}", prog.mul(Kij, ddl[j], **M))
    for j in range(3):
        prog.output(f"dl{j}", dl[j])
    return KinematicsRt(prog, jacobian)


# ============================================================================ inverse programs
#: trial evaluations the unreachable path may spend (docs/effector.md: from the clamped arc, with the parabola
#: line search and the secant step, 3 converge to within 1e-5 D of the nearest point on every target tried on
#: eff3 and on the unseen scene effu of tests/test_effector_rt.py)
NEWTON_EVALS = 3
#: the Hessian is evaluated at the first steps only (while fewer evaluations than this were spent); the
#: later steps reuse it
NEWTON_HESSIANS = 2
@dataclass
class InverseRt:
    """The inverse's programs and constants (docs/effector.md, "The inverse")."""

    e_t: int  # exponent of the target's raw
    tip_bound: float
    arc_a: fx.Program  # t -> n2
    n2_min: float
    arc_b: fx.Program  # t, n2 -> v, rn, inv
    v_max: float
    arc_c: fx.Program  # t, rn, inv, v -> dl (raw, e_dls)
    e_dls: int
    reach_dl: float  # a closed-form dl this far outside its box still counts as reached (m)
    corners: fx.Program  # t -> squared distance to each corner's tip (raw)
    corner_dl: np.ndarray  # (8, 3) the corners (dl)
    ntip: fx.Program  # dl, t -> aux raws, the residual's raws at one exponent
    ngrad: fx.Program  # aux -> g (3) raws and the intermediates nhess uses
    nhess: fx.Program  # aux, intermediates -> H (6) raws
    aux: tuple[str, ...]
    mid: tuple[str, ...]
    evals: int  # trial evaluations of the Newton iteration (line search included)
    span: tuple[float, ...]  # per MPAM, DL_MAX - DL_MIN: a step is clamped to it
    e_dl: int = 0  # exponent of the inverse's dl raws (the box), all three MPAMs
    hessians: int = NEWTON_HESSIANS  # the Hessian is computed while fewer evaluations than this were spent


#: the aux values the Newton tip evaluation hands to its derivative evaluation
AUX = ("s", "wx", "wy", "u", "H", "S", "A", "ex", "ey", "ez")


def inverse_rt(m: ef.EffectorModel, kf: KinFits, af: ArcFit, e_dl: int, dl_lo, dl_hi, max_error: float,
               evals: int = NEWTON_EVALS) -> InverseRt:
    g = m.geo
    TB = m.tip_bound
    e_t = fx.exponent_for(TB)
    # ---- arc A: |t|^2
    pa = fx.Program("arc_a")
    t = [pa.input(c, -TB, TB, e_t) for c in ("tx", "ty", "tz")]
    rho2 = pa.add(pa.mul(t[0], t[0]), pa.mul(t[1], t[1]))
    n2 = pa.add(rho2, pa.mul(t[2], t[2]))
    pa.output("n2", n2, "raw")
    # every reachable tip is at least s_min sinc(psi_max) from the base; half of it is the guard
    s_min = min(g.l0[j] + dl_lo[j] for j in range(3)) - 0.0
    rn_min = 0.5 * max(s_min, 1e-6) * (math.sin(af.psi_hi) / af.psi_hi)
    n2_min = rn_min * rn_min
    # ---- arc B: rn, 1 / rn, v = 1 - z / rn
    pb = fx.Program("arc_b")
    t = [pb.input(c, -TB, TB, e_t) for c in ("tx", "ty", "tz")]
    n2i = pb.input("n2", n2_min, n2.hi, n2.e)
    rn = pb.sqrt(n2i)
    inv = pb.recip(rn, rn_min)
    c = pb.mul(t[2], inv)
    c.lo, c.hi = max(c.lo, -1.0 - 1e-6), min(c.hi, 1.0 + 1e-6)
    v = pb.sub(pb.const(1.0), c)
    for name, node in (("v", v), ("rn", rn), ("inv", inv)):
        pb.output(name, node, "raw")
    # ---- arc C: the arc's lengths
    pc = fx.Program("arc_c")
    t = [pc.input(c_, -TB, TB, e_t) for c_ in ("tx", "ty", "tz")]
    rni = pc.input("rn", rn.lo, rn.hi, rn.e)
    invi = pc.input("inv", inv.lo, inv.hi, inv.e)
    vi = pc.input("v", -1e-6, af.v_hi, v.e)
    gv = pc.poly(af.var(pc, vi), af.g)
    sv = pc.mul(rni, gv)
    k2 = pc.scale(pc.mul(gv, invi), 1)
    # |w| = 2 psi <= 2 psi_hi: the interval of k2 t overestimates it by |t| / rn_min
    wb = 2 * af.psi_hi * 1.001
    wx, wy = pc.mul(k2, t[0], clip=(-wb, wb)), pc.mul(k2, t[1], clip=(-wb, wb))
    dls = [pc.lin([(1.0, sv), (-g.d * g.cos[j], wx), (-g.d * g.sin[j], wy)], -g.l0[j]) for j in range(3)]
    e_dls = max(d.e for d in dls)
    for j in range(3):
        pc.output(f"dl{j}", dls[j], "raw", e_dls)
    # ---- corners
    corner_dl = np.array([[dl_hi[j] if k >> j & 1 else dl_lo[j] for j in range(3)] for k in range(8)])
    ctip, K = _tip_K(m, corner_dl, H_exact, S_exact, lambda u: H_exact(u, 1), lambda u: S_exact(u, 1))
    pk = fx.Program("corners")
    t = [pk.input(c_, -TB, TB, e_t) for c_ in ("tx", "ty", "tz")]
    d2 = []
    for k in range(8):
        ds = [pk.add(t[i], pk.const(-ctip[k, i])) for i in range(3)]
        d2.append(pk.sum(pk.mul(x, x, low=True) for x in ds))
    e_d2 = max(x.e for x in d2)
    for k in range(8):
        pk.output(f"d{k}", d2[k], "raw", e_d2)
    # ---- Newton: tip and residual, gradient; in 24 bits (the last step) and in 15 (the coarse ones)
    # M = Ds P: each row of M divided by its largest entry (a power of two times the rest)
    Mrows = {"s": g.M[0], "x": g.M[1], "y": g.M[2]}
    Ds, Prow = {}, {}
    for c_, row in Mrows.items():
        big = max(row, key=abs)
        Ds[c_] = big if big != 0 else 1.0
        Prow[c_] = [x / Ds[c_] for x in row]

    def tip_program(name, low):
        M = dict(low=low)
        pt = fx.Program(name)
        dl = [pt.input(f"dl{j}", dl_lo[j], dl_hi[j], e_dl) for j in range(3)]
        t = [pt.input(c_, -TB, TB, e_t) for c_ in ("tx", "ty", "tz")]
        s = pt.lin([(g.M[0][j], dl[j]) for j in range(3)], g.c0[0], low=low)
        wx = pt.lin([(g.M[1][j], dl[j]) for j in range(3)], g.c0[1], low=low)
        wy = pt.lin([(g.M[2][j], dl[j]) for j in range(3)], g.c0[2], low=low)
        u = pt.add(pt.mul(wx, wx, **M), pt.mul(wy, wy, **M))
        u.hi = min(u.hi, kf.u_hi)
        xu = kf.var(pt, u, low)
        H = pt.poly(xu, kf.h, **M)
        S = pt.poly(xu, kf.s, **M)
        A = pt.mul(s, H, **M)
        tip = [pt.mul(A, wx, **M), pt.mul(A, wy, **M), pt.mul(s, S, **M)]
        e = [pt.sub(tip[i], t[i]) for i in range(3)]
        vals = dict(zip(AUX, (s, wx, wy, u, H, S, A, e[0], e[1], e[2])))
        for name_ in AUX:
            pt.output(name_, vals[name_], "raw")
        e_e = max(x.e for x in e)
        for i, c_ in enumerate(("fx", "fy", "fz")):  # the residual at one exponent, for |e|^2
            pt.output(c_, e[i], "raw", e_e)
        return pt, vals

    def grad_program(name, vals, low):
        M = dict(low=low)
        pd = fx.Program(name)
        a = {n: pd.input(n, vals[n].lo, vals[n].hi, vals[n].e) for n in AUX}
        s, wx, wy, u, H, S, A = (a[k] for k in ("s", "wx", "wy", "u", "H", "S", "A"))
        ex, ey, ez = a["ex"], a["ey"], a["ez"]
        xu = kf.var(pd, u, low)
        Hp, Sp = pd.poly(xu, kf.dh, **M), pd.poly(xu, kf.ds, **M)
        ew = pd.add(pd.mul(wx, ex, **M), pd.mul(wy, ey, **M))
        beta = pd.add(pd.mul(Hp, ew, **M), pd.mul(Sp, ez, **M))
        b2 = pd.scale(beta, 1)
        gs = pd.add(pd.mul(H, ew, **M), pd.mul(S, ez, **M))
        Hex, Hey = pd.mul(H, ex, **M), pd.mul(H, ey, **M)
        gx = pd.mul(s, pd.add(Hex, pd.mul(wx, b2, **M)), **M)
        gy = pd.mul(s, pd.add(Hey, pd.mul(wy, b2, **M)), **M)
        gq = {"s": gs, "x": gx, "y": gy}
        gt = {c_: pd.mulc(gq[c_], Ds[c_], low=low) for c_ in "sxy"}
        gdl = [pd.lin([(Prow[c_][j], gt[c_]) for c_ in "sxy"], low=low) for j in range(3)]
        mid = {"Hp": Hp, "Sp": Sp, "ew": ew, "beta": beta, "Hex": Hex, "Hey": Hey}
        return pd, gdl, mid

    pt, vals = tip_program("ntip", 24)
    pd, gdl, mid = grad_program("ngrad", vals, 24)
    e_g = max(x.e for x in gdl)
    for j in range(3):
        pd.output(f"g{j}", gdl[j], "raw", e_g)
    for n_, node in mid.items():
        pd.output(n_, node, "raw")
    # Hessian (in dl), 15 bits
    L = dict(low=True)
    ph = fx.Program("nhess")
    a = {n: ph.input(n, vals[n].lo, vals[n].hi, vals[n].e) for n in AUX}
    b_ = {n: ph.input(n, node.lo, node.hi, node.e) for n, node in mid.items()}
    s, wx, wy, u, H, S = (a[k] for k in ("s", "wx", "wy", "u", "H", "S"))
    ex, ey, ez = a["ex"], a["ey"], a["ez"]
    Hp, Sp, ew, beta, Hex, Hey = (b_[k] for k in ("Hp", "Sp", "ew", "beta", "Hex", "Hey"))
    b2 = ph.scale(beta, 1)
    pd_ = ph
    xu = kf.var(pd_, u, True)
    Hpp, Spp = pd_.poly(xu, kf.d2h, **L), pd_.poly(xu, kf.d2s, **L)
    H2 = pd_.mul(H, H, **L)
    HHp = pd_.mul(H, Hp, **L)
    hss = pd_.add(pd_.mul(H2, u, **L), pd_.mul(S, S, **L))
    kappa = pd_.sum([H2, pd_.scale(pd_.mul(HHp, u, **L), 1), pd_.scale(pd_.mul(S, Sp, **L), 1)])
    lam = pd_.sum([HHp, pd_.mul(pd_.mul(Hp, Hp, **L), u, **L), pd_.mul(Sp, Sp, **L)])
    alpha = pd_.add(pd_.mul(Hpp, ew, **L), pd_.mul(Spp, ez, **L))
    sb2 = pd_.mul(s, b2, **L)
    rho = pd_.add(pd_.mul(pd_.mul(s, s, **L), H2, **L), sb2)
    tau = pd_.scale(pd_.mul(s, pd_.add(pd_.mul(s, lam, **L), alpha), **L), 2)
    sigma = pd_.scale(pd_.mul(s, Hp, **L), 1)
    c_sa = pd_.add(pd_.mul(s, kappa, **L), b2)
    hsx = pd_.add(pd_.mul(wx, c_sa, **L), Hex)
    hsy = pd_.add(pd_.mul(wy, c_sa, **L), Hey)
    wxx, wyy, wxy = (pd_.mul(wx, wx, **L), pd_.mul(wy, wy, **L), pd_.mul(wx, wy, **L))
    hxx = pd_.sum([rho, pd_.mul(tau, wxx, **L), pd_.scale(pd_.mul(sigma, pd_.mul(wx, ex, **L), **L), 1)])
    hyy = pd_.sum([rho, pd_.mul(tau, wyy, **L), pd_.scale(pd_.mul(sigma, pd_.mul(wy, ey, **L), **L), 1)])
    hxy = pd_.add(pd_.mul(tau, wxy, **L),
                  pd_.mul(sigma, pd_.add(pd_.mul(wx, ey, **L), pd_.mul(wy, ex, **L)), **L))
    Hq = {("s", "s"): hss, ("s", "x"): hsx, ("s", "y"): hsy, ("x", "x"): hxx, ("x", "y"): hxy,
          ("y", "y"): hyy}
    Ht = {k_: ph.mulc(v_, Ds[k_[0]] * Ds[k_[1]], low=True) for k_, v_ in Hq.items()}
    Hdl = {}
    for j, k in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)):
        terms = []
        for (p_, q_), node in Ht.items():
            c_ = Prow[p_][j] * Prow[q_][k] + (Prow[q_][j] * Prow[p_][k] if p_ != q_ else 0.0)
            terms.append((c_, node))
        Hdl[(j, k)] = ph.lin(terms, low=True)
    e_h = max(x.e for x in Hdl.values())
    for (j, k), node in Hdl.items():
        ph.output(f"h{j}{k}", node, "raw", e_h)
    # reach tolerance in dl: the tip moves at most |K| |d dl|
    Kmax = float(np.max(np.sum(np.abs(K), axis=2)))
    reach_dl = m.reach_tol / max(Kmax, 1e-30) / 2
    span = tuple(dl_hi[j] - dl_lo[j] for j in range(3))
    return InverseRt(e_t, TB, pa, n2_min, pb, af.v_hi, pc, e_dls, reach_dl, pk, corner_dl, pt, pd, ph, AUX,
                     tuple(mid), evals, span, e_dl, NEWTON_HESSIANS)


# ============================================================================ all of it
@dataclass
class RtData:
    """Everything the fixed-point C of one effector scene is rendered from."""

    kf: KinFits
    acts: list  # ActuatorRt per distinct actuator (inv set when the scene has an inverse)
    kin: KinematicsRt
    af: ArcFit | None = None
    inv: InverseRt | None = None

    def describe(self) -> str:
        return self.kf.describe()


def applicable(tiers) -> bool:
    """The fixed-point engine needs every distinct actuator on the surrogate tier with a contact fit."""
    return all(t.name == "surrogate" and t.s1_fits for t in tiers)


def build(eff: ef.EffectorScene, m: ef.EffectorModel, tiers, inverse_fits=None) -> RtData:
    """The fits and programs of a float effector scene whose actuators are surrogates."""
    budget = eff.target.max_error
    kf = kinematic_fits(m, budget)
    r = eff.range
    acts = []
    for k, (sc, mod, tier) in enumerate(zip(m.scenes, m.models, tiers)):
        # with the Jacobian, dl and ddl_dp from one table fitted through ddl_dp (one Horner gives both)
        fit = fit_through_derivative(sc, mod) if eff.outputs.jacobian else None
        fit = fit or [f for f in tier.s1_fits if f.field == "dl"][0]
        acts.append(actuator_rt(k, mod, fit, r.p_min, r.p_max, eff.outputs.jacobian))
    kin = kinematics_rt(m, kf, acts, eff.outputs.jacobian)
    if not eff.outputs.inverse:
        return RtData(kf, acts, kin)
    af = arc_fit(m, budget)
    e_dl = max(a.e_dl for a in acts)
    for a, mod, fit in zip(acts, m.models, inverse_fits):
        c = mod.const
        s0_lo = min(0.0, mod.act.l0 * c.eps0 * r.p_min)
        s0_hi = mod.act.l0 * c.eps0 * min(c.P_c, r.p_max)
        a.inv = actuator_inverse_rt(mod, fit, e_dl, r.p_min, r.p_max, s0_lo, s0_hi)
    inv = inverse_rt(m, kf, af, e_dl, m.dl_lo, m.dl_hi, budget)
    return RtData(kf, acts, kin, af, inv)


__all__ = ["KinFits", "kinematic_fits", "ArcFit", "arc_fit", "ActuatorRt", "actuator_rt", "ActuatorInvRt",
           "actuator_inverse_rt", "KinematicsRt", "kinematics_rt", "piece_index", "PieceIndex", "H_exact",
           "S_exact", "g_exact", "InverseRt", "inverse_rt", "NEWTON_EVALS", "RtData", "applicable", "build"]
