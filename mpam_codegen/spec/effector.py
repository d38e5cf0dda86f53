"""End-effector scenes: three MPAMs around a backbone (the ``[effector]`` table), strictly validated."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

from mpam_codegen.spec.scene import (C_KEYWORDS, Actuator, Range, Scene, SceneError, Target, _ACTUATOR_KEYS, _fmt,
                                     _fmt_bound, _Validator, name_clash, target_changes)

#: top-level keys of an effector scene
_SECTIONS = {"name", "effector", "actuator", "actuators", "range", "outputs", "target"}
DEFAULT_PHASES = (0.0, 120.0, 240.0)


@dataclass(frozen=True)
class EffectorOutputs:
    jacobian: bool = True
    inverse: bool = True


@dataclass(frozen=True)
class EffectorScene:
    """An ``[effector]`` scene: three actuators, their geometry, one pressure range."""

    name: str
    actuators: tuple[Actuator, Actuator, Actuator]
    offset: float
    phases_deg: tuple[float, float, float]
    range: Range
    outputs: EffectorOutputs = field(default_factory=EffectorOutputs)
    target: Target = field(default_factory=Target)
    source: str = "<scene>"
    shared: bool = True  # one [actuator] table for the three

    kind = "effector"

    @property
    def phases(self) -> tuple[float, ...]:
        return tuple(math.radians(p) for p in self.phases_deg)

    def to_dict(self) -> dict:
        act = lambda a: {k: getattr(a, k) for k in _ACTUATOR_KEYS}  # noqa: E731
        d: dict = {"name": self.name,
                   "effector": {"offset": self.offset, "phases_deg": list(self.phases_deg)},
                   "range": {"p_min": self.range.p_min, "p_max": self.range.p_max},
                   "outputs": {"jacobian": self.outputs.jacobian, "inverse": self.outputs.inverse},
                   "target": self.target.to_dict()}
        if self.shared:
            d["actuator"] = act(self.actuators[0])
        else:
            d["actuators"] = [act(a) for a in self.actuators]
        return d

    def changed(self, section: str | None = None, **changes: Any) -> "EffectorScene":
        """A copy with keys of one section (or top-level keys) changed, validated again."""
        data = self.to_dict()
        if section == "actuator" and not self.shared:
            raise ValueError("this scene has [[actuators]]: change data['actuators'][k] through to_dict()")
        if section == "target":
            data["target"] = target_changes(self.target, data["target"], changes)
        else:
            (data if section is None else data[section]).update(changes)
        return EffectorScene.from_dict(data, source=self.source)

    @staticmethod
    def from_dict(data: Mapping[str, Any], source: str = "<dict>") -> "EffectorScene":
        return _EffValidator(source).effector_scene(data)

    # ------------------------------------------------------------------ pieces
    def distinct(self) -> tuple[list[Actuator], tuple[int, int, int]]:
        """The distinct actuators and, per MPAM, the index of its actuator (identical ones share code)."""
        acts: list[Actuator] = []
        index = []
        for a in self.actuators:
            if a not in acts:
                acts.append(a)
            index.append(acts.index(a))
        return acts, tuple(index)  # type: ignore[return-value]

    def actuator_scenes(self) -> list[Scene]:
        """One internal single-actuator scene per distinct actuator: ``<name>_m<k>``, fields dl (+ ddl_dp)."""
        acts, _ = self.distinct()
        fields = ["dl", "ddl_dp"] if self.outputs.jacobian else ["dl"]
        out = []
        for k, a in enumerate(acts):
            data = {"name": f"{self.name}_m{k}",
                    "actuator": {key: getattr(a, key) for key in _ACTUATOR_KEYS},
                    "range": {"p_min": self.range.p_min, "p_max": self.range.p_max},
                    "outputs": {"fields": fields, "inverse": self.outputs.inverse},
                    "target": self.target.to_dict()}
            where = self.source if self.shared else f"{self.source} [[actuators]] #{self.actuators.index(a) + 1}"
            out.append(Scene.from_dict(data, source=where))
        return out


class _EffValidator(_Validator):
    """The single-actuator validator, with [actuator] messages renamed for [[actuators]] entries."""

    def __init__(self, source: str):
        super().__init__(source)
        self._act_section: str | None = None

    def fail(self, where: str, msg: str) -> SceneError:
        if self._act_section and where.startswith("[actuator]"):
            where = self._act_section + where[len("[actuator]"):]
        return super().fail(where, msg)

    def effector_scene(self, data: Mapping[str, Any]) -> EffectorScene:
        if not isinstance(data, Mapping):
            raise self.fail("", "must be a TOML table")
        unknown = sorted(set(data) - _SECTIONS)
        if unknown:
            raise self.fail(f"{unknown[0]}", f"is not a known key or section of an effector scene "
                                             f"(known: {', '.join(sorted(_SECTIONS))})")
        if "name" not in data:
            raise self.fail("name", "is missing")
        name = data["name"]
        if not isinstance(name, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,27}", name) or name in C_KEYWORDS:
            raise self.fail(f"name = {_fmt(name)}", "must be a C identifier: lower case letter, then up to 27 of "
                                                    "a-z 0-9 _ (the actuators' code is named <name>_m0, ...), "
                                                    "not a C keyword")
        if name_clash(name):
            raise self.fail(f"name = {_fmt(name)}", name_clash(name))
        for sec in ("effector", "range"):
            if sec not in data:
                raise self.fail(f"[{sec}]", "section is missing")
        has_one, has_many = "actuator" in data, "actuators" in data
        if has_one == has_many:
            raise self.fail("[actuator]", "an effector scene needs either one [actuator] table (shared by the "
                                          "three MPAMs) or an [[actuators]] array of three, not "
                                          + ("both" if has_one else "neither"))
        if has_one:
            a = self.actuator(data["actuator"])
            acts = (a, a, a)
        else:
            lst = data["actuators"]
            if not isinstance(lst, list) or len(lst) != 3:
                n = len(lst) if isinstance(lst, list) else type(lst).__name__
                raise self.fail("[[actuators]]", f"must be an array of exactly 3 tables, got {n}")
            got = []
            for k, d in enumerate(lst):
                self._act_section = f"[[actuators]] #{k + 1}"
                try:
                    got.append(self.actuator(d))
                finally:
                    self._act_section = None
            acts = tuple(got)
        offset, phases = self.effector(data["effector"], acts)
        rng = self.range(data["range"])
        out = self.eff_outputs(data.get("outputs", {}))
        tgt = self.target(data.get("target", {}))
        if tgt.real == "q15":
            raise self.fail("[target] real = 'q15'", "is for single actuators: an end-effector is built in float "
                            "or double (its kinematics need more than 16 bits)")
        return EffectorScene(name=name, actuators=acts, offset=offset, phases_deg=phases, range=rng,
                             outputs=out, target=tgt, source=self.source, shared=has_one)

    def effector(self, d: Mapping, acts) -> tuple[float, tuple[float, float, float]]:
        s = "effector"
        self.table(d, s, ("offset", "phases_deg"), ("offset",))
        offset = self.number(s, d, "offset")
        if offset <= 0:
            raise self.fail(f"[{s}] offset = {_fmt(offset)}", "must be above 0 (m, distance of each MPAM's axis "
                                                              "from the backbone axis)")
        if offset > 1.0:
            raise self.fail(f"[{s}] offset = {_fmt(offset)}", "must be at most 1 m")
        ph = d.get("phases_deg", list(DEFAULT_PHASES))
        if (not isinstance(ph, list) or len(ph) != 3
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in ph)):
            raise self.fail(f"[{s}] phases_deg = {_fmt(ph)}", "must be a list of 3 finite angles (degrees)")
        ph = tuple(float(x) for x in ph)
        # the MPAMs may not overlap: their axes at least r_b_j + r_b_k apart
        for j in range(3):
            for k in range(j + 1, 3):
                sep = abs((ph[j] - ph[k] + 180.0) % 360.0 - 180.0)
                dist = 2 * offset * math.sin(math.radians(sep) / 2)
                need = acts[j].r_b + acts[k].r_b
                if dist < need * (1 - 1e-9):
                    shown = _fmt_bound(dist, need)  # the two printed on the sides they are on
                    raise self.fail(f"[{s}] phases_deg = {_fmt(list(ph))}",
                                    f"puts MPAMs {j + 1} and {k + 1} {shown} m apart at offset = "
                                    f"{_fmt(offset)} m: they would overlap (their braids need "
                                    f"r_b + r_b = {_fmt_bound(need, float(shown))} m; with phases 120 deg apart "
                                    f"the offset must be at least {_fmt_bound(need / math.sqrt(3), offset)} m)")
        return offset, ph  # type: ignore[return-value]

    def eff_outputs(self, d: Mapping) -> EffectorOutputs:
        s = "outputs"
        self.table(d, s, ("jacobian", "inverse"))
        vals = {}
        for key in ("jacobian", "inverse"):
            v = d.get(key, True)
            if not isinstance(v, bool):
                raise self.fail(f"[{s}] {key} = {_fmt(v)}", "must be true or false")
            vals[key] = v
        return EffectorOutputs(**vals)


def is_effector_data(data: Any) -> bool:
    """True for a TOML table that describes an effector scene (it has an [effector] table)."""
    return isinstance(data, Mapping) and "effector" in data


