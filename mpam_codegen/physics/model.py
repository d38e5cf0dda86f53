"""The MPAM model as CasADi expressions, and its Python forward / inverse map.

Built from the sympy derivation (:mod:`mpam_codegen.physics.derivation`) with one
scene's numbers substituted.  Stage 0 (before contact) is closed form; stage 1
(contact) is a scalar root in the braid angle on the branch between the
contact angle beta_c and the locking angle beta_lock (MODEL.md section 5).

The branch is parametrised by u in [0, 1]:  beta = beta_c + u (beta_lock - beta_c),
so elongating actuators (alpha > 54.7 deg, beta falls) and contracting ones
share one code path.  The residual

    R(u, P) = sin^2(beta) (det M(beta) P - N_i(beta)) / (E r_o^2 * scale)

is smooth on the closed branch (no pole at the lock), has the sign of
det M(beta_c) at u = 0 for P >= P_c and the opposite sign at u = 1.  A Newton
iteration safeguarded by that bracket never leaves the branch, which is what
keeps a far start (P = 10 MPa) off the spurious root beyond the lock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
import sympy as sp

from mpam_codegen.physics import derivation as dv
from mpam_codegen.spec import FIELDS, Actuator, Scene, SceneError
import mpmath as mp

#: Smallest |beta_c - beta_lock| (rad) that leaves a usable contact branch.
BRANCH_MIN = 1e-7
#: Safeguarded Newton iterations of the reference-grade Python solve.
PY_ITERS = 12

_CA = {"sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "sqrt": ca.sqrt, "acos": ca.acos, "atan": ca.atan}


def round_up(x, dtype=np.float64) -> float:
    """The smallest number of ``dtype`` that is >= the high-precision value ``x``."""

    with mp.workdps(50):
        xm = mp.mpf(str(sp.Float(x, 50)))
        y = dtype(float(xm))
        while mp.mpf(float(y)) < xm:
            y = np.nextafter(y, dtype(np.inf))
        while True:
            below = np.nextafter(y, dtype(-np.inf))
            if mp.mpf(float(below)) >= xm:
                y = below
            else:
                return float(y)


def _to_casadi(expr: sp.Expr, subs: dict, args: tuple[sp.Symbol, ...], sx_args):
    """Substitute numbers into a sympy expression and rebuild it on CasADi symbols."""
    e = sp.sympify(expr).subs(subs)
    f = sp.lambdify(args, e, modules=[_CA, "math"])
    return f(*sx_args)


@dataclass(frozen=True)
class Constants:
    """Numbers of one actuator that the generated code bakes in."""

    E: float
    l0: float
    r_o: float
    cos_alpha: float
    k1: float
    k2: float
    eps0: float  # stage 0 axial strain per Pa
    ur0: float  # stage 0 radial displacement per Pa
    P_c: float  # contact pressure (inf when the tube never reaches the braid)
    beta_c: float
    beta_lock: float | None
    delta_beta: float  # beta_lock - beta_c (signed), 0 when there is no contact
    dP_dbeta_c: float  # slope of P_i(beta) at beta_c
    K: float  # first-guess constant: P - P_c = K u / (1 - u)
    R_scale: float
    s0: float  # sign of R at u = 0 (for P > P_c)


class Model:
    """One actuator's model: symbolic pieces, constants and the Python solve."""

    def __init__(self, scene: Scene | Actuator, source: str | None = None):
        if isinstance(scene, Scene):
            self.scene: Scene | None = scene
            act = scene.actuator
            self.source = source or scene.source
        else:
            self.scene = None
            act = scene
            self.source = source or "<actuator>"
        self.act = act
        self.law = act.model
        self.der = dv.derive(self.law)
        self.const = self._constants()
        self._check()

    # ------------------------------------------------------------------ numbers
    def _fail(self, where: str, msg: str) -> SceneError:
        return SceneError(f"{self.source}: {where} {msg}")

    def _constants(self) -> Constants:
        a, d = self.act, self.der
        vals = dv.values(a)
        exact = dv.values(a, exact=True)  # stage-0 constants are rational in the parameters
        eps0 = float(sp.nsimplify(d.eps0_per_p.subs(exact)).evalf(40))
        ur0_hp = sp.nsimplify(d.ur0_per_p.subs(exact)).evalf(40)
        ur0 = float(ur0_hp)
        cos_a = math.cos(a.alpha)
        if ur0 <= 0:
            P_c = math.inf  # the tube shrinks away from the braid: never in contact
        else:
            # P_c rounded up: "p >= P_c" in double is then exactly "p >= the true P_c"
            P_c = round_up((sp.Rational(a.gap) / d.ur0_per_p.subs(exact)).evalf(40))
        eps_c = eps0 * P_c if math.isfinite(P_c) else 0.0
        cos_c = cos_a * (1 + eps_c - a.k2 / a.l0) / a.k1
        beta_c = math.acos(min(max(cos_c, -1.0), 1.0))
        beta_lock = None
        if math.isfinite(P_c):
            beta_lock = self._find_lock(vals, beta_c)
        delta = (beta_lock - beta_c) if beta_lock is not None else 0.0
        c = Constants(a.E, a.l0, a.r_o, cos_a, a.k1, a.k2, eps0, ur0, P_c, beta_c, beta_lock, delta,
                      0.0, 0.0, 1.0, 1.0)
        self.const = c
        if beta_lock is None or abs(delta) < BRANCH_MIN:
            return c
        # slope of P_i(beta) at beta_c, sign of R there, and scales for the solve
        b = ca.SX.sym("b")
        det, Ni = self._det_Ni(b, beta_c)
        Pb = Ni / det
        f = ca.Function("f", [b], [Pb, ca.jacobian(Pb, b), det])
        _, dP, det_c = (float(x) for x in f(beta_c))
        K = dP * delta
        s0 = math.copysign(1.0, det_c)
        scale = abs(det_c) * math.sin(beta_c) ** 2 / (a.E * a.r_o**2)
        return Constants(a.E, a.l0, a.r_o, cos_a, a.k1, a.k2, eps0, ur0, P_c, beta_c, beta_lock, delta,
                         dP, K, scale, s0)

    def _find_lock(self, vals: dict, beta_c: float) -> float | None:
        """The locking angle: the zero of det M next to beta_c, on the side where P_i rises."""
        d = self.der
        if d.c_lock is not None:
            cl = float(d.c_lock.subs(vals))
            return math.atan(1.0 / math.sqrt(cl))
        # seed-printed: det is not affine in cot^2; scan for its first zero on the rising side
        b = ca.SX.sym("b")
        det, Ni = self._det_Ni(b, beta_c)
        f = ca.Function("f", [b], [det, Ni / det, ca.jacobian(Ni / det, b)])
        _, _, dP = (float(x) for x in f(beta_c))
        direction = 1.0 if dP > 0 else -1.0
        end = (math.pi / 2 - 1e-9) if direction > 0 else 1e-9
        grid = np.linspace(beta_c, end, 4001)
        dets = np.array([float(f(x)[0]) for x in grid])
        s = np.sign(dets)
        idx = np.nonzero(s[1:] != s[:-1])[0]
        if len(idx) == 0:
            return None  # no pole: the branch ends where P_i(beta) stops rising (see _seed_branch)
        lo, hi = grid[idx[0]], grid[idx[0] + 1]
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if np.sign(float(f(mid)[0])) == s[0]:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def _check(self) -> None:
        a, c = self.act, self.const
        where = f"[actuator] k1 = {a.k1:.6g}, k2 = {a.k2:.6g}"
        cos_rest = c.cos_alpha * (1 - a.k2 / a.l0) / a.k1
        eps_c = c.eps0 * c.P_c if math.isfinite(c.P_c) else 0.0
        cos_c = c.cos_alpha * (1 + eps_c - a.k2 / a.l0) / a.k1
        for label, v in (("at rest", cos_rest), ("at contact", cos_c)):
            if not 0 < v < 1:
                raise self._fail(where, f"give cos(beta) {label} = cos(alpha)(1 + eps_z - k2/l0)/k1 = {v:.6g}, "
                                        "which must lie in (0, 1)")
        if c.beta_lock is not None and abs(c.delta_beta) < BRANCH_MIN:
            raise self._fail(
                f"[actuator] alpha_deg = {a.alpha_deg:.9g}",
                f"puts the contact angle {math.degrees(c.beta_c):.9g} deg within {BRANCH_MIN:g} rad of the "
                f"locking angle {math.degrees(c.beta_lock):.9g} deg: the contact branch is empty")
        if c.beta_lock is not None and c.K <= 0:
            raise self._fail("[actuator]", "gives a contact branch on which P_i does not rise: no solution")

    # ------------------------------------------------------------- symbolic pieces
    def _subs(self, beta_c: float | None = None) -> dict:
        s = dv.values(self.act)
        s[dv.beta_c] = self.const.beta_c if beta_c is None else beta_c
        return s

    def _entries(self, b, beta_c: float | None = None):
        """M (2x2) and rhs b (2) of the contact system at angle ``b`` (CasADi)."""
        d = self.der
        subs = self._subs(beta_c)
        cval = (ca.cos(b) / ca.sin(b)) ** 2
        args = (dv.beta, dv.c)
        M = [[_to_casadi(d.M[i, j], subs, args, (b, cval)) for j in range(2)] for i in range(2)]
        rhs = [_to_casadi(d.b[i], subs, args, (b, cval)) for i in range(2)]
        return M, rhs

    def _det_Ni(self, b, beta_c: float | None = None):
        M, rhs = self._entries(b, beta_c)
        det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
        Ni = rhs[0] * M[1][1] - M[0][1] * rhs[1]
        return det, Ni

    def e_beta(self, b):
        """Right side of (13): eps_z as the braid sees it."""
        a = self.act
        return a.k1 * ca.cos(b) / self.const.cos_alpha - 1 + a.k2 / a.l0

    def g_beta(self, b):
        """Right side of (12): u_r(r_o) as the braid sees it."""
        a = self.act
        return a.gap + a.r_b * (ca.sin(b) / math.sin(self.const.beta_c) - 1)

    @cached_property
    def _det_slope(self) -> float:
        """d(det M)/d(cot^2 beta): det M is affine in c = cot^2 beta (force-balance)."""
        e = sp.expand(self.der.det.subs(dv.values(self.act)))
        return float(e.coeff(dv.c, 1))

    def _rhs_diff(self, d):
        """Right-hand side D E [e(beta), g(beta)/r_o] at beta = beta_c + d, formed as differences
        from the contact point: e(beta) = e(beta_c) + k1/cos(alpha) (cos beta - cos beta_c) etc.,
        with cos beta - cos beta_c = -2 sin(beta_c + d/2) sin(d/2).  (The printed form cancels:
        with alpha near the lock the whole branch is 1e-4 rad long.)"""
        a, c = self.act, self.const
        h = ca.sin(d / 2)
        dcos = -2 * ca.sin(c.beta_c + d / 2) * h
        dsin = 2 * ca.cos(c.beta_c + d / 2) * h
        DE = (a.r_o**2 - a.r_i**2) * a.E
        e_c = a.k1 * math.cos(c.beta_c) / c.cos_alpha - 1 + a.k2 / a.l0
        return [DE * (e_c + a.k1 / c.cos_alpha * dcos),
                DE * (a.gap + a.r_b / math.sin(c.beta_c) * dsin) / a.r_o]

    def det_ni(self, u):
        """(det M, N_i) on the branch at beta = beta_c + u (beta_lock - beta_c), CasADi, formed
        without cancellation for force-balance; P_i(beta) = N_i / det M (section 5)."""
        c = self.const
        d = u * c.delta_beta
        b = c.beta_c + d
        M, rhs = self._entries(b)
        if self.law == "force-balance":
            rhs = self._rhs_diff(d)
            # det M = d1 (cot^2 beta - cot^2 beta_lock), formed without cancellation:
            # cot b - cot b_l = sin(b_l - b) / (sin b sin b_l), b_l - b = (beta_lock - beta_c)(1 - u)
            bl = c.beta_lock
            det = self._det_slope * ca.sin(c.delta_beta * (1 - u)) / (ca.sin(b) * math.sin(bl)) * (
                ca.cos(b) / ca.sin(b) + 1 / math.tan(bl))
        else:
            det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
        Ni = rhs[0] * M[1][1] - M[0][1] * rhs[1]
        return det, Ni, b

    def residual(self, u, p):
        """R(u, P) of the module docstring (CasADi), and beta(u)."""
        c = self.const
        det, Ni, b = self.det_ni(u)
        R = ca.sin(b) ** 2 * (det * p - Ni) / (c.E * c.r_o**2 * c.R_scale)
        return R, b

    def p_o_at(self, b, p, d=None):
        """P_o at a solved (beta, P_i): least squares of both rows, never singular on the branch.

        ``d`` = beta - beta_c, when known exactly, selects the cancellation-free right-hand side."""
        M, rhs = self._entries(b)
        if d is not None and self.law == "force-balance":
            rhs = self._rhs_diff(d)
        r0 = rhs[0] - M[0][0] * p
        r1 = rhs[1] - M[1][0] * p
        return (M[0][1] * r0 + M[1][1] * r1) / (M[0][1] ** 2 + M[1][1] ** 2)

    def first_guess(self, p):
        """u0 = q / (q + K), q = P - P_c: exact slope at contact, a pole at the lock."""
        c = self.const
        q = ca.fmax(p - c.P_c, 0)
        return q / (q + c.K)

    def stage0(self, p) -> dict:
        """Closed-form stage 0 (P_o = 0): every field, CasADi expressions in p."""
        a, c = self.act, self.const
        eps = c.eps0 * p
        cb = c.cos_alpha * (1 + eps - a.k2 / a.l0) / a.k1
        beta = ca.acos(cb)
        sb = ca.sqrt(1 - cb * cb)
        return {
            "dl": a.l0 * eps,
            "beta": beta,
            "dr": c.ur0 * p,
            "p_o": 0 * p,
            "ddl_dp": a.l0 * c.eps0 + 0 * p,
            "dbeta_dp": -(c.cos_alpha / a.k1) * c.eps0 / sb,
        }

    def contact_outputs(self, u, p, du_dp) -> dict:
        """Every field in contact, given the solved u and du/dP (CasADi expressions)."""
        a, c = self.act, self.const
        d = u * c.delta_beta  # beta - beta_c, exact relative to u
        b = c.beta_c + d
        dbeta_dp = c.delta_beta * du_dp
        # differences from the contact point without cancellation (matters when the branch is short,
        # alpha near the lock): cos(b) - cos(b_c) = -2 sin(b_c + d/2) sin(d/2), likewise for sin
        h = ca.sin(d / 2)
        dcos = -2 * ca.sin(c.beta_c + d / 2) * h
        dsin = 2 * ca.cos(c.beta_c + d / 2) * h
        dl_c = a.l0 * (a.k1 * math.cos(c.beta_c) / c.cos_alpha - 1) + a.k2
        return {
            "dl": dl_c + a.l0 * a.k1 / c.cos_alpha * dcos,
            "beta": b,
            "dr": a.gap + a.r_b / math.sin(c.beta_c) * dsin,
            "p_o": self.p_o_at(b, p, d),
            "ddl_dp": -a.l0 * a.k1 * ca.sin(b) / c.cos_alpha * dbeta_dp,
            "dbeta_dp": dbeta_dp,
        }

    # ---------------------------------------------------------------- the solve
    @property
    def has_contact(self) -> bool:
        if self.law != "force-balance":
            return math.isfinite(self.const.P_c)
        return self.const.beta_lock is not None and math.isfinite(self.const.P_c)

    @cached_property
    def _seed_branch(self):
        """seed-printed only: beta and P_i(beta) tabulated from beta_c while P_i rises.

        The printed law is not consistent at contact (P_i(beta_c) differs from P_c)
        and may have no pole, so its contact branch is found numerically: it covers
        the pressures [P_i(beta_c), P_sup) and nothing else.
        """
        c = self.const
        b = ca.SX.sym("b")
        det, Ni = self._det_Ni(b)
        Pb = Ni / det
        f = ca.Function("f", [b], [Pb, ca.jacobian(Pb, b)])
        _, dP0 = (float(x) for x in f(c.beta_c))
        direction = 1.0 if dP0 > 0 else -1.0
        end = c.beta_lock if c.beta_lock is not None else ((math.pi / 2 - 1e-9) if direction > 0 else 1e-9)
        grid = c.beta_c + (end - c.beta_c) * (1 - np.geomspace(1, 1e-9, 20001))
        grid[0] = c.beta_c
        P = np.asarray(f.map(len(grid))(grid[None, :])[0]).ravel()
        ok = np.concatenate([[True], np.diff(P) > 0]) & np.isfinite(P)
        stop = int(np.argmin(ok)) if not ok.all() else len(grid)
        return grid[:stop], P[:stop], f

    def _seed_solve(self, p: np.ndarray) -> dict:
        grid, P, f = self._seed_branch
        lo, hi = float(P[0]), float(P[-1])
        bad = (p < lo) | (p > hi)
        if bad.any():
            raise ValueError(
                f"{self.source}: model = 'seed-printed' has no contact solution at P_i = {p[bad][0]:.6g} Pa: "
                f"its contact branch covers [{lo:.6g}, {hi:.6g}] Pa only (the printed equations are not "
                "consistent at contact, see docs/model.md)")
        b = np.interp(p, P, grid)
        for _ in range(4):
            Pb, dP = (np.asarray(x).ravel() for x in f.map(len(p))(b[None, :]))
            b = b - (Pb - p) / dP
        Pb, dP = (np.asarray(x).ravel() for x in f.map(len(p))(b[None, :]))
        a, c = self.act, self.const
        bs = ca.SX.sym("b")
        ps = ca.SX.sym("p")
        g = ca.Function("g", [bs, ps], [self.e_beta(bs), self.g_beta(bs), self.p_o_at(bs, ps)]).map(len(p))
        e, gg, po = (np.asarray(x).ravel() for x in g(b[None, :], p[None, :]))
        dbeta = 1 / dP
        return {"dl": a.l0 * e, "beta": b, "dr": gg, "p_o": po,
                "ddl_dp": -a.l0 * a.k1 * np.sin(b) / c.cos_alpha * dbeta, "dbeta_dp": dbeta}

    def safeguarded_newton(self, p, iters: int, u0=None):
        """Unrolled Newton in u, safeguarded by the bracket [0, 1] (CasADi SX, if_else only)."""
        c = self.const
        u_sym = ca.SX.sym("u")
        p_sym = ca.SX.sym("p")
        R, _ = self.residual(u_sym, p_sym)
        dR = ca.jacobian(R, u_sym)
        step = ca.Function("step", [u_sym, p_sym], [R, dR])
        u = self.first_guess(p) if u0 is None else u0
        lo, hi = 0 * p, 0 * p + 1
        for _ in range(iters):
            r, dr = step(u, p)
            same = r * c.s0 > 0  # R has the sign it has at u = 0: the root lies above u
            lo = ca.if_else(same, u, lo)
            hi = ca.if_else(same, hi, u)
            un = u - r / dr
            ok = ca.logic_and(un >= lo, un <= hi)
            u = ca.if_else(ok, un, 0.5 * (lo + hi))
        return u

    @cached_property
    def _stage0_fun(self) -> ca.Function:
        p = ca.SX.sym("p")
        out = self.stage0(p)
        return ca.Function("stage0", [p], [out[k] for k in FIELDS])

    @cached_property
    def _contact_fun(self) -> ca.Function:
        """P -> fields, through CasADi's rootfinder (Newton) started from the safeguarded solve."""
        u = ca.SX.sym("u")
        p = ca.SX.sym("p")
        R, _ = self.residual(u, p)
        rf = ca.rootfinder("contact", "newton", ca.Function("R", [u, p], [R]),
                           {"abstol": 1e-300, "abstolStep": 1e-15, "max_iter": 8, "error_on_fail": False})
        guess = ca.Function("guess", [p], [self.safeguarded_newton(p, PY_ITERS)])
        pm = ca.MX.sym("p")
        um = rf(guess(pm), pm)
        du_dp = ca.jacobian(um, pm)  # implicit function theorem, by CasADi
        # the (unsafeguarded) polish may leave the branch by an ulp at P_c: clamp the value only
        out = self.contact_outputs(ca.fmin(ca.fmax(um, 0), 1), pm, du_dp)
        return ca.Function("contact", [pm], [out[k] for k in FIELDS])

    def forward(self, p) -> dict[str, np.ndarray]:
        """Forward map and Jacobian at pressures ``p`` (scalar or array, Pa).

        Returns arrays for every field of MODEL.md plus ``stage``; at P_c exactly
        the contact stage is used (derivatives from above).
        """
        p = np.asarray(p, dtype=float)
        flat = np.atleast_1d(p).ravel()
        if not np.all(np.isfinite(flat)) or np.any(flat < 0):
            raise ValueError("pressures must be finite and non-negative (Pa)")
        stage = (flat >= self.const.P_c).astype(np.int8) if self.has_contact else np.zeros(flat.shape, np.int8)
        out = {k: np.empty(flat.shape) for k in FIELDS}
        a, c = self.act, self.const
        if c.eps0 != 0:
            # stage 0 leaves (0, 90) deg where cos(beta) = cos(alpha)(1 + eps0 P - k2/l0)/k1 reaches 1 or 0
            lim = [(a.k1 / c.cos_alpha - 1 + a.k2 / a.l0) / c.eps0, (a.k2 / a.l0 - 1) / c.eps0]
            p_lim = min(x for x in lim if x > 0) if any(x > 0 for x in lim) else math.inf
            bad = (stage == 0) & (flat >= p_lim)
            if bad.any():
                raise ValueError(f"{self.source}: before contact the braid angle leaves (0, 90) deg at "
                                 f"P_i = {p_lim:.6g} Pa: no solution at {flat[bad][0]:.6g} Pa")
        for s in (0, 1):
            idx = np.nonzero(stage == s)[0]
            if len(idx) == 0:
                continue
            if s == 1 and self.law != "force-balance":
                res = self._seed_solve(flat[idx])
                for k in FIELDS:
                    out[k][idx] = res[k]
                continue
            fun = self._stage0_fun if s == 0 else self._contact_fun
            res = fun.map(len(idx))(flat[idx][None, :])
            for k, r in zip(FIELDS, res):
                out[k][idx] = np.asarray(r).ravel()
        out["stage"] = stage
        return {k: v.reshape(p.shape) for k, v in out.items()}

    # --------------------------------------------------------------- the inverse
    @cached_property
    def _p_of_beta(self) -> ca.Function:
        b = ca.SX.sym("b")
        det, Ni = self._det_Ni(b)
        return ca.Function("p_of_beta", [b], [Ni / det])

    def inverse(self, dl) -> np.ndarray:
        """Lowest pressure P >= 0 with dl(P) = dl (explicit through section 5).

        Where no pressure reaches ``dl`` the result is NaN; the generated C
        instead clamps and reports a status.
        """
        a, c = self.act, self.const
        dl = np.asarray(dl, dtype=float)
        flat = np.atleast_1d(dl).ravel()
        res = np.full(flat.shape, np.nan)
        # stage 0: dl = l0 eps0 P, 0 <= P <= P_c
        if c.eps0 > 0:
            p0 = flat / (a.l0 * c.eps0)
            ok0 = (p0 >= 0) & (p0 <= c.P_c)
        else:
            p0 = np.zeros_like(flat)
            ok0 = flat == 0
        res[ok0] = p0[ok0]
        if self.has_contact:
            cb = c.cos_alpha * (1 + (flat - a.k2) / a.l0) / a.k1
            with np.errstate(invalid="ignore"):
                beta = np.arccos(cb)
            u = (beta - c.beta_c) / c.delta_beta
            ok1 = np.isfinite(u) & (u >= 0) & (u < 1) & ~ok0
            if ok1.any():
                pb = np.asarray(self._p_of_beta.map(int(ok1.sum()))(beta[ok1][None, :])).ravel()
                res[ok1] = np.where(pb >= c.P_c, pb, c.P_c)
        return res.reshape(dl.shape)


def model_of(scene: Scene) -> Model:
    """The model of a scene, validated (raises :class:`SceneError`)."""
    return Model(scene)
