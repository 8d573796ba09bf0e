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


# Keyframes of a relocalized piece (its first included) posed against the map that its scale is
# fitted to (fit_piece_scale): three, i.e. two offsets from the first, so that the scale does not
# hang on one PnP step; with fewer, each frontend keeps the scale its first keyframe's depths give.
MIN_SCALE_KEYFRAMES = 3


@dataclass
class ScaleFit:
    """The scale of a relocalized piece fitted to the map (:func:`fit_piece_scale`).

    Attributes:
        scale: map units per piece unit.
        map_keyframes: frame indices of the map's keyframes the fitted keyframes were posed against
            (the first keyframe's included).
        used: positions (into the piece's keyframes) of those fitted, 0 (the first) included.
    """

    scale: float
    map_keyframes: list[int]
    used: list[int]


def fit_piece_scale(first: Relocalization, T_wc: np.ndarray, hits) -> ScaleFit | None:
    """The scale of a piece of trajectory that starts at a relocalized frame, from its later
    keyframes posed against the map.

    A monocular piece's scale is its own: its first keyframe's depths give it to the map's units
    only as well as the depths and the steps agree, and under a mostly rotating camera the steps
    are weakly tied to the depths (the sparse frontend's piece after a jump to circle frame 20 of
    the relocalization test held its seeded depths to 2 % with steps 1.57 times too long). The
    piece's keyframes looked up among the map's keyframes (:meth:`KeyframeIndex.query`) give their
    centres in the map's units. With the rotation that takes the piece's first keyframe to its
    relocalized pose, the scale is the least-squares one of the piece's keyframe centres, as offsets
    from the first's, onto those PnP centres' offsets from the first's relocalized centre:
    ``s = sum(a . b) / sum(b . b)``.

    Args:
        first: the relocalization of the piece's first keyframe.
        T_wc: (n, 4, 4) the piece's keyframes' camera-to-world poses in the piece's units and
            frame, ``T_wc[0]`` the first keyframe's.
        hits: n - 1 entries, the relocalization of keyframe 1..n-1 against the map (None: not posed).

    Returns:
        :class:`ScaleFit`, or None with fewer than :data:`MIN_SCALE_KEYFRAMES` keyframes posed or a
        scale that is not finite and positive.
    """
    T_wc = np.asarray(T_wc, np.float64)
    if len(hits) != len(T_wc) - 1:
        raise ValueError(f"{len(hits)} relocalizations for {len(T_wc)} keyframes (one per keyframe after the first)")
    R = first.T_wc[:3, :3] @ T_wc[0, :3, :3].T  # the piece's world -> the map's world
    pairs = [(k, h) for k, h in enumerate(hits, start=1) if h is not None]
    if len(pairs) + 1 < MIN_SCALE_KEYFRAMES:
        return None
    a = np.stack([h.T_wc[:3, 3] - first.T_wc[:3, 3] for _, h in pairs])  # (m, 3) map offsets
    b = (T_wc[[k for k, _ in pairs], :3, 3] - T_wc[0, :3, 3]) @ R.T  # (m, 3) the piece's, rotated
    s = float((a * b).sum() / max(float((b * b).sum()), 1e-300))
    if not (np.isfinite(s) and s > 0):
        return None
    return ScaleFit(s, [int(first.keyframe)] + [int(h.keyframe) for _, h in pairs], [0] + [k for k, _ in pairs])
