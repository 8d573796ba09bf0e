"""Typed training configuration, read from YAML (``stvo-map train --config FILE``).

Every field has a default; a YAML file overrides any subset, section by section::

    data:   {roots: [...], synthetic_scenes: 48, image_size: [96, 128], clip_frames: 5, ...}
    model:  {tpm: false, sam: false, sam_mode: embedding, sam_depth: ba}
    optim:  {lr: 2.5e-4, steps: 10000, ...}
    run:    {out: runs/train_base, threads: 1, device: auto, resume: true, ...}

An unknown section or key, or a value of the wrong type, raises :class:`stvo.errors.InputError`
naming it (the CLI turns that into one line and exit code 2).

DROID's recipe (the values of ``configs/train/paper.yaml``): TartanAir, 7-frame clips, 15 update
iterations, 384x512 crops, batch 1 per GPU x 4 GPUs, 250k steps, Adam lr 2.5e-4, weight decay
1e-5, OneCycle with ``pct_start`` 0.01, gradient clip 2.5; loss
``10 * geodesic + 0.01 * residual + 0.05 * flow`` with step weights ``0.9 ** (n - i - 1)``.
"""
from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path

from stvo.errors import InputError

FREEZABLE = ("fnet", "cnet")  # STVONet sub-modules model.freeze may hold fixed (feature / context encoder)
CORR_IMPLS = ("volume", "on_demand")  # model.corr: the correlation lookup of the training forward
SAM_DEPTH_SOURCES = ("ba", "gt")  # SAM depth in training: BA inverse depth, or ground truth ("external")


@dataclass
class DataConfig:
    """Where clips come from and how they are sampled and augmented."""

    roots: list = field(default_factory=list)  # TartanAir-layout folders (a scene each, or parents of scenes)
    synthetic_scenes: int = 0  # synthetic training scenes rendered into cache_dir (0: none)
    synthetic_frames: int = 64  # frames per synthetic scene
    synthetic_size: list = field(default_factory=lambda: [120, 160])  # H, W of the rendered scenes
    val_scenes: int = 2  # held-out synthetic scenes (seeds disjoint from the training scenes)
    val_clips: int = 4  # fixed validation clips per held-out scene
    seed: int = 0  # seeds scene generation and the per-step sampling
    cache_dir: str = "outputs/train_cache"  # rendered scenes and per-scene frame graphs
    image_size: list = field(default_factory=lambda: [96, 128])  # H, W of the training crops (multiples of 8)
    clip_frames: int = 5  # DROID: 7
    max_edges: int = 14  # DROID: 24 co-visibility edges
    edge_radius: int = 2  # DROID: all pairs with |i - j| <= 2 (the other half of the time)
    covis_prob: float = 0.5  # DROID: half the clips use co-visibility edges
    covis_thresh: float = 0.375  # co-visibility edge: mean flow < this fraction of the width (DROID: 24 px at 1/8 res of 512 px)
    flow_min: float = 0.015  # consecutive clip frames: mean flow >= this fraction of the width (DROID: 8 px of 512)
    flow_max: float = 0.19  # ... and <= this fraction (DROID: 96 px of 512)
    scale_aug: float = 0.25  # DROID: random rescale by 2 ** U(0, scale_aug) before the crop
    jitter: float = 0.25  # DROID: brightness / contrast / saturation jitter 0.25
    hue: float = 0.127  # DROID: hue jitter 0.4 / pi
    grayscale_prob: float = 0.1  # DROID: random grayscale p = 0.1
    # Real sequences with ground truth and their train / validation frame ranges (stvo.train.real_scenes)
    # the folder data.real paths are relative to (relative: to the current folder); a training
    # config with data.real sets it to where the benchmark sequences are (configs/train/real.yaml)
    real_root: str = ""
    real: list = field(default_factory=list)  # [{name, kind: tartanair|tum|kitti, path, train: [a, b], val: [a, b]}]
    real_val_clips: int = 4  # fixed validation clips per real validation range
    # Share of training clips drawn from the real sequences (each sequence equally often); 0: every
    # scene, real or synthetic, in proportion to its frame count
    real_share: float = 0.0
    # Share of training clips whose every update looks up the correlation at the edges' classical
    # DIS flow (the VO's ``stvo.warm_start=dis`` with ``warm_updates`` above an edge's life: RAFT's
    # warm start, Teed & Deng 2020, sec. 3.3) instead of at the flow the current poses and depths
    # induce (DROID). The network then learns to revise and weight a flow that is already near the
    # truth, which a DROID-initialised clip never shows it. 0: DROID's clips only. Project choice.
    warm_prob: float = 0.0
    warm_dis_preset: str = "medium"  # OpenCV DIS preset of the warm flows (the VO's stvo.motion_dis_preset)
    # Occlusion test of the flow loss's targets (stvo.train.losses.visible_in_target): a pixel whose
    # reprojection lands behind the target frame's own depth by more than this fraction is left out.
    # 0: none (DROID's loss). 0.05: project choice, above the few per cent by which nearest-pixel
    # depth resampling and the depth sensors' noise move a visible surface.
    occlusion_tol: float = 0.05


@dataclass
class ModelConfig:
    """Network flags and the unrolled forward."""

    tpm: bool = False  # Temporal Propagation Module
    sam: bool = False  # Spatial Activation Module
    sam_mode: str = "embedding"  # "embedding" (project default) or "literal" (paper formula)
    sam_depth: str = "ba"  # SAM depth: "ba" (BA inverse depth) or "gt" (ground truth as external depth)
    iters: int = 8  # unrolled update iterations (DROID: 15)
    no_grad_iters: int = 0  # truncated back-propagation: leading iterations without gradients
    init: str = ""  # weights to start from (an STVO checkpoint or droid.pth; "" = random init)
    freeze: list = field(default_factory=list)  # sub-modules kept fixed: any of "fnet", "cnet" (the encoders)
    # correlation lookup of the training forward: "volume" (DROID's all-pairs pyramid per edge) or
    # "on_demand" (stvo.net.corr.OnDemandCorr: the same values without the (hw)^2 volume)
    corr: str = "volume"


@dataclass
class OptimConfig:
    """AdamW + OneCycle (DROID's recipe)."""

    steps: int = 10000  # total optimiser steps of the schedule
    lr: float = 2.5e-4  # DROID: 2.5e-4
    weight_decay: float = 1e-5  # DROID: 1e-5
    pct_start: float = 0.01  # DROID: OneCycle warm-up share
    clip: float = 2.5  # DROID: gradient-norm clip
    batch: int = 1  # clips per step per process (DROID: 1 per GPU)
    w_pose: float = 10.0  # DROID: geodesic loss weight
    w_residual: float = 0.01  # DROID: residual loss weight
    w_flow: float = 0.05  # DROID: flow loss weight
    gamma: float = 0.9  # DROID: step weight gamma ** (n - i - 1)
    # Flow and residual losses are in pixels, so at a smaller image size they shrink next to the
    # (scale-free) pose loss. With a reference width > 0 both weights are multiplied by
    # ref_width / image width, which keeps DROID's balance of the three terms (DROID: 512 px crops).
    pixel_loss_ref_width: int = 0  # 0: DROID's weights as given
    amp: bool = True  # mixed precision on CUDA (bfloat16 where supported, else float16 with a grad scaler)
    amp_cpu: bool = False  # bfloat16 autocast on CPU (measured 1.57x faster steps on an AVX512-BF16 CPU)


@dataclass
class RunConfig:
    """Process-level settings."""

    out: str = "runs/train"  # output folder: checkpoints/, train_log.csv, val_log.csv, summary
    device: str = "auto"  # "auto", "cpu", "cuda", "cuda:N"
    threads: int = 1  # torch intra-op threads per process (one leaves the other core free)
    resume: bool = True  # continue from out/checkpoints/last.pt when it exists
    resume_from: str = ""  # weights to continue from when last.pt is gone (default: out/checkpoints/weights.pth)
    save_every: int = 50  # resumable checkpoint every N steps
    val_every: int = 250  # validation every N steps (and at the end)
    # Update iterations of the validation clips (0: model.iters). Fixed for a run, so that a recipe
    # change of model.iters on resume keeps the validation curve comparable. Project choice.
    val_iters: int = 0
    log_every: int = 1  # CSV row every N steps
    max_steps: int = 0  # stop this process after this many steps (0: run to optim.steps); the schedule still spans optim.steps
    tensorboard: bool = True  # also log to TensorBoard when it is installed
    progress: bool = True  # tqdm progress bar


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def validate(self) -> None:
        d, m = self.data, self.model
        if len(d.image_size) != 2 or any(int(v) % 8 or int(v) < 16 for v in d.image_size):
            raise InputError(f"data.image_size must be [H, W], multiples of 8 and >= 16, got {d.image_size}")
        if d.clip_frames < 3:
            raise InputError(f"data.clip_frames must be >= 3 (2 poses are held fixed), got {d.clip_frames}")
        if not d.roots and d.synthetic_scenes <= 0 and not any((e or {}).get("train") for e in d.real if isinstance(e, dict)):
            raise InputError("no training data: set data.roots (TartanAir-layout folders), data.real and/or data.synthetic_scenes")
        if not 0.0 <= d.warm_prob <= 1.0:
            raise InputError(f"data.warm_prob must lie in [0, 1], got {d.warm_prob}")
        from stvo.vo.matchers.dis_motion import DIS_PRESETS
        if not d.occlusion_tol >= 0:
            raise InputError(f"data.occlusion_tol must be >= 0 (0: no occlusion test), got {d.occlusion_tol}")
        if d.warm_dis_preset not in DIS_PRESETS:
            raise InputError(f"data.warm_dis_preset must be one of {sorted(DIS_PRESETS)}, got {d.warm_dis_preset!r}")
        if not 0.0 <= d.real_share <= 1.0:
            raise InputError(f"data.real_share must lie in [0, 1], got {d.real_share}")
        from stvo.train.real_scenes import parse_entries
        parse_entries(d.real, d.real_root)  # raises on a malformed entry or overlapping ranges
        bad = [f for f in m.freeze if f not in FREEZABLE]
        if bad:
            raise InputError(f"model.freeze: unknown modules {bad}; choose from {FREEZABLE}")
        if m.corr not in CORR_IMPLS:
            raise InputError(f"model.corr must be one of {CORR_IMPLS}, got {m.corr!r}")
        if m.sam_mode not in ("embedding", "literal"):
            raise InputError(f"model.sam_mode must be 'embedding' or 'literal', got {m.sam_mode!r}")
        if m.sam_depth not in SAM_DEPTH_SOURCES:
            raise InputError(f"model.sam_depth must be one of {SAM_DEPTH_SOURCES}, got {m.sam_depth!r}")
        if not 0 <= m.no_grad_iters < m.iters:
            raise InputError(f"model.no_grad_iters must lie in [0, iters={m.iters}), got {m.no_grad_iters}")
        if self.run.val_iters < 0:
            raise InputError(f"run.val_iters must be >= 0 (0: model.iters), got {self.run.val_iters}")
        if self.optim.steps < 1 or self.optim.batch < 1:
            raise InputError("optim.steps and optim.batch must be >= 1")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _coerce(section: str, key: str, value, typ):
    where = f"{section}.{key}"
    origin = typing.get_origin(typ) or typ
    if typ in ("bool", bool):
        if isinstance(value, bool):
            return value
        raise InputError(f"config {where}: expected true/false, got {value!r}")
    if typ in ("int", int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise InputError(f"config {where}: expected an integer, got {value!r}")
    if typ in ("float", float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise InputError(f"config {where}: expected a number, got {value!r}")
    if typ in ("str", str):
        if isinstance(value, str):
            return value
        raise InputError(f"config {where}: expected a string, got {value!r}")
    if typ in ("list", list) or origin is list:
        if isinstance(value, list):
            return value
        raise InputError(f"config {where}: expected a list, got {value!r}")
    return value


def from_dict(raw: dict) -> TrainConfig:
    """Build a :class:`TrainConfig` from nested plain values (unknown keys raise :class:`InputError`)."""
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise InputError("training config must be a mapping of sections (data, model, optim, run)")
    cfg = TrainConfig()
    sections = {f.name: f for f in dataclasses.fields(TrainConfig)}
    for name, values in raw.items():
        if name not in sections:
            raise InputError(f"unknown config section {name!r}; expected one of {', '.join(sections)}")
        if values is None:
            continue
        if not isinstance(values, dict):
            raise InputError(f"config section {name!r} must be a mapping")
        obj = getattr(cfg, name)
        fields = {f.name: f for f in dataclasses.fields(obj)}
        for key, value in values.items():
            if key not in fields:
                raise InputError(f"unknown config key {name}.{key}; known keys: {', '.join(fields)}")
            setattr(obj, key, _coerce(name, key, value, fields[key].type))
    cfg.validate()
    return cfg


def load_config(path: str | os.PathLike) -> TrainConfig:
    """Read a YAML training config (see the module docstring)."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise InputError(f"training config not found: {p}")
    try:
        raw = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"cannot parse training config {p}: {str(e).splitlines()[0]}") from None
    return from_dict(raw)
