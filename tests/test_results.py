"""A sweep's results from hand-made rows (tmaze.tracking.results; the real sweeps that write
them are in tests/test_sweeps.py and tests/test_search.py, slow)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from tmaze.tracking import results

SR, LR = "model.nodes.reservoir.sr", "model.nodes.reservoir.lr"


def row(job: int, status: str = "FINISHED", success: float | None = 0.5, **keys: str) -> dict:
    """A row as :func:`results.job_rows` makes it."""
    lo = None if success is None else max(0.0, success - 0.1)
    hi = None if success is None else min(1.0, success + 0.1)
    return {
        "job": job,
        "trial": "",
        **keys,
        "objective": "success_mean",
        "success": success,
        "ci_low": lo,
        "ci_high": hi,
        "status": status,
        "reused": False,
        "run_id": f"{job:032x}",
        "metrics": {} if success is None else {"success_mean": success},
    }


def grid(successes: list[float | None]) -> list[dict]:
    values = [(sr, lr) for sr in ("0.5", "0.9") for lr in ("0.3", "1.0")]
    return [
        row(i, "FINISHED" if s is not None else "FAILED", s, **{SR: sr, LR: lr})
        for i, ((sr, lr), s) in enumerate(zip(values, successes, strict=True))
    ]


def test_summary_files_hold_every_job_with_exact_values(tmp_path: Path) -> None:
    rows = grid([0.25, 0.75, 0.123456789, None])
    written = results.write_summary(rows, tmp_path)
    assert [p.name for p in written] == ["sweep_summary.csv", "sweep_summary.md"]
    with (tmp_path / "sweep_summary.csv").open() as fh:
        read = list(csv.DictReader(fh))
    assert [r["job"] for r in read] == ["0", "1", "2", "3"]
    assert [r[SR] for r in read] == ["0.5", "0.5", "0.9", "0.9"]
    assert float(read[2]["success"]) == 0.123456789  # not rounded in the CSV
    assert read[3]["success"] == "" and read[3]["status"] == "FAILED"
    md = (tmp_path / "sweep_summary.md").read_text().splitlines()
    assert md[0] == "| job | sr | lr | success_mean | ci_low | ci_high | status | run_id |"
    assert "| 0.1235 |" in md[4] and len(md) == 6


def test_best_is_the_argmax_of_the_finished_jobs() -> None:
    rows = grid([0.25, 0.75, 0.5, None])
    rows.append(row(9, "KILLED", 0.99, **{SR: "1.2", LR: "1.0"}))  # killed: not a result
    tags = results.best_tags(rows)
    assert tags["tmaze.best_job"] == "1" and tags["tmaze.best_value"] == "0.75"
    assert tags["tmaze.best_run_id"] == rows[1]["run_id"]
    assert tags[f"tmaze.best.{SR}"] == "0.5" and tags[f"tmaze.best.{LR}"] == "1.0"
    assert results.best_tags(rows, "minimize")["tmaze.best_job"] == "0"
    text = results.best_text(rows).splitlines()
    assert text[0] == "best 3 of 5 jobs by success_mean:"
    assert [line.split()[0] for line in text[2:]] == ["1", "2", "0"]
    assert "[0.65, 0.85]" in text[2]
    assert results.best_tags(grid([None] * 4)) == {} and results.best_text(grid([None] * 4)) == ""


def test_heat_map_only_for_two_keys_over_few_values(tmp_path: Path) -> None:
    png = tmp_path / "h.png"
    assert results.heatmap_plot(grid([0.25, 0.75, 0.5, None]), png)
    assert png.read_bytes().startswith(b"\x89PNG")
    one = [row(i, success=0.1 * i, **{SR: str(0.5 + 0.1 * i)}) for i in range(3)]
    assert not results.heatmap_plot(one, tmp_path / "one.png")
    many = [row(i, success=0.5, **{SR: str(i), LR: str(i)}) for i in range(13)]
    assert not results.heatmap_plot(many, tmp_path / "many.png")
    assert not results.heatmap_plot(grid([None] * 4), tmp_path / "none.png")
    drawn = [row(i, success=0.5, **{SR: str(0.5 + i / 10), LR: str(i / 7)}) for i in range(5)]
    assert not results.heatmap_plot(drawn, tmp_path / "drawn.png")  # 5 of 25 cells
    assert not (tmp_path / "one.png").exists()


@pytest.mark.parametrize("keys", [1, 2, 4])
def test_success_plot_one_panel_per_key(tmp_path: Path, keys: int) -> None:
    names = [f"model.k{i}" for i in range(keys)]
    rows = [
        row(j, success=j / 6, **{k: str(10.0 ** (j - i)) for i, k in enumerate(names)})
        for j in range(6)
    ]
    rows[0]["model.k0"] = "text"  # a key whose values are not all numbers: categories
    assert results.success_plot(rows, tmp_path / "s.png")
    from matplotlib.image import imread

    height, width = imread(tmp_path / "s.png").shape[:2]
    assert width <= 1000 and height <= 800  # small panels, not one bar per job
    assert not results.success_plot(grid([None] * 4), tmp_path / "none.png")


def test_view_charts_name_params_and_the_objective() -> None:
    rows = grid([0.25, 0.75, 0.5, None])
    rows[0]["model.nodes.reservoir.sr"] = "0.5"
    state = results.view_with_charts('{"selectedColumns": []}', rows, {SR, LR})
    import json

    view = json.loads(state)
    assert view["selectedColumns"] == []
    charts = view["compareRunCharts"]
    assert [c["type"] for c in charts] == ["PARALLEL", "SCATTER", "SCATTER", "CONTOUR"]
    assert charts[0]["selectedParams"] == [SR, LR] and charts[0]["selectedMetrics"] == [
        "success_mean"
    ]
    assert charts[1]["xaxis"] == {"key": SR, "type": "PARAM"}
    assert {c["metricSectionId"] for c in charts} == {view["compareRunSections"][0]["uuid"]}
    # a key that is not a param of the runs (a group choice) is not charted
    only = json.loads(results.view_with_charts("{}", rows, {SR}))
    assert [c["type"] for c in only["compareRunCharts"]] == ["PARALLEL", "SCATTER"]
    assert results.view_with_charts("{}", grid([None] * 4), {SR, LR}) == "{}"


def test_importances_need_two_varied_trials() -> None:
    import optuna

    from tmaze.search import importance_plot

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize")
    study.optimize(lambda t: t.suggest_float("a", 0, 1), n_trials=1)
    assert not importance_plot(study, Path("/nonexistent/never.png"))  # nothing drawn
    flat = optuna.create_study()
    flat.optimize(lambda t: 0.0 * t.suggest_float("a", 0, 1), n_trials=3)
    assert not importance_plot(flat, Path("/nonexistent/never.png"))


def test_the_job_fields_are_columns_of_the_csv_not_swept_keys(tmp_path: Path) -> None:
    """What the parent's per-job tags said (overrides, Hydra's status, the error) is kept in
    the summary, not taken for a swept key."""
    rows = grid([0.25, None, 0.5, 0.75])
    for r in rows:
        r.update(overrides=f"{SR}={r[SR]} {LR}={r[LR]}", job_status="COMPLETED", error="")
    rows[1].update(job_status="FAILED", error="RuntimeError: boom")
    assert results.swept_keys(rows) == [SR, LR]
    results.write_summary(rows, tmp_path)
    with (tmp_path / "sweep_summary.csv").open() as fh:
        read = list(csv.DictReader(fh))
    assert read[1]["error"] == "RuntimeError: boom" and read[1]["job_status"] == "FAILED"
    assert read[0]["overrides"] == f"{SR}=0.5 {LR}=0.3"
    md = (tmp_path / "sweep_summary.md").read_text().splitlines()
    assert "error" not in md[0]  # the reading table stays short
