"""Writing a build's files: atomically, a pair at a time.

Every file of a build (``<name>.h``, ``<name>.c``, the manifest ``<name>.json``) is first written in full to a temporary in
the output folder itself (``tempfile.mkstemp(dir=out)``, so the rename stays on one file
system) and fsynced; only then are they renamed over the old ones (``os.replace``).  Should
anything fail (a full disk, a read-only folder, a name taken by a folder, an interrupt), the
temporaries are removed and the previous files are left byte-identical: a rename that fails
after another succeeded is undone from a hard link to the old file made beforehand.
"""
from __future__ import annotations

import errno
import os
import secrets
import tempfile
from pathlib import Path
from typing import Iterable

from mpam_codegen.emit.actuator import files

_TMP_PREFIX = ".mpam_codegen."


def umask() -> int:
    """The process's umask (read without changing it for longer than the call)."""
    old = os.umask(0o022)
    os.umask(old)
    return old


def _hard_link(path: Path) -> Path | None:
    """A second name for ``path`` in its folder (to restore it from), or None where links fail."""
    for _ in range(100):
        bak = path.with_name(f"{_TMP_PREFIX}{path.name}.{secrets.token_hex(6)}.old")
        try:
            os.link(path, bak, follow_symlinks=False)
            return bak
        except FileExistsError:
            continue
        except OSError:
            return None
    return None


def _error(exc: OSError, path: Path) -> OSError:
    """The same error, naming ``path`` (the file the user asked for, not a temporary)."""
    return OSError(exc.errno, exc.strerror or str(exc), str(path))


def output_folder(out_dir: Path) -> Path:
    """``out_dir``, created if missing, and proven writable by creating (and removing) a file in it.

    Raises OSError naming ``out_dir`` (its ``strerror`` says why) before any build work is done.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OSError(errno.ENOTDIR, "is not a folder (a file of that name exists)", str(out_dir))
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except FileExistsError:  # a parent is a file
        raise OSError(errno.ENOTDIR, "cannot be created (a part of the path is a file)", str(out_dir)) from None
    except OSError as exc:
        raise OSError(exc.errno, f"cannot be created ({exc.strerror})", str(out_dir)) from None
    try:
        fd, probe = tempfile.mkstemp(dir=out_dir, prefix=_TMP_PREFIX, suffix=".probe")
    except OSError as exc:
        raise OSError(exc.errno, f"cannot be written ({exc.strerror})", str(out_dir)) from None
    os.close(fd)
    os.unlink(probe)
    return out_dir


def write_files(out_dir: Path, files: Iterable[tuple[str, str]]) -> list[Path]:
    """Write ``(file name, text)`` pairs into ``out_dir`` all or nothing; the paths written."""
    out_dir = output_folder(out_dir)
    files = list(files)
    mode = 0o666 & ~umask()
    tmps: list[tuple[Path, Path]] = []      # (temporary, destination)
    backups: list[tuple[Path, Path]] = []   # (hard link to the old file, destination)
    done: list[Path] = []                   # destinations already renamed over
    existed: dict[Path, bool] = {}
    try:
        for name, text in files:
            dst = out_dir / name
            try:
                fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=f"{_TMP_PREFIX}{name}.", suffix=".tmp")
            except OSError as exc:
                raise _error(exc, dst) from None
            tmps.append((Path(tmp), dst))
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(text.encode("utf-8"))
                    f.flush()
                    os.fsync(f.fileno())
                os.chmod(tmp, mode)  # mkstemp makes 0600; a plain write would give 0666 & ~umask
            except OSError as exc:
                raise _error(exc, dst) from None
        existed.update((dst, os.path.lexists(dst)) for _, dst in tmps)
        if len(files) > 1:
            for _, dst in tmps:
                if existed[dst] and not os.path.isdir(dst):
                    bak = _hard_link(dst)
                    if bak is not None:  # None: no hard links here, the old file cannot be restored
                        backups.append((bak, dst))
        for tmp, dst in tmps:
            try:
                os.replace(tmp, dst)
            except OSError as exc:
                raise _error(exc, dst) from None
            done.append(dst)
    except BaseException:
        restore = {dst: bak for bak, dst in backups}
        for dst in done:  # undo the renames that went through before the one that failed
            try:
                if dst in restore:
                    os.replace(restore.pop(dst), dst)
                elif not existed[dst]:
                    os.unlink(dst)
            except OSError:
                pass
        for p in [t for t, _ in tmps] + list(restore.values()):
            try:
                os.unlink(p)
            except OSError:
                pass
        raise
    for bak, _ in backups:
        try:
            os.unlink(bak)
        except OSError:
            pass
    fsync_dir(out_dir)  # the renames themselves durable
    return [dst for _, dst in tmps]


def fsync_dir(folder: Path) -> None:
    """Make the renames in ``folder`` durable (best effort: some file systems refuse)."""
    try:
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def write_pair(em, out_dir: Path) -> list[Path]:
    """An emitted scene's ``<name>.h``, ``<name>.c`` and its manifest ``<name>.json`` (actuator or effector),
    atomically: all or none."""
    return write_files(out_dir, files(em))


__all__ = ["output_folder", "write_files", "write_pair", "fsync_dir", "umask"]
