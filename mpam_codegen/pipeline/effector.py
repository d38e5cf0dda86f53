"""The effector's build: each actuator through the single-actuator pipeline, then emit, measure, write."""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from mpam_codegen.check import effector as ev
from mpam_codegen.check import exhaustive
from mpam_codegen.emit.effector import EffectorEmitted, emit_effector, write
from mpam_codegen.physics import effector as ef
from mpam_codegen.pipeline.actuator import build_scene
from mpam_codegen.pipeline.files import write_pair
from mpam_codegen.spec import SceneError
from mpam_codegen.tiers import effector_rt
from mpam_codegen.tiers.surrogate import fit_inverse

#: pressures per axis of the build-time error grid (every triple: 16^3 = 4,096 with the P_c points)
GRID_N = 13
#: random pressure triples of the build's sampled sweep against a double build of the same effector
SAMPLE_N = 200_000
#: the header's figure: the larger of the grid's and the sample's, times this (docs/verify.md measures it)
MARGIN = 2.0


def figures(grid: dict, n_grid: int, sample: exhaustive.EffectorSample) -> tuple[dict, str]:
    """The header's figures (each the larger of grid and sample, times :data:`MARGIN`) and how."""
    out = dict(grid)
    for k, v in sample.errors.items():
        out[k] = exhaustive.stated(max(grid.get(k, 0.0), v) * MARGIN)
    out.pop("inverse_n", None)
    how = (f"the larger of a grid of {n_grid:,} pressure triples against the mpmath reference and "
           f"{sample.n:,} random triples against a double build of this end-effector (itself within "
           f"{sample.ref_error:.2g} of mpmath), times a margin of {MARGIN:g} (docs/verify.md), rounded up")
    return out, how


# ------------------------------------------------------------------ measure
def reachable_targets(m: ef.EffectorModel, n: int = 7) -> np.ndarray:
    """Tips of the double model over an n^3 grid of pressures strictly inside the box, and its corners."""
    r = m.eff.range
    a = np.linspace(r.p_min, r.p_max, n)
    P = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    return m.forward(P)["tip"]


def measure(eff: ef.EffectorScene, m: ef.EffectorModel, gen_dir: Path, build_dir: Path,
            n: int = GRID_N) -> tuple[dict, int]:
    """Compile <name>.c with the host harness, compare with the mpmath reference (docs/effector.md)."""
    exe = ev.build_host(eff.name, gen_dir, build_dir)
    P = ef.pressure_grid(m, n)
    rows = ev.run_forward(exe, P, jacobian=eff.outputs.jacobian)
    ref = ef.reference_forward(eff, P)
    rest = ref["tip"][np.argmin(P.sum(axis=1))]
    e = ef.normalized_errors(rows, ref, rest, eff.outputs.jacobian)
    D = float(np.max(np.linalg.norm(ref["tip"] - rest, axis=1)))
    if eff.outputs.inverse:
        T = reachable_targets(m)
        inv = ev.run_inverse(exe, T)
        back = ev.run_forward(exe, inv["p"], jacobian=eff.outputs.jacobian)["tip"]
        e["inverse"] = float(np.max(np.linalg.norm(back - T, axis=1)) / D)
        e["inverse_n"] = len(T)
    e["workspace"] = ef.workspace_extent(m)
    return e, len(P)


def real_time_data(eff: ef.EffectorScene, m: ef.EffectorModel, act_ems: list, log=print):
    """The fixed-point engine's data (docs/effector.md, "In real time") for a float scene whose actuators
    are all surrogates, else None (the CasADi kinematics and Gauss-Newton of a double scene)."""
    tiers = [em.tier for em in act_ems]
    if eff.target.real != "float" or not effector_rt.applicable(tiers):
        if eff.target.real == "float":
            log(f"[{eff.name}] an actuator is not on the surrogate tier: the float kinematics (not real time)")
        return None
    log(f"[{eff.name}] fixed point: kinematics fits, inverse surrogates, programs ...")
    inv_fits = [fit_inverse(em.scene, em.model) for em in act_ems] if eff.outputs.inverse else None
    return effector_rt.build(eff, m, tiers, inv_fits)


def build_effector(eff: ef.EffectorScene, out_dir: Path, measure_errors: bool = True, log=print) -> EffectorEmitted:
    """The effector's build: each actuator through build.build_scene, then emit, measure, write."""
    t0 = time.monotonic()
    log(f"[{eff.name}] end-effector: model, geometry ...")
    m = ef.EffectorModel(eff)
    for sc in m.scenes:
        if sc.actuator.model != "force-balance":
            raise SceneError(f"{sc.source}: [actuator] model = {sc.actuator.model!r} is Python only: "
                             "C is generated for model = \"force-balance\"")
    with tempfile.TemporaryDirectory(prefix="mpam_eff_") as tmp:
        tmpd = Path(tmp)
        act_ems = []
        for sc in m.scenes:
            log(f"[{eff.name}] actuator {sc.name} through the single-actuator pipeline ...")
            act_ems.append(build_scene(sc, tmpd / "act", measure=measure_errors, log=log))
        rt = real_time_data(eff, m, act_ems, log)
        em = emit_effector(eff, m, act_ems, rt_data=rt)
        if measure_errors:
            write(em, tmpd / "gen")
            log(f"[{eff.name}] compiling with gcc and comparing with the mpmath reference ...")
            errors, n = measure(eff, m, tmpd / "gen", tmpd / "build")
            sample = exhaustive.effector_sample(eff, tmpd / "gen", tmpd / "sample", n=SAMPLE_N, log=log)
            if sample.status_bad or sample.nonfinite or sample.rt_not_ok:
                log(f"[{eff.name}] warning: sampled sweep: {sample.status_bad} statuses not OK, {sample.nonfinite} "
                    f"non-finite outputs, {sample.rt_not_ok} inverses of reached tips not OK")
            errors, how = figures(errors, n, sample)
            em = emit_effector(eff, m, act_ems, errors, n, error_how=how, rt_data=rt)
    write_pair(em, out_dir)
    log(f"[{eff.name}] wrote {out_dir / (eff.name + '.h')}, {out_dir / (eff.name + '.c')} "
        f"({time.monotonic() - t0:.1f} s)")
    return em


__all__ = ["EffectorEmitted", "emit_effector", "build_effector", "write", "measure"]
