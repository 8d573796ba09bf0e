"""Feature tracks through a video (KLT) and keyframes chosen by image motion (parallax).

Self-calibration (:mod:`stvo_map.calib.self_calib`) needs correspondences across views with enough
parallax; the tracks come from :mod:`stvo.vo.klt` (frame-to-frame KLT). SIFT matching between frames far apart fails on low-texture, repetitive scenes (TartanAir
P000: COLMAP's SIFT registered 9 of 50 frames), while corners tracked from frame to frame
(Shi-Tomasi corners followed by pyramidal Lucas-Kanade, OpenCV) survive there: the motion between
consecutive frames is small, so the tracker needs no descriptor. Each track keeps one id along
the frames it survives; correspondences between any two frames are the tracks they share.

Keyframes: a frame becomes a keyframe when the median displacement of the tracks it shares with
the previous keyframe reaches :data:`KEYFRAME_PARALLAX` of the image size, or when fewer than
:data:`KEYFRAME_SURVIVAL` of that keyframe's tracks are left (the view changed). A static camera
yields one keyframe.

Example:
    >>> tracks = track_frames(grey_images)               # list of (H, W) uint8
    >>> kf = select_keyframes(tracks, max_keyframes=60)
    >>> ids, xy = tracks.ids[kf[0]], tracks.xy[kf[0]]      # (M,), (M, 2)
"""
from __future__ import annotations

import numpy as np

from stvo.vo.klt import Tracks, track_frames  # noqa: F401  (the tracker lives with the VO, which uses it too)

# Keyframe rule: median track displacement since the previous keyframe, as a fraction of max(W, H)
# (1.5 %: 5 px at 320 px; at that baseline a point at 20x the baseline's distance still moves a few
# pixels between keyframes), or fewer than this share of its tracks survive.
KEYFRAME_PARALLAX = 0.015
KEYFRAME_SURVIVAL = 0.5


def select_keyframes(tracks: Tracks, max_keyframes: int, min_keyframes: int = 0) -> np.ndarray:
    """Frame indices ``(K,)`` chosen by parallax (module docstring), at most ``max_keyframes``.

    More candidates than ``max_keyframes`` are thinned evenly; fewer than ``min_keyframes``
    (a short or slow clip) are replaced by ``min_keyframes`` frames evenly spaced over the clip
    (all frames when it has fewer): the camera moved too little for the rule, and SfM decides
    whether the views still determine a camera.
    """
    n = len(tracks)
    if n == 0:
        return np.zeros(0, np.int64)
    W, H = tracks.image_size
    min_disp = KEYFRAME_PARALLAX * max(W, H)
    kf = [0]
    for k in range(1, n):
        ia, ib = tracks.shared(kf[-1], k)
        n_last = len(tracks.ids[kf[-1]])
        if len(ia) == 0:
            kf.append(k)
            continue
        disp = float(np.median(np.linalg.norm(tracks.xy[kf[-1]][ia] - tracks.xy[k][ib], axis=1)))
        if disp >= min_disp or len(ia) < KEYFRAME_SURVIVAL * n_last:
            kf.append(k)
    kf = np.asarray(kf, np.int64)
    if len(kf) > max_keyframes:
        kf = kf[np.unique(np.round(np.linspace(0, len(kf) - 1, max_keyframes)).astype(np.int64))]
    if len(kf) < min_keyframes:
        kf = np.unique(np.round(np.linspace(0, n - 1, min(n, min_keyframes))).astype(np.int64))
    return kf
