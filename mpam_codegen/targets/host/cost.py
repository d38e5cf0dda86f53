"""The host's cost table: relative flop weights for ranking double-precision tiers.

Used by :func:`mpam_codegen.check.cost.host_cost` (``tier = "auto"`` on ``real = "double"``
scenes).  These are *relative* weights, not nanoseconds: an addition, multiplication,
comparison or any operation not listed counts 1, and the others are rough latency ratios
of a current x86-64 core with glibc's libm (division ~4 additions, sqrt ~6, the
transcendental functions ~20-25, a call out of the function ~50).  They were chosen, not
measured: host timings on a shared machine vary from run to run, and a choice made from
them would make the generated files change from build to build; what matters is that
they are deterministic and order the tiers as the benchmark (``python -m mpam_codegen
bench``, docs/bench.md) measures them.

Keys of ``WEIGHTS``:

``ops``            weight per CasADi operation (by its ``casadi.OP_*`` name)
``default``        weight of any other operation
``horner_step``    surrogate: one multiply-add of a Horner pass
``piece``          surrogate: locating the piece (per fitted field)
``surrogate_call`` surrogate: the call of its contact-stage function
``not_estimable``  a tier whose cost is not statically known (an MX rootfinder loop)
``q15_lerp``       q15: one table interpolation (two loads, an int16 x int16 -> int32 product)
``q15_call``       q15: the call, the stage test and locating the piece
"""
from __future__ import annotations

WEIGHTS = {
    "ops": {"OP_DIV": 4, "OP_SQRT": 6, "OP_SIN": 20, "OP_COS": 20, "OP_ATAN": 20, "OP_ACOS": 20,
            "OP_ATAN2": 25, "OP_CALL": 50},
    "default": 1,
    "horner_step": 2,
    "piece": 6,
    "surrogate_call": 4,
    "not_estimable": 1e6,
    "q15_lerp": 3,
    "q15_call": 4,
}
