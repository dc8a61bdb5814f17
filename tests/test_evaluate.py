"""Closed-loop evaluation: determinism, robustness to a diverged readout, both engines agree,
and memory is what solves the task."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import compose_config
from tmaze.protocol import cell_summary, evaluate_controllers, train_controllers, train_one

QUICK = ["protocol.reservoirs=2", "protocol.runs_per_reservoir=6", "demonstrator.n_demos=12"]


def small_cfg(model: str = "esn", *extra: str):
    overrides = [f"model={model}", *QUICK, "model.nodes.reservoir.units=120", *extra]
    if model == "no_memory":
        overrides.remove("model.nodes.reservoir.units=120")
    if model == "deep_esn":
        overrides.remove("model.nodes.reservoir.units=120")
        overrides += ["model.nodes.reservoir1.units=80", "model.nodes.reservoir2.units=80"]
    return compose_config("paper", overrides)


@pytest.mark.parametrize("model", ["esn", "leaky_esn", "deep_esn", "esn_skip"])
def test_batched_and_reference_engines_agree(model):
    cfg = small_cfg(model)
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    cfg.evaluator.engine = "batched"
    fast = evaluate_controllers(cfg, controllers, progress=False)
    cfg.evaluator.engine = "reference"
    slow = evaluate_controllers(cfg, controllers, progress=False)
    np.testing.assert_allclose(fast.outputs, slow.outputs, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fast.outcome, slow.outcome)
    np.testing.assert_allclose(fast.trajectory, slow.trajectory, rtol=0, atol=1e-9)


def test_evaluation_is_deterministic_for_a_seed():
    cfg = small_cfg()
    controllers = [t.controller for t in train_controllers(cfg, progress=False)]
    a = evaluate_controllers(cfg, controllers, progress=False)
    b = evaluate_controllers(cfg, controllers, progress=False)
    assert a.outputs.tobytes() == b.outputs.tobytes()
    assert a.trajectory.tobytes() == b.trajectory.tobytes()
    cfg.seed = 1
    c = evaluate_controllers(cfg, controllers, progress=False)
    assert not np.array_equal(a.trajectory, c.trajectory)


@pytest.mark.parametrize("engine", ["batched", "reference"])
def test_nan_readout_does_not_crash_an_episode(engine):
    cfg = small_cfg("esn", f"evaluator.engine={engine}")
    controller = train_one(cfg, 0).controller
    readout = controller.model.named_nodes["readout"]
    readout.Wout = np.full_like(readout.Wout, np.nan)
    results = evaluate_controllers(cfg, [controller], progress=False)
    assert np.isnan(results.outputs[:, cfg.env.warmup_steps :]).all()
    # NaN executes as "no turn, no speed": the robot stays near its start, scored "neither"
    assert (results.outcome == 2).all()
    assert np.isfinite(results.trajectory).all()


def test_cell_summary_fields_and_consistency():
    cfg = small_cfg()
    results = evaluate_controllers(
        cfg, [t.controller for t in train_controllers(cfg, False)], False
    )
    cell = cell_summary("A", 7, 0.01, results)
    assert cell["n_left"] == cell["n_right"] == 6
    assert cell["paper_left"] == 0.95 and cell["paper_right"] == 0.93
    assert 0 <= cell["left_ci"][0] <= cell["left"] <= cell["left_ci"][1] <= 1
    expected = np.mean(results.outcome == results.sign_side)
    assert cell["overall"] == pytest.approx(expected)
    assert cell["neither"] == pytest.approx(np.mean(results.outcome == 2))


def test_reservoir_memory_is_what_picks_the_goal_side():
    """Closed loop, env A, 7 sensors: both controllers reach an arm, but only the ESN picks the
    signalled one; the memoryless readout cannot remember the sign and picks at chance."""
    picked = {}
    for model in ("esn", "no_memory"):
        cfg = compose_config(
            "paper", [f"model={model}", "protocol.reservoirs=2", "protocol.runs_per_reservoir=40"]
        )
        controllers = [t.controller for t in train_controllers(cfg, progress=False)]
        results = evaluate_controllers(cfg, controllers, progress=False)
        in_arm = results.outcome != 2
        assert in_arm.mean() >= 0.8, model
        picked[model] = float(results.success[in_arm].mean())
    assert picked["esn"] >= 0.85, picked
    assert abs(picked["no_memory"] - 0.5) <= 0.15, picked


def test_an_install_without_the_compiled_kernels_gives_the_same_bits(monkeypatch):
    """Without a C compiler the engine runs scipy's CSR kernel and the numpy ray caster:
    training and the closed loop must come out exactly as with the compiled kernels."""
    from tmaze.models import sparse
    from tmaze.sim import sensors

    if sparse._csr is None or sensors._rays is None:
        pytest.skip("extensions not built: every run here is already the fallback")
    # 10 runs and 12 demos per controller: blocks wide enough for the kernel (>= 8 robots)
    cfg = compose_config(
        "paper",
        [
            "protocol.reservoirs=2",
            "protocol.runs_per_reservoir=10",
            "demonstrator.n_demos=12",
            "model.nodes.reservoir.units=120",
        ],
    )

    def train_and_test():
        trained = train_controllers(cfg, progress=False)
        results = evaluate_controllers(cfg, [t.controller for t in trained], progress=False)
        return [t.metrics for t in trained], results

    compiled_metrics, compiled = train_and_test()
    monkeypatch.setattr(sparse, "_csr", None)
    monkeypatch.setattr(sensors, "_rays", None)
    fallback_metrics, fallback = train_and_test()
    assert compiled_metrics == fallback_metrics
    for field in ("outputs", "trajectory", "inputs", "collisions", "outcome"):
        assert getattr(compiled, field).tobytes() == getattr(fallback, field).tobytes(), field
