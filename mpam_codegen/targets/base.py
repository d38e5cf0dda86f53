"""What a target is: one description per target folder (docs/targets.md).

A :class:`Target` says how code is compiled and run for one machine: the compiler, its
flags (code generation, the strict warnings, the sanitizers), the harness C the package
compiles against a generated scene, and how a built image runs (natively, or in a
simulator).  The drivers in each target folder (``targets/host``, ``targets/avr``) read
their flags from it and compile directly from Python through :mod:`.runner`: a build
needs Python and the target's C compiler, no ``make``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Optional, Sequence, Tuple, Type

from mpam_codegen.targets import runner

__all__ = ["Target", "BuildError", "compile_c"]


class BuildError(RuntimeError):
    """A compile or link step failed; the message carries the command and the compiler output."""

    def __init__(self, message: str, output: str = ""):
        super().__init__(message if not output else f"{message}\n{output}")
        self.output = output


@dataclass(frozen=True)
class Target:
    """One machine the generated C is built and checked on.

    ``name`` is the scene's ``[target] mcu`` value and the registry key
    (:data:`mpam_codegen.targets.TARGETS`).
    """

    name: str
    #: the MCU the compiler and the simulator are told (``-mmcu=``, ``simavr -m``); None: the build machine
    mcu: Optional[str]
    #: the C compiler (a program on PATH, or an absolute path)
    cc: str
    #: code-generation flags, the same for the model and the harness (optimisation, standard, MCU)
    cflags: Tuple[str, ...]
    #: warning flags, always given (``-Werror`` among them)
    strict: Tuple[str, ...]
    #: the extra flags of a sanitized build (empty: the target has none)
    sanitize: Tuple[str, ...]
    #: flags and libraries of the link step
    ldflags: Tuple[str, ...]
    ldlibs: Tuple[str, ...]
    #: the target folder, holding the harness C
    folder: Path
    #: the harness sources the package compiles (relative to ``folder``); the first is the one compiled
    harness: Tuple[str, ...]
    #: how an image runs: "native" (executed) or "simavr" (``simavr <run_args> <elf>``)
    runner: str
    run_args: Tuple[str, ...] = ()
    #: CPU clock in Hz (None: not fixed)
    f_cpu: Optional[int] = None
    #: the scene reals the target runs (sizeof double on avr-gcc is 4)
    reals: Tuple[str, ...] = ("float", "double")
    #: programs a build and run need, and the Debian packages that provide them
    tools: Tuple[str, ...] = ()
    packages: str = ""
    #: per-operation cost table (cycles or ns per operation); filled by the target's cost model
    cost: Optional[Mapping[str, float]] = field(default=None, compare=False)
    #: what :attr:`cost` counts: "cycles" (a worst-case cycle model of this MCU, used by ``auto``)
    #: or "weights" (relative flop weights: an ordering, not a time)
    cost_unit: str = "weights"
    #: how reports and headers name the machine ("AVR", "host")
    label: str = ""

    @property
    def harness_c(self) -> Path:
        """The harness C file compiled against a scene."""
        return self.folder / self.harness[0]

    def flags(self, sanitize: bool = False) -> list[str]:
        """Compile flags: code generation, strict warnings, and the sanitizers if asked."""
        if sanitize and not self.sanitize:
            raise ValueError(f"target {self.name} has no sanitizer build")
        return [*self.cflags, *self.strict, *(self.sanitize if sanitize else ())]

    def missing_tools(self) -> list[str]:
        """The programs of :attr:`tools` that are not on PATH."""
        return [t for t in self.tools if runner.which(t) is None]

    def check_tools(self) -> None:
        """Raise :class:`runner.ToolMissing` (one line) for the first missing program."""
        missing = self.missing_tools()
        if missing:
            raise runner.ToolMissing(missing[0], self.packages, "not on PATH")

    def run_command(self, image: Path) -> list[str]:
        """The command that runs a built image."""
        if self.runner == "native":
            return [str(image)]
        if self.runner == "simavr":
            return ["simavr", *self.run_args, str(image)]
        raise ValueError(f"target {self.name}: unknown runner {self.runner!r}")


def compile_c(target: Target, args: Sequence[str], what: str, *, timeout: float = runner.DEFAULT_TIMEOUT,
              error: Type[Exception] = BuildError) -> str:
    """Run ``target.cc args``; return its output; raise ``error(message, output)`` if it fails.

    A missing compiler is :class:`runner.ToolMissing`, a hang :class:`runner.Timeout`.
    """
    cmd = [target.cc, *args]
    res = runner.run(cmd, timeout=timeout, packages=target.packages or None)
    out = (res.stdout + res.stderr).strip()
    if res.returncode != 0:
        raise error(f"{what} failed (exit {res.returncode}):\n$ {' '.join(cmd)}", out)
    return " ".join(cmd) + ("\n" + out if out else "")
