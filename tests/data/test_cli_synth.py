"""``stvo-map synth``: outputs readable by the readers; bad input -> one line, exit code 2."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from stvo.data import open_input
from stvo.data.synthetic import SynthConfig, render_sequence
from stvo_map.cli import main

ARGS = ["--frames", "5", "--width", "64", "--height", "48", "--seed", "3"]


def test_synth_tartanair_output_matches_library(tmp_path):
    assert main(["synth", "--out", str(tmp_path / "o"), "--scene", "corridor", *ARGS]) == 0
    src = open_input(tmp_path / "o", crop_multiple=1)
    ref = render_sequence(SynthConfig(scene="corridor", frames=5, width=64, height=48, seed=3))
    assert src.name == "tartanair" and len(src) == 5
    assert np.array_equal(src[4].image, ref.images[4]) and np.array_equal(src[4].depth, ref.depths[4])
    assert np.abs(src.ground_truth()[1] - ref.T_wc).max() < 1e-12
    cfg = json.loads((tmp_path / "o" / "synth_config.json").read_text())
    assert cfg["scene"] == "corridor" and cfg["seed"] == 3


def test_synth_video_output(tmp_path):
    assert main(["synth", "--out", str(tmp_path / "v"), "--video", *ARGS]) == 0
    src = open_input(tmp_path / "v", crop_multiple=1)
    ref = render_sequence(SynthConfig(frames=5, width=64, height=48, seed=3))
    assert src.name == "video" and len(src) == 5 and src.has_ground_truth
    assert all(np.array_equal(f.image, ref.images[f.index]) for f in src)  # FFV1: lossless


def test_synth_bad_input_exit_2_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    assert main(["synth", "--out", str(tmp_path / "file"), *ARGS]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"stvo-map synth: error: output path {tmp_path / 'file'} exists and is not a folder"]
    (tmp_path / "empty").mkdir()
    assert main(["synth", "--out", str(tmp_path / "o"), "--textures", str(tmp_path / "empty"), *ARGS]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no images in texture folder" in err[0]


def test_synth_rewrite_replaces_the_folder_as_a_whole(tmp_path):
    """5 frames, then 3 frames, then a video, then TartanAir again into one folder: no stale files."""
    out = tmp_path / "o"
    tartan = {"image_left", "depth_left", "pose_left.txt", "times.txt", "calib.txt", "scene_mesh.ply",
              "synth_config.json"}
    assert main(["synth", "--out", str(out), *ARGS]) == 0
    assert main(["synth", "--out", str(out), "--frames", "3", *ARGS[2:]]) == 0
    src = open_input(out, crop_multiple=1)  # stale 5-frame files: "times.txt has 3 timestamps for 5 images"
    assert src.name == "tartanair" and len(src) == 3
    assert {p.name for p in out.iterdir()} == tartan
    assert sorted(p.name for p in (out / "image_left").iterdir()) == [f"{i:06d}_left.png" for i in range(3)]
    assert sorted(p.name for p in (out / "depth_left").iterdir()) == [f"{i:06d}_left_depth.npy" for i in range(3)]
    assert main(["synth", "--out", str(out), "--video", *ARGS]) == 0
    assert {p.name for p in out.iterdir()} == {"video.mkv", "calib.txt", "groundtruth.txt", "scene_mesh.ply",
                                               "synth_config.json"}
    src = open_input(out, crop_multiple=1)
    assert src.name == "video" and len(src) == 5
    assert main(["synth", "--out", str(out), *ARGS]) == 0  # a stale video.mkv would be detected as video
    src = open_input(out, crop_multiple=1)
    assert src.name == "tartanair" and len(src) == 5 and {p.name for p in out.iterdir()} == tartan
    assert [p.name for p in tmp_path.iterdir()] == ["o"]  # no temporary folders left next to it


def test_synth_refuses_to_replace_a_folder_with_other_files(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert main(["synth", "--out", str(out), *ARGS]) == 2
    err = [ln for ln in capsys.readouterr().err.replace("\r", "\n").splitlines() if ln.strip()]
    assert err[-1] == (f"stvo-map synth: error: output folder {out} holds files that are not synthetic outputs "
                       f"(notes.txt); it would be replaced as a whole: choose a new or empty folder")
    assert all(ln.startswith("synth: ") and "frame" in ln for ln in err[:-1])  # only tqdm's progress before it
    assert [p.name for p in out.iterdir()] == ["notes.txt"] and (out / "notes.txt").read_text() == "keep me"


def test_synth_unwritable_out_one_line_exit_2(capfd):
    """An OSError (here: /proc takes no new folders) is one error line and exit code 2, no traceback."""
    assert main(["synth", "--out", "/proc/x", *ARGS]) == 2
    err = [ln for ln in capfd.readouterr().err.replace("\r", "\n").splitlines() if ln.strip()]
    assert err[-1] == "stvo-map synth: error: cannot create output folder: No such file or directory (/proc/x)"
    assert all(ln.startswith("synth: ") and "frame" in ln for ln in err[:-1])  # only tqdm's progress before it


def test_synth_as_a_process_exit_code(tmp_path):
    (tmp_path / "file").write_text("x")
    r = subprocess.run([sys.executable, "-m", "stvo_map.cli", "synth", "--out", str(tmp_path / "file"), *ARGS],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "is not a folder" in r.stderr


def _bad_inputs(tmp):
    import cv2

    (tmp / "bad.mp4").write_bytes(b"\x00garbage" * 500)
    (tmp / "empty").mkdir()
    (tmp / "mixed").mkdir()
    cv2.imwrite(str(tmp / "mixed" / "0.png"), np.zeros((64, 64, 3), np.uint8))
    cv2.imwrite(str(tmp / "mixed" / "1.png"), np.zeros((64, 48, 3), np.uint8))
    (tmp / "calib").mkdir()
    cv2.imwrite(str(tmp / "calib" / "0.png"), np.zeros((64, 64, 3), np.uint8))
    (tmp / "calib" / "calib.txt").write_text("500 500 32\n")
    return [
        (tmp / "missing.mp4", "input not found"),
        (tmp / "bad.mp4", "cannot open video"),
        (tmp / "empty", "cannot tell the input format"),
        (tmp / "mixed", "images of mixed sizes"),
        (tmp / "calib", "malformed calibration file"),
    ]


def test_reader_errors_through_the_cli(tmp_path, capfd):
    """Bad input given to a subcommand that reads frames: exactly one line on stderr, exit code 2.

    ``capfd`` (not ``capsys``) so lines FFmpeg / OpenCV write to file descriptor 2 from C
    (``moov atom not found``, ``[ WARN:0] ... cap.cpp``) are seen too.
    """
    from stvo_map.cli import COMMANDS

    if "run" not in COMMANDS:
        import pytest

        pytest.skip("no frame-reading subcommand registered yet")
    for path, msg in _bad_inputs(tmp_path):
        assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2, path
        err = capfd.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("stvo-map run: error: ") and msg in err[0], err
