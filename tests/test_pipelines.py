"""End-to-end stage runs as a user types them (subprocesses, real Hydra, real files)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
QUICK = ["protocol.reservoirs=2", "protocol.runs_per_reservoir=4", "demonstrator.n_demos=6"]


def stage(
    stage: str, cwd: Path, *overrides: str, name: str | None = "run", env: dict | None = None
) -> subprocess.CompletedProcess:
    """Run ``python -m pipelines.<stage>`` in ``cwd`` as a user would (no progress bars)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    args = [*overrides, *([f"hydra.run.dir={cwd / name}"] if name else [])]
    return subprocess.run(
        [sys.executable, "-m", f"pipelines.{stage}", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=900,
        env={**base, "TQDM_DISABLE": "1", **(env or {})},
    )


def run_stage(stage_name: str, tmp_path: Path, *overrides: str, name: str = "run") -> Path:
    proc = stage(stage_name, tmp_path, *overrides, name=name)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return tmp_path / name


def client(tmp_path: Path):
    import mlflow
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlruns' / 'mlflow.db'}"
    mlflow.set_tracking_uri(uri)
    return MlflowClient(uri)


def runs_of(tmp_path: Path, stage_name: str) -> list:
    c = client(tmp_path)
    experiment = c.get_experiment_by_name("tmaze")
    return c.search_runs(
        [experiment.experiment_id],
        f"tags.`tmaze.stage` = '{stage_name}' and tags.`tmaze.kind` = 'stage'",
        order_by=["attributes.start_time ASC"],
    )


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
    paper stage's cell exactly (same streams); the lineage names every run; a rerun reuses
    instead of recomputing and still fills its output folder."""
    cell = ["env=A", "robot=sensors7", "evaluator.sensor_noise=0.05", *QUICK]
    run_stage("demonstrate", tmp_path, *cell, name="demo")
    run_stage("train", tmp_path, *cell, name="train")
    evaluated = run_stage("evaluate", tmp_path, *cell, name="evaluate")
    paper = run_stage("paper", tmp_path, *QUICK, "tracking=off", name="paper")
    mine = json.loads((evaluated / "tables.json").read_text())["cells"][0]
    cells = json.loads((paper / "tables.json").read_text())["cells"]
    theirs = next(c for c in cells if (c["env"], c["sensors"], c["noise"]) == ("A", 7, 0.05))
    # a paper cell also summarises its controllers' training data ("demos"); an evaluate run
    # holds only the controllers, whose data the train run describes
    assert "demos" not in mine and theirs.pop("demos")["demos_total"] == 2 * 6
    assert mine == theirs

    (demo,), (train,), (evaluate,) = (
        runs_of(tmp_path, s) for s in ("demonstrate", "train", "evaluate")
    )
    assert {r.info.status for r in (demo, train, evaluate)} == {"FINISHED"}
    assert train.data.tags["tmaze.input.demos"] == demo.info.run_id
    assert evaluate.data.tags["tmaze.input.controllers"] == train.info.run_id
    assert [d.dataset.name for d in evaluate.inputs.dataset_inputs] == ["controllers-A-s7"]
    assert evaluate.data.params["protocol.reservoirs"] == "2"
    from tmaze.tracking import load_model_controller

    c = client(tmp_path)
    (model,) = [  # the pair's two controllers are one model
        m
        for m in c.search_logged_models(experiment_ids=[train.info.experiment_id])
        if m.source_run_id == train.info.run_id
    ]
    assert model.tags["tmaze.reservoirs"] == "2"
    u = np.random.default_rng(0).random((25, 14))
    first, second = (
        load_model_controller(f"models:/{model.model_id}", reservoir=r).run(u) for r in (0, 1)
    )
    assert first.shape == (25, 2) and np.isfinite(first).all()
    assert not np.array_equal(first, second)  # two reservoirs, not one twice

    again = stage("evaluate", tmp_path, *cell, name="evaluate_again")
    assert again.returncode == 0, again.stderr[-2000:]
    assert (tmp_path / "evaluate_again" / "tables.json").read_text() == (
        evaluated / "tables.json"
    ).read_text()  # the reused run's results, copied into the new folder
    record = json.loads((tmp_path / "evaluate_again" / "mlflow_run.json").read_text())
    assert record["reused"] and record["run_id"] == evaluate.info.run_id
    assert f"MLflow run: {evaluate.info.run_id} (reused" in again.stdout
    assert "Table II" in again.stdout
    assert len(runs_of(tmp_path, "evaluate")) == 1


def test_a_paper_run_logs_its_cells_and_one_model_per_pair(tmp_path):
    """``debug=quick``: 2 envs x 2 sensor counts = 4 (env, sensors) pairs, 8 cells; each pair's
    controllers are one logged model (both reservoirs), the input of both its cells."""
    proc = stage("paper", tmp_path, "debug=quick", name="paper")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the console: both tables, the folder, the run and how to open it
    assert "Table I" in proc.stdout and "Table II" in proc.stdout
    assert f"outputs:    {tmp_path / 'paper'}" in proc.stdout
    assert "mlflow ui --backend-store-uri sqlite:///" in proc.stdout
    assert "Downloading artifacts" not in proc.stderr + proc.stdout
    assert "it/s]" not in proc.stderr  # TQDM_DISABLE=1 honoured
    (paper,) = runs_of(tmp_path, "paper")
    assert f"MLflow run: {paper.info.run_id} (new)" in proc.stdout
    assert paper.data.params["robot.n_sensors"] == "[3, 7]"
    assert paper.data.params["evaluator.sensor_noise"] == "[0.01, 0.05]"
    assert paper.data.params["env.name"] == '["A", "B"]'
    assert set(paper.data.metrics) == {
        "success_mean",
        "success_mean_ci_low",
        "success_mean_ci_high",
        "success_min",
        "neither_mean",
        "nrmse_turn",
        "nrmse_speed",
        "n_samples",
    }
    c = client(tmp_path)
    tables = {"tables.json", "tables.md", "tables.csv", "tables.tex"}
    assert tables <= {a.path for a in c.list_artifacts(paper.info.run_id)}
    models = c.search_logged_models(experiment_ids=[paper.info.experiment_id])
    pairs = {(m.params["env.name"], m.params["robot.n_sensors"]): m for m in models}
    assert len(models) == len(pairs) == 4  # one model per pair, not one per reservoir
    for (env, sensors), model in pairs.items():
        # named after what the run overrode that makes its controllers (debug=quick)
        assert model.name == f"{env}-s{sensors}-esn-quick-{paper.info.run_id[:8]}"
        assert model.source_run_id == paper.info.run_id
        assert model.tags["tmaze.reservoirs"] == "2"
        assert sorted((m.key, m.step) for m in model.metrics if m.key == "nrmse_turn") == [
            ("nrmse_turn", 0),
            ("nrmse_turn", 1),
        ]
    cells = c.search_runs(
        [paper.info.experiment_id], f"tags.`mlflow.parentRunId` = '{paper.info.run_id}'"
    )
    assert len(cells) == 8
    tested_by: dict[str, int] = {}
    for cell in cells:
        params = cell.data.params
        env, sensors = params["env.name"], params["robot.n_sensors"]
        assert cell.info.run_name == (
            f"{env} sensors{sensors} noise{float(params['evaluator.sensor_noise']):g}"
        )
        names = {a.path for a in c.list_artifacts(cell.info.run_id)}
        assert tables | {"episodes.npz", "final_positions.png"} <= names
        assert {"success_left", "success_right", "success_overall", "nrmse_turn"} <= set(
            cell.data.metrics
        )
        # the controllers it tested: its own pair's model
        (tested,) = [m.model_id for m in c.get_run(cell.info.run_id).inputs.model_inputs]
        assert tested == pairs[env, sensors].model_id
        tested_by[tested] = tested_by.get(tested, 0) + 1
    assert sorted(tested_by.values()) == [2, 2, 2, 2]  # both noise levels of each pair


def _processes_mentioning(text: str) -> list[str]:
    """Command lines of this machine's processes that contain ``text``."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if text in cmdline:
            found.append(cmdline)
    return found


def test_a_paper_run_whose_store_fails_leaves_no_folder_and_no_workers(tmp_path):
    """The pairs start before the MLflow run opens; when the store then turns out corrupt,
    their workers are stopped and what they wrote goes with the run folder."""
    (tmp_path / "mlruns").mkdir()
    (tmp_path / "mlruns" / "mlflow.db").write_bytes(b"not a database" * 4096)
    proc = stage("paper", tmp_path, *QUICK, name="broken")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "tracking error" in proc.stderr
    assert not (tmp_path / "broken").exists()
    assert _processes_mentioning(str(tmp_path / "broken")) == []


def test_a_reused_paper_run_stops_its_early_workers_and_keeps_only_the_reused_results(tmp_path):
    first = stage("paper", tmp_path, *QUICK, "protocol.envs=[A]", name="first")
    assert first.returncode == 0, first.stderr[-3000:]
    again = stage("paper", tmp_path, *QUICK, "protocol.envs=[A]", name="again")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "(reused" in again.stdout
    out = tmp_path / "again"
    assert (out / "tables.json").read_bytes() == (tmp_path / "first" / "tables.json").read_bytes()
    assert not (out / ".pending").exists() and not (out / "cells").exists()
    assert _processes_mentioning(str(out)) == []


def test_a_three_reservoir_train_is_not_what_a_ten_reservoir_evaluate_tests(tmp_path):
    small = [a for a in QUICK if not a.startswith("protocol.reservoirs")]
    run_stage("train", tmp_path, *small, "protocol.reservoirs=3", name="train")
    run_stage("evaluate", tmp_path, *small, "protocol.reservoirs=2", name="evaluate")
    (evaluate,) = runs_of(tmp_path, "evaluate")
    assert evaluate.data.tags["tmaze.input.controllers"] == "none"  # it trained its own
    assert evaluate.data.params["protocol.reservoirs"] == "2"
    c = client(tmp_path)
    (own,) = [
        m
        for m in c.search_logged_models(experiment_ids=[evaluate.info.experiment_id])
        if m.source_run_id == evaluate.info.run_id
    ]
    assert own.tags["tmaze.reservoirs"] == "2"


def test_mlflow_tracking_uri_is_used_unless_tracking_is_chosen(tmp_path):
    elsewhere = tmp_path / "elsewhere" / "store.db"
    env = {"MLFLOW_TRACKING_URI": f"sqlite:///{elsewhere}"}
    proc = stage("demonstrate", tmp_path, "demonstrator.n_demos=2", env=env, name="a")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"MLflow store: sqlite:///{elsewhere} (from MLFLOW_TRACKING_URI)" in proc.stderr
    assert elsewhere.is_file() and not (tmp_path / "mlruns").exists()
    chosen = stage("demonstrate", tmp_path, "demonstrator.n_demos=2", "tracking=sqlite", env=env)
    assert chosen.returncode == 0, chosen.stderr[-2000:]
    assert (tmp_path / "mlruns" / "mlflow.db").is_file()


def test_paper_honours_hydra_searchpath(tmp_path):
    mine = tmp_path / "my_conf" / "model"
    mine.mkdir(parents=True)
    esn = (ROOT / "conf" / "model" / "esn.yaml").read_text()
    (mine / "tiny.yaml").write_text(esn.replace("name: esn", "name: tiny").replace("500", "25"))
    out = run_stage(
        "paper",
        tmp_path,
        *QUICK,
        "tracking=off",
        "protocol.envs=[A]",
        "protocol.sensors=[3]",
        f"hydra.searchpath=[file://{tmp_path / 'my_conf'}]",
        "model=tiny",
    )
    # model=tiny exists only on the user's search path, which every cell composes with
    tables = (out / "cells" / "A_sensors3_noise0.01" / "tables.json").read_text()
    assert json.loads(tables)["cells"][0]["env"] == "A"


def test_help_lists_only_real_choices_and_bad_input_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "pipelines.paper", "--help"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 0
    assert proc.stdout.startswith("tmaze paper: the paper's Tables I and II")
    assert (
        "env: A, B, long" in proc.stdout and "tracking: default, off, server, sqlite" in proc.stdout
    )
    assert "_schema" not in proc.stdout
    for bad in ("+env.horizn=100", "env.horizn=100", "+foo=1", "env=C"):
        proc = stage("evaluate", tmp_path, bad, "tracking=off", name=None)
        assert proc.returncode == 2, (bad, proc.stderr)
        errors = [line for line in proc.stderr.splitlines() if "error" in line]
        assert len(errors) == 1 and errors[0].startswith("config error: "), proc.stderr
    assert not (tmp_path / "outputs").exists()


def test_a_damaged_input_is_one_line_and_no_run(tmp_path):
    out = run_stage("demonstrate", tmp_path, "demonstrator.n_demos=4", "tracking=off", name="demo")
    npz = out / "demos" / "demos.npz"
    npz.write_bytes(npz.read_bytes()[:2000])  # truncated
    proc = stage("train", tmp_path, *QUICK, f"inputs.demos={out / 'demos'}", name="train")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("input error: ")
    assert "sha256 does not match" in proc.stderr
    assert not (tmp_path / "train").exists()
    assert runs_of(tmp_path, "train") == []


@pytest.mark.wheel
def test_a_wheel_install_runs_a_stage_from_a_temporary_directory(tmp_path):
    """``pip install .`` (not editable) into a fresh venv, then ``tmaze-evaluate`` elsewhere."""
    dist, venv, work = tmp_path / "dist", tmp_path / "venv", tmp_path / "work"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT)],
        check=True,
        timeout=600,
        capture_output=True,
    )
    (wheel,) = dist.glob("tmaze-*.whl")
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    pip = subprocess.run(
        [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", str(wheel)],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert pip.returncode == 0, pip.stderr[-3000:]
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_", "PYTHON"))}
    proc = subprocess.run(
        [str(venv / "bin" / "tmaze-evaluate"), *QUICK],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=900,
        env={**env, "TQDM_DISABLE": "1", "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Table I" in proc.stdout and "MLflow run:" in proc.stdout
    assert (work / "mlruns" / "mlflow.db").is_file()
    check = textwrap.dedent(
        """
        import mlflow, tmaze
        from mlflow.tracking import MlflowClient
        assert "site-packages" in tmaze.__file__, tmaze.__file__
        c = MlflowClient("sqlite:///mlruns/mlflow.db")
        (run,) = c.search_runs([c.get_experiment_by_name("tmaze").experiment_id])
        assert run.data.tags["tmaze.code_version"].startswith("nogit-"), run.data.tags
        (model, *_) = c.search_logged_models(experiment_ids=[run.info.experiment_id])
        print(model.model_id)
        from hydra.core.config_store import ConfigStore
        from hydra.core.plugins import Plugins
        from hydra.plugins.sweeper import Sweeper
        sweepers = [p.__name__ for p in Plugins.instance().discover(Sweeper)]
        assert "TmazeOptunaSweeper" in sweepers, sweepers  # hydra/sweeper=optuna, installed
        assert "optuna.yaml" in ConfigStore.instance().list("hydra/sweeper")
        """
    )
    model = subprocess.run(
        [str(venv / "bin" / "python"), "-c", check],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert model.returncode == 0, model.stderr[-2000:]
    shutil.rmtree(venv)


def _children(pid: int) -> list[int]:
    found = []
    for proc in Path("/proc").iterdir():
        try:
            stat = (proc / "stat").read_text()
        except OSError:
            continue
        if proc.name.isdigit() and int(stat.rpartition(")")[2].split()[1]) == pid:
            found.append(int(proc.name))
    return found


@pytest.mark.parametrize(
    ("fault", "status", "code", "line"),
    [
        ("worker killed", "FAILED", 1, "error: WorkerError: a worker process died"),
        ("SIGINT", "KILLED", 130, "interrupted: paper stopped by Ctrl-C"),
        ("SIGTERM", "KILLED", 143, "terminated: paper stopped by SIGTERM"),
    ],
)
def test_a_fault_mid_run_is_one_line_ends_the_run_and_leaves_no_workers(
    tmp_path, fault, status, code, line
):
    """A killed worker used to hang the stage for ever (multiprocessing.Pool waits for its
    task); Ctrl-C printed a long traceback; SIGTERM outside the MLflow run's scope left the
    workers running."""
    import signal
    import time

    base = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    out = tmp_path / "run"
    busy = [
        "model.nodes.reservoir.units=100",
        "demonstrator.n_demos=40",
        "protocol.reservoirs=4",
        "protocol.runs_per_reservoir=20",
        "protocol.workers=2",
        f"hydra.run.dir={out}",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipelines.paper", *busy],
        cwd=tmp_path,
        env={**base, "TQDM_DISABLE": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # a worker dies while busy (the pairs start before the run opens; its loss surfaces
    # inside the run); a signal comes once the run is open
    record = out / "mlflow_run.json"
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline:
        if len(_children(proc.pid)) >= 2 and (fault == "worker killed" or record.exists()):
            break
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert len(workers) >= 2, proc.communicate()[1][-3000:]
    if fault == "worker killed":
        os.kill(workers[0], signal.SIGKILL)
    else:
        proc.send_signal(signal.SIGINT if fault == "SIGINT" else signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code, stderr[-3000:]
    assert "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1].startswith(line)
    assert all(not Path(f"/proc/{pid}").exists() for pid in workers)
    (run,) = runs_of(tmp_path, "paper")
    assert run.info.status == status
