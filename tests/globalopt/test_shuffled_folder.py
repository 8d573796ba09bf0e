"""``stvo-map run --order retrieval`` on a shuffled image folder, end to end (subprocesses, real
files): a rendered hand-held sequence written under random names gives one model, every frame posed
at its own name and time, as accurate as the same frames in capture order; in name order the VO
breaks."""
from __future__ import annotations


import cv2
import numpy as np
import pytest

from stvo.data import write_tum
from stvo.data.synthetic import SynthConfig, render_sequence
from stvo.io.run_dir import RunDir
from tests.globalopt.conftest import HALF_RES, run_cli

SIZE = (120, 160)  # (H, W)
N_FRAMES = 40
# rendered at 5 frames/s: the generator's speed limits per second make steps of several centimetres
# and degrees per frame, so that frames far apart in the capture overlap little
FPS = 5.0
FOLDER_FPS = 30.0  # an image folder's timestamps: index / 30 (stvo.data.image_folder.DEFAULT_FPS)


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """The sequence as an ordered folder and as a shuffled one (frame k named ``img_{perm[k]}``), each
    with its ground truth at the folder's timestamps (row r: the image r-th in name order)."""
    root = tmp_path_factory.mktemp("shuffled")
    seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=N_FRAMES, height=SIZE[0],
                                      width=SIZE[1], seed=3, fps=FPS))
    perm = np.random.default_rng(5).permutation(N_FRAMES)
    (root / "ordered").mkdir()
    (root / "shuffled").mkdir()
    for k, im in enumerate(seq.images):
        cv2.imwrite(str(root / "ordered" / f"frame_{k:04d}.png"), im)
        cv2.imwrite(str(root / "shuffled" / f"img_{perm[k]:04d}.png"), im)
    t = np.arange(N_FRAMES) / FOLDER_FPS
    capture_of_name = np.argsort(perm)  # the image r-th in name order is capture frame capture_of_name[r]
    write_tum(root / "gt_ordered.txt", t, seq.T_wc)
    write_tum(root / "gt_shuffled.txt", t, seq.T_wc[capture_of_name])
    fx, fy, cx, cy = seq.intrinsics
    return root, f"{fx},{fy},{cx},{cy}", seq.T_wc, capture_of_name


def _run(folder, intr, gt, out, *extra) -> RunDir:
    res = run_cli("run", folder, "--out", out, "--intrinsics", intr, "--matcher", "dis", "--device", "cpu", "--quiet",
               "--gt", gt, *HALF_RES, *extra)
    assert res.returncode == 0, res.stderr
    return RunDir(out)


def test_shuffled_folder_one_model(folders, tmp_path):
    root, intr, T_gt, capture_of_name = folders
    ordered = _run(root / "ordered", intr, root / "gt_ordered.txt", tmp_path / "ordered").read_info()
    run = _run(root / "shuffled", intr, root / "gt_shuffled.txt", tmp_path / "retrieval", "--order", "retrieval")
    info = run.read_info()
    # in name order, the VO alone (the global optimization relocalizes much of it, at a cost)
    by_name = _run(root / "shuffled", intr, root / "gt_shuffled.txt", tmp_path / "name", "--no-global-opt").read_info()
    ate_ordered = ordered["ate"]["rmse"]

    # in name order the VO loses track: lost frames, a wrong trajectory
    assert sum(b["state"] == "lost" for b in by_name["tracking_breaks"]) >= 2
    assert by_name["ate"]["rmse"] > 5 * ate_ordered, (by_name["ate"]["rmse"], ate_ordered)

    # ordered by retrieval: one chain of verified pairs, one segment, no break, every frame posed
    fo = info["frame_order"]
    assert fo["method"] == "retrieval" and fo["components"] == [N_FRAMES] and fo["breaks"] == []
    assert sorted(fo["order"]) == list(range(N_FRAMES))
    assert not info["tracking_breaks"]
    assert info["global_opt"]["segments_vo"] == 1 and info["global_opt"]["segments"] == 1
    assert info["frames"] == N_FRAMES
    # the chain's neighbours are neighbours in the capture
    capture = capture_of_name[np.asarray(fo["order"])]
    assert np.abs(np.diff(capture)).max() <= 2, capture
    # as accurate as the capture order (5 times worse in name order, above)
    assert info["ate"]["rmse"] <= 1.1 * ate_ordered + 1e-3, (info["ate"]["rmse"], ate_ordered)

    # the files keep the images' own names and times: row r of the trajectory is the r-th image by name
    t, T = run.read_trajectory()
    assert np.allclose(t, np.arange(N_FRAMES) / FOLDER_FPS) and np.isfinite(T).all()
    assert fo["names"] == [f"img_{p:04d}.png" for p in fo["order"]]
    kfs = run.load_keyframes()
    assert np.all(np.diff(kfs.frame_index) > 0)
    assert np.allclose(kfs.timestamps, t[kfs.frame_index])
    assert np.allclose(kfs.T_wc[:, :3, 3], T[kfs.frame_index, :3, 3], atol=1e-5)
    assert np.array_equal(kfs.source_index, kfs.frame_index)  # the whole folder: source index = row
    # each keyframe's image is the image of its own name
    for k in (0, len(kfs) - 1):
        name = f"img_{kfs.source_index[k]:04d}.png"
        assert np.array_equal(kfs.images[k], cv2.imread(str(root / "shuffled" / name)))


def test_order_is_for_image_folders(tmp_path):
    """``--order retrieval`` on a video is bad input (InputError: the command's one line, exit 2),
    found by the frames stage before anything is written; an unknown order too."""
    from stvo.errors import InputError
    from stvo_map.pipeline import FramesOptions, frames

    seq = render_sequence(SynthConfig(frames=4, height=SIZE[0], width=SIZE[1], seed=1))
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (SIZE[1], SIZE[0]))
    for im in seq.images:
        w.write(im)
    w.release()
    with pytest.raises(InputError, match="image folders"):
        frames(FramesOptions(str(video), order="retrieval", quiet=True))
    with pytest.raises(InputError, match="--order"):
        frames(FramesOptions(str(video), order="time"))
    assert frames(FramesOptions(str(video))).order is None
