"""``fit`` (issue 12): scene parameters from measurements, docs/fit.md.

Synthetic measurements come from the mpmath reference (physics.lookup.reference_at), not from
the CasADi expressions the fit uses (calibrate.parametric), with known parameters; the noise is
the paper's 0.1 mm measurement error (Gaussian, sigma 0.1 mm).  Every CSV goes through the
reader, so the units and the mean-curve path are part of what is tested.
"""
from __future__ import annotations

import hashlib
import importlib.util
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen import cli
from mpam_codegen.calibrate import fit as F
from mpam_codegen.calibrate.data import DataError, read_csv
from mpam_codegen.calibrate.parametric import KEYS, parametric, q_of
from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import Scene, SceneError, load

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "mpam_codegen" / "scenes" / "data" / "mpam60_synthetic.csv"
SIGMA = 1e-4  # the paper's measurement error, m
LEVELS = np.arange(0.0, 801e3, 50e3)  # Pa, 17 set points
TRUE_K = {"k1": 1.02, "k2": 0.8e-3}
TRUE_4 = {"k1": 1.02, "k2": 0.8e-3, "E": 1.0e6, "gap": 0.018e-3}

_REF: dict = {}


@pytest.fixture(scope="module")
def base() -> Scene:
    return load("mpam60")


def ref_dl(base: Scene, true: dict, p: np.ndarray) -> np.ndarray:
    """The mpmath reference's dl of ``base`` with ``true`` at pressures ``p`` (cached)."""
    key = (tuple(sorted(true.items())), tuple(p))
    if key not in _REF:
        _REF[key] = reference_at(Model(base.with_actuator(**true)), p)["dl"]
    return _REF[key].copy()


def write_csv(path: Path, cols: dict, comment: str | None = None) -> Path:
    names = list(cols)
    n = len(cols[names[0]])
    lines = [f"# {comment}"] if comment else []
    lines.append(",".join(names))
    for i in range(n):
        lines.append(",".join(repr(float(cols[k][i])) if isinstance(cols[k][i], (float, np.floating))
                              else str(cols[k][i]) for k in names))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def hysteresis(p: np.ndarray, P_c: float, width: float = 3e-4) -> np.ndarray:
    s = np.maximum(p - P_c, 0) / 200e3
    return width * s * np.exp(1 - s)


def lab_csv(tmp_path: Path, base: Scene, true: dict, seed: int | None, runs: int = 5, name: str = "d.csv",
            directions: bool = True) -> Path:
    """Runs of inflation up / deflation down with a hysteresis band, as a lab records them."""
    y = ref_dl(base, true, LEVELS)
    h = hysteresis(LEVELS, Model(base.with_actuator(**true)).const.P_c) if directions else 0 * LEVELS
    rng = np.random.default_rng(seed) if seed is not None else None
    cols = {"run": [], "direction": [], "p_i": [], "dl": []}
    for run in range(1, runs + 1):
        for d, sign in (("inflate", 0.5), ("deflate", -0.5)) if directions else (("inflate", 0.0),):
            noise = rng.normal(0, SIGMA, len(LEVELS)) if rng is not None else np.zeros(len(LEVELS))
            cols["run"] += [run] * len(LEVELS)
            cols["direction"] += [d] * len(LEVELS)
            cols["p_i"] += list(LEVELS)
            cols["dl"] += list(y + sign * h + noise)
    if not directions:
        del cols["direction"]
    return write_csv(tmp_path / name, cols)


# ------------------------------------------------------------------ the model the fit differentiates
@pytest.mark.parametrize("changes", [{}, TRUE_4, {"nu": 0.5}, {"alpha_deg": 70.0}, {"gap": 0.0},
                                     {"r_i": 0.1e-3, "gap": 0.03e-3}])
def test_parametric_model_is_the_model(base, changes):
    """calibrate.parametric rebuilds the force-balance model on a parameter vector: its dl must be
    physics.model's (the model the generated C comes from) to rounding, also at P_c exactly.  The
    stage may differ at P_c itself only: the model rounds P_c up from 40 digits, the parametric
    form evaluates it in double (an ulp apart for some scenes; dl is continuous there)."""
    sc = base.with_actuator(**changes)
    m = Model(sc)
    p = np.concatenate([np.linspace(0, 1e6, 201), [m.const.P_c]])
    got = parametric().evaluate(p, q_of(sc.actuator), jac=False)
    want = m.forward(p)
    assert np.max(np.abs(got["dl"] - want["dl"])) <= 1e-13 * np.max(np.abs(want["dl"]))
    assert np.max(np.abs(got["beta"] - want["beta"])) <= 1e-14
    away = np.abs(p - m.const.P_c) > 1e-12 * m.const.P_c
    assert np.array_equal(got["stage"][away], want["stage"][away])
    assert abs(got["P_c"] - m.const.P_c) <= 1e-15 * m.const.P_c


def test_parameter_jacobian_matches_central_differences(base):
    """The implicit-function-theorem Jacobian (CasADi) against central differences of the same
    model (a check of the derivation only: the fit itself never differences)."""
    sc = base.with_actuator(**TRUE_4)
    q = q_of(sc.actuator)
    P = parametric()
    pc = P.constants(q)["P_c"]
    p = np.array([0.5 * pc, 1.2 * pc, 150e3, 400e3, 800e3, 5e6])
    J = P.evaluate(p, q)["J"]
    for k, name in enumerate(KEYS):
        h = 1e-6 * abs(q[k])
        qp, qm = q.copy(), q.copy()
        qp[k] += h
        qm[k] -= h
        fd = (P.evaluate(p, qp, jac=False)["dl"] - P.evaluate(p, qm, jac=False)["dl"]) / (2 * h)
        scale = np.max(np.abs(J[:, k]))
        assert scale > 0, name
        assert np.max(np.abs(fd - J[:, k])) <= 1e-6 * scale, name


# ------------------------------------------------------------------------------------ recovery
@pytest.mark.parametrize("true", [TRUE_K, TRUE_4, {"k1": 0.97, "k2": -0.5e-3, "r_i": 0.22e-3}],
                         ids=lambda t: ",".join(t))
def test_noise_free_data_recovers_the_parameters(tmp_path, base, true):
    """Issue 12: noise-free data recover the parameters to 1e-6 relative (measured: ~1e-12)."""
    path = write_csv(tmp_path / "d.csv", {"p_i": LEVELS, "dl": ref_dl(base, true, LEVELS)})
    res = F.fit(base, read_csv(path), tuple(true))
    for k, v in true.items():
        assert abs(res.values[k] - v) <= 1e-6 * abs(v), (k, res.values[k], v)
    assert np.max(np.abs(res.residuals)) < 1e-12


def test_noise_free_inflation_deflation_recovers_through_the_mean_curve(tmp_path, base):
    """With a hysteresis band symmetric about the curve, the mean of inflation and deflation is the
    curve: the parameters come back to 1e-6 and the reported width is the band's."""
    res = F.fit(base, read_csv(lab_csv(tmp_path, base, TRUE_K, seed=None, runs=2)), ("k1", "k2"))
    assert res.curve.mean_curve and len(res.curve.p) == len(LEVELS)
    for k, v in TRUE_K.items():
        assert abs(res.values[k] - v) <= 1e-6 * abs(v)
    h = hysteresis(LEVELS, Model(base.with_actuator(**TRUE_K)).const.P_c)
    assert res.hysteresis["max"] == pytest.approx(np.max(h), rel=1e-9)
    assert res.hysteresis["p_at_max"] == LEVELS[np.argmax(h)]


@pytest.mark.parametrize("seed", range(6))
def test_noisy_mean_curve_within_two_standard_errors(tmp_path, base, seed):
    """Issue 12: 0.1 mm noise, 5 runs of inflation and deflation with hysteresis: each recovered
    parameter within 2 standard errors of the truth.  (Seeds 0-5 are the first six; over seeds
    0-9 all 20 estimates are within 2 SE, the largest |z| is 1.74.)"""
    res = F.fit(base, read_csv(lab_csv(tmp_path, base, TRUE_K, seed)), ("k1", "k2"))
    for i, k in enumerate(res.free):
        assert abs(res.values[k] - TRUE_K[k]) <= 2 * res.se[i], (k, res.values[k], res.se[i])
    assert not res.warnings


@pytest.mark.parametrize("seed", range(4))
def test_noisy_four_parameters_within_two_standard_errors(tmp_path, base, seed):
    """k1, k2, E and gap from 5 runs without direction: within 2 SE of the truth, although the data
    hardly separate k1, k2 and E (which the fit says: |correlation| > 0.95)."""
    res = F.fit(base, read_csv(lab_csv(tmp_path, base, TRUE_4, seed, directions=False)), tuple(TRUE_4))
    for i, k in enumerate(res.free):
        assert abs(res.values[k] - TRUE_4[k]) <= 2 * res.se[i], (k, res.values[k], res.se[i])
    assert any("cannot separate k1 and E" in w for w in res.warnings)


def test_standard_errors_are_calibrated(base):
    """Over 40 seeds the normalised errors z = (estimate - truth) / SE must look like a standard
    normal: their standard deviation within [0.75, 1.33] and at least 85 % with |z| < 2.  Measured
    for these seeds (k1, k2): SD 1.15 and 1.18, 95 % and 92.5 % within 2 SE, 60 % and 62.5 % within
    1 SE.  The SD is raised by seed 1008, whose 85 noise values have a mean of -0.037 mm (3.4 times
    its standard error): the fit follows that offset (|z| = 3.8 and 4.0) and the estimate is the
    least-squares minimum (lower cost than the truth).  Halving the residual variance fails this."""
    p = np.tile(LEVELS, 5)
    y = np.tile(ref_dl(base, TRUE_K, LEVELS), 5)
    z = []
    for seed in range(40):
        rng = np.random.default_rng(1000 + seed)
        d = _data(p, y + rng.normal(0, SIGMA, len(y)))
        res = F.fit(base, d, ("k1", "k2"))
        z.append([(res.values[k] - TRUE_K[k]) / res.se[i] for i, k in enumerate(res.free)])
    z = np.array(z)
    assert np.all((0.75 <= z.std(axis=0)) & (z.std(axis=0) <= 1.33)), z.std(axis=0)
    assert np.all(np.mean(np.abs(z) < 2, axis=0) >= 0.85), np.mean(np.abs(z) < 2, axis=0)


def _data(p, dl):
    from mpam_codegen.calibrate.data import Data

    n = len(p)
    return Data("<synthetic>", "0" * 64, np.arange(2, n + 2), np.asarray(p, float), np.asarray(dl, float), None,
                None, None, {"p_i": "Pa", "dl": "m"}, {"p_i": 1, "dl": 2})


def test_units_do_not_change_the_fit(tmp_path, base):
    """The same measurements in kPa / mm and in Pa / m give the same parameters."""
    y = ref_dl(base, TRUE_K, LEVELS) + np.random.default_rng(7).normal(0, SIGMA, len(LEVELS))
    si = F.fit(base, read_csv(write_csv(tmp_path / "si.csv", {"p_i": LEVELS, "dl": y})), ("k1", "k2"))
    lab = F.fit(base, read_csv(write_csv(tmp_path / "lab.csv", {"p_i": LEVELS / 1e3, "dl": y * 1e3}), "kPa", "mm"),
                ("k1", "k2"))
    psi = F.fit(base, read_csv(write_csv(tmp_path / "psi.csv", {"p_i": LEVELS / 6894.757293168361, "dl": y * 1e6}),
                               "psi", "um"), ("k1", "k2"))
    for k in ("k1", "k2"):
        assert lab.values[k] == pytest.approx(si.values[k], rel=1e-9)
        assert psi.values[k] == pytest.approx(si.values[k], rel=1e-9)


def test_beta_column_is_compared_not_fitted(tmp_path, base):
    sc = base.with_actuator(**TRUE_K)
    ref = reference_at(Model(sc), LEVELS)
    path = write_csv(tmp_path / "b.csv", {"p_i": LEVELS, "dl": ref["dl"], "beta": np.degrees(ref["beta"])})
    res = F.fit(base, read_csv(path, angle_unit="deg"), ("k1", "k2"))
    assert np.max(np.abs(res.beta_residuals)) < 1e-10
    assert "beta (not fitted)" in F.report(res)


# ------------------------------------------------------------------------------ identifiability
def test_k1_and_alpha_cannot_be_separated_and_the_fit_says_so(tmp_path, base):
    """In the force-balance law alpha enters only through cos(alpha) / k1 (with k2): k1 and
    alpha_deg are one parameter.  The warning must name both."""
    true = {"k1": 1.02, "k2": 0.8e-3, "alpha_deg": 35.0}
    path = write_csv(tmp_path / "d.csv", {"p_i": LEVELS, "dl": ref_dl(base, true, LEVELS)})
    res = F.fit(base, read_csv(path), tuple(true))
    assert any("cannot separate k1 and alpha_deg" in w for w in res.warnings), res.warnings
    assert any(w.startswith("condition number") and "k1" in w and "alpha_deg" in w for w in res.warnings)
    assert res.cond > 1e10


def test_a_narrow_pressure_range_cannot_separate_k1_and_k2(tmp_path, base):
    """Measured only on the nearly straight part of the curve (100-200 kPa), the data fix one
    combination of k1 and k2 (correlation -0.99994 at the truth): warn.  Noise-free, so the
    Jacobian is the design's at the true parameters; with 0.1 mm noise the estimate may land far
    off where the local correlation is lower (docs/fit.md, "What the warning cannot see")."""
    p = np.linspace(100e3, 200e3, 11)
    path = write_csv(tmp_path / "d.csv", {"p_i": p, "dl": ref_dl(base, TRUE_K, p)})
    res = F.fit(base, read_csv(path), ("k1", "k2"))
    assert [w for w in res.warnings if "cannot separate k1 and k2" in w], res.warnings
    assert res.corr[0, 1] < -0.9999


def test_well_posed_data_do_not_warn(tmp_path, base):
    """The control: the full curve separates k1 and k2 (correlation -0.84)."""
    res = F.fit(base, read_csv(lab_csv(tmp_path, base, TRUE_K, seed=1)), ("k1", "k2"))
    assert res.warnings == []
    assert abs(res.corr[0, 1]) < 0.95 and res.cond < F.COND_WARN


# ------------------------------------------------------------------------------------- bad data
def _cli_error(capsys, args) -> str:
    rc = cli.main(args)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    return lines[0]


GOOD = ["p_i,dl", "0,0", "100,-0.7", "200,-2.6", "400,-6.4", "800,-11.8"]


def _rows(*lines):
    return "\n".join(lines) + "\n"


BAD = {
    "missing column": (_rows("p_i", "0", "100"), "row 1, column dl: is missing from the header"),
    "extra column": (_rows("p_i,dl,force", "0,0,1"), "row 1, column 3: 'force' is not a known column"),
    "unit in the name": (_rows("p_i [kPa],dl", "0,0"), "row 1, column 1: 'p_i [kPa]' is not a known column"),
    "semicolons": (_rows("p_i;dl", "0;0"), "(the delimiter is a comma)"),
    "extra value": (_rows(*GOOD[:3], "200,-2.6,7", *GOOD[4:]), "row 4, column 3: extra value '7'"),
    "short row": (_rows(*GOOD[:3], "200", *GOOD[4:]), "row 4, column dl: is missing (the row has 1 values"),
    "NaN": (_rows(*GOOD[:2], "100,nan", *GOOD[3:]), "row 3, column dl: 'nan' is not a finite number"),
    "Inf": (_rows(*GOOD[:2], "inf,-0.7", *GOOD[3:]), "row 3, column p_i: 'inf' is not a finite number"),
    "text": (_rows(*GOOD[:2], "100,-0.7mm", *GOOD[3:]), "row 3, column dl: '-0.7mm' is not a number"),
    "empty": (_rows(*GOOD[:2], "100,", *GOOD[3:]), "row 3, column dl: is empty"),
    "negative pressure": (_rows(*GOOD[:3], "-5,-0.1", *GOOD[4:]), "row 4, column p_i: -5 kPa is negative"),
    "duplicate row": (_rows(*GOOD, "200,-2.6"), "row 7, column p_i: duplicates row 4"),
    "duplicate in a run": (_rows("run,direction,p_i,dl", "1,inflate,0,0", "1,inflate,100,-0.7",
                                 "1,inflate,100,-0.8", "1,inflate,400,-6.4"),
                           "row 4, column p_i: duplicates row 3 (same run, direction and p_i)"),
    "bad direction": (_rows("direction,p_i,dl", "up,0,0"), "row 2, column direction: 'up' is not one of inflate, deflate"),
    "too few points": (_rows("p_i,dl", "100,-0.7", "200,-2.6", "100,-0.72"),
                       "row 4, column p_i: 2 distinct pressure(s) for 2 free parameter(s) (k1, k2): at least 3"),
    "all before contact": (_rows("p_i,dl", "0,0", "20,0.01", "40,-0.02", "55,0"),
                           "row 5, column p_i: every point lies below the contact pressure P_c = 60.2136 kPa"),
    "a dl of 5 m": (_rows(*GOOD[:4], "400,-5000", *GOOD[5:]),
                    "row 5, column dl: -5000 mm = -5 m cannot be the displacement of an actuator of length l0 = 0.06 m"),
    "kPa read as Pa is fine, MPa as kPa is not": (_rows(*GOOD[:5], "800000,-11.8"),
                                                  "row 6, column p_i: 800000 kPa = 8e+08 Pa is beyond"),
    "contraction recorded positive": (_rows("p_i,dl", "0,0", "100,0.7", "200,2.6", "400,6.4", "800,11.8"),
                                      "row 6, column dl: 11.8 mm is an elongation where the base scene contracts"),
    "beta in degrees": (_rows("p_i,dl,beta", "0,0,36", "100,-0.7,37"),
                        "row 2, column beta: 36 rad is not a braid angle in (0, 90) deg: is --angle-unit rad right?"),
    "no rows": (_rows("p_i,dl"), "row 1, column p_i: the file has a header but no data rows"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_data_is_one_line_naming_row_and_column(tmp_path, capsys, case):
    text, want = BAD[case]
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    line = _cli_error(capsys, ["fit", "--scene", "mpam60", "--data", str(path), "--free", "k1,k2",
                               "--pressure-unit", "kPa", "--length-unit", "mm", "--out", str(tmp_path / "f.toml")])
    assert line.startswith(f"error: {path}: row "), line
    assert want in line, line
    assert not (tmp_path / "f.toml").exists()


def test_row_numbers_are_file_lines_comments_included(tmp_path, capsys):
    path = tmp_path / "c.csv"
    path.write_text(_rows("# a comment", "", "p_i,dl", "# another", "0,0", "100,nan"), encoding="utf-8")
    line = _cli_error(capsys, ["fit", "--scene", "mpam60", "--data", str(path), "--free", "k1,k2", "--out",
                               str(tmp_path / "f.toml")])
    assert f"{path}: row 6, column dl: 'nan'" in line


@pytest.mark.parametrize("free, want", [("k1,l0", "'l0' is not a parameter fit can free (allowed: k1, k2, E, gap, "
                                                  "r_i, r_b, alpha_deg, nu)"),
                                        ("k1,k1", "names a parameter twice")])
def test_free_names_are_checked(tmp_path, capsys, free, want):
    line = _cli_error(capsys, ["fit", "--scene", "mpam60", "--data", str(EXAMPLE), "--free", free, "--out",
                               str(tmp_path / "f.toml")])
    assert want in line


def test_bases_fit_cannot_use(tmp_path, base):
    d = read_csv(EXAMPLE, "kPa", "mm")
    with pytest.raises(F.FitError, match="force-balance"):
        F.fit(base.with_actuator(model="seed-printed"), d, ("k1", "k2"))
    with pytest.raises(F.FitError, match="end-effector"):
        F.run("eff3", str(EXAMPLE), "k1,k2", str(tmp_path / "f.toml"), "kPa", "mm")
    assert issubclass(DataError, SceneError) and issubclass(F.FitError, SceneError)


def test_one_direction_only_pressures_are_interpolated_or_dropped(tmp_path, base):
    """Deflation measured at other pressures than inflation: the other direction's mean is
    interpolated inside its range, levels outside it are left out (and counted)."""
    y = ref_dl(base, TRUE_K, LEVELS)
    inf = np.arange(0, len(LEVELS), 2)  # 0, 100, ..., 800 kPa
    de = np.arange(1, len(LEVELS) - 1, 2)  # 50, 150, ..., 750 kPa
    cols = {"direction": ["inflate"] * len(inf) + ["deflate"] * len(de),
            "p_i": list(LEVELS[inf]) + list(LEVELS[de]), "dl": list(y[inf]) + list(y[de])}
    res = F.fit(base, read_csv(write_csv(tmp_path / "d.csv", cols)), ("k1", "k2"))
    c = res.curve
    assert c.mean_curve and c.dropped == [0.0, 800e3]
    assert c.interpolated == len(LEVELS) - 2 and len(c.p) == len(LEVELS) - 2


# ------------------------------------------------------------------------------- the scene file
def test_fitted_toml_keeps_the_base_and_records_the_fit(tmp_path, base):
    d = read_csv(lab_csv(tmp_path, base, TRUE_K, seed=2))
    res = F.fit(base, d, ("k1", "k2"), out_source=str(tmp_path / "f.toml"))
    text = F.fitted_toml(res, F.base_text("mpam60"))
    got = Scene.from_dict(tomllib.loads(text))
    assert got.actuator.k1 == res.values["k1"] and got.actuator.k2 == res.values["k2"]
    assert got.with_actuator(k1=1.0, k2=0.0).to_dict() == base.to_dict()
    head = text.split("\n\n", 1)[0]
    assert f"# data sha256: {d.sha256}" in head and d.sha256 == hashlib.sha256((tmp_path / "d.csv").read_bytes()).hexdigest()
    assert "# points: 170 rows (inflate 85, deflate 85), 5 runs" in head
    assert "# free parameters: k1, k2" in head and "residuals: RMS" in head and "hysteresis width" in head
    assert "# Young's modulus" not in head and "E = 0.9e6          # Pa, Young's modulus" in text  # base comments kept


def test_fitted_toml_adds_missing_keys_renames_and_handles_inline_tables(tmp_path, base):
    d = read_csv(lab_csv(tmp_path, base, TRUE_K, seed=3))
    a = base.actuator
    plain = tmp_path / "plain.toml"
    plain.write_text(f'name = "dev1"\n[actuator]\nE = {a.E}\nnu = {a.nu}\nr_i = {a.r_i}\nr_b = {a.r_b}\n'
                     f'gap = {a.gap}\nalpha_deg = {a.alpha_deg}\nl0 = {a.l0}\n[range]\np_max = 800e3\n')
    inline = tmp_path / "inline.toml"
    inline.write_text(f'name = "dev2"\nactuator = {{ E = {a.E}, nu = {a.nu}, r_i = {a.r_i}, r_b = {a.r_b}, '
                      f'gap = {a.gap}, alpha_deg = {a.alpha_deg}, l0 = {a.l0}, k1 = 1.0 }}\n'
                      'range = { p_max = 800e3 }\n')
    for src, name in ((plain, "dev1_fit"), (inline, "dev2_fit")):
        b = load(src)
        res = F.fit(b, d, ("k1", "k2"), name=name)
        out = F.write_fitted(res, src, tmp_path / f"{name}.toml")
        got = load(out)
        assert got.name == name
        assert (got.actuator.k1, got.actuator.k2) == (res.values["k1"], res.values["k2"])
        assert got.changed(name=b.name).with_actuator(k1=b.actuator.k1, k2=b.actuator.k2).to_dict() == b.to_dict()


# ------------------------------------------------------------------------------ the shipped example
def test_example_is_labelled_synthetic_and_is_what_the_tool_writes():
    text = EXAMPLE.read_text(encoding="utf-8")
    assert text.startswith("# SYNTHETIC DATA, not a measurement")
    spec = importlib.util.spec_from_file_location("make_fit_example", ROOT / "tools" / "make_fit_example.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.make() == text


def test_cli_fits_the_example_and_the_fitted_scene_builds(tmp_path):
    """Issue 12, "done when": fit the shipped example (kPa, mm), then build the fitted scene.
    The true parameters are read from the example's own comment line."""
    out = tmp_path / "fitted.toml"
    cmd = [sys.executable, "-m", "mpam_codegen", "fit", "--scene", "mpam60", "--data", str(EXAMPLE),
           "--free", "k1,k2", "--pressure-unit", "kPa", "--length-unit", "mm", "--out", str(out)]
    plot = importlib.util.find_spec("matplotlib") is not None
    if plot:
        cmd += ["--plot", str(tmp_path / "plot")]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""  # no identifiability warning for k1, k2 on the full curve
    so = r.stdout
    for part in ("std error", "correlation:", "condition number", "RMS", "max", "standard error (the paper's figure",
                 "hysteresis width", "mean of inflation and deflation at 17 pressures"):
        assert part in so, part
    true = dict(re.findall(r"(k[12]) = ([-0-9.e]+)", EXAMPLE.read_text().splitlines()[1]))
    assert set(true) == {"k1", "k2"}
    for k in ("k1", "k2"):
        m = re.search(rf"^{k}\s+(\S+)\s+(\S+)", so, re.M)
        value, se = float(m.group(1)), float(m.group(2))
        assert abs(value - float(true[k])) <= 2 * se, (k, value, se, true[k])
        assert load(out).actuator.__getattribute__(k) == pytest.approx(value, rel=1e-9)
    if plot:
        png = tmp_path / "plot" / "mpam60_fit.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    gen = tmp_path / "gen"
    b = subprocess.run([sys.executable, "-m", "mpam_codegen", "build", "--scene", str(out), "--out", str(gen)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert b.returncode == 0, b.stderr + b.stdout
    header = (gen / "mpam60.h").read_text()
    assert f"k1 = {load(out).actuator.k1:.6g}" in header
