"""Virtual pinhole cameras for the map renderers: a keyframe's own view, or an overview that frames
a bounding box from above (three-quarter or bird's-eye).

Conventions as everywhere in the project: ``T_wc`` camera-to-world, OpenCV camera axes (x right,
y down, z forward), intrinsics ``(fx, fy, cx, cy)`` with OpenCV pixel centres.

Example:
    >>> cam = overview_camera(lo, hi, up=estimate_up(T_wc), forward=mean_view_direction(T_wc))
    >>> cam = RenderCamera(T_wc[3], intrinsics[3], width=W, height=H)   # keyframe 3's view
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stvo.errors import InputError
from stvo.geom.pinhole import backproject, camera_matrix, invert_poses, project, transform_points

DEFAULT_WORLD_UP = np.array([0.0, -1.0, 0.0])  # OpenCV world (first camera's axes): y points down
OVERVIEW_FOV_DEG = 50.0  # horizontal field of view of the overview camera (a "normal" lens)
OVERVIEW_ELEVATION_DEG = 55.0  # three-quarter view: 90 = straight down (bird's-eye)
OVERVIEW_AZIMUTH_DEG = 0.0  # 0 = looking along the cameras' mean horizontal viewing direction
OVERVIEW_MARGIN = 0.05  # fraction of the half-image kept free around the framed box
_PARALLEL_EPS = 1e-6  # |cross| below which two unit vectors count as parallel


@dataclass
class RenderCamera:
    """A pinhole camera to render from.

    Attributes:
        T_wc: (4, 4) camera-to-world pose (OpenCV axes).
        intrinsics: (4,) ``fx fy cx cy`` in pixels of the ``width x height`` image.
        width, height: image size in pixels.
    """

    T_wc: np.ndarray
    intrinsics: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        self.T_wc = np.asarray(self.T_wc, np.float64).reshape(4, 4)
        self.intrinsics = np.asarray(self.intrinsics, np.float64).reshape(4)
        self.width, self.height = int(self.width), int(self.height)
        if self.width < 1 or self.height < 1:
            raise InputError(f"render camera: image size must be positive, got {self.width}x{self.height}")
        if not np.all(np.isfinite(self.T_wc)) or not np.all(np.isfinite(self.intrinsics)):
            raise InputError("render camera: pose and intrinsics must be finite")
        if self.intrinsics[0] <= 0 or self.intrinsics[1] <= 0:
            raise InputError(f"render camera: focal lengths must be positive, got {self.intrinsics[:2]}")

    @property
    def T_cw(self) -> np.ndarray:
        """(4, 4) world-to-camera."""
        return invert_poses(self.T_wc)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) camera matrix (OpenCV pixel centres)."""
        return camera_matrix(self.intrinsics)

    def project(self, X_w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points ``(..., 3)`` -> pixel ``u (...)``, ``v (...)`` and z-depth ``z (...)``
        (``u = v = nan`` where ``z <= 0``)."""
        return project(transform_points(self.T_cw, np.asarray(X_w, np.float64)), self.intrinsics)

    def ray_directions(self) -> np.ndarray:
        """``(H*W, 3)`` world ray directions through every pixel centre, scaled so that the ray
        parameter equals the z-depth (``d = R_wc [(u - cx) / fx, (v - cy) / fy, 1]``), row-major."""
        d = backproject(np.ones((self.height, self.width)), self.intrinsics).reshape(-1, 3)
        return d @ self.T_wc[:3, :3].T


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < _PARALLEL_EPS:
        raise InputError(f"render camera: {what} must be a non-zero finite vector, got {v}")
    return v / n


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray, image_up_hint: np.ndarray | None = None) -> np.ndarray:
    """``T_wc (4, 4)`` of an OpenCV camera at ``eye`` looking at ``target`` with image-up ~ ``up``.

    Args:
        eye, target: (3,) world points. up: (3,) world up direction.
        image_up_hint: (3,) used as image-up when the view is parallel to ``up`` (bird's-eye).
    """
    z = _unit(np.asarray(target, float) - np.asarray(eye, float), "view direction")
    down = -_unit(up, "up")
    x = np.cross(down, z)
    if np.linalg.norm(x) < _PARALLEL_EPS:
        if image_up_hint is None:
            raise InputError("render camera: view direction is parallel to 'up'; give image_up_hint")
        x = np.cross(-_unit(image_up_hint, "image_up_hint"), z)
    x = _unit(x, "camera x axis")
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], 1)
    T[:3, 3] = eye
    return T


def estimate_up(T_wc: np.ndarray | None) -> np.ndarray:
    """World up direction ``(3,)`` from camera poses: the mean of the cameras' ``-y`` axes (image up).

    Handheld and vehicle cameras are held roughly upright, so this is a gravity estimate good to a
    few degrees; without poses, the first camera's up (``-y``) is returned.
    """
    if T_wc is None or len(T_wc) == 0:
        return DEFAULT_WORLD_UP.copy()
    m = -np.asarray(T_wc, np.float64).reshape(-1, 4, 4)[:, :3, 1].mean(0)
    n = np.linalg.norm(m)
    return m / n if n > _PARALLEL_EPS else DEFAULT_WORLD_UP.copy()


def mean_view_direction(T_wc: np.ndarray | None, up: np.ndarray) -> np.ndarray:
    """The cameras' mean viewing direction (``+z`` axes) projected onto the plane normal to ``up``
    (unit ``(3,)``); any horizontal direction when it is degenerate."""
    up = _unit(up, "up")
    f = np.asarray(T_wc, np.float64).reshape(-1, 4, 4)[:, :3, 2].mean(0) if T_wc is not None and len(T_wc) else np.zeros(3)
    h = f - (f @ up) * up
    if np.linalg.norm(h) < _PARALLEL_EPS:
        # least-aligned world axis, made horizontal
        a = np.eye(3)[np.argmin(np.abs(up))]
        h = a - (a @ up) * up
    return h / np.linalg.norm(h)


def overview_camera(
    bounds_min: np.ndarray,
    bounds_max: np.ndarray,
    width: int = 960,
    height: int = 720,
    up: np.ndarray = DEFAULT_WORLD_UP,
    forward: np.ndarray | None = None,
    elevation_deg: float = OVERVIEW_ELEVATION_DEG,
    azimuth_deg: float = OVERVIEW_AZIMUTH_DEG,
    fov_deg: float = OVERVIEW_FOV_DEG,
    margin: float = OVERVIEW_MARGIN,
) -> RenderCamera:
    """A camera above the box ``[bounds_min, bounds_max]`` looking at its centre, placed at the
    smallest distance at which all 8 box corners project inside the image (with ``margin``).

    Args:
        bounds_min, bounds_max: (3,) world box to frame.
        width, height: image size.
        up: world up (e.g. :func:`estimate_up`). forward: horizontal reference direction
            (e.g. :func:`mean_view_direction`); azimuth 0 looks along it, from behind.
        elevation_deg: angle of the view above the horizontal (90: bird's-eye, straight down).
        azimuth_deg: rotation of the viewpoint about ``up``.
        fov_deg: horizontal field of view.
        margin: fraction of each half-image left free.
    Returns:
        :class:`RenderCamera`.
    """
    lo, hi = np.asarray(bounds_min, float).reshape(3), np.asarray(bounds_max, float).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi >= lo)):
        raise InputError(f"overview camera: invalid bounds {lo} .. {hi}")
    if not 0 < fov_deg < 180:
        raise InputError(f"overview camera: fov_deg must be in (0, 180), got {fov_deg}")
    if not -90 <= elevation_deg <= 90:
        raise InputError(f"overview camera: elevation_deg must be in [-90, 90], got {elevation_deg}")
    up = _unit(up, "up")
    fwd = mean_view_direction(None, up) if forward is None else _unit(forward - (np.asarray(forward, float) @ up) * up, "forward")
    az = np.deg2rad(azimuth_deg)
    side = np.cross(up, fwd)
    h = np.cos(az) * fwd + np.sin(az) * side  # horizontal component of the viewing direction
    el = np.deg2rad(elevation_deg)
    view = np.cos(el) * h - np.sin(el) * up  # pointing down into the scene
    centre = 0.5 * (lo + hi)
    T = look_at(centre - view, centre, up, image_up_hint=h)
    f = 0.5 * width / np.tan(0.5 * np.deg2rad(fov_deg))
    intr = np.array([f, f, (width - 1) / 2.0, (height - 1) / 2.0])
    # corners in the camera's rotation frame, relative to the box centre
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(3, -1).T - centre
    c = corners @ T[:3, :3]  # (8, 3): x, y, z along the camera axes
    half = np.array([0.5 * width, 0.5 * height]) * (1.0 - margin)
    # |x| f / (d + z) <= half  <=>  d >= |x| f / half - z ; also keep every corner in front
    need = np.abs(c[:, :2]) * f / half - c[:, 2:3]
    scale = max(float(np.abs(corners).max()), 1e-6)
    d = max(float(need.max()), float((-c[:, 2]).max()) + 1e-3 * scale, 1e-3 * scale)
    T[:3, 3] = centre - d * view
    return RenderCamera(T, intr, width, height)
