"""Fault injection on the controller firmware as flashed (issue 11).

The bench (c_harness/avr/controller/faultbench/faultbench.c, linked against libsimavr)
runs the unmodified ``controller.elf`` that ``make hex`` builds on a simulated
ATmega2560, closes the loop through a first-order pneumatic plant, injects transducer
voltages (ADC0) and UART bytes (RXD0, also with framing errors and overruns) on a timed
script, forces the program counter for a hung CPU, and records the two valve outputs
(from the Timer4 and port H registers after every instruction), the UART output and
resets, all in CPU cycles. simavr is cycle-accurate and deterministic: the times below are
exact cycle counts of this build, not wall-clock measurements.

Each scenario asserts the time from the fault to the safe valves (inflate closed, bleed
fully open), that the fault latches until the clear command ``r`` (refused while the
cause persists), and what the telemetry names. Faults seen through the ADC are injected
at 11 instants over one 1 ms tick, anchored on the ADC's sample-and-hold instant so that
the shortest and the longest time are both hit exactly; hangs likewise, anchored on the
watchdog reset instruction; the plausibility cases at 16 phases. docs/controller.md holds
the fault table; ``test_fault_table_is_measured`` requires its measured cells to be these.
``python tests/test_controller_faults.py`` prints the rows, ``--write`` puts them into
the doc.

A missing tool is a FAILURE naming the Debian package (gcc-avr, avr-libc, simavr,
libsimavr-dev), not a skip.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from functools import reduce
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import pytest

from mpam_codegen.targets import avr as va

ROOT = Path(__file__).resolve().parents[1]
CTRL_DIR = ROOT / "c_harness" / "avr" / "controller"
GEN = Path(os.environ.get("MPAM_CONTROLLER_GEN", str(ROOT / "generated"))).resolve()
SCENE = "mpam60"
DOC = ROOT / "docs" / "controller.md"

BENCH_APT = "libsimavr-dev"
SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
RUN_TIMEOUT = 60.0                   # s wall per bench run (a run takes well under 1 s)

# --- the firmware's constants (config.h defaults) the assertions are derived from
F_CPU = 16_000_000
TICK = F_CPU // 1000                 # cycles per 1 kHz tick
WDT_CYCLES = (2048 << 0) * F_CPU // 128_000   # WDTO_15MS: 2048 cycles of 128 kHz = 16 ms
PLAUS_WINDOW_TICKS = 20              # PLAUS_WINDOW_MS
RX_TIMEOUT_MS = 100                  # RX_LINE_TIMEOUT_MS
ISR_TO_VALVE = 1_600                 # allowance from the tick to the valve write (0.1 ms)
# A voltage step is seen at the next conversion start (sample and hold, <= 1 tick), read
# at the tick after (1 tick), and acted on in that tick's interrupt.
ADC_BOUND = 2 * TICK + ISR_TO_VALVE
PLAUS_BOUND = (PLAUS_WINDOW_TICKS + 2) * TICK + ISR_TO_VALVE
WDT_BOUND = WDT_CYCLES + 100          # the watchdog period, plus the boot code to the valves

TX_BACKLOG = 256 * 1496              # cycles to send a full transmit buffer (simavr's byte time)
VCC_MV = 5000
XDCR_FS = 1034214.0
SAFE = (0, 10000)                    # inflate closed, bleed fully open (duty 1e-4)
HOLD = (0, 0)                        # both closed (controller off)
PHASES_US = tuple(62.5 * k for k in range(16))   # fault instants across one tick

FAULT_BITS = {"sensor_low": 0x01, "sensor_high": 0x02, "overpressure": 0x04,
              "no_rise": 0x08, "watchdog_reset": 0x10, "brownout_reset": 0x20}
T_COLS = ("ms", "dl_set_um", "p_set", "p_meas", "dl_model_um", "duty_in", "duty_out",
          "cyc_ctrl", "cyc_model", "cyc_loop_max", "flags", "skipped", "fault")


def mv_of_pressure(p: float) -> float:
    """The transducer's output (mV) at gauge pressure p (config.h: 10 %..90 % of 5 V)."""
    return VCC_MV * (0.10 + 0.80 * p / XDCR_FS)


# ----------------------------------------------------------------------------- build

_cache: Dict[str, object] = {}


def _fail(msg: str) -> None:
    pytest.fail(msg, pytrace=False)


def _require_tools() -> None:
    msg = None
    try:
        va.check_toolchain()
    except va.AvrError as exc:
        msg = str(exc)
    if msg is not None:
        _fail(msg)
    if shutil.which("avr-nm") is None:
        _fail(f"AVR toolchain missing: avr-nm not found. Install: apt-get install {va.APT_PACKAGES}")
    if shutil.which("gcc") is None:
        _fail("fault bench: host gcc missing. Install: apt-get install gcc")
    if not SIMAVR_HEADER.is_file():
        _fail(f"fault bench: libsimavr headers missing ({SIMAVR_HEADER}). "
              f"Install: apt-get install {BENCH_APT}")


@dataclass
class Bench:
    out: Path
    elf: Path
    driver: Path
    hang_pc: int                     # byte address of `rjmp .` (__stop_program)


def _bench() -> Bench:
    if "bench" in _cache:
        return _cache["bench"]  # type: ignore[return-value]
    _require_tools()
    out = Path(tempfile.mkdtemp(prefix="faultbench-"))
    atexit.register(shutil.rmtree, out, True)
    cmd = ["make", "--no-print-directory", "-C", str(CTRL_DIR), "hex", "faultbench",
           f"OUT={out}", f"GEN={GEN}", f"SCENE={SCENE}"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        text = proc.stdout + proc.stderr
        hint = (f"\n(libsimavr missing? apt-get install {BENCH_APT})"
                if "simavr" in text or "sim_avr.h" in text else "")
        _fail(f"{' '.join(cmd)} failed (exit {proc.returncode}):\n{text}{hint}")
    elf = out / "controller.elf"
    nm = subprocess.run(["avr-nm", str(elf)], capture_output=True, text=True, check=True).stdout
    m = re.search(r"^([0-9a-f]+) t __stop_program$", nm, re.M)
    assert m, "controller.elf has no __stop_program (avr-libc's final `rjmp .`)"
    b = Bench(out=out, elf=elf, driver=out / "faultbench_driver", hang_pc=int(m.group(1), 16))
    _cache["bench"] = b
    return b


# ------------------------------------------------------------------------ the record

@dataclass
class Record:
    script: str
    valves: List[Tuple[int, int, int, int]] = field(default_factory=list)  # cyc, in, out, ddr
    lines: List[Tuple[int, int, str]] = field(default_factory=list)       # first, last, text
    events: List[Tuple[int, str]] = field(default_factory=list)
    rx: List[Tuple[int, int, str]] = field(default_factory=list)          # cyc, byte, flags
    resets: List[int] = field(default_factory=list)
    warnings: List[Tuple[int, str]] = field(default_factory=list)
    end: int = 0
    pmax: float = 0.0
    plant: List[Tuple[int, float]] = field(default_factory=list)
    samples: List[int] = field(default_factory=list)       # ADC sample-and-hold instants
    kicks: List[int] = field(default_factory=list)         # watchdog resets (WDR)

    def valves_at(self, cyc: int) -> Tuple[int, int]:
        cur = (-1, -1)
        for c, i, o, _ in self.valves:
            if c > cyc:
                break
            cur = (i, o)
        return cur

    def first_valves(self, want: Tuple[int, int], after: int) -> Optional[int]:
        """First cycle >= after at which the valves are ``want``."""
        if self.valves_at(after) == want:
            return after
        for c, i, o, _ in self.valves:
            if c >= after and (i, o) == want:
                return c
        return None

    def safe_since(self, tf: int, t_until: int) -> Optional[int]:
        """Start of the safe interval that begins at or after tf and lasts until t_until
        (the valves' safe state can also be a normal PI output: only a state held to
        t_until counts); None if the valves are not safe at t_until."""
        t = tf if self.valves_at(tf) == SAFE else None
        for c, i, o in self.changes(tf + 1, t_until):
            if (i, o) != SAFE:
                t = None
            elif t is None:
                t = c
        return t

    def changes(self, t0: int, t1: int) -> List[Tuple[int, int, int]]:
        return [(c, i, o) for c, i, o, _ in self.valves if t0 <= c < t1]

    def assert_valves(self, want: Tuple[int, int], t0: int, t1: int, what: str) -> None:
        bad = [(c, i, o) for c, i, o in self.changes(t0, t1) if (i, o) != want]
        assert self.valves_at(t0) == want and not bad, (
            f"{what}: valves not {want} over {t0 / TICK:.3f}..{t1 / TICK:.3f} ms: at start "
            f"{self.valves_at(t0)}, changes {bad[:5]}")

    def event(self, ev: str, n: int = 0) -> int:
        """Cycle at which the n-th script event ``ev`` (exactly, without its time) was applied."""
        hits = [c for c, t in self.events if t.split(" ", 1)[1] == ev]
        assert hits and (n < 0 or len(hits) > n), f"event {ev!r} #{n} not applied"
        return hits[n]

    def replies(self, tag: str, t0: int = 0, t1: Optional[int] = None) -> List[Tuple[int, List[str]]]:
        t1 = self.end if t1 is None else t1
        return [(c0, txt.split()) for c0, _, txt in self.lines
                if txt.split() and txt.split()[0] == tag and t0 <= c0 < t1]

    def telemetry(self) -> List[Dict[str, int]]:
        rows = []
        for c0, tok in self.replies("t"):
            tok = [x.split("*")[0] for x in tok]
            assert len(tok) == 1 + len(T_COLS), f"bad telemetry line {tok}"
            row = dict(zip(T_COLS, (int(x) for x in tok[1:])))
            row["cyc"] = c0
            rows.append(row)
        return rows

    def text(self) -> str:
        return "\n".join(f"{c0} {t}" for c0, _, t in self.lines)


def _parse(script: str, out: str) -> Record:
    r = Record(script=script)
    for line in out.splitlines():
        tag, _, rest = line.partition(" ")
        if tag == "V":
            c, i, o, d = rest.split()
            r.valves.append((int(c), int(i), int(o), int(d)))
        elif tag == "U":
            c0, c1, *txt = rest.split(" ", 2)
            r.lines.append((int(c0), int(c1), txt[0] if txt else ""))
        elif tag == "E":
            c, t = rest.split(" ", 1)
            r.events.append((int(c), t))
        elif tag == "I":
            c, b, *fl = rest.split()
            r.rx.append((int(c), int(b, 16), " ".join(fl)))
        elif tag == "R":
            r.resets.append(int(rest))
        elif tag == "W":
            c, t = rest.split(" ", 1)
            r.warnings.append((int(c), t))
        elif tag == "P":
            c, p = rest.split()
            r.plant.append((int(c), float(p)))
        elif tag == "A":
            r.samples.append(int(rest))
        elif tag == "K":
            r.kicks.append(int(rest))
        elif tag == "X":
            c, _state, pm = rest.split()
            r.end, r.pmax = int(c), float(pm)
    assert r.end, f"the bench did not finish:\n{out[-2000:]}"
    return r


def run(script: str) -> Record:
    key = hashlib.sha1(script.encode()).hexdigest()[:16]
    if key in _cache:
        return _cache[key]  # type: ignore[return-value]
    b = _bench()
    path = b.out / f"script-{key}.txt"
    path.write_text(script)
    cmd = [str(b.driver), str(b.elf), str(path)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=RUN_TIMEOUT)
    except subprocess.TimeoutExpired:
        _fail(f"faultbench did not finish within {RUN_TIMEOUT:.0f} s: {' '.join(cmd)}")
    assert proc.returncode == 0, f"{' '.join(cmd)}: exit {proc.returncode}\n{proc.stderr}"
    rec = _parse(script, proc.stdout)
    _cache[key] = rec
    return rec


def run_many(scripts: Sequence[str]) -> List[Record]:
    with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as ex:
        return list(ex.map(run, scripts))


def script(end_ms: float, *events: Tuple[float, str], settings: Sequence[str] = ()) -> str:
    """A bench script: events (t in ms, exact to the cycle, 'kind args'), in any order."""
    lines = [f"end_us {end_ms * 1000:.4f}", *settings]
    lines += [f"{t * 1000:.4f} {ev}" for t, ev in events]
    return "\n".join(lines) + "\n"


def first(items, msg: str):
    """The first item, or an assertion failure saying what was missing."""
    for x in items:
        return x
    raise AssertionError(msg)


def cyc_to_ms(c: int) -> float:
    return c / TICK


def sample_relative(setup: Sequence[Tuple[float, str]], t_nom: float) -> List[float]:
    """Fault instants (ms) spread over one tick, anchored on the ADC's sample-and-hold
    instant after t_nom (found in a run of the same setup, which is deterministic up to
    the fault): at the sample itself (seen at once: the shortest time), one cycle after it
    (missed: the longest), and every 0.1 ms in between."""
    probe = run(script(t_nom + 3, *setup))
    sh = first((c for c in probe.samples if c >= t_nom * TICK), "no ADC sample after t_nom")
    offs = [0, 1] + [1 + k * TICK // 10 for k in range(1, 10)]
    return [cyc_to_ms(sh + o) for o in offs]


def kick_relative(setup: Sequence[Tuple[float, str]], t_nom: float) -> List[float]:
    """Hang instants (ms) anchored on the watchdog reset (WDR) after t_nom: just after it
    (the whole period to go: the longest), just before the next one (the shortest), and
    every 0.1 ms in between."""
    probe = run(script(t_nom + 3, *setup))
    kicks = [c for c in probe.kicks if c >= t_nom * TICK]
    assert len(kicks) >= 2, "the firmware does not reset the watchdog (no WDR executed)"
    k0, k1 = kicks[:2]
    offs = [2] + [2 + k * TICK // 10 for k in range(1, 10)] + [k1 - k0 - 1]
    return [cyc_to_ms(k0 + o) for o in offs]


def _checks_common(rec: Record, resets: int = 0) -> None:
    assert not rec.warnings, f"bench warnings: {rec.warnings[:5]}"
    assert len(rec.resets) == resets, f"resets at {rec.resets}, expected {resets}"
    both = [(c, i, o) for c, i, o, _ in rec.valves if i > 0 and o > 0]
    assert not both, f"inflate and bleed open together: {both[:5]}"


def _ms(c: int) -> str:
    return f"{c / TICK:.3f}"


# --------------------------------------------------------------------------- scenarios

@dataclass
class Result:
    """One scenario, all its runs: fault-to-safe times (cycles) and a measured note."""
    times: List[int]
    note: str = ""
    verdict: str = ""                # instead of the times: e.g. "not detected"

    def cell(self) -> str:
        if self.verdict:
            return self.verdict
        if not self.times:
            return "never unsafe"
        return f"{_span([t / TICK for t in self.times], '{:.3f}')} ms"


def _span(xs: Sequence[float], fmt: str) -> str:
    lo, hi = fmt.format(min(xs)), fmt.format(max(xs))
    return lo if lo == hi else f"{lo}–{hi}"


@dataclass
class Scenario:
    name: str
    title: str
    run: Callable[[], Result]


SCENARIOS: Dict[str, Scenario] = {}


def scenario(name: str, title: str):
    def deco(fn: Callable[[], Result]):
        SCENARIOS[name] = Scenario(name, title, fn)
        return fn
    return deco


def measure(name: str) -> Result:
    key = "result:" + name
    if key not in _cache:
        _cache[key] = SCENARIOS[name].run()
    return _cache[key]  # type: ignore[return-value]


def _latched_fault_flow(setup: Sequence[Tuple[float, str]], t_fault: float, fault: str,
                        names: Sequence[str], bound: int, back: str = "adc plant") -> Result:
    """A fault injected at t_fault (+ phase): the valves must be safe within ``bound``
    and stay safe, with the fault latched and named, through a refused clear (cause
    still present, +20 ms), the cause going away (+30 ms), a refused setpoint (+40 ms),
    until the clear (+60 ms), which leaves the controller off (hold); a setpoint then
    works again (+80 ms)."""
    mask = reduce(lambda a, n: a | FAULT_BITS[n], names, 0)
    scripts = []
    instants = sample_relative(setup, t_fault)
    for t in instants:
        scripts.append(script(t + 120, *setup, (t, fault), (t + 20, "uart r\\n"),
                              (t + 30, back), (t + 40, "uart s -2000\\n"),
                              (t + 60, "uart r\\n"), (t + 80, "uart s -6000\\n")))
    times, seen = [], set()
    for t, rec in zip(instants, run_many(scripts)):
        where = f"(fault at {t:.4f} ms)"
        _checks_common(rec)
        tf = rec.event(fault)
        t_clear = rec.event("uart r\\n", 1)
        ts = rec.safe_since(tf, t_clear)
        assert ts is not None, f"valves not safe (latched) up to the clear {where}"
        assert ts - tf <= bound, f"safe after {_ms(ts - tf)} ms > {_ms(bound)} ms {where}"
        f_lines = rec.replies("f", tf)
        assert f_lines, f"no fault line {where}"
        got = reduce(lambda a, ln: a | int(ln[1][2]), f_lines, 0)
        assert got == mask, f"fault lines name {[ln[1][5:] for ln in f_lines]}, want {names} {where}"
        assert set(f_lines[0][1][5:]) == set(names), f"first fault line {f_lines[0][1]} {where}"
        f_ms = int(f_lines[-1][1][1])                   # tick at which the last bit latched
        tele = [r for r in rec.telemetry() if r["ms"] > f_ms and r["cyc"] < t_clear]
        assert tele and all(r["fault"] == mask and r["flags"] & 0x40 for r in tele), \
            f"telemetry fault column {[r['fault'] for r in tele]} {where}"
        e = rec.replies("e", tf)
        assert e[0][1][1:] == ["11", "fault_active"], f"first clear not refused: {e[:2]} {where}"
        assert e[1][1][1:] == ["10", "fault_latched"], f"setpoint not refused: {e[:2]} {where}"
        acks = rec.replies("a", tf)
        assert [a[1][:3] for a in acks] == [["a", "r", str(mask)], ["a", "s", "-6000"]], \
            f"acks after the fault: {acks} {where}"
        t_hold = rec.first_valves(HOLD, t_clear)        # at the next tick after the "r"
        assert t_hold is not None and t_hold <= acks[0][0] + TICK + ISR_TO_VALVE, \
            f"not hold within a tick of the clear {where}"
        t_s = rec.event("uart s -6000\\n", -1)
        rec.assert_valves(HOLD, t_hold, t_s, f"off after the clear {where}")
        assert any(i > 0 for c, i, o in rec.changes(t_s, rec.end)), \
            f"no inflation after the new setpoint {where}"
        times.append(ts - tf)
        seen.add((f_lines[0][1][3], f_lines[0][1][4]))
    assert len(seen) == 1, f"the fault was seen differently across runs: {seen}"
    p_seen, code = seen.pop()
    return Result(times, f"read as {int(p_seen) / 1e3:.1f} kPa (ADC code {code})")


ON = ((20, "uart s -6000\\n"),)                     # regulating at 375.7 kPa by 200 ms


@scenario("overp_off_boot", "over-pressure while off, after reset (no setpoint yet): ADC 4297 mV")
def _overp_off_boot() -> Result:
    return _latched_fault_flow((), 100, "adc 4297", ["overpressure"], ADC_BOUND)


@scenario("overp_off_x", "over-pressure while off after `x`: ADC 4297 mV")
def _overp_off_x() -> Result:
    return _latched_fault_flow(ON + ((150, "uart x\\n"),), 200, "adc 4297", ["overpressure"],
                               ADC_BOUND)


@scenario("overp_on", "over-pressure while regulating at 376 kPa: ADC 4297 mV")
def _overp_on() -> Result:
    return _latched_fault_flow(ON, 200, "adc 4297", ["overpressure"], ADC_BOUND)


@scenario("sensor_open", "open sensor while regulating: ADC 0 V")
def _sensor_open() -> Result:
    return _latched_fault_flow(ON, 200, "adc 0", ["sensor_low"], ADC_BOUND)


@scenario("sensor_short", "sensor shorted to 5 V while regulating")
def _sensor_short() -> Result:
    return _latched_fault_flow(ON, 200, f"adc {VCC_MV}", ["sensor_high", "overpressure"],
                               ADC_BOUND)


@scenario("above_range", "pressure 1.05 x the transducer's full scale (4.70 V, in the ADC window)")
def _above_range() -> Result:
    return _latched_fault_flow(ON, 200, f"adc {mv_of_pressure(1.05 * XDCR_FS):.0f}",
                               ["overpressure"], ADC_BOUND)


@scenario("above_range_clipped", "transducer output clipped at 98 % of 5 V (4.90 V, beyond range)")
def _above_range_clipped() -> Result:
    return _latched_fault_flow(ON, 200, "adc 4900", ["sensor_high", "overpressure"], ADC_BOUND)


@scenario("overp_in_fault", "over-pressure while a fault (open sensor) is already latched")
def _overp_in_fault() -> Result:
    """Valves are already safe: the time is 0; the new cause must still be latched and
    named, and the clear refused while it lasts."""
    scripts = []
    setup = ON + ((150, "adc 0"), (170, "adc plant"))
    instants = sample_relative(setup, 200)
    for t in instants:
        scripts.append(script(t + 80, *setup, (t, "adc 4297"),
                              (t + 20, "uart r\\n"), (t + 30, "adc plant"),
                              (t + 60, "uart r\\n")))
    lat = []
    for t, rec in zip(instants, run_many(scripts)):
        ph = t
        _checks_common(rec)
        t1 = rec.event("adc 0")
        ts = rec.first_valves(SAFE, t1)
        tf = rec.event("adc 4297")
        t_clear = rec.event("uart r\\n", 1)
        rec.assert_valves(SAFE, ts, t_clear, f"latched (phase {ph} us)")
        f2 = rec.replies("f", tf)
        assert f2 and f2[0][1][5:] == ["overpressure"], f"overpressure not reported: {f2}"
        assert rec.replies("e", tf)[0][1][1:] == ["11", "fault_active"]
        assert rec.replies("a", tf)[0][1][:3] == ["a", "r", str(0x01 | 0x04)]
        lat.append(f2[0][0] - tf)
    return Result([0] * len(instants),
                  f"already safe; over-pressure reported (`f` line sent) "
                  f"{_span([x / TICK for x in lat], '{:.3f}')} ms after it")


@scenario("stuck_plausible", "sensor stuck at 499 mV (126 Pa), then `s -6000`")
def _stuck_plausible() -> Result:
    """Time from the inflate valve opening to the vent; the plant's real pressure peak."""
    scripts = []
    for ph in PHASES_US:
        t = 50 + ph / 1000.0
        scripts.append(script(t + 300, (0, "adc 499"), (t, "uart s -6000\\n"),
                              (t + 40, "adc plant"), (t + 60, "uart r\\n"),
                              (t + 80, "uart s -6000\\n"), settings=["log_p_us 100"]))
    times, peaks = [], []
    for ph, rec in zip(PHASES_US, run_many(scripts)):
        where = f"(phase {ph} us)"
        _checks_common(rec)
        ts_cmd = rec.event("uart s -6000\\n")
        t_open = first((c for c, i, o in rec.changes(ts_cmd, rec.end) if i > 0),
                       f"the inflate valve never opened {where}")
        assert rec.valves_at(t_open) == (10000, 0), f"inflate not fully open {where}"
        t_clear = rec.event("uart r\\n")
        t_safe = rec.safe_since(t_open, t_clear)
        assert t_safe is not None and t_safe - t_open <= PLAUS_BOUND, \
            f"vent (latched) after {_ms((t_safe or rec.end) - t_open)} ms {where}"
        f = rec.replies("f", ts_cmd)
        assert f and f[0][1][5:] == ["no_rise"], f"fault lines {f} {where}"
        acks = rec.replies("a", t_clear)
        assert [a[1][:3] for a in acks] == [["a", "r", "8"], ["a", "s", "-6000"]], acks
        # with the sensor back, the same step must not trip the check (no false alarm)
        assert not rec.replies("f", t_clear), f"false no_rise on a good step {where}"
        tele = [r for r in rec.telemetry() if r["cyc"] > acks[1][0] + 150 * TICK]
        assert tele and abs(tele[-1]["p_meas"] - 375738) < 3000, f"did not regulate {where}"
        peak = max(p for c, p in _plant_between(rec, t_open, t_safe + TICK))
        times.append(t_safe - t_open)
        peaks.append(peak)
    return Result(times, f"actuator pressure reaches "
                  f"{_span([p / 1e3 for p in peaks], '{:.0f}')} kPa "
                  f"(sensor reads 126 Pa)")


def _plant_between(rec: Record, t0: int, t1: int) -> List[Tuple[int, float]]:
    pts = [(c, p) for c, p in rec.plant if t0 <= c <= t1]
    assert pts, "no plant log (log_p_us) in the window"
    return pts


@scenario("stuck_during_step", "sensor freezes while inflating, 3 ms after `s -10000` (from -2 mm)")
def _stuck_during_step() -> Result:
    scripts = []
    for ph in PHASES_US:
        t = 303 + ph / 1000.0
        scripts.append(script(t + 60, (20, "uart s -2000\\n"), (300, "uart s -10000\\n"),
                              (t, "adc freeze"), settings=["log_p_us 100"]))
    times, peaks = [], []
    for ph, rec in zip(PHASES_US, run_many(scripts)):
        _checks_common(rec)
        tf = rec.event("adc freeze")
        t_safe = rec.safe_since(tf, rec.end)
        assert t_safe is not None and t_safe - tf <= PLAUS_BOUND, \
            f"vent (latched) after {_ms((t_safe or rec.end) - tf)} ms (phase {ph} us)"
        f = rec.replies("f", tf)
        assert f and f[0][1][5:] == ["no_rise"], f"fault lines {f}"
        times.append(t_safe - tf)
        peaks.append(max(p for c, p in _plant_between(rec, tf, t_safe + TICK)))
    return Result(times, f"actuator pressure reaches "
                  f"{_span([p / 1e3 for p in peaks], '{:.0f}')} kPa "
                  f"(setpoint 624 kPa)")


def _hang(irq: int, setup, t_hang: float) -> Tuple[List[int], List[Record]]:
    b = _bench()
    scripts = []
    instants = kick_relative(setup, t_hang)
    for t in instants:
        scripts.append(script(t + 100, *setup, (t, f"hang {b.hang_pc:x} {irq}"),
                              (t + 60, "uart r\\n"), (t + 80, "uart s -6000\\n"),
                              settings=["log_p_us 100"]))
    times, recs = [], run_many(scripts)
    for t, rec in zip(instants, recs):
        where = f"(hang at {t:.4f} ms)"
        _checks_common(rec, resets=1)
        th = rec.event(f"hang {b.hang_pc:x} {irq}")
        tr = rec.resets[0]
        assert th < tr <= th + WDT_CYCLES, f"watchdog reset {_ms(tr - th)} ms after the hang {where}"
        t_clear = rec.event("uart r\\n")
        t_safe = rec.safe_since(tr, t_clear)
        assert t_safe is not None and t_safe - th <= WDT_BOUND, \
            f"safe (latched) {_ms((t_safe or rec.end) - th)} ms after the hang {where}"
        assert rec.replies("b", tr)[0][1][1:] == ["8", "watchdog"], rec.replies("b", tr)
        f = rec.replies("f", tr)
        assert f and f[0][1][5:] == ["watchdog_reset"], f"fault lines {f} {where}"
        acks = rec.replies("a", tr)
        assert [a[1][:3] for a in acks] == [["a", "r", "16"], ["a", "s", "-6000"]], acks
        assert any(i > 0 for c, i, o in rec.changes(acks[1][0], rec.end)), "no inflation after"
        times.append(t_safe - th)
    return times, recs


@scenario("hang_irq_off", "CPU hung with interrupts off (`cli; rjmp .`) while regulating")
def _hang_irq_off() -> Result:
    times, recs = _hang(0, ON, 200)
    for rec in recs:
        th = rec.event(f"hang {_bench().hang_pc:x} 0")
        assert rec.valves_at(th)[0] > 0 and not rec.changes(th, rec.resets[0]), \
            "expected the hung CPU to hold the last (inflating) duty until the reset"
    return Result(times, "the last duty is held until the watchdog reset")


@scenario("hang_irq_on", "main loop hung (`rjmp .`, tick interrupt still running) while regulating")
def _hang_irq_on() -> Result:
    times, _ = _hang(1, ON, 200)
    return Result(times, "the tick interrupt keeps regulating until the reset")


@scenario("hang_inflating", "CPU hung (interrupts off) while inflating at 100 %, 5 ms after "
                            "`s -10000` (from -2 mm)")
def _hang_inflating() -> Result:
    times, recs = _hang(0, ((20, "uart s -2000\\n"), (300, "uart s -10000\\n")), 305)
    peaks = []
    for rec in recs:
        th = rec.event(f"hang {_bench().hang_pc:x} 0")
        assert rec.valves_at(th) == (10000, 0), f"not inflating at the hang: {rec.valves_at(th)}"
        peaks.append(max(p for c, p in _plant_between(rec, th, rec.resets[0] + TICK)))
    return Result(times, f"inflate 100 % held: actuator pressure reaches "
                  f"{_span([p / 1e3 for p in peaks], '{:.0f}')} kPa")


def _uart_case(bad: Sequence[Tuple[float, str]], expect: Sequence[Tuple[str, str]],
               good_at: float = 400.0, good: str = "uart s -2000\\n") -> Result:
    """Controller off, no setpoint: bad input at ~100 ms must be rejected with the
    expected reasons and must not move the valves; a good setpoint at good_at must
    then be executed (the receiver recovered, and a misread would have shown)."""
    rec = run(script(good_at + 30, *bad, (good_at, good)))
    _checks_common(rec)
    t_good = rec.event(good)
    rec.assert_valves(HOLD, rec.valves[0][0], t_good, "bad input moved the valves")
    got = [tuple(tok[1:3]) for _, tok in rec.replies("e")]
    assert got == [tuple(e) for e in expect], f"rejections {got}, expected {list(expect)}"
    assert not rec.replies("a", 0, t_good), f"acknowledged: {rec.replies('a', 0, t_good)}"
    acks = rec.replies("a", t_good)
    assert acks and acks[0][1][1:3] == ["s", "-2000"], f"good line not executed: {acks}"
    assert acks[0][1][3].split("*")[0] == "168438"
    assert any(i > 0 for c, i, o in rec.changes(t_good, rec.end)), "no inflation after"
    # answer latency: from the last byte received before each "e" line to that line
    lat = [c_e - max(c for c, b, fl in rec.rx if c < c_e) for c_e, _ in rec.replies("e")]
    return Result([], f"rejected ({_reasons(expect)}); answered "
                  f"{_span([x / TICK for x in lat], '{:.3f}')} ms after the last byte")


def _reasons(expect: Sequence[Tuple[str, str]]) -> str:
    """('3', 'bad_byte') x 4 -> '4 x e 3 bad_byte'"""
    out: List[str] = []
    for e in expect:
        txt = "e " + " ".join(e)
        if out and out[-1].endswith(txt):
            k = out[-1].split(" x ")[0] if " x " in out[-1] else "1"
            out[-1] = f"{int(k) + 1} x {txt}"
        else:
            out.append(txt)
    return ", ".join(out)


@scenario("uart_nul", "NUL inside a number: `s -2\\0000`")
def _uart_nul() -> Result:
    return _uart_case([(100, "uart s -2\\x00000\\n")], [("3", "bad_byte")])


@scenario("uart_control", "control bytes: BS, ESC, DEL, TAB inside `s -6000`")
def _uart_control() -> Result:
    return _uart_case([(100, "uart s -60\\x0800\\n"), (110, "uart \\x1b[As -6000\\n"),
                       (120, "uart s -6000\\x7f\\n"), (130, "uart s\\t-6000\\n")],
                      [("3", "bad_byte")] * 4)


@scenario("uart_long", "overlong lines: `s -6000` + 30 spaces; 40 digits")
def _uart_long() -> Result:
    return _uart_case([(100, "uart s -6000" + " " * 30 + "\\n"),
                       (110, "uart s -" + "1" * 40 + "\\n")], [("4", "too_long")] * 2)


@scenario("uart_unterminated", "unterminated lines: `s -2` ... 150 ms ... `000\\n`; `s -6000` alone")
def _uart_unterminated() -> Result:
    bad = [(100, "uart s -2"), (250, "uart 000\\n"), (260, "uart s -6000")]
    _uart_case(bad, [("5", "timeout"), ("7", "unknown_command"), ("5", "timeout")])
    rec = run(script(430, *bad, (400, "uart s -2000\\n")))        # the run _uart_case made
    e = rec.replies("e")
    ages = [e[0][0] - rec.event("uart s -2"), e[2][0] - rec.event("uart s -6000")]
    for a in ages:
        assert RX_TIMEOUT_MS * TICK <= a <= (RX_TIMEOUT_MS + 3) * TICK, f"timeout after {_ms(a)} ms"
    return Result([], f"partial lines discarded {_span([a / TICK for a in ages], '{:.3f}')} ms "
                  f"after their first byte (e 5 timeout); the tail `000` is e 7")


@scenario("uart_framing", "framing errors: on a digit; on the terminator (lines would merge)")
def _uart_framing() -> Result:
    return _uart_case([(100, "uart s -"), (100, "uart_fe 36"), (100, "uart 000\\n"),
                       (150, "uart s -2000"), (150, "uart_fe 0a"), (150, "uart s -4000\\n")],
                      [("1", "framing")] * 2)


@scenario("uart_overrun", "overrun: `s -10000` loses its `1` (would read `s -0000`)")
def _uart_overrun() -> Result:
    return _uart_case([(100, "uart s -"), (100, "uart_lost 31"), (100, "uart 0000\\n")],
                      [("2", "overrun")])


def _nmea(body: str) -> str:
    x = 0
    for ch in body.encode():
        x ^= ch
    return f"{body}*{x:02X}"


def _nmea_wrong(body: str) -> str:
    """body*hh with a checksum that is off by one bit."""
    b, _, hh = _nmea(body).rpartition("*")
    return f"{b}*{int(hh, 16) ^ 1:02X}"


@scenario("uart_checksum", "checksum mode (`k 1`): missing, wrong and malformed `*hh`")
def _uart_checksum() -> Result:
    good = "uart " + _nmea("s -2000") + "\\n"
    rec = run(script(430, (100, "uart k 1\\n"), (120, "uart s -6000\\n"),
                     (140, "uart s -6000*00\\n"), (160, "uart s -6000*ZZ\\n"),
                     (180, "uart " + _nmea_wrong("s -6000") + "\\n"), (400, good)))
    _checks_common(rec)
    t_good = rec.event(good)
    rec.assert_valves(HOLD, rec.valves[0][0], t_good, "bad input moved the valves")
    t_k = rec.event("uart k 1\\n")
    out = [(c, txt) for c, _, txt in rec.lines if c > t_k]
    ack_k = first((txt for c, txt in out if txt.startswith("a ")), "k 1 not acknowledged")
    assert ack_k == _nmea("a k 1"), f"ack of k 1: {ack_k!r}"
    for c, txt in out:                         # every line after "a k 1" carries *hh
        body, star, hh = txt.rpartition("*")
        assert star and _nmea(body) == txt, f"bad or missing checksum on {txt!r}"
    codes = [txt.rpartition("*")[0].split()[1:] for c, txt in out if txt.startswith("e ")]
    assert codes == [["9", "no_checksum"]] + [["8", "checksum"]] * 3, codes
    acks = [txt for c, txt in out if txt.startswith("a s")]
    assert len(acks) == 1 and acks[0].startswith("a s -2000 168438 0*"), acks
    assert any(i > 0 for c, i, o in rec.changes(t_good, rec.end)), "no inflation after"
    return Result([], "rejected (e 9 no_checksum, 3 x e 8 checksum); every reply checksummed")


@scenario("flood", "flood of setpoints (`s -10000` / `s -9000` back to back, 500 ms) with "
                   "over-pressure in the middle")
def _flood() -> Result:
    flood = "".join("s -10000\\n" if i % 2 == 0 else "s -9000\\n" for i in range(40))
    times, notes = [], []
    scripts = []
    setup = ((20, "uart s -9000\\n"), (50, "uart c\\n"), *[(100, "uart " + flood)] * 15)
    instants = sample_relative(setup, 300)[:4]
    for t in instants:
        scripts.append(script(780, *setup, (t, "adc 4297"),
                              (650, "adc plant"), (700, "uart r\\n"), (720, "uart ?\\n"),
                              (740, "uart c\\n")))
    for t, rec in zip(instants, run_many(scripts)):
        where = f"(fault at {t:.4f} ms)"
        _checks_common(rec)
        tf = rec.event("adc 4297")
        t_clear = rec.event("uart r\\n")
        ts = rec.safe_since(tf, t_clear)
        assert ts is not None and ts - tf <= ADC_BOUND, \
            f"safe (latched) after {_ms((ts or rec.end) - tf)} ms {where}"
        acks = [tok for c, tok in rec.replies("a") if tok[1] == "s"]
        before = [tok for c, tok in rec.replies("a", rec.event("uart " + flood), tf)
                  if tok[1] == "s"]
        assert len(before) > 20, f"the flood was hardly executed: {len(before)} setpoints {where}"
        assert {tok[2] for tok in acks} <= {"-10000", "-9000"}, \
            f"a setpoint that was never sent: {sorted({tok[2] for tok in acks})} {where}"
        # an ack queued before the latch may still be in the 256-byte transmit buffer
        late = [tok for c, tok in rec.replies("a", ts + TX_BACKLOG, t_clear) if tok[1] == "s"]
        assert not late, f"setpoints executed while latched: {late[:3]} {where}"
        e = [tok[1:3] for c, tok in rec.replies("e")]
        assert ["10", "fault_latched"] in e, f"no fault_latched rejection {where}"
        assert rec.replies("i", rec.event("uart ?\\n")), f"no answer to ? after the flood {where}"
        d = [(c, tok) for c, tok in rec.replies("d")]
        assert len(d) == 2, f"summary lines {d}"
        dt = rec.event("uart c\\n", 1) - rec.event("uart c\\n", 0)
        dticks = int(d[1][1][1]) - int(d[0][1][1])
        assert abs(dticks * TICK - dt) <= 2 * TICK, \
            f"ticks {dticks} over {_ms(dt)} ms: the 1 kHz tick did not keep up {where}"
        kicks = [c for c in rec.kicks if c > rec.event("uart " + flood)]
        gap = max(y - x for x, y in zip(kicks, kicks[1:]))
        # half the watchdog period: the main loop pass under a flood is one command (a setpoint: the
        # model inverse, 2 ms for the surrogate since issue 10) plus a forward and telemetry, with the
        # 1 kHz tick taking its share (docs/controller.md)
        assert gap < WDT_CYCLES // 2, f"main loop pass of {_ms(gap)} ms: little watchdog margin"
        times.append(ts - tf)
        notes.append((len(before), len([x for x in e if x[0] == "2"]), int(d[1][1][3]), gap))
    skipped = max(n[2] for n in notes)
    return Result(times, f"{_span([n[0] for n in notes], '{}')} setpoints executed before "
                  f"the fault, {_span([n[1] for n in notes], '{}')} lines rejected "
                  f"as overrun; tick kept 1 kHz, model skipped up to {skipped} ticks; "
                  f"longest gap between watchdog resets "
                  f"{_span([n[3] / TICK for n in notes], '{:.3f}')} ms, no reset")


def _no_rise_case(stuck: str, setpoint: str, bound: int) -> Result:
    """Regulating at 376 kPa; a valve sticks at 200 ms; the step `setpoint` at 250 ms
    makes the PI inflate at 100 %, and the pressure does not rise (or stops rising):
    no_rise. Time from the inflate valve opening for the step to the safe state."""
    rec = run(script(320, *ON, (200, stuck), (250, setpoint), settings=["log_p_us 100"]))
    _checks_common(rec)
    t_s = rec.event(setpoint)
    t_open = first((c for c, i, o in rec.changes(t_s, rec.end) if i == 10000),
                   "the inflate valve never opened fully")
    t_safe = rec.safe_since(t_open, rec.end)
    assert t_safe is not None and t_safe - t_open <= bound, \
        f"vent (latched) after {_ms((t_safe or rec.end) - t_open)} ms"
    f = rec.replies("f")
    assert f and f[0][1][5:] == ["no_rise"], f"fault lines {f}"
    assert rec.pmax < 850e3
    p = [q for c, q in rec.plant if t_open <= c <= t_safe]
    return Result([t_safe - t_open], f"actuator pressure {min(p) / 1e3:.0f}–{max(p) / 1e3:.0f} kPa "
                  f"meanwhile")


@scenario("inflate_stuck_closed", "inflate valve stuck closed (or the supply lost), then `s -10000`")
def _inflate_stuck_closed() -> Result:
    return _no_rise_case("valve_in_stuck 0", "uart s -10000\\n", PLAUS_BOUND)


@scenario("bleed_stuck_open", "bleed valve stuck fully open, then `s -10000` (624 kPa): the "
                              "pressure rises to where inflow and bleed balance, and stalls")
def _bleed_stuck_open() -> Result:
    return _no_rise_case("valve_out_stuck 1", "uart s -10000\\n", 100 * TICK)


@scenario("inflate_stuck_open", "inflate valve stuck fully open while regulating (not covered)")
def _inflate_stuck_open() -> Result:
    rec = run(script(700, *ON, (200, "valve_in_stuck 1"), settings=["log_p_us 1000"]))
    _checks_common(rec)
    tf = rec.event("valve_in_stuck 1")
    assert not rec.replies("f"), f"a fault latched: {rec.replies('f')}"
    end_p = [p for c, p in rec.plant if c > rec.end - 100 * TICK]
    peak = max(p for c, p in rec.plant if c >= tf)
    d_in, d_out = rec.valves_at(rec.end)
    assert d_in == 0 and d_out > 5000, f"the PI does not bleed: {rec.valves_at(rec.end)}"
    assert max(end_p) - min(end_p) < 2e3, "pressure not settled"
    assert peak < 850e3, "expected the bleed alone to hold it below P_LIMIT"
    return Result([], f"the PI bleeds {d_out / 100:.0f} %, the pressure settles at "
                  f"{end_p[-1] / 1e3:.0f} kPa instead of 376 (P_LIMIT 850)",
                  verdict="not detected")


@scenario("inflate_stuck_off", "inflate valve stuck fully open while off: a real over-pressure")
def _inflate_stuck_off() -> Result:
    """The plant's pressure (correct sensor) crosses P_LIMIT: the time is from that
    crossing to the bleed valve fully open; the inflate valve cannot close, so the
    pressure settles where inflow and bleed balance."""
    rec = run(script(400, (100, "valve_in_stuck 1"), settings=["log_p_us 10"]))
    _checks_common(rec)
    t_cross = first((c for c, p in rec.plant if p > 850e3), "the pressure never passed P_LIMIT")
    t_vent = first((c for c, i, o in rec.changes(t_cross, rec.end) if o == 10000),
                   "the bleed valve never opened fully after P_LIMIT was passed")
    assert t_vent - t_cross <= ADC_BOUND, f"vent {_ms(t_vent - t_cross)} ms after the crossing"
    f = rec.replies("f")
    assert f and f[0][1][5:] == ["overpressure"], f
    end_p = [p for c, p in rec.plant if c > rec.end - 20 * TICK]
    assert max(end_p) - min(end_p) < 1e3 and max(end_p) < 850e3, \
        "the open bleed does not hold the pressure below P_LIMIT"
    rec.assert_valves(SAFE, t_vent, rec.end, "latched")
    return Result([t_vent - t_cross],
                  f"from the actuator crossing P_LIMIT to the bleed open; peak "
                  f"{rec.pmax / 1e3:.1f} kPa, then {end_p[-1] / 1e3:.0f} kPa with the inflate "
                  f"valve still open")


@scenario("stuck_low_duty", "sensor stuck 50 kPa below the setpoint while regulating (not covered)")
def _stuck_low_duty() -> Result:
    """The PI then inflates at about 25 %, below PLAUS_DUTY: the plausibility check does
    not look, the over-pressure check reads the stuck sensor. A single fault the firmware
    does not cover (docs/controller.md, single-fault analysis)."""
    rec = run(script(1500, *ON, (200, f"adc {mv_of_pressure(325e3):.1f}"),
                     settings=["log_p_us 1000"]))
    _checks_common(rec)
    assert not rec.replies("f"), f"a fault latched: {rec.replies('f')}"
    d_in, d_out = rec.valves_at(rec.end)
    assert 0 < d_in < 5000 and d_out == 0, rec.valves_at(rec.end)
    t_over = next((c for c, p in rec.plant if p > 850e3), None)
    assert t_over is not None, "expected the actuator to pass P_LIMIT unseen"
    t_f = rec.event(f"adc {mv_of_pressure(325e3):.1f}")
    return Result([], f"inflate {d_in / 100:.0f} %; the actuator passes P_LIMIT "
                  f"{(t_over - t_f) / TICK:.0f} ms after the fault and reaches "
                  f"{rec.pmax / 1e3:.0f} kPa", verdict="not detected")


@scenario("boot", "power-on reset: valve pins driven closed before the C start-up")
def _boot() -> Result:
    rec = run(script(30, (0, "adc 500")))
    _checks_common(rec)
    first_driven = first((c for c, i, o, d in rec.valves if d == 3), "valve pins never driven")
    assert rec.valves_at(first_driven) == HOLD and first_driven < 200, rec.valves[:3]
    assert rec.replies("b")[0][1][1:] == ["1", "power_on"], rec.replies("b")
    assert not rec.replies("f"), "a fault at a plain power-on"
    return Result([], f"both pins outputs, low, {first_driven} cycles after reset; "
                  f"`b 1 power_on`")


# ------------------------------------------------------------------------------- tests

SWEPT = [n for n in SCENARIOS]


@pytest.mark.parametrize("name", SWEPT)
def test_scenario(name):
    res = measure(name)
    print(f"\n{name}: {SCENARIOS[name].title}: time to safe {res.cell()}; {res.note}")


def test_boot_bleed_open_option():
    """config.h's BOOT_BLEED_OPEN=1 (not the default image): the bleed opens 32 cycles
    after reset and stays open while the controller is off after boot; a setpoint
    regulates; "x" then gives hold."""
    b = _bench()
    out = b.out / "boot-bleed-open"
    cmd = ["make", "--no-print-directory", "-C", str(CTRL_DIR), "hex", "faultbench",
           f"OUT={out}", f"GEN={GEN}", f"SCENE={SCENE}", "CONFIG=-DBOOT_BLEED_OPEN=1"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    path = out / "script.txt"
    path.write_text(script(100, (30, "uart s -2000\\n"), (60, "uart x\\n")))
    res = subprocess.run([str(out / "faultbench_driver"), str(out / "controller.elf"), str(path)],
                         capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert res.returncode == 0, res.stderr
    rec = _parse(path.read_text(), res.stdout)
    _checks_common(rec)
    t_vent = first((c for c, i, o, d in rec.valves if (i, o) == SAFE and d == 3), "no vent at boot")
    assert t_vent < 100, f"bleed opened {t_vent} cycles after reset"
    rec.assert_valves(SAFE, t_vent, rec.event("uart s -2000\\n"), "off after boot: venting")
    t_x = rec.event("uart x\\n")
    assert rec.valves_at(t_x) != SAFE and rec.valves_at(t_x)[0] > 0, "not regulating"
    assert rec.valves_at(rec.end) == HOLD, f"x: {rec.valves_at(rec.end)}, not hold"
    print(f"\nBOOT_BLEED_OPEN=1: bleed open {t_vent} cycles after reset, until the first setpoint")


def _table_cells() -> Dict[str, Tuple[str, str]]:
    return {n: (measure(n).cell(), measure(n).note) for n in SCENARIOS}


def test_fault_table_is_measured():
    """docs/controller.md's fault table states the measured times (last two columns)."""
    text = DOC.read_text()
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^\|\s*`([a-z_]+)`\s*\|(.*)\|\s*$", line)
        if m and m.group(1) in SCENARIOS:
            cells = [c.strip() for c in m.group(2).split("|")]
            rows[m.group(1)] = (cells[-2], cells[-1])
    missing = [n for n in SCENARIOS if n not in rows]
    assert not missing, f"docs/controller.md: fault table rows missing: {missing}"
    want = _table_cells()
    bad = {n: (rows[n], want[n]) for n in SCENARIOS if rows[n] != want[n]}
    assert not bad, ("docs/controller.md fault table differs from the measurement "
                     "(python tests/test_controller_faults.py prints the rows):\n" +
                     "\n".join(f"  {n}: doc {d} measured {w}" for n, (d, w) in bad.items()))


def _rewrite_doc_cells(text: str, cells: Dict[str, Tuple[str, str]]) -> str:
    """docs/controller.md with the last two cells of each fault-table row replaced."""
    out = []
    for line in text.splitlines(keepends=True):
        m = re.match(r"^(\|\s*`([a-z_]+)`\s*\|.*\|)([^|]*)\|([^|]*)\|\s*$", line)
        if m and m.group(2) in cells:
            lead = m.group(1)
            cell, note = cells[m.group(2)]
            line = f"{lead} {cell} | {note} |\n"
        out.append(line)
    return "".join(out)


if __name__ == "__main__":
    # python tests/test_controller_faults.py [--write]: print the measured rows; with
    # --write, also put the measured cells into docs/controller.md's fault table.
    cells = _table_cells()
    for n, (cell, note) in cells.items():
        print(f"| `{n}` | {SCENARIOS[n].title} | {cell} | {note} |")
    if "--write" in sys.argv[1:]:
        DOC.write_text(_rewrite_doc_cells(DOC.read_text(), cells))
        print(f"wrote {DOC}")
