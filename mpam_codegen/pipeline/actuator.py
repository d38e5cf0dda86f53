"""``build``: scene -> model -> tier -> emitted C -> host-measured error -> files.

This module only strings the steps together, in the one direction the data
flows; each step is its own module.
"""
from __future__ import annotations

import hashlib
import os
import pickle
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi
import jinja2
import numpy as np
import sympy

from mpam_codegen import targets
from mpam_codegen.check import cost as cost_model
from mpam_codegen.check import exhaustive
from mpam_codegen.check.accuracy import contact_start, forward_ends, measure_forward, measure_q15
from mpam_codegen.emit.actuator import Emitted, emit_scene, write
from mpam_codegen.physics.model import Model
from mpam_codegen.pipeline.files import write_pair
from mpam_codegen.spec import Scene, SceneError
from mpam_codegen.targets import runner
from mpam_codegen.tiers import Tier, make_tier
from mpam_codegen.tiers.q15 import SHIFTS as Q15_SHIFTS


def _candidates(scene: Scene, model: Model) -> list[str]:
    if scene.target.real == "q15":
        # auto never changes a scene's real type (the API); a q15 scene picks among q15 builds
        return ["q15"] + [f"q15:{s}" for s in Q15_SHIFTS]
    names = ["surrogate", "newton"]
    if model.has_contact:
        base = make_tier(scene, model, "newton")
        names += [f"newton:{k}" for k in range(0, base.info["auto_iterations"])]
    return names


@dataclass
class Candidate:
    """One tier ``auto`` considered: its host-measured error and its static cost estimate."""

    name: str
    tier: Tier
    errors: dict
    n: int  # pressures the error was measured on
    err: float  # the worst field's normalized error
    cost: float | None = None  # static estimate (AVR cycles for float scenes, host weights for double)
    txt: str = ""  # the estimate, as the header states it
    short: str = ""
    errors_lsb: dict | None = None  # q15: the errors in LSB of each field
    flash: int = 0  # q15: bytes of tables (the tie-break between equally fast candidates)

    @property
    def eligible(self) -> bool:
        """Met the error budget and has a cost estimate: auto may choose it."""
        return self.cost is not None


def _round_estimate(x: float) -> str:
    """An estimate to the nearest 100 cycles, with thousands separators (``6,600``)."""
    return f"{int(round(x, -2)):,}"


def start_values(scene: Scene, model: Model, work: Path) -> dict | None:
    """The surrogate's start at P_C from stage 0's emitted code (:func:`~mpam_codegen.check.accuracy.contact_start`)."""
    if scene.target.real == "q15" or not (model.has_contact and scene.range.p_min < model.const.P_c
                                          <= scene.range.p_max):
        return None  # (a q15 build has no surrogate)
    em = emit_scene(scene, model, make_tier(scene, model, "newton:0"))
    write(em, work / "s0" / "gen")
    return contact_start(scene, model, work / "s0" / "gen", work / "s0" / "build")


def auto_candidates(scene: Scene, model: Model, work: Path, log) -> list[Candidate]:
    """Every candidate of ``auto``: its C's error measured on the host, its cost estimated statically.

    The cost is the static cost model's (:mod:`mpam_codegen.check.cost`): for float scenes the
    worst case of ``<name>_forward`` in AVR cycles (the ATmega2560's table), for double scenes
    :func:`~mpam_codegen.check.cost.host_cost`.  Nothing is compiled for the AVR nor simulated.
    A candidate over the error budget, or whose cost is not estimable, keeps ``cost = None``
    (it is not :attr:`~Candidate.eligible`).
    """
    budget = scene.target.max_error
    out = []
    start = start_values(scene, model, work)
    for name in _candidates(scene, model):
        try:
            tier = make_tier(scene, model, name, start=start)
        except ValueError as exc:  # e.g. the surrogate cannot reach the budget within its table limits
            log(f"[{scene.name}] auto: {name}: {exc}")
            continue
        em = emit_scene(scene, model, tier)
        d = work / name.replace(":", "_")
        write(em, d / "gen")
        lsb = None
        if scene.target.real == "q15":
            errors, lsb, n = measure_q15(scene, model, d / "gen", d / "build")
        else:
            errors, n = measure_forward(scene, model, d / "gen", d / "build")
        c = Candidate(name, tier, errors, n, max(errors.values()), errors_lsb=lsb,
                      flash=getattr(tier, "table_bytes", 0))
        out.append(c)
        if c.err > budget:
            log(f"[{scene.name}] auto: {tier.name}: max error {c.err:.2g} > max_error {budget:g}")
            continue
        try:
            tgt = targets.of(scene)
            if tgt.cost_unit == "cycles":
                est = cost_model.estimate_forward(scene, model, tier, tgt.cost)
                c.cost = est.worst
                c.short = f"estimated {_round_estimate(est.worst)} {tgt.label} cycles"
                c.txt = c.short + " worst case"
            else:
                c.cost = cost_model.host_cost(tier)
                c.txt = c.short = f"host cost estimate {c.cost:g}"
        except cost_model.NotEstimable as exc:
            log(f"[{scene.name}] auto: {tier.name}: cost not estimable ({exc}): not chosen")
            continue
        log(f"[{scene.name}] auto: {tier.name}: max error {c.err:.2g}, {c.txt}")
    return out


def ranked_candidates(scene: Scene, model: Model, work: Path, log) -> list[Candidate]:
    """The candidates of ``auto`` that met max_error on the grid, cheapest first (static cost model)."""
    budget = scene.target.max_error
    cands = auto_candidates(scene, model, work, log)
    rows = [c for c in cands if c.eligible]
    if not rows:
        raise SceneError(f"{scene.source}: [target] max_error = {budget:g}: no tier meets it "
                         f"(tried {', '.join(_candidates(scene, model))})")
    rows.sort(key=lambda c: (c.cost, c.flash, c.name))  # equal cost (q15 widths): the smaller tables
    return rows


def _choice(scene: Scene, best: Candidate, rows: list[Candidate], rejected: list[tuple[str, str]]) -> str:
    budget = scene.target.max_error
    where = "docs/q15.md" if scene.target.real == "q15" else "docs/avr.md"
    how = f" (static cost model; measured figures: {where})" if targets.of(scene).cost_unit == "cycles" else ""
    grid = "at every code" if scene.target.real == "q15" else "on the grid"
    others = "; ".join(f"{r.name}: {r.short}, error {r.err:.2g}" for r in rows if r is not best
                       and r.name not in dict(rejected))
    rej = "; ".join(f"{n}: {why}" for n, why in rejected)
    return (f"auto chose {best.name}: {best.txt}{how}, max normalized error {best.err:.2g} {grid} <= "
            f"max_error {budget:g}" + (f"; cheaper, but failed the checks over every float: {rej}" if rej else "")
            + (f"; also met the budget: {others}" if others else ""))


def choose_auto(scene: Scene, model: Model, work: Path, log) -> tuple[Tier, dict, int, str]:
    """The cheapest tier/variant whose measured error meets max_error, by the static cost model.

    Float scenes are ranked by the model's worst case of ``<name>_forward`` on the ATmega2560
    (``targets/avr/cost.py``), double scenes by the host's flop weights; measured cycles are
    in docs/avr.md and tests/test_cost_model.py, which holds the model to simavr.  (The build
    goes further for float scenes: :func:`build_scene` takes the cheapest that also passes the
    checks over every float.)
    """
    rows = ranked_candidates(scene, model, work, log)
    best = rows[0]
    return best.tier, best.errors, best.n, _choice(scene, best, rows, [])


#: Double builds: the header's figure is the grid's times this margin (docs/verify.md, measured).
DOUBLE_MARGIN = 10.0


def finish(scene: Scene, model: Model, tier: Tier, grid_errors: dict, n: int, work: Path, log,
           choice: str | None = None) -> tuple[Emitted | None, list[str]]:
    """The measured build of one tier: the inverse's range from the emitted forward, then the header's figures.

    Float scenes: every float of the range through the emitted C against a double newton build
    (:func:`mpam_codegen.check.exhaustive.sweep`); the figures are bounds, and the sweep's findings
    against the contract (monotonicity, round trip, statuses) come back as a list (empty: none).
    Double scenes: the grid's figures times :data:`DOUBLE_MARGIN`.
    """
    em0 = emit_scene(scene, model, tier)
    write(em0, work / "gen0")
    dl_ends = forward_ends(scene, model, work / "gen0", work / "b0") if scene.outputs.inverse else None
    em1 = emit_scene(scene, model, tier, dl_ends=dl_ends)
    if scene.target.real == "float":
        write(em1, work / "gen1")
        res = exhaustive.sweep(scene, model, work / "gen1", work / "sweep", log=log, tier=tier.name)
        found = exhaustive.problems(res, scene, em1.header)
        errors = {f: exhaustive.stated(res.bound(f)) for f in scene.outputs.fields}
        how = exhaustive.describe(res)
    else:
        found = []
        errors = {f: grid_errors[f] * DOUBLE_MARGIN for f in scene.outputs.fields}
        how = (f"measured on the host build of this code against the mpmath reference over {n:,} pressures, "
               f"times a margin of {DOUBLE_MARGIN:g} (docs/verify.md)")
    return emit_scene(scene, model, tier, errors, n, choice=choice, dl_ends=dl_ends, error_how=how), found


def _tool_versions() -> str:
    """The host compiler's version: the only tool a build runs (the AVR tools are not used by build)."""
    try:
        r = runner.run(["gcc", "--version"], timeout=20)
    except (runner.ToolMissing, runner.Timeout):
        return "missing"
    text = (r.stdout or r.stderr).strip()
    return text.splitlines()[0] if text else ""


def build_key(scene: Scene) -> str:
    """Everything a build's output depends on: the package's own files (templates and harnesses included),
    the scene's content (not the path it was read from: the files name the scene by its name), the tools."""

    h = hashlib.sha256()
    root = Path(__file__).resolve().parents[1]  # the package, harness C and templates included
    files = [p for p in sorted(root.rglob("*")) if p.is_file() and "__pycache__" not in p.parts
             and (p.suffix in (".py", ".j2", ".toml", ".c", ".h", ".mk") or p.name == "Makefile")]
    for p in files:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    h.update(repr(sorted(scene.to_dict().items())).encode())
    h.update(f"{casadi.__version__}|{np.__version__}|{sympy.__version__}|{jinja2.__version__}|"
             f"{_tool_versions()}".encode())
    return h.hexdigest()[:32]


def _build_cache_dir() -> Path | None:
    d = os.environ.get("MPAM_CODEGEN_CACHE", str(Path.home() / ".cache" / "mpam_codegen"))
    return None if d in ("", "0", "off") else Path(d) / "build"


_CACHE_FILE = "emitted.pickle"


def _cache_store(cache: Path, key: str, em: Emitted) -> None:
    """Keep what :func:`build_scene` returns (all but the scene and the model, which the caller has)."""
    tmp = cache / f"{key}.{os.getpid()}.tmp"
    try:
        tmp.mkdir(parents=True, exist_ok=True)
        with open(tmp / _CACHE_FILE, "wb") as f:
            pickle.dump({"tier": em.tier, "header": em.header, "source": em.source, "errors": em.errors,
                         "code": em.code}, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, cache / key)
    except (OSError, pickle.PicklingError):
        shutil.rmtree(tmp, ignore_errors=True)  # an unwritable cache (or a concurrent writer) only costs time


def _cache_load(hit: Path, scene: Scene) -> Emitted | None:
    """The cached build of ``scene``, or None (missing, or written by a build of another layout)."""
    try:
        with open(hit / _CACHE_FILE, "rb") as f:
            d = pickle.load(f)
        return Emitted(scene, Model(scene), d["tier"], d["header"], d["source"], d["errors"], d["code"])
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError, KeyError, TypeError):
        return None


def build_scene(scene: Scene, out_dir: Path, measure: bool = True, log=print) -> Emitted:
    """Emit, compile on the host, measure against the reference, write the final files.

    A finished build is cached (``~/.cache/mpam_codegen/build``, or ``$MPAM_CODEGEN_CACHE``;
    ``off`` disables it) under :func:`build_key`: the package's sources, the scene and the
    tools' versions, so a cached result is what the build would write again.  A hit returns
    what the build returned: an :class:`Emitted` with a fresh :class:`Model` of the scene and
    the pickled tier, errors and :class:`~mpam_codegen.emit.actuator.ActuatorCode` (the end-effector
    emits its actuators from that data).
    """

    t0 = time.monotonic()
    cache = _build_cache_dir()
    key = build_key(scene) if (cache is not None and measure) else None
    if key is not None:
        em = _cache_load(cache / key, scene)
        if em is not None:
            paths = write_pair(em, out_dir)
            choice = getattr(em.code, "choice_txt", None)
            if choice:  # what tier = "auto" chose, as the build that made the cached result said
                log(f"[{scene.name}] {choice} (cached)")
            log(f"[{scene.name}] unchanged since the last build (cache {key[:12]}): wrote {paths[0]}, {paths[1]}")
            return em
    log(f"[{scene.name}] model and tier ...")
    model = Model(scene)
    with tempfile.TemporaryDirectory(prefix="mpam_build_") as tmp:
        tmpd = Path(tmp)
        if scene.target.tier == "auto" and scene.actuator.model == "force-balance":
            log(f"[{scene.name}] tier = auto: measuring every candidate against max_error = "
                f"{scene.target.max_error:g} ...")
            rows = ranked_candidates(scene, model, tmpd, log)
            if scene.target.real == "q15":  # measured at every code already: every input of a q15 build
                best = rows[0]
                choice = _choice(scene, best, rows, [])
                log(f"[{scene.name}] {choice}")
                em = emit_scene(scene, model, best.tier, best.errors, best.n, choice=choice,
                                errors_lsb=best.errors_lsb)
                rows = []
                verify = False
            else:
                verify = measure
                if not measure:  # the grid's choice, unverified
                    em = emit_scene(scene, model, rows[0].tier, rows[0].errors, rows[0].n,
                                    choice=_choice(scene, rows[0], rows, []))
                    rows = []
                rejected: list[tuple[str, str]] = []
                for i, c in enumerate(rows):
                    log(f"[{scene.name}] auto: {c.name}, the cheapest left: the checks over every float ...")
                    em, found = finish(scene, model, c.tier, c.errors, c.n, tmpd / f"fin{i}", log,
                                       choice=_choice(scene, c, rows, rejected))
                    over = [f for f, e in (em.errors or {}).items() if e > scene.target.max_error]
                    if over:
                        found.append(f"{', '.join(over)} above max_error over every float")
                    if not found:
                        log(f"[{scene.name}] {_choice(scene, c, rows, rejected)}")
                        break
                    for f in found:
                        log(f"[{scene.name}] auto: {c.name}: {f}")
                    rejected.append((c.name, found[0]))
                else:
                    if verify:
                        raise SceneError(f"{scene.source}: no tier that meets [target] max_error = "
                                         f"{scene.target.max_error:g} on the grid passes the checks over every float: "
                                         + "; ".join(f"{n}: {why}" for n, why in rejected))
        else:
            tier = make_tier(scene, model, start=start_values(scene, model, tmpd) if measure else None)
            em = emit_scene(scene, model, tier)
            if measure:
                write(em, tmpd / "gen")
                log(f"[{scene.name}] {tier.name}: compiling with gcc and comparing with the mpmath reference ...")
                if scene.target.real == "q15":
                    errors, lsb, n = measure_q15(scene, model, tmpd / "gen", tmpd / "build")
                    worst = max(errors, key=errors.get)
                    if errors[worst] > scene.target.max_error:
                        raise SceneError(
                            f"{scene.source}: [target] max_error = {scene.target.max_error:g} is not met by tier = "
                            f"{scene.target.tier!r}: its C measured {errors[worst]:.2g} on {worst} (normalized, every "
                            "code against the mpmath reference); choose tier = \"auto\" or raise max_error")
                    em = emit_scene(scene, model, tier, errors, n, errors_lsb=lsb)
                else:
                    errors, n = measure_forward(scene, model, tmpd / "gen", tmpd / "build")
                    em, found = finish(scene, model, tier, errors, n, tmpd / "fin", log)
                    for f in found:
                        log(f"[{scene.name}] warning: tier = {scene.target.tier!r}: {f}")
                    worst = max(em.errors, key=em.errors.get)
                    if em.errors[worst] > scene.target.max_error:
                        raise SceneError(
                            f"{scene.source}: [target] max_error = {scene.target.max_error:g} is not met by tier = "
                            f"{scene.target.tier!r}: its C measured {em.errors[worst]:.2g} on {worst} (normalized; "
                            f"{'every float of the range' if scene.target.real == 'float' else f'{n} pressures'} "
                            f"against the reference); choose tier = \"auto\" or \"newton\", or raise max_error")
    write_pair(em, out_dir)
    if key is not None:
        _cache_store(cache, key, em)
    log(f"[{scene.name}] wrote {out_dir / (scene.name + '.h')}, {out_dir / (scene.name + '.c')} "
        f"({time.monotonic() - t0:.1f} s)")
    return em


__all__ = ["emit_scene", "build_scene", "write"]
