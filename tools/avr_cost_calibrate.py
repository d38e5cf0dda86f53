"""Calibrate the AVR cost table (mpam_codegen/targets/avr/cost.py) by measuring in simavr.

    PYTHONPATH=. python tools/avr_cost_calibrate.py [--work DIR]

Each calibration kernel is a synthetic stage-1 function (a CasADi SX function, or a
surrogate fit with random coefficients) put into a real scene's wrapper by
``emit.actuator.emit_scene``, so it goes through the same CasADi code generation,
cleanup, template, compiler flags, harness and timing as a generated scene's
``<name>_forward``.  The kernels are chains of one operation class (32 operations
whose operands are the previous result and a constant or a variable of realistic
magnitude), plus empty kernels for the fixed costs.  Each is run at 24 pressures in
the contact stage; the static cost model's own operation counts of every kernel
(``check.cost.stage_counts``) and the measured cycles at its dearest input are solved for the
per-class costs by non-negative least squares on the relative residuals.  The script prints the table (mean and max per
kernel, the residuals) and the ``CYCLES`` dict to paste into targets/avr/cost.py.

Needs avr-gcc, avr-libc and simavr (apt-get install gcc-avr avr-libc simavr).
"""
from __future__ import annotations

import argparse
import random
import sys
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import nnls

from mpam_codegen.check import cost as cost_model
from mpam_codegen.emit.actuator import emit_scene, write
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import load
from mpam_codegen.targets import avr
from mpam_codegen.tiers.base import Tier, _stage0_fun
from mpam_codegen.tiers.surrogate import PiecewiseFit

N_OPS = 32
BASE = load("mpam60")
MODEL = Model(BASE)
PC = MODEL.const.P_c
PRESSURES = np.linspace(PC * 1.2, 800e3, 24)


def _sign(rng):
    return rng.choice((-1.0, 1.0))


def chain(kind: str, n: int = N_OPS, seed: int = 1):
    """outputs(p) of a chain of n operations of one kind (operand magnitudes as in the tiers' code)."""
    rng = random.Random(f"{kind}{seed}")

    def outs(p):
        x = p * (1 / 800e3)  # 0.09 .. 1 over the calibration pressures
        xv = 0.5
        y = x + 0.5
        y2 = x * 0.3 + 0.1
        a, av = x, xv
        for _ in range(n):
            mag = 10 ** rng.uniform(-1, 1)
            if kind == "add":  # any alignment shift: the tiers' Horner sums see 1e-8 .. 10
                c = _sign(rng) * abs(av) * 10 ** rng.uniform(-8, 1)
                if not 0.05 < abs(av + c) < 10:
                    c = -c
                a, av = a + c, av + c
            elif kind == "mulv":
                a, av = a * y, av * 1.0
            elif kind == "horner":
                c = _sign(rng) * mag
                a, av = a * x + c, av * xv + c
            elif kind == "div":
                c = _sign(rng) * mag
                if not 1e-3 < abs(av / c) < 1e3:
                    c = 1 / c
                a, av = a / c, av / c
            elif kind == "addv":  # a variable operand (a + y - y would fold: alternate two variables)
                a = a + y if rng.random() < 0.5 else a - y2
            elif kind == "neg":  # CasADi folds -(-a) and -(a * y): negate the operand of an fmax
                a = ca.fmax(-a, _sign(rng) * rng.uniform(0.1, 1))
            elif kind == "twice":  # a + a is OP_TWICE
                a = (a + a) * y2
            elif kind == "cmp":
                c = av + _sign(rng) * 0.3 * rng.random()
                a = a + (a < c)
                av = av + (1 if av < c else 0)
            elif kind == "select":
                c = av + _sign(rng) * 0.3 * rng.random()
                a = a + ca.if_else(a < c, y, 0)
                av = av + (1 if av < c else 0)
            elif kind == "logic":
                c = av + _sign(rng) * 0.3 * rng.random()
                a = a + ca.logic_not(a < c)
                av = av + (0 if av < c else 1)
            elif kind == "fminmax":
                c = av + _sign(rng) * 0.3 * rng.random()
                a = ca.fmax(a, c) if rng.random() < 0.5 else ca.fmin(a, c)
                av = c
            elif kind == "fabs":
                c = _sign(rng) * rng.uniform(0.1, 2)
                a = ca.fabs(a) + c
            elif kind == "sqrt":
                a = ca.sqrt(a + rng.uniform(0.1, 2))
            elif kind == "atan":
                a = ca.atan(a) + _sign(rng) * rng.uniform(0.1, 2)
            elif kind == "acos":
                a = ca.acos(a * (_sign(rng) * rng.uniform(0.05, 0.3)))
            elif kind == "asin":
                a = ca.asin(a * (_sign(rng) * rng.uniform(0.1, 0.6)))
            elif kind == "sin":
                a = ca.sin(a) + _sign(rng) * rng.uniform(0.5, 3)
            elif kind == "cos":
                a = ca.cos(a) + _sign(rng) * rng.uniform(0.5, 3)
            elif kind == "atan2":
                a = ca.atan2(a + _sign(rng) * rng.uniform(0.1, 2), y)
            elif kind == "exp":
                a = ca.exp(a * (_sign(rng) * rng.uniform(0.1, 0.4)))
            elif kind == "log":
                a = ca.log(a + rng.uniform(1, 3))
            elif kind == "empty":
                pass
            else:
                raise ValueError(kind)
        return a

    return outs


def sx_kernel(tag, kind, fields=("dl",), p_min=0.0):
    sc = BASE.changed("outputs", fields=list(fields), inverse=False).changed("range", p_min=p_min) \
        .changed(name=f"cal_{tag}")
    p = ca.SX.sym("p")
    a = chain(kind, 0 if kind == "empty" else N_OPS)(p)
    s1 = ca.Function(f"{sc.name}_s1", [p], [a] * len(fields), ["p"], list(fields))
    return sc, Tier("cal", tuple(fields), _stage0_fun(MODEL, sc.name, fields), s1, None, {})


def fit_kernel(tag, spec):
    """A surrogate stage 1 of the fits ``spec`` = [(field, deriv, K, n)], random coefficients."""
    fields = []
    for fld, deriv, _, _ in spec:
        fields += [fld] + ([deriv] if deriv else [])
    sc = BASE.changed("outputs", fields=fields, inverse=False).changed(name=f"cal_{tag}")
    fits = []
    for i, (fld, deriv, K, n) in enumerate(spec):
        rng = np.random.default_rng([K, n, i, len(spec)])
        # like the tiers' fits: a scale of its own per field, coefficients falling off with the order
        scale = 10.0 ** rng.uniform(-6, 5)
        coef = tuple(tuple(float(c) for c in scale * rng.normal(0, 1, n + 1) *
                           10.0 ** -(np.arange(n + 1) * rng.uniform(0.5, 1.5))) for _ in range(K))
        fits.append(PiecewiseFit(fld, deriv, K, n, float(PC), 800e3, coef))
    order = tuple(f for f in ("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp") if f in fields)
    sc = sc.changed("outputs", fields=list(order))
    return sc, Tier("cal", order, _stage0_fun(MODEL, sc.name, order), None, None, {}, fits)


def inverse_kernel(tag, heavy: int = 0, max_error: float | None = None):
    """The inverse wrapper around a linear contact branch: dl = dl_c + s (p - P_c), its exact inverse as the
    first guess, so the search takes its fixed number of steps (the window's two ends, the bisection);
    ``heavy`` multiplications more in the forward (the search's steps cost them each)."""
    sc = BASE.changed("outputs", fields=["dl"], inverse=True).changed(name=f"cal_{tag}")
    if max_error is not None:  # a narrower search window: fewer steps
        sc = sc.changed("target", max_error=max_error)
    ends = MODEL.forward(np.array([PC, 800e3]))["dl"]
    s_ = float((ends[1] - ends[0]) / (800e3 - PC))
    dl = ca.SX.sym("dl")
    inv1 = ca.Function(f"{sc.name}_inv1", [dl], [PC + (dl - float(ends[0])) * (1 / s_), dl * 0, 0 * dl + 1 / s_],
                       ["dl"], ["p", "v", "dpdl"])
    p = ca.SX.sym("p")
    q = p - PC
    y = p * (1 / 800e3) + 0.5
    w = q * 1.0
    for _ in range(heavy):
        w = w * y
    s1 = ca.Function(f"{sc.name}_s1", [p], [float(ends[0]) + s_ * q + 0 * w], ["p"], ["dl"]) if not heavy else \
        ca.Function(f"{sc.name}_s1", [p], [float(ends[0]) + s_ * q + 1e-30 * w], ["p"], ["dl"])
    return sc, Tier("cal", ("dl",), _stage0_fun(MODEL, sc.name, ("dl",)), s1, inv1, {})


def kernels():
    out = [sx_kernel("empty", "empty"), sx_kernel("empty6", "empty", fields=tuple(
        ("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp"))), sx_kernel("empty_s1", "empty", p_min=PC * 1.1)]
    for kind in ("add", "addv", "mulv", "horner", "div", "neg", "twice", "cmp", "select", "logic", "fminmax", "fabs",
                 "sqrt", "atan", "acos", "asin", "sin", "cos", "atan2", "exp", "log"):
        out.append(sx_kernel(kind, kind))
    for n in (2, 3, 5, 8):
        out.append(fit_kernel(f"fit{n}", [("dr", None, 16, n)]))
        out.append(fit_kernel(f"fit{n}d", [("dl", "ddl_dp", 16, n)]))
    out.append(fit_kernel("fit3d_k64", [("dl", "ddl_dp", 64, 3)]))
    out.append(fit_kernel("fit_same_k", [("dl", None, 32, 3), ("beta", None, 32, 3)]))
    out.append(fit_kernel("fit_other_k", [("dl", None, 32, 3), ("beta", None, 48, 3)]))
    out.append(fit_kernel("fit_four", [("dl", "ddl_dp", 64, 3), ("beta", "dbeta_dp", 16, 4), ("dr", None, 16, 2),
                                       ("p_o", None, 24, 2)]))
    # the tier's own shape: every field its own table, degree 2, pieces of their own
    out.append(fit_kernel("fit_six", [("dl", None, 48, 2), ("beta", None, 32, 2), ("dr", None, 48, 2),
                                      ("p_o", None, 48, 2), ("ddl_dp", None, 96, 2), ("dbeta_dp", None, 64, 2)]))
    out.append(fit_kernel("fit_six3", [("dl", None, 24, 3), ("beta", None, 16, 3), ("dr", None, 24, 3),
                                       ("p_o", None, 32, 3), ("ddl_dp", None, 48, 3), ("dbeta_dp", None, 32, 3)]))
    out.append(inverse_kernel("inverse"))
    out.append(inverse_kernel("inverse_mul", heavy=N_OPS))
    return out


def measure(sc, tier, work: Path) -> np.ndarray:
    """Cycles of <name>_forward at PRESSURES (of <name>_inverse at their displacements, if it has one)."""
    em = emit_scene(sc, MODEL, tier)
    d = work / sc.name
    write(em, d / "gen")
    if sc.outputs.inverse:
        elf = avr.build_firmware(sc.name, d / "gen", d / "avr", (), MODEL.forward(PRESSURES)["dl"])
        _, rows = avr.run_firmware(elf)
    else:
        elf = avr.build_firmware(sc.name, d / "gen", d / "avr", PRESSURES, ())
        rows, _ = avr.run_firmware(elf)
    return np.array([r["cycles"] for r in rows], float)


def counts_of(sc, tier):
    if sc.outputs.inverse:
        return cost_model.inverse_counts(sc, MODEL, tier)["s1"]
    return cost_model.stage_counts(sc, MODEL, tier)["s1"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args(argv)
    avr.check_toolchain()
    work = args.work or Path(tempfile.mkdtemp(prefix="mpam_avr_cost_"))
    rows = []
    for sc, tier in kernels():
        cyc = measure(sc, tier, work)
        counts = counts_of(sc, tier)
        rows.append((sc.name, counts, cyc))
        print(f"{sc.name:<14} mean {cyc.mean():9.1f}  min {cyc.min():7.0f}  max {cyc.max():7.0f}  "
              f"{dict(counts)}", flush=True)
    classes = sorted({c for _, counts, _ in rows for c in counts})
    A = np.array([[counts.get(c, 0) for c in classes] for _, counts, _ in rows], float)
    b = np.array([cyc.max() for _, _, cyc in rows])  # each kernel on its dearest input: a worst-case table
    w = 1 / b  # relative residuals: the small kernels (the fixed costs) count as much as the long ones
    sol, _ = nnls(A * w[:, None], b * w)  # no class costs less than nothing
    print(f"\nrank {np.linalg.matrix_rank(A)} of {len(classes)} classes")
    table = {c: float(v) for c, v in zip(classes, sol)}
    print("\nresiduals (model of the kernel - measured mean, measured max):")
    for (name, counts, cyc), row in zip(rows, A):
        est = float(row @ sol)
        print(f"  {name:<14} est {est:9.1f}  mean {cyc.mean():9.1f}  max {cyc.max():8.0f}  "
              f"{100 * (est - cyc.max()) / cyc.max():+6.1f} % of max")
    print("\nCYCLES = {")
    for c in classes:
        print(f"    {c!r}: {round(table[c])},")
    print("}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
