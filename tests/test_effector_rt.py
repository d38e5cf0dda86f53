"""The end-effector in real time on the ATmega2560 (issue 16): cycle targets and accuracy.

* eff3 (the committed generated/eff3.c): every cycle target of issue 16, asserted from simavr over
  dense input sets (the forward over a pressure grid with the corners and P_c +- 1 ulp, the tip alone
  on a ``jacobian = false`` build, the inverse on reachable tips of random pressures and on unreachable
  targets in every direction, each MPAM's inverse over its box); the unreachable targets' points
  against the Python reference nearest point (physics/effector.py, multi-start Newton in double).
* an effector scene the project has never seen (UNSEEN below: other geometry, material, phases,
  range), built by the pipeline in a temporary folder: its accuracy against the mpmath reference
  within the scene's max_error, and the same cycle measurements and nearest-point check as eff3's.

simavr's cycle counts are exact and repeatable, so the assertions are on the maxima themselves.
A missing AVR toolchain fails the tests.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.check import effector as ev
from mpam_codegen.physics import effector as ef
from mpam_codegen.pipeline.actuator import build_scene
from mpam_codegen.pipeline.effector import build_effector, real_time_data
from mpam_codegen.reports import effector_doc
from mpam_codegen.spec import contract, load
from mpam_codegen.tiers import fixpoint as fx

ROOT = Path(__file__).resolve().parents[1]
GENERATED = ROOT / "generated"
T = ev.CYCLE_TARGETS

UNSEEN = """\
name = "effu"
[effector]
offset = 5.0e-3
phases_deg = [90.0, 210.0, 330.0]
[actuator]
E = 1.0e6
nu = 0.48
r_i = 0.28e-3
r_b = 0.6e-3
gap = 0.012e-3
alpha_deg = 33.0
l0 = 55e-3
[range]
p_min = 10e3
p_max = 700e3
[target]
real = "float"
tier = "surrogate"
max_error = 2e-6
"""


@pytest.fixture(scope="module")
def eff3_avr(tmp_path_factory):
    eff = load("eff3")
    r = effector_doc.measure(eff, GENERATED, tmp_path_factory.mktemp("eff3rt"), log=lambda *_: None)
    print(f"\neff3 on the AVR: {r}")
    return eff, r


@pytest.fixture(scope="module")
def unseen(tmp_path_factory):
    d = tmp_path_factory.mktemp("unseen")
    p = d / "effu.toml"
    p.write_text(UNSEEN, encoding="utf-8")
    eff = load(p)
    em = build_effector(eff, d / "gen", log=lambda *_: None)
    return {"eff": eff, "em": em, "gen": d / "gen", "dir": d, "model": ef.EffectorModel(eff)}


def _assert_targets(r: dict, skip=()):
    for key in ("forward", "tip", "inverse_reachable", "inverse_unreachable", "actuator_inverse"):
        if key in skip:
            continue
        assert r[key]["max"] <= T[key], (key, r[key], T[key])


# ------------------------------------------------------------------ eff3
def test_eff3_cycle_targets(eff3_avr):
    eff, r = eff3_avr
    assert r["n_forward"] >= 1000 and r["n_tip"] == r["n_forward"]
    assert r["n_reachable"] >= 200 and r["n_unreachable"] >= 400 and r["n_actuator_inverse"] >= 200
    _assert_targets(r)


def test_eff3_unreachable_points_are_the_nearest(tmp_path):
    """The C's point (forward of the pressures it returns) is as near the target as the Python reference's
    nearest reachable point, within 1e-5 D (the reference runs to convergence from nine starts)."""
    eff = load("eff3")
    m = ef.EffectorModel(eff)
    exe = ev.build_host("eff3", GENERATED, tmp_path)
    U = ev.unreachable_targets(m)
    Uc = np.clip(U, -m.tip_bound, m.tip_bound)
    ref_dl, st = m.inverse_dl(Uc)
    c = ev.run_inverse(exe, U)
    assert np.array_equal(c["status"], st), np.nonzero(c["status"] != st)
    sel = st == contract.STATUS["UNREACHABLE"]
    got = ev.run_forward(exe, c["p"][sel])["tip"]
    ref = m.tip_of_dl(ref_dl[sel])[0]
    D = ef.workspace_extent(m)["displacement_max"]
    excess = (np.linalg.norm(got - Uc[sel], axis=1) - np.linalg.norm(ref - Uc[sel], axis=1)) / D
    print(f"\neff3 unreachable: {sel.sum()} targets, distance excess over the reference max {excess.max():.2e} D")
    assert sel.sum() > 400
    assert excess.max() <= 1e-5


def test_fixed_point_programs_are_bit_exact_in_python(tmp_path):
    """The fixed-point programs' Python evaluation (used to choose exponents and fits at build time) is
    the C's, bit for bit: the forward of the committed eff3 from its own programs."""
    eff = load("eff3")
    m = ef.EffectorModel(eff)
    act = [build_scene(sc, tmp_path / "act", log=lambda *_: None) for sc in m.scenes]
    d = real_time_data(eff, m, act, log=lambda *_: None)
    a = d.acts[0]
    P = ef.pressure_grid(m, 9).astype(np.float32)
    ins = {}
    for j in range(3):
        pr = fx.from_float(P[:, j], a.e_p)
        s1 = pr >= a.pc_raw
        k, u = a.index.split(pr)
        o1 = a.s1.evaluate({"u": u, **{f"c{i}": a.table[k, i] for i in range(a.table.shape[1])}})
        o0 = a.s0.evaluate({"p": np.minimum(pr, a.pc_raw)})
        ins[f"dl{j}"] = np.where(s1, o1["dl"], o0["dl"])
        ins[f"ddl{j}"] = np.where(s1, o1["ddl"], o0["ddl"])
    py = d.kin.prog.evaluate(ins)
    exe = ev.build_host("eff3", GENERATED, tmp_path / "h")
    c = ev.run_forward(exe, P.astype(float))
    assert np.array_equal(c["tip"], np.stack([py["x"], py["y"], py["z"]], 1).astype(float))
    assert np.array_equal(c["J"].reshape(-1, 9), np.stack([py[f"J{i}{j}"] for i in range(3) for j in range(3)],
                                                         1).astype(float))


# ------------------------------------------------------------------ a scene never seen before
def test_unseen_scene_accuracy(unseen):
    """Forward (x, y, z, J, dl) within max_error of the mpmath reference on the host; the reachable
    inverse's round trip within 5e-6 D."""
    eff, em, m = unseen["eff"], unseen["em"], unseen["model"]
    assert em.rt is not None, "a float scene with surrogate actuators is built in fixed point"
    exe = ev.build_host(eff.name, unseen["gen"], unseen["dir"] / "host")
    P = ef.pressure_grid(m, 11).astype(np.float32).astype(float)
    rows = ev.run_forward(exe, P)
    ref = ef.reference_forward(eff, P)
    rest = ref["tip"][np.argmin(P.sum(axis=1))]
    e = ef.normalized_errors(rows, ref, rest)
    print(f"\nunseen scene, host forward errors: {e}")
    assert max(e.values()) <= eff.target.max_error, e
    rng = np.random.default_rng(5)
    Tr = m.forward(rng.uniform(eff.range.p_min, eff.range.p_max, (300, 3)))["tip"]
    inv = ev.run_inverse(exe, Tr)
    assert np.all(inv["status"] == 0)
    back = ev.run_forward(exe, inv["p"])["tip"]
    D = ef.workspace_extent(m)["displacement_max"]
    assert float(np.max(np.linalg.norm(back - Tr, axis=1)) / D) <= 5e-6


@pytest.fixture(scope="module")
def unseen_avr(unseen):
    r = effector_doc.measure(unseen["eff"], unseen["gen"], unseen["dir"] / "avr", log=lambda *_: None)
    print(f"\nunseen scene on the AVR: {r}")
    return r


def test_unseen_scene_cycle_targets(unseen_avr):
    _assert_targets(unseen_avr, skip=("inverse_unreachable",))


def test_unseen_scene_unreachable_cycles(unseen_avr):
    """The unreachable targets within 40,000 cycles too (41,204 before the folded shifts and the secant step,
    a strict xfail then; docs/effector.md, 'In real time')."""
    assert unseen_avr["n_unreachable"] >= 400
    assert unseen_avr["inverse_unreachable"]["max"] <= T["inverse_unreachable"]


def test_unseen_scene_unreachable_points(unseen):
    """Status right for every target; the C's point no farther than the clamped arc it starts from (a
    descent), and the nearest: within 1e-5 D of the reference for every target (96.4 % before issue 16's
    remainder was met, up to 3.7e-3 D)."""
    eff, m = unseen["eff"], unseen["model"]
    exe = ev.build_host(eff.name, unseen["gen"], unseen["dir"] / "host2")
    U = ev.unreachable_targets(m)
    Uc = np.clip(U, -m.tip_bound, m.tip_bound)
    ref_dl, st = m.inverse_dl(Uc)
    c = ev.run_inverse(exe, U)
    assert np.array_equal(c["status"], st)
    sel = st == contract.STATUS["UNREACHABLE"]
    got = ev.run_forward(exe, c["p"][sel])["tip"]
    ref = m.tip_of_dl(ref_dl[sel])[0]
    D = ef.workspace_extent(m)["displacement_max"]
    excess = (np.linalg.norm(got - Uc[sel], axis=1) - np.linalg.norm(ref - Uc[sel], axis=1)) / D
    arc = np.clip(m.closed_form_dl(Uc[sel]), np.array(m.dl_lo), np.array(m.dl_hi))
    start = np.linalg.norm(m.tip_of_dl(arc)[0] - Uc[sel], axis=1)
    ok = np.isfinite(start)
    print(f"\nunseen scene unreachable: {sel.sum()} targets, excess over the reference: max {excess.max():.2e} D, "
          f"{np.mean(excess <= 1e-5):.1%} within 1e-5 D")
    assert np.all(np.linalg.norm(got - Uc[sel], axis=1)[ok] <= start[ok] * (1 + 1e-6) + 1e-9)
    assert excess.max() <= 1e-5
