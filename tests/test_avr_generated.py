"""The generated C on the ATmega2560 (avr-gcc -Os, run in simavr), through mpam_codegen.avr_report.

For each (case, tier) the scene's C is emitted with that tier, built into the AVR harness
and run once (session cache, :func:`mpam_codegen.avr_report.measure`) on a few hundred
float pressures over the range (0, P_c and one float ulp either side, p_max), the bad
inputs of MODEL.md section 6 and inverse inputs.  Checked against the mpmath reference at
the same float pressures:

* normalized error <= 2e-6 for every field (MODEL.md section 9), the stage point by point;
* the inverse round trip, and its non-finite / unreachable inputs (UNREACHABLE, nearest end);
* NaN, +-Inf, negative, subnormal, 1e8 and 1e30 Pa give the documented statuses
  (docs/contract.md) and finite outputs, the clamped state exactly;
* budgets, from avr-size / avr-nm of the model object alone: <= 64 bytes of static RAM
  (.data + .bss + .rodata) and no malloc/calloc/realloc/free, for every shipped scene and
  tier; cycle counts are exact (two runs of one firmware agree to the cycle);
* a float scene the project has never seen, written as a TOML file;
* docs/avr.md (a measured report, not regenerated here) has a row per shipped float scene
  and tier.

Cases: the shipped mpam60, and the hard cases of MODEL.md section 6 as float variants of
it.  The newton tier runs on all of them, the generic tier on mpam60 and a few, any
further tier (surrogate) on mpam60.
A missing AVR toolchain FAILS every test here with check_toolchain()'s message.
"""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

import c_helpers as H

from mpam_codegen.spec import contract
from mpam_codegen.reports import avr as avr_report

from mpam_codegen.pipeline import build

from mpam_codegen import spec as scene_mod

from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.spec.contract import STATUS
from mpam_codegen.tiers import TIER_NAMES, make_tier

#: Normalized error budget on the AVR (MODEL.md section 9, float scenes).
TOL = 2e-6
#: Static RAM budget of the model code alone (bytes).
RAM_BUDGET = 64
MALLOC = ("malloc", "calloc", "realloc", "free")
ROOT = Path(__file__).resolve().parent.parent
F32 = np.float32


def _mpam60_r_o() -> float:
    return scene_mod.load("mpam60").actuator.r_o


#: case id -> how to make the scene from mpam60 (a dict of actuator changes, or a callable).
UNSEEN_TOML = {
    "name": "unseen_avr",
    "actuator": {"E": 1.5e6, "nu": 0.45, "r_i": 0.3e-3, "r_b": 0.7e-3, "gap": 0.02e-3,
                 "alpha_deg": 30.0, "l0": 45e-3},
    "range": {"p_min": 0.0, "p_max": 600e3},
    "outputs": {"fields": ["dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"], "inverse": True},
    "target": {"real": "float", "tier": "auto"},
}

CASES = {
    "mpam60": {},
    "nu_0.5": {"nu": 0.5},
    "gap_0": {"gap": 0.0},
    "thin_wall_0.95": {"r_i": 0.95 * _mpam60_r_o()},
    "thick_wall_0.05": {"r_i": 0.05 * _mpam60_r_o()},
    # the thick wall's P_c is 6.7 MPa: the same tube with a range reaching the contact stage
    "thick_wall_0.05_to_20MPa": "thick_contact",
    "alpha_70": {"alpha_deg": 70.0},
    "alpha_lock_minus_1e-4": "lock-",
    "alpha_lock_plus_1e-4": "lock+",
    "k1_0.98_k2_0.5mm": {"k1": 0.98, "k2": 0.5e-3},
    "unseen_toml": "unseen",
}
NEAR_LOCK = ("alpha_lock_minus_1e-4", "alpha_lock_plus_1e-4")
GENERIC_CASES = ("mpam60", "gap_0", "thin_wall_0.95", "k1_0.98_k2_0.5mm")
#: any further tier (e.g. surrogate, ~10 s to fit a scene): the shipped scene
OTHER_CASES = ("mpam60",)
PAIRS = ([(c, "newton") for c in CASES] + [(c, "generic") for c in GENERIC_CASES]
         + [(c, t) for t in TIER_NAMES if t not in ("newton", "generic") for c in OTHER_CASES])
IDS = [f"{c}-{t}" for c, t in PAIRS]
#: smaller grids where calls cost up to ~2e6 cycles (the xfail of the generic tier near the lock)
GRID_OVERRIDE = {("alpha_lock_minus_1e-4", "generic"): 48, ("alpha_lock_plus_1e-4", "generic"): 48}


_fail_without_toolchain = H.require_avr


@pytest.fixture(scope="session")
def avr_scene(tmp_path_factory, mt):
    """case id -> Scene (float)."""
    base = scene_mod.load("mpam60")
    cache: dict = {}

    def make(case: str):
        if case in cache:
            return cache[case]
        spec = CASES[case]
        if spec == "unseen":
            path = tmp_path_factory.mktemp("unseen") / "unseen_avr.toml"
            mt.write_toml(path, UNSEEN_TOML)
            sc = scene_mod.load(path)
        elif spec == "thick_contact":
            sc = base.with_actuator(**CASES["thick_wall_0.05"]).changed("range", p_max=20e6)
        elif spec in ("lock-", "lock+"):
            lock = mt.model_of(base).const.beta_lock
            sc = base.with_actuator(alpha_deg=math.degrees(lock + (1e-4 if spec == "lock+" else -1e-4)))
        else:
            sc = base.with_actuator(**spec) if spec else base
        assert sc.target.mcu == "atmega2560" and sc.target.real == "float"
        cache[case] = sc
        return sc

    return make


@pytest.fixture(scope="session")
def avr(avr_scene, tmp_path_factory, mt):
    """(case, tier) -> avr_report.measure(...) result, built and run once per session.

    Called from the test bodies, so a missing toolchain fails the test (not an error)."""
    cache: dict = {}

    def get(case: str, tier: str) -> dict:
        _fail_without_toolchain()
        key = (case, tier)
        if key not in cache:
            sc = avr_scene(case)
            work = tmp_path_factory.mktemp(f"avr_{case}_{tier}".replace(".", "_"))
            n = GRID_OVERRIDE.get(key, avr_report.DEFAULT_GRID)
            try:
                cache[key] = avr_report.measure(sc, tier, work, n, model=mt.model_of(sc))
            except Exception as exc:  # build/run failure: fail every test of the pair, once built
                cache[key] = exc
        if isinstance(cache[key], Exception):
            raise cache[key]
        return cache[key]

    return get


def _figures(r: dict) -> str:
    c, s1, inv = r["cycles"], r["cycles_stage"][1], r["inverse"]
    return (f"{r['scene']} {r['tier']}: cycles min/median/max {c['min']}/{c['median']:g}/{c['max']}"
            + (f", stage-1 median {s1['median']:g}" if s1 else "")
            + (f", inverse median {inv['cycles']['median']:g}" if inv else "")
            + f"; flash {r['flash_bytes']} B, RAM {r['ram_bytes']} B, stack {r['stack_bytes']} B; "
            + "errors " + ", ".join(f"{k} {v:.2g}" for k, v in r["errors"].items()))


def test_hard_cases_are_what_they_claim(avr_scene, mt):
    """The variants really are the hard cases of MODEL.md section 6."""
    m = {c: mt.model_of(avr_scene(c)) for c in CASES}
    p_max = {c: avr_scene(c).range.p_max for c in CASES}
    assert m["nu_0.5"].act.nu == 0.5 and m["gap_0"].const.P_c == 0.0
    assert m["thin_wall_0.95"].act.r_i / m["thin_wall_0.95"].act.r_o == pytest.approx(0.95)
    assert m["thick_wall_0.05"].const.P_c > p_max["thick_wall_0.05"]          # stage 0 only
    assert m["thick_wall_0.05_to_20MPa"].const.P_c < p_max["thick_wall_0.05_to_20MPa"]
    assert m["alpha_70"].const.delta_beta < 0                                  # elongation
    for c in NEAR_LOCK:
        assert 0 < abs(m[c].const.delta_beta) < 1.1e-4, c
    assert m["k1_0.98_k2_0.5mm"].act.k1 == 0.98 and m["k1_0.98_k2_0.5mm"].act.k2 == 0.5e-3
    assert avr_scene("unseen_toml").source.endswith("unseen_avr.toml")


# --------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_forward_error_within_budget(case, tier, avr):
    r = avr(case, tier)
    print(_figures(r))
    p = np.array(r["pressures"])
    assert len(p) >= 250
    assert r["all_finite"]
    assert np.all(r["status"] == STATUS["OK"]), "grid pressures lie inside the range"
    bad = {k: v for k, v in r["errors"].items() if not v <= TOL}
    assert not bad, f"{case} {tier}: normalized error above {TOL:g} on the AVR: " + ", ".join(
        f"{k} = {v:.3g}" for k, v in bad.items())


@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_grid_has_the_section_9_points(case, tier, avr, avr_scene):
    """0 (p_min), p_max, P_c and one float ulp either side are on the AVR grid."""
    r, sc = avr(case, tier), avr_scene(case)
    p = set(r["pressures"])
    lo, hi = float(F32(sc.range.p_min)), float(F32(sc.range.p_max))
    assert lo in p and hi in p
    pc = r["P_c_float"]
    assert pc is not None
    for q in (pc, float(np.nextafter(F32(pc), F32(-np.inf))), float(np.nextafter(F32(pc), F32(np.inf)))):
        if lo <= q <= hi:
            assert q in p, q


@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_stage_agrees_with_reference(case, tier, avr):
    r = avr(case, tier)
    p = np.array(r["pressures"])
    assert r["stage_mismatches"] == 0, (
        f"{case} {tier}: stage differs from the reference at {r['stage_mismatches']} pressures")
    # and with the header's float P_C: stage 1 exactly for p >= P_C
    np.testing.assert_array_equal(r["stage"], (p >= r["P_c_float"]).astype(np.int8))


def test_both_stages_and_the_kink_are_exercised(avr):
    """mpam60: P_c's lower neighbour in stage 0, P_c itself in stage 1, on the AVR."""
    r = avr("mpam60", "newton")
    p = np.array(r["pressures"])
    i = int(np.nonzero(p == r["P_c_float"])[0][0])
    assert r["stage"][i] == 1 and r["stage"][i - 1] == 0
    assert (r["stage"] == 0).sum() > 5 and (r["stage"] == 1).sum() > 100


# --------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_bad_inputs_give_documented_status_and_finite_state(case, tier, avr):
    r = avr(case, tier)
    fields = r["fields"]
    grid = r["forward"]
    at = {"p_min": grid[0], "p_max": grid[-1]}
    assert r["pressures"][0] == float(F32(r["pressures"][0]))
    labels = {b["label"] for b in r["bad"]}
    assert {"nan", "+inf", "-inf", "-1 Pa", "subnormal", "-subnormal", "1e30 Pa"} <= labels
    for b in r["bad"]:
        what = f"{case} {tier}, input {b['label']}"
        assert b["status"] == b["want_status"], f"{what}: status {b['status']}, want {b['want_status']}"
        for k in fields:
            assert math.isfinite(b[k]), f"{what}: {k} = {b[k]}"
        if b["want_state"]:
            ref = at[b["want_state"]]
            got = {k: b[k] for k in fields} | {"stage": b["stage"]}
            want = {k: ref[k] for k in fields} | {"stage": ref["stage"]}
            assert got == want, f"{what}: not the {b['want_state']} state"
        else:
            # a positive subnormal: inside the range, next to p_min
            ref = at["p_min"]
            assert b["stage"] == ref["stage"], what
            for k in fields:
                scale = float(np.max(np.abs(r["reference"][k]))) or 1.0
                assert abs(b[k] - ref[k]) <= TOL * scale, f"{what}: {k} = {b[k]} vs {ref[k]} at p_min"


# --------------------------------------------------------------------- inverse
@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_inverse_statuses_and_range(case, tier, avr, avr_scene):
    r, sc = avr(case, tier), avr_scene(case)
    inv = r["inverse"]
    assert inv is not None and len(inv["dl"]) >= 50
    lo, hi = float(F32(sc.range.p_min)), float(F32(sc.range.p_max))
    assert all(s == STATUS["OK"] for s in inv["status"]), f"{case} {tier}: {sorted(set(inv['status']))}"
    p = np.array(inv["p"])
    assert np.all(np.isfinite(p)) and np.all((p >= lo) & (p <= hi))
    for b in inv["bad"]:
        what = f"{case} {tier}, inverse of {b['label']}"
        assert math.isfinite(b["p_i"]) and lo <= b["p_i"] <= hi, f"{what}: p_i = {b['p_i']}"
        if b["label"] in ("nan", "+inf", "-inf"):
            assert b["status"] == STATUS["NOT_FINITE"] and b["p_i"] == lo, what
        else:
            assert b["status"] != STATUS["OK"], what


@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_inverse_round_trip(case, tier, avr):
    """dl_ref(p) rounded to float -> <name>_inverse on the AVR -> p_i; dl(p_i) (Python model,
    1e-12 from the reference) within 2e-6 of max|dl| of the requested dl."""
    inv = avr(case, tier)["inverse"]
    assert inv["error"] <= TOL, f"{case} {tier}: inverse round trip error {inv['error']:.3g}"


@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_inverse_unreachable_gives_documented_status(case, tier, avr, avr_scene, mt):
    """docs/contract.md: a dl outside [DL_MIN, DL_MAX] gives UNREACHABLE and the pressure of
    the nearest reachable end; a non-finite dl NOT_FINITE and P_MIN (checked above)."""
    r = avr(case, tier)
    inv, m = r["inverse"], mt.model_of(avr_scene(case))
    dl_min, dl_max = inv["dl_min"], inv["dl_max"]
    assert dl_min is not None and dl_max is not None and dl_min <= dl_max
    scale = float(np.max(np.abs(r["reference"]["dl"])))
    out = [b for b in inv["bad"] if b["label"] not in ("nan", "+inf", "-inf")]
    assert len(out) >= 4
    for b in out:
        what = f"{case} {tier}, inverse of {b['label']} (dl = {b['dl']:.6g})"
        assert b["status"] == STATUS["UNREACHABLE"], f"{what}: status {b['status']}"
        end = dl_min if b["dl"] < dl_min else dl_max
        got = float(m.forward([b["p_i"]])["dl"][0])
        assert abs(got - end) <= TOL * scale, f"{what}: p_i = {b['p_i']} gives dl = {got:.9g}, not {end:.9g}"


def test_status_codes_are_the_contracts(avr):
    """The measured headers' codes are docs/contract.md's (and spec/contract.py's STATUS)."""
    text = (ROOT / "docs" / "contract.md").read_text(encoding="utf-8")
    documented = {k: int(v) for k, v in re.findall(
        r"#define <NAME>_(OK|[A-Z_]*(?:RANGE|FINITE|UNREACHABLE)[A-Z_]*)\s+(\d+)\b", text)}
    assert documented == STATUS
    for t in TIER_NAMES:
        r = avr("mpam60", t)
        header = (Path(r["gen_dir"]) / "mpam60.h").read_text()
        codes = {k: int(v) for k, v in re.findall(
            r"^#define\s+MPAM60_(OK|[A-Z_]*(?:RANGE|FINITE|UNREACHABLE)[A-Z_]*)\s+(\d+)\b", header, flags=re.M)}
        assert codes == STATUS, t


# --------------------------------------------------------------------- the generic tier
@pytest.mark.xfail(strict=True, reason=(
    "KNOWN LIMITATION of the generic baseline (docs/tiers.md), float: alpha within 1e-4 rad of "
    "beta_lock (either side): normalized error of dl ~6e-4 and of ddl_dp, dbeta_dp ~3e-4 to 5e-4 on "
    "the AVR (the newton tier on the AVR: 3e-7). The whole branch lies next to the lock, where the "
    "2x2 contact matrix is singular, so the 2-D solve for (beta, P_o) amplifies the float rounding "
    "of its residual by ~1/det M ~ 1e4 (its right-hand side is already cancellation-free); the "
    "inverse round trip is off by ~1e-4 too, and some calls run to the iteration limit (~1.8e6 cycles)"))
def test_generic_tier_near_lock(avr):
    errs = {case: avr(case, "generic")["errors"] for case in NEAR_LOCK}
    assert all(max(e.values()) <= TOL for e in errs.values()), errs


# --------------------------------------------------------------------- budgets
@pytest.mark.parametrize("case,tier", PAIRS, ids=IDS)
def test_budget_measured_cases(case, tier, avr):
    r = avr(case, tier)
    fp = r["footprint"]
    assert r["ram_bytes"] == fp["data"] + fp["bss"] + fp["rodata"]
    assert r["ram_bytes"] <= RAM_BUDGET, f"{case} {tier}: {r['ram_bytes']} B of static RAM: {r['ram_symbols']}"
    assert not r["uses_malloc"] and not set(MALLOC) & set(r["undefined_symbols"])
    assert r["stack_bytes"] > 0


@pytest.fixture(scope="session")
def shipped_footprint(avr, tmp_path_factory, mt):
    """(shipped float scene, tier) -> model_footprint of the freshly emitted C."""
    cache: dict = {}

    def get(name: str, tier: str) -> dict:
        _fail_without_toolchain()
        if (name, tier) not in cache:
            if name == "mpam60":
                cache[(name, tier)] = avr("mpam60", tier)["footprint"]
            else:
                sc = scene_mod.load(name)
                m = mt.model_of(sc)
                d = tmp_path_factory.mktemp(f"fp_{name}_{tier}")
                build.write(build.emit_scene(sc, m, make_tier(sc, m, tier)), d / "gen")
                cache[(name, tier)] = verify_avr.model_footprint(sc.name, d / "gen", d / "avr")
        return cache[(name, tier)]

    return get


#: shipped scenes that run on the AVR (single-actuator, float): what `python -m mpam_codegen avr` measures
SHIPPED_FLOAT = [sc.name for sc in avr_report.float_scenes(scene_mod.shipped())]


@pytest.mark.parametrize("name", SHIPPED_FLOAT)
@pytest.mark.parametrize("tier", TIER_NAMES)
def test_budget_every_shipped_scene_and_tier(name, tier, shipped_footprint):
    fp = shipped_footprint(name, tier)
    ram = fp["data"] + fp["bss"] + fp["rodata"]
    print(f"{name} {tier}: flash {fp['flash_bytes']} B, static RAM {ram} B "
          f"({', '.join(s['name'] + ' ' + str(s['size']) for s in fp['ram_symbols']) or 'none'})")
    assert fp["ram_bytes"] == ram
    assert ram <= RAM_BUDGET, f"{name} {tier}: {ram} B of static RAM > {RAM_BUDGET}: {fp['ram_symbols']}"
    assert not fp["uses_malloc"] and not fp["malloc_symbols"]
    assert not set(MALLOC) & set(fp["undefined_symbols"]), fp["undefined_symbols"]


def test_budget_catches_a_table_in_ram(tmp_path):
    """The RAM measure is not vacuous: a 20-float const table (80 B) breaks the budget."""
    _fail_without_toolchain()
    gen = tmp_path / "gen"
    gen.mkdir()
    (gen / "big.h").write_text(
        "typedef float big_real;\ntypedef struct { big_real dl; unsigned char stage; } big_state;\n"
        "#define BIG_FIELD_LIST MPAM_FIELD(dl)\n#define BIG_NFIELDS 1\n#define BIG_HAS_INVERSE 0\n"
        "int big_forward(big_real p_i, big_state *out);\n")
    (gen / "big.c").write_text(
        '#include "big.h"\nstatic const float t[20] = {' + ", ".join(f"{i}.5f" for i in range(20)) + "};\n"
        "int big_forward(big_real p_i, big_state *out)\n"
        "{ out->dl = t[(unsigned char)p_i % 20u] * p_i; out->stage = 0; return 0; }\n")
    (gen / "big.json").write_text(contract.manifest_text(
        {"manifest": contract.MANIFEST_VERSION, "kind": "actuator", "name": "big", "fields": ["dl"],
         "inverse": False, "real": "float"}))
    fp = verify_avr.model_footprint("big", gen, tmp_path / "avr")
    assert fp["ram_bytes"] >= 80 > RAM_BUDGET


# --------------------------------------------------------------------- cycles
@pytest.mark.parametrize("tier", TIER_NAMES)
def test_cycle_counts_are_exact(tier, avr):
    """Two runs of one firmware give the same cycles for every call (simavr is deterministic)."""
    r = avr("mpam60", tier)
    fwd, inv = verify_avr.run_firmware(r["elf"])
    assert len(fwd) == len(r["raw_forward"]) and len(inv) == len(r["raw_inverse"])
    assert [x["cycles"] for x in fwd] == [x["cycles"] for x in r["raw_forward"]]
    assert [x["cycles"] for x in inv] == [x["cycles"] for x in r["raw_inverse"]]
    # the outputs too, bit for bit (NaN never occurs: outputs are finite)
    assert fwd == r["raw_forward"] and inv == r["raw_inverse"]
    c = r["cycles"]
    print(f"mpam60 {tier}: forward cycles min {c['min']}, median {c['median']:g}, max {c['max']}; "
          f"inverse median {r['inverse']['cycles']['median']:g}; "
          f"at 16 MHz the median is {c['median'] / 16e3:.3f} ms")
    assert 0 < c["min"] <= c["median"] <= c["max"]


# --------------------------------------------------------------------- report
def test_double_scene_is_refused(tmp_path):
    """A double scene runs on the host (its default mcu); so does a float scene with mcu = "host"."""
    for sc in (scene_mod.load("mpam60").changed("target", real="double"),
               scene_mod.load("mpam60").changed("target", mcu="host")):
        assert sc.target.mcu == "host"
        with pytest.raises(avr_report.AvrReportError, match=r"mcu = 'host'.*atmega2560"):
            avr_report.measure(sc, "newton", tmp_path)
        with pytest.raises(avr_report.AvrReportError, match="no scene to measure"):
            avr_report.write_report([sc], tmp_path / "avr.md", log=lambda s: None)
        assert not (tmp_path / "avr.md").exists()


def test_shipped_float_scenes_are_measured():
    assert {"mpam60", "mpam70"} <= set(SHIPPED_FLOAT)
    assert all(isinstance(sc, scene_mod.Scene) and sc.target.mcu == "atmega2560" and sc.target.real == "float"
               for sc in avr_report.float_scenes(SHIPPED_FLOAT))


def test_report_rendering_is_deterministic(avr):
    results = [avr("mpam60", t) for t in TIER_NAMES]
    v = {"avr-gcc": "x", "avr-libc": "y", "simavr": "z"}
    a, b = avr_report.render_report(results, v), avr_report.render_report(results, v)
    assert a == b
    assert "python -m mpam_codegen avr" in a and "Timer1" in a and "-Os" in a
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", a), "no dates in the report"
    for r in results:
        assert avr_report.table_row(r) in a


def test_docs_avr_md_has_a_row_per_shipped_float_scene_and_tier():
    """docs/avr.md is a measured report (`python -m mpam_codegen avr`); not regenerated here."""
    path = ROOT / "docs" / "avr.md"
    assert path.is_file(), "docs/avr.md missing: run `python -m mpam_codegen avr`"
    text = path.read_text(encoding="utf-8")
    assert "python -m mpam_codegen avr" in text
    rows = set(re.findall(r"^\|\s*([a-z][a-z0-9_]*)\s*\|\s*([a-z][a-z0-9:]*)\s*\|\s*\d+\s*\|", text, flags=re.M))
    for name in SHIPPED_FLOAT:
        for tier in TIER_NAMES:
            assert (name, tier) in rows, f"docs/avr.md has no row for {name} {tier}"
