"""Every frame into the global bundle adjustment: the keyframes' keypoints followed through the
frames between them, and each frame registered against the keyframes' points.

The VO measures its keyframes; an ordinary frame is placed by its VO pose relative to the
keyframes around it. A full SfM (COLMAP) registers every image against the points it sees and
adjusts them all. Here, at the BA size and without new features or matching:

1. **Chains** (:func:`chains`): each keyframe's SIFT keypoints are followed frame by frame through
   the ordinary frames after it and into the next keyframe of its segment (the frames before a
   segment's first keyframe: backwards from it) by pyramidal Lucas-Kanade (OpenCV), a point kept
   while tracking back lands within :data:`stvo.vo.klt.MAX_FB_ERROR_PX` of where it came from (Kalal et al.'s
   forward-backward check), and each place aligned again against the keyframe's own patch so that
   the chain does not drift, as the VO's corner tracks are (:mod:`stvo.vo.klt`). Each followed place
   is an observation of the keypoint's track (:func:`stvo.globalopt.bundle.tracks`), so the tracks
   reach every frame, and a keypoint no other keyframe matched still makes a track.
2. **Registration** (:func:`register_frames`): PnP RANSAC (poselib) of each frame's observations
   of the points triangulated from the keyframes (inliers within ``ba_max_reprojection_px``); a
   frame with fewer than ``ba_min_matches`` inliers, or fewer than ``min_inlier_ratio`` of its
   observations, is not registered (it keeps its carried pose and gives the BA nothing).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from stvo.globalopt.config import GlobalOptConfig
from stvo.globalopt.features import parallel_map
from stvo.globalopt.verify import pnp_ransac
# Pyramidal Lucas-Kanade with its forward-backward check, and the anchored re-alignment, are the
# VO's corner tracks' (stvo.vo.klt: OpenCV's default 21x21 window, 3 pyramid levels, 30 iterations
# or 0.01 px; forward-backward within 0.5 px, Kalal et al. ICPR 2010; re-alignment against the
# keyframe's own patch on the base level and one more), here in px at the BA size.
from stvo.vo.klt import ANCHOR_LK_LEVELS, lk_params, track_forward_backward

# A re-aligned place that moves by more than this (px; the VO's anchor_max_shift) has changed
# appearance, and its chain ends.
MAX_ANCHOR_SHIFT_PX = 1.0


@dataclass
class OtherFrames:
    """The ordinary (non-keyframe) frames at the BA size, in stream order.

    Attributes:
        images: (M, H, W) uint8 grey, the size of the keyframes' BA images.
        T_wc: (M, 4, 4) current camera-to-world poses (rigid, the keyframes' world).
        frame_index: (M,) their tracked-stream indices (increasing).
        segment: (M,) their segments (the VO's, cut at lost frames).
        kf_segment: (K,) the keyframes' segments (same numbering).
    """

    images: np.ndarray
    T_wc: np.ndarray
    frame_index: np.ndarray
    segment: np.ndarray
    kf_segment: np.ndarray

    def __len__(self) -> int:
        return len(self.images)


def chains(kf_index: np.ndarray, others: OtherFrames) -> list[tuple[int, list[int], int]]:
    """The chains of :func:`follow` (module docstring, step 1): ``(keyframe k, ordinary frames in the
    order followed, the next keyframe reached at the end or -1)``. ``kf_index`` (K,) the keyframes'
    stream indices (increasing)."""
    kf_index = np.asarray(kf_index, np.int64)
    K = len(kf_index)
    fi, fs, ks = np.asarray(others.frame_index), np.asarray(others.segment), np.asarray(others.kf_segment)
    out = []
    for k in range(K):
        nxt = k + 1 if k + 1 < K and ks[k + 1] == ks[k] else -1
        stop = kf_index[nxt] if nxt >= 0 else np.iinfo(np.int64).max
        after = np.nonzero((fi > kf_index[k]) & (fi < stop) & (fs == ks[k]))[0]
        if len(after) or nxt >= 0:
            out.append((k, after.tolist(), nxt))
        if k == 0 or ks[k - 1] != ks[k]:  # a segment's first keyframe: the frames before it, backwards
            before = np.nonzero((fi < kf_index[k]) & (fs == ks[k]))[0][::-1]
            if len(before):
                out.append((k, before.tolist(), -1))
    return out


def _lk(a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``pts`` (P, 2) of image ``a`` followed into ``b``: ``(uv_b (P, 2) float64, ok (P,) bool)``
    (:func:`stvo.vo.klt.track_forward_backward`: tracked both ways, inside ``b``)."""
    q, ok = track_forward_backward(a, b, np.ascontiguousarray(pts, np.float32))
    return q.astype(np.float64), ok


def _anchor(a: np.ndarray, b: np.ndarray, uv_a: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The keyframe's pixels ``uv_a`` (P, 2) aligned again into ``b`` from their chained places
    ``start`` (P, 2), against the keyframe's own patch (the VO's anchored re-alignment,
    stvo.vo.klt): ``(uv_b (P, 2), ok (P,) bool)``, kept within :data:`MAX_ANCHOR_SHIFT_PX` of the start."""
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, np.ascontiguousarray(uv_a, np.float32).reshape(-1, 1, 2),
                                         np.ascontiguousarray(start, np.float32).reshape(-1, 1, 2),
                                         flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk_params(ANCHOR_LK_LEVELS))
    q = p1.reshape(-1, 2).astype(np.float64)
    ok = (st.reshape(-1) == 1) & (np.linalg.norm(q - start, axis=1) <= MAX_ANCHOR_SHIFT_PX)
    return q, ok


def follow(kf_images: np.ndarray, others: OtherFrames, kf_index: np.ndarray, keypoints: list[np.ndarray]):
    """Every keyframe's keypoints followed along its chains (module docstring, step 1).

    Args:
        kf_images: (K, H, W) uint8 the keyframes at the BA size.
        others: :class:`OtherFrames`.
        kf_index: (K,) the keyframes' stream indices.
        keypoints: K arrays (n_k, 2) of the keyframes' keypoints (BA-size pixels).
    Returns:
        ``(kf (L,), kp (L,), image (L,), uv (L, 2))``: keypoint ``kp`` of keyframe ``kf`` seen at
        ``uv`` in image ``image`` (``K + m`` for ordinary frame m, the keyframe's number for the
        keyframe a chain ends in).
    """
    K = len(kf_images)

    def one(chain):
        k, frames, end = chain
        idx = np.arange(len(keypoints[k]))
        pts = np.asarray(keypoints[k], np.float64)
        prev = kf_images[k]
        got = []
        steps = [(others.images[m], K + m) for m in frames] + ([(kf_images[end], end)] if end >= 0 else [])
        for img, img_id in steps:
            if len(idx) == 0:
                break
            pts, ok = _lk(prev, img, pts)
            idx, pts = idx[ok], pts[ok]
            pts, ok = _anchor(kf_images[k], img, keypoints[k][idx], pts)  # no drift along the chain
            idx, pts = idx[ok], pts[ok]
            got.append((idx, np.full(len(idx), img_id, np.int64), pts))
            prev = img
        if not got:
            return None
        return (np.full(sum(len(g[0]) for g in got), k, np.int64), np.concatenate([g[0] for g in got]),
                np.concatenate([g[1] for g in got]), np.concatenate([g[2] for g in got]))

    res = [r for r in parallel_map(one, chains(kf_index, others)) if r is not None]
    if not res:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    return tuple(np.concatenate([r[n] for r in res]) for n in range(4))


def register_frames(T_cw: np.ndarray, X: np.ndarray, img: np.ndarray, p_obs: np.ndarray, uv: np.ndarray,
                    intr: np.ndarray, size: tuple[int, int], cfg: GlobalOptConfig):
    """PnP RANSAC of each ordinary frame against the points it sees (module docstring, step 2).

    Args:
        T_cw: (M, 4, 4) the frames' current world-to-camera poses.
        X: (P, 3) points; ``img`` (Q,) frame (0..M-1), ``p_obs`` (Q,) point and ``uv`` (Q, 2) pixel
            (BA size) of each observation.
        intr: (4,) ``fx fy cx cy``; ``size`` ``(H, W)``.
    Returns:
        ``(T_cw (M, 4, 4): the PnP poses, the given ones where not registered; registered (M,) bool;
        inlier (Q,) bool)``.
    """
    pnp_cfg = replace(cfg, pnp_px=cfg.ba_max_reprojection_px)
    M = len(T_cw)
    rows_of = [np.nonzero(img == m)[0] for m in range(M)]

    def one(m):
        rows = rows_of[m]
        if len(rows) < cfg.ba_min_matches:
            return None
        R, t, inl = pnp_ransac(uv[rows], X[p_obs[rows]], intr, size, pnp_cfg)
        n = int(inl.sum())
        if n < cfg.ba_min_matches or n < cfg.min_inlier_ratio * len(rows):
            return None
        return R, t, rows[inl]

    T_out = np.asarray(T_cw, np.float64).copy()
    registered = np.zeros(M, bool)
    inlier = np.zeros(len(img), bool)
    for m, r in enumerate(parallel_map(one, list(range(M)))):
        if r is None:
            continue
        T_out[m, :3, :3], T_out[m, :3, 3] = r[0], r[1]
        registered[m] = True
        inlier[r[2]] = True
    return T_out, registered, inlier
