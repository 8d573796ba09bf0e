"""Search by projection: map points the corner tracks lost, found again in the window's keyframes.

A KLT track ends for good the first time its forward-backward check fails (a blur, a passing
occlusion, a frame where the patch deformed too much), and a track that starts after a keyframe
is absent from it, though its point was in view. On KITTI 06 half the tracks end after one frame
and the points of the window BA are seen by 3.5 keyframes on average (docs/experiments.md), which
constrains the slow scale drift weakly. ORB-SLAM (Mur-Artal et al. 2015) re-finds map points in
each new keyframe by projecting them with the tracked pose and matching descriptors near the
projection ("search by projection"); here the match is a Lucas-Kanade alignment started at the
projection. Two directions:

* **forward** (:func:`reobserve_forward`): when a keyframe is made, every map point that the
  window's keyframes see but the new keyframe's tracks do not is projected into it with its PnP
  pose and aligned there from the newest keyframe that saw it;
* **backward** (:func:`extend_backward`): the points triangulated at the new keyframe are
  searched for in the window's earlier keyframes, one keyframe back at a time (each step aligned
  from the observation found in the step before), as long as they are found.

An alignment (:func:`align_at_prediction`) is accepted when LK converges at the base level (the
pose predicts the position within a few pixels; a pyramid lets LK leave for a similar patch
further away, measured: docs/experiments.md), the backward alignment returns within the tracker's
forward-backward bound (:data:`stvo.vo.klt.MAX_FB_ERROR_PX`) and the result lies within
``gate_px`` of the projection (the BA's outlier gate: an observation further away would be
removed as an outlier anyway).

Example:
    >>> n_fwd = reobserve_forward(new_kf, window[:-1], pmap, greys, K, (W, H), gate_px=3.0)
    >>> n_back = extend_backward(window, pmap, new_point_ids, greys, K, (W, H), gate_px=3.0)
"""
from __future__ import annotations

import cv2
import numpy as np

from stvo.geom.pinhole import project, transform_points
from stvo.vo.klt import LK_EPS, LK_ITERATIONS, LK_WINDOW, MAX_FB_ERROR_PX
from stvo.vo.sparse.point_map import PointMap, SparseKeyframe, sorted_observations

# A prediction must leave LK's whole window inside the image: half a window from every edge.
EDGE_PX = LK_WINDOW // 2


def predict(X: np.ndarray, T_cw: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points ``X (n, 3)`` seen from ``T_cw (4, 4)`` with ``K = fx fy cx cy``: pixel positions
    ``(n, 2)`` (NaN behind the camera) and depths ``(n,)``."""
    u, v, z = project(transform_points(T_cw, X), K)
    return np.stack([u, v], 1), z


def in_view(uv: np.ndarray, z: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(n,) bool: in front of the camera and at least :data:`EDGE_PX` inside the ``(W, H)`` image."""
    W, H = size
    with np.errstate(invalid="ignore"):  # NaN positions (behind the camera) compare False
        return ((z > 0) & (uv[:, 0] >= EDGE_PX) & (uv[:, 0] <= W - 1 - EDGE_PX)
                & (uv[:, 1] >= EDGE_PX) & (uv[:, 1] <= H - 1 - EDGE_PX))


def align_at_prediction(src: np.ndarray, src_xy: np.ndarray, dst: np.ndarray, pred_xy: np.ndarray,
                        gate_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Points seen at ``src_xy (n, 2)`` in the grey image ``src``, aligned in ``dst`` by LK started
    at their predicted positions ``pred_xy (n, 2)`` (module docstring): ``(xy (n, 2), ok (n,))``."""
    n = len(src_xy)
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    lk = dict(winSize=(LK_WINDOW, LK_WINDOW), maxLevel=0, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, LK_ITERATIONS, LK_EPS))
    p0 = np.ascontiguousarray(src_xy, np.float32).reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(src, dst, p0, np.ascontiguousarray(pred_xy, np.float32).reshape(-1, 1, 2), **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(dst, src, p1, p0.copy(), **lk)
    xy = p1.reshape(-1, 2).astype(np.float64)
    ok = (st.ravel() == 1) & (st2.ravel() == 1)
    ok &= np.linalg.norm(back.reshape(-1, 2) - src_xy, axis=1) < MAX_FB_ERROR_PX
    ok &= np.linalg.norm(xy - pred_xy, axis=1) < gate_px
    return xy, ok


def _add(kf: SparseKeyframe, ids: np.ndarray, xy: np.ndarray) -> None:
    """Append observations of tracks ``kf`` does not see yet, keeping its ids sorted."""
    if len(ids):
        kf.ids, kf.xy = sorted_observations(np.concatenate([kf.ids, ids]), np.concatenate([kf.xy, xy]))


def _observed_at(kfs: list[SparseKeyframe], ids: np.ndarray, newest: bool) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``ids``: the position in ``kfs`` of the newest (or oldest) keyframe observing it
    (-1: none) and its ``(n, 2)`` position there."""
    where = np.full(len(ids), -1, np.int64)
    xy = np.zeros((len(ids), 2))
    order = range(len(kfs)) if newest else range(len(kfs) - 1, -1, -1)
    for j in order:  # later assignments win
        _, hit, pos = np.intersect1d(ids, kfs[j].ids, assume_unique=True, return_indices=True)
        where[hit] = j
        xy[hit] = kfs[j].xy[pos]
    return where, xy


def reobserve_forward(kf: SparseKeyframe, window: list[SparseKeyframe], pmap: PointMap, greys: dict,
                      K: np.ndarray, size: tuple[int, int], gate_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Add to the new keyframe ``kf`` (posed) the map points ``window`` (the keyframes before it)
    sees and its tracks lost (module docstring). ``greys``: frame index -> (H, W) uint8 grey image
    of ``kf`` and of the window's keyframes. Returns the observations added: ``(ids (n,), xy (n, 2))``."""
    seen = np.unique(np.concatenate([k.ids for k in window])) if window else np.zeros(0, np.int64)
    has, idx = pmap.find(seen)
    lost = has & ~np.isin(seen, kf.ids, assume_unique=True)  # mapped, not tracked into kf
    cand = seen[lost]
    if len(cand) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    uv, z = predict(pmap.X[idx[lost]], kf.T_cw, K)
    vis = in_view(uv, z, size)
    cand, uv = cand[vis], uv[vis]
    src, src_xy = _observed_at(window, cand, newest=True)
    found_ids, found_xy = [], []
    for j in np.unique(src[src >= 0]):
        m = np.nonzero(src == j)[0]
        xy, ok = align_at_prediction(greys[window[j].frame_index], src_xy[m], greys[kf.frame_index], uv[m], gate_px)
        found_ids.append(cand[m[ok]])
        found_xy.append(xy[ok])
    if not found_ids:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    ids, xy = np.concatenate(found_ids), np.concatenate(found_xy)
    _add(kf, ids, xy)
    return ids, xy


def extend_backward(window: list[SparseKeyframe], pmap: PointMap, new_ids: np.ndarray, greys: dict,
                    K: np.ndarray, size: tuple[int, int], gate_px: float) -> int:
    """Search the points ``new_ids`` (just triangulated) in the keyframes of ``window`` before the
    oldest one that observes each, stepping back while they are found (module docstring).
    Returns the number of observations added."""
    ids = np.asarray(new_ids, np.int64)
    if len(ids) == 0:
        return 0
    X = pmap.X[pmap.find(ids)[1]]
    at, xy = _observed_at(window, ids, newest=False)
    active = at > 0
    added = 0
    while active.any():
        for j in np.unique(at[active]):  # from keyframe j one step back to j - 1
            m = np.nonzero(active & (at == j))[0]
            tgt = window[j - 1]
            uv, z = predict(X[m], tgt.T_cw, K)
            vis = in_view(uv, z, size)
            ok = np.zeros(len(m), bool)
            found = uv.copy()
            if vis.any() and tgt.frame_index in greys:
                v = np.nonzero(vis)[0]
                found[v], ok[v] = align_at_prediction(greys[window[j].frame_index], xy[m[v]], greys[tgt.frame_index],
                                                      uv[v], gate_px)
            _add(tgt, ids[m[ok]], found[ok])
            added += int(ok.sum())
            at[m[ok]] = j - 1
            xy[m[ok]] = found[ok]
            active[m] = ok & (j - 1 > 0)
    return added
