"""Implementation tiers: the CasADi functions one scene's C is generated from.

Every tier provides three CasADi functions with the scene's fields as outputs
(in :data:`~mpam_codegen.scene.FIELDS` order, only those the scene asks for):

* ``s0(p)``: stage 0 (before contact), closed form;
* ``s1(p)``: stage 1 (in contact), value and Jacobian in one function;
* ``inv1(dl) -> (p, v)``: the contact branch's inverse, explicit, and the branch
  coordinate v (the wrapper accepts it for 0 <= v < 1).

The C wrapper (templates/) picks the stage, clamps, handles non-finite input
and the stage-0 inverse.

Tiers:

``generic``
    The design card's approach as a CasADi user would write it: the 2-D
    contact system (12)-(13) in (beta, P_o) solved by CasADi's
    ``fast_newton`` from a cold start at (beta_c, 0), the Jacobian by the
    implicit function theorem inside the same function.

``newton``
    The section 5 reduction, with the half-angle substitution t = tan(beta/2):
    cos and sin of beta become rational in t, and the residual
    sin^2(beta) (1 + t^2)^3 (det M P - N_i) is a polynomial of degree 6 in t
    whose coefficients are affine in P.  Shifted and scaled to the branch,
    t = t_c + (t_lock - t_c) v with v in [0, 1], it reads R(v, P) = A(v) P + B(v)
    with A(0) = 1.  A Newton iteration in v, safeguarded by the bracket [0, 1],
    runs a fixed number of steps (chosen at build time) from the first guess
    v0 = q / (q + K), q = P - P_c.  No transcendental function inside the loop;
    beta = 2 atan(t) only when the scene asks for beta.  The inverse is
    explicit: t from dl, then P = -B(v) / A(v).
"""
from __future__ import annotations

from ..physics.model import Model
from ..spec import Scene
from .base import Tier, evaluate  # noqa: F401
from .generic import generic_tier
from .newton import newton_tier
from mpam_codegen.tiers.surrogate import surrogate_tier
from .q15 import q15_tier

#: The tiers of float and double scenes (``q15`` is the tier of real = "q15" scenes: docs/q15.md).
TIER_NAMES = ("generic", "newton", "surrogate")
Q15_TIER_NAMES = ("q15",)

def parse_tier(name: str) -> tuple[str, int | None]:
    """``"newton:2"`` -> ("newton", 2); ``"generic"`` -> ("generic", None)."""
    base, _, arg = name.partition(":")
    if base == "q15" and (not arg or (arg.isdigit() and 3 <= int(arg) <= 10)):
        return base, (int(arg) if arg else None)
    if base not in TIER_NAMES or (arg and (base != "newton" or not arg.isdigit() or int(arg) > 20)):
        raise ValueError(f"unknown tier {name!r} (known: {', '.join(TIER_NAMES + Q15_TIER_NAMES)}, newton:N for "
                         "N = 0..20 fixed Newton steps, q15:S for pieces of 2^S codes, S = 3..10)")
    return base, (int(arg) if arg else None)


def make_tier(scene: Scene, model: Model, tier: str | None = None, start: dict | None = None) -> Tier:
    """The tier named (or the scene's ``[target] tier``; ``auto`` is resolved by :mod:`build`).

    ``start``: the surrogate's first values at P_C (:func:`mpam_codegen.check.accuracy.contact_start`).
    """
    name = tier or scene.target.tier
    if name == "auto":
        name = "q15" if scene.target.real == "q15" else "newton"
    base, arg = parse_tier(name)
    if (base == "q15") != (scene.target.real == "q15"):
        raise ValueError(f"tier {name!r} is not a tier of real = {scene.target.real!r}")
    if base == "q15":
        return q15_tier(scene, model, shift=arg)
    if base == "newton":
        t = newton_tier(scene, model, iters=arg)
        if arg is not None:
            t.name = name
        return t
    if base == "generic":
        return generic_tier(scene, model)
    return surrogate_tier(scene, model, start)


def tier_variants(scene: Scene) -> list[str]:
    """Every tier and variant the benchmark reports: the trade-off curve, not a point."""
    return ["generic", "newton:0", "newton:1", "newton:2", "newton:3", "newton", "surrogate"]


