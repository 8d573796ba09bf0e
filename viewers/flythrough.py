"""Fly-through video of a map: the camera path through the fused mesh, as an MP4 (OpenCV writer).

Each video frame is the headless renderer's image (:func:`viewers.map_render.render_geometry`) of
the mesh seen from one pose of the trajectory with the keyframes' intrinsics, so the video replays
the input's camera motion inside the map. Poses are taken evenly along the trajectory (by index);
with fewer poses than frames the poses are repeated, never extrapolated.

The video is rendered into a temporary file renamed only once its last frame is written; the
stop policy (:mod:`stvo.utils.interrupt`) is looked at before each frame, and a stop (Ctrl-C,
SIGTERM) removes the temporary: a stopped video is not written at all (an earlier complete one is
left as it was).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh, Points
from stvo.utils.atomic import atomic_path
from stvo.utils.interrupt import current as current_stop
from viewers.render_camera import RenderCamera

VIDEO_FOURCC = "mp4v"  # MPEG-4 part 2: the MP4 codec OpenCV's bundled FFmpeg writes everywhere
DEFAULT_FPS = 15.0  # a smooth-enough replay that keeps the file small
DEFAULT_MAX_FRAMES = 300  # 20 s at DEFAULT_FPS: a long trajectory is subsampled to this


@dataclass
class FlythroughConfig:
    """Options of :func:`write_flythrough`."""

    fps: float = DEFAULT_FPS
    max_frames: int = DEFAULT_MAX_FRAMES  # frames of the video (fewer when the trajectory is shorter)
    width: int | None = None  # output size; None: the intrinsics' image size
    height: int | None = None


def flythrough_poses(T_wc: np.ndarray, n_frames: int) -> np.ndarray:
    """``n_frames`` poses ``(n, 4, 4)`` evenly spaced (by index) along ``T_wc (N, 4, 4)``."""
    T_wc = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)
    if len(T_wc) == 0:
        raise InputError("fly-through: the trajectory is empty")
    n = max(1, min(int(n_frames), len(T_wc)))
    idx = np.unique(np.rint(np.linspace(0, len(T_wc) - 1, n)).astype(int))
    return T_wc[idx]


def write_flythrough(
    path: str | os.PathLike,
    geometry: Mesh | Points,
    T_wc: np.ndarray,
    intrinsics: np.ndarray,
    image_size: tuple[int, int],
    config: FlythroughConfig | None = None,
    render_config=None,
    progress: bool = False,
) -> int:
    """Render the fly-through to ``path`` (``.mp4``, written atomically).

    Args:
        geometry: the map (mesh, or point cloud).
        T_wc: (N, 4, 4) camera path (camera-to-world, in the map's units).
        intrinsics: (4,) fx fy cx cy of images of ``image_size`` (H, W).
        config: :class:`FlythroughConfig`; render_config: :class:`viewers.map_render.MapRenderConfig`.
    Returns:
        the number of frames written.
    Raises:
        InputError: not an ``.mp4`` path, empty trajectory, or OpenCV cannot write MP4 here.
        stvo.utils.interrupt.StopRequested: a stop was requested before the last frame (nothing
            written at ``path``, the temporary removed).
    """
    import cv2
    from tqdm import tqdm

    from viewers.map_render import MapRenderConfig, render_geometry

    if Path(path).suffix.lower() != ".mp4":
        raise InputError(f"fly-through: expected an .mp4 path, got {path}")
    cfg = config or FlythroughConfig()
    rcfg = render_config or MapRenderConfig()
    H, W = image_size
    fx, fy, cx, cy = np.asarray(intrinsics, np.float64).reshape(4)
    w, h = cfg.width or W, cfg.height or H
    # the same field of view at another size: K scales with the image (OpenCV pixel centres)
    sx, sy = w / W, h / H
    K = np.array([fx * sx, fy * sy, sx * (cx + 0.5) - 0.5, sy * (cy + 0.5) - 0.5])
    poses = flythrough_poses(T_wc, cfg.max_frames)
    viewpoints = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    stop = current_stop()
    with stop.unit("fly-through frame"), atomic_path(path, suffix=".mp4") as tmp:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), float(cfg.fps), (w, h))
        if not writer.isOpened():
            raise InputError(f"fly-through: OpenCV cannot write {VIDEO_FOURCC} MP4 video on this system")
        try:
            for T in tqdm(poses, desc="fly-through", unit="frame", disable=not progress):
                stop.check()  # a stop: the temporary is removed, no half-written video
                fb = render_geometry(geometry, RenderCamera(T, K, width=w, height=h), rcfg, viewpoints=viewpoints)
                writer.write(np.ascontiguousarray(fb.rgb[..., ::-1]))
        finally:
            writer.release()
    return len(poses)
