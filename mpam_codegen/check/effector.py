"""End-effector checks on the targets: host (gcc) and AVR (avr-gcc + simavr).

The harnesses are the targets' own (``targets/host/harness.c`` and ``targets/avr/harness.c``,
compiled with ``-DHARNESS_EFFECTOR``), built and run by the targets' drivers
(:func:`mpam_codegen.targets.host.build_harness`, :func:`mpam_codegen.targets.avr.build_firmware`,
the one UART parser :mod:`mpam_codegen.targets.avr.uart`).  This module only turns the
effector's lines into arrays:

Host: lines ``f p1 p2 p3`` / ``i x y z`` in (hex floats, exact), ``%.17g`` out (exact).

AVR: inputs are float32 bit patterns in PROGMEM (``inputs.h``), outputs come back over
UART0 as bit patterns, with Timer1 cycles per call (the calibrated empty-call overhead
and the overflow interrupts removed), as for one actuator.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from mpam_codegen.physics import effector as ef
from mpam_codegen.spec import contract
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.targets import host, runner
from mpam_codegen.targets.avr import uart

TIMEOUT = 120.0


class EffectorHarnessError(host.HarnessError):
    pass


# ============================================================================ host
def build_host(name: str, gen_dir: Path, out_dir: Path, sanitize: bool = False) -> Path:
    """The host harness for ``gen_dir/<name>.{h,c}``: ``out_dir/effector_harness_<name>[_san]``."""
    try:
        return host.build_harness(name, gen_dir, out_dir, sanitize, kind="effector", timeout=TIMEOUT)
    except host.HarnessError as exc:
        raise EffectorHarnessError(str(exc)) from None


def _hex(x: float) -> str:
    x = float(x)
    if x != x:
        return "nan"
    return x.hex()  # 'inf' / '-inf' too


def _run(exe: Path, text: str) -> list[str]:
    try:
        return host.run_lines(exe, text, timeout=TIMEOUT)
    except host.HarnessError as exc:
        raise EffectorHarnessError(str(exc)) from None


def _numbers(tok: list[str], line: str) -> list[float]:
    try:
        return [float(t) for t in tok]
    except ValueError:
        raise EffectorHarnessError(f"bad line {line!r}") from None


def run_forward(exe: Path, P, jacobian: bool = True) -> dict[str, np.ndarray]:
    """Forward at pressure triples P (N, 3): status (N,), tip (N, 3), J (N, 3, 3) if present, dl (N, 3)."""
    P = np.atleast_2d(np.asarray(P, float))
    lines = _run(exe, "".join(f"f {_hex(a)} {_hex(b)} {_hex(c)}\n" for a, b, c in P))
    if len(lines) != len(P):
        raise EffectorHarnessError(f"expected {len(P)} lines, got {len(lines)}")
    nv = 3 + (9 if jacobian else 0) + 3
    vals = np.empty((len(P), nv))
    status = np.empty(len(P), int)
    for i, line in enumerate(lines):
        tok = line.split()
        if not tok or tok[0] != "f" or len(tok) != 2 + nv:
            raise EffectorHarnessError(f"bad line {line!r}")
        status[i] = int(tok[1])
        vals[i] = _numbers(tok[2:], line)
    out = {"status": status, "tip": vals[:, :3], "dl": vals[:, -3:]}
    if jacobian:
        out["J"] = vals[:, 3:12].reshape(-1, 3, 3)
    return out


def run_inverse(exe: Path, T) -> dict[str, np.ndarray]:
    """Inverse at tips T (N, 3): status (N,), p (N, 3)."""
    T = np.atleast_2d(np.asarray(T, float))
    lines = _run(exe, "".join(f"i {_hex(a)} {_hex(b)} {_hex(c)}\n" for a, b, c in T))
    if len(lines) != len(T):
        raise EffectorHarnessError(f"expected {len(T)} lines, got {len(lines)}")
    status = np.empty(len(T), int)
    p = np.empty((len(T), 3))
    for i, line in enumerate(lines):
        tok = line.split()
        if not tok or tok[0] != "i" or len(tok) != 5:
            raise EffectorHarnessError(f"bad line {line!r}")
        status[i] = int(tok[1])
        p[i] = _numbers(tok[2:], line)
    return {"status": status, "p": p}


def host_info(exe: Path) -> dict:
    lines = _run(exe, "t\n")
    tok = lines[0].split() if lines else []
    if len(tok) != 6 or tok[0] != "t":
        raise EffectorHarnessError(f"unexpected reply to 't': {lines!r}")
    return {"real_size": int(tok[1]), "has_jacobian": bool(int(tok[2])), "has_inverse": bool(int(tok[3])),
            "p_min": float(tok[4]), "p_max": float(tok[5])}


# ============================================================================ AVR
CHUNK = 128


@dataclass
class AvrEffectorRun:
    forward: list = field(default_factory=list)   # dicts: status, tip (3), J (3x3) or None, dl (3), cycles
    inverse: list = field(default_factory=list)   # dicts: status, p (3), cycles
    overhead: tuple = (0, 0, 0)
    stack_below_call: int = 0
    elfs: list = field(default_factory=list)


def build_avr(name: str, gen_dir: Path, out_dir: Path, forward_inputs=(), inverse_inputs=()) -> list[Path]:
    """Firmware image(s) for pressure triples (forward) and tips (inverse); CHUNK inputs per image."""
    F = np.asarray(forward_inputs, float).reshape(-1, 3)
    Iv = np.asarray(inverse_inputs, float).reshape(-1, 3)
    if not len(F) + len(Iv):
        raise ValueError("no inputs")
    elf = verify_avr.build_firmware(name, gen_dir, out_dir, F, Iv, kind="effector", chunk_size=CHUNK)
    return verify_avr.firmware_images(elf)


def run_avr(elfs: Sequence[Path], jacobian: bool = True, timeout: float = 300.0) -> AvrEffectorRun:
    """Run the images of :func:`build_avr` in simavr; rows with tip, J (or None), dl, p and cycles."""
    hdr = verify_avr.SceneHeader("effector", ("x", "y", "z"), True, "float", jacobian)
    fwd, inv = verify_avr.layouts("effector", hdr)
    r = verify_avr.run_images(elfs, fwd, inv, timeout=timeout)
    run = AvrEffectorRun(elfs=list(elfs), overhead=(r.overhead_forward, r.overhead_inverse, r.isr_cycles),
                         stack_below_call=r.stack_below_call)
    for row in r.forward:
        v = [row[k] for k in fwd.reals]
        run.forward.append({"status": row["status"], "tip": v[:3], "J": v[3:12] if jacobian else None,
                            "dl": v[-3:], "cycles": row["cycles"]})
    for row in r.inverse:
        run.inverse.append({"status": row["status"], "p": [row[k] for k in inv.reals], "cycles": row["cycles"]})
    return run


def footprint(name: str, gen_dir: Path, out_dir: Path) -> dict:
    """verify_avr.model_footprint of <name>.c alone (the header's <NAME>_FIELD_LIST names the tip's scalars)."""
    return verify_avr.model_footprint(name, gen_dir, out_dir)


__all__ = ["build_host", "run_forward", "run_inverse", "host_info", "build_avr", "run_avr", "footprint", "measure_avr",
           "EffectorHarnessError", "actuator_inverse_cycles"]


_ACT_BENCH = r"""/* The AVR cycles of each MPAM's inverse surrogate <name>_m<k>_inv, a static function of the generated
 * fixed-point <name>.c (which this file includes): Timer1 at clk/1 around each call, interrupts off,
 * the empty pair's overhead subtracted; one line "a <k> <cycles> <p bits>" per input, then "done". */
#include "%(name)s.c"
#include <avr/interrupt.h>
#include <avr/sleep.h>
static void putc_(char c) { while (!(UCSR0A & _BV(UDRE0))) {} UDR0 = (uint8_t)c; }
static void puts_(const char *s) { while (*s) putc_(*s++); }
static void putu(uint32_t v) { char b[12]; int n = 0; do { b[n++] = (char)('0' + v %% 10u); v /= 10u; } while (v); while (n) putc_(b[--n]); }
static void puth(uint32_t v) { int s; for (s = 28; s >= 0; s -= 4) putc_("0123456789abcdef"[(v >> s) & 15u]); }
%(tables)s
int main(void)
{
    uint16_t i, t0, t1, ovh;
    UBRR0H = 0; UBRR0L = 0; UCSR0A = _BV(U2X0); UCSR0B = _BV(TXEN0); UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    TCCR1A = 0; TCCR1B = _BV(CS10);
    cli();
    t0 = TCNT1; t1 = TCNT1; ovh = (uint16_t)(t1 - t0);
    %(calls)s
    puts_("done\n");
    sleep_cpu();
    for (;;) {}
}
"""


def actuator_inverse_cycles(eff, gen_dir: Path, work: Path, n: int = 257, timeout: float = 120.0) -> dict:
    """Each distinct MPAM's inverse surrogate (the fixed-point ``<name>_m<k>_inv`` inside the generated
    ``<name>.c``) timed on the ATmega2560 in simavr over n displacements across its box [DL_MIN, DL_MAX]
    (the stage-0 end included): {k: {"min", "median", "max", "n", "p": pressures}}."""
    m = ef.EffectorModel(eff)
    name = eff.name
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    tables, calls = [], []
    for k, sc in enumerate(m.scenes):
        j = m.index.index(k)
        lo, hi = m.dl_lo[j], m.dl_hi[j]
        dl = np.unique(np.concatenate([np.linspace(lo, hi, n), [0.0, hi, lo, 0.5 * hi]]).astype(np.float32))
        bits = ", ".join(f"0x{int(b):08x}UL" for b in dl.view(np.uint32))
        tables.append(f"static const uint32_t dl{k}[{len(dl)}] PROGMEM = {{{bits}}};")
        calls.append(
            f"for (i = 0; i < {len(dl)}u; ++i) {{ uint32_t b = pgm_read_dword(&dl{k}[i]); float d, p; int32_t r; "
            f"memcpy(&d, &b, 4); r = {name}_fx_from_float(d, {name.upper()}_INV_E_DL); t0 = TCNT1; "
            f"p = {sc.name}_inv(r); t1 = TCNT1; memcpy(&b, &p, 4); puts_(\"a {k} \"); "
            f"putu((uint16_t)(t1 - t0 - ovh)); putc_(' '); puth(b); putc_('\\n'); }}")
    src = work / f"{name}_actinv.c"
    src.write_text(_ACT_BENCH % {"name": name, "tables": "\n".join(tables), "calls": "\n    ".join(calls)},
                   encoding="utf-8")
    elf = work / f"{name}_actinv.elf"
    flags = [f for f in verify_avr.TARGET.cflags if f != "-fstack-usage"]  # no .su in the working directory
    verify_avr._cc([*flags, "-Wno-unused-function", f"-I{gen_dir}", str(src), "-o", str(elf),
                    *verify_avr.TARGET.ldlibs], f"actuator inverse bench for {name}")
    proc = runner.run(verify_avr.TARGET.run_command(elf), timeout=timeout, text=False,
                      packages=verify_avr.APT_PACKAGES)
    out = proc.stdout + proc.stderr
    rows = {}
    for line in _a_lines(out):
        tok = line.split()
        rows.setdefault(int(tok[1]), []).append((int(tok[2]), uart.hex_to_float(tok[3])))
    if "done" not in out or not rows:
        raise EffectorHarnessError(f"actuator inverse bench for {name}: no result ({out[-400:]!r})")
    res = {}
    for k, r in rows.items():
        c = np.array([x[0] for x in r])
        res[k] = {"min": int(c.min()), "median": float(np.median(c)), "max": int(c.max()), "n": len(c),
                  "p": [x[1] for x in r]}
    return res


def _a_lines(output: str) -> list[str]:
    """The bench's "a ..." lines in simavr's output (its UART chunks; '\\n' is shown as '.')."""
    text = "".join(uart._GREEN_CHUNK.findall(output)).replace("\n", ".")
    return [t.strip() for t in text.split(".") if t.strip().startswith("a ")]


#: the issue-16 cycle targets on the ATmega2560 (a 1 kHz loop has 16,000 cycles), per call
CYCLE_TARGETS = {"forward": 12_000, "tip": 8_000, "inverse_reachable": 12_000, "inverse_unreachable": 40_000,
                 "actuator_inverse": 2_000}


def unreachable_targets(m: ef.EffectorModel, n_dir: int = 150, seed: int = 1,
                        radii=(0.012, 0.02, 0.05)) -> np.ndarray:
    """Targets in every direction around the workspace: n_dir random directions from the middle of the
    straight poses, at each of the radii (m), and the far and behind-the-base cases; the reachable ones
    among them are the caller's to drop (:meth:`EffectorModel.inverse_dl` tells)."""
    ext = ef.workspace_extent(m)
    centre = np.array([0.0, 0.0, 0.5 * (ext["z_min"] + ext["rest_z"])])
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n_dir, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    far = ext["lateral_max"] * 2
    fixed = np.array([[far, 0, ext["rest_z"] / 2], [0, far, ext["rest_z"] / 2], [0, 0, 1.2 * ext["rest_z"]],
                      [0, 0, 0.5 * ext["z_min"]], [0, 0, -ext["rest_z"]], [0, 0, 0.0], [1e30, 0, 0]])
    return np.concatenate([fixed] + [centre + r * dirs for r in radii])


def measure_avr(eff, gen_dir: Path, work: Path, n: int = 8, n_inverse: int = 200, seed: int = 3,
                tip_gen_dir: Path | None = None, n_dir: int = 150) -> dict:
    """AVR cycles and footprint of a generated float effector scene, for reports (bench, docs).

    Forward on every triple of :func:`effector.pressure_grid` (n per axis: corners and P_c +- 1 ulp
    included); with ``tip_gen_dir`` (a ``jacobian = false`` build of the scene) the tip alone on the same
    grid; the inverse on n_inverse reachable tips of random pressures and on the unreachable ones of
    :func:`unreachable_targets` (every direction); each MPAM's inverse (:func:`actuator_inverse_cycles`).
    Returns {"forward": {min, median, max}, "tip", "inverse_reachable", "inverse_unreachable",
    "actuator_inverse", "flash_bytes", "ram_bytes", "stack_bytes", "n_*"}.
    """
    m = ef.EffectorModel(eff)
    P = ef.pressure_grid(m, n).astype(np.float32).astype(float)
    rng = np.random.default_rng(seed)
    reach = m.forward(rng.uniform(eff.range.p_min, eff.range.p_max, (n_inverse, 3)))["tip"]
    U = unreachable_targets(m, n_dir)
    if eff.outputs.inverse:
        _, st = m.inverse_dl(np.clip(U, -m.tip_bound, m.tip_bound))
        U = U[st == contract.STATUS["UNREACHABLE"]]
    T = np.concatenate([reach, U]).astype(np.float32).astype(float) if eff.outputs.inverse else np.zeros((0, 3))
    run = run_avr(build_avr(eff.name, gen_dir, Path(work) / "avr", P, T), jacobian=eff.outputs.jacobian)
    fp = footprint(eff.name, gen_dir, Path(work) / "fp")

    def stats(c):
        c = np.asarray(c)
        return {"min": int(c.min()), "median": float(np.median(c)), "max": int(c.max())}

    out = {"forward": stats([r["cycles"] for r in run.forward]), "n_forward": len(run.forward),
           "flash_bytes": fp["flash_bytes"], "ram_bytes": fp["ram_bytes"], "stack_bytes": run.stack_below_call}
    if eff.outputs.inverse:
        cyc_i = [r["cycles"] for r in run.inverse]
        out.update(inverse_reachable=stats(cyc_i[:n_inverse]), inverse_unreachable=stats(cyc_i[n_inverse:]),
                   n_reachable=n_inverse, n_unreachable=len(cyc_i) - n_inverse)
        try:
            acts = actuator_inverse_cycles(eff, gen_dir, Path(work) / "actinv")
        except verify_avr.AvrBuildError:  # not the fixed-point engine: no <name>_m<k>_inv
            acts = None
        if acts:
            out["actuator_inverse"] = {"min": min(a["min"] for a in acts.values()),
                                       "median": float(np.median([a["median"] for a in acts.values()])),
                                       "max": max(a["max"] for a in acts.values())}
            out["n_actuator_inverse"] = sum(a["n"] for a in acts.values())
            out["actuator_names"] = [sc.name for sc in m.scenes]
    if tip_gen_dir is not None:
        trun = run_avr(build_avr(eff.name, Path(tip_gen_dir), Path(work) / "avr_tip", P, ()), jacobian=False)
        out["tip"] = stats([r["cycles"] for r in trun.forward])
        out["n_tip"] = len(trun.forward)
    return out
