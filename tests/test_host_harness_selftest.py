"""Self-test of the host C harness and its driver (mpam_codegen.targets.host).

Self-contained: hand-made toy scenes following docs/contract.md are written into
pytest's tmp dir; the real generator is not used.

Toy scenes ("toy_*"), contract-compliant, with constants exactly representable
in float (written as hex literals) so that C and numpy agree bit for bit:

    stage    = p >= P_C
    dl       = K_DL * p
    beta     = B0 + K_B * p
    dbeta_dp = K_B
    inverse: p = dl / K_DL, clamped to [P_MIN, P_MAX]

Probe scenes ("echo_*"), deliberately NOT contract-compliant: they copy the raw
input to the outputs (NaN included) so the test sees exactly which value
reached the C function, and leave the field `dr` unwritten.

A "bug" scene reads out of bounds for p > 1e30, overflows an int for p < -1e30
and hangs for p == -7.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mpam_codegen.spec import contract
from mpam_codegen.targets import host as vh
from mpam_codegen.targets import runner

pytestmark = pytest.mark.skipif(bool(vh.TARGET.missing_tools()),
                                reason="gcc is required (Debian: apt-get install gcc)")

P_MIN = 1.0e4
P_MAX = 6.0e5
P_C = 2.0e5
K_DL = -1e-8
B0 = 0.6
K_B = 1e-7


def _const(x: float, real: str) -> float:
    """The constant as the scene holds it (float: rounded to float32)."""
    return float(np.float32(x)) if real == "float" else float(x)


def _lit(x: float, real: str) -> str:
    """Exact C literal of _const(x, real)."""
    return _const(x, real).hex() + ("f" if real == "float" else "")


def _status_macros(up: str) -> str:
    """The status codes of the C contract, from the one table (spec/contract.py)."""
    return "\n".join(f"#define {up}_{k} {v}" for k, v in contract.STATUS.items())


def _header(name: str, real: str, fields: list[str], has_inverse: bool) -> str:
    up = name.upper()
    return f"""\
#ifndef {up}_H
#define {up}_H
typedef {real} {name}_real;
typedef struct {{
    {name}_real {", ".join(fields)};
    unsigned char stage;
}} {name}_state;

{_status_macros(up)}

#define {up}_P_MIN  {_lit(P_MIN, real)}
#define {up}_P_MAX  {_lit(P_MAX, real)}
#define {up}_FIELD_LIST {" ".join(f"MPAM_FIELD({f})" for f in fields)}
#define {up}_NFIELDS {len(fields)}
#define {up}_HAS_INVERSE {int(has_inverse)}

int {name}_forward({name}_real p_i, {name}_state *out);
#if {up}_HAS_INVERSE
int {name}_inverse({name}_real dl, {name}_real *p_i);
#endif
#endif
"""


TOY_FIELDS = ["dl", "beta", "dbeta_dp"]
ECHO_FIELDS = ["dl", "dr", "p_o"]
BUG_FIELDS = ["dl"]


def _toy_source(name: str, real: str, has_inverse: bool) -> str:
    up, R = name.upper(), f"{name}_real"
    src = f"""\
#include "{name}.h"
#include <math.h>

static const {R} K_DL = {_lit(K_DL, real)};
static const {R} B0 = {_lit(B0, real)};
static const {R} K_B = {_lit(K_B, real)};
static const {R} P_C = {_lit(P_C, real)};

static void eval({R} p, {name}_state *out)
{{
    out->stage = (unsigned char)(p >= P_C ? 1 : 0);
    out->dl = K_DL * p;
    out->beta = B0 + K_B * p;
    out->dbeta_dp = K_B;
}}

int {name}_forward({R} p_i, {name}_state *out)
{{
    if (!isfinite(p_i)) {{ eval({up}_P_MIN, out); return {up}_NOT_FINITE; }}
    if (p_i < {up}_P_MIN) {{ eval({up}_P_MIN, out); return {up}_BELOW_RANGE; }}
    if (p_i > {up}_P_MAX) {{ eval({up}_P_MAX, out); return {up}_ABOVE_RANGE; }}
    eval(p_i, out);
    return {up}_OK;
}}
"""
    if has_inverse:
        src += f"""
int {name}_inverse({R} dl, {R} *p_i)
{{
    {R} p;
    if (!isfinite(dl)) {{ *p_i = {up}_P_MIN; return {up}_NOT_FINITE; }}
    p = dl / K_DL;
    if (p < {up}_P_MIN) {{ *p_i = {up}_P_MIN; return {up}_BELOW_RANGE; }}
    if (p > {up}_P_MAX) {{ *p_i = {up}_P_MAX; return {up}_ABOVE_RANGE; }}
    *p_i = p;
    return {up}_OK;
}}
"""
    return src


def _echo_source(name: str, real: str) -> str:
    up, R = name.upper(), f"{name}_real"
    return f"""\
#include "{name}.h"
#include <math.h>

static int classify({R} x)
{{
    if (isnan(x)) return {up}_NOT_FINITE;
    if (isinf(x)) return x > 0 ? {up}_ABOVE_RANGE : {up}_BELOW_RANGE;
    return {up}_OK;
}}

int {name}_forward({R} p_i, {name}_state *out)
{{
    out->stage = (unsigned char)(signbit(p_i) ? 1 : 0);
    out->dl = p_i;
    out->p_o = -p_i;      /* dr deliberately left unwritten */
    return classify(p_i);
}}

int {name}_inverse({R} dl, {R} *p_i)
{{
    *p_i = dl;
    return classify(dl);
}}
"""


def _bug_source(name: str) -> str:
    up, R = name.upper(), f"{name}_real"
    return f"""\
#include "{name}.h"

#include <limits.h>

static const {R} tab[2] = {{1.0, 2.0}};

int {name}_forward({R} p_i, {name}_state *out)
{{
    const {R} *volatile q = tab;           /* opaque to UBSan object-size */
    volatile int idx = p_i > 1e30 ? 2 : 0;   /* 2: global-buffer-overflow (ASan) */
    volatile int big = INT_MAX, spin = 1;
    if (p_i == -7.0)
        while (spin) {{ }}                  /* hang */
    if (p_i < -1e30)
        big = big + 1;                      /* signed overflow (UBSan) */
    out->stage = 0;
    out->dl = q[idx] + (big == 0);
    return {up}_OK;
}}
"""


def _write(gen: Path, name: str, header: str, source: str, real: str, fields, inverse: bool) -> None:
    """A toy pair and the manifest a build would write beside it (the driver reads the fields from there)."""
    (gen / f"{name}.h").write_text(header)
    (gen / f"{name}.c").write_text(source)
    (gen / f"{name}.json").write_text(contract.manifest_text(
        {"manifest": contract.MANIFEST_VERSION, "kind": "actuator", "name": name, "real": real,
         "fields": list(fields), "inverse": inverse}))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    gen = tmp_path_factory.mktemp("gen")
    out = tmp_path_factory.mktemp("build")
    _write(gen, "toy_d", _header("toy_d", "double", TOY_FIELDS, True),
           _toy_source("toy_d", "double", True), "double", TOY_FIELDS, True)
    _write(gen, "toy_f", _header("toy_f", "float", TOY_FIELDS, False),
           _toy_source("toy_f", "float", False), "float", TOY_FIELDS, False)
    _write(gen, "echo_d", _header("echo_d", "double", ECHO_FIELDS, True),
           _echo_source("echo_d", "double"), "double", ECHO_FIELDS, True)
    _write(gen, "echo_f", _header("echo_f", "float", ECHO_FIELDS, True),
           _echo_source("echo_f", "float"), "float", ECHO_FIELDS, True)
    _write(gen, "bug", _header("bug", "double", BUG_FIELDS, False), _bug_source("bug"), "double", BUG_FIELDS, False)
    exes = {n: vh.build_harness(n, gen, out) for n in ("toy_d", "toy_f", "echo_d", "echo_f")}
    return gen, out, exes


# ---------------------------------------------------------------- reference
def _ref_forward(p: float, real: str) -> dict:
    if real == "float":
        f = np.float32
        x = f(p)
    else:
        f = np.float64
        x = f(p)
    pmin, pmax = f(_const(P_MIN, real)), f(_const(P_MAX, real))
    if not np.isfinite(x):
        status, x = contract.NOT_FINITE, pmin
    elif x < pmin:
        status, x = contract.BELOW_RANGE, pmin
    elif x > pmax:
        status, x = contract.ABOVE_RANGE, pmax
    else:
        status = contract.OK
    k_dl, b0, k_b = f(_const(K_DL, real)), f(_const(B0, real)), f(_const(K_B, real))
    return {
        "status": status,
        "stage": int(x >= f(_const(P_C, real))),
        "dl": float(k_dl * x),
        "beta": float(b0 + k_b * x),
        "dbeta_dp": float(k_b),
    }


def _ref_inverse(dl: float) -> dict:
    if not math.isfinite(dl):
        return {"status": contract.NOT_FINITE, "p_i": P_MIN}
    p = dl / K_DL
    if p < P_MIN:
        return {"status": contract.BELOW_RANGE, "p_i": P_MIN}
    if p > P_MAX:
        return {"status": contract.ABOVE_RANGE, "p_i": P_MAX}
    return {"status": contract.OK, "p_i": p}


def _pressures(n: int = 400) -> list[float]:
    rng = np.random.default_rng(1234)
    ps = list(rng.uniform(-1e5, 8e5, n))
    ps += [P_MIN, P_MAX, P_C, np.nextafter(P_C, 0), 0.0, -0.0, 1e-300, 5e-324,
           123456.78901234567, float.fromhex("0x1.86a0000000001p+16")]
    return [float(p) for p in ps]


def _same(a: float, b: float) -> bool:
    """Bitwise equality up to NaN payload (and sign of zero matters)."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


# ---------------------------------------------------------------- tests
def test_fields_come_from_the_manifest(scenes, tmp_path):
    """The driver takes a build's fields from its manifest and checks them against the harness's own."""
    gen, out, exes = scenes
    assert vh.harness_fields(exes["toy_d"]) == TOY_FIELDS
    g2 = tmp_path / "gen"
    g2.mkdir()
    # a manifest that disagrees with the compiled header is caught
    _write(g2, "toy_d", _header("toy_d", "double", TOY_FIELDS, True), _toy_source("toy_d", "double", True),
           "double", ["dl", "beta"], True)
    with pytest.raises(vh.HarnessError, match="differ"):
        vh.build_harness("toy_d", g2, tmp_path / "out")
    (g2 / "toy_d.json").unlink()
    with pytest.raises(contract.ManifestError, match="toy_d.json"):
        vh.build_harness("toy_d", g2, tmp_path / "out")

def test_info(scenes):
    _, _, exes = scenes
    d = vh.harness_info(exes["toy_d"])
    assert d == {"real_bytes": 8, "has_inverse": True, "p_min": P_MIN, "p_max": P_MAX,
                 "fields": TOY_FIELDS}
    f = vh.harness_info(exes["toy_f"])
    assert f["real_bytes"] == 4 and f["has_inverse"] is False and f["fields"] == TOY_FIELDS


@pytest.mark.parametrize("name,real", [("toy_d", "double"), ("toy_f", "float")])
def test_forward_exact(scenes, name, real):
    _, _, exes = scenes
    ps = _pressures() + [math.nan, math.inf, -math.inf]
    rows = vh.run_forward(exes[name], ps)
    assert len(rows) == len(ps)
    for p, row in zip(ps, rows):
        assert list(row) == ["status", "stage"] + TOY_FIELDS
        ref = _ref_forward(p, real)
        assert row == ref, (p, row, ref)
    arr = vh.as_arrays(rows)
    assert list(arr) == ["status", "stage"] + TOY_FIELDS
    assert arr["status"].dtype == np.int64 and arr["dl"].dtype == np.float64
    assert arr["dl"].shape == (len(ps),)
    assert set(arr["status"][-3:]) == {3}
    if real == "float":
        # every float field holds exactly a float32 value
        assert np.all(arr["beta"].astype(np.float32).astype(np.float64) == arr["beta"])


def test_inverse_exact_double(scenes):
    _, _, exes = scenes
    dls = [K_DL * p for p in _pressures()] + [1e-3, -1.0, math.nan, math.inf, -math.inf]
    rows = vh.run_inverse(exes["toy_d"], dls)
    for dl, row in zip(dls, rows):
        assert row == _ref_inverse(dl), (dl, row)
    assert [r["status"] for r in rows[-5:]] == [1, 2, 3, 3, 3]


def test_no_inverse(scenes):
    _, _, exes = scenes
    rows = vh.run_inverse(exes["toy_f"], [-1e-3, math.nan])
    assert [r["status"] for r in rows] == [vh.STATUS_NO_INVERSE] * 2
    assert all(math.isnan(r["p_i"]) for r in rows)
    assert list(vh.as_arrays(rows)) == ["status", "p_i"]


@pytest.mark.parametrize("name,real", [("echo_d", "double"), ("echo_f", "float")])
def test_values_reach_c_exactly(scenes, name, real):
    """NaN, +-inf, -0.0, subnormals, hex and 17-digit values arrive unchanged
    (up to the intended double -> float rounding for a float scene)."""
    _, _, exes = scenes
    xs = [math.nan, math.inf, -math.inf, -0.0, 0.0, 5e-324, 1e-310, 0.1,
          123456.78901234567, 3.4028235677973366e38, 1e39, -1e300,
          float.fromhex("0x1.fffffffffffffp+1023"), float.fromhex("0x1.000001p+0")]
    conv = (lambda x: float(np.float32(x))) if real == "float" else float
    with np.errstate(over="ignore"):
        expect = [conv(x) for x in xs]
        rows = vh.run_forward(exes[name], xs)
        inv = vh.run_inverse(exes[name], xs)
    for x, e, row, irow in zip(xs, expect, rows, inv):
        assert _same(row["dl"], e), (x, row)
        assert _same(row["p_o"], -e), (x, row)
        assert math.isnan(row["dr"]), "unwritten field must show up as NaN"
        assert row["stage"] == int(math.copysign(1.0, e) < 0)
        assert _same(irow["p_i"], e), (x, irow)
        want = 3 if math.isnan(e) else (2 if e == math.inf else 1 if e == -math.inf else 0)
        assert row["status"] == want and irow["status"] == want, (x, row, irow)


def test_raw_text_input(scenes, tmp_path):
    """The harness itself accepts any strtod syntax, from a file or stdin."""
    _, _, exes = scenes
    exe = exes["echo_d"]
    text = ("# comment\n\n  f   NaN \nf -INF\ni  0x1.8p+1\nf 1.0000000000000002\n"
            "f -0\nn\nt\n")
    f = tmp_path / "in.txt"
    f.write_text(text)
    res = runner.run([str(exe), str(f)], timeout=10)
    assert res.returncode == 0, res.stderr
    res2 = runner.run([str(exe)], input=text, timeout=10)
    assert res2.stdout == res.stdout
    lines = res.stdout.splitlines()
    assert lines[0].split()[:3] == ["f", "3", "0"] and lines[0].split()[3] in ("nan", "-nan")
    assert lines[1].split()[:4] == ["f", "1", "1", "-inf"]
    assert lines[2] == "i 0 3"
    assert lines[3].split()[3] == "1.0000000000000002"
    assert lines[4].split()[:4] == ["f", "0", "1", "-0"]
    assert lines[5] == "n dl dr p_o"
    assert lines[6] == "t 8 1 10000 600000"
    bad = runner.run([str(exe)], input="f 1\nf 1x\n", timeout=10)
    assert bad.returncode == 2 and "line 2" in bad.stderr


def test_sanitizer_build(scenes):
    gen, out, exes = scenes
    exe = vh.build_harness("toy_d", gen, out, sanitize=True)
    assert exe.name == "harness_toy_d_san" and exe != exes["toy_d"]
    ps = _pressures(50) + [math.nan, math.inf]
    assert vh.run_forward(exe, ps) == vh.run_forward(exes["toy_d"], ps)
    dls = [K_DL * p for p in ps]
    assert vh.run_inverse(exe, dls) == vh.run_inverse(exes["toy_d"], dls)
    # the sanitizer does catch a bug, and a hang is a timeout error
    bug = vh.build_harness("bug", gen, out, sanitize=True)
    assert vh.run_forward(bug, [1.0]) == [{"status": 0, "stage": 0, "dl": 1.0}]
    with pytest.raises(vh.HarnessError, match="AddressSanitizer: global-buffer-overflow"):
        vh.run_forward(bug, [1e31])
    with pytest.raises(vh.HarnessError, match="runtime error: signed integer overflow"):
        vh.run_forward(bug, [-1e31])
    with pytest.raises(vh.HarnessError, match="timeout"):
        vh.run_forward(bug, [-7.0], timeout=0.5)


def test_compile_error_is_reported(tmp_path):
    gen = tmp_path / "gen"
    gen.mkdir()
    # a float scene promoting to double: a -Wdouble-promotion warning, an error under -Werror
    src = _toy_source("warn", "float", True).replace(
        "    eval(p_i, out);", "    eval(p_i, out);\n    { double d = p_i * 2.0; (void)d; }")
    _write(gen, "warn", _header("warn", "float", TOY_FIELDS, True), src, "float", TOY_FIELDS, True)
    with pytest.raises(vh.HarnessError) as ei:
        vh.build_harness("warn", gen, tmp_path / "out")
    assert "double-promotion" in str(ei.value)
    with pytest.raises(vh.HarnessError, match="missing"):
        vh.build_harness("absent", gen, tmp_path / "out")
