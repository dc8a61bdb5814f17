"""The batched engine's sparse product: ``A @ X`` for a CSR ``A`` and a block of robot columns,
summed in scipy's order.

reservoirpy steps a reservoir with ``W @ x`` (scipy's ``csr_matvec``): each output is the sum
of its row's products in stored order, from 0, without fused multiply-adds.  The batched
engine's columns are robots, and scipy's ``csr_matvecs`` keeps that order for every column,
so float64 states equal reservoirpy's bit for bit -- but it computes one column at a time.
The compiled kernel :mod:`tmaze.models._csr` (``_csr.c``) adds the same products in the same
order with the robots side by side in SIMD lanes (AVX-512 or AVX2, chosen at import), about
twice scipy's speed on a 500-unit reservoir; :func:`kernel_isa` says which one runs.  Where
the extension was not built (it is optional: ``pip install`` skips it without a C compiler),
or for a block too narrow to gain from lanes, :class:`CsrOperator` falls back to scipy.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

try:
    from tmaze.models import _csr
except ImportError:  # built without a C compiler: scipy's kernel, same sums
    _csr = None

#: Blocks narrower than this many robots go through scipy (a lane-parallel row of 1-3
#: robots costs the kernel more than scipy's scalar loop).
MIN_KERNEL_COLUMNS = 8

_KERNEL_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))

#: dtypes a CSR/CSC index array (``indices``, ``indptr``) may have.
INDEX_DTYPES = (np.dtype(np.int32), np.dtype(np.int64))


def compressed_problem(
    indptr: np.ndarray,
    indices: np.ndarray,
    n_data: int,
    shape: tuple[int, int],
    layout: str = "csr",
) -> str | None:
    """What is wrong with a compressed sparse matrix's index arrays, or None (scipy's full
    ``check_format``, without its sorting or its exceptions).

    Parameters
    ----------
    indptr, indices : ndarray
        1-D arrays of :data:`INDEX_DTYPES`.
    n_data : int
        Number of stored values (``len(data)``).
    shape : (int, int)
        (n_rows, n_cols), both >= 0.
    layout : {"csr", "csc"}
        ``indptr`` runs over rows (csr) or columns (csc).

    Returns
    -------
    str or None
        One phrase naming the array and the rule it breaks: ``indptr`` has one value per row
        (column) plus one, starts at 0, never decreases and ends at ``len(indices)``, which is
        ``n_data``; every index lies in [0, n_cols) ([0, n_rows) for csc).
    """
    major, minor = ("row", "column") if layout == "csr" else ("column", "row")
    n_major, n_minor = (shape[0], shape[1]) if layout == "csr" else (shape[1], shape[0])
    for name, a in (("indptr", indptr), ("indices", indices)):
        if a.ndim != 1 or a.dtype not in INDEX_DTYPES:
            return f"{name} is a {a.ndim}-D {a.dtype} array; index arrays are 1-D int32 or int64"
    if indptr.size != n_major + 1:
        return f"indptr has {indptr.size} values; a {shape} {layout} matrix needs {n_major + 1}"
    if indptr[0] != 0:
        return f"indptr[0] is {int(indptr[0])}; it must be 0"
    if indptr[-1] != indices.size:
        return f"indptr[-1] is {int(indptr[-1])}; it must be the number of entries, {indices.size}"
    steps = np.diff(indptr)
    if np.any(steps < 0):
        at = int(np.argmax(steps < 0))
        return (
            f"indptr decreases at {major} {at} ({int(indptr[at])} -> {int(indptr[at + 1])}); "
            "it never decreases"
        )
    if n_data != indices.size:
        return f"data has {n_data} values; indices has {indices.size} (one per entry)"
    if indices.size:
        bad = (indices < 0) | (indices >= n_minor)
        if np.any(bad):
            at = int(np.argmax(bad))
            return f"{minor} index {int(indices[at])} at entry {at} is outside [0, {n_minor})"
    return None


def kernel_isa() -> str:
    """The instruction set of the compiled kernel on this CPU (``"avx512f"``, ``"avx2"`` or
    ``"generic"``), or ``"scipy"`` where the extension is not built."""
    return "scipy" if _csr is None else str(_csr.isa())


class CsrOperator:
    """A CSR matrix prepared once for many products with (n_cols, n_vecs) blocks.

    Parameters
    ----------
    matrix : scipy sparse matrix or array
        Converted to CSR with its entries in their stored order (no sorting, no summing of
        duplicates: that would change reservoirpy's sums).

    Raises
    ------
    ValueError
        Malformed index arrays (:func:`compressed_problem`): an index out of range, an
        ``indptr`` that falls, does not start at 0 or does not end at nnz.

    Notes
    -----
    The index arrays are checked once here, with or without the compiled kernel (scipy's
    own product does not check them), and the matrix kept as a private read-only copy. The
    kernel gets them through :func:`tmaze.models._csr.prepare`, which checks them again and
    keeps its own copy, so no product ever indexes out of bounds, whoever built the operator.
    """

    def __init__(self, matrix: scipy.sparse.sparray | scipy.sparse.spmatrix) -> None:
        csr = scipy.sparse.csr_array(matrix, copy=True)
        shape = (int(csr.shape[0]), int(csr.shape[1]))
        problem = compressed_problem(csr.indptr, csr.indices, csr.data.size, shape)
        if problem is not None:
            raise ValueError(f"CsrOperator: malformed CSR index arrays ({problem})")
        for a in (csr.indptr, csr.indices, csr.data):
            a.flags.writeable = False
        self.matrix = csr
        self.shape: tuple[int, int] = shape
        self.dtype = csr.dtype
        fits = max(self.shape[1], csr.nnz) < 2**31 and self.dtype in _KERNEL_DTYPES
        self._kernel: tuple[object, np.ndarray] | None = None
        if _csr is not None and fits and self.shape[0] > 0 and self.shape[1] > 0:
            indptr = np.ascontiguousarray(csr.indptr, dtype=np.int32)
            indices = np.ascontiguousarray(csr.indices, dtype=np.int32)
            data = np.ascontiguousarray(csr.data, dtype=self.dtype)
            self._kernel = (_csr.prepare(indptr, indices, self.shape[1]), data)

    def _kernel_term(self, x: np.ndarray) -> tuple | None:
        """The kernel's ``(matrix, data, x)`` for ``self @ x``, or None if the kernel cannot
        take ``x``."""
        if (
            self._kernel is None
            or x.ndim != 2
            or x.shape[0] != self.shape[1]
            or x.shape[1] < MIN_KERNEL_COLUMNS
            or x.dtype != self.dtype
            or not x.flags.c_contiguous
        ):
            return None
        return (*self._kernel, x)

    def matmul(self, x: np.ndarray) -> np.ndarray:
        """``matrix @ x`` for ``x`` of shape (n_cols, n_vecs), each column summed exactly as
        scipy sums ``matrix @ x[:, k]``.

        Returns
        -------
        ndarray, shape (n_rows, n_vecs), a new C-ordered array of ``x``'s dtype
        """
        return sum_of_products([(self, x)])


def sum_of_products(
    terms: list[tuple[CsrOperator, np.ndarray]], bias: np.ndarray | None = None
) -> np.ndarray:
    """``A_0 @ x_0 + A_1 @ x_1 + ... + bias`` summed as numpy and scipy sum
    ``y = A_0 @ x_0; y += A_1 @ x_1; ...; y += bias`` (a reservoir's ``W @ x + Win @ u + b``),
    in one pass of the kernel where it can take every term.

    Parameters
    ----------
    terms : list of (CsrOperator, ndarray)
        1 to 4 products; every ``A_q`` has the same rows, every ``x_q`` shape
        (A_q's columns, n_vecs).
    bias : ndarray, optional
        One value per row, shape (n_rows,) or (n_rows, 1).

    Returns
    -------
    ndarray, shape (n_rows, n_vecs), a new C-ordered array
    """
    first, x0 = terms[0]
    kernel_terms = [a._kernel_term(x) for a, x in terms]
    row_bias = None if bias is None else np.ascontiguousarray(bias, dtype=first.dtype).reshape(-1)
    if all(t is not None for t in kernel_terms) and len(terms) <= 4:
        out = np.empty((first.shape[0], x0.shape[1]), first.dtype)
        _csr.product(out, row_bias, kernel_terms)
        return out
    out = first.matrix @ x0
    for a, x in terms[1:]:
        out += a.matrix @ x
    if row_bias is not None:
        out += row_bias[:, None]
    return out
