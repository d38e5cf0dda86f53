"""Scene files: reading a path or a shipped name, and the kind of scene it holds."""
from __future__ import annotations

import os
import stat
import tomllib
from importlib import resources
from pathlib import Path

from .effector import EffectorScene, is_effector_data
from .scene import Scene, SceneError


#: The largest scene file ``load`` reads (bytes); a scene is a few hundred bytes.
MAX_SCENE_BYTES = 1 << 20


def _kind(mode: int) -> str:
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "not a regular file"


def _read_scene_text(p: Path) -> str:
    """The text of a scene file: a regular file of at most MAX_SCENE_BYTES, UTF-8, no NUL.

    Checked with stat before opening (a FIFO or a device is never opened), and read with a
    bound (a file that grows between the stat and the read is still read no further than
    MAX_SCENE_BYTES + 1 bytes).
    """
    limit = MAX_SCENE_BYTES
    try:
        st = os.stat(p)
    except OSError as exc:
        raise SceneError(f"{p}: cannot be read ({exc.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise SceneError(f"{p}: is {_kind(st.st_mode)}, not a scene file")
    if st.st_size > limit:
        raise SceneError(f"{p}: is {st.st_size:,} bytes: a scene file may be at most {limit:,} bytes (1 MiB)")
    try:
        # O_NONBLOCK: should the path have become a FIFO since the stat, open does not wait for a writer
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise SceneError(f"{p}: cannot be read ({exc.strerror})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):  # swapped since the stat
            raise SceneError(f"{p}: is {_kind(st.st_mode)}, not a scene file")
        chunks, n = [], 0
        while n <= limit:
            b = os.read(fd, limit + 1 - n)
            if not b:
                break
            chunks.append(b)
            n += len(b)
    except OSError as exc:
        raise SceneError(f"{p}: cannot be read ({exc.strerror})") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > limit:
        raise SceneError(f"{p}: is more than {limit:,} bytes (read no further): a scene file may be at most "
                         f"{limit:,} bytes (1 MiB)")
    nul = data.find(b"\0")
    if nul >= 0:
        raise SceneError(f"{p}: is binary (a NUL byte at offset {nul}), not a TOML scene file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SceneError(f"{p}: is not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}: "
                         f"{exc.reason})") from None


def load(path_or_name: str | Path) -> Scene:
    """Load a scene from a path, or a shipped scene by name (``mpam60``)."""
    p = Path(path_or_name)
    if not p.suffix and not p.exists():
        ref = resources.files("mpam_codegen") / "scenes" / f"{p.name}.toml"
        if not ref.is_file():
            raise SceneError(f"{path_or_name}: no such scene file, and no shipped scene of that name (shipped: {', '.join(shipped())})")
        text, source = ref.read_text(encoding="utf-8"), f"scenes/{p.name}.toml"
    else:
        text, source = _read_scene_text(p), str(p)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{source}: is not valid TOML ({exc})") from None
    # a TOML with an [effector] table is an end-effector scene of three actuators
    if is_effector_data(data):
        return EffectorScene.from_dict(data, source=source)  # type: ignore[return-value]
    return Scene.from_dict(data, source=source)


def shipped(kind: str | None = None) -> list[str]:
    """Names of the scenes shipped inside the package.

    ``kind``: None for every scene (the end-effector ``eff3`` included), ``"actuator"`` for the
    single-actuator scenes only, ``"effector"`` for the [effector] scenes only.
    """
    d = resources.files("mpam_codegen") / "scenes"
    names = sorted(f.name[:-5] for f in d.iterdir() if f.name.endswith(".toml"))
    # --- effector: filter by kind (an effector scene is a TOML with an [effector] table)
    if kind is not None:
        if kind not in ("actuator", "effector"):
            raise ValueError(f"kind must be None, 'actuator' or 'effector', got {kind!r}")
        want = kind == "effector"
        names = [n for n in names
                 if ("effector" in tomllib.loads((d / f"{n}.toml").read_text(encoding="utf-8"))) == want]
    # --- end effector
    return names


