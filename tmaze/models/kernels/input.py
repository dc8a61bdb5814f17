"""The batched kernel of reservoirpy's ``Input`` node: its one input, passed through."""

from __future__ import annotations

from typing import Any

import numpy as np
from reservoirpy.nodes import Input

from tmaze.models.kernels.base import Kernel, register


@register(Input)
class InputKernel(Kernel):
    """``Input._step``: ``out = x``."""

    kind = "input"
    step = Input._step
    reads = ()

    def forward(
        self, layout: Any, op: Any, weights: Any, state: dict, inputs: list[np.ndarray]
    ) -> dict[str, np.ndarray]:
        return {"out": inputs[0]}
