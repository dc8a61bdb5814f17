"""Trained controllers as data: weight arrays plus the graph config they were built from.

A controllers product is a folder (see :mod:`tmaze.products`)::

    manifest.json   kind "controllers", format "tmaze.controllers/1", sha256 of each file,
                    and metadata: controller names, output scales, node dimensions
    model.yaml      the model graph config (conf/model/*.yaml, resolved)
    weights.npz     every array-valued attribute of every node of every controller
                    (reservoirpy's W, Win, Wout, bias, ...), dense or scipy-sparse by parts

Loading rebuilds each graph with :func:`tmaze.models.graph.build_model` (so a model file
passes the same checks as one from ``conf/``) and puts the saved arrays into the nodes before
they are initialised: no weight is regenerated, no spectral radius recomputed, and nothing is
unpickled — ``weights.npz`` is read with ``allow_pickle=False`` and ``model.yaml`` with a safe
YAML loader. Sparse matrices keep their stored entry order, so a loaded controller steps bit
for bit like the one that was saved.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse
import yaml
from omegaconf import DictConfig, OmegaConf

from tmaze.models.controller import Controller
from tmaze.products import ProductError, read_arrays, read_manifest, write_manifest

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


def _unflatten(data: Mapping[str, np.ndarray]) -> dict[int, dict[str, dict[str, Any]]]:
    """``weights.npz`` entries back into ``{controller: {node: {attr: array}}}``."""
    dense: dict[tuple[int, str, str], Any] = {}
    sparse: dict[tuple[int, str, str, str], dict[str, np.ndarray]] = {}
    for key, value in data.items():
        parts = key.split("/")
        if len(parts) == 3:
            dense[(int(parts[0]), parts[1], parts[2])] = value
        elif len(parts) == 5 and parts[3] in _SPARSE and parts[4] in _SPARSE_PARTS:
            sparse.setdefault((int(parts[0]), parts[1], parts[2], parts[3]), {})[parts[4]] = value
        else:
            raise ProductError(f"{WEIGHTS_FILE}: unexpected entry {key!r}")
    for (i, node, attr, kind), parts in sparse.items():
        if set(parts) != set(_SPARSE_PARTS):
            raise ProductError(f"{WEIGHTS_FILE}: sparse {i}/{node}/{attr} lacks some of its parts")
        shape = tuple(int(s) for s in parts["shape"])
        dense[(i, node, attr)] = _SPARSE[kind](
            (parts["data"], parts["indices"], parts["indptr"]), shape=shape
        )
    out: dict[int, dict[str, dict[str, Any]]] = {}
    for (i, node, attr), value in dense.items():
        out.setdefault(i, {}).setdefault(node, {})[attr] = value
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
    (directory / MODEL_FILE).write_text(yaml.safe_dump(model_data, sort_keys=False))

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
) -> list[Controller]:
    """Read a controllers product written by :func:`save_controllers`.

    Parameters
    ----------
    directory : Path or str
        The product folder.
    expected_sha256 : str, optional
        The manifest digest recorded when it was written; a mismatch is refused.
    build : callable, optional
        ``build(model_cfg) -> reservoirpy.Model``; default
        :func:`tmaze.models.graph.build_model` with seed 0 (the seed only matters for weights,
        and every weight comes from the file).

    Returns
    -------
    list of Controller
        Initialised, trained, reset (x = 0), in the saved order.

    Raises
    ------
    tmaze.products.ProductError
        A failed checksum, an unknown format, or weights that do not fit the graph.
    """
    from tmaze.models.graph import build_model

    directory = Path(directory)
    manifest = read_manifest(directory, KIND, (FORMAT,), expected_sha256)
    meta = manifest["metadata"]
    try:
        model_cfg = OmegaConf.create(yaml.safe_load((directory / MODEL_FILE).read_text()))
    except yaml.YAMLError as err:
        raise ProductError(f"{directory / MODEL_FILE}: not valid YAML ({err})") from None
    weights = _unflatten(read_arrays(directory / WEIGHTS_FILE))
    n = int(meta["n_controllers"])
    if sorted(weights) != list(range(n)):
        raise ProductError(f"{directory}: weights for {sorted(weights)}, manifest says {n}")
    dims = meta["node_dims"]
    build = build or (lambda cfg: build_model(cfg, 0))
    controllers = []
    for i in range(n):
        model = build(model_cfg)
        names = {node.name for node in model.nodes}
        if names != set(dims):
            raise ProductError(
                f"{directory}: nodes {sorted(dims)} do not fit the graph {sorted(names)}"
            )
        for node in model.nodes:
            node.input_dim, node.output_dim = dims[node.name]
            for attr, value in weights[i].get(node.name, {}).items():
                setattr(node, attr, value)
        # a teacher-sized y, as at training: reservoirpy needs it to order a graph whose
        # readout feeds back
        x0, y0 = np.zeros(model.inputs[0].input_dim), np.zeros(model.outputs[0].output_dim)
        try:
            model.initialize(x0, y0)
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
    return controllers
