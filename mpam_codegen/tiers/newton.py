"""The ``newton`` tier: the section 5 reduction, a degree-6 polynomial residual in v, safeguarded Newton.

See :mod:`mpam_codegen.tiers` for the description.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np
import sympy as sp

from ..physics import derivation as dv
from ..physics.model import Model
from ..spec import Scene
from ..targets.avr.cost import CYCLES as AVR_CYCLES
from . import newton_table
from .base import Tier, _select, _stage0_fun, s1_names, stage0_top

@dataclass(frozen=True)
class BranchPolynomial:
    """R(v, P) = A(v) P + B(v) on the branch, v in [0, 1]; coefficients low order first."""

    A: tuple[float, ...]
    B: tuple[float, ...]
    O: tuple[float, ...]  # P_o = O(v) / A(v) (Cramer, same normalisation)
    t_c: float
    tau: float  # t_lock - t_c
    K: float  # dP/dv at v = 0
    At: tuple[float, ...] = ()  # A(v) = (1 - v) At(v)


_BP_CACHE: dict = {}
_GUESS_CACHE: dict = {}


def branch_polynomial(model: Model) -> BranchPolynomial:
    """Derive A(v), B(v) with sympy at 40 digits (force-balance law only); memoized per actuator."""
    if model.act not in _BP_CACHE:
        _BP_CACHE[model.act] = _branch_polynomial(model)
    return _BP_CACHE[model.act]


def _branch_polynomial(model: Model) -> BranchPolynomial:
    if model.law != "force-balance":
        raise ValueError("the newton tier needs the force-balance law")
    d, c = model.der, model.const
    t, v = sp.symbols("t v")
    cos = (1 - t**2) / (1 + t**2)
    sin = 2 * t / (1 + t**2)
    M = d.M.subs(dv.c, cos**2 / sin**2)
    b = d.b.subs({sp.cos(dv.beta): cos, sp.sin(dv.beta): sin})
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    Ni = b[0] * M[1, 1] - M[0, 1] * b[1]
    No = M[0, 0] * b[1] - M[1, 0] * b[0]
    weight = sin**2 * (1 + t**2) ** 3
    num, den = sp.fraction(sp.cancel(sp.together((det * dv.P_i - Ni) * weight)))
    onum, oden = sp.fraction(sp.cancel(sp.together(No * weight)))
    vals = dv.values(model.act)
    vals[dv.beta_c] = sp.Float(c.beta_c, 40)
    num = sp.expand((num / den).subs(vals).evalf(40))
    onum = sp.expand((onum / oden).subs(vals).evalf(40))
    t_c = sp.tan(sp.Float(c.beta_c, 40) / 2)
    t_l = sp.tan(sp.Float(c.beta_lock, 40) / 2)
    tau = t_l - t_c
    shifted = sp.Poly(sp.expand(num.subs(t, t_c + tau * v)), v)
    A = [sp.Float(0, 40)] * (shifted.degree() + 1)
    B = list(A)
    for (k,), coef in shifted.terms():
        coef = sp.expand(coef)
        A[k] = coef.coeff(dv.P_i, 1)
        B[k] = coef.coeff(dv.P_i, 0)
    a0 = A[0]
    A_hp = [x / a0 for x in A]
    # A(1) = 0 exactly (det M = 0 at the lock): A(v) = (1 - v) At(v), synthetic division at 40 digits.
    # Near the lock A(v) is small and its Horner sum cancels; (1 - v) At(v) does not.
    n = len(A_hp) - 1
    At_hp = [sp.Float(0, 40)] * n  # A_k = At_k - At_{k-1}: top down
    At_hp[n - 1] = -A_hp[n]
    for k in range(n - 1, 0, -1):
        At_hp[k - 1] = At_hp[k] - A_hp[k]
    At = tuple(float(x.evalf(30)) for x in At_hp)
    A = tuple(float(x.evalf(30)) for x in A_hp)
    B = tuple(float((x / a0).evalf(30)) for x in B)
    opoly = sp.Poly(sp.expand(onum.subs(t, t_c + tau * v)), v)
    O = [0.0] * (opoly.degree() + 1)
    for (k,), coef in opoly.terms():
        O[k] = float((coef / a0).evalf(30))
    # dP/dv at (0, P_c): -(A'(0) P_c + B'(0)) / A(0)
    K = -(A[1] * c.P_c + B[1])
    return BranchPolynomial(A, B, tuple(O), float(t_c), float(tau), K, At)


def _horner(coefs, x):
    acc = coefs[-1]
    for a in reversed(coefs[:-1]):
        acc = acc * x + a
    return acc


def _deriv(coefs):
    return tuple(k * coefs[k] for k in range(1, len(coefs)))


def _coefficients(bp: BranchPolynomial, p):
    """C_k = A_k P + B_k and the coefficients of dR/dv, as SX (formed once per call)."""
    C = [a * p + b for a, b in zip(bp.A, bp.B)]
    dC = [(k * bp.A[k]) * p + (k * bp.B[k]) for k in range(1, len(C))]
    return C, dC


def newton_solve_sx(model: Model, bp: BranchPolynomial, p, iters: int, guess: "Guess | None" = None):
    """Unrolled, bracket-safeguarded Newton in v (SX); returns v after ``iters`` steps.

    The coefficients C_k = A_k P + B_k of R(v) are formed once; each step is
    then one Horner pass for R and one for R' and a division.
    """
    C, dC = _coefficients(bp, p)
    q = ca.fmax(p - model.const.P_c, 0)
    v = (guess or Guess.simple(bp)).sx(q)
    v = ca.fmin(ca.fmax(v, 0), 1)
    lo, hi = 0 * p, 0 * p + 1
    for _ in range(iters):
        r, dr = _horner(C, v), _horner(dC, v)
        above = r > 0  # A(0) = 1 > 0: R > 0 on the contact side of the root
        lo = ca.if_else(above, v, lo)
        hi = ca.if_else(above, hi, v)
        vn = v - r / dr
        ok = ca.logic_and(vn >= lo, vn <= hi)
        v = ca.if_else(ok, vn, 0.5 * (lo + hi))
    return v


@dataclass(frozen=True)
class Guess:
    """First guess v0 = s N(s) / D(s), s = q / Q, q = P - P_c >= 0, Q = p_max - P_c.

    N has degree n - 1 and D degree n, both with leading coefficient 1, so
    v0(0) = 0 and v0 -> 1 as q -> oo (the lock); D(0) = N(0) K / Q makes the
    slope at contact exact (dv/dP = 1/K).  n = 1 is v0 = q / (q + K).  The
    free coefficients are fitted by (reweighted) linear least squares against
    the converged branch over the scene's own range: a narrower range buys a
    better guess, hence fewer Newton steps.  Coefficients low order first.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    Q: float

    @property
    def degree(self) -> int:
        return len(self.den) - 1

    @staticmethod
    def simple(bp: BranchPolynomial, Q: float = 1.0) -> "Guess":
        return Guess((1.0,), (bp.K / Q, 1.0), Q)

    def sx(self, q):
        s = q * (1.0 / self.Q)
        return s * _horner(self.num, s) / _horner(self.den, s)

    def value(self, q):
        s = np.asarray(q, float) / self.Q
        return s * np.polyval(self.num[::-1], s) / np.polyval(self.den[::-1], s)

    @staticmethod
    def fit(model: Model, bp: BranchPolynomial, p_max: float, n: int) -> "Guess | None":
        c0 = model.const
        hi = max(p_max, c0.P_c * 1.001)
        Q = hi - c0.P_c
        if n == 1:
            return Guess.simple(bp, Q)
        s = np.concatenate([np.geomspace(1e-6, 1e-2, 100), np.linspace(0, 1, 801)[1:]])
        p = ca.SX.sym("p")
        f = ca.Function("v", [p], [newton_solve_sx(model, bp, p, 40)]).map(len(s))
        v = np.asarray(f((s * Q + c0.P_c)[None, :])).ravel()
        k = bp.K / Q
        w = np.ones_like(s)
        g = None
        for _ in range(4):
            # unknowns: n_0 .. n_{n-2}, d_1 .. d_{n-1};  d_0 = n_0 k
            cols = [v * k - s] + [-s ** (i + 1) for i in range(1, n - 1)] + [v * s**j for j in range(1, n)]
            A = np.column_stack(cols) * w[:, None]
            rhs = (s**n * (1 - v)) * w
            sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
            nums = [sol[0]] + list(sol[1:n - 1]) + [1.0]
            dens = [sol[0] * k] + list(sol[n - 1:]) + [1.0]
            g = Guess(tuple(float(x) for x in nums), tuple(float(x) for x in dens), float(Q))
            w = 1.0 / np.maximum(np.abs(np.polyval(dens[::-1], s)), 1e-300)
        ss = np.concatenate([s, np.geomspace(1, 1e6, 400)])
        den = np.polyval(np.array(g.den[::-1]), ss)
        vv = g.value(ss * Q)
        if np.any(den <= 0) or np.any(vv < -1e-3) or np.any(vv > 1.5) or not np.all(np.isfinite(vv)):
            return None
        return g


def _est_cycles(guess_degree: int, iters: int) -> float:
    """AVR cycles of the guess and the Newton steps (the AVR's cost table): to choose the guess degree."""
    c = AVR_CYCLES
    guess = (2 * guess_degree) * (c["mul"] + c["add"]) + c["div"] + c["mul"]
    step = 11 * (c["mul"] + c["add"]) + c["div"] + 4 * c["cmp"] + 4 * c["add"]
    return guess + iters * step


def choose_guess(model: Model, bp: BranchPolynomial, real: str, p_max: float) -> tuple[Guess, int, float]:
    """The guess degree (1-4) and iteration count with the least estimated cost (memoized)."""
    key = (model.act, real, p_max)
    if key not in _GUESS_CACHE:
        _GUESS_CACHE[key] = _choose_guess(model, bp, real, p_max)
    return _GUESS_CACHE[key]


def _choose_guess(model: Model, bp: BranchPolynomial, real: str, p_max: float) -> tuple[Guess, int, float]:
    best = None
    for n in (1, 2, 3, 4):
        g = Guess.fit(model, bp, p_max, n)
        if g is None:
            continue
        iters, err = choose_iterations(model, bp, real, p_max, g)
        cost = _est_cycles(n, iters)
        if best is None or cost < best[0]:
            best = (cost, g, iters, err)
    assert best is not None
    return best[1], best[2], best[3]


def _newton_outputs(model: Model, bp: BranchPolynomial, v, p) -> dict:
    """Every field from the solved v, with constants folded and one reciprocal of 1 + t^2.

    Differences from the contact point are formed without cancellation:
    t - t_c = tau v exactly, cos(beta) - cos(beta_c) = -2 (t - t_c)(t + t_c) / (w w_c),
    sin(beta) - sin(beta_c) = 2 (t - t_c)(1 - t t_c) / (w w_c), w = 1 + t^2.
    """
    a, c = model.act, model.const
    dt = bp.tau * v
    t = bp.t_c + dt
    # 2 / (2 w), not 1 / w: CasADi rewrites x * (1/w) into x / w, which costs a division per use
    iw = 2 / (2 * (1 + t * t))
    wc = 1 + bp.t_c**2
    _, dC = _coefficients(bp, p)
    A_v = (1 - v) * _horner(bp.At, v)
    dv_dp = -A_v / _horner(dC, v)
    # P_o = O(v) / A(v) = -P O(v) / B(v) at the root: the second form keeps its accuracy near the
    # lock, where A(v) -> 0 and float rounding of v is amplified by 1 / A.  With P_c = 0 (gap = 0)
    # O and B both vanish at v = 0: divide both by v.
    O, B = (bp.O[1:], bp.B[1:]) if model.const.P_c == 0 else (bp.O, bp.B)
    p_o = -p * _horner(O, v) / _horner(B, v)
    kc = a.l0 * a.k1 / c.cos_alpha
    dl_c = a.l0 * (a.k1 * math.cos(c.beta_c) / c.cos_alpha - 1) + a.k2
    return {
        "dl": dl_c + (-2 * kc / wc) * (dt * (t + bp.t_c) * iw),
        "beta": 2 * ca.atan(t),
        "dr": a.gap + (2 * a.r_b / (math.sin(c.beta_c) * wc)) * (dt * (1 - t * bp.t_c) * iw),
        "p_o": p_o,
        "ddl_dp": (-4 * kc * bp.tau) * (t * iw * iw * dv_dp),
        "dbeta_dp": (2 * bp.tau) * (iw * dv_dp),
    }


def choose_iterations(model: Model, bp: BranchPolynomial, real: str, p_max: float,
                      guess: Guess | None = None) -> tuple[int, float]:
    """Smallest iteration count whose v matches the converged v to the real type's need.

    Checked in double on a dense grid over the contact part of the range (the C
    clamps its input to the range), log-spaced near P_c and uniform: |v_N - v| <=
    1e-15 for double, 2e-8 for float (float's own rounding of v is ~6e-8).
    Returns (iterations, worst |v_N - v_converged|).
    """
    c = model.const
    hi = max(p_max, c.P_c) * 1.001
    grid = np.unique(np.concatenate([
        c.P_c + np.geomspace(1e-9, 1, 2000) * (hi - c.P_c),
        np.linspace(c.P_c, hi, 4001)]))
    p = ca.SX.sym("p")
    conv = ca.Function("c", [p], [newton_solve_sx(model, bp, p, 40, guess)]).map(len(grid))
    v_ref = np.asarray(conv(grid[None, :])).ravel()
    tol = 1e-15 if real == "double" else 2e-8
    for n in range(1, 30):
        f = ca.Function("n", [p], [newton_solve_sx(model, bp, p, n, guess)]).map(len(grid))
        err = float(np.max(np.abs(np.asarray(f(grid[None, :])).ravel() - v_ref)))
        if err <= tol:
            return n, err
    raise RuntimeError("the safeguarded Newton iteration did not converge in 30 steps")


class NewtonTier(Tier):
    """The ``newton`` tier's data (see :func:`newton_tier`); ``name`` is ``newton:N`` for a fixed N."""

    def describe(self) -> str:
        if "guess" not in self.info:  # no contact stage
            return self.name
        if self.s1_nodes is not None:
            nt = self.s1_nodes
            step = "Halley step" if nt.order == 2 else "third-order step"
            where = "evenly in p" if nt.kx == 0 else "evenly in (p - p_lo) / (p - p_lo + dP/dv at contact)"
            return (f"{self.name} (first guess: the nearest of {nt.K + 1} nodes on the branch, spaced {where}, a "
                    f"table in program memory on the AVR; then one {step} on the degree-{self.info['degree']} "
                    "residual in v, A, R' and O/B at v from the node's Taylor rows; dl and dr from t = "
                    "tan(beta/2); beta = beta_j + asin(sin(beta - beta_j)) by its series, no transcendental "
                    "call)")
        it, g = self.info["iterations"], self.info["guess"]
        return (f"{self.name} (first guess: degree-{g.degree} rational in P, then {it} safeguarded Newton "
                f"step{'' if it == 1 else 's'} on the degree-{self.info['degree']} residual in v)")

    def label(self) -> str:
        if self.s1_nodes is not None:
            return f"{self.name} ({self.s1_nodes.K + 1} nodes, 1 step)"
        if self.name == "newton" and "iterations" in self.info:
            return f"{self.name} ({self.info['iterations']} Newton steps)"
        return self.name


def newton_tier(scene: Scene, model: Model, iters: int | None = None) -> Tier:
    name, fields = scene.name, scene.outputs.fields
    s0 = _stage0_fun(model, name, fields, scene.target.real, stage0_top(scene, model))
    if not model.has_contact:
        return NewtonTier("newton", fields, s0, None, None, {"iterations": 0})
    bp = branch_polynomial(model)
    guess, auto_iters, err = choose_guess(model, bp, scene.target.real, scene.range.p_max)
    info = {"convergence": err, "auto_iterations": auto_iters}
    tabled = iters is None and tiered_guess(scene)  # newton:N keeps the rational guess and N steps
    if iters is None:
        iters = auto_iters
    info.update({"degree": len(bp.A) - 1, "guess": guess, "iterations": iters})
    p = ca.SX.sym("p")
    nodes = None
    p_lo = max(model.const.P_c, scene.range.p_min)
    if tabled and scene.range.p_max > p_lo:
        # float: the first guess from a node table, one step (issue 14; tiers/newton_table.py)
        nodes = newton_table.node_table(model, bp, p_lo, scene.range.p_max, scene.target.real)
    if nodes is not None:
        row = ca.SX.sym("row", len(newton_table.ROW))
        out = newton_table.table_outputs(model, bp, p, [row[i] for i in range(len(newton_table.ROW))], nodes.order)
        s1 = ca.Function(f"{name}_s1n", [p, row], _select(out, s1_names(scene)), ["p", "row"], s1_names(scene))
        info.update({"nodes": nodes.K + 1, "node_v_error": nodes.v_err, "iterations": 1})
    else:
        v = newton_solve_sx(model, bp, p, iters, guess)
        s1 = ca.Function(f"{name}_s1", [p], _select(_newton_outputs(model, bp, v, p), s1_names(scene)), ["p"],
                         s1_names(scene))
    inv1 = None
    if scene.outputs.inverse:
        dl = ca.SX.sym("dl")
        a, c = model.act, model.const
        # v from dl without cancellation (the branch may be 1e-4 rad long): cos(beta) is affine in
        # dl, so cos(beta) - cos(beta_c) is formed from dl - dl_c; t^2 - t_c^2 from that, t - t_c too
        dl_c = a.l0 * (a.k1 * math.cos(c.beta_c) / c.cos_alpha - 1) + a.k2
        cb_c = math.cos(c.beta_c)
        dcb = c.cos_alpha / (a.k1 * a.l0) * (dl - dl_c)
        cb = ca.fmin(ca.fmax(cb_c + dcb, -0.999999), 0.999999)
        t = ca.sqrt((1 - cb) / (1 + cb))
        vv = (-2 * dcb / ((1 + cb) * (1 + cb_c)) / (t + bp.t_c)) / bp.tau
        pp = -_horner(bp.B, vv) / ((1 - vv) * _horner(bp.At, vv))
        # dp/ddl: the search's first correction (emit: actuator_inverse.c.j2)
        inv1 = ca.Function(f"{name}_inv1", [dl], [pp, vv, ca.jacobian(pp, dl)], ["dl"], ["p", "v", "dpdl"])
    tier = NewtonTier("newton", fields, s0, s1, inv1, info)
    tier.s1_nodes = nodes
    return tier


def tiered_guess(scene: Scene) -> bool:
    """Whether ``newton`` takes its first guess from a node table: float scenes (a double scene's
    root needs 1e-15, which a table of nearest nodes and one step do not reach in a few KiB)."""
    return scene.target.real == "float"


