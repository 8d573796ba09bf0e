"""DROID's training losses: geodesic pose loss, residual loss, flow loss, step weighting.

``total = sum_k gamma ** (n - k - 1) * (w_pose * geodesic_k + w_res * residual_k + w_flow * flow_k)``
over the ``n`` returned update steps (DROID: ``gamma = 0.9``, weights 10 / 0.01 / 0.05).

* geodesic: for every edge ``(i, j)`` the relative poses ``dG = G_j G_i^-1`` (ground truth) and
  ``dP = P_j P_i^-1`` (estimate), ``[tau, phi] = log(dG dP^-1)``; the loss is
  ``mean ||tau|| + mean ||phi||`` over edges (translation and rotation parts of the tangent).
* residual: ``mean |valid * (target - coords1)|`` of the BA's flow residuals (1/8 px).
* flow: end-point error at full resolution between the flow induced by the estimated poses and
  upsampled inverse depths and the flow induced by the ground truth, on edges with ``|i - j| = 1``,
  averaged over pixels that are valid in the ground truth: with depth in the source frame and,
  with an occlusion tolerance (``occlusion_tol`` > 0, :func:`visible_in_target`), not hidden
  behind a nearer surface of the target frame's own depth.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from stvo.geom import lie
from stvo.geom.projective import backproject, reproject, sample_at_pixels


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


def visible_in_target(poses_cw: torch.Tensor, disps: torch.Tensor, intrinsics: torch.Tensor, ii: torch.Tensor,
                      jj: torch.Tensor, coords: torch.Tensor, tol: float) -> torch.Tensor:
    """Depth-buffer occlusion test of the reprojection ``coords`` of frames ``ii`` into ``jj``.

    A pixel of frame ``i`` is hidden in frame ``j`` when frame ``j``'s own inverse depth at the
    reprojected position (nearest pixel) exceeds the point's inverse depth in ``j`` by more than
    the relative tolerance ``tol``: a nearer surface is in front of it. Where frame ``j`` has no
    depth there (0) or the position falls outside the frame, nothing can be said and the pixel
    counts as visible.

    Args:
        poses_cw: ``(N, 7)`` world-to-camera poses; disps: ``(N, H, W)`` inverse depths (0 = none);
        intrinsics: ``(N, 4)``; ii, jj: ``(E,)`` edges; coords: ``(E, H, W, 2)`` their reprojection;
        tol: relative tolerance (> 0).
    Returns:
        ``(E, H, W)`` 1 visible / 0 hidden, in ``disps``' dtype.
    """
    G = lie.mul(poses_cw[jj], lie.inv(poses_cw[ii]))  # (E, 7)
    X1 = lie.act(G[:, None, None], backproject(disps[ii], intrinsics[ii]))  # (E, H, W, 4) [x, y, z, d]
    inv_in_j = X1[..., 3] / X1[..., 2].clamp(min=1e-6)  # the point's inverse depth seen from j
    seen = sample_at_pixels(disps[jj][:, None], coords, "nearest")[:, 0]  # (E, H, W) j's own inverse depth there (0: none / outside)
    hidden = (seen > 0) & (seen > inv_in_j * (1.0 + tol))
    return (~hidden).to(disps.dtype)


def gt_flow(poses_gt: torch.Tensor, disps_gt: torch.Tensor, intrinsics: torch.Tensor, ii: torch.Tensor,
            jj: torch.Tensor, occlusion_tol: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth reprojection ``(coords (E, H, W, 2), valid (E, H, W))`` of edges ``ii -> jj``:
    valid where the source pixel has depth and, with ``occlusion_tol`` > 0, where it is not hidden
    in the target frame (:func:`visible_in_target`)."""
    gt = reproject(poses_gt, disps_gt, intrinsics, ii, jj)
    valid = gt.valid * (disps_gt[ii] > 0).to(gt.valid.dtype)
    if occlusion_tol > 0:
        valid = valid * visible_in_target(poses_gt, disps_gt, intrinsics, ii, jj, gt.coords, occlusion_tol)
    return gt.coords, valid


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
                  weights: LossWeights | None = None, occlusion_tol: float = 0.0) -> tuple[torch.Tensor, dict]:
    """Total loss over the steps of a :class:`stvo.net.stvonet.TrainOutput`.

    Args:
        out: training forward output (lists of poses, upsampled inverse depths, residuals).
        poses_gt: ``(N, 7)``; disps_gt: ``(N, H, W)``; intrinsics: ``(N, 4)`` at full resolution.
        occlusion_tol: the flow loss's occlusion test (:func:`gt_flow`; 0: none, DROID's).
    Returns:
        ``(total, metrics)``: metrics of the last step (floats): ``geo_t``, ``geo_r``, ``residual``,
        ``flow_epe`` and the weighted parts.
    """
    w = weights or LossWeights()
    n = len(out.poses_cw)
    fi, fj = neighbour_edges(out.ii, out.jj)
    gt = gt_flow(poses_gt, disps_gt, intrinsics, fi, fj, occlusion_tol) if len(fi) else None  # the same for every step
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
