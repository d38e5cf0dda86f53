"""The scene loader (MODEL.md section 7): shipped scenes, paths, and explicit error messages.

Every error names the file (source), the key and the bound it breaks.
"""
from __future__ import annotations

import math
import shutil
from importlib import resources

import pytest

from mpam_codegen.physics.model import Model
from mpam_codegen.spec import FIELDS, P_MAX_BOUND, Scene, SceneError, load, shipped

SRC = "tests/scene_under_test.toml"


def _mutated(base: Scene, section: str | None, key: str, value) -> dict:
    d = base.to_dict()
    if section is None:
        d[key] = value
    else:
        d.setdefault(section, {})[key] = value
    return d


def _error(data: dict, source: str = SRC) -> str:
    """The message of the SceneError that from_dict, or else Model, raises."""
    with pytest.raises(SceneError) as exc:
        Model(Scene.from_dict(data, source=source))
    msg = str(exc.value)
    assert msg.startswith(source + ": "), msg
    return msg


# --------------------------------------------------------------------------- shipped scenes
@pytest.mark.parametrize("name, l0", [("mpam60", 60e-3), ("mpam70", 70e-3)])
def test_shipped_scene_loads_by_name(name, l0):
    sc = load(name)
    assert sc.name == name and sc.source == f"scenes/{name}.toml"
    a = sc.actuator
    assert (a.E, a.nu, a.r_i, a.r_b, a.gap, a.alpha_deg, a.l0) == (0.9e6, 0.4999, 0.25e-3, 0.55e-3, 0.015e-3, 36.0, l0)
    assert (a.k1, a.k2, a.model) == (1.0, 0.0, "force-balance")
    assert a.r_o == pytest.approx(0.535e-3, rel=1e-15)
    assert (sc.range.p_min, sc.range.p_max) == (0.0, 800e3)
    assert sc.outputs.fields == FIELDS and sc.outputs.inverse is True
    assert (sc.target.real, sc.target.tier, sc.target.max_error) == ("float", "auto", 2e-6)
    Model(sc)  # and it is a meaningful model


def test_shipped_lists_both_paper_scenes():
    assert {"mpam60", "mpam70"} <= set(shipped())


def test_unknown_shipped_name():
    with pytest.raises(SceneError, match=r"^mpam99: no such scene file, and no shipped scene of that name \(shipped: .*mpam60"):
        load("mpam99")


# --------------------------------------------------------------------------- paths
def test_scene_loads_from_a_path(tmp_path):
    src = resources.files("mpam_codegen") / "scenes" / "mpam60.toml"
    path = tmp_path / "my_scene.toml"
    path.write_text(src.read_text(encoding="utf-8"), encoding="utf-8")
    for spec in (path, str(path)):
        sc = load(spec)
        assert sc.source == str(path)
        assert sc.actuator == load("mpam60").actuator and sc.range == load("mpam60").range


def test_path_without_suffix_that_exists_is_a_path(tmp_path):
    path = tmp_path / "mpam60"  # no suffix, but a file: the file wins over the shipped name
    shutil.copyfile(resources.files("mpam_codegen") / "scenes" / "mpam70.toml", path)
    assert load(path).actuator.l0 == 70e-3 and load(path).source == str(path)


def test_unreadable_path(tmp_path):
    path = tmp_path / "missing.toml"
    with pytest.raises(SceneError, match=r"missing\.toml: cannot be read"):
        load(path)


def test_invalid_toml_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('name = "x"\n[actuator\nE = 1\n', encoding="utf-8")
    with pytest.raises(SceneError) as exc:
        load(path)
    assert str(exc.value).startswith(f"{path}: is not valid TOML")


def test_file_error_starts_with_its_path(tmp_path, mpam60):
    text = (resources.files("mpam_codegen") / "scenes" / "mpam60.toml").read_text(encoding="utf-8")
    path = tmp_path / "bad_r_i.toml"
    path.write_text(text.replace("r_i = 0.25e-3", "r_i = 0.6e-3"), encoding="utf-8")
    with pytest.raises(SceneError) as exc:
        load(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: [actuator] r_i = 0.0006 ")
    assert "r_b - gap = 0.000535" in msg


def test_nan_in_file(tmp_path):
    text = (resources.files("mpam_codegen") / "scenes" / "mpam60.toml").read_text(encoding="utf-8")
    path = tmp_path / "nan.toml"
    path.write_text(text.replace("E = 0.9e6", "E = nan"), encoding="utf-8")
    with pytest.raises(SceneError, match=r"\[actuator\] E = nan must be finite"):
        load(path)


# --------------------------------------------------------------------------- explicit messages
def test_r_i_above_outer_radius_message(mpam60):
    msg = _error(_mutated(mpam60, "actuator", "r_i", 0.6e-3))
    assert "[actuator] r_i" in msg and "r_b - gap = 0.000535" in msg
    assert msg == (f"{SRC}: [actuator] r_i = 0.0006 must be below r_b - gap = 0.000535 (the tube's outer radius)")


def test_r_i_equal_outer_radius_rejected(mpam60):
    msg = _error(_mutated(mpam60, "actuator", "r_i", 0.55e-3 - 0.015e-3))
    assert "[actuator] r_i" in msg and "r_b - gap = 0.000535" in msg


def test_with_actuator_revalidates(mpam60):
    with pytest.raises(SceneError, match=r"\[actuator\] r_i = 0\.0006 must be below r_b - gap = 0\.000535"):
        mpam60.with_actuator(r_i=0.6e-3)


MESSAGES = [
    # (section, key, value, substrings the message must hold)
    ("actuator", "nu", 0.0, ["[actuator] nu = 0 ", "(0, 0.5]"]),
    ("actuator", "nu", 0.5000001, ["[actuator] nu = 0.5000001 ", "(0, 0.5]"]),  # never rounded to 0.5
    ("actuator", "nu", -0.3, ["[actuator] nu = -0.3", "(0, 0.5]"]),
    ("actuator", "alpha_deg", 0.0, ["[actuator] alpha_deg = 0 ", "[0.5, 89.5] degrees"]),
    ("actuator", "alpha_deg", 90.0, ["[actuator] alpha_deg = 90 ", "[0.5, 89.5] degrees"]),
    ("actuator", "alpha_deg", -10.0, ["[actuator] alpha_deg = -10", "[0.5, 89.5] degrees"]),
    ("actuator", "alpha_deg", 0.4, ["[actuator] alpha_deg = 0.4 ", "[0.5, 89.5] degrees"]),
    ("actuator", "alpha_deg", 89.6, ["[actuator] alpha_deg = 89.6 ", "[0.5, 89.5] degrees"]),
    ("actuator", "E", 0.0, ["[actuator] E = 0 ", "[1e3, 1e12] Pa"]),
    ("actuator", "E", -1e6, ["[actuator] E = -1000000 ", "[1e3, 1e12] Pa"]),
    ("actuator", "E", 5e-324, ["[actuator] E = 5e-324 ", "[1e3, 1e12] Pa"]),
    ("actuator", "E", 1e13, ["[actuator] E = 10000000000000 ", "[1e3, 1e12] Pa"]),
    ("actuator", "E", 10**400, ["[actuator] E ", "too large for a double"]),
    ("actuator", "E", "0.9e6", ["[actuator] E = '0.9e6'", "must be a number"]),
    ("actuator", "E", True, ["[actuator] E = True", "must be a number"]),
    ("actuator", "E", math.inf, ["[actuator] E = inf", "finite"]),
    ("actuator", "r_b", 0.0, ["[actuator] r_b = 0 ", "[1e-6, 1] m"]),
    ("actuator", "r_b", 2.0, ["[actuator] r_b = 2 ", "[1e-6, 1] m"]),
    ("actuator", "gap", -1e-6, ["[actuator] gap = -1e-06", "[0, r_b = 0.00055)"]),
    ("actuator", "gap", 0.55e-3, ["[actuator] gap = 0.00055", "[0, r_b = 0.00055)"]),
    ("actuator", "gap", 1e-15, ["[actuator] gap = 1e-15", "0 or at least 1e-9 r_b"]),
    ("actuator", "r_i", 0.0, ["[actuator] r_i = 0 ", "above 0"]),
    ("actuator", "r_i", 1e-9, ["[actuator] r_i = 1e-09", "bore must be open"]),
    ("actuator", "l0", 0.0, ["[actuator] l0 = 0 ", "[1e-4, 10] m"]),
    ("actuator", "l0", 20.0, ["[actuator] l0 = 20 ", "[1e-4, 10] m"]),
    ("actuator", "k1", 0.0, ["[actuator] k1 = 0 ", "[0.01, 100]"]),
    ("actuator", "k1", 1e3, ["[actuator] k1 = 1000 ", "[0.01, 100]"]),
    ("actuator", "k1", 0.5, ["[actuator] k1 = 0.5, k2 = 0", "at rest", "(0, 1)"]),
    ("actuator", "k2", 0.06, ["[actuator] k1 = 1, k2 = 0.06", "(0, 1)"]),
    ("actuator", "k2", -0.02, ["[actuator] k1 = 1, k2 = -0.02", "at rest", "(0, 1)"]),
    ("actuator", "k2", -0.1, ["[actuator] k2 = -0.1 ", "[-l0, l0] = [-0.06, 0.06] m"]),
    ("actuator", "model", "printed", ["[actuator] model = 'printed'", "force-balance, seed-printed"]),
    ("range", "p_max", 0.0, ["[range] p_max = 0 ", "above p_min = 0"]),
    ("range", "p_max", 2e9, ["[range] p_max = 2000000000 ", f"at most {P_MAX_BOUND:g}"]),
    ("range", "p_min", -1.0, ["[range] p_min = -1 ", "at least 0"]),
    ("range", "p_min", 800e3, ["[range] p_max = 800000 ", "above p_min = 800000"]),
    ("range", "p_min", 1e-6, ["[range] p_min = 1e-06 ", "0 or at least 1e-3 Pa"]),
    ("range", "p_max", 0.5, ["[range] p_max = 0.5 ", "at least 1 Pa"]),
    ("outputs", "fields", [], ["[outputs] fields = []", "non-empty list"]),
    ("outputs", "fields", ["dl", "force"], ["[outputs] fields", "'force'", "not one of"]),
    ("outputs", "fields", ["dl", "dl"], ["[outputs] fields", "twice"]),
    ("outputs", "inverse", "yes", ["[outputs] inverse = 'yes'", "true or false"]),
    ("target", "real", "half", ["[target] real = 'half'", "float, double"]),
    ("target", "tier", "fast", ["[target] tier = 'fast'", "auto, generic, newton"]),
    ("target", "max_error", 0.0, ["[target] max_error = 0 ", "(0, 1)"]),
    ("target", "max_error", 1.0, ["[target] max_error = 1 ", "(0, 1)"]),
    (None, "name", "Mpam", ["name = 'Mpam'", "C identifier"]),
    (None, "name", "int", ["name = 'int'", "C keyword"]),
    (None, "name", "a" * 33, ["name = '" + "a" * 33 + "'", "C identifier"]),
    (None, "name", "mpam-60", ["name = 'mpam-60'", "C identifier"]),
    (None, "name", 60, ["name = 60", "C identifier"]),
]


@pytest.mark.parametrize("section, key, value, parts", MESSAGES,
                         ids=[f"{s or 'top'}.{k}={v!r}"[:40] for s, k, v, _ in MESSAGES])
def test_error_message(section, key, value, parts, mpam60):
    msg = _error(_mutated(mpam60, section, key, value))
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"


@pytest.mark.parametrize("section, key", [(None, "colour"), (None, "Actuator"), ("actuator", "Young"),
                                          ("actuator", "alpha"), ("range", "pmax"), ("outputs", "field"),
                                          ("target", "reals")])
def test_unknown_section_or_key_rejected(section, key, mpam60):
    msg = _error(_mutated(mpam60, section, key, 1.0))
    where = key if section is None else f"[{section}] {key}"
    assert f"{SRC}: {where} is not a known key" in msg
    assert "known: " in msg  # and it lists what is known


def test_unknown_table_as_section(mpam60):
    d = mpam60.to_dict()
    d["braid"] = {"angle": 36.0}
    assert "braid is not a known key or section" in _error(d)


@pytest.mark.parametrize("section, key", [(None, "name"), ("actuator", "E"), ("actuator", "nu"), ("actuator", "r_i"),
                                          ("actuator", "r_b"), ("actuator", "gap"), ("actuator", "alpha_deg"),
                                          ("actuator", "l0"), ("range", "p_max")])
def test_missing_required_key(section, key, mpam60):
    d = mpam60.to_dict()
    del (d if section is None else d[section])[key]
    where = key if section is None else f"[{section}] {key}"
    assert _error(d) == f"{SRC}: {where} is missing"


@pytest.mark.parametrize("section", ["actuator", "range"])
def test_missing_section(section, mpam60):
    d = mpam60.to_dict()
    del d[section]
    assert _error(d) == f"{SRC}: [{section}] section is missing"


@pytest.mark.parametrize("where", [None, "actuator", "range"])
def test_non_string_key_rejected(where, mpam60):
    d = mpam60.to_dict()
    target = d if where is None else d[where]
    target[1] = 2
    target["zz"] = 3
    msg = _error(d)
    assert "1 is not a key name (keys are strings)" in msg
    if where is not None:
        assert f"[{where}] 1" in msg


def test_section_must_be_a_table(mpam60):
    d = mpam60.to_dict()
    d["actuator"] = [1, 2]
    assert _error(d) == f"{SRC}: [actuator] must be a table, got list"


def test_alpha_at_the_lock_is_an_empty_branch(mpam60, beta_lock60):
    """alpha chosen so that beta_c falls on beta_lock (the stage-0 shift included)."""
    c = Model(mpam60).const
    alpha = math.degrees(math.acos(math.cos(beta_lock60) / (1 + c.eps0 * c.P_c)))
    msg = _error(_mutated(mpam60, "actuator", "alpha_deg", alpha))
    assert "[actuator] alpha_deg" in msg and "contact branch is empty" in msg


# --------------------------------------------------------------------------- defaults and round trip
def test_defaults(mpam60):
    d = mpam60.to_dict()
    for k in ("k1", "k2", "model"):
        del d["actuator"][k]
    del d["range"]["p_min"], d["outputs"], d["target"]
    sc = Scene.from_dict(d)
    assert (sc.actuator.k1, sc.actuator.k2, sc.actuator.model) == (1.0, 0.0, "force-balance")
    assert sc.range.p_min == 0.0 and sc.outputs.fields == FIELDS and sc.outputs.inverse is False
    assert (sc.target.real, sc.target.tier, sc.target.max_error) == ("float", "auto", 2e-6)
    d["target"] = {"real": "double"}
    assert Scene.from_dict(d).target.max_error == 1e-12


def test_fields_in_canonical_order(mpam60):
    d = mpam60.to_dict()
    d["outputs"]["fields"] = ["dbeta_dp", "dl", "beta"]
    assert Scene.from_dict(d).outputs.fields == ("dl", "beta", "dbeta_dp")


def test_integers_accepted_as_numbers(mpam60):
    d = mpam60.to_dict()
    d["actuator"]["E"] = 900000
    d["range"]["p_max"] = 800000
    sc = Scene.from_dict(d)
    assert sc.actuator.E == 0.9e6 and isinstance(sc.actuator.E, float) and sc.range.p_max == 800e3


def test_round_trip(mpam60, mpam70):
    for sc in (mpam60, mpam70):
        back = Scene.from_dict(sc.to_dict(), source=sc.source)
        assert back == sc
