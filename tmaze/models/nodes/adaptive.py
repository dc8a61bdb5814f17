"""A reservoir whose time scale adapts online, unsupervised, to how fast its input varies.

The paper (Antonelo et al., ICRA 2008, §V) proposes "lowering the timescale of the reservoir
when the input is slowly varying (when the robot drives in a straight line along the main
corridor) and increasing this timescale back otherwise", after its refs [15] (leaky-integrator
ESNs: the leak rate sets the time scale) and [20] (a reservoir adapting to its input without a
teacher).  :class:`AdaptiveReservoir` does this with one leak rate per step for all units, from
the change of the input normalised by its running scale (docs/adaptive.md)::

    d_t   = ||u_t - u_{t-1}||                      (u_0 = 0: the first step sees its input as new)
    s_t   = s_{t-1} + scale_rate * (d_t - s_{t-1})   (s_0 = 0; running mean of d)
    z_t   = d_t / (sensitivity * s_t + eps)
    lr_t  = lr_min + (lr_max - lr_min) * z_t / (1 + z_t)       in [lr_min, lr_max)
    x_t   = (1 - lr_t) x_{t-1} + lr_t f(W x_{t-1} + Win u_t + bias)

A constant input gives d = 0 and so lr = lr_min exactly (long memory); a change large against
the input's usual change gives z >> 1 and lr -> lr_max (fast).  ``u_{t-1}``, ``s`` and ``lr`` are
node state (``state["prev"]``, ``["scale"]``, ``["leak"]``), so ``Model.step``, ``reset`` and the
batched engine carry and zero them like the reservoir state.

:class:`AdaptiveKernel` runs it on the batched engine, bit-identical to ``Model.step`` in
float64 on the sparse layout (every sum in the same order as ``_step``'s).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from reservoirpy.mat_gen import bernoulli, normal
from reservoirpy.nodes import Reservoir

from tmaze.models.kernels.base import register
from tmaze.models.kernels.reservoir import ReservoirKernel, ReservoirWeights, activate

#: Keeps z finite when the input has never changed (s = 0).
EPS = 1e-12


def _squared_norm(diff: np.ndarray, axis: int) -> np.ndarray:
    """``sum(diff ** 2)`` over ``axis`` (kept), added term by term from the first, so the
    batched kernel and ``_step`` sum in one order whatever the array's strides."""
    first = np.take(diff, [0], axis=axis)
    total = first * first
    for k in range(1, diff.shape[axis]):
        term = np.take(diff, [k], axis=axis)
        total = total + term * term
    return total


class AdaptiveReservoir(Reservoir):
    """A ``Reservoir`` whose leak rate follows the input's rate of change (module docstring).

    Parameters
    ----------
    units : int
    lr_min, lr_max : float
        Bounds of the leak rate, ``0 < lr_min <= lr_max <= 1``: ``lr_min`` for a constant
        input (time constant ~1/lr_min steps), ``lr_max`` approached on abrupt changes.
    scale_rate : float
        In (0, 1]: weight of the newest change in the running scale ``s`` (~1/scale_rate
        steps of memory).
    sensitivity : float
        > 0: a change of ``sensitivity * s`` puts the leak half-way between its bounds.
    sr, input_scaling, input_connectivity, rc_connectivity, Win, W, bias, activation,
    input_dim, dtype, seed, name
        As ``reservoirpy.nodes.Reservoir`` (whose ``lr`` this node replaces).
    """

    def __init__(
        self,
        units: int | None = None,
        lr_min: float = 0.05,
        lr_max: float = 1.0,
        scale_rate: float = 0.05,
        sensitivity: float = 1.0,
        sr: float = 1.0,
        input_scaling: float | Sequence[float] = 1.0,
        input_connectivity: float = 0.1,
        rc_connectivity: float = 0.1,
        Win: Any = bernoulli,
        W: Any = normal,
        bias: Any = 0.0,
        activation: str | Callable[..., Any] = "tanh",
        input_dim: int | None = None,
        dtype: type = np.float64,
        seed: int | np.random.Generator | None = None,
        name: str | None = None,
    ) -> None:
        if not 0 < lr_min <= lr_max <= 1:
            raise ValueError(f"need 0 < lr_min <= lr_max <= 1, got {lr_min}, {lr_max}")
        if not 0 < scale_rate <= 1:
            raise ValueError(f"scale_rate must be in (0, 1], got {scale_rate}")
        if not sensitivity > 0:
            raise ValueError(f"sensitivity must be > 0, got {sensitivity}")
        super().__init__(
            units=units,
            lr=lr_max,  # Reservoir's own leak: unused by _step
            sr=sr,
            input_scaling=input_scaling,
            input_connectivity=input_connectivity,
            rc_connectivity=rc_connectivity,
            Win=Win,
            W=W,
            bias=bias,
            activation=activation,
            input_dim=input_dim,
            dtype=dtype,
            seed=seed,
            name=name,
        )
        self.lr_min = float(lr_min)
        self.lr_max = float(lr_max)
        self.scale_rate = float(scale_rate)
        self.sensitivity = float(sensitivity)

    def initialize(self, x: Any, y: Any = None) -> None:
        super().initialize(x, y)
        self.state = {
            "out": self.state["out"],
            "prev": np.zeros((self.input_dim,)),
            "scale": np.zeros((1,)),
            "leak": np.zeros((1,)),
        }

    def _step(self, state: dict[str, np.ndarray], x: np.ndarray) -> dict[str, np.ndarray]:
        s = state["out"]
        d = np.sqrt(_squared_norm(x - state["prev"], axis=0))  # (1,)
        scale = state["scale"] + self.scale_rate * (d - state["scale"])
        z = d / (self.sensitivity * scale + EPS)
        lr = self.lr_min + (self.lr_max - self.lr_min) * (z / (1 + z))
        f = self.activation(self.W @ s + self.Win @ x + self.bias)
        return {"out": (1 - lr) * s + lr * f, "prev": np.array(x), "scale": scale, "leak": lr}


@dataclass
class AdaptiveWeights:
    """The reservoir's weights (lr unused) and the adaptation's parameters, each shaped to
    broadcast over a (G, 1, R) sparse / (G, R, 1) dense per-robot scalar."""

    reservoir: ReservoirWeights
    lr_min: np.ndarray
    span: np.ndarray  # lr_max - lr_min
    scale_rate: np.ndarray
    sensitivity: np.ndarray


@register(AdaptiveReservoir)
class AdaptiveKernel(ReservoirKernel):
    """``AdaptiveReservoir._step`` on a batch: the reservoir kernel's ``W x + Win u + bias``
    and activation, with a per-robot leak from its carried ``prev`` / ``scale``."""

    step = AdaptiveReservoir._step
    reads = ("W", "Win", "bias", "activation", "lr_min", "lr_max", "scale_rate", "sensitivity")
    leak_attributes = ()

    def state_sizes(self, node: Any) -> dict[str, int]:
        return {"out": int(node.output_dim), "prev": int(node.input_dim), "scale": 1, "leak": 1}

    def stack(self, layout: Any, nodes: Sequence[Any], dtype: np.dtype) -> AdaptiveWeights:
        def per_group(attr: str) -> np.ndarray:
            return np.array([getattr(r, attr) for r in nodes], dtype=dtype)[:, None, None]

        lr_min, lr_max = per_group("lr_min"), per_group("lr_max")
        return AdaptiveWeights(
            reservoir=super().stack(layout, nodes, dtype),
            lr_min=lr_min,
            span=lr_max - lr_min,
            scale_rate=per_group("scale_rate"),
            sensitivity=per_group("sensitivity"),
        )

    def select(self, layout: Any, w: AdaptiveWeights, groups: np.ndarray) -> AdaptiveWeights:
        return AdaptiveWeights(
            reservoir=super().select(layout, w.reservoir, groups),
            lr_min=w.lr_min[groups],
            span=w.span[groups],
            scale_rate=w.scale_rate[groups],
            sensitivity=w.sensitivity[groups],
        )

    def forward(
        self,
        layout: Any,
        op: Any,
        w: AdaptiveWeights,
        state: dict[str, np.ndarray],
        inputs: list[np.ndarray],
    ) -> dict[str, np.ndarray]:
        prev = state["out"]
        axis = 1 if layout.name == "sparse" else 2  # the features axis
        u = inputs[0] if len(inputs) == 1 else np.concatenate(inputs, axis=axis)
        d = np.sqrt(_squared_norm(u - state["prev"], axis=axis))  # (G, 1, R) / (G, R, 1)
        scale = state["scale"] + w.scale_rate * (d - state["scale"])
        z = d / (w.sensitivity * scale + EPS)
        lr = w.lr_min + w.span * (z / (1 + z))
        pre = activate(op.activation, self.preactivation(layout, w.reservoir, prev, inputs))
        f = pre.reshape(prev.shape)
        out = (1 - lr) * prev + lr * f
        return {"out": out, "prev": np.array(u), "scale": scale, "leak": lr}
