"""Source-view selection for multi-view stereo: the neighbours with the best baseline and overlap.

For keyframe ``i``, points of its BA depth (a sub-sampled pixel grid) are projected into every
other keyframe ``j``; over the points that ``j`` sees (in front, inside the image) the MVSNet
view-selection score (Yao et al., ECCV 2018) sums ``G(theta)`` of the triangulation angle ``theta``
between the rays from the two camera centres: a Gaussian peaking at 5 degrees, so that views too
close (no parallax) and too far (perspective change, occlusions) both score low. Each point's term
is weighted by the scale term of Goesele et al. ("Multi-View Stereo for Community Photo
Collections", ICCV 2007; :func:`scale_weight`): under forward motion the triangulation angle alone
prefers keyframes far behind the reference (a baseline of the order of the scene depth gives the
5 degrees), where the near windows are seen at half the size or less and ZNCC fails (KITTI 07,
keyframe 20 of the straight stretch: sources 0.7-1.0 median scene depths behind it; with the scale
term 0.4-0.7, and the confident pixels of the whole run went from 61 % to 77 %). Views seeing
less than ``MIN_VIEW_OVERLAP`` of the points are never chosen.
"""
from __future__ import annotations

import numpy as np

from stvo.geom.pinhole import backproject, invert_poses, project, transform_points
from stvo_map.mvs.config import (
    MIN_VIEW_OVERLAP,
    VIEW_SCALE_MAX,
    VIEW_SCORE_POINTS,
    VIEW_SIGMA1_DEG,
    VIEW_SIGMA2_DEG,
    VIEW_THETA0_DEG,
)


def scale_weight(r: np.ndarray) -> np.ndarray:
    """Goesele et al.'s scale term of a source view for footprint ratios ``r`` (reference / source).

    ``r`` below 1: the source sees the point at a lower resolution (farther away; forward motion's
    keyframes behind the reference), weight ``r``; from 1 to :data:`VIEW_SCALE_MAX` weight 1; beyond,
    ``VIEW_SCALE_MAX / r`` (a much closer source matches windows of very different scale).
    """
    r = np.asarray(r, np.float64)
    below = np.where(r >= 1.0, 1.0, np.maximum(r, 0.0))
    return np.where(r >= VIEW_SCALE_MAX, VIEW_SCALE_MAX / np.maximum(r, 1e-12), below)


def view_score_matrix(depths: np.ndarray, valid: np.ndarray, T_wc: np.ndarray, intrinsics: np.ndarray,
                      n_points: int = VIEW_SCORE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise MVSNet scores and overlaps.

    Args:
        depths: (K, H, W) z-depth (BA); valid: (K, H, W) bool.
        T_wc: (K, 4, 4); intrinsics: (K, 4).
        n_points: grid points per keyframe.

    Returns:
        score (K, K) float64 (mean G over the points of i, 0 on the diagonal) and overlap (K, K):
        the fraction of i's points that j sees.
    """
    K, H, W = depths.shape
    step = max(1, int(np.sqrt(H * W / max(n_points, 1))))
    T_cw = invert_poses(T_wc)
    centres = T_wc[:, :3, 3]
    score = np.zeros((K, K))
    overlap = np.zeros((K, K))
    for i in range(K):
        X = backproject(depths[i], intrinsics[i])[::step, ::step]
        m = valid[i, ::step, ::step]
        z_ref = X[m][:, 2]
        Xw = transform_points(T_wc[i], X[m])  # (P, 3)
        if len(Xw) == 0:
            continue
        ray_i = Xw - centres[i]
        for j in range(K):
            if j == i:
                continue
            u, v, z = project(transform_points(T_cw[j], Xw), intrinsics[j])
            seen = (z > 0) & (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
            overlap[i, j] = seen.mean()
            if not seen.any():
                continue
            ray_j = Xw[seen] - centres[j]
            a = ray_i[seen]
            cos = np.sum(a * ray_j, 1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(ray_j, axis=1), 1e-12)
            theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
            sigma = np.where(theta <= VIEW_THETA0_DEG, VIEW_SIGMA1_DEG, VIEW_SIGMA2_DEG)
            g = np.exp(-((theta - VIEW_THETA0_DEG) ** 2) / (2 * sigma**2))
            # footprint of a pixel at the point in i over that in j: (z_i / f_i) / (z_j / f_j)
            r = (z_ref[seen] / intrinsics[i][0]) / np.maximum(z[seen] / intrinsics[j][0], 1e-12)
            score[i, j] = np.sum(g * scale_weight(r)) / len(Xw)
    return score, overlap


def select_views(score: np.ndarray, overlap: np.ndarray, num_views: int,
                 min_overlap: float = MIN_VIEW_OVERLAP) -> list[np.ndarray]:
    """The best ``num_views`` source keyframes of each keyframe (best first).

    Returns:
        one int64 array per keyframe (possibly empty: no keyframe overlaps it).
    """
    out = []
    for i in range(len(score)):
        s = np.where(overlap[i] >= min_overlap, score[i], 0.0)
        s[i] = 0.0
        order = np.argsort(-s, kind="stable")
        out.append(order[s[order] > 0][:num_views].astype(np.int64))
    return out
