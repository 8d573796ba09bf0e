"""Smooth random camera trajectories inside a scene's free zone.

A trajectory is a callable ``t (M,) seconds -> T_wc (M, 4, 4)`` (continuous time, so motion blur
can sample inside the exposure). Positions and view angles are sums of sinusoids with random
frequencies and phases (infinitely smooth), bounded to the free zone by construction; time is
slowed down until the linear and angular speeds stay under the kind's limits. The camera rotation
is ``R_wc = R_y(yaw) R_x(pitch) R_z(roll)`` in the world frame of :mod:`stvo.data.scenes` (y down),
so at zero angles the camera looks horizontally along +z; rooms and corridors are closed, so every
view direction sees scene content.

Kinds (:data:`TRAJECTORIES`):

* ``handheld`` - wandering position, wide pans, small pitch / roll (0.5 m/s, 45 deg/s at most);
* ``forward``  - driving forward: a loop around a room or down a corridor, heading along the motion;
* ``rotation`` - rotation-heavy: almost fixed position, fast pans and tilts (90 deg/s at most);
* ``pause``    - handheld with two pauses (the pose is exactly constant for ~15% of the time each).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from stvo.data.scenes import Scene

TRAJECTORIES = ("handheld", "forward", "rotation", "pause")
SPEED_GRID = 2000  # samples used to measure the peak speeds of a trajectory


@dataclass
class MotionLimits:
    """Peak speeds of a trajectory kind: ``v`` (m/s) and ``w`` (rad/s)."""

    v: float
    w: float


LIMITS = {
    "handheld": MotionLimits(v=0.5, w=np.radians(45)),  # walking with a phone
    "forward": MotionLimits(v=1.2, w=np.radians(30)),  # slow indoor driving / robot
    "rotation": MotionLimits(v=0.2, w=np.radians(90)),  # fast panning
    "pause": MotionLimits(v=0.5, w=np.radians(45)),
}
PAUSES = 2  # pauses in a "pause" trajectory
PAUSE_FRACTION = 0.15  # of the duration, per pause
PAUSE_RAMP_S = 0.3  # seconds to slow down / speed up around a pause
SLOW_BAND_HZ = (0.03, 0.12)  # frequencies of the wandering motion (position, pans)
FAST_BAND_HZ = (0.1, 0.35)  # frequencies of the rotation-heavy pans
# angle amplitudes in degrees: (room, corridor) for pans; corridors look mostly along the corridor
HANDHELD_PAN_DEG = (75.0, 35.0)
HANDHELD_PITCH_DEG, HANDHELD_ROLL_DEG = 12.0, 4.0
ROTATION_PAN_DEG = (150.0, 60.0)
ROTATION_PITCH_DEG, ROTATION_ROLL_DEG = 20.0, 8.0
ROTATION_WOBBLE_M = 0.1  # position wobble of the rotation-heavy kind
FORWARD_YAW_DEG, FORWARD_PITCH_DEG, FORWARD_ROLL_DEG = 8.0, 6.0, 3.0  # wobble around the heading
FORWARD_SPEED_SHARE = 0.8  # cruise at this share of the forward speed limit


def _sinusoids(rng: np.random.Generator, f_lo: float, f_hi: float, terms: int = 3) -> Callable:
    """A random function ``t -> sum_k a_k sin(2 pi f_k t + phi_k)`` bounded by 1 in absolute value."""
    f = rng.uniform(f_lo, f_hi, terms)
    phi = rng.uniform(0, 2 * np.pi, terms)
    a = rng.uniform(0.3, 1.0, terms)
    a /= a.sum()
    return lambda t: (a * np.sin(2 * np.pi * f * np.asarray(t, np.float64)[..., None] + phi)).sum(-1)


def _poses(pos: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    T = np.tile(np.eye(4), (len(pos), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("YXZ", np.stack([yaw, pitch, roll], -1)).as_matrix()
    T[:, :3, 3] = pos
    return T


class Trajectory:
    """Continuous-time camera path ``T_wc(t)``.

    Args:
        position: ``t (M,) -> (M, 3)``; angles: ``t -> (yaw, pitch, roll)`` each ``(M,)``.
        time_scale: multiplies ``t`` before evaluation (slows the path down to the speed limits).
        warp: optional monotone time warp applied after scaling (pauses).
    """

    def __init__(self, position: Callable, angles: Callable, time_scale: float = 1.0,
                 warp: Callable | None = None) -> None:
        self._position, self._angles = position, angles
        self.time_scale = time_scale
        self._warp = warp

    def _param(self, t: np.ndarray) -> np.ndarray:
        s = np.asarray(t, np.float64) * self.time_scale
        return self._warp(s) if self._warp is not None else s

    def __call__(self, t) -> np.ndarray:
        s = self._param(np.atleast_1d(t))
        return _poses(self._position(s), *self._angles(s))

    def peak_speeds(self, duration: float) -> tuple[float, float]:
        """Largest linear (m/s) and angular (rad/s) speed over ``[0, duration]``."""
        t = np.linspace(0.0, duration, SPEED_GRID)
        T = self(t)
        dt = t[1] - t[0]
        v = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) / dt
        R_rel = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
        w = np.linalg.norm(Rotation.from_matrix(R_rel).as_rotvec(), axis=1) / dt
        return float(v.max()), float(w.max())


def _pause_warp(duration: float, rng: np.random.Generator) -> Callable:
    """Monotone time warp with :data:`PAUSES` flat segments (rate 0) and smooth ramps."""
    grid = np.linspace(0.0, duration, 4 * SPEED_GRID)
    rate = np.ones_like(grid)
    slots = np.linspace(0.15, 0.85, PAUSES + 2)[1:-1] + rng.uniform(-0.05, 0.05, PAUSES)
    for c in slots * duration:
        half = 0.5 * PAUSE_FRACTION * duration
        d = np.abs(grid - c)
        ramp = np.clip((d - half) / PAUSE_RAMP_S, 0.0, 1.0)
        rate = np.minimum(rate, ramp * ramp * (3 - 2 * ramp))  # smoothstep: C1 at both ends
    warp = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(grid))])
    return lambda s: np.interp(s, grid, warp)


def make_trajectory(kind: str, scene: Scene, duration: float, rng: np.random.Generator) -> Trajectory:
    """Random trajectory of ``kind`` in ``scene`` lasting ``duration`` seconds.

    Args:
        kind: one of :data:`TRAJECTORIES`.
        scene: the scene (its free zone bounds the camera centre).
        duration: seconds covered by the frames.
        rng: random generator.
    Returns:
        :class:`Trajectory` whose peak speeds respect :data:`LIMITS` ``[kind]`` over ``duration``.
    """
    if kind not in TRAJECTORIES:
        raise ValueError(f"unknown trajectory {kind!r}; known: {', '.join(TRAJECTORIES)}")
    lo, hi = scene.free_min, scene.free_max
    c, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * 0.95
    corridor = scene.kind == "corridor"
    yaw0 = (0.0 if rng.random() < 0.5 else np.pi) if corridor else rng.uniform(0, 2 * np.pi)
    waves = [_sinusoids(rng, *SLOW_BAND_HZ) for _ in range(6)]

    if kind in ("handheld", "pause"):
        pan = np.radians(HANDHELD_PAN_DEG[int(corridor)])
        pitch, roll = np.radians(HANDHELD_PITCH_DEG), np.radians(HANDHELD_ROLL_DEG)

        def position(s):
            return c + half * np.stack([waves[0](s), waves[1](s), waves[2](s)], -1)

        def angles(s):
            return yaw0 + pan * waves[3](s), pitch * waves[4](s), roll * waves[5](s)
    elif kind == "rotation":
        fast = [_sinusoids(rng, *FAST_BAND_HZ) for _ in range(3)]
        wobble = np.minimum(half, ROTATION_WOBBLE_M)
        pan = np.radians(ROTATION_PAN_DEG[int(corridor)])
        pitch, roll = np.radians(ROTATION_PITCH_DEG), np.radians(ROTATION_ROLL_DEG)

        def position(s):
            return c + wobble * np.stack([waves[0](s), waves[1](s), waves[2](s)], -1)

        def angles(s):
            return yaw0 + pan * fast[0](s), pitch * fast[1](s), roll * fast[2](s)
    else:  # forward
        lim = LIMITS["forward"]
        yaw_w, pitch_w, roll_w = np.radians([FORWARD_YAW_DEG, FORWARD_PITCH_DEG, FORWARD_ROLL_DEG])
        if corridor:
            length = hi[2] - lo[2]
            speed = min(lim.v * FORWARD_SPEED_SHARE, length / max(duration, 1e-6))
            z0, sgn = (lo[2], 1.0) if yaw0 == 0.0 else (hi[2], -1.0)

            def position(s):
                z = z0 + sgn * np.clip(speed * s, 0, length)
                return np.stack([c[0] + half[0] * waves[0](s), c[1] + half[1] * waves[1](s), z], -1)

            def angles(s):
                return yaw0 + yaw_w * waves[3](s), pitch_w * waves[4](s), roll_w * waves[5](s)
        else:
            a, b = half[0], half[2]
            speed = lim.v * FORWARD_SPEED_SHARE
            omega = speed / max(0.5 * (a + b), 1e-6) * (1 if rng.random() < 0.5 else -1)
            th0 = rng.uniform(0, 2 * np.pi)

            def position(s):
                th = th0 + omega * s
                return np.stack([c[0] + a * np.cos(th), c[1] + half[1] * waves[1](s), c[2] + b * np.sin(th)], -1)

            def angles(s):
                th = th0 + omega * s
                # heading = direction of motion; yaw = atan2(dx, dz)
                dx, dz = -a * np.sin(th) * omega, b * np.cos(th) * omega
                return np.arctan2(dx, dz) + yaw_w * waves[3](s), pitch_w * waves[4](s), roll_w * waves[5](s)

    traj = Trajectory(position, angles)
    lim = LIMITS[kind]
    v, w = traj.peak_speeds(duration)
    scale = min(1.0, lim.v / max(v, 1e-9), lim.w / max(w, 1e-9))
    # base speeds sampled with time scale 1: slow the path so that the peaks meet the limits
    traj.time_scale = scale
    if kind == "pause":
        traj._warp = _pause_warp(duration * scale, rng)
    return traj
