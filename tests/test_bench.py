"""Smoke test of ``python -m mpam_codegen bench`` (mpam_codegen/reports/bench.py, mpam_codegen/targets/host/bench.c).

One quick run on mpam60, float build only (small grids, few repeats): the report
has a row per tier, the Pareto PNG exists, the numbers are sane (errors finite,
cycles positive, ratios to generic reported).  Timings are never asserted.
"""
from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest

from mpam_codegen.reports import bench
from mpam_codegen.targets import host

from mpam_codegen import spec as scene_mod

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _avr_toolchain() -> bool:
    try:
        from mpam_codegen.targets import avr as verify_avr

        verify_avr.check_toolchain()
        return True
    except Exception:
        return False


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    if host.TARGET.missing_tools():
        pytest.skip("gcc is needed for the host bench (Debian: apt-get install gcc)")
    out = tmp_path_factory.mktemp("bench") / "docs" / "bench.md"
    params = dataclasses.replace(bench.QUICK, builds=("float",))
    res = bench.run(["mpam60"], out, params=params, log=lambda s: None, echo=False)
    return res, out


@pytest.fixture(scope="module")
def tiers_expected():
    return bench.tier_names(scene_mod.load("mpam60"))


def _table(text: str, head: str) -> list[list[str]]:
    lines = text.splitlines()
    i = lines.index(head)
    rows = []
    for line in lines[i + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_report_has_a_row_per_tier(run, tiers_expected):
    res, out = run
    text = out.read_text()
    assert text.startswith("# Benchmark")
    assert "python -m mpam_codegen bench" in text
    assert "## Targets" in text and "## Machine" in text and "Quick mode" in text
    rows = _table(text, bench.MAIN_HEAD)
    got = [r[2] for r in rows if r[0] == "mpam60" and r[1].startswith("float")]
    assert got == tiers_expected
    assert all(not r[3].startswith("failed") for r in rows), rows


def test_pareto_png(run):
    res, out = run
    png = out.parent / "figures" / "bench_mpam60.png"
    assert png.is_file() and png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000
    assert "figures/bench_mpam60.png" in out.read_text()


def test_numbers_are_sane(run, tiers_expected):
    res, _ = run
    assert [r.tier for r in res.rows] == tiers_expected
    avr = _avr_toolchain()
    for r in res.rows:
        assert r.failure is None, r.failure
        assert r.grid_n > bench.QUICK.grid
        assert set(r.errors) == set(r.fields)
        assert all(math.isfinite(e) and e >= 0 for e in r.errors.values()), (r.tier, r.errors)
        assert r.host is not None and r.host["median_ns"] > 0 and r.host["min_ns"] > 0
        assert len(r.host["round_medians"]) == bench.QUICK.rounds
        if avr:
            a = r.avr
            assert a is not None and 0 < a["min"] <= a["median"] <= a["max"], (r.tier, a)
            assert a["flash"] > 0 and a["ram"] >= 0
            assert math.isfinite(a["max_error"])
    # the accurate tiers really are accurate (the float budget of the scene)
    by = {r.tier: r for r in res.rows}
    assert by["generic"].max_error <= 2e-6 and by["newton"].max_error <= 2e-6


def test_ratios_to_generic_are_reported(run):
    res, out = run
    rows = _table(out.read_text(), bench.MAIN_HEAD)
    for r in rows:
        host_ratio = float(r[6])
        assert host_ratio > 0
        if r[2] == "generic":
            assert host_ratio == 1
        if _avr_toolchain():
            med, mx = (float(x) for x in r[8].split("/"))
            assert med > 0 and mx > 0


def test_baselines(run):
    res, out = run
    names = [b.name for b in res.baselines]
    assert any(n.startswith("casadi-python") for n in names)
    assert any("optimize.root" in n for n in names) and any("brentq" in n for n in names)
    for b in res.baselines:
        assert b.us_median > 0 and math.isfinite(b.max_error), b
        assert b.max_error < 1e-6, (b.name, b.errors)  # double solves of the same equations
    assert len(_table(out.read_text(), bench.BASE_HEAD)) == len(res.baselines)


def test_scipy_baseline_matches_the_model(run):
    res, _ = run
    m = res.models["mpam60"]
    sb = bench.ScipyBaseline(m)
    p = np.array([0.0, 0.5 * m.const.P_c, m.const.P_c, 1e5, 4e5, 8e5])
    ref = m.forward(p)
    for fun in (sb.root, sb.brentq):
        got = np.array([fun(float(x)) for x in p])
        for j, k in enumerate(("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp")):
            scale = np.max(np.abs(ref[k])) or 1.0
            assert np.max(np.abs(got[:, j] - ref[k])) / scale < 1e-8, (fun.__name__, k)


def test_bench_output_parser():
    line = ("bench mpam60 n 3 r 10 repeats 3 median_ns 12.5 min_ns 12 max_ns 13 cpu_median_ns 12.4 "
            "cpu_min_ns 11.9 sink 1.5 samples 12 12.5 13 cpu_samples 11.9 12.4 6.5")
    d = bench._parse_bench(line)
    assert d["n"] == 3 and d["median_ns"] == 12.5 and d["samples"] == [12.0, 12.5, 13.0]
    assert d["cpu_samples"] == [11.9, 12.4, 6.5] and d["cpu_median_ns"] == 12.4
    with pytest.raises(RuntimeError):
        bench._parse_bench("garbage")


def test_undisturbed_median_drops_descheduled_repeats():
    wall = [10.0, 10.1, 20.0, 10.2, 19.0, 10.0, 10.1]
    cpu = [10.0, 10.0, 10.0, 10.1, 10.0, 9.95, 10.1]  # repeats 2 and 4 lost the CPU half the time
    med, mn, kept = bench.undisturbed_median(wall, cpu)
    assert kept == 5 and med == 10.1 and mn == 10.0
    med, mn, kept = bench.undisturbed_median(wall[:3], cpu[:3])  # too few: every repeat counts
    assert kept == 0 and med == 10.1


def test_pareto_front():
    assert bench._pareto([(3, 1e-3), (1, 1e-1), (2, 1e-2), (4, 1e-2)]) == [(1, 1e-1), (2, 1e-2), (3, 1e-3)]


def test_tier_names_start_with_generic():
    names = bench.tier_names(scene_mod.load("mpam60"))
    assert names[0] == "generic" and "newton" in names and len(set(names)) == len(names)
    assert re.fullmatch(r"[A-Za-z0-9_.-]+", bench._slug("newton:2"))
