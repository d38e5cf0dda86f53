"""The actuator's C: header and source of one scene from its tier's data (the only writer of its C text)."""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpam_codegen.emit import casadi_c as emit
from mpam_codegen.physics.model import Model, round_up
from mpam_codegen.spec import Scene, SceneError
from mpam_codegen.tiers import Tier, make_tier
from mpam_codegen.tiers.surrogate import PiecewiseFit
from mpam_codegen.version import __version__


@dataclass
class Emitted:
    scene: Scene
    model: Model
    tier: Tier
    header: str
    source: str
    errors: dict[str, float] | None = None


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


def _inverse_c(scene: Scene, model: Model, tier: Tier) -> tuple[str, str, str]:
    """(definition, declaration, range macros) of <name>_inverse."""
    name, NAME, real = scene.name, scene.name.upper(), scene.target.real
    if not scene.outputs.inverse:
        return "", "", ""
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
    L = lambda x: _lit(x, real)  # noqa: E731
    body = [f"int {name}_inverse({name}_real dl, {name}_real *p_i)", "{",
            f"    if (!{name}_is_finite(dl)) {{", f"        *p_i = {NAME}_P_MIN;", f"        return {NAME}_NOT_FINITE;",
            "    }",
            f"    if (dl < {NAME}_DL_MIN) {{", f"        *p_i = {L(p_at_min)};", f"        return {NAME}_UNREACHABLE;", "    }",
            f"    if (dl > {NAME}_DL_MAX) {{", f"        *p_i = {L(p_at_max)};", f"        return {NAME}_UNREACHABLE;", "    }"]
    last = list(pieces)[-1]
    for key, (plo, phi, dlo, dhi) in pieces.items():
        final = key == last
        ind = "    " if final else "        "
        if not final:
            body.append(f"    if (dl >= {L(dlo)} && dl <= {L(dhi)}) {{")
        body.append(f"{ind}{{")
        body.append(f"{ind}    {name}_real p;")
        if key == "s0":
            k = model.act.l0 * model.const.eps0
            if k > 0:
                body.append(f"{ind}    p = dl * {L(1.0 / k)};  /* stage 0: dl = l0 eps0 p */")
            else:
                body.append(f"{ind}    p = {L(plo)};  /* nu = 0.5: dl = 0 all through stage 0 */")
        else:
            f = tier.inv1
            body += [f"{ind}    {name}_real v;",
                     f"{ind}    const {name}_real *arg[{max(f.sz_arg(), 1)}];",
                     f"{ind}    {name}_real *res[{max(f.sz_res(), 2)}];",
                     f"{ind}    int iw[{max(f.sz_iw(), 1)}];",
                     f"{ind}    {name}_real w[{max(f.sz_w(), 1)}];",
                     f"{ind}    arg[0] = &dl;", f"{ind}    res[0] = &p;", f"{ind}    res[1] = &v;",
                     f"{ind}    {f.name()}(arg, res, iw, w, 0);", f"{ind}    (void)v;"]
        body += [f"{ind}    if (!(p >= {L(plo)})) p = {L(plo)};  /* also catches NaN */",
                 f"{ind}    else if (p > {L(phi)}) p = {L(phi)};",
                 f"{ind}    *p_i = p;", f"{ind}    return {NAME}_OK;", f"{ind}}}"]
        if not final:
            body.append("    }")
    body.append("}")
    decl = (f"/* Lowest pressure in [P_MIN, P_MAX] whose forward map gives dl (m). Returns a status code. */\n"
            f"int {name}_inverse({name}_real dl, {name}_real *p_i);\n")
    macros = (f"#define {NAME}_DL_MIN  {L(dl_min)} /* m, displacements the inverse reaches */\n"
              f"#define {NAME}_DL_MAX  {L(dl_max)} /* m */\n")
    return "\n" + "\n".join(body) + "\n", decl, macros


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
               choice: str | None = None) -> Emitted:
    """Render the header and source of one scene (pure: writes nothing)."""
    if scene.actuator.model != "force-balance":
        raise SceneError(f"{scene.source}: [actuator] model = {scene.actuator.model!r} is Python only: "
                         "C is generated for model = \"force-balance\"")
    model = model or Model(scene)
    tier = tier or make_tier(scene, model)
    name, NAME, real = scene.name, scene.name.upper(), scene.target.real
    c, a = model.const, model.act
    lo, hi = scene.range.p_min, scene.range.p_max
    use_s0 = lo < c.P_c
    use_s1 = tier.has_s1 and hi >= c.P_c
    fwd_funs = ([tier.s0] if use_s0 else []) + ([tier.s1] if use_s1 and tier.s1 is not None else [])
    s1_name = tier.s1.name() if tier.s1 is not None else f"{name}_s1"
    s1_extra = ""
    if use_s1 and tier.s1_fits:
        s1_extra = c_function(name, s1_name, tier.s1_fits, scene.outputs.fields, real,
                                        lambda x: _lit(x, real))
    inv_def, inv_decl, dl_macros = _inverse_c(scene, model, tier)
    all_funs = list(fwd_funs)
    if scene.outputs.inverse and use_s1 and tier.inv1 is not None:
        all_funs.append(tier.inv1)
    dispatch = []
    call = lambda f: f"{f if isinstance(f, str) else f.name()}(arg, res, iw, w, 0);"  # noqa: E731
    if use_s0 and use_s1:
        dispatch = [f"    if (p >= {NAME}_P_C) {{", "        out->stage = 1;", f"        {call(s1_name)}",
                    "    } else {", "        out->stage = 0;", f"        {call(tier.s0)}", "    }"]
    elif use_s1:
        dispatch = ["    out->stage = 1;", f"    {call(s1_name)}"]
    else:
        dispatch = ["    out->stage = 0;", f"    {call(tier.s0)}"]
    wrapper_refs = "\n".join(dispatch) + inv_def
    code = emit.casadi_code(all_funs, name, real, wrapper_refs) + s1_extra
    sz = lambda attr, least: max([least] + [getattr(f, attr)() for f in fwd_funs])  # noqa: E731
    pc_real = _round_up_real(c.P_c, real) if math.isfinite(c.P_c) else None
    it = tier.info.get("iterations")
    tier_txt = tier.name
    if tier.name.startswith("newton") and it is not None:
        g = tier.info["guess"]
        tier_txt += (f" (first guess: degree-{g.degree} rational in P, then {it} safeguarded Newton "
                     f"step{'' if it == 1 else 's'} on the degree-{tier.info['degree']} residual in v)")
    if tier.name == "surrogate":
        tier_txt += " (contact stage: " + ", ".join(
            f"{f.field}{'+' + f.deriv if f.deriv else ''} {f.K} pieces x degree {f.n}" for f in tier.s1_fits or []) + \
            "; coefficients in program memory on the AVR)"
    if tier.name == "generic":
        tier_txt += (f" (CasADi fast_newton on the 2-D system, residual tolerance {tier.info.get('tolerance')}, step "
                     f"tolerance {tier.info.get('tolerance_step')}, at most {tier.info.get('max_iter')} steps)")
    if errors:
        err_txt = "\n".join(f" *             {k:<9} {_fmt_err(errors[k])}" for k in scene.outputs.fields)
    else:
        err_txt = " *             (not measured)"
    tier_txt = "\n *             ".join(textwrap.wrap(tier_txt, 86))
    if choice:
        tier_txt += "\n *             " + "\n *             ".join(textwrap.wrap(choice, 86))
    common = {
        "name": name, "NAME": NAME, "version": __version__, "source": scene.source, "real": real,
        "tier_txt": tier_txt,
    }
    act_txt = (f"E = {a.E:g} Pa, nu = {a.nu:g}, r_i = {a.r_i:g} m, r_b = {a.r_b:g} m, gap = {a.gap:g} m,\n"
               f" *             alpha = {a.alpha_deg:g} deg, l0 = {a.l0:g} m, k1 = {a.k1:g}, k2 = {a.k2:g} m")
    header = emit.render("scene.h.in", {
        **common,
        "actuator": act_txt, "law": a.model,
        "p_min_txt": f"{lo:g}", "p_max_txt": f"{hi:g}",
        "pc_txt": f"{c.P_c:.9g}", "betac_txt": f"{c.beta_c:.9g}",
        "block_txt": f"{c.beta_lock:.9g}" if c.beta_lock is not None else "none",
        "grid_txt": f"{grid_size:,}" if grid_size else "no",
        "error_txt": err_txt,
        "struct_fields": "\n".join(f"    {name}_real {k};{_FIELD_DOC[k]}" for k in scene.outputs.fields),
        "p_min_lit": _lit(lo, real), "p_max_lit": _lit(hi, real),
        "pc_lit": _lit(pc_real, real) if pc_real is not None else _lit(hi, real) + " /* never reached */",
        "dl_range_macros": dl_macros,
        "fields_xmacro": " ".join(f"X({k})" for k in scene.outputs.fields),
        "nfields": str(len(scene.outputs.fields)),
        "has_inverse": "1" if scene.outputs.inverse else "0",
        "inverse_decl": inv_decl,
    })
    source = emit.render("scene.c.in", {
        **common,
        "casadi_code": code,
        "real_max": "FLT_MAX" if real == "float" else "DBL_MAX",
        "sz_arg": str(sz("sz_arg", 1)), "sz_res": str(sz("sz_res", len(scene.outputs.fields))),
        "sz_iw": str(sz("sz_iw", 1)), "sz_w": str(sz("sz_w", 1)),
        "res_assign": "\n".join(f"    res[{i}] = &out->{k};" for i, k in enumerate(scene.outputs.fields)),
        "stage_dispatch": "\n".join(dispatch),
        "inverse_def": inv_def,
    })
    return Emitted(scene, model, tier, header, source, errors)


_FIELD_DOC = {
    "dl": "       /* m, length change l - l0 (negative: contraction) */",
    "beta": "     /* rad, braid angle from the axis */",
    "dr": "       /* m, radial displacement of the tube's outer surface */",
    "p_o": "      /* Pa, contact pressure between tube and braid */",
    "ddl_dp": "   /* m/Pa, d(dl)/d(p_i) */",
    "dbeta_dp": " /* rad/Pa, d(beta)/d(p_i) */",
}


def write(em: Emitted, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{em.scene.name}.h", out_dir / f"{em.scene.name}.c"]
    for p, text in zip(paths, (em.header, em.source)):
        p.write_text(text, encoding="utf-8")
    return paths




def c_function(name: str, fn_name: str, fits: list[PiecewiseFit], fields: tuple[str, ...], real: str,
               literal) -> str:
    """C text of ``fn_name`` with CasADi's calling convention (so the wrapper calls it the same way)."""
    R = f"{name}_real"
    NAME = name.upper()
    lines = [
        "/* surrogate tier, contact stage: piecewise polynomials (mpam_codegen/surrogate.py) */",
        "#if defined(__AVR__)",
        "#include <avr/pgmspace.h>",
        f"#define {NAME}_FLASH PROGMEM",
        f"#define {NAME}_RD(x) pgm_read_float(&(x))" if real == "float" else f"#define {NAME}_RD(x) pgm_read_dword(&(x))",
        "#else",
        f"#define {NAME}_FLASH",
        f"#define {NAME}_RD(x) (x)",
        "#endif",
    ]
    for f in fits:
        rows = ",\n".join("    {" + ", ".join(literal(x) for x in row) + "}" for row in f.coef)
        lines.append(f"/* {f.field}{' and ' + f.deriv if f.deriv else ''}: K = {f.K} pieces of degree {f.n} on "
                     f"[{f.a:.9g}, {f.b:.9g}] Pa */")
        lines.append(f"static const {R} {name}_sur_{f.field}[{f.K}][{f.n + 1}] {NAME}_FLASH = {{\n{rows}\n}};")
    lines += [
        f"static int {fn_name}(const {R} **arg, {R} **res, int *iw, {R} *w, int mem)",
        "{",
        f"    const {R} p = arg[0][0];",
        "    (void)iw; (void)w; (void)mem;",
    ]
    idx = {k: i for i, k in enumerate(fields)}
    for f in fits:
        s = f.field
        lines += [
            "    {",
            f"        {R} y = (p - {literal(f.a)}) * {literal(f.scale)};",
            "        int k = (int)y;",
            f"        {R} u, v;" + ("" if not f.deriv else f" {R} d;"),
            f"        const {R} *c;",
            "        if (k < 0) k = 0;",
            f"        else if (k > {f.K - 1}) k = {f.K - 1};",
            f"        u = y - ({R})k;",
            f"        c = {name}_sur_{s}[k];",
            f"        v = {NAME}_RD(c[{f.n}]);",
        ]
        if f.deriv:
            lines.append(f"        d = v;")
            lines.append(f"        v = v * u + {NAME}_RD(c[{f.n - 1}]);")
            for i in range(f.n - 2, -1, -1):
                lines.append(f"        d = d * u + v;")
                lines.append(f"        v = v * u + {NAME}_RD(c[{i}]);")
        else:
            for i in range(f.n - 1, -1, -1):
                lines.append(f"        v = v * u + {NAME}_RD(c[{i}]);")
        if s in idx:
            lines.append(f"        if (res[{idx[s]}]) res[{idx[s]}][0] = v;")
        else:
            lines.append("        (void)v;")
        if f.deriv and f.deriv in idx:
            lines.append(f"        if (res[{idx[f.deriv]}]) res[{idx[f.deriv]}][0] = d * {literal(f.scale)};")
        lines.append("    }")
    lines += ["    return 0;", "}", ""]
    return "\n".join(lines)
