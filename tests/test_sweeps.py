"""End-to-end Hydra multiruns of the real stages with the MLflow sweep callback (slow).

Each test runs ``python -m pipelines.<stage> -m ...`` in a fresh directory, then inspects the
SQLite store there with MLflow's own client, the way a user would.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

pytestmark = pytest.mark.slow

QUICK = ("debug=quick",)


def stage_env(python: str = sys.executable) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    env["TQDM_DISABLE"] = "1"
    if python != sys.executable:  # another venv (ray): import this checkout's packages
        env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    return env


def run_stage(
    cwd: Path, stage: str, *overrides: str, python: str = sys.executable, check: bool = True
) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [python, "-m", f"pipelines.{stage}", "-m", *QUICK, *overrides],
        cwd=cwd,
        env=stage_env(python),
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


def sweep_summary(cwd: Path, parent, kids: list, objective: str = "success_mean") -> list[dict]:
    """The rows of ``sweep_summary.csv`` beside the sweep's ``multirun.yaml``, each checked
    against the MLflow run it names (status, success and its interval, swept values), and
    the parent's best-job tags against the rows' best."""
    folder = Path(parent.data.tags["tmaze.sweep_dir"])
    folder = folder if folder.is_absolute() else cwd / folder
    assert (folder / "multirun.yaml").is_file()
    with (folder / "sweep_summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    header = list(rows[0])
    keys = header[header.index("trial") + 1 : header.index("objective")]
    by_id = {k.info.run_id: k for k in kids}
    assert sorted(r["run_id"] for r in rows) == sorted(by_id)  # one row per job, no other
    for row in rows:
        run = by_id[row["run_id"]]
        metrics = run.data.metrics
        assert row["status"] == run.info.status and row["objective"] == objective
        assert float(row["success"]) == metrics[objective]
        assert float(row["ci_low"]) == metrics[f"{objective}_ci_low"] <= metrics[objective]
        assert float(row["ci_high"]) == metrics[f"{objective}_ci_high"] >= metrics[objective]
        for key in keys:
            assert float(row[key]) == float(run.data.params[key]), (key, row)
    md = (folder / "sweep_summary.md").read_text().splitlines()
    assert len(md) == len(rows) + 2 and all(r["run_id"] in "".join(md) for r in rows)
    best = max(float(r["success"]) for r in rows)
    tags = parent.data.tags
    assert float(tags["tmaze.best_value"]) == best
    (tagged,) = [r for r in rows if r["run_id"] == tags["tmaze.best_run_id"]]
    assert float(tagged["success"]) == best
    names = {a.path for a in store_client(cwd).list_artifacts(parent.info.run_id)}
    assert {"sweep_summary.csv", "sweep_summary.md", "sweep_success.png"} <= names
    return rows


def test_joblib_sweep_parent_children_reuse_and_force(tmp_path: Path) -> None:
    grid = ("hydra/launcher=joblib", "env=A,B", "robot=sensors3,sensors7")
    proc = run_stage(tmp_path, "demonstrate", *grid)
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 1
    parent = parents[0]
    assert f"parent run {parent.info.run_id} ended FINISHED" in proc.stdout
    assert "viewStateShareKey=sweep-" in proc.stdout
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
    assert parent.data.params["env"] == '["A", "B"]'  # the parent lists the axes it covers
    assert parent.data.tags["tmaze.sweep_jobs_expected"] == "4"
    table = client.load_table(parent.info.experiment_id, "sweep_summary.json", [parent.info.run_id])
    assert sorted(zip(table["env"], table["robot"], strict=True)) == [
        ("A", "sensors3"),
        ("A", "sensors7"),
        ("B", "sensors3"),
        ("B", "sensors7"),
    ]
    assert set(table["status"]) == {"FINISHED"}  # the runs' own status, as in sweep_summary.csv
    assert {a.path for a in client.list_artifacts(parent.info.run_id)} >= {"sweep_summary.csv"}

    # The same sweep again: a new parent, every job reuses its finished run, no new child.
    run_stage(tmp_path, "demonstrate", *grid)
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 2
    assert children[parents[1].info.run_id] == []
    assert parents[1].data.metrics["sweep_jobs_reused"] == 4
    assert parents[1].info.status == "FINISHED"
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


def test_a_two_by_two_grid_ends_with_its_summary_heat_map_and_charts(tmp_path: Path) -> None:
    grid = ("model.nodes.reservoir.sr=0.5,0.9", "model.nodes.reservoir.lr=0.3,1.0")
    one_cell = ("protocol.envs=[A]", "protocol.sensors=[7]", "protocol.noises=[0.01]")
    proc = run_stage(tmp_path, "paper", *one_cell, *grid)
    (parent,), children = sweep_runs(tmp_path)
    kids = children[parent.info.run_id]
    assert len(kids) == 4
    rows = sweep_summary(tmp_path, parent, kids)
    pairs = sorted((r["model.nodes.reservoir.sr"], r["model.nodes.reservoir.lr"]) for r in rows)
    assert pairs == [("0.5", "0.3"), ("0.5", "1.0"), ("0.9", "0.3"), ("0.9", "1.0")]
    folder = tmp_path / parent.data.tags["tmaze.sweep_dir"]
    assert (folder / "sweep_heatmap.png").read_bytes().startswith(b"\x89PNG")
    client = store_client(tmp_path)
    assert "sweep_heatmap.png" in {a.path for a in client.list_artifacts(parent.info.run_id)}
    # the console: the best jobs, best first, and the summary's path
    lines = proc.stdout.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("best 4 of 4 jobs by"))
    printed = [float(line.split()[3]) for line in lines[at + 2 : at + 6]]
    assert printed == sorted((float(r["success"]) for r in rows), reverse=True)
    assert f"summary: {parent.data.tags['tmaze.sweep_dir']}/sweep_summary.md" in proc.stdout
    # names that say what each job overrode: its run and its controllers' models
    for kid in kids:
        sr, lr = (kid.data.params[f"model.nodes.reservoir.{k}"] for k in ("sr", "lr"))
        assert kid.info.run_name.endswith(f" sr={sr} lr={lr}")
        models = client.search_logged_models(
            experiment_ids=[kid.info.experiment_id],
            filter_string=f"source_run_id = '{kid.info.run_id}'",
        )
        label = f"-esn-quick-sr{sr.replace('.', 'p')}-lr{lr.replace('.', 'p')}-"
        assert models and all(label in m.name for m in models), [m.name for m in models]
    # the saved view charts success against the swept params
    tags = client.get_experiment(parent.info.experiment_id).tags
    view = json.loads(tags[f"mlflow.sharedViewState.sweep-{parent.info.run_id[:8]}"])
    charts = {c["type"]: c for c in view["compareRunCharts"]}
    assert charts["PARALLEL"]["selectedParams"] == [k for k in rows[0] if k.startswith("model.")]
    assert charts["PARALLEL"]["selectedMetrics"] == ["success_mean"]
    sections = {s["uuid"] for s in view["compareRunSections"]}
    assert {c["metricSectionId"] for c in view["compareRunCharts"]} <= sections
    assert set(charts) == {"PARALLEL", "SCATTER", "CONTOUR"}


def test_a_bad_job_under_joblib_refuses_the_sweep_then_the_good_jobs_run(tmp_path: Path) -> None:
    """One job with a bad value: the sweep is refused before any job starts (no parent run, no
    sweep folder); without it the jobs finish and their models load."""
    proc = run_stage(
        tmp_path,
        "train",
        "hydra/launcher=joblib",
        "model.nodes.reservoir.units=20",
        "env.horizon=38,0,40",
        check=False,
    )
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "BrokenProcessPool" not in proc.stderr and "TypeError" not in proc.stderr
    assert proc.stderr.strip().splitlines()[0] == (
        "config error: job 1 (env.horizon=0): env.horizon: got 0; allowed: an int >= 1"
    )
    assert not (tmp_path / "multirun").exists() and not (tmp_path / "mlruns").exists()
    run_stage(
        tmp_path,
        "train",
        "hydra/launcher=joblib",
        "model.nodes.reservoir.units=20",
        "env.horizon=38,40",
    )
    parents, children = sweep_runs(tmp_path)
    assert len(parents) == 1
    parent = parents[0]
    kids = {r.data.params["env.horizon"]: r for r in children[parent.info.run_id]}
    assert set(kids) == {"38", "40"}
    assert {r.info.status for r in kids.values()} == {"FINISHED"}
    assert parent.info.status == "FINISHED"
    assert parent.info.end_time is not None

    # a finished job's controller set is a model of its own, loadable without its code
    from tmaze.tracking import load_model_controller, sensor_columns

    client = store_client(tmp_path)
    good = kids["38"]
    (model,) = [
        m
        for m in client.search_logged_models(experiment_ids=[good.info.experiment_id])
        if m.source_run_id == good.info.run_id
    ]
    assert model.tags["tmaze.reservoirs"] == "2" and model.params["env.horizon"] == "38"
    import mlflow

    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}")
    pyfunc = mlflow.pyfunc.load_model(f"models:/{model.model_id}")
    u = np.random.default_rng(0).random((30, 14))  # 7 sensors: 14 inputs
    for r in (0, 1):
        out = load_model_controller(f"models:/{model.model_id}", reservoir=r).run(u)
        assert out.shape == (30, 2) and np.all(np.isfinite(out))
        # reset at the start of every sequence: the same commands as the fresh controller
        frame = pd.DataFrame(u, columns=sensor_columns(7))  # the signature's column names
        np.testing.assert_array_equal(pyfunc.predict(frame, params={"reservoir": r}), out)


def _children_of(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rpartition(")")[2].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def _start_sweep(cwd: Path, *overrides: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "pipelines.demonstrate", "-m", *QUICK, *overrides],
        cwd=cwd,
        env=stage_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.3)
    pytest.fail(f"timed out waiting for {what}")


SLOW_JOBS = ("hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "demonstrator.n_demos=6,3000,3001")


def _running_children(cwd: Path) -> list:
    if not (cwd / "mlruns" / ".mlflow.db.tmaze").exists():  # not migrated yet: do not touch
        return []
    client = store_client(cwd)
    experiment = client.get_experiment_by_name("tmaze")
    if experiment is None:
        return []
    runs = client.search_runs([experiment.experiment_id], max_results=100)
    return [r for r in runs if r.data.tags.get("tmaze.kind") == "stage"]


def test_a_killed_worker_ends_the_parent_failed(tmp_path: Path) -> None:
    launcher = _start_sweep(tmp_path, *SLOW_JOBS)
    try:
        running = _wait_for(
            lambda: [
                r
                for r in _running_children(tmp_path)
                if r.info.status == "RUNNING"
                and r.data.params.get("demonstrator.n_demos") in ("3000", "3001")
            ],
            300,
            "a slow job to start",
        )
        victim = int(running[0].data.tags["tmaze.pid"])
        os.kill(victim, signal.SIGKILL)
        launcher.wait(timeout=300)
    finally:
        launcher.kill()
    parents, _ = sweep_runs(tmp_path)
    parent = parents[0]
    assert parent.info.status == "FAILED"
    reasons = parent.data.tags["tmaze.failed_jobs"]
    assert "killed: its process ended without reporting" in reasons or "never started" in reasons
    client = store_client(tmp_path)
    assert client.get_run(running[0].info.run_id).info.status == "KILLED"


def test_a_sigkilled_launcher_leaves_no_orphan_and_is_cleaned_up_next_time(tmp_path: Path) -> None:
    launcher = _start_sweep(tmp_path, *SLOW_JOBS)
    try:
        _wait_for(
            lambda: (
                any(r.info.status == "FINISHED" for r in _running_children(tmp_path))
                and any(r.info.status == "RUNNING" for r in _running_children(tmp_path))
            ),
            300,
            "one finished job and one running",
        )
        workers = [p for p in _children_of(launcher.pid) if _alive(p)]
        assert workers, "the joblib launcher has no worker processes"
        launcher.send_signal(signal.SIGKILL)
        launcher.wait(timeout=30)
        time.sleep(10)
        assert [p for p in workers if _alive(p)] == []  # no orphan after 10 s
    finally:
        launcher.kill()
    finished = {r.info.run_id for r in _running_children(tmp_path) if r.info.status == "FINISHED"}
    # the same sweep again: the dead launcher's parent and any run it left are ended KILLED,
    # the finished job is reused
    run_stage(tmp_path, "demonstrate", *SLOW_JOBS)
    parents, _ = sweep_runs(tmp_path)
    assert [p.info.status for p in parents] == ["KILLED", "FINISHED"]
    assert "ended without closing the run" in parents[0].data.tags["tmaze.killed_reason"]
    client = store_client(tmp_path)
    experiment = client.get_experiment_by_name("tmaze").experiment_id
    assert client.search_runs([experiment], "attributes.status = 'RUNNING'") == []
    table = client.load_table(experiment, "sweep_summary.json", [parents[1].info.run_id])
    assert finished <= set(table["run_id"])
    assert parents[1].data.metrics["sweep_jobs_reused"] >= len(finished)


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
