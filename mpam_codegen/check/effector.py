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
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.targets import host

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
    """verify_avr.model_footprint of <name>.c alone (the header's <NAME>_FIELDS(X) names the tip's scalars)."""
    return verify_avr.model_footprint(name, gen_dir, out_dir)


__all__ = ["build_host", "run_forward", "run_inverse", "host_info", "build_avr", "run_avr", "footprint", "measure_avr",
           "EffectorHarnessError"]


def measure_avr(eff, gen_dir: Path, work: Path, n: int = 5, n_inverse: int = 40, seed: int = 3) -> dict:
    """AVR cycles and footprint of a generated float effector scene, for reports (bench, docs).

    Forward on every triple of :func:`effector.pressure_grid` (n per axis), inverse on n_inverse
    reachable tips of random pressures and five unreachable ones.  Returns
    {"forward": {min, median, max}, "inverse_reachable": {...}, "inverse_unreachable": {...},
    "flash_bytes", "ram_bytes", "stack_bytes"}.
    """

    m = ef.EffectorModel(eff)
    P = ef.pressure_grid(m, n).astype(np.float32).astype(float)
    rng = np.random.default_rng(seed)
    reach = m.forward(rng.uniform(eff.range.p_min, eff.range.p_max, (n_inverse, 3)))["tip"]
    ext = ef.workspace_extent(m)
    far = ext["lateral_max"] * 2
    unreach = np.array([[far, 0, ext["rest_z"] / 2], [0, far, ext["rest_z"] / 2], [0, 0, 1.2 * ext["rest_z"]],
                        [0, 0, 0.5 * ext["z_min"]], [0, 0, -ext["rest_z"]]])
    T = np.concatenate([reach, unreach]).astype(np.float32).astype(float)
    run = run_avr(build_avr(eff.name, gen_dir, Path(work) / "avr", P, T), jacobian=eff.outputs.jacobian)
    fp = footprint(eff.name, gen_dir, Path(work) / "fp")

    def stats(c):
        c = np.asarray(c)
        return {"min": int(c.min()), "median": float(np.median(c)), "max": int(c.max())}

    cyc_i = [r["cycles"] for r in run.inverse]
    return {"forward": stats([r["cycles"] for r in run.forward]),
            "inverse_reachable": stats(cyc_i[:n_inverse]), "inverse_unreachable": stats(cyc_i[n_inverse:]),
            "flash_bytes": fp["flash_bytes"], "ram_bytes": fp["ram_bytes"], "stack_bytes": run.stack_below_call,
            "n_forward": len(run.forward), "n_reachable": n_inverse, "n_unreachable": len(cyc_i) - n_inverse}
