"""Frames of the T-maze seen from above, for the gymnasium view's ``rgb_array`` and ``human``
render modes.

A frame is a numpy raster (no plotting library): the static layers (outside, free space, the
goal arm, walls and sign) are drawn once per (sign side, sign lit) and cached, so a frame
costs only its moving layers (the path so far, the sensor rays and the robot). Nothing here
touches the simulator's state or random streams: the rays are recast, noise-free, from the
pose alone.

Colours (RGB, uint8), the layers in drawing order:

==============  =================  ==================================================
layer           colour             meaning
==============  =================  ==================================================
outside         (60, 60, 60)       not part of the maze
free space      (245, 245, 245)
goal            (200, 240, 200)    the arm the robot must end in (the reward region,
                                   :meth:`~tmaze.sim.geometry.MazeGeometry.classify`)
walls           (40, 70, 200)      blue, as the sensors read them
sign            (220, 30, 30)      red, on its wall while the light sign is on
path            (255, 140, 0)      the positions driven so far this episode
ray, wall       (0, 170, 200)      each sensor ray from the robot's centre to its hit
ray, sign       (230, 0, 180)      a ray whose hit is the lit sign
ray, nothing    (185, 185, 185)    a ray with nothing within range (drawn to its range)
robot           (20, 20, 20)       body disc, heading tick (250, 200, 0)
==============  =================  ==================================================

A sensor's cone has ``robot.rays_per_sensor`` rays and reports the nearest hit among them:
that ray is drawn in the colour above, the cone's other rays in its pale version
(``pale_*``: halfway to the free-space colour). So a saturated sign-coloured ray appears
exactly when that sensor reads the sign (``info["sees_sign"]``), and a pale one shows a ray
of the cone on the sign while a nearer wall is what the sensor reports.
"""

from __future__ import annotations

import os
import sys

import numpy as np

from tmaze.config import RobotConfig
from tmaze.sim.geometry import UNLIT, MazeGeometry
from tmaze.sim.sensors import cast_rays, ray_angles

__all__ = [
    "COLOURS",
    "FRAME_WIDTH",
    "FrameRenderer",
    "HumanWindow",
    "human_render_error",
    "ray_hits",
    "render_frame",
]

FRAME_WIDTH = 480
"""[px] width of a rendered frame; the height follows the maze's aspect ratio."""

MARGIN = 10.0
"""[d.u.] outside strip drawn around the maze."""

COLOURS: dict[str, tuple[int, int, int]] = {
    "outside": (60, 60, 60),
    "free": (245, 245, 245),
    "goal": (200, 240, 200),
    "wall": (40, 70, 200),
    "sign": (220, 30, 30),
    "path": (255, 140, 0),
    "ray_wall": (0, 170, 200),
    "ray_sign": (230, 0, 180),
    "ray_none": (185, 185, 185),
    "pale_ray_wall": (122, 208, 222),
    "pale_ray_sign": (238, 122, 212),
    "pale_ray_none": (215, 215, 215),
    "body": (20, 20, 20),
    "heading": (250, 200, 0),
}
"""RGB of every layer (see the module docstring)."""


def ray_hits(
    geometry: MazeGeometry,
    robot: RobotConfig,
    pose: np.ndarray,
    sign_side: int,
    sign_lit: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where every sensor ray of one robot ends, as the sensors cast them (noise-free).

    Parameters
    ----------
    geometry : MazeGeometry
    robot : RobotConfig
    pose : ndarray, shape (3,)
        x [d.u.], y [d.u.], heading [deg].
    sign_side : int
        0 left, 1 right.
    sign_lit : bool
        Whether the light sign is on (unlit, no ray sees it).

    Returns
    -------
    ends : ndarray, shape (n * rays_per_sensor, 2)
        [d.u.] the hit point, or the point at the ray's full length (``radius +
        sensor_range`` from the centre) when nothing is within range.
    hit : ndarray of bool, shape (n * rays_per_sensor,)
    sees_sign : ndarray of bool, shape (n * rays_per_sensor,)
        Whether the ray's hit is the lit sign.
    read : ndarray of bool, shape (n * rays_per_sensor,)
        The ray each sensor reports: the nearest of its cone, the first among equals, as in
        :func:`~tmaze.sim.sensors.read_sensors`. Rays are ordered sensor by sensor (index 0
        the rightmost), ``rays_per_sensor`` each.
    """
    pose = np.asarray(pose, dtype=np.float64)
    cones = ray_angles(robot)  # (n, k)
    angles = np.deg2rad(pose[2] + cones.ravel())  # (R,)
    length = robot.radius + robot.sensor_range  # the sensors' own ray length
    dist, seg = cast_rays(geometry, pose[None, :2], angles[None, :], length)
    dist, seg = dist[0], seg[0]
    hit = seg >= 0
    reach = np.where(hit, dist, length)
    ends = pose[:2] + reach[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    row = sign_side if sign_lit else UNLIT
    sees_sign = hit & np.asarray(geometry.is_sign[row], bool)[np.maximum(seg, 0)]
    n, k = cones.shape
    read = np.zeros((n, k), dtype=bool)
    read[np.arange(n), np.argmin(dist.reshape(n, k), axis=1)] = True  # inf where no hit
    return ends, hit, sees_sign, read.ravel()


class FrameRenderer:
    """Draws frames of one maze for one robot.

    Parameters
    ----------
    geometry : MazeGeometry
    robot : RobotConfig
        Its radius sizes the body, its sensors give the rays.
    width : int
        [px] frame width; the height follows the maze's aspect ratio.
    """

    def __init__(self, geometry: MazeGeometry, robot: RobotConfig, width: int = FRAME_WIDTH):
        if width < 16:
            raise ValueError(f"width must be >= 16 px, got {width}")
        self.geometry = geometry
        self.robot = robot
        self.width = int(width)
        e = geometry.env
        self.x0 = e.arm_left_end_x - MARGIN
        self.y1 = e.junction_y + e.arm_width + MARGIN
        self.scale = self.width / (e.arm_right_end_x + MARGIN - self.x0)  # [px per d.u.]
        self.height = max(1, round((self.y1 + MARGIN) * self.scale))
        self._backgrounds: dict[tuple[int, bool, bool], np.ndarray] = {}

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, 3) of every frame."""
        return self.height, self.width, 3

    def _grid(self) -> np.ndarray:
        """World coordinates [d.u.] of every pixel centre, shape (H, W, 2)."""
        xs = self.x0 + (np.arange(self.width) + 0.5) / self.scale
        ys = self.y1 - (np.arange(self.height) + 0.5) / self.scale
        return np.stack(np.meshgrid(xs, ys), axis=-1)

    def pixels(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of world points [d.u.], shape (N, 2) -> two (N,) int arrays (may
        lie outside the frame)."""
        cols = np.floor((points[:, 0] - self.x0) * self.scale).astype(np.int64)
        rows = np.floor((self.y1 - points[:, 1]) * self.scale).astype(np.int64)
        return rows, cols

    def _paint(self, image: np.ndarray, points: np.ndarray, colour: str, thickness: int) -> None:
        rows, cols = self.pixels(points)
        h, w = image.shape[:2]
        for dr in range(-thickness, thickness + 1):
            for dc in range(-thickness, thickness + 1):
                r, c = rows + dr, cols + dc
                ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
                image[r[ok], c[ok]] = COLOURS[colour]

    def _lines(
        self, image: np.ndarray, starts: np.ndarray, ends: np.ndarray, colour: str, thickness: int
    ) -> None:
        """Segments ``starts[k] -> ends[k]`` (shape (K, 2) each), two samples per pixel."""
        if len(starts) == 0:
            return
        n = max(2, int(np.ceil(np.hypot(*(ends - starts).T).max() * self.scale * 2)))
        f = np.linspace(0.0, 1.0, n)[None, :, None]
        points = starts[:, None, :] + f * (ends - starts)[:, None, :]
        self._paint(image, points.reshape(-1, 2), colour, thickness)

    def background(self, sign_side: int, sign_lit: bool = True, goal: bool = True) -> np.ndarray:
        """The static layers (outside, free space, goal arm, walls, sign); cached, read-only.

        Parameters
        ----------
        sign_side : int
            0 left, 1 right: where the sign is and which arm is the goal.
        sign_lit : bool
            Whether the sign is drawn (unlit, it is the wall it is set in).
        goal : bool
            Whether the goal arm is tinted.

        Returns
        -------
        ndarray of uint8, shape (H, W, 3)
        """
        key = (int(sign_side), bool(sign_lit), bool(goal))
        if key not in self._backgrounds:
            g = self.geometry
            grid = self._grid()
            image = np.empty(self.shape, dtype=np.uint8)
            image[:] = COLOURS["outside"]
            inside = g.inside(grid)
            image[inside] = COLOURS["free"]
            if goal:
                arm = g.classify(grid.reshape(-1, 2)).reshape(inside.shape) == sign_side
                image[inside & arm] = COLOURS["goal"]
            sign = np.asarray(g.is_sign[sign_side], bool) & sign_lit
            self._lines(image, g.starts[~sign], g.ends[~sign], "wall", 1)
            self._lines(image, g.starts[sign], g.ends[sign], "sign", 2)
            image.flags.writeable = False  # shared by every frame of this key
            self._backgrounds[key] = image
        return self._backgrounds[key]

    def frame(
        self,
        pose: np.ndarray,
        sign_side: int,
        sign_lit: bool = True,
        path: np.ndarray | None = None,
        rays: bool = True,
        goal: bool = True,
    ) -> np.ndarray:
        """One frame.

        Parameters
        ----------
        pose : ndarray, shape (3,)
            x [d.u.], y [d.u.], heading [deg].
        sign_side : int
            0 left, 1 right.
        sign_lit : bool
            Whether the light sign is on.
        path : ndarray, shape (T, 2), optional
            [d.u.] positions driven so far, oldest first; drawn as a polyline.
        rays : bool
            Whether the sensor rays are drawn.
        goal : bool
            Whether the goal arm is tinted.

        Returns
        -------
        ndarray of uint8, shape (H, W, 3)
            A fresh array; row 0 is the top of the maze (largest y).
        """
        image = self.background(sign_side, sign_lit, goal).copy()
        pose = np.asarray(pose, dtype=np.float64)
        if path is not None and len(path) > 1:
            p = np.asarray(path, dtype=np.float64)[:, :2]
            self._lines(image, p[:-1], p[1:], "path", 1)
        if rays:
            ends, hit, sees, read = ray_hits(self.geometry, self.robot, pose, sign_side, sign_lit)
            origin = np.broadcast_to(pose[:2], ends.shape)
            # the rays the sensors report over the others, sign-seeing ones last of each
            for prefix, rows in (("pale_", ~read), ("", read)):
                for colour, which in (
                    ("ray_none", ~hit),
                    ("ray_wall", hit & ~sees),
                    ("ray_sign", sees),
                ):
                    mask = rows & which
                    self._lines(image, origin[mask], ends[mask], prefix + colour, 0)
        self._robot(image, pose)
        return image

    def _robot(self, image: np.ndarray, pose: np.ndarray) -> None:
        x, y, heading = (float(v) for v in pose)
        r = self.robot.radius
        # the body disc, tested over its bounding box only (not the whole frame)
        rows, cols = self.pixels(np.array([[x - r, y + r], [x + r, y - r]]))
        r0, r1 = max(rows[0], 0), min(rows[1] + 1, self.height)
        c0, c1 = max(cols[0], 0), min(cols[1] + 1, self.width)
        if r0 < r1 and c0 < c1:
            xs = self.x0 + (np.arange(c0, c1) + 0.5) / self.scale
            ys = self.y1 - (np.arange(r0, r1) + 0.5) / self.scale
            body = np.hypot(xs[None, :] - x, ys[:, None] - y) <= r
            image[r0:r1, c0:c1][body] = COLOURS["body"]
        ahead = np.linspace(0.0, 1.6 * r, 32)[:, None]
        direction = np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading))])
        self._paint(image, np.array([x, y]) + ahead * direction, "heading", 1)


def render_frame(
    geometry: MazeGeometry,
    robot: RobotConfig,
    pose: np.ndarray,
    sign_side: int,
    width: int = FRAME_WIDTH,
    sign_lit: bool = True,
    path: np.ndarray | None = None,
) -> np.ndarray:
    """One frame with every layer (:meth:`FrameRenderer.frame`), without a cached renderer.

    Returns
    -------
    ndarray of uint8, shape (H, W, 3)
    """
    return FrameRenderer(geometry, robot, width).frame(pose, sign_side, sign_lit, path)


_NON_INTERACTIVE = frozenset({"agg", "cairo", "pdf", "pgf", "ps", "svg", "template"})


def human_render_error() -> str | None:
    """Why ``render_mode="human"`` cannot open a window here, as one line, or None if it can.

    A window needs an interactive matplotlib backend and, on Linux and the BSDs, a display
    (``$DISPLAY`` or ``$WAYLAND_DISPLAY``). Resolving the backend imports ``matplotlib.pyplot``.
    """
    advice = "use render_mode='rgb_array' and show or save the frames yourself"
    if not sys.platform.startswith(("win", "darwin")) and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return f"render_mode='human' needs a display, and $DISPLAY is not set here; {advice}"
    import matplotlib.pyplot as plt

    backend = plt.get_backend().lower()
    if backend in _NON_INTERACTIVE:
        return (
            f"render_mode='human' needs an interactive matplotlib backend, and it is {backend!r} "
            f"(MPLBACKEND / matplotlib.use); {advice}"
        )
    return None


class HumanWindow:
    """A matplotlib window that shows frames at a fixed rate (the ``human`` render mode).

    Parameters
    ----------
    fps : float
        [1/s] frames per second: :meth:`show` waits ``1 / fps`` s in the GUI event loop.
    title : str
        Window title.

    Raises
    ------
    RuntimeError
        One line, from :func:`human_render_error`, where no window can open.
    """

    def __init__(self, fps: float, title: str = "tmaze") -> None:
        error = human_render_error()
        if error is not None:
            raise RuntimeError(error)
        import matplotlib.pyplot as plt

        self.fps = float(fps)
        self.title = title
        self._plt = plt
        self._figure = None
        self._image = None

    def show(self, frame: np.ndarray) -> None:
        """Show ``frame`` (H, W, 3 uint8), opening the window on the first call (and again if
        the user closed it)."""
        plt = self._plt
        if self._figure is None or not plt.fignum_exists(self._figure.number):
            self._figure = plt.figure(
                self.title, figsize=(frame.shape[1] / 80, frame.shape[0] / 80)
            )
            ax = self._figure.add_axes((0.0, 0.0, 1.0, 1.0))
            ax.set_axis_off()
            self._image = ax.imshow(frame, interpolation="nearest")
            plt.show(block=False)
        else:
            self._image.set_data(frame)
            self._figure.canvas.draw_idle()
        plt.pause(1.0 / self.fps)  # draws and keeps the window responsive

    def close(self) -> None:
        """Close the window (idempotent)."""
        if self._figure is not None:
            self._plt.close(self._figure)
            self._figure = None
            self._image = None
