"""Synthetic generator: determinism, depth / pose / mesh consistency, texture gradient, writers."""
from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest

from stvo.data import open_input
from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair, write_video

H, W, N = 96, 128, 12
# Texture floor (mean |dI/dx|, |dI/dy| of the noise-free grey image, grey levels per pixel).
# TartanAir P000 (shared data), the lowest-texture real sequence the VO is tested on, measures
# 2.85 at 320x240 (KITTI 07: 6.9 at 616x184, EuRoC V1_01: 5.7 at 376x240). Synthetic frames must
# be at least as textured as that real data: 3.0.
GRADIENT_FLOOR = 3.0
# Pixels whose smoothed gradient magnitude (Gaussian sigma 1, Sobel) is below 1 grey level / pixel
# count as textureless (flow is ill-posed there). Measured on the shared real data: KITTI 07 at
# 616x184 has 35% of such pixels, EuRoC V1_01 at 376x240 31%, TartanAir P000 64%. Synthetic frames
# must not be more textureless than KITTI: at most 35%.
TEXTURELESS_MAX = 0.35


@pytest.fixture(scope="module")
def seq():
    return render_sequence(SynthConfig(frames=N, height=H, width=W, seed=5, noise_sigma=0.0, exposure_variation=0.0))


def _backproject(depth, K, T_wc):
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    X = np.stack([(u - K[2]) / K[0] * depth, (v - K[3]) / K[1] * depth, depth], -1).reshape(-1, 3)
    return X @ T_wc[:3, :3].T + T_wc[:3, 3], depth.reshape(-1) > 0


def _project(Xw, K, T_wc):
    T_cw = np.linalg.inv(T_wc)
    Xc = Xw @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = Xc[:, 2]
    return K[0] * Xc[:, 0] / z + K[2], K[1] * Xc[:, 1] / z + K[3], z


def test_determinism_bit_identical():
    cfg = SynthConfig(frames=6, height=H, width=W, seed=11, scene="corridor", motion_blur=2)
    a, b = render_sequence(cfg), render_sequence(cfg)
    for f in ("images", "depths", "T_wc", "mesh_vertices", "mesh_faces", "mesh_vertex_colors"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    c = render_sequence(SynthConfig(frames=6, height=H, width=W, seed=12, scene="corridor", motion_blur=2))
    assert not np.array_equal(a.images, c.images)


def test_shapes_and_dtypes(seq):
    assert seq.images.shape == (N, H, W, 3) and seq.images.dtype == np.uint8
    assert seq.depths.shape == (N, H, W) and seq.depths.dtype == np.float32
    assert seq.T_wc.shape == (N, 4, 4) and seq.T_wc.dtype == np.float64
    assert np.allclose(seq.timestamps, np.arange(N) / 30.0)
    assert seq.mesh_faces.dtype == np.int64 and seq.mesh_vertices.shape[1] == 3
    assert len(seq.mesh_vertex_colors) == len(seq.mesh_vertices)
    R = seq.T_wc[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)


def test_depth_backprojects_onto_the_mesh(seq):
    """Depth is z-depth: every back-projected pixel lies on the exported scene mesh."""
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(seq.mesh_vertices.astype(np.float32)),
                     o3d.core.Tensor(seq.mesh_faces.astype(np.uint32)))
    for i in (0, N - 1):
        X, ok = _backproject(seq.depths[i], seq.intrinsics, seq.T_wc[i])
        assert ok.all()  # closed scene: every ray hits
        d = rc.compute_distance(o3d.core.Tensor(X[ok].astype(np.float32))).numpy()
        assert np.median(d) < 1e-3 and np.percentile(d, 99) < 5e-3
        # treating depth as distance along the ray instead would miss the mesh by centimetres
        ray = X - seq.T_wc[i, :3, 3]
        Xr = seq.T_wc[i, :3, 3] + ray / np.linalg.norm(ray, axis=1, keepdims=True) * seq.depths[i].reshape(-1, 1)
        assert np.median(rc.compute_distance(o3d.core.Tensor(Xr.astype(np.float32))).numpy()) > 0.01


def test_depth_and_poses_consistent_across_frames(seq):
    """Reprojection: depth of frame i moved into frame j matches depth j (off occlusions)."""
    K = seq.intrinsics
    for i, j in ((0, 4), (3, 11), (8, 2)):
        X, _ = _backproject(seq.depths[i], K, seq.T_wc[i])
        u, v, z = _project(X, K, seq.T_wc[j])
        inside = (u > 0) & (u < W - 1) & (v > 0) & (v < H - 1) & (z > 0)
        dj = cv2.remap(seq.depths[j], u.astype(np.float32).reshape(H, W), v.astype(np.float32).reshape(H, W),
                       cv2.INTER_NEAREST).reshape(-1)
        rel = np.abs(dj - z) / z
        assert inside.mean() > 0.3
        assert np.mean(rel[inside] < 0.01) > 0.85  # the rest: occlusions and depth edges
        # photometric: the image of j sampled there reproduces image i (world-anchored textures)
        gi = cv2.cvtColor(seq.images[i], cv2.COLOR_BGR2GRAY).astype(np.float32).reshape(-1)
        gj = cv2.cvtColor(seq.images[j], cv2.COLOR_BGR2GRAY).astype(np.float32)
        s = cv2.remap(gj, u.astype(np.float32).reshape(H, W), v.astype(np.float32).reshape(H, W),
                      cv2.INTER_LINEAR).reshape(-1)
        good = inside & (rel < 0.01)
        assert np.median(np.abs(s - gi)[good]) < 4.0
        assert np.median(np.abs(gj.reshape(-1) - gi)) > 2 * np.median(np.abs(s - gi)[good])


def _grad(img):
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32)
    return 0.5 * (np.abs(np.diff(g, axis=1)).mean() + np.abs(np.diff(g, axis=0)).mean()), g


@pytest.mark.parametrize("scene", ["room", "corridor"])
def test_texture_gradient_floor(scene):
    s = render_sequence(SynthConfig(scene=scene, frames=6, height=120, width=160, seed=2, noise_sigma=0.0))
    for img in s.images:
        m, g = _grad(img)
        assert m > GRADIENT_FLOOR
        gx = cv2.Sobel(cv2.GaussianBlur(g, (0, 0), 1.0), cv2.CV_32F, 1, 0) / 8
        gy = cv2.Sobel(cv2.GaussianBlur(g, (0, 0), 1.0), cv2.CV_32F, 0, 1) / 8
        assert np.mean(np.hypot(gx, gy) < 1.0) < TEXTURELESS_MAX


def test_cameras_keep_clear_of_geometry():
    for scene, traj in (("room", "forward"), ("corridor", "rotation"), ("room", "pause")):
        s = render_sequence(SynthConfig(scene=scene, trajectory=traj, frames=8, height=48, width=64, seed=3))
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(s.mesh_vertices.astype(np.float32)), o3d.core.Tensor(s.mesh_faces.astype(np.uint32)))
        d = rc.compute_distance(o3d.core.Tensor(s.T_wc[:, :3, 3].astype(np.float32))).numpy()
        assert d.min() >= 0.29
        assert s.depths.min() > 0.2  # DROID's MIN_DEPTH


def test_trajectory_kinds_behave():
    kw = dict(frames=40, height=24, width=32, seed=4)
    fwd = render_sequence(SynthConfig(trajectory="forward", scene="corridor", **kw))
    step = np.diff(fwd.T_wc[:, :3, 3], axis=0)
    z_axis = fwd.T_wc[:-1, :3, 2]
    cos = (step * z_axis).sum(1) / np.linalg.norm(step, axis=1)
    assert np.mean(cos) > 0.9  # moving along the optical axis
    rot = render_sequence(SynthConfig(trajectory="rotation", **kw))
    hand = render_sequence(SynthConfig(trajectory="handheld", **kw))

    def ratio(s):  # rotation (deg) per cm of translation
        R = np.einsum("nji,njk->nik", s.T_wc[:-1, :3, :3], s.T_wc[1:, :3, :3])
        ang = np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))).sum()
        return ang / (100 * np.linalg.norm(np.diff(s.T_wc[:, :3, 3], axis=0), axis=1).sum())

    assert ratio(rot) > 5 * ratio(hand)
    pause = render_sequence(SynthConfig(trajectory="pause", frames=60, height=24, width=32, seed=4))
    still = np.all(np.abs(np.diff(pause.T_wc, axis=0)) < 1e-12, axis=(1, 2))
    assert still.sum() >= 6  # the camera stops (exactly) for several frames
    assert (~still).sum() >= 30
    # speeds stay under the handheld limits (0.5 m/s at 30 fps)
    assert np.linalg.norm(np.diff(hand.T_wc[:, :3, 3], axis=0), axis=1).max() <= 0.5 / 30 + 1e-9


def test_tartanair_writer_round_trip(seq, tmp_path):
    write_tartanair(seq, tmp_path / "ta")
    src = open_input(tmp_path / "ta", crop_multiple=1)
    assert src.name == "tartanair" and len(src) == N
    assert np.allclose(src.intrinsics, seq.intrinsics)
    ts, T = src.ground_truth()
    assert np.abs(T - seq.T_wc).max() < 1e-12  # NED on disk, OpenCV after reading
    assert np.allclose(ts, seq.timestamps)
    f = src[5]
    assert np.array_equal(f.image, seq.images[5]) and np.array_equal(f.depth, seq.depths[5])
    raw = np.loadtxt(tmp_path / "ta" / "pose_left.txt")
    # NED on disk: the camera's forward axis (NED x) is the OpenCV z axis
    from scipy.spatial.transform import Rotation
    fwd_ned = Rotation.from_quat(raw[0, 3:]).as_matrix()[:, 0]
    assert np.allclose(fwd_ned[[1, 2, 0]], seq.T_wc[0, :3, 2], atol=1e-9)
    assert (tmp_path / "ta" / "scene_mesh.ply").is_file()


def test_video_writer_round_trip(seq, tmp_path):
    path = write_video(seq, tmp_path / "vid")
    assert path.suffix == ".mkv"
    src = open_input(tmp_path / "vid", crop_multiple=1)
    assert src.name == "video" and len(src) == N
    assert np.allclose(src.intrinsics, seq.intrinsics) and not src.intrinsics_guessed
    for f in src:
        assert np.array_equal(f.image, seq.images[f.index])
        assert np.allclose(f.T_wc, seq.T_wc[f.index], atol=1e-12)
        assert abs(f.timestamp - seq.timestamps[f.index]) < 1e-9


def test_image_folder_textures_and_motion_blur(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"t{i}.jpg"), rng.integers(0, 256, (64, 80, 3), dtype=np.uint8))
    kw = dict(frames=4, height=48, width=64, seed=6, noise_sigma=0.0)
    proc = render_sequence(SynthConfig(**kw))
    img = render_sequence(SynthConfig(texture_dir=str(tmp_path), image_texture_fraction=1.0, **kw))
    assert np.array_equal(proc.depths, img.depths)  # same scene and trajectory, other textures
    assert np.abs(proc.images.astype(int) - img.images).mean() > 10
    blur = render_sequence(SynthConfig(motion_blur=4, shutter=1.0, trajectory="rotation", **kw))
    sharp = render_sequence(SynthConfig(trajectory="rotation", **kw))
    assert np.array_equal(blur.depths, sharp.depths) and np.array_equal(blur.T_wc, sharp.T_wc)
    assert _grad(blur.images[2])[0] < _grad(sharp.images[2])[0]  # blur removes gradient


def test_consistent_with_geometry_reproject(seq):
    """The geometry module's reprojection (world-to-camera lie poses, inverse depth) maps frame i's
    pixels to where frame j sees the same surface (depth of j agrees)."""
    import torch

    from stvo.data.poses import matrix_to_quat
    from stvo.geom.projective import reproject

    t, q = matrix_to_quat(np.linalg.inv(seq.T_wc))
    poses_cw = torch.from_numpy(np.concatenate([t, q], 1))
    disps = torch.from_numpy(1.0 / seq.depths.astype(np.float64))
    K = torch.from_numpy(np.tile(seq.intrinsics, (N, 1)))
    ii, jj = torch.tensor([0, 5, 9]), torch.tensor([3, 1, 11])
    rep = reproject(poses_cw, disps, K, ii, jj)
    for e in range(3):
        i, j = int(ii[e]), int(jj[e])
        X, _ = _backproject(seq.depths[i], seq.intrinsics, seq.T_wc[i])
        u, v, z = _project(X, seq.intrinsics, seq.T_wc[j])
        c = rep.coords[e].numpy().reshape(-1, 2)
        assert np.abs(c[:, 0] - u).max() < 1e-6 and np.abs(c[:, 1] - v).max() < 1e-6
        inside = (u > 0) & (u < W - 1) & (v > 0) & (v < H - 1)
        dj = cv2.remap(seq.depths[j], u.astype(np.float32).reshape(H, W), v.astype(np.float32).reshape(H, W),
                       cv2.INTER_NEAREST).reshape(-1)
        assert np.mean(np.abs(dj - z)[inside] / z[inside] < 0.01) > 0.85


@pytest.mark.parametrize("scene,traj", [("room", "handheld"), ("corridor", "forward"), ("room", "rotation")])
def test_optical_flow_recovers_ground_truth_flow(scene, traj):
    """Independent texture check: OpenCV's DIS flow between frames i and i+2 matches the flow
    induced by the rendered depth and poses (median end-point error well under a pixel)."""
    s = render_sequence(SynthConfig(scene=scene, trajectory=traj, frames=5, height=120, width=160, seed=1))
    K, (h, w) = s.intrinsics, s.depths.shape[1:]
    X, _ = _backproject(s.depths[0], K, s.T_wc[0])
    u, v, _ = _project(X, K, s.T_wc[2])
    x, y = np.meshgrid(np.arange(w), np.arange(h))
    gt = np.stack([u.reshape(h, w) - x, v.reshape(h, w) - y], -1)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (s.images[0], s.images[2])]
    flow = dis.calc(grey[0], grey[1], None)
    inside = ((u > 2) & (u < w - 3) & (v > 2) & (v < h - 3)).reshape(h, w)
    epe = np.linalg.norm(flow - gt, axis=-1)[inside]
    zero = np.linalg.norm(gt, axis=-1)[inside]
    assert np.median(epe) < 0.3 and np.median(epe) < 0.1 * np.median(zero)
