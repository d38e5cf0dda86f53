"""Accuracy of emitted C: the host harness against the mpmath reference (MODEL.md section 9)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mpam_codegen.physics import reference
from mpam_codegen.physics.lookup import reference_at

from mpam_codegen.targets import host as verify_host
from mpam_codegen.physics.model import Model, round_up
from mpam_codegen.spec import Scene

#: Grid size of MODEL.md section 9 (at least 10,001 pressures).
GRID = 10_001


def real_dtype(real: str):
    return np.float32 if real == "float" else np.float64


def pressure_grid(scene: Scene, model: Model, n: int = GRID) -> np.ndarray:
    """n pressures over the scene's range in its real type, plus P_c and one ulp either side."""
    dt = real_dtype(scene.target.real)
    lo, hi = scene.range.p_min, scene.range.p_max
    g = np.linspace(lo, hi, n).astype(dt)
    extra = []
    if math.isfinite(model.const.P_c):
        pc = dt(round_up(model.const.P_c, dt))
        extra = [pc, np.nextafter(pc, dt(-np.inf)), np.nextafter(pc, dt(np.inf))]
    g = np.concatenate([g, np.array(extra, dtype=dt), np.array([lo, hi], dtype=dt)])
    g = g[(g >= dt(lo)) & (g <= dt(hi))]
    return np.unique(g).astype(np.float64)


def errors(values: dict, ref: dict, fields) -> dict[str, float]:
    return {k: reference.normalized_error(values[k], ref[k]) for k in fields}


def measure_forward(scene: Scene, model: Model, gen_dir: Path, build_dir: Path,
                    n: int = GRID) -> tuple[dict[str, float], int]:
    """Compile the scene's C with the host harness and return (normalized error per field, grid size)."""
    exe = verify_host.build_harness(scene.name, gen_dir, build_dir)
    p = pressure_grid(scene, model, n)
    rows = verify_host.as_arrays(verify_host.run_forward(exe, p))
    ref = reference_at(model, p)
    return errors(rows, ref, scene.outputs.fields), len(p)
