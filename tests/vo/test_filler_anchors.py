"""Piecewise initialisation of the trajectory filler over removed keyframes' poses (anchors)."""
from __future__ import annotations

import torch

from stvo.geom import lie
from stvo.vo.filler import Anchor, interpolate_piecewise, interpolate_poses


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
