"""Drivers for the end-effector harnesses: host (gcc) and AVR (avr-gcc + simavr).

Host: ``mpam_codegen/targets/host/effector_harness.c`` built with ``mpam_codegen/targets/host/effector.mk``;
lines ``f p1 p2 p3`` / ``i x y z`` in (hex floats, exact), ``%.17g`` out (exact).

AVR: ``mpam_codegen/targets/avr/effector_harness.c`` built with ``mpam_codegen/targets/avr/effector.mk``
against the generated ``<name>.c``; inputs are float32 bit patterns in PROGMEM
(``inputs.h``), outputs come back over UART0 as bit patterns, with Timer1 cycles per
call (the calibrated empty-call overhead and the overflow interrupts removed), as
``mpam_codegen/targets/avr/harness.c`` does for one actuator.
"""
from __future__ import annotations

import os
import re
import shutil
import struct
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.targets import host
from mpam_codegen.physics import effector as ef

HOST_DIR = Path(host.__file__).resolve().parent
AVR_DIR = Path(verify_avr.__file__).resolve().parent
TIMEOUT = 120.0


class EffectorHarnessError(RuntimeError):
    pass


# ============================================================================ host
def build_host(name: str, gen_dir: Path, out_dir: Path, sanitize: bool = False) -> Path:
    gen_dir, out_dir = Path(gen_dir).resolve(), Path(out_dir).resolve()
    for ext in (".h", ".c"):
        if not (gen_dir / f"{name}{ext}").is_file():
            raise EffectorHarnessError(f"missing generated file {gen_dir / (name + ext)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("CFLAGS", "LDFLAGS", "LDLIBS", "MAKEFLAGS", "MFLAGS")}
    cmd = ["make", "-B", "--no-print-directory", "-C", str(HOST_DIR), "-f", "effector.mk",
           "CC=/usr/bin/gcc" if Path("/usr/bin/gcc").exists() else "CC=gcc",
           f"SCENE={name}", f"GEN={gen_dir}", f"OUT={out_dir}", f"SAN={1 if sanitize else 0}"]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=TIMEOUT)
    exe = out_dir / f"effector_harness_{name}{'_san' if sanitize else ''}"
    if res.returncode != 0 or not exe.is_file():
        raise EffectorHarnessError(f"building the effector host harness for {name} failed:\n$ {' '.join(cmd)}\n"
                                   f"{res.stdout}{res.stderr}")
    return exe


def _hex(x: float) -> str:
    x = float(x)
    if x != x:
        return "nan"
    if x in (float("inf"), float("-inf")):
        return "inf" if x > 0 else "-inf"
    return x.hex()


def _run(exe: Path, text: str) -> list[str]:
    env = dict(os.environ)
    env.setdefault("ASAN_OPTIONS", "abort_on_error=0:halt_on_error=1:exitcode=86")
    env.setdefault("UBSAN_OPTIONS", "print_stacktrace=1:halt_on_error=1:exitcode=87")
    res = subprocess.run([str(exe)], input=text, capture_output=True, text=True, timeout=TIMEOUT, env=env)
    if res.returncode != 0:
        raise EffectorHarnessError(f"{exe} exited with {res.returncode}:\n{res.stderr[-4000:]}")
    return res.stdout.splitlines()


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
        if tok[0] != "f" or len(tok) != 2 + nv:
            raise EffectorHarnessError(f"bad line {line!r}")
        status[i] = int(tok[1])
        vals[i] = [float(t) for t in tok[2:]]
    out = {"status": status, "tip": vals[:, :3], "dl": vals[:, -3:]}
    if jacobian:
        out["J"] = vals[:, 3:12].reshape(-1, 3, 3)
    return out


def run_inverse(exe: Path, T) -> dict[str, np.ndarray]:
    """Inverse at tips T (N, 3): status (N,), p (N, 3)."""
    T = np.atleast_2d(np.asarray(T, float))
    lines = _run(exe, "".join(f"i {_hex(a)} {_hex(b)} {_hex(c)}\n" for a, b, c in T))
    status = np.empty(len(T), int)
    p = np.empty((len(T), 3))
    for i, line in enumerate(lines):
        tok = line.split()
        if tok[0] != "i" or len(tok) != 5:
            raise EffectorHarnessError(f"bad line {line!r}")
        status[i] = int(tok[1])
        p[i] = [float(t) for t in tok[2:]]
    return {"status": status, "p": p}


def host_info(exe: Path) -> dict:
    tok = _run(exe, "t\n")[0].split()
    return {"real_size": int(tok[1]), "has_jacobian": bool(int(tok[2])), "has_inverse": bool(int(tok[3])),
            "p_min": float(tok[4]), "p_max": float(tok[5])}


# ============================================================================ AVR
KIND_FORWARD, KIND_INVERSE = 0, 1
CHUNK = 128


@dataclass
class AvrEffectorRun:
    forward: list = field(default_factory=list)   # dicts: status, tip (3), J (3x3) or None, dl (3), cycles
    inverse: list = field(default_factory=list)   # dicts: status, p (3), cycles
    overhead: tuple = (0, 0, 0)
    stack_below_call: int = 0
    elfs: list = field(default_factory=list)


def _bits(x) -> list[int]:
    return [int(b) for b in np.asarray(x, np.float32).ravel().view(np.uint32)]


def _write_inputs(path: Path, kinds: Sequence[int], triples: np.ndarray) -> None:
    n = len(kinds)
    lines = ["/* Generated by mpam_codegen.effector_verify. */", "#include <stdint.h>", "#include <avr/pgmspace.h>",
             f"#define HARNESS_N_INPUTS {n}u", f"static const uint8_t harness_kinds[{n}] PROGMEM = {{"]
    for i in range(0, n, 32):
        lines.append("    " + ", ".join(str(int(k)) for k in kinds[i:i + 32]) + ",")
    lines += ["};", f"static const uint32_t harness_inputs[{n}][3] PROGMEM = {{"]
    for k, t in zip(kinds, triples):
        b = _bits(t)
        lines.append(f"    {{0x{b[0]:08x}UL, 0x{b[1]:08x}UL, 0x{b[2]:08x}UL}},  /* {'i' if k else 'f'} "
                     f"{', '.join(repr(float(np.float32(v))) for v in t)} */")
    lines.append("};")
    text = "\n".join(lines) + "\n"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def _make(args: list[str]) -> None:
    cmd = ["make", "--no-print-directory", "-C", str(AVR_DIR), "-f", "effector.mk"] + args
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT)
    if res.returncode != 0:
        raise verify_avr.AvrBuildError(f"{' '.join(cmd)} failed", res.stdout + res.stderr)


def build_avr(name: str, gen_dir: Path, out_dir: Path, forward_inputs=(), inverse_inputs=()) -> list[Path]:
    """Firmware image(s) for pressure triples (forward) and tips (inverse); CHUNK inputs per image."""
    verify_avr.check_toolchain()
    gen_dir, out_dir = Path(gen_dir).resolve(), Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    F = np.asarray(forward_inputs, float).reshape(-1, 3)
    Iv = np.asarray(inverse_inputs, float).reshape(-1, 3)
    kinds = [KIND_FORWARD] * len(F) + [KIND_INVERSE] * len(Iv)
    triples = np.concatenate([F, Iv]) if len(kinds) else np.zeros((0, 3))
    if not kinds:
        raise ValueError("no inputs")
    _make([f"SCENE={name}", f"GEN={gen_dir}", f"OUT={out_dir}", f"MODEL_OUT={out_dir}", "model"])
    elfs = []
    for c, s in enumerate(range(0, len(kinds), CHUNK)):
        d = out_dir / f"chunk_{c:03d}"
        d.mkdir(exist_ok=True)
        _write_inputs(d / "inputs.h", kinds[s:s + CHUNK], triples[s:s + CHUNK])
        (d / f"effector_harness_{name}.elf").unlink(missing_ok=True)
        (d / f"effector_harness_{name}.o").unlink(missing_ok=True)
        _make([f"SCENE={name}", f"GEN={gen_dir}", f"OUT={d}", f"MODEL_OUT={out_dir}", f"INPUTS={d / 'inputs.h'}",
               "all"])
        elfs.append(d / f"effector_harness_{name}.elf")
    return elfs


_GREEN = re.compile(r"\x1b\[32m(.*?)\n\x1b\[0m", re.S)
_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
_LINE = re.compile(r"(?:^|\s)((?:[fiose]\s.*)|done)\s*$")


def _uart_lines(output: str) -> list[str]:
    chunks = _GREEN.findall(output)
    raw = "".join(chunks).replace("\n", ".").split(".") if chunks else re.split(r"[\n.]", _ANSI.sub("", output))
    lines = []
    for r in raw:
        mm = _LINE.search(_ANSI.sub("", r).strip())
        if mm:
            lines.append(mm.group(1).strip())
    return lines


def _f(h: str) -> float:
    return struct.unpack("<f", struct.pack("<I", int(h, 16)))[0]


def run_avr(elfs: Sequence[Path], jacobian: bool = True, timeout: float = 300.0) -> AvrEffectorRun:
    simavr = shutil.which("simavr")
    run = AvrEffectorRun(elfs=list(elfs))
    nv = 3 + (9 if jacobian else 0) + 3
    for elf in elfs:
        proc = subprocess.run([simavr, "-m", verify_avr.SIMAVR_MCU, "-f", str(verify_avr.F_CPU), str(elf)],
                              capture_output=True, timeout=timeout)
        out = (proc.stdout + proc.stderr).decode("latin-1")
        if proc.returncode != 0:
            raise verify_avr.AvrRunError(f"simavr exited with {proc.returncode}", out[-4000:])
        done = False
        for line in _uart_lines(out):
            tok = line.split()
            if tok[0] == "f":
                if len(tok) != 3 + nv:
                    raise verify_avr.AvrRunError(f"bad line {line!r}", out[-4000:])
                v = [_f(h) for h in tok[2:2 + nv]]
                run.forward.append({"status": int(tok[1]), "tip": v[:3], "J": v[3:12] if jacobian else None,
                                    "dl": v[-3:], "cycles": int(tok[-1])})
            elif tok[0] == "i":
                run.inverse.append({"status": int(tok[1]), "p": [_f(h) for h in tok[2:5]], "cycles": int(tok[5])})
            elif tok[0] == "o":
                run.overhead = tuple(int(x) for x in tok[1:4])
            elif tok[0] == "s":
                run.stack_below_call = max(run.stack_below_call, int(tok[2]))
            elif tok[0] == "e":
                raise verify_avr.AvrRunError(f"firmware error: {line}", out[-4000:])
            elif tok[0] == "done":
                done = True
        if not done:
            raise verify_avr.AvrRunError("firmware did not print 'done'", out[-4000:])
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
            "flash_bytes": fp["flash_bytes"], "ram_bytes": fp["ram_bytes"], "stack_bytes": run.stack_below_call}
