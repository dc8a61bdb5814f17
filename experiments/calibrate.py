"""Calibrate the simulated world to what the paper publishes (issue 8; docs/calibration.md).

    python -m experiments.calibrate                      # every stage: hours on 2 cores
    python -m experiments.calibrate --stage sensitivity  # one stage (expert, search, confirm,
                                                         # sensitivity, best, ablation, protocol)
    python -m experiments.calibrate --stage report       # markdown tables of stored results
    python -m experiments.calibrate --quick --output /tmp/c.json  # smoke run, a minute

Every number comes from the library's own protocol code (the ``paper`` stage's cells,
:func:`tmaze.stages.cell_configs`, trained and tested by :mod:`tmaze.protocol`), run on the
seeds reserved for calibration (:data:`tmaze.protocol.CALIBRATION_SEEDS`), never on the
reported seeds 0, 1, 2. Stages:

1. ``expert`` — the demonstrator's path length (the paper: 26.3 ± 1.6 steps in env A, 34.9 ±
   1.5 in B) for each way the expert can decide where to turn and stop, and the turn and goal
   distances of the sensor-cued expert: which rule set matches the paper's mean *and* spread.
2. ``search`` — the choices the paper leaves open (sign position and length, sensor model,
   collision rule) as a grid of plausible values, the full paper protocol (8 cells × 10
   reservoirs × 30 runs) on two calibration seeds each; every world is checked against the
   paper's non-table facts (cue perceived while driving, cue-to-turn gap ≥ 5 steps in A) and
   ranked by how far its 16 entries lie from Tables I and II.
3. ``confirm`` — the best worlds of the search on four further calibration seeds.
4. ``sensitivity`` — from the calibrated world (the defaults in ``conf/``), each choice moved
   alone to its alternatives: how it moves the 16 entries.
5. ``best`` — ``experiment=best``'s levers (DART turn noise, leak rate, number of
   demonstrations, ridge) as a grid, on *validation* episodes (``protocol.split=validation``)
   of calibration seeds: the choice in ``conf/experiment/best.yaml``.
6. ``ablation`` — each of ``best``'s levers alone from the paper's settings and each removed
   from ``best``, on validation episodes.
7. ``protocol`` — ``experiment=paper`` and ``experiment=best`` on test episodes of three
   calibration seeds (the reported seeds 0, 1, 2 are run with ``pipelines.paper``).

Results go to ``experiments/calibration.json`` (one key per stage; a stage rerun replaces its
own key), with the exact overrides of every world so each row can be rerun with
``python -m pipelines.paper <overrides> seed=<seed>``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy: two processes share two cores

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import itertools  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from multiprocessing import get_context  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "calibration.json"
#: The stand-still world's calibration (issue 8: the sign lit during the warm-up too), kept
#: for the side-by-side in docs/calibration.md; ``--output`` it to rerun that world.
STANDSTILL_RESULTS = HERE / "calibration_standstill.json"

#: The paper's expert: mean and SD of its path length [steps] (section III.A).
PAPER_EXPERT = {"A": (26.3, 1.6), "B": (34.9, 1.5)}

#: Options of the ``expert`` stage: how the demonstrator decides where to turn and stop.
EXPERT_RULES: dict[str, list[str]] = {
    "pose turn, pose goal": ["demonstrator.turn_cue=pose", "demonstrator.goal_cue=pose"],
    "pose turn, sensed goal": ["demonstrator.turn_cue=pose", "demonstrator.goal_cue=front"],
    "sensed opening, sensed goal": ["demonstrator.turn_cue=opening"],
    "sensed wall ahead, sensed goal": ["demonstrator.turn_cue=front"],
}
EXPERT_TURN_DISTANCES = (90.0, 100.0, 110.0)
EXPERT_GOAL_DEPTHS = (35.0, 40.0, 45.0)

#: The ``search`` grid: each axis a choice the paper leaves open, with its plausible values.
SIGN_Y_MIN = (20.0, 30.0, 40.0, 50.0)  # [d.u.] beside the start to a third of A's corridor
SIGN_LENGTH = (20.0, 25.0, 35.0, 50.0)  # [d.u.]
SENSOR_MODELS: dict[str, list[str]] = {
    "cone 20 deg": ["robot.aperture_deg=20", "robot.rays_per_sensor=3"],
    "cone 10 deg": ["robot.aperture_deg=10", "robot.rays_per_sensor=3"],
    "single ray": ["robot.aperture_deg=0", "robot.rays_per_sensor=1"],
}
COLLISION_RULES: dict[str, list[str]] = {
    "back 3, turn 5": ["robot.collision_step_back=3", "robot.collision_turn_deg=5"],
    "back 10, turn 10": ["robot.collision_step_back=10", "robot.collision_turn_deg=10"],
}
#: A world fits Figs. 4 and 5 only if (nearly) every demonstration sees the sign while
#: driving: an episode that never sees it cannot be solved but by chance.
MIN_CUE_DRIVE_RATE = 0.995
#: The paper's cue is "received while driving": at most this fraction of the demonstrations
#: and of the test episodes of any cell may have the sign in view during the stand-still.
MAX_CUE_WARMUP_RATE = 0.02
SEARCH_SEEDS = (1000, 1001)
CONFIRM_SEEDS = (1002, 1003, 1004, 1005)
CONFIRM_TOP = 6
SENSITIVITY_SEEDS = (1000, 1001, 1002, 1003)


def sensitivity_worlds() -> dict[str, list[str]]:
    """``sensitivity`` rows: one choice moved from the calibrated world (``conf/`` defaults)."""
    from tmaze.app import compose_config

    env = compose_config("paper").env
    y0, y1 = float(env.sign_y_min), float(env.sign_y_max)
    rows: dict[str, list[str]] = {
        "calibrated world (conf/ defaults)": [],
        # the cue: the light sign on during the stand-still too (issue 8's world)
        "sign lit from the start (the stand-still world)": ["env.sign_lit_from=start"],
        # the demonstrations
        "demos run the full horizon, expert standing at the goal": [
            "demonstrator.end_at_goal=false"
        ],
        "expert turns by its true pose": ["demonstrator.turn_cue=pose"],
        "expert turns and stops by its true pose": [
            "demonstrator.turn_cue=pose",
            "demonstrator.goal_cue=pose",
        ],
        "expert turns when the goal side opens": ["demonstrator.turn_cue=opening"],
        "failed expert runs kept": ["demonstrator.only_correct=false"],
        # the world
        f"sign 5 d.u. longer ({y0:g}-{y1 + 5:g})": [f"env.sign_y_max={y1 + 5}"],
        f"sign 5 d.u. shorter ({y0:g}-{y1 - 5:g})": [f"env.sign_y_max={y1 - 5}"],
        f"sign 10 d.u. higher ({y0 + 10:g}-{y1 + 10:g})": [
            f"env.sign_y_min={y0 + 10}",
            f"env.sign_y_max={y1 + 10}",
        ],
        "sign 50-100 (before calibration)": ["env.sign_y_min=50", "env.sign_y_max=100"],
        "start y 40 (before calibration)": ["env.start_y=40"],
        "corridor 80 wide": ["env.corridor_right_x=380", "env.start_x=340"],
        "corridor 120 wide": ["env.corridor_right_x=420", "env.start_x=360"],
        "robot radius 15 (start y 25)": ["robot.radius=15", "env.start_y=25"],
        "colour of nothing in range = red (0)": ["robot.empty_hue=0.0"],
        # the readout and reservoir the paper leaves open
        "ridge 1e-9 (plain least squares)": ["model.nodes.readout.ridge=1e-9"],
        "ridge 1e-4": ["model.nodes.readout.ridge=1e-4"],
        "reservoir connectivity 1.0 (dense)": ["model.nodes.reservoir.rc_connectivity=1.0"],
        "reservoir connectivity 0.02": ["model.nodes.reservoir.rc_connectivity=0.02"],
    }
    for name, over in SENSOR_MODELS.items():
        rows[f"sensors: {name}"] = over
    for name, over in COLLISION_RULES.items():
        rows[f"collision: {name}"] = over
    rows[
        "world before calibration (start 40, sign 50-100, corridor 150, pose expert, full horizon)"
    ] = [
        "env.start_y=40",
        "env.sign_y_min=50",
        "env.sign_y_max=100",
        "env.corridor_length=150",
        "env.goal_depth=35",
        "demonstrator.turn_cue=pose",
        "demonstrator.goal_cue=pose",
        "demonstrator.end_at_goal=false",
        "demonstrator.only_correct=false",
    ]
    return rows


#: ``best`` stage: ``experiment=best``'s levers, each world tested on *validation* episodes
#: (``protocol.split=validation``) of calibration seeds; the test episodes of the reported
#: seeds never inform the choice.
BEST_BASE = ["experiment=best", "protocol.split=validation"]
BEST_GRID = {
    "demonstrator.perturb_turn_deg": (10.0, 15.0, 20.0),
    "model.nodes.reservoir.lr": (0.2, 0.3, 0.5),
    "demonstrator.n_demos": (200, 400),
    "model.nodes.readout.ridge": (1e-5, 1e-4),
}
BEST_SEEDS = (1000, 1001)


def best_grid() -> dict[str, list[str]]:
    """Every combination of :data:`BEST_GRID` on top of ``experiment=best``."""
    keys = list(BEST_GRID)
    worlds = {}
    for values in itertools.product(*BEST_GRID.values()):
        pairs = list(zip(keys, values, strict=True))
        name = ", ".join(f"{k.rsplit('.', 1)[-1]} {v:g}" for k, v in pairs)
        worlds[name] = [*BEST_BASE, *(f"{k}={v}" for k, v in pairs)]
    return worlds


def best_rank_key(agg: dict) -> tuple:
    """``best``'s targets: every entry at least the paper's, 7-sensor entries >= 0.95 (A) /
    0.90 (B), robots that stay in the arm they reached (in no cell do more than
    :data:`MAX_GOAL_ARM_LEFT_RATE` of the runs reach the goal and leave its arm), then the
    highest mean of 16 (on validation episodes)."""
    mean = np.array(agg["entries_mean"])
    paper = np.array(agg["paper"])
    seven = [i for i, lab in enumerate(agg["labels"]) if lab[1] == "7"]
    floor = np.array([0.95 if agg["labels"][i][0] == "A" else 0.90 for i in seven])
    misses = int((mean < paper).sum() + (mean[seven] < floor).sum())
    left = agg["facts"].get("cell_goal_arm_left_rate_max", float("nan"))
    misses += int(bool(left > MAX_GOAL_ARM_LEFT_RATE))
    return (misses, -agg["mean16"])


#: ``best``'s robots stay where they arrived: at most this fraction of a cell's runs may reach
#: the goal and then end outside its arm.
MAX_GOAL_ARM_LEFT_RATE = 0.01


#: ``ablation`` stage: each of ``best``'s levers alone from the paper's settings, and each
#: removed from ``best``, on validation episodes of calibration seeds.
_DART = [
    "demonstrator.perturb_turn_deg=20",
    "demonstrator.turn_cue=pose",
    "demonstrator.goal_cue=pose",
    "demonstrator.only_correct=false",
]
ABLATION: dict[str, list[str]] = {
    "paper settings (experiment=paper)": ["experiment=paper"],
    "+ DART 20 deg (pose-cued expert)": ["experiment=paper", *_DART],
    "+ pose-cued expert only (no DART)": ["experiment=paper", *_DART[1:]],
    "+ leaky reservoir lr 0.2": [
        "experiment=paper",
        "model=leaky_esn",
        "model.nodes.reservoir.lr=0.2",
    ],
    "+ 400 demonstrations": ["experiment=paper", "demonstrator.n_demos=400"],
    "+ ridge 1e-5": ["experiment=paper", "model.nodes.readout.ridge=1e-5"],
    "experiment=best": ["experiment=best"],
    "best without DART": ["experiment=best", "demonstrator.perturb_turn_deg=0"],
    "best with the paper's lr 1.0": ["experiment=best", "model.nodes.reservoir.lr=1.0"],
    "best with 50 demonstrations": ["experiment=best", "demonstrator.n_demos=50"],
    "best with DART on the sensor-cued expert": [
        "experiment=best",
        "demonstrator.turn_cue=front",
        "demonstrator.goal_cue=front",
    ],
    "best trained on demos that end at the goal (never shown a stop)": [
        "experiment=best",
        "demonstrator.end_at_goal=true",
    ],
    "+ expert shown standing at the goal to the horizon": [
        "experiment=paper",
        "demonstrator.end_at_goal=false",
    ],
}
ABLATION_SEEDS = (1000, 1001)

PROTOCOL_RUNS: dict[str, list[str]] = {
    "experiment=paper": ["experiment=paper"],
    "experiment=best": ["experiment=best"],
}
PROTOCOL_SEEDS = (1000, 1001, 1002)

QUICK = [
    "protocol.reservoirs=2",
    "protocol.runs_per_reservoir=4",
    "demonstrator.n_demos=6",
    "model.nodes.reservoir.units=60",
]


# --------------------------------------------------------------------------------------------
# evaluating one world


def evaluate_world(overrides: Sequence[str], seed: int) -> dict:
    """The ``paper`` stage's computation (tables and difficulty, no figures) for one world.

    Parameters
    ----------
    overrides : sequence of str
        Hydra overrides of ``conf/paper.yaml`` that make the world (applied to every cell).
    seed : int
        Run seed; must be a calibration seed unless ``--allow-reported-seeds``.

    Returns
    -------
    dict
        ``cells`` (:func:`tmaze.protocol.cell_summary` of each cell), ``demos`` (per env and
        sensors: the summary of all the controllers' demonstrations), ``entries`` (the 16
        table entries, order of :func:`paper_entries`), ``seconds``.
    """
    import warnings

    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tmaze.app import CONF_DIR
    from tmaze.config import EnvConfig, register_configs, to_object, validate
    from tmaze.demonstrator import Demonstrations
    from tmaze.protocol import cell_summary, evaluate_controllers, train_controllers
    from tmaze.sim.geometry import MazeGeometry
    from tmaze.stages import cell_configs

    warnings.filterwarnings("ignore", category=RuntimeWarning)
    t0 = time.perf_counter()
    register_configs()
    overrides = [*overrides, f"seed={seed}", "tracking=off"]
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("paper", overrides=overrides)
        validate(cfg)
        cells_cfg = cell_configs(cfg, overrides)
    trained, cells, demos = {}, [], {}
    for cell_cfg in cells_cfg:
        pair = (str(cell_cfg.env.name), int(cell_cfg.robot.n_sensors))
        if pair not in trained:
            trained[pair] = train_controllers(cell_cfg, progress=False)
            env = to_object(cell_cfg.env, EnvConfig)
            pooled = Demonstrations.concat([t.demos for t in trained[pair]])
            demos[f"{pair[0]}{pair[1]}"] = pooled.summary(
                MazeGeometry.from_config(env), env.warmup_steps
            )
        res = evaluate_controllers(cell_cfg, [t.controller for t in trained[pair]], False)
        cells.append(cell_summary(*pair, cell_cfg.evaluator.sensor_noise, res))
    return {
        "cells": [_jsonable(c) for c in cells],
        "demos": demos,
        "entries": [v for c in cells for v in (c["left"], c["right"])],
        "seconds": time.perf_counter() - t0,
    }


def _jsonable(cell: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in cell.items()}


def _job(args: tuple[str, tuple[str, ...], int]) -> tuple[str, int, dict]:
    name, overrides, seed = args
    return name, seed, evaluate_world(list(overrides), seed)


def evaluate_many(
    worlds: dict[str, list[str]], seeds: Sequence[int], jobs: int, extra: Sequence[str] = ()
) -> dict[str, dict]:
    """Every world on every seed, ``jobs`` processes; returns ``{name: aggregate}``."""
    from tqdm.auto import tqdm

    from tmaze.protocol import CALIBRATION_SEEDS

    bad = [s for s in seeds if s not in CALIBRATION_SEEDS]
    if bad:
        raise SystemExit(f"seeds {bad} are not calibration seeds {CALIBRATION_SEEDS}")
    tasks = [(n, tuple([*o, *extra]), s) for n, o in worlds.items() for s in seeds]
    runs: dict[str, dict[int, dict]] = {n: {} for n in worlds}
    bar = tqdm(total=len(tasks), desc="worlds x seeds")
    if jobs > 1:
        with get_context("spawn").Pool(jobs) as pool:
            for name, seed, res in pool.imap_unordered(_job, tasks):
                runs[name][seed] = res
                bar.update()
    else:
        for task in tasks:
            name, seed, res = _job(task)
            runs[name][seed] = res
            bar.update()
    bar.close()
    return {n: aggregate(worlds[n], [runs[n][s] for s in seeds], seeds) for n in worlds}


# --------------------------------------------------------------------------------------------
# scoring against the paper


def paper_entries(cells: Sequence[dict]) -> list[float]:
    """The paper's entries in the order of ``cells`` (left, right of each)."""
    from tmaze.protocol import PAPER_TABLES

    key = lambda c: (c["env"], c["sensors"], round(c["noise"], 4))  # noqa: E731
    return [v for c in cells for v in PAPER_TABLES[key(c)]]


def _group(cells: Sequence[dict], entries: np.ndarray, env: str, sensors: int) -> float:
    idx = [2 * i + k for i, c in enumerate(cells) for k in (0, 1)]
    mine = [j for j in idx if cells[j // 2]["env"] == env and cells[j // 2]["sensors"] == sensors]
    return float(np.mean(entries[mine]))


def aggregate(overrides: list[str], runs: list[dict], seeds: Sequence[int]) -> dict:
    """Seed-averaged entries, their distance from the paper, and the paper's other facts."""
    cells = runs[0]["cells"]
    paper = np.array(paper_entries(cells))
    per_seed = np.array([r["entries"] for r in runs])  # (S, 16)
    mean = per_seed.mean(axis=0)
    dev = per_seed - paper
    labels = [f"{c['env']}{c['sensors']}@{c['noise']:g} {s}" for c in cells for s in "LR"]

    def diff(key: str, env: str | None = None, sensors: int | None = None) -> float:
        vals = [
            c["difficulty"][key]
            for r in runs
            for c in r["cells"]
            if (env is None or c["env"] == env) and (sensors is None or c["sensors"] == sensors)
        ]
        return float(np.nanmean(vals))

    def demo(key: str, name: str) -> float:
        return float(np.mean([r["demos"][name][key] for r in runs if name in r["demos"]]))

    pairs = sorted(runs[0]["demos"])
    expert = {
        e: {
            "steps_mean": float(np.mean([demo("steps_mean", p) for p in pairs if p[0] == e])),
            "steps_sd": float(np.mean([demo("steps_sd", p) for p in pairs if p[0] == e])),
        }
        for e in sorted({p[0] for p in pairs})
    }
    facts = {
        "expert": expert,
        # the sign is seen while driving in every demonstration, last seen after the start
        "demo_cue_drive_rate": min(demo("difficulty.cue_drive_rate", p) for p in pairs),
        "demo_cue_last_mean": {p: demo("difficulty.cue_last_mean", p) for p in pairs},
        "demo_cue_warmup_rate": {p: demo("difficulty.cue_warmup_rate", p) for p in pairs},
        "demo_gap_mean": {p: demo("difficulty.gap_mean", p) for p in pairs},
        "cell_cue_warmup_rate_7": diff("cue_warmup_rate", sensors=7),
        "cell_cue_warmup_rate_3": diff("cue_warmup_rate", sensors=3),
        "cue_warmup_rate_max": max(
            [demo("difficulty.cue_warmup_rate", p) for p in pairs]
            + [c["difficulty"]["cue_warmup_rate"] for r in runs for c in r["cells"]]
        ),
        "cell_goal_arm_left_rate_max": max(
            c["difficulty"].get("goal_arm_left_rate", float("nan"))
            for r in runs
            for c in r["cells"]
        ),
        "cell_gap_mean_A": diff("gap_mean", "A"),
        "cell_gap_mean_B": diff("gap_mean", "B"),
    }
    checks = {
        "expert_steps_within_3pct": all(
            abs(expert[e]["steps_mean"] - m) <= 0.03 * m
            for e, (m, _) in PAPER_EXPERT.items()
            if e in expert
        ),
        "expert_sd_within_30pct": all(
            abs(expert[e]["steps_sd"] - sd) <= 0.3 * sd
            for e, (_, sd) in PAPER_EXPERT.items()
            if e in expert
        ),
        "cue_perceived_while_driving": facts["demo_cue_drive_rate"] >= MIN_CUE_DRIVE_RATE
        and min(facts["demo_cue_last_mean"].values()) >= 1.0,
        "gap_A_at_least_5": facts["cell_gap_mean_A"] >= 5.0,
        "cue_not_in_warmup": _cue_not_in_warmup(facts),
    }
    groups = {f"{e}{n}": _group(cells, mean, e, n) for e in ("A", "B") for n in (3, 7) if pairs}
    neither = {
        f"{e}{n}": float(
            np.mean(
                [
                    c["neither"]
                    for r in runs
                    for c in r["cells"]
                    if (c["env"], c["sensors"]) == (e, n)
                ]
            )
        )
        for e in ("A", "B")
        for n in (3, 7)
    }
    return {
        "overrides": overrides,
        "seeds": list(seeds),
        "labels": labels,
        "paper": paper.tolist(),
        "entries_per_seed": per_seed.tolist(),
        "entries_mean": mean.tolist(),
        "mean16_per_seed": per_seed.mean(axis=1).tolist(),
        "mean16": float(mean.mean()),
        "rms_dev": float(np.sqrt(np.mean((mean - paper) ** 2))),
        "max_abs_dev": float(np.abs(dev).max()),
        "entries_outside_012": int((np.abs(dev) > 0.12).sum(axis=1).max()),
        "groups": groups,
        "neither": neither,
        "facts": facts,
        "checks": checks,
        "plausible": all(checks.values()),
        "seconds": float(sum(r["seconds"] for r in runs)),
        "runs": runs,
    }


def recheck(agg: dict) -> dict:
    """Recompute ``checks`` / ``plausible`` of a stored aggregate from its ``facts``."""
    facts = agg["facts"]
    agg["checks"]["cue_perceived_while_driving"] = (
        facts["demo_cue_drive_rate"] >= MIN_CUE_DRIVE_RATE
        and min(facts["demo_cue_last_mean"].values()) >= 1.0
    )
    agg["checks"]["cue_not_in_warmup"] = _cue_not_in_warmup(facts)
    agg["plausible"] = all(agg["checks"].values())
    return agg


def _cue_not_in_warmup(facts: dict) -> bool:
    # records of the stand-still calibration predate the fact: computed from its rates
    worst = facts.get(
        "cue_warmup_rate_max",
        max([*facts["demo_cue_warmup_rate"].values(), facts["cell_cue_warmup_rate_7"]]),
    )
    return worst <= MAX_CUE_WARMUP_RATE


def rank_key(agg: dict) -> tuple:
    """Worlds that meet the paper's facts first, then by distance from Tables I and II."""
    return (not agg["plausible"], agg["rms_dev"] + abs(agg["mean16"] - 0.656))


def line(name: str, agg: dict) -> str:
    g = agg["groups"]
    return (
        f"{name[:58]:58s} mean16 {agg['mean16']:.3f} rms {agg['rms_dev']:.3f} "
        f"max {agg['max_abs_dev']:.2f} out {agg['entries_outside_012']} | "
        f"A3 {g['A3']:.2f} A7 {g['A7']:.2f} B3 {g['B3']:.2f} B7 {g['B7']:.2f} "
        f"| warm7 {agg['facts']['cell_cue_warmup_rate_7']:.2f} "
        f"gapA {agg['facts']['cell_gap_mean_A']:.1f} gapB {agg['facts']['cell_gap_mean_B']:.1f}"
        f"{'' if agg['plausible'] else '  (fails: ' + ', '.join(k for k, v in agg['checks'].items() if not v) + ')'}"
    )


# --------------------------------------------------------------------------------------------
# stages


def stage_expert(quick: bool) -> dict:
    """Expert path length (mean, SD) per rule set and per turn / goal distance."""
    from tmaze.app import compose_config
    from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig, to_object
    from tmaze.demonstrator import collect_demonstrations
    from tmaze.protocol import CALIBRATION_SEEDS
    from tmaze.sim.geometry import MazeGeometry

    n_demos = 40 if quick else 400
    rows = []
    grid = [(r, 100.0, 40.0) for r in EXPERT_RULES]
    grid += [
        ("sensed wall ahead, sensed goal", t, g)
        for t, g in itertools.product(EXPERT_TURN_DISTANCES, EXPERT_GOAL_DEPTHS)
        if (t, g) != (100.0, 40.0)
    ]
    for rule, turn, goal in grid:
        row = {"rule": rule, "turn_distance": turn, "goal_depth": goal}
        for env_name in ("A", "B"):
            over = [
                f"env={env_name}",
                *EXPERT_RULES[rule],
                f"demonstrator.turn_distance={turn}",
                f"env.goal_depth={goal}",
                f"demonstrator.n_demos={n_demos}",
            ]
            cfg = compose_config("demonstrate", over)
            env = to_object(cfg.env, EnvConfig)
            robot = to_object(cfg.robot, RobotConfig)
            demo_cfg = to_object(cfg.demonstrator, DemonstratorConfig)
            every = dataclasses.replace(demo_cfg, only_correct=False)
            raw = collect_demonstrations(env, robot, every, CALIBRATION_SEEDS[0], progress=False)
            kept = collect_demonstrations(
                env, robot, demo_cfg, CALIBRATION_SEEDS[0], progress=False
            )
            geometry = MazeGeometry.from_config(env)
            summary = kept.summary(geometry, env.warmup_steps)
            row[env_name] = {
                "steps_mean": summary["steps_mean"],
                "steps_sd": summary["steps_sd"],
                "expert_failure_rate": float(1.0 - raw.correct(geometry).mean()),
                "turn_start_mean": summary["difficulty.turn_start_mean"],
                "collision_rate": summary["collision_rate"],
            }
        m = {e: row[e]["steps_mean"] for e in ("A", "B")}
        s = {e: row[e]["steps_sd"] for e in ("A", "B")}
        row["b_minus_a"] = m["B"] - m["A"]
        row["meets_paper"] = all(
            abs(m[e] - PAPER_EXPERT[e][0]) <= 0.03 * PAPER_EXPERT[e][0]
            and abs(s[e] - PAPER_EXPERT[e][1]) <= 0.3 * PAPER_EXPERT[e][1]
            for e in ("A", "B")
        )
        rows.append(row)
        print(
            f"{rule:32s} turn {turn:5.0f} goal {goal:4.0f} | A {m['A']:.2f} ± {s['A']:.2f} "
            f"B {m['B']:.2f} ± {s['B']:.2f} (paper 26.3 ± 1.6, 34.9 ± 1.5) "
            f"fail A {row['A']['expert_failure_rate']:.3f} {'ok' if row['meets_paper'] else ''}"
        )
    ok = [r for r in rows if r["meets_paper"]]
    chosen = min(
        ok,
        key=lambda r: sum(abs(r[e]["steps_mean"] / PAPER_EXPERT[e][0] - 1) for e in ("A", "B")),
        default=None,
    )
    if chosen is not None:
        print(
            f"chosen: {chosen['rule']}, turn_distance {chosen['turn_distance']:g}, "
            f"goal_depth {chosen['goal_depth']:g} (closest mean path to the paper's)"
        )
    return {"n_demos": n_demos, "seed": CALIBRATION_SEEDS[0], "rows": rows, "chosen": chosen}


#: ``visibility`` stage: a sign lit from the start, 20 d.u. long, at each of these positions
#: along A's corridor wall [d.u.], seen from how many jittered start poses.
VISIBILITY_SIGN_Y_MIN = tuple(float(y) for y in range(0, 127, 10))
VISIBILITY_SIGN_LENGTH = 20.0


def stage_visibility(quick: bool) -> dict:
    """Why the sign must be lit with the drive: the fraction of jittered start poses from
    which a sign that is always lit is in view, for every position along A's corridor wall
    (no static sign in A's corridor is out of sight of every start pose of the 7-sensor
    robot). Pure geometry: one sensor reading per start pose, no noise."""
    from tmaze.app import compose_config
    from tmaze.config import EnvConfig, RobotConfig, to_object
    from tmaze.protocol import CALIBRATION_SEEDS
    from tmaze.sim.geometry import MazeGeometry
    from tmaze.sim.sensors import read_sensors

    n = 500 if quick else 20_000
    rng = np.random.default_rng(CALIBRATION_SEEDS[0])
    jitter = rng.uniform(-1.0, 1.0, size=(n, 3))
    sides = np.arange(n) % 2
    rows = []
    for y0 in VISIBILITY_SIGN_Y_MIN:
        row = {"sign_y_min": y0, "sign_y_max": y0 + VISIBILITY_SIGN_LENGTH}
        for sensors in (3, 7):
            cfg = compose_config(
                "paper",
                [
                    "env=A",
                    f"robot=sensors{sensors}",
                    f"env.sign_y_min={y0}",
                    f"env.sign_y_max={y0 + VISIBILITY_SIGN_LENGTH}",
                    "env.sign_lit_from=start",
                ],
            )
            env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
            poses = np.column_stack(
                [
                    env.start_x + env.start_jitter_xy * jitter[:, 0],
                    env.start_y + env.start_jitter_xy * jitter[:, 1],
                    env.start_heading_deg + env.start_jitter_heading_deg * jitter[:, 2],
                ]
            )
            _, sees = read_sensors(MazeGeometry.from_config(env), robot, poses, sides)
            row[f"sensors{sensors}"] = float(sees.any(axis=1).mean())
        rows.append(row)
        print(
            f"sign {y0:5.0f}-{y0 + VISIBILITY_SIGN_LENGTH:<5.0f} in view from the start: "
            f"3 sensors {row['sensors3']:6.1%}, 7 sensors {row['sensors7']:6.1%}"
        )
    return {"n_poses": n, "seed": CALIBRATION_SEEDS[0], "rows": rows}


def markdown_visibility(vis: dict) -> str:
    rows = [
        "| sign (lit from the start) [d.u.] | in view from the start pose, 3 sensors | 7 sensors |",
        "|---|---|---|",
    ]
    for r in vis["rows"]:
        rows.append(
            f"| {r['sign_y_min']:g}–{r['sign_y_max']:g} | {r['sensors3']:.1%} | "
            f"{r['sensors7']:.1%} |"
        )
    return "\n".join(rows)


def search_grid() -> dict[str, list[str]]:
    """The ``search`` worlds: sign position x length x sensor model x collision rule."""
    worlds = {}
    for y0, length, (sname, sover), (cname, cover) in itertools.product(
        SIGN_Y_MIN, SIGN_LENGTH, SENSOR_MODELS.items(), COLLISION_RULES.items()
    ):
        name = f"sign {y0:.0f}-{y0 + length:.0f}, {sname}, {cname}"
        worlds[name] = [
            f"env.sign_y_min={y0}",
            f"env.sign_y_max={y0 + length}",
            *sover,
            *cover,
        ]
    return worlds


def pooled_ranking(store: dict) -> list[dict]:
    """The confirmed worlds ranked on all their seeds (search + confirm): the calibration's
    choice is the first."""
    rows = []
    for name, conf in store.get("confirm", {}).items():
        first = store["search"][name]
        per_seed = np.array(first["entries_per_seed"] + conf["entries_per_seed"])
        paper = np.array(first["paper"])
        mean = per_seed.mean(axis=0)
        agg = {
            "name": name,
            "overrides": first["overrides"],
            "seeds": first["seeds"] + conf["seeds"],
            "mean16": float(mean.mean()),
            "rms_dev": float(np.sqrt(np.mean((mean - paper) ** 2))),
            "entries_outside_012_per_seed": (np.abs(per_seed - paper) > 0.12).sum(1).tolist(),
            "entry_dev": dict(zip(first["labels"], (mean - paper).round(3).tolist(), strict=True)),
            "plausible": first["plausible"] and conf["plausible"],
        }
        rows.append(agg)
    return sorted(rows, key=rank_key)


def print_ranked(results: dict[str, dict], top: int | None = None) -> None:
    for name, agg in sorted(results.items(), key=lambda kv: rank_key(kv[1]))[:top]:
        print(line(name, agg))


def strip_runs(results: dict[str, dict], keep_runs: bool) -> dict[str, dict]:
    """Per-seed cell details are kept only where asked (they make the JSON large)."""
    return {
        n: a if keep_runs else {k: v for k, v in a.items() if k != "runs"}
        for n, a in results.items()
    }


# --------------------------------------------------------------------------------------------
# markdown for docs/calibration.md, from the stored results (no computation)


def _fmt(v: float, spec: str = ".2f") -> str:
    return "–" if v is None or not np.isfinite(v) else format(v, spec)


def markdown_expert(expert: dict) -> str:
    rows = [
        "| rule set (turn, goal) | turn distance [d.u.] | goal depth [d.u.] | A steps | "
        "B steps | B − A | failed runs (A) | meets the paper |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in expert["rows"]:
        rows.append(
            f"| {r['rule']} | {r['turn_distance']:g} | {r['goal_depth']:g} | "
            f"{r['A']['steps_mean']:.2f} ± {r['A']['steps_sd']:.2f} | "
            f"{r['B']['steps_mean']:.2f} ± {r['B']['steps_sd']:.2f} | {r['b_minus_a']:.2f} | "
            f"{r['A']['expert_failure_rate']:.1%} | {'yes' if r['meets_paper'] else 'no'} |"
        )
    return "\n".join(rows)


def markdown_worlds(results: dict[str, dict], reference: str | None = None) -> str:
    """Group means, mean of 16, distance from the paper, difficulty; ``reference`` adds
    each entry's change from that row."""
    head = (
        "| world | mean of 16 | rms dev. | max dev. | entries > ±0.12 (worst seed) | A3 | A7 | B3 "
        "| B7 | sign in view in warm-up (7 sensors) | gap A | gap B | meets the paper's facts |"
    )
    rows = [head, "|" + "---|" * 13]
    for name, a in results.items():
        g = a["groups"]
        f = a["facts"]
        rows.append(
            f"| {name} | {a['mean16']:.3f} | {a['rms_dev']:.3f} | {a['max_abs_dev']:.2f} | "
            f"{a['entries_outside_012']} | {g['A3']:.2f} | {g['A7']:.2f} | {g['B3']:.2f} | "
            f"{g['B7']:.2f} | {f['cell_cue_warmup_rate_7']:.0%} | {_fmt(f['cell_gap_mean_A'], '.1f')}"
            f" | {_fmt(f['cell_gap_mean_B'], '.1f')} | "
            f"{'yes' if a['plausible'] else 'no: ' + ', '.join(k for k, v in a['checks'].items() if not v)} |"
        )
    if reference is not None and reference in results:
        ref = np.array(results[reference]["entries_mean"])
        labels = results[reference]["labels"]
        rows += ["", "Change of each entry from the first row (seed means):", ""]
        rows.append("| world | " + " | ".join(labels) + " |")
        rows.append("|" + "---|" * (len(labels) + 1))
        for name, a in results.items():
            if name == reference:
                continue
            d = np.array(a["entries_mean"]) - ref
            rows.append(f"| {name} | " + " | ".join(f"{v:+.2f}" for v in d) + " |")
    return "\n".join(rows)


def markdown_training(results: dict[str, dict]) -> str:
    """Tables for the ``best`` and ``ablation`` stages: how well a training setup does (the
    world is the calibrated one throughout, so its distance from the paper is not the point)."""
    rows = [
        "| training | mean of 16 | A3 | A7 | B3 | B7 | lowest entry | entries below the paper's "
        "| lowest 7-sensor entry A / B |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, a in results.items():
        g, mean, paper = a["groups"], np.array(a["entries_mean"]), np.array(a["paper"])
        seven = {
            e: [m for m, lab in zip(mean, a["labels"], strict=True) if lab[:2] == f"{e}7"]
            for e in "AB"
        }
        rows.append(
            f"| {name} | {a['mean16']:.3f} | {g['A3']:.2f} | {g['A7']:.2f} | {g['B3']:.2f} | "
            f"{g['B7']:.2f} | {mean.min():.2f} | {int((mean < paper).sum())} | "
            f"{min(seven['A']):.2f} / {min(seven['B']):.2f} |"
        )
    return "\n".join(rows)


def markdown_report(store: dict) -> str:
    parts = []
    if "expert" in store:
        parts += ["### Expert", "", markdown_expert(store["expert"])]
    if "visibility" in store:
        parts += ["", "### Visibility from the start", "", markdown_visibility(store["visibility"])]
    for stage in ("search", "confirm", "sensitivity", "best", "ablation", "protocol"):
        if stage not in store:
            continue
        res = store[stage]
        if stage in ("search", "confirm"):
            res = dict(sorted(res.items(), key=lambda kv: rank_key(recheck(kv[1])))[:12])
        if stage == "best":
            res = dict(sorted(res.items(), key=lambda kv: best_rank_key(kv[1]))[:12])
        ref = next(iter(res)) if stage == "sensitivity" else None
        parts += ["", f"### {stage} (seeds {next(iter(res.values()))['seeds']})", ""]
        training = stage in ("best", "ablation")
        parts.append(markdown_training(res) if training else markdown_worlds(res, ref))
        if stage == "confirm":
            parts += ["", "### search + confirm, pooled (the first row is the choice)", ""]
            parts.append("| world | seeds | mean of 16 | rms dev. | entries > ±0.12 per seed |")
            parts.append("|---|---|---|---|---|")
            for r in pooled_ranking(store):
                parts.append(
                    f"| {r['name']} | {len(r['seeds'])} | {r['mean16']:.3f} | "
                    f"{r['rms_dev']:.3f} | {r['entries_outside_012_per_seed']} |"
                )
    return "\n".join(parts)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--stage",
        choices=[
            "expert",
            "visibility",
            "search",
            "confirm",
            "sensitivity",
            "best",
            "ablation",
            "protocol",
            "all",
            "report",
        ],
        default="all",
    )
    parser.add_argument("--jobs", type=int, default=2, help="processes (one BLAS thread each)")
    parser.add_argument("--quick", action="store_true", help="tiny protocol: a smoke run")
    parser.add_argument("--output", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    extra = QUICK if args.quick else []
    stages = (
        ["expert", "visibility", "search", "confirm", "sensitivity", "best", "ablation", "protocol"]
        if args.stage == "all"
        else [args.stage]
    )
    store = json.loads(args.output.read_text()) if args.output.exists() else {}
    if args.stage == "report":
        print(markdown_report(store))
        return
    for stage in stages:
        print(f"== stage {stage}")
        t0 = time.perf_counter()
        if stage == "expert":
            store["expert"] = stage_expert(args.quick)
        elif stage == "visibility":
            store["visibility"] = stage_visibility(args.quick)
        elif stage == "search":
            worlds = search_grid()
            if args.quick:
                worlds = dict(list(worlds.items())[:2])
            res = evaluate_many(worlds, SEARCH_SEEDS, args.jobs, extra)
            print_ranked(res, 20)
            store["search"] = strip_runs(res, keep_runs=False)
        elif stage == "confirm":
            searched = store.get("search")
            if not searched:
                raise SystemExit("run --stage search first")
            for agg in searched.values():  # the checks as they stand now
                recheck(agg)
            ranked = sorted(searched.items(), key=lambda kv: rank_key(kv[1]))[:CONFIRM_TOP]
            worlds = {n: a["overrides"] for n, a in ranked}
            res = evaluate_many(worlds, CONFIRM_SEEDS, args.jobs, extra)
            print_ranked(res)
            store["confirm"] = strip_runs(res, keep_runs=False)
            store["chosen"] = pooled_ranking(store)[0]
            print(f"chosen (all {len(store['chosen']['seeds'])} seeds): {store['chosen']}")
        elif stage == "sensitivity":
            worlds = sensitivity_worlds()
            worlds = dict(list(worlds.items())[:2]) if args.quick else worlds
            res = evaluate_many(worlds, SENSITIVITY_SEEDS, args.jobs, extra)
            for name, agg in res.items():
                print(line(name, agg))
            store["sensitivity"] = strip_runs(res, keep_runs=False)
        elif stage == "best":
            worlds = best_grid()
            worlds = dict(list(worlds.items())[:2]) if args.quick else worlds
            res = evaluate_many(worlds, BEST_SEEDS, args.jobs, extra)
            for name, agg in sorted(res.items(), key=lambda kv: best_rank_key(kv[1])):
                print(f"misses {best_rank_key(agg)[0]} " + line(name, agg))
            store["best"] = strip_runs(res, keep_runs=False)
        elif stage == "ablation":
            worlds = {n: [*o, "protocol.split=validation"] for n, o in ABLATION.items()}
            worlds = dict(list(worlds.items())[:2]) if args.quick else worlds
            res = evaluate_many(worlds, ABLATION_SEEDS, args.jobs, extra)
            for name, agg in res.items():
                print(line(name, agg))
            store["ablation"] = strip_runs(res, keep_runs=False)
        elif stage == "protocol":
            res = evaluate_many(PROTOCOL_RUNS, PROTOCOL_SEEDS, args.jobs, extra)
            for name, agg in res.items():
                print(line(name, agg))
            store["protocol"] = strip_runs(res, keep_runs=True)
        store.setdefault("seconds", {})[stage] = time.perf_counter() - t0
        store["quick"] = bool(args.quick)
        args.output.write_text(json.dumps(store, indent=1, default=float) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
