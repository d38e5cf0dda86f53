"""C for an end-effector scene: generated/<name>.h and generated/<name>.c (docs/effector.md).

How the C is put together (one translation unit, only ``<name>_forward`` and
``<name>_inverse`` external), all of it rendered from data by the templates
``effector.h.j2`` and ``effector.c.j2``:

1. each distinct actuator is an internal single-actuator scene ``<name>_m<k>``
   with fields ``dl`` and ``ddl_dp`` (``dl`` alone when the scene has
   ``jacobian = false``), ``inverse`` as the effector's, the same ``[range]``
   and ``[target]``; it goes through the single-actuator pipeline unchanged
   (:func:`mpam_codegen.pipeline.actuator.build_scene`: tier ``auto`` measures
   every candidate on the host and, for float, on the AVR).  Its block is
   rendered from that build's :class:`~mpam_codegen.emit.actuator.ActuatorCode`
   by the actuator's own templates (:func:`~mpam_codegen.emit.actuator.render_actuator`)
   with ``static`` set and its CasADi internals under the prefix ``<name>_m<k>_ca_``
   (CasADi's ``CODEGEN_PREFIX``).  Identical actuators share one block;
2. the kinematics, tip(dl) and its Jacobian by the chain rule
   J_ij = d tip_i / d dl_j * ddl_dp_j, is a CasADi SX function
   (:meth:`effector.EffectorModel.kin_function`) emitted through
   :func:`casadi_c.casadi_code` (float literals and float math in a float
   scene), its internals under the prefix ``<name>_ca_``;
3. the wrapper calls the three actuators and the kinematics (forward), and the
   closed-form inverse kinematics, the box clamp and the projected Gauss-Newton
   (inverse).  Its literals and math functions are the real type's.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from mpam_codegen.emit import casadi_c as emit
from mpam_codegen.emit import effector_rt
from mpam_codegen.emit.actuator import _fmt_err, render_actuator
from mpam_codegen.emit.actuator import write as write_actuator_style
from mpam_codegen.emit.render import render
from mpam_codegen.physics import effector as ef
from mpam_codegen.spec import contract
from mpam_codegen.version import __version__

GN_DAMP = ef.GN_DAMP


@dataclass
class EffectorEmitted:
    scene: ef.EffectorScene
    model: ef.EffectorModel
    header: str
    source: str
    errors: dict | None = None
    actuators: list | None = None  # the single-actuator Emitted objects
    error_how: str | None = None  # how the header's figures were obtained
    rt: object | None = None  # the fixed-point engine's data (tiers.effector_rt.RtData), or None

    def manifest(self) -> dict:
        return manifest(self)


def casadi_prefix(owner: str) -> str:
    """The prefix of the CasADi internals of ``owner``'s block (``eff3_m0`` -> ``eff3_m0_ca_f0``, ...).

    ``_ca_`` keeps them apart from the names the templates give (``<owner>_s0``,
    ``<owner>_s1``, ...): CasADi's own internals include sparsity patterns ``s0``, ``s1``.
    """
    return f"{owner}_ca_"


def _wrapper_literal(x: float, real: str) -> str:
    """The wrapper's literals: the shortest repr of the double, with ``f`` in a float scene."""
    return repr(float(x)) + ("f" if real == "float" else "")


def _kin_eval(name: str, fn: ca.Function, ddl: bool, J: bool) -> dict:
    return {"name": name, "fn": fn.name(), "ddl": ddl, "J": J, "sz_arg": max(fn.sz_arg(), 2),
            "sz_res": max(fn.sz_res(), 2), "sz_iw": max(fn.sz_iw(), 1), "sz_w": max(fn.sz_w(), 1)}


def emit_effector(eff: ef.EffectorScene, m: ef.EffectorModel, act_ems: list, errors: dict | None = None,
                  grid_size: int | None = None, error_how: str | None = None, rt_data=None) -> EffectorEmitted:
    """Render <name>.h and <name>.c from the emitted actuators' data (pure: writes nothing).

    ``error_how``: how the header's figures were obtained (default: measured on ``grid_size``
    pressure triples against the mpmath reference).
    ``rt_data`` (:func:`mpam_codegen.tiers.effector_rt.build`): the fixed-point engine
    (docs/effector.md, "In real time") instead of the CasADi kinematics and Gauss-Newton.
    """
    name, real = eff.name, eff.target.real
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
    evals = [_kin_eval(f"{name}_kin_eval", kin_fwd, eff.outputs.jacobian, eff.outputs.jacobian)]
    if kin_inv is not None and kin_inv is not kin_fwd:
        evals.append(_kin_eval(f"{name}_kin_inv_eval", kin_inv, True, True))
    inv_eval = f"{name}_kin_eval" if kin_inv is kin_fwd else f"{name}_kin_inv_eval"
    L = lambda x: emit.c_literal(x, real)  # noqa: E731
    W = lambda x: _wrapper_literal(x, real)  # noqa: E731
    fmath = (lambda f: f"(float){f}f") if real == "float" else (lambda f: f)  # noqa: E731

    actuators = []
    for k, em in enumerate(act_ems):
        a = em.scene.actuator
        actuators.append({
            "name": em.scene.name, "users": [str(j + 1) for j in range(3) if m.index[j] == k],
            "l0": f"{a.l0:g}", "E": f"{a.E:g}", "nu": f"{a.nu:g}", "r_i": f"{a.r_i:g}", "r_b": f"{a.r_b:g}",
            "gap": f"{a.gap:g}", "alpha": f"{a.alpha_deg:g}", "fields": list(em.scene.outputs.fields),
            "tier": em.tier.label(),
            "errors": [f"{f} {_fmt_err(em.errors[f])}" for f in em.scene.outputs.fields] if em.errors else None,
        })
    blocks = []
    for em in act_ems:
        h, c = render_actuator(em.code, static=True, casadi_prefix=casadi_prefix(em.scene.name))
        blocks.append({"name": em.scene.name, "header": h, "source": c})
    err_keys = ["x", "y", "z"] + (["J"] if eff.outputs.jacobian else []) + ["dl"]
    ws = errors["workspace"] if errors else None
    e = {
        "name": name, "version": __version__, "real": real, "jacobian": eff.outputs.jacobian,
        "inverse": eff.outputs.inverse,
        # ---- header
        "offset_txt": f"{eff.offset:g}", "phases_txt": ", ".join(f"{p:g}" for p in eff.phases_deg),
        "actuators": actuators,
        "p_min_txt": f"{eff.range.p_min:g}", "p_max_txt": f"{eff.range.p_max:g}",
        "series_txt": m.series_for(real).describe(), "theta_txt": f"{m.theta_max:.4g}",
        "gn_max_iter": ef.GN_MAX_ITER, "gn_halvings": ef.GN_HALVINGS,
        "grid_txt": f"{grid_size:,}" if grid_size else "no", "error_how": error_how,
        "errors": [(k, _fmt_err(errors[k])) for k in err_keys] if errors else None,
        "inverse_error": _fmt_err(errors["inverse"]) if errors and "inverse" in errors else None,
        "inverse_n": errors.get("inverse_n") if errors else None,
        "workspace": {"D": f"{ws['displacement_max'] * 1e3:.2f}", "lateral": f"{ws['lateral_max'] * 1e3:.2f}",
                      "one_lateral": f"{ws['one_full_lateral'] * 1e3:.2f}", "one_z": f"{ws['one_full_z'] * 1e3:.2f}",
                      "rest_z": f"{ws['rest_z'] * 1e3:.2f}"} if ws else None,
        "p_min_lit": L(eff.range.p_min), "p_max_lit": L(eff.range.p_max), "offset_lit": L(eff.offset),
        "dl_box": [(L(m.dl_lo[j]), L(m.dl_hi[j])) for j in range(3)],
        "tip_bound_lit": L(m.tip_bound) if eff.outputs.inverse else None,
        "reach_tol_lit": L(m.reach_tol) if eff.outputs.inverse else None,
        "step_tol_lit": L(m.step_tol) if eff.outputs.inverse else None,
        # ---- source
        "act_fields": list(act_ems[0].scene.outputs.fields),
        "blocks": blocks, "kin_prefix": casadi_prefix(name),
        "kin_evals": evals, "inv_eval": inv_eval,
        "acts": [sc.name for sc in m.scenes], "index": list(m.index),
        "real_max": "FLT_MAX" if real == "float" else "DBL_MAX",
        "uint_t": "uint32_t" if real == "float" else "uint64_t",
        "mag_mask": "0x7fffffffUL" if real == "float" else "0x7fffffffffffffffULL",
        "exp_mask": "0x7f800000UL" if real == "float" else "0x7ff0000000000000ULL",
        "math": {f: fmath(f) for f in ("sqrt", "atan2", "fabs")},
        "lit": {"zero": W(0.0), "one": W(1.0), "two": W(2.0), "half": W(0.5), "axis": W(2.0 ** -12),
                "sixth": W(1.0 / 6.0), "damp": W(GN_DAMP[real]), "tiny": W(1e-30)},
        "arc": [(W(g.d * g.cos[j]), W(g.d * g.sin[j]), W(g.l0[j])) for j in range(3)],
        "rt": _rt_header(eff, m, rt_data) if rt_data is not None else None,
    }
    if rt_data is not None:
        e["series_txt"] = rt_data.kf.describe()
        e["dl_box"] = [(L(m.dl_lo[j]), L(m.dl_hi[j])) for j in range(3)]
        return EffectorEmitted(eff, m, render("effector.h.j2", e=e), effector_rt.render_source(eff, m, rt_data),
                               errors, act_ems, error_how=error_how, rt=rt_data)
    # the CasADi cleanup keeps what the wrapper references
    wrapper = render("effector_wrapper.c.j2", e=e)
    kin_code = emit.casadi_code(funs, name, real, wrapper)
    e.update(kin_code=kin_code, kin_aliases=emit.casadi_aliases(kin_code))
    return EffectorEmitted(eff, m, render("effector.h.j2", e=e), render("effector.c.j2", e=e), errors, act_ems,
                           error_how=error_how)


def _rt_header(eff, m, d) -> dict:
    out = {"arith_txt": "fixed point: int32 raws with exponents fixed at build time, float in and out; each MPAM's "
                        "surrogate evaluated from its coefficients as int32 (docs/effector.md, \"In real time\")",
           "evals": d.inv.evals if d.inv is not None else 0}
    if d.inv is not None:
        out["inv_txt"] = (f"the arc through the target in closed form ({d.af.describe()}; one sqrt, one "
                          f"reciprocal), reached when its lengths lie in the box; each MPAM's inverse surrogate p(dl); "
                          f"an unreachable target: projected Newton on |tip - t|^2 from the clamped arc (without one, "
                          f"the nearest box corner), at most {d.inv.evals} tip evaluations")
    return out


def manifest(em: EffectorEmitted) -> dict:
    """The effector build's facts as plain data (``<name>.json``), its actuators' manifests inside."""
    eff, m = em.scene, em.model
    e = em.errors or {}
    return {
        "manifest": contract.MANIFEST_VERSION, "kind": "effector", "name": eff.name,
        "generator": f"mpam_codegen {__version__}", "scene": eff.to_dict(),
        "real": eff.target.real, "mcu": eff.target.mcu,
        "fields": ["x", "y", "z"], "jacobian": eff.outputs.jacobian, "inverse": eff.outputs.inverse,
        "p_min": eff.range.p_min, "p_max": eff.range.p_max, "offset": eff.offset,
        "dl_box": [[float(m.dl_lo[j]), float(m.dl_hi[j])] for j in range(3)],
        "status": dict(contract.STATUS),
        "errors": {k: float(_fmt_err(v)) for k, v in e.items() if k in ("x", "y", "z", "J", "dl", "inverse")} or None,
        "error_how": em.error_how,
        "actuators": [a.manifest() for a in em.actuators or ()],
        "index": list(m.index),
        "engine": _rt_manifest(em.rt) if em.rt is not None else {"arithmetic": eff.target.real},
    }


def _rt_manifest(d) -> dict:
    """The fixed-point engine's choices, as the build made them (docs/effector.md, "In real time")."""
    out = {"arithmetic": "fixed", "kinematics": {"u_hi": d.kf.u_hi, "H_degree": len(d.kf.h) - 1,
                                                "S_degree": len(d.kf.s) - 1,
                                                "fit_errors": {k: float(_fmt_err(v)) for k, v in d.kf.errors.items()}},
           "actuators": [{"pieces": a.fit.K, "degree": a.fit.n, "e_p": a.e_p, "e_dl": a.e_dl} for a in d.acts]}
    if d.inv is not None:
        out["inverse"] = {"arc_degree": len(d.af.g) - 1, "arc_v_hi": d.af.v_hi, "newton_evals": d.inv.evals,
                          "actuators": [{"pieces": a.inv.fit.K, "degree": a.inv.fit.n} for a in d.acts]}
    return out


def write(em: EffectorEmitted, out_dir: Path) -> list[Path]:
    """Write the scene's files into a scratch folder (the pipeline writes its results atomically instead)."""
    return write_actuator_style(em, out_dir)
