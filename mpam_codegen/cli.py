"""Command line: ``python -m mpam_codegen <command>``."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from mpam_codegen import spec as scene_mod
from mpam_codegen.spec import FIELDS, SceneError
from mpam_codegen.physics.model import Model
import numpy as np
from mpam_codegen.physics.effector import solve_cli
from mpam_codegen.reports.plots import plot_scene
from mpam_codegen.reports.model_doc import write_model_md
from mpam_codegen.pipeline.build import build_scenes
from mpam_codegen.reports.bench import main as bench_main
from mpam_codegen.reports.avr import write_report
from mpam_codegen.calibrate import fit as fit_mod
from mpam_codegen.reports.fit_plot import plot_fit


def _scene_and_model(spec: str):

    sc = scene_mod.load(spec)
    return sc, Model(sc)


def cmd_solve(args) -> int:
    # --- effector branch: `solve --scene eff3 P1 P2 P3 [...]` prints the tip (mpam_codegen/effector.py)
    sc0 = scene_mod.load(args.scene)
    if getattr(sc0, "kind", None) == "effector":

        return solve_cli(sc0, args)
    # --- end effector branch
    sc, m = _scene_and_model(args.scene)

    p = np.array(args.pressures, dtype=float)
    bad = [x for x in args.pressures if not (math.isfinite(x) and x >= 0)]
    if bad:
        print(f"solve: pressures must be finite and >= 0 Pa, got {bad[0]!r}", file=sys.stderr)
        return 2
    r = m.forward(p)
    rows = [{"p_i": float(p[i]), **{k: float(r[k][i]) for k in FIELDS}, "stage": int(r["stage"][i])}
            for i in range(len(p))]
    if args.json:
        json.dump(rows, sys.stdout)
        sys.stdout.write("\n")
        return 0
    c = m.const
    print(f"scene {sc.name} ({sc.source}): P_c = {c.P_c:.6g} Pa, beta_c = {math.degrees(c.beta_c):.6f} deg"
          + (f", beta_lock = {math.degrees(c.beta_lock):.6f} deg" if c.beta_lock is not None else ""))
    head = ["p_i [Pa]", "dl [mm]", "beta [deg]", "dr [um]", "p_o [Pa]", "ddl_dp [mm/MPa]", "dbeta_dp [deg/MPa]", "stage"]
    print("  ".join(f"{h:>18}" for h in head))
    for row in rows:
        vals = [row["p_i"], row["dl"] * 1e3, math.degrees(row["beta"]), row["dr"] * 1e6, row["p_o"],
                row["ddl_dp"] * 1e9, math.degrees(row["dbeta_dp"]) * 1e6]
        print("  ".join(f"{v:>18.10g}" for v in vals) + f"  {row['stage']:>18d}")
    return 0


def cmd_plot(args) -> int:

    sc = scene_mod.load(args.scene)
    for path in plot_scene(sc, Path(args.out)):
        print(path)
    return 0


def cmd_docs(args) -> int:

    path = write_model_md(Path(args.out))
    print(path)
    return 0


def cmd_build(args) -> int:

    specs = args.scene or scene_mod.shipped()
    build_scenes(specs, Path(args.out), check=args.check, verbose=not args.quiet)
    return 0


def cmd_bench(args) -> int:

    return bench_main(args.scene or None, Path(args.out), args.quick)


def cmd_avr(args) -> int:

    specs = args.scene or scene_mod.shipped()
    path = write_report(specs, Path(args.out), tiers=args.tier or None)
    print(path)
    return 0


def cmd_fit(args) -> int:
    """Calibrate a scene to measurements (docs/fit.md): FITTED.toml, the report on stdout, warnings on stderr."""
    res = fit_mod.run(args.scene, args.data, args.free, args.out, args.pressure_unit, args.length_unit,
                      args.angle_unit, args.name)
    sys.stdout.write(fit_mod.report(res))
    print(f"wrote {args.out}")
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.plot:
        for path in plot_fit(res, Path(args.plot)):
            print(path)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mpam_codegen", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    b = sub.add_parser("build", help="emit C for scenes into generated/")
    b.add_argument("--scene", action="append", help="scene file or shipped name (repeatable; default: every shipped scene)")
    b.add_argument("--out", default="generated", help="output folder (default: generated)")
    b.add_argument("--check", action="store_true", help="write nothing; fail if the output folder differs from a fresh build")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=cmd_build)

    s = sub.add_parser("solve", help="evaluate the forward map and Jacobian in Python")
    s.add_argument("--scene", required=True, help="scene file or shipped name")
    s.add_argument("--json", action="store_true", help="print a JSON list, one object per pressure")
    s.add_argument("pressures", nargs="+", type=float, metavar="P", help="pressures, Pa")
    s.set_defaults(func=cmd_solve)

    p = sub.add_parser("plot", help="figures in the manner of the paper's Fig. 6-10")
    p.add_argument("--scene", required=True)
    p.add_argument("--out", required=True, help="folder for the PNG files")
    p.set_defaults(func=cmd_plot)

    d = sub.add_parser("docs", help="regenerate docs/model.md from the sympy derivation")
    d.add_argument("--out", default="docs/model.md")
    d.set_defaults(func=cmd_docs)

    v = sub.add_parser("avr", help="build every scene and tier for the ATmega2560, run in simavr, write docs/avr.md")
    v.add_argument("--scene", action="append", help="scene (repeatable; default: every shipped float scene)")
    v.add_argument("--tier", action="append", help="tier (repeatable; default: every tier)")
    v.add_argument("--out", default="docs/avr.md")
    v.set_defaults(func=cmd_avr)

    bn = sub.add_parser("bench", help="speed against error for every tier and variant: host ns, AVR cycles, "
                                      "baselines; writes docs/bench.md and Pareto plots")
    bn.add_argument("--scene", action="append", help="scene (repeatable; default: every shipped actuator scene)")
    bn.add_argument("--out", default="docs/bench.md")
    bn.add_argument("--quick", action="store_true", help="small grids and few repeats (a smoke test)")
    bn.set_defaults(func=cmd_bench)

    ft = sub.add_parser("fit", help="calibrate a scene to measured pressure against displacement; writes a "
                                    "scene that builds (docs/fit.md)")
    ft.add_argument("--scene", required=True, help="base scene file or shipped name")
    ft.add_argument("--data", required=True, help="CSV: p_i, dl required; beta, direction (inflate/deflate), run")
    ft.add_argument("--free", required=True, help="parameters to fit, comma-separated: k1,k2[,E,gap,r_i,r_b,alpha_deg,nu]")
    ft.add_argument("--out", required=True, help="the fitted scene (TOML) to write")
    ft.add_argument("--plot", metavar="DIR", help="also write DIR/<name>_fit.png (data, fitted curve, residuals)")
    ft.add_argument("--pressure-unit", default="Pa", choices=("Pa", "kPa", "MPa", "bar", "psi"))
    ft.add_argument("--length-unit", default="m", choices=("m", "mm", "um"))
    ft.add_argument("--angle-unit", default="rad", choices=("rad", "deg"), help="of the beta column")
    ft.add_argument("--name", help="C name of the fitted scene (default: the base scene's)")
    ft.set_defaults(func=cmd_fit)

    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
