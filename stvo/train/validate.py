"""Validation on held-out clips: flow end-point error and Sim(3) ATE of the unrolled forward."""
from __future__ import annotations

import numpy as np
import torch

from stvo.eval.ate import ate
from stvo.geom import lie
from stvo.train.clips import Clip
from stvo.train.losses import flow_epe, neighbour_edges

VAL_SEED_KEY = 7919  # validation clips use their own seed stream (never a training step's)


def clip_metrics(model, clip: Clip, iters: int, sam_disps=None) -> dict:
    """Run the training forward without gradients and measure the last step.

    Returns:
        ``{"flow_epe": px at full resolution on |i-j| = 1 edges, "flow_epe_init": the same for the
        initial state, "ate": Sim(3) ATE in the clip's
        normalised units, "ate_rel": ATE / ground-truth path length}``.
    """
    net = model.module if hasattr(model, "module") else model
    with torch.no_grad():
        out = net(clip.images, clip.poses_init, clip.disps_init, clip.intrinsics8, clip.ii, clip.jj,
                  num_steps=iters, sam_disps=sam_disps, warm_target=clip.warm_target, warm_ok=clip.warm_ok)
    poses = out.poses_cw[-1]
    fi, fj = neighbour_edges(clip.ii, clip.jj)
    epe = float(flow_epe(poses, out.disps_up[-1], clip.poses_gt, clip.disps_gt, clip.intrinsics, fi, fj))
    T_wc_est = lie.to_matrix(lie.inv(poses)).double().cpu().numpy()
    T_wc_gt = lie.to_matrix(lie.inv(clip.poses_gt)).double().cpu().numpy()
    t = np.arange(len(T_wc_gt), dtype=np.float64)
    res = ate(t, T_wc_est, t, T_wc_gt, align="sim3")
    path = float(np.linalg.norm(np.diff(T_wc_gt[:, :3, 3], axis=0), axis=1).sum())
    # the same error for the initial state (poses of frame 1, inverse depth 1): what "not moving" scores
    epe0 = float(flow_epe(clip.poses_init, torch.ones_like(clip.disps_gt), clip.poses_gt, clip.disps_gt,
                          clip.intrinsics, fi, fj))
    return {"flow_epe": epe, "flow_epe_init": epe0, "ate": res.rmse, "ate_rel": res.rmse / max(path, 1e-9)}
