"""The batched engine against the reference path (one ``Controller.step`` per robot).

The sparse layout in float64 must equal reservoirpy's ``Model.step`` bit for bit; the dense
layout to 1e-9 (a GEMM sums in another order).
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from reservoirpy.node import Node

from tests.test_models import N_IN, initialised, model_config
from tmaze.models.batched import (
    BatchedPolicy,
    Engine,
    UnsupportedGraph,
    collect_states,
    compile_batched,
    compile_sessions,
)
from tmaze.models.controller import Controller
from tmaze.models.graph import build_model
from tmaze.models.kernels import registered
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


def assert_agree(out: np.ndarray, ref: np.ndarray, layout: str) -> None:
    """Bit for bit in the sparse layout, 1e-9 in the dense one."""
    if layout == "sparse":
        np.testing.assert_array_equal(out, ref)
    else:
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)


MODELS = ["esn", "leaky_esn", "deep_esn", "esn_skip", "no_memory"]


@pytest.mark.parametrize("layout", ["sparse", "dense"])
@pytest.mark.parametrize("name", MODELS)
def test_batched_matches_reference(name: str, layout: str) -> None:
    controllers = [trained(name, k) for k in range(3)]
    u = generator(1, "test", "u").random((T, len(ASSIGNMENT), N_IN))
    ref = reference(controllers, ASSIGNMENT, u)
    policy = compile_batched(controllers, layout=layout)
    assert policy is not None and policy.n_inputs == N_IN
    assert policy.layout == layout
    out = batched(policy, ASSIGNMENT, u)
    assert out.shape == (T, len(ASSIGNMENT), 2) and out.dtype == np.float64
    assert_agree(out, ref, layout)
    # the controllers really differ, so a wrong assignment would be caught
    assert np.abs(ref[:, 1] - ref[:, 2]).max() > 1e-3
    # reset really zeroes the state: a second batch of episodes repeats the first
    np.testing.assert_array_equal(batched(policy, ASSIGNMENT, u), out)


def test_the_default_layout_is_sparse_for_reservoirpy_reservoirs_and_exact() -> None:
    controllers = [trained("esn", k) for k in range(2)]
    policy = compile_batched(controllers)
    assert policy.layout == "sparse"
    assignment = np.repeat([0, 1], 4)  # contiguous equal groups: the in-place path
    u = generator(6, "test", "u").random((T, len(assignment), N_IN))
    np.testing.assert_array_equal(
        batched(policy, assignment, u), reference(controllers, assignment, u)
    )


def test_dense_layout_differs_from_sparse_only_by_rounding() -> None:
    controllers = [trained("leaky_esn", k) for k in range(2)]
    u = generator(7, "test", "u").random((T, 4, N_IN))
    assignment = np.array([0, 1, 1, 0])
    sparse = batched(compile_batched(controllers, layout="sparse"), assignment, u)
    dense = batched(compile_batched(controllers, layout="dense"), assignment, u)
    np.testing.assert_allclose(dense, sparse, rtol=0, atol=1e-9)
    assert not np.array_equal(dense, sparse)  # really another summation order


def test_equal_groups_in_order_and_a_subset_of_controllers() -> None:
    controllers = [trained("esn", k) for k in range(3)]
    u = generator(2, "test", "u").random((20, 4, N_IN))
    policy = compile_batched(controllers)
    for assignment in (np.array([0, 0, 1, 1]), np.array([2, 2, 2, 2]), np.array([2, 0, 2, 0])):
        np.testing.assert_array_equal(
            batched(policy, assignment, u), reference(controllers, assignment, u)
        )


def with_feedback(seed: int, delay: int = 1, units: int = 20) -> Controller:
    """An ESN whose readout also reads the sensors and feeds the reservoir ``delay`` steps
    late (reservoirpy's feedback buffers), with random readout weights."""
    cfg = model_config("esn", units=units)
    cfg.edges.append(["readout", "reservoir", delay])
    cfg.edges.append(["input", "readout"])
    model = initialised(build_model(cfg, seed=seed))
    readout = model.named_nodes["readout"]
    rng = generator(seed, "test", "wout")
    readout.Wout = rng.normal(size=(readout.input_dim, 2)) * 0.5
    readout.bias = rng.normal(size=2)
    return Controller(model, SCALE)


@pytest.mark.parametrize("delay", [1, 3])
@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_delayed_edges_replay_reservoirpy_feedback_buffers(layout: str, delay: int) -> None:
    controllers = [with_feedback(k, delay) for k in range(2)]
    u = generator(3, "test", "u").random((T, 3, N_IN))
    assignment = np.array([1, 0, 1])
    ref = reference(controllers, assignment, u)
    assert_agree(batched(compile_batched(controllers, layout=layout), assignment, u), ref, layout)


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


@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_collect_states_are_the_readout_inputs(layout: str) -> None:
    model = initialised(build_model(model_config("esn_skip", units=15), seed=0))
    x = generator(5, "test", "u").random((3, 12, N_IN))
    feats = collect_states(Controller(model, SCALE), x, layout=layout)
    assert feats.shape == (3, 12, N_IN + 15)
    reservoir = model.named_nodes["reservoir"]
    for i, episode in enumerate(x):
        model.reset()
        states = reservoir.run(episode)  # reservoirpy's own run from x = 0
        np.testing.assert_array_equal(feats[i, :, :N_IN], episode)
        assert_agree(feats[i, :, N_IN:], states, layout)


def test_collect_states_of_several_controllers_at_once_from_a_start_step() -> None:
    models = [
        initialised(build_model(model_config("deep_esn", units=12), seed=k)) for k in range(3)
    ]
    controllers = [Controller(m, SCALE) for m in models]
    x = generator(8, "test", "u").random((3, 4, 10, N_IN))  # (controllers, episodes, T, I)
    feats = collect_states(controllers, x, start=3)
    assert feats.shape == (3, 4, 7, 24)
    for c, controller in enumerate(controllers):
        np.testing.assert_array_equal(feats[c], collect_states(controller, x[c])[:, 3:])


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


# --- sessions ---------------------------------------------------------------------------------


def alone(controller: Controller, u: np.ndarray) -> np.ndarray:
    """(T, 2) commands of one robot through reservoirpy's Model.step from a reset."""
    controller.reset()
    return np.stack([controller.step(u_t) for u_t in u])


@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_sessions_step_like_their_robot_alone_whatever_shares_their_steps(layout: str) -> None:
    controllers = [with_feedback(k, delay=2) for k in range(3)]
    pool = compile_sessions(controllers, layout=layout)
    assert pool.capacity == 1 and len(pool) == 0 and pool.layout == layout
    rng = generator(9, "test", "sessions")
    n, steps = 7, 12
    driver = rng.integers(0, 3, n)
    u = rng.random((n, steps, N_IN))
    ids = [pool.open(int(c)) for c in driver]
    assert pool.capacity >= np.bincount(driver).max()  # grew as sessions were opened
    done = np.zeros(n, dtype=int)
    out = np.zeros((n, steps, 2))
    while (done < steps).any():
        waiting = rng.permutation(np.flatnonzero(done < steps))
        chosen = waiting[: rng.integers(1, len(waiting) + 1)]  # any subset, any order
        y = pool.step([ids[i] for i in chosen], u[chosen, done[chosen]])
        out[chosen, done[chosen]] = y
        done[chosen] += 1
    for i in range(n):
        assert_agree(out[i], alone(controllers[driver[i]], u[i]), layout)


def test_sessions_reset_close_and_reuse_slots_without_touching_the_others() -> None:
    controllers = [with_feedback(k, delay=1) for k in range(2)]
    pool = compile_sessions(controllers)
    u = generator(10, "test", "u").random((3, 8, N_IN))
    a, b = pool.open(0), pool.open(1)
    ref_a, ref_b = alone(controllers[0], u[0]), alone(controllers[1], u[1])
    for t in range(4):
        np.testing.assert_array_equal(pool.step([a, b], u[:2, t]), np.stack([ref_a[t], ref_b[t]]))
    pool.reset(a)  # a starts over; b goes on
    for t in range(4):
        y = pool.step([b, a], np.stack([u[1, 4 + t], u[0, t]]))
        np.testing.assert_array_equal(y, np.stack([ref_b[4 + t], ref_a[t]]))
    pool.close(b)
    with pytest.raises(KeyError, match="no open session"):
        pool.step([b], u[1, :1])
    c = pool.open(1)  # reuses b's slot, from x = 0
    assert c not in (a, b) and pool.sessions == [a, c] and pool.controller_of(c) == 1
    ref_c = alone(controllers[1], u[2])
    for t in range(4):
        np.testing.assert_array_equal(pool.step([c], u[2, t : t + 1])[0], ref_c[t])
    np.testing.assert_array_equal(pool.step([a], u[0, 4:5])[0], ref_a[4])  # a was untouched


def test_session_pool_rejects_bad_requests() -> None:
    pool = compile_sessions([trained("esn", 0)])
    with pytest.raises(ValueError, match="controller must be an int in \\[0, 1\\)"):
        pool.open(1)
    s = pool.open(0)
    with pytest.raises(ValueError, match="listed twice"):
        pool.step([s, s], np.zeros((2, N_IN)))
    with pytest.raises(ValueError, match="shape"):
        pool.step([s], np.zeros((1, N_IN + 1)))
    assert pool.step([], np.zeros((0, N_IN))).shape == (0, 2)


# --- the contract with reservoirpy --------------------------------------------------------------


def test_the_shipped_kernels_name_what_is_read_of_each_node() -> None:
    from reservoirpy.nodes import Input, Output, Reservoir, Ridge

    kernels = registered()
    assert {Input, Output, Reservoir, Ridge} <= set(kernels)
    for cls, kernel in kernels.items():
        assert kernel.step is cls._step
    assert kernels[Reservoir].reads == ("W", "Win", "bias", "lr", "activation")
    assert kernels[Ridge].reads == ("Wout", "bias")


def test_a_node_whose_step_is_not_reservoirpys_is_refused() -> None:
    controller = trained("esn", 0)
    reservoir = controller.model.named_nodes["reservoir"]
    reservoir._step = lambda state, x: state  # an instance-level override
    with pytest.raises(UnsupportedGraph, match="an instance-level _step"):
        compile_sessions([controller])


def test_the_probe_catches_an_engine_that_disagrees_with_model_step() -> None:
    controllers = [trained("esn", k) for k in range(2)]
    models = [c.model for c in controllers]
    engine = Engine(models, ["a", "b"])
    engine.verify(models)  # agrees as compiled
    index = next(o.index for o in engine.ops if o.kind == "reservoir")
    engine._stacked[index].bias[1] += 1e-12  # one controller's bias off by a rounding
    engine._selections.clear()
    with pytest.raises(UnsupportedGraph, match=r"differs from Model\.step"):
        engine.verify(models)
    # the probe left the models as they were: still at x = 0
    np.testing.assert_array_equal(models[0].named_nodes["reservoir"].state["out"], 0)
