"""Every frame in the global BA (stvo.globalopt.register, bundle.tracks, stage.stream_source_index):
the chains through the ordinary frames, the tracks' rules against a brute-force union-find, the
followed keypoints against the rendered geometry, and the BA over keyframes and frames on
rendered images with a VO-like drift."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from stvo.geom.pinhole import project
from stvo.globalopt import GlobalOptConfig, sim3
from stvo.globalopt.bundle import BAFrames, global_bundle_adjust, tracks
from stvo.globalopt.features import extract
from stvo.globalopt.register import OtherFrames, chains, follow
from stvo.globalopt.segments import UnionFind
from stvo.globalopt.stage import ba_frame_selection, carry_frames, stream_source_index
from stvo.geom.projective import scale_intrinsics
from tests.globalopt.conftest import ate, drifted, keyframe_set, render
from tests.globalopt.test_bundle import strafe_poses

N_FRAMES = 13
KF_EVERY = 3  # keyframes 0, 3, 6, 9, 12
# VO-like drift per frame (degrees of yaw, log-scale): a third of test_bundle's per keyframe step
DRIFT_YAW_DEG = 1.0 / 3
DRIFT_LOG_SCALE = 0.01


def test_chains_follow_each_segment_to_its_next_keyframe():
    """Keyframes at frames 0, 3, 7 with a lost frame at 5 (segments 0-4 and 5-9): keyframe 0's chain
    runs through 1, 2 into keyframe 1; keyframe 1's through 4 and stops at the cut; keyframe 2 (the
    first of its segment) goes forward through 8, 9 and backwards through 6, 5."""
    kf = np.array([0, 3, 7])
    cuts = np.array([5])
    idx = np.setdiff1d(np.arange(10), kf)
    o = OtherFrames(np.zeros((len(idx), 1, 1), np.uint8), np.tile(np.eye(4), (len(idx), 1, 1)), idx,
                    np.searchsorted(cuts, idx, side="right"), np.searchsorted(cuts, kf, side="right"))
    got = [(k, idx[m].tolist(), end) for k, m, end in chains(kf, o)]
    assert got == [(0, [1, 2], 1), (1, [4], -1), (2, [8, 9], -1), (2, [6, 5], -1)]


def _tracks_by_union_find(sizes, pairs, c_img, c_of):
    """The rules of bundle.tracks written out with a union-find over every node, one track at a time."""
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    n_kp = int(offsets[-1])
    uf = UnionFind(n_kp + len(c_img))
    used = set()
    for i, j, m in pairs:
        for a, b in m:
            uf.union(int(offsets[i] + a), int(offsets[j] + b))
            used |= {int(offsets[i] + a), int(offsets[j] + b)}
    for n, of in enumerate(c_of):
        uf.union(int(of), n_kp + n)
        used |= {int(of), n_kp + n}
    groups: dict[int, list[int]] = {}
    for n in sorted(used):
        groups.setdefault(uf.find(n), []).append(n)
    out = set()
    for members in groups.values():
        img = {n: (int(np.searchsorted(offsets, n, side="right") - 1) if n < n_kp else int(c_img[n - n_kp]))
               for n in members}
        kp_imgs = [img[n] for n in members if n < n_kp]
        if len(kp_imgs) != len(set(kp_imgs)):
            continue
        keep = [n for n in members if n < n_kp
                or (img[n] not in kp_imgs and sum(img[o] == img[n] for o in members if o >= n_kp) == 1)]
        if len(keep) >= 2:
            out.add(frozenset((img[n], n) for n in keep))
    return out


def test_tracks_equal_a_union_find_over_every_node():
    """Random matches among 5 keyframes and chained observations into 4 more images: the same
    tracks (as sets of (image, node)) as a union-find applying the rules one track at a time;
    the points numbered 0.. and every track seen at most once per image."""
    rng = np.random.default_rng(3)
    sizes = [40, 35, 50, 30, 45]
    pairs = []
    for i in range(5):
        for j in range(i + 1, 5):
            n = int(rng.integers(5, 25))
            pairs.append((i, j, np.column_stack([rng.integers(0, sizes[i], n), rng.integers(0, sizes[j], n)])))
    L = 120
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    c_of = rng.integers(0, offsets[-1], L)
    c_img = np.where(rng.random(L) < 0.3, rng.integers(0, 5, L), 5 + rng.integers(0, 4, L))
    img, node, p_obs = tracks(sizes, pairs, c_img, c_of)
    got = {frozenset((int(i), int(n)) for i, n in zip(img[p_obs == p], node[p_obs == p])) for p in range(p_obs.max() + 1)}
    assert got == _tracks_by_union_find(sizes, pairs, c_img, c_of)
    assert set(np.unique(p_obs)) == set(range(p_obs.max() + 1))
    assert len(np.unique(p_obs * 100 + img)) == len(img)
    assert any(n >= offsets[-1] for n in node) and len(got) > 10


def test_ba_frame_selection_spaces_frames_evenly_in_each_span():
    """Keyframes 0, 8, 10 of 16 frames, a lost frame at 12: the span 1-7 gives 2 of its 7 frames
    at a third and two thirds (3, 5), the span 9 its one frame, the span after keyframe 10 is cut
    at 12 into 11 and 12-15 (13, 14); none with 0 per span."""
    got = ba_frame_selection(np.array([0, 8, 10]), 16, np.array([12]), 2)
    assert got.tolist() == [3, 5, 9, 11, 13, 14]
    assert len(ba_frame_selection(np.array([0, 8, 10]), 16, np.array([12]), 0)) == 0
    assert ba_frame_selection(np.array([0, 8]), 9, np.zeros(0, np.int64), 100).tolist() == list(range(1, 8))


def test_stream_source_index_from_start_and_stride():
    """Keyframes of a run with --start 4 --stride 2 give every frame's raw number; a shuffled
    order (``--order retrieval``) or a single keyframe gives none."""
    f = np.array([0, 3, 7, 9])
    assert stream_source_index(f, 4 + 2 * f, 11).tolist() == (4 + 2 * np.arange(11)).tolist()
    assert stream_source_index(f, np.array([8, 2, 30, 5]), 11) is None
    assert stream_source_index(f[:1], f[:1], 11) is None


@pytest.fixture(scope="module")
def sequence():
    """13 rendered frames, keyframes every third at half the rendered size (the VO's working size,
    true depths in the drifted units), the BA at the rendered size, the drifted VO poses of every frame."""
    T = strafe_poses(N_FRAMES)
    images, depths, K, _ = render(T, seed=0)
    H, W = depths.shape[1:]
    Td, lam = drifted(T, np.radians(DRIFT_YAW_DEG), DRIFT_LOG_SCALE)
    kfi = np.arange(0, N_FRAMES, KF_EVERY)
    small = np.stack([cv2.resize(images[k], (W // 2, H // 2), interpolation=cv2.INTER_AREA) for k in kfi])
    K_small = np.asarray(scale_intrinsics(K, 0.5, 0.5), np.float64)
    kf = replace(keyframe_set(small, depths[kfi][:, ::2, ::2], K_small, Td[kfi], lam[kfi]), frame_index=kfi,
                 source_index=kfi)
    grey = np.stack([cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in images])
    return T, Td, kf, grey, depths, np.asarray(K, np.float64)


def _others(kf, grey, T_wc):
    idx = np.setdiff1d(np.arange(len(grey)), kf.frame_index)
    return idx, OtherFrames(grey[idx], T_wc[idx], idx, np.zeros(len(idx), np.int64), np.zeros(len(kf), np.int64))


def test_followed_keypoints_land_on_the_true_projections(sequence):
    """Keyframe SIFT keypoints followed through the rendered frames: where the true depth is smooth
    around them, they land where the point projects through the true poses (median under 0.3 px, 80 % under 1 px; the rendered
    textures alias at this size), in every ordinary
    frame and in the next keyframe."""
    T, _, kf, grey, depths, K = sequence
    kfi = kf.frame_index
    idx, o = _others(kf, grey, T)
    kps = [extract(grey[k], np.zeros((1, 1)), np.zeros((1, 1)), 2000, 0.0, 0.02).uv for k in kfi]
    c_kf, c_kp, c_img, c_uv = follow(grey[kfi], o, kfi, kps)
    frame = np.where(c_img >= len(kfi), idx[np.maximum(c_img - len(kfi), 0)], kfi[np.minimum(c_img, len(kfi) - 1)])
    assert set(frame.tolist()) == set(range(1, N_FRAMES))
    uv0 = np.stack([kps[k][i] for k, i in zip(c_kf, c_kp)])
    src = kfi[c_kf]
    r, c = np.rint(uv0[:, 1]).astype(int), np.rint(uv0[:, 0]).astype(int)
    z = depths[src, r, c]
    # the true place is known where the depth is smooth around the keypoint (not on an occluding edge)
    H, W = depths.shape[1:]
    win = np.stack([depths[src, np.clip(r + dr, 0, H - 1), np.clip(c + dc, 0, W - 1)]
                    for dr in (-2, 0, 2) for dc in (-2, 0, 2)])
    z = np.where(win.max(0) - win.min(0) < 0.01 * z, z, 0.0)
    Xc = np.column_stack([(uv0[:, 0] - K[2]) / K[0] * z, (uv0[:, 1] - K[3]) / K[1] * z, z])
    Xw = np.einsum("nij,nj->ni", T[src, :3, :3], Xc) + T[src, :3, 3]
    T_cw = sim3.inverse(T)
    u, v, _ = project(np.einsum("nij,nj->ni", T_cw[frame, :3, :3], Xw) + T_cw[frame, :3, 3], K)
    err = np.hypot(u - c_uv[:, 0], v - c_uv[:, 1])
    err = err[np.isfinite(err) & (z > 0)]
    assert len(err) > 1000
    motion = np.hypot(*(c_uv - uv0).T)[np.isfinite(np.hypot(u - c_uv[:, 0], v - c_uv[:, 1])) & (z > 0)]
    assert np.median(err) < 0.3 and np.mean(err < 1.0) > 0.8, (np.median(err), np.mean(err < 1.0))
    assert np.median(motion) > 30 * np.median(err)  # the points moved: the places are the tracking's


def test_ba_over_every_frame_poses_the_ordinary_frames(sequence):
    """The drifted poses of all 13 frames: with the ordinary frames in the BA every frame is
    registered, the ordinary frames' error falls below half the VO's and below the keyframes-only
    BA's carried to them, and the keyframes come out closer than from the BA over the keyframes
    alone (more points, each seen from more views)."""
    T, Td, kf, grey, _, K = sequence
    kfi = kf.frame_index
    idx, o = _others(kf, grey, Td)
    cfg = GlobalOptConfig()
    zero = np.zeros(len(kfi), np.int64)
    r = global_bundle_adjust(kf, Td[kfi], np.ones(len(kfi)), zero, [], cfg, BAFrames(grey[kfi], K), False, o)
    r_kf = global_bundle_adjust(kf, Td[kfi], np.ones(len(kfi)), zero, [], cfg, BAFrames(grey[kfi], K), False)
    assert r.record["kept"] and r_kf.record["kept"] and r_kf.registered is None
    assert r.registered.all() and r.record["frames_registered"] == len(idx)
    assert r.record["points"] > r_kf.record["points"]
    all_T = np.empty_like(Td)
    all_T[kfi], all_T[idx] = r.T_wc, r.other_T_wc
    before, after = ate(Td[idx], T[idx]), ate(r.other_T_wc, T[idx])
    carried = carry_frames(Td, kfi, np.zeros(0, np.int64), r_kf.T_wc, r_kf.s_kf)[idx]  # the keyframes' BA carried
    assert after < 0.5 * before and after < 0.7 * ate(carried, T[idx]), (before, after, ate(carried, T[idx]))
    assert ate(r.T_wc, T[kfi]) < 0.6 * ate(r_kf.T_wc, T[kfi])
    assert ate(all_T, T) < 0.5 * ate(Td, T)
