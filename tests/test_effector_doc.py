"""docs/effector.md's AVR section is generated (issue 9): it must be what `python -m mpam_codegen avr` writes now.

simavr's cycle counts are exact, so the section measured again from the committed generated/eff3.c
must be identical to the committed text; a stale page fails here, like `build --check` for the C.
"""
from __future__ import annotations

import re
import tempfile
from pathlib import Path

from mpam_codegen.check import effector as ev
from mpam_codegen.reports import effector_doc
from mpam_codegen.spec import load

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "effector.md"


def test_effector_avr_section_is_current():
    eff = load("eff3")
    with tempfile.TemporaryDirectory() as tmp:
        r = effector_doc.measure(eff, ROOT / "generated", Path(tmp), log=lambda *_: None)
    want = effector_doc.render(eff, r)
    text = DOC.read_text(encoding="utf-8")
    got = re.search(re.escape(effector_doc.BEGIN) + r".*?" + re.escape(effector_doc.END), text, re.S)
    assert got is not None, f"{DOC}: the generated section's markers are missing"
    assert got.group(0) == want, "docs/effector.md's AVR section is stale: run `python -m mpam_codegen avr`"
    # the figures are measured ones, not placeholders, and the table states the targets beside them
    assert r["forward"]["max"] > r["forward"]["min"] > 1000 and r["n_forward"] > 100
    assert r["n_unreachable"] > 300 and r["n_reachable"] >= 200 and "tip" in r and "actuator_inverse" in r
    for key, target in ev.CYCLE_TARGETS.items():
        assert f"| {target:,} |" in want, key


def test_replace_section_refuses_a_page_without_markers(tmp_path):
    p = tmp_path / "x.md"
    try:
        effector_doc.replace_section("no markers here", "x", p)
    except effector_doc.EffectorDocError as exc:
        assert str(p) in str(exc)
    else:
        raise AssertionError("a page without markers was accepted")
