"""Arduino sketches for the Mega 2560, as users build them: Debian's arduino-builder, offline; run in simavr.

:func:`build_sketch` compiles a sketch folder with ``arduino-builder`` for
``arduino:avr:mega:cpu=atmega2560`` against Debian's ``arduino-core-avr`` (1.8.7) and the
system avr-gcc, with extra libraries from the given folders; nothing is downloaded.
:func:`run_sketch` runs the resulting ELF in ``simavr -m atmega2560 -f 16000000`` and returns
what the sketch printed on ``Serial`` (USART0), line by line (:func:`.uart.serial_lines`).

Debian's 1.8.7 core does not compile its own WString.cpp with avr-gcc 5.4 unless
``-DDECIMAL_DIG=__DECIMAL_DIG__`` is given; :data:`CORE_CPP_FLAGS` passes it as the build
preference ``compiler.cpp.extra_flags`` (which also carries the caller's C++ defines).

Standard library only (and :mod:`mpam_codegen.targets`' runner).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import List, Sequence

from mpam_codegen.targets import runner
from mpam_codegen.targets.avr.uart import serial_lines

__all__ = ["FQBN", "HARDWARE", "TOOLS", "CORE_CPP_FLAGS", "PACKAGES", "ArduinoError", "Sketch",
           "check_arduino", "build_sketch", "run_sketch", "warnings_in"]

FQBN = "arduino:avr:mega:cpu=atmega2560"
#: Debian's arduino-core-avr (the AVR core, boards.txt, platform.txt) and arduino-builder's own platform.txt
HARDWARE = ("/usr/share/arduino/hardware", "/usr/share/arduino-builder")
TOOLS = ("/usr/share/arduino-builder",)
#: Debian's 1.8.7 core needs it for WString.cpp with avr-gcc 5.4
CORE_CPP_FLAGS = ("-DDECIMAL_DIG=__DECIMAL_DIG__",)
PACKAGES = "arduino-builder arduino-core-avr"
_PLATFORM = Path(HARDWARE[0]) / "arduino" / "avr" / "platform.txt"


class ArduinoError(RuntimeError):
    """arduino-builder failed, or the sketch's run in simavr did."""

    def __init__(self, message: str, output: str = ""):
        super().__init__(message if not output else f"{message}\n{output}")
        self.output = output


@dataclass(frozen=True)
class Sketch:
    """A built sketch: its images and what arduino-builder printed."""

    elf: Path
    hex: Path
    output: str
    command: tuple[str, ...]


def check_arduino() -> str:
    """Path of arduino-builder; :class:`runner.ToolMissing` (one line naming the Debian packages) without it
    or without the AVR core."""
    exe = runner.require("arduino-builder", PACKAGES)
    if not _PLATFORM.is_file():
        raise runner.ToolMissing("arduino-core-avr", PACKAGES, f"{_PLATFORM} not found")
    for tool in ("avr-gcc", "avr-g++"):
        runner.require(tool, "gcc-avr avr-libc")
    return exe


def build_sketch(sketch_dir, build_path, libraries: Sequence = (), *, cpp_defines: Sequence[str] = (),
                 warnings: str = "all", timeout: float = 600.0) -> Sketch:
    """``arduino-builder -compile`` the sketch folder ``sketch_dir`` (holding ``<folder name>.ino``) for the Mega.

    ``libraries``: folders holding libraries (each a folder with library.properties), as
    ``-libraries``.  ``cpp_defines``: extra options for the sketch's C++ (and the core's), e.g.
    ``-DMPAM_DEMO_SWEEP``.  ``warnings``: arduino-builder's ``-warnings`` level (``all``:
    ``-Wall -Wextra`` for the sketch, the libraries and the core).  Raises :class:`ArduinoError`
    with the builder's output if it fails.
    """
    exe = check_arduino()
    sketch_dir, build_path = Path(sketch_dir).resolve(), Path(build_path).resolve()
    ino = sketch_dir / f"{sketch_dir.name}.ino"
    if not ino.is_file():
        raise FileNotFoundError(f"{ino} not found (a sketch folder holds <folder name>.ino)")
    build_path.mkdir(parents=True, exist_ok=True)
    cmd = [exe, "-compile", "-logger", "human", "-fqbn", FQBN, "-build-path", str(build_path),
           "-warnings", warnings]
    for h in HARDWARE:
        cmd += ["-hardware", h]
    for t in TOOLS:
        cmd += ["-tools", t]
    for lib in libraries:
        cmd += ["-libraries", str(Path(lib).resolve())]
    cmd += ["-prefs", "compiler.cpp.extra_flags=" + " ".join([*CORE_CPP_FLAGS, *cpp_defines]), "-verbose", str(ino)]
    try:
        res = runner.run(cmd, timeout=timeout, packages=PACKAGES)
    except runner.Timeout as exc:
        raise ArduinoError(f"arduino-builder timed out after {timeout:g} s", exc.stdout + exc.stderr) from None
    out = res.stdout + res.stderr
    if res.returncode != 0:
        raise ArduinoError(f"arduino-builder failed (exit {res.returncode}) on {ino}:\n$ {' '.join(cmd)}",
                           out[-8000:])
    elf, hexf = build_path / f"{ino.name}.elf", build_path / f"{ino.name}.hex"
    if not (elf.is_file() and hexf.is_file()):
        raise ArduinoError(f"arduino-builder wrote no {elf.name} / {hexf.name} into {build_path}", out[-8000:])
    return Sketch(elf, hexf, out, tuple(cmd))


def warnings_in(output: str, folders: Sequence) -> List[str]:
    """The compiler's ``warning:`` lines in ``output`` about a file inside one of ``folders``."""
    roots = [str(Path(f).resolve()) for f in folders]
    out = []
    for line in output.splitlines():
        m = re.match(r"^(\S+?):\d+(?::\d+)?: warning: ", line)
        if m and any(m.group(1).startswith(r) for r in roots):
            out.append(line)
    return out


def run_sketch(elf, timeout: float = 60.0, *, run_for: float | None = None, mcu: str = "atmega2560",
               f_cpu: int = 16_000_000) -> List[str]:
    """Run a sketch's ELF in simavr; the lines it printed on Serial.

    By default the sketch must stop by itself (sleep with interrupts off) within ``timeout``
    seconds.  ``run_for``: a sketch that runs forever (a ``loop()``) is stopped after that
    many seconds of wall time, and what it printed until then is returned.
    """
    cmd = ["simavr", "-m", mcu, "-f", str(f_cpu), str(Path(elf).resolve())]
    try:
        res = runner.run(cmd, timeout=run_for if run_for is not None else timeout, text=False,
                         packages="gcc-avr avr-libc simavr")
    except runner.Timeout as exc:
        if run_for is not None:
            return serial_lines(exc.stdout + exc.stderr)
        raise ArduinoError(f"simavr timed out after {timeout:g} s (the sketch never stopped): {' '.join(cmd)}",
                           (exc.stdout + exc.stderr)[-4000:]) from None
    out = res.stdout + res.stderr
    if res.returncode != 0:
        raise ArduinoError(f"simavr exited with {res.returncode}: {' '.join(cmd)}", out[-4000:])
    return serial_lines(out)
