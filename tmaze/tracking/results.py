"""A sweep's results: one row per job, the files beside ``multirun.yaml``, the best jobs on
the console, figures of success against the swept keys, and the saved view's charts.

Written by :class:`~tmaze.tracking.MLflowSweepCallback` when a multirun ends (a grid of the
basic sweeper and an Optuna search alike). A row's ``success`` is the stage's objective
(``success_mean`` for the paper stage, recorded in each job's ``mlflow_run.json``) and its
interval the run's ``<objective>_ci_low`` / ``_ci_high`` metrics (95 % Wilson,
:func:`tmaze.report.wilson_interval`); a stage without them leaves the interval empty.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tmaze.tracking.names import parse_override, short_keys

SUMMARY_CSV = "sweep_summary.csv"
SUMMARY_MD = "sweep_summary.md"
SUCCESS_PNG = "sweep_success.png"
HEATMAP_PNG = "sweep_heatmap.png"
TOP_JOBS = 5
"""Best jobs printed when a sweep ends."""
HEATMAP_MAX_VALUES = 12
"""A heat map needs each of its two keys to take at most this many values (a grid)."""
MAX_PANELS = 9
"""Swept keys drawn against success at most (one small panel each)."""
STATUS_OF_JOB = {"COMPLETED": "FINISHED", "FAILED": "FAILED", "PRUNED": "PRUNED"}
"""A row's status from the Hydra job's when its MLflow run cannot say (no run)."""
FIXED = ("job", "trial", "success", "ci_low", "ci_high", "status", "reused", "run_id")
"""The row fields that are not swept keys; ``objective`` names the success metric."""
JOB_FIELDS = ("overrides", "job_status", "error")
"""What the parent's ``job.<n>.*`` tags said of a job, kept in its row (the tags are
removed once the summary holds them): all its overrides, Hydra's status (COMPLETED,
FAILED, PRUNED; empty: it never reported) and the error it raised."""
SUMMARY_JSON = "sweep_summary.json"


def _number(text: Any) -> float | None:
    """``text`` as a finite float, or None."""
    if isinstance(text, bool):
        return None
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def job_rows(
    client: Any, jobs: Sequence[Mapping[str, str]], swept: Sequence[str]
) -> list[dict[str, Any]]:
    """One row per job of a sweep, read from the parent's ``job.<n>.*`` tags and each job's run.

    Parameters
    ----------
    client : mlflow.tracking.MlflowClient
    jobs : sequence of mapping
        :func:`~tmaze.tracking.sweep.jobs_from_tags` of the parent run.
    swept : sequence of str
        The swept keys (columns, in this order); empty: every key whose value differs
        between jobs.

    Returns
    -------
    list of dict
        ``job``, ``trial`` (an Optuna search's trial number, else ""), the swept keys' values
        (text as overridden), ``objective`` (the success metric's name), ``success``,
        ``ci_low``, ``ci_high`` (float or None), ``status`` (the run's: FINISHED, FAILED,
        KILLED; PRUNED for a pruned trial), ``reused``, ``run_id``, and ``metrics`` (every
        metric of the run).
    """
    values = []
    for job in jobs:
        overrides = (job.get("overrides") or job.get("started", "")).split()
        values.append(dict(p for p in map(parse_override, overrides) if p is not None))
    if not swept:
        keys = list(dict.fromkeys(k for v in values for k in v))
        swept = [k for k in keys if len({v.get(k) for v in values}) > 1]
    rows = []
    for job, given in zip(jobs, values, strict=True):
        run_id = job.get("run_id", "")
        run = None
        if run_id:
            with contextlib.suppress(Exception):
                run = client.get_run(run_id)
        metrics = dict(run.data.metrics) if run is not None else {}
        objective = job.get("objective_metric", "")
        success = metrics.get(objective) if objective else None
        if success is None:
            success = _number(job.get("return_value"))
        status = STATUS_OF_JOB.get(job.get("status", ""), "KILLED")
        if run is not None and status != "PRUNED":
            status = run.info.status
        row: dict[str, Any] = {"job": int(job["num"])}
        row["trial"] = run.data.tags.get("tmaze.trial", "") if run is not None else ""
        row.update({k: given.get(k, "") for k in swept})
        row.update(
            objective=objective or "return value",
            success=success,
            ci_low=metrics.get(f"{objective}_ci_low") if objective else None,
            ci_high=metrics.get(f"{objective}_ci_high") if objective else None,
            status=status,
            reused=job.get("reused", "false") == "true",
            run_id=run_id,
            overrides=job.get("overrides") or job.get("started", ""),
            job_status=job.get("status", ""),
            error=job.get("error", ""),
            metrics=metrics,
        )
        rows.append(row)
    return rows


def sweep_jobs(client: Any, parent: Any) -> list[dict[str, str]]:
    """The jobs of a sweep parent run, as :func:`~tmaze.tracking.sweep.jobs_from_tags`
    gives them: from its ``job.<n>.*`` tags while it runs (or when it could not write its
    summary), else from its ``sweep_summary.json``.

    Parameters
    ----------
    client : mlflow.tracking.MlflowClient
    parent : mlflow.entities.Run

    Returns
    -------
    list of dict
        ``num``, ``overrides``, ``status`` (Hydra's), ``run_id``, ``reused`` (``true`` /
        ``false``) and ``error`` of each job, by job number.
    """
    from tmaze.tracking.sweep import jobs_from_tags

    jobs = jobs_from_tags(parent.data.tags)
    if jobs:
        return jobs
    with contextlib.suppress(Exception):  # no summary: a sweep that recorded no job
        table = client.load_table(parent.info.experiment_id, SUMMARY_JSON, [parent.info.run_id])
        return [
            {
                "num": str(int(r["job"])),
                "overrides": str(r.get("overrides") or ""),
                "status": str(r.get("job_status") or ""),
                "run_id": str(r.get("run_id") or ""),
                "reused": "true" if bool(r.get("reused")) else "false",
                "error": str(r.get("error") or ""),
            }
            for r in table.to_dict("records")
        ]
    return []


def swept_keys(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The swept-key columns of :func:`job_rows`."""
    fixed = (*FIXED, *JOB_FIELDS, "objective", "metrics")
    return [k for k in rows[0] if k not in fixed] if rows else []


def _shown(value: Any, digits: int = 4) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def _table(rows: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Header and text cells of the summary table for reading (short keys, 4 digits)."""
    keys = swept_keys(rows)
    names = short_keys(keys)
    objective = rows[0]["objective"] if rows else "success"
    trial = any(r["trial"] != "" for r in rows)
    header = [
        "job",
        *(["trial"] if trial else []),
        *(names[k] for k in keys),
        objective,
        "ci_low",
        "ci_high",
        "status",
        "run_id",
    ]
    cells = [
        [
            str(r["job"]),
            *([str(r["trial"])] if trial else []),
            *(str(r[k]) for k in keys),
            *(_shown(r[k]) for k in ("success", "ci_low", "ci_high")),
            r["status"] + (" (reused)" if r["reused"] else ""),
            r["run_id"],
        ]
        for r in rows
    ]
    return header, cells


def write_summary(rows: Sequence[Mapping[str, Any]], folder: Path) -> list[Path]:
    """``sweep_summary.csv`` (full keys, exact values) and ``sweep_summary.md`` (short keys)
    in ``folder``; returns the paths written ([] without rows)."""
    if not rows:
        return []
    csv_path, md_path = folder / SUMMARY_CSV, folder / SUMMARY_MD
    keys = swept_keys(rows)
    columns = ["job", "trial", *keys, "objective", "success", "ci_low", "ci_high", "status"]
    columns += ["reused", "run_id", *(c for c in JOB_FIELDS if c in rows[0])]
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)  # exact values: repr of floats, full keys and run ids
        for row in rows:
            writer.writerow(["" if row[c] is None else row[c] for c in columns])
    md_path.write_text(markdown_table(*_table(rows)))
    return [csv_path, md_path]


def markdown_table(header: Sequence[str], cells: Sequence[Sequence[Any]]) -> str:
    """A Markdown (GitHub) table of ``cells`` under ``header``, ending with a newline."""
    lines = [
        "| " + " | ".join(map(str, header)) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(map(str, c)) + " |" for c in cells),
    ]
    return "\n".join(lines) + "\n"


def best_rows(
    rows: Sequence[Mapping[str, Any]], direction: str = "maximize", top: int = TOP_JOBS
) -> list[Mapping[str, Any]]:
    """The ``top`` finished jobs by success (highest first; lowest for ``minimize``)."""
    done = [r for r in rows if r["status"] == "FINISHED" and r["success"] is not None]
    return sorted(done, key=lambda r: r["success"], reverse=direction != "minimize")[:top]


def best_text(rows: Sequence[Mapping[str, Any]], direction: str = "maximize") -> str:
    """The best jobs as an aligned console table (empty when no job finished)."""
    best = best_rows(rows, direction)
    if not best:
        return ""
    header, cells = _table(best)
    interval = [
        f"[{_shown(r['ci_low'], 3)}, {_shown(r['ci_high'], 3)}]" if r["ci_low"] is not None else ""
        for r in best
    ]
    at = header.index("ci_low")
    header[at : at + 2] = ["95 % interval"]
    cells = [[*c[:at], i, *c[at + 2 :]] for c, i in zip(cells, interval, strict=True)]
    widths = [max(len(x) for x in col) for col in zip(header, *cells, strict=True)]
    lines = [
        "  ".join(x.ljust(w) for x, w in zip(line, widths, strict=True))
        for line in [header, *cells]
    ]
    word = "lowest" if direction == "minimize" else "best"
    title = f"{word} {len(best)} of {len(rows)} jobs by {best[0]['objective']}:"
    return "\n".join([title, *("  " + line.rstrip() for line in lines)])


def best_tags(rows: Sequence[Mapping[str, Any]], direction: str = "maximize") -> dict[str, str]:
    """Parent-run tags of the best job: ``tmaze.best_job``, ``tmaze.best_run_id``,
    ``tmaze.best_value`` and ``tmaze.best.<key>`` ({} when no job finished)."""
    best = best_rows(rows, direction, top=1)
    if not best:
        return {}
    row = best[0]
    tags = {
        "tmaze.best_job": str(row["job"]),
        "tmaze.best_run_id": str(row["run_id"]),
        "tmaze.best_value": repr(float(row["success"])),
    }
    tags.update({f"tmaze.best.{k}": str(row[k]) for k in swept_keys(rows)})
    return tags


# -- figures -----------------------------------------------------------------------------------


def _figure(width: float, height: float) -> Any:
    # Pyplot-free Agg figure: no global backend switch in the launching process.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def _axis(values: Sequence[str]) -> tuple[list[float], list[str] | None, bool]:
    """Positions of a key's values: numbers as they are (log when they span > 50x), other
    text as categories in first-seen order (then also the tick labels)."""
    numbers = [_number(v) for v in values]
    if all(n is not None for n in numbers):
        pos = [float(n) for n in numbers]  # type: ignore[arg-type]
        logx = min(pos) > 0 and max(pos) / min(pos) > 50
        return pos, None, logx
    labels = list(dict.fromkeys(values))
    return [float(labels.index(v)) for v in values], labels, False


def success_plot(rows: Sequence[Mapping[str, Any]], path: Path) -> bool:
    """Success against each swept key (one small panel per key, 95 % intervals as bars, the
    mean per value joined when a value recurs); False when no job has a success value."""
    done = [r for r in rows if r["success"] is not None and r["status"] == "FINISHED"]
    keys = swept_keys(rows)[:MAX_PANELS]
    if not done:
        return False
    keys = keys or ["job"]
    names = short_keys(keys)
    cols = min(3, len(keys))
    nrows = math.ceil(len(keys) / cols)
    fig = _figure(3.2 * cols + 0.4, 2.7 * nrows + 0.5)
    axes = fig.subplots(nrows, cols, squeeze=False, sharey=True)
    ys = [float(r["success"]) for r in done]
    low = [
        y - (r["ci_low"] if r["ci_low"] is not None else y) for y, r in zip(ys, done, strict=True)
    ]
    high = [
        (r["ci_high"] if r["ci_high"] is not None else y) - y for y, r in zip(ys, done, strict=True)
    ]
    for i, key in enumerate(keys):
        ax = axes[i // cols][i % cols]
        xs, labels, logx = _axis([str(r[key]) for r in done])
        ax.errorbar(xs, ys, yerr=[low, high], fmt="o", ms=4, capsize=2, alpha=0.8)
        means: dict[float, list[float]] = {}
        for x, y in zip(xs, ys, strict=True):
            means.setdefault(x, []).append(y)
        if len(means) < len(xs):  # a grid: each value seen with several others
            at = sorted(means)
            ax.plot(at, [sum(means[x]) / len(means[x]) for x in at], "-", color="tab:red", lw=1)
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, rotation=30 if len(labels) > 4 else 0)
        if logx:
            ax.set_xscale("log")
        ax.set_xlabel(names[key])
        ax.grid(alpha=0.3)
        if i % cols == 0:
            ax.set_ylabel(done[0]["objective"])
    for j in range(len(keys), nrows * cols):
        axes[j // cols][j % cols].set_visible(False)
    fig.suptitle(f"sweep: {len(done)} of {len(rows)} jobs finished (bars: 95 % interval)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


def heatmap_plot(rows: Sequence[Mapping[str, Any]], path: Path) -> bool:
    """Mean success over the grid of two swept keys, each cell annotated; False unless
    exactly two keys are swept, each over at most :data:`HEATMAP_MAX_VALUES` values, the
    jobs cover at least half of the grid, and some job finished."""
    import numpy as np

    keys = swept_keys(rows)
    done = [r for r in rows if r["success"] is not None and r["status"] == "FINISHED"]
    if len(keys) != 2 or not done:
        return False
    axes = []
    for key in keys:
        values = [str(r[key]) for r in rows]
        if len(set(values)) > HEATMAP_MAX_VALUES:
            return False
        numbers = [_number(v) for v in dict.fromkeys(values)]
        order = list(dict.fromkeys(values))
        if all(n is not None for n in numbers):
            order = sorted(order, key=float)
        axes.append(order)
    (ykey, xkey), (yvals, xvals) = keys, axes
    if 2 * len({(str(r[ykey]), str(r[xkey])) for r in rows}) < len(yvals) * len(xvals):
        return False  # values drawn at random (a search): a sparse grid says nothing
    cells: dict[tuple[int, int], list[float]] = {}
    for r in done:
        cells.setdefault((yvals.index(str(r[ykey])), xvals.index(str(r[xkey]))), []).append(
            float(r["success"])
        )
    grid = np.full((len(yvals), len(xvals)), np.nan)
    for (i, j), found in cells.items():
        grid[i, j] = sum(found) / len(found)
    names = short_keys(keys)
    fig = _figure(1.0 + 0.9 * len(xvals) + 1.5, 1.0 + 0.6 * len(yvals) + 0.5)
    ax = fig.add_subplot()
    image = ax.imshow(grid, origin="lower", cmap="viridis", aspect="auto", vmin=0.0, vmax=1.0)
    for i, j in cells:
        value = grid[i, j]
        ax.text(
            j,
            i,
            f"{value:.2f}",
            ha="center",
            va="center",
            fontsize=8,
            color="white" if value < 0.6 else "black",
        )
    ax.set_xticks(range(len(xvals)), xvals)
    ax.set_yticks(range(len(yvals)), yvals)
    ax.set_xlabel(names[xkey])
    ax.set_ylabel(names[ykey])
    fig.colorbar(image, ax=ax, label=done[0]["objective"])
    ax.set_title("mean success per cell (blank: no finished job)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    return True


# -- the saved view's charts ------------------------------------------------------------------


def view_charts(
    params: Sequence[str], objective: str, runs: int, numeric: Sequence[str]
) -> dict[str, Any]:
    """The charts part of a saved runs view (MLflow 3's ``compareRunCharts`` and
    ``compareRunSections``, the fields its Share button stores): a parallel-coordinates
    chart of the swept params and the objective, a scatter of the objective against each
    numeric swept param, and a contour when two numeric params are swept.

    Parameters
    ----------
    params : sequence of str
        Swept keys that are params of the job runs.
    objective : str
        The metric to chart (``success_mean``).
    runs : int
        How many runs the charts compare (the sweep's jobs).
    numeric : sequence of str
        The params among ``params`` whose values are all numbers.
    """
    import uuid

    section = str(uuid.uuid4())
    base = {
        "metricSectionId": section,
        "deleted": False,
        "isGenerated": False,
        "runsCountToCompare": max(runs, 10),
    }
    charts: list[dict[str, Any]] = []
    if params:
        charts.append(
            {
                **base,
                "uuid": str(uuid.uuid4()),
                "type": "PARALLEL",
                "displayName": f"{objective} against the swept keys",
                "selectedParams": list(params),
                "selectedMetrics": [objective],
                "showAllRuns": True,
            }
        )
    for key in numeric:
        charts.append(
            {
                **base,
                "uuid": str(uuid.uuid4()),
                "type": "SCATTER",
                "xaxis": {"key": key, "type": "PARAM"},
                "yaxis": {"key": objective, "type": "METRIC"},
            }
        )
    if len(numeric) == 2:
        charts.append(
            {
                **base,
                "uuid": str(uuid.uuid4()),
                "type": "CONTOUR",
                "xaxis": {"key": numeric[0], "type": "PARAM"},
                "yaxis": {"key": numeric[1], "type": "PARAM"},
                "zaxis": {"key": objective, "type": "METRIC"},
            }
        )
    sections = [{"uuid": section, "name": "Sweep", "display": True, "isReordered": False}]
    return {"compareRunCharts": charts, "compareRunSections": sections} if charts else {}


def view_with_charts(state: str, rows: Sequence[Mapping[str, Any]], run_params: set[str]) -> str:
    """A saved view's JSON (:func:`~tmaze.tracking.store.view_state`) with the charts of
    :func:`view_charts` for these rows; unchanged when no job recorded an objective metric."""
    objectives = [r["objective"] for r in rows if r["metrics"].get(r["objective"]) is not None]
    if not objectives:
        return state
    keys = [k for k in swept_keys(rows) if k in run_params]
    numeric = [k for k in keys if all(_number(r[k]) is not None for r in rows)]
    charts = view_charts(keys, objectives[0], len(rows), numeric)
    return json.dumps({**json.loads(state), **charts})
