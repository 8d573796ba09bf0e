"""Global bundle adjustment over every keyframe and frame, on SIFT tracks at a higher resolution than the VO's.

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
4. **Tracks** (the connected components of the matches over ``(keyframe, keypoint)``, a track
   with two keypoints of one keyframe dropped) **triangulated** from the current poses (linear DLT
   over every observation); a point behind a camera, reprojecting beyond ``ba_max_reprojection_px``
   or seen under less than ``ba_min_triangulation_angle_deg`` is dropped (COLMAP's triangulation
   filters).
5. **Every frame** (``ba_all_frames``, :mod:`stvo.globalopt.register`; when the input's frames are
   at hand): the keyframes' keypoints followed by Lucas-Kanade through the ordinary frames to the
   next keyframe, each frame registered by PnP against the points of step 4, then the tracks built
   again with the followed places as observations (a keypoint no keyframe matched makes a track
   too) and triangulated from the keyframes' and the registered frames' poses, as in step 4.
6. **Bundle adjustment** (pycolmap, Ceres): every keyframe and registered frame pose and every
   point, robust loss, one shared
   camera (square pixels: the observations mapped to a camera with ``fx = fy``; the focal length
   refined when the calibration was estimated, e.g. self-calibrated, the principal point fixed as
   COLMAP does), two passes with the observations beyond ``ba_max_reprojection_px`` removed
   between them (COLMAP's global BA and filter; a frame left with fewer than ``ba_min_matches``
   leaves the second). The gauge: a similarity fitted to the input keyframe centres (Umeyama), so
   the world stays where the pose graph put it.
7. **Kept** only when the RMS reprojection error of the final observations falls from the
   triangulated start; each keyframe's depth scale then follows the refined points it sees (the
   median ratio of refined to VO depth), and the registered frames take their refined poses.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from stvo.errors import InputError
from stvo.eval.align import umeyama
from stvo.geom.pinhole import project
from stvo.globalopt import sim3
from stvo.globalopt.config import GlobalOptConfig
from stvo.globalopt.features import Features, extract, match, parallel_map
from stvo.globalopt.register import OtherFrames, follow, register_frames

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


def tracks(sizes: list[int], pairs: list[tuple[int, int, np.ndarray]], chained_img: np.ndarray | None = None,
           chained_of: np.ndarray | None = None):
    """Tracks over the keypoints of the keyframes: the connected components (scipy) of the matched
    pairs ``(i, j, (P, 2) matches)``, and of the chained observations (:func:`stvo.globalopt.register.follow`)
    linked to their keypoints.

    Nodes: the keypoints (``sizes`` (K,) per keyframe, numbered keyframe after keyframe), then the
    chained observations, ``chained_img`` (L,) their image (a keyframe's number or ``K + m``) and
    ``chained_of`` (L,) their keypoint's node. A track with two keypoints of one keyframe is dropped;
    a chained observation in an image where its track has a keypoint, or another chained one, is
    left out; a track keeps at least two observations.

    Returns ``(img (M,), node (M,), p_obs (M,))`` of the tracks' observations, ``p_obs`` numbered 0..
    in the order of the components.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    empty = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    K = len(sizes)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    n_kp = int(offsets[-1])
    L = 0 if chained_img is None else len(chained_img)
    ea = [offsets[i] + m[:, 0] for i, j, m in pairs] + ([np.asarray(chained_of, np.int64)] if L else [])
    eb = [offsets[j] + m[:, 1] for i, j, m in pairs] + ([n_kp + np.arange(L)] if L else [])
    if not ea:
        return empty
    ea, eb = np.concatenate(ea).astype(np.int64), np.concatenate(eb).astype(np.int64)
    if len(ea) == 0:
        return empty
    n = n_kp + L
    graph = coo_matrix((np.ones(len(ea), np.int8), (ea, eb)), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    node = np.unique(np.concatenate([ea, eb]))
    img = np.empty(len(node), np.int64)
    kp = node < n_kp
    img[kp] = np.searchsorted(offsets, node[kp], side="right") - 1
    img[~kp] = np.asarray(chained_img, np.int64)[node[~kp] - n_kp] if L else 0
    _, p_obs = np.unique(label[node], return_inverse=True)
    n_img = K + (int(img.max()) + 1 if len(img) else 0)
    key = p_obs * n_img + img
    uk, inv = np.unique(key, return_inverse=True)
    n_key_kp = np.bincount(inv, weights=kp.astype(np.float64)).astype(np.int64)
    n_key = np.bincount(inv)
    dup = np.zeros(int(p_obs.max()) + 1, bool)
    dup[p_obs[n_key_kp[inv] > 1]] = True  # two keypoints of one keyframe
    keep = ~dup[p_obs] & (kp | ((n_key_kp[inv] == 0) & (n_key[inv] == 1)))
    keep &= np.bincount(p_obs[keep], minlength=len(dup))[p_obs] >= 2
    node, img, p_obs = node[keep], img[keep], p_obs[keep]
    _, p_obs = np.unique(p_obs, return_inverse=True)
    return img, node, p_obs.astype(np.int64)


def triangulate(T_cw: np.ndarray, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray, intr) -> np.ndarray:
    """(P, 3) world points by the linear (DLT) triangulation of all their observations (Hartley &
    Zisserman, section 12.2), in normalised coordinates; nan where degenerate. The homogeneous point
    is the eigenvector of the smallest eigenvalue of ``A^T A`` (the right singular vector of ``A``'s
    smallest singular value), ``A^T A`` summed over the observations (4x4 per point)."""
    fx, fy, cx, cy = intr
    x = (uv[:, 0] - cx) / fx
    y = (uv[:, 1] - cy) / fy
    Pm = T_cw[f_obs, :3, :4]  # (M, 3, 4)
    r1 = x[:, None] * Pm[:, 2] - Pm[:, 0]
    r2 = y[:, None] * Pm[:, 2] - Pm[:, 1]
    rows = (np.einsum("mi,mj->mij", r1, r1) + np.einsum("mi,mj->mij", r2, r2)).reshape(-1, 16)
    order = np.argsort(p_obs, kind="stable")
    P = int(p_obs.max()) + 1 if len(p_obs) else 0
    starts = np.searchsorted(p_obs[order], np.arange(P))
    AtA = np.add.reduceat(rows[order], starts, axis=0).reshape(P, 4, 4) if P else np.zeros((0, 4, 4))
    Xh = np.linalg.eigh(AtA)[1][:, :, 0]  # (P, 4), eigenvalues ascending
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


def reprojection_px(T_cw: np.ndarray, X: np.ndarray, f_obs, p_obs, uv, intr):
    """``(err (M,) pixels, z (M,) depth)`` of each observation (nan where not finite). A point behind
    the camera (``z < 0``) keeps the pinhole formula's pixel (``X / Z`` of both negated, what
    :func:`stvo.geom.pinhole.project` gives in front), so its error is finite; callers reject it by ``z``."""
    Xc = np.einsum("mij,mj->mi", T_cw[f_obs, :3, :3], X[p_obs]) + T_cw[f_obs, :3, 3]
    z = Xc[:, 2]
    u, v, _ = project(np.where(z[:, None] < 0, -Xc, Xc), intr)
    return np.hypot(u - uv[:, 0], v - uv[:, 1]), z


def _max_angle_deg(T_wc: np.ndarray, X: np.ndarray, f_obs, p_obs) -> np.ndarray:
    """(P,) the largest angle between two viewing rays of each point (degrees); the points in
    groups of similar observation counts (each padded to at most twice its own count)."""
    ray = X[p_obs] - T_wc[f_obs, :3, 3]
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
    counts = np.bincount(p_obs)
    order = np.argsort(p_obs, kind="stable")  # observations by point
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    out = np.zeros(len(counts))
    width = np.maximum(1, 2 ** np.ceil(np.log2(np.maximum(counts, 1))).astype(np.int64))
    for c in np.unique(width):
        pts = np.nonzero(width == c)[0]
        R = np.zeros((len(pts), int(c), 3))
        valid = np.arange(c)[None] < counts[pts, None]
        rows = order[(starts[pts, None] + np.arange(c)[None])[valid]]
        R[valid] = ray[rows]
        cos = np.einsum("pai,pbi->pab", R, R)
        cos = np.where(valid[:, :, None] & valid[:, None, :], cos, 1.0)
        out[pts] = np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1.0, 1.0)))
    return out


def pycolmap_ba(T_cw: np.ndarray, X: np.ndarray, f_obs, p_obs, uv, intr, size, refine_focal: bool,
                 cfg: GlobalOptConfig):
    """pycolmap BA (module docstring, step 6) on square-pixel observations: ``(T_cw, X, focal)``."""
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
    opt.ceres.solver_options.function_tolerance = float(cfg.ba_function_tolerance)
    opt.ceres.solver_options.num_threads = 1
    config = pycolmap.BundleAdjustmentConfig()
    for k in np.nonzero(counts > 0)[0]:  # an image without observations keeps its pose
        config.add_image(int(k) + 1)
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


@dataclass
class BundleResult:
    """Output of :func:`global_bundle_adjust`.

    Attributes:
        T_wc: (K, 4, 4) the keyframes' camera-to-world poses (the input when not kept).
        s_kf: (K,) their depth scales.
        focal_ratio: the refined over the given focal length (1 when not refined or not kept).
        record: ``run.json`` ``global_opt.bundle_adjustment``.
        other_T_wc: (M, 4, 4) the ordinary frames' refined poses (rows of ``registered``), or None
            when no ordinary frame was given or the BA was not kept.
        registered: (M,) bool, the ordinary frames the BA posed.
    """

    T_wc: np.ndarray
    s_kf: np.ndarray
    focal_ratio: float
    record: dict
    other_T_wc: np.ndarray | None = None
    registered: np.ndarray | None = None


def global_bundle_adjust(keyframes, T_wc: np.ndarray, s_kf: np.ndarray, group: np.ndarray, loops,
                         cfg: GlobalOptConfig, frames: BAFrames | None = None, refine_focal: bool = False,
                         others: OtherFrames | None = None) -> BundleResult:
    """Refine the keyframe poses ``T_wc`` (K, 4, 4) and depth scales ``s_kf`` (K,) (module docstring).

    Args:
        keyframes: the VO's :class:`~stvo.vo.keyframe_set.KeyframeSet` (depths, working intrinsics).
        group: (K,) the map (joined segments) of each keyframe; pairs are matched within one.
        loops: the kept verified pairs (``.i``, ``.j``), matched whatever their overlap.
        frames: :class:`BAFrames` at the BA size (None: the keyframes' own images).
        refine_focal: refine the focal length (a calibration that was estimated).
        others: the ordinary frames at the BA size (:class:`stvo.globalopt.register.OtherFrames`):
            registered against the keyframes' points and adjusted with them (step 5); None: the
            keyframes alone.
    Returns:
        :class:`BundleResult`; the inputs unchanged (``record["kept"]`` false) when the BA does not
        lower the reprojection error or there are no tracks.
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
    unchanged = BundleResult(T_wc, s_kf, 1.0, record)

    def done(result):
        record["seconds"] = {k: round(v, 4) for k, v in seconds.items()}
        return result

    sizes = [len(f) for f in feats]
    uv_all = np.concatenate([f.uv for f in feats] + [np.zeros((0, 2))])
    depth_all = np.concatenate([f.depth * s_kf[k] for k, f in enumerate(feats)] + [np.zeros(0)])
    img, node, p_obs = tracks(sizes, matched)
    if len(img) == 0:
        return done(unchanged)
    t = time.perf_counter()
    X, keep = _triangulated(T_cw, img, p_obs, uv_all[node], intr, cfg)
    img, node, p_obs, X = _kept(img, node, p_obs, X, keep)
    seconds["triangulation"] = time.perf_counter() - t
    record.update({"points": int(len(X)), "observations": int(len(img))})
    if len(X) == 0 or np.bincount(img, minlength=K).min() == 0:  # a keyframe no point constrains
        return done(unchanged)

    reg_idx = np.zeros(0, np.int64)  # the ordinary frames in the BA, images K, K + 1, ...
    if others is not None and len(others):
        t = time.perf_counter()
        c_kf, c_kp, c_img, c_uv = follow(frames.images, others, keyframes.frame_index, [f.uv for f in feats])
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        c_node = offsets[c_kf] + c_kp
        seconds["chains"] = time.perf_counter() - t
        t = time.perf_counter()
        point_of = np.full(int(offsets[-1]), -1, np.int64)
        point_of[node] = p_obs
        on = (c_img >= K) & (point_of[c_node] >= 0)  # ordinary frames' observations of the keyframes' points
        T_o, registered, _ = register_frames(sim3.inverse(np.asarray(others.T_wc, np.float64)), X, c_img[on] - K,
                                             point_of[c_node[on]], c_uv[on], intr, size, cfg)
        reg_idx = np.nonzero(registered)[0]
        rank = np.where(registered, np.cumsum(registered) - 1, -1)
        use = (c_img < K) | registered[np.maximum(c_img - K, 0)]
        c_img2 = np.where(c_img < K, c_img, K + rank[np.maximum(c_img - K, 0)])[use]
        seconds["registration"] = time.perf_counter() - t
        t = time.perf_counter()
        keyframes_only = (T_cw, uv_all, depth_all, img, node, p_obs, X)
        T_cw = np.concatenate([T_cw, T_o[reg_idx]])
        uv_all = np.concatenate([uv_all, c_uv[use]])
        depth_all = np.concatenate([depth_all, np.zeros(int(use.sum()))])  # no VO depth: not used for the scales
        img, node, p_obs = tracks(sizes, matched, c_img2, c_node[use])
        X, keep = _triangulated(T_cw, img, p_obs, uv_all[node], intr, cfg)
        img, node, p_obs, X = _kept(img, node, p_obs, X, keep)
        seconds["triangulation"] += time.perf_counter() - t
        if len(X) == 0 or np.bincount(img, minlength=K).min() == 0:  # a keyframe lost its points: without the frames
            (T_cw, uv_all, depth_all, img, node, p_obs, X), reg_idx = keyframes_only, reg_idx[:0]
        record.update({"frames_other": int(len(others)), "frames_registered": int(len(reg_idx)),
                       "chained": int(len(c_img)), "points": int(len(X)), "observations": int(len(img))})
    f_obs, uv, depth = img, uv_all[node], depth_all[node]
    n_img = len(T_cw)
    t = time.perf_counter()
    sq = intr[1] / intr[0]  # observations in a camera with square pixels: u' = cx + (u - cx) fy / fx
    uv_sq = np.column_stack([intr[2] + (uv[:, 0] - intr[2]) * sq, uv[:, 1]])
    intr_sq = np.array([intr[1], intr[1], intr[2], intr[3]])
    T0, X0 = T_cw.copy(), X.copy()
    T1, X1, f1 = pycolmap_ba(T0, X0, f_obs, p_obs, uv_sq, intr_sq, size, refine_focal, cfg)
    e1, z1 = reprojection_px(T1, X1, f_obs, p_obs, uv_sq, np.array([f1, f1, intr[2], intr[3]]))
    inl = np.isfinite(e1) & (z1 > 0) & (e1 <= cfg.ba_max_reprojection_px)
    per_img = np.bincount(f_obs[inl], minlength=n_img)
    inl &= (f_obs < K) | (per_img[f_obs] >= cfg.ba_min_matches)  # an ordinary frame left with few: out
    n_inl = np.bincount(p_obs[inl], minlength=len(X1))
    inl &= n_inl[p_obs] >= 2
    if inl.sum() < len(inl) and np.bincount(f_obs[inl], minlength=n_img)[:K].min() > 0:  # second pass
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
        return unchanged
    # the gauge: the similarity that fits the refined keyframe centres to the input ones
    new_wc = sim3.inverse(T1)
    try:
        s, R, tr = umeyama(new_wc[:K, :3, 3], T_wc[:, :3, 3], with_scale=True)
    except InputError:  # the keyframe centres coincide (a camera turning on the spot): no gauge to fit
        return unchanged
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
    result = BundleResult(out[:K], s_new, f1 / float(intr[1]), record)
    if others is not None:
        in_ba = np.zeros(len(others), bool)
        img_kept = np.bincount(f_obs, minlength=n_img) > 0  # an ordinary frame whose observations all went out
        in_ba[reg_idx] = img_kept[K:]
        other = np.asarray(others.T_wc, np.float64).copy()
        other[reg_idx[img_kept[K:]]] = out[K:][img_kept[K:]]
        result.other_T_wc, result.registered = other, in_ba
        record["frames_registered"] = int(in_ba.sum())
    return result


def _triangulated(T_cw: np.ndarray, f_obs: np.ndarray, p_obs: np.ndarray, uv: np.ndarray, intr, cfg: GlobalOptConfig):
    """``(X (P, 3), keep (M,) bool)``: the tracks triangulated (DLT) from the poses ``T_cw`` and
    filtered as COLMAP's triangulator does (module docstring, step 4): the observations behind the
    camera or beyond ``ba_max_reprojection_px`` out and the point triangulated again from the rest;
    a point kept with at least two observations, all within the bound, seen under at least
    ``ba_min_triangulation_angle_deg``."""
    def within(X):  # (M,) the observations in front of the camera and within the bound
        err, z = reprojection_px(T_cw, X, f_obs, p_obs, uv, intr)
        return np.isfinite(err) & (z > 0) & (err <= cfg.ba_max_reprojection_px) & np.isfinite(X).all(1)[p_obs]

    def two_or_more(keep):  # the kept observations of points that keep at least two
        return keep & (np.bincount(p_obs[keep], minlength=len(X))[p_obs] >= 2)

    X = triangulate(T_cw, f_obs, p_obs, uv, intr)
    keep = two_or_more(within(X))  # the bad observations out, the points triangulated again from the rest
    if keep.any():
        used, p_new = np.unique(p_obs[keep], return_inverse=True)
        X[used] = triangulate(T_cw, f_obs[keep], p_new, uv[keep], intr)
    ok = within(X)
    bad = np.zeros(len(X), bool)  # a point with a kept observation now out of bounds goes
    np.logical_or.at(bad, p_obs[keep], ~ok[keep])
    keep = two_or_more(keep & ~bad[p_obs])
    angle_ok = np.zeros(len(X), bool)
    if keep.any():
        pts, p_new = np.unique(p_obs[keep], return_inverse=True)
        angle_ok[pts] = (_max_angle_deg(sim3.inverse(T_cw), X[pts], f_obs[keep], p_new)
                         >= cfg.ba_min_triangulation_angle_deg)
    return X, keep & angle_ok[p_obs]


def _kept(img, node, p_obs, X, keep):
    """The observations ``keep`` (M,) bool, their points renumbered 0.. in order."""
    used, p_new = np.unique(p_obs[keep], return_inverse=True)
    return img[keep], node[keep], p_new.astype(np.int64), X[used]


def _scaled(T_wc: np.ndarray, s_kf: np.ndarray) -> np.ndarray:
    """Keyframe poses as similarities that map each keyframe's depth units to the world's."""
    return T_wc @ sim3.make(np.tile(np.eye(3), (len(T_wc), 1, 1)), np.zeros((len(T_wc), 3)), s_kf)
