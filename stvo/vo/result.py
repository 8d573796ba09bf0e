"""What an odometry returns when the stream ends: :class:`VOResult` (a pose for every frame + the
keyframe set). Shared by the dense and the sparse frontend."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stvo.vo.keyframe_set import KeyframeSet


@dataclass
class VOResult:
    """Output of an odometry's ``finish()`` (either frontend).

    Attributes:
        timestamps: (N,) float64 of every input frame.
        T_wc: (N, 4, 4) float64 camera-to-world poses of every input frame.
        is_keyframe: (N,) bool.
        keyframes: the :class:`KeyframeSet` (final keyframes).
        partial: True when the stream was stopped early (``finish(partial=True)``).
        warnings: messages about rejected frames, fallbacks, ...
        stats: counters and seconds per stage.
    """

    timestamps: np.ndarray
    T_wc: np.ndarray
    is_keyframe: np.ndarray
    keyframes: KeyframeSet
    partial: bool = False
    warnings: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)
