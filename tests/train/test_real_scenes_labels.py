"""Label folders in training (stvo.train.real_scenes: ``kind: labels``, ``depth_labels`` on KITTI):
the labels become the clips' flow targets, the frames trained are recorded, validation frames never train."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from stvo.errors import InputError
from stvo.io.label_dir import read_labels
from stvo.train.clips import make_clip, step_rng
from stvo.train.config import DataConfig
from stvo.train.losses import gt_flow
from stvo.train.real_scenes import _graph_cache, load_real_scene, parse_entries, trained_frames, val_frames

REPO = Path(__file__).resolve().parents[2]
WARM_CONFIG = REPO / "configs" / "train" / "real_labels.yaml"
FRAMES, H, W = 16, 120, 160


@pytest.fixture(scope="module")
def label_folder(tmp_path_factory):
    from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair
    from stvo_map.labels import LabelOptions, make_labels

    root = tmp_path_factory.mktemp("labels")
    seq = render_sequence(SynthConfig(frames=FRAMES, height=H, width=W, seed=1))
    scene = write_tartanair(seq, root / "scene")
    make_labels(scene, root / "lab", LabelOptions(crop_hw=(30, 40), progress=False))
    return root / "lab", seq, scene


def test_labels_entry_reads_the_capture_from_its_folder(label_folder, tmp_path):
    from stvo_map.labels.sequence import load_sequence

    lab_dir, seq, scene = label_folder
    lab = read_labels(lab_dir)
    (e,) = parse_entries([{"name": "cap", "kind": "labels", "path": str(lab_dir), "train": [0, 10], "val": [10, 16]}],
                         "/nowhere")
    assert e.path == lab_dir  # a label folder is not under real_root
    tr = load_real_scene(e, "train", (30, 40), tmp_path)
    va = load_real_scene(e, "val", (30, 40), tmp_path)
    assert tr.frame_ids.tolist() == list(range(10)) and va.frame_ids.tolist() == list(range(10, 16))
    np.testing.assert_array_equal(tr.depths, lab.depths[:10])
    np.testing.assert_allclose(tr.T_wc, seq.T_wc[:10], atol=1e-6)
    # 120x160 frames stored at 60x80 for a 30x40 crop: the source images resized as the labels were made
    assert tr.images.shape[1:3] == lab.size == (H // 2, W // 2)
    np.testing.assert_array_equal(tr.images, load_sequence(scene, end=10, crop_hw=(30, 40), progress=False).images)
    np.testing.assert_allclose(tr.intrinsics, lab.intrinsics)
    assert trained_frames([tr]) == {"cap": list(range(10))}
    assert not set(trained_frames([tr])["cap"]) & set(val_frames([e])["cap"])
    # a clip of it has flow targets where it has labels, none elsewhere
    cfg = DataConfig(image_size=[30, 40], clip_frames=3, flow_min=0.0, flow_max=1.0)
    clip = make_clip([tr], step_rng(0, 0, 0), cfg, augment=False)
    _, valid = gt_flow(clip.poses_gt, clip.disps_gt, clip.intrinsics, clip.ii, clip.jj)
    assert float(valid.sum()) > 0
    assert float((valid * (clip.disps_gt[clip.ii] == 0)).sum()) == 0
    # another labelling of the folder is another cache entry
    key = _graph_cache(tmp_path, e, tr.frame_ids, tr.images.shape[1:3])
    rec = lab_dir / "labels.json"
    rec.write_text(rec.read_text().replace('"stride": 1', '"stride": 1 '))
    try:
        assert _graph_cache(tmp_path, e, tr.frame_ids, tr.images.shape[1:3]) != key
    finally:
        rec.write_text(rec.read_text().replace('"stride": 1 ', '"stride": 1'))


def test_label_entries_are_checked(label_folder, tmp_path):
    lab_dir, _, _ = label_folder
    with pytest.raises(InputError, match="depth_labels"):
        parse_entries([{"name": "p", "kind": "tartanair", "path": "x", "train": [0, 5], "depth_labels": str(lab_dir)}],
                      "/data")
    (e,) = parse_entries([{"name": "cap", "kind": "labels", "path": str(lab_dir), "train": [20, 30]}], "/nowhere")
    with pytest.raises(InputError, match="0 train frames"):
        load_real_scene(e, "train", (30, 40), tmp_path)
    (k,) = parse_entries([{"name": "k", "kind": "kitti", "path": "kitti/sequences/07", "train": [0, 10],
                           "depth_labels": "outputs/labels/kitti_07"}], "/data")
    assert k.depth_labels == Path("outputs/labels/kitti_07") and k.path == Path("/data/kitti/sequences/07")


def test_warm_config_labels_train_only_training_frames():
    raw = yaml.safe_load(WARM_CONFIG.read_text())["data"]
    entries = {e.name: e for e in parse_entries(raw["real"], raw.get("real_root", "../shared/data"))}
    assert entries["kitti_07"].depth_labels is not None and entries["kitti_07"].train == (0, 160)
    assert entries["kitti_06"].train is None and entries["kitti_06"].depth_labels is None
    labels = [e for e in entries.values() if e.kind == "labels"]
    assert labels and all(e.val is None for e in labels)


def test_kitti_depth_labels_become_flow_targets(shared_data, tmp_path):
    from stvo_map.labels import LabelOptions, make_labels

    seq = shared_data / "kitti" / "sequences" / "07"
    out = tmp_path / "k07"
    make_labels(seq, out, LabelOptions(end=8, progress=False))
    (e,) = parse_entries([{"name": "kitti_07", "kind": "kitti", "path": "kitti/sequences/07", "train": [0, 8],
                           "depth_labels": str(out)}], str(shared_data))
    s = load_real_scene(e, "train", (120, 160), tmp_path)
    lab = read_labels(out)
    assert s.images.shape[1:3] == lab.size and (s.depths > 0).mean() > 0.01
    np.testing.assert_array_equal(s.depths, lab.depths)
    clip = make_clip([s], step_rng(0, 0, 0), DataConfig(image_size=[120, 160], clip_frames=3, flow_min=0.0,
                                                         flow_max=1.0), augment=False)
    _, valid = gt_flow(clip.poses_gt, clip.disps_gt, clip.intrinsics, clip.ii, clip.jj)
    assert float(valid.sum()) > 0
    # labels for another crop do not fit the stored frames
    with pytest.raises(InputError, match="remake them"):
        load_real_scene(e, "train", (96, 128), tmp_path)
