"""KLT tracks and parallax keyframes (stvo_map.calib.klt_tracks) on images moved by known shifts."""
from __future__ import annotations

import cv2
import numpy as np

from stvo_map.calib.klt_tracks import KEYFRAME_PARALLAX, select_keyframes, track_frames

W, H = 160, 120


def _texture(seed: int = 0) -> np.ndarray:
    """A smooth random texture (blurred noise), larger than the frames so that shifts stay inside."""
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (H + 80, W + 80)).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


def _shifted(base: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """The frame seen ``(dx, dy)`` px further right / down: content moves by ``(-dx, -dy)``."""
    M = np.array([[1.0, 0.0, -(40 + dx)], [0.0, 1.0, -(40 + dy)]])
    return np.clip(cv2.warpAffine(base, M, (W, H), flags=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def test_tracks_follow_a_known_subpixel_motion():
    base = _texture()
    steps = np.array([[0.0, 0.0], [1.3, -0.7], [2.6, -1.4], [3.9, -2.1]])  # camera offset per frame
    frames = [_shifted(base, dx, dy) for dx, dy in steps]
    tr = track_frames(frames)
    assert len(tr) == 4 and tr.image_size == (W, H)
    ia, ib = tr.shared(0, 3)
    assert len(ia) > 100  # most corners survive three small steps
    flow = tr.xy[3][ib] - tr.xy[0][ia]
    # image content moves opposite to the camera offset: -(3.9, -2.1) px, to a small fraction of a pixel
    np.testing.assert_allclose(np.median(flow, axis=0), -steps[3], atol=0.05)
    assert np.percentile(np.linalg.norm(flow + steps[3], axis=1), 90) < 0.2
    # ids are unique per frame and a track keeps its id
    assert all(len(np.unique(i)) == len(i) for i in tr.ids)


def test_keyframes_follow_parallax_and_static_clip_falls_back():
    base = _texture(1)
    step = 2.0  # px per frame
    frames = [_shifted(base, step * k, 0.0) for k in range(13)]
    tr = track_frames(frames)
    kf = select_keyframes(tr, max_keyframes=100)
    need = KEYFRAME_PARALLAX * max(W, H)  # 2.4 px -> every 2nd frame (4 px >= 2.4 px > 2 px)
    per = int(np.ceil(need / step))
    np.testing.assert_array_equal(kf, np.arange(0, 13, per))
    # capped: thinned evenly, first and last kept
    capped = select_keyframes(tr, max_keyframes=3)
    np.testing.assert_array_equal(capped, kf[[0, len(kf) // 2, len(kf) - 1]])
    # a static clip gives one keyframe by the rule; min_keyframes spreads frames evenly instead
    still = track_frames([frames[0]] * 9)
    assert list(select_keyframes(still, max_keyframes=100)) == [0]
    np.testing.assert_array_equal(select_keyframes(still, max_keyframes=100, min_keyframes=5), [0, 2, 4, 6, 8])
