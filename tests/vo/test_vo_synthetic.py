"""The ``dis`` VO on the generator's synthetic sequences (120 frames, 240x320) against ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from stvo.eval.ate import ate
from tests.vo.conftest import path_length, rotation_error_deg, rotation_path_deg, run_vo, synthetic

# Issue 6: Sim(3) ATE below 1 % of the path length.
MAX_ATE_FRACTION = 0.01


@pytest.mark.parametrize("trajectory", ["handheld", "forward", "pause"])
def test_dis_vo_synthetic_ate_below_one_percent(trajectory):
    seq = synthetic(trajectory)
    res = run_vo(seq.images, seq.timestamps, seq.intrinsics)
    assert res.T_wc.shape == (len(seq.images), 4, 4) and np.isfinite(res.T_wc).all()
    assert np.array_equal(res.timestamps, seq.timestamps)
    r = ate(res.timestamps, res.T_wc, seq.timestamps, seq.T_wc, align="sim3")
    assert r.n_matched == len(seq.images)
    assert r.rmse < MAX_ATE_FRACTION * path_length(seq.T_wc), (r.rmse, path_length(seq.T_wc))
    # keyframe depths: the aligned inverse depths agree with the rendered ones on confident pixels
    kf = res.keyframes
    gt_depth = seq.depths[kf.frame_index]
    conf_hi = np.quantile(kf.confidence, 0.8)  # the 20 % most confident pixels
    ok = (kf.confidence >= conf_hi) & (kf.confidence > 0) & (gt_depth > 0) & (kf.disps_up > 0)
    est_depth = r.scale / kf.disps_up[ok]  # Sim(3) scale maps VO units to metres
    rel = np.abs(est_depth - gt_depth[ok]) / gt_depth[ok]
    assert ok.mean() > 0.1 and np.median(rel) < 0.05, (ok.mean(), np.median(rel))


def test_dis_vo_rotation_heavy():
    """Near-pure rotation (135 degrees turned, 7 cm moved): orientation is what is observable.

    Keyframes and all frames meet the 1 % bound (measured 0.34 degrees RMS for keyframes,
    0.47 degrees RMS for all frames, over a 135 degree rotation path). DROID's frame distance
    (beta = 0.3) discounts rotation, so keyframe removal leaves a 44-frame gap (frames 25-69)
    while the camera turns away and back; the filler initialises those frames from the removed
    keyframes' window poses (anchors). Without anchors all frames measured 8.7 degrees RMS.
    """
    seq = synthetic("rotation")
    res = run_vo(seq.images, seq.timestamps, seq.intrinsics)
    assert np.isfinite(res.T_wc).all()
    kf = res.keyframes.frame_index
    rot_path = rotation_path_deg(seq.T_wc)
    assert rotation_error_deg(res.T_wc[kf], seq.T_wc[kf]) < MAX_ATE_FRACTION * rot_path
    assert rotation_error_deg(res.T_wc, seq.T_wc) < MAX_ATE_FRACTION * rot_path
