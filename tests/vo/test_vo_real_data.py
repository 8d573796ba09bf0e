"""The ``dis`` VO on real benchmark data (../shared/data): every frame posed, ATE within measured bounds.

Reference: COLMAP (pycolmap, sequential matching, fixed intrinsics, 616x184) gives 0.026 m on
KITTI 06 frames 0-50 and registers only 34-37 of the 100 TartanAir P000 frames
(scripts/bench_vo.py --vs-colmap). The bounds below are the ATEs measured with this implementation (see the issue's
closing note) plus a margin; a regression beyond them fails.
"""
from __future__ import annotations

import numpy as np
import pytest

from stvo.data import open_input
from stvo.eval.ate import ate
from tests.vo.conftest import path_length, run_vo

# Measured with the presets (2026-12-15, final joint BA and track refinement on): KITTI 06 0-50
# at 608x184, preset kitti: 0.300 m over 59.9 m (14 keyframes; 0.152 m at 616x184 in
# scripts/bench_vo.py --vs-colmap: KITTI 06's ATE moves by 0.1 m with float rounding alone,
# docs/experiments.md, 2026-12-15); TartanAir P000 100 frames 320x240, preset default: 0.115 m over
# 6.65 m (16 keyframes; 0.258 m without the refinement). KITTI 07 0-159 (0.523 m at 608x184) is
# measured by the benchmark only: 180 s of the suite's 15-minute budget.
# Bounds: measured x 1.5 (margin for platform differences).
KITTI06_MAX_ATE_M = 0.45
TARTANAIR_MAX_ATE_M = 0.17
# The sparse frontend (preset kitti as shipped, 2026-12-24, with search by projection): KITTI 06 0-50
# at 608x184 0.053 m (23 keyframes; 0.092 m without the search; 0.031 m at 616x184 in the benchmark,
# COLMAP 0.027 m). Bound: measured x 1.5.
KITTI06_SPARSE_MAX_ATE_M = 0.080


def _run(src, preset_name):
    from stvo.vo.config import preset

    frames = list(src)
    res = run_vo([f.image for f in frames], [f.timestamp for f in frames], src.intrinsics,
                 config=preset(preset_name))
    gt_t, gt_T = src.ground_truth()
    r = ate(res.timestamps, res.T_wc, gt_t, gt_T, align="sim3")
    return res, r, path_length(gt_T), len(frames)


@pytest.mark.shared_data
def test_kitti06_first_51_frames(shared_data):
    src = open_input(shared_data / "kitti" / "sequences" / "06", end=51, resize=(613, 185))
    assert src.image_size == (608, 184)
    res, r, length, n = _run(src, "kitti")
    print(f"KITTI 06 0-50: ATE {r.rmse:.3f} m over {length:.1f} m, {len(res.keyframes)} keyframes")
    assert n == 51 and res.T_wc.shape[0] == 51 and np.isfinite(res.T_wc).all()
    assert r.n_matched == 51
    assert r.rmse < KITTI06_MAX_ATE_M


@pytest.mark.shared_data
def test_tartanair_p000_100_frames(shared_data):
    src = open_input(shared_data / "tartanair" / "P000_320x240", depth=False)
    assert src.image_size == (320, 240) and len(src) == 100
    res, r, length, n = _run(src, "default")
    print(f"TartanAir P000: ATE {r.rmse:.3f} m over {length:.2f} m, {len(res.keyframes)} keyframes")
    assert res.T_wc.shape[0] == 100 and np.isfinite(res.T_wc).all()  # COLMAP: 34 of 100
    assert r.n_matched == 100
    assert r.rmse < TARTANAIR_MAX_ATE_M


@pytest.mark.shared_data
def test_kitti06_sparse_frontend(shared_data):
    from stvo.vo.config import preset
    from stvo.vo.factory import make_odometry

    src = open_input(shared_data / "kitti" / "sequences" / "06", end=51, resize=(613, 185))
    vo = make_odometry(preset("kitti"), None, intrinsics=src.intrinsics)
    assert preset("kitti").frontend == "sparse"
    for fr in src:
        vo.track(fr)
    res = vo.finish()
    gt_t, gt_T = src.ground_truth()
    r = ate(res.timestamps, res.T_wc, gt_t, gt_T, align="sim3")
    print(f"KITTI 06 0-50, sparse: ATE {r.rmse:.3f} m, {len(res.keyframes)} keyframes")
    assert r.n_matched == 51 and np.isfinite(res.T_wc).all() and res.stats["pnp_fallbacks"] == 0
    assert r.rmse < KITTI06_SPARSE_MAX_ATE_M
    # search by projection found lost points again, forward and backward (275 and 305 measured)
    assert res.stats["reobserved"] > 100 and res.stats["extended"] > 100
