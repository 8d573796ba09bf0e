"""Global bundle adjustment over the keyframes, after the pose graph.

Feature tracks: the verified SIFT inlier matches of neighbouring keyframes (up to
``ba_neighbours`` apart in one segment, each pair verified as loops are) and of the kept loop and
relocalization pairs, chained into tracks by union-find over ``(keyframe, keypoint)``; a track
that would hold two keypoints of one keyframe is dropped. Each track's point starts from the
depth of its first observation that has one (in the pose graph's corrected units). The project's
point BA (:func:`stvo.geom.point_ba.point_ba_vce`: Huber, Schur complement, Levenberg-Marquardt)
refines every keyframe pose but the first with the points, under priors on the pose graph's
relative poses of consecutive keyframes of a segment weighted by variance component estimation
(the tracks alone leave directions with few features weakly observed). Each keyframe's depth
scale then follows the refined points it sees (the median ratio of refined to prior depth). The
result is kept only when the BA lowered the reprojection error.
"""
from __future__ import annotations

import numpy as np

from stvo.geom.point_ba import RelativePosePrior, point_ba_vce
from stvo.globalopt import sim3
from stvo.globalopt.config import GlobalOptConfig
from stvo.geom.pinhole import backproject_pixels, project
from stvo.globalopt.features import Features
from stvo.globalopt.segments import UnionFind
from stvo.globalopt.verify import PairEstimate, verify_pair

# Points whose initial reprojection into any of their keyframes is beyond this (px) are left out:
# the pose graph's poses are good to a few pixels, a farther one is a wrong chain of matches.
MAX_INITIAL_REPROJECTION_PX = 10.0
# A keyframe's depth scale is updated from at least this many of its refined points.
MIN_SCALE_POINTS = 10


def _tracks(feats: list[Features], pairs: list[PairEstimate]):
    """Union-find tracks: ``(f_obs, kp_obs, p_obs)`` arrays of the observations of tracks seen in
    at least two keyframes, at most once per keyframe."""
    offsets = np.concatenate([[0], np.cumsum([len(f) for f in feats])])
    uf = UnionFind(int(offsets[-1]))
    for p in pairs:
        for a, b in p.matches:
            uf.union(int(offsets[p.i] + a), int(offsets[p.j] + b))
    used = sorted({int(offsets[p.i] + a) for p in pairs for a in p.matches[:, 0]}
                  | {int(offsets[p.j] + b) for p in pairs for b in p.matches[:, 1]})
    if not used:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    node = np.array(used, np.int64)
    root = np.array([uf.find(int(n)) for n in node], np.int64)
    frame = np.searchsorted(offsets, node, side="right") - 1
    kp = node - offsets[frame]
    _, p_obs = np.unique(root, return_inverse=True)
    # drop tracks with two keypoints in one keyframe, and tracks seen once
    key = p_obs * (len(feats) + 1) + frame
    _, cnt = np.unique(key, return_counts=True)
    dup = np.unique(p_obs[np.isin(key, np.unique(key)[cnt > 1])])
    n_obs = np.bincount(p_obs)
    keep = ~np.isin(p_obs, dup) & (n_obs[p_obs] >= 2)
    frame, kp, p_obs = frame[keep], kp[keep], p_obs[keep]
    _, p_obs = np.unique(p_obs, return_inverse=True)
    return frame, kp, p_obs


def global_bundle_adjust(keyframes, feats: list[Features], T_wc: np.ndarray, s_kf: np.ndarray, seg: np.ndarray,
                         loops: list[PairEstimate], cfg: GlobalOptConfig):
    """Refine the keyframe poses ``T_wc`` (K, 4, 4) and depth scales ``s_kf`` (K,) (module docstring).

    Returns ``(T_wc, s_kf, record)``; the inputs unchanged (``record["kept"]`` false) when the BA
    does not lower the reprojection error or there are no tracks.
    """
    K = len(T_wc)
    size = keyframes.image_size
    pairs = list(loops)
    for k in range(K):
        for d in range(1, cfg.ba_neighbours + 1):
            if k + d < K and seg[k] == seg[k + d]:
                p = verify_pair(k, k + d, feats[k], feats[k + d], keyframes.intrinsics[k], keyframes.intrinsics[k + d],
                                size, cfg)
                if p is not None:
                    pairs.append(p)
    f_obs, kp_obs, p_obs = _tracks(feats, pairs)
    record = {"pairs": len(pairs), "points": 0, "observations": int(len(f_obs)), "kept": False}
    if len(f_obs) == 0:
        return T_wc, s_kf, record
    intr = np.asarray(keyframes.intrinsics[0], np.float64)
    uv = np.stack([feats[f].uv[k] for f, k in zip(f_obs, kp_obs)])
    depth = np.array([feats[f].depth[k] for f, k in zip(f_obs, kp_obs)]) * s_kf[f_obs]
    P = int(p_obs.max()) + 1
    # each point from its first observation with a depth
    X = np.full((P, 3), np.nan)
    order = np.nonzero(depth > 0)[0]
    pts, at = np.unique(p_obs[order], return_index=True)
    m = order[at]  # each point's first observation with a depth
    xc = backproject_pixels(uv[m, 0], uv[m, 1], depth[m], intr)
    X[pts] = np.einsum("mij,mj->mi", T_wc[f_obs[m], :3, :3], xc) + T_wc[f_obs[m], :3, 3]
    T_cw = sim3.inverse(T_wc)
    Xc = np.einsum("mij,mj->mi", T_cw[f_obs, :3, :3], np.nan_to_num(X[p_obs])) + T_cw[f_obs, :3, 3]
    u, v, z = project(Xc, intr)
    err = np.hypot(u - uv[:, 0], v - uv[:, 1])  # nan behind the camera, caught by z <= 0
    bad_obs = ~np.isfinite(X[p_obs, 0]) | (z <= 0) | (err > MAX_INITIAL_REPROJECTION_PX)
    bad_pts = np.unique(p_obs[bad_obs])
    keep = ~np.isin(p_obs, bad_pts)
    n_per = np.bincount(p_obs[keep], minlength=P)
    keep &= n_per[p_obs] >= 2
    if keep.sum() == 0:
        return T_wc, s_kf, record
    f_obs, uv, p_obs, depth = f_obs[keep], uv[keep], p_obs[keep], depth[keep]
    used, p_obs = np.unique(p_obs, return_inverse=True)
    X = X[used]
    prior_pairs = np.array([(k, k + 1) for k in range(K - 1) if seg[k] == seg[k + 1]], np.int64).reshape(-1, 2)
    T_rel = np.einsum("qij,qjk->qik", T_cw[prior_pairs[:, 1]], T_wc[prior_pairs[:, 0]]) if len(prior_pairs) else np.zeros((0, 4, 4))
    steps = np.linalg.norm(np.diff(T_wc[:, :3, 3], axis=0), axis=1)
    step = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 1.0
    info = np.zeros((len(prior_pairs), 6, 6))
    info[:, :3, :3] = np.eye(3) / cfg.odometry_sigma_rot ** 2
    info[:, 3:, 3:] = np.eye(3) / (cfg.odometry_sigma_trans * step) ** 2
    prior = RelativePosePrior(prior_pairs, T_rel, info)
    res, _, log = point_ba_vce(T_cw, X, f_obs, p_obs, uv, intr, fixed=[0], prior=prior, rounds=cfg.ba_vce_rounds,
                               iterations=cfg.ba_iterations, huber_px=cfg.ba_huber_px)
    record.update({"points": int(len(X)), "observations": int(len(f_obs)),
                   "rms_px": [round(float(v), 4) for v in res.rms_px], "vce_rounds": len(log)})
    if not (res.rms_px[1] < res.rms_px[0]):
        return T_wc, s_kf, record
    new_T = sim3.inverse(res.T_cw)
    z_new = (np.einsum("mij,mj->mi", res.T_cw[f_obs, :3, :3], res.X[p_obs]) + res.T_cw[f_obs, :3, 3])[:, 2]
    s_new = s_kf.copy()
    for k in range(K):
        m = (f_obs == k) & (depth > 0) & (z_new > 0)
        if m.sum() >= MIN_SCALE_POINTS:
            s_new[k] = s_kf[k] * float(np.median(z_new[m] / depth[m]))
    record["kept"] = True
    return new_T, s_new, record
