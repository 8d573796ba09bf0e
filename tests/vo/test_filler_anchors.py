"""Piecewise initialisation of the trajectory filler over removed keyframes' poses (anchors)."""
from __future__ import annotations

import signal

import numpy as np
import pytest
import torch

from stvo.geom import lie
from stvo.vo.dense.filler import Anchor, interpolate_piecewise, interpolate_poses


def _pose(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return lie.exp(0.5 * torch.randn(6, generator=g, dtype=torch.float64))


def test_piecewise_passes_through_anchors_and_matches_each_segment():
    a, m1, m2, b = (Anchor(t, _pose(i)) for i, t in enumerate([0.0, 3.0, 7.0, 10.0]))
    times = torch.arange(0.0, 11.0, dtype=torch.float64)  # 10 is b itself
    out = interpolate_piecewise(a, b, [m2, m1], times)  # anchor order must not matter
    # a frame at an anchor's time starts exactly at the anchor's pose
    for k in (m1, m2, a):
        assert torch.allclose(out[int(k.time)], k.pose_cw, atol=1e-9)
    # each segment is the two-knot interpolation between its own knots (analytic reference)
    for lo, hi, sl in ((a, m1, slice(0, 3)), (m1, m2, slice(3, 7)), (m2, b, slice(7, 10))):
        assert torch.allclose(out[sl], interpolate_poses(lo, hi, times[sl]), atol=1e-9)
    # without anchors it is DROID's interpolation between the brackets; b None: constant pose a
    inner = times[:10]  # frames lie strictly before b
    assert torch.allclose(interpolate_piecewise(a, b, [], inner), interpolate_poses(a, b, inner), atol=1e-12)
    assert torch.allclose(interpolate_piecewise(a, None, [], times), a.pose_cw.expand(11, 7), atol=1e-12)
    # after the last knot (b None): constant at the last anchor
    out2 = interpolate_piecewise(a, None, [m1], times)
    assert torch.allclose(out2[5], m1.pose_cw, atol=1e-12)
    # and far from DROID's bracket-only interpolation in the middle (the anchors matter)
    assert (out[5] - interpolate_poses(a, b, times[5:6])[0]).abs().max() > 1e-2


# -- a stop request while filling -------------------------------------------------------------------
@pytest.fixture
def stop_policy():
    """The interrupt policy installed (its handlers too); removed afterwards."""
    from stvo.utils import interrupt

    stop = interrupt.install("test")
    yield stop
    interrupt.uninstall()


def test_filler_after_a_stop_keeps_the_interpolation(stop_policy):
    """Once a stop is requested the filler runs no BA: every frame gets the piecewise interpolation
    (analytic reference) at once, counted in n_interpolated; no matcher is called (there is none)."""
    from stvo.vo.config import preset
    from stvo.vo.dense.filler import Bracket, TrajectoryFiller

    cfg = preset("default")
    disps = torch.ones(4, 5, dtype=torch.float64)
    a, b = Bracket(0.0, _pose(1), disps, None, 0), Bracket(10.0, _pose(2), disps, None, 10)
    anchors = [Anchor(4.0, _pose(3), 4)]
    times = [float(t) for t in range(1, 10)]
    filler = TrajectoryFiller(cfg, None, torch.tensor([10.0, 10.0, 2.0, 2.0]))
    stop_policy.request(signal.SIGINT)
    out = filler.fill(a, b, times, [None] * len(times), anchors=anchors)
    ref = interpolate_piecewise(a, b, anchors, torch.tensor(times, dtype=torch.float64))
    assert torch.allclose(out, ref, atol=1e-12) and filler.n_interpolated == len(times)


def test_vo_stopped_at_terminate_fills_by_interpolation(stop_policy):
    """A stop requested before finish: the keyframes are the same as without it, the frames
    between them are interpolated (not refined), every pose finite, the result partial."""
    from tests.vo.conftest import run_vo

    from stvo.data.frame import Frame
    from stvo.data.synthetic import SynthConfig, render_sequence
    from stvo.vo.config import preset
    from stvo.vo.matchers.dis import DISMatcher
    from stvo.vo.dense.odometry import VisualOdometry

    # 24 frames at 5 fps: enough motion per frame for keyframes at 160x120 (30 fps would give 2)
    seq = render_sequence(SynthConfig(scene="room", trajectory="handheld", frames=24, height=120, width=160, fps=5.0))
    full = run_vo(seq.images, seq.timestamps, seq.intrinsics)
    cfg = preset("default", refine__enabled=False)
    vo = VisualOdometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=seq.intrinsics)
    for k, (t, im) in enumerate(zip(seq.timestamps, seq.images)):
        vo.track(Frame(float(t), im, np.asarray(seq.intrinsics, dtype=np.float64), index=k, source_index=k))
    stop_policy.request(signal.SIGINT)
    res = vo.finish()
    n_filled = int((~res.is_keyframe).sum())
    assert res.partial is True and vo.filler.n_interpolated > 0 and np.isfinite(res.T_wc).all()
    assert any("interpolation" in w for w in res.warnings)
    assert np.array_equal(res.is_keyframe, full.is_keyframe)
    np.testing.assert_allclose(res.keyframes.T_wc, full.keyframes.T_wc, atol=1e-9)
    # the frames filled at finish differ from their refined poses; those filled while tracking do not
    moved = np.abs(res.T_wc[:, :3, 3] - full.T_wc[:, :3, 3]).max(axis=1) > 1e-9
    assert 0 < moved.sum() <= vo.filler.n_interpolated <= n_filled
