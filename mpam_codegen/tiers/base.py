"""The data every tier returns: CasADi functions, fits and step counts; never C text."""
from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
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

    def functions(self) -> list[ca.Function]:
        return [f for f in (self.s0, self.s1, self.inv1) if f is not None]

    @property
    def has_s1(self) -> bool:
        return self.s1 is not None or bool(self.s1_fits)

    def describe(self) -> str:
        """One sentence for the generated header's tier line: the name and how the contact stage is computed."""
        return self.name

    def label(self) -> str:
        """A short form of :meth:`describe` (the effector header's list of actuators)."""
        return self.name


def _select(out: dict, fields) -> list:
    return [out[k] for k in fields]


def _stage0_fun(model: Model, name: str, fields) -> ca.Function:
    p = ca.SX.sym("p")
    return ca.Function(f"{name}_s0", [p], _select(model.stage0(p), fields), ["p"], list(fields))


def evaluate(tier: Tier, model: Model, p: np.ndarray) -> dict[str, np.ndarray]:
    """Evaluate a tier's CasADi functions in double (the same expressions the C computes)."""
    p = np.asarray(p, float).ravel()
    out = {k: np.empty(p.shape) for k in tier.fields}
    stage = (p >= model.const.P_c).astype(np.int8) if tier.has_s1 else np.zeros(p.shape, np.int8)
    for s, fun in ((0, tier.s0), (1, tier.s1)):
        idx = np.nonzero(stage == s)[0]
        if len(idx) == 0:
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

