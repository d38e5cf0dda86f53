"""The C of a ``real = "q15"`` scene: header and source from the q15 tier's tables (docs/q15.md).

:func:`q15_code` turns the tier's data (:mod:`mpam_codegen.tiers.q15`) into a :class:`Q15Code`
of plain data (names, integer tables, exact literals); the templates ``actuator_q15.h.j2`` and
``actuator_q15.c.j2`` print it.  :func:`q15_manifest` is the build manifest of such a build.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from mpam_codegen.emit import casadi_c as emit
from mpam_codegen.emit.render import render
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import Scene, contract
from mpam_codegen.tiers.q15 import CODE_MAX, CODES, Q15Tier, inverse_data

#: The status codes a q15 build returns (spec/contract.py, the one table).
Q15_STATUS = contract.Q15_STATUS

UNITS = {"dl": "m", "beta": "rad", "dr": "m", "p_o": "Pa", "ddl_dp": "m/Pa", "dbeta_dp": "rad/Pa"}


@dataclass(frozen=True)
class Q15Lerp:
    """One field on one segment: a table (``name`` of the C array) or a constant."""

    field: str
    table: str | None  # the C array, None for a constant
    rows: tuple[str, ...] = ()  # the knots, 16 to a line
    size: int = 0
    const: int = 0


@dataclass(frozen=True)
class Q15SegmentCode:
    stage: int
    lo: int
    hi: int
    shift: int
    fields: tuple[Q15Lerp, ...]


@dataclass(frozen=True)
class Q15InversePiece:
    stage: int
    lo: int
    hi: int
    dl_min: int
    dl_max: int
    rising: bool
    final: bool


@dataclass(frozen=True)
class Q15Code:
    """Everything the q15 templates print: plain data, equal for equal emissions, picklable."""

    name: str
    version: str
    real: str  # "q15"
    actuator_txt: tuple[str, str]
    law: str
    p_min_txt: str
    p_max_txt: str
    pc_txt: str
    betac_txt: str
    block_txt: str
    tier_txt: str
    choice_txt: str | None
    fields: tuple[str, ...]
    units: tuple[tuple[str, str], ...]
    scales: tuple[tuple[str, str], ...]  # (field, exact float literal)
    scale_txt: tuple[tuple[str, str], ...]  # (field, %.6g for the comment)
    p_min_lit: str
    p_max_lit: str
    pc_lit: str | None
    pa_per_code_lit: str
    code_c: int  # first code in contact (65536: none)
    segments: tuple[Q15SegmentCode, ...]
    lerp_shifts: tuple[int, ...]  # one interpolation helper each: 8 (pieces of <= 256 codes), 9, 10
    errors: tuple[tuple[str, str, str], ...] | None  # (field, normalized, LSB) measured
    budget: tuple[tuple[str, str], ...]  # (field, max_error in LSB of that field)
    max_error_txt: str
    grid_txt: str
    ranges_txt: tuple[str, ...]  # the range analysis, one line per segment and field
    table_bytes: int
    inverse: bool
    dl_min_raw: int | None
    dl_max_raw: int | None
    dl_min_lit: str | None
    dl_max_lit: str | None
    inv_code_at_min: int | None
    inv_code_at_max: int | None
    inv_pieces: tuple[Q15InversePiece, ...]


def _fmt_err(e: float) -> str:
    """Two significant digits, rounded up (a bound, not an estimate)."""
    if e == 0:
        return "0"
    exp = math.floor(math.log10(e))
    mant = math.ceil(e / 10 ** (exp - 1) - 1e-9)
    if mant >= 100:
        mant, exp = 10, exp + 1
    return f"{mant / 10:.1f}e{exp:+03d}"


def _fmt_lsb(x: float) -> str:
    """LSB to two decimals, rounded up."""
    return f"{math.ceil(x * 100 - 1e-9) / 100:.2f}"


def q15_code(scene: Scene, model: Model, tier: Q15Tier, version: str, errors: dict | None = None,
             errors_lsb: dict | None = None, grid_size: int | None = None, choice: str | None = None) -> Q15Code:
    name = scene.name
    a, c = model.act, model.const
    L = lambda x: emit.c_literal(x, "float")  # noqa: E731
    segs = []
    for seg in tier.segments:
        fl = []
        for k in tier.fields:
            t = seg.table(k)
            if len(t) == 1:
                fl.append(Q15Lerp(k, None, const=t[0]))
            else:
                rows = tuple(", ".join(str(v) for v in t[j:j + 16]) for j in range(0, len(t), 16))
                fl.append(Q15Lerp(k, f"{name}_s{seg.stage}_{k}", rows, len(t)))
        segs.append(Q15SegmentCode(seg.stage, seg.lo, seg.hi, seg.shift, tuple(fl)))
    ranges = []
    for seg in tier.segments:
        for k, r in seg.ranges:
            if len(seg.table(k)) == 1:
                ranges.append(f"stage {seg.stage} {k:<9} constant {r.knot_min}")
            else:
                ranges.append(f"stage {seg.stage} {k:<9} knots [{r.knot_min}, {r.knot_max}], |b - a| <= {r.diff_max}, "
                              f"|d f + h/2| <= {r.prod_max}, out [{r.out_min}, {r.out_max}]")
    inv = inverse_data(tier) if scene.outputs.inverse else None
    dl_scale = tier.scale("dl") if "dl" in tier.fields else None
    if scene.outputs.inverse and dl_scale is None:
        raise ValueError(f"{scene.source}: a q15 inverse needs dl among the fields")
    pc_ok = math.isfinite(c.P_c)
    return Q15Code(
        name=name, version=version, real="q15",
        actuator_txt=(f"E = {a.E:g} Pa, nu = {a.nu:g}, r_i = {a.r_i:g} m, r_b = {a.r_b:g} m, gap = {a.gap:g} m,",
                      f"alpha = {a.alpha_deg:g} deg, l0 = {a.l0:g} m, k1 = {a.k1:g}, k2 = {a.k2:g} m"),
        law=a.model, p_min_txt=f"{scene.range.p_min:g}", p_max_txt=f"{scene.range.p_max:g}",
        pc_txt=f"{c.P_c:.9g}", betac_txt=f"{c.beta_c:.9g}",
        block_txt=f"{c.beta_lock:.9g}" if c.beta_lock is not None else "none",
        tier_txt=tier.describe(), choice_txt=choice or None, fields=tier.fields,
        units=tuple((k, UNITS[k]) for k in tier.fields),
        scales=tuple((f.name, L(f.scale)) for f in tier.q15_fields),
        scale_txt=tuple((f.name, f"{f.scale:.6g}") for f in tier.q15_fields),
        p_min_lit=L(scene.range.p_min), p_max_lit=L(scene.range.p_max), pc_lit=L(c.P_c) if pc_ok else None,
        pa_per_code_lit=L((scene.range.p_max - scene.range.p_min) / CODE_MAX),
        code_c=tier.code_c, segments=tuple(segs), lerp_shifts=tuple(sorted({max(s.shift, 8) for s in tier.segments})),
        errors=tuple((k, _fmt_err(errors[k]), _fmt_lsb(errors_lsb[k])) for k in tier.fields) if errors else None,
        budget=tuple((f.name, f"{scene.target.max_error * f.max_abs / f.scale:.2f}") for f in tier.q15_fields),
        max_error_txt=f"{scene.target.max_error:g}",
        grid_txt=f"{grid_size:,}" if grid_size else "no", ranges_txt=tuple(ranges), table_bytes=tier.table_bytes,
        inverse=scene.outputs.inverse,
        dl_min_raw=inv.dl_min if inv else None, dl_max_raw=inv.dl_max if inv else None,
        dl_min_lit=L(inv.dl_min * dl_scale) if inv else None, dl_max_lit=L(inv.dl_max * dl_scale) if inv else None,
        inv_code_at_min=inv.code_at_min if inv else None, inv_code_at_max=inv.code_at_max if inv else None,
        inv_pieces=tuple(Q15InversePiece(pc.stage, pc.lo, pc.hi, pc.dl_min, pc.dl_max, pc.rising,
                                         k == len(inv.pieces) - 1) for k, pc in enumerate(inv.pieces)) if inv else (),
    )


def render_q15(code: Q15Code) -> tuple[str, str]:
    """(header, source) of a q15 build."""
    ctx = {"a": code, "codes": CODES, "code_max": CODE_MAX, "q15_status": Q15_STATUS}
    return render("actuator_q15.h.j2", **ctx), render("actuator_q15.c.j2", **ctx)


def q15_manifest(code: Q15Code, scene: Scene, tier: Q15Tier) -> dict:
    """The build manifest of a q15 build (the float keys where they mean the same, and ``q15``)."""
    val = lambda lit: None if lit is None else float(lit[:-1])  # noqa: E731
    return {
        "manifest": contract.MANIFEST_VERSION, "kind": "actuator", "name": code.name,
        "generator": f"mpam_codegen {code.version}", "scene": scene.to_dict(),
        "real": "q15", "mcu": scene.target.mcu, "fields": list(code.fields), "inverse": code.inverse,
        "p_min": val(code.p_min_lit), "p_max": val(code.p_max_lit), "p_c": val(code.pc_lit),
        "dl_min": val(code.dl_min_lit), "dl_max": val(code.dl_max_lit),
        "status": dict(Q15_STATUS),
        "tier": tier.name, "tier_description": code.tier_txt, "choice": code.choice_txt,
        "errors": {k: float(v) for k, v, _ in code.errors} if code.errors else None,
        "error_grid": code.grid_txt,
        "q15": {
            "codes": CODES, "code_c": code.code_c,
            "scales": {k: float(v[:-1]) for k, v in code.scales},
            "errors_lsb": {k: float(x) for k, _, x in code.errors} if code.errors else None,
            "budget_lsb": {k: float(v) for k, v in code.budget},
            "dl_min_raw": code.dl_min_raw, "dl_max_raw": code.dl_max_raw,
            "table_bytes": code.table_bytes,
            "segments": [{"stage": s.stage, "lo": s.lo, "hi": s.hi, "shift": s.shift,
                          "ranges": {k: r.as_dict() for k, r in s.ranges}} for s in tier.segments],
        },
    }
