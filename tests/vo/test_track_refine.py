"""Track refinement (stvo.vo.track_refine): BA over corner tracks on a scene with known geometry."""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from stvo.eval.ate import ate
from stvo.vo.config import TrackRefineConfig, preset
from stvo.vo.keyframe_set import KeyframeSet
from stvo.vo.klt import Tracks
from stvo.vo.track_refine import refine_trajectory
from tests.geom.point_scene import H, K, W, point_scene
from tests.vo.conftest import path_length, run_vo, synthetic

KF_EVERY = 4


def _scene(n_frames=30, n_points=800, seed=0):
    """The point scene's visible points as tracks (+0.2 px noise), ground-truth depth per observation."""
    T_wc, _, views, rng = point_scene(n_frames, n_points, seed, rot_rate=(0.01, 0.003), step=(0.08, 0.04))
    tracks, depth = Tracks(image_size=(W, H)), []
    for ids, uv, z in views:
        tracks.ids.append(ids.astype(np.int64))
        tracks.xy.append((uv + rng.normal(0, 0.2, uv.shape)).astype(np.float32))
        depth.append(z)
    return T_wc, tracks, depth, rng


def _drifted(T_wc, rng):
    """A VO-like estimate: the step length drifts by 2 % per frame, plus small rotation noise."""
    out = T_wc.copy()
    steps = np.diff(T_wc[:, :3, 3], axis=0) * (1.0 + 0.02 * np.arange(1, len(T_wc)))[:, None]
    out[1:, :3, 3] = T_wc[0, :3, 3] + np.cumsum(steps, axis=0)
    for k in range(1, len(T_wc)):
        out[k, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.002, 3)).as_matrix() @ T_wc[k, :3, :3]
    return out


def _keyframes(tracks, depth, scales):
    """Keyframes every KF_EVERY frames whose inverse depth at the track pixels is 1 / (c_k z)."""
    idx = np.arange(0, len(tracks), KF_EVERY)
    disps_up = np.zeros((len(idx), H, W), np.float32)
    for i, k in enumerate(idx):
        u, v = np.round(tracks.xy[k]).astype(int).clip([0, 0], [W - 1, H - 1]).T
        disps_up[i, v, u] = 1.0 / (scales[i] * depth[k])
    n = len(idx)
    return KeyframeSet(timestamps=idx.astype(float), frame_index=idx, T_wc=np.repeat(np.eye(4)[None], n, 0),
                       intrinsics=np.repeat(K[None], n, 0), disps=np.ones((n, H // 8, W // 8), np.float32),
                       disps_up=disps_up, confidence=np.ones((n, H, W), np.float32),
                       images=np.zeros((n, H, W, 3), np.uint8))


def _ate(T, T_gt):
    ts = np.arange(len(T), dtype=float)
    return ate(ts, T, ts, T_gt, align="sim3").rmse


def test_refinement_removes_scale_drift_and_makes_keyframe_depths_consistent():
    T_gt, tracks, depth, rng = _scene()
    T_vo = _drifted(T_gt, rng)
    scales = rng.uniform(0.5, 2.0, len(range(0, len(tracks), KF_EVERY)))  # inconsistent VO depth scales
    kf = _keyframes(tracks, depth, scales)
    T_ref, kf_ref, info = refine_trajectory(T_vo, tracks, K, kf, TrackRefineConfig())
    assert info["applied"] and "warning" not in info
    assert info["rms_px"][1] < info["rms_px"][0]
    before, after = _ate(T_vo, T_gt), _ate(T_ref, T_gt)
    assert after < 0.2 * before, (before, after)
    np.testing.assert_allclose(kf_ref.T_wc, T_ref[kf.frame_index])
    # every keyframe's inverse depth now follows one scale: disp * z_true is the same constant
    ratios = []
    for i, k in enumerate(kf.frame_index):
        u, v = np.round(tracks.xy[k]).astype(int).clip([0, 0], [W - 1, H - 1]).T
        ratios.append(np.median(kf_ref.disps_up[i, v, u] * depth[k]))
    ratios = np.array(ratios)
    assert np.std(np.log(ratios)) < 0.03, ratios  # before: std of log(1 / scales) ~ 0.4
    assert np.std(np.log(1.0 / scales)) > 0.2


def test_windowed_refinement_of_a_long_stream():
    T_gt, tracks, depth, rng = _scene(n_frames=40)
    T_vo = _drifted(T_gt, rng)
    kf = _keyframes(tracks, depth, np.ones(10))
    # 40 frames: 6 windows of 12, half overlapping (2-3 keyframes per window: too little redundancy
    # to estimate the motion priors' weights, which keep their starting values)
    cfg = dataclasses.replace(TrackRefineConfig(), window=12)
    T_ref, _, info = refine_trajectory(T_vo, tracks, K, kf, cfg)
    assert info["applied"]
    assert _ate(T_ref, T_gt) < 0.3 * _ate(T_vo, T_gt)


def test_too_few_tracks_keep_the_vo_poses_with_a_warning():
    T_gt, tracks, depth, rng = _scene(n_frames=10, n_points=800)
    short = Tracks(image_size=tracks.image_size)
    for k in range(len(tracks)):  # every track lives two frames only: nothing to triangulate robustly
        keep = (tracks.ids[k] % 5) == (k // 2) % 5
        short.ids.append(tracks.ids[k][keep] + 1000 * (k // 2))
        short.xy.append(tracks.xy[k][keep])
    kf = _keyframes(tracks, depth, np.ones(3))
    T_vo = _drifted(T_gt, rng)
    T_ref, kf_ref, info = refine_trajectory(T_vo, short, K, kf, TrackRefineConfig())
    assert not info["applied"] and "skipped" in info["warning"]
    assert T_ref is T_vo and kf_ref is kf


def test_the_vo_runs_the_refinement_when_enabled():
    seq = synthetic("forward", frames=40)
    res = run_vo(seq.images, seq.timestamps, seq.intrinsics, config=preset("default", refine__enabled=True))
    info = res.stats["refine"]
    assert info["applied"] and info["frames"] == 40, info
    assert res.stats["seconds"]["tracks"] > 0 and res.stats["seconds"]["refine"] > 0
    r = ate(res.timestamps, res.T_wc, seq.timestamps, seq.T_wc, align="sim3")
    assert r.rmse < 0.01 * path_length(seq.T_wc)
    np.testing.assert_allclose(res.keyframes.T_wc, res.T_wc[res.keyframes.frame_index])


def test_motion_prior_links_consecutive_keyframes():
    from stvo.geom.point_ba import se3_exp
    from stvo.vo.track_refine import motion_prior

    rng = np.random.default_rng(2)
    T_cw = se3_exp(rng.normal(0, 0.3, (10, 6)))
    pr = motion_prior(T_cw, np.array([0, 3, 7]))
    assert pr.pairs.tolist() == [[0, 3], [3, 7]]
    for (i, j), T_rel in zip(pr.pairs, pr.T_rel):
        np.testing.assert_allclose(T_rel @ T_cw[i], T_cw[j], atol=1e-12)
    # starting weights: 1 degree and half the step length against 0.5 px
    step = np.linalg.norm(pr.T_rel[:, :3, 3], axis=1)
    np.testing.assert_allclose(pr.info[:, 0, 0], (0.5 / np.deg2rad(1.0)) ** 2)
    np.testing.assert_allclose(pr.info[:, 3, 3], (0.5 / (0.5 * np.maximum(step, 0.1 * np.median(step)))) ** 2)


def test_thinned_tracks_born_together_still_observe_every_frame():
    from stvo.vo.track_refine import observations

    tr = Tracks(image_size=(W, H))
    for k in range(40):  # 50 tracks, all from frame 0 to 39: thinned to about 16 observations each
        tr.ids.append(np.arange(50, dtype=np.int64))
        tr.xy.append(np.zeros((50, 2), np.float32))
    f, p, _ = observations(tr, 3, max_obs=16)
    per_track = np.bincount(p)
    assert per_track.max() <= 16 + 2 and per_track.min() >= 13
    assert np.bincount(f, minlength=40).min() >= 10  # the kept frames differ from track to track


def test_a_frame_without_tracks_keeps_the_vo_motion_from_its_nearest_tracked_frame():
    T_gt, tracks, depth, rng = _scene()
    tracks.ids[7] = tracks.ids[7][:0]  # frame 7 sees no track
    tracks.xy[7] = tracks.xy[7][:0]
    T_vo = _drifted(T_gt, rng)
    kf = _keyframes(tracks, depth, np.ones(8))
    T_ref, _, info = refine_trajectory(T_vo, tracks, K, kf, TrackRefineConfig())
    assert info["applied"]
    ref = 6 if abs(6 - 7) <= abs(8 - 7) else 8  # the nearest tracked frame (6: ties go to the earlier)
    rel_ref, rel_vo = np.linalg.inv(T_ref[ref]) @ T_ref[7], np.linalg.inv(T_vo[ref]) @ T_vo[7]
    np.testing.assert_allclose(rel_ref[:3, :3], rel_vo[:3, :3], atol=1e-9)
    # the translation up to the run's one global scale (the refinement keeps the VO's units by a
    # Sim(3) about frame 0 afterwards)
    t_ref, t_vo = rel_ref[:3, 3], rel_vo[:3, 3]
    np.testing.assert_allclose(t_ref / np.linalg.norm(t_ref), t_vo / np.linalg.norm(t_vo), atol=1e-9)
    assert _ate(T_ref, T_gt) < 0.3 * _ate(T_vo, T_gt)
