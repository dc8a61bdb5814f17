"""The scripted expert and the collection of imitation datasets.

The expert knows the sign side and the robot's true pose (it is the data-generating "simple
set of rules" of the paper, section III.A). It keeps to the corridor's centre line (no wall
following), turns towards the signalled arm once within ``turn_lead`` of the arm's centre line,
follows the arm's centre line and stops at the goal. Each recorded step holds the noisy
sensor readings and the expert's *intended* command; the executed command carries the
actuator noise and, when ``perturb_*`` > 0, extra perturbation (noise-injected
demonstrations, DART — Laskey et al. 2017), so the dataset shows how to recover from drift.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig
from tmaze.rng import generator
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import LEFT, MazeGeometry

# largest heading offset [deg] the centre-line correction asks for; keeps the expert pointing
# along the corridor even when far off the line
_MAX_LATERAL_CORRECTION_DEG = 35.0


def _angle_diff(target_deg: np.ndarray, heading_deg: np.ndarray) -> np.ndarray:
    """Signed smallest rotation from ``heading_deg`` to ``target_deg`` [deg], in [-180, 180)."""
    return (target_deg - heading_deg + 180.0) % 360.0 - 180.0


class ScriptedExpert:
    """Vectorised rule-based controller with privileged state (pose, sign side).

    Parameters
    ----------
    geometry : MazeGeometry
    robot : RobotConfig
    cfg : DemonstratorConfig
    """

    def __init__(self, geometry: MazeGeometry, robot: RobotConfig, cfg: DemonstratorConfig):
        self.geometry = geometry
        self.robot = robot
        self.cfg = cfg
        e = geometry.env
        self.corridor_x = 0.5 * (e.corridor_left_x + e.corridor_right_x)
        self.arm_y = e.junction_y + 0.5 * e.arm_width

    def act(self, poses: np.ndarray, sign_side: np.ndarray, at_goal: np.ndarray) -> np.ndarray:
        """Intended command of every robot.

        Parameters
        ----------
        poses : ndarray, shape (B, 3)
            x [d.u.], y [d.u.], heading [deg].
        sign_side : ndarray of int, shape (B,)
        at_goal : ndarray of bool, shape (B,)
            Robots that already reached their goal stop.

        Returns
        -------
        ndarray, shape (B, 2)
            Turn [deg], speed [d.u.], within the actuator limits.
        """
        c = self.cfg
        x, y, heading = poses[:, 0], poses[:, 1], poses[:, 2]
        turning = y >= self.arm_y - c.turn_lead
        lateral_corridor = np.clip(
            c.lateral_gain * (x - self.corridor_x),
            -_MAX_LATERAL_CORRECTION_DEG,
            _MAX_LATERAL_CORRECTION_DEG,
        )
        lateral_arm = np.clip(
            c.lateral_gain * (y - self.arm_y),
            -_MAX_LATERAL_CORRECTION_DEG,
            _MAX_LATERAL_CORRECTION_DEG,
        )
        left = sign_side == LEFT
        arm_heading = np.where(left, 180.0 + lateral_arm, -lateral_arm)
        target = np.where(turning, arm_heading, 90.0 + lateral_corridor)
        error = _angle_diff(target, heading)
        turn = np.clip(c.heading_gain * error, -self.robot.max_turn_deg, self.robot.max_turn_deg)
        # slow down while the heading is far from the arm's direction, so the turn fits the arm
        sharp = turning & (np.abs(error) > 2.0 * self.robot.max_turn_deg)
        speed = np.where(sharp, c.turn_speed, c.cruise_speed)
        speed = np.clip(speed, self.robot.min_speed, self.robot.max_speed)
        command = np.column_stack([turn, speed])
        command[at_goal] = 0.0
        return command


@dataclass
class Demonstrations:
    """An imitation dataset of ``N`` episodes of ``T = warmup + horizon`` steps.

    Attributes
    ----------
    inputs : ndarray, shape (N, T, 2 n)
        Noisy sensor readings in [0, 1] (distances, then colours).
    targets : ndarray, shape (N, T, 2)
        Expert's intended turn [deg] and speed [d.u.]; zero during the warm-up.
    poses : ndarray, shape (N, T, 3)
        Pose at which ``inputs[:, t]`` was read: x [d.u.], y [d.u.], heading [deg].
    final_poses : ndarray, shape (N, 3)
        Pose after the last step.
    sign_side : ndarray of int, shape (N,)
        0 left, 1 right.
    steps_to_goal : ndarray, shape (N,)
        Driving steps until the goal was first reached (NaN if never).
    collisions : ndarray of bool, shape (N, T)
    """

    inputs: np.ndarray
    targets: np.ndarray
    poses: np.ndarray
    final_poses: np.ndarray
    sign_side: np.ndarray
    steps_to_goal: np.ndarray
    collisions: np.ndarray

    def save(self, path: Path, **extra: np.ndarray) -> None:
        """Write the arrays (and ``extra`` ones) to an uncompressed ``.npz`` file."""
        np.savez(path, **asdict(self), **extra)

    @classmethod
    def load(cls, path: Path) -> Demonstrations:
        with np.load(path, allow_pickle=False) as data:
            return cls(**{k: data[k] for k in cls.__dataclass_fields__})

    def summary(self, geometry: MazeGeometry) -> dict[str, float]:
        """Steps-to-goal statistics and the fraction of episodes ending in the correct arm."""
        arm = geometry.classify(self.final_poses[:, :2])
        correct = (arm == self.sign_side) & np.isfinite(self.steps_to_goal)
        reached = self.steps_to_goal[np.isfinite(self.steps_to_goal)]
        return {
            "n_demos": int(self.sign_side.shape[0]),
            "steps_mean": float(reached.mean()) if reached.size else float("nan"),
            "steps_sd": float(reached.std(ddof=1)) if reached.size > 1 else float("nan"),
            "success_rate": float(correct.mean()),
            "collision_rate": float(self.collisions.any(axis=1).mean()),
        }


def balanced_sides(n: int) -> np.ndarray:
    """Goal sides for ``n`` episodes: alternating left/right, as balanced as ``n`` allows."""
    return np.arange(n, dtype=np.int64) % 2


def collect_demonstrations(
    env: EnvConfig,
    robot: RobotConfig,
    cfg: DemonstratorConfig,
    seed: int,
    key: tuple = (),
    progress: bool = True,
) -> Demonstrations:
    """Drive the scripted expert through ``cfg.n_demos`` episodes (all in one batch).

    Parameters
    ----------
    env, robot, cfg : the environment, robot (its ``sensor_noise`` is the training noise)
        and demonstrator configs.
    seed : int
        Run seed; episode ``i`` uses the streams ``(*key, "demo", i, ...)`` under it.
    key : tuple
        Names this dataset among others of the same run (e.g. a table cell and reservoir).
    progress : bool
        Show a progress bar over the steps.

    Returns
    -------
    Demonstrations
    """
    return collect_demonstration_sets(env, robot, cfg, seed, [key], progress)[0]


def collect_demonstration_sets(
    env: EnvConfig,
    robot: RobotConfig,
    cfg: DemonstratorConfig,
    seed: int,
    keys: Sequence[tuple],
    progress: bool = True,
) -> list[Demonstrations]:
    """One dataset per stream key, all driven in one batch; dataset ``k`` equals
    ``collect_demonstrations(..., key=keys[k])`` (every robot's episode depends on its own
    streams only), at a fraction of the per-step overhead.
    """
    n_sets, per_set = len(keys), cfg.n_demos
    n = n_sets * per_set
    sim = BatchSim(env, robot)
    expert = ScriptedExpert(sim.geometry, robot, cfg)
    sides = np.tile(balanced_sides(per_set), n_sets)
    demo_ids = [(key, i) for key in keys for i in range(per_set)]
    obs = sim.reset(sides, [generator(seed, *key, "demo", i, "sim") for key, i in demo_ids])
    sigma = np.array([cfg.perturb_turn_deg, cfg.perturb_speed])
    perturb_rngs = [generator(seed, *key, "demo", i, "perturb") for key, i in demo_ids]
    perturbation = sigma * np.stack([g.standard_normal((sim.n_steps, 2)) for g in perturb_rngs])

    T, w = sim.n_steps, env.warmup_steps
    inputs = np.zeros((n, T, robot.n_inputs))
    targets = np.zeros((n, T, 2))
    poses = np.zeros((n, T, 3))
    collisions = np.zeros((n, T), dtype=bool)
    steps_to_goal = np.full(n, np.nan)
    at_goal = np.zeros(n, dtype=bool)
    bar = tqdm(range(T), desc=f"demonstrations ({n} episodes)", disable=not progress, leave=False)
    for t in bar:
        inputs[:, t], poses[:, t] = obs, sim.poses
        command = expert.act(sim.poses, sides, at_goal) if t >= w else np.zeros((n, 2))
        targets[:, t] = command
        obs, collisions[:, t] = sim.step(command, perturbation[:, t])
        if t >= w:
            newly = sim.geometry.reached_goal(sim.poses[:, :2], sides) & ~at_goal
            steps_to_goal[newly] = t - w + 1
            at_goal |= newly
    final_poses = sim.poses.copy()
    return [
        Demonstrations(
            inputs=inputs[part],
            targets=targets[part],
            poses=poses[part],
            final_poses=final_poses[part],
            sign_side=sides[part],
            steps_to_goal=steps_to_goal[part],
            collisions=collisions[part],
        )
        for part in (slice(k * per_set, (k + 1) * per_set) for k in range(n_sets))
    ]
