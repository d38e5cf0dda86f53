"""docs/model.md, generated from the sympy derivation and the numeric model.

``python -m mpam_codegen docs`` calls :func:`write_model_md`.  Every formula in
the file is ``sympy.latex`` of an expression of :mod:`mpam_codegen.physics.derivation`
(or of an expression built here and checked, by sympy, to equal one of them),
and every number is computed by :class:`mpam_codegen.model.Model` or by the
derivation evaluated at 30 digits.  Nothing is typed by hand, so a reader sees
exactly what is solved, and a change to the model shows up as a diff of
docs/model.md (tests/test_docs_plots.py fails until the file is regenerated).

The output is deterministic: no dates, no timings, fixed number formats.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import sympy as sp

from mpam_codegen.physics import derivation as dv
from mpam_codegen import spec as scene_mod
from mpam_codegen.physics.model import BRANCH_MIN, PY_ITERS, Model

#: The scene whose numbers the document shows (the paper's 60 mm MPAM).
SCENE = "mpam60"
#: Far pressure of the paper's Fig. 8-10 and of MODEL.md section 6 (Pa).
P_FAR = 1e8
#: MODEL.md section 6 asks for beta within this distance (rad) of the lock at P_FAR.
LOCK_TOL = 1e-4
#: The paper's locking angle, degrees, and the tolerance of "at 54.7 deg".
PAPER_LOCK_DEG = 54.7
PAPER_LOCK_TOL_DEG = 0.05
#: "approaches the lock by P_FAR": this fraction of the way from alpha to beta_lock.
APPROACH_FRACTION = 0.99
#: Inner radii (m) of the thickness study (paper Fig. 10), r_o fixed.
THICKNESS_R_I = (0.4e-3, 0.3e-3, 0.2e-3, 0.1e-3)
LAWS = ("seed-printed", "force-balance")

HEADER = ("> **Generated file: do not edit by hand.** Written by `python -m mpam_codegen docs` "
          "(mpam_codegen/docs.py) from the sympy derivation in mpam_codegen/derivation.py and "
          "the model in mpam_codegen/model.py; edit those and regenerate.")

# ----------------------------------------------------------------- formatting

def _L(e) -> str:
    return sp.latex(e)


def _g(x: float, n: int = 6) -> str:
    """Plain-text number with n significant digits (no exponent for ordinary sizes)."""
    if x == 0:
        return "0"
    if not math.isfinite(x):
        return "∞" if x > 0 else ("−∞" if x < 0 else "NaN")
    s = f"{x:.{n}g}"
    if "e" in s:
        m, e = s.split("e")
        s = f"{m}e{int(e)}"
    return s.replace("-", "−")


def _tex_num(x: float, n: int = 6) -> str:
    """LaTeX number, scientific as m \\times 10^{e}."""
    if not math.isfinite(x):
        return r"\infty" if x > 0 else r"-\infty"
    s = f"{x:.{n}g}"
    if "e" in s:
        m, e = s.split("e")
        return rf"{m} \times 10^{{{int(e)}}}"
    return s


def _kpa(p: float, n: int = 4) -> str:
    return "∞" if not math.isfinite(p) else f"{_g(p / 1e3, n)} kPa"


def _mpa(p: float, n: int = 3) -> str:
    return f"{_g(p / 1e6, n)} MPa"


def _deg(b: float, d: int = 4) -> str:
    return f"{math.degrees(b):.{d}f}°".replace("-", "−")


def _mm(x: float, d: int = 4) -> str:
    return f"{x * 1e3:+.{d}f} mm".replace("-", "−")


class _Doc:
    def __init__(self):
        self.parts: list[str] = []

    def p(self, *lines: str) -> None:
        self.parts.append("\n".join(lines))

    def h(self, level: int, title: str) -> None:
        self.parts.append("#" * level + " " + title)

    def math(self, *lines: str) -> None:
        # a line must not start like a Markdown block (list item, quote, heading) inside $$ ... $$
        lines = tuple(("{}" + ln) if ln[:1] in "+-*>#" or re.match(r"\d+[.)]", ln) else ln for ln in lines)
        body = (" \\\\\n".join(lines)) if len(lines) > 1 else lines[0]
        if len(lines) > 1:
            body = "\\begin{gathered}\n" + body + "\n\\end{gathered}"
        self.parts.append("$$\n" + body + "\n$$")

    def table(self, head: list[str], rows: list[list[str]]) -> None:
        out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        out += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
        self.parts.append("\n".join(out))

    def text(self) -> str:
        return "\n\n".join(self.parts).rstrip() + "\n"


def _same(a, b, what: str) -> None:
    """Fail the generation if the shown form ``b`` is not the derivation's ``a``."""
    diff = sp.simplify(sp.expand(sp.sympify(a - b).subs(dv.D, dv.D_value)))
    if diff != 0:
        raise RuntimeError(f"docs: the displayed {what} differs from the derivation by {diff}")


# ----------------------------------------------------------------- numbers

@lru_cache(maxsize=None)
def _scene(law: str = "force-balance", **changes):
    base = scene_mod.load(SCENE)
    return base.with_actuator(model=law, **changes)


@lru_cache(maxsize=None)
def _model(law: str = "force-balance", **changes) -> Model:
    return Model(_scene(law, **changes))


def _p_i_of_beta(m: Model, beta: float, digits: int = 30) -> float:
    """P_i(beta) = N_i / det M of the derivation, at ``digits`` digits (the explicit inverse)."""
    d = m.der
    subs = dv.values(m.act)
    b = sp.Float(beta, digits + 10)
    subs[dv.beta_c] = sp.Float(m.const.beta_c, digits + 10)
    subs[dv.beta] = b
    subs[dv.c] = sp.cot(b) ** 2
    return float((d.Ni / d.det).evalf(digits, subs=subs))


def _fwd(m: Model, p) -> dict:
    """Model.forward, with NaN where the model has no solution (seed-printed raises there)."""
    p = np.asarray(p, dtype=float)
    try:
        return m.forward(p)
    except ValueError:
        flat = np.atleast_1d(p).ravel()
        rows = []
        for x in flat:
            try:
                rows.append(m.forward(np.array([x])))
            except ValueError:
                rows.append(None)
        keys = ("dl", "beta", "dr", "p_o", "ddl_dp", "dbeta_dp", "stage")
        out = {k: np.array([r[k][0] if r is not None else np.nan for r in rows]) for k in keys}
        return {k: v.reshape(p.shape) for k, v in out.items()}


def _far_grid(m: Model, n: int = 400) -> np.ndarray:
    lo = m.const.P_c if m.has_contact else 1e3
    return np.unique(np.concatenate([[m.const.P_c] if m.has_contact else [], np.geomspace(max(lo, 1e3), P_FAR, n)]))


def _is_paper_lock(m: Model) -> bool:
    bl = m.const.beta_lock
    return bl is not None and abs(math.degrees(bl) - PAPER_LOCK_DEG) <= PAPER_LOCK_TOL_DEG


def _cos_one_pressure(m: Model) -> float:
    """Stage 0: the pressure at which cos(beta) = cos(alpha)(1 + eps0 P - k2/l0)/k1 reaches 1."""
    a, c = m.act, m.const
    if c.eps0 <= 0:
        return math.inf
    return (a.k1 / c.cos_alpha - 1 + a.k2 / a.l0) / c.eps0


def _no_contact_text(m: Model, short: bool = False) -> str:
    c = m.const
    t = f"never in contact: u_r(r_o)/P_i = {_g(c.ur0, 4)} m/Pa < 0, the tube shrinks away from the braid"
    pc1 = _cos_one_pressure(m)
    if math.isfinite(pc1) and not short:
        t += f"; stage-0 β falls from {_deg(m.act.alpha, 1)} and is undefined (cos β > 1) above {_kpa(pc1)}"
    return t


def _lock_text(m: Model, short: bool = False) -> str:
    """Why a model has no usable lock near 54.7 deg."""
    bl = m.const.beta_lock
    if bl is None:
        return _no_contact_text(m, short)
    if abs(bl - math.pi / 2) < 1e-8 or bl < 1e-8:
        return f"contact at {_kpa(m.const.P_c)}, but det M has no zero on the branch: no locking angle"
    return f"contact at {_kpa(m.const.P_c)}, but det M = 0 at {_deg(bl, 2)}, not 54.7°"


@dataclass(frozen=True)
class Verdict:
    holds: bool
    evidence: str

    def cell(self) -> str:
        return ("**holds**: " if self.holds else "**fails**: ") + self.evidence


@dataclass(frozen=True)
class Claim:
    key: str
    claim: str  # what the paper claims
    check: str  # how it is checked here
    verdicts: dict  # law -> Verdict


def _claim_no_contraction(law: str) -> Verdict:
    m = _model(law)
    sc = _scene(law)
    c = m.const
    top = min(c.P_c, sc.range.p_max)
    grid = np.linspace(sc.range.p_min, top, 401)
    grid = grid[grid < c.P_c] if math.isfinite(c.P_c) else grid
    dl = _fwd(m, grid)["dl"]
    ok = bool(np.all(np.isfinite(dl)) and np.all(dl >= 0))
    if m.has_contact:
        dlc = float(_fwd(m, c.P_c)["dl"])
        ev = (f"δl ≥ 0 on [0, P_c) = [0, {_kpa(c.P_c)}); it rises to {_g(dlc * 1e6, 4)} µm at P_c "
              f"(ν < 0.5), then contraction starts")
    elif not np.all(np.isfinite(dl)):
        ev = (f"contact never comes, and stage 0 has no solution above {_kpa(_cos_one_pressure(m))} "
              f"(cos β > 1): the model says nothing over most of [0, {_kpa(sc.range.p_max)}]")
    else:
        ev = (f"δl ≥ 0, but only because contact never comes: stage 0 over all of [0, {_kpa(sc.range.p_max)}], "
              f"the tube elongates, δl({_kpa(sc.range.p_max)}) = {_mm(float(dl[-1]), 1)}")
    return Verdict(ok, ev)


def _claim_contact(law: str) -> Verdict:
    m = _model(law)
    sc = _scene(law)
    c = m.const
    pmax = sc.range.p_max
    dlmax = float(_fwd(m, pmax)["dl"])
    ok = bool(m.has_contact and c.P_c <= pmax and dlmax < 0)
    if m.has_contact:
        ev = f"P_c = {_kpa(c.P_c)}; δl({_kpa(pmax)}) = {_mm(dlmax, 3)}"
    else:
        d = m.der
        thr = sp.solve(sp.numer(sp.together(d.ur0_per_p)), dv.r_i)
        _same(thr[0], dv.r_o * sp.sqrt(dv.nu / 2), "seed-printed contact threshold")
        thr_v = float(thr[0].subs(dv.values(m.act)))
        ev = (f"u_r(r_o)/P_i = {_g(c.ur0, 4)} m/Pa < 0: the tube shrinks away from the braid, P_c = ∞ "
              f"(contact needs r_i > r_o√(ν/2) = {_g(thr_v * 1e3, 4)} mm, "
              f"the paper's r_i is {_g(m.act.r_i * 1e3, 4)} mm)")
    return Verdict(ok, ev)


def _approach(m: Model, rising: bool) -> tuple[bool, str]:
    """Does beta approach a lock at 54.7 deg monotonically from the given side by P_FAR?"""
    if not m.has_contact or not _is_paper_lock(m):
        return False, _lock_text(m)
    c = m.const
    grid = _far_grid(m)
    beta = _fwd(m, grid)["beta"]
    d = np.diff(beta)
    mono = bool(np.all(d > 0) if rising else np.all(d < 0))
    side = bool(np.all(beta < c.beta_lock) if rising else np.all(beta > c.beta_lock))
    frac = (float(beta[-1]) - m.act.alpha) / (c.beta_lock - m.act.alpha)
    ok = mono and side and frac >= APPROACH_FRACTION
    word = "rises" if rising else "falls"
    ev = (f"β {word} monotonically from {_deg(m.act.alpha, 1)} to {_deg(float(beta[-1]))} at {_g(P_FAR, 2)} Pa, "
          f"{'below' if rising else 'above'} β_lock = {_deg(c.beta_lock)} by {_g(abs(c.beta_lock - beta[-1]), 2)} rad "
          f"({100 * frac:.2f} % of the way)")
    if not mono:
        ev += "; NOT monotone"
    if not side:
        ev += "; crosses the lock"
    return ok, ev


def _p_within(m: Model, dist: float) -> float:
    """Pressure at which beta is ``dist`` rad short of the lock (explicit P_i(beta))."""
    c = m.const
    return _p_i_of_beta(m, c.beta_lock - math.copysign(dist, c.delta_beta))


def _claim_lock35(law: str) -> Verdict:
    ok, ev = _approach(_model(law, alpha_deg=35.0), rising=True)
    return Verdict(ok, ev)


def _claim_lock70(law: str) -> Verdict:
    m70, m35 = _model(law, alpha_deg=70.0), _model(law, alpha_deg=35.0)
    ok, ev = _approach(m70, rising=False)
    if ok and m35.has_contact and _is_paper_lock(m35):
        r = []
        for dist_deg in (1.0, 0.1):
            p70, p35 = _p_within(m70, math.radians(dist_deg)), _p_within(m35, math.radians(dist_deg))
            ok = ok and p70 > p35
            r.append(f"within {dist_deg:g}° of the lock at {_mpa(p70)} against {_mpa(p35)} for α = 35° "
                     f"(×{p70 / p35:.2f})")
        ev += "; " + ", ".join(r)
    return Verdict(ok, ev)


def _claim_thickness(law: str) -> Verdict:
    ms = [_model(law, r_i=ri) for ri in THICKNESS_R_I]
    ro = ms[0].act.r_o
    bad = [(ri, m) for ri, m in zip(THICKNESS_R_I, ms) if not (m.has_contact and _is_paper_lock(m))]
    if bad:
        ev = "; ".join(f"r_i = {_g(ri * 1e3, 3)} mm: {_lock_text(m, short=True)}" for ri, m in bad)
        return Verdict(False, ev)
    p1 = [_p_within(m, math.radians(1.0)) for m in ms]
    slope = [1.0 / m.const.dP_dbeta_c for m in ms]  # dbeta/dP just after contact
    ok = all(a < b for a, b in zip(p1, p1[1:])) and all(a > b for a, b in zip(slope, slope[1:]))
    walls = ", ".join(f"{_g((ro - ri) * 1e3, 3)}" for ri in THICKNESS_R_I)
    ev = (f"walls {walls} mm (r_o = {_g(ro * 1e3, 4)} mm): within 1° of the lock at "
          + ", ".join(_mpa(p) for p in p1)
          + "; dβ/dP_i just after contact " + ", ".join(f"{math.degrees(s) * 1e6:#.3g}" for s in slope) + " °/MPa")
    return Verdict(ok, ev)


def comparison() -> list[Claim]:
    """The paper's claims, each checked for both axial laws (paper's MPAM, mpam60)."""
    specs = [
        ("no-contraction", "No contraction before contact (§2: contraction does not start until a particular pressure)",
         "δl ≥ 0 for every P_i < P_c in the scene's range", _claim_no_contraction),
        ("contact", "Contact is reached and the MPAM contracts within 800 kPa (Fig. 6, 7)",
         "P_c ≤ p_max and δl(p_max) < 0", _claim_contact),
        ("lock-below", "α = 35°: β approaches the locking angle 54.7° from below (Fig. 8)",
         f"β_lock within {PAPER_LOCK_TOL_DEG}° of 54.7°; β rises monotonically, stays below β_lock and covers "
         f"≥ {100 * APPROACH_FRACTION:g} % of α → β_lock by {_g(P_FAR, 2)} Pa", _claim_lock35),
        ("lock-above", "α = 70°: β approaches 54.7° from above, at much higher pressure (Fig. 9)",
         "as for α = 35° but falling; and the pressure to come within 1° and 0.1° of the lock is higher than for "
         "α = 35°", _claim_lock70),
        ("thickness", "A thicker tube approaches the lock more slowly, with a smaller initial slope (Fig. 10)",
         "r_i = " + ", ".join(_g(r * 1e3, 2) for r in THICKNESS_R_I) + " mm at fixed r_o: each locks at 54.7°; "
         "the pressure to come within 1° of the lock rises and dβ/dP_i at contact falls with the wall thickness",
         _claim_thickness),
    ]
    return [Claim(k, cl, ch, {law: f(law) for law in LAWS}) for k, cl, ch, f in specs]


# ----------------------------------------------------------------- document

def _section_stress(doc: _Doc) -> None:
    d = dv.derive("force-balance")
    A, Bp, Cs = sp.symbols("A B' C")
    eps, ur = dv._stress_form(A, Bp, Cs)
    doc.h(2, "1. The thick cylinder, in stress form")
    doc.p("With $u_r = c_1 r + c_2/r$ and $u_z = c_3 z$ (paper Eq. 4, $c_4 = 0$), the stress boundary conditions "
          "(2) on the bore, the outer surface and the end give, with $D = r_o^2 - r_i^2$ and $C = \\tau_{zz}$ "
          "the uniform axial stress:")
    doc.math(f"A = {_L(d.A)}", f"B' = {_L(d.Bp)}",
             f"\\varepsilon_z = c_3 = {_L(eps)}", f"u_r(r_o) = {_L(ur)}")
    c1 = ((1 - dv.nu) * A - dv.nu * Cs) / dv.E
    c2 = (1 + dv.nu) * Bp * dv.r_o**2 / dv.E
    if sp.simplify(c1 * dv.r_o + c2 / dv.r_o - ur) != 0:
        raise RuntimeError("docs: c1 r_o + c2 / r_o is not u_r(r_o)")
    doc.p("that is $u_r(r_o) = c_1 r_o + c_2 / r_o$ with")
    doc.math(f"c_1 = {_L(c1)}, \\qquad c_2 = {_L(c2)}")
    doc.p("**Check against the displacement (Lamé) form.** The textbook route writes the stresses with Lamé's "
          "parameters")
    doc.math(f"\\lambda = {_L(dv.E * dv.nu / ((1 + dv.nu) * (1 - 2 * dv.nu)))}, \\qquad "
             f"\\mu = {_L(dv.E / (2 * (1 + dv.nu)))}",
             "\\tau_{rr} = (\\lambda + 2\\mu) \\frac{\\partial u_r}{\\partial r} + \\lambda \\frac{u_r}{r} "
             "+ \\lambda \\varepsilon_z, \\qquad "
             "\\tau_{zz} = \\lambda \\left(\\frac{\\partial u_r}{\\partial r} + \\frac{u_r}{r}\\right) "
             "+ (\\lambda + 2\\mu) \\varepsilon_z")
    checks = {law: dv.derive(law, check_lame=True).lame_check for law in LAWS}
    doc.p("and solves $\\tau_{rr}(r_i) = -P_i$, $\\tau_{rr}(r_o) = -P_o$, $\\tau_{zz} = C$ for $c_1, c_2, c_3$. "
          "`derive(law, check_lame=True)` does exactly that in sympy and subtracts the stress form: "
          + ", ".join(f"`{law}`: `lame_check = {checks[law]}`" for law in LAWS)
          + ". The two forms are the same function.")
    eps_h = sp.simplify(eps.subs(dv.nu, sp.Rational(1, 2)))
    ur_h = sp.simplify(ur.subs(dv.nu, sp.Rational(1, 2)))
    doc.p("**Why the stress form.** $\\lambda$ divides by $1 - 2\\nu$: at the paper's $\\nu = 0.4999$ it is "
          f"{_g(float((dv.nu / ((1 + dv.nu) * (1 - 2 * dv.nu))).subs(dv.nu, sp.Float('0.4999'))), 5)} $E$ and the "
          "displacement form cancels large terms (about four digits lost in float), and at $\\nu = 1/2$ "
          "(incompressible) it is a division by zero. The stress form has no such division; at $\\nu = 1/2$ it is "
          "simply")
    doc.math(f"\\varepsilon_z = {_L(eps_h)}, \\qquad u_r(r_o) = {_L(ur_h)}")


def _section_laws(doc: _Doc) -> None:
    d = dv.derive("force-balance")
    s = dv.derive("seed-printed")
    T, Nt, Nz = sp.symbols("T N_theta N_z", positive=True)
    b = dv.beta
    eqs = [sp.Eq(sp.pi * dv.r_i**2 * dv.P_i, sp.pi * dv.D * dv.C + T),
           sp.Eq(Nt, dv.P_o * dv.r_o),
           sp.Eq(Nt / Nz, sp.tan(b) ** 2),
           sp.Eq(T, 2 * sp.pi * dv.r_o * Nz)]
    sol = sp.solve(eqs, [dv.C, T, Nt, Nz], dict=True)[0]
    T_sol = sp.simplify(sol[T])
    C_sol = sp.simplify(sol[dv.C])
    C_c = sp.simplify(C_sol.subs(sp.tan(b), 1 / sp.sqrt(dv.c)))
    _same(d.C, C_c, "force-balance C")
    doc.h(2, "2. The axial stress C")
    doc.h(3, "2.1 `force-balance` (the default): derivation")
    doc.p("Free body of the end cap. The pressure pushes the cap out over the bore, $\\pi r_i^2 P_i$; the tube "
          "wall pulls it back with $C$ over its area $\\pi D$, and the braid with its axial tension $T$. The braid "
          "is a helical net of inextensible fibres at angle $\\beta$ to the axis, pressed from inside by the "
          "contact pressure $P_o$: its hoop line force is $N_\\theta = P_o r_o$, and a fibre net in equilibrium "
          "carries $N_\\theta / N_z = \\tan^2\\beta$. The four equations")
    doc.math(*[_L(e) for e in eqs])
    doc.p("solve (sympy) to")
    doc.math(f"T = {_L(T_sol)}", f"C = {_L(C_sol)}")
    doc.p("and with $c = \\cot^2\\beta$ this is the derivation's law, in contact and before contact ($P_o = 0$):")
    doc.math(f"C = {_L(d.C)}", f"C_0 = {_L(d.C0)}")
    doc.p("The paper's (5)-(7) is this balance with $P_o$ replaced by $P_i$ (the thin-bladder Chou-Hannaford "
          "assumption; MODEL.md section 3).")
    doc.h(3, "2.2 `seed-printed`: the law as the paper prints it")
    doc.p("$C = +P_s$ with $P_s = P_a^b + P_a^{P_i}$ exactly as (2), (6), (7) print it; before contact "
          "$P_s = P_a^{P_i}$:")
    doc.math(f"C = {_L(s.C)}", f"C_0 = {_L(s.C0)}")
    thr = sp.solve(sp.numer(sp.together(s.ur0_per_p)), dv.r_i)[0]
    jump = sp.factor(sp.simplify(s.C.subs(dv.P_o, 0) - s.C0))
    m = _model("seed-printed")
    doc.p("Before contact this gives")
    doc.math(f"\\frac{{u_r(r_o)}}{{P_i}} = {_L(s.ur0_per_p)}, \\qquad "
             f"\\frac{{\\varepsilon_z}}{{P_i}} = {_L(s.eps0_per_p)}")
    doc.p(f"which is positive only for $r_i > {_L(thr)}$ = {_g(float(thr.subs(dv.values(m.act))) * 1e3, 4)} mm. For "
          f"the paper's MPAM ($r_i$ = {_g(m.act.r_i * 1e3, 3)} mm) $u_r(r_o)/P_i$ = {_g(m.const.ur0, 4)} m/Pa: "
          "the tube shrinks away from the braid and never touches it, while it lengthens by "
          f"$\\varepsilon_z / P_i$ = {_g(m.const.eps0, 4)} /Pa ({100 * m.const.eps0 * _scene('seed-printed').range.p_max:.0f} % "
          f"at {_kpa(_scene('seed-printed').range.p_max, 3)}). Where contact does happen "
          "(thinner walls) the printed law jumps at contact by")
    doc.math(f"C\\big|_{{P_o = 0}} - C_0 = {_L(jump)}")
    doc.p("so $P_i(\\beta_c) \\ne P_c$ and $\\beta$ is discontinuous at $P_c$. The law is kept, in Python only "
          "(no C code), so the printed equations can be compared with the consistent model (section 8).")


def _section_stages(doc: _Doc) -> None:
    d = dv.derive("force-balance")
    doc.h(2, "3. The two stages")
    doc.p("Braid kinematics, paper (10)-(11), gives the strain the braid allows, (13):")
    doc.math(f"\\varepsilon_z = {_L(d.e_beta)}, \\qquad \\delta l = l_0 \\varepsilon_z")
    doc.h(3, "Stage 0, before contact ($P_i < P_c$)")
    doc.p("$P_o = 0$, $C = C_0$; everything is linear in $P_i$ and $\\beta$ is closed form:")
    doc.math(f"\\frac{{\\varepsilon_z}}{{P_i}} = \\varepsilon_0 = {_L(d.eps0_per_p)}, \\qquad "
             f"\\frac{{u_r(r_o)}}{{P_i}} = {_L(d.ur0_per_p)}",
             "\\beta = \\arccos\\left(\\frac{\\cos\\alpha}{k_1}\\left(1 + \\varepsilon_0 P_i - \\frac{k_2}{l_0}"
             "\\right)\\right)")
    eps_c = sp.factor(sp.simplify((d.eps0_per_p * d.P_c).subs(dv.D, dv.D_value)))
    Pc_nice = dv.E * dv.gap * dv.D / ((2 - dv.nu) * dv.r_i**2 * dv.r_o)
    _same(d.P_c, Pc_nice, "P_c")
    doc.p("The contact pressure closes the gap $\\delta$, and $\\beta_c$ is the stage-0 angle there:")
    doc.math(f"P_c = \\frac{{\\delta}}{{u_r(r_o)/P_i}} = {_L(d.P_c)} = {_L(Pc_nice)}",
             f"\\varepsilon_z(P_c) = \\varepsilon_0 P_c = {_L(eps_c)}",
             f"\\beta_c = \\arccos\\left(\\frac{{\\cos\\alpha}}{{k_1}}\\left(1 + {_L(eps_c)} - \\frac{{k_2}}{{l_0}}"
             "\\right)\\right)")
    doc.p("($\\delta = 0$ gives $P_c = 0$.) At $\\nu < 1/2$ the tube lengthens a little before contact, and at "
          "$\\nu = 1/2$ not at all.")
    doc.h(3, "Stage 1, in contact ($P_i \\ge P_c$)")
    doc.p("Unknowns $\\beta$ and $P_o$; (12) measured from the moment of contact (it is the printed (12) when "
          "$\\delta = 0$, $k_1 = 1$, $k_2 = 0$, and makes $\\delta l$ continuous at $P_c$) and (13):")
    doc.math(f"(12)\\quad u_r(r_o) = {_L(d.g_beta)}", f"(13)\\quad \\varepsilon_z = {_L(d.e_beta)}")


def _section_system(doc: _Doc) -> None:
    d = dv.derive("force-balance")
    m = _model()
    c = m.const
    doc.h(2, "4. The 2×2 contact system and the locking angle")
    doc.p("For a fixed $\\beta$, (13) and (12) are affine in $(P_i, P_o)$. Scaled by $D E$ (and (12) by "
          "$1/r_o$), with $c = \\cot^2\\beta$:")
    doc.math(f"M \\begin{{bmatrix}} P_i \\\\ P_o \\end{{bmatrix}} = b, \\qquad M = {_L(d.M)}, \\qquad b = {_L(d.b)}")
    doc.math(f"\\det M = {_L(d.det)}")
    doc.p("$\\det M$ is affine in $c$. It vanishes at the locking angle, where $P_i(\\beta) = N_i/\\det M \\to "
          "\\infty$: no finite pressure takes the braid past it.")
    half = sp.simplify(d.c_lock.subs(dv.nu, sp.Rational(1, 2)))
    lock_half = sp.atan(1 / sp.sqrt(half))
    vals = dv.values(m.act)
    cl = d.c_lock.evalf(30, subs=vals)
    doc.math(f"\\det M = 0 \\iff c_{{lock}} = \\cot^2\\beta_{{lock}} = {_L(d.c_lock)}",
             f"\\nu = \\tfrac12:\\quad c_{{lock}} = {_L(half)}, \\quad \\beta_{{lock}} = {_L(lock_half)} = "
             f"{float(sp.deg(lock_half)):.7f}^\\circ")
    doc.p(f"independent of the radii at $\\nu = 1/2$. For the paper's MPAM ($\\nu = 0.4999$, $r_i$ = "
          f"{_g(m.act.r_i * 1e3, 3)} mm, $r_o$ = {_g(m.act.r_o * 1e3, 4)} mm): $c_{{lock}}$ = {_g(float(cl), 10)}, "
          f"$\\beta_{{lock}}$ = {math.degrees(c.beta_lock):.6f}° (the model's constant, "
          f"{_g(c.beta_lock, 12)} rad). The lock depends only on $\\nu$ and $r_i/r_o$, not on $\\alpha$.")
    doc.h(3, "Explicit $P_i(\\beta)$ and $P_o(\\beta)$ (Cramer)")
    DE = dv.D * dv.E
    tidy = lambda e: sp.collect(sp.expand(e), [dv.k1, dv.k2, dv.gap, dv.r_b], func=sp.factor)  # noqa: E731
    parts_i = sp.collect(sp.expand(d.Ni / DE), dv.c, evaluate=False)
    n0, n1 = tidy(parts_i.get(sp.S.One, 0)), tidy(parts_i.get(dv.c, 0))
    no = tidy(d.No / DE)
    _same(d.Ni, DE * (n0 + dv.c * n1), "N_i")
    _same(d.No, DE * no, "N_o")
    doc.math("P_i(\\beta) = \\frac{N_i(\\beta)}{\\det M}, \\qquad P_o(\\beta) = \\frac{N_o(\\beta)}{\\det M}",
             f"\\frac{{N_i}}{{D E}} = {_L(n0)}", f"+ \\; c \\left({_L(n1)}\\right)",
             f"\\frac{{N_o}}{{D E}} = {_L(no)}")
    doc.p("So the **inverse** needs no iteration: a wanted $\\delta l$ gives $\\cos\\beta = \\frac{\\cos\\alpha}"
          "{k_1}\\left(1 + \\frac{\\delta l - k_2}{l_0}\\right)$ by (13), then $P_i = N_i/\\det M$. The "
          "**forward** map is a scalar root in $\\beta$ on the branch from $\\beta_c$ (where $P_i = P_c$) to "
          "$\\beta_{lock}$ (where $P_i \\to \\infty$); $P_i(\\beta)$ rises monotonically along it, and "
          "$d\\delta l/dP_i = (d\\delta l/d\\beta) / (dP_i/d\\beta)$.")


def _section_solve(doc: _Doc) -> None:
    d = dv.derive("force-balance")
    P, s = sp.symbols("P s")
    b = dv.beta
    sdet = sp.factor(sp.simplify(sp.expand(sp.sin(b) ** 2 * d.det.subs(dv.c, sp.cos(b) ** 2 / sp.sin(b) ** 2))))
    R = sp.sin(b) ** 2 * (sp.Symbol("\\det M") * P - sp.Symbol("N_i")) / (dv.E * dv.r_o**2 * s)
    doc.h(2, "5. What the model solves (model.py)")
    doc.p("The branch is parametrised by $u \\in [0, 1]$, so contracting ($\\alpha < 54.7°$, $\\beta$ rises) and "
          "elongating ($\\alpha > 54.7°$, $\\beta$ falls) actuators share one code path:")
    doc.math("\\beta(u) = \\beta_c + u\\,\\Delta\\beta, \\qquad \\Delta\\beta = \\beta_{lock} - \\beta_c",
             f"R(u, P) = {_L(R)}")
    doc.p("with $s = |\\det M(\\beta_c)| \\sin^2\\beta_c / (E r_o^2)$ a fixed scale. $c = \\cot^2\\beta$ makes "
          "$\\det M$ and $N_i$ singular at $\\beta = 0$, but $\\sin^2\\beta$ clears it:")
    doc.math(f"\\sin^2\\beta \\, \\det M = {_L(sdet)}")
    doc.p("so $R$ is smooth on the closed branch, with no pole at the lock (where $P_i(\\beta) = N_i/\\det M$ has "
          "one). For $P \\ge P_c$, $R$ has the sign of $\\det M(\\beta_c)$ at $u = 0$ and the opposite sign at "
          "$u = 1$: the root is bracketed.")
    doc.p("The solve, per pressure:",
          "",
          "1. first guess $u_0 = q / (q + K)$, $q = \\max(P - P_c, 0)$, $K = \\Delta\\beta \\, dP_i/d\\beta|_{\\beta_c}$: "
          "the exact slope at contact and a pole at the lock;",
          f"2. {PY_ITERS} Newton steps in $u$, each safeguarded by the bracket: the bracket $[lo, hi] \\subset [0, 1]$ "
          "shrinks by the sign of $R$, and a step leaving it is replaced by bisection. This keeps a far start "
          "($P$ = 10 MPa) off the spurious root beyond the lock;",
          "3. CasADi's `rootfinder` (`newton`) polishes $u$;",
          "4. derivatives by the implicit function theorem (CasADi differentiates through the rootfinder): "
          "$du/dP = -(\\partial R/\\partial P)/(\\partial R/\\partial u)$, $d\\beta/dP_i = \\Delta\\beta\\,du/dP$, "
          "$d\\delta l/dP_i = -l_0 k_1 \\frac{\\sin\\beta}{\\cos\\alpha} \\, d\\beta/dP_i$.",
          "",
          "Stage 0 is closed form; at $P_i = P_c$ exactly the contact stage is used, so the derivatives there are "
          f"stage 1's (from above: the curve has a kink). A scene whose $\\beta_c$ lies within {BRANCH_MIN:g} rad "
          "of $\\beta_{lock}$ is refused (empty branch).")
    M = d.M
    m11_at = sp.factor(M[1, 1].subs(dv.c, dv.nu))
    doc.h(3, "How $P_o$ is recovered")
    doc.p("Not from $N_o/\\det M$ (0/0-like near the lock), but as the least-squares solution of both rows for the "
          "solved $(\\beta, P_i)$, with the residuals $r = b - M_{:,0} P_i$:")
    doc.math("P_o = \\frac{M_{01} r_0 + M_{11} r_1}{M_{01}^2 + M_{11}^2}, \\qquad r_0 = b_0 - M_{00} P_i, "
             "\\quad r_1 = b_1 - M_{10} P_i")
    doc.p(f"The denominator never vanishes: $M_{{01}} = {_L(M[0, 1])}$ is zero only at $c = \\nu$, where "
          f"$M_{{11}} = {_L(m11_at)} < 0$ for $0 < \\nu \\le 1/2$. It is well conditioned on the whole branch, "
          "the lock included.")


def _section_numbers(doc: _Doc) -> None:
    m = _model()
    a, c = m.act, m.const
    sc = _scene()
    pmax = sc.range.p_max
    f = _fwd(m, [pmax, P_FAR])
    dist_far = abs(c.beta_lock - float(f["beta"][1]))
    p_tol = _p_within(m, LOCK_TOL)
    pc_hp = m.der.P_c.evalf(25, subs=dv.values(a))
    doc.h(2, f"6. Numbers for the paper's MPAM (`{SCENE}`)")
    doc.p(f"$E$ = {_g(a.E / 1e6, 3)} MPa, $\\nu$ = {_g(a.nu)}, $r_i$ = {_g(a.r_i * 1e3)} mm, $r_b$ = "
          f"{_g(a.r_b * 1e3)} mm, $\\delta$ = {_g(a.gap * 1e3)} mm ($r_o$ = {_g(a.r_o * 1e3, 4)} mm), "
          f"$\\alpha$ = {_g(a.alpha_deg)}°, $l_0$ = {_g(a.l0 * 1e3)} mm, $k_1$ = {_g(a.k1)}, $k_2$ = {_g(a.k2)} m, "
          f"law `{a.model}`.")
    rows = [
        ["contact pressure $P_c$", f"{_g(c.P_c, 12)} Pa (exact: {sp.sstr(pc_hp)})"],
        ["contact angle $\\beta_c$", f"{math.degrees(c.beta_c):.6f}°"],
        ["locking angle $\\beta_{lock}$", f"{math.degrees(c.beta_lock):.6f}°"],
        [f"$\\beta$ at {_kpa(pmax, 3)}", f"{math.degrees(float(f['beta'][0])):.4f}°"],
        [f"$\\delta l$ at {_kpa(pmax, 3)}", _mm(float(f["dl"][0]))],
        [f"$\\delta r$, $P_o$ at {_kpa(pmax, 3)}",
         f"{_g(float(f['dr'][0]) * 1e6, 5)} µm, {_kpa(float(f['p_o'][0]), 5)}"],
        [f"$\\beta$ at {_g(P_FAR, 2)} Pa", f"{math.degrees(float(f['beta'][1])):.5f}°"],
        [f"$\\beta_{{lock}} - \\beta$ at {_g(P_FAR, 2)} Pa", f"{_g(dist_far, 3)} rad"],
        [f"pressure for $\\beta_{{lock}} - \\beta$ = {_g(LOCK_TOL)} rad", f"{_g(p_tol, 3)} Pa"],
    ]
    doc.table(["quantity", "value"], rows)


def _section_comparison(doc: _Doc) -> None:
    doc.h(2, "7. The paper's claims: `seed-printed` against `force-balance`")
    doc.p(f"Computed for the paper's MPAM (`{SCENE}`, with $\\alpha$ or $r_i$ changed where the claim says so), "
          "with each law. `holds` / `fails` is decided by the check in the second column, and the numbers are "
          "the ones that decide it.")
    rows = []
    for cl in comparison():
        rows.append([cl.claim, cl.check] + [cl.verdicts[law].cell() for law in LAWS])
    doc.table(["paper's claim", "check"] + [f"`{law}`" for law in LAWS], rows)


def _section_decisions(doc: _Doc) -> None:
    m = _model()
    a, c = m.act, m.const
    f = _fwd(m, [c.P_c, P_FAR])
    dlc = a.l0 * c.eps0 * c.P_c
    beta0 = math.acos(c.cos_alpha * (1 - a.k2 / a.l0) / a.k1)
    p_zero = _p_i_of_beta(m, beta0)
    half = 0.5 * dlc
    p_inv = float(m.inverse(half))
    beta_half = math.acos(c.cos_alpha * (1 + (half - a.k2) / a.l0) / a.k1)
    p_second = _p_i_of_beta(m, beta_half)
    pc_hp = m.der.P_c.evalf(40, subs=dv.values(a))
    below = float(np.nextafter(c.P_c, -np.inf))
    exact_up = sp.Float(c.P_c, 40) >= pc_hp and sp.Float(below, 40) < pc_hp
    dist_far = abs(c.beta_lock - float(f["beta"][1]))
    p_tol = _p_within(m, LOCK_TOL)
    m70 = _model(alpha_deg=70.0)
    m35 = _model(alpha_deg=35.0)
    r1 = _p_within(m70, math.radians(1)) / _p_within(m35, math.radians(1))
    sp_m = _model("seed-printed")
    doc.h(2, "8. Decisions and findings where MODEL.md is silent or off")
    items = [
        f"**The inverse returns the lowest pressure.** With $\\nu < 1/2$, $\\delta l(P_i)$ first rises (stage 0, "
        f"the tube lengthens) to {_g(dlc * 1e6, 4)} µm at $P_c$, then falls; it is back to 0 at "
        f"{_g(p_zero, 8)} Pa. A wanted $\\delta l$ in $(0, {_g(dlc * 1e6, 4)}]$ µm is reached twice: "
        f"for $\\delta l$ = {_g(half * 1e6, 4)} µm at {_g(p_inv, 6)} Pa (stage 0) and at {_g(p_second, 8)} Pa "
        "(contact). `Model.inverse` returns the lower one.",
        f"**$P_c$ is rounded up to the working precision.** The exact $P_c$ = {sp.sstr(pc_hp.evalf(25))} Pa; the "
        f"model stores {_g(c.P_c, 17)} Pa, the smallest double not below it "
        f"({'checked' if exact_up else 'NOT the case'}), so `p >= P_c` in double decides the stage exactly "
        "as the exact comparison would.",
        f"**$P_o$ at $P_c$ is {_g(float(f['p_o'][0]), 3)} Pa, not 0.** The exact value is 0; the rounding of "
        "$P_c$ and $\\beta_c$ leaves a residual of this size in the least-squares $P_o$. It is not clamped.",
        f"**$\\beta$ at {_g(P_FAR, 2)} Pa is {_g(dist_far, 3)} rad from the lock, not within {_g(LOCK_TOL)} rad** "
        f"as MODEL.md section 6 suggests. Within {_g(LOCK_TOL)} rad needs {_g(p_tol, 3)} Pa (explicit "
        f"$P_i(\\beta_{{lock}} - {_g(LOCK_TOL)})$). Tests of the far range should use about 5e8 Pa for the "
        f"{_g(LOCK_TOL)} rad statement, or a tolerance of 5e-4 rad at {_g(P_FAR, 2)} Pa.",
        f"**\"Far higher pressure\" for $\\alpha = 70°$ is a factor of about {r1:.1f}** (to come within 1° of the "
        "lock), not orders of magnitude; the claim holds as \"higher\" (section 7).",
        f"**Fig. 10 is drawn at $r_o$ = {_g(a.r_o * 1e3, 4)} mm** ($r_b - \\delta$ of the scene) with $r_i$ varied; "
        "the paper's caption says $r_o$ = 0.55 mm, which is the braid radius $r_b$.",
        f"**`seed-printed`, stage 0, has no angle beyond a pressure.** Its $\\varepsilon_0$ = "
        f"{_g(sp_m.const.eps0, 4)} /Pa makes $\\cos\\beta = \\cos\\alpha (1 + \\varepsilon_0 P_i)$ exceed 1 above "
        f"{_kpa(_cos_one_pressure(sp_m))} for $\\alpha$ = {_g(sp_m.act.alpha_deg)}°; `Model.forward` raises "
        "a ValueError naming that pressure there (and likewise outside the printed law's contact branch, "
        "which covers only the pressures $[P_i(\\beta_c), P_{sup})$ because the printed law is not "
        "consistent at contact).",
    ]
    doc.p(*[f"- {t}" for t in items])


def figure_names(name: str) -> dict[str, str]:
    """File names of the figures of scene ``name``, by key."""
    return {"dl": f"{name}_fig6_dl.png", "alpha": f"{name}_fig8_9_alpha.png",
            "thickness": f"{name}_fig10_thickness.png"}


def _section_figures(doc: _Doc) -> None:
    doc.h(2, "9. Figures")
    doc.p(f"`python -m mpam_codegen plot --scene {SCENE} --out docs/figures` draws them in the manner of the "
          "paper's Fig. 6-10.")
    titles = {"dl": "δl against P_i (Fig. 6/7)", "alpha": "β against P_i for α = 35° and 70° (Fig. 8/9)",
              "thickness": "β against P_i for several wall thicknesses (Fig. 10)"}
    for key, name in figure_names(SCENE).items():
        doc.p(f"![{titles[key]}](figures/{name})")


def model_md() -> str:
    """The text of docs/model.md."""
    doc = _Doc()
    doc.p(HEADER)
    doc.h(1, "The MPAM static model, as solved")
    doc.p("This is what `mpam_codegen` solves, printed from the sympy expressions it solves "
          "(mpam_codegen/derivation.py) and evaluated by the model it generates C from (mpam_codegen/model.py). "
          "Equation numbers (1)-(15) are the paper's; MODEL.md is the specification. SI units: Pa (gauge), m, rad.")
    _section_stress(doc)
    _section_laws(doc)
    _section_stages(doc)
    _section_system(doc)
    _section_solve(doc)
    _section_numbers(doc)
    _section_comparison(doc)
    _section_decisions(doc)
    _section_figures(doc)
    return doc.text()


def write_model_md(path) -> Path:
    """Write docs/model.md to ``path`` (bytes identical on every run); return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(model_md().encode("utf-8"))
    return path
