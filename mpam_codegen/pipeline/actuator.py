"""``build``: scene -> model -> tier -> emitted C -> host-measured error -> files.

This module only strings the steps together, in the one direction the data
flows; each step is its own module.
"""
from __future__ import annotations

import math
import os
import pickle
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mpam_codegen.version import __version__
from mpam_codegen.emit.actuator import Emitted, emit_scene, write
from mpam_codegen.physics.model import Model, round_up
from mpam_codegen.spec import FIELDS, Scene, SceneError, load
from mpam_codegen.tiers import Tier, make_tier
from mpam_codegen.check import accuracy
from mpam_codegen.targets import avr as verify_avr
import casadi as ca
from mpam_codegen.check.accuracy import measure_forward
import subprocess
import hashlib
import casadi
import jinja2
import sympy


def avr_worst_cycles(scene: Scene, model: Model, gen_dir: Path, work: Path, n: int = 201) -> tuple[int, int]:
    """(worst, median) simavr cycles of <name>_forward over n pressures of the range (float scenes)."""

    verify_avr.check_toolchain()
    p = accuracy.pressure_grid(scene, model, n)
    elf = verify_avr.build_firmware(scene.name, gen_dir, work, p, ())
    rows, _ = verify_avr.run_firmware(elf)
    cyc = sorted(r["cycles"] for r in rows)
    return int(cyc[-1]), int(cyc[len(cyc) // 2])


def host_cost(tier: Tier) -> float:
    """A deterministic estimate of the contact stage's host cost (flops weighted by latency).

    Used by ``tier = "auto"`` for double scenes: timing on a shared machine would make
    the choice, and so the generated files, change from run to run.  The benchmark
    (``python -m mpam_codegen bench``) measures the real nanoseconds.
    """

    if tier.s1_fits:
        return float(sum((2 * f.n - 1 if f.deriv else f.n) * 2 + 6 for f in tier.s1_fits)) + 4
    f = tier.s1
    if f is None:
        return 0.0
    w = {ca.OP_DIV: 4, ca.OP_SQRT: 6, ca.OP_SIN: 20, ca.OP_COS: 20, ca.OP_ATAN: 20, ca.OP_ACOS: 20,
         ca.OP_ATAN2: 25, ca.OP_CALL: 50}
    if not isinstance(f, ca.Function) or not f.is_a("SXFunction"):
        return 1e6  # a rootfinder with an inner loop: never the cheapest
    cost = 0.0
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in (ca.OP_CONST, ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_PARAMETER):
            continue
        cost += w.get(op, 1)
    return cost


def _candidates(scene: Scene, model: Model) -> list[str]:
    names = ["surrogate", "newton"]
    if model.has_contact:
        base = make_tier(scene, model, "newton")
        names += [f"newton:{k}" for k in range(0, base.info["auto_iterations"])]
    return names


def choose_auto(scene: Scene, model: Model, work: Path, log) -> tuple[Tier, dict, int, str]:
    """The cheapest tier/variant whose measured error meets max_error (MODEL.md, issue: speed vs error)."""

    budget = scene.target.max_error
    float_scene = scene.target.real == "float"
    rows = []
    for name in _candidates(scene, model):
        try:
            tier = make_tier(scene, model, name)
        except ValueError as exc:  # e.g. the surrogate cannot reach the budget within its table limits
            log(f"[{scene.name}] auto: {name}: {exc}")
            continue
        em = emit_scene(scene, model, tier)
        d = work / name.replace(":", "_")
        write(em, d / "gen")
        errors, n = measure_forward(scene, model, d / "gen", d / "build")
        err = max(errors.values())
        if err > budget:
            log(f"[{scene.name}] auto: {tier.name}: max error {err:.2g} > max_error {budget:g}")
            continue
        if float_scene:
            worst, med = avr_worst_cycles(scene, model, d / "gen", d / "avr")
            cost, txt = worst, f"{worst} AVR cycles worst case (median {med})"
        else:
            cost = host_cost(tier)
            txt = f"host cost estimate {cost:g}"
        log(f"[{scene.name}] auto: {tier.name}: max error {err:.2g}, {txt}")
        rows.append((cost, name, tier, errors, n, err, txt))
    if not rows:
        raise SceneError(f"{scene.source}: [target] max_error = {budget:g}: no tier meets it "
                         f"(tried {', '.join(_candidates(scene, model))})")
    rows.sort(key=lambda r: (r[0], r[1]))
    cost, name, tier, errors, n, err, txt = rows[0]
    others = "; ".join(f"{r[1]}: {r[6]}, error {r[5]:.2g}" for r in rows[1:])
    choice = (f"auto chose {name}: {txt}, max normalized error {err:.2g} <= max_error {budget:g}"
              + (f"; also met the budget: {others}" if others else ""))
    return tier, errors, n, choice


def _tool_versions() -> str:

    out = []
    for cmd in (["gcc", "--version"], ["avr-gcc", "--version"], ["simavr", "--help"]):
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=20)
            text = (r.stdout or r.stderr).strip()
            out.append(text.splitlines()[0] if text else "")
        except (OSError, subprocess.TimeoutExpired):
            out.append("missing")
    return "|".join(out)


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
            paths = write(em, out_dir)
            log(f"[{scene.name}] unchanged since the last build (cache {key[:12]}): wrote {paths[0]}, {paths[1]}")
            return em
    log(f"[{scene.name}] model and tier ...")
    model = Model(scene)
    with tempfile.TemporaryDirectory(prefix="mpam_build_") as tmp:
        tmpd = Path(tmp)
        if scene.target.tier == "auto" and scene.actuator.model == "force-balance":
            log(f"[{scene.name}] tier = auto: measuring every candidate against max_error = "
                f"{scene.target.max_error:g} ...")
            tier, errors, n, choice = choose_auto(scene, model, tmpd, log)
            log(f"[{scene.name}] {choice}")
            em = emit_scene(scene, model, tier, errors, n, choice=choice)
        else:
            tier = make_tier(scene, model)
            em = emit_scene(scene, model, tier)
            if measure:
                write(em, tmpd / "gen")
                log(f"[{scene.name}] {tier.name}: compiling with gcc and comparing with the mpmath reference ...")
                errors, n = measure_forward(scene, model, tmpd / "gen", tmpd / "build")
                worst = max(errors, key=errors.get)
                if errors[worst] > scene.target.max_error:
                    raise SceneError(
                        f"{scene.source}: [target] max_error = {scene.target.max_error:g} is not met by tier = "
                        f"{scene.target.tier!r}: its C measured {errors[worst]:.2g} on {worst} (normalized, "
                        f"{n} pressures against the mpmath reference); choose tier = \"auto\" or \"newton\", "
                        "or raise max_error")
                em = emit_scene(scene, model, tier, errors, n)
    write(em, out_dir)
    if key is not None:
        _cache_store(cache, key, em)
    log(f"[{scene.name}] wrote {out_dir / (scene.name + '.h')}, {out_dir / (scene.name + '.c')} "
        f"({time.monotonic() - t0:.1f} s)")
    return em


__all__ = ["emit_scene", "build_scene", "write"]
