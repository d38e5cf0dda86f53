"""The generated C on a simulated ATmega2560: accuracy, cycles, flash, RAM, stack.

``python -m mpam_codegen avr`` calls :func:`write_report`, which runs :func:`measure`
for every float scene and tier and writes ``docs/avr.md``.

:func:`measure` emits one scene's C with one tier (:func:`mpam_codegen.build.emit_scene`,
exactly what ``build`` writes, minus the host-measured error comment), compiles it with
avr-gcc ``-Os`` for the atmega2560 into the harness of ``c_harness/avr`` and runs it in
simavr (:mod:`mpam_codegen.targets.avr`).  The firmware evaluates

* the forward map on a few hundred float pressures over the scene's range
  (:func:`mpam_codegen.accuracy.pressure_grid`: both ends, P_c and one float ulp either
  side), compared with the mpmath reference at those very float pressures (MODEL.md
  section 9, on a coarser grid: simavr runs ~10 MHz of AVR time per second);
* the "bad" inputs of MODEL.md section 6 (NaN, +-Inf, negative, subnormal, 1e8, 1e30),
  whose statuses and outputs are returned but kept out of the statistics;
* the inverse on the reference displacements of a subset of the grid (round trip), and
  on non-finite and unreachable displacements.

Cycle counts are Timer1 (clk/1) readings in simavr: exact and repeatable for a given
binary.  Output of :func:`write_report` is deterministic (no dates, no timings).
"""
from __future__ import annotations

import math
import re
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from mpam_codegen.version import __version__
from mpam_codegen.physics import reference
from mpam_codegen import spec as scene_mod
from mpam_codegen.spec.contract import STATUS
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.targets import runner
from mpam_codegen.check.accuracy import pressure_grid
from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import contract
from mpam_codegen.spec import Scene, SceneError
from mpam_codegen.tiers import TIER_NAMES, make_tier, parse_tier
from mpam_codegen.pipeline import build

__all__ = [
    "AvrReportError",
    "DEFAULT_GRID",
    "DEFAULT_INVERSE",
    "bad_forward_inputs",
    "bad_inverse_inputs",
    "measure",
    "toolchain_versions",
    "float_scenes",
    "measurable",
    "render_report",
    "write_report",
]

#: Pressures of the linspace part of the grid (pressure_grid adds P_c +- 1 ulp and the ends).
DEFAULT_GRID = 256
#: Grid pressures whose reference displacement is fed to the inverse (round trip).
DEFAULT_INVERSE = 64

F32 = np.float32
REGENERATE = "python -m mpam_codegen avr"


class AvrReportError(SceneError):
    """A scene that cannot be measured on the AVR (an end-effector, or [target] mcu not the ATmega2560)."""


# ------------------------------------------------------------------ inputs

def bad_forward_inputs(scene: Scene) -> list[tuple[str, float, int, str]]:
    """(label, float32 input, expected status, the state it must equal: "p_min"/"p_max"/"").

    MODEL.md section 6, run time: NaN, +-Inf, negative, subnormal and huge pressures,
    and 1e8 Pa (far beyond any shipped range).  A positive subnormal lies inside
    [p_min, p_max] when p_min = 0: status OK and (to float resolution) the p_min state.
    """
    lo, hi = F32(scene.range.p_min), F32(scene.range.p_max)
    sub = float(np.nextafter(F32(0), F32(1)))          # 1.4e-45, the smallest subnormal
    sub_big = float(F32(1e-39))                        # a larger subnormal
    rows: list[tuple[str, float, int, str]] = [
        ("nan", float("nan"), STATUS["NOT_FINITE"], "p_min"),
        ("+inf", float("inf"), STATUS["NOT_FINITE"], "p_min"),
        ("-inf", float("-inf"), STATUS["NOT_FINITE"], "p_min"),
        ("-1 Pa", -1.0, STATUS["BELOW_RANGE"], "p_min"),
        ("-1e5 Pa", -1e5, STATUS["BELOW_RANGE"], "p_min"),
        ("-1e30 Pa", -1e30, STATUS["BELOW_RANGE"], "p_min"),
        ("-subnormal", -sub, STATUS["BELOW_RANGE"], "p_min"),
        ("1e30 Pa", 1e30, STATUS["ABOVE_RANGE"], "p_max"),
        ("FLT_MAX", float(np.finfo(F32).max), STATUS["ABOVE_RANGE"], "p_max"),
    ]
    if hi < F32(1e8):
        rows.append(("1e8 Pa", 1e8, STATUS["ABOVE_RANGE"], "p_max"))
    for label, x in (("subnormal", sub), ("subnormal 1e-39", sub_big)):
        if lo == 0:
            rows.append((label, x, STATUS["OK"], ""))
        else:
            rows.append((label, x, STATUS["BELOW_RANGE"], "p_min"))
    rows.append(("-0.0", -0.0, STATUS["OK"] if lo == 0 else STATUS["BELOW_RANGE"], "p_min"))
    return rows


def bad_inverse_inputs(dl_min: float, dl_max: float) -> list[tuple[str, float]]:
    """(label, dl): non-finite and unreachable displacements for the inverse."""
    span = max(abs(dl_min), abs(dl_max), 1e-9)
    return [("nan", float("nan")), ("+inf", float("inf")), ("-inf", float("-inf")),
            ("1e30", 1e30), ("-1e30", -1e30),
            ("below DL_MIN", dl_min - 0.5 * span), ("above DL_MAX", dl_max + 0.5 * span)]





# ---------------------------------------------------------------- measure

def _stats(values: Iterable[int]) -> dict | None:
    v = sorted(int(x) for x in values)
    if not v:
        return None
    return {"min": v[0], "median": float(np.median(v)), "max": v[-1], "n": len(v)}




def _as_f32(x: float) -> float:
    with np.errstate(over="ignore"):
        return float(F32(x))


def measure(scene: Scene, tier_name: str, work_dir, n_grid: int = DEFAULT_GRID, *,
            n_inverse: int = DEFAULT_INVERSE, model: Model | None = None,
            extra_pressures: Sequence[float] = (), target=None) -> dict:
    """Build ``scene`` with tier ``tier_name`` for the ATmega2560, run it in simavr, measure.

    ``work_dir`` receives ``gen/`` (the emitted C) and ``avr/`` (objects, firmware).
    ``extra_pressures`` are added to the grid (clipped to the range; as float32).
    Raises :class:`AvrReportError` for a scene whose ``[target] mcu`` is not the ATmega2560
    (or an end-effector scene), :class:`mpam_codegen.targets.avr.AvrToolchainMissing`
    without the toolchain.

    Main keys of the result: ``errors`` ({field: normalized error}), ``max_error``,
    ``stage_mismatches``, ``cycles`` / ``cycles_stage[0|1]`` ({min, median, max, n} over the
    grid, None for an empty stage), ``inverse`` (``error``: round trip, ``cycles``, ``bad``:
    non-finite / unreachable inputs, ``dl_min``, ``dl_max``; None without inverse),
    ``bad`` (bad forward inputs: label, input, want_status, want_state and the AVR row),
    ``flash_bytes``, ``ram_bytes``, ``ram_symbols``, ``uses_malloc``, ``malloc_symbols``,
    ``stack_bytes`` (measured peak below the call), ``stack_static_forward_bytes`` /
    ``stack_static_inverse_bytes`` (-fstack-usage chains), ``footprint`` (all of
    :func:`verify_avr.model_footprint`); the raw rows and the reference for the tests.

    ``target``: :data:`verify_avr.TARGET` (default, the flags above) or :data:`verify_avr.ARDUINO_FLAGS`
    (``-std=gnu11 -Os -flto``, what Arduino builds a library with); with LTO the footprint is
    that of the model in the linked image (:func:`verify_avr.linked_footprint`), which
    ``linked_flash_bytes`` / ``linked_ram_bytes`` give for either target.
    """
    target = target or verify_avr.TARGET

    why = measurable(scene)
    if why is not None:
        raise AvrReportError(f"{getattr(scene, 'source', scene)}: {why}")
    verify_avr.check_toolchain()
    work = Path(work_dir)
    gen, out = work / "gen", work / "avr"
    model = model or Model(scene)
    tier = make_tier(scene, model, tier_name)
    em = build.emit_scene(scene, model, tier)
    build.write(em, gen)
    manifest = contract.read_manifest(gen, scene.name)
    name, fields = scene.name, tuple(scene.outputs.fields)
    c = model.const
    lo, hi = F32(scene.range.p_min), F32(scene.range.p_max)

    # forward inputs: the grid (statistics), then the bad inputs (statuses only)
    p = pressure_grid(scene, model, n_grid)
    if len(extra_pressures):
        ex = np.asarray(extra_pressures, float).astype(F32)
        ex = ex[np.isfinite(ex) & (ex >= lo) & (ex <= hi)].astype(float)
        p = np.unique(np.concatenate([p, ex]))
    bad = bad_forward_inputs(scene)
    ref = reference_at(model, p)

    # inverse inputs: reference dl of a subset of the grid, rounded to float, then bad ones
    inv_round: list[float] = []
    inv_bad: list[tuple[str, float]] = []
    inv_src = np.array([])
    if scene.outputs.inverse:
        idx = np.unique(np.round(np.linspace(0, len(p) - 1, max(2, min(n_inverse, len(p))))).astype(int))
        if math.isfinite(c.P_c):
            idx = np.unique(np.concatenate([idx, np.nonzero(p >= c.P_c)[0][:2]]))
        inv_src = p[idx]
        dl_ref = reference_at(model, inv_src)["dl"]
        inv_round = [float(F32(x)) for x in dl_ref]
        dl_min = manifest["dl_min"]
        dl_max = manifest["dl_max"]
        if dl_min is not None and dl_max is not None:
            inv_bad = bad_inverse_inputs(dl_min, dl_max)
    fwd_inputs = list(p) + [x for _, x, _, _ in bad]
    inv_inputs = inv_round + [_as_f32(x) for _, x in inv_bad]

    elf = verify_avr.build_firmware(name, gen, out, fwd_inputs, inv_inputs, target=target)
    run = verify_avr.run_firmware_report(elf)
    linked = verify_avr.linked_footprint(name, gen, out, elf)
    fp = verify_avr.model_footprint(name, gen, out) if target is verify_avr.TARGET else linked

    rows = run.forward[: len(p)]
    bad_rows = run.forward[len(p):]
    inv_rows = run.inverse[: len(inv_round)]
    inv_bad_rows = run.inverse[len(inv_round):]
    avr = {k: np.array([r[k] for r in rows], float) for k in fields}
    stage = np.array([r["stage"] for r in rows], np.int8)
    status = np.array([r["status"] for r in rows], int)
    errors = {k: reference.normalized_error(avr[k], ref[k]) for k in fields}
    finite = all(math.isfinite(r[k]) for r in run.forward for k in fields)

    inverse = None
    if scene.outputs.inverse:
        p_back = np.array([r["p_i"] for r in inv_rows], float)
        inv_status = np.array([r["status"] for r in inv_rows], int)
        ok = np.isfinite(p_back) & (p_back >= 0)
        dl_back = np.full(p_back.shape, np.nan)
        if ok.any():
            dl_back[ok] = model.forward(p_back[ok])["dl"]
        dl_in = np.array(inv_round, float)
        scale = float(np.max(np.abs(ref["dl"]))) or 1.0
        inverse = {
            "dl": inv_round,
            "p_source": [float(x) for x in inv_src],
            "p": [float(x) for x in p_back],
            "status": [int(s) for s in inv_status],
            # backward error: the displacement the returned pressure gives (Python model,
            # ~1e-12 from the reference) against the requested one, normalized as section 9
            "error": float(np.max(np.abs(dl_back - dl_in)) / scale) if ok.all() else math.inf,
            # forward error in pressure, normalized by p_max (ill-conditioned near the lock;
            # a dl reached twice, stage 0 and just after contact, returns the lower pressure)
            "p_error": float(np.max(np.abs(p_back - inv_src)) / float(hi)),
            "cycles": _stats(r["cycles"] for r in inv_rows),
            "bad": [{"label": lab, "dl": x, "status": int(r["status"]), "p_i": float(r["p_i"])}
                    for (lab, x), r in zip(inv_bad, inv_bad_rows)],
            "dl_min": manifest["dl_min"],
            "dl_max": manifest["dl_max"],
        }

    cyc = [r["cycles"] for r in rows]
    return {
        "scene": name,
        "source": scene.source,
        "tier": tier.name,
        "tier_info": {k: v for k, v in tier.info.items() if isinstance(v, (int, float, str))},
        "tier_text": manifest["tier_description"],
        "fields": fields,
        "P_c": float(c.P_c),
        "P_c_float": manifest["p_c"],
        "gen_dir": str(gen),
        "elf": str(elf),
        "pressures": [float(x) for x in p],
        "forward": rows,
        "raw_forward": run.forward,      # every forward row, grid then bad inputs
        "raw_inverse": run.inverse,      # every inverse row, round trip then bad inputs
        "avr": avr,
        "stage": stage,
        "status": status,
        "reference": ref,
        "errors": errors,
        "max_error": max(errors.values()),
        "stage_mismatches": int(np.count_nonzero(stage != ref["stage"])),
        "all_finite": finite,
        "bad": [{"label": lab, "input": x, "want_status": want, "want_state": st, **r}
                for (lab, x, want, st), r in zip(bad, bad_rows)],
        "inverse": inverse,
        "cycles": _stats(cyc),
        "cycles_stage": {s: _stats(x for x, g in zip(cyc, stage) if g == s) for s in (0, 1)},
        "flash_bytes": fp["flash_bytes"],
        "ram_bytes": fp["ram_bytes"],
        "ram_symbols": fp["ram_symbols"],
        "uses_malloc": fp["uses_malloc"],
        "malloc_symbols": fp["malloc_symbols"],
        "undefined_symbols": fp["undefined_symbols"],
        "stack_bytes": run.stack_below_call,
        # worst call chain inside the model object (-fstack-usage; None: not statically known)
        "stack_static_forward_bytes": fp.get("stack_forward_chain_bytes"),
        "stack_static_inverse_bytes": fp.get("stack_inverse_chain_bytes"),
        "stack_dynamic": fp["stack_dynamic"],
        "footprint": fp,
        "flags": target.label,
        "linked_flash_bytes": linked["flash_bytes"],
        "linked_ram_bytes": linked["ram_bytes"],
    }


def contract_violations(r: dict) -> list[str]:
    """What in one :func:`measure` result breaks docs/contract.md on bad inputs (empty: it holds).

    NaN, +-Inf, negative, subnormal and huge pressures: the documented status, finite outputs,
    the clamped input's state exactly; the inverse of non-finite displacements NOT_FINITE and
    P_MIN, of unreachable ones UNREACHABLE with a pressure in the range; every output finite.
    """
    bad = []
    grid = r["forward"]
    at = {"p_min": grid[0], "p_max": grid[-1]}
    keys = list(r["fields"]) + ["stage"]
    if not r["all_finite"]:
        bad.append("a forward output is not finite")
    for b in r["bad"]:
        if b["status"] != b["want_status"]:
            bad.append(f"forward({b['label']}): status {b['status']}, not {b['want_status']}")
        if b["want_state"] and any(b[k] != at[b["want_state"]][k] for k in keys):
            bad.append(f"forward({b['label']}): not the {b['want_state']} state")
    inv = r["inverse"]
    if inv:
        lo, hi = float(F32(r["pressures"][0])), float(F32(r["pressures"][-1]))
        for b in inv["bad"]:
            if not (math.isfinite(b["p_i"]) and lo <= b["p_i"] <= hi):
                bad.append(f"inverse({b['label']}): p_i = {b['p_i']} outside the range")
            want = STATUS["NOT_FINITE"] if b["label"] in ("nan", "+inf", "-inf") else STATUS["UNREACHABLE"]
            if b["status"] != want or (want == STATUS["NOT_FINITE"] and b["p_i"] != lo):
                bad.append(f"inverse({b['label']}): status {b['status']}, p_i {b['p_i']}")
    return bad


# ----------------------------------------------------------------- report

def _run_text(cmd: list[str], input: str | None = None) -> str:
    """stdout of a version probe ("" if the program is missing, fails or hangs)."""
    try:
        proc = runner.run(cmd, input=input, timeout=30)
    except (runner.ToolMissing, runner.Timeout):
        return ""
    return proc.stdout.strip() if proc.returncode == 0 else ""


def toolchain_versions() -> dict[str, str]:
    """Versions of avr-gcc, avr-libc and simavr (with the Debian package versions when known)."""
    cc = verify_avr.TARGET.cc
    probe = _run_text([cc, f"-mmcu={verify_avr.TARGET.mcu}", "-E", "-dM", "-x", "c", "-"],
                      input="#include <avr/version.h>\n")
    m = re.search(r'__AVR_LIBC_VERSION_STRING__\s+"([^"]+)"', probe)
    v = {"avr-gcc": _run_text([cc, "-dumpversion"]), "avr-libc": m.group(1) if m else "",
         "simavr": ""}
    if runner.which("dpkg-query"):
        for key, pkg in (("avr-gcc", "gcc-avr"), ("avr-libc", "avr-libc"), ("simavr", "simavr")):
            ver = _run_text(["dpkg-query", "-W", "-f=${Version}", pkg])
            if ver:
                v[key] = f"{v[key]} (Debian {pkg} {ver})" if v[key] else f"{ver} (Debian {pkg})"
    return {k: x or "unknown" for k, x in v.items()}


def measurable(sc) -> str | None:
    """None if the scene can be measured on the AVR, else the reason it cannot."""
    if not isinstance(sc, Scene):
        return ("an end-effector scene (three actuators, another C contract); this report "
                "measures single-actuator scenes")
    if sc.target.mcu != verify_avr.TARGET.name:
        return (f"[target] mcu = {sc.target.mcu!r} (real = {sc.target.real!r}): this report measures "
                f"scenes for the {verify_avr.TARGET.name}; use mcu = \"{verify_avr.TARGET.name}\" "
                "(and real = \"float\": avr-gcc's double is 32 bits)")
    return None


def float_scenes(specs: Iterable) -> list[Scene]:
    """The scenes of ``specs`` (paths, shipped names or scenes) that run on the AVR:
    single-actuator scenes with [target] mcu = "atmega2560" (hence real = "float")."""
    out = []
    for s in specs:
        sc = s if not isinstance(s, (str, Path)) else scene_mod.load(s)
        if measurable(sc) is None:
            out.append(sc)
    return out


def _fmt_e(x: float | None) -> str:
    if x is None:
        return "-"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.1e}"


def _fmt_n(x) -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and x.is_integer():
        x = int(x)
    if isinstance(x, float):
        return f"{x:,.1f}"
    return f"{x:,}"


def _cyc(st: dict | None, key: str) -> str:
    return _fmt_n(st[key]) if st else "-"


TABLE_HEAD = ("| scene | tier | fields | cycles min | cycles median | cycles max | stage-1 median "
              "| inverse median | flash B | RAM B | stack B | max norm. error |")
TABLE_RULE = "|---|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|"


def table_row(r: dict) -> str:
    inv = r["inverse"]["cycles"] if r["inverse"] else None
    return (f"| {r['scene']} | {r['tier']} | {len(r['fields'])} | {_cyc(r['cycles'], 'min')} "
            f"| {_cyc(r['cycles'], 'median')} | {_cyc(r['cycles'], 'max')} "
            f"| {_cyc(r['cycles_stage'][1], 'median')} | {_cyc(inv, 'median')} "
            f"| {_fmt_n(r['flash_bytes'])} | {_fmt_n(r['ram_bytes'])} | {_fmt_n(r['stack_bytes'])} "
            f"| {_fmt_e(r['max_error'])} |")


ARDUINO_HEAD = ("| scene | tier | cycles median c99 / Arduino | cycles max c99 / Arduino "
                "| inverse median c99 / Arduino | flash B (linked) c99 / Arduino | max norm. error c99 / Arduino "
                "| contract under the Arduino flags |")
ARDUINO_RULE = "|---|---|--:|--:|--:|--:|--:|---|"


def arduino_row(r: dict, a: dict) -> str:
    """One row of the Arduino-flags table: ``r`` measured with the default flags, ``a`` with the Arduino flags."""
    def pair(x, y):
        return f"{x} / {y}"
    inv_r = r["inverse"]["cycles"] if r["inverse"] else None
    inv_a = a["inverse"]["cycles"] if a["inverse"] else None
    broken = contract_violations(a)
    return (f"| {a['scene']} | {a['tier']} | {pair(_cyc(r['cycles'], 'median'), _cyc(a['cycles'], 'median'))} "
            f"| {pair(_cyc(r['cycles'], 'max'), _cyc(a['cycles'], 'max'))} "
            f"| {pair(_cyc(inv_r, 'median'), _cyc(inv_a, 'median'))} "
            f"| {pair(_fmt_n(r['linked_flash_bytes']), _fmt_n(a['linked_flash_bytes']))} "
            f"| {pair(_fmt_e(r['max_error']), _fmt_e(a['max_error']))} "
            f"| {'holds' if not broken else 'BROKEN: ' + '; '.join(broken[:3])} |")


def arduino_section(results: Sequence[dict], arduino: Sequence[dict]) -> list[str]:
    """The report's section on the users' flags (``-std=gnu11 -Os -flto``), beside the default ones."""
    base = {(r["scene"], r["tier"]): r for r in results}
    a_flags = " ".join(verify_avr.ARDUINO_FLAGS.cflags[1:])
    l_flags = " ".join(x for x in verify_avr.ARDUINO_FLAGS.ldflags[1:] if x not in verify_avr.ARDUINO_FLAGS.strict)
    lines = [
        "",
        "## Under the Arduino flags",
        "",
        "What a user's build does with the same C: the Arduino IDE, arduino-cli and arduino-builder compile a "
        "library's `.c` files with `-std=gnu11 -Os -flto` and function/data sections (Debian's arduino-core-avr "
        "1.8.7 `platform.txt`, board `arduino:avr:mega`), and link with LTO and `--gc-sections`. Here the "
        f"harness and the model are compiled with `{a_flags}` and linked with `{l_flags}`; inputs, reference, "
        "cycle method and error are those above (`measure(..., target=ARDUINO_FLAGS)`). The c99 figures are "
        "the table above's.",
        "",
        "Flash, both columns: the model's symbols in the linked image (avr-nm; a symbol counts if its name, "
        "up to an LTO suffix such as `.lto_priv.0`, is one the model object defines), because an LTO object "
        "holds no machine code. Measured so, the c99 build gives the model-object figure of the table above. "
        "Contract: the bad inputs of the table above (NaN, ±Inf, negative, subnormal, 1e30 Pa, FLT_MAX) give "
        "the documented statuses, finite outputs and the clamped state exactly; the inverse's non-finite and "
        "unreachable displacements give NOT_FINITE / UNREACHABLE (`contract_violations`).",
        "",
        ARDUINO_HEAD,
        ARDUINO_RULE,
    ]
    lines += [arduino_row(base[(a["scene"], a["tier"])], a) for a in arduino if (a["scene"], a["tier"]) in base]
    lines += [
        "",
        "Normalized error per field under the Arduino flags:",
        "",
    ]
    all_fields = [f for f in scene_mod.FIELDS if any(f in r["fields"] for r in arduino)]
    lines.append("| scene | tier | " + " | ".join(all_fields) + " |")
    lines.append("|---|---|" + "--:|" * len(all_fields))
    for r in arduino:
        lines.append(f"| {r['scene']} | {r['tier']} | "
                     + " | ".join(_fmt_e(r["errors"].get(f)) for f in all_fields) + " |")
    return lines


def render_report(results: Sequence[dict], versions: dict[str, str], n_grid: int = DEFAULT_GRID,
                  arduino: Sequence[dict] = ()) -> str:
    f_cpu = verify_avr.F_CPU
    lines = [
        "# The generated C on the ATmega2560",
        "",
        f"> **Measured report: do not edit by hand.** Written by `{REGENERATE}` "
        "(mpam_codegen/avr_report.py); rerun it after changing the generator.",
        "",
        "Regenerate with",
        "",
        "```sh",
        REGENERATE,
        "```",
        "",
        "(`--scene` and `--tier` select a subset; the default is every shipped float scene "
        f"and every tier: {', '.join(TIER_NAMES)}).",
        "",
        "## How it was measured",
        "",
        f"- Code: each scene's C emitted with the given tier by mpam_codegen {__version__} "
        "(`build.emit_scene`, the same code `python -m mpam_codegen build` writes).",
        f"- Compiler: avr-gcc {versions.get('avr-gcc', 'unknown')}, avr-libc "
        f"{versions.get('avr-libc', 'unknown')}, `-mmcu=atmega2560 -Os -std=c99`, linked with `-lm` "
        "into the harness `mpam_codegen/targets/avr/harness.c`.",
        f"- Simulator: simavr {versions.get('simavr', 'unknown')}, `simavr -m atmega2560 -f {f_cpu}`.",
        "- Cycles: Timer1 at clk/1 (one count per CPU cycle) with an overflow counter, read around "
        "one call of `<name>_forward` / `<name>_inverse` made through a volatile function pointer. "
        "The figure is the raw count minus that of the same call to an empty function of the same "
        "signature, minus the harness's own Timer1 overflow interrupts. It **includes** everything "
        "the function does: the wrapper (range and non-finite checks, stage choice), the solve, "
        "the soft-float library (libgcc) and libm calls, the function's prologue and epilogue. It "
        "**excludes** the call and return instructions, the argument set-up and the timer reads.",
        f"- Cycle figures are simavr cycle counts: exact and repeatable for a given binary. At "
        f"{f_cpu / 1e6:g} MHz, 16,000 cycles are 1 ms (a 1 kHz control loop's whole period).",
        f"- Inputs: {n_grid} evenly spaced float pressures over [p_min, p_max] plus P_c and one "
        "float ulp either side (`accuracy.pressure_grid`); the statistics are over these. Bad inputs "
        "(NaN, ±Inf, negative, subnormal, 1e8 Pa, 1e30 Pa, FLT_MAX) are run too and checked by "
        "tests/test_avr_generated.py, but kept out of the statistics.",
        "- Error: normalized error max|y − y_ref| / max|y_ref| per field (MODEL.md section 9) "
        "against the mpmath reference (34 digits) at the same float pressures; the table gives the "
        "worst field. The host build is checked on 10,001+ pressures; the AVR grid is coarser "
        "because simulation is slow.",
        "- Flash and RAM: the model object alone (the generated .c compiled with the same flags), "
        "from avr-size: flash = .text + .rodata + .data initialisers; RAM = .data + .bss + "
        ".rodata (avr-gcc copies .rodata to RAM). The budget is 64 bytes of static RAM and no "
        "malloc/calloc/realloc/free (checked with avr-nm by the tests).",
        "- Stack: peak depth measured in simavr over all the inputs (painted RAM), counted from "
        "the stack pointer at the call: the model with its return address, libgcc and libm, and "
        "possibly one 8-byte Timer1 interrupt frame.",
        "",
        "## Results",
        "",
        TABLE_HEAD,
        TABLE_RULE,
    ]
    lines += [table_row(r) for r in results]
    lines += [
        "",
        "Cycles are per call, over the grid; stage-1 median is over the pressures in contact; "
        "inverse median is over the round-trip displacements. flash/RAM: bytes of the model code "
        "alone; stack: measured peak bytes.",
        "",
        "## Details",
        "",
        "| scene | tier | stage-0 cycles min/median/max | stage-1 cycles min/median/max "
        "| inverse cycles min/median/max | inverse round trip | static stack forward / inverse "
        "| RAM symbols |",
        "|---|---|---|---|---|--:|--:|---|",
    ]
    for r in results:
        def mmm(st):
            return "-" if not st else f"{_fmt_n(st['min'])} / {_fmt_n(st['median'])} / {_fmt_n(st['max'])}"
        inv = r["inverse"]
        syms = ", ".join(f"{s['name']} ({s['size']})" for s in r["ram_symbols"]) or "none"
        lines.append(f"| {r['scene']} | {r['tier']} | {mmm(r['cycles_stage'][0])} | "
                     f"{mmm(r['cycles_stage'][1])} | {mmm(inv['cycles']) if inv else '-'} | "
                     f"{_fmt_e(inv['error']) if inv else '-'} | {_fmt_n(r['stack_static_forward_bytes'])} / "
                     f"{_fmt_n(r['stack_static_inverse_bytes'])} | "
                     f"{syms} |")
    lines += [
        "",
        "Inverse round trip: the reference displacement at grid pressures, rounded to float, "
        "through `<name>_inverse` on the AVR, then back through the Python model; the worst "
        "|dl(p_i) − dl| / max|dl|. Static stack: worst chain inside the model object from "
        "avr-gcc's -fstack-usage, bytes, for `<name>_forward` / `<name>_inverse` (excluding "
        "libgcc/libm; '-' when not statically known, e.g. a dynamically sized frame).",
    ]
    lines += ["", "Tiers, as the emitted C names them:", ""]
    seen = set()
    for r in results:
        if (r["scene"], r["tier"]) not in seen:
            seen.add((r["scene"], r["tier"]))
            lines.append(f"- {r['scene']}, {r['tier']}: {r['tier_text']}")
    lines += ["", "Normalized error per field:", ""]
    all_fields = [f for f in scene_mod.FIELDS if any(f in r["fields"] for r in results)]
    lines.append("| scene | tier | " + " | ".join(all_fields) + " |")
    lines.append("|---|---|" + "--:|" * len(all_fields))
    for r in results:
        lines.append(f"| {r['scene']} | {r['tier']} | "
                     + " | ".join(_fmt_e(r["errors"].get(f)) for f in all_fields) + " |")
    if arduino:
        lines += arduino_section(results, arduino)
    lines.append("")
    return "\n".join(lines)


def write_report(specs: Iterable, out_path, tiers: Sequence[str] | None = None, *,
                 n_grid: int = DEFAULT_GRID, work_dir=None,
                 log: Callable[[str], None] | None = None) -> Path:
    """Measure every float scene of ``specs`` with every tier; write the markdown report.

    Progress goes to stderr, the table rows to stdout as they are measured.  A double
    scene among ``specs`` is reported on stderr and left out; no float scene at all is
    an :class:`AvrReportError`.
    """
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    tiers = tuple(tiers or TIER_NAMES)
    for t in tiers:
        try:
            parse_tier(t)
        except ValueError as exc:
            raise AvrReportError(f"--tier {t!r}: {exc}") from None
    verify_avr.check_toolchain()
    scenes = []
    for s in specs:
        sc = s if not isinstance(s, (str, Path)) else scene_mod.load(s)
        why = measurable(sc)
        if why is not None:
            log(f"[{sc.name}] skipped: {why}")
            continue
        scenes.append(sc)
    if not scenes:
        raise AvrReportError("avr: no scene to measure (only single-actuator scenes with "
                             "[target] mcu = \"atmega2560\" run on the ATmega2560)")
    versions = toolchain_versions()
    results = []
    print(TABLE_HEAD, flush=True)
    print(TABLE_RULE, flush=True)
    with tempfile.TemporaryDirectory(prefix="mpam_avr_") as tmp:
        base = Path(work_dir) if work_dir is not None else Path(tmp)
        for sc in scenes:
            model = Model(sc)
            for t in tiers:
                log(f"[{sc.name}] {t}: emitting C, building for the atmega2560, running in simavr ...")
                # a directory name without ':' (newton:2) or other odd characters
                r = measure(sc, t, base / re.sub(r"[^A-Za-z0-9_.-]", "_", f"{sc.name}_{t}"), n_grid,
                            model=model)
                results.append(r)
                print(table_row(r), flush=True)
        arduino = []
        for sc in scenes:
            model = Model(sc)
            for t in tiers:
                log(f"[{sc.name}] {t}: the same under the Arduino flags (-std=gnu11 -Os -flto) ...")
                a = measure(sc, t, base / re.sub(r"[^A-Za-z0-9_.-]", "_", f"{sc.name}_{t}_arduino"), n_grid,
                            model=model, target=verify_avr.ARDUINO_FLAGS)
                arduino.append(a)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = render_report(results, versions, n_grid, arduino)
    out.write_text(text, encoding="utf-8")
    return out
