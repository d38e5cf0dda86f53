"""Figures in the manner of the paper's Fig. 6-10, for one scene.

``python -m mpam_codegen plot --scene S --out DIR`` calls :func:`plot_scene`.
Everything is drawn from :meth:`mpam_codegen.model.Model.forward`, with the
Agg backend (no display needed) through matplotlib's object API, so importing
this module changes no global matplotlib state.

* ``<name>_fig6_dl.png``: delta l [mm] against P_i [kPa] over the scene's
  range, P_c marked (paper Fig. 6/7);
* ``<name>_fig8_9_alpha.png``: beta [deg] against P_i up to 1e8 Pa (log axis)
  for the scene's actuator with alpha = 35 and 70 deg, the locking angle
  dashed (paper Fig. 8/9);
* ``<name>_fig10_thickness.png``: beta against P_i for several wall
  thicknesses, r_o fixed and r_i varied (paper Fig. 10).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mpam_codegen.physics.model import Model

if TYPE_CHECKING:  # the optional dependency, for the annotations only
    from matplotlib.figure import Figure
from mpam_codegen.reports.model_doc import figure_names
from mpam_codegen.spec import Scene, SceneError

DPI = 120
#: Highest pressure of the beta figures (Pa), as in MODEL.md section 6.
P_FAR = 1e8
#: Lowest pressure of the log axes (Pa).
P_LOG_MIN = 1e3
#: alpha values of Fig. 8/9 (deg).
ALPHAS = (35.0, 70.0)
#: Inner radii of Fig. 10 when they fit inside the scene's tube (m).
R_I_PAPER = (0.1e-3, 0.2e-3, 0.3e-3, 0.4e-3)
#: Otherwise, inner radii as fractions of r_o.
R_I_FRACTIONS = (0.2, 0.4, 0.6, 0.8)
#: PNG metadata without the matplotlib version, so the bytes depend on the data only.
_META = {"Software": None}


def _figure(w: float, h: float) -> "Figure":
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # optional dependency (the plot extra)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, metadata=_META)
    return path


def _beta_deg(m: Model, p: np.ndarray) -> np.ndarray:
    """beta in degrees, with undefined or non-physical values masked (NaN)."""
    b = np.degrees(m.forward(p)["beta"])
    return np.where(np.isfinite(b) & (b > 0) & (b < 90), b, np.nan)


def _log_grid(m: Model, n: int = 500) -> np.ndarray:
    g = np.geomspace(P_LOG_MIN, P_FAR, n)
    if m.has_contact and P_LOG_MIN < m.const.P_c < P_FAR:
        g = np.unique(np.concatenate([g, [m.const.P_c]]))
    return g


def _law(scene: Scene) -> str:
    return f"{scene.name} ({scene.actuator.model})"


def _fig_dl(scene: Scene, m: Model, path: Path) -> Path:
    r = scene.range
    p = np.linspace(r.p_min, r.p_max, 801)
    if m.has_contact and r.p_min < m.const.P_c < r.p_max:
        p = np.unique(np.concatenate([p, [m.const.P_c]]))
    dl = m.forward(p)["dl"] * 1e3
    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot()
    ax.plot(p / 1e3, dl, color="C0", lw=1.8, label="model: δl (negative = contraction)")
    if m.has_contact and r.p_min <= m.const.P_c <= r.p_max:
        ax.axvline(m.const.P_c / 1e3, color="C3", ls=":", lw=1.2,
                   label=f"contact pressure P_c = {m.const.P_c / 1e3:.4g} kPa")
    else:
        ax.text(0.98, 0.04, "no contact with the braid in this range", transform=ax.transAxes, color="C3",
                ha="right")
    ax.axhline(0, color="0.6", lw=0.8)
    ax.set_xlabel("input pressure P_i [kPa]")
    ax.set_ylabel("end-point displacement δl [mm]")
    ax.set_title(f"{_law(scene)}: δl against P_i, l0 = {scene.actuator.l0 * 1e3:g} mm (cf. Fig. 6/7)")
    ax.set_xlim(r.p_min / 1e3, r.p_max / 1e3)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    return _save(fig, path)


def _lock_line(ax, m: Model, color: str, label_prefix: str = "locking angle") -> None:
    if m.const.beta_lock is not None and m.has_contact:
        bl = math.degrees(m.const.beta_lock)
        ax.axhline(bl, color=color, ls="--", lw=1.2, label=f"{label_prefix} β_lock = {bl:.3f}°")


def _fig_alpha(scene: Scene, path: Path) -> Path:
    fig = _figure(11.0, 4.4)
    axes = fig.subplots(1, len(ALPHAS), sharex=True)
    for ax, alpha, tag in zip(axes, ALPHAS, ("Fig. 8", "Fig. 9")):
        ax.set_xscale("log")
        ax.set_xlabel("input pressure P_i [kPa]")
        ax.set_ylabel("braid angle β [deg]")
        ax.set_title(f"{_law(scene)}, α = {alpha:g}° (cf. {tag})")
        ax.grid(True, which="both", alpha=0.3)
        ax.set_xlim(P_LOG_MIN / 1e3, P_FAR / 1e3)
        try:
            m = Model(scene.with_actuator(alpha_deg=alpha))
        except SceneError as exc:
            ax.text(0.02, 0.5, f"no model: {exc}", transform=ax.transAxes, wrap=True, fontsize=8)
            continue
        p = _log_grid(m)
        ax.plot(p / 1e3, _beta_deg(m, p), color="C0", lw=1.8, label="model: β")
        _lock_line(ax, m, "C2")
        if m.has_contact and P_LOG_MIN < m.const.P_c < P_FAR:
            ax.axvline(m.const.P_c / 1e3, color="C3", ls=":", lw=1.2, label=f"P_c = {m.const.P_c / 1e3:.4g} kPa")
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def thickness_radii(r_o: float) -> tuple[float, ...]:
    """Inner radii of Fig. 10: the paper's 0.1-0.4 mm when they fit, else fractions of r_o."""
    if all(ri < 0.95 * r_o for ri in R_I_PAPER):
        return R_I_PAPER
    return tuple(f * r_o for f in R_I_FRACTIONS)


def _fig_thickness(scene: Scene, path: Path) -> Path:
    r_o = scene.actuator.r_o
    fig = _figure(6.8, 4.6)
    ax = fig.add_subplot()
    ax.set_xscale("log")
    for k, ri in enumerate(thickness_radii(r_o)):
        color = f"C{k}"
        lab = f"r_i = {ri * 1e3:.3g} mm, wall {(r_o - ri) * 1e3:.3g} mm"
        try:
            m = Model(scene.with_actuator(r_i=ri))
        except SceneError as exc:
            ax.plot([], [], color=color, label=f"{lab}: no model ({str(exc)[:40]})")
            continue
        p = _log_grid(m)
        ax.plot(p / 1e3, _beta_deg(m, p), color=color, lw=1.6, label=lab)
        if m.has_contact and m.const.beta_lock is not None:
            ax.axhline(math.degrees(m.const.beta_lock), color=color, ls="--", lw=0.9, alpha=0.7)
    ax.plot([], [], color="0.3", ls="--", lw=0.9, label="locking angle of each tube")
    ax.set_xlim(P_LOG_MIN / 1e3, P_FAR / 1e3)
    ax.set_xlabel("input pressure P_i [kPa]")
    ax.set_ylabel("braid angle β [deg]")
    ax.set_title(f"{_law(scene)}: β for several wall thicknesses, r_o = {r_o * 1e3:.4g} mm,\n"
                 f"α = {scene.actuator.alpha_deg:g}° (cf. Fig. 10)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_scene(scene: Scene, out_dir) -> list[Path]:
    """Write the scene's figures as PNG into ``out_dir``; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = figure_names(scene.name)
    m = Model(scene)
    return [
        _fig_dl(scene, m, out / names["dl"]),
        _fig_alpha(scene, out / names["alpha"]),
        _fig_thickness(scene, out / names["thickness"]),
    ]
