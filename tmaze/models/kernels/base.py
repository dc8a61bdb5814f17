"""What a node kind declares to run on the batched engine: the :class:`Kernel` protocol and
the registry that maps reservoirpy node classes to kernels.

A kernel mirrors one reservoirpy ``_step`` (:attr:`Kernel.step`): it names the attributes it
copies out of the node (:attr:`Kernel.reads`), the per-robot state it carries (the node's own
``state`` keys, :meth:`Kernel.state_sizes`), stacks the parameters of one node per controller
(:meth:`Kernel.stack`), selects the controllers of a batch (:meth:`Kernel.select`) and steps a
batch in either memory layout (:meth:`Kernel.forward`).  It is declared next to its node class
with :func:`register`; the shipped ``Input``, ``Output``, ``Reservoir`` and ``Ridge`` use the
same decorator (``tmaze/models/kernels/{input,output,reservoir,ridge}.py``).

State collection for training needs nothing more: the train stage runs the same kernels up
to the graph's output readout and collects that readout's concatenated inputs
(:func:`tmaze.models.batched.collect_states`), so a kernel's ``forward`` serves training,
evaluation and serving alike; a ``readout`` kernel's :meth:`Kernel.check` is told whether its
weights must be trained yet (``with_readout``).

Which kernel runs a node (:func:`kernel_for`): the first class of the node's MRO that has a
registered kernel *whose* ``step`` *is the node's resolved* ``_step``.  A ``Reservoir`` subclass
that does not override ``_step`` (it changes only elementwise terms: ``lr``, ``bias``,
``activation``) therefore runs on the ``Reservoir`` kernel with no code of its own; one that
overrides ``_step`` needs its own kernel.  Whatever the kernel, the engine's probe
(:meth:`tmaze.models.batched.Engine.verify`) steps reservoirpy's ``Model.step`` beside it and
requires agreement -- bit for bit, or within :attr:`Kernel.tolerance`.

Kernels are found for node classes imported from ``model.allowed_modules`` (importing the
module runs its ``@register``) and from the modules named by the ``tmaze.kernels`` package
entry point group, loaded on the first look-up.
"""

from __future__ import annotations

import importlib.metadata
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import scipy.sparse
from reservoirpy.node import Node

logger = logging.getLogger(__name__)

ENTRY_POINT_GROUP = "tmaze.kernels"
"""Package entry point group whose entries name modules that register kernels."""

KINDS = ("input", "reservoir", "readout")
"""``input``: passes its one input through; ``reservoir``: carries per-robot state from step
to step; ``readout``: a stateless map of its concatenated inputs (a trainable node when it is
the model's output)."""


class NotTrained(ValueError):
    """Raised by :meth:`Kernel.check`: a readout that must be trained is not."""


class KernelError(ValueError):
    """A kernel does not keep its own declaration (a state shape, a dtype), or a node's own
    ``_step`` fails on the probe: a bug to fix, not a graph to fall back on."""


@dataclass(frozen=True)
class Tolerance:
    """How far a kernel's float64 results may be from ``Model.step``'s on the probe:
    ``|got - expected| <= atol + rtol * max|expected|`` over every compared value."""

    rtol: float
    atol: float


class Kernel:
    """One node kind on the batched engine (subclass it and decorate with :func:`register`).

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`.
    step : callable
        The reservoirpy ``_step`` whose arithmetic :meth:`forward` replays (a function, e.g.
        ``Reservoir._step``); a node resolving ``_step`` to anything else is not run by it.
    reads : tuple of str
        Attributes copied out of the node at compile time; nothing else of it is looked at.
    tolerance : Tolerance or None
        None: bit-identical to ``Model.step`` in float64 wherever the layout is (the sparse
        layout on sparse weights); otherwise the declared bound, in every layout.
    """

    kind: str = "readout"
    step: Callable[..., Any]
    reads: tuple[str, ...] = ()
    tolerance: Tolerance | None = None

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # ``step = Reservoir._step`` names a function, not a method of the kernel
        step = cls.__dict__.get("step")
        if step is not None and not isinstance(step, staticmethod):
            cls.step = staticmethod(step)

    @property
    def name(self) -> str:
        return type(self).__name__

    def check(self, node: Node, with_readout: bool) -> str | None:
        """Why ``node`` cannot run on this kernel (None: it can).  Called after ``reads``
        were found on the node; a readout's ``with_readout`` says whether it must be trained."""
        return None

    def state_sizes(self, node: Node) -> dict[str, int]:
        """Per-robot state carried between steps, ``{key of node.state: size}`` (``out``
        first); ``reservoir`` kernels only."""
        return {"out": int(node.output_dim)}

    def activation(self, node: Node) -> Callable[..., Any] | None:
        """A function that is part of the compiled graph's identity (two controllers of one
        engine must use the same), e.g. a reservoir's activation."""
        return None

    def stack(self, layout: Any, nodes: Sequence[Node], dtype: np.dtype) -> Any:
        """The parameters of one node per controller, in ``layout``'s form (None: none)."""
        return None

    def select(self, layout: Any, stacked: Any, groups: np.ndarray) -> Any:
        """The parameters of the controllers ``groups`` (sorted, unique) for one batch."""
        return stacked

    def forward(
        self,
        layout: Any,
        op: Any,
        weights: Any,
        state: dict[str, np.ndarray],
        inputs: list[np.ndarray],
    ) -> dict[str, np.ndarray]:
        """One step of a batch of robots.

        Parameters
        ----------
        layout : tmaze.models.batched.Layout
            ``layout.name`` is ``sparse`` (arrays (G, dim, R)) or ``dense`` ((G, R, dim)).
        op : tmaze.models.batched.Op
            The compiled node (``op.dim``, ``op.activation``, ``op.inputs``).
        weights : object
            From :meth:`select`.
        state : dict of str to ndarray
            The state of :meth:`state_sizes` at t, in the layout's form (empty for
            stateless kinds); not modified.
        inputs : list of ndarray
            The node's input pieces in reservoirpy's concatenation order, layout form.

        Returns
        -------
        dict of str to ndarray
            The state at t + 1 (every key of :meth:`state_sizes`) or, stateless, ``{"out":
            output}``; ``out`` is the node's output, in the layout's form and dtype.
        """
        raise NotImplementedError


class PassThrough(Kernel):
    """An ``input`` kernel: the node's one input is its output (``Input``, ``Output``)."""

    kind = "input"

    def forward(
        self, layout: Any, op: Any, weights: Any, state: dict, inputs: list[np.ndarray]
    ) -> dict[str, np.ndarray]:
        return {"out": inputs[0]}


_REGISTRY: dict[type, Kernel] = {}
_entry_points_loaded = False

K = TypeVar("K", bound=type[Kernel])


def register(*node_classes: type) -> Callable[[K], K]:
    """Class decorator: the decorated :class:`Kernel` runs ``node_classes`` (and their
    subclasses that keep its ``step``).

    Raises
    ------
    ValueError
        A class that already has a kernel, a non-Node class, a bad ``kind``, or a ``step``
        that is not the node class's ``_step``.
    """

    def decorate(kernel_cls: K) -> K:
        kernel = kernel_cls()
        if kernel.kind not in KINDS:
            raise ValueError(f"kernel {kernel.name}: kind {kernel.kind!r}; allowed: {KINDS}")
        for cls in node_classes:
            if not (isinstance(cls, type) and issubclass(cls, Node)):
                raise ValueError(f"kernel {kernel.name}: {cls!r} is not a reservoirpy Node class")
            if cls._step is not kernel.step:
                raise ValueError(f"kernel {kernel.name}: its step is not {cls.__qualname__}._step")
            if cls in _REGISTRY:
                raise ValueError(
                    f"{cls.__qualname__} already has kernel {_REGISTRY[cls].name}; "
                    f"cannot also register {kernel.name}"
                )
            _REGISTRY[cls] = kernel
        return kernel_cls

    return decorate


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            ep.load()  # importing the module runs its @register
        except Exception as err:  # a broken plug-in must not stop the shipped kernels
            logger.warning("entry point %s = %s: cannot load (%s)", ep.name, ep.value, err)


def registered() -> dict[type, Kernel]:
    """Every node class with a kernel, shipped and loaded (a copy)."""
    _load_entry_points()
    return dict(_REGISTRY)


def kernel_for(node: Node) -> Kernel | str:
    """The kernel that runs ``node``, or why there is none (a short phrase)."""
    if "_step" in vars(node):
        return "an instance-level _step"
    return kernel_for_class(type(node))


def kernel_for_class(node_class: type) -> Kernel | str:
    """The kernel that runs instances of ``node_class`` (:func:`kernel_for`, before any
    instance exists), or why there is none (a short phrase)."""
    _load_entry_points()
    step = node_class._step
    for cls in node_class.__mro__:
        kernel = _REGISTRY.get(cls)
        if kernel is not None and kernel.step is step:
            return kernel
    if any(cls in _REGISTRY for cls in node_class.__mro__):
        return f"type {node_class.__name__} overrides _step and declares no kernel"
    return f"type {node_class.__name__} has no kernel"


# --- helpers shared by the kernels ------------------------------------------------------------


def dense(w: object, dtype: np.dtype) -> np.ndarray:
    """A weight (scipy sparse, ndarray or scalar) as a dense array of ``dtype``."""
    if scipy.sparse.issparse(w):
        w = w.toarray()
    return np.asarray(w, dtype=dtype)


def per_unit(value: object, n: int, dtype: np.dtype) -> np.ndarray:
    """A scalar or (n,) parameter as an (n,) array."""
    return np.broadcast_to(dense(value, dtype).reshape(-1), (n,))


def size(value: Any) -> int:
    """Number of entries of a scalar or array parameter (-1 for a sparse matrix)."""
    return int(np.size(value)) if not scipy.sparse.issparse(value) else -1


def concat_features(layout: Any, inputs: list[np.ndarray]) -> np.ndarray:
    """A node's input pieces as one array in the layout's form (concatenated features)."""
    if len(inputs) == 1:
        return inputs[0]
    return np.concatenate(inputs, axis=1 if layout.name == "sparse" else 2)
