"""Fit controllers' readouts to demonstrations by imitation (ridge regression)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
from reservoirpy import Model
from reservoirpy.node import Node
from reservoirpy.nodes import Ridge

from tmaze.models.batched import Engine, UnsupportedGraph, collect_states
from tmaze.models.controller import Controller
from tmaze.models.graph import readout_teacher, unsupervised

logger = logging.getLogger(__name__)


def _nrmse(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-column RMSE / std of the target (NaN for a constant target column)."""
    rmse = np.sqrt(np.mean((pred - target) ** 2, axis=0))
    std = target.std(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(std > 0, rmse / np.where(std > 0, std, 1.0), np.nan)


def _metrics(pred: np.ndarray, target: np.ndarray, n_samples: int) -> dict[str, float]:
    nrmse = _nrmse(pred, target)
    return {
        "nrmse_turn": float(nrmse[0]),
        "nrmse_speed": float(nrmse[1]),
        "n_samples": float(n_samples),
    }


def _check(
    inputs: np.ndarray, targets: np.ndarray, warmup: int, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    inputs = np.asarray(inputs, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if inputs.ndim != 3 or targets.ndim != 3 or targets.shape[:2] != inputs.shape[:2]:
        raise ValueError(
            f"inputs (N, T, I) and targets (N, T, 2) must match, got {inputs.shape}, {targets.shape}"
        )
    if targets.shape[2] != scale.size:
        raise ValueError(f"targets have {targets.shape[2]} outputs, output_scale {scale.size}")
    if not 0 <= warmup < inputs.shape[1]:
        raise ValueError(f"warmup must be in [0, {inputs.shape[1]}), got {warmup}")
    return inputs, targets


def fit_controllers(
    models: Sequence[Model],
    inputs: Sequence[np.ndarray],
    targets: Sequence[np.ndarray],
    warmup: int,
    output_scale: np.ndarray,
    batched: bool = True,
) -> list[tuple[Controller, dict[str, float]]]:
    """Train the readouts of ``models`` on their demonstrations; wrap each as a Controller.

    Every episode starts from zero states (the paper's x(0) = 0); the first ``warmup`` steps
    of every episode (the robot standing still) are run but dropped from the regression.
    Unsupervised nodes (``IPReservoir``) are fitted first, on the sensor sequences
    (:func:`fit_unsupervised`); their readout's features are then collected on the batched
    engine (whatever ``batched`` says: reservoirpy's ``Model.fit`` would refit them).

    Parameters
    ----------
    models : sequence of reservoirpy.Model
        From :func:`tmaze.models.graph.build_model`, one graph; exactly one supervised
        trainable node each (the readout), besides unsupervised ones.  Trained in place.
    inputs : sequence of np.ndarray, each shape (N, T, I)
        Sensor readings [1] of each model's N demonstrations of T steps (same N, T, I).
    targets : sequence of np.ndarray, each shape (N, T, 2)
        The expert's commands ``[turn [deg], speed [d.u.]]`` at each step.
    warmup : int
        [steps] dropped at the start of every episode, ``0 <= warmup < T``.
    output_scale : np.ndarray, shape (2,)
        ``[max_turn_deg, max_speed]`` [deg, d.u.]; the readouts are fitted to
        ``targets / output_scale``.
    batched : bool, default True
        True: the readout features of every episode of every model are collected at once
        by :func:`tmaze.models.batched.collect_states`, and each ``Ridge`` readout is fitted
        by reservoirpy's own ``Ridge.fit`` on its model's post-warm-up features,
        concatenated over episodes; the models remain ordinary, initialised reservoirpy
        models.  Falls back to False (one log line) if the graph cannot be vectorised or
        the readout is not a ``Ridge``.  False: reservoirpy's ``Model.fit`` on the list of
        episodes after ``model.reset()`` (reservoirpy 0.4 starts every series of one
        ``fit`` call from the model's *current* state, so the reset is what makes that
        x(0) = 0); its readout equals the batched one to rounding (~1e-10).

    Returns
    -------
    list of (Controller, dict)
        Per model: the trained model with ``output_scale``, and its metrics
        ``nrmse_turn``, ``nrmse_speed`` (open-loop training NRMSE of each output over the
        post-warm-up steps of all episodes, RMSE / standard deviation of that target:
        scale-free, 1.0 = no better than the mean, NaN for a constant target) and
        ``n_samples`` (regression rows: post-warm-up steps with finite targets).
    """
    scale = np.asarray(output_scale, dtype=np.float64).reshape(-1)
    if not (len(models) == len(inputs) == len(targets)) or len(models) == 0:
        raise ValueError(
            f"{len(models)} models, {len(inputs)} input sets, {len(targets)} target sets"
        )
    data = [_check(u, y, warmup, scale) for u, y in zip(inputs, targets, strict=True)]
    controllers, readouts, ys = [], [], []
    for model, (u, y) in zip(models, data, strict=True):
        controller = Controller(model, scale)
        trainable = [n for n in model.trainable_nodes if not unsupervised(type(n))]
        if len(trainable) != 1:
            raise ValueError(
                f"model {controller.name} must have exactly one supervised trainable node"
            )
        controllers.append(controller)
        readouts.append(trainable[0])
        ys.append(y / scale)
        if not model.initialized:  # draws the reservoir weights (spectral radius)
            model.initialize(u[0], readout_teacher(model, ys[-1][0]))
        fit_unsupervised(model, u)

    adapted = [n.name for n in models[0].trainable_nodes if unsupervised(type(n))]
    width = _feature_width(controllers, readouts) if batched or adapted else None
    if adapted and not width:
        # reservoirpy's Model.fit would fit the unsupervised nodes again, on its own terms
        raise ValueError(
            f"model {controllers[0].name}: unsupervised node {adapted[0]} is fitted, but the "
            "readout's features of a graph with unsupervised nodes are collected only on the "
            "batched engine, which cannot run this graph (see the warning above)"
        )
    results: list[tuple[Controller, dict[str, float]] | None] = [None] * len(models)
    chunks = _batches(data, warmup, width) if width else [[i] for i in range(len(models))]
    for chunk in chunks:
        feats = None
        if width:
            x = np.stack([data[i][0] for i in chunk])
            feats = collect_states([controllers[i] for i in chunk], x, start=warmup)
        for j, i in enumerate(chunk):
            results[i] = _fit_readout(
                controllers[i],
                readouts[i],
                data[i][0],
                ys[i],
                warmup,
                None if feats is None else feats[j],
            )
    return results


def fit_unsupervised(model: Model, inputs: np.ndarray) -> list[str]:
    """Fit every unsupervised node of ``model`` on the demonstrations, in graph order, before
    its readout is fitted.

    Such a node (reservoirpy ``fit`` without targets, :func:`tmaze.models.graph.unsupervised`)
    is fitted on what reaches it on each demonstration episode: the outputs of its upstream
    nodes (untrained ones, or unsupervised ones fitted before it), computed episode by episode
    from the zero state, in reservoirpy's concatenation order (:func:`node_inputs`); for a node
    right after ``input``, the sensor sequences themselves.  A node with reservoirpy's
    ``partial_fit(x)`` (``IPReservoir``) is run for ``node.epochs`` passes over the episodes in
    order, each episode from the zero state (x(0) = 0, as everywhere in the pipeline) and
    from its first step (the stand-still included: the sequence the node sees in closed
    loop); ``IPReservoir`` updates its gains ``a`` and biases ``b`` at every step.  Any other
    is fitted by its own ``fit`` on the list of episodes after a reset (its epochs and state
    carry-over are its own).  Nothing is random: the result follows from the nodes' weights,
    i.e. the run seed.

    Parameters
    ----------
    model : reservoirpy.Model
        Initialised, checked by :func:`tmaze.models.graph.check_trainable`; its unsupervised
        nodes are fitted in place, and every node it ran is left reset.
    inputs : np.ndarray, shape (N, T, I)
        Sensor readings [1] of N demonstration episodes of T steps.

    Returns
    -------
    list of str
        The names of the nodes fitted, in the order fitted (empty without unsupervised nodes).
    """
    fitted = []
    for node in model.execution_order:
        if not unsupervised(type(node)):
            continue
        seen = [node_inputs(model, node, episode) for episode in inputs]
        if callable(getattr(node, "partial_fit", None)):
            for _ in range(int(node.epochs)):
                for episode in seen:
                    node.reset()
                    node.partial_fit(episode)
        else:
            node.reset()
            node.fit(seen)
        node.reset()
        fitted.append(str(node.name))
    return fitted


def node_inputs(model: Model, target: Node, episode: np.ndarray) -> np.ndarray:
    """What ``target`` receives at each step of one episode from the zero state: its
    upstream nodes run on ``episode`` (each by reservoirpy's own ``run``, from a reset), their
    outputs joined as ``Model.step`` joins them (the model input if ``target`` is an input
    node, then its undelayed parents, then its delayed edges, zeros before the delay).

    Parameters
    ----------
    model : reservoirpy.Model
        Initialised; ``target``'s upstream nodes are untrained or already fitted, and have no
        cycle (:func:`tmaze.models.graph.check_trainable`).
    target : reservoirpy.Node
        A node of ``model``.
    episode : np.ndarray, shape (T, I)
        Sensor readings [1].

    Returns
    -------
    np.ndarray, shape (T, target.input_dim)
    """
    delayed = [(p, d, c) for p, d, c in model.edges if d > 0]

    def sources(node: Node) -> list[Node]:
        return [*model.parents[node], *(p for p, _, c in delayed if c is node)]

    # upstream nodes, each after its sources (a post-order: the upstream graph is acyclic)
    order: list[Node] = []

    def visit(node: Node) -> None:
        for p in sources(node):
            if p not in order:
                visit(p)
                order.append(p)

    visit(target)
    outputs: dict[Node, np.ndarray] = {}

    def joined(node: Node) -> np.ndarray:
        pieces = [episode] if node in model.inputs else []
        pieces += [outputs[p] for p in model.parents[node]]
        for p, d, c in delayed:
            if c is node:  # reservoirpy's buffer: the source's output d steps ago, zeros first
                late = np.zeros_like(outputs[p])
                late[d:] = outputs[p][: len(late) - d]
                pieces.append(late)
        return pieces[0] if len(pieces) == 1 else np.concatenate(pieces, axis=1)

    for node in order:
        node.reset()
        outputs[node] = np.asarray(node.run(joined(node)))
        node.reset()
    return joined(target)


#: [bytes] readout features held at once by the batched path (episodes x steps x features
#: of several models)
FEATURE_BUDGET = 64 * 2**20


def _feature_width(controllers: list[Controller], readouts: list) -> int | None:
    """The readouts' input size if the batched engine can collect their features, else
    None (after one log line)."""
    for c, r in zip(controllers, readouts, strict=True):
        if type(r) is not Ridge:
            logger.warning(
                "%s", UnsupportedGraph(str(c.name), str(r.name), f"readout {type(r).__name__}")
            )
            return None
    first = controllers[0]
    try:  # compiling the graph checks it; the weights are copied again for each batch
        engine = Engine([first.model], [str(first.name)], with_readout=False)
        engine.verify([first.model])  # every kernel against the nodes' own _step
        return engine.out_op.input_dim
    except UnsupportedGraph as err:
        logger.warning("%s", err)
        return None


def _batches(data: list[tuple[np.ndarray, np.ndarray]], warmup: int, width: int) -> list[list[int]]:
    """Models whose inputs have one shape, in groups whose features fit the budget."""
    out: list[list[int]] = []
    by_shape: dict[tuple, list[int]] = {}
    for i, (u, _) in enumerate(data):
        by_shape.setdefault(u.shape, []).append(i)
    for (n, t, _), idx in by_shape.items():
        size = max(1, FEATURE_BUDGET // (n * (t - warmup) * width * 8))
        out += [idx[k : k + size] for k in range(0, len(idx), size)]
    return out


def _fit_readout(
    controller: Controller,
    readout: Ridge,
    inputs: np.ndarray,
    y: np.ndarray,
    warmup: int,
    feats: np.ndarray | None,
) -> tuple[Controller, dict[str, float]]:
    """Fit one readout on batched features (N, T - warmup, F), or by ``Model.fit``."""
    y_fit = y[:, warmup:].reshape(-1, y.shape[2])
    # reservoirpy's fit drops timesteps whose target has a NaN; do the same on both paths
    keep = ~np.isnan(y_fit).any(axis=1)
    model = controller.model
    if feats is not None:
        x_fit = feats.reshape(-1, feats.shape[2])
        if not keep.all():
            x_fit = x_fit[keep]
        # one series: the sums run over the concatenated samples in episode order
        readout.fit(x_fit, y_fit[keep])
        pred = x_fit @ readout.Wout + readout.bias
    else:
        model.reset()
        model.fit(list(inputs), list(y), warmup=warmup)
        scale = controller.output_scale
        pred = np.concatenate([controller.run(u)[warmup:] / scale for u in inputs])[keep]
    model.reset()  # leave x = 0 (fit leaves the last episode's state) for the first step
    return controller, _metrics(pred, y_fit[keep], int(keep.sum()))


def fit_controller(
    model: Model,
    inputs: np.ndarray,
    targets: np.ndarray,
    warmup: int,
    output_scale: np.ndarray,
    batched: bool = True,
) -> tuple[Controller, dict[str, float]]:
    """Train the readout of one ``model``: :func:`fit_controllers` with a single model.

    Parameters
    ----------
    model : reservoirpy.Model
    inputs : np.ndarray, shape (N, T, I)
    targets : np.ndarray, shape (N, T, 2)
    warmup, output_scale, batched
        As in :func:`fit_controllers`.

    Returns
    -------
    controller : Controller
    metrics : dict of str to float
    """
    return fit_controllers([model], [inputs], [targets], warmup, output_scale, batched)[0]
