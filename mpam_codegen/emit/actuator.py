"""The actuator's C: header and source of one scene from its tier's data (the only writer of its C text).

:func:`emit_scene` computes, from the scene, the model and the tier, an
:class:`ActuatorCode`: plain data (names, formatted numbers, exact C literals,
array sizes, which stage functions exist, the CasADi internals as cleaned C).
:func:`render_actuator` renders it with the templates ``actuator.h.j2`` and
``actuator.c.j2`` (``actuator_inverse.c.j2``, ``actuator_surrogate.c.j2``),
either as ``<name>.h`` / ``<name>.c`` or, for the end-effector, as a static
block inside another file with the CasADi internals under a symbol prefix.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpam_codegen.emit import casadi_c as emit
from mpam_codegen.emit import q15 as emit_q15
from mpam_codegen.emit.render import render
from mpam_codegen.physics.model import Model, round_up
from mpam_codegen.spec import Scene, SceneError, contract
from mpam_codegen.tiers import Tier, make_tier
from mpam_codegen.tiers.surrogate import PiecewiseFit
from mpam_codegen.version import __version__


@dataclass(frozen=True)
class InversePiece:
    """One branch of ``<name>_inverse``: a pressure interval and how p is found from dl on it."""

    stage: int  # 0: closed form p = dl / (l0 eps0); 1: the tier's explicit inverse (a CasADi function)
    final: bool  # the last piece is taken without testing dl
    dl_lo: str  # C literals: the displacements the piece reaches (tested when not final)
    dl_hi: str
    p_lo: str  # C literals: the piece's pressure interval (p is clamped to it)
    p_hi: str
    k_inv: str | None = None  # stage 0: 1 / (l0 eps0); None when nu = 0.5 (dl = 0 all through stage 0)
    fn: str | None = None  # stage 1: the CasADi function (dl) -> (p, v)
    sz_arg: int = 0
    sz_res: int = 0
    sz_iw: int = 0
    sz_w: int = 0


@dataclass(frozen=True)
class SurrogateTable:
    """One piecewise polynomial of the surrogate's contact stage, as the table and the evaluation need it."""

    field: str  # the value field (the table is <name>_sur_<field>)
    deriv: str | None  # its derivative field, evaluated from the same coefficients
    K: int  # pieces
    n: int  # degree
    a_txt: str  # interval, for the comment
    b_txt: str
    rows: tuple[tuple[str, ...], ...]  # per piece, the n + 1 coefficients as C literals, low order first
    a_lit: str  # interval start and K / (b - a), C literals
    scale_lit: str
    res_value: int | None  # output slot of the value (None: not an output)
    res_deriv: int | None  # output slot of the derivative


@dataclass(frozen=True)
class ActuatorCode:
    """Everything the actuator templates print: plain data, equal for equal emissions, picklable."""

    name: str
    real: str  # "float" or "double"
    version: str
    # ---- the header's comment block
    actuator_txt: tuple[str, str]  # geometry and material, two lines
    law: str
    p_min_txt: str
    p_max_txt: str
    pc_txt: str
    betac_txt: str
    block_txt: str
    tier_txt: str  # the tier's own description (Tier.describe)
    choice_txt: str | None  # tier = "auto": what it chose and why
    grid_txt: str
    errors: tuple[tuple[str, str], ...] | None  # (field, normalized error, 2 digits rounded up)
    # ---- the header's C
    fields: tuple[str, ...]
    p_min_lit: str
    p_max_lit: str
    pc_lit: str | None  # None: the range never reaches contact (P_C is then P_MAX, never reached)
    inverse: bool
    dl_min_lit: str | None
    dl_max_lit: str | None
    # ---- the source
    casadi_code: str  # CasADi's generated internals, cleaned (casadi_c.casadi_code)
    casadi_aliases: tuple[str, ...]  # the casadi_* names it maps through CASADI_PREFIX
    real_max: str
    sz_arg: int
    sz_res: int
    sz_iw: int
    sz_w: int
    dispatch: str  # "both" (stage by P_C), "s0" or "s1" (the range lies in one stage)
    s0_fn: str
    s1_fn: str
    surrogate: tuple[SurrogateTable, ...]  # the contact stage as tables, or () when it is CasADi's
    inv_p_at_min: str | None  # inverse: *p_i for dl below DL_MIN / above DL_MAX
    inv_p_at_max: str | None
    inv_pieces: tuple[InversePiece, ...]


@dataclass
class Emitted:
    scene: Scene
    model: Model
    tier: Tier
    header: str
    source: str
    errors: dict[str, float] | None = None
    code: "ActuatorCode | emit_q15.Q15Code | None" = None  # the data header and source were rendered from
    errors_lsb: dict[str, float] | None = None  # q15 builds: the errors in LSB of each field

    def manifest(self) -> dict:
        return manifest(self)


def _lit(x: float, real: str) -> str:
    return emit.c_literal(x, real)


def _round_up_real(x: float, real: str) -> float:
    return round_up(x, np.float32) if real == "float" else float(x)


def _inverse_pieces(scene: Scene, model: Model) -> dict:
    """Pressure pieces of the range and the displacements they reach (double model)."""
    c = model.const
    lo, hi = scene.range.p_min, scene.range.p_max
    pieces = {}
    if lo < c.P_c:
        p0lo, p0hi = lo, min(c.P_c, hi)
        d = model.forward(np.array([p0lo, p0hi]))["dl"] if p0hi < c.P_c else np.array(
            [model.forward(np.array([p0lo]))["dl"][0], c.eps0 * c.P_c * model.act.l0])
        pieces["s0"] = (p0lo, p0hi, float(min(d)), float(max(d)))
    if model.has_contact and hi >= c.P_c:
        p1lo = max(c.P_c, lo)
        d = model.forward(np.array([p1lo, hi]))["dl"]
        pieces["s1"] = (p1lo, hi, float(min(d)), float(max(d)))
    return pieces


def _inverse_data(scene: Scene, model: Model, tier: Tier) -> tuple[dict, tuple[InversePiece, ...]]:
    """The numbers of <name>_inverse: DL_MIN / DL_MAX, the pressures at the ends, the pieces."""
    real = scene.target.real
    none = {"dl_min_lit": None, "dl_max_lit": None, "inv_p_at_min": None, "inv_p_at_max": None}
    if not scene.outputs.inverse:
        return none, ()
    L = lambda x: _lit(x, real)  # noqa: E731
    pieces = _inverse_pieces(scene, model)
    ends = []
    for key, (plo, phi, dlo, dhi) in pieces.items():
        dl_plo, dl_phi = (model.forward(np.array([plo, phi]))["dl"]) if key == "s1" else (
            model.act.l0 * model.const.eps0 * plo, model.act.l0 * model.const.eps0 * phi)
        ends += [(float(dl_plo), plo), (float(dl_phi), phi)]
    dl_min = min(e[0] for e in ends)
    dl_max = max(e[0] for e in ends)
    p_at_min = min(p for d, p in ends if d == dl_min)
    p_at_max = min(p for d, p in ends if d == dl_max)
    last = list(pieces)[-1]
    out = []
    for key, (plo, phi, dlo, dhi) in pieces.items():
        common = {"final": key == last, "dl_lo": L(dlo), "dl_hi": L(dhi), "p_lo": L(plo), "p_hi": L(phi)}
        if key == "s0":
            k = model.act.l0 * model.const.eps0
            out.append(InversePiece(0, k_inv=L(1.0 / k) if k > 0 else None, **common))
        else:
            f = tier.inv1
            out.append(InversePiece(1, fn=f.name(), sz_arg=max(f.sz_arg(), 1), sz_res=max(f.sz_res(), 2),
                                    sz_iw=max(f.sz_iw(), 1), sz_w=max(f.sz_w(), 1), **common))
    nums = {"dl_min_lit": L(dl_min), "dl_max_lit": L(dl_max), "inv_p_at_min": L(p_at_min),
            "inv_p_at_max": L(p_at_max)}
    return nums, tuple(out)


def _surrogate_tables(fits: list[PiecewiseFit], fields: tuple[str, ...], real: str) -> tuple[SurrogateTable, ...]:
    L = lambda x: _lit(x, real)  # noqa: E731
    idx = {k: i for i, k in enumerate(fields)}
    return tuple(SurrogateTable(
        field=f.field, deriv=f.deriv, K=f.K, n=f.n, a_txt=f"{f.a:.9g}", b_txt=f"{f.b:.9g}",
        rows=tuple(tuple(L(x) for x in row) for row in f.coef), a_lit=L(f.a), scale_lit=L(f.scale),
        res_value=idx.get(f.field), res_deriv=idx.get(f.deriv) if f.deriv else None) for f in fits)


def _fmt_err(e: float) -> str:
    """Two significant digits, rounded up (a bound, not an estimate)."""
    if e == 0:
        return "0"
    exp = math.floor(math.log10(e))
    mant = math.ceil(e / 10 ** (exp - 1) - 1e-9)  # 10..100
    if mant >= 100:
        mant, exp = 10, exp + 1
    return f"{mant / 10:.1f}e{exp:+03d}"


def emit_scene(scene: Scene, model: Model | None = None, tier: Tier | None = None,
               errors: dict[str, float] | None = None, grid_size: int | None = None,
               choice: str | None = None, errors_lsb: dict[str, float] | None = None) -> Emitted:
    """Render the header and source of one scene (pure: writes nothing)."""
    if scene.actuator.model != "force-balance":
        raise SceneError(f"{scene.source}: [actuator] model = {scene.actuator.model!r} is Python only: "
                         "C is generated for model = \"force-balance\"")
    model = model or Model(scene)
    tier = tier or make_tier(scene, model)
    if scene.target.real == "q15":  # 16-bit fixed point: its own templates (docs/q15.md)
        code = emit_q15.q15_code(scene, model, tier, __version__, errors, errors_lsb, grid_size, choice)
        header, source = emit_q15.render_q15(code)
        return Emitted(scene, model, tier, header, source, errors, code, errors_lsb)
    name, real = scene.name, scene.target.real
    c, a = model.const, model.act
    lo, hi = scene.range.p_min, scene.range.p_max
    use_s0 = lo < c.P_c
    use_s1 = tier.has_s1 and hi >= c.P_c
    fwd_funs = ([tier.s0] if use_s0 else []) + ([tier.s1] if use_s1 and tier.s1 is not None else [])
    surrogate = _surrogate_tables(tier.s1_fits, scene.outputs.fields, real) if use_s1 and tier.s1_fits else ()
    inv_nums, inv_pieces = _inverse_data(scene, model, tier)
    all_funs = list(fwd_funs)
    if scene.outputs.inverse and use_s1 and tier.inv1 is not None:
        all_funs.append(tier.inv1)
    sz = lambda attr, least: max([least] + [getattr(f, attr)() for f in fwd_funs])  # noqa: E731
    pc_real = _round_up_real(c.P_c, real) if math.isfinite(c.P_c) else None
    data = dict(
        name=name, real=real, version=__version__,
        actuator_txt=(f"E = {a.E:g} Pa, nu = {a.nu:g}, r_i = {a.r_i:g} m, r_b = {a.r_b:g} m, gap = {a.gap:g} m,",
                      f"alpha = {a.alpha_deg:g} deg, l0 = {a.l0:g} m, k1 = {a.k1:g}, k2 = {a.k2:g} m"),
        law=a.model, p_min_txt=f"{lo:g}", p_max_txt=f"{hi:g}", pc_txt=f"{c.P_c:.9g}", betac_txt=f"{c.beta_c:.9g}",
        block_txt=f"{c.beta_lock:.9g}" if c.beta_lock is not None else "none",
        tier_txt=tier.describe(), choice_txt=choice or None,
        grid_txt=f"{grid_size:,}" if grid_size else "no",
        errors=tuple((k, _fmt_err(errors[k])) for k in scene.outputs.fields) if errors else None,
        fields=scene.outputs.fields, p_min_lit=_lit(lo, real), p_max_lit=_lit(hi, real),
        pc_lit=_lit(pc_real, real) if pc_real is not None else None, inverse=scene.outputs.inverse,
        real_max="FLT_MAX" if real == "float" else "DBL_MAX",
        sz_arg=sz("sz_arg", 1), sz_res=sz("sz_res", len(scene.outputs.fields)), sz_iw=sz("sz_iw", 1),
        sz_w=sz("sz_w", 1),
        dispatch="both" if use_s0 and use_s1 else ("s1" if use_s1 else "s0"),
        s0_fn=tier.s0.name(), s1_fn=tier.s1.name() if tier.s1 is not None else f"{name}_s1",
        surrogate=surrogate, inv_pieces=inv_pieces, **inv_nums,
    )
    # the CasADi cleanup keeps what the wrapper references
    wrapper = render("actuator_wrapper.c.j2", a=ActuatorCode(casadi_code="", casadi_aliases=(), **data), static=False)
    casadi_code = emit.casadi_code(all_funs, name, real, wrapper)
    code = ActuatorCode(casadi_code=casadi_code, casadi_aliases=emit.casadi_aliases(casadi_code), **data)
    header, source = render_actuator(code)
    return Emitted(scene, model, tier, header, source, errors, code)


def render_actuator(code: ActuatorCode, static: bool = False, casadi_prefix: str | None = None) -> tuple[str, str]:
    """(header, source) of one actuator.

    ``static``: a block inside another translation unit (the end-effector's): no
    ``#include`` of its own header, ``<name>_forward`` / ``_inverse`` static, its
    macros for CasADi undefined at its end.  ``casadi_prefix``: the CasADi internals'
    names start with it (CasADi's ``CODEGEN_PREFIX``), so several blocks share one file.
    """
    ctx = {"a": code, "static": static, "casadi_prefix": casadi_prefix}
    return render("actuator.h.j2", **ctx), render("actuator.c.j2", **ctx)


def _value(lit: str | None) -> float | None:
    """The number an exact C literal of :func:`casadi_c.c_literal` stands for."""
    return None if lit is None else float(lit[:-1] if lit.endswith("f") else lit)


def manifest(em: Emitted) -> dict:
    """The build's facts as plain data (``<name>.json``; :func:`mpam_codegen.spec.contract.read_manifest`)."""
    a, sc = em.code, em.scene
    if isinstance(a, emit_q15.Q15Code):
        return emit_q15.q15_manifest(a, sc, em.tier)
    return {
        "manifest": contract.MANIFEST_VERSION, "kind": "actuator", "name": a.name,
        "generator": f"mpam_codegen {a.version}", "scene": sc.to_dict(),
        "real": a.real, "mcu": sc.target.mcu, "fields": list(a.fields), "inverse": a.inverse,
        "p_min": _value(a.p_min_lit), "p_max": _value(a.p_max_lit), "p_c": _value(a.pc_lit),
        "dl_min": _value(a.dl_min_lit), "dl_max": _value(a.dl_max_lit),
        "status": dict(contract.STATUS),
        "tier": em.tier.name, "tier_description": a.tier_txt, "choice": a.choice_txt,
        "errors": {k: float(v) for k, v in a.errors} if a.errors else None,
        "error_grid": a.grid_txt,
    }


def files(em) -> list[tuple[str, str]]:
    """What a build writes for one scene (actuator or effector): ``<name>.h``, ``<name>.c``, ``<name>.json``."""
    name = em.scene.name
    return [(f"{name}.h", em.header), (f"{name}.c", em.source),
            (contract.manifest_file("", name).name, contract.manifest_text(em.manifest()))]


def write(em, out_dir: Path) -> list[Path]:
    """Write :func:`files` into a scratch folder (the pipeline writes its results atomically instead)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for fname, text in files(em):
        (out_dir / fname).write_text(text, encoding="utf-8")
        paths.append(out_dir / fname)
    return paths
