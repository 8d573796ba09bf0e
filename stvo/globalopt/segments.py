"""Segments of a run: where the VO lost track, the trajectory after the cut is a new segment.

A *cut* is a lost frame (:mod:`stvo.vo.quality`): too few of the previous frame's corners found
again, so the VO's step into it is not to be trusted. The keyframes from a cut up to the next one
form a segment; a verified match between two segments (relocalization) links them, and the
segments that links join are one map (components of a union-find over the segments).
"""
from __future__ import annotations

import numpy as np


def cut_frames(tracking: dict | None) -> np.ndarray:
    """The lost frames (tracked-stream indices, sorted) from the VO's tracking record
    (``run.json`` ``tracking_quality``: ``breaks`` spans and per-frame ``overlap``).

    In a ``lost`` span a frame is a cut when its overlap is below the ``lost_overlap`` threshold;
    a span lost for too few corners alone (no frame under the threshold) cuts at its lowest overlap.
    A frame the VO relocalized online (``online_relocalizations``) is not a cut: it was posed in the
    same map by a verified match.
    """
    if not tracking:
        return np.zeros(0, np.int64)
    overlap = np.asarray(tracking.get("overlap") or [], np.float64)
    lost_at = float((tracking.get("thresholds") or {}).get("lost_overlap", 0.0))
    cuts: list[int] = []
    for span in tracking.get("breaks") or []:
        if span.get("state") != "lost":
            continue
        a, b = int(span["start"]), int(span["end"])
        if b >= len(overlap):
            cuts.append(a)
            continue
        seg = overlap[a:b + 1]
        low = np.nonzero(seg < lost_at)[0]
        cuts.extend((a + low).tolist() if len(low) else [a + int(np.argmin(seg))])
    placed = {int(r["frame"]) for r in tracking.get("online_relocalizations") or []}
    return np.array(sorted(set(c for c in cuts if c > 0 and c not in placed)), np.int64)


def segment_of(frame_index: np.ndarray, cuts: np.ndarray) -> np.ndarray:
    """(K,) segment id of each keyframe (tracked-stream ``frame_index``): the number of cuts at or
    before it, renumbered 0.. over the segments that hold keyframes."""
    raw = np.searchsorted(np.asarray(cuts, np.int64), np.asarray(frame_index, np.int64), side="right")
    _, seg = np.unique(raw, return_inverse=True)
    return seg.astype(np.int64)


class UnionFind:
    """Union-find over ``n`` items (path halving)."""

    def __init__(self, n: int):
        self.parent = list(range(n))

    def find(self, a: int) -> int:
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: int, b: int) -> bool:
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[max(ra, rb)] = min(ra, rb)
        return True

    def components(self) -> np.ndarray:
        """(n,) component id of each item, numbered 0.. in order of first appearance."""
        roots = [self.find(a) for a in range(len(self.parent))]
        _, first = np.unique(roots, return_index=True)
        order = {r: n for n, r in enumerate(np.array(roots)[np.sort(first)])}
        return np.array([order[r] for r in roots], np.int64)
