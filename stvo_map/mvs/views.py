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
    VIEW_COVERAGE_PER_POINT,
    VIEW_SCALE_MAX,
    VIEW_SCORE_POINTS,
    VIEW_SIGMA1_DEG,
    VIEW_SIGMA2_DEG,
    VIEW_THETA0_DEG,
)
from stvo_map.mvs.planes import grid_step


def scale_weight(r: np.ndarray) -> np.ndarray:
    """Goesele et al.'s scale term of a source view for footprint ratios ``r`` (reference / source).

    ``r`` below 1: the source sees the point at a lower resolution (farther away; forward motion's
    keyframes behind the reference), weight ``r``; from 1 to :data:`VIEW_SCALE_MAX` weight 1; beyond,
    ``VIEW_SCALE_MAX / r`` (a much closer source matches windows of very different scale).
    """
    r = np.asarray(r, np.float64)
    below = np.where(r >= 1.0, 1.0, np.maximum(r, 0.0))
    return np.where(r >= VIEW_SCALE_MAX, VIEW_SCALE_MAX / np.maximum(r, 1e-12), below)


def _point_scores(depth: np.ndarray, valid: np.ndarray, i: int, T_wc: np.ndarray, T_cw: np.ndarray,
                  intrinsics: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-point view scores of keyframe ``i``'s grid points in every keyframe.

    Returns:
        scores (K, P) float64, ``G(theta) * scale_weight(r)`` where keyframe ``j`` sees point ``p``
        (0 elsewhere and for ``j = i``), and overlap (K,): the fraction of the points ``j`` sees.
    """
    K = len(T_wc)
    H, W = depth.shape
    X = backproject(depth, intrinsics[i])[::step, ::step]
    m = valid[::step, ::step]
    z_ref = X[m][:, 2]
    Xw = transform_points(T_wc[i], X[m])  # (P, 3)
    scores = np.zeros((K, len(Xw)))
    overlap = np.zeros(K)
    if len(Xw) == 0:
        return scores, overlap
    centres = T_wc[:, :3, 3]
    ray_i = Xw - centres[i]
    for j in range(K):
        if j == i:
            continue
        u, v, z = project(transform_points(T_cw[j], Xw), intrinsics[j])
        seen = (z > 0) & (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
        overlap[j] = seen.mean()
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
        scores[j, seen] = g * scale_weight(r)
    return scores, overlap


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
    step = grid_step(H, W, n_points)
    T_cw = invert_poses(T_wc)
    score = np.zeros((K, K))
    overlap = np.zeros((K, K))
    for i in range(K):
        ps, overlap[i] = _point_scores(depths[i], valid[i], i, T_wc, T_cw, intrinsics, step)
        if ps.shape[1]:
            score[i] = ps.sum(1) / ps.shape[1]
    return score, overlap


def select_views(score: np.ndarray, overlap: np.ndarray, num_views: int,
                 min_overlap: float = MIN_VIEW_OVERLAP) -> list[np.ndarray]:
    """The best ``num_views`` source keyframes of each keyframe by total score (best first).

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


def greedy_coverage(point_scores: np.ndarray, eligible: np.ndarray, num_views: int,
                    per_point: int = VIEW_COVERAGE_PER_POINT) -> np.ndarray:
    """Views chosen one at a time for the largest gain in ``sum_p (best per_point scores of p)``.

    Args:
        point_scores: (K, P) per-point scores of the candidate views (:func:`_point_scores`).
        eligible: (K,) bool, candidates (enough overlap, not the reference).
        num_views, per_point: views to choose; how many good views each point needs.

    Returns:
        int64 view indices in the order chosen; only views with a positive score somewhere.
    """
    S = np.where(eligible[:, None], point_scores, 0.0)
    K, P = S.shape
    total = S.sum(1)
    top = np.zeros((per_point, P))  # the best per_point chosen scores of every point, descending
    chosen: list[int] = []
    for _ in range(min(num_views, int((total > 0).sum()))):
        # adding view j raises the sum of a point's best per_point scores by max(0, s_j - the lowest)
        gain = np.maximum(S - top[-1][None], 0.0).sum(1)
        gain[chosen] = -1.0
        gain[total <= 0] = -1.0
        best = int(np.lexsort((-total, -gain))[0])  # the largest gain, ties to the larger total
        if gain[best] < 0:
            break
        chosen.append(best)
        top = np.sort(np.vstack([top, S[best][None]]), axis=0)[::-1][:per_point]
    return np.asarray(chosen, np.int64)


def select_views_coverage(depths: np.ndarray, valid: np.ndarray, T_wc: np.ndarray, intrinsics: np.ndarray,
                          num_views: int, min_overlap: float = MIN_VIEW_OVERLAP,
                          n_points: int = VIEW_SCORE_POINTS) -> list[np.ndarray]:
    """Source views of every keyframe by :func:`greedy_coverage` of its points' scores.

    The first two views are the two best by total score (the top views of :func:`select_views`);
    later ones go where the chosen ones leave points poorly seen: under forward motion the views far
    behind the reference that suit its far points see its near road at a third of the scale, and a
    nearer keyframe is then chosen for those.

    Returns:
        one int64 array per keyframe (possibly empty: no keyframe overlaps it).
    """
    K, H, W = depths.shape
    step = grid_step(H, W, n_points)
    T_cw = invert_poses(T_wc)
    out = []
    for i in range(K):
        ps, ov = _point_scores(depths[i], valid[i], i, T_wc, T_cw, intrinsics, step)
        eligible = ov >= min_overlap
        eligible[i] = False
        out.append(greedy_coverage(ps, eligible, num_views))
    return out
