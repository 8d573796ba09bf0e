"""The global-optimization stage (stvo.globalopt.global_optimize) on keyframes rendered by the
synthetic generator's ray caster, with the true depths and a VO-like drift on the chain."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.globalopt import GlobalOptConfig, global_optimize, sim3
from stvo.globalopt.segments import cut_frames, segment_of
from tests.globalopt.conftest import ate, circle_poses, drifted, keyframe_set, render, room_centre

N_LOOP = 36  # keyframes 10 degrees apart on a circle: the last one overlaps the first


@pytest.fixture(scope="module")
def loop():
    T = circle_poses(N_LOOP, 0.5, room_centre(0))
    images, depths, K, _ = render(T, seed=0)
    return T, images, depths, K


@pytest.mark.parametrize("bundle", [False, True])
def test_loop_closed(loop, bundle):
    """Yaw drift 0.5 degrees and log-scale drift 0.01 per step (18 degrees and x1.4 around the circle):
    the loop found by retrieval and verified closes it; the error after is a small part of before."""
    T, images, depths, K = loop
    Td, lam = drifted(T, np.radians(0.5), 0.01)
    res = global_optimize(keyframe_set(images, depths, K, Td, lam), Td, config=GlobalOptConfig(bundle_adjust=bundle))
    before, after = ate(Td, T), ate(res.T_wc, T)
    assert res.record["loops"] >= 1 and res.record["segments"] == 1
    assert after < 0.1 * before, (before, after)
    # the keyframes' depths follow their scale: the middle keyframe's depth scale error (drift put in:
    # 0.01 * 18 in log) is mostly gone
    m = N_LOOP // 2
    gt_scale = np.linalg.norm(T[1, :3, 3] - T[0, :3, 3]) / np.linalg.norm(res.T_wc[1, :3, 3] - res.T_wc[0, :3, 3])
    valid = depths[m] > 0
    z = 1.0 / res.keyframes.disps_up[m][valid]
    assert abs(np.log(np.median(z * gt_scale / depths[m][valid]))) < 0.25 * 0.01 * m
    assert (res.record["bundle_adjustment"] is not None) == bundle


def test_cut_relocalized(loop):
    """A lost frame at keyframe 14: the VO's step into it is wrong by 40 degrees and the scale after it
    is halved. The segment after the cut is relocalized onto the first and the trajectory is right."""
    T, images, depths, K = loop
    n, c = 24, 14
    Tv = T[:n].copy()
    bad = np.eye(4)
    a = np.radians(40)
    bad[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    bad[:3, 3] = [0.3, 0.0, 0.1]
    lam = np.ones(n)
    lam[c:] = 0.5
    for k in range(c, n):  # the rest of the chain rebuilt from the wrong step, at half the scale
        rel = np.linalg.inv(T[k - 1]) @ T[k]
        step = bad if k == c else rel.copy()
        if k > c:
            step[:3, 3] *= 0.5
        Tv[k] = Tv[k - 1] @ step
    res = global_optimize(keyframe_set(images[:n], depths[:n], K, Tv, lam), Tv, cuts=np.array([c]),
                          config=GlobalOptConfig(bundle_adjust=False))
    rec = res.record
    assert rec["segments_vo"] == 2 and rec["segments"] == 1 and rec["merged"] == 1
    assert rec["relocalizations"] >= 1 and not res.warnings
    assert ate(Tv, T[:n]) > 0.1
    assert ate(res.T_wc, T[:n]) < 0.005
    # the segment's scale is restored: its step lengths agree with the first segment's again
    steps = np.linalg.norm(np.diff(res.T_wc[:, :3, 3], axis=0), axis=1)
    assert np.median(steps[c:]) == pytest.approx(np.median(steps[:c - 1]), rel=0.05)


def test_two_unrelated_scenes_two_segments(loop):
    """Keyframes of two different rooms with a cut between: nothing links them, two segments are
    reported with a warning, every pose is finite and each segment keeps its shape."""
    T, images, depths, K = loop
    T1 = circle_poses(N_LOOP, 0.5, room_centre(1))
    im1, d1, _, _ = render(T1[:10], seed=1)
    images2 = np.concatenate([images[:10], im1])
    depths2 = np.concatenate([depths[:10], d1])
    Tv = np.concatenate([T[:10], T[9:10] @ np.linalg.inv(T1[:1]) @ T1[:10]])
    res = global_optimize(keyframe_set(images2, depths2, K, Tv), Tv, cuts=np.array([10]))
    rec = res.record
    assert rec["segments_vo"] == 2 and rec["segments"] == 2 and rec["merged"] == 0
    assert rec["relocalizations"] == 0
    assert [s["first_frame"] for s in rec["segment_spans"]] == [0, 10]
    assert len(res.warnings) == 1 and "2 segments" in res.warnings[0]
    assert np.all(np.isfinite(res.T_wc))
    assert ate(res.T_wc[:10], T[:10]) < 1e-3 and ate(res.T_wc[10:], T1[:10]) < 1e-3


def test_all_frames_identical():
    """Ten copies of one frame at one pose: a clear result (one segment, the pose kept), no crash."""
    T = circle_poses(1, 0.5, room_centre(0))
    im, d, K, _ = render(T)
    Tn = np.repeat(T, 10, axis=0)
    res = global_optimize(keyframe_set(np.repeat(im, 10, 0), np.repeat(d, 10, 0), K, Tn), Tn)
    assert res.record["segments"] == 1
    assert np.allclose(res.T_wc, Tn, atol=1e-6)
    assert np.allclose(res.keyframes.disps_up, 1.0 / d[0][None].clip(1e-6) * (d[0] > 0), rtol=1e-4)


def test_ordinary_frames_follow_their_keyframes(loop):
    """Frames between keyframes take the two keyframes' corrections blended by their place between
    them: two frames between each pair of keyframes (true poses a third and two thirds of the way
    along the circle, the VO's poses drifted as the keyframes' are) end as close to the truth as the
    keyframes do, and better than one keyframe's correction carried alone; a frame after the last
    keyframe keeps its VO pose relative to it, scaled by its correction."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation, Slerp

    T, images, depths, K = loop
    Td, lam = drifted(T, np.radians(0.5), 0.01)
    kf = keyframe_set(images, depths, K, Td, lam)
    n_sub = 3  # frames per keyframe step: keyframe k is frame 3 k
    T_true, T_vo = [], []
    for k in range(N_LOOP):
        nxt = T[(k + 1) % N_LOOP]
        for m in range(n_sub):
            w = m / n_sub
            P = np.eye(4)
            P[:3, :3] = Slerp([0, 1], Rotation.from_matrix(np.stack([T[k][:3, :3], nxt[:3, :3]])))([w]).as_matrix()[0]
            P[:3, 3] = (1 - w) * T[k][:3, 3] + w * nxt[:3, 3]
            rel = np.linalg.inv(T[k]) @ P
            rel[:3, 3] *= lam[k]  # the VO's units at keyframe k
            T_true.append(P)
            T_vo.append(Td[k] @ rel)
    T_true, T_vo = np.stack(T_true), np.stack(T_vo)
    kf = replace(kf, frame_index=np.arange(N_LOOP) * n_sub)
    res = global_optimize(kf, T_vo, config=GlobalOptConfig(bundle_adjust=False))
    assert np.allclose(res.T_wc[0::n_sub], res.keyframes.T_wc)
    inner = np.ones(len(T_vo), bool)
    inner[0::n_sub] = False
    inner[(N_LOOP - 1) * n_sub:] = False  # after the last keyframe: one keyframe only
    assert ate(res.T_wc[inner], T_true[inner]) < 1.5 * ate(res.T_wc[0::n_sub], T[:N_LOOP]) + 1e-4
    # one keyframe's correction carried alone (the reference keyframe's, its depth scale s_k)
    valid = depths > 0
    s_k = np.array([np.median(kf.disps_up[k][valid[k]] / res.keyframes.disps_up[k][valid[k]]) for k in range(N_LOOP)])
    ref = np.arange(len(T_vo)) // n_sub
    rel = np.einsum("nij,njk->nik", np.linalg.inv(T_vo[ref * n_sub]), T_vo)
    rel[:, :3, 3] *= s_k[ref][:, None]
    alone = np.einsum("nij,njk->nik", res.keyframes.T_wc[ref], rel)
    assert np.allclose(alone[~inner], res.T_wc[~inner], atol=1e-9)
    assert ate(res.T_wc[inner], T_true[inner]) < ate(alone[inner], T_true[inner])
    # after the last keyframe: the VO's relative pose, its translation scaled like the keyframe's depths
    last = (N_LOOP - 1) * n_sub
    rel_vo = np.linalg.inv(T_vo[last]) @ T_vo[last + 1]
    rel_out = np.linalg.inv(res.T_wc[last]) @ res.T_wc[last + 1]
    assert np.allclose(rel_out[:3, :3], rel_vo[:3, :3], atol=1e-9)
    z_vo = 1.0 / kf.disps_up[-1][depths[-1] > 0]
    z_out = 1.0 / res.keyframes.disps_up[-1][depths[-1] > 0]
    assert np.linalg.norm(rel_out[:3, 3]) == pytest.approx(np.linalg.norm(rel_vo[:3, 3]) * np.median(z_out / z_vo), rel=1e-4)


def test_cut_frames_and_segments():
    """Lost spans of the tracking record -> cuts (frames under the lost threshold) -> segment ids."""
    tracking = {"overlap": [1.0, 0.9, 0.05, 0.1, 0.9, 0.3, 0.9, 0.12],
                "thresholds": {"lost_overlap": 0.15, "weak_overlap": 0.5},
                "breaks": [{"start": 2, "end": 3, "state": "lost"}, {"start": 5, "end": 5, "state": "weak"},
                           {"start": 7, "end": 7, "state": "lost"}]}
    cuts = cut_frames(tracking)
    assert cuts.tolist() == [2, 3, 7]
    assert segment_of(np.array([0, 1, 4, 6, 7]), cuts).tolist() == [0, 0, 1, 1, 2]
    assert cut_frames(None).tolist() == [] and cut_frames({"breaks": []}).tolist() == []
    assert np.allclose(sim3.inverse(sim3.make(np.eye(3), [1, 2, 3], 2.0)) @ sim3.make(np.eye(3), [1, 2, 3], 2.0), np.eye(4))


def test_revisit_pairs():
    """Loop candidates: a straight drive has none; a circle has them only where it closes, within the
    viewing-angle bound; across a cut every pair is one."""
    from stvo.globalopt.stage import revisit_pairs

    cfg = GlobalOptConfig()
    line = np.tile(np.eye(4), (30, 1, 1))
    line[:, 2, 3] = np.arange(30.0)
    assert not revisit_pairs(line, np.zeros(30, np.int64), cfg).any()
    circle = circle_poses(36, 1.0, np.zeros(3))
    E = revisit_pairs(circle, np.zeros(36, np.int64), cfg)
    assert E[0, 35] and E[1, 34] and not E[0, 18] and not E[0, 5]  # closure yes; opposite side, neighbours no
    i, j = np.nonzero(E)
    d = np.minimum(np.abs(i - j), 36 - np.abs(i - j)) * 10.0  # degrees apart on the circle = view angle
    assert np.all(d <= cfg.max_view_angle_deg + 1e-6)
    seg = (np.arange(30) >= 15).astype(np.int64)
    E2 = revisit_pairs(line, seg, cfg)
    assert E2[0, 29] and E2[14, 15] and not E2[0, 14]
