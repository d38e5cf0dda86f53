"""``build``: every scene kind through its pipeline (actuator, effector), and ``build --check``."""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from mpam_codegen.emit.actuator import Emitted, emit_scene, write  # noqa: F401  (re-exported)
from mpam_codegen.pipeline import actuator
from mpam_codegen.pipeline.effector import build_effector
from mpam_codegen.pipeline.files import output_folder
from mpam_codegen.spec import EffectorScene, SceneError, load


def build_scene(scene, out_dir: Path, measure: bool = True, log=print):
    """Build one scene of any kind into ``out_dir``."""
    if isinstance(scene, EffectorScene):
        return build_effector(scene, out_dir, measure_errors=measure, log=log)
    return actuator.build_scene(scene, out_dir, measure=measure, log=log)


def build_scenes(specs, out_dir: Path, check: bool = False, verbose: bool = True) -> list[Emitted]:
    """Build every scene into ``out_dir``, each pair written atomically (pipeline/files.py): a scene
    whose build fails leaves its previous pair byte-identical.  ``check``: write nothing, raise
    SceneError naming every file that differs from a fresh build."""
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if verbose else (lambda s: None)
    scenes = [load(s) for s in specs]
    if not check:
        # refused before any build work: --out that is a file, a folder that cannot be created or written
        output_folder(out_dir)
        return [build_scene(sc, out_dir, log=log) for sc in scenes]
    with tempfile.TemporaryDirectory(prefix="mpam_check_") as tmp:
        fresh = Path(tmp)
        res = [build_scene(sc, fresh, log=log) for sc in scenes]
        stale = []
        for sc in scenes:
            for suffix in (".h", ".c", ".json"):
                a, b = fresh / f"{sc.name}{suffix}", out_dir / f"{sc.name}{suffix}"
                if not b.exists() or a.read_bytes() != b.read_bytes():
                    stale.append(str(b))
        if stale:
            raise SceneError(f"{', '.join(stale)}: stale or missing; refresh with `python -m mpam_codegen build`"
                             + (f" --out {out_dir}" if str(out_dir) != "generated" else ""))
        log(f"{out_dir}: up to date")
        return res


