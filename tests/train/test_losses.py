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
