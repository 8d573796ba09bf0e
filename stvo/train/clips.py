"""Clips for training: frame selection on the frame graph, edges, augmentation, scale normalisation.

A training step's clip is a pure function of ``(seed, rank, step, k)`` (:func:`step_rng`): which
scene, which frames, the edges and the augmentation. Resuming a run at step ``s`` therefore draws
exactly the clips an uninterrupted run would have drawn, without saving a sampler state.

Frame selection (DROID's ``RGBDDataset`` idea): start at a random frame, then repeatedly jump to a
random later frame whose mean ground-truth flow from the current one lies in
``[flow_min, flow_max]`` (fractions of the width); when there is none, take the next frame.

Edges: with probability ``covis_prob`` the co-visibility graph (every ordered pair whose mean flow
is below ``covis_thresh`` of the width, nearest first, at most ``max_edges``, neighbours always in),
else all ordered pairs with ``|i - j| <= edge_radius`` (DROID's ``graph_init``).

Scale: monocular training has no metric scale, and the network starts every inverse depth at 1.
The ground-truth inverse depths are divided by their mean ``s`` over the clip's valid pixels and the
translations multiplied by ``s`` (a similarity of the scene, which leaves every image unchanged),
so the initial inverse depth 1 is the right order of magnitude for every scene.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from stvo.geom import lie
from stvo.train.augment import color_jitter, scale_crop
from stvo.train.config import DataConfig
from stvo.train.scenes import Scene

FEATURE_DOWNSAMPLE = 8  # DROID: features at 1/8 resolution
FIXED_POSES = 2  # DROID: poses 0 and 1 are held at ground truth (fixedp = 2); the rest start at pose 1
INIT_DISP = 1.0  # DROID: inverse depths start at 1
MIN_VALID_DEPTH = 1e-3  # metres: depth 0 marks invalid pixels; tiny values are treated as invalid too
MAX_START_TRIES = 20  # attempts at a start frame from which a full clip can be chained


@dataclass
class Clip:
    """One training clip (tensors on CPU; move with :meth:`to`).

    Attributes:
        images: ``(N, 3, H, W)`` float BGR 0..255 (augmented).
        disps_gt: ``(N, H, W)`` ground-truth inverse depth, scale-normalised (0 invalid).
        poses_gt: ``(N, 7)`` ground-truth world-to-camera poses (frame 0 is the world), scaled.
        poses_init: ``(N, 7)`` initial poses: frames 0, 1 ground truth, the others = frame 1.
        disps_init: ``(N, H/8, W/8)`` all :data:`INIT_DISP`.
        intrinsics: ``(N, 4)`` at full resolution.
        ii, jj: ``(E,)`` long edges.
        scene: source scene name; frames: ``(N,)`` frame indices in it.
        warm_target: ``(E, H/8, W/8, 2)`` the edges' DIS targets in 1/8 grid pixels of frame ``jj``
            (a warm clip, ``DataConfig.warm_prob``), else None.
        warm_ok: ``(E, H/8, W/8)`` bool, the cells where DIS had a reliable pixel, else None.
    """

    images: torch.Tensor
    disps_gt: torch.Tensor
    poses_gt: torch.Tensor
    poses_init: torch.Tensor
    disps_init: torch.Tensor
    intrinsics: torch.Tensor
    ii: torch.Tensor
    jj: torch.Tensor
    scene: str = ""
    frames: tuple = ()
    warm_target: torch.Tensor | None = None
    warm_ok: torch.Tensor | None = None

    def to(self, device) -> "Clip":
        kw = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in self.__dict__.items()}
        return Clip(**kw)

    @property
    def intrinsics8(self) -> torch.Tensor:
        """``(N, 4)`` DROID's feature-resolution intrinsics ``K / 8``."""
        return self.intrinsics / FEATURE_DOWNSAMPLE


def step_rng(seed: int, rank: int, step: int, k: int = 0) -> np.random.Generator:
    """The generator of clip ``k`` of training step ``step`` on process ``rank``."""
    return np.random.default_rng([int(seed), int(rank), int(step), int(k)])


def select_frames(graph: np.ndarray, n: int, rng: np.random.Generator, fmin: float, fmax: float) -> list[int] | None:
    """Chain ``n`` frames forward along the frame graph (``None`` if the scene is too short)."""
    total = graph.shape[0]
    if total < n:
        return None
    for _ in range(MAX_START_TRIES):
        ix = int(rng.integers(0, total - n + 1))
        inds = [ix]
        while len(inds) < n:
            cur = inds[-1]
            d = graph[cur, cur + 1:]
            ok = np.nonzero((d >= fmin) & (d <= fmax))[0] + cur + 1
            if len(ok):
                nxt = int(rng.choice(ok))
            elif cur + 1 < total:
                nxt = cur + 1
            else:
                break
            inds.append(nxt)
        if len(inds) == n:
            return inds
    return None


def clip_edges(dist: np.ndarray, rng: np.random.Generator, cfg: DataConfig) -> tuple[np.ndarray, np.ndarray]:
    """Training edges of a clip from its ``(N, N)`` flow distances (fractions of the width)."""
    n = dist.shape[0]
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    off = i != j
    if rng.random() < cfg.covis_prob:
        d = np.where(off, dist, np.inf).copy()
        d[np.abs(i - j) == 1] = -1.0  # neighbours always in (the flow loss lives on them)
        flat = np.argsort(d.reshape(-1), kind="stable")
        keep = [k for k in flat if d.reshape(-1)[k] < cfg.covis_thresh][: cfg.max_edges]
        ii, jj = i.reshape(-1)[keep], j.reshape(-1)[keep]
    else:
        m = off & (np.abs(i - j) <= cfg.edge_radius)
        ii, jj = i[m], j[m]
    order = np.lexsort((jj, ii))
    return ii[order].astype(np.int64), jj[order].astype(np.int64)


def warm_targets(images: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
                 preset: str = "medium") -> tuple[torch.Tensor, torch.Tensor]:
    """The VO's warm-start measurements of a clip's edges: the dis matcher's targets and reliable cells.

    The same computation as ``stvo.vo.matchers.stvo`` with ``warm_start="dis"`` (DIS flow of each
    ordered pair, forward-backward and photometric weights, pooled to the 1/8 grid), on the clip's
    (augmented) frames.

    Args:
        images: ``(N, 3, H, W)`` BGR 0..255 floats.
        ii, jj: ``(E,)`` edges.
    Returns:
        ``(target (E, H/8, W/8, 2), ok (E, H/8, W/8) bool)``.
    """
    from stvo.vo.config import DISConfig
    from stvo.vo.matchers.dis import DISMatcher

    dis = DISMatcher(DISConfig(preset=preset))
    bgr = images.detach().cpu().clamp(0, 255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()
    data = [dis.prepare(np.ascontiguousarray(im), k) for k, im in enumerate(bgr)]
    st = dis.init_edges(data, ii.cpu(), jj.cpu())
    return st["target"], st["base_weight"].amax(dim=-1) > 0


def make_clip(scenes: list[Scene], rng: np.random.Generator, cfg: DataConfig, augment: bool = True) -> Clip:
    """Draw one clip from ``scenes`` (scene chosen in proportion to its length)."""
    lengths = np.array([len(s) for s in scenes], np.float64)
    while True:
        s = scenes[int(rng.choice(len(scenes), p=lengths / lengths.sum()))]
        frames = select_frames(s.graph, cfg.clip_frames, rng, cfg.flow_min, cfg.flow_max)
        if frames is not None:
            break
    images = s.images[frames]
    depths = s.depths[frames]
    H, W = (int(v) for v in cfg.image_size)
    if augment:
        x = color_jitter(images, rng, cfg.jitter, cfg.hue, cfg.grayscale_prob)
        scale_aug = cfg.scale_aug
    else:
        x, scale_aug = images.astype(np.float32), 0.0
    x, depths, K = scale_crop(x, depths, s.intrinsics, (H, W), rng, scale_aug)
    dist = s.graph[np.ix_(frames, frames)]
    ii, jj = clip_edges(dist, rng, cfg)

    T_wc = s.T_wc[frames]
    T_cw = np.linalg.inv(T_wc) @ T_wc[0]  # world = first frame of the clip
    valid = depths > MIN_VALID_DEPTH
    disps = np.where(valid, 1.0 / np.where(valid, depths, 1.0), 0.0).astype(np.float32)
    scale = float(disps[valid].mean()) if valid.any() else (s.scale_disp if s.scale_disp > 0 else 1.0)
    disps = disps / scale
    T_cw = T_cw.copy()
    T_cw[:, :3, 3] *= scale
    poses_gt = lie.from_matrix(torch.from_numpy(T_cw).float())
    poses_init = poses_gt.clone()
    poses_init[FIXED_POSES:] = poses_gt[FIXED_POSES - 1]
    n = len(frames)
    images_t = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).float()
    ii_t, jj_t = torch.from_numpy(ii), torch.from_numpy(jj)
    warm_target = warm_ok = None
    # drawn last, and only when warm clips are asked for: DROID-only configs keep their clip streams
    if cfg.warm_prob > 0 and rng.random() < cfg.warm_prob:
        warm_target, warm_ok = warm_targets(images_t, ii_t, jj_t, cfg.warm_dis_preset)
    return Clip(
        images=images_t,
        disps_gt=torch.from_numpy(disps),
        poses_gt=poses_gt,
        poses_init=poses_init,
        disps_init=torch.full((n, H // FEATURE_DOWNSAMPLE, W // FEATURE_DOWNSAMPLE), INIT_DISP),
        intrinsics=torch.from_numpy(np.asarray(K, np.float32)).expand(n, 4).clone(),
        ii=ii_t, jj=jj_t,
        scene=s.name, frames=tuple(int(f) for f in frames),
        warm_target=warm_target, warm_ok=warm_ok,
    )
