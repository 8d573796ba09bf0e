"""Global bundle adjustment over every keyframe, on SIFT tracks at a higher resolution than the VO's.

The VO measures the scene at its working size (DROID's budget, about 0.2 Mpixel) and through
windows of a few keyframes; a full-resolution SfM (COLMAP) matches every image against many others
with keypoints localised on the original pixels. This step does the same over the keyframes,
after the pose graph:

1. **Features**: SIFT (OpenCV) on each keyframe at the BA size (``GlobalOptConfig.ba_pixels``: the
   frames decoded again from the input and resized to that pixel budget; without them, the
   keyframes' own working-size images), with COLMAP's detection threshold and feature count;
   each keypoint takes the VO's depth at its place (for the keyframe's depth scale at the end).
2. **Pairs**: the covisible keyframes of one map: the kept loop and relocalization pairs, and the
   pairs whose VO depth points overlap (a share ``ba_min_overlap`` of one keyframe's points
   projects into the other) with orientations at most ``max_view_angle_deg`` apart.
3. **Matches**: mutual ratio-test matches (:func:`stvo.globalopt.features.match`) kept where the
   current poses' epipolar geometry agrees (Sampson distance below ``ba_epipolar_px``), the
   guided matching of ORB-SLAM's new-point triangulation; a pair with fewer than
   ``ba_min_matches`` is left out.
4. **Tracks** (union-find over ``(keyframe, keypoint)``, a track with two keypoints of one
   keyframe dropped) **triangulated** from the current poses (linear DLT over every observation);
   a point behind a camera, reprojecting beyond ``ba_max_reprojection_px`` or seen under less
   than ``ba_min_triangulation_angle_deg`` is dropped (COLMAP's triangulation filters).
5. **Bundle adjustment** (pycolmap, Ceres): every keyframe pose and point, robust loss, one shared
   camera (square pixels: the observations mapped to a camera with ``fx = fy``; the focal length
   refined when the calibration was estimated, e.g. self-calibrated, the principal point fixed as
   COLMAP does), two passes with the observations beyond ``ba_max_reprojection_px`` removed
   between them (COLMAP's global BA and filter). The gauge: a similarity fitted to the input
   keyframe centres (Umeyama), so the world stays where the pose graph put it.
6. **Kept** only when the RMS reprojection error of the final observations falls from the
   triangulated start; each keyframe's depth scale then follows the refined points it sees (the
   median ratio of refined to VO depth).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from stvo.errors import InputError
from stvo.eval.align import umeyama
from stvo.globalopt import sim3
from stvo.globalopt.config import GlobalOptConfig
from stvo.globalopt.features import Features, extract, match, parallel_map
from stvo.globalopt.segments import UnionFind

# COLMAP puts the centre of pixel (0, 0) at (0.5, 0.5), OpenCV at (0, 0) (docs/library_notes.md).
COLMAP_PIXEL_OFFSET = 0.5
# A keyframe's depth scale is updated from at least this many of its refined points.
MIN_SCALE_POINTS = 10
# Pixels per side of the grid of VO depth points whose projection measures a pair's overlap.
OVERLAP_GRID = 16


@dataclass
class BAFrames:
    """The keyframes' images at the BA size.

    Attributes:
        images: (K, H, W) uint8 grey (or (K, H, W, 3) BGR).
        intrinsics: (4,) ``fx fy cx cy`` at that size (OpenCV pixel centres).
    """

    images: np.ndarray
    intrinsics: np.ndarray


# Where a camera comes from (run.json ``inputs.intrinsics_source``) when it is an estimate, whose
# focal length the BA refines: self-calibration, an EXIF focal length, a guess.
ESTIMATED_CAMERAS = ("calib auto", "exif", "guess")


def frames_from_input(path, calib=None, intrinsics=None, pixels: int = 0):
    """``frames(source_index) -> BAFrames``: the input's frames (raw numbers ``source_index`` (K,))
    decoded again, undistorted as the run's were (the same ``calib`` / ``intrinsics``), resized to at
    most ``pixels`` (:class:`stvo.data.preprocess.AutoResize`; never upscaled), in grey.
    Raises :class:`~stvo.errors.InputError` when the input does not open."""
    from stvo.data import open_input
    from stvo.data.preprocess import AutoResize

    src = open_input(path, calib=calib, intrinsics=intrinsics, resize=AutoResize(budget=int(pixels)))
    src.has_depth = False  # the images only: a dataset's depth maps are not read

    def frames(source_index) -> BAFrames:
        images = parallel_map(lambda r: cv2.cvtColor(src[int(r)].image, cv2.COLOR_BGR2GRAY),
                              np.asarray(source_index).reshape(-1).tolist())
        return BAFrames(np.stack(images), src.intrinsics)

    return frames


def _features(keyframes, frames: BAFrames, cfg: GlobalOptConfig) -> list[Features]:
    """SIFT at the BA size, each keypoint with the VO depth at its place."""
    H, W = frames.images.shape[1:3]
    h, w = keyframes.image_size
    scale = (w / W, h / H)
    return parallel_map(lambda k: extract(frames.images[k], keyframes.disps_up[k], keyframes.confidence[k],
                                          cfg.ba_max_features, cfg.min_depth_confidence, cfg.ba_contrast_threshold,
                                          scale), list(range(len(keyframes))))


def covisible_pairs(keyframes, T_wc: np.ndarray, group: np.ndarray, cfg: GlobalOptConfig) -> set[tuple[int, int]]:
    """Keyframe pairs ``(i, j)``, ``i < j``, of one ``group`` (K,) whose views overlap: a share of at
    least ``ba_min_overlap`` of one keyframe's VO depth points (a grid, :data:`OVERLAP_GRID`) lands
    inside the other's image in front of it, and their orientations are at most
    ``max_view_angle_deg`` apart. ``T_wc`` (K, 4, 4) camera-to-world in the depths' units times
    the keyframes' scales (the caller's)."""
    K = len(T_wc)
    h, w = keyframes.image_size
    v, u = np.mgrid[OVERLAP_GRID // 2:h:OVERLAP_GRID, OVERLAP_GRID // 2:w:OVERLAP_GRID]
    d = keyframes.disps_up[:, v, u].astype(np.float64)  # (K, gh, gw) inverse depths
    ok = d > 0
    fx, fy, cx, cy = (np.asarray(keyframes.intrinsics, np.float64)[:, n][:, None, None] for n in range(4))
    z = np.where(ok, 1.0 / np.where(ok, d, 1.0), 0.0)
    Xc = np.stack([(u[None] - cx) / fx * z, (v[None] - cy) / fy * z, z], -1).reshape(K, -1, 3)
    ok = ok.reshape(K, -1)
    Xw = np.einsum("kij,kmj->kmi", T_wc[:, :3, :3], Xc) + T_wc[:, None, :3, 3]  # (K, M, 3)
    T_cw = sim3.inverse(T_wc)
    R = sim3.rotation(T_wc)
    angle = sim3.angle_deg(np.einsum("aji,bjk->abik", R, R))
    intr = np.asarray(keyframes.intrinsics, np.float64)
    out = set()
    for i in range(K):
        for j in range(i + 1, K):
            if group[i] != group[j] or angle[i, j] > cfg.max_view_angle_deg:
                continue
            share = []
            for a, b in ((i, j), (j, i)):
                if not ok[a].any():
                    share.append(0.0)
                    continue
                P = Xw[a][ok[a]] @ T_cw[b, :3, :3].T + T_cw[b, :3, 3]
                front = P[:, 2] > 0
                zz = np.where(front, P[:, 2], 1.0)
                ub = intr[b, 0] * P[:, 0] / zz + intr[b, 2]
                vb = intr[b, 1] * P[:, 1] / zz + intr[b, 3]
                inside = front & (ub >= -0.5) & (ub <= w - 0.5) & (vb >= -0.5) & (vb <= h - 0.5)
                share.append(float(inside.mean()))
            if max(share) >= cfg.ba_min_overlap:
                out.add((i, j))
    return out


def _epipolar_inliers(uv_i: np.ndarray, uv_j: np.ndarray, T_ji: np.ndarray, intr: np.ndarray, px: float) -> np.ndarray:
    """(P,) bool: Sampson distance (pixels) of matched ``uv_i`` (P, 2) / ``uv_j`` (P, 2) under the
    relative pose ``T_ji`` (i's camera -> j's, 4x4 rigid) below ``px``."""
    fx, fy, cx, cy = intr
    Kinv = np.array([[1.0 / fx, 0.0, -cx / fx], [0.0, 1.0 / fy, -cy / fy], [0.0, 0.0, 1.0]])
    t = T_ji[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    F = Kinv.T @ tx @ T_ji[:3, :3] @ Kinv
    x1 = np.column_stack([uv_i, np.ones(len(uv_i))])
    x2 = np.column_stack([uv_j, np.ones(len(uv_j))])
    Fx1, Ftx2 = x1 @ F.T, x2 @ F
    num = np.sum(x2 * Fx1, 1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return num < px * px * np.maximum(den, 1e-300)


def tracks(sizes: list[int], pairs: list[tuple[int, int, np.ndarray]]):
    """Union-find tracks over ``(keyframe, keypoint)`` from matched pairs ``(i, j, (P, 2) matches)``:
    ``(f_obs, kp_obs, p_obs)`` of the tracks seen in at least two keyframes, at most once in each."""
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    uf = UnionFind(int(offsets[-1]))
    for i, j, m in pairs:
        for a, b in zip((offsets[i] + m[:, 0]).tolist(), (offsets[j] + m[:, 1]).tolist()):
            uf.union(a, b)
    if not pairs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    node = np.unique(np.concatenate([np.concatenate([offsets[i] + m[:, 0], offsets[j] + m[:, 1]]) for i, j, m in pairs]))
    if len(node) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    root = np.array([uf.find(int(n)) for n in node], np.int64)
    frame = np.searchsorted(offsets, node, side="right") - 1
    kp = node - offsets[frame]
    _, p_obs = np.unique(root, return_inverse=True)
    key = p_obs * (len(sizes) + 1) + frame
    uk, cnt = np.unique(key, return_counts=True)
    dup = np.unique(p_obs[np.isin(key, uk[cnt > 1])])
    keep = ~np.isin(p_obs, dup) & (np.bincount(p_obs)[p_obs] >= 2)
    frame, kp, p_obs = frame[keep], kp[keep], p_obs[keep]
    _, p_obs = np.unique(p_obs, return_inverse=True)
    return frame, kp, p_obs.astype(np.int64)


def _slots(p_obs: np.ndarray):
    """Each observation's rank within its point, ``(slot (M,), counts (P,))``."""
    counts = np.bincount(p_obs)
    order = np.argsort(p_obs, kind="stable")
    slot = np.empty(len(p_obs), np.int64)
    slot[order] = np.arange(len(p_obs)) - np.repeat(np.concatenate([[0], np.cumsum(counts)[:-1]]), counts)
    return slot, counts


def triangulate(T_cw: np.ndarray, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray, intr) -> np.ndarray:
    """(P, 3) world points by the linear (DLT) triangulation of all their observations (Hartley &
    Zisserman, section 12.2), in normalised coordinates; nan where degenerate."""
    fx, fy, cx, cy = intr
    x = (uv[:, 0] - cx) / fx
    y = (uv[:, 1] - cy) / fy
    Pm = T_cw[f_obs, :3, :4]  # (M, 3, 4)
    slot, counts = _slots(p_obs)
    A = np.zeros((len(counts), 2 * int(counts.max()), 4))
    A[p_obs, 2 * slot] = x[:, None] * Pm[:, 2] - Pm[:, 0]
    A[p_obs, 2 * slot + 1] = y[:, None] * Pm[:, 2] - Pm[:, 1]
    Xh = np.linalg.svd(A)[2][:, -1]  # (P, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


def reprojection_px(T_cw: np.ndarray, X: np.ndarray, f_obs, p_obs, uv, intr):
    """``(err (M,) pixels, z (M,) depth)`` of each observation (nan / inf where not finite)."""
    fx, fy, cx, cy = intr
    Xc = np.einsum("mij,mj->mi", T_cw[f_obs, :3, :3], X[p_obs]) + T_cw[f_obs, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * Xc[:, 0] / Xc[:, 2] + cx
        v = fy * Xc[:, 1] / Xc[:, 2] + cy
    return np.hypot(u - uv[:, 0], v - uv[:, 1]), Xc[:, 2]


def _max_angle_deg(T_wc: np.ndarray, X: np.ndarray, f_obs, p_obs) -> np.ndarray:
    """(P,) the largest angle between two viewing rays of each point (degrees)."""
    ray = X[p_obs] - T_wc[f_obs, :3, 3]
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
    slot, counts = _slots(p_obs)
    R = np.zeros((len(counts), int(counts.max()), 3))
    R[p_obs, slot] = ray
    cos = np.einsum("pai,pbi->pab", R, R)
    valid = np.arange(R.shape[1])[None] < counts[:, None]
    cos = np.where(valid[:, :, None] & valid[:, None, :], cos, 1.0)
    return np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1.0, 1.0)))


def pycolmap_ba(T_cw: np.ndarray, X: np.ndarray, f_obs, p_obs, uv, intr, size, refine_focal: bool,
                 cfg: GlobalOptConfig):
    """pycolmap BA (module docstring, step 5) on square-pixel observations: ``(T_cw, X, focal)``."""
    import pycolmap

    K = len(T_cw)
    H, W = size
    f = float(intr[1])
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(W), height=int(H),
                          params=[f, intr[2] + COLMAP_PIXEL_OFFSET, intr[3] + COLMAP_PIXEL_OFFSET], camera_id=1)
    rec.add_camera_with_trivial_rig(cam)
    order = np.argsort(f_obs, kind="stable")
    counts = np.bincount(f_obs, minlength=K)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    idx2d = np.empty(len(f_obs), np.int64)
    idx2d[order] = np.arange(len(f_obs)) - np.repeat(starts, counts)
    kp = uv + COLMAP_PIXEL_OFFSET
    for k in range(K):
        rows = order[starts[k]:starts[k] + counts[k]]
        im = pycolmap.Image(name=str(k), keypoints=kp[rows].reshape(-1, 2), camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(np.ascontiguousarray(T_cw[k][:3, :4])))
    po = np.argsort(p_obs, kind="stable")
    bounds = np.searchsorted(p_obs[po], np.arange(len(X) + 1))
    ids = []
    black = np.zeros(3, np.uint8)
    for p in range(len(X)):
        rows = po[bounds[p]:bounds[p + 1]]
        ids.append(rec.add_point3D(X[p], pycolmap.Track([pycolmap.TrackElement(int(f_obs[m]) + 1, int(idx2d[m]))
                                                          for m in rows]), black))
    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_focal_length = bool(refine_focal)
    opt.refine_principal_point = False
    opt.refine_extra_params = False
    opt.print_summary = False
    opt.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, cfg.ba_loss.upper())
    opt.ceres.loss_function_scale = float(cfg.ba_loss_scale_px)
    opt.ceres.solver_options.max_num_iterations = int(cfg.ba_iterations)
    opt.ceres.solver_options.num_threads = 1
    config = pycolmap.BundleAdjustmentConfig()
    for k in range(K):
        config.add_image(k + 1)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # fatal only: the BA reports through its result
    try:
        pycolmap.create_default_bundle_adjuster(opt, config, rec).solve()
    finally:
        pycolmap.logging.minloglevel = old
    T_new = np.tile(np.eye(4), (K, 1, 1))
    for k in range(K):
        T_new[k, :3, :4] = rec.images[k + 1].cam_from_world().matrix()
    X_new = np.stack([rec.points3D[i].xyz for i in ids])
    return T_new, X_new, float(rec.cameras[1].params[0])


def global_bundle_adjust(keyframes, T_wc: np.ndarray, s_kf: np.ndarray, group: np.ndarray, loops,
                         cfg: GlobalOptConfig, frames: BAFrames | None = None, refine_focal: bool = False):
    """Refine the keyframe poses ``T_wc`` (K, 4, 4) and depth scales ``s_kf`` (K,) (module docstring).

    Args:
        keyframes: the VO's :class:`~stvo.vo.keyframe_set.KeyframeSet` (depths, working intrinsics).
        group: (K,) the map (joined segments) of each keyframe; pairs are matched within one.
        loops: the kept verified pairs (``.i``, ``.j``), matched whatever their overlap.
        frames: :class:`BAFrames` at the BA size (None: the keyframes' own images).
        refine_focal: refine the focal length (a calibration that was estimated).
    Returns:
        ``(T_wc, s_kf, focal_ratio, record)``: ``focal_ratio`` the refined over the given focal
        length (1 when not refined); the inputs unchanged (``record["kept"]`` false) when the BA does
        not lower the reprojection error or there are no tracks.
    """
    t0 = time.perf_counter()
    K = len(T_wc)
    if frames is None:
        frames = BAFrames(keyframes.images, np.asarray(keyframes.intrinsics[0], np.float64))
    intr = np.asarray(frames.intrinsics, np.float64)
    size = frames.images.shape[1:3]
    seconds = {}
    feats = _features(keyframes, frames, cfg)
    seconds["features"] = time.perf_counter() - t0
    t = time.perf_counter()
    todo = covisible_pairs(keyframes, _scaled(T_wc, s_kf), group, cfg)
    todo |= {(min(p.i, p.j), max(p.i, p.j)) for p in loops}
    todo |= {(k, k + 1) for k in range(K - 1) if group[k] == group[k + 1]}
    T_cw = sim3.inverse(T_wc)

    def matches(pair):  # the pair's matches that the current poses' epipolar geometry agrees with
        i, j = pair
        m = match(feats[i], feats[j], cfg.ratio)
        if len(m) < cfg.ba_min_matches:
            return None
        ok = _epipolar_inliers(feats[i].uv[m[:, 0]], feats[j].uv[m[:, 1]], T_cw[j] @ T_wc[i], intr, cfg.ba_epipolar_px)
        return (i, j, m[ok]) if ok.sum() >= cfg.ba_min_matches else None

    matched = [r for r in parallel_map(matches, sorted(todo)) if r is not None]
    seconds["matching"] = time.perf_counter() - t
    record = {"size": [int(size[1]), int(size[0])], "features": int(sum(len(f) for f in feats)),
              "pairs_tried": len(todo), "pairs": len(matched), "points": 0, "observations": 0, "kept": False}
    f_obs, kp_obs, p_obs = tracks([len(f) for f in feats], matched)
    if len(f_obs) == 0:
        record["seconds"] = {k: round(v, 4) for k, v in seconds.items()}
        return T_wc, s_kf, 1.0, record
    t = time.perf_counter()
    uv = np.concatenate([feats[f].uv[k][None] for f, k in zip(f_obs, kp_obs)]) if len(f_obs) else np.zeros((0, 2))
    depth = np.array([feats[f].depth[k] for f, k in zip(f_obs, kp_obs)]) * s_kf[f_obs]
    X = triangulate(T_cw, f_obs, p_obs, uv, intr)
    err, z = reprojection_px(T_cw, X, f_obs, p_obs, uv, intr)
    bad = np.zeros(len(X), bool)
    np.logical_or.at(bad, p_obs, ~np.isfinite(err) | (z <= 0) | (err > cfg.ba_max_reprojection_px))
    bad |= ~np.isfinite(X).all(1)
    good = ~bad
    good[good] = _max_angle_deg(T_wc, X[good], *_renumber(f_obs, p_obs, good)) >= cfg.ba_min_triangulation_angle_deg
    keep = good[p_obs]
    f_obs, uv, depth = f_obs[keep], uv[keep], depth[keep]
    used, p_obs = np.unique(p_obs[keep], return_inverse=True)
    X = X[used]
    seconds["triangulation"] = time.perf_counter() - t
    record.update({"points": int(len(X)), "observations": int(len(f_obs))})
    if len(X) == 0 or np.bincount(f_obs, minlength=K).min() == 0:  # a keyframe no point constrains
        record["seconds"] = {k: round(v, 4) for k, v in seconds.items()}
        return T_wc, s_kf, 1.0, record

    t = time.perf_counter()
    sq = intr[1] / intr[0]  # observations in a camera with square pixels: u' = cx + (u - cx) fy / fx
    uv_sq = np.column_stack([intr[2] + (uv[:, 0] - intr[2]) * sq, uv[:, 1]])
    intr_sq = np.array([intr[1], intr[1], intr[2], intr[3]])
    T0, X0 = T_cw.copy(), X.copy()
    T1, X1, f1 = pycolmap_ba(T0, X0, f_obs, p_obs, uv_sq, intr_sq, size, refine_focal, cfg)
    e1, z1 = reprojection_px(T1, X1, f_obs, p_obs, uv_sq, np.array([f1, f1, intr[2], intr[3]]))
    inl = np.isfinite(e1) & (z1 > 0) & (e1 <= cfg.ba_max_reprojection_px)
    n_inl = np.bincount(p_obs[inl], minlength=len(X1))
    inl &= n_inl[p_obs] >= 2
    if inl.sum() < len(inl) and np.bincount(f_obs[inl], minlength=K).min() > 0:  # second pass, outliers out
        f_obs, uv_sq, depth = f_obs[inl], uv_sq[inl], depth[inl]
        used, p_obs = np.unique(p_obs[inl], return_inverse=True)
        X0, X1 = X0[used], X1[used]
        T1, X1, f1 = pycolmap_ba(T1, X1, f_obs, p_obs, uv_sq, np.array([f1, f1, intr[2], intr[3]]), size,
                                  refine_focal, cfg)
    seconds["adjustment"] = time.perf_counter() - t
    e0, _ = reprojection_px(T0, X0, f_obs, p_obs, uv_sq, intr_sq)
    e1, z1 = reprojection_px(T1, X1, f_obs, p_obs, uv_sq, np.array([f1, f1, intr[2], intr[3]]))
    rms = [float(np.sqrt(np.nanmean(e0 ** 2))), float(np.sqrt(np.nanmean(e1 ** 2)))]
    record.update({"points": int(len(X1)), "observations": int(len(f_obs)), "rms_px": [round(v, 4) for v in rms],
                   "focal_px": [round(float(intr[1]), 3), round(f1, 3)],
                   "seconds": {k: round(v, 4) for k, v in seconds.items()}})
    if not (np.all(np.isfinite(T1)) and rms[1] < rms[0]):
        return T_wc, s_kf, 1.0, record
    # the gauge: the similarity that fits the refined keyframe centres to the input ones
    new_wc = sim3.inverse(T1)
    try:
        s, R, tr = umeyama(new_wc[:, :3, 3], T_wc[:, :3, 3], with_scale=True)
    except InputError:  # the keyframe centres coincide (a camera turning on the spot): no gauge to fit
        return T_wc, s_kf, 1.0, record
    G = sim3.make(R, tr, s)
    out = G @ new_wc
    out[:, :3, :3] = sim3.rotation(out)
    z_new = z1 * s  # depths in the fitted world's units
    s_new = s_kf.copy()
    for k in range(K):
        m = (f_obs == k) & (depth > 0) & (z_new > 0)
        if m.sum() >= MIN_SCALE_POINTS:
            s_new[k] = s_kf[k] * float(np.median(z_new[m] / depth[m]))
    record["kept"] = True
    return out, s_new, f1 / float(intr[1]), record


def _scaled(T_wc: np.ndarray, s_kf: np.ndarray) -> np.ndarray:
    """Keyframe poses as similarities that map each keyframe's depth units to the world's."""
    return T_wc @ sim3.make(np.tile(np.eye(3), (len(T_wc), 1, 1)), np.zeros((len(T_wc), 3)), s_kf)


def _renumber(f_obs: np.ndarray, p_obs: np.ndarray, good: np.ndarray):
    """The observations of the points ``good`` (P,) bool, their points renumbered 0.. in order."""
    keep = good[p_obs]
    new = np.cumsum(good) - 1
    return f_obs[keep], new[p_obs[keep]]
