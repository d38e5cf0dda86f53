"""Issue 14, item 3: the exact ``newton`` tier, all six fields, at most 15,000 AVR cycles worst case.

The float ``newton`` tier takes its first guess from a node table on the branch and one step on the
exact residual (tiers/newton_table.py).  For the paper's MPAMs, an alpha = 30 deg variant, the
float scene tests/test_q15.py has never seen and the hard cases of MODEL.md section 6 that reach
contact (tests/c_helpers.py ``hard_cases``), all six fields, the tier is built, run in simavr over
``accuracy.pressure_grid(scene, model, 1001)`` (1,001 pressures, both ends, P_c and its neighbours)
plus the nodes' own pressures and their midpoints, and:

* the worst case is at most 15,000 cycles (simavr's counts are exact and repeatable: docs/tiers.md
  states these very figures, and the test holds them to it);
* the AVR's own results are within the scene's max_error (2e-6) against the mpmath reference, and so
  are the host's on the 10,001-pressure grid of MODEL.md section 9;
* the emitted expressions in double (no float rounding) are within 5e-8 of the mpmath reference: the
  node, the one step and the Taylor sums reach float precision by themselves;
* the static cost model is within 15 % of simavr's worst case.

AVR tests fail (not skip) without avr-gcc, avr-libc or simavr.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import c_helpers as H
from mpam_codegen.check import accuracy
from mpam_codegen.check import cost as cost_model
from mpam_codegen.emit.actuator import emit_scene, write
from mpam_codegen.physics import reference
from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import FIELDS, Scene, load
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.tiers import evaluate, make_tier
from mpam_codegen.tiers import newton as newton_mod
from test_q15 import UNSEEN_FLOAT

REPO = Path(__file__).resolve().parents[1]
TARGET = 15_000
HARD = ("nu05", "gap0", "thin", "thickc", "a70", "lockb", "locka", "far")


def _scenes() -> dict:
    m60 = load("mpam60")
    out = {"mpam60": m60, "mpam70": load("mpam70"), "a30": m60.with_actuator(alpha_deg=30.0),
           "unseen": Scene.from_dict({**UNSEEN_FLOAT, "name": "unseen_n"})}
    cases = H.hard_cases()
    for k in HARD:
        act, rng = cases[k]
        sc = m60.with_actuator(**act)
        out[k] = sc.changed("range", **rng) if rng else sc
    return {k: sc.changed(name=f"n_{k}").changed("outputs", fields=list(FIELDS), inverse=False)
            .changed("target", tier="newton") for k, sc in out.items()}


SCENES = _scenes()


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache: dict = {}

    def get(key):
        if key in cache:
            return cache[key]
        H.require_avr()
        sc = SCENES[key]
        model = Model(sc)
        tier = make_tier(sc, model)
        d = tmp_path_factory.mktemp(key)
        write(emit_scene(sc, model, tier), d / "gen")
        nt = tier.s1_nodes
        extra = []
        if nt is not None:
            P = np.array([r[0] for r in nt.rows])
            extra = np.concatenate([P, (P[1:] + P[:-1]) / 2]).astype(np.float32).astype(float)
        p = np.unique(np.concatenate([accuracy.pressure_grid(sc, model, 1001), extra]))
        p = p[(p >= sc.range.p_min) & (p <= sc.range.p_max)]
        elf = verify_avr.build_firmware(sc.name, d / "gen", d / "avr", p)
        fwd, _ = verify_avr.run_firmware(elf)
        cyc = np.array([r["cycles"] for r in fwd])
        stage = np.array([r["stage"] for r in fwd])
        ref = reference_at(model, p)
        avr_err = {k: reference.normalized_error(np.array([r[k] for r in fwd]), ref[k]) for k in sc.outputs.fields}
        host_err, n = accuracy.measure_forward(sc, model, d / "gen", d / "host")
        cache[key] = {"scene": sc, "model": model, "tier": tier, "p": p, "cycles": cyc, "stage": stage,
                      "avr_err": avr_err, "host_err": host_err, "n": n}
        r = cache[key]
        print(f"\n{key}: {tier.label()}; AVR cycles in contact max {cyc[stage == 1].max() if (stage == 1).any() else '-'}"
              f", overall max {cyc.max()}; AVR error {max(avr_err.values()):.2e}, host {max(host_err.values()):.2e}")
        return r

    return get


def test_the_hard_cases_reach_contact():
    """Each scene has a contact stage in its range, where the node table is built (thick: stage 0 only)."""
    for k, sc in SCENES.items():
        m = Model(sc)
        assert m.has_contact and sc.range.p_max > m.const.P_c, k


@pytest.mark.parametrize("key", list(SCENES))
def test_newton_uses_the_node_table(key):
    sc = SCENES[key]
    tier = make_tier(sc, Model(sc))
    assert tier.s1_nodes is not None, f"{key}: no node table within {newton_mod.newton_table.MAX_TABLE_BYTES} bytes"
    assert tier.s1_nodes.table_bytes <= newton_mod.newton_table.MAX_TABLE_BYTES
    assert "nodes on the branch" in tier.describe()


@pytest.mark.parametrize("key", list(SCENES))
def test_at_most_15000_cycles_and_within_max_error(key, runs):
    r = runs(key)
    sc = r["scene"]
    assert r["cycles"].max() <= TARGET, f"{key}: {r['cycles'].max()} cycles > {TARGET}"
    for where in ("avr_err", "host_err"):
        bad = {k: v for k, v in r[where].items() if v > sc.target.max_error}
        assert not bad, f"{key}: {where} above max_error {sc.target.max_error}: {bad}"
    assert r["n"] >= 10_001


@pytest.mark.parametrize("key", list(SCENES))
def test_one_step_reaches_float_precision(key, runs):
    """The emitted expressions evaluated in double (tiers.base.evaluate: no float rounding) against the
    mpmath reference: the node, the one step and the Taylor sums together are within 5e-8 (normalized,
    every field), 1/40 of the float budget: what is left of the AVR's error is float's rounding."""
    r = runs(key)
    sc, model, tier = r["scene"], r["model"], r["tier"]
    p = r["p"]
    y = evaluate(tier, model, p)
    ref = reference_at(model, p)
    errs = {k: reference.normalized_error(y[k], ref[k]) for k in sc.outputs.fields}
    assert max(errs.values()) <= 5e-8, errs
    assert np.array_equal(y["stage"], ref["stage"])


@pytest.mark.parametrize("key", list(SCENES))
def test_cost_model_within_15_percent(key, runs):
    r = runs(key)
    est = cost_model.estimate_forward(r["scene"], r["model"], r["tier"])
    meas = int(r["cycles"][r["stage"] == 1].max())
    assert abs(est.stages["s1"] - meas) <= 0.15 * meas, (est.stages["s1"], meas)


def _doc_rows() -> dict:
    text = (REPO / "docs" / "tiers.md").read_text()
    return {m.group(1): int(m.group(2).replace(",", ""))
            for m in re.finditer(r"^\| `(\w+)` \|[^|\n]*\|[^|\n]*\| ([\d,]+) \|", text, flags=re.M)}


@pytest.mark.parametrize("key", list(SCENES))
def test_docs_state_the_measured_worst_case(key, runs):
    r = runs(key)
    rows = _doc_rows()
    assert key in rows, f"docs/tiers.md has no row for {key}"
    assert rows[key] == int(r["cycles"].max()), f"docs/tiers.md states {rows[key]}, simavr {int(r['cycles'].max())}"
