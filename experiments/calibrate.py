"""Score the calibration sweeps against the paper and write their report (issues 8, 17, 20;
docs/calibration.md).

Every candidate world or training is a config override set, run as a Hydra sweep of a stage
on the seeds reserved for calibration (:data:`tmaze.protocol.CALIBRATION_SEEDS`, never the
reported seeds 0, 1, 2) and tracked in MLflow, one nested run per job::

    python -m pipelines.demonstrate -m sweep=calibrate_expert   # expert rules x distances
    python -m pipelines.paper -m sweep=calibrate_search         # open choices of the world
    python -m experiments.calibrate confirm --parent calibrate_search   # prints the 6 below
    python -m pipelines.paper -m sweep=calibrate_confirm +calibrate/sign=... ...
    python -m pipelines.paper -m sweep=calibrate_sensitivity    # each choice moved alone
    python -m pipelines.paper -m sweep=calibrate_best           # experiment=best's levers
    python -m pipelines.paper -m sweep=calibrate_ablation       # validation episodes
    python -m pipelines.paper -m sweep=calibrate_protocol       # paper and best, test episodes

What stays here reads them back from MLflow and scores them against the paper's published
facts::

    python -m experiments.calibrate report --parent calibrate_search [--parent <run id> ...]
    python -m experiments.calibrate visibility    # geometry: where a sign lit from the start is seen
    python -m experiments.calibrate history       # the tables of experiments/calibration.json

``--parent`` is a sweep parent's run id, its run name, or the name of its sweep
(``calibrate_search``: the newest parent launched with ``sweep=calibrate_search``); several
parents pool their jobs by candidate (search + confirm: every seed of a world together).
Trailing Hydra overrides choose the store (``tracking=server``, ``tracking.uri=...``).
``experiments/calibration.json`` and ``calibration_standstill.json`` are the historical
record of the calibrations documented in docs/calibration.md (written by this script before
its grids became sweeps); nothing writes them any more.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
#: The record of the driving world's calibration (docs/calibration.md Part I; Part II's is
#: ``calibration_standstill.json`` beside it): what ``history`` renders by default.
RESULTS = HERE / "calibration.json"

#: The paper's expert: mean and SD of its path length [steps] (section III.A).
PAPER_EXPERT = {"A": (26.3, 1.6), "B": (34.9, 1.5)}

#: A world fits Figs. 4 and 5 only if (nearly) every demonstration sees the sign while
#: driving: an episode that never sees it cannot be solved but by chance.
MIN_CUE_DRIVE_RATE = 0.995
#: The paper's cue is "received while driving": at most this fraction of the demonstrations
#: and of the test episodes of any cell may have the sign in view during the stand-still.
MAX_CUE_WARMUP_RATE = 0.02
#: How many of the search's best worlds the confirmation reruns on further seeds.
CONFIRM_TOP = 6
#: ``best``'s robots stay where they arrived: at most this fraction of a cell's runs may reach
#: the goal and then end outside its arm.
MAX_GOAL_ARM_LEFT_RATE = 0.01

#: The calibration sweeps (``conf/sweep/calibrate_<stage>.yaml``) and the stage each runs.
STAGES = {
    "expert": "demonstrate",
    "search": "paper",
    "confirm": "paper",
    "sensitivity": "paper",
    "best": "paper",
    "ablation": "paper",
    "protocol": "paper",
}
#: Stages that choose a training: measured on validation episodes, never on test episodes.
VALIDATION_STAGES = ("best", "ablation")
#: The part of a sweep's overrides that is not the candidate: the sweep itself and the seed.
_NOT_CANDIDATE = re.compile(r"^(sweep|seed)=")
#: The cell summaries a paper run logs (:func:`tmaze.stages.write_tables`) are read at most
#: this large: a stranger's file.
MAX_TABLES_BYTES = 10_000_000
#: Keys every cell of a paper run's ``tables.json`` must hold for the scoring.
CELL_KEYS = ("env", "sensors", "noise", "left", "right", "neither", "difficulty", "demos")


class CalibrationError(ValueError):
    """A sweep or run that cannot be scored (one line, naming the run and what is wrong)."""


# --------------------------------------------------------------------------------------------
# reading the sweeps back from MLflow


def open_store(overrides: Sequence[str] = ()) -> Any:
    """The configured MLflow store (``conf/tracking``, with Hydra ``overrides``), MLflow
    pointed at it; returns :class:`tmaze.tracking.store.Store`."""
    from tmaze.app import compose_config
    from tmaze.config import validate
    from tmaze.tracking.store import configure, resolve_uri, sqlite_path

    cfg = compose_config("paper", list(overrides))
    validate(cfg)
    db = sqlite_path(resolve_uri(str(cfg.tracking.uri))) if cfg.tracking.enabled else None
    if db is not None and not db.exists():  # a reader makes no empty store
        raise CalibrationError(f"{db}: no MLflow store here; run the calibration sweeps first")
    store = configure(cfg.tracking)
    if store is None:
        raise CalibrationError("tracking is off: the calibration sweeps are read from MLflow")
    return store


def find_parent(client: Any, experiment_id: str, ref: str) -> Any:
    """The sweep parent run ``ref`` names: a run id, a run name, or a sweep (``calibrate_search``:
    the newest parent launched with ``sweep=calibrate_search``)."""
    from tmaze.tracking.provenance import TAG_KIND, TAG_OVERRIDES

    if re.fullmatch(r"[0-9a-f]{32}", ref):
        run = client.get_run(ref)
        if run.data.tags.get(TAG_KIND) != "sweep":
            raise CalibrationError(f"run {ref} is not a sweep's parent run")
        return run
    parents = client.search_runs(
        [experiment_id],
        filter_string=f"tags.`{TAG_KIND}` = 'sweep'",
        order_by=["attributes.start_time DESC"],
        max_results=1000,
    )
    for run in parents:
        overrides = run.data.tags.get(TAG_OVERRIDES, "").split()
        if ref in (run.info.run_name, run.data.tags.get("mlflow.runName")) or (
            f"sweep={ref}" in overrides
        ):
            return run
    raise CalibrationError(
        f"--parent {ref}: no sweep parent run of that id, name or sweep in experiment "
        f"{experiment_id}"
    )


def sweep_stage(parent: Any) -> str | None:
    """The calibration stage a parent ran (``sweep=calibrate_<stage>``), None if another sweep."""
    from tmaze.tracking.provenance import TAG_OVERRIDES

    for override in parent.data.tags.get(TAG_OVERRIDES, "").split():
        match = re.fullmatch(r"sweep=calibrate_(\w+)", override)
        if match and match.group(1) in STAGES:
            return match.group(1)
    return None


def candidate_jobs(parent: Any) -> list[tuple[list[str], str]]:
    """``(candidate overrides, run id)`` of every completed job of a sweep (reused jobs too:
    their run is the finished one they found); a job that did not complete is named on
    stderr and left out."""
    from mlflow.tracking import MlflowClient

    from tmaze.tracking.results import sweep_jobs

    out = []
    for job in sweep_jobs(MlflowClient(), parent):
        overrides = (job.get("overrides") or job.get("started", "")).split()
        if job.get("status") != "COMPLETED" or not job.get("run_id"):
            print(
                f"left out: job {job['num']} ({' '.join(overrides)}) of sweep "
                f"{parent.info.run_id}: {job.get('status', 'never reported')}",
                file=sys.stderr,
            )
            continue
        out.append(([o for o in overrides if not _NOT_CANDIDATE.match(o)], job["run_id"]))
    return out


def check_run(run: Any, stage: str) -> int:
    """The run's seed, after checking that the run may inform a calibration: a calibration
    seed, and for :data:`VALIDATION_STAGES` validation episodes."""
    from tmaze.protocol import CALIBRATION_SEEDS

    params = run.data.params
    try:
        seed = int(params["seed"])
    except (KeyError, ValueError):
        raise CalibrationError(f"run {run.info.run_id}: no integer param seed") from None
    if seed not in CALIBRATION_SEEDS:
        raise CalibrationError(
            f"run {run.info.run_id}: seed {seed} is not a calibration seed "
            f"{tuple(CALIBRATION_SEEDS)}: the reported seeds never inform a choice"
        )
    if stage in VALIDATION_STAGES and params.get("protocol.split") != "validation":
        raise CalibrationError(
            f"run {run.info.run_id}: protocol.split is {params.get('protocol.split')!r}; the "
            f"{stage} stage chooses a training on validation episodes only"
        )
    return seed


def read_cells(client: Any, run_id: str) -> list[dict]:
    """The cells of a paper run's ``tables.json`` artifact, checked before use: JSON (never a
    pickle), at most :data:`MAX_TABLES_BYTES`, a non-empty list of cells each holding
    :data:`CELL_KEYS` with finite success fractions."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            path = Path(client.download_artifacts(run_id, "tables.json", tmp))
        except Exception as err:  # MLflow raises many types for a missing artifact
            raise CalibrationError(f"run {run_id}: no tables.json artifact ({err})") from None
        if path.stat().st_size > MAX_TABLES_BYTES:
            raise CalibrationError(f"run {run_id}: tables.json larger than {MAX_TABLES_BYTES} B")
        try:
            data = json.loads(path.read_text())
        except (UnicodeDecodeError, ValueError) as err:
            raise CalibrationError(f"run {run_id}: tables.json is not JSON ({err})") from None
    cells = data.get("cells") if isinstance(data, dict) else None
    if not isinstance(cells, list) or not cells:
        raise CalibrationError(f"run {run_id}: tables.json holds no list of cells")
    for i, cell in enumerate(cells):
        missing = [k for k in CELL_KEYS if not isinstance(cell, dict) or k not in cell]
        if missing:
            raise CalibrationError(f"run {run_id}: tables.json cell {i} lacks {missing}")
        if not all(
            isinstance(cell[k], (int, float)) and 0.0 <= cell[k] <= 1.0 for k in ("left", "right")
        ):
            raise CalibrationError(f"run {run_id}: tables.json cell {i}: success not in [0, 1]")
        if not isinstance(cell["difficulty"], dict) or not isinstance(cell["demos"], dict):
            raise CalibrationError(f"run {run_id}: tables.json cell {i}: difficulty/demos")
    return cells


def world_record(cells: list[dict], seconds: float) -> dict:
    """One paper run as :func:`aggregate` reads it: its cells, the demonstrations of each
    (env, sensors) pair, its 16 entries and how long it took [s]."""
    return {
        "cells": [{k: v for k, v in c.items() if k != "demos"} for c in cells],
        "demos": {f"{c['env']}{c['sensors']}": c["demos"] for c in cells},
        "entries": [v for c in cells for v in (c["left"], c["right"])],
        "seconds": seconds,
    }


def candidate_name(overrides: Sequence[str], common: set[str]) -> str:
    """A candidate's name: its overrides that differ between candidates, option groups of
    ``conf/calibrate/`` shortened (``+calibrate/sign=sign_40-60`` -> ``sign=sign_40-60``)."""
    own = [o.removeprefix("+calibrate/") for o in overrides if o not in common]
    return ", ".join(own) or " ".join(overrides) or "(defaults)"


def collect(client: Any, parents: Sequence[Any], stage: str) -> dict[str, dict]:
    """Every candidate of the parents' sweeps, its seeds pooled: ``{name: aggregate}`` in the
    order the candidates first ran (:func:`aggregate`; the expert stage:
    :func:`expert_rows`)."""
    grouped: dict[tuple[str, ...], tuple[list[str], list[str]]] = {}
    for parent in parents:
        for overrides, run_id in candidate_jobs(parent):
            grouped.setdefault(tuple(sorted(overrides)), (overrides, []))[1].append(run_id)
    if not grouped:
        raise CalibrationError("the sweeps hold no completed job")
    sets = [set(o) for o, _ in grouped.values()]
    common = set.intersection(*sets) if len(sets) > 1 else set()
    results: dict[str, dict] = {}
    for overrides, jobs in grouped.values():
        runs, seeds = [], []
        for run_id in jobs:
            run = client.get_run(run_id)
            seeds.append(check_run(run, stage))
            if stage == "expert":
                runs.append(run)
                continue
            seconds = ((run.info.end_time or run.info.start_time) - run.info.start_time) / 1e3
            runs.append(world_record(read_cells(client, run_id), seconds))
        order = np.argsort(seeds, kind="stable")
        runs, seeds = [runs[i] for i in order], [seeds[i] for i in order]
        results[candidate_name(overrides, common)] = (
            {"overrides": overrides, "seeds": seeds, "runs": runs}
            if stage == "expert"
            else aggregate(overrides, runs, seeds)
        )
    return results


def expert_rows(results: dict[str, dict]) -> list[dict]:
    """The ``expert`` stage's rows from its demonstrate runs: one per rule set and distance
    (the candidates that differ only in ``env=``), its path length in A and B against the
    paper's."""
    rows: dict[str, dict] = {}
    for res in results.values():
        env = next((o.split("=", 1)[1] for o in res["overrides"] if o.startswith("env=")), None)
        if env not in PAPER_EXPERT:
            raise CalibrationError(f"expert candidate {res['overrides']}: no env=A or env=B")
        rule = [o for o in res["overrides"] if not o.startswith("env=")]
        metrics = [r.data.metrics for r in res["runs"]]
        row = rows.setdefault(" ".join(rule), {"rule": rule})
        row[env] = {
            k: float(np.mean([m[k] for m in metrics]))
            for k in ("steps_mean", "steps_sd", "success_rate")
        }
    out = []
    for name, row in rows.items():
        if not all(e in row for e in PAPER_EXPERT):
            print(f"left out: expert rule {name}: not run in both A and B", file=sys.stderr)
            continue
        m = {e: row[e]["steps_mean"] for e in PAPER_EXPERT}
        s = {e: row[e]["steps_sd"] for e in PAPER_EXPERT}
        row["b_minus_a"] = m["B"] - m["A"]
        row["meets_paper"] = all(
            abs(m[e] - PAPER_EXPERT[e][0]) <= 0.03 * PAPER_EXPERT[e][0]
            and abs(s[e] - PAPER_EXPERT[e][1]) <= 0.3 * PAPER_EXPERT[e][1]
            for e in PAPER_EXPERT
        )
        out.append(row)
    return out


def markdown_expert_sweep(rows: Sequence[dict]) -> str:
    """The expert table of a ``calibrate_expert`` sweep (path length of the demonstrations
    kept: the paper's expert is judged on its successful runs)."""
    common = set.intersection(*(set(r["rule"]) for r in rows)) if rows else set()
    lines = [
        "| rule (overrides) | A steps | B steps | B − A | meets the paper |",
        "|---|---|---|---|---|",
    ]
    for r in sorted(
        rows,
        key=lambda r: sum(abs(r[e]["steps_mean"] / PAPER_EXPERT[e][0] - 1) for e in PAPER_EXPERT),
    ):
        name = ", ".join(o.removeprefix("demonstrator.") for o in r["rule"] if o not in common)
        lines.append(
            f"| {name or '(defaults)'} | {r['A']['steps_mean']:.2f} ± {r['A']['steps_sd']:.2f} | "
            f"{r['B']['steps_mean']:.2f} ± {r['B']['steps_sd']:.2f} | {r['b_minus_a']:.2f} | "
            f"{'yes' if r['meets_paper'] else 'no'} |"
        )
    return "\n".join(lines)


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


# --------------------------------------------------------------------------------------------
# geometry, and the stored calibration's markdown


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


def markdown_stage(stage: str, res: dict[str, dict]) -> str:
    """One stage's section: the worlds (search and confirm: the 12 best by :func:`rank_key`;
    sensitivity: each entry's change from the first row) or the trainings (best: the 12 best
    by :func:`best_rank_key`)."""
    if stage in ("search", "confirm"):
        res = dict(sorted(res.items(), key=lambda kv: rank_key(recheck(kv[1])))[:12])
    if stage == "best":
        res = dict(sorted(res.items(), key=lambda kv: best_rank_key(kv[1]))[:12])
    ref = next(iter(res)) if stage == "sensitivity" else None
    parts = [f"### {stage} (seeds {next(iter(res.values()))['seeds']})", ""]
    training = stage in ("best", "ablation")
    parts.append(markdown_training(res) if training else markdown_worlds(res, ref))
    return "\n".join(parts)


def markdown_report(store: dict) -> str:
    """The report of a stored calibration (``experiments/calibration.json``: one key per
    stage, the form this script wrote before its grids became sweeps)."""
    parts = []
    if "expert" in store:
        parts += ["### Expert", "", markdown_expert(store["expert"])]
    if "visibility" in store:
        parts += ["", "### Visibility from the start", "", markdown_visibility(store["visibility"])]
    for stage in ("search", "confirm", "sensitivity", "best", "ablation", "protocol"):
        if stage not in store:
            continue
        parts += ["", markdown_stage(stage, store[stage])]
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


# --------------------------------------------------------------------------------------------
# the command line


def sweep_report(client: Any, parents: Sequence[Any], stage: str) -> str:
    """The markdown section of a calibration stage's sweeps, read from MLflow; the console
    gets one line per candidate."""
    results = collect(client, parents, stage)
    if stage == "expert":
        return "### expert\n\n" + markdown_expert_sweep(expert_rows(results))
    for name, agg in results.items():
        print(line(name, agg), file=sys.stderr)
    return markdown_stage(stage, results)


def confirm_commands(results: dict[str, dict]) -> list[str]:
    """The confirmation sweeps of the search's :data:`CONFIRM_TOP` best worlds."""
    ranked = sorted(results.values(), key=rank_key)[:CONFIRM_TOP]
    return [
        f"python -m pipelines.paper -m sweep=calibrate_confirm {' '.join(a['overrides'])}"
        for a in ranked
    ]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name, text in (
        ("report", "markdown tables of calibration sweeps, scored against the paper"),
        ("confirm", "the confirmation sweeps of a search's best worlds"),
    ):
        sub = commands.add_parser(name, help=text)
        sub.add_argument(
            "--parent",
            action="append",
            required=True,
            help="sweep parent: run id, run name or sweep (calibrate_search); repeatable",
        )
        sub.add_argument("--stage", choices=sorted(STAGES), help="default: from the sweep")
        sub.add_argument("overrides", nargs="*", help="Hydra overrides choosing the store")
        if name == "report":
            sub.add_argument("--output", type=Path, help="also write the markdown here")
    vis = commands.add_parser("visibility", help=stage_visibility.__doc__.split("\n")[0])
    vis.add_argument("--quick", action="store_true", help="500 start poses, not 20 000")
    old = commands.add_parser("history", help="the tables of a stored calibration (JSON)")
    old.add_argument("path", type=Path, nargs="?", default=RESULTS)
    args = parser.parse_args(argv)
    try:
        if args.command == "visibility":
            print(markdown_visibility(stage_visibility(args.quick)))
        elif args.command == "history":
            print(markdown_report(json.loads(args.path.read_text())))
        else:
            run_sweep_command(args)
    except CalibrationError as err:
        print(f"calibration error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def run_sweep_command(args: argparse.Namespace) -> None:
    """``report`` and ``confirm``: read the parents' sweeps and print (and write) the result."""
    from mlflow.tracking import MlflowClient

    from tmaze.errors import ConfigError
    from tmaze.tracking.store import StoreError

    try:
        store = open_store(args.overrides)
    except (ConfigError, StoreError) as err:
        raise CalibrationError(str(err)) from None
    client = MlflowClient()
    parents = [find_parent(client, store.experiment_id, ref) for ref in args.parent]
    stages = {args.stage or sweep_stage(p) for p in parents}
    pooled = stages == {"search", "confirm"}  # a search and its confirmations, seeds pooled
    if not pooled and (None in stages or len(stages) != 1):
        raise CalibrationError(
            f"--parent {' '.join(args.parent)}: not the sweeps of one calibration stage "
            f"(sweep=calibrate_<stage>); name it with --stage {{{','.join(sorted(STAGES))}}}"
        )
    stage = "confirm" if pooled else stages.pop()
    if args.command == "confirm":
        if stage not in ("search", "confirm"):
            raise CalibrationError(f"confirm reads a search sweep, not a {stage} sweep")
        print("\n".join(confirm_commands(collect(client, parents, stage))))
        return
    text = pooled_report(client, parents) if pooled else sweep_report(client, parents, stage)
    print(text)
    if args.output is not None:
        args.output.write_text(text + "\n")


def pooled_report(client: Any, parents: Sequence[Any]) -> str:
    """A search and its confirmation sweeps: the confirmed worlds, each on all its seeds,
    ranked by :func:`rank_key` (the first row is the calibration's choice)."""
    confirmed = {
        tuple(sorted(overrides))
        for p in parents
        if sweep_stage(p) == "confirm"
        for overrides, _ in candidate_jobs(p)
    }
    results = collect(client, parents, "confirm")
    ranked = sorted(
        ((n, a) for n, a in results.items() if tuple(sorted(a["overrides"])) in confirmed),
        key=lambda kv: rank_key(kv[1]),
    )
    title = "### search + confirm, pooled (the first row is the choice)"
    seeds = [f"* {n}: seeds {a['seeds']}" for n, a in ranked]
    return "\n".join([title, "", markdown_worlds(dict(ranked)), "", *seeds])


if __name__ == "__main__":
    main()
