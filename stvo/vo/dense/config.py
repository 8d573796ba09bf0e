"""Configuration of the dense frontend (DROID-VO): :class:`DenseConfig`, the motion filter,
initialisation, keyframe graph, sliding-window BA, trajectory filler and memory bounds.

The values are those of DROID-SLAM's 2022 release (``demo.py`` and ``evaluation_scripts/test_*.py``;
see ``docs/droid_constants.md``). Distances (``filter_thresh``, ``keyframe_thresh``,
``frontend_thresh``) are mean optical flow in pixels of the 1/8 resolution feature grid, as in DROID.
:class:`~stvo.vo.config.VOConfig` extends it (its fields are the top-level keys of a preset).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

from stvo.errors import InputError

_Config = TypeVar("_Config", bound="DenseConfig")  # for_image_size returns the type it is called on


@dataclass
class DenseConfig:
    """The parameters of the dense frontend (DROID-VO frontend + filler)."""

    # --- motion filter (DROID MotionFilter) --------------------------------------------------
    # A frame becomes a keyframe when its mean flow from the last keyframe exceeds this
    # (1/8 pixels). DROID demo.py default 2.4.
    filter_thresh: float = 2.4
    # The three distances (filter_thresh, keyframe_thresh, frontend_thresh) are DROID's values for
    # its working size: demo.py resizes every input to about 384x512 = 196,608 pixels. When > 0,
    # they are scaled by sqrt(H * W / thresh_ref_pixels) for an H x W input, so that they mean the
    # same image-relative motion at any resolution (at 128x96 DROID's 2.4 would be 15 % of the
    # image width). 0: used as given, whatever the size (DROID). Project option.
    thresh_ref_pixels: int = 0
    # --- initialisation (DROID DroidFrontend.__initialize) -----------------------------------
    # Number of keyframes collected before the first joint optimisation. DROID demo.py: 8.
    warmup: int = 8
    # Neighbourhood edges |i - j| <= warmup_radius during initialisation. DROID: 3.
    warmup_radius: int = 3
    # Update iterations before and again after adding proximity edges at init. DROID: 8.
    warmup_iters: int = 8
    # Proximity-edge radius / NMS at initialisation. DROID: rad=2, nms=2.
    warmup_prox_radius: int = 2
    warmup_prox_nms: int = 2
    # If the stream ends before `warmup` keyframes, initialise anyway with at least this many
    # (project decision: short clips still get poses; DROID would output nothing).
    min_init_keyframes: int = 3
    # --- keyframe graph (DROID FactorGraph / DroidFrontend.__update) ---------------------------
    # Remove keyframe t1-2 when its (bidirectional) distance to t1-3 is below this. DROID demo: 4.0.
    keyframe_thresh: float = 4.0
    # Proximity edges are added when the frame distance is below this. DROID demo: 16.0.
    frontend_thresh: float = 16.0
    # Proximity edges reach back this many keyframes. DROID demo: 25.
    frontend_window: int = 25
    # Edges |i - j| <= radius are always added (both directions). DROID demo: 2.
    frontend_radius: int = 2
    # Non-maximum suppression radius on proximity edges. DROID demo: 1.
    frontend_nms: int = 1
    # Maximum number of active edges; the oldest are dropped (made inactive). DROID frontend: 48.
    max_factors: int = 48
    # Edges older than this many updates become inactive (kept as fixed measurements). DROID: 25.
    max_age: int = 25
    # Weight of full motion vs translation-only flow in the frame distance. DROID demo: 0.3.
    beta: float = 0.3
    # New keyframes only connect to the last `new_edge_span` keyframes as sources. DROID: t1-5.
    new_edge_span: int = 5
    # Inactive edges take part in BA when both ends are >= t0 - inactive_margin. DROID: 3.
    inactive_margin: int = 3
    # An edge made inactive replaces a stored inactive edge of the same (i, j) instead of being
    # appended. DROID (False) re-adds the forced radius edges of the last new_edge_span keyframes
    # after they aged out and stores each copy again, so the BA ends up with many copies of the
    # same measurement (measured: ~1100 inactive edges in BA at steady state on KITTI, most of them
    # duplicates), which costs time linearly and over-weights the oldest pairs. Project option
    # (configs/vo/fast.yaml); off by default (DROID).
    unique_inactive: bool = False
    # Edges that exist as inactive edges may be added again as new active edges (DROID: True; its
    # forced radius edges come back every keyframe). False keeps the stored measurement instead:
    # for a matcher whose measurement of a pair is fixed (dis) a re-added edge repeats the same
    # flow computation and the same measurement. Project decision.
    readd_inactive: bool = True
    # --- sliding-window optimisation --------------------------------------------------------
    # Update iterations per new keyframe before / after the keyframe-removal test. DROID: 4 / 2.
    iters1: int = 4
    iters2: int = 2
    # Gauss-Newton iterations of dense BA per update. DROID frontend: 2.
    ba_iters: int = 2
    # Frontend damping = damping_scale * eta + damping_eps. DROID: 0.2 * eta + 1e-7.
    damping_scale: float = 0.2
    damping_eps: float = 1e-7
    # Updates of a final joint optimisation of the whole keyframe window (all stored edges,
    # first pose fixed) when the stream ends; 0 = none (DROID, configs/vo/droid.yaml). Project
    # decision: as many updates as one stage of DROID's initialisation (warmup_iters = 8), which
    # also optimises a whole window jointly. On by default: it lowered the ATE on every shared
    # sequence (KITTI 06 0-50 0.237 -> 0.208 m, KITTI 07 0-159 0.595 -> 0.499 m, stride 2
    # 0.455 -> 0.380 m, TartanAir P000 0.264 -> 0.258 m) for 3 % more CPU (docs/experiments.md).
    final_ba_updates: int = 8
    # --- trajectory filler (DROID PoseTrajectoryFiller) --------------------------------------
    # Non-keyframes are posed in batches of this size. DROID: 16.
    filler_batch: int = 16
    # Motion-only update iterations per batch. DROID: 6.
    filler_iters: int = 6
    # --- memory bounds (project decision) -----------------------------------------------------
    # Pending non-keyframes (waiting for the filler) kept in RAM before spilling to a temporary
    # folder on disk; bounds memory independently of the sequence length. (Archived keyframes'
    # images and depths are spilled at once: stvo.vo.dense.odometry.ARCHIVE_KEEP_IN_RAM.)
    spill_after: int = 32
    # --- tracking loss (project decision) -----------------------------------------------------
    # A frame the tracking-quality monitor calls lost is looked up among the earlier keyframes
    # (stvo.vo.reloc: SIFT, VLAD retrieval, PnP RANSAC); on a verified match the keyframe window
    # restarts at its pose in the same map. Off: the frame is tracked as any other (a cut that the
    # global optimization after the VO relocalizes, when it can).
    relocalize: bool = True

    # ------------------------------------------------------------------------------------------
    def for_image_size(self: _Config, height: int, width: int) -> _Config:
        """This config with the flow distances scaled to an ``height x width`` input (a copy when
        ``thresh_ref_pixels`` > 0, else ``self``)."""
        if self.thresh_ref_pixels <= 0:
            return self
        k = (height * width / self.thresh_ref_pixels) ** 0.5
        return dataclasses.replace(self, filter_thresh=self.filter_thresh * k, keyframe_thresh=self.keyframe_thresh * k,
                                   frontend_thresh=self.frontend_thresh * k)

    def validate_dense(self) -> None:
        """Check the dense frontend's value ranges; raises :class:`InputError` naming the bad field."""
        positive = ["filter_thresh", "keyframe_thresh", "frontend_thresh"]
        for name in positive:
            if not getattr(self, name) >= 0:
                raise InputError(f"config: {name} must be >= 0, got {getattr(self, name)}")
        ints_min = {
            "warmup": 2, "warmup_radius": 1, "warmup_iters": 1, "frontend_window": 2, "frontend_radius": 1,
            "max_factors": 2, "iters1": 1, "iters2": 0, "ba_iters": 1, "filler_batch": 1, "filler_iters": 1,
            "final_ba_updates": 0, "thresh_ref_pixels": 0,
            "min_init_keyframes": 2, "spill_after": 1, "new_edge_span": 2, "max_age": 1,
        }
        for name, lo in ints_min.items():
            v = getattr(self, name)
            if int(v) != v or v < lo:
                raise InputError(f"config: {name} must be an integer >= {lo}, got {v}")
        if self.min_init_keyframes > self.warmup:
            raise InputError("config: min_init_keyframes must not exceed warmup")
        if not 0.0 <= self.beta <= 1.0:
            raise InputError(f"config: beta must be in [0, 1], got {self.beta}")
