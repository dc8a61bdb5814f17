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

import functools
import threading

import numpy as np

from tmaze.config import RobotConfig
from tmaze.sim.geometry import UNLIT, MazeGeometry, first_argmin

try:
    from tmaze.sim import _rays
except ImportError:  # built without a C compiler: the numpy path, same results
    _rays = None


def sensor_angles(robot: RobotConfig) -> np.ndarray:
    """Centre angle of every sensor position relative to the heading [deg], shape (n,)."""
    if robot.n_sensors == 1:
        return np.zeros(1)
    half = robot.fov_deg / 2.0
    return np.linspace(-half, half, robot.n_sensors)


def ray_angles(robot: RobotConfig) -> np.ndarray:
    """Angle of every ray relative to the heading [deg], shape (n, rays_per_sensor)."""
    return _ray_angles(robot.n_sensors, robot.fov_deg, robot.aperture_deg, robot.rays_per_sensor)


@functools.lru_cache(maxsize=64)
def _ray_angles(n_sensors: int, fov_deg: float, aperture_deg: float, rays: int) -> np.ndarray:
    # cached: read_sensors needs it at every step; the same linspace calls as sensor_angles
    centres = (
        np.zeros(1) if n_sensors == 1 else np.linspace(-fov_deg / 2.0, fov_deg / 2.0, n_sensors)
    )
    offsets = (
        np.zeros(1) if rays == 1 else np.linspace(-aperture_deg / 2.0, aperture_deg / 2.0, rays)
    )
    out = centres[:, None] + offsets[None, :]
    out.flags.writeable = False  # shared by every caller
    return out


_local = threading.local()


def _workspace(shape: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Four float and two bool scratch arrays of ``shape``, reused by this thread's next call
    of the same shape (fresh large temporaries cost page faults at every step)."""
    if getattr(_local, "shape", None) != shape:
        floats = tuple(np.empty(shape) for _ in range(4))
        _local.arrays = (*floats, np.empty(shape, bool), np.empty(shape, bool))
        _local.shape = shape
    return _local.arrays


def _nearest_hits(
    geometry: MazeGeometry,
    origins: np.ndarray,
    angles_rad: np.ndarray,
    max_length: float,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`cast_rays` with the rays laid out ``(R, B)`` (robots last), same results.

    The compiled loop (``_rays.c``, about 5x faster) and the numpy one below do the same
    IEEE operations on the same operands; numpy's ``cos``/``sin`` give both their directions.
    The numpy work runs on ``(S, R, B)`` arrays, so every ufunc loops over the long robots
    axis, and whatever depends on the origin only is computed once per (segment, robot). The
    arithmetic is the textbook form of :func:`cast_rays`, operand for operand.
    """
    if _rays is not None:
        return _nearest_hits_compiled(geometry, origins, angles_rad, max_length)
    return _nearest_hits_numpy(geometry, origins, angles_rad, max_length)


def _nearest_hits_compiled(
    geometry: MazeGeometry, origins: np.ndarray, angles_rad: np.ndarray, max_length: float
) -> tuple[np.ndarray, np.ndarray]:
    c = geometry.columns
    angles = np.ascontiguousarray(angles_rad, dtype=np.float64)
    distance = np.empty(angles.shape)
    segment = np.empty(angles.shape, np.int64)
    _rays.nearest_hits(
        c.ax,
        c.ay,
        c.ex,
        c.ey,
        np.ascontiguousarray(origins[:, 0], dtype=np.float64),
        np.ascontiguousarray(origins[:, 1], dtype=np.float64),
        np.cos(angles),
        np.sin(angles),
        float(max_length),
        distance,
        segment,
    )
    return distance, segment


def _nearest_hits_numpy(
    geometry: MazeGeometry, origins: np.ndarray, angles_rad: np.ndarray, max_length: float
) -> tuple[np.ndarray, np.ndarray]:
    c = geometry.columns
    n_seg = c.ax.shape[0]
    f0, f1, f2, f3, v0, v1 = _workspace((n_seg, *angles_rad.shape))
    ex, ey = c.ex[:, :, None], c.ey[:, :, None]  # (S, 1, 1)
    dx, dy = np.cos(angles_rad), np.sin(angles_rad)  # (R, B)
    denom = np.multiply(dx, ey, out=f0)  # (S, R, B)
    denom -= np.multiply(dy, ex, out=f1)
    apx, apy = c.ax - origins[:, 0], c.ay - origins[:, 1]  # (S, B)
    apx3, apy3 = apx[:, None, :], apy[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        tnum = apx * c.ey
        tnum -= apy * c.ex
        t = np.divide(tnum[:, None, :], denom, out=f1)
        s = np.multiply(apx3, dy, out=f2)
        s -= np.multiply(apy3, dx, out=f3)
        s /= denom
    # A zero denom (ray parallel to the segment) makes t and s infinite or NaN, so the
    # range tests alone reject it.
    valid = np.greater_equal(t, 0, out=v0)
    valid &= np.less_equal(t, max_length, out=v1)
    valid &= np.greater_equal(s, 0, out=v1)
    valid &= np.less_equal(s, 1, out=v1)
    # t where valid, +inf elsewhere, without a data-dependent branch per entry (np.where
    # on an irregular mask costs ~8 ns an entry in branch misses): fmax(t, -inf) == t and
    # fmax(t, +inf) == +inf, NaN included.
    penalty = np.subtract(valid, 0.5, out=f2)
    penalty *= -np.inf
    t = np.fmax(t, penalty, out=t).reshape(n_seg, -1)
    segment = first_argmin(t, c.index)
    distance = t[segment, np.arange(t.shape[1])]
    segment[~np.isfinite(distance)] = -1
    return distance.reshape(angles_rad.shape), segment.reshape(angles_rad.shape)


def cast_rays(
    geometry: MazeGeometry, origins: np.ndarray, angles_rad: np.ndarray, max_length: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest wall hit of rays from ``origins``.

    Ray ``p + t (cos a, sin a)`` meets segment ``a_k + s e_k`` at ``t = (ap x e) / (d x e)``,
    ``s = (ap x d) / (d x e)`` (``ap = a_k - p``, ``x`` the 2-D cross product); a hit needs
    ``0 <= t <= max_length`` and ``0 <= s <= 1``, and the nearest hit wins (the lowest
    segment index on ties).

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
    origins = np.asarray(origins, dtype=np.float64)
    angles = np.ascontiguousarray(np.asarray(angles_rad, dtype=np.float64).T)
    distance, segment = _nearest_hits(geometry, origins, angles, max_length)
    return distance.T.copy(), segment.T.copy()


def read_sensors(
    geometry: MazeGeometry,
    robot: RobotConfig,
    poses: np.ndarray,
    sign_side: np.ndarray,
    sign_lit: bool = True,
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
    sign_lit : bool
        Whether the light sign is on; an unlit sign reads as the wall it is set in.

    Returns
    -------
    readings : ndarray, shape (B, 2 n)
        Distances of the n sensor positions, then their colours, all in [0, 1].
    sees_sign : ndarray of bool, shape (B, n)
        Whether each sensor's nearest hit is the sign.
    """
    rays = ray_angles(robot)  # (n, k)
    n, k = rays.shape
    # Rays ordered (ray within the cone, sensor, robot): each cone's j-th rays are one
    # contiguous block, so the nearest-of-the-cone pass below works on whole blocks.
    angles = np.deg2rad(poses[:, 2] + rays.T[:, :, None])  # (k, n, B)
    dist, seg = _nearest_hits(
        geometry, poses[:, :2], angles.reshape(k * n, -1), robot.radius + robot.sensor_range
    )
    dist, seg = dist.reshape(k, n, -1), seg.reshape(k, n, -1)
    # nearest ray of each cone, the first one among equals (argmin over the rays)
    d, s = dist[0].copy(), seg[0].copy()
    for j in range(1, k):
        closer = dist[j] < d
        np.copyto(d, dist[j], where=closer)
        np.copyto(s, seg[j], where=closer)
    d, s = d.T, s.T  # (B, n)
    hit = s >= 0
    side = sign_side.astype(np.int64)[:, None] if sign_lit else UNLIT
    s0 = np.maximum(s, 0)
    hue = np.where(hit, geometry.hues[side, s0], robot.empty_hue)
    sees_sign = hit & geometry.is_sign[side, s0]
    distance = np.clip((d - robot.radius) / robot.sensor_range, 0.0, 1.0)
    return np.concatenate([distance, hue], axis=1), sees_sign
