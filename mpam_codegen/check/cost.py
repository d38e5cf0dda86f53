"""The static cost model: what the emitted code costs on a target, from the tier's data alone.

``tier = "auto"`` ranks its candidates with this model; nothing is compiled or simulated.
The estimate is *operation counts on the worst path times the target's cost table*
(:mod:`mpam_codegen.targets.avr.cost`, :mod:`mpam_codegen.targets.host.cost`):

* a CasADi SX function (stage 0, the newton tier's stage 1, every explicit inverse) is
  walked instruction by instruction (``f.n_instructions()``, ``f.instruction_id(k)``) and
  each instruction is counted in its operation class (:data:`OP_CLASS`), a repeat of the
  same operation on the same operands once (the compiler's common-subexpression
  elimination, :func:`op_counts`).  SX code has no branches: ``if_else`` is computed as
  two ``if_else_zero`` and an addition, both sides evaluated, so the count of the whole
  function *is* its worst path;
* the surrogate's stage 1 (piecewise polynomials, C written by ``emit.actuator``) is counted
  from its fits: per fit, the row of its piece, ``n`` Horner steps for the value with their
  coefficients read from program memory and, when the fit carries a derivative, ``n - 1``
  more and the scaling multiplication; per distinct set of pieces, locating the piece;
* the wrapper ``<name>_forward`` adds a fixed cost per call, one per output field and, when
  the range spans both stages, the stage comparison.

The worst case of ``<name>_forward`` over the scene's range is the wrapper plus the dearer
of the stages the range reaches (stage 0 below P_c, stage 1 from P_c on); the inverse's,
the dearer of its pieces.  The figure is an estimate: each entry of the AVR's table is an
operation's cost in its calibration kernel at that kernel's dearest input, so their sum
approximates the worst path without modelling the soft-float routines' data dependence
(one addition costs 90 to 185 cycles by its alignment shift).  ``tests/test_cost_model.py``
holds it within 15 % of simavr's measured worst case for every candidate of the shipped
and test scenes.

A tier whose stage 1 is not an SX function (``generic``: an MX function around CasADi's
``fast_newton`` rootfinder, a loop of up to ``max_iter`` = 50 steps whose trip count
depends on the data, each with a linear solve) is **not estimable**: the model has no
operation counts for MX code and does not guess a bound.  :func:`estimate_forward` raises
:class:`NotEstimable` for it and ``auto`` never chooses such a tier (``generic`` is not
among auto's candidates either); :func:`host_cost` prices it out of reach.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import casadi as ca

from mpam_codegen.emit.actuator import search_window
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import Scene
from mpam_codegen.targets.avr import cost as avr_cost
from mpam_codegen.targets.host import cost as host_cost_table
from mpam_codegen.tiers import Tier
from mpam_codegen.tiers.q15 import Q15Tier

#: CasADi operation -> operation class of the cost tables (None: costs nothing, it is not code)
OP_CLASS: dict[int, str | None] = {
    # a constant is an immediate operand of the operation that uses it (its cost is in that
    # operation's figure); the input's load is part of the call (``forward`` / ``inverse``)
    ca.OP_CONST: None, ca.OP_INPUT: None, ca.OP_PARAMETER: None, ca.OP_ASSIGN: None,
    ca.OP_OUTPUT: "output",
    ca.OP_ADD: "add", ca.OP_SUB: "add", ca.OP_TWICE: "twice",
    ca.OP_MUL: "mul", ca.OP_SQ: "mul",  # casadi_sq(x) = x*x, inlined
    ca.OP_DIV: "div", ca.OP_INV: "div",
    ca.OP_NEG: "neg", ca.OP_FABS: "fabs",
    ca.OP_LT: "cmp", ca.OP_LE: "cmp", ca.OP_EQ: "cmp", ca.OP_NE: "cmp",
    ca.OP_NOT: "logic", ca.OP_AND: "logic", ca.OP_OR: "logic",
    ca.OP_IF_ELSE_ZERO: "select",
    ca.OP_FMIN: "fminmax", ca.OP_FMAX: "fminmax",
    ca.OP_SQRT: "sqrt", ca.OP_SIN: "sin", ca.OP_COS: "cos", ca.OP_TAN: "tan",
    ca.OP_ASIN: "asin", ca.OP_ACOS: "acos", ca.OP_ATAN: "atan", ca.OP_ATAN2: "atan2",
    ca.OP_EXP: "exp", ca.OP_LOG: "log",
}

_OP_NAME = {getattr(ca, k): k for k in dir(ca) if k.startswith("OP_")}


class NotEstimable(ValueError):
    """The static model cannot bound this code's cost (a data-dependent loop, an unknown operation)."""


#: operations whose operands may be swapped (the compiler's value numbering sees a*b and b*a as one)
_COMMUTATIVE = {ca.OP_ADD, ca.OP_MUL, ca.OP_FMIN, ca.OP_FMAX, ca.OP_EQ, ca.OP_NE, ca.OP_AND, ca.OP_OR}


def op_counts(f: ca.Function, cse: bool = True) -> Counter:
    """Instruction counts of an SX function per operation class (the whole function is its worst path).

    With ``cse`` (the default) an operation repeated on the same operands is counted once:
    CasADi's SX code keeps such repeats (the newton tier forms dR/dv's coefficients in the
    Newton step and again for the Jacobian), and gcc's common-subexpression elimination
    removes them (the float operations are calls of pure libgcc / avr-libc routines).  The
    instructions are value-numbered in order, operands of commutative operations sorted.
    """
    if not isinstance(f, ca.Function) or not f.is_a("SXFunction"):
        raise NotEstimable(f"{f.name() if isinstance(f, ca.Function) else f!r} is not an SX function "
                           "(a CasADi rootfinder or other MX code with a data-dependent loop)")
    counts: Counter = Counter()
    work: dict[int, int] = {}  # work variable -> value number
    seen: dict[tuple, int] = {}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op not in OP_CLASS:
            raise NotEstimable(f"{f.name()}: operation {_OP_NAME.get(op, op)} has no cost class")
        cls = OP_CLASS[op]
        if op == ca.OP_OUTPUT:
            counts[cls] += 1
            continue
        if op == ca.OP_CONST:
            key: tuple = (op, float(f.instruction_constant(k)))
        elif op == ca.OP_INPUT:
            key = (op, *f.instruction_input(k))
        else:
            args = [work[i] for i in f.instruction_input(k)]
            key = (op, *(sorted(args) if op in _COMMUTATIVE else args))
        new = key not in seen or not cse
        if new:
            seen[key] = len(seen)
            if cls is not None:
                counts[cls] += 1
        work[f.instruction_output(k)[0]] = seen[key] if cse else len(seen) - 1
    return counts


def fits_counts(fits) -> Counter:
    """Operation counts of the surrogate's stage 1 (``emit.actuator.c_function``) from its fits.

    Fits on the same pieces (the same interval and K) locate the piece with the same
    operations on the same operands: the compiler computes that once (``sur_locate``).
    """
    counts: Counter = Counter()
    for f in fits:
        counts["sur_row"] += 1        # the row of the piece, its top coefficient from program memory
        counts["sur_step"] += f.n     # v = v * u + c[i], c[i] from program memory
        counts["output"] += 1
        if f.deriv:
            counts["sur_dstep"] += f.n - 1  # d = d * u + v
            counts["mul"] += 1              # d * scale
            counts["output"] += 1
    counts["sur_locate"] += len({(f.a, f.b, f.K) for f in fits})  # y = (p - a) * scale, k = (int)y, clamp, u
    return counts


def cost_of(counts: Counter, table: dict) -> float:
    """Sum of count x table entry; ``table["default"]`` (if present) prices classes it does not list."""
    total = 0.0
    for cls, n in counts.items():
        if cls in table:
            total += n * table[cls]
        elif "default" in table:
            total += n * table["default"]
        else:
            raise NotEstimable(f"the cost table has no entry for operation class {cls!r}")
    return total


@dataclass
class Estimate:
    """The model's worst case of ``<name>_forward`` (and ``<name>_inverse``), in the table's unit."""

    worst: float
    stages: dict = field(default_factory=dict)  # "s0" / "s1" -> that stage's path, wrapper included
    inverse: float | None = None

    @property
    def worst_stage(self) -> str:
        return max(self.stages, key=self.stages.get)


def _stages_used(scene: Scene, model: Model, tier: Tier) -> tuple[bool, bool]:
    """As ``emit.actuator.emit_scene`` decides: which stage functions the wrapper can call."""
    c = model.const
    return scene.range.p_min < c.P_c, tier.has_s1 and scene.range.p_max >= c.P_c


def q15_segment_counts(seg, forward: bool = True) -> Counter:
    """Operations of one q15 segment's path (``actuator_q15.c.j2``): locating the piece (its cost
    depends on the piece width 2^s: the index and fraction are bytes of the code for s = 8), one
    interpolation per tabulated field (``q15_lerp`` for s <= 8, which shares the 8-bit product;
    ``q15_lerp9`` / ``q15_lerp10`` for wider pieces), one store per constant field."""
    names = [k for k, _ in seg.tables] if forward else ["dl"]
    n_tab = sum(1 for k in names if not seg.is_const(k))
    c: Counter = Counter()
    if n_tab:
        c[f"q15_locate{seg.shift}"] += 1
        c["q15_lerp" if seg.shift <= 8 else f"q15_lerp{seg.shift}"] += n_tab
    c["q15_const"] += len(names) - n_tab
    return c


def q15_stage_counts(tier: Q15Tier) -> dict[str, Counter]:
    """Per stage, the operations of ``<name>_forward`` on a q15 build (no float operation at all)."""
    base: Counter = Counter({"q15_forward": 1})
    if len(tier.segments) == 2:
        base["q15_stage"] += 1
    return {f"s{seg.stage}": base + q15_segment_counts(seg) for seg in tier.segments}


def q15_inverse_counts(tier: Q15Tier) -> dict[str, Counter]:
    """Per stage, ``<name>_inverse``'s bisection over that stage's n codes: at most ceil(log2 n) halvings
    (``q15_bisect``), each with one dl evaluation, and 2 more (the nearer of the last two codes); an
    evaluation is a call of the dl helper (``q15_dl_call``) with its stage test, locate and interpolation."""
    out = {}
    for seg in tier.segments:
        halvings = max(0, math.ceil(math.log2(seg.hi - seg.lo + 1)))
        one = Counter({"q15_dl_call": 1}) + q15_segment_counts(seg, forward=False)
        if len(tier.segments) == 2:
            one["q15_stage"] += 1
        c = Counter({"q15_inverse": 1, "q15_bisect": halvings})
        for k, v in one.items():
            c[k] += (halvings + 2) * v
        out[f"s{seg.stage}"] = c
    return out


def stage_counts(scene: Scene, model: Model, tier: Tier) -> dict[str, Counter]:
    """Operation counts of each stage path of ``<name>_forward`` (wrapper included)."""
    if isinstance(tier, Q15Tier):
        return q15_stage_counts(tier)
    use_s0, use_s1 = _stages_used(scene, model, tier)
    wrapper: Counter = Counter({"forward": 1})
    if use_s0 and use_s1:
        wrapper["cmp"] += 1  # p >= P_C
    out = {}
    if use_s0:
        out["s0"] = wrapper + op_counts(tier.s0)
    if use_s1:
        body = fits_counts(tier.s1_fits) if tier.s1_fits else op_counts(tier.s1) + node_table_counts(tier)
        out["s1"] = wrapper + body
    return out


def estimate_forward(scene: Scene, model: Model, tier: Tier, table: dict | None = None) -> Estimate:
    """Worst case of ``<name>_forward`` over the scene's range (default: the AVR's table)."""
    table = avr_cost.CYCLES if table is None else table
    stages = {k: cost_of(c, table) for k, c in stage_counts(scene, model, tier).items()}
    est = Estimate(max(stages.values()), stages)
    if scene.outputs.inverse:
        est.inverse = estimate_inverse(scene, model, tier, table)
    return est


def search_evaluations(scene: Scene, model: Model) -> int:
    """The contact branch's search (``actuator_inverse.c.j2``): the forward's dl at the guess (the
    Newton correction), at both ends of the window, then the bisection, when the answer lies in the
    window (:func:`mpam_codegen.emit.actuator.search_window`)."""
    return 3 + (2 * search_window(scene, model)).bit_length() - 1


def dl1_counts(tier: Tier) -> Counter:
    """One evaluation of the contact stage for dl alone (the search's ``<name>_dl1``): the surrogate
    evaluates the dl table only (the others are skipped), a CasADi stage computes everything."""
    if tier.s1_fits:
        return fits_counts([f for f in tier.s1_fits if f.field == "dl"])
    return op_counts(tier.s1) + node_table_counts(tier)


def node_table_counts(tier: Tier) -> Counter:
    """The newton tier's node table, per evaluation of its contact stage: locate the node, read its row
    (nodes even in s / (s + kx): an addition and a division more); nothing for other tiers."""
    nt = getattr(tier, "s1_nodes", None)
    if nt is None:
        return Counter()
    return Counter({"nodes_row": 1, "add": 1, "div": 1}) if nt.kx else Counter({"nodes_row": 1})


def inverse_counts(scene: Scene, model: Model, tier: Tier) -> dict[str, Counter]:
    """Operation counts of each piece's path of ``<name>_inverse`` (``actuator_inverse.c.j2``)."""
    if not scene.outputs.inverse:
        return {}
    if isinstance(tier, Q15Tier):
        return q15_inverse_counts(tier)
    use_s0, use_s1 = _stages_used(scene, model, tier)
    base = Counter({"inverse": 1})
    if use_s0 and use_s1:
        base["cmp"] += 2  # the stage-0 piece's range (integer comparisons of order keys, priced as cmp)
    out = {}
    if use_s0:
        out["s0"] = base + Counter({"mul": 1})
    if use_s1 and tier.inv1 is not None:
        e = search_evaluations(scene, model)
        step = Counter({"search": 1}) + dl1_counts(tier)
        out["s1"] = base + op_counts(tier.inv1) + Counter({k: v * e for k, v in step.items()}) + \
            Counter({"add": 1, "mul": 1})  # the Newton correction of the guess
    return out


def estimate_inverse(scene: Scene, model: Model, tier: Tier, table: dict | None = None) -> float | None:
    """Worst case of ``<name>_inverse`` (None when the scene has none)."""
    table = avr_cost.CYCLES if table is None else table
    paths = inverse_counts(scene, model, tier)
    return max(cost_of(p, table) for p in paths.values()) if paths else None


def host_cost(tier: Tier) -> float:
    """A deterministic estimate of the contact stage's host cost (flops weighted by latency).

    Used by ``tier = "auto"`` for double scenes: timing on a shared machine would make
    the choice, and so the generated files, change from run to run.  The benchmark
    (``python -m mpam_codegen bench``) measures the real nanoseconds.  Weights:
    :mod:`mpam_codegen.targets.host.cost`.
    """
    w = host_cost_table.WEIGHTS
    if isinstance(tier, Q15Tier):  # integer interpolation: the dearest segment's tables
        return float(w["q15_call"] + max(sum(1 for k, _ in s.tables if not s.is_const(k)) for s in tier.segments)
                     * w["q15_lerp"])
    if tier.s1_fits:
        return float(sum((2 * f.n - 1 if f.deriv else f.n) * w["horner_step"] + w["piece"]
                         for f in tier.s1_fits)) + w["surrogate_call"]
    f = tier.s1
    if f is None:
        return 0.0
    if not isinstance(f, ca.Function) or not f.is_a("SXFunction"):
        return w["not_estimable"]  # a rootfinder with an inner loop: never the cheapest
    cost = 0.0
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in (ca.OP_CONST, ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_PARAMETER):
            continue
        cost += w["ops"].get(_OP_NAME.get(op, ""), w["default"])
    return cost
