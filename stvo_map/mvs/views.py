"""Source-view selection for multi-view stereo: the neighbours with the best baseline and overlap.

For keyframe ``i``, points of its BA depth (a sub-sampled pixel grid) are projected into every
other keyframe ``j``; over the points that ``j`` sees (in front, inside the image) the MVSNet
view-selection score (Yao et al., ECCV 2018) sums ``G(theta)`` of the triangulation angle ``theta``
between the rays from the two camera centres: a Gaussian peaking at 5 degrees, so that views too
close (no parallax) and too far (perspective change, occlusions) both score low. Views seeing less
than ``MIN_VIEW_OVERLAP`` of the points are never chosen.
"""
from __future__ import annotations

import numpy as np

from stvo.geom.pinhole import backproject, invert_poses, project, transform_points
from stvo_map.mvs.config import (
    MIN_VIEW_OVERLAP,
    VIEW_SCORE_POINTS,
    VIEW_SIGMA1_DEG,
    VIEW_SIGMA2_DEG,
    VIEW_THETA0_DEG,
)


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
            score[i, j] = np.sum(np.exp(-((theta - VIEW_THETA0_DEG) ** 2) / (2 * sigma**2))) / len(Xw)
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
