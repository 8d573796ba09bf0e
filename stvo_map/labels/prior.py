"""Sparse depth prior of every frame from corner tracks triangulated with the given poses.

The multi-view stereo (:func:`stvo_map.mvs.refine_keyframe_depths`) takes its depth range, its
ground plane and its view selection from a prior depth (the VO's BA depth in a run). A label
sequence has poses but no BA depth, so the prior is made from the poses: KLT corner tracks
(:func:`stvo.vo.klt.track_frames`, anchored), each triangulated as the least-squares midpoint of
its rays (:func:`stvo.vo.track_refine.triangulate`), kept when every observation reprojects
within :data:`MAX_REPROJ_PX`, lies in front of its camera and the rays meet at
:data:`MIN_TRIANGULATION_DEG` or more. Each frame's prior is the depth of the points it observes,
at their (rounded) pixels; 0 elsewhere. The prior sets ranges and views only: no label comes from it.
"""
from __future__ import annotations

import cv2
import numpy as np

from stvo.geom.pinhole import invert_poses, project
from stvo.vo.klt import KLTTracker
from stvo.vo.track_refine import observations, triangulate

# A tracked corner must be seen in this many frames to be triangulated (two views fix a point; a
# third checks it).
MIN_TRACK_FRAMES = 3
# Longest track kept whole (longer ones are thinned evenly: the midpoint does not need every frame).
MAX_TRACK_OBSERVATIONS = 20
# Reprojection error bound of a kept point, pixels: LK corners with the anchored tracking have a
# median error of 0.27 px against ground-truth poses (stvo.vo.klt), so 2 px keeps good points and
# rejects mistracks.
MAX_REPROJ_PX = 2.0
# Smallest angle between a point's extreme rays: below 1 degree the depth is ill-conditioned
# (a 0.3 px error is more than 10 % of depth at 320 px width); COLMAP's triangulation default
# min_tri_angle is 1.5 degrees.
MIN_TRIANGULATION_DEG = 1.0
# Anchored KLT re-alignment bound, pixels (stvo_map.calib uses the same tracker for self-calibration).
ANCHOR_MAX_SHIFT = 1.0
# Corners: twice the tracker's default density (spacing 1/80 of the larger side: 4 px at 320 px,
# 10 px on a 240x800 KITTI frame; up to 1600 per frame): the prior is interpolated between them.
PRIOR_CORNER_SPACING = 1.0 / 80.0
PRIOR_MAX_CORNERS = 1600


def sparse_prior(images: np.ndarray, T_wc: np.ndarray, intrinsics: np.ndarray) -> tuple[np.ndarray, dict]:
    """Sparse prior depth of every frame (module docstring).

    Args:
        images: ``(N, H, W, 3)`` uint8 BGR.
        T_wc: ``(N, 4, 4)`` camera-to-world.
        intrinsics: ``(4,)`` fx fy cx cy at ``(H, W)``.
    Returns:
        ``(N, H, W)`` float32 depth (0 = no point), and ``{"points": P, "median_points_per_frame": m}``.
    """
    N, H, W = images.shape[:3]
    grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in images]
    tracker = KLTTracker(max_corners=PRIOR_MAX_CORNERS, anchor_max_shift=ANCHOR_MAX_SHIFT, spacing=PRIOR_CORNER_SPACING)
    for g in grey:
        tracker.push(g)
    tracks = tracker.tracks
    f_obs, p_obs, uv = observations(tracks, MIN_TRACK_FRAMES, MAX_TRACK_OBSERVATIONS)
    out = np.zeros((N, H, W), np.float32)
    if len(p_obs) == 0:
        return out, {"points": 0, "median_points_per_frame": 0}
    T_cw = invert_poses(np.asarray(T_wc, np.float64))
    K = np.asarray(intrinsics, np.float64)
    X = triangulate(T_cw, K, f_obs, p_obs, uv)  # (P, 3)
    P = len(X)
    Xc = np.einsum("mij,mj->mi", T_cw[f_obs, :3, :3], X[p_obs]) + T_cw[f_obs, :3, 3]
    u_proj, v_proj, z = project(Xc, K)  # NaN behind the camera
    err = np.hypot(u_proj - uv[:, 0], v_proj - uv[:, 1])
    bad = ~np.isfinite(err) | (z <= 0) | (err > MAX_REPROJ_PX)
    ok_point = np.bincount(p_obs, weights=bad, minlength=P) == 0
    # the widest ray angle of each point, taken against its first observation (the first and last
    # observations of a track are always kept: its baseline)
    ray = X[p_obs] - np.asarray(T_wc, np.float64)[f_obs, :3, 3]  # from the camera centres
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
    order = np.argsort(p_obs, kind="stable")
    first = order[np.searchsorted(p_obs[order], np.arange(P))]  # (P,) first observation of each point
    cosang = np.einsum("mi,mi->m", ray, ray[first[p_obs]])
    min_cos = np.full(P, 1.0)
    np.minimum.at(min_cos, p_obs, cosang)
    ok_point &= min_cos <= np.cos(np.deg2rad(MIN_TRIANGULATION_DEG))
    keep = ok_point[p_obs]
    u = np.round(uv[keep, 0]).astype(np.int64)
    v = np.round(uv[keep, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out[f_obs[keep][inside], v[inside], u[inside]] = z[keep][inside]
    per_frame = np.bincount(f_obs[keep][inside], minlength=N)
    return out, {"points": int(ok_point.sum()), "median_points_per_frame": int(np.median(per_frame))}


def dense_prior(sparse: np.ndarray) -> np.ndarray:
    """Each frame's sparse prior interpolated: inverse depth linear over the Delaunay triangles of
    its points (the BA depth of a run is as smooth: 1/8 resolution), 0 outside their convex hull.

    Args:
        sparse: ``(N, H, W)`` float32 depth, 0 = none.
    Returns:
        ``(N, H, W)`` float32 depth, 0 = none.
    """
    from scipy.interpolate import LinearNDInterpolator
    from scipy.spatial import QhullError

    N, H, W = sparse.shape
    vv, uu = np.mgrid[0:H, 0:W]
    out = np.zeros_like(sparse)
    for i in range(N):
        v, u = np.nonzero(sparse[i] > 0)
        if len(u) < 3:
            continue
        try:
            f = LinearNDInterpolator(np.stack([u, v], 1).astype(np.float64), 1.0 / sparse[i, v, u], fill_value=0.0)
        except QhullError:  # collinear points: no triangle
            continue
        inv = f(uu, vv)
        out[i] = np.where(inv > 0, 1.0 / np.where(inv > 0, inv, 1.0), 0.0)
    return out

