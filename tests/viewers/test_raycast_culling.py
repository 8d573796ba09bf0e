"""Back-face culled ray casting (one list_intersections call) against a brute-force numpy reference."""
from __future__ import annotations

import numpy as np
import trimesh

from stvo.geom.mesh_types import Mesh
from viewers.raycast_renderer import RasterConfig, render_mesh
from viewers.render_camera import RenderCamera, look_at

W, H = 96, 72
K = np.array([70.0, 66.0, 47.3, 35.8])
EXACT = RasterConfig(shading=0.0, background=(0, 0, 0))


def _nearest_front_hits(V, F, origin, dirs, cull: bool):
    """Reference: every ray against every triangle (Moeller-Trumbore, float64); the nearest hit
    whose triangle faces the ray (any facing without culling). Returns t (P,) and face (P,) (-1: none)."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a  # (T, 3)
    n = np.cross(e1, e2)
    p = np.cross(dirs[:, None, :], e2[None])  # (P, T, 3)
    det = np.einsum("ptk,tk->pt", p, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = origin - a  # (T, 3)
        u = np.einsum("ptk,tk->pt", p, s) * inv
        q = np.cross(s, e1)  # (T, 3)
        v = np.einsum("pk,tk->pt", dirs, q) * inv
        t = np.einsum("tk,tk->t", e2, q)[None] * inv
    ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    if cull:
        ok &= np.einsum("pk,tk->pt", dirs, n) < 0
    t = np.where(ok, t, np.inf)
    f = np.argmin(t, axis=1)
    tmin = t[np.arange(len(t)), f]
    return tmin, np.where(np.isfinite(tmin), f, -1)


def _scene() -> Mesh:
    """A room (faces inward, as a TSDF mesh), a box inside it (faces outward) and a thin panel whose
    front face lies 1e-7 of the scene size behind the room's near wall (seen through from outside)."""
    room = trimesh.creation.box(bounds=[[-2.0, -1.5, -2.0], [2.0, 1.5, 2.0]])
    inner = trimesh.creation.box(bounds=[[-0.6, -0.4, -0.5], [0.3, 0.5, 0.6]])
    panel = trimesh.creation.box(bounds=[[-1.5, -1.0, -2.0 + 6e-7], [-0.5, 0.0, -1.9]])
    V = np.concatenate([room.vertices, inner.vertices, panel.vertices])
    F = np.concatenate([room.faces[:, ::-1], inner.faces + len(room.vertices),
                        panel.faces + len(room.vertices) + len(inner.vertices)])
    rng = np.random.default_rng(5)
    return Mesh(V, F, rng.integers(0, 256, (len(V), 3)).astype(np.uint8))


def test_culled_render_equals_the_brute_force_nearest_front_face():
    mesh = _scene()
    eye = np.array([-0.9, -0.8, -3.5])  # outside the room, looking in through the near wall
    cam = RenderCamera(look_at(eye, np.array([0.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])), K, W, H)
    d = cam.ray_directions()
    for cull in (True, False):
        fb = render_mesh(mesh, cam, RasterConfig(shading=0.0, background=(0, 0, 0), cull_backfaces=cull))
        t_ref, f_ref = _nearest_front_hits(mesh.vertices, mesh.faces, cam.T_wc[:3, 3], d, cull)
        hit = f_ref >= 0
        assert hit.mean() > 0.9
        same = fb.mask.reshape(-1) == hit
        assert same.mean() >= 0.999  # a ray exactly through an edge may go either way
        both = hit & fb.mask.reshape(-1)
        np.testing.assert_allclose(fb.depth.reshape(-1)[both], t_ref[both], rtol=1e-5)
    # culled: the panel just behind the near wall's back face is seen (re-casting from past the
    # back face would step over it), and the inner box hides the far wall
    t_ref, f_ref = _nearest_front_hits(mesh.vertices, mesh.faces, cam.T_wc[:3, 3], d, True)
    panel = f_ref >= 24
    assert panel.sum() > 50
    fb = render_mesh(mesh, cam, EXACT)
    np.testing.assert_allclose(fb.depth.reshape(-1)[panel], t_ref[panel], rtol=1e-5)
