"""Configuration of the visual odometry: :class:`VOConfig` and the presets (YAML files).

:class:`VOConfig` composes each frontend's config, kept next to it: it extends the dense
frontend's :class:`~stvo.vo.dense.config.DenseConfig` (whose fields are the top-level keys of a
preset) and holds the sparse frontend's :class:`~stvo.vo.sparse.config.SparseConfig` as its
``sparse`` section; the sections shared or of the matchers (``refine``: :class:`TrackRefineConfig`,
``dis``: :class:`DISConfig`, ``stvo``: :class:`STVOMatcherConfig`) are defined here.

Every value is a typed dataclass field with a comment saying where it comes from. The frontend
values are those of DROID-SLAM's 2022 release (``demo.py`` and ``evaluation_scripts/test_*.py``;
see ``docs/droid_constants.md``); the DIS matcher's values come from the optical-flow literature
cited next to each field. Presets are never tuned to a test sequence.

Presets are YAML files ``NAME.yaml`` (shipped in the package as ``stvo/vo/presets/``, the
same files as ``configs/vo/`` of the repository), each merged over the dataclass defaults; a user's own file works the same way (``--preset path/to/file.yaml``). Values and
``KEY=VALUE`` overrides are merged and type-checked by OmegaConf (structured configs).

Distances (``filter_thresh``, ``keyframe_thresh``, ``frontend_thresh``) are mean optical flow in
pixels of the 1/8 resolution feature grid, as in DROID.

Example:
    >>> cfg = preset("tum", frontend_window=20)        # a preset with one value overridden
    >>> cfg = VOConfig.from_dict({"warmup": 10, "dis": {"preset": "fast"}})
    >>> cfg = load_preset("configs/vo/kitti.yaml", ["frontend_window=16", "dis.preset=fast"])
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stvo.errors import InputError
from stvo.vo.dense.config import DenseConfig
from stvo.vo.sparse.config import SparseConfig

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
    # The motion filter tracks every frame's flow from the last keyframe (frame by frame, a
    # better initialisation than any single DIS call); keep it with the pending frame so that the
    # trajectory filler's edge keyframe -> frame uses it instead of computing a new flow (one of
    # the filler's four DIS calls per frame). Project option (configs/vo/fast.yaml); off (DROID's
    # filler computes it again).
    reuse_tracked_flow: bool = False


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
    # How the motion filter measures the flow from the last keyframe: "network" is DROID's (mean
    # |delta| of one update from the identity); "dis" measures it with tracked DIS flow
    # (stvo.vo.matchers.dis_motion). Project default "dis": the project's CPU-trained networks
    # estimate that first update far too small (TartanAir P000 at 128x96, step 4,250: 0.43-0.53
    # for true mean flows of 0.16-2.2, docs/training.md), so tracking never starts with DROID's
    # threshold; the droid preset keeps "network".
    motion: str = "dis"
    # OpenCV DIS preset of motion="dis" (as DISConfig.preset).
    motion_dis_preset: str = "medium"
    # Precision of the network's encoders and update operator (correlation, BA and the kept state
    # stay float32): "bf16" runs them under bfloat16 autocast in channels-last layout, "fp32" in
    # float32, "auto" picks bf16 on a CPU with native bfloat16 (AVX512-BF16 / AMX, oneDNN's check)
    # and fp32 elsewhere. Measured on an AVX512-BF16 CPU, one thread, 24 edges at 15x20: one update
    # 0.36 s fp32, 0.18 s bf16 + channels-last (docs/training.md). Project choice.
    precision: str = "auto"
    # Where an edge's updates look up the correlation: "none" is DROID's (at the flow the current
    # poses and depths induce; a new keyframe starts at the previous pose, so a large motion lies
    # outside the lookup's reach); "dis" starts them at the edge's classical DIS flow (the dis
    # matcher's targets, tracked from the last keyframe), so the network revises that flow within
    # its correlation radius: RAFT's warm start (Teed & Deng, ECCV 2020, sec. 3.3, the previous
    # flow as the next one's initialisation). Cells where DIS has no reliable pixel (weight 0) keep
    # the induced flow. "auto": "dis" for weights trained on warm clips (their training config's
    # data.warm_prob > 0), "none" for the others, so that a network runs from the start state it
    # was trained from (docs/training.md). Project choice.
    warm_start: str = "auto"
    # How many of an edge's updates start at its DIS flow (warm_start="dis"); later ones start at
    # the induced flow (DROID). 0: every update, as the warm training clips do (measured best on the
    # real validation frames, docs/training.md); 1: RAFT warm-starts its first iteration only.
    warm_updates: int = 0
    # With warm_start="dis", the frontend also takes the dis matcher's schedule (consecutive edges
    # first at the initialisation, so that the longer edges' DIS search starts at the flow their
    # first estimate induces; a motion-only pre-alignment of each new keyframe on the edge from the
    # previous one), which turns the DIS flows into the pose and depth estimate the later updates
    # start from. False: DROID's schedule (the warm start acts on the lookups only).
    warm_schedule: bool = True


@dataclass
class TrackRefineConfig:
    """Track refinement (:mod:`stvo.vo.track_refine`): when the stream ends, every frame's pose is
    refined by a sparse bundle adjustment over anchored KLT corner tracks at the working
    resolution, and the keyframes' inverse depths are rescaled to the refined poses.

    Project option: off in the dataclass (DROID's behaviour plus the final BA) and in the
    ``droid``, ``fast`` and ``demo`` presets, **on in the presets for real video** (``default``,
    ``kitti``, ``tum``, ``euroc``, ``eth3d``). Measured with the ``dis`` VO (ATE in m): KITTI 06
    0-50 0.208 -> 0.152, TartanAir P000 0.258 -> 0.115, KITTI 07 0-159 0.499 -> 0.488, at stride 2
    0.380 -> 0.384 (docs/experiments.md). Turn it off with ``--set refine.enabled=false``.
    """

    enabled: bool = False
    # Corners per frame (stvo.vo.klt.MAX_CORNERS, 800: one per 8 px cell spacing on 320x240).
    max_corners: int = 800
    # Shi-Tomasi quality level relative to the frame's strongest corner (stvo.vo.klt.CORNER_QUALITY,
    # OpenCV's usual 0.01). On TartanAir P000 one strong corner leaves 39-48 corners on some frames;
    # 0.001 keeps at least 135, but measured the refined ATE got worse (0.114 -> 0.141 m), so 0.01.
    corner_quality: float = 0.01
    # Anchored tracking (stvo.vo.klt): the largest move of a re-aligned point from its
    # frame-to-frame position, px. One pixel: beyond the KLT's sub-pixel precision, so a larger
    # correction means the template no longer matches (scale change, occlusion), not drift.
    anchor_max_shift: float = 1.0
    # Anchored tracking: a track's template is replaced by its current frame once it is this many
    # frames old (stvo.vo.klt, re-anchoring; the id is kept). Bounds the templates kept to this
    # many grey images (7.7 MB at 320x240) on slow video, where corners live for hundreds of frames;
    # each re-anchoring adds one LK alignment error (~0.05-0.3 px), once per this many frames.
    anchor_max_age: int = 100
    # A track takes part when it is seen in at least this many frames (two views triangulate but
    # cannot reveal a wrong match; three can).
    min_observations: int = 3
    # Levenberg-Marquardt iterations per window (stvo.geom.point_ba).
    iterations: int = 30
    # Frames per BA window: up to this many frames are refined jointly; longer streams are refined
    # in windows of this size, each keeping its first half fixed at the previous window's result
    # (memory and time stay linear in the stream length: the dense Schur system is 6 x window).
    window: int = 200
    # Priors on the VO's own motion between consecutive keyframes, weighted by variance component
    # estimation (stvo.geom.point_ba.point_ba_vce): the tracks alone leave directions of the
    # trajectory almost unobserved (scale along the track; from the ground truth the tracks alone
    # drift 0.4-0.7 m on TartanAir P000 and KITTI 07 at stride 2), and there the VO decides.
    motion_prior: bool = True
    # What the priors constrain: "pose" (the whole relative pose between consecutive keyframes),
    # "scale" (the step length alone; rotation and direction are left to the tracks) or "split"
    # (the whole pose, with the translation along and across the step as two variance
    # components). Measured (dis VO, ATE m, pose / scale / split): KITTI 06 0.152 / 0.117 / 0.119,
    # TartanAir P000 0.115 / 0.154 / 0.171, KITTI 07 stride 2 0.384 / 0.394 / 0.395, KITTI 07
    # 0.488 / 0.461 / 0.463 (docs/experiments.md): the KITTI gains are inside the
    # +-0.07 m that float rounding alone moves KITTI's ATE, P000 loses 0.04-0.06 m, so "pose".
    prior_kind: str = "pose"
    # Rounds of variance component estimation (each a full BA from the last solution; it settles
    # in 3-5 on the shared sequences).
    vce_rounds: int = 5




@dataclass
class VOConfig(DenseConfig):
    """All parameters of the visual odometry: the dense frontend's (:class:`DenseConfig`, the
    top-level keys of a preset, first), then the sections shared or of the other frontend."""

    # --- track refinement (project stage after the VO) ----------------------------------------
    refine: TrackRefineConfig = field(default_factory=TrackRefineConfig)
    # --- frontend kind ----------------------------------------------------------------------------
    # "dense": DROID-VO's frontend (1/8-resolution flow of a matcher, dense BA); "sparse": KLT corner
    # tracks and point BA at the working resolution (SparseConfig; the matcher is not used).
    frontend: str = "dense"
    sparse: SparseConfig = field(default_factory=SparseConfig)
    # --- matchers ------------------------------------------------------------------------------
    dis: DISConfig = field(default_factory=DISConfig)
    stvo: STVOMatcherConfig = field(default_factory=STVOMatcherConfig)
    # --- misc ------------------------------------------------------------------------------------
    # Seed for everything random (determinism of repeated runs).
    seed: int = 0

    # ------------------------------------------------------------------------------------------
    def validate(self) -> "VOConfig":
        """Check value ranges; raises :class:`InputError` naming the bad field."""
        self.validate_dense()
        r = self.refine
        if int(r.max_corners) != r.max_corners or r.max_corners < 8 or r.min_observations < 2 or r.iterations < 1 \
                or r.window < 4 or not r.anchor_max_shift > 0 or r.anchor_max_age < 1:
            raise InputError("config: refine needs max_corners >= 8, min_observations >= 2, iterations >= 1, "
                             "window >= 4, anchor_max_shift > 0 and anchor_max_age >= 1")
        if r.prior_kind not in ("pose", "scale", "split"):
            raise InputError(f"config: refine.prior_kind must be pose, scale or split, got {r.prior_kind!r}")
        if self.frontend not in ("dense", "sparse"):
            raise InputError(f"config: frontend must be dense or sparse, got {self.frontend!r}")
        self.sparse.validate()
        if self.dis.preset not in ("ultrafast", "fast", "medium"):
            raise InputError(f"config: dis.preset must be ultrafast|fast|medium, got '{self.dis.preset}'")
        if self.dis.robust not in ("huber", "cauchy", "none"):
            raise InputError(f"config: dis.robust must be huber|cauchy|none, got '{self.dis.robust}'")
        if self.stvo.motion not in ("network", "dis"):
            raise InputError(f"config: stvo.motion must be network|dis, got '{self.stvo.motion}'")
        if self.stvo.precision not in ("auto", "bf16", "fp32"):
            raise InputError(f"config: stvo.precision must be auto|bf16|fp32, got '{self.stvo.precision}'")
        if self.stvo.motion_dis_preset not in ("ultrafast", "fast", "medium"):
            raise InputError(f"config: stvo.motion_dis_preset must be ultrafast|fast|medium, got '{self.stvo.motion_dis_preset}'")
        if self.stvo.warm_start not in ("none", "dis", "auto"):
            raise InputError(f"config: stvo.warm_start must be none|dis|auto, got '{self.stvo.warm_start}'")
        if int(self.stvo.warm_updates) != self.stvo.warm_updates or self.stvo.warm_updates < 0:
            raise InputError(f"config: stvo.warm_updates must be an integer >= 0 (0: every update), got {self.stvo.warm_updates}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (JSON-serialisable)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], base: "VOConfig | None" = None) -> "VOConfig":
        """A config with ``values`` (nested dicts for the matcher sections) applied over ``base``.

        Values are converted to the fields' types (``"16"`` -> 16); unknown keys and values of
        the wrong type raise :class:`InputError`.
        """
        return _merge(base if base is not None else cls(), [values])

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


def _one_line(e: Exception) -> str:
    """OmegaConf's messages carry ``full_key`` / ``object_type`` lines: keep the first."""
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


def _merge(base: VOConfig, layers: list[Any]) -> VOConfig:
    """``base`` with the OmegaConf-compatible ``layers`` (dicts / DictConfigs) merged in order."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        merged = OmegaConf.merge(OmegaConf.structured(base), *layers)
        cfg = OmegaConf.to_object(merged)
    except OmegaConfBaseException as e:
        raise InputError(f"config: {_one_line(e)}") from None
    return cfg.validate()


# ----------------------------------------------------------------------------------------------
# presets: YAML files (DROID-SLAM's published per-dataset values; see each file's comment)
# ----------------------------------------------------------------------------------------------
# The shipped presets: package data next to this module (stvo/vo/presets/, in the wheel too:
# pyproject.toml [tool.setuptools.package-data]); configs/vo/ in the repository holds the same
# files for users to read, copy and edit (tests/vo/test_presets_packaged.py keeps them equal).
PRESET_DIR = Path(__file__).resolve().parent / "presets"
PRESET_SUFFIXES = (".yaml", ".yml")
PRESET_NAMES = tuple(sorted(p.stem for p in PRESET_DIR.glob("*.yaml")))


def preset_path(name: str) -> Path:
    """The YAML file of preset ``name`` (a name in :data:`PRESET_NAMES` or a path to a file)."""
    p = Path(name)
    if p.suffix in PRESET_SUFFIXES or p.is_file():
        if not p.is_file():
            raise InputError(f"preset file not found: {name}")
        return p
    q = PRESET_DIR / f"{name}.yaml"
    if not q.is_file():
        raise InputError(f"unknown preset '{name}' (choose from {', '.join(PRESET_NAMES)}, or give a .yaml file)")
    return q


def load_preset(name: str, dotlist: list[str] | None = None) -> VOConfig:
    """Preset ``name`` (name or YAML path) with ``KEY=VALUE`` overrides (OmegaConf dotlist).

    Example: ``load_preset("kitti", ["frontend_window=16", "dis.preset=fast"])``.
    Raises:
        InputError: unknown preset, unreadable file, unknown key or badly typed value.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    path = preset_path(name)
    try:
        values = OmegaConf.load(path)
    except (OSError, ValueError, OmegaConfBaseException) as e:  # yaml errors are ValueErrors here
        raise InputError(f"preset {path}: cannot read it ({_one_line(e)})") from None
    except Exception as e:  # yaml.YAMLError
        raise InputError(f"preset {path}: not valid YAML ({_one_line(e)})") from None
    if values is None:
        values = {}
    layers = [values]
    for item in dotlist or []:
        if "=" not in item:
            raise InputError(f"--set: expected KEY=VALUE, got '{item}'")
    if dotlist:
        try:
            layers.append(OmegaConf.from_dotlist(list(dotlist)))
        except OmegaConfBaseException as e:
            raise InputError(f"--set: {_one_line(e)}") from None
    return _merge(VOConfig(), layers)


def preset(name: str = "default", **overrides: Any) -> VOConfig:
    """The named preset (``default``, ``tum``, ``euroc``, ``eth3d``, ``kitti``, ``demo``, or a YAML path).

    Args:
        name: preset name (a file ``configs/vo/NAME.yaml``) or the path of a YAML file.
        overrides: field values to replace (``dis__preset="fast"`` for a section field).
    Raises:
        InputError: unknown preset or bad override.
    """
    cfg = load_preset(name)
    return cfg.override(**overrides) if overrides else cfg
