"""The three-MPAM end-effector firmware (c_harness/avr/effector_controller) closed loop in simavr.

* ``make hex``: effector_controller.hex, the image a user flashes, valid Intel HEX.
* ``make sim`` (-DPLANT_SIM): three first-order pneumatic plants in place of the ADC; the firmware runs
  its scripted tip steps across eff3's workspace (config.h SIM_SCRIPT) fed through its own UART
  receive path. For each step the tip at the plants' pressures (the Python double model's forward)
  must come within 2 % of D (the workspace's largest displacement) of the tip the firmware aims at
  within SETTLE_MS of the solve and stay there to the step's end; the tip it aims at is the setpoint
  for a reachable one and, for the unreachable last one, the nearest reachable tip (checked against the
  Python reference, physics/effector.py). The worst interrupt and background cycles are reported and
  bounded.
* a second sim build with scripted faults: a sensor failure on channel 2 and an over-pressure on
  channel 3 put all six valves in the safe state within 2 ticks, latch until a clear that is refused
  while the cause persists, and a setpoint is refused while latched.

A missing AVR toolchain is a failure, not a skip. The build and runs go through
mpam_codegen.targets.runner.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.physics import effector as ef
from mpam_codegen.spec import contract, load
from mpam_codegen.targets import avr as va
from mpam_codegen.targets import runner

ROOT = Path(__file__).resolve().parents[1]
FW = ROOT / "c_harness" / "avr" / "effector_controller"
GEN = Path(os.environ.get("MPAM_CONTROLLER_GEN", str(ROOT / "generated"))).resolve()
SCENE = "eff3"
TICK = 16_000                 # cycles of a 1 ms tick
SETTLE_MS = 400               # asserted: within 2 % of D this long after the solve
SETTLE_TOL = 0.02             # of D
T_COLS = ("ms", "xs", "ys", "zs", "xg", "yg", "zg", "xe", "ye", "ze", "ps1", "ps2", "ps3", "pm1", "pm2", "pm3",
          "v1", "v2", "v3", "cyc", "flags", "fault", "pp1", "pp2", "pp3")
Q_COLS = ("ms", "xs", "ys", "zs", "p1", "p2", "p3", "status", "xg", "yg", "zg", "cycles")
D_COLS = ("ticks", "isr_max", "ctrl_max", "inverse_max", "inverse_runs", "forward_max", "telemetry_max",
          "wd_gap_max", "tx_dropped", "rx_rejected")
F_FAULT = 0x40

FAULT_CONFIG = "-DSIM_PRESET=1 -DTELEMETRY_DIV=10U"  # config.h: the fault scenario


def _require_toolchain():
    try:
        va.check_toolchain()
    except va.AvrError as exc:
        pytest.fail(str(exc), pytrace=False)


def _make(out: Path, config: str = "") -> None:
    cmd = ["make", "--no-print-directory", "-C", str(FW), "hex", "sim", f"OUT={out}", f"GEN={GEN}",
           f"SCENE={SCENE}"]
    if config:
        cmd.append(f"CONFIG={config}")
    r = runner.run(cmd, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"{' '.join(cmd)} failed:\n{r.stdout}{r.stderr}", pytrace=False)


def _lines(out: Path) -> list[str]:
    r = runner.run(va.TARGET.run_command(out / "effector_controller_sim.elf"), timeout=180, text=False)
    text = r.stdout + r.stderr
    return [ln for ln in "".join(re.findall(r"\x1b\[32m(.*?)\n\x1b\[0m", text, re.S)).replace("\n", ".").split(".")
            if ln.strip()]


def _rows(lines, tag, cols):
    out = []
    for ln in lines:
        tok = ln.split()
        if tok and tok[0] == tag and len(tok) == len(cols) + 1:
            out.append(dict(zip(cols, (int(x) for x in tok[1:]))))
    return out


@pytest.fixture(scope="module")
def model():
    return ef.EffectorModel(load(SCENE))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    _require_toolchain()
    out = tmp_path_factory.mktemp("effctl")
    _make(out, "-DTELEMETRY_DIV=20U")
    lines = _lines(out)
    return {"out": out, "lines": lines, "t": _rows(lines, "t", T_COLS), "q": _rows(lines, "q", Q_COLS),
            "d": _rows(lines, "d", D_COLS)}


def test_hex_is_valid_intel_hex(run):
    hexf = run["out"] / "effector_controller.hex"
    recs = hexf.read_text().split()
    assert recs[-1] == ":00000001FF"
    for rec in recs:
        b = bytes.fromhex(rec[1:])
        assert rec[0] == ":" and len(b) == b[0] + 5 and sum(b) % 256 == 0, rec


def test_tip_steps_settle(run, model):
    """Every scripted step settles within SETTLE_TOL * D of its goal within SETTLE_MS of its solve."""
    lines, t, q = run["lines"], run["t"], run["q"]
    assert "done" in lines[-1] or any(ln.startswith("done") for ln in lines)
    assert len(q) == 7, [ln for ln in lines if ln.startswith(("q", "a", "e"))]
    D = ef.workspace_extent(model)["displacement_max"]
    tms = np.array([r["ms"] for r in t])
    pp = np.array([[r["pp1"], r["pp2"], r["pp3"]] for r in t], float)
    tip = model.forward(pp)["tip"] * 1e6  # um
    ends = [r["ms"] for r in q[1:]] + [int(tms[-1]) + 1]
    report = []
    for k, (qr, end) in enumerate(zip(q, ends)):
        goal = np.array([qr["xg"], qr["yg"], qr["zg"]], float)
        sel = (tms >= qr["ms"]) & (tms < end)
        err = np.linalg.norm(tip[sel] - goal, axis=1) / (D * 1e6)
        inside = err <= SETTLE_TOL
        # the first sample from which every later one of the step is inside the band
        settle = next((i for i in range(len(inside)) if inside[i:].all()), None)
        assert settle is not None, (k, qr, err)
        settle_ms = int(tms[sel][settle] - qr["ms"])
        report.append(f"step {k + 1} to ({qr['xs']}, {qr['ys']}, {qr['zs']}) um: settled {settle_ms} ms, "
                      f"final error {err[-1]:.4f} D, status {qr['status']}")
        assert settle_ms <= SETTLE_MS, report[-1]
    print("\n" + "\n".join(report))


def test_goals_are_the_python_references(run, model):
    """Reachable setpoints: the firmware aims at the setpoint itself (within 2 um); the unreachable one:
    status UNREACHABLE and the nearest reachable tip, as the Python reference finds it (within 1e-4 D)."""
    D = ef.workspace_extent(model)["displacement_max"]
    for qr in run["q"]:
        s = np.array([qr["xs"], qr["ys"], qr["zs"]], float) * 1e-6
        g = np.array([qr["xg"], qr["yg"], qr["zg"]], float) * 1e-6
        dl, st = model.inverse_dl(s[None, :])
        assert qr["status"] == st[0], qr
        if st[0] == contract.STATUS["OK"]:
            assert np.linalg.norm(g - s) <= 2e-6, qr
        else:
            ref = model.tip_of_dl(dl)[0][0]
            assert abs(np.linalg.norm(g - s) - np.linalg.norm(ref - s)) <= 1e-4 * D, (qr, ref)
            assert qr["status"] == contract.STATUS["UNREACHABLE"]


def test_cycles_reported_and_bounded(run):
    d = run["d"][-1]
    print(f"\nworst cycles: tick ISR {d['isr_max']} (of which the 3 control loops {d['ctrl_max']}; the rest is "
          f"the simulated plants), inverse {d['inverse_max']} ({d['inverse_runs']} solves), forward "
          f"{d['forward_max']}, telemetry line {d['telemetry_max']}, longest gap between watchdog resets "
          f"{d['wd_gap_max']} cycles ({d['wd_gap_max'] / 16e3:.1f} ms)")
    assert d["isr_max"] < TICK                     # the 1 kHz loops keep their rate
    assert d["ticks"] >= 2900
    assert d["ctrl_max"] <= 10_000
    assert d["inverse_max"] <= 40_000 and d["inverse_runs"] == 7
    assert d["wd_gap_max"] < 256_000              # the 16 ms watchdog never expires
    assert d["rx_rejected"] == 0
    t = run["t"]
    assert all(r["fault"] == 0 and not r["flags"] & F_FAULT for r in t)


def test_fault_on_one_channel_makes_all_safe(tmp_path):
    _require_toolchain()
    _make(tmp_path, FAULT_CONFIG)
    lines = _lines(tmp_path)
    t = _rows(lines, "t", T_COLS)
    f = [ln.split() for ln in lines if ln.startswith("f ")]
    e = [ln for ln in lines if ln.startswith("e ")]
    a = [ln for ln in lines if ln.startswith("a ")]
    # channel 2's sensor open at 400 ms: sensor_low latched within 2 ticks
    assert f[0][2] == "2" and "sensor_low" in f[0] and 400 <= int(f[0][1]) <= 402, f
    after = [r for r in t if 405 <= r["ms"] < 900]
    assert after and all(r["v1"] == r["v2"] == r["v3"] == -10000 and r["flags"] & F_FAULT for r in after)
    assert any(x.startswith("e 10 fault_latched") for x in e)      # the setpoint at 600 ms
    assert any(x.startswith("e 11 fault_active") for x in e)       # the clear at 700 ms, sensor still open
    assert any(x.split()[:2] == ["a", "r"] and x.split()[3] == "1" for x in a)   # the clear at 900 ms
    # a setpoint after the clear is executed
    assert _rows(lines, "q", Q_COLS), lines
    ok = [r for r in t if 1100 <= r["ms"] < 1500]
    assert ok and all(r["fault"] == 0 for r in ok)
    # channel 3 over-pressure at 1500 ms: overpressure latched, all valves safe
    assert f[-1][2] == "3" and "overpressure" in f[-1] and 1500 <= int(f[-1][1]) <= 1502, f
    late = [r for r in t if r["ms"] >= 1505]
    assert late and all(r["v1"] == r["v2"] == r["v3"] == -10000 for r in late)
    print(f"\nfault lines: {[' '.join(x) for x in f]}")
