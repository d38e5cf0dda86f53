"""``python -m mpam_codegen verify``: the checks of docs/verify.md on an emitted pair, as a table.

For a float actuator scene: every float of the range (``exhaustive``; else every float of the
contact stage and every :data:`SAMPLED_STRIDE`-th below it) through the emitted C against a double
newton build (:mod:`mpam_codegen.check.exhaustive`): per field the error against the header's
figure, monotonicity of dl, beta and p(dl), the round trip, the statuses, DL_MIN/DL_MAX.  For a
double actuator scene: the grid against mpmath.  For an end-effector: random pressure triples
against a double build (:data:`EFFECTOR_SAMPLE`, ten times as many with ``exhaustive``).  Then, for
every scene, the contract under the compiler flags of :data:`mpam_codegen.check.contract.FLAG_SETS`
and under ASan + UBSan (:mod:`mpam_codegen.check.contract`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from mpam_codegen.check import contract as contract_check
from mpam_codegen.check import exhaustive
from mpam_codegen.check.accuracy import measure_forward
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import EffectorScene, SceneError, contract

#: The sampled sweep's stride below P_C and over the inverse's displacements.
SAMPLED_STRIDE = 101
#: Random pressure triples of an end-effector's verify (ten times as many with ``--exhaustive``).
EFFECTOR_SAMPLE = 1_000_000


@dataclass
class Report:
    name: str
    kind: str
    real: str
    tier: str
    method: str  # one sentence: what was swept, against what
    fields: list = field(default_factory=list)  # (field, swept error, reference's own, header figure, ok)
    checks: list = field(default_factory=list)  # (check, what was found, ok)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return all(r[-1] for r in self.fields) and all(r[-1] for r in self.checks)


def _stated(gen_dir: Path, name: str) -> tuple[dict, dict]:
    man = contract.read_manifest(gen_dir, name)
    return man, dict(man.get("errors") or {})


def _contract_rows(name: str, gen_dir: Path, work: Path, kind: str, log) -> list:
    res = contract_check.check_pair(name, gen_dir, work / "contract", kind=kind, log=log)
    flags = [r for r in res if r.tag != contract_check.SANITIZE_TAG]
    san = [r for r in res if r.tag == contract_check.SANITIZE_TAG]
    rows = []
    for r in flags:
        found = ("clean" if r.ok else f"{r.status_wrong} wrong statuses, {r.nonfinite} non-finite, "
                 f"{r.out_of_range} out of range; " + "; ".join(r.examples[:2]) + (f" {r.findings}" if r.findings else ""))
        rows.append((f"statuses, finite outputs: gcc {' '.join(r.flags)}", f"{r.inputs:,} inputs, {found}", r.ok))
    for r in san:
        found = "no findings" if r.ok else (r.findings or "; ".join(r.examples[:2]))
        rows.append(("ASan + UBSan (float-divide-by-zero, float-cast-overflow)", f"{r.inputs:,} inputs, {found}", r.ok))
    return rows


def verify_actuator(scene, gen_dir: Path, work: Path, exhaustive_sweep: bool, log) -> Report:
    name = scene.name
    man, stated = _stated(gen_dir, name)
    model = Model(scene)
    rep = Report(name, "actuator", scene.target.real, man.get("tier", "?"), "")
    if scene.target.real == "float":
        stride0 = 1 if exhaustive_sweep else SAMPLED_STRIDE
        res = exhaustive.sweep(scene, model, gen_dir, work / "sweep", stride=1, stride0=stride0, log=log,
                               tier=man.get("tier"))
        inv_n = res.inv["n"] if res.inv else 0
        rep.method = ((f"exhaustive: every float in [{res.p_lo:g}, {res.p_hi:g}] Pa ({res.n:,} forward"
                       if res.exhaustive else
                       f"sampled: every float of the contact stage and 1 in {stride0} below P_C ({res.n:,} forward")
                      + (f", {inv_n:,} inverse inputs" if inv_n else "") + f") against {name}_dref (double newton, "
                      f"{res.ref_error:.2g} from mpmath on {res.ref_grid:,} pressures)"
                      + (", result from the cache" if res.cached else "") + f"; {res.seconds:.0f} s on {res.workers} "
                      "workers")
        for f in scene.outputs.fields:
            st = stated.get(f)
            ok = st is not None and res.bound(f) <= st
            rep.fields.append((f, res.errors[f], res.ref_errors.get(f, 0.0), st, ok))
        for f in ("dl", "beta"):
            if f in res.mono:
                n, worst, at = res.mono[f]
                rep.checks.append((f"{f} follows the reference's direction (consecutive floats)",
                                   "0 violations" if not n else f"{n:,} violations, worst {worst} ulp at p = {at!r}",
                                   n == 0))
        if res.inv is not None:
            i = res.inv
            si = i.get("stride", stride0)
            rep.checks.append(("p(dl) monotone, status OK (every float in [DL_MIN, DL_MAX])" if si == 1 else
                               f"p(dl) monotone, status OK (1 in {si} floats in [DL_MIN, DL_MAX])",
                               f"{i['viol']:,} violations" + (f" (worst {i['worst']} ulp at dl = {i['at']!r})"
                                                              if i["viol"] else "")
                               + f", {i['not_ok']:,} not OK, {i['nonfinite']:,} non-finite",
                               not (i["viol"] or i["not_ok"] or i["nonfinite"])))
        if res.rt is not None:
            rt = res.rt
            rep.checks.append(("round trip inverse(forward(p).dl): OK, within max_error of dl",
                               f"{rt['not_ok']:,} not OK, max |dl' - dl| / max |dl| {rt['max']:.2g} (max_error "
                               f"{scene.target.max_error:g})",
                               rt["not_ok"] == 0 and rt["max"] <= scene.target.max_error))
        if res.dl_range is not None and man.get("dl_min") is not None:
            same = (res.dl_range[0], res.dl_range[2]) == (man["dl_min"], man["dl_max"])
            ok = same if res.exhaustive else man["dl_min"] <= res.dl_range[0] and res.dl_range[2] <= man["dl_max"]
            rep.checks.append(("DL_MIN, DL_MAX are the forward's own extremes" if res.exhaustive else
                               "DL_MIN, DL_MAX contain the forward's dl", f"forward [{res.dl_range[0]!r}, "
                               f"{res.dl_range[2]!r}], header [{man['dl_min']!r}, {man['dl_max']!r}]", ok))
        rep.checks.append(("forward in range: status OK, finite, stage as the reference's",
                           f"{res.status_bad:,} not OK, {res.nonfinite:,} non-finite, {res.stage_mismatch:,} stages "
                           "differ", not (res.status_bad or res.nonfinite or res.stage_mismatch)))
    else:
        errors, n = measure_forward(scene, model, gen_dir, work / "grid")
        rep.method = (f"grid: {n:,} pressures against the mpmath reference (a double build is not swept: "
                      "the header's figure is the grid's times a margin, docs/verify.md)")
        for f in scene.outputs.fields:
            st = stated.get(f)
            rep.fields.append((f, errors[f], 0.0, st, st is not None and errors[f] <= st))
    rep.checks += _contract_rows(name, gen_dir, work, "actuator", log)
    return rep


def verify_effector(eff, gen_dir: Path, work: Path, exhaustive_sweep: bool, log) -> Report:
    name = eff.name
    man, stated = _stated(gen_dir, name)
    n = EFFECTOR_SAMPLE * (10 if exhaustive_sweep else 1)
    rep = Report(name, "effector", eff.target.real, "effector", "")
    if eff.target.real == "float":
        smp = exhaustive.effector_sample(eff, gen_dir, work / "sample", n=n, seed=7, log=log)
        rep.method = (f"sampled: {smp.n:,} random pressure triples (each pressure p_min, p_max or uniform; not "
                      f"the build's sample) against {name}_dref (double newton, {smp.ref_error:.2g} from mpmath); "
                      f"{smp.seconds:.0f} s on {smp.workers} workers")
        for k, v in smp.errors.items():
            st = stated.get(k)
            rep.fields.append((k, v, smp.ref_error, st, st is not None and v + smp.ref_error <= st))
        rep.checks.append(("forward: status OK in range, finite outputs", f"{smp.status_bad:,} not OK, "
                           f"{smp.nonfinite:,} non-finite", not (smp.status_bad or smp.nonfinite)))
        if eff.outputs.inverse:
            rep.checks.append(("inverse of the forward's own tips: OK", f"{smp.rt_not_ok:,} not OK",
                               smp.rt_not_ok == 0))
    else:
        rep.method = "double: no sampled sweep against a reference build (the header's figure is the grid's)"
    rep.checks += _contract_rows(name, gen_dir, work, "effector", log)
    return rep


def verify(scene, gen_dir: Path, work: Path, exhaustive_sweep: bool = False, log=print) -> Report:
    """Every check of docs/verify.md on ``gen_dir/<name>.{h,c}`` (the build's pair of ``scene``)."""
    t0 = time.monotonic()
    if not isinstance(scene, EffectorScene) and scene.target.real == "q15":
        raise SceneError(f"{scene.source}: [target] real = \"q15\": verify checks float and double pairs; a q15 "
                         "build is checked at every one of its 65,536 codes by the build itself and by "
                         "tests/test_q15.py (docs/q15.md)")
    if isinstance(scene, EffectorScene):
        rep = verify_effector(scene, Path(gen_dir), Path(work), exhaustive_sweep, log)
    else:
        rep = verify_actuator(scene, Path(gen_dir), Path(work), exhaustive_sweep, log)
    rep.seconds = time.monotonic() - t0
    return rep


def table(rep: Report) -> str:
    """The report as the command prints it."""
    yes = lambda ok: "yes" if ok else "NO"  # noqa: E731
    lines = [f"verify {rep.name}: {rep.kind}, {rep.real}, tier {rep.tier}", f"  {rep.method}", ""]
    if rep.fields:
        lines.append(f"  {'field':<10} {'error':>10} {'+ ref':>9} {'header':>9}  bound")
        for f, e, r, st, ok in rep.fields:
            lines.append(f"  {f:<10} {e:>10.3g} {r:>9.2g} {('-' if st is None else f'{st:.2g}'):>9}  {yes(ok)}")
        lines.append("")
    w = max(len(c[0]) for c in rep.checks) if rep.checks else 10
    lines.append(f"  {'check':<{w}}  ok   found")
    for c, found, ok in rep.checks:
        lines.append(f"  {c:<{w}}  {yes(ok):<3}  {found}")
    bad = sum(1 for r in rep.fields if not r[-1]) + sum(1 for r in rep.checks if not r[-1])
    lines += ["", f"  {'PASS' if rep.ok else 'FAIL'}: {len(rep.fields) + len(rep.checks) - bad} of "
                  f"{len(rep.fields) + len(rep.checks)} checks hold ({rep.seconds:.0f} s)"]
    return "\n".join(lines) + "\n"


__all__ = ["Report", "verify", "table", "SAMPLED_STRIDE", "EFFECTOR_SAMPLE"]
