"""Vectorised execution of many reservoirpy controllers on many robots at once.

reservoirpy steps one network on one input vector per Python call; a closed-loop test of
10 controllers x 30 robots then costs ~300 tiny sparse mat-vecs per simulation step.  This
module reads the weights out of the *real* reservoirpy nodes once and runs the same
equations on a batch, robots grouped by the controller that drives them.

What the engine replays of each node is its kernel (:mod:`tmaze.models.kernels`): the
reservoirpy ``_step`` it mirrors, the attributes it reads, its per-robot state and its step
on each layout, declared next to the node class with
:func:`tmaze.models.kernels.register`.  :func:`compile_batched` and :func:`compile_sessions`
find every node's kernel and then step each controller through reservoirpy's own
``Model.step`` and through the engine on a short probe sequence (:meth:`Engine.verify`);
anything unsupported or any disagreement raises :class:`UnsupportedGraph`
(``compile_batched`` then returns None so callers use the reference path,
``Controller.step`` per robot).

Shipped kernels: ``Input``, ``Output``, ``Reservoir`` (and every subclass keeping its
``_step``: scipy-sparse or dense ``W``/``Win``, scalar or per-unit ``lr`` and ``bias``, an
elementwise activation), ``Ridge``, and the adaptive-leak reservoir of
:mod:`tmaze.models.nodes.adaptive`, in any graph, with delayed edges replayed like reservoirpy's feedback buffers (a
node reads its source's output of ``delay`` steps ago, zeros before that).  The update is
the arithmetic of ``Model._step``: inputs concatenated as model input, undelayed parents,
delayed edges; ``f(W @ x + Win @ u + bias)``; then the leak ``(1 - lr) x + lr f``; the
readout ``concat(inputs) @ Wout + bias``.

Two memory layouts (:class:`SparseColumns`, :class:`DenseRows`) implement the same
operations, so one op loop (:meth:`Engine.forward`) serves both:

* ``sparse`` -- features x robots, arrays ``(groups, features, robots)``; each reservoir does
  one block-diagonal CSR product over all groups per step, every row summing its terms in
  reservoirpy's order, and the readout is the same per-robot ``x @ Wout`` BLAS call, so
  float64 results equal ``Model.step`` bit for bit.  Chosen when every reservoir has
  scipy-sparse ``W`` and ``Win`` (reservoirpy's default) and an elementwise activation.
* ``dense`` -- robots x features, arrays ``(groups, robots, features)``; one stacked GEMM per
  reservoir, results agree to rounding (~1e-12 over an episode).  A dense product
  propagates a NaN state entry through zero weights where a sparse one does not;
  non-finite runs are failures either way.

Robots live in a :class:`SessionPool`: each session is one robot driven by one controller,
with its own state; any subset of sessions can be advanced together and the others stay
untouched.  :class:`BatchedPolicy` (the closed-loop evaluator's interface) is a pool whose
sessions are all stepped every time, which runs in place without gathering.
:func:`collect_states` runs the same loop up to the readout for training.
"""

from __future__ import annotations

import logging
import traceback
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.sparse
from reservoirpy import Model
from reservoirpy import activationsfunc as act
from reservoirpy.node import Node, TrainableNode

from tmaze.models.controller import Controller
from tmaze.models.graph import readout_teacher, unsupervised
from tmaze.models.kernels import Kernel, KernelError, NotTrained, Tolerance, kernel_for
from tmaze.models.kernels.reservoir import ReservoirWeights  # noqa: F401 (re-exported)
from tmaze.models.kernels.ridge import ReadoutWeights  # noqa: F401 (re-exported)
from tmaze.rng import generator

logger = logging.getLogger(__name__)

MODEL_INPUT = -1
"""Source id of the model's input vector in an :class:`OpInput`."""

LAYOUTS = ("auto", "sparse", "dense")
"""Accepted ``layout`` arguments: ``auto`` picks ``sparse`` when every reservoir is sparse."""


class UnsupportedGraph(ValueError):
    """The batched engine cannot run this graph exactly; use the reference path.

    Attributes
    ----------
    node : str
        Name (or class) of the offending node, or ``"*"`` for a graph-level reason.
    """

    def __init__(self, model_name: str, node: str, why: str) -> None:
        super().__init__(model_name, node, why)  # args pickle: a sweep worker sends it back
        self.model_name = model_name
        self.node = node
        self.why = why

    def __str__(self) -> str:
        return (
            f"model {self.model_name} has node {self.node} the batched engine cannot "
            f"vectorise ({self.why}); using the reference path"
        )


# --- the compiled graph -------------------------------------------------------------------


@dataclass(frozen=True)
class OpInput:
    """One piece of a node's input, in reservoirpy's concatenation order.

    Attributes
    ----------
    source : int
        Index (in ``Model.nodes``) of the node whose output this is, or :data:`MODEL_INPUT`.
    delay : int
        [steps] 0 for a direct edge; ``d`` reads the source's output of ``d`` steps ago.
    width : int
        Size of the piece.
    """

    source: int
    delay: int
    width: int


@dataclass(frozen=True)
class Op:
    """One node of the compiled graph, in execution order.

    Attributes
    ----------
    index : int
        Position of the node in ``Model.nodes`` (the same for every controller).
    name : str
        Node name, for messages.
    kind : str
        ``input``, ``reservoir`` or ``readout`` (:data:`tmaze.models.kernels.base.KINDS`).
    dim : int
        Output size.
    inputs : tuple of OpInput
    kernel : Kernel
        What runs the node (:func:`tmaze.models.kernels.kernel_for`).
    state : tuple of (str, int)
        The per-robot state it carries, ``(key of node.state, size)``, ``out`` first;
        empty for stateless kinds.
    activation : callable or None
        :meth:`Kernel.activation` (e.g. a reservoir's activation).
    """

    index: int
    name: str = field(compare=False)
    kind: str
    dim: int
    inputs: tuple[OpInput, ...]
    kernel: Kernel
    state: tuple[tuple[str, int], ...] = ()
    activation: Callable[..., Any] | None = None

    @property
    def input_dim(self) -> int:
        return sum(i.width for i in self.inputs)


def _node_label(node: Node, i: int) -> str:
    return node.name if node.name is not None else f"{type(node).__name__}#{i}"


def _check_node(node: Node, label: str, model_name: str, with_readout: bool) -> Kernel:
    """The node's :class:`Kernel`, after checking the attributes it names."""
    kernel = kernel_for(node)
    if isinstance(kernel, str):
        raise UnsupportedGraph(model_name, label, kernel)
    missing = [a for a in kernel.reads if not hasattr(node, a)]
    if missing:
        raise UnsupportedGraph(model_name, label, f"no attribute {', '.join(missing)}")
    try:
        why = kernel.check(node, with_readout)
    except NotTrained:
        raise ValueError(f"model {model_name}: readout {label} is not trained (no Wout)") from None
    if why is not None:
        raise UnsupportedGraph(model_name, label, why)
    if kernel.kind == "reservoir":
        sizes = kernel.state_sizes(node)
        have = {k: np.shape(v) for k, v in (getattr(node, "state", None) or {}).items()}
        want = {k: (n,) for k, n in sizes.items()}
        if next(iter(sizes), None) != "out" or have != want:
            raise KernelError(
                f"model {model_name}: kernel {kernel.name} of node {label} "
                f"({type(node).__name__}) declares state {want}, the node carries {have}"
            )
    return kernel


def _compile_graph(model: Model, model_name: str, with_readout: bool) -> tuple[list[Op], int]:
    """Translate ``model``'s graph to ops; return (ops, index of the output node)."""
    if not model.initialized:
        raise ValueError(f"model {model_name} is not initialised (fit or step it first)")
    if len(model.outputs) != 1:
        raise UnsupportedGraph(model_name, "*", f"{len(model.outputs)} outputs")
    index = {node: i for i, node in enumerate(model.nodes)}
    delayed = [(p, d, c) for p, d, c in model.edges if d > 0]
    ops: list[Op] = []
    for node in model.execution_order:
        i = index[node]
        label = _node_label(node, i)
        kernel = _check_node(node, label, model_name, with_readout)
        # Model._step's concatenation order: model input, undelayed parents, delayed edges
        pieces: list[OpInput] = []
        if node in model.inputs:
            pieces.append(OpInput(MODEL_INPUT, 0, int(node.input_dim)))
        pieces += [OpInput(index[p], 0, int(p.output_dim)) for p in model.parents[node]]
        pieces += [OpInput(index[p], d, int(p.output_dim)) for p, d, c in delayed if c is node]
        if sum(p.width for p in pieces) != node.input_dim:
            raise UnsupportedGraph(model_name, label, "input size does not match its edges")
        if kernel.kind == "input" and len(pieces) != 1:
            raise UnsupportedGraph(model_name, label, "Input/Output with several sources")
        state = tuple(kernel.state_sizes(node).items()) if kernel.kind == "reservoir" else ()
        ops.append(
            Op(
                i,
                label,
                kernel.kind,
                int(node.output_dim),
                tuple(pieces),
                kernel,
                state,
                kernel.activation(node),
            )
        )
    if not with_readout:
        # Training features are the readout's inputs.  Anything that reads a supervised
        # trainable node's output is teacher-forced by reservoirpy's fit, which needs the
        # targets; an unsupervised node (IPReservoir) is fitted before, and then just runs.
        for p, _d, _c in model.edges:
            if isinstance(p, TrainableNode) and not unsupervised(type(p)):
                raise UnsupportedGraph(
                    model_name, _node_label(p, index[p]), "feedback from a readout"
                )
    return ops, index[model.outputs[0]]


# --- weights and state ----------------------------------------------------------------------


Weights = dict[int, Any]
"""Per-op weights of one batch of groups (:meth:`Kernel.select`), keyed by :attr:`Op.index`."""


@dataclass
class BatchState:
    """What a batch of robots carries from one step to the next (all zero at x(0) = 0).

    Attributes
    ----------
    nodes : dict of (int, str) to ndarray
        Each stateful node's state by (op index, key of its ``node.state``), in the
        layout's (G, ., .) form.
    rings : dict of (int, int) to ndarray
        Delay lines by (source op index, delay d), shape (d, *source's layout form); slot
        ``k`` holds the source's output of ``k + 1`` steps ago (a shift register, like
        reservoirpy's rolled feedback buffers), so a ring is per-robot state that moves
        with the robot's rows and needs no shared step counter.
    """

    nodes: dict[int, np.ndarray]
    rings: dict[tuple[int, int], np.ndarray]


class Layout:
    """How a batch is laid out in memory: where the robots and the features go.

    Every per-op array is ``(G, ., .)`` with the controller groups first; subclasses fix
    where the robots and the features go.  :meth:`Engine.forward` and the kernels
    (:mod:`tmaze.models.kernels`, which branch on :attr:`name`) are written against this.
    """

    name: str
    robot_axis: int  # of a (G, ., .) per-op array

    def zeros(self, n_groups: int, dim: int, n_rows: int, dtype: np.dtype) -> np.ndarray:
        raise NotImplementedError

    def from_rows(self, x: np.ndarray) -> np.ndarray:
        """(G, R, dim) robots-by-features -> this layout."""
        raise NotImplementedError

    def to_rows(self, v: np.ndarray) -> np.ndarray:
        """This layout -> (G, R, dim) (a view when possible)."""
        raise NotImplementedError

    def features(self, inputs: list[np.ndarray], out: np.ndarray | None = None) -> np.ndarray:
        """A node's input pieces concatenated per robot, (G, R, F), features contiguous (a
        readout then reads each robot's features as one contiguous vector, as reservoirpy
        does); written into ``out`` if given (any (G, R, F) array whose last axis is
        contiguous)."""
        rows = [self.to_rows(u) for u in inputs]
        if out is None:
            width = sum(r.shape[2] for r in rows)
            out = np.empty((*rows[0].shape[:2], width), rows[0].dtype)
        # one (transposing) copy per piece; concatenate would keep the pieces' stride order
        # and need a second copy to make the features contiguous
        k = 0
        for r in rows:
            out[:, :, k : k + r.shape[2]] = r
            k += r.shape[2]
        return out


class SparseColumns(Layout):
    """Features x robots: arrays (G, dim, R); reservoirs as block-diagonal CSR products.

    Kept as CSR in the nodes' own entry order, a row's sum runs over the same terms in the
    same order as reservoirpy's ``W @ x`` (scipy's csr_matvec) for every robot column, so
    float64 states equal ``Model.step``'s exactly, whichever robots share the batch.
    """

    name = "sparse"
    robot_axis = 2

    def zeros(self, n_groups: int, dim: int, n_rows: int, dtype: np.dtype) -> np.ndarray:
        return np.zeros((n_groups, dim, n_rows), dtype)

    def from_rows(self, x: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(x.transpose(0, 2, 1))

    def to_rows(self, v: np.ndarray) -> np.ndarray:
        return v.transpose(0, 2, 1)


class DenseRows(Layout):
    """Robots x features: arrays (G, R, dim); each reservoir one stacked GEMM per step,
    ``[x, u] @ [W.T; Win.T]``, and the readout one stacked GEMM."""

    name = "dense"
    robot_axis = 1

    def zeros(self, n_groups: int, dim: int, n_rows: int, dtype: np.dtype) -> np.ndarray:
        return np.zeros((n_groups, n_rows, dim), dtype)

    def from_rows(self, x: np.ndarray) -> np.ndarray:
        return x

    def to_rows(self, v: np.ndarray) -> np.ndarray:
        return v


def _one_robot(ndim: int, axes: tuple[int, int], group: int, row: int) -> tuple[slice, ...]:
    """Basic-slicing index of one robot, keeping every axis (length 1 on the two)."""
    index = [slice(None)] * ndim
    index[axes[0]], index[axes[1]] = slice(group, group + 1), slice(row, row + 1)
    return tuple(index)


def _take(a: np.ndarray, axes: tuple[int, int], groups: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``a``'s entries of robots ``rows[i, j]`` of groups ``groups[i]``, as a compact array
    with the same axes; ``axes`` are (group axis, robot axis) of ``a``."""
    if rows.size == 1:  # one robot (a server's lone session): plain slicing, no moveaxis
        return a[_one_robot(a.ndim, axes, int(groups[0]), int(rows.flat[0]))].copy()
    sub = np.moveaxis(a, axes, (0, 1))[groups[:, None], rows]
    return np.ascontiguousarray(np.moveaxis(sub, (0, 1), axes))


def _put(
    a: np.ndarray, axes: tuple[int, int], groups: np.ndarray, rows: np.ndarray, values: Any
) -> None:
    """Inverse of :func:`_take`: write ``values`` back into ``a`` in place."""
    if rows.size == 1:
        a[_one_robot(a.ndim, axes, int(groups[0]), int(rows.flat[0]))] = values
        return
    if isinstance(values, np.ndarray):
        values = np.moveaxis(values, axes, (0, 1))
    np.moveaxis(a, axes, (0, 1))[groups[:, None], rows] = values


class Engine:
    """A compiled graph for a list of same-graph models: ops, layout, stacked weights.

    Parameters
    ----------
    models : sequence of reservoirpy.Model
        Initialised models of one graph (their order is the controller index).
    names : sequence of str
        For messages.
    dtype : numpy float type
    with_readout : bool
        False compiles everything up to the readout (training features; the readout need
        not be trained).
    layout : {"auto", "sparse", "dense"}

    Raises
    ------
    UnsupportedGraph
        A node without a kernel (:func:`tmaze.models.kernels.kernel_for`), or a graph the
        engine does not replay.
    ValueError
        An uninitialised model, an untrained readout (``with_readout``), a bad ``layout``.
    """

    #: Selections of groups whose weights stay assembled (block-diagonal CSR costs ~50 us
    #: per controller to build)
    CACHED_SELECTIONS = 16

    def __init__(
        self,
        models: Sequence[Model],
        names: Sequence[str],
        dtype: type = np.float64,
        with_readout: bool = True,
        layout: str = "auto",
    ) -> None:
        if layout not in LAYOUTS:
            raise ValueError(f"layout: got {layout!r}; allowed: {', '.join(LAYOUTS)}")
        self.dtype = np.dtype(dtype)
        self.with_readout = with_readout
        self.names = list(names)
        ops, self.out_index = _compile_graph(models[0], self.names[0], with_readout)
        for model, name in zip(models[1:], self.names[1:], strict=True):
            other, _ = _compile_graph(model, name, with_readout)
            if other != ops:
                # one op applies one activation to every controller: they must share the
                # function object (reservoirpy's, or a module-level function of one's own)
                diff = next((b for a, b in zip(ops, other, strict=False) if a != b), None)
                if diff is not None and replace(diff, activation=None) == replace(
                    ops[other.index(diff)], activation=None
                ):
                    raise UnsupportedGraph(
                        name, diff.name, f"its activation is not model {self.names[0]}'s object"
                    )
                raise UnsupportedGraph(name, "*", f"graph differs from model {self.names[0]}'s")
        self.ops = ops
        self.out_op = next(o for o in ops if o.index == self.out_index)
        self.n_models = len(models)
        self.in_dim = next(p.width for o in ops for p in o.inputs if p.source == MODEL_INPUT)
        self.rings = sorted({(p.source, p.delay) for o in ops for p in o.inputs if p.delay > 0})
        self._dims = {o.index: o.dim for o in ops}
        reservoirs = [m.nodes[o.index] for o in ops if o.kind == "reservoir" for m in models]
        self._sparse_weights = all(
            scipy.sparse.issparse(getattr(r, "W", None))
            and scipy.sparse.issparse(getattr(r, "Win", None))
            for r in reservoirs
        )
        softmax = any(o.activation is act.softmax for o in ops)
        if layout == "auto":
            sparse = bool(reservoirs) and self._sparse_weights and not softmax
            layout = "sparse" if sparse else "dense"
        if layout == "sparse" and softmax:
            raise UnsupportedGraph(self.names[0], "*", "softmax needs the dense layout")
        self.layout: Layout = SparseColumns() if layout == "sparse" else DenseRows()
        self._kernels = {o.index: o.kernel for o in ops}
        self._stacked: Weights = {}
        for op in ops:
            if op.kind == "readout" and not with_readout and op.index == self.out_index:
                continue  # the readout being trained: its inputs are what is collected
            w = op.kernel.stack(self.layout, [m.nodes[op.index] for m in models], self.dtype)
            if w is not None:
                self._stacked[op.index] = w
        self._selections: OrderedDict[tuple[int, ...], Weights] = OrderedDict()

    @property
    def exact(self) -> bool:
        """Whether outputs equal reservoirpy's ``Model.step`` bit for bit: the sparse layout
        on sparse weights (reservoirpy's dense ``W @ x`` is a BLAS call), in float64, and
        no kernel declaring a tolerance."""
        return (
            self.layout.name == "sparse"
            and self._sparse_weights
            and self.dtype == np.float64
            and all(o.kernel.tolerance is None for o in self.ops)
        )

    def weights(self, groups: np.ndarray) -> Weights:
        """Per-op weights for a batch of the controllers ``groups`` (sorted, unique)."""
        key = tuple(int(g) for g in groups)
        if key in self._selections:
            self._selections.move_to_end(key)
            return self._selections[key]
        groups = np.asarray(key, dtype=np.intp)
        out: Weights = {
            index: self._kernels[index].select(self.layout, w, groups)
            for index, w in self._stacked.items()
        }
        self._selections[key] = out
        if len(self._selections) > self.CACHED_SELECTIONS:
            self._selections.popitem(last=False)
        return out

    # --- state ------------------------------------------------------------------------------

    def zeros(self, n_groups: int, n_rows: int) -> BatchState:
        """The state of ``n_groups`` x ``n_rows`` robots at x(0) = 0."""
        zeros = self.layout.zeros
        return BatchState(
            nodes={
                (o.index, key): zeros(n_groups, n, n_rows, self.dtype)
                for o in self.ops
                for key, n in o.state
            },
            rings={
                (s, d): np.stack([zeros(n_groups, self._dims[s], n_rows, self.dtype)] * d)
                for s, d in self.rings
            },
        )

    def take(self, state: BatchState, groups: np.ndarray, rows: np.ndarray) -> BatchState:
        """A compact copy of the robots ``rows[i, j]`` of the groups ``groups[i]``."""
        r = self.layout.robot_axis
        return BatchState(
            nodes={k: _take(a, (0, r), groups, rows) for k, a in state.nodes.items()},
            rings={k: _take(a, (1, r + 1), groups, rows) for k, a in state.rings.items()},
        )

    def put(
        self, state: BatchState, groups: np.ndarray, rows: np.ndarray, values: BatchState | float
    ) -> None:
        """Write a compact state from :meth:`take` (or a scalar: 0 resets) back into ``state``."""
        r = self.layout.robot_axis
        compact = isinstance(values, BatchState)
        for k, a in state.nodes.items():
            _put(a, (0, r), groups, rows, values.nodes[k] if compact else values)
        for k, a in state.rings.items():
            _put(a, (1, r + 1), groups, rows, values.rings[k] if compact else values)

    def grow(self, state: BatchState, n_groups: int, n_rows: int) -> BatchState:
        """``state`` with room for ``n_rows`` robots per group (the new rows at x = 0)."""
        bigger = self.zeros(n_groups, n_rows)
        r = self.layout.robot_axis
        for old, new, axis in [
            *((state.nodes[k], bigger.nodes[k], r) for k in state.nodes),
            *((state.rings[k], bigger.rings[k], r + 1) for k in state.rings),
        ]:
            np.moveaxis(new, axis, 0)[: old.shape[axis]] = np.moveaxis(old, axis, 0)
        return bigger

    # --- the op loop --------------------------------------------------------------------------

    def forward(
        self,
        weights: Weights,
        state: BatchState,
        x: np.ndarray,
        features_only: bool = False,
        features_out: np.ndarray | None = None,
        probe: bool = False,
    ) -> np.ndarray:
        """Advance a batch by one step; ``state`` is updated in place.

        Parameters
        ----------
        weights : Weights
            From :meth:`weights` for the batch's groups.
        state : BatchState
            (G, R) robots.
        x : ndarray, shape (G, R, in_dim)
            Model input of every robot.
        features_only : bool
            Stop at the output readout and return its input features instead (training).
        features_out : ndarray, shape (G, R, F), optional
            Where to write those features (last axis contiguous).
        probe : bool
            Check every kernel's returned state against its declaration (:meth:`verify`).

        Returns
        -------
        ndarray, shape (G, R, out)
            The output node's value per robot (a view), or its features (G, R, F).
        """
        layout = self.layout
        outs: dict[int, np.ndarray] = {}
        x = layout.from_rows(np.asarray(x, dtype=self.dtype))

        def piece(p: OpInput) -> np.ndarray:
            if p.source == MODEL_INPUT:
                return x
            if p.delay == 0:
                return outs[p.source]
            return state.rings[(p.source, p.delay)][p.delay - 1]

        result = None
        for op in self.ops:
            inputs = [piece(p) for p in op.inputs]
            if features_only and op.kind == "readout" and op.index == self.out_index:
                result = layout.features(inputs, features_out)
                continue
            prev = {key: state.nodes[(op.index, key)] for key, _ in op.state}
            new = op.kernel.forward(layout, op, weights.get(op.index), prev, inputs)
            if probe:
                self._check_returned(op, new, prev, inputs)
            for key, _ in op.state:
                state.nodes[(op.index, key)] = new[key]
            outs[op.index] = new["out"]
        # the one place the delay lines move: each shifts by one and takes this step's value
        for (src, d), ring in state.rings.items():
            if d > 1:
                ring[1:] = ring[:-1]
            ring[0] = outs[src]
        return result if features_only else layout.to_rows(outs[self.out_index])

    # --- the contract check -------------------------------------------------------------------

    def _check_returned(
        self, op: Op, new: Any, prev: dict[str, np.ndarray], inputs: list[np.ndarray]
    ) -> None:
        """Raise :class:`KernelError` if ``op``'s kernel returned other than it declares."""
        ref = inputs[0] if inputs else next(iter(prev.values()))
        n_groups, n_rows = ref.shape[0], ref.shape[self.layout.robot_axis]
        declared = dict(op.state) if op.state else {"out": op.dim}
        for key, n in declared.items():
            want = self.layout.zeros(n_groups, n, n_rows, self.dtype)
            got = new.get(key) if isinstance(new, dict) else None
            if (
                not isinstance(got, np.ndarray)
                or got.shape != want.shape
                or got.dtype != want.dtype
            ):
                what = (
                    f"{got.dtype}{got.shape}" if isinstance(got, np.ndarray) else type(got).__name__
                )
                raise KernelError(
                    f"model {self.names[0]}: kernel {op.kernel.name} of node {op.name} returned "
                    f"{key!r} as {what}, declared {want.dtype}{want.shape} on the probe"
                )

    def verify(self, models: Sequence[Model]) -> None:
        """Step every model through reservoirpy's ``Model.step`` and through the engine on a
        short probe sequence from x = 0 and compare every stateful node's state (every key
        of its ``node.state``) and, with the readout, the output: bit for bit when
        :attr:`exact`, else within the layout's rounding or the kernels' declared
        :class:`~tmaze.models.kernels.base.Tolerance`.  Two robots per controller, with
        different inputs, are stepped side by side, so a kernel that mixes robots shows.

        The models' states and feedback buffers are restored afterwards.

        Raises
        ------
        UnsupportedGraph
            If anything differs by more than that, naming the first node that does.
        KernelError
            A node's own ``_step`` raising on the probe, or a kernel returning a state of
            another shape or dtype than it declares.
        """
        n_steps = 2 + max((d for _, d in self.rings), default=0)
        first = generator(0, "batched", "probe").random((n_steps, self.in_dim))
        probe = np.stack([first, first[::-1]], axis=1)  # (T, 2 robots, in)
        tracked = [(o, key) for o in self.ops for key, _ in o.state]
        expected = [
            _reservoirpy_probe(m, name, probe, tracked, self.out_index, self.with_readout)
            for m, name in zip(models, self.names, strict=True)
        ]
        state = self.zeros(self.n_models, 2)
        weights = self.weights(np.arange(self.n_models))
        got_out, got_state = [], {(o.index, k): [] for o, k in tracked}
        for u in probe:
            x = np.broadcast_to(u, (self.n_models, *u.shape))
            y = self.forward(weights, state, x, features_only=not self.with_readout, probe=True)
            got_out.append(np.asarray(y, dtype=np.float64))
            for (index, key), series in got_state.items():
                series.append(self.layout.to_rows(state.nodes[(index, key)]).astype(np.float64))
        compared = [(o, key, np.stack(got_state[(o.index, key)], 1)) for o, key in tracked]
        if self.with_readout:
            compared.append((self.out_op, None, np.stack(got_out, 1)))
        declared = [o.kernel.tolerance for o in self.ops if o.kernel.tolerance is not None]
        for m, (name, (want_out, want_state)) in enumerate(zip(self.names, expected, strict=True)):
            for op, key, got in compared:
                want = want_out if key is None else want_state[(op.index, key)]
                err = _disagreement(got[m], want, self.exact, self.dtype, declared)
                if err is not None:
                    node = models[m].nodes[op.index]
                    what = "output" if key is None else f"state {key!r}"
                    raise UnsupportedGraph(
                        name,
                        f"{op.name} ({type(node).__name__})",
                        f"kernel {op.kernel.name}: {what} differs from Model.step by "
                        f"{err:.3g} on a probe",
                    )


def _disagreement(
    got: np.ndarray,
    want: np.ndarray,
    exact: bool,
    dtype: np.dtype,
    declared: Sequence[Tolerance],
) -> float | None:
    """None when ``got`` agrees with ``want``, else the measured error (inf: NaNs differ)."""
    if got.shape != want.shape:
        return np.inf
    if exact:
        if np.array_equal(got, want, equal_nan=True):
            return None
        return float(np.nanmax(np.abs(got - want)))
    scale = float(np.nanmax(np.abs(want), initial=0.0))
    tol = (1e-9 if dtype == np.float64 else 1e-3) * (1 + scale)
    tol = max([tol, *(t.atol + t.rtol * scale for t in declared)])
    if not np.array_equal(np.isnan(got), np.isnan(want)):
        return np.inf
    err = float(np.nanmax(np.abs(got - want), initial=0.0))
    return None if err <= tol else err


def _reservoirpy_probe(
    model: Model,
    name: str,
    u: np.ndarray,
    tracked: Sequence[tuple[Op, str]],
    out_index: int,
    with_readout: bool,
) -> tuple[np.ndarray, dict[tuple[int, str], np.ndarray]]:
    """``model.step`` on each row of ``u[:, r]`` from a reset, for each robot ``r``, leaving
    the model as it was: the outputs (T, R, out) and the ``tracked`` node states (T, R, n).

    Without the readout (training), a readout not fitted yet gets zero weights for the
    probe (``Model.step`` must pass through it; its output is not compared)."""
    states = {node: node.state for node in model.nodes}
    buffers = model.feedback_buffers
    readout = model.nodes[out_index]
    saved = {a: getattr(readout, a, None) for a in ("Wout", "bias")}
    if not with_readout and not isinstance(saved["Wout"], np.ndarray):
        readout.Wout = np.zeros((readout.input_dim, readout.output_dim))
        readout.bias = np.zeros((readout.output_dim,))
    outputs, series = [], {(o.index, k): [] for o, k in tracked}
    try:
        for r in range(u.shape[1]):
            model.reset()
            rows, traces = [], {k: [] for k in series}
            for u_t in u[:, r]:
                rows.append(np.asarray(_model_step(model, name, u_t), dtype=np.float64))
                for index, key in traces:
                    traces[(index, key)].append(np.array(model.nodes[index].state[key], float))
            outputs.append(np.stack(rows))
            for k, v in traces.items():
                series[k].append(np.stack(v))
    finally:
        for node, s in states.items():
            node.state = s
        model.feedback_buffers = buffers
        for a, v in saved.items():
            if hasattr(readout, a):
                setattr(readout, a, v)
    return np.stack(outputs, 1), {k: np.stack(v, 1) for k, v in series.items()}


def _model_step(model: Model, name: str, u_t: np.ndarray) -> np.ndarray:
    """``model.step(u_t)``; a node's ``_step`` raising becomes a one-line
    :class:`KernelError` naming the node."""
    try:
        return model.step(u_t)
    except Exception as err:
        culprit = "a node"
        for frame, _ in traceback.walk_tb(err.__traceback__):
            node = frame.f_locals.get("self")
            if frame.f_code.co_name == "_step" and node in model.nodes:
                i = model.nodes.index(node)
                culprit = f"node {_node_label(node, i)} ({type(node).__name__})"
        why = " ".join(str(err).split())
        raise KernelError(
            f"model {name}: {culprit}'s _step raised {type(err).__name__} on the probe: {why}"
        ) from err


# --- sessions --------------------------------------------------------------------------------


@dataclass(frozen=True)
class _StepPlan:
    """Where the requested sessions live and how their rows are batched."""

    controllers: np.ndarray  # (k,) controller of each request
    whole: bool  # every slot of the pool, in storage order: step in place
    groups: np.ndarray  # (G',) controllers in the batch
    rows: np.ndarray  # (G', k_max) pool row of each batch position (padded by repetition)
    source: np.ndarray  # (G', k_max) request index feeding each batch position
    back: np.ndarray  # (k,) flat batch position of each request


class SessionPool:
    """Robots ("sessions") that come and go, each driven by one of the compiled controllers.

    A session is opened for a controller with state x = 0, advanced by :meth:`step`
    together with whichever other sessions are stepped at the same time, reset to x = 0,
    and closed (its slot is reused; capacity grows as needed).  A session's commands do not
    depend on which sessions share its steps, nor in which order: with the sparse layout in
    float64 they equal stepping that robot alone through reservoirpy's ``Model.step`` from
    a reset, bit for bit.

    Build with :func:`compile_sessions`.

    Examples
    --------
    >>> pool = compile_sessions(controllers)            # doctest: +SKIP
    >>> a, b = pool.open(0), pool.open(3)               # two robots, controllers 0 and 3
    >>> turn_speed = pool.step([a, b], sensors)         # sensors: (2, n_inputs)
    >>> pool.step([b], sensors[1:])                     # only b moves on; a keeps its state
    >>> pool.reset(a); pool.close(b)
    """

    def __init__(self, engine: Engine, output_scale: np.ndarray, capacity: int = 1) -> None:
        if not engine.with_readout:
            raise ValueError("a session pool needs an engine compiled with its readout")
        self._engine = engine
        self._scale = np.asarray(output_scale, dtype=np.float64)  # (C, out)
        self._capacity = max(1, int(capacity))
        self._state = engine.zeros(engine.n_models, self._capacity)
        # free rows per controller, as stacks whose top is the lowest row
        self._free = [list(range(self._capacity - 1, -1, -1)) for _ in range(engine.n_models)]
        self._slots: dict[int, tuple[int, int]] = {}
        self._next_id = 0
        self._version = 0  # bumped by open/close: invalidates the cached step plan
        self._plan_key: tuple[int, bytes] | None = None
        self._plan: _StepPlan | None = None

    @property
    def n_controllers(self) -> int:
        """Controllers sessions can be opened for (indices 0 .. n - 1)."""
        return self._engine.n_models

    @property
    def n_inputs(self) -> int:
        """[1] sensor inputs per robot."""
        return self._engine.in_dim

    @property
    def dtype(self) -> np.dtype:
        """Floating type of the weights and states."""
        return self._engine.dtype

    @property
    def layout(self) -> str:
        """``sparse`` or ``dense`` (see the module docstring)."""
        return self._engine.layout.name

    @property
    def capacity(self) -> int:
        """Slots per controller currently allocated."""
        return self._capacity

    @property
    def sessions(self) -> list[int]:
        """Ids of the open sessions, in opening order."""
        return list(self._slots)

    def __len__(self) -> int:
        return len(self._slots)

    def controller_of(self, session: int) -> int:
        """Controller index driving ``session``."""
        return self._slot(session)[0]

    def _slot(self, session: int) -> tuple[int, int]:
        try:
            return self._slots[int(session)]
        except (KeyError, TypeError, ValueError):
            raise KeyError(f"no open session {session!r}") from None

    def open(self, controller: int) -> int:
        """Open a session driven by ``controller``, at x = 0; return its id (an int not
        used before by this pool)."""
        if not isinstance(controller, (int, np.integer)) or not (
            0 <= controller < self.n_controllers
        ):
            raise ValueError(
                f"controller must be an int in [0, {self.n_controllers}), got {controller!r}"
            )
        c = int(controller)
        if not self._free[c]:
            self._grow(2 * self._capacity)
        row = self._free[c].pop()
        session = self._next_id
        self._next_id += 1
        self._slots[session] = (c, row)
        self._version += 1
        return session

    def reset(self, session: int) -> None:
        """Zero ``session``'s state and delay lines (x = 0, as at :meth:`open`)."""
        c, row = self._slot(session)
        self._engine.put(self._state, np.array([c]), np.array([[row]]), 0)

    def close(self, session: int) -> None:
        """Close ``session`` and free its slot."""
        self.reset(session)
        c, row = self._slots.pop(int(session))
        self._free[c].append(row)
        self._version += 1

    def _grow(self, capacity: int) -> None:
        old = self._capacity
        self._state = self._engine.grow(self._state, self.n_controllers, capacity)
        for free in self._free:  # new rows go under the existing free ones, lowest on top
            free[:0] = range(capacity - 1, old - 1, -1)
        self._capacity = capacity
        self._version += 1

    def _plan_for(self, ids: np.ndarray) -> _StepPlan:
        key = (self._version, ids.tobytes())
        if key == self._plan_key:
            return self._plan
        slots = [self._slot(s) for s in ids]
        if len(set(slots)) != len(slots):
            raise ValueError("step: a session is listed twice")
        c = np.fromiter((s[0] for s in slots), np.intp, len(slots))
        r = np.fromiter((s[1] for s in slots), np.intp, len(slots))
        k, cap = len(slots), self._capacity
        if k == self.n_controllers * cap and np.array_equal(c * cap + r, np.arange(k)):
            everyone = np.arange(self.n_controllers)
            grid = np.arange(k).reshape(self.n_controllers, cap)
            plan = _StepPlan(c, True, everyone, grid % cap, grid, np.arange(k))
        else:
            groups, gidx, counts = np.unique(c, return_inverse=True, return_counts=True)
            order = np.argsort(gidx, kind="stable")
            rank = np.empty(k, np.intp)
            rank[order] = np.arange(k) - np.repeat(np.cumsum(counts) - counts, counts)
            width = int(counts.max())
            source = np.empty((len(groups), width), np.intp)
            source[gidx, rank] = np.arange(k)
            # pad each group with copies of its first session: the copy computes the very
            # same values, so writing it back twice is harmless
            pad = np.arange(width)[None, :] >= counts[:, None]
            source[pad] = np.broadcast_to(source[:, :1], source.shape)[pad]
            plan = _StepPlan(c, False, groups, r[source], source, gidx * width + rank)
        self._plan_key, self._plan = key, plan
        return plan

    def step(self, sessions: Sequence[int] | np.ndarray, sensors: np.ndarray) -> np.ndarray:
        """Advance ``sessions`` by one step; every other session stays as it is.

        Parameters
        ----------
        sessions : sequence of int, length k
            Open session ids, each at most once, in any order.
        sensors : ndarray, shape (k, n_inputs)
            Sensor readings [1] of each session, in the order of ``sessions``.

        Returns
        -------
        ndarray, float64, shape (k, 2)
            ``[turn [deg], speed [d.u.]]`` per session; unclipped, may be non-finite.
        """
        ids = np.asarray(sessions, dtype=np.int64).reshape(-1)
        u = np.asarray(sensors)
        if u.shape != (ids.size, self.n_inputs):
            raise ValueError(f"sensors must have shape {(ids.size, self.n_inputs)}, got {u.shape}")
        if ids.size == 0:
            return np.zeros((0, self._scale.shape[1]))
        plan = self._plan_for(ids)
        engine = self._engine
        weights = engine.weights(plan.groups)
        if plan.whole:
            state = self._state
            x = u.reshape(len(plan.groups), self._capacity, -1)
        else:
            state = engine.take(self._state, plan.groups, plan.rows)
            x = u[plan.source]
        y = engine.forward(weights, state, x)
        if not plan.whole:
            engine.put(self._state, plan.groups, plan.rows, state)
        y = y.reshape(-1, y.shape[-1])[plan.back]
        return y.astype(np.float64) * self._scale[plan.controllers]


class BatchedPolicy:
    """Many trained controllers stepping a fixed batch of robots at once (the evaluator's
    interface to a :class:`SessionPool`).

    Build with :func:`compile_batched`.  Call :meth:`reset` with the controller index of
    every robot at the start of each batch of episodes, then :meth:`step` once per
    simulation step.  Robots given in contiguous, equal groups per controller (the
    evaluator's plan) are stepped in place; any other mix works too.
    """

    def __init__(self, engine: Engine, output_scale: np.ndarray) -> None:
        self._engine = engine
        self._scale = output_scale  # (C, 2) [deg, d.u.]
        self._pool: SessionPool | None = None
        self._sessions = np.zeros(0, np.int64)

    @property
    def n_inputs(self) -> int:
        """[1] sensor inputs per robot."""
        return self._engine.in_dim

    @property
    def dtype(self) -> np.dtype:
        """Floating type of the weights and states."""
        return self._engine.dtype

    @property
    def layout(self) -> str:
        """``sparse`` or ``dense`` (see the module docstring)."""
        return self._engine.layout.name

    def reset(self, assignment: np.ndarray) -> None:
        """Start new episodes with zero states: robot ``b`` is driven by ``assignment[b]``.

        Parameters
        ----------
        assignment : np.ndarray of int, shape (B,)
            Index into the ``controllers`` given to :func:`compile_batched`, per robot; any
            mix and order.
        """
        a = np.asarray(assignment).reshape(-1)
        n_models = len(self._scale)
        if (
            a.size == 0
            or not np.issubdtype(a.dtype, np.integer)
            or a.min() < 0
            or a.max() >= n_models
        ):
            raise ValueError(f"assignment must be ints in [0, {n_models}), got {assignment!r}")
        capacity = int(np.bincount(a, minlength=n_models).max())
        self._pool = SessionPool(self._engine, self._scale, capacity)
        self._sessions = np.array([self._pool.open(int(c)) for c in a], dtype=np.int64)

    def step(self, u: np.ndarray) -> np.ndarray:
        """Advance every robot's network by one step.

        Parameters
        ----------
        u : np.ndarray, shape (B, n_inputs)
            Sensor readings [1] of each robot, in the order given to :meth:`reset`.

        Returns
        -------
        np.ndarray, float64, shape (B, 2)
            ``[turn [deg], speed [d.u.]]`` per robot; unclipped, may be non-finite.
        """
        if self._pool is None:
            raise RuntimeError("call reset(assignment) before step()")
        if np.shape(u) != (self._sessions.size, self.n_inputs):
            raise ValueError(
                f"u must have shape {(self._sessions.size, self.n_inputs)}, got {np.shape(u)}"
            )
        return self._pool.step(self._sessions, u)


def _engine_for(
    controllers: Sequence[Controller], dtype: type, layout: str
) -> tuple[Engine, np.ndarray]:
    if len(controllers) == 0:
        raise ValueError("the batched engine needs at least one controller")
    models = [c.model for c in controllers]
    engine = Engine(models, [str(c.name) for c in controllers], dtype, True, layout)
    engine.verify(models)
    scale = np.stack([np.asarray(c.output_scale, dtype=np.float64) for c in controllers])
    return engine, scale


def compile_sessions(
    controllers: Sequence[Controller], dtype: type = np.float64, layout: str = "auto"
) -> SessionPool:
    """Compile trained controllers of one graph into an empty :class:`SessionPool`.

    Parameters
    ----------
    controllers : sequence of Controller
        Trained controllers (initialised models with a fitted readout), all built from the
        same model config; their index is what :meth:`SessionPool.open` takes.
    dtype : numpy float type, default np.float64
        ``np.float32`` halves memory traffic; commands then agree with the float64
        reference to ~1e-4 of their scale (``output_scale``: 15 deg, 17 d.u.) over an episode.
    layout : {"auto", "sparse", "dense"}
        Memory layout (module docstring); ``auto`` picks ``sparse`` for sparse reservoirs.

    Raises
    ------
    UnsupportedGraph
        A node without a kernel, or the engine disagreeing with ``Model.step`` on the probe.
    KernelError
        A kernel returning other than it declares, a node's ``_step`` raising on the probe.
    ValueError
        No controllers, a model not initialised, a readout not trained.
    """
    return SessionPool(*_engine_for(controllers, dtype, layout))


def compile_batched(
    controllers: Sequence[Controller], dtype: type = np.float64, layout: str = "auto"
) -> BatchedPolicy | None:
    """Compile trained controllers of one graph into a :class:`BatchedPolicy`.

    Parameters are those of :func:`compile_sessions`.

    Returns
    -------
    BatchedPolicy or None
        ``None`` (after one log line) if some node or graph cannot be vectorised exactly,
        e.g. a custom node type; callers then step each ``Controller`` themselves.

    Raises
    ------
    ValueError
        If ``controllers`` is empty or a model is not initialised / its readout not trained.
    """
    try:
        return BatchedPolicy(*_engine_for(controllers, dtype, layout))
    except UnsupportedGraph as err:
        logger.warning("%s", err)
        return None


def collect_states(
    controllers: Controller | Sequence[Controller],
    inputs: np.ndarray,
    dtype: type = np.float64,
    start: int = 0,
    layout: str = "auto",
) -> np.ndarray:
    """The readout's input features of every episode of every controller, all at once.

    Each episode starts from zero states (x(0) = 0), as reservoirpy's ``Model.fit`` does for
    every series of a freshly reset model.  The readouts need not be trained; an
    uninitialised model is initialised from its inputs (output size from
    ``controller.output_scale``).

    Parameters
    ----------
    controllers : Controller or sequence of Controller
        Of one graph, which must be vectorisable and must not feed a readout's output back.
    inputs : np.ndarray, shape (N, T, I), or (C, N, T, I) for C controllers
        Sensor readings [1] of N episodes of T steps (per controller).
    dtype : numpy float type, default np.float64
    start : int, default 0
        [steps] features of the steps before ``start`` (e.g. a warm-up) are not returned.
    layout : {"auto", "sparse", "dense"}

    Returns
    -------
    np.ndarray, shape (N, T - start, F), or (C, N, T - start, F)
        What the readout receives at each step (reservoirpy's concatenation order: model
        input if the readout is a model input, then undelayed parents, then delayed edges),
        ``F`` = the readout's ``input_dim``.

    Raises
    ------
    UnsupportedGraph
        (a ``ValueError``) if the graph cannot be replayed by the batched engine.
    """
    single = isinstance(controllers, Controller)
    group = [controllers] if single else list(controllers)
    x_all = np.asarray(inputs, dtype=np.float64)
    if single:
        x_all = x_all[None]
    if x_all.ndim != 4 or x_all.shape[0] != len(group):
        want = "(N, T, I)" if single else f"({len(group)}, N, T, I)"
        raise ValueError(f"inputs must have shape {want}, got {np.shape(inputs)}")
    _, n, t_len, _ = x_all.shape
    if not 0 <= start < t_len:
        raise ValueError(f"start must be in [0, {t_len}), got {start}")
    for c, x in zip(group, x_all, strict=True):
        if not c.model.initialized:
            c.model.initialize(
                x[0], readout_teacher(c.model, np.zeros((t_len, len(c.output_scale))))
            )
    engine = Engine([c.model for c in group], [str(c.name) for c in group], dtype, False, layout)
    weights = engine.weights(np.arange(len(group)))
    state = engine.zeros(len(group), n)
    x_all = x_all.astype(engine.dtype)
    feats = np.empty((len(group), n, t_len - start, engine.out_op.input_dim), engine.dtype)
    for t in range(t_len):
        out = feats[:, :, t - start] if t >= start else None
        engine.forward(weights, state, x_all[:, :, t], features_only=True, features_out=out)
    return feats[0] if single else feats
