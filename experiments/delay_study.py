"""The delay study (issue 21 item 4; docs/delay.md): success against the cue-to-turn gap on
corridors of 1x to 10x env A, for the paper's ESN, the best fixed leak, ``adaptive_esn`` and
``IPReservoir``, each row's hyperparameters chosen per corridor on validation episodes.

The runs are Hydra sweeps of the ``paper`` stage tracked in MLflow (``conf/sweep/
delay_study*.yaml``; one job = one corridor x one candidate, its two cells the 1 % and 5 %
test noises of the 7-sensor robot)::

    python -m pipelines.paper -m sweep=delay_study_leak        # validation, calibration seed
    python -m pipelines.paper -m sweep=delay_study_adaptive
    python -m pipelines.paper -m sweep=delay_study_ip
    python -m experiments.delay_study choose --parent delay_study_leak ...   # test commands
    python -m pipelines.paper -m sweep=delay_study_esn protocol.split=test seed=0 ...
    (the printed test commands)
    python -m experiments.delay_study report --parent delay_study_esn --parent ...

What stays here reads them back from MLflow: ``choose`` picks each row's candidate per
corridor on the validation episodes (``protocol.split=validation``, a seed of
:data:`tmaze.protocol.CALIBRATION_SEEDS`) and prints the commands that rerun the choices on
test episodes (the full protocol, a reported seed); ``report`` reads the test runs of those
choices and writes the table, the figure (``docs/figures/delay_study.png``), the JSON record
(``experiments/delay_study.json``) and logs them on an MLflow run of their own. A test score
never informs a choice: :func:`choose` is given validation jobs only.

``--parent`` is a sweep parent's run id or run name, or a sweep's name (``delay_study_leak``:
every parent launched with ``sweep=delay_study_leak``, validation and test alike -- each
run's own ``protocol.split`` and seed say which it is). Trailing Hydra overrides choose the
store (``tracking=server``, ``tracking.uri=...``).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from experiments.calibrate import CalibrationError, candidate_jobs, open_store, read_cells

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: What ``report`` writes besides its MLflow run.
RECORD = HERE / "delay_study.json"
FIGURE = REPO / "docs" / "figures" / "delay_study.png"


@dataclass(frozen=True)
class Row:
    """A row of the study: a shipped model and the hyperparameters its sweep chooses."""

    name: str  # short name (the sweep is ``delay_study_<name>``)
    label: str  # as the table and the figure show it
    model: str  # ``model.name`` of its runs
    keys: tuple[str, ...]  # the config keys a candidate differs in (run params)
    colour: str


ROWS = (
    Row("esn", "paper's ESN (lr 1.0)", "esn", (), "tab:gray"),
    Row("leak", "best fixed leak", "leaky_esn", ("model.nodes.reservoir.lr",), "tab:blue"),
    Row(
        "adaptive",
        "adaptive_esn",
        "adaptive_esn",
        ("model.nodes.reservoir.lr_min", "model.nodes.reservoir.sensitivity"),
        "tab:red",
    ),
    Row("ip", "IPReservoir", "ip_esn", ("model.nodes.reservoir.lr",), "tab:green"),
)
ROW_OF_MODEL = {r.model: r for r in ROWS}
#: The 7-sensor robot's test noises, one cell each per job.
NOISES = (0.01, 0.05)
SENSORS = 7
#: The reported test protocol: a test run with fewer episodes is not the study's.
FULL_PROTOCOL = {"protocol.reservoirs": "10", "protocol.runs_per_reservoir": "30"}
#: Issue 21's targets for adaptive_esn (7 sensors, 1 % noise, mean of L/R): corridor -> bar.
TARGETS = {5.0: 0.90, 10.0: 0.80}
#: ... and above the best fixed leak by more than the 95 % intervals from this corridor on.
TARGET_ABOVE_FROM = 3.0


class DelayStudyError(CalibrationError):
    """A sweep or run the study cannot use (one line, naming it and what is wrong)."""


@dataclass
class Job:
    """One completed job: a row's candidate on one corridor, its cells by test noise."""

    row: str
    scale: float  # [1] env.corridor_scale
    candidate: tuple[tuple[str, str], ...]  # (key, value) of the row's keys, as logged
    split: str  # validation | test
    seed: int
    run_id: str
    start_time: int  # [ms] the run's, newest wins among duplicates
    cells: dict[float, dict] = field(default_factory=dict)  # noise -> tables.json cell
    params: dict[str, str] = field(default_factory=dict)


# --------------------------------------------------------------------------------------------
# statistics (pure)


def success_interval(cell: Mapping[str, Any]) -> tuple[float, float, float]:
    """A cell's success as the study reports it: the mean of the left and right rates with the
    95 % Wilson interval of the pooled runs (:func:`tmaze.report.wilson_interval`).

    The protocol balances the goal sides (``n_left == n_right``), so the mean of L/R is the
    pooled rate and its interval is the pooled runs'. An unbalanced cell is refused rather
    than given an interval of another quantity.

    Parameters
    ----------
    cell : mapping
        A ``tables.json`` cell: ``left``, ``right`` (fractions), ``n_left``, ``n_right``.

    Returns
    -------
    (mean, low, high) : tuple of float, fractions in [0, 1]

    Raises
    ------
    DelayStudyError
        For an unbalanced or empty cell.
    """
    from tmaze.report import wilson_interval

    n_left, n_right = int(cell["n_left"]), int(cell["n_right"])
    if n_left != n_right or n_left == 0:
        raise DelayStudyError(
            f"cell {cell.get('env')}/{cell.get('noise')}: {n_left} left and {n_right} right "
            "runs; the study reports balanced cells only"
        )
    k = round(float(cell["left"]) * n_left) + round(float(cell["right"]) * n_right)
    low, high = wilson_interval(k, n_left + n_right)
    return (float(cell["left"]) + float(cell["right"])) / 2, low, high


def validation_score(job: Job) -> float:
    """A candidate's score on one job: the mean over the test noises of the mean of L/R."""
    return sum(success_interval(job.cells[n])[0] for n in NOISES) / len(NOISES)


def choose(jobs: Iterable[Job]) -> dict[tuple[str, float], dict]:
    """Each row's candidate per corridor, chosen on validation episodes only.

    Parameters
    ----------
    jobs : iterable of Job
        Validation jobs (``split == "validation"``, a calibration seed); their seeds are
        pooled by candidate. A row without keys (the paper's ESN) has one candidate and needs
        no validation: it is chosen whether or not jobs of it are given.

    Returns
    -------
    dict
        ``(row, scale) -> {"candidate", "score", "scores"}``: the candidate with the highest
        mean score (:func:`validation_score`; ties: the first in sorted order), that score,
        and every candidate's (``{candidate text: score}``).

    Raises
    ------
    DelayStudyError
        For a test job or a job on a seed outside :data:`tmaze.protocol.CALIBRATION_SEEDS`:
        a test score never informs a choice, whoever passes it.
    """
    from tmaze.protocol import CALIBRATION_SEEDS

    pooled: dict[tuple[str, float], dict[tuple, list[float]]] = {}
    for job in jobs:
        if job.split != "validation" or job.seed not in CALIBRATION_SEEDS:
            raise DelayStudyError(
                f"run {job.run_id}: protocol.split {job.split!r}, seed {job.seed}: a choice is "
                f"made on validation episodes of a calibration seed {tuple(CALIBRATION_SEEDS)}"
            )
        key = (job.row, job.scale)
        pooled.setdefault(key, {}).setdefault(job.candidate, []).append(validation_score(job))
    chosen: dict[tuple[str, float], dict] = {}
    for key, by_candidate in pooled.items():
        means = {c: sum(v) / len(v) for c, v in by_candidate.items()}
        best = max(sorted(means), key=lambda c: means[c])  # max keeps the first of equals
        chosen[key] = {
            "candidate": best,
            "score": means[best],
            "scores": {candidate_text(c): means[c] for c in sorted(means)},
        }
    return chosen


def candidate_text(candidate: Sequence[tuple[str, str]]) -> str:
    """``lr=0.1, sensitivity=4.0``: a candidate's values under their last key component."""
    return ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in candidate) or "(as shipped)"


def report_entry(job: Job, noise: float) -> dict:
    """One row x corridor x noise entry of the table from its test job's cell: success (mean
    of L/R, 95 % interval), the measured cue-to-turn gap, collisions before the goal, and how
    the cue was seen (:func:`tmaze.difficulty.difficulty_stats`' keys)."""
    cell = job.cells[noise]
    mean, low, high = success_interval(cell)
    d = cell.get("difficulty", {})
    demos = cell.get("demos", {})

    def num(mapping: Mapping[str, Any], key: str) -> float:
        value = mapping.get(key)
        return float(value) if isinstance(value, (int, float)) else float("nan")

    return {
        "row": job.row,
        "scale": job.scale,
        "noise": noise,
        "candidate": candidate_text(job.candidate),
        "success": mean,
        "ci_low": low,
        "ci_high": high,
        "left": float(cell["left"]),
        "right": float(cell["right"]),
        "runs": int(cell["n_left"]) + int(cell["n_right"]),
        "neither": float(cell["neither"]),
        "gap_mean": num(d, "gap_mean"),  # [steps] turn start - last sight, successful runs
        "gap_sd": num(d, "gap_sd"),
        "demo_gap_mean": num(demos, "difficulty.gap_mean"),  # [steps] the expert's
        "cue_last_mean": num(d, "cue_last_mean"),
        "turn_start_mean": num(d, "turn_start_mean"),
        "path_steps_mean": num(d, "path_steps_mean"),
        "collision_before_goal_rate": num(d, "collision_before_goal_rate"),
        "goal_arm_left_rate": num(d, "goal_arm_left_rate"),
        "cue_warmup_rate": num(d, "cue_warmup_rate"),
        "n_cue_driving": num(d, "n_cue_driving"),
        "success_cue_driving": num(d, "success_cue_driving"),
        "n_cue_never": num(d, "n_cue_never"),
        "horizon": int(job.params.get("env.horizon", 0) or 0),
        "run_id": job.run_id,
    }


def report_entries(test_jobs: Iterable[Job], chosen: Mapping[tuple[str, float], dict]) -> tuple:
    """The table's entries: for each chosen (row, corridor), its test job (the newest of equal
    ones) at each noise; and the chosen (row, corridor) pairs that have no test job yet.

    Returns
    -------
    (entries, missing) : (list of dict, list of (row, scale, candidate text))
    """
    newest: dict[tuple, Job] = {}
    for job in test_jobs:
        key = (job.row, job.scale, job.candidate)
        if key not in newest or job.start_time > newest[key].start_time:
            newest[key] = job
    entries, missing = [], []
    for (row, scale), choice in sorted(chosen.items(), key=lambda kv: _row_order(*kv[0])):
        job = newest.get((row, scale, choice["candidate"]))
        if job is None:
            missing.append((row, scale, candidate_text(choice["candidate"])))
            continue
        for noise in NOISES:
            entry = report_entry(job, noise)
            entry["validation_score"] = choice["score"]
            entry["validation_scores"] = choice["scores"]
            entries.append(entry)
    return entries, missing


def _row_order(row: str, scale: float) -> tuple[int, float]:
    return ([r.name for r in ROWS].index(row), scale)


def check_targets(entries: Sequence[Mapping[str, Any]]) -> list[dict]:
    """Issue 21's targets against the entries (7 sensors, 1 % noise): adaptive_esn's success
    at each corridor of :data:`TARGETS`, and its 95 % interval above the best fixed leak's
    (no overlap) at every corridor >= :data:`TARGET_ABOVE_FROM` that both rows ran."""
    at = {(e["row"], e["scale"]): e for e in entries if e["noise"] == NOISES[0]}
    out = []
    for scale, bar in TARGETS.items():
        e = at.get(("adaptive", scale))
        out.append(
            {
                "target": f"adaptive_esn at {scale:g}x >= {bar:.2f}",
                "value": None if e is None else e["success"],
                "interval": None if e is None else [e["ci_low"], e["ci_high"]],
                "holds": None if e is None else bool(e["success"] >= bar),
            }
        )
    scales = sorted(s for r, s in at if r == "adaptive" and s >= TARGET_ABOVE_FROM)
    for scale in scales:
        a, leak = at[("adaptive", scale)], at.get(("leak", scale))
        out.append(
            {
                "target": f"adaptive_esn above the best fixed leak at {scale:g}x beyond the "
                "95 % intervals",
                "value": None if leak is None else a["success"] - leak["success"],
                "interval": None if leak is None else [leak["ci_high"], a["ci_low"]],
                "holds": None if leak is None else bool(a["ci_low"] > leak["ci_high"]),
            }
        )
    return out


# --------------------------------------------------------------------------------------------
# tables and the figure


def _pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.2f}"


def _steps(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.1f}"


def markdown_table(entries: Sequence[Mapping[str, Any]]) -> str:
    """The study's table: one line per row x corridor x noise."""
    lines = [
        "| row | corridor × A | horizon | noise | chosen (validation score) | success, mean of "
        "L/R [95 % interval] | L / R | cue-to-turn gap [steps] | expert's gap | collided "
        "before the goal | seen only while driving: success (runs) | sign in view in warm-up |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    label = {r.name: r.label for r in ROWS}
    for e in entries:
        n_drive = e["n_cue_driving"]
        drive = (
            f"{_pct(e['success_cue_driving'])} ({int(n_drive)})" if math.isfinite(n_drive) else "–"
        )
        lines.append(
            f"| {label[e['row']]} | {e['scale']:g} | {e['horizon']} | {e['noise']:.0%} | "
            f"{e['candidate']} ({_pct(e['validation_score'])}) | "
            f"**{_pct(e['success'])}** [{_pct(e['ci_low'])}, {_pct(e['ci_high'])}] | "
            f"{_pct(e['left'])} / {_pct(e['right'])} | {_steps(e['gap_mean'])} ± "
            f"{_steps(e['gap_sd'])} | {_steps(e['demo_gap_mean'])} | "
            f"{e['collision_before_goal_rate']:.0%} | {drive} | {e['cue_warmup_rate']:.0%} |"
        )
    return "\n".join(lines)


def markdown_choices(chosen: Mapping[tuple[str, float], dict]) -> str:
    """Every candidate's validation score per row and corridor, the chosen one in bold."""
    lines = [
        "| row | corridor × A | candidates: validation score (chosen in bold) |",
        "|---|---|---|",
    ]
    label = {r.name: r.label for r in ROWS}
    for (row, scale), c in sorted(chosen.items(), key=lambda kv: _row_order(*kv[0])):
        best = candidate_text(c["candidate"])
        text = ", ".join(
            f"**{n}: {s:.3f}**" if n == best else f"{n}: {s:.3f}" for n, s in c["scores"].items()
        )
        lines.append(f"| {label[row]} | {scale:g} | {text} |")
    return "\n".join(lines)


def markdown_targets(targets: Sequence[Mapping[str, Any]]) -> str:
    lines = ["| target (7 sensors, 1 %) | measured | holds |", "|---|---|---|"]
    for t in targets:
        v, iv = t["value"], t["interval"]
        if v is None:
            lines.append(f"| {t['target']} | not run | – |")
            continue
        shown = f"{v:+.2f}" if "above" in t["target"] else f"{v:.2f}"
        lines.append(
            f"| {t['target']} | {shown} [{iv[0]:.2f}, {iv[1]:.2f}] | "
            f"{'yes' if t['holds'] else 'no'} |"
        )
    return "\n".join(lines)


def plot_study(entries: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Success (mean of L/R, 95 % interval as error bars) against the measured cue-to-turn
    gap [steps], one line per row, a panel per test noise; each point is labelled with its
    corridor (x env A)."""
    from tmaze.report import _figure, _save

    fig = _figure(10.0, 4.2, left=0.07, right=0.99, bottom=0.13, top=0.9, wspace=0.12)
    axes = fig.subplots(1, len(NOISES), sharey=True)
    for ax, noise in zip(axes, NOISES, strict=True):
        for row in ROWS:
            mine = sorted(
                (e for e in entries if e["row"] == row.name and e["noise"] == noise),
                key=lambda e: e["scale"],
            )
            mine = [e for e in mine if math.isfinite(e["gap_mean"])]
            if not mine:
                continue
            x = [e["gap_mean"] for e in mine]
            y = [e["success"] for e in mine]
            # clipped at 0: a rate of 1.0 and its interval's 1.0 differ by a rounding error
            err = [
                [max(0.0, e["success"] - e["ci_low"]) for e in mine],
                [max(0.0, e["ci_high"] - e["success"]) for e in mine],
            ]
            ax.errorbar(
                x, y, yerr=err, color=row.colour, marker="o", ms=4, capsize=3, label=row.label
            )
            for e in mine:
                ax.annotate(
                    f"{e['scale']:g}×",
                    (e["gap_mean"], e["success"]),
                    textcoords="offset points",
                    xytext=(3, 4),
                    fontsize=7,
                    color=row.colour,
                )
        ax.axhline(0.5, color="k", lw=0.6, ls=":")
        ax.set_title(f"7 sensors, {noise:.0%} test sensor noise", fontsize=10)
        ax.set_xlabel("measured cue-to-turn gap [steps] (successful runs)")
        ax.set_ylim(0.3, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success, mean of L/R (95 % interval)")
    axes[0].legend(loc="lower left", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# reading the sweeps back from MLflow


def find_parents(client: Any, experiment_id: str, ref: str) -> list[Any]:
    """The sweep parent runs ``ref`` names: a run id, a run name, or a sweep's name (every
    parent launched with ``sweep=<ref>``, newest first).

    Raises
    ------
    DelayStudyError
        One line, when nothing matches.
    """
    from tmaze.tracking.provenance import TAG_KIND, TAG_OVERRIDES

    if re.fullmatch(r"[0-9a-f]{32}", ref):
        try:
            run = client.get_run(ref)
        except Exception:  # MLflow raises its own types for an unknown id
            raise DelayStudyError(f"--parent {ref}: no run of that id") from None
        if run.data.tags.get(TAG_KIND) != "sweep":
            raise DelayStudyError(f"--parent {ref}: run {ref} is not a sweep's parent run")
        return [run]
    parents = client.search_runs(
        [experiment_id],
        filter_string=f"tags.`{TAG_KIND}` = 'sweep'",
        order_by=["attributes.start_time DESC"],
        max_results=5000,
    )
    found = [
        run
        for run in parents
        if ref == run.info.run_name
        or f"sweep={ref}" in run.data.tags.get(TAG_OVERRIDES, "").split()
    ]
    if not found:
        raise DelayStudyError(
            f"--parent {ref}: no sweep parent run of that id, name or sweep in experiment "
            f"{experiment_id}"
        )
    return found


def read_job(client: Any, run_id: str) -> Job | None:
    """A completed job's :class:`Job`, or None (named on stderr) for a run that is not one of
    the study's (another model, env or robot)."""
    run = client.get_run(run_id)
    params = dict(run.data.params)
    row = ROW_OF_MODEL.get(params.get("model.name", ""))
    if row is None or params.get("env.name") not in (None, "long"):
        print(f"left out: run {run_id}: not a delay study run", file=sys.stderr)
        return None
    try:
        scale, seed = float(params["env.corridor_scale"]), int(params["seed"])
        split = params["protocol.split"]
        candidate = tuple((k, params[k]) for k in row.keys)
    except (KeyError, ValueError) as err:
        raise DelayStudyError(f"run {run_id}: no usable param {err}") from None
    cells = {}
    for cell in read_cells(client, run_id):
        if cell["env"] == "long" and int(cell["sensors"]) == SENSORS:
            cells[round(float(cell["noise"]), 4)] = cell
    if set(NOISES) - set(cells):
        raise DelayStudyError(f"run {run_id}: tables.json lacks the 7-sensor cells {NOISES}")
    return Job(row.name, scale, candidate, split, seed, run_id, run.info.start_time, cells, params)


def read_jobs(client: Any, parents: Sequence[Any]) -> list[Job]:
    """Every completed job of the parents (each run read once)."""
    seen, jobs = set(), []
    for parent in parents:
        for _, run_id in candidate_jobs(parent):
            if run_id in seen:
                continue
            seen.add(run_id)
            job = read_job(client, run_id)
            if job is not None:
                jobs.append(job)
    if not jobs:
        raise DelayStudyError("the sweeps hold no completed delay study job")
    return jobs


def split_jobs(jobs: Sequence[Job]) -> tuple[list[Job], list[Job]]:
    """(validation jobs, test jobs); a test job that is not the full protocol on a reported
    seed is left out, named on stderr (it is no entry of the study's table)."""
    from tmaze.protocol import REPORTED_SEEDS

    validation = [j for j in jobs if j.split == "validation"]
    test = []
    for j in jobs:
        if j.split != "test":
            continue
        protocol = {k: j.params.get(k) for k in FULL_PROTOCOL}
        if j.seed not in REPORTED_SEEDS or protocol != FULL_PROTOCOL:
            print(
                f"left out: test run {j.run_id}: seed {j.seed}, {protocol} (the study's test "
                f"runs are the full protocol on a reported seed {REPORTED_SEEDS})",
                file=sys.stderr,
            )
            continue
        test.append(j)
    return validation, test


def with_fixed_rows(chosen: dict, jobs: Sequence[Job]) -> dict:
    """``chosen`` plus, for each row without keys, its one candidate on every corridor a job
    of it ran (it needs no validation)."""
    out = dict(chosen)
    for row in ROWS:
        if row.keys:
            continue
        for scale in sorted({j.scale for j in jobs if j.row == row.name}):
            out.setdefault(
                (row.name, scale), {"candidate": (), "score": float("nan"), "scores": {}}
            )
    return out


def incomplete(chosen: Mapping[tuple[str, float], dict]) -> list[str]:
    """A line for each (row, corridor) chosen among fewer candidates than the row's largest
    set on any corridor (a validation sweep still running, or a failed job)."""
    most: dict[str, int] = {}
    for (row, _), c in chosen.items():
        most[row] = max(most.get(row, 0), len(c["scores"]))
    return [
        f"incomplete: {row} at {scale:g}x chosen among {len(c['scores'])} of {most[row]} candidates"
        for (row, scale), c in sorted(chosen.items(), key=lambda kv: _row_order(*kv[0]))
        if len(c["scores"]) < most[row]
    ]


def rerun_commands(chosen: Mapping[tuple[str, float], dict]) -> list[str]:
    """The commands that run each row's choices on test episodes: one multirun per row and
    candidate, over the corridors that chose it."""
    grouped: dict[tuple[str, tuple], list[float]] = {}
    for (row, scale), c in sorted(chosen.items(), key=lambda kv: _row_order(*kv[0])):
        grouped.setdefault((row, c["candidate"]), []).append(scale)
    out = []
    for (row, candidate), scales in grouped.items():
        values = " ".join(f"{k}={v}" for k, v in candidate)
        out.append(
            f"python -m pipelines.paper -m sweep=delay_study_{row} protocol.split=test seed=0 "
            "protocol.reservoirs=10 protocol.runs_per_reservoir=30 "
            f"env.corridor_scale={','.join(f'{s:g}' for s in scales)} {values}".rstrip()
        )
    return out


def log_report(
    store: Any,
    files: Sequence[Path],
    entries: Sequence[Mapping[str, Any]],
    targets: Sequence[Mapping[str, Any]],
) -> str:
    """An MLflow run (``tmaze.kind=report``) holding the table, figure and record, each entry's
    success, interval and gap as metrics (``adaptive.5x.1pct.success``, ...), and whether each
    target holds (``target_<i>_holds``); returns its id."""
    from mlflow.tracking import MlflowClient

    from tmaze.tracking.provenance import TAG_KIND

    client = MlflowClient()
    run = client.create_run(store.experiment_id, run_name="delay_study", tags={TAG_KIND: "report"})
    for e in entries:
        prefix = f"{e['row']}.{e['scale']:g}x.{e['noise'] * 100:g}pct"
        for key in ("success", "ci_low", "ci_high", "gap_mean"):
            if math.isfinite(e[key]):
                client.log_metric(run.info.run_id, f"{prefix}.{key}", float(e[key]))
    for i, t in enumerate(targets):
        if t["value"] is not None:
            client.log_metric(run.info.run_id, f"target_{i}_holds", float(t["holds"]))
    for path in files:
        client.log_artifact(run.info.run_id, str(path))
    client.set_terminated(run.info.run_id)
    return run.info.run_id


# --------------------------------------------------------------------------------------------
# entry point


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name, text in (
        ("choose", "each row's choice per corridor on validation, and the test commands"),
        ("report", "table, figure and record of the chosen configs' test runs"),
    ):
        sub = commands.add_parser(name, help=text)
        sub.add_argument(
            "--parent",
            action="append",
            required=True,
            help="sweep parent: run id, run name or sweep (delay_study_leak); repeatable",
        )
        sub.add_argument("overrides", nargs="*", help="Hydra overrides choosing the store")
        if name == "report":
            sub.add_argument("--record", type=Path, default=RECORD, help="JSON record")
            sub.add_argument("--figure", type=Path, default=FIGURE, help="the figure (PNG)")
            sub.add_argument("--no-log", action="store_true", help="no MLflow report run")
    args = parser.parse_args(argv)
    try:
        run_command(args)
    except CalibrationError as err:
        print(f"delay study error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def run_command(args: argparse.Namespace) -> None:
    """``choose`` and ``report``: read the parents' jobs and print (and write) the result."""
    from mlflow.tracking import MlflowClient

    from tmaze.errors import ConfigError
    from tmaze.tracking.store import StoreError

    try:
        store = open_store(args.overrides)
    except (ConfigError, StoreError) as err:
        raise DelayStudyError(str(err)) from None
    client = MlflowClient()
    parents = [p for ref in args.parent for p in find_parents(client, store.experiment_id, ref)]
    jobs = read_jobs(client, list({p.info.run_id: p for p in parents}.values()))
    validation, test = split_jobs(jobs)
    chosen = with_fixed_rows(choose(validation), jobs)
    for line in incomplete(chosen):
        print(line, file=sys.stderr)
    if args.command == "choose":
        print(markdown_choices({k: v for k, v in chosen.items() if v["scores"]}))
        print()
        print("\n".join(rerun_commands(chosen)))
        return
    entries, missing = report_entries(test, chosen)
    for row, scale, candidate in missing:
        print(f"not run on test episodes: {row} at {scale:g}x ({candidate})", file=sys.stderr)
    if not entries:
        raise DelayStudyError("no chosen config has a test run yet (see: choose)")
    targets = check_targets(entries)
    text = "\n\n".join(
        [
            "### Delay study: test episodes (seed 0, 10 reservoirs x 30 runs per cell)",
            markdown_table(entries),
            "### Targets",
            markdown_targets(targets),
            "### Validation scores (calibration seed; mean over 1 % and 5 % of the mean of L/R)",
            markdown_choices({k: v for k, v in chosen.items() if v["scores"]}),
        ]
    )
    print(text)
    record = {
        "parents": sorted({p.info.run_id for p in parents}),
        "entries": entries,
        "targets": targets,
        "missing": [list(m) for m in missing],
        "choices": [
            {"row": r, "scale": s, "candidate": candidate_text(c["candidate"])}
            | {"score": c["score"], "scores": c["scores"]}
            for (r, s), c in sorted(chosen.items(), key=lambda kv: _row_order(*kv[0]))
        ],
    }
    args.record.write_text(json.dumps(finite(record), indent=1, allow_nan=False) + "\n")
    plot_study(entries, args.figure)
    if not args.no_log:
        with tempfile.TemporaryDirectory() as tmp:
            table = Path(tmp) / "delay_study.md"
            table.write_text(text + "\n")
            run_id = log_report(store, [table, args.figure, args.record], entries, targets)
        print(f"\nMLflow run: {run_id} ({store.run_url(run_id)})")


def finite(value: Any) -> Any:
    """``value`` as strict JSON data: NaN and infinities become None, tuples lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


if __name__ == "__main__":
    main()
