"""tmaze.api: reservoirpy models as model configs, stages run in-process as on the command line.

The stage runs here are real (Hydra, the stage bodies, MLflow in a temporary SQLite store),
on protocols of a few episodes; the paper-sized comparison with a command-line run is slow.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf
from reservoirpy.node import Node
from reservoirpy.nodes import Input, Reservoir, Ridge

from tmaze import api
from tmaze.errors import ConfigError
from tmaze.models.graph import build_model
from tmaze.rng import int_seed

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.stem for p in (ROOT / "conf" / "model").glob("*.yaml"))
#: A cell of a few episodes: 1 controller, 4 demonstrations, 2 test runs, 3 sensors.
TINY = [
    "debug=quick",
    "robot=sensors3",
    "protocol.reservoirs=1",
    "protocol.runs_per_reservoir=2",
    "demonstrator.n_demos=4",
]


def paper_esn(units: int = 500) -> object:
    """The paper's ESN (conf/model/esn.yaml) written as a reservoirpy user writes it."""
    reservoir = Reservoir(
        units, sr=0.9, lr=1.0, input_scaling=0.1, input_connectivity=0.2, rc_connectivity=0.1
    )
    return reservoir >> Ridge(ridge=1e-6)


def shipped(name: str) -> dict:
    return OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "model" / f"{name}.yaml"))


class CustomNode(Node):
    """A node class outside reservoirpy.nodes (importable as tests.test_api.CustomNode)."""

    def __init__(self, gain: float = 1.0, name: str | None = None) -> None:
        self.gain = gain
        self.name = name
        self.input_dim = self.output_dim = None

    def initialize(self, x, y=None):  # pragma: no cover - never run here
        raise NotImplementedError

    def _step(self, state, x):  # pragma: no cover
        raise NotImplementedError


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Stages write outputs/ into the working directory and track to a store of their own."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    monkeypatch.setenv("TQDM_DISABLE", "1")
    return tmp_path


# -- reservoirpy Model -> model config ------------------------------------------------------


def test_paper_esn_object_is_the_shipped_esn_config():
    config = api.model_config(paper_esn())
    esn = shipped("esn")
    assert config["nodes"] == esn["nodes"]
    assert config["edges"] == esn["edges"]
    assert config["name"].startswith("reservoir-ridge-")  # its own name: a Python model
    # the name is the graph's digest: another graph, another name; the same, the same
    assert api.model_config(paper_esn())["name"] == config["name"]
    assert api.model_config(paper_esn(400))["name"] != config["name"]


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_graph_round_trips(name):
    """config -> reservoirpy model (the pipeline's builder) -> config gives the config back,
    with the seed the builder drew for each node recorded as that node's seed."""
    config = shipped(name)
    key = ("train", "A", 7, 3)
    built = build_model(config, 5, key)
    back = api.model_config(built, name=name)
    expected = json.loads(json.dumps(config))
    for node, args in expected["nodes"].items():
        if "Reservoir" in args["_target_"]:
            args["seed"] = int_seed(5, *key, "node", node)
    assert back == expected
    # and the recorded config builds the same model again
    assert api.model_config(build_model(back, 0), name=name) == back


def test_names_follow_the_shipped_configs_and_keep_the_users():
    deep = api.model_config(
        Input() >> Reservoir(20, name="first") >> Reservoir(30) >> Ridge(ridge=1e-4)
    )
    assert list(deep["nodes"]) == ["first", "reservoir", "readout"]
    assert deep["edges"] == [["input", "first"], ["first", "reservoir"], ["reservoir", "readout"]]
    two = api.model_config([Reservoir(5), Reservoir(6)] >> Ridge())
    assert list(two["nodes"]) == ["reservoir1", "readout", "reservoir2"]
    assert ["input", "reservoir1"] in two["edges"] and ["input", "reservoir2"] in two["edges"]
    alone = api.model_config(Ridge(ridge=1e-6))
    assert alone["nodes"] == {"readout": {"_target_": "reservoirpy.nodes.Ridge", "ridge": 1e-6}}
    assert alone["edges"] == [["input", "readout"]]


def test_hyperparameters_that_differ_from_the_defaults_are_recorded():
    model = Reservoir(50, sr=0.5, lr=np.array([0.3] * 50), activation="relu", seed=7) >> Ridge(
        ridge=0.1, fit_bias=False
    )
    nodes = api.model_config(model)["nodes"]
    assert nodes["reservoir"]["lr"] == [0.3] * 50
    assert nodes["reservoir"]["activation"] == "relu"
    assert nodes["reservoir"]["seed"] == 7
    assert nodes["readout"] == {
        "_target_": "reservoirpy.nodes.Ridge",
        "ridge": 0.1,
        "fit_bias": False,
    }


def refusal(model, **kwargs) -> str:
    with pytest.raises(ConfigError) as err:
        api.model_config(model, **kwargs)
    message = str(err.value)
    assert "\n" not in message and "; allowed: " in message
    return message


def test_an_initialised_or_trained_model_is_refused_naming_its_weights():
    model = paper_esn(20)
    model.initialize(np.zeros((1, 14)), np.zeros((1, 2)))
    message = refusal(model)
    assert message.startswith("model.nodes.reservoir: Reservoir node is initialised")
    assert "W" in message and "Win" in message and "cannot be reconstructed" in message
    trained = Reservoir(20) >> Ridge(ridge=1e-6)
    trained.fit(np.random.default_rng(0).random((30, 3)), np.zeros((30, 2)))
    assert "initialised" in refusal(trained)


def test_values_a_config_cannot_hold_are_refused_naming_the_argument():
    weights = refusal(Reservoir(W=np.eye(5)) >> Ridge())
    assert weights.startswith("model.nodes.reservoir.W: set to an array of shape (5, 5)")
    function = refusal(Reservoir(5, activation=lambda x: x) >> Ridge())
    assert function.startswith("model.nodes.reservoir.activation: the function")
    assert "is not a plain value" in function
    used = np.random.default_rng(3)
    used.random()
    advanced = refusal(Reservoir(5, seed=used) >> Ridge())
    assert advanced.startswith("model.nodes.reservoir.seed: a random generator whose state")
    assert refusal(42).startswith("model: got int; allowed: a reservoirpy Model or Node")


def test_a_class_outside_the_allowed_modules_is_refused_and_allowed_when_listed():
    model = CustomNode(gain=2.0) >> Ridge()
    message = refusal(model)
    assert message.startswith("model.nodes.customnode._target_: class tests.test_api.CustomNode")
    assert "is not allowed" in message
    config = api.model_config(model, allowed_modules=["tests"])
    assert config["nodes"]["customnode"] == {"_target_": "tests.test_api.CustomNode", "gain": 2.0}
    assert config["allowed_modules"] == ["tests"]


def test_a_graph_the_pipeline_cannot_train_is_refused_by_the_graph_checks():
    message = refusal(Reservoir(10))  # no readout
    assert message.startswith(
        "model.nodes.reservoir._target_: Reservoir is the graph's output but has nothing to train"
    )


# -- compose --------------------------------------------------------------------------------


def test_compose_puts_a_python_model_into_the_stage_config(in_tmp):
    model = Reservoir(100, sr=0.9, lr=0.2) >> Ridge(ridge=1e-6)
    cfg = api.compose("train", ["debug=quick"], model=model)
    assert OmegaConf.to_container(cfg.model) == api.model_config(model)
    assert cfg.stage == "train" and cfg.protocol.reservoirs == 2  # debug=quick applied
    assert api.compose("evaluate", model="leaky_esn").model.name == "leaky_esn"


def test_compose_refuses_bad_input_in_one_line(in_tmp):
    cases = {
        ("train", ("evaluator.sensor_noise=-1",), None): "evaluator.sensor_noise",
        ("train", ("model=esn",), "esn"): "model: given both as the model argument",
        ("train", (), "nope"): "model: no config 'model/nope'",
        ("nope", (), None): "stage: got 'nope'; allowed: demonstrate, train, evaluate, paper",
    }
    for (stage, overrides, model), start in cases.items():
        with pytest.raises(ConfigError) as err:
            api.compose(stage, overrides, model=model)
        assert str(err.value).startswith(start), str(err.value)
        assert "\n" not in str(err.value)
    other = shipped("esn")
    other["nodes"]["readout"]["ridge"] = 1e-4
    with pytest.raises(ConfigError, match=r"^model.name: got 'esn', the name of the shipped"):
        api.compose("train", model=other)


# -- stages from Python ---------------------------------------------------------------------


def test_a_python_model_gives_the_tables_of_its_yaml_config(in_tmp):
    """The same graph as reservoirpy object and as model config: byte-identical tables."""
    off = [*TINY, "tracking=off"]
    from_python = api.evaluate(paper_esn(), off)
    from_yaml = api.evaluate("esn", off)
    assert from_python.output_dir != from_yaml.output_dir
    tables = (from_python.output_dir / "tables.json").read_bytes()
    assert tables == (from_yaml.output_dir / "tables.json").read_bytes()
    assert from_python.value == from_yaml.value == from_yaml.tables["cells"][0]["overall"]
    assert from_python.config.model.name != "esn" and from_yaml.config.model.name == "esn"
    assert from_python.run_id is None  # tracking=off: no run, as on the command line


def test_a_python_model_run_is_recorded_and_its_controllers_drive_the_env(in_tmp):
    """A train run from a reservoirpy object: a stage run in MLflow whose params are the
    model config it is equivalent to, with its controller set logged; the set loads back
    and drives the Gymnasium env for a whole episode."""
    import gymnasium
    import mlflow

    import tmaze
    from tmaze.tracking import flatten_config

    trained = api.train(paper_esn(60), TINY)
    run = mlflow.get_run(trained.run_id)
    assert run.info.status == "FINISHED" and trained.record["status"] == "FINISHED"
    assert run.data.tags["tmaze.stage"] == "train" and run.data.tags["tmaze.kind"] == "stage"
    name = api.model_config(paper_esn(60))["name"]
    assert run.info.run_name.startswith("train")  # named as a stage run (tmaze.tracking.names)
    assert run.data.params["hydra.overrides"] == f"model={name} " + " ".join(TINY)
    expected = flatten_config({"model": api.model_config(paper_esn(60))})
    assert {k: v for k, v in run.data.params.items() if k.startswith("model.")} == expected
    assert run.data.metrics["nrmse_turn"] == pytest.approx(trained.value)
    models = mlflow.search_logged_models(
        experiment_ids=[run.info.experiment_id],
        filter_string=f"source_run_id = '{trained.run_id}'",
        output_format="list",
    )
    assert len(models) == 1 and name in models[0].name

    controller = api.load_controller(trained)
    assert controller.n_inputs == 6
    env = gymnasium.make(tmaze.ENV_ID, robot_name="sensors3")
    obs, info = env.reset(seed=0)
    controller.reset()
    steps, truncated = 0, False
    while not truncated:
        obs, _, _, truncated, info = env.step(controller.step(obs))
        steps += 1
    assert steps == env.unwrapped.max_episode_steps
    assert info["outcome"] in ("left", "right", "neither")


@pytest.mark.slow
def test_python_and_config_runs_are_recorded_alike(in_tmp):
    """Train from a reservoirpy object and from the same graph as a config: two MLflow runs
    whose params differ only in the model's name (and the overrides that name it), with the
    same tags and metrics; an evaluate run finds the Python run's controllers (lineage), and
    the same call again reuses the finished run, as a stage does."""
    import mlflow

    small = [*TINY, "model.nodes.reservoir.units=60"]
    python = api.train(paper_esn(60), TINY)
    config = api.train("esn", small)
    assert python.run_id and config.run_id and python.run_id != config.run_id
    a, b = mlflow.get_run(python.run_id).data, mlflow.get_run(config.run_id).data
    assert a.tags["tmaze.stage"] == b.tags["tmaze.stage"] == "train"
    assert set(a.tags) == set(b.tags)
    assert set(a.params) == set(b.params)
    differ = {k for k in a.params if a.params[k] != b.params[k]}
    assert differ == {"model.name", "hydra.overrides"}, differ
    assert set(a.metrics) == set(b.metrics) and a.metrics["nrmse_turn"] == b.metrics["nrmse_turn"]

    tested = api.evaluate(paper_esn(60), TINY)
    assert tested.record["inputs"]["controllers"].startswith(f"run {python.run_id}")
    first, again = api.load_controller(python), api.load_controller(tested)
    u = np.full((5, 6), 0.5)
    assert np.array_equal(again.run(u), first.run(u))
    assert api.train(paper_esn(60), TINY).reused


def test_a_bad_input_raises_the_stages_one_line_and_leaves_no_folder(in_tmp):
    with pytest.raises(ConfigError, match=r"^protocol.reservoirs: "):
        api.train("esn", ["protocol.reservoirs=0", "tracking=off"])
    assert not (in_tmp / "outputs").exists() or not any((in_tmp / "outputs").rglob("*.json"))
    with pytest.raises(ConfigError, match=r"^source: "):
        api.load_controller("0" * 32)


@pytest.mark.slow
def test_paper_from_a_python_model_equals_the_paper_stage(tmp_path, monkeypatch):
    """``python -m pipelines.paper debug=quick`` and :func:`tmaze.api.paper` on the paper's
    ESN as a reservoirpy object: byte-identical tables.json (seed 0)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TQDM_DISABLE", "1")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "pipelines.paper", "debug=quick", "tracking=off"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    stage_out = Path(done.stdout.split("outputs:")[1].split()[0])
    result = api.paper(paper_esn(), ["debug=quick", "tracking=off"])
    assert result.output_dir != stage_out
    assert (result.output_dir / "tables.json").read_bytes() == (
        stage_out / "tables.json"
    ).read_bytes()
