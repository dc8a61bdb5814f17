"""Fit controllers' readouts to demonstrations by imitation (ridge regression)."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
from reservoirpy import Model
from reservoirpy.nodes import Ridge

from tmaze.models.batched import UnsupportedGraph, collect_states
from tmaze.models.controller import Controller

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

    Parameters
    ----------
    models : sequence of reservoirpy.Model
        From :func:`tmaze.models.graph.build_model`, one graph; exactly one trainable node
        each (the readout).  Trained in place.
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
        trainable = model.trainable_nodes
        if len(trainable) != 1:
            raise ValueError(f"model {controller.name} must have exactly one trainable node")
        controllers.append(controller)
        readouts.append(trainable[0])
        ys.append(y / scale)
        if not model.initialized:  # draws the reservoir weights (spectral radius)
            model.initialize(u[0], ys[-1][0])

    feats = None
    if batched:
        try:
            for c, r in zip(controllers, readouts, strict=True):
                if type(r) is not Ridge:
                    raise UnsupportedGraph(str(c.name), str(r.name), f"readout {type(r).__name__}")
            feats = collect_states(controllers, np.stack([u for u, _ in data]), start=warmup)
        except UnsupportedGraph as err:
            logger.warning("%s", err)

    results = []
    for i, (controller, readout, y) in enumerate(zip(controllers, readouts, ys, strict=True)):
        y_fit = y[:, warmup:].reshape(-1, y.shape[2])
        # reservoirpy's fit drops timesteps whose target has a NaN; do the same on both paths
        keep = ~np.isnan(y_fit).any(axis=1)
        model = controller.model
        if feats is not None:
            x_fit = feats[i].reshape(-1, feats.shape[3])[keep]
            # one series: the sums run over the concatenated samples in episode order
            readout.fit(x_fit, y_fit[keep])
            pred = x_fit @ readout.Wout + readout.bias
        else:
            model.reset()
            model.fit(list(data[i][0]), list(y), warmup=warmup)
            pred = np.concatenate([controller.run(u)[warmup:] / scale for u in data[i][0]])[keep]
        model.reset()  # leave x = 0 (fit leaves the last episode's state) for the first step
        results.append((controller, _metrics(pred, y_fit[keep], len(y_fit))))
    return results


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
