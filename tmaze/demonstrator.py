"""The scripted expert and the collection of imitation datasets.

The expert is the paper's data-generating "simple set of rules (e.g., go from the initial
position until the T-junction, then turn left if the sign was at the left side)", section
III.A. It knows the sign side and steers by the robot's true pose: it keeps to the corridor's
centre line (no wall following), turns towards the signalled arm, follows the arm's centre
line and stops at the goal. *When* it turns and when it has arrived are decided either from
the true pose (``turn_cue`` / ``goal_cue`` = ``pose``) or, like a rule set running on the
robot, from the robot's own noisy readings: ``front`` — the turn starts once the front sensor
reads the wall ahead (the T's far wall) within ``turn_distance``, and the goal is reached,
inside the signalled arm, once it reads the arm's end wall within ``env.goal_depth``;
``opening`` — the turn starts once the goal-side sensor reads the corridor wall gone. The
sensor noise of the training data (5 %, i.e. 15 d.u.) then varies where each run turns and
stops, which is what spreads the expert's path length as much as the paper's (26.3 ± 1.6 and
34.9 ± 1.5 steps; docs/calibration.md).

Each recorded step holds the noisy sensor readings and the expert's *intended* command; the
executed command carries the actuator noise and, when ``perturb_*`` > 0, extra perturbation
(noise-injected demonstrations, DART — Laskey et al. 2017), clipped with the command to the
actuator limits, so the dataset shows how to recover from drift. With ``end_at_goal`` an
episode is over once the goal is reached: later steps carry NaN targets and are not trained
on (the paper's demonstrations last the 26.3 steps "for the realization of the T-maze task").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig
from tmaze.difficulty import arm_entry_step, difficulty_stats
from tmaze.errors import ConfigError
from tmaze.rng import generator
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import LEFT, NEITHER, MazeGeometry
from tmaze.sim.sensors import sensor_angles

# largest heading offset [deg] the centre-line correction asks for; keeps the expert pointing
# along the corridor even when far off the line
_MAX_LATERAL_CORRECTION_DEG = 35.0


def _angle_diff(target_deg: np.ndarray, heading_deg: np.ndarray) -> np.ndarray:
    """Signed smallest rotation from ``heading_deg`` to ``target_deg`` [deg], in [-180, 180)."""
    return (target_deg - heading_deg + 180.0) % 360.0 - 180.0


class ScriptedExpert:
    """Vectorised rule-based controller with privileged state (pose, sign side).

    Stateful over an episode: :meth:`reset` starts a batch, :meth:`perceive` updates whether
    each robot has started its turn and reached its goal, :meth:`act` gives the commands.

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
        self.far_wall_y = e.junction_y + e.arm_width
        angles = sensor_angles(robot)
        front = np.flatnonzero(np.isclose(angles, 0.0))
        if "front" in (cfg.turn_cue, cfg.goal_cue) and front.size == 0:
            raise ValueError("demonstrator: a front cue needs a sensor at 0 deg (odd n_sensors)")
        self.front_sensor = int(front[0]) if front.size else -1
        # the outermost sensors look at the corridor's side walls: index 0 is the rightmost
        self.side_sensor = np.array([len(angles) - 1, 0])  # by sign side: left, right
        self.sign_side = np.zeros(0, dtype=np.int64)
        self.turning = np.zeros(0, dtype=bool)
        self.at_goal = np.zeros(0, dtype=bool)

    def reset(self, sign_side: np.ndarray) -> None:
        """Start a batch of episodes with these sign sides (0 left, 1 right), shape (B,)."""
        self.sign_side = np.asarray(sign_side, dtype=np.int64)
        self.turning = np.zeros(self.sign_side.shape, dtype=bool)
        self.at_goal = np.zeros(self.sign_side.shape, dtype=bool)

    def _arm_heading(self, y: np.ndarray) -> np.ndarray:
        lateral_arm = np.clip(
            self.cfg.lateral_gain * (y - self.arm_y),
            -_MAX_LATERAL_CORRECTION_DEG,
            _MAX_LATERAL_CORRECTION_DEG,
        )
        return np.where(self.sign_side == LEFT, 180.0 + lateral_arm, -lateral_arm)

    def perceive(self, poses: np.ndarray, readings: np.ndarray) -> np.ndarray:
        """Update the turn and goal decisions at the current step.

        Parameters
        ----------
        poses : ndarray, shape (B, 3)
            x [d.u.], y [d.u.], heading [deg].
        readings : ndarray, shape (B, 2 n)
            The robot's (noisy) sensor readings at these poses.

        Returns
        -------
        ndarray of bool, shape (B,)
            Robots that reached their goal at this step (for the first time).
        """
        c, e, r = self.cfg, self.geometry.env, self.robot
        xy = poses[:, :2]
        # what a sensor says lies ahead of it, from the robot's centre [d.u.]
        seen = readings[:, : r.n_sensors] * r.sensor_range + r.radius
        # the sensors see the junction as described only when looking up the corridor
        facing_up = np.abs(_angle_diff(90.0, poses[:, 2])) <= 2.0 * r.max_turn_deg
        if c.turn_cue == "pose":
            self.turning |= self.far_wall_y - poses[:, 1] <= c.turn_distance
        elif c.turn_cue == "front":
            self.turning |= facing_up & (seen[:, self.front_sensor] <= c.turn_distance)
        else:  # opening: the goal-side wall has ended, the T-junction is beside the robot
            side = seen[np.arange(len(xy)), self.side_sensor[self.sign_side]]
            self.turning |= facing_up & (side >= c.opening_distance)
        if c.goal_cue == "pose":
            goal = self.geometry.reached_goal(xy, self.sign_side)
        else:  # front: inside the signalled arm, facing along it, its end wall close ahead
            in_arm = self.geometry.classify(xy) == self.sign_side
            facing = np.abs(_angle_diff(self._arm_heading(poses[:, 1]), poses[:, 2]))
            near = seen[:, self.front_sensor] <= e.goal_depth
            goal = self.turning & in_arm & (facing <= 2.0 * r.max_turn_deg) & near
        newly = goal & ~self.at_goal
        self.at_goal |= newly
        return newly

    def act(self, poses: np.ndarray) -> np.ndarray:
        """Intended command of every robot (robots at their goal stop).

        Parameters
        ----------
        poses : ndarray, shape (B, 3)
            x [d.u.], y [d.u.], heading [deg].

        Returns
        -------
        ndarray, shape (B, 2)
            Turn [deg], speed [d.u.], within the actuator limits.
        """
        c = self.cfg
        x, y, heading = poses[:, 0], poses[:, 1], poses[:, 2]
        lateral_corridor = np.clip(
            c.lateral_gain * (x - self.corridor_x),
            -_MAX_LATERAL_CORRECTION_DEG,
            _MAX_LATERAL_CORRECTION_DEG,
        )
        target = np.where(self.turning, self._arm_heading(y), 90.0 + lateral_corridor)
        error = _angle_diff(target, heading)
        turn = np.clip(c.heading_gain * error, -self.robot.max_turn_deg, self.robot.max_turn_deg)
        # slow down while the heading is far from the arm's direction, so the turn fits the arm
        sharp = self.turning & (np.abs(error) > 2.0 * self.robot.max_turn_deg)
        speed = np.where(sharp, c.turn_speed, c.cruise_speed)
        speed = np.clip(speed, self.robot.min_speed, self.robot.max_speed)
        command = np.column_stack([turn, speed])
        command[self.at_goal] = 0.0
        return command


@dataclass
class Demonstrations:
    """An imitation dataset of ``N`` episodes of ``T = warmup + horizon`` steps.

    Attributes
    ----------
    inputs : ndarray, shape (N, T, 2 n)
        Noisy sensor readings in [0, 1] (distances, then colours).
    targets : ndarray, shape (N, T, 2)
        Expert's intended turn [deg] and speed [d.u.]; zero during the warm-up; NaN after
        the goal when the episode ends there (``demonstrator.end_at_goal``).
    poses : ndarray, shape (N, T, 3)
        Pose at which ``inputs[:, t]`` was read: x [d.u.], y [d.u.], heading [deg].
    final_poses : ndarray, shape (N, 3)
        Pose after the last step.
    sign_side : ndarray of int, shape (N,)
        0 left, 1 right.
    steps_to_goal : ndarray, shape (N,)
        Driving steps until the goal was first reached (NaN if never).
    collisions : ndarray of bool, shape (N, T)
    sees_sign : ndarray of bool, shape (N, T)
        Whether any sensor's nearest hit was the sign when ``inputs[:, t]`` was read.
    """

    inputs: np.ndarray
    targets: np.ndarray
    poses: np.ndarray
    final_poses: np.ndarray
    sign_side: np.ndarray
    steps_to_goal: np.ndarray
    collisions: np.ndarray
    sees_sign: np.ndarray

    def save(self, path: Path, **extra: np.ndarray) -> None:
        """Write the arrays (and ``extra`` ones) to an uncompressed ``.npz`` file."""
        np.savez(path, **asdict(self), **extra)

    @classmethod
    def load(cls, path: Path) -> Demonstrations:
        """Read what :meth:`save` wrote (:class:`~tmaze.products.ProductError` if it cannot
        be: not plain arrays, or one missing)."""
        from tmaze.products import read_arrays

        data = read_arrays(path, list(cls.__dataclass_fields__))
        check_demonstration_arrays(path, data)
        return cls(**{k: data[k] for k in cls.__dataclass_fields__})

    def difficulty(self, warmup: int, geometry: MazeGeometry) -> dict[str, float]:
        """:func:`tmaze.difficulty.difficulty_stats` of the demonstrations (the gap over the
        correct ones); ``warmup`` [steps] as in the episodes' env."""
        headings = np.concatenate([self.poses[:, warmup:, 2], self.final_poses[:, None, 2]], 1)
        xy = np.concatenate([self.poses[:, warmup:, :2], self.final_poses[:, None, :2]], 1)
        in_arm = geometry.classify(xy.reshape(-1, 2)).reshape(xy.shape[:2]) != NEITHER
        return difficulty_stats(
            self.sees_sign,
            headings,
            warmup,
            self.collisions,
            self.steps_to_goal,
            self.correct(geometry),
            success=self.correct(geometry),
            # the expert's goal is where it judged it had arrived (from its noisy sensors,
            # ``demonstrator.goal_cue``) and stopped: it is still there if it is in the arm
            ends_at_goal=self.correct(geometry),
            arm_entry=arm_entry_step(in_arm),
        )

    def correct(self, geometry: MazeGeometry) -> np.ndarray:
        """Episodes that reached their goal and ended in the signalled arm, shape (N,)."""
        arm = geometry.classify(self.final_poses[:, :2])
        return (arm == self.sign_side) & np.isfinite(self.steps_to_goal)

    @classmethod
    def concat(cls, parts: Sequence[Demonstrations]) -> Demonstrations:
        """The episodes of ``parts`` one after the other (e.g. every controller's dataset)."""
        if len(parts) == 1:
            return parts[0]
        fields = cls.__dataclass_fields__
        return cls(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in fields})

    def take(self, index: np.ndarray) -> Demonstrations:
        """The episodes ``index`` (shape (K,)), in that order."""
        return Demonstrations(**{k: getattr(self, k)[index] for k in self.__dataclass_fields__})

    def summary(self, geometry: MazeGeometry, warmup: int) -> dict[str, float]:
        """Steps-to-goal statistics, the fraction of episodes ending in the correct arm and
        the difficulty statistics (:meth:`difficulty`, keys prefixed ``difficulty.``)."""
        reached = self.steps_to_goal[np.isfinite(self.steps_to_goal)]
        out = {
            "n_demos": int(self.sign_side.shape[0]),
            "steps_mean": float(reached.mean()) if reached.size else float("nan"),
            "steps_sd": float(reached.std(ddof=1)) if reached.size > 1 else float("nan"),
            "success_rate": float(self.correct(geometry).mean()),
            "collision_rate": float(self.collisions.any(axis=1).mean()),
            "trained_steps_mean": float(np.isfinite(self.targets[:, warmup:, 0]).sum(1).mean()),
        }
        out.update({f"difficulty.{k}": v for k, v in self.difficulty(warmup, geometry).items()})
        return out


#: Arrays a dataset file may hold besides the fields: the composed config it was recorded
#: with (:func:`tmaze.stages.save_dataset` writes it; no consumer reads it).
DATASET_EXTRA_ARRAYS = ("config",)


def check_demonstration_arrays(path: Path, data: dict[str, np.ndarray]) -> None:
    """Refuse a dataset file whose arrays are not exactly what :meth:`Demonstrations.save`
    writes: the fields and ``config``, each of its dtype, of shapes that agree (N episodes
    of T steps and I inputs), sign sides 0 or 1, finite inputs and poses, targets finite or
    NaN (unlabelled steps after the goal), steps to goal NaN or >= 0.

    Raises
    ------
    tmaze.products.ProductError
        One line naming the file and the array.
    """
    from tmaze.products import ProductError

    fields = list(Demonstrations.__dataclass_fields__)
    extra = sorted(set(data) - set(fields) - set(DATASET_EXTRA_ARRAYS))
    if extra:
        raise ProductError(f"{path}: holds arrays {extra} that a dataset does not have")
    inputs = data["inputs"]
    if inputs.ndim != 3 or 0 in inputs.shape:
        raise ProductError(f"{path}: inputs has shape {inputs.shape}; a dataset's is (N, T, I)")
    n, t, _ = inputs.shape
    expected = {
        "inputs": (np.float64, inputs.shape),
        "targets": (np.float64, (n, t, 2)),
        "poses": (np.float64, (n, t, 3)),
        "final_poses": (np.float64, (n, 3)),
        "sign_side": (np.int64, (n,)),
        "steps_to_goal": (np.float64, (n,)),
        "collisions": (np.bool_, (n, t)),
        "sees_sign": (np.bool_, (n, t)),
    }
    for name, (dtype, shape) in expected.items():
        a = data[name]
        if a.dtype != dtype or a.shape != shape:
            raise ProductError(
                f"{path}: {name} is {a.dtype} of shape {a.shape}; a dataset of {n} episodes "
                f"of {t} steps has {np.dtype(dtype)} of shape {shape}"
            )
    for name in ("inputs", "poses", "final_poses"):
        if not np.all(np.isfinite(data[name])):
            raise ProductError(f"{path}: {name} holds non-finite values; they are finite")
    if np.any(np.isinf(data["targets"])):
        raise ProductError(f"{path}: targets holds inf; targets are finite or NaN (unlabelled)")
    if not np.all(np.isin(data["sign_side"], (0, 1))):
        raise ProductError(f"{path}: sign_side holds values other than 0 (left) and 1 (right)")
    steps = data["steps_to_goal"]
    if np.any(np.isinf(steps) | (steps < 0)):
        raise ProductError(f"{path}: steps_to_goal holds inf or negative values; NaN or >= 0")
    if "config" in data and (data["config"].dtype.kind != "U" or data["config"].ndim != 0):
        raise ProductError(f"{path}: config is {data['config'].dtype}; a dataset's is a string")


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
    """Drive the scripted expert through ``cfg.n_demos`` episodes, balanced left/right.

    With ``cfg.only_correct`` an episode in which the expert does not reach its goal (its
    sensor-triggered turn can come too early) is no example of the task and is replaced by
    the next episode of the same sign side; the dataset holds episodes ``0, 1, 2, ...`` of
    each side in order, skipping the failed ones, so it stays a function of the seed.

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
        Episodes ordered left, right, left, ... (``balanced_sides``).
    """
    return collect_demonstration_sets(env, robot, cfg, seed, [key], progress)[0]


# give up when fewer than one in this many expert episodes is correct
_MAX_ATTEMPTS_PER_DEMO = 4

# episodes of validation's probe of the expert (half per sign side): ~40 ms
_PROBE_EPISODES = 16
_probed: dict[str, tuple[int, int]] = {}


def unsolvable_maze(correct: int, tried: int, what: str = "reached its goal") -> ConfigError:
    """The one-line error of a world in which the scripted expert (nearly) never solves the
    task: only ``correct`` of ``tried`` episodes did ``what``."""
    return ConfigError(
        "env",
        f"a maze in which the scripted expert {what} in only {correct} of {tried} episodes",
        "a maze the expert solves (check the geometry, the robot's limits and the "
        "demonstrator's cues)",
    )


def check_expert_solves(
    env: EnvConfig, robot: RobotConfig, cfg: DemonstratorConfig, seed: int
) -> None:
    """Up-front check that the expert can demonstrate this world: it drives
    ``_PROBE_EPISODES`` episodes (half with the sign on each side) on their own stream key.
    With ``only_correct``, whose demonstrations need as many correct episodes on each side,
    it must reach its goal at least once *on each side* (a world solved on one side only
    otherwise passed here and failed the demonstrations after the run had started); without,
    at least one episode must end in the signalled arm (a horizon too short for the goal still
    demonstrates the turn). Else :func:`unsolvable_maze`. Remembered per configuration, as a
    paper run validates each cell of a pair.
    """
    key = repr((env, robot, cfg, seed))
    if key not in _probed:
        episodes = [(("probe",), i) for i in range(_PROBE_EPISODES)]
        probe = _drive_expert(env, robot, cfg, seed, episodes, False)
        geometry = MazeGeometry.from_config(env)
        if cfg.only_correct:
            solved = probe.correct(geometry)
        else:
            solved = geometry.classify(probe.final_poses[:, :2]) == probe.sign_side
        _probed[key] = (
            int(solved[probe.sign_side == 0].sum()),
            int(solved[probe.sign_side == 1].sum()),
        )
    left, right = _probed[key]
    what = "reached its goal" if cfg.only_correct else "ended in the signalled arm"
    if left + right == 0:
        raise unsolvable_maze(0, _PROBE_EPISODES, what)
    if cfg.only_correct and min(left, right) == 0:
        side = "left" if left == 0 else "right"
        raise unsolvable_maze(0, _PROBE_EPISODES // 2, f"{what} with the sign on the {side}")


def collect_demonstration_sets(
    env: EnvConfig,
    robot: RobotConfig,
    cfg: DemonstratorConfig,
    seed: int,
    keys: Sequence[tuple],
    progress: bool = True,
) -> list[Demonstrations]:
    """One dataset per stream key, driven together in batches; dataset ``k`` equals
    ``collect_demonstrations(..., key=keys[k])`` (every robot's episode depends on its own
    streams only, and each key's replacements are numbered from its own attempts), at a
    fraction of the per-step overhead.
    """
    n = cfg.n_demos
    first = _drive_expert(
        env, robot, cfg, seed, [(key, i) for key in keys for i in range(n)], progress
    )
    pools = [first.take(np.arange(k * n, (k + 1) * n)) for k in range(len(keys))]
    if not cfg.only_correct:
        return pools
    geometry = MazeGeometry.from_config(env)
    wanted = balanced_sides(n)
    tried = [n] * len(keys)
    picked: list[list[np.ndarray]] = [[] for _ in keys]
    while True:
        extra_ids: list[tuple[tuple, int]] = []
        owners: list[int] = []
        for k, key in enumerate(keys):
            correct = pools[k].correct(geometry)
            picked[k] = [np.flatnonzero(correct & (pools[k].sign_side == side)) for side in (0, 1)]
            short = max(int((wanted == side).sum()) - len(picked[k][side]) for side in (0, 1))
            if short <= 0:
                continue
            if tried[k] >= _MAX_ATTEMPTS_PER_DEMO * n:
                raise unsolvable_maze(int(correct.sum()), tried[k])
            extra = range(tried[k], tried[k] + 2 * short + 2)
            extra_ids += [(key, i) for i in extra]
            owners += [k] * len(extra)
            tried[k] += len(extra)
        if not extra_ids:
            break
        batch = _drive_expert(env, robot, cfg, seed, extra_ids, False)
        owner = np.asarray(owners)
        for k in sorted(set(owners)):
            pools[k] = Demonstrations.concat([pools[k], batch.take(np.flatnonzero(owner == k))])
    datasets = []
    for k in range(len(keys)):
        order = np.empty(n, dtype=np.int64)
        for side in (0, 1):
            slots = np.flatnonzero(wanted == side)
            order[slots] = picked[k][side][: len(slots)]
        datasets.append(pools[k].take(order))
    return datasets


def _drive_expert(
    env: EnvConfig,
    robot: RobotConfig,
    cfg: DemonstratorConfig,
    seed: int,
    episodes: Sequence[tuple[tuple, int]],
    progress: bool,
) -> Demonstrations:
    """The expert's episodes ``(key, number)``, all in one batch (sign side = number % 2)."""
    n = len(episodes)
    sim = BatchSim(env, robot)
    expert = ScriptedExpert(sim.geometry, robot, cfg)
    sides = np.array([i % 2 for _, i in episodes], dtype=np.int64)
    obs = sim.reset(sides, [generator(seed, *key, "demo", i, "sim") for key, i in episodes])
    expert.reset(sides)
    sigma = np.array([cfg.perturb_turn_deg, cfg.perturb_speed])
    perturb_rngs = [generator(seed, *key, "demo", i, "perturb") for key, i in episodes]
    perturbation = sigma * np.stack([g.standard_normal((sim.n_steps, 2)) for g in perturb_rngs])

    T, w = sim.n_steps, env.warmup_steps
    inputs = np.zeros((n, T, robot.n_inputs))
    targets = np.zeros((n, T, 2))
    poses = np.zeros((n, T, 3))
    collisions = np.zeros((n, T), dtype=bool)
    sees_sign = np.zeros((n, T), dtype=bool)
    steps_to_goal = np.full(n, np.nan)
    bar = tqdm(range(T), desc=f"demonstrations ({n} episodes)", disable=not progress, leave=False)
    for t in bar:
        inputs[:, t], poses[:, t] = obs, sim.poses
        sees_sign[:, t] = sim.sees_sign.any(axis=1)
        if t == w:
            expert.perceive(sim.poses, obs)  # where the robot stands when it starts to drive
        command = expert.act(sim.poses) if t >= w else np.zeros((n, 2))
        targets[:, t] = command
        obs, collisions[:, t] = sim.step(command, perturbation[:, t])
        if t >= w:
            steps_to_goal[expert.perceive(sim.poses, obs)] = t - w + 1
    if cfg.end_at_goal:
        # the episode is over at the goal: no command is demonstrated from there on
        after_goal = np.arange(T) >= w + np.nan_to_num(steps_to_goal, nan=T)[:, None]
        targets[after_goal] = np.nan
    return Demonstrations(
        inputs=inputs,
        targets=targets,
        poses=poses,
        final_poses=sim.poses.copy(),
        sign_side=sides,
        steps_to_goal=steps_to_goal,
        collisions=collisions,
        sees_sign=sees_sign,
    )
