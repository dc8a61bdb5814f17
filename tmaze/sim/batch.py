"""The batched T-maze simulator: many robots, each with its own sign side and noise stream.

Every robot draws its whole episode of randomness (start jitter, sensor noise, actuator noise)
from its own generator at :meth:`BatchSim.reset`, so a robot's episode does not depend on
which other robots share the batch — a batch of one replays exactly the same episode.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tmaze.config import EnvConfig, RobotConfig
from tmaze.sim.geometry import MazeGeometry
from tmaze.sim.robot import move, sanitize_commands
from tmaze.sim.sensors import read_sensors


@dataclass
class NoiseTape:
    """Pre-drawn standard-normal noise of a batch of episodes (scaled by σ when used).

    Attributes
    ----------
    jitter : ndarray, shape (B, 3)
        Uniform [-1, 1] start jitter of x, y and heading.
    sensor : ndarray, shape (B, T + 1, 2 n)
        Sensor noise of every observation, the final one included.
    actuator : ndarray, shape (B, T, 2)
        Turn and speed noise of every step.
    """

    jitter: np.ndarray
    sensor: np.ndarray
    actuator: np.ndarray

    @classmethod
    def draw(cls, rngs: Sequence[np.random.Generator], n_steps: int, n_inputs: int) -> NoiseTape:
        # one generator per robot, always drawn in the same order: the episode's noise is a
        # function of its own seed only
        jitter, sensor, actuator = [], [], []
        for rng in rngs:
            jitter.append(rng.uniform(-1.0, 1.0, size=3))
            sensor.append(rng.standard_normal((n_steps + 1, n_inputs)))
            actuator.append(rng.standard_normal((n_steps, 2)))
        return cls(np.array(jitter), np.array(sensor), np.array(actuator))


class BatchSim:
    """Batched T-maze with a differential-drive-like robot (paper, section II.B).

    Observation (per robot, shape ``(2 n,)``, all in [0, 1])

    ========  ==========================================================================
    index     meaning
    ========  ==========================================================================
    0..n-1    distance readings, sensor positions from -fov/2 (right) to +fov/2 (left);
              0 touching, 1 nothing within ``robot.sensor_range`` [d.u.]
    n..2n-1   colour readings (normalised hue): walls 0.667, sign 0.0, nothing ``empty_hue``
    ========  ==========================================================================

    Gaussian noise of σ ``sensor_noise`` is added to every reading, then clipped to [0, 1].

    Action (per robot, shape ``(2,)``)

    ======  =========================================================================
    index   meaning
    ======  =========================================================================
    0       turn [deg per step], clipped to ±``max_turn_deg``, then N(0, turn_noise_deg)
    1       speed [d.u. per step], clipped to [min_speed, max_speed], then N(0, speed_noise)
    ======  =========================================================================

    NaN commands execute as 0, ±inf as the limit (then noise), never an error.

    Episode: ``env.warmup_steps`` stand-still steps (commands ignored, sensors read), then
    ``env.horizon`` driving steps; the light sign is on from the first driving observation
    (``env.sign_lit_from: drive``, the paper's cue "received while driving") or from the
    first observation (``start``, the stand-still world); ``T = warmup_steps + horizon`` observations and commands.
    Collisions step the robot back and never end the episode. The outcome is the arm the
    final position lies in (:meth:`MazeGeometry.classify`).

    Parameters
    ----------
    env, robot : EnvConfig, RobotConfig
    sensor_noise : float, optional
        σ of the sensor noise; defaults to ``robot.sensor_noise``.
    """

    def __init__(self, env: EnvConfig, robot: RobotConfig, sensor_noise: float | None = None):
        self.env = env
        self.robot = robot
        self.geometry = MazeGeometry.from_config(env)
        self.sensor_noise = robot.sensor_noise if sensor_noise is None else float(sensor_noise)
        self.n_steps = env.warmup_steps + env.horizon
        self.n_inputs = robot.n_inputs
        self.t = 0
        self.poses = np.zeros((0, 3))
        self.sign_side = np.zeros(0, dtype=np.int64)
        self.sees_sign = np.zeros((0, robot.n_sensors), dtype=bool)
        self.tape: NoiseTape | None = None
        self._clean: np.ndarray | None = None  # noise-free readings at the current poses

    @property
    def batch_size(self) -> int:
        return self.poses.shape[0]

    @property
    def moving(self) -> bool:
        """Whether the current step drives (False during the stand-still warm-up)."""
        return self.t >= self.env.warmup_steps

    @property
    def sign_lit(self) -> bool:
        """Whether the light sign is on at the current observation (``env.sign_lit_from``:
        ``drive`` lights it with the first driving step, ``start`` at the first observation)."""
        return self.env.sign_lit_from == "start" or self.t >= self.env.warmup_steps

    def reset(self, sign_side: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
        """Start a batch of episodes.

        Parameters
        ----------
        sign_side : ndarray of int, shape (B,)
            0 sign on the left wall (goal: left arm), 1 on the right.
        rngs : sequence of numpy.random.Generator, length B
            One generator per robot; the episode's randomness comes only from it.

        Returns
        -------
        ndarray, shape (B, 2 n)
            First observation.
        """
        sign_side = np.asarray(sign_side, dtype=np.int64)
        if len(rngs) != sign_side.shape[0]:
            raise ValueError(f"{len(rngs)} generators for {sign_side.shape[0]} robots")
        if not np.isin(sign_side, (0, 1)).all():
            raise ValueError("sign_side must hold 0 (left) or 1 (right)")
        e = self.env
        self.tape = NoiseTape.draw(rngs, self.n_steps, self.n_inputs)
        j = self.tape.jitter
        self.poses = np.column_stack(
            [
                e.start_x + e.start_jitter_xy * j[:, 0],
                e.start_y + e.start_jitter_xy * j[:, 1],
                e.start_heading_deg + e.start_jitter_heading_deg * j[:, 2],
            ]
        )
        self.sign_side = sign_side
        self.t = 0
        return self.observe()

    def observe(self, reread: bool = True) -> np.ndarray:
        """Noisy readings at the current step, shape (B, 2 n); also updates ``sees_sign``.

        ``reread=False`` reuses the last noise-free readings (only valid while the robots
        have not moved, e.g. during the stand-still warm-up).
        """
        if reread or self._clean is None:
            self._clean, self.sees_sign = read_sensors(
                self.geometry, self.robot, self.poses, self.sign_side, self.sign_lit
            )
        noisy = self._clean + self.sensor_noise * self.tape.sensor[:, self.t]
        return np.clip(noisy, 0.0, 1.0)

    def execute(self, commands: np.ndarray, perturbation: np.ndarray | None = None) -> np.ndarray:
        """The executed command of this step: clip(command + perturbation) + actuator noise.

        The perturbation (noise-injected demonstrations) is part of what the robot is told to
        do, so the sum is held to the actuator limits like any command (the paper's robot
        turns at most 15 deg a step); only the actuator noise comes on top of the limits.

        Parameters
        ----------
        commands : ndarray, shape (B, 2)
            Turn [deg], speed [d.u.] as commanded (any values, non-finite included).
        perturbation : ndarray, shape (B, 2), optional
            Extra executed offset (noise-injected demonstrations).

        Returns
        -------
        ndarray, shape (B, 2)
        """
        c = sanitize_commands(self.robot, commands)
        if perturbation is not None:
            c = sanitize_commands(self.robot, c + perturbation)
        sigma = np.array([self.robot.turn_noise_deg, self.robot.speed_noise])
        return c + sigma * self.tape.actuator[:, self.t]

    def step(
        self, commands: np.ndarray, perturbation: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance every robot by one step.

        Parameters
        ----------
        commands : ndarray, shape (B, 2)
            Turn [deg], speed [d.u.]; ignored during the warm-up.
        perturbation : ndarray, shape (B, 2), optional
            See :meth:`execute`.

        Returns
        -------
        observation : ndarray, shape (B, 2 n)
            Readings at the new pose.
        collided : ndarray of bool, shape (B,)
        """
        if self.t >= self.n_steps:
            raise RuntimeError("episode is over: call reset()")
        collided = np.zeros(self.batch_size, dtype=bool)
        moved = self.moving
        if moved:
            executed = self.execute(commands, perturbation)
            self.poses, collided = move(self.geometry, self.robot, self.poses, executed)
        self.t += 1
        # standing still, the rays see what they saw (only the noise is new), unless the
        # light sign has just come on with the drive
        return self.observe(reread=moved or self.t == self.env.warmup_steps), collided

    def outcome(self) -> np.ndarray:
        """Arm of every robot's current position: 0 left, 1 right, 2 neither; shape (B,)."""
        return self.geometry.classify(self.poses[:, :2])
