"""Training scenes: TartanAir-layout folders with ground-truth depth and poses, loaded into memory.

A scene is a folder ``image_left/``, ``depth_left/``, ``pose_left.txt`` (TartanAir's layout,
read with :class:`stvo.data.tartanair.TartanAirSource`; the synthetic generator writes the same
layout with :func:`stvo.data.synthetic.write_tartanair`). A data root is either a scene itself or a
folder whose sub-folders (searched two levels deep, as TartanAir's ``env/Easy/P000``) are scenes.

Each scene carries DROID's frame graph: the mean ground-truth induced flow between every pair of
frames (:func:`frame_graph`, DROID's ``build_frame_graph`` idea: co-visibility from depth and
poses), cached per scene in the cache folder.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stvo.errors import InputError
from stvo.geom import lie
from stvo.geom.projective import frame_distance
from stvo.utils.atomic import atomic_path

GRAPH_DOWNSAMPLE = 8  # frame graph at 1/8 resolution (the network's feature resolution)
GRAPH_BETA = 1.0  # frame graph uses the full-motion flow (DROID's distance with beta = 1)
GRAPH_VERSION = 1  # bump when the cached graph's definition changes
MIN_SCENE_FRAMES = 3


@dataclass
class Scene:
    """One training scene in memory.

    Attributes:
        name: folder path (as given).
        images: ``(N, H, W, 3)`` uint8 BGR.
        depths: ``(N, H, W)`` float32 metric depth (0 = invalid).
        T_wc: ``(N, 4, 4)`` float64 camera-to-world (OpenCV axes).
        intrinsics: ``(4,)`` ``fx fy cx cy`` at ``(H, W)``.
        graph: ``(N, N)`` float32 mean induced flow ``i -> j`` as a fraction of the width
            (1000 / W where fewer than 75 % of the pixels reproject, DROID's "far").
        frame_ids: ``(N,)`` the frames' indices in their source sequence (real scenes), or None.
        scale_disp: mean inverse depth that normalises a clip's scale when it has no valid depth
            (poses-only scenes; 0: none, the clip keeps its units).
    """

    name: str
    images: np.ndarray
    depths: np.ndarray
    T_wc: np.ndarray
    intrinsics: np.ndarray
    graph: np.ndarray
    frame_ids: np.ndarray | None = None
    scale_disp: float = 0.0

    def __len__(self) -> int:
        return len(self.images)


def is_scene(path: Path) -> bool:
    return (path / "image_left").is_dir()


def find_scenes(root: str | os.PathLike) -> list[Path]:
    """The scene folders under ``root`` (the root itself, or sub-folders up to two levels down)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"training data folder not found: {root}")
    if is_scene(root):
        return [root]
    found = sorted(p for p in root.glob("*") if p.is_dir() and is_scene(p))
    found += sorted(p for p in root.glob("*/*") if p.is_dir() and is_scene(p))
    if not found:
        raise InputError(f"no TartanAir-layout scene (image_left/, depth_left/, pose_left.txt) in {root}")
    return found


def block_inverse_depth(depths: np.ndarray) -> torch.Tensor:
    """1/8-resolution inverse depth: the mean of the valid inverse depths of each 8 x 8 block.

    Args:
        depths: ``(N, H, W)`` depth (0 invalid).
    Returns:
        ``(N, H // 8, W // 8)`` float32 (0 where a block has no valid pixel).
    """
    d = torch.from_numpy(np.ascontiguousarray(depths)).float()[:, None]
    inv = torch.where(d > 0, 1.0 / d.clamp(min=1e-6), torch.zeros_like(d))
    cnt = torch.nn.functional.avg_pool2d((d > 0).float(), GRAPH_DOWNSAMPLE)
    return (torch.nn.functional.avg_pool2d(inv, GRAPH_DOWNSAMPLE) / cnt.clamp(min=1e-6))[:, 0]


def frame_graph(T_wc: np.ndarray, depths: np.ndarray, intrinsics: np.ndarray, width: int) -> np.ndarray:
    """Mean ground-truth induced flow between all frame pairs, as a fraction of the image width.

    Args:
        T_wc: ``(N, 4, 4)`` camera-to-world.
        depths: ``(N, H, W)`` metric depth (0 invalid).
        intrinsics: ``(4,)`` at ``(H, W)``.
        width: ``W``.
    Returns:
        ``(N, N)`` float32; the diagonal is 0.
    """
    n = len(T_wc)
    disps = block_inverse_depth(depths)
    K = torch.tensor(intrinsics, dtype=torch.float32) / GRAPH_DOWNSAMPLE
    poses_cw = lie.from_matrix(torch.from_numpy(np.linalg.inv(T_wc)).float())
    ii, jj = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    ii, jj = ii.reshape(-1), jj.reshape(-1)
    out = torch.empty(n * n)
    chunk = 256  # pairs per call: bounds memory for long scenes
    for s in range(0, n * n, chunk):
        a, b = ii[s:s + chunk], jj[s:s + chunk]
        out[s:s + chunk] = frame_distance(poses_cw, disps, K.expand(n, 4), a, b, beta=GRAPH_BETA, bidirectional=False)
    g = (out.view(n, n) * GRAPH_DOWNSAMPLE / float(width)).numpy().astype(np.float32)
    np.fill_diagonal(g, 0.0)
    return g


def _cache_key(path: Path, n: int) -> str:
    pose = path / "pose_left.txt"
    stamp = f"{path.resolve()}|{n}|{pose.stat().st_mtime_ns if pose.exists() else 0}|v{GRAPH_VERSION}"
    return hashlib.sha1(stamp.encode()).hexdigest()[:16]


def load_scene(path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> Scene:
    """Load a TartanAir-layout scene with depth and poses (frame graph cached in ``cache_dir``)."""
    from stvo.data.tartanair import TartanAirSource

    path = Path(path)
    if not (path / "depth_left").is_dir():
        raise InputError(f"training scene {path} has no depth_left/ folder: training needs ground-truth depth")
    if not (path / "pose_left.txt").is_file():
        raise InputError(f"training scene {path} has no pose_left.txt: training needs ground-truth poses")
    src = TartanAirSource(path, depth=True)
    n = len(src)
    if n < MIN_SCENE_FRAMES:
        raise InputError(f"training scene {path} has {n} frames; need at least {MIN_SCENE_FRAMES}")
    frames = [src[i] for i in range(n)]
    images = np.stack([f.image for f in frames])
    depths = np.stack([f.depth for f in frames]).astype(np.float32)
    T_wc = np.stack([f.T_wc for f in frames]).astype(np.float64)
    K = np.asarray(src.intrinsics, dtype=np.float64)
    graph = None
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / "graphs" / f"{_cache_key(path, n)}.npy"
        if cache.is_file():
            g = np.load(cache)
            graph = g if g.shape == (n, n) else None
    if graph is None:
        graph = frame_graph(T_wc, depths, K, images.shape[2])
        if cache is not None:
            cache.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(cache, suffix=".npy") as tmp:
                np.save(tmp, graph)
    return Scene(str(path), images, depths, T_wc, K, graph)
