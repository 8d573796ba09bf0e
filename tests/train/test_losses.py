"""Training losses against analytic values and a hand-computed end-point error."""
from __future__ import annotations

import math

import torch

from stvo.geom import lie
from stvo.train.losses import flow_epe, geodesic_loss, neighbour_edges


def _poses(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    xi = 0.3 * torch.randn(n, 6, generator=g, dtype=torch.float64)
    return lie.exp(xi)


def test_geodesic_zero_for_identical_poses():
    P = _poses()
    ii, jj = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
    t, r = geodesic_loss(P, P.clone(), ii, jj)
    assert float(t) < 1e-12 and float(r) < 1e-7


def test_geodesic_known_rotation():
    # ground truth: identity poses; estimate: frame 1 rotated by 0.3 rad about z, frame 0 identity.
    gt = lie.identity(2, dtype=torch.float64)
    theta = 0.3
    est = gt.clone()
    est[1] = lie.exp(torch.tensor([0, 0, 0, 0, 0, theta], dtype=torch.float64))
    t, r = geodesic_loss(est, gt, torch.tensor([0]), torch.tensor([1]))
    assert abs(float(r) - theta) < 1e-9 and float(t) < 1e-12
    # both directions: the error of edge 1->0 is also a rotation by theta
    t, r = geodesic_loss(est, gt, torch.tensor([0, 1]), torch.tensor([1, 0]))
    assert abs(float(r) - theta) < 1e-9


def test_geodesic_known_translation():
    gt = lie.identity(2, dtype=torch.float64)
    est = gt.clone()
    est[1, :3] = torch.tensor([0.3, -0.4, 0.0], dtype=torch.float64)  # pure translation of norm 0.5
    t, r = geodesic_loss(est, gt, torch.tensor([0]), torch.tensor([1]))
    assert abs(float(t) - 0.5) < 1e-12 and float(r) < 1e-12


def test_flow_epe_by_hand():
    # two frames 2x2, unit depth, identity intrinsics-like K; estimate frame 1 translated by 0.1 in x
    K = torch.tensor([[10.0, 10.0, 0.5, 0.5]] * 2, dtype=torch.float64)
    gt = lie.identity(2, dtype=torch.float64)
    est = gt.clone()
    est[1, 0] = 0.1  # world-to-camera x translation: every pixel at depth 1 moves by fx * 0.1 = 1 px
    disps = torch.ones(2, 2, 2, dtype=torch.float64)
    disps_gt = disps.clone()
    disps_gt[0, 0, 0] = 0.0  # one invalid ground-truth pixel: excluded from the mean
    disps_est = disps.clone()
    disps_est[0, 1, 1] = 0.5  # depth 2 at this pixel: it moves by 0.5 px instead of 1
    e = flow_epe(est, disps_est, gt, disps_gt, K, torch.tensor([0]), torch.tensor([1]))
    # valid pixels (0,1), (1,0), (1,1): errors 1, 1, 0.5 px
    assert math.isclose(float(e), (1 + 1 + 0.5) / 3, rel_tol=1e-9)


def test_neighbour_edges():
    ii, jj = torch.tensor([0, 1, 0, 2, 3]), torch.tensor([1, 0, 2, 3, 1])
    a, b = neighbour_edges(ii, jj)
    assert a.tolist() == [0, 1, 2] and b.tolist() == [1, 0, 3]


def _wall_and_bar(b: float, fx: float = 32.0, w: int = 64, h: int = 4, bar=(-0.3, 0.1)):
    """Two cameras looking down +z, the second moved by ``b`` along x: a wall at depth 4 and a bar
    (all rows, world x in ``bar``) at depth 2; inverse depths rendered analytically per camera."""
    cx = (w - 1) / 2
    u = torch.arange(w, dtype=torch.float64)
    disps = []
    for c in (0.0, b):
        x_bar = (u - cx) / fx * 2.0 + c  # where the ray meets the bar's plane
        on_bar = (x_bar >= bar[0]) & (x_bar <= bar[1])
        disps.append(torch.where(on_bar, 0.5, 0.25).expand(h, w))
    poses = torch.tensor([[0, 0, 0, 0, 0, 0, 1.0], [-b, 0, 0, 0, 0, 0, 1.0]], dtype=torch.float64)  # T_cw
    K = torch.tensor([[fx, fx, cx, (h - 1) / 2]] * 2, dtype=torch.float64)
    return poses, torch.stack(disps), K, u, cx


def test_occlusion_test_against_analytic_parallax():
    """Wall pixels of frame 0 whose ray meets the bar in frame 1 are hidden, nothing else is (one
    column of slack at each analytic boundary for the nearest-pixel lookup); from the same viewpoint
    nothing is hidden, and gt_flow's mask is the depth mask times the visibility."""
    from stvo.train.losses import gt_flow, visible_in_target

    b, fx, bar = 0.8, 32.0, (-0.3, 0.1)
    poses, disps, K, u, cx = _wall_and_bar(b, fx, bar=bar)
    ii, jj = torch.tensor([0]), torch.tensor([1])
    coords, valid = gt_flow(poses, disps, K, ii, jj, occlusion_tol=0.05)
    vis = visible_in_target(poses, disps, K, ii, jj, coords, 0.05)[0, 0]
    # analytic: a wall point (depth 4) of frame 0 seen from camera 1 along the ray that meets z=2 at
    x_wall = (u - cx) / fx * 4.0
    x_at_bar = b + (x_wall - b) * 0.5
    on_bar0 = disps[0, 0] == 0.5
    hidden = (~on_bar0) & (x_at_bar >= bar[0]) & (x_at_bar <= bar[1])
    u1 = fx * (x_wall - b) / 4.0 + cx
    inside = (u1 > -0.5) & (u1 < 63.5)
    expect = (~(hidden & inside)).double()
    boundary = (expect[1:] != expect[:-1])
    slack = torch.zeros(64, dtype=torch.bool)
    slack[1:] |= boundary
    slack[:-1] |= boundary
    assert int((1 - expect).sum()) >= 4  # the test scene does occlude
    assert torch.equal(vis[~slack], expect[~slack])
    assert bool((vis[on_bar0] == 1).all())  # the bar itself stays visible
    assert torch.equal(valid[0], vis.expand_as(valid[0]))  # every pixel has depth here
    # the same viewpoint: nothing hidden
    p0, d0, K0, _, _ = _wall_and_bar(0.0, fx, bar=bar)
    c0, _ = gt_flow(p0, d0, K0, ii, jj)
    assert bool((visible_in_target(p0, d0, K0, ii, jj, c0, 0.05) == 1).all())
    # no test: DROID's mask (depth only)
    _, valid0 = gt_flow(poses, disps, K, ii, jj)
    assert bool((valid0 == 1).all())
