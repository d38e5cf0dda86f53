"""The host driver of q15 builds (docs/q15.md): ``targets/host/harness_q15.c`` against a generated scene.

Standard library + numpy, and the host target's description and runner.  The harness reads
``F`` (every code) and ``I lo hi`` (every raw dl in a range) so an exhaustive run is one
process with a few bytes of input; outputs are decimal integers, exact.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, Sequence

import numpy as np

from mpam_codegen.spec import contract
from mpam_codegen.targets.host import DEFAULT_TIMEOUT, TARGET, HarnessError, _compile, _sources, run_lines

HARNESS = "harness_q15.c"
CODES = 65536


def build_harness_q15(scene_name: str, gen_dir: Path, out_dir: Path, sanitize: bool = False, *,
                      timeout: float = DEFAULT_TIMEOUT) -> Path:
    """Compile ``harness_q15.c`` against ``gen_dir/<scene_name>.{h,c}`` (the host target's strict flags;
    ``sanitize``: ASan + UBSan, every signed overflow and shift an error); return the executable."""
    header, source = _sources(scene_name, gen_dir)
    m = contract.read_manifest(gen_dir, scene_name)
    if m.get("real") != "q15":
        raise HarnessError(f"scene {scene_name!r} is not a q15 build (real = {m.get('real')!r})")
    exe = Path(out_dir).resolve() / f"harness_q15_{scene_name}{'_san' if sanitize else ''}"
    _compile(scene_name, header, source, TARGET.folder / HARNESS, exe, sanitize=sanitize, defines=(),
             timeout=timeout, what=f"building the host q15 harness for scene {scene_name!r}")
    names = run_lines(exe, "n\n", timeout=timeout)
    if names != ["n " + " ".join(m["fields"])]:
        raise HarnessError(f"{exe}: field names {names!r} differ from the manifest's {m['fields']}")
    return exe


def _rows(lines: Sequence[str], tag: str, width: int, exe: Path) -> np.ndarray:
    out = np.empty((len(lines), width), np.int64)
    for n, line in enumerate(lines):
        tok = line.split()
        if len(tok) != width + 1 or tok[0] != tag:
            raise HarnessError(f"{exe}: expected '{tag}' and {width} integers, got {line!r}")
        try:
            out[n] = [int(x) for x in tok[1:]]
        except ValueError:
            raise HarnessError(f"{exe}: a non-integer in {line!r}") from None
    return out


def run_all_codes(exe: Path, fields: Sequence[str], *, timeout: float = DEFAULT_TIMEOUT) -> Dict[str, np.ndarray]:
    """``<name>_forward`` at every code 0..65535: ``{"status", "stage", <field>...}`` as int64 arrays."""
    lines = run_lines(exe, "F\n", timeout=timeout)
    if len(lines) != CODES:
        raise HarnessError(f"{exe}: {len(lines)} lines for {CODES} codes")
    a = _rows(lines, "f", 2 + len(fields), exe)
    out = {"status": a[:, 0], "stage": a[:, 1]}
    out.update({k: a[:, 2 + j] for j, k in enumerate(fields)})
    return out


def run_forward_codes(exe: Path, codes: Sequence[int], fields: Sequence[str], *,
                      timeout: float = DEFAULT_TIMEOUT) -> Dict[str, np.ndarray]:
    """``<name>_forward`` at the given codes."""
    codes = [int(c) for c in codes]
    lines = run_lines(exe, "".join(f"f {c}\n" for c in codes), timeout=timeout)
    if len(lines) != len(codes):
        raise HarnessError(f"{exe}: {len(lines)} lines for {len(codes)} codes")
    a = _rows(lines, "f", 2 + len(fields), exe)
    out = {"status": a[:, 0], "stage": a[:, 1]}
    out.update({k: a[:, 2 + j] for j, k in enumerate(fields)})
    return out


def run_inverse_range(exe: Path, lo: int, hi: int, *, timeout: float = DEFAULT_TIMEOUT) -> Dict[str, np.ndarray]:
    """``<name>_inverse`` at every raw dl lo..hi: ``{"dl", "status", "code"}``."""
    lines = run_lines(exe, f"I {int(lo)} {int(hi)}\n", timeout=timeout)
    if len(lines) != hi - lo + 1:
        raise HarnessError(f"{exe}: {len(lines)} lines for {hi - lo + 1} inputs")
    a = _rows(lines, "i", 2, exe)
    return {"dl": np.arange(lo, hi + 1, dtype=np.int64), "status": a[:, 0], "code": a[:, 1]}
