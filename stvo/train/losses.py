"""DROID's training losses: geodesic pose loss, residual loss, flow loss, step weighting.

``total = sum_k gamma ** (n - k - 1) * (w_pose * geodesic_k + w_res * residual_k + w_flow * flow_k)``
over the ``n`` returned update steps (DROID: ``gamma = 0.9``, weights 10 / 0.01 / 0.05).

* geodesic: for every edge ``(i, j)`` the relative poses ``dG = G_j G_i^-1`` (ground truth) and
  ``dP = P_j P_i^-1`` (estimate), ``[tau, phi] = log(dG dP^-1)``; the loss is
  ``mean ||tau|| + mean ||phi||`` over edges (translation and rotation parts of the tangent).
* residual: ``mean |valid * (target - coords1)|`` of the BA's flow residuals (1/8 px).
* flow: end-point error at full resolution between the flow induced by the estimated poses and
  upsampled inverse depths and the flow induced by the ground truth, on edges with ``|i - j| = 1``,
  averaged over pixels that are valid in the ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from stvo.geom import lie
from stvo.geom.projective import reproject


@dataclass
class LossWeights:
    pose: float = 10.0  # DROID
    residual: float = 0.01  # DROID
    flow: float = 0.05  # DROID
    gamma: float = 0.9  # DROID: step weight gamma ** (n - k - 1)


def geodesic_loss(poses_est: torch.Tensor, poses_gt: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor):
    """``(mean ||tau||, mean ||phi||)`` of the relative-pose errors on edges ``ii -> jj``.

    Args:
        poses_est, poses_gt: ``(N, 7)`` world-to-camera poses.
        ii, jj: ``(E,)`` edges.
    Returns:
        two scalars (translation, rotation in radians).
    """
    dP = lie.mul(poses_est[jj], lie.inv(poses_est[ii]))
    dG = lie.mul(poses_gt[jj], lie.inv(poses_gt[ii]))
    d = lie.log(lie.mul(dG, lie.inv(dP)))
    return d[..., :3].norm(dim=-1).mean(), d[..., 3:6].norm(dim=-1).mean()


def residual_loss(residual: torch.Tensor) -> torch.Tensor:
    """``mean |r|`` of ``(E, h, w, 2)`` masked residuals."""
    return residual.abs().mean()


def gt_flow(poses_gt: torch.Tensor, disps_gt: torch.Tensor, intrinsics: torch.Tensor, ii: torch.Tensor,
            jj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth reprojection ``(coords (E, H, W, 2), valid (E, H, W))`` of edges ``ii -> jj``."""
    gt = reproject(poses_gt, disps_gt, intrinsics, ii, jj)
    return gt.coords, gt.valid * (disps_gt[ii] > 0).to(gt.valid.dtype)


def flow_epe(poses_est: torch.Tensor, disps_est: torch.Tensor, poses_gt: torch.Tensor, disps_gt: torch.Tensor,
             intrinsics: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, gt=None) -> torch.Tensor:
    """Mean end-point error (px) of the induced flow on the given edges, over ground-truth-valid pixels.

    Args:
        poses_est, poses_gt: ``(N, 7)`` world-to-camera.
        disps_est, disps_gt: ``(N, H, W)`` inverse depths (``disps_gt`` 0 = invalid).
        intrinsics: ``(N, 4)`` at ``(H, W)``.
        ii, jj: ``(E,)`` edges.
        gt: :func:`gt_flow` of the same edges, when already computed (it does not change between steps).
    """
    gt_coords, valid = gt if gt is not None else gt_flow(poses_gt, disps_gt, intrinsics, ii, jj)
    est = reproject(poses_est, disps_est, intrinsics, ii, jj)
    epe = (est.coords - gt_coords).norm(dim=-1)
    return (valid * epe).sum() / valid.sum().clamp(min=1.0)


def neighbour_edges(ii: torch.Tensor, jj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The edges with ``|i - j| = 1`` (DROID's flow-loss edges)."""
    keep = (ii - jj).abs() == 1
    return ii[keep], jj[keep]


def sequence_loss(out, poses_gt: torch.Tensor, disps_gt: torch.Tensor, intrinsics: torch.Tensor,
                  weights: LossWeights | None = None) -> tuple[torch.Tensor, dict]:
    """Total loss over the steps of a :class:`stvo.net.stvonet.TrainOutput`.

    Args:
        out: training forward output (lists of poses, upsampled inverse depths, residuals).
        poses_gt: ``(N, 7)``; disps_gt: ``(N, H, W)``; intrinsics: ``(N, 4)`` at full resolution.
    Returns:
        ``(total, metrics)``: metrics of the last step (floats): ``geo_t``, ``geo_r``, ``residual``,
        ``flow_epe`` and the weighted parts.
    """
    w = weights or LossWeights()
    n = len(out.poses_cw)
    fi, fj = neighbour_edges(out.ii, out.jj)
    gt = gt_flow(poses_gt, disps_gt, intrinsics, fi, fj) if len(fi) else None  # the same for every step
    total = poses_gt.new_zeros(())
    last = {}
    for k in range(n):
        gk = w.gamma ** (n - k - 1)
        tau, phi = geodesic_loss(out.poses_cw[k], poses_gt, out.ii, out.jj)
        res = residual_loss(out.residuals[k])
        flow = flow_epe(out.poses_cw[k], out.disps_up[k], poses_gt, disps_gt, intrinsics, fi, fj, gt) if len(fi) else res.new_zeros(())
        total = total + gk * (w.pose * (tau + phi) + w.residual * res + w.flow * flow)
        if k == n - 1:
            last = {k: float(v.detach()) for k, v in (("geo_t", tau), ("geo_r", phi), ("residual", res), ("flow_epe", flow))}
    last["loss"] = float(total.detach())
    return total, last
