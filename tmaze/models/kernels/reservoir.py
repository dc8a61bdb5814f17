"""The batched kernel of reservoirpy's ``Reservoir``: ``x(t+1) = (1 - lr) x + lr f(W x + Win u +
bias)``, on both memory layouts.

It also runs every ``Reservoir`` subclass that keeps reservoirpy's ``_step`` -- one that changes
only the elementwise terms (``lr``, ``bias``, ``activation``) -- with no code of its own.  Its
parts (:meth:`ReservoirKernel.preactivation`, :func:`activate`) serve reservoir-like kernels
that change the leak, e.g. :mod:`tmaze.models.nodes.adaptive`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
from reservoirpy import activationsfunc as act
from reservoirpy.node import Node
from reservoirpy.nodes import Reservoir

from tmaze.models.kernels.base import Kernel, dense, per_unit, register, size
from tmaze.models.sparse import CsrOperator, sum_of_products


@dataclass
class ReservoirWeights:
    """One reservoir's parameters, per controller (stacked) or for one batch of groups.

    Attributes
    ----------
    recurrent : list of CSR, CSR or ndarray
        Sparse layout: ``W`` per controller (stacked form, CSR) or block-diagonal over the
        batch's groups (a :class:`~tmaze.models.sparse.CsrOperator`).  Dense layout:
        ``[W.T; Win.T]``, shape (G, N + F_in, N).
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


def block_diag(mats: Sequence[scipy.sparse.csr_array]) -> scipy.sparse.csr_array:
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


def activate(activation: Callable[..., Any], pre: np.ndarray) -> np.ndarray:
    """``activation(pre)``, in place where it is a known ufunc."""
    if activation is act.tanh:
        return np.tanh(pre, out=pre)
    if activation is act.identity:
        return pre
    return np.asarray(activation(pre), dtype=pre.dtype)


@register(Reservoir)
class ReservoirKernel(Kernel):
    """``Reservoir._step``: scipy-sparse or dense ``W``/``Win``, scalar or per-unit ``lr`` and
    ``bias``, an elementwise activation (reservoirpy's, or a subclass's own: the probe checks
    it acts elementwise; ``softmax`` normalises the units axis and needs the dense layout).

    Bit-identical to ``Model.step`` in float64 on the sparse layout (each row summed in
    scipy's order), to rounding (~1e-12) on the dense one.
    """

    kind = "reservoir"
    step = Reservoir._step
    reads = ("W", "Win", "bias", "lr", "activation")

    def check(self, node: Node, with_readout: bool) -> str | None:
        n_in, n_out = node.input_dim, node.output_dim
        for attr, shape in (("W", (n_out, n_out)), ("Win", (n_out, n_in))):
            w = getattr(node, attr)
            ok = scipy.sparse.issparse(w) or isinstance(w, np.ndarray)
            if not ok or tuple(w.shape) != shape:
                return f"{attr} is not a {shape} matrix"
        for attr in (*self.leak_attributes, "bias"):
            if callable(getattr(node, attr)) or size(getattr(node, attr)) not in (1, n_out):
                return f"{attr} is not a scalar or (units,)"
        if not callable(node.activation):
            return "its activation is not callable"
        return None

    #: Attributes checked as a scalar or (units,) parameter besides ``bias``.
    leak_attributes: tuple[str, ...] = ("lr",)

    def activation(self, node: Node) -> Callable[..., Any] | None:
        return node.activation

    def stack(self, layout: Any, nodes: Sequence[Node], dtype: np.dtype) -> ReservoirWeights:
        n = int(nodes[0].output_dim)
        sparse = layout.name == "sparse"

        def stacked(attr: str) -> np.ndarray:
            v = np.stack([per_unit(getattr(r, attr), n, dtype) for r in nodes])
            return v[:, :, None] if sparse else v[:, None, :]

        lr = stacked("lr")
        leaky = not np.all(lr == 1)
        if sparse:
            recurrent = [scipy.sparse.csr_array(r.W, dtype=dtype) for r in nodes]
            inputs = [scipy.sparse.csr_array(r.Win, dtype=dtype) for r in nodes]
        else:
            recurrent = np.stack(
                [np.concatenate([dense(r.W, dtype).T, dense(r.Win, dtype).T]) for r in nodes]
            )
            inputs = None
        return ReservoirWeights(
            recurrent=recurrent,
            inputs=inputs,
            bias=stacked("bias"),
            leak=lr if leaky else None,
            keep=(1 - lr) if leaky else None,
        )

    def select(self, layout: Any, w: ReservoirWeights, groups: np.ndarray) -> ReservoirWeights:
        if layout.name == "sparse":

            def rows(v: np.ndarray | None) -> np.ndarray | None:  # (G, N, 1) -> (G * N, 1)
                return None if v is None else v[groups].reshape(-1, 1)

            return ReservoirWeights(
                recurrent=CsrOperator(block_diag([w.recurrent[g] for g in groups])),
                inputs=CsrOperator(block_diag([w.inputs[g] for g in groups])),
                bias=rows(w.bias),
                leak=rows(w.leak),
                keep=rows(w.keep),
            )

        def take(v: np.ndarray | None) -> np.ndarray | None:
            return None if v is None else v[groups]

        return ReservoirWeights(take(w.recurrent), None, take(w.bias), take(w.leak), take(w.keep))

    def preactivation(
        self, layout: Any, w: ReservoirWeights, prev: np.ndarray, inputs: list[np.ndarray]
    ) -> np.ndarray:
        """``W @ x + Win @ u + bias`` per robot, summed in reservoirpy's order on the sparse
        layout; shaped (G * N, R) there, (G, R, N) on the dense one."""
        if layout.name == "sparse":
            n_groups, n, n_rows = prev.shape
            u = inputs[0] if len(inputs) == 1 else np.concatenate(inputs, axis=1)
            x = prev.reshape(n_groups * n, n_rows)
            # reservoirpy's W @ x + Win @ u + bias, summed in its order, in one pass
            return sum_of_products(
                [(w.recurrent, x), (w.inputs, np.ascontiguousarray(u.reshape(-1, n_rows)))],
                w.bias,
            )
        pre = np.matmul(np.concatenate([prev, *inputs], axis=2), w.recurrent)
        pre += w.bias
        return pre

    def forward(
        self,
        layout: Any,
        op: Any,
        w: ReservoirWeights,
        state: dict[str, np.ndarray],
        inputs: list[np.ndarray],
    ) -> dict[str, np.ndarray]:
        prev = state["out"]
        pre = activate(op.activation, self.preactivation(layout, w, prev, inputs))
        x = prev.reshape(pre.shape)
        if w.leak is not None:
            # reservoirpy: (1 - lr) * x + lr * f; same products, same (commutative) sum
            pre *= w.leak
            pre += w.keep * x
        return {"out": pre.reshape(prev.shape)}
