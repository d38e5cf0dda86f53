"""Shared fixtures and helpers for the model tests (test_model_*.py, test_scene*.py).

The helpers are handed out through the session fixture ``mt`` (a namespace),
so test modules never import this file.

Reference budget: :func:`mpam_codegen.reference.forward` costs ~3 ms per
pressure; 10,001-point grids are used for the two shipped scenes only.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from mpam_codegen.physics import lookup, reference
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import FIELDS, Scene, load

#: MODEL.md section 9 / issue 2: Python model against the mpmath reference.
TOL_MODEL = 1e-12
#: issue 2, "unseen scenes": ``solve --json`` against the reference.
TOL_CLI = 1e-11

_MODELS: dict = {}


def model_of(scene: Scene) -> Model:
    """Model(scene), cached by the actuator (building one costs ~0.05-0.7 s)."""
    key = scene.actuator
    if key not in _MODELS:
        _MODELS[key] = Model(scene)
    return _MODELS[key]


def contact_points(m: Model) -> list[float]:
    """P_c and one ulp either side (the negative neighbour of P_c = 0 is dropped)."""
    pc = m.const.P_c
    pts = [pc, float(np.nextafter(pc, np.inf)), float(np.nextafter(pc, -np.inf))]
    return [p for p in pts if p >= 0]


def grid(m: Model, p_lo: float, p_hi: float, n: int, extra=()) -> np.ndarray:
    """n evenly spaced pressures on [p_lo, p_hi] (both ends included), plus P_c and
    nextafter(P_c, +-inf), plus ``extra``; sorted, unique, all >= 0."""
    g = np.concatenate([np.linspace(p_lo, p_hi, n), contact_points(m), np.asarray(extra, float)])
    g = np.unique(g[g >= 0])
    return g


#: contact pressures spread evenly in log(1 - u) along the branch: the package's own (physics/lookup.py)
branch_ladder = lookup.branch_ladder


def reference_at(m: Model, p: np.ndarray) -> dict[str, np.ndarray]:
    """The mpmath reference at pressures ``p`` (same order): the package's one lookup."""
    return lookup.reference_at(m, np.asarray(p, float))


def errors(y: dict, r: dict, fields=FIELDS) -> dict[str, float]:
    """Normalized error of every field (MODEL.md section 9)."""
    return {k: reference.normalized_error(y[k], r[k]) for k in fields}


def assert_agrees(y: dict, r: dict, tol: float, label: str, fields=FIELDS, p=None) -> None:
    """Every field within ``tol`` (normalized), and the stage equal point by point."""
    e = errors(y, r, fields)
    bad = {k: v for k, v in e.items() if not v <= tol}
    assert not bad, f"{label}: normalized error above {tol:g}: " + ", ".join(f"{k} = {v:.3g}" for k, v in bad.items())
    mism = np.nonzero(np.asarray(y["stage"]) != np.asarray(r["stage"]))[0]
    where = "" if p is None or len(mism) == 0 else f" (first at p = {np.asarray(p)[mism[0]]!r})"
    assert len(mism) == 0, f"{label}: stage differs from the reference at {len(mism)} pressures{where}"


def on_branch(m: Model, beta: np.ndarray, stage: np.ndarray) -> np.ndarray:
    """True where beta lies where the model says it must.

    Contact (stage 1): u = (beta - beta_c) / (beta_lock - beta_c) in [0, 1), i.e.
    between beta_c (included) and beta_lock (excluded), on beta_c's side.
    Before contact (stage 0): between the rest angle and beta_c, both included.
    """
    c, a = m.const, m.act
    beta, stage = np.asarray(beta), np.asarray(stage)
    ok = np.ones(beta.shape, bool)
    s1 = stage == 1
    if s1.any():
        u = (beta[s1] - c.beta_c) / c.delta_beta
        ok[s1] = (u >= 0) & (u < 1) & ((beta[s1] - c.beta_lock) * np.sign(c.delta_beta) < 0)
    s0 = stage == 0
    if s0.any():
        rest = math.acos(c.cos_alpha * (1 - a.k2 / a.l0) / a.k1)
        lo, hi = min(rest, c.beta_c), max(rest, c.beta_c)
        ok[s0] = (beta[s0] >= lo) & (beta[s0] <= hi)
    return ok


def write_toml(path, data: dict) -> None:
    """A scene dictionary as a TOML file (floats written with repr: exact round trip)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            if math.isnan(v):
                return "nan"
            if math.isinf(v):
                return "inf" if v > 0 else "-inf"
            return repr(v)
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            out = []
            for ch in v:
                if ch in '"\\':
                    out.append("\\" + ch)
                elif ord(ch) < 0x20 or ord(ch) == 0x7F:
                    out.append(f"\\u{ord(ch):04X}")
                else:
                    out.append(ch)
            return '"' + "".join(out) + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{key(k)} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(f"cannot write {v!r} as TOML")

    def key(k):
        return k if isinstance(k, str) and k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k) else val(k)

    lines = []
    for k, v in data.items():
        if not isinstance(v, dict):
            lines.append(f"{key(k)} = {val(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"\n[{key(k)}]")
            lines.extend(f"{key(kk)} = {val(vv)}" for kk, vv in v.items())
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


@pytest.fixture(scope="session")
def mt():
    """The helpers above, as one namespace."""
    return SimpleNamespace(
        FIELDS=FIELDS, TOL_MODEL=TOL_MODEL, TOL_CLI=TOL_CLI, model_of=model_of, contact_points=contact_points,
        grid=grid, branch_ladder=branch_ladder, reference_at=reference_at, errors=errors,
        assert_agrees=assert_agrees, on_branch=on_branch, write_toml=write_toml,
    )


@pytest.fixture(scope="session")
def mpam60() -> Scene:
    return load("mpam60")


@pytest.fixture(scope="session")
def mpam70() -> Scene:
    return load("mpam70")


@pytest.fixture(scope="session")
def beta_lock60(mpam60) -> float:
    """The locking angle of the paper's MPAM (it does not depend on alpha, k1, k2)."""
    return model_of(mpam60).const.beta_lock
