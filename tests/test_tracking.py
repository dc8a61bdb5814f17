"""Tracking against a real SQLite MLflow store in a temporary directory (no mocks of MLflow)."""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig, OmegaConf

from tmaze import tracking
from tmaze.config import register_configs

CONF_DIR = str(Path(__file__).resolve().parents[1] / "conf")


def make_cfg(*overrides: str) -> DictConfig:
    """The real composed ``demonstrate`` config (outside Hydra's app: no ``hydra`` node)."""
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("demonstrate", overrides=list(overrides))


@pytest.fixture
def store(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh working directory: the store is ``<tmp>/mlruns/mlflow.db``."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(tracking.PARENT_RUN_ENV, raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    return tmp_path


def client():
    from mlflow.tracking import MlflowClient

    return MlflowClient()


def all_runs(experiment_id: str) -> list:
    return client().search_runs([experiment_id], max_results=1000)


def test_import_does_not_import_mlflow() -> None:
    code = "import sys, tmaze.tracking; assert 'mlflow' not in sys.modules, 'mlflow imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_configure_creates_store_and_experiment(store: Path) -> None:
    cfg = make_cfg()
    assert tracking.configure(OmegaConf.merge(cfg.tracking, {"enabled": False})) is None
    experiment_id = tracking.configure(cfg.tracking)
    assert (store / "mlruns" / "mlflow.db").is_file()
    experiment = client().get_experiment(experiment_id)
    assert experiment.name == "tmaze"
    assert Path(experiment.artifact_location.removeprefix("file://")) == (
        store / "mlruns" / "artifacts" / "tmaze"
    )
    assert tracking.configure(cfg.tracking) == experiment_id
    import mlflow

    assert mlflow.get_tracking_uri() == f"sqlite:///{store / 'mlruns' / 'mlflow.db'}"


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


def test_stage_run_logs_flattened_params_tags_and_config(store: Path) -> None:
    cfg = make_cfg("env=B", "robot=sensors3")
    OmegaConf.set_struct(cfg, False)
    cfg.experiment = "best"
    cfg.debug = {f"k{i}": i for i in range(150)}  # > 100 params: several log_batch calls
    cfg.sweep = {"long": "x" * 7000}  # > MLflow's 6000-character param limit
    with tracking.stage_run(cfg, "demonstrate", store) as run:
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
    assert params["tracking.uri"] == "sqlite:///mlruns/mlflow.db"
    assert 5000 < len(params["sweep.long"]) <= 6000
    assert len(params) == len(tracking.flatten_config(cfg))
    assert tags["tmaze.stage"] == "demonstrate"
    assert tags["tmaze.config_hash"] == tracking.config_hash(cfg)
    commit, dirty, version = tracking.code_version()
    assert tags["tmaze.git_commit"] == commit and len(commit) == 40
    assert tags["tmaze.git_dirty"] == str(dirty).lower()
    assert tags["tmaze.code_version"] == version
    assert tags["tmaze.experiment"] == "best"
    for pkg in ("reservoirpy", "numpy", "pymunk", "mlflow", "hydra-core"):
        assert tags[f"tmaze.version.{pkg}"][0].isdigit()
    assert data.data.metrics == {"steps_mean": 34.9, "steps sd _1_": 1.5}
    config = tracking.download_artifact(run.run_id, "config.yaml").read_text()
    assert OmegaConf.create(config).env.name == "B"


def test_reuse_same_hash_and_force_recomputes(store: Path) -> None:
    cfg = make_cfg()
    with tracking.stage_run(cfg, "demonstrate", store) as first:
        first.log_metrics({"steps_mean": 25.0})
    with tracking.stage_run(cfg, "demonstrate", store) as again:
        assert again.reused
        assert again.run_id == first.run_id
        assert again.metrics() == {"steps_mean": 25.0}
        again.log_metrics({"steps_mean": 99.0})  # ignored: a reused run is never written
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
    monkeypatch.setattr(tracking, "code_version", lambda: (commit, True, f"{commit}+dirty.x"))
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
    text = tracking.download_artifact(run.run_id, tracking.TRACEBACK_ARTIFACT).read_text()
    assert "Traceback" in text and "ValueError: corridor on fire" in text
    with tracking.stage_run(cfg, "demonstrate", store) as retry:  # a failed run is not reused
        assert not retry.reused


def test_keyboard_interrupt_ends_killed(store: Path) -> None:
    with pytest.raises(KeyboardInterrupt):
        with tracking.stage_run(make_cfg(), "demonstrate", store) as run:
            raise KeyboardInterrupt
    assert client().get_run(run.run_id).info.status == "KILLED"
    import mlflow

    assert mlflow.active_run() is None


def test_bad_config_fails_before_any_run(store: Path) -> None:
    from tmaze.config import ConfigError

    cfg = make_cfg("env.horizon=0")
    with pytest.raises(ConfigError, match=r"env\.horizon"):
        with tracking.stage_run(cfg, "demonstrate", store):
            pass
    experiment_id = tracking.configure(cfg.tracking)
    assert all_runs(experiment_id) == []


def test_tracking_off_is_a_no_op(store: Path) -> None:
    with tracking.stage_run(make_cfg("tracking=off"), "demonstrate", store) as run:
        assert run.run_id is None and not run.reused
        run.log_metrics({"x": 1.0})
        run.log_table([{"a": 1}], "t.json")
        with run.nested("cell", {"a": 1}) as child:
            child.log_metrics({"y": 2.0})
        assert run.metrics() == {}
    assert not (store / "mlruns").exists()


def test_artifacts_tables_and_chaining(store: Path) -> None:
    cfg = make_cfg()
    (store / "out").mkdir()
    (store / "out" / "demos.npz").write_bytes(b"npz bytes")
    (store / "out" / "figs").mkdir()
    (store / "out" / "figs" / "a.png").write_bytes(b"png")
    (store / "out" / ".hydra").mkdir()
    (store / "out" / ".hydra" / "overrides.yaml").write_text("- env=A\n")
    with tracking.stage_run(cfg, "demonstrate", store / "out") as run:
        run.set_tags({"tmaze.dataset_hash": "abc"})
        run.log_artifacts(store / "out" / "demos.npz")
        run.log_artifacts(store / "out" / "figs", "figures")
        run.log_table([{"env": "A", "left": 0.9}, {"env": "B", "left": 0.8}], "tables/success")
    assert run.artifact_path("demos.npz").read_bytes() == b"npz bytes"
    assert run.artifact_path("figures/a.png").read_bytes() == b"png"
    assert run.artifact_path(".hydra/overrides.yaml").read_text() == "- env=A\n"

    table = client().load_table(run.experiment_id, "tables/success.json", [run.run_id])
    assert list(table["left"]) == [0.9, 0.8]
    assert tracking.find_latest_finished("demonstrate") == run.run_id
    assert tracking.find_latest_finished("demonstrate", tracking.config_hash(cfg), "tmaze") == (
        run.run_id
    )
    assert tracking.find_latest_finished("demonstrate", tags={"tmaze.dataset_hash": "abc"})
    assert tracking.find_latest_finished("demonstrate", tags={"tmaze.dataset_hash": "x"}) is None
    assert tracking.find_latest_finished("train") is None
    assert tracking.find_latest_finished("demonstrate", experiment="nope") is None


def test_nested_cells(store: Path) -> None:
    cfg = make_cfg()
    with pytest.raises(RuntimeError):
        with tracking.stage_run(cfg, "paper", store) as run:
            with run.nested("A sensors7 noise0.01", {"env": "A", "sensors": 7}) as cell:
                cell.log_metrics({"left": 0.95})
            with run.nested("B sensors3 noise0.05", {"env": "B", "sensors": 3}) as bad:
                raise RuntimeError("cell crashed")
    children = client().search_runs(
        [run.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{run.run_id}'"
    )
    by_id = {c.info.run_id: c for c in children}
    assert set(by_id) == {cell.run_id, bad.run_id}
    assert by_id[cell.run_id].info.status == "FINISHED"
    assert by_id[cell.run_id].data.params == {"env": "A", "sensors": "7"}
    assert by_id[cell.run_id].data.metrics == {"left": 0.95}
    assert by_id[bad.run_id].info.status == "FAILED"
    assert by_id[bad.run_id].data.tags["tmaze.exception.type"] == "RuntimeError"
    assert client().get_run(run.run_id).info.status == "FAILED"
    # Cells are not stage runs: they never satisfy a look-up for the stage.
    assert tracking.find_latest_finished("paper") is None


def small_controller(n_inputs: int = 6):
    """A real tmaze Controller around a small fitted reservoirpy graph."""
    from reservoirpy.nodes import Reservoir, Ridge

    from tmaze.models.controller import Controller

    rng = np.random.default_rng(0)
    model = Reservoir(20, sr=0.9, seed=1) >> Ridge(ridge=1e-6)
    model.fit(rng.random((200, n_inputs)), rng.random((200, 2)))
    return Controller(model=model, output_scale=np.array([15.0, 17.0]))


def test_controller_pyfunc_round_trip(store: Path) -> None:
    import mlflow
    import pandas as pd

    controller = small_controller()
    u = np.random.default_rng(1).random((40, 6))
    expected = controller.run(u)
    with tracking.stage_run(make_cfg(), "train", store) as run:
        uri = run.log_controller(controller, "controller", input_example=u[:10])
    assert uri is not None
    assert client().get_run(run.run_id).data.tags["tmaze.model_uri.controller"] == uri
    model = mlflow.pyfunc.load_model(uri)
    out = model.predict(u)
    assert out.shape == (40, 2)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-12)
    # Each call is one episode from x(0) = 0: calling again gives the same commands.
    np.testing.assert_allclose(model.predict(u), expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model.predict(pd.DataFrame(u)), expected, rtol=1e-12)
    np.testing.assert_allclose(
        mlflow.pyfunc.load_model(f"runs:/{run.run_id}/controller").predict(u), expected
    )
    schema = model.metadata.signature.inputs.to_dict()[0]
    assert tuple(schema["tensor-spec"]["shape"]) == (-1, 6)
    from mlflow.exceptions import MlflowException

    with pytest.raises(MlflowException):  # the signature rejects a sequence of the wrong width
        model.predict(np.zeros((5, 4)))
    loaded = tracking.load_controller(uri)
    np.testing.assert_allclose(loaded.run(u), expected, rtol=1e-12)
    loaded.reset()
    np.testing.assert_allclose(loaded.step(u[0]), expected[0], rtol=1e-12)


def test_sweep_callback_in_process(store: Path) -> None:
    """The callback's parent/child bookkeeping, driven the way Hydra's basic launcher does."""
    from hydra.core.utils import JobReturn, JobStatus

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        sweep_cfg = compose(
            "demonstrate",
            overrides=["hydra/callbacks=mlflow"],
            return_hydra_config=True,
        )
    callback = MLflowSweepCallbackFromConfig(sweep_cfg)
    previous = signal.getsignal(signal.SIGINT)
    callback.on_multirun_start(config=sweep_cfg)
    parent = callback.parent_run_id
    assert os.environ[tracking.PARENT_RUN_ENV] == parent
    jobs = [("A", "sensors3", None), ("B", "sensors7", RuntimeError("job exploded"))]
    for num, (env, robot, error) in enumerate(jobs):
        job_cfg = make_cfg(f"env={env}", f"robot={robot}")
        callback.on_job_start(config=job_cfg)
        ret = JobReturn(overrides=[f"env={env}", f"robot={robot}"])
        try:
            with tracking.stage_run(job_cfg, "evaluate", store) as run:
                if error is not None:
                    raise error
                run.log_metrics({"left": 0.9, "right": 0.8, "overall": 0.85})
            ret.status, ret.return_value = JobStatus.COMPLETED, 0.85
        except RuntimeError as exc:
            ret.status, ret.return_value = JobStatus.FAILED, exc
        hydra_cfg = OmegaConf.create({"hydra": {"job": {"num": num}}})
        callback.on_job_end(config=hydra_cfg, job_return=ret)
    callback.on_multirun_end(config=sweep_cfg)
    callback.on_multirun_end(config=sweep_cfg)  # idempotent (and the atexit hook is gone)
    assert signal.getsignal(signal.SIGINT) is previous
    assert tracking.PARENT_RUN_ENV not in os.environ

    data = client().get_run(parent)
    assert data.info.status == "FAILED"
    assert data.data.tags["tmaze.kind"] == "sweep"
    assert (
        "1: env=B robot=sensors7 -> RuntimeError: job exploded"
        in data.data.tags["tmaze.failed_jobs"]
    )
    assert data.data.metrics["sweep_jobs"] == 2 and data.data.metrics["sweep_jobs_failed"] == 1
    children = client().search_runs(
        [data.info.experiment_id], filter_string=f"tags.`mlflow.parentRunId` = '{parent}'"
    )
    assert sorted(c.info.status for c in children) == ["FAILED", "FINISHED"]

    table = client().load_table(data.info.experiment_id, "sweep_summary.json", [parent])
    assert list(table["env"]) == ["A", "B"]
    assert list(table["status"]) == ["COMPLETED", "FAILED"]
    assert table["overall"][0] == 0.85
    png = tracking.download_artifact(parent, "sweep_summary.png").read_bytes()
    assert png.startswith(b"\x89PNG")


def MLflowSweepCallbackFromConfig(cfg: DictConfig) -> tracking.MLflowSweepCallback:
    from hydra.utils import instantiate

    callback = instantiate(cfg.hydra.callbacks.mlflow)
    assert isinstance(callback, tracking.MLflowSweepCallback)
    assert callback.blas_threads == 1
    return callback


SIGTERM_SCRIPT = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_tracking import make_cfg
    from tmaze import tracking
    cfg = make_cfg()
    with tracking.stage_run(cfg, "demonstrate", None) as run:
        print(run.run_id, flush=True)
        time.sleep(120)
    """
)


def test_sigterm_ends_run_killed(store: Path) -> None:
    script = store / "victim.py"
    script.write_text(SIGTERM_SCRIPT.format(tests=str(Path(__file__).parent)))
    proc = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        run_id = proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert run_id, "the child did not start a run"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        proc.kill()
    tracking.configure(make_cfg().tracking)
    data = client().get_run(run_id)
    assert data.info.status == "KILLED"
    assert data.info.end_time is not None


def _parallel_worker(args: tuple[str, int]) -> tuple[str, list[str]]:
    """One process of the parallel test: log a run with many params and metrics."""
    import logging

    workdir, seed = args
    os.chdir(workdir)
    messages: list[str] = []

    class Grab(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            messages.append(record.getMessage())

    logging.getLogger().addHandler(Grab(level=logging.WARNING))
    cfg = make_cfg(f"seed={seed}")
    tracking.configure(cfg.tracking)
    with tracking.stage_run(cfg, "demonstrate", None) as run:
        for step in range(10):
            run.log_metrics({f"m{i}": float(i * step) for i in range(30)}, step=step)
        run.log_table([{"seed": seed}], "t.json")
    return run.run_id, [m for m in messages if "locked" in m.lower()]


@pytest.mark.slow
def test_eight_parallel_processes_lose_no_run(store: Path) -> None:
    # A fresh store: the eight processes are also the first to touch the database.
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(8) as pool:
        results = pool.map(_parallel_worker, [(str(store), seed) for seed in range(8)])
    run_ids = {run_id for run_id, _ in results}
    assert len(run_ids) == 8
    assert [locked for _, locked in results] == [[]] * 8
    experiment_id = tracking.configure(make_cfg().tracking)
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
