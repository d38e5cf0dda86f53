"""``build --scene S --arduino DIR``: one actuator scene as an Arduino / PlatformIO / CMake library folder.

The scene is built as ``build`` builds it (tier choice, measured error, the same cache), then
the library's files (:func:`mpam_codegen.emit.library.files`) are written as a unit: into a
staging folder beside ``DIR`` (each file written and fsynced by :func:`.files.write_files`),
which then replaces ``DIR`` by renames.  A failed export leaves a previous ``DIR`` as it was.
``DIR`` must be new, empty, or a library this command wrote before (its ``library.properties``
starts with :data:`mpam_codegen.emit.library.MARKER`); it is replaced as a whole, so files
added to it by hand are gone.

Only single-actuator scenes for the ATmega2560 (``real = "float"``) are exported: an
end-effector has another C contract and demo, and a double scene runs on the host only.
"""
from __future__ import annotations

import errno
import os
import secrets
import shutil
import sys
import tempfile
from pathlib import Path

from mpam_codegen.emit import library
from mpam_codegen.emit.actuator import files as actuator_files
from mpam_codegen.pipeline import actuator
from mpam_codegen.pipeline.files import fsync_dir, output_folder, umask, write_files
from mpam_codegen.spec import EffectorScene, SceneError, load

_TMP = ".mpam_codegen."


def exportable(scene) -> str | None:
    """None if ``scene`` can be exported as a library, else why not (one line)."""
    if isinstance(scene, EffectorScene):
        return (f"scene {scene.name} is an end-effector (three actuators, another C contract): --arduino "
                "exports single-actuator scenes; export each of its actuators as a scene of its own")
    if scene.target.mcu != "atmega2560":
        return (f"scene {scene.name} has [target] mcu = {scene.target.mcu!r} (real = {scene.target.real!r}): "
                "--arduino exports scenes for the atmega2560 (real = \"float\": avr-gcc's double is 32 bits)")
    return None


def _is_ours(folder: Path) -> bool:
    props = folder / "library.properties"
    try:
        with open(props, encoding="utf-8", errors="replace") as f:
            return f.readline().startswith(library.MARKER)
    except OSError:
        return False


def _destination(lib_dir: Path) -> Path:
    """``lib_dir`` (symlinks resolved), refused with an OSError naming it unless new, empty or ours."""
    lib_dir = Path(os.path.abspath(lib_dir))
    if lib_dir.is_symlink():
        lib_dir = lib_dir.resolve()
    if lib_dir.exists():
        if not lib_dir.is_dir():
            raise OSError(errno.ENOTDIR, "is not a folder (a file of that name exists)", str(lib_dir))
        if any(lib_dir.iterdir()) and not _is_ours(lib_dir):
            raise OSError(errno.EEXIST, "is a folder that is not a library exported by mpam_codegen (no "
                          "library.properties written by it): give a new or empty folder, "
                          "e.g. ~/Arduino/libraries/<name>", str(lib_dir))
    return lib_dir


def write_tree(lib_dir: Path, files: list[tuple[str, str]]) -> Path:
    """Write ``(relative path, text)`` pairs as the folder ``lib_dir``, replacing it as a unit."""
    lib_dir = _destination(lib_dir)
    parent = output_folder(lib_dir.parent)
    stage = Path(tempfile.mkdtemp(dir=parent, prefix=f"{_TMP}{lib_dir.name}.", suffix=".new"))
    old = None
    try:
        groups: dict[str, list[tuple[str, str]]] = {}
        for rel, text in files:
            sub, _, fname = rel.rpartition("/")
            groups.setdefault(sub, []).append((fname, text))
        for sub, items in groups.items():
            write_files(stage / sub if sub else stage, items)
        mode = 0o777 & ~umask()
        for d in [stage, *(p for p in stage.rglob("*") if p.is_dir())]:
            os.chmod(d, mode)
        if lib_dir.exists():
            old = parent / f"{_TMP}{lib_dir.name}.{secrets.token_hex(6)}.old"
            os.rename(lib_dir, old)
        try:
            os.rename(stage, lib_dir)
        except OSError as exc:
            if old is not None:
                os.rename(old, lib_dir)
                old = None
            raise OSError(exc.errno, exc.strerror or str(exc), str(lib_dir)) from None
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    fsync_dir(parent)
    return lib_dir


def stale_files(lib_dir: Path, files: list[tuple[str, str]]) -> list[str]:
    """The files of ``lib_dir`` that differ from ``files`` (missing, changed, or not the library's)."""
    lib_dir = Path(lib_dir)
    want = {rel: text.encode("utf-8") for rel, text in files}
    bad = [str(lib_dir / rel) for rel, data in want.items()
           if not (lib_dir / rel).is_file() or (lib_dir / rel).read_bytes() != data]
    if lib_dir.is_dir():
        bad += [str(p) for p in sorted(lib_dir.rglob("*"))
                if p.is_file() and p.relative_to(lib_dir).as_posix() not in want]
    return bad


def export_library(scene, lib_dir: Path, *, out_dir: Path | None = None, check: bool = False,
                   measure: bool = True, log=print):
    """Build ``scene`` and write it as the library folder ``lib_dir`` (and its pair into ``out_dir``, if given).

    ``check``: write nothing; raise SceneError naming every file of ``lib_dir`` that differs from a
    fresh export.  Returns the :class:`~mpam_codegen.emit.actuator.Emitted` scene.
    """
    why = exportable(scene)
    if why is not None:
        raise SceneError(f"{scene.source}: {why}")
    if not check:                                  # refused before any build work
        _destination(lib_dir)
        output_folder(Path(os.path.abspath(lib_dir)).parent)
        if out_dir is not None:
            output_folder(out_dir)
    with tempfile.TemporaryDirectory(prefix="mpam_library_") as tmp:
        em = actuator.build_scene(scene, Path(tmp) if (out_dir is None or check) else Path(out_dir),
                                  measure=measure, log=log)
    files = library.files(em)
    if check:
        stale = stale_files(lib_dir, files)
        if out_dir is not None:
            stale += [str(Path(out_dir) / f) for f, text in actuator_files(em)
                      if not (Path(out_dir) / f).is_file() or (Path(out_dir) / f).read_bytes() != text.encode()]
        if stale:
            raise SceneError(f"{', '.join(stale)}: stale, missing or not the library's; refresh with "
                             f"`python -m mpam_codegen build --scene {scene.source} --arduino {lib_dir}`")
        log(f"{lib_dir}: up to date")
        return em
    path = write_tree(lib_dir, files)
    log(f"[{scene.name}] library {library.library_version(scene)}: wrote {path} (Arduino library.properties, "
        f"PlatformIO library.json, CMakeLists.txt, src/, examples/{scene.name}_demo/)")
    return em


def build_library(specs, lib_dir: Path, out_dir: Path | None = None, check: bool = False, verbose: bool = True):
    """``build --arduino DIR``: exactly one scene, exported as the library folder ``lib_dir``."""
    log = (lambda s: print(s, file=sys.stderr, flush=True)) if verbose else (lambda s: None)
    specs = list(specs or ())
    if len(specs) != 1:
        raise SceneError(f"--arduino DIR takes exactly one --scene (a library holds one actuator), got "
                         f"{len(specs) or 'none'}")
    return export_library(load(specs[0]), Path(lib_dir), out_dir=out_dir, check=check, log=log)


__all__ = ["exportable", "write_tree", "stale_files", "export_library", "build_library"]
