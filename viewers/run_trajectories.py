"""A run folder's trajectories, in one frame, ready to plot: estimate, ground truth, COLMAP.

Reads what ``stvo-map run`` and ``stvo-map colmap-check`` wrote (``trajectory_tum.txt``,
``run.json``, ``ate.json``, ``colmap_trajectory_tum.txt``). The ground truth is the file named in
``run.json`` (``--gt``) or, for a dataset whose ground truth comes with it (KITTI, TartanAir, EuRoC,
TUM, ETH3D, synthetic), the dataset's own, read again from the input recorded in ``run.json``.
With ground truth, the estimate and COLMAP's trajectory are Sim(3)-aligned onto it (evo's Umeyama,
:func:`stvo.eval.ate.ate`); without it, COLMAP's is aligned onto the estimate.

Only files are read: this module does not import the mapping package.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.io.run_dir import RunDir


@dataclass
class RunTrajectories:
    """Positions of one run in a common frame (the ground truth's when there is one).

    Attributes:
        label: the run's name in figures (its folder name and matcher).
        estimate: (N, 3) positions of the estimate (aligned onto the ground truth when there is one).
        aligned: the estimate is Sim(3)-aligned onto ``ground_truth``.
        ground_truth: (M, 3) or None.
        colmap: (C, 3) COLMAP's registered camera positions in the same frame, or None.
        errors: (E,) per-pose position error of the aligned estimate (units of the ground truth),
            at positions ``error_positions (E, 3)``; empty without ground truth.
        ate_rmse: RMSE of ``errors`` (None without ground truth).
        warnings: why something is missing (ground truth not found, alignment failed).
    """

    label: str
    estimate: np.ndarray
    aligned: bool = False
    ground_truth: np.ndarray | None = None
    colmap: np.ndarray | None = None
    errors: np.ndarray = field(default_factory=lambda: np.zeros(0))
    error_positions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ate_rmse: float | None = None
    warnings: list[str] = field(default_factory=list)


def _apply(A: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ A[:3, :3].T + A[:3, 3]


def ground_truth_of(run_dir: Path, info: dict | None, warnings: list[str]):
    """``(timestamps | None, T_wc)`` of the run's ground truth, or None (a reason in ``warnings``)."""
    from stvo.data.trajectory_io import read_trajectory

    inputs = (info or {}).get("inputs") or {}
    gt = inputs.get("gt")
    if gt:
        for cand in (Path(gt), run_dir / gt):
            if cand.is_file():
                return read_trajectory(cand)
        warnings.append(f"ground truth {gt} (from {RunDir(run_dir).info.name}) not found")
        return None
    ate = RunDir(run_dir).read_ate()
    src = inputs.get("input")
    if not ate or "error" in ate or not src:
        return None
    if not os.path.exists(src):
        warnings.append(f"the run's input {src} (with its ground truth) is not found from here")
        return None
    # the dataset's own ground truth (ate.json exists): read it again from the same frame selection
    from stvo.data import open_input

    stride = int(inputs.get("stride") or 1)
    mf = inputs.get("max_frames")
    try:
        reader = open_input(src, calib=inputs.get("calib"), intrinsics=inputs.get("intrinsics_arg"),
                            stride=stride, end=None if mf is None else int(mf) * stride)
    except InputError as e:
        warnings.append(f"cannot read the ground truth of {src}: {e}")
        return None
    return reader.ground_truth()


def load_run_trajectories(run_dir: str | os.PathLike, label: str | None = None) -> RunTrajectories:
    """The trajectories of a run folder in one frame (see the module docstring).

    Raises:
        InputError: no ``trajectory_tum.txt`` in ``run_dir``.
    """
    from stvo.data.poses import nearest_indices
    from stvo.eval.ate import ate

    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    t_est, T_est = rd.read_trajectory()
    info = rd.read_info() or {}
    matcher = (info.get("matcher") or {}).get("name")
    out = RunTrajectories(label=label or (f"{run_dir.name} ({matcher})" if matcher else run_dir.name),
                          estimate=T_est[:, :3, 3].copy())
    gt = ground_truth_of(run_dir, info, out.warnings)
    if gt is not None:
        t_gt, T_gt = gt
        out.ground_truth = T_gt[:, :3, 3].copy()
        if t_gt is not None:
            try:
                r = ate(t_est, T_est, t_gt, T_gt, align="sim3")
            except InputError as e:
                out.warnings.append(f"estimate not aligned to the ground truth ({e})")
            else:
                out.estimate = _apply(r.alignment, out.estimate)
                out.aligned = True
                out.errors = r.errors
                out.error_positions = out.estimate[nearest_indices(r.timestamps, t_est, max_diff=np.inf)[0]]
                out.ate_rmse = r.rmse
        else:
            out.warnings.append("the ground truth has no timestamps: estimate drawn unaligned")
    col = rd.read_colmap_trajectory()
    if col is not None:
        t_c, T_c = col
        # onto the ground truth when there is one, else onto the (unaligned) estimate
        ref_t, ref_T = (gt if out.aligned else (t_est, T_est))
        try:
            r = ate(t_c, T_c, ref_t, ref_T, align="sim3")
            out.colmap = _apply(r.alignment, T_c[:, :3, 3])
        except InputError as e:
            out.warnings.append(f"COLMAP trajectory not aligned ({e})")
    return out
