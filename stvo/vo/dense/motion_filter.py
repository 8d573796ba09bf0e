"""DROID's motion filter: a frame becomes a keyframe when it moved enough since the last one.

The matcher measures the mean flow (1/8 pixels) from the last keyframe to the new frame (DROID:
one update pass of the network from the identity; DIS: the pooled DIS flow). Frames above
``filter_thresh`` are kept; non-finite measurements are reported as such (never kept).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from stvo.vo.matchers.base import FrameData, Matcher


@dataclass
class FilterDecision:
    """Outcome for one frame."""

    keep: bool  # the frame becomes a keyframe
    motion: float  # mean flow from the last keyframe (1/8 pixels); nan if not measurable
    finite: bool  # False when the matcher produced NaN / Inf


class MotionFilter:
    """Keyframe selection by mean flow (DROID ``MotionFilter``).

    Args:
        matcher: correspondence source providing :meth:`Matcher.motion`.
        thresh: minimum mean flow (1/8 pixels), DROID ``filter_thresh``.
    """

    def __init__(self, matcher: Matcher, thresh: float):
        self.matcher = matcher
        self.thresh = float(thresh)
        self.last: FrameData | None = None  # data of the last keyframe
        self.skipped = 0  # frames since the last keyframe

    def reset(self, data: FrameData) -> None:
        """Make ``data`` the reference keyframe."""
        self.last = data
        self.skipped = 0

    def check(self, data: FrameData) -> FilterDecision:
        """Decide on a new frame (the first frame is always kept)."""
        if self.last is None:
            return FilterDecision(True, math.inf, True)
        m = float(self.matcher.motion(self.last, data))
        if not math.isfinite(m):
            self.skipped += 1
            return FilterDecision(False, m, False)
        keep = m > self.thresh
        if not keep:
            self.skipped += 1
        return FilterDecision(keep, m, True)
