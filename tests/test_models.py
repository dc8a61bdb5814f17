"""Graph configs -> reservoirpy models: every shipped model config builds, seeding, errors."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from omegaconf import DictConfig, OmegaConf
from reservoirpy import Model
from reservoirpy.node import TrainableNode
from reservoirpy.nodes import Reservoir, Ridge

from tmaze.models.graph import build_model, unsupervised

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
MODEL_NAMES = sorted(p.stem for p in (CONF_DIR / "model").glob("*.yaml"))
N_IN = 6  # 3 sensor positions x (distance, hue)


@functools.cache
def _composed_model(name: str) -> dict:
    """The ``model`` node of ``demonstrate.yaml`` with ``model=<name>`` (composed once)."""
    from hydra import compose, initialize_config_dir

    from tmaze.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return OmegaConf.to_container(compose("demonstrate", overrides=[f"model={name}"]).model)


def model_config(name: str, units: int | None = 30, ridge: float | None = None) -> DictConfig:
    """``conf/model/<name>.yaml`` composed by Hydra as the stages do, shrunk for tests.

    ``units`` replaces every reservoir's size (None keeps the shipped one); ``ridge`` the
    readout's regularisation.
    """
    cfg = OmegaConf.create(_composed_model(name))  # a fresh copy per call
    for node in cfg.nodes.values():
        if units is not None and "units" in node:
            node.units = units
        if ridge is not None and "ridge" in node:
            node.ridge = ridge
    return cfg


def initialised(model: Model, n_in: int = N_IN) -> Model:
    """Initialise ``model`` (draws the reservoir weights) for ``n_in`` inputs, 2 outputs."""
    model.initialize(np.zeros((1, n_in)), np.zeros((1, 2)))
    return model


def weights(model: Model) -> dict[str, np.ndarray]:
    out = {}
    for node in model.nodes:
        if isinstance(node, Reservoir):
            out[f"{node.name}.W"] = node.W.toarray()
            out[f"{node.name}.Win"] = node.Win.toarray()
    return out


def test_the_expected_model_configs_are_shipped() -> None:
    assert {"esn", "leaky_esn", "deep_esn", "esn_skip", "no_memory"} <= set(MODEL_NAMES)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_every_model_config_builds_a_steppable_reservoirpy_model(name: str) -> None:
    cfg = model_config(name, units=None)  # the shipped sizes: instantiation is lazy and cheap
    model = build_model(cfg, seed=0)
    assert isinstance(model, Model)
    assert model.name == name
    assert [n.name for n in model.outputs] == ["readout"]
    # one supervised trainable node, the readout; any other trainable one is unsupervised
    # (ip_esn's IPReservoir), fitted first by the train stage
    supervised = [n for n in model.trainable_nodes if not unsupervised(type(n))]
    assert [type(n) for n in supervised] == [Ridge]
    assert all(
        (isinstance(n, TrainableNode) and not unsupervised(type(n))) == (n.name == "readout")
        for n in model.nodes
    )
    # every configured node is in the graph exactly once, under its config name
    assert set(model.named_nodes) == set(cfg.nodes) | {"input"}
    assert len(model.nodes) == len(cfg.nodes) + 1


@pytest.mark.parametrize("name", ["esn", "leaky_esn", "deep_esn", "esn_skip"])
def test_model_configs_run_with_the_configured_hyperparameters(name: str) -> None:
    cfg = model_config(name)
    model = initialised(build_model(cfg, seed=0))
    for n, node_cfg in cfg.nodes.items():
        node = model.named_nodes[n]
        if isinstance(node, Reservoir):
            assert node.lr == node_cfg.lr and node.units == 30
            rho = np.max(np.abs(np.linalg.eigvals(node.W.toarray())))
            assert rho == pytest.approx(node_cfg.sr, rel=1e-3)
    assert (
        model.named_nodes["readout"].input_dim
        == {
            "esn": 30,
            "leaky_esn": 30,
            "deep_esn": 60,
            "esn_skip": N_IN + 30,
        }[name]
    )


def test_leaky_esn_leaks() -> None:
    assert model_config("leaky_esn").nodes.reservoir.lr < 1


def test_same_seed_same_weights_different_seed_or_key_different() -> None:
    cfg = model_config("deep_esn")
    a = weights(initialised(build_model(cfg, seed=3)))
    b = weights(initialised(build_model(cfg, seed=3)))
    c = weights(initialised(build_model(cfg, seed=4)))
    d = weights(initialised(build_model(cfg, seed=3, key=("reservoir", 1))))
    assert a.keys() == b.keys() == c.keys() == d.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
        assert not np.array_equal(a[k], c[k]), k
        assert not np.array_equal(a[k], d[k]), k


def test_two_reservoirs_in_one_graph_get_different_seeds() -> None:
    w = weights(initialised(build_model(model_config("deep_esn"), seed=0)))
    assert w["reservoir1.W"].shape == w["reservoir2.W"].shape
    assert not np.array_equal(w["reservoir1.W"] != 0, w["reservoir2.W"] != 0)


def test_a_seed_in_the_config_is_kept() -> None:
    cfg = model_config("deep_esn")
    cfg.nodes.reservoir1.seed = 123
    cfg.nodes.reservoir2.seed = 123
    w0 = weights(initialised(build_model(cfg, seed=0)))
    w1 = weights(initialised(build_model(cfg, seed=1)))
    np.testing.assert_array_equal(w0["reservoir1.W"], w1["reservoir1.W"])
    np.testing.assert_array_equal(w0["reservoir1.W"], w0["reservoir2.W"])


def test_input_feeds_several_nodes_in_edge_order() -> None:
    model = build_model(model_config("esn_skip"), seed=0)
    readout = model.named_nodes["readout"]
    assert [p.name for p in model.parents[readout]] == ["input", "reservoir"]
    assert [n.name for n in model.inputs] == ["input"]


def test_delays_map_to_reservoirpy_edges() -> None:
    cfg = model_config("esn")
    cfg.edges.append(["readout", "reservoir", 2])
    model = build_model(cfg, seed=0)
    triples = {(p.name, d, c.name) for p, d, c in model.edges}
    assert triples == {
        ("input", 0, "reservoir"),
        ("reservoir", 0, "readout"),
        ("readout", 2, "reservoir"),
    }
    readout = initialised(model).named_nodes["readout"]
    readout.Wout, readout.bias = np.ones((30, 2)), np.zeros(2)
    assert model.step(np.ones(N_IN)).shape == (2,)
    assert model.feedback_buffers[(readout, 2, model.named_nodes["reservoir"])].shape == (2, 2)


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda c: c.edges.append(["reservoir", "nowhere"]), "model.edges[2]"),
        (lambda c: c.edges.append(["ghost", "readout"]), "model.edges[2]"),
        (lambda c: c.edges.append(["input", "input"]), "model.edges[2]"),
        (lambda c: c.edges.append(["readout", "reservoir", -1]), "model.edges[2][2]"),
        (lambda c: c.edges.append(["readout", "reservoir", 1.5]), "model.edges[2][2]"),
        (lambda c: c.edges.append(["readout", "reservoir", True]), "model.edges[2][2]"),
        (lambda c: c.edges.append(["input", "reservoir", 1]), "model.edges[2][2]"),
        (lambda c: c.edges.append(["reservoir"]), "model.edges[2]"),
        (lambda c: c.edges.append(["input", "reservoir"]), "model.edges[2]"),  # duplicate
        (lambda c: c.edges.pop(), "model.edges"),  # readout disconnected: two outputs
        (lambda c: c.edges.append(["readout", "reservoir"]), "model.edges"),  # undelayed cycle
        (  # no trainable node: the output is named, it has nothing to train
            lambda c: c.nodes.update(
                {"readout": {"_target_": "reservoirpy.nodes.Reservoir", "units": 5}}
            ),
            "model.nodes.readout._target_",
        ),
        (  # a constructor argument the node does not take
            lambda c: c.nodes.readout.update({"units": 5}),
            "model.nodes.readout.units",
        ),
        (
            lambda c: c.nodes.update({"input": {"_target_": "reservoirpy.nodes.Ridge"}}),
            "model.nodes.input",
        ),
        (lambda c: c.nodes.readout.update({"name": "other"}), "model.nodes.readout.name"),
    ],
)
def test_bad_graphs_raise_value_errors_naming_the_key(edit, key: str) -> None:
    cfg = model_config("esn")
    OmegaConf.set_struct(cfg, False)
    edit(cfg)
    with pytest.raises(ValueError) as info:
        build_model(cfg, seed=0)
    assert str(info.value).startswith(f"{key}:"), str(info.value)


def test_unknown_node_message_lists_the_known_ones() -> None:
    cfg = model_config("esn")
    cfg.edges.append(["reservoir", "readuot"])
    with pytest.raises(ValueError, match=r"unknown destination node 'readuot'.*readout"):
        build_model(cfg, seed=0)


def test_a_plain_dict_config_works() -> None:
    cfg = {
        "name": "tiny",
        "nodes": {
            "res": {"_target_": "reservoirpy.nodes.Reservoir", "units": 8},
            "readout": {"_target_": "reservoirpy.nodes.Ridge", "ridge": 1e-3},
        },
        "edges": [["input", "res"], ["res", "readout"]],
    }
    model = initialised(build_model(cfg, seed=0))
    assert model.name == "tiny" and model.named_nodes["res"].W.shape == (8, 8)
