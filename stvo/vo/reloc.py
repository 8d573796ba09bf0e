"""Online relocalization: a lost frame posed against the earlier keyframes, while the VO runs.

When the tracking-quality monitor (:mod:`stvo.vo.quality`) calls a frame ``lost``, the VO's step
into it is not to be trusted. The frame is then looked up among the keyframes tracked so far, with
the pieces of the global optimization (:mod:`stvo.globalopt`), so that both find the same matches:

1. SIFT keypoints with RootSIFT descriptors per keyframe (:func:`stvo.globalopt.features.extract`),
   each with its 3D point from the keyframe's VO depth, in world coordinates (computed once per
   final keyframe; the keyframes still being optimised are read again at every query);
2. VLAD global descriptors over a vocabulary trained on those keyframes' descriptors, searched with
   faiss (:mod:`stvo.globalopt.retrieval`): the ``top_k`` most similar keyframes are candidates;
3. per candidate, mutual ratio-test matches (:func:`stvo.globalopt.features.match`) and PnP RANSAC
   (poselib) of the lost frame against the candidate's 3D points: accepted with at least
   ``min_inliers`` inliers and ``min_inlier_ratio`` of the matches (:class:`GlobalOptConfig`, the
   same bounds as a relocalization of the global stage). The candidate with the most inliers gives
   the frame's camera-to-world pose, in the map's units (the keyframe's depths are).

The frontend then resumes tracking from that pose in the same map (the dense frontend restarts its
keyframe window there: :meth:`stvo.vo.dense.odometry.VisualOdometry.track`). When nothing verifies,
nothing changes: the frame stays lost and the global stage later treats it as a cut.

Example:
    >>> index = KeyframeIndex(GlobalOptConfig())
    >>> index.add(view)                                   # a KeyframeView per keyframe
    >>> hit = index.query(image, K)                       # Relocalization or None
    >>> hit.T_wc                                          # (4, 4) the lost frame's pose
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvo.geom.pinhole import backproject_pixels, transform_points
from stvo.globalopt import sim3
from stvo.globalopt.config import GlobalOptConfig
from stvo.globalopt.features import Features, extract, match
from stvo.globalopt.retrieval import train_vocabulary, vlad
from stvo.globalopt.verify import pnp_ransac


@dataclass
class KeyframeView:
    """What a query needs of one keyframe.

    Attributes:
        frame_index: its index in the tracked stream.
        image: (H, W, 3) uint8 BGR.
        disp: (H, W) inverse depth at the working size (VO units; <= 0: none).
        confidence: (H, W) in [0, 1].
        T_wc: (4, 4) camera-to-world pose.
        intrinsics: (4,) fx fy cx cy at the working size.
    """

    frame_index: int
    image: np.ndarray
    disp: np.ndarray
    confidence: np.ndarray
    T_wc: np.ndarray
    intrinsics: np.ndarray


@dataclass
class _Entry:
    frame_index: int
    feats: Features
    X_w: np.ndarray  # (M, 3) world point of each keypoint (nan where the keyframe has no depth)


@dataclass
class Relocalization:
    """A verified relocalization of one frame.

    Attributes:
        T_wc: (4, 4) the frame's camera-to-world pose (PnP on the keyframe's points).
        keyframe: frame index of the keyframe it was posed against.
        inliers: PnP inliers; matches: putative matches with a 3D point; candidates: keyframes tried.
        uv: (P, 2) the inliers' pixels in the frame; depth: (P,) their depths in its camera (map units).
    """

    T_wc: np.ndarray
    keyframe: int
    inliers: int
    matches: int
    candidates: int
    uv: np.ndarray
    depth: np.ndarray

    def record(self, frame: int, source_frame: int | None = None) -> dict:
        """The ``run.json`` ``online_relocalizations`` entry of frame ``frame``."""
        out = {"frame": int(frame), "keyframe": int(self.keyframe), "inliers": int(self.inliers),
               "matches": int(self.matches), "candidates": int(self.candidates)}
        if source_frame is not None:
            out["source_frame"] = int(source_frame)
        return out


def _features(view: KeyframeView, cfg: GlobalOptConfig) -> _Entry:
    f = extract(view.image, view.disp, view.confidence, cfg.max_features, cfg.min_depth_confidence)
    X = backproject_pixels(f.uv[:, 0], f.uv[:, 1], f.depth, view.intrinsics)
    X_w = transform_points(view.T_wc, X)
    X_w[f.depth <= 0] = np.nan
    return _Entry(view.frame_index, f, X_w)


class KeyframeIndex:
    """The keyframes a lost frame is looked up in (module docstring).

    Final keyframes are added once (:meth:`add`); keyframes whose pose may still change are passed
    to each :meth:`query` (``live``).
    """

    def __init__(self, config: GlobalOptConfig | None = None):
        self.cfg = config or GlobalOptConfig()
        self._final: list[_Entry] = []

    def __len__(self) -> int:
        return len(self._final)

    def add(self, view: KeyframeView) -> None:
        """Index a final keyframe (its features computed now)."""
        self._final.append(_features(view, self.cfg))

    def query(self, image: np.ndarray, intrinsics: np.ndarray, live: list[KeyframeView] = ()) -> Relocalization | None:
        """Pose ``image`` (H, W, 3) uint8 BGR with ``intrinsics`` (4,) against the indexed keyframes
        and the ``live`` ones; None when no candidate verifies."""
        cfg = self.cfg
        entries = self._final + [_features(v, cfg) for v in live]
        if not entries:
            return None
        H, W = image.shape[:2]
        q = extract(image, np.zeros((H, W), np.float32), np.zeros((H, W), np.float32), cfg.max_features)
        if len(q) < cfg.min_inliers:
            return None
        centres = train_vocabulary([e.feats.desc for e in entries] + [q.desc], cfg.vocabulary)
        sims = np.array([vlad(e.feats.desc, centres) for e in entries]) @ vlad(q.desc, centres)
        order = np.argsort(-sims, kind="stable")[:cfg.top_k]
        best = None
        for c in order:
            e = entries[int(c)]
            m = match(e.feats, q, cfg.ratio)
            m = m[np.isfinite(e.X_w[m[:, 0], 0])] if len(m) else m
            if len(m) < cfg.min_inliers:
                continue
            R, t, inl = pnp_ransac(q.uv[m[:, 1]], e.X_w[m[:, 0]], intrinsics, (H, W), cfg)
            T_cw = sim3.make(R, t, 1.0)  # rigid: scale 1
            n = int(inl.sum())
            if n < cfg.min_inliers or n < cfg.min_inlier_ratio * len(m) or (best is not None and n <= best.inliers):
                continue
            X_c = transform_points(T_cw, e.X_w[m[inl, 0]])
            if not np.all(X_c[:, 2] > 0):  # every inlier in front of the camera
                continue
            best = Relocalization(np.linalg.inv(T_cw), e.frame_index, n, len(m), len(order),
                                  q.uv[m[inl, 1]], X_c[:, 2])
        return best
