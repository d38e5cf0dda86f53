"""The build manifest (issue 9, "one manifest per build"): written once with the pair, the facts reports read.

Every committed build in generated/ has its manifest, and the manifest says what the header says
(the contract's macros), so a report or test that reads the manifest reads the build's truth.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from mpam_codegen.spec import EffectorScene, contract, load, shipped

GEN = Path(__file__).resolve().parents[1] / "generated"


def _macro(header: str, name: str) -> float:
    m = re.search(rf"^#define\s+{name}\s+([-+0-9.eE]+)f?\b", header, flags=re.M)
    assert m, name
    return float(m.group(1))


@pytest.mark.parametrize("name", shipped())
def test_manifest_matches_header_and_scene(name):
    m = contract.read_manifest(GEN, name)
    sc = load(name)
    h = (GEN / f"{name}.h").read_text()
    N = name.upper()
    assert m["scene"] == sc.to_dict() and m["real"] == sc.target.real and m["mcu"] == sc.target.mcu
    status = contract.status_of(m["real"])  # a q15 build has OK and UNREACHABLE only (docs/q15.md)
    assert m["status"] == dict(status)
    for code, value in status.items():
        assert re.search(rf"^#define\s+{N}_{code}\s+{value}\b", h, flags=re.M), code
    for code in set(contract.STATUS) - set(status):
        assert not re.search(rf"^#define\s+{N}_{code}\b", h, flags=re.M), code
    assert m["p_min"] == _macro(h, f"{N}_P_MIN") and m["p_max"] == _macro(h, f"{N}_P_MAX")
    xs = " ".join(f"MPAM_FIELD({f})" for f in m["fields"])
    assert re.search(rf"^#define\s+{N}_FIELD_LIST\s+{re.escape(xs)}\s*$", h, flags=re.M)
    if isinstance(sc, EffectorScene):
        assert m["kind"] == "effector" and len(m["actuators"]) >= 1
        assert all(a["kind"] == "actuator" for a in m["actuators"])
        return
    assert m["kind"] == "actuator" and m["fields"] == list(sc.outputs.fields)
    assert m["p_c"] == _macro(h, f"{N}_P_C")
    if sc.outputs.inverse:
        assert m["dl_min"] == _macro(h, f"{N}_DL_MIN") and m["dl_max"] == _macro(h, f"{N}_DL_MAX")
    # the header's stated errors are the manifest's
    flat = re.sub(r"\s*\n \*\s*", " ", h)
    for f, e in m["errors"].items():
        assert re.search(rf"\b{f}\s+{re.escape(f'{e:.1e}')}", flat), (f, e)
    assert m["tier"] in m["tier_description"]


def test_manifest_is_byte_stable_json():
    text = (GEN / "mpam60.json").read_text()
    assert text == contract.manifest_text(json.loads(text))


def test_reader_refuses_a_missing_or_foreign_manifest(tmp_path):
    with pytest.raises(contract.ManifestError, match="x.json"):
        contract.read_manifest(tmp_path, "x")
    (tmp_path / "x.json").write_text((GEN / "mpam60.json").read_text())
    with pytest.raises(contract.ManifestError, match="not the version-1 manifest of scene 'x'"):
        contract.read_manifest(tmp_path, "x")
    (tmp_path / "y.json").write_text("{not json")
    with pytest.raises(contract.ManifestError, match="not a build manifest"):
        contract.read_manifest(tmp_path, "y")
