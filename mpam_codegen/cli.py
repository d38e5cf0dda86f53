"""Command line: ``python -m mpam_codegen <command>``.

Every failure of a command is one line on stderr, ``error: ...``, and exit status 2 (a
Ctrl-C: ``error: interrupted``, 130); argparse's own usage errors are printed as argparse
prints them.  An unexpected exception is one line too, ``error: internal error: ...``; its
traceback is printed only when ``MPAM_CODEGEN_DEBUG`` is set (to anything but ``0``).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import traceback
from pathlib import Path

from mpam_codegen import spec as scene_mod
from mpam_codegen.spec import FIELDS, SceneError
from mpam_codegen.spec.scene import _fmt
from mpam_codegen.physics.model import Model
import numpy as np
from mpam_codegen.physics.effector import EffectorModel
from mpam_codegen.physics.reference import ReferenceError as MpmathReferenceError
from mpam_codegen.targets.avr import AvrError
from mpam_codegen.targets.host import HarnessError
from mpam_codegen.targets.runner import Timeout, ToolMissing
from mpam_codegen.check.effector import EffectorHarnessError
from mpam_codegen.reports.plots import plot_scene
from mpam_codegen.reports.model_doc import write_model_md
from mpam_codegen.pipeline.build import build_scenes
from mpam_codegen.pipeline.library import build_library
from mpam_codegen.reports.bench import main as bench_main
from mpam_codegen.reports.avr import write_report
from mpam_codegen.reports.effector_doc import write_section as write_effector_section
from mpam_codegen.check import misra as misra_check
from mpam_codegen.reports import misra as misra_report
from mpam_codegen.calibrate import fit as fit_mod
from mpam_codegen.check import verify as verify_mod
from mpam_codegen.reports.fit_plot import plot_fit

#: errors a command raises for a reason the user can act on: printed as their message
KNOWN_ERRORS = (SceneError, HarnessError, AvrError, EffectorHarnessError, MpmathReferenceError, ToolMissing, Timeout,
                ValueError)


def _in_range(sc, pressures, extrapolate: bool) -> list[bool]:
    """Per pressure, whether it lies in the scene's [range]; refused (ValueError) unless ``extrapolate``."""
    bad = [x for x in pressures if not (math.isfinite(x) and x >= 0)]
    if bad:
        raise ValueError(f"solve: pressures must be finite and >= 0 Pa, got {_fmt(bad[0])}")
    r = sc.range
    ok = [r.p_min <= x <= r.p_max for x in pressures]
    if not all(ok) and not extrapolate:
        out = [x for x, k in zip(pressures, ok) if not k]
        more = f" (and {len(out) - 1} more)" if len(out) > 1 else ""
        raise ValueError(f"solve: pressure {_fmt(out[0])} Pa{more} is outside the range of {sc.source}, "
                         f"[range] p_min = {_fmt(r.p_min)} to p_max = {_fmt(r.p_max)} Pa; "
                         "give --extrapolate to evaluate the model there anyway")
    return ok


def cmd_solve(args) -> int:
    sc = scene_mod.load(args.scene)
    if getattr(sc, "kind", None) == "effector":
        return solve_effector(sc, args)
    ok = _in_range(sc, args.pressures, args.extrapolate)
    m = Model(sc)
    p = np.array(args.pressures, dtype=float)
    r = m.forward(p)
    rows = [{"p_i": float(p[i]), **{k: float(r[k][i]) for k in FIELDS}, "stage": int(r["stage"][i])}
            for i in range(len(p))]
    if args.extrapolate:
        for row, k in zip(rows, ok):
            row["in_range"] = k
    if args.json:
        json.dump(rows, sys.stdout)
        sys.stdout.write("\n")
        return 0
    c = m.const
    print(f"scene {sc.name} ({sc.source}): P_c = {c.P_c:.6g} Pa, beta_c = {math.degrees(c.beta_c):.6f} deg"
          + (f", beta_lock = {math.degrees(c.beta_lock):.6f} deg" if c.beta_lock is not None else ""))
    head = ["p_i [Pa]", "dl [mm]", "beta [deg]", "dr [um]", "p_o [Pa]", "ddl_dp [mm/MPa]", "dbeta_dp [deg/MPa]", "stage"]
    head += ["in range"] if args.extrapolate else []
    print("  ".join(f"{h:>18}" for h in head))
    for row in rows:
        vals = [row["p_i"], row["dl"] * 1e3, math.degrees(row["beta"]), row["dr"] * 1e6, row["p_o"],
                row["ddl_dp"] * 1e9, math.degrees(row["dbeta_dp"]) * 1e6]
        print("  ".join(f"{v:>18.10g}" for v in vals) + f"  {row['stage']:>18d}"
              + (f"  {'yes' if row['in_range'] else 'NO':>18}" if args.extrapolate else ""))
    return 0


def solve_effector(eff, args) -> int:
    """``python -m mpam_codegen solve --scene eff3 P1 P2 P3 [P1 P2 P3 ...]``: the tip in Python."""
    vals = list(args.pressures)
    if len(vals) % 3:
        raise ValueError(f"solve: scene {eff.name} is an end-effector: give pressures in triples P1 P2 P3 "
                         f"(got {len(vals)} numbers)")
    ok = _in_range(eff, vals, args.extrapolate)
    m = EffectorModel(eff)
    P = np.array(vals, float).reshape(-1, 3)
    r = m.forward(P)
    rows = [{"p": P[i].tolist(), "tip": r["tip"][i].tolist(), "J": r["J"][i].tolist(), "dl": r["dl"][i].tolist()}
            for i in range(len(P))]
    if args.extrapolate:
        for i, row in enumerate(rows):
            row["in_range"] = all(ok[3 * i: 3 * i + 3])
    if args.json:
        json.dump(rows, sys.stdout)
        sys.stdout.write("\n")
        return 0
    print(f"scene {eff.name} ({eff.source}): end-effector, offset = {eff.offset:g} m, phases = "
          f"{', '.join(f'{x:g}' for x in eff.phases_deg)} deg")
    head = ["p1 [kPa]", "p2 [kPa]", "p3 [kPa]", "x [mm]", "y [mm]", "z [mm]", "dl1 [mm]", "dl2 [mm]", "dl3 [mm]"]
    head += ["in range"] if args.extrapolate else []
    print("  ".join(f"{h:>12}" for h in head))
    for row in rows:
        v = [x / 1e3 for x in row["p"]] + [x * 1e3 for x in row["tip"]] + [x * 1e3 for x in row["dl"]]
        print("  ".join(f"{x:>12.7g}" for x in v)
              + (f"  {'yes' if row['in_range'] else 'NO':>12}" if args.extrapolate else ""))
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

    if args.arduino is not None:  # one scene as an Arduino/PlatformIO/CMake library (pipeline/library.py)
        build_library(args.scene, Path(args.arduino), out_dir=Path(args.out) if args.out else None,
                      check=args.check, verbose=not args.quiet)
        return 0
    specs = args.scene or scene_mod.shipped()
    build_scenes(specs, Path(args.out or "generated"), check=args.check, verbose=not args.quiet)
    if not args.check and not args.scene and args.out in (None, "generated") and misra_report.DOC.is_file():
        # the repository's deviation record goes with the C it describes (issue 15)
        if misra_check.available("misra") and misra_check.available("clang") and misra_check.available("avr-gcc"):
            print(misra_report.write(misra_report.DOC, Path("generated")))
        else:
            print(f"{misra_report.DOC} not refreshed: cppcheck, clang or avr-gcc is missing "
                  "(sh tools/bootstrap installs them; then `python -m mpam_codegen misra`)", file=sys.stderr)
    return 0


def cmd_bench(args) -> int:

    return bench_main(args.scene or None, Path(args.out), args.quick)


def cmd_avr(args) -> int:

    specs = args.scene or scene_mod.shipped()
    scenes = [scene_mod.load(s) for s in specs]
    actuators = [sc for sc in scenes if not isinstance(sc, scene_mod.EffectorScene)]
    if actuators:
        print(write_report(actuators, Path(args.out), tiers=args.tier or None))
    for eff in scenes:
        if isinstance(eff, scene_mod.EffectorScene) and eff.target.mcu == "atmega2560":
            print(write_effector_section(eff, Path(args.gen), Path(args.effector_doc),
                                         log=lambda s: print(s, file=sys.stderr, flush=True)))
    return 0


def cmd_misra(args) -> int:
    """docs/misra.md from the checks of check/misra.py on generated/ (--check: fail when it is stale)."""
    print(misra_report.write(Path(args.out), Path(args.gen), check=args.check))
    return 0


def cmd_verify(args) -> int:
    """The checks of docs/verify.md on the emitted pair of a scene; exit status 1 when one fails."""
    sc = scene_mod.load(args.scene)
    log = (lambda m: None) if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
    with tempfile.TemporaryDirectory(prefix="mpam_verify_") as tmp:
        rep = verify_mod.verify(sc, Path(args.dir), Path(tmp), exhaustive_sweep=args.exhaustive, log=log)
    sys.stdout.write(verify_mod.table(rep))
    return 0 if rep.ok else 1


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
    b.add_argument("--out", help="output folder (default: generated; with --arduino: none unless given)")
    b.add_argument("--arduino", metavar="DIR", help="write the one --scene as the library folder DIR: Arduino "
                   "(library.properties, examples/), PlatformIO (library.json) and CMake (CMakeLists.txt)")
    b.add_argument("--check", action="store_true", help="write nothing; fail if the output folder differs from a fresh build")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=cmd_build)

    s = sub.add_parser("solve", help="evaluate the forward map and Jacobian in Python")
    s.add_argument("--scene", required=True, help="scene file or shipped name")
    s.add_argument("--json", action="store_true", help="print a JSON list, one object per pressure")
    s.add_argument("--extrapolate", action="store_true",
                   help="evaluate pressures outside the scene's [range] too, marking each row (in_range)")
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
    v.add_argument("--effector-doc", default="docs/effector.md",
                   help="page whose generated section gets the effector scenes' AVR figures")
    v.add_argument("--gen", default="generated", help="folder of the emitted effector C measured (default: generated)")
    v.set_defaults(func=cmd_avr)

    mi = sub.add_parser("misra", help="cppcheck's MISRA C:2012 addon and strict compiler warnings on generated/, "
                                      "write the deviation record docs/misra.md")
    mi.add_argument("--out", default="docs/misra.md")
    mi.add_argument("--gen", default="generated", help="folder of the emitted C checked (default: generated)")
    mi.add_argument("--check", action="store_true", help="write nothing; fail when the page is stale")
    mi.set_defaults(func=cmd_misra)

    bn = sub.add_parser("bench", help="speed against error for every tier and variant: host ns, AVR cycles, "
                                      "baselines; writes docs/bench.md and Pareto plots")
    bn.add_argument("--scene", action="append", help="scene (repeatable; default: every shipped actuator scene)")
    bn.add_argument("--out", default="docs/bench.md")
    bn.add_argument("--quick", action="store_true", help="small grids and few repeats (a smoke test)")
    bn.set_defaults(func=cmd_bench)

    vf = sub.add_parser("verify", help="check an emitted pair: every float's error against the header, "
                                       "monotonicity, round trip, statuses under compiler flags and sanitizers "
                                       "(docs/verify.md)")
    vf.add_argument("--scene", required=True, help="scene file or shipped name")
    vf.add_argument("--dir", default="generated", help="folder holding <name>.h, <name>.c, <name>.json "
                                                       "(default: generated)")
    vf.add_argument("--exhaustive", action="store_true", help="every float of the range (float actuator scenes; "
                                                              "about 2 minutes on 2 cores); an end-effector: "
                                                              "10x the random triples")
    vf.add_argument("--quiet", action="store_true", help="no progress on stderr")
    vf.set_defaults(func=cmd_verify)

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

    args = ap.parse_args(argv)  # a usage error: argparse prints it and exits 2
    return run(args.func, args)


def _debug() -> bool:
    return os.environ.get("MPAM_CODEGEN_DEBUG", "") not in ("", "0")


def _say(msg: str) -> None:
    """``error: <msg>`` as one line (a message of several lines: its first, the rest with MPAM_CODEGEN_DEBUG)."""
    lines = [ln for ln in str(msg).splitlines() if ln.strip()] or [type(msg).__name__]
    first = lines[0]
    if len(lines) > 1:
        first += (f" ({len(lines) - 1} more lines below)" if _debug()
                  else f" ({len(lines) - 1} more lines: set MPAM_CODEGEN_DEBUG=1 to see them)")
    print(f"error: {first}", file=sys.stderr, flush=True)
    if len(lines) > 1 and _debug():
        print("\n".join(lines[1:]), file=sys.stderr, flush=True)


def _os_message(exc: OSError) -> str:
    reason = exc.strerror or str(exc)
    if exc.filename is None:
        return reason
    if getattr(exc, "filename2", None) is not None:
        return f"{exc.filename} -> {exc.filename2}: {reason}"
    return f"{exc.filename}: {reason}"


def run(func, *args) -> int:
    """``func(*args)`` as a command: its return code, or one ``error:`` line and 2 (130 for Ctrl-C)."""
    try:
        code = func(*args)
        sys.stdout.flush()  # a closed pipe shows up here, not at interpreter exit
        return code
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr, flush=True)
        return 130
    except BrokenPipeError:
        # stdout went away (``solve ... | head``): say so once; no flush of stdout at exit
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        _say("standard output was closed (broken pipe)")
        return 2
    except ModuleNotFoundError as exc:  # an optional dependency (matplotlib, scipy)
        if _debug():
            traceback.print_exc()
        _say(f"{exc.name} is not installed: pip install 'mpam_codegen[plot]' (or pip install {exc.name})")
        return 2
    except KNOWN_ERRORS as exc:
        if _debug():
            traceback.print_exc()
        _say(str(exc) or type(exc).__name__)
        return 2
    except OSError as exc:
        if _debug():
            traceback.print_exc()
        _say(_os_message(exc))
        return 2
    except Exception as exc:  # a bug: still one line, the traceback on request
        if _debug():
            traceback.print_exc()
        msg = " ".join(str(exc).split()) or "(no message)"
        print(f"error: internal error: {type(exc).__name__}: {msg} (set MPAM_CODEGEN_DEBUG=1 for the traceback)",
              file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
