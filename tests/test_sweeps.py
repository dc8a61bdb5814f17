"""End-to-end Hydra multiruns of the real stages with the MLflow sweep callback (slow).

Each test runs ``python -m pipelines.<stage> -m ...`` in a fresh directory, then inspects the
SQLite store there with MLflow's own client, the way a user would.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

QUICK = ("debug=quick",)


def run_stage(
    cwd: Path, stage: str, *overrides: str, python: str = sys.executable, check: bool = True
) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    if python != sys.executable:  # another venv (ray): import this checkout's packages
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    proc = subprocess.run(
        [python, "-m", f"pipelines.{stage}", "-m", *QUICK, *overrides],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    if check and proc.returncode != 0:
        pytest.fail(f"{stage} sweep failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return proc


def store_client(cwd: Path):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=f"sqlite:///{cwd / 'mlruns' / 'mlflow.db'}")


def sweep_runs(cwd: Path) -> tuple[list, dict[str, list]]:
    """(parents, {parent id: children}) of the ``tmaze`` experiment, oldest parent first."""
    client = store_client(cwd)
    experiment = client.get_experiment_by_name("tmaze")
    runs = client.search_runs([experiment.experiment_id], max_results=1000)
    parents = sorted(
        (r for r in runs if r.data.tags.get("tmaze.kind") == "sweep"),
        key=lambda r: r.info.start_time,
    )
    children = {
        p.info.run_id: [r for r in runs if r.data.tags.get("mlflow.parentRunId") == p.info.run_id]
        for p in parents
    }
    assert client.search_runs(["0"]) == []  # nothing leaked into "Default"
    return parents, children


def test_joblib_sweep_parent_children_reuse_and_force(tmp_path: Path) -> None:
    grid = ("hydra/launcher=joblib", "env=A,B", "robot=sensors3,sensors7")
    run_stage(tmp_path, "demonstrate", *grid)
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 1
    parent = parents[0]
    kids = children[parent.info.run_id]
    assert len(kids) == 4
    assert {r.info.status for r in kids} == {"FINISHED"}
    assert {(r.data.params["env.name"], r.data.params["robot.n_sensors"]) for r in kids} == {
        ("A", "3"),
        ("A", "7"),
        ("B", "3"),
        ("B", "7"),
    }
    client = store_client(tmp_path)
    for run in kids:
        assert run.data.params["demonstrator.n_demos"] == "6"
        assert run.data.params["model.nodes.reservoir.units"] == "500"
        assert "steps_mean" in run.data.metrics
        assert "env=" in run.data.params["hydra.overrides"]
        names = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"config.yaml", ".hydra", "demos"} <= names
    assert parent.info.status == "FINISHED"
    table = client.load_table(parent.info.experiment_id, "sweep_summary.json", [parent.info.run_id])
    assert sorted(zip(table["env"], table["robot"], strict=True)) == [
        ("A", "sensors3"),
        ("A", "sensors7"),
        ("B", "sensors3"),
        ("B", "sensors7"),
    ]
    assert set(table["status"]) == {"COMPLETED"}
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"sweep_summary.png"}

    # The same sweep again: a new parent, every job reuses its finished run, no new child.
    run_stage(tmp_path, "demonstrate", *grid)
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 2
    assert children[parents[1].info.run_id] == []
    assert parents[1].data.metrics["sweep_jobs_reused"] == 4
    reused = client.load_table(
        parents[1].info.experiment_id, "sweep_summary.json", [parents[1].info.run_id]
    )
    assert set(reused["run_id"]) == {r.info.run_id for r in kids}

    # force=true recomputes every job.
    run_stage(tmp_path, "demonstrate", *grid, "force=true")
    parents, children = sweep_runs(tmp_path)
    forced = children[parents[2].info.run_id]
    assert len(forced) == 4
    assert not {r.info.run_id for r in forced} & {r.info.run_id for r in kids}


def test_failing_job_is_failed_others_finished_with_models(tmp_path: Path) -> None:
    import mlflow

    proc = run_stage(
        tmp_path,
        "train",
        "model.nodes.reservoir.units=20",
        "model.nodes.reservoir._target_=reservoirpy.nodes.Reservoir,tmaze.no_such_node",
        check=False,
    )
    assert proc.returncode != 0  # Hydra reports the failed job
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 1
    parent = parents[0]
    kids = {
        r.data.params["model.nodes.reservoir._target_"]: r for r in children[parent.info.run_id]
    }
    # the bad job is refused by validation before any run exists (issue 12): no child run,
    # the reason on the parent
    assert set(kids) == {"reservoirpy.nodes.Reservoir"}
    good = kids["reservoirpy.nodes.Reservoir"]
    assert good.info.status == "FINISHED"
    errors = [v for k, v in parent.data.tags.items() if k.endswith(".error")]
    assert len(errors) == 1 and errors[0].startswith("ConfigError: model.nodes.reservoir._target_")
    assert "no_such_node" in errors[0]
    assert "config error: model.nodes.reservoir._target_" in proc.stderr
    assert parent.info.status == "FAILED"
    assert "tmaze.no_such_node" in parent.data.tags["tmaze.failed_jobs"]
    assert parent.info.end_time is not None

    # The finished job's controller is a loadable pyfunc model driving (T, 2) commands.
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    model = mlflow.pyfunc.load_model(good.data.tags["tmaze.model_uri.controller_0"])
    u = np.random.default_rng(0).random((30, 14))  # 7 sensors: 14 inputs
    out = model.predict(u)
    assert out.shape == (30, 2)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(model.predict(u), out)  # reset at the start of every sequence


@pytest.mark.skipif(
    not os.environ.get("TMAZE_RAY_PYTHON"),
    reason="set TMAZE_RAY_PYTHON to the python of a venv with the `ray` extra (docs/tracking.md)",
)
def test_ray_launcher_sweep(tmp_path: Path) -> None:
    run_stage(
        tmp_path,
        "demonstrate",
        "hydra/launcher=ray_local",
        "hydra.launcher.ray.init.num_cpus=2",
        "env=A,B",
        python=os.environ["TMAZE_RAY_PYTHON"],
    )
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    kids = children[parents[0].info.run_id]
    assert sorted(r.data.params["env.name"] for r in kids) == ["A", "B"]
    assert {r.info.status for r in kids} == {"FINISHED"}
