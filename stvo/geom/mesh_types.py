"""Map geometry types shared by the mapping (``stvo_map``) and rendering (``viewers``) layers.

They live in the core package so that both layers import them downwards: ``stvo_map`` writes
them, ``viewers`` draws them, and neither imports the other. World coordinates are the VO's
(OpenCV camera axes: x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    """A triangle mesh in world coordinates.

    Attributes:
        vertices: (V, 3) float64.
        faces: (F, 3) int64 vertex indices.
        vertex_colors: (V, 3) uint8 RGB, or None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.asarray(self.faces, dtype=np.int64).reshape(-1, 3)
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors, dtype=np.uint8).reshape(-1, 3)

    @property
    def is_empty(self) -> bool:
        return len(self.vertices) == 0 or len(self.faces) == 0


@dataclass
class Points:
    """A coloured point cloud in world coordinates.

    Attributes:
        points: (N, 3) float64.
        colors: (N, 3) uint8 RGB, or None.
    """

    points: np.ndarray
    colors: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        if self.colors is not None:
            self.colors = np.asarray(self.colors, dtype=np.uint8).reshape(-1, 3)

    def __len__(self) -> int:
        return int(self.points.shape[0])


# glTF 2.0 (spec section 3.4 "Coordinate System and Units") is right-handed with +Y up and a camera
# looking down -Z; the VO world is the first camera's OpenCV frame (+Y down, +Z forward). A 180
# degree rotation about x maps one onto the other. Applied when writing .glb, undone when reading.
GLTF_FROM_WORLD = np.diag([1.0, -1.0, -1.0, 1.0])


def to_gltf_frame(X: np.ndarray) -> np.ndarray:
    """World points ``(..., 3)`` -> glTF (y-up) coordinates; the map is its own inverse."""
    return np.asarray(X, np.float64) * np.diag(GLTF_FROM_WORLD)[:3]


from_gltf_frame = to_gltf_frame  # a 180-degree rotation is its own inverse
