"""End-to-end stage runs as a user types them (subprocesses, real Hydra, real files)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

pytestmark = pytest.mark.slow

QUICK = ["protocol.reservoirs=2", "protocol.runs_per_reservoir=4", "demonstrator.n_demos=6"]


def run_stage(stage: str, tmp_path: Path, *overrides: str, name: str = "run") -> Path:
    out = tmp_path / name
    proc = subprocess.run(
        [sys.executable, "-m", f"pipelines.{stage}", *overrides, f"hydra.run.dir={out}"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_demonstrate_writes_the_dataset_summary_and_figures(tmp_path):
    out = run_stage("demonstrate", tmp_path, "env=B", "robot=sensors3", "tracking=off")
    summary = json.loads((out / "summary.json").read_text())
    assert {"steps_mean", "steps_sd", "success_rate", "n_demos"} <= summary.keys()
    assert summary["n_demos"] == 50 and summary["success_rate"] == 1.0
    with np.load(out / "demos" / "demos.npz") as demos:
        assert demos["inputs"].shape == (50, 66, 6)
        assert demos["targets"].shape == (50, 66, 2)
        assert demos["poses"].shape == (50, 66, 3)
        assert demos["sign_side"].sum() == 25
        assert "env:" in str(demos["config"])
    for png in ("demos_trajectories.png", "demo_episode.png"):
        assert imread(out / png).shape[0] > 100


def test_paper_stage_writes_tables_and_figures_reproducibly(tmp_path):
    args = ["tracking=off", *QUICK]
    first = run_stage("paper", tmp_path, *args, name="first")
    again = run_stage("paper", tmp_path, *args, name="again")
    reference = run_stage("paper", tmp_path, *args, "evaluator.engine=reference", name="ref")
    tables = json.loads((first / "tables.json").read_text())
    assert len(tables["cells"]) == 8
    keys = {"env", "sensors", "noise", "left", "right", "n_left", "n_right", "neither"}
    assert keys | {"paper_left", "paper_right"} <= tables["cells"][0].keys()
    assert all(c["n_left"] == c["n_right"] == 4 for c in tables["cells"])
    assert (first / "tables.json").read_bytes() == (again / "tables.json").read_bytes()
    assert (first / "tables.json").read_bytes() == (reference / "tables.json").read_bytes()
    md = (first / "tables.md").read_text()
    assert "Table I" in md and "Table II" in md and "paper 95%" in md
    for png in (
        "fig4_episode_A.png",
        "fig5_time_gap_B.png",
        "fig6_final_positions_A.png",
        "fig7_final_positions_B.png",
    ):
        assert imread(first / png).shape[0] > 100


def test_stages_chained_through_mlflow_equal_the_paper_cell(tmp_path):
    """demonstrate → train → evaluate, each finding its input in MLflow, reproduces the
    paper stage's cell exactly (same streams), and a rerun reuses instead of recomputing."""
    cell = ["env=A", "robot=sensors7", "evaluator.sensor_noise=0.05", *QUICK]
    run_stage("demonstrate", tmp_path, *cell, name="demo")
    run_stage("train", tmp_path, *cell, name="train")
    evaluated = run_stage("evaluate", tmp_path, *cell, name="evaluate")
    paper = run_stage("paper", tmp_path, *QUICK, "tracking=off", name="paper")
    mine = json.loads((evaluated / "tables.json").read_text())["cells"][0]
    cells = json.loads((paper / "tables.json").read_text())["cells"]
    theirs = next(c for c in cells if (c["env"], c["sensors"], c["noise"]) == ("A", 7, 0.05))
    assert mine == theirs

    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    runs = mlflow.search_runs(search_all_experiments=True)
    assert sorted(runs["tags.tmaze.stage"].dropna()) == ["demonstrate", "evaluate", "train"]
    assert (runs["status"] == "FINISHED").all()
    train_run = runs[runs["tags.tmaze.stage"] == "train"].iloc[0]
    demo_run = runs[runs["tags.tmaze.stage"] == "demonstrate"].iloc[0]
    assert train_run["tags.tmaze.demos"] == demo_run["run_id"]  # found the demonstrate run
    model = mlflow.pyfunc.load_model(train_run["tags.tmaze.model_uri.controller_1"])
    commands = model.predict(np.random.default_rng(0).random((25, 14)))
    assert np.asarray(commands).shape == (25, 2) and np.isfinite(commands).all()

    again = run_stage("evaluate", tmp_path, *cell, name="evaluate_again")
    assert not (again / "tables.json").exists()  # reused, not recomputed
    assert len(mlflow.search_runs(search_all_experiments=True)) == len(runs)
