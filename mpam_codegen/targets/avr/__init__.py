"""The ATmega2560 target: avr-gcc, simavr at 16 MHz; its harness and driver (``targets/avr``).

Standard library + numpy only (and :mod:`mpam_codegen.targets`' runner and description).

Typical use::

    elf = build_firmware("my_scene", "generated", "build/avr", p_values, dl_values)
    forward_rows, inverse_rows = run_firmware(elf)
    fp = model_footprint("my_scene", "generated", "build/avr")

The firmware is ``targets/avr/harness.c`` (see its header for the UART protocol; an
end-effector scene: the same file with ``-DHARNESS_EFFECTOR``, ``kind="effector"``),
compiled with the flags of :data:`TARGET` directly from Python (no ``make``).  Inputs are
written as IEEE-754 float32 bit patterns into ``inputs.h`` (PROGMEM tables); outputs come
back as bit patterns too (:mod:`.uart`, the one parser of the harness's output), so values
are exact.  Long input lists are split into several firmware images ("chunks"), built and
run transparently; ``build_firmware`` returns the first image and records all of them in a
JSON manifest next to it (``harness_<scene>.json``).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import os
import re
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from mpam_codegen.spec import contract
from mpam_codegen.targets import runner
from mpam_codegen.targets.avr import cost as avr_cost
from mpam_codegen.targets.avr.uart import Layout, UartError, hex_to_float, parse, uart_lines
from mpam_codegen.targets.base import Target, compile_c

__all__ = [
    "TARGET",
    "ARDUINO_FLAGS",
    "AvrError",
    "AvrToolchainMissing",
    "AvrBuildError",
    "AvrRunError",
    "AvrRun",
    "Layout",
    "check_toolchain",
    "scene_facts",
    "build_firmware",
    "run_firmware",
    "run_firmware_report",
    "run_images",
    "model_footprint",
    "linked_footprint",
    "uart_lines",
    "hex_to_float",
    "SIMAVR_MCU",
    "F_CPU",
    "DEFAULT_CHUNK_SIZE",
    "APT_PACKAGES",
]

SIMAVR_MCU = "atmega2560"
F_CPU = 16_000_000
DEFAULT_CHUNK_SIZE = 256          # inputs per firmware image
MAX_CHUNK_SIZE = 4096             # PROGMEM tables must stay well inside the low 64 KiB
APT_PACKAGES = "gcc-avr avr-libc simavr"
REQUIRED_TOOLS = ("avr-gcc", "avr-size", "avr-nm", "avr-objdump", "simavr")

#: The ATmega2560 at 16 MHz: avr-gcc -Os, C99, strict warnings as errors; run in simavr.
TARGET = Target(
    name="atmega2560",
    mcu=SIMAVR_MCU,
    cc="avr-gcc",
    cflags=(f"-mmcu={SIMAVR_MCU}", "-Os", "-std=c99", "-fstack-usage", f"-DF_CPU={F_CPU}UL"),
    strict=("-Wall", "-Wextra", "-Wdouble-promotion", "-Werror"),
    sanitize=(),
    ldflags=(f"-mmcu={SIMAVR_MCU}",),
    ldlibs=("-lm",),
    folder=Path(__file__).resolve().parent,
    harness=("harness.c", "harness_common.h", "harness_q15.c"),
    runner="simavr",
    run_args=("-m", SIMAVR_MCU, "-f", str(F_CPU)),
    f_cpu=F_CPU,
    reals=("float", "q15"),
    tools=REQUIRED_TOOLS,
    packages=APT_PACKAGES,
    cost=avr_cost.CYCLES,
    cost_unit="cycles",
    label="AVR",
)

#: The same MCU under the flags the Arduino IDE, arduino-cli and arduino-builder compile a library's .c with
#: (Debian's arduino-core-avr 1.8.7 platform.txt, board arduino:avr:mega): gnu11, -Os, sections, LTO; linked
#: with LTO, --gc-sections and --relax.  ``build_firmware(..., target=ARDUINO_FLAGS)`` builds the harness and
#: the model with them; :func:`linked_footprint` measures the model in the linked image (an LTO object holds
#: no machine code).  Strict warnings at the link too: LTO compiles the code again there.
ARDUINO_FLAGS = dataclasses.replace(
    TARGET,
    cflags=(f"-mmcu={SIMAVR_MCU}", "-Os", "-std=gnu11", "-ffunction-sections", "-fdata-sections", "-flto",
            "-fno-fat-lto-objects", f"-DF_CPU={F_CPU}UL"),
    ldflags=(f"-mmcu={SIMAVR_MCU}", "-Os", "-flto", "-fuse-linker-plugin", "-Wl,--gc-sections,--relax",
             *TARGET.strict),
    label="AVR, Arduino flags",
)

KIND_FORWARD = 0
KIND_INVERSE = 1

#: Harness kind -> (image prefix, extra defines, numbers per input).
KINDS = {"actuator": ("harness", (), 1), "effector": ("effector_harness", ("-DHARNESS_EFFECTOR",), 3)}

_MALLOC_NAMES = ("malloc", "free", "calloc", "realloc")


# --------------------------------------------------------------------------- errors

class AvrError(RuntimeError):
    """Base class of the errors raised by this module."""


class AvrToolchainMissing(AvrError, runner.ToolMissing):
    """avr-gcc / avr-libc / simavr (or avr-size, avr-nm, avr-objdump) are not installed.

    The message is one line naming the program and the Debian packages."""

    def __init__(self, tool: str, detail: str = ""):
        runner.ToolMissing.__init__(self, tool, APT_PACKAGES, detail)


class AvrBuildError(AvrError):
    """The firmware or the model object failed to compile or link."""

    def __init__(self, message: str, output: str = ""):
        super().__init__(message if not output else f"{message}\n{output}")
        self.output = output


class AvrRunError(AvrError):
    """simavr failed, hung (timeout) or printed something unexpected."""

    def __init__(self, message: str, output: str = ""):
        super().__init__(message if not output else f"{message}\n--- simavr output ---\n{output}")
        self.output = output


# ------------------------------------------------------------------------ toolchain

def harness_dir() -> Path:
    """Directory holding harness.c and harness_common.h."""
    return TARGET.folder


def check_toolchain() -> Dict[str, str]:
    """Return {tool: path}; raise AvrToolchainMissing (one line naming the Debian packages)."""
    found = {t: runner.which(t) for t in REQUIRED_TOOLS}
    missing = [t for t, p in found.items() if p is None]
    if missing:
        raise AvrToolchainMissing(", ".join(missing), "not on PATH")
    # avr-libc is a separate package from gcc-avr: check that its headers are there.
    try:
        probe = runner.run([found["avr-gcc"], f"-mmcu={SIMAVR_MCU}", "-E", "-x", "c", "-o", os.devnull, "-"],
                           input="#include <avr/io.h>\n#include <avr/pgmspace.h>\n", timeout=60)
    except runner.Timeout as exc:
        raise AvrError(f"probing avr-libc: {exc}") from None
    if probe.returncode != 0:
        first = (probe.stderr.strip().splitlines() or ["no output"])[0]
        raise AvrToolchainMissing("avr-libc", f"avr-gcc cannot find <avr/io.h>: {first}")
    for f in TARGET.harness:
        if not (TARGET.folder / f).is_file():
            raise AvrError(f"AVR harness source {TARGET.folder / f} not found")
    return {t: str(p) for t, p in found.items()}


# --------------------------------------------------------------------------- header

@dataclass(frozen=True)
class SceneHeader:
    name: str
    fields: Tuple[str, ...]
    has_inverse: bool
    real: Optional[str]
    has_jacobian: bool = False


def scene_facts(gen_dir: Path | str, scene_name: str) -> SceneHeader:
    """Field names, inverse, Jacobian and real type of a built scene, from its manifest (never its header)."""
    m = contract.read_manifest(gen_dir, scene_name)
    return SceneHeader(scene_name, tuple(m["fields"]), bool(m.get("inverse")), m.get("real"),
                       bool(m.get("jacobian", False)))


def layouts(kind: str, hdr: SceneHeader) -> Tuple[Layout, Layout]:
    """The columns of the harness's ``f`` and ``i`` lines for a scene of ``kind``."""
    if kind == "actuator":
        return Layout(("stage",), tuple(hdr.fields)), Layout((), ("p_i",))
    jac = tuple(f"J{r}{c}" for r in range(3) for c in range(3)) if hdr.has_jacobian else ()
    return (Layout((), ("x", "y", "z") + jac + ("dl1", "dl2", "dl3")), Layout((), ("p1", "p2", "p3")))


# ---------------------------------------------------------------------------- build

def _float32_bits(values: Iterable[float]) -> np.ndarray:
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    arr = np.atleast_1d(arr).astype(np.float32, copy=False).ravel()
    return arr.view(np.uint32)


def _write_inputs_h(path: Path, scene: str, kinds: Sequence[int], bits: Sequence[Sequence[int]],
                    chunk: int, nchunks: int) -> None:
    """inputs.h: the kinds and the float32 bit patterns, one row of ``arity`` numbers per input."""
    n = len(kinds)
    arity = len(bits[0]) if n else 1
    lines = [
        f"/* Generated by mpam_codegen.targets.avr for scene {scene}, chunk {chunk + 1}/{nchunks}. */",
        "#include <stdint.h>",
        "#include <avr/pgmspace.h>",
        f"#define HARNESS_N_INPUTS {n}u",
        f"static const uint8_t harness_kinds[{n}] PROGMEM = {{",
    ]
    for i in range(0, n, 32):
        lines.append("    " + ", ".join(str(int(k)) for k in kinds[i:i + 32]) + ",")
    lines.append("};")
    lines.append(f"static const uint32_t harness_inputs[{n}]{'' if arity == 1 else f'[{arity}]'} PROGMEM = {{")
    for k, row in zip(kinds, bits):
        vals = ", ".join(repr(struct.unpack("<f", struct.pack("<I", int(b)))[0]) for b in row)
        words = ", ".join(f"0x{int(b):08x}UL" for b in row)
        lines.append(f"    {words if arity == 1 else '{' + words + '}'},  /* {'i' if k else 'f'} {vals} */")
    lines.append("};")
    text = "\n".join(lines) + "\n"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def _cc(args: List[str], what: str, target: Target = TARGET) -> str:
    try:
        return compile_c(target, args, what, timeout=300.0, error=AvrBuildError)
    except runner.Timeout as exc:
        raise AvrBuildError(f"{what}: {exc}", exc.stdout + exc.stderr) from None


def _check_scene(scene_name: str, gen_dir: Path) -> SceneHeader:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", scene_name):
        raise ValueError(f"scene name {scene_name!r} is not a C identifier")
    for ext in (".h", ".c"):
        if not (gen_dir / f"{scene_name}{ext}").is_file():
            raise FileNotFoundError(f"{gen_dir / (scene_name + ext)} not found")
    hdr = scene_facts(gen_dir, scene_name)
    if hdr.real is not None and hdr.real.strip() not in TARGET.reals:
        raise AvrError(f"scene {scene_name}: {scene_name}_real is {hdr.real!r}; "
                       f"only {' or '.join(TARGET.reals)} scenes are built for {TARGET.name} "
                       "(avr-gcc's double is 32 bits)")
    return hdr


def _model_args(scene: str, gen_dir: Path, obj: Path, target: Target = TARGET) -> List[str]:
    """avr-gcc <flags> -I<gen> -c <scene>.c -o <scene>_model.o (-fstack-usage: <scene>_model.su)."""
    return [*target.flags(), f"-I{gen_dir}", "-c", str(gen_dir / f"{scene}.c"), "-o", str(obj)]


def _model_stamp(scene: str, gen_dir: Path, args: Sequence[str]) -> str:
    h = hashlib.sha256()
    h.update(str(gen_dir).encode())
    h.update("\0".join([TARGET.cc, *args]).encode())
    for p in (gen_dir / f"{scene}.c", gen_dir / f"{scene}.h"):
        h.update(p.read_bytes())
    return h.hexdigest()


def _ensure_model_object(scene: str, gen_dir: Path, out_dir: Path, target: Target = TARGET) -> Tuple[Path, str]:
    """Build (or reuse, if the sources and flags are the same) <scene>_model.o in out_dir."""
    obj = out_dir / f"{scene}_model.o"
    su = out_dir / f"{scene}_model.su"
    stamp = out_dir / f"{scene}_model.stamp"
    args = _model_args(scene, gen_dir, obj, target)
    want = _model_stamp(scene, gen_dir, args)
    has_su = su.is_file() or "-fstack-usage" not in args
    if obj.is_file() and has_su and stamp.is_file() and stamp.read_text() == want:
        return obj, f"{obj.name}: up to date"
    for p in (obj, su, stamp):
        p.unlink(missing_ok=True)
    log = _cc(args, f"compiling {scene}.c for {SIMAVR_MCU}", target)
    stamp.write_text(want)
    return obj, log


def _manifest_path(elf: Path) -> Path:
    return elf.with_suffix(".json")


def build_firmware(scene_name: str, gen_dir, out_dir, forward_inputs: Iterable,
                   inverse_inputs: Iterable = (), *, kind: str = "actuator",
                   chunk_size: int = DEFAULT_CHUNK_SIZE, target: Target = TARGET) -> Path:
    """Write inputs.h and build the harness firmware; return the ELF path.

    ``kind="actuator"``: one float per input; ``kind="effector"``: three (a pressure triple
    forward, a tip inverse), rows of an (N, 3) array.  Inputs are converted to float32.
    The firmware evaluates all forward inputs, then all inverse inputs.  More than
    ``chunk_size`` inputs give several images (the extra ones in ``out_dir/chunk_NNN/``),
    listed in the manifest next to the returned ELF; ``run_firmware`` runs them all.
    ``target``: :data:`TARGET` (the flags of docs/avr.md) or :data:`ARDUINO_FLAGS` (the users').
    Raises AvrBuildError (with the compiler output), AvrToolchainMissing.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")
    prefix, defines, arity = KINDS[kind]
    check_toolchain()
    gen_dir = Path(gen_dir).resolve()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    hdr = _check_scene(scene_name, gen_dir)
    if hdr.real == "q15":
        raise AvrError(f"scene {scene_name} is a q15 build: its harness is targets/avr/harness_q15.c "
                       "(mpam_codegen.targets.avr.q15.run_codes)")
    if not 1 <= int(chunk_size) <= MAX_CHUNK_SIZE:
        raise ValueError(f"chunk_size must be in 1..{MAX_CHUNK_SIZE}")
    fbits = _float32_bits(forward_inputs).reshape(-1, arity)
    ibits = _float32_bits(inverse_inputs).reshape(-1, arity)
    if len(ibits) and not hdr.has_inverse:
        raise ValueError(f"scene {scene_name} has {scene_name.upper()}_HAS_INVERSE 0 "
                         "but inverse inputs were given")
    kinds = [KIND_FORWARD] * len(fbits) + [KIND_INVERSE] * len(ibits)
    bits = [[int(b) for b in r] for r in fbits] + [[int(b) for b in r] for r in ibits]
    if not kinds:
        raise ValueError("no inputs given")

    _, model_log = _ensure_model_object(scene_name, gen_dir, out_dir, target)
    model_o = out_dir / f"{scene_name}_model.o"

    starts = list(range(0, len(kinds), int(chunk_size)))
    chunk_dirs = [out_dir if c == 0 else out_dir / f"chunk_{c:03d}" for c in range(len(starts))]
    elf0 = out_dir / f"{prefix}_{scene_name}.elf"
    manifest = _manifest_path(elf0)
    manifest.unlink(missing_ok=True)
    # Stale chunk directories of an earlier, longer input list.
    for d in out_dir.glob("chunk_*"):
        if d.is_dir() and d not in chunk_dirs:
            shutil.rmtree(d)

    def build_chunk(c: int) -> str:
        d = chunk_dirs[c]
        d.mkdir(parents=True, exist_ok=True)
        s = starts[c]
        e = min(s + int(chunk_size), len(kinds))
        inputs_h = d / "inputs.h"
        _write_inputs_h(inputs_h, scene_name, kinds[s:e], bits[s:e], c, len(starts))
        obj, elf = d / f"{prefix}_{scene_name}.o", d / f"{prefix}_{scene_name}.elf"
        for stale in (obj, elf):
            stale.unlink(missing_ok=True)
        what = f"building the AVR {kind} harness for {scene_name} (chunk {c + 1}/{len(starts)})"
        log = _cc([*target.flags(), *defines, f"-DSCENE={scene_name}", f"-DSCENE_UC={scene_name.upper()}",
                   f"-I{gen_dir}", "-include", str(inputs_h), "-c", str(target.harness_c), "-o", str(obj)], what,
                  target)
        log += "\n" + _cc([*target.ldflags, str(obj), str(model_o), "-o", str(elf), *target.ldlibs], what, target)
        return log

    logs = [build_chunk(0)]
    if len(starts) > 1:
        with concurrent.futures.ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
            logs += list(ex.map(build_chunk, range(1, len(starts))))

    (out_dir / "build.log").write_text(model_log + "\n" + "\n".join(logs) + "\n")
    fwd_layout, inv_layout = layouts(kind, hdr)
    chunks = []
    for c, s in enumerate(starts):
        e = min(s + int(chunk_size), len(kinds))
        chunks.append({
            "elf": os.path.relpath(chunk_dirs[c] / f"{prefix}_{scene_name}.elf", out_dir),
            "n_forward": sum(1 for k in kinds[s:e] if k == KIND_FORWARD),
            "n_inverse": sum(1 for k in kinds[s:e] if k == KIND_INVERSE),
        })
    manifest.write_text(json.dumps({
        "scene": scene_name,
        "kind": kind,
        "header": str(gen_dir / f"{scene_name}.h"),
        "fields": list(hdr.fields),
        "has_inverse": hdr.has_inverse,
        "forward": {"ints": list(fwd_layout.ints), "reals": list(fwd_layout.reals)},
        "inverse": {"ints": list(inv_layout.ints), "reals": list(inv_layout.reals)},
        "chunks": chunks,
    }, indent=1))
    return elf0


def firmware_images(elf) -> List[Path]:
    """Every image of a (possibly chunked) build, from the manifest next to ``elf``."""
    elf = Path(elf).resolve()
    man = _manifest_path(elf)
    if not man.is_file():
        return [elf]
    return [(elf.parent / c["elf"]).resolve() for c in json.loads(man.read_text())["chunks"]]


# ------------------------------------------------------------------------------ run

@dataclass
class AvrRun:
    """Everything one (possibly chunked) firmware run reported."""
    forward: List[Dict[str, float]] = field(default_factory=list)
    inverse: List[Dict[str, float]] = field(default_factory=list)
    overhead_forward: int = 0        # cycles of an empty timed call (subtracted)
    overhead_inverse: int = 0
    isr_cycles: int = 0              # cycles of one Timer1 overflow interrupt (subtracted)
    stack_below_main: int = 0        # peak stack, bytes below main()'s SP (max over chunks)
    stack_below_call: int = 0        # peak stack below the SP at the timed call: the model
                                     # incl. its return address, libm/libgcc, maybe one ISR
    outputs: List[str] = field(default_factory=list)   # raw simavr output per chunk


def _parse_output(output: str, forward: Layout, inverse: Layout) -> AvrRun:
    try:
        u = parse(output, forward, inverse)
    except UartError as exc:
        raise AvrRunError(str(exc), output[-4000:]) from None
    return AvrRun(forward=u.forward, inverse=u.inverse, overhead_forward=u.overhead[0],
                  overhead_inverse=u.overhead[1], isr_cycles=u.overhead[2],
                  stack_below_main=u.stack[0], stack_below_call=u.stack[1], outputs=[output])


def _run_one(elf: Path, forward: Layout, inverse: Layout, timeout: float) -> AvrRun:
    if runner.which("simavr") is None:
        check_toolchain()
    cmd = TARGET.run_command(elf)
    try:
        proc = runner.run(cmd, timeout=timeout, text=False, packages=APT_PACKAGES)
    except runner.Timeout as exc:
        raise AvrRunError(f"simavr timed out after {timeout:.0f} s (firmware hang?): "
                          f"{' '.join(cmd)}", (exc.stdout + exc.stderr)[-4000:]) from None
    out = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise AvrRunError(f"simavr exited with {proc.returncode}: {' '.join(cmd)}", out[-4000:])
    return _parse_output(out, forward, inverse)


def run_images(elfs: Sequence[Path], forward: Layout, inverse: Layout, *,
               timeout: float = 30.0, expect: Optional[Sequence[Tuple[Optional[int], Optional[int]]]] = None
               ) -> AvrRun:
    """Run firmware images in simavr (in parallel) and concatenate what they report, in order.

    ``timeout`` is per image; ``expect`` gives, per image, the number of forward and inverse
    rows it must print (None: not checked).  Overheads are the first image's, stack peaks
    the maximum over the images.
    """
    elfs = [Path(e).resolve() for e in elfs]
    for e in elfs:
        if not e.is_file():
            raise FileNotFoundError(e)

    def one(i: int) -> AvrRun:
        r = _run_one(elfs[i], forward, inverse, timeout)
        if expect is not None:
            for want, got, what in zip(expect[i], (r.forward, r.inverse), ("forward", "inverse")):
                if want is not None and want != len(got):
                    raise AvrRunError(f"{elfs[i].name}: expected {want} {what} rows, got {len(got)}",
                                      r.outputs[0][-4000:])
        return r

    if len(elfs) == 1:
        parts = [one(0)]
    else:
        with concurrent.futures.ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
            parts = list(ex.map(one, range(len(elfs))))
    total = AvrRun(overhead_forward=parts[0].overhead_forward,
                   overhead_inverse=parts[0].overhead_inverse,
                   isr_cycles=parts[0].isr_cycles)
    for p in parts:
        total.forward += p.forward
        total.inverse += p.inverse
        total.outputs += p.outputs
        total.stack_below_main = max(total.stack_below_main, p.stack_below_main)
        total.stack_below_call = max(total.stack_below_call, p.stack_below_call)
    return total


def run_firmware_report(elf, *, fields: Optional[Sequence[str]] = None,
                        timeout: Optional[float] = None) -> AvrRun:
    """Run the firmware image(s) in simavr; return rows plus calibration and stack data.

    The columns of the rows come from the manifest written by build_firmware (the header's
    <NAME>_FIELD_LIST for an actuator); without a manifest ``fields`` names an actuator's
    fields.  ``timeout`` is per image (default 30 s + 0.25 s per input).
    """
    elf = Path(elf).resolve()
    if not elf.is_file():
        raise FileNotFoundError(elf)
    man_path = _manifest_path(elf)
    if man_path.is_file():
        man = json.loads(man_path.read_text())
        chunks = man["chunks"]
        fwd = Layout(tuple(man["forward"]["ints"]), tuple(man["forward"]["reals"]))
        inv = Layout(tuple(man["inverse"]["ints"]), tuple(man["inverse"]["reals"]))
        if fields is not None:
            fwd = Layout(fwd.ints, tuple(fields))
    else:
        if fields is None:
            raise AvrError(f"{man_path} not found: pass fields=")
        chunks = [{"elf": elf.name, "n_forward": None, "n_inverse": None}]
        fwd, inv = Layout(("stage",), tuple(fields)), Layout((), ("p_i",))
    elfs = [(elf.parent / c["elf"]).resolve() for c in chunks]
    n = max((c["n_forward"] or 0) + (c["n_inverse"] or 0) for c in chunks)
    return run_images(elfs, fwd, inv, timeout=timeout if timeout is not None else 30.0 + 0.25 * n,
                      expect=[(c["n_forward"], c["n_inverse"]) for c in chunks])


def run_firmware(elf, *, fields: Optional[Sequence[str]] = None,
                 timeout: Optional[float] = None) -> Tuple[List[dict], List[dict]]:
    """Run in ``simavr -m atmega2560 -f 16000000``; return (forward_rows, inverse_rows).

    forward row: status, stage, one float per field (header order), cycles;
    inverse row: status, p_i, cycles.  A hang (timeout), a crash, a missing 'done' or
    a malformed line raises AvrRunError.
    """
    r = run_firmware_report(elf, fields=fields, timeout=timeout)
    return r.forward, r.inverse


# ------------------------------------------------------------------------ footprint

def _tool(name: str, *args: str) -> str:
    try:
        proc = runner.run([name, *args], timeout=120, packages=APT_PACKAGES)
    except runner.Timeout as exc:
        raise AvrError(str(exc)) from None
    if proc.returncode != 0:
        raise AvrError(f"{name} {' '.join(args)} failed: {proc.stderr.strip()}")
    return proc.stdout


def _sections(obj: Path) -> Dict[str, int]:
    secs: Dict[str, int] = {}
    for line in _tool("avr-size", "-A", str(obj)).splitlines():
        m = re.match(r"^(\.\S+)\s+(\d+)\s+(\d+)\s*$", line)
        if m:
            secs[m.group(1)] = secs.get(m.group(1), 0) + int(m.group(2))
    return secs


def _sec_kind(name: str) -> Optional[str]:
    if name.startswith((".text", ".progmem", ".trampolines", ".vectors", ".init", ".fini")):
        return "flash"
    if name.startswith(".rodata"):
        return "rodata"          # avr-gcc links .rodata into .data: RAM + a flash copy
    if name.startswith(".data"):
        return "data"
    if name.startswith((".bss", ".noinit")):
        return "bss"
    return None


def _nm_symbols(obj: Path) -> List[dict]:
    """Symbols of an object file from ``avr-nm -f sysv -S`` (which names the section)."""
    syms = []
    for line in _tool("avr-nm", "-f", "sysv", "-S", str(obj)).splitlines():
        parts = [x.strip() for x in line.split("|")]
        if len(parts) < 7:
            continue
        name, value, cls, typ, size, _line, section = parts[:7]
        try:
            syms.append({"name": name, "type": cls, "kind": typ, "section": section,
                         "size": int(size, 16) if size else 0,
                         "value": int(value, 16) if value else 0})
        except ValueError:
            continue
    return syms


def _is_ram_section(section: str) -> bool:
    return section == "*COM*" or _sec_kind(section) in ("rodata", "data", "bss")


def _stack_usage(su: Path) -> Dict[str, dict]:
    funcs: Dict[str, dict] = {}
    if not su.is_file():
        return funcs
    for line in su.read_text().splitlines():
        parts = line.split("\t")
        if len(parts) >= 3:
            name = parts[0].rsplit(":", 1)[-1]
            funcs[name] = {"bytes": int(parts[1]), "qualifier": parts[2].strip()}
    return funcs


def _call_graph(obj: Path) -> Tuple[Dict[str, set], Dict[str, set], set]:
    """(internal callees, external callees, functions with indirect calls) per function."""
    dis = _tool("avr-objdump", "-dr", str(obj))
    starts: Dict[Tuple[str, int], str] = {}
    section = ".text"
    for line in dis.splitlines():
        m = re.match(r"^Disassembly of section (\S+):", line)
        if m:
            section = m.group(1)
        m = re.match(r"^([0-9a-f]+) <([^>]+)>:", line)
        if m:
            starts[(section, int(m.group(1), 16))] = m.group(2)
    names = set(starts.values())
    internal: Dict[str, set] = {n: set() for n in names}
    external: Dict[str, set] = {n: set() for n in names}
    indirect: set = set()
    cur = None
    last_insn = ""
    section = ".text"
    for line in dis.splitlines():
        m = re.match(r"^Disassembly of section (\S+):", line)
        if m:
            section = m.group(1)
            continue
        m = re.match(r"^([0-9a-f]+) <([^>]+)>:", line)
        if m:
            cur = m.group(2)
            continue
        if cur is None:
            continue
        m = re.match(r"^\s+[0-9a-f]+:\s+(?:[0-9a-f]{2} )+\s*(\w+)", line)
        if m:
            last_insn = m.group(1)
            if last_insn in ("icall", "eicall", "ijmp", "eijmp"):
                indirect.add(cur)
            continue
        m = re.match(r"^\s+[0-9a-f]+: (R_AVR_\w+)\s+(\S+)", line)
        if not m or last_insn not in ("call", "rcall", "jmp", "rjmp"):
            continue
        target = m.group(2)
        tm = re.match(r"^(.*?)(?:\+0x([0-9a-f]+))?$", target)
        sym, off = tm.group(1), int(tm.group(2) or "0", 16)
        callee = None
        if sym.startswith("."):
            callee = starts.get((sym, off))
            if callee is None:
                continue                       # branch inside a function
        elif sym in names:
            callee = sym if off == 0 else None
            if callee is None:
                continue
        else:
            external[cur].add(sym)
            continue
        if callee == cur and last_insn in ("jmp", "rjmp"):
            continue
        internal[cur].add(callee)
    return internal, external, indirect


def _chain(func: str, su: Dict[str, dict], internal: Dict[str, set],
           stack: Tuple[str, ...] = ()) -> Optional[int]:
    """Worst stack along internal call chains from func (.su values include the 3-byte
    return address on AVR).  None if recursion or unknown usage."""
    if func in stack or func not in su:
        return None
    best = 0
    for callee in internal.get(func, ()):
        c = _chain(callee, su, internal, stack + (func,))
        if c is None:
            return None
        best = max(best, c)
    return su[func]["bytes"] + best


def model_footprint(scene_name: str, gen_dir, out_dir) -> dict:
    """Size of the model object alone (<scene>_model.o, built from the generated .c).

    Keys: flash_bytes (code + constants + .data initialisers), ram_bytes (static RAM:
    .data + .rodata + .bss + common; avr-gcc keeps .rodata in RAM), text/data/bss/rodata,
    sections, ram_symbols (objects occupying RAM), undefined_symbols, uses_malloc,
    malloc_symbols, stack_functions ({func: bytes}, from -fstack-usage), stack_max_bytes,
    stack_max_function, stack_dynamic (functions whose usage is not static),
    stack_forward_chain_bytes / stack_inverse_chain_bytes (worst chain inside the model
    object, return address included, excluding libgcc/libm callees, None if unknown),
    chain_external_callees, indirect_calls.
    """
    check_toolchain()
    gen_dir = Path(gen_dir).resolve()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_scene(scene_name, gen_dir)
    obj, _ = _ensure_model_object(scene_name, gen_dir, out_dir)

    secs = _sections(obj)
    kinds: Dict[str, int] = {"flash": 0, "rodata": 0, "data": 0, "bss": 0}
    for name, size in secs.items():
        k = _sec_kind(name)
        if k:
            kinds[k] += size
    syms = _nm_symbols(obj)
    common = sum(x["size"] for x in syms if x["section"] == "*COM*")
    ram_symbols = [{"name": x["name"], "type": x["type"], "size": x["size"],
                    "section": x["section"]}
                   for x in syms if _is_ram_section(x["section"]) and x["kind"] != "SECTION"
                   and x["type"] not in ("a", "U")]
    # RAM bytes not covered by any symbol (string literals in .rodata.str*, anonymous
    # constant pools) are listed under their section name.
    for name, size in secs.items():
        if size and _is_ram_section(name):
            covered = sum(x["size"] for x in ram_symbols if x["section"] == name)
            if covered < size:
                ram_symbols.append({"name": name, "type": "section", "size": size - covered,
                                    "section": name})
    undefined = sorted(x["name"] for x in syms if x["type"] == "U")
    malloc_syms = sorted(n for n in undefined if n in _MALLOC_NAMES)

    su = _stack_usage(out_dir / f"{scene_name}_model.su")
    internal, external, indirect = _call_graph(obj)
    max_fn = max(su, key=lambda f: su[f]["bytes"]) if su else None

    def chain_externals(func: str, seen=None) -> set:
        seen = set() if seen is None else seen
        if func in seen:
            return set()
        seen.add(func)
        ext = set(external.get(func, ()))
        for c in internal.get(func, ()):
            ext |= chain_externals(c, seen)
        return ext

    fwd, inv = f"{scene_name}_forward", f"{scene_name}_inverse"
    text = kinds["flash"]
    return {
        "object": str(obj),
        "flash_bytes": text + kinds["rodata"] + kinds["data"],
        "ram_bytes": kinds["data"] + kinds["rodata"] + kinds["bss"] + common,
        "text": text,
        "rodata": kinds["rodata"],
        "data": kinds["data"],
        "bss": kinds["bss"] + common,
        "sections": secs,
        "ram_symbols": ram_symbols,
        "undefined_symbols": undefined,
        "uses_malloc": bool(malloc_syms),
        "malloc_symbols": malloc_syms,
        "stack_functions": {f: v["bytes"] for f, v in su.items()},
        "stack_max_bytes": su[max_fn]["bytes"] if max_fn else 0,
        "stack_max_function": max_fn,
        "stack_dynamic": sorted(f for f, v in su.items() if v["qualifier"] != "static"),
        "stack_forward_chain_bytes": _chain(fwd, su, internal) if fwd in su else None,
        "stack_inverse_chain_bytes": _chain(inv, su, internal) if inv in su else None,
        "chain_external_callees": sorted(chain_externals(fwd) | (chain_externals(inv) if inv in su else set())),
        "indirect_calls": sorted(indirect),
    }


def linked_footprint(scene_name: str, gen_dir, out_dir, elf) -> dict:
    """Flash and static RAM of the model inside a linked image (any flags, LTO included).

    The model's symbols are those the model object built with :data:`TARGET`'s flags defines
    (in ``out_dir/symbols``); in the image a symbol counts if its name, up to a suffix that
    LTO or cloning adds (``.lto_priv.0``, ``.constprop.0``, ``.isra.0``), is one of them.
    ``flash_bytes``: code and PROGMEM (``T``/``t``), plus initialised data (``D``/``d``, whose
    initialisers are in flash); ``ram_bytes``: ``D``/``d`` and ``B``/``b``.  Code inlined into
    another model function is counted there; bytes without a symbol (a literal pool) are not
    counted: with :data:`TARGET`'s flags this gives :func:`model_footprint`'s figures for the
    shipped scenes (tests/test_library.py, docs/avr.md).
    """
    gen_dir, out_dir = Path(gen_dir).resolve(), Path(out_dir).resolve()
    (out_dir / "symbols").mkdir(parents=True, exist_ok=True)
    obj, _ = _ensure_model_object(scene_name, gen_dir, out_dir / "symbols", TARGET)
    own = {x["name"].split(".")[0] for x in _nm_symbols(obj) if x["type"] not in ("U", "a")
           and x["kind"] != "SECTION" and x["size"] > 0}
    flash = ram = 0
    symbols = []
    malloc = []
    for line in _tool("avr-nm", "-S", "--defined-only", str(Path(elf).resolve())).splitlines():
        parts = line.split()
        if len(parts) != 4:
            continue
        _addr, size, typ, name = parts
        if name in _MALLOC_NAMES:
            malloc.append(name)
        if name.split(".")[0] not in own:
            continue
        n = int(size, 16)
        symbols.append({"name": name, "type": typ, "size": n})
        if typ in "Tt":
            flash += n
        elif typ in "DdRr":
            flash += n
            ram += n
        elif typ in "Bb":
            ram += n
    return {
        "elf": str(elf), "flash_bytes": flash, "ram_bytes": ram, "symbols": symbols,
        "ram_symbols": [x for x in symbols if x["type"] not in "Tt"],
        "uses_malloc": bool(malloc), "malloc_symbols": sorted(set(malloc)), "undefined_symbols": [],
        "stack_dynamic": [], "stack_forward_chain_bytes": None, "stack_inverse_chain_bytes": None,
    }
