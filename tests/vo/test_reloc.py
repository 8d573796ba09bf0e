"""Online relocalization (stvo.vo.reloc; the dense frontend's restart, the sparse frontend's new
piece): a lost frame is posed against the earlier keyframes by SIFT, VLAD retrieval and PnP,
tracking resumes in the same map, and run.json lists it; a frame of another scene is not
relocalized.

The sequence: the synthetic room's ray caster along a circle of radius 0.5 m looking outward, 3
degrees per frame; 40 frames (0-117 degrees), then a jump back to 9 degrees (no overlap with the
last frame: the tracking-quality monitor calls it lost) and 16 frames on from there, over the
place the first frames saw."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from stvo.data.synthetic import SynthConfig, build
from stvo.globalopt import sim3
from stvo.vo.reloc import MIN_SCALE_KEYFRAMES, KeyframeIndex, KeyframeView, Relocalization, fit_piece_scale
from tests.globalopt.conftest import circle_poses

REPO = Path(__file__).resolve().parents[2]
H, W = 120, 160
STEP_DEG = 3.0
N1, BACK, N2 = 40, 3, 16  # frames 0..39 of the circle, then circle frames 3..18
# DROID's thresholds are flows on the 1/8 grid chosen at 320 px wide; at 160 px the same motion is half
HALF_RES = {"filter_thresh": 1.2, "keyframe_thresh": 2.0, "frontend_thresh": 8.0}
# the run's VO options per frontend (the sparse frontend's thresholds are fractions of the image size)
FRONTEND_ARGS = {"dense": ["--matcher", "dis", *[a for k, v in HALF_RES.items() for a in ("--set", f"{k}={v}")]],
                 "sparse": ["--preset", "sparse"]}


def _render(renderer, T_wc):
    imgs, deps = [], []
    for T in T_wc:
        c, d = renderer.cast(T, 0)
        imgs.append(np.clip(np.rint(c * 255.0), 0, 255).astype(np.uint8))
        deps.append(d)
    return np.stack(imgs), np.stack(deps)


@pytest.fixture(scope="module")
def jump_back():
    scene, renderer, _, _ = build(SynthConfig(height=H, width=W, seed=0))
    circle = circle_poses(int(round(360 / STEP_DEG)), 0.5, 0.5 * (scene.free_min + scene.free_max))
    T_gt = np.concatenate([circle[:N1], circle[BACK:BACK + N2]])
    images, depths = _render(renderer, T_gt)
    return images, depths, renderer.K.copy(), T_gt, circle


def _relative_error(T_a, T_b, G_a, G_b, scale):
    """Rotation (degrees) and translation (GT units) error of the estimated relative pose a -> b."""
    E = np.linalg.inv(T_a) @ T_b
    G = np.linalg.inv(G_a) @ G_b
    rot = float(sim3.angle_deg(E[:3, :3].T @ G[:3, :3]))
    return rot, float(np.linalg.norm(scale * E[:3, 3] - G[:3, 3]))


def _scale(T_est, T_gt):
    """GT units per VO unit: the ratio of the trajectories' spreads (first segment)."""
    a = T_est[:, :3, 3] - T_est[:, :3, 3].mean(0)
    b = T_gt[:, :3, 3] - T_gt[:, :3, 3].mean(0)
    return float(np.sqrt((b ** 2).sum() / (a ** 2).sum()))


def test_index_poses_a_view_and_rejects_another_scene(jump_back):
    """KeyframeIndex with the true depths: a view 3 degrees from a keyframe is posed to within a
    degree and 3 cm (about a pixel at 160x120 for a wall 2 m away: fx = 96 px); a view of another
    room is not relocalized."""
    images, depths, K, T_gt, circle = jump_back
    index = KeyframeIndex()
    for k in range(0, 30, 4):
        index.add(KeyframeView(k, images[k], np.where(depths[k] > 0, 1.0 / np.maximum(depths[k], 1e-6), 0.0),
                               (depths[k] > 0).astype(np.float32), T_gt[k], K))
    hit = index.query(images[N1], K)  # circle frame 3, between keyframes 0 and 4
    assert hit is not None and hit.keyframe in (0, 4) and hit.inliers >= 30
    rot, trans = _relative_error(T_gt[0], hit.T_wc, T_gt[0], T_gt[N1], 1.0)
    assert rot < 1.0 and trans < 0.03, (rot, trans)
    scene1, other, _, _ = build(SynthConfig(height=H, width=W, seed=1))
    T1 = circle_poses(36, 0.5, 0.5 * (scene1.free_min + scene1.free_max))[:1]
    im1, _ = _render(other, T1)
    assert index.query(im1[0], K) is None


def test_fit_piece_scale_recovers_a_similarity():
    """fit_piece_scale on a piece that is the map's keyframes seen in another frame (rotated,
    shifted) at 0.4 times their size: the scale 2.5 exactly, the fitted keyframes and their map
    keyframes listed; unposed keyframes skipped; with fewer than MIN_SCALE_KEYFRAMES posed, None."""
    rng = np.random.default_rng(0)
    R_pw = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0]
    n = 6
    T_map = np.repeat(np.eye(4)[None], n, 0)
    T_map[:, :3, :3] = [cv2.Rodrigues(rng.normal(size=3) * 0.2)[0] for _ in range(n)]
    T_map[:, :3, 3] = rng.normal(size=(n, 3))
    G = np.eye(4)  # the map's world -> the piece's world: rotation, shift, scale 0.4
    G[:3, :3], G[:3, 3] = R_pw, [1.0, -2.0, 0.5]
    T_piece = np.einsum("ij,njk->nik", G, T_map)
    T_piece[:, :3, 3] = 0.4 * (T_piece[:, :3, 3] - G[:3, 3]) + G[:3, 3]
    hit = lambda k: Relocalization(T_map[k], 100 + k, 50, 50, 1, np.zeros((0, 2)), np.zeros(0))  # noqa: E731
    hits = [hit(k) for k in range(1, n)]
    hits[2] = None
    fit = fit_piece_scale(hit(0), T_piece, hits)
    assert fit is not None and abs(fit.scale - 2.5) < 1e-9, fit
    assert fit.used == [0, 1, 2, 4, 5] and fit.map_keyframes == [100, 101, 102, 104, 105]
    few = [hit(1)] + [None] * (n - 2)
    assert MIN_SCALE_KEYFRAMES == 3 and fit_piece_scale(hit(0), T_piece, few) is None
    with pytest.raises(ValueError):
        fit_piece_scale(hit(0), T_piece, hits[:-1])


def _cli(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "stvo_map.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=REPO, env=env, timeout=900)


def _run(images, K, tmp_path, frontend):
    """``stvo-map run`` (the VO's own poses: no global optimization) on ``images`` as an image folder:
    ``(completed process, run.json, (N, 4, 4) trajectory)``."""
    from stvo.data.trajectory_io import read_tum

    folder = tmp_path / "frames"
    folder.mkdir()
    for k, im in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{k:04d}.png"), im)
    fx, fy, cx, cy = K
    res = _cli("run", folder, "--out", tmp_path / "run", "--intrinsics", f"{fx},{fy},{cx},{cy}", "--device", "cpu",
               "--no-global-opt", *FRONTEND_ARGS[frontend])
    assert res.returncode == 0, res.stderr
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    return res, info, read_tum(tmp_path / "run" / "trajectory_tum.txt")[1]


@pytest.mark.parametrize("frontend", ["dense", "sparse"])
def test_lost_frame_relocalized_online_and_tracking_resumes(jump_back, tmp_path, frontend):
    """``stvo-map run`` (each frontend, the VO's own poses: no global optimization) on the frames as
    an image folder: the frame after the jump is lost and relocalized online against a keyframe of
    the first frames; its pose and the following frames' poses relative to that keyframe match the
    ground truth (without the relocalization the dense VO's step across such a jump is 83 degrees
    wrong, measured; the sparse one finds no PnP inliers there); run.json and the terminal list it,
    and it is no cut for the global optimization."""
    from stvo.globalopt.segments import cut_frames

    images, _, K, T_gt, _ = jump_back
    res, info, T = _run(images, K, tmp_path, frontend)
    info = json.loads((tmp_path / "run" / "run.json").read_text())
    rel = info["online_relocalizations"]
    assert len(rel) == 1 and rel[0]["frame"] == N1 and rel[0]["inliers"] >= 30
    m = rel[0]["keyframe"]
    view_angle = lambda T: np.degrees(np.arctan2(T[0, 2], T[2, 2]))  # noqa: E731 - heading on the circle
    assert m < N1 // 2 and abs(view_angle(T_gt[m]) - view_angle(T_gt[N1])) < 20  # a keyframe near the place
    assert info["tracking_quality"]["online_relocalizations"] == rel
    lost = [b for b in info["tracking_breaks"] if b["state"] == "lost"]
    assert [b["start"] for b in lost] == [N1]
    assert "relocalized online" in lost[0]["why"] and "relocalized online" in res.stderr
    assert cut_frames(info["tracking_quality"]).tolist() == []
    assert len(T) == len(T_gt)
    s = _scale(T[:N1], T_gt[:N1])
    for b, max_rot, max_trans in ((N1, 1.0, 0.03), (N1 + 1, 1.0, 0.03), (N1 + 8, 2.0, 0.04)):
        rot, trans = _relative_error(T[m], T[b], T_gt[m], T_gt[b], s)  # the relocalized frame, the next ones
        assert rot < max_rot and trans < max_trans, (b, rot, trans)
    # the last frame, N2 - 1 frames on: its rotation within twice the VO's own drift over as many
    # frames from the same keyframe in the first part (measured: dense 1.3 and 2.8 degrees, sparse 0.7
    # and 1.2); its position within 5 cm (measured 2.0 cm both; 7.7 cm for the dense frontend when its
    # restarted window took the scale from the first keyframe's depths alone)
    rot, trans = _relative_error(T[m], T[-1], T_gt[m], T_gt[-1], s)
    rot1, _ = _relative_error(T[m], T[m + N2 - 1], T_gt[m], T_gt[m + N2 - 1], s)
    assert rot < 2 * rot1 + 1.0 and trans < 0.05, (rot, trans, rot1)
    # the second pass's scale against the first pass's over the same circle frames: within 10 %
    # (measured: dense 0.975, 1.233 with the first keyframe's depths alone; sparse 1.07)
    ratio = _scale(T[N1:], T_gt[N1:]) / _scale(T[BACK:BACK + N2], T_gt[BACK:BACK + N2])
    assert abs(ratio - 1.0) < 0.1, ratio


@pytest.mark.parametrize("frontend", ["dense", "sparse"])
def test_second_loss_soon_after_a_relocalization(jump_back, tmp_path, frontend):
    """A second jump three frames after the first (circle frames 0-39, 3-5, then 20-35; the dense
    frontend's restarted window has not initialised by then): both lost frames are relocalized
    online, each against a keyframe of the first frames near its place, each posed there to within
    a degree and 3 cm (measured: dense 0.6 degrees / 1.5 and 0.9 cm, sparse 0.0 / 0.0 cm: the
    keyframe is the same view), and neither is a cut."""
    from stvo.globalopt.segments import cut_frames

    _, _, K, _, circle = jump_back
    scene, renderer, _, _ = build(SynthConfig(height=H, width=W, seed=0))
    T_gt = np.concatenate([circle[:N1], circle[BACK:BACK + 3], circle[20:36]])
    images, _ = _render(renderer, T_gt)
    res, info, T = _run(images, K, tmp_path, frontend)
    rel = info["online_relocalizations"]
    assert [r["frame"] for r in rel] == [N1, N1 + 3], rel
    assert cut_frames(info["tracking_quality"]).tolist() == []
    s = _scale(T[:N1], T_gt[:N1])
    view_angle = lambda T: np.degrees(np.arctan2(T[0, 2], T[2, 2]))  # noqa: E731 - heading on the circle
    for r in rel:
        m, b = r["keyframe"], r["frame"]
        assert m < N1 and abs(view_angle(T_gt[m]) - view_angle(T_gt[b])) < 20
        rot, trans = _relative_error(T[m], T[b], T_gt[m], T_gt[b], s)
        assert rot < 1.0 and trans < 0.03, (b, rot, trans)
    # the third piece's scale against the first pass's over the same circle frames (20-35): within 15 %
    # (measured: sparse 1.08, 1.57 with the seeded depths alone; stvo.vo.reloc.fit_piece_scale)
    n3 = N1 + 3
    ratio = _scale(T[n3:], T_gt[n3:]) / _scale(T[20:36], T_gt[20:36])
    assert abs(ratio - 1.0) < 0.15, ratio


def test_lost_again_unmatched_while_restarting_starts_a_new_segment(jump_back, tmp_path):
    """Dense frontend: three frames after the relocalized jump the frames come from another room
    (nothing to match): that frame is a cut, the restarted window's keyframes keep the relocalized
    pose (they had not initialised), and the other room's frames are tracked as a new segment from
    there (every frame posed, finite); run.json warns."""
    from stvo.globalopt.segments import cut_frames

    _, _, K, _, circle = jump_back
    scene, renderer, _, _ = build(SynthConfig(height=H, width=W, seed=0))
    scene1, other, _, _ = build(SynthConfig(height=H, width=W, seed=1))
    first, _ = _render(renderer, np.concatenate([circle[:N1], circle[BACK:BACK + 3]]))
    T_other = circle_poses(int(round(360 / STEP_DEG)), 0.5, 0.5 * (scene1.free_min + scene1.free_max))[:16]
    second, _ = _render(other, T_other)
    T_gt = np.concatenate([circle[:N1], circle[BACK:BACK + 3], T_other])
    res, info, T = _run(np.concatenate([first, second]), K, tmp_path, "dense")
    assert [r["frame"] for r in info["online_relocalizations"]] == [N1]
    assert cut_frames(info["tracking_quality"]).tolist() == [N1 + 3]
    assert any("a new segment starts here" in w for w in info["warnings"]), info["warnings"]
    assert len(T) == len(T_gt) and np.isfinite(T).all()
    m = info["online_relocalizations"][0]["keyframe"]
    s = _scale(T[:N1], T_gt[:N1])
    rot, trans = _relative_error(T[m], T[N1], T_gt[m], T_gt[N1], s)
    assert rot < 1.0 and trans < 0.03, (rot, trans)
    # the new segment: its relative motion over its 16 frames (45 degrees on the other circle)
    rot, _ = _relative_error(T[N1 + 3], T[-1], T_gt[N1 + 3], T_gt[-1], 1.0)
    assert rot < 5.0, rot


def test_false_corner_locks_across_a_gap_are_lost(jump_back):
    """TrackingQuality across a 21 degree gap (circle frames 3-5, then 12): LK and the forward-backward
    and epipolar checks keep about 45 of the previous frame's corners, every one locked onto a wrong
    place (their median motion under a third of the true one, from the ground-truth depth), so by
    the corners alone the frame is weak; the SIFT matches move as the true motion does, the corners
    do not, so the monitor calls it lost; the ordinary 3 degree steps stay ok."""
    from stvo.vo.quality import QualityConfig, TrackingQuality

    _, _, K, _, circle = jump_back
    scene, renderer, _, _ = build(SynthConfig(height=H, width=W, seed=0))
    images, depths = _render(renderer, circle[[3, 4, 5, 12]])
    q, unchecked = TrackingQuality(), TrackingQuality(QualityConfig(feature_check=False))
    for im in images:
        q.push(im)
        unchecked.push(im)
    assert q.states == ["ok", "ok", "ok", "lost"], q.reasons
    assert "false locks" in q.reasons[3]
    assert unchecked.states == ["ok", "ok", "ok", "weak"] and unchecked.inliers[3] >= 15
    # the corners LK verified there, against the ground truth's motion
    probe = TrackingQuality()
    probe.push(images[2])
    a, b = probe._verified(probe._grey(images[3]))
    fx, fy, cx, cy = K
    z = depths[2][np.rint(a[:, 1]).astype(int), np.rint(a[:, 0]).astype(int)]
    X = np.stack([(a[:, 0] - cx) / fx * z, (a[:, 1] - cy) / fy * z, z], 1)
    T = np.linalg.inv(circle[12]) @ circle[5]
    Y = X @ T[:3, :3].T + T[:3, 3]
    true = np.stack([fx * Y[:, 0] / Y[:, 2] + cx, fy * Y[:, 1] / Y[:, 2] + cy], 1)
    assert len(a) >= 15 and np.all(np.linalg.norm(b - true, axis=1) > 3.0)
    assert np.median(np.linalg.norm(b - a, axis=1)) < np.median(np.linalg.norm(true - a, axis=1)) / 3


def test_a_gap_soon_after_a_relocalization_is_relocalized_too(tmp_path, jump_back):
    """Sparse frontend, circle frames 0-39, 3-5, then 12-27: the 21 degree gap three frames into the
    relocalized piece, which the corner tracks cross with a confident wrong step (152 PnP inliers,
    14.6 degrees off, measured without the monitor's SIFT check; 12 degrees off five frames on), is
    lost and relocalized against the keyframe at its place; the step across it and the frames after
    it follow the ground truth (measured: 0.4 degrees / 1.8 cm across; from that keyframe 0.2 degrees
    / 1.1 cm five frames on, 0.5 degrees / 4.5 cm at the last frame)."""
    _, _, K, _, circle = jump_back
    scene, renderer, _, _ = build(SynthConfig(height=H, width=W, seed=0))
    T_gt = np.concatenate([circle[:N1], circle[BACK:BACK + 3], circle[12:28]])
    images, _ = _render(renderer, T_gt)
    res, info, T = _run(images, K, tmp_path, "sparse")
    rel = info["online_relocalizations"]
    assert [r["frame"] for r in rel] == [N1, N1 + 3], rel
    s = _scale(T[:N1], T_gt[:N1])
    rot, trans = _relative_error(T[N1 + 2], T[N1 + 3], T_gt[N1 + 2], T_gt[N1 + 3], s)
    assert rot < 1.0 and trans < 0.03, (rot, trans)
    m = rel[1]["keyframe"]
    for b in (N1 + 8, len(T) - 1):
        rot, trans = _relative_error(T[m], T[b], T_gt[m], T_gt[b], s)
        assert rot < 1.5 and trans < 0.08, (b, rot, trans)
