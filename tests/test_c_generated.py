"""Issue 3: the emitted C as text, and the committed generated/ folder.

* the contract of docs/contract.md / MODEL.md section 8 on the text: the
  struct holds exactly the scene's fields, named status macros, the units /
  range / tier / error lines, no malloc, no recursion, no unbounded loop, and in
  float scenes no `double` and no unsuffixed (double) floating literal;
* determinism: the same scene built twice gives byte-identical files;
* staleness: generated/ equals a fresh build of every shipped scene, and
  `python -m mpam_codegen build --check` says so (and fails, naming the
  refresh command, on a copy of generated/ with one byte changed).

The CLI builds run in the background from the start of the session
(c_helpers.start_session); the tests that read them come last in this file.
"""
from __future__ import annotations

import re

import numpy as np
import pytest

import c_helpers as H
from mpam_codegen.pipeline import build
from mpam_codegen.targets import host as vh
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import load
from mpam_codegen.tiers import TIER_NAMES, make_tier

REFRESH = "python -m mpam_codegen build"


@pytest.fixture(scope="session", autouse=True)
def _c_session(request, tmp_path_factory):
    request.addfinalizer(H.stop_jobs)
    H.start_session(request.session, tmp_path_factory)


# --------------------------------------------------------------------------- 5. contract on the text
COMMITTED = [f"generated/{n}" for n in H.shipped_actuators()]
TEXT_KEYS = [f"ship-{t}-{r}" for t, r in H.COMBOS] + ["sub-newton-float", "sub-generic-float", "sub-generic-double"] + \
    ["a70-generic-float", "gap0-newton-float", "thick-newton-float", "lockb-newton-float", "k12-generic-float"]


def _texts(key, factory):
    """(scene, header, source) of a committed file or of an emitted (unmeasured) variant."""
    if key.startswith("generated/"):
        name = key.split("/")[1]
        return load(name), (H.GENERATED / f"{name}.h").read_text(), (H.GENERATED / f"{name}.c").read_text()
    b = H.built(H.variant(*key.split("-")), factory, compile=False)
    return b.scene, b.header, b.source


@pytest.mark.parametrize("key", COMMITTED + TEXT_KEYS)
def test_header_contract(key, tmp_path_factory):
    sc, header, _ = _texts(key, tmp_path_factory)
    name, NAME, real = sc.name, sc.name.upper(), sc.target.real
    code = H.strip_comments(header)
    assert f"typedef {real} {name}_real;" in code
    assert H.struct_fields(header, name) == list(sc.outputs.fields) + ["stage"]
    assert re.search(r"unsigned\s+char\s+stage\s*;", code)
    for k, v in H.STATUS.items():  # named status codes
        assert re.search(rf"^#define\s+{NAME}_{k}\s+{v}\b", code, flags=re.M), f"{NAME}_{k} {v}"
    xs = r"\s*".join(rf"MPAM_FIELD\({f}\)" for f in sc.outputs.fields)
    assert re.search(rf"^#define\s+{NAME}_FIELD_LIST\s+{xs}\s*$", code, flags=re.M)
    assert re.search(rf"^#define\s+{NAME}_NFIELDS\s+{len(sc.outputs.fields)}\s*$", code, flags=re.M)
    assert re.search(rf"^#define\s+{NAME}_HAS_INVERSE\s+{int(sc.outputs.inverse)}\s*$", code, flags=re.M)
    assert re.search(rf"\bint\s+{name}_forward\s*\(\s*{name}_real\s+p_i\s*,\s*{name}_state\s*\*\s*out\s*\)\s*;", code)
    has_inv = re.search(rf"\bint\s+{name}_inverse\s*\(\s*{name}_real\s+dl\s*,\s*{name}_real\s*\*\s*p_i\s*\)\s*;",
                        code) is not None
    assert has_inv == sc.outputs.inverse, "an _inverse declaration exactly when inverse = true"
    assert (re.search(rf"\b{name}_inverse\b", code) is not None) == sc.outputs.inverse
    assert (f"{NAME}_DL_MIN" in code) == sc.outputs.inverse == (f"{NAME}_DL_MAX" in code)
    assert H.header_macro(header, f"{NAME}_P_MIN") == sc.range.p_min
    p_max = H.header_macro(header, f"{NAME}_P_MAX")
    assert p_max == (float(np.float32(sc.range.p_max)) if real == "float" else sc.range.p_max)
    # the comment block: units, range, tier, real, error
    assert "Units: SI throughout (Pa gauge, m, rad)" in header
    assert re.search(rf"^ \*\s+range\s+p_min = {sc.range.p_min:g} Pa, p_max = {sc.range.p_max:g} Pa\s*$", header,
                     flags=re.M)
    m = re.search(r"^ \*\s+tier\s+([\w:]+)", header, flags=re.M)
    assert m, "no tier line"
    assert m.group(1).split(":")[0] in TIER_NAMES
    if sc.target.tier != "auto":
        assert m.group(1) == sc.target.tier
    assert re.search(rf"^ \*\s+real\s+{real}\s*$", header, flags=re.M)
    assert re.search(r"^ \*\s+error\s+normalized", header, flags=re.M)
    if key.startswith("generated/"):
        # measured: one line per field, within the scene's budget
        for f in sc.outputs.fields:
            e = re.search(rf"^ \*\s+{f}\s+([0-9.]+e[-+]\d+)\s*$", header, flags=re.M)
            assert e, f"no error line for {f}"
            assert float(e.group(1)) <= sc.target.max_error, f"{f}: header error {e.group(1)} above max_error"
    else:
        assert "(not measured)" in header
    if real == "float":
        assert not re.search(r"\bdouble\b", code), "double in a float scene's header"
        assert H.unsuffixed_float_literals(header) == []


@pytest.mark.parametrize("key", COMMITTED + TEXT_KEYS)
def test_source_contract(key, tmp_path_factory):
    sc, _, source = _texts(key, tmp_path_factory)
    code = H.strip_comments(source)
    for bad in ("malloc", "calloc", "realloc", "free", "alloca"):
        assert not re.search(rf"\b{bad}\s*\(", code), f"{bad}() in the source"
    funs = H.functions(source)
    assert f"{sc.name}_forward" in funs and (f"{sc.name}_inverse" in funs) == sc.outputs.inverse
    assert H.call_cycles(source) == [], "recursion (a cycle in the call graph)"
    for fname, body in funs.items():  # every loop bounded: no while/goto, for only up to a constant
        assert not re.search(r"\b(while|goto)\b", body), f"{fname}: while/goto"
        for cond, step in re.findall(r"\bfor\s*\([^;]*;([^;]*);([^)]*)\)", body):
            # a counting loop: i < bound (sizes and sparsity indices of the CasADi runtime) with ++i, or down
            cond = re.sub(r"^\s*\(!\w+\)\s*&&", "", cond)  # a loop-control flag first: (!found) && (n < 40) ...
            m = re.match(r"\s*\(?\s*(\w+)\s*([<>!])=?\s*\S", cond)  # "(n < 40) && ..." too
            v = m.group(1) if m else ""
            inc = rf"\+\+{v}|{v}\+\+|{v}\s*\+=\s*1" if m and m.group(2) in "<!" else rf"--{v}|{v}--|{v}\s*-=\s*1"
            assert m and re.fullmatch(rf"\s*({inc})\s*", step), f"{fname}: not a counting loop: for (...; {cond}; {step})"
    if sc.target.real == "float":
        assert not re.search(r"\bdouble\b", code), "double in a float scene (outside comments)"
        lits = H.unsuffixed_float_literals(source)
        assert lits == [], f"double literals (no f suffix) in a float scene: {lits[:5]}"
    if not {"beta", "dbeta_dp"} & set(sc.outputs.fields) and not sc.outputs.inverse:
        assert not re.search(r"\b(atan|acos)\w*\s*\(", code), "atan/acos in a scene without beta and inverse"
    if not sc.outputs.inverse:
        assert not re.search(rf"\b{sc.name}_inverse\b|_inv1\b", code)


@pytest.mark.parametrize("tier,real", [("newton", "float"), ("generic", "float"), ("generic", "double")])
def test_subset_scene_has_only_its_fields(tier, real, tmp_path_factory):
    """fields = ["dl", "ddl_dp"], inverse = false: two members (and stage), no _inverse, no atan/acos; runs."""
    b = H.built(H.variant("sub", tier, real), tmp_path_factory)
    assert H.struct_fields(b.header, b.scene.name) == ["dl", "ddl_dp", "stage"]
    assert "_inverse" not in H.strip_comments(b.header) and "_inverse" not in H.strip_comments(b.source)
    assert not re.search(r"\b(atan|acos)", H.strip_comments(b.source))
    info = vh.harness_info(b.need_exe())
    assert info["fields"] == ["dl", "ddl_dp"] and not info["has_inverse"]
    assert vh.run_inverse(b.need_exe(), [0.0])[0]["status"] == vh.STATUS_NO_INVERSE


def test_checkers_see_what_they_look_for():
    """The text checks above would notice recursion, double literals, struct members (no vacuous pass)."""
    funs = H.functions((H.GENERATED / "mpam60.c").read_text())
    assert {"mpam60_forward", "mpam60_inverse", "mpam60_s0", "mpam60_s1"} <= set(funs)
    assert H.call_cycles("static int f(int x) { return x ? g(x - 1) : 0; }\nstatic int g(int x) { return f(x); }\n"
                         "int h(void) { return h(); }\n") == [["f", "g", "f"], ["h", "h"]]
    assert H.unsuffixed_float_literals("a = 1.5e+00; b = 2.f; c = 1.5e+00f; /* 3.0 */ d = 0x1p-3; e = 7;") == \
        ["1.5e+00", "0x1p-3"]
    assert H.struct_fields("typedef struct {\n x_real a; /* c */\n x_real b;\n unsigned char stage;\n} x_state;",
                           "x") == ["a", "b", "stage"]


# --------------------------------------------------------------------------- 4. determinism
def test_emit_is_deterministic(tmp_path_factory):
    """An emission from scratch (new Model, new tier) equals the session's emission of the same scene, both tiers."""
    for tier, real in (("newton", "float"), ("generic", "double")):
        sc = H.variant("ship", tier, real)
        first = H.built(sc, tmp_path_factory, compile=False)
        m = Model(sc)
        again = build.emit_scene(sc, m, make_tier(sc, m, tier))
        assert again.header == first.header, f"{tier}/{real}: header differs between two emissions"
        assert again.source == first.source, f"{tier}/{real}: source differs between two emissions"
        assert again.header.encode() == (first.gen_dir / f"{sc.name}.h").read_bytes()
        assert again.source.encode() == (first.gen_dir / f"{sc.name}.c").read_bytes()


def test_build_twice_is_byte_identical(tmp_path, monkeypatch):
    """build_scene (measured: the error lines come from a host run) twice into two folders: the same bytes.

    The build cache (if the package has one) is bypassed, so both builds really run."""
    monkeypatch.setattr(build, "_build_cache_dir", lambda: None, raising=False)
    monkeypatch.setenv("MPAM_CODEGEN_SWEEP_CACHE", "off")  # the exhaustive sweep of every float runs twice too
    # a narrow range across P_c: the build sweeps every float of it (25 million, seconds with the generic tier;
    # narrower, max |p_o| is so small that the generic float p_o misses max_error, normalized by it)
    sc = H.variant("ship", "generic", "float").changed("range", p_min=55e3, p_max=300e3).changed(name="c_twice")
    for d in ("a", "b"):
        build.build_scene(sc, tmp_path / d, log=lambda s: None)
    for suffix in (".h", ".c"):
        a, b = (tmp_path / "a" / f"c_twice{suffix}").read_bytes(), (tmp_path / "b" / f"c_twice{suffix}").read_bytes()
        assert a == b, f"c_twice{suffix}: two builds differ"
    assert b"(not measured)" not in (tmp_path / "a" / "c_twice.h").read_bytes()


# --------------------------------------------------------------------------- 4. staleness (CLI runs, last)
def test_generated_folder_is_fresh(tmp_path_factory):
    """`build --out TMP` of every shipped scene writes exactly the files of generated/, byte for byte."""
    r = H.job("fresh").result()
    assert r.returncode == 0, f"`{REFRESH} --out TMP` failed:\n{r.stderr[-3000:]}"
    fresh = H.jobs_dir(tmp_path_factory) / "fresh"
    new = {p.name for p in fresh.iterdir() if p.is_file()}
    old = {p.name for p in H.GENERATED.iterdir() if p.is_file()}
    for n in H.shipped_actuators():
        assert {f"{n}.h", f"{n}.c"} <= new, f"the build wrote no {n}.h / {n}.c"
    stale = sorted(f"generated/{n}" for n in new | old
                   if n not in old or n not in new or (fresh / n).read_bytes() != (H.GENERATED / n).read_bytes())
    assert not stale, (f"{', '.join(stale)} differ from a fresh build (stale or missing): "
                       f"run `{REFRESH}` from the repository root to refresh generated/")


def test_cli_check_passes_on_committed_folder():
    r = H.job("check").result()
    assert r.returncode == 0, (f"`{REFRESH} --check` failed on generated/; run `{REFRESH}` to refresh it:\n"
                               f"{r.stderr[-3000:]}")
    assert "up to date" in r.stderr


def test_cli_check_fails_on_modified_copy(tmp_path_factory):
    r = H.job("modified").result()
    copy = H.jobs_dir(tmp_path_factory) / "modified" / "generated"
    assert r.returncode != 0, "--check accepted a copy of generated/ with one byte changed"
    assert REFRESH in r.stderr, r.stderr[-2000:]
    assert str(copy / "mpam60.c") in r.stderr and "stale" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, "a clean error message, not a traceback"
    # --check writes nothing: the changed byte is still there
    assert (copy / "mpam60.c").read_bytes() != (H.GENERATED / "mpam60.c").read_bytes()
