"""The motion filter's flow measured with DIS, tracked from the last keyframe.

DROID's motion filter measures the mean flow (1/8 pixels) from the last keyframe to a new frame
with one update of its network from the identity. That needs a network whose *first* update is
accurate; the classical DIS flow (Kroeger et al., ECCV 2016) measures the same quantity without
one. The flow is *tracked*: the flow to the previous frame initialises the flow to the next one,
so DIS only has to find one frame's displacement.

Example:
    >>> m = TrackedDISMotion("medium")
    >>> m.measure(ref_gray, 0, new_gray, 1)   # mean |flow| / 8 over the 1/8 grid
"""
from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from stvo.geom.projective import FEATURE_DOWNSAMPLE

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def grid_motion(flow: np.ndarray) -> float:
    """Mean |flow| of a full-resolution flow ``(H, W, 2)`` pooled to the 1/8 grid, in 1/8 pixels."""
    f = FEATURE_DOWNSAMPLE
    pooled = F.avg_pool2d(torch.from_numpy(np.ascontiguousarray(flow)).permute(2, 0, 1)[None], f, f)
    return float(pooled.norm(dim=1).mean()) / f


class TrackedDISMotion:
    """DIS flow from a reference frame to successive frames, each initialised by the last one.

    Args:
        preset: OpenCV DIS preset name (``ultrafast`` | ``fast`` | ``medium``).
    """

    def __init__(self, preset: str = "medium"):
        if preset not in DIS_PRESETS:
            raise ValueError(f"unknown DIS preset {preset!r}; one of {sorted(DIS_PRESETS)}")
        self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[preset])
        self._track: tuple[int, np.ndarray] | None = None  # (reference index, flow to the last frame)
        self.flow_calls = 0

    def measure(self, ref_gray: np.ndarray, ref_index: int, new_gray: np.ndarray, new_index: int) -> float:
        """Mean flow (1/8 pixels) from the reference frame ``ref_index`` to ``new_index``.

        Args:
            ref_gray, new_gray: ``(H, W)`` uint8 grey images of equal size.
        """
        init = self._track[1] if self._track is not None and self._track[0] == ref_index else None
        flow = self._dis.calc(ref_gray, new_gray, None if init is None else np.ascontiguousarray(init))
        self.flow_calls += 1
        self._track = (int(ref_index), flow)
        return grid_motion(flow)
