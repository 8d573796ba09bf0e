"""Configuration of the visual odometry: :class:`VOConfig` and the named presets.

Every value is a typed dataclass field with a comment saying where it comes from. The frontend
values are those of DROID-SLAM's 2022 release (``demo.py`` and ``evaluation_scripts/test_*.py``,
summarised in ``../shared/reference/IMPLEMENTATION_NOTES.md``); the DIS matcher's values come from
the optical-flow literature cited next to each field. Presets are never tuned to a test sequence.

Distances (``filter_thresh``, ``keyframe_thresh``, ``frontend_thresh``) are mean optical flow in
pixels of the 1/8 resolution feature grid, as in DROID.

Example:
    >>> cfg = preset("tum", frontend_window=20)        # a preset with one value overridden
    >>> cfg = VOConfig.from_dict({"warmup": 10, "dis": {"preset": "fast"}})
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from stvo.errors import InputError

# Default location of the project's trained STVO checkpoint: checkpoints/stvo.pth in the project
# root (next to the stvo package), independent of the working directory. The trained checkpoint
# ships with the training issue; until then pass --weights.
DEFAULT_STVO_CHECKPOINT = str(Path(__file__).resolve().parents[2] / "checkpoints" / "stvo.pth")


@dataclass
class DISConfig:
    """The classical ``dis`` matcher: OpenCV DIS flow + consistency weights + robust re-weighting."""

    # OpenCV DIS preset: "ultrafast" | "fast" | "medium". MEDIUM is the most accurate preset
    # (Kroeger et al. ECCV 2016, OpenCV's PRESET_MEDIUM; 5.7 ms per 320x240 pair here).
    preset: str = "medium"
    # Forward-backward consistency (Sundaram, Brox & Keutzer ECCV 2010; UnFlow, Meister et al.
    # AAAI 2018): |f + b|^2 < alpha1 (|f|^2 + |b|^2) + alpha2 (pixels^2) marks a consistent pixel.
    # We use the soft form exp(-|f + b|^2 / (alpha1 (|f|^2 + |b|^2) + alpha2)).
    fb_alpha1: float = 0.01
    fb_alpha2: float = 0.5
    # Photometric (brightness constancy) weight exp(-|I0 - I1(x + f)| / photo_sigma) on 8-bit
    # grey levels; 10 grey levels ~ sensor noise plus mild exposure change (Brox et al. 2004 use
    # robust data terms for the same reason).
    photo_sigma: float = 10.0
    # Texture (aperture) weight per flow component: g = s / (s + texture_sigma^2) with s the mean
    # squared image gradient (grey levels / pixel) of that axis in the cell; flow in flat regions
    # is only propagated by DIS and must not count (Shi & Tomasi 1994 structure tensor argument).
    texture_sigma: float = 4.0
    # Robust kernel on the BA residual |target - reprojection| (1/8 pixels), applied by
    # iteratively re-weighted least squares: "cauchy" | "huber" | "none". Scale c: the Cauchy
    # constant with 95 % efficiency, c = 2.385 sigma (Holland & Welsch 1977). With robust_adaptive
    # sigma is estimated per edge and update from the median residual norm of its reliable
    # pixels (2D Gaussian: median |r| = 1.1774 sigma), so the kernel tightens as BA converges
    # and adapts to the flow accuracy of the footage; otherwise c = robust_scale.
    robust: str = "cauchy"
    robust_adaptive: bool = True
    # Prior scale: sigma = 1 working pixel = 1/8 grid pixel of DIS inlier noise (Kroeger et al.
    # 2016: ~1 px EPE). Used as is without robust_adaptive, and as the upper bound of the adaptive
    # scale (so early iterations, far from convergence, never accept gross outliers).
    robust_scale: float = 2.385 / 8.0
    # Lower bound of the adaptive scale: DIS sub-pixel precision (~0.4 working px).
    robust_scale_min: float = 0.05
    robust_scale_max: float = 2.385 / 8.0
    # Inverse-depth damping eta (the network predicts it): DROID's GraphAgg gives
    # 0.01 * softplus(x); at x = 0 that is 0.01 * ln 2 = 0.0069, used here as a constant.
    eta: float = 0.0069
    # Pixels whose pooled weight is below this count as unreliable in the confidence map.
    min_confidence: float = 0.05


@dataclass
class STVOMatcherConfig:
    """The learned ``stvo`` matcher (STVONet)."""

    # Checkpoint path: the project's trained STVO weights by default (a later issue ships them);
    # any DROID-compatible state dict (e.g. droid.pth, or the seeded reference) works too.
    weights: str = DEFAULT_STVO_CHECKPOINT
    # Use a randomly initialised network when no weights are given (tests / smoke runs only).
    allow_random_init: bool = False
    # Seed of the random initialisation (only with allow_random_init).
    seed: int = 0
    # Memory budget (MB) for keeping each active edge's all-pairs correlation pyramid between
    # updates, as DROID's frontend does (CorrBlock built once when the edge is added). The budget
    # is checked for a full window of MAX_CACHED_EDGES edges at the image size; above it the
    # memory-light on-demand lookup is used (same values, about 6x slower on CPU). 240x320 needs
    # about 370 MB, 384x512 about 2.4 GB. Project choice.
    corr_cache_mb: float = 4096.0


@dataclass
class VOConfig:
    """All parameters of the visual odometry (DROID-VO frontend + filler + matchers)."""

    # --- motion filter (DROID MotionFilter) --------------------------------------------------
    # A frame becomes a keyframe when its mean flow from the last keyframe exceeds this
    # (1/8 pixels). DROID demo.py default 2.4.
    filter_thresh: float = 2.4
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
    # --- sliding-window optimisation --------------------------------------------------------
    # Update iterations per new keyframe before / after the keyframe-removal test. DROID: 4 / 2.
    iters1: int = 4
    iters2: int = 2
    # Gauss-Newton iterations of dense BA per update. DROID frontend: 2.
    ba_iters: int = 2
    # Frontend damping = damping_scale * eta + damping_eps. DROID: 0.2 * eta + 1e-7.
    damping_scale: float = 0.2
    damping_eps: float = 1e-7
    # --- trajectory filler (DROID PoseTrajectoryFiller) --------------------------------------
    # Non-keyframes are posed in batches of this size. DROID: 16.
    filler_batch: int = 16
    # Motion-only update iterations per batch. DROID: 6.
    filler_iters: int = 6
    # --- memory bounds (project decision) -----------------------------------------------------
    # Pending non-keyframes (waiting for the filler) kept in RAM before spilling to a temporary
    # folder on disk; bounds memory independently of the sequence length. (Archived keyframes'
    # images and depths are spilled at once: stvo.vo.odometry.ARCHIVE_KEEP_IN_RAM.)
    spill_after: int = 32
    # --- matchers ------------------------------------------------------------------------------
    dis: DISConfig = field(default_factory=DISConfig)
    stvo: STVOMatcherConfig = field(default_factory=STVOMatcherConfig)
    # --- misc ------------------------------------------------------------------------------------
    # Seed for everything random (determinism of repeated runs).
    seed: int = 0

    # ------------------------------------------------------------------------------------------
    def validate(self) -> "VOConfig":
        """Check value ranges; raises :class:`InputError` naming the bad field."""
        positive = ["filter_thresh", "keyframe_thresh", "frontend_thresh"]
        for name in positive:
            if not getattr(self, name) >= 0:
                raise InputError(f"config: {name} must be >= 0, got {getattr(self, name)}")
        ints_min = {
            "warmup": 2, "warmup_radius": 1, "warmup_iters": 1, "frontend_window": 2, "frontend_radius": 1,
            "max_factors": 2, "iters1": 1, "iters2": 0, "ba_iters": 1, "filler_batch": 1, "filler_iters": 1,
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
        if self.dis.preset not in ("ultrafast", "fast", "medium"):
            raise InputError(f"config: dis.preset must be ultrafast|fast|medium, got '{self.dis.preset}'")
        if self.dis.robust not in ("huber", "cauchy", "none"):
            raise InputError(f"config: dis.robust must be huber|cauchy|none, got '{self.dis.robust}'")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: "VOConfig | None" = None) -> "VOConfig":
        """A config with ``values`` (nested dicts for the matcher sections) applied over ``base``."""
        return _apply(base if base is not None else cls(), values).validate()

    def override(self, **values: Any) -> "VOConfig":
        """A copy with some values replaced; ``dis__preset="fast"`` reaches into a section."""
        nested: dict[str, Any] = {}
        for key, v in values.items():
            if "__" in key:
                sec, sub = key.split("__", 1)
                nested.setdefault(sec, {})[sub] = v
            else:
                nested[key] = v
        return VOConfig.from_dict(nested, base=self)


def _apply(obj: Any, values: dict[str, Any]) -> Any:
    """Copy of dataclass ``obj`` with ``values`` applied (recursively); unknown keys raise."""
    names = {f.name: f for f in fields(obj)}
    changes: dict[str, Any] = {}
    for key, v in values.items():
        if key not in names:
            raise InputError(f"config: unknown option '{key}' (known: {', '.join(sorted(names))})")
        cur = getattr(obj, key)
        if is_dataclass(cur):
            if not isinstance(v, dict):
                raise InputError(f"config: '{key}' is a section, give a mapping")
            changes[key] = _apply(cur, v)
        else:
            changes[key] = _coerce(key, cur, v)
    return dataclasses.replace(obj, **changes)


def _coerce(key: str, cur: Any, v: Any) -> Any:
    """Convert ``v`` (possibly a string from the command line) to the type of ``cur``."""
    try:
        if isinstance(cur, bool):
            if isinstance(v, str):
                if v.lower() in ("1", "true", "yes", "on"):
                    return True
                if v.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(v)
            return bool(v)
        if isinstance(cur, int):
            f = float(v)
            if f != int(f):
                raise ValueError(v)
            return int(f)
        if isinstance(cur, float):
            return float(v)
        return str(v) if cur is not None or isinstance(v, str) else v
    except (TypeError, ValueError):
        raise InputError(f"config: bad value {v!r} for '{key}' (expected {type(cur).__name__})") from None


# ----------------------------------------------------------------------------------------------
# presets: DROID-SLAM's published per-dataset values (IMPLEMENTATION_NOTES "Per-dataset parameters")
# ----------------------------------------------------------------------------------------------
_PRESETS: dict[str, dict[str, Any]] = {
    # DROID demo.py argparse defaults (its generic setting for unknown videos).
    "default": {},
    # DROID evaluation_scripts/test_tum.py: filter 1.75, warmup 12, keyframe 2.25, frontend 12,
    # window 25, beta 0.6.
    "tum": dict(filter_thresh=1.75, warmup=12, keyframe_thresh=2.25, frontend_thresh=12.0,
                frontend_window=25, beta=0.6),
    # DROID test_euroc.py: filter 2.4, warmup 15, keyframe 3.5, frontend 17.5, window 20, beta 0.3.
    "euroc": dict(filter_thresh=2.4, warmup=15, keyframe_thresh=3.5, frontend_thresh=17.5,
                  frontend_window=20, beta=0.3),
    # DROID test_eth3d.py: filter 2.0, warmup 8, keyframe 3.5, frontend 16, window 16, beta 0.5.
    "eth3d": dict(filter_thresh=2.0, warmup=8, keyframe_thresh=3.5, frontend_thresh=16.0,
                  frontend_window=16, beta=0.5),
    # DROID publishes no KITTI setting; DROID demo values are used (DPVO evaluates KITTI with
    # input stride 2, DROID with stride 3: choose it with --stride). Forward driving makes the
    # translation-only flow the informative part of the distance: DROID demo beta 0.3 kept.
    "kitti": {},
    # DROID demo.py as run by its README demo command (same values as its defaults).
    "demo": {},
}

PRESET_NAMES = tuple(_PRESETS)


def preset(name: str = "default", **overrides: Any) -> VOConfig:
    """The named preset (``default``, ``tum``, ``euroc``, ``eth3d``, ``kitti``, ``demo``) with overrides.

    Args:
        name: preset name.
        overrides: field values to replace (``dis__preset="fast"`` for a section field).
    Raises:
        InputError: unknown preset or bad override.
    """
    if name not in _PRESETS:
        raise InputError(f"unknown preset '{name}' (choose from {', '.join(PRESET_NAMES)})")
    cfg = VOConfig.from_dict(_PRESETS[name])
    return cfg.override(**overrides) if overrides else cfg
