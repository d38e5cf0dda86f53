"""The ``newton`` tier's piecewise first guess: nodes on the branch, one Halley step from the nearest (issue 14).

The contact stage's range [P_lo, P_hi] is cut into K equal intervals; node j sits at
P_j = P_lo + j (P_hi - P_lo) / K (as a float) and at v_j, the root of R(v, P_j) = A(v) P_j + B(v)
there (as a float).  At each node the table holds, computed at 40 digits at those two floats,
the Taylor coefficients of the section 5 polynomials about v_j:

    a_k = A^(k)(v_j) / k!,  b_k = B^(k)(v_j) / k!,  o_k = O^(k)(v_j) / k!     (k = 0 .. 3)

and r_j = R(v_j, P_j), the node's own residual (tiny: v_j and P_j are rounded).  A call finds the
nearest node from the pressure alone (``j = (int)((p - P_lo) K / (P_hi - P_lo) + 1/2)``, no search),
reads its row from program memory, and takes one Halley step on the exact residual:

    R0 = a_0 (p - P_j) + r_j,  R1 = a_1 p + b_1,  R2 = a_2 p + b_2     (R and R'/1!, R''/2! at v_j)
    d1 = -R0 / R1,  delta = d1 - (R2 / R1) d1^2,  v = v_j + delta

(R0 without cancellation: p - P_j is exact near the node).  K is the least of :data:`NODE_COUNTS`
for which this v matches the converged root to 2e-8 over a dense grid of the range, so the step
reaches float precision from every node; the polynomials the outputs need at v (A for the Jacobian,
R' = P A' + B', O and B for P_o) come from the same rows as their Taylor sums about v_j to degree 3,
whose remainder over |delta| <= the half spacing is checked below 1e-9 of the exact polynomial.
dl, dr and beta are the closed forms in t = t_c + tau v of :func:`newton._newton_outputs` (beta as
beta_c + asin(sin(beta - beta_c)), sin(beta - beta_c) from the cancellation-free differences),
no iteration and one transcendental call.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import mpmath as mp
import numpy as np

from ..physics.model import Model

#: Node counts the tier tries, fewest first.
NODE_COUNTS = (8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512)
#: Largest table (bytes of flash): avr-gcc's objects are below 32 KiB, and the AVR reads the table
#: from the low 64 KiB of flash.
MAX_TABLE_BYTES = 20480
#: Tolerances of the build-time checks (double, against the converged root and the exact polynomials).
V_TOL = {"float": 2e-8, "double": 1e-15}
TAYLOR_TOL = {"float": 2e-8, "double": 1e-15}
#: One row: the node's pressure and root, its residual; Taylor coefficients of A (a), of B from the
#: first (b_0 is not needed), of rho = O / B (P_o = -P rho; with P_c = 0, O / v over B / v: both vanish
#: at v = 0); the node's beta, sin(beta_c - beta_j) and 2 cos(beta_j) / w_c, 2 sin(beta_j) / w_c.
ROW = ("P", "v", "r", "a0", "a1", "a2", "a3", "b1", "b2", "b3", "rho0", "rho1", "rho2", "rho3",
       "beta", "sbc", "kc", "ks")
DEG = 3
#: The step's order (2: Halley; 3: one more term, a quarter of the nodes for 800 more AVR cycles).
ORDER = 2


@dataclass(frozen=True)
class NodeTable:
    """The nodes of the first guess: K + 1 rows of :data:`ROW` floats over [p_lo, p_hi]."""

    K: int
    p_lo: float
    p_hi: float
    rows: tuple[tuple[float, ...], ...]
    v_err: float  # worst |v - v_converged| of the step over the check grid (double)
    taylor_err: float  # worst normalized remainder of the Taylor sums and beta's series
    kx: float = 0.0  # 0: nodes uniform in p; else uniform in xi = s / (s + kx), s = p - p_lo
    order: int = 2  # the step's order (step_sx)

    columns: tuple[str, ...] = ROW

    @property
    def scale(self) -> float:
        """Node coordinate per unit of p - p_lo (uniform) or of xi (mapped)."""
        return _layout(self.K, self.p_lo, self.p_hi, self.kx)[1]

    @property
    def table_bytes(self) -> int:
        return 4 * len(ROW) * len(self.rows)

    def index(self, p) -> np.ndarray:
        """The nearest node of each pressure, as the C finds it (double)."""
        return _index(np.asarray(p, float), self.K, self.p_lo, self.p_hi, self.kx)


def _layout(K: int, p_lo: float, p_hi: float, kx: float) -> tuple[np.ndarray, float]:
    """(the nodes' pressures, the locate's scale) of K + 1 nodes uniform in p (kx = 0) or in
    xi = s / (s + kx), s = p - p_lo: nodes dense where v(p) is steep, near the contact point, whose
    slope kx = dP/dv there sets (v is about s / (s + kx) as the rational first guess has it)."""
    span = p_hi - p_lo
    if kx == 0:
        return p_lo + np.arange(K + 1) * (span / K), K / span
    xi_max = span / (span + kx)
    xi = np.arange(K + 1) * (xi_max / K)
    return p_lo + kx * xi / (1 - xi), K / xi_max


def _index(p: np.ndarray, K: int, p_lo: float, p_hi: float, kx: float) -> np.ndarray:
    _, scale = _layout(K, p_lo, p_hi, kx)
    s = p - p_lo
    y = (s if kx == 0 else s / (s + kx)) * scale + 0.5
    return np.clip(np.floor(y).astype(int), 0, K)


def _poly_taylor(coefs, v0, deg: int = DEG):
    """Taylor coefficients (mpmath) of a polynomial (low order first) about v0, up to degree ``deg``."""
    out = []
    c = [mp.mpf(x) for x in coefs]
    for k in range(deg + 1):
        # k-th derivative / k!: sum_n C(n, k) c_n v0^(n-k)
        out.append(mp.fsum(math.comb(n, k) * c[n] * v0 ** (n - k) for n in range(k, len(c))))
    return out


def _roots(bp, P: np.ndarray, v_guess: np.ndarray) -> np.ndarray:
    """:func:`_root` for arrays (Newton from nearby guesses, bracketed to [0, 1], vectorized)."""
    A, B = np.array(bp.A[::-1]), np.array(bp.B[::-1])
    dA, dB = np.polyder(A), np.polyder(B)
    P = np.asarray(P, float)
    v = np.clip(np.asarray(v_guess, float), 0.0, 1.0)
    for _ in range(60):
        r = np.polyval(A, v) * P + np.polyval(B, v)
        d = np.polyval(dA, v) * P + np.polyval(dB, v)
        vn = np.clip(v - r / d, 0.0, 1.0)
        done = np.max(np.abs(vn - v)) <= 1e-17
        v = vn
        if done:
            break
    return v


def _root(bp, P: float, v_guess: float) -> float:
    """The branch root of R(v, P) in double (Newton from a nearby root, bracketed to [0, 1])."""
    A, B = np.array(bp.A[::-1]), np.array(bp.B[::-1])
    dA, dB = np.polyder(A), np.polyder(B)
    v = v_guess
    for _ in range(60):
        r = np.polyval(A, v) * P + np.polyval(B, v)
        d = np.polyval(dA, v) * P + np.polyval(dB, v)
        vn = min(max(v - r / d, 0.0), 1.0)
        if abs(vn - v) <= 1e-17:
            v = vn
            break
        v = vn
    return float(v)


def _ratio_polys(bp, model: Model):
    """O / v^m and B / v^m (low order first), m = 1 when P_c = 0."""
    return (bp.O[1:], bp.B[1:]) if model.const.P_c == 0 else (bp.O, bp.B)


def _rows(model: Model, bp, p_lo: float, p_hi: float, K: int, real: str,
          exact: bool = True, kx: float = 0.0) -> list[tuple[float, ...]]:
    """The K + 1 rows; ``exact``: Taylor coefficients at 40 digits (else double, for the search of K;
    the residual r_j is always taken at 40 digits: it is the difference of nearly equal terms)."""
    ft = np.float32 if real == "float" else np.float64
    O, Bq = _ratio_polys(bp, model)
    rows = []
    v_prev = 0.0
    nodes, _ = _layout(K, p_lo, p_hi, kx)
    with mp.workdps(40):
        for j in range(K + 1):
            P = float(ft(nodes[j]))
            vj = float(ft(_root(bp, P, v_prev))) if (j > 0 or p_lo > 0) else 0.0
            v_prev = vj
            if exact:
                vm = mp.mpf(vj)
                a, b, o, q = (_poly_taylor(x, vm) for x in (bp.A, bp.B, O, Bq))
            else:
                a, b, o, q = (_poly_taylor_d(x, vj) for x in (bp.A, bp.B, O, Bq))
            r = mp.mpf(a[0]) * mp.mpf(P) + mp.mpf(b[0]) if exact else \
                mp.fsum(mp.mpf(x) * mp.mpf(vj) ** n for n, x in enumerate(bp.A)) * mp.mpf(P) + \
                mp.fsum(mp.mpf(x) * mp.mpf(vj) ** n for n, x in enumerate(bp.B))
            rho = _series_ratio([mp.mpf(x) for x in o], [mp.mpf(x) for x in q])
            tj = mp.mpf(bp.t_c) + mp.mpf(bp.tau) * mp.mpf(vj)
            bj = 2 * mp.atan(tj)
            wc = 1 + mp.mpf(bp.t_c) ** 2
            beta_c = 2 * mp.atan(mp.mpf(bp.t_c))
            rows.append(tuple(float(x) for x in [P, vj, r, *a, *b[1:], *rho, bj, mp.sin(beta_c - bj),
                                                 2 * mp.cos(bj) / wc, 2 * mp.sin(bj) / wc]))
    return rows


def _series_ratio(o, q, deg: int = DEG) -> list:
    """Taylor coefficients of o(d) / q(d) from those of o and q (power-series division)."""
    out = []
    for k in range(deg + 1):
        out.append((o[k] - sum(out[i] * q[k - i] for i in range(k))) / q[0])
    return out


def _poly_taylor_d(coefs, v0: float, deg: int = DEG) -> list[float]:
    """:func:`_poly_taylor` in double."""
    c = np.asarray(coefs, float)
    return [float(sum(math.comb(n, k) * c[n] * v0 ** (n - k) for n in range(k, len(c)))) for k in range(deg + 1)]


def step_sx(p, row, order: int = 2):
    """delta and the row's values (SX): the step of the module docstring.

    ``order`` 2 is Halley's d = d1 (1 - q d1), d1 = -R0 / R1, q = R2 / R1, error O(d1^3); 3 adds the
    next term of the inverse series of the local cubic R0 + R1 d + R2 d^2 + R3 d^3 = 0,
    d = d1 (1 - d1 (q - d1 (2 q^2 - r))), r = R3 / R1, error O(d1^4).  One division either way.
    """
    g = dict(zip(ROW, row))
    R0 = g["a0"] * (p - g["P"]) + g["r"]
    R1 = g["a1"] * p + g["b1"]
    R2 = g["a2"] * p + g["b2"]
    R3 = g["a3"] * p + g["b3"]
    inv = 2 / (2 * R1)  # (CasADi turns x * (1 / y) into x / y: a division per use)
    d1 = -R0 * inv
    q = R2 * inv
    if order == 2:
        return d1 * (1 - d1 * q), g, R1, R2, R3
    r = R3 * inv
    delta = d1 * (1 - d1 * (q - d1 * (2 * q * q - r)))
    return delta, g, R1, R2, R3


def _taylor(cs, d):
    acc = cs[-1]
    for c in reversed(cs[:-1]):
        acc = acc * d + c
    return acc


def polys_at(p, delta, g, R1, R2, R3):
    """A(v), R'(v) = P A'(v) + B'(v), rho(v) = O(v) / B(v) at v = v_j + delta from the row's Taylor sums."""
    a = [g[f"a{k}"] for k in range(DEG + 1)]
    rho = [g[f"rho{k}"] for k in range(DEG + 1)]
    dR = R1 + delta * (2 * R2 + delta * (3 * R3))
    return _taylor(a, delta), dR, _taylor(rho, delta)


def _check(model: Model, bp, table_rows, p_lo: float, p_hi: float, K: int, real: str, grid: np.ndarray,
           order: int = 2, kx: float = 0.0):
    """(worst |v - v*|, worst relative Taylor remainder) of the step and sums over ``grid`` (double)."""
    rows = np.array(table_rows)
    j = _index(grid, K, p_lo, p_hi, kx)
    g = {k: rows[j, i] for i, k in enumerate(ROW)}
    R0 = g["a0"] * (grid - g["P"]) + g["r"]
    R1 = g["a1"] * grid + g["b1"]
    R2 = g["a2"] * grid + g["b2"]
    R3 = g["a3"] * grid + g["b3"]
    d1 = -R0 / R1
    q, r = R2 / R1, R3 / R1
    delta = d1 * (1 - d1 * q) if order == 2 else d1 * (1 - d1 * (q - d1 * (2 * q * q - r)))
    v = g["v"] + delta
    v_star = _roots(bp, grid, v)
    v_err = float(np.max(np.abs(v - v_star)))
    worst = 0.0
    O, Bq = _ratio_polys(bp, model)
    dA = np.polyval(np.polyder(np.array(bp.A[::-1])), v)
    dB = np.polyval(np.polyder(np.array(bp.B[::-1])), v)
    dR_exact = dA * grid + dB
    dR = R1 + delta * (2 * R2 + 3 * R3 * delta)
    worst = max(worst, float(np.max(np.abs(dR - dR_exact) / np.abs(dR_exact))))
    # the sums normalized as the outputs they make are (MODEL.md section 9): P_o = -P rho, dv/dP = -A / R'
    exact_rho = np.polyval(np.array(O[::-1]), v) / np.polyval(np.array(Bq[::-1]), v)
    exact_a = np.polyval(np.array(bp.A[::-1]), v)
    for name, exact, weight in (("a", exact_a, 1 / np.abs(dR_exact)), ("rho", exact_rho, grid)):
        approx = sum(g[f"{name}{k}"] * delta**k for k in range(DEG + 1))
        worst = max(worst, float(np.max(np.abs(approx - exact) * weight) / np.max(np.abs(exact) * weight)))
    # beta's series about the node: y + y^3 / 6 for asin(y), y = sin(beta - beta_j); its remainder 3 y^5 / 40
    t = bp.t_c + bp.tau * v
    y = np.sin(2 * np.arctan(t) - g["beta"])
    worst = max(worst, float(np.max(3 * np.abs(y) ** 5 / 40) / abs(2 * math.atan(bp.t_c + bp.tau))))
    return v_err, worst


def node_table(model: Model, bp, p_lo: float, p_hi: float, real: str) -> NodeTable | None:
    """The fewest nodes whose one step reaches the converged root (None: no count within the table limit)."""
    c = model.const
    hi = max(p_hi, p_lo * (1 + 1e-9) + 1e-9)
    span = hi - p_lo
    grid = np.unique(np.concatenate([p_lo + np.geomspace(1e-9, 1, 600) * span, np.linspace(p_lo, hi, 6001)]))
    grid = grid[(grid >= p_lo) & (grid <= hi)]
    if c.P_c == 0:
        grid = grid[grid > 0]
    # cheapest first: Halley's step on nodes uniform in p; nodes uniform in xi (denser at contact: a
    # division more); the third-order step (about 800 AVR cycles more) on either
    for order, kx in ((2, 0.0), (2, float(abs(bp.K))), (3, 0.0), (3, float(abs(bp.K)))):
        for K in NODE_COUNTS:
            if 4 * len(ROW) * (K + 1) > MAX_TABLE_BYTES:
                break
            v_err, t_err = _check(model, bp, _rows(model, bp, p_lo, hi, K, real, exact=False, kx=kx), p_lo, hi, K,
                                  real, grid, order, kx)
            if v_err <= V_TOL[real] and t_err <= TAYLOR_TOL[real]:
                rows = _rows(model, bp, p_lo, hi, K, real, kx=kx)  # the 40-digit rows, checked again
                v_err, t_err = _check(model, bp, rows, p_lo, hi, K, real, grid, order, kx)
                if v_err <= V_TOL[real] and t_err <= TAYLOR_TOL[real]:
                    return NodeTable(K, p_lo, hi, tuple(rows), v_err, t_err, kx, order)
    return None


def table_outputs(model: Model, bp, p, row, order: int = ORDER) -> dict:
    """Every field (SX) from a node row: the step, the Taylor sums at v, the closed forms in t.

    As :func:`mpam_codegen.tiers.newton._newton_outputs` (t - t_c = tau v, one reciprocal of
    1 + t^2, the differences from the contact point without cancellation), with beta as
    beta_c + asin(sin(beta - beta_c)) from the same two differences, and the polynomials from
    the row.  ``order`` 2: Halley's step, 3: the third-order one (:func:`step_sx`).
    """
    a, c = model.act, model.const
    delta, g, R1, R2, R3 = step_sx(p, row, order)
    A_v, dR, rho_v = polys_at(p, delta, g, R1, R2, R3)
    v = g["v"] + delta
    dt = bp.tau * v
    t = bp.t_c + dt
    iw = 2 / (2 * (1 + t * t))  # (2 / (2 w), not 1 / w: CasADi turns x * (1 / w) into x / w)
    wc = 1 + bp.t_c ** 2
    d_cos = dt * (t + bp.t_c) * iw  # (cos(beta) - cos(beta_c)) wc / -2
    d_sin = dt * (1 - t * bp.t_c) * iw  # (sin(beta) - sin(beta_c)) wc / 2
    cc, sc = math.cos(c.beta_c), math.sin(c.beta_c)
    kc = a.l0 * a.k1 / c.cos_alpha
    dl_c = a.l0 * (a.k1 * cc / c.cos_alpha - 1) + a.k2
    dv_dp = -A_v / dR
    iw_dv = iw * dv_dp
    # y = sin(beta - beta_j) = sin(beta_c - beta_j) + (sin(beta) - sin(beta_c)) cos(beta_j)
    #                                               - (cos(beta) - cos(beta_c)) sin(beta_j), |y| < 1e-2:
    # asin(y) = y + y^3 / 6 to well below float's resolution (the build checks 3 y^5 / 40)
    y = g["sbc"] + g["kc"] * d_sin + g["ks"] * d_cos
    return {
        "dl": dl_c + (-2 * kc / wc) * d_cos,
        "beta": g["beta"] + (y + y * (y * y) * (1 / 6)),
        "dr": a.gap + (2 * a.r_b / (sc * wc)) * d_sin,
        "p_o": -p * rho_v,
        "ddl_dp": (-4 * kc * bp.tau) * (t * iw * iw_dv),
        "dbeta_dp": (2 * bp.tau) * iw_dv,
    }
