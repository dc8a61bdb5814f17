"""T-maze geometry: wall segments, the sign, free space and arm classification.

All dimensions come from :class:`tmaze.config.EnvConfig`; nothing here is a constant of the
maze. Coordinates are in distance units [d.u.]; the main corridor runs along +y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmaze.config import EnvConfig

LEFT, RIGHT, NEITHER = 0, 1, 2
OUTCOME_NAMES = ("left", "right", "neither")


@dataclass(frozen=True)
class MazeGeometry:
    """Static walls of one T-maze and the two possible sign placements.

    Attributes
    ----------
    starts, ends : ndarray, shape (S, 2)
        Segment end points [d.u.]. The corridor walls are split so that the sign stretch is a
        segment of its own on each side.
    hues : ndarray, shape (2, S)
        Normalised hue of every segment when the sign is on the left (row 0) or right (row 1).
    is_sign : ndarray, shape (2, S), bool
        Which segment is the red sign for each sign side.
    """

    env: EnvConfig
    starts: np.ndarray
    ends: np.ndarray
    hues: np.ndarray
    is_sign: np.ndarray

    @classmethod
    def from_config(cls, env: EnvConfig) -> MazeGeometry:
        xl, xr = env.corridor_left_x, env.corridor_right_x
        j, w = env.junction_y, env.arm_width
        s0, s1 = env.sign_y_min, env.sign_y_max
        # Counter-clockwise outline; the two corridor walls are cut at the sign stretch.
        points = [
            (xl, 0.0, "wall"),
            (xr, 0.0, "wall"),
            (xr, s0, "sign_right"),
            (xr, s1, "wall"),
            (xr, j, "wall"),
            (env.arm_right_end_x, j, "wall"),
            (env.arm_right_end_x, j + w, "wall"),
            (env.arm_left_end_x, j + w, "wall"),
            (env.arm_left_end_x, j, "wall"),
            (xl, j, "wall"),
            (xl, s1, "sign_left"),
            (xl, s0, "wall"),
        ]
        starts = np.array([(x, y) for x, y, _ in points], dtype=np.float64)
        ends = np.roll(starts, -1, axis=0)
        kinds = [k for _, _, k in points]
        is_sign = np.array([[k == "sign_left" for k in kinds], [k == "sign_right" for k in kinds]])
        hues = np.where(is_sign, env.sign_hue, env.wall_hue)
        return cls(env=env, starts=starts, ends=ends, hues=hues, is_sign=is_sign)

    @property
    def n_segments(self) -> int:
        return self.starts.shape[0]

    def inside(self, xy: np.ndarray) -> np.ndarray:
        """Whether points lie inside the T outline (not accounting for the robot's size).

        Parameters
        ----------
        xy : ndarray, shape (..., 2)

        Returns
        -------
        ndarray of bool, shape (...)
        """
        e = self.env
        x, y = xy[..., 0], xy[..., 1]
        top = e.junction_y + e.arm_width
        corridor = (x >= e.corridor_left_x) & (x <= e.corridor_right_x) & (y >= 0) & (y <= top)
        arms = (x >= e.arm_left_end_x) & (x <= e.arm_right_end_x) & (y >= e.junction_y) & (y <= top)
        return corridor | arms

    def wall_distance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance from points to the nearest wall, and the nearest wall point.

        Parameters
        ----------
        xy : ndarray, shape (B, 2)

        Returns
        -------
        distance : ndarray, shape (B,)  [d.u.]
        nearest : ndarray, shape (B, 2)  [d.u.]
        """
        a, ab = self.starts, self.ends - self.starts  # (S, 2)
        ap = xy[:, None, :] - a[None]  # (B, S, 2)
        s = np.clip((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)  # (B, S)
        foot = a[None] + s[..., None] * ab[None]
        d = np.linalg.norm(xy[:, None, :] - foot, axis=-1)
        k = d.argmin(axis=1)
        rows = np.arange(xy.shape[0])
        return d[rows, k], foot[rows, k]

    def is_free(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Whether a disc of ``radius`` [d.u.] centred at each point fits in the maze, shape (B,)."""
        return self.inside(xy) & (self.wall_distance(xy)[0] >= radius)

    def crosses_wall(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Whether the straight move from ``p`` to ``q`` (each (B, 2)) crosses any wall, (B,)."""
        a, e = self.starts, self.ends - self.starts
        d = q - p  # (B, 2)
        denom = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]  # (B, S)
        ap = a[None] - p[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ap[..., 0] * e[None, :, 1] - ap[..., 1] * e[None, :, 0]) / denom
            s = (ap[..., 0] * d[:, None, 1] - ap[..., 1] * d[:, None, 0]) / denom
        hit = (denom != 0) & (t >= 0) & (t <= 1) & (s >= 0) & (s <= 1)
        return hit.any(axis=1)

    def classify(self, xy: np.ndarray) -> np.ndarray:
        """Outcome of final positions: ``LEFT`` (0), ``RIGHT`` (1) or ``NEITHER`` (2).

        A run ends in the left arm when x < the main corridor's left wall (the paper's
        criterion, abscissa < 300) and y is within the arm; symmetrically for the right arm.

        Parameters
        ----------
        xy : ndarray, shape (B, 2)

        Returns
        -------
        ndarray of int, shape (B,)
        """
        e = self.env
        y_ok = (xy[:, 1] >= e.junction_y) & (xy[:, 1] <= e.junction_y + e.arm_width)
        out = np.full(xy.shape[0], NEITHER, dtype=np.int64)
        out[y_ok & (xy[:, 0] < e.corridor_left_x)] = LEFT
        out[y_ok & (xy[:, 0] > e.corridor_right_x)] = RIGHT
        return out

    def reached_goal(self, xy: np.ndarray, side: np.ndarray) -> np.ndarray:
        """Whether each robot is at the goal (G1 left, G2 right) of its own ``side``, (B,)."""
        e = self.env
        arm = self.classify(xy)
        left_goal = xy[:, 0] <= e.arm_left_end_x + e.goal_depth
        right_goal = xy[:, 0] >= e.arm_right_end_x - e.goal_depth
        return np.where(side == LEFT, (arm == LEFT) & left_goal, (arm == RIGHT) & right_goal)
