"""The ``surrogate`` tier's contact stage: piecewise polynomials fitted over the scene's own range.

Stage 1 covers [max(P_c, p_min), p_max] (the kink at P_c is a piece boundary,
stage 0 stays closed form).  The interval is cut into K equal pieces; on each,
with x in [0, 1) the local coordinate, every field is a polynomial of degree n:

* a field with a derivative among the outputs (dl with ddl_dp, beta with
  dbeta_dp) is fitted through its derivative: the derivative is the Chebyshev
  interpolant of degree n - 1 of the reference dl/dP (or dbeta/dP) at n
  Chebyshev points of the piece, and the value its integral, matched to the
  reference value at the piece's midpoint.  So the Jacobian is exactly the
  derivative of the value the code returns, and it is as accurate as a direct
  fit of the derivative (differentiating a fit of the value would lose a
  factor ~n);
* dr and p_o are Chebyshev interpolants of degree n at n + 1 points.

K and n are chosen at build time, cheapest first by an AVR cost estimate,
such that the fit's own normalized error (checked against the double model
on a dense grid, 20,001 points) stays below a quarter of the scene's
max_error (the rest is left for float rounding).  The coefficients are then
computed from the mpmath reference at the fit's nodes, converted to monomials
in u, and emitted as a table that lives in program memory on the AVR.

A narrower range buys fewer pieces: the fit only has to hold where the
controller will ask (the C clamps to the range).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.polynomial import chebyshev as cheb

from ..physics import reference
from ..physics.model import Model
from ..spec import Scene
from .base import Tier, _stage0_fun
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


def _nodes(m: int) -> np.ndarray:
    return np.cos(np.pi * (np.arange(m) + 0.5) / m)[::-1]


def _fit_pieces(K: int, n: int, a: float, b: float, fld: str, deriv: str | None, values) -> list[np.ndarray]:
    """Chebyshev coefficients (in u) per piece; ``values(pressures) -> dict of arrays``."""
    h = (b - a) / K
    out = []
    if deriv:
        xs = _nodes(n)
        ps = np.concatenate([a + (j + (xs + 1) / 2) * h for j in range(K)] + [a + (np.arange(K) + 0.5) * h])
        r = values(ps)
        dv = r[deriv][: K * n].reshape(K, n)
        mids = r[fld][K * n:]
        for j in range(K):
            cd = cheb.chebfit(xs, dv[j] * h / 2, n - 1)
            cv = cheb.chebint(cd)
            cv[0] += mids[j] - cheb.chebval(0.0, cv)
            out.append(cv)
    else:
        xs = _nodes(n + 1)
        ps = np.concatenate([a + (j + (xs + 1) / 2) * h for j in range(K)])
        f = values(ps)[fld].reshape(K, n + 1)
        for j in range(K):
            out.append(cheb.chebfit(xs, f[j], n))
    return out


def _errors(cs, K, n, a, b, fld, deriv, dense, ref) -> float:
    h = (b - a) / K
    y = (dense - a) / h
    k = np.clip(y.astype(int), 0, K - 1)
    u = 2 * (y - k) - 1
    val = np.empty_like(dense)
    der = np.empty_like(dense)
    for j in range(K):
        sel = k == j
        val[sel] = cheb.chebval(u[sel], cs[j])
        if deriv:
            der[sel] = cheb.chebval(u[sel], cheb.chebder(cs[j])) * 2 / h
    e = reference.normalized_error(val, ref[fld])
    if deriv:
        e = max(e, reference.normalized_error(der, ref[deriv]))
    return e


def _cost(K: int, n: int, deriv: bool) -> float:
    steps = (2 * n - 1) if deriv else n
    return steps * (COST["mul"] + COST["add"]) + (n + 1) * COST["lpm"]


def plan(scene: Scene, model: Model) -> list[tuple[str, str | None]]:
    """Which (value field, derivative field) pairs the scene's outputs need."""
    want = scene.outputs.fields
    pairs = []
    for f in ("dl", "beta"):
        d = DERIV[f]
        if f in want or d in want:
            pairs.append((f, d if d in want else None))
    for f in ("dr", "p_o"):
        if f in want:
            pairs.append((f, None))
    return pairs


def fit_scene(scene: Scene, model: Model, budget: float | None = None) -> list[PiecewiseFit]:
    """Choose K, n per field and fit the coefficients from the mpmath reference."""
    c = model.const
    a = max(c.P_c, scene.range.p_min)
    b = scene.range.p_max
    if not (model.has_contact and b > a):
        return []
    budget = (scene.target.max_error if budget is None else budget) * SAFETY
    real_bytes = 4 if scene.target.real == "float" else 8
    dense = np.linspace(a, b, 20001)
    ref_dense = model.forward(dense)
    fits = []
    for fld, deriv in plan(scene, model):
        best = None
        for n in N_CHOICES:
            for K in K_CHOICES:
                if K * (n + 1) * real_bytes > MAX_TABLE_BYTES:
                    break
                if best is not None and _cost(K, n, deriv is not None) >= best[0]:
                    continue
                cs = _fit_pieces(K, n, a, b, fld, deriv, model.forward)
                if _errors(cs, K, n, a, b, fld, deriv, dense, ref_dense) <= budget:
                    best = (_cost(K, n, deriv is not None), K, n)
                    break
        if best is None:
            raise ValueError(
                f"{scene.source}: [target] max_error = {scene.target.max_error:g} is out of reach for the surrogate "
                f"tier's {fld}: no K <= {K_CHOICES[-1]} pieces of degree n <= {N_CHOICES[-1]} within "
                f"{MAX_TABLE_BYTES} bytes of table meets it; use tier = \"newton\"")
        _, K, n = best
        # final coefficients from the high-precision reference at the same nodes
        cs = _fit_pieces(K, n, a, b, fld, deriv, lambda ps: reference.forward(model.act, ps))
        mono = []
        for cv in cs:
            # Chebyshev in t in [-1, 1] -> monomials in x = (t + 1) / 2 in [0, 1): the C skips the affine map
            pm = np.polynomial.Polynomial(cheb.cheb2poly(cv))(np.polynomial.Polynomial([-1.0, 2.0])).coef
            pm = np.concatenate([pm, np.zeros(n + 1 - len(pm))])
            mono.append(tuple(float(x) for x in pm))
        fits.append(PiecewiseFit(fld, deriv, K, n, a, b, tuple(mono)))
    return fits


class SurrogateTier(Tier):
    """The ``surrogate`` tier's data: stage 0 and the inverse as CasADi functions, stage 1 as ``s1_fits``."""

    def describe(self) -> str:
        pieces = ", ".join(f"{f.field}{'+' + f.deriv if f.deriv else ''} {f.K} pieces x degree {f.n}"
                           for f in self.s1_fits or [])
        return f"{self.name} (contact stage: {pieces}; coefficients in program memory on the AVR)"


def surrogate_tier(scene: Scene, model: Model) -> Tier:
    """Stage 0 closed form, stage 1 piecewise polynomials (this module), inverse explicit."""
    base = newton_tier(scene, model, iters=0) if model.has_contact else None
    s0 = _stage0_fun(model, scene.name, scene.outputs.fields)
    fits = fit_scene(scene, model)
    info = {"pieces": {f.field: (f.K, f.n) for f in fits}}
    return SurrogateTier("surrogate", scene.outputs.fields, s0, None, base.inv1 if base else None, info, fits)


# ============================================================================ inverse surrogate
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
            cs = _fit_pieces(K, n, lo, hi, "p", None, p_of)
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
