"""The ``generic`` tier: the 2-D contact system solved by CasADi's fast_newton, the Jacobian by the IFT."""
from __future__ import annotations

import math

import casadi as ca

from ..physics.model import Model
from ..spec import Scene
from .base import Tier, _select, _stage0_fun, s1_names, stage0_top
from .newton import Guess, branch_polynomial

class GenericTier(Tier):
    """The ``generic`` tier's data (see :func:`generic_tier`)."""

    def describe(self) -> str:
        if "tolerance" not in self.info:
            return self.name
        return (f"{self.name} (CasADi fast_newton on the 2-D system, residual tolerance {self.info['tolerance']}, "
                f"step tolerance {self.info['tolerance_step']}, at most {self.info['max_iter']} steps)")


def generic_tier(scene: Scene, model: Model) -> Tier:
    name, fields = scene.name, scene.outputs.fields
    s0 = _stage0_fun(model, name, fields, scene.target.real, stage0_top(scene, model))
    if not model.has_contact:
        return GenericTier("generic", fields, s0, None, None, {})
    a, c = model.act, model.const
    DE = (a.r_o**2 - a.r_i**2) * a.E
    # unknowns: u = (beta - beta_c) / (beta_lock - beta_c) and w = P_o / p_max, both O(1) on the
    # branch, and the rows scaled by their change along the branch.  The concessions to float and
    # to the hard cases: beta is carried as its offset from the contact angle and cos/sin
    # differences are formed without cancellation (cos(b_c + d) - cos b_c = -2 sin(b_c + d/2)
    # sin(d/2)); the solve starts from a rational guess u0(q), q = P - P_c (the newton tier's,
    # degree 2), not at the contact point itself, from where fast_newton leaves the branch for
    # thin walls and far pressures.  Everything else is as a CasADi user
    # writes it: the 2-D system (12)-(13), fast_newton, the implicit function theorem.
    x = ca.SX.sym("x", 2)
    ps = ca.SX.sym("p")

    def diffs(dd):
        h = ca.sin(dd / 2)
        return -2 * ca.sin(c.beta_c + dd / 2) * h, 2 * ca.cos(c.beta_c + dd / 2) * h

    e_c = a.k1 * math.cos(c.beta_c) / c.cos_alpha - 1 + a.k2 / a.l0
    kc, kr = a.k1 / c.cos_alpha, a.r_b / math.sin(c.beta_c)
    dcos_l, dsin_l = (float(x_) for x_ in diffs(ca.DM(c.delta_beta)))
    s1_, s2_ = abs(kc * dcos_l), abs(kr * dsin_l / a.r_o)  # change of each row's rhs along the branch
    p_scale = max(scene.range.p_max, c.P_c)
    dcos, dsin = diffs(c.delta_beta * x[0])
    M, _ = model._entries(c.beta_c + c.delta_beta * x[0])
    Po = p_scale * x[1]
    F = ca.vertcat(((M[0][0] * ps + M[0][1] * Po) / DE - (e_c + kc * dcos)) / s1_,
                   ((M[1][0] * ps + M[1][1] * Po) / DE - (a.gap + kr * dsin) / a.r_o) / s2_)
    real = scene.target.real
    tol, tol_step = (1e-14, 1e-8) if real == "double" else (1e-7, 1e-4)
    opts = {"abstol": tol, "abstolStep": tol_step, "max_iter": 50, "error_on_fail": False}
    rf = ca.rootfinder(f"{name}_rf", "fast_newton", ca.Function("F", [x, ps], [F]), opts)
    pm = ca.MX.sym("p")
    q = ca.fmax(pm - c.P_c, 0)
    bp = branch_polynomial(model)
    guess = Guess.fit(model, bp, scene.range.p_max, 2) or Guess.simple(bp, max(scene.range.p_max - c.P_c, 1.0))
    sol = rf(ca.vertcat(ca.fmin(guess.sx(q), 1), 0), pm)
    dsol = ca.jacobian(sol, pm)  # implicit function theorem; same function, so the solve is shared
    d, po = c.delta_beta * sol[0], p_scale * sol[1]
    b = c.beta_c + d
    dbeta = c.delta_beta * dsol[0]
    dc, ds = diffs(d)
    out = {
        "dl": a.l0 * (e_c + kc * dc),
        "beta": b,
        "dr": a.gap + kr * ds,
        "p_o": po,
        "ddl_dp": -a.l0 * a.k1 * ca.sin(b) / c.cos_alpha * dbeta,
        "dbeta_dp": dbeta,
    }
    s1 = ca.Function(f"{name}_s1", [pm], _select(out, s1_names(scene)), ["p"], s1_names(scene))
    inv1 = None
    if scene.outputs.inverse:
        dl = ca.SX.sym("dl")
        # beta - beta_c from dl without cancellation: cos(beta) is affine in dl
        dl_c = a.l0 * e_c
        cb_c, sb_c = math.cos(c.beta_c), math.sin(c.beta_c)
        dcb = c.cos_alpha / (a.k1 * a.l0) * (dl - dl_c)
        cb = ca.fmin(ca.fmax(cb_c + dcb, -1), 1)
        dsb = -dcb * (cb + cb_c) / (ca.sqrt(1 - cb * cb) + sb_c)
        u = ca.asin(dsb * cb_c - dcb * sb_c) / c.delta_beta
        det, Ni, _ = model.det_ni(u)
        inv1 = ca.Function(f"{name}_inv1", [dl], [Ni / det, u], ["dl"], ["p", "v"])
    return GenericTier("generic", fields, s0, s1, inv1, {"max_iter": 50, "tolerance": tol, "tolerance_step": tol_step})


