"""Vectorised execution of many controllers on many robots at once (the fast path, issue 5).

reservoirpy steps one network on one input vector per Python call; a closed-loop test of
10 controllers x 30 robots then costs ~300 tiny sparse mat-vecs per simulation step.  This
module reads the weights out of the *real* reservoirpy nodes once and runs the same
equations on a batch: robots are grouped by the controller that drives them and every
reservoir does one stacked ``np.matmul`` per step over all groups, ``(G, R, N) @ (G, N, N)``.

Supported nodes (exact types, since a subclass may override ``_step``): ``Input``,
``Output``, ``Reservoir`` (dense or scipy-sparse ``W``/``Win`` are densified; scalar or
per-unit ``lr`` and ``bias``; the activations of ``reservoirpy.activationsfunc``) and
``Ridge``; any graph of them, with delayed edges replayed like reservoirpy's feedback
buffers (a node reads its source's output of ``delay`` steps ago, zeros before that).
Anything else makes :func:`compile_batched` return ``None`` so callers use the reference
path (``Controller.step`` per robot).

The update is the same arithmetic as reservoirpy's ``Model._step`` (same input concatenation
order: model input, then undelayed parents, then delayed edges).  When every reservoir has
scipy-sparse ``W`` and ``Win`` (reservoirpy's default) the engine works in a (groups,
features, robots) layout: one block-diagonal CSR product per reservoir and step sums each
row's terms in reservoirpy's order, and the readout is the same per-robot ``x @ Wout`` BLAS
call, so float64 results equal the reference path bit for bit.  Otherwise (dense weights)
the update is one stacked GEMM per reservoir and results agree to rounding (~1e-12 over an
episode).  A dense matmul propagates a NaN/inf state
entry through zero weights where a sparse one does not; non-finite runs are failures either
way.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
from reservoirpy import Model
from reservoirpy import activationsfunc as act
from reservoirpy.node import Node, TrainableNode
from reservoirpy.nodes import Input, Output, Reservoir, Ridge

from tmaze.models.controller import Controller

logger = logging.getLogger(__name__)

#: Activations applied elementwise over the units axis (softmax normalises the last axis,
#: which is the units axis here too), so they broadcast over (groups, robots, units).
_ACTIVATIONS = (act.tanh, act.identity, act.relu, act.sigmoid, act.softplus, act.softmax)

_X = -1  # source id of the model input vector in a node's input blocks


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


def _dense(w: object, dtype: np.dtype) -> np.ndarray:
    """A weight (scipy sparse, ndarray or scalar) as a dense array of ``dtype``."""
    if scipy.sparse.issparse(w):
        w = w.toarray()
    return np.asarray(w, dtype=dtype)


@dataclass
class _Op:
    """One node of the compiled graph, in execution order.

    ``blocks`` lists the node's input pieces in reservoirpy's concatenation order as
    ``(source op index or _X, delay [steps], width)``.
    """

    index: int
    name: str
    kind: str  # input | reservoir | ridge
    dim: int
    blocks: list[tuple[int, int, int]]
    activation: object = None
    # stacked per-controller parameters, filled by _Engine; leading axis = controller
    params: dict[str, np.ndarray] = field(default_factory=dict)


def _node_label(node: Node, i: int) -> str:
    return node.name if node.name is not None else f"{type(node).__name__}#{i}"


def _structure(model: Model, model_name: str, with_readout: bool) -> tuple[list[_Op], int]:
    """Translate ``model``'s graph to ops; return (ops, index of the output op).

    Raises :class:`UnsupportedGraph` for anything that cannot be replayed exactly.
    """
    if not model.initialized:
        raise ValueError(f"model {model_name} is not initialised (fit or step it first)")
    if len(model.outputs) != 1:
        raise UnsupportedGraph(model_name, "*", f"{len(model.outputs)} outputs")
    index = {node: i for i, node in enumerate(model.nodes)}
    out_node = model.outputs[0]
    delayed = [(p, d, c) for p, d, c in model.edges if d > 0]
    ops: list[_Op] = []
    for node in model.execution_order:
        i = index[node]
        label = _node_label(node, i)
        if type(node) in (Input, Output):
            kind = "input"
        elif type(node) is Reservoir:
            kind = "reservoir"
            if node.activation not in _ACTIVATIONS:
                raise UnsupportedGraph(model_name, label, "custom activation")
        elif type(node) is Ridge:
            kind = "ridge"
        else:
            raise UnsupportedGraph(model_name, label, f"type {type(node).__name__}")
        blocks: list[tuple[int, int, int]] = []
        if node in model.inputs:
            blocks.append((_X, 0, int(node.input_dim)))
        blocks += [(index[p], 0, int(p.output_dim)) for p in model.parents[node]]
        blocks += [(index[p], d, int(p.output_dim)) for p, d, c in delayed if c is node]
        if sum(b[2] for b in blocks) != node.input_dim:
            raise UnsupportedGraph(model_name, label, "input size does not match its edges")
        if kind == "input" and len(blocks) != 1:
            raise UnsupportedGraph(model_name, label, "Input/Output with several sources")
        ops.append(
            _Op(i, label, kind, int(node.output_dim), blocks, getattr(node, "activation", None))
        )
    if not with_readout:
        # Training features: the readout's inputs.  Anything that reads a trainable node's
        # output is teacher-forced by reservoirpy's fit, which needs the targets.
        for p, _d, _c in model.edges:
            if isinstance(p, TrainableNode):
                raise UnsupportedGraph(
                    model_name, _node_label(p, index[p]), "feedback from a readout"
                )
    return ops, index[out_node]


def _signature(ops: list[_Op]) -> list[tuple]:
    return [(o.index, o.kind, o.dim, tuple(o.blocks), o.activation) for o in ops]


class _Engine:
    """Stacked weights and the batched update for a list of same-graph models."""

    def __init__(
        self, models: Sequence[Model], names: Sequence[str], dtype: type, with_readout: bool
    ) -> None:
        self.dtype = np.dtype(dtype)
        ops, self.out_index = _structure(models[0], names[0], with_readout)
        for model, name in zip(models[1:], names[1:], strict=True):
            other, _ = _structure(model, name, with_readout)
            if _signature(other) != _signature(ops):
                raise UnsupportedGraph(name, "*", f"graph differs from model {names[0]}'s")
        self.ops = ops
        self.n_models = len(models)
        self.in_dim = next(b[2] for o in ops for b in o.blocks if b[0] == _X)
        self.delays = sorted({(s, d) for o in ops for s, d, _ in o.blocks if d > 0})
        reservoirs = [[m.nodes[o.index] for m in models] for o in ops if o.kind == "reservoir"]
        # Sparse layout when every reservoir has scipy-sparse W and Win (reservoirpy's
        # default) and an elementwise activation: arrays are (groups, features, robots) and
        # each reservoir does one sparse product per step over all groups.
        self.sparse = bool(reservoirs) and all(
            scipy.sparse.issparse(r.W)
            and scipy.sparse.issparse(r.Win)
            and r.activation is not act.softmax
            for nodes in reservoirs
            for r in nodes
        )
        for op in ops:
            nodes = [m.nodes[op.index] for m in models]
            if op.kind == "reservoir":
                if self.sparse:
                    self._stack_sparse_reservoir(op, nodes)
                else:
                    self._stack_reservoir(op, nodes)
            elif op.kind == "ridge" and (with_readout or op.index != self.out_index):
                self._stack_ridge(op, nodes, names)

    def _split(self, op: _Op, w: np.ndarray) -> list[np.ndarray]:
        """Split a stacked (C, F_in, out) matrix into per-block (C, width, out) pieces."""
        edges = np.cumsum([0] + [b[2] for b in op.blocks])
        return [np.ascontiguousarray(w[:, a:b]) for a, b in itertools.pairwise(edges)]

    def _stack_reservoir(self, op: _Op, nodes: list[Reservoir]) -> None:
        dt, n = self.dtype, op.dim
        # One GEMM per step: [x, u_1, .., u_k] @ [W.T; Win.T] (transposed because robots are
        # rows), so the recurrent and input terms are accumulated in the same BLAS call.
        op.params["M"] = np.stack(
            [np.concatenate([_dense(r.W, dt).T, _dense(r.Win, dt).T], axis=0) for r in nodes]
        )
        op.params["bias"] = np.stack(
            [np.broadcast_to(_dense(r.bias, dt).reshape(-1), (n,)) for r in nodes]
        )[:, None, :]
        lr = np.stack([np.broadcast_to(_dense(r.lr, dt).reshape(-1), (n,)) for r in nodes])
        # lr == 1 gives (1-1)*x + 1*f == f exactly for finite x; skip the leak then.
        op.params["lr"] = None if np.all(lr == 1) else lr[:, None, :]
        op.params["oml"] = None if np.all(lr == 1) else (1 - lr)[:, None, :]

    def _stack_sparse_reservoir(self, op: _Op, nodes: list[Reservoir]) -> None:
        dt, n = self.dtype, op.dim
        # Kept as CSR, in the nodes' own entry order: a row's sum then runs over the same
        # terms in the same order as reservoirpy's ``W @ x`` (scipy's csr_matvec), so the
        # states equal the reference path's exactly.
        op.params["W"] = [scipy.sparse.csr_array(r.W, dtype=dt) for r in nodes]
        op.params["Win"] = [scipy.sparse.csr_array(r.Win, dtype=dt) for r in nodes]
        op.params["bias"] = np.stack(
            [np.broadcast_to(_dense(r.bias, dt).reshape(-1), (n,)) for r in nodes]
        )[:, :, None]
        lr = np.stack([np.broadcast_to(_dense(r.lr, dt).reshape(-1), (n,)) for r in nodes])
        op.params["lr"] = None if np.all(lr == 1) else lr[:, :, None]
        op.params["oml"] = None if np.all(lr == 1) else (1 - lr)[:, :, None]

    def _stack_ridge(self, op: _Op, nodes: list[Ridge], names: Sequence[str]) -> None:
        dt = self.dtype
        for r, name in zip(nodes, names, strict=True):
            if r.Wout is None or r.bias is None or callable(r.Wout) or callable(r.bias):
                raise ValueError(f"model {name}: readout {op.name} is not trained (no Wout)")
        wout = np.stack([_dense(r.Wout, dt).reshape(-1, op.dim) for r in nodes])
        bias = np.stack([np.broadcast_to(_dense(r.bias, dt).reshape(-1), (op.dim,)) for r in nodes])
        if self.sparse:
            # whole (F, out) matrices, applied to each robot's concatenated features by a
            # stacked vector-matrix matmul: the same BLAS call as reservoirpy's x @ Wout
            op.params["Wout"] = np.ascontiguousarray(wout)[:, None]  # (C, 1, F, out)
            op.params["bias"] = bias[:, None, :]
        else:
            op.params["Wout"] = self._split(op, wout)
            op.params["bias"] = bias[:, None, :]

    # --- batched state -------------------------------------------------------------------

    def select(self, groups: np.ndarray) -> dict[int, dict[str, object]]:
        """Per-op parameters restricted to the controllers in ``groups`` (sorted, unique)."""
        n_models = self.n_models
        whole = len(groups) == n_models and np.array_equal(groups, np.arange(n_models))

        def take(v: object) -> object:
            if v is None or whole:
                return v
            if isinstance(v, list):
                return [take(p) for p in v]
            return v[groups]

        def pick(v: object) -> object:
            return [v[g] for g in groups] if isinstance(v, list) else take(v)

        params = {}
        for o in self.ops:
            if o.kind == "reservoir" and self.sparse:
                p = {k: pick(v) for k, v in o.params.items()}
                p["W"], p["Win"] = _block_diag(p["W"]), _block_diag(p["Win"])
                for k in ("bias", "lr", "oml"):  # (G, N, 1) -> (G * N, 1), rows of the stack
                    p[k] = None if p[k] is None else p[k].reshape(-1, 1)
                params[o.index] = p
            else:
                params[o.index] = {k: take(v) for k, v in o.params.items()}
        return params

    def new_state(self, n_groups: int, n_rows: int) -> dict[object, np.ndarray]:
        """Zero reservoir workspaces (G, R, N + F_in) and delay rings (d, G, R, dim), x(0) = 0."""
        dims = {o.index: o.dim for o in self.ops}
        state: dict[object, np.ndarray] = {}
        if self.sparse:  # states (G * N, R); delay rings (d, G, dim, R)
            for o in self.ops:
                if o.kind == "reservoir":
                    state[o.index] = np.zeros((n_groups * o.dim, n_rows), self.dtype)
            for s, d in self.delays:
                state[(s, d)] = np.zeros((d, n_groups, dims[s], n_rows), self.dtype)
            return state
        for o in self.ops:
            if o.kind == "reservoir":
                # Preallocated so a step allocates nothing large: Z = [x(t), inputs], whose
                # first N columns hold the state; "pre" receives Z @ M.
                width = o.dim + sum(b[2] for b in o.blocks)
                state[o.index] = np.zeros((n_groups, n_rows, width), self.dtype)
                state[("pre", o.index)] = np.empty((n_groups, n_rows, o.dim), self.dtype)
        for s, d in self.delays:
            state[(s, d)] = np.zeros((d, n_groups, n_rows, dims[s]), self.dtype)
        return state

    def step(
        self,
        params: dict[int, dict[str, object]],
        state: dict[object, np.ndarray],
        t: int,
        x: np.ndarray,
        upto: int | None = None,
    ) -> dict[int, np.ndarray]:
        """One timestep for all groups; updates ``state`` in place, returns op outputs.

        ``x`` is (G, R, in_dim); ``t`` counts steps since reset (selects the ring slot).
        With ``upto`` set, stops before computing that op (used to collect readout features).
        Outputs are (G, R, dim) arrays, or (G, dim, R) ones in the sparse layout.
        """
        if self.sparse:
            return self._step_sparse(params, state, t, x, upto)
        outs: dict[int, np.ndarray] = {}

        def block(src: int, d: int) -> np.ndarray:
            if src == _X:
                return x
            if d == 0:
                return outs[src]
            return state[(src, d)][t % d]  # the source's output at step t - d

        for op in self.ops:
            if op.index == upto:
                break
            p = params[op.index]
            ins = [block(s, d) for s, d, _ in op.blocks]
            if op.kind == "input":
                outs[op.index] = ins[0]
            elif op.kind == "reservoir":
                z, pre, n = state[op.index], state[("pre", op.index)], op.dim
                col = n
                for u, (_s, _d, w) in zip(ins, op.blocks, strict=True):
                    z[..., col : col + w] = u
                    col += w
                np.matmul(z, p["M"], out=pre)
                pre += p["bias"]
                if op.activation is act.tanh:
                    np.tanh(pre, out=pre)
                elif op.activation is not act.identity:
                    pre[...] = op.activation(pre)
                prev = z[..., :n]
                if p["lr"] is not None:
                    # reservoirpy: (1 - lr) * x + lr * f; same products, same (commutative) sum
                    pre *= p["lr"]
                    pre += p["oml"] * prev
                prev[...] = pre  # x(t + 1), read by the next step's GEMM
                outs[op.index] = pre
            else:  # ridge
                y = p["bias"] + np.matmul(ins[0], p["Wout"][0])
                for u, w in zip(ins[1:], p["Wout"][1:], strict=True):
                    y += np.matmul(u, w)
                outs[op.index] = y
        if upto is None:
            for s, d in self.delays:
                state[(s, d)][t % d] = outs[s]  # read again at step t + d
        return outs

    def _step_sparse(
        self,
        params: dict[int, dict[str, object]],
        state: dict[object, np.ndarray],
        t: int,
        x: np.ndarray,
        upto: int | None,
    ) -> dict[int, np.ndarray]:
        """:meth:`step` in the (groups, features, robots) layout of sparse reservoirs.

        Per reservoir, reservoirpy's own ``f(W @ x + Win @ u + bias)`` then the leak, with
        ``W`` and ``Win`` block-diagonal over the groups, so each row sums the same terms in
        the same order as one robot's ``Reservoir._step``.
        """
        outs: dict[int, np.ndarray] = {}
        x = np.ascontiguousarray(x.transpose(0, 2, 1))  # (G, in_dim, R)
        n_groups, _, n_rows = x.shape

        def block(src: int, d: int) -> np.ndarray:
            if src == _X:
                return x
            if d == 0:
                return outs[src]
            return state[(src, d)][t % d]

        for op in self.ops:
            if op.index == upto:
                break
            p = params[op.index]
            ins = [block(s, d) for s, d, _ in op.blocks]
            if op.kind == "input":
                outs[op.index] = ins[0]
            elif op.kind == "reservoir":
                u = ins[0] if len(ins) == 1 else np.concatenate(ins, axis=1)  # reservoirpy order
                prev = state[op.index]  # (G * N, R)
                pre = p["W"] @ prev
                pre += p["Win"] @ u.reshape(-1, n_rows)
                pre += p["bias"]
                if op.activation is act.tanh:
                    np.tanh(pre, out=pre)
                elif op.activation is not act.identity:
                    pre = np.asarray(op.activation(pre), dtype=self.dtype)
                if p["lr"] is not None:
                    # reservoirpy: (1 - lr) * x + lr * f; same products, same (commutative) sum
                    pre *= p["lr"]
                    pre += p["oml"] * prev
                state[op.index] = pre
                outs[op.index] = pre.reshape(n_groups, op.dim, n_rows)
            else:  # ridge: reservoirpy's concatenate(inputs) @ Wout + bias, robot by robot
                # (G, R, F), C-ordered: BLAS sums a strided vector in another order
                feats = np.ascontiguousarray(
                    np.concatenate([u.transpose(0, 2, 1) for u in ins], axis=2)
                )
                y = np.matmul(feats[:, :, None, :], p["Wout"])[:, :, 0]
                y += p["bias"]
                outs[op.index] = y.transpose(0, 2, 1)  # (G, out, R)
        if upto is None:
            for s, d in self.delays:
                state[(s, d)][t % d] = outs[s]
        return outs

    def rows(self, v: np.ndarray) -> np.ndarray:
        """An op output as (G, R, dim), whatever the layout (a view when possible)."""
        return v.transpose(0, 2, 1) if self.sparse else v


def _block_diag(mats: Sequence[scipy.sparse.csr_array]) -> scipy.sparse.csr_array:
    """Block-diagonal CSR of ``mats`` keeping each row's entries in their stored order
    (``scipy.sparse.block_diag`` goes through COO and may reorder them)."""
    if len(mats) == 1:
        return mats[0]
    rows = [m.shape[0] for m in mats]
    cols = np.cumsum([0] + [m.shape[1] for m in mats])
    nnz = np.cumsum([0] + [m.nnz for m in mats])
    indptr = np.concatenate(
        [mats[0].indptr[:1]] + [m.indptr[1:] + o for m, o in zip(mats, nnz[:-1], strict=True)]
    )
    indices = np.concatenate([m.indices + c for m, c in zip(mats, cols[:-1], strict=True)])
    data = np.concatenate([m.data for m in mats])
    return scipy.sparse.csr_array((data, indices, indptr), shape=(sum(rows), int(cols[-1])))


class BatchedPolicy:
    """Many trained controllers stepping many robots at once.

    Build with :func:`compile_batched`.  Call :meth:`reset` with the controller index of
    every robot at the start of each batch of episodes, then :meth:`step` once per
    simulation step.
    """

    def __init__(self, engine: _Engine, output_scale: np.ndarray) -> None:
        self._engine = engine
        self._scale = output_scale  # (C, 2) [deg, d.u.]
        self._params: dict[int, dict[str, object]] | None = None
        self._state: dict[object, np.ndarray] = {}
        self._t = 0

    @property
    def n_inputs(self) -> int:
        """[1] sensor inputs per robot."""
        return self._engine.in_dim

    @property
    def dtype(self) -> np.dtype:
        """Floating type of the weights and states."""
        return self._engine.dtype

    def reset(self, assignment: np.ndarray) -> None:
        """Start new episodes with zero states: robot ``b`` is driven by ``assignment[b]``.

        Parameters
        ----------
        assignment : np.ndarray of int, shape (B,)
            Index into the ``controllers`` given to :func:`compile_batched`, per robot; any
            mix and order (robots are grouped internally, padded to the largest group).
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
        groups, gidx, counts = np.unique(a, return_inverse=True, return_counts=True)
        order = np.argsort(gidx, kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(a.size) - np.repeat(np.cumsum(counts) - counts, counts)
        n_rows = int(counts.max())
        self._flat = gidx * n_rows + rank  # robot b lives at [gidx[b], rank[b]]
        self._shape = (len(groups), n_rows)
        # contiguous equal-sized groups in robot order need no scatter/gather copies
        self._identity = len(groups) * n_rows == a.size and np.array_equal(
            self._flat, np.arange(a.size)
        )
        self._n = a.size
        self._params = self._engine.select(groups)
        self._state = self._engine.new_state(*self._shape)
        self._gscale = self._scale[gidx]  # (B, 2)
        self._t = 0

    def _scatter(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=self.dtype)
        if u.shape != (self._n, self.n_inputs):
            raise ValueError(f"u must have shape {(self._n, self.n_inputs)}, got {u.shape}")
        if self._identity:
            return u.reshape(*self._shape, -1)
        x = np.zeros((self._shape[0] * self._shape[1], u.shape[1]), self.dtype)
        x[self._flat] = u
        return x.reshape(*self._shape, -1)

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
        if self._params is None:
            raise RuntimeError("call reset(assignment) before step()")
        outs = self._engine.step(self._params, self._state, self._t, self._scatter(u))
        self._t += 1
        y = self._engine.rows(outs[self._engine.out_index])
        y = y.reshape(-1, y.shape[-1])
        if not self._identity:
            y = y[self._flat]
        return y.astype(np.float64) * self._gscale


def compile_batched(
    controllers: Sequence[Controller], dtype: type = np.float64
) -> BatchedPolicy | None:
    """Compile trained controllers of one graph into a :class:`BatchedPolicy`.

    Parameters
    ----------
    controllers : sequence of Controller
        Trained controllers (initialised models with a fitted readout), all built from the
        same model config; their index is what :meth:`BatchedPolicy.reset` assigns.
    dtype : numpy float type, default np.float64
        ``np.float32`` halves memory traffic; commands then agree with the float64
        reference to ~1e-4 [deg, d.u.] over an episode.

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
    if len(controllers) == 0:
        raise ValueError("compile_batched needs at least one controller")
    names = [str(c.name) for c in controllers]
    try:
        engine = _Engine([c.model for c in controllers], names, dtype, with_readout=True)
    except UnsupportedGraph as err:
        logger.warning("%s", err)
        return None
    scale = np.stack([np.asarray(c.output_scale, dtype=np.float64) for c in controllers])
    return BatchedPolicy(engine, scale)


def collect_states(
    controller: Controller, inputs: np.ndarray, dtype: type = np.float64
) -> np.ndarray:
    """The readout's input features of every episode, all episodes at once.

    Each episode starts from zero states (x(0) = 0), as reservoirpy's ``Model.fit`` does for
    every series of a freshly reset model.  The readout need not be trained; an uninitialised
    model is initialised from ``inputs`` (output size from ``controller.output_scale``).

    Parameters
    ----------
    controller : Controller
        Its model's graph must be vectorisable and must not feed a readout's output back.
    inputs : np.ndarray, shape (N, T, I)
        Sensor readings [1] of N episodes of T steps.
    dtype : numpy float type, default np.float64

    Returns
    -------
    np.ndarray, shape (N, T, F)
        What the readout receives at each step (reservoirpy's concatenation order: model
        input if the readout is a model input, then undelayed parents, then delayed edges),
        ``F`` = the readout's ``input_dim``.

    Raises
    ------
    UnsupportedGraph
        (a ``ValueError``) if the graph cannot be replayed by the batched engine.
    """
    inputs = np.asarray(inputs, dtype=np.float64)
    if inputs.ndim != 3:
        raise ValueError(f"inputs must have shape (N, T, I), got {inputs.shape}")
    model = controller.model
    if not model.initialized:
        model.initialize(inputs[0], np.zeros((inputs.shape[1], len(controller.output_scale))))
    engine = _Engine([model], [str(controller.name)], dtype, with_readout=False)
    out_op = next(o for o in engine.ops if o.index == engine.out_index)
    n, t_len, _ = inputs.shape
    params = engine.select(np.array([0]))
    state = engine.new_state(1, n)
    x_all = inputs.astype(engine.dtype)[None]  # (1, N, T, I): one group of N robots
    feats = np.empty((n, t_len, sum(b[2] for b in out_op.blocks)), engine.dtype)
    for t in range(t_len):
        outs = engine.step(
            params, state, t, np.ascontiguousarray(x_all[:, :, t]), upto=engine.out_index
        )
        col = 0
        for s, d, w in out_op.blocks:
            if s == _X:
                v = x_all[:, :, t]
            elif d == 0:
                v = engine.rows(outs[s])
            else:  # not yet overwritten: the ring is written below
                v = engine.rows(state[(s, d)][t % d])
            feats[:, t, col : col + w] = v[0]
            col += w
        for s, d in engine.delays:
            state[(s, d)][t % d] = outs[s]
    return feats
