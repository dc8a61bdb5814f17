"""Build a ``reservoirpy.Model`` from a named-node graph config (``conf/model/*.yaml``).

A model config is::

    name: esn
    nodes:                      # each node built exactly once, by name
      reservoir: {_target_: reservoirpy.nodes.Reservoir, units: 500, ...}
      readout:   {_target_: reservoirpy.nodes.Ridge, ridge: 1.0e-6}
    edges:                      # [src, dst] or [src, dst, delay]
      - [input, reservoir]
      - [reservoir, readout]
    allowed_modules: [mynodes]  # optional: modules of custom node classes

Nodes are wired by name rather than by Hydra interpolation because ``${...}`` to a node config
would instantiate a second, independent copy of that node.  The reserved source ``input`` is
the sensor vector; it becomes one reservoirpy ``Input`` node, which (unlike "every parentless
node is a model input") lets the same sensor vector reach several nodes, e.g. the reservoir
and, as a skip connection, the readout.

A model config is data, never code: a ``_target_`` names a reservoirpy ``Node`` subclass under
``reservoirpy.nodes`` or under a module listed in ``allowed_modules``, and this is checked on
the dotted string before anything is imported.  ``allowed_modules`` is the user's: it comes
from the config and command line, never from a model file read from a store or a product
(:func:`tmaze.models.store.load_controllers` refuses a product that names its own); node
arguments are plain values (numbers,
strings, booleans, lists of them), checked against the class's signature and the ranges of
:data:`ARGUMENT_RULES`; nothing is instantiated recursively.  :func:`validate_model` runs every
check (arguments and graph structure) without drawing a weight, so a stage can reject a bad
model before any work.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import math
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from reservoirpy import Model
from reservoirpy.node import Node, TrainableNode
from reservoirpy.nodes import Input

from tmaze.errors import NAME_ALLOWED, ConfigError, is_safe_name, shown

#: Reserved source name for the sensor vector in ``edges``.
INPUT = "input"

#: Modules whose node classes every model config may use (tmaze's own nodes: the adaptive
#: reservoir of ``model=adaptive_esn``).
NODE_MODULES = ("reservoirpy.nodes", "tmaze.models.nodes")

#: Keys of a model config.
MODEL_KEYS = ("name", "nodes", "edges", "allowed_modules")

_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")

# reservoirpy.activationsfunc.get_function's names
_ACTIVATIONS = ("tanh", "identity", "id", "relu", "re", "sigmoid", "sig", "softmax", "smax")
_ACTIVATIONS += ("softplus", "sp")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _scalar_or_list(check: Callable[[Any], bool]) -> Callable[[Any], bool]:
    def ok(v: Any) -> bool:
        if isinstance(v, (list, tuple)):
            return len(v) > 0 and all(ok(x) for x in v)
        return check(v)

    return ok


def _in_unit_interval(v: Any) -> bool:
    return _is_real(v) and 0 < v <= 1


#: Range of every node argument the project's graphs use, by argument name, whichever node
#: class takes it: ``name -> (check, allowed)``.  Arguments without a rule must be plain data.
ARGUMENT_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "units": (lambda v: _is_int(v) and v >= 1, "an int >= 1"),
    "sr": (lambda v: _is_real(v) and v >= 0, "a finite float >= 0 (spectral radius)"),
    "lr": (_scalar_or_list(_in_unit_interval), "a float in (0, 1] (or a list of them)"),
    "ridge": (lambda v: _is_real(v) and v >= 0, "a finite float >= 0"),
    "input_connectivity": (_in_unit_interval, "a float in (0, 1]"),
    "rc_connectivity": (_in_unit_interval, "a float in (0, 1]"),
    "fb_connectivity": (_in_unit_interval, "a float in (0, 1]"),
    "input_scaling": (_scalar_or_list(_is_real), "a finite float (or a list of them)"),
    "fb_scaling": (_scalar_or_list(_is_real), "a finite float (or a list of them)"),
    "bias": (_is_real, "a finite float (weights are drawn from the seed)"),
    "proximity": (_scalar_or_list(_in_unit_interval), "a float in (0, 1] (or a list of them)"),
    "activation": (lambda v: v in _ACTIVATIONS, f"one of {', '.join(_ACTIVATIONS)}"),
    "seed": (lambda v: v is None or (_is_int(v) and v >= 0), "an int >= 0 or null"),
    "input_dim": (lambda v: v is None or (_is_int(v) and v >= 1), "an int >= 1 or null"),
    "output_dim": (lambda v: v is None or (_is_int(v) and v >= 1), "an int >= 1 or null"),
    "fit_bias": (lambda v: isinstance(v, bool), "true or false"),
    "delay": (lambda v: _is_int(v) and v >= 1, "an int >= 1"),
    "order": (lambda v: _is_int(v) and v >= 1, "an int >= 1"),
    "strides": (lambda v: _is_int(v) and v >= 1, "an int >= 1"),
    "learning_rate": (lambda v: _is_real(v) and v > 0, "a finite float > 0"),
    "alpha": (lambda v: _is_real(v) and v > 0, "a finite float > 0"),
    "forgetting": (_in_unit_interval, "a float in (0, 1]"),
    "lr_min": (_in_unit_interval, "a float in (0, 1]"),
    "lr_max": (_in_unit_interval, "a float in (0, 1]"),
    "scale_rate": (_in_unit_interval, "a float in (0, 1]"),
    "sensitivity": (lambda v: _is_real(v) and v > 0, "a finite float > 0"),
    "mu": (_is_real, "a finite float (mean of the target distribution)"),
    "sigma": (lambda v: _is_real(v) and v > 0, "a finite float > 0"),
    "epochs": (lambda v: _is_int(v) and v >= 1, "an int >= 1"),
    "dtype": (lambda v: v == "float64", "float64 (the test precision is evaluator.dtype)"),
}

#: Arguments that must be given even where the class has a default (Reservoir's ``units``
#: defaults to None, which only works with an explicit weight matrix).
REQUIRED_ARGUMENTS = ("units",)

#: Weight arguments: always drawn by reservoirpy's initialisers from the node's seed.
WEIGHT_ARGUMENTS = ("W", "Win", "Wout", "Wfb", "O")


def _plain(value: Any) -> bool:
    """A number, string, boolean, None, or a list of plain values (no mapping, no object)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    return isinstance(value, (list, tuple)) and all(_plain(v) for v in value)


def node_class(target: Any, allowed_modules: tuple[str, ...], key: str) -> type[Node]:
    """The reservoirpy ``Node`` subclass named by ``target``, checked before it is imported.

    Parameters
    ----------
    target : str
        Dotted path ``package.module.Class``.
    allowed_modules : tuple of str
        Extra module names (``model.allowed_modules``) besides :data:`NODE_MODULES`.
    key : str
        Config key of the ``_target_`` (for the error message).

    Raises
    ------
    ConfigError
        When the string is not a dotted path under an allowed module, the module cannot be
        imported, or the object is not a ``Node`` subclass.
    """
    modules = (*NODE_MODULES, *allowed_modules)
    allowed = f"a reservoirpy Node class under {', '.join(modules)} (model.allowed_modules)"
    if not isinstance(target, str) or not _DOTTED.fullmatch(target) or "." not in target:
        near = _close_classes(target, NODE_MODULES) if isinstance(target, str) else ""
        raise ConfigError(key, f"got {shown(target)}{near}", allowed)
    module_name, _, class_name = target.rpartition(".")
    if not any(module_name == m or module_name.startswith(m + ".") for m in modules):
        near = _close_classes(class_name, NODE_MODULES)
        raise ConfigError(key, f"{shown(target)} is outside the allowed modules{near}", allowed)
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise ConfigError(key, f"cannot import {shown(module_name)} ({err})", allowed) from err
    cls = getattr(module, class_name, None)
    if not (inspect.isclass(cls) and issubclass(cls, Node)):
        what = "nothing" if cls is None else type(cls).__name__
        near = _close_classes(class_name, (module_name,))
        raise ConfigError(key, f"{shown(target)} is {what}, not a Node class{near}", allowed)
    return cls


def _node_classes(module_name: str) -> list[str]:
    """The ``Node`` subclasses a module (already imported, or one of :data:`NODE_MODULES`)
    offers by name; [] for any other (a suggestion never imports a module)."""
    module = sys.modules.get(module_name)
    if module is None and module_name in NODE_MODULES:
        module = importlib.import_module(module_name)
    if module is None:
        return []
    return sorted(
        name
        for name, obj in vars(module).items()
        if not name.startswith("_") and inspect.isclass(obj) and issubclass(obj, Node)
    )


def _close_classes(name: str, module_names: tuple[str, ...]) -> str:
    """`` (closest: a, b)`` with the node classes of ``module_names`` closest to ``name``
    (its last dotted part; case ignored: only the class that differs in case alone, if one
    does), or ``""`` when none is close."""
    wanted = name.rpartition(".")[2].lower()
    by_lower: dict[str, list[str]] = {}
    for m in module_names:
        for c in _node_classes(m):
            by_lower.setdefault(c.lower(), []).append(f"{m}.{c}")
    near = [wanted] if wanted in by_lower else []
    near = near or difflib.get_close_matches(wanted, list(by_lower), n=3, cutoff=0.6)
    names = [full for lower in near for full in by_lower[lower]]
    return f" (closest: {', '.join(names)})" if names else ""


def _parameters(cls: type) -> tuple[dict[str, inspect.Parameter], bool]:
    """Keyword parameters of ``cls.__init__`` and whether it takes ``**kwargs``."""
    try:
        params = dict(inspect.signature(cls.__init__).parameters)
    except (TypeError, ValueError):
        return {}, True
    params.pop("self", None)
    var_kw = any(p.kind is p.VAR_KEYWORD for p in params.values())
    named = {n: p for n, p in params.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    return named, var_kw


def node_arguments(node_cfg: Mapping[str, Any], cls: type, key: str) -> dict[str, Any]:
    """The checked keyword arguments of one node config (everything but ``_target_``).

    Raises
    ------
    ConfigError
        For a nested mapping (a nested ``_target_`` is never instantiated), a Hydra
        special key, an argument the class does not take, a missing required argument,
        weights given explicitly, or a value outside :data:`ARGUMENT_RULES`.
    """
    params, var_kw = _parameters(cls)
    args: dict[str, Any] = {}
    for arg, value in node_cfg.items():
        arg = str(arg)
        akey = f"{key}.{arg}"
        if arg == "_target_":
            continue
        if arg.startswith("_"):
            raise ConfigError(akey, "Hydra instantiation keys are not node arguments", "unset")
        if arg not in params and not var_kw:
            settable = sorted(set(params) - {"name", *WEIGHT_ARGUMENTS})
            raise ConfigError(
                akey, f"{cls.__name__} takes no argument {shown(arg)}", f"one of {settable}"
            )
        if arg in WEIGHT_ARGUMENTS:
            raise ConfigError(akey, "set explicitly", "unset (drawn from the node's seed)")
        if not _plain(value):
            raise ConfigError(
                akey,
                f"got {shown(value)} (nested settings are never instantiated)",
                "a number, string, boolean, null or a list of them",
            )
        rule = ARGUMENT_RULES.get(arg)
        if rule is not None and not rule[0](value):
            raise ConfigError(akey, f"got {shown(value)}", rule[1])
        args[arg] = value
    for arg, p in params.items():
        missing = arg not in args and arg not in ("name", "seed")
        if missing and (p.default is p.empty or arg in REQUIRED_ARGUMENTS):
            allowed = ARGUMENT_RULES[arg][1] if arg in ARGUMENT_RULES else "a value"
            raise ConfigError(f"{key}.{arg}", f"{cls.__name__} needs it", allowed)
    return args


def _parse_edges(edges: Any, names: set[str], prefix: str) -> list[tuple[str, int, str]]:
    """Validate ``edges`` and return ``(src, delay, dst)`` triples in config order."""
    if not isinstance(edges, (list, tuple)) or not edges:
        raise ConfigError(
            f"{prefix}.edges", f"got {shown(edges)}", "a non-empty list of [src, dst(, delay)]"
        )
    parsed: list[tuple[str, int, str]] = []
    for i, edge in enumerate(edges):
        key = f"{prefix}.edges[{i}]"
        if not isinstance(edge, (list, tuple)) or len(edge) not in (2, 3):
            raise ConfigError(key, f"got {shown(edge)}", "[src, dst] or [src, dst, delay]")
        src, dst = edge[0], edge[1]
        delay = edge[2] if len(edge) == 3 else 0
        for end, name in (("source", src), ("destination", dst)):
            known = names | {INPUT} if end == "source" else names
            if not isinstance(name, str) or name not in known:
                raise ConfigError(
                    key,
                    f"unknown {end} node {shown(name)}",
                    f"one of {sorted(known)} ({prefix}.nodes)",
                )
        # bool is an int subclass; `true` as a delay is a typo, not 1 step.
        if not _is_int(delay) or delay < 0:
            raise ConfigError(f"{key}[2]", f"delay {shown(delay)}", "an int >= 0 [steps]")
        if src == INPUT and delay > 0:
            # A delayed sensor vector would need a buffer on the Input node; nothing in the
            # project needs it and it would only hide a mistake.
            raise ConfigError(f"{key}[2]", f"delay {delay} on the sensor input", "0")
        if (src, delay, dst) in parsed:
            raise ConfigError(key, f"duplicate edge {list(edge)!r}", "each edge once")
        parsed.append((src, delay, dst))
    if not any(src == INPUT for src, _, _ in parsed):
        raise ConfigError(
            f"{prefix}.edges", "no edge from input", "at least one [input, <node>] edge"
        )
    return parsed


def _plain_config(model_cfg: Any, prefix: str) -> dict[str, Any]:
    if isinstance(model_cfg, (DictConfig, ListConfig)):
        model_cfg = OmegaConf.to_container(model_cfg, resolve=True)
    if not isinstance(model_cfg, Mapping):
        raise ConfigError(prefix, f"got {shown(model_cfg)}", "a mapping with nodes and edges")
    cfg = dict(model_cfg)
    for k in cfg:
        if k not in MODEL_KEYS:
            raise ConfigError(f"{prefix}.{k}", "unknown key", f"one of {', '.join(MODEL_KEYS)}")
    return cfg


def user_allowlist(cfg: DictConfig) -> tuple[str, ...]:
    """The node modules the user trusts: ``model.allowed_modules`` of the composed stage
    config (its YAML and command line), checked by :func:`module_allowlist`; the one
    allowlist a product read from a store is loaded under."""
    return module_allowlist(OmegaConf.select(cfg, "model.allowed_modules", default=None))


def module_allowlist(value: Any, prefix: str = "model") -> tuple[str, ...]:
    """The checked ``allowed_modules`` of a model config: module names, dotted identifiers.

    Parameters
    ----------
    value : list of str or None
        ``model.allowed_modules`` as the user's config gives it (None: no module beyond
        :data:`NODE_MODULES`).
    prefix : str, default "model"
        Config key of the model (for the error message).

    Returns
    -------
    tuple of str

    Raises
    ------
    ConfigError
        When ``value`` is not a list of dotted identifiers.
    """
    key = f"{prefix}.allowed_modules"
    allowed = "a list of module names (dotted identifiers)"
    if value is None:
        return ()
    if isinstance(value, (tuple, ListConfig)):
        value = list(value)
    if not isinstance(value, list):
        raise ConfigError(key, f"got {shown(value)}", allowed)
    for i, m in enumerate(value):
        if not isinstance(m, str) or not _DOTTED.fullmatch(m):
            raise ConfigError(f"{key}[{i}]", f"got {shown(m)}", allowed)
    return tuple(value)


@dataclass(frozen=True)
class GraphSpec:
    """A checked model config, before anything is instantiated.

    Attributes
    ----------
    name : str
    classes : dict of str to type
        Node name -> its reservoirpy ``Node`` subclass, in config order.
    arguments : dict of str to dict
        Node name -> the keyword arguments the config gives (checked).
    settings : dict of str to dict
        Node name -> every argument with the class's defaults filled in.
    trainable : dict of str to bool
    edges : list of (src, delay, dst)
    """

    name: str
    classes: dict[str, type]
    arguments: dict[str, dict[str, Any]]
    settings: dict[str, dict[str, Any]]
    trainable: dict[str, bool]
    edges: list[tuple[str, int, str]]


def graph_spec(model_cfg: Any, prefix: str = "model") -> GraphSpec:
    """Check a model config's keys, names, node classes, arguments and edges.

    Raises
    ------
    ConfigError
        See :func:`build_model` (everything but the structural checks that need the graph).
    """
    cfg = _plain_config(model_cfg, prefix)
    name = cfg.get("name", "model")
    if not is_safe_name(name):
        raise ConfigError(f"{prefix}.name", f"got {shown(name)}", NAME_ALLOWED)
    modules = module_allowlist(cfg.get("allowed_modules"), prefix)
    nodes_cfg = cfg.get("nodes")
    if not isinstance(nodes_cfg, Mapping) or len(nodes_cfg) == 0:
        raise ConfigError(
            f"{prefix}.nodes", f"got {shown(nodes_cfg)}", "a non-empty mapping name -> node"
        )
    if INPUT in nodes_cfg:
        raise ConfigError(f"{prefix}.nodes.{INPUT}", "reserved name", "any other node name")
    for n in nodes_cfg:
        if not is_safe_name(n):
            raise ConfigError(f"{prefix}.nodes", f"node name {shown(n)}", NAME_ALLOWED)
    edges = _parse_edges(cfg.get("edges"), set(nodes_cfg), prefix)
    classes, arguments, settings, trainable = {}, {}, {}, {}
    for n, node_cfg in nodes_cfg.items():
        nkey = f"{prefix}.nodes.{n}"
        if not isinstance(node_cfg, Mapping) or "_target_" not in node_cfg:
            raise ConfigError(nkey, f"got {shown(node_cfg)}", "a mapping with a _target_")
        if node_cfg.get("name", n) != n:
            raise ConfigError(
                f"{nkey}.name", f"got {shown(node_cfg['name'])}", f"{shown(n)} or unset"
            )
        cls = node_class(node_cfg["_target_"], modules, f"{nkey}._target_")
        params, _ = _parameters(cls)
        defaults = {k: p.default for k, p in params.items() if p.default is not p.empty}
        classes[n] = cls
        arguments[n] = node_arguments(node_cfg, cls, nkey)
        settings[n] = {**defaults, **arguments[n]}
        trainable[n] = issubclass(cls, TrainableNode)
    return GraphSpec(str(name), classes, arguments, settings, trainable, edges)


def unsupervised(cls: type) -> bool:
    """Whether reservoirpy trains ``cls`` without a teacher signal.

    reservoirpy 0.4 marks every node with a ``fit`` as a ``TrainableNode``; the ones it
    trains unsupervised (``IPReservoir``'s intrinsic plasticity, ``LocalPlasticityReservoir``,
    ``HAGReservoir``) declare ``fit(x, y: None = None, ...)``: the teacher argument typed
    None. A supervised node (``Ridge``, ``LMS``, ``RLS``, ``ScikitLearnNode``) types it as
    data.
    """
    if not issubclass(cls, TrainableNode):
        return False
    try:
        y = inspect.signature(cls.fit).parameters.get("y")
    except (TypeError, ValueError):
        return False
    return y is not None and y.annotation in (None, "None", type(None))


#: What the train stage can train, for the errors of :func:`check_trainable`.
TRAINABLE_ALLOWED = (
    "untrained nodes (e.g. Reservoir, NVAR, ES2N), unsupervised nodes with a batched kernel "
    "(e.g. IPReservoir) behind no cycle and no supervised trainable node, and exactly one "
    "supervised trainable node (e.g. Ridge), the readout, as the graph's only output"
)


def unsupervised_nodes(spec: GraphSpec) -> list[str]:
    """The nodes the train stage fits without targets (:func:`unsupervised`), config order."""
    return [n for n, cls in spec.classes.items() if unsupervised(cls)]


def readout_teacher(model: Model, y: Any) -> dict[str, Any]:
    """``y`` as the teacher of the graph's output node only, for ``Model.initialize``.

    reservoirpy maps an array teacher to *every* trainable node, an unsupervised one
    (``IPReservoir``) included, whose output size it would then take for the target's; named,
    it reaches the readout alone (the same for a graph whose one trainable node is the readout).

    Parameters
    ----------
    model : reservoirpy.Model
        With one output node (:func:`check_trainable`).
    y : array-like
        A target timestep or series (``(2,)`` or ``(T, 2)``).
    """
    return {model.outputs[0].name: y}


def _upstream_problem(spec: GraphSpec, node: str) -> str | None:
    """Why the train stage cannot compute what ``node`` receives on the demonstrations
    before the readout is fitted (None: it can): a supervised trainable node upstream (fitted
    only after it) or a cycle upstream (the upstream nodes are run one after another)."""
    sources: dict[str, list[str]] = {}
    for s, _, t in spec.edges:
        sources.setdefault(t, []).append(s)
    done: set[str] = set()
    path: list[str] = []

    def visit(n: str) -> str | None:
        path.append(n)
        for s in sources.get(n, []):
            if s in path:
                cycle = " -> ".join([*path[path.index(s) :], s])
                return f"has a cycle upstream ({cycle}), which it cannot be fitted behind"
            if s in done or s == INPUT:
                continue
            if spec.trainable[s] and not unsupervised(spec.classes[s]):
                return (
                    f"reads trainable node {shown(s)} ({spec.classes[s].__name__}), which is "
                    "fitted only after the unsupervised nodes"
                )
            why = visit(s)
            if why is not None:
                return why
            done.add(s)
        path.pop()
        return None

    return visit(node)


def check_trainable(spec: GraphSpec, outputs: list[str], prefix: str = "model") -> None:
    """The one check of what the pipeline's train stage can train: unsupervised nodes
    (reservoirpy ``fit`` without targets, e.g. ``IPReservoir``) with a batched kernel, fitted
    first, in graph order, on what their upstream nodes give on the demonstrations
    (:func:`tmaze.train.fit_unsupervised`); then one readout, fitted supervised
    (:func:`tmaze.train.fit_controller` fits the graph's output node, by least squares or its
    own ``fit`` on the expert's commands); and no other trainable node.

    Parameters
    ----------
    spec : GraphSpec
        The checked model config.
    outputs : list of str
        The graph's output nodes (without an outgoing undelayed edge).
    prefix : str
        Config key of the model.

    Raises
    ------
    ConfigError
        Naming the node: an unsupervised one that is the output, has no batched kernel, or
        has a supervised trainable node or a cycle upstream; a supervised trainable node that
        is not the readout, an output that is not trainable; or ``edges`` for more than one output.
    """
    if len(outputs) != 1:
        raise ConfigError(
            f"{prefix}.edges",
            f"outputs (nodes without an outgoing undelayed edge) {outputs}",
            "exactly one output, the readout",
        )
    (readout,) = outputs
    for n, cls in spec.classes.items():
        key = f"{prefix}.nodes.{n}._target_"
        if unsupervised(cls):
            if n == readout:
                raise ConfigError(
                    key,
                    f"{cls.__name__} is the graph's output but is trained unsupervised "
                    "(reservoirpy fit without targets): it cannot be the readout",
                    TRAINABLE_ALLOWED,
                )
            from tmaze.models.kernels import kernel_for_class  # imports the shipped kernels

            kernel = kernel_for_class(cls)
            if isinstance(kernel, str):
                raise ConfigError(
                    key,
                    f"{cls.__name__} is trained unsupervised, and the readout's features "
                    "behind an unsupervised node are collected on the batched engine only, "
                    f"where it cannot run ({kernel}: declare one, docs/engine.md)",
                    TRAINABLE_ALLOWED,
                )
            why = _upstream_problem(spec, n)
            if why is not None:
                raise ConfigError(
                    key,
                    f"{cls.__name__} is trained unsupervised on what its upstream nodes give "
                    f"on the demonstrations, but node {shown(n)} {why}",
                    TRAINABLE_ALLOWED,
                )
            continue
        if spec.trainable[n] and n != readout:
            raise ConfigError(
                key,
                f"{cls.__name__} is trainable but not the readout (the output is "
                f"{shown(readout)}); the train stage fits only the readout",
                TRAINABLE_ALLOWED,
            )
    if not spec.trainable[readout]:
        cls = spec.classes[readout]
        raise ConfigError(
            f"{prefix}.nodes.{readout}._target_",
            f"{cls.__name__} is the graph's output but has nothing to train",
            TRAINABLE_ALLOWED,
        )


def _build(model_cfg: Any, seed: int, key: tuple, prefix: str) -> Model:
    from tmaze.rng import int_seed

    spec = graph_spec(model_cfg, prefix)
    edges = spec.edges
    nodes: dict[str, Node] = {INPUT: Input(name=INPUT)}
    for n, cls in spec.classes.items():
        args = {**spec.arguments[n], "name": n}
        params, var_kw = _parameters(cls)
        if args.get("seed") is None and ("seed" in params or var_kw):
            args["seed"] = int_seed(seed, *key, "node", n)
        try:
            nodes[n] = cls(**args)  # reservoirpy nodes are lazy: no weight is drawn here
        except Exception as err:  # a node's own argument check, e.g. a custom class's
            problem = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise ConfigError(
                f"{prefix}.nodes.{n}", problem, f"valid arguments of {cls.__name__}"
            ) from err

    used = [nodes[INPUT]] if any(src == INPUT for src, _, _ in edges) else []
    try:
        model = Model(
            nodes=used + [nodes[n] for n in spec.classes],
            edges=[(nodes[s], d, nodes[t]) for s, d, t in edges],
        )
    except ValueError as err:  # reservoirpy's topological sort reports an undelayed cycle
        problem = str(err).splitlines()[0] if str(err) else "invalid graph"
        raise ConfigError(
            f"{prefix}.edges", problem, "a graph whose cycles all have a delay"
        ) from err

    check_trainable(spec, [n.name for n in model.outputs], prefix)
    model.name = spec.name  # reservoirpy's Model has no name; batched/log messages use this one
    return model


def validate_model(model_cfg: Any, prefix: str = "model") -> None:
    """Every check :func:`build_model` makes, without drawing a weight.

    reservoirpy nodes are lazy (weights, spectral radius, states are made by ``initialize``),
    so building the uninitialised graph costs microseconds at any size.

    Raises
    ------
    ConfigError
        See :func:`build_model`.
    """
    _build(model_cfg, 0, (), prefix)


def build_model(model_cfg: DictConfig | Mapping[str, Any], seed: int, key: tuple = ()) -> Model:
    """Instantiate the nodes of a model config once each and wire them into a ``Model``.

    Parameters
    ----------
    model_cfg : DictConfig or dict
        ``name`` (str), ``nodes`` (mapping name -> ``{_target_: ..., **kwargs}``), ``edges``
        (list of ``[src, dst]`` or ``[src, dst, delay]``; ``delay`` [steps] is an int >= 0,
        mapped to reservoirpy's ``(src, delay, dst)`` edge, i.e. ``dst`` reads ``src``'s output
        of ``delay`` steps ago) and optionally ``allowed_modules`` (modules of custom node
        classes).  ``input`` as a source is the sensor vector.
    seed : int
        The run seed.  Every node named ``n`` whose constructor takes ``seed`` and whose config
        sets none gets ``seed = tmaze.rng.int_seed(seed, *key, "node", n)``, so each reservoir
        of a graph has its own stream and the same (seed, key) always gives the same weights.
    key : tuple of str or int, default ()
        Extra stream key, e.g. ``("reservoir", 3)`` for the 4th controller of a cell.

    Returns
    -------
    reservoirpy.Model
        The (uninitialised) model; nodes are named after their config keys and the sensor
        source is an ``Input`` node named ``input``.  ``model.name`` is ``model_cfg.name``.

    Raises
    ------
    tmaze.config.ConfigError
        (a ``ValueError``) naming the config key, for: an unknown key; a missing/empty
        ``nodes``; a node named ``input``; a name outside ``[A-Za-z0-9_.-]+``; a ``_target_``
        that is not a ``Node`` class under ``reservoirpy.nodes`` or ``allowed_modules``; an
        argument the class does not take, a missing one, a nested mapping or a value outside
        :data:`ARGUMENT_RULES`; an edge to an unknown node; a bad or duplicate edge or delay;
        a cycle without delay; or a graph that does not have exactly one supervised trainable
        node as its one output, or an unsupervised node it cannot fit first
        (:func:`check_trainable`).
    """
    return _build(model_cfg, seed, key, "model")
