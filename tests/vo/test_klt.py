"""Online KLT tracking (stvo.vo.klt): frame-to-frame tracks drift, anchored ones do not."""
from __future__ import annotations

import os

import cv2
import numpy as np

from stvo.vo.klt import KLTTracker, SpilledTracks, track_frames

W, H = 160, 120
MARGIN = 40


def _texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (H + 2 * MARGIN, W + 2 * MARGIN)).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 2.0)


def _frame(base: np.ndarray, dx: float, dy: float, gain: float = 1.0) -> np.ndarray:
    """The view ``(dx, dy)`` px further right / down (content moves by ``(-dx, -dy)``)."""
    M = np.array([[1.0, 0.0, -(MARGIN + dx)], [0.0, 1.0, -(MARGIN + dy)]])
    return np.clip(gain * cv2.warpAffine(base, M, (W, H), flags=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


def _positions_error(tracks, offsets) -> float:
    """Median error of the frame-0 tracks still alive in the last frame (true motion is -offset)."""
    ia, ib = tracks.shared(0, len(tracks) - 1)
    assert len(ia) > 50
    pred = tracks.xy[0][ia] - offsets[-1]
    return float(np.median(np.linalg.norm(tracks.xy[-1][ib] - pred, axis=1)))


def test_anchored_tracks_do_not_accumulate_drift():
    """A slow pan whose sharpness changes from frame to frame (motion blur, focus): each LK step
    between two differently blurred frames errs a little, and chained steps add the errors up."""
    base = _texture()
    offsets = np.cumsum(np.tile([[0.37, 0.21]], (40, 1)), axis=0) - [0.37, 0.21]
    frames = [np.clip(cv2.GaussianBlur(_frame(base, dx, dy).astype(np.float32), (0, 0), 0.5 + 0.6 * (k % 3)), 0, 255)
              .astype(np.uint8) for k, (dx, dy) in enumerate(offsets)]
    chained = _positions_error(track_frames(frames), offsets)
    anchored = _positions_error(track_frames(frames, anchor_max_shift=1.0), offsets)
    # measured: chained 0.26 px, anchored 0.05 px
    assert anchored < 0.1
    assert anchored < 0.4 * chained


def test_without_anchoring_the_online_tracker_equals_track_frames():
    base = _texture(2)
    frames = [_frame(base, 0.8 * k, -0.3 * k) for k in range(6)]
    tr = KLTTracker()
    for f in frames:
        tr.push(f)
    ref = track_frames(frames)
    assert len(tr.tracks) == len(ref) == 6
    for a, b, c, d in zip(tr.tracks.ids, ref.ids, tr.tracks.xy, ref.xy):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(c, d)


def test_a_track_whose_template_no_longer_matches_restarts_with_a_new_id():
    base = _texture(3)
    frames = [_frame(base, 0.5 * k, 0.0) for k in range(4)]
    # frame 4: the same view, but the left half replaced by another texture (the template is gone)
    other = _frame(_texture(4), 2.0, 0.0)
    last = _frame(base, 2.0, 0.0)
    last[:, : W // 2] = other[:, : W // 2]
    tr = KLTTracker(anchor_max_shift=1.0)
    for f in frames + [last]:
        tr.push(f)
    ids0 = set(tr.tracks.ids[0].tolist())
    xy, ids = tr.tracks.xy[-1], tr.tracks.ids[-1]
    right = xy[:, 0] > W // 2 + 15
    kept_right = np.mean([i in ids0 for i in ids[right]])
    left_old = [i for i, x in zip(ids, xy[:, 0]) if x < W // 2 - 15 and i in ids0]
    assert kept_right > 0.8  # unchanged content keeps its tracks
    assert len(left_old) <= 0.05 * max(1, (xy[:, 0] < W // 2 - 15).sum())


def _blurred_pan(n: int, seed: int = 0):
    base = _texture(seed)
    offsets = np.cumsum(np.tile([[0.37, 0.21]], (n, 1)), axis=0) - [0.37, 0.21]
    frames = [np.clip(cv2.GaussianBlur(_frame(base, dx, dy).astype(np.float32), (0, 0), 0.5 + 0.6 * (k % 3)), 0, 255)
              .astype(np.uint8) for k, (dx, dy) in enumerate(offsets)]
    return frames, offsets


def test_re_anchoring_bounds_the_templates_and_keeps_ids_and_accuracy():
    frames, offsets = _blurred_pan(40)
    free = KLTTracker(anchor_max_shift=1.0)
    aged = KLTTracker(anchor_max_shift=1.0, anchor_max_age=8)
    n_free, n_aged = [], []
    for f in frames:
        free.push(f)
        aged.push(f)
        n_free.append(len(free._templates))
        n_aged.append(len(aged._templates))
    assert max(n_aged) <= 8 + 1  # templates of the last anchor_max_age frames at most
    assert max(n_free) > 12  # without the cap they pile up (a new template for each frame's new corners)
    # the frame-0 corners keep their ids through the re-anchorings, and stay accurate:
    ia, _ = aged.tracks.shared(0, len(frames) - 1)
    ja, _ = free.tracks.shared(0, len(frames) - 1)
    assert len(ia) >= 0.9 * len(ja)
    chained = _positions_error(track_frames(frames), offsets)
    err = _positions_error(aged.tracks, offsets)
    # measured: 4 re-anchorings over 40 frames: 0.082 px (no re-anchoring 0.049, chained 0.26);
    # bounds: measured x1.5
    assert err < 0.125
    assert err < 0.47 * chained


def test_spilled_tracks_give_back_what_was_appended():
    frames, _ = _blurred_pan(11, seed=5)
    log = SpilledTracks(chunk_frames=3)
    tr = KLTTracker(anchor_max_shift=1.0, store=log)
    ref = KLTTracker(anchor_max_shift=1.0)
    for f in frames:
        tr.push(f)
        ref.push(f)
    assert len(log) == 11
    assert log._store.spilled == 3 and len(log._chunk) == 2  # 3 chunks on disk, 2 frames in RAM
    got = log.load()
    assert got.image_size == ref.tracks.image_size == (W, H)
    assert len(got) == 11
    for a, b, c, d in zip(got.ids, ref.tracks.ids, got.xy, ref.tracks.xy):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(c, d)
    folder = log._store._dir
    log.close()
    assert not os.path.exists(folder)


def test_free_mask_equals_one_circle_per_tracked_point():
    """The new-corner mask (one dilation) is exactly the filled circles OpenCV draws per point."""
    rng = np.random.default_rng(3)
    tr = KLTTracker()
    for r, n in ((2, 0), (2, 5), (4, 300), (8, 900)):
        tr._spacing = r
        tr._pts = rng.uniform([0, 0], [W - 1, H - 1], (n, 2)).astype(np.float32)
        tr._pts[:4] = np.array([[0, 0], [W - 1, H - 1], [0, H - 1], [W - 1, 0]])[:n]  # image corners: circles clipped
        expect = np.full((H, W), 255, np.uint8)
        for x, y in np.round(tr._pts).astype(int):
            cv2.circle(expect, (int(x), int(y)), r, 0, -1)
        assert np.array_equal(tr._free_mask(H, W), expect)
