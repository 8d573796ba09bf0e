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

Neither measure proves that its matches are right: beyond their reach (a gap of tens of pixels
over a self-similar texture) LK and the flow lock onto wrong places that pass both checks, moving
coherently (the relocalization test's room, a 21 degree gap: 45 of 283 corners verified, every one
wrong, 12.6 px median motion against 47 px true; the flow's 95 as wrong), and the sparse
frontend's tracks, LK too, give its PnP a confident wrong step there (152 inliers, 14.6 degrees
off). So a frame that comes out ``weak`` is checked by a third measure that has no reach limit:
SIFT matches between the two frames (:func:`stvo.globalopt.features.extract` /
:func:`~stvo.globalopt.features.match`, the relocalization's), verified by their own fundamental
matrix. Each verified corner with verified SIFT matches near it (within ``feature_radius`` of the
analysis frame's longer side) agrees when its motion is within ``feature_motion_tol`` of theirs
(the nearest's); when fewer than half of the corners so checked agree, the corners were false
locks and the frame is ``lost``. With too few SIFT matches or corners near them it stays
``weak`` (the check cannot tell).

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

from stvo.globalopt.config import GlobalOptConfig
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
    # The SIFT check of a weak frame (module docstring); False never asks it. Its SIFT keypoints and
    # ratio test are the relocalization's (GlobalOptConfig.max_features, .ratio).
    feature_check: bool = True
    # SIFT matches near a corner (fraction of the analysis frame's longer side: 64 px at 320; SIFT
    # keeps about a hundred keypoints at 160x120, so a tenth of the side left fewer than min_inliers
    # corners with one near them on the relocalization test) and the motion difference that still
    # agrees (fraction of the longer side: 9.6 px at 320, three times the 3 % parallax of the sparse
    # frontend's keyframe rule; a false lock is off by the part of the motion its tracker could not
    # reach, tens of pixels). Both the SIFT matches verified and the corners checked must number
    # min_inliers at least, else the check cannot tell.
    feature_radius: float = 0.2
    feature_motion_tol: float = 0.03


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

    def _epipolar(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Matches ``a -> b`` (each ``(M, 2)``) consistent with one fundamental matrix (RANSAC): the
        ``(P, 2)`` pairs kept."""
        if len(a) < 8:  # the 8-point minimum of a fundamental matrix
            return a[:0], b[:0]
        _, mask = cv2.findFundamentalMat(a, b, cv2.FM_RANSAC, self.cfg.ransac_px, self.cfg.ransac_confidence)
        if mask is None:
            return a[:0], b[:0]
        keep = mask.ravel().astype(bool)
        return a[keep], b[keep]

    def _verified(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Corners of the previous frame found again in ``grey``, consistent with one fundamental
        matrix: ``(P, 2)`` positions in the previous frame and in ``grey``."""
        p0 = self._corners
        if p0 is None or len(p0) == 0:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        fwd, ok = track_forward_backward(self._prev, grey, p0)
        return self._epipolar(p0[ok], fwd[ok])

    def _flow_verified(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The previous frame's corners followed by dense flow into ``grey`` (module docstring):
        forward-backward within :data:`~stvo.vo.klt.MAX_FB_ERROR_PX`, inside the frame, then
        consistent with one fundamental matrix: ``(P, 2)`` positions in the previous frame and in
        ``grey``."""
        from stvo.vo.matchers.dis_motion import DIS_PRESETS

        p0 = self._corners
        if p0 is None or len(p0) == 0:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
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

    def _false_locks(self, grey: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[int, int] | None:
        """The SIFT check of verified corner matches ``a -> b`` (each ``(P, 2)``, previous frame ->
        ``grey``; module docstring): ``(agreeing, checked)`` corners, or None when it cannot tell."""
        from stvo.globalopt.features import extract, match

        g = GlobalOptConfig()
        none = np.zeros(grey.shape, np.float32)
        fa = extract(self._prev, none, none, g.max_features)
        fb = extract(grey, none, none, g.max_features)
        m = match(fa, fb, g.ratio)
        if len(m) < self.cfg.min_inliers:
            return None
        sa, sb = self._epipolar(fa.uv[m[:, 0]].astype(np.float32), fb.uv[m[:, 1]].astype(np.float32))
        if len(sa) < self.cfg.min_inliers:
            return None
        side = float(max(grey.shape))
        d2 = ((a[:, None, :] - sa[None, :, :]) ** 2).sum(-1)  # (P, S) squared distances in the previous frame
        near = d2.min(1) <= (self.cfg.feature_radius * side) ** 2
        if near.sum() < self.cfg.min_inliers:
            return None
        j = d2.argmin(1)[near]
        diff = np.linalg.norm((b[near] - a[near]) - (sb[j] - sa[j]), axis=1)
        return int((diff <= self.cfg.feature_motion_tol * side).sum()), int(near.sum())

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
            a, b = self._verified(grey)
            n = len(a)
            overlap = n / n_prev if n_prev else 0.0
            state = self._state(n, overlap)
            why = "" if state == "ok" else f"{n} of {n_prev} corners of the previous frame verified"
            if state == "lost" and self.cfg.flow_preset:  # the second measure (module docstring)
                fa, fb = self._flow_verified(grey)
                n_flow = len(fa)
                overlap_flow = n_flow / n_prev if n_prev else 0.0
                state_flow = self._state(n_flow, overlap_flow)
                if state_flow != "lost":
                    state, n, overlap, a, b = state_flow, n_flow, overlap_flow, fa, fb
                    why = "" if state == "ok" else (f"{n_flow} of {n_prev} corners of the previous frame verified by "
                                                    "dense flow (corner tracks lost)")
            if state == "weak" and self.cfg.feature_check:  # the third measure (module docstring)
                check = self._false_locks(grey, a, b)
                if check is not None and 2 * check[0] < check[1]:
                    state = "lost"
                    why += (f"; only {check[0]} of {check[1]} of them move as the SIFT matches near them do "
                            "(false locks)")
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

