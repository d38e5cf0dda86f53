"""Symbolic derivation of the MPAM model with sympy (MODEL.md sections 2-5).

Everything the numeric model evaluates starts here, as sympy expressions in
the scene's parameters:

* the thick cylinder in stress form (eps_z and u_r(r_o) from P_i, P_o, C);
* the axial stress C of each law (``force-balance``, ``seed-printed``);
* the contact equations (12) and (13), which for a fixed beta are affine in
  (P_i, P_o): the 2x2 matrix M(beta) and right-hand side b(beta) of
  ``M [P_i, P_o]^T = b``, its determinant, and the explicit Cramer forms of
  P_i(beta) and P_o(beta) (section 5);
* the locking angle from det M = 0 (det is affine in c = cot^2 beta);
* stage 0 (P_o = 0) in closed form: eps_z, u_r, the contact pressure P_c.

``model.py`` turns these into CasADi expressions with the numbers of a scene
substituted; ``docs.py`` prints them into docs/model.md.  One source, so the
documentation shows exactly what is solved.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import sympy as sp

# parameters
E, nu, r_i, r_o, r_b, gap, alpha, l0, k1, k2 = sp.symbols("E nu r_i r_o r_b delta alpha l_0 k_1 k_2", positive=True)
# unknowns and state
P_i, P_o, beta, beta_c, C = sp.symbols("P_i P_o beta beta_c C", real=True)
c = sp.Symbol("c", positive=True)  # cot^2 beta

#: D = r_o^2 - r_i^2 is kept as a symbol: the rows of (12)-(13) are scaled by D E
#: and it cancels, leaving polynomials in the radii.
D = sp.Symbol("D", positive=True)
D_value = r_o**2 - r_i**2

PARAMS = (E, nu, r_i, r_o, r_b, gap, alpha, l0, k1, k2)


@dataclass(frozen=True)
class Derivation:
    """The model's symbolic pieces for one axial law."""

    law: str
    A: sp.Expr
    Bp: sp.Expr
    C: sp.Expr  # axial stress in contact, in P_i, P_o, beta
    C0: sp.Expr  # axial stress before contact (P_o = 0), in P_i
    eps_z: sp.Expr  # in P_i, P_o, C
    u_r: sp.Expr  # u_r(r_o) in P_i, P_o, C
    e_beta: sp.Expr  # right side of (13): k1 cos(beta)/cos(alpha) - 1 + k2/l0
    g_beta: sp.Expr  # right side of (12): delta + r_b (sin beta / sin beta_c - 1)
    M: sp.Matrix  # M [P_i, P_o]^T = b, rows (13), (12)/r_o, both scaled by D E
    b: sp.Matrix
    det: sp.Expr  # det M, in c = cot^2 beta (force-balance) or beta
    Ni: sp.Expr  # Cramer numerator of P_i
    No: sp.Expr  # Cramer numerator of P_o
    c_lock: sp.Expr | None  # cot^2 of the locking angle (force-balance)
    eps0_per_p: sp.Expr  # stage 0: eps_z / P_i
    ur0_per_p: sp.Expr  # stage 0: u_r(r_o) / P_i
    P_c: sp.Expr  # contact pressure
    lame_check: sp.Expr  # u_r(stress form) - u_r(displacement form), simplifies to 0


def _stress_form(A, Bp, Cs):
    eps = (Cs - 2 * nu * A) / E
    ur = r_o * ((1 - nu) * A + (1 + nu) * Bp - nu * Cs) / E
    return eps, ur


def _lame_check(A, Bp, Cs):
    """u_r(r_o) from the displacement (Lame) form minus the stress form; zero identically."""
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    c1, c2, c3 = sp.symbols("c1 c2 c3")
    # tau_rr = (lam+2mu) du/dr + lam u/r + lam eps_z ; tau_zz = lam (du/dr + u/r) + (lam+2mu) eps_z
    r = sp.Symbol("r", positive=True)
    u = c1 * r + c2 / r
    trr = (lam + 2 * mu) * sp.diff(u, r) + lam * u / r + lam * c3
    tzz = lam * (sp.diff(u, r) + u / r) + (lam + 2 * mu) * c3
    Pi_, Po_ = sp.symbols("Pi_ Po_")
    sol = sp.solve(
        [trr.subs(r, r_i) + Pi_, trr.subs(r, r_o) + Po_, tzz - Cs.subs({P_i: Pi_, P_o: Po_})],
        [c1, c2, c3],
        dict=True,
    )[0]
    ur_disp = (c1 * r_o + c2 / r_o).subs(sol).subs({Pi_: P_i, Po_: P_o})
    _, ur = _stress_form(A, Bp, Cs)
    return sp.simplify((ur_disp - ur).subs(D, D_value))


@lru_cache(maxsize=None)
def derive(law: str = "force-balance", check_lame: bool = False) -> Derivation:
    """Derive every symbolic piece of the model for the axial ``law``."""
    A = (P_i * r_i**2 - P_o * r_o**2) / D
    Bp = (P_i - P_o) * r_i**2 / D
    if law == "force-balance":
        Cs = (P_i * r_i**2 - 2 * r_o**2 * P_o * c) / D
        C0 = P_i * r_i**2 / D
    elif law == "seed-printed":
        # (2), (6), (7) as printed: C = +P_s = P_a^b + P_a^{P_i}
        Cs = P_i * (3 * sp.cos(beta) ** 2 - 1) / sp.sin(alpha) ** 2 + P_i * r_o**2 / D
        C0 = P_i * r_o**2 / D
    else:
        raise ValueError(f"unknown axial law {law!r}")
    eps, ur = _stress_form(A, Bp, Cs)
    e_beta = k1 * sp.cos(beta) / sp.cos(alpha) - 1 + k2 / l0
    g_beta = gap + r_b * (sp.sin(beta) / sp.sin(beta_c) - 1)
    # rows scaled by D E so the entries are polynomials in the radii
    eqs = [sp.expand((eps - e_beta) * D * E), sp.expand((ur - g_beta) * D * E / r_o)]
    M, b = sp.linear_eq_to_matrix(eqs, [P_i, P_o])
    M = M.applyfunc(lambda x: sp.collect(sp.factor(x), c))
    b = b.applyfunc(lambda x: sp.collect(sp.expand(x), (D, E)))
    det = sp.factor(M.det())
    Ni = sp.collect(sp.expand(b[0] * M[1, 1] - M[0, 1] * b[1]), [c, D * E])
    No = sp.collect(sp.expand(M[0, 0] * b[1] - M[1, 0] * b[0]), D * E)
    c_lock = None
    if law == "force-balance":
        (c_lock,) = sp.solve(det, c)
        c_lock = sp.factor(c_lock)
    # stage 0: P_o = 0, C = C0
    eps0, ur0 = _stress_form(A.subs(P_o, 0), Bp.subs(P_o, 0), C0)
    eps0_per_p = sp.factor(sp.simplify(eps0 / P_i))
    ur0_per_p = sp.factor(sp.simplify((ur0 / P_i).subs(D, D_value)))
    P_c = sp.factor(gap / ur0_per_p)
    lame = _lame_check(A, Bp, Cs) if check_lame else sp.Integer(0)
    return Derivation(law, A, Bp, Cs, C0, eps, ur, e_beta, g_beta, M, b, det, Ni, No, c_lock,
                      eps0_per_p, ur0_per_p, P_c, lame)


def values(act, exact: bool = False) -> dict:
    """Substitution dictionary for an :class:`~mpam_codegen.scene.Actuator`.

    The numbers are sympy Floats at 40 digits made from the scene's exact
    doubles, with r_o = r_b - gap and D = r_o^2 - r_i^2 formed exactly, so
    ``evalf`` gives correctly rounded constants (P_c above all).  With
    ``exact`` they are the doubles' exact rationals: then 1 - 2 nu is 0 for
    nu = 0.5, not a residue of 1e-190 (used for the stage-0 constants).
    """
    F = (lambda x: sp.Rational(x)) if exact else (lambda x: sp.Float(x, 40))  # noqa: E731
    ro = F(act.r_b) - F(act.gap)
    return {D: ro**2 - F(act.r_i) ** 2, E: F(act.E), nu: F(act.nu), r_i: F(act.r_i), r_o: ro, r_b: F(act.r_b),
            gap: F(act.gap), alpha: sp.pi * F(act.alpha_deg) / 180, l0: F(act.l0), k1: F(act.k1), k2: F(act.k2)}
