"""Vectorised execution of many reservoirpy controllers on many robots at once.

reservoirpy steps one network on one input vector per Python call; a closed-loop test of
10 controllers x 30 robots then costs ~300 tiny sparse mat-vecs per simulation step.  This
module reads the weights out of the *real* reservoirpy nodes once and runs the same
equations on a batch, robots grouped by the controller that drives them.

What the engine replays is written down in :data:`NODE_CONTRACTS`: for each supported node
type (exact types, since a subclass may override ``_step``), the reservoirpy ``_step`` it
mirrors and the attributes it reads.  :func:`compile_batched` and :func:`compile_sessions`
check every node against that table and then step each controller through reservoirpy's
own ``Model.step`` and through the engine on a short probe sequence; anything unsupported
or any disagreement raises :class:`UnsupportedGraph` (``compile_batched`` then returns None
so callers use the reference path, ``Controller.step`` per robot).

Supported: ``Input``, ``Output``, ``Reservoir`` (scipy-sparse or dense ``W``/``Win``, scalar
or per-unit ``lr`` and ``bias``, the activations of ``reservoirpy.activationsfunc``) and
``Ridge``, in any graph, with delayed edges replayed like reservoirpy's feedback buffers (a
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
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse
from reservoirpy import Model
from reservoirpy import activationsfunc as act
from reservoirpy.node import Node, TrainableNode
from reservoirpy.nodes import Input, Output, Reservoir, Ridge

from tmaze.models.controller import Controller
from tmaze.models.sparse import CsrOperator, sum_of_products
from tmaze.rng import generator

logger = logging.getLogger(__name__)

MODEL_INPUT = -1
"""Source id of the model's input vector in an :class:`OpInput`."""

LAYOUTS = ("auto", "sparse", "dense")
"""Accepted ``layout`` arguments: ``auto`` picks ``sparse`` when every reservoir is sparse."""

#: Activations applied elementwise over the units (softmax normalises the units axis, which
#: is the last axis only in the dense layout).
_ACTIVATIONS = (act.tanh, act.identity, act.relu, act.sigmoid, act.softplus, act.softmax)


@dataclass(frozen=True)
class NodeContract:
    """What the engine takes from one reservoirpy node type.

    Attributes
    ----------
    kind : str
        ``input`` (passes its input through), ``reservoir`` or ``readout``.
    step : callable
        The reservoirpy ``_step`` whose arithmetic the engine replays; a node whose class
        or instance resolves ``_step`` to anything else is not supported.
    reads : tuple of str
        The attributes the engine copies out of the node at compile time; nothing else of
        the node is looked at.
    """

    kind: str
    step: Callable[..., Any]
    reads: tuple[str, ...]


NODE_CONTRACTS: dict[type, NodeContract] = {
    Input: NodeContract("input", Input._step, ()),
    Output: NodeContract("input", Output._step, ()),
    Reservoir: NodeContract("reservoir", Reservoir._step, ("W", "Win", "bias", "lr", "activation")),
    Ridge: NodeContract("readout", Ridge._step, ("Wout", "bias")),
}
"""Supported node types (exact), keyed by class."""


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
        ``input``, ``reservoir`` or ``readout`` (:data:`NODE_CONTRACTS`).
    dim : int
        Output size.
    inputs : tuple of OpInput
    activation : callable or None
        A reservoir's activation.
    """

    index: int
    name: str = field(compare=False)
    kind: str
    dim: int
    inputs: tuple[OpInput, ...]
    activation: Callable[..., Any] | None = None

    @property
    def input_dim(self) -> int:
        return sum(i.width for i in self.inputs)


def _node_label(node: Node, i: int) -> str:
    return node.name if node.name is not None else f"{type(node).__name__}#{i}"


def _size(value: Any) -> int:
    return int(np.size(value)) if not scipy.sparse.issparse(value) else -1


def _check_node(node: Node, label: str, model_name: str, with_readout: bool) -> NodeContract:
    """The node's :class:`NodeContract`, after checking the attributes it names."""
    contract = NODE_CONTRACTS.get(type(node))
    if contract is None:
        raise UnsupportedGraph(model_name, label, f"type {type(node).__name__}")
    if "_step" in vars(node) or type(node)._step is not contract.step:
        raise UnsupportedGraph(model_name, label, "its _step is not reservoirpy's")
    missing = [a for a in contract.reads if not hasattr(node, a)]
    if missing:
        raise UnsupportedGraph(model_name, label, f"no attribute {', '.join(missing)}")
    n_in, n_out = node.input_dim, node.output_dim
    if contract.kind == "reservoir":
        for attr, shape in (("W", (n_out, n_out)), ("Win", (n_out, n_in))):
            w = getattr(node, attr)
            ok = scipy.sparse.issparse(w) or isinstance(w, np.ndarray)
            if not ok or tuple(w.shape) != shape:
                raise UnsupportedGraph(model_name, label, f"{attr} is not a {shape} matrix")
        for attr in ("bias", "lr"):
            if callable(getattr(node, attr)) or _size(getattr(node, attr)) not in (1, n_out):
                raise UnsupportedGraph(model_name, label, f"{attr} is not a scalar or (units,)")
        if node.activation not in _ACTIVATIONS:
            raise UnsupportedGraph(model_name, label, "custom activation")
    elif contract.kind == "readout" and with_readout:
        if any(getattr(node, a) is None or callable(getattr(node, a)) for a in contract.reads):
            raise ValueError(f"model {model_name}: readout {label} is not trained (no Wout)")
        if np.shape(node.Wout) != (n_in, n_out) or _size(node.bias) != n_out:
            raise UnsupportedGraph(model_name, label, "Wout/bias do not fit its dimensions")
    return contract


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
        contract = _check_node(node, label, model_name, with_readout)
        # Model._step's concatenation order: model input, undelayed parents, delayed edges
        pieces: list[OpInput] = []
        if node in model.inputs:
            pieces.append(OpInput(MODEL_INPUT, 0, int(node.input_dim)))
        pieces += [OpInput(index[p], 0, int(p.output_dim)) for p in model.parents[node]]
        pieces += [OpInput(index[p], d, int(p.output_dim)) for p, d, c in delayed if c is node]
        if sum(p.width for p in pieces) != node.input_dim:
            raise UnsupportedGraph(model_name, label, "input size does not match its edges")
        if contract.kind == "input" and len(pieces) != 1:
            raise UnsupportedGraph(model_name, label, "Input/Output with several sources")
        activation = node.activation if contract.kind == "reservoir" else None
        ops.append(Op(i, label, contract.kind, int(node.output_dim), tuple(pieces), activation))
    if not with_readout:
        # Training features are the readout's inputs.  Anything that reads a trainable
        # node's output is teacher-forced by reservoirpy's fit, which needs the targets.
        for p, _d, _c in model.edges:
            if isinstance(p, TrainableNode):
                raise UnsupportedGraph(
                    model_name, _node_label(p, index[p]), "feedback from a readout"
                )
    return ops, index[model.outputs[0]]


# --- weights and state ----------------------------------------------------------------------


def _dense(w: object, dtype: np.dtype) -> np.ndarray:
    """A weight (scipy sparse, ndarray or scalar) as a dense array of ``dtype``."""
    if scipy.sparse.issparse(w):
        w = w.toarray()
    return np.asarray(w, dtype=dtype)


def _per_unit(value: object, n: int, dtype: np.dtype) -> np.ndarray:
    """A scalar or (n,) parameter as an (n,) array."""
    return np.broadcast_to(_dense(value, dtype).reshape(-1), (n,))


@dataclass
class ReservoirWeights:
    """One reservoir's parameters, per controller (stacked) or for one batch of groups.

    Attributes
    ----------
    recurrent : list of CSR, CSR or ndarray
        Sparse layout: ``W`` per controller (stacked form, CSR) or block-diagonal over the
        batch's groups (a :class:`~tmaze.models.sparse.CsrOperator`).  Dense layout: ``[W.T; Win.T]``, shape (G, N + F_in, N).
    inputs : list of CSR, CSR or None
        Sparse layout: ``Win`` likewise; dense layout: None (inside ``recurrent``).
    bias : ndarray
        Shaped to broadcast over the layout's state array.
    leak, keep : ndarray or None
        ``lr`` and ``1 - lr`` shaped like ``bias``; None when ``lr == 1`` everywhere, where
        reservoirpy's ``0 * x + 1 * f`` equals ``f``.
    """

    recurrent: Any
    inputs: Any
    bias: np.ndarray
    leak: np.ndarray | None
    keep: np.ndarray | None


@dataclass
class ReadoutWeights:
    """A readout's ``Wout`` (G, F, out) and ``bias`` (G, 1, out), one entry per group."""

    Wout: np.ndarray
    bias: np.ndarray


Weights = dict[int, ReservoirWeights | ReadoutWeights]
"""Per-op weights of one batch of groups, keyed by :attr:`Op.index`."""


@dataclass
class BatchState:
    """What a batch of robots carries from one step to the next (all zero at x(0) = 0).

    Attributes
    ----------
    nodes : dict of int to ndarray
        Each reservoir's state by op index, in the layout's (G, ., .) form.
    rings : dict of (int, int) to ndarray
        Delay lines by (source op index, delay d), shape (d, *source's layout form); slot
        ``k`` holds the source's output of ``k + 1`` steps ago (a shift register, like
        reservoirpy's rolled feedback buffers), so a ring is per-robot state that moves
        with the robot's rows and needs no shared step counter.
    """

    nodes: dict[int, np.ndarray]
    rings: dict[tuple[int, int], np.ndarray]


def _block_diag(mats: Sequence[scipy.sparse.csr_array]) -> scipy.sparse.csr_array:
    """Block-diagonal CSR of ``mats`` keeping each row's entries in their stored order
    (``scipy.sparse.block_diag`` goes through COO and may reorder them)."""
    if len(mats) == 1:
        return mats[0]
    cols = np.cumsum([0] + [m.shape[1] for m in mats])
    nnz = np.cumsum([0] + [m.nnz for m in mats])
    indptr = np.concatenate(
        [mats[0].indptr[:1]] + [m.indptr[1:] + o for m, o in zip(mats, nnz[:-1], strict=True)]
    )
    indices = np.concatenate([m.indices + c for m, c in zip(mats, cols[:-1], strict=True)])
    data = np.concatenate([m.data for m in mats])
    shape = (sum(m.shape[0] for m in mats), int(cols[-1]))
    if max(shape[1], int(nnz[-1])) < 2**31:  # 32-bit indices: less to read per entry
        indices, indptr = indices.astype(np.int32), indptr.astype(np.int32)
    return scipy.sparse.csr_array((data, indices, indptr), shape=shape)


def _activate(activation: Callable[..., Any], pre: np.ndarray) -> np.ndarray:
    if activation is act.tanh:
        return np.tanh(pre, out=pre)
    if activation is act.identity:
        return pre
    return np.asarray(activation(pre), dtype=pre.dtype)


class Layout:
    """How a batch is laid out in memory and how reservoirs and readouts are applied to it.

    Every per-op array is ``(G, ., .)`` with the controller groups first; subclasses fix
    where the robots and the features go.  :meth:`Engine.forward` is written against this
    interface only.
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

    def stack_reservoir(self, nodes: Sequence[Reservoir], dtype: np.dtype) -> ReservoirWeights:
        raise NotImplementedError

    def select_reservoir(self, w: ReservoirWeights, groups: np.ndarray) -> ReservoirWeights:
        raise NotImplementedError

    def reservoir(
        self, op: Op, w: ReservoirWeights, prev: np.ndarray, inputs: list[np.ndarray]
    ) -> np.ndarray:
        """x(t + 1) from x(t) = ``prev`` and the op's input pieces (layout form)."""
        raise NotImplementedError

    def readout(self, w: ReadoutWeights, features: np.ndarray) -> np.ndarray:
        """``features @ Wout + bias`` from (G, R, F) C-ordered features, in layout form."""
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

    def stack_reservoir(self, nodes: Sequence[Reservoir], dtype: np.dtype) -> ReservoirWeights:
        n = int(nodes[0].output_dim)
        lr = np.stack([_per_unit(r.lr, n, dtype) for r in nodes])[:, :, None]
        leaky = not np.all(lr == 1)
        return ReservoirWeights(
            recurrent=[scipy.sparse.csr_array(r.W, dtype=dtype) for r in nodes],
            inputs=[scipy.sparse.csr_array(r.Win, dtype=dtype) for r in nodes],
            bias=np.stack([_per_unit(r.bias, n, dtype) for r in nodes])[:, :, None],
            leak=lr if leaky else None,
            keep=(1 - lr) if leaky else None,
        )

    def select_reservoir(self, w: ReservoirWeights, groups: np.ndarray) -> ReservoirWeights:
        def rows(v: np.ndarray | None) -> np.ndarray | None:  # (G, N, 1) -> (G * N, 1)
            return None if v is None else v[groups].reshape(-1, 1)

        return ReservoirWeights(
            recurrent=CsrOperator(_block_diag([w.recurrent[g] for g in groups])),
            inputs=CsrOperator(_block_diag([w.inputs[g] for g in groups])),
            bias=rows(w.bias),
            leak=rows(w.leak),
            keep=rows(w.keep),
        )

    def reservoir(
        self, op: Op, w: ReservoirWeights, prev: np.ndarray, inputs: list[np.ndarray]
    ) -> np.ndarray:
        n_groups, n, n_rows = prev.shape
        u = inputs[0] if len(inputs) == 1 else np.concatenate(inputs, axis=1)
        x = prev.reshape(n_groups * n, n_rows)
        # reservoirpy's W @ x + Win @ u + bias, summed in its order, in one pass
        pre = sum_of_products(
            [(w.recurrent, x), (w.inputs, np.ascontiguousarray(u.reshape(-1, n_rows)))], w.bias
        )
        pre = _activate(op.activation, pre)
        if w.leak is not None:
            # reservoirpy: (1 - lr) * x + lr * f; same products, same (commutative) sum
            pre *= w.leak
            pre += w.keep * x
        return pre.reshape(n_groups, n, n_rows)

    def readout(self, w: ReadoutWeights, features: np.ndarray) -> np.ndarray:
        # a stacked vector-matrix product: per robot the same BLAS call as reservoirpy's
        # x @ Wout on a contiguous x (a strided x would be summed in another order)
        y = np.matmul(features[:, :, None, :], w.Wout[:, None])[:, :, 0]
        y += w.bias
        return y.transpose(0, 2, 1)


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

    def stack_reservoir(self, nodes: Sequence[Reservoir], dtype: np.dtype) -> ReservoirWeights:
        n = int(nodes[0].output_dim)
        lr = np.stack([_per_unit(r.lr, n, dtype) for r in nodes])[:, None, :]
        leaky = not np.all(lr == 1)
        return ReservoirWeights(
            recurrent=np.stack(
                [np.concatenate([_dense(r.W, dtype).T, _dense(r.Win, dtype).T]) for r in nodes]
            ),
            inputs=None,
            bias=np.stack([_per_unit(r.bias, n, dtype) for r in nodes])[:, None, :],
            leak=lr if leaky else None,
            keep=(1 - lr) if leaky else None,
        )

    def select_reservoir(self, w: ReservoirWeights, groups: np.ndarray) -> ReservoirWeights:
        def take(v: np.ndarray | None) -> np.ndarray | None:
            return None if v is None else v[groups]

        return ReservoirWeights(take(w.recurrent), None, take(w.bias), take(w.leak), take(w.keep))

    def reservoir(
        self, op: Op, w: ReservoirWeights, prev: np.ndarray, inputs: list[np.ndarray]
    ) -> np.ndarray:
        pre = np.matmul(np.concatenate([prev, *inputs], axis=2), w.recurrent)
        pre += w.bias
        pre = _activate(op.activation, pre)
        if w.leak is not None:
            pre *= w.leak
            pre += w.keep * prev
        return pre

    def readout(self, w: ReadoutWeights, features: np.ndarray) -> np.ndarray:
        y = np.matmul(features, w.Wout)
        y += w.bias
        return y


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
        A node or graph outside :data:`NODE_CONTRACTS`.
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
                raise UnsupportedGraph(name, "*", f"graph differs from model {self.names[0]}'s")
        self.ops = ops
        self.out_op = next(o for o in ops if o.index == self.out_index)
        self.n_models = len(models)
        self.in_dim = next(p.width for o in ops for p in o.inputs if p.source == MODEL_INPUT)
        self.rings = sorted({(p.source, p.delay) for o in ops for p in o.inputs if p.delay > 0})
        self._dims = {o.index: o.dim for o in ops}
        reservoirs = [m.nodes[o.index] for o in ops if o.kind == "reservoir" for m in models]
        self._sparse_weights = all(
            scipy.sparse.issparse(r.W) and scipy.sparse.issparse(r.Win) for r in reservoirs
        )
        if layout == "auto":
            sparse = bool(reservoirs) and self._sparse_weights
            sparse = sparse and all(r.activation is not act.softmax for r in reservoirs)
            layout = "sparse" if sparse else "dense"
        if layout == "sparse" and any(r.activation is act.softmax for r in reservoirs):
            raise UnsupportedGraph(self.names[0], "*", "softmax needs the dense layout")
        self.layout: Layout = SparseColumns() if layout == "sparse" else DenseRows()
        self._stacked: Weights = {}
        for op in ops:
            nodes = [m.nodes[op.index] for m in models]
            if op.kind == "reservoir":
                self._stacked[op.index] = self.layout.stack_reservoir(nodes, self.dtype)
            elif op.kind == "readout" and (with_readout or op.index != self.out_index):
                self._stacked[op.index] = ReadoutWeights(
                    Wout=np.stack([_dense(r.Wout, self.dtype) for r in nodes]),
                    bias=np.stack([_per_unit(r.bias, op.dim, self.dtype) for r in nodes])[
                        :, None, :
                    ],
                )
        self._selections: OrderedDict[tuple[int, ...], Weights] = OrderedDict()

    @property
    def exact(self) -> bool:
        """Whether outputs equal reservoirpy's ``Model.step`` bit for bit: the sparse layout
        on sparse weights (reservoirpy's dense ``W @ x`` is a BLAS call), in float64."""
        return self.layout.name == "sparse" and self._sparse_weights and self.dtype == np.float64

    def weights(self, groups: np.ndarray) -> Weights:
        """Per-op weights for a batch of the controllers ``groups`` (sorted, unique)."""
        key = tuple(int(g) for g in groups)
        if key in self._selections:
            self._selections.move_to_end(key)
            return self._selections[key]
        groups = np.asarray(key, dtype=np.intp)
        out: Weights = {}
        for index, w in self._stacked.items():
            if isinstance(w, ReservoirWeights):
                out[index] = self.layout.select_reservoir(w, groups)
            else:
                out[index] = ReadoutWeights(w.Wout[groups], w.bias[groups])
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
                o.index: zeros(n_groups, o.dim, n_rows, self.dtype)
                for o in self.ops
                if o.kind == "reservoir"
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
            if op.kind == "input":
                outs[op.index] = inputs[0]
            elif op.kind == "reservoir":
                new = layout.reservoir(op, weights[op.index], state.nodes[op.index], inputs)
                state.nodes[op.index] = outs[op.index] = new
            elif features_only and op.index == self.out_index:
                result = layout.features(inputs, features_out)
            else:
                outs[op.index] = layout.readout(weights[op.index], layout.features(inputs))
        # the one place the delay lines move: each shifts by one and takes this step's value
        for (src, d), ring in state.rings.items():
            if d > 1:
                ring[1:] = ring[:-1]
            ring[0] = outs[src]
        return result if features_only else layout.to_rows(outs[self.out_index])

    # --- the contract check -------------------------------------------------------------------

    def verify(self, models: Sequence[Model]) -> None:
        """Step every model through reservoirpy's ``Model.step`` and through the engine on a
        short probe sequence from x = 0 and compare (bit for bit when :attr:`exact`).

        The models' states and feedback buffers are restored afterwards.

        Raises
        ------
        UnsupportedGraph
            If any output differs by more than the layout's rounding.
        """
        n_steps = 2 + max((d for _, d in self.rings), default=0)
        probe = generator(0, "batched", "probe").random((n_steps, self.in_dim))
        expected = np.stack([_reservoirpy_outputs(m, probe) for m in models], axis=1)
        state = self.zeros(self.n_models, 1)
        weights = self.weights(np.arange(self.n_models))
        got = np.stack(
            [
                self.forward(weights, state, np.broadcast_to(u, (self.n_models, 1, u.size)))[:, 0]
                for u in probe
            ]
        ).astype(np.float64)
        if self.exact:
            agree = np.array_equal(got, expected, equal_nan=True)
            err = 0.0 if agree else float(np.nanmax(np.abs(got - expected)))
        else:
            tol = (1e-9 if self.dtype == np.float64 else 1e-3) * (1 + np.nanmax(np.abs(expected)))
            same_nan = np.array_equal(np.isnan(got), np.isnan(expected))
            err = float(np.nanmax(np.abs(got - expected))) if same_nan else np.inf
            agree = err <= tol
        if not agree:
            raise UnsupportedGraph(
                self.names[0], "*", f"engine differs from Model.step by {err:.3g} on a probe"
            )


def _reservoirpy_outputs(model: Model, u: np.ndarray) -> np.ndarray:
    """``model.step`` on each row of ``u`` from a reset, leaving the model as it was."""
    states = {node: node.state for node in model.nodes}
    buffers = model.feedback_buffers
    try:
        model.reset()
        return np.stack([np.asarray(model.step(u_t), dtype=np.float64) for u_t in u])
    finally:
        for node, s in states.items():
            node.state = s
        model.feedback_buffers = buffers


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
        A node outside :data:`NODE_CONTRACTS`, or the engine disagreeing with
        ``Model.step`` on the probe.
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
            c.model.initialize(x[0], np.zeros((t_len, len(c.output_scale))))
    engine = Engine([c.model for c in group], [str(c.name) for c in group], dtype, False, layout)
    weights = engine.weights(np.arange(len(group)))
    state = engine.zeros(len(group), n)
    x_all = x_all.astype(engine.dtype)
    feats = np.empty((len(group), n, t_len - start, engine.out_op.input_dim), engine.dtype)
    for t in range(t_len):
        out = feats[:, :, t - start] if t >= start else None
        engine.forward(weights, state, x_all[:, :, t], features_only=True, features_out=out)
    return feats[0] if single else feats
