"""Accuracy of emitted C: the host harness against the mpmath reference (MODEL.md section 9)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mpam_codegen.physics import reference
from mpam_codegen.physics.lookup import reference_at

from mpam_codegen.targets import host as verify_host
from mpam_codegen.targets.host import q15 as host_q15
from mpam_codegen.emit.actuator import inverse_ends
from mpam_codegen.physics.model import Model, round_up
from mpam_codegen.spec import Scene, contract
from mpam_codegen.tiers import q15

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


def q15_reference(scene: Scene, model: Model) -> dict[str, np.ndarray]:
    """The mpmath reference at every code's pressure (65,536 of them; cached on disk by the reference)."""
    return reference_at(model, q15.code_pressures(scene))


def q15_errors(raw: dict, ref: dict, scales: dict, fields) -> tuple[dict[str, float], dict[str, float]]:
    """(normalized error, error in LSB) per field of raw int16 outputs against the reference."""
    norm, lsb = {}, {}
    for k in fields:
        y = np.asarray(raw[k], np.float64) * scales[k]
        norm[k] = reference.normalized_error(y, ref[k])
        lsb[k] = float(np.max(np.abs(np.asarray(raw[k], np.float64) - ref[k] / scales[k])))
    return norm, lsb


def measure_q15(scene: Scene, model: Model, gen_dir: Path, build_dir: Path
                ) -> tuple[dict[str, float], dict[str, float], int]:
    """Compile a q15 build with the host harness, run every code, and return its errors against the
    reference: (normalized per field, LSB per field, 65,536).  A stage that differs from the
    reference's at any code is an error (the C's CODE_C must be the reference's contact code)."""
    exe = host_q15.build_harness_q15(scene.name, gen_dir, build_dir)
    m = contract.read_manifest(gen_dir, scene.name)
    rows = host_q15.run_all_codes(exe, m["fields"])
    ref = q15_reference(scene, model)
    bad = np.nonzero(rows["stage"] != ref["stage"])[0]
    if len(bad):
        raise ValueError(f"{scene.source}: the q15 build's stage differs from the reference's at {len(bad)} codes "
                         f"(first {int(bad[0])})")
    if np.any(rows["status"] != contract.OK):
        raise ValueError(f"{scene.source}: the q15 forward returned a status other than OK")
    norm, lsb = q15_errors(rows, ref, m["q15"]["scales"], m["fields"])
    return norm, lsb, q15.CODES
def forward_ends(scene: Scene, model: Model, gen_dir: Path, build_dir: Path) -> dict | None:
    """:func:`mpam_codegen.emit.actuator.inverse_ends` with the displacements the emitted forward computes.

    ``gen_dir`` holds an emission of the scene (its forward is what matters: the inverse's range does
    not change it).  None when the scene's fields lack dl (the inverse then keeps the model's ends).
    """
    if "dl" not in scene.outputs.fields:
        return None
    ends = inverse_ends(scene, model)
    exe = verify_host.build_harness(scene.name, gen_dir, build_dir)
    ps = [p for v in ends.values() for p in v[:2]]
    dl = verify_host.as_arrays(verify_host.run_forward(exe, ps))["dl"]
    out, i = {}, 0
    for k, (plo, phi, _, _) in ends.items():
        out[k] = (plo, phi, float(dl[i]), float(dl[i + 1]))
        i += 2
    return out


def contact_start(scene: Scene, model: Model, gen_dir: Path, build_dir: Path) -> dict | None:
    """Where the contact stage should start so the emitted code neither jumps nor turns at P_C.

    Per field among the outputs: stage 0's own output at the largest real below P_C (the emitted
    code of any tier of the scene in ``gen_dir``: stage 0 is the same in all) plus the reference's
    change from there to P_C (for the derivatives, which jump at the kink: the reference at P_C).
    None when the range does not cross P_C.
    """
    c, real = model.const, scene.target.real
    dt = real_dtype(real)
    if not (model.has_contact and scene.range.p_min < c.P_c <= scene.range.p_max):
        return None
    pc = dt(round_up(c.P_c, dt))
    below = float(np.nextafter(pc, dt(-np.inf)))
    if below < scene.range.p_min:
        return None
    exe = verify_host.build_harness(scene.name, gen_dir, build_dir)
    s0 = verify_host.as_arrays(verify_host.run_forward(exe, [below]))
    ref = reference_at(model, np.array([below, float(pc)]))
    out = {f: float(s0[f][0]) + float(ref[f][1] - ref[f][0]) for f in ("dl", "beta", "dr", "p_o")
           if f in scene.outputs.fields}
    out.update({f: float(ref[f][1]) for f in ("ddl_dp", "dbeta_dp") if f in scene.outputs.fields})
    return out
