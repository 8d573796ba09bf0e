"""Procedural scene layouts for the synthetic generator: a room or a corridor with objects.

World frame (metres): **x right, y down, z forward** (OpenCV-like, gravity along +y), floor at
``y = 0``, ceiling at ``y = -height``. A camera with identity rotation looks horizontally along +z.

Every scene has a *free zone*, an axis-aligned box where the camera may move; objects (boxes,
spheres, cylinders, slanted panels) are placed so that their horizontal footprint stays at least
``clearance`` away from it, and never overlap each other. Cameras inside the free zone therefore
never come closer than ``clearance`` to any geometry (checked again with exact point-to-mesh
distances by the generator).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

SCENES = ("room", "corridor")
CLEARANCE = 0.3  # metres between the camera free zone and any object (DROID's MIN_DEPTH is 0.2 m)
PLACEMENT_TRIES = 300  # rejection-sampling attempts per object
SPHERE_RESOLUTION = 24  # Open3D sphere tessellation (facets of ~7.5 degrees)
CYLINDER_RESOLUTION = 32  # Open3D cylinder sides
# Layout ranges (metres), chosen as typical indoor sizes: rooms of 4.5-7 m with 2.6-3.2 m ceilings,
# corridors 2.6-3.4 m wide and 14-22 m long.
ROOM_SIZE = ((4.5, 7.0), (2.6, 3.2), (4.5, 7.0))  # (x, height, z) ranges
CORRIDOR_SIZE = ((2.6, 3.4), (2.6, 3.0), (14.0, 22.0))
ROOM_MARGIN = 1.45  # walls to the camera free zone: leaves a ~1.15 m ring for objects
ROOM_CAMERA_HEIGHT = (1.0, 1.8)  # camera height above the floor (hand / head height)
CORRIDOR_CAMERA_HEIGHT = (1.1, 1.7)
CORRIDOR_LANE = 0.35  # lateral half-width of the camera lane in a corridor
CORRIDOR_END_MARGIN = 1.5  # free zone ends this far from the end walls
ROOM_OBJECTS = 12  # default object count of a room
CORRIDOR_OBJECT_SPACING = 1.2  # default: one object per this many metres of corridor
ROOM_MAX_FOOTPRINT = 0.65  # largest object footprint radius in a room
TILE_WALLS = (0.8, 2.0)  # texture tile size range (m) of floors, walls, ceilings
TILE_OBJECTS = (0.4, 1.2)  # texture tile size range (m) of objects


@dataclass
class SceneObject:
    """One textured primitive (world-frame triangle mesh plus its texture frame).

    Attributes:
        kind: ``floor``, ``ceiling``, ``wall``, ``box``, ``sphere``, ``cylinder`` or ``plane``.
        vertices: ``(V, 3)`` float64 world coordinates.
        faces: ``(F, 3)`` int64.
        R_wo: ``(3, 3)`` object-to-world rotation (texture coordinates use object axes).
        t_wo: ``(3,)`` object origin in the world.
        texture: index into the texture list.
        tile_m: world size (metres) of one texture tile.
    """

    kind: str
    vertices: np.ndarray
    faces: np.ndarray
    R_wo: np.ndarray
    t_wo: np.ndarray
    texture: int = 0
    tile_m: float = 1.0


@dataclass
class Scene:
    """A scene: objects, camera free zone, light."""

    kind: str
    objects: list[SceneObject]
    free_min: np.ndarray  # (3,) corner of the camera free zone
    free_max: np.ndarray  # (3,)
    bounds_min: np.ndarray  # (3,) inner extent of the room / corridor
    bounds_max: np.ndarray
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2]))

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All objects as one mesh: ``vertices (V, 3)``, ``faces (F, 3)``, ``face_object (F,)``."""
        verts, faces, owner, n = [], [], [], 0
        for i, o in enumerate(self.objects):
            verts.append(o.vertices)
            faces.append(o.faces + n)
            owner.append(np.full(len(o.faces), i, np.int64))
            n += len(o.vertices)
        return np.concatenate(verts), np.concatenate(faces).astype(np.int64), np.concatenate(owner)


# ----------------------------------------------------------------------------------------------
# primitives in local coordinates
# ----------------------------------------------------------------------------------------------
_BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                       [2, 3, 7], [2, 7, 6], [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]], np.int64)


def _box(sx: float, sy: float, sz: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box centred at the origin."""
    x, y, z = sx / 2, sy / 2, sz / 2
    v = np.array([[-x, -y, -z], [x, -y, -z], [x, y, -z], [-x, y, -z],
                  [-x, -y, z], [x, -y, z], [x, y, z], [-x, y, z]], np.float64)
    return v, _BOX_FACES.copy()


def _quad(sx: float, sz: float) -> tuple[np.ndarray, np.ndarray]:
    """Square in the local x-z plane (normal along local y), centred at the origin."""
    x, z = sx / 2, sz / 2
    v = np.array([[-x, 0, -z], [x, 0, -z], [x, 0, z], [-x, 0, z]], np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def _o3d_arrays(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, np.float64).copy(), np.asarray(mesh.triangles, np.int64).copy()


def _sphere(r: float) -> tuple[np.ndarray, np.ndarray]:
    return _o3d_arrays(o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=SPHERE_RESOLUTION))


def _cylinder(r: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    v, f = _o3d_arrays(o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=h, resolution=CYLINDER_RESOLUTION))
    return v[:, [0, 2, 1]], f[:, [0, 2, 1]]  # Open3D's axis is z: make it y (vertical)


def _place(kind: str, local: tuple[np.ndarray, np.ndarray], R: np.ndarray, t: np.ndarray, texture: int,
           tile_m: float) -> SceneObject:
    v, f = local
    return SceneObject(kind, v @ R.T + t, f, R, np.asarray(t, np.float64), texture, tile_m)


# ----------------------------------------------------------------------------------------------
# layouts
# ----------------------------------------------------------------------------------------------
def _rect_distance(px: float, pz: float, lo: np.ndarray, hi: np.ndarray) -> float:
    """Horizontal distance from point (x, z) to the free-zone rectangle (0 inside)."""
    dx = max(lo[0] - px, 0.0, px - hi[0])
    dz = max(lo[2] - pz, 0.0, pz - hi[2])
    return float(np.hypot(dx, dz))


def _shell(size: np.ndarray, rng: np.random.Generator, tex: list[int]) -> list[SceneObject]:
    """Floor, ceiling and four walls of an ``(X, H, Z)`` box with one corner at (0, -H, 0)."""
    X, H, Z = size
    I = np.eye(3)
    rx = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # local y -> world z (walls facing z)
    rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # local y -> world -x (walls facing x)
    tile = lambda: float(rng.uniform(*TILE_WALLS))  # noqa: E731
    objs = [
        _place("floor", _quad(X, Z), I, np.array([X / 2, 0.0, Z / 2]), tex[0], tile()),
        _place("ceiling", _quad(X, Z), I, np.array([X / 2, -H, Z / 2]), tex[1], tile()),
        _place("wall", _quad(X, H), rx, np.array([X / 2, -H / 2, 0.0]), tex[2], tile()),
        _place("wall", _quad(X, H), rx, np.array([X / 2, -H / 2, Z]), tex[3], tile()),
        _place("wall", _quad(H, Z), rz, np.array([0.0, -H / 2, Z / 2]), tex[4], tile()),
        _place("wall", _quad(H, Z), rz, np.array([X, -H / 2, Z / 2]), tex[5], tile()),
    ]
    return objs


def _random_object(rng: np.random.Generator, r_max: float, H: float):
    """Sample an object's kind, local mesh, rotation, height, footprint radius.

    Size ranges (metres) are typical furniture / fixtures: boxes 0.3-1.0 wide and 0.3-1.6 tall,
    spheres of radius 0.2-0.5, cylinders of radius 0.1-0.35 (40% floor-to-ceiling pillars), panels
    0.6-1.4 wide tilted 20-70 degrees; all scaled down to fit ``r_max``.
    """
    kind = str(rng.choice(["box", "sphere", "cylinder", "plane"], p=[0.4, 0.2, 0.2, 0.2]))
    yaw = Rotation.from_euler("y", rng.uniform(0, 360), degrees=True).as_matrix()
    if kind == "box":
        sx, sz = rng.uniform(0.3, 1.0, 2) * min(1.0, r_max / 0.7)
        sy = rng.uniform(0.3, 1.6)
        r = 0.5 * np.hypot(sx, sz)
        return kind, _box(sx, sy, sz), yaw, -sy / 2, r
    if kind == "sphere":
        rad = rng.uniform(0.2, min(0.5, r_max))
        y = -rng.uniform(rad, H - rad - 0.1)  # resting on the floor up to just below the ceiling
        return kind, _sphere(rad), np.eye(3), y, rad
    if kind == "cylinder":
        rad = rng.uniform(0.1, min(0.35, r_max))
        h = H if rng.random() < 0.4 else rng.uniform(0.5, H - 0.2)  # pillars reach the ceiling
        return kind, _cylinder(rad, h), np.eye(3), -h / 2, rad
    w, h = rng.uniform(0.6, 1.4, 2) * min(1.0, r_max / 0.8)
    tilt = Rotation.from_euler("x", rng.uniform(20, 70), degrees=True).as_matrix()
    R = yaw @ tilt
    v, f = _box(w, 0.03, h)  # thin slab: a slanted plane that is closed (visible from both sides)
    half_height = np.abs((v @ R.T)[:, 1]).max()
    y = -rng.uniform(half_height + 0.05, max(half_height + 0.06, H - half_height - 0.05))
    return "plane", (v, f), R, y, 0.5 * np.hypot(w, h)


def _fill(rng: np.random.Generator, objs: list[SceneObject], n: int, X: float, H: float, Z: float,
          free_min: np.ndarray, free_max: np.ndarray, r_max: float, next_tex) -> None:
    """Add up to ``n`` non-overlapping objects around the free zone (rejection sampling)."""
    placed: list[tuple[float, float, float]] = []
    for _ in range(n):
        kind, local, R, y, r = _random_object(rng, r_max, H)
        for _try in range(PLACEMENT_TRIES):
            px, pz = rng.uniform(r + 0.02, X - r - 0.02), rng.uniform(r + 0.02, Z - r - 0.02)
            if _rect_distance(px, pz, free_min, free_max) < r + CLEARANCE:
                continue
            if any(np.hypot(px - qx, pz - qz) < r + qr + 0.05 for qx, qz, qr in placed):
                continue
            placed.append((px, pz, r))
            objs.append(_place(kind, local, R, np.array([px, y, pz]), next_tex(), float(rng.uniform(*TILE_OBJECTS))))
            break


def build_scene(kind: str, rng: np.random.Generator, n_objects: int | None = None,
                texture_count: int | None = None) -> Scene:
    """Random room or corridor.

    Args:
        kind: ``"room"`` or ``"corridor"``.
        rng: random generator (the scene is a pure function of its state).
        n_objects: number of objects (default: 12 in a room, one per 1.2 m of corridor).
        texture_count: cycle through this many textures (default: one per object).
    Returns:
        :class:`Scene`.
    """
    if kind not in SCENES:
        raise ValueError(f"unknown scene {kind!r}; known: {', '.join(SCENES)}")
    counter = iter(range(10**9))
    next_tex = (lambda: next(counter)) if texture_count is None else (lambda: next(counter) % texture_count)
    if kind == "room":
        (X, H, Z) = (rng.uniform(*r) for r in ROOM_SIZE)
        free_min = np.array([ROOM_MARGIN, -ROOM_CAMERA_HEIGHT[1], ROOM_MARGIN])
        free_max = np.array([X - ROOM_MARGIN, -ROOM_CAMERA_HEIGHT[0], Z - ROOM_MARGIN])
        r_max = ROOM_MAX_FOOTPRINT
        n = ROOM_OBJECTS if n_objects is None else n_objects
    else:
        (X, H, Z) = (rng.uniform(*r) for r in CORRIDOR_SIZE)
        free_min = np.array([X / 2 - CORRIDOR_LANE, -CORRIDOR_CAMERA_HEIGHT[1], CORRIDOR_END_MARGIN])
        free_max = np.array([X / 2 + CORRIDOR_LANE, -CORRIDOR_CAMERA_HEIGHT[0], Z - CORRIDOR_END_MARGIN])
        # objects fit in the band between the wall and the lane (minus the clearance)
        r_max = 0.5 * (X / 2 - CORRIDOR_LANE - CLEARANCE) - 0.02
        n = int(Z / CORRIDOR_OBJECT_SPACING) if n_objects is None else n_objects
    objs = _shell(np.array([X, H, Z]), rng, [next_tex() for _ in range(6)])
    _fill(rng, objs, n, X, H, Z, free_min, free_max, r_max, next_tex)
    light = np.array([rng.uniform(-0.5, 0.5), 1.0, rng.uniform(-0.5, 0.5)])
    return Scene(kind, objs, free_min, free_max, np.array([0.0, -H, 0.0]), np.array([X, 0.0, Z]),
                 light / np.linalg.norm(light))
