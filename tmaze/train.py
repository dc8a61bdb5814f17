"""Fit a controller's readout to demonstrations by imitation (ridge regression)."""

from __future__ import annotations

import logging

import numpy as np
from reservoirpy import Model
from reservoirpy.nodes import Ridge
from scipy import linalg

from tmaze.models.batched import UnsupportedGraph, collect_states
from tmaze.models.controller import Controller

logger = logging.getLogger(__name__)


def _solve_ridge(ridge: Ridge, x: np.ndarray, y: np.ndarray) -> None:
    """Fit ``ridge`` on features ``x`` (S, F) and targets ``y`` (S, O) in place.

    The same normal equations as reservoirpy 0.4's ``Ridge.worker`` + ``Ridge.master``
    (centred by the sample means when ``fit_bias``, plus ``ridge * I``, symmetric solve), so
    the result equals ``Ridge.fit`` to rounding; only the sums are taken over the
    concatenated samples instead of per series.
    """
    n = x.shape[0]
    xxt = x.T @ x
    yxt = x.T @ y
    if ridge.fit_bias:
        x_mean = x.sum(axis=0) / n
        y_mean = y.sum(axis=0) / n
        xxt -= n * np.outer(x_mean, x_mean)
        yxt -= n * np.outer(x_mean, y_mean)
    wout = linalg.solve(xxt + ridge.ridge * np.eye(x.shape[1]), yxt, assume_a="sym")
    ridge.Wout = wout
    ridge.bias = y_mean - x_mean @ wout if ridge.fit_bias else np.zeros((y.shape[1],))


def _nrmse(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Per-column RMSE / std of the target (NaN for a constant target column)."""
    rmse = np.sqrt(np.mean((pred - target) ** 2, axis=0))
    std = target.std(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(std > 0, rmse / np.where(std > 0, std, 1.0), np.nan)


def fit_controller(
    model: Model,
    inputs: np.ndarray,
    targets: np.ndarray,
    warmup: int,
    output_scale: np.ndarray,
    batched: bool = True,
) -> tuple[Controller, dict[str, float]]:
    """Train the readout of ``model`` on demonstrations and wrap it as a :class:`Controller`.

    Every episode starts from zero states (the paper's x(0) = 0); the first ``warmup`` steps
    of every episode (the robot standing still) are run but dropped from the regression.

    Parameters
    ----------
    model : reservoirpy.Model
        From :func:`tmaze.models.graph.build_model`; exactly one trainable node (the readout).
        Trained in place.
    inputs : np.ndarray, shape (N, T, I)
        Sensor readings [1] of N demonstrations of T steps.
    targets : np.ndarray, shape (N, T, 2)
        The expert's commands ``[turn [deg], speed [d.u.]]`` at each step.
    warmup : int
        [steps] dropped at the start of every episode, ``0 <= warmup < T``.
    output_scale : np.ndarray, shape (2,)
        ``[max_turn_deg, max_speed]`` [deg, d.u.]; the readout is fitted to
        ``targets / output_scale``.
    batched : bool, default True
        True: collect the readout features of all episodes at once with
        :func:`tmaze.models.batched.collect_states` and solve the ridge normal equations
        here (readout must be a ``Ridge``); the weights are stored in the model's ``Ridge``
        node, so the model remains an ordinary, initialised reservoirpy model.  Falls back
        to False (one log line) if the graph cannot be vectorised.  False: reservoirpy's own
        ``model.fit`` on the list of episodes after ``model.reset()`` (reservoirpy 0.4
        starts every series of one ``fit`` call from the model's *current* state, so the
        reset is what makes that x(0) = 0).

    Returns
    -------
    controller : Controller
        The trained model with ``output_scale``.
    metrics : dict of str to float
        ``nrmse_turn``, ``nrmse_speed``: open-loop training NRMSE of each output over the
        post-warm-up steps of all episodes, RMSE / standard deviation of that target
        (scale-free; 1.0 = no better than the mean, NaN for a constant target).
        ``n_samples``: regression rows (post-warm-up steps with finite targets).
    """
    inputs = np.asarray(inputs, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    scale = np.asarray(output_scale, dtype=np.float64).reshape(-1)
    if inputs.ndim != 3 or targets.ndim != 3 or targets.shape[:2] != inputs.shape[:2]:
        raise ValueError(
            f"inputs (N, T, I) and targets (N, T, 2) must match, got {inputs.shape}, {targets.shape}"
        )
    if targets.shape[2] != scale.size:
        raise ValueError(f"targets have {targets.shape[2]} outputs, output_scale {scale.size}")
    if not 0 <= warmup < inputs.shape[1]:
        raise ValueError(f"warmup must be in [0, {inputs.shape[1]}), got {warmup}")
    y = targets / scale
    controller = Controller(model, scale)
    readouts = model.trainable_nodes
    if len(readouts) != 1:
        raise ValueError(f"model {controller.name} must have exactly one trainable node")
    readout = readouts[0]

    feats = None
    if batched:
        try:
            if type(readout) is not Ridge:
                raise UnsupportedGraph(
                    str(controller.name), str(readout.name), f"readout {type(readout).__name__}"
                )
            if not model.initialized:
                model.initialize(inputs[0], y[0])
            feats = collect_states(controller, inputs)
        except UnsupportedGraph as err:
            logger.warning("%s", err)

    y_fit = y[:, warmup:].reshape(-1, y.shape[2])
    # reservoirpy's fit drops timesteps whose target has a NaN; do the same on both paths
    keep = ~np.isnan(y_fit).any(axis=1)
    if feats is not None:
        x_fit = feats[:, warmup:].reshape(-1, feats.shape[2])[keep]
        _solve_ridge(readout, x_fit, y_fit[keep])
        pred = x_fit @ readout.Wout + readout.bias
    else:
        if not model.initialized:  # reset() needs the buffers that initialize() creates
            model.initialize(inputs[0], y[0])
        model.reset()
        model.fit(list(inputs), list(y), warmup=warmup)
        pred = np.concatenate([controller.run(u)[warmup:] / scale for u in inputs])[keep]
    model.reset()  # leave x = 0 (fit leaves the last episode's state) for the first step

    nrmse = _nrmse(pred, y_fit[keep])
    metrics = {
        "nrmse_turn": float(nrmse[0]),
        "nrmse_speed": float(nrmse[1]),
        "n_samples": float(keep.sum()),
    }
    return controller, metrics
