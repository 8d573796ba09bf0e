"""SIFT matches between keyframes (stvo.vo.keyframe_features): the epipolar geometry against an
analytic case, and the matches on the generator's sequence against its ground-truth depth and poses."""
from __future__ import annotations

import numpy as np

from stvo.geom.pinhole import invert_poses
from stvo.vo.keyframe_features import (FEATURE_ID_BASE, KeyframeMatcher, epipolar_distance, fundamental,
                                       is_klt_id)
from stvo.vo.sparse_map import SparseKeyframe
from stvo.vo.sparse_odometry import normalise_grey
from tests.vo.conftest import synthetic

# Measured (2026-12-24, forward sequence 240x320, keyframes 0, 4, 8, 12 at their true poses):
# matched observations transferred through the true depth land with a median error of 0.183 px,
# 95.9 % within 1 px; with the second of two keyframes rotated by 3 degrees, 42 observations pass
# the epipolar gate against 342 at the true pose. Bounds: measured x 1.5 (the median, the share
# beyond 1 px, the wrong pose's ratio).
MAX_MEDIAN_TRANSFER_PX = 0.28
MIN_SHARE_WITHIN_1PX = 0.93
MAX_WRONG_POSE_RATIO = 0.18


def _pose(angle_deg, t):
    a = np.deg2rad(angle_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = t
    return T


def _project(T_cw, X, K):
    Xc = X @ T_cw[:3, :3].T + T_cw[:3, 3]
    return np.stack([K[0] * Xc[:, 0] / Xc[:, 2] + K[2], K[1] * Xc[:, 1] / Xc[:, 2] + K[3]], 1)


def test_fundamental_and_epipolar_distance_are_exact():
    K = np.array([300.0, 310.0, 160.0, 120.0])
    Ta, Tb = _pose(0.0, [0, 0, 0]), _pose(4.0, [0.3, -0.05, 0.1])
    X = np.random.default_rng(0).uniform([-2, -1, 3], [2, 1, 8], (50, 3))
    xa, xb = _project(Ta, X, K), _project(Tb, X, K)
    F = fundamental(Ta, Tb, K)
    assert np.abs(epipolar_distance(F, xa, xb)).max() < 1e-9
    # a point moved off its epipolar line by d along the line's normal is d away from it
    line = np.c_[xa, np.ones(len(xa))] @ F.T
    n = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    assert np.allclose(epipolar_distance(F, xa, xb + 1.5 * n), 1.5, atol=1e-9)


def _keyframes(seq, frames, T_cw=None):
    T_cw = invert_poses(seq.T_wc) if T_cw is None else T_cw
    return [SparseKeyframe(int(k), T_cw[k].copy(), np.zeros(0, np.int64), np.zeros((0, 2))) for k in frames]


def test_matches_agree_with_the_true_depth_and_poses():
    seq = synthetic("forward", frames=13)
    K = np.asarray(seq.intrinsics, np.float64)
    frames = [0, 4, 8, 12]
    kfs = _keyframes(seq, frames)
    matcher = KeyframeMatcher(K, n_keyframes=2, epipolar_px=2.0)
    by_frame = {kf.frame_index: kf for kf in kfs}
    added = [matcher.add(normalise_grey(seq.images[kf.frame_index]), kf, by_frame) for kf in kfs]
    assert added[0] == 0 and min(added[1:]) > 100
    T_cw = invert_poses(seq.T_wc)
    errors, lengths = [], {}
    for kf in kfs:  # ids sorted and unique, all descriptor ids
        assert np.all(np.diff(kf.ids) > 0) and not is_klt_id(kf.ids).any() and kf.ids.min() >= FEATURE_ID_BASE
        for i in kf.ids:
            lengths[i] = lengths.get(i, 0) + 1
    for a, b in [(0, 1), (1, 2), (2, 3), (0, 2), (1, 3)]:
        ka, kb = kfs[a], kfs[b]
        common, ia, ib = np.intersect1d(ka.ids, kb.ids, return_indices=True)
        if b - a == 2:  # each keyframe is matched to the 2 before it
            assert len(common) > 20
        # observation in a, lifted with the true depth, projected into b
        xy = ka.xy[ia]
        z = seq.depths[ka.frame_index][np.clip(np.round(xy[:, 1]).astype(int), 0, 239),
                                       np.clip(np.round(xy[:, 0]).astype(int), 0, 319)]
        Xc = np.stack([(xy[:, 0] - K[2]) / K[0] * z, (xy[:, 1] - K[3]) / K[1] * z, z], 1)
        X = (Xc - T_cw[ka.frame_index][:3, 3]) @ T_cw[ka.frame_index][:3, :3]
        errors.append(np.linalg.norm(_project(T_cw[kb.frame_index], X, K) - kb.xy[ib], axis=1))
    e = np.concatenate(errors)
    print(f"transfer error: median {np.median(e):.3f} px, within 1 px {np.mean(e < 1):.3f}, n {len(e)}")
    assert np.median(e) < MAX_MEDIAN_TRANSFER_PX and np.mean(e < 1.0) > MIN_SHARE_WITHIN_1PX
    assert max(lengths.values()) >= 3  # tracks continue through keyframes


def test_the_epipolar_gate_rejects_matches_under_a_wrong_pose():
    seq = synthetic("forward", frames=13)
    K = np.asarray(seq.intrinsics, np.float64)
    T_cw = invert_poses(seq.T_wc)
    counts = []
    for wrong in (False, True):
        T = T_cw.copy()
        if wrong:  # the second keyframe rotated by 3 degrees about the optical axis's normal
            T[8] = _pose(3.0, [0, 0, 0]) @ T[8]
        kfs = _keyframes(seq, [0, 8], T)
        m = KeyframeMatcher(K, n_keyframes=1, epipolar_px=2.0)
        by_frame = {kf.frame_index: kf for kf in kfs}
        counts.append(sum(m.add(normalise_grey(seq.images[kf.frame_index]), kf, by_frame) for kf in kfs))
    print(f"matched observations: true pose {counts[0]}, wrong pose {counts[1]}")
    assert counts[0] > 200 and counts[1] < MAX_WRONG_POSE_RATIO * counts[0]
