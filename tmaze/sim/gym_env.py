"""A single-robot ``gymnasium.Env`` view of the batched simulator.

:class:`TMazeEnv` drives a :class:`~tmaze.sim.batch.BatchSim` of batch size 1, so it has the
same physics, sensors and noise model as the evaluator; nothing here is simulated twice.
``import tmaze`` registers it as ``tmaze/TMaze-v0``::

    import gymnasium, tmaze
    env = gymnasium.make("tmaze/TMaze-v0", env_name="B", robot_name="sensors3",
                         render_mode="rgb_array")
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from tmaze import ENV_ID, register_gymnasium_env
from tmaze.config import EnvConfig, RobotConfig
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import OUTCOME_NAMES, MazeGeometry

__all__ = ["ENV_ID", "TMazeEnv", "load_configs", "make_env", "register", "render_frame"]

FRAME_WIDTH = 480
"""[px] width of a rendered frame; the height follows the maze's aspect ratio."""


def load_configs(
    env_name: str = "A",
    robot_name: str = "sensors7",
    overrides: Sequence[str] = (),
) -> tuple[EnvConfig, RobotConfig]:
    """Compose the project's Hydra configs and return the env and robot groups.

    Parameters
    ----------
    env_name : str
        A file in ``conf/env`` without ``.yaml`` (``A``, ``B``, ``long``).
    robot_name : str
        A file in ``conf/robot`` (``sensors3``, ``sensors7``).
    overrides : sequence of str
        Further Hydra overrides, e.g. ``["env.corridor_scale=3"]``.

    Returns
    -------
    EnvConfig, RobotConfig
        Validated.
    """
    from tmaze.app import compose_config
    from tmaze.config import to_object

    cfg = compose_config("demonstrate", [f"env={env_name}", f"robot={robot_name}", *overrides])
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    env.validate("env")
    robot.validate("robot")
    return env, robot


class TMazeEnv(gymnasium.Env):
    """The road-sign T-maze (Antonelo et al., ICRA 2008) for a single robot.

    The robot starts near the bottom of the main corridor facing up, passes a red sign on the
    left or right corridor wall, and must turn into the arm on the sign's side at the
    junction. The sign is only visible early, so the controller has to remember it.

    Observation
    -----------
    ``Box(0, 1, (2 n,), float64)``, ``n = robot.n_sensors``:

    ========  =========================================================================
    index     meaning
    ========  =========================================================================
    0..n-1    distance readings of sensor positions -fov/2 (right) .. +fov/2 (left):
              ``(d - radius) / sensor_range`` clipped to [0, 1]; 0 touching, 1 nothing
              within ``robot.sensor_range`` [d.u.]
    n..2n-1   colour readings (normalised hue of the object seen): walls ``env.wall_hue``
              (blue, 0.667), sign ``env.sign_hue`` (red, 0.0), ``robot.empty_hue`` when
              nothing is within range
    ========  =========================================================================

    Gaussian noise of σ ``sensor_noise`` is added to every reading, then clipped to [0, 1].

    Action
    ------
    ``Box([-max_turn_deg, min_speed], [max_turn_deg, max_speed], float64)``:

    ======  =========================================================================
    index   meaning
    ======  =========================================================================
    0       turn [deg per step], counter-clockwise positive, clipped to ±max_turn_deg
    1       speed [d.u. per step], clipped to [min_speed, max_speed]
    ======  =========================================================================

    Actions outside the box are clipped, NaN acts as 0 and ±inf as the limit, never an
    error. Actuator noise N(0, turn_noise_deg), N(0, speed_noise) is added to the executed
    command. During the first ``env.warmup_steps`` steps the robot stands still whatever the
    action (the sensors still read).

    Rewards
    -------
    +1 on the last step when the final position lies in the arm on the sign's side (the
    paper's success criterion: left arm ``x < corridor_left_x``, right arm
    ``x > corridor_right_x``), 0 on every other step. The episode return is therefore the
    paper's per-run success indicator.

    Episode end
    -----------
    *Truncated* after ``env.warmup_steps + env.horizon`` steps (58 in env A, 66 in env B).
    *Terminated* never: the paper scores the position at the end of the fixed horizon, and a
    robot at the goal may still be judged only then. Collisions step the robot back and never
    end the episode.

    Starting state
    --------------
    ``(start_x, start_y, start_heading_deg)`` of the env config, jittered uniformly by
    ±``start_jitter_xy`` [d.u.] in x and y and ±``start_jitter_heading_deg`` [deg]; the sign
    side is 0 (left) or 1 (right) with equal probability, or ``options["sign_side"]``.

    Info
    ----
    ``sign_side`` (0/1), ``pose`` (x, y, heading [deg]), ``t`` (steps taken), ``collided``,
    ``sees_sign`` (per sensor position), and on the last step ``outcome``
    (``"left"``, ``"right"``, ``"neither"``) and ``is_success``.

    Parameters
    ----------
    env : EnvConfig
    robot : RobotConfig
    sensor_noise : float, optional
        σ of the sensor noise; defaults to ``robot.sensor_noise``.
    render_mode : {None, "rgb_array"}
        ``"rgb_array"``: :meth:`render` returns the maze, the sign and the robot as an
        (H, W, 3) uint8 image (:func:`render_frame`).
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        env: EnvConfig,
        robot: RobotConfig,
        sensor_noise: float | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r} not supported; allowed: None, rgb_array")
        self.render_mode = render_mode
        self.sim = BatchSim(env, robot, sensor_noise=sensor_noise)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(robot.n_inputs,), dtype=np.float64)
        self.action_space = spaces.Box(
            low=np.array([-robot.max_turn_deg, robot.min_speed]),
            high=np.array([robot.max_turn_deg, robot.max_speed]),
            dtype=np.float64,
        )
        self.max_episode_steps = self.sim.n_steps

    @classmethod
    def from_names(
        cls,
        env_name: str = "A",
        robot_name: str = "sensors7",
        sensor_noise: float | None = None,
        overrides: Sequence[str] = (),
        render_mode: str | None = None,
    ) -> TMazeEnv:
        """Make an env from config names, e.g. ``TMazeEnv.from_names("B", "sensors3")``.

        See :func:`load_configs` for the arguments.
        """
        env, robot = load_configs(env_name, robot_name, overrides)
        return cls(env, robot, sensor_noise=sensor_noise, render_mode=render_mode)

    @property
    def env_config(self) -> EnvConfig:
        return self.sim.env

    @property
    def robot_config(self) -> RobotConfig:
        return self.sim.robot

    def _info(self, collided: bool = False) -> dict[str, Any]:
        return {
            "sign_side": int(self.sim.sign_side[0]),
            "pose": self.sim.poses[0].copy(),
            "t": int(self.sim.t),
            "collided": bool(collided),
            "sees_sign": self.sim.sees_sign[0].copy(),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode.

        Parameters
        ----------
        seed : int, optional
            Reseeds ``self.np_random`` (gymnasium's seeding); the episode's randomness is
            drawn from it only.
        options : dict, optional
            ``{"sign_side": 0 | 1}`` fixes the sign side (0 left, 1 right).

        Returns
        -------
        observation : ndarray, shape (2 n,)
        info : dict
        """
        super().reset(seed=seed)
        # Both draws always happen, so the robot's noise stream is the same whether or not
        # the sign side is given in the options.
        drawn_side = int(self.np_random.integers(2))
        robot_seed = int(self.np_random.integers(np.iinfo(np.int64).max))
        side = drawn_side
        if options is not None and options.get("sign_side") is not None:
            side = int(options["sign_side"])
            if side not in (0, 1):
                raise ValueError(f"options['sign_side'] must be 0 (left) or 1 (right), got {side}")
        obs = self.sim.reset(np.array([side]), [np.random.default_rng(robot_seed)])
        return obs[0], self._info()

    def render(self) -> np.ndarray | None:
        """The current frame as an (H, W, 3) uint8 image (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            return None
        if self.sim.tape is None:
            raise RuntimeError("call reset() before render()")
        return render_frame(
            self.sim.geometry,
            self.robot_config.radius,
            self.sim.poses[0],
            int(self.sim.sign_side[0]),
            sign_lit=self.sim.sign_lit,
        )

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one step.

        Parameters
        ----------
        action : array_like, shape (2,)
            Turn [deg], speed [d.u.].

        Returns
        -------
        observation, reward, terminated, truncated, info
        """
        if self.sim.tape is None:
            raise RuntimeError("call reset() before step()")
        command = np.asarray(action, dtype=np.float64).reshape(1, 2)
        obs, collided = self.sim.step(command)
        info = self._info(bool(collided[0]))
        truncated = self.sim.t >= self.sim.n_steps
        reward = 0.0
        if truncated:
            outcome = int(self.sim.outcome()[0])
            success = outcome == int(self.sim.sign_side[0])
            info["outcome"] = OUTCOME_NAMES[outcome]
            info["is_success"] = success
            reward = 1.0 if success else 0.0
        return obs[0], reward, False, bool(truncated), info


def make_env(
    env_name: str = "A",
    robot_name: str = "sensors7",
    sensor_noise: float | None = None,
    overrides: Sequence[str] = (),
    render_mode: str | None = None,
) -> TMazeEnv:
    """The entry point of ``gymnasium.make("tmaze/TMaze-v0", ...)``: :meth:`TMazeEnv.from_names`.

    The env truncates itself, so no ``TimeLimit`` wrapper is needed.
    """
    return TMazeEnv.from_names(env_name, robot_name, sensor_noise, overrides, render_mode)


register = register_gymnasium_env
"""Register ``tmaze/TMaze-v0`` (``import tmaze`` already did)."""


def render_frame(
    geometry: MazeGeometry,
    radius: float,
    pose: np.ndarray,
    sign_side: int,
    width: int = FRAME_WIDTH,
    sign_lit: bool = True,
) -> np.ndarray:
    """The maze seen from above: free space, walls (blue), the sign (red, when lit) and the
    robot.

    Parameters
    ----------
    geometry : MazeGeometry
    radius : float
        [d.u.] robot body radius.
    pose : ndarray, shape (3,)
        x [d.u.], y [d.u.], heading [deg].
    sign_side : int
        0 left, 1 right.
    width : int
        [px] image width.
    sign_lit : bool
        Whether the light sign is on (unlit, it is drawn as the wall it is set in).

    Returns
    -------
    ndarray of uint8, shape (H, W, 3)
        Row 0 is the top of the maze (largest y).
    """
    e = geometry.env
    margin = 10.0  # [d.u.]
    x0, x1 = e.arm_left_end_x - margin, e.arm_right_end_x + margin
    y0, y1 = -margin, e.junction_y + e.arm_width + margin
    scale = width / (x1 - x0)  # [px per d.u.]
    height = max(1, round((y1 - y0) * scale))
    xs = x0 + (np.arange(width) + 0.5) / scale
    ys = y1 - (np.arange(height) + 0.5) / scale
    grid = np.stack(np.meshgrid(xs, ys), axis=-1)  # (H, W, 2) world coordinates
    image = np.full((height, width, 3), 60, dtype=np.uint8)
    image[geometry.inside(grid)] = (245, 245, 245)

    def paint(points: np.ndarray, colour: tuple[int, int, int], thickness: int) -> None:
        cols = ((points[:, 0] - x0) * scale).astype(int)
        rows = ((y1 - points[:, 1]) * scale).astype(int)
        for dr in range(-thickness, thickness + 1):
            for dc in range(-thickness, thickness + 1):
                r, c = rows + dr, cols + dc
                ok = (r >= 0) & (r < height) & (c >= 0) & (c < width)
                image[r[ok], c[ok]] = colour

    for k in range(geometry.n_segments):
        a, b = geometry.starts[k], geometry.ends[k]
        n = max(2, int(np.hypot(*(b - a)) * scale * 2))
        line = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        sign = sign_lit and bool(geometry.is_sign[sign_side, k])
        paint(line, (220, 30, 30) if sign else (40, 70, 200), 2 if sign else 1)
    x, y, heading = (float(v) for v in pose)
    body = np.hypot(grid[..., 0] - x, grid[..., 1] - y) <= radius
    image[body] = (20, 20, 20)
    ahead = np.linspace(0.0, 1.6 * radius, 32)[:, None]
    direction = np.array([np.cos(np.radians(heading)), np.sin(np.radians(heading))])
    paint(np.array([x, y]) + ahead * direction, (250, 200, 0), 1)
    return image
