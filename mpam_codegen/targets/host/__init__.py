"""The host target: gcc on the build machine; its harness and driver (``targets/host``).

The harness (``targets/host/harness.c``) is compiled against one generated scene
(``<gen_dir>/<name>.h`` + ``<gen_dir>/<name>.c``, see ``docs/contract.md``), directly with
the flags of :data:`TARGET` (no ``make``), and reads one command per line.  An actuator
(``kind="actuator"``):

``f <p>``   forward at pressure ``p``  -> ``f <status> <stage> <field1> ...``
``i <dl>``  inverse at displacement ``dl`` -> ``i <status> <p_i>`` (``i -1`` if
            the scene has no inverse)
``n``       -> ``n <field1> <field2> ...`` (the names compiled into the harness)
``t``       -> ``t <sizeof(real)> <has_inverse> <P_MIN> <P_MAX>``

An end-effector (``kind="effector"``, the same file with ``-DHARNESS_EFFECTOR``): ``f p1 p2 p3``,
``i x y z``, ``t`` (see the harness; :mod:`mpam_codegen.check.effector` reads its lines).

Inputs are written with :meth:`float.hex` (exact), reals come back as ``%.17g``
of the value cast to double (exact as well), so every number crosses the
process boundary without rounding, except the intended conversion of the
input double to the scene's ``<name>_real`` inside the harness.

The host bench (``targets/host/bench.c``, :func:`build_bench`) is built with the same
flags plus ``-D_POSIX_C_SOURCE=199309L`` (``clock_gettime`` under ``-std=c99``).

Every command runs through :func:`mpam_codegen.targets.runner.run` (clean environment,
timeout, process-group kill; the sanitizer settings for a sanitized harness).
"""

from __future__ import annotations

import math
import re
import signal
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from mpam_codegen.spec import contract
from mpam_codegen.targets import runner
from mpam_codegen.targets.host import cost as host_cost
from mpam_codegen.targets.base import Target, compile_c

__all__ = [
    "TARGET",
    "HarnessError",
    "HARNESS_DIR",
    "DEFAULT_TIMEOUT",
    "STATUS_OK",
    "STATUS_BELOW_RANGE",
    "STATUS_ABOVE_RANGE",
    "STATUS_NOT_FINITE",
    "STATUS_NO_INVERSE",
    "build_harness",
    "build_bench",
    "run_lines",
    "harness_fields",
    "harness_info",
    "run_forward",
    "run_inverse",
    "as_arrays",
    "build_sweep",
    "run_sweep",
    "build_contract",
    "SANITIZE_FLOAT",
]

#: Directory holding ``harness.c`` and ``bench.c``.
HARNESS_DIR = Path(__file__).resolve().parent

#: Seconds allowed for every subprocess (gcc / the harness).
DEFAULT_TIMEOUT = 60.0

#: The host: gcc -O2, C99, strict warnings as errors; ASan + UBSan for the sanitized build.
TARGET = Target(
    name="host",
    mcu=None,
    cc="gcc",
    cflags=("-O2", "-std=c99"),
    strict=("-Wall", "-Wextra", "-Wpedantic", "-Wdouble-promotion", "-Werror"),
    sanitize=("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-g"),
    ldflags=(),
    ldlibs=("-lm",),
    folder=HARNESS_DIR,
    harness=("harness.c", "bench.c", "sweep.c", "contract.c", "harness_q15.c"),
    runner="native",
    reals=("float", "double", "q15"),
    tools=("gcc",),
    packages="gcc",
    cost=host_cost.WEIGHTS,
    cost_unit="weights",
    label="host",
)

#: Extra define of the bench (``clock_gettime`` and ``CLOCK_MONOTONIC`` under ``-std=c99``).
BENCH_DEFINES = ("-D_POSIX_C_SOURCE=199309L",)

STATUS_OK = contract.OK
STATUS_BELOW_RANGE = contract.BELOW_RANGE
STATUS_ABOVE_RANGE = contract.ABOVE_RANGE
STATUS_NOT_FINITE = contract.NOT_FINITE
#: Status reported by the harness for an ``i`` line when the scene has no inverse
#: (a harness convention, not a code of the C contract).
STATUS_NO_INVERSE = -1

#: Harness kind -> (executable prefix, extra defines).
KINDS = {"actuator": ("harness", ()), "effector": ("effector_harness", ("-DHARNESS_EFFECTOR",))}

_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

# exe (resolved) -> field names, filled by build_harness from the header.
_FIELDS_CACHE: Dict[Path, List[str]] = {}


class HarnessError(RuntimeError):
    """The harness failed to build, crashed, timed out or printed something unexpected."""

    def __init__(self, message: str, output: str = ""):
        super().__init__(message if not output else f"{message}\n{output}")
        self.output = output


# --------------------------------------------------------------------------- #
# build
# --------------------------------------------------------------------------- #
def _sources(scene_name: str, gen_dir: Path) -> tuple:
    if not _IDENT.match(scene_name):
        raise HarnessError(f"scene name {scene_name!r} is not a C identifier")
    gen_dir = Path(gen_dir).resolve()
    header = gen_dir / f"{scene_name}.h"
    source = gen_dir / f"{scene_name}.c"
    for f in (header, source):
        if not f.is_file():
            raise HarnessError(f"missing generated file {f}")
    return header, source


def _compile(scene_name: str, header: Path, source: Path, main_c: Path, exe: Path, *,
             sanitize: bool, defines: Sequence[str], timeout: float, what: str) -> str:
    """gcc <flags> <defines> -DSCENE -DSCENE_UC -include <header> -o exe <main_c> <source> -lm."""
    exe.parent.mkdir(parents=True, exist_ok=True)
    exe.unlink(missing_ok=True)  # never run a stale binary after a failed build
    t = TARGET
    args = [*t.flags(sanitize), *defines, f"-DSCENE={scene_name}", f"-DSCENE_UC={scene_name.upper()}",
            "-include", str(header), "-o", str(exe), str(main_c), str(source), *t.ldflags, *t.ldlibs]
    try:
        log = compile_c(t, args, what, timeout=timeout, error=HarnessError)
    except runner.Timeout as exc:
        raise HarnessError(f"{what}: {exc}", exc.stdout + exc.stderr) from None
    if not exe.is_file():
        raise HarnessError(f"{what}: {exe} was not written", log)
    return log


def build_harness(scene_name: str, gen_dir: Path, out_dir: Path,
                  sanitize: bool = False, *, kind: str = "actuator",
                  timeout: float = DEFAULT_TIMEOUT) -> Path:
    """Compile the host harness against ``gen_dir/<scene_name>.{h,c}``; return the executable.

    One gcc call with the flags of :data:`TARGET` (always a full rebuild, so a regenerated
    scene is never masked by a stale binary).  The executable is
    ``out_dir/harness_<scene_name>`` (``kind="effector"``: ``effector_harness_<scene_name>``,
    compiled with ``-DHARNESS_EFFECTOR``), with a ``_san`` suffix for the AddressSanitizer +
    UBSan build.  For an actuator the field names of the build's manifest are cross-checked
    against those compiled into the harness and remembered for :func:`run_forward`.

    Raises :class:`HarnessError` (with the compiler output in the message) if the files are
    missing, the build fails (including any warning: ``-Werror``) or times out;
    :class:`mpam_codegen.targets.runner.ToolMissing` without gcc.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")
    header, source = _sources(scene_name, gen_dir)
    fields = list(contract.read_manifest(gen_dir, scene_name)["fields"]) if kind == "actuator" else None
    prefix, defines = KINDS[kind]
    exe = Path(out_dir).resolve() / f"{prefix}_{scene_name}{'_san' if sanitize else ''}"
    _compile(scene_name, header, source, TARGET.harness_c, exe, sanitize=sanitize, defines=defines,
             timeout=timeout, what=f"building the host {kind} harness for scene {scene_name!r}")
    if kind == "actuator":
        compiled = harness_fields(exe, timeout=timeout)
        if compiled != fields:
            raise HarnessError(
                f"field names of the manifest {contract.manifest_file(gen_dir, scene_name)} {fields} differ from those compiled "
                f"into {exe} {compiled}"
            )
        _FIELDS_CACHE[exe.resolve()] = fields
    return exe


def build_bench(scene_name: str, gen_dir: Path, out_dir: Path, *, timeout: float = 300.0) -> Path:
    """Compile ``targets/host/bench.c`` against ``gen_dir/<scene_name>.{h,c}``: ``out_dir/bench_<name>``.

    The flags of :data:`TARGET` (gcc -O2, the strict warnings) and :data:`BENCH_DEFINES`.
    """
    header, source = _sources(scene_name, gen_dir)
    exe = Path(out_dir).resolve() / f"bench_{scene_name}"
    _compile(scene_name, header, source, TARGET.folder / "bench.c", exe, sanitize=False,
             defines=BENCH_DEFINES, timeout=timeout, what=f"building the host bench for scene {scene_name!r}")
    return exe


def build_sweep(scene_name: str, gen_dir: Path, ref_name: str, ref_dir: Path, out_dir: Path, *,
                timeout: float = 300.0, defines: Sequence[str] = ()) -> Path:
    """Compile ``targets/host/sweep.c`` against a float scene and its double reference build.

    ``gen_dir/<scene_name>.{h,c}`` and ``ref_dir/<ref_name>.{h,c}`` are linked into one
    executable ``out_dir/sweep_<scene_name>`` (every internal symbol of a generated .c is
    static), with the flags of :data:`TARGET` (gcc -O2, the strict warnings).
    """
    header, source = _sources(scene_name, gen_dir)
    rheader, rsource = _sources(ref_name, ref_dir)
    exe = Path(out_dir).resolve() / f"sweep_{scene_name}"
    exe.parent.mkdir(parents=True, exist_ok=True)
    exe.unlink(missing_ok=True)
    t = TARGET
    args = [*t.flags(), *defines, f"-DSCENE={scene_name}", f"-DSCENE_UC={scene_name.upper()}", f"-DREF={ref_name}",
            f"-DREF_UC={ref_name.upper()}", "-include", str(header), "-include", str(rheader), "-o", str(exe),
            str(t.folder / "sweep.c"), str(source), str(rsource), *t.ldflags, *t.ldlibs]
    what = f"building the exhaustive sweep for scene {scene_name!r}"
    try:
        log = compile_c(t, args, what, timeout=timeout, error=HarnessError)
    except runner.Timeout as exc:
        raise HarnessError(f"{what}: {exc}", exc.stdout + exc.stderr) from None
    if not exe.is_file():
        raise HarnessError(f"{what}: {exe} was not written", log)
    return exe


#: The sanitized build of the contract checks: ASan, UBSan and UBSan's float checks (off by default).
SANITIZE_FLOAT = ("-fsanitize=address,undefined,float-divide-by-zero,float-cast-overflow",
                  "-fno-sanitize-recover=all", "-g")


def build_contract(scene_name: str, gen_dir: Path, out_dir: Path, flags: Sequence[str], tag: str, *,
                   kind: str = "actuator", timeout: float = 300.0) -> Path:
    """Compile ``targets/host/contract.c`` against a scene with the caller's flags (``-O0`` ... ``-ffast-math``).

    The executable is ``out_dir/contract_<scene_name>_<tag>``; the flags are ``-std=c99``, the strict
    warnings of :data:`TARGET` and ``flags`` (code generation, sanitizers), for the harness and the
    scene alike, as a user's build would compile the scene.
    """
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {', '.join(KINDS)}, not {kind!r}")
    if not re.fullmatch(r"[A-Za-z0-9_]+", tag):
        raise ValueError(f"tag {tag!r}: letters, digits and _ only")
    header, source = _sources(scene_name, gen_dir)
    exe = Path(out_dir).resolve() / f"contract_{scene_name}_{tag}"
    exe.parent.mkdir(parents=True, exist_ok=True)
    exe.unlink(missing_ok=True)
    t = TARGET
    args = ["-std=c99", *t.strict, *flags, *KINDS[kind][1], f"-DSCENE={scene_name}",
            f"-DSCENE_UC={scene_name.upper()}", "-include", str(header), "-o", str(exe),
            str(t.folder / "contract.c"), str(source), *t.ldflags, *t.ldlibs]
    what = f"building the contract harness for scene {scene_name!r} with {' '.join(flags)}"
    try:
        log = compile_c(t, args, what, timeout=timeout, error=HarnessError)
    except runner.Timeout as exc:
        raise HarnessError(f"{what}: {exc}", exc.stdout + exc.stderr) from None
    if not exe.is_file():
        raise HarnessError(f"{what}: {exe} was not written", log)
    return exe


def run_sweep(exe: Path, args: Sequence[str], *, timeout: float = 3600.0) -> List[List[str]]:
    """Run one chunk of the sweep (``sweep.c``'s usage); return its records, split into words."""
    lines = run_lines(exe, "", timeout=timeout, stdin=False, args=args)
    if not lines or lines[-1] != "end":
        raise HarnessError(f"{exe} {' '.join(args)}: output does not end with 'end': {lines[-3:]!r}")
    return [ln.split() for ln in lines[:-1]]


# --------------------------------------------------------------------------- #
# running
# --------------------------------------------------------------------------- #
def run_lines(exe: Path, text: str, *, timeout: float = DEFAULT_TIMEOUT,
              sanitizer: Optional[bool] = None, stdin: bool = True, args: Sequence[str] = ()) -> List[str]:
    """Feed ``text`` to a harness executable; return its stdout lines.

    Runs through :func:`mpam_codegen.targets.runner.run`; the sanitizer settings are set
    for an executable whose name ends in ``_san`` (or when ``sanitizer`` says so).  A crash,
    a non-zero exit, a timeout or anything on stderr raises :class:`HarnessError`.
    """
    exe = Path(exe)
    if not exe.is_file():
        raise HarnessError(f"harness executable {exe} does not exist")
    san = exe.name.endswith("_san") if sanitizer is None else sanitizer
    try:
        res = runner.run([*TARGET.run_command(exe), *args], input=text if stdin else None, timeout=timeout,
                         sanitizer=san)
    except runner.Timeout as exc:
        raise HarnessError(
            f"{exc}\n--- stdout (tail) ---\n{exc.stdout[-2000:]}\n--- stderr (tail) ---\n{exc.stderr[-4000:]}"
        ) from None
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
    lines = run_lines(exe, "n\n", timeout=timeout)
    if len(lines) != 1 or lines[0].split()[:1] != ["n"]:
        raise HarnessError(f"unexpected reply to 'n': {lines!r}")
    return lines[0].split()[1:]


def harness_info(exe: Path, *, timeout: float = DEFAULT_TIMEOUT) -> dict:
    """Scene facts compiled into the harness (``t`` and ``n`` commands).

    Returns a dict with ``real_bytes`` (4 or 8), ``has_inverse`` (bool),
    ``p_min``, ``p_max`` (floats) and ``fields`` (list of names).
    """
    lines = run_lines(exe, "t\nn\n", timeout=timeout)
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
    ``stage`` (int), then one float per field in ``<NAME>_FIELD_LIST`` order.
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
    lines = run_lines(exe, "".join(f"f {_fmt(p)}\n" for p in values), timeout=timeout)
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
    lines = run_lines(exe, "".join(f"i {_fmt(d)}\n" for d in values), timeout=timeout)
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
