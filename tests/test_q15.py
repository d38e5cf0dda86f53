"""Issue 14, item 1: real = "q15", a 16-bit fixed-point build for MCUs without an FPU (docs/q15.md).

* the scene validator: q15 with its own tiers, default max_error 5e-5, its refusals;
* the range analysis: the data the tier writes equals the bounds recomputed here from its tables at
  every code, and they fit the C types; the host build under ASan + UBSan runs every code and every
  inverse input without a report;
* every one of the 65,536 codes on the host against the mpmath reference: the stage, the status, the
  stated errors (normalized and in LSB) hold, within max_error; the C equals the tier's integer
  emulation bit for bit;
* no float: the host object compiles with -mgeneral-regs-only, the AVR object calls no float routine;
  the header is C and C++ clean (g++ and avr-g++);
* every code and every inverse input on the AVR in simavr, bit for bit the host's; the cycle targets
  (dl + ddl_dp <= 400, all six fields <= 1,200 worst case) asserted from simavr's exact counts, and
  equal to the figures docs/q15.md states;
* all of it on a float scene the project has never seen (UNSEEN_FLOAT), built with real = "q15".

AVR tests fail (not skip) without avr-gcc, avr-libc or simavr.
"""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.check import accuracy
from mpam_codegen.check import cost as cost_model
from mpam_codegen.pipeline import actuator as pa
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import EffectorScene, Scene, SceneError, contract, load
from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.targets.avr import q15 as avr_q15
from mpam_codegen.targets.host import q15 as host_q15
from mpam_codegen.tiers import q15 as Q
from mpam_codegen.tiers.q15 import CODES, INT16_MAX, INT32_MAX

REPO = Path(__file__).resolve().parents[1]
GEN = REPO / "generated"
DOC = REPO / "docs" / "q15.md"
ALL = ["dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"]
TARGET_DL_DDL = 400
TARGET_ALL = 1_200
MAX_ERROR = 5e-5

#: A float scene the project has never seen (not shipped, not in any other test).
UNSEEN_FLOAT = {
    "name": "unseen_q",
    "actuator": {"E": 1.2e6, "nu": 0.48, "r_i": 0.28e-3, "r_b": 0.62e-3, "gap": 0.018e-3, "alpha_deg": 33.0,
                 "l0": 52e-3},
    "range": {"p_min": 0.0, "p_max": 700e3},
    "outputs": {"fields": ALL, "inverse": True},
    "target": {"real": "float", "tier": "auto", "max_error": 2e-6},
}


def _q15(sc: Scene, **outputs) -> Scene:
    out = sc.changed("target", real="q15", max_error=MAX_ERROR)
    return out.changed("outputs", **outputs) if outputs else out


def unseen() -> Scene:
    return _q15(Scene.from_dict(UNSEEN_FLOAT, source="unseen_q.toml"))


def _need_avr() -> None:
    try:
        verify_avr.check_toolchain()
        return
    except verify_avr.AvrToolchainMissing as exc:
        msg = str(exc)
    pytest.fail(msg, pytrace=False)


# ---------------------------------------------------------------------------- the spec

def _data(**target) -> dict:
    d = load("mpam60").to_dict()
    d["target"] = target
    return d


def test_q15_scene_defaults():
    sc = Scene.from_dict(_data(real="q15"))
    assert (sc.target.mcu, sc.target.max_error, sc.target.tier) == ("atmega2560", 5e-5, "auto")
    assert Scene.from_dict(_data(real="q15", mcu="host")).target.mcu == "host"
    assert Scene.from_dict(_data(real="q15", tier="q15:7")).target.tier == "q15:7"
    assert load("mpam60_q15").target.real == "q15"


@pytest.mark.parametrize("target, match", [
    ({"real": "q15", "tier": "newton"}, r"tier = 'newton' is not a tier of real = 'q15'"),
    ({"real": "q15", "tier": "surrogate"}, r"is not a tier of real = 'q15'"),
    ({"real": "float", "tier": "q15"}, r"tier = 'q15' is not a tier of real = 'float'"),
    ({"real": "double", "tier": "q15:8"}, r"is not a tier of real = 'double'"),
    ({"real": "q15", "tier": "q15:2"}, r"must be one of"),
    ({"real": "q15", "tier": "q15:11"}, r"must be one of"),
    ({"real": "q15", "max_error": 1e-5}, r"max_error = 1e-05 must be at least 2e-05"),
])
def test_q15_refusals(target, match):
    with pytest.raises(SceneError, match=match):
        Scene.from_dict(_data(**target), source="x.toml")


def test_an_end_effector_has_no_q15_build():
    d = load("eff3").to_dict()
    d["target"]["real"] = "q15"
    d["target"]["max_error"] = 5e-5
    with pytest.raises(SceneError, match="real = 'q15'.* is for single actuators"):
        EffectorScene.from_dict(d, source="e.toml")


def test_auto_never_changes_the_real_type():
    """auto considers q15 builds for a q15 scene only: a float scene keeps its float API."""
    f = load("mpam60")
    m = Model(f)
    assert not any(c.startswith("q15") for c in pa._candidates(f, m))
    q = _q15(f)
    assert all(c.startswith("q15") for c in pa._candidates(q, m)) and "q15" in pa._candidates(q, m)


# ---------------------------------------------------------------------------- builds

@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    """name -> (scene, gen dir, model): the committed mpam60_q15, and the unseen scene built fresh (auto)."""
    out = {"mpam60_q15": (load("mpam60_q15"), GEN)}
    root = tmp_path_factory.mktemp("q15")
    for sc in (unseen(), _q15(load("mpam60"), fields=["dl", "ddl_dp"], inverse=False).changed(name="m60q_dl"),
               _q15(Scene.from_dict(UNSEEN_FLOAT), fields=["dl", "ddl_dp"], inverse=False).changed(name="unseen_q_dl")):
        pa.build_scene(sc, root / sc.name, log=lambda s: None)
        out[sc.name] = (sc, root / sc.name)
    return {k: (sc, d, Model(sc)) for k, (sc, d) in out.items()}


@pytest.fixture(scope="module")
def host_runs(builds, tmp_path_factory):
    """name -> (forward at every code, inverse at every raw dl 16 beyond each reachable end): host."""
    out = {}
    for name, (sc, d, _) in builds.items():
        exe = host_q15.build_harness_q15(name, d, tmp_path_factory.mktemp(f"h_{name}"))
        fwd = host_q15.run_all_codes(exe, sc.outputs.fields)
        inv = None
        if sc.outputs.inverse:
            q = contract.read_manifest(d, name)["q15"]
            inv = host_q15.run_inverse_range(exe, max(-32768, q["dl_min_raw"] - 16), min(32767, q["dl_max_raw"] + 16))
        out[name] = (fwd, inv)
    return out


@pytest.fixture(scope="module")
def avr_runs(builds, tmp_path_factory):
    """name -> (forward, inverse) in simavr: every code, every raw dl of the host's inverse run."""
    _need_avr()
    out = {}
    for name, (sc, d, _) in builds.items():
        inv = None
        if sc.outputs.inverse:
            q = contract.read_manifest(d, name)["q15"]
            inv = (max(-32768, q["dl_min_raw"] - 16), min(32767, q["dl_max_raw"] + 16))
        f, i, run = avr_q15.run_codes(name, d, tmp_path_factory.mktemp(f"avr_{name}"), inverse=inv)
        out[name] = (f, i)
    return out


def _tier(builds, name):
    sc, d, model = builds[name]
    m = contract.read_manifest(d, name)
    return pa.make_tier(sc, model, m["tier"])


# ---------------------------------------------------------------------------- range analysis

@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q"])
def test_range_analysis_holds_at_every_code(builds, name):
    """The manifest's bounds are the bounds of every intermediate at every code, recomputed here."""
    sc, d, _ = builds[name]
    tier = _tier(builds, name)
    segs = contract.read_manifest(d, name)["q15"]["segments"]
    assert [(s["stage"], s["lo"], s["hi"], s["shift"]) for s in segs] == \
        [(s.stage, s.lo, s.hi, s.shift) for s in tier.segments]
    assert segs[0]["lo"] == 0 and segs[-1]["hi"] == CODES - 1
    assert all(a["hi"] + 1 == b["lo"] for a, b in zip(segs, segs[1:]))
    for seg, m in zip(tier.segments, segs):
        codes = np.arange(seg.lo, seg.hi + 1, dtype=np.int64)
        for k in sc.outputs.fields:
            T = np.asarray(seg.table(k), np.int64)
            r = m["ranges"][k]
            assert np.all(np.abs(T) <= INT16_MAX), (name, k)
            if len(T) == 1:
                assert r["knot_min"] == r["knot_max"] == T[0]
                continue
            u = codes - seg.lo
            i, f = u >> seg.shift, u & ((1 << seg.shift) - 1)
            assert i.max() + 1 == len(T) - 1 or i.max() + 1 < len(T)  # every read inside the table
            a, b = T[i], T[i + 1]
            diff = b - a
            prod = diff * f + (1 << (seg.shift - 1))
            y = a + (prod >> seg.shift)
            assert np.abs(diff).max() == r["diff_max"] <= INT16_MAX, (name, k)  # int16 and the AVR's 16-bit int
            assert np.abs(prod).max() == r["prod_max"] <= INT32_MAX, (name, k)
            assert (y.min(), y.max()) == (r["out_min"], r["out_max"]), (name, k)
            assert np.all((y >= np.minimum(a, b)) & (y <= np.maximum(a, b))), (name, k)
            assert -INT16_MAX <= r["knot_min"] <= y.min() <= y.max() <= r["knot_max"] <= INT16_MAX


def test_range_analysis_refuses_an_overflow():
    """check_ranges is not vacuous: a table that would overflow int16 in the difference is refused."""
    sc = load("mpam60_q15")
    tier = Q.q15_tier(sc, Model(sc))
    seg = tier.segments[-1]
    tables = dict(seg.tables)
    t = list(tables["dl"])
    t[3], t[4] = -32000, 32000
    tables["dl"] = tuple(t)
    bad = Q.Q15Segment(seg.stage, seg.lo, seg.hi, seg.shift, tuple(tables.items()))
    bad = Q.Q15Segment(seg.stage, seg.lo, seg.hi, seg.shift, bad.tables,
                       tuple((k, Q.segment_ranges(bad, k)) for k, _ in bad.tables))
    tier.segments = tier.segments[:-1] + (bad,)
    with pytest.raises(ValueError, match="overflows int16"):
        Q.check_ranges(tier)


@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q"])
def test_sanitized_host_build_runs_every_input(builds, name, tmp_path):
    """ASan + UBSan (every signed overflow, shift and out-of-bounds read an error) at every code and
    every raw dl of the int16 range."""
    sc, d, _ = builds[name]
    exe = host_q15.build_harness_q15(name, d, tmp_path, sanitize=True)
    fwd = host_q15.run_all_codes(exe, sc.outputs.fields)
    assert len(fwd["stage"]) == CODES
    inv = host_q15.run_inverse_range(exe, -32768, 32767)
    assert set(inv["status"]) <= {contract.OK, contract.UNREACHABLE}


# ---------------------------------------------------------------------------- accuracy on the host

@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q", "m60q_dl", "unseen_q_dl"])
def test_every_code_against_the_reference(builds, host_runs, name):
    sc, d, model = builds[name]
    fwd, _ = host_runs[name]
    m = contract.read_manifest(d, name)
    ref = accuracy.q15_reference(sc, model)
    assert np.array_equal(fwd["stage"], ref["stage"]), "stage differs from the reference"
    assert np.all(fwd["status"] == contract.OK), "a q15 forward call returns OK for every code"
    assert np.all(np.abs(np.column_stack([fwd[k] for k in sc.outputs.fields])) <= INT16_MAX)
    norm, lsb = accuracy.q15_errors(fwd, ref, m["q15"]["scales"], sc.outputs.fields)
    print(f"\n{name}: " + ", ".join(f"{k} {norm[k]:.2e} ({lsb[k]:.2f} LSB)" for k in sc.outputs.fields))
    for k in sc.outputs.fields:
        assert norm[k] <= MAX_ERROR, (k, norm[k])
        # the stated figures are the measured ones, rounded up to two digits
        assert m["errors"][k] >= norm[k] and m["errors"][k] <= norm[k] * 1.11, (k, m["errors"][k], norm[k])
        assert m["q15"]["errors_lsb"][k] >= lsb[k] and m["q15"]["errors_lsb"][k] <= lsb[k] + 0.011
        # the budget line: max_error in LSB of the field
        s, top = m["q15"]["scales"][k], float(np.max(np.abs(ref[k])))
        assert abs(m["q15"]["budget_lsb"][k] - MAX_ERROR * top / s) <= 0.006
        assert lsb[k] <= m["q15"]["budget_lsb"][k]
    h = (d / f"{name}.h").read_text()
    for k in sc.outputs.fields:
        e, b = re.escape(f"{m['errors'][k]:.1e}"), f"{m['q15']['errors_lsb'][k]:.2f}"
        assert re.search(rf"^ \*\s+{k}\s+{e}\s+{b} LSB$", h, flags=re.M), k


@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q", "m60q_dl"])
def test_c_is_the_emulation_bit_for_bit(builds, host_runs, name):
    sc, d, _ = builds[name]
    fwd, inv = host_runs[name]
    tier = _tier(builds, name)
    em = Q.emulate(tier)
    for k in sc.outputs.fields:
        assert np.array_equal(fwd[k], em[k]), k
    assert np.array_equal(fwd["stage"], em["stage"])
    if inv is not None:
        st, code = Q.emulate_inverse(tier, Q.inverse_data(tier), inv["dl"])
        assert np.array_equal(inv["status"], st) and np.array_equal(inv["code"], code)


@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q"])
def test_inverse_returns_the_nearest_code(builds, host_runs, name):
    """For every raw dl: UNREACHABLE outside [DL_MIN_RAW, DL_MAX_RAW] with the nearest end's lowest code;
    inside, OK and a code of the stage whose dl range holds it, nearest to it among that stage's codes."""
    sc, d, _ = builds[name]
    fwd, inv = host_runs[name]
    q = contract.read_manifest(d, name)["q15"]
    D = fwd["dl"]
    lo, hi = int(D.min()), int(D.max())
    assert (q["dl_min_raw"], q["dl_max_raw"]) == (lo, hi)
    for x, st, c in zip(inv["dl"], inv["status"], inv["code"]):
        if x < lo or x > hi:
            assert st == contract.UNREACHABLE and c == int(np.argmax(D == (lo if x < lo else hi)))
            continue
        assert st == contract.OK
        seg = next(s for s in q["segments"] if s["lo"] <= c <= s["hi"])
        y = D[seg["lo"]:seg["hi"] + 1]
        assert abs(int(D[c]) - int(x)) == int(np.min(np.abs(y - x))), (x, c)


# ---------------------------------------------------------------------------- no float, C and C++

def _strict_c(name, d, out, *extra):
    return subprocess.run(["gcc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Werror", *extra,
                           f"-I{d}", "-c", str(d / f"{name}.c"), "-o", str(out)], capture_output=True, text=True)


@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q"])
def test_no_float_in_the_q15_code(builds, name, tmp_path):
    sc, d, _ = builds[name]
    # x86-64: -mgeneral-regs-only refuses any floating-point operation
    r = _strict_c(name, d, tmp_path / "g.o", "-mgeneral-regs-only")
    assert r.returncode == 0, r.stderr
    src = (d / f"{name}.c").read_text()
    assert not re.search(r"\b(float|double)\b", src), "a float type in the q15 source"
    _need_avr()
    obj = tmp_path / "a.o"
    r = subprocess.run(["avr-gcc", *verify_avr.TARGET.flags(), f"-I{d}", "-c", str(d / f"{name}.c"), "-o", str(obj)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    undef = subprocess.run(["avr-nm", "-u", str(obj)], capture_output=True, text=True, check=True).stdout.split()
    dis = subprocess.run(["avr-objdump", "-dr", str(obj)], capture_output=True, text=True, check=True).stdout
    floats = [s for s in undef if re.search(r"sf[0-9]?$|sf\d|^__fix|^__float", s)]
    assert not floats and "__mulsf3" not in dis and "__addsf3" not in dis and "__divsf3" not in dis, floats
    assert any("mulhisi3" in s for s in undef), f"expected the int16 x int16 -> int32 product, got {undef}"


CPP = """#include "{name}.h"
#include <cstdio>
int main() {{
    {name}_state s;
    uint16_t c = 0;
    int st = {name}_forward(40000u, &s);
    int si = {name}_inverse(s.dl, &c);
    std::printf("%d %d %d %u\\n", st, si, (int)s.dl, (unsigned)c);
    return st;
}}
"""


@pytest.mark.parametrize("name", ["mpam60_q15"])
def test_header_is_c_and_cpp_clean(builds, name, tmp_path):
    sc, d, _ = builds[name]
    cpp = tmp_path / "t.cpp"
    cpp.write_text(CPP.format(name=name))
    obj = tmp_path / "m.o"
    assert _strict_c(name, d, obj).returncode == 0
    exe = tmp_path / "t"
    r = subprocess.run(["g++", "-std=c++11", "-Wall", "-Wextra", "-Wpedantic", "-Werror", f"-I{d}", str(cpp),
                        str(obj), "-o", str(exe)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    fwd = Q.emulate(_tier(builds, name), [40000])
    assert out[0] == "0" and out[1] == "0" and int(out[2]) == fwd["dl"][0]
    assert abs(int(out[3]) - 40000) < 8  # the inverse of the forward's dl lands next to the code
    if shutil.which("avr-g++"):
        r = subprocess.run(["avr-g++", "-mmcu=atmega2560", "-Os", "-std=c++11", "-Wall", "-Wextra", "-Werror",
                            f"-I{d}", "-fsyntax-only", "-x", "c++", "-"], input=f'#include "{name}.h"\n',
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr


# ---------------------------------------------------------------------------- the AVR, exhaustively

@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q", "m60q_dl", "unseen_q_dl"])
def test_avr_every_code_bit_for_bit(builds, host_runs, avr_runs, name):
    sc, _, _ = builds[name]
    hf, hi = host_runs[name]
    af, ai = avr_runs[name]
    for k in ("status", "stage", *sc.outputs.fields):
        assert np.array_equal(af[k], hf[k]), k
    if hi is not None:
        assert np.array_equal(ai["dl"], hi["dl"])
        assert np.array_equal(ai["status"], hi["status"]) and np.array_equal(ai["code"], hi["code"])


def _doc_cycles() -> dict:
    """docs/q15.md's measured table: scene -> (fields, stage 0, stage 1, inverse)."""
    rows = {}
    for m in re.finditer(r"^\| `(\w+)` \| ([\w, +]+) \| [^|]+ \| ([\d,]+) \| ([\d,]+) \| ([\d,—-]+) \|", DOC.read_text(),
                         flags=re.M):
        n = lambda s: None if s.strip() in ("—", "-") else int(s.replace(",", ""))  # noqa: E731
        rows[m.group(1)] = (m.group(2), n(m.group(3)), n(m.group(4)), n(m.group(5)))
    return rows


@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q", "m60q_dl", "unseen_q_dl"])
def test_avr_cycle_targets(builds, avr_runs, name):
    """simavr's exact worst cases: <= 400 for dl + ddl_dp, <= 1,200 for all six fields; docs/q15.md states
    exactly these figures."""
    sc, d, _ = builds[name]
    f, i = avr_runs[name]
    worst = {s: int(f["cycles"][f["stage"] == s].max()) for s in (0, 1) if (f["stage"] == s).any()}
    inv = int(i["cycles"][i["status"] == contract.OK].max()) if i is not None else None
    print(f"\n{name}: worst forward cycles {worst}, inverse {inv}")
    target = TARGET_ALL if len(sc.outputs.fields) == 6 else TARGET_DL_DDL
    assert max(worst.values()) <= target
    row = _doc_cycles().get(name)
    assert row is not None, f"docs/q15.md has no row for {name}"
    assert (row[1], row[2], row[3]) == (worst.get(0), worst.get(1), inv), f"docs/q15.md states {row}"


@pytest.mark.parametrize("name", ["mpam60_q15", "unseen_q", "m60q_dl", "unseen_q_dl"])
def test_cost_model_within_15_percent_of_simavr(builds, avr_runs, name):
    """The static estimate auto ranks q15 builds by, per stage and for the inverse, against simavr."""
    sc, _, model = builds[name]
    tier = _tier(builds, name)
    est = cost_model.estimate_forward(sc, model, tier)
    f, i = avr_runs[name]
    for st, e in est.stages.items():
        meas = int(f["cycles"][f["stage"] == int(st[1])].max())
        assert abs(e - meas) <= 0.15 * meas, (st, e, meas)
    if i is not None:
        meas = int(i["cycles"][i["status"] == contract.OK].max())
        assert abs(est.inverse - meas) <= 0.15 * meas, (est.inverse, meas)
