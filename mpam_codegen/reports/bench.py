"""``python -m mpam_codegen bench``: accuracy and speed of every tier, side by side.

For every scene, every tier and variant (:func:`tier_names`) is emitted as C
(:func:`mpam_codegen.build.emit_scene`, what ``build`` writes) in three builds
of the same actuator:

* ``float``: the scene's fields in float (what runs on the ATmega2560);
* ``double``: the scene's fields in double (host);
* ``float dl+ddl_dp``: fields ``dl`` and ``ddl_dp`` only, in float (the
  displacement and its derivative: what a position controller needs);
* ``q15`` and ``q15 dl+ddl_dp``: the same two field sets in 16-bit fixed point
  (docs/q15.md), their piece widths as the tiers; the error at every one of the
  65,536 codes, the AVR cycles at every code too (no host timing: bench.c is a
  float bench).

and measured in one run:

a. the normalized error of every field (MODEL.md section 9) of the host C on
   :func:`mpam_codegen.accuracy.pressure_grid` (10,001 pressures plus P_c and
   one ulp either side) against the mpmath reference
   (:func:`mpam_codegen.accuracy.measure_forward`); a float build is compared
   as float C;
b. host nanoseconds per ``<name>_forward`` call (value and Jacobian) of the C
   compiled with gcc -O2 into ``mpam_codegen/targets/host/bench.c``
   (:func:`mpam_codegen.targets.host.build_bench`, the host target's flags), every build of every tier of every scene
   run round-robin for several rounds, so that machine noise hits them alike;
   ratios to the ``generic`` tier of the same build;
c. ATmega2560 cycles (min, median, max) in simavr over a few hundred float
   pressures across the range, and the flash and static RAM of the model code
   (:mod:`mpam_codegen.targets.avr`);
d. baselines: the ``generic`` tier (CasADi ``fast_newton`` in C), CasADi's own
   Python call of a contact-stage Function with value and Jacobian
   (``Model._contact_fun`` and the generic tier's ``s1``), and
   :mod:`scipy.optimize` on the same equations (``root`` on the 2-D system
   (12)-(13) in (beta, P_o) with the Jacobian by the implicit function theorem,
   and ``brentq`` on the scalar residual of MODEL.md section 5).

:func:`main` prints the table, writes ``docs/bench.md`` and Pareto plots
``docs/figures/bench_<scene>.png``.  Progress goes to stderr.
"""
from __future__ import annotations

import concurrent.futures
import datetime as _dt
import math
import os
import platform
import re
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from mpam_codegen.version import __version__
from mpam_codegen.targets import host as host_target
from mpam_codegen.targets import runner
from mpam_codegen.check import accuracy
from mpam_codegen.physics import reference
from mpam_codegen import spec as scene_mod
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import FIELDS, Scene, contract
from mpam_codegen import tiers
from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.targets.avr import q15 as avr_q15
from mpam_codegen.tiers import evaluate
from mpam_codegen.pipeline import build
from mpam_codegen.tiers import make_tier
from mpam_codegen.reports.avr import toolchain_versions

__all__ = [
    "Params",
    "FULL",
    "QUICK",
    "tier_names",
    "builds_of",
    "run",
    "main",
    "render_markdown",
    "plot_pareto",
    "ScipyBaseline",
    "REGENERATE",
    "TARGETS",
]

REGENERATE = "python -m mpam_codegen bench"

#: Error budget of the double build when the scene is a float scene (MODEL.md section 7 default).
DOUBLE_BUDGET = 1e-12
#: Error budget of a float build when the scene is a double scene.
FLOAT_BUDGET = 2e-6
#: Fields of the "float dl+ddl_dp" build.
DL_FIELDS = ("dl", "ddl_dp")
#: Error budget of the q15 builds (the q15 default, docs/q15.md).
Q15_BUDGET = 5e-5
#: The tiers of a q15 build the benchmark reports: the piece widths, widest first.
Q15_TIERS = ("q15:10", "q15:9", "q15", "q15:7", "q15:6", "q15:5")
Q15_DL_TIERS = ("q15:10", "q15:9", "q15", "q15:6", "q15:4")


@dataclass(frozen=True)
class Params:
    """Sizes of one bench run."""

    grid: int = accuracy.GRID       # linspace part of the error grid (section 9: >= 10,001)
    avr_grid: int = 300             # linspace part of the AVR grid
    bench_points: int = 1001        # pressures fed to the host bench
    repeats: int = 15               # timed repeats per bench process
    target_ms: int = 5              # wall time of one repeat
    rounds: int = 15                # round-robin rounds over all benches
    py_points: int = 201            # pressures of the Python timings
    py_repeats: int = 9
    scipy_error_points: int = 1001  # subsample of the error grid for the scipy baselines
    quick: bool = False
    builds: tuple[str, ...] = ("float", "double", "float-dl", "q15", "q15-dl")  # which builds of each scene


FULL = Params()
QUICK = Params(grid=101, avr_grid=12, bench_points=101, repeats=3, target_ms=2, rounds=2,
               py_points=20, py_repeats=2, scipy_error_points=21, quick=True)

#: The targets of the issue (reported, never asserted).
TARGETS = {
    "avr_dl": {"cycles": 3000, "error": 2e-6},
    "avr_newton6": {"cycles": 15000},
    "avr_q15_dl": {"cycles": 400, "error": 5e-5},
    "avr_q15_6": {"cycles": 1200, "error": 5e-5},
    "host_double": {"ns": 50.0, "error": 1e-12},
    "generic_ref": {"min": 53_000, "median": 163_000, "max": 217_000, "host_ns": 1300.0},
}


# --------------------------------------------------------------------- helpers

class _Clock:
    def __init__(self, log: Callable[[str], None]):
        self.t0 = time.monotonic()
        self._log = log

    def __call__(self, msg: str) -> None:
        self._log(f"bench [{time.monotonic() - self.t0:7.1f} s] {msg}")


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", s)


def tier_names(scene: Scene) -> list[str]:
    """``generic`` and ``newton``, plus every name ``tiers.tier_variants(scene)`` lists (if it exists).

    ``generic`` comes first (it is the baseline of the ratios); the others keep
    the order ``tier_variants`` gives them.
    """

    if scene.target.real == "q15":
        return list(Q15_DL_TIERS if tuple(scene.outputs.fields) == DL_FIELDS else Q15_TIERS)
    names = ["generic", "newton"]
    tv = getattr(tiers, "tier_variants", None)
    if tv is not None:
        extra = [str(n) for n in tv(scene)]
        rest = [n for n in extra if n != "generic"]
        names = ["generic"] + rest + [n for n in ("newton",) if n not in rest]
    out: list[str] = []
    for n in names:
        if n not in out:
            out.append(n)
    return out


@dataclass
class Build:
    key: str          # "float", "double", "float-dl", "q15", "q15-dl"
    label: str        # for tables and plots
    scene: Scene
    avr: bool         # the build's [target] mcu is the ATmega2560: it runs there too


def builds_of(scene: Scene, keys: Sequence[str] = ("float", "double", "float-dl", "q15", "q15-dl")) -> list[Build]:
    """The float, double, float dl+ddl_dp, q15 and q15 dl+ddl_dp builds of one scene (those named by ``keys``)."""
    budget_f = scene.target.max_error if scene.target.real == "float" else FLOAT_BUDGET
    budget_d = scene.target.max_error if scene.target.real == "double" else DOUBLE_BUDGET
    fl = scene.changed("target", real="float", max_error=budget_f)
    db = scene.changed("target", real="double", max_error=budget_d)
    nf = len(scene.outputs.fields)
    on_avr = lambda s: s.target.mcu == verify_avr.TARGET.name  # noqa: E731
    out = [Build("float", f"float, {nf} fields", fl, on_avr(fl)),
           Build("double", f"double, {nf} fields", db, on_avr(db))]
    if tuple(scene.outputs.fields) != DL_FIELDS:
        dl = fl.changed("outputs", fields=list(DL_FIELDS))
        out.append(Build("float-dl", "float, dl+ddl_dp", dl, on_avr(dl)))
    if "dl" in scene.outputs.fields:  # (the q15 inverse needs dl; a build without inverse would do too)
        q = scene.changed("target", real="q15", max_error=Q15_BUDGET, tier="auto", mcu="atmega2560")
        out.append(Build("q15", f"q15, {nf} fields", q, True))
        if tuple(scene.outputs.fields) != DL_FIELDS:
            qd = q.changed("outputs", fields=list(DL_FIELDS))
            out.append(Build("q15-dl", "q15, dl+ddl_dp", qd, True))
    return [b for b in out if b.key in keys]


@dataclass
class Row:
    scene: str
    build: str
    build_label: str
    tier: str
    fields: tuple[str, ...]
    budget: float
    errors: dict[str, float] = field(default_factory=dict)
    grid_n: int = 0
    host: dict | None = None
    avr: dict | None = None
    tier_info: dict = field(default_factory=dict)
    failure: str | None = None
    exe: Path | None = None
    gen_dir: Path | None = None

    @property
    def max_error(self) -> float | None:
        return max(self.errors.values()) if self.errors else None

    @property
    def worst_field(self) -> str | None:
        return max(self.errors, key=self.errors.get) if self.errors else None


@dataclass
class Baseline:
    scene: str
    name: str
    what: str
    us_median: float
    us_min: float
    errors: dict[str, float]
    error_points: int
    time_points: int

    @property
    def max_error(self) -> float:
        return max(self.errors.values())


# ------------------------------------------------------------------ host bench

def build_bench(scene_name: str, gen_dir: Path, out_dir: Path) -> Path:
    """Compile mpam_codegen/targets/host/bench.c against gen_dir/<scene_name>.{h,c} (the host target's flags)."""
    return host_target.build_bench(scene_name, gen_dir, out_dir)


def _parse_bench(text: str) -> dict:
    tok = text.split()
    if not tok or tok[0] != "bench" or "samples" not in tok:
        raise RuntimeError(f"unexpected bench output: {text!r}")
    i = tok.index("samples")
    j = tok.index("cpu_samples") if "cpu_samples" in tok else len(tok)
    kv = dict(zip(tok[2:i:2], tok[3:i:2]))
    return {"n": int(kv["n"]), "r": int(kv["r"]), "repeats": int(kv["repeats"]),
            "median_ns": float(kv["median_ns"]), "min_ns": float(kv["min_ns"]),
            "max_ns": float(kv["max_ns"]), "cpu_median_ns": float(kv.get("cpu_median_ns", "nan")),
            "cpu_min_ns": float(kv.get("cpu_min_ns", "nan")), "samples": [float(x) for x in tok[i + 1:j]],
            "cpu_samples": [float(x) for x in tok[j + 1:]]}


#: A repeat is "undisturbed" when its wall time is at most this factor times its CPU time.
UNDISTURBED = 1.02


def undisturbed_median(wall: Sequence[float], cpu: Sequence[float]) -> tuple[float, float, int]:
    """(median, min, count) of the wall times of the repeats that were not descheduled.

    On a shared machine another job takes the CPU for whole time slices: the
    repeat's wall time then exceeds its CPU time.  Only repeats with wall <=
    UNDISTURBED * cpu are kept; with fewer than 5 of them (or no CPU times) the
    median of all repeats is returned, count 0.
    """
    keep = [w for w, c in zip(wall, cpu) if math.isfinite(c) and w <= UNDISTURBED * c]
    if len(keep) < 5 or len(cpu) != len(wall):
        return statistics.median(wall), min(wall), 0
    return statistics.median(keep), min(keep), len(keep)


def run_bench(exe: Path, pressures_file: Path, repeats: int, target_ms: int) -> dict:
    proc = runner.run([str(exe), "-k", str(repeats), "-t", str(target_ms), str(pressures_file)], timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"{exe} exited with {proc.returncode}: {proc.stderr}")
    return _parse_bench(proc.stdout)


def time_round_robin(rows: Sequence[Row], files: dict[str, Path], p: Params, log) -> None:
    """Run every row's bench ``p.rounds`` times, round-robin (start rotated each round)."""
    todo = [r for r in rows if r.exe is not None]
    if not todo:
        return
    runs: dict[int, list[dict]] = {id(r): [] for r in todo}
    for k in range(p.rounds):
        t0 = time.monotonic()
        s = k % len(todo)
        for r in todo[s:] + todo[:s]:
            try:
                runs[id(r)].append(run_bench(r.exe, files[f"{r.scene}/{r.build}"], p.repeats, p.target_ms))
            except Exception as exc:  # one broken bench must not lose the others
                first = str(exc).splitlines()[0] if str(exc) else ""
                r.failure = f"host bench: {type(exc).__name__}: {first}"
                log(f"{r.scene} {r.build_label}: {r.tier}: host bench FAILED {first}")
        todo = [r for r in todo if r.failure is None]
        if not todo:
            return
        log(f"host timing round {k + 1}/{p.rounds}: {len(todo)} benches ({time.monotonic() - t0:.1f} s)")
    for r in todo:
        rr = runs[id(r)]
        meds = [x["median_ns"] for x in rr]
        wall = [w for x in rr for w in x["samples"]]
        cpu = [c for x in rr for c in x["cpu_samples"]]
        med, mn, kept = undisturbed_median(wall, cpu)
        raw = statistics.median(meds)
        r.host = {
            "median_ns": med,                       # median over the undisturbed repeats of all rounds
            "min_ns": mn,
            "undisturbed": kept, "repeats_total": len(wall),
            "raw_median_ns": raw,                   # median of the per-round medians, every repeat
            "round_medians": meds,
            "spread": (max(meds) - min(meds)) / raw if raw > 0 else 0.0,
            "cpu_median_ns": statistics.median(cpu) if cpu else math.nan,
            "n": rr[0]["n"], "r": [x["r"] for x in rr], "repeats": rr[0]["repeats"],
        }


# ------------------------------------------------------------------------ AVR

def _reference_at(model: Model, p: np.ndarray) -> dict:
    return reference_at(model, p)


def measure_avr(scene: Scene, model: Model, gen_dir: Path, out_dir: Path, n: int) -> dict:
    """Cycles (min/median/max, all and stage 1), flash/RAM and error of the emitted C on the AVR."""

    p = accuracy.pressure_grid(scene, model, n)
    elf = verify_avr.build_firmware(scene.name, gen_dir, out_dir, p)
    rep = verify_avr.run_firmware_report(elf)
    fp = verify_avr.model_footprint(scene.name, gen_dir, out_dir)
    rows = rep.forward
    if len(rows) != len(p):
        raise RuntimeError(f"simavr returned {len(rows)} rows for {len(p)} pressures")
    cyc = np.array([r["cycles"] for r in rows], float)
    stage = np.array([r["stage"] for r in rows], int)
    ref = _reference_at(model, p)
    errs = {k: reference.normalized_error(np.array([r[k] for r in rows], float), ref[k])
            for k in scene.outputs.fields}

    def stats(x):
        return None if len(x) == 0 else {"min": float(np.min(x)), "median": float(np.median(x)),
                                         "max": float(np.max(x))}
    return {"n": len(p), **stats(cyc), "stage1": stats(cyc[stage == 1]), "stage0": stats(cyc[stage == 0]),
            "flash": int(fp["flash_bytes"]), "ram": int(fp["ram_bytes"]), "errors": errs,
            "max_error": max(errs.values()), "stack": rep.stack_below_call}


# ---------------------------------------------------------------- baselines

class ScipyBaseline:
    """MODEL.md sections 2-4 typed in plain Python floats, solved per pressure by scipy.optimize.

    Unknowns of the contact stage: beta and q = P_o / E.  With them, (12)-(13)
    scaled to strains read F(beta, q; P) = M(beta) (P, E q) - r(beta), M and
    r as in section 5 (affine in P and P_o for fixed beta).

    * :meth:`root`: ``scipy.optimize.root`` (MINPACK hybrj), analytic Jacobian,
      cold start at (beta_c, 0) as the generic tier, xtol 1e-14; dbeta/dP by
      the implicit function theorem on the same Jacobian.
    * :meth:`brentq`: ``scipy.optimize.brentq`` on R(beta) = det M(beta) P -
      N_i(beta) over [beta_c, beta_lock] (no pole, a sign change for P > P_c),
      xtol 1e-15, rtol 4 eps; dbeta/dP = -(dR/dP) / (dR/dbeta) with dR/dbeta
      by a central difference (h = 1e-6 rad); P_o from the least-squares
      solution of both rows at the solved beta.

    Stage 0 (P < P_c) is the closed form in both.
    """

    H = 1e-6

    def __init__(self, model: Model):
        a, c = model.act, model.const
        self.a, self.c = a, c
        self.E, self.nu = a.E, a.nu
        ri, ro = a.r_i, a.r_o
        self.ri2, self.ro2, self.ro = ri * ri, ro * ro, ro
        self.DE = (ro * ro - ri * ri) * a.E
        self.m00 = self.ri2 * (1 - 2 * a.nu) / self.DE
        self.m10 = self.ri2 * (2 - a.nu) / self.DE
        self.sbc = math.sin(c.beta_c)
        self.lock = c.beta_lock

    def _mats(self, b):
        a, nu, ro2, ri2, DE = self.a, self.nu, self.ro2, self.ri2, self.DE
        cb, sb = math.cos(b), math.sin(b)
        cot2 = (cb / sb) ** 2
        m01 = (2 * nu * ro2 - 2 * ro2 * cot2) / DE
        m11 = (-(1 - nu) * ro2 - (1 + nu) * ri2 + 2 * nu * ro2 * cot2) / DE
        r0 = a.k1 * cb / self.c.cos_alpha - 1 + a.k2 / a.l0
        r1 = (a.gap + a.r_b * (sb / self.sbc - 1)) / self.ro
        return m01, m11, r0, r1, cb, sb

    def _F(self, x, P):
        b, q = float(x[0]), float(x[1])
        Po = self.E * q
        m01, m11, r0, r1, cb, sb = self._mats(b)
        dcot2 = -2 * cb / sb**3
        f = np.array([self.m00 * P + m01 * Po - r0, self.m10 * P + m11 * Po - r1])
        j00 = (-2 * self.ro2 * Po / self.DE) * dcot2 + self.a.k1 * sb / self.c.cos_alpha
        j10 = (2 * self.nu * self.ro2 * Po / self.DE) * dcot2 - self.a.r_b * cb / self.sbc / self.ro
        return f, np.array([[j00, self.E * m01], [j10, self.E * m11]])

    def _outputs(self, b, Po, dbeta) -> tuple:
        a, c = self.a, self.c
        sb = math.sin(b)
        return (a.l0 * (a.k1 * math.cos(b) / c.cos_alpha - 1 + a.k2 / a.l0), b,
                a.gap + a.r_b * (sb / self.sbc - 1), Po,
                -a.l0 * a.k1 * sb / c.cos_alpha * dbeta, dbeta)

    def stage0(self, P) -> tuple:
        a, c = self.a, self.c
        cb = c.cos_alpha * (1 + c.eps0 * P - a.k2 / a.l0) / a.k1
        return (a.l0 * c.eps0 * P, math.acos(cb), c.ur0 * P, 0.0, a.l0 * c.eps0,
                -(c.cos_alpha / a.k1) * c.eps0 / math.sqrt(1 - cb * cb))

    def root(self, P: float) -> tuple:
        """(dl, beta, dr, p_o, ddl_dp, dbeta_dp) at P."""
        from scipy import optimize

        if P < self.c.P_c or self.lock is None:
            return self.stage0(P)
        sol = optimize.root(self._F, np.array([self.c.beta_c, 0.0]), args=(P,), jac=True,
                            method="hybr", options={"xtol": 1e-14})
        b, q = float(sol.x[0]), float(sol.x[1])
        _, J = self._F(sol.x, P)
        (a11, a12), (a21, a22) = J
        det = a11 * a22 - a12 * a21
        dbeta = -(self.m00 * a22 - a12 * self.m10) / det
        return self._outputs(b, self.E * q, dbeta)

    def _R(self, b, P):
        m01, m11, r0, r1, _, _ = self._mats(b)
        return (self.m00 * m11 - m01 * self.m10) * P - (r0 * m11 - m01 * r1)

    def brentq(self, P: float) -> tuple:
        from scipy import optimize

        if P < self.c.P_c or self.lock is None:
            return self.stage0(P)
        lo, hi = self.c.beta_c, self.lock
        fa, fb = self._R(lo, P), self._R(hi, P)
        if fa == 0 or fa * fb > 0:  # at P_c (rounding): the contact point itself
            b = lo
        else:
            b = optimize.brentq(self._R, lo, hi, args=(P,), xtol=1e-15, rtol=4 * np.finfo(float).eps)
        m01, m11, r0, r1, _, _ = self._mats(b)
        det = self.m00 * m11 - m01 * self.m10
        dR = (self._R(b + self.H, P) - self._R(b - self.H, P)) / (2 * self.H)
        dbeta = -det / dR
        Po = (m01 * (r0 - self.m00 * P) + m11 * (r1 - self.m10 * P)) / (m01**2 + m11**2)
        return self._outputs(b, Po, dbeta)


def _time_python(fun: Callable[[float], object], ps: Sequence[float], repeats: int) -> tuple[float, float]:
    """(median, min) over the undisturbed repeats of the mean microseconds per call over ps."""
    ps = [float(x) for x in ps]
    fun(ps[0])  # warm up
    wall, cpu = [], []
    for _ in range(repeats):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        for x in ps:
            fun(x)
        t1 = time.perf_counter_ns()
        c1 = time.thread_time_ns()
        wall.append((t1 - t0) / len(ps) / 1e3)
        cpu.append((c1 - c0) / len(ps) / 1e3)
    med, mn, _ = undisturbed_median(wall, cpu)
    return med, mn


def measure_baselines(scene: Scene, model: Model, generic_double, p: Params, log) -> list[Baseline]:
    """CasADi's Python calls and scipy.optimize, on the double build's grid (errors) and bench grid (timing)."""

    fields = tuple(scene.outputs.fields)
    grid = accuracy.pressure_grid(scene, model, p.grid)
    ref = reference.forward(scene.actuator, grid)  # cached: the double build's accuracy run solved it
    ps = np.linspace(scene.range.p_min, scene.range.p_max, p.py_points)
    c = model.const
    out: list[Baseline] = []

    def err_of(vals: dict, idx=None) -> dict:
        r = ref if idx is None else {k: v[idx] for k, v in ref.items()}
        return {k: reference.normalized_error(vals[k], r[k]) for k in fields}

    # CasADi: Model._contact_fun (rootfinder "newton" + IFT jacobian, MX), all six outputs
    s0m = model._stage0_fun
    if model.has_contact:
        s1m = model._contact_fun
        f = lambda x: s1m(x) if x >= c.P_c else s0m(x)  # noqa: E731
        med, mn = _time_python(f, ps, p.py_repeats)
        fw = model.forward(grid)
        out.append(Baseline(scene.name, "casadi-python: Model._contact_fun",
                            "CasADi Function (rootfinder 'newton' from the safeguarded guess, IFT Jacobian), "
                            "called from Python per pressure", med, mn, err_of(fw), len(grid), len(ps)))
        log(f"{scene.name}: casadi Model._contact_fun from Python: {med:.1f} us per call")
    if generic_double is not None and generic_double.s1 is not None:
        g1, g0 = generic_double.s1, generic_double.s0
        f = lambda x: g1(x) if x >= c.P_c else g0(x)  # noqa: E731
        med, mn = _time_python(f, ps, p.py_repeats)
        ev = evaluate(generic_double, model, grid)
        out.append(Baseline(scene.name, "casadi-python: generic s1",
                            "the generic tier's CasADi Function (fast_newton 2-D, IFT Jacobian), "
                            "called from Python per pressure", med, mn, err_of(ev), len(grid), len(ps)))
        log(f"{scene.name}: casadi generic s1 from Python: {med:.1f} us per call")
    try:
        import scipy  # noqa: F401
    except ImportError:  # pragma: no cover
        log("scipy not installed: scipy baselines skipped")
        return out
    sb = ScipyBaseline(model)
    k = max(2, min(p.scipy_error_points, len(grid)))
    idx = np.unique(np.round(np.linspace(0, len(grid) - 1, k)).astype(int))
    if math.isfinite(c.P_c):
        near = np.nonzero(np.abs(grid - c.P_c) <= abs(c.P_c) * 1e-6 + 1e-300)[0]
        idx = np.unique(np.concatenate([idx, near]))
    for name, fun, what in (
            ("scipy: optimize.root (hybr, 2-D)", sb.root,
             "scipy.optimize.root on (12)-(13) in (beta, P_o), analytic Jacobian, cold start (beta_c, 0), "
             "xtol 1e-14; dbeta/dP by the implicit function theorem"),
            ("scipy: optimize.brentq (scalar)", sb.brentq,
             "scipy.optimize.brentq on R(beta) = det M P - N_i over [beta_c, beta_lock], xtol 1e-15; "
             "dbeta/dP by the IFT with dR/dbeta by a central difference")):
        med, mn = _time_python(fun, ps, p.py_repeats)
        vals = np.array([fun(float(x)) for x in grid[idx]])
        v = {k2: vals[:, FIELDS.index(k2)] for k2 in fields}
        out.append(Baseline(scene.name, name, what, med, mn, err_of(v, idx), len(idx), len(ps)))
        log(f"{scene.name}: {name}: {med:.1f} us per call, error {max(out[-1].errors.values()):.1e}")
    return out


# --------------------------------------------------------------------- run

@dataclass
class Result:
    rows: list[Row]
    baselines: list[Baseline]
    scenes: list[Scene]
    params: Params
    machine: dict
    started: str
    elapsed: float
    figures: dict[str, Path]
    out_path: Path
    load: tuple
    models: dict = field(default_factory=dict)


def _measure_c(row: Row, b: Build, model: Model, tdir: Path, p: Params, avr_ok: bool, log,
               steps: list[str]) -> None:
    """Host error, host bench executable and AVR figures of one emitted tier (thread-safe: subprocesses)."""
    tt = time.monotonic()

    def step(what: str) -> None:
        nonlocal tt
        now = time.monotonic()
        steps.append(f"{what} {now - tt:.1f} s")
        tt = now
    try:
        if b.scene.target.real == "q15":
            _measure_q15(row, b, model, tdir, avr_ok, log, step, steps)
            return
        row.errors, row.grid_n = accuracy.measure_forward(b.scene, model, tdir / "gen", tdir / "host", p.grid)
        step("C + error")
        row.exe = build_bench(b.scene.name, tdir / "gen", tdir / "bench")
        step("bench")
        msg = f"error {row.max_error:.1e} ({row.worst_field}) on {row.grid_n:,} pressures"
        if b.avr and avr_ok:
            row.avr = measure_avr(b.scene, model, tdir / "gen", tdir / "avr", p.avr_grid)
            step("AVR")
            msg += (f"; AVR cycles {row.avr['min']:,.0f}/{row.avr['median']:,.0f}/{row.avr['max']:,.0f}"
                    f", flash {row.avr['flash']:,} B, RAM {row.avr['ram']} B")
        log(f"{row.scene} {b.label}: {row.tier}: {msg} ({', '.join(steps)})")
    except Exception as exc:  # a variant that cannot be built is reported, not fatal
        _fail(row, exc, log, b)


def measure_avr_q15(scene: Scene, model: Model, gen_dir: Path, out_dir: Path) -> dict:
    """measure_avr's figures of a q15 build, at every one of the 65,536 codes (docs/q15.md)."""
    f, _, run = avr_q15.run_codes(scene.name, gen_dir, out_dir)
    fp = verify_avr.model_footprint(scene.name, gen_dir, out_dir)
    cyc, stage = f["cycles"].astype(float), f["stage"]
    scales = contract.read_manifest(gen_dir, scene.name)["q15"]["scales"]
    errs, _ = accuracy.q15_errors(f, accuracy.q15_reference(scene, model), scales, scene.outputs.fields)

    def stats(x):
        return None if len(x) == 0 else {"min": float(np.min(x)), "median": float(np.median(x)),
                                         "max": float(np.max(x))}
    return {"n": len(cyc), **stats(cyc), "stage1": stats(cyc[stage == 1]), "stage0": stats(cyc[stage == 0]),
            "flash": int(fp["flash_bytes"]), "ram": int(fp["ram_bytes"]), "errors": errs,
            "max_error": max(errs.values()), "stack": run.stack_below_call}


def _measure_q15(row: Row, b: Build, model: Model, tdir: Path, avr_ok: bool, log, step, steps) -> None:
    """A q15 row: the error at every code on the host, the AVR at every code (no host bench)."""
    row.errors, lsb, row.grid_n = accuracy.measure_q15(b.scene, model, tdir / "gen", tdir / "host")
    row.tier_info["max LSB"] = round(max(lsb.values()), 2)
    step("C + error")
    msg = f"error {row.max_error:.1e} ({row.worst_field}) at every code"
    if avr_ok:
        row.avr = measure_avr_q15(b.scene, model, tdir / "gen", tdir / "avr")
        step("AVR")
        msg += (f"; AVR cycles {row.avr['min']:,.0f}/{row.avr['median']:,.0f}/{row.avr['max']:,.0f}"
                f", flash {row.avr['flash']:,} B, RAM {row.avr['ram']} B")
    log(f"{row.scene} {b.label}: {row.tier}: {msg} ({', '.join(steps)})")


def _fail(row: Row, exc: Exception, log, b: Build) -> None:
    first = str(exc).splitlines()[0] if str(exc) else ""
    row.failure = f"{type(exc).__name__}: {first}"
    row.exe = None
    log(f"{row.scene} {b.label}: {row.tier}: FAILED {row.failure}")


def _measure_rows(sc: Scene, model: Model, work: Path, p: Params, log, files: dict, avr_ok: bool,
                  pool) -> tuple[list[Row], object, list]:
    """Make and emit every tier of every build (this thread: CasADi); measure them in ``pool``."""

    rows: list[Row] = []
    futures = []
    generic_double = None
    for b in builds_of(sc, p.builds):
        bdir = work / sc.name / b.key
        bdir.mkdir(parents=True, exist_ok=True)
        bench_p = accuracy.pressure_grid(b.scene, model, p.bench_points)
        pf = bdir / "pressures.txt"
        pf.write_text("".join(f"{float(x).hex()}\n" for x in bench_p))
        files[f"{sc.name}/{b.key}"] = pf
        # solve the references here, once: the workers then find them in reference's cache
        t0 = time.monotonic()
        if b.scene.target.real == "q15":
            accuracy.q15_reference(b.scene, model)
        else:
            reference.forward(b.scene.actuator, accuracy.pressure_grid(b.scene, model, p.grid))
        if b.avr and avr_ok and b.scene.target.real != "q15":
            _reference_at(model, accuracy.pressure_grid(b.scene, model, p.avr_grid))
        log(f"{sc.name} {b.label}: references ({time.monotonic() - t0:.1f} s)")
        for name in tier_names(b.scene):
            row = Row(sc.name, b.key, b.label, name, tuple(b.scene.outputs.fields), b.scene.target.max_error)
            rows.append(row)
            tdir = bdir / _slug(name)
            t0 = time.monotonic()
            try:
                tier = make_tier(b.scene, model, name)
                steps = [f"tier {time.monotonic() - t0:.1f} s"]
                row.tier_info = {k: v for k, v in tier.info.items() if isinstance(v, (int, float, str))}
                if b.scene.target.real == "q15":
                    row.tier_info = {"pieces": "/".join(str(1 << sg.shift) for sg in tier.segments),
                                     "table bytes": tier.table_bytes}
                if b.key == "double" and name == "generic":
                    generic_double = tier
                em = build.emit_scene(b.scene, model, tier)
                build.write(em, tdir / "gen")
                row.gen_dir = tdir / "gen"
            except Exception as exc:
                _fail(row, exc, log, b)
                continue
            futures.append(pool.submit(_measure_c, row, b, model, tdir, p, avr_ok, log, steps))
    if generic_double is None and model.has_contact:
        try:
            db = builds_of(sc, ("double",))[0]
            generic_double = make_tier(db.scene, model, "generic")
        except Exception as exc:  # pragma: no cover
            log(f"{sc.name}: generic double tier for the Python baseline failed: {exc}")
    return rows, generic_double, futures


class _MemoTiers:
    """For the length of a run: pure, slow helpers of :mod:`tiers` computed once per argument set.

    ``branch_polynomial(model)`` (a 40-digit sympy derivation, 2-4 s) depends on
    the actuator only and ``choose_guess(model, bp, real, p_max)`` (~1.3 s) on
    the build, yet every newton-based tier of every build recomputes them.
    Arguments are keyed by identity (models, polynomials) or value (numbers,
    strings) and kept alive, so an id is never reused; the originals are
    restored on exit and nothing is cached across runs.
    """

    NAMES = ("branch_polynomial", "choose_guess")

    def __enter__(self):

        self.mod = tiers
        self.orig = {n: getattr(tiers, n) for n in self.NAMES if callable(getattr(tiers, n, None))}
        for n, f in self.orig.items():
            setattr(tiers, n, self._memo(f))
        return self

    @staticmethod
    def _memo(f):
        cache: dict = {}

        def key_of(x):
            return ("v", x) if isinstance(x, (int, float, str, bool, type(None))) else ("id", id(x))

        def memo(*args, **kwargs):
            key = tuple(key_of(x) for x in args) + tuple((k, key_of(v)) for k, v in sorted(kwargs.items()))
            if key not in cache:
                cache[key] = (args, kwargs, f(*args, **kwargs))
            return cache[key][2]
        memo.__doc__, memo.__name__, memo.__wrapped__ = f.__doc__, f.__name__, f
        return memo

    def __exit__(self, *exc):
        for n, f in self.orig.items():
            setattr(self.mod, n, f)
        return False


def default_specs() -> list[str]:
    """The shipped single-actuator scenes (an end-effector scene has no tiers to compare)."""
    try:
        return scene_mod.shipped("actuator")
    except TypeError:  # an older scene module without kinds
        return scene_mod.shipped()


def load_scenes(specs: Iterable | None, log=_stderr) -> list[Scene]:
    """Scenes of ``specs`` (paths, shipped names, Scene objects; default: :func:`default_specs`).

    Anything that is not a single-actuator :class:`Scene` (an end-effector scene) is
    reported and left out; none left is a :class:`SceneError`.
    """
    specs = list(specs) if specs else default_specs()
    scenes = []
    for s in specs:
        sc = s if isinstance(s, Scene) else scene_mod.load(s)
        if isinstance(sc, Scene):
            scenes.append(sc)
        else:
            log(f"{getattr(sc, 'name', s)}: skipped, not a single-actuator scene ({type(sc).__name__})")
    if not scenes:
        raise scene_mod.SceneError("bench: no single-actuator scene to measure")
    names = [sc.name for sc in scenes]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise scene_mod.SceneError(f"bench: two scenes named {dup[0]!r} ({', '.join(sc.source for sc in scenes if sc.name == dup[0])}): "
                                   "the report and the figures are per scene name")
    return scenes


def run(specs: Iterable | None = None, out_path: Path | str = "docs/bench.md", quick: bool = False, *,
        params: Params | None = None, work_dir: Path | str | None = None,
        log: Callable[[str], None] | None = None, echo: bool = True) -> Result:
    """Measure, print the table, write the report and the figures; return everything measured."""
    p = params or (QUICK if quick else FULL)
    log = _Clock(log or _stderr)
    scenes = load_scenes(specs, log)
    started = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    load0 = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    t_start = time.monotonic()
    avr_ok = True
    try:

        verify_avr.check_toolchain()
    except Exception as exc:
        avr_ok = False
        log(f"AVR measurements skipped: {exc}")
    rows: list[Row] = []
    baselines: list[Baseline] = []
    files: dict[str, Path] = {}
    with tempfile.TemporaryDirectory(prefix="mpam_bench_") as tmp, _MemoTiers():
        work = Path(work_dir) if work_dir is not None else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        models: dict[str, Model] = {}
        generic: dict[str, object] = {}
        futures = []
        with concurrent.futures.ThreadPoolExecutor(max_workers=max(2, min(4, os.cpu_count() or 1))) as pool:
            for sc in scenes:
                log(f"{sc.name}: model ({sc.source}); tiers: {', '.join(tier_names(sc))}")
                models[sc.name] = Model(sc)
                r, generic[sc.name], f = _measure_rows(sc, models[sc.name], work, p, log, files, avr_ok, pool)
                rows += r
                futures += f
            for f in futures:
                f.result()
        for sc in scenes:  # after the compilers and simavr are done: the Python timings run alone
            log(f"{sc.name}: Python baselines ...")
            db = builds_of(sc, ("double",))[0]
            baselines += measure_baselines(db.scene, models[sc.name], generic[sc.name], p, log)
        log(f"host timing: {sum(1 for r in rows if r.exe)} benches, {p.rounds} rounds round-robin, "
            f"{p.repeats} repeats of ~{p.target_ms} ms each")
        time_round_robin(rows, files, p, log)
    out = Path(out_path)
    fig_dir = out.parent / "figures"
    figures = {}
    for sc in scenes:
        figures[sc.name] = plot_pareto(sc, [r for r in rows if r.scene == sc.name],
                                       [b for b in baselines if b.scene == sc.name],
                                       fig_dir / f"bench_{sc.name}.png")
        log(f"{sc.name}: wrote {figures[sc.name]}")
    load1 = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    res = Result(rows, baselines, scenes, p, machine_info(avr_ok), started, time.monotonic() - t_start,
                 figures, out, (load0, load1), models)
    text = render_markdown(res)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    if echo:
        print(render_tables(res))
    log(f"wrote {out}")
    return res


def main(specs: Iterable | None = None, out_path: Path | str = "docs/bench.md", quick: bool = False) -> int:
    """Entry point of ``python -m mpam_codegen bench``: returns the exit status (0)."""
    run(specs, out_path, quick)
    return 0


# ------------------------------------------------------------------ machine

def _cmd(args: list[str]) -> str:
    try:
        proc = runner.run(args, timeout=30)
    except (runner.ToolMissing, runner.Timeout):
        return ""
    return proc.stdout.strip() if proc.returncode == 0 else ""


def machine_info(avr: bool = True) -> dict:
    info = {"platform": platform.platform(), "machine": platform.machine(),
            "python": platform.python_version(), "cpu_count": os.cpu_count()}
    lscpu = _cmd(["lscpu"])
    keep = ("Model name", "Vendor ID", "CPU(s)", "Thread(s) per core", "Core(s) per socket",
            "CPU max MHz", "CPU MHz", "BogoMIPS", "L1d cache", "L2 cache", "L3 cache", "Hypervisor vendor")
    cpu = {}
    for line in lscpu.splitlines():
        k, _, v = line.partition(":")
        if k.strip() in keep and k.strip() not in cpu:
            cpu[k.strip()] = v.strip()
    info["lscpu"] = cpu
    info["gcc"] = (_cmd(["gcc", "--version"]).splitlines() or ["unknown"])[0]
    vers = {}
    for mod in ("numpy", "scipy", "casadi", "mpmath", "matplotlib"):
        try:
            vers[mod] = __import__(mod).__version__
        except Exception:
            vers[mod] = "-"
    info["packages"] = vers
    if avr:
        try:

            info["avr"] = toolchain_versions()
        except Exception:
            info["avr"] = {"avr-gcc": _cmd(["avr-gcc", "-dumpversion"]) or "unknown"}
    return info


# -------------------------------------------------------------------- report

def _e(x) -> str:
    if x is None:
        return "-"
    if not math.isfinite(x):
        return str(x)
    return f"{x:.1e}"


def _n(x, d=0) -> str:
    if x is None:
        return "-"
    return f"{x:,.{d}f}"


def _ns(x) -> str:
    if x is None:
        return "-"
    return f"{x:,.1f}" if x < 1000 else f"{x:,.0f}"


def _ratio(x, ref) -> str:
    if x is None or ref is None or ref == 0:
        return "-"
    return f"{x / ref:.3g}"


def _generic(rows: Sequence[Row], row: Row) -> Row | None:
    return next((r for r in rows if r.scene == row.scene and r.build == row.build and r.tier == "generic"
                 and not r.failure), None)


MAIN_HEAD = ("| scene | build | tier | max norm. error (field) | budget | host ns/call median (min) "
             "| host × generic | AVR cycles min / median / max | AVR × generic (median / max) | flash B | RAM B |")
MAIN_RULE = "|---|---|---|---|--:|--:|--:|--:|--:|--:|--:|"


def main_row(rows: Sequence[Row], r: Row) -> str:
    if r.failure:
        return f"| {r.scene} | {r.build_label} | {r.tier} | failed: {r.failure} | | | | | | | |"
    g = _generic(rows, r)
    h = r.host
    host = f"{_ns(h['median_ns'])} ({_ns(h['min_ns'])})" if h else "-"
    hr = _ratio(h["median_ns"], g.host["median_ns"]) if h and g and g.host else "-"
    a = r.avr
    avr = f"{_n(a['min'])} / {_n(a['median'])} / {_n(a['max'])}" if a else "-"
    ar = (f"{_ratio(a['median'], g.avr['median'])} / {_ratio(a['max'], g.avr['max'])}"
          if a and g and g.avr else "-")
    ok = "" if r.max_error is None or r.max_error <= r.budget else " ✗"
    return (f"| {r.scene} | {r.build_label} | {r.tier} | {_e(r.max_error)} ({r.worst_field}){ok} "
            f"| {_e(r.budget)} | {host} | {hr} | {avr} | {ar} | {_n(a['flash']) if a else '-'} "
            f"| {_n(a['ram']) if a else '-'} |")


BASE_HEAD = ("| scene | baseline | µs/call median (min) | × generic C (double) | max norm. error (field) "
             "| error on |")
BASE_RULE = "|---|---|--:|--:|---|--:|"


def base_row(rows: Sequence[Row], b: Baseline) -> str:
    g = next((r for r in rows if r.scene == b.scene and r.build == "double" and r.tier == "generic"
              and r.host), None)
    ratio = _ratio(b.us_median * 1e3, g.host["median_ns"]) if g else "-"
    wf = max(b.errors, key=b.errors.get)
    return (f"| {b.scene} | {b.name} | {b.us_median:,.1f} ({b.us_min:,.1f}) | {ratio} "
            f"| {_e(b.max_error)} ({wf}) | {b.error_points:,} |")


def render_tables(res: Result) -> str:
    lines = [MAIN_HEAD, MAIN_RULE] + [main_row(res.rows, r) for r in res.rows]
    lines += ["", BASE_HEAD, BASE_RULE] + [base_row(res.rows, b) for b in res.baselines]
    return "\n".join(lines)


def _verdict(value: float, target: float, unit: str, fmt=_n) -> str:
    if value <= target:
        return (f"**met**: {fmt(value)} {unit}, {fmt(target - value)} {unit} under the target "
                f"({value / target:.0%} of it)")
    return (f"**not met**: {fmt(value)} {unit}, {fmt(value - target)} {unit} over the target "
            f"({value / target:.2f}× it)")


def targets(res: Result) -> list[str]:
    """One bullet per target and scene: met or not, and by how much."""
    T = TARGETS
    out = []
    for sc in res.scenes:
        rows = [r for r in res.rows if r.scene == sc.name and not r.failure]
        # 1. AVR, float, dl + ddl_dp
        t = T["avr_dl"]
        cands = [r for r in rows if r.build in ("float-dl",) or (r.build == "float" and r.fields == DL_FIELDS)]
        cands = [r for r in cands if r.avr]
        ok = [r for r in cands if r.max_error is not None and r.max_error <= t["error"]
              and r.avr["max_error"] <= t["error"]]
        head = (f"- **{sc.name}, ATmega2560, float, fields dl and ddl_dp: ≤ {t['cycles']:,} cycles worst case "
                f"at normalized error ≤ {t['error']:g}**: ")
        if not cands:
            out.append(head + "not measured.")
        elif not ok:
            best = min(cands, key=lambda r: r.max_error)
            out.append(head + f"**not met**: no tier reaches the error (best {best.tier}: {_e(best.max_error)}).")
        else:
            best = min(ok, key=lambda r: r.avr["max"])
            out.append(head + f"fastest tier within the error: `{best.tier}`, error {_e(best.max_error)} "
                       f"(AVR grid {_e(best.avr['max_error'])}); " + _verdict(best.avr["max"], t["cycles"], "cycles")
                       + "." + _others(ok, best, "avr"))
        # 2. AVR, float, six fields, exact newton
        t = T["avr_newton6"]
        head = f"- **{sc.name}, ATmega2560, float, all six fields, the exact `newton` tier: ≤ {t['cycles']:,} cycles worst case**: "
        nr = next((r for r in rows if r.build == "float" and r.tier == "newton" and r.avr), None)
        if nr is None or tuple(nr.fields) != FIELDS:
            out.append(head + "not measured" + (" (the scene does not have all six fields)." if nr else "."))
        else:
            within = "within" if nr.max_error <= nr.budget else "**outside**"
            out.append(head + _verdict(nr.avr["max"], t["cycles"], "cycles")
                       + f"; error {_e(nr.max_error)}, {within} the scene's budget {nr.budget:g}.")
        # 2b. AVR, q15 (16-bit fixed point), dl + ddl_dp and all six fields
        for key, fields_txt, build_keys in (("avr_q15_dl", "fields dl and ddl_dp", ("q15-dl",)),
                                            ("avr_q15_6", "all six fields", ("q15",))):
            t = T[key]
            cands = [r for r in rows if r.build in build_keys and r.avr
                     and (key == "avr_q15_dl" or tuple(r.fields) == FIELDS)]
            if key == "avr_q15_dl":
                cands += [r for r in rows if r.build == "q15" and r.fields == DL_FIELDS and r.avr]
            ok = [r for r in cands if r.max_error <= t["error"] and r.avr["max_error"] <= t["error"]]
            head = (f"- **{sc.name}, ATmega2560, q15 (16-bit fixed point), {fields_txt}: ≤ {t['cycles']:,} cycles "
                    f"worst case at normalized error ≤ {t['error']:g}** (every one of the 65,536 codes): ")
            if not cands:
                out.append(head + "not measured.")
            elif not ok:
                best = min(cands, key=lambda r: r.max_error)
                out.append(head + f"**not met**: no q15 build reaches the error (best {best.tier}: "
                           f"{_e(best.max_error)}).")
            else:
                best = min(ok, key=lambda r: r.avr["max"])
                out.append(head + f"fastest within the error: `{best.tier}`, error {_e(best.max_error)} "
                           f"(on the AVR's own outputs {_e(best.avr['max_error'])}), flash {_n(best.avr['flash'])} B; "
                           + _verdict(best.avr["max"], t["cycles"], "cycles") + "." + _others(ok, best, "avr"))
        # 3. host, double, all fields
        t = T["host_double"]
        head = (f"- **{sc.name}, host, double, all fields: ≤ {t['ns']:g} ns per forward+Jacobian at normalized "
                f"error ≤ {t['error']:g}**: ")
        cands = [r for r in rows if r.build == "double" and r.host]
        ok = [r for r in cands if r.max_error <= t["error"]]
        if tuple(sc.outputs.fields) != FIELDS:
            head += "(the scene's fields only) "
        if not cands:
            out.append(head + "not measured.")
        elif not ok:
            out.append(head + "**not met**: no tier reaches the error.")
        else:
            best = min(ok, key=lambda r: r.host["median_ns"])
            out.append(head + f"fastest tier within the error: `{best.tier}`, error {_e(best.max_error)}; "
                       + _verdict(best.host["median_ns"], t["ns"], "ns", fmt=lambda v: f"{v:,.1f}")
                       + f" (median of the undisturbed repeats; min {best.host['min_ns']:.1f} ns, raw median "
                       f"{best.host['raw_median_ns']:.1f} ns, CPU time {best.host['cpu_median_ns']:.1f} ns)."
                       + _others(ok, best, "host"))
        # 4. generic baseline vs the figures of the issue
        t = T["generic_ref"]
        gf = next((r for r in rows if r.build == "float" and r.tier == "generic"), None)
        gd = next((r for r in rows if r.build == "double" and r.tier == "generic"), None)
        parts = []
        if gf and gf.avr:
            a = gf.avr
            s1 = a.get("stage1")
            s1t = (f", in contact only {_n(s1['min'])} / {_n(s1['median'])} / {_n(s1['max'])}" if s1 else "")
            parts.append(f"AVR float {_n(a['min'])} / {_n(a['median'])} / {_n(a['max'])} cycles (min / median / max "
                         f"over the grid{s1t}; issue: {t['min']:,} / {t['median']:,} / {t['max']:,}; median ratio "
                         f"{a['median'] / t['median']:.2f})")
        for lab, r in (("double", gd), ("float", gf)):
            if r and r.host:
                parts.append(f"host {lab} {r.host['median_ns']:,.0f} ns (issue: ~{t['host_ns']:,.0f} ns, ratio "
                             f"{r.host['median_ns'] / t['host_ns']:.2f})")
        out.append(f"- **{sc.name}, the generic baseline** (figures of the issue, to compare, not a target): "
                   + ("; ".join(parts) if parts else "not measured") + ".")
    return out


def _others(ok: Sequence[Row], best: Row, what: str) -> str:
    rest = [r for r in ok if r is not best]
    if not rest:
        return ""
    if what == "avr":
        txt = ", ".join(f"`{r.tier}` {_n(r.avr['max'])}" for r in sorted(rest, key=lambda r: r.avr["max"]))
        return f" Other tiers within the error (worst-case cycles): {txt}."
    txt = ", ".join(f"`{r.tier}` {r.host['median_ns']:,.1f}" for r in sorted(rest, key=lambda r: r.host["median_ns"]))
    return f" Other tiers within the error (ns): {txt}."


def render_markdown(res: Result) -> str:
    p, m = res.params, res.machine
    out_dir = res.out_path.parent
    given = [s.name if s.source.startswith("scenes/") else s.source for s in res.scenes]
    specs = "" if given == default_specs() else " ".join(f"--scene {g}" for g in given)
    cmd = REGENERATE + (f" {specs}" if specs else "") + (" --quick" if p.quick else "") + (
        f" --out {res.out_path}" if str(res.out_path) != "docs/bench.md" else "")
    lines = [
        "# Benchmark: accuracy and speed of every tier",
        "",
        f"> **Measured report: do not edit by hand.** Written by `{REGENERATE}` (mpam_codegen/bench.py) "
        f"on {res.started} in {res.elapsed / 60:.1f} min; rerun it after changing the generator.",
        "",
    ]
    if p.quick:
        lines += ["> **Quick mode** (`--quick`): small grids, few repeats. The errors are *not* the "
                  "10,001-pressure figures of MODEL.md section 9 and the timings are rough.", ""]
    lines += [
        "Regenerate with",
        "",
        "```sh",
        cmd,
        "```",
        "",
        "(`--scene` is repeatable, the default is every shipped scene; `--quick` for a smoke run.)",
        "",
        "## Targets",
        "",
        "Reported here, never asserted by the tests (timings depend on the machine).",
        "",
    ]
    lines += targets(res)
    lines += ["", "## Results", "", MAIN_HEAD, MAIN_RULE] + [main_row(res.rows, r) for r in res.rows]
    lines += [
        "",
        "Builds of each scene: **float** (the scene's fields in float, as on the ATmega2560), **double** (the "
        "same fields in double, host only), **float, dl+ddl_dp** (only the displacement and its "
        "derivative), and **q15** / **q15, dl+ddl_dp** (the same in 16-bit fixed point, docs/q15.md: "
        "uint16 code in, int16 fields out; its tiers are the piece widths, `q15` = pieces of 256 codes; error "
        "and AVR cycles at every one of the 65,536 codes; no host timing, the host bench is a float bench). "
        "Error: the worst field's normalized error of the host C, ✗ where it exceeds the build's "
        "budget (the scene's `max_error` for float, 1e-12 for double, 5e-5 for q15). Host: ns per `<name>_forward` call, "
        "median (min) over the undisturbed repeats of all rounds. `× generic`: this tier's figure divided by the `generic` tier's in the "
        "same build (below 1 is faster). AVR cycles over the AVR grid; flash and RAM of the model code alone.",
        "",
    ]
    for sc in res.scenes:
        fig = res.figures.get(sc.name)
        if fig is not None:
            rel = os.path.relpath(fig, out_dir)
            lines += [f"![Pareto plot, {sc.name}]({rel})", "",
                      f"[{rel}]({rel}): normalized error (worst field) against worst-case AVR cycles (left; "
                      "the marker is the worst case, the bar reaches back to the median) and host ns per call "
                      "(right; Python baselines in black), log-log. Colour: tier; marker: build; the grey line "
                      "of a build joins its Pareto-optimal tiers; the solid horizontal line is the scene's "
                      "max_error budget, the other lines the targets.", ""]
    lines += ["## Baselines", "", BASE_HEAD, BASE_RULE] + [base_row(res.rows, b) for b in res.baselines]
    lines += [""]
    for b in res.baselines:
        if b.scene == res.scenes[0].name:
            lines.append(f"- {b.name}: {b.what}; timed over {b.time_points} pressures evenly spaced over the "
                         "range (the contact stage is the Function; below P_c the stage-0 Function / closed form), "
                         f"{p.py_repeats} repeats, median of the mean per call over the undisturbed repeats.")
    lines += ["", "`× generic C (double)`: Python µs per call divided by the generic tier's C double ns per call.",
              "", "## Details", "", "Normalized error per field (host C, on the full grid):", ""]
    all_f = [f for f in FIELDS if any(f in r.fields for r in res.rows)]
    lines += ["| scene | build | tier | grid | " + " | ".join(all_f) + " |",
              "|---|---|---|--:|" + "--:|" * len(all_f)]
    for r in res.rows:
        if r.failure:
            continue
        lines.append(f"| {r.scene} | {r.build_label} | {r.tier} | {r.grid_n:,} | "
                     + " | ".join(_e(r.errors.get(f)) for f in all_f) + " |")
    lines += ["", "AVR (float builds on the AVR grid, q15 builds at every code):", "",
              "| scene | build | tier | pressures | stage-1 cycles min / median / max | stage-0 median "
              "| max norm. error on the AVR grid | stack B | tier info |",
              "|---|---|---|--:|--:|--:|--:|--:|---|"]
    for r in res.rows:
        if not r.avr:
            continue
        a = r.avr
        s1 = a["stage1"]
        s1t = f"{_n(s1['min'])} / {_n(s1['median'])} / {_n(s1['max'])}" if s1 else "-"
        info = ", ".join(f"{k} {v:.2g}" if isinstance(v, float) else f"{k} {v}" for k, v in r.tier_info.items())
        lines.append(f"| {r.scene} | {r.build_label} | {r.tier} | {a['n']} | {s1t} | "
                     f"{_n(a['stage0']['median']) if a['stage0'] else '-'} | {_e(a['max_error'])} | {a['stack']} "
                     f"| {info} |")
    lines += ["", "Host timing: the reported median is over the undisturbed repeats of all rounds (wall time ≤ "
              f"{UNDISTURBED} × the repeat's process CPU time); beside it the raw figure (median of the per-round "
              "medians of every repeat), the median CPU time per call, and the per-round medians with their "
              "spread (max − min) / raw median. A raw median far above the CPU time means other jobs took the CPU.",
              "", "| scene | build | tier | undisturbed repeats | median ns (undisturbed) | raw median ns "
              "| CPU-time median ns | round medians, ns | spread |",
              "|---|---|---|--:|--:|--:|--:|---|--:|"]
    for r in res.rows:
        if r.host:
            h = r.host
            lines.append(f"| {r.scene} | {r.build_label} | {r.tier} | {h['undisturbed']}/{h['repeats_total']} "
                         f"| {_ns(h['median_ns'])} | {_ns(h['raw_median_ns'])} | {_ns(h['cpu_median_ns'])} | "
                         + ", ".join(f"{x:.1f}" for x in h["round_medians"]) + f" | {h['spread']:.0%} |")
    lines += ["", "## How each figure was measured", ""]
    lines += [
        f"- **Code**: each tier's C emitted by mpam_codegen {__version__} with `build.emit_scene` (what "
        "`python -m mpam_codegen build` writes) for each build of the scene (`Scene.changed` of `[target] real` "
        "and `[outputs] fields`; the tier is made for that build, so a float build may use fewer Newton steps "
        "than a double one). Tiers: `generic` plus every name `tiers.tier_variants(scene)` lists "
        "(`generic` and `newton` when it does not exist).",
        f"- **Error** (MODEL.md section 9): `accuracy.measure_forward`: the host harness (gcc -O2, "
        f"mpam_codegen/targets/host) evaluates the C on `accuracy.pressure_grid` ({p.grid:,} evenly spaced pressures over "
        "[p_min, p_max] in the build's real type, plus P_c and one ulp either side); max|y − y_ref| / max|y_ref| "
        "per field against the mpmath reference (34 digits, `reference.forward`). A float build is compared as "
        "float C. A q15 build (docs/q15.md): `accuracy.measure_q15`, every one of the 65,536 codes against "
        "the reference at its pressure, raw x scale; the AVR runs every code too "
        "(`targets.avr.q15.run_codes`).",
        f"- **Host time**: `mpam_codegen/targets/host/bench.c`, built by `mpam_codegen.targets.host.build_bench` with "
        f"`{m.get('gcc', 'gcc')}` at `-O2 -std=c99` (no `-march`: generic x86-64) against the same emitted C. It "
        f"calls `<name>_forward` once per pressure over {p.bench_points:,} pressures of the build's grid (sorted, "
        f"as a control loop sweeping the range sees them), R passes per repeat with R calibrated to "
        f"~{p.target_ms} ms per repeat, {p.repeats} repeats per process (CLOCK_MONOTONIC, one untimed warm-up "
        "pass), every field summed into a volatile sink; each repeat's wall time (CLOCK_MONOTONIC) and process "
        "CPU time (CLOCK_PROCESS_CPUTIME_ID) are printed. Every bench of every scene, build and tier runs once "
        f"per round, round-robin (start rotated), {p.rounds} rounds, so that noise hits all of them alike. The "
        f"figure is the median wall time per call over the {p.rounds} × {p.repeats} repeats, keeping the "
        f"undisturbed ones (wall ≤ {UNDISTURBED} × CPU time: the process was not descheduled; all of them when "
        "fewer than 5 are), (min) the fastest; the raw median of every repeat is in Details. The time is the "
        "whole call: range and non-finite checks, stage choice, the solve, value and Jacobian.",
        f"- **AVR cycles**: the same C compiled by avr-gcc `-Os -mmcu=atmega2560` into mpam_codegen/targets/avr/harness.c "
        f"(`verify_avr.build_firmware`), run in simavr (`verify_avr.run_firmware_report`) on "
        f"`accuracy.pressure_grid(scene, model, {p.avr_grid})` (float pressures, both ends, P_c and its "
        "neighbours). Timer1 at clk/1 around one call through a volatile function pointer, minus an empty "
        "call's count and the harness's own overflow interrupts: exact and repeatable. Worst case = the "
        "maximum over that grid. The AVR's outputs are also compared with the reference on that grid "
        "(error on the AVR grid, Details).",
        "- **Flash / RAM**: `verify_avr.model_footprint`: the model object alone (the generated .c with the "
        "same flags), flash = .text + .rodata + .data initialisers, static RAM = .data + .rodata + .bss.",
        f"- **Python baselines**: in this process, `time.perf_counter_ns` around {p.py_points} calls (pressures "
        f"evenly spaced over the range), {p.py_repeats} repeats, median (min) of the mean µs per call over the "
        "undisturbed repeats (wall ≤ 1.02 × `time.thread_time_ns`). CasADi: "
        "the Function called with a Python float (returns DM), value and Jacobian in one call. scipy: "
        "`ScipyBaseline` in mpam_codegen/bench.py, MODEL.md sections 2-4 in plain Python floats. Errors: "
        "the CasADi Functions on the double build's full grid (mapped), scipy on a subsample of it "
        f"(~{p.scipy_error_points:,} pressures, P_c included).",
        "",
        "## Machine",
        "",
        f"- Platform: {m['platform']} ({m['machine']}), {m['cpu_count']} CPUs visible, Python {m['python']}",
    ]
    for k, v in m.get("lscpu", {}).items():
        lines.append(f"- lscpu {k}: {v}")
    lines.append(f"- Host compiler: {m.get('gcc')}")
    if m.get("avr"):
        lines.append("- AVR toolchain: " + ", ".join(f"{k} {v}" for k, v in m["avr"].items()))
    lines.append("- Python packages: " + ", ".join(f"{k} {v}" for k, v in m.get("packages", {}).items()))
    (l0, l1) = res.load
    lines.append(f"- Load average (1, 5, 15 min) at start {', '.join(f'{x:.2f}' for x in l0)}; at end "
                 f"{', '.join(f'{x:.2f}' for x in l1)}. The machine was shared: other jobs inflate every figure "
                 "alike (round-robin), so compare ratios rather than absolute ns.")
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------- plot

_MARK = {"float": "o", "double": "s", "float-dl": "^", "q15": "D", "q15-dl": "v"}
_LS = {"float": ":", "double": "--", "float-dl": "-.", "q15": "-", "q15-dl": (0, (5, 1))}
_BASE_MARK = ("x", "+", "1", "*", "d", "p")
ERR_FLOOR = 1e-17


def _pareto(points: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Non-dominated (cost, error) points, by increasing cost."""
    pts = sorted(points)
    front, best = [], math.inf
    for x, y in pts:
        if y < best:
            front.append((x, y))
            best = y
    return front


def plot_pareto(scene: Scene, rows: Sequence[Row], baselines: Sequence[Baseline], path: Path) -> Path:
    """Error (worst field, log) against worst-case AVR cycles (log) and host ns (log); PNG.

    Colour: the tier; marker: the build; the dotted/dashed line of a build joins its
    Pareto-optimal tiers.  Left, the bar of a point spans the median to the
    worst case (the marker) over the AVR grid.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(13, 5.6), dpi=110)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    budget = scene.target.max_error
    builds: dict[str, str] = {}
    tiers: list[str] = []
    for r in rows:
        builds.setdefault(r.build, r.build_label)
        if r.tier not in tiers:
            tiers.append(r.tier)
    cmap = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
            "tab:olive", "tab:cyan", "tab:gray", "gold", "navy", "lime", "teal", "maroon", "black"]
    col = {t: cmap[i % len(cmap)] for i, t in enumerate(tiers)}

    def err(r):
        return max(r.max_error, ERR_FLOOR)

    for bk in builds:
        ok = [r for r in rows if r.build == bk and not r.failure]
        ra = [r for r in ok if r.avr]
        for r in ra:
            ax1.errorbar([r.avr["max"]], [err(r)], xerr=[[r.avr["max"] - r.avr["median"]], [0]],
                         fmt=_MARK.get(bk, "o"), color=col[r.tier], ms=7, capsize=2, elinewidth=1, alpha=0.9)
        fr = _pareto([(r.avr["max"], err(r)) for r in ra])
        if len(fr) > 1:
            ax1.plot(*zip(*fr), ls=_LS.get(bk, ":"), color="0.4", lw=1)
        rh = [r for r in ok if r.host]
        for r in rh:
            ax2.plot([r.host["median_ns"]], [err(r)], _MARK.get(bk, "o"), color=col[r.tier], ms=7, alpha=0.9)
        fr = _pareto([(r.host["median_ns"], err(r)) for r in rh])
        if len(fr) > 1:
            ax2.plot(*zip(*fr), ls=_LS.get(bk, ":"), color="0.4", lw=1)
    base_handles = []
    for i, b in enumerate(baselines):
        m = _BASE_MARK[i % len(_BASE_MARK)]
        ax2.plot([b.us_median * 1e3], [max(b.max_error, ERR_FLOOR)], m, color="black", ms=8, mew=1.5)
        base_handles.append(Line2D([], [], marker=m, color="black", ls="none", mew=1.5,
                                   label=b.name + " (double)"))
    for ax in (ax1, ax2):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.axhline(budget, color="black", lw=1.2)
        ax.grid(True, which="both", alpha=0.25)
        ax.set_ylabel("normalized error, worst field")
    ax2.axhline(TARGETS["host_double"]["error"], color="black", lw=0.8, ls="--")
    ax2.axvline(TARGETS["host_double"]["ns"], color="black", lw=0.8, ls="-.")
    ax1.axvline(TARGETS["avr_dl"]["cycles"], color="black", lw=0.8, ls="-.")
    ax1.axvline(TARGETS["avr_newton6"]["cycles"], color="black", lw=0.8, ls=(0, (1, 3)))
    ax1.axvline(TARGETS["avr_q15_dl"]["cycles"], color="tab:gray", lw=0.8, ls="-.")
    ax1.axvline(TARGETS["avr_q15_6"]["cycles"], color="tab:gray", lw=0.8, ls=(0, (1, 3)))
    if any(r.build.startswith("q15") for r in rows):
        ax1.axhline(Q15_BUDGET, color="tab:gray", lw=1.0)
    ax1.set_xlabel("ATmega2560 cycles per forward+Jacobian, worst case (bar: from the median); simavr")
    ax2.set_xlabel("host ns per forward+Jacobian (gcc -O2, median)")
    ax1.set_title(f"{scene.name}: ATmega2560 (float and q15 builds)")
    ax2.set_title(f"{scene.name}: host")
    tier_h = [Line2D([], [], marker="o", color=col[t], ls="none", label=t) for t in tiers]
    build_h = [Line2D([], [], marker=_MARK.get(k, "o"), color="0.3", ls=_LS.get(k, ":"), label=v)
               for k, v in builds.items()]
    ref_h = [Line2D([], [], color="black", lw=1.2, label=f"scene max_error = {budget:g}")]
    leg1 = ax1.legend(handles=tier_h, title="tier", fontsize=7, title_fontsize=8, loc="upper right")
    ax1.add_artist(leg1)
    avr_builds = {r.build for r in rows if r.avr}
    build_avr_h = [h for h, k in zip(build_h, builds) if k in avr_builds]
    ax1.legend(handles=build_avr_h + ref_h + [
        Line2D([], [], color="black", lw=0.8, ls="-.", label=f"dl+ddl_dp target {TARGETS['avr_dl']['cycles']:,} cycles"),
        Line2D([], [], color="black", lw=0.8, ls=(0, (1, 3)),
               label=f"newton target {TARGETS['avr_newton6']['cycles']:,} cycles"),
        Line2D([], [], color="tab:gray", lw=0.8, ls="-.", label=f"q15 dl+ddl_dp target {TARGETS['avr_q15_dl']['cycles']:,}"),
        Line2D([], [], color="tab:gray", lw=0.8, ls=(0, (1, 3)), label=f"q15 six fields target "
               f"{TARGETS['avr_q15_6']['cycles']:,}"),
        Line2D([], [], color="tab:gray", lw=1.0, label=f"q15 max_error = {Q15_BUDGET:g}")],
        title="build (line: Pareto front)", fontsize=7, title_fontsize=8, loc="center right")
    host_builds = {r.build for r in rows if r.host}
    ax2.legend(handles=[h for h, k in zip(build_h, builds) if k in host_builds] + base_handles + ref_h + [
        Line2D([], [], color="black", lw=0.8, ls="--", label=f"double target error {TARGETS['host_double']['error']:g}"),
        Line2D([], [], color="black", lw=0.8, ls="-.", label=f"double target {TARGETS['host_double']['ns']:g} ns")],
        fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    return path
