"""``fit``: actuator parameters from measured pressure against displacement (docs/fit.md).

The residuals are r_j = dl(P_j; q) - dl_j in metres, dl from the force-balance model as CasADi
functions of the parameters (:mod:`.parametric`), the Jacobian d r / d q from CasADi and the
implicit function theorem (no finite differences).  The solver is Levenberg-Marquardt with box
bounds (the scene validator's sanity limits), written here in numpy: the residual is a
per-point root solve (stage 1) or closed form (stage 0), switched at P_c(q), which a
least-squares method handles directly, and its Jacobian at the optimum is the one the
standard errors need.  With inflation and deflation data the fit is to the mean curve (the
paper's section 3): at each pressure the mean of the inflation mean and the deflation mean.
"""
from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from mpam_codegen.calibrate.data import (DIRECTIONS, LENGTH_UNITS, PRESSURE_UNITS, Data, DataError,
                                         check_against_scene, read_csv)
from mpam_codegen.calibrate.parametric import KEYS, Infeasible, parametric, q_of
from mpam_codegen.physics.model import Model
from mpam_codegen.spec import Scene, SceneError, load
from mpam_codegen.version import __version__

#: Parameters a fit may free (l0 is measured with a ruler; the law is a choice, not a number).
FREE_ALLOWED = ("k1", "k2", "E", "gap", "r_i", "r_b", "alpha_deg", "nu")
#: The paper's measurement error of the displacement (seed paper, section 3), m.
MEASUREMENT_ERROR = 1e-4
#: Identifiability warning thresholds (docs/fit.md).
CORR_WARN = 0.95
COND_WARN = 1e3
#: Levenberg-Marquardt stopping rules.
MAX_ITER = 200
XTOL = 1e-13
GTOL = 1e-14

UNITS = {"k1": "", "k2": "m", "E": "Pa", "gap": "m", "r_i": "m", "r_b": "m", "alpha_deg": "deg", "nu": ""}


class FitError(SceneError):
    """A fit that cannot be made (bad --free, a base scene fit does not support, no convergence)."""


def parse_free(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(","))
    for n in names:
        if n not in FREE_ALLOWED:
            raise FitError(f"--free {text}: {n!r} is not a parameter fit can free (allowed: {', '.join(FREE_ALLOWED)})")
    if len(set(names)) != len(names):
        raise FitError(f"--free {text}: names a parameter twice")
    return names


# ---------------------------------------------------------------------------- the curve to fit
@dataclass
class Curve:
    """What the residuals compare: pressures and displacements, one per fitted point."""

    p: np.ndarray
    y: np.ndarray
    rows: np.ndarray  # a file row of each point (the first row at that pressure for level means)
    mean_curve: bool  # True: level means of inflation and deflation
    sd: np.ndarray  # spread (sample standard deviation) of every measurement at the pressure, 0 if one
    count: np.ndarray  # measurements at the pressure
    y_inflate: np.ndarray | None = None
    y_deflate: np.ndarray | None = None
    interpolated: int = 0  # levels where one direction's mean was interpolated
    dropped: list = field(default_factory=list)  # pressures left out (one direction only, outside the other's range)


def _level_stats(p: np.ndarray, y: np.ndarray):
    levels, inv = np.unique(p, return_inverse=True)
    count = np.bincount(inv)
    mean = np.bincount(inv, weights=y) / count
    sq = np.bincount(inv, weights=(y - mean[inv]) ** 2)
    sd = np.where(count > 1, np.sqrt(sq / np.maximum(count - 1, 1)), 0.0)
    return levels, inv, mean, sd, count


def curve_of(d: Data) -> Curve:
    """The points the fit compares: every row, or with both directions the mean curve."""
    levels, inv, _, sd, count = _level_stats(d.p, d.dl)
    first_row = np.array([d.rows[np.nonzero(inv == k)[0][0]] for k in range(len(levels))])
    if not d.both_directions:
        return Curve(d.p.copy(), d.dl.copy(), d.rows.copy(), False, sd[inv], count[inv])
    dirs = np.array(d.direction)
    means = {}
    for name in DIRECTIONS:
        m = dirs == name
        lv, _, mu, _, _ = _level_stats(d.p[m], d.dl[m])
        means[name] = (lv, mu)
    y_dir, keep, interp = {}, np.ones(len(levels), bool), 0
    for name in DIRECTIONS:
        lv, mu = means[name]
        have = np.isin(levels, lv)
        inside = (levels >= lv[0]) & (levels <= lv[-1])
        y_dir[name] = np.interp(levels, lv, mu)
        keep &= have | inside
        interp += int(np.sum(~have & inside))
    dropped = [float(x) for x in levels[~keep]]
    y = 0.5 * (y_dir["inflate"] + y_dir["deflate"])
    return Curve(levels[keep], y[keep], first_row[keep], True, sd[keep], count[keep],
                 y_dir["inflate"][keep], y_dir["deflate"][keep], interp, dropped)


# ------------------------------------------------------------------------------- the solver
@dataclass
class LMResult:
    x: np.ndarray
    r: np.ndarray
    J: np.ndarray
    iterations: int
    evaluations: int
    converged: bool
    reason: str


def levenberg_marquardt(fun, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> LMResult:
    """Minimise 0.5 |r(x)|^2 over the box [lo, hi].

    ``fun(x)`` returns (r, J) or raises :class:`Infeasible` (then the step is refused and the
    damping raised).  Marquardt's scaling (the Jacobian's column norms, never decreasing) makes
    the damping independent of the parameters' units; a parameter at a bound whose gradient
    points outward is held there for the step (an active set); trial points are projected
    onto the box; the gain ratio steers the damping (Nielsen's update).
    """
    x = np.clip(np.asarray(x0, float), lo, hi)
    r, J = fun(x)
    cost = 0.5 * float(r @ r)
    d = np.maximum(np.linalg.norm(J, axis=0), 1e-300)
    lam, nu_up = 1e-3, 2.0
    evals, reason = 1, ""
    for it in range(1, MAX_ITER + 1):
        g = J.T @ r
        d = np.maximum(d, np.linalg.norm(J, axis=0))
        active = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
        free = ~active
        # convergence on the scaled gradient: cosine of the angle between r and the columns of J
        if free.any():
            cosang = np.abs(g[free]) / (d[free] * max(math.sqrt(2 * cost), 1e-300))
            if np.max(cosang) <= GTOL:
                return LMResult(x, r, J, it - 1, evals, True, "gradient orthogonal to the residuals")
        else:
            return LMResult(x, r, J, it - 1, evals, True, "every parameter at a bound")
        while True:
            Jf = J[:, free]
            A = np.vstack([Jf, np.diag(math.sqrt(lam) * d[free])])
            b = np.concatenate([-r, np.zeros(int(free.sum()))])
            step_f = np.linalg.lstsq(A, b, rcond=None)[0]
            step = np.zeros_like(x)
            step[free] = step_f
            xn = np.clip(x + step, lo, hi)
            s = xn - x
            small = np.linalg.norm(d * s) <= XTOL * (np.linalg.norm(d * x) + XTOL)
            pred = cost - 0.5 * float(np.sum((r + J @ s) ** 2))
            try:
                rn, Jn = fun(xn)
                evals += 1
                cost_n = 0.5 * float(rn @ rn)
                ok = np.isfinite(cost_n)
            except Infeasible:
                ok, cost_n = False, math.inf
            rho = (cost - cost_n) / pred if ok and pred > 0 else -1.0
            refused_infeasible = not ok
            if rho > 1e-4:
                x, r, J = xn, rn, Jn
                done = small or cost - cost_n <= 1e-15 * cost or cost_n == 0
                cost = cost_n
                lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
                nu_up = 2.0
                if done:
                    return LMResult(x, r, J, it, evals, True, "relative step below 1e-13" if small else
                                    "cost reduction below 1e-15 relative")
                break
            if small:
                if refused_infeasible:
                    # the damping shrank the step because trial points left the valid region, not because
                    # the minimum is reached
                    return LMResult(x, r, J, it, evals, False, "stopped at the edge of the parameters for which "
                                    "the scene is valid (a limit coupling two free parameters, spec/scene.py)")
                return LMResult(x, r, J, it, evals, True, "relative step below 1e-13")
            lam *= nu_up
            nu_up *= 2
            if lam > 1e30:
                return LMResult(x, r, J, it, evals, False, "damping exhausted: no step lowers the cost")
    return LMResult(x, r, J, MAX_ITER, evals, False, f"{MAX_ITER} iterations")


def bounds_of(scene: Scene, free: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds of the free parameters from the scene validator's limits (spec/scene.py), the
    other parameters at their base values.  Limits coupling two free parameters (r_i < r_b - gap)
    are enforced by refusing trial points the validator rejects."""
    a = scene.actuator
    r_o = a.r_b - a.gap
    below = 1 - 1e-12
    table = {
        "k1": (0.01, 100.0),
        "k2": (-a.l0, a.l0),
        "E": (1e3, 1e12),
        "nu": (1e-9, 0.5),
        "alpha_deg": (0.5, 89.5),
        "gap": (0.0, (a.r_b - a.r_i / (1 - 1e-6)) * below),
        "r_i": (r_o * 1e-4, r_o * (1 - 1e-6) * below),
        "r_b": (max(1e-6, (a.gap + a.r_i / (1 - 1e-6)) / below), min(1.0, a.gap * 1e9 if a.gap > 0 else 1.0,
                                                                     a.r_i * 1e4 + a.gap)),
    }
    lo = np.array([table[k][0] for k in free])
    hi = np.array([table[k][1] for k in free])
    return lo, hi


# ------------------------------------------------------------------------------- the result
@dataclass
class FitResult:
    base: Scene
    fitted: Scene
    data: Data
    curve: Curve
    free: tuple[str, ...]
    x0: np.ndarray
    x: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    se: np.ndarray
    corr: np.ndarray
    cond: float
    residuals: np.ndarray  # curve points, m
    raw_residuals: np.ndarray  # every data row against the fitted curve, m
    beta_residuals: np.ndarray | None  # rad, when the data have beta
    s: float  # residual standard deviation sqrt(SSR / (n - m)), m
    dl_scale: float  # largest |dl| of the fitted points, m
    lm: LMResult
    warnings: list[str]
    hysteresis: dict | None  # {"max": m, "p_at_max": Pa, "mean": m, "levels": n}

    @property
    def standard_error_pct(self) -> float:
        """The paper's "standard error" (docs/fit.md): s / max |dl|, in percent."""
        return 100 * self.s / self.dl_scale

    @property
    def values(self) -> dict:
        return dict(zip(self.free, (float(v) for v in self.x)))

    @property
    def at_bound(self) -> list[str]:
        tol = 1e-9
        return [k for k, v, lo, hi in zip(self.free, self.x, self.lo, self.hi)
                if abs(v - lo) <= tol * max(abs(lo), abs(v), 1e-300) or abs(v - hi) <= tol * max(abs(hi), abs(v))]


def _statistics(J: np.ndarray, r: np.ndarray, m: int):
    n = len(r)
    s2 = float(r @ r) / (n - m)
    col = np.linalg.norm(J, axis=0)
    col = np.where(col > 0, col, 1.0)
    Js = J / col
    _, S, Vt = np.linalg.svd(Js, full_matrices=False)
    cond = float(S[0] / S[-1]) if S[-1] > 0 else math.inf
    rank_ok = S > S[0] * 1e-15
    inv_s2 = np.where(rank_ok, 1 / np.where(rank_ok, S, 1) ** 2, 0.0)
    Cs = (Vt.T * inv_s2) @ Vt  # (Js^T Js)^-1 on the determined subspace
    cov = s2 * Cs / np.outer(col, col)
    se = np.sqrt(np.maximum(np.diag(cov), 0))
    if not rank_ok.all():
        null = np.abs(Vt[~rank_ok]).max(axis=0) > 1e-3
        se = np.where(null, math.inf, se)
    dC = np.sqrt(np.maximum(np.diag(Cs), 1e-300))
    corr = Cs / np.outer(dC, dC)
    np.fill_diagonal(corr, 1.0)
    return math.sqrt(s2), se, corr, cond, Vt[-1]


def _identifiability(free, corr, cond, weakest) -> list[str]:
    out = []
    m = len(free)
    for i in range(m):
        for j in range(i + 1, m):
            if abs(corr[i, j]) > CORR_WARN:
                out.append(f"the data cannot separate {free[i]} and {free[j]}: correlation {corr[i, j]:+.4f} "
                           f"(|correlation| > {CORR_WARN}); fix one of them or measure more")
    if cond > COND_WARN:
        names = [f"{weakest[k]:+.2f} {free[k]}" for k in np.argsort(-np.abs(weakest)) if abs(weakest[k]) > 0.1]
        out.append(f"condition number {cond:.3g} of the column-scaled Jacobian (> {COND_WARN:g}): the data "
                   f"determine only combinations of the parameters; the weakest is {' '.join(names)} "
                   f"(parameters {', '.join(free[k] for k in range(m) if abs(weakest[k]) > 0.1)})")
    return out


def fit(base: Scene, data: Data, free: tuple[str, ...], name: str | None = None, out_source: str = "<fitted>") -> FitResult:
    """Fit the free parameters of ``base`` to ``data`` (raises :class:`FitError` / :class:`DataError`)."""
    a = base.actuator
    if a.model != "force-balance":
        raise FitError(f"{base.source}: [actuator] model = {a.model!r}: fit supports model = 'force-balance' only "
                       "(the printed law has no consistent contact branch to fit, docs/model.md)")
    P = parametric()
    q0 = q_of(a)
    idx = np.array([KEYS.index(k) for k in free])
    try:
        base_eval = P.evaluate(data.p, q0, jac=False)
        dl_base = base_eval["dl"]
    except Infeasible:
        dl_base = None
    P_c0 = P.constants(q0)["P_c"]
    check_against_scene(data, a.l0, a.alpha_deg, P_c0, len(free), free, dl_base)
    curve = curve_of(data)
    if len(np.unique(curve.p)) <= len(free):
        raise DataError(f"{data.where(len(data) - 1, 'p_i')}: the mean curve has {len(curve.p)} pressure(s) for "
                        f"{len(free)} free parameter(s): at least {len(free) + 1} are needed")
    lo, hi = bounds_of(base, free)
    x0 = np.clip(q0[idx], lo, hi)
    state = {"u": None}

    def q_at(x):
        q = q0.copy()
        q[idx] = x
        return q

    def valid(x):
        try:
            base.with_actuator(**{k: float(v) for k, v in zip(free, x)})
        except SceneError as exc:
            raise Infeasible(str(exc)) from None

    def fun(x):
        valid(x)
        ev = P.evaluate(curve.p, q_at(x), state["u"])
        state["u"] = ev["u"]
        return ev["dl"] - curve.y, ev["J"][:, idx]

    try:
        fun(x0)
    except Infeasible as exc:
        raise FitError(f"{base.source}: the base scene's parameters give no model solution at the data's "
                       f"pressures ({exc}): start from a closer base scene") from None
    lm = levenberg_marquardt(fun, x0, lo, hi)
    if not lm.converged:
        raise FitError(f"{data.source}: the fit did not converge ({lm.reason}); free parameters at "
                       + ", ".join(f"{k} = {v:.6g}" for k, v in zip(free, lm.x)))
    changes = {k: float(v) for k, v in zip(free, lm.x)}
    try:
        fitted = base.with_actuator(**changes)
        if name is not None:
            fitted = fitted.changed(name=name)
        fitted = Scene.from_dict(fitted.to_dict(), source=out_source)
        Model(fitted)  # the model's own checks: the fitted scene must build
    except SceneError as exc:
        raise FitError(f"{data.source}: the fitted parameters do not make a valid scene: {exc}") from None
    s, se, corr, cond, weakest = _statistics(lm.J, lm.r, len(free))
    ev_raw = P.evaluate(data.p, q_at(lm.x), jac=False)
    raw = ev_raw["dl"] - data.dl
    beta_res = ev_raw["beta"] - data.beta if data.beta is not None else None
    warnings = _identifiability(free, corr, cond, weakest)
    res = FitResult(base, fitted, data, curve, free, x0, lm.x, lo, hi, se, corr, cond, lm.r, raw, beta_res, s,
                    float(np.max(np.abs(curve.y))), lm, warnings, None)
    for k in res.at_bound:
        warnings.append(f"{k} = {changes[k]:.6g} is at a bound of the scene's limits: its standard error "
                        "does not apply")
    if any(not math.isfinite(v) for v in se):
        warnings.append("the Jacobian is singular: the parameters marked 'not determined' have no standard error")
    if curve.mean_curve:
        w = curve.y_deflate - curve.y_inflate
        k = int(np.argmax(np.abs(w)))
        res.hysteresis = {"max": float(abs(w[k])), "p_at_max": float(curve.p[k]), "mean": float(np.mean(np.abs(w))),
                          "levels": len(w)}
    return res


# ------------------------------------------------------------------------------- the report
def _val(v: float) -> str:
    return f"{v:.10g}"


def _pu(res: FitResult):
    u = res.data.units.get("p_i", "Pa")
    return u, PRESSURE_UNITS[u]


def report(res: FitResult) -> str:
    d, c = res.data, res.curve
    pu, pk = _pu(res)
    L = []
    dirs = ""
    if d.direction is not None:
        dirs = ", " + ", ".join(f"{n} {sum(1 for x in d.direction if x == n)}" for n in DIRECTIONS)
    runs = f", {len(set(d.run))} runs" if d.run is not None else ""
    L.append(f"fit: {res.base.source} to {d.source} (sha256 {d.sha256[:16]}...): {len(d)} rows{dirs}{runs}")
    if c.mean_curve:
        L.append(f"  fitted to the mean of inflation and deflation at {len(c.p)} pressures"
                 + (f" ({c.interpolated} with one direction interpolated)" if c.interpolated else "")
                 + (f"; {len(c.dropped)} pressure(s) measured in one direction only and outside the other's "
                    "range left out" if c.dropped else ""))
        h = res.hysteresis
        L.append(f"  hysteresis width |deflation mean - inflation mean|: max {h['max'] * 1e3:.4g} mm at "
                 f"{h['p_at_max'] / pk:.6g} {pu}, mean {h['mean'] * 1e3:.4g} mm over {h['levels']} pressures "
                 f"(measurement error {MEASUREMENT_ERROR * 1e3:g} mm)")
    else:
        L.append(f"  fitted to every row ({len(c.p)} points at {len(np.unique(c.p))} pressures)")
    L.append(f"solver: Levenberg-Marquardt, bounds from the scene's limits, CasADi Jacobian: {res.lm.iterations} "
             f"iterations, {res.lm.evaluations} evaluations, converged ({res.lm.reason})")
    L.append("")
    L.append(f"{'parameter':<10} {'value':>16} {'std error':>12} {'rel':>9}   {'base':>12}   bounds")
    for i, k in enumerate(res.free):
        v, se = res.x[i], res.se[i]
        rel = f"{100 * se / abs(v):8.3g}%" if v != 0 and math.isfinite(se) else f"{'-':>9}"
        ses = f"{se:12.4g}" if math.isfinite(se) else f"{'not determined':>12}"
        flag = "  (at a bound)" if k in res.at_bound else ""
        L.append(f"{k:<10} {_val(v):>16} {ses} {rel}   {res.x0[i]:12.6g}   [{res.lo[i]:.4g}, {res.hi[i]:.4g}] "
                 f"{UNITS[k]}{flag}")
    L.append("")
    if len(res.free) > 1:
        L.append("correlation:")
        L.append(" " * 11 + "".join(f"{k:>11}" for k in res.free))
        for i, k in enumerate(res.free):
            L.append(f"{k:<11}" + "".join(f"{res.corr[i, j]:11.4f}" for j in range(len(res.free))))
    L.append(f"condition number (column-scaled Jacobian): {res.cond:.4g}")
    L.append("")
    r = res.residuals
    k = int(np.argmax(np.abs(r)))
    what = "mean-curve points" if c.mean_curve else "points"
    L.append(f"residuals, model - data ({len(r)} {what}): RMS {1e3 * math.sqrt(np.mean(r**2)):.4g} mm, "
             f"max {1e3 * abs(r[k]):.4g} mm (at {c.p[k] / pk:.6g} {pu}, row {int(c.rows[k])})")
    if c.mean_curve:
        rr = res.raw_residuals
        kr = int(np.argmax(np.abs(rr)))
        L.append(f"every row against the fitted curve ({len(rr)}): RMS {1e3 * math.sqrt(np.mean(rr**2)):.4g} mm, "
                 f"max {1e3 * abs(rr[kr]):.4g} mm (row {int(d.rows[kr])})")
    if res.beta_residuals is not None:
        b = np.degrees(res.beta_residuals)
        L.append(f"beta (not fitted), model - data: RMS {math.sqrt(np.mean(b**2)):.4g} deg, max {np.max(np.abs(b)):.4g} deg")
    L.append(f"standard error (the paper's figure: residual standard deviation {1e3 * res.s:.4g} mm / largest "
             f"|dl| {1e3 * res.dl_scale:.4g} mm): {res.standard_error_pct:.3g} %")
    if res.warnings:
        L.append(f"identifiability: {len(res.warnings)} warning(s), see below")
    else:
        L.append(f"identifiability: no |correlation| above {CORR_WARN}, condition number below {COND_WARN:g}")
    return "\n".join(L) + "\n"


# ------------------------------------------------------------------------------- the scene file
def base_text(spec: str | Path) -> str:
    """The text of a scene given as a path or a shipped name (as spec.files.load resolves it)."""
    p = Path(spec)
    if not p.suffix and not p.exists():
        ref = resources.files("mpam_codegen") / "scenes" / f"{p.name}.toml"
        return ref.read_text(encoding="utf-8")
    return p.read_text(encoding="utf-8")


_NUM = r"[-+]?(?:\d[\d_]*\.?[\d_]*(?:[eE][-+]?\d+)?|\.\d+(?:[eE][-+]?\d+)?|inf|nan)"


def _replace_values(text: str, values: dict, comments: dict, name: str | None) -> str | None:
    """``text`` with the [actuator] values (and the top-level name) replaced, comments kept.
    None when the file's layout is not one key per line (then the scene is written afresh)."""
    lines = text.splitlines()
    section, act_line, done = None, None, set()
    name_done = name is None
    for i, line in enumerate(lines):
        m = re.match(r"\s*\[\s*([A-Za-z0-9_.]+)\s*\]\s*(#.*)?$", line)
        if m:
            section = m.group(1)
            if section == "actuator":
                act_line = i
            continue
        m = re.match(r"(\s*)([A-Za-z0-9_]+)(\s*=\s*)(\S+)(\s*#.*)?$", line)
        if not m:
            continue
        key = m.group(2)
        if section is None and key == "name" and name is not None:
            lines[i] = f'{m.group(1)}name{m.group(3)}"{name}"{m.group(5) or ""}'
            name_done = True
        elif section == "actuator" and key in values:
            if not re.fullmatch(_NUM, m.group(4)):
                return None
            lines[i] = f"{m.group(1)}{key}{m.group(3)}{values[key]!r}  # {comments[key]}"
            done.add(key)
    if act_line is None or not name_done:
        return None
    extra = [f"{k} = {values[k]!r}  # {comments[k]}" for k in values if k not in done]
    lines[act_line + 1:act_line + 1] = extra
    return "\n".join(lines) + "\n"


def _fresh_toml(sc: Scene, comments: dict) -> str:
    d = sc.to_dict()
    out = [f'name = "{d["name"]}"', "", "[actuator]"]
    for k, v in d["actuator"].items():
        out.append(f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {v!r}" + (f"  # {comments[k]}" if k in comments else ""))
    out += ["", "[range]"] + [f"{k} = {v!r}" for k, v in d["range"].items()]
    o = d["outputs"]
    out += ["", "[outputs]", "fields = [" + ", ".join(f'"{f}"' for f in o["fields"]) + "]",
            f"inverse = {'true' if o['inverse'] else 'false'}"]
    t = d["target"]
    out += ["", "[target]", f'real = "{t["real"]}"', f'tier = "{t["tier"]}"', f"max_error = {t['max_error']!r}"]
    return "\n".join(out) + "\n"


def comment_block(res: FitResult, command: str | None = None) -> str:
    d, c = res.data, res.curve
    pu, pk = _pu(res)
    units = ", ".join(f"{k} in {u}" for k, u in d.units.items())
    L = [f"fitted by mpam_codegen {__version__} fit (docs/fit.md); edit the values below only by fitting again"]
    if command:
        L.append(f"command: {command}")
    L.append(f"base scene: {res.base.source}")
    L.append(f"data: {d.source}")
    L.append(f"data sha256: {d.sha256}")
    dirs = ""
    if d.direction is not None:
        dirs = " (" + ", ".join(f"{n} {sum(1 for x in d.direction if x == n)}" for n in DIRECTIONS) + ")"
    runs = f", {len(set(d.run))} runs" if d.run is not None else ""
    L.append(f"points: {len(d)} rows{dirs}{runs}, read with {units}")
    L.append(f"fitted to: {'the mean of inflation and deflation at ' if c.mean_curve else 'every row, '}"
             f"{len(c.p)} points; Levenberg-Marquardt, {res.lm.iterations} iterations")
    L.append(f"free parameters: {', '.join(res.free)} (value +- standard error; base value)")
    for i, k in enumerate(res.free):
        se = f"{res.se[i]:.4g}" if math.isfinite(res.se[i]) else "not determined"
        L.append(f"  {k} = {res.x[i]:.10g} +- {se}{' ' + UNITS[k] if UNITS[k] else ''}; base {res.x0[i]:.6g}")
    m = len(res.free)
    if m > 1:
        pairs = [f"{res.free[i]}/{res.free[j]} {res.corr[i, j]:+.3f}" for i in range(m) for j in range(i + 1, m)]
        L.append("correlation: " + ", ".join(pairs))
    L.append(f"condition number (column-scaled Jacobian): {res.cond:.4g}")
    r = res.residuals
    L.append(f"residuals: RMS {1e3 * math.sqrt(np.mean(r**2)):.4g} mm, max {1e3 * np.max(np.abs(r)):.4g} mm; "
             f"standard error (paper's figure) {res.standard_error_pct:.3g} % of {1e3 * res.dl_scale:.4g} mm")
    if res.hysteresis:
        h = res.hysteresis
        L.append(f"hysteresis width: max {h['max'] * 1e3:.4g} mm at {h['p_at_max'] / pk:.6g} {pu}, "
                 f"mean {h['mean'] * 1e3:.4g} mm")
    for w in res.warnings:
        L.append(f"warning: {w}")
    return "".join(f"# {x}\n" for x in L)


def fitted_toml(res: FitResult, text: str, command: str | None = None) -> str:
    """The base scene's text with the free parameters replaced and the fit's comment block on top."""
    values = res.values
    comments = {}
    for i, k in enumerate(res.free):
        se = f"+- {res.se[i]:.3g}" if math.isfinite(res.se[i]) else "not determined"
        comments[k] = f"fitted, {se}{' ' + UNITS[k] if UNITS[k] else ''} (base {res.x0[i]:.6g}), see the comment on top"
    name = res.fitted.name if res.fitted.name != res.base.name else None
    body = _replace_values(text, values, comments, name)
    if body is not None and not _same_scene(body, res.fitted):
        body = None
    if body is None:
        body = _fresh_toml(res.fitted, comments)
    out = comment_block(res, command) + "\n" + body
    if not _same_scene(out, res.fitted):  # pragma: no cover - a bug, never a user error
        raise FitError(f"{res.fitted.source}: the written scene does not read back as the fitted one")
    return out


def _same_scene(text: str, sc: Scene) -> bool:
    try:
        other = Scene.from_dict(tomllib.loads(text), source=sc.source)
    except (tomllib.TOMLDecodeError, SceneError):
        return False
    return other.to_dict() == sc.to_dict()


def write_fitted(res: FitResult, base_spec: str | Path, out: str | Path, command: str | None = None) -> Path:
    out = Path(out)
    text = fitted_toml(res, base_text(base_spec), command)
    tmp = out.with_name(out.name + ".tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(out)
    except OSError as exc:
        raise FitError(f"{out}: cannot be written ({exc.strerror})") from None
    return out




def run(scene: str, data_path: str, free: str, out: str, pressure_unit: str = "Pa", length_unit: str = "m",
        angle_unit: str = "rad", name: str | None = None) -> FitResult:
    """``python -m mpam_codegen fit``: read, fit, write FITTED.toml; returns the result for the report."""
    base = load(scene)
    if not isinstance(base, Scene):
        raise FitError(f"{base.source}: is an end-effector scene: fit one actuator scene at a time")
    free_t = parse_free(free)
    data = read_csv(data_path, pressure_unit, length_unit, angle_unit)
    res = fit(base, data, free_t, name=name, out_source=str(out))
    units = "".join(f" --{k}-unit {v}" for k, v in (("pressure", pressure_unit), ("length", length_unit),
                                                     ("angle", angle_unit)) if v != {"pressure": "Pa", "length": "m",
                                                                                     "angle": "rad"}[k])
    command = (f"python -m mpam_codegen fit --scene {scene} --data {data_path} --free {','.join(free_t)}{units}"
               + (f" --name {name}" if name else "") + f" --out {out}")
    write_fitted(res, scene, out, command)
    return res


__all__ = ["FREE_ALLOWED", "FitError", "FitResult", "MEASUREMENT_ERROR", "fit", "parse_free", "report", "run",
           "write_fitted", "fitted_toml", "curve_of", "levenberg_marquardt", "LENGTH_UNITS"]
