"""Poses of the non-keyframes (DROID ``PoseTrajectoryFiller``).

Each frame between two bracketing keyframes ``a`` and ``b`` (whose poses and inverse depths are
final) is initialised by SE3 log-linear interpolation in time of the world-to-camera poses,
``T = Exp(s log(T_b T_a^-1)) T_a`` with ``s = (t - t_a) / (t_b - t_a)``, and refined by
motion-only BA (:func:`stvo.geom.ba.motion_only_ba`) on the edges ``a -> frame`` and
``b -> frame`` (the keyframes' depths stay fixed), ``filler_iters`` updates, in batches of
``filler_batch`` frames. Frames after the last keyframe have only the left bracket.

Project extension (anchors): a keyframe that DROID's keyframe removal deleted from the window
leaves its last window-BA pose as a pose-only :class:`Anchor`. The initialisation interpolates
between the nearest anchors-or-brackets in time (piecewise, same formula), so that a long gap
between two surviving keyframes (e.g. a turn away and back, which the rotation-discounting frame
distance does not keep keyframes for) starts from poses optimised inside the window; a frame that
is itself an anchor starts at the anchor's pose.

A stop (Ctrl-C / SIGTERM, :mod:`stvo.utils.interrupt`) is looked at before each batch: once it is
requested, the remaining frames keep their initialisation (the interpolated poses, no motion-only
BA), so that the trajectory is complete at once; :attr:`TrajectoryFiller.n_interpolated` counts them.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Sequence

import torch

from stvo.geom import ba as geom_ba
from stvo.geom import lie
from stvo.geom.projective import coords_grid, reproject
from stvo.utils.interrupt import stop_requested
from stvo.vo.dense.config import DenseConfig
from stvo.vo.matchers.base import FrameData, Matcher

# DROID adds 1e-3 to the keyframe time gap before dividing (no division by zero).
_DT_EPS = 1e-3


@dataclass
class Bracket:
    """A keyframe bracketing the frames to fill."""

    time: float  # timestamp (or frame index)
    pose_cw: torch.Tensor  # (7,) world-to-camera
    disps: torch.Tensor  # (h, w) inverse depth at 1/8
    data: FrameData  # matcher data of the keyframe
    frame_index: int = -1  # index in the input stream


@dataclass
class Anchor:
    """A removed keyframe's last window-BA pose (pose only: no depths, no matcher data)."""

    time: float  # timestamp (or frame index)
    pose_cw: torch.Tensor  # (7,) world-to-camera
    frame_index: int = -1  # index in the input stream


def interpolate_poses(a: Bracket | Anchor, b: Bracket | Anchor | None, times: torch.Tensor) -> torch.Tensor:
    """SE3 log-linear interpolation of world-to-camera poses (DROID filler initialisation).

    Args:
        a, b: bracketing keyframes (``b`` None: constant pose ``a``).
        times: (M,) times of the frames.
    Returns:
        (M, 7) world-to-camera poses.
    """
    Pa = a.pose_cw.double()
    M = times.numel()
    if b is None:
        return Pa.expand(M, 7).to(a.pose_cw.dtype).clone()
    Pb = b.pose_cw.double()
    dt = float(b.time - a.time) + _DT_EPS
    v = lie.log(lie.mul(Pb, lie.inv(Pa))) / dt  # (6,)
    s = (times.double() - float(a.time))[:, None]
    return lie.mul(lie.exp(v[None] * s), Pa[None].expand(M, 7)).to(a.pose_cw.dtype)


def interpolate_piecewise(a: Bracket | Anchor, b: Bracket | Anchor | None, anchors: Sequence[Anchor], times: torch.Tensor) -> torch.Tensor:
    """Piecewise SE3 interpolation over the knots ``a``, ``anchors`` (by time) and ``b``.

    Each time is interpolated between the nearest knots before and after it (:func:`interpolate_poses`);
    after the last knot the pose is constant (as with ``b`` None).

    Args:
        a, b: bracketing keyframes (``b`` None: no right bracket).
        anchors: pose-only knots strictly between ``a`` and ``b`` in time.
        times: (M,) times of the frames.
    Returns:
        (M, 7) world-to-camera poses.
    """
    dev, dt = a.pose_cw.device, a.pose_cw.dtype
    ordered = [a] + sorted(anchors, key=lambda k: k.time) + ([] if b is None else [b])
    knots = [Anchor(float(k.time), k.pose_cw.to(dev, dt)) for k in ordered]  # on a's device / dtype
    kt = torch.tensor([k.time for k in knots], dtype=torch.float64)
    # index of the last knot at or before each time (frames precede no knot: a is the earliest)
    left = (torch.searchsorted(kt, times.double().cpu(), right=True) - 1).clamp(0, len(knots) - 1)
    out = torch.empty(times.numel(), 7, dtype=dt, device=dev)
    for k in torch.unique(left).tolist():  # loop over knot intervals (few), vectorised inside
        m = left == k
        nxt = knots[k + 1] if k + 1 < len(knots) else None
        out[m.to(dev)] = interpolate_poses(knots[k], nxt, times[m.to(times.device)])
    return out


class TrajectoryFiller:
    """Motion-only refinement of non-keyframe poses between final keyframes.

    Args:
        config: VO configuration (``filler_batch``, ``filler_iters``, ``ba_iters``).
        matcher: the same matcher as the frontend.
        intrinsics8: (4,) intrinsics at 1/8 resolution.
    """

    def __init__(self, config: DenseConfig, matcher: Matcher, intrinsics8: torch.Tensor):
        self.cfg = config
        self.matcher = matcher
        self.K8 = intrinsics8
        self.n_fallback = 0  # frames that kept the interpolated pose because BA was not finite
        self.n_interpolated = 0  # frames left at the interpolated pose because a stop was requested

    def fill(self, a: Bracket, b: Bracket | None, times: Sequence[float], data: Sequence[FrameData],
             anchors: Sequence[Anchor] = ()) -> torch.Tensor:
        """World-to-camera poses (M, 7) of the frames at ``times`` with matcher ``data``.

        ``anchors``: poses of removed keyframes between ``a`` and ``b`` (knots of the initialisation).
        After a stop request (checked before each batch) the remaining frames get the interpolated
        initialisation only (module docstring).
        """
        out = []
        bs = self.cfg.filler_batch
        for s in range(0, len(times), bs):
            if stop_requested():  # stopping: the rest at its initialisation, no BA
                rest = torch.tensor(list(times[s:]), dtype=torch.float64, device=a.pose_cw.device)
                out.append(interpolate_piecewise(a, b, anchors, rest))
                self.n_interpolated += rest.numel()
                break
            out.append(self._fill_batch(a, b, list(times[s:s + bs]), list(data[s:s + bs]), anchors))
        if not out:
            return torch.zeros(0, 7, dtype=a.pose_cw.dtype, device=a.pose_cw.device)
        return torch.cat(out)

    def _fill_batch(self, a: Bracket, b: Bracket | None, times: list[float], data: list[FrameData],
                    anchors: Sequence[Anchor] = ()) -> torch.Tensor:
        dev, dt = a.pose_cw.device, a.pose_cw.dtype
        M = len(times)
        t = torch.tensor(times, dtype=torch.float64, device=dev)
        init = interpolate_piecewise(a, b, anchors, t)
        brackets = [a] if b is None else [a, b]
        nb = len(brackets)
        poses = torch.cat([torch.stack([k.pose_cw for k in brackets]), init])  # (nb + M, 7)
        h, w = a.disps.shape
        disps = torch.cat([torch.stack([k.disps for k in brackets]), torch.ones(M, h, w, dtype=dt, device=dev)])
        K = self.K8.to(dev, dt).reshape(1, 4).expand(nb + M, 4).contiguous()
        frames = torch.arange(nb, nb + M, device=dev)
        ii = torch.cat([torch.full((M,), k, dtype=torch.long, device=dev) for k in range(nb)])
        jj = frames.repeat(nb)
        all_data = [k.data for k in brackets] + list(data)
        rep = reproject(poses, disps, K, ii, jj)
        grid = coords_grid(h, w, dtype=rep.coords.dtype, device=dev)
        hint = (rep.coords - grid) * rep.valid[..., None]  # flow induced by the interpolated poses
        state = self.matcher.init_edges(all_data, ii.cpu(), jj.cpu(), init_flow=hint)
        target = rep.coords
        for _ in range(self.cfg.filler_iters):
            rep = reproject(poses, disps, K, ii, jj)
            step = self.matcher.step(state, all_data, ii, jj, rep.coords, rep.valid, disps=disps,
                                     target_prev=target, temporal=False)
            state, target = step.state, step.targets
            poses = geom_ba.motion_only_ba(poses, disps, K, step.targets, step.weights, ii, jj, nb, nb + M,
                                           iters=self.cfg.ba_iters).detach()
        res = poses[nb:]
        bad = ~torch.isfinite(res).all(dim=-1)
        if bad.any():
            self.n_fallback += int(bad.sum())
            warnings.warn(f"trajectory filler: {int(bad.sum())} non-finite poses replaced by interpolation")
            res = torch.where(bad[:, None], init, res)
        return res
