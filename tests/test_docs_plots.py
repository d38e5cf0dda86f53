"""docs/model.md is generated and up to date; the paper's claims; the figures.

* docs/model.md must equal a fresh ``write_model_md`` byte for byte;
* the comparison table (section 7) says what the paper claims for
  ``force-balance`` (every claim holds) and that ``seed-printed`` fails
  "contact reached";
* ``python -m mpam_codegen plot`` writes non-empty PNG files.
"""
from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mpam_codegen.reports import model_doc as docs

ROOT = Path(__file__).resolve().parents[1]
MODEL_MD = ROOT / "docs" / "model.md"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def fresh(tmp_path_factory) -> bytes:
    path = docs.write_model_md(tmp_path_factory.mktemp("docs") / "model.md")
    return path.read_bytes()


@pytest.fixture(scope="module")
def claims():
    return {c.key: c for c in docs.comparison()}


def test_model_md_is_up_to_date(fresh):
    assert MODEL_MD.exists(), "docs/model.md is missing: run `python -m mpam_codegen docs`"
    assert MODEL_MD.read_bytes() == fresh, (
        "docs/model.md is stale (the derivation, the model or docs.py changed): "
        "run `python -m mpam_codegen docs` and commit the result")


def test_model_md_is_deterministic(fresh, tmp_path):
    again = docs.write_model_md(tmp_path / "again.md").read_bytes()
    assert again == fresh, "write_model_md gives different bytes on two runs"


def test_header_says_generated(fresh):
    first = fresh.decode("utf-8").splitlines()[0]
    assert "python -m mpam_codegen docs" in first and "do not edit by hand" in first


def test_force_balance_holds_every_claim(claims):
    assert set(claims) == {"no-contraction", "contact", "lock-below", "lock-above", "thickness"}
    failed = {k: c.verdicts["force-balance"].evidence for k, c in claims.items()
              if not c.verdicts["force-balance"].holds}
    assert not failed, f"force-balance should reproduce every claim of the paper: {failed}"


def test_seed_printed_never_reaches_contact(claims):
    v = claims["contact"].verdicts["seed-printed"]
    assert not v.holds
    assert "shrinks away" in v.evidence
    # without contact there is no lock either
    assert not claims["lock-below"].verdicts["seed-printed"].holds
    assert not claims["lock-above"].verdicts["seed-printed"].holds


def _table_rows(text: str) -> list[list[str]]:
    sec = text.split("## 7.", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in sec.splitlines() if ln.startswith("| ") and not ln.startswith("| paper's claim")]
    return [[c.strip() for c in re.split(r"(?<!\\)\|", ln)[1:-1]] for ln in rows]


def test_table_in_model_md_shows_the_verdicts(fresh, claims):
    rows = _table_rows(fresh.decode("utf-8"))
    assert len(rows) == len(claims)
    by_claim = {r[0]: r for r in rows}
    for c in claims.values():
        row = by_claim[c.claim]
        for col, law in zip(row[2:], docs.LAWS):
            word = "**holds**" if c.verdicts[law].holds else "**fails**"
            assert col.startswith(word), (c.key, law, col)
    assert by_claim[claims["contact"].claim][2].startswith("**fails**")
    assert all(r[3].startswith("**holds**") for r in rows)


def test_documented_findings_are_true():
    """The numbers section 8 writes down (MODEL.md section 6 is off by a factor ~5)."""
    m = docs._model()
    far = m.forward(docs.P_FAR)
    dist = abs(m.const.beta_lock - float(far["beta"]))
    assert 4e-4 < dist < 6e-4
    p_tol = docs._p_within(m, docs.LOCK_TOL)
    assert 3e8 < p_tol < 6e8
    # the lock at nu = 0.5 is arctan(sqrt 2); the paper's MPAM is within 0.01 deg of 54.738
    assert abs(math.degrees(m.const.beta_lock) - 54.738) < 0.01


def test_lame_check_is_zero():
    from mpam_codegen.physics import derivation as dv

    for law in docs.LAWS:
        assert dv.derive(law, check_lame=True).lame_check == 0


def test_plot_cli_writes_pngs(tmp_path):
    out = tmp_path / "figs"
    r = subprocess.run([sys.executable, "-m", "mpam_codegen", "plot", "--scene", "mpam60", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    printed = [Path(ln) for ln in r.stdout.split()]
    from mpam_codegen.reports.plots import figure_names

    expected = sorted(figure_names("mpam60").values())
    assert sorted(p.name for p in printed) == expected
    for p in printed:
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC, f"{p} is not a PNG"
        assert len(data) > 10_000, f"{p} is suspiciously small ({len(data)} bytes)"


def test_model_md_references_existing_figures(fresh):
    refs = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", fresh.decode("utf-8"))
    assert len(refs) == 3
    missing = [r for r in refs if not (MODEL_MD.parent / r).is_file()]
    assert not missing, (f"docs/model.md references {missing}: run "
                         "`python -m mpam_codegen plot --scene mpam60 --out docs/figures`")
