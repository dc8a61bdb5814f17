"""T-maze geometry: wall segments, the sign, free space and arm classification.

All dimensions come from :class:`tmaze.config.EnvConfig`; nothing here is a constant of the
maze. Coordinates are in distance units [d.u.]; the main corridor runs along +y.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from tmaze.config import EnvConfig

LEFT, RIGHT, NEITHER = 0, 1, 2
OUTCOME_NAMES = ("left", "right", "neither")
#: Row of :attr:`MazeGeometry.hues` / ``is_sign`` with the sign unlit: every segment a wall.
UNLIT = 2


@dataclass(frozen=True)
class MazeGeometry:
    """Static walls of one T-maze and the two possible sign placements.

    Attributes
    ----------
    starts, ends : ndarray, shape (S, 2)
        Segment end points [d.u.]. The corridor walls are split so that the sign stretch is a
        segment of its own on each side.
    hues : ndarray, shape (3, S)
        Normalised hue of every segment when the sign is lit on the left (row 0) or right
        (row 1), and when it is not lit (row :data:`UNLIT`: the sign's stretch is wall-blue).
    is_sign : ndarray, shape (3, S), bool
        Which segment is the red sign for each row of ``hues`` (none in the unlit row).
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
        is_sign = np.array(
            [
                [k == "sign_left" for k in kinds],
                [k == "sign_right" for k in kinds],
                [False] * len(kinds),  # UNLIT
            ]
        )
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

    @cached_property
    def columns(self) -> SegmentColumns:
        """Per-segment constants as ``(S, 1)`` columns, for computations laid out ``(S, B)``."""
        return SegmentColumns.of(self.starts, self.ends)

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
        # Laid out (segments, points) so that every ufunc loops over the long points axis.
        c = self.columns
        x, y = xy[:, 0], xy[:, 1]
        apx, apy = x - c.ax, y - c.ay  # (S, B)
        s = apx * c.ex
        s += apy * c.ey
        s /= c.ee
        np.clip(s, 0.0, 1.0, out=s)
        fx, fy = s * c.ex, s * c.ey
        fx += c.ax
        fy += c.ay  # foot of the perpendicular, clipped to the segment
        apx = np.subtract(x, fx, out=apx)
        apy = np.subtract(y, fy, out=apy)
        apx *= apx
        apy *= apy
        apx += apy
        d = np.sqrt(apx, out=apx)  # (S, B)
        k, cols = first_argmin(d, c.index), np.arange(xy.shape[0])
        return d[k, cols], np.column_stack([fx[k, cols], fy[k, cols]])

    def is_free(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Whether a disc of ``radius`` [d.u.] centred at each point fits in the maze, shape (B,)."""
        return self.inside(xy) & (self.wall_distance(xy)[0] >= radius)

    def crosses_wall(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Whether the straight move from ``p`` to ``q`` (each (B, 2)) crosses any wall, (B,)."""
        c = self.columns
        px, py = p[:, 0], p[:, 1]
        dx, dy = q[:, 0] - px, q[:, 1] - py  # (B,)
        denom = dx * c.ey
        denom -= dy * c.ex  # (S, B)
        apx, apy = c.ax - px, c.ay - py
        with np.errstate(divide="ignore", invalid="ignore"):
            t = apx * c.ey
            t -= apy * c.ex
            t /= denom
            s = apx * dy
            s -= apy * dx
            s /= denom
        # denom == 0 makes t and s infinite or NaN, which fail the range tests below anyway
        hit = t >= 0
        hit &= t <= 1
        hit &= s >= 0
        hit &= s <= 1
        return hit.any(axis=0)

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


@dataclass(frozen=True)
class SegmentColumns:
    """Wall segments as ``(S, 1)`` columns: start ``ax, ay``, direction ``ex, ey`` (end - start),
    squared length ``ee``; ``index`` is ``arange(S)`` as a column."""

    ax: np.ndarray
    ay: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    ee: np.ndarray
    index: np.ndarray

    @classmethod
    def of(cls, starts: np.ndarray, ends: np.ndarray) -> SegmentColumns:
        e = ends - starts
        col = lambda v: np.ascontiguousarray(v, dtype=np.float64).reshape(-1, 1)  # noqa: E731
        return cls(
            ax=col(starts[:, 0]),
            ay=col(starts[:, 1]),
            ex=col(e[:, 0]),
            ey=col(e[:, 1]),
            ee=col((e * e).sum(-1)),
            index=np.arange(len(starts)).reshape(-1, 1),
        )


def first_argmin(v: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``v.argmin(axis=0)`` of an (S, N) array, the same indices, faster.

    numpy's argmin along a short axis costs tens of ns per column; a min-reduce over the
    rows and one comparison are vectorised over N. Ties go to the lowest row, as argmin's.
    ``index`` is ``arange(S)`` as a column.
    """
    n_rows = v.shape[0]
    # branch-free: rows equal to the column minimum score n_rows - row, the others 0
    k = n_rows - ((v == np.minimum.reduce(v, axis=0)) * (n_rows - index)).max(axis=0)
    odd = k == n_rows  # only columns holding a NaN (argmin picks the first NaN)
    if odd.any():
        k[odd] = v[:, odd].argmin(axis=0)
    return k
