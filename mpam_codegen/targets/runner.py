"""The one subprocess runner of the package: compilers, harnesses, simulators, version probes.

Every external program the package starts goes through :func:`run`:

* a clean environment: ``PATH`` (the caller's), ``LANG=C`` and nothing else; with
  ``sanitizer=True`` also :data:`SANITIZER_ENV` (``ASAN_OPTIONS``, ``UBSAN_OPTIONS``: any
  finding is fatal, with its own exit status). ``CFLAGS``, ``MAKEFLAGS``, ``LD_PRELOAD``,
  a user's ``ASAN_OPTIONS`` ... never reach a compiler or a harness;
* its own process group (``start_new_session``); on timeout the whole group is killed
  (SIGKILL), so a harness that forked, or a compiler driver's children, do not outlive it;
* a program that is not on ``PATH`` raises :class:`ToolMissing`, whose message is one line
  naming the program and the Debian package(s) to install.

Standard library only.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
from typing import Dict, Mapping, Optional, Sequence

__all__ = ["ToolMissing", "Timeout", "run", "which", "require", "clean_env",
           "SANITIZER_ENV", "DEBIAN_PACKAGES", "DEFAULT_TIMEOUT"]

#: Seconds a command may run when the caller gives no timeout.
DEFAULT_TIMEOUT = 120.0

#: Sanitizer settings of a sanitized harness run: reports go to stderr, any finding ends the
#: run with a non-zero status (86: AddressSanitizer, 87: UBSan).
SANITIZER_ENV: Mapping[str, str] = {
    "ASAN_OPTIONS": "abort_on_error=0:halt_on_error=1:exitcode=86",
    "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1:exitcode=87",
}

_AVR = "gcc-avr avr-libc simavr"
#: Program -> the Debian packages that provide it (named in :class:`ToolMissing`).  The AVR
#: tools name the three packages of the AVR toolchain (binutils-avr comes with gcc-avr).
DEBIAN_PACKAGES: Mapping[str, str] = {
    "gcc": "gcc", "cc": "gcc", "make": "make", "objcopy": "binutils",
    "avr-gcc": _AVR, "avr-size": _AVR, "avr-nm": _AVR, "avr-objdump": _AVR, "avr-objcopy": _AVR,
    "simavr": _AVR, "avr-libc": _AVR, "nm": "binutils",
    "cppcheck": "cppcheck", "clang": "clang",   # the static checks of issue 15 (check/misra.py)
}


class ToolMissing(RuntimeError):
    """A program the command needs is not installed. The message is one line."""

    def __init__(self, tool: str, packages: Optional[str] = None, detail: str = ""):
        self.tool = tool
        self.packages = packages or DEBIAN_PACKAGES.get(os.path.basename(tool), "")
        how = f"; Debian: apt-get install {self.packages}" if self.packages else ""
        extra = f" ({' '.join(detail.split())})" if detail else ""
        super().__init__(f"{tool} not found{extra}{how}")


class Timeout(RuntimeError):
    """The command ran longer than its timeout; its process group was killed."""

    def __init__(self, cmd: Sequence[str], timeout: float, stdout: str, stderr: str):
        self.cmd, self.timeout, self.stdout, self.stderr = list(cmd), timeout, stdout, stderr
        super().__init__(f"timeout after {timeout:g} s: {' '.join(map(str, cmd))}")


def clean_env(sanitizer: bool = False) -> Dict[str, str]:
    """The environment of every command: PATH, LANG=C (and the sanitizer settings if asked)."""
    env = {"PATH": os.environ.get("PATH", os.defpath), "LANG": "C"}
    if sanitizer:
        env.update(SANITIZER_ENV)
    return env


def which(tool: str) -> Optional[str]:
    """Path of ``tool`` on the PATH the commands get (None if absent)."""
    return shutil.which(tool, path=clean_env()["PATH"])


def require(tool: str, packages: Optional[str] = None) -> str:
    """Path of ``tool``; :class:`ToolMissing` if it is not on PATH."""
    path = which(tool)
    if path is None:
        raise ToolMissing(tool, packages, "not on PATH")
    return path


def _decode(b: Optional[bytes], text: bool) -> str:
    if not b:
        return ""
    return b.decode("utf-8", "replace") if text else b.decode("latin-1")


def run(cmd: Sequence[str], *, input: Optional[str] = None, timeout: Optional[float] = None,
        cwd=None, sanitizer: bool = False, text: bool = True,
        packages: Optional[str] = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` (a list) in a clean environment and its own process group; return its result.

    ``stdout`` and ``stderr`` are captured as str (``text=False``: decoded as latin-1, every
    byte kept, for a simulator's raw output).  Raises :class:`ToolMissing` if ``cmd[0]`` is
    not installed (``packages`` overrides the Debian package named), :class:`Timeout` after
    ``timeout`` seconds (default :data:`DEFAULT_TIMEOUT`) with the whole process group killed.
    A non-zero exit status is returned, not raised.
    """
    cmd = [str(c) for c in cmd]
    timeout = DEFAULT_TIMEOUT if timeout is None else float(timeout)
    exe = cmd[0] if os.sep in cmd[0] else which(cmd[0])
    if exe is None or not os.path.exists(exe):
        raise ToolMissing(cmd[0], packages, "not on PATH" if os.sep not in cmd[0] else "no such file")
    try:
        proc = subprocess.Popen(
            cmd, executable=exe,
            stdin=subprocess.PIPE if input is not None else subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            cwd=None if cwd is None else str(cwd), env=clean_env(sanitizer),
            start_new_session=True,
        )
    except FileNotFoundError as exc:
        raise ToolMissing(cmd[0], packages, str(exc)) from None
    data = None if input is None else input.encode("utf-8")
    try:
        out, err = proc.communicate(data, timeout=timeout)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            proc.kill()
        # The pipes close once every member of the group is dead: this returns promptly.
        out, err = proc.communicate()
        raise Timeout(cmd, timeout, _decode(out, text), _decode(err, text)) from None
    finally:
        if proc.poll() is None:  # an exception other than the timeout (KeyboardInterrupt)
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
    return subprocess.CompletedProcess(cmd, proc.returncode, _decode(out, text), _decode(err, text))
