"""Metric scale of a monocular keyframe set from a reference: a ground-truth trajectory file or a
COLMAP model (e.g. one with known scale, or the ``colmap`` cross-check).

The scale is the ``s`` of the Umeyama Sim(3) alignment of the keyframes' camera centres to the
reference centres of the same frames (:func:`stvo_map.fusion.tsdf.scale_from_trajectory`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from stvo.data.poses import MAX_TIME_DIFF
from stvo.errors import InputError
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.fusion.tsdf import scale_from_trajectory

# Fewest matched keyframes for a scale (3 non-collinear centres fix a Sim(3)).
MIN_MATCHED = 3


def reference_poses(kfs: KeyframeSet, path: str | os.PathLike, max_diff: float = MAX_TIME_DIFF) -> tuple[np.ndarray, np.ndarray]:
    """Reference ``T_wc`` of the keyframes.

    Args:
        kfs: keyframes.
        path: a trajectory file (TUM / EuRoC csv matched by timestamp; KITTI, one row per raw
            input frame, by ``source_index``) or a COLMAP model folder (``.../sparse/0`` or a
            folder holding ``sparse/0``), matched by image name ``{source_index:06d}.png``
            (:func:`stvo_map.export.colmap.image_names`, the names of both COLMAP exports).
        max_diff: timestamp tolerance in seconds.

    Returns:
        ``(matched (M,) keyframe indices, T_wc (M, 4, 4))``.
    """
    from stvo.data.poses import associate_poses
    from stvo.data.trajectory_io import read_trajectory

    path = Path(path)
    if path.is_dir():
        from stvo_map.export.colmap import image_names, read_colmap_poses

        model = path / "sparse" / "0" if (path / "sparse" / "0").is_dir() else path
        poses = read_colmap_poses(model)
        names = image_names(kfs)
        idx = np.array([k for k, n in enumerate(names) if n in poses], dtype=np.int64)
        T = np.stack([poses[names[k]] for k in idx]) if len(idx) else np.zeros((0, 4, 4))
    elif path.is_file():
        ts, T_ref = read_trajectory(path)
        if ts is None:  # KITTI: one pose per raw frame of the input (row = raw frame number)
            idx = np.flatnonzero((kfs.source_index >= 0) & (kfs.source_index < len(T_ref)))
            T = T_ref[kfs.source_index[idx]]
        else:
            T_all, ok = associate_poses(kfs.timestamps, ts, T_ref, max_diff)
            idx = np.flatnonzero(ok)
            T = T_all[idx]
    else:
        raise InputError(f"scale reference not found: {path}")
    if len(idx) < MIN_MATCHED:
        raise InputError(f"scale reference {path}: only {len(idx)} keyframes matched, need {MIN_MATCHED}")
    return idx, T


def scale_from_reference(kfs: KeyframeSet, path: str | os.PathLike, max_diff: float = MAX_TIME_DIFF) -> float:
    """Scale that brings the keyframes to the reference's units (multiply depths and positions)."""
    idx, T = reference_poses(kfs, path, max_diff)
    return scale_from_trajectory(kfs.T_wc[idx], T)
