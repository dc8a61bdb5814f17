"""Robot kinematics: actuator limits, actuator noise and collisions, for a batch of robots.

A step turns first, then drives straight along the new heading. A move that would leave the
free space (disc of ``radius`` inside the maze) or cross a wall is a collision: the robot
stays at its previous position, steps back ``collision_step_back`` [d.u.] against the attempted
motion when that spot is free, and turns ``collision_turn_deg`` [deg] away from the nearest wall.
Collisions never end an episode, and every step ends inside the free space.
"""

from __future__ import annotations

import numpy as np

from tmaze.config import RobotConfig
from tmaze.sim.geometry import MazeGeometry


def sanitize_commands(robot: RobotConfig, commands: np.ndarray) -> np.ndarray:
    """Clip commands to the actuator limits; non-finite values are made deterministic.

    NaN becomes 0 (no turn, no speed); +inf / -inf become the upper / lower limit.

    Parameters
    ----------
    commands : ndarray, shape (B, 2)
        Turn [deg per step], speed [d.u. per step].

    Returns
    -------
    ndarray, shape (B, 2)
    """
    c = np.asarray(commands, dtype=np.float64)
    lo = np.array([-robot.max_turn_deg, robot.min_speed])
    hi = np.array([robot.max_turn_deg, robot.max_speed])
    c = np.where(np.isnan(c), 0.0, c)
    return np.clip(c, lo, hi)


def move(
    geometry: MazeGeometry,
    robot: RobotConfig,
    poses: np.ndarray,
    executed: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Apply executed (already clipped and noisy) commands to a batch of poses.

    Parameters
    ----------
    poses : ndarray, shape (B, 3)
        x [d.u.], y [d.u.], heading [deg]; every pose must be in the free space.
    executed : ndarray, shape (B, 2)
        Executed turn [deg] and speed [d.u.] of this step.

    Returns
    -------
    new_poses : ndarray, shape (B, 3)
    collided : ndarray of bool, shape (B,)
    """
    heading = poses[:, 2] + executed[:, 0]
    h = np.deg2rad(heading)
    direction = np.column_stack([np.cos(h), np.sin(h)])
    xy = poses[:, :2]
    target = xy + executed[:, 1:2] * direction
    # is_free(target) spelled out, to keep the nearest wall points for the turn below
    distance, nearest = geometry.wall_distance(target)
    free = geometry.inside(target) & (distance >= robot.radius)
    collided = ~free | geometry.crosses_wall(xy, target)
    if not collided.any():
        heading = (heading + 180.0) % 360.0 - 180.0
        return np.column_stack([target, heading]), collided
    new_xy = np.where(collided[:, None], xy, target)
    idx = np.flatnonzero(collided)
    xy_c, direction_c = xy[idx], direction[idx]
    # back off against the attempted motion (a robot reversing into a wall moves forward)
    backwards = np.where(executed[idx, 1] >= 0, 1.0, -1.0)[:, None]
    back = xy_c - robot.collision_step_back * backwards * direction_c
    back_ok = geometry.is_free(back, robot.radius) & ~geometry.crosses_wall(xy_c, back)
    new_xy[idx] = np.where(back_ok[:, None], back, xy_c)
    away = xy_c - nearest[idx]  # points from the wall into the free space
    # turn towards the side the wall normal lies on (cross product's sign)
    cross = direction_c[:, 0] * away[:, 1] - direction_c[:, 1] * away[:, 0]
    turn = np.where(cross >= 0, 1.0, -1.0) * robot.collision_turn_deg
    heading[idx] = heading[idx] + turn
    heading = (heading + 180.0) % 360.0 - 180.0
    return np.column_stack([new_xy, heading]), collided
