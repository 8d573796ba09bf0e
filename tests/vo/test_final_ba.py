"""The optional final joint BA of the whole keyframe window (``final_ba_updates``)."""
from __future__ import annotations

import numpy as np
import torch

from stvo.data.frame import Frame
from stvo.geom.projective import reproject
from stvo.vo.config import preset
from stvo.vo.matchers.dis import DISMatcher
from stvo.vo.dense.odometry import VisualOdometry
from tests.vo.conftest import synthetic


def _cost(window) -> float:
    """Weighted squared residual of every stored edge (active and inactive) at the current estimate."""
    g, n = window.graph, window.n
    ii = torch.cat([g.ii, g.ii_inac])
    jj = torch.cat([g.jj, g.jj_inac])
    tg = torch.cat([g.target, g.target_inac]) if g.target_inac is not None else g.target
    wt = torch.cat([g.weight, g.weight_inac]) if g.weight_inac is not None else g.weight
    rep = reproject(window.poses[:n], window.disps[:n], window.intrinsics[:n], ii, jj)
    r2 = ((tg - rep.coords) ** 2 * wt * rep.valid[..., None]).sum()
    return float(r2)


def test_final_ba_lowers_the_cost_of_all_stored_edges():
    seq = synthetic("handheld")
    cfg = preset("default", refine__enabled=False)  # the frontend on synthetic frames (conftest.run_vo)
    vo = VisualOdometry(cfg, DISMatcher(cfg.dis), "cpu", intrinsics=seq.intrinsics)
    # 40 frames, three times the motion per frame (as the rollback test): the map initialises
    for k, (t, im) in enumerate(zip(seq.timestamps[::3], seq.images[::3])):
        vo.track(Frame(float(t), im, seq.intrinsics, index=k, source_index=k))
    assert vo.frontend.initialized and vo.window.n >= 4
    first = vo.window.poses[0].clone()
    before = _cost(vo.window)
    vo.frontend.final_ba(8)
    assert torch.equal(vo.window.poses[0], first)  # the gauge: first pose fixed
    assert _cost(vo.window) < before
    res = vo.finish()
    assert np.isfinite(res.T_wc).all() and len(res.timestamps) == 40
