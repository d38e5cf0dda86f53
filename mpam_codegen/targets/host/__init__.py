"""Python driver for the generic host C harness (``mpam_codegen/targets/host``).

The harness (``mpam_codegen/targets/host/harness.c``) is compiled against one generated
scene (``<gen_dir>/<name>.h`` + ``<gen_dir>/<name>.c``, see ``docs/contract.md``)
and reads one command per line:

``f <p>``   forward at pressure ``p``  -> ``f <status> <stage> <field1> ...``
``i <dl>``  inverse at displacement ``dl`` -> ``i <status> <p_i>`` (``i -1`` if
            the scene has no inverse)
``n``       -> ``n <field1> <field2> ...`` (the names compiled into the harness)
``t``       -> ``t <sizeof(real)> <has_inverse> <P_MIN> <P_MAX>``

Inputs are written with :meth:`float.hex` (exact), reals come back as ``%.17g``
of the value cast to double (exact as well), so every number crosses the
process boundary without rounding, except the intended conversion of the
input double to the scene's ``<name>_real`` inside the harness.

This module only depends on the standard library and numpy.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

__all__ = [
    "HarnessError",
    "HARNESS_DIR",
    "DEFAULT_TIMEOUT",
    "STATUS_OK",
    "STATUS_BELOW_RANGE",
    "STATUS_ABOVE_RANGE",
    "STATUS_NOT_FINITE",
    "STATUS_NO_INVERSE",
    "build_harness",
    "fields_from_header",
    "harness_fields",
    "harness_info",
    "run_forward",
    "run_inverse",
    "as_arrays",
]

#: Directory holding ``harness.c`` and its ``Makefile``.
HARNESS_DIR = Path(__file__).resolve().parent

#: Seconds allowed for every subprocess (make / gcc / the harness).
DEFAULT_TIMEOUT = 60.0

STATUS_OK = 0
STATUS_BELOW_RANGE = 1
STATUS_ABOVE_RANGE = 2
STATUS_NOT_FINITE = 3
#: Status reported by the harness for an ``i`` line when the scene has no inverse.
STATUS_NO_INVERSE = -1

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

# exe (resolved) -> field names, filled by build_harness from the header.
_FIELDS_CACHE: Dict[Path, List[str]] = {}


class HarnessError(RuntimeError):
    """The harness failed to build, crashed, timed out or printed something unexpected."""


# --------------------------------------------------------------------------- #
# subprocess helper
# --------------------------------------------------------------------------- #
def _run(cmd: Sequence[str], *, input_text: Optional[str] = None,
         cwd: Optional[Path] = None, timeout: float = DEFAULT_TIMEOUT,
         env: Optional[Dict[str, str]] = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` in its own process group; on timeout kill that group and raise."""
    try:
        proc = subprocess.Popen(
            list(cmd),
            stdin=subprocess.PIPE if input_text is not None else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=None if cwd is None else str(cwd),
            env=env,
            text=True,
            start_new_session=True,
        )
    except OSError as exc:
        raise HarnessError(f"cannot run {cmd[0]!r}: {exc}") from exc
    try:
        out, err = proc.communicate(input_text, timeout=timeout)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            proc.kill()
        out, err = proc.communicate()
        raise HarnessError(
            f"timeout after {timeout} s: {' '.join(map(str, cmd))}\n"
            f"--- stdout (tail) ---\n{out[-2000:]}\n--- stderr (tail) ---\n{err[-4000:]}"
        ) from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


# --------------------------------------------------------------------------- #
# header parsing
# --------------------------------------------------------------------------- #
def _strip_comments(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    return re.sub(r"//[^\n]*", " ", text)


def fields_from_header(header_path: Path) -> List[str]:
    """Return the field names of a generated header, in ``<NAME>_FIELDS(X)`` order.

    Reads the ``#define <NAME>_FIELDS(X) X(dl) X(beta) ...`` line (line
    continuations and comments are handled). ``<NAME>`` is the upper-cased file
    stem; if no such define exists but exactly one ``*_FIELDS(X)`` define does,
    that one is used. If ``<NAME>_NFIELDS`` is defined it must match the count.
    Raises :class:`HarnessError` if the define is missing or malformed.
    """
    header_path = Path(header_path)
    try:
        raw = header_path.read_text()
    except OSError as exc:
        raise HarnessError(f"cannot read header {header_path}: {exc}") from exc
    text = _strip_comments(raw.replace("\\\r\n", " ").replace("\\\n", " "))
    defines = {}
    for m in re.finditer(
        r"^[ \t]*#[ \t]*define[ \t]+([A-Za-z_]\w*)_FIELDS\(\s*([A-Za-z_]\w*)\s*\)(.*)$",
        text, flags=re.M,
    ):
        defines[m.group(1)] = (m.group(2), m.group(3))
    name_uc = header_path.stem.upper()
    if name_uc in defines:
        prefix = name_uc
    elif len(defines) == 1:
        prefix = next(iter(defines))
    else:
        raise HarnessError(
            f"{header_path}: no unique '#define {name_uc}_FIELDS(X)' line "
            f"(found: {sorted(defines) or 'none'})"
        )
    param, body = defines[prefix]
    body = body.strip()
    item = re.compile(r"\s*" + re.escape(param) + r"\s*\(\s*([A-Za-z_]\w*)\s*\)\s*")
    fields: List[str] = []
    pos = 0
    while pos < len(body):
        m = item.match(body, pos)
        if m is None:
            raise HarnessError(
                f"{header_path}: cannot parse {prefix}_FIELDS body at {body[pos:]!r}"
            )
        fields.append(m.group(1))
        pos = m.end()
    if len(set(fields)) != len(fields):
        raise HarnessError(f"{header_path}: duplicate field in {prefix}_FIELDS: {fields}")
    m = re.search(r"^[ \t]*#[ \t]*define[ \t]+" + re.escape(prefix) + r"_NFIELDS[ \t]+\(?\s*(\d+)",
                  text, flags=re.M)
    if m is not None and int(m.group(1)) != len(fields):
        raise HarnessError(
            f"{header_path}: {prefix}_NFIELDS = {m.group(1)} but {prefix}_FIELDS has "
            f"{len(fields)} fields {fields}"
        )
    return fields


# --------------------------------------------------------------------------- #
# build
# --------------------------------------------------------------------------- #
def build_harness(scene_name: str, gen_dir: Path, out_dir: Path,
                  sanitize: bool = False, *, timeout: float = DEFAULT_TIMEOUT) -> Path:
    """Compile the host harness against ``gen_dir/<scene_name>.{h,c}``.

    Runs ``make -B -C c_harness/host SCENE=<scene_name> GEN=<gen_dir>
    OUT=<out_dir> [SAN=1]`` (always a full rebuild, so a regenerated scene is
    never masked by a stale binary) and returns the path of the executable,
    ``out_dir/harness_<scene_name>`` or ``out_dir/harness_<scene_name>_san``.
    The field names parsed from the header are cross-checked against those
    compiled into the harness and remembered for :func:`run_forward`.

    Raises :class:`HarnessError` (with the compiler output in the message) if
    the files are missing, the build fails (including any warning, since the
    harness is compiled with ``-Werror``) or times out.
    """
    if not _IDENT.match(scene_name):
        raise HarnessError(f"scene name {scene_name!r} is not a C identifier")
    gen_dir = Path(gen_dir).resolve()
    out_dir = Path(out_dir).resolve()
    header = gen_dir / f"{scene_name}.h"
    source = gen_dir / f"{scene_name}.c"
    for f in (header, source):
        if not f.is_file():
            raise HarnessError(f"missing generated file {f}")
    fields = fields_from_header(header)
    out_dir.mkdir(parents=True, exist_ok=True)
    exe = out_dir / f"harness_{scene_name}{'_san' if sanitize else ''}"

    env = dict(os.environ)
    for var in ("CFLAGS", "LDFLAGS", "LDLIBS", "MAKEFLAGS", "MFLAGS"):
        env.pop(var, None)
    cmd = [
        "make", "-B", "--no-print-directory", "-C", str(HARNESS_DIR),
        "CC=/usr/bin/gcc" if Path("/usr/bin/gcc").exists() else "CC=gcc",
        f"SCENE={scene_name}", f"GEN={gen_dir}", f"OUT={out_dir}",
        f"SAN={1 if sanitize else 0}",
    ]
    res = _run(cmd, timeout=timeout, env=env)
    if res.returncode != 0 or not exe.is_file():
        raise HarnessError(
            f"building the host harness for scene {scene_name!r} failed "
            f"(exit {res.returncode}):\n$ {' '.join(cmd)}\n{res.stdout}{res.stderr}"
        )
    compiled = harness_fields(exe, timeout=timeout)
    if compiled != fields:
        raise HarnessError(
            f"field names parsed from {header} {fields} differ from those compiled "
            f"into {exe} {compiled}"
        )
    _FIELDS_CACHE[exe.resolve()] = fields
    return exe


# --------------------------------------------------------------------------- #
# running
# --------------------------------------------------------------------------- #
def _harness_env() -> Dict[str, str]:
    env = dict(os.environ)
    # Sanitizer reports go to stderr; make any finding fatal and non-zero.
    env.setdefault("ASAN_OPTIONS", "abort_on_error=0:halt_on_error=1:exitcode=86")
    env.setdefault("UBSAN_OPTIONS", "print_stacktrace=1:halt_on_error=1:exitcode=87")
    return env


def _run_harness(exe: Path, text: str, timeout: float) -> List[str]:
    exe = Path(exe)
    if not exe.is_file():
        raise HarnessError(f"harness executable {exe} does not exist")
    res = _run([str(exe)], input_text=text, timeout=timeout, env=_harness_env())
    if res.returncode != 0:
        sig = ""
        if res.returncode < 0:
            try:
                sig = f" ({signal.Signals(-res.returncode).name})"
            except ValueError:
                pass
        raise HarnessError(
            f"{exe} exited with status {res.returncode}{sig}\n"
            f"--- stderr ---\n{res.stderr[-8000:]}\n--- stdout (tail) ---\n{res.stdout[-2000:]}"
        )
    if res.stderr.strip():
        # A clean run prints nothing on stderr; anything there (e.g. a
        # recoverable sanitizer report) is treated as a failure.
        raise HarnessError(f"{exe} wrote to stderr:\n{res.stderr[-8000:]}")
    return res.stdout.splitlines()


def _fmt(x: float) -> str:
    x = float(x)
    if math.isnan(x):
        return "nan"
    return x.hex()  # also 'inf' / '-inf', and '-0x0.0p+0' keeps the sign of zero


def _real(tok: str, line: str) -> float:
    try:
        return float(tok)  # accepts 'nan', '-nan', 'inf', '-inf'
    except ValueError:
        raise HarnessError(f"harness printed a non-number {tok!r} in line {line!r}") from None


def _int(tok: str, line: str) -> int:
    try:
        return int(tok)
    except ValueError:
        raise HarnessError(f"harness printed a non-integer {tok!r} in line {line!r}") from None


def harness_fields(exe: Path, *, timeout: float = DEFAULT_TIMEOUT) -> List[str]:
    """Ask the harness for the field names compiled into it (``n`` command)."""
    lines = _run_harness(exe, "n\n", timeout)
    if len(lines) != 1 or lines[0].split()[:1] != ["n"]:
        raise HarnessError(f"unexpected reply to 'n': {lines!r}")
    return lines[0].split()[1:]


def harness_info(exe: Path, *, timeout: float = DEFAULT_TIMEOUT) -> dict:
    """Scene facts compiled into the harness (``t`` and ``n`` commands).

    Returns a dict with ``real_bytes`` (4 or 8), ``has_inverse`` (bool),
    ``p_min``, ``p_max`` (floats) and ``fields`` (list of names).
    """
    lines = _run_harness(exe, "t\nn\n", timeout)
    if len(lines) != 2:
        raise HarnessError(f"unexpected reply to 't', 'n': {lines!r}")
    t = lines[0].split()
    if len(t) != 5 or t[0] != "t" or lines[1].split()[:1] != ["n"]:
        raise HarnessError(f"unexpected reply to 't', 'n': {lines!r}")
    return {
        "real_bytes": _int(t[1], lines[0]),
        "has_inverse": bool(_int(t[2], lines[0])),
        "p_min": _real(t[3], lines[0]),
        "p_max": _real(t[4], lines[0]),
        "fields": lines[1].split()[1:],
    }


def run_forward(exe: Path, pressures: Sequence[float], *,
                fields: Optional[Sequence[str]] = None,
                timeout: float = DEFAULT_TIMEOUT) -> List[dict]:
    """Evaluate ``<name>_forward`` at each pressure (Pa) through the harness.

    Returns one dict per pressure, in input order, with keys ``status`` (int),
    ``stage`` (int), then one float per field in ``<NAME>_FIELDS`` order.
    Field names are those parsed from the header by :func:`build_harness`
    (or ``fields`` if given; for an executable not built in this process they
    are asked from the harness itself). Inputs are passed exactly
    (:meth:`float.hex`), NaN and +-Inf included.
    Raises :class:`HarnessError` on a crash, timeout or malformed output.
    """
    exe = Path(exe)
    values = [float(p) for p in pressures]
    if fields is None:
        fields = _FIELDS_CACHE.get(exe.resolve())
        if fields is None:
            fields = harness_fields(exe, timeout=timeout)
    names = list(fields)
    if not values:
        return []
    lines = _run_harness(exe, "".join(f"f {_fmt(p)}\n" for p in values), timeout)
    if len(lines) != len(values):
        raise HarnessError(f"{exe}: {len(values)} inputs but {len(lines)} output lines")
    rows: List[dict] = []
    for line in lines:
        tok = line.split()
        if len(tok) != 3 + len(names) or tok[0] != "f":
            raise HarnessError(
                f"{exe}: expected 'f <status> <stage>' and {len(names)} fields {names}, "
                f"got {line!r}"
            )
        row = {"status": _int(tok[1], line), "stage": _int(tok[2], line)}
        for name, t in zip(names, tok[3:]):
            row[name] = _real(t, line)
        rows.append(row)
    return rows


def run_inverse(exe: Path, dls: Sequence[float], *,
                timeout: float = DEFAULT_TIMEOUT) -> List[dict]:
    """Evaluate ``<name>_inverse`` at each displacement ``dl`` (m).

    Returns one dict per input with keys ``status`` (int) and ``p_i`` (float).
    If the scene has no inverse the harness answers ``i -1``: ``status`` is
    :data:`STATUS_NO_INVERSE` (-1) and ``p_i`` is NaN.
    Raises :class:`HarnessError` on a crash, timeout or malformed output.
    """
    values = [float(d) for d in dls]
    if not values:
        return []
    lines = _run_harness(exe, "".join(f"i {_fmt(d)}\n" for d in values), timeout)
    if len(lines) != len(values):
        raise HarnessError(f"{exe}: {len(values)} inputs but {len(lines)} output lines")
    rows: List[dict] = []
    for line in lines:
        tok = line.split()
        if tok == ["i", "-1"]:
            rows.append({"status": STATUS_NO_INVERSE, "p_i": math.nan})
            continue
        if len(tok) != 3 or tok[0] != "i":
            raise HarnessError(f"{exe}: expected 'i <status> <p_i>', got {line!r}")
        rows.append({"status": _int(tok[1], line), "p_i": _real(tok[2], line)})
    return rows


def as_arrays(rows: Sequence[dict]) -> Dict[str, np.ndarray]:
    """Turn the rows of :func:`run_forward` / :func:`run_inverse` into columns.

    Returns ``{key: np.ndarray}`` in the rows' key order: ``status`` and
    ``stage`` as ``int64``, every other key as ``float64``. An empty input
    gives an empty dict.
    """
    if not rows:
        return {}
    keys = list(rows[0].keys())
    for r in rows:
        if list(r.keys()) != keys:
            raise ValueError(f"rows have different keys: {keys} vs {list(r.keys())}")
    out: Dict[str, np.ndarray] = {}
    for k in keys:
        dtype = np.int64 if k in ("status", "stage") else np.float64
        out[k] = np.array([r[k] for r in rows], dtype=dtype)
    return out
