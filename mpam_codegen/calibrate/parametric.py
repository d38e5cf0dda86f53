"""The force-balance model's displacement as CasADi functions of the actuator parameters.

:class:`~mpam_codegen.physics.model.Model` bakes one scene's numbers into its expressions;
a fit needs dl(P_i; q) and its derivative with respect to the parameters q themselves.
The expressions are the same sympy derivation (:mod:`mpam_codegen.physics.derivation`)
rebuilt on a CasADi vector q = (E, nu, r_i, r_b, gap, alpha_deg, l0, k1, k2):

* stage 0 (P_i < P_c(q)): dl = l0 eps0(q) P_i, closed form;
* stage 1: the braid angle on the contact branch beta = beta_c(q) + u (beta_lock(q) - beta_c(q)),
  u in [0, 1], is the root of R(u; P_i, q) = (det M(beta) P_i - N_i(beta)) / (E r_o^4)
  (MODEL.md section 5: for a fixed beta the system is affine in (P_i, P_o); R has no pole at
  the lock and changes sign on [0, 1]); dl = l0 (k1 cos beta / cos alpha - 1) + k2.

The root is found by a bracketed Newton iteration in numpy on CasADi-evaluated R and dR/du
(vectorized over the points); the parameter Jacobian follows from the implicit function
theorem, du/dq = -(dR/dq) / (dR/du), with every partial derivative taken by CasADi from the
expressions (no finite differences).  P_c, beta_c and beta_lock are expressions of q, so their
dependence on the parameters is in the Jacobian.
"""
from __future__ import annotations

import math
from functools import lru_cache

import casadi as ca
import numpy as np
import sympy as sp

from mpam_codegen.physics import derivation as dv
from mpam_codegen.physics.model import BRANCH_MIN
from mpam_codegen.spec import Actuator

#: The actuator values the functions take, in this order.
KEYS = ("E", "nu", "r_i", "r_b", "gap", "alpha_deg", "l0", "k1", "k2")

_CA = {"sin": ca.sin, "cos": ca.cos, "tan": ca.tan, "sqrt": ca.sqrt, "acos": ca.acos, "atan": ca.atan}


class Infeasible(ValueError):
    """Parameters for which the model has no solution at some data pressure."""


def q_of(act: Actuator) -> np.ndarray:
    return np.array([float(getattr(act, k)) for k in KEYS])


class Parametric:
    """dl(P_i; q) and d dl / dq for the force-balance law (build once: :func:`parametric`)."""

    def __init__(self):
        d = dv.derive("force-balance")
        q = ca.SX.sym("q", len(KEYS))
        E, nu, r_i, r_b, gap, alpha_deg, l0, k1, k2 = (q[i] for i in range(len(KEYS)))
        r_o = r_b - gap
        D = r_o**2 - r_i**2
        alpha = alpha_deg * (math.pi / 180)
        cos_a = ca.cos(alpha)
        syms = (dv.E, dv.nu, dv.r_i, dv.r_o, dv.r_b, dv.gap, dv.alpha, dv.l0, dv.k1, dv.k2, dv.D,
                dv.beta, dv.c, dv.beta_c)

        def cas(expr, beta=0.0, c=0.0, beta_c=0.0):
            f = sp.lambdify(syms, sp.sympify(expr), modules=[_CA, "math"])
            return f(E, nu, r_i, r_o, r_b, gap, alpha, l0, k1, k2, D, beta, c, beta_c)

        eps0 = cas(d.eps0_per_p)
        ur0 = cas(d.ur0_per_p)
        P_c = gap / ur0
        cos_rest = cos_a * (1 - k2 / l0) / k1
        cos_c = cos_a * (1 + eps0 * P_c - k2 / l0) / k1
        beta_c = ca.acos(cos_c)
        c_lock = cas(d.c_lock)
        beta_lock = ca.atan(1 / ca.sqrt(c_lock))
        self.f_const = ca.Function("const", [q], [P_c, beta_c, beta_lock, cos_rest, cos_c, c_lock, ur0])

        u = ca.SX.sym("u")
        p = ca.SX.sym("p")
        b = beta_c + u * (beta_lock - beta_c)
        c = (ca.cos(b) / ca.sin(b)) ** 2
        M = [[cas(d.M[i, j], b, c, beta_c) for j in range(2)] for i in range(2)]
        rhs = [cas(d.b[i], b, c, beta_c) for i in range(2)]
        det = M[0][0] * M[1][1] - M[0][1] * M[1][0]
        Ni = rhs[0] * M[1][1] - M[0][1] * rhs[1]
        R = (det * p - Ni) / (E * r_o**4)
        dRu = ca.jacobian(R, u)
        dl1 = l0 * (k1 * ca.cos(b) / cos_a - 1) + k2
        self.f_R = ca.Function("R", [u, p, q], [R, dRu])
        self.f_J1 = ca.Function("J1", [u, p, q], [dl1, b, dRu, ca.jacobian(R, q), ca.jacobian(dl1, u),
                                                  ca.jacobian(dl1, q), ca.jacobian(b, u), ca.jacobian(b, q)])
        dl0 = l0 * eps0 * p
        b0 = ca.acos(cos_a * (1 + eps0 * p - k2 / l0) / k1)
        self.f_J0 = ca.Function("J0", [p, q], [dl0, b0, ca.jacobian(dl0, q), ca.jacobian(b0, q),
                                               cos_a * (1 + eps0 * p - k2 / l0) / k1])
        self._maps: dict = {}

    def _map(self, f: ca.Function, n: int) -> ca.Function:
        key = (f.name(), n)
        if key not in self._maps:
            self._maps[key] = f.map(n)
        return self._maps[key]

    def constants(self, q) -> dict:
        P_c, beta_c, beta_lock, cos_rest, cos_c, c_lock, ur0 = (float(x) for x in self.f_const(q))
        return {"P_c": P_c, "beta_c": beta_c, "beta_lock": beta_lock, "cos_rest": cos_rest, "cos_c": cos_c,
                "c_lock": c_lock, "ur0": ur0}

    def check(self, q) -> dict:
        """The constants, or :class:`Infeasible` where the model (physics.model._check) has no branch."""
        c = self.constants(q)
        for label in ("cos_rest", "cos_c"):
            if not 0 < c[label] < 1:
                raise Infeasible(f"cos(beta) {label[4:]} = {c[label]:.6g} outside (0, 1)")
        if not (c["ur0"] > 0 and math.isfinite(c["P_c"]) and c["c_lock"] > 0):
            raise Infeasible("no contact")
        if abs(c["beta_lock"] - c["beta_c"]) < BRANCH_MIN:
            raise Infeasible("empty contact branch")
        return c

    def solve_u(self, p: np.ndarray, q, u0: np.ndarray | None = None) -> np.ndarray:
        """u on the contact branch at pressures ``p`` (all >= P_c(q)): bracketed Newton."""
        n = len(p)
        if n == 0:
            return np.zeros(0)
        F = self._map(self.f_R, n)
        P = p[None, :]

        def R(u):
            r, dr = F(u[None, :], P, q)
            return np.asarray(r).ravel(), np.asarray(dr).ravel()

        r_lo, _ = R(np.zeros(n))
        r_hi, _ = R(np.ones(n))
        # R(0) = det M(beta_c) (P_i - P_c) / (E r_o^4) and R(1) = -N_i(beta_lock) / (E r_o^4) have
        # opposite signs for P_i > P_c; at P_i = P_c (to rounding) R(0) may carry either sign: u = 0
        s_lo = -np.sign(r_hi)
        at_c = (np.sign(r_lo) != s_lo) & (np.abs(r_lo) <= 1e-9 * np.abs(r_hi))
        bad = ((np.sign(r_lo) != s_lo) & ~at_c) | ~np.isfinite(r_lo) | ~np.isfinite(r_hi) | (r_hi == 0)
        if bad.any():
            raise Infeasible(f"no root on the contact branch at P_i = {p[bad][0]:.6g} Pa")
        lo, hi = np.zeros(n), np.ones(n)
        u = np.full(n, 0.5) if u0 is None or len(u0) != n else np.clip(u0, 1e-3, 1 - 1e-3)
        r_lo = np.where(at_c, 0.0, r_lo)
        u = np.where(r_lo == 0, 0.0, u)
        hi = np.where(r_lo == 0, 0.0, hi)
        for _ in range(200):
            r, dr = R(u)
            same = np.sign(r) == s_lo
            lo = np.where(same, u, lo)
            hi = np.where(same, hi, u)
            with np.errstate(divide="ignore", invalid="ignore"):
                un = u - r / dr
            out = ~np.isfinite(un) | (un < lo) | (un > hi)
            un = np.where(out, 0.5 * (lo + hi), un)
            un = np.where(r == 0, u, un)
            step = np.abs(un - u)
            u = un
            if np.all(step <= 1e-15) or np.all((hi - lo) <= 1e-16):
                break
        else:
            raise Infeasible("contact solve did not converge")
        return u

    def evaluate(self, p: np.ndarray, q, u0: np.ndarray | None = None, jac: bool = True) -> dict:
        """dl, beta, stage at pressures ``p`` and (``jac``) their derivatives with respect to q (n x 9)."""
        p = np.asarray(p, float)
        q = np.asarray(q, float)
        c = self.check(q)
        stage = (p >= c["P_c"]).astype(np.int8)
        n = len(p)
        dl, beta = np.empty(n), np.empty(n)
        J, Jb = np.zeros((n, len(KEYS))), np.zeros((n, len(KEYS)))
        u = np.zeros(n)
        i0, i1 = np.nonzero(stage == 0)[0], np.nonzero(stage == 1)[0]
        if len(i0):
            out = self._map(self.f_J0, len(i0))(p[i0][None, :], q)
            cb = np.asarray(out[4]).ravel()
            if np.any(~((cb > 0) & (cb < 1))):
                raise Infeasible("the braid angle leaves (0, 90) deg before contact")
            dl[i0] = np.asarray(out[0]).ravel()
            beta[i0] = np.asarray(out[1]).ravel()
            J[i0] = np.asarray(out[2]).reshape(len(i0), len(KEYS))
            Jb[i0] = np.asarray(out[3]).reshape(len(i0), len(KEYS))
        if len(i1):
            uu = self.solve_u(p[i1], q, None if u0 is None else u0[i1])
            u[i1] = uu
            out = [np.asarray(x) for x in self._map(self.f_J1, len(i1))(uu[None, :], p[i1][None, :], q)]
            dl[i1] = out[0].ravel()
            beta[i1] = out[1].ravel()
            if jac:
                dRu = out[2].ravel()
                dRq = out[3].reshape(len(i1), len(KEYS))
                du_dq = -dRq / dRu[:, None]  # implicit function theorem
                J[i1] = out[5].reshape(len(i1), len(KEYS)) + out[4].ravel()[:, None] * du_dq
                Jb[i1] = out[7].reshape(len(i1), len(KEYS)) + out[6].ravel()[:, None] * du_dq
        return {"dl": dl, "beta": beta, "stage": stage, "u": u, "J": J, "J_beta": Jb, **c}


@lru_cache(maxsize=1)
def parametric() -> Parametric:
    """The one instance (building it costs ~0.1 s; it does not depend on the scene)."""
    return Parametric()
