"""Geometric verification of a keyframe pair: a relative Sim(3) from matched SIFT features, PnP
RANSAC (poselib) on the VO's keyframe depths, and the scale from the depths of both keyframes.

For a pair ``(i, j)``: the matches whose keypoint in ``i`` has a VO depth give 3D points in ``i``'s
camera frame; PnP RANSAC (poselib's LO-RANSAC with a final refinement) poses ``j`` against them:
``x_j = R x_i + t`` in ``i``'s depth units. Where ``j`` has a depth at the inlier too, the ratio of
``j``'s depth to the predicted one is the scale between the two keyframes' units (the VO's depth
scale drifts, and after a tracking loss the two sides have unrelated scales); its median ``s``
gives the similarity ``S_ji = [[s R, s t], [0, 1]]`` (points of ``i`` to points of ``j``, each in
its own keyframe's units). The same is done the other way (``j``'s depths, ``i``'s pixels), and
the pair is accepted only when the two estimates agree (:class:`GlobalOptConfig`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvo.globalopt import sim3
from stvo.globalopt.config import GlobalOptConfig
from stvo.geom.pinhole import backproject_pixels
from stvo.globalopt.features import Features, match

# poselib RANSAC: iterations at least / at most, and the success probability (poselib's defaults are
# 1000 / 100000 / 0.9999; PnP's 3-point samples need few iterations at the inlier ratios accepted).
RANSAC_MIN_ITERATIONS = 50
RANSAC_MAX_ITERATIONS = 2000
RANSAC_SUCCESS = 0.9999
# Depth-ratio samples needed for the scale (at least this share of the inliers, and 8).
MIN_SCALE_SAMPLES = 8


@dataclass
class PairEstimate:
    """A verified pair.

    Attributes:
        i, j: keyframe indices.
        S_ji: (4, 4) similarity from ``i``'s camera points to ``j``'s (each in its keyframe's depth units).
        inliers: PnP inliers (the smaller of the two directions).
        matches: (P, 2) indices of the inlier feature matches ``(feature of i, feature of j)``.
        rotation_disagreement_deg, scale_disagreement: the two directions' consistency.
    """

    i: int
    j: int
    S_ji: np.ndarray
    inliers: int
    matches: np.ndarray
    rotation_disagreement_deg: float
    scale_disagreement: float

    def record(self) -> dict:
        return {"i": self.i, "j": self.j, "inliers": self.inliers,
                "rotation_disagreement_deg": round(self.rotation_disagreement_deg, 3),
                "scale_disagreement": round(self.scale_disagreement, 4)}


def pnp_ransac(uv: np.ndarray, X: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int], cfg: GlobalOptConfig):
    """PnP RANSAC (poselib) of pixels ``uv (P, 2)`` seeing points ``X (P, 3)`` through the pinhole
    ``intrinsics`` (fx fy cx cy) of an image of ``size`` (H, W): ``(R (3, 3), t (3,), inliers (P,) bool)``,
    the rotation and translation taking X's frame into the camera's."""
    import poselib

    H, W = size
    camera = {"model": "PINHOLE", "width": int(W), "height": int(H), "params": [float(v) for v in intrinsics]}
    pose, info = poselib.estimate_absolute_pose(
        uv, X, camera, {"max_reproj_error": cfg.pnp_px, "min_iterations": RANSAC_MIN_ITERATIONS,
                        "max_iterations": RANSAC_MAX_ITERATIONS, "success_prob": RANSAC_SUCCESS}, {})
    return np.asarray(pose.R), np.asarray(pose.t), np.asarray(info["inliers"], bool)


def _one_way(fa: Features, fb: Features, m: np.ndarray, intr_a, intr_b, size, cfg: GlobalOptConfig):
    """Pose b against a's 3D points: ``(S_ba, inlier mask over m, n_inliers)`` or None."""
    has = fa.depth[m[:, 0]] > 0
    if has.sum() < cfg.min_inliers:
        return None
    mm = m[has]
    uv_a = fa.uv[mm[:, 0]]
    X = backproject_pixels(uv_a[:, 0], uv_a[:, 1], fa.depth[mm[:, 0]], intr_a)
    uv = fb.uv[mm[:, 1]]
    R, t, inl = pnp_ransac(uv, X, intr_b, size, cfg)
    n = int(inl.sum())
    if n < cfg.min_inliers or n < cfg.min_inlier_ratio * len(m):
        return None
    Xb = X[inl] @ R.T + t
    db = fb.depth[mm[inl, 1]]
    ok = (db > 0) & (Xb[:, 2] > 0)
    if ok.sum() < max(MIN_SCALE_SAMPLES, cfg.min_inlier_ratio * n):
        return None
    s = float(np.median(db[ok] / Xb[ok, 2]))
    full = np.zeros(len(m), bool)
    full[np.nonzero(has)[0][inl]] = True
    return sim3.make(R, s * t, s), full, n


def verify_pair(i: int, j: int, fi: Features, fj: Features, intr_i: np.ndarray, intr_j: np.ndarray,
                size: tuple[int, int], cfg: GlobalOptConfig) -> PairEstimate | None:
    """Verify keyframes ``i`` and ``j`` (module docstring); None when the pair does not hold up.

    Args:
        fi, fj: their features (:func:`stvo.globalopt.features.extract`).
        intr_i, intr_j: (4,) ``fx fy cx cy`` at the working size ``size = (H, W)``.
    """
    m = match(fi, fj, cfg.ratio)
    if len(m) < cfg.min_inliers:
        return None
    fwd = _one_way(fi, fj, m, intr_i, intr_j, size, cfg)
    if fwd is None:
        return None
    bwd = _one_way(fj, fi, m[:, ::-1], intr_j, intr_i, size, cfg)
    if bwd is None:
        return None
    S_ji, inl_f, n_f = fwd
    S_ij, inl_b, n_b = bwd
    loop = S_ij @ S_ji  # identity when the two directions agree
    rot = float(sim3.angle_deg(sim3.rotation(loop)))
    dscale = float(abs(np.log(sim3.scale(loop))))
    if rot > cfg.max_rotation_disagreement_deg or dscale > cfg.max_scale_disagreement:
        return None
    return PairEstimate(i, j, S_ji, min(n_f, n_b), m[inl_f & inl_b], rot, dscale)
