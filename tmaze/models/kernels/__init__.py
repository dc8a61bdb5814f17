"""Node kinds of the batched engine: the :class:`~tmaze.models.kernels.base.Kernel` protocol,
its registry, and one module per shipped kind (``input``, ``output``, ``reservoir``,
``ridge``), each registering its kernel with the same :func:`register` a user's node uses.
See ``docs/engine.md`` ("Kernels: giving a node the fast path")."""

from tmaze.models.kernels import input, ip_reservoir, output, reservoir, ridge  # noqa: F401
from tmaze.models.kernels.base import (
    ENTRY_POINT_GROUP,
    Kernel,
    KernelError,
    NotTrained,
    Tolerance,
    kernel_for,
    kernel_for_class,
    register,
    registered,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "Kernel",
    "KernelError",
    "NotTrained",
    "Tolerance",
    "kernel_for",
    "kernel_for_class",
    "register",
    "registered",
]
