"""C for an end-effector scene: generated/<name>.h and generated/<name>.c (docs/effector.md).

How the C is put together (one translation unit, only ``<name>_forward`` and
``<name>_inverse`` external):

1. each distinct actuator becomes an internal single-actuator scene
   ``<name>_m<k>`` with fields ``dl`` and ``ddl_dp`` (``dl`` alone when the
   scene has ``jacobian = false``), ``inverse`` as the effector's, the same
   ``[range]`` and ``[target]``; it goes through the single-actuator pipeline
   unchanged (:func:`build.build_scene`: tier ``auto`` measures every candidate
   on the host and, for float, on the AVR).  Its header and source are then
   inlined: the ``#include`` of its header dropped, ``<name>_m<k>_forward`` /
   ``_inverse`` made ``static``, the CasADi internals (``casadi_f0``, ...)
   renamed ``<name>_m<k>_f0``, ...  Identical actuators share one block;
2. the kinematics, tip(dl) and its Jacobian by the chain rule
   J_ij = d tip_i / d dl_j * ddl_dp_j, is a CasADi SX function
   (:meth:`effector.EffectorModel.kin_function`) emitted through
   :func:`emit.casadi_code` (float literals and float math in a float scene);
3. the wrapper (written here, then through :func:`emit.to_float`) calls the
   three actuators and the kinematics (forward), and the closed-form inverse
   kinematics, the box clamp and the projected Gauss-Newton (inverse).
"""
from __future__ import annotations

import re
import tempfile
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from mpam_codegen.version import __version__

from mpam_codegen.emit import casadi_c as emit
from mpam_codegen.physics import effector as ef
from mpam_codegen.emit.actuator import _fmt_err

GN_DAMP = ef.GN_DAMP


@dataclass
class EffectorEmitted:
    scene: ef.EffectorScene
    model: ef.EffectorModel
    header: str
    source: str
    errors: dict | None = None
    actuators: list | None = None  # the single-actuator Emitted objects


# ------------------------------------------------------------------ inlining
_PREFIX_BLOCK = re.compile(r"/\* How to prefix internal symbols \*/\n#ifdef CASADI_CODEGEN_PREFIX\n.*?#endif\n", re.S)
_ALIAS = re.compile(r"^#define\s+(casadi_\w+)\s+CASADI_PREFIX\((\w+)\)\s*\n", re.M)


def localize(code: str, tag: str) -> str:
    """Rename CasADi's aliased internals (casadi_f0 -> <tag>_f0, ...) so several blocks share one file."""
    code = _PREFIX_BLOCK.sub("", code)
    code = code.replace("/* Add prefix to internal symbols */\n", "")
    aliases = _ALIAS.findall(code)
    code = _ALIAS.sub("", code)
    for alias, ident in aliases:
        code = re.sub(rf"\b{re.escape(alias)}\b", f"{tag}_{ident}", code)
    return code


def inline_actuator(em) -> str:
    """The emitted single-actuator header + source as a static block of the effector's file."""
    name = em.scene.name
    header, source = em.header, em.source
    source = source.replace(f'#include "{name}.h"\n', "")
    pat = re.compile(rf"^int ({re.escape(name)}_(?:forward|inverse))\(", re.M)
    header = pat.sub(r"static int \1(", header)
    source = pat.sub(r"static int \1(", source)
    source = localize(source, name)
    if re.search(r"\bcasadi_f\d+\b", source):
        raise RuntimeError(f"{name}: CasADi internals left unrenamed")
    bar = "/* " + "=" * 60 + f" MPAM code {name} */\n"
    return (bar + header.rstrip() + "\n\n" + source.rstrip() + "\n#undef casadi_real\n#undef casadi_int\n")


# ------------------------------------------------------------------ the wrapper
def _lit(x: float, real: str) -> str:
    return emit.c_literal(x, real)


def _wrapper(eff: ef.EffectorScene, m: ef.EffectorModel, kin_fwd, kin_inv) -> str:
    """forward / inverse C text, written with plain (double) literals and math (to_float follows)."""
    name, NAME, real = eff.name, eff.name.upper(), eff.target.real
    R = f"{name}_real"
    acts = [sc.name for sc in m.scenes]
    L = lambda x: repr(float(x))  # noqa: E731  (exact; to_float adds the f suffix)
    out = []

    def kin_eval(fn, fname: str, with_ddl: bool, with_J: bool) -> None:
        args = [f"const {R} dl[3]"] + ([f"const {R} ddl[3]"] if with_ddl else []) + [f"{R} r[3]"] + \
            ([f"{R} J[9]"] if with_J else [])
        out.extend([f"static void {fname}({', '.join(args)})", "{",
                    f"    const {R} *arg[{max(fn.sz_arg(), 2)}];",
                    f"    {R} *res[{max(fn.sz_res(), 2)}];",
                    f"    int iw[{max(fn.sz_iw(), 1)}];",
                    f"    {R} w[{max(fn.sz_w(), 1)}];",
                    "    arg[0] = dl;"]
                   + (["    arg[1] = ddl;"] if with_ddl else [])
                   + ["    res[0] = r;"] + (["    res[1] = J;"] if with_J else [])
                   + [f"    {fn.name()}(arg, res, iw, w, 0);", "    (void)iw;", "    (void)w;", "}", ""])

    kin_eval(kin_fwd, f"{name}_kin_eval", eff.outputs.jacobian, eff.outputs.jacobian)
    if kin_inv is not None and kin_inv is not kin_fwd:
        kin_eval(kin_inv, f"{name}_kin_inv_eval", True, True)
    inv_eval = f"{name}_kin_eval" if kin_inv is kin_fwd else f"{name}_kin_inv_eval"

    # ---------------------------------------------------------------- forward
    body = [f"int {name}_forward(const {R} p[3], {name}_tip *out)", "{",
            f"    {R} dl[3], r[3];"]
    if eff.outputs.jacobian:
        body.append(f"    {R} ddl[3], J[9];")
    body += [f"    int status = {NAME}_OK, st, i;"]
    for k in sorted(set(m.index)):
        body.append(f"    {acts[k]}_state a{k};")
    for j in range(3):
        k = m.index[j]
        body.append(f"    st = {acts[k]}_forward(p[{j}], &a{k});")
        body.append("    if (st > status) status = st;")
        body.append(f"    dl[{j}] = a{k}.dl;")
        if eff.outputs.jacobian:
            body.append(f"    ddl[{j}] = a{k}.ddl_dp;")
    if eff.outputs.jacobian:
        body += [f"    {name}_kin_eval(dl, ddl, r, J);",
                 "    for (i = 0; i < 3; ++i) {",
                 "        out->J[i][0] = J[3 * i];", "        out->J[i][1] = J[3 * i + 1];",
                 "        out->J[i][2] = J[3 * i + 2];", "        out->dl[i] = dl[i];", "    }"]
    else:
        body += [f"    {name}_kin_eval(dl, r);", "    for (i = 0; i < 3; ++i)", "        out->dl[i] = dl[i];"]
    body += ["    out->x = r[0];", "    out->y = r[1];", "    out->z = r[2];", "    return status;", "}"]
    out.extend(body)
    if not eff.outputs.inverse:
        return "\n".join(out) + "\n"

    # ---------------------------------------------------------------- inverse
    g = m.geo
    lo, hi = m.dl_lo, m.dl_hi
    finite = [f"#define {NAME}_REAL_MAX {'FLT_MAX' if real == 'float' else 'DBL_MAX'}", "",
              f"static int {name}_is_finite({R} x)", "{",
              f"    return x == x && x <= {NAME}_REAL_MAX && x >= -{NAME}_REAL_MAX;", "}", ""]
    clamp = finite + [f"static {R} {name}_clamp({R} v, {R} lo, {R} hi)", "{",
             "    if (!(v >= lo))  /* also catches NaN */", "        return lo;",
             "    return v > hi ? hi : v;", "}", ""]
    box = [f"/* The box of reachable length changes, per MPAM (the range of <MPAM>_DL_MIN .. _DL_MAX). */",
           f"static void {name}_box({R} lo[3], {R} hi[3])", "{"]
    for j in range(3):
        A = acts[m.index[j]].upper()
        box += [f"    lo[{j}] = {A}_DL_MIN;", f"    hi[{j}] = {A}_DL_MAX;"]
    box += ["}", ""]
    arc = [f"/* Closed form: the constant-curvature arc through t. psi = atan2(rho, z) is half the",
           f" * angle the tip turns by, s = |t| psi / sin(psi), w = 2 (psi / sin psi) (x, y) / |t|, then",
           f" * l_j = s - d (w . e_j). Clamped to the box. */",
           f"static void {name}_arc(const {R} t[3], const {R} lo[3], const {R} hi[3], {R} dl[3])", "{",
           f"    {R} rho2 = t[0] * t[0] + t[1] * t[1];",
           f"    {R} rho = sqrt(rho2);",
           f"    {R} rn = sqrt(rho2 + t[2] * t[2]);",
           f"    {R} h, k, s, wx, wy;",
           f"    if (rho > {L(2.0 ** -12)} * rn) {{",
           f"        h = atan2(rho, t[2]) * rn / rho;     /* psi / sin(psi) */",
           f"    }} else if (t[2] > 0.0) {{",
           f"        {R} q = rho / rn;",
           f"        h = 1.0 + q * q * {L(1.0 / 6.0)};   /* psi < 2^-12: series */",
           f"    }} else {{",
           f"        h = 1.0;  /* on the axis behind the base (or at it): any start, Gauss-Newton decides */",
           f"    }}",
           f"    k = rn > 0.0 ? 2.0 * h / rn : 0.0;",
           f"    s = rn * h;",
           f"    wx = k * t[0];",
           f"    wy = k * t[1];"]
    for j in range(3):
        arc.append(f"    dl[{j}] = {name}_clamp(s - {L(g.d * g.cos[j])} * wx - {L(g.d * g.sin[j])} * wy - "
                   f"{L(g.l0[j])}, lo[{j}], hi[{j}]);")
    arc += ["}", ""]
    solve = [f"/* x = -H^-1 g for a symmetric positive definite 3 x 3 H (LDL^T). */",
             f"static void {name}_solve3(const {R} H[9], const {R} g[3], {R} x[3])", "{",
             f"    {R} d0 = H[0];",
             f"    {R} l10 = H[3] / d0, l20 = H[6] / d0;",
             f"    {R} d1 = H[4] - l10 * H[3];",
             f"    {R} l21 = (H[7] - l20 * H[3]) / d1;",
             f"    {R} d2 = H[8] - l20 * H[6] - l21 * l21 * d1;",
             f"    {R} y0 = -g[0], y1 = -g[1] - l10 * y0, y2 = -g[2] - l20 * y0 - l21 * y1;",
             "    x[2] = y2 / d2;", "    x[1] = y1 / d1 - l21 * x[2];", "    x[0] = y0 / d0 - l10 * x[1] - l20 * x[2];",
             "}", ""]
    gn = [f"/* Projected, damped Gauss-Newton on |tip(dl) - t|^2 over the box: at most",
          f" * {NAME}_GN_MAX_ITER steps, each halved at most {NAME}_GN_HALVINGS times until the distance",
          f" * falls; a bound whose gradient points outwards holds its variable. */",
          f"static void {name}_gauss_newton(const {R} t[3], const {R} lo[3], const {R} hi[3], {R} dl[3], "
          f"{R} r[3], {R} K[9], {R} cost)", "{",
          f"    {R} one[3], e[3], gv[3], H[9], step[3], trial[3], rt[3], Kt[9], ct, mu, lam, moved;",
          "    int fr[3], it, hv, i, j, accepted, any;",
          "    one[0] = 1.0;", "    one[1] = 1.0;", "    one[2] = 1.0;",
          "    for (i = 0; i < 3; ++i)", "        e[i] = r[i] - t[i];",
          f"    for (it = 0; it < {NAME}_GN_MAX_ITER; ++it) {{",
          "        any = 0;",
          "        for (j = 0; j < 3; ++j) {",
          "            gv[j] = K[j] * e[0] + K[3 + j] * e[1] + K[6 + j] * e[2];",
          "            fr[j] = !((dl[j] <= lo[j] && gv[j] > 0.0) || (dl[j] >= hi[j] && gv[j] < 0.0));",
          "            any |= fr[j];",
          "        }",
          "        if (!any)", "            break;",
          "        for (i = 0; i < 3; ++i)",
          "            for (j = 0; j < 3; ++j)",
          "                H[3 * i + j] = (fr[i] && fr[j]) ? K[i] * K[j] + K[3 + i] * K[3 + j] + K[6 + i] * K[6 + j] : 0.0;",
          f"        mu = {L(GN_DAMP[real])} * (H[0] + H[4] + H[8]) + {L(1e-30)};",
          "        for (j = 0; j < 3; ++j) {",
          "            H[4 * j] = fr[j] ? H[4 * j] + mu : 1.0;",
          "            if (!fr[j])", "                gv[j] = 0.0;",
          "        }",
          f"        {name}_solve3(H, gv, step);",
          "        lam = 1.0;", "        accepted = 0;", "        ct = cost;",
          f"        for (hv = 0; hv < {NAME}_GN_HALVINGS; ++hv) {{",
          "            for (j = 0; j < 3; ++j)",
          f"                trial[j] = {name}_clamp(dl[j] + lam * step[j], lo[j], hi[j]);",
          f"            {inv_eval}(trial, one, rt, Kt);",
          "            ct = (rt[0] - t[0]) * (rt[0] - t[0]) + (rt[1] - t[1]) * (rt[1] - t[1]) + "
          "(rt[2] - t[2]) * (rt[2] - t[2]);",
          "            if (ct < cost) {", "                accepted = 1;", "                break;", "            }",
          "            lam *= 0.5;",
          "        }",
          "        if (!accepted)", "            break;",
          "        moved = 0.0;",
          "        for (j = 0; j < 3; ++j) {",
          "            " + f"{R} dm = fabs(trial[j] - dl[j]);",
          "            if (dm > moved)", "                moved = dm;",
          "            dl[j] = trial[j];", "            r[j] = rt[j];", "            e[j] = rt[j] - t[j];",
          "        }",
          "        for (i = 0; i < 9; ++i)", "            K[i] = Kt[i];",
          "        cost = ct;",
          f"        if (moved <= {NAME}_GN_STEP_TOL)", "            break;",
          "    }",
          "}", ""]
    inv = [f"int {name}_inverse(const {R} tip[3], {R} p[3])", "{",
           f"    {R} t[3], lo[3], hi[3], dl[3], r[3], K[9], one[3], cost;",
           f"    int status = {NAME}_OK, i;",
           f"    if (!({name}_is_finite(tip[0]) && {name}_is_finite(tip[1]) && {name}_is_finite(tip[2]))) {{",
           f"        p[0] = {NAME}_P_MIN;", f"        p[1] = {NAME}_P_MIN;", f"        p[2] = {NAME}_P_MIN;",
           f"        return {NAME}_NOT_FINITE;", "    }",
           "    for (i = 0; i < 3; ++i) {",
           "        t[i] = tip[i];",
           f"        if (t[i] > {NAME}_TIP_BOUND) {{",
           f"            t[i] = {NAME}_TIP_BOUND;", f"            status = {NAME}_UNREACHABLE;",
           f"        }} else if (t[i] < -{NAME}_TIP_BOUND) {{",
           f"            t[i] = -{NAME}_TIP_BOUND;", f"            status = {NAME}_UNREACHABLE;", "        }",
           "    }",
           f"    {name}_box(lo, hi);",
           f"    {name}_arc(t, lo, hi, dl);",
           "    one[0] = 1.0;", "    one[1] = 1.0;", "    one[2] = 1.0;",
           f"    {inv_eval}(dl, one, r, K);",
           "    cost = (r[0] - t[0]) * (r[0] - t[0]) + (r[1] - t[1]) * (r[1] - t[1]) + (r[2] - t[2]) * (r[2] - t[2]);",
           f"    if (status != {NAME}_OK || !(cost <= {NAME}_REACH_TOL * {NAME}_REACH_TOL)) {{",
           f"        status = {NAME}_UNREACHABLE;",
           f"        {name}_gauss_newton(t, lo, hi, dl, r, K, cost);",
           "    }"]
    for j in range(3):
        inv.append(f"    (void){acts[m.index[j]]}_inverse(dl[{j}], &p[{j}]);  /* dl inside the box: OK */")
    inv += ["    return status;", "}"]
    out = out + [""] + clamp + box + arc + solve + gn + inv
    return "\n".join(out) + "\n"


def emit_effector(eff: ef.EffectorScene, m: ef.EffectorModel, act_ems: list, errors: dict | None = None,
                  grid_size: int | None = None) -> EffectorEmitted:
    """Render <name>.h and <name>.c from the emitted actuators (pure: writes nothing)."""
    name, NAME, real = eff.name, eff.name.upper(), eff.target.real
    g = m.geo
    kin = m.kin_function(real)
    if eff.outputs.jacobian:
        kin_fwd = kin
    else:
        dl = ca.SX.sym("dl", 3)
        kin_fwd = ca.Function(f"{name}_tipk", [dl], [ca.vertcat(*m.kin_expr([dl[0], dl[1], dl[2]],
                                                                            m.series_for(real)))],
                              ["dl"], ["tip"])
    kin_inv = kin if eff.outputs.inverse else None
    funs = [kin_fwd] + ([kin] if kin_inv is not None and kin is not kin_fwd else [])
    wrapper = _wrapper(eff, m, kin_fwd, kin_inv)
    kin_code = localize(emit.casadi_code(funs, name, real, wrapper), f"{name}_k")
    if real == "float":
        wrapper = emit.to_float(wrapper)
    blocks = "\n" + "\n".join(inline_actuator(em) for em in act_ems)
    L = lambda x: _lit(x, real)  # noqa: E731

    # -------------------------------------------------------------- header text
    acts_txt = []
    for k, em in enumerate(act_ems):
        users = [str(j + 1) for j in range(3) if m.index[j] == k]
        tier = em.tier.name + (f" ({em.tier.info['iterations']} Newton steps)"
                               if em.tier.name == "newton" and "iterations" in em.tier.info else "")
        err = ", ".join(f"{f} {_fmt_err(em.errors[f])}" for f in em.scene.outputs.fields) if em.errors else \
            "not measured"
        a = em.scene.actuator
        txt = (f"{em.scene.name} (MPAM {', '.join(users)}): l0 = {a.l0:g} m, E = {a.E:g} Pa, nu = {a.nu:g}, "
               f"r_i = {a.r_i:g} m, r_b = {a.r_b:g} m, gap = {a.gap:g} m, alpha = {a.alpha_deg:g} deg; "
               f"fields {', '.join(em.scene.outputs.fields)}; tier {tier}; its error: {err}")
        acts_txt.append(txt)
    lines = []
    for i, t in enumerate(acts_txt):
        wrapped = textwrap.wrap(t, 84)
        lines.append(f" *   {'actuators' if i == 0 else '':<11} " + wrapped[0])
        lines += [" *               " + w for w in wrapped[1:]]
    if errors:
        keys = ["x", "y", "z"] + (["J"] if eff.outputs.jacobian else []) + ["dl"]
        err_txt = "\n".join(f" *               {k:<9} {_fmt_err(errors[k])}" for k in keys)
        if "inverse" in errors:
            err_txt += (f"\n *               inverse   {_fmt_err(errors['inverse'])} "
                        f"(|forward(inverse(tip)) - tip| / D, {errors['inverse_n']} reachable tips)")
        ws = errors["workspace"]
        ws_txt = (f"D = {ws['displacement_max'] * 1e3:.2f} mm; lateral reach {ws['lateral_max'] * 1e3:.2f} mm;\n"
                  f" *               one MPAM at p_max: lateral {ws['one_full_lateral'] * 1e3:.2f} mm, z "
                  f"{ws['one_full_z'] * 1e3:.2f} mm (rest {ws['rest_z'] * 1e3:.2f} mm)")
    else:
        err_txt = " *               (not measured)"
        ws_txt = "(not measured)"
    ser = m.series_for(real)
    inv_txt = ""
    inv_macros = ""
    inv_decl = ""
    if eff.outputs.inverse:
        inv_txt = "\n".join(" *   " + ("inverse     " if i == 0 else "            ") + w for i, w in enumerate(
            textwrap.wrap("closed-form constant-curvature arc through the target (atan2, sqrt), clamped to the "
                          "box of reachable length changes; when the tip it gives misses the target by more "
                          f"than REACH_TOL, a projected damped Gauss-Newton iteration (at most {ef.GN_MAX_ITER} "
                          f"steps, {ef.GN_HALVINGS} halvings each); pressures by each MPAM's explicit inverse",
                          82)))
        inv_macros = (f"#define {NAME}_TIP_BOUND  {L(m.tip_bound)} /* m, target coordinates are clamped to "
                      f"+-TIP_BOUND (UNREACHABLE) */\n"
                      f"#define {NAME}_REACH_TOL  {L(m.reach_tol)} /* m, a target this close to the closed-form "
                      f"tip is reached */\n"
                      f"#define {NAME}_GN_MAX_ITER {ef.GN_MAX_ITER}\n"
                      f"#define {NAME}_GN_HALVINGS {ef.GN_HALVINGS}\n"
                      f"#define {NAME}_GN_STEP_TOL {L(m.step_tol)} /* m, Gauss-Newton stops below this step */\n")
        inv_decl = (f"/* Pressures p[0..2] (Pa) for a wanted tip (m): OK, UNREACHABLE (p gives the nearest\n"
                    f" * reachable tip found: call {name}_forward(p) for it), or NOT_FINITE (p = p_min). */\n"
                    f"int {name}_inverse(const {name}_real tip[3], {name}_real p[3]);\n")
    dl_macros = "".join(f"#define {NAME}_DL{j + 1}_MIN {L(m.dl_lo[j])} /* m, MPAM {j + 1}'s reachable dl */\n"
                        f"#define {NAME}_DL{j + 1}_MAX {L(m.dl_hi[j])}\n" for j in range(3))
    common = {"name": name, "NAME": NAME, "version": __version__, "source": eff.source, "real": real}
    header = emit.render("effector.h.in", {
        **common,
        "offset_txt": f"{eff.offset:g}", "phases_txt": ", ".join(f"{p:g}" for p in eff.phases_deg),
        "actuators_txt": "\n".join(lines),
        "p_min_txt": f"{eff.range.p_min:g}", "p_max_txt": f"{eff.range.p_max:g}",
        "series_txt": ser.describe(), "theta_txt": f"{m.theta_max:.4g}",
        "inverse_txt": inv_txt, "grid_txt": f"{grid_size:,}" if grid_size else "no",
        "error_txt": err_txt, "workspace_txt": ws_txt,
        "jacobian_member": (f"    {name}_real J[3][3];    /* m/Pa, J[i][j] = d(x, y, z)[i] / d p[j] */\n"
                            if eff.outputs.jacobian else ""),
        "p_min_lit": L(eff.range.p_min), "p_max_lit": L(eff.range.p_max), "offset_lit": L(eff.offset),
        "dl_macros": dl_macros if eff.outputs.inverse else "", "inverse_macros": inv_macros,
        "has_jacobian": "1" if eff.outputs.jacobian else "0", "has_inverse": "1" if eff.outputs.inverse else "0",
        "inverse_decl": inv_decl,
    })
    source = emit.render("effector.c.in", {
        **common,
        "act_fields": ", ".join(act_ems[0].scene.outputs.fields),
        "inv_sym": f" and {name}_inverse" if eff.outputs.inverse else "",
        "actuator_blocks": blocks, "kin_code": kin_code.rstrip() + "\n",
        "wrapper": wrapper,
    })
    return EffectorEmitted(eff, m, header, source, errors, act_ems)


def write(em: EffectorEmitted, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{em.scene.name}.h", out_dir / f"{em.scene.name}.c"]
    for p, text in zip(paths, (em.header, em.source)):
        p.write_text(text, encoding="utf-8")
    return paths


