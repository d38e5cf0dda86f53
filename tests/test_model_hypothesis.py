"""Random scenes with hypothesis (issue 2).

* VALID scenes always solve: finite outputs over their range and beyond to
  1e8 Pa, beta on its branch, the stage where P_c puts it, and agreement with
  the mpmath reference (normalized error <= 1e-12).
* INVALID scenes, each breaking one bound, always raise SceneError (from
  Scene.from_dict / load or from Model), never another exception, with a
  message that names the source and the key.

Examples per test: $MPAM_HYPOTHESIS_EXAMPLES (default 25 valid, 4x that for the
cheap invalid ones).  Deterministic by default (derandomize, no example
database written into the repository); $MPAM_HYPOTHESIS_RANDOM=1 explores.
"""
from __future__ import annotations

import copy
import math
import os
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, assume, given, note, settings
from hypothesis import strategies as st

from mpam_codegen.physics.model import Model
from mpam_codegen.spec import C_KEYWORDS, FIELDS, Scene, SceneError, load

N = int(os.environ.get("MPAM_HYPOTHESIS_EXAMPLES", "25"))
RANDOM = os.environ.get("MPAM_HYPOTHESIS_RANDOM", "") not in ("", "0")
COMMON = dict(deadline=None, database=None, derandomize=not RANDOM,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
MAGIC_DEG = math.degrees(math.atan(math.sqrt(2.0)))
SOURCE = "hyp/scene_under_test.toml"


def floats(lo, hi, **kw):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False, **kw)


@contextmanager
def no_reference_disk_cache():
    """Random scenes are never asked twice: keep them out of the reference's disk cache."""
    old = os.environ.get("MPAM_CODEGEN_CACHE")
    os.environ["MPAM_CODEGEN_CACHE"] = "off"
    try:
        yield
    finally:
        if old is None:
            del os.environ["MPAM_CODEGEN_CACHE"]
        else:
            os.environ["MPAM_CODEGEN_CACHE"] = old


# --------------------------------------------------------------------------- valid scenes
@st.composite
def valid_scenes(draw) -> dict:
    E = draw(floats(1e5, 1e7))
    nu = draw(floats(0.3, 0.5, exclude_min=True))
    r_b = draw(floats(0.3e-3, 2e-3))
    gap = draw(st.one_of(st.just(0.0), floats(1e-9 * r_b, 0.1 * r_b)))  # the loader: 0 or >= 1e-9 r_b
    r_o = r_b - gap
    r_i = draw(floats(0.05, 0.95)) * r_o
    l0 = draw(floats(10e-3, 200e-3))
    k1 = draw(st.one_of(st.just(1.0), floats(0.97, 1.03)))
    k2 = draw(st.one_of(st.just(0.0), floats(-2e-4, 2e-4)))
    alpha_deg = draw(floats(20.0, 80.0).filter(lambda a: abs(a - MAGIC_DEG) > 0.01))
    # closed forms (MODEL.md 2-5): the stage-0 strain at contact and the locking angle
    eps_c = gap * (1 - 2 * nu) / (r_o * (2 - nu))
    cot2_lock = (r_o**2 + (1 - 2 * nu) * r_i**2) / (4 * (1 - nu) * r_o**2)
    beta_lock = math.atan(1 / math.sqrt(cot2_lock))
    ca = math.cos(math.radians(alpha_deg))
    cos_rest, cos_c = ca * (1 - k2 / l0) / k1, ca * (1 + eps_c - k2 / l0) / k1
    assume(0.05 < cos_rest < 0.995 and 0.05 < cos_c < 0.995)
    # beta_c not within 0.01 deg of this scene's own lock (54.7356 deg only at nu = 0.5): much
    # nearer, the model loses digits (strict xfail
    # test_model_reference.py::test_hard_case_alpha_nearer_lock_every_field_1e12)
    assume(abs(math.acos(cos_c) - beta_lock) > math.radians(0.01))
    p_max = draw(floats(1e4, 2e6))
    p_min = draw(st.one_of(st.just(0.0), floats(1e-3, 0.5 * p_max)))  # the loader: 0 or >= 1e-3 Pa
    return {
        "name": draw(st.from_regex(r"[a-z][a-z0-9_]{0,12}", fullmatch=True).filter(lambda s: s not in C_KEYWORDS)),
        "actuator": dict(E=E, nu=nu, r_i=r_i, r_b=r_b, gap=gap, alpha_deg=alpha_deg, l0=l0, k1=k1, k2=k2),
        "range": {"p_min": p_min, "p_max": p_max},
    }


def _pressures(m: Model, sc: Scene) -> np.ndarray:
    c = m.const
    lo, hi = sc.range.p_min, sc.range.p_max
    p = [*np.linspace(lo, hi, 7), 1e6, 1e7, 1e8, 2 * c.P_c, 5 * c.P_c,
         c.P_c, float(np.nextafter(c.P_c, np.inf)), float(np.nextafter(c.P_c, -np.inf))]
    p = np.unique(np.array([x for x in p if x >= lo]))
    return p


# no shrinking: every example costs a reference solve (~0.3 s); a failure is reported as drawn
@settings(max_examples=N, phases=(Phase.explicit, Phase.reuse, Phase.generate), **COMMON)
@given(data=valid_scenes())
def test_valid_scene_always_solves(data, mt):
    sc = Scene.from_dict(data, source=SOURCE)
    m = Model(sc)
    c = m.const
    note(f"P_c = {c.P_c!r}, beta_c = {c.beta_c!r}, beta_lock = {c.beta_lock!r}")
    assert m.has_contact and 0 <= c.P_c < math.inf and c.delta_beta != 0
    p = _pressures(m, sc)
    y = m.forward(p)
    for k in FIELDS:
        assert np.all(np.isfinite(y[k])), k
    np.testing.assert_array_equal(y["stage"], (p >= c.P_c).astype(np.int8))
    assert np.all(mt.on_branch(m, y["beta"], y["stage"])), "beta off its branch"
    s1 = y["stage"] == 1
    u = (y["beta"][s1] - c.beta_c) / c.delta_beta
    assert np.all((u >= 0) & (u < 1))
    assert np.all(u[p[s1] >= c.P_c * (1 + 1e-9) + 1e-3] > 0)
    assert np.all(y["p_o"] >= -1e-9 * max(np.max(y["p_o"]), 0.0))
    # and against the reference, also at points spread evenly in beta along the branch
    q = np.unique(np.concatenate([p, mt.branch_ladder(m, p.max(), 40)]))
    with no_reference_disk_cache():
        r = mt.reference_at(m, q)
    yq = m.forward(q)
    mt.assert_agrees(yq, r, mt.TOL_MODEL, "random valid scene", p=q)


# --------------------------------------------------------------------------- invalid scenes
KEYWORDS = ["int", "float", "double", "return", "struct", "while", "static", "void", "unsigned", "char"]
NUMERIC = ["E", "nu", "r_i", "r_b", "gap", "alpha_deg", "l0", "k1", "k2"]
REQUIRED = ["E", "nu", "r_i", "r_b", "gap", "alpha_deg", "l0"]
# a value that is neither a number nor finite
WRONG_TYPE = st.one_of(st.text(max_size=5), st.booleans(), st.lists(st.integers(0, 3), max_size=2),
                       st.dictionaries(st.sampled_from("abc"), st.integers(0, 3), min_size=1, max_size=1))
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
BARE_KEY = st.from_regex(r"[A-Za-z_][A-Za-z0-9_-]{0,10}", fullmatch=True)


@st.composite
def invalid_scenes(draw):
    """A valid scene with ONE thing broken; returns (data, key, section) that the message must name."""
    d = copy.deepcopy(draw(valid_scenes()))
    a, rng = d["actuator"], d["range"]
    r_o = a["r_b"] - a["gap"]
    cos_a = math.cos(math.radians(a["alpha_deg"]))
    kind = draw(st.sampled_from([
        "r_i_ge_r_o", "r_i_le_0", "nu_le_0", "nu_gt_half", "alpha_le_0", "alpha_ge_90", "k1_small",
        "k1_le_0", "k2_large", "k2_negative", "p_max_le_p_min", "p_max_huge", "p_min_negative", "E_le_0",
        "r_b_le_0", "gap_negative", "gap_ge_r_b", "l0_le_0", "unknown_key", "unknown_section",
        "wrong_type", "non_finite", "bad_name", "missing_key", "bad_model", "bad_fields", "bad_real",
        "bad_tier", "bad_max_error", "bad_inverse", "E_implausible", "alpha_degenerate", "k1_implausible",
        "k2_beyond_l0", "r_b_implausible", "l0_implausible", "gap_tiny", "p_min_tiny", "p_max_below_1",
        "huge_int", "extreme_finite",
    ]))
    section, key = "actuator", None
    if kind == "r_i_ge_r_o":
        key, a["r_i"] = "r_i", r_o * draw(floats(1.0, 3.0))
    elif kind == "r_i_le_0":
        key, a["r_i"] = "r_i", draw(floats(-1e-3, 0.0))
    elif kind == "nu_le_0":
        key, a["nu"] = "nu", draw(floats(-1.0, 0.0))
    elif kind == "nu_gt_half":
        key, a["nu"] = "nu", draw(floats(0.5, 10.0, exclude_min=True))
    elif kind == "alpha_le_0":
        key, a["alpha_deg"] = "alpha_deg", draw(floats(-360.0, 0.0))
    elif kind == "alpha_ge_90":
        key, a["alpha_deg"] = "alpha_deg", draw(floats(90.0, 360.0))
    elif kind == "k1_small":  # cos(beta) at rest above 1
        key, a["k1"] = "k1", cos_a * (1 - a["k2"] / a["l0"]) * draw(floats(0.01, 0.999))
    elif kind == "k1_le_0":
        key, a["k1"] = "k1", draw(floats(-2.0, 0.0))
    elif kind == "k2_large":  # cos(beta) at or below 0
        key, a["k2"] = "k2", a["l0"] * draw(floats(1.0, 10.0))
    elif kind == "k2_negative":  # cos(beta) at rest above 1
        key, a["k2"] = "k2", a["l0"] * (1 - a["k1"] / cos_a) * draw(floats(1.001, 10.0))
    elif kind == "p_max_le_p_min":
        section, key = "range", "p_max"
        rng["p_min"] = draw(floats(1e3, 1e8))
        rng["p_max"] = rng["p_min"] * draw(floats(0.0, 1.0))
    elif kind == "p_max_huge":
        section, key, rng["p_max"] = "range", "p_max", draw(floats(1.0000001e9, 1e300))
    elif kind == "p_min_negative":
        section, key, rng["p_min"] = "range", "p_min", draw(floats(-1e6, -1e-3))
    elif kind == "E_le_0":
        key, a["E"] = "E", draw(floats(-1e7, 0.0))
    elif kind == "r_b_le_0":
        key, a["r_b"] = "r_b", draw(floats(-1e-3, 0.0))
    elif kind == "gap_negative":
        key, a["gap"] = "gap", draw(floats(-1e-3, -1e-12))
    elif kind == "gap_ge_r_b":
        key, a["gap"] = "gap", a["r_b"] * draw(floats(1.0, 5.0))
    elif kind == "l0_le_0":
        key, a["l0"] = "l0", draw(floats(-1.0, 0.0))
    elif kind == "unknown_key":
        section = draw(st.sampled_from(["actuator", "range", "outputs", "target"]))
        known = {"actuator": NUMERIC + ["model"], "range": ["p_min", "p_max"], "outputs": ["fields", "inverse"],
                 "target": ["real", "tier", "max_error"]}[section]
        key = draw(BARE_KEY.filter(lambda k: k not in known))
        d.setdefault(section, {})[key] = draw(st.one_of(floats(-1.0, 1.0), st.text(max_size=3)))
    elif kind == "unknown_section":
        section, key = None, draw(BARE_KEY.filter(lambda k: k not in ("name", "actuator", "range", "outputs", "target")))
        d[key] = draw(st.one_of(st.just({"x": 1.0}), floats(0.0, 1.0)))
    elif kind == "wrong_type":
        section, key = draw(st.sampled_from([("actuator", k) for k in NUMERIC] + [("range", "p_max"), ("range", "p_min"),
                                                                                 ("target", "max_error")]))
        d.setdefault(section, {})[key] = draw(WRONG_TYPE)
    elif kind == "non_finite":
        section, key = draw(st.sampled_from([("actuator", k) for k in NUMERIC] + [("range", "p_max"), ("range", "p_min"),
                                                                                 ("target", "max_error")]))
        d.setdefault(section, {})[key] = draw(NON_FINITE)
    elif kind == "bad_name":
        section, key = None, "name"
        d["name"] = draw(st.one_of(
            st.from_regex(r"[A-Z0-9_][a-z0-9_]{0,8}", fullmatch=True),  # must start lower case
            st.from_regex(r"[a-z][a-z0-9_]{0,5}[-. A-Z+][a-z0-9]{0,3}", fullmatch=True),  # bad character
            st.from_regex(r"[a-z][a-z0-9_]{32,40}", fullmatch=True),  # too long
            st.sampled_from(KEYWORDS), st.just(""), st.integers(0, 9), st.lists(st.just("a"), max_size=1)))
    elif kind == "missing_key":
        key = draw(st.sampled_from(REQUIRED + ["name", "p_max"]))
        if key == "name":
            section = None
            del d["name"]
        elif key == "p_max":
            section = "range"
            del rng["p_max"]
        else:
            del a[key]
    elif kind == "bad_model":
        key, a["model"] = "model", draw(st.one_of(st.text(max_size=8).filter(lambda s: s not in ("force-balance", "seed-printed")),
                                                  st.integers(0, 3)))
    elif kind == "bad_fields":
        section, key = "outputs", "fields"
        d["outputs"] = {"fields": draw(st.one_of(st.just([]), st.just("dl"), st.just(["dl", "dl"]),
                                                 st.lists(st.sampled_from(["dl", "DL", "force", "beta_deg"]), min_size=1).filter(
                                                     lambda f: not set(f) <= {"dl"})))}
    elif kind == "bad_real":
        section, key = "target", "real"
        d["target"] = {"real": draw(st.sampled_from(["single", "float32", "long double", "", 1, True]))}
    elif kind == "bad_tier":
        section, key = "target", "tier"
        d["target"] = {"tier": draw(st.sampled_from(["fast", "AUTO", "", 0]))}
    elif kind == "bad_max_error":
        section, key = "target", "max_error"
        d["target"] = {"max_error": draw(st.one_of(floats(-1.0, 0.0), floats(1.0, 10.0)))}
    elif kind == "bad_inverse":
        section, key = "outputs", "inverse"
        d["outputs"] = {"inverse": draw(st.sampled_from(["true", 1, 0, "yes", [True]]))}
    elif kind == "E_implausible":
        key, a["E"] = "E", draw(st.one_of(floats(5e-324, 999.0), floats(1.0001e12, 1e308), st.just(5e-324)))
    elif kind == "alpha_degenerate":  # inside (0, 90) but within 0.5 deg of an end
        key, a["alpha_deg"] = "alpha_deg", draw(st.one_of(floats(1e-300, 0.4999), floats(89.5001, 89.9999999)))
    elif kind == "k1_implausible":
        key, a["k1"] = "k1", draw(st.one_of(floats(1e-300, 0.00999), floats(100.001, 1e300)))
    elif kind == "k2_beyond_l0":
        key, a["k2"] = "k2", a["l0"] * draw(floats(1.0001, 1e6)) * draw(st.sampled_from([1, -1]))
    elif kind == "r_b_implausible":  # r_i and gap scaled along: only r_b's own bound is broken
        f = draw(st.one_of(floats(1e-300, 0.99e-6), floats(1.0001, 1e300))) / a["r_b"]
        key = "r_b"
        a["r_b"], a["r_i"], a["gap"] = a["r_b"] * f, a["r_i"] * f, a["gap"] * f
    elif kind == "l0_implausible":
        key, a["l0"] = "l0", draw(st.one_of(floats(1e-300, 0.999e-4), floats(10.0001, 1e300)))
        a["k2"] = 0.0
    elif kind == "gap_tiny":
        key, a["gap"] = "gap", a["r_b"] * draw(floats(1e-300, 0.999e-9))
    elif kind == "p_min_tiny":
        section, key, rng["p_min"] = "range", "p_min", draw(floats(1e-300, 0.999e-3))
    elif kind == "p_max_below_1":
        section, key = "range", "p_max"
        rng["p_min"], rng["p_max"] = 0.0, draw(floats(1e-300, 0.999))
    elif kind == "huge_int":  # a Python int beyond the doubles (from_dict only: TOML ints are 64-bit)
        key = draw(st.sampled_from(NUMERIC))
        a[key] = draw(st.integers(309, 2000).map(lambda e: 10**e)) * draw(st.sampled_from([1, -1]))
    elif kind == "extreme_finite":  # former crashes in Model (ZeroDivisionError, OverflowError)
        key, changes = draw(st.sampled_from([
            ("E", dict(E=5e-324)), ("r_b", dict(r_b=1e-300, r_i=0.4e-300, gap=0.02e-300)),
            ("r_b", dict(r_b=1e300, r_i=0.4e300, gap=0.02e300))]))
        a.update(changes)
    return d, key, section, kind


def _check_message(msg: str, source: str, key: str, section: str | None) -> None:
    assert msg.startswith(source + ":"), f"message does not start with the source {source!r}: {msg!r}"
    assert key in msg, f"message does not name the key {key!r}: {msg!r}"
    if section is not None and key != "name":
        assert f"[{section}]" in msg, f"message does not name the section [{section}]: {msg!r}"


def _build(data, source):
    """from_dict then Model: the two places a scene can be refused."""
    sc = Scene.from_dict(data, source=source)
    return Model(sc)


@settings(max_examples=4 * N, **COMMON)
@given(case=invalid_scenes())
def test_invalid_scene_raises_scene_error_naming_source_and_key(case):
    data, key, section, kind = case
    note(f"kind = {kind}")
    with pytest.raises(SceneError) as exc:  # any other exception fails the test
        _build(data, SOURCE)
    _check_message(str(exc.value), SOURCE, key, section)


@settings(max_examples=N, **COMMON)
@given(case=invalid_scenes())
def test_invalid_scene_file_message_starts_with_its_path(case, mt):
    data, key, section, kind = case
    note(f"kind = {kind}")
    assume(kind != "huge_int")  # TOML integers are 64-bit
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "broken_scene.toml"
        mt.write_toml(path, data)
        with pytest.raises(SceneError) as exc:
            Model(load(path))
        _check_message(str(exc.value), str(path), key, section)
        # a path given as a string is the same source
        with pytest.raises(SceneError) as exc2:
            Model(load(str(path)))
        assert str(exc2.value) == str(exc.value)


def test_cli_exits_2_with_error_on_invalid_scene_file(tmp_path, mpam60, mt):
    data = mpam60.to_dict()
    data["actuator"]["r_i"] = 0.6e-3  # above r_b - gap
    path = tmp_path / "bad_r_i.toml"
    mt.write_toml(path, data)
    out = subprocess.run([sys.executable, "-m", "mpam_codegen", "solve", "--scene", str(path), "1e5"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert out.stderr.startswith("error: "), out.stderr
    assert str(path) in out.stderr and "[actuator] r_i" in out.stderr
    assert "Traceback" not in out.stderr and out.stdout == ""


def test_cli_exits_2_on_model_level_error(tmp_path, mpam60, mt):
    """Refused by Model (k2 pushes cos(beta) to 0), not by the loader."""
    data = mpam60.to_dict()
    data["actuator"]["k2"] = data["actuator"]["l0"]
    path = tmp_path / "bad_k2.toml"
    mt.write_toml(path, data)
    out = subprocess.run([sys.executable, "-m", "mpam_codegen", "solve", "--scene", str(path), "1e5"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.startswith("error: ") and "k2" in out.stderr, out.stderr


# --------------------------------------------------------------------------- regressions
def test_huge_integer_value_is_a_scene_error(mpam60):
    """Regression: from_dict with E = 10**400 raised OverflowError from float(v)."""
    data = mpam60.to_dict()
    data["actuator"]["E"] = 10**400
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(data, source=SOURCE)
    _check_message(str(exc.value), SOURCE, "E", "actuator")
    assert "too large for a double" in str(exc.value)


@pytest.mark.parametrize("key, changes", [
    ("E", dict(E=5e-324)), ("r_b", dict(r_b=1e-300, r_i=0.4e-300, gap=0.02e-300)),
    ("r_b", dict(r_b=1e300, r_i=0.4e300, gap=0.02e300))], ids=["E_subnormal", "r_b_tiny", "r_b_huge"])
def test_extreme_finite_values_give_scene_error_not_crash(key, changes, mpam60):
    """Regression: these passed the loader and crashed Model (R_scale = |det_c| sin^2(beta_c)/(E r_o^2)):
    ZeroDivisionError, ZeroDivisionError, OverflowError."""
    data = mpam60.to_dict()
    data["actuator"].update(changes)
    with pytest.raises(SceneError) as exc:
        _build(data, SOURCE)
    _check_message(str(exc.value), SOURCE, key, "actuator")


def test_contact_solve_stays_on_branch_at_p_c(mt):
    """Regression: at P = P_c the unsafeguarded Newton polish landed one ulp outside the branch
    (u = -2.3e-15, beta = beta_c - 1 ulp, dr = -3.3e-20 < gap = 0 for the first scene)."""
    cases = [
        dict(E=159688.0, nu=0.5, r_i=0.15e-3, r_b=0.3e-3, gap=0.0, alpha_deg=52.0, l0=0.125),
        dict(E=1512573.3601894157, nu=0.3956825222003948, r_b=0.0007868138373067288, gap=6.142885029582633e-05,
             r_i=0.0006714378581558588, alpha_deg=52.276685902563216, l0=0.09085654334211293),
        dict(E=7874965.66264926, nu=0.3648580391572426, r_b=0.0011019439640861486, gap=0.0,
             r_i=0.0007239979791662314, alpha_deg=63.75788017821229, l0=0.04101343569436002),
    ]
    for act in cases:
        m = Model(Scene.from_dict({"name": "x", "actuator": act, "range": {"p_max": 1e6}}, source=SOURCE))
        c = m.const
        p = np.array([c.P_c, float(np.nextafter(c.P_c, np.inf))])
        y = m.forward(p)
        assert np.all(y["stage"] == 1)
        assert np.all(mt.on_branch(m, y["beta"], y["stage"])), (act, y["beta"] - c.beta_c)
        assert y["beta"][0] == c.beta_c
        assert y["dr"][0] == pytest.approx(act["gap"], rel=1e-13, abs=0)


# --------------------------------------------------------------------------- anything the loader accepts
def _log_uniform(lo, hi):
    return floats(math.log(lo), math.log(hi)).map(math.exp)


@st.composite
def accepted_scenes(draw) -> dict:
    """Any values inside the loader's bounds, physical or not (log-uniform over their decades)."""
    r_b = draw(_log_uniform(1e-6, 1.0))
    gap = draw(st.one_of(st.just(0.0), _log_uniform(1e-9 * r_b, 0.999 * r_b)))
    r_o = r_b - gap
    l0 = draw(_log_uniform(1e-4, 10.0))
    act = dict(E=draw(_log_uniform(1e3, 1e12)), nu=draw(st.one_of(st.just(0.5), floats(1e-6, 0.5))),
               r_b=r_b, gap=gap, r_i=r_o * draw(_log_uniform(1.001e-4, 0.99999)),
               alpha_deg=draw(floats(0.5, 89.5)), l0=l0,
               k1=draw(st.one_of(floats(0.9, 1.1), _log_uniform(0.01, 100.0))),
               k2=draw(st.one_of(st.just(0.0), floats(-l0, l0))))
    return {"name": "fuzz", "actuator": act, "range": {"p_max": draw(_log_uniform(1.0, 1e9))}}


@settings(max_examples=2 * N, **COMMON)
@given(data=accepted_scenes())
def test_any_accepted_scene_builds_or_raises_scene_error(data, mt):
    """Never another exception than SceneError; and a model that builds gives finite outputs
    on its branch at p_min, P_c, P_c + 1 ulp, p_max and 1e8 Pa."""
    try:
        m = _build(data, SOURCE)
    except SceneError as exc:
        assert str(exc).startswith(SOURCE + ": ")
        return
    c = m.const
    p = np.array(sorted({x for x in (0.0, c.P_c, float(np.nextafter(c.P_c, np.inf)), data["range"]["p_max"], 1e8)
                         if math.isfinite(x)}))
    y = m.forward(p)
    for k in FIELDS:
        assert np.all(np.isfinite(y[k])), k
    assert np.all(mt.on_branch(m, y["beta"], y["stage"]))
