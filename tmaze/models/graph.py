"""Build a ``reservoirpy.Model`` from a named-node graph config (``conf/model/*.yaml``).

A model config is::

    name: esn
    nodes:                      # each node built exactly once, by name
      reservoir: {_target_: reservoirpy.nodes.Reservoir, units: 500, ...}
      readout:   {_target_: reservoirpy.nodes.Ridge, ridge: 1.0e-6}
    edges:                      # [src, dst] or [src, dst, delay]
      - [input, reservoir]
      - [reservoir, readout]

Nodes are wired by name rather than by Hydra interpolation because ``${...}`` to a node config
would instantiate a second, independent copy of that node.  The reserved source ``input`` is
the sensor vector; it becomes one reservoirpy ``Input`` node, which (unlike "every parentless
node is a model input") lets the same sensor vector reach several nodes, e.g. the reservoir
and, as a skip connection, the readout.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from typing import Any

import hydra.utils
from hydra.errors import InstantiationException
from omegaconf import DictConfig, OmegaConf
from reservoirpy import Model
from reservoirpy.node import Node
from reservoirpy.nodes import Input

from tmaze.config import ConfigError
from tmaze.rng import int_seed

#: Reserved source name for the sensor vector in ``edges``.
INPUT = "input"


def _accepts_seed(target: str) -> bool:
    """True if the ``_target_`` callable takes a ``seed`` argument (e.g. ``Reservoir``)."""
    obj = hydra.utils.get_object(target)
    func = obj.__init__ if inspect.isclass(obj) else obj
    try:
        params = inspect.signature(func).parameters
    except (TypeError, ValueError):  # builtins without a signature cannot take our seed
        return False
    return "seed" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def _parse_edges(edges: Any, names: set[str], prefix: str) -> list[tuple[str, int, str]]:
    """Validate ``edges`` and return ``(src, delay, dst)`` triples in config order."""
    if edges is None or isinstance(edges, (str, Mapping)):
        raise ConfigError(f"{prefix}.edges", f"got {edges!r}", "a list of [src, dst(, delay)]")
    parsed: list[tuple[str, int, str]] = []
    for i, edge in enumerate(edges):
        key = f"{prefix}.edges[{i}]"
        if isinstance(edge, (str, Mapping)) or len(edge) not in (2, 3):
            raise ConfigError(key, f"got {edge!r}", "[src, dst] or [src, dst, delay]")
        src, dst = str(edge[0]), str(edge[1])
        delay = edge[2] if len(edge) == 3 else 0
        for end, name in (("source", src), ("destination", dst)):
            known = names | {INPUT} if end == "source" else names
            if name not in known:
                raise ConfigError(
                    key, f"unknown {end} node {name!r}", f"one of {sorted(known)} ({prefix}.nodes)"
                )
        # bool is an int subclass; `true` as a delay is a typo, not 1 step.
        if isinstance(delay, bool) or not isinstance(delay, int) or delay < 0:
            raise ConfigError(f"{key}[2]", f"delay {delay!r}", "an int >= 0 [steps]")
        if src == INPUT and delay > 0:
            # A delayed sensor vector would need a buffer on the Input node; nothing in the
            # project needs it and it would only hide a mistake.
            raise ConfigError(f"{key}[2]", f"delay {delay} on the sensor input", "0")
        if (src, delay, dst) in parsed:
            raise ConfigError(key, f"duplicate edge {list(edge)!r}", "each edge once")
        parsed.append((src, delay, dst))
    return parsed


def build_model(model_cfg: DictConfig | Mapping[str, Any], seed: int, key: tuple = ()) -> Model:
    """Instantiate the nodes of a model config once each and wire them into a ``Model``.

    Parameters
    ----------
    model_cfg : DictConfig or dict
        ``name`` (str), ``nodes`` (mapping name -> ``{_target_: ..., **kwargs}``) and ``edges``
        (list of ``[src, dst]`` or ``[src, dst, delay]``; ``delay`` [steps] is an int >= 0,
        mapped to reservoirpy's ``(src, delay, dst)`` edge, i.e. ``dst`` reads ``src``'s output
        of ``delay`` steps ago).  ``input`` as a source is the sensor vector.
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
        (a ``ValueError``) naming the config key, for: a missing/empty ``nodes``, a node named
        ``input``, a node that cannot be instantiated or is not a reservoirpy ``Node``, an edge to an unknown node, a bad
        or duplicate edge or delay, a cycle without delay, or a graph that does not have
        exactly one trainable node as its one output.
    """
    cfg = model_cfg if isinstance(model_cfg, DictConfig) else OmegaConf.create(dict(model_cfg))
    prefix = "model"
    name = str(cfg.get("name", "model"))
    nodes_cfg = cfg.get("nodes")
    if not isinstance(nodes_cfg, Mapping) or len(nodes_cfg) == 0:
        raise ConfigError(
            f"{prefix}.nodes", f"got {nodes_cfg!r}", "a non-empty mapping name -> node"
        )
    if INPUT in nodes_cfg:
        raise ConfigError(f"{prefix}.nodes.{INPUT}", "reserved name", "any other node name")
    edges = _parse_edges(cfg.get("edges"), set(nodes_cfg), prefix)

    nodes: dict[str, Node] = {INPUT: Input(name=INPUT)}
    for n, node_cfg in nodes_cfg.items():
        nkey = f"{prefix}.nodes.{n}"
        if not isinstance(node_cfg, Mapping) or "_target_" not in node_cfg:
            raise ConfigError(nkey, f"got {node_cfg!r}", "a mapping with a _target_")
        if node_cfg.get("name", n) != n:
            raise ConfigError(f"{nkey}.name", f"got {node_cfg.name!r}", f"{n!r} or unset")
        overrides: dict[str, Any] = {"name": n}
        if node_cfg.get("seed") is None and _accepts_seed(node_cfg._target_):
            overrides["seed"] = int_seed(seed, *key, "node", n)
        # _convert_="all": reservoirpy does numpy maths on its arguments and must not get
        # ListConfig/DictConfig objects (e.g. a per-input input_scaling list).
        try:
            node = hydra.utils.instantiate(node_cfg, _convert_="all", **overrides)
        except InstantiationException as err:
            problem = str(err).splitlines()[1] if "\n" in str(err) else str(err)
            raise ConfigError(nkey, problem, f"valid arguments of {node_cfg._target_}") from err
        if not isinstance(node, Node):
            raise ConfigError(
                f"{nkey}._target_", f"built a {type(node).__name__}", "a reservoirpy Node"
            )
        nodes[n] = node

    used = [nodes[INPUT]] if any(src == INPUT for src, _, _ in edges) else []
    try:
        model = Model(
            nodes=used + [nodes[n] for n in nodes_cfg],
            edges=[(nodes[s], d, nodes[t]) for s, d, t in edges],
        )
    except ValueError as err:  # reservoirpy's topological sort reports an undelayed cycle
        raise ConfigError(
            f"{prefix}.edges", str(err), "a graph whose cycles all have a delay"
        ) from err

    outs = [n.name for n in model.outputs]
    trainable = [n.name for n in model.trainable_nodes]
    if len(outs) != 1 or trainable != outs:
        raise ConfigError(
            f"{prefix}.edges",
            f"outputs (nodes without an outgoing undelayed edge) {outs}, trainable nodes {trainable}",
            "exactly one trainable node (the readout), which is the only output",
        )
    model.name = name  # reservoirpy's Model has no name; batched/log messages use this one
    return model
