"""Issue 9: the static cost model that ``auto`` ranks by, held to simavr.

For every candidate of ``auto`` (surrogate, newton, newton:0 .. N-1) of every shipped actuator
scene (the effector's actuators included) and of the test scenes of tests/test_auto_targets.py
(fields dl + ddl_dp, the unseen alpha = 30 deg scene), plus a gap = 0 and an alpha = 70 deg
(elongation) scene, the candidate's C is built for the ATmega2560 and run in simavr over 201
float pressures of the range plus P_c and one ulp either side (``accuracy.pressure_grid``); the
model's worst case of ``<name>_forward`` must be within 15 % of the measured worst case, and
ranking by the model must pick the tier the measured figures would pick among the candidates
that meet max_error (auto's own host measurement decides that).  The inverse's estimate is
held to its measured worst case at 51 displacements the same way.

Run with ``-s`` to see the table of model against measured figures.  Needs avr-gcc, avr-libc
and simavr: without them the AVR tests fail (not skip) with one line naming the packages.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import c_helpers as H

from mpam_codegen import spec as scene
from mpam_codegen.check import accuracy
from mpam_codegen.check import cost as cost_model
from mpam_codegen.emit.actuator import emit_scene, write
from mpam_codegen.physics.model import Model
from mpam_codegen.pipeline import actuator
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.tiers import make_tier
from test_auto_targets import UNSEEN  # the unseen alpha = 30 deg scene auto is tested on

REPO = Path(__file__).resolve().parents[1]
TOL = 0.15
N_PRESSURES = 201
N_INVERSE = 51

def _scenes() -> dict:
    out = {name: scene.load(name) for name in scene.shipped("actuator")}
    for name in scene.shipped("effector"):
        for sc in scene.load(name).actuator_scenes():
            out[sc.name] = sc
    m60 = scene.load("mpam60")
    out["m60_dl_ddl"] = m60.changed("outputs", fields=["dl", "ddl_dp"]).changed(name="m60_dl_ddl")
    out["unseen_auto"] = scene.Scene.from_dict(UNSEEN, source="unseen_auto.toml")
    out["m60_gap0"] = m60.with_actuator(gap=0.0).changed(name="m60_gap0")
    out["m60_a70"] = m60.with_actuator(alpha_deg=70.0).changed(name="m60_a70")
    return {k: sc for k, sc in out.items() if sc.target.real == "float" and sc.target.tier == "auto"}


SCENES = _scenes()


_need_avr = H.require_avr


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """scene key -> rows, one per candidate auto built: estimate and simavr's worst cases (cached)."""
    cache: dict = {}

    def get(key: str) -> list[dict]:
        if key in cache:
            return cache[key]
        _need_avr()
        sc = SCENES[key]
        model = Model(sc)
        work = tmp_path_factory.mktemp(f"cost_{key}")
        cands = actuator.auto_candidates(sc, model, work / "auto", lambda s: None)
        p = accuracy.pressure_grid(sc, model, N_PRESSURES)
        dls = model.forward(np.linspace(sc.range.p_min, sc.range.p_max, N_INVERSE))["dl"] \
            if sc.outputs.inverse else ()
        rows = []
        for c in cands:
            est = cost_model.estimate_forward(sc, model, c.tier)
            d = work / c.name.replace(":", "_")
            write(emit_scene(sc, model, c.tier), d / "gen")
            elf = verify_avr.build_firmware(sc.name, d / "gen", d / "avr", p, dls)
            fwd, inv = verify_avr.run_firmware(elf)
            cyc = np.array([r["cycles"] for r in fwd])
            stage = np.array([r["stage"] for r in fwd])
            rows.append({
                "scene": key, "tier": c.name, "eligible": c.eligible, "err": c.err, "auto_cost": c.cost,
                "model": est.worst, "measured": int(cyc.max()), "median": int(np.median(cyc)),
                "stages_model": est.stages,
                "stages_measured": {f"s{s}": int(cyc[stage == s].max()) for s in (0, 1) if (stage == s).any()},
                "inv_model": est.inverse, "inv_measured": max((r["cycles"] for r in inv), default=None),
            })
        cache[key] = rows
        _print_table(rows)
        return rows

    return get


def _dev(model: float, meas: float) -> float:
    return (model - meas) / meas


def _print_table(rows: list[dict]) -> None:
    print()
    print(f"{'scene':<12} {'tier':<10} {'budget':<6} {'model':>7} {'measured':>8} {'dev':>7}   "
          f"{'inv model':>9} {'inv meas':>8} {'dev':>7}")
    for r in rows:
        inv = ("" if r["inv_model"] is None else
               f"{r['inv_model']:9.0f} {r['inv_measured']:8d} {100 * _dev(r['inv_model'], r['inv_measured']):+6.1f}%")
        print(f"{r['scene']:<12} {r['tier']:<10} {'met' if r['eligible'] else 'over':<6} {r['model']:7.0f} "
              f"{r['measured']:8d} {100 * _dev(r['model'], r['measured']):+6.1f}%   {inv}")


@pytest.mark.parametrize("key", list(SCENES))
def test_model_within_15_percent_of_simavr(key, measured):
    rows = measured(key)
    assert len(rows) >= 3, f"{key}: auto built only {[r['tier'] for r in rows]}"
    bad = [f"{r['tier']}: model {r['model']:.0f}, simavr {r['measured']} ({100 * _dev(r['model'], r['measured']):+.1f} %)"
           for r in rows if abs(_dev(r["model"], r["measured"])) > TOL]
    assert not bad, f"{key}: forward worst case off by more than {TOL:.0%}: " + "; ".join(bad)
    bad = [f"{r['tier']}: model {r['inv_model']:.0f}, simavr {r['inv_measured']}"
           for r in rows if r["inv_model"] is not None and abs(_dev(r["inv_model"], r["inv_measured"])) > TOL]
    assert not bad, f"{key}: inverse worst case off by more than {TOL:.0%}: " + "; ".join(bad)


@pytest.mark.parametrize("key", list(SCENES))
def test_model_picks_what_simavr_would(key, measured):
    rows = [r for r in measured(key) if r["eligible"]]
    assert rows, f"{key}: no candidate met max_error"
    by_model = min(rows, key=lambda r: (r["model"], r["tier"]))["tier"]
    by_simavr = min(rows, key=lambda r: (r["measured"], r["tier"]))["tier"]
    assert all(r["auto_cost"] == r["model"] for r in rows), "auto ranks by this same estimate"
    assert by_model == by_simavr, (f"{key}: the model picks {by_model}, simavr's figures {by_simavr}: "
                                   + ", ".join(f"{r['tier']} {r['model']:.0f}/{r['measured']}" for r in rows))


def test_shipped_headers_state_the_estimate_and_simavr_agrees(measured):
    """The committed headers name the choice and its estimate, labelled as an estimate."""
    for name in scene.shipped("actuator"):
        if name not in SCENES:
            continue
        text = (REPO / "generated" / f"{name}.h").read_text()
        flat = re.sub(r"\s*\n \*\s*", " ", text)
        m = re.search(r"auto chose (\S+): estimated ([\d,]+) AVR cycles worst case \(static cost model; "
                      r"measured figures: docs/avr\.md\)", flat)
        assert m, f"generated/{name}.h does not state auto's estimate"
        row = {r["tier"]: r for r in measured(name)}[m.group(1)]
        assert int(m.group(2).replace(",", "")) == int(round(row["model"], -2))
        assert "median" not in flat, "measured cycles stay in docs/avr.md and the tests"


def test_generic_tier_is_not_estimable():
    """A rootfinder loop has no static worst case the model would stand by: auto never takes it."""
    sc = scene.load("mpam60").changed(name="m60_generic")
    model = Model(sc)
    tier = make_tier(sc, model, "generic")
    with pytest.raises(cost_model.NotEstimable, match="not an SX function"):
        cost_model.estimate_forward(sc, model, tier)
    assert "generic" not in actuator._candidates(sc, model)
    assert cost_model.host_cost(tier) >= 1e6


def test_cse_counts_a_repeat_once():
    """An operation CasADi repeats on the same operands is counted once (gcc computes it once)."""
    x = ca.SX.sym("x")
    y = ca.SX.sym("y")
    f = ca.Function("f", [x, y], [x * y + 1, y * x + 1, ca.sin(x) / ca.sin(y)])
    c = cost_model.op_counts(f)
    assert (c["mul"], c["add"], c["sin"], c["div"], c["output"]) == (1, 1, 2, 1, 3)
    raw = cost_model.op_counts(f, cse=False)
    assert (raw["mul"], raw["add"], raw["sin"]) == (2, 2, 2)


def _path_without_avr(tmp: Path) -> str:
    """A PATH of links to every program on PATH but the AVR tools."""
    d = tmp / "bin"
    d.mkdir()
    for entry in os.environ.get("PATH", "").split(os.pathsep):
        if not entry or not os.path.isdir(entry):
            continue
        for f in os.listdir(entry):
            src = os.path.join(entry, f)
            if f.startswith(("avr-", "simavr")) or (d / f).exists() or not os.access(src, os.X_OK):
                continue
            (d / f).symlink_to(src)
    return str(d)


def test_build_needs_no_avr_tools(tmp_path):
    """``build`` with avr-gcc and simavr off PATH writes the committed mpam60 files byte for byte."""
    path = _path_without_avr(tmp_path)
    assert shutil.which("avr-gcc", path=path) is None and shutil.which("simavr", path=path) is None
    assert shutil.which("gcc", path=path) and shutil.which("make", path=path)
    env = {**os.environ, "PATH": path, "MPAM_CODEGEN_CACHE": "off", "PYTHONPATH": str(REPO)}
    out = tmp_path / "gen"
    r = subprocess.run([sys.executable, "-m", "mpam_codegen", "build", "--scene", "mpam60", "--out", str(out)],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    for suffix in (".h", ".c"):
        assert (out / f"mpam60{suffix}").read_bytes() == (REPO / "generated" / f"mpam60{suffix}").read_bytes()
