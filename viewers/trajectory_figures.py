"""Trajectory figures of runs for reports and papers (PNG, plus PDF / SVG on request).

* :func:`run_figures`: ``trajectory.png`` (ground truth, the Sim(3)-aligned estimate and COLMAP's
  trajectory when they exist) and, with ground truth, ``trajectory_error.png`` (the aligned
  estimate coloured by its position error, the ground truth in grey);
* :func:`compare_figure`: several runs in one figure against the ground truth (e.g. ``dis`` vs
  ``stvo`` vs COLMAP).

The data comes from :func:`viewers.run_trajectories.load_run_trajectories`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.io.run_dir import RenderDir
from viewers.run_trajectories import RunTrajectories
from viewers.trajectory_plot import FIGURE_DPI, PlotStyle, plot_trajectories, principal_plane, save_figure

ERROR_CMAP = "plasma"  # perceptually uniform, readable in greyscale print
GT_LABEL = "ground truth"
COLMAP_LABEL = "COLMAP"


def _entries(rt: RunTrajectories, estimate_label: str) -> dict[str, np.ndarray]:
    traj: dict[str, np.ndarray] = {}
    if rt.ground_truth is not None:
        traj[GT_LABEL] = rt.ground_truth
    traj[estimate_label] = rt.estimate
    if rt.colmap is not None:
        traj[COLMAP_LABEL + (" (Sim3-aligned)" if rt.aligned else " (aligned to the estimate)")] = rt.colmap
    return traj


def run_figures(out_dir: str | os.PathLike, rt: RunTrajectories, also: tuple[str, ...] = (),
                style: PlotStyle | None = None) -> list[Path]:
    """Write a run's trajectory figure(s) into ``out_dir``; returns the PNG paths written."""
    rend = RenderDir(out_dir)
    style = style or PlotStyle()
    title = f"{rt.label}: {len(rt.estimate)} poses" + (f", ATE {rt.ate_rmse:.4f}" if rt.ate_rmse is not None else "")
    est_label = "estimate (Sim3-aligned)" if rt.aligned else ("estimate (not aligned)" if rt.ground_truth is not None else "estimate")
    plot_trajectories(rend.trajectory, _entries(rt, est_label),
                      PlotStyle(**{**style.__dict__, "title": title}), also=also)
    written = [rend.trajectory]
    if len(rt.errors):
        error_figure(rend.trajectory_error, rt, also=also, width_px=style.width_px, height_px=style.height_px)
        written.append(rend.trajectory_error)
    return written


def error_figure(path: str | os.PathLike, rt: RunTrajectories, also: tuple[str, ...] = (),
                 width_px: int = 900, height_px: int = 600) -> Path:
    """Top view of the aligned estimate coloured by its position error, over the ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    if rt.ground_truth is None or not len(rt.errors):
        raise InputError(f"{rt.label}: no per-pose errors (the run has no ground truth)")
    plane = principal_plane(rt.ground_truth)
    origin = rt.ground_truth.mean(0)
    gt = (rt.ground_truth - origin) @ plane.T
    uv = (rt.error_positions - origin) @ plane.T
    fig, ax = plt.subplots(figsize=(width_px / FIGURE_DPI, height_px / FIGURE_DPI), dpi=FIGURE_DPI)
    ax.plot(gt[:, 0], gt[:, 1], color="0.6", lw=1.0, label=GT_LABEL)
    segs = np.stack([uv[:-1], uv[1:]], 1)
    err_seg = 0.5 * (rt.errors[:-1] + rt.errors[1:])
    lc = LineCollection(segs, cmap=ERROR_CMAP, linewidths=2.0)
    lc.set_array(err_seg)
    lc.set_clim(0.0, float(rt.errors.max()) or 1.0)
    ax.add_collection(lc)
    ax.autoscale_view()
    fig.colorbar(lc, ax=ax, label="position error (ground-truth units)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("principal axis 1")
    ax.set_ylabel("principal axis 2")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{rt.label}: error along the path (ATE RMSE {rt.ate_rmse:.4f}, max {rt.errors.max():.4f})",
                 fontsize=9)
    fig.tight_layout()
    save_figure(fig, path, also)
    plt.close(fig)
    return Path(path)


def compare_figure(path: str | os.PathLike, runs: list[RunTrajectories], also: tuple[str, ...] = (),
                   style: PlotStyle | None = None) -> Path:
    """Several runs in one figure: the ground truth (of the first run that has one) first, then
    each run's estimate (aligned onto its ground truth) and COLMAP's trajectory (of the first run
    that has one). Runs without ground truth are drawn as they are (a warning says so in the title).

    Raises:
        InputError: no runs.
    """
    if not runs:
        raise InputError("--compare: no runs to compare")
    traj: dict[str, np.ndarray] = {}
    gt = next((r for r in runs if r.ground_truth is not None), None)
    if gt is not None:
        traj[GT_LABEL] = gt.ground_truth
    labels = []
    for r in runs:
        label = r.label + (f", ATE {r.ate_rmse:.4f}" if r.ate_rmse is not None else ", not aligned")
        while label in traj:
            label += "'"
        traj[label] = r.estimate
        labels.append(label)
    col = next((r for r in runs if r.colmap is not None), None)
    if col is not None:
        traj[f"{COLMAP_LABEL} ({col.label})"] = col.colmap
    style = style or PlotStyle()
    title = f"{len(runs)} runs" + (" against the ground truth" if gt is not None else " (no ground truth)")
    plot_trajectories(path, traj, PlotStyle(**{**style.__dict__, "title": title}), also=also)
    return Path(path)
