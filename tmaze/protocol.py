"""The paper's statistics protocol: cells of the success tables, each from several controllers.

A cell is env × sensors × test sensor noise. For each (env, sensors) pair,
``protocol.reservoirs`` controllers are built with their own seeds and trained on their own
demonstrations (training sensor noise ``robot.sensor_noise``); each cell tests all of them on
``protocol.runs_per_reservoir`` closed-loop episodes (half per goal side). Controllers depend
only on (seed, env, sensors, reservoir index), so both noise levels test the same controllers —
whether they run in one ``paper`` stage or as separate sweep jobs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig
from tqdm.auto import tqdm

from tmaze.config import (
    DemonstratorConfig,
    EnvConfig,
    EvaluatorConfig,
    ProtocolConfig,
    RobotConfig,
    to_object,
)
from tmaze.demonstrator import Demonstrations, collect_demonstrations
from tmaze.evaluate import EpisodeResults, evaluate_closed_loop
from tmaze.models.controller import Controller
from tmaze.models.graph import build_model
from tmaze.report import wilson_interval
from tmaze.train import fit_controller

# Published success rates (Tables I and II): (env, sensors, test noise) -> (left, right)
PAPER_TABLES: dict[tuple[str, int, float], tuple[float, float]] = {
    ("A", 3, 0.01): (0.58, 0.62),
    ("A", 7, 0.01): (0.95, 0.93),
    ("B", 3, 0.01): (0.37, 0.33),
    ("B", 7, 0.01): (0.82, 0.81),
    ("A", 3, 0.05): (0.67, 0.70),
    ("A", 7, 0.05): (0.93, 0.87),
    ("B", 3, 0.05): (0.28, 0.26),
    ("B", 7, 0.05): (0.69, 0.69),
}


#: Seeds reserved for calibrating the world (``experiments.calibrate``) and tuning; results
#: are reported on other seeds (0, 1, 2), so no reported test episode informed a choice.
CALIBRATION_SEEDS: tuple[int, ...] = tuple(range(1000, 1010))
REPORTED_SEEDS: tuple[int, ...] = (0, 1, 2)

#: ``protocol.split``: which closed-loop episodes a run tests on. ``test`` episodes are the
#: ones tables report; ``validation`` episodes come from their own seed stream (same
#: controllers, other start poses and noise), for choosing hyperparameters.
SPLITS = ("test", "validation")


def output_scale(robot: RobotConfig) -> np.ndarray:
    """Readout target scaling [deg, d.u.]: commands divided by the actuator limits."""
    return np.array([robot.max_turn_deg, robot.max_speed])


def training_key(env: EnvConfig, robot: RobotConfig, reservoir: int) -> tuple:
    """Stream key of one controller's reservoir and demonstrations."""
    return ("train", env.name, robot.n_sensors, reservoir)


@dataclass
class TrainedController:
    """A controller with the dataset it was trained on and its training metrics."""

    controller: Controller
    demos: Demonstrations
    metrics: dict[str, float]


def train_one(
    cfg: DictConfig, reservoir: int, demos: Demonstrations | None = None
) -> TrainedController:
    """Build and train controller number ``reservoir`` of the composed config ``cfg``.

    ``demos`` defaults to a fresh dataset from the demonstrator on the same stream key.
    """
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    key = training_key(env, robot, reservoir)
    if demos is None:
        demo_cfg = to_object(cfg.demonstrator, DemonstratorConfig)
        demos = collect_demonstrations(env, robot, demo_cfg, cfg.seed, key=key, progress=False)
    model = build_model(cfg.model, cfg.seed, key=key)
    controller, metrics = fit_controller(
        model,
        demos.inputs,
        demos.targets,
        env.warmup_steps,
        output_scale(robot),
        batched=cfg.trainer.batched,
    )
    return TrainedController(controller, demos, metrics)


def train_controllers(
    cfg: DictConfig, progress: bool = True, first_demos: Demonstrations | None = None
) -> list[TrainedController]:
    """The ``protocol.reservoirs`` controllers of one (env, sensors) pair.

    ``first_demos`` (e.g. a demonstrate run's dataset, which uses reservoir 0's stream key)
    trains controller 0; the others collect their own on their own streams.
    """
    n = cfg.protocol.reservoirs
    desc = f"train env {cfg.env.name}, {cfg.robot.n_sensors} sensors"
    bar = tqdm(range(n), desc=desc, disable=not progress, leave=False)
    return [train_one(cfg, r, first_demos if r == 0 else None) for r in bar]


def evaluate_controllers(
    cfg: DictConfig, controllers: list[Controller], progress: bool = True
) -> EpisodeResults:
    """Closed-loop test of ``controllers`` at ``evaluator.sensor_noise``, on the episodes of
    ``protocol.split`` (test or validation: disjoint seed streams)."""
    env = to_object(cfg.env, EnvConfig)
    robot = to_object(cfg.robot, RobotConfig)
    ev = to_object(cfg.evaluator, EvaluatorConfig)
    split = to_object(cfg.protocol, ProtocolConfig).split
    return evaluate_closed_loop(
        controllers,
        env,
        robot,
        ev.sensor_noise,
        cfg.protocol.runs_per_reservoir,
        cfg.seed,
        key=(split, env.name, robot.n_sensors, ev.sensor_noise),
        engine=ev.engine,
        dtype=ev.dtype,
        progress=progress,
    )


def cell_summary(env: str, sensors: int, noise: float, results: EpisodeResults) -> dict:
    """One table cell: success fractions per goal side with 95 % Wilson intervals, and how
    hard the cell's episodes were.

    Returns
    -------
    dict
        ``env, sensors, noise, left, right, overall, n_left, n_right, neither`` (fractions of
        runs; ``n_*`` counts), ``left_ci``/``right_ci``/``overall_ci`` (low, high),
        ``paper_left``/``paper_right`` (None outside the paper's cells), ``time_gap_mean``
        [steps] (turn start − cue lost, successful runs), ``collision_rate``, and
        ``difficulty``: :meth:`EpisodeResults.difficulty` (cue visibility, cue-to-turn gap of
        the successful runs, path length, collisions).
    """
    out: dict = {"env": env, "sensors": int(sensors), "noise": float(noise)}
    success = results.success
    for side, name in ((0, "left"), (1, "right")):
        mask = results.sign_side == side
        k, n = int(success[mask].sum()), int(mask.sum())
        out[name] = k / n if n else float("nan")
        out[f"n_{name}"] = n
        out[f"{name}_ci"] = wilson_interval(k, n)
    out["overall"] = float(success.mean())
    out["overall_ci"] = wilson_interval(int(success.sum()), success.size)
    out["neither"] = float((results.outcome == 2).mean())
    out["collision_rate"] = float(results.collisions.any(axis=1).mean())
    gap = (results.turn_start - results.cue_lost)[success]
    gap = gap[np.isfinite(gap)]
    out["time_gap_mean"] = float(gap.mean()) if gap.size else float("nan")
    paper = PAPER_TABLES.get((env, int(sensors), round(float(noise), 4)))
    out["paper_left"], out["paper_right"] = paper if paper else (None, None)
    out["difficulty"] = results.difficulty()
    return out


def cell_metrics(cell: dict, prefix: str = "") -> dict[str, float]:
    """The numeric entries of a :func:`cell_summary` as flat MLflow metrics
    (``left``, ``right``, ``overall``, ``neither``, ``*_ci_low`` / ``*_ci_high``, …, and the
    nested ``difficulty`` / ``demos`` statistics as ``difficulty.gap_mean``, …)."""
    out: dict[str, float] = {}
    for key, value in cell.items():
        if key in ("difficulty", "demos"):  # nested statistics: difficulty.gap_mean, ...
            out.update({f"{prefix}{key}.{k}": float(v) for k, v in value.items()})
        elif key.endswith("_ci"):
            out[f"{prefix}{key}_low"], out[f"{prefix}{key}_high"] = map(float, value)
        elif isinstance(value, float) and key != "noise":
            out[f"{prefix}{key}"] = value
    return out
