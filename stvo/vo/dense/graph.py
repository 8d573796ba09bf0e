"""The keyframe graph (DROID's FactorGraph, index logic only).

Nodes are keyframe slots ``0..N-1`` of the sliding window (:class:`stvo.vo.dense.buffer.KeyframeWindow`);
a directed edge ``(i, j)`` says "match frame ``i`` into frame ``j``". The graph keeps

* active edges ``ii, jj (E,)`` with their age (number of updates they took part in) and the
  matcher's per-edge state (a dict of tensors with leading dimension ``E``: hidden state,
  fixed DIS targets, ...);
* inactive edges: edges removed for age or count, frozen with their last target and weight.
  They still constrain BA (DROID ``use_inactive``) while both ends are inside the window.

Edge construction follows DROID-SLAM: neighbourhood edges ``|i - j| <= r`` for initialisation,
proximity edges by frame distance with non-maximum suppression and forced radius-``rad`` edges,
at most ``max_factors`` active edges (the oldest are made inactive).
"""
from __future__ import annotations

from typing import Callable

import torch

EdgeState = dict[str, torch.Tensor]
# Distances above this are treated as "no overlap" (DROID add_proximity_factors: d > 100 -> inf).
MAX_DISTANCE = 100.0


def neighborhood_edges(t0: int, t1: int, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All edges ``(i, j)``, ``i != j``, ``t0 <= i, j < t1``, ``|i - j| <= radius`` (DROID init).

    Returns:
        ``ii, jj`` (E,) int64.
    """
    idx = torch.arange(t0, t1)
    ii, jj = torch.meshgrid(idx, idx, indexing="ij")
    ii, jj = ii.reshape(-1), jj.reshape(-1)
    keep = ((ii - jj).abs() <= radius) & (ii != jj)
    return ii[keep], jj[keep]


def _suppress(d: torch.Tensor, ci: torch.Tensor, cj: torch.Tensor, ei: torch.Tensor, ej: torch.Tensor, nms: int) -> None:
    """Set ``d[k] = inf`` for candidates ``(ci[k], cj[k])`` near an edge ``(ei, ej)`` (in place).

    DROID's rule: candidate ``(i + di, j + dj)`` is suppressed by edge ``(i, j)`` when
    ``|di| + |dj| <= max(min(|i - j| - 2, nms), 0)``.
    """
    if ei.numel() == 0:
        return
    r = torch.clamp(torch.clamp((ei - ej).abs() - 2, max=nms), min=0)  # (M,)
    manhattan = (ci[:, None] - ei[None, :]).abs() + (cj[:, None] - ej[None, :]).abs()  # (C, M)
    hit = (manhattan <= r[None, :]).any(dim=1)
    d[hit] = float("inf")


def proximity_edges(
    distance: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    t: int,
    src_lo: int,
    dst_lo: int,
    radius: int,
    nms: int,
    thresh: float,
    max_factors: int,
    existing_ii: torch.Tensor | None = None,
    existing_jj: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DROID's proximity edges among keyframes ``< t``.

    Candidates are ``(i, j)`` with ``src_lo <= i < t``, ``dst_lo <= j < t`` and ``j < i - radius``
    (older targets outside the forced radius). Every ``i`` in ``[src_lo, t)`` gets the forced
    edges to its ``radius + 1`` predecessors, both directions. Candidates are then taken by
    increasing ``distance`` while it is ``<= thresh``, each pick suppressing its neighbours
    (NMS), each added in both directions, until more than ``max_factors`` edges are listed.

    Args:
        distance: ``f(ii (C,), jj (C,)) -> (C,)`` frame distance (1/8 pixels).
        t: number of keyframes.
        src_lo, dst_lo: lowest source / target index considered.
        radius, nms, thresh, max_factors: see :class:`stvo.vo.config.VOConfig`.
        existing_ii, existing_jj: edges already in the graph (they suppress their neighbours).
    Returns:
        ``ii, jj`` (E,) int64 (may contain edges already present; the graph removes duplicates).
    """
    src_lo, dst_lo = max(src_lo, 0), max(dst_lo, 0)
    ix = torch.arange(src_lo, t)
    jx = torch.arange(dst_lo, t)
    ii, jj = torch.meshgrid(ix, jx, indexing="ij")
    ii, jj = ii.reshape(-1), jj.reshape(-1)
    if ii.numel() > 0:
        d = distance(ii, jj).detach().to("cpu", torch.float64).clone()
        d[~torch.isfinite(d)] = float("inf")
    else:
        d = torch.zeros(0, dtype=torch.float64)
    d[ii - radius < jj] = float("inf")
    d[d > MAX_DISTANCE] = float("inf")
    if existing_ii is not None and existing_ii.numel() > 0:
        _suppress(d, ii, jj, existing_ii.cpu(), existing_jj.cpu(), nms)

    es_i: list[int] = []
    es_j: list[int] = []
    for i in range(src_lo, t):
        for j in range(max(i - radius - 1, 0), i):
            es_i += [i, j]
            es_j += [j, i]
            if j >= dst_lo:
                d[(i - src_lo) * (t - dst_lo) + (j - dst_lo)] = float("inf")

    order = torch.argsort(d)
    for k in order.tolist():
        if not d[k] <= thresh:  # suppressed (inf), too far, or above the threshold
            continue
        if len(es_i) > max_factors:
            break
        i, j = int(ii[k]), int(jj[k])
        es_i += [i, j]
        es_j += [j, i]
        _suppress(d, ii, jj, torch.tensor([i]), torch.tensor([j]), nms)
    return torch.tensor(es_i, dtype=torch.long), torch.tensor(es_j, dtype=torch.long)


class FactorGraph:
    """Active and inactive edges of the keyframe window with their matcher state.

    Args:
        max_factors: maximum number of active edges (DROID 48).
        device: device of the per-edge tensors.
        unique_inactive: an edge made inactive replaces an inactive edge with the same ``(i, j)``
            instead of being appended (see ``VOConfig.unique_inactive``); False is DROID's
            behaviour, where re-added edges accumulate as duplicate inactive measurements.
        readd_inactive: :meth:`filter_new` keeps new edges that exist as inactive edges (DROID);
            False drops them (see ``VOConfig.readd_inactive``).
    """

    def __init__(self, max_factors: int, device: torch.device | str = "cpu", unique_inactive: bool = False,
                 readd_inactive: bool = True):
        self.max_factors = max_factors
        self.device = torch.device(device)
        self.unique_inactive = unique_inactive
        self.readd_inactive = readd_inactive
        self.ii = torch.zeros(0, dtype=torch.long)
        self.jj = torch.zeros(0, dtype=torch.long)
        self.age = torch.zeros(0, dtype=torch.long)
        self.state: EdgeState = {}
        # inactive edges: indices, frozen targets (E, h, w, 2) and weights (E, h, w, 2)
        self.ii_inac = torch.zeros(0, dtype=torch.long)
        self.jj_inac = torch.zeros(0, dtype=torch.long)
        self.target_inac: torch.Tensor | None = None
        self.weight_inac: torch.Tensor | None = None
        # latest targets / weights of the active edges (set by the frontend after each update)
        self.target: torch.Tensor | None = None
        self.weight: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.ii.numel())

    # -- snapshots (rollback on a failed update) ------------------------------------------------
    def snapshot(self) -> dict:
        """A copy of everything (tensors are cloned lazily: they are never modified in place)."""
        return dict(self.__dict__, state=dict(self.state))

    def restore(self, snap: dict) -> None:
        self.__dict__.update(snap)
        self.state = dict(snap["state"])

    # -- edges -----------------------------------------------------------------------------------
    def has_edges(self) -> bool:
        return self.ii.numel() > 0

    def filter_new(self, ii: torch.Tensor, jj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Drop self-loops, duplicates within (ii, jj), edges already active (and, without
        ``readd_inactive``, edges stored as inactive)."""
        ii, jj = ii.reshape(-1).cpu(), jj.reshape(-1).cpu()
        keep = ii != jj
        ii, jj = ii[keep], jj[keep]
        if ii.numel() == 0:
            return ii, jj
        n = int(max(ii.max(), jj.max(), self.ii.max() if self.ii.numel() else 0, self.jj.max() if self.jj.numel() else 0,
                    self.ii_inac.max() if self.ii_inac.numel() else 0,
                    self.jj_inac.max() if self.jj_inac.numel() else 0)) + 1
        key = ii * n + jj
        uniq, first = _unique_first(key)
        ii, jj, key = ii[first], jj[first], key[first]
        if self.ii.numel():
            old = self.ii * n + self.jj
            fresh = ~torch.isin(key, old)
            ii, jj, key = ii[fresh], jj[fresh], key[fresh]
        if not self.readd_inactive and self.ii_inac.numel():
            fresh = ~torch.isin(key, self.ii_inac * n + self.jj_inac)
            ii, jj = ii[fresh], jj[fresh]
        return ii, jj

    def add(self, ii: torch.Tensor, jj: torch.Tensor, state: EdgeState, target0: torch.Tensor,
            remove_oldest: bool = True) -> None:
        """Append edges (already filtered with :meth:`filter_new`) and their matcher state.

        Args:
            ii, jj: (E_new,) new edges.
            state: matcher state of the new edges (tensors with leading dimension E_new).
            target0: (E_new, h, w, 2) initial targets (the current reprojection, as DROID);
                their weights start at zero until the next update.
            remove_oldest: make the oldest active edges inactive first so that at most
                ``max_factors`` edges stay active (DROID ``add_factors(remove=True)``).
        """
        n_new = int(ii.numel())
        if n_new == 0:
            return
        if remove_oldest and len(self) + n_new > self.max_factors and len(self) > 0:
            n_drop = min(len(self), len(self) + n_new - self.max_factors)
            order = torch.argsort(self.age, descending=True, stable=True)
            drop = torch.zeros(len(self), dtype=torch.bool)
            drop[order[:n_drop]] = True
            self.remove(drop, store=True)
        self.ii = torch.cat([self.ii, ii.cpu()])
        self.jj = torch.cat([self.jj, jj.cpu()])
        self.age = torch.cat([self.age, torch.zeros(n_new, dtype=torch.long)])
        if not self.state:
            self.state = dict(state)
        else:
            self.state = {k: torch.cat([self.state[k], state[k]]) for k in self.state}
        w0 = torch.zeros_like(target0)
        self.target = target0 if self.target is None else torch.cat([self.target, target0])
        self.weight = w0 if self.weight is None else torch.cat([self.weight, w0])

    def remove(self, mask: torch.Tensor, store: bool = False) -> None:
        """Remove the active edges where ``mask`` (E,) is True; with ``store`` keep them inactive."""
        mask = mask.cpu().bool()
        if not mask.any():
            return
        if store:
            m = mask.to(self.target.device)
            if self.unique_inactive and self.ii_inac.numel() > 0:
                n = int(max(self.ii.max(), self.jj.max(), self.ii_inac.max(), self.jj_inac.max())) + 1
                stale = torch.isin(self.ii_inac * n + self.jj_inac, self.ii[mask] * n + self.jj[mask])
                self._remove_inactive(stale)
            self.ii_inac = torch.cat([self.ii_inac, self.ii[mask]])
            self.jj_inac = torch.cat([self.jj_inac, self.jj[mask]])
            t, w = self.target[m], self.weight[m]
            self.target_inac = t if self.target_inac is None else torch.cat([self.target_inac, t])
            self.weight_inac = w if self.weight_inac is None else torch.cat([self.weight_inac, w])
        keep = ~mask
        self.ii, self.jj, self.age = self.ii[keep], self.jj[keep], self.age[keep]
        dev_keep = {}
        for k, v in self.state.items():
            kk = keep.to(v.device)
            dev_keep[k] = v[kk]
        self.state = dev_keep
        if self.target is not None:
            kk = keep.to(self.target.device)
            self.target, self.weight = self.target[kk], self.weight[kk]

    def _remove_inactive(self, mask: torch.Tensor) -> None:
        if not mask.any() or self.target_inac is None:
            return
        keep = ~mask
        self.ii_inac, self.jj_inac = self.ii_inac[keep], self.jj_inac[keep]
        kk = keep.to(self.target_inac.device)
        self.target_inac, self.weight_inac = self.target_inac[kk], self.weight_inac[kk]

    def remove_keyframe(self, ix: int) -> None:
        """Delete keyframe slot ``ix``: drop its edges, shift higher indices down by one."""
        self._remove_inactive((self.ii_inac == ix) | (self.jj_inac == ix))
        self.ii_inac = self.ii_inac - (self.ii_inac > ix).long()
        self.jj_inac = self.jj_inac - (self.jj_inac > ix).long()
        self.remove((self.ii == ix) | (self.jj == ix), store=False)
        self.ii = self.ii - (self.ii > ix).long()
        self.jj = self.jj - (self.jj > ix).long()

    def shift(self, n: int) -> None:
        """The ``n`` oldest slots left the window: drop edges touching them, renumber the rest."""
        if n <= 0:
            return
        self.remove((self.ii < n) | (self.jj < n), store=False)
        self._remove_inactive((self.ii_inac < n) | (self.jj_inac < n))
        self.ii, self.jj = self.ii - n, self.jj - n
        self.ii_inac, self.jj_inac = self.ii_inac - n, self.jj_inac - n

    def inactive_in(self, lo: int) -> torch.Tensor:
        """Mask (E_inac,) of inactive edges with both ends ``>= lo``."""
        return (self.ii_inac >= lo) & (self.jj_inac >= lo)


def _unique_first(key: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique values of ``key`` (1-D) and the index of each value's first occurrence (in order)."""
    uniq, inverse = torch.unique(key, return_inverse=True)
    pos = torch.arange(key.numel())
    first = torch.full((uniq.numel(),), key.numel(), dtype=torch.long)
    first = first.scatter_reduce(0, inverse, pos, reduce="amin")
    return uniq, torch.sort(first).values
