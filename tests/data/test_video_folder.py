"""Video and image-folder readers, error messages, frame selection."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvo.data import open_input
from stvo.data.calib import read_calib, write_calib
from stvo.data.detect import detect_format
from stvo.errors import InputError


def _frames(n=8, h=96, w=128, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def _write_video(path, frames, fourcc="FFV1", fps=30.0):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


def test_ffv1_round_trip_and_selection(tmp_path):
    frames = _frames(10)
    _write_video(tmp_path / "v.mkv", frames)
    src = open_input(tmp_path / "v.mkv", intrinsics=[100, 101, 63.5, 47.5])
    assert src.name == "video" and len(src) == 10 and src.image_size == (128, 96)
    got = list(src)
    for f, ref in zip(got, frames):
        assert np.array_equal(f.image, ref)  # FFV1 is lossless
    assert np.allclose([f.timestamp for f in got], np.arange(10) / 30.0)
    assert np.array_equal(src[7].image, frames[7])  # random access
    assert np.allclose(src.intrinsics, [100, 101, 63.5, 47.5])
    sel = open_input(tmp_path / "v.mkv", start=1, end=9, stride=3)
    assert [f.source_index for f in sel] == [1, 4, 7]
    assert [f.index for f in sel] == [0, 1, 2]
    assert np.array_equal(list(sel)[2].image, frames[7])


@pytest.mark.parametrize("fourcc,ext", [("mp4v", ".mp4"), ("MJPG", ".avi")])
def test_lossy_codecs_decode(tmp_path, fourcc, ext):
    # smooth frames so that lossy codecs reproduce them closely
    y, x = np.mgrid[0:96, 0:128]
    frames = [np.stack([(x * 2 + 10 * i) % 256, y * 2, (x + y) % 256], -1).astype(np.uint8) for i in range(6)]
    _write_video(tmp_path / f"v{ext}", frames, fourcc)
    src = open_input(tmp_path / f"v{ext}")
    assert len(src) == 6
    assert src.intrinsics_guessed  # no calibration given or found
    err = np.mean([np.abs(f.image.astype(int) - r).mean() for f, r in zip(src, frames)])
    assert err < 8.0


def test_video_sidecar_calib_and_groundtruth(tmp_path):
    from stvo.data.trajectory_io import write_tum

    frames = _frames(6)
    _write_video(tmp_path / "video.mkv", frames)
    write_calib(tmp_path / "calib.txt", [90.0, 91.0, 64.0, 48.0])
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, 0, 3] = np.arange(6) * 0.1
    write_tum(tmp_path / "groundtruth.txt", np.arange(6) / 30.0, T)
    assert detect_format(tmp_path) == "video"  # a folder with one video is the video
    src = open_input(tmp_path)
    assert not src.intrinsics_guessed and np.allclose(src.native_intrinsics, [90, 91, 64, 48])
    ts, T1 = src.ground_truth()
    assert np.allclose(T1, T) and len(ts) == 6


def test_image_folder_natural_order_grey_and_calib(tmp_path):
    frames = _frames(12, seed=1)
    for i, f in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    (tmp_path / "calib.txt").write_text("100 100 63.5 47.5\n")
    src = open_input(tmp_path)
    assert src.name == "images" and len(src) == 12
    # natural order: img2 before img10
    assert [p.name for p in src.files][:3] == ["img0.png", "img1.png", "img2.png"]
    f = src[10]
    assert f.image.shape == (96, 128, 3)  # grey promoted to 3 channels
    grey = cv2.cvtColor(frames[10], cv2.COLOR_BGR2GRAY)
    assert all(np.array_equal(f.image[..., c], grey) for c in range(3))
    assert np.allclose(f.intrinsics, [100, 100, 63.5, 47.5])


def test_calib_file_formats(tmp_path):
    (tmp_path / "a.txt").write_text("500 501 320 240 0.1 -0.2 0.001 0.002\n")
    K, d = read_calib(tmp_path / "a.txt")
    assert np.allclose(K, [500, 501, 320, 240]) and np.allclose(d, [0.1, -0.2, 0.001, 0.002])
    (tmp_path / "b.txt").write_text("500 501 320 240 0.1 -0.2 0.001 0.002 0.05\n")
    assert read_calib(tmp_path / "b.txt")[1].size == 5
    write_calib(tmp_path / "c.txt", K, d)
    K2, d2 = read_calib(tmp_path / "c.txt")
    assert np.array_equal(K2, K) and np.array_equal(d2, d)


# ---- errors: one clear InputError each -----------------------------------------------------
def test_missing_and_corrupt_video(tmp_path):
    with pytest.raises(InputError, match="input not found"):
        open_input(tmp_path / "nope.mp4")
    (tmp_path / "bad.mp4").write_bytes(b"\x00garbage" * 500)
    with pytest.raises(InputError, match=r"cannot (open|decode) video .*bad\.mp4"):
        open_input(tmp_path / "bad.mp4")


def test_empty_folder(tmp_path):
    with pytest.raises(InputError, match="cannot tell the input format") as e:
        open_input(tmp_path)
    msg = str(e.value)
    for name in ("video", "KITTI", "EuRoC", "TartanAir", "ETH3D", "TUM", "image folder"):
        assert name in msg  # the message names every format tried
    with pytest.raises(InputError, match="no images in folder"):
        open_input(tmp_path, fmt="images")


def test_mixed_sizes(tmp_path):
    cv2.imwrite(str(tmp_path / "0.png"), np.zeros((96, 128, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "1.png"), np.zeros((96, 120, 3), np.uint8))
    with pytest.raises(InputError, match="images of mixed sizes: 0.png is 128x96 but 1.png is 120x96"):
        open_input(tmp_path)


@pytest.mark.parametrize("text,match", [
    ("500 500 320\n", "expected 4, 8 or 9 numbers"),
    ("500 abc 320 240\n", "expected numbers"),
    ("-5 500 320 240\n", "focal lengths must be positive"),
    ("500 500 320 240 0.1 0.2\n", "expected 4, 8 or 9 numbers"),
])
def test_malformed_calibration(tmp_path, text, match):
    cv2.imwrite(str(tmp_path / "0.png"), np.zeros((32, 32, 3), np.uint8))
    (tmp_path / "calib.txt").write_text(text)
    with pytest.raises(InputError, match="malformed calibration file .*calib.txt: " + match):
        open_input(tmp_path)


def test_corrupt_image_in_folder(tmp_path):
    cv2.imwrite(str(tmp_path / "0.png"), np.zeros((32, 32, 3), np.uint8))
    (tmp_path / "1.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot read image .*1.png"):
        open_input(tmp_path)
