"""Exact headless renderer in numpy + Open3D ray casting (no GPU, no window system, deterministic).

* meshes: one ray per pixel centre (OpenCV convention, ``t`` = z-depth) through
  ``o3d.t.geometry.RaycastingScene``; colours are the vertex colours interpolated with the hit's
  barycentric coordinates, optionally shaded by the angle to the viewing ray (a head light);
  back faces can be culled (rays continue through them), which opens a room mesh seen from
  outside like a doll's house - TSDF meshes face the free space the cameras looked from. With
  culling, one ``list_intersections`` call gives every hit along each ray and the nearest
  front-facing one is kept. It replaced re-casting the rays from just past each back face (up to
  8 times): on a 33k-triangle TSDF mesh of TartanAir P000, 9 overviews at 960x720 and 3 keyframe
  views gave the same images but at 20 of 12.9 million pixels, where the re-cast had stepped over
  (or through an edge past) the nearer front face, at the same speed (0.96x the time).
* point clouds: a z-buffer of square splats (nearest point wins per pixel).

Both return a :class:`FrameBuffer` (colour + z-depth) that the trajectory overlay depth-tests against.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stvo.errors import InputError
from stvo.geom.mesh_types import Mesh, Points
from viewers.render_camera import RenderCamera

BACKGROUND = (255, 255, 255)  # RGB of pixels that see nothing (white: maps go into documents)
UNCOLOURED = (180, 180, 180)  # RGB of geometry without colours (the exporters' grey)
SHADING = 0.35  # share of the colour modulated by |cos| of the viewing angle (0 = exact colours)
MAX_POINT_PX = 8  # largest automatic splat side (pixels)
POINT_COVER = 1.5  # automatic splat side = 1.5 x the projected point spacing: closes the gaps
SPACING_SAMPLE = 2000  # points sampled to measure the point spacing
SPACING_PERCENTILE = 75  # spacing quantile: rows of points seen at grazing angles are sparser
NORMAL_NEIGHBOURS = 16  # k of the k-nearest-neighbour normal estimate of point clouds


@dataclass
class RasterConfig:
    """Options of the ray-casting / z-buffer renderer."""

    background: tuple[int, int, int] = BACKGROUND  # RGB
    shading: float = SHADING  # 0: vertex colours exactly; 1: fully modulated by |cos|
    cull_backfaces: bool = True  # skip triangles (and oriented points) facing away from the camera
    point_px: int | None = None  # splat side of point clouds in pixels; None: from the point spacing
    uncoloured: tuple[int, int, int] = field(default=UNCOLOURED)


@dataclass
class FrameBuffer:
    """A rendered view.

    Attributes:
        rgb: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 z-depth, ``inf`` where nothing was hit.
    """

    rgb: np.ndarray
    depth: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels that see geometry."""
        return np.isfinite(self.depth)


def _blank(cam: RenderCamera, cfg: RasterConfig) -> FrameBuffer:
    rgb = np.empty((cam.height, cam.width, 3), np.uint8)
    rgb[:] = np.asarray(cfg.background, np.uint8)
    return FrameBuffer(rgb, np.full((cam.height, cam.width), np.inf, np.float32))


def _shade(colour: np.ndarray, cos: np.ndarray, strength: float) -> np.ndarray:
    """Modulate ``colour (P, 3)`` float by ``(1 - s) + s |cos|``."""
    if strength <= 0:
        return colour
    return colour * ((1.0 - strength) + strength * np.abs(cos))[:, None]


def render_mesh(mesh: Mesh, cam: RenderCamera, config: RasterConfig | None = None) -> FrameBuffer:
    """Render a triangle mesh by ray casting.

    Args:
        mesh: world-frame mesh with optional ``(V, 3)`` uint8 vertex colours.
        cam: the camera.
        config: :class:`RasterConfig`.
    Returns:
        :class:`FrameBuffer` with the z-depth of the first (front-facing, if culling) hit.
    Raises:
        InputError: empty mesh.
    """
    import open3d as o3d

    cfg = config or RasterConfig()
    if mesh.is_empty:
        raise InputError("render_mesh: the mesh is empty")
    V = mesh.vertices
    F = mesh.faces
    colours = (np.tile(np.asarray(cfg.uncoloured, np.float64), (len(V), 1)) if mesh.vertex_colors is None
               else mesh.vertex_colors.astype(np.float64))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    tri = V[F]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)

    d = cam.ray_directions()  # (P, 3), t = z-depth
    P = len(d)
    rays = o3d.core.Tensor(np.concatenate([np.broadcast_to(cam.T_wc[:3, 3], (P, 3)), d], 1).astype(np.float32))
    hit_t = np.full(P, np.inf)
    hit_f = np.full(P, -1, np.int64)
    hit_b = np.zeros((P, 2))
    if cfg.cull_backfaces:  # every hit of every ray; the nearest front-facing one per ray wins
        res = scene.list_intersections(rays)
        rid = res["ray_ids"].numpy().astype(np.int64)  # (I,) ray of each intersection
        pid = res["primitive_ids"].numpy().astype(np.int64)
        front = np.einsum("ij,ij->i", normals[pid], d[rid]) < 0
        rid, pid = rid[front], pid[front]
        t = res["t_hit"].numpy()[front].astype(np.float64)
        uv = res["primitive_uvs"].numpy()[front].astype(np.float64)
        order = np.lexsort((t, rid))  # by ray, then by distance
        first = order[np.r_[True, rid[order][1:] != rid[order][:-1]]] if len(order) else order
    else:  # the nearest hit, whichever way it faces
        res = scene.cast_rays(rays)
        pid = res["primitive_ids"].numpy().astype(np.int64)
        first = np.nonzero(pid != o3d.t.geometry.RaycastingScene.INVALID_ID)[0]
        rid = np.arange(P)
        t = res["t_hit"].numpy().astype(np.float64)
        uv = res["primitive_uvs"].numpy().astype(np.float64)
    hit_t[rid[first]], hit_f[rid[first]], hit_b[rid[first]] = t[first], pid[first], uv[first]

    fb = _blank(cam, cfg)
    ok = np.nonzero(hit_f >= 0)[0]
    if len(ok):
        f = F[hit_f[ok]]
        b1, b2 = hit_b[ok, 0:1], hit_b[ok, 1:2]
        col = (1.0 - b1 - b2) * colours[f[:, 0]] + b1 * colours[f[:, 1]] + b2 * colours[f[:, 2]]
        dn = d[ok] / np.linalg.norm(d[ok], axis=1, keepdims=True)
        col = _shade(col, np.einsum("ij,ij->i", normals[hit_f[ok]], dn), cfg.shading)
        fb.rgb.reshape(-1, 3)[ok] = np.clip(np.rint(col), 0, 255).astype(np.uint8)
        fb.depth.reshape(-1)[ok] = hit_t[ok]
    return fb


def point_normals(points: np.ndarray, viewpoints: np.ndarray) -> np.ndarray:
    """Unit normals ``(N, 3)`` of a point cloud, oriented towards the nearest viewpoint.

    Args:
        points: (N, 3). viewpoints: (M, 3) camera centres the points were seen from.
    """
    import open3d as o3d
    from scipy.spatial import cKDTree

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_NEIGHBOURS))
    n = np.asarray(pcd.normals)
    vp = np.asarray(viewpoints, np.float64).reshape(-1, 3)
    _, nearest = cKDTree(vp).query(points)
    flip = np.einsum("ij,ij->i", n, vp[nearest] - points) < 0
    n[flip] *= -1
    return n


def auto_point_px(X: np.ndarray, z: np.ndarray, cam: RenderCamera) -> int:
    """Splat side (pixels) that closes the gaps between neighbouring points ``X (N, 3)`` whose
    camera z-depths are ``z (N,)``: ``POINT_COVER`` x the 75th-percentile spacing projected at the median depth."""
    from scipy.spatial import cKDTree

    front = z > 0
    if front.sum() < 2:
        return 1
    rng = np.random.default_rng(0)  # deterministic subsample
    idx = rng.choice(len(X), min(len(X), SPACING_SAMPLE), replace=False)
    dist, _ = cKDTree(X).query(X[idx], k=2)
    spacing = float(np.percentile(dist[:, 1], SPACING_PERCENTILE))
    px = POINT_COVER * spacing * cam.intrinsics[0] / float(np.median(z[front]))
    return int(np.clip(np.ceil(px), 1, MAX_POINT_PX))


def render_points(points: Points, cam: RenderCamera, config: RasterConfig | None = None,
                  viewpoints: np.ndarray | None = None) -> FrameBuffer:
    """Render a point cloud as ``point_px`` square splats with a z-buffer.

    Args:
        points: world-frame points with optional colours.
        cam: the camera.
        config: :class:`RasterConfig`.
        viewpoints: (M, 3) camera centres; with ``cull_backfaces`` the points whose estimated
            normal (oriented towards the nearest viewpoint) faces away from ``cam`` are skipped.
    Returns:
        :class:`FrameBuffer`.
    Raises:
        InputError: empty point cloud.
    """
    cfg = config or RasterConfig()
    if len(points) == 0:
        raise InputError("render_points: the point cloud is empty")
    X = points.points
    colours = (np.tile(np.asarray(cfg.uncoloured, np.uint8), (len(X), 1)) if points.colors is None else points.colors)
    fb = _blank(cam, cfg)
    if cfg.cull_backfaces and viewpoints is not None and len(viewpoints) and len(X) >= NORMAL_NEIGHBOURS:
        n = point_normals(X, viewpoints)
        facing = np.einsum("ij,ij->i", n, cam.T_wc[:3, 3] - X) > 0
        X, colours = X[facing], colours[facing]
    u, v, z = cam.project(X)
    r = max(int(cfg.point_px), 1) if cfg.point_px else auto_point_px(X, z, cam)
    # splat offsets centred on the projected point
    off = np.arange(r) - (r - 1) / 2.0
    ou, ov = np.meshgrid(off, off)
    ui = np.rint(u[:, None] + ou.reshape(1, -1))
    vi = np.rint(v[:, None] + ov.reshape(1, -1))
    ok = (z[:, None] > 0) & (ui >= 0) & (ui < cam.width) & (vi >= 0) & (vi < cam.height)
    src = np.nonzero(ok)[0]
    if len(src) == 0:
        return fb
    pix = (vi[ok] * cam.width + ui[ok]).astype(np.int64)
    zz = z[src]
    order = np.lexsort((zz, pix))  # by pixel, then nearest first
    pix, zz, src = pix[order], zz[order], src[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    fb.rgb.reshape(-1, 3)[pix[first]] = colours[src[first]]
    fb.depth.reshape(-1)[pix[first]] = zz[first]
    return fb
