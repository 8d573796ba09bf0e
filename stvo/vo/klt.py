"""Corner tracks through a video (KLT), online: one frame at a time, bounded memory.

Shi-Tomasi corners followed by pyramidal Lucas-Kanade (OpenCV), forward-backward checked (Kalal
et al., "Forward-Backward Error", ICPR 2010). Each track keeps one id along the frames it survives;
correspondences between two frames are the tracks they share. Used by the self-calibration
(:mod:`stvo_map.calib.self_calib`) and by the VO's track refinement (:mod:`stvo.vo.track_refine`).

**Anchored tracking** (``anchor_max_shift``): a track followed frame to frame drifts (each LK step
adds a small error that nothing corrects; on TartanAir P000 with ground-truth poses the median
reprojection error of such tracks is 0.65 px, of anchored ones 0.27 px, measured). With anchoring,
every tracked point is re-aligned in each new frame against its *first* frame's image (the
template), starting from the frame-to-frame estimate (``OPTFLOW_USE_INITIAL_FLOW``, one pyramid
level: the start is already within a pixel or two). A point whose re-aligned position moves more
than ``anchor_max_shift`` pixels from the frame-to-frame one, or that fails to converge, has
changed appearance too much (scale, occlusion): its track ends there and a new track starts at
its frame-to-frame position (with the current frame as its template). The first frames' grey
images are kept only while a live track refers to them. With ``anchor_max_age``, a track whose
template is that many frames old is re-anchored: it keeps its id, and its current (anchored)
position in the current frame becomes its template. That bounds the templates kept to
``anchor_max_age`` grey images (slow handheld video otherwise keeps one per frame for as long as
its corners live: 182 templates after 300 frames, measured), at the cost of one LK alignment
error per re-anchoring instead of none.

**Bounded memory** (``store``): a long run's observations (about 780 per frame, 12.5 KB) would
grow with the video; :class:`SpilledTracks` keeps only the latest :data:`TRACK_CHUNK_FRAMES`
frames in RAM and writes older ones to a temporary folder, read back by :meth:`SpilledTracks.load`.

Example:
    >>> tr = KLTTracker(anchor_max_shift=1.0)
    >>> for grey in greys:                  # (H, W) uint8
    ...     ids, xy = tr.push(grey)
    >>> tracks = tr.tracks                  # Tracks: ids / xy per frame
    >>> log = SpilledTracks()               # the same, in bounded RAM:
    >>> tr = KLTTracker(anchor_max_shift=1.0, anchor_max_age=100, store=log)
    >>> ...; tracks = log.load(); log.close()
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
# Anchored re-alignment starts within a pixel or two of the answer: the base level and one more.
ANCHOR_LK_LEVELS = 1
# SpilledTracks: frames of observations per chunk written to disk (about 1.2 MB at 780 per frame):
# large enough that the files stay few (20 for 2000 frames), small next to the VO's own memory.
TRACK_CHUNK_FRAMES = 100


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

    def append(self, ids: np.ndarray, xy: np.ndarray) -> None:
        """Add the next frame's ``ids (M,)`` and ``xy (M, 2)``."""
        self.ids.append(ids)
        self.xy.append(xy)

    def shared(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(ia (S,), ib (S,))`` into frames ``a`` and ``b`` of the tracks both see."""
        _, ia, ib = np.intersect1d(self.ids[a], self.ids[b], assume_unique=True, return_indices=True)
        return ia, ib


class SpilledTracks:
    """Frame-by-frame track observations in bounded RAM (module docstring, "Bounded memory").

    Takes :meth:`append` like :class:`Tracks`; every :data:`TRACK_CHUNK_FRAMES` frames the chunk is
    written, as one concatenated array per field, to a :class:`~stvo.vo.spill.SpillStore` that
    keeps nothing in RAM. :meth:`load` returns all frames as a :class:`Tracks`.

    Args:
        chunk_frames: frames per chunk kept in RAM before it is written.
    """

    def __init__(self, chunk_frames: int = TRACK_CHUNK_FRAMES):
        from stvo.vo.spill import SpillStore

        self.chunk_frames = max(int(chunk_frames), 1)
        self.image_size: tuple[int, int] = (0, 0)
        self._chunk = Tracks()
        self._store = SpillStore(keep_in_ram=0, prefix="stvo-tracks-")
        self._n_chunks = 0
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, ids: np.ndarray, xy: np.ndarray) -> None:
        """Add the next frame's ``ids (M,)`` and ``xy (M, 2)``."""
        self._chunk.append(ids, xy)
        self._n += 1
        if len(self._chunk) >= self.chunk_frames:
            self._flush()

    def _flush(self) -> None:
        c = self._chunk
        self._store.put(self._n_chunks, {"counts": np.array([len(i) for i in c.ids], np.int64),
                                         "ids": np.concatenate(c.ids).astype(np.int64),
                                         "xy": np.concatenate(c.xy).astype(np.float32).reshape(-1, 2)})
        self._n_chunks += 1
        self._chunk = Tracks()

    def load(self) -> Tracks:
        """All frames so far, in order, as a :class:`Tracks` (in RAM)."""
        out = Tracks(image_size=self.image_size)
        for c in range(self._n_chunks):
            a = self._store.get(c)
            split = np.cumsum(a["counts"])[:-1]
            out.ids.extend(np.split(a["ids"], split))
            out.xy.extend(np.split(a["xy"], split))
        out.ids.extend(self._chunk.ids)
        out.xy.extend(self._chunk.xy)
        return out

    def close(self) -> None:
        """Delete the written chunks."""
        self._store.close()
        self._chunk = Tracks()


class NoTracks:
    """A track store that keeps nothing: for callers that hold the observations they need
    themselves (the sparse frontend keeps its keyframes' and recent frames' observations)."""

    image_size: tuple[int, int] | None = None

    def __len__(self) -> int:
        return 0

    def append(self, ids: np.ndarray, xy: np.ndarray) -> None:
        """Drop one frame's observations."""


def lk_params(levels: int = LK_LEVELS) -> dict:
    """The keyword arguments of ``cv2.calcOpticalFlowPyrLK`` for these tracks (window, pyramid
    levels above the base, stopping criteria)."""
    import cv2

    return dict(winSize=(LK_WINDOW, LK_WINDOW), maxLevel=levels,
                criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, LK_ITERATIONS, LK_EPS))


def track_forward_backward(prev: np.ndarray, grey: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal LK of ``pts`` ``(N, 2)`` float32 from ``prev`` into ``grey`` (both ``(H, W)``
    uint8), checked backwards (Kalal et al., ICPR 2010).

    Returns:
        ``(xy (N, 2), ok (N,) bool)``: the tracked positions in ``grey``; ``ok`` where both
        directions converged, the round trip ends within :data:`MAX_FB_ERROR_PX` of the start and
        the point lies inside ``grey``.
    """
    import cv2

    lk = lk_params()
    fwd, st, _ = cv2.calcOpticalFlowPyrLK(prev, grey, pts.reshape(-1, 1, 2), None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(grey, prev, fwd, None, **lk)
    fwd, back = fwd.reshape(-1, 2), back.reshape(-1, 2)
    H, W = grey.shape[:2]
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(back - pts.reshape(-1, 2), axis=1) < MAX_FB_ERROR_PX)
    ok &= (fwd[:, 0] >= 0) & (fwd[:, 0] <= W - 1) & (fwd[:, 1] >= 0) & (fwd[:, 1] <= H - 1)
    return fwd, ok


class KLTTracker:
    """Online KLT tracker (module docstring).

    Args:
        max_corners: corners kept per frame (new ones are added up to this number).
        anchor_max_shift: ``None``: frame-to-frame tracking only; a number (px): anchored tracking.
        quality: Shi-Tomasi quality level, relative to the frame's strongest corner.
        anchor_max_age: ``None``: a template lives as long as its track; a number of frames:
            tracks are re-anchored when their template is that old (module docstring).
        store: where the observations go (``self.tracks``): a :class:`Tracks` (the default, in
            RAM) or a :class:`SpilledTracks`.
        spacing: minimum distance between corners as a fraction of ``max(W, H)``.
    """

    def __init__(self, max_corners: int = MAX_CORNERS, anchor_max_shift: float | None = None,
                 quality: float = CORNER_QUALITY, anchor_max_age: int | None = None,
                 store: "Tracks | SpilledTracks | NoTracks | None" = None, spacing: float = CORNER_SPACING):
        self.max_corners = int(max_corners)
        self.spacing = float(spacing)
        self.quality = float(quality)
        self.anchor_max_shift = anchor_max_shift
        if anchor_max_age is not None and int(anchor_max_age) < 1:
            raise ValueError(f"anchor_max_age must be at least 1 frame, got {anchor_max_age}")
        self.anchor_max_age = None if anchor_max_age is None else int(anchor_max_age)
        self.tracks = Tracks() if store is None else store
        self._prev: np.ndarray | None = None
        self._ids = np.zeros(0, np.int64)
        self._pts = np.zeros((0, 2), np.float32)
        self._anchor_frame = np.zeros(0, np.int64)  # frame where each live track started
        self._anchor_xy = np.zeros((0, 2), np.float32)  # its position there
        self._templates: dict[int, np.ndarray] = {}  # frame -> grey image, while a live track starts there
        self._next_id = 0
        self._k = 0
        self._spacing = 2
        self._disk: np.ndarray | None = None  # the exclusion circle of _free_mask, (2 r + 1, 2 r + 1)

    def push(self, grey: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Track into the next frame ``grey`` ((H, W) uint8); returns its ``(ids (M,), xy (M, 2))``."""
        grey = np.ascontiguousarray(grey)
        H, W = grey.shape[:2]
        k = self._k
        if k == 0:
            self.tracks.image_size = (W, H)
            self._spacing = max(2, int(round(self.spacing * max(W, H))))
        elif len(self._pts):
            fwd, ok = track_forward_backward(self._prev, grey, self._pts)
            self._keep(ok)
            self._pts = fwd[ok].astype(np.float32)
            if self.anchor_max_shift is not None:
                self._realign(grey, W, H)
                self._reanchor_old(k)
        self._add_corners(grey, k)
        if self.anchor_max_shift is not None:
            self._templates[k] = grey
            live = set(np.unique(self._anchor_frame).tolist())
            for f in [f for f in self._templates if f not in live]:
                del self._templates[f]
        self._prev = grey
        self._k += 1
        ids, xy = self._ids.copy(), self._pts.copy()
        self.tracks.append(ids, xy)
        return ids, xy

    def add_tracks(self, xy: np.ndarray) -> np.ndarray:
        """Start tracks at the pixels ``xy`` (M, 2) of the last frame pushed (points found by other
        means, e.g. the features a relocalization matched); they are followed from the next
        :meth:`push` on like any corner (not added to that frame's stored observations). Returns
        their ids (M,) int64."""
        if self._k == 0:
            raise RuntimeError("add_tracks() before the first push()")
        xy = np.asarray(xy, np.float32).reshape(-1, 2)
        n = len(xy)
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._ids = np.concatenate([self._ids, ids])
        self._pts = np.concatenate([self._pts, xy])
        self._anchor_frame = np.concatenate([self._anchor_frame, np.full(n, self._k - 1, np.int64)])
        self._anchor_xy = np.concatenate([self._anchor_xy, xy])
        if self.anchor_max_shift is not None:  # the last frame is these tracks' template
            self._templates[self._k - 1] = self._prev
        self._next_id += n
        return ids

    def _keep(self, ok: np.ndarray) -> None:
        self._ids = self._ids[ok]
        self._anchor_frame = self._anchor_frame[ok]
        self._anchor_xy = self._anchor_xy[ok]

    def _realign(self, grey: np.ndarray, W: int, H: int) -> None:
        """Anchored tracking: re-align each point against its first frame (module docstring)."""
        import cv2

        lk = lk_params(ANCHOR_LK_LEVELS)
        k = self._k
        refined = self._pts.copy()
        good = np.ones(len(self._pts), bool)
        for f in np.unique(self._anchor_frame):
            if f == k - 1:  # the frame-to-frame step already aligned against this template
                continue
            m = np.nonzero(self._anchor_frame == f)[0]
            start = self._pts[m].reshape(-1, 1, 2).copy()
            out, st, _ = cv2.calcOpticalFlowPyrLK(self._templates[int(f)], grey, self._anchor_xy[m].reshape(-1, 1, 2),
                                                  start, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
            out = out.reshape(-1, 2)
            ok = (st.ravel() == 1) & (np.linalg.norm(out - self._pts[m], axis=1) < self.anchor_max_shift)
            ok &= (out[:, 0] >= 0) & (out[:, 0] <= W - 1) & (out[:, 1] >= 0) & (out[:, 1] <= H - 1)
            refined[m[ok]] = out[ok]
            good[m[~ok]] = False
        self._pts = refined.astype(np.float32)
        # tracks that lost their template restart here: a new id, this frame as the template
        bad = np.nonzero(~good)[0]
        if len(bad):
            self._ids[bad] = np.arange(self._next_id, self._next_id + len(bad), dtype=np.int64)
            self._next_id += len(bad)
            self._anchor_frame[bad] = k
            self._anchor_xy[bad] = self._pts[bad]

    def _reanchor_old(self, k: int) -> None:
        """Tracks whose template is ``anchor_max_age`` frames old take frame ``k`` as their template."""
        if self.anchor_max_age is None:
            return
        old = (k - self._anchor_frame) >= self.anchor_max_age
        self._anchor_frame[old] = k
        self._anchor_xy[old] = self._pts[old]

    def _free_mask(self, H: int, W: int) -> np.ndarray:
        """``(H, W)`` uint8: 255 where a new corner may go, 0 within ``self._spacing`` px of a tracked
        point (the filled circles ``cv2.circle`` draws there, as one dilation of the points' pixels
        by that circle: the same mask, without a call per point)."""
        import cv2

        r = self._spacing
        if self._disk is None or self._disk.shape[0] != 2 * r + 1:
            self._disk = np.zeros((2 * r + 1, 2 * r + 1), np.uint8)
            cv2.circle(self._disk, (r, r), r, 1, -1)
        at = np.zeros((H, W), np.uint8)
        q = np.round(self._pts).astype(np.int64)
        at[np.clip(q[:, 1], 0, H - 1), np.clip(q[:, 0], 0, W - 1)] = 1
        return np.where(cv2.dilate(at, self._disk) > 0, 0, 255).astype(np.uint8)

    def _add_corners(self, grey: np.ndarray, k: int) -> None:
        import cv2

        if len(self._pts) >= self.max_corners:
            return
        H, W = grey.shape[:2]
        mask = self._free_mask(H, W)
        new = cv2.goodFeaturesToTrack(grey, self.max_corners - len(self._pts), self.quality, self._spacing, mask=mask)
        if new is None:
            return
        new = new.reshape(-1, 2).astype(np.float32)
        n = len(new)
        self._ids = np.concatenate([self._ids, np.arange(self._next_id, self._next_id + n, dtype=np.int64)])
        self._pts = np.concatenate([self._pts, new])
        self._anchor_frame = np.concatenate([self._anchor_frame, np.full(n, k, np.int64)])
        self._anchor_xy = np.concatenate([self._anchor_xy, new])
        self._next_id += n


def track_frames(images, progress: bool = False, anchor_max_shift: float | None = None) -> Tracks:
    """KLT tracks through ``images`` (list of ``(H, W)`` uint8 grey frames, in time order).

    Each frame: the previous frame's points are tracked forward, checked backward
    (:data:`MAX_FB_ERROR_PX`) and dropped when they fail or leave the image; new corners are added
    away from the surviving ones (:data:`CORNER_SPACING`) up to :data:`MAX_CORNERS`. With
    ``anchor_max_shift``: anchored tracking (module docstring).
    """
    from tqdm import tqdm

    tr = KLTTracker(anchor_max_shift=anchor_max_shift)
    for img in tqdm(list(images), desc="calib: tracking", unit="frame", disable=not progress):
        tr.push(img)
    return tr.tracks
