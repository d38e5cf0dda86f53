"""The data every tier returns: CasADi functions, fits and step counts; never C text."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import mpmath as mp
import numpy as np

from ..physics.model import Model

@dataclass
class Tier:
    name: str
    fields: tuple[str, ...]
    s0: ca.Function
    s1: ca.Function | None  # None when the actuator never reaches the braid (or s1_fits is used)
    inv1: ca.Function | None
    info: dict = field(default_factory=dict)
    #: surrogate: the contact stage as piecewise polynomials instead of a CasADi function
    s1_fits: list | None = None
    #: newton: the first guess's node table (tiers/newton_table.py); s1 then takes (p, the node's row)
    s1_nodes: object | None = None

    def functions(self) -> list[ca.Function]:
        return [f for f in (self.s0, self.s1, self.inv1) if f is not None]

    @property
    def has_s1(self) -> bool:
        return self.s1 is not None or bool(self.s1_fits)

    def s1_outputs(self) -> tuple[str, ...]:
        """The contact stage's outputs in slot order: the scene's fields, then any the inverse needs
        (``dl``, which the inverse's search evaluates, when the scene's fields lack it)."""
        if self.s1 is not None:
            return tuple(self.s1.name_out())
        out = list(self.fields)
        for f in self.s1_fits or ():
            if f.field == "dl" and "dl" not in out:
                out.append("dl")
        return tuple(out)

    def describe(self) -> str:
        """One sentence for the generated header's tier line: the name and how the contact stage is computed."""
        return self.name

    def label(self) -> str:
        """A short form of :meth:`describe` (the effector header's list of actuators)."""
        return self.name


def _select(out: dict, fields) -> list:
    return [out[k] for k in fields]


def s1_names(scene) -> list[str]:
    """The contact stage's outputs: the scene's fields, and dl when the inverse needs it (its search
    evaluates the forward's own dl) and the fields lack it."""
    names = list(scene.outputs.fields)
    if scene.outputs.inverse and "dl" not in names:
        names.append("dl")
    return names


def _beta_series(model: Model, real: str, p_top: float, max_degree: int):
    """Stage 0's beta = acos(c0 + y), y = g eps0 p, as beta0 - y (a_1 + y (a_2 + ...)): (hi, lo, [a_k], g eps0).

    With c0 = cos(alpha) (1 - k2/l0) / k1 >= 0 every a_k is positive, so for p >= 0 the float
    evaluation is a chain of monotone operations (beta falls with p in every rounding, as the
    physics' does), and beta0 = hi + lo is added last, so the result is nearly correctly rounded
    (acos of a rounded argument is not: 1 + eps0 p carries only 24 bits).  Degree: the least whose
    first neglected term is below 1e-3 of half an ulp over [0, p_top].  None when the series does
    not fit (c0 < 0, or y too large for max_degree terms): stage 0 keeps acos.
    """
    a, c = model.act, model.const
    if not (c.eps0 > 0 and math.isfinite(p_top) and p_top > 0):
        return None
    with mp.workdps(40):
        al = mp.radians(mp.mpf(a.alpha_deg))
        c0 = mp.cos(al) * (1 - mp.mpf(a.k2) / mp.mpf(a.l0)) / mp.mpf(a.k1)
        g = mp.cos(al) / mp.mpf(a.k1)
        if not (0 <= c0 < 1):
            return None
        ky = g * mp.mpf(c.eps0)
        y_top = ky * mp.mpf(p_top)
        coefs = mp.taylor(lambda y: mp.acos(c0 + y), 0, max_degree + 1)
        beta0 = coefs[0]
        ak = [-x for x in coefs[1:]]
        if any(x <= 0 for x in ak):
            return None
        eps = mp.mpf(2) ** (-24 if real == "float" else -53)
        for deg in range(1, max_degree + 1):
            if ak[deg] * y_top ** (deg + 1) <= mp.mpf("1e-3") * eps * beta0 / 2:
                break
        else:
            return None
        ft = np.float32 if real == "float" else np.float64
        hi = float(ft(float(beta0)))
        lo = float(beta0 - hi)
        return hi, lo, [float(x) for x in ak[:deg]], float(ky)


def _stage0_fun(model: Model, name: str, fields, real: str | None = None, p_top: float | None = None) -> ca.Function:
    """Stage 0 as CasADi gives it the emitter; with ``real`` and the top of stage 0's range ``p_top``,
    beta by :func:`beta_series` where it fits."""
    p = ca.SX.sym("p")
    out = model.stage0(p)
    if real is not None and p_top is not None and "beta" in fields:
        ser = _beta_series(model, real, p_top, 16)
        if ser is not None:
            hi, lo, ak, ky = ser
            y = ky * p
            t = ak[-1]
            for x in reversed(ak[:-1]):
                t = x + y * t
            out["beta"] = hi + (lo - y * t)
    return ca.Function(f"{name}_s0", [p], _select(out, fields), ["p"], list(fields))


def stage0_top(scene, model: Model) -> float:
    """The largest pressure stage 0 is evaluated at: min(P_c, p_max)."""
    return min(model.const.P_c, scene.range.p_max)


def evaluate(tier: Tier, model: Model, p: np.ndarray) -> dict[str, np.ndarray]:
    """Evaluate a tier's CasADi functions in double (the same expressions the C computes)."""
    p = np.asarray(p, float).ravel()
    out = {k: np.empty(p.shape) for k in tier.fields}
    stage = (p >= model.const.P_c).astype(np.int8) if tier.has_s1 else np.zeros(p.shape, np.int8)
    for s, fun in ((0, tier.s0), (1, tier.s1)):
        idx = np.nonzero(stage == s)[0]
        if len(idx) == 0:
            continue
        if s == 1 and tier.s1_nodes is not None:
            nt = tier.s1_nodes
            rows = np.array(nt.rows)[nt.index(p[idx])].T
            res = fun.map(len(idx))(p[idx][None, :], rows)
            res = res if isinstance(res, (list, tuple)) else [res]
            for k, r in zip(tier.s1_outputs(), res):
                if k in out:
                    out[k][idx] = np.asarray(r).ravel()
            continue
        if s == 1 and tier.s1_fits:
            for f in tier.s1_fits:
                v, d = f.evaluate(p[idx])
                if f.field in out:
                    out[f.field][idx] = v
                if f.deriv in out:
                    out[f.deriv][idx] = d
            continue
        res = fun.map(len(idx))(p[idx][None, :])
        res = res if isinstance(res, (list, tuple)) else [res]
        for k, r in zip(tier.fields, res):
            out[k][idx] = np.asarray(r).ravel()
    out["stage"] = stage
    return out

