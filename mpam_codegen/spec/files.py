"""Scene files: reading a path or a shipped name, and the kind of scene it holds."""
from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

from .effector import EffectorScene, is_effector_data
from .scene import Scene, SceneError


def load(path_or_name: str | Path) -> Scene:
    """Load a scene from a path, or a shipped scene by name (``mpam60``)."""
    p = Path(path_or_name)
    if not p.suffix and not p.exists():
        ref = resources.files("mpam_codegen") / "scenes" / f"{p.name}.toml"
        if not ref.is_file():
            raise SceneError(f"{path_or_name}: no such scene file, and no shipped scene of that name (shipped: {', '.join(shipped())})")
        text, source = ref.read_text(encoding="utf-8"), f"scenes/{p.name}.toml"
    else:
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise SceneError(f"{p}: cannot be read ({exc.strerror})") from None
        source = str(p)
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


