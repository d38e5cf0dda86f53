"""The ATmega2560 driver of q15 builds (docs/q15.md): ``targets/avr/harness_q15.c`` in simavr.

The harness walks a range of codes (and of raw dl for the inverse) itself, so an exhaustive run
needs no input tables: :func:`run_codes` splits the 65,536 codes into a few images, built and
run in parallel, and returns every output and every call's exact cycle count.
"""
from __future__ import annotations

import concurrent.futures
import os
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from mpam_codegen.spec import contract
from mpam_codegen.targets.avr import (TARGET, AvrError, AvrRun, Layout, _cc, _check_scene, _ensure_model_object,
                                      check_toolchain, run_images)

HARNESS = "harness_q15.c"
CODES = 65536


def _layouts(fields: Sequence[str]) -> Tuple[Layout, Layout]:
    return Layout(("stage", *fields), ()), Layout(("code",), ())


def build_q15_image(scene_name: str, gen_dir, out_dir, codes: Tuple[int, int],
                    inverse: Optional[Tuple[int, int]] = None, tag: str = "") -> Path:
    """One firmware image: forward at every code of ``codes`` (first, last), inverse at every raw dl
    of ``inverse`` (lo, hi); returns its ELF."""
    check_toolchain()
    gen_dir, out_dir = Path(gen_dir).resolve(), Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_scene(scene_name, gen_dir)
    m = contract.read_manifest(gen_dir, scene_name)
    if m.get("real") != "q15":
        raise AvrError(f"scene {scene_name!r} is not a q15 build (real = {m.get('real')!r})")
    first, last = (int(x) for x in codes)
    if not 0 <= first <= last <= CODES - 1:
        raise ValueError(f"codes {codes} outside 0..65535")
    ilo, ihi = (1, 0) if inverse is None else (int(inverse[0]), int(inverse[1]))
    if inverse is not None and not (m.get("inverse") and -32768 <= ilo <= ihi <= 32767):
        raise ValueError(f"inverse range {inverse} (scene {scene_name} has inverse = {m.get('inverse')})")
    _, model_log = _ensure_model_object(scene_name, gen_dir, out_dir)
    stem = f"harness_q15_{scene_name}{tag}"
    obj, elf = out_dir / f"{stem}.o", out_dir / f"{stem}.elf"
    for p in (obj, elf):
        p.unlink(missing_ok=True)
    what = f"building the AVR q15 harness for {scene_name} (codes {first}..{last})"
    _cc([*TARGET.flags(), f"-DSCENE={scene_name}", f"-DSCENE_UC={scene_name.upper()}", f"-I{gen_dir}",
         f"-DQ15_FIRST={first}UL", f"-DQ15_LAST={last}UL", f"-DQ15_IFIRST={ilo}L", f"-DQ15_ILAST={ihi}L",
         "-c", str(TARGET.folder / HARNESS), "-o", str(obj)], what)
    _cc([*TARGET.ldflags, str(obj), str(out_dir / f"{scene_name}_model.o"), "-o", str(elf), *TARGET.ldlibs], what)
    return elf


def run_codes(scene_name: str, gen_dir, out_dir, codes: Tuple[int, int] = (0, CODES - 1),
              inverse: Optional[Tuple[int, int]] = None, images: int = 2,
              timeout: float = 300.0) -> Tuple[Dict[str, np.ndarray], Optional[Dict[str, np.ndarray]], AvrRun]:
    """Forward at every code of ``codes`` (and inverse at every raw dl of ``inverse``) in simavr.

    Returns (forward, inverse, run): forward ``{"code", "status", "stage", <field>..., "cycles"}``,
    inverse ``{"dl", "status", "code", "cycles"}`` (None without ``inverse``), as int64 arrays;
    ``run`` the raw :class:`AvrRun` (calibration, stack).  The inputs are split into ``images``
    firmware images, built and run in parallel.
    """
    fields = list(contract.read_manifest(gen_dir, scene_name)["fields"])
    first, last = codes
    cuts = np.linspace(first, last + 1, images + 1).astype(int)
    fparts = [(int(cuts[k]), int(cuts[k + 1]) - 1) for k in range(images) if cuts[k + 1] > cuts[k]]
    iparts: List[Optional[Tuple[int, int]]] = [None] * len(fparts)
    if inverse is not None:
        ic = np.linspace(inverse[0], inverse[1] + 1, len(fparts) + 1).astype(int)
        iparts = [(int(ic[k]), int(ic[k + 1]) - 1) if ic[k + 1] > ic[k] else None for k in range(len(fparts))]
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    _ensure_model_object(scene_name, Path(gen_dir).resolve(), out_dir)  # shared by the images, built once
    with concurrent.futures.ThreadPoolExecutor(max_workers=min(len(fparts), os.cpu_count() or 1)) as ex:
        elfs = list(ex.map(lambda k: build_q15_image(scene_name, gen_dir, out_dir, fparts[k], iparts[k], f"_{k}"),
                           range(len(fparts))))
    fwd, inv = _layouts(fields)
    expect = [(b - a + 1, (ip[1] - ip[0] + 1) if ip else 0) for (a, b), ip in zip(fparts, iparts)]
    run = run_images(elfs, fwd, inv, timeout=timeout, expect=expect)
    f = {"code": np.arange(first, last + 1, dtype=np.int64)}
    for k in ("status", "stage", *fields, "cycles"):
        f[k] = np.array([r[k] for r in run.forward], np.int64)
    i = None
    if inverse is not None:
        i = {"dl": np.arange(inverse[0], inverse[1] + 1, dtype=np.int64)}
        for k in ("status", "code", "cycles"):
            i[k] = np.array([r[k] for r in run.inverse], np.int64)
    return f, i, run
