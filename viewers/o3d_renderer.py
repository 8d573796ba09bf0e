"""Optional GPU-style backend: Open3D's ``OffscreenRenderer`` (Filament; here Vulkan on llvmpipe).

Without a usable Vulkan / EGL device, creating an ``OffscreenRenderer`` ABORTS the process (SIGABRT,
not catchable, LIBRARY_NOTES), so :func:`offscreen_available` first tries it in a subprocess and
caches the answer for the life of the process. Two live renderers in one process abort at exit,
so one renderer is kept and reused (re-created only when the image size changes, after deleting
the old one). Post-processing is off and the material unlit, so colours are the vertex colours.
"""
from __future__ import annotations

import gc
import os
import subprocess
import sys

import numpy as np

from stvo.errors import InputError
from stvo_map.geometry import Mesh, Points
from viewers.raycast_renderer import FrameBuffer, RasterConfig
from viewers.render_camera import RenderCamera

PROBE_TIMEOUT_S = 60.0  # the probe normally takes ~1 s (LIBRARY_NOTES: init < 1 s)
# Filament puts pixel centres at +0.5 (pixel edges at integers); OpenCV centres are at integers
FILAMENT_PIXEL_OFFSET = 0.5
_PROBE_CODE = (
    "import open3d as o3d\n"
    "r = o3d.visualization.rendering.OffscreenRenderer(16, 16)\n"
    "r.render_to_image()\n"
    "print('OFFSCREEN_OK')\n"
)
_available: bool | None = None
_renderer = None
_renderer_size: tuple[int, int] | None = None


def offscreen_available() -> bool:
    """True when an Open3D ``OffscreenRenderer`` can be created here (probed once, in a subprocess)."""
    global _available
    if _available is None:
        try:
            r = subprocess.run([sys.executable, "-c", _PROBE_CODE], capture_output=True, text=True,
                               timeout=PROBE_TIMEOUT_S, env=dict(os.environ))
            _available = r.returncode == 0 and "OFFSCREEN_OK" in r.stdout
        except (OSError, subprocess.SubprocessError):
            _available = False
    return _available


def _get_renderer(width: int, height: int):
    """The process's one ``OffscreenRenderer`` of this size."""
    global _renderer, _renderer_size
    import open3d as o3d

    if _renderer is not None and _renderer_size != (width, height):
        _renderer.scene.clear_geometry()
        _renderer = None
        gc.collect()  # the old renderer must be gone before a new one is made
    if _renderer is None:
        _renderer = o3d.visualization.rendering.OffscreenRenderer(width, height)
        _renderer.scene.view.set_post_processing(False)
        _renderer_size = (width, height)
    return _renderer


def render_open3d(geometry: Mesh | Points, cam: RenderCamera, config: RasterConfig | None = None) -> FrameBuffer:
    """Render a mesh or point cloud with Open3D's ``OffscreenRenderer`` (unlit vertex colours).

    Args:
        geometry: :class:`Mesh` or :class:`Points`.
        cam: the camera.
        config: :class:`RasterConfig` (``background``, ``point_px``, ``uncoloured`` are used;
            ``shading`` and ``cull_backfaces`` are not: this backend draws what Filament draws).
    Returns:
        :class:`FrameBuffer` (z-depth from the depth buffer, ``inf`` on the background).
    Raises:
        InputError: no offscreen rendering here (see :func:`offscreen_available`), empty geometry.
    """
    import open3d as o3d

    cfg = config or RasterConfig()
    if not offscreen_available():
        raise InputError("Open3D offscreen rendering is not available here (no Vulkan/EGL); use backend='raycast'")
    mat = o3d.visualization.rendering.MaterialRecord()
    mat.shader = "defaultUnlit"
    grey = np.asarray(cfg.uncoloured, np.float64) / 255.0
    if isinstance(geometry, Mesh):
        if geometry.is_empty:
            raise InputError("render_open3d: the mesh is empty")
        g = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(geometry.vertices),
                                      o3d.utility.Vector3iVector(geometry.faces.astype(np.int32)))
        c = np.tile(grey, (len(geometry.vertices), 1)) if geometry.vertex_colors is None else geometry.vertex_colors / 255.0
        g.vertex_colors = o3d.utility.Vector3dVector(c)
    else:
        if len(geometry) == 0:
            raise InputError("render_open3d: the point cloud is empty")
        g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(geometry.points))
        c = np.tile(grey, (len(geometry), 1)) if geometry.colors is None else geometry.colors / 255.0
        g.colors = o3d.utility.Vector3dVector(c)
        mat.point_size = float(cfg.point_px or 2)  # Filament: no automatic size
    r = _get_renderer(cam.width, cam.height)
    r.scene.clear_geometry()
    r.scene.set_background(np.append(np.asarray(cfg.background, np.float64) / 255.0, 1.0).astype(np.float32))
    r.scene.add_geometry("map", g, mat)
    K = cam.K.copy()
    K[0, 2] += FILAMENT_PIXEL_OFFSET
    K[1, 2] += FILAMENT_PIXEL_OFFSET
    r.setup_camera(K, cam.T_cw, cam.width, cam.height)
    rgb = np.ascontiguousarray(np.asarray(r.render_to_image())[..., :3]).astype(np.uint8)
    depth = np.asarray(r.render_to_depth_image(z_in_view_space=True)).astype(np.float32)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).astype(np.float32)
    r.scene.clear_geometry()
    return FrameBuffer(rgb, depth)
