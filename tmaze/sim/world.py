"""The pymunk reference world: the maze as a pymunk space and pymunk's own sensor queries.

The simulator's fast path (:mod:`tmaze.sim.sensors`, :mod:`tmaze.sim.geometry`) does its ray
casting and distance queries in numpy. This module builds the same maze as static
``pymunk.Segment`` shapes (radius 0, one per geometry segment) and answers the same questions
with pymunk's spatial queries, one query per ray or point. It is slow and exists to be the
reference that tests hold the fast path to (agreement to 1e-9), and for anyone who wants to
drop the maze into a pymunk simulation.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk

from tmaze.config import RobotConfig
from tmaze.sim.geometry import UNLIT, MazeGeometry

# Direction [rad] of the crossing-count ray of :func:`pymunk_inside`: deliberately not a
# multiple of any maze angle, so the ray never runs along a wall or through a corner of the
# axis-aligned maze for points on a grid.
_INSIDE_RAY_ANGLE = 0.3183098861837907


def _ray_offsets(robot: RobotConfig) -> list[list[float]]:
    """Ray angles relative to the heading [deg], per sensor position.

    Written out from the documented sensor model (positions evenly over ``[-fov/2, +fov/2]``,
    rays evenly over each position's aperture) rather than imported from the fast path, so
    the reference also checks the fast path's ray layout.
    """
    n, k = robot.n_sensors, robot.rays_per_sensor
    centres = (
        [0.0] if n == 1 else [-robot.fov_deg / 2 + i * robot.fov_deg / (n - 1) for i in range(n)]
    )
    offsets = (
        [0.0]
        if k == 1
        else [-robot.aperture_deg / 2 + j * robot.aperture_deg / (k - 1) for j in range(k)]
    )
    return [[c + o for o in offsets] for c in centres]


def build_space(
    geometry: MazeGeometry, sign_side: int, sign_lit: bool = True
) -> tuple[pymunk.Space, dict]:
    """The maze as a pymunk space of static wall segments.

    Parameters
    ----------
    geometry : MazeGeometry
    sign_side : int
        0 sign on the left corridor wall, 1 on the right; decides which segment is red.
    sign_lit : bool
        Whether the light sign is on; unlit, its segment has the wall's hue.

    Returns
    -------
    space : pymunk.Space
        One static ``pymunk.Segment`` of radius 0 per geometry segment.
    shapes : dict
        ``pymunk.Segment -> (segment index, normalised hue)`` for every shape in the space.
    """
    if sign_side not in (0, 1):
        raise ValueError(f"sign_side must be 0 (left) or 1 (right), got {sign_side!r}")
    row = sign_side if sign_lit else UNLIT
    space = pymunk.Space()
    shapes: dict[pymunk.Shape, tuple[int, float]] = {}
    for i in range(geometry.n_segments):
        a = (float(geometry.starts[i, 0]), float(geometry.starts[i, 1]))
        b = (float(geometry.ends[i, 0]), float(geometry.ends[i, 1]))
        seg = pymunk.Segment(space.static_body, a, b, 0.0)
        space.add(seg)
        shapes[seg] = (i, float(geometry.hues[row, i]))
    return space, shapes


def pymunk_read_sensors(
    geometry: MazeGeometry,
    robot: RobotConfig,
    pose: np.ndarray,
    sign_side: int,
    *,
    sign_lit: bool = True,
    world: tuple[pymunk.Space, dict] | None = None,
) -> np.ndarray:
    """Noise-free sensor readings of one robot, one ``segment_query_first`` per ray.

    Same model as :func:`tmaze.sim.sensors.read_sensors`: each sensor position reports the
    nearest hit over its rays, as ``clip((t - radius) / sensor_range, 0, 1)`` and the hue of
    the shape hit, or 1 and ``robot.empty_hue`` when no ray hits within
    ``radius + sensor_range`` of the centre.

    Parameters
    ----------
    geometry : MazeGeometry
    robot : RobotConfig
    pose : ndarray, shape (3,)
        x [d.u.], y [d.u.], heading [deg].
    sign_side : int
        0 left, 1 right.
    sign_lit : bool
        Whether the light sign is on (see :func:`build_space`).
    world : (pymunk.Space, dict), optional
        The result of :func:`build_space` for this geometry, sign side and lighting, to reuse
        across calls; built here when not given.

    Returns
    -------
    ndarray, shape (2 n,)
        Distances of the n sensor positions, then their colours.
    """
    space, shapes = build_space(geometry, sign_side, sign_lit) if world is None else world
    x, y, heading = (float(v) for v in pose)
    length = robot.radius + robot.sensor_range
    every = pymunk.ShapeFilter()
    rays = _ray_offsets(robot)
    n = len(rays)
    distance = np.ones(n)
    hue = np.full(n, robot.empty_hue)
    for i in range(n):
        best = math.inf
        for angle in rays[i]:
            a = float(np.deg2rad(heading + angle))
            end = (x + length * math.cos(a), y + length * math.sin(a))
            hit = space.segment_query_first((x, y), end, 0.0, every)
            if hit is None:
                continue
            t = hit.alpha * length  # alpha is the fraction of the query segment
            if t < best:  # strict: the first ray wins ties, as argmin does in the fast path
                best = t
                hue[i] = shapes[hit.shape][1]
        if math.isfinite(best):
            distance[i] = min(max((best - robot.radius) / robot.sensor_range, 0.0), 1.0)
    return np.concatenate([distance, hue])


def pymunk_wall_distance(space: pymunk.Space, xy: np.ndarray) -> np.ndarray:
    """Distance [d.u.] from points to the nearest wall, by ``space.point_query_nearest``.

    Parameters
    ----------
    space : pymunk.Space
        From :func:`build_space`.
    xy : ndarray, shape (B, 2) or (2,)

    Returns
    -------
    ndarray, shape (B,) or ()
    """
    pts = np.asarray(xy, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    every = pymunk.ShapeFilter()
    out = np.empty(flat.shape[0])
    for i, (px, py) in enumerate(flat):
        # max_distance inf: always return the nearest wall, however far
        info = space.point_query_nearest((float(px), float(py)), math.inf, every)
        out[i] = info.distance
    return out.reshape(pts.shape[:-1])


def pymunk_inside(space: pymunk.Space, xy: np.ndarray) -> np.ndarray:
    """Whether points lie inside the closed wall outline, by counting ray crossings.

    A ray from the point to far outside the maze crosses the outline an odd number of times
    exactly when the point is inside (even-odd rule); pymunk's ``segment_query`` finds the
    crossings. Independent of how :meth:`MazeGeometry.inside` describes the T.

    Parameters
    ----------
    space : pymunk.Space
        From :func:`build_space`.
    xy : ndarray, shape (B, 2)

    Returns
    -------
    ndarray of bool, shape (B,)
    """
    bb = None
    for shape in space.shapes:
        bb = shape.bb if bb is None else bb.merge(shape.bb)
    # long enough to leave the outline's bounding box from any point inside it
    reach = 2.0 * (abs(bb.right - bb.left) + abs(bb.top - bb.bottom)) + 1.0
    dx, dy = math.cos(_INSIDE_RAY_ANGLE), math.sin(_INSIDE_RAY_ANGLE)
    every = pymunk.ShapeFilter()
    flat = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.empty(flat.shape[0], dtype=bool)
    for i, (px, py) in enumerate(flat):
        start = (float(px), float(py))
        end = (start[0] + reach * dx, start[1] + reach * dy)
        out[i] = len(space.segment_query(start, end, 0.0, every)) % 2 == 1
    return out


def pymunk_is_free(space: pymunk.Space, xy: np.ndarray, radius: float) -> np.ndarray:
    """Whether a disc of ``radius`` [d.u.] at each point fits in the maze, per pymunk, (B,)."""
    return pymunk_inside(space, xy) & (pymunk_wall_distance(space, xy) >= radius)
