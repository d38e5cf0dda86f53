"""The one reference lookup: the mpmath reference at given pressures, as every check and report uses it.

The header's stated error, docs/avr.md, the benchmark and the tests all call :func:`reference_at`.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from mpam_codegen.physics import reference
from mpam_codegen.physics.model import Model

def branch_ladder(model: Model, p_top: float, n: int = 60) -> np.ndarray:
    """Contact pressures spread evenly in log(1 - u) up to p_top (u: position on the branch).

    Fed to the reference together with the test pressures, they keep its continuation
    in pressure on the branch where P_o rises steeply (tests/conftest.py, branch_ladder;
    the strict xfail test_reference_continuation_stays_on_branch_thick_wall).
    """
    c, a = model.const, model.act
    if not model.has_contact or p_top <= c.P_c:
        return np.array([])
    u_top = float((model.forward([p_top])["beta"][0] - c.beta_c) / c.delta_beta)
    if not 0 < u_top < 1:
        return np.array([])
    u = -np.expm1(np.linspace(0.0, 1.0, n)[1:] * math.log1p(-u_top))
    b = c.beta_c + u * c.delta_beta
    dl = a.l0 * (a.k1 * np.cos(b) / c.cos_alpha - 1 + a.k2 / a.l0)
    p = model.inverse(dl)
    return p[np.isfinite(p) & (p > c.P_c) & (p <= p_top)]


def reference_at(model: Model, p: Sequence[float]) -> dict[str, np.ndarray]:
    """The mpmath reference at pressures ``p`` (same order), with the two known workarounds.

    * gap = 0 (P_c = 0): the reference's 2-D Newton could not solve P = 0, nor tiny pressures
      it reaches by continuation from there (tests/test_model_reference.py,
      test_reference_solves_p_zero_when_gap_is_zero); every p < TINY is given the reference
      at 5e-324, solved alone.  The outputs differ from their P = 0 values by O(p) (relative
      ~1e-26 at most), far below float resolution.
    * a contact ladder is solved along (see :func:`branch_ladder`) and dropped.
    """
    p = np.asarray(p, float)
    tiny = np.zeros(p.shape, bool)
    if model.has_contact and model.const.P_c == 0.0:
        tiny = p < TINY
    q = p[~tiny]
    out = {k: np.zeros(p.shape, dtype=np.int8 if k == "stage" else float)
           for k in (*reference.FIELDS, "stage")}
    if tiny.any():
        r0 = reference.forward(model.act, [5e-324])
        for k in out:
            out[k][tiny] = r0[k][0]
    if len(q):
        ladder = branch_ladder(model, float(q.max()))
        ladder = ladder[~np.isin(ladder, q) & (ladder >= TINY)]
        r = reference.forward(model.act, np.concatenate([q, ladder]))
        for k in out:
            out[k][~tiny] = r[k][: len(q)]
    return out


#: Below this pressure (Pa) a gap = 0 scene is given the reference at 5e-324 (see reference_at).
TINY = 1e-20
