"""Headless map images: a mesh or point cloud, plus the camera trajectory and frustums, to a PNG.

Cameras: by default an overview (three-quarter view from above, :func:`overview_camera`) that frames
the geometry and the cameras; or any :class:`RenderCamera`, e.g. a keyframe's own pose and
intrinsics (:func:`keyframe_camera`), which reproduces that keyframe's view geometry exactly.

Backends:
  ``"raycast"`` (default): :mod:`viewers.raycast_renderer`, Open3D ray casting + numpy. Chosen as
      the default because it is exact (one ray through each OpenCV pixel centre, the project's own
      pinhole convention, z-depth out), bit-for-bit deterministic, needs no GPU / Vulkan / EGL
      (cannot abort or hang the process), culls back faces (rooms open up from above) and is
      fast enough: 0.1 / 0.26 / 0.39 s at 320x240 / 640x480 / 960x720 for a 39k-triangle room on
      2 busy cores, 5-18x faster than the Open3D backend (``scripts/bench_render.py``).
  ``"open3d"``: :mod:`viewers.o3d_renderer`, Open3D's ``OffscreenRenderer`` (Filament), probed in
      a subprocess first and run in a child process with a timeout (it deadlocked in ~1 of 6
      processes here); raises :class:`InputError` where it is unavailable or keeps failing.
      Same pixels as ``raycast`` without culling (mean |RGB| difference 0.5-1.6 levels).
  ``"auto"``: ``"open3d"`` where the probe succeeds and the render completes, else ``"raycast"``.

Example:
    >>> fb = render_map("run/map/mesh.ply", "run/render/map.png", trajectory=T_wc_all,
    ...                 keyframes=KeyframeCameras(kfs.T_wc, kfs.intrinsics, kfs.image_size))
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh, Points
from viewers.geometry_io import load_geometry
from viewers.image_io import write_png
from viewers.overlay import (OverlayStyle, default_frustum_depth, draw_segments, frustum_segments,
                             polyline_segments)
from viewers.raycast_renderer import FrameBuffer, RasterConfig, render_mesh, render_points
from viewers.render_camera import (OVERVIEW_AZIMUTH_DEG, OVERVIEW_ELEVATION_DEG, OVERVIEW_FOV_DEG,
                                   RenderCamera, estimate_up, mean_view_direction, overview_camera)

BACKENDS = ("raycast", "open3d", "auto")
FRAME_PERCENTILE = 0.5  # framing ignores the 0.5% most extreme vertices on each side (floaters)


@dataclass
class KeyframeCameras:
    """Cameras to draw as frustums.

    Attributes:
        T_wc: (K, 4, 4). intrinsics: (K, 4) or (4,). image_size: (H, W) of those intrinsics.
    """

    T_wc: np.ndarray
    intrinsics: np.ndarray
    image_size: tuple[int, int]


@dataclass
class MapRenderConfig:
    """Options of :func:`render_map`."""

    width: int = 960  # overview image size (a given camera brings its own)
    height: int = 720
    elevation_deg: float = OVERVIEW_ELEVATION_DEG  # 90: bird's-eye
    azimuth_deg: float = OVERVIEW_AZIMUTH_DEG
    fov_deg: float = OVERVIEW_FOV_DEG
    backend: str = "raycast"  # see the module docstring
    frustum_depth: float | None = None  # None: a fraction of the trajectory extent
    raster: RasterConfig = field(default_factory=RasterConfig)
    overlay: OverlayStyle = field(default_factory=OverlayStyle)


def keyframe_camera(T_wc: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int]) -> RenderCamera:
    """The camera of a keyframe: its pose ``T_wc (4, 4)``, intrinsics ``(4,)`` and ``(H, W)``."""
    H, W = image_size
    return RenderCamera(T_wc, intrinsics, width=W, height=H)


def choose_backend(name: str) -> str:
    """Resolve ``"auto"``; check the name."""
    if name not in BACKENDS:
        raise InputError(f"unknown render backend '{name}'; choose from {', '.join(BACKENDS)}")
    if name == "auto":
        from viewers.o3d_renderer import offscreen_available

        return "open3d" if offscreen_available() else "raycast"
    return name


def _coords(geometry: Mesh | Points) -> np.ndarray:
    return geometry.vertices if isinstance(geometry, Mesh) else geometry.points


def _positions(trajectory: np.ndarray | None) -> np.ndarray | None:
    if trajectory is None:
        return None
    a = np.asarray(trajectory, np.float64)
    if a.ndim == 3 and a.shape[1:] == (4, 4):
        return a[:, :3, 3]
    if a.ndim == 2 and a.shape[1] == 3:
        return a
    raise InputError(f"trajectory: expected (N, 4, 4) poses or (N, 3) positions, got {a.shape}")


def default_camera(geometry: Mesh | Points, config: MapRenderConfig | None = None,
                   trajectory: np.ndarray | None = None, keyframes: KeyframeCameras | None = None) -> RenderCamera:
    """The overview camera framing the geometry (robust box) and every camera centre."""
    cfg = config or MapRenderConfig()
    X = _coords(geometry)
    lo = np.percentile(X, FRAME_PERCENTILE, axis=0)
    hi = np.percentile(X, 100 - FRAME_PERCENTILE, axis=0)
    poses = []
    if keyframes is not None:
        poses.append(np.asarray(keyframes.T_wc, np.float64).reshape(-1, 4, 4))
    if trajectory is not None and np.asarray(trajectory).ndim == 3:
        poses.append(np.asarray(trajectory, np.float64))
    pos = _positions(trajectory)
    centres = [p for p in ([pos] if pos is not None else []) + [T[:, :3, 3] for T in poses]]
    if centres:
        c = np.concatenate(centres)
        lo, hi = np.minimum(lo, c.min(0)), np.maximum(hi, c.max(0))
    T_all = np.concatenate(poses) if poses else None
    up = estimate_up(T_all)
    return overview_camera(lo, hi, cfg.width, cfg.height, up=up, forward=mean_view_direction(T_all, up),
                           elevation_deg=cfg.elevation_deg, azimuth_deg=cfg.azimuth_deg, fov_deg=cfg.fov_deg)


def render_geometry(geometry: Mesh | Points, cam: RenderCamera, config: MapRenderConfig | None = None,
                    viewpoints: np.ndarray | None = None) -> FrameBuffer:
    """Render a mesh or point cloud with the configured backend (no overlay)."""
    cfg = config or MapRenderConfig()
    backend = choose_backend(cfg.backend)
    if backend == "open3d":
        from viewers.o3d_renderer import render_open3d

        try:
            return render_open3d(geometry, cam, cfg.raster)
        except InputError as e:
            if cfg.backend != "auto":
                raise
            warnings.warn(f"{e}; falling back to the ray-casting renderer", RuntimeWarning, stacklevel=2)
    if isinstance(geometry, Mesh):
        return render_mesh(geometry, cam, cfg.raster)
    return render_points(geometry, cam, cfg.raster, viewpoints=viewpoints)


def render_map(
    geometry: Mesh | Points | str | os.PathLike,
    out_png: str | os.PathLike | None = None,
    camera: RenderCamera | None = None,
    trajectory: np.ndarray | None = None,
    keyframes: KeyframeCameras | None = None,
    config: MapRenderConfig | None = None,
) -> FrameBuffer:
    """Render a map (mesh or point cloud) with the camera trajectory and keyframe frustums.

    Args:
        geometry: a :class:`Mesh` / :class:`Points` or a ``.ply`` / ``.glb`` / ``.obj`` path.
        out_png: where to write the PNG (atomically); None: only return the image.
        camera: the view; None: :func:`default_camera` (overview from above).
        trajectory: camera path to draw as a polyline, ``(N, 4, 4)`` T_wc or ``(N, 3)`` positions.
        keyframes: cameras to draw as frustums.
        config: :class:`MapRenderConfig`.
    Returns:
        the :class:`FrameBuffer` (RGB with the overlay, z-depth of the geometry).
    Raises:
        InputError: missing / empty / unreadable map file, bad trajectory shape, unknown backend.
    """
    cfg = config or MapRenderConfig()
    geom = load_geometry(geometry) if isinstance(geometry, (str, os.PathLike)) else geometry
    if isinstance(geom, Mesh) and geom.is_empty or isinstance(geom, Points) and len(geom) == 0:
        raise InputError("render_map: the geometry is empty")
    pos = _positions(trajectory)
    cam = camera or default_camera(geom, cfg, trajectory, keyframes)
    viewpoints = None
    if keyframes is not None:
        viewpoints = np.asarray(keyframes.T_wc, np.float64).reshape(-1, 4, 4)[:, :3, 3]
    elif pos is not None:
        viewpoints = pos
    fb = render_geometry(geom, cam, cfg, viewpoints=viewpoints)
    X = _coords(geom)
    scene_size = float(np.linalg.norm(X.max(0) - X.min(0)))
    if keyframes is not None and len(keyframes.T_wc):
        depth = cfg.frustum_depth or default_frustum_depth(keyframes.T_wc, scene_size)
        segs, cols = frustum_segments(keyframes.T_wc, keyframes.intrinsics, keyframes.image_size, depth)
        draw_segments(fb, cam, segs, cols, cfg.overlay)
    if pos is not None:
        segs, cols = polyline_segments(pos)
        draw_segments(fb, cam, segs, cols, cfg.overlay)
    if out_png is not None:
        write_png(out_png, fb.rgb)
    return fb
