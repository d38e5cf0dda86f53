"""Only what the scene needs (docs/effector.md, "Only what the scene needs").

The emitted code computes exactly the scene's fields: a scene with ``fields = ["dl"]`` and
``inverse = false`` emits no beta, P_o or derivative work and no inverse.  On the ATmega2560
(avr-gcc -Os, simavr), for every tier, such a scene's code is smaller (flash of the model
object alone) and faster (cycles of every single call) than the full scene's, and gives the
same dl:

* newton, generic: bit for bit (the dl expression is the same CasADi graph, fewer outputs
  only drop the other expressions; float operations in the same order give the same bits);
* surrogate: every field has its own table (the derivatives too: docs/tiers.md), so the dl-only
  scene's dl table is the full scene's, and its dl is the same bit for bit as well.

The scene's [range] drives the surrogate fit and the generated range checks: a narrower
range gives fewer pieces (read from the header's tier line), and P_MIN / P_MAX / DL_MIN /
DL_MAX macros that match the range; a pressure above the narrower p_max is ABOVE_RANGE
and evaluated at p_max.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

from mpam_codegen.check import accuracy

from mpam_codegen.pipeline import build

from mpam_codegen.physics import reference

from mpam_codegen.targets import avr as verify_avr

from mpam_codegen.targets import host as vh
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import load
from mpam_codegen.tiers import TIER_NAMES, make_tier

F32 = np.float32
MAX_ERROR = 2e-6
_MODELS: dict = {}


def _model(sc):
    if sc.actuator not in _MODELS:
        _MODELS[sc.actuator] = Model(sc)
    return _MODELS[sc.actuator]


def _strip(text: str) -> str:
    return re.sub(r"/\*.*?\*/", " ", text, flags=re.S)


def _scenes(tier: str):
    base = load("mpam60").changed("target", tier=tier)
    full = base.changed(name=f"on_full_{tier}")
    dl = base.changed("outputs", fields=["dl"], inverse=False).changed(name=f"on_dl_{tier}")
    return full, dl


@pytest.fixture(scope="module")
def emitted(tmp_path_factory):
    """tier -> {"full"|"dl": (scene, Emitted, gen_dir)} (emitted once, unmeasured)."""
    cache: dict = {}

    def get(tier: str):
        if tier not in cache:
            d = tmp_path_factory.mktemp(f"only_{tier}")
            out = {}
            for key, sc in zip(("full", "dl"), _scenes(tier)):
                m = _model(sc)
                em = build.emit_scene(sc, m, make_tier(sc, m, tier))
                build.write(em, d / key)
                out[key] = (sc, em, d / key)
            cache[tier] = out
        return cache[tier]

    return get


@pytest.fixture(scope="module")
def on_avr(emitted, tmp_path_factory):
    """tier -> per scene: footprint and the forward rows of one firmware run (same float pressures)."""
    cache: dict = {}

    def get(tier: str):
        if tier not in cache:
            try:
                verify_avr.check_toolchain()
            except verify_avr.AvrToolchainMissing as exc:
                pytest.fail(str(exc), pytrace=False)
            e = emitted(tier)
            sc = e["full"][0]
            p = accuracy.pressure_grid(sc, _model(sc), 61)
            res = {"p": p}
            for key, (s, em, gen) in e.items():
                d = tmp_path_factory.mktemp(f"only_avr_{tier}_{key}")
                elf = verify_avr.build_firmware(s.name, gen, d, p, ())
                rows, _ = verify_avr.run_firmware(elf)
                res[key] = {"fp": verify_avr.model_footprint(s.name, gen, d), "rows": rows}
            cache[tier] = res
        return cache[tier]

    return get


@pytest.mark.parametrize("tier", TIER_NAMES)
def test_dl_only_source_has_no_other_work(tier, emitted):
    sc, em, _ = emitted(tier)["dl"]
    code = _strip(em.source) + _strip(em.header)
    assert "_inverse" not in code and "_inv1" not in code
    assert not re.search(r"\b(atan|acos|asin)\w*\s*\(", code), "atan/acos: beta work in a dl-only scene"
    assert re.findall(rf"\b{sc.name}_real\s+(\w+);", em.header) == ["dl"]
    full = _strip(emitted(tier)["full"][1].source)
    assert f"{emitted(tier)['full'][0].name}_inverse" in full  # the checks are not vacuous
    if tier == "surrogate":
        # one table, the dl fit's; the full scene has one per field
        tables = r"static const \w+ \w+_sur_(\w+)\["
        assert re.findall(tables, code) == ["dl"]
        assert re.findall(tables, full) == ["dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"]


@pytest.mark.parametrize("tier", TIER_NAMES)
def test_dl_only_is_smaller_and_faster_on_the_avr(tier, on_avr):
    r = on_avr(tier)
    ff, fd = r["full"]["fp"], r["dl"]["fp"]
    cf = np.array([x["cycles"] for x in r["full"]["rows"]])
    cd = np.array([x["cycles"] for x in r["dl"]["rows"]])
    print(f"\n{tier}: flash {ff['flash_bytes']} -> {fd['flash_bytes']} B; forward cycles median "
          f"{int(np.median(cf))} -> {int(np.median(cd))}, max {cf.max()} -> {cd.max()}")
    assert fd["flash_bytes"] < ff["flash_bytes"]
    assert len(cf) == len(cd) == len(r["p"])
    assert np.all(cd < cf), f"{tier}: a dl-only call not faster at p = {r['p'][np.argmax(cd >= cf)]!r}"
    assert fd["ram_bytes"] <= ff["ram_bytes"] and not fd["uses_malloc"]


@pytest.mark.parametrize("tier", TIER_NAMES)
def test_dl_only_gives_the_same_dl(tier, on_avr):
    r = on_avr(tier)
    a = np.array([x["dl"] for x in r["full"]["rows"]], dtype=F32)
    b = np.array([x["dl"] for x in r["dl"]["rows"]], dtype=F32)
    assert [x["status"] for x in r["dl"]["rows"]] == [x["status"] for x in r["full"]["rows"]]
    assert [x["stage"] for x in r["dl"]["rows"]] == [x["stage"] for x in r["full"]["rows"]]
    assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), f"{tier}: dl differs bitwise"
    ref = reference.forward(load("mpam60").actuator, r["p"])["dl"]
    assert reference.normalized_error(b, ref) <= MAX_ERROR


def _pieces(header: str) -> dict[str, tuple[int, int]]:
    """field -> (degree, pieces) from the header's tier line."""
    line = re.search(r"^ \*\s+tier\s+(.*?)(?=^ \*\s+real)", header, flags=re.M | re.S).group(1)
    line = re.sub(r"\s*\n \*\s*", " ", line)
    return {f: (int(n), int(k)) for f, k, n in re.findall(r"(\w+(?:\+\w+)?) (\d+) pieces x degree (\d+)", line)}


def _macro(header: str, name: str) -> float:
    m = re.search(rf"^#define\s+{name}\s+([-+0-9.eE]+)f?\b", header, flags=re.M)
    assert m, name
    return float(m.group(1))


def test_narrower_range_gives_fewer_pieces_and_matching_macros(tmp_path, emitted):
    """The fit holds only where the controller asks: over a narrower range each field's fit is cheaper.

    The surrogate picks the cheapest (degree, pieces) per field by its AVR cost estimate, lowest
    degree first: at an equal degree a narrower range needs fewer pieces (the dl-only scenes), and
    no field's fit is dearer over the narrower range.
    """
    wide, wide_dl = emitted("surrogate")["full"][0], emitted("surrogate")["dl"][0]  # p_max = 800 kPa
    narrow = wide.changed("range", p_max=300e3).changed(name="on_narrow")
    narrow_dl = narrow.changed("outputs", fields=["dl"], inverse=False).changed(name="on_narrow_dl")
    em = {"on_wide": emitted("surrogate")["full"][1], "on_wide_dl": emitted("surrogate")["dl"][1]}
    for sc in (narrow, narrow_dl):
        m = _model(sc)
        em[sc.name] = build.emit_scene(sc, m, make_tier(sc, m, "surrogate"))
        build.write(em[sc.name], tmp_path / "gen")
    pw, pn = _pieces(em["on_wide"].header), _pieces(em["on_narrow"].header)
    dw, dn = _pieces(em["on_wide_dl"].header)["dl"], _pieces(em["on_narrow_dl"].header)["dl"]
    print(f"\nsurrogate (degree, pieces), p_max 800 kPa: {pw}, dl only {dw}; p_max 300 kPa: {pn}, dl only {dn}")
    assert set(pw) == set(pn) == {"dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"}
    assert dn[0] == dw[0] and dn[1] < dw[1], "same degree: fewer pieces"
    for k in pw:  # never a more expensive fit: a lower degree, or the same degree and no more pieces
        assert pn[k][0] < pw[k][0] or (pn[k][0] == pw[k][0] and pn[k][1] <= pw[k][1]), (k, pw[k], pn[k])
    assert any(pn[k] != pw[k] for k in pw)
    h = em["on_narrow"].header
    m = _model(narrow)
    assert _macro(h, "ON_NARROW_P_MIN") == 0.0 and _macro(h, "ON_NARROW_P_MAX") == 300e3
    dl_ends = m.forward(np.array([300e3, m.const.P_c]))["dl"]
    assert _macro(h, "ON_NARROW_DL_MIN") == float(F32(dl_ends[0]))
    assert _macro(h, "ON_NARROW_DL_MAX") == float(F32(dl_ends[1]))
    assert _macro(em["on_wide"].header, "ON_FULL_SURROGATE_DL_MIN") < _macro(h, "ON_NARROW_DL_MIN")
    # the generated range check: above the narrower p_max is ABOVE_RANGE, evaluated at p_max
    exe = vh.build_harness("on_narrow", tmp_path / "gen", tmp_path / "b")
    rows = vh.run_forward(exe, [300e3, 500e3, 200e3])
    assert [r["status"] for r in rows] == [0, 2, 0]
    assert rows[1]["dl"] == rows[0]["dl"]
    ref = reference.forward(narrow.actuator, [200e3])["dl"][0]
    assert abs(rows[2]["dl"] - ref) <= MAX_ERROR * abs(dl_ends[0])
