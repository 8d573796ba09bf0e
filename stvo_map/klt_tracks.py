"""Feature tracks through a video (KLT) and keyframes chosen by image motion (parallax).

Self-calibration (:mod:`stvo_map.self_calib`) needs correspondences across views with enough
parallax. SIFT matching between frames far apart fails on low-texture, repetitive scenes (TartanAir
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

from dataclasses import dataclass, field

import numpy as np

# Shi-Tomasi corners (cv2.goodFeaturesToTrack): the number kept per frame and OpenCV's usual quality
# level (0.01 of the strongest corner's response).
MAX_CORNERS = 800
CORNER_QUALITY = 0.01
# Minimum distance between corners, as a fraction of max(W, H): 8 px on a 320-pixel-wide image.
CORNER_SPACING = 1.0 / 40.0
# Pyramidal Lucas-Kanade (cv2.calcOpticalFlowPyrLK): OpenCV's default 21x21 window and 3 pyramid levels
# (on top of the base), 30 iterations or 0.01 px.
LK_WINDOW = 21
LK_LEVELS = 3
LK_ITERATIONS = 30
LK_EPS = 0.01
# Forward-backward check (Kalal et al. 2010): a point tracked forward and back must return within this (px).
MAX_FB_ERROR_PX = 0.5
# Keyframe rule: median track displacement since the previous keyframe, as a fraction of max(W, H)
# (1.5 %: 5 px at 320 px; at that baseline a point at 20x the baseline's distance still moves a few
# pixels between keyframes), or fewer than this share of its tracks survive.
KEYFRAME_PARALLAX = 0.015
KEYFRAME_SURVIVAL = 0.5


@dataclass
class Tracks:
    """Corner tracks through a sequence of frames.

    Attributes:
        ids: per frame, ``(M_k,)`` int64 track ids visible in frame ``k``.
        xy: per frame, ``(M_k, 2)`` float32 pixel positions (OpenCV pixel centres) of those tracks.
        image_size: (W, H).
    """

    ids: list = field(default_factory=list)
    xy: list = field(default_factory=list)
    image_size: tuple[int, int] = (0, 0)

    def __len__(self) -> int:
        return len(self.ids)

    def shared(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(ia (S,), ib (S,))`` into frames ``a`` and ``b`` of the tracks both see."""
        _, ia, ib = np.intersect1d(self.ids[a], self.ids[b], assume_unique=True, return_indices=True)
        return ia, ib


def _lk_params() -> dict:
    import cv2

    return dict(winSize=(LK_WINDOW, LK_WINDOW), maxLevel=LK_LEVELS,
                criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, LK_ITERATIONS, LK_EPS))


def track_frames(images, progress: bool = False) -> Tracks:
    """KLT tracks through ``images`` (list of ``(H, W)`` uint8 grey frames, in time order).

    Each frame: the previous frame's points are tracked forward, checked backward
    (:data:`MAX_FB_ERROR_PX`) and dropped when they fail or leave the image; new corners are added
    away from the surviving ones (:data:`CORNER_SPACING`) up to :data:`MAX_CORNERS`.
    """
    import cv2
    from tqdm import tqdm

    images = list(images)
    if not images:
        return Tracks()
    H, W = images[0].shape[:2]
    spacing = max(2, int(round(CORNER_SPACING * max(W, H))))
    lk = _lk_params()
    out = Tracks(image_size=(W, H))
    ids = np.zeros(0, np.int64)
    pts = np.zeros((0, 2), np.float32)
    next_id = 0
    for k, img in enumerate(tqdm(images, desc="calib: tracking", unit="frame", disable=not progress)):
        if k > 0 and len(pts):
            prev = images[k - 1]
            fwd, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts.reshape(-1, 1, 2), None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, fwd, None, **lk)
            fwd, back = fwd.reshape(-1, 2), back.reshape(-1, 2)
            ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - pts, axis=1) < MAX_FB_ERROR_PX)
            ok &= (fwd[:, 0] >= 0) & (fwd[:, 0] <= W - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= H - 1)
            ids, pts = ids[ok], fwd[ok].astype(np.float32)
        if len(pts) < MAX_CORNERS:
            mask = np.full((H, W), 255, np.uint8)
            for x, y in np.round(pts).astype(int):  # keep new corners away from tracked ones (<= MAX_CORNERS circles)
                cv2.circle(mask, (int(x), int(y)), spacing, 0, -1)
            new = cv2.goodFeaturesToTrack(img, MAX_CORNERS - len(pts), CORNER_QUALITY, spacing, mask=mask)
            if new is not None:
                new = new.reshape(-1, 2).astype(np.float32)
                ids = np.concatenate([ids, np.arange(next_id, next_id + len(new), dtype=np.int64)])
                pts = np.concatenate([pts, new])
                next_id += len(new)
        out.ids.append(ids.copy())
        out.xy.append(pts.copy())
    return out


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
