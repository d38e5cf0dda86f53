"""The ATmega2560's cost table: CPU cycles per operation class of the emitted float code.

Used by the static cost model (:mod:`mpam_codegen.check.cost`): ``tier = "auto"`` ranks its
candidates for float scenes by operation counts times these figures, without a compiler
or a simulator.

How the figures were measured (``tools/avr_cost_calibrate.py``, rerun it after changing
the compiler, its flags, the templates or CasADi):

* avr-gcc 5.4.0 with avr-libc 2.0.0 (Debian gcc-avr 1:5.4.0+Atmel3.6.2-3), ``-mmcu=atmega2560
  -Os -std=c99``, linked with ``-lm`` (avr-libc's float routines); simavr 1.6, ``-m
  atmega2560 -f 16000000``; cycles counted by this package's AVR harness (Timer1 around one
  call of ``<name>_forward`` / ``<name>_inverse``, the empty call subtracted).
* Each calibration kernel is a synthetic contact stage put into a real scene (mpam60's
  wrapper, through ``emit.actuator.emit_scene``, CasADi's code generation and the same
  cleanup as a generated scene): a chain of 32 operations of one class, each operating on
  the previous result and a constant or a variable (additions of operands 1e-8 .. 10 times
  apart, log-uniform, because one addition costs 90 to 185 cycles depending on the
  alignment shift and the tiers' Horner sums see all of that range, tiny terms near the
  contact point; multiplications and divisions by 0.1 .. 10; square roots of 0.1 .. 3; acos
  of -0.95 .. 0.95; ...); surrogate fits of K = 16 .. 64 pieces of degree 2 .. 8 with random
  coefficients falling off with the order, alone and two, four or six in one stage (sharing
  their pieces or not); empty kernels (1 and 6 output fields, one and both stages) and two
  inverses around a linear contact branch whose search takes its fixed number of steps (one
  with a dearer forward).  39 kernels in all.  (The inverse's fixed cost and one step of its
  search always come together, eight steps to a call: the fit puts it all into ``search``.)
* Every kernel ran at 24 pressures of the contact stage (72 kPa .. 800 kPa).  The model's own
  operation counts of the kernels (``check.cost.stage_counts`` / ``inverse_counts``) and each
  kernel's cycles *at its dearest input* were solved for these figures by non-negative least
  squares on the relative residuals: a worst-case table.  Every kernel is reproduced within
  8 % (the empty kernels +7.6 % and -7.8 %, the fabs chain +6.9 %, the addition chain -6.4 %,
  the comparisons -5.8 %, the rest within 3 %).

So the figures are costs in the emitted code's context (operand set-up and the spills of
CasADi's work variables included), not the routines' bare cycle counts.

``tiers.newton`` reads ``mul``, ``add``, ``div`` and ``cmp`` to choose its first guess's
degree: recalibrating can change the newton tier's generated C (the figures above leave
every choice of the tests' scenes as it was with the earlier rough figures).

Classes (``check.cost.OP_CLASS`` maps CasADi's operations onto them):

========== ===================================================================
forward    ``<name>_forward``'s fixed cost: range check, the struct pointers, the
           call of the stage function and its frame, reading the input
inverse    ``<name>_inverse``'s fixed cost: finiteness and range checks on the order key,
           the call of the explicit first guess
search     one step of the contact branch's search (``<name>_reached``): the key to a real,
           the call of the contact stage for dl alone, the comparison; the contact stage's
           own operations are counted on top (``check.cost.dl1_counts``)
output     one output field written (``if (res[i]) res[i][0] = x``, the wrapper's
           ``res[i] = &out->field``)
add        float addition or subtraction (``__addsf3``, ``__subsf3``)
twice      ``2*x`` (CasADi's OP_TWICE)
mul        float multiplication (``__mulsf3``; also ``casadi_sq``)
div        float division (``__divsf3``)
neg, fabs  sign-bit operations (inline)
cmp        float comparison to a 0/1 float (``__ltsf2`` ...); also the wrapper's stage
           test ``p >= P_C`` and the inverse's piece test
logic      ``!``, ``&&``, ``||`` on 0/1 floats (folded into the comparisons)
select     ``c ? x : 0`` (CasADi's if_else_zero; both sides of an if_else are computed)
fminmax    ``casadi_fmin`` / ``casadi_fmax`` (``fminf`` / ``fmaxf``)
sqrt ...   avr-libc's ``sqrtf``, ``sinf``, ``cosf``, ``asinf``, ``acosf``, ``atanf``,
           ``atan2f``, ``expf``, ``logf``
sur_locate surrogate, per distinct set of pieces (fits on the same interval and K share
           it: the compiler computes it once): ``(p - a) * scale``, the float-to-int
           conversion and back, the clamp
sur_row    surrogate, per fitted field: the row's address and its top coefficient read
           from program memory (``pgm_read_float``); the fit puts it at 0, within the
           variation of the other figures
sur_step   surrogate: one Horner step of the value, ``v = v * u + c[i]`` with ``c[i]``
           read from program memory
sur_dstep  surrogate: one Horner step of the derivative, ``d = d * u + v``
========== ===================================================================

The ``q15_*`` classes price a ``real = "q15"`` build (docs/q15.md: integer code, no float
routine at all).  They were fitted the same way by ``tools/avr_q15_cost_calibrate.py``: 34 real
q15 builds (mpam60 and an alpha = 30 deg variant; 1, 2 and 6 fields; piece widths 2^3 .. 2^10;
three with the inverse), every one of the 65,536 codes (and every raw dl of the inverse) run in
simavr, the worst case of each of the 68 stage and inverse paths; every path is reproduced
within 7.4 %.  Collinear classes were folded by the solve into their partners (``q15_stage``
into ``q15_forward``, ``q15_dl_call`` and ``q15_inverse`` into ``q15_bisect`` and the
interpolations):

============== ===============================================================
q15_forward    ``<name>_forward``'s fixed cost: call, frame, the stage store, return
q15_stage      the stage test ``code < CODE_C`` (two segments)
q15_locate<s>  the piece of a segment with pieces of 2^s codes: ``u = code - lo``,
               ``i = u >> s``, the fraction scaled to 8 bits (s <= 8: for s = 8 the
               index and fraction are the bytes of u)
q15_lerp       one interpolated field, pieces of at most 256 codes: two table words
               from program memory, their difference, an int16 x uint8 -> int32
               product (libgcc ``__mulhisi3``), the rounding, the store
q15_lerp9/10   the same for pieces of 512 / 1024 codes (the extra int32 shift)
q15_const      a field constant over the segment: one store
q15_inverse    ``<name>_inverse``'s fixed cost
q15_bisect     one halving of its bisection (the loop, the comparison)
q15_dl_call    one call of the dl helper of the inverse (plus its locate and lerp)
============== ===============================================================
"""
from __future__ import annotations

#: cycles per operation class (ATmega2560, avr-gcc 5.4 -Os, avr-libc 2.0, simavr 1.6)
CYCLES: dict[str, float] = {
    "forward": 33,
    "inverse": 0,
    "search": 134,
    "output": 35,
    "add": 132,
    "twice": 91,
    "mul": 148,
    "div": 492,
    "neg": 1,
    "fabs": 0,
    "cmp": 23,
    "logic": 24,
    "select": 32,
    "fminmax": 40,
    "sqrt": 456,
    "sin": 1802,
    "cos": 1806,
    "asin": 1133,
    "acos": 2610,
    "atan": 2680,
    "atan2": 3034,
    "exp": 2273,
    "log": 2488,
    "sur_locate": 47,
    "sur_row": 565,
    "sur_step": 304,
    "sur_dstep": 268,
    "nodes_row": 2100,
    # q15 builds (integer code only; tools/avr_q15_cost_calibrate.py, see below)
    "q15_forward": 18,
    "q15_stage": 0,
    "q15_locate3": 31,
    "q15_locate4": 23,
    "q15_locate5": 26,
    "q15_locate6": 30,
    "q15_locate7": 16,
    "q15_locate8": 2,
    "q15_locate9": 17,
    "q15_locate10": 0,
    "q15_lerp": 98,
    "q15_lerp9": 155,
    "q15_lerp10": 166,
    "q15_const": 8,
    "q15_inverse": 0,
    "q15_bisect": 35,
    "q15_dl_call": 0,
}

#: what the figures count
UNIT = "AVR cycles"
