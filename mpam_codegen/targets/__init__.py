"""targets stage: one folder per machine the generated C runs on (docs/targets.md).

Each target folder (``host/``, ``avr/``) holds the harness C the package compiles against a
generated scene and its driver, whose module-level ``TARGET`` (:class:`Target`) says the
compiler, the flags, and how an image runs.  :data:`TARGETS` maps a scene's
``[target] mcu`` to its target; :func:`get` looks one up.  Every subprocess goes through
:mod:`.runner`.
"""
from __future__ import annotations

from mpam_codegen.targets import avr, host, runner  # noqa: F401
from mpam_codegen.targets.base import BuildError, Target, compile_c  # noqa: F401
from mpam_codegen.targets.runner import Timeout, ToolMissing  # noqa: F401

#: ``[target] mcu`` -> its target (the same keys as :data:`mpam_codegen.spec.MCUS`, which the scene
#: validator checks; tests/test_targets.py holds them equal).
TARGETS: dict[str, Target] = {t.name: t for t in (host.TARGET, avr.TARGET)}


def get(mcu: str) -> Target:
    """The target of ``[target] mcu``; KeyError naming the known ones."""
    try:
        return TARGETS[mcu]
    except (KeyError, TypeError):
        raise KeyError(f"unknown target {mcu!r} (known: {', '.join(TARGETS)})") from None


def of(scene) -> Target:
    """The target a scene (actuator or effector) runs on: its ``[target] mcu``."""
    return get(scene.target.mcu)


__all__ = ["Target", "TARGETS", "get", "of", "BuildError", "ToolMissing", "Timeout", "compile_c", "runner",
           "host", "avr"]
