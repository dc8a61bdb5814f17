"""Readout training: the batched solve equals reservoirpy's Ridge/Model fit; warm-up is dropped."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from reservoirpy.nodes import Ridge

from tests.test_models import N_IN, initialised, model_config
from tmaze.models.batched import compile_batched
from tmaze.models.graph import build_model
from tmaze.rng import generator
from tmaze.train import fit_controller, fit_controllers

SCALE = np.array([15.0, 17.0])
WARMUP = 5
RIDGE = 1e-3  # well-conditioned, so the two solvers' rounding stays far below 1e-8


def demos(n: int = 6, t: int = 30) -> tuple[np.ndarray, np.ndarray]:
    rng = generator(0, "test", "train")
    x = rng.random((n, t, N_IN))
    y = np.stack([15 * np.tanh(x[..., 0] - x[..., 3]), 17 * x[..., 1]], axis=-1)
    return x, y + rng.normal(scale=0.5, size=y.shape)


def fit(name: str, x: np.ndarray, y: np.ndarray, batched: bool = True, seed: int = 0):
    model = build_model(model_config(name, units=20, ridge=RIDGE), seed=seed)
    controller, metrics = fit_controller(model, x, y, WARMUP, SCALE, batched=batched)
    return controller, metrics, model.named_nodes["readout"]


@pytest.mark.parametrize("name", ["esn", "deep_esn", "esn_skip", "no_memory"])
def test_batched_readout_equals_reservoirpy_model_fit(name: str) -> None:
    x, y = demos()
    _, m_b, ro_b = fit(name, x, y, batched=True)
    _, m_r, ro_r = fit(name, x, y, batched=False)
    np.testing.assert_allclose(ro_b.Wout, ro_r.Wout, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ro_b.bias, ro_r.bias, rtol=0, atol=1e-8)
    assert m_b["nrmse_turn"] == pytest.approx(m_r["nrmse_turn"], abs=1e-8)
    assert m_b["nrmse_speed"] == pytest.approx(m_r["nrmse_speed"], abs=1e-8)


def test_batched_readout_equals_ridge_fit_on_reservoirpy_states() -> None:
    x, y = demos()
    controller, _, ro = fit("esn", x, y)
    model = controller.model
    reservoir = model.named_nodes["reservoir"]
    states = []
    for episode in x:  # reservoirpy's own states, each episode from x(0) = 0
        model.reset()
        states.append(reservoir.run(episode))
    ridge = Ridge(ridge=RIDGE).fit(states, list(y / SCALE), warmup=WARMUP)
    np.testing.assert_allclose(ro.Wout, ridge.Wout, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ro.bias, ridge.bias, rtol=0, atol=1e-8)
    # and the open-loop prediction of the trained controller is the readout of those states
    pred = controller.run(x[0])
    np.testing.assert_allclose(pred, (states[0] @ ridge.Wout + ridge.bias) * SCALE, atol=1e-8)


@pytest.mark.parametrize("batched", [True, False])
def test_warmup_steps_are_dropped(batched: bool) -> None:
    x, y = demos()
    _, _, ro = fit("esn", x, y, batched)
    corrupt = y.copy()
    corrupt[:, :WARMUP] = 1e3
    _, _, ro_c = fit("esn", x, corrupt, batched)
    np.testing.assert_allclose(ro_c.Wout, ro.Wout, rtol=0, atol=1e-12)
    # ... while the first kept step does count
    corrupt = y.copy()
    corrupt[:, WARMUP] = 1e3
    _, _, ro_k = fit("esn", x, corrupt, batched)
    assert np.abs(ro_k.Wout - ro.Wout).max() > 1e-3


@pytest.mark.parametrize("batched", [True, False])
def test_every_episode_starts_from_zero_state(batched: bool) -> None:
    # If a state leaked from one episode into the next, the order would matter.
    x, y = demos()
    _, _, ro = fit("leaky_esn", x, y, batched)
    _, _, ro_rev = fit("leaky_esn", x[::-1], y[::-1], batched)
    np.testing.assert_allclose(ro_rev.Wout, ro.Wout, rtol=0, atol=1e-8)
    # reservoirpy starts every series of a fit from the model's current state: a model that
    # has already run must still be trained from x(0) = 0
    model = build_model(model_config("leaky_esn", units=20, ridge=RIDGE), seed=0)
    model.initialize(x[0], y[0] / SCALE)
    model.named_nodes["reservoir"].run(x[0])
    assert np.abs(model.named_nodes["reservoir"].state["out"]).max() > 0.01
    fit_controller(model, x, y, WARMUP, SCALE, batched=batched)
    np.testing.assert_allclose(model.named_nodes["readout"].Wout, ro.Wout, rtol=0, atol=1e-8)


def test_metrics_are_finite_nrmse_and_the_model_is_ready_to_step() -> None:
    x, y = demos()
    controller, metrics, _ = fit("esn", x, y)
    assert {"nrmse_turn", "nrmse_speed"} <= metrics.keys()
    assert all(np.isfinite(v) for v in metrics.values())
    # the targets are a noisy function of the current inputs: well below 1 (the mean)
    assert 0 < metrics["nrmse_turn"] < 0.5 and 0 < metrics["nrmse_speed"] < 0.5
    assert metrics["n_samples"] == x.shape[0] * (x.shape[1] - WARMUP)
    # a fitted model is left at x = 0: stepping equals a fresh run
    first = controller.step(x[0, 0])
    np.testing.assert_allclose(first, controller.run(x[0])[0], atol=1e-12)


def test_a_nan_weight_gives_nan_commands_without_raising() -> None:
    x, y = demos()
    controller, _, ro = fit("esn", x, y)
    ro.Wout[0, 0] = np.nan
    controller.reset()
    out = controller.step(x[0, 0])
    assert np.isnan(out[0]) and np.isfinite(out[1])
    policy = compile_batched([controller])
    policy.reset(np.array([0, 0]))
    out = policy.step(x[:2, 0])
    assert np.isnan(out[:, 0]).all() and np.isfinite(out[:, 1]).all()


def test_bad_shapes_raise() -> None:
    x, y = demos()
    model = build_model(model_config("esn"), seed=0)
    with pytest.raises(ValueError, match="warmup"):
        fit_controller(model, x, y, x.shape[1], SCALE)
    with pytest.raises(ValueError, match="must match"):
        fit_controller(model, x, y[:, :-1], WARMUP, SCALE)


def test_fitting_several_models_at_once_equals_fitting_each_alone() -> None:
    x, y = demos()
    inputs = [x, x[::-1], x * 0.5]
    targets = [y, y[::-1], y]
    models = [build_model(model_config("esn", units=20, ridge=RIDGE), seed=k) for k in range(3)]
    together = fit_controllers(models, inputs, targets, WARMUP, SCALE)
    for k, (controller, metrics) in enumerate(together):
        alone = build_model(model_config("esn", units=20, ridge=RIDGE), seed=k)
        _, m_alone = fit_controller(alone, inputs[k], targets[k], WARMUP, SCALE)
        np.testing.assert_array_equal(
            controller.model.named_nodes["readout"].Wout, alone.named_nodes["readout"].Wout
        )
        assert metrics == m_alone


def test_reservoir_weights_do_not_depend_on_what_the_process_built_before() -> None:
    """reservoirpy rescales W by ARPACK's spectral radius (eigs with a fixed start vector);
    a weight drawn after others, or in a fresh process, is the same to the last bit, so
    controllers can be trained in any order and in worker processes."""
    import subprocess
    import sys

    code = (
        "import hashlib, numpy as np\n"
        "from tests.test_models import initialised, model_config\n"
        "from tmaze.models.graph import build_model\n"
        "m = initialised(build_model(model_config('esn', units=200), seed=3))\n"
        "W = m.named_nodes['reservoir'].W\n"
        "print(hashlib.sha256(W.data.tobytes() + W.indices.tobytes()).hexdigest())\n"
    )
    for k in (5, 4):  # other reservoirs first, in this process
        initialised(build_model(model_config("esn", units=200), seed=k))
    w = initialised(build_model(model_config("esn", units=200), seed=3)).named_nodes["reservoir"].W
    here = hashlib.sha256(w.data.tobytes() + w.indices.tobytes()).hexdigest()
    fresh = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    ).stdout.strip()
    assert fresh == here


def test_demonstrations_of_several_controllers_in_one_batch_equal_one_at_a_time() -> None:
    from dataclasses import asdict

    from tests.conftest import compose_config
    from tmaze.config import DemonstratorConfig, EnvConfig, RobotConfig, to_object
    from tmaze.demonstrator import collect_demonstration_sets, collect_demonstrations

    cfg = compose_config("paper", ["demonstrator.n_demos=4", "robot=sensors3"])
    env, robot = to_object(cfg.env, EnvConfig), to_object(cfg.robot, RobotConfig)
    demo_cfg = to_object(cfg.demonstrator, DemonstratorConfig)
    keys = [("train", "A", 3, r) for r in range(3)]
    together = collect_demonstration_sets(env, robot, demo_cfg, 0, keys, progress=False)
    for key, demos in zip(keys, together, strict=True):
        alone = collect_demonstrations(env, robot, demo_cfg, 0, key=key, progress=False)
        for name, value in asdict(alone).items():
            np.testing.assert_array_equal(getattr(demos, name), value, err_msg=name)
    assert not np.array_equal(together[0].inputs, together[1].inputs)
