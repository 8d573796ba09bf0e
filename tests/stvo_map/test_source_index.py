"""Keyframes of a strided / offset run (``source_index = 3 * frame_index + 5``) are looked up in
dataset ground truth and COLMAP models by their raw frame number, and both COLMAP exports (keyframe
model, COLMAP SfM) name the same frame the same way."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stvo.data import open_input
from stvo.data.synthetic import write_tartanair
from stvo.data.trajectory_io import write_kitti
from stvo.vo.keyframe_set import KeyframeSet
from stvo_map.export.colmap import ColmapExportConfig, image_names, read_colmap_poses, write_colmap
from stvo_map.fusion.tsdf import scale_keyframes
from stvo_map.quality.metric_scale import reference_poses, scale_from_reference

START, STRIDE, N_KF = 5, 3, 10  # raw frames 5, 8, ..., 32 of the 40-frame synthetic sequence


def _strided_keyframes(synth_scene, kf_from_depth) -> KeyframeSet:
    """Keyframes at raw frames START + STRIDE * i, numbered 0..N_KF-1 in the tracked stream."""
    seq = synth_scene.seq
    raw = START + STRIDE * np.arange(N_KF)
    kfs = kf_from_depth(seq.images[raw], seq.depths[raw], seq.T_wc[raw], seq.intrinsics, seq.timestamps[raw],
                        np.arange(N_KF))
    kfs = replace(kfs, source_index=raw)
    assert np.array_equal(kfs.source_index, 3 * kfs.frame_index + 5)
    return kfs


def test_kitti_ground_truth_is_looked_up_by_raw_frame_number(tmp_path, synth_scene, kf_from_depth):
    seq = synth_scene.seq
    gt = tmp_path / "poses.txt"
    write_kitti(gt, seq.T_wc)  # one row per raw frame 0..39, no timestamps
    half = scale_keyframes(_strided_keyframes(synth_scene, kf_from_depth), 0.5)
    idx, T = reference_poses(half, gt)
    assert np.array_equal(idx, np.arange(N_KF))
    np.testing.assert_allclose(T, seq.T_wc[START + STRIDE * np.arange(N_KF)], atol=1e-9)
    assert scale_from_reference(half, gt) == pytest.approx(2.0, rel=1e-6)


def test_colmap_model_is_matched_by_raw_frame_number(tmp_path, synth_scene, kf_from_depth):
    seq = synth_scene.seq
    # a metric-x3 COLMAP model of every raw frame, images named by raw frame number 000000..000039
    every = kf_from_depth(seq.images, seq.depths, seq.T_wc, seq.intrinsics, seq.timestamps, np.arange(len(seq.T_wc)))
    write_colmap(tmp_path / "colmap", scale_keyframes(every, 3.0), config=ColmapExportConfig(write_images=False))
    poses = read_colmap_poses(tmp_path / "colmap" / "sparse" / "0")
    assert len(poses) == len(seq.T_wc) and "000039.png" in poses

    half = scale_keyframes(_strided_keyframes(synth_scene, kf_from_depth), 0.5)
    assert image_names(half) == [f"{START + STRIDE * i:06d}.png" for i in range(N_KF)]
    idx, T = reference_poses(half, tmp_path / "colmap")
    assert np.array_equal(idx, np.arange(N_KF))
    np.testing.assert_allclose(T[:, :3, 3], 3.0 * seq.T_wc[START + STRIDE * np.arange(N_KF), :3, 3], atol=1e-6)
    assert scale_from_reference(half, tmp_path / "colmap") == pytest.approx(6.0, rel=1e-6)


def test_keyframe_export_and_colmap_sfm_name_frames_alike(tmp_path, synth_scene):
    """The keyframe COLMAP export and the SfM input of ``colmap-check`` give a frame one name."""
    from stvo_map.colmap.sfm import _frames_to_folder

    root = write_tartanair(synth_scene.seq, tmp_path / "tartan")
    src = open_input(root, start=START, stride=STRIDE, end=START + STRIDE * N_KF)
    frames = list(src)
    sfm_dir = tmp_path / "sfm_images"
    sfm_dir.mkdir()
    sfm_names, *_ = _frames_to_folder(frames, sfm_dir, progress=False, total=len(frames))

    # keyframes as the VO writes them: frame_index = position in the tracked stream,
    # source_index = the Frame's raw number
    K = len(frames)
    disps = np.stack([np.where(f.depth > 0, 1.0 / np.maximum(f.depth, 1e-6), 0.0) for f in frames]).astype(np.float32)
    kfs = KeyframeSet(
        timestamps=[f.timestamp for f in frames], frame_index=[f.index for f in frames],
        source_index=[f.source_index for f in frames], T_wc=np.stack([f.T_wc for f in frames]),
        intrinsics=np.stack([f.intrinsics for f in frames]), disps=disps[:, ::8, ::8], disps_up=disps,
        confidence=np.ones_like(disps), images=np.stack([f.image for f in frames]))
    assert np.array_equal(kfs.frame_index, np.arange(K))
    assert image_names(kfs) == sfm_names == [f"{START + STRIDE * i:06d}.png" for i in range(K)]
    write_colmap(tmp_path / "colmap", kfs)
    assert sorted(p.name for p in (tmp_path / "colmap" / "images").iterdir()) == sorted(sfm_names)
    # same pixels under the same name in both folders
    import cv2

    for name in sfm_names[:2]:
        assert np.array_equal(cv2.imread(str(sfm_dir / name)), cv2.imread(str(tmp_path / "colmap" / "images" / name)))
