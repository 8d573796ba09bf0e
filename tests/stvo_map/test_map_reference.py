"""Map metrics against a dataset's ground truth: the reference cloud from a TUM RGB-D folder (written
here from the synthetic generator, depth in TUM's 5000-per-metre uint16 PNGs) and
``stvo-map fuse RUN_DIR --reference INPUT``."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stvo.data import open_input
from stvo.data.calib import write_calib
from stvo.data.trajectory_io import write_tum
from stvo.errors import EXIT_USAGE, InputError
from stvo_map.cli import main
from stvo.geom.mesh_types import Mesh
from stvo_map.quality.map_metrics import point_to_mesh_distance, reference_from_source, reference_points_from_depth

TUM_DEPTH_SCALE = 5000.0  # TUM RGB-D: depth PNG value / 5000 = metres
T0 = 1305031102.175304  # a TUM-like first timestamp (fr1/xyz)
DEPTH_STAMP_OFFSET = 0.004  # depth stamps near, not equal to, the RGB stamps (as in TUM)


def _write_tum_rgbd(seq, root):
    """``seq`` in TUM RGB-D layout: rgb/ + depth/ (uint16, 5000 per metre), rgb.txt, depth.txt,
    groundtruth.txt (TUM trajectory), calib.txt. Returns the RGB timestamps and the quantised depths."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    t_rgb = T0 + seq.timestamps
    rgb_lines, depth_lines = ["# color images", "# timestamp filename"], ["# depth maps", "# timestamp filename"]
    depths = []
    for i, (img, d) in enumerate(zip(seq.images, seq.depths)):
        td = t_rgb[i] + DEPTH_STAMP_OFFSET
        raw = np.round(d * TUM_DEPTH_SCALE)
        raw = np.where((raw > 0) & (raw <= 65535), raw, 0).astype(np.uint16)  # beyond 13.1 m: no depth
        assert cv2.imwrite(str(root / "rgb" / f"{t_rgb[i]:.6f}.png"), img)
        assert cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), raw)
        rgb_lines.append(f"{t_rgb[i]:.6f} rgb/{t_rgb[i]:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        depths.append(raw.astype(np.float32) / TUM_DEPTH_SCALE)
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    write_tum(root / "groundtruth.txt", t_rgb, seq.T_wc)
    write_calib(root / "calib.txt", seq.intrinsics)
    return t_rgb, np.stack(depths)


@pytest.fixture(scope="module")
def tum_scene(tmp_path_factory, synth_scene):
    root = tmp_path_factory.mktemp("tum") / "rgbd_dataset_synthetic_room"
    t_rgb, depths = _write_tum_rgbd(synth_scene.seq, root)
    return root, t_rgb, depths


def test_reference_from_tum_source_lies_on_the_scene(tum_scene, synth_scene):
    root, t_rgb, depths = tum_scene
    seq = synth_scene.seq
    gt_mesh = Mesh(seq.mesh_vertices, seq.mesh_faces)
    src = open_input(root)
    assert src.name == "tum" and src.has_depth and src.has_ground_truth

    ref = reference_from_source(src, stride=2, max_frames=5, pixel_stride=2)
    # every 2nd of 40 frames = 20, 5 of them evenly spread: positions 0, 5, 10, 14, 19
    expect = np.array([0, 10, 20, 28, 38])
    assert np.array_equal(ref.source_index, expect)
    np.testing.assert_allclose(ref.timestamps, t_rgb[expect])
    np.testing.assert_allclose(ref.T_wc, seq.T_wc[expect], atol=1e-6)
    # the same cloud as back-projecting the written depths with the generator's poses and camera
    direct = reference_points_from_depth(depths[expect], seq.T_wc[expect], seq.intrinsics, stride=2)
    assert ref.points.shape == direct.shape and ref.pixel_stride == 2
    np.testing.assert_allclose(ref.points, direct, atol=1e-5)
    # and on the generator's surface (0.1 mm depth quantisation)
    assert np.percentile(point_to_mesh_distance(ref.points, gt_mesh), 99) < 1e-3

    # a source with its own start / stride: frames and poses are looked up by raw frame number
    ref2 = reference_from_source(open_input(root, start=5, stride=3), max_frames=None, depth_max=4.0)
    assert np.array_equal(ref2.source_index, np.arange(5, 40, 3))
    assert ref2.pixel_stride == 1  # 160 x 120 < REFERENCE_PIXELS_PER_FRAME
    assert np.percentile(point_to_mesh_distance(ref2.points, gt_mesh), 99) < 1e-3
    assert len(ref2.points) == int(((depths[5::3] > 0) & (depths[5::3] <= 4.0)).sum())
    # a time range keeps the frames inside it
    ref3 = reference_from_source(src, time_range=(t_rgb[10] - 1e-3, t_rgb[12] + 1e-3))
    assert np.array_equal(ref3.source_index, [10, 11, 12])

    with pytest.raises(InputError, match="no ground-truth depth"):
        reference_from_source(open_input(root, depth=False))
    with pytest.raises(InputError, match="no frame in the time range"):
        reference_from_source(src, time_range=(0.0, 1.0))


def _vo_frame_run(tmp_path, kf_from_depth, root, s=0.5):
    """A run folder whose keyframes are the TUM frames (every 2nd) with GT depth and poses moved
    into an arbitrary "VO frame" by a similarity (scale s): what a perfect monocular VO gives."""
    src = open_input(root)
    frames = [src[i] for i in range(0, len(src), 2)]
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    t = np.array([0.7, -1.1, 2.0])
    T = np.stack([f.T_wc for f in frames])
    T_vo = T.copy()
    T_vo[:, :3, :3] = R @ T[:, :3, :3]
    T_vo[:, :3, 3] = s * T[:, :3, 3] @ R.T + t
    kfs = kf_from_depth(np.stack([f.image for f in frames]), s * np.stack([f.depth for f in frames]), T_vo,
                        frames[0].intrinsics, [f.timestamp for f in frames], np.arange(len(frames)))
    run = tmp_path / "run"
    kfs.save(run / "keyframes.npz")
    return run, s


def test_fuse_reference_cli_reports_map_metrics(tmp_path, tum_scene, kf_from_depth, capsys):
    root = tum_scene[0]
    run, s = _vo_frame_run(tmp_path, kf_from_depth, root)
    rc = main(["fuse", str(run), "--reference", str(root), "--formats", "ply", "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    m = json.loads((run / "map" / "map.json").read_text())["metrics"]
    assert m["alignment"]["scale"] == pytest.approx(1 / s, rel=1e-6)
    assert m["alignment"]["keyframe_rmse"] < 1e-6 and m["alignment"]["matched_keyframes"] == 20
    assert m["reference"]["format"] == "tum" and m["reference"]["frames"] == 39  # frames 0..38
    for key in ("mesh", "points"):
        for name in ("accuracy", "completeness", "chamfer", "precision", "recall", "fscore"):
            assert np.isfinite(m[key][name]), (key, name)
        assert m[key]["fscore"] >= 0.9, (key, m[key])
        assert m[key]["accuracy"] < 0.3 * m["threshold"]  # metres, after the Sim(3) alignment
    assert "F-score" in out and f"{m['mesh']['fscore']:.3f}" in out

    # an explicit threshold in metres is used (a much tighter one lowers precision), and
    # --reference-frames caps the ground-truth frames
    assert main(["fuse", str(run), "--reference", str(root), "--reference-threshold", "0.002",
                 "--reference-frames", "8", "--formats", "ply", "--no-progress"]) == 0
    tight = json.loads((run / "map" / "map.json").read_text())["metrics"]
    assert tight["threshold"] == pytest.approx(0.002) and tight["reference"]["frames"] == 8
    assert tight["mesh"]["precision"] < m["mesh"]["precision"]


def test_fuse_reference_errors(tmp_path, tum_scene, kf_from_depth, capsys):
    root = tum_scene[0]
    run, _ = _vo_frame_run(tmp_path, kf_from_depth, root)
    assert main(["fuse", str(run), "--reference-threshold", "0.01", "--no-progress"]) == EXIT_USAGE
    assert "need --reference" in capsys.readouterr().err
    # a reference without depth (the same frames as a plain image folder)
    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "000000.png").write_bytes((root / "rgb" / sorted((root / "rgb").iterdir())[0].name).read_bytes())
    write_calib(tmp_path / "images" / "calib.txt", [100.0, 100.0, 79.5, 59.5])
    assert main(["fuse", str(run), "--reference", str(tmp_path / "images"), "--no-progress"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "no ground-truth depth" in err and len(err.strip().splitlines()) == 1
    assert not (run / "map").exists()  # nothing written
