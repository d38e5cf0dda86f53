"""Self-test of the AVR harness (mpam_codegen/targets/avr/harness.c) and its driver (mpam_codegen.targets.avr).

A hand-written toy float scene following docs/contract.md is written into tmp_path,
built for the ATmega2560, run in simavr, and compared with numpy float32 evaluation of
the same formulas.  A missing toolchain is a FAILURE (not a skip).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import c_helpers as H

from mpam_codegen.spec import contract
from mpam_codegen.targets import avr as va

TOY_H = """\
#ifndef TOY_H
#define TOY_H

typedef float toy_real;
typedef struct {
    toy_real dl, beta, dr, ddl_dp;
    unsigned char stage;
} toy_state;

%(status)s

#define TOY_P_MIN  0.0f
#define TOY_P_MAX  6.0e5f
#define TOY_FIELD_LIST MPAM_FIELD(dl) MPAM_FIELD(beta) \\
                       MPAM_FIELD(dr) MPAM_FIELD(ddl_dp)
#define TOY_NFIELDS 4
#define TOY_HAS_INVERSE 1

int toy_forward(toy_real p_i, toy_state *out);
int toy_inverse(toy_real dl, toy_real *p_i);

#endif
""" % {"status": "\n".join(f"#define TOY_{k} {v}" for k, v in contract.STATUS.items())}

TOY_C = """\
#include <math.h>
#include "toy.h"

static int toy_finite(toy_real x) { return (x - x) == 0.0f; }

static toy_real toy_dl_of(toy_real p) { return -1e-8f * p / (1.0f + 1e-6f * p); }

int toy_forward(toy_real p_i, toy_state *out)
{
    int st = TOY_OK;
    toy_real p = p_i, d;
    if (!toy_finite(p)) { p = TOY_P_MIN; st = TOY_NOT_FINITE; }
    else if (p < TOY_P_MIN) { p = TOY_P_MIN; st = TOY_BELOW_RANGE; }
    else if (p > TOY_P_MAX) { p = TOY_P_MAX; st = TOY_ABOVE_RANGE; }
    d = 1.0f + 1e-6f * p;
    out->beta = 0.6f + 1e-7f * p;
    out->dl = toy_dl_of(p);
    /* avr-libc: sinf is a macro for sin(double), hence the cast (-Wdouble-promotion) */
    out->dr = 0.01f * (toy_real)sinf(out->beta);
    out->ddl_dp = -1e-8f / (d * d);
    out->stage = (unsigned char)(p > 2.0e5f);
#ifdef TOY_HANG
    if (p_i < 0.0f) { for (;;) { } }
#endif
    return st;
}

int toy_inverse(toy_real dl, toy_real *p_i)
{
    toy_real dl_max_p = toy_dl_of(TOY_P_MAX);
    if (!toy_finite(dl)) { *p_i = TOY_P_MIN; return TOY_NOT_FINITE; }
    if (dl > 0.0f) { *p_i = TOY_P_MIN; return TOY_BELOW_RANGE; }
    if (dl < dl_max_p) { *p_i = TOY_P_MAX; return TOY_ABOVE_RANGE; }
    *p_i = -dl / (1e-8f + 1e-6f * dl);
    return TOY_OK;
}
"""

# A second scene whose model keeps a const table in RAM and one in flash, to check
# that model_footprint sees the difference.
TAB_H = TOY_H.replace("toy", "tab").replace("TOY", "TAB")
TAB_C = """\
#include <avr/pgmspace.h>
#include "tab.h"
static const float tab_ram[4] = {1.0f, 2.0f, 3.0f, 4.0f};
static const float tab_flash[4] PROGMEM = {1.5f, 2.5f, 3.5f, 4.5f};
int tab_forward(tab_real p_i, tab_state *out)
{
    unsigned char k = (unsigned char)((unsigned char)p_i & 3u);
    out->dl = p_i * tab_ram[k];
    out->beta = pgm_read_float(&tab_flash[k]);
    out->dr = 0.0f; out->ddl_dp = 0.0f; out->stage = 0;
    return TAB_OK;
}
int tab_inverse(tab_real dl, tab_real *p_i) { *p_i = dl; return TAB_OK; }
"""

F = np.float32
P_MIN, P_MAX = F(0.0), F(6.0e5)


require_toolchain = H.require_avr


#: what the build would record in each toy's manifest (the drivers read a build's facts from there)
TOY_FACTS = {"fields": ["dl", "beta", "dr", "ddl_dp"], "inverse": True, "real": "float"}


def _write(d, name, h, c, facts=TOY_FACTS):
    d.mkdir(parents=True, exist_ok=True)
    (d / f"{name}.h").write_text(h)
    (d / f"{name}.c").write_text(c)
    (d / f"{name}.json").write_text(contract.manifest_text(
        {"manifest": contract.MANIFEST_VERSION, "kind": "actuator", "name": name, **facts}))
    return d


def _ref_dl(p):
    return (F(-1e-8) * p) / (F(1.0) + F(1e-6) * p)


def ref_forward(p_in):
    p = F(p_in)
    if not np.isfinite(p):
        st, p = contract.NOT_FINITE, P_MIN
    elif p < P_MIN:
        st, p = contract.BELOW_RANGE, P_MIN
    elif p > P_MAX:
        st, p = contract.ABOVE_RANGE, P_MAX
    else:
        st = contract.OK
    d = F(1.0) + F(1e-6) * p
    beta = F(0.6) + F(1e-7) * p
    return st, int(p > F(2.0e5)), {
        "dl": _ref_dl(p),
        "beta": beta,
        "dr": F(0.01) * F(math.sin(float(beta))),
        "ddl_dp": F(-1e-8) / (d * d),
    }


def ref_inverse(dl_in):
    dl = F(dl_in)
    if not np.isfinite(dl):
        return contract.NOT_FINITE, P_MIN
    if dl > F(0):
        return contract.BELOW_RANGE, P_MIN
    if dl < _ref_dl(P_MAX):
        return contract.ABOVE_RANGE, P_MAX
    return contract.OK, -dl / (F(1e-8) + F(1e-6) * dl)


def ulps(a, b):
    """Distance in float32 ulps (sign-magnitude -> monotone integer line)."""
    def key(x):
        i = int(np.array(x, dtype=np.float32).view(np.int32))
        return i if i >= 0 else -(i & 0x7FFFFFFF)
    return abs(key(a) - key(b))


def _inputs():
    rng = np.random.default_rng(1234)
    fwd = np.concatenate([
        np.linspace(0.0, 6.0e5, 121, dtype=np.float32),
        rng.uniform(0.0, 6.0e5, 60).astype(np.float32),
        np.array([-1.0, -1e9, 6.0e5 + 1.0, 1e12, np.nan, np.inf, -np.inf, 2.0e5,
                  np.nextafter(F(2.0e5), F(1e6)), 1e-30], dtype=np.float32),
    ])
    dl_max = float(_ref_dl(P_MAX))
    inv = np.concatenate([
        np.linspace(dl_max, 0.0, 61, dtype=np.float32),
        rng.uniform(dl_max, 0.0, 30).astype(np.float32),
        np.array([1e-4, -1.0, np.nan, np.inf, -np.inf, -0.0, dl_max], dtype=np.float32),
    ])
    return fwd, inv


@pytest.fixture(scope="module")
def toy_build(tmp_path_factory):
    try:
        va.check_toolchain()
    except va.AvrToolchainMissing:
        return None          # each test then fails in require_toolchain()
    base = tmp_path_factory.mktemp("avr_toy")
    gen = _write(base / "gen", "toy", TOY_H, TOY_C)
    fwd, inv = _inputs()
    elf = va.build_firmware("toy", gen, base / "build", fwd, inv)
    return base, gen, fwd, inv, elf


def test_values_match_numpy(toy_build):
    require_toolchain()
    _, _, fwd, inv, elf = toy_build
    frows, irows = va.run_firmware(elf)
    assert len(frows) == len(fwd) and len(irows) == len(inv)
    worst = {k: 0 for k in ("dl", "beta", "dr", "ddl_dp", "p_i")}
    for p, row in zip(fwd, frows):
        st, stage, ref = ref_forward(p)
        assert set(row) == {"status", "stage", "dl", "beta", "dr", "ddl_dp", "cycles"}
        assert row["status"] == st, (p, row)
        assert row["stage"] == stage, (p, row)
        for k, v in ref.items():
            assert math.isfinite(row[k])
            worst[k] = max(worst[k], ulps(row[k], v))
    for dl, row in zip(inv, irows):
        st, ref = ref_inverse(dl)
        assert set(row) == {"status", "p_i", "cycles"}
        assert row["status"] == st, (dl, row)
        worst["p_i"] = max(worst["p_i"], ulps(row["p_i"], ref))
    # + - * / are IEEE single on avr-libc; sin comes from avr-libc's own libm.
    assert worst["dl"] <= 1 and worst["beta"] <= 1 and worst["ddl_dp"] <= 1, worst
    assert worst["p_i"] <= 1, worst
    assert worst["dr"] <= 4, worst


def test_cycles_positive_and_deterministic(toy_build):
    require_toolchain()
    _, _, _, _, elf = toy_build
    r1 = va.run_firmware_report(elf)
    r2 = va.run_firmware_report(elf)
    for rows in (r1.forward, r1.inverse):
        for row in rows:
            assert isinstance(row["cycles"], int) and row["cycles"] > 0
    assert [r["cycles"] for r in r1.forward] == [r["cycles"] for r in r2.forward]
    assert [r["cycles"] for r in r1.inverse] == [r["cycles"] for r in r2.inverse]
    assert r1.forward == r2.forward and r1.inverse == r2.inverse
    # plausible magnitudes: sin + 2 div + several mul/add, and the calibration values
    interior = [r["cycles"] for r, p in zip(r1.forward, toy_build[2]) if 0 < p < 6e5]
    assert 1500 < min(interior) and max(interior) < 20000
    assert 0 < r1.overhead_forward < 100 and 0 < r1.isr_cycles < 100
    assert 0 < r1.stack_below_call < r1.stack_below_main < 1024


def test_chunked_run_is_transparent(toy_build):
    require_toolchain()
    base, gen, fwd, inv, elf = toy_build
    elf_c = va.build_firmware("toy", gen, base / "build_chunked", fwd, inv, chunk_size=64)
    assert (base / "build_chunked" / "chunk_001" / "harness_toy.elf").is_file()
    fc, ic = va.run_firmware(elf_c)
    f1, i1 = va.run_firmware(elf)
    assert fc == f1 and ic == i1


def test_footprint(toy_build, tmp_path):
    require_toolchain()
    base, gen, _, _, _ = toy_build
    fp = va.model_footprint("toy", gen, base / "build")
    assert fp["flash_bytes"] > 0 and fp["flash_bytes"] == fp["text"] + fp["rodata"] + fp["data"]
    assert fp["ram_bytes"] == 0 and fp["ram_symbols"] == []
    assert fp["uses_malloc"] is False and fp["malloc_symbols"] == []
    assert "sin" in fp["undefined_symbols"] and "__divsf3" in fp["undefined_symbols"]
    assert set(fp["stack_functions"]) >= {"toy_forward", "toy_inverse"}
    assert fp["stack_max_bytes"] == max(fp["stack_functions"].values()) > 0
    assert fp["stack_forward_chain_bytes"] >= fp["stack_functions"]["toy_forward"]
    assert fp["stack_dynamic"] == []

    gen2 = _write(tmp_path / "gen", "tab", TAB_H, TAB_C)
    fp2 = va.model_footprint("tab", gen2, tmp_path / "build")
    names = {s["name"] for s in fp2["ram_symbols"]}
    assert "tab_ram" in names and "tab_flash" not in names
    assert fp2["ram_bytes"] >= 16


def test_hang_is_an_error(tmp_path):
    require_toolchain()
    gen = _write(tmp_path / "gen", "toy", TOY_H, "#define TOY_HANG\n" + TOY_C)
    elf = va.build_firmware("toy", gen, tmp_path / "build", [1.0, -1.0])
    with pytest.raises(va.AvrRunError, match="timed out"):
        va.run_firmware(elf, timeout=1.5)


def test_build_error_carries_compiler_output(tmp_path):
    require_toolchain()
    gen = _write(tmp_path / "gen", "toy", TOY_H, TOY_C + "\nint broken(void) { return nope; }\n")
    with pytest.raises(va.AvrBuildError, match="nope"):
        va.build_firmware("toy", gen, tmp_path / "build", [1.0])


def test_scene_facts_come_from_the_manifest(tmp_path):
    _write(tmp_path, "toy", TOY_H, TOY_C)
    hdr = va.scene_facts(tmp_path, "toy")
    assert hdr.fields == ("dl", "beta", "dr", "ddl_dp") and hdr.has_inverse and hdr.real == "float"
    (tmp_path / "toy.json").unlink()
    with pytest.raises(contract.ManifestError, match="toy.json"):
        va.scene_facts(tmp_path, "toy")
