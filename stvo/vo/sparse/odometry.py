"""The sparse frontend (``frontend: sparse``): corner tracks, PnP and a windowed point BA.

The classical keyframe VO (PTAM, Klein & Murray 2007; ORB-SLAM's tracking and local mapping,
Mur-Artal et al. 2015), with KLT tracks instead of descriptors:

1. **Tracks.** Each frame's grey image, normalised in gain and offset (KLT assumes constant
   brightness; an auto-exposure step otherwise loses every track at once), goes through the
   :class:`~stvo.vo.klt.KLTTracker`: Shi-Tomasi corners at the working resolution followed by
   forward-backward-checked pyramidal Lucas-Kanade.
2. **Initialisation.** The first frame is the reference; once the median displacement of the
   tracks it shares with a later frame reaches ``init_parallax``, the essential matrix (RANSAC)
   gives the relative pose, its translation scaled to 1 (the monocular map's unit), and the
   tracks are triangulated. Too few shared tracks restart the attempt at the current frame.
3. **Tracking.** Every later frame is posed by PnP (RANSAC, then Levenberg-Marquardt on the
   inliers) against the mapped tracks it sees, starting from a constant-velocity guess. With
   fewer than ``min_pnp_inliers`` inliers the frame is posed from the essential matrix against
   the last keyframe (rotation and direction; the length of the last step) and becomes a keyframe,
   with a warning.
4. **Keyframes** when the median displacement since the last keyframe exceeds
   ``keyframe_parallax`` or the tracked map points fall below ``keyframe_track_ratio`` of the last
   keyframe's: with ``reobserve``, the window's map points its tracks lost are searched where its
   pose projects them (:mod:`stvo.vo.sparse.reobserve`, search by projection); its unmapped tracks are
   triangulated against the window (and, with ``reobserve``, searched back through the window's
   earlier keyframes), and a point BA (:func:`~stvo.geom.point_ba.point_ba`, Huber, Schur
   complement) refines the newest ``window`` keyframes with the ``n_fixed`` before them held.
5. **When the stream ends**, a BA over the newest ``final_keyframes`` keyframes; every ordinary
   frame keeps its pose relative to the keyframe before it and, where its observations are still
   held (frames within that span), is re-posed by PnP against the final map.

**Relocalization** (``relocalize``): a frame passed to :meth:`SparseOdometry.track` as ``lost`` (the
tracking-quality monitor's verdict, :mod:`stvo.vo.quality`) is looked up among the keyframes so far
(:mod:`stvo.vo.reloc`; each keyframe's depth map from the map points it sees). On a verified match
the current piece of the trajectory ends as the stream would: the final BA over the live keyframes,
which are then archived; the frame is looked up again in that final map and becomes the first
keyframe of a new piece at the relocalized pose, and the PnP inliers become its map points (their
world points, in the map's units) and new tracks (:meth:`~stvo.vo.klt.KLTTracker.add_tracks`), so
the next frames are posed by PnP against them as against any mapped track. The piece's first
window BAs hold its first keyframe and the step to the second, as after the initialisation, and
each is followed by a similarity about that keyframe: until the piece fills a BA window, the one
that gives the seeded points their median depth in it again; from then on (and at its final BA)
the one :func:`~stvo.vo.reloc.fit_piece_scale` fits from its keyframes posed against the map, the
dense frontend's restart scale: under a mostly rotating camera the steps are weakly tied to the
depths, so depths held to 2 % still left steps 1.57 times too long
(:meth:`SparseOdometry._hold_piece_scale`). A lost
frame without a match, or before tracking started, is posed as any other (a cut for the global
optimization). A second loss soon after is relocalized the same way (the new piece's keyframes
are in the index).

Memory is bounded: keyframes older than the final-BA span are archived (pose final), images and
depth maps beyond :data:`KEYFRAME_RAM_BYTES` go to disk, the map keeps only points seen by live
keyframes, ordinary frames keep their observations only within the span, and the search by
projection holds the grey images of the window's keyframes only.

Example:
    >>> vo = SparseOdometry(preset("kitti"), intrinsics=K)
    >>> for frame in open_input("frames/"):
    ...     vo.track(frame)
    >>> res = vo.finish()             # VOResult, as VisualOdometry's
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict, deque
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import cv2
import numpy as np

from stvo.errors import InputError, TrackingError
from stvo.utils.interrupt import stop_requested
from stvo.utils.blas import single_blas_thread
from stvo.geom.pinhole import backproject_pixels, transform_points
from stvo.vo.checks import check_frame, check_intrinsics
from stvo.vo.keyframe_set import KeyframeSet
from stvo.vo.klt import KLTTracker, NoTracks
from stvo.vo.reloc import KeyframeIndex, KeyframeView, Relocalization, fit_piece_scale
from stvo.vo.result import VOResult
from stvo.vo.sparse.point_map import (PointMap, SparseKeyframe, bundle_adjust, keyframe_depth, sorted_observations,
                                      triangulate_newest)
from stvo.vo.sparse.reobserve import extend_backward, reobserve_forward
from stvo.vo.spill import SpillStore

if TYPE_CHECKING:  # only the types
    from stvo.data.frame import Frame
    from stvo.vo.config import VOConfig

# Grey normalisation before tracking: every frame is mapped to mean 128 and this standard deviation
# (grey levels; a typical natural image's contrast), which removes global gain / offset changes
# (TartanAir P000 frame 11: mean grey 196 -> 210 for one frame, which KLT alone does not survive).
NORM_MEAN = 128.0
NORM_STD = 48.0
# Initialisation: an attempt restarts when fewer tracks than this survive from its reference frame,
# or after this many frames (a static camera must not hold observations without bound); the
# two-view map needs at least MIN_INIT_POINTS triangulated points.
MIN_INIT_TRACKS = 30
MAX_INIT_FRAMES = 100
MIN_INIT_POINTS = 30
# ... and at least this parallax in pixels, whatever the resolution: the essential matrix's direction
# error grows as (track noise, ~0.3 px) / parallax; at 2.4 px (1.5 % of a 160-pixel-wide frame)
# a synthetic handheld run drifted 9 degrees in 40 frames from its start (docs/experiments.md).
MIN_INIT_PARALLAX_PX = 8.0
# Essential-matrix RANSAC: inlier threshold (px) and confidence (OpenCV's defaults).
ESSENTIAL_PX = 1.0
RANSAC_CONFIDENCE = 0.999
PNP_RANSAC_ITERATIONS = 100
# Keyframe images / depth maps held in RAM before they go to the spill folder: the newest ones, up
# to this many bytes (16 MiB: ~48 keyframe images at 616x184, ~20 archived keyframes with their
# depth maps at 240x320; 5 % of the frontend's ~300 MB). A short clip hardly writes to the disk
# (writing and reading back its keyframes cost 0.25 s of KITTI 07 stride 2's 6 s, measured), and a
# long video fills the budget within its first keyframes, so memory stays flat (with 64 MiB the
# 2000-frame synthetic run grew 17 % between frames 500 and 2000, measured).
KEYFRAME_RAM_BYTES = 16 * 2 ** 20
# Seeded points still mapped that a relocalized piece's scale is read from (module docstring,
# *Relocalization*; stvo.globalopt.verify's bound for a scale, as the dense frontend's restart).
MIN_SCALE_SAMPLES = 8


def _inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _camera_matrix(K: np.ndarray) -> np.ndarray:
    return np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]])


def normalise_grey(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 BGR -> (H, W) uint8 grey with mean :data:`NORM_MEAN` and std :data:`NORM_STD`."""
    g = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
    g = (g - float(g.mean())) * (NORM_STD / max(float(g.std()), 1.0)) + NORM_MEAN
    return np.clip(g, 0, 255).astype(np.uint8)


def _shared(ids_a, xy_a, ids_b, xy_b):
    """Observations of the tracks two frames share (both ``ids`` sorted): ``(ids, xy_a, xy_b)``."""
    common, ia, ib = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    return common, xy_a[ia], xy_b[ib]


class SparseOdometry:
    """Sparse keyframe VO (module docstring), an :class:`~stvo.vo.protocol.Odometry` like the dense frontend.

    Args:
        config: :class:`~stvo.vo.config.VOConfig` (its ``sparse`` section; ``frontend`` is not read).
        intrinsics: (4,) ``fx fy cx cy`` at the resolution of the frames (or with the first frame).
    """

    def __init__(self, config: VOConfig, intrinsics=None):
        self.cfg = config.validate()
        self.sp = self.cfg.sparse
        cv2.setRNGSeed(int(self.cfg.seed))  # RANSAC draws: reruns give the same trajectory
        self.K = None if intrinsics is None else check_intrinsics(intrinsics)
        self.size: tuple[int, int] | None = None
        self.timestamps: list[float] = []
        self.source_index: list[int] = []
        self.n_frames = 0
        self.messages: list[str] = []
        self.pnp_inliers: dict[int, int] = {}  # frame -> PnP inliers of its pose (stvo.vo.quality's evidence)
        self.seconds = {"tracks": 0.0, "pose": 0.0, "mapping": 0.0, "finalize": 0.0, "relocalize": 0.0}
        self.tracker: KLTTracker | None = None
        self.pmap = PointMap()
        self.keyframes: list[SparseKeyframe] = []  # live keyframes (the final BA's span)
        self.archived: list[tuple[int, np.ndarray]] = []  # (frame index, final T_cw) of older keyframes
        self.kf_store = SpillStore(keep_in_ram=None, prefix="stvo-sparse-kf-", ram_bytes=KEYFRAME_RAM_BYTES)
        self.anchor: dict[int, tuple[int, np.ndarray]] = {}  # frame -> (keyframe frame, T_cw_f T_cw_kf^-1)
        self.recent: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()  # frame -> (ids, xy)
        self.initialized = False
        self._ref: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None  # init reference (frame, ids, xy, grey)
        self._pre: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()  # frames of the init attempt
        self._last: list[np.ndarray] = []  # T_cw of the last two frames (constant-velocity guess)
        self._kf_tracked = 0
        self.n_fallbacks = 0
        self._greys: dict[int, np.ndarray] = {}  # frame -> grey image of the window's keyframes (reobserve)
        self.n_reobserved = 0  # observations added by search by projection: forward / backward
        self.n_extended = 0
        self.n_ba = 0
        self.n_rejected_ba = 0
        self._result: VOResult | None = None
        self._pool: ThreadPoolExecutor | None = None  # the tracker's thread (pipeline)
        self._pending: deque = deque()  # (frame index, image, future of its tracks), oldest first (pipeline)
        # online relocalization (module docstring): the archived keyframes' index (built at the first
        # lost frame), the relocalizations made, and the first keyframe of the current piece of the
        # trajectory (the initialisation's reference, then each relocalized frame)
        self.reloc_index: KeyframeIndex | None = None
        self.relocalizations: list[dict] = []
        self._piece_first: int | None = None
        # a relocalized piece's seeded points: (ids (S,), depth (S,) in its first keyframe, map units),
        # its first keyframe's relocalization, and its later keyframes' poses against the map
        # (frame -> Relocalization or None; each looked up once: _hold_piece_scale)
        self._seed: tuple[np.ndarray, np.ndarray] | None = None
        self._piece_reloc: Relocalization | None = None
        self._piece_hits: dict[int, Relocalization | None] = {}

    # -- bookkeeping -------------------------------------------------------------------------------
    @property
    def n_keyframes(self) -> int:
        return len(self.archived) + len(self.keyframes)

    @property
    def _span(self) -> int:
        """Live keyframes kept: the final BA's span, and at least the window BA's."""
        return max(int(self.sp.final_keyframes), int(self.sp.window) + int(self.sp.n_fixed))

    def _warn(self, msg: str) -> None:
        self.messages.append(msg)

    def _scale_px(self) -> float:
        return float(max(self.size))

    def _init_parallax_px(self) -> float:
        """Median track displacement the two-view initialisation waits for (pixels)."""
        return max(self.sp.init_parallax * self._scale_px(), MIN_INIT_PARALLAX_PX)

    # -- streaming API -----------------------------------------------------------------------------
    def track(self, frame: Frame, lost: bool = False) -> bool:
        """Take one frame (see :meth:`VisualOdometry.track`). With ``pipeline`` (the default) the
        frame is tracked in the tracker's thread while the frame before it is posed and mapped
        here, so the return value is whether that *previous* frame became a keyframe; without, whether this
        one did. Every frame is processed by :meth:`finish` at the latest. ``lost``: the tracking-quality
        monitor calls the frame lost: once tracking has started it is processed at once (the frames
        before it first; the return value is then this frame's) and looked up among the keyframes so
        far (module docstring, *Relocalization*); its record is in :attr:`relocalizations` when
        this returns."""
        if self._result is not None:
            raise RuntimeError("track() called after finish()")
        if frame.intrinsics is not None and self.K is None:
            self.K = check_intrinsics(frame.intrinsics)
        if self.K is None:
            raise InputError("camera intrinsics are unknown: pass intrinsics= (fx, fy, cx, cy)")
        image, self.size = check_frame(frame.image, self.size, self.n_frames)
        timestamp = float(frame.timestamp)
        if not math.isfinite(timestamp):
            raise InputError(f"frame {self.n_frames}: timestamp is not finite")
        if self.timestamps and timestamp < self.timestamps[-1]:
            raise InputError(f"frame {self.n_frames}: timestamp {timestamp} is earlier than the previous one")
        if self.tracker is None:
            self.tracker = KLTTracker(max_corners=self.sp.max_corners, quality=self.sp.corner_quality,
                                      spacing=self.sp.corner_spacing, store=NoTracks())
        k = self.n_frames
        self.n_frames += 1
        self.timestamps.append(timestamp)
        self.source_index.append(int(frame.source_index))
        with single_blas_thread():
            return self._take(k, image, lost)

    def _take(self, k: int, image: np.ndarray, lost: bool = False) -> bool:
        """:meth:`track` after the checks: track frame ``k`` and process it (or, with ``pipeline``, the
        frame before; a ``lost`` frame after the start: the frames before it, then it)."""
        if lost and self.sp.relocalize and (self.initialized or self._pending):
            while self._pending:  # the tracker's thread is idle once they are done
                self._process_oldest()
            return self._process(k, image, self._track_image(image), lost=True)
        if not self.sp.pipeline:
            return self._process(k, image, self._track_image(image))
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="stvo-klt")
        # the tracker's one thread takes the frames in order; this frame's tracks are not needed until
        # the next call, so posing and mapping the previous frame below overlaps with its tracking
        self._pending.append((k, image, self._pool.submit(self._track_image, image)))
        return self._process_oldest() if len(self._pending) >= 2 else False

    def _process_oldest(self) -> bool:
        """Process the oldest frame of the pipeline once its tracks are there (a Ctrl-C while
        waiting leaves it queued for :meth:`finish`)."""
        k, image, future = self._pending[0]
        tracks = future.result()
        self._pending.popleft()
        return self._process(k, image, tracks)

    def _track_image(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """KLT into the next frame (the tracker's thread with ``pipeline``): its sorted ``(ids, xy)``
        and the grey image they were tracked in (the search by projection aligns in it)."""
        t = time.perf_counter()
        grey = normalise_grey(image)
        ids, xy = sorted_observations(*self.tracker.push(grey))
        self.seconds["tracks"] += time.perf_counter() - t
        return ids, xy, grey

    def _flush_pending(self) -> None:
        """Process the frame still in the tracker's thread (pipeline) and stop the thread."""
        while self._pending:
            self._process_oldest()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _process(self, k: int, image: np.ndarray, tracks: tuple[np.ndarray, np.ndarray, np.ndarray],
                 lost: bool = False) -> bool:
        """Pose frame ``k`` from its tracks ``(ids, xy, grey)`` and make it a keyframe when it
        qualifies; True if it did. ``lost``: relocalize it first (:meth:`_relocalize`)."""
        ids, xy, grey = tracks
        if not self.initialized:
            t = time.perf_counter()
            made = self._initialise(k, ids, xy, image, grey)
            self.seconds["mapping"] += time.perf_counter() - t
            return made
        if lost and self.sp.relocalize:
            t = time.perf_counter()
            hit = self._relocalize(image)
            if hit is not None:
                self._restart_at(k, ids, xy, image, grey, hit)
            self.seconds["relocalize"] += time.perf_counter() - t
            if hit is not None:
                return True
        t = time.perf_counter()
        T, n_inliers = self._pnp(ids, xy, self._guess())
        self.pnp_inliers[k] = int(n_inliers)
        fallback = n_inliers < self.sp.min_pnp_inliers
        if fallback:
            T = self._essential_fallback(k, ids, xy, n_inliers)
        self._push_last(T)
        last = self.keyframes[-1]
        _, a, b = _shared(last.ids, last.xy, ids, xy)
        parallax = float(np.median(np.linalg.norm(a - b, axis=1))) if len(a) else math.inf
        self.seconds["pose"] += time.perf_counter() - t
        if not (fallback or parallax > self.sp.keyframe_parallax * self._scale_px()
                or n_inliers < self.sp.keyframe_track_ratio * self._kf_tracked):
            self.anchor[k] = (last.frame_index, T @ _inv(last.T_cw))
            self.recent[k] = (ids, xy)
            return False
        t = time.perf_counter()
        self._add_keyframe(SparseKeyframe(k, T, ids, xy), image, grey)
        self.seconds["mapping"] += time.perf_counter() - t
        return True

    # -- initialisation ----------------------------------------------------------------------------
    def _initialise(self, k: int, ids: np.ndarray, xy: np.ndarray, image: np.ndarray, grey: np.ndarray) -> bool:
        if self._ref is None or k - self._ref[0] > MAX_INIT_FRAMES:
            self._restart_init(k, ids, xy, image, grey)
            return False
        k0, ids0, xy0, grey0 = self._ref
        common, a, b = _shared(ids0, xy0, ids, xy)
        if len(common) < MIN_INIT_TRACKS:
            self._restart_init(k, ids, xy, image, grey)
            return False
        self._pre[k] = (ids, xy)
        self.kf_store.put(("pending", k), {"image": image})  # a keyframe if the attempt succeeds here
        if np.median(np.linalg.norm(a - b, axis=1)) < self._init_parallax_px():
            return False
        Km = _camera_matrix(self.K)
        E, mask = cv2.findEssentialMat(a, b, Km, cv2.RANSAC, RANSAC_CONFIDENCE, ESSENTIAL_PX)
        if E is None or E.shape != (3, 3):
            return False
        n_good, R, t, _ = cv2.recoverPose(E, a, b, Km, mask=mask.copy())
        if n_good < MIN_INIT_POINTS:
            return False
        T1 = np.eye(4)
        T1[:3, :3], T1[:3, 3] = R, t.ravel() / max(float(np.linalg.norm(t)), 1e-12)
        kfs = [SparseKeyframe(k0, np.eye(4), ids0, xy0), SparseKeyframe(k, T1, ids, xy)]
        pmap = PointMap()
        if triangulate_newest(kfs, pmap, self.K, self.sp.min_triangulation_angle, self.sp.outlier_px) < MIN_INIT_POINTS:
            return False
        bundle_adjust(kfs, pmap, self.K, 1, self.sp.final_iterations, self.sp.outlier_px, hold_scale=True)
        if len(pmap) < MIN_INIT_POINTS:
            return False
        self.pmap, self.keyframes, self.initialized = pmap, kfs, True
        self._piece_first = k0
        if self.sp.reobserve:
            self._greys = {k0: grey0, k: grey}
        for kf in kfs:  # their images were held under the pending key
            self.kf_store.put(kf.frame_index, self.kf_store.pop(("pending", kf.frame_index)))
        for j, (ids_j, xy_j) in self._pre.items():  # the frames in between, by PnP against the new map
            if j == k:
                continue
            self.kf_store.pop(("pending", j), None)
            T, _ = self._pnp(ids_j, xy_j, kfs[0].T_cw if j == k0 + 1 else self._last[-1])
            self._push_last(T)
            self.anchor[j] = (k0, T @ _inv(kfs[0].T_cw))
            self.recent[j] = (ids_j, xy_j)
        self._pre.clear()
        self._last = [self._last[-1], kfs[1].T_cw] if self._last else [kfs[1].T_cw]
        self._kf_tracked = int(self.pmap.find(ids)[0].sum())
        if k0 > 0:
            self._warn(f"tracking started at frame {k0}: frames 0-{k0 - 1} take its pose (too few corners were "
                       "tracked far enough before it)")
        return True

    def _restart_init(self, k: int, ids: np.ndarray, xy: np.ndarray, image: np.ndarray, grey: np.ndarray) -> None:
        for j in self._pre:
            self.kf_store.pop(("pending", j), None)
        if self._ref is not None:
            self.kf_store.pop(("pending", self._ref[0]), None)
        self._pre.clear()
        self._ref = (k, ids, xy, grey)
        self.kf_store.put(("pending", k), {"image": image})

    # -- tracking ----------------------------------------------------------------------------------
    def _push_last(self, T: np.ndarray) -> None:
        self._last = (self._last + [T])[-2:]

    def _guess(self) -> np.ndarray:
        """Constant-velocity prediction of the next T_cw from the last two frames."""
        if len(self._last) < 2:
            return self._last[-1].copy()
        a, b = self._last[-1], self._last[-2]
        return (a @ _inv(b)) @ a

    def _pnp(self, ids: np.ndarray, xy: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, int]:
        """PnP RANSAC + LM refinement against the mapped tracks: ``(T_cw, inliers)``; the guess and 0 on failure."""
        has, idx = self.pmap.find(ids)
        if has.sum() < 6:
            return guess, 0
        X, uv = self.pmap.X[idx[has]], xy[has]
        Km = _camera_matrix(self.K)
        rvec = cv2.Rodrigues(guess[:3, :3])[0]
        tvec = guess[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec, inl = cv2.solvePnPRansac(X, uv, Km, None, rvec, tvec, useExtrinsicGuess=True,
                                                 iterationsCount=PNP_RANSAC_ITERATIONS,
                                                 reprojectionError=float(self.sp.pnp_px),
                                                 confidence=RANSAC_CONFIDENCE, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inl is None or len(inl) < 6:
            return guess, 0
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(X[inl], uv[inl], Km, None, rvec, tvec)
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.ravel()
        if not np.isfinite(T).all():
            return guess, 0
        return T, int(len(inl))

    def _essential_fallback(self, k: int, ids: np.ndarray, xy: np.ndarray, n_inliers: int) -> np.ndarray:
        """Pose from the essential matrix against the last keyframe (step length of the last motion);
        the constant-velocity guess when that fails too."""
        self.n_fallbacks += 1
        last = self.keyframes[-1]
        guess = self._guess()
        _, a, b = _shared(last.ids, last.xy, ids, xy)
        how = "constant velocity"
        if len(a) >= MIN_INIT_TRACKS:
            Km = _camera_matrix(self.K)
            E, mask = cv2.findEssentialMat(a, b, Km, cv2.RANSAC, RANSAC_CONFIDENCE, ESSENTIAL_PX)
            if E is not None and E.shape == (3, 3):
                n_good, R, t, _ = cv2.recoverPose(E, a, b, Km, mask=mask.copy())
                if n_good >= MIN_INIT_TRACKS:
                    rel_guess = guess @ _inv(last.T_cw)
                    step = float(np.linalg.norm(rel_guess[:3, 3]))
                    rel = np.eye(4)
                    rel[:3, :3], rel[:3, 3] = R, t.ravel() / max(float(np.linalg.norm(t)), 1e-12) * step
                    guess = rel @ last.T_cw
                    how = "the essential matrix against the last keyframe"
        self._warn(f"frame {k}: only {n_inliers} PnP inliers (< {self.sp.min_pnp_inliers}); posed from {how}")
        return guess

    # -- online relocalization (module docstring) -------------------------------------------------
    def _at_piece_start(self) -> bool:
        """The oldest live keyframe is the first of the current piece (nothing of it archived yet)."""
        return bool(self.keyframes) and self.keyframes[0].frame_index == self._piece_first

    def _hold_piece_scale(self, final: bool = False) -> None:
        """A relocalized piece's scale (module docstring): after a BA whose window starts at the
        piece's first keyframe, the window, its points and its ordinary frames are scaled about that
        keyframe's centre (a similarity: the reprojections do not change). Once the piece fills a
        BA window (``window + n_fixed`` keyframes) or at the ``final`` BA, by the scale
        :func:`~stvo.vo.reloc.fit_piece_scale` fits from those keyframes posed against the map (as the
        dense frontend's over its initialised window; over fewer, the centres' offsets are a few PnP
        errors long: fitted from the third keyframe on, the jump-to-frame-24 piece of the
        relocalization test went from 0.95 to 2.2 times its first pass's scale); before, or with
        fewer than :data:`~stvo.vo.reloc.MIN_SCALE_KEYFRAMES` posed, the one that gives the seeded
        points their median depth there again."""
        if self._seed is None or not self._at_piece_start():
            return
        full = final or len(self.keyframes) >= self.sp.window + self.sp.n_fixed
        s = self._fitted_piece_scale() if full else None
        if s is None:
            s = self._seed_depth_scale()
        if s is None:
            return
        T0 = self.keyframes[0].T_cw
        C0 = _inv(T0)[:3, 3]
        self.pmap.X = C0 + s * (self.pmap.X - C0)

        def scaled(T: np.ndarray) -> np.ndarray:  # the camera centre moved: C -> C0 + s (C - C0)
            out = T.copy()
            out[:3, 3] = -T[:3, :3] @ (C0 + s * (_inv(T)[:3, 3] - C0))
            return out

        for kf in self.keyframes:
            kf.T_cw = scaled(kf.T_cw)
        self._last = [scaled(T) for T in self._last]
        live = {kf.frame_index for kf in self.keyframes}
        for j, (ref, rel) in self.anchor.items():
            if ref in live:
                rel = rel.copy()
                rel[:3, 3] *= s
                self.anchor[j] = (ref, rel)

    def _seed_depth_scale(self) -> float | None:
        """The scale that gives the seeded points their median depth in the piece's first keyframe
        again; None with fewer than :data:`MIN_SCALE_SAMPLES` of them mapped in front of it."""
        ids, depth = self._seed
        has, idx = self.pmap.find(ids)
        T0 = self.keyframes[0].T_cw
        z = self.pmap.X[idx[has]] @ T0[2, :3] + T0[2, 3]
        d = depth[has]
        ok = z > 0
        if ok.sum() < MIN_SCALE_SAMPLES:
            return None
        return float(np.median(d[ok] / z[ok]))

    def _fitted_piece_scale(self) -> float | None:
        """:func:`~stvo.vo.reloc.fit_piece_scale` over the piece's first ``window + n_fixed`` live
        keyframes (each keyframe after the first looked up among the archived keyframes once: all of
        them are before the piece while its first keyframe is live)."""
        kfs = self.keyframes[:self.sp.window + self.sp.n_fixed]
        if self._piece_reloc is None or len(kfs) < 2:
            return None
        t = time.perf_counter()
        index = self._archived_index()
        for kf in kfs[1:]:
            if kf.frame_index not in self._piece_hits:
                self._piece_hits[kf.frame_index] = index.query(self.kf_store.get(kf.frame_index)["image"], self.K)
        self.seconds["relocalize"] += time.perf_counter() - t
        fit = fit_piece_scale(self._piece_reloc, np.stack([_inv(kf.T_cw) for kf in kfs]),
                              [self._piece_hits[kf.frame_index] for kf in kfs[1:]])
        return None if fit is None else fit.scale

    def _archived_index(self) -> KeyframeIndex:
        """The index of the archived keyframes (built at the first lost frame; each added once, with
        the depth map stored when it was archived)."""
        if self.reloc_index is None:
            self.reloc_index = KeyframeIndex()
        index = self.reloc_index
        for j, T_cw in self.archived[len(index):]:
            a = self.kf_store.get(j)
            index.add(KeyframeView(j, a["image"], a["disps_up"], a["confidence"], _inv(T_cw), self.K))
        return index

    def _relocalize(self, image: np.ndarray) -> Relocalization | None:
        """Look ``image`` up among the archived keyframes (indexed once each, with the depth maps
        stored when they were archived) and the live ones (depth maps from the current map)."""
        index = self._archived_index()
        live = []
        for kf in self.keyframes:
            a = self._with_depth(kf)
            live.append(KeyframeView(kf.frame_index, a["image"], a["disps_up"], a["confidence"], _inv(kf.T_cw), self.K))
        return index.query(image, self.K, live)

    def _restart_at(self, k: int, ids: np.ndarray, xy: np.ndarray, image: np.ndarray, grey: np.ndarray,
                    hit: Relocalization) -> None:
        """Frame ``k`` relocalized: the live keyframes get the final BA and are archived, ``k``
        becomes the first keyframe of a new piece at the relocalized pose, and the relocalization's
        inliers become its map points (their world points, in the map's units) and new tracks from
        ``k`` on (module docstring)."""
        before = {kf.frame_index: kf.T_cw for kf in self.keyframes}
        self._final_ba()
        if hit.keyframe in before:  # the BA moved the keyframe's pose and points: asked again
            again = self._relocalize(image)
            if again is None:  # the first answer, moved with its keyframe
                after = next(kf.T_cw for kf in self.keyframes if kf.frame_index == hit.keyframe)
                again = dataclasses.replace(hit, T_wc=_inv(after) @ before[hit.keyframe] @ hit.T_wc)
            hit = again
        while self.keyframes:
            kf = self.keyframes.pop(0)
            self._store_depth(kf)
            self.archived.append((kf.frame_index, kf.T_cw))
        self.recent.clear()  # the observations of frames before k: their keyframes are final
        X_w = transform_points(hit.T_wc, backproject_pixels(hit.uv[:, 0], hit.uv[:, 1], hit.depth, self.K))
        new = self.tracker.add_tracks(hit.uv)
        self.pmap = PointMap()
        self.pmap.set(new, X_w)
        kf_ids, kf_xy = sorted_observations(np.concatenate([ids, new]), np.concatenate([xy, hit.uv]))
        kf = SparseKeyframe(k, _inv(hit.T_wc), kf_ids, kf_xy)
        self.keyframes = [kf]
        self.kf_store.put(k, {"image": image})
        self._greys = {k: grey} if self.sp.reobserve else {}
        self._last = [kf.T_cw]
        self._kf_tracked = len(new)
        self._piece_first = k
        self._seed = (new, np.asarray(hit.depth, np.float64).copy())
        self._piece_reloc, self._piece_hits = hit, {}
        self.pnp_inliers[k] = int(hit.inliers)
        self.relocalizations.append(hit.record(k, self.source_index[k]))

    # -- mapping -----------------------------------------------------------------------------------
    def _add_keyframe(self, kf: SparseKeyframe, image: np.ndarray, grey: np.ndarray) -> None:
        sp = self.sp
        n_win = sp.window + sp.n_fixed
        if sp.reobserve:  # the map points its tracks lost, searched by projection (stvo.vo.sparse.reobserve)
            self._greys[kf.frame_index] = grey
            found, _ = reobserve_forward(kf, self.keyframes[-(n_win - 1):], self.pmap, self._greys, self.K, self.size,
                                         sp.outlier_px)
            self.n_reobserved += len(found)
        self.keyframes.append(kf)
        self.kf_store.put(kf.frame_index, {"image": image})
        win = self.keyframes[-n_win:]
        before = self.pmap.ids
        triangulate_newest(win, self.pmap, self.K, sp.min_triangulation_angle, sp.outlier_px)
        if sp.reobserve:  # the new points, searched in the window's earlier keyframes
            new = np.setdiff1d(self.pmap.ids, before, assume_unique=True)
            self.n_extended += extend_backward(win, self.pmap, new, self._greys, self.K, self.size, sp.outlier_px)
            for f in [f for f in self._greys if f < win[0].frame_index]:
                del self._greys[f]
        early = self._at_piece_start() and len(self.keyframes) == len(win)  # the window starts at the piece's keyframe 0
        info = bundle_adjust(win, self.pmap, self.K, sp.n_fixed, sp.ba_iterations, sp.outlier_px, sp.ba_rel_tol,
                             hold_scale=early)
        self._count_ba(info, kf.frame_index)
        if early:
            self._hold_piece_scale()
        self._last[-1] = kf.T_cw
        self._kf_tracked = int(self.pmap.find(kf.ids)[0].sum())
        if len(self.keyframes) > self._span:
            self._archive_oldest()

    def _final_ba(self) -> None:
        """The BA over the live keyframes when the stream (or, at a relocalization, the piece) ends."""
        sp = self.sp
        if sp.final_keyframes > 0 and len(self.keyframes) > sp.n_fixed:
            start = self._at_piece_start()
            info = bundle_adjust(self.keyframes, self.pmap, self.K, sp.n_fixed, sp.final_iterations, sp.outlier_px,
                                 hold_scale=start)
            self._count_ba(info, None)
            if start:
                self._hold_piece_scale(final=True)

    def _count_ba(self, info: dict, frame: int | None) -> None:
        self.n_ba += 1
        if info.get("rejected"):
            self.n_rejected_ba += 1
            where = "final BA" if frame is None else f"BA at keyframe {frame}"
            self._warn(f"{where}: rejected (it would have removed {info['removed']} of {info['points']} points); "
                       "poses and points kept")

    def _archive_oldest(self) -> None:
        """The oldest live keyframe's pose becomes final: depth map to the store, its ordinary frames'
        observations and the map points no live keyframe sees are dropped."""
        kf = self.keyframes.pop(0)
        self._store_depth(kf)
        self.archived.append((kf.frame_index, kf.T_cw))
        nxt = self.keyframes[0].frame_index
        for j in [j for j in self.recent if j < nxt]:
            del self.recent[j]
        self.pmap.keep_only(np.concatenate([k.ids for k in self.keyframes]))

    def _with_depth(self, kf: SparseKeyframe) -> dict[str, np.ndarray]:
        """The keyframe's stored arrays (its image) with its depth maps from the current map."""
        return dict(self.kf_store.get(kf.frame_index), **keyframe_depth(kf, self.pmap, self.size))

    def _store_depth(self, kf: SparseKeyframe) -> None:
        self.kf_store.put(kf.frame_index, self._with_depth(kf))

    # -- end of stream -----------------------------------------------------------------------------
    def finish(self, partial: bool = False) -> VOResult:
        """Finish: final BA (skipped when ``partial``: a Ctrl-C saves at once), every frame's pose,
        the keyframe set. Raises :class:`InputError` (no or too few frames) or
        :class:`TrackingError` (the map never initialised)."""
        if self._result is not None:
            return self._result
        if self.n_frames == 0:
            raise InputError("no frames were given")
        with single_blas_thread():
            return self._finish(partial)

    def _finish(self, partial: bool) -> VOResult:
        """:meth:`finish` (one BLAS thread)."""
        self._flush_pending()
        partial = partial or stop_requested()  # a stop while finishing: no final BA, saved at once
        if not self.initialized:
            self.kf_store.close()
            if self.n_frames < self.cfg.warmup and not partial:
                raise InputError(f"only {self.n_frames} frames: the VO needs at least {self.cfg.warmup} frames "
                                 f"(preset warmup) to initialise")
            need = self._init_parallax_px()
            raise TrackingError(
                f"tracking could not start: in {self.n_frames} frames no two shared {MIN_INIT_TRACKS} corner tracks "
                f"that moved {need:.1f} px (median) and gave {MIN_INIT_POINTS} triangulated points; the camera looks "
                "static, rotates only, or the images are blank/featureless")
        t = time.perf_counter()
        sp = self.sp
        if not partial:
            self._final_ba()
        T_cw_kf = dict(self.archived)
        T_cw_kf.update({kf.frame_index: kf.T_cw for kf in self.keyframes})
        first = min(T_cw_kf)
        poses = []
        for k in range(self.n_frames):
            if k in T_cw_kf:
                poses.append(T_cw_kf[k])
            elif k in self.anchor:
                ref, rel = self.anchor[k]
                T = rel @ T_cw_kf[ref]
                if not partial and k in self.recent:
                    T, n = self._pnp(*self.recent[k], T)
                    if n < sp.min_pnp_inliers:
                        T = rel @ T_cw_kf[ref]
                poses.append(T)
            else:  # before tracking started (see the warning of _initialise) or after the last keyframe
                poses.append(T_cw_kf[first] if k < first else poses[-1])
        kf_frames = sorted(T_cw_kf)
        live = {kf.frame_index: kf for kf in self.keyframes}
        # archived keyframes' maps were stored when they left the span; live ones are computed here
        # straight into the output (not written back to the spill folder and read again)
        arrays = [self._with_depth(live[j]) if j in live else self.kf_store.get(j) for j in kf_frames]
        K = np.repeat(self.K[None], len(kf_frames), axis=0)
        keyframes = KeyframeSet(
            timestamps=np.asarray(self.timestamps, np.float64)[kf_frames],
            frame_index=np.asarray(kf_frames, np.int64),
            T_wc=np.stack([_inv(T_cw_kf[j]) for j in kf_frames]),
            intrinsics=K,
            disps=np.stack([a["disps"] for a in arrays]),
            disps_up=np.stack([a["disps_up"] for a in arrays]),
            confidence=np.stack([a["confidence"] for a in arrays]),
            images=np.stack([a["image"] for a in arrays]),
            source_index=np.asarray(self.source_index, np.int64)[kf_frames],
        )
        is_kf = np.zeros(self.n_frames, bool)
        is_kf[kf_frames] = True
        self.seconds["finalize"] += time.perf_counter() - t
        stats = dict(frontend="sparse", frames=self.n_frames, keyframes=len(kf_frames), points=len(self.pmap),
                     pnp_fallbacks=self.n_fallbacks, frontend_updates=self.n_ba,
                     rejected_ba=self.n_rejected_ba, reobserved=self.n_reobserved, extended=self.n_extended,
                     seconds=dict(self.seconds), online_relocalizations=list(self.relocalizations))
        self._result = VOResult(timestamps=np.asarray(self.timestamps, np.float64),
                                T_wc=np.stack([_inv(T) for T in poses]), is_keyframe=is_kf, keyframes=keyframes,
                                partial=partial, warnings=list(self.messages), stats=stats)
        self.kf_store.close()
        self.recent.clear()
        return self._result
