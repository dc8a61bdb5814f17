"""Planted products: whoever can write the store can write any file of a product *and* its
manifest, so every check here rewrites the digests too. Each plant must be one line of
:class:`~tmaze.products.ProductError` naming the file (and array or key) before any weight
reaches a kernel -- never a crash, a traceback, a silently different controller, or code run."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from reservoirpy.node import Node

from tmaze.models.store import load_controllers
from tmaze.products import ProductError, read_manifest, sha256_file

W = "0/reservoir/W/csr_array"
WIN = "0/reservoir/Win/csr_array"


@pytest.fixture(scope="module")
def product(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real controllers product: one trained 40-unit ESN (14 inputs, 2 outputs)."""
    from tests.test_store import trained
    from tmaze.models.store import save_controllers

    cfg, result = trained(n=1)
    d = tmp_path_factory.mktemp("product") / "c"
    save_controllers([result[0].controller], cfg.model, d, {"seed": 0})
    return d


class Plant:
    """A copy of the product that an attacker edits, digests rewritten to match."""

    def __init__(self, source: Path, directory: Path) -> None:
        shutil.copytree(source, directory)
        self.dir = directory
        self.manifest = json.loads((directory / "manifest.json").read_text())

    @property
    def meta(self) -> dict:
        return self.manifest["metadata"]

    def arrays(self) -> dict[str, np.ndarray]:
        with np.load(self.dir / "weights.npz") as data:
            return {k: data[k] for k in data.files}

    def write(self, name: str, data: bytes | str) -> None:
        path = self.dir / name
        path.write_bytes(data.encode() if isinstance(data, str) else data)
        if name in self.manifest["files"]:
            self.manifest["files"][name] = sha256_file(path)

    def save_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        np.savez(self.dir / "weights.npz", **arrays)
        self.manifest["files"]["weights.npz"] = sha256_file(self.dir / "weights.npz")

    def edit_arrays(self, edit: Callable[[dict[str, np.ndarray]], None]) -> None:
        arrays = self.arrays()
        edit(arrays)
        self.save_arrays(arrays)

    def model_yaml(self) -> str:
        return (self.dir / "model.yaml").read_text()

    def load(self, **kwargs):
        (self.dir / "manifest.json").write_text(json.dumps(self.manifest))
        return load_controllers(self.dir, **kwargs)


@pytest.fixture
def plant(product: Path, tmp_path: Path) -> Plant:
    return Plant(product, tmp_path / "planted")


def refused(plant: Plant, match: str, **kwargs) -> str:
    """The one-line ProductError loading ``plant`` raises; it must match ``match``."""
    with pytest.raises(ProductError, match=match) as err:
        plant.load(**kwargs)
    message = str(err.value)
    assert "\n" not in message, message
    return message


def test_an_unedited_copy_still_loads_and_runs(plant: Plant) -> None:
    plant.edit_arrays(lambda a: None)  # rewritten by np.savez, same arrays
    (controller,) = plant.load()
    assert np.all(np.isfinite(controller.run(np.full((5, 14), 0.5))))


# --- the manifest lists exactly the product's files -------------------------------------


@pytest.mark.parametrize(
    "edit",
    [
        pytest.param(lambda m: m.update(files={}), id="no files"),
        pytest.param(lambda m: m["files"].pop("weights.npz"), id="weights not listed"),
        pytest.param(lambda m: m["files"].pop("model.yaml"), id="model not listed"),
        pytest.param(lambda m: m["files"].update({"extra.txt": "0" * 64}), id="extra file"),
    ],
)
def test_a_manifest_lists_exactly_the_files_of_its_kind(plant: Plant, edit) -> None:
    (plant.dir / "extra.txt").write_text("x")
    plant.edit_arrays(lambda a: a.update({"0/readout/Wout": -a["0/readout/Wout"]}))
    edit(plant.manifest)
    message = refused(plant, r"a 'controllers' product lists exactly model\.yaml, weights\.npz")
    assert message.startswith(str(plant.dir / "manifest.json"))


def test_a_dataset_manifest_with_no_files_verifies_nothing_and_is_refused(tmp_path: Path) -> None:
    (tmp_path / "manifest.json").write_text(
        json.dumps({"kind": "demonstrations", "format": "f/1", "files": {}, "metadata": {}})
    )
    with pytest.raises(ProductError, match=r"lists exactly demos\.npz"):
        read_manifest(tmp_path, "demonstrations", ("f/1",))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda m: m.pop("metadata"), r"metadata lacks n_controllers"),
        (lambda m: m["metadata"].update(n_controllers="1"), r"n_controllers: got '1'"),
        (lambda m: m["metadata"].update(n_controllers=True), r"n_controllers: got True"),
        (lambda m: m["metadata"].update(n_controllers=0), r"n_controllers: got 0"),
        (lambda m: m["metadata"].update(names=["a", "b"]), r"names: got \['a', 'b'\]"),
        (lambda m: m["metadata"].update(names=[3]), r"names: got \[3\]"),
        (lambda m: m["metadata"].update(output_scale=[[15.0]]), r"output_scale: got"),
        (lambda m: m["metadata"].update(output_scale=[[15.0, "x"]]), r"output_scale: got"),
        (lambda m: m["metadata"].update(output_scale=[[15.0, float("nan")]]), r"output_scale"),
        (lambda m: m["metadata"].update(node_dims=[]), r"node_dims: got \[\]"),
        (lambda m: m["metadata"]["node_dims"].update(readout=[40.5, 2]), r"node_dims\.readout"),
        (lambda m: m["metadata"]["node_dims"].update(input=[2**40, 2**40]), r"node_dims\.input"),
        (lambda m: m.update(metadata=[]), r"metadata is not a mapping"),
        (lambda m: m["files"].update({"model.yaml": 7}), r"model\.yaml.*not a sha256"),
    ],
)
def test_manifest_metadata_is_checked(plant: Plant, edit, match: str) -> None:
    edit(plant.manifest)
    refused(plant, match)


# --- every array against the graph it claims to be -------------------------------------


def _set(key: str, value: Callable[[np.ndarray], np.ndarray]):
    def edit(arrays: dict[str, np.ndarray]) -> None:
        arrays[key] = value(arrays[key].copy())

    return edit


def _at(index: int, value: int) -> Callable[[np.ndarray], np.ndarray]:
    def edit(a: np.ndarray) -> np.ndarray:
        a[index] = value
        return a

    return edit


def _swap_rows(p: np.ndarray) -> np.ndarray:
    p[3], p[4] = p[4] + 5, p[3]  # row 3 ends past where row 4 ends
    return p


SPARSE_PLANTS = [
    ("index past the last column", _set(f"{W}/indices", _at(5, 10**8)), r"column index 100000000"),
    ("index = n_cols", _set(f"{W}/indices", _at(0, 40)), r"column index 40 .*outside \[0, 40\)"),
    ("negative index", _set(f"{W}/indices", _at(7, -1)), r"column index -1"),
    ("decreasing indptr", _set(f"{W}/indptr", _swap_rows), r"indptr decreases"),
    ("indptr[0] != 0", _set(f"{W}/indptr", lambda p: p + 1), r"indptr\[0\] is 1"),
    ("indptr[-1] != nnz", _set(f"{W}/indptr", _at(-1, 3)), r"indptr\[-1\] is 3; .* 160"),
    ("indptr too short", _set(f"{W}/indptr", lambda p: p[:-1]), r"indptr has 40 values; .*41"),
    ("float indices", _set(f"{W}/indices", lambda a: a.astype(float)), r"indices is float64"),
    ("uint64 indptr", _set(f"{W}/indptr", lambda a: a.astype(np.uint64)), r"indptr is uint64"),
    ("int data", _set(f"{W}/data", lambda a: a.astype(np.int64)), r"data is int64; .*float64"),
    ("float32 data", _set(f"{WIN}/data", lambda a: a.astype(np.float32)), r"data is float32"),
    ("NaN data", _set(f"{W}/data", _at(0, np.nan)), r"W/csr_array/data holds non-finite"),
    ("inf data", _set(f"{WIN}/data", _at(2, np.inf)), r"Win/csr_array/data holds non-finite"),
    ("2-D data", _set(f"{W}/data", lambda a: a[:, None]), r"data has shape \(160, 1\)"),
    ("short data", _set(f"{W}/data", lambda a: a[:-1]), r"data has 159 values; .*160"),
    ("wide shape", _set(f"{W}/shape", lambda s: np.array([40, 400])), r"W is \(40, 400\)"),
    ("3-D shape", _set(f"{W}/shape", lambda s: np.array([40, 40, 1])), r"shape has 3 values"),
    ("transposed Win", _set(f"{WIN}/shape", lambda s: s[::-1].copy()), r"Win is \(14, 40\)"),
]


@pytest.mark.parametrize(
    ("edit", "match"), [p[1:] for p in SPARSE_PLANTS], ids=[p[0] for p in SPARSE_PLANTS]
)
def test_sparse_weights_get_a_full_format_check(plant: Plant, edit, match: str) -> None:
    plant.edit_arrays(edit)
    message = refused(plant, match)
    assert message.startswith(str(plant.dir / "weights.npz") + ": 0/reservoir/")


def test_a_planted_out_of_range_index_never_crashes_a_consumer(plant: Plant) -> None:
    """It segfaulted both reservoirpy's step (scipy's csr_matvec) and the batched engine."""
    plant.edit_arrays(_set(f"{W}/indices", _at(5, 10**8)))
    (plant.dir / "manifest.json").write_text(json.dumps(plant.manifest))
    code = textwrap.dedent(
        f"""
        import numpy as np
        from tmaze.models.batched import compile_batched
        from tmaze.models.store import load_controllers
        from tmaze.products import ProductError
        try:
            (c,) = load_controllers({str(plant.dir)!r})
            c.run(np.ones((3, 14)))
            compile_batched([c] * 8).step(np.ones((8, 14)))
        except ProductError as err:
            print("refused:", err)
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert done.stdout.startswith("refused: ") and "column index 100000000" in done.stdout


DENSE_PLANTS = [
    ("Wout transposed", _set("0/readout/Wout", lambda a: a.T.copy()), r"Wout has shape \(2, 40\)"),
    ("Wout 3 outputs", _set("0/readout/Wout", lambda a: np.zeros((40, 3))), r"\(40, 3\)"),
    ("Wout 1-D", _set("0/readout/Wout", lambda a: a.reshape(-1)), r"Wout has shape \(80,\)"),
    ("bias 3 values", _set("0/readout/bias", lambda a: np.zeros(3)), r"bias has shape \(3,\)"),
    ("int Wout", _set("0/readout/Wout", lambda a: a.astype(np.int64)), r"Wout is int64"),
    ("bool bias", _set("0/readout/bias", lambda a: a > 0), r"bias is bool"),
    ("complex Wout", _set("0/readout/Wout", lambda a: a + 0j), r"Wout is complex128"),
    ("NaN Wout", _set("0/readout/Wout", _at(0, np.nan)), r"Wout holds non-finite"),
]


@pytest.mark.parametrize(
    ("edit", "match"), [p[1:] for p in DENSE_PLANTS], ids=[p[0] for p in DENSE_PLANTS]
)
def test_dense_weights_must_fit_their_node(plant: Plant, edit, match: str) -> None:
    plant.edit_arrays(edit)
    message = refused(plant, match)
    assert message.startswith(str(plant.dir / "weights.npz") + ": 0/readout/")
    if "shape" in match:
        assert "; the readout (Ridge, 40 inputs, 2 outputs) needs (" in message


def test_a_dense_weight_of_the_wrong_shape_is_refused_like_a_sparse_one(plant: Plant) -> None:
    def dense_w(arrays: dict[str, np.ndarray]) -> None:
        for part in ("data", "indices", "indptr", "shape"):
            arrays.pop(f"{W}/{part}")
        arrays["0/reservoir/W"] = np.zeros((40, 41))

    plant.edit_arrays(dense_w)
    refused(plant, r"weights\.npz: 0/reservoir/W has shape \(40, 41\); .*needs \(40, 40\)")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (
            lambda a: a.update({"0/reservoir/bias": np.zeros(40)}),
            r"0/reservoir/bias is not a weight",
        ),
        (lambda a: a.update({"0/input/W": np.zeros(3)}), r"0/input/W is not a weight"),
        (lambda a: a.update({"0/ghost/W": np.zeros(3)}), r"node 'ghost' is not in the graph"),
        (lambda a: a.pop("0/readout/bias"), r"lacks readout/bias"),
        (lambda a: a.pop(f"{W}/indptr"), r"0/reservoir/W/csr_array lacks indptr"),
        (lambda a: a.update({"0/reservoir/W": np.zeros((40, 40))}), r"W is stored twice"),
        (lambda a: a.update({"x/reservoir/W": np.zeros(3)}), r"unexpected entry 'x/reservoir/W'"),
        (lambda a: a.update({"01/reservoir/W": np.zeros(3)}), r"unexpected entry '01/"),
        (lambda a: a.update({"0/reservoir/W/coo/data": np.zeros(3)}), r"unexpected entry"),
        (
            lambda a: a.update({"1/readout/Wout": np.zeros((40, 2))}),
            r"weights for controllers \[0, 1\]; manifest\.json says 1",
        ),
        (lambda a: a.update({"0/readout/Wout/csr_array/x": np.zeros(3)}), r"unexpected entry"),
    ],
)
def test_the_arrays_are_exactly_the_graphs_weights(plant: Plant, edit, match: str) -> None:
    plant.edit_arrays(edit)
    refused(plant, match)


@pytest.mark.parametrize(
    ("node", "dims", "match"),
    [
        (
            "readout",
            [7, 2],
            r"node_dims\.readout is \[7, 2\]; the graph in model\.yaml gives \[40, 2\]",
        ),
        ("readout", [40, 3], r"node_dims\.readout is \[40, 3\]; .*\[40, 2\]"),
        ("reservoir", [14, 41], r"node_dims\.reservoir is \[14, 41\]; .*\[14, 40\]"),
        ("input", [3, 3], r"node_dims\.reservoir is \[14, 40\]; .*\[3, 40\]"),
        ("input", [14, 15], r"node_dims\.input is \[14, 15\]; .*\[14, 14\]"),
        ("ghost", [1, 1], r"node_dims names \['ghost', 'input', 'readout', 'reservoir'\]"),
    ],
)
def test_node_dims_are_checked_against_the_graph(plant: Plant, node, dims, match) -> None:
    plant.meta["node_dims"][node] = dims
    message = refused(plant, match)
    assert message.startswith(str(plant.dir / "manifest.json"))


def test_controllers_beyond_the_weights_are_refused(plant: Plant) -> None:
    plant.meta.update(n_controllers=2, names=["a", "b"], output_scale=[[15.0, 17.0]] * 2)
    refused(plant, r"weights for controllers \[0\]; manifest\.json says 2")


# --- data never chooses its own trust -----------------------------------------------------


@pytest.fixture
def planted_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A module whose import leaves a marker file (as a planted one would run its code)."""
    marker = tmp_path / "imported"
    (tmp_path / "plantedmod.py").write_text(
        f"from pathlib import Path\nPath({str(marker)!r}).write_text('ran')\nclass Ridge: pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "plantedmod", raising=False)
    yield marker
    sys.modules.pop("plantedmod", None)


def test_a_products_own_allowlist_is_never_honoured(plant: Plant, planted_module: Path) -> None:
    text = plant.model_yaml().replace("reservoirpy.nodes.Ridge", "plantedmod.Ridge")
    plant.write("model.yaml", text + "allowed_modules: [plantedmod]\n")
    message = refused(plant, r"model\.yaml: allowed_modules \['plantedmod'\] is not honoured")
    assert "model.allowed_modules of your config or command line: none" in message
    assert not planted_module.exists() and "plantedmod" not in sys.modules
    # the user's allowlist is what applies: listed there, the module is trusted (and imported)
    refused(plant, r"'plantedmod\.Ridge' is type, not a Node class", allowed_modules=["plantedmod"])
    assert planted_module.exists()


def test_a_target_outside_the_users_allowlist_is_never_imported(
    plant: Plant, planted_module: Path
) -> None:
    plant.write(
        "model.yaml", plant.model_yaml().replace("reservoirpy.nodes.Ridge", "plantedmod.Ridge")
    )
    message = refused(plant, r"model\.yaml: model\.nodes\.readout\._target_: .*outside the allowed")
    assert message.startswith(str(plant.dir / "model.yaml"))
    assert not planted_module.exists() and "plantedmod" not in sys.modules


def test_the_users_allowlist_is_checked_too(plant: Plant) -> None:
    from tmaze.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^model\.allowed_modules\[0\]: got 'a b'"):
        plant.load(allowed_modules=["a b"])


def test_interpolations_in_a_product_are_never_resolved(
    plant: Plant, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("TMAZE_PLANTED_SECRET", "s3cr3t")
    text = plant.model_yaml().replace("name: esn", "name: ${oc.env:TMAZE_PLANTED_SECRET}")
    plant.write("model.yaml", text)
    message = refused(plant, r"model\.yaml line 1: .*\$\{oc\.env:TMAZE_PLANTED_SECRET\}")
    assert "s3cr3t" not in message and "interpolation" in message


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda t: t + "edges: [\n", r"line \d+: not valid YAML"),
        (lambda t: t.replace("  readout:", "\treadout:"), r"line 11: a tab character"),
        (lambda t: t + "name: other\n", r"line 19: duplicate key 'name' \(first on line 1\)"),
        (
            lambda t: t.replace("name: esn", "name: !!python/object/apply:os.system ['true']"),
            r"line 1: not valid YAML \(could not determine a constructor for the tag "
            r"'tag:yaml\.org,2002:python/object/apply:os\.system'\)",
        ),
        (lambda t: t.replace("name: esn", "name: !custom x"), r"line 1: .*tag '!custom'"),
        (lambda t: t.replace("ridge: 1.0e-06", "ridge: 2001-01-01"), r"line \d+: .*timestamp"),
        (lambda t: "a: &x [1]\nb: *x\n", r"line 2: an alias"),
        (lambda t: "[" * 5000 + "]" * 5000, r"model\.yaml: nested too deeply"),
        (
            lambda t: "name: x\n" + "#" * (1 << 20),
            r"model\.yaml: \d+ bytes; a product.s YAML file is at most",
        ),
        (lambda t: b"name: \xff\n", r"model\.yaml: not UTF-8"),
        (lambda t: "- 1\n", r"model\.yaml: model: got \[1\]"),
    ],
)
def test_a_bad_model_file_is_one_line_with_its_line(plant: Plant, edit, match: str) -> None:
    text = edit(plant.model_yaml())
    plant.write("model.yaml", text)
    message = refused(plant, match)
    assert message.startswith(str(plant.dir / "model.yaml"))


# --- a custom node's weights are checked against a freshly built copy of the graph --------


class Gain(Node):
    """A custom node with a weight of its own: out = gain * x."""

    def __init__(self, name: str | None = None) -> None:
        self.name = name
        self.state = {}
        self.gain = None

    def initialize(self, x, y=None) -> None:
        self._set_input_dim(x)
        self.output_dim = self.input_dim
        if self.gain is None:
            self.gain = np.ones(self.input_dim)
        self.state = {"out": np.zeros((self.output_dim,))}
        self.initialized = True

    def _step(self, state, x):
        return {"out": self.gain * x}


@pytest.fixture
def gain_product(tmp_path: Path) -> Path:
    from tests.test_models import N_IN, initialised, model_config
    from tmaze.models.controller import Controller
    from tmaze.models.graph import build_model
    from tmaze.models.store import save_controllers

    cfg = model_config("esn", units=20)
    cfg.nodes["gain"] = {"_target_": "tests.test_planted.Gain"}
    cfg.allowed_modules = ["tests.test_planted"]
    cfg.edges = [["input", "gain"], ["gain", "reservoir"], ["reservoir", "readout"]]
    model = initialised(build_model(cfg, seed=3))
    rng = np.random.default_rng(4)
    model.named_nodes["gain"].gain = rng.uniform(0.5, 2.0, N_IN)
    readout = model.named_nodes["readout"]
    readout.Wout, readout.bias = rng.normal(size=(20, 2)), rng.normal(size=2)
    original = Controller(model, np.array([15.0, 17.0]))
    save_controllers([original], cfg, tmp_path / "c")
    (loaded,) = load_controllers(tmp_path / "c", allowed_modules=["tests.test_planted"])
    u = rng.random((10, N_IN))
    assert np.array_equal(original.run(u), loaded.run(u))
    return tmp_path / "c"


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (_set("0/gain/gain", lambda a: a[:-1]), r"0/gain/gain has shape \(5,\); the gain "),
        (_set("0/gain/gain", lambda a: a.astype(np.float32)), r"0/gain/gain is float32"),
        (_set("0/gain/gain", _at(0, np.inf)), r"0/gain/gain holds non-finite"),
        (lambda a: a.pop("0/gain/gain"), r"controller 0 lacks gain/gain \(Gain needs gain\)"),
        (lambda a: a.update({"0/gain/other": np.ones(6)}), r"0/gain/other is not a weight"),
    ],
)
def test_a_custom_nodes_weights_must_be_those_of_a_fresh_copy(
    gain_product: Path, tmp_path: Path, edit, match: str
) -> None:
    plant = Plant(gain_product, tmp_path / "planted")
    plant.edit_arrays(edit)
    refused(plant, match, allowed_modules=["tests.test_planted"])


def test_the_pyfunc_loader_takes_custom_modules_from_the_users_environment(
    gain_product: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """models-from-code: the logged model's own file cannot widen the allowlist; the user's
    ``TMAZE_ALLOWED_MODULES`` can."""
    from types import SimpleNamespace

    from tmaze.tracking.pyfunc_controller import ALLOWED_MODULES_ENV, ControllerModel

    context = SimpleNamespace(artifacts={"controller": str(gain_product)})
    monkeypatch.delenv(ALLOWED_MODULES_ENV, raising=False)
    with pytest.raises(ProductError, match=r"tests\.test_planted"):
        ControllerModel().load_context(context)
    monkeypatch.setenv(ALLOWED_MODULES_ENV, "numpy, tests.test_planted")
    model = ControllerModel()
    model.load_context(context)
    assert model.predict(None, np.full((4, 6), 0.5)).shape == (4, 2)
