"""The sparse frontend's map: world points by track id, keyframe observations, triangulation,
the windowed point bundle adjustment and the keyframes' inverse-depth maps.

A track id (from :class:`~stvo.vo.klt.KLTTracker`) names one physical corner for as long as it
is tracked; its world point ``X`` exists once the track has been triangulated from two keyframes
whose rays meet at ``min_triangulation_angle`` or more. Poses are world-to-camera ``T_cw``
(4 x 4, OpenCV camera axes); pixels are at the working resolution.

Example:
    >>> pmap = PointMap()
    >>> n_new = triangulate_newest(window, pmap, K, min_angle_deg=1.0, outlier_px=3.0)
    >>> bundle_adjust(window, pmap, K, n_fixed=2, iterations=8, outlier_px=3.0)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from stvo.geom.point_ba import REL_TOL, RelativePosePrior, point_ba, reprojection
from stvo.geom.projective import FEATURE_DOWNSAMPLE
from stvo.vo.track_refine import triangulate

# A point is dropped when fewer than this many keyframes observe it in a BA (it constrains nothing).
MIN_POINT_KEYFRAMES = 2
# A BA runs only with at least this many points (fewer cannot hold six degrees of freedom per pose).
MIN_BA_POINTS = 10
# A BA whose result would remove more than this fraction of its points as outliers is rejected (poses
# and points kept as they were): with one keyframe held the scale is free, and a solution with the
# scale through zero reprojects as well with every point behind its cameras (measured on a synthetic
# pause: 871 of 874 points). A healthy BA removes a few percent.
MAX_REMOVED_FRACTION = 0.5
# The scale gauge's standard deviation, as a fraction of the held step length: effectively a hard
# constraint (1e-4 of the step at one pixel of cost), soft only so that it fits the prior machinery.
SCALE_GAUGE_SIGMA = 1e-4


@dataclass
class SparseKeyframe:
    """One keyframe of the sparse frontend.

    Attributes:
        frame_index: index of the frame in the tracked stream.
        T_cw: (4, 4) float64 world-to-camera pose.
        ids: (M,) int64 sorted track ids observed in this keyframe.
        xy: (M, 2) float64 their pixel positions.
    """

    frame_index: int
    T_cw: np.ndarray
    ids: np.ndarray
    xy: np.ndarray


def sorted_observations(ids: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(ids (M,), xy (M, 2))`` sorted by id, as int64 / float64."""
    order = np.argsort(ids, kind="stable")
    return np.asarray(ids, np.int64)[order], np.asarray(xy, np.float64)[order]


class PointMap:
    """World points keyed by track id (sorted arrays: look-ups are vectorised ``searchsorted``)."""

    def __init__(self) -> None:
        self.ids = np.zeros(0, np.int64)  # (P,) sorted
        self.X = np.zeros((0, 3), np.float64)  # (P, 3)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def find(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For track ids ``(M,)``: ``(has (M,) bool, index (M,) int64)`` into :attr:`X` (index valid where ``has``)."""
        ids = np.asarray(ids, np.int64)
        if len(self.ids) == 0:
            return np.zeros(len(ids), bool), np.zeros(len(ids), np.int64)
        idx = np.minimum(np.searchsorted(self.ids, ids), len(self.ids) - 1)
        return self.ids[idx] == ids, idx

    def set(self, ids: np.ndarray, X: np.ndarray) -> None:
        """Insert or replace the points ``ids (M,)`` (unique) at ``X (M, 3)``."""
        ids = np.asarray(ids, np.int64)
        X = np.asarray(X, np.float64).reshape(-1, 3)
        has, idx = self.find(ids)
        self.X[idx[has]] = X[has]
        if (~has).any():
            all_ids = np.concatenate([self.ids, ids[~has]])
            all_X = np.concatenate([self.X, X[~has]])
            order = np.argsort(all_ids, kind="stable")
            self.ids, self.X = all_ids[order], all_X[order]

    def remove(self, ids: np.ndarray) -> None:
        """Remove the points ``ids`` (ids not in the map are ignored)."""
        has, idx = self.find(ids)
        if has.any():
            keep = np.ones(len(self.ids), bool)
            keep[idx[has]] = False
            self.ids, self.X = self.ids[keep], self.X[keep]

    def keep_only(self, ids: np.ndarray) -> None:
        """Drop every point whose id is not in ``ids`` (bounds the map to the recent keyframes)."""
        keep = np.isin(self.ids, np.asarray(ids, np.int64))
        self.ids, self.X = self.ids[keep], self.X[keep]


def _observations(kfs: list[SparseKeyframe], select, min_keyframes: int):
    """The observations in ``kfs`` of the tracks ``select(kf) -> (M,) bool`` picks in each keyframe,
    of tracks seen by at least ``min_keyframes`` of them: ``(f (M,), p (M,), uv (M, 2), ids (P,))``
    with ``f`` the keyframe's position in ``kfs`` and ``p`` the track's position in ``ids``."""
    f, i, x = [], [], []
    for j, kf in enumerate(kfs):
        m = select(kf)
        f.append(np.full(int(m.sum()), j, np.int64))
        i.append(kf.ids[m])
        x.append(kf.xy[m])
    f, i, x = np.concatenate(f), np.concatenate(i), np.concatenate(x)
    _, p, cnt = np.unique(i, return_inverse=True, return_counts=True)
    m = cnt[p] >= min_keyframes
    uid, p = np.unique(i[m], return_inverse=True)
    return f[m], p, x[m], uid


def window_observations(kfs: list[SparseKeyframe], pmap: PointMap, min_keyframes: int = MIN_POINT_KEYFRAMES):
    """The observations of mapped points in ``kfs``.

    Returns:
        ``(f (M,), p (M,), uv (M, 2), point_ids (P,), map_index (P,))``: keyframe position in
        ``kfs`` and point position in ``point_ids`` of each observation; only points seen by at least
        ``min_keyframes`` of the keyframes.
    """
    f, p, uv, uid = _observations(kfs, lambda kf: pmap.find(kf.ids)[0], min_keyframes)
    return f, p, uv, uid, pmap.find(uid)[1]


def _max_ray_angle_cos(T_cw: np.ndarray, X: np.ndarray, f: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(P,) cosine of the widest angle between a point's first ray and its other rays."""
    R, t = T_cw[f, :3, :3], T_cw[f, :3, 3]
    centre = -np.einsum("mji,mj->mi", R, t)
    ray = X[p] - centre
    ray /= np.linalg.norm(ray, axis=1, keepdims=True) + 1e-12
    first = np.unique(p, return_index=True)[1]  # the first observation of each point
    cos = np.einsum("mi,mi->m", ray, ray[first[p]])
    out = np.ones(len(first))
    np.minimum.at(out, p, cos)
    return out


def triangulate_newest(kfs: list[SparseKeyframe], pmap: PointMap, K: np.ndarray, min_angle_deg: float,
                       outlier_px: float) -> int:
    """Triangulate the newest keyframe's unmapped tracks from their observations in ``kfs``.

    A point is added when it lies in front of every camera that sees it, reprojects within
    ``outlier_px`` in each, and two of its rays meet at ``min_angle_deg`` or more.
    Returns the number of points added.
    """
    newest = kfs[-1]
    has, _ = pmap.find(newest.ids)
    cand = newest.ids[~has]
    if len(cand) == 0:
        return 0
    f, p, x, uid = _observations(kfs, lambda kf: np.isin(kf.ids, cand, assume_unique=True), MIN_POINT_KEYFRAMES)
    if len(uid) == 0:
        return 0
    T = np.stack([kf.T_cw for kf in kfs])
    X = triangulate(T, K, f, p, x)
    r, Xc = reprojection(T, X, f, p, x, K)
    bad = np.zeros(len(uid), bool)
    np.logical_or.at(bad, p, (Xc[:, 2] <= 0) | (np.linalg.norm(r, axis=1) > outlier_px) | ~np.isfinite(r).all(1))
    good = ~bad & (_max_ray_angle_cos(T, X, f, p) < math.cos(math.radians(min_angle_deg)))
    pmap.set(uid[good], X[good])
    return int(good.sum())


def scale_gauge(T_cw: np.ndarray) -> RelativePosePrior:
    """A prior that holds the step length between ``T_cw[0]`` and ``T_cw[1]`` (rank 1: information
    only along the step, :data:`SCALE_GAUGE_SIGMA` of it); rotation and direction stay free."""
    T_rel = (T_cw[1] @ np.linalg.inv(T_cw[0]))[None]
    step = float(np.linalg.norm(T_rel[0, :3, 3]))
    u = T_rel[0, :3, 3] / max(step, 1e-12)
    info = np.zeros((1, 6, 6))
    info[0, 3:, 3:] = np.outer(u, u) / (SCALE_GAUGE_SIGMA * max(step, 1e-12)) ** 2
    return RelativePosePrior(np.array([[0, 1]]), T_rel, info)


def bundle_adjust(kfs: list[SparseKeyframe], pmap: PointMap, K: np.ndarray, n_fixed: int, iterations: int,
                  outlier_px: float, rel_tol: float = REL_TOL, hold_scale: bool = False) -> dict:
    """Point BA over ``kfs`` (the first ``n_fixed`` held; with ``hold_scale`` the first one and the
    step length to the second, :func:`scale_gauge`) and the points they see; updates the
    keyframes' poses and the map in place, then removes points that reproject worse than
    ``outlier_px`` in any keyframe or fall behind one; a result that would remove more than
    :data:`MAX_REMOVED_FRACTION` of them is not applied. Returns ``{points, observations, rms_px,
    removed, rejected}``."""
    f, p, uv, uid, idx = window_observations(kfs, pmap)
    if len(uid) < MIN_BA_POINTS:
        return {"points": int(len(uid)), "observations": int(len(f)), "rms_px": None, "removed": 0}
    T = np.stack([kf.T_cw for kf in kfs])
    n_fixed = max(1, min(int(n_fixed), len(kfs) - 1))
    prior = None
    if hold_scale:  # gauge: the first keyframe and the step length to the second (7 dof, a similarity)
        n_fixed, prior = 1, scale_gauge(T)
    res = point_ba(T, pmap.X[idx], f, p, uv, K, fixed=range(n_fixed), iterations=iterations, rel_tol=rel_tol,
                   prior=prior)
    r, Xc = reprojection(res.T_cw, res.X, f, p, uv, K)
    bad = np.zeros(len(uid), bool)
    np.logical_or.at(bad, p, (Xc[:, 2] <= 0) | (np.linalg.norm(r, axis=1) > outlier_px) | ~np.isfinite(r).all(1))
    info = {"points": int(len(uid)), "observations": int(len(f)), "rms_px": float(res.rms_px[1]),
            "removed": int(bad.sum()), "rejected": bool(bad.mean() > MAX_REMOVED_FRACTION)}
    if info["rejected"]:  # a degenerate solution (e.g. the scale through zero: every point behind its cameras)
        return info
    for kf, T_new in zip(kfs, res.T_cw):
        kf.T_cw = T_new
    pmap.X[idx] = res.X
    pmap.remove(uid[bad])
    return info


def keyframe_depth(kf: SparseKeyframe, pmap: PointMap, size: tuple[int, int]) -> dict[str, np.ndarray]:
    """The keyframe's inverse depth from the map points it sees, in the keyframe set's layout.

    Each 1/8-resolution cell holding points takes their median inverse depth; empty cells take
    their nearest filled cell's value (a fill, for the range of later stages) and confidence 0.
    Returns ``disps (h, w)``, ``disps_up (H, W)`` (bilinear) and ``confidence (H, W)`` (1 in cells
    with a point, 0 elsewhere), float32; all-zero maps when the keyframe sees no point.
    """
    H, W = size
    f = FEATURE_DOWNSAMPLE
    h, w = H // f, W // f
    has, idx = pmap.find(kf.ids)
    disps = np.zeros((h, w), np.float32)
    cell_ok = np.zeros((h, w), bool)
    if has.any():
        Xc = pmap.X[idx[has]] @ kf.T_cw[:3, :3].T + kf.T_cw[:3, 3]
        xy = kf.xy[has]
        front = Xc[:, 2] > 0
        cx = np.clip((xy[front, 0] // f).astype(np.int64), 0, w - 1)
        cy = np.clip((xy[front, 1] // f).astype(np.int64), 0, h - 1)
        inv = 1.0 / Xc[front, 2]
        if len(inv):
            cell = cy * w + cx
            order = np.lexsort((inv, cell))
            cell, inv = cell[order], inv[order]
            starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
            counts = np.diff(np.r_[starts, len(cell)])
            med = 0.5 * (inv[starts + (counts - 1) // 2] + inv[starts + counts // 2])  # per-cell median
            disps.ravel()[cell[starts]] = med
            cell_ok.ravel()[cell[starts]] = True
    if cell_ok.any() and not cell_ok.all():
        _, labels = cv2.distanceTransformWithLabels((~cell_ok).astype(np.uint8), cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
        src = np.zeros(int(labels.max()) + 1, np.float32)
        src[labels[cell_ok]] = disps[cell_ok]
        disps = src[labels]
    disps_up = cv2.resize(disps, (W, H), interpolation=cv2.INTER_LINEAR)
    conf = cv2.resize(cell_ok.astype(np.float32), (W, H), interpolation=cv2.INTER_NEAREST)
    return {"disps": disps, "disps_up": disps_up.astype(np.float32), "confidence": conf.astype(np.float32)}
