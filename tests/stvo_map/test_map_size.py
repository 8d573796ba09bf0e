"""MVS / fusion at their own pixel budget (stvo_map.fusion.map_size, ``fuse --mvs-size``)."""
from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh
from stvo.geom.projective import scale_intrinsics
from stvo_map.cli import main
from stvo_map.quality.map_metrics import evaluate_map
from stvo_map.fusion.map_size import MVS_PIXEL_BUDGET, map_size, parse_mvs_size, resize_keyframes


def test_parse_mvs_size():
    assert parse_mvs_size("auto") == MVS_PIXEL_BUDGET == 320 * 240
    assert parse_mvs_size("160x120") == 19200 and parse_mvs_size("50000") == 50000
    assert parse_mvs_size("native") is None
    for bad in ("big", "10x10", "0", "1x2x3"):
        with pytest.raises(InputError, match="mvs-size"):
            parse_mvs_size(bad)


def test_map_size_keeps_small_keyframes_and_shrinks_large_ones():
    assert map_size((240, 320), MVS_PIXEL_BUDGET) is None  # at the budget: kept
    w, h = map_size((1920, 1080), MVS_PIXEL_BUDGET)  # a portrait 1080x1920 keyframe
    assert h > w and w % 8 == 0 and h % 8 == 0 and w * h <= MVS_PIXEL_BUDGET
    assert map_size((1920, 1080), None) is None


def test_resized_keyframes_back_project_onto_the_same_plane(kf_from_depth):
    """A slanted plane's exact depth, resized: every back-projected pixel (new intrinsics) lies on
    the plane within the half-pixel of nearest sampling; depth values are original ones (no blend)."""
    H, W, K = 240, 320, np.array([250.0, 250.0, 159.5, 119.5])
    n, d = np.array([0.3, -0.2, 1.0]), 2.0  # plane n . X = d in the camera frame
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[2]) / K[0], (v - K[3]) / K[1], np.ones_like(u, float)], -1)
    depth = (d / (rays @ n)).astype(np.float32)
    img = np.random.default_rng(0).integers(0, 256, (1, H, W, 3), dtype=np.uint8)
    kfs = kf_from_depth(img, depth[None], np.eye(4)[None], K, np.zeros(1), np.zeros(1, np.int64))
    small = resize_keyframes(kfs, (160, 120))
    assert small.image_size == (120, 160) and small.images.shape == (1, 120, 160, 3) and small.disps.shape == (1, 15, 20)
    assert np.allclose(small.intrinsics[0], scale_intrinsics(K, 0.5, 0.5))
    assert np.isin(small.disps_up, kfs.disps_up).all()  # nearest samples only
    k = small.intrinsics[0]
    u2, v2 = np.meshgrid(np.arange(160), np.arange(120))
    z = 1.0 / small.disps_up[0]
    X = np.stack([(u2 - k[2]) / k[0] * z, (v2 - k[3]) / k[1] * z, z], -1)
    resid = np.abs(X @ n - d) / d
    # one original pixel of the plane's depth gradient bounds the sampling error
    slope = np.abs(np.diff(depth, axis=1)).max() + np.abs(np.diff(depth, axis=0)).max()
    assert resid.max() < slope / depth.min()
    wrong = X.copy()
    wrong[..., 0] = (u2 - K[2] / 2) / k[0] * z  # principal point halved naively: off the plane
    assert (np.abs(wrong @ n - d) / d).max() > 3 * resid.max()


def test_fuse_at_the_mvs_budget(tmp_path, synth_scene):
    run = tmp_path / "run"
    synth_scene.kfs.save(run / "keyframes.npz")  # 120x160 keyframes with exact depth
    assert main(["fuse", str(run), "--formats", "ply", "--no-progress", "--mvs-size", "80x60"]) == 0
    summary = json.loads((run / "map" / "map.json").read_text())
    assert summary["map_size"] == {"budget": 4800, "size": [80, 56], "resized": True}
    om = o3d.io.read_triangle_mesh(str(run / "map" / "mesh.ply"))
    gt = Mesh(synth_scene.seq.mesh_vertices, synth_scene.seq.mesh_faces)
    m = evaluate_map(Mesh(np.asarray(om.vertices), np.asarray(om.triangles)), reference_mesh=gt, threshold=0.05,
                     n_samples=20_000)
    assert m.precision > 0.9  # the smaller keyframes still fuse the scene
    assert main(["fuse", str(run), "--formats", "ply", "--no-progress"]) == 0  # default budget: 120x160 is under it
    assert json.loads((run / "map" / "map.json").read_text())["map_size"]["resized"] is False
