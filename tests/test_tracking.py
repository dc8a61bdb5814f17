"""Tracking against a real SQLite MLflow store in a temporary directory (no mocks of MLflow)."""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from omegaconf import DictConfig, OmegaConf

from tests.conftest import compose_config
from tmaze import tracking
from tmaze.config import ConfigError
from tmaze.products import ProductError
from tmaze.tracking import provenance
from tmaze.tracking.records import headline_params

ROOT = Path(__file__).resolve().parents[1]


def make_cfg(*overrides: str, stage: str = "demonstrate") -> DictConfig:
    """The real composed config of a stage (outside Hydra's app: no ``hydra`` node)."""
    return compose_config(stage, overrides)


@pytest.fixture(scope="session")
def empty_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An MLflow SQLite database with the schema and nothing else, made once per session
    (MLflow's schema migration takes seconds; copying its result takes milliseconds)."""
    from mlflow.tracking import MlflowClient

    db = tmp_path_factory.mktemp("template") / "mlflow.db"
    MlflowClient(tracking_uri=f"sqlite:///{db}").search_experiments()
    return db


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, empty_store: Path) -> Path:
    """A fresh working directory whose store ``<tmp>/mlruns/mlflow.db`` holds no run yet."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(tracking.PARENT_RUN_ENV, raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    (tmp_path / "mlruns").mkdir()
    shutil.copyfile(empty_store, tmp_path / "mlruns" / "mlflow.db")
    return tmp_path


def client():
    from mlflow.tracking import MlflowClient

    return MlflowClient()


def all_runs(experiment_id: str) -> list:
    return client().search_runs([experiment_id], max_results=1000)


def test_import_does_not_import_mlflow() -> None:
    code = "import sys, tmaze.tracking; assert 'mlflow' not in sys.modules, 'mlflow imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_configure_creates_store_experiment_description_and_marker(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    store = tmp_path  # no template: configure creates and migrates the database itself
    monkeypatch.chdir(store)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    cfg = make_cfg()
    assert tracking.configure(OmegaConf.merge(cfg.tracking, {"enabled": False})) is None
    opened = tracking.configure(cfg.tracking)
    assert (store / "mlruns" / "mlflow.db").is_file()
    assert (store / "mlruns" / ".mlflow.db.tmaze").is_file()
    experiment = client().get_experiment(opened.experiment_id)
    assert experiment.name == "tmaze" and not opened.read_only
    assert "road sign problem" in experiment.tags["mlflow.note.content"]
    assert Path(experiment.artifact_location.removeprefix("file://")) == (
        store / "mlruns" / "artifacts" / "tmaze"
    )
    assert tracking.configure(cfg.tracking).experiment_id == opened.experiment_id
    import mlflow

    db = store / "mlruns" / "mlflow.db"
    assert mlflow.get_tracking_uri() == f"sqlite:///{db}"
    assert opened.ui_command() == f"mlflow ui --backend-store-uri sqlite:///{db}"


def test_a_process_opens_each_store_once_and_another_uri_anew(
    store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A sweep worker is a reused process: its next trials get the store its first one
    checked and opened; another URI, or a database file replaced since, is opened anew."""
    import mlflow

    opened: list[str] = []
    real_open = tracking.store._open

    def counted(uri: str, *args: object) -> tracking.Store:  # the real opening, recorded
        opened.append(uri)
        return real_open(uri, *args)

    monkeypatch.setattr(tracking.store, "_open", counted)
    here, there = store / "mlruns" / "mlflow.db", store / "elsewhere" / "runs.db"
    (store / "elsewhere").mkdir()
    shutil.copyfile(here, there)
    first = tracking.configure(make_cfg().tracking)
    assert tracking.configure(make_cfg().tracking) is first
    assert opened == [f"sqlite:///{here}"]
    other = tracking.configure(make_cfg(f"tracking.uri=sqlite:///{there}").tracking)
    assert other.uri == mlflow.get_tracking_uri() == f"sqlite:///{there}"
    assert other.experiment_id and opened == [f"sqlite:///{here}", f"sqlite:///{there}"]
    assert "MLFLOW_TRACKING_URI" not in os.environ  # the user's variable stays unset
    assert tracking.configure(make_cfg().tracking) is first  # back: MLflow follows
    assert mlflow.get_tracking_uri() == f"sqlite:///{here}" and len(opened) == 2
    with tracking.stage_run(make_cfg(), "demonstrate", store) as run:
        pass
    assert client().get_run(run.run_id).info.experiment_id == first.experiment_id
    # the database replaced by another file (a restored backup): checked and opened again
    shutil.copyfile(here, store / "backup.db")
    os.replace(store / "backup.db", here)
    again = tracking.configure(make_cfg().tracking)
    assert again is not first and again == first and len(opened) == 3


def test_mlflow_tracking_uri_is_the_default_store_unless_tracking_is_chosen(
    store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (store / "elsewhere").mkdir()
    shutil.copyfile(store / "mlruns" / "mlflow.db", store / "elsewhere" / "runs.db")
    other = f"sqlite:///{store / 'elsewhere' / 'runs.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", other)
    assert make_cfg().tracking.uri == other
    assert make_cfg("tracking=sqlite").tracking.uri == "sqlite:///mlruns/mlflow.db"
    assert tracking.configure(make_cfg().tracking).uri == other
    assert (store / "elsewhere" / ".runs.db.tmaze").is_file()  # that store was opened
    assert not (store / "mlruns" / ".mlflow.db.tmaze").exists()


def test_config_hash_is_stable_and_ignores_volatile_keys() -> None:
    base = tracking.config_hash(make_cfg())
    assert base == tracking.config_hash(make_cfg())
    assert base == tracking.config_hash(make_cfg("force=true", "tracking=off"))
    assert base != tracking.config_hash(make_cfg("env=B"))
    assert base != tracking.config_hash(make_cfg("seed=1"))
    keys = ["seed", "env"]
    assert tracking.config_hash(make_cfg(), keys) == tracking.config_hash(
        make_cfg("evaluator.sensor_noise=0.05"), keys
    )
    dotted = ["protocol.reservoirs"]
    assert tracking.config_hash(make_cfg(), dotted) != tracking.config_hash(
        make_cfg("protocol.reservoirs=3"), dotted
    )
    assert tracking.config_hash(make_cfg(), extra={"demos": "a"}) != tracking.config_hash(
        make_cfg(), extra={"demos": "b"}
    )


def test_stage_run_logs_params_tags_config_and_process(store: Path) -> None:
    cfg = make_cfg("env=B", "robot=sensors3")
    OmegaConf.set_struct(cfg, False)
    cfg.experiment = "best"
    cfg.debug = {f"k{i}": i for i in range(150)}  # > 100 params: several log_batch calls
    cfg.sweep = {"long": "x" * 7000}  # > MLflow's 6000-character param limit
    with tracking.stage_run(cfg, "demonstrate", store, description="what it does") as run:
        assert not run.reused
        run.log_metrics({"steps_mean": 34.9, "steps sd (1)": 1.5})
    data = client().get_run(run.run_id)
    params, tags = data.data.params, data.data.tags
    assert data.info.status == "FINISHED"
    assert params["env.name"] == "B"
    assert params["env.corridor_scale"] == "2.0"
    assert params["robot.n_sensors"] == "3"
    assert params["model.nodes.reservoir.units"] == "500"
    assert params["protocol.envs"] == '["A", "B"]'
    assert params["debug.k149"] == "149"
    assert 5000 < len(params["sweep.long"]) <= 6000
    assert len(params) == len(tracking.flatten_config(cfg))
    assert tags["tmaze.stage"] == "demonstrate" and tags["tmaze.kind"] == "stage"
    assert tags["tmaze.config_hash"] == tracking.config_hash(cfg)
    commit, dirty, version = tracking.code_version()
    assert tags["tmaze.git_commit"] == commit and len(commit) == 40
    assert tags["tmaze.git_dirty"] == str(dirty).lower()
    assert tags["tmaze.code_version"] == version
    assert tags["tmaze.experiment"] == "best"
    assert tags["mlflow.note.content"] == "what it does"
    assert tags["tmaze.host"] == socket.gethostname() and tags["tmaze.pid"] == str(os.getpid())
    for pkg in ("reservoirpy", "numpy", "pymunk", "mlflow", "hydra-core"):
        assert tags[f"tmaze.version.{pkg}"][0].isdigit()
    assert data.data.metrics == {"steps_mean": 34.9, "steps sd _1_": 1.5}
    config = run.artifact_path("config.yaml").read_text()
    assert OmegaConf.create(config).env.name == "B"
    record = tracking.read_run_record(store)
    assert record["run_id"] == run.run_id and record["status"] == "FINISHED"


def test_credentials_are_never_recorded(store: Path) -> None:
    secret = "postgresql://alice:s3cret@db.example/mlflow?password=hunter2"
    assert tracking.redact_credentials(secret) == "postgresql://***@db.example/mlflow?password=***"
    cfg = make_cfg()
    OmegaConf.set_struct(cfg, False)
    cfg.debug = {"db": secret, "servers": [secret]}
    (store / "out" / ".hydra").mkdir(parents=True)
    (store / "out" / ".hydra" / "overrides.yaml").write_text(f"- +debug.db={secret}\n")
    with tracking.stage_run(cfg, "demonstrate", store / "out") as run:
        run.set_tags({"note": f"copied from {secret}"})
    data = client().get_run(run.run_id)
    recorded = [
        *data.data.params.values(),
        *data.data.tags.values(),
        run.artifact_path("config.yaml").read_text(),
        run.artifact_path(".hydra/overrides.yaml").read_text(),
    ]
    assert not [text for text in recorded if "s3cret" in text or "hunter2" in text]
    assert data.data.params["debug.db"].startswith("postgresql://***@db.example")


def test_reuse_same_hash_and_force_recomputes(store: Path) -> None:
    cfg = make_cfg()
    with tracking.stage_run(cfg, "demonstrate", store) as first:
        first.log_metrics({"steps_mean": 25.0})
    with tracking.stage_run(cfg, "demonstrate", store / "again") as again:
        assert again.reused
        assert again.run_id == first.run_id
        assert again.metrics() == {"steps_mean": 25.0}
        again.log_metrics({"steps_mean": 99.0})  # ignored: a reused run is never written
    assert tracking.read_run_record(store / "again")["reused"] is True
    assert len(all_runs(first.experiment_id)) == 1
    assert client().get_run(first.run_id).data.metrics == {"steps_mean": 25.0}
    with tracking.stage_run(cfg, "train", store) as other_stage:
        assert not other_stage.reused
    with tracking.stage_run(make_cfg("seed=3"), "demonstrate", store) as other_cfg:
        assert not other_cfg.reused
    with tracking.stage_run(make_cfg("force=true"), "demonstrate", store) as forced:
        assert not forced.reused
        assert forced.run_id != first.run_id
    assert len(all_runs(first.experiment_id)) == 4


def test_other_code_version_is_not_reused(store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = make_cfg()
    with tracking.stage_run(cfg, "demonstrate", store) as first:
        pass
    commit, _, _ = tracking.code_version()
    monkeypatch.setattr(provenance, "code_version", lambda: (commit, True, f"{commit}+dirty.x"))
    with tracking.stage_run(cfg, "demonstrate", store) as second:
        assert not second.reused
    assert client().get_run(second.run_id).data.tags["tmaze.git_dirty"] == "true"
    assert second.run_id != first.run_id


def test_failed_run_records_exception_and_traceback(store: Path) -> None:
    cfg = make_cfg()
    with pytest.raises(ValueError, match="corridor on fire"):
        with tracking.stage_run(cfg, "demonstrate", store) as run:
            raise ValueError("corridor on fire")
    data = client().get_run(run.run_id)
    assert data.info.status == "FAILED"
    assert data.data.tags["tmaze.exception.type"] == "ValueError"
    assert data.data.tags["tmaze.exception.message"] == "corridor on fire"
    text = run.artifact_path(tracking.TRACEBACK_ARTIFACT).read_text()
    assert "Traceback" in text and "ValueError: corridor on fire" in text
    assert tracking.read_run_record(store)["status"] == "FAILED"
    with tracking.stage_run(cfg, "demonstrate", store) as retry:  # a failed run is not reused
        assert not retry.reused


def test_keyboard_interrupt_ends_killed(store: Path) -> None:
    with pytest.raises(KeyboardInterrupt):
        with tracking.stage_run(make_cfg(), "demonstrate", store) as run:
            raise KeyboardInterrupt
    assert client().get_run(run.run_id).info.status == "KILLED"


def test_bad_config_fails_before_any_run(store: Path) -> None:
    cfg = make_cfg("env.horizon=0")
    with pytest.raises(ConfigError, match=r"env\.horizon"):
        with tracking.stage_run(cfg, "demonstrate", store):
            pass
    assert all_runs(tracking.configure(cfg.tracking).experiment_id) == []


@pytest.mark.parametrize(
    ("override", "key"),
    [("+env.horizn=100", "env.horizn"), ("+foo=1", "foo"), ("+tracking.urii=x", "tracking.urii")],
)
def test_keys_the_schemas_do_not_know_are_refused(override: str, key: str) -> None:
    from tmaze.config import validate

    with pytest.raises(ConfigError, match=rf"^{key}: unknown key; allowed: one of "):
        validate(make_cfg(override))


def test_project_exceptions_pickle() -> None:
    # launcher workers send a failed job's exception back pickled
    for exc in (
        ConfigError("env.horizon", "got 0", "an int >= 1"),
        ProductError("demos/manifest.json: sha256 differs"),
        tracking.StoreError("mlruns/mlflow.db: corrupt"),
    ):
        back = pickle.loads(pickle.dumps(exc))
        assert type(back) is type(exc) and str(back) == str(exc)


def test_tracking_off_is_a_no_op(store: Path) -> None:
    with tracking.stage_run(make_cfg("tracking=off"), "demonstrate", store) as run:
        assert run.run_id is None and not run.reused
        run.log_metrics({"x": 1.0})
        run.log_table([{"a": 1}], "t.json")
        with run.nested("cell", {"a": 1}) as child:
            child.log_metrics({"y": 2.0})
        assert run.metrics() == {}
    assert sorted(p.name for p in (store / "mlruns").iterdir()) == ["mlflow.db"]  # untouched


def test_nested_cell_runs_carry_their_headline_config(store: Path) -> None:
    cfg = make_cfg(stage="paper")
    cells = [make_cfg("env=A", stage="paper"), make_cfg("env=B", "robot=sensors3", stage="paper")]
    with pytest.raises(RuntimeError):
        with tracking.stage_run(cfg, "paper", store, covers=cells) as run:
            with run.nested("A sensors7 noise0.01", cells[0], "cell A") as cell:
                cell.log_metrics({"success_left": 0.95})
            with run.nested("B sensors3 noise0.01", cells[1]) as bad:
                raise RuntimeError("cell crashed")
    children = client().search_runs(
        [run.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{run.run_id}'"
    )
    by_id = {c.info.run_id: c for c in children}
    assert set(by_id) == {cell.run_id, bad.run_id}
    good = by_id[cell.run_id]
    assert good.info.status == "FINISHED"
    whole = tracking.flatten_config(cells[0])
    # what the cell is (env, sensors, noise, graph, trainer, protocol) as columns, at most 40
    assert good.data.params == headline_params(whole, None) and len(good.data.params) <= 40
    assert {
        "env.name",
        "robot.n_sensors",
        "evaluator.sensor_noise",
        "model.nodes.reservoir.sr",
    } <= set(good.data.params)
    assert "robot.radius" in whole and "robot.radius" not in good.data.params
    # the whole config is its config.yaml
    text = tracking.download_artifact(cell.run_id, "config.yaml").read_text()
    assert OmegaConf.create(text).robot.radius == cells[0].robot.radius
    assert good.data.params["env.name"] == "A" and good.data.tags["tmaze.kind"] == "cell"
    assert good.data.tags["mlflow.note.content"] == "cell A"
    assert by_id[bad.run_id].data.params["robot.n_sensors"] == "3"
    assert by_id[bad.run_id].info.status == "FAILED"
    assert client().get_run(run.run_id).info.status == "FAILED"
    # the run covering both cells lists the axes, not one cell's values
    params = client().get_run(run.run_id).data.params
    assert params["env.name"] == '["A", "B"]' and params["robot.n_sensors"] == "[7, 3]"
    assert params["env.corridor_scale"] == "[1.0, 2.0]" and params["seed"] == "0"
    # cells are not stage runs: they never satisfy a look-up for the stage
    assert tracking.provenance.find_runs([run.experiment_id], {"tmaze.kind": "stage"}) == []


def test_headline_params_keep_every_overridden_key() -> None:
    """An overridden key is a column even outside the headline keys; ``tracking.*`` is not."""
    whole = tracking.flatten_config(make_cfg(stage="paper"))
    kept = headline_params(whole, ["robot.radius=0.5", "tracking.uri=sqlite:///x.db", "env=B"])
    assert "robot.radius" in kept and "tracking.uri" not in kept
    assert {k for k in kept if k.startswith("env.")} == set(
        k for k in whole if k.startswith("env.")
    )  # env=B chose the whole env group: all of it is what the run overrode


def test_results_split_into_headline_metrics_and_one_table(store: Path) -> None:
    """A cell's numbers: the headline ones are metrics, the rest one row of difficulty.json
    under the same keys."""
    cell = {
        "left": 0.5, "right": 1.0, "overall": 0.75, "neither": 0.0, "collision_rate": 0.25,
        "left_ci": (0.1, 0.9), "right_ci": (0.5, 1.0), "overall_ci": (0.4, 0.9),
        "time_gap_mean": 6.0,
        "difficulty": {"gap_mean": 6.0, "collision_before_goal_rate": 0.1, "cue_warmup_rate": 0.0},
        "demos": {"success_rate": 1.0, "difficulty.gap_mean": 5.5},
    }  # fmt: skip
    from tmaze.protocol import cell_metrics

    every = cell_metrics(cell)
    with tracking.stage_run(make_cfg(stage="evaluate"), "evaluate", store) as run:
        run.log_results(every)
    metrics = client().get_run(run.run_id).data.metrics
    assert set(metrics) == {
        "success_left", "success_right", "success_overall", "success_overall_ci_low",
        "success_overall_ci_high", "neither", "collision_rate", "time_gap_mean",
        "difficulty.collision_before_goal_rate",
    }  # fmt: skip
    table = client().load_table(run.experiment_id, "difficulty.json", [run.run_id])
    detail = {k: v for k, v in table.iloc[0].items() if k != "run_id"}
    assert detail == {k: v for k, v in every.items() if k not in metrics}
    assert detail["demos.difficulty.gap_mean"] == 5.5 and detail["success_left_ci_low"] == 0.1


@pytest.mark.slow
def test_a_paper_run_and_its_cells_read_right(tmp_path: Path) -> None:
    """A real ``debug=quick`` paper run tracked to a temporary store: each cell shows at
    most 40 params and 15 metrics, keeps the rest in difficulty.json (equal to its
    tables.json cell), and has its demonstrations and controllers as dataset inputs and its
    pair's model as model input; the paper run lists the datasets of its four pairs."""
    import json

    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    proc = subprocess.run(
        [sys.executable, "-m", "pipelines.paper", "debug=quick", f"hydra.run.dir={tmp_path / 'out'}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
        env={**env, "TQDM_DISABLE": "1", "MLFLOW_TRACKING_URI": uri},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert 'switch the UI to "Model training"' in proc.stdout
    mlflow_client = MlflowClient(uri)
    experiment = mlflow_client.get_experiment_by_name("tmaze").experiment_id
    runs = mlflow_client.search_runs([experiment])
    (paper,) = [r for r in runs if r.data.tags["tmaze.kind"] == "stage"]
    cells = [r for r in runs if r.data.tags["tmaze.kind"] == "cell"]
    assert len(cells) == 8
    tables = json.loads((tmp_path / "out" / "tables.json").read_text())["cells"]
    for cell in cells:
        run = mlflow_client.get_run(cell.info.run_id)
        assert len(run.data.params) <= 40 and len(run.data.metrics) <= 15, cell.info.run_name
        env_name, sensors = run.data.params["env.name"], run.data.params["robot.n_sensors"]
        inputs = {d.dataset.name: [t.value for t in d.tags] for d in run.inputs.dataset_inputs}
        assert inputs == {
            f"demos-{env_name}-s{sensors}": ["training"],
            f"controllers-{env_name}-s{sensors}": ["evaluation"],
        }
        (model,) = run.inputs.model_inputs
        assert mlflow_client.get_logged_model(model.model_id).name.startswith(
            f"{env_name}-s{sensors}-esn-quick-"
        )
        table = mlflow_client.load_table(experiment, "difficulty.json", [cell.info.run_id])
        noise = float(run.data.params["evaluator.sensor_noise"])
        (entry,) = [
            c for c in tables
            if (c["env"], str(c["sensors"]), c["noise"]) == (env_name, sensors, noise)
        ]  # fmt: skip
        assert table["difficulty.gap_sd"][0] == pytest.approx(
            entry["difficulty"]["gap_sd"], nan_ok=True
        )
        assert table["demos.success_rate"][0] == entry["demos"]["success_rate"]
    names = sorted(
        d.dataset.name for d in mlflow_client.get_run(paper.info.run_id).inputs.dataset_inputs
    )
    assert names == sorted(
        f"{p}-{e}-s{n}" for p in ("controllers", "demos") for e in "AB" for n in (3, 7)
    )


@pytest.mark.slow
def test_an_evaluate_run_that_trains_lists_what_it_made(tmp_path: Path) -> None:
    """``evaluate`` with no train run to test trains its own controllers: its Dataset column
    names those demonstrations and controllers, its model input the set it logged, and its
    cell's detail is difficulty.json."""
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "TMAZE_"))}
    proc = subprocess.run(
        [sys.executable, "-m", "pipelines.evaluate", "debug=quick", "robot=sensors3",
         f"hydra.run.dir={tmp_path / 'out'}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
        env={**env, "TQDM_DISABLE": "1", "MLFLOW_TRACKING_URI": uri},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    mlflow_client = MlflowClient(uri)
    experiment = mlflow_client.get_experiment_by_name("tmaze").experiment_id
    (found,) = mlflow_client.search_runs([experiment])
    run = mlflow_client.get_run(found.info.run_id)
    inputs = {d.dataset.name: [t.value for t in d.tags] for d in run.inputs.dataset_inputs}
    assert inputs == {"demos-A-s3": ["training"], "controllers-A-s3": ["evaluation"]}
    (model,) = run.inputs.model_inputs
    assert mlflow_client.get_logged_model(model.model_id).source_run_id == run.info.run_id
    assert len(run.data.metrics) <= 15 and "difficulty.gap_mean" not in run.data.metrics
    table = mlflow_client.load_table(experiment, "difficulty.json", [run.info.run_id])
    assert "difficulty.gap_mean" in table.columns


# --------------------------------------------------------------------------------------------
# Controllers as models


def small_trained(cfg: DictConfig, n: int = 2) -> list:
    """Real trained controllers of ``cfg`` (a small reservoir, few demonstrations)."""
    from tmaze.protocol import train_one

    return [train_one(cfg, r) for r in range(n)]


def quick_cfg(*overrides: str, stage: str = "train") -> DictConfig:
    return make_cfg(
        "model.nodes.reservoir.units=30",
        "demonstrator.n_demos=4",
        "protocol.reservoirs=2",
        "protocol.runs_per_reservoir=2",
        *overrides,
        stage=stage,
    )


def test_a_pairs_controllers_are_one_model_with_each_reservoirs_record(store: Path) -> None:
    cfg = quick_cfg("env=B", "robot=sensors3", "tracking.register=true", "protocol.reservoirs=3")
    trained = small_trained(cfg, n=3)
    with tracking.stage_run(cfg, "train", store) as run:
        logged = run.log_controllers(cfg, trained)
        run.log_metrics({"nrmse_turn": 0.5, "success_mean": 0.25})
    nrmse = [t.metrics["nrmse_turn"] for t in trained]
    best = int(np.argmin(nrmse))
    assert logged.name == f"B-s3-esn-{run.run_id[:8]}"
    assert (logged.reservoirs, logged.best) == (3, best)
    models = client().search_logged_models(experiment_ids=[run.experiment_id])
    assert [m.model_id for m in models] == [logged.model_id]  # one model for the set
    model = models[0]
    assert model.source_run_id == run.run_id
    assert model.params["env.name"] == "B" and model.params["robot.n_sensors"] == "3"
    assert model.params["protocol.reservoirs"] == "3" and model.params["seed"] == "0"
    assert model.params["model.nodes.reservoir.units"] == "30"
    assert "evaluator.sensor_noise" not in model.params  # not what determines it
    assert model.tags["tmaze.reservoirs"] == "3" and model.tags["tmaze.best_reservoir"] == str(best)
    # each reservoir's training metrics, its index as step
    by_step = {(m.key, m.step): m.value for m in model.metrics}
    assert {step for _, step in by_step} == {0, 1, 2}
    for r, item in enumerate(trained):
        for key, value in item.metrics.items():
            assert by_step[key, r] == pytest.approx(value)
    # MLflow records them on the run too; the run's own value comes one step later and stays
    history = client().get_metric_history(run.run_id, "nrmse_turn")
    assert sorted(m.step for m in history) == [0, 1, 2, 3]
    metrics = client().get_run(run.run_id).data.metrics
    assert metrics["nrmse_turn"] == 0.5 and metrics["success_mean"] == 0.25
    assert [m.step for m in client().get_metric_history(run.run_id, "success_mean")] == [0]
    # loaded without running the model's code, verified against the recorded digest
    u = np.random.default_rng(1).random((20, 6))
    loaded = tracking.load_model_controllers(logged.uri)
    assert len(loaded.controllers) == 3 and loaded.best == best
    assert [r["nrmse_turn"] for r in loaded.training] == pytest.approx(nrmse)
    for r, item in enumerate(trained):
        expected = item.controller.run(u)
        np.testing.assert_array_equal(loaded.controllers[r].run(u), expected)
        one = tracking.load_model_controller(logged.uri, reservoir=r)
        np.testing.assert_array_equal(one.run(u), expected)
    default = tracking.load_model_controller(logged.uri)  # the best
    np.testing.assert_array_equal(default.run(u), trained[best].controller.run(u))
    with pytest.raises(ConfigError, match=r"^reservoir: got 3; allowed: best or .* 0\.\.2"):
        tracking.load_model_controller(logged.uri, reservoir=3)
    # nothing in a model is a pickle: code file, YAML, JSON, arrays, the project's source
    folder = Path(model.artifact_location.removeprefix("file://"))
    files = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert {"artifacts/controller/weights.npz", "pyfunc_controller.py", "MLmodel"} <= files
    assert not [f for f in files if f.endswith((".pkl", ".pickle", ".cloudpickle"))]
    requirements = (folder / "requirements.txt").read_text().split()
    assert all("==" in line for line in requirements) and "tmaze" not in requirements
    # registry: one version per set; alias best = the set whose best reservoir is lowest
    version = client().get_model_version_by_alias("tmaze-B-s3-esn", "best")
    assert str(version.version) == logged.registered_version == "1"
    assert version.tags["reservoir"] == str(best)
    assert float(version.tags["nrmse_turn"]) == pytest.approx(nrmse[best])
    by_alias = tracking.load_model_controller("models:/tmaze-B-s3-esn@best")
    np.testing.assert_array_equal(by_alias.run(u), trained[best].controller.run(u))


def test_the_registry_alias_follows_the_best_set(store: Path) -> None:
    """A second set is a second version; the alias moves only to a set whose best
    reservoir trains to a lower nrmse_turn."""
    cfg = quick_cfg("tracking.register=true")
    trained = small_trained(cfg)

    def recorded(factor: float) -> list:  # the same controllers, recorded as worse or better
        return [
            dataclasses.replace(
                t, metrics={**t.metrics, "nrmse_turn": t.metrics["nrmse_turn"] * factor}
            )
            for t in trained
        ]

    def alias() -> str:
        return str(client().get_model_version_by_alias("tmaze-A-s7-esn", "best").version)

    with tracking.stage_run(cfg, "train", store) as run:
        first = run.log_controllers(cfg, trained)
        assert alias() == first.registered_version == "1"
        worse = run.log_controllers(cfg, recorded(2.0))
        assert alias() == "1" and worse.registered_version == "2"
        better = run.log_controllers(cfg, recorded(0.5))
        assert alias() == better.registered_version == "3"
    versions = client().search_model_versions("name = 'tmaze-A-s7-esn'")
    assert sorted(v.source for v in versions) == sorted(m.uri for m in (first, worse, better))


def test_a_logged_set_predicts_each_reservoir_through_mlflow(store: Path) -> None:
    """``mlflow.pyfunc`` runs the model's own code: ``params={"reservoir": i}`` chooses the
    controller, the signature's default is the best one."""
    import mlflow.pyfunc
    import pandas as pd

    cfg = quick_cfg("protocol.reservoirs=3")
    trained = small_trained(cfg, n=3)
    with tracking.stage_run(cfg, "train", store) as run:
        logged = run.log_controllers(cfg, trained)
    pyfunc = mlflow.pyfunc.load_model(logged.uri)
    spec, clip = pyfunc.metadata.get_params_schema().params
    assert (spec.name, spec.default) == ("reservoir", logged.best)
    assert (clip.name, clip.default) == ("clip", False)
    u = np.random.default_rng(3).random((12, 14))
    frame = pd.DataFrame(u, columns=tracking.sensor_columns(7))  # the signature's columns
    for r, item in enumerate(trained):
        expected = item.controller.run(u)
        np.testing.assert_array_equal(pyfunc.predict(frame, params={"reservoir": r}), expected)
    best = trained[logged.best].controller.run(u)
    np.testing.assert_array_equal(pyfunc.predict(frame), best)
    with pytest.raises(ConfigError, match=r"^reservoir: got 7"):
        pyfunc.predict(frame, params={"reservoir": 7})


def test_a_logged_set_names_its_columns_and_says_it_does_not_clip(store: Path) -> None:
    """The signature names distance and colour per sensor in, turn and speed out; the
    commands are the readout's unless ``clip`` is asked for, which clips them as the closed
    loop does (:func:`tmaze.sim.robot.sanitize_commands`)."""
    import mlflow.pyfunc
    import pandas as pd
    from mlflow.models import Model

    from tmaze.sim.robot import sanitize_commands

    cfg = quick_cfg("robot=sensors3")
    trained = small_trained(cfg, n=1)
    with tracking.stage_run(cfg, "train", store) as run:
        logged = run.log_controllers(cfg, trained)
    folder = client().get_logged_model(logged.model_id).artifact_location
    mlmodel = Model.load(str(Path(folder.removeprefix("file://")) / "MLmodel"))
    assert mlmodel.signature.inputs.input_names() == [
        "dist_0", "dist_1", "dist_2", "colour_0", "colour_1", "colour_2"
    ]  # fmt: skip
    assert mlmodel.signature.outputs.input_names() == ["turn_deg", "speed_du"]
    assert mlmodel.metadata["limits"] == {
        "turn_deg": [-cfg.robot.max_turn_deg, cfg.robot.max_turn_deg],
        "speed_du": [cfg.robot.min_speed, cfg.robot.max_speed],
    }
    assert mlmodel.metadata["clipped"].startswith("not by default")
    description = client().get_logged_model(logged.model_id).tags["mlflow.note.content"]
    assert "not clipped to the robot's limits unless" in description
    pyfunc = mlflow.pyfunc.load_model(logged.uri)
    # inputs far outside [0, 1] drive the readout past the actuator limits
    u = pd.DataFrame(
        np.random.default_rng(5).normal(0, 40, (50, 6)),
        columns=mlmodel.signature.inputs.input_names(),
    )
    raw = trained[0].controller.run(u.to_numpy())
    assert np.abs(raw[:, 0]).max() > cfg.robot.max_turn_deg  # the test means something
    out = pyfunc.predict(u)
    assert list(out.columns) == ["turn_deg", "speed_du"]
    np.testing.assert_array_equal(out.to_numpy(), raw)
    clipped = pyfunc.predict(u, params={"clip": True})
    np.testing.assert_array_equal(clipped.to_numpy(), sanitize_commands(cfg.robot, raw))


def test_models_of_another_input_width_keep_their_own_signature_and_identity(
    store: Path,
) -> None:
    """One process reuses one saved model folder for every controller set it logs; each
    model must still describe itself: its input width, its id, its own controllers."""
    from mlflow.models import Model

    IDENTITY = ("model_id", "model_uuid", "run_id", "artifact_path", "utc_time_created")
    widths = {"sensors3": 6, "sensors7": 14}
    with tracking.stage_run(quick_cfg(), "train", store) as run:
        logged = {
            robot: run.log_controllers(cfg, small_trained(cfg))
            for robot in widths
            for cfg in [quick_cfg(f"robot={robot}")]
        }
    described = {}
    for robot, entry in logged.items():
        folder = client().get_logged_model(entry.model_id).artifact_location
        model = Model.load(str(Path(folder.removeprefix("file://")) / "MLmodel"))
        assert model.model_id == entry.model_id and model.run_id == run.run_id
        assert len(model.signature.inputs.input_names()) == widths[robot]
        assert model.signature.outputs.input_names() == ["turn_deg", "speed_du"]
        assert model.signature.params.params[0].default == entry.best
        assert model.metadata["limits"]["turn_deg"][1] == 15.0
        artifact = model.flavors["python_function"]["artifacts"]["controller"]
        assert artifact["path"] == "artifacts/controller"
        loaded = tracking.load_model_controllers(entry.uri)
        assert [c.n_inputs for c in loaded.controllers] == [widths[robot]] * 2
        record = model.to_dict()
        for key in (*IDENTITY, "signature", "model_size_bytes", "metadata"):
            record.pop(key, None)
        record["flavors"]["python_function"]["artifacts"]["controller"].pop("uri")
        described[entry.model_id] = record
    # beyond identity, signature and size, the MLmodels are one and the same
    first, *others = described.values()
    assert all(other == first for other in others)


@pytest.mark.slow
def test_a_logged_controller_loads_where_tmaze_is_not_installed(store: Path) -> None:
    cfg = quick_cfg()
    trained = small_trained(cfg, n=1)
    with tracking.stage_run(cfg, "train", store) as run:
        entry = run.log_controllers(cfg, trained)
    model = client().get_logged_model(entry.model_id)
    folder = model.artifact_location.removeprefix("file://")
    u = np.random.default_rng(2).random((15, 14))
    np.save(store / "u.npy", u)
    site = next(p for p in sys.path if p.endswith("site-packages"))
    # -S: no .pth files, so neither the editable install nor any other tmaze is importable
    code = textwrap.dedent(
        f"""
        import sys; sys.path.append({site!r})
        try:
            import tmaze
            raise SystemExit("tmaze importable before loading")
        except ImportError:
            pass
        import numpy as np, mlflow.pyfunc
        model = mlflow.pyfunc.load_model({folder!r})
        import pandas as pd
        names = model.metadata.get_input_schema().input_names()
        np.save("out.npy", model.predict(pd.DataFrame(np.load("u.npy"), columns=names)))
        import tmaze
        assert tmaze.__file__.startswith({folder!r}), tmaze.__file__
        """
    )
    subprocess.run([sys.executable, "-S", "-c", code], cwd=store, check=True, timeout=300)
    np.testing.assert_array_equal(np.load(store / "out.npy"), trained[0].controller.run(u))


def test_code_paths_carry_custom_nodes() -> None:
    cfg = make_cfg("model=esn")
    OmegaConf.set_struct(cfg, False)
    cfg.model.nodes["double"] = {"_target_": "tests.test_batched.Doubler"}
    from tmaze.tracking.models import code_paths

    paths = code_paths(cfg.model)
    package = Path(paths[0])  # the loader's code: the modules it imports, not the simulator
    files = {p.relative_to(package).as_posix() for p in package.rglob("*.py")}
    assert {"__init__.py", "models/store.py", "models/graph.py", "products.py"} <= files
    assert not [f for f in files if f.startswith("sim/")]
    assert str(ROOT / "tests") in paths


# --------------------------------------------------------------------------------------------
# Provenance: products, upstream look-up, lineage


def _finished_train(cfg: DictConfig, out: Path, demos_run: str | None = None) -> str:
    """A real finished train run of ``cfg`` with its controllers product (tiny controllers)."""
    from tmaze.products import manifest_sha256
    from tmaze.stages import load_demos_input, train

    with tracking.stage_run(
        cfg, "train", out, consumes={"demos": load_demos_input}, produces="controllers"
    ) as run:
        train(cfg, run.inputs["demos"], out, progress=False)
        run.log_product("controllers", out / "controllers", manifest_sha256(out / "controllers"))
    return run.run_id


def test_the_controller_hash_covers_reservoirs_and_inputs(store: Path) -> None:
    three = quick_cfg("protocol.reservoirs=3")
    run_id = _finished_train(three, store / "train3")
    evaluate3 = quick_cfg("protocol.reservoirs=3", stage="evaluate")
    evaluate10 = quick_cfg("protocol.reservoirs=10", stage="evaluate")
    experiment = tracking.configure(three.tracking).experiment_id
    found = tracking.resolve_inputs(evaluate3, ["controllers"], experiment)["controllers"]
    assert found is not None and found.run_id == run_id
    # a 3-reservoir train is never what a 10-reservoir evaluate tests
    assert tracking.resolve_inputs(evaluate10, ["controllers"], experiment) == {"controllers": None}
    tags = client().get_run(run_id).data.tags
    assert tags["tmaze.input.demos"] == "none"  # it collected its own demonstrations
    assert tags["tmaze.sha256.controllers"]


def test_explicit_inputs_enter_the_hash_and_the_lineage(store: Path) -> None:
    from tmaze.products import manifest_sha256
    from tmaze.stages import demonstrate

    demo_cfg = quick_cfg("env=B", stage="demonstrate")
    with tracking.stage_run(demo_cfg, "demonstrate", store / "demo", produces="demos") as demo_run:
        demonstrate(demo_cfg, store / "demo", progress=False)
        folder = store / "demo" / "demos"
        demo_run.log_product("demos", folder, manifest_sha256(folder))
    # an env-A train fed an env-B dataset is refused before any run exists
    foreign = quick_cfg(f"inputs.demos={demo_run.run_id}")
    experiment = tracking.configure(foreign.tracking).experiment_id
    before = len(all_runs(experiment))
    with pytest.raises(ProductError, match="steps"):
        _finished_train(foreign, store / "foreign")
    assert len(all_runs(experiment)) == before
    # env B with that dataset: a product hash of its own, and the lineage says where from
    named = quick_cfg("env=B", f"inputs.demos={demo_run.run_id}")
    run_id = _finished_train(named, store / "named")
    data = client().get_run(run_id)
    assert data.data.tags["tmaze.input.demos"] == demo_run.run_id
    plain = quick_cfg("env=B")
    assert (
        provenance.product_hash(plain, tracking.CONTROLLERS, {"demos": None})
        != (data.data.tags["tmaze.product.controllers"])
    )
    datasets = {d.dataset.name: d for d in data.inputs.dataset_inputs}
    assert [t.value for t in datasets["demos-B-s7"].tags] == ["training"]
    assert datasets["demos-B-s7"].dataset.digest == manifest_sha256(folder)[:16]
    produced = client().get_run(demo_run.run_id).inputs.dataset_inputs
    assert [d.dataset.digest for d in produced] == [manifest_sha256(folder)[:16]]


def test_lookup_stays_in_the_experiment_explicit_ids_go_anywhere(
    store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    planted_cfg = quick_cfg("study=elsewhere")
    planted = _finished_train(planted_cfg, store / "planted")
    mine = quick_cfg(stage="evaluate")
    experiment = tracking.configure(mine.tracking).experiment_id
    # same product hash, same code version, other experiment: never picked up
    assert tracking.resolve_inputs(mine, ["controllers"], experiment) == {"controllers": None}
    named = quick_cfg(f"inputs.controllers={planted}", stage="evaluate")
    found = tracking.resolve_inputs(named, ["controllers"], experiment)["controllers"]
    assert found.run_id == planted and found.explicit
    with pytest.raises(ProductError, match="neither an existing path nor a run"):
        tracking.resolve_inputs(
            quick_cfg("inputs.controllers=nope", stage="evaluate"), ["controllers"], experiment
        )


@pytest.mark.parametrize(
    "plant", ["pickle", "truncate", pytest.param("swap", marks=pytest.mark.slow)]
)
def test_planted_store_artifacts_never_load(store: Path, plant: str) -> None:
    """Controllers replaced inside the store after the run finished: refused before any run."""
    from tmaze.stages import load_controllers_input

    cfg = quick_cfg()
    run_id = _finished_train(cfg, store / "train")
    artifacts = Path(client().get_run(run_id).info.artifact_uri.removeprefix("file://"))
    weights = artifacts / "controllers" / "weights.npz"
    canary = store / "pwned"
    if plant == "pickle":

        class Payload:
            def __reduce__(self):
                return (os.system, (f"touch {canary}",))

        weights.write_bytes(pickle.dumps(Payload()))
    elif plant == "truncate":
        weights.write_bytes(weights.read_bytes()[:1000])
    else:  # a self-consistent product of other controllers, manifest and all
        other = quick_cfg("seed=5")
        _finished_train(other, store / "other")
        for name in ("weights.npz", "manifest.json"):
            (artifacts / "controllers" / name).write_bytes(
                (store / "other" / "controllers" / name).read_bytes()
            )
    evaluate = quick_cfg(stage="evaluate")
    experiment = tracking.configure(cfg.tracking).experiment_id
    before = len(all_runs(experiment))
    with pytest.raises(ProductError, match="sha256"):
        with tracking.stage_run(
            evaluate,
            "evaluate",
            store / "evaluate",
            consumes={"controllers": load_controllers_input},
        ):
            pytest.fail("a planted product reached the stage")
    assert not canary.exists()
    assert len(all_runs(experiment)) == before


# --------------------------------------------------------------------------------------------
# Faults: dead processes, damaged or read-only stores, unreachable servers


HOLDER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {root!r})
    from tests.conftest import compose_config
    from tmaze import tracking
    cfg = compose_config("demonstrate", [])
    with tracking.stage_run(cfg, "demonstrate", None) as run:
        print(run.run_id, flush=True)
        time.sleep(120)
    """
)


def _start_holder(store: Path) -> tuple[subprocess.Popen, str]:
    script = store / "holder.py"
    script.write_text(HOLDER.format(root=str(ROOT)))
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=store,
    )
    run_id = proc.stdout.readline().strip()  # type: ignore[union-attr]
    assert run_id, "the child did not start a run"
    return proc, run_id


@pytest.mark.slow
def test_sigterm_ends_run_killed(store: Path) -> None:
    proc, run_id = _start_holder(store)
    try:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        proc.kill()
    tracking.configure(make_cfg().tracking)
    data = client().get_run(run_id)
    assert data.info.status == "KILLED"
    assert data.info.end_time is not None


def test_a_sigkilled_run_is_ended_killed_by_the_next_start(store: Path) -> None:
    proc, run_id = _start_holder(store)
    proc.kill()
    proc.wait(timeout=30)
    tracking.configure(make_cfg().tracking)
    assert client().get_run(run_id).info.status == "RUNNING"  # nothing could end it
    with tracking.stage_run(make_cfg("seed=1"), "demonstrate", store):
        pass
    data = client().get_run(run_id)
    assert data.info.status == "KILLED"
    assert f"process {proc.pid}" in data.data.tags["tmaze.killed_reason"]


@pytest.mark.slow
def test_a_run_of_a_live_process_is_left_alone(store: Path) -> None:
    proc, run_id = _start_holder(store)
    try:
        experiment = tracking.configure(make_cfg().tracking).experiment_id
        assert tracking.reap_dead_runs(experiment) == []
        assert client().get_run(run_id).info.status == "RUNNING"
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def _store_with_a_run(store: Path) -> Path:
    with tracking.stage_run(make_cfg(), "demonstrate", store):
        pass
    return store / "mlruns" / "mlflow.db"


@pytest.mark.parametrize("damage", ["emptied", "deleted", "header", "pages"])
def test_a_damaged_store_is_refused_not_replaced(store: Path, damage: str) -> None:
    db = _store_with_a_run(store)
    with sqlite3.connect(db) as con:  # fold the write-ahead log in, as a closed store has it
        con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    size = db.stat().st_size
    if damage == "emptied":
        db.write_bytes(b"")
    elif damage == "deleted":
        db.unlink()
        (store / "mlruns" / ".mlflow.db.tmaze").unlink()  # the run folders still tell
    else:
        offset = 0 if damage == "header" else size // 2
        with open(db, "r+b") as handle:
            handle.seek(offset)
            handle.write(np.random.default_rng(0).bytes(8192))
    if damage in ("header", "pages"):  # in place: what a new process finds, checked again
        tracking.store.forget_opened_stores()
    with pytest.raises(tracking.StoreError) as err:
        tracking.configure(make_cfg().tracking)
    assert "\n" not in str(err.value) and str(db) in str(err.value)
    assert not db.exists() or db.stat().st_size in (0, max(size, 8192 + size // 2), size)


@pytest.mark.slow
def test_a_store_locked_past_the_busy_timeout_starts_no_run(store: Path) -> None:
    """Another process holding the SQLite write lock (beyond MLflow's ~20 s busy timeout)
    was an MlflowException traceback from create_run; it is a StoreError, so the stage says
    one line and leaves neither a run nor a folder."""
    db = _store_with_a_run(store)
    holder = sqlite3.connect(db, timeout=1, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        with pytest.raises(tracking.StoreError, match="cannot create the stage's run") as err:
            with tracking.stage_run(make_cfg("seed=3"), "demonstrate", store):
                pytest.fail("a run started on a locked store")
        assert "\n" not in str(err.value)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    with sqlite3.connect(db) as con:
        assert con.execute("select status from runs").fetchall() == [("FINISHED",)]


@pytest.mark.slow
def test_a_read_only_store_serves_reuse(store: Path) -> None:
    if (
        shutil.which("unshare") is None
        or subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode
    ):
        pytest.skip("needs a mount namespace to mount the store read-only")
    with tracking.stage_run(make_cfg(), "demonstrate", store) as first:
        first.log_metrics({"steps_mean": 25.0})
    code = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from tests.conftest import compose_config
        from tmaze import tracking
        with tracking.stage_run(compose_config("demonstrate", []), "demonstrate", None) as run:
            assert run.reused and run.metrics() == {{"steps_mean": 25.0}}, run
            assert run.store.read_only
        try:
            with tracking.stage_run(compose_config("demonstrate", ["seed=4"]), "demonstrate", None):
                pass
        except tracking.StoreError as err:
            print(err)
        """
    )
    mlruns = store / "mlruns"
    # a read-only mount of the store (as root, file modes would not stop a write)
    shell = f'mount --bind {mlruns} {mlruns} && mount -o remount,bind,ro {mlruns} && exec "$@"'
    proc = subprocess.run(
        ["unshare", "-m", "sh", "-c", shell, "-", sys.executable, "-c", code],
        cwd=store,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[:3000]
    assert "is read-only and holds no finished demonstrate run" in proc.stdout
    assert len(all_runs(first.experiment_id)) == 1


def test_an_unreachable_server_is_one_line_within_ten_seconds(store: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens there once closed
    cfg = make_cfg("tracking=server", f"tracking.uri=http://u:pw@127.0.0.1:{port}")
    start = time.monotonic()
    with pytest.raises(tracking.StoreError) as err:
        tracking.configure(cfg.tracking)
    assert time.monotonic() - start < 10
    assert "no MLflow server answers" in str(err.value) and "pw" not in str(err.value)


# --------------------------------------------------------------------------------------------
# The sweep callback, driven in-process the way Hydra's basic launcher drives it


def _sweep_config(*overrides: str) -> DictConfig:
    from hydra import compose, initialize_config_dir

    from tmaze.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("demonstrate", return_hydra_config=True)
    OmegaConf.set_struct(cfg, False)
    cfg.hydra.overrides.task = list(overrides)  # what Hydra records for `-m <overrides>`
    return cfg


def _job(num: int, overrides: list[str], out: Path) -> DictConfig:
    return OmegaConf.create(
        {
            "hydra": {
                "job": {"num": num},
                "runtime": {"output_dir": str(out)},
                "overrides": {"task": overrides},
            }
        }
    )


def test_sweep_callback_records_jobs_and_fails_with_the_reasons(store: Path) -> None:
    from hydra.core.utils import JobReturn, JobStatus
    from hydra.utils import instantiate

    sweep_cfg = _sweep_config("env=A,B", "robot=sensors3,sensors7")
    callback = instantiate(sweep_cfg.hydra.callbacks.mlflow)
    assert isinstance(callback, tracking.MLflowSweepCallback) and callback.blas_threads == 1
    previous = signal.getsignal(signal.SIGINT)
    callback.on_multirun_start(config=sweep_cfg)
    parent = callback.parent_run_id
    assert callback.expected_jobs == 4
    assert os.environ[tracking.PARENT_RUN_ENV] == parent
    jobs = [("A", "sensors3", None), ("B", "sensors7", RuntimeError("job exploded"))]
    for num, (env, robot, error) in enumerate(jobs):
        overrides = [f"env={env}", f"robot={robot}"]
        out = store / f"job{num}"
        callback.on_job_start(config=_job(num, overrides, out))
        ret = JobReturn(overrides=overrides)
        try:
            with tracking.stage_run(make_cfg(*overrides), "evaluate", out) as run:
                if error is not None:
                    raise error
                run.log_metrics({"success_left": 0.9, "success_right": 0.8})
            ret.status, ret.return_value = JobStatus.COMPLETED, 0.85
        except RuntimeError as exc:
            ret.status, ret.return_value = JobStatus.FAILED, exc
        callback.on_job_end(config=_job(num, overrides, out), job_return=ret)
    # job 2 starts and its worker dies; job 3 never starts (a launcher that gave up)
    callback.on_job_start(config=_job(2, ["env=B", "robot=sensors3"], store / "job2"))
    callback.on_multirun_end(config=sweep_cfg)
    callback.on_multirun_end(config=sweep_cfg)  # idempotent (and the atexit hook is gone)
    assert signal.getsignal(signal.SIGINT) is previous
    assert tracking.PARENT_RUN_ENV not in os.environ

    data = client().get_run(parent)
    assert data.info.status == "FAILED"
    assert data.data.tags["tmaze.kind"] == "sweep"
    reasons = data.data.tags["tmaze.failed_jobs"].splitlines()
    assert reasons == [
        "1: env=B robot=sensors7 -> RuntimeError: job exploded",
        "2: env=B robot=sensors3 -> killed: its process ended without reporting",
        "1 of 4 jobs never started (the launcher failed or was killed)",
    ]
    assert data.data.params["env"] == '["A", "B"]'
    assert data.data.params["robot"] == '["sensors3", "sensors7"]'
    assert data.data.metrics["sweep_jobs"] == 3 and data.data.metrics["sweep_jobs_failed"] == 2
    children = client().search_runs(
        [data.info.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{parent}'"
    )
    assert sorted(c.info.status for c in children) == ["FAILED", "FINISHED"]
    table = client().load_table(data.info.experiment_id, "sweep_summary.json", [parent])
    assert list(table["env"]) == ["A", "B", "B"]
    assert list(table["status"]) == ["FINISHED", "FAILED", "KILLED"]  # as the runs ended
    assert table["success_left"][0] == 0.9
    assert list(table["success"][:1]) == [0.85]  # the job's return: no objective recorded
    assert set(table["run_id"][:2]) == {c.info.run_id for c in children}
    png = tracking.download_artifact(parent, "sweep_success.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    assert data.data.tags["tmaze.best_job"] == "0"
    assert data.data.tags["tmaze.best_run_id"] == table["run_id"][0]
    # the per-job tags the jobs reported through are gone: the summary holds them
    assert not [k for k in data.data.tags if k.startswith("job.")]
    assert list(table["overrides"]) == [
        "env=A robot=sensors3",
        "env=B robot=sensors7",
        "env=B robot=sensors3",
    ]
    assert list(table["job_status"]) == ["COMPLETED", "FAILED", ""]
    assert table["error"][1] == "RuntimeError: job exploded"
    from tmaze.tracking.results import sweep_jobs

    jobs = sweep_jobs(client(), data)
    assert [(j["num"], j["status"], j["overrides"]) for j in jobs] == [
        ("0", "COMPLETED", "env=A robot=sensors3"),
        ("1", "FAILED", "env=B robot=sensors7"),
        ("2", "", "env=B robot=sensors3"),
    ]
    assert jobs[0]["run_id"] == table["run_id"][0] and jobs[0]["reused"] == "false"


def test_a_sweep_whose_jobs_never_start_fails(store: Path) -> None:
    from hydra.utils import instantiate

    sweep_cfg = _sweep_config("env=A,B")
    callback = instantiate(sweep_cfg.hydra.callbacks.mlflow)
    callback.on_multirun_start(config=sweep_cfg)
    callback._finalise()  # what the atexit hook does after a launcher crashed
    data = client().get_run(callback.parent_run_id)
    assert data.info.status == "FAILED"
    assert data.data.tags["tmaze.failed_jobs"] == (
        "2 of 2 jobs never started (the launcher failed or was killed)"
    )


# --------------------------------------------------------------------------------------------
# Concurrency and servers


#: How long one worker of the parallel test may take [s] (about 50 s for all 8 on two cores).
_PARALLEL_WORKER_TIMEOUT_S = 400

#: One process of the parallel test: log a run with many params and metrics to the store of
#: its working directory; print its run id and the "database is locked" warnings it saw.
_PARALLEL_WORKER = """
import faulthandler, json, logging, sys
# A worker stuck this long prints where it is and exits, so the test fails with that stack.
faulthandler.dump_traceback_later(float(sys.argv[2]), exit=True)
from tmaze import tracking
from tmaze.app import compose_config
messages = []
class Grab(logging.Handler):
    def emit(self, record):
        messages.append(record.getMessage())
logging.getLogger().addHandler(Grab(level=logging.WARNING))
cfg = compose_config("demonstrate", [f"seed={sys.argv[1]}", "tracking=sqlite"])
with tracking.stage_run(cfg, "demonstrate", None) as run:
    for step in range(10):
        run.log_metrics({f"m{i}": float(i * step) for i in range(30)}, step=step)
    run.log_table([{"seed": int(sys.argv[1])}], "t.json")
print(json.dumps([run.run_id, [m for m in messages if "locked" in m.lower()]]))
"""


@pytest.mark.slow
def test_eight_parallel_processes_lose_no_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import json

    # A fresh store: the eight processes are also the first to touch the database.
    monkeypatch.chdir(tmp_path)
    # Eight interpreters of their own, not workers spawned from this pytest process: in CI
    # the spawned workers of a long session, sent this module by reference, once found no
    # tmaze.models.user_code, once no config, and once hung; what they inherit from the
    # session is not what this test is about.
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in (tracking.PARENT_RUN_ENV, "MLFLOW_TRACKING_URI")
    }
    env["PYTHONPATH"] = str(ROOT)
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _PARALLEL_WORKER, str(seed), str(_PARALLEL_WORKER_TIMEOUT_S)],
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for seed in range(8)
    ]
    results = []
    try:
        for proc in procs:
            out, err = proc.communicate(timeout=_PARALLEL_WORKER_TIMEOUT_S + 60)
            assert proc.returncode == 0, err[-3000:]
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for proc in procs:
            proc.kill()
    run_ids = {run_id for run_id, _ in results}
    assert len(run_ids) == 8
    assert [locked for _, locked in results] == [[]] * 8
    experiment_id = tracking.configure(make_cfg("tracking=sqlite").tracking).experiment_id
    runs = all_runs(experiment_id)
    assert {r.info.run_id for r in runs} == run_ids
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert all(len(r.data.metrics) == 30 for r in runs)
    assert client().search_runs(["0"]) == []  # nothing went to "Default"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_tracking_server(store: Path, tmp_path: Path) -> None:
    import urllib.request

    port = _free_port()
    mlflow_bin = Path(sys.executable).with_name("mlflow")
    server = subprocess.Popen(
        [
            str(mlflow_bin),
            "server",
            "--backend-store-uri",
            f"sqlite:///{tmp_path / 'server.db'}",
            "--artifacts-destination",
            str(tmp_path / "server-artifacts"),
            "--workers",
            "1",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its gunicorn/uvicorn children die with the group
    )
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2):
                    break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    pytest.fail("mlflow server did not come up within 90 s")
                time.sleep(0.5)
        cfg = make_cfg("tracking=server", f"tracking.uri=http://127.0.0.1:{port}")
        with tracking.stage_run(cfg, "demonstrate", None) as run:
            run.log_metrics({"steps_mean": 25.5})
            run.log_table([{"a": 1}], "t.json")
        data = client().get_run(run.run_id)
        assert data.info.status == "FINISHED"
        assert data.data.metrics == {"steps_mean": 25.5}
        assert data.data.params["env.name"] == "A"
        assert (tmp_path / "server.db").is_file()
        assert run.artifact_path("config.yaml").read_text().startswith("stage: demonstrate")
        with tracking.stage_run(cfg, "demonstrate", None) as again:
            assert again.reused and again.run_id == run.run_id
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=20)


# -- issue 19, item 3: reuse says what it uses, and whose ------------------------------------


def _written_by(run_id: str, user: str) -> None:
    """Make ``run_id`` look written by ``user`` (what anyone who can write the store can do)."""
    client().set_tag(run_id, "mlflow.user", user)


def test_implicit_lookup_and_reuse_take_only_the_current_users_runs(store: Path) -> None:
    from tmaze.stages import load_demos_input

    cfg = quick_cfg()
    theirs = _finished_train(cfg, store / "theirs")
    experiment = tracking.configure(cfg.tracking).experiment_id
    evaluate = quick_cfg(stage="evaluate")
    found = tracking.resolve_inputs(evaluate, ["controllers"], experiment)["controllers"]
    assert found is not None and found.run_id == theirs  # mine: found
    with tracking.stage_run(
        cfg, "train", store / "mine", consumes={"demos": load_demos_input}
    ) as mine:
        assert mine.reused and mine.run_id == theirs  # and reused
    _written_by(theirs, "mallory")
    # the same run written by someone else: never picked up unasked ...
    assert tracking.resolve_inputs(evaluate, ["controllers"], experiment) == {"controllers": None}
    with tracking.stage_run(
        cfg, "train", store / "again", consumes={"demos": load_demos_input}
    ) as again:
        assert not again.reused  # ... nor reused as this stage's own result
    # ... but used when named, and then it says whose it is
    named = quick_cfg(f"inputs.controllers={theirs}", stage="evaluate")
    found = tracking.resolve_inputs(named, ["controllers"], experiment)["controllers"]
    assert found.run_id == theirs and found.explicit
    assert found.origin.startswith(f"run {theirs} (named by inputs.controllers) of experiment ")
    assert found.origin.endswith(" UTC by mallory")


def test_every_upstream_run_is_printed_and_recorded_on_the_consuming_run(
    store: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import logging

    from tmaze.app import report
    from tmaze.stages import load_controllers_input

    cfg = quick_cfg()
    upstream = _finished_train(cfg, store / "train")
    me = provenance.current_user()
    evaluate = quick_cfg(stage="evaluate")
    with caplog.at_level(logging.INFO, logger="tmaze.tracking.runs"):
        with tracking.stage_run(
            evaluate, "evaluate", store / "eval", consumes={"controllers": load_controllers_input}
        ) as run:
            pass
    origin = run.upstream["controllers"].origin
    assert origin.startswith(f"run {upstream} (the latest matching run of yours) of experiment ")
    assert re.search(r", started \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC by ", origin), origin
    assert origin.endswith(f" by {me}")
    assert f"inputs.controllers: {origin}" in caplog.text  # printed when it is chosen
    assert f"input:      controllers: {origin}" in report("evaluate", store, run, "")
    tags = client().get_run(run.run_id).data.tags
    assert tags["tmaze.input_run.controllers"] == origin  # recorded on the consuming run
    assert tracking.read_run_record(store / "eval")["inputs"] == {"controllers": origin}
    # a reused run says which run it is and whose
    from tmaze.stages import load_demos_input

    with tracking.stage_run(
        cfg, "train", store / "reuse", consumes={"demos": load_demos_input}
    ) as reused:
        assert reused.reused and reused.run_id == upstream
    assert reused.origin.startswith(f"run {upstream} (the finished run of this config, yours)")
    assert f"reused:     {reused.origin}" in report("train", store, reused, "")
    assert tracking.read_run_record(store / "reuse")["origin"] == reused.origin


def test_a_user_name_with_a_quote_is_matched_exactly(store: Path) -> None:
    cfg = make_cfg()
    with tracking.stage_run(cfg, "demonstrate", store) as run:
        pass
    _written_by(run.run_id, "o'brien")
    experiment = run.experiment_id
    tags = {"tmaze.kind": "stage", "tmaze.stage": "demonstrate"}
    assert [r.info.run_id for r in provenance.find_runs([experiment], tags, user="o'brien")] == [
        run.run_id
    ]
    assert provenance.find_runs([experiment], tags, user="o'brie") == []
    assert provenance.find_runs([experiment], tags, user=provenance.current_user()) == []


def test_with_a_signing_key_only_signed_products_are_picked_up(
    store: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TMAZE_TEST_SIGN_KEY", "s3cret-key")
    signed = "tracking.sign_key_env=TMAZE_TEST_SIGN_KEY"
    run_id = _finished_train(quick_cfg(signed), store / "signed")
    tags = client().get_run(run_id).data.tags
    assert len(tags["tmaze.hmac.controllers"]) == 64
    assert "s3cret-key" not in str(tags)  # the key never reaches the store
    evaluate = quick_cfg(signed, stage="evaluate")
    experiment = tracking.configure(evaluate.tracking).experiment_id
    found = tracking.resolve_inputs(evaluate, ["controllers"], experiment)["controllers"]
    assert found.run_id == run_id and "signature verified" in found.origin
    # a run whose signature does not verify (planted, or signed with another key) is not taken
    client().set_tag(run_id, "tmaze.hmac.controllers", "0" * 64)
    assert tracking.resolve_inputs(evaluate, ["controllers"], experiment) == {"controllers": None}
    monkeypatch.setenv("TMAZE_TEST_SIGN_KEY", "another-key")
    client().set_tag(run_id, "tmaze.hmac.controllers", tags["tmaze.hmac.controllers"])
    assert tracking.resolve_inputs(evaluate, ["controllers"], experiment) == {"controllers": None}
    # without a key, the same run is found as before
    plain = quick_cfg(stage="evaluate")
    assert tracking.resolve_inputs(plain, ["controllers"], experiment)["controllers"] is not None
    # named explicitly, an unverified run is refused too; a verified one says so
    named = quick_cfg(signed, f"inputs.controllers={run_id}", stage="evaluate")
    with pytest.raises(ProductError, match=r"is not signed with the key of tracking.sign_key_env"):
        tracking.resolve_inputs(named, ["controllers"], experiment)
    monkeypatch.setenv("TMAZE_TEST_SIGN_KEY", "s3cret-key")
    found = tracking.resolve_inputs(named, ["controllers"], experiment)["controllers"]
    assert found.run_id == run_id and "signature verified" in found.origin


def test_a_signing_key_variable_must_be_set(monkeypatch: pytest.MonkeyPatch) -> None:
    from tmaze.config import validate

    monkeypatch.delenv("TMAZE_TEST_SIGN_KEY", raising=False)
    with pytest.raises(ConfigError, match=r"^tracking\.sign_key_env: got 'TMAZE_TEST_SIGN_KEY'"):
        validate(make_cfg("tracking.sign_key_env=TMAZE_TEST_SIGN_KEY"))
    with pytest.raises(ConfigError, match=r"^tracking\.sign_key_env: got 'not a name'"):
        validate(make_cfg("tracking.sign_key_env='not a name'"))
