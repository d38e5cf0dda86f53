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

    stage: int  # 0: closed form p = dl / (l0 eps0); 1: the tier's explicit inverse, then the search
    final: bool  # the last piece is taken without testing dl
    dl_lo: str  # C literals: the displacements the piece reaches (tested when not final)
    dl_hi: str
    p_lo: str  # C literals: the piece's pressure interval (p is clamped to it)
    p_hi: str
    k_inv: str | None = None  # stage 0: 1 / (l0 eps0); None when nu = 0.5 (dl = 0 all through stage 0)
    fn: str | None = None  # stage 1: the CasADi function (dl) -> (p, v): the search's first guess
    sz_arg: int = 0
    sz_res: int = 0
    sz_iw: int = 0
    sz_w: int = 0
    key_dl_lo: str = ""  # order keys (integer literals) of dl_lo, dl_hi, p_lo, p_hi
    key_dl_hi: str = ""
    key_p_lo: str = ""
    key_p_hi: str = ""
    rising: bool = False  # stage 1: the forward's dl rises with p on this piece (alpha above the lock)
    test_lo: bool = True  # not final: k >= key_dl_lo is tested (False: implied by k >= KEY_DL_MIN)
    test_hi: bool = True  # not final: k <= key_dl_hi is tested (False: implied by k <= KEY_DL_MAX)
    window: str = ""  # stage 1: keys either side of the first guess the search brackets first (integer literal)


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
class NodeTableCode:
    """The newton tier's node table (tiers/newton_table.py) as its template prints it."""

    K: int  # K + 1 rows
    width: int
    columns: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]  # C literals
    p_lo_txt: str
    p_hi_txt: str
    p_lo_lit: str
    scale_lit: str
    fn: str  # the CasADi function of (p, row)
    sz_arg: int
    kx_lit: str | None = None  # nodes even in s / (s + kx) (None: even in p)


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
    error_how: str | None  # how the figures were obtained (the header's sentence before them)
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
    # ---- bit patterns: the wrapper classifies inputs by integer order keys (no flag changes them)
    uint_t: str  # "uint32_t" / "uint64_t"
    sint_t: str  # "int32_t" / "int64_t"
    mag_mask: str  # all bits but the sign, as an unsigned literal
    sign_mask: str
    key_inf: str  # the key of +Inf: |key| >= it is NaN or Inf
    key_p_min: str
    key_p_max: str
    key_p_c: str | None
    key_dl_min: str | None
    key_dl_max: str | None
    s1_sz_res: int  # the contact stage's result slots (the inverse's search calls it for dl alone)
    s1_dl_slot: int | None  # its dl output (None: no contact stage or no inverse)
    step_cap: str  # the inverse's search: its steps stop doubling here (no overflow of the key type)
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
    nodes: NodeTableCode | None = None  # the newton tier's first guess (its C entry is s1_fn)

    @property
    def zero(self) -> str:
        """0 as a literal of the real type (MISRA C:2012 rule 10.3: no int assigned to a real)."""
        return "0.0f" if self.real == "float" else "0.0"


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


def real_key(x: float, real: str) -> int:
    """The order key of ``x`` in the real type (as the emitted ``<name>_key``): integers in the order
    of the reals, +0 and -0 both 0."""
    ft, ut = (np.float32, np.uint32) if real == "float" else (np.float64, np.uint64)
    b = int(np.array([x], dtype=ft).view(ut)[0])
    sign = 1 << (31 if real == "float" else 63)
    return -(b & (sign - 1)) if b & sign else b


def key_lit(x: float, real: str) -> str:
    """:func:`real_key` as a C integer literal of the key type: unsuffixed, so that its type is the
    smallest of int, long, long long that holds it (MISRA C:2012 rule 10.3: no wider type)."""
    return f"{real_key(x, real)}"


def _below(x: float, real: str) -> float:
    """The largest value of the real type below ``x`` (itself of the real type)."""
    ft = np.float32 if real == "float" else np.float64
    return float(np.nextafter(ft(x), ft(-np.inf)))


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


def inverse_ends(scene: Scene, model: Model) -> dict[str, tuple[float, float, float, float]]:
    """Per stage the range reaches: (p at its start, p at its end, dl there, dl there).

    The pressures are those of the real type the forward is evaluated at: stage 0 ends at the
    largest real below P_C (the forward's stage test is ``p >= P_C``), stage 1 starts at P_C
    (rounded up, as the header's P_C).  The displacements are the double model's; a build
    replaces them by the emitted forward's own (:func:`emit_scene`'s ``dl_ends``).
    """
    c, real = model.const, scene.target.real
    ft = np.float32 if real == "float" else np.float64
    lo, hi = float(ft(scene.range.p_min)), float(ft(scene.range.p_max))
    out = {}
    if scene.range.p_min < c.P_c:
        p0hi = hi if scene.range.p_max < c.P_c else _below(_round_up_real(c.P_c, real), real)
        p0hi = max(p0hi, lo)
        k = model.act.l0 * c.eps0
        out["s0"] = (lo, p0hi, k * lo, k * p0hi)
    if model.has_contact and scene.range.p_max >= c.P_c:
        p1lo = max(_round_up_real(c.P_c, real), lo)
        d = model.forward(np.array([max(c.P_c, scene.range.p_min), scene.range.p_max]))["dl"]
        out["s1"] = (p1lo, hi, float(d[0]), float(d[1]))
    return out


#: Keys either side of the corrected first guess the inverse's search brackets first.
SEARCH_WINDOW = 16


def search_window(scene: Scene, model: Model) -> int:
    """Keys either side of the search's corrected guess that hold the answer: one Newton step on the
    emitted forward's own dl, with the exact model's dp/ddl, leaves the rounding of dl (a key or two)
    and the forward's slope error (1e-6 of the step).  A performance parameter only: an answer
    outside the window is found all the same (by doubling steps)."""
    return SEARCH_WINDOW


def _inverse_data(scene: Scene, model: Model, tier: Tier,
                  dl_ends: dict | None = None) -> tuple[dict, tuple[InversePiece, ...]]:
    """The numbers of <name>_inverse: DL_MIN / DL_MAX, the pressures at the ends, the pieces.

    ``dl_ends`` (from :func:`inverse_ends`, with the displacements the emitted forward computes at
    those pressures) makes DL_MIN / DL_MAX and the pieces' ranges the forward's own; without it
    they are the double model's.  On each stage the forward's dl is monotone (checked over every
    float by ``verify``), so its extremes are at the stage's ends.
    """
    real = scene.target.real
    none = {"dl_min_lit": None, "dl_max_lit": None, "inv_p_at_min": None, "inv_p_at_max": None,
            "key_dl_min": None, "key_dl_max": None}
    if not scene.outputs.inverse:
        return none, ()
    L = lambda x: _lit(x, real)  # noqa: E731
    K = lambda x: key_lit(x, real)  # noqa: E731
    pieces = dl_ends or inverse_ends(scene, model)
    ft = np.float32 if real == "float" else np.float64
    ends = []
    for key, (plo, phi, dl_plo, dl_phi) in pieces.items():
        ends += [(float(ft(dl_plo)), plo), (float(ft(dl_phi)), phi)]
    dl_min = min(e[0] for e in ends)
    dl_max = max(e[0] for e in ends)
    p_at_min = min(p for d, p in ends if d == dl_min)
    p_at_max = min(p for d, p in ends if d == dl_max)
    last = list(pieces)[-1]
    out = []
    for key, (plo, phi, dl_plo, dl_phi) in pieces.items():
        dlo, dhi = float(ft(min(dl_plo, dl_phi))), float(ft(max(dl_plo, dl_phi)))
        common = {"final": key == last, "dl_lo": L(dlo), "dl_hi": L(dhi), "p_lo": L(plo), "p_hi": L(phi),
                  "key_dl_lo": K(dlo), "key_dl_hi": K(dhi), "key_p_lo": K(plo), "key_p_hi": K(phi)}
        # A test the range checks before it already imply is left out (cppcheck: a condition that is
        # always true, knownConditionTrueFalse); one of the two stays, so the later pieces stay reachable.
        lo_implied = real_key(dlo, real) <= real_key(dl_min, real)
        hi_implied = real_key(dhi, real) >= real_key(dl_max, real)
        common["test_lo"] = not lo_implied or hi_implied
        common["test_hi"] = not hi_implied
        if key == "s0":
            k = model.act.l0 * model.const.eps0
            out.append(InversePiece(0, k_inv=L(1.0 / k) if k > 0 else None, **common))
        else:
            f = tier.inv1
            out.append(InversePiece(1, fn=f.name(), sz_arg=max(f.sz_arg(), 1), sz_res=max(f.sz_res(), 2),
                                    sz_iw=max(f.sz_iw(), 1), sz_w=max(f.sz_w(), 1), rising=dl_phi > dl_plo,
                                    window=f"{search_window(scene, model)}",
                                    **common))
    nums = {"dl_min_lit": L(dl_min), "dl_max_lit": L(dl_max), "inv_p_at_min": L(p_at_min),
            "inv_p_at_max": L(p_at_max), "key_dl_min": K(dl_min), "key_dl_max": K(dl_max)}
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
               choice: str | None = None, dl_ends: dict | None = None, error_how: str | None = None,
               errors_lsb: dict[str, float] | None = None) -> Emitted:
    """Render the header and source of one scene (pure: writes nothing).

    ``errors``: the normalized error per field the header states (rounded up to two digits);
    ``error_how``: how they were obtained (default: measured on ``grid_size`` pressures against
    the mpmath reference).  ``dl_ends``: :func:`inverse_ends` with the emitted forward's own
    displacements (DL_MIN, DL_MAX and the inverse's pieces then are the forward's).
    ``errors_lsb``: a q15 build's errors in LSB of each field (docs/q15.md).
    """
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
    s1_outputs = tier.s1_outputs() if use_s1 else ()
    surrogate = _surrogate_tables(tier.s1_fits, s1_outputs, real) if use_s1 and tier.s1_fits else ()
    nodes = None
    if use_s1 and tier.s1_nodes is not None:
        nt = tier.s1_nodes
        nodes = NodeTableCode(K=nt.K, width=len(nt.rows[0]), columns=tuple(nt.columns),
                              rows=tuple(tuple(_lit(x, real) for x in r) for r in nt.rows),
                              p_lo_txt=f"{nt.p_lo:.9g}", p_hi_txt=f"{nt.p_hi:.9g}", p_lo_lit=_lit(nt.p_lo, real),
                              scale_lit=_lit(nt.scale, real), fn=tier.s1.name(), sz_arg=max(tier.s1.sz_arg(), 2),
                              kx_lit=_lit(nt.kx, real) if nt.kx else None)
    inv_nums, inv_pieces = _inverse_data(scene, model, tier, dl_ends)
    s1_dl_slot = s1_outputs.index("dl") if scene.outputs.inverse and "dl" in s1_outputs else None
    all_funs = list(fwd_funs)
    if scene.outputs.inverse and use_s1 and tier.inv1 is not None:
        all_funs.append(tier.inv1)
    sz = lambda attr, least: max([least] + [getattr(f, attr)() for f in fwd_funs])  # noqa: E731
    pc_real = _round_up_real(c.P_c, real) if math.isfinite(c.P_c) else None
    bits = 32 if real == "float" else 64
    suffix = "UL" if real == "float" else "ULL"
    K = lambda x: key_lit(x, real)  # noqa: E731
    data = dict(
        name=name, real=real, version=__version__,
        actuator_txt=(f"E = {a.E:g} Pa, nu = {a.nu:g}, r_i = {a.r_i:g} m, r_b = {a.r_b:g} m, gap = {a.gap:g} m,",
                      f"alpha = {a.alpha_deg:g} deg, l0 = {a.l0:g} m, k1 = {a.k1:g}, k2 = {a.k2:g} m"),
        law=a.model, p_min_txt=f"{lo:g}", p_max_txt=f"{hi:g}", pc_txt=f"{c.P_c:.9g}", betac_txt=f"{c.beta_c:.9g}",
        block_txt=f"{c.beta_lock:.9g}" if c.beta_lock is not None else "none",
        tier_txt=tier.describe(), choice_txt=choice or None,
        grid_txt=f"{grid_size:,}" if grid_size else "no",
        errors=tuple((k, _fmt_err(errors[k])) for k in scene.outputs.fields) if errors else None,
        error_how=error_how or (f"measured on the host build of this code against the mpmath reference (MODEL.md "
                                f"section 9) over {grid_size:,} pressures" if grid_size else None),
        fields=scene.outputs.fields, p_min_lit=_lit(lo, real), p_max_lit=_lit(hi, real),
        pc_lit=_lit(pc_real, real) if pc_real is not None else None, inverse=scene.outputs.inverse,
        real_max="FLT_MAX" if real == "float" else "DBL_MAX",
        uint_t=f"uint{bits}_t", sint_t=f"int{bits}_t", mag_mask=f"{hex((1 << (bits - 1)) - 1)}{suffix}",
        sign_mask=f"{hex(1 << (bits - 1))}{suffix}", key_inf=K(math.inf), key_p_min=K(lo), key_p_max=K(hi),
        key_p_c=K(pc_real) if pc_real is not None else None,
        s1_sz_res=max([len(s1_outputs), 1] + ([tier.s1.sz_res()] if use_s1 and tier.s1 is not None else [])),
        s1_dl_slot=s1_dl_slot, step_cap=f"{1 << 30}",
        sz_arg=sz("sz_arg", 1), sz_res=max(sz("sz_res", len(scene.outputs.fields)), len(s1_outputs)),
        sz_iw=sz("sz_iw", 1),
        sz_w=sz("sz_w", 1),
        dispatch="both" if use_s0 and use_s1 else ("s1" if use_s1 else "s0"),
        s0_fn=tier.s0.name(), s1_fn=tier.s1.name() if tier.s1 is not None and nodes is None else f"{name}_s1",
        surrogate=surrogate, inv_pieces=inv_pieces, nodes=nodes, **inv_nums,
    )
    # the CasADi cleanup keeps what the wrapper references
    wrapper = render("actuator_wrapper.c.j2", a=ActuatorCode(casadi_code="", casadi_aliases=(), **data), static=False)
    if nodes is not None:
        wrapper += render("actuator_nodes.c.j2", a=ActuatorCode(casadi_code="", casadi_aliases=(), **data),
                          static=False)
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
        "error_grid": a.grid_txt, "error_how": a.error_how,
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
