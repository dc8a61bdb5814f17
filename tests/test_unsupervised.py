"""Unsupervised nodes in the train stage (issue 21, item 3): ``IPReservoir`` adapts its gains
``a`` and biases ``b`` on the demonstrations before the readout is fitted, deterministically
for a seed; the adapted node is saved, reloaded and run on the batched engine bit for bit; a
planted product with a wrong-shaped ``a`` is refused before any kernel sees it."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import compose_config
from tests.test_batched import ASSIGNMENT, T, assert_agree, batched, reference
from tmaze.models.batched import Engine, compile_batched
from tmaze.models.kernels import kernel_for
from tmaze.models.kernels.ip_reservoir import IPReservoirKernel
from tmaze.models.store import load_controllers, save_controllers
from tmaze.products import ProductError, sha256_file
from tmaze.protocol import train_one
from tmaze.rng import generator
from tmaze.serve.engine import ENGINES, make_engine

UNITS = 40


def ip_config(seed: int = 0, *extra: str):
    return compose_config(
        "paper",
        [
            "model=ip_esn",
            "demonstrator.n_demos=4",
            f"model.nodes.reservoir.units={UNITS}",
            f"seed={seed}",
            *extra,
        ],
    )


def adapted(seed: int, reservoir: int = 0, *extra: str):
    cfg = ip_config(seed, *extra)
    return cfg, train_one(cfg, reservoir).controller


def gains(controller) -> tuple[np.ndarray, np.ndarray]:
    node = controller.model.named_nodes["reservoir"]
    return node.a.copy(), node.b.copy()


@pytest.fixture(scope="module")
def trained():
    """Three controllers of one cell (seed 0), trained by the train stage."""
    cfg = ip_config(0)
    return cfg, [train_one(cfg, r).controller for r in range(3)]


def test_ip_reservoir_adapts_in_the_train_stage_deterministically(trained, caplog) -> None:
    _, (first, second, _) = trained
    a, b = gains(first)
    assert a.shape == b.shape == (UNITS,)
    # moved from reservoirpy's initial a = 1, b = 0, every unit
    assert np.all(a != 1.0) and np.all(b != 0.0)
    assert not np.array_equal(gains(second)[0], a)  # its own weights, its own demos
    with caplog.at_level(logging.WARNING):
        _, again = adapted(0)
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    for x, y in zip(gains(again), (a, b), strict=True):
        assert np.array_equal(x, y)  # the same seed: the same adaptation, bit for bit
    _, other = adapted(1)
    assert not np.array_equal(gains(other)[0], a)
    # more epochs go further from the initial gains
    _, longer = adapted(0, 0, "model.nodes.reservoir.epochs=3")
    assert np.abs(gains(longer)[0] - 1).mean() > np.abs(a - 1).mean()


@pytest.mark.parametrize("layout", ["sparse", "dense"])
def test_the_adapted_node_runs_on_the_batched_engine_bit_for_bit(trained, layout: str) -> None:
    _, controllers = trained
    node = controllers[0].model.named_nodes["reservoir"]
    assert isinstance(kernel_for(node), IPReservoirKernel)
    # the probe steps IPReservoir's own _step beside the kernel
    names = ["a", "b", "c"]
    engine = Engine([c.model for c in controllers], names, with_readout=True, layout=layout)
    engine.verify([c.model for c in controllers])
    assert engine.exact == (layout == "sparse")  # dense: one GEMM, equal to rounding
    u = generator(1, "test", "u").random((T, len(ASSIGNMENT), controllers[0].n_inputs))
    policy = compile_batched(controllers, layout=layout)
    assert policy is not None and policy.layout == layout
    assert_agree(batched(policy, ASSIGNMENT, u), reference(controllers, ASSIGNMENT, u), layout)


def test_saved_and_reloaded_controllers_reproduce_the_adapted_node(trained, tmp_path) -> None:
    cfg, originals = trained
    sha = save_controllers(originals, cfg.model, tmp_path / "c", {"seed": 0})
    loaded = load_controllers(tmp_path / "c", sha)
    u = np.random.default_rng(1).random((30, originals[0].n_inputs))
    for a, b in zip(originals, loaded, strict=True):
        for x, y in zip(gains(a), gains(b), strict=True):
            assert np.array_equal(x, y)
        assert np.array_equal(a.run(u), b.run(u))
    pa, pb = compile_batched(originals), compile_batched(loaded)
    assignment = np.array([0, 1, 1, 0])
    pa.reset(assignment)
    pb.reset(assignment)
    for t in range(30):
        x = np.repeat(u[t : t + 1], 4, axis=0)
        assert np.array_equal(pa.step(x), pb.step(x))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda a: a[:-1], r"0/reservoir/a has shape \(39,\); the reservoir"),
        (lambda a: a.astype(np.float32), r"0/reservoir/a is float32; a weight is float64"),
        (lambda a: np.full_like(a, np.nan), r"0/reservoir/a holds non-finite values"),
    ],
)
def test_a_planted_gain_is_refused_before_any_kernel_sees_it(
    trained, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, edit, match
) -> None:
    cfg, originals = trained
    d = tmp_path / "c"
    save_controllers(originals[:1], cfg.model, d, {"seed": 0})
    with np.load(d / "weights.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["0/reservoir/a"] = edit(arrays["0/reservoir/a"])
    np.savez(d / "weights.npz", **arrays)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["files"]["weights.npz"] = sha256_file(d / "weights.npz")  # the digests rewritten
    (d / "manifest.json").write_text(json.dumps(manifest))
    seen = []
    monkeypatch.setattr(IPReservoirKernel, "check", lambda self, node, r: seen.append(node))
    with pytest.raises(ProductError, match=match) as err:
        load_controllers(d)
    assert "\n" not in str(err.value) and str(err.value).startswith(str(d / "weights.npz"))
    assert seen == []


def test_trainer_batched_false_trains_the_same_adapted_controller(trained) -> None:
    # reservoirpy's Model.fit would refit the IPReservoir on its own terms (its state carried
    # across episodes): with an unsupervised node the features come from the engine anyway
    _, controllers = trained
    _, unbatched = adapted(0, 0, "trainer.batched=false")
    for x, y in zip(gains(unbatched), gains(controllers[0]), strict=True):
        assert np.array_equal(x, y)
    readouts = [c.model.named_nodes["readout"] for c in (unbatched, controllers[0])]
    assert np.array_equal(readouts[0].Wout, readouts[1].Wout)


def test_the_cost_estimate_counts_an_ip_reservoir_as_a_reservoir() -> None:
    from tmaze.budget import _network

    esn = _network(compose_config("paper", ["model=esn"]).model, 7)
    ip = _network(compose_config("paper", ["model=ip_esn"]).model, 7)
    assert ip.state_size == esn.state_size and ip.features == esn.features
    assert ip.ops_per_step == esn.ops_per_step


def test_a_node_behind_a_reservoir_is_fitted_on_what_reaches_it(caplog) -> None:
    from reservoirpy import Model

    from tests.test_batched import SCALE, demos
    from tmaze.models.graph import build_model
    from tmaze.train import fit_controller, node_inputs

    units = 60  # > its 20 + 6 inputs, with every input connected: Win has full column rank
    cfg = {
        "name": "deep_ip",
        "nodes": {
            "pre": {"_target_": "reservoirpy.nodes.Reservoir", "units": 20, "sr": 0.9},
            "late": {"_target_": "reservoirpy.nodes.Reservoir", "units": 6, "sr": 0.9},
            "ip": {
                "_target_": "reservoirpy.nodes.IPReservoir",
                "units": units,
                "sr": 0.9,
                "input_connectivity": 1.0,
                "bias": 0.0,
                "sigma": 0.1,
                "epochs": 2,
            },
            "readout": {"_target_": "reservoirpy.nodes.Ridge", "ridge": 1e-4},
        },
        # pre's output and late's of 2 steps ago (reservoirpy joins each source once)
        "edges": [
            ["input", "pre"],
            ["input", "late"],
            ["pre", "ip"],
            ["late", "ip", 2],
            ["ip", "readout"],
            ["late", "readout"],  # a graph has one output
        ],
    }
    x, y = demos(0)
    model = build_model(cfg, seed=0)
    assert isinstance(model, Model)
    with caplog.at_level(logging.WARNING):
        fit_controller(model, x, y, warmup=5, output_scale=SCALE)
    assert [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING] == []
    ip = model.named_nodes["ip"]
    assert np.all(ip.a != 1.0) and np.all(ip.b != 0.0)
    # what reservoirpy's own Model.step feeds the node, recovered from its update
    # r(t) = W x(t-1) + Win u(t) + bias (lr = 1) by least squares on the full-rank Win
    model.reset()
    win, w = (ip.Win.toarray() if hasattr(ip.Win, "toarray") else ip.Win), ip.W
    fed = node_inputs(model, ip, x[0])
    prev = np.zeros(units)
    for t, u in enumerate(x[0]):
        model.step(u)
        got = np.linalg.lstsq(win, ip.state["internal"] - w @ prev - ip.bias, rcond=None)[0]
        np.testing.assert_allclose(got, fed[t], atol=1e-9)
        prev = ip.state["out"].copy()
    assert fed.shape == (len(x[0]), 26)
    late = model.named_nodes["late"]
    late.reset()
    assert np.all(fed[:2, 20:] == 0) and np.array_equal(fed[2:, 20:], late.run(x[0])[:-2])


@pytest.mark.parametrize("kind", ENGINES)
def test_the_serve_engines_step_the_adapted_node_exactly(trained, kind) -> None:
    from tests.test_serve import reference_commands

    _, controllers = trained
    engine = make_engine(controllers[:2], kind)
    assert engine.name == kind  # the sessions engine compiled the IPReservoir kernel
    handles = np.array([engine.open(c) for c in (0, 1)])
    u = generator(2, "test", "serve").random((2, 20, controllers[0].n_inputs))
    got = np.stack([engine.step(handles, u[:, t]) for t in range(u.shape[1])], axis=1)
    for j in range(2):
        assert np.array_equal(got[j], reference_commands(controllers[j], u[j]))
