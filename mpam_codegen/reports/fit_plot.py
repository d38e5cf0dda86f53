"""The figure of ``fit --plot DIR``: the measurements against the fitted curve, in the manner of
the paper's Fig. 6/7, and the residuals (docs/fit.md).

``<name>_fit.png``, two panels sharing the pressure axis (kPa):

* top: delta l [mm] against P_i.  Each pressure's mean (of every row, or of the inflation and
  deflation means) with error bars of +-1 sample standard deviation of every measurement at that
  pressure (both directions pooled, as the paper's error bars include the hysteresis); the
  inflation and deflation means as small triangles when both were measured; every row as a
  faint dot; the fitted curve (solid) and the base scene's (dashed) from
  :meth:`~mpam_codegen.physics.model.Model.forward`; P_c of the fit marked.
* bottom: residuals, model - data [mm], with the paper's 0.1 mm measurement error shaded.

matplotlib is the optional ``plot`` extra, imported inside the functions (Agg canvas,
object API: no global matplotlib state changes).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from mpam_codegen.calibrate.fit import MEASUREMENT_ERROR, FitResult
from mpam_codegen.physics.model import Model

DPI = 120
_META = {"Software": None}


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # optional dependency (the plot extra)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def plot_fit(res: FitResult, out_dir: Path) -> list[Path]:
    """Write ``<name>_fit.png`` into ``out_dir``; returns the paths written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    d, c = res.data, res.curve
    fitted, base = Model(res.fitted), Model(res.base)
    p_hi = float(np.max(d.p)) * 1.05
    grid = np.linspace(0.0, p_hi, 601)
    if fitted.has_contact and fitted.const.P_c < p_hi:
        grid = np.unique(np.concatenate([grid, [fitted.const.P_c]]))
    fig = _figure(6.4, 6.4)
    gs = fig.add_gridspec(2, 1, height_ratios=(3, 1.3), hspace=0.08)
    ax = fig.add_subplot(gs[0])
    axr = fig.add_subplot(gs[1], sharex=ax)
    ax.plot(d.p / 1e3, d.dl * 1e3, ".", color="0.75", ms=3, label=f"every row ({len(d)})", zorder=1)
    if c.mean_curve:
        ax.plot(c.p / 1e3, c.y_inflate * 1e3, "^", color="tab:orange", ms=4, label="inflation mean", zorder=2)
        ax.plot(c.p / 1e3, c.y_deflate * 1e3, "v", color="tab:green", ms=4, label="deflation mean", zorder=2)
        label = "mean of inflation and deflation, $\\pm$1 s.d."
        pm, ym, sd = c.p, c.y, c.sd
    else:
        levels = np.unique(c.p)
        ym = np.array([np.mean(c.y[c.p == x]) for x in levels])
        sd = np.array([c.sd[c.p == x][0] for x in levels])
        pm = levels
        label = "mean at each pressure, $\\pm$1 s.d."
    ax.errorbar(pm / 1e3, ym * 1e3, yerr=sd * 1e3, fmt="o", color="k", ms=4, capsize=3, label=label, zorder=3)
    ax.plot(grid / 1e3, fitted.forward(grid)["dl"] * 1e3, "-", color="tab:blue",
            label=f"fitted ({', '.join(res.free)})", zorder=4)
    ax.plot(grid / 1e3, base.forward(grid)["dl"] * 1e3, "--", color="tab:red", lw=1,
            label=f"base scene {res.base.name}", zorder=4)
    if fitted.has_contact and fitted.const.P_c < p_hi:
        ax.axvline(fitted.const.P_c / 1e3, color="0.5", lw=0.8, ls=":")
        ax.annotate(f"$P_c$ = {fitted.const.P_c / 1e3:.4g} kPa", (fitted.const.P_c / 1e3, 0.5), xytext=(-4, 0),
                    textcoords="offset points", xycoords=("data", "axes fraction"), fontsize=8, color="0.35",
                    rotation=90, ha="right", va="center")
    ax.set_ylabel(r"$\delta l$ [mm]")
    ax.set_title(f"{res.fitted.name}: fit to {Path(d.source).name}  (standard error "
                 f"{res.standard_error_pct:.3g} %)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    ax.tick_params(labelbottom=False)
    axr.axhspan(-MEASUREMENT_ERROR * 1e3, MEASUREMENT_ERROR * 1e3, color="0.9",
                label=f"measurement error $\\pm${MEASUREMENT_ERROR * 1e3:g} mm")
    axr.axhline(0, color="0.4", lw=0.8)
    axr.plot(c.p / 1e3, res.residuals * 1e3, "o", color="k", ms=4, label="model - data")
    axr.set_xlabel(r"$P_i$ [kPa]")
    axr.set_ylabel("residual [mm]")
    axr.grid(True, alpha=0.3)
    axr.legend(fontsize=7, loc="best")
    path = out_dir / f"{res.fitted.name}_fit.png"
    fig.savefig(path, dpi=DPI, metadata=_META)
    return [path]
