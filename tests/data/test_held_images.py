"""One decoding for two readers of the same frames (``FrameSource.hold_images`` / ``reuse_images``):
the images handed over are the pixels the second reader would decode itself, each is handed over
once, and a reader whose pixels differ (undistortion, another size) takes none."""
from __future__ import annotations

import cv2
import numpy as np

from stvo.data import open_input

N, H, W = 6, 96, 128


def _folder(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(N):
        cv2.imwrite(str(tmp_path / f"img_{i}.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    return tmp_path


def test_held_images_are_the_second_readers_own_pixels(tmp_path):
    folder = _folder(tmp_path)
    first = open_input(folder, intrinsics=[1.0, 1.0, 0.0, 0.0], resize=(64, 48))
    first.hold_images()
    read = [first[i].image for i in range(4)]  # the first frames only, as self-calibration reads them
    second = open_input(folder, intrinsics=[70.0, 70.0, 63.5, 47.5], resize=(64, 48))
    own = [fr.image for fr in open_input(folder, intrinsics=[70.0, 70.0, 63.5, 47.5], resize=(64, 48))]
    assert second.reuse_images(first) == 4
    frames = list(second)
    assert len(frames) == N
    for i, fr in enumerate(frames):
        np.testing.assert_array_equal(fr.image, own[i])
        if i < 4:
            assert fr.image is read[i]  # handed over, not decoded again
    np.testing.assert_allclose(frames[0].intrinsics, [35.0, 35.0, 31.5, 23.5])  # the second camera's
    assert second._held == {}  # each handed over once: nothing left held
    np.testing.assert_array_equal(second[0].image, own[0])  # read again: decoded


def test_no_images_taken_when_the_pixels_differ(tmp_path):
    folder = _folder(tmp_path)
    first = open_input(folder, intrinsics=[1.0, 1.0, 0.0, 0.0], resize=(64, 48))
    first.hold_images()
    first[0]
    undistorting = open_input(folder, intrinsics=[70.0, 70.0, 63.5, 47.5, -0.2, 0.0, 0.0, 0.0], resize=(64, 48))
    assert undistorting.reuse_images(first) == 0
    other_size = open_input(folder, intrinsics=[70.0, 70.0, 63.5, 47.5], resize=(32, 24))
    assert other_size.reuse_images(first) == 0
    fewer = open_input(folder, intrinsics=[70.0, 70.0, 63.5, 47.5], resize=(64, 48), stride=2)
    assert fewer.reuse_images(first) == 0
    first.release_images()
    same = open_input(folder, intrinsics=[70.0, 70.0, 63.5, 47.5], resize=(64, 48))
    assert same.reuse_images(first) == 0  # released: nothing held any more
