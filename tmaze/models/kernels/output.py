"""The batched kernel of reservoirpy's ``Output`` node: its one input, passed through."""

from __future__ import annotations

from typing import Any

import numpy as np
from reservoirpy.nodes import Output

from tmaze.models.kernels.base import Kernel, register


@register(Output)
class OutputKernel(Kernel):
    """``Output._step``: ``out = x``."""

    kind = "input"
    step = Output._step
    reads = ()

    def forward(
        self, layout: Any, op: Any, weights: Any, state: dict, inputs: list[np.ndarray]
    ) -> dict[str, np.ndarray]:
        return {"out": inputs[0]}
