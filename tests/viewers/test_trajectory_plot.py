"""Trajectory figures: the drawn pixels must follow the trajectory's shape."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from stvo.errors import InputError
from viewers.trajectory_plot import PlotStyle, TRAJECTORY_COLORS, plot_trajectories, principal_plane


def _pixels_of(img_bgr: np.ndarray, hex_color: str, tol: int = 40) -> np.ndarray:
    rgb = np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)])
    diff = np.abs(img_bgr[..., ::-1].astype(int) - rgb).sum(-1)
    ys, xs = np.nonzero(diff < tol)
    return np.stack([xs, ys], -1).astype(float)


def test_circle_in_xz_plane_is_drawn_as_a_circle(tmp_path):
    t = np.linspace(0, 2 * np.pi, 200)
    # a horizontal circle (OpenCV world: y is down, motion in x-z); y constant
    circle = np.stack([3 * np.cos(t), np.full_like(t, 1.0), 3 * np.sin(t)], -1)
    out = tmp_path / "traj.png"
    plane = plot_trajectories(out, {"ref": circle}, PlotStyle(width_px=600, height_px=600, with_time_panel=False))
    # the principal plane is x-z (normal along y)
    assert abs(np.cross(plane[0], plane[1])[1]) > 0.999
    img = cv2.imread(str(out))
    assert img.shape[:2] == (600, 600)
    px = _pixels_of(img, TRAJECTORY_COLORS[0])
    assert len(px) > 300
    centre = np.median(px, axis=0)
    r = np.linalg.norm(px - centre, axis=1)
    # a ring: nearly all pixels (all but the legend swatch and start marker) at one radius;
    # a line or a filled blob would have a large spread of radii
    on_ring = np.abs(r - np.median(r)) < 0.05 * np.median(r)
    assert on_ring.mean() > 0.9
    assert np.median(r) > 150  # it fills the axes


def test_second_trajectory_overlays_first_when_identical(tmp_path):
    t = np.linspace(0, 1, 50)
    line = np.stack([t, 0.2 * t, np.zeros_like(t)], -1)
    poses = np.tile(np.eye(4), (50, 1, 1))
    poses[:, :3, 3] = line + np.array([0.0, 0.0, 0.5])  # offset along the plane normal only
    out = tmp_path / "two.png"
    plot_trajectories(out, {"ref": line, "est": poses}, PlotStyle(with_time_panel=False, width_px=500, height_px=500))
    img = cv2.imread(str(out))
    red = _pixels_of(img, TRAJECTORY_COLORS[1])
    assert len(red) > 50  # drawn on top of the reference


def test_bad_input_raises_clear_error(tmp_path):
    with pytest.raises(InputError, match="no trajectory"):
        plot_trajectories(tmp_path / "x.png", {})
    with pytest.raises(InputError, match="expected"):
        plot_trajectories(tmp_path / "x.png", {"a": np.zeros((5, 2))})
    assert not (tmp_path / "x.png").exists()


def test_principal_plane_of_degenerate_input():
    assert principal_plane(np.zeros((1, 3))).shape == (2, 3)
