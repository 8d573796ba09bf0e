"""Child process of :mod:`viewers.o3d_renderer`: one Open3D ``OffscreenRenderer`` render.

Usage (internal): ``python -m viewers.o3d_worker IN.npz OUT.npz``. ``IN.npz`` holds ``vertices``,
optional ``faces`` (absent: a point cloud), ``colors`` (uint8 RGB), ``T_cw``, ``K`` (3x3, OpenCV
pixel centres), ``size`` (W, H), ``background`` (RGB 0-255), ``point_px``; ``OUT.npz`` gets
``rgb`` (H, W, 3) uint8 and ``depth`` (H, W) float32 z-depth (``inf`` on the background).
"""
from __future__ import annotations

import sys

import numpy as np

# Filament's pixel centres are at +0.5 (edges at integers); OpenCV's are at integers
FILAMENT_PIXEL_OFFSET = 0.5


def render(src: str, dst: str) -> None:
    import open3d as o3d

    R = o3d.visualization.rendering
    with np.load(src) as z:
        a = {k: z[k] for k in z.files}
    W, H = (int(v) for v in a["size"])
    mat = R.MaterialRecord()
    mat.shader = "defaultUnlit"
    colors = a["colors"].astype(np.float64) / 255.0
    if "faces" in a:
        g = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(a["vertices"]),
                                      o3d.utility.Vector3iVector(a["faces"].astype(np.int32)))
        g.vertex_colors = o3d.utility.Vector3dVector(colors)
    else:
        g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a["vertices"]))
        g.colors = o3d.utility.Vector3dVector(colors)
        mat.point_size = float(a["point_px"])
    r = R.OffscreenRenderer(W, H)  # the only renderer of this process
    r.scene.view.set_post_processing(False)  # exact colours (docs/library_notes.md)
    r.scene.set_background(np.append(a["background"] / 255.0, 1.0).astype(np.float32))
    r.scene.add_geometry("map", g, mat)
    K = a["K"].copy()
    K[0, 2] += FILAMENT_PIXEL_OFFSET
    K[1, 2] += FILAMENT_PIXEL_OFFSET
    r.setup_camera(K, a["T_cw"], W, H)
    rgb = np.ascontiguousarray(np.asarray(r.render_to_image())[..., :3]).astype(np.uint8)
    depth = np.asarray(r.render_to_depth_image(z_in_view_space=True)).astype(np.float32)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf).astype(np.float32)
    np.savez(dst, rgb=rgb, depth=depth)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m viewers.o3d_worker IN.npz OUT.npz")
    render(sys.argv[1], sys.argv[2])
