"""Issue 5: the tier `auto` picks stays within its cycle target and error budget on the AVR.

``auto`` chooses by the static cost model (issue 9: the build needs no AVR tools, see
tests/test_cost_model.py); here its choice is built for the ATmega2560 and measured in
simavr, whose cycle counts are exact and repeatable, so they are asserted here (host
timings never are).  Targets: all six fields <= 15,000 cycles worst case; fields dl and
ddl_dp <= 3,000 cycles worst case; both at the scene's max_error (2e-6) against the mpmath
reference, measured on the AVR's own float results.  Without avr-gcc, avr-libc or simavr
these tests fail with one line naming the packages to install.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import c_helpers as H

from mpam_codegen.spec import contract
from mpam_codegen.check import accuracy

from mpam_codegen.pipeline import build

from mpam_codegen.physics import reference

from mpam_codegen import spec as scene

from mpam_codegen.targets import avr as verify_avr
from mpam_codegen.physics.model import Model

REPO = Path(__file__).resolve().parents[1]
SIX_FIELDS_TARGET = 15_000
DL_DDL_TARGET = 3_000

UNSEEN = {
    "name": "unseen_auto",
    "actuator": {"E": 1.5e6, "nu": 0.45, "r_i": 0.3e-3, "r_b": 0.7e-3, "gap": 0.02e-3, "alpha_deg": 30.0,
                 "l0": 45e-3},
    "range": {"p_min": 0.0, "p_max": 600e3},
    "outputs": {"fields": ["dl", "ddl_dp"], "inverse": True},
    "target": {"real": "float", "tier": "auto", "max_error": 2e-6},
}


_need_avr = H.require_avr


def _avr_run(sc, gen_dir: Path, work: Path):
    _need_avr()
    m = Model(sc)
    p = accuracy.pressure_grid(sc, m, 301)
    elf = verify_avr.build_firmware(sc.name, gen_dir, work, p, ())
    rows, _ = verify_avr.run_firmware(elf)
    ref = reference.forward(sc.actuator, p)
    errs = {k: reference.normalized_error(np.array([r[k] for r in rows]), ref[k]) for k in sc.outputs.fields}
    cycles = np.array([r["cycles"] for r in rows])
    return cycles, errs, elf


def _chosen(header: str) -> str:
    m = re.search(r"auto chose (\S+):", header)
    assert m, "the header records auto's choice"
    return m.group(1)


@pytest.mark.parametrize("name", scene.shipped("actuator"))
def test_shipped_auto_choice_meets_target_on_avr(name, tmp_path):
    sc = scene.load(name)
    if sc.target.mcu != "atmega2560" or sc.target.tier != "auto":
        pytest.skip(f"{name} is not an ATmega2560 scene with tier = auto")
    tier = contract.read_manifest(REPO / "generated", name)["tier"]
    assert tier == _chosen((REPO / "generated" / f"{name}.h").read_text()), "the header states the manifest's tier"
    cycles, errs, elf = _avr_run(sc, REPO / "generated", tmp_path)
    target = DL_DDL_TARGET if set(sc.outputs.fields) <= {"dl", "ddl_dp"} else SIX_FIELDS_TARGET
    print(f"{name}: auto chose {tier}; AVR cycles min/median/max {cycles.min()}/{int(np.median(cycles))}/"
          f"{cycles.max()} (target {target}); errors " + ", ".join(f"{k} {v:.2g}" for k, v in errs.items()))
    assert cycles.max() <= target, f"{name}: auto's {tier} takes {cycles.max()} cycles > {target}"
    assert max(errs.values()) <= sc.target.max_error, f"{name}: {errs}"
    again, _ = verify_avr.run_firmware(elf)
    assert [r["cycles"] for r in again] == list(cycles), "simavr cycle counts are exact and repeatable"


@pytest.mark.parametrize("case", ["mpam60_dl_ddl", "unseen"])
def test_auto_meets_the_dl_ddl_target(case, tmp_path):
    """Fields dl and ddl_dp: auto's pick runs in <= 3,000 cycles worst case at <= 2e-6, also on an unseen scene."""
    if case == "unseen":
        sc = scene.Scene.from_dict(UNSEEN, source="unseen_auto.toml")
    else:
        sc = scene.load("mpam60").changed("outputs", fields=["dl", "ddl_dp"]).changed(name="m60_dl_ddl")
    _need_avr()  # before the build, which itself needs no AVR tool
    em = build.build_scene(sc, tmp_path / "gen", log=lambda s: None)
    assert re.search(r"auto chose \S+: estimated [\d,]+ AVR cycles worst case \(static cost model",
                     re.sub(r"\s*\n \*\s*", " ", em.header)), "the header labels the cycles as an estimate"
    tier = _chosen(em.header)
    cycles, errs, _ = _avr_run(sc, tmp_path / "gen", tmp_path / "avr")
    print(f"{case}: auto chose {tier}; AVR cycles max {cycles.max()} (target {DL_DDL_TARGET}); errors {errs}")
    assert cycles.max() <= DL_DDL_TARGET
    assert max(errs.values()) <= 2e-6
