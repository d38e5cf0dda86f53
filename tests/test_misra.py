"""MISRA C:2012 and strict warnings on the emitted C (issue 15; docs/misra.md).

Every tier of a scene the project ships nothing like (mpam60's tube with another braid and length,
each tier pinned) is emitted once per module, unmeasured, and checked with cppcheck's MISRA addon,
cppcheck's own checks, host gcc, avr-gcc and clang -Weverything (mpam_codegen/check/misra.py).
A finding above the recorded ceiling of its tier fails: the ceilings of mandatory and required
rules are the findings still open (docs/misra.md lists them; the target is 0), so a new finding
of any tool fails here.  docs/misra.md must be what `python -m mpam_codegen misra` writes now.
"""
from __future__ import annotations

import collections
from pathlib import Path

import pytest

from mpam_codegen.check import misra as M
from mpam_codegen.pipeline import build
from mpam_codegen.reports import misra as report
from mpam_codegen.spec import load

ROOT = Path(__file__).resolve().parents[1]
needs = pytest.mark.skipif(not (M.available("misra") and M.available("clang")),
                           reason="cppcheck and clang are required (Debian: apt-get install cppcheck clang)")

#: tier -> (scene kind, tier, real)
TIERS = {
    "generic": ("actuator", "generic", "float"),
    "generic_double": ("actuator", "generic", "double"),
    "newton": ("actuator", "newton", "float"),
    "newton_double": ("actuator", "newton:3", "double"),
    "surrogate": ("actuator", "surrogate", "float"),
    "q15": ("actuator", "q15", "q15"),
    "effector_rt": ("effector", "surrogate", "float"),
    "effector_casadi": ("effector", "newton", "float"),
}

#: The open findings per tier (tool or MISRA category -> count) measured when this test was written:
#: ceilings, not goals.  Lower one when a change removes findings; never raise one.
CEILING = {
    "generic": {"required": 1, "cppcheck": 6},
    "generic_double": {"required": 1, "cppcheck": 5},
    "newton": {"required": 1, "cppcheck": 2},
    "newton_double": {"required": 1, "cppcheck": 1},
    "surrogate": {"required": 1, "cppcheck": 8},
    "q15": {"required": 2, "cppcheck": 1},
    "effector_rt": {"required": 1, "clang": 2},
    "effector_casadi": {"required": 2, "clang": 5, "cppcheck": 9},
}


def _scene(kind: str, tier: str, real: str, name: str):
    if kind == "effector":
        sc = load("eff3").changed("target", tier=tier, real=real)
    elif real == "q15":
        sc = load("mpam60_q15").changed("target", tier=tier)
    else:
        sc = load("mpam60").with_actuator(alpha_deg=33.0, l0=50e-3).changed("target", tier=tier, real=real)
    return sc.changed(name=f"misra_{name}")


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    """tier -> (findings, C text, mutable statics), each tier emitted and checked once."""
    base = tmp_path_factory.mktemp("misra")
    out = {}
    for name, (kind, tier, real) in TIERS.items():
        sc = _scene(kind, tier, real, name)
        gen = base / name / "gen"
        build.build_scene(sc, gen, measure=False, log=lambda s: None)
        c = gen / f"{sc.name}.c"
        tools = [t for t in M.TOOLS if not (t == "avr-gcc" and real == "double")]
        out[name] = (M.check_file(c, base / name / "work", tools), c.read_text(), M.mutable_statics(c, base / name))
    return out


def _counts(fs):
    c = collections.Counter()
    for f in fs:
        c[f.category if f.tool == "misra" else f.tool] += 1
    return c


@needs
@pytest.mark.parametrize("tier", list(TIERS))
def test_no_new_finding(checked, tier):
    fs, _, _ = checked[tier]
    got = _counts(fs)
    ceil = CEILING[tier]
    over = {k: v for k, v in got.items() if k != "advisory" and v > ceil.get(k, 0)}
    assert not over, f"{tier}: new findings {over} (ceiling {ceil}):\n" + "\n".join(
        map(str, [f for f in fs if f.category != "advisory"]))
    assert got["mandatory"] == 0


@needs
@pytest.mark.parametrize("tier", list(TIERS))
def test_gcc_clean_no_reserved_names_reentrant(checked, tier):
    fs, text, statics = checked[tier]
    assert [f for f in fs if f.tool in ("gcc", "avr-gcc")] == []
    assert M.file_scope_reserved(text) == []
    assert [f for f in fs if f.tool == "clang" and f.rule == "-Wreserved-identifier"] == []
    assert statics == [], f"{tier}: mutable static objects {statics}: not reentrant"


def test_every_rule_has_a_category():
    assert M.category("15.6") == "required" and M.category("9.1") == "mandatory"
    assert M.category("15.5") == "advisory" and M.category("99.9") == "required"
    assert set(M.CATEGORY.values()) == {"mandatory", "required", "advisory"}


@needs
def test_deviation_record_is_current(tmp_path):
    want = report.render(report.measure(ROOT / "generated", tmp_path))
    got = (ROOT / "docs" / "misra.md").read_text(encoding="utf-8")
    assert got == want, "docs/misra.md is stale: run `python -m mpam_codegen misra`"
    for rule in [ln.split("|")[1].strip() for ln in want.split("## Advisory")[1].split("##")[0].splitlines()
                 if ln.startswith("| ") and ln[2].isdigit()]:
        assert M.category(rule) == "advisory" and rule in report.RATIONALE, rule
