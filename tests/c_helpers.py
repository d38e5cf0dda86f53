"""Shared helpers for the generated-C tests (test_c_host.py, test_c_generated.py).

Every scene variant is emitted, written and compiled at most once per pytest
session, into one session temporary directory: :func:`built` memoizes by the
(unique) scene name, whichever test module asks first.  Test modules import
this file (``tests/`` is on ``sys.path`` under pytest's default import mode).

Bounds (issue 3): normalized error (MODEL.md section 9) <= 1e-12 in double and
<= 2e-6 in float, for every field, on a grid of >= 2,001 pressures from
:func:`mpam_codegen.accuracy.pressure_grid` (it holds 0, P_c, P_c +- one ulp of
the scene's real type and p_max).
"""
from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.check import accuracy

from mpam_codegen.pipeline import build

from mpam_codegen.physics import lookup

from mpam_codegen import targets
from mpam_codegen.targets import host as vh
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import Scene, load, shipped
from mpam_codegen.spec.contract import STATUS  # noqa: F401  (H.STATUS in the tests)

REPO = Path(__file__).resolve().parent.parent
GENERATED = REPO / "generated"

#: Normalized error bounds of issue 3, by real type.
BOUND = {"double": 1e-12, "float": 2e-6}
#: Grid size for the accuracy tests (issue 3: at least 2,001).
GRID = 2001

#: The host target's compiler is installed (its tools are the only requirement of a host build).
HAVE_CC = not targets.get("host").missing_tools()
needs_cc = pytest.mark.skipif(not HAVE_CC, reason="gcc is required (Debian: apt-get install gcc)")

COMBOS = [("newton", "float"), ("newton", "double"), ("generic", "float"), ("generic", "double")]


# --------------------------------------------------------------------------- scenes
def shipped_actuators() -> list[str]:
    """The shipped single-actuator scenes (not the [effector] ones)."""
    try:
        return shipped("actuator")
    except TypeError:  # an older scene.shipped() without kinds
        return shipped()


def shipped60() -> Scene:
    return load("mpam60")


def hard_cases() -> dict[str, tuple[dict, dict]]:
    """MODEL.md section 6 as variants of mpam60: name -> (actuator changes, range changes)."""
    sc = shipped60()
    r_o = sc.actuator.r_o
    lock = model_of(sc).const.beta_lock  # does not depend on alpha, k1, k2
    return {
        "nu05": ({"nu": 0.5}, {}),
        "gap0": ({"gap": 0.0}, {}),
        "thin": ({"r_i": 0.95 * r_o}, {}),
        "thick": ({"r_i": 0.05 * r_o}, {}),                    # P_c = 6.7 MPa: stage 0 only
        "thickc": ({"r_i": 0.05 * r_o}, {"p_max": 50e6}),      # the same tube, into contact
        "a70": ({"alpha_deg": 70.0}, {}),                      # elongation
        "lockb": ({"alpha_deg": math.degrees(lock - 1e-4)}, {}),  # 1e-4 rad below the lock
        "locka": ({"alpha_deg": math.degrees(lock + 1e-4)}, {}),  # 1e-4 rad above (elongation)
        "k12": ({"k1": 0.98, "k2": 0.5e-3}, {}),
        "far": ({}, {"p_max": 1e8}),                           # beta within ~1e-4 rad of the lock at p_max
    }


def variant(case: str, tier: str, real: str) -> Scene:
    """mpam60 (case "ship"), its field subset (case "sub": dl, ddl_dp, no inverse) or one hard case,
    with the tier and real type, under a unique name."""
    sc = shipped60()
    if case == "sub":
        sc = sc.changed("outputs", fields=["dl", "ddl_dp"], inverse=False)
    elif case != "ship":
        act, rng = hard_cases()[case]
        if act:
            sc = sc.with_actuator(**act)
        if rng:
            sc = sc.changed("range", **rng)
    sc = sc.changed("target", tier=tier, real=real)
    return sc.changed(name=f"c_{case}_{tier}_{real}")


_MODELS: dict = {}


def model_of(scene: Scene) -> Model:
    if scene.actuator not in _MODELS:
        _MODELS[scene.actuator] = Model(scene)
    return _MODELS[scene.actuator]


# --------------------------------------------------------------------------- building
@dataclass
class Built:
    scene: Scene
    model: Model
    emitted: build.Emitted
    gen_dir: Path
    build_dir: Path
    exe: Path | None = None
    error: str | None = None  # harness build failure (compiler output)
    _san: Path | None = field(default=None, repr=False)

    @property
    def header(self) -> str:
        return self.emitted.header

    @property
    def source(self) -> str:
        return self.emitted.source

    def need_exe(self) -> Path:
        if self.exe is None:
            pytest.fail(f"{self.scene.name}: the generated C does not compile in the host harness:\n{self.error}")
        return self.exe

    def san_exe(self) -> Path:
        if self._san is None:
            self._san = vh.build_harness(self.scene.name, self.gen_dir, self.build_dir, sanitize=True)
        return self._san

    def forward(self, p) -> dict[str, np.ndarray]:
        return vh.as_arrays(vh.run_forward(self.need_exe(), list(p)))

    def inverse(self, dl) -> dict[str, np.ndarray]:
        return vh.as_arrays(vh.run_inverse(self.need_exe(), list(dl)))

    def macro(self, suffix: str) -> float:
        return header_macro(self.header, self.scene.name.upper() + suffix)


_BASE: list[Path] = []
_BUILT: dict[str, Built] = {}


def base_dir(factory) -> Path:
    if not _BASE:
        _BASE.append(factory.mktemp("c_scenes"))
    return _BASE[0]


def built(scene: Scene, factory, compile: bool = True) -> Built:
    """Emit (unmeasured), write and compile ``scene`` once per session."""
    b = _BUILT.get(scene.name)
    if b is None:
        m = model_of(scene)
        em = build.emit_scene(scene, m)
        d = base_dir(factory) / scene.name
        build.write(em, d / "gen")
        b = Built(scene, m, em, d / "gen", d / "build")
        _BUILT[scene.name] = b
    if compile and b.exe is None and b.error is None:
        try:
            b.exe = vh.build_harness(scene.name, b.gen_dir, b.build_dir)
        except vh.HarnessError as exc:
            b.error = str(exc)
    return b


# --------------------------------------------------------------------------- reference
def reference_at(scene: Scene, p: np.ndarray) -> dict[str, np.ndarray]:
    """The mpmath reference at ``p`` (same order): the package's one lookup (physics/lookup.py)."""
    return lookup.reference_at(model_of(scene), np.asarray(p, float))


errors = accuracy.errors


def fmt_errors(e: dict) -> str:
    return ", ".join(f"{k} {v:.2e}" for k, v in e.items())


#: name -> (tier, real, max error over fields, per-field errors); printed at the end (-rA / -s).
MEASURED: dict[str, tuple] = {}


def measure(b: Built, n: int = GRID):
    """C forward on the dense grid against the reference: (pressures, C rows, reference, errors)."""
    p = accuracy.pressure_grid(b.scene, b.model, n)
    rows = b.forward(p)
    ref = reference_at(b.scene, p)
    e = errors(rows, ref, b.scene.outputs.fields)
    MEASURED[b.scene.name] = (b.scene.target.tier, b.scene.target.real, max(e.values()), e)
    return p, rows, ref, e


# --------------------------------------------------------------------------- C text
def strip_comments(text: str) -> str:
    """C text without comments (string and char literals kept; the generator emits none with comment marks)."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if c in "\"'":
            j = i + 1
            while j < n and text[j] != c:
                j += 2 if text[j] == "\\" else 1
            out.append(text[i:j + 1])
            i = j + 1
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            j = n if j < 0 else j + 2
            out.append(" ")
            i = j
        elif text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out.append(" ")
            i = j
        else:
            out.append(c)
            i += 1
    return "".join(out)


def header_macro(header: str, name: str) -> float:
    """The value of ``#define NAME <literal>`` (a float or double literal, f suffix allowed)."""
    m = re.search(r"^#define\s+" + re.escape(name) + r"\s+([-+0-9.eExXpPa-fA-F]+?)[fF]?\s*(/\*.*)?$",
                  header, flags=re.M)
    assert m, f"no '#define {name} <number>' in the header"
    lit = m.group(1)
    return float.fromhex(lit) if "x" in lit.lower() else float(lit)


def functions(c_text: str) -> dict[str, str]:
    """Top-level function definitions of a C file: name -> body (comments stripped).

    Preprocessor lines are dropped first; a definition is a top-level
    ``... name(...) {`` whose body is matched brace by brace.
    """
    text = strip_comments(c_text)
    text = "\n".join("" if ln.lstrip().startswith("#") else ln for ln in text.splitlines())
    out: dict[str, str] = {}
    depth, i, n = 0, 0, len(text)
    head_start = 0
    while i < n:
        c = text[i]
        if c == "{":
            if depth == 0:
                head = text[head_start:i]
                m = re.search(r"([A-Za-z_]\w*)\s*\([^()]*\)\s*$", head)
                start = i
                d, j = 0, i
                while j < n:
                    if text[j] == "{":
                        d += 1
                    elif text[j] == "}":
                        d -= 1
                        if d == 0:
                            break
                    j += 1
                if m and not re.search(r"\b(struct|enum|union)\s*\w*\s*$", head) and "=" not in head.split(";")[-1]:
                    out[m.group(1)] = text[start:j + 1]
                i = j + 1
                head_start = i
                continue
        elif c == ";" and depth == 0:
            head_start = i + 1
        i += 1
    return out


def call_cycles(c_text: str) -> list[list[str]]:
    """Cycles of the call graph among the functions a C file defines (recursion, direct or not)."""
    funs = functions(c_text)
    calls = {f: {g for g in funs if re.search(r"\b" + re.escape(g) + r"\s*\(", body)} for f, body in funs.items()}
    cycles, state = [], {}

    def visit(f, stack):
        state[f] = 1
        stack.append(f)
        for g in sorted(calls[f]):
            if state.get(g) == 1:
                cycles.append(stack[stack.index(g):] + [g])
            elif g not in state:
                visit(g, stack)
        stack.pop()
        state[f] = 2

    for f in sorted(funs):
        if f not in state:
            visit(f, [])
    return cycles


#: A C floating literal: digits with a dot and/or an exponent (hex floats too), then its suffix.
FLOAT_LIT = re.compile(
    r"(?<![\w.])(?:0[xX][0-9a-fA-F]*\.?[0-9a-fA-F]*[pP][-+]?\d+|"
    r"(?:\d+\.\d*|\.\d+)(?:[eE][-+]?\d+)?|\d+[eE][-+]?\d+)([fFlL]?)(?![\w.])"
)


def unsuffixed_float_literals(c_text: str) -> list[str]:
    """Floating literals without an f suffix (i.e. double constants), outside comments."""
    return [m.group(0) for m in FLOAT_LIT.finditer(strip_comments(c_text)) if m.group(1) not in ("f", "F")]


def struct_fields(header: str, name: str) -> list[str]:
    """Member names of ``<name>_state`` in declaration order (``stage`` included)."""
    text = strip_comments(header)
    m = re.search(r"typedef\s+struct\s*\{(.*?)\}\s*" + re.escape(name) + r"_state\s*;", text, flags=re.S)
    assert m, f"no typedef struct {{...}} {name}_state; in the header"
    names = []
    for decl in m.group(1).split(";"):
        decl = decl.strip()
        if decl:
            names += [x.strip().lstrip("*") for x in re.sub(r"^.*?\b(\w+_real|unsigned\s+char|float|double|int)\b",
                                                            "", decl, count=1).split(",")]
    return names


def prebuild(keys, factory) -> None:
    """Emit and compile the variants ``(case, tier, real)`` now (each once per session)."""
    for case, tier, real in keys:
        built(variant(case, tier, real), factory)


def session_variants(session) -> list[tuple[str, str, str]]:
    """The (case, tier, real) variants the selected tests of this session use (from their parameters)."""
    out = []
    for item in session.items:
        params = getattr(getattr(item, "callspec", None), "params", {})
        if {"case", "tier", "real"} <= set(params):
            key = (params["case"], params["tier"], params["real"])
        elif isinstance(params.get("key"), str) and params["key"].count("-") == 2:
            key = tuple(params["key"].split("-"))
        else:
            continue
        if key not in out:
            out.append(key)
    return out


# --------------------------------------------------------------------------- background CLI runs
class Job:
    """One ``python -m mpam_codegen ...`` in the background (own process group, output to files).

    A job may wait for others (``after``): it is started by a helper thread once they have ended, so
    a `--check` run after the fresh build finds the package's build cache (and the reference cache)
    warm instead of solving the same references a second time side by side.
    """

    def __init__(self, name: str, args: list[str], logdir: Path, after: list["Job"] = ()):
        self.name, self.args, self.after = name, args, list(after)
        self.cmd = [sys.executable, "-m", "mpam_codegen", *args]
        self.logdir = logdir
        self.proc: subprocess.Popen | None = None
        self._started = threading.Event()
        self._res: subprocess.CompletedProcess | None = None
        self._killed = False
        if self.after:
            threading.Thread(target=self._start_after, daemon=True).start()
        else:
            self._start()

    def _start_after(self) -> None:
        for j in self.after:
            j.wait()
        self._start()

    def _start(self) -> None:
        if not self._killed:
            self._out = open(self.logdir / f"{self.name}.stdout", "w+")
            self._err = open(self.logdir / f"{self.name}.stderr", "w+")
            self.proc = subprocess.Popen(self.cmd, cwd=REPO, stdout=self._out, stderr=self._err,
                                         stdin=subprocess.DEVNULL, text=True, start_new_session=True)
        self._started.set()

    def wait(self, timeout: float = 1800) -> None:
        self._started.wait(timeout)
        if self.proc is not None:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
                self.proc.wait()

    def result(self, timeout: float = 900) -> subprocess.CompletedProcess:
        if self._res is None:
            if not self._started.wait(timeout) or self.proc is None:
                raise AssertionError(f"background job {self.name} never started")
            try:
                rc = self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
                rc = self.proc.wait()
                self._err.write(f"\n[test] killed after {timeout} s\n")
            self._out.seek(0)
            self._err.seek(0)
            self._res = subprocess.CompletedProcess(self.cmd, rc, self._out.read(), self._err.read())
            self._out.close()
            self._err.close()
        return self._res

    def kill(self) -> None:
        self._killed = True
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                self.proc.kill()


_JOBS: dict[str, Job] = {}
_JOB_DIRS: dict[str, Path] = {}


def jobs_dir(factory) -> Path:
    if "base" not in _JOB_DIRS:
        _JOB_DIRS["base"] = factory.mktemp("c_cli")
    return _JOB_DIRS["base"]


def start_job(name: str, args: list[str], factory, after: list[str] = ()) -> Job:
    if name not in _JOBS:
        _JOBS[name] = Job(name, args, jobs_dir(factory), [_JOBS[a] for a in after if a in _JOBS])
    return _JOBS[name]


def job(name: str) -> Job:
    assert name in _JOBS, f"background job {name!r} was not started"
    return _JOBS[name]


def stop_jobs() -> None:
    """Kill what is still running (a test that would have waited for it was deselected or failed)."""
    for j in _JOBS.values():
        j.kill()


# --------------------------------------------------------------------------- session start
#: background job -> the tests that read it (module file name, test name)
JOB_CONSUMERS = {
    "fresh": [("test_c_generated.py", "test_generated_folder_is_fresh")],
    "check": [("test_c_generated.py", "test_cli_check_passes_on_committed_folder")],
    "modified": [("test_c_generated.py", "test_cli_check_fails_on_modified_copy")],
    "unseen": [("test_c_host.py", "test_unseen_scene_through_cli"),
               ("test_c_host.py", "test_unseen_scene_inverse_round_trip")],
}

UNSEEN_TOML = """\
# A scene the project has never seen (issue 3).
name = "mpamx45"

[actuator]
model = "force-balance"
E = 1.5e6
nu = 0.45
r_i = 0.3e-3
r_b = 0.7e-3
gap = 0.02e-3
alpha_deg = 30.0
l0 = 45e-3

[range]
p_min = 0.0
p_max = 600e3

[outputs]
fields = ["dl", "beta", "ddl_dp"]
inverse = true

[target]
real = "float"
"""


def modified_copy(dest: Path) -> Path:
    """A copy of generated/ with one byte of code in mpam60.c changed (a digit of the first literal)."""
    shutil.copytree(GENERATED, dest)
    target = dest / "mpam60.c"
    data = bytearray(target.read_bytes())
    body = data.index(b"static int casadi_f0")
    i = data.index(b"e-", body) - 1
    data[i] = ord("1") if data[i] != ord("1") else ord("2")
    target.write_bytes(bytes(data))
    return dest


_STARTED: list[bool] = []


def start_session(session, factory) -> None:
    """Once per session: start the CLI runs the selected tests need, then emit and compile every
    variant they use, so the main process works while the CLI builds run on the other core."""
    if _STARTED:
        return
    _STARTED.append(True)
    selected = {(Path(str(getattr(it, "path", it.fspath))).name, getattr(it, "originalname", it.name))
                for it in session.items}
    d = jobs_dir(factory)
    for name, consumers in JOB_CONSUMERS.items():
        if not selected & set(consumers):
            continue
        if name == "fresh":
            start_job(name, ["build", "--out", str(d / "fresh")], factory)
        elif name == "check":
            start_job(name, ["build", "--check"], factory, after=["fresh"])
        elif name == "modified":
            copy = modified_copy(d / "modified" / "generated")
            start_job(name, ["build", "--check", "--out", str(copy), "--scene", "mpam60"], factory,
                      after=["fresh", "check"])
        elif name == "unseen":
            (d / "unseen").mkdir()
            (d / "unseen" / "mpamx45.toml").write_text(UNSEEN_TOML, encoding="utf-8")
            start_job(name, ["build", "--scene", str(d / "unseen" / "mpamx45.toml"), "--out",
                             str(d / "unseen" / "gen")], factory)
    for key in session_variants(session):
        try:
            built(variant(*key), factory)
        except Exception:  # noqa: BLE001 - the test using it emits again and reports the error
            _BUILT.pop(variant(*key).name, None)


def require_avr():
    """The AVR toolchain, or FAIL the calling test with its one-line install hint (never skip)."""
    try:
        return verify_avr.check_toolchain()
    except verify_avr.AvrToolchainMissing as exc:
        msg = str(exc)
    pytest.fail(msg, pytrace=False)  # names apt-get install gcc-avr avr-libc simavr
