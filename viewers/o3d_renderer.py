"""Optional backend: Open3D's ``OffscreenRenderer`` (Filament; here Vulkan on llvmpipe).

Two failure modes make it unsafe to call in-process, so every render runs in a child process
(:mod:`viewers.o3d_worker`) with a timeout:

* without a usable Vulkan / EGL device, creating an ``OffscreenRenderer`` ABORTS the process
  (SIGABRT, not catchable; docs/library_notes.md), and two live renderers in one process abort at exit;
* measured here (Open3D 0.20, llvmpipe, 2 busy cores): ``render_to_image`` never returned in about
  1 of 6 fresh processes (64x48 to 800x600 alike), a deadlock rather than slowness.

:func:`offscreen_available` probes once per process (cached). A render that times out is retried
(``RENDER_RETRIES``); if it still fails, :class:`InputError` says so and suggests the ray-casting
backend. Post-processing is off and the material unlit, so colours are the vertex colours.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh, Points
from viewers.raycast_renderer import FrameBuffer, RasterConfig
from viewers.render_camera import RenderCamera

PROBE_TIMEOUT_S = 60.0  # the probe normally takes ~3 s (Open3D import + a 16x16 render)
RENDER_TIMEOUT_S = 60.0  # one child render: import ~3 s + ~0.3-2.5 s per 640x480 frame here
RENDER_RETRIES = 2  # extra attempts after a timeout (the deadlock is random, ~1 in 6)
_PROBE_CODE = (
    "import open3d as o3d\n"
    "r = o3d.visualization.rendering.OffscreenRenderer(16, 16)\n"
    "r.render_to_image()\n"
    "print('OFFSCREEN_OK')\n"
)
_available: bool | None = None


def _child_env() -> dict:
    """Environment of the child processes: this checkout importable."""
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def offscreen_available() -> bool:
    """True when an Open3D ``OffscreenRenderer`` renders here (probed once, in a subprocess)."""
    global _available
    if _available is None:
        for _ in range(1 + RENDER_RETRIES):
            try:
                r = subprocess.run([sys.executable, "-c", _PROBE_CODE], capture_output=True, text=True,
                                   timeout=PROBE_TIMEOUT_S, env=_child_env())
            except subprocess.TimeoutExpired:
                continue  # the random deadlock: try again
            except OSError:
                break
            _available = r.returncode == 0 and "OFFSCREEN_OK" in r.stdout
            break
        _available = bool(_available)
    return _available


def render_open3d(
    geometry: Mesh | Points,
    cam: RenderCamera,
    config: RasterConfig | None = None,
    timeout_s: float = RENDER_TIMEOUT_S,
    retries: int = RENDER_RETRIES,
) -> FrameBuffer:
    """Render a mesh or point cloud with Open3D's ``OffscreenRenderer`` in a child process.

    Args:
        geometry: :class:`Mesh` or :class:`Points`.
        cam: the camera.
        config: :class:`RasterConfig` (``background``, ``point_px``, ``uncoloured`` are used;
            ``shading`` and ``cull_backfaces`` are not: Filament draws both faces, unlit).
        timeout_s: limit of one attempt; retries: attempts after a timeout.
    Returns:
        :class:`FrameBuffer` (z-depth from the depth buffer, ``inf`` on the background).
    Raises:
        InputError: no offscreen rendering here, the child failed or kept timing out, empty geometry.
    """
    cfg = config or RasterConfig()
    if isinstance(geometry, Mesh) and geometry.is_empty or isinstance(geometry, Points) and len(geometry) == 0:
        raise InputError("render_open3d: the geometry is empty")
    if not offscreen_available():
        raise InputError("Open3D offscreen rendering is not available here (no Vulkan/EGL); use backend='raycast'")
    grey = np.asarray(cfg.uncoloured, np.uint8)
    if isinstance(geometry, Mesh):
        arrays = {"vertices": geometry.vertices, "faces": geometry.faces,
                  "colors": geometry.vertex_colors if geometry.vertex_colors is not None else np.tile(grey, (len(geometry.vertices), 1))}
    else:
        arrays = {"vertices": geometry.points,
                  "colors": geometry.colors if geometry.colors is not None else np.tile(grey, (len(geometry), 1))}
    arrays.update(T_cw=cam.T_cw, K=cam.K, size=np.array([cam.width, cam.height]),
                  background=np.asarray(cfg.background, np.float64), point_px=np.array(float(cfg.point_px or 2)))
    with tempfile.TemporaryDirectory(prefix="stvo_o3d_") as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, **arrays)
        last = ""
        for _ in range(1 + max(int(retries), 0)):
            try:
                r = subprocess.run([sys.executable, "-m", "viewers.o3d_worker", str(src), str(dst)],
                                   capture_output=True, text=True, timeout=timeout_s, env=_child_env())
            except subprocess.TimeoutExpired:
                last = f"timed out after {timeout_s:g} s"
                continue
            if r.returncode != 0 or not dst.is_file():
                tail = (r.stderr or "").strip().splitlines()[-1:] or [""]
                raise InputError(f"Open3D offscreen rendering failed (exit code {r.returncode}: {tail[0]}); "
                                 "use backend='raycast'")
            with np.load(dst) as z:
                return FrameBuffer(z["rgb"].copy(), z["depth"].copy())
    raise InputError(f"Open3D offscreen rendering {last} ({1 + max(int(retries), 0)} attempts); use backend='raycast'")
