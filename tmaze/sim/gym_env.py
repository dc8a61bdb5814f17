"""A single-robot ``gymnasium.Env`` view of the batched simulator.

:class:`TMazeEnv` drives a :class:`~tmaze.sim.batch.BatchSim` of batch size 1, so it has the
same physics, sensors and noise model as the evaluator; nothing here is simulated twice.
``import tmaze`` registers it as ``tmaze/TMaze-v0``::

    import gymnasium, tmaze
    env = gymnasium.make("tmaze/TMaze-v0", render_mode="rgb_array")   # env A, sensors7
    env = gymnasium.make("tmaze/TMaze-B-v0", robot_name="sensors3", render_mode="human")

Each env has an id of its own (:data:`tmaze.ENV_IDS`: ``TMaze-v0`` is A, ``TMaze-B-v0`` B,
``TMaze-long-v0`` ``long``) whose ``max_episode_steps`` is that env's episode length (58, 66,
79), so ``gymnasium.make`` wraps it in a ``TimeLimit`` that ends where the env itself does.
Another horizon (``overrides=["env.horizon=..."]``) runs ``TMazeEnv.max_episode_steps`` steps:
pass that as ``max_episode_steps`` (a smaller value cuts episodes before they are scored;
``-1`` drops the wrapper, the env still ends itself).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from tmaze import DEFAULT_EPISODE_STEPS, ENV_ID, ENV_IDS, register_gymnasium_env
from tmaze.config import EnvConfig, RobotConfig
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import OUTCOME_NAMES
from tmaze.sim.render import FRAME_WIDTH, FrameRenderer, HumanWindow, render_frame

__all__ = [
    "DEFAULT_EPISODE_STEPS",
    "ENV_ID",
    "ENV_IDS",
    "FRAME_WIDTH",
    "TMazeEnv",
    "load_configs",
    "make_env",
    "register",
    "render_frame",
]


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
    *Truncated* after ``env.warmup_steps + env.horizon`` steps (58 in env A, 66 in env B),
    :attr:`max_episode_steps`; ``gymnasium.make`` adds a ``TimeLimit`` of the registration's
    58 (env A's) or of its ``max_episode_steps`` argument (see the module docstring).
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
    render_mode : {None, "rgb_array", "human"}
        ``"rgb_array"``: :meth:`render` returns the current frame, an (H, W, 3) uint8 image of
        the maze, the sign, the goal arm, the path driven so far this episode, the sensor
        rays and the robot (:class:`tmaze.sim.render.FrameRenderer`, colours in
        :mod:`tmaze.sim.render`). ``"human"``: the same frames in a matplotlib window,
        refreshed by every :meth:`reset` and :meth:`step` at ``metadata["render_fps"]``;
        where no window can open (no display, a non-interactive backend) the constructor
        raises a one-line ``RuntimeError`` saying so. Rendering never changes the episode:
        observations, rewards and infos are the same in every mode.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "render_fps": 10}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        env: EnvConfig,
        robot: RobotConfig,
        sensor_noise: float | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, *self.metadata["render_modes"]):
            allowed = ", ".join(["None", *self.metadata["render_modes"]])
            raise ValueError(f"render_mode {render_mode!r} not supported; allowed: {allowed}")
        # before the simulator is built: no window, no env (a one-line error)
        self._window = HumanWindow(self.metadata["render_fps"]) if render_mode == "human" else None
        self.render_mode = render_mode
        self.sim = BatchSim(env, robot, sensor_noise=sensor_noise)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(robot.n_inputs,), dtype=np.float64)
        self.action_space = spaces.Box(
            low=np.array([-robot.max_turn_deg, robot.min_speed]),
            high=np.array([robot.max_turn_deg, robot.max_speed]),
            dtype=np.float64,
        )
        self.max_episode_steps = self.sim.n_steps
        self._renderer: FrameRenderer | None = None
        self._path: list[np.ndarray] = []  # [d.u.] positions this episode, when rendering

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
        if self.render_mode is not None:
            self._path = [self.sim.poses[0, :2].copy()]
        if self.render_mode == "human":
            self.render()
        return obs[0], self._info()

    def render(self) -> np.ndarray | None:
        """The current frame.

        Returns
        -------
        ndarray of uint8, shape (H, W, 3), or None
            ``render_mode="rgb_array"``: the frame (row 0 is the top of the maze). ``"human"``:
            None, the frame is shown in the window. ``None``: None.
        """
        if self.render_mode is None:
            return None
        if self.sim.tape is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = FrameRenderer(self.sim.geometry, self.robot_config, FRAME_WIDTH)
        frame = self._renderer.frame(
            self.sim.poses[0],
            int(self.sim.sign_side[0]),
            sign_lit=self.sim.sign_lit,
            path=np.array(self._path),
        )
        if self._window is not None:
            self._window.show(frame)
            return None
        return frame

    def close(self) -> None:
        """Close the ``human`` window, if one is open (idempotent)."""
        if self._window is not None:
            self._window.close()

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
        if self.render_mode is not None:
            self._path.append(self.sim.poses[0, :2].copy())
        truncated = self.sim.t >= self.sim.n_steps
        reward = 0.0
        if truncated:
            outcome = int(self.sim.outcome()[0])
            success = outcome == int(self.sim.sign_side[0])
            info["outcome"] = OUTCOME_NAMES[outcome]
            info["is_success"] = success
            reward = 1.0 if success else 0.0
        if self.render_mode == "human":
            self.render()
        return obs[0], reward, False, bool(truncated), info


def make_env(
    env_name: str = "A",
    robot_name: str = "sensors7",
    sensor_noise: float | None = None,
    overrides: Sequence[str] = (),
    render_mode: str | None = None,
) -> TMazeEnv:
    """The entry point of ``gymnasium.make`` for every id of :data:`tmaze.ENV_IDS`.

    :meth:`TMazeEnv.from_names`; ``gymnasium.make`` wraps the env in a ``TimeLimit`` of its id's
    ``max_episode_steps`` unless given its own; see the module docstring.
    """
    return TMazeEnv.from_names(env_name, robot_name, sensor_noise, overrides, render_mode)


register = register_gymnasium_env
"""Register the ids of :data:`tmaze.ENV_IDS` (``import tmaze`` already did)."""
