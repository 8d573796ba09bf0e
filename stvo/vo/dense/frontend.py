"""The DROID-VO frontend: initialisation, keyframe updates and sliding-window dense BA.

One *update* (DROID ``FactorGraph.update``): reproject the active edges with the current poses
and inverse depths, ask the matcher for targets and weights, append the inactive edges whose
ends are both ``>= t0 - inactive_margin``, and run :func:`stvo.geom.ba.dense_ba` for ``ba_iters``
Gauss-Newton iterations with poses before ``t0 = max(1, min(ii) + 1)`` fixed.

Initialisation (``warmup`` keyframes): neighbourhood edges ``|i - j| <= 3``, ``warmup_iters``
updates, proximity edges (radius 2, NMS 2), ``warmup_iters`` more updates; edges whose source
is older than ``n - 4`` become inactive.

Per new keyframe ``t1 - 1``: age-out old edges, proximity edges from the last ``new_edge_span``
keyframes to the last ``frontend_window``, ``iters1`` updates, remove keyframe ``t1 - 2`` when
its distance to ``t1 - 3`` is below ``keyframe_thresh`` (else ``iters2`` more updates).

Matcher-specific steps come from the matcher's :class:`~stvo.vo.matchers.base.FrontendSchedule`
(``dis``: consecutive edges first at initialisation, motion-only pre-alignment of each new
keyframe). All slot-indexed state, the graph included, lives in the
:class:`~stvo.vo.dense.buffer.KeyframeWindow`; :meth:`Frontend.snapshot` / :meth:`Frontend.restore`
roll back the window and the frontend's own counters together.
"""
from __future__ import annotations

import torch

from stvo.geom import ba as geom_ba
from stvo.geom.projective import coords_grid, frame_distance, reproject
from stvo.vo.dense.buffer import KeyframeWindow
from stvo.vo.dense.config import DenseConfig
from stvo.vo.dense.graph import neighborhood_edges, proximity_edges
from stvo.vo.matchers.base import Matcher

# DROID __initialize: after init, edges with a source older than n - 4 are made inactive.
INIT_KEEP_RECENT = 4


class Frontend:
    """Sliding-window optimisation of the keyframe window.

    Args:
        config: VO configuration.
        matcher: correspondence source.
        window: the keyframe window (all slot-indexed state, the frame graph included).

    Attributes:
        initialized: the map was initialised (:meth:`initialize` ran).
        estimate_valid: the poses and depths are an estimate (not the initial values), so the
            flow they induce is a meaningful hint for new edges.
        n_updates: number of :meth:`update` calls.
    """

    def __init__(self, config: DenseConfig, matcher: Matcher, window: KeyframeWindow):
        self.cfg = config
        self.matcher = matcher
        self.window = window
        self.initialized = False
        self.estimate_valid = False
        self.n_updates = 0
        self.n_ba_edges = 0  # edges (active + inactive) summed over the BA calls of update()

    @property
    def graph(self):
        """The window's frame graph (:class:`~stvo.vo.dense.graph.FactorGraph`)."""
        return self.window.graph

    # -- rollback ----------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Everything an update can change: the window (with the graph) and the counters."""
        return dict(window=self.window.snapshot(), initialized=self.initialized,
                    estimate_valid=self.estimate_valid, n_updates=self.n_updates)

    def restore(self, snap: dict) -> None:
        self.window.restore(snap["window"])
        self.initialized, self.estimate_valid = snap["initialized"], snap["estimate_valid"]
        self.n_updates = snap["n_updates"]

    # -- helpers ---------------------------------------------------------------------------------
    def distance(self, ii: torch.Tensor, jj: torch.Tensor, bidirectional: bool = True) -> torch.Tensor:
        """DROID frame distance between slots (1/8 pixels), ``(E,)``."""
        w, n = self.window, self.window.n
        dev = w.device
        return frame_distance(w.poses[:n], w.disps[:n], w.intrinsics[:n], ii.to(dev), jj.to(dev),
                              beta=self.cfg.beta, bidirectional=bidirectional)

    def add_edges(self, ii: torch.Tensor, jj: torch.Tensor, remove_oldest: bool, fresh: int | None = None) -> int:
        """Add new edges (duplicates dropped) with their matcher state; returns how many.

        ``fresh``: slot whose inverse depth is not estimated yet (its induced flow is no hint).
        """
        ii, jj = self.graph.filter_new(ii, jj)
        if ii.numel() == 0:
            return 0
        w, n = self.window, self.window.n
        dev = w.device
        rep = reproject(w.poses[:n], w.disps[:n], w.intrinsics[:n], ii.to(dev), jj.to(dev))
        grid = coords_grid(w.ht, w.wd, dtype=rep.coords.dtype, device=dev)
        hint = (rep.coords - grid) * rep.valid[..., None] if self.estimate_valid else None
        state = self.matcher.init_edges(w.data[:n], ii, jj, init_flow=hint, fresh=fresh)
        self.graph.add(ii, jj, state, rep.coords, remove_oldest=remove_oldest)
        return int(ii.numel())

    def prealign(self, iters: int) -> None:
        """Motion-only alignment of the newest keyframe on the edge from the previous one.

        Project decision for matchers that compute correspondences once per edge
        (``FrontendSchedule.prealign_iters``, ``dis``): the
        new keyframe starts at the previous pose (DROID); aligning it first makes the flow
        induced by the estimate a good initialisation for its other edges. Poses of the older
        keyframes and all depths are untouched.
        """
        w, n = self.window, self.window.n
        if n < 2:
            return
        dev = w.device
        ii = torch.tensor([n - 2], device=dev)
        jj = torch.tensor([n - 1], device=dev)
        state = self.matcher.init_edges(w.data[:n], ii.cpu(), jj.cpu(), init_flow=None, fresh=n - 1)
        poses = w.poses[:n]
        for _ in range(iters):
            rep = reproject(poses, w.disps[:n], w.intrinsics[:n], ii, jj)
            step = self.matcher.step(state, w.data[:n], ii, jj, rep.coords, rep.valid, disps=w.disps[:n],
                                     target_prev=rep.coords, temporal=False)
            state = step.state
            poses = geom_ba.motion_only_ba(poses, w.disps[:n], w.intrinsics[:n], step.targets, step.weights,
                                           ii, jj, n - 1, n, iters=self.cfg.ba_iters)
        if torch.isfinite(poses).all():
            w.poses[:n] = poses.detach()

    def add_proximity_edges(self, src_lo: int, dst_lo: int, radius: int, nms: int, remove_oldest: bool,
                            fresh: int | None = None) -> int:
        ii, jj = proximity_edges(
            self.distance, self.window.n, src_lo, dst_lo, radius, nms, self.cfg.frontend_thresh,
            self.cfg.max_factors, torch.cat([self.graph.ii, self.graph.ii_inac]),
            torch.cat([self.graph.jj, self.graph.jj_inac]),
        )
        return self.add_edges(ii, jj, remove_oldest, fresh=fresh)

    # -- one update ------------------------------------------------------------------------------
    def update(self, t0: int | None = None, t1: int | None = None, use_inactive: bool = True,
               inactive_lo: int | None = None) -> None:
        """One matcher update followed by ``ba_iters`` iterations of dense BA (DROID ``update``).

        ``inactive_lo``: inactive edges with both ends ``>= inactive_lo`` take part (default
        DROID's ``t0 - inactive_margin``).
        """
        g, w, n = self.graph, self.window, self.window.n
        if not g.has_edges():
            return
        dev = w.device
        ii, jj = g.ii.to(dev), g.jj.to(dev)
        rep = reproject(w.poses[:n], w.disps[:n], w.intrinsics[:n], ii, jj)
        step = self.matcher.step(g.state, w.data[:n], ii, jj, rep.coords, rep.valid, disps=w.disps[:n],
                                 target_prev=g.target, slot_states=w.slot_states)
        g.state, g.target, g.weight = step.state, step.targets, step.weights
        w.apply_step(step)
        self._update_confidence(ii, step.weights)

        if t0 is None:
            t0 = max(1, int(g.ii.min()) + 1)
        t1 = n if t1 is None else t1
        targets, weights = step.targets, step.weights
        if use_inactive and g.ii_inac.numel() > 0:
            m = g.inactive_in(t0 - self.cfg.inactive_margin if inactive_lo is None else inactive_lo)
            if m.any():
                md = m.to(dev)
                ii = torch.cat([g.ii_inac[m].to(dev), ii])
                jj = torch.cat([g.jj_inac[m].to(dev), jj])
                targets = torch.cat([g.target_inac[md], targets])
                weights = torch.cat([g.weight_inac[md], weights])
        eta = self.cfg.damping_scale * w.eta[:n] + self.cfg.damping_eps
        poses, disps = geom_ba.dense_ba(w.poses[:n], w.disps[:n], w.intrinsics[:n], targets, weights, eta,
                                        ii, jj, t0, t1, iters=self.cfg.ba_iters)
        w.poses[:n] = poses.detach()
        w.disps[:n] = disps.detach()
        g.age = g.age + 1
        self.n_updates += 1
        self.n_ba_edges += int(ii.numel())

    def _update_confidence(self, ii: torch.Tensor, weights: torch.Tensor) -> None:
        """Per-slot confidence (1/8): mean over a slot's outgoing edges of the smaller weight component."""
        w = self.window
        per_edge = weights.min(dim=-1).values  # (E, h, w)
        acc = torch.zeros_like(w.conf[: w.n])
        cnt = torch.zeros(w.n, dtype=per_edge.dtype, device=per_edge.device)
        acc.index_add_(0, ii, per_edge)
        cnt.index_add_(0, ii, torch.ones_like(ii, dtype=per_edge.dtype))
        has = cnt > 0
        w.conf[: w.n][has] = (acc[has] / cnt[has, None, None]).clamp(0.0, 1.0)

    # -- initialisation and keyframe updates -----------------------------------------------------
    def initialize(self) -> None:
        """DROID ``__initialize`` over all keyframes in the window (first pose fixed).

        With ``FrontendSchedule.init_consecutive_first`` (``dis``) the consecutive edges come
        alone first (their flows were tracked frame by frame), so that the longer edges added
        next can be initialised with the flow induced by that first estimate.
        """
        cfg, n = self.cfg, self.window.n
        if self.matcher.schedule.init_consecutive_first:
            ii, jj = neighborhood_edges(0, n, 1)
            self.add_edges(ii, jj, remove_oldest=False)
            for _ in range(cfg.warmup_iters):
                self.update(t0=1)
            self.estimate_valid = True
        ii, jj = neighborhood_edges(0, n, cfg.warmup_radius)
        self.add_edges(ii, jj, remove_oldest=False)
        for _ in range(cfg.warmup_iters):
            self.update(t0=1)
        self.initialized = self.estimate_valid = True
        self.add_proximity_edges(0, 0, cfg.warmup_prox_radius, cfg.warmup_prox_nms, remove_oldest=False)
        for _ in range(cfg.warmup_iters):
            self.update(t0=1)
        self.graph.remove(self.graph.ii < n - INIT_KEEP_RECENT, store=True)

    def final_ba(self, updates: int) -> None:
        """Joint optimisation of the whole window when the stream ends (project decision).

        ``updates`` updates with only the first slot's pose fixed and every stored edge (active and
        inactive) in the BA: the sliding window never optimised the oldest keyframes together
        with the newest ones, which lets the scale drift along the sequence; at the end all of
        them can be. Poses / depths that come out non-finite are discarded (the window keeps
        its previous values).
        """
        if updates <= 0 or not self.graph.has_edges() or self.window.n < 3:
            return
        w, n = self.window, self.window.n
        poses, disps = w.poses[:n].clone(), w.disps[:n].clone()
        for _ in range(updates):
            self.update(t0=1, inactive_lo=0)
        if not w.is_finite():
            w.poses[:n], w.disps[:n] = poses, disps

    def add_keyframe(self) -> dict | None:
        """Optimise after a new keyframe was appended (DROID ``__update``).

        Returns:
            the removed slot's contents (a redundant keyframe that becomes an ordinary frame), or None.
        """
        cfg, g = self.cfg, self.graph
        g.remove(g.age > cfg.max_age, store=True)
        t1 = self.window.n
        if self.matcher.schedule.prealign_iters > 0:
            self.prealign(self.matcher.schedule.prealign_iters)
        self.add_proximity_edges(t1 - cfg.new_edge_span, max(t1 - cfg.frontend_window, 0), cfg.frontend_radius,
                                 cfg.frontend_nms, remove_oldest=True, fresh=t1 - 1)
        for _ in range(cfg.iters1):
            self.update()
        removed = None
        if t1 >= 3:
            d = self.distance(torch.tensor([t1 - 3]), torch.tensor([t1 - 2]))
            if float(d[0]) < cfg.keyframe_thresh:
                removed = self.window.remove(t1 - 2)
        if removed is None:
            for _ in range(cfg.iters2):
                self.update()
        return removed
