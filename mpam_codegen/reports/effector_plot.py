"""The workspace figure of an end-effector scene: ``python -m mpam_codegen.reports.effector_plot``.

Writes ``<out>/<name>_workspace.png`` (default ``docs/figures/eff3_workspace.png``): the tip
positions of the double model over a grid of pressure triples in [p_min, p_max]^3, seen in
3-D, from above (x, y) and from the side (x, z), with the bending of one MPAM alone from 0
to p_max and the straight pose of three equal pressures.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from mpam_codegen.physics import effector as ef
from mpam_codegen import spec as scene_mod


def plot_workspace(eff: ef.EffectorScene, out_dir: Path, n: int = 15) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = ef.EffectorModel(eff)
    r = eff.range
    a = np.linspace(r.p_min, r.p_max, n)
    P = np.stack(np.meshgrid(a, a, a, indexing="ij"), axis=-1).reshape(-1, 3)
    tip = m.forward(P)["tip"] * 1e3
    line = np.linspace(r.p_min, r.p_max, 81)
    one = m.forward(np.stack([line, np.full_like(line, r.p_min), np.full_like(line, r.p_min)], axis=1))["tip"] * 1e3
    eq = m.forward(np.stack([line, line, line], axis=1))["tip"] * 1e3
    ext = ef.workspace_extent(m)
    fig = plt.figure(figsize=(15, 5.2), layout="constrained")
    ax3 = fig.add_subplot(1, 3, 1, projection="3d")
    sc = ax3.scatter(tip[:, 0], tip[:, 1], tip[:, 2], c=tip[:, 2], s=3, cmap="viridis")
    ax3.plot(one[:, 0], one[:, 1], one[:, 2], "r-", lw=2)
    ax3.plot(eq[:, 0], eq[:, 1], eq[:, 2], "k-", lw=2)
    ax3.set_xlabel("x [mm]")
    ax3.set_ylabel("y [mm]")
    ax3.set_zlabel("z [mm]")
    ax3.set_box_aspect((1, 1, 0.7))
    ax3.set_title("tip positions")
    ax = fig.add_subplot(1, 3, 2)
    ax.scatter(tip[:, 0], tip[:, 1], c=tip[:, 2], s=3, cmap="viridis")
    ax.plot(one[:, 0], one[:, 1], "r-", lw=2, label="MPAM 1 alone, 0 to p_max")
    R = ext["lateral_max"] * 1e3
    for j, ph in enumerate(eff.phases):
        ax.plot([0, 1.08 * R * np.cos(ph)], [0, 1.08 * R * np.sin(ph)], ":", color="gray")
        ax.annotate(f"MPAM {j + 1}", (1.12 * R * np.cos(ph), 1.12 * R * np.sin(ph)), ha="center", va="center",
                    fontsize=8)
    ax.set_xlim(-1.35 * R, 1.35 * R)
    ax.set_ylim(-1.35 * R, 1.35 * R)
    ax.set_aspect("equal")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.set_title("from above")
    ax.legend(loc="lower left", fontsize=8)
    ax = fig.add_subplot(1, 3, 3)
    ax.scatter(tip[:, 0], tip[:, 2], c=tip[:, 2], s=3, cmap="viridis")
    ax.plot(one[:, 0], one[:, 2], "r-", lw=2, label="MPAM 1 alone")
    ax.plot(eq[:, 0], eq[:, 2], "k-", lw=2, label="p1 = p2 = p3 (straight)")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z [mm]")
    ax.set_title("from the side")
    ax.legend(loc="lower left", fontsize=8)
    fig.colorbar(sc, ax=ax, shrink=0.8, label="z [mm]")
    fig.suptitle(f"{eff.name}: workspace over [{r.p_min / 1e3:g}, {r.p_max / 1e3:g}] kPa per MPAM "
                 f"({n}^3 pressure triples), offset {eff.offset * 1e3:g} mm, l0 "
                 f"{eff.actuators[0].l0 * 1e3:g} mm: lateral reach {ext['lateral_max'] * 1e3:.1f} mm, "
                 f"largest tip displacement {ext['displacement_max'] * 1e3:.1f} mm", fontsize=10)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{eff.name}_workspace.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mpam_codegen.reports.effector_plot", description=__doc__)
    ap.add_argument("--scene", default="eff3")
    ap.add_argument("--out", default="docs/figures")
    args = ap.parse_args(argv)
    eff = scene_mod.load(args.scene)
    if getattr(eff, "kind", None) != "effector":
        print(f"error: {args.scene} is not an [effector] scene", file=sys.stderr)
        return 2
    print(plot_workspace(eff, Path(args.out)))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
