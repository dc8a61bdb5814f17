"""tmaze as a library: the stages, run from Python on a model config or a reservoirpy model.

Every function here runs the stage it is named after exactly as ``python -m pipelines.<stage>``
does, in this process: the same Hydra composition (``conf/<stage>.yaml`` plus your
overrides, Hydra's output folder and ``.hydra/`` files), the same checks
(:func:`tmaze.app.check_stage`: :func:`tmaze.config.validate`, the model graph checks of
:mod:`tmaze.models.graph`), the same stage body (``pipelines/<stage>.py``: engine choice,
products, figures) and the same MLflow run (experiment, run name, params, tags, artifacts,
logged controller models, reuse of a finished run of the same config). A run from Python and
the equivalent command-line run are therefore comparable side by side in the MLflow UI::

    from reservoirpy.nodes import Reservoir, Ridge
    from tmaze import api

    esn = Reservoir(500, sr=0.9, lr=0.2) >> Ridge(ridge=1e-6)
    trained = api.train(esn, ["debug=quick"])          # a train run; controllers logged
    tested = api.evaluate(esn, ["debug=quick"])        # tests the controllers just trained
    print(tested.tables["cells"][0]["overall"])
    controller = api.load_controller(trained)          # the best of the logged set

A reservoirpy model is recorded as the model config it is equivalent to
(:func:`model_config`: its nodes' classes and hyperparameters and its edges), never as an
object: its weights are drawn from the run seed as for any ``model=`` config, so one seed
still determines everything. What a config cannot express is refused in one line.

Nothing heavy is imported with this module (Hydra, MLflow and the stages load on first call).
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import json
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tmaze.errors import NAME_ALLOWED, ConfigError, is_safe_name, shown

if TYPE_CHECKING:
    from omegaconf import DictConfig

    from tmaze.models.controller import Controller

__all__ = [
    "STAGES",
    "StageResult",
    "compose",
    "demonstrate",
    "evaluate",
    "load_controller",
    "model_config",
    "paper",
    "run_stage",
    "train",
]

STAGES = ("demonstrate", "train", "evaluate", "paper")
"""The stages this module runs (``serve`` runs until a signal: use ``python -m pipelines.serve``)."""

#: The file each stage writes its result to (in its output folder).
RESULT_FILES = {
    "demonstrate": "summary.json",
    "train": "metrics.json",
    "evaluate": "tables.json",
    "paper": "tables.json",
}

#: The search path provider under which a Python model's config folder is added (it shows in
#: the run's ``.hydra/hydra.yaml`` as a config source, as ``--config-dir`` would).
MODEL_PROVIDER = "tmaze-api"


# --------------------------------------------------------------------------------------------
# reservoirpy Model -> model config


def model_config(
    model: Any, name: str | None = None, allowed_modules: Sequence[str] = ()
) -> dict[str, Any]:
    """The model config (``conf/model/*.yaml`` mapping) a reservoirpy model is equivalent to.

    Nodes keep their names; an unnamed node is named ``readout`` if it is the model's one
    trainable output, else after its class (``reservoir``; ``reservoir1``, ``reservoir2``, ...
    when the class occurs more than once), as the shipped configs name theirs, so that the
    seeds the pipeline derives for them (by node name) are the same. Every node without a
    parent, and every ``Input`` node, becomes the sensor vector ``input``. A node records each
    hyperparameter that differs from its class's default and each one the shipped model
    configs set for that class (``units``, ``sr``, ``lr``, ... of a ``Reservoir``), so its
    params line up with theirs in the MLflow UI. A node built with an integer ``seed`` records
    it (every controller of a protocol then gets the same weights); a node without one gets
    the seed the pipeline derives from the run seed.

    Parameters
    ----------
    model : reservoirpy.Model or reservoirpy.Node
        Not initialised (no weights drawn yet). A single node is a one-node model.
    name : str, optional
        The config's ``name`` (model names in MLflow include it). Default:
        ``<class>-<class>-...-<8 hex digits of the graph's digest>``, e.g.
        ``reservoir-ridge-1a2b3c4d``.
    allowed_modules : sequence of str, default ()
        Modules of node classes outside ``reservoirpy.nodes`` that you trust
        (``model.allowed_modules``); recorded in the config when used.

    Returns
    -------
    dict
        ``name``, ``nodes`` (name -> ``{_target_: <class path>, <argument>: <value>}``),
        ``edges`` (``[src, dst]`` or ``[src, dst, delay]``) and, for custom classes,
        ``allowed_modules``; checked by :func:`tmaze.models.graph.validate_model`.

    Raises
    ------
    ConfigError
        One line naming the node and what cannot be expressed: a node class outside
        ``reservoirpy.nodes`` and ``allowed_modules`` (or not importable by name); a
        hyperparameter that is not a plain value (an initialiser function, an array of
        weights, a random generator whose state has advanced); an initialised or trained
        model (its drawn weights cannot be reconstructed from hyperparameters and a seed);
        or a graph the pipeline cannot train (see :func:`tmaze.models.graph.build_model`).
    """
    from tmaze.models.graph import module_allowlist, validate_model

    modules = module_allowlist(list(allowed_modules), "model")
    nodes, edges = _graph_of(model)
    names = _node_names(nodes, edges)
    shipped = _shipped_keys()
    used_modules: list[str] = []
    out_nodes: dict[str, dict[str, Any]] = {}
    for node in nodes:
        if _is_input(node):
            continue
        key = f"model.nodes.{names[id(node)]}"
        _refuse_initialised(node, key)
        target, module = _target(type(node), modules, key)
        if module is not None and module not in used_modules:
            used_modules.append(module)
        out_nodes[names[id(node)]] = {
            "_target_": target,
            **_hyperparameters(node, shipped.get(target, ()), key),
        }
    out_edges: list[list[Any]] = []
    for node in nodes:  # parentless nodes read the sensor vector, in node order
        if not _is_input(node) and not any(dst is node for _, _, dst in edges):
            out_edges.append(["input", names[id(node)]])
    for src, delay, dst in edges:
        if _is_input(dst):
            raise ConfigError(
                f"model.nodes.{names[id(dst)]}",
                "an Input node with a parent",
                "Input nodes only as sources (they are the sensor vector)",
            )
        source = "input" if _is_input(src) else names[id(src)]
        edge = [source, names[id(dst)]] + ([int(delay)] if delay else [])
        if edge not in out_edges:
            out_edges.append(edge)
    config: dict[str, Any] = {"name": "", "nodes": out_nodes, "edges": out_edges}
    if used_modules:
        config["allowed_modules"] = used_modules
    config["name"] = name if name is not None else _default_name(config)
    if not is_safe_name(config["name"]):
        raise ConfigError("model.name", f"got {shown(config['name'])}", NAME_ALLOWED)
    validate_model(config)
    return config


def _graph_of(model: Any) -> tuple[list[Any], list[tuple[Any, int, Any]]]:
    from reservoirpy import Model
    from reservoirpy.node import Node

    if isinstance(model, Model):
        return list(model.nodes), [(s, int(d), t) for s, d, t in model.edges]
    if isinstance(model, Node):
        return [model], []
    raise ConfigError(
        "model",
        f"got {type(model).__name__}",
        "a reservoirpy Model or Node, a model config mapping or the name of a conf/model option",
    )


def _is_input(node: Any) -> bool:
    from reservoirpy.nodes import Input

    return isinstance(node, Input)


def _is_trainable(node: Any) -> bool:
    from reservoirpy.node import TrainableNode

    return isinstance(node, TrainableNode)


def _node_names(nodes: list[Any], edges: list[tuple[Any, int, Any]]) -> dict[int, str]:
    """Each node's config name, keyed by ``id(node)`` (nodes are not hashable by value)."""
    from tmaze.models.graph import INPUT

    names: dict[int, str] = {}
    taken = {n.name for n in nodes if getattr(n, "name", None) and not _is_input(n)}
    has_child = {id(s) for s, d, _ in edges if d == 0}
    outputs = [n for n in nodes if id(n) not in has_child and not _is_input(n)]
    readout = outputs[0] if len(outputs) == 1 and _is_trainable(outputs[0]) else None
    unnamed = [n for n in nodes if not getattr(n, "name", None) and not _is_input(n)]
    counts: dict[str, int] = {}
    for n in unnamed:
        if n is not readout:
            counts[type(n).__name__] = counts.get(type(n).__name__, 0) + 1
    seen: dict[str, int] = {}
    for n in nodes:
        if _is_input(n):
            names[id(n)] = INPUT
            continue
        given = getattr(n, "name", None)
        if given:
            if not is_safe_name(given):
                raise ConfigError("model.nodes", f"node name {shown(given)}", NAME_ALLOWED)
            names[id(n)] = given
            continue
        if n is readout and "readout" not in taken:
            base = "readout"
        else:
            cls = type(n).__name__
            seen[cls] = seen.get(cls, 0) + 1
            base = cls.lower() + (str(seen[cls]) if counts.get(cls, 0) > 1 else "")
        candidate, k = base, 1
        while candidate in taken:  # a user's own node already has the derived name
            k += 1
            candidate = f"{base}_{k}"
        taken.add(candidate)
        names[id(n)] = candidate
    return names


def _refuse_initialised(node: Any, key: str) -> None:
    from tmaze.models.graph import WEIGHT_ARGUMENTS

    if not getattr(node, "initialized", False):
        return
    # drawn weights are arrays (dense or sparse); not-yet-drawn ones are initialiser functions
    drawn = [a for a in (*WEIGHT_ARGUMENTS, "bias") if hasattr(getattr(node, a, None), "shape")]
    held = f" (it holds {', '.join(drawn)})" if drawn else ""
    raise ConfigError(
        key,
        f"{type(node).__name__} node is initialised{held}: drawn or trained weights cannot be "
        "reconstructed from hyperparameters and a seed",
        "an uninitialised model (build the nodes again, before fit/run/initialize)",
    )


def _target(cls: type, modules: tuple[str, ...], key: str) -> tuple[str, str | None]:
    """``_target_`` of a node class, and the allowed module it needs (None: reservoirpy's)."""
    import importlib

    import reservoirpy.nodes

    if getattr(reservoirpy.nodes, cls.__name__, None) is cls:
        return f"reservoirpy.nodes.{cls.__name__}", None
    from tmaze.models.graph import NODE_MODULES

    module = cls.__module__
    allowed = (
        "a class of reservoirpy.nodes or of a module in allowed_modules (model.allowed_modules)"
    )
    shipped = any(module == m or module.startswith(m + ".") for m in NODE_MODULES)
    if shipped and getattr(importlib.import_module(module), cls.__qualname__, None) is cls:
        return f"{module}.{cls.__qualname__}", None  # tmaze's own nodes (model=adaptive_esn)
    if not any(module == m or module.startswith(m + ".") for m in modules):
        raise ConfigError(
            f"{key}._target_", f"class {module}.{cls.__qualname__} is not allowed", allowed
        )
    try:
        found = getattr(importlib.import_module(module), cls.__qualname__, None)
    except ImportError:
        found = None
    if found is not cls or module == "__main__":
        raise ConfigError(
            f"{key}._target_",
            f"class {module}.{cls.__qualname__} cannot be imported by that name (every "
            "process that builds the model imports it)",
            "a top-level class of an importable module",
        )
    return f"{module}.{cls.__qualname__}", next(
        m for m in modules if module == m or module.startswith(m + ".")
    )


def _shipped_keys() -> dict[str, tuple[str, ...]]:
    """For each node class, the arguments the shipped model configs set (``conf/model``)."""
    from omegaconf import OmegaConf

    from tmaze.app import CONF_DIR

    keys: dict[str, list[str]] = {}
    for path in sorted((CONF_DIR / "model").glob("*.yaml")):
        data = OmegaConf.to_container(OmegaConf.load(path))
        for node in (data.get("nodes") or {}).values():  # type: ignore[union-attr]
            seen = keys.setdefault(str(node.get("_target_")), [])
            seen.extend(k for k in node if k != "_target_" and k not in seen)
    return {k: tuple(v) for k, v in keys.items()}


#: Constructor arguments never recorded: the name is the node's key, weights are drawn.
_SKIPPED = ("name",)


def _hyperparameters(node: Any, always: Sequence[str], key: str) -> dict[str, Any]:
    """The node's constructor arguments as plain config values: those that differ from the
    class's default, and those of ``always``."""
    from tmaze.models.graph import WEIGHT_ARGUMENTS

    params = {
        n: p
        for n, p in inspect.signature(type(node).__init__).parameters.items()
        if n != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }
    out: dict[str, Any] = {}
    for arg, p in params.items():
        if arg in _SKIPPED:
            continue
        akey = f"{key}.{arg}"
        if arg == "seed":
            seed = _seed_of(node, akey)
            if seed is not None:
                out["seed"] = seed
            continue
        if not hasattr(node, arg):
            if p.default is p.empty:
                raise ConfigError(
                    akey,
                    f"{type(node).__name__} keeps no attribute {arg!r} to read it back from",
                    "a node class that stores its constructor arguments under their names",
                )
            continue  # not stored: it cannot have been set other than to its default
        value = getattr(node, arg)
        default = p.default
        if arg in WEIGHT_ARGUMENTS or arg == "bias":
            if _same(value, default):
                continue
            if arg in WEIGHT_ARGUMENTS:
                raise ConfigError(
                    akey,
                    f"set to {_what(value)}: weights cannot be expressed as hyperparameters",
                    "unset (drawn from the node's seed)",
                )
        plain = _plain_value(value, arg)
        if plain is _NOT_PLAIN:
            raise ConfigError(
                akey,
                f"{_what(value)} is not a plain value",
                "a number, string, boolean, null or a list of them",
            )
        if arg in always or not _same(plain, _plain_value(default, arg)):
            out[arg] = plain
    return out


_NOT_PLAIN = object()


def _plain_value(value: Any, arg: str) -> Any:
    """``value`` as YAML data (numpy scalars and 1-d arrays as numbers and lists, an
    activation function by its name, a dtype by its name), or :data:`_NOT_PLAIN`."""
    import numpy as np

    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(float(value)) else _NOT_PLAIN
    if isinstance(value, np.ndarray) and value.ndim <= 1 and value.dtype.kind in "fiub":
        return _plain_value(value.tolist(), arg)
    if isinstance(value, (list, tuple)):
        items = [_plain_value(v, arg) for v in value]
        return _NOT_PLAIN if any(v is _NOT_PLAIN for v in items) else items
    if arg == "dtype":
        try:
            return np.dtype(value).name
        except TypeError:
            return _NOT_PLAIN
    if callable(value) and arg == "activation":
        from reservoirpy import activationsfunc

        for name in ("tanh", "identity", "relu", "sigmoid", "softmax", "softplus"):
            if getattr(activationsfunc, name) is value:
                return name
    return _NOT_PLAIN


def _same(a: Any, b: Any) -> bool:
    import numpy as np

    if a is b:
        return True
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return False
    if isinstance(a, bool) or isinstance(b, bool):  # True is not the int 1 here
        return type(a) is type(b) and a == b
    try:
        return bool(a == b)
    except Exception:  # an object whose == is not a truth value
        return False


def _what(value: Any) -> str:
    import numpy as np

    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    if callable(value):
        return f"the function {getattr(value, '__qualname__', type(value).__name__)}"
    return f"a {type(value).__name__}"


def _seed_of(node: Any, key: str) -> int | None:
    """The integer seed a node was built with, None when it was built without one.

    reservoirpy keeps only the generator: ``seed=<int>`` makes a fresh ``default_rng(int)``
    (its seed sequence holds the int, no spawn key); ``seed=None`` spawns a child of the
    global generator (a spawn key). A generator given as the seed is refused once used: its
    state no longer follows from any seed.
    """
    import numpy as np

    rng = getattr(node, "rng", None)
    if rng is None:
        return None
    seq = getattr(rng.bit_generator, "seed_seq", None)
    if not isinstance(seq, np.random.SeedSequence) or seq.spawn_key:
        return None  # no seed given: the pipeline derives one from the run seed
    entropy = seq.entropy
    fresh = isinstance(entropy, int) and entropy >= 0
    if fresh:
        fresh = np.random.default_rng(entropy).bit_generator.state == rng.bit_generator.state
    if not fresh or seq.n_children_spawned:
        raise ConfigError(
            key,
            "a random generator whose state has advanced (it was used)",
            "an int seed, or none (the pipeline derives one from the run seed)",
        )
    return int(entropy)


def _default_name(config: Mapping[str, Any]) -> str:
    classes = [str(n["_target_"]).rpartition(".")[2].lower() for n in config["nodes"].values()]
    digest = hashlib.sha256(
        json.dumps({k: v for k, v in config.items() if k != "name"}, sort_keys=True).encode()
    ).hexdigest()
    return "-".join([*classes[:4], digest[:8]])


# --------------------------------------------------------------------------------------------
# models given to a stage: a conf/model option, a mapping, or a reservoirpy object


def _shipped_models() -> dict[str, dict[str, Any]]:
    from omegaconf import OmegaConf

    from tmaze.app import CONF_DIR

    return {
        p.stem: OmegaConf.to_container(OmegaConf.load(p))  # type: ignore[misc]
        for p in sorted((CONF_DIR / "model").glob("*.yaml"))
    }


def _override_key(override: str) -> str:
    return override.partition("=")[0].lstrip("+~")


def _as_mapping(model: Any) -> dict[str, Any]:
    """A model config given as a mapping, checked, with a name (default: its digest's)."""
    from omegaconf import DictConfig, OmegaConf

    from tmaze.models.graph import validate_model

    data = OmegaConf.to_container(model, resolve=True) if isinstance(model, DictConfig) else model
    try:
        config = json.loads(json.dumps(dict(data)))  # plain data, a copy
    except (TypeError, ValueError) as err:
        raise ConfigError(
            "model",
            f"a mapping that is not plain data ({err})",
            "plain data (numbers, strings, booleans, null, lists and mappings of them)",
        ) from None
    if config.get("name") is None:
        config["name"] = _default_name(config)
    validate_model(config)
    return config


@contextlib.contextmanager
def _model_source(model: Any, overrides: Sequence[str]) -> Iterator[tuple[list[str], str | None]]:
    """The overrides that select ``model``, and the folder (on the search path during the
    call) holding its ``model/<name>.yaml`` when it is not a shipped option."""
    args = [str(o) for o in overrides]
    if model is None:
        yield args, None
        return
    if any(_override_key(a) == "model" for a in args):
        raise ConfigError(
            "model", "given both as the model argument and as a model= override", "one of them"
        )
    if isinstance(model, str):
        yield [f"model={model}", *args], None
        return
    from reservoirpy import Model
    from reservoirpy.node import Node

    config = model_config(model) if isinstance(model, (Model, Node)) else None
    if config is None:
        if not isinstance(model, Mapping):
            _graph_of(model)  # raises the one-line error naming what is allowed
        config = _as_mapping(model)
    shipped = _shipped_models().get(config["name"])
    if shipped is not None:
        same = {k: v for k, v in shipped.items() if k != "name"} == {
            k: v for k, v in config.items() if k != "name"
        }
        if not same:
            raise ConfigError(
                "model.name",
                f"got {config['name']!r}, the name of the shipped conf/model/{config['name']}"
                ".yaml, whose graph differs",
                "another name (or that file's exact nodes and edges)",
            )
        yield [f"model={config['name']}", *args], None
        return
    from omegaconf import OmegaConf

    with tempfile.TemporaryDirectory(prefix="tmaze-api-model-") as folder:
        path = Path(folder) / "model" / f"{config['name']}.yaml"
        path.parent.mkdir()
        path.write_text(
            "# written by tmaze.api.model_config from a reservoirpy model\n"
            + OmegaConf.to_yaml(OmegaConf.create(config))
        )
        yield [f"model={config['name']}", *args], folder


# --------------------------------------------------------------------------------------------
# running a stage in-process


@dataclass(frozen=True)
class StageResult:
    """What one stage run gave.

    Attributes
    ----------
    stage : str
    value : float
        The stage's objective (what a Hydra sweeper would optimise): ``steps_mean`` [steps]
        for demonstrate, ``nrmse_turn`` [1] for train, ``success_overall`` [fraction] for
        evaluate, ``success_mean`` [fraction] for paper.
    output_dir : Path
        The Hydra output folder (``outputs/<stage>/<date>_<time>_<pid>``), with the stage's
        products and figures and ``.hydra/``.
    config : DictConfig
        The composed config the stage ran (no ``hydra`` node).
    overrides : tuple of str
        The task overrides as Hydra recorded them (the run's param ``hydra.overrides``).
    record : dict
        ``mlflow_run.json`` of the output folder: ``run_id``, ``status``, ``reused``,
        ``experiment``, ``tracking_uri``, ``url``, ...; empty with ``tracking=off``.
    """

    stage: str
    value: float
    output_dir: Path
    config: DictConfig
    overrides: tuple[str, ...]
    record: dict[str, Any]

    @property
    def run_id(self) -> str | None:
        """The MLflow run that holds the result (None with ``tracking=off``)."""
        return self.record.get("run_id")

    @property
    def reused(self) -> bool:
        """Whether a finished run of the same config was reused (``force=true`` recomputes)."""
        return bool(self.record.get("reused", False))

    @property
    def result(self) -> dict[str, Any]:
        """The stage's result file (:data:`RESULT_FILES`), parsed: ``summary.json`` of
        demonstrate, ``metrics.json`` of train, ``tables.json`` of evaluate and paper."""
        return json.loads((self.output_dir / RESULT_FILES[self.stage]).read_text())

    @property
    def tables(self) -> dict[str, Any]:
        """``tables.json`` of an evaluate or paper run: ``{"cells": [cell, ...]}`` (see
        :func:`tmaze.protocol.cell_summary`; success fractions in [0, 1])."""
        if self.stage not in ("evaluate", "paper"):
            raise ConfigError(
                "tables", f"a {self.stage} run writes none", "an evaluate or paper run"
            )
        return self.result


@contextlib.contextmanager
def _hydra(stage: str, model_folder: str | None) -> Iterator[Any]:
    """Hydra initialised as a stage's entry point initialises it (task name = stage, the
    config folder, and a Python model's folder on the search path), restored afterwards."""
    from hydra._internal.hydra import Hydra
    from hydra._internal.utils import create_automatic_config_search_path
    from hydra.core.config_search_path import SearchPathQuery
    from hydra.core.global_hydra import GlobalHydra

    from tmaze.app import CONF_DIR
    from tmaze.config import register_configs

    register_configs()
    instance = GlobalHydra.instance()
    saved = instance.hydra if instance.is_initialized() else None
    search_path = create_automatic_config_search_path(None, None, str(CONF_DIR))
    if model_folder is not None:  # where --config-dir puts its folder: before the schemas
        search_path.prepend(
            MODEL_PROVIDER, f"file://{model_folder}", anchor=SearchPathQuery(provider="schema")
        )
    instance.clear()
    try:
        yield Hydra.create_main_hydra2(task_name=stage, config_search_path=search_path)
    finally:
        GlobalHydra.instance().clear()
        if saved is not None:
            GlobalHydra.instance().initialize(saved)


def _check_stage_name(stage: str) -> None:
    if stage not in STAGES:
        raise ConfigError("stage", f"got {shown(stage)}", ", ".join(STAGES))


@contextlib.contextmanager
def _bad_input_as_config_error() -> Iterator[None]:
    """Hydra's and OmegaConf's errors of a bad input (a missing group option, an override of
    a key that does not exist) as the one-line :class:`ConfigError` a stage prints for them
    (:func:`tmaze.app.as_config_error`); every other error as it is."""
    from tmaze.app import as_config_error

    try:
        yield
    except ConfigError:
        raise
    except Exception as err:
        bad = as_config_error(err)
        if bad is None:
            raise
        raise bad from err


#: How many stages this process has launched through this module.
_RUNS = [0]


def _launch_checks(stage: str, args: list[str]) -> None:
    """What ``pipelines.<stage>``'s entry point checks before Hydra composes."""
    from tmaze.app import LAUNCH_ENV, check_group_overrides, check_interpolations, launch_id

    # hydra.run.dir ends in it: a process's own id, and the number of its run, so that two
    # runs of this process in the same second never share a folder
    _RUNS[0] += 1
    os.environ[LAUNCH_ENV] = f"{launch_id()}-{_RUNS[0]}"
    check_group_overrides(args)
    check_interpolations(stage, args)


def compose(stage: str = "paper", overrides: Sequence[str] = (), model: Any = None) -> DictConfig:
    """The config ``python -m pipelines.<stage> <overrides>`` would run, checked as it checks.

    Parameters
    ----------
    stage : {"demonstrate", "train", "evaluate", "paper"}
    overrides : sequence of str
        Hydra overrides, as on the command line (``["debug=quick", "env=B"]``).
    model : str, mapping, reservoirpy.Model or Node, optional
        The model: a ``conf/model`` option (``"esn"``), a model config mapping, or a
        reservoirpy model (:func:`model_config`). Default: the config's (``model=esn``).

    Returns
    -------
    DictConfig
        Without the ``hydra`` node; every check of :func:`tmaze.app.check_stage` passed (for
        the paper stage, every cell's too).

    Raises
    ------
    ConfigError
        One line naming the key and what is allowed.
    """
    from omegaconf import open_dict

    from tmaze.app import check_hydra, check_paper_cells, check_stage

    _check_stage_name(stage)
    with (
        _model_source(model, overrides) as (args, folder),
        _hydra(stage, folder) as hydra,
        _bad_input_as_config_error(),
    ):
        from hydra.types import RunMode

        _launch_checks(stage, args)
        cfg = hydra.compose_config(stage, args, run_mode=RunMode.RUN)
        check_hydra(cfg.hydra, chdir_back=False)
        choices = dict(cfg.hydra.runtime.choices)
        task = [str(o) for o in cfg.hydra.overrides.task]
        with open_dict(cfg):
            del cfg["hydra"]
        precheck = check_paper_cells if stage == "paper" else None
        check_stage(cfg, stage, choices, task, precheck)
        return cfg


def run_stage(stage: str, overrides: Sequence[str] = (), model: Any = None) -> StageResult:
    """Run ``pipelines.<stage>`` in this process, exactly as its command line runs it.

    Hydra composes ``conf/<stage>.yaml`` with ``overrides`` (and ``model``), makes the output
    folder, and the stage's own task runs: its checks, its MLflow run (nested under an active
    MLflow run of this process, if any), its work and its products; it prints what the
    command prints. BLAS runs on one thread meanwhile, as in a stage process, so the numbers
    are the command line's to the last bit.

    Parameters
    ----------
    stage : {"demonstrate", "train", "evaluate", "paper"}
    overrides : sequence of str
        Hydra overrides, as on the command line.
    model : str, mapping, reservoirpy.Model or Node, optional
        As for :func:`compose`. A reservoirpy model or a mapping is written as
        ``model/<name>.yaml`` into a temporary config folder on the search path for the
        call and selected by the override ``model=<name>``; the run records it as any
        model config (params ``model.*``, ``config.yaml``). The equivalent command line is
        ``python -m pipelines.<stage> --config-dir <folder with model/<name>.yaml>
        model=<name> ...``.

    Returns
    -------
    StageResult

    Raises
    ------
    ConfigError, tmaze.products.ProductError, tmaze.tracking.StoreError
        A bad config, input product or store: before any work and any run (the command
        line's exit status 2); the stage has printed the line on stderr too.
    OSError, MemoryError, tmaze.parallel.WorkerError
        A fault of the machine during the work (exit status 1); the run ended FAILED.
    """
    import importlib

    from threadpoolctl import threadpool_limits

    _check_stage_name(stage)
    task = importlib.import_module(f"pipelines.{stage}").main.hydra_task
    with (
        _model_source(model, overrides) as (args, folder),
        _hydra(stage, folder) as hydra,
        threadpool_limits(limits=1),
        _bad_input_as_config_error(),
    ):
        try:
            _launch_checks(stage, args)
            ret = hydra.run(config_name=stage, task_function=task, overrides=args)
        except SystemExit as stop:  # the stage printed its one line; raise what it reported
            if isinstance(stop.__context__, Exception):
                raise stop.__context__ from None
            raise
    from tmaze.tracking import read_run_record

    out = Path(str(ret.hydra_cfg.hydra.runtime.output_dir))
    sys.stdout.flush()
    return StageResult(
        stage=stage,
        value=float(ret.return_value),
        output_dir=out,
        config=ret.cfg,
        overrides=tuple(str(o) for o in ret.overrides),
        record=read_run_record(out),
    )


def demonstrate(overrides: Sequence[str] = ()) -> StageResult:
    """``python -m pipelines.demonstrate``: the expert's demonstrations as a dataset product
    (``demos/``); :attr:`StageResult.result` is ``summary.json`` (success rate, steps)."""
    return run_stage("demonstrate", overrides)


def train(
    model: Any = None, overrides: Sequence[str] = (), demos: str | os.PathLike | None = None
) -> StageResult:
    """``python -m pipelines.train``: the ``protocol.reservoirs`` controllers of one (env,
    sensors) pair, trained and logged as one MLflow model (:func:`load_controller`).

    Parameters
    ----------
    model : str, mapping, reservoirpy.Model or Node, optional
        As for :func:`compose`.
    overrides : sequence of str
    demos : str or path, optional
        ``inputs.demos``: a demonstrate run id or ``demos/`` folder; default the latest
        matching demonstrate run (or fresh demonstrations).

    Returns
    -------
    StageResult
        ``result`` is ``metrics.json``: mean and per-controller training NRMSE of turn and
        speed [1].
    """
    extra = [f"inputs.demos={_quoted(demos)}"] if demos is not None else []
    return run_stage("train", [*overrides, *extra], model)


def evaluate(
    model: Any = None,
    overrides: Sequence[str] = (),
    controllers: str | os.PathLike | StageResult | None = None,
) -> StageResult:
    """``python -m pipelines.evaluate``: one table cell, a closed-loop test of a train run's
    controllers (those of the latest matching train run, or trained here when there is none).

    Parameters
    ----------
    model : str, mapping, reservoirpy.Model or Node, optional
        As for :func:`compose` (the controllers it looks up, or trains, are of this model).
    overrides : sequence of str
        e.g. ``["env=B", "evaluator.sensor_noise=0.05"]``.
    controllers : str, path or StageResult, optional
        ``inputs.controllers``: a train run (its id or its :class:`StageResult`) or a
        ``controllers/`` folder.

    Returns
    -------
    StageResult
        ``tables`` holds the one cell: success per goal side [fraction] with 95 % Wilson
        intervals, counts, and the episodes' difficulty.
    """
    if isinstance(controllers, StageResult):
        controllers = controllers.run_id or str(controllers.output_dir / "controllers")
    extra = [f"inputs.controllers={_quoted(controllers)}"] if controllers is not None else []
    return run_stage("evaluate", [*overrides, *extra], model)


def paper(model: Any = None, overrides: Sequence[str] = ()) -> StageResult:
    """``python -m pipelines.paper``: the paper's Tables I and II (every env x sensors x
    test noise cell, one nested MLflow run per cell) and Figs. 4-7.

    Returns
    -------
    StageResult
        ``tables`` holds every cell; ``value`` is the mean success [fraction].
    """
    return run_stage("paper", overrides, model)


def _quoted(value: str | os.PathLike) -> str:
    text = os.fspath(value)
    if re.fullmatch(r"[A-Za-z0-9_./:@-]+", text):
        return text
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


# --------------------------------------------------------------------------------------------
# loading a logged controller


def load_controller(
    source: str | os.PathLike | StageResult,
    reservoir: int | str | None = None,
    overrides: Sequence[str] = (),
    env: str | None = None,
    sensors: int | None = None,
) -> Controller:
    """One trained controller, rebuilt from data (no code from the store runs).

    Parameters
    ----------
    source : str, path or StageResult
        A logged controller set ``models:/<model id>`` (or ``models:/<name>/<version>``,
        ``models:/<name>@<alias>``); a run that logged controllers (its 32-hex id,
        ``runs:/<id>``, or its :class:`StageResult`: train, evaluate or paper); or a
        ``controllers/`` folder.
    reservoir : int, "best" or None
        Which controller of the set: an index, or (None, ``"best"``) the lowest training
        ``nrmse_turn``.
    overrides : sequence of str
        Hydra overrides choosing the store and the trusted node modules as for a stage
        (``tracking.uri=...``, ``model.allowed_modules=[...]``); default the stages' store
        (``$MLFLOW_TRACKING_URI``, else ``sqlite:///mlruns/mlflow.db``).
    env, sensors : optional
        Which pair's set, for a run that logged several (a paper run logs one per env x
        sensors).

    Returns
    -------
    tmaze.models.controller.Controller
        Reset (x = 0). ``step(u)`` takes one sensor vector (n_inputs,) in [0, 1] -- the
        Gymnasium env's observation -- and returns ``[turn [deg], speed [d.u.]]``, unclipped
        (the simulator clips to the actuator limits); ``run(u)`` does a (T, n_inputs) episode.

    Raises
    ------
    ConfigError
        ``source`` names nothing loadable, a run with no (or several matching) logged sets,
        or ``reservoir`` no controller of the set.
    tmaze.products.ProductError
        A set whose files do not match their recorded digests.
    """
    from tmaze.models.graph import user_allowlist

    cfg = compose("train", overrides)
    modules = user_allowlist(cfg)
    if isinstance(source, StageResult):
        if source.run_id is None:
            source = source.output_dir / "controllers"
        else:
            source = source.run_id
    text = os.fspath(source)
    if not text.startswith(("models:/", "runs:/")) and Path(text).exists():
        from tmaze.models.store import load_controller_set

        found = load_controller_set(Path(text), None, allowed_modules=modules)
        return found.controllers[found.select(reservoir)]
    from tmaze.tracking import configure, load_model_controller

    if configure(cfg.tracking) is None:
        raise ConfigError("tracking", "off", "a store to load a logged model from")
    uri = text if text.startswith("models:/") else _model_of_run(text, env, sensors)
    return load_model_controller(uri, modules, reservoir)


def _model_of_run(spec: str, env: str | None, sensors: int | None) -> str:
    """``models:/<id>`` of the controller set a run logged (of ``env`` and ``sensors``)."""
    import mlflow
    from mlflow.exceptions import MlflowException

    from tmaze.tracking.provenance import TAG_INPUT

    run_id = spec.removeprefix("runs:/").split("/")[0]
    allowed = "models:/<id>, a run id (or runs:/<id>) of a run that logged controllers, or a controllers/ folder"
    try:
        run = mlflow.get_run(run_id)
    except MlflowException:
        raise ConfigError("source", f"{spec!r} is no run of the store", allowed) from None
    models = mlflow.search_logged_models(
        experiment_ids=[run.info.experiment_id],
        filter_string=f"source_run_id = '{run_id}'",
        output_format="list",
    )
    upstream = run.data.tags.get(TAG_INPUT + "controllers", "")
    if not models and re.fullmatch(r"[0-9a-f]{32}", upstream) and upstream != run_id:
        # an evaluate run that tested a train run's controllers: load those
        return _model_of_run(upstream, env, sensors)
    chosen = [
        m
        for m in models
        if (env is None or m.params.get("env.name") == str(env))
        and (sensors is None or m.params.get("robot.n_sensors") == str(sensors))
    ]
    if len(chosen) != 1:
        names = ", ".join(sorted(m.name for m in models)) or "none"
        raise ConfigError(
            "source",
            f"run {run_id} logged {len(chosen)} matching controller sets (all: {names})",
            "env= and sensors= naming one, or its models:/<id>",
        )
    return f"models:/{chosen[0].model_id}"
