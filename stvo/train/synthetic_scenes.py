"""Synthetic training and validation scenes, rendered once into the cache (TartanAir layout).

Scene ``k`` of a split is a pure function of ``(seed, split, k)``: the room / corridor layout, the
textures, the trajectory kind, the exposure variation, the sensor noise and the motion blur are drawn
from that seed (:func:`scene_config`), so training and validation scenes never share a seed and a
re-run renders the same images. Rendering uses :mod:`stvo.data.synthetic`; frames are spread over
a longer time than the video rate (:data:`SCENE_FPS`) so consecutive frames move a few percent of
the image width, as TartanAir's do.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from stvo.data.scenes import SCENES
from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair
from stvo.data.trajectories import TRAJECTORIES

SCENE_FPS = 10.0  # frame rate of the rendered scenes (TartanAir's nominal 10 Hz)
SPLIT_KEYS = {"train": 1, "val": 2}  # seed-sequence keys: train and val seeds never coincide
# per-scene appearance ranges (drawn uniformly): real cameras vary exposure, noise and blur
EXPOSURE_RANGE = (0.0, 0.15)  # relative amplitude of the smooth exposure variation
NOISE_RANGE = (0.0, 3.0)  # Gaussian sensor noise sigma, grey levels
BLUR_PROB = 0.3  # share of scenes rendered with motion blur
BLUR_SAMPLES = 3  # renders averaged per frame when blurred
DONE_MARKER = ".complete"


def scene_config(seed: int, split: str, index: int, frames: int, height: int, width: int) -> SynthConfig:
    """The :class:`SynthConfig` of scene ``index`` of ``split`` (deterministic)."""
    rng = np.random.default_rng([int(seed), SPLIT_KEYS[split], int(index)])
    return SynthConfig(
        scene=str(rng.choice(SCENES)),
        trajectory=str(rng.choice(TRAJECTORIES)),
        frames=int(frames),
        height=int(height),
        width=int(width),
        seed=int(rng.integers(0, 2**31 - 1)),
        fps=SCENE_FPS,
        exposure_variation=float(rng.uniform(*EXPOSURE_RANGE)),
        noise_sigma=float(rng.uniform(*NOISE_RANGE)),
        motion_blur=BLUR_SAMPLES if rng.random() < BLUR_PROB else 0,
    )


def ensure_scenes(cache_dir: str | os.PathLike, split: str, count: int, *, seed: int, frames: int,
                  height: int, width: int, progress: bool = True) -> list[Path]:
    """Render the missing scenes of a split into ``cache_dir/synthetic/<split>_<HxW>_<seed>/NNN``.

    Returns:
        the scene folders, ``count`` of them (already rendered scenes are reused).
    """
    base = Path(cache_dir) / "synthetic" / f"{split}_{height}x{width}_f{frames}_s{seed}"
    out = []
    todo = [k for k in range(count) if not (base / f"{k:03d}" / DONE_MARKER).is_file()]
    for k in tqdm(todo, desc=f"render {split} scenes", unit="scene", disable=not progress or not todo):
        cfg = scene_config(seed, split, k, frames, height, width)
        seq = render_sequence(cfg)
        d = write_tartanair(seq, base / f"{k:03d}")
        (d / DONE_MARKER).write_text(f"{cfg}\n")
    for k in range(count):
        out.append(base / f"{k:03d}")
    return out
