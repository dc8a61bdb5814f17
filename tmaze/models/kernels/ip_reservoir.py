"""The batched kernel of reservoirpy's ``IPReservoir`` (intrinsic plasticity, Schrauwen et al.
2008): a leaky reservoir whose units apply a per-unit gain ``a`` and bias ``b`` inside the
activation,

    r(t+1) = (1 - lr) r(t) + lr (W x(t) + Win u(t+1) + bias)
    x(t+1) = f(a * r(t+1) + b)

so it carries two states per unit (``state["internal"]`` = r, ``state["out"]`` = x).  ``a`` and
``b`` are what the train stage's unsupervised fit adapts (:func:`tmaze.train.fit_unsupervised`);
here they are read-only parameters, stacked per controller like ``bias``.

Bit-identical to ``IPReservoir._step`` in float64 on the sparse layout (the same
``W @ x + Win @ u + bias`` as :class:`~tmaze.models.kernels.reservoir.ReservoirKernel`, then the
same elementwise products in the same order), to rounding on the dense one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from reservoirpy.node import Node
from reservoirpy.nodes import IPReservoir

from tmaze.models.kernels.base import per_unit, register, size
from tmaze.models.kernels.reservoir import ReservoirKernel, ReservoirWeights, activate


@dataclass
class IPWeights:
    """The reservoir's weights and the plasticity's gain ``a`` and bias ``b``, each shaped
    like :attr:`ReservoirWeights.bias` (per unit, broadcasting over the robots)."""

    reservoir: ReservoirWeights
    gain: np.ndarray
    shift: np.ndarray


@register(IPReservoir)
class IPReservoirKernel(ReservoirKernel):
    """``IPReservoir._step`` on a batch: the reservoir kernel's pre-activation, leaked into
    the carried ``internal`` state, then ``f(a * r + b)``."""

    step = IPReservoir._step
    reads = ("W", "Win", "bias", "lr", "activation", "a", "b")

    def check(self, node: Node, with_readout: bool) -> str | None:
        why = super().check(node, with_readout)
        if why is not None:
            return why
        for attr in ("a", "b"):
            value = getattr(node, attr)
            if not isinstance(value, np.ndarray) or size(value) != int(node.output_dim):
                return f"{attr} is not a (units,) array"
        return None

    def state_sizes(self, node: Any) -> dict[str, int]:
        n = int(node.output_dim)
        return {"out": n, "internal": n}

    def stack(self, layout: Any, nodes: Sequence[Any], dtype: np.dtype) -> IPWeights:
        n = int(nodes[0].output_dim)
        sparse = layout.name == "sparse"

        def stacked(attr: str) -> np.ndarray:
            v = np.stack([per_unit(getattr(r, attr), n, dtype) for r in nodes])
            return v[:, :, None] if sparse else v[:, None, :]

        return IPWeights(super().stack(layout, nodes, dtype), stacked("a"), stacked("b"))

    def select(self, layout: Any, w: IPWeights, groups: np.ndarray) -> IPWeights:
        reservoir = super().select(layout, w.reservoir, groups)
        if layout.name == "sparse":  # (G, N, 1) -> (G * N, 1), like the reservoir's bias
            return IPWeights(
                reservoir, w.gain[groups].reshape(-1, 1), w.shift[groups].reshape(-1, 1)
            )
        return IPWeights(reservoir, w.gain[groups], w.shift[groups])

    def forward(
        self,
        layout: Any,
        op: Any,
        w: IPWeights,
        state: dict[str, np.ndarray],
        inputs: list[np.ndarray],
    ) -> dict[str, np.ndarray]:
        prev = state["out"]
        pre = self.preactivation(layout, w.reservoir, prev, inputs)
        if w.reservoir.leak is not None:
            # reservoirpy: (1 - lr) * r + lr * pre; same products, same (commutative) sum
            pre *= w.reservoir.leak
            pre += w.reservoir.keep * state["internal"].reshape(pre.shape)
        internal = pre
        out = activate(op.activation, w.gain * internal + w.shift)
        return {"out": out.reshape(prev.shape), "internal": internal.reshape(prev.shape)}
