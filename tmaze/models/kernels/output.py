"""The batched kernel of reservoirpy's ``Output`` node: its one input, passed through."""

from __future__ import annotations

from reservoirpy.nodes import Output

from tmaze.models.kernels.base import PassThrough, register


@register(Output)
class OutputKernel(PassThrough):
    """``Output._step``: ``out = x``."""

    step = Output._step
