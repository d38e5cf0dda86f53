"""The controller firmware (c_harness/avr/controller) built and run closed loop in simavr.

* ``make hex``: controller.hex, the image a user flashes, must be valid Intel HEX.
* ``make sim`` (-DPLANT_SIM): the firmware with a simulated first-order pneumatic plant
  in place of the ADC runs a scripted sequence of displacement steps by itself (fed
  through its UART receive path), prints telemetry and stops; for each step the
  displacement at the plant's pressure (the Python model's dl at p_plant) must settle
  within 2 % of the step size before the end of the step and stay there; the loop body
  (control in the tick ISR + the generated model's forward map in the main loop) must
  take at most 12,000 of the 16,000 cycles of a 1 ms tick.

Every test runs twice: with the float build ``mpam60`` and with the q15 build ``mpam60_q15``
(config.h ``MODEL_Q15``, docs/q15.md), the same actuator in 16-bit fixed point.

The models are the committed ``generated/mpam60.*`` and ``generated/mpam60_q15.*`` unless
MPAM_CONTROLLER_GEN names another folder (e.g. one written by ``python -m mpam_codegen build --out``).
A missing AVR toolchain is a FAILURE, not a skip.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List

import numpy as np
import pytest

from mpam_codegen.spec import contract
from mpam_codegen.targets import avr as va

ROOT = Path(__file__).resolve().parents[1]
CTRL_DIR = ROOT / "c_harness" / "avr" / "controller"
GEN = Path(os.environ.get("MPAM_CONTROLLER_GEN", str(ROOT / "generated"))).resolve()
SCENE = "mpam60"
#: variant -> (scene, make CONFIG): the float build and the q15 build of the same actuator
VARIANTS = {"float": ("mpam60", ""), "q15": ("mpam60_q15", "-DMODEL_Q15=1")}

F_CPU = 16_000_000
TICK_CYCLES = F_CPU // 1000      # 1 kHz loop
LOOP_BUDGET = 12_000             # asserted: 75 % of a tick
SIM_TIMEOUT = 60.0               # s wall
SETTLE_TOL = 0.02                # of the step size
MIN_SETTLED_FRACTION = 0.25      # the step's last quarter at least must be in the band

# Telemetry line "t ..." (controller.c, telemetry_task), PLANT_SIM build.
T_COLS = ("ms", "dl_set_um", "p_set", "p_meas", "dl_model_um", "duty_in", "duty_out",
          "cyc_ctrl", "cyc_model", "cyc_loop_max", "flags", "skipped", "fault", "p_plant")
# Summary line "d ..." (controller.c, summary).
D_COLS = ("ticks", "model_runs", "skipped", "loop_min", "loop_max", "ctrl_max",
          "model_min", "model_max", "isr_max", "inverse_max", "telemetry_max", "tx_dropped",
          "rx_rejected")
F_SENSOR, F_OVERP, F_OFF, F_FAULT = 0x01, 0x02, 0x04, 0x40


def _require_toolchain() -> None:
    msg = None
    try:
        va.check_toolchain()
    except va.AvrError as exc:
        msg = str(exc)
    if msg is not None:
        pytest.fail(msg, pytrace=False)
    if shutil.which("avr-objcopy") is None:
        pytest.fail("AVR toolchain missing: avr-objcopy not found on PATH. Install the "
                    f"Debian packages: apt-get install {va.APT_PACKAGES}", pytrace=False)


# ------------------------------------------------------------------------- build/run

_cache: Dict[str, object] = {}


@dataclass(frozen=True)
class Work:
    """Where one variant's firmware is built, and which variant (VARIANTS) it is."""
    path: Path
    variant: str

    @property
    def scene(self) -> str:
        return VARIANTS[self.variant][0]


@pytest.fixture(scope="module", params=list(VARIANTS))
def workdir(request, tmp_path_factory) -> Work:
    return Work(tmp_path_factory.mktemp(f"controller_{request.param}"), request.param)


def _build(work: Work) -> Path:
    _require_toolchain()
    key = f"build:{work.variant}"
    if key not in _cache:
        scene_name, config = VARIANTS[work.variant]
        for ext in (".c", ".h"):
            assert (GEN / f"{scene_name}{ext}").is_file(), f"{GEN / (scene_name + ext)} not found"
        cmd = ["make", "--no-print-directory", "-C", str(CTRL_DIR), "hex", "sim",
               f"OUT={work.path}", f"GEN={GEN}", f"SCENE={scene_name}", f"CONFIG={config}"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.fail(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n"
                        f"{proc.stdout}{proc.stderr}", pytrace=False)
        _cache[key] = work.path
    return _cache[key]  # type: ignore[return-value]


@dataclass
class SimRun:
    wall_s: float
    lines: List[str]
    t: Dict[str, np.ndarray] = field(default_factory=dict)
    acks: List[List[str]] = field(default_factory=list)
    errors: List[str] = field(default_factory=list)
    summary: Dict[str, int] = field(default_factory=dict)
    done: bool = False


_GREEN = re.compile(r"\x1b\[32m(.*?)\n\x1b\[0m", re.S)
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")


def _uart_lines(output: str) -> List[str]:
    """simavr 1.6 prints UART0 in green chunks, one per '\\n' (shown as '.');
    the firmware never prints '.' itself."""
    chunks = _GREEN.findall(output)
    if chunks:
        raw = "".join(chunks).split(".")
    else:                                   # other simavr builds: plain lines
        raw = re.split(r"[\n.]", _ANSI.sub("", output))
    return [r.strip() for r in raw if r.strip()]


def _run_sim(workdir: Work) -> SimRun:
    out = _build(workdir)
    key = f"sim:{workdir.variant}"
    if key in _cache:
        return _cache[key]  # type: ignore[return-value]
    elf = out / "controller_sim.elf"
    cmd = [shutil.which("simavr") or "simavr", "-m", "atmega2560", "-f", str(F_CPU), str(elf)]
    t0 = time.monotonic()
    try:
        proc = subprocess.run(cmd, capture_output=True, timeout=SIM_TIMEOUT)
    except subprocess.TimeoutExpired as exc:
        tail = ((exc.stdout or b"") + (exc.stderr or b"")).decode("latin-1")[-3000:]
        pytest.fail(f"simavr did not finish within {SIM_TIMEOUT:.0f} s: {' '.join(cmd)}\n{tail}",
                    pytrace=False)
    wall = time.monotonic() - t0
    text = (proc.stdout + proc.stderr).decode("latin-1")
    assert proc.returncode == 0, f"simavr exited with {proc.returncode}\n{text[-3000:]}"
    run = SimRun(wall_s=wall, lines=_uart_lines(text))
    rows = []
    for line in run.lines:
        tok = line.split()
        tag = tok[0]
        if tag == "t":
            assert len(tok) == 1 + len(T_COLS), f"bad telemetry line {line!r}"
            rows.append([int(x) for x in tok[1:]])
        elif tag == "a":
            run.acks.append(tok[1:])
        elif tag == "e":
            run.errors.append(line)
        elif tag == "d" and len(tok) > 1:
            assert len(tok) == 1 + len(D_COLS), f"bad summary line {line!r}"
            run.summary = dict(zip(D_COLS, (int(x) for x in tok[1:])))
        elif tag == "done":
            run.done = True
    assert rows, f"no telemetry in the simavr output:\n{text[-3000:]}"
    arr = np.array(rows, dtype=float)
    run.t = {name: arr[:, i] for i, name in enumerate(T_COLS)}
    _cache[key] = run
    return run


def _model():
    """The Python model of the actuator (mpam60; the q15 build mpam60_q15 is the same actuator)."""
    if "model" not in _cache:
        from mpam_codegen.physics import model
        from mpam_codegen import spec as scene
        _cache["model"] = model.Model(scene.load(SCENE))
    return _cache["model"]


def _dl_of(p: np.ndarray) -> np.ndarray:
    """The model's displacement (m) at pressures p (Pa): the Python model of the scene."""
    return np.asarray(_model().forward(np.asarray(p, dtype=float))["dl"])  # type: ignore[union-attr]


# -------------------------------------------------------------------------- tests

def _intel_hex_bytes(path: Path) -> int:
    """Validate an Intel HEX file; return the number of data bytes."""
    n = 0
    eof = False
    lines = path.read_text().splitlines()
    assert lines, f"{path} is empty"
    for k, line in enumerate(lines, 1):
        assert not eof, f"{path}:{k}: data after the EOF record"
        assert re.fullmatch(r":([0-9A-Fa-f]{2})+", line), f"{path}:{k}: not a HEX record: {line!r}"
        rec = bytes.fromhex(line[1:])
        assert len(rec) >= 5 and len(rec) == 5 + rec[0], f"{path}:{k}: bad record length"
        assert sum(rec) & 0xFF == 0, f"{path}:{k}: bad checksum"
        rtype = rec[3]
        assert rtype in (0, 1, 2, 3, 4, 5), f"{path}:{k}: record type {rtype}"
        if rtype == 0:
            n += rec[0]
        elif rtype == 1:
            eof = True
    assert eof, f"{path}: no EOF record"
    return n


def test_hex_image(workdir):
    out = _build(workdir)
    hexfile = out / "controller.hex"
    assert hexfile.is_file(), "make hex did not write controller.hex"
    n = _intel_hex_bytes(hexfile)
    size = subprocess.run(["avr-size", "-A", str(out / "controller.elf")],
                          capture_output=True, text=True, check=True).stdout
    secs = {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\.\w+)\s+(\d+)", size, re.M)}
    flash = secs.get(".text", 0) + secs.get(".data", 0)
    ram = secs.get(".data", 0) + secs.get(".bss", 0)
    print(f"\ncontroller.hex: {n} bytes of flash image (.text {secs.get('.text', 0)}, "
          f".data {secs.get('.data', 0)}), static RAM {ram} bytes (.bss {secs.get('.bss', 0)})"
          f"; model from {GEN}")
    assert n == flash, f"HEX holds {n} bytes, the ELF's .text + .data are {flash}"
    assert n <= 256 * 1024 - 8 * 1024, "does not fit beside the 8 KiB Mega 2560 bootloader"
    assert ram <= 8 * 1024 - 1024, "static RAM leaves less than 1 KiB of stack"


def test_closed_loop_settles(workdir):
    run = _run_sim(workdir)
    t = run.t
    print(f"\nsimavr: {run.wall_s:.1f} s wall for {int(t['ms'][-1])} ms simulated "
          f"({len(t['ms'])} telemetry lines); model from {GEN}")
    assert run.done, "the firmware did not print 'done'"
    assert not run.errors, f"firmware errors: {run.errors}"
    assert run.summary, "no summary line"
    assert run.summary["tx_dropped"] == 0, "telemetry lines were dropped (UART too slow)"
    assert np.all(np.diff(t["ms"]) > 0) and np.max(np.diff(t["ms"])) <= 40, \
        "telemetry not periodic"
    flags = t["flags"].astype(int)
    assert not np.any(flags & (F_SENSOR | F_OVERP | F_FAULT)), \
        "sensor-fault, over-pressure or latched-fault flag raised"
    assert not np.any(t["fault"]), f"a fault latched: {sorted(set(t['fault'].astype(int)))}"
    assert run.summary["rx_rejected"] == 0, "the firmware rejected a scripted line"

    # Setpoint changes as the firmware saw them (the acks, in order) and in the trace.
    sets = [int(a[1]) for a in run.acks if a[0] == "s"]
    assert len(sets) >= 2, f"expected the scripted setpoints, got acks {run.acks}"
    assert all(int(a[3]) == 0 for a in run.acks if a[0] == "s"), f"inverse status: {run.acks}"
    dl = _dl_of(t["p_plant"])                   # m, at the plant's pressure
    ms = t["ms"]
    dl_set = t["dl_set_um"].astype(int)
    starts = [int(np.argmax(dl_set == s)) for s in sets]
    assert starts == sorted(starts) and all(dl_set[i] == s for i, s in zip(starts, sets)), \
        "setpoints missing in the telemetry"

    print(f"{'step (mm)':>16} {'rise10-90':>9} {'settle':>7} {'overshoot':>9} "
          f"{'final err':>10} {'band':>7}  p_set")
    failures = []
    prev = 0.0
    for k, s in enumerate(sets):
        i0 = starts[k]
        i1 = starts[k + 1] if k + 1 < len(sets) else len(ms)
        t_step = ms[i0 - 1] if i0 > 0 else 0.0          # last sample before the change
        tt = ms[i0:i1] - t_step
        y = dl[i0:i1]
        target = s * 1e-6
        step = target - prev
        band = SETTLE_TOL * abs(step)
        inside = np.abs(y - target) <= band
        outside = np.nonzero(~inside)[0]
        settle_idx = 0 if len(outside) == 0 else outside[-1] + 1
        frac = (y - prev) / step
        i10 = int(np.argmax(frac >= 0.1)) if np.any(frac >= 0.1) else None
        i90 = int(np.argmax(frac >= 0.9)) if np.any(frac >= 0.9) else None
        rise = (tt[i90] - tt[i10]) if i10 is not None and i90 is not None else float("nan")
        overshoot = max(0.0, float(frac.max()) - 1.0) * 100.0
        final = (y[-1] - target) * 1e6
        settle = tt[settle_idx] if settle_idx < len(tt) else float("nan")
        p_set = int(t["p_set"][i0])
        print(f"{prev * 1e3:+6.1f} -> {target * 1e3:+6.1f} {rise:7.0f}ms {settle:5.0f}ms "
              f"{overshoot:8.1f}% {final:+8.1f}um {band * 1e6:5.0f}um  {p_set} Pa")
        duration = tt[-1]
        if settle_idx >= len(tt) or settle > (1.0 - MIN_SETTLED_FRACTION) * duration:
            failures.append(f"step to {s} um: not settled within {band * 1e6:.0f} um "
                            f"(last {len(tt) - settle_idx} of {len(tt)} samples in the band, "
                            f"final error {final:+.1f} um)")
        prev = target
    assert not failures, "; ".join(failures)


def test_model_estimate_in_firmware(workdir):
    """The firmware's dl_model (generated C on the AVR, at p_meas) is the model's dl."""
    run = _run_sim(workdir)
    t = run.t
    ref = _dl_of(t["p_meas"]) * 1e6
    err = np.abs(t["dl_model_um"] - ref)
    # Rows where the model kept up with every tick over the last telemetry period: the
    # estimate belongs to the same tick as p_meas (otherwise it may lag a tick or more).
    fresh = np.concatenate([[False], np.diff(t["skipped"]) == 0])
    print(f"\ndl_model - model(p_meas): median {np.median(err):.2f} um, max {err.max():.2f} um "
          f"over all rows; max {err[fresh].max() if fresh.any() else float('nan'):.2f} um over "
          f"{int(fresh.sum())} rows without skipped ticks")
    assert fresh.any(), "the model never kept up with the tick (see test_loop_budget)"
    tol = 1.0  # um: the telemetry's rounding to um (0.5) and float rounding
    if workdir.variant == "q15":
        # the q15 build's own stated error (its manifest, in LSB of dl), and the pressure's rounding
        # to the nearest code (half a code) plus half a code for p_meas printed in whole Pa, at the
        # steepest slope of dl over the range
        m = contract.read_manifest(GEN, workdir.scene)
        q = m["q15"]
        slope = float(np.max(np.abs(_model().forward(np.linspace(m["p_min"], m["p_max"], 20001))["ddl_dp"])))
        pa_per_code = (m["p_max"] - m["p_min"]) / 65535
        tol = 0.5 + 1e6 * (q["errors_lsb"]["dl"] * q["scales"]["dl"] + pa_per_code * slope) + 1e-3
        print(f"q15: tolerance {tol:.3f} um (0.5 um telemetry rounding, {q['errors_lsb']['dl']} LSB stated error, "
              f"one code {pa_per_code:.2f} Pa x {slope:.3g} m/Pa)")
    assert err[fresh].max() <= tol, "firmware's estimate differs from the model"


def test_loop_budget(workdir):
    run = _run_sim(workdir)
    d = run.summary
    assert d, "no summary line"
    t = run.t
    active = t["flags"].astype(int) & F_OFF == 0
    loop = (t["cyc_ctrl"] + t["cyc_model"])[active]
    print(f"\nloop body (control in the tick ISR + {workdir.scene}_forward), cycles of {TICK_CYCLES} per "
          f"tick: min {d['loop_min']}, median {np.median(loop):.0f} (telemetry samples), "
          f"max {d['loop_max']}")
    print(f"  control part max {d['ctrl_max']}, model part min {d['model_min']} / median "
          f"{np.median(t['cyc_model'][active]):.0f} / max {d['model_max']}; "
          f"tick ISR max {d['isr_max']} (incl. the simulated plant); "
          f"inverse (per setpoint) max {d['inverse_max']}; telemetry line max {d['telemetry_max']}")
    print(f"  model evaluations {d['model_runs']} over {d['ticks']} ticks, "
          f"{d['skipped']} ticks skipped by the model task")
    assert d["loop_max"] <= LOOP_BUDGET, (
        f"loop body max {d['loop_max']} cycles > {LOOP_BUDGET} (of {TICK_CYCLES} per 1 ms tick): "
        f"the model's forward map (max {d['model_max']}) does not fit in every tick")
