"""Per-frame tracking quality: ``ok / weak / lost``, and the spans of frames where tracking broke.

An image folder is not a video: consecutive photos may overlap little (a gap of tens of degrees),
and a VO that chains frame to frame integrates whatever it measures there. This monitor watches
every pair of consecutive frames, independently of the frontend, and says where the chain is weak
or broken; the VO's own evidence is added where it has some (the sparse frontend's PnP inliers,
:meth:`TrackingQuality.mark`).

Measure (one pair of consecutive frames, on grey copies at most :attr:`QualityConfig.analysis_side`
pixels on their longer side): Shi-Tomasi corners of the previous frame tracked into the current one
by pyramidal Lucas-Kanade, forward-backward checked (Kalal et al., ICPR 2010), then verified by one
fundamental matrix (RANSAC). The *overlap* is the fraction of the previous frame's corners that
survive both checks: near 1 on video (a few corners leave the view or are occluded per frame), near
0 across a cut or a gap that the frames do not bridge. It watches only: the VO's poses are the same
with or without it.

A second, independent measure is asked before a frame is called lost: LK follows a corner by its
own small window, so a large image motion over little texture (a wall a few decimetres away
passing the camera: lines whose corners slide along themselves) defeats it although the frames
overlap. Then the same corners are followed by dense optical flow (OpenCV's DIS, Kroeger et al.,
ECCV 2016, the ``dis`` matcher's flow: coarse to fine over the whole image, each patch's flow
propagated to its neighbours), checked forward-backward with the same tolerance and verified by
one fundamental matrix as before. The frame's overlap is the better of the two measures: a frame
is lost only when neither the corner tracks nor the dense flow chain it to the previous one (a cut
into another scene defeats both: nothing there is consistent both ways and with one epipolar
geometry). The flow is computed only for frames the corner tracks call lost.

States (thresholds: :class:`QualityConfig`): ``lost`` when fewer than ``min_inliers`` corners or
less than ``lost_overlap`` of them are verified, ``weak`` when less than ``weak_overlap`` are, ``ok``
otherwise. The first frame is ``ok`` (nothing to chain to).

Example:
    >>> q = TrackingQuality()
    >>> for frame in frames:
    ...     q.push(frame.image)                 # (H, W, 3) uint8 BGR
    >>> q.summary()["breaks"]                   # [{"start": 20, "end": 20, "state": "lost", ...}]
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from stvo.vo.klt import CORNER_QUALITY, CORNER_SPACING, MAX_FB_ERROR_PX, track_forward_backward

STATES = ("ok", "weak", "lost")
_RANK = {s: i for i, s in enumerate(STATES)}


@dataclass
class QualityConfig:
    """Thresholds of :class:`TrackingQuality` (module docstring)."""

    # Longer side of the frames the overlap is measured on (never upscaled): 320, the size of the
    # project's smallest benchmark protocol (TUM at 320x240); a corner's survival does not need more.
    analysis_side: int = 320
    # Corners detected per frame (Shi-Tomasi, OpenCV's quality level 0.01 and the KLT module's spacing).
    max_corners: int = 300
    # Fundamental-matrix RANSAC inlier distance (pixels of the analysis frame) and confidence: LK
    # corners are accurate to a few tenths of a pixel (forward-backward checked at 0.5 px).
    ransac_px: float = 1.0
    ransac_confidence: float = 0.999
    # weak: fewer than half of the previous frame's corners verified in this one (the sparse
    # frontend's keyframe rule, keyframe_track_ratio = 0.5, takes a new keyframe at the same loss).
    weak_overlap: float = 0.5
    # lost: fewer than this fraction verified, or fewer than min_inliers corners (the sparse
    # frontend's min_pnp_inliers: below it no pose is trusted).
    lost_overlap: float = 0.15
    min_inliers: int = 15
    # The dense flow asked before a frame is called lost (module docstring): OpenCV DIS preset, the
    # dis matcher's (stvo.vo.config.DISConfig.preset: its most accurate); "" never asks it.
    flow_preset: str = "medium"


class TrackingQuality:
    """Online per-frame quality (module docstring).

    Attributes:
        states: one of :data:`STATES` per frame pushed.
        overlap: ``(N,)`` verified fraction of the previous frame's corners (1.0 for the first frame).
        inliers: ``(N,)`` verified corners.
        reasons: per frame, why it is not ``ok`` ("" when it is).
        relocalized: the VO's online relocalizations of lost frames (:meth:`relocalized_online`).
    """

    def __init__(self, config: QualityConfig | None = None):
        self.cfg = config or QualityConfig()
        self.states: list[str] = []
        self.overlap: list[float] = []
        self.inliers: list[int] = []
        self.reasons: list[str] = []
        self.relocalized: list[dict] = []
        self._prev: np.ndarray | None = None
        self._corners: np.ndarray | None = None
        self._dis = None  # the dense flow, created when first needed

    def _grey(self, image: np.ndarray) -> np.ndarray:
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        H, W = grey.shape[:2]
        s = self.cfg.analysis_side / max(H, W)
        if s < 1.0:
            grey = cv2.resize(grey, (max(1, round(W * s)), max(1, round(H * s))), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(grey)

    def _detect(self, grey: np.ndarray) -> np.ndarray:
        spacing = max(2, int(round(CORNER_SPACING * max(grey.shape))))
        pts = cv2.goodFeaturesToTrack(grey, self.cfg.max_corners, CORNER_QUALITY, spacing)
        return np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2).astype(np.float32)

    def _epipolar(self, a: np.ndarray, b: np.ndarray) -> int:
        """Matches ``a -> b`` (each ``(M, 2)``) consistent with one fundamental matrix (RANSAC)."""
        if len(a) < 8:  # the 8-point minimum of a fundamental matrix
            return 0
        _, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, self.cfg.ransac_px, self.cfg.ransac_confidence)
        return 0 if mask is None else int(mask.sum())

    def _verified(self, grey: np.ndarray) -> int:
        """Corners of the previous frame found again in ``grey``, consistent with one fundamental matrix."""
        p0 = self._corners
        if p0 is None or len(p0) == 0:
            return 0
        fwd, ok = track_forward_backward(self._prev, grey, p0)
        return self._epipolar(p0[ok], fwd[ok])

    def _flow_verified(self, grey: np.ndarray) -> int:
        """The previous frame's corners followed by dense flow into ``grey`` (module docstring):
        forward-backward within :data:`~stvo.vo.klt.MAX_FB_ERROR_PX`, inside the frame, then
        consistent with one fundamental matrix."""
        from stvo.vo.matchers.dis_motion import DIS_PRESETS

        p0 = self._corners
        if p0 is None or len(p0) == 0:
            return 0
        if self._dis is None:
            if self.cfg.flow_preset not in DIS_PRESETS:
                raise ValueError(f"unknown DIS preset {self.cfg.flow_preset!r}; one of {sorted(DIS_PRESETS)}")
            self._dis = cv2.DISOpticalFlow_create(DIS_PRESETS[self.cfg.flow_preset])
        fwd_flow = self._dis.calc(self._prev, grey, None)  # (H, W, 2)
        bwd_flow = self._dis.calc(grey, self._prev, None)
        H, W = grey.shape[:2]
        xi = np.clip(np.rint(p0[:, 0]).astype(np.int64), 0, W - 1)
        yi = np.clip(np.rint(p0[:, 1]).astype(np.int64), 0, H - 1)
        p1 = (p0 + fwd_flow[yi, xi]).astype(np.float32)  # (M, 2)
        back = cv2.remap(bwd_flow, p1[:, :1], p1[:, 1:], cv2.INTER_LINEAR).reshape(-1, 2)
        ok = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
        ok &= np.linalg.norm(p1 + back - p0, axis=1) < MAX_FB_ERROR_PX
        return self._epipolar(p0[ok], p1[ok])

    def _state(self, n: int, overlap: float) -> str:
        cfg = self.cfg
        if n < cfg.min_inliers or overlap < cfg.lost_overlap:
            return "lost"
        return "weak" if overlap < cfg.weak_overlap else "ok"

    def push(self, image: np.ndarray) -> str:
        """Measure the next frame ``(H, W, 3)`` uint8 BGR (or ``(H, W)`` grey); returns its state."""
        grey = self._grey(image)
        if self._prev is None or self._prev.shape != grey.shape:
            state, overlap, n, why = "ok", 1.0, 0, ""
        else:
            n_prev = len(self._corners)
            n = self._verified(grey)
            overlap = n / n_prev if n_prev else 0.0
            state = self._state(n, overlap)
            why = "" if state == "ok" else f"{n} of {n_prev} corners of the previous frame verified"
            if state == "lost" and self.cfg.flow_preset:  # the second measure (module docstring)
                n_flow = self._flow_verified(grey)
                overlap_flow = n_flow / n_prev if n_prev else 0.0
                state_flow = self._state(n_flow, overlap_flow)
                if state_flow != "lost":
                    state, n, overlap = state_flow, n_flow, overlap_flow
                    why = "" if state == "ok" else (f"{n_flow} of {n_prev} corners of the previous frame verified by "
                                                    "dense flow (corner tracks lost)")
        self._prev, self._corners = grey, self._detect(grey)
        self.states.append(state)
        self.overlap.append(float(overlap))
        self.inliers.append(int(n))
        self.reasons.append(why)
        return state

    def mark(self, index: int, state: str, why: str) -> None:
        """Lower frame ``index``'s state to ``state`` (never raises it) with the VO's own evidence ``why``."""
        if state not in _RANK:
            raise ValueError(f"unknown tracking state {state!r}")
        if 0 <= index < len(self.states) and _RANK[state] > _RANK[self.states[index]]:
            self.states[index] = state
            self.reasons[index] = why

    def relocalized_online(self, record: dict) -> None:
        """The VO relocalized lost frame ``record["frame"]`` online (:mod:`stvo.vo.reloc`; ``record``:
        :meth:`stvo.vo.reloc.Relocalization.record`): kept, and its reason says so (it stays lost: its
        step from the previous frame was not measured, its pose is the relocalization's)."""
        k = int(record["frame"])
        self.relocalized.append(dict(record))
        if 0 <= k < len(self.reasons):
            self.reasons[k] += (f"; relocalized online against keyframe {record['keyframe']} "
                                f"({record['inliers']} PnP inliers)")

    def breaks(self, source_index=None) -> list[dict]:
        """Spans of consecutive frames that are not ``ok``: ``start`` / ``end`` (frame indices in the
        tracked stream, inclusive), ``frames``, ``state`` (``lost`` when any frame of it is lost),
        ``why`` (its first frame's reason); with ``source_index`` ((N,) raw input frame numbers)
        also ``source_start`` / ``source_end``."""
        spans, i, n = [], 0, len(self.states)
        while i < n:
            if self.states[i] == "ok":
                i += 1
                continue
            j = i
            while j + 1 < n and self.states[j + 1] != "ok":
                j += 1
            worst = max(self.states[i:j + 1], key=_RANK.get)
            span = {"start": i, "end": j, "frames": j - i + 1, "state": worst, "why": self.reasons[i],
                    "min_overlap": round(min(self.overlap[i:j + 1]), 3)}
            if source_index is not None:
                span.update(source_start=int(source_index[i]), source_end=int(source_index[j]))
            spans.append(span)
            i = j + 1
        return spans

    def summary(self, source_index=None) -> dict:
        """``counts`` per state, ``breaks`` (:meth:`breaks`), ``thresholds``, the per-frame
        ``overlap`` (3 decimals) and ``online_relocalizations`` (:attr:`relocalized`): the ``run.json``
        record."""
        return {
            "counts": {s: self.states.count(s) for s in STATES},
            "breaks": self.breaks(source_index),
            "thresholds": asdict(self.cfg),
            "overlap": [round(v, 3) for v in self.overlap],
            "online_relocalizations": [dict(r) for r in self.relocalized],
        }

