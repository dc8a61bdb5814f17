"""Closed-loop evaluation: trained controllers drive the simulated robot.

Each episode: the controller is reset (x(0) = 0), the reservoir sees the sensors during the
``warmup_steps`` stand-still steps while the robot does not move, then drives for ``horizon``
steps; its outputs are clipped to the actuator limits and actuator noise is added by the
simulator. A diverging or NaN output is executed as the simulator defines (NaN → 0) and the
episode is scored as it ends.

Two engines run the same episodes: ``batched`` advances every episode of every controller
together (:mod:`tmaze.models.batched`); ``reference`` steps each episode's reservoirpy
``Model`` one timestep at a time. Graphs the batched engine cannot vectorise fall back to the
reference engine automatically. A third, ``remote``, keeps the simulator here and the
controllers on a server (:mod:`tmaze.serve`), as the paper's real-time test did.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from tqdm.auto import tqdm

from tmaze.config import EnvConfig, RobotConfig
from tmaze.difficulty import arm_entry_step, difficulty_stats, last_cue_step, turn_start_step
from tmaze.models.batched import compile_batched
from tmaze.models.controller import Controller
from tmaze.rng import generator
from tmaze.sim.batch import BatchSim
from tmaze.sim.geometry import NEITHER


@dataclass
class EpisodeResults:
    """Everything recorded of ``E`` closed-loop episodes of ``T = warmup + horizon`` steps.

    Attributes
    ----------
    controller : ndarray of int, shape (E,)
        Index of the controller that drove each episode.
    sign_side : ndarray of int, shape (E,)
        0 left, 1 right (also the goal side).
    trajectory : ndarray, shape (E, T + 1, 3)
        Pose at every observation and after the last step: x, y [d.u.], heading [deg].
    inputs : ndarray, shape (E, T, 2 n)
        Sensor readings fed to the controller.
    outputs : ndarray, shape (E, T, 2)
        Controller outputs, turn [deg] and speed [d.u.], before clipping (may be non-finite).
    collisions : ndarray of bool, shape (E, T)
    sees_sign : ndarray of bool, shape (E, T)
        Whether any sensor's nearest hit was the sign at each observation.
    outcome : ndarray of int, shape (E,)
        0 left arm, 1 right arm, 2 neither (final position).
    steps_to_goal : ndarray, shape (E,)
        Driving steps until the robot first reached the goal of its sign side (the region
        the expert stops in, ``env.goal_depth`` from the arm's end wall); NaN if never.
    warmup : int
        Stand-still steps at the start of every episode.
    ends_at_goal : ndarray of bool, shape (E,)
        Whether the final position is at the goal of the episode's sign side.
    arm_entry : ndarray, shape (E,)
        Driving step at which the robot was first in an arm (NaN: never).
    """

    controller: np.ndarray
    sign_side: np.ndarray
    trajectory: np.ndarray
    inputs: np.ndarray
    outputs: np.ndarray
    collisions: np.ndarray
    sees_sign: np.ndarray
    outcome: np.ndarray
    steps_to_goal: np.ndarray
    warmup: int
    ends_at_goal: np.ndarray
    arm_entry: np.ndarray

    @property
    def success(self) -> np.ndarray:
        """Whether each episode ended in the arm its sign pointed to, shape (E,)."""
        return self.outcome == self.sign_side

    @property
    def cue_lost(self) -> np.ndarray:
        """Driving step at which the sign was last seen (negative: during the warm-up; NaN:
        never seen), shape (E,); see :func:`tmaze.difficulty.last_cue_step`."""
        return last_cue_step(self.sees_sign, self.warmup)

    @property
    def turn_start(self) -> np.ndarray:
        """Driving step at which the turn out of the corridor began (the paper's Fig. 5),
        NaN if the robot never turned, shape (E,); see :func:`tmaze.difficulty.turn_start_step`."""
        return turn_start_step(self.trajectory[:, self.warmup :, 2], self.arm_entry)

    def difficulty(self, gap_mask: np.ndarray | None = None) -> dict[str, float]:
        """:func:`tmaze.difficulty.difficulty_stats` of these episodes (the cue-to-turn gap over
        ``gap_mask``, default the successful runs, as the paper's examples are)."""
        return difficulty_stats(
            self.sees_sign,
            self.trajectory[:, self.warmup :, 2],
            self.warmup,
            self.collisions,
            self.steps_to_goal,
            self.success if gap_mask is None else gap_mask,
            success=self.success,
            ends_at_goal=self.ends_at_goal,
            arm_entry=self.arm_entry,
        )

    def select(self, mask: np.ndarray) -> EpisodeResults:
        """The episodes where ``mask`` (shape (E,)) is true."""
        fields = {k: v[mask] if isinstance(v, np.ndarray) else v for k, v in vars(self).items()}
        return EpisodeResults(**fields)


def episode_plan(n_controllers: int, runs_per_controller: int) -> tuple[np.ndarray, np.ndarray]:
    """Controller index and sign side of every test episode: half of each controller's runs
    per goal side, alternating.

    Returns
    -------
    controller, sign_side : ndarray of int, shape (n_controllers * runs_per_controller,)
    """
    controller = np.repeat(np.arange(n_controllers), runs_per_controller)
    sign_side = np.tile(np.arange(runs_per_controller) % 2, n_controllers)
    return controller, sign_side


def evaluate_closed_loop(
    controllers: Sequence[Controller],
    env: EnvConfig,
    robot: RobotConfig,
    sensor_noise: float,
    runs_per_controller: int,
    seed: int,
    key: tuple = (),
    engine: str = "batched",
    dtype: str = "float64",
    progress: bool = True,
) -> EpisodeResults:
    """Test every controller on ``runs_per_controller`` closed-loop episodes.

    Parameters
    ----------
    controllers : sequence of Controller
        Trained controllers; all take the same ``2 * robot.n_sensors`` inputs. For the
        ``remote`` engine, a server's :meth:`tmaze.serve.Client.controllers`.
    env, robot : EnvConfig, RobotConfig
    sensor_noise : float
        σ of the test sensor noise (the paper: 0.01 or 0.05).
    runs_per_controller : int
        Episodes per controller, half per goal side.
    seed : int
        Run seed. Episode ``j`` of controller ``k`` draws from stream ``(*key, "test", k, j)``,
        so both engines — and any batch composition — see the same noise.
    key : tuple
        Names this test among others of the same run (e.g. its table cell).
    engine : {"batched", "reference", "remote"}
        ``remote``: the controllers run on a tmaze server (``pipelines.serve``), all
        episodes stepped with one message per step; the simulator stays here.
    dtype : {"float64", "float32"}
        Precision of the batched engine's network arithmetic.
    progress : bool
        Show a progress bar.

    Returns
    -------
    EpisodeResults
    """
    index, sides = episode_plan(len(controllers), runs_per_controller)
    rngs = [
        generator(seed, *key, "test", int(k), j % runs_per_controller) for j, k in enumerate(index)
    ]
    policy = None
    if engine == "batched":
        policy = compile_batched(controllers, dtype=np.dtype(dtype))
    elif engine == "remote":
        from tmaze.serve.client import RemotePolicy

        policy = RemotePolicy.of(controllers)
    elif engine != "reference":
        raise ValueError(f"evaluator.engine: got {engine!r}; allowed: batched, reference, remote")
    if policy is None:
        return _run_reference(controllers, env, robot, sensor_noise, index, sides, rngs, progress)
    sim = BatchSim(env, robot, sensor_noise)
    policy.reset(index)
    return _run(
        sim, policy.step, index, sides, rngs, progress, f"closed loop ({len(index)} episodes)"
    )


def _run(
    sim: BatchSim,
    policy_step,
    index: np.ndarray,
    sides: np.ndarray,
    rngs: Sequence[np.random.Generator],
    progress: bool,
    desc: str,
) -> EpisodeResults:
    E, T = len(index), sim.n_steps
    trajectory = np.zeros((E, T + 1, 3))
    inputs = np.zeros((E, T, sim.n_inputs))
    outputs = np.zeros((E, T, 2))
    collisions = np.zeros((E, T), dtype=bool)
    sees_sign = np.zeros((E, T), dtype=bool)
    obs = sim.reset(sides, rngs)
    for t in tqdm(range(T), desc=desc, disable=not progress, leave=False):
        trajectory[:, t], inputs[:, t] = sim.poses, obs
        sees_sign[:, t] = sim.sees_sign.any(axis=1)
        outputs[:, t] = policy_step(obs)
        obs, collisions[:, t] = sim.step(outputs[:, t])
    trajectory[:, T] = sim.poses
    w = sim.env.warmup_steps
    at_goal = sim.geometry.reached_goal(
        trajectory[:, w + 1 :, :2].reshape(-1, 2), np.repeat(sides, T - w)
    ).reshape(E, T - w)
    steps_to_goal = np.where(at_goal.any(axis=1), np.argmax(at_goal, axis=1) + 1.0, np.nan)
    driving = trajectory[:, w:, :2]
    in_arm = sim.geometry.classify(driving.reshape(-1, 2)).reshape(E, -1) != NEITHER
    return EpisodeResults(
        controller=index,
        sign_side=sides,
        trajectory=trajectory,
        inputs=inputs,
        outputs=outputs,
        collisions=collisions,
        sees_sign=sees_sign,
        outcome=sim.outcome(),
        steps_to_goal=steps_to_goal,
        warmup=w,
        ends_at_goal=at_goal[:, -1],
        arm_entry=arm_entry_step(in_arm),
    )


def _run_reference(
    controllers: Sequence[Controller],
    env: EnvConfig,
    robot: RobotConfig,
    sensor_noise: float,
    index: np.ndarray,
    sides: np.ndarray,
    rngs: Sequence[np.random.Generator],
    progress: bool,
) -> EpisodeResults:
    """One episode at a time, each through reservoirpy's own ``Model.step``."""
    sim = BatchSim(env, robot, sensor_noise)
    episodes = []
    for j in tqdm(
        range(len(index)), desc="closed loop (reference)", disable=not progress, leave=False
    ):
        controller = controllers[index[j]]
        controller.reset()

        def step(obs: np.ndarray, controller: Controller = controller) -> np.ndarray:
            return controller.step(obs[0])[None]

        episodes.append(
            _run(sim, step, index[j : j + 1], sides[j : j + 1], rngs[j : j + 1], False, "")
        )
    return EpisodeResults(
        **{
            k: np.concatenate([getattr(e, k) for e in episodes])
            for k in vars(episodes[0])
            if k != "warmup"
        },
        warmup=env.warmup_steps,
    )
