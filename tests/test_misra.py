"""MISRA C:2012 and strict warnings on the emitted C (issue 15; docs/misra.md).

Every tier of scenes the project ships nothing like (mpam60's tube with another braid and length,
and an end-effector with another tube, offset, phases and range; each tier pinned) is emitted once
per module, unmeasured, and checked with cppcheck's MISRA addon, cppcheck's own checks, host gcc,
avr-gcc and clang -Weverything (mpam_codegen/check/misra.py).
Any finding of a mandatory or required rule, of cppcheck's checks or of a compiler fails; advisory
findings must have a rationale in the record and stay under the tier's ceiling, so a new finding of
any tool fails here.  docs/misra.md must be what `python -m mpam_codegen misra` writes now.
"""
from __future__ import annotations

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

#: Advisory MISRA findings per tier measured when this test was written (each rule has a rationale in
#: docs/misra.md): ceilings, not goals.  Lower one when a change removes findings; never raise one.
#: Every other finding (a mandatory or required rule, cppcheck's checks, gcc, avr-gcc, clang) fails.
ADVISORY_CEILING = {
    "generic": 86,
    "generic_double": 86,
    "newton": 26,
    "newton_double": 26,
    "surrogate": 41,
    "q15": 35,
    "effector_rt": 119,
    "effector_casadi": 120,
}


#: An end-effector the project ships nothing like (another tube, offset, phases and range).
UNSEEN_EFFECTOR = """\
name = "misra_effector"
[effector]
offset = 4.5e-3
phases_deg = [15.0, 135.0, 255.0]
[actuator]
E = 1.1e6
nu = 0.47
r_i = 0.27e-3
r_b = 0.6e-3
gap = 0.014e-3
alpha_deg = 31.0
l0 = 48e-3
[range]
p_min = 5e3
p_max = 650e3
[target]
real = "float"
tier = "surrogate"
max_error = 2e-6
"""


def _scene(kind: str, tier: str, real: str, name: str, tmp: Path):
    """The tier's build of a scene never seen: mpam60's tube with another braid angle and length (the
    actuator tiers, q15 included), or UNSEEN_EFFECTOR."""
    if kind == "effector":
        p = tmp / "misra_effector.toml"
        p.write_text(UNSEEN_EFFECTOR, encoding="utf-8")
        sc = load(p).changed("target", tier=tier, real=real)
    else:
        sc = load("mpam60").with_actuator(alpha_deg=33.0, l0=50e-3)
        if real == "q15":
            sc = sc.changed("target", tier=tier, real=real, max_error=5e-5)
        else:
            sc = sc.changed("target", tier=tier, real=real)
    return sc.changed(name=f"misra_{name}")


@pytest.fixture(scope="module")
def checked(tmp_path_factory):
    """tier -> (findings, C text, mutable statics), each tier emitted and checked once."""
    base = tmp_path_factory.mktemp("misra")
    out = {}
    for name, (kind, tier, real) in TIERS.items():
        sc = _scene(kind, tier, real, name, base)
        gen = base / name / "gen"
        build.build_scene(sc, gen, measure=False, log=lambda s: None)
        c = gen / f"{sc.name}.c"
        tools = [t for t in M.TOOLS if not (t == "avr-gcc" and real == "double")]
        out[name] = (M.check_file(c, base / name / "work", tools), c.read_text(), M.mutable_statics(c, base / name))
    return out


@needs
@pytest.mark.parametrize("tier", list(TIERS))
def test_no_required_finding_and_no_warning(checked, tier):
    fs, _, _ = checked[tier]
    bad = [f for f in fs if not (f.tool == "misra" and f.category == "advisory")]
    assert bad == [], f"{tier}: findings of a mandatory or required rule, or warnings:\n" + "\n".join(map(str, bad))


@needs
@pytest.mark.parametrize("tier", list(TIERS))
def test_advisory_findings_recorded(checked, tier):
    fs, _, _ = checked[tier]
    adv = [f for f in fs if f.tool == "misra" and f.category == "advisory"]
    assert len(adv) <= ADVISORY_CEILING[tier], f"{tier}: {len(adv)} advisory findings, ceiling {ADVISORY_CEILING[tier]}"
    unrecorded = sorted({f.rule for f in adv} - set(report.RATIONALE))
    assert unrecorded == [], f"{tier}: advisory rules without a rationale in reports/misra.py: {unrecorded}"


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
    assert "None." in want.split("## Mandatory and required")[1].split("##")[0], "open required findings in generated/"
    assert "No warnings." in want.split("## Other tools")[1].split("##")[0], "warnings in generated/"
    for rule in [ln.split("|")[1].strip() for ln in want.split("## Advisory")[1].split("##")[0].splitlines()
                 if ln.startswith("| ") and ln[2].isdigit()]:
        assert M.category(rule) == "advisory" and rule in report.RATIONALE, rule
