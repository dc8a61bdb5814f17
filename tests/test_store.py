"""Controllers and datasets as checksummed data products: exact round trips, refusals."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from tests.conftest import compose_config
from tmaze.config import ConfigError
from tmaze.models.batched import compile_batched
from tmaze.models.controller import Controller
from tmaze.models.graph import build_model
from tmaze.models.store import load_controller_set, load_controllers, save_controllers
from tmaze.products import ProductError, manifest_sha256, read_manifest
from tmaze.protocol import train_one
from tmaze.stages import check_dataset_fits, load_dataset, save_dataset


def trained(model: str = "esn", n: int = 2, extra: tuple[str, ...] = ()):
    overrides = [f"model={model}", "demonstrator.n_demos=4", *extra]
    if model in ("esn", "esn_skip", "leaky_esn"):
        overrides.append("model.nodes.reservoir.units=40")
    cfg = compose_config("paper", overrides)
    return cfg, [train_one(cfg, r) for r in range(n)]


@pytest.mark.parametrize("model", ["esn", "esn_skip", "deep_esn", "no_memory"])
def test_saved_controllers_step_bit_for_bit_like_the_originals(tmp_path, model):
    cfg, result = trained(model)
    originals = [t.controller for t in result]
    sha = save_controllers(originals, cfg.model, tmp_path / "c", {"seed": 0})
    loaded = load_controllers(tmp_path / "c", sha)
    u = np.random.default_rng(1).random((30, originals[0].n_inputs))
    for a, b in zip(originals, loaded, strict=True):
        assert np.array_equal(a.run(u), b.run(u))
        assert b.name == a.name and np.array_equal(b.output_scale, a.output_scale)
    if model != "no_memory":  # the batched engine reads the same weights
        pa, pb = compile_batched(originals), compile_batched(loaded)
        assignment = np.array([0, 1, 1, 0])
        pa.reset(assignment)
        pb.reset(assignment)
        for t in range(30):
            x = np.repeat(u[t : t + 1], 4, axis=0)
            assert np.array_equal(pa.step(x), pb.step(x))


def test_delayed_edges_and_a_custom_node_survive_the_round_trip(tmp_path):
    from tests.test_models import initialised, model_config

    cfg = model_config("esn", units=20)
    cfg.nodes["double"] = {"_target_": "tests.test_batched.Doubler"}
    cfg.allowed_modules = ["tests.test_batched"]  # a custom node's module is listed explicitly
    cfg.edges = [["input", "double"], ["double", "reservoir"], ["reservoir", "readout"]]
    cfg.edges.append(["readout", "reservoir", 1])  # output feedback, one step late
    model = initialised(build_model(cfg, seed=3))
    readout = model.named_nodes["readout"]
    rng = np.random.default_rng(4)
    readout.Wout, readout.bias = rng.normal(size=(readout.input_dim, 2)), rng.normal(size=2)
    original = Controller(model, np.array([15.0, 17.0]))
    save_controllers([original], cfg, tmp_path / "c")
    # the product records its module, but only the user's allowlist (their config) trusts it
    with pytest.raises(ProductError, match=r"\['tests\.test_batched'\] is not honoured"):
        load_controllers(tmp_path / "c")
    loaded = load_controllers(tmp_path / "c", allowed_modules=["tests.test_batched"])[0]
    u = rng.random((25, original.n_inputs))
    assert np.array_equal(original.run(u), loaded.run(u))


def test_the_product_holds_only_arrays_yaml_and_json(tmp_path):
    cfg, result = trained()
    save_controllers([t.controller for t in result], cfg.model, tmp_path / "c")
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == [
        "manifest.json",
        "model.yaml",
        "weights.npz",
    ]
    with np.load(tmp_path / "c" / "weights.npz", allow_pickle=False) as data:
        assert all(data[k].dtype != object for k in data.files)
    manifest = read_manifest(tmp_path / "c", "controllers", ("tmaze.controllers/1",))
    assert manifest["metadata"]["n_controllers"] == 2


def _corrupt(path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flip":
        path.write_bytes(data[:100] + bytes([data[100] ^ 1]) + data[101:])


@pytest.mark.parametrize("how", ["truncate", "flip"])
@pytest.mark.parametrize("file", ["weights.npz", "model.yaml"])
def test_a_damaged_file_is_refused(tmp_path, how, file):
    cfg, result = trained(n=1)
    save_controllers([result[0].controller], cfg.model, tmp_path / "c")
    _corrupt(tmp_path / "c" / file, how)
    with pytest.raises(ProductError, match="sha256 does not match"):
        load_controllers(tmp_path / "c")


def test_a_planted_pickle_never_loads_even_with_a_matching_manifest(tmp_path):
    cfg, result = trained(n=1)
    d = tmp_path / "c"
    save_controllers([result[0].controller], cfg.model, d)

    class Boom:
        def __reduce__(self):
            return (print, ("pwned",))

    (d / "weights.npz").write_bytes(pickle.dumps(Boom()))
    manifest = json.loads((d / "manifest.json").read_text())
    from tmaze.products import sha256_file

    manifest["files"]["weights.npz"] = sha256_file(d / "weights.npz")  # an attacker's rewrite
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ProductError, match="not readable as arrays"):
        load_controllers(d)


def test_a_rewritten_manifest_is_refused_when_the_run_recorded_another(tmp_path):
    cfg, result = trained(n=1)
    d = tmp_path / "c"
    sha = save_controllers([result[0].controller], cfg.model, d)
    manifest = json.loads((d / "manifest.json").read_text())
    manifest["metadata"]["names"] = ["other"]
    (d / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ProductError, match="recorded when it was written"):
        load_controllers(d, sha)
    assert manifest_sha256(d) != sha


def test_a_set_names_its_best_controller_from_its_checked_training_record(tmp_path):
    cfg, result = trained(n=3)
    training = [{"nrmse_turn": 0.4, "n_samples": 10}, {"nrmse_turn": 0.2}, {"nrmse_turn": 0.3}]
    d = tmp_path / "c"
    sha = save_controllers([t.controller for t in result], cfg.model, d, {"training": training})
    found = load_controller_set(d, sha)
    assert found.training == training and found.best == 1
    assert found.select() == found.select("best") == 1
    assert [found.select(i) for i in (0, "2")] == [0, 2]
    for bad in (3, -1, "x", 1.0, True):
        with pytest.raises(ConfigError, match=r"^serve\.reservoir: got .*; allowed: best or a "):
            found.select(bad, "serve.reservoir")
    # without a record only an index names one (a set of one: its only controller)
    save_controllers([t.controller for t in result], cfg.model, tmp_path / "plain")
    plain = load_controller_set(tmp_path / "plain")
    assert plain.training is None and plain.best is None and plain.select(2) == 2
    with pytest.raises(ConfigError, match="record no training nrmse_turn"):
        plain.select()
    save_controllers([result[0].controller], cfg.model, tmp_path / "one")
    assert load_controller_set(tmp_path / "one").select() == 0
    # a record that is not one number-valued mapping per controller, with nrmse_turn, is refused
    for record in (training[:2], [*training[:2], {"nrmse_speed": 0.1}], [*training[:2], "0.3"]):
        manifest = json.loads((d / "manifest.json").read_text())
        manifest["metadata"]["training"] = record
        (d / "manifest.json").write_text(json.dumps(manifest))
        with pytest.raises(ProductError, match=r"metadata\.training: got .*; allowed: a list of 3"):
            load_controller_set(d)


def test_datasets_are_verified_and_must_fit_the_config(tmp_path):
    cfg, result = trained(n=1)
    demos = result[0].demos
    sha = save_dataset(demos, cfg, tmp_path / "demos")
    loaded = load_dataset(tmp_path / "demos" / "demos.npz", sha)
    assert np.array_equal(loaded.inputs, demos.inputs)
    check_dataset_fits(loaded, cfg, "here")
    three = compose_config("paper", ["robot=sensors3"])
    with pytest.raises(ProductError, match="14 inputs"):
        check_dataset_fits(loaded, three, "here")
    _corrupt(tmp_path / "demos" / "demos.npz", "truncate")
    with pytest.raises(ProductError):
        load_dataset(tmp_path / "demos", sha)
    with pytest.raises(ProductError, match=r"no manifest\.json"):
        load_dataset(tmp_path)


def _rewrite_with_matching_manifest(directory, name, data):
    """Replace a product file and its digest, as someone who rewrites the manifest would."""
    from tmaze.products import sha256_file

    (directory / name).write_bytes(data)
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest["files"][name] = sha256_file(directory / name)
    (directory / "manifest.json").write_text(json.dumps(manifest))


def _damaged_zip(path):
    # a member name changed in its local header only: np.load opens it, reading fails
    data = bytearray(path.read_bytes())
    at = data.index(b".npy")
    data[at - 1] ^= 1
    return bytes(data)


@pytest.mark.parametrize("damage", ["damaged zip", "pickle", "missing array"])
@pytest.mark.parametrize("product", ["controllers", "demos"])
def test_a_consistent_manifest_over_a_bad_npz_is_still_one_product_error(tmp_path, product, damage):
    cfg, result = trained(n=1)
    if product == "controllers":
        d, name = tmp_path / "c", "weights.npz"
        save_controllers([result[0].controller], cfg.model, d)

        def load():
            return load_controllers(d)
    else:
        d, name = tmp_path / "demos", "demos.npz"
        save_dataset(result[0].demos, cfg, d)

        def load():
            return load_dataset(d)

    if damage == "damaged zip":
        data = _damaged_zip(d / name)
    elif damage == "pickle":
        data = pickle.dumps({"inputs": np.zeros(3)})
    else:
        with np.load(d / name) as arrays:
            kept = {k: arrays[k] for k in list(arrays.files)[1:]}
        np.savez(tmp_path / "fewer.npz", **kept)
        data = (tmp_path / "fewer.npz").read_bytes()
    _rewrite_with_matching_manifest(d, name, data)
    with pytest.raises(ProductError) as err:
        load()
    assert "\n" not in str(err.value)


def test_the_stages_load_a_custom_node_product_under_the_users_allowlist_only(tmp_path):
    """evaluate's and serve's loaders pass the allowlist of the run's own config (its YAML and
    command line), never one read from the product."""
    from omegaconf import OmegaConf

    from tests.test_models import initialised, model_config
    from tmaze.models.graph import user_allowlist
    from tmaze.serve.stage import load_served_controllers

    cfg = model_config("esn", units=20)
    cfg.nodes["double"] = {"_target_": "tests.test_batched.Doubler"}
    cfg.allowed_modules = ["tests.test_batched"]
    cfg.edges = [["input", "double"], ["double", "reservoir"], ["reservoir", "readout"]]
    model = initialised(build_model(cfg, seed=3))
    readout = model.named_nodes["readout"]
    readout.Wout, readout.bias = np.zeros((readout.input_dim, 2)), np.zeros(2)
    save_controllers([Controller(model, np.array([15.0, 17.0]))], cfg, tmp_path / "c")
    trusting = OmegaConf.create({"model": {"allowed_modules": ["tests.test_batched"]}})
    assert user_allowlist(trusting) == ("tests.test_batched",)
    assert user_allowlist(OmegaConf.create({"model": {}})) == ()
    served = load_served_controllers(tmp_path / "c", None, trusting, "a folder")
    assert len(served.controllers) == 1
    with pytest.raises(ProductError, match="not honoured"):
        load_served_controllers(tmp_path / "c", None, OmegaConf.create({}), "a folder")
