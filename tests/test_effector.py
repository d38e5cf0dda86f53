"""The end-effector scene (docs/effector.md): three MPAMs at 120 degrees around a flexible backbone.

* the scene format: loading, strict validation (file, key, bound), the shipped eff3;
* the kinematics: the Python model (double) against the mpmath reference, the straight pose,
  a smooth Jacobian through kappa = 0 (finite differences on both sides);
* the generated C on the host, float (the committed generated/eff3, tier auto) and double
  (a newton-tier variant), against the reference on every triple of a pressure grid and the
  hard cases; bad inputs; the inverse: round trip, unreachable targets, not-finite targets;
* the same C on the ATmega2560 (simavr): values against the reference, cycles per forward
  and per inverse, the footprint (static RAM, no malloc, stack);
* the workspace figure and the extent the paper quotes (a tip deflected by about 15 mm).
"""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.pipeline import build

from mpam_codegen.physics import effector as ef

from mpam_codegen.pipeline import effector as eb

from mpam_codegen.check import effector as ev

from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.spec import DEFAULT_PHASES, Scene, SceneError, contract, load, shipped

ROOT = Path(__file__).resolve().parent.parent
GENERATED = ROOT / "generated"
STATUS = contract.STATUS
#: normalized error budgets (docs/effector.md)
BOUND = {"float": 2e-6, "double": 1e-12}
#: printed at the end of the module (pytest -s / -rA)
REPORT: dict[str, str] = {}


def _toml(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


BASE = """
name = "efx"
[effector]
offset = 7.5e-3
[actuator]
E = 0.9e6
nu = 0.4999
r_i = 0.25e-3
r_b = 0.55e-3
gap = 0.015e-3
alpha_deg = 36.0
l0 = 45e-3
[range]
p_max = 800e3
"""

ACT = """E = 0.9e6
nu = 0.4999
r_i = 0.25e-3
r_b = 0.55e-3
gap = 0.015e-3
alpha_deg = 36.0
l0 = 45e-3
"""


# ============================================================================ fixtures
@pytest.fixture(scope="module")
def eff3():
    return load("eff3")


@pytest.fixture(scope="module")
def m3(eff3):
    return ef.EffectorModel(eff3)


@pytest.fixture(scope="module")
def committed(tmp_path_factory):
    """The host harness built against generated/eff3.{h,c} (float, tier auto), and its sanitized twin."""
    d = tmp_path_factory.mktemp("eff3_committed")
    return {"exe": ev.build_host("eff3", GENERATED, d), "san": ev.build_host("eff3", GENERATED, d, sanitize=True)}


@pytest.fixture(scope="module")
def double3(tmp_path_factory):
    """eff3 as a double scene with the newton tier: emitted (the actuator unmeasured), compiled."""
    sc = load("eff3").changed("target", real="double", tier="newton", max_error=1e-12).changed(name="eff3d")
    m = ef.EffectorModel(sc)
    d = tmp_path_factory.mktemp("eff3d")
    ems = [build.build_scene(a, d / "act", measure=False, log=lambda s: None) for a in m.scenes]
    em = eb.emit_effector(sc, m, ems)
    eb.write(em, d / "gen")
    return {"scene": sc, "model": m, "em": em, "gen": d / "gen", "exe": ev.build_host("eff3d", d / "gen", d / "b")}


# ============================================================================ scene format
def test_shipped_eff3_loads(eff3):
    assert getattr(eff3, "kind", None) == "effector"
    assert "eff3" in shipped() and "eff3" in shipped("effector") and "eff3" not in shipped("actuator")
    assert {"mpam60", "mpam70"} <= set(shipped("actuator"))
    assert eff3.name == "eff3" and eff3.offset == 7.5e-3 and eff3.phases_deg == (0.0, 120.0, 240.0)
    assert eff3.actuators[0] == eff3.actuators[1] == eff3.actuators[2]
    assert eff3.actuators[0].l0 == 45e-3 and eff3.range.p_max == 800e3 and eff3.target.real == "float"
    # the single-actuator path is unchanged
    assert isinstance(load("mpam60"), Scene)


def test_defaults_and_actuators_array(tmp_path):
    e = load(_toml(tmp_path / "a.toml", BASE))
    assert e.phases_deg == DEFAULT_PHASES and e.outputs.jacobian and e.outputs.inverse
    text = BASE.replace("[actuator]\n" + ACT, "") + "".join(
        f"[[actuators]]\n{ACT.replace('l0 = 45e-3', f'l0 = {l0}')}" for l0 in ("45e-3", "45e-3", "40e-3"))
    e = load(_toml(tmp_path / "b.toml", text))
    assert not e.shared and [a.l0 for a in e.actuators] == [45e-3, 45e-3, 40e-3]
    acts, index = e.distinct()
    assert len(acts) == 2 and index == (0, 0, 1)
    assert [s.name for s in e.actuator_scenes()] == ["efx_m0", "efx_m1"]
    assert all(s.outputs.fields == ("dl", "ddl_dp") and s.outputs.inverse for s in e.actuator_scenes())


@pytest.mark.parametrize("edit,match", [
    (("offset = 7.5e-3", "offset = 7.5e-3\nofset = 1"), r"a\.toml: \[effector\] ofset is not a known key"),
    (("offset = 7.5e-3", "offset = 0.0"), r"a\.toml: \[effector\] offset = 0 must be above 0"),
    (("offset = 7.5e-3", "offset = -1e-3"), r"\[effector\] offset = -0\.001 must be above 0"),
    (("offset = 7.5e-3", "offset = 2.0"), r"\[effector\] offset = 2 must be at most 1 m"),
    (("offset = 7.5e-3", "offset = 5e-4"), r"\[effector\] phases_deg = \[0\.0, 120\.0, 240\.0\] puts MPAMs 1 and 2 "
                                           r".* apart .* they would overlap"),
    (("offset = 7.5e-3", "offset = 7.5e-3\nphases_deg = [0, 120]"), r"\[effector\] phases_deg = .* list of 3"),
    (("offset = 7.5e-3", "offset = 7.5e-3\nphases_deg = [0, 5, 240]"), r"puts MPAMs 1 and 2 .* overlap"),
    (("offset = 7.5e-3", "offset = 7.5e-3\nphases_deg = [0, 120, 360]"), r"puts MPAMs 1 and 3 .* overlap"),
    (("offset = 7.5e-3", 'offset = "big"'), r"\[effector\] offset = 'big' must be a number"),
    (("[effector]\noffset = 7.5e-3\n", "[effector]\n"), r"a\.toml: \[effector\] offset is missing"),
    (("[effector]\noffset = 7.5e-3\n", "effector = 3\n"), r"a\.toml: \[effector\] must be a table"),
    (("name = \"efx\"", "name = \"efx\"\nextra = 1"), r"a\.toml: extra is not a known key or section"),
    (("r_i = 0.25e-3", "r_i = 0.6e-3"), r"a\.toml: \[actuator\] r_i = 0\.0006 must be below r_b - gap"),
    (("[range]\np_max = 800e3", "[range]\np_max = 0.0"), r"\[range\] p_max = 0 must be above p_min"),
    (("p_max = 800e3", "p_max = 800e3\n[outputs]\ninverse = 1"), r"\[outputs\] inverse = 1 must be true or false"),
    (("p_max = 800e3", "p_max = 800e3\n[outputs]\nfields = [\"dl\"]"), r"\[outputs\] fields is not a known key"),
    (("p_max = 800e3", "p_max = 800e3\n[target]\nreal = \"half\""), r"\[target\] real = 'half' must be one of"),
    (("name = \"efx\"", "name = \"a_name_that_is_too_long_for_it\""), r"name = .* up to 27"),
])
def test_validation_errors_name_file_key_bound(tmp_path, edit, match):
    text = BASE.replace(*edit)
    assert text != BASE
    with pytest.raises(SceneError, match=match):
        load(_toml(tmp_path / "a.toml", text))


def test_actuator_table_rules(tmp_path):
    both = BASE + "[[actuators]]\n" + ACT
    with pytest.raises(SceneError, match=r"a\.toml: \[actuator\] .* either one \[actuator\] .* not both"):
        load(_toml(tmp_path / "a.toml", both))
    neither = BASE.replace("[actuator]\n" + ACT, "")
    with pytest.raises(SceneError, match=r"not neither"):
        load(_toml(tmp_path / "a.toml", neither))
    two = neither + "[[actuators]]\n" + ACT + "[[actuators]]\n" + ACT
    with pytest.raises(SceneError, match=r"a\.toml: \[\[actuators\]\] must be an array of exactly 3 tables, got 2"):
        load(_toml(tmp_path / "a.toml", two))
    bad2 = neither + "[[actuators]]\n" + ACT + "[[actuators]]\n" + ACT.replace("nu = 0.4999", "nu = 0.7") + \
        "[[actuators]]\n" + ACT
    with pytest.raises(SceneError, match=r"a\.toml: \[\[actuators\]\] #2 nu = 0\.7 must lie in \(0, 0\.5\]"):
        load(_toml(tmp_path / "a.toml", bad2))
    typo = neither + "[[actuators]]\n" + ACT + "[[actuators]]\n" + ACT + "[[actuators]]\n" + ACT + "l00 = 1\n"
    with pytest.raises(SceneError, match=r"\[\[actuators\]\] #3 l00 is not a known key"):
        load(_toml(tmp_path / "a.toml", typo))


def test_backbone_winding_over_itself_is_a_build_error(tmp_path):
    """theta >= 2 pi over the range: the model (and build) refuses it, naming the offset."""
    e = load(_toml(tmp_path / "a.toml", BASE.replace("offset = 7.5e-3", "offset = 0.64e-3")))
    with pytest.raises(SceneError, match=r"a\.toml: \[effector\] offset = 0\.00064 lets the tip turn by theta = "
                                         r"[0-9.]+ rad .* at least 2 pi"):
        ef.EffectorModel(e)


def test_symmetric_phases_give_the_issue_formula(m3):
    """s = mean(l_j), kappa d s (cos phi, sin phi) = -(2/3) sum l_j (cos phi_j, sin phi_j)."""
    g = m3.geo
    d = m3.eff.offset
    assert np.allclose(g.M[0], [1 / 3] * 3, rtol=1e-15)
    assert np.allclose(g.M[1], [-2 / (3 * d) * math.cos(math.radians(p)) for p in (0, 120, 240)], rtol=1e-15,
                       atol=1e-12)
    assert np.allclose(g.M[2], [-2 / (3 * d) * math.sin(math.radians(p)) for p in (0, 120, 240)], rtol=1e-15,
                       atol=1e-12)
    assert g.c0 == (45e-3, 0.0, 0.0)


# ============================================================================ Python model vs reference
def test_python_model_matches_reference(m3):
    P = ef.pressure_grid(m3, 7)
    y = m3.forward(P)
    r = ef.reference_forward(m3.eff, P)
    rest = r["tip"][np.argmin(P.sum(axis=1))]
    e = ef.normalized_errors(y, r, rest)
    REPORT["python model (double) vs mpmath, %d triples" % len(P)] = ", ".join(f"{k} {v:.1e}" for k, v in e.items())
    assert max(e.values()) <= 1e-12, e


def test_straight_pose(m3):
    """p1 = p2 = p3: x = y = 0 exactly, z = l0 + dl to 1e-12 of the largest displacement."""
    a = ef.pressure_axis(m3, 21)
    P = np.stack([a, a, a], axis=1)
    y = m3.forward(P)
    r = ef.reference_forward(m3.eff, P)
    assert np.all(y["tip"][:, :2] == 0.0)
    D = ef.workspace_extent(m3)["displacement_max"]
    assert np.max(np.abs(y["tip"][:, 2] - r["tip"][:, 2])) / D <= 1e-12
    assert np.max(np.abs(y["tip"][:, 2] - (45e-3 + y["dl"][:, 0]))) <= 1e-17
    assert np.max(np.abs(y["J"] - r["J"])) / np.max(np.abs(r["J"])) <= 1e-12


@pytest.mark.parametrize("base", [0.0, -2e-3, -8e-3])
@pytest.mark.parametrize("direction", [(1.0, -0.5, -0.5), (0.0, 1.0, -1.0), (0.3, -1.0, 0.7)])
def test_jacobian_smooth_through_straight_pose(m3, base, direction):
    """dl(t) = base + t v crosses kappa = 0 at t = 0: K = d tip / d dl matches central differences of the
    tip on both sides and the mpmath reference (analytic and finite differences), and is continuous."""
    v = np.array(direction) - np.mean(direction)  # a pure bending direction: s constant
    ts = np.array([-1e-4, -1e-7, 0.0, 1e-7, 1e-4])
    dl = base + ts[:, None] * v[None, :]
    tip, K = m3.tip_of_dl(dl)
    ref = ef.reference_kinematics(m3.eff, dl)
    fd = ef.reference_fd_jacobian(m3.eff, dl)
    scale = np.max(np.abs(ref["K"]))
    assert np.max(np.abs(K - ref["K"])) / scale <= 1e-13
    assert np.max(np.abs(fd - ref["K"])) / scale <= 1e-13
    h = 1e-7
    for i in range(len(ts)):
        num = np.empty((3, 3))
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            num[:, j] = (m3.tip_of_dl(dl[i] + e)[0][0] - m3.tip_of_dl(dl[i] - e)[0][0]) / (2 * h)
        assert np.max(np.abs(num - K[i])) / scale <= 1e-6, (i, num, K[i])
    # smooth through t = 0: no jump (the change over +-1e-7 is the slope's), the second difference is O(t^2)
    slope = (K[4] - K[0]) / 2e-4
    assert np.max(np.abs((K[3] - K[1]) / 2e-7 - slope)) <= 1e-3 * max(np.max(np.abs(slope)), 1.0)
    # (a kink, a jump of the slope ~1/d, would give ~1e-5 here; smooth: ~K'' t^2 ~ 1e-10)
    assert np.max(np.abs(K[3] - 2 * K[2] + K[1])) / scale <= 1e-8
    assert np.all(np.isfinite(K))


def test_half_angle_series_path(tmp_path):
    """A small offset bends the backbone by up to ~5.9 rad: the half-angle form, still to 1e-12."""
    e = load(_toml(tmp_path / "a.toml", BASE.replace("offset = 7.5e-3", "offset = 1.0e-3")))
    m = ef.EffectorModel(e)
    assert m.series.half_angle and 5.5 < m.theta_max < 2 * math.pi
    P = ef.pressure_grid(m, 5)
    y = m.forward(P)
    r = ef.reference_forward(e, P)
    err = ef.normalized_errors(y, r, r["tip"][np.argmin(P.sum(axis=1))])
    assert max(err.values()) <= 1e-12, err


def test_python_inverse_round_trip(m3):
    T = eb.reachable_targets(m3, 5)
    p, st = m3.inverse(T)
    assert np.all(st == 0)
    back = m3.forward(p)["tip"]
    D = ef.workspace_extent(m3)["displacement_max"]
    assert np.max(np.linalg.norm(back - T, axis=1)) / D <= 1e-9


# ============================================================================ host C
def _hard_triples(m: ef.EffectorModel) -> np.ndarray:
    r = m.eff.range
    lo, hi = r.p_min, r.p_max
    pc = max(mod.const.P_c for mod in m.models)
    rows = [[lo, lo, lo], [hi, hi, hi], [pc, pc, pc], [hi, lo, lo], [lo, hi, lo], [lo, lo, hi], [hi, hi, lo],
            [hi, lo, hi], [lo, hi, hi], [400e3, 400e3, 400e3], [pc, lo, lo], [hi, pc, lo]]
    return np.array(rows, float)


def _check_against_reference(exe, m: ef.EffectorModel, n: int, label: str):
    P = np.concatenate([ef.pressure_grid(m, n), _hard_triples(m)])
    if m.eff.target.real == "float":
        P = P.astype(np.float32).astype(float)
    rows = ev.run_forward(exe, P)
    ref = ef.reference_forward(m.eff, P)
    rest = ref["tip"][np.argmin(P.sum(axis=1))]
    e = ef.normalized_errors(rows, ref, rest)
    REPORT[f"{label}, {len(P)} triples"] = ", ".join(f"{k} {v:.1e}" for k, v in e.items())
    assert np.all(rows["status"] == 0)
    assert np.all(np.isfinite(rows["tip"])) and np.all(np.isfinite(rows["J"]))
    bound = BOUND[m.eff.target.real]
    assert max(e.values()) <= bound, f"{label}: {e}"
    # straight poses: x = y = 0 exactly
    eq = (P[:, 0] == P[:, 1]) & (P[:, 1] == P[:, 2])
    assert np.all(rows["tip"][eq, :2] == 0.0)
    return P, rows, ref


def test_committed_float_matches_reference(committed, m3):
    _check_against_reference(committed["exe"], m3, 13, "host C float (generated/eff3)")


def test_committed_header_records_errors(eff3):
    h = (GENERATED / "eff3.h").read_text()
    for k in ("x", "y", "z", "J", "dl"):
        mm = re.search(rf"^ \*\s+{k}\s+([0-9.]+e[-+]\d+)\s*$", h, flags=re.M)
        assert mm and float(mm.group(1)) <= eff3.target.max_error, k
    assert "int eff3_forward(const eff3_real p[3], eff3_tip *out);" in h
    assert "int eff3_inverse(const eff3_real tip[3], eff3_real p[3]);" in h


def test_committed_source_text():
    """One translation unit, float only, no malloc, every MPAM function static; fixed point inside
    (docs/effector.md, "In real time"): the forward path (wrapper, MPAMs, kinematics) has no
    trigonometric call, no square root and no division; the inverse has no trigonometric call either
    (the arc by a polynomial), one square root and its divisions only in float helpers."""
    src = (GENERATED / "eff3.c").read_text()
    code = re.sub(r"/\*.*?\*/", " ", src, flags=re.S)
    assert not re.search(r"\bdouble\b", code)
    assert not re.search(r"\b(malloc|calloc|realloc|free)\s*\(", code)
    assert re.findall(r"^int (\w+)\(", code, flags=re.M) == ["eff3_forward", "eff3_inverse"]
    assert re.search(r"^static int eff3_m0_fwd\(", code, flags=re.M)
    assert re.search(r"^static eff3_real eff3_m0_inv\(", code, flags=re.M)
    assert not re.search(r"\b(atan2?f?|acosf?|asinf?|sinf?|cosf?|tanf?)\s*\(", code)
    assert len(re.findall(r"\bsqrtf\s*\(", code)) == 1

    def body(sig):
        i = code.index(sig)
        return code[i:code.index("\n}\n", i)]

    fwd = body("int eff3_forward(") + body("static void eff3_kin(") + body("static int eff3_m0_fwd(")
    assert not re.search(r"\bsqrtf?\s*\(", fwd)
    assert "/" not in fwd
    # the products are the fixed-point helpers, not float arithmetic
    assert "eff3_fx_mul" in fwd and not re.search(r"\beff3_real\s+\w+\s*=\s*[^;]*\*", body("static void eff3_kin("))


def test_double_matches_reference(double3):
    _check_against_reference(double3["exe"], double3["model"], 9, "host C double (newton tier)")


def test_unmeasured_variant_says_so(double3):
    assert "(not measured)" in double3["em"].header


@pytest.mark.parametrize("which", ["committed", "double"])
def test_bad_pressures(which, committed, double3):
    exe = committed["san"] if which == "committed" else double3["exe"]
    P = np.array([[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf], [-1.0, 0, 0], [1e9, 0, 0], [5e-324, 1e-40, 0],
                  [-1.0, 1e9, np.nan], [1e30, 1e30, 1e30], [-0.0, 0, 0]])
    rows = ev.run_forward(exe, P)
    assert list(rows["status"]) == [3, 3, 3, 1, 2, 0, 3, 2, 0]
    assert np.all(np.isfinite(rows["tip"])) and np.all(np.isfinite(rows["J"])) and np.all(np.isfinite(rows["dl"]))
    clamp = ev.run_forward(exe, [[0, 0, 0], [800e3, 0, 0], [800e3, 800e3, 800e3]])
    for got, want in ((0, 0), (3, 0), (4, 1), (7, 2)):
        assert np.array_equal(rows["tip"][got], clamp["tip"][want]), (got, want)


# ------------------------------------------------------------------ inverse (host)
def _dense_cloud(m: ef.EffectorModel, n: int = 41) -> np.ndarray:
    a = np.linspace(m.eff.range.p_min, m.eff.range.p_max, n)
    P = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    return m.forward(P)["tip"]


@pytest.fixture(scope="module")
def cloud(m3):
    return _dense_cloud(m3)


@pytest.mark.parametrize("which", ["committed", "double"])
def test_inverse_round_trip(which, committed, double3, m3):
    exe = committed["exe"] if which == "committed" else double3["exe"]
    real = "float" if which == "committed" else "double"
    rng = np.random.default_rng(7)
    r = m3.eff.range
    P = np.concatenate([rng.uniform(r.p_min, r.p_max, (200, 3)), _hard_triples(m3)])
    T = m3.forward(P)["tip"]
    inv = ev.run_inverse(exe, T)
    assert np.all(inv["status"] == 0), np.nonzero(inv["status"])[0][:5]
    assert np.all((inv["p"] >= r.p_min) & (inv["p"] <= r.p_max))
    back = ev.run_forward(exe, inv["p"])["tip"]
    D = ef.workspace_extent(m3)["displacement_max"]
    err = float(np.max(np.linalg.norm(back - T, axis=1)) / D)
    REPORT[f"inverse round trip ({real}), {len(T)} tips"] = f"max |forward(inverse(t)) - t| / D = {err:.1e}"
    assert err <= (5e-6 if real == "float" else 1e-12)


UNREACHABLE = np.array([
    [0.03, 0.0, 0.03],      # beyond the bending reach
    [0.0, 0.03, 0.03],
    [-0.02, -0.02, 0.035],
    [0.0, 0.0, 0.05],       # above the longest straight pose
    [0.0, 0.0, 0.03],       # below the shortest straight pose
    [0.0, 0.0, -0.04],      # behind the base, on the axis
    [0.0, 0.0, 0.0],        # the base itself
    [0.01, 0.01, 0.046],    # above the dome
    [0.012, -0.004, 0.032], # under the dome
    [1e30, 0.0, 0.0],       # far: clamped to TIP_BOUND first
])


@pytest.mark.parametrize("which", ["committed", "double"])
def test_inverse_unreachable_gives_nearest_point(which, committed, double3, m3, cloud):
    exe = committed["exe"] if which == "committed" else double3["exe"]
    inv = ev.run_inverse(exe, UNREACHABLE)
    assert np.all(inv["status"] == STATUS["UNREACHABLE"]), inv["status"]
    assert np.all(np.isfinite(inv["p"]))
    got = ev.run_forward(exe, inv["p"])["tip"]
    D = ef.workspace_extent(m3)["displacement_max"]
    for t, g in zip(UNREACHABLE[:-1], got[:-1]):
        best = float(np.min(np.linalg.norm(cloud - t, axis=1)))
        dist = float(np.linalg.norm(g - t))
        # at least as close as the best of 68,921 sampled reachable tips (up to rounding)
        assert dist <= best + 1e-6 * D, (t, dist, best)
    # the far target: the point nearest to the clamped target's direction lies on the +x side
    assert got[-1][0] > 0.9 * ef.workspace_extent(m3)["one_full_lateral"]


@pytest.mark.parametrize("which", ["committed", "double"])
def test_inverse_bad_targets(which, committed, double3):
    exe = committed["san"] if which == "committed" else double3["exe"]
    T = np.array([[np.nan, 0, 0.04], [0, np.inf, 0.04], [0, 0, -np.inf], [np.nan] * 3, [1e-45, 0, 0.045],
                  [-0.0, -0.0, 0.045]])
    inv = ev.run_inverse(exe, T)
    assert list(inv["status"][:4]) == [3, 3, 3, 3]
    assert np.all(inv["p"][:4] == 0.0)
    assert np.all(np.isfinite(inv["p"]))
    assert inv["status"][5] == 0 and np.all(inv["p"][5] <= 61e3)  # the rest pose: p below contact


def test_python_inverse_agrees_with_c(double3, m3, cloud):
    """The Python inverse (double) and the C (double) find the same points, reachable or not."""
    T = np.concatenate([eb.reachable_targets(m3, 4), UNREACHABLE[:-1]])
    py_p, py_s = m3.inverse(T)
    c = ev.run_inverse(double3["exe"], T)
    assert np.array_equal(py_s, c["status"])
    a = m3.forward(py_p)["tip"]
    b = ev.run_forward(double3["exe"], c["p"])["tip"]
    D = ef.workspace_extent(m3)["displacement_max"]
    assert np.max(np.linalg.norm(a - b, axis=1)) / D <= 1e-6


def test_header_macros_match_model(m3):
    h = (GENERATED / "eff3.h").read_text()

    def macro(name):
        mm = re.search(rf"^#define\s+{name}\s+([-+0-9.eE]+)f?\b", h, flags=re.M)
        assert mm, name
        return float(mm.group(1))

    assert macro("EFF3_P_MIN") == 0.0 and macro("EFF3_P_MAX") == 800e3
    assert macro("EFF3_OFFSET") == float(np.float32(7.5e-3))
    for j in range(3):
        assert macro(f"EFF3_DL{j + 1}_MIN") == float(np.float32(m3.dl_lo[j]))
        assert macro(f"EFF3_DL{j + 1}_MAX") == float(np.float32(m3.dl_hi[j]))
    assert macro("EFF3_TIP_BOUND") == float(np.float32(m3.tip_bound))


def test_emit_is_deterministic(double3):
    d = double3
    em2 = eb.emit_effector(d["scene"], d["model"], d["em"].actuators)
    assert em2.header == d["em"].header and em2.source == d["em"].source


def test_jacobian_false_and_inverse_false(tmp_path):
    """[outputs] jacobian = false, inverse = false: no J member, no inverse, actuators emit dl only."""
    e = load(_toml(tmp_path / "a.toml", BASE + "[outputs]\njacobian = false\ninverse = false\n"
                   "[target]\nreal = \"double\"\ntier = \"newton\"\n"))
    m = ef.EffectorModel(e)
    assert [s.outputs.fields for s in m.scenes] == [("dl",)] and not m.scenes[0].outputs.inverse
    ems = [build.build_scene(a, tmp_path / "act", measure=False, log=lambda s: None) for a in m.scenes]
    em = eb.emit_effector(e, m, ems)
    eb.write(em, tmp_path / "gen")
    assert "J[3][3]" not in em.header and "_inverse" not in re.sub(r"/\*.*?\*/", "", em.source, flags=re.S)
    assert "#define EFX_HAS_JACOBIAN 0" in em.header and "#define EFX_HAS_INVERSE 0" in em.header
    exe = ev.build_host("efx", tmp_path / "gen", tmp_path / "b")
    P = ef.pressure_grid(m, 5)
    rows = ev.run_forward(exe, P, jacobian=False)
    ref = ef.reference_forward(e, P)
    err = ef.normalized_errors(rows, ref, ref["tip"][np.argmin(P.sum(axis=1))], jacobian=False)
    assert max(err.values()) <= 1e-12, err
    assert ev.host_info(exe) == {"real_size": 8, "has_jacobian": False, "has_inverse": False, "p_min": 0.0,
                                 "p_max": 800e3}


# ============================================================================ AVR
@pytest.fixture(scope="module")
def avr_run(m3, tmp_path_factory):
    try:
        verify_avr.check_toolchain()
    except verify_avr.AvrToolchainMissing as exc:
        pytest.fail(str(exc))
    d = tmp_path_factory.mktemp("eff3_avr")
    P = np.concatenate([ef.pressure_grid(m3, 5), _hard_triples(m3),
                        [[np.nan, 0, 0], [-1.0, 0, 0], [1e9, 0, 0]]]).astype(np.float32).astype(float)
    rng = np.random.default_rng(3)
    T = np.concatenate([m3.forward(rng.uniform(0, 800e3, (40, 3)))["tip"], UNREACHABLE[:5],
                        [[np.nan, 0, 0]]]).astype(np.float32).astype(float)
    elfs = ev.build_avr("eff3", GENERATED, d / "avr", P, T)
    run = ev.run_avr(elfs)
    fp = ev.footprint("eff3", GENERATED, d / "fp")
    return {"P": P, "T": T, "run": run, "fp": fp}


def test_avr_forward_matches_reference(avr_run, m3):
    P, run = avr_run["P"], avr_run["run"]
    assert len(run.forward) == len(P)
    ok = np.all(np.isfinite(P), axis=1) & np.all((P >= 0) & (P <= 800e3), axis=1)
    rows = {"tip": np.array([r["tip"] for r in run.forward])[ok],
            "J": np.array([r["J"] for r in run.forward]).reshape(-1, 3, 3)[ok],
            "dl": np.array([r["dl"] for r in run.forward])[ok]}
    status = np.array([r["status"] for r in run.forward])
    assert np.all(status[ok] == 0) and list(status[~ok]) == [3, 1, 2]
    ref = ef.reference_forward(m3.eff, P[ok])
    e = ef.normalized_errors(rows, ref, ref["tip"][np.argmin(P[ok].sum(axis=1))])
    cyc = np.array([r["cycles"] for r in run.forward])[ok]
    REPORT[f"AVR float (simavr), {ok.sum()} triples"] = ", ".join(f"{k} {v:.1e}" for k, v in e.items())
    REPORT["AVR cycles per forward"] = (f"min {cyc.min()}, median {int(np.median(cyc))}, max {cyc.max()} "
                                        f"(median {np.median(cyc) / 16e3:.2f} ms at 16 MHz)")
    print(f"\neff3 AVR forward: {REPORT['AVR cycles per forward']}; errors {e}")
    assert max(e.values()) <= BOUND["float"], e
    assert np.all(np.isfinite([r["tip"] for r in run.forward]))


def test_avr_inverse(avr_run, m3):
    T, run = avr_run["T"], avr_run["run"]
    st = np.array([r["status"] for r in run.inverse])
    assert np.all(st[:40] == 0) and np.all(st[40:45] == 4) and st[45] == 3
    p = np.array([r["p"] for r in run.inverse])
    assert np.all(np.isfinite(p))
    back = m3.forward(p[:40])["tip"]
    D = ef.workspace_extent(m3)["displacement_max"]
    err = float(np.max(np.linalg.norm(back - T[:40], axis=1)) / D)
    cyc = np.array([r["cycles"] for r in run.inverse])
    REPORT["AVR cycles per inverse"] = (f"reachable: median {int(np.median(cyc[:40]))}, max {cyc[:40].max()}; "
                                        f"unreachable (Newton): median {int(np.median(cyc[40:45]))}, "
                                        f"max {cyc[40:45].max()}; round trip error {err:.1e} D")
    print(f"\neff3 AVR inverse: {REPORT['AVR cycles per inverse']}")
    assert err <= 1e-5


def test_avr_footprint(avr_run):
    fp, run = avr_run["fp"], avr_run["run"]
    REPORT["AVR footprint"] = (f"flash {fp['flash_bytes']} B, static RAM {fp['ram_bytes']} B, stack (measured, "
                               f"below the call) {run.stack_below_call} B, forward chain "
                               f"{fp['stack_forward_chain_bytes']} B, inverse chain {fp['stack_inverse_chain_bytes']} B")
    print(f"\neff3 AVR footprint: {REPORT['AVR footprint']}")
    assert fp["ram_bytes"] <= 64, fp["ram_symbols"]
    assert not fp["uses_malloc"] and not fp["malloc_symbols"]
    assert fp["stack_dynamic"] == [] and not fp["indirect_calls"]
    assert run.stack_below_call < 1024


# ============================================================================ figure, extent, CLI
def test_workspace_extent(m3):
    """The paper's end-effector deflects its tip by up to 15 mm: eff3's offset is chosen for that."""
    w = ef.workspace_extent(m3)
    REPORT["workspace"] = (f"one MPAM at 800 kPa: lateral {w['one_full_lateral'] * 1e3:.2f} mm, z "
                           f"{w['one_full_z'] * 1e3:.2f} mm (rest {w['rest_z'] * 1e3:.1f} mm); lateral reach "
                           f"{w['lateral_max'] * 1e3:.2f} mm; largest displacement {w['displacement_max'] * 1e3:.2f} "
                           f"mm; theta max {w['theta_max']:.3f} rad")
    assert 13e-3 <= w["one_full_lateral"] <= 18e-3
    assert w["theta_max"] < math.pi / 2


def test_workspace_figure_exists():
    p = ROOT / "docs" / "figures" / "eff3_workspace.png"
    assert p.is_file() and p.stat().st_size > 20_000
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = (ROOT / "docs" / "effector.md").read_text()
    assert "figures/eff3_workspace.png" in doc and "python -m mpam_codegen.reports.effector_plot" in doc


def test_cli_solve(m3):
    r = subprocess.run([sys.executable, "-m", "mpam_codegen", "solve", "--scene", "eff3", "--json",
                        "0", "0", "0", "800e3", "0", "0"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    y = m3.forward(np.array([[0, 0, 0], [800e3, 0, 0]]))
    assert np.allclose([row["tip"] for row in rows], y["tip"], rtol=0, atol=1e-15)
    bad = subprocess.run([sys.executable, "-m", "mpam_codegen", "solve", "--scene", "eff3", "1", "2"],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and "triples" in bad.stderr


def test_zz_report():
    print("\n--- end-effector measurements ---")
    for k, v in REPORT.items():
        print(f"{k}: {v}")
