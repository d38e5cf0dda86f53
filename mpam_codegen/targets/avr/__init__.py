"""Build and run a generated float scene on a simulated ATmega2560 (avr-gcc + simavr).

Standard library + numpy only; deliberately independent of the rest of the package.

Typical use::

    elf = build_firmware("my_scene", "generated", "build/avr", p_values, dl_values)
    forward_rows, inverse_rows = run_firmware(elf)
    fp = model_footprint("my_scene", "generated", "build/avr")

The firmware is ``mpam_codegen/targets/avr/harness.c`` (see its header for the UART protocol),
built with ``mpam_codegen/targets/avr/Makefile``.  Inputs are written as IEEE-754 float32 bit
patterns into ``inputs.h`` (PROGMEM tables); outputs come back as bit patterns too, so
values are exact.  Long input lists are split into several firmware images ("chunks"),
built and run transparently; ``build_firmware`` returns the first image and records the
others in a JSON manifest next to it (``harness_<scene>.json``).
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import re
import shutil
import struct
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "AvrError",
    "AvrToolchainMissing",
    "AvrBuildError",
    "AvrRunError",
    "AvrRun",
    "check_toolchain",
    "parse_scene_header",
    "build_firmware",
    "run_firmware",
    "run_firmware_report",
    "model_footprint",
    "SIMAVR_MCU",
    "F_CPU",
    "DEFAULT_CHUNK_SIZE",
]

SIMAVR_MCU = "atmega2560"
F_CPU = 16_000_000
DEFAULT_CHUNK_SIZE = 256          # inputs per firmware image
MAX_CHUNK_SIZE = 4096             # PROGMEM tables must stay well inside the low 64 KiB
APT_PACKAGES = "gcc-avr avr-libc simavr"
REQUIRED_TOOLS = ("avr-gcc", "avr-size", "avr-nm", "avr-objdump", "simavr", "make")

KIND_FORWARD = 0
KIND_INVERSE = 1

_MALLOC_NAMES = ("malloc", "free", "calloc", "realloc")


# --------------------------------------------------------------------------- errors

class AvrError(RuntimeError):
    """Base class of the errors raised by this module."""


class AvrToolchainMissing(AvrError):
    """avr-gcc / avr-libc / simavr (or avr-size, avr-nm, make) are not installed."""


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
    """Directory holding harness.c and the Makefile (override: MPAM_AVR_HARNESS_DIR)."""
    env = os.environ.get("MPAM_AVR_HARNESS_DIR")
    if env:
        return Path(env).resolve()
    return Path(__file__).resolve().parent


def check_toolchain() -> Dict[str, str]:
    """Return {tool: path}; raise AvrToolchainMissing naming the Debian packages."""
    found = {t: shutil.which(t) for t in REQUIRED_TOOLS}
    missing = [t for t, p in found.items() if p is None]
    if missing:
        pkgs = APT_PACKAGES + (" make" if "make" in missing else "")
        raise AvrToolchainMissing(
            "AVR toolchain missing: " + ", ".join(missing) + " not found on PATH. "
            f"Install the Debian packages: apt-get install {pkgs}"
        )
    # avr-libc is a separate package from gcc-avr: check that its headers are there.
    probe = subprocess.run(
        [found["avr-gcc"], f"-mmcu={SIMAVR_MCU}", "-E", "-x", "c", "-o", os.devnull, "-"],
        input="#include <avr/io.h>\n#include <avr/pgmspace.h>\n",
        capture_output=True, text=True,
    )
    if probe.returncode != 0:
        raise AvrToolchainMissing(
            "AVR toolchain incomplete: avr-gcc cannot find the avr-libc headers "
            f"({probe.stderr.strip()}). Install the Debian packages: "
            f"apt-get install {APT_PACKAGES}"
        )
    hd = harness_dir()
    if not (hd / "harness.c").is_file() or not (hd / "Makefile").is_file():
        raise AvrError(f"AVR harness sources not found in {hd}")
    return {t: str(p) for t, p in found.items()}


# --------------------------------------------------------------------------- header

@dataclass(frozen=True)
class SceneHeader:
    name: str
    fields: Tuple[str, ...]
    has_inverse: bool
    real: Optional[str]


def _header_text(path: Path) -> str:
    text = path.read_text()
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)     # block comments
    text = re.sub(r"//[^\n]*", " ", text)                    # line comments
    return text.replace("\\\n", " ")                         # line continuations


def parse_scene_header(header: Path | str, scene_name: Optional[str] = None) -> SceneHeader:
    """Field names (from <NAME>_FIELDS(X)), <NAME>_HAS_INVERSE and the real type."""
    header = Path(header)
    name = scene_name or header.stem
    up = name.upper()
    text = _header_text(header)
    m = re.search(rf"^[ \t]*#[ \t]*define[ \t]+{re.escape(up)}_FIELDS[ \t]*\([ \t]*(\w+)[ \t]*\)(.*)$",
                  text, flags=re.M)
    if not m:
        raise AvrError(f"{header}: no '#define {up}_FIELDS(X) ...' line")
    param, body = m.group(1), m.group(2)
    fields = tuple(re.findall(rf"\b{re.escape(param)}\s*\(\s*(\w+)\s*\)", body))
    if not fields:
        raise AvrError(f"{header}: {up}_FIELDS lists no field")
    m = re.search(rf"^[ \t]*#[ \t]*define[ \t]+{re.escape(up)}_NFIELDS[ \t]+\(?\s*(\d+)", text, flags=re.M)
    if m and int(m.group(1)) != len(fields):
        raise AvrError(f"{header}: {up}_NFIELDS = {m.group(1)} but {up}_FIELDS has {len(fields)}")
    m = re.search(rf"^[ \t]*#[ \t]*define[ \t]+{re.escape(up)}_HAS_INVERSE[ \t]+\(?\s*(\d+)", text, flags=re.M)
    has_inverse = bool(m and int(m.group(1)))
    m = re.search(rf"typedef\s+([\w ]+?)\s+{re.escape(name)}_real\s*;", text)
    return SceneHeader(name, fields, has_inverse, m.group(1) if m else None)


# ---------------------------------------------------------------------------- build

def _float32_bits(values: Iterable[float]) -> np.ndarray:
    arr = np.asarray(list(values) if not isinstance(values, np.ndarray) else values)
    arr = np.atleast_1d(arr).astype(np.float32, copy=False).ravel()
    return arr.view(np.uint32)


def _write_inputs_h(path: Path, scene: str, kinds: Sequence[int], bits: Sequence[int],
                    chunk: int, nchunks: int) -> None:
    n = len(kinds)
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
    lines.append(f"static const uint32_t harness_inputs[{n}] PROGMEM = {{")
    for k, b in zip(kinds, bits):
        v = struct.unpack("<f", struct.pack("<I", int(b)))[0]
        lines.append(f"    0x{int(b):08x}UL,  /* {'i' if k else 'f'} {v!r} */")
    lines.append("};")
    text = "\n".join(lines) + "\n"
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def _make(args: List[str], what: str) -> str:
    cmd = ["make", "--no-print-directory", "-C", str(harness_dir())] + args
    proc = subprocess.run(cmd, capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise AvrBuildError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}", out)
    return out


def _make_vars(scene: str, gen_dir: Path, out: Path, model_out: Path,
               inputs: Optional[Path] = None) -> List[str]:
    v = [f"SCENE={scene}", f"SCENE_UC={scene.upper()}", f"GEN={gen_dir}", f"OUT={out}",
         f"MODEL_OUT={model_out}"]
    if inputs is not None:
        v.append(f"INPUTS={inputs}")
    return v


def _check_scene(scene_name: str, gen_dir: Path) -> SceneHeader:
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", scene_name):
        raise ValueError(f"scene name {scene_name!r} is not a C identifier")
    for ext in (".h", ".c"):
        if not (gen_dir / f"{scene_name}{ext}").is_file():
            raise FileNotFoundError(f"{gen_dir / (scene_name + ext)} not found")
    hdr = parse_scene_header(gen_dir / f"{scene_name}.h", scene_name)
    if hdr.real is not None and hdr.real.strip() not in ("float",):
        raise AvrError(f"scene {scene_name}: {scene_name}_real is {hdr.real!r}; "
                       "only float scenes are built for AVR")
    return hdr


def _model_stamp(scene: str, gen_dir: Path) -> str:
    h = hashlib.sha256()
    h.update(str(gen_dir).encode())
    for p in (gen_dir / f"{scene}.c", gen_dir / f"{scene}.h", harness_dir() / "Makefile"):
        h.update(p.read_bytes())
    return h.hexdigest()


def _ensure_model_object(scene: str, gen_dir: Path, out_dir: Path) -> Tuple[Path, str]:
    """Build (or reuse, if the sources are byte-identical) <scene>_model.o in out_dir."""
    obj = out_dir / f"{scene}_model.o"
    su = out_dir / f"{scene}_model.su"
    stamp = out_dir / f"{scene}_model.stamp"
    want = _model_stamp(scene, gen_dir)
    if not (obj.is_file() and su.is_file() and stamp.is_file() and stamp.read_text() == want):
        for p in (obj, su, stamp):
            p.unlink(missing_ok=True)
    log = _make(_make_vars(scene, gen_dir, out_dir, out_dir) + ["model"],
                f"compiling {scene}.c for {SIMAVR_MCU}")
    stamp.write_text(want)
    return obj, log


def _manifest_path(elf: Path) -> Path:
    return elf.with_suffix(".json")


def build_firmware(scene_name: str, gen_dir, out_dir, forward_inputs: Iterable[float],
                   inverse_inputs: Iterable[float] = (), *,
                   chunk_size: int = DEFAULT_CHUNK_SIZE) -> Path:
    """Write inputs.h and build the harness firmware; return the ELF path.

    Inputs are converted to float32.  The firmware evaluates all forward inputs, then
    all inverse inputs.  More than ``chunk_size`` inputs give several images (the extra
    ones in ``out_dir/chunk_NNN/``), listed in the manifest next to the returned ELF;
    ``run_firmware`` runs them all.  Raises AvrBuildError (with the compiler output).
    """
    check_toolchain()
    gen_dir = Path(gen_dir).resolve()
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    hdr = _check_scene(scene_name, gen_dir)
    if not 1 <= int(chunk_size) <= MAX_CHUNK_SIZE:
        raise ValueError(f"chunk_size must be in 1..{MAX_CHUNK_SIZE}")
    fbits = _float32_bits(forward_inputs)
    ibits = _float32_bits(inverse_inputs)
    if len(ibits) and not hdr.has_inverse:
        raise ValueError(f"scene {scene_name} has {scene_name.upper()}_HAS_INVERSE 0 "
                         "but inverse inputs were given")
    kinds = [KIND_FORWARD] * len(fbits) + [KIND_INVERSE] * len(ibits)
    bits = [int(b) for b in fbits] + [int(b) for b in ibits]
    if not kinds:
        raise ValueError("no inputs given")

    _, model_log = _ensure_model_object(scene_name, gen_dir, out_dir)

    starts = list(range(0, len(kinds), int(chunk_size)))
    chunk_dirs = [out_dir if c == 0 else out_dir / f"chunk_{c:03d}" for c in range(len(starts))]
    elf0 = out_dir / f"harness_{scene_name}.elf"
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
        for stale in (d / f"harness_{scene_name}.o", d / f"harness_{scene_name}.elf"):
            stale.unlink(missing_ok=True)
        return _make(_make_vars(scene_name, gen_dir, d, out_dir, inputs_h) + ["all"],
                     f"building the AVR harness for {scene_name} (chunk {c + 1}/{len(starts)})")

    logs = [build_chunk(0)]
    if len(starts) > 1:
        with concurrent.futures.ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as ex:
            logs += list(ex.map(build_chunk, range(1, len(starts))))

    (out_dir / "build.log").write_text(model_log + "\n" + "\n".join(logs) + "\n")
    chunks = []
    for c, s in enumerate(starts):
        e = min(s + int(chunk_size), len(kinds))
        chunks.append({
            "elf": os.path.relpath(chunk_dirs[c] / f"harness_{scene_name}.elf", out_dir),
            "n_forward": sum(1 for k in kinds[s:e] if k == KIND_FORWARD),
            "n_inverse": sum(1 for k in kinds[s:e] if k == KIND_INVERSE),
        })
    manifest.write_text(json.dumps({
        "scene": scene_name,
        "header": str(gen_dir / f"{scene_name}.h"),
        "fields": list(hdr.fields),
        "has_inverse": hdr.has_inverse,
        "chunks": chunks,
    }, indent=1))
    return elf0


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


_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
# simavr 1.6 prints UART0 bytes via AVR_LOG(LOG_OUTPUT, FONT_GREEN "%s\n" FONT_DEFAULT):
# buffered until '\n' or 256 bytes, control characters (our '\n') shown as '.'.
_GREEN_CHUNK = re.compile(r"\x1b\[32m(.*?)\n\x1b\[0m", re.S)
_LINE = re.compile(r"(?:^|\s)((?:[fiose]\s.*)|done)\s*$")


def _uart_lines(output: str) -> List[str]:
    chunks = _GREEN_CHUNK.findall(output)
    if chunks:
        stream = "".join(chunks).replace("\n", ".")
        raw = stream.split(".")
    else:                      # other simavr builds: plain lines, maybe prefixed
        raw = re.split(r"[\n.]", _ANSI.sub("", output))
    lines = []
    for r in raw:
        m = _LINE.search(_ANSI.sub("", r).strip())
        if m:
            lines.append(m.group(1).strip())
    return lines


def _hex_to_float(h: str) -> float:
    if not re.fullmatch(r"[0-9a-fA-F]{8}", h):
        raise ValueError(f"bad hex32 {h!r}")
    return struct.unpack("<f", struct.pack("<I", int(h, 16)))[0]


def _parse_output(output: str, fields: Sequence[str]) -> AvrRun:
    run = AvrRun(outputs=[output])
    done = False
    for line in _uart_lines(output):
        tok = line.split()
        try:
            if tok[0] == "f":
                if len(tok) != 4 + len(fields):
                    raise ValueError(f"expected {4 + len(fields)} tokens")
                row: Dict[str, float] = {"status": int(tok[1]), "stage": int(tok[2])}
                for name, h in zip(fields, tok[3:3 + len(fields)]):
                    row[name] = _hex_to_float(h)
                row["cycles"] = int(tok[-1])
                run.forward.append(row)
            elif tok[0] == "i":
                if len(tok) != 4:
                    raise ValueError("expected 4 tokens")
                run.inverse.append({"status": int(tok[1]), "p_i": _hex_to_float(tok[2]),
                                    "cycles": int(tok[3])})
            elif tok[0] == "o":
                run.overhead_forward, run.overhead_inverse, run.isr_cycles = map(int, tok[1:4])
            elif tok[0] == "s":
                run.stack_below_main, run.stack_below_call = map(int, tok[1:3])
            elif tok[0] == "e":
                raise AvrRunError(f"firmware error: {line}", output)
            elif tok[0] == "done":
                done = True
        except (ValueError, IndexError) as exc:
            raise AvrRunError(f"cannot parse UART line {line!r}: {exc}", output) from None
    if not done:
        raise AvrRunError("firmware did not print 'done' (crash or early exit)", output)
    return run


def _run_one(elf: Path, fields: Sequence[str], timeout: float) -> AvrRun:
    simavr = shutil.which("simavr")
    if simavr is None:
        check_toolchain()
    cmd = [simavr, "-m", SIMAVR_MCU, "-f", str(F_CPU), str(elf)]
    try:
        proc = subprocess.run(cmd, capture_output=True, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = ((exc.stdout or b"") + (exc.stderr or b"")).decode("latin-1")
        raise AvrRunError(f"simavr timed out after {timeout:.0f} s (firmware hang?): "
                          f"{' '.join(cmd)}", out[-4000:]) from None
    out = (proc.stdout + proc.stderr).decode("latin-1")
    if proc.returncode != 0:
        raise AvrRunError(f"simavr exited with {proc.returncode}: {' '.join(cmd)}", out[-4000:])
    return _parse_output(out, fields)


def run_firmware_report(elf, *, fields: Optional[Sequence[str]] = None,
                        timeout: Optional[float] = None) -> AvrRun:
    """Run the firmware image(s) in simavr; return rows plus calibration and stack data.

    ``fields`` defaults to the manifest written by build_firmware (from the header's
    <NAME>_FIELDS).  ``timeout`` is per image (default 30 s + 0.25 s per input).
    """
    elf = Path(elf).resolve()
    if not elf.is_file():
        raise FileNotFoundError(elf)
    man_path = _manifest_path(elf)
    if man_path.is_file():
        man = json.loads(man_path.read_text())
        chunks = man["chunks"]
        if fields is None:
            fields = man["fields"]
    else:
        if fields is None:
            raise AvrError(f"{man_path} not found: pass fields=")
        chunks = [{"elf": elf.name, "n_forward": None, "n_inverse": None}]
    elfs = [(elf.parent / c["elf"]).resolve() for c in chunks]

    def one(i: int) -> AvrRun:
        n = (chunks[i]["n_forward"] or 0) + (chunks[i]["n_inverse"] or 0)
        r = _run_one(elfs[i], fields, timeout if timeout is not None else 30.0 + 0.25 * n)
        for key, got in (("n_forward", r.forward), ("n_inverse", r.inverse)):
            want = chunks[i][key]
            if want is not None and want != len(got):
                raise AvrRunError(f"{elfs[i].name}: expected {want} {key[2:]} rows, got {len(got)}",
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
    proc = subprocess.run([name, *args], capture_output=True, text=True)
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
