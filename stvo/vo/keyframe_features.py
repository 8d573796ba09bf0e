"""Descriptor matches between keyframes (``sparse.descriptors``): SIFT observations in the point BA.

Why: KLT tracks are chained frame to frame, so each observation inherits the alignment errors
of the steps before it, and the translation-only LK window loses the near field (the road on
KITTI) within a frame or two (docs/vo_sparse.md, "What limits KITTI 06"). COLMAP's SIFT
matches avoid both: every keypoint is located in its own image (a DoG extremum, Lowe 2004) and
matched directly across a wide baseline. This module gives the sparse frontend the same kind of
measurement, at keyframes only:

1. each new keyframe's grey image: SIFT keypoints and descriptors (OpenCV's defaults);
2. matched to each of the ``n_keyframes`` keyframes before it (brute force, L2, Lowe's ratio test
   :data:`RATIO`), newest first; a match is kept when the new keypoint lies within
   ``epipolar_px`` of the epipolar line of its partner under the keyframes' current poses (the new
   keyframe's from PnP), so that only geometrically consistent pairs reach the map;
3. matched keypoints form *descriptor tracks*: a keypoint matched to one that already has a track
   id takes it, otherwise both get a new id. The ids start at :data:`FEATURE_ID_BASE`, above every
   KLT id, so the map (:class:`~stvo.vo.sparse_map.PointMap`), triangulation and BA treat them as
   more points seen by the keyframes; ordinary frames never see them (PnP stays on the KLT tracks),
   and the keyframe criterion counts KLT points only (:func:`is_klt_id`).

Measured (docs/vo_sparse.md, session 15): KITTI 06 five 51-frame clips median ATE 0.049 -> 0.027 m
(COLMAP 0.028), KITTI 07 stride 2 four clips median 0.260 -> 0.323 m (COLMAP 0.41 on clip 0), at
about twice the frontend's CPU (SIFT 15 ms and its matching 5-10 ms per keyframe at 616x184):
off by default, ``--set sparse.descriptors=true`` for accuracy over speed.

Example:
    >>> matcher = KeyframeMatcher(K, n_keyframes=5, epipolar_px=2.0)
    >>> n = matcher.add(grey, new_kf, {kf.frame_index: kf for kf in window})  # adds to new_kf.ids / xy
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stvo.vo.sparse_map import SparseKeyframe

# Descriptor track ids start here, above any KLT id (the tracker counts from 0, one per corner:
# 2^40 is ~10^12 corners, centuries of video at 1000 new corners per frame).
FEATURE_ID_BASE = 1 << 40
# Lowe's ratio test: the best match's distance below this fraction of the second best's (Lowe 2004: 0.8).
RATIO = 0.8
# SIFT descriptor length (OpenCV: 4 x 4 cells x 8 orientations).
DESCRIPTOR_SIZE = 128


def is_klt_id(ids: np.ndarray) -> np.ndarray:
    """(M,) bool: the ids that are KLT tracks (not descriptor tracks)."""
    return np.asarray(ids) < FEATURE_ID_BASE


@dataclass
class _Features:
    """One keyframe's SIFT keypoints: ``xy (N, 2)`` pixels, ``desc (N, 128)`` float32, ``ids (N,)``
    int64 descriptor-track ids (-1: not matched yet)."""

    frame_index: int
    xy: np.ndarray
    desc: np.ndarray
    ids: np.ndarray


def fundamental(T_cw_a: np.ndarray, T_cw_b: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(3, 3) fundamental matrix ``F`` with ``x_b^T F x_a = 0`` for pixels ``x`` (homogeneous) of
    the same point in views ``a`` and ``b`` (world-to-camera poses, ``K = fx fy cx cy``)."""
    T = T_cw_b @ np.linalg.inv(T_cw_a)
    R, t = T[:3, :3], T[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    fx, fy, cx, cy = (float(v) for v in K[:4])
    Ki = np.array([[1.0 / fx, 0.0, -cx / fx], [0.0, 1.0 / fy, -cy / fy], [0.0, 0.0, 1.0]])
    return Ki.T @ tx @ R @ Ki


def epipolar_distance(F: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray) -> np.ndarray:
    """(n,) distance (px) of each ``xy_b (n, 2)`` from the epipolar line ``F x_a`` of its ``xy_a (n, 2)``."""
    line = np.c_[xy_a, np.ones(len(xy_a))] @ F.T  # (n, 3): a x + b y + c = 0 in view b
    num = np.abs(np.einsum("ni,ni->n", line, np.c_[xy_b, np.ones(len(xy_b))]))
    return num / np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-12)


def _add_observations(kf: SparseKeyframe, ids: np.ndarray, xy: np.ndarray) -> None:
    """Merge observations ``ids (n,)`` (not yet in ``kf``) at ``xy (n, 2)`` into the keyframe's sorted arrays."""
    if len(ids) == 0:
        return
    all_ids = np.concatenate([kf.ids, ids])
    all_xy = np.concatenate([kf.xy, xy])
    order = np.argsort(all_ids, kind="stable")
    kf.ids, kf.xy = all_ids[order], all_xy[order]


class KeyframeMatcher:
    """SIFT features of the newest keyframes and their matches (module docstring).

    Args:
        K: (4,) ``fx fy cx cy``.
        n_keyframes: keyframes before each new one that it is matched to (and whose features are
            held: memory is bounded by it).
        epipolar_px: largest distance (px) of a match from its epipolar line.
    """

    def __init__(self, K: np.ndarray, n_keyframes: int, epipolar_px: float):
        self.K = np.asarray(K, np.float64)
        self.n_keyframes = max(int(n_keyframes), 1)
        self.epipolar_px = float(epipolar_px)
        self._sift = cv2.SIFT_create()
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        self._recent: list[_Features] = []
        self._next_id = FEATURE_ID_BASE

    def _detect(self, grey: np.ndarray, frame_index: int) -> _Features:
        kps, desc = self._sift.detectAndCompute(grey, None)
        xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
        if desc is None:
            desc = np.zeros((0, DESCRIPTOR_SIZE), np.float32)
        return _Features(frame_index, xy, desc, np.full(len(xy), -1, np.int64))

    def _ratio_matches(self, new: _Features, old: _Features) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(q, r)`` into ``new`` / ``old`` of the pairs that pass the ratio test."""
        if len(new.desc) < 2 or len(old.desc) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        pairs = self._matcher.knnMatch(new.desc, old.desc, k=2)
        d = np.array([(m[0].distance, m[1].distance) for m in pairs if len(m) == 2]).reshape(-1, 2)
        qr = np.array([(m[0].queryIdx, m[0].trainIdx) for m in pairs if len(m) == 2], np.int64).reshape(-1, 2)
        ok = d[:, 0] < RATIO * d[:, 1]
        return qr[ok, 0], qr[ok, 1]

    def add(self, grey: np.ndarray, kf: SparseKeyframe, keyframes: dict[int, SparseKeyframe]) -> int:
        """Detect features in the new keyframe ``kf`` (its ``grey (H, W)`` uint8 image), match them
        to the held keyframes' and add the matched observations: to ``kf`` and, for tracks that
        start here, to the older keyframe of the pair (``keyframes``: frame index -> live keyframe,
        with current poses). Returns the number of observations added (to ``kf`` and to older keyframes)."""
        new = self._detect(grey, kf.frame_index)
        taken = kf.ids  # the keyframe's ids (sorted): a track is observed once per keyframe
        n_added = 0
        for old in reversed(self._recent):  # newest first: the shortest baseline, the most matches
            okf = keyframes.get(old.frame_index)
            if okf is None:
                continue
            q, r = self._ratio_matches(new, old)
            if len(q) == 0:
                continue
            d = epipolar_distance(fundamental(okf.T_cw, kf.T_cw, self.K), old.xy[r], new.xy[q])
            free = (d < self.epipolar_px) & (new.ids[q] < 0)
            q, r = q[free], r[free]
            _, first = np.unique(r, return_index=True)  # one new keypoint per old one
            q, r = q[np.sort(first)], r[np.sort(first)]
            start = old.ids[r] < 0  # tracks that start with this pair
            fresh = self._next_id + np.arange(int(start.sum()), dtype=np.int64)
            self._next_id += len(fresh)
            old.ids[r[start]] = fresh
            _add_observations(okf, fresh, old.xy[r[start]])
            n_added += len(fresh)
            tid = old.ids[r]
            keep = ~np.isin(tid, taken)
            new.ids[q[keep]] = tid[keep]
            taken = np.union1d(taken, tid[keep])
        matched = new.ids >= 0
        _add_observations(kf, new.ids[matched], new.xy[matched])
        self._recent = (self._recent + [new])[-self.n_keyframes:]
        return n_added + int(matched.sum())
