"""The end-effector: three MPAMs at 120 degrees around a flexible backbone (docs/effector.md).

A scene with an ``[effector]`` table describes the catheter tip of the seed
paper's introduction: three actuators whose axes sit at the distance
``offset`` from the backbone axis, at the angles ``phases_deg``.  Each
actuator is the single-actuator model of MODEL.md; the backbone bends with
constant curvature.

Kinematics.  With l_j = l0_j + dl_j the actuator lengths, constant curvature
gives, for each actuator, l_j = s - d (w . e_j), where s is the backbone's
arc length, e_j = (cos phi_j, sin phi_j) and w = kappa s (cos phi, sin phi)
the bending vector (|w| = theta, the angle the tip turns by).  That is three
linear equations in (s, w_x, w_y); for phases 120 degrees apart their solution
is s = mean(l_j) and w = -(2 / (3 d)) sum_j l_j e_j, the issue's
kappa d s (cos phi, sin phi) = -(2/3) sum_j l_j (cos phi_j, sin phi_j).  The tip is

    x = s F1(u) w_x,   y = s F1(u) w_y,   z = s F2(u),   u = |w|^2 = theta^2,

with F1(u) = (1 - cos theta) / theta^2 and F2(u) = sin theta / theta, both
even in theta, evaluated as truncated Taylor series in u (or, when theta may
exceed 2 rad, through the half angle: F1(u) = G2(v)^2 / 2,
F2(u) = G2(v) (1 - v G1(v)), v = u / 4, G the same series).  No atan2, no
division by the curvature: the straight pose is an ordinary point and the
Jacobian is smooth through it.

The scene format lives in :mod:`mpam_codegen.spec.effector`; this module holds the
kinematics as CasADi expressions, the Python model (forward, inverse) and the
mpmath reference.  The C is emitted by :mod:`mpam_codegen.emit.effector`.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Mapping

import casadi as ca
import mpmath as mp
import numpy as np

from mpam_codegen.physics import reference
from mpam_codegen.physics.model import Model, round_up
from mpam_codegen.spec.effector import (DEFAULT_PHASES, EffectorOutputs, EffectorScene,  # noqa: F401 (re-exported)
                                        is_effector_data)
from mpam_codegen.spec.scene import SceneError, _fmt

#: the tip may not turn by 2 pi or more (the backbone would wind over itself)
THETA_BOUND = 2 * math.pi
#: above this bound on theta (rad) the series go through the half angle
HALF_ANGLE_ABOVE = 2.0
#: truncation tolerance of the series (absolute, F1(0) = 1/2, F2(0) = 1)
SERIES_TOL = {"double": 2.0 ** -58, "float": 2.0 ** -28}
#: inverse: projected Gauss-Newton, at most this many iterations, each with at most GN_HALVINGS step halvings
GN_MAX_ITER = 20
GN_HALVINGS = 4
#: Gauss-Newton damping (relative to the trace of K^T K), per real type (the double C's wrapper)
GN_DAMP = {"double": 1e-9, "float": 1e-5}
#: the reference nearest point: Newton evaluations per start (it converges in a handful)
NEAREST_EVALS = 40


# ============================================================================ geometry
@dataclass(frozen=True)
class Geometry:
    """Constants of the kinematics (double, from 50-digit values).

    (s, w_x, w_y) = c0 + M dl; l_j = s - d (w . e_j) inverts it.
    """

    d: float
    cos: tuple[float, float, float]
    sin: tuple[float, float, float]
    l0: tuple[float, float, float]
    M: tuple[tuple[float, ...], ...]  # 3 x 3, rows s, w_x, w_y
    c0: tuple[float, float, float]


def geometry(eff: EffectorScene, dps: int = 50) -> Geometry:
    with mp.workdps(dps):
        d = mp.mpf(eff.offset)
        ph = [mp.radians(mp.mpf(p)) for p in eff.phases_deg]
        c = [mp.cos(p) for p in ph]
        s = [mp.sin(p) for p in ph]
        A = mp.matrix([[1, -d * c[j], -d * s[j]] for j in range(3)])
        Ai = A ** -1
        l0 = [mp.mpf(a.l0) for a in eff.actuators]
        c0 = Ai * mp.matrix(l0)

        def snap(x, scale):
            return 0.0 if abs(x) < mp.mpf(10) ** (-35) * scale else float(x)

        Ms = tuple(tuple(snap(Ai[i, j], 1 / d) for j in range(3)) for i in range(3))
        c0f = tuple(snap(c0[i], max(l0) / (d if i else 1)) for i in range(3))
        return Geometry(float(d), tuple(snap(x, 1) for x in c), tuple(snap(x, 1) for x in s),
                        tuple(float(x) for x in l0), Ms, c0f)  # type: ignore[arg-type]


def _series_coefs(kind: str, K: int) -> list[float]:
    """Taylor coefficients in u of F1 = (1 - cos t)/t^2 ("F1") or F2 = sin t / t ("F2"), u = t^2."""
    off = 2 if kind == "F1" else 1
    return [(-1) ** k / math.factorial(2 * k + off) for k in range(K + 1)]


def series_degree(u_hi: float, tol: float) -> int:
    """Smallest K such that the first omitted term of both series is below tol at u_hi (alternating)."""
    for K in range(1, 40):
        nxt = u_hi ** (K + 1) / math.factorial(2 * (K + 1) + 1)
        if nxt <= tol and u_hi < (2 * K + 4) * (2 * K + 5):
            return K
    raise ValueError(f"no series degree below 40 for u = {u_hi}")


def _horner(coefs, x):
    acc = coefs[-1]
    for a in reversed(coefs[:-1]):
        acc = acc * x + a
    return acc


@dataclass(frozen=True)
class Series:
    half_angle: bool
    K: int
    u_hi: float

    def F(self, u):
        """(F1(u), F2(u)) as expressions of u (works on SX and on numpy arrays)."""
        c1, c2 = _series_coefs("F1", self.K), _series_coefs("F2", self.K)
        if not self.half_angle:
            return _horner(c1, u), _horner(c2, u)
        v = u * 0.25
        g1, g2 = _horner(c1, v), _horner(c2, v)
        return 0.5 * g2 * g2, g2 * (1 - v * g1)

    def describe(self) -> str:
        if self.half_angle:
            return (f"half-angle form, Taylor series of degree {self.K} in v = theta^2/4 <= {self.u_hi / 4:.4g}")
        return f"Taylor series of degree {self.K} in u = theta^2 <= {self.u_hi:.4g}"


# ============================================================================ the model
class EffectorModel:
    """The Python model of one effector scene: actuator models, geometry, kinematics (CasADi), inverse."""

    def __init__(self, eff: EffectorScene):
        self.eff = eff
        self.scenes = eff.actuator_scenes()
        self.models = [Model(sc) for sc in self.scenes]
        _, self.index = eff.distinct()
        self.geo = geometry(eff)
        self.dl_lo, self.dl_hi, self.p_lo_end, self.p_hi_end = self._dl_ranges()
        self.theta_max = self._theta_max()
        if not self.theta_max < THETA_BOUND:
            raise SceneError(f"{eff.source}: [effector] offset = {_fmt(eff.offset)} lets the tip turn by "
                             f"theta = {self.theta_max:.4g} rad over the pressure range, at least 2 pi: the "
                             f"backbone would wind over itself (raise the offset or lower [range] p_max)")
        #: the series of the Python model (double); the C uses series_for(its real type)
        self.series = self.series_for("double")

    def series_for(self, real: str) -> Series:
        """The series forms for one real type: degree from the truncation tolerance at theta_max (+2 %)."""
        u_hi = (self.theta_max * 1.02) ** 2 + 1e-12
        half = self.theta_max > HALF_ANGLE_ABOVE
        return Series(half, series_degree(u_hi / 4 if half else u_hi, SERIES_TOL[real]), u_hi)

    # ------------------------------------------------------------------ numbers
    def model_of(self, j: int) -> Model:
        return self.models[self.index[j]]

    def _dl_ranges(self):
        """Per MPAM: the displacements reachable over [p_min, p_max] (as build._inverse_pieces finds them)."""
        lo, hi, plo, phi = [], [], [], []
        r = self.eff.range
        for j in range(3):
            m = self.model_of(j)
            ps = [r.p_min, r.p_max]
            if m.has_contact and r.p_min < m.const.P_c < r.p_max:
                ps.append(m.const.P_c)
            d = m.forward(np.array(ps))["dl"]
            lo.append(float(np.min(d)))
            hi.append(float(np.max(d)))
            plo.append(ps[int(np.argmin(d))])
            phi.append(ps[int(np.argmax(d))])
        return tuple(lo), tuple(hi), tuple(plo), tuple(phi)

    def _theta_max(self) -> float:
        g = self.geo
        best = 0.0
        for corner in range(8):
            dl = [self.dl_hi[j] if corner >> j & 1 else self.dl_lo[j] for j in range(3)]
            wx = g.c0[1] + sum(g.M[1][j] * dl[j] for j in range(3))
            wy = g.c0[2] + sum(g.M[2][j] * dl[j] for j in range(3))
            best = max(best, math.hypot(wx, wy))
        return best

    @property
    def l_max(self) -> float:
        return max(self.geo.l0[j] + self.dl_hi[j] for j in range(3))

    # -------------------------------------------------------------- kinematics
    def kin_expr(self, dl, series: Series | None = None):
        """The tip (3 expressions) of displacements dl (3 SX, or arrays): arithmetic only."""
        g = self.geo
        series = series or self.series
        s = g.c0[0] + sum(g.M[0][j] * dl[j] for j in range(3))
        wx = g.c0[1] + sum(g.M[1][j] * dl[j] for j in range(3))
        wy = g.c0[2] + sum(g.M[2][j] * dl[j] for j in range(3))
        u = wx * wx + wy * wy
        F1, F2 = series.F(u)
        sF1 = s * F1
        return [sF1 * wx, sF1 * wy, s * F2]

    @cached_property
    def kin(self) -> ca.Function:
        """The double kinematics of the Python model (see :meth:`kin_function`)."""
        return self.kin_function("double")

    def kin_function(self, real: str) -> ca.Function:
        """<name>_kin(dl[3], ddl[3]) -> (tip[3], J[9] row-major), J_ij = d tip_i / d dl_j * ddl_j."""
        dl = ca.SX.sym("dl", 3)
        ddl = ca.SX.sym("ddl", 3)
        r = ca.vertcat(*self.kin_expr([dl[0], dl[1], dl[2]], self.series_for(real)))
        K = ca.jacobian(r, dl)
        J = ca.vertcat(*[K[i, j] * ddl[j] for i in range(3) for j in range(3)])
        return ca.Function(f"{self.eff.name}_kin", [dl, ddl], [r, J], ["dl", "ddl"], ["tip", "J"])

    def tip_of_dl(self, dl) -> tuple[np.ndarray, np.ndarray]:
        """Tip (N, 3) and K = d tip / d dl (N, 3, 3) at displacements dl (N, 3), double."""
        dl = np.atleast_2d(np.asarray(dl, float))
        n = len(dl)
        r, J = self._kin_map(n)(dl.T, np.ones((3, n)))
        return np.asarray(r).reshape(3, n).T, np.asarray(J).reshape(9, n).T.reshape(n, 3, 3)

    def _kin_map(self, n: int) -> ca.Function:
        cache = self.__dict__.setdefault("_maps", {})
        if n not in cache:
            cache[n] = self.kin if n == 1 else self.kin.map(n)
            if len(cache) > 16:
                cache.pop(next(iter(cache)))
        return cache[n]

    def rest(self) -> np.ndarray:
        """The tip at p = (p_min, p_min, p_min)."""
        return self.forward(np.full((1, 3), self.eff.range.p_min))["tip"][0]

    # ------------------------------------------------------------------- forward
    def forward(self, p) -> dict[str, np.ndarray]:
        """Tip (N, 3), J = d tip / d p (N, 3, 3), dl and ddl_dp (N, 3) at pressure triples p (N, 3), double.

        The Python model evaluates at the pressures given (no clamping: the C clamps to the range).
        """
        p = np.atleast_2d(np.asarray(p, float))
        if p.shape[1] != 3:
            raise ValueError("pressures must be triples (N, 3)")
        dl = np.empty(p.shape)
        ddl = np.empty(p.shape)
        for j in range(3):  # each actuator once per distinct pressure (grids repeat them)
            uniq, inv = np.unique(p[:, j], return_inverse=True)
            r = self.model_of(j).forward(uniq)
            dl[:, j], ddl[:, j] = r["dl"][inv], r["ddl_dp"][inv]
        n = len(p)
        tip, J = self._kin_map(n)(dl.T, ddl.T)
        return {"tip": np.asarray(tip).reshape(3, n).T, "J": np.asarray(J).reshape(9, n).T.reshape(n, 3, 3),
                "dl": dl, "ddl_dp": ddl}

    # ------------------------------------------------------------------- inverse
    def closed_form_dl(self, tip) -> np.ndarray:
        """The displacements of the constant-curvature arc through ``tip`` (N, 3), unclamped.

        psi = atan2(rho, z) is half the tip angle, s = |r| psi / sin psi, w = 2 (psi / sin psi) (x, y) / |r|,
        then l_j = s - d (w . e_j).
        """
        g = self.geo
        t = np.atleast_2d(np.asarray(tip, float))
        x, y, z = t[:, 0], t[:, 1], t[:, 2]
        rho = np.hypot(x, y)
        rn = np.sqrt(rho * rho + z * z)
        psi = np.arctan2(rho, z)
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.where(rho > 0, psi * rn / np.where(rho > 0, rho, 1), 1.0)
            k = np.where(rn > 0, 2 * h / np.where(rn > 0, rn, 1), 0.0)
        s = rn * h
        wx, wy = k * x, k * y
        return np.stack([s - g.d * (g.cos[j] * wx + g.sin[j] * wy) - g.l0[j] for j in range(3)], axis=1)

    def inverse_dl(self, tip, tol: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Displacements for wanted tips (N, 3) and a status per tip (0 OK, 4 unreachable, 3 not finite).

        The reference for where a tip should end up (docs/effector.md, "The inverse"): the arc in closed
        form; reached when its lengths lie in the box (within ``tol`` of the tip); otherwise the nearest
        reachable point, :meth:`nearest_dl`.
        """
        t = np.atleast_2d(np.asarray(tip, float))
        lo, hi = np.array(self.dl_lo), np.array(self.dl_hi)
        tol = self.reach_tol if tol is None else tol
        out = np.empty(t.shape)
        status = np.zeros(len(t), int)
        for i, ti in enumerate(t):
            if not np.all(np.isfinite(ti)):
                out[i] = [self.dl_of_pmin(j) for j in range(3)]
                status[i] = 3
                continue
            tb = np.clip(ti, -self.tip_bound, self.tip_bound)
            dl = np.clip(self.closed_form_dl(tb)[0], lo, hi)
            r, _ = (a[0] for a in self.tip_of_dl(dl))
            if float(np.linalg.norm(r - tb)) <= tol and np.all(tb == ti):
                out[i] = dl
                continue
            status[i] = 4
            out[i] = self.nearest_dl(tb)
        return out, status

    @cached_property
    def _near(self) -> ca.Function:
        """(dl, t) -> (f, g, H) of f = |tip(dl) - t|^2 / 2 (double series)."""
        dl = ca.SX.sym("dl", 3)
        t = ca.SX.sym("t", 3)
        r = ca.vertcat(*self.kin_expr([dl[0], dl[1], dl[2]]))
        f = 0.5 * ca.dot(r - t, r - t)
        H, g = ca.hessian(f, dl)
        return ca.Function("near", [dl, t], [f, g, H])

    def nearest_dl(self, t, evals: int = NEAREST_EVALS) -> np.ndarray:
        """The displacements of the reachable tip nearest to t: projected Newton (exact Hessian, its
        diagonal where it is not positive definite) over the box from each of the eight corners and the
        clamped arc, the best result.  The C runs the same iteration from the better start only, with a
        few evaluations (docs/effector.md); this is the reference it is tested against."""
        t = np.asarray(t, float)
        lo, hi = np.array(self.dl_lo), np.array(self.dl_hi)
        starts = [np.array([hi[j] if k >> j & 1 else lo[j] for j in range(3)]) for k in range(8)]
        arc = self.closed_form_dl(t)[0]
        if np.all(np.isfinite(arc)):
            starts.append(np.clip(arc, lo, hi))
        best, fbest = None, math.inf
        for d0 in starts:
            d, f = self._newton(t, d0, lo, hi, evals, arc if np.all(np.isfinite(arc)) else None)
            if f < fbest:
                best, fbest = d, f
        return best

    def _newton(self, t, dl, lo, hi, evals, arc):
        f, g, H = (np.asarray(x, float) for x in self._near(dl, t))
        f = float(f.ravel()[0])
        n = 0
        while n < evals:
            g, H = g.ravel(), H.reshape(3, 3)
            free = ~(((dl <= lo) & (g > 0)) | ((dl >= hi) & (g < 0)))
            if not free.any():
                break
            if free.all() and arc is not None:
                step = arc - dl
            else:
                Hf = H[np.ix_(free, free)]
                if np.linalg.eigvalsh(Hf).min() > 0:
                    sf = -np.linalg.solve(Hf, g[free])
                else:
                    dg = np.abs(np.diag(Hf))
                    sf = -g[free] / np.where(dg > 0, dg, 1.0)
                step = np.zeros(3)
                step[free] = sf
            step = np.clip(step, -(hi - lo), hi - lo)
            while n < evals:
                trial = np.clip(dl + step, lo, hi)
                n += 1
                ft, gt, Ht = (np.asarray(x, float) for x in self._near(trial, t))
                ft = float(ft.ravel()[0])
                if ft < f:
                    break
                step = step / 2
            else:
                break
            if not ft < f:
                break
            if float(np.max(np.abs(trial - dl))) <= 1e-15:
                dl, f = trial, ft
                break
            dl, f, g, H = trial, ft, gt, Ht
        return dl, f

    def dl_of_pmin(self, j: int) -> float:
        return float(self.model_of(j).forward(np.array([self.eff.range.p_min]))["dl"][0])

    @property
    def tip_bound(self) -> float:
        """Target coordinates are clamped to +-tip_bound first (no tip lies farther than l_max from the base)."""
        return 4.0 * self.l_max

    @property
    def reach_tol(self) -> float:
        """A target within this distance of the tip the closed form gives counts as reached (m)."""
        return self.l_max * (2.0 ** -16 if self.eff.target.real == "float" else 2.0 ** -36)

    @property
    def step_tol(self) -> float:
        span = max(h - l for h, l in zip(self.dl_hi, self.dl_lo))
        return span * (2.0 ** -20 if self.eff.target.real == "float" else 2.0 ** -44)

    def inverse(self, tip) -> tuple[np.ndarray, np.ndarray]:
        """Pressures (N, 3) for wanted tips (N, 3), and the status per tip (double, Python)."""
        dl, status = self.inverse_dl(tip)
        p = np.empty(dl.shape)
        for j in range(3):
            m = self.model_of(j)
            pj = m.inverse(dl[:, j])
            p[:, j] = np.clip(np.where(np.isfinite(pj), pj, self.eff.range.p_min),
                              self.eff.range.p_min, self.eff.range.p_max)
        p[status == 3] = self.eff.range.p_min
        return p, status


def load_model(eff: EffectorScene) -> EffectorModel:
    return EffectorModel(eff)


# ============================================================================ reference
def _ref_tip_sw(arc, wx, wy, dps: int):
    """mpmath: tip and d tip / d (arc, wx, wy) of the constant-curvature arc, in closed form.

    x = (1 - cos theta) / kappa cos phi, y = ... sin phi, z = sin theta / kappa with kappa = theta / arc;
    written as x = arc F1 wx, y = arc F1 wy, z = arc F2, F1 = (1 - cos theta) / theta^2,
    F2 = sin theta / theta with mpmath's cos and sin (not the series of the generated code), the
    digits raised by 2 log10(1 / theta) against the cancellation in 1 - cos theta; theta = 0 is the
    limit (F1, F2, dF1/du, dF2/du) = (1/2, 1, -1/24, -1/6), u = theta^2.
    """
    u = wx * wx + wy * wy
    if u == 0 or u < mp.mpf(10) ** (-2 * dps):
        F1, F2, G1, G2 = mp.mpf(1) / 2, mp.mpf(1), -mp.mpf(1) / 24, -mp.mpf(1) / 6
    else:
        extra = max(0, int(-mp.log10(u))) + 5
        with mp.workdps(dps + extra):
            t = mp.sqrt(u)
            c, s = mp.cos(t), mp.sin(t)
            F1 = (1 - c) / u
            F2 = s / t
            G1 = (t * s - 2 * (1 - c)) / (2 * u * u)       # dF1/du
            G2 = (t * c - s) / (2 * u * t)                 # dF2/du
    tip = [arc * F1 * wx, arc * F1 * wy, arc * F2]
    D = [[F1 * wx, arc * (F1 + 2 * wx * wx * G1), arc * 2 * wx * wy * G1],
         [F1 * wy, arc * 2 * wx * wy * G1, arc * (F1 + 2 * wy * wy * G1)],
         [F2, arc * 2 * wx * G2, arc * 2 * wy * G2]]
    return tip, D


def reference_kinematics(eff: EffectorScene, dl: np.ndarray, ddl: np.ndarray | None = None,
                         dps: int = 40) -> dict[str, np.ndarray]:
    """Tip (N, 3) and J (N, 3, 3) in mpmath from actuator displacements dl (N, 3) and ddl_dp (N, 3).

    (s, w) from the lengths by solving l_j = s - d (w . e_j) at ``dps`` digits, then
    :func:`_ref_tip_sw`; K = d tip / d (s, w) * d (s, w) / d l; J = K diag(ddl_dp).
    """
    dl = np.atleast_2d(np.asarray(dl, float))
    n = len(dl)
    tip = np.empty((n, 3))
    K = np.empty((n, 3, 3))
    with mp.workdps(dps):
        d = mp.mpf(eff.offset)
        ph = [mp.radians(mp.mpf(p)) for p in eff.phases_deg]
        c = [mp.cos(p) for p in ph]
        s = [mp.sin(p) for p in ph]
        Ai = mp.matrix([[1, -d * c[j], -d * s[j]] for j in range(3)]) ** -1
        Ai = [[Ai[i, j] for j in range(3)] for i in range(3)]
        l0 = [mp.mpf(a.l0) for a in eff.actuators]
        for i in range(n):
            l = [l0[j] + mp.mpf(float(dl[i, j])) for j in range(3)]
            sw = [Ai[k][0] * l[0] + Ai[k][1] * l[1] + Ai[k][2] * l[2] for k in range(3)]
            r, D = _ref_tip_sw(*sw, dps)
            tip[i] = [float(v) for v in r]
            for k in range(3):
                for j in range(3):
                    K[i, k, j] = float(D[k][0] * Ai[0][j] + D[k][1] * Ai[1][j] + D[k][2] * Ai[2][j])
    out = {"tip": tip, "K": K}
    if ddl is not None:
        out["J"] = K * np.atleast_2d(np.asarray(ddl, float))[:, None, :]
    return out


def reference_fd_jacobian(eff: EffectorScene, dl: np.ndarray, dps: int = 50) -> np.ndarray:
    """K = d tip / d dl (N, 3, 3) by central differences of the closed-form tip at ``dps`` digits
    (a check of :func:`reference_kinematics`' analytic derivative: step 1e-18 m, error ~1e-30)."""
    dl = np.atleast_2d(np.asarray(dl, float))
    K = np.empty((len(dl), 3, 3))
    with mp.workdps(dps):
        d = mp.mpf(eff.offset)
        ph = [mp.radians(mp.mpf(p)) for p in eff.phases_deg]
        A = mp.matrix([[1, -d * mp.cos(p), -d * mp.sin(p)] for p in ph])
        l0 = [mp.mpf(a.l0) for a in eff.actuators]
        h = mp.mpf(10) ** -18

        def tip(l):
            sw = mp.lu_solve(A, mp.matrix(l))
            return _ref_tip_sw(sw[0], sw[1], sw[2], dps)[0]

        for i in range(len(dl)):
            l = [l0[j] + mp.mpf(float(dl[i, j])) for j in range(3)]
            for j in range(3):
                up, dn = list(l), list(l)
                up[j] += h
                dn[j] -= h
                rp, rm = tip(up), tip(dn)
                for k in range(3):
                    K[i, k, j] = float((rp[k] - rm[k]) / (2 * h))
    return K


def reference_forward(eff: EffectorScene, p: np.ndarray, dps: int = 40) -> dict[str, np.ndarray]:
    """The mpmath reference at pressure triples p (N, 3): each actuator by :func:`reference.forward`
    (the 2-D mpmath contact solve), then :func:`reference_kinematics`."""
    p = np.atleast_2d(np.asarray(p, float))
    dl = np.empty(p.shape)
    ddl = np.empty(p.shape)
    for j in range(3):
        col = p[:, j]
        uniq, inv = np.unique(col, return_inverse=True)
        r = reference.forward(eff.actuators[j], uniq)
        dl[:, j], ddl[:, j] = r["dl"][inv], r["ddl_dp"][inv]
    out = _cached_kinematics(eff, dl, ddl, dps)
    out["dl"], out["ddl_dp"] = dl, ddl
    return out


#: bump when the reference kinematics change: it invalidates the disk cache
REFERENCE_KIN_VERSION = 1


def _cached_kinematics(eff: EffectorScene, dl: np.ndarray, ddl: np.ndarray, dps: int) -> dict:
    """reference_kinematics, cached on disk next to the actuator reference (``reference.cache_dir``)."""

    cache = reference.cache_dir()
    h = hashlib.sha256(repr((eff.offset, eff.phases_deg, [a.l0 for a in eff.actuators], dps,
                             REFERENCE_KIN_VERSION)).encode())
    h.update(np.ascontiguousarray(dl, np.float64).tobytes())
    h.update(np.ascontiguousarray(ddl, np.float64).tobytes())
    path = cache / f"effref-{h.hexdigest()[:32]}.npz" if cache else None
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in ("tip", "K", "J")}
    out = reference_kinematics(eff, dl, ddl, dps)
    if path is not None:
        reference.save_npz(path, out)
    return out


# ============================================================================ errors
def pressure_axis(m: EffectorModel, n: int) -> np.ndarray:
    """n pressures over the range in the scene's real type, plus each actuator's P_c and one ulp either side."""

    eff = m.eff
    dt = np.float32 if eff.target.real == "float" else np.float64
    lo, hi = eff.range.p_min, eff.range.p_max
    g = [np.linspace(lo, hi, n).astype(dt), np.array([lo, hi], dtype=dt)]
    for mod in m.models:
        if mod.has_contact and lo < mod.const.P_c < hi:
            pc = dt(round_up(mod.const.P_c, dt))
            g.append(np.array([pc, np.nextafter(pc, dt(-np.inf)), np.nextafter(pc, dt(np.inf))], dtype=dt))
    a = np.unique(np.concatenate(g))
    a = a[(a >= dt(lo)) & (a <= dt(hi))]
    return a.astype(np.float64)


def pressure_grid(m: EffectorModel, n: int = 13) -> np.ndarray:
    """Every triple of :func:`pressure_axis` (so the straight poses, one actuator at full pressure and
    every corner of the pressure box are in it)."""
    a = pressure_axis(m, n)
    P = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    return P


def normalized_errors(y: Mapping[str, np.ndarray], ref: Mapping[str, np.ndarray], rest: np.ndarray,
                      jacobian: bool = True) -> dict[str, float]:
    """Errors as docs/effector.md defines them.

    x, y, z: max |c - c_ref| / D per coordinate, with one scale D = max |tip_ref - rest| (the largest tip
    displacement on the grid, rest = the tip at p_min); J: max |J - J_ref| / max |J_ref| over all nine
    entries; dl: the MODEL.md section 9 error of each actuator's dl, the largest of the three.
    """
    D = float(np.max(np.linalg.norm(ref["tip"] - rest, axis=1)))
    e = {c: float(np.max(np.abs(y["tip"][:, i] - ref["tip"][:, i])) / D) for i, c in enumerate("xyz")}
    if jacobian:
        e["J"] = float(np.max(np.abs(y["J"] - ref["J"])) / np.max(np.abs(ref["J"])))
    e["dl"] = max(reference.normalized_error(y["dl"][:, j], ref["dl"][:, j]) for j in range(3))
    return e


def workspace_extent(m: EffectorModel, n: int = 25) -> dict[str, float]:
    """Extent of the tip positions over the pressure box (double model, n^3 triples; cached per model)."""
    cache = m.__dict__.setdefault("_extent", {})
    if n not in cache:
        cache[n] = _workspace_extent(m, n)
    return dict(cache[n])


def _workspace_extent(m: EffectorModel, n: int) -> dict[str, float]:
    a = np.linspace(m.eff.range.p_min, m.eff.range.p_max, n)
    P = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    tip = m.forward(P)["tip"]
    rest = m.rest()
    lat = np.hypot(tip[:, 0], tip[:, 1])
    one = m.forward(np.array([[m.eff.range.p_max, m.eff.range.p_min, m.eff.range.p_min]]))["tip"][0]
    return {"lateral_max": float(lat.max()), "z_min": float(tip[:, 2].min()), "z_max": float(tip[:, 2].max()),
            "displacement_max": float(np.max(np.linalg.norm(tip - rest, axis=1))),
            "one_full_lateral": float(math.hypot(one[0], one[1])), "one_full_z": float(one[2]),
            "rest_z": float(rest[2]), "theta_max": m.theta_max}


__all__ = ["EffectorScene", "EffectorOutputs", "EffectorModel", "Geometry", "geometry", "is_effector_data",
           "reference_forward", "reference_kinematics", "normalized_errors", "pressure_grid", "workspace_extent"]
