"""Issue 3: the generated C on the host, through the harness (c_harness/host).

* forward accuracy against the mpmath reference, both tiers x both reals for
  mpam60 and for the hard cases of MODEL.md section 6;
* the inverse (round trip, agreement with Model.inverse, out of reach, non-finite);
* bad pressures at run time, also under -fsanitize=address,undefined;
* a scene the project has never seen, built through the CLI;
* the user example in c_harness/example/.

Each scene variant is compiled once per session (tests/c_helpers.py).
"""
from __future__ import annotations

import math
import re
import shlex
import shutil
import subprocess

import numpy as np
import pytest

import c_helpers as H
from mpam_codegen.check import accuracy
from mpam_codegen.targets import host as vh
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import load

pytestmark = H.needs_cc


@pytest.fixture(scope="session", autouse=True)
def _c_session(request, tmp_path_factory):
    request.addfinalizer(H.stop_jobs)
    H.start_session(request.session, tmp_path_factory)


# --------------------------------------------------------------------------- known bugs
_LOCK = ("KNOWN LIMITATION of the generic baseline (docs/tiers.md): alpha = beta_lock {sign} 1e-4 rad (mpam60 "
         "otherwise), the contact branch is ~1e-4 rad long and the 2x2 contact matrix M is nearly singular all "
         "along it (det M -> 0 at the lock). The generic tier solves the 2-D system (12)-(13) for (beta, P_o) "
         "directly (CasADi fast_newton, tolerance {tol}); its solution is then sensitive to the residual's "
         "rounding by ~1/det M ~ 1e4, even with the cancellation-free right-hand side it uses. Only the "
         "section 5 elimination (the newton tier) avoids that; it misses the bound{newton}. Got: {got}")
_SAME = "; the newton tier meets it on the same scene ({})"
XFAIL = {
    ("lockb", "generic", "float"): _LOCK.format(
        sign="-", tol="1e-7", newton=_SAME.format("float: 2.9e-7"),
        got="normalized error dl 8.3e-4 (p = 512400 Pa: dl = -5.51444e-6 m, reference -5.50912e-6), "
            "ddl_dp and dbeta_dp 6.3e-4 > 2e-6"),
    ("lockb", "generic", "double"): _LOCK.format(
        sign="-", tol="1e-15", newton=_SAME.format("double: 4.4e-13"),
        got="normalized error ddl_dp and dbeta_dp 2.0e-12 (p = 60800 Pa: ddl_dp = -3.693205839038e-11, "
            "reference -3.693205839045e-11), dl 1.8e-12 > 1e-12"),
    ("locka", "generic", "float"): _LOCK.format(
        sign="+", tol="1e-7", newton=_SAME.format("float: 3.4e-7"),
        got="normalized error dl 9.2e-4, ddl_dp and dbeta_dp 8.0e-4 > 2e-6"),
    ("locka", "generic", "double"): _LOCK.format(
        sign="+", tol="1e-15", newton="",
        got="normalized error dl 1.4e-12, ddl_dp and dbeta_dp 1.3e-12 > 1e-12"),
    ("thickc", "generic", "float"): (
        "KNOWN LIMITATION of the generic baseline (docs/tiers.md), float: thick wall r_i = 0.05 r_o with "
        "p_max = 50 MPa (P_c = 6.71 MPa), P_o solved as an unknown of the 2-D system carries its float rounding: "
        "p_o normalized error 3.1e-6 > 2e-6 (p = 47.55 MPa: p_o = 180011.31 Pa, reference 180012.01), "
        "ddl_dp 1.7e-6, dbeta_dp 1.7e-6; the newton tier gets 1.3e-6 on the same scene"),
}

#: newton in double costs ~4 s of sympy per scene: only where double has something to show
NEWTON_DOUBLE = {"ship", "nu05", "gap0", "lockb"}
SUB = [("newton", "float"), ("generic", "float"), ("generic", "double")]


def _params():
    out = []
    for case in ["ship", "sub"] + list(H.hard_cases()):
        combos = SUB if case == "sub" else [(t, r) for t, r in H.COMBOS
                                            if not (t == "newton" and r == "double" and case not in NEWTON_DOUBLE)]
        for tier, real in combos:
            reason = XFAIL.get((case, tier, real))
            marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
            out.append(pytest.param(case, tier, real, marks=marks, id=f"{case}-{tier}-{real}"))
    return out


scene_of = H.variant


# --------------------------------------------------------------------------- 1. forward accuracy
@pytest.mark.parametrize("case,tier,real", _params())
def test_forward_matches_reference(case, tier, real, tmp_path_factory):
    b = H.built(scene_of(case, tier, real), tmp_path_factory)
    p, rows, ref, e = H.measure(b)
    fields = b.scene.outputs.fields
    assert len(p) >= 2001 and p[0] == b.scene.range.p_min
    assert p[-1] == (float(np.float32(b.scene.range.p_max)) if real == "float" else b.scene.range.p_max)
    bad = {k: int(np.sum(~np.isfinite(rows[k]))) for k in fields if not np.all(np.isfinite(rows[k]))}
    assert not bad, f"{b.scene.name}: non-finite outputs (count per field) {bad}"
    assert np.all(rows["status"] == H.STATUS["OK"]), f"{b.scene.name}: a pressure inside the range got status != OK"
    tol = H.BOUND[real]
    over = {k: v for k, v in e.items() if not v <= tol}
    assert not over, f"{b.scene.name}: normalized error above {tol:g}: {H.fmt_errors(over)} (all: {H.fmt_errors(e)})"
    mism = np.nonzero(rows["stage"] != ref["stage"])[0]
    assert len(mism) == 0, (f"{b.scene.name}: stage differs from the reference at {len(mism)} pressures, "
                            f"first p = {p[mism[0]]!r} (C {rows['stage'][mism[0]]}, reference {ref['stage'][mism[0]]})")


@pytest.mark.parametrize("name", H.shipped_actuators())
def test_committed_generated_matches_reference(name, tmp_path_factory):
    """generated/<name>.{h,c} as committed (the tier `auto` chose), on the section 9 grid of 10,001+ pressures."""
    sc = load(name)
    out = tmp_path_factory.mktemp(f"committed_{name}")
    exe = vh.build_harness(name, H.GENERATED, out)
    m = H.model_of(sc)
    p = accuracy.pressure_grid(sc, m)
    rows = vh.as_arrays(vh.run_forward(exe, p))
    ref = H.reference_at(sc, p)
    e = H.errors(rows, ref, sc.outputs.fields)
    tier = re.search(r"^ \*\s+tier\s+([\w:]+)", (H.GENERATED / f"{name}.h").read_text(), flags=re.M).group(1)
    H.MEASURED[f"generated/{name} (10,004 p)"] = (tier, sc.target.real, max(e.values()), e)
    over = {k: v for k, v in e.items() if not v <= H.BOUND[sc.target.real]}
    assert not over, f"generated/{name}: {H.fmt_errors(e)}"
    assert np.array_equal(rows["stage"], ref["stage"]) and np.all(rows["status"] == 0)
    for k in sc.outputs.fields:
        assert np.all(np.isfinite(rows[k]))


def test_grid_holds_contact_and_ends(tmp_path_factory):
    """The grid of the accuracy tests: >= 2,001 points, 0, P_c and one ulp either side, p_max (float scene)."""
    sc = H.variant("ship", "newton", "float")
    m = H.model_of(sc)
    p = accuracy.pressure_grid(sc, m, H.GRID)
    pc = np.float32(H.header_macro(H.built(sc, tmp_path_factory, compile=False).header, "C_SHIP_NEWTON_FLOAT_P_C"))
    for x in (0.0, float(pc), float(np.nextafter(pc, np.float32(0))), float(np.nextafter(pc, np.float32(1e9))),
              float(np.float32(800e3))):
        assert x in set(p.tolist()), x
    assert len(p) >= 2001
    assert np.all(p.astype(np.float32).astype(float) == p)


# --------------------------------------------------------------------------- 2. inverse
INV_CASES = [("ship", t, r) for t, r in H.COMBOS] + [
    ("a70", "newton", "float"), ("a70", "newton", "double"), ("k12", "newton", "float"), ("gap0", "newton", "float"),
    ("gap0", "generic", "double"), ("thick", "newton", "double"), ("lockb", "newton", "double"),
    ("nu05", "newton", "double"),
]
INV_IDS = [f"{c}-{t}-{r}" for c, t, r in INV_CASES]
#: (case, tier, real) -> reason, for inverse tests that show a bug (none at the moment)
INV_XFAIL: dict = {}


def _inv_params():
    out = []
    for c, t, r in INV_CASES:
        reason = INV_XFAIL.get((c, t, r))
        out.append(pytest.param(c, t, r, id=f"{c}-{t}-{r}",
                                marks=[pytest.mark.xfail(strict=True, reason=reason)] if reason else []))
    return out


def _inverse_setup(case, tier, real, factory):
    b = H.built(scene_of(case, tier, real), factory)
    b.need_exe()
    lo, hi = b.macro("_DL_MIN"), b.macro("_DL_MAX")
    dt = np.float32 if real == "float" else np.float64
    assert lo < hi and dt(lo) == lo and dt(hi) == hi
    dl = np.linspace(lo, hi, 2001).astype(dt)
    dl = np.concatenate([dl, np.array([0.0, np.nextafter(dt(lo), dt(1)), np.nextafter(dt(hi), dt(-1))], dtype=dt)])
    dl = np.unique(dl[(dl >= dt(lo)) & (dl <= dt(hi))]).astype(float)
    return b, lo, hi, dl


def test_inverse_range_macros_match_model(tmp_path_factory):
    """DL_MIN / DL_MAX are the model's dl at the ends of the reachable set (mpam60: dl(p_max), dl(P_c))."""
    for tier, real in H.COMBOS:
        b = H.built(scene_of("ship", tier, real), tmp_path_factory, compile=False)
        m = b.model
        ends = m.forward(np.array([b.scene.range.p_max, m.const.P_c]))["dl"]
        scale = float(np.max(np.abs(ends)))
        assert abs(b.macro("_DL_MIN") - ends[0]) <= 1e-7 * scale
        assert abs(b.macro("_DL_MAX") - ends[1]) <= 1e-7 * scale


@pytest.mark.parametrize("case,tier,real", _inv_params())
def test_inverse_round_trip(case, tier, real, tmp_path_factory):
    """forward(inverse(dl)) = dl within the bound, normalized by max |dl| over the range."""
    b, lo, hi, dl = _inverse_setup(case, tier, real, tmp_path_factory)
    inv = b.inverse(dl)
    assert np.all(inv["status"] == H.STATUS["OK"]), f"status != OK for dl inside [DL_MIN, DL_MAX]: " \
        f"{dl[inv['status'] != 0][:5]}"
    p = inv["p_i"]
    assert np.all(np.isfinite(p)) and np.all(p >= b.scene.range.p_min) and np.all(p <= b.scene.range.p_max)
    fw = b.forward(p)
    scale = max(abs(lo), abs(hi))
    err = np.abs(fw["dl"] - dl) / scale
    i = int(np.argmax(err))
    assert err[i] <= H.BOUND[real], (f"{b.scene.name}: |forward(inverse(dl)) - dl| / max|dl| = {err[i]:.3g} at "
                                     f"dl = {dl[i]!r} (p = {p[i]!r})")
    H.MEASURED[b.scene.name + " (inverse round trip)"] = (tier, real, float(err[i]), {})


@pytest.mark.parametrize("case,tier,real", INV_CASES, ids=INV_IDS)
def test_inverse_agrees_with_model(case, tier, real, tmp_path_factory):
    """The C inverse and Model.inverse (lowest pressure >= 0 reaching dl) agree, up to the conditioning."""
    b, lo, hi, dl = _inverse_setup(case, tier, real, tmp_path_factory)
    pc = b.inverse(dl)["p_i"]
    pm = b.model.inverse(dl)
    assert np.all(np.isfinite(pm)), "Model.inverse gives NaN inside [DL_MIN, DL_MAX]"
    pm_in = np.clip(pm, b.scene.range.p_min, b.scene.range.p_max)
    # mean value theorem: |p_C - p_model| ~ |dl(p_C) - dl(p_model)| / |ddl_dp| somewhere between; take the
    # smaller slope of the two ends (a flat piece, e.g. stage 0 at nu = 0.5, leaves p undetermined)
    slope = np.minimum(np.abs(b.model.forward(pm_in)["ddl_dp"]), np.abs(b.model.forward(pc)["ddl_dp"]))
    eps = H.BOUND[real]
    scale = max(abs(lo), abs(hi))
    # an error eps*scale in dl moves p by eps*scale/|ddl_dp|; plus rounding of p itself
    tol = 4 * eps * scale / np.maximum(slope, 1e-300) + 4 * eps * b.scene.range.p_max
    bad = np.nonzero(~(np.abs(pc - pm_in) <= tol))[0]
    assert len(bad) == 0, (f"{b.scene.name}: C inverse differs from Model.inverse at {len(bad)} dl, first dl = "
                           f"{dl[bad[0]]!r}: C {pc[bad[0]]!r}, model {pm[bad[0]]!r}, tolerance {tol[bad[0]]:.3g}")


@pytest.mark.parametrize("case,tier,real", INV_CASES, ids=INV_IDS)
def test_inverse_out_of_reach_and_not_finite(case, tier, real, tmp_path_factory):
    b, lo, hi, _ = _inverse_setup(case, tier, real, tmp_path_factory)
    dt = np.float32 if real == "float" else np.float64
    span = hi - lo
    below = [lo - 1e-3 * span, lo - span, -1.0, -1e30]
    above = [hi + 1e-3 * span, hi + span, 1.0, 1e30]
    below = [float(dt(x)) for x in below if dt(x) < dt(lo)]
    above = [float(dt(x)) for x in above if dt(x) > dt(hi)]
    res = b.inverse(below + above)
    assert list(res["status"]) == [H.STATUS["UNREACHABLE"]] * len(res["status"])
    p = res["p_i"]
    p_min, p_max = b.scene.range.p_min, b.scene.range.p_max
    assert np.all(np.isfinite(p)) and np.all(p >= p_min) and np.all(p <= p_max), p
    # "*p_i reaches the nearest end": dl(p) is DL_MIN below the range, DL_MAX above it
    fw = b.forward(p)["dl"]
    want = np.array([lo] * len(below) + [hi] * len(above))
    assert np.all(np.abs(fw - want) <= H.BOUND[real] * max(abs(lo), abs(hi))), (fw, want)
    nf = b.inverse([math.nan, math.inf, -math.inf])
    assert list(nf["status"]) == [H.STATUS["NOT_FINITE"]] * 3
    assert list(nf["p_i"]) == [p_min] * 3


# --------------------------------------------------------------------------- 3. bad pressures
def bad_pressures(real: str) -> list[float]:
    v = [math.nan, math.inf, -math.inf, -1.0, -1e30, -0.0, 0.0,
         float(np.nextafter(np.float32(0), np.float32(1))),  # smallest float subnormal, 1.4e-45
         1e-40,                                                # a float subnormal
         -1e-40,
         5e-324,                                               # smallest double subnormal (float: 0)
         1e-310,                                               # a double subnormal
         -5e-324,                                              # float: -0.0
         1e8, 1e30, -1e8]
    if real == "double":
        v += [1e300, -1e300, 1.7976931348623157e308]
    return v


def expected(x: float, real: str, p_min: float, p_max: float) -> tuple[int, float]:
    """(status, pressure whose outputs must come back) after the harness's conversion to the real type."""
    xr = float(np.float32(x)) if real == "float" else x
    if not math.isfinite(xr):
        return H.STATUS["NOT_FINITE"], p_min
    if xr < p_min:
        return H.STATUS["BELOW_RANGE"], p_min
    if xr > p_max:
        return H.STATUS["ABOVE_RANGE"], p_max
    return H.STATUS["OK"], xr


def _check_bad(b: H.Built, exe) -> None:
    real = b.scene.target.real
    fields = b.scene.outputs.fields
    p_min = b.macro("_P_MIN")
    p_max = b.macro("_P_MAX")
    xs = bad_pressures(real)
    rows = vh.as_arrays(vh.run_forward(exe, xs, timeout=30))
    exp = [expected(x, real, p_min, p_max) for x in xs]
    clamped = vh.as_arrays(vh.run_forward(exe, [e[1] for e in exp], timeout=30))
    zero = vh.as_arrays(vh.run_forward(exe, [p_min], timeout=30))
    grid = accuracy.pressure_grid(b.scene, b.model, 201)
    scale = {k: np.max(np.abs(vh.as_arrays(vh.run_forward(exe, grid))[k])) for k in fields}
    for i, x in enumerate(xs):
        st, pc = exp[i]
        label = f"{b.scene.name}: forward({x!r})"
        assert rows["status"][i] == st, f"{label}: status {rows['status'][i]}, expected {st}"
        for k in fields:
            assert math.isfinite(rows[k][i]), f"{label}: {k} = {rows[k][i]!r}"
        if st != H.STATUS["OK"] or pc == 0.0:
            # outputs of the clamped pressure (p_min state for non-finite input), exactly
            assert rows["stage"][i] == clamped["stage"][i], label
            for k in fields:
                assert rows[k][i] == clamped[k][i], f"{label}: {k} = {rows[k][i]!r}, clamped gives {clamped[k][i]!r}"
        else:
            # a positive subnormal: inside the range, indistinguishable from p_min = 0
            assert rows["stage"][i] == zero["stage"][0], label
            for k in fields:
                assert abs(rows[k][i] - zero[k][0]) <= H.BOUND[real] * scale[k], f"{label}: {k}"


BAD_CASES = [("ship", t, r) for t, r in H.COMBOS] + [("gap0", "newton", "float"), ("thick", "newton", "double"),
                                                       ("sub", "generic", "float")]


@pytest.mark.parametrize("case,tier,real", BAD_CASES, ids=[f"{c}-{t}-{r}" for c, t, r in BAD_CASES])
def test_bad_pressures(case, tier, real, tmp_path_factory):
    b = H.built(scene_of(case, tier, real), tmp_path_factory)
    _check_bad(b, b.need_exe())


@pytest.mark.parametrize("tier,real", H.COMBOS, ids=[f"{t}-{r}" for t, r in H.COMBOS])
def test_bad_pressures_sanitized(tier, real, tmp_path_factory):
    """The same vectors (and the inverse's) through -fsanitize=address,undefined; results equal the plain build's."""
    b = H.built(scene_of("ship", tier, real), tmp_path_factory)
    plain = b.need_exe()
    san = b.san_exe()
    assert san.name.endswith("_san")
    _check_bad(b, san)
    xs = bad_pressures(real) + list(accuracy.pressure_grid(b.scene, b.model, 401))
    a = vh.as_arrays(vh.run_forward(san, xs))
    c = vh.as_arrays(vh.run_forward(plain, xs))
    for k in a:
        assert np.array_equal(a[k], c[k]), f"sanitized build differs from the plain one in {k}"
    lo, hi = b.macro("_DL_MIN"), b.macro("_DL_MAX")
    dls = [math.nan, math.inf, -math.inf, -1e30, 1e30, -0.0, 5e-324, lo, hi, 0.5 * (lo + hi)]
    ia, ic = vh.as_arrays(vh.run_inverse(san, dls)), vh.as_arrays(vh.run_inverse(plain, dls))
    assert np.array_equal(ia["status"], ic["status"]) and np.array_equal(ia["p_i"], ic["p_i"])


# --------------------------------------------------------------------------- 6. a scene never seen
def test_unseen_scene_through_cli(tmp_path, tmp_path_factory):
    """`build --scene PATH --out DIR` (started in the background at session start, c_helpers.UNSEEN_TOML)."""
    d = H.jobs_dir(tmp_path_factory) / "unseen"
    path, out = d / "mpamx45.toml", d / "gen"
    res = H.job("unseen").result()
    assert res.returncode == 0, res.stderr[-4000:]
    header = (out / "mpamx45.h").read_text()
    sc = load(path)
    assert H.struct_fields(header, "mpamx45") == ["dl", "beta", "ddl_dp", "stage"]
    assert "typedef float mpamx45_real;" in header
    exe = vh.build_harness("mpamx45", out, tmp_path / "build")
    m = Model(sc)
    # the grid the build measured on (10,001 + extras): its reference is cached by now
    p = accuracy.pressure_grid(sc, m)
    rows = vh.as_arrays(vh.run_forward(exe, p))
    ref = H.reference_at(sc, p)
    e = H.errors(rows, ref, sc.outputs.fields)
    tier = re.search(r"^ \*\s+tier\s+([\w:]+)", header, flags=re.M).group(1)
    H.MEASURED["mpamx45 (CLI, 10,004 p)"] = (tier, "float", max(e.values()), e)
    over = {k: v for k, v in e.items() if not v <= H.BOUND["float"]}
    assert not over, H.fmt_errors(e)
    assert np.array_equal(rows["stage"], ref["stage"])
    assert np.all(rows["status"] == 0)
    # the header's error lines are upper bounds of what we measure on the same grid
    for k, v in e.items():
        mm = re.search(r"^ \*\s+" + k + r"\s+([0-9.]+e[-+]\d+)\s*$", header, flags=re.M)
        assert mm, f"no error line for {k}"
        assert v <= float(mm.group(1)), (k, v, mm.group(1))


def test_unseen_scene_inverse_round_trip(tmp_path, tmp_path_factory):
    """The unseen scene's inverse: forward(inverse(dl)) = dl within the float bound."""
    d = H.jobs_dir(tmp_path_factory) / "unseen"
    res = H.job("unseen").result()
    assert res.returncode == 0, res.stderr[-4000:]
    header = (d / "gen" / "mpamx45.h").read_text()
    exe = vh.build_harness("mpamx45", d / "gen", tmp_path / "build")
    lo = H.header_macro(header, "MPAMX45_DL_MIN")
    hi = H.header_macro(header, "MPAMX45_DL_MAX")
    dl = np.unique(np.linspace(lo, hi, 2001).astype(np.float32)).astype(float)
    inv = vh.as_arrays(vh.run_inverse(exe, dl))
    assert np.all(inv["status"] == 0)
    back = vh.as_arrays(vh.run_forward(exe, inv["p_i"]))["dl"]
    err = np.abs(back - dl) / max(abs(lo), abs(hi))
    i = int(np.argmax(err))
    assert err[i] <= H.BOUND["float"], f"round trip {err[i]:.3g} at dl = {dl[i]!r} (p = {inv['p_i'][i]!r})"


# --------------------------------------------------------------------------- 7. the user example
EXAMPLE_LINES = [
    "gcc -std=c99 -Wall -Wextra -Wpedantic -Wdouble-promotion -Werror -Igenerated -o example "
    "c_harness/example/example.c generated/mpam60.c -lm",
    "./example",
]
EXAMPLE = H.REPO / "c_harness" / "example"


def _example_copy(tmp_path):
    root = tmp_path / "repo"
    shutil.copytree(H.GENERATED, root / "generated")
    shutil.copytree(EXAMPLE, root / "c_harness" / "example", ignore=shutil.ignore_patterns("example", "*.o"))
    return root


def _run_lines(root):
    outs = []
    for line in EXAMPLE_LINES:
        res = subprocess.run(shlex.split(line), cwd=root, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, f"$ {line}\n{res.stdout}{res.stderr}"
        outs.append(res)
    assert outs[0].stdout == "" and outs[0].stderr == "", "the compile line must be warning-free"
    return outs[1].stdout


def test_example_readme_has_the_two_lines():
    lines = (EXAMPLE / "README.md").read_text().splitlines()
    i = lines.index(EXAMPLE_LINES[0])
    assert lines[i + 1] == EXAMPLE_LINES[1]


def test_example_table_matches_model(tmp_path):
    out = _run_lines(_example_copy(tmp_path))
    rows = [tuple(float(t) for t in ln.split()) for ln in out.splitlines()
            if re.fullmatch(r"\s*[-+0-9.]+(\s+[-+0-9.]+){4}\s*", ln)]
    assert len(rows) >= 5, out
    p = np.array([r[0] for r in rows]) * 1e3
    assert p[0] == 0.0 and p[-1] == 800e3
    sc = load("mpam60")
    m = H.model_of(sc)
    y = m.forward(p)
    dl_scale = float(np.max(np.abs(m.forward(np.linspace(0, 800e3, 201))["dl"])))
    for r, dl, beta, st in zip(rows, y["dl"], y["beta"], y["stage"]):
        assert abs(r[1] - dl * 1e3) <= 2e-6 * dl_scale * 1e3 + 1e-6, (r, dl)            # mm, printed %.6f
        assert abs(r[2] - math.degrees(beta)) <= math.degrees(2e-6 * 1.0) + 1e-6, (r, beta)  # deg; |beta| < 1 rad
        assert int(r[3]) == st and int(r[4]) == 0, r
    m_inv = re.search(r"wanted dl = ([-+0-9.]+) mm -> p = ([-+0-9.]+) kPa \(status (\d+)\)", out)
    assert m_inv, out
    want_mm, p_kpa, status = float(m_inv.group(1)), float(m_inv.group(2)), int(m_inv.group(3))
    assert status == 0
    p_model = float(m.inverse(want_mm * 1e-3))
    slope = abs(float(m.forward([p_model])["ddl_dp"][0]))
    # float bound on dl, moved to p by the slope, plus the printed resolution (1e-6 kPa)
    assert abs(p_kpa * 1e3 - p_model) <= 4e-6 * dl_scale / slope + 1e-3, (p_kpa, p_model)
    back_mm = float(m.forward([p_kpa * 1e3])["dl"][0]) * 1e3
    assert abs(back_mm - want_mm) <= 4e-6 * dl_scale * 1e3 + slope * 1e-3 * 1e3, (back_mm, want_mm)


def test_example_makefile(tmp_path):
    """`make -C c_harness/example` builds the same program (output identical to the two-line build)."""
    root = _example_copy(tmp_path)
    want = _run_lines(root)
    res = subprocess.run(["make", "--no-print-directory", "-C", str(root / "c_harness" / "example")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    exe = root / "c_harness" / "example" / "example"
    got = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    assert got.returncode == 0 and got.stdout == want


# --------------------------------------------------------------------------- summary
def test_zz_report_measured_errors():
    """Not a check: prints the errors measured above (shown with -s or -rP)."""
    print("\nmeasured host errors (normalized, max over fields):")
    for name, (tier, real, mx, e) in sorted(H.MEASURED.items()):
        print(f"  {name:<40} {tier:<8} {real:<7} {mx:.2e}  {H.fmt_errors(e)}")
