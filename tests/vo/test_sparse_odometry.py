"""The sparse frontend end to end on the generator's sequences: accuracy against ground truth,
determinism, partial results, the keyframe set it hands to mapping, bad input."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.data.frame import Frame
from stvo.errors import InputError, TrackingError
from stvo.eval.ate import ate
from stvo.vo.config import preset
from stvo.vo.factory import make_odometry
from stvo.vo.sparse.odometry import SparseOdometry, normalise_grey
from tests.vo.conftest import path_length, rotation_error_deg, synthetic

# Measured (2026-12-19, preset sparse, 240x320): handheld 120 frames ATE 0.0041 m over 1.56 m, orientation
# 0.156 deg RMS (the dense frontend: 0.0043 m, 0.15 deg); forward 40 frames 0.0024 m over 1.16 m,
# 0.26 deg. Bounds: measured x 1.5.
HANDHELD_MAX_ATE_M = 0.0062
HANDHELD_MAX_ROT_DEG = 0.24
FORWARD_MAX_ATE_M = 0.0036
FORWARD_MAX_ROT_DEG = 0.39


def _run(seq, n=None, config=None, partial=False):
    vo = SparseOdometry(config or preset("sparse"), intrinsics=seq.intrinsics)
    for k, im in enumerate(seq.images[:n]):
        vo.track(Frame(float(seq.timestamps[k]), im, seq.intrinsics, index=k, source_index=k))
    return vo.finish(partial=partial)


@pytest.fixture(scope="module")
def forward_run():
    seq = synthetic("forward", frames=40)
    return seq, _run(seq)


def test_handheld_accuracy():
    seq = synthetic("handheld")
    res = _run(seq)
    r = ate(res.timestamps, res.T_wc, seq.timestamps, seq.T_wc, align="sim3")
    rot = rotation_error_deg(res.T_wc, seq.T_wc)
    print(f"sparse handheld: ATE {r.rmse:.4f} m over {path_length(seq.T_wc):.2f} m, rot {rot:.3f} deg, "
          f"{len(res.keyframes)} keyframes")
    assert res.T_wc.shape == (120, 4, 4) and np.isfinite(res.T_wc).all() and r.n_matched == 120
    assert r.rmse < HANDHELD_MAX_ATE_M and rot < HANDHELD_MAX_ROT_DEG
    assert res.stats["frontend"] == "sparse" and res.stats["pnp_fallbacks"] == 0 and not res.warnings


def test_forward_accuracy_and_keyframe_set(forward_run):
    seq, res = forward_run
    r = ate(res.timestamps, res.T_wc, seq.timestamps, seq.T_wc, align="sim3")
    assert r.rmse < FORWARD_MAX_ATE_M and rotation_error_deg(res.T_wc, seq.T_wc) < FORWARD_MAX_ROT_DEG
    kf = res.keyframes
    assert len(kf) >= 3 and kf.image_size == (240, 320) and kf.disps.shape == (len(kf), 30, 40)
    assert np.array_equal(kf.frame_index, np.nonzero(res.is_keyframe)[0])
    assert np.allclose(kf.T_wc, res.T_wc[kf.frame_index])
    assert all(np.array_equal(kf.images[i], seq.images[j]) for i, j in enumerate(kf.frame_index))
    # the keyframes' inverse depth where a map point lies: the true depth, up to the map's one scale
    s = r.scale  # VO units -> metres
    conf = kf.confidence > 0
    assert conf.mean(axis=(1, 2)).min() > 0.05
    true_inv = 1.0 / seq.depths[kf.frame_index]
    rel = np.abs(kf.disps_up[conf] / s - true_inv[conf]) / true_inv[conf]
    print(f"keyframe inverse depth at map points: median relative error {np.median(rel):.3f}")
    assert np.median(rel) < 0.1


def test_reruns_are_identical_and_make_odometry_picks_it(forward_run):
    seq, res = forward_run
    vo = make_odometry(preset("sparse"), None, "cpu", intrinsics=seq.intrinsics)
    assert isinstance(vo, SparseOdometry)
    for k, im in enumerate(seq.images):
        vo.track(Frame(float(seq.timestamps[k]), im, seq.intrinsics, index=k, source_index=k))
    again = vo.finish()
    assert np.array_equal(again.T_wc, res.T_wc) and np.array_equal(again.keyframes.disps_up, res.keyframes.disps_up)
    # tracking in a second thread (pipeline, the default) changes nothing but the wall time
    cfg = preset("sparse")
    cfg.sparse.pipeline = False
    serial = _run(seq, config=cfg)
    assert np.array_equal(serial.T_wc, res.T_wc) and np.array_equal(serial.is_keyframe, res.is_keyframe)
    with pytest.raises(ValueError, match="needs a matcher"):
        make_odometry(preset("default"), None)


def test_partial_stop_poses_every_frame_so_far(forward_run):
    seq, _ = forward_run
    res = _run(seq, n=20, partial=True)
    assert res.partial and res.T_wc.shape == (20, 4, 4) and np.isfinite(res.T_wc).all()
    r = ate(res.timestamps, res.T_wc, seq.timestamps[:20], seq.T_wc[:20], align="sim3")
    assert r.rmse < 2 * FORWARD_MAX_ATE_M  # no final BA when stopped: a little worse, still tracking


class _InterruptedOnce:
    """A future whose first ``result()`` raises KeyboardInterrupt (Ctrl-C while the VO waits for tracks)."""

    def __init__(self, future):
        self.future, self.fired = future, False

    def result(self):
        if not self.fired:
            self.fired = True
            raise KeyboardInterrupt
        return self.future.result()


def test_ctrl_c_while_waiting_for_tracks_loses_no_frame(forward_run):
    seq, _ = forward_run
    vo, ref = (SparseOdometry(preset("sparse"), intrinsics=seq.intrinsics) for _ in range(2))
    frames = [Frame(float(seq.timestamps[k]), seq.images[k], seq.intrinsics, index=k, source_index=k) for k in range(16)]
    for fr in frames[:15]:
        vo.track(fr)
        ref.track(fr)
    k, image, future = vo._pending[0]  # frame 14, still with the tracker
    vo._pending[0] = (k, image, _InterruptedOnce(future))
    with pytest.raises(KeyboardInterrupt):
        vo.track(frames[15])
    ref.track(frames[15])
    a, b = vo.finish(partial=True), ref.finish(partial=True)
    assert a.T_wc.shape == (16, 4, 4) and np.array_equal(a.T_wc, b.T_wc)


def test_exposure_change_is_normalised_away():
    seq = synthetic("forward", frames=40)
    im = seq.images[5]
    brighter = np.clip(im.astype(np.int32) * 1.3 + 20, 0, 255).astype(np.uint8)
    a, b = normalise_grey(im).astype(float), normalise_grey(brighter).astype(float)
    assert abs(a.mean() - b.mean()) < 3 and np.median(np.abs(a - b)) <= 3
    images = list(seq.images)
    images[20:] = [np.clip(x.astype(np.int32) * 1.3 + 20, 0, 255).astype(np.uint8) for x in images[20:]]
    seq2 = type(seq)(**{**seq.__dict__, "images": images})
    res = _run(seq2)
    r = ate(res.timestamps, res.T_wc, seq.timestamps, seq.T_wc, align="sim3")
    assert res.stats["pnp_fallbacks"] == 0 and r.rmse < FORWARD_MAX_ATE_M * 1.5


def test_failures_are_clear_errors():
    seq = synthetic("handheld", frames=3, height=96, width=128)
    static = type(seq)(**{**seq.__dict__, "images": [seq.images[0]] * 12, "timestamps": np.arange(12) * 0.1})
    with pytest.raises(TrackingError, match="could not start"):
        _run(static)
    black = type(seq)(**{**seq.__dict__, "images": [np.zeros_like(seq.images[0])] * 12,
                         "timestamps": np.arange(12) * 0.1})
    with pytest.raises(TrackingError, match="could not start"):
        _run(black)
    with pytest.raises(InputError, match="at least 8 frames"):
        _run(seq)
    vo = SparseOdometry(preset("sparse"), intrinsics=seq.intrinsics)
    vo.track(Frame(0.0, seq.images[0], seq.intrinsics))
    with pytest.raises(InputError, match="earlier frames were 128x96"):
        vo.track(Frame(0.1, np.zeros((80, 128, 3), np.uint8), seq.intrinsics))
    with pytest.raises(InputError, match="earlier than the previous"):
        vo.track(Frame(-1.0, seq.images[1], seq.intrinsics))
    with pytest.raises(InputError, match="intrinsics must be"):
        SparseOdometry(preset("sparse"), intrinsics=[100.0, -1.0, 50.0, 40.0])
    with pytest.raises(InputError, match="no frames"):
        SparseOdometry(preset("sparse"), intrinsics=seq.intrinsics).finish()
