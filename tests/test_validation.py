"""Every value is checked before any work (issue 12): the issue's named bad inputs, names that
reach paths, upstream specs, the work budget, model graphs as data, pickling exceptions."""

from __future__ import annotations

import importlib
import inspect
import pickle
import pkgutil
import re
import sys
import tracemalloc
from pathlib import Path

import pytest
from omegaconf import OmegaConf, open_dict

import tmaze
from tests.conftest import CONF_DIR, compose_config
from tmaze.app import check_paper_cells, check_stage
from tmaze.budget import estimate_work
from tmaze.config import ConfigError, validate
from tmaze.models.graph import build_model, validate_model


def checked(stage: str, *overrides: str, precheck=None) -> None:
    """What a stage checks before any work, on ``conf/<stage>.yaml`` with ``overrides``."""
    from hydra import compose, initialize_config_dir

    from tmaze.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(stage, overrides=list(overrides), return_hydra_config=True)
        choices = dict(cfg.hydra.runtime.choices)
        with open_dict(cfg):
            del cfg["hydra"]
        check_stage(cfg, stage, choices, list(overrides), precheck)


def rejected(stage: str, *overrides: str, precheck=None) -> str:
    with pytest.raises(ConfigError) as err:
        checked(stage, *overrides, precheck=precheck)
    message = str(err.value)
    assert "\n" not in message and "; allowed: " in message, message
    return message


# The examples that are values (not geometry): each one line naming its key.
NAMED = [
    ("env.corridor_scale=inf", "env.corridor_scale"),
    ("env.start_heading_deg=nan", "env.start_heading_deg"),
    ("robot.turn_noise_deg=inf", "robot.turn_noise_deg"),
    ("evaluator.sensor_noise=inf", "evaluator.sensor_noise"),
    ("model.nodes.readout.ridge=-1", "model.nodes.readout.ridge"),
    ("model.nodes.reservoir.units=0", "model.nodes.reservoir.units"),
    ("model.nodes.reservoir.units=-5", "model.nodes.reservoir.units"),
    ("model.nodes.reservoir.units=1e7", "model.nodes.reservoir.units"),
    ("model.nodes.reservoir.units=abc", "model.nodes.reservoir.units"),
    ("model.nodes.reservoir.sr=nan", "model.nodes.reservoir.sr"),
    ("model.nodes.reservoir.lr=0", "model.nodes.reservoir.lr"),
    ("model.nodes.reservoir.rc_connectivity=1.5", "model.nodes.reservoir.rc_connectivity"),
    ("model.nodes.reservoir._target_=nope.Reservoir", "model.nodes.reservoir._target_"),
    ("model.edges=[]", "model.edges"),
    ("seed=-1", "seed"),
    ("study=", "study"),
    ("study=../../../x", "study"),
    ("stage=../../x", "stage"),
    ("protocol.envs=[]", "protocol.envs"),
    ("protocol.sensors=[3,3]", "protocol.sensors"),
    ("env.name=../x", "env.name"),
    ("+env.horizn=100", "env.horizn"),
    ("+foo=1", "foo"),
    ("robot.n_sensors=10001", "limits.max_memory_gb"),
    ("env.horizon=1000000", "limits.max_robot_steps"),
    ("protocol.reservoirs=100000", "limits.max_robot_steps"),
    ("model.nodes.reservoir.units=10000000", "limits.max_operations"),
]


@pytest.mark.parametrize(("override", "key"), NAMED, ids=[o for o, _ in NAMED])
def test_named_bad_inputs_are_one_line_naming_the_key(override: str, key: str) -> None:
    assert rejected("paper", override).startswith(f"{key}:")


@pytest.mark.parametrize(
    ("override", "key"),
    [("+serve.bogus=1", "serve.bogus"), ("serve.token_env=", "serve.token_env")],
)
def test_serve_keys_are_checked_like_every_group(override: str, key: str) -> None:
    # serve is an optional group (``ServeConfig | None``): its keys were let through unchecked
    assert rejected("serve", "inputs.controllers=/nonexistent", override).startswith(f"{key}:")


@pytest.mark.parametrize("stage", ["demonstrate", "train", "evaluate", "paper"])
def test_the_shipped_defaults_pass_every_check(stage: str) -> None:
    checked(stage, precheck=check_paper_cells if stage == "paper" else None)


def test_paper_env_name_must_be_its_env_config() -> None:
    # cells are composed as env=<env.name> and keyed by it: X would run env-B cells on env-A
    # controllers
    assert rejected("paper", "env.name=X").startswith("env.name:")
    assert rejected("paper", "env=A", "env.name=B").startswith("env.name:")
    checked("paper", "env=B")
    checked("evaluate", "env.name=X")  # one cell: any safe name labels it


def test_paper_protocol_envs_must_be_env_configs() -> None:
    assert rejected("paper", "protocol.envs=[A,C]").startswith("protocol.envs[1]:")


def test_paper_cells_are_checked_before_the_run() -> None:
    # a pinned sensor count reaches every cell; each cell is composed and validated up front
    checked("paper", "robot.n_sensors=5", precheck=check_paper_cells)
    message = rejected("paper", "robot.n_sensors=10001", precheck=check_paper_cells)
    assert message.startswith("limits.")


@pytest.mark.parametrize("value", ["", ".", "..", "a/b", "../x", "a b", "é"])
def test_names_that_reach_paths_are_restricted(value: str) -> None:
    cfg = compose_config("demonstrate")
    for key in ("study", "env.name", "experiment"):
        bad = cfg.copy()
        OmegaConf.update(bad, key, value)
        with pytest.raises(ConfigError, match=rf"^{key}: "):
            validate(bad)


def test_model_and_node_names_are_restricted() -> None:
    cfg = compose_config("demonstrate", ["model.name=../m"])
    with pytest.raises(ConfigError, match=r"^model\.name: "):
        validate(cfg)
    model = OmegaConf.to_container(compose_config("demonstrate").model)
    model["nodes"]["a/b"] = model["nodes"].pop("reservoir")
    model["edges"] = [["input", "a/b"], ["a/b", "readout"]]
    with pytest.raises(ConfigError, match=r"^model\.nodes: node name 'a/b'"):
        validate_model(model)


def test_input_specs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import numpy as np

    from tmaze.demonstrator import Demonstrations
    from tmaze.stages import save_dataset

    monkeypatch.chdir(tmp_path)
    cfg = compose_config("train")
    steps, readings = cfg.env.warmup_steps + cfg.env.horizon, 2 * cfg.robot.n_sensors

    def dataset(folder: str, steps: int = steps) -> Path:
        shapes = {"inputs": (2, steps, readings), "targets": (2, steps, 2)}
        shapes |= {"poses": (2, steps, 3), "final_poses": (2, 3), "sign_side": (2,)}
        shapes |= {"steps_to_goal": (2,), "collisions": (2, steps), "sees_sign": (2, steps)}
        dtypes = {"sign_side": np.int64, "collisions": bool, "sees_sign": bool}
        demos = Demonstrations(
            **{k: np.zeros(v, dtype=dtypes.get(k, np.float64)) for k, v in shapes.items()}
        )
        save_dataset(demos, cfg, tmp_path / folder)
        return tmp_path / folder

    dataset("demos")
    dataset("short", steps=steps - 1)
    tampered = dataset("tampered") / "demos.npz"
    tampered.write_bytes(tampered.read_bytes()[:-10])
    (tmp_path / "empty").mkdir()
    run_id = "0123456789abcdef0123456789abcdef"
    ok = [
        ("tracking=off", "inputs.demos=demos"),
        ("tracking=off", f"inputs.demos={tmp_path / 'demos' / 'demos.npz'}"),
        ("tracking=sqlite", f"inputs.demos={run_id}"),
        ("tracking=sqlite", f"inputs.demos=runs:/{run_id}/demos"),
        ("tracking=sqlite", f"inputs.controllers=runs:/{run_id}/controllers"),
    ]
    for overrides in ok:
        validate(compose_config("train", overrides))
    bad = [
        ("tracking=off", "inputs.demos=nothing.npz", "no such file"),
        ("tracking=off", f"inputs.demos={run_id}", "tracking is off"),
        ("tracking=sqlite", "inputs.demos=runs:/abc/demos", "not runs:/"),
        ("tracking=sqlite", f"inputs.controllers=runs:/{run_id}/demos", "got 'runs:/"),
        ("tracking=sqlite", "inputs.controllers=models:/controller/1", "not supported"),
        ("tracking=sqlite", "inputs.demos=''", "got ''"),
    ]
    for tracking, override, problem in bad:
        key = override.partition("=")[0]
        with pytest.raises(ConfigError, match=rf"^{key}: .*{re.escape(problem)}"):
            validate(compose_config("train", [tracking, override]))
    with pytest.raises(ConfigError, match=r"^inputs\.demo: unknown key"):
        validate(compose_config("train", ["+inputs.demo=x"]))
    # what a named local product holds is verified by the stage's input loaders, which
    # tmaze.app.stage_main runs before any run or folder exists
    from tmaze.products import ProductError
    from tmaze.stages import load_controllers_input, load_demos_input

    for folder, loader, problem in [
        ("empty", load_demos_input, "no manifest.json"),
        ("short", load_demos_input, "dataset has 14 inputs x 57 steps"),
        ("tampered", load_demos_input, "sha256 does not match"),
        ("demos", load_controllers_input, "expected 'controllers'"),
    ]:
        with pytest.raises(ProductError, match=re.escape(problem)):
            loader(tmp_path / folder, None, cfg, folder)


@pytest.mark.parametrize(
    "experiment", [None, *sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))]
)
def test_shipped_paper_runs_fit_the_default_limits_with_headroom(experiment) -> None:
    cfg = compose_config("paper", [f"experiment={experiment}"] if experiment else [])
    work = estimate_work(cfg)
    limits = cfg.limits
    assert work.robot_steps * 20 < limits.max_robot_steps
    assert work.operations * 20 < limits.max_operations
    # memory: 10x, as `best` keeps 400 demonstrations for each of its 40 controllers (0.5 GB)
    assert work.memory_bytes * 10 < limits.max_memory_gb * 1e9


def test_a_raised_limit_lets_a_big_run_pass() -> None:
    raised = ["limits.max_robot_steps=1e12", "limits.max_operations=1e15"]
    validate(compose_config("paper", ["env.horizon=100000", *raised, "limits.max_memory_gb=1e3"]))
    with pytest.raises(ConfigError, match=r"^limits\.max_robot_steps: .*raise"):
        validate(compose_config("paper", ["env.horizon=100000"]))
    with pytest.raises(ConfigError, match=r"^limits\.max_memory_gb: "):
        validate(compose_config("paper", ["limits.max_memory_gb=0"]))


@pytest.mark.parametrize(
    "overrides",
    [
        ["model.nodes.reservoir.units=300", "demonstrator.n_demos=10"],
        ["robot.n_sensors=121", "protocol.runs_per_reservoir=30", "model.nodes.reservoir.units=50"],
    ],
    ids=["reservoir", "sensors"],
)
def test_the_memory_estimate_is_close_to_the_measured_peak(overrides) -> None:
    from benchmarks.work_budget import estimate_and_peak

    cfg = compose_config("evaluate", ["tracking=off", "protocol.reservoirs=2", *overrides])
    estimate, peak = estimate_and_peak(cfg)
    assert 0.5 < estimate / peak < 3, (estimate, peak)


def test_validation_draws_no_weights() -> None:
    # a 5000-unit reservoir's sparse W alone is ~30 MB; validation builds the lazy graph only
    cfg = compose_config("evaluate", ["model.nodes.reservoir.units=5000"])
    validate(cfg)  # imports warmed up
    tracemalloc.start()
    try:
        validate(cfg)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 5e6


def _model(**reservoir) -> dict:
    cfg = OmegaConf.to_container(compose_config("demonstrate").model)
    cfg["nodes"]["reservoir"].update(reservoir)
    return cfg


def test_a_target_outside_the_allowed_modules_is_never_imported(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    marker = tmp_path / "imported"
    (tmp_path / "tmaze_planted.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).write_text('ran')\nclass Node: pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = _model(_target_="tmaze_planted.Node")
    with pytest.raises(ConfigError, match="outside the allowed modules"):
        validate_model(cfg)
    assert not marker.exists() and "tmaze_planted" not in sys.modules
    # listed explicitly, it is imported, and still refused: not a reservoirpy Node
    cfg["allowed_modules"] = ["tmaze_planted"]
    with pytest.raises(ConfigError, match="not a Node class"):
        validate_model(cfg)
    assert marker.exists()
    sys.modules.pop("tmaze_planted", None)


@pytest.mark.parametrize(
    "target",
    ["builtins.open", "os.system", "reservoirpy.nodes.ridge.np.load", "reservoirpy", "a b"],
)
def test_only_node_classes_are_targets(target: str) -> None:
    with pytest.raises(ConfigError, match=r"^model\.nodes\.reservoir\._target_: "):
        validate_model(_model(_target_=target))


def test_nested_settings_are_never_instantiated(tmp_path: Path) -> None:
    pth = tmp_path / "evil.pth"
    nested = {"_target_": "builtins.open", "file": str(pth), "mode": "w"}
    for key in ("activation", "W", "input_scaling"):
        with pytest.raises(ConfigError, match=rf"^model\.nodes\.reservoir\.{key}: "):
            build_model(_model(**{key: nested}), seed=0)
    with pytest.raises(ConfigError, match=r"_recursive_: .*not node arguments"):
        build_model(_model(_recursive_=False), seed=0)
    assert not pth.exists()


@pytest.mark.parametrize(
    ("argument", "value"),
    [
        ("units", 0),
        ("units", 2.0),
        ("units", True),
        ("sr", -0.1),
        ("lr", 1.5),
        ("lr", [0.5, 0]),
        ("input_connectivity", 0),
        ("rc_connectivity", 1.01),
        ("input_scaling", "big"),
        ("activation", "numpy.exp"),
        ("seed", -1),
        ("W", [[1.0]]),
        ("bogus", 1),
    ],
)
def test_node_arguments_are_checked(argument: str, value) -> None:
    with pytest.raises(ConfigError, match=rf"^model\.nodes\.reservoir\.{argument}: "):
        validate_model(_model(**{argument: value}))


def test_a_required_argument_must_be_given() -> None:
    cfg = _model()
    del cfg["nodes"]["reservoir"]["units"]
    with pytest.raises(ConfigError, match=r"^model\.nodes\.reservoir\.units: Reservoir needs it"):
        validate_model(cfg)


def test_a_custom_node_class_of_an_allowed_module_builds() -> None:
    cfg = _model()
    cfg["nodes"]["double"] = {"_target_": "tests.test_batched.Doubler"}
    cfg["edges"] = [["input", "reservoir"], ["reservoir", "double"], ["double", "readout"]]
    with pytest.raises(ConfigError, match="outside the allowed modules"):
        validate_model(cfg)
    cfg["allowed_modules"] = ["tests"]
    model = build_model(cfg, seed=0)
    assert type(model.named_nodes["double"]).__name__ == "Doubler"


def _project_exceptions() -> list[type[BaseException]]:
    found = {}
    for info in pkgutil.walk_packages(tmaze.__path__, "tmaze."):
        module = importlib.import_module(info.name)
        for obj in vars(module).values():
            if (
                inspect.isclass(obj)
                and issubclass(obj, BaseException)
                and obj.__module__.startswith("tmaze")
            ):
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [found[k] for k in sorted(found)]


def test_every_project_exception_pickles_with_its_message() -> None:
    classes = _project_exceptions()
    names = {c.__name__ for c in classes}
    assert {"ConfigError", "UnsupportedGraph"} <= names
    for cls in classes:
        params = [
            p
            for p in inspect.signature(cls.__init__).parameters.values()
            if p.name != "self"
            and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
            and p.default is p.empty
        ]
        args = [f"{p.name}-value" for p in params] or [3]
        err = cls(*args)
        copy = pickle.loads(pickle.dumps(err))
        assert type(copy) is cls and str(copy) == str(err), cls
        assert vars(copy) == vars(err), cls


def test_an_episode_of_many_sensors_plots_as_images(tmp_path: Path) -> None:
    # one panel per reading made 2 x 10 000 axes for robot.n_sensors=10000: a hang
    import numpy as np

    from tests.conftest import load_env
    from tmaze.report import MAX_SENSOR_TRACES, plot_episode
    from tmaze.sim.geometry import MazeGeometry

    n, steps = 50 * MAX_SENSOR_TRACES, 30
    rng = np.random.default_rng(0)
    path = plot_episode(
        MazeGeometry.from_config(load_env("A")),
        n,
        5,
        rng.uniform(size=(steps, 2 * n)),
        rng.normal(size=(steps, 2)),
        np.tile([350.0, 40.0, 90.0], (steps + 1, 1)),
        0,
        tmp_path / "episode.png",
        "many sensors",
    )
    assert path.stat().st_size > 0


def test_nodes_reservoirpy_trains_unsupervised_are_told_apart() -> None:
    import reservoirpy.nodes as rn

    from tmaze.models.graph import unsupervised

    for cls in (rn.IPReservoir, rn.LocalPlasticityReservoir, rn.HAGReservoir):
        assert unsupervised(cls), cls
    for cls in (rn.Ridge, rn.LMS, rn.RLS, rn.ScikitLearnNode, rn.Reservoir, rn.NVAR):
        assert not unsupervised(cls), cls


def test_a_node_the_train_stage_cannot_train_is_named_as_such() -> None:
    # unsupervised without a batched kernel: named, with why
    message = rejected(
        "train", "model.nodes.reservoir._target_=reservoirpy.nodes.LocalPlasticityReservoir"
    )
    assert message.startswith(
        "model.nodes.reservoir._target_: LocalPlasticityReservoir is trained unsupervised, and "
        "the readout's features behind an unsupervised node are collected on the batched "
        "engine only, where it cannot run (type LocalPlasticityReservoir has no kernel: "
        "declare one, docs/engine.md); allowed: "
    ), message
    assert "Reservoir" in message.split("allowed: ")[1] and "model.edges" not in message
    # unsupervised behind a supervised trainable node, or behind a cycle: named, with why
    cfg = _model()
    cfg["nodes"]["reservoir"]["_target_"] = "reservoirpy.nodes.IPReservoir"
    cfg["edges"] = [["input", "reservoir"], ["readout", "reservoir", 1], ["reservoir", "readout"]]
    with pytest.raises(ConfigError) as err:
        validate_model(cfg)
    assert str(err.value).startswith(
        "model.nodes.reservoir._target_: IPReservoir is trained unsupervised on what its "
        "upstream nodes give on the demonstrations, but node 'reservoir' reads trainable node "
        "'readout' (Ridge), which is fitted only after the unsupervised nodes; allowed: "
    ), str(err.value)
    cfg = _model()
    cfg["nodes"]["reservoir"]["_target_"] = "reservoirpy.nodes.IPReservoir"
    cfg["edges"] = [["input", "reservoir"], ["reservoir", "reservoir", 1], ["reservoir", "readout"]]
    with pytest.raises(ConfigError, match=r"has a cycle upstream \(reservoir -> reservoir\)"):
        validate_model(cfg)
    # unsupervised as the output: it cannot be the readout
    cfg = _model()
    cfg["nodes"] = {"reservoir": {"_target_": "reservoirpy.nodes.IPReservoir", "units": 10}}
    cfg["edges"] = [["input", "reservoir"]]
    with pytest.raises(
        ConfigError,
        match=r"^model\.nodes\.reservoir\._target_: IPReservoir "
        r"is the graph's output but is trained unsupervised",
    ):
        validate_model(cfg)
    # a supervised trainable node before the readout: named too, not a graph-shape error
    cfg = _model()
    cfg["nodes"] = {"pre": {"_target_": "reservoirpy.nodes.Ridge"}, **cfg["nodes"]}
    cfg["edges"] = [["input", "pre"], ["pre", "reservoir"], ["reservoir", "readout"]]
    with pytest.raises(ConfigError) as err:
        validate_model(cfg)
    assert str(err.value).startswith(
        "model.nodes.pre._target_: Ridge is trainable but not the readout (the output is "
        "'readout'); the train stage fits only the readout; allowed: "
    ), str(err.value)


@pytest.mark.parametrize(
    ("node", "target", "closest"),
    [
        ("reservoir", "Reservor", "reservoirpy.nodes.Reservoir, "),
        ("reservoir", "reservoirpy.nodes.Reservor", "reservoirpy.nodes.Reservoir, "),
        ("reservoir", "reservoirpy.Reservoir", "reservoirpy.nodes.Reservoir)"),
        # differing in case alone: that class only
        ("reservoir", "reservoirpy.nodes.reservoir", "reservoirpy.nodes.Reservoir)"),
        ("readout", "reservoirpy.nodes.Rdige", "reservoirpy.nodes.Ridge"),
        ("reservoir", "reservoirpy.nodes.Xyzzy", None),  # nothing close: nothing offered
    ],
)
def test_a_misspelt_node_class_gets_the_closest_allowed_names(
    node: str, target: str, closest: str | None
) -> None:
    message = rejected("train", f"model.nodes.{node}._target_={target}")
    assert message.startswith(f"model.nodes.{node}._target_: "), message
    if closest is None:
        assert "closest" not in message
    else:
        assert f"(closest: {closest}" in message.split("; allowed: ")[0], message


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        (
            "model.nodes.reservoir.foo=1",
            "model.nodes.reservoir.foo: Key 'foo' is not in struct; allowed: a key "
            "model.nodes.reservoir has (_target_, units, sr, lr, input_scaling, "
            "input_connectivity, rc_connectivity), or a new key added with '+' "
            "(Hydra: To append to your config use +model.nodes.reservoir.foo=1)",
        ),
        (  # the node is not there: the nodes there are
            "model=deep_esn model.nodes.reservoir.units=30",
            "model.nodes.reservoir: Key 'reservoir' is not in struct; allowed: a key "
            "model.nodes has (reservoir1, reservoir2, readout), or a new key added with '+' "
            "(Hydra: To append to your config use +model.nodes.reservoir.units=30)",
        ),
        (  # a schema's keys are fixed: Hydra's hint is shown, and said not to apply
            "env.nope=3",
            "env.nope: Key 'nope' not in 'EnvConfig'; allowed: one of name, ",
        ),
    ],
)
def test_a_key_added_without_plus_keeps_hydras_hint(override: str, expected: str) -> None:
    from tmaze.app import as_config_error

    with pytest.raises(Exception) as info:
        compose_config("train", override.split())
    message = str(as_config_error(info.value))
    assert message.startswith(expected) and "\n" not in message, message
    if override == "env.nope=3":
        assert message.endswith(
            "(Hydra's 'To append to your config use +env.nope=3' does not apply: the schema "
            "fixes the keys)"
        ), message
        assert "+env.nope=3" in message
        # and indeed: with '+' the schema refuses it by name
        assert rejected("train", "+env.nope=3").startswith("env.nope: unknown key;")
