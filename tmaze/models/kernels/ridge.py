"""The batched kernel of reservoirpy's ``Ridge`` readout: ``concat(inputs) @ Wout + bias``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from reservoirpy.node import Node
from reservoirpy.nodes import Ridge

from tmaze.models.kernels.base import Kernel, NotTrained, dense, per_unit, register, size


@dataclass
class ReadoutWeights:
    """A readout's ``Wout`` (G, F, out) and ``bias`` (G, 1, out), one entry per group."""

    Wout: np.ndarray
    bias: np.ndarray


@register(Ridge)
class RidgeKernel(Kernel):
    """``Ridge._step``: ``x @ Wout + bias`` on the concatenated inputs."""

    kind = "readout"
    step = Ridge._step
    reads = ("Wout", "bias")

    def check(self, node: Node, with_readout: bool) -> str | None:
        if not with_readout:
            return None
        if any(getattr(node, a) is None or callable(getattr(node, a)) for a in self.reads):
            raise NotTrained("no Wout")
        if (
            np.shape(node.Wout) != (node.input_dim, node.output_dim)
            or size(node.bias) != node.output_dim
        ):
            return "Wout/bias do not fit its dimensions"
        return None

    def stack(self, layout: Any, nodes: Sequence[Node], dtype: np.dtype) -> ReadoutWeights:
        n = int(nodes[0].output_dim)
        return ReadoutWeights(
            Wout=np.stack([dense(r.Wout, dtype) for r in nodes]),
            bias=np.stack([per_unit(r.bias, n, dtype) for r in nodes])[:, None, :],
        )

    def select(self, layout: Any, stacked: ReadoutWeights, groups: np.ndarray) -> ReadoutWeights:
        return ReadoutWeights(stacked.Wout[groups], stacked.bias[groups])

    def forward(
        self, layout: Any, op: Any, weights: ReadoutWeights, state: dict, inputs: list[np.ndarray]
    ) -> dict[str, np.ndarray]:
        features = layout.features(inputs)
        if layout.name == "sparse":
            # a stacked vector-matrix product: per robot the same BLAS call as reservoirpy's
            # x @ Wout on a contiguous x (a strided x would be summed in another order)
            y = np.matmul(features[:, :, None, :], weights.Wout[:, None])[:, :, 0]
            y += weights.bias
            return {"out": y.transpose(0, 2, 1)}
        y = np.matmul(features, weights.Wout)
        y += weights.bias
        return {"out": y}
