"""C of a float end-effector scene in fixed point (docs/effector.md, "In real time").

The data come from :mod:`mpam_codegen.tiers.effector_rt` (fits and fixed-point programs
built from the actuators' surrogate tiers); this module turns the programs into C
statements (:mod:`mpam_codegen.emit.fixpoint`) and renders ``effector_rt.c.j2`` and the
effector header.
"""
from __future__ import annotations

import math
import re

import numpy as np

from mpam_codegen.emit import fixpoint as efx
from mpam_codegen.emit.render import render
from mpam_codegen.physics import effector as ef
from mpam_codegen.tiers import effector_rt as rt
from mpam_codegen.tiers import fixpoint as fx
from mpam_codegen.version import __version__


def _raw(x: float, e: int, how=round) -> str:
    return efx._int(int(how(x / 2.0 ** e)))


def _rows(table: np.ndarray) -> list[list[str]]:
    return [[efx._int(int(v)) for v in row] for row in table]


def _lines(prog, P, inputs, outputs, indent):
    return efx.statements(prog, P, inputs, outputs, indent=indent)


def source_data(eff: ef.EffectorScene, m: ef.EffectorModel, data: "rt.RtData") -> dict:
    """Everything effector_rt.c.j2 prints (plain data)."""
    name = eff.name
    P = f"{name}_fx_"
    progs = []
    acts = []
    for a, sc in zip(data.acts, m.scenes):
        n1 = a.table.shape[1]
        cin = {"u": "u", **{f"c{i}": f"c{i}" for i in range(n1)}}
        outs = {"dl": "*dl", "ddl": "*ddl"}
        d = {
            "name": sc.name, "users": [str(j + 1) for j in range(3) if m.index[j] == a.k],
            "fit_txt": f"{a.fit.K} pieces of degree {a.fit.n} on [{a.fit.a:.9g}, {a.fit.b:.9g}] Pa"
                       + (f" (dl and its derivative ddl_dp)" if a.fit.deriv else " (dl)"),
            "col_e": list(a.col_e), "K": a.fit.K, "n1": n1, "rows": _rows(a.table),
            "e_p": a.e_p, "pc_raw": a.pc_raw, "a_raw": a.index.a_raw, "s_raw": a.index.s_raw, "f": a.index.f,
            "mask": (1 << a.index.f) - 1,
            "s1_lines": _lines(a.s1, P, cin, outs, " " * 12),
            "s0_lines": _lines(a.s0, P, {"p": "pr"}, outs, " " * 8),
        }
        progs += [a.s1, a.s0]
        if a.inv is not None:
            iv = a.inv
            n1i = iv.table.shape[1]
            cin = {"u": "u", **{f"c{i}": f"c{i}" for i in range(n1i)}}
            d["inv_txt"] = (f"p(dl) as {iv.fit.K} pieces of degree {iv.fit.n} on [{iv.fit.a:.9g}, {iv.fit.b:.9g}] m "
                            f"(the contact branch), int32 raws (column exponents {', '.join(map(str, iv.col_e))}); "
                            f"stage 0 p = dl / (l0 eps0)")
            d["inv"] = {
                "K": iv.fit.K, "n1": n1i, "rows": _rows(iv.table), "a_raw": iv.index.a_raw, "s_raw": iv.index.s_raw,
                "f": iv.index.f, "mask": (1 << iv.index.f) - 1, "e_p": iv.e_pout,
                "s0_lo_raw": iv.s0_lo_raw, "s0_hi_raw": iv.s0_hi_raw,
                "s0_lines": [ln.replace("int32_t p =", "p =") for ln in
                             _lines(iv.s0, P, {"dl": "dl"}, {"p": "p"}, " " * 8)] if iv.s0 else None,
                "s1_lines": _lines(iv.s1, P, cin, {"p": "p"}, " " * 12),
                "p0_lo_raw": int(math.ceil(iv.p_min / 2.0 ** iv.e_pout)),
                "p0_hi_raw": int(math.floor(iv.p0_hi / 2.0 ** iv.e_pout)),
                "p1_lo_raw": int(math.ceil(iv.p_lo / 2.0 ** iv.e_pout)),
                "p1_hi_raw": int(math.floor(iv.p_hi / 2.0 ** iv.e_pout)),
            }
            progs += [iv.s1] + ([iv.s0] if iv.s0 else [])
        acts.append(d)
    kin = data.kin.prog
    kin_in = {f"dl{j}": f"dl{j}" for j in range(3)}
    kin_in.update({f"ddl{j}": f"ddl{j}" for j in range(3)})
    kin_out = {"x": "out->x", "y": "out->y", "z": "out->z",
               **{f"J{i}{j}": f"out->J[{i}][{j}]" for i in range(3) for j in range(3)},
               **{f"dl{j}": f"out->dl[{j}]" for j in range(3)}}
    progs.append(kin)
    e = {
        "name": name, "version": __version__, "P": P, "jacobian": eff.outputs.jacobian,
        "inverse": eff.outputs.inverse, "acts": acts,
        "acts_by_mpam": [m.scenes[m.index[j]].name for j in range(3)],
        "kin_lines": _lines(kin, P, kin_in, kin_out, " " * 4),
    }
    if eff.outputs.inverse:
        I = data.inv
        t_in = {"tx": "t[0]", "ty": "t[1]", "tz": "t[2]"}
        aux_idx = {n: f"aux[{i}]" for i, n in enumerate(I.aux)}
        span_bits = [int(np.float32(I.span[j]).view(np.uint32)) for j in range(3)]
        n2 = I.arc_a.outputs[0].node
        v_out = [o for o in I.arc_b.outputs if o.name == "v"][0]
        e_dl = I.e_dl
        lo, hi = m.dl_lo, m.dl_hi
        hidx = {"h00": 0, "h01": 1, "h02": 2, "h11": 3, "h12": 4, "h22": 5}
        e["inv"] = {
            "e_t": I.e_t, "e_dls": I.e_dls, "e_dl": e_dl, "naux": len(I.aux),
            "rn_min_txt": f"{math.sqrt(I.n2_min):.4g}", "psi_txt": f"{math.acos(1 - I.v_max):.4g}",
            "arc_a": [ln.replace("n2 =", "n2 =") for ln in _lines(I.arc_a, P, t_in, {"n2": "n2"}, " " * 8)],
            "n2_min_raw": _raw(I.n2_min, n2.e, math.ceil),
            "arc_b": _lines(I.arc_b, P, {**t_in, "n2": "n2"}, {"v": "v", "rn": "rn", "inv": "inv"}, " " * 8),
            "v_max_raw": _raw(I.v_max, v_out.e, math.floor),
            "arc_c": _lines(I.arc_c, P, {**t_in, "rn": "rn", "inv": "inv", "v": "v"},
                            {f"dl{j}": f"dls[{j}]" for j in range(3)}, " " * 8),
            "ntip": _lines(I.ntip, P, {**{f"dl{j}": f"dl[{j}]" for j in range(3)}, **t_in},
                           {**aux_idx, "fx": "fx", "fy": "fy", "fz": "fz"}, " " * 4),
            "ngrad": _lines(I.ngrad, P, aux_idx, {**{f"g{j}": f"g[{j}]" for j in range(3)},
                                                   **{k: f"mid[{i}]" for i, k in enumerate(I.mid)}}, " " * 4),
            "nhess": _lines(I.nhess, P, {**aux_idx, **{k: f"mid[{i}]" for i, k in enumerate(I.mid)}},
                            {k: f"h[{i}]" for k, i in hidx.items()}, " " * 4),
            "nmid": len(I.mid), "hess_before": I.hessians,
            "corners": _lines(I.corners, P, t_in, {f"d{k}": f"d2[{k}]" for k in range(8)}, " " * 12),
            "e_e": [o for o in I.ntip.outputs if o.name == "fx"][0].e,
            "e_d2": I.corners.outputs[0].e, "e_g": I.ngrad.outputs[0].e,
            "e_h": [o for o in I.nhess.outputs if o.name == "h00"][0].e,
            "lo_raw": [_raw(lo[j], e_dl) for j in range(3)], "hi_raw": [_raw(hi[j], e_dl) for j in range(3)],
            "dls_lo_raw": [_raw(lo[j] - I.span[j], I.e_dls) for j in range(3)],
            "dls_hi_raw": [_raw(hi[j] + I.span[j], I.e_dls) for j in range(3)],
            "reach_lo_raw": [_raw(lo[j] - I.reach_dl, I.e_dls, math.floor) for j in range(3)],
            "reach_hi_raw": [_raw(hi[j] + I.reach_dl, I.e_dls, math.ceil) for j in range(3)],
            "span_lit": [repr(float(np.float32(I.span[j]))) + "f" for j in range(3)],
            "span_bits": [efx._int(b if b < 2 ** 31 else b - 2 ** 32) for b in span_bits],
            "span_raw": [efx._int(int(math.floor(float(np.float32(I.span[j])) / 2.0 ** e_dl))) for j in range(3)],
        }
        progs += [I.arc_a, I.arc_b, I.arc_c, I.ntip, I.ngrad, I.nhess, I.corners]
    ks, ks24, ks16 = efx.variants(progs)
    ks = sorted(set(ks) | {(0, False, False)} | ({(0, True, True)} if eff.outputs.inverse else set()))
    ks16 = sorted(set(ks16) | ({0} if eff.outputs.inverse else set()))
    ks24 = sorted(ks24)
    e.update(ks=ks, ks24=ks24, ks16=ks16)
    return e


_AVR_IF = "#if defined(__AVR__) && !defined(MPAM_FX_PORTABLE)\n"


def _branches(code: str) -> list[tuple[int, int, str]]:
    """The (start, end, "avr" or "host") spans of fixpoint.c.j2's AVR/portable branches."""
    out = []
    i = 0
    while (i := code.find(_AVR_IF, i)) >= 0:
        e = code.index("\n#else\n", i)
        f = code.index("\n#endif\n", e)
        out += [(i, e, "avr"), (e, f, "host")]
        i = f
    return out


def unused_helpers_removed(code: str, P: str) -> str:
    """``code`` without the fixed-point helpers of fixpoint.c.j2 (static inline ``P...`` functions) that
    nothing calls in the configuration (AVR or portable) they are defined for (clang's -Wunused-function)."""
    head = re.compile(rf"^static inline [^\n]*?\b({re.escape(P)}\w+)\(", re.M)
    while True:
        br = _branches(code)

        def config(pos: int) -> str:
            return next((c for a, b, c in br if a <= pos < b), "both")

        def visible(cfg: str, drop: list[tuple[int, int]]) -> str:
            cut = sorted([(a, b) for a, b, c in br if cfg != "both" and c != cfg] + drop, reverse=True)
            t = code
            for a, b in cut:
                t = t[:a] + " " * (b - a) + t[b:]
            return t

        defs: dict[str, list[tuple[int, int, str]]] = {}
        for m in head.finditer(code):
            end = code.index("\n}\n", m.start()) + 3
            defs.setdefault(m.group(1), []).append((m.start(), end, config(m.start())))
        dead = []
        for name, sp in defs.items():
            own = [(a, b) for a, b, _ in sp]
            for a, b, cfg in sp:
                cfgs = ("avr", "host") if cfg == "both" else (cfg,)
                if all(f"{name}(" not in visible(c, own) for c in cfgs):
                    dead.append((a, b))
        if not dead:
            return code
        for a, b in sorted(dead, reverse=True):
            code = code[:a] + code[b:]


def render_source(eff, m, data) -> str:
    e = source_data(eff, m, data)
    code = render("effector_rt.c.j2", e=e, P=e["P"], R=f"{eff.name}_real", ks=e["ks"], ks24=e["ks24"],
                  ks16=e["ks16"])
    return unused_helpers_removed(code, e["P"])


__all__ = ["source_data", "render_source"]
