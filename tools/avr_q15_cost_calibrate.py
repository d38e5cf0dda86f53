"""Calibrate the q15 entries of the AVR cost table (mpam_codegen/targets/avr/cost.py) in simavr.

    PYTHONPATH=. python tools/avr_q15_cost_calibrate.py [--work DIR]

The kernels are real q15 builds (emit.actuator.emit_scene, the q15 templates, the target's flags,
targets/avr/harness_q15.c): mpam60 and an alpha = 30 deg variant, with 1, 2 and 6 fields, at
every piece width 2^s, s = 3..10, that fits the table limit, some with the inverse.  Each is run at
every one of the 65,536 codes (the inverse at every raw dl it reaches); the worst cycles of each
stage path and of the inverse, with the static cost model's operation counts of those paths
(check.cost.q15_stage_counts / q15_inverse_counts), are solved for the per-class costs by
non-negative least squares on the relative residuals.  Prints the residuals and the entries to
paste into CYCLES.

Needs avr-gcc, avr-libc and simavr (apt-get install gcc-avr avr-libc simavr); a few minutes.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

from mpam_codegen.check import cost as cost_model
from mpam_codegen.emit.actuator import emit_scene, write
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import load
from mpam_codegen.targets.avr import q15 as avr_q15
from mpam_codegen.tiers import make_tier

ALL = ["dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"]


def kernels():
    base = load("mpam60").changed("target", real="q15", max_error=5e-5)
    for tag, sc0 in (("m60", base), ("a30", base.with_actuator(alpha_deg=30.0))):
        for fields, shifts, inv in ((ALL, (5, 6, 7, 8, 9, 10), False), (["dl", "ddl_dp"], (3, 4, 7, 8, 9), False),
                                    (["dl"], (4, 8, 10), True)):
            for s in shifts:
                sc = sc0.changed("outputs", fields=fields, inverse=inv).changed("target", tier=f"q15:{s}")
                yield sc.changed(name=f"k{tag}_{len(fields)}_{s}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="mpam_avr_q15_cost_"))
    rows = []
    models = {}
    for sc in kernels():
        model = models.setdefault(sc.actuator, Model(sc))
        tier = make_tier(sc, model)
        em = emit_scene(sc, model, tier)
        d = work / sc.name
        write(em, d / "gen")
        inv = (em.code.dl_min_raw, em.code.dl_max_raw) if sc.outputs.inverse else None
        f, i, _ = avr_q15.run_codes(sc.name, d / "gen", d / "avr", inverse=inv)
        for st, counts in cost_model.q15_stage_counts(tier).items():
            cyc = f["cycles"][f["stage"] == int(st[1])]
            rows.append((f"{sc.name} {st}", counts, float(cyc.max())))
        if inv:
            for st, counts in cost_model.q15_inverse_counts(tier).items():
                seg = next(s for s in tier.segments if f"s{s.stage}" == st)
                sel = (i["code"] >= seg.lo) & (i["code"] <= seg.hi) & (i["status"] == 0)
                rows.append((f"{sc.name} inv {st}", counts, float(i["cycles"][sel].max())))
        for r in rows[-3:]:
            print(f"{r[0]:<24} max {r[2]:8.0f}  {dict(r[1])}", flush=True)
    classes = sorted({c for _, counts, _ in rows for c in counts})
    A = np.array([[counts.get(c, 0) for c in classes] for _, counts, _ in rows], float)
    b = np.array([cyc for _, _, cyc in rows])
    w = 1 / b
    sol, _ = nnls(A * w[:, None], b * w)
    print(f"\nrank {np.linalg.matrix_rank(A)} of {len(classes)} classes, {len(rows)} paths")
    print("\nresiduals (model - measured worst case):")
    for (name, _, cyc), row in zip(rows, A):
        est = float(row @ sol)
        print(f"  {name:<24} est {est:8.1f}  max {cyc:8.0f}  {100 * (est - cyc) / cyc:+6.1f} %")
    print()
    for c, v in zip(classes, sol):
        print(f"    {c!r}: {round(float(v))},")
    return 0


if __name__ == "__main__":
    sys.exit(main())
