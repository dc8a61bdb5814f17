"""The batched engine against the reference path (one ``Controller.step`` per robot)."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from reservoirpy.node import Node

from tests.test_models import N_IN, initialised, model_config
from tmaze.models.batched import BatchedPolicy, collect_states, compile_batched
from tmaze.models.controller import Controller
from tmaze.models.graph import build_model
from tmaze.rng import generator
from tmaze.train import fit_controller

SCALE = np.array([15.0, 17.0])
T = 60


class Doubler(Node):
    """A custom node following reservoirpy 0.4's contract: lazy initialize, pure _step."""

    def __init__(self, name: str | None = None) -> None:
        self.name = name
        self.state = {}

    def initialize(self, x, y=None) -> None:
        self._set_input_dim(x)
        self.output_dim = self.input_dim
        self.state = {"out": np.zeros((self.output_dim,))}
        self.initialized = True

    def _step(self, state, x):
        return {"out": 2.0 * x}


def demos(seed: int, n: int = 4, t: int = 25) -> tuple[np.ndarray, np.ndarray]:
    rng = generator(seed, "test", "demos")
    return rng.random((n, t, N_IN)), rng.normal(size=(n, t, 2)) * [5.0, 3.0] + [0.0, 10.0]


def trained(name: str, k: int, ridge: float = 1e-4) -> Controller:
    x, y = demos(k)
    model = build_model(model_config(name, units=30, ridge=ridge), seed=0, key=("c", k))
    return fit_controller(model, x, y, warmup=5, output_scale=SCALE)[0]


def reference(controllers: list[Controller], assignment: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(T, B, 2) commands from a per-robot, per-step Controller.step loop."""
    out = np.empty((*u.shape[:2], 2))
    for b, c in enumerate(assignment):
        controllers[c].reset()
        for t in range(len(u)):
            out[t, b] = controllers[c].step(u[t, b])
    return out


def batched(policy: BatchedPolicy, assignment: np.ndarray, u: np.ndarray) -> np.ndarray:
    policy.reset(assignment)
    return np.stack([policy.step(u_t) for u_t in u])


ASSIGNMENT = np.array([2, 0, 1, 1, 0, 2, 2])  # unsorted, unequal group sizes


@pytest.mark.parametrize("name", ["esn", "leaky_esn", "deep_esn", "esn_skip", "no_memory"])
def test_batched_matches_reference(name: str) -> None:
    controllers = [trained(name, k) for k in range(3)]
    u = generator(1, "test", "u").random((T, len(ASSIGNMENT), N_IN))
    ref = reference(controllers, ASSIGNMENT, u)
    policy = compile_batched(controllers)
    assert policy is not None and policy.n_inputs == N_IN
    out = batched(policy, ASSIGNMENT, u)
    assert out.shape == (T, len(ASSIGNMENT), 2) and out.dtype == np.float64
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
    # the controllers really differ, so a wrong assignment would be caught
    assert np.abs(ref[:, 1] - ref[:, 2]).max() > 1e-3
    # reset really zeroes the state: a second batch of episodes repeats the first
    np.testing.assert_array_equal(batched(policy, ASSIGNMENT, u), out)


def test_equal_groups_in_order_and_a_subset_of_controllers() -> None:
    controllers = [trained("esn", k) for k in range(3)]
    u = generator(2, "test", "u").random((20, 4, N_IN))
    policy = compile_batched(controllers)
    for assignment in (np.array([0, 0, 1, 1]), np.array([2, 2, 2, 2]), np.array([2, 0, 2, 0])):
        np.testing.assert_allclose(
            batched(policy, assignment, u), reference(controllers, assignment, u), atol=1e-9
        )


def test_delayed_edges_replay_reservoirpy_feedback_buffers() -> None:
    cfg = model_config("esn", units=20)
    cfg.edges.append(["readout", "reservoir", 1])  # output feedback, one step late
    cfg.edges.append(["input", "readout"])
    controllers = []
    for k in range(2):
        model = initialised(build_model(cfg, seed=k))
        readout = model.named_nodes["readout"]
        rng = generator(k, "test", "wout")
        readout.Wout = rng.normal(size=(readout.input_dim, 2)) * 0.5
        readout.bias = rng.normal(size=2)
        controllers.append(Controller(model, SCALE))
    u = generator(3, "test", "u").random((T, 3, N_IN))
    assignment = np.array([1, 0, 1])
    ref = reference(controllers, assignment, u)
    out = batched(compile_batched(controllers), assignment, u)
    np.testing.assert_allclose(out, ref, atol=1e-9)


def test_a_custom_node_falls_back_with_one_log_line(caplog: pytest.LogCaptureFixture) -> None:
    cfg = model_config("esn", units=10)
    cfg.nodes["double"] = {"_target_": "tests.test_batched.Doubler"}
    cfg.allowed_modules = ["tests.test_batched"]
    cfg.edges = [["input", "double"], ["double", "reservoir"], ["reservoir", "readout"]]
    x, y = demos(0)
    with caplog.at_level(logging.INFO):
        controller, metrics = fit_controller(build_model(cfg, seed=0), x, y, 5, SCALE)
    assert np.isfinite(metrics["nrmse_turn"])  # trained by reservoirpy's own fit
    caplog.clear()
    with caplog.at_level(logging.INFO):
        assert compile_batched([controller]) is None
    lines = [r.getMessage() for r in caplog.records if r.name == "tmaze.models.batched"]
    assert len(lines) == 1
    assert "model esn has node double the batched engine cannot vectorise" in lines[0]
    assert lines[0].endswith("using the reference path")


def test_float32_mode_agrees_to_1e4() -> None:
    controllers = [trained("leaky_esn", k) for k in range(2)]
    u = generator(4, "test", "u").random((T, 3, N_IN))
    assignment = np.array([0, 1, 1])
    ref = reference(controllers, assignment, u)
    policy = compile_batched(controllers, dtype=np.float32)
    assert policy.dtype == np.float32
    err = np.abs(batched(policy, assignment, u) - ref) / SCALE
    assert err.max() < 1e-4
    assert err.max() > 1e-9  # really computed in single precision


def test_collect_states_are_the_readout_inputs() -> None:
    model = initialised(build_model(model_config("esn_skip", units=15), seed=0))
    x = generator(5, "test", "u").random((3, 12, N_IN))
    feats = collect_states(Controller(model, SCALE), x)
    assert feats.shape == (3, 12, N_IN + 15)
    reservoir = model.named_nodes["reservoir"]
    for i, episode in enumerate(x):
        model.reset()
        states = reservoir.run(episode)  # reservoirpy's own run from x = 0
        np.testing.assert_array_equal(feats[i, :, :N_IN], episode)
        np.testing.assert_allclose(feats[i, :, N_IN:], states, atol=1e-12)


def test_bad_assignment_and_untrained_readout_raise() -> None:
    policy = compile_batched([trained("esn", 0)])
    with pytest.raises(ValueError, match="assignment"):
        policy.reset(np.array([0, 1]))
    policy.reset(np.array([0, 0]))
    with pytest.raises(ValueError, match="shape"):
        policy.step(np.zeros((3, N_IN)))
    untrained = Controller(initialised(build_model(model_config("esn"), seed=0)), SCALE)
    with pytest.raises(ValueError, match="not trained"):
        compile_batched([untrained])
