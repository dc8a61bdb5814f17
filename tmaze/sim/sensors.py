"""Distance and colour sensors: a vectorised ray caster over the maze's wall segments.

Each sensor position ``i`` looks at ``heading + angle_i`` with ``angle_i`` spread evenly over
``[-fov/2, +fov/2]`` (index 0 is the rightmost, -90 deg for the paper's robots). Its aperture is
a cone of ``aperture_deg`` sampled by ``rays_per_sensor`` rays from the robot's centre; the
sensor reports the nearest hit over its rays:

* distance reading ``min((t - radius) / sensor_range, 1)``, clipped at 0, where ``t`` [d.u.] is
  the hit distance from the centre, so 0 means touching and 1 nothing within range;
* colour reading: the normalised hue of the segment hit (walls blue 0.667, sign red 0.0), or
  ``empty_hue`` (1.0 by default) when nothing is within range.

:func:`cast_rays` is the fast path; ``tmaze.sim.world`` holds pymunk's queries, the reference
that a test checks it against.
"""

from __future__ import annotations

import numpy as np

from tmaze.config import RobotConfig
from tmaze.sim.geometry import MazeGeometry


def sensor_angles(robot: RobotConfig) -> np.ndarray:
    """Centre angle of every sensor position relative to the heading [deg], shape (n,)."""
    if robot.n_sensors == 1:
        return np.zeros(1)
    half = robot.fov_deg / 2.0
    return np.linspace(-half, half, robot.n_sensors)


def ray_angles(robot: RobotConfig) -> np.ndarray:
    """Angle of every ray relative to the heading [deg], shape (n, rays_per_sensor)."""
    if robot.rays_per_sensor == 1:
        offsets = np.zeros(1)
    else:
        half = robot.aperture_deg / 2.0
        offsets = np.linspace(-half, half, robot.rays_per_sensor)
    return sensor_angles(robot)[:, None] + offsets[None, :]


def cast_rays(
    geometry: MazeGeometry, origins: np.ndarray, angles_rad: np.ndarray, max_length: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest wall hit of rays from ``origins``.

    Parameters
    ----------
    geometry : MazeGeometry
    origins : ndarray, shape (B, 2)
        Ray start points [d.u.].
    angles_rad : ndarray, shape (B, R)
        Absolute ray directions [rad].
    max_length : float
        Ray length [d.u.].

    Returns
    -------
    distance : ndarray, shape (B, R)
        Distance to the first hit [d.u.], ``inf`` where nothing is hit within ``max_length``.
    segment : ndarray of int, shape (B, R)
        Index of the segment hit, -1 where nothing is hit.
    """
    a = geometry.starts  # (S, 2)
    e = geometry.ends - geometry.starts
    dx, dy = np.cos(angles_rad), np.sin(angles_rad)  # (B, R)
    apx = a[None, :, 0] - origins[:, None, 0]  # (B, S)
    apy = a[None, :, 1] - origins[:, None, 1]
    denom = dx[..., None] * e[None, None, :, 1] - dy[..., None] * e[None, None, :, 0]  # (B, R, S)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (apx[:, None] * e[None, None, :, 1] - apy[:, None] * e[None, None, :, 0]) / denom
        s = (apx[:, None] * dy[..., None] - apy[:, None] * dx[..., None]) / denom
    valid = (denom != 0) & (t >= 0) & (t <= max_length) & (s >= 0) & (s <= 1)
    t = np.where(valid, t, np.inf)
    segment = t.argmin(axis=-1)
    distance = np.take_along_axis(t, segment[..., None], axis=-1)[..., 0]
    segment = np.where(np.isfinite(distance), segment, -1)
    return distance, segment


def read_sensors(
    geometry: MazeGeometry,
    robot: RobotConfig,
    poses: np.ndarray,
    sign_side: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free sensor readings of a batch of robots.

    Parameters
    ----------
    geometry : MazeGeometry
    robot : RobotConfig
    poses : ndarray, shape (B, 3)
        x [d.u.], y [d.u.], heading [deg].
    sign_side : ndarray of int, shape (B,)
        0 sign on the left wall, 1 on the right wall.

    Returns
    -------
    readings : ndarray, shape (B, 2 n)
        Distances of the n sensor positions, then their colours, all in [0, 1].
    sees_sign : ndarray of bool, shape (B, n)
        Whether each sensor's nearest hit is the sign.
    """
    rays = ray_angles(robot)  # (n, k)
    n, k = rays.shape
    angles = np.deg2rad(poses[:, 2:3] + rays.reshape(1, -1))  # (B, n*k)
    dist, seg = cast_rays(geometry, poses[:, :2], angles, robot.radius + robot.sensor_range)
    dist = dist.reshape(-1, n, k)
    seg = seg.reshape(-1, n, k)
    nearest = dist.argmin(axis=-1)  # (B, n)
    d = np.take_along_axis(dist, nearest[..., None], axis=-1)[..., 0]
    s = np.take_along_axis(seg, nearest[..., None], axis=-1)[..., 0]
    hit = s >= 0
    side = sign_side.astype(np.int64)[:, None]
    hue = np.where(hit, geometry.hues[side, np.maximum(s, 0)], robot.empty_hue)
    sees_sign = hit & geometry.is_sign[side, np.maximum(s, 0)]
    distance = np.clip((d - robot.radius) / robot.sensor_range, 0.0, 1.0)
    return np.concatenate([distance, hue], axis=1), sees_sign
