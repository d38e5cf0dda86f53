"""Scene files: strict TOML loading and validation (MODEL.md section 7).

A scene says what one controller needs.  Every error names the file, the key,
the value and the bound it breaks; unknown keys are errors, so a typo never
falls back to a default silently.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from typing import Any, Mapping

FIELDS = ("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp")
MODELS = ("force-balance", "seed-printed")
REALS = ("float", "double", "q15")
#: The MCUs a scene may name in ``[target] mcu`` and the reals each runs (one target folder
#: ``mpam_codegen/targets/<folder>/`` per MCU; docs/targets.md). avr-gcc's ``double`` is 32 bits,
#: so a double scene cannot run on the ATmega2560.
MCUS = {"atmega2560": ("float", "q15"), "host": ("float", "double", "q15")}
#: ``[target] mcu`` when the scene does not say: the ATmega2560 for float and q15, the host for double.
DEFAULT_MCU = {"float": "atmega2560", "double": "host", "q15": "atmega2560"}
_MCU_WHY = {"atmega2560": "avr-gcc's double is 32 bits; use real = \"float\" on the ATmega2560, "
                          "or mcu = \"host\" for a double scene"}
TIERS = ("auto", "generic", "newton", "surrogate", "q15")  # and "newton:N", N = 0..20 fixed Newton steps,
#                                                          "q15:S", S = 3..10 (pieces of 2^S codes)
#: The tiers each real type may name (docs/q15.md: a q15 build has its own API, so its tiers are its own).
REAL_TIERS = {"float": ("auto", "generic", "newton", "surrogate"), "double": ("auto", "generic", "newton", "surrogate"),
              "q15": ("auto", "q15")}
#: ``[target] max_error`` when the scene does not say, per real type.
DEFAULT_MAX_ERROR = {"float": 2e-6, "double": 1e-12, "q15": 5e-5}
#: Smallest max_error a q15 scene may ask for: rounding an output to 16 bits alone costs half an
#: LSB, 0.5 / 32760 = 1.5e-5 of its full scale (docs/q15.md).
Q15_MIN_ERROR = 2e-5

#: Highest p_max a scene may ask for.  The model is verified up to 1e8 Pa and
#: beyond 1e9 Pa beta sits within ~5e-5 rad of the locking angle.
P_MAX_BOUND = 1e9

C_KEYWORDS = frozenset(
    "auto break case char const continue default do double else enum extern float for goto if "
    "inline int long register restrict return short signed sizeof static struct switch typedef "
    "union unsigned void volatile while".split()
)

#: Lower-case object-like macros of the C standard headers the harnesses include (errno.h, math.h,
#: stdio.h): the harnesses paste the scene name into <name>_forward, ... through macros, where such a
#: name expands first (glibc: errno is (*__errno_location ()); avr-libc: stdout is (__iob[1])).
C_LIBRARY_MACROS = frozenset("errno math_errhandling stdin stdout stderr".split())


def name_clash(name: str) -> str | None:
    """Why ``name`` cannot name a scene (its C symbols would collide), or None."""
    if name == "casadi" or name.startswith("casadi_"):
        return ("is refused: casadi and casadi_* are CasADi's names for the internals of the generated code "
                "(casadi_f0, casadi_s0, casadi_real, ...): name = \"casadi\" makes the stage function casadi_s0 "
                "collide with CasADi's, and a casadi_* name may collide with any of them")
    if name in C_LIBRARY_MACROS:
        return (f"is refused: {name} is a macro of the C standard library, expanded where the build's "
                "harnesses paste the name into <name>_forward, ...")
    if name == "harness_common":
        return ("is refused: the AVR harness includes its own harness_common.h (same file name, same include "
                "guard HARNESS_COMMON_H) before <name>.h")
    return None


class SceneError(ValueError):
    """A scene file (or dictionary) that does not describe a meaningful model."""


@dataclass(frozen=True)
class Actuator:
    """Geometry and material of one MPAM (SI units, angles in degrees as in the file)."""

    E: float
    nu: float
    r_i: float
    r_b: float
    gap: float
    alpha_deg: float
    l0: float
    k1: float = 1.0
    k2: float = 0.0
    model: str = "force-balance"

    @property
    def r_o(self) -> float:
        return self.r_b - self.gap

    @property
    def alpha(self) -> float:
        return math.radians(self.alpha_deg)


@dataclass(frozen=True)
class Range:
    p_min: float
    p_max: float


@dataclass(frozen=True)
class Outputs:
    fields: tuple[str, ...] = FIELDS
    inverse: bool = False


@dataclass(frozen=True)
class Target:
    """``[target]``: the real type, the tier, the error budget and the MCU the code runs on."""

    real: str = "float"
    tier: str = "auto"
    max_error: float = 2e-6
    mcu: str = "atmega2560"

    def to_dict(self) -> dict:
        return {"real": self.real, "tier": self.tier, "max_error": self.max_error, "mcu": self.mcu}


def target_changes(target: Target, data: dict, changes: Mapping[str, Any]) -> dict:
    """``data`` (a ``[target]`` dict) updated with ``changes`` for ``Scene.changed``.

    A change of ``real`` without one of ``mcu`` moves an mcu that was the default of the
    old real to the default of the new one (a float scene on the ATmega2560 changed to
    double runs on the host); any other mcu is kept, and validated with the new real.
    """
    data = dict(data)
    data.update(changes)
    if "real" in changes and "mcu" not in changes and target.mcu == DEFAULT_MCU.get(target.real):
        data.pop("mcu", None)
    return data


@dataclass(frozen=True)
class Scene:
    name: str
    actuator: Actuator
    range: Range
    outputs: Outputs = field(default_factory=Outputs)
    target: Target = field(default_factory=Target)
    source: str = "<scene>"

    def with_actuator(self, **changes: Any) -> "Scene":
        """A copy with some actuator values changed (validated again)."""
        return self.changed("actuator", **changes)

    def changed(self, section: str | None = None, **changes: Any) -> "Scene":
        """A copy with keys of one section (or top-level keys, section None) changed, validated again.

        ``scene.changed("target", tier="generic", real="double")``, ``scene.changed(name="x")``.
        """
        data = self.to_dict()
        if section == "target":
            data["target"] = target_changes(self.target, data["target"], changes)
        else:
            (data if section is None else data[section]).update(changes)
        return Scene.from_dict(data, source=self.source)

    def to_dict(self) -> dict:
        a = self.actuator
        return {
            "name": self.name,
            "actuator": {k: getattr(a, k) for k in _ACTUATOR_KEYS},
            "range": {"p_min": self.range.p_min, "p_max": self.range.p_max},
            "outputs": {"fields": list(self.outputs.fields), "inverse": self.outputs.inverse},
            "target": self.target.to_dict(),
        }

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "<dict>") -> "Scene":
        return _Validator(source).scene(data)


_ACTUATOR_KEYS = ("E", "nu", "r_i", "r_b", "gap", "alpha_deg", "l0", "k1", "k2", "model")
_ACTUATOR_REQUIRED = ("E", "nu", "r_i", "r_b", "gap", "alpha_deg", "l0")
_SECTIONS = {"name", "actuator", "range", "outputs", "target"}


def _fmt(v: Any) -> str:
    """A value as given: numbers in their shortest round-trip form, strings quoted.

    ``float(_fmt(x)) == x`` for every finite float, so ``nu = 0.5000001`` is never shown as
    ``0.5`` beside "must lie in (0, 0.5]".  Floats as ``repr``, except that an integral one
    below 1e16 drops its ``.0`` (``800000``, ``0``: as an integer given in the file reads);
    ints as they are.
    """
    if isinstance(v, float):
        if v.is_integer() and abs(v) < 1e16 and not (v == 0 and math.copysign(1.0, v) < 0):  # -0.0 stays
            return str(int(v))
        return repr(v)
    if isinstance(v, str):
        return repr(v)
    return str(v)


def _fmt_bound(bound: float, value: float) -> str:
    """A bound derived from other values (``r_b - gap``): as few digits (at least 6) as keep it
    on the same side of ``value`` as it is, so a value that breaks it never reads as meeting it."""
    for k in range(6, 18):
        s = f"{bound:.{k}g}"
        b = float(s)
        if (b < value) == (bound < value) and (b > value) == (bound > value):
            return s
    return repr(bound)


class _Validator:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str) -> SceneError:
        return SceneError(f"{self.source}: {where} {msg}")

    def table(self, data: Mapping[str, Any], section: str, allowed, required=()) -> Mapping[str, Any]:
        if not isinstance(data, Mapping):
            raise self.fail(f"[{section}]", f"must be a table, got {type(data).__name__}")
        bad = [k for k in data if not isinstance(k, str)]
        if bad:
            raise self.fail(f"[{section}] {bad[0]!r}", "is not a key name (keys are strings)")
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise self.fail(f"[{section}] {unknown[0]}", f"is not a known key (known: {', '.join(allowed)})")
        for key in required:
            if key not in data:
                raise self.fail(f"[{section}] {key}", "is missing")
        return data

    def number(self, section: str, data: Mapping, key: str, default: float | None = None) -> float:
        if key not in data:
            assert default is not None
            return default
        v = data[key]
        where = f"[{section}] {key} = {_fmt(v)}"
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(where, "must be a number")
        try:
            v = float(v)
        except OverflowError:
            raise self.fail(f"[{section}] {key}", "is too large for a double") from None
        if not math.isfinite(v):
            raise self.fail(where, "must be finite")
        return v

    def scene(self, data: Mapping[str, Any]) -> Scene:
        if not isinstance(data, Mapping):
            raise self.fail("", "must be a TOML table")
        bad = [k for k in data if not isinstance(k, str)]
        if bad:
            raise self.fail(f"{bad[0]!r}", "is not a key name (keys are strings)")
        unknown = sorted(set(data) - _SECTIONS)
        if unknown:
            raise self.fail(f"{unknown[0]}", f"is not a known key or section (known: {', '.join(sorted(_SECTIONS))})")
        if "name" not in data:
            raise self.fail("name", "is missing")
        name = data["name"]
        if not isinstance(name, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,31}", name) or name in C_KEYWORDS:
            raise self.fail(f"name = {_fmt(name)}", "must be a C identifier: lower case letter, then up to 31 of a-z 0-9 _, not a C keyword")
        if name_clash(name):
            raise self.fail(f"name = {_fmt(name)}", name_clash(name))
        for sec in ("actuator", "range"):
            if sec not in data:
                raise self.fail(f"[{sec}]", "section is missing")
        act = self.actuator(data["actuator"])
        rng = self.range(data["range"])
        out = self.outputs(data.get("outputs", {}))
        tgt = self.target(data.get("target", {}))
        return Scene(name=name, actuator=act, range=rng, outputs=out, target=tgt, source=self.source)

    def actuator(self, d: Mapping) -> Actuator:
        s = "actuator"
        self.table(d, s, _ACTUATOR_KEYS, _ACTUATOR_REQUIRED)
        n = {k: self.number(s, d, k, {"k1": 1.0, "k2": 0.0}.get(k)) for k in _ACTUATOR_KEYS if k != "model"}
        model = d.get("model", "force-balance")
        if model not in MODELS:
            raise self.fail(f"[{s}] model = {_fmt(model)}", f"must be one of {', '.join(MODELS)}")
        if not 1e3 <= n["E"] <= 1e12:
            raise self.fail(f"[{s}] E = {_fmt(n['E'])}", "must lie in [1e3, 1e12] Pa")
        if not 0 < n["nu"] <= 0.5:
            raise self.fail(f"[{s}] nu = {_fmt(n['nu'])}", "must lie in (0, 0.5]")
        if not 1e-6 <= n["r_b"] <= 1.0:
            raise self.fail(f"[{s}] r_b = {_fmt(n['r_b'])}", "must lie in [1e-6, 1] m")
        if not 0 <= n["gap"] < n["r_b"]:
            raise self.fail(f"[{s}] gap = {_fmt(n['gap'])}", f"must lie in [0, r_b = {_fmt(n['r_b'])})")
        if 0 < n["gap"] < 1e-9 * n["r_b"]:
            raise self.fail(f"[{s}] gap = {_fmt(n['gap'])}",
                            f"must be 0 or at least 1e-9 r_b = {_fmt_bound(1e-9 * n['r_b'], n['gap'])} m")
        r_o = n["r_b"] - n["gap"]
        if n["r_i"] <= 0:
            raise self.fail(f"[{s}] r_i = {_fmt(n['r_i'])}", "must be above 0 (m)")
        if n["r_i"] >= r_o * (1 - 1e-6):
            below = f"must be below r_b - gap = {_fmt_bound(r_o, n['r_i'])} (the tube's outer radius)"
            if n["r_i"] < r_o:  # below it, but by less than the wall the model needs
                below += f" by at least 1e-6 of it, below {_fmt_bound(r_o * (1 - 1e-6), n['r_i'])}"
            raise self.fail(f"[{s}] r_i = {_fmt(n['r_i'])}", below)
        if n["r_i"] < r_o * 1e-4:
            raise self.fail(f"[{s}] r_i = {_fmt(n['r_i'])}", f"must be at least 1e-4 (r_b - gap) = {_fmt_bound(r_o * 1e-4, n['r_i'])}: the bore must be open")
        if not 0.5 <= n["alpha_deg"] <= 89.5:
            raise self.fail(f"[{s}] alpha_deg = {_fmt(n['alpha_deg'])}", "must lie in [0.5, 89.5] degrees "
                            "(the braid angle from the axis; 0 and 90 are degenerate)")
        if not 1e-4 <= n["l0"] <= 10.0:
            raise self.fail(f"[{s}] l0 = {_fmt(n['l0'])}", "must lie in [1e-4, 10] m")
        if not 0.01 <= n["k1"] <= 100:
            raise self.fail(f"[{s}] k1 = {_fmt(n['k1'])}", "must lie in [0.01, 100]")
        if not abs(n["k2"]) <= n["l0"]:
            raise self.fail(f"[{s}] k2 = {_fmt(n['k2'])}", f"must lie in [-l0, l0] = [-{_fmt(n['l0'])}, {_fmt(n['l0'])}] m")
        return Actuator(model=model, **n)

    def range(self, d: Mapping) -> Range:
        s = "range"
        self.table(d, s, ("p_min", "p_max"), ("p_max",))
        p_min = self.number(s, d, "p_min", 0.0)
        p_max = self.number(s, d, "p_max")
        if p_min < 0:
            raise self.fail(f"[{s}] p_min = {_fmt(p_min)}", "must be at least 0 (gauge Pa)")
        if p_max <= p_min:
            raise self.fail(f"[{s}] p_max = {_fmt(p_max)}", f"must be above p_min = {_fmt(p_min)}")
        if 0 < p_min < 1e-3:
            raise self.fail(f"[{s}] p_min = {_fmt(p_min)}", "must be 0 or at least 1e-3 Pa")
        if p_max < 1.0:
            raise self.fail(f"[{s}] p_max = {_fmt(p_max)}", "must be at least 1 Pa")
        if p_max > P_MAX_BOUND:
            raise self.fail(f"[{s}] p_max = {_fmt(p_max)}", f"must be at most {P_MAX_BOUND:g} Pa")
        return Range(p_min, p_max)

    def outputs(self, d: Mapping) -> Outputs:
        s = "outputs"
        self.table(d, s, ("fields", "inverse"))
        fields = d.get("fields", list(FIELDS))
        if not isinstance(fields, list) or not fields:
            raise self.fail(f"[{s}] fields = {_fmt(fields)}", f"must be a non-empty list drawn from {', '.join(FIELDS)}")
        for f in fields:
            if f not in FIELDS:
                raise self.fail(f"[{s}] fields = {_fmt(fields)}", f"has {_fmt(f)}, not one of {', '.join(FIELDS)}")
        if len(set(fields)) != len(fields):
            raise self.fail(f"[{s}] fields = {_fmt(fields)}", "names a field twice")
        inverse = d.get("inverse", False)
        if not isinstance(inverse, bool):
            raise self.fail(f"[{s}] inverse = {_fmt(inverse)}", "must be true or false")
        # struct order is the canonical order, whatever the file's order
        return Outputs(tuple(f for f in FIELDS if f in fields), inverse)

    def target(self, d: Mapping) -> Target:
        s = "target"
        self.table(d, s, ("real", "tier", "max_error", "mcu"))
        real = d.get("real", "float")
        if real not in REALS:
            raise self.fail(f"[{s}] real = {_fmt(real)}", f"must be one of {', '.join(REALS)}")
        tier = d.get("tier", "auto")
        if not isinstance(tier, str) or not (tier in TIERS or re.fullmatch(r"newton:(1?[0-9]|20)", tier)
                                             or re.fullmatch(r"q15:([3-9]|10)", tier)):
            raise self.fail(f"[{s}] tier = {_fmt(tier)}", f"must be one of {', '.join(TIERS)}, newton:N "
                                                        "(N = 0..20 fixed Newton steps) or q15:S (S = 3..10)")
        if tier.partition(":")[0] not in REAL_TIERS[real]:
            raise self.fail(f"[{s}] tier = {_fmt(tier)}", f"is not a tier of real = {_fmt(real)} (its tiers: "
                            f"{', '.join(REAL_TIERS[real])}{', newton:N' if real != 'q15' else ', q15:S'}): "
                            + ("a q15 build is 16-bit fixed point with its own API (docs/q15.md)" if real == "q15"
                               else "q15 is a tier of real = \"q15\" (16-bit fixed point, its own API)"))
        max_error = self.number(s, d, "max_error", DEFAULT_MAX_ERROR[real])
        if not 0 < max_error < 1:
            raise self.fail(f"[{s}] max_error = {_fmt(max_error)}", "must lie in (0, 1)")
        if real == "q15" and max_error < Q15_MIN_ERROR:
            raise self.fail(f"[{s}] max_error = {_fmt(max_error)}", f"must be at least {Q15_MIN_ERROR:g} for "
                            "real = \"q15\": rounding an output to 16 bits alone costs 1.5e-5 of its full scale")
        mcu = d.get("mcu", DEFAULT_MCU[real])
        if not isinstance(mcu, str) or mcu not in MCUS:
            raise self.fail(f"[{s}] mcu = {_fmt(mcu)}", f"must be one of {', '.join(MCUS)}")
        if real not in MCUS[mcu]:
            raise self.fail(f"[{s}] real = {_fmt(real)}", f"cannot run on mcu = {_fmt(mcu)}: "
                            + _MCU_WHY.get(mcu, f"{mcu} runs real = {' or '.join(MCUS[mcu])} only"))
        return Target(real, tier, max_error, mcu)


__all__ = ["Actuator", "Range", "Outputs", "Target", "Scene", "SceneError", "FIELDS", "MCUS", "DEFAULT_MCU",
           "REAL_TIERS", "DEFAULT_MAX_ERROR", "Q15_MIN_ERROR",
           "target_changes", "replace"]
