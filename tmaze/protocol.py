"""The paper's statistics protocol: cells of the success tables, each from several controllers.

A cell is env × sensors × test sensor noise. For each (env, sensors) pair,
``protocol.reservoirs`` controllers are built with their own seeds and trained on their own
demonstrations (training sensor noise ``robot.sensor_noise``); each cell tests all of them on
``protocol.runs_per_reservoir`` closed-loop episodes (half per goal side). Controllers depend
only on (seed, env, sensors, reservoir index), so both noise levels test the same controllers —
whether they run in one ``paper`` stage or as separate sweep jobs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from omegaconf import DictConfig
from reservoirpy import Model
from tqdm.auto import tqdm

from tmaze.config import (
    DemonstratorConfig,
    EnvConfig,
    EvaluatorConfig,
    ProtocolConfig,
    RobotConfig,
    to_object,
)
from tmaze.demonstrator import Demonstrations, collect_demonstration_sets
from tmaze.evaluate import EpisodeResults, evaluate_closed_loop
from tmaze.models.controller import Controller
from tmaze.models.graph import build_model, readout_teacher
from tmaze.models.spectra import spectrum_cache
from tmaze.report import wilson_interval
from tmaze.train import fit_controllers

log = logging.getLogger(__name__)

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


@dataclass(frozen=True)
class _Pair:
    """The typed configs one (env, sensors) pair's training reads."""

    env: EnvConfig
    robot: RobotConfig
    demonstrator: DemonstratorConfig

    @classmethod
    def of(cls, cfg: DictConfig) -> _Pair:
        return cls(
            to_object(cfg.env, EnvConfig),
            to_object(cfg.robot, RobotConfig),
            to_object(cfg.demonstrator, DemonstratorConfig),
        )


def _controller_setups(
    cfg: DictConfig,
    pair: _Pair,
    reservoirs: list[int],
    given: dict[int, Demonstrations],
    bar: tqdm | None = None,
) -> list[tuple[Demonstrations, Model]]:
    """Each controller's demonstrations (``given``, else fresh on its own stream key, all
    driven in one batch) and its initialised, untrained model."""
    keys = {r: training_key(pair.env, pair.robot, r) for r in reservoirs}
    fresh = [r for r in reservoirs if r not in given]
    drawn = []
    if fresh:
        drawn = collect_demonstration_sets(
            pair.env, pair.robot, pair.demonstrator, cfg.seed, [keys[r] for r in fresh], False
        )
    demos = given | dict(zip(fresh, drawn, strict=True))
    spectra = spectrum_cache(cfg)
    setups = []
    for r in reservoirs:
        model = build_model(cfg.model, cfg.seed, key=keys[r])
        if spectra is not None:  # the same weights, the spectral radius from the cache
            spectra.attach(model)
        # draws the weights (uncached, the spectral radius is most of a controller's set-up)
        model.initialize(demos[r].inputs[0], readout_teacher(model, demos[r].targets[0]))
        setups.append((demos[r], model))
        if bar is not None:
            bar.update()
    if spectra is not None:
        log.debug(
            "spectrum cache %s: %d hits, %d misses, %d rejected",
            spectra.folder,
            spectra.hits,
            spectra.misses,
            spectra.rejected,
        )
    return setups


def _fit(
    cfg: DictConfig, pair: _Pair, setups: list[tuple[Demonstrations, Model]]
) -> list[TrainedController]:
    fitted = fit_controllers(
        [m for _, m in setups],
        [d.inputs for d, _ in setups],
        [d.targets for d, _ in setups],
        pair.env.warmup_steps,
        output_scale(pair.robot),
        batched=cfg.trainer.batched,
    )
    return [TrainedController(c, d, m) for (c, m), (d, _) in zip(fitted, setups, strict=True)]


def train_one(
    cfg: DictConfig, reservoir: int, demos: Demonstrations | None = None
) -> TrainedController:
    """Build and train controller number ``reservoir`` of the composed config ``cfg``.

    ``demos`` defaults to a fresh dataset from the demonstrator on the same stream key.
    """
    pair = _Pair.of(cfg)
    given = {} if demos is None else {reservoir: demos}
    return _fit(cfg, pair, _controller_setups(cfg, pair, [reservoir], given))[0]


def train_controllers(
    cfg: DictConfig, progress: bool = True, first_demos: Demonstrations | None = None
) -> list[TrainedController]:
    """The ``protocol.reservoirs`` controllers of one (env, sensors) pair.

    Controller ``r`` is what :func:`train_one` gives for ``r`` (its own streams, so it does
    not depend on the others); their readouts are fitted in one batched pass.
    ``first_demos`` (e.g. a demonstrate run's dataset, which uses reservoir 0's stream key)
    trains controller 0; the others collect their own on their own streams.
    """
    pair = _Pair.of(cfg)
    n = cfg.protocol.reservoirs
    given = {} if first_demos is None else {0: first_demos}
    desc = f"train env {cfg.env.name}, {cfg.robot.n_sensors} sensors"
    with tqdm(total=n, desc=desc, disable=not progress, leave=False) as bar:
        return _fit(cfg, pair, _controller_setups(cfg, pair, list(range(n)), given, bar))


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


SUCCESS_METRICS = {"left": "success_left", "right": "success_right", "overall": "success_overall"}
"""Metric names of a cell's success fractions (the same in every stage and in the UI)."""


def cell_metrics(cell: dict, prefix: str = "") -> dict[str, float]:
    """The numeric entries of a :func:`cell_summary` as flat MLflow metrics
    (``success_left``, ``success_right``, ``success_overall``, ``neither``,
    ``*_ci_low`` / ``*_ci_high``, …, and the nested ``difficulty`` / ``demos`` statistics as
    ``difficulty.gap_mean``, …)."""
    out: dict[str, float] = {}
    for key, value in cell.items():
        if key in ("difficulty", "demos"):  # nested statistics: difficulty.gap_mean, ...
            out.update({f"{prefix}{key}.{k}": float(v) for k, v in value.items()})
        elif key.endswith("_ci"):
            name = SUCCESS_METRICS.get(key[: -len("_ci")], key[: -len("_ci")])
            out[f"{prefix}{name}_ci_low"], out[f"{prefix}{name}_ci_high"] = map(float, value)
        elif isinstance(value, float) and key != "noise":
            out[f"{prefix}{SUCCESS_METRICS.get(key, key)}"] = value
    return out
