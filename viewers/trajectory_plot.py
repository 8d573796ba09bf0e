"""Headless trajectory figures (matplotlib, Agg backend: no display needed).

The plot is a top view onto the plane of largest motion: positions of the first trajectory are
projected onto their two principal axes, and every other trajectory uses the same projection, so
aligned trajectories overlay. Optional side panel: per-axis position over time.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from stvo.errors import InputError
from stvo.utils.atomic import atomic_path

# Colours of successive trajectories (matplotlib's tab10 start: reference first, then estimates).
TRAJECTORY_COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd"]
FIGURE_DPI = 100  # figure pixels = inches * dpi


@dataclass
class PlotStyle:
    """Figure options."""

    width_px: int = 900  # total width of the PNG
    height_px: int = 600  # total height of the PNG
    title: str = ""
    with_time_panel: bool = True  # add x/y/z-over-time panels to the right of the top view
    linewidth: float = 1.5


def curve_id(name: str) -> str:
    """A trajectory's name as an SVG id fragment: lower case, runs of other characters -> '-'."""
    import re

    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "trajectory"


def principal_plane(positions: np.ndarray) -> np.ndarray:
    """``(2, 3)`` rows: the two principal directions of ``positions (N, 3)`` (largest first)."""
    centred = positions - positions.mean(0)
    if len(positions) < 2 or not np.any(centred):
        return np.eye(3)[:2]
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return vt[:2]


def plot_trajectories(
    path: str | os.PathLike,
    trajectories: dict[str, np.ndarray],
    style: PlotStyle | None = None,
    also: tuple[str, ...] = (),
) -> np.ndarray:
    """Draw trajectories to a PNG file (written atomically).

    Args:
        path: output ``.png``.
        trajectories: name -> positions ``(N, 3)`` or poses ``T_wc (N, 4, 4)``; the first entry
            defines the projection plane (put the reference first).
        style: figure options.
        also: further formats written next to it (``("pdf", "svg")``: vector figures for papers).
    Returns:
        The ``(2, 3)`` projection rows used (for callers that overlay more data).
    Raises:
        InputError: no trajectory, or one with fewer than 1 pose / wrong shape.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    style = style or PlotStyle()
    if not trajectories:
        raise InputError("no trajectory to plot")
    pos = {}
    for name, arr in trajectories.items():
        a = np.asarray(arr, dtype=np.float64)
        if a.ndim == 3 and a.shape[1:] == (4, 4):
            a = a[:, :3, 3]
        if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
            raise InputError(f"trajectory '{name}': expected (N, 3) positions or (N, 4, 4) poses, got {a.shape}")
        pos[name] = a
    first = next(iter(pos.values()))
    plane = principal_plane(first)
    origin = first.mean(0)

    ncols = 2 if style.with_time_panel else 1
    fig = plt.figure(figsize=(style.width_px / FIGURE_DPI, style.height_px / FIGURE_DPI), dpi=FIGURE_DPI)
    ax = fig.add_subplot(1, ncols, 1)
    for k, (name, p) in enumerate(pos.items()):
        uv = (p - origin) @ plane.T
        color = TRAJECTORY_COLORS[k % len(TRAJECTORY_COLORS)]
        # gid: the curve's id in SVG output ("traj-<name>-top"), so a reader (or a test) finds its data
        ax.plot(uv[:, 0], uv[:, 1], color=color, lw=style.linewidth, label=name, gid=f"traj-{curve_id(name)}-top")
        ax.plot(uv[:1, 0], uv[:1, 1], "o", color=color, ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("principal axis 1")
    ax.set_ylabel("principal axis 2")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("top view (plane of largest motion)", fontsize=9)
    if style.with_time_panel:
        for i, axis_name in enumerate("xyz"):
            axt = fig.add_subplot(3, 2, 2 * (i + 1))
            for k, (name, p) in enumerate(pos.items()):
                axt.plot(p[:, i], color=TRAJECTORY_COLORS[k % len(TRAJECTORY_COLORS)], lw=1.0,
                         gid=f"traj-{curve_id(name)}-{axis_name}")
            axt.set_ylabel(axis_name)
            axt.grid(True, alpha=0.3)
        axt.set_xlabel("pose index")
    if style.title:
        fig.suptitle(style.title)
    fig.tight_layout()
    save_figure(fig, path, also)
    plt.close(fig)
    return plane


def save_figure(fig, path: str | os.PathLike, also: tuple[str, ...] = ()) -> list[str]:
    """Save a matplotlib figure to ``path`` and to ``path`` with each suffix of ``also``, atomically.

    Returns:
        the paths written (as strings).
    """
    from pathlib import Path

    path = Path(path)
    written = []
    for p in [path] + [path.with_suffix("." + ext.lstrip(".")) for ext in also]:
        with atomic_path(p, suffix=p.suffix) as tmp:
            fig.savefig(tmp, dpi=FIGURE_DPI, format=p.suffix.lstrip("."))
        written.append(str(p))
    return written
