"""Track refinement: every frame's pose refined by a sparse BA over anchored KLT corner tracks.

Why: the VO's BA sees the scene at 1/8 resolution, through dense flow whose error grows with the
frame gap (docs/experiments.md), and its window spans a few keyframes, so the scale drifts along
the track. Corners tracked at the working resolution through every frame, anchored to their first
frame's appearance (:mod:`stvo.vo.klt`), constrain the same poses with sub-pixel observations
over tens of frames. The stage runs when the stream ends:

1. observations: the tracks seen in at least ``min_observations`` frames;
2. points: each track triangulated from the VO's poses (least-squares midpoint of its rays);
   points behind a camera or reprojecting worse than :data:`MAX_INIT_ERROR_PX` are dropped;
   a frame the tracks do not see (:data:`MIN_FRAME_OBSERVATIONS`) keeps the VO's motion
   relative to the nearest frame they do;
3. bundle adjustment (:func:`stvo.geom.point_ba.point_ba`: Huber, Levenberg-Marquardt, Schur
   complement) of all frame poses and points, frame 0 fixed; streams longer than ``window``
   frames in overlapping windows (each keeps its first half fixed at the previous result).
   With ``motion_prior`` (default) the VO's own motion between consecutive keyframes enters as
   relative-pose priors (:func:`motion_prior`), weighted against the pixels by variance component
   estimation (:func:`stvo.geom.point_ba.point_ba_vce`). Why: the tracks alone leave some
   directions of the trajectory almost unobserved (the scale along a forward or rotating path);
   started from the ground-truth poses, a BA over the tracks alone drifts to 0.37 m ATE on
   TartanAir P000 and 0.66 m on KITTI 07 at stride 2 while lowering its cost by a few thousandths
   of a pixel. The VO's dense measurements observe those directions; the priors let them decide
   there and the tracks elsewhere, each with the weight its own residuals support;
4. keyframes: their poses become the refined frames' poses, and each keyframe's inverse depth is
   rescaled by the median ratio of the refined to the VO depth of the track points it sees (the
   BA depth stays consistent with the new poses for mapping).

Measured on the shared real sequences: docs/experiments.md.

The refined trajectory is rejected (VO poses kept, a warning returned) when the BA did not
lower the reprojection error or when too few points support it.

Example:
    >>> tracker = KLTTracker(anchor_max_shift=1.0)         # fed every frame by the VO
    >>> T_wc, kf, info = refine_trajectory(T_wc, tracker.tracks, K, keyframes, TrackRefineConfig())
"""
from __future__ import annotations

import dataclasses

import numpy as np

from stvo.eval.align import umeyama
from stvo.geom.pinhole import invert_poses
from stvo.geom.point_ba import RelativePosePrior, point_ba, point_ba_vce, reprojection
from stvo.vo.config import TrackRefineConfig
from stvo.vo.keyframe_set import KeyframeSet
from stvo.vo.klt import Tracks

# Observations kept per track (thinned evenly beyond): consecutive frames of a long track add
# little (tiny baselines) while the Schur complement costs (6 L)^2 per track of length L; the
# first, last and evenly spaced observations keep its long-range constraint.
MAX_TRACK_OBSERVATIONS = 16
# Initial triangulation gate (px): the VO poses are good to a pixel or two at the working
# resolution; a point reprojecting worse than this from its own initial position is a bad track.
# (Measured alternative: 50 px, only gross mismatches, so that points seen by frames where the VO
# is off by degrees are kept: TartanAir P000 0.143 m vs 0.132 m ATE; not kept.)
MAX_INIT_ERROR_PX = 3.0
# Observations reprojecting worse than this after the first BA pass are outliers (px): about 3x
# the spread of good KLT corners (0.3-0.6 px RMS measured after BA on the shared sequences).
OUTLIER_PX = 2.0
# Fewest triangulated points for a refinement (a window needs ~6 constraints per free pose; with
# fewer points the poses are not determined better than the VO's).
MIN_POINTS = 30
# A frame with fewer observations than this in a window's final BA is not determined by the tracks
# (one with none does not move at all while its neighbours do); it keeps the VO's motion relative
# to the nearest frame that has them.
MIN_FRAME_OBSERVATIONS = 10
# Fewest track points a keyframe needs for its own depth scale (else the nearest keyframe's).
MIN_SCALE_POINTS = 10
# Starting weights of the VO's relative-motion priors (variance component estimation re-estimates
# both from the data, so they only set where it starts): the step between consecutive frames
# known to 50 % of its length and 1 degree (the VO's per-step scale varies by 10-50 % on KITTI,
# docs/experiments.md), with the pixels at KLT's ~0.5 px.
PRIOR_INIT_STEP_FRACTION = 0.5
PRIOR_INIT_ROT_RAD = np.deg2rad(1.0)
PRIOR_INIT_PX = 0.5
# Robust priors (Huber on the Mahalanobis distance of a prior's residual): beyond the 99 % point
# of a 6-dof chi distribution, sqrt(16.81) = 4.1 standard deviations, in the weights' unit (the
# variance component estimation equalises the priors' variance factor with the pixels', whose
# standard deviation is ~PRIOR_INIT_PX). One gross VO error (measured: 11-14 degrees between
# the first two keyframes of TartanAir P000) is then outvoted by the tracks instead of bending
# its frames with its full quadratic weight.
PRIOR_HUBER = 4.1 * PRIOR_INIT_PX
# A step shorter than this fraction of the median step (the camera at rest) gets the median step's
# translation uncertainty, not a near-zero one.
PRIOR_MIN_STEP_FRACTION = 0.1


def observations(tracks: Tracks, min_obs: int, max_obs: int = MAX_TRACK_OBSERVATIONS
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flatten tracks into ``frame (M,)``, ``point (M,)`` (dense 0..P-1), ``uv (M, 2)`` float64,
    keeping the tracks seen in at least ``min_obs`` frames; a track seen in ``L > max_obs`` frames
    keeps its first and last observation and every ``ceil(L / max_obs)``-th one in between,
    starting at a phase that differs from track to track (every frame keeps observations)."""
    if len(tracks) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    f = np.concatenate([np.full(len(i), k, np.int64) for k, i in enumerate(tracks.ids)])
    ids = np.concatenate(tracks.ids).astype(np.int64)
    uv = np.concatenate(tracks.xy).astype(np.float64).reshape(-1, 2)
    order = np.lexsort((f, ids))  # by track, then frame
    f, ids, uv = f[order], ids[order], uv[order]
    _, inv, counts = np.unique(ids, return_inverse=True, return_counts=True)
    keep = counts[inv] >= min_obs
    if len(ids):  # thin long tracks: position along the track, step per track
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(len(ids)) - start[inv]
        step = -(-counts // max_obs)
        # each track's kept frames start at its own phase (its index modulo its step): tracks
        # born in the same frame (all of the first frame's corners) would otherwise all keep the
        # same frames and leave the frames between them with no observation at all
        phase = np.arange(len(counts)) % step
        keep &= ((pos + phase[inv]) % step[inv] == 0) | (pos == 0) | (pos == counts[inv] - 1)
    _, pid = np.unique(inv[keep], return_inverse=True)
    return f[keep], pid.astype(np.int64), uv[keep]


def triangulate(T_cw: np.ndarray, intrinsics, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Least-squares midpoint of each point's rays: ``X (P, 3)`` minimising the summed squared
    distances to the rays through its observations (closed form, one 3x3 solve per point)."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(intrinsics)[:4])
    P = int(p_obs.max()) + 1 if len(p_obs) else 0
    rays = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], -1)
    R = T_cw[f_obs, :3, :3]
    t = T_cw[f_obs, :3, 3]
    centre = -np.einsum("mji,mj->mi", R, t)  # camera centres in the world
    d = np.einsum("mji,mj->mi", R, rays)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projector orthogonal to each ray
    A = np.zeros((P, 3, 3))
    b = np.zeros((P, 3))
    np.add.at(A, p_obs, proj)
    np.add.at(b, p_obs, np.einsum("mij,mj->mi", proj, centre))
    return np.linalg.solve(A + 1e-12 * np.eye(3)[None], b[..., None])[..., 0]


def motion_prior(T_cw: np.ndarray, frames: np.ndarray, kind: str = "pose") -> RelativePosePrior:
    """Priors on the VO's motion between consecutive keyframes of ``T_cw (N, 4, 4)``, with the
    starting weights above (module docstring, step 3).

    Between keyframes, not between all frames: the VO measures the keyframes' poses (its BA); the
    other frames are filled in from their neighbouring keyframes, so their errors are those of the
    keyframes, and priors between them would count the same information many times.

    Args:
        frames: (K,) sorted frame indices of the keyframes.
        kind: ``"pose"``: the whole relative pose (rotation and translation); ``"scale"``: the
            step length alone (rank-1 information along the VO's step; rotation and direction
            are left to the tracks).
    """
    frames = np.asarray(frames, np.int64)
    i, j = frames[:-1], frames[1:]
    n = len(i)
    T_rel = T_cw[j] @ invert_poses(T_cw[i])
    step = np.linalg.norm(T_rel[:, :3, 3], axis=1)
    med = float(np.median(step)) if len(step) else 1.0
    sig_t = PRIOR_INIT_STEP_FRACTION * np.maximum(step, PRIOR_MIN_STEP_FRACTION * max(med, 1e-12))
    info = np.zeros((n, 6, 6))
    pairs = np.stack([i, j], 1)
    w_t = ((PRIOR_INIT_PX / sig_t) ** 2)[:, None, None]
    u = T_rel[:, :3, 3] / np.maximum(step, 1e-12)[:, None]
    along = u[:, :, None] * u[:, None, :]  # (n, 3, 3) projector on the step direction
    if kind == "scale":  # the step length alone: its error is the translation error along the step
        info[:, 3:, 3:] = w_t * along
        return RelativePosePrior(pairs, T_rel, info, huber=PRIOR_HUBER)
    info[:, [0, 1, 2], [0, 1, 2]] = (PRIOR_INIT_PX / PRIOR_INIT_ROT_RAD) ** 2
    if kind == "split":  # two variance components for the translation: along the step and across it
        info[:, 3:, 3:] = w_t * along
        across = np.zeros((n, 6, 6))
        across[:, 3:, 3:] = w_t * (np.eye(3)[None] - along)
        return RelativePosePrior(np.r_[pairs, pairs], np.r_[T_rel, T_rel], np.r_[info, across],
                                 np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)], huber=PRIOR_HUBER)
    info[:, [3, 4, 5], [3, 4, 5]] = w_t[:, :, 0]
    return RelativePosePrior(pairs, T_rel, info, huber=PRIOR_HUBER)


def _window_prior(prior: RelativePosePrior | None, start: int, end: int, scale: float = 1.0
                  ) -> RelativePosePrior | None:
    """The priors between frames of the window ``[start, end)``, in its frame numbering, their
    translations multiplied by ``scale`` (the refined trajectory's scale relative to the VO's
    there: a later window starts from frames an earlier one refined, whose scale has moved)."""
    if prior is None:
        return None
    m = (prior.pairs[:, 0] >= start) & (prior.pairs[:, 1] < end)
    if not m.any():
        return None
    T_rel = prior.T_rel[m].copy()
    T_rel[:, :3, 3] *= scale
    info = prior.info[m].copy()
    info[:, 3:, 3:] /= scale ** 2
    group = None if prior.group is None else prior.group[m]
    return RelativePosePrior(prior.pairs[m] - start, T_rel, info, group, prior.huber)


def _overlap_scale(T_cw_now: np.ndarray, T_cw_vo: np.ndarray) -> float:
    """Scale of the refined camera centres relative to the VO's over the same frames (Umeyama),
    1 when fewer than three frames or no motion."""
    if len(T_cw_now) < 3:
        return 1.0
    c_now, c_vo = invert_poses(T_cw_now)[:, :3, 3], invert_poses(T_cw_vo)[:, :3, 3]
    if np.linalg.norm(c_vo - c_vo.mean(0)) < 1e-12:
        return 1.0
    s = umeyama(c_vo, c_now, with_scale=True)[0]
    return float(s) if np.isfinite(s) and s > 0 else 1.0


def _windows(n: int, size: int) -> list[tuple[int, int, int]]:
    """``(start, first_free, end)`` frame ranges: one window when ``n <= size``, else windows of
    ``size`` frames whose first half is fixed at the previous window's result."""
    if n <= size:
        return [(0, 1, n)]
    half = size // 2
    out, start = [(0, 1, size)], half
    while start + half < n:
        end = min(start + size, n)
        out.append((start, start + half, end))
        start += half
    return out


def _block_ratio(now: np.ndarray, start: np.ndarray) -> float:
    """The factor VCE applied to an information block (1 for a block left at zero)."""
    t0 = float(np.trace(start))
    return float(np.trace(now)) / t0 if t0 > 0 else 1.0


def _bundle_adjust(T_cw: np.ndarray, intrinsics, f_obs, p_obs, uv, cfg: TrackRefineConfig, kf_frames=None):
    """Windowed BA (module docstring, step 3); ``kf_frames`` (K,): the keyframes' frame indices,
    for the motion priors. Returns ``(T_cw (N, 4, 4), rms before, rms after,
    points)`` (rms: mean over the windows, px) or ``None`` when no window had enough points."""
    n = len(T_cw)
    T = T_cw.copy()
    rms0, rms1, n_pts = [], [], 0
    use_prior = cfg.motion_prior and kf_frames is not None and len(kf_frames) > 1
    prior_all = motion_prior(T_cw, kf_frames, cfg.prior_kind) if use_prior else None
    vce_log = []

    # per prior group, the rotation / translation weights as estimated so far
    weight = np.ones((int(prior_all.groups().max()) + 1 if prior_all is not None else 1, 2))

    def solve(Tw, Xw, fo, pl, uo, fixed, prior):
        nonlocal weight
        if prior is None:
            return point_ba(Tw, Xw, fo, pl, uo, intrinsics, fixed=fixed, iterations=cfg.iterations), None
        info0 = prior.info
        g = prior.groups()
        start_info = info0.copy()  # a later window starts from the weights the earlier ones estimated
        start_info[:, :3, :3] *= weight[g, 0][:, None, None]
        start_info[:, 3:, 3:] *= weight[g, 1][:, None, None]
        prior = RelativePosePrior(prior.pairs, prior.T_rel, start_info, prior.group, prior.huber)
        res, prior, log = point_ba_vce(Tw, Xw, fo, pl, uo, intrinsics, fixed, prior, rounds=cfg.vce_rounds,
                                       iterations=cfg.iterations)
        for k in np.unique(g):
            q = int(np.nonzero(g == k)[0][0])
            weight[k] = [_block_ratio(prior.info[q, :3, :3], info0[q, :3, :3]),
                         _block_ratio(prior.info[q, 3:, 3:], info0[q, 3:, 3:])]
        vce_log.append(log)
        return res, RelativePosePrior(prior.pairs, prior.T_rel, info0, prior.group, prior.huber)

    for start, first_free, end in _windows(n, cfg.window):
        sel = (f_obs >= start) & (f_obs < end)
        fo, po, uo = f_obs[sel] - start, p_obs[sel], uv[sel]
        counts = np.bincount(po, minlength=int(p_obs.max()) + 1)
        ok = counts[po] >= cfg.min_observations
        fo, po, uo = fo[ok], po[ok], uo[ok]
        if len(po) == 0:
            continue
        uniq, pl = np.unique(po, return_inverse=True)
        Tw = T[start:end]
        X = triangulate(Tw, intrinsics, fo, pl, uo)
        r, Xc = reprojection(Tw, X, fo, pl, uo, intrinsics)
        z = Xc[:, 2]
        bad = np.zeros(len(uniq), bool)
        np.logical_or.at(bad, pl, (z <= 0) | (np.linalg.norm(r, axis=1) > MAX_INIT_ERROR_PX) | ~np.isfinite(r).all(1))
        good_pts = ~bad
        if good_pts.sum() < MIN_POINTS:
            continue
        keep = good_pts[pl]
        remap = np.cumsum(good_pts) - 1
        fo, pl, uo = fo[keep], remap[pl[keep]], uo[keep]
        fixed = range(first_free - start)
        scale = _overlap_scale(T[start:first_free], T_cw[start:first_free]) if start > 0 else 1.0
        res, prior = solve(Tw, X[good_pts], fo, pl, uo, fixed, _window_prior(prior_all, start, end, scale))
        # second pass without the observations the first one could not explain (COLMAP-style
        # filtering between BA runs): wrong matches on repetitive texture, T-junction corners
        r1, Xc1 = reprojection(res.T_cw, res.X, fo, pl, uo, intrinsics)
        z1 = Xc1[:, 2]
        inl = (np.linalg.norm(r1, axis=1) < OUTLIER_PX) & (z1 > 0)
        cnt = np.bincount(pl[inl], minlength=len(res.X))
        inl &= cnt[pl] >= cfg.min_observations
        fo_final = fo
        if inl.sum() < len(inl) and (cnt >= cfg.min_observations).sum() >= MIN_POINTS:
            fo_final = fo[inl]
            used = np.nonzero(cnt >= cfg.min_observations)[0]
            remap2 = -np.ones(len(res.X), np.int64)
            remap2[used] = np.arange(len(used))
            rms_first = res.rms_px[0]
            res, _ = solve(res.T_cw, res.X[used], fo[inl], remap2[pl[inl]], uo[inl], fixed, prior)
            res.rms_px = (rms_first, res.rms_px[1])
        T[start:end] = _follow_unobserved(res.T_cw, Tw, np.bincount(fo_final, minlength=end - start), first_free - start)
        rms0.append(res.rms_px[0])
        rms1.append(res.rms_px[1])
        n_pts += int(good_pts.sum())
    if not rms0:
        return None
    return T, float(np.mean(rms0)), float(np.mean(rms1)), n_pts, vce_log


def _follow_unobserved(T_new: np.ndarray, T_old: np.ndarray, n_obs: np.ndarray, first_free: int) -> np.ndarray:
    """``T_new (W, 4, 4)`` with each free frame that has fewer than :data:`MIN_FRAME_OBSERVATIONS`
    observations (``n_obs (W,)``) replaced by the nearest well-observed frame's refined pose
    composed with the VO's relative motion ``T_old`` between the two (world-to-camera poses)."""
    seen = np.nonzero(n_obs >= MIN_FRAME_OBSERVATIONS)[0]
    seen = np.union1d(seen, np.arange(first_free))  # fixed frames are determined too
    out = T_new.copy()
    if len(seen) == 0:
        return out
    for k in np.setdiff1d(np.arange(first_free, len(T_new)), seen):
        ref = int(seen[np.argmin(np.abs(seen - k))])
        out[k] = T_old[k] @ invert_poses(T_old[ref][None])[0] @ T_new[ref]
    return out


def _depth_scales(T_new_cw: np.ndarray, intrinsics, f_obs, p_obs, uv,
                  keyframes: KeyframeSet) -> np.ndarray:
    """Per keyframe: median over its track points of (depth under the refined poses) / (its BA
    depth at that pixel). Points are re-triangulated from the refined poses."""
    K = len(keyframes.frame_index)
    scales = np.full(K, np.nan)
    if len(p_obs) == 0:
        return np.ones(K)
    X = triangulate(T_new_cw, intrinsics, f_obs, p_obs, uv)
    H, W = keyframes.disps_up.shape[1:]
    for i, fi in enumerate(keyframes.frame_index):
        m = f_obs == int(fi)
        if m.sum() < MIN_SCALE_POINTS:
            continue
        Xc = np.einsum("ij,mj->mi", T_new_cw[int(fi), :3, :3], X[p_obs[m]]) + T_new_cw[int(fi), :3, 3]
        u = np.clip(np.round(uv[m, 0]).astype(int), 0, W - 1)
        v = np.clip(np.round(uv[m, 1]).astype(int), 0, H - 1)
        disp = keyframes.disps_up[i, v, u].astype(np.float64)
        ok = (disp > 0) & (Xc[:, 2] > 0)
        if ok.sum() >= MIN_SCALE_POINTS:
            scales[i] = float(np.median(Xc[ok, 2] * disp[ok]))  # z_new / z_ba
    have = np.nonzero(np.isfinite(scales))[0]
    if len(have) == 0:
        return np.ones(K)
    for i in np.nonzero(~np.isfinite(scales))[0]:  # nearest keyframe with a scale
        scales[i] = scales[have[np.argmin(np.abs(have - i))]]
    return scales


def refine_trajectory(T_wc: np.ndarray, tracks: Tracks, intrinsics, keyframes: KeyframeSet,
                      cfg: TrackRefineConfig) -> tuple[np.ndarray, KeyframeSet, dict]:
    """Refine every frame's pose by BA over the tracks (module docstring).

    Args:
        T_wc: (N, 4, 4) the VO's camera-to-world poses of every frame.
        tracks: the tracks of the same N frames (working resolution).
        intrinsics: (4,) ``fx fy cx cy`` at the working resolution.
        keyframes: the VO's keyframes (their ``frame_index`` index into the N frames).
        cfg: :class:`~stvo.vo.config.TrackRefineConfig`.
    Returns:
        ``(T_wc (N, 4, 4), keyframes, info)``: the refined poses and keyframes (inverse depths
        rescaled), or the inputs unchanged with ``info["warning"]`` when the refinement was
        rejected. ``info``: points, observations, rms_px before / after, applied.
    """
    N = len(T_wc)
    info = {"applied": False, "frames": N}
    if len(tracks) != N:
        info["warning"] = f"track refinement skipped: {len(tracks)} tracked frames for {N} poses"
        return T_wc, keyframes, info
    f_obs, p_obs, uv = observations(tracks, cfg.min_observations)
    info["observations"] = int(len(f_obs))
    if N < 3 or len(f_obs) == 0:
        info["warning"] = "track refinement skipped: no corner was tracked through enough frames"
        return T_wc, keyframes, info
    T_cw = invert_poses(T_wc)
    out = _bundle_adjust(T_cw, intrinsics, f_obs, p_obs, uv, cfg, np.unique(keyframes.frame_index.astype(np.int64)))
    if out is None:
        info["warning"] = f"track refinement skipped: fewer than {MIN_POINTS} corner tracks could be triangulated"
        return T_wc, keyframes, info
    T_new, rms0, rms1, n_pts, vce_log = out
    info.update(points=n_pts, rms_px=[rms0, rms1], vce_rounds=[len(v) for v in vce_log])
    if not (np.isfinite(T_new).all() and rms1 < rms0):
        info["warning"] = "track refinement rejected: the bundle adjustment did not lower the reprojection error"
        return T_wc, keyframes, info
    # keep the VO's scale: the monocular BA leaves the global scale free (frame 0 fixes only the
    # rigid gauge), so scale the refined positions about frame 0 by the Sim(3) that maps them to
    # the VO's (Umeyama); the map units stay those of the VO run
    T_wc_new = invert_poses(T_new)
    scale = umeyama(T_wc_new[:, :3, 3], T_wc[:, :3, 3], with_scale=True)[0]
    c0 = T_wc_new[0, :3, 3].copy()
    T_wc_new[:, :3, 3] = c0 + scale * (T_wc_new[:, :3, 3] - c0)
    T_new = invert_poses(T_wc_new)
    scales = _depth_scales(T_new, intrinsics, f_obs, p_obs, uv, keyframes)
    kf_idx = keyframes.frame_index.astype(np.int64)
    s = scales.astype(np.float32)
    kf = dataclasses.replace(keyframes, T_wc=T_wc_new[kf_idx], disps=keyframes.disps / s[:, None, None],
                             disps_up=keyframes.disps_up / s[:, None, None])
    info.update(applied=True, depth_scale_median=float(np.median(scales)))
    return T_wc_new, kf, info
