"""Make the shipped example measurements mpam_codegen/scenes/data/mpam60_synthetic.csv.

SYNTHETIC: no actuator was measured.  The curve is the mpmath reference
(mpam_codegen.physics.lookup.reference_at, not the CasADi model that ``fit`` uses) of the
shipped scene mpam60 with the TRUE parameters below, sampled as a lab would (docs/fit.md):
set points every 50 kPa from 0 to 800 kPa, inflation up and deflation down, RUNS runs,
each displacement with Gaussian noise of the paper's measurement error (0.1 mm) and a
hysteresis band around the curve (deflation more contracted than inflation by
HYST_MM * s * exp(1 - s), s = (P_i - P_c) / 200 kPa above contact, 0 below), rounded to
1 um as an image-processing tool prints it.  The mean of inflation and deflation is the
reference curve plus noise, so ``fit`` should recover TRUE within its standard errors.

    PYTHONPATH=. python tools/make_fit_example.py [OUT.csv]

The output depends only on this file (numpy's PCG64 with SEED); tests/test_fit.py checks
that the shipped file is what this script writes.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mpam_codegen.physics.lookup import reference_at
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import load

BASE = "mpam60"
TRUE = {"k1": 1.02, "k2": 0.8e-3}
SEED = 20240612
RUNS = 5
SIGMA_MM = 0.1
HYST_MM = 0.3
P_KPA = np.arange(0, 801, 50)
OUT = Path(__file__).resolve().parents[1] / "mpam_codegen" / "scenes" / "data" / "mpam60_synthetic.csv"


def make() -> str:
    scene = load(BASE).with_actuator(**TRUE)
    model = Model(scene)
    p = P_KPA * 1e3
    dl_mm = reference_at(model, p)["dl"] * 1e3
    s = np.maximum(p - model.const.P_c, 0) / 200e3
    h = HYST_MM * s * np.exp(1 - s)
    rng = np.random.Generator(np.random.PCG64(SEED))
    lines = [
        "# SYNTHETIC DATA, not a measurement: made by tools/make_fit_example.py from the mpmath reference.",
        f"# true parameters: scene {BASE} with " + ", ".join(f"{k} = {v!r}" for k, v in TRUE.items())
        + f"; seed {SEED}; {RUNS} runs, inflate up and deflate down;",
        f"# noise: Gaussian, sigma {SIGMA_MM} mm (the paper's measurement error); hysteresis: deflation "
        f"{HYST_MM} mm s exp(1 - s) more contracted than inflation, s = (p_i - P_c) / 200 kPa.",
        "# units: p_i in kPa, dl in mm (fit --pressure-unit kPa --length-unit mm); dl < 0 is a contraction.",
        "run,direction,p_i,dl",
    ]
    for run in range(1, RUNS + 1):
        for direction, order, sign in (("inflate", range(len(p)), +0.5), ("deflate", reversed(range(len(p))), -0.5)):
            for i in order:
                y = dl_mm[i] + sign * h[i] + rng.normal(0.0, SIGMA_MM)
                y = round(y, 3) + 0.0  # no "-0.0"
                lines.append(f"{run},{direction},{P_KPA[i]:d},{y:.3f}")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    out = Path(argv[0]) if argv else OUT
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(make(), encoding="utf-8")
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
