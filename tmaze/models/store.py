"""Trained controllers as data: weight arrays plus the graph config they were built from.

A controllers product is a folder (see :mod:`tmaze.products`)::

    manifest.json   kind "controllers", format "tmaze.controllers/1", sha256 of each file,
                    and metadata: controller names, output scales, node dimensions
    model.yaml      the model graph config (conf/model/*.yaml, resolved)
    weights.npz     every array-valued attribute of every node of every controller
                    (reservoirpy's W, Win, Wout, bias, ...; IPReservoir's adapted gains a
                    and biases b), dense or scipy-sparse by parts

The controllers of a product are a *set*: those of one (env, sensors) pair, controller ``i``
being reservoir ``i``. A product that records each controller's training metrics (metadata
``training``: one mapping per controller with at least ``nrmse_turn``) names its best one
(:attr:`~tmaze.models.controller.ControllerSet.best`: the lowest training ``nrmse_turn``,
training data only);
:func:`load_controller_set` returns them with that record.

Loading treats every file as data from a stranger (whoever can write the store can rewrite a
manifest too), and checks the whole product before any weight reaches a kernel:

- the manifest lists exactly ``model.yaml`` and ``weights.npz``, and its metadata is complete
  (controller count, names, output scales, node dimensions);
- ``model.yaml`` is plain data (:func:`tmaze.products.read_yaml`: no tags, aliases, duplicate
  keys or interpolations) and passes the graph builder's checks
  (:func:`tmaze.models.graph.build_model`); the modules it may take node classes from are the
  caller's ``allowed_modules`` (the user's config), never a list of its own;
- the manifest's ``node_dims`` are the dimensions the graph gives, and every array is exactly
  a weight of its node: the attributes its class has, float64, finite, of the shape its node's
  dimensions need, and a sparse one passes a full CSR/CSC format check (index dtypes, indptr
  from 0 to nnz and never falling, every index in range).

The saved arrays then go into the nodes before they are initialised: no weight is
regenerated, no spectral radius recomputed, nothing unpickled (``allow_pickle=False``). Sparse
matrices keep their stored entry order, so a loaded controller steps bit for bit like the one
that was saved. Every refusal is one line of :class:`~tmaze.products.ProductError` naming the
file and the array or key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse
import yaml
from omegaconf import DictConfig, OmegaConf

from tmaze.errors import ConfigError, shown
from tmaze.models.controller import BEST_BY, INDEX_PATTERN, Controller, ControllerSet
from tmaze.models.graph import readout_teacher
from tmaze.models.sparse import INDEX_DTYPES, compressed_problem
from tmaze.products import (
    MANIFEST,
    ProductError,
    read_arrays,
    read_manifest,
    read_yaml,
    write_manifest,
)

KIND = "controllers"
FORMAT = "tmaze.controllers/1"
MODEL_FILE = "model.yaml"
WEIGHTS_FILE = "weights.npz"

# scipy sparse classes a weight may have, by name (reservoirpy 0.4 builds csr_array)
_SPARSE = {
    "csr_array": scipy.sparse.csr_array,
    "csr_matrix": scipy.sparse.csr_matrix,
    "csc_array": scipy.sparse.csc_array,
    "csc_matrix": scipy.sparse.csc_matrix,
}
_SPARSE_PARTS = ("data", "indices", "indptr", "shape")
_SKIPPED = {"state"}  # per-episode values, zero at every reset
_FLOAT = np.dtype(np.float64)
N_COMMANDS = 2  # a controller's outputs: turn, speed


class _NoAliases(yaml.SafeDumper):
    """Writes a shared object twice rather than as an anchor and alias (read_yaml refuses
    aliases)."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def _weights_of(node: Any) -> dict[str, Any]:
    """Array-valued attributes of a node: its weights (dense or sparse), not its state."""
    out = {}
    for attr, value in vars(node).items():
        if attr in _SKIPPED or attr.startswith("_"):
            continue
        if isinstance(value, np.ndarray) or scipy.sparse.issparse(value):
            out[attr] = value
    return out


def _flatten(index: int, node: str, attr: str, value: Any, arrays: dict[str, np.ndarray]) -> None:
    key = f"{index}/{node}/{attr}"
    if isinstance(value, np.ndarray):
        arrays[key] = value
        return
    kind = type(value).__name__
    if kind not in _SPARSE:
        value = scipy.sparse.csr_array(value)
        kind = "csr_array"
    arrays[f"{key}/{kind}/data"] = value.data
    arrays[f"{key}/{kind}/indices"] = value.indices
    arrays[f"{key}/{kind}/indptr"] = value.indptr
    arrays[f"{key}/{kind}/shape"] = np.asarray(value.shape, dtype=np.int64)


def _unflatten(path: Path, data: Mapping[str, np.ndarray]) -> dict[int, dict[str, dict[str, Any]]]:
    """``weights.npz`` entries as ``{controller: {node: {attr: entry}}}``, where an entry is
    an array (dense) or ``(kind, {part: array})`` (sparse), nothing checked but the keys."""
    out: dict[int, dict[str, dict[str, Any]]] = {}
    for key, value in data.items():
        parts = key.split("/")
        sparse = len(parts) == 5 and parts[3] in _SPARSE and parts[4] in _SPARSE_PARTS
        if not (
            (len(parts) == 3 or sparse)
            and INDEX_PATTERN.fullmatch(parts[0])
            and parts[1]
            and parts[2]
        ):
            raise ProductError(
                f"{path}: unexpected entry {shown(key)}; entries are "
                f"<controller>/<node>/<attribute>[/<{'|'.join(_SPARSE)}>/<part>]"
            )
        i, node, attr = int(parts[0]), parts[1], parts[2]
        slot = out.setdefault(i, {}).setdefault(node, {})
        if sparse:
            entry = slot.setdefault(attr, (parts[3], {}))
            clash = not isinstance(entry, tuple) or entry[0] != parts[3]
        else:
            clash = attr in slot
        if clash:
            raise ProductError(
                f"{path}: {i}/{node}/{attr} is stored twice (dense and sparse, or as two kinds)"
            )
        if sparse:
            entry[1][parts[4]] = value
        else:
            slot[attr] = value
    for i, nodes in out.items():
        for node, attrs in nodes.items():
            for attr, entry in attrs.items():
                if isinstance(entry, tuple) and len(entry[1]) != len(_SPARSE_PARTS):
                    missing = [p for p in _SPARSE_PARTS if p not in entry[1]]
                    raise ProductError(
                        f"{path}: {i}/{node}/{attr}/{entry[0]} lacks {', '.join(missing)}"
                    )
    return out


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _metadata(path: Path, meta: Mapping[str, Any]) -> dict[str, Any]:
    """The controllers manifest's metadata, every key it needs checked."""
    needed = ("n_controllers", "names", "output_scale", "node_dims")
    for key in needed:
        if key not in meta:
            raise ProductError(
                f"{path}: metadata lacks {key}; a controllers manifest records {', '.join(needed)}"
            )

    def bad(key: str, allowed: str) -> ProductError:
        return ProductError(f"{path}: metadata.{key}: got {shown(meta[key])}; allowed: {allowed}")

    n = meta["n_controllers"]
    if not _is_int(n) or n < 1:
        raise bad("n_controllers", "an int >= 1")
    names = meta["names"]
    if not isinstance(names, list) or len(names) != n or not all(isinstance(s, str) for s in names):
        raise bad("names", f"a list of {n} names (strings)")
    scales = meta["output_scale"]

    def is_scale(s: Any) -> bool:
        return (
            isinstance(s, list)
            and len(s) == N_COMMANDS
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in s)
            and all(math.isfinite(v) for v in s)
        )

    if not isinstance(scales, list) or len(scales) != n or not all(map(is_scale, scales)):
        raise bad("output_scale", f"a list of {n} [deg, d.u.] pairs of finite numbers")
    dims = meta["node_dims"]
    if not isinstance(dims, dict) or not dims:
        raise bad("node_dims", "a mapping node name -> [input_dim, output_dim]")
    for node, d in dims.items():
        if not (
            isinstance(d, list) and len(d) == 2 and all(_is_int(v) and 1 <= v < 2**31 for v in d)
        ):
            raise ProductError(
                f"{path}: metadata.node_dims.{node}: got {shown(d)}; "
                "allowed: [input_dim, output_dim], ints in [1, 2**31)"
            )
    training = meta.get("training")

    def is_record(r: Any) -> bool:  # NaN is a number here: a diverged fit is never the best
        return (
            isinstance(r, dict)
            and BEST_BY in r
            and all(
                isinstance(k, str) and isinstance(v, (int, float)) and not isinstance(v, bool)
                for k, v in r.items()
            )
        )

    if training is not None and not (
        isinstance(training, list) and len(training) == n and all(map(is_record, training))
    ):
        raise bad("training", f"a list of {n} mappings metric -> number, each with {BEST_BY}")
    return dict(meta)


def _model_config(path: Path, allowed_modules: tuple[str, ...]) -> Any:
    """``model.yaml`` as plain data, its modules the caller's ``allowed_modules``."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        return data  # the graph builder names what it should be
    own = data.get("allowed_modules")
    if own is not None:

        def trusted(m: Any) -> bool:
            return isinstance(m, str) and any(
                m == u or m.startswith(u + ".") for u in allowed_modules
            )

        foreign = [m for m in own if not trusted(m)] if isinstance(own, list) else own
        if foreign:
            raise ProductError(
                f"{path}: allowed_modules {shown(foreign)} is not honoured from a product; node "
                "modules are trusted only from model.allowed_modules of your config or command "
                f"line: {', '.join(allowed_modules) or 'none'}"
            )
    data = {k: v for k, v in data.items() if k != "allowed_modules"}
    if allowed_modules:
        data["allowed_modules"] = list(allowed_modules)
    return data


def _known_weights(
    node: Any, dims: tuple[int, int]
) -> dict[str, tuple[tuple[int, ...], bool]] | None:
    """``attr -> (shape, may be sparse)`` of the node classes whose weights are known, for a
    node of ``dims`` = (input_dim, output_dim); None for any other class."""
    from reservoirpy.nodes import Input, IPReservoir, Reservoir, Ridge

    n_in, n_out = dims
    if type(node) is Input:
        return {}
    if type(node) is Reservoir:  # bias is a number (graph.ARGUMENT_RULES), never an array
        return {"W": ((n_out, n_out), True), "Win": ((n_out, n_in), True)}
    if type(node) is IPReservoir:
        # a, b: the gains and biases its unsupervised fit adapted (tmaze.train); bias is a
        # number when the config gives one, else reservoirpy's drawn (units,) array
        known = {
            "W": ((n_out, n_out), True),
            "Win": ((n_out, n_in), True),
            "a": ((n_out,), False),
            "b": ((n_out,), False),
        }
        if not isinstance(node.bias, (int, float)):
            known["bias"] = ((n_out,), False)
        return known
    if type(node) is Ridge:
        return {"Wout": ((n_in, n_out), False), "bias": ((n_out,), False)}
    return None


def _expected_dims(model: Any, dims: Mapping[str, list[int]]) -> dict[str, list[int]]:
    """Every node's [input_dim, output_dim] as the graph gives them for the product's sensor
    count, with reservoirpy's rule: a node reads the concatenated outputs of its parents (over
    delayed edges too) and the sensor vector if it is the input."""
    from reservoirpy.nodes import Input, IPReservoir, Reservoir, Ridge
    from reservoirpy.utils.graphflow import find_indirect_parents

    n_in = dims["input"][0]
    out: dict[str, int] = {}
    for node in model.nodes:
        if type(node) is Input:
            out[node.name] = n_in
        elif type(node) in (Reservoir, IPReservoir):
            out[node.name] = int(node.units)
        elif type(node) is Ridge or node in model.outputs:
            out[node.name] = N_COMMANDS if node in model.outputs else dims[node.name][1]
        else:  # a class whose output size only it knows: the manifest's, checked on its arrays
            out[node.name] = dims[node.name][1]
    parents = find_indirect_parents(model.nodes, model.edges)
    return {
        node.name: [
            (n_in if node in model.inputs else 0) + sum(out[p.name] for p in parents[node]),
            out[node.name],
        ]
        for node in model.nodes
    }


def _reference_weights(
    path: Path, build: Any, model_cfg: Any, dims: Mapping[str, list[int]]
) -> dict:
    """``node -> attr -> (shape, sparse, dtype)`` of a freshly initialised copy of the graph,
    for node classes :func:`_known_weights` does not know (weights drawn, then dropped)."""
    model = build(model_cfg)
    outputs = model.outputs[0].name
    try:
        model.initialize(
            np.zeros(dims["input"][0]), readout_teacher(model, np.zeros(dims[outputs][1]))
        )
    except (MemoryError, ValueError, TypeError) as err:
        problem = " ".join(str(err).split()) or type(err).__name__
        raise ProductError(
            f"{path}: node_dims {dims}: cannot build a copy of the graph to check its custom "
            f"nodes' weights against ({problem})"
        ) from None
    return {
        node.name: {
            attr: (tuple(np.shape(v)), scipy.sparse.issparse(v), np.dtype(v.dtype))
            for attr, v in _weights_of(node).items()
        }
        for node in model.nodes
    }


def _dense(path: Path, key: str, a: np.ndarray, shape: tuple, what: str, dtype=_FLOAT) -> Any:
    if a.dtype != dtype:
        raise ProductError(f"{path}: {key} is {a.dtype}; a weight is {dtype}")
    if a.shape != shape:
        raise ProductError(f"{path}: {key} has shape {a.shape}; the {what} needs {shape}")
    if dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ProductError(
            f"{path}: {key} holds non-finite values (NaN or inf); weights are finite"
        )
    return a


def _sparse(
    path: Path, key: str, kind: str, parts: dict, shape: tuple, what: str, dtype=_FLOAT
) -> Any:
    attr = key.rsplit("/", 1)[-1]
    key = f"{key}/{kind}"
    data, indices, indptr, stored = (parts[p] for p in _SPARSE_PARTS)
    for name, a in (("data", data), ("indices", indices), ("indptr", indptr), ("shape", stored)):
        if name == "data" and a.dtype != dtype:
            raise ProductError(f"{path}: {key}/data is {a.dtype}; a weight is {dtype}")
        if name in ("indices", "indptr") and a.dtype not in INDEX_DTYPES:
            raise ProductError(
                f"{path}: {key}/{name} is {a.dtype}; index arrays are int32 or int64"
            )
        if name == "shape" and a.dtype.kind not in "iu":
            raise ProductError(f"{path}: {key}/shape is {a.dtype}; a matrix shape is integers")
        if a.ndim != 1:
            raise ProductError(f"{path}: {key}/{name} has shape {a.shape}; a sparse part is 1-D")
    if stored.size != 2:
        raise ProductError(f"{path}: {key}/shape has {stored.size} values; a matrix shape has 2")
    got = (int(stored[0]), int(stored[1]))
    if got != shape:
        raise ProductError(f"{path}: {key}/shape: {attr} is {got}; the {what} needs {shape}")
    problem = compressed_problem(indptr, indices, data.size, shape, kind[:3])
    if problem is not None:
        raise ProductError(f"{path}: {key}: {problem}")
    if dtype.kind == "f" and not np.all(np.isfinite(data)):
        raise ProductError(
            f"{path}: {key}/data holds non-finite values (NaN or inf); weights are finite"
        )
    return _SPARSE[kind]((data, indices, indptr), shape=shape)


def _checked_weights(
    path: Path,
    i: int,
    model: Any,
    dims: Mapping[str, list[int]],
    stored: Mapping[str, Mapping[str, Any]],
    reference: Mapping[str, Mapping[str, tuple]] | None,
) -> dict[str, dict[str, Any]]:
    """Controller ``i``'s arrays, each checked against its node; ``node -> attr -> value``.

    Without a ``reference`` (:func:`_reference_weights`), nodes of classes
    :func:`_known_weights` does not know are skipped."""
    names = [node.name for node in model.nodes]
    for node in stored:
        if node not in names:
            attr = next(iter(stored[node]))
            raise ProductError(
                f"{path}: {i}/{node}/{attr}: node {node!r} is not in the graph ({', '.join(names)})"
            )
    out: dict[str, dict[str, Any]] = {}
    for node in model.nodes:
        cls = type(node).__name__
        n_in, n_out = dims[node.name]
        what = f"{node.name} ({cls}, {n_in} inputs, {n_out} outputs)"
        known = _known_weights(node, (n_in, n_out))
        if known is None and reference is None:
            continue
        if known is None:
            ref = reference.get(node.name, {})
            expected = {a: (shape, sparse, dtype) for a, (shape, sparse, dtype) in ref.items()}
        else:
            expected = {a: (shape, sparse, _FLOAT) for a, (shape, sparse) in known.items()}
        have = stored.get(node.name, {})
        for attr in have:
            if attr not in expected:
                raise ProductError(
                    f"{path}: {i}/{node.name}/{attr} is not a weight of {node.name} "
                    f"({cls}: {', '.join(expected) or 'none'})"
                )
        for attr, (shape, may_be_sparse, dtype) in expected.items():
            if attr not in have:
                raise ProductError(
                    f"{path}: controller {i} lacks {node.name}/{attr} "
                    f"({cls} needs {', '.join(expected)})"
                )
            key, entry = f"{i}/{node.name}/{attr}", have[attr]
            if isinstance(entry, tuple):
                if not may_be_sparse:
                    raise ProductError(
                        f"{path}: {key} is sparse ({entry[0]}); the {what} needs a dense array"
                    )
                value = _sparse(path, key, entry[0], entry[1], shape, what, dtype)
            else:
                if known is None and may_be_sparse:
                    raise ProductError(f"{path}: {key} is dense; the {what} needs a sparse matrix")
                value = _dense(path, key, entry, shape, what, dtype)
            out.setdefault(node.name, {})[attr] = value
    return out


def save_controllers(
    controllers: Sequence[Controller],
    model_cfg: DictConfig | Mapping[str, Any],
    directory: Path | str,
    metadata: Mapping[str, Any] | None = None,
) -> str:
    """Write trained controllers of one graph config as a controllers product.

    Parameters
    ----------
    controllers : sequence of Controller
        Trained (initialised) controllers, all built from ``model_cfg``.
    model_cfg : DictConfig or mapping
        The model graph config they were built from (``cfg.model``).
    directory : Path or str
        Created if needed; ``manifest.json``, ``model.yaml`` and ``weights.npz`` go in it.
    metadata : mapping, optional
        JSON-serialisable facts recorded in the manifest (e.g. seed, env, sensors).

    Returns
    -------
    str
        sha256 of the manifest (record it on the producing run; pass it to
        :func:`load_controllers` to refuse a rewritten manifest).
    """
    if len(controllers) == 0:
        raise ValueError("save_controllers needs at least one controller")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if isinstance(model_cfg, DictConfig):
        model_data = OmegaConf.to_container(model_cfg, resolve=True)
    else:
        model_data = OmegaConf.to_container(OmegaConf.create(dict(model_cfg)), resolve=True)
    (directory / MODEL_FILE).write_text(yaml.dump(model_data, Dumper=_NoAliases, sort_keys=False))

    arrays: dict[str, np.ndarray] = {}
    dims: dict[str, list[int | None]] = {}
    for i, controller in enumerate(controllers):
        model = controller.model
        if not model.initialized:
            raise ValueError(f"controller {i} ({controller.name}) is not initialised")
        for node in model.nodes:
            if not node.name or "/" in node.name:
                raise ValueError(f"node name {node.name!r} cannot be stored (empty or has '/')")
            dims.setdefault(node.name, [node.input_dim, node.output_dim])
            for attr, value in _weights_of(node).items():
                _flatten(i, node.name, attr, value, arrays)
    np.savez(directory / WEIGHTS_FILE, **arrays)
    info = {
        "n_controllers": len(controllers),
        "names": [str(c.name) for c in controllers],
        "output_scale": [
            np.asarray(c.output_scale, dtype=np.float64).tolist() for c in controllers
        ],
        "node_dims": dims,
        **dict(metadata or {}),
    }
    return write_manifest(directory, KIND, FORMAT, [MODEL_FILE, WEIGHTS_FILE], info)


def load_controllers(
    directory: Path | str,
    expected_sha256: str | None = None,
    build: Any = None,
    *,
    allowed_modules: Sequence[str] = (),
) -> list[Controller]:
    """The controllers of :func:`load_controller_set` (same arguments, same checks)."""
    return load_controller_set(
        directory, expected_sha256, build, allowed_modules=allowed_modules
    ).controllers


def load_controller_set(
    directory: Path | str,
    expected_sha256: str | None = None,
    build: Any = None,
    *,
    allowed_modules: Sequence[str] = (),
) -> ControllerSet:
    """Read a controllers product written by :func:`save_controllers`, checked completely.

    Parameters
    ----------
    directory : Path or str
        The product folder.
    expected_sha256 : str, optional
        The manifest digest recorded when it was written; a mismatch is refused.
    build : callable, optional
        ``build(model_cfg) -> reservoirpy.Model`` for the plain-data ``model.yaml``; default
        :func:`tmaze.models.graph.build_model` with seed 0 (the seed only matters for weights,
        and every weight comes from the file).
    allowed_modules : sequence of str, default ()
        Modules (besides ``reservoirpy.nodes``) the graph may take node classes from: the
        user's ``model.allowed_modules``, from their config or command line. A ``model.yaml``
        that lists a module outside them is refused before anything is imported.

    Returns
    -------
    ControllerSet
        The controllers, initialised, trained, reset (x = 0), in the saved order, and their
        training record (metadata ``training``) if the product has one.

    Raises
    ------
    tmaze.products.ProductError
        One line naming the file and key or array: a failed checksum, an unknown format, a
        file list other than ``model.yaml`` and ``weights.npz``, incomplete or malformed
        metadata (``training`` included), a model
        file that is not plain data or not a valid graph (or names modules of its own),
        ``node_dims`` other than the graph's, or an array that is not exactly a weight of its
        node (attribute, dtype, shape, sparse structure, finiteness).
    tmaze.errors.ConfigError
        ``allowed_modules`` is not a list of dotted module names.
    """
    from tmaze.models.graph import build_model, module_allowlist

    directory = Path(directory)
    allowed = module_allowlist(list(allowed_modules), "model")
    manifest_path, model_path = directory / MANIFEST, directory / MODEL_FILE
    weights_path = directory / WEIGHTS_FILE
    manifest = read_manifest(
        directory, KIND, (FORMAT,), expected_sha256, files=(MODEL_FILE, WEIGHTS_FILE)
    )
    meta = _metadata(manifest_path, manifest["metadata"])
    model_cfg = _model_config(model_path, allowed)
    build = build or (lambda cfg: build_model(cfg, 0))
    try:
        first = build(model_cfg)
    except ConfigError as err:
        raise ProductError(f"{model_path}: {err}") from None
    n, dims = meta["n_controllers"], meta["node_dims"]
    names = sorted(node.name for node in first.nodes)
    if sorted(dims) != names:
        raise ProductError(
            f"{manifest_path}: node_dims names {sorted(dims)}; the graph in {MODEL_FILE} has {names}"
        )
    expected = _expected_dims(first, dims)
    for node in first.nodes:
        if dims[node.name] != expected[node.name]:
            raise ProductError(
                f"{manifest_path}: node_dims.{node.name} is {dims[node.name]}; the graph in "
                f"{MODEL_FILE} gives {expected[node.name]}"
            )
    stored = _unflatten(weights_path, read_arrays(weights_path))
    if sorted(stored) != list(range(n)):
        raise ProductError(
            f"{weights_path}: weights for controllers {sorted(stored)}; {MANIFEST} says {n}"
        )
    weights = [_checked_weights(weights_path, i, first, dims, stored[i], None) for i in range(n)]
    if any(_known_weights(node, (1, 1)) is None for node in first.nodes):
        # custom node classes: their weights against a freshly drawn copy's, drawn only now
        # that every known node's arrays (which pin the sizes) have passed
        reference = _reference_weights(manifest_path, build, model_cfg, dims)
        weights = [
            _checked_weights(weights_path, i, first, dims, stored[i], reference) for i in range(n)
        ]
    controllers = []
    for i in range(n):
        model = first if i == 0 else build(model_cfg)
        for node in model.nodes:
            node.input_dim, node.output_dim = dims[node.name]
            for attr, value in weights[i].get(node.name, {}).items():
                setattr(node, attr, value)
        # a teacher-sized y, as at training: reservoirpy needs it to order a graph whose
        # readout feeds back
        x0, y0 = np.zeros(model.inputs[0].input_dim), np.zeros(model.outputs[0].output_dim)
        try:
            model.initialize(x0, readout_teacher(model, y0))
        except (ValueError, TypeError) as err:
            raise ProductError(
                f"{directory}: weights of controller {i} do not fit ({err})"
            ) from None
        for node in model.nodes:  # a node whose initialize regenerated weights gets them back
            for attr, value in weights[i].get(node.name, {}).items():
                setattr(node, attr, value)
        model.reset()
        model.name = model_cfg.get("name", "model")
        controllers.append(
            Controller(model, np.asarray(meta["output_scale"][i]), name=meta["names"][i])
        )
    training = meta.get("training")
    if training is not None:
        training = [{k: float(v) for k, v in record.items()} for record in training]
    return ControllerSet(controllers, training)
