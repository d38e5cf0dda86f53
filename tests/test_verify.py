"""Issue 10: every float, not a grid (docs/verify.md).

* ``python -m mpam_codegen verify --scene S --exhaustive`` passes on every shipped scene and on two
  float scenes nobody has seen (built here with tier = "auto"): for a float actuator every float of
  the range through the emitted C against a double newton build, each field's error within the
  header's figure, dl and beta following the reference's direction and p(dl) monotone over every
  pair of consecutive floats, the round trip OK for every float, DL_MIN/DL_MAX the forward's own
  extremes; for the end-effector 10 million random triples within its header's figures; and for
  every scene the statuses and finiteness under -O0 ... -ffast-math and ASan + UBSan.  The runs
  are background jobs (tests/c_helpers.py), after the fresh build of test_c_generated.py, whose
  exhaustive sweeps of the same code they find in the cache.
* The surrogate's pieces meet at every knot in the emitted arithmetic (the tables read back from
  the generated C, evaluated as the C evaluates them), and the emitted code neither jumps nor turns
  at P_C.
* The checkers find what they look for: a table entry nudged by a few ulp is a monotonicity
  violation and an error above the header's figure; a wrapper that tests NaN with ``x == x`` is
  caught under -ffast-math.
"""
from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

import c_helpers as H
from mpam_codegen.check import contract as contract_check
from mpam_codegen.check import exhaustive
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import contract, load, shipped
from mpam_codegen.targets import host as vh

F32 = np.float32
ACTUATORS = H.shipped_actuators()


@pytest.fixture(scope="session", autouse=True)
def _c_session(request, tmp_path_factory):
    request.addfinalizer(H.stop_jobs)
    H.start_session(request.session, tmp_path_factory)


def _rows(out: str) -> dict[str, tuple[str, str]]:
    """check -> (ok, found) from verify's table."""
    rows = {}
    for line in out.splitlines():
        m = re.match(r"^  (\S.*?)\s{2,}(yes|NO)\s{2}(.*)$", line)
        if m:
            rows[m.group(1)] = (m.group(2), m.group(3))
    return rows


def _fields(out: str) -> dict[str, tuple[float, float, bool]]:
    """field -> (swept error, header figure, bound holds) from verify's table."""
    out_ = {}
    for line in out.splitlines():
        m = re.match(r"^  (\w+)\s+([-+0-9.e]+)\s+([-+0-9.e]+)\s+([-+0-9.e]+)\s+(yes|NO)$", line)
        if m:
            out_[m.group(1)] = (float(m.group(2)), float(m.group(4)), m.group(5) == "yes")
    return out_


def _check_report(name: str, out: str, actuator: bool) -> None:
    assert re.search(r"^  PASS: (\d+) of \1 checks hold", out, flags=re.M), out
    fields = _fields(out)
    assert fields and all(ok and e <= st for e, st, ok in fields.values()), fields
    rows = _rows(out)
    assert all(ok == "yes" for ok, _ in rows.values()), rows
    flags = [r for r in rows if r.startswith("statuses, finite outputs: gcc")]
    assert any("-ffast-math" in r for r in flags) and any("-O0" in r for r in flags) and len(flags) == len(
        contract_check.FLAG_SETS)
    assert any(r.startswith("ASan + UBSan") for r in rows)
    if actuator:
        assert "exhaustive: every float in [" in out, out
        assert rows["dl follows the reference's direction (consecutive floats)"][1] == "0 violations"
        p_dl = [r for r in rows if r.startswith("p(dl) monotone")]
        assert p_dl == ["p(dl) monotone, status OK (every float in [DL_MIN, DL_MAX])"], p_dl
        assert rows[p_dl[0]][1].startswith("0 violations, 0 not OK, 0 non-finite")
        assert rows["DL_MIN, DL_MAX are the forward's own extremes"][0] == "yes"
        assert rows["round trip inverse(forward(p).dl): OK, within max_error of dl"][1].startswith("0 not OK")
    else:
        assert "10,000,000 random pressure triples" in out, out


@pytest.mark.parametrize("name", shipped())
def test_shipped_scene_passes_verify(name):
    r = H.job(f"verify_{name}").result(timeout=5400)
    if load(name).target.real == "q15":  # checked at every code by its build and tests/test_q15.py
        assert r.returncode == 2 and "tests/test_q15.py" in r.stderr and "\n" not in r.stderr.strip(), r.stderr
        return
    assert r.returncode == 0, f"verify {name} failed:\n{r.stdout}\n{r.stderr[-3000:]}"
    print(f"\n{r.stdout}")
    _check_report(name, r.stdout, name in ACTUATORS)
    if name in ("mpam60", "mpam70"):  # the shipped scenes have beta: checked too
        assert _rows(r.stdout)["beta follows the reference's direction (consecutive floats)"][1] == "0 violations"


@pytest.mark.parametrize("name", sorted(H.UNSEEN10))
def test_unseen_scene_passes_verify(name):
    b = H.job(f"build_{name}").result(timeout=5400)
    assert b.returncode == 0, f"build {name} failed:\n{b.stderr[-3000:]}"
    r = H.job(f"verify_{name}").result(timeout=5400)
    assert r.returncode == 0, f"verify {name} failed:\n{r.stdout}\n{r.stderr[-3000:]}"
    print(f"\n{r.stdout}")
    _check_report(name, r.stdout, True)
    assert "auto chose surrogate" in b.stderr or "auto chose newton" in b.stderr, b.stderr[-2000:]


# --------------------------------------------------------------------------- the headers
@pytest.mark.parametrize("name", ACTUATORS)
def test_header_figure_is_an_exhaustive_bound(name):
    """Each stated error says how it was obtained; the count of floats is that of [p_min, p_max]."""
    h = (H.GENERATED / f"{name}.h").read_text()
    flat = re.sub(r"\s*\n \*\s*", " ", h)
    sc = load(name)
    n = exhaustive.key(sc.range.p_max) - exhaustive.key(sc.range.p_min) + 1
    assert f"a bound over every float in [p_min, p_max]: the largest over all {n:,} of them" in flat
    assert "against a double newton build of the same actuator" in flat and "rounded up" in flat


def test_effector_header_says_grid_sample_and_margin():
    flat = re.sub(r"\s*\n \*\s*", " ", (H.GENERATED / "eff3.h").read_text())
    assert re.search(r"the larger of a grid of [\d,]+ pressure triples against the mpmath reference and "
                     r"[\d,]+ random triples against a double build of this end-effector .* times a margin of 2 "
                     r"\(docs/verify\.md\)", flat), flat[:3000]


# --------------------------------------------------------------------------- knots and P_C
_TABLE = re.compile(r"static const (\w+) (\w+)_sur_(\w+)\[(\d+)\]\[(\d+)\]\s*\w*\s*=\s*\{(.*?)\n\};", re.S)
_EVAL = re.compile(r"\(p - ([-+0-9.e]+)f?\) \* ([-+0-9.e]+)f?;")


def _tables(source: str) -> list[tuple[str, np.ndarray, float, float]]:
    """(field, coefficients (K, n+1), a, scale) of every surrogate table of a generated C file."""
    out = []
    evals = _EVAL.findall(source)
    for (_, _, fld, K, n1, body), (a, scale) in zip(_TABLE.findall(source), evals):
        rows = [[float(x.rstrip("f")) for x in r.split(",")] for r in re.findall(r"\{([^{}]*)\}", body)]
        c = np.array(rows)
        assert c.shape == (int(K), int(n1)), (fld, c.shape)
        out.append((fld, c, float(a), float(scale)))
    return out


def _horner(row, u, ft=F32):
    v = ft(row[-1])
    for c in reversed(row[:-1]):
        v = ft(ft(v * ft(u)) + ft(c))
    return v


@pytest.mark.parametrize("name", ACTUATORS)
def test_surrogate_pieces_meet_at_every_knot(name):
    """Each piece ends, in the emitted float arithmetic, exactly on the next piece's first value."""
    src = (H.GENERATED / f"{name}.c").read_text()
    tabs = _tables(src)
    assert tabs, f"generated/{name}.c has no surrogate tables (is it still the surrogate tier?)"
    worst = {}
    for fld, c, _, _ in tabs:
        jumps = []
        for j in range(len(c) - 1):
            end = _horner(c[j], 1.0)
            start = F32(c[j + 1][0])
            jumps.append(abs(float(end) - float(start)) / float(np.spacing(abs(start))))
        worst[fld] = max(jumps)
    print(f"\n{name}: largest jump at a knot, in ulp: {worst}")
    assert all(w <= 1.0 for w in worst.values()), worst


@pytest.mark.parametrize("name", ACTUATORS)
def test_no_jump_and_no_turn_at_the_contact_pressure(name, tmp_path):
    """Across P_C (the last float below it, P_C itself) every field moves as the reference does, within one
    ulp (value fields; the derivatives jump there physically, by the reference's jump), and dl, beta in
    the reference's direction."""
    sc = load(name)
    m = Model(sc)
    pc = float(H.header_macro((H.GENERATED / f"{name}.h").read_text(), f"{name.upper()}_P_C"))
    below = float(np.nextafter(F32(pc), F32(0)))
    exe = vh.build_harness(name, H.GENERATED, tmp_path)
    y = vh.as_arrays(vh.run_forward(exe, [below, pc]))
    assert list(y["stage"]) == [0, 1]
    ref = H.reference_at(sc, np.array([below, pc]))
    for f in sc.outputs.fields:
        step, rstep = float(y[f][1] - y[f][0]), float(ref[f][1] - ref[f][0])
        ulp = float(np.spacing(F32(max(abs(y[f][0]), abs(y[f][1])))))
        allowed = 1.0 if f in ("dl", "beta", "dr", "p_o") else 2.0  # stage 0's derivative has its own rounding
        assert abs(step - rstep) <= allowed * ulp, (f, step, rstep, ulp)
        if f in ("dl", "beta") and step != 0:
            assert np.sign(step) == np.sign(rstep), (f, step, rstep)
    assert m.const.P_c <= pc


# --------------------------------------------------------------------------- the checkers are not vacuous
def test_sweep_finds_a_nudged_table_entry(tmp_path):
    """Raise the first value of one dl piece by 1e-8 m: the sweep reports the turn and an error above the header's."""
    gen = tmp_path / "gen"
    gen.mkdir()
    for suffix in (".h", ".c", ".json"):
        shutil.copy(H.GENERATED / f"mpam60{suffix}", gen / f"mpam60{suffix}")
    src = (gen / "mpam60.c").read_text()
    m = re.search(r"static const mpam60_real mpam60_sur_dl\[\d+\]\[\d+\][^=]*=\s*\{\s*\{[^}]*\},\s*\{([^,]+),", src)
    assert m, "no dl table in generated/mpam60.c"
    lit = m.group(1).strip()
    old = float(lit.rstrip("f"))
    assert old < 0
    new = float(F32(old + 1e-8))  # dl falls in contact: a rise at the knot, 1e-8 m (the header's figure: 4.5e-9 m)
    src = src[:m.start(1)] + f"{new!r}f" + src[m.end(1):]
    (gen / "mpam60.c").write_text(src)
    sc = load("mpam60")
    res = exhaustive.sweep(sc, Model(sc), gen, tmp_path / "work", stride=1, stride0=997, use_cache=False,
                           log=lambda s: None)
    stated = contract.read_manifest(H.GENERATED, "mpam60")["errors"]
    assert res.mono["dl"][0] >= 1, res.mono
    assert res.bound("dl") > stated["dl"], (res.errors["dl"], stated["dl"])
    assert exhaustive.problems(res, sc, (gen / "mpam60.h").read_text())


_TOY_H = """\
#ifndef TOY_H
#define TOY_H
typedef float toy_real;
typedef struct { toy_real dl; unsigned char stage; } toy_state;
#define TOY_OK 0
#define TOY_BELOW_RANGE 1
#define TOY_ABOVE_RANGE 2
#define TOY_NOT_FINITE 3
#define TOY_UNREACHABLE 4
#define TOY_P_MIN 0.0f
#define TOY_P_MAX 1000.0f
#define TOY_P_C 500.0f
#define TOY_FIELD_LIST MPAM_FIELD(dl)
#define TOY_NFIELDS 1
#define TOY_HAS_INVERSE 0
int toy_forward(toy_real p_i, toy_state *out);
#endif
"""
#: the pre-issue-10 wrapper: NaN found by x == x, the range by float comparisons
_TOY_C = """\
#include "toy.h"
#include <float.h>
static int toy_is_finite(toy_real x) { return x == x && x <= FLT_MAX && x >= -FLT_MAX; }
int toy_forward(toy_real p_i, toy_state *out)
{
    toy_real p = p_i;
    int status = TOY_OK;
    if (!(p >= TOY_P_MIN && p <= TOY_P_MAX)) {
        if (!toy_is_finite(p)) { p = TOY_P_MIN; status = TOY_NOT_FINITE; }
        else if (p < TOY_P_MIN) { p = TOY_P_MIN; status = TOY_BELOW_RANGE; }
        else { p = TOY_P_MAX; status = TOY_ABOVE_RANGE; }
    }
    out->dl = p * 1e-6f;
    out->stage = p >= TOY_P_C;
    return status;
}
"""


def test_contract_check_catches_a_float_comparison_wrapper(tmp_path):
    """-ffast-math lets gcc drop x == x: a NaN comes back OK with a NaN output, which the check reports."""
    (tmp_path / "toy.h").write_text(_TOY_H)
    (tmp_path / "toy.c").write_text(_TOY_C)
    res = {r.tag: r for r in contract_check.check_pair("toy", tmp_path, tmp_path / "w", log=lambda s: None)}
    assert res["O2"].ok and res["O0"].ok, (res["O2"].examples, res["O0"].examples)
    fm = res["fast_math"]
    assert not fm.ok and fm.status_wrong > 0, fm
    assert any("nan" in e for e in fm.examples), fm.examples
