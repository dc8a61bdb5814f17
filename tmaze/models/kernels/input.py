"""The batched kernel of reservoirpy's ``Input`` node: its one input, passed through."""

from __future__ import annotations

from reservoirpy.nodes import Input

from tmaze.models.kernels.base import PassThrough, register


@register(Input)
class InputKernel(PassThrough):
    """``Input._step``: ``out = x``."""

    step = Input._step
