"""The streaming visual odometry: frames in, a pose for every frame and the keyframe set out.

Example:
    >>> vo = VisualOdometry(preset("default"), DISMatcher(), "cpu", intrinsics=K)
    >>> for frame in open_input("video.mp4"):
    ...     vo.track(frame)
    >>> res = vo.finish()             # VOResult: timestamps, T_wc (N, 4, 4), keyframes (KeyframeSet)

Pipeline per frame (DROID-VO): the matcher prepares the frame; the motion filter decides whether
it becomes a keyframe; keyframes enter the window, the first ``warmup`` ones initialise the map,
later ones trigger the frontend's sliding-window BA. Keyframes that leave the window are final:
they are archived (images and full-resolution maps spilled to disk) and the ordinary frames
between two archived keyframes are posed by the trajectory filler. Memory therefore stays bounded
by the window and the spill store's RAM budget, whatever the sequence length.

Tracking loss (``relocalize``): a frame passed to :meth:`VisualOdometry.track` as ``lost`` (the
tracking-quality monitor's verdict, :mod:`stvo.vo.quality`) is looked up among the keyframes so far
(:mod:`stvo.vo.reloc`). On a verified match the window's keyframes are archived as they are (final),
the frame becomes the first keyframe of a new window, the window initialises as at the start of the
stream, and then its poses and depths are moved by the one similarity that puts that first keyframe
at the relocalized pose, with the scale fitted to the map's poses: each of the window's other
keyframes is looked up among the archived keyframes too, and the scale is the least-squares one
of the window's keyframe centres (their offsets from the first, rotated by the relocalized pose)
onto those PnP centres (:func:`stvo.vo.reloc.fit_piece_scale`, shared with the sparse frontend;
with fewer than :data:`~stvo.vo.reloc.MIN_SCALE_KEYFRAMES` posed, the median ratio of the
first keyframe's PnP inliers' depths to the window's; the VO's depth units differ from its pose
units, by a third on the synthetic test): tracking resumes in the same map. The track
refinement, run per piece, then moves each later piece as it moved the keyframe it was posed
against, scaled by how much it changed the scale over the keyframes of that fit
(:meth:`VisualOdometry._refine`: it changes a piece's scale unevenly, +18 % over the part of the
synthetic test's first piece that the second revisits, -2 % over the whole piece). A frame lost again before the restarted window initialised is
looked up the same way (the window's keyframes, not yet in the map's units, take the earlier
relocalized pose and are archived); without a match it starts a new window in its own frame: a
new segment, a cut for the global optimization. Otherwise, without a match the frame is tracked
as any other.

Failure handling: a keyframe update that produces non-finite poses or depths is rolled back and
the frame is treated as an ordinary frame (a warning is recorded); a stream that ends before the
map could be initialised raises :class:`~stvo.errors.TrackingError` (static camera, black or
featureless frames) or :class:`~stvo.errors.InputError` (fewer frames than ``warmup``).
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch

from stvo.errors import InputError, TrackingError
from stvo.utils.interrupt import stop_requested
from stvo.geom import lie
from stvo.geom.projective import FEATURE_DOWNSAMPLE, downsample_intrinsics
from stvo.vo.checks import check_frame, check_intrinsics
from stvo.vo.dense.buffer import ArchivedKeyframe, KeyframeWindow, PendingFrame, PendingFrames
from stvo.vo.dense.filler import Anchor, Bracket, TrajectoryFiller
from stvo.vo.dense.frontend import Frontend
from stvo.vo.dense.motion_filter import MotionFilter
from stvo.vo.keyframe_set import KeyframeSet
from stvo.vo.klt import KLTTracker, SpilledTracks, Tracks
from stvo.vo.matchers.base import Matcher
from stvo.vo.reloc import KeyframeIndex, KeyframeView, Relocalization, fit_piece_scale
from stvo.vo.result import VOResult
from stvo.vo.spill import SpillStore
from stvo.vo.track_refine import refine_trajectory

if TYPE_CHECKING:  # only the types (a Frame: any object with these attributes works)
    from stvo.data.frame import Frame
    from stvo.vo.config import VOConfig

# Extra window slots beyond those the graph can reference (frontend_window + new_edge_span +
# inactive_margin): room for keyframes whose edges have not aged out yet.
_WINDOW_SLACK = 8


def _spread(T_wc: np.ndarray) -> float:
    """RMS distance of the camera centres of ``T_wc`` (n, 4, 4) from their mean (0 for none)."""
    if len(T_wc) == 0:
        return 0.0
    c = T_wc[:, :3, 3]
    return float(np.sqrt(((c - c.mean(0)) ** 2).sum(1).mean()))


def _poses_cw_to_T_wc(poses_cw: torch.Tensor) -> np.ndarray:
    """(N, 7) world-to-camera storage -> (N, 4, 4) float64 camera-to-world matrices."""
    return lie.to_matrix(lie.inv(poses_cw.double())).cpu().numpy()


# Archived keyframes' large arrays kept in RAM: none. They are only read when the output is built,
# so each goes to the spill folder at once; otherwise RAM grows by ~0.8 MB per keyframe (240x320)
# until spill_after keyframes are archived (measured: +17 MB between frames 500 and 2000).
ARCHIVE_KEEP_IN_RAM = 0
# Depth ratios needed for the scale of a restarted window (stvo.globalopt.verify's bound for a scale).
MIN_SCALE_SAMPLES = 8


class VisualOdometry:
    """DROID-VO-style monocular visual odometry with a pluggable matcher.

    Args:
        config: :class:`~stvo.vo.config.VOConfig` (see :func:`~stvo.vo.config.preset`).
        matcher: correspondence source (:class:`~stvo.vo.matchers.dis.DISMatcher` or the STVO
            network matcher).
        device: torch device (``"cpu"``, ``"cuda"``...).
        intrinsics: (4,) ``fx fy cx cy`` at the resolution of the images passed to :meth:`track`
            (may instead be given with the first :meth:`track` call).
    """

    def __init__(self, config: VOConfig, matcher: Matcher, device: torch.device | str = "cpu",
                 intrinsics=None):
        self.cfg = config.validate()
        self.matcher = matcher
        self.device = torch.device(device)
        torch.manual_seed(self.cfg.seed)
        self.K = None if intrinsics is None else self._check_K(intrinsics)
        self.size: tuple[int, int] | None = None  # (H, W)
        # per input frame
        self.timestamps: list[float] = []
        self.source_index: list[int] = []  # raw input frame number (Frame.source_index)
        self.poses_cw: dict[int, np.ndarray] = {}  # frame index -> (7,) final world-to-camera pose
        self.kf_flag: set[int] = set()
        self.n_frames = 0
        self.n_rejected = 0
        self.messages: list[str] = []
        self.seconds = {"prepare": 0.0, "motion_filter": 0.0, "frontend": 0.0, "filler": 0.0, "finalize": 0.0,
                        "tracks": 0.0, "refine": 0.0, "relocalize": 0.0}
        # online relocalization (module docstring): the archived keyframes' index (built at the first
        # lost frame), the relocalizations made, and the one whose window has not initialised yet
        self.reloc_index: KeyframeIndex | None = None
        self.relocalizations: list[dict] = []
        self._restart: Relocalization | None = None
        # relocalized frame -> (first, last) frame of the map's keyframes its window's scale was fitted
        # to and its own last keyframe in that fit (_restart_scale; read by the track refinement)
        self._scale_fits: dict[int, tuple[int, int, int]] = {}
        self._result: VOResult | None = None
        # created with the first frame
        self.window: KeyframeWindow | None = None
        self.frontend: Frontend | None = None
        self.filler: TrajectoryFiller | None = None
        self.motion_filter = MotionFilter(matcher, self.cfg.filter_thresh)
        self.pending = PendingFrames(self.cfg.spill_after)  # ordinary frames
        # removed keyframes' last window poses (frame index -> Anchor), a pose each until filled
        self.anchors: dict[int, Anchor] = {}
        # archived keyframe arrays (image, upsampled depth, confidence): read only by finish()
        self.kf_store = SpillStore(ARCHIVE_KEEP_IN_RAM, prefix="stvo-keyframes-")
        self.archive: list[ArchivedKeyframe] = []
        self._last_archived: Bracket | None = None
        self._promotable: set[int] = set()  # pending frames from before initialisation (image kept)
        # corner tracks of every frame for the track refinement (stvo.vo.track_refine)
        rc = self.cfg.refine
        # (observations spilled to disk: bounded RAM on long videos)
        self.tracker = KLTTracker(rc.max_corners, rc.anchor_max_shift, rc.corner_quality, rc.anchor_max_age,
                                  store=SpilledTracks()) if rc.enabled else None

    # -- input checks ----------------------------------------------------------------------------
    @staticmethod
    def _check_K(K) -> np.ndarray:
        return check_intrinsics(K)

    def _check_image(self, image: np.ndarray) -> np.ndarray:
        image, self.size = check_frame(image, self.size, self.n_frames)
        return image

    def _setup(self) -> None:
        H, W = self.size
        f = FEATURE_DOWNSAMPLE
        K8 = torch.as_tensor(downsample_intrinsics(self.K.copy(), f), dtype=torch.float32)
        cfg = self.cfg = self.cfg.for_image_size(H, W)
        self.motion_filter.thresh = float(cfg.filter_thresh)
        capacity = cfg.frontend_window + cfg.new_edge_span + cfg.inactive_margin + _WINDOW_SLACK
        capacity = max(capacity, cfg.warmup + _WINDOW_SLACK)
        self.window = KeyframeWindow(capacity, H // f, W // f, K8, self.device, max_factors=cfg.max_factors,
                                     default_eta=self.matcher.default_eta, unique_inactive=cfg.unique_inactive,
                                     readd_inactive=cfg.readd_inactive)
        self.frontend = Frontend(cfg, self.matcher, self.window)
        self.filler = TrajectoryFiller(cfg, self.matcher, K8.to(self.device))
        self.K8 = K8

    def _warn(self, msg: str) -> None:
        self.messages.append(msg)

    # -- streaming API -----------------------------------------------------------------------------
    @property
    def graph(self):
        """The keyframe window's frame graph (None before the first frame)."""
        return None if self.window is None else self.window.graph

    def track(self, frame: Frame, lost: bool = False) -> bool:
        """Process one frame.

        Args:
            frame: a :class:`~stvo.data.frame.Frame`: ``timestamp`` (seconds; must not decrease),
                ``image`` (H, W, 3) uint8 BGR at the working resolution (H, W multiples of 8),
                ``intrinsics`` (4,) ``fx fy cx cy`` at this resolution (used when the VO was
                created without them) and ``source_index`` (the raw input frame number, kept
                in the keyframe set).
            lost: the tracking-quality monitor calls this frame lost: relocalize it (module docstring).
        Returns:
            True when the frame became a keyframe.
        """
        if self._result is not None:
            raise RuntimeError("track() called after finish()")
        timestamp, image, intrinsics = frame.timestamp, frame.image, frame.intrinsics
        if intrinsics is not None and self.K is None:
            self.K = self._check_K(intrinsics)
        if self.K is None:
            raise InputError("camera intrinsics are unknown: pass intrinsics= (fx, fy, cx, cy)")
        image = self._check_image(image)
        timestamp = float(timestamp)
        if not math.isfinite(timestamp):
            raise InputError(f"frame {self.n_frames}: timestamp is not finite")
        if self.timestamps and timestamp < self.timestamps[-1]:
            raise InputError(f"frame {self.n_frames}: timestamp {timestamp} is earlier than the previous one")
        if self.window is None:
            self._setup()
        idx = self.n_frames
        self.n_frames += 1
        self.timestamps.append(timestamp)
        self.source_index.append(int(frame.source_index))

        if self.tracker is not None:
            t = time.perf_counter()
            self.tracker.push(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
            self.seconds["tracks"] += time.perf_counter() - t

        t = time.perf_counter()
        data = self.matcher.prepare(image, idx)
        self.seconds["prepare"] += time.perf_counter() - t

        restarting = self._restart is not None and not self.frontend.initialized
        if lost and self.cfg.relocalize and (self.frontend.initialized or restarting):
            t = time.perf_counter()
            hit = self._relocalize(image)
            self.seconds["relocalize"] += time.perf_counter() - t
            if hit is not None:
                return self._restart_at(idx, timestamp, data, image, hit)
            if restarting:  # lost again before the restarted window initialised: a new segment
                return self._restart_at(idx, timestamp, data, image, None)

        t = time.perf_counter()
        decision = self.motion_filter.check(data)
        self.seconds["motion_filter"] += time.perf_counter() - t
        if not decision.finite:
            self.n_rejected += 1
            self._warn(f"frame {idx}: the matcher produced a non-finite motion estimate; frame not used as keyframe")
        if not decision.keep:
            self._add_pending(idx, timestamp, data, image)
            return False

        t = time.perf_counter()
        ok = self._add_keyframe(idx, timestamp, data, image)
        self.seconds["frontend"] += time.perf_counter() - t
        return ok

    def _add_pending(self, idx: int, timestamp: float, data: dict, image: np.ndarray | None = None) -> None:
        keep_image = image is not None and not self.frontend.initialized
        if keep_image:
            self._promotable.add(idx)  # may still be promoted to a keyframe (see _promote_pending)
        self.pending.put(PendingFrame(idx, timestamp, self.matcher.pack(data), image if keep_image else None))

    def _add_keyframe(self, idx: int, timestamp: float, data: dict, image: np.ndarray) -> bool:
        w, fe = self.window, self.frontend
        if w.full:
            self._archive(1, force=True)
        snap = fe.snapshot()
        if fe.initialized and w.n > 0:
            # DROID: the new keyframe starts at the last pose and the mean last inverse depth
            w.append(timestamp, idx, data, image, pose=w.poses[w.n - 1].clone(), disp=w.disps[w.n - 1].mean())
        else:
            w.append(timestamp, idx, data, image)
        self.matcher.on_keyframe(data)
        removed = None
        try:
            if not fe.initialized:
                if w.n >= self.cfg.warmup:
                    fe.initialize()
            else:
                removed = fe.add_keyframe()
            ok = w.is_finite()
        except (RuntimeError, torch.linalg.LinAlgError) as e:  # numerical failure inside BA
            self._warn(f"frame {idx}: keyframe update failed ({e}); rolled back")
            ok = False
        if not ok:
            fe.restore(snap)
            self.n_rejected += 1
            self._warn(f"frame {idx}: the update produced NaN/Inf; state rolled back, frame treated as non-keyframe")
            self._add_pending(idx, timestamp, data, image)
            return False
        if self._restart is not None and fe.initialized:
            self._align_restart()
        self.motion_filter.reset(w.data[w.n - 1])
        if removed is not None:
            self._add_pending(removed["frame_index"], removed["timestamp"], removed["data"])
            # its last window-BA pose becomes a pose-only knot of the filler's initialisation
            self.anchors[removed["frame_index"]] = Anchor(
                float(removed["timestamp"]), removed["pose"].detach().clone(), removed["frame_index"])
        if fe.initialized:
            self._archive_old()
        return removed is None or removed["frame_index"] != idx

    def _promote_pending(self, count: int) -> int:
        """Make up to ``count`` ordinary frames keyframes before a late initialisation.

        Project decision for short clips / little motion: the stream ended with fewer than
        ``warmup`` keyframes (but at least ``min_init_keyframes``, so the camera did move); the
        frames farthest (in frame index) from every keyframe are added, which halves the keyframe
        spacing the initialisation must bridge. Returns how many were added.
        """
        w = self.window
        kf = list(w.frame_index)
        cands = sorted(k for k in self._promotable if k in self.pending)
        chosen: list[int] = []
        for _ in range(max(count, 0)):
            if not cands:
                break
            best = max(cands, key=lambda c: (min(abs(c - f) for f in kf + chosen), -c))
            if min(abs(best - f) for f in kf + chosen) < 2:
                break
            chosen.append(best)
            cands.remove(best)
        if not chosen:
            return 0
        entries = [(s_["frame_index"], s_["timestamp"], s_["data"], s_["image"]) for s_ in w.pop_oldest(w.n)]
        for k in chosen:
            e = self.pending.pop(k)
            self._promotable.discard(k)
            self.anchors.pop(k, None)
            entries.append((k, e.timestamp, self.matcher.promote(e.data, e.image, k, self.device), e.image))
        for idx, ts, data, img in sorted(entries, key=lambda x: x[0]):
            w.append(ts, idx, data, img)
        return len(chosen)

    # -- online relocalization (module docstring) -------------------------------------------------
    def _archived_index(self) -> KeyframeIndex:
        """The index of the archived keyframes (built at the first lost frame, each added once)."""
        if self.reloc_index is None:
            self.reloc_index = KeyframeIndex()
        index = self.reloc_index
        for a in self.archive[len(index):]:
            arrays = self.kf_store.get(a.frame_index)
            T_wc = _poses_cw_to_T_wc(torch.from_numpy(a.pose_cw[None]))[0]
            index.add(KeyframeView(a.frame_index, arrays["image"], arrays["disps_up"], arrays["confidence"], T_wc,
                                   self.K))
        return index

    def _relocalize(self, image: np.ndarray) -> Relocalization | None:
        """Look ``image`` up among the archived keyframes (indexed once each) and the window's."""
        index = self._archived_index()
        w = self.window
        live = []
        if w.n and self.frontend.initialized:  # (a restarted window's poses are not the map's before)
            T_wc = _poses_cw_to_T_wc(w.poses[:w.n])
            for k in range(w.n):
                upmask = w.upmask[k]
                up = self.matcher.upsample(w.disps[k][None], None if upmask is None else upmask[None])[0]
                conf = self.matcher.upsample(w.conf[k][None])[0].clamp(0.0, 1.0)
                live.append(KeyframeView(w.frame_index[k], w.images[k], up.float().cpu().numpy(),
                                         conf.float().cpu().numpy(), T_wc[k], self.K))
        return index.query(image, self.K, live)

    def _restart_at(self, idx: int, timestamp: float, data: dict, image: np.ndarray,
                    hit: Relocalization | None) -> bool:
        """Archive the window as it is and start a new one at frame ``idx`` (module docstring); with
        ``hit`` None (lost again while a restarted window initialised, and not relocalized) the new
        window is a new segment in its own frame."""
        if self._restart is not None and not self.frontend.initialized:  # the earlier restart's keyframes
            self._pose_restart_unmoved(f"frame {idx} was lost again")
        self._archive(self.window.n, force=True)
        self.frontend.initialized = self.frontend.estimate_valid = False
        self._promotable = set()
        self._restart = hit
        if hit is None:
            self._warn(f"frame {idx}: lost again while the window restarted at a relocalized frame initialised, "
                       "and not relocalized: a new segment starts here")
        else:
            self.relocalizations.append(hit.record(idx, self.source_index[idx]))
        t = time.perf_counter()
        ok = self._add_keyframe(idx, timestamp, data, image)
        self.seconds["frontend"] += time.perf_counter() - t
        return ok

    def _align_restart(self) -> None:
        """Move the newly initialised window by the similarity that puts its first keyframe at the
        relocalized pose, its depths in the map's units (module docstring)."""
        hit, self._restart = self._restart, None
        w, n = self.window, self.window.n
        T_wc = _poses_cw_to_T_wc(w.poses[:n])
        t = time.perf_counter()
        s = self._restart_scale(hit, T_wc)
        self.seconds["relocalize"] += time.perf_counter() - t
        if s is None:  # too few of its keyframes posed against the map: the first keyframe's depths
            s = self._restart_depth_scale(hit)
        rel = np.einsum("ij,njk->nik", np.linalg.inv(T_wc[0]), T_wc)  # (n, 4, 4) in the first keyframe's frame
        rel[:, :3, 3] *= s
        new = np.einsum("ij,njk->nik", hit.T_wc, rel)
        poses_cw = lie.from_matrix(torch.from_numpy(np.linalg.inv(new)))
        w.poses[:n] = poses_cw.to(dtype=w.poses.dtype, device=w.poses.device)
        w.disps[:n] = w.disps[:n] / s

    def _restart_scale(self, hit: Relocalization, T_wc: np.ndarray) -> float | None:
        """The scale of a newly initialised restarted window from its keyframes posed against the
        archived keyframes (module docstring): with the rotation of its first keyframe's relocalized
        pose, the least-squares scale of the window's keyframe centres (their offsets from the first's,
        ``T_wc`` (n, 4, 4) in the window's units) onto the PnP centres; None with fewer than
        :data:`~stvo.vo.reloc.MIN_SCALE_KEYFRAMES` keyframes posed (:func:`~stvo.vo.reloc.fit_piece_scale`)."""
        index = self._archived_index()
        fit = fit_piece_scale(hit, T_wc, [index.query(self.window.images[k], self.K) for k in range(1, len(T_wc))])
        if fit is None:
            return None
        own = max(self.window.frame_index[k] for k in fit.used)
        self._scale_fits[self.window.frame_index[0]] = (min(fit.map_keyframes), max(fit.map_keyframes), own)
        return fit.scale

    def _restart_depth_scale(self, hit: Relocalization) -> float:
        """The map's units per restarted-window unit from its first keyframe's depths at the PnP
        inliers (the median ratio)."""
        w = self.window
        d8 = w.disps[0].double().cpu().numpy()
        h8, w8 = d8.shape
        f = FEATURE_DOWNSAMPLE  # the K / 8 convention: working pixel x is grid position x / 8
        gx = np.clip(np.rint(hit.uv[:, 0] / f).astype(np.int64), 0, w8 - 1)
        gy = np.clip(np.rint(hit.uv[:, 1] / f).astype(np.int64), 0, h8 - 1)
        d = d8[gy, gx]
        ok = d > 0
        if ok.sum() >= MIN_SCALE_SAMPLES:
            s = float(np.median(hit.depth[ok] * d[ok]))
        else:  # too few depths at the inliers: the window's mean depth against theirs
            s = float(np.median(hit.depth) * d8[d8 > 0].mean()) if (d8 > 0).any() else 1.0
            self._warn(f"frame {w.frame_index[0]}: relocalized with too few depths for the scale; "
                       "the window's mean depth used")
        return s

    def _pose_restart_unmoved(self, why: str = "the stream ended") -> None:
        """The stream ended (``why``) before the restarted window could initialise: its keyframes take
        the relocalized pose and the PnP inliers' median depth (they are a few frames of little motion)."""
        hit, self._restart = self._restart, None
        w, n = self.window, self.window.n
        pose_cw = lie.from_matrix(torch.from_numpy(np.linalg.inv(hit.T_wc)[None]))[0]
        w.poses[:n] = pose_cw.to(dtype=w.poses.dtype, device=w.poses.device)
        w.disps[:n] = float(1.0 / np.median(hit.depth))
        self.frontend.initialized = True
        self._warn(f"{why} {n} keyframes after the relocalization at frame {w.frame_index[0]}: "
                   "they are posed at the relocalized pose")

    # -- archiving and filling -----------------------------------------------------------------
    def _keep_slots(self) -> int:
        c = self.cfg
        return c.frontend_window + c.new_edge_span + c.inactive_margin

    def _archive_old(self) -> None:
        """Archive window slots that no edge can reach any more."""
        n_old = self.window.n - self._keep_slots()
        if n_old <= 0:
            return
        g = self.graph
        lowest = min(int(g.ii.min()), int(g.jj.min())) if g.has_edges() else self.window.n
        self._archive(min(n_old, lowest), force=False)

    def _archive(self, count: int, force: bool) -> None:
        if count <= 0:
            return
        for s in self.window.pop_oldest(count):
            self._finalize_keyframe(s)

    def _finalize_keyframe(self, s: dict) -> None:
        t = time.perf_counter()
        pose = s["pose"]
        disps = s["disps"]
        upmask = s["upmask"]
        up = self.matcher.upsample(disps[None], None if upmask is None else upmask[None])[0]
        conf8 = s["conf"]
        conf_up = self.matcher.upsample(conf8[None])[0].clamp(0.0, 1.0)
        self.archive.append(ArchivedKeyframe(
            timestamp=s["timestamp"], frame_index=s["frame_index"], pose_cw=pose.double().cpu().numpy(),
            disps=disps.float().cpu().numpy(), conf=conf8.float().cpu().numpy()))
        self.kf_store.put(s["frame_index"], {
            "image": s["image"], "disps_up": up.float().cpu().numpy(), "confidence": conf_up.float().cpu().numpy()})
        self.poses_cw[s["frame_index"]] = pose.double().cpu().numpy()
        self.kf_flag.add(s["frame_index"])
        br = Bracket(time=s["timestamp"], pose_cw=pose, disps=disps, data=s["data"], frame_index=s["frame_index"])
        self.seconds["finalize"] += time.perf_counter() - t
        self._fill_between(self._last_archived, br)
        self._last_archived = br

    def _fill_between(self, a: Bracket | None, b: Bracket | None) -> None:
        """Pose the pending frames between archived keyframes ``a`` and ``b`` (b None: all after a)."""
        lo = -1 if a is None else a.frame_index
        hi = math.inf if b is None else b.frame_index
        keys = sorted(k for k in self.pending.keys() if lo < k < hi)
        if not keys:
            return
        t = time.perf_counter()
        if a is None:  # frames before the first keyframe cannot exist (frame 0 is a keyframe); be safe
            a, b = b, None
        entries = [self.pending.pop(k) for k in keys]
        anchors = [self.anchors.pop(k) for k in keys if k in self.anchors]
        times = [e.timestamp for e in entries]
        data = [self.matcher.unpack(e.data, self.device) for e in entries]
        if b is not None and not b.time > a.time:  # equal timestamps: interpolate by frame index
            a = Bracket(float(a.frame_index), a.pose_cw, a.disps, a.data, a.frame_index)
            b = Bracket(float(b.frame_index), b.pose_cw, b.disps, b.data, b.frame_index)
            times = [float(k) for k in keys]
            anchors = [Anchor(float(q.frame_index), q.pose_cw, q.frame_index) for q in anchors]
        poses = self.filler.fill(a, b, times, data, anchors=anchors)
        for k, p in zip(keys, poses):
            self.poses_cw[k] = p.double().cpu().numpy()
        self.seconds["filler"] += time.perf_counter() - t

    # -- output -----------------------------------------------------------------------------------
    @property
    def n_keyframes(self) -> int:
        return len(self.archive) + (self.window.n if self.window is not None else 0)

    def finish(self, partial: bool = False) -> VOResult:
        """Finish: archive every keyframe, pose every remaining frame, build the outputs.

        Args:
            partial: the stream was cut short (e.g. Ctrl-C); recorded in the result.
        Raises:
            InputError: fewer input frames than ``warmup`` (and no partial stop).
            TrackingError: the map could not be initialised (too little motion / texture).
        """
        if self._result is not None:
            return self._result
        cfg = self.cfg
        if self.n_frames == 0:
            raise InputError("no frames were given")
        if self._restart is not None and not self.frontend.initialized and self.window.n < cfg.min_init_keyframes:
            self._pose_restart_unmoved()
        if not self.frontend.initialized:
            if self.n_frames < cfg.warmup and not partial:
                raise InputError(f"only {self.n_frames} frames: the VO needs at least {cfg.warmup} frames "
                                 f"(preset warmup) to initialise")
            if self.window.n < cfg.min_init_keyframes:
                raise TrackingError(
                    f"tracking could not start: only {self.window.n} of {self.n_frames} frames moved enough to "
                    f"become keyframes (need {cfg.min_init_keyframes}, ideally warmup={cfg.warmup}); the camera "
                    "looks static or the images are blank/featureless")
            n_kf = self.window.n
            added = self._promote_pending(cfg.warmup - n_kf)
            self._warn(f"the stream ended after {n_kf} keyframes (< warmup={cfg.warmup}): initialised with "
                       f"them and {added} more frames spread between them")
            t = time.perf_counter()
            self.frontend.initialize()
            self.seconds["frontend"] += time.perf_counter() - t
            if not self.window.is_finite():
                raise TrackingError("tracking could not start: the initial optimisation diverged (NaN/Inf)")
            if self._restart is not None:
                self._align_restart()
        t = time.perf_counter()
        self.frontend.final_ba(cfg.final_ba_updates)
        self.seconds["frontend"] += time.perf_counter() - t
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            self._archive(self.window.n, force=True)
            self._fill_between(self._last_archived, None)
        for wmsg in caught:
            self._warn(str(wmsg.message))
        result = self._build(partial)
        if self.filler.n_interpolated:  # stopped while filling: those frames are not refined
            result.partial = True
            self._warn(f"{self.filler.n_interpolated} frames posed by interpolation between their keyframes "
                       "only (the stream was cut short while they were filled)")
            result.warnings = list(self.messages)
        if self.tracker is not None and (partial or stop_requested()):  # cut short (Ctrl-C): save what there is, at once
            result.partial = True  # a stop while finishing: the refinement is the part left out
            self._warn("track refinement skipped: the stream was cut short")
            result.warnings = list(self.messages)
            self.tracker.tracks.close()
            self.tracker = None
        if self.tracker is not None:
            t = time.perf_counter()
            tracks = self.tracker.tracks.load()
            self.tracker.tracks.close()
            T_wc, kf, info = self._refine(result.T_wc, tracks, result.keyframes)
            self.seconds["refine"] += time.perf_counter() - t
            result.T_wc, result.keyframes = T_wc, kf
            result.stats["refine"] = info
            result.stats["seconds"] = dict(self.seconds)
            if "warning" in info:
                self._warn(info["warning"])
                result.warnings = list(self.messages)
            self.tracker = None  # the tracks are no longer needed
        self._result = result
        self.pending.close()
        self.kf_store.close()
        return self._result

    def _refine(self, T_wc: np.ndarray, tracks: Tracks, kf: KeyframeSet) -> tuple[np.ndarray, KeyframeSet, dict]:
        """The track refinement (:func:`~stvo.vo.track_refine.refine_trajectory`); after online
        relocalizations, of each piece between them on its own (no corner track crosses a lost frame,
        and the refinement's windows and motion priors would tie a piece to the frames just before
        it rather than to the keyframe it was posed against), each later piece then moved as the
        refinement moved that keyframe, so that the relocalization's relative pose holds, and scaled
        about it as the refinement changed the scale where the piece's scale was fitted
        (:meth:`_refined_scale`)."""
        rc = self.cfg.refine
        if not self.relocalizations:
            return refine_trajectory(T_wc, tracks, self.K, kf, rc)
        N = len(T_wc)
        starts = [r["frame"] for r in self.relocalizations]
        bounds = [0] + starts + [N]
        T_out, infos = T_wc.copy(), []
        kf_T, kf_disps, kf_up = kf.T_wc.copy(), kf.disps.copy(), kf.disps_up.copy()
        fidx = kf.frame_index.astype(np.int64)
        for a, b in zip(bounds[:-1], bounds[1:]):
            sel = np.nonzero((fidx >= a) & (fidx < b))[0]
            sub = kf.select(sel)
            sub = dataclasses.replace(sub, frame_index=sub.frame_index - a)
            piece = Tracks(ids=tracks.ids[a:b], xy=tracks.xy[a:b], image_size=tracks.image_size)
            T_p, kf_p, info_p = refine_trajectory(T_wc[a:b], piece, self.K, sub, rc)
            T_out[a:b] = T_p
            kf_T[sel], kf_disps[sel], kf_up[sel] = kf_p.T_wc, kf_p.disps, kf_p.disps_up
            infos.append(info_p | {"first_frame": a})
        for r, a, b in zip(self.relocalizations, starts, bounds[2:]):  # in order: the keyframe's piece is final
            m = int(r["keyframe"])
            c_m = T_wc[m][:3, 3]
            sel = (fidx >= a) & (fidx < b)
            p = int(np.searchsorted(bounds, m, side="right")) - 1  # the keyframe's piece: frames bounds[p] ..
            k = self._refined_scale(T_wc, T_out, a, (bounds[p], bounds[p + 1] - 1))  # the refinement's scale change
            T_out[a:b, :3, 3] = c_m + k * (T_out[a:b, :3, 3] - c_m)
            kf_T[sel, :3, 3] = c_m + k * (kf_T[sel, :3, 3] - c_m)
            kf_disps[sel], kf_up[sel] = kf_disps[sel] / k, kf_up[sel] / k
            C = T_out[m] @ np.linalg.inv(T_wc[m])
            T_out[a:b] = np.einsum("ij,njk->nik", C, T_out[a:b])
            kf_T[sel] = np.einsum("ij,njk->nik", C, kf_T[sel])
        info = {"applied": any(i.get("applied") for i in infos), "frames": N, "pieces": infos}
        warn = [i["warning"] for i in infos if "warning" in i]
        if warn:
            info["warning"] = "; ".join(f"frames from {i['first_frame']}: {i['warning']}" for i in infos if "warning" in i)
        kf_out = dataclasses.replace(kf, T_wc=kf_T, disps=kf_disps, disps_up=kf_up)
        return T_out, kf_out, info

    def _refined_scale(self, T_wc: np.ndarray, T_out: np.ndarray, a: int, piece: tuple[int, int]) -> float:
        """How to scale the piece relocalized at frame ``a`` after the per-piece track refinement
        (``T_wc`` before, ``T_out`` after, each (N, 4, 4); the pieces before it final): the restart
        fitted its scale to the map's keyframes in frames ``lo..hi`` (within ``piece``, the first and
        last frame of the keyframe's piece) with its own frames ``a..own`` (:meth:`_restart_scale`);
        the refinement changed the scale there by the ratio of their positions' spreads after /
        before, so the piece is scaled by the map part's change over its own. 1 when the fit had no
        span (the depth scale)."""
        fit = self._scale_fits.get(a)
        if fit is None:
            return 1.0
        lo, hi, own = fit
        lo, hi = max(lo, piece[0]), min(hi, piece[1])
        before, after = _spread(T_wc[lo:hi + 1]), _spread(T_out[lo:hi + 1])
        own_before, own_after = _spread(T_wc[a:own + 1]), _spread(T_out[a:own + 1])
        if min(before, after, own_before, own_after) <= 0:
            return 1.0
        return (after / before) / (own_after / own_before)

    def _build(self, partial: bool) -> VOResult:
        N = self.n_frames
        missing = [k for k in range(N) if k not in self.poses_cw]
        if missing:  # cannot happen by construction; never write an incomplete trajectory silently
            raise TrackingError(f"internal error: {len(missing)} frames have no pose (first {missing[:5]})")
        poses = torch.from_numpy(np.stack([self.poses_cw[k] for k in range(N)]))
        T_wc = _poses_cw_to_T_wc(poses)
        ak = self.archive
        arrays = [self.kf_store.get(a.frame_index) for a in ak]
        K = np.repeat(self.K[None], len(ak), axis=0)
        kf = KeyframeSet(
            timestamps=np.array([a.timestamp for a in ak]),
            frame_index=np.array([a.frame_index for a in ak]),
            T_wc=_poses_cw_to_T_wc(torch.from_numpy(np.stack([a.pose_cw for a in ak]))),
            intrinsics=K,
            disps=np.stack([a.disps for a in ak]),
            disps_up=np.stack([d["disps_up"] for d in arrays]),
            confidence=np.stack([d["confidence"] for d in arrays]),
            images=np.stack([d["image"] for d in arrays]),
            source_index=np.asarray(self.source_index, dtype=np.int64)[[a.frame_index for a in ak]],
        )
        is_kf = np.zeros(N, dtype=bool)
        is_kf[list(self.kf_flag)] = True
        stats = dict(frames=N, keyframes=len(ak), rejected_frames=self.n_rejected,
                     filler_fallbacks=self.filler.n_fallback, seconds=dict(self.seconds),
                     frontend_updates=self.frontend.n_updates,
                     mean_ba_edges=self.frontend.n_ba_edges / max(self.frontend.n_updates, 1),
                     online_relocalizations=list(self.relocalizations))
        return VOResult(timestamps=np.asarray(self.timestamps, dtype=np.float64), T_wc=T_wc, is_keyframe=is_kf,
                        keyframes=kf, partial=partial, warnings=list(self.messages), stats=stats)
