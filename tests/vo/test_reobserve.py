"""Search by projection (stvo.vo.sparse.reobserve): lost map points found again where the pose predicts
them, at the true position (not the prediction), and rejected where the image does not match."""
from __future__ import annotations

import cv2
import numpy as np

from stvo.vo.sparse.reobserve import align_at_prediction, extend_backward, predict, reobserve_forward
from stvo.vo.sparse.point_map import PointMap, SparseKeyframe

W, H = 320, 240
MARGIN = 60
K = np.array([200.0, 200.0, 160.0, 120.0])
DEPTH = 5.0  # a textured fronto-parallel plane at z = 5 m: a sideways step shifts its image exactly


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (H + 2 * MARGIN, W + 2 * MARGIN)).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


def _view(base: np.ndarray, x_m: float) -> np.ndarray:
    """The plane seen from camera centre (x_m, 0, 0): the image content moves left by fx x / z."""
    dx = K[0] * x_m / DEPTH
    M = np.array([[1.0, 0.0, -(MARGIN + dx)], [0.0, 1.0, -MARGIN]])
    return np.clip(cv2.warpAffine(base, M, (W, H), flags=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def _T_cw(x_m: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = -x_m
    return T


def _scene(n: int = 200, seed: int = 1):
    """Points on the plane seen by a camera at x = 0: their ids, world positions, pixels there."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([20, 20], [W - 20, H - 20], (n, 2))
    X = np.c_[(uv[:, 0] - K[2]) / K[0] * DEPTH, (uv[:, 1] - K[3]) / K[1] * DEPTH, np.full(n, DEPTH)]
    return np.arange(n, dtype=np.int64) * 3 + 7, X, uv


def test_alignment_finds_the_true_position_not_the_prediction():
    base = _texture()
    src, dst = _view(base, 0.0), _view(base, 0.1)  # content moves 4 px left
    _, _, uv = _scene()
    truth = uv - [4.0, 0.0]
    rng = np.random.default_rng(2)
    off = rng.normal(size=(len(uv), 2))
    pred = truth + 1.5 * off / np.linalg.norm(off, axis=1, keepdims=True)  # 1.5 px off, any direction
    xy, ok = align_at_prediction(src, uv, dst, pred, gate_px=3.0)
    err = np.linalg.norm(xy[ok] - truth[ok], axis=1)
    assert ok.mean() > 0.95 and np.median(err) < 0.02 and err.max() < 0.1
    # a prediction further than the gate is refused even where LK would reach the true position
    _, ok_far = align_at_prediction(src, uv, dst, truth + [4.5, 0.0], gate_px=3.0)
    assert not ok_far.any()
    # where the target shows something else (an occluder), the backward check fails
    occluded = dst.copy()
    occluded[:, W // 2:] = _view(_texture(seed=5), 0.0)[:, W // 2:]
    xy_o, ok_o = align_at_prediction(src, uv, occluded, pred, gate_px=3.0)
    right = truth[:, 0] > W // 2 + 15
    assert right.sum() > 50 and ok_o[right].mean() < 0.1 and ok_o[~right & (truth[:, 0] < W // 2 - 15)].mean() > 0.9


def test_forward_search_adds_the_lost_points_at_their_true_positions():
    base = _texture()
    ids, X, uv = _scene()
    pmap = PointMap()
    pmap.set(ids, X)
    kf_a = SparseKeyframe(0, _T_cw(0.0), ids.copy(), uv.copy())
    # the new keyframe: its tracks kept every second point; its pose is 0.02 m off (0.8 px)
    x_b = 0.5  # 20 px of motion: a step LK's base level could not bridge without the prediction
    kept = np.arange(len(ids)) % 2 == 0
    truth_b = uv - [K[0] * x_b / DEPTH, 0.0]
    kf_b = SparseKeyframe(1, _T_cw(x_b + 0.02), ids[kept].copy(), truth_b[kept].copy())
    greys = {0: _view(base, 0.0), 1: _view(base, x_b)}
    found, found_xy = reobserve_forward(kf_b, [kf_a], pmap, greys, K, (W, H), gate_px=3.0)
    n = len(found)
    assert np.array_equal(kf_b.xy[np.searchsorted(kf_b.ids, found)], found_xy)
    lost = ~kept & (truth_b[:, 0] > 12)  # the lost points still in view
    assert n == int(np.isin(kf_b.ids, ids[lost]).sum()) and n > 0.9 * lost.sum()
    assert np.all(np.diff(kf_b.ids) > 0) and len(kf_b.ids) == len(kf_b.xy)
    pos = np.searchsorted(ids, kf_b.ids)
    err = np.linalg.norm(kf_b.xy - truth_b[pos], axis=1)
    assert np.median(err) < 0.02 and err.max() < 0.1
    # the prediction was 0.8 px off: the positions are the image's, not the projection's
    pred, _ = predict(X[pos], kf_b.T_cw, K)
    assert np.median(np.linalg.norm(pred - truth_b[pos], axis=1)) > 0.7


def test_backward_extension_walks_back_through_the_window():
    base = _texture()
    ids, X, uv = _scene(seed=4)
    steps = [0.0, 0.1, 0.2, 0.3]
    truths = [uv - [K[0] * x / DEPTH, 0.0] for x in steps]
    pmap = PointMap()
    pmap.set(ids, X)
    # the points were triangulated at the newest keyframe: the older ones do not observe them
    other = np.array([1, 2], np.int64)  # some unrelated track the old keyframes see
    kfs = [SparseKeyframe(j, _T_cw(x), other.copy(), np.array([[50.0, 50.0], [60.0, 60.0]])) for j, x in enumerate(steps[:-1])]
    kfs.append(SparseKeyframe(3, _T_cw(steps[-1]), ids.copy(), truths[-1].copy()))
    greys = {j: _view(base, x) for j, x in enumerate(steps)}
    del greys[0]  # the oldest keyframe's image is gone: the walk stops before it
    added = extend_backward(kfs, pmap, ids, greys, K, (W, H), gate_px=3.0)
    assert added == sum(len(k.ids) - 2 for k in kfs[:-1])
    assert len(kfs[0].ids) == 2  # no image, no search
    for j in (1, 2):
        kf = kfs[j]
        m = np.isin(kf.ids, ids)
        assert m.sum() > 0.9 * len(ids)
        err = np.linalg.norm(kf.xy[m] - truths[j][np.searchsorted(ids, kf.ids[m])], axis=1)
        assert np.median(err) < 0.02 and err.max() < 0.1
        assert np.isin(other, kf.ids).all()
