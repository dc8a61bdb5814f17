"""The engine's sparse product (tmaze.models.sparse, the C kernel _csr.c) against scipy's:
the same bits for every column, every instruction-set path, float64 and float32."""

import os
import platform
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import scipy.sparse

from tmaze.models import sparse
from tmaze.models.sparse import CsrOperator, kernel_isa

COLUMNS = (1, 7, 8, 9, 16, 30, 31, 32, 33, 64, 65, 300)


def random_csr(rng: np.random.Generator, n_rows: int, n_cols: int, dtype) -> scipy.sparse.csr_array:
    """Rows of very different lengths (some empty), entries in shuffled (unsorted) order and
    a few duplicated columns: scipy sums such rows as stored, and so must the kernel."""
    indptr, indices = [0], []
    for _ in range(n_rows):
        k = int(rng.choice([0, 1, 2, rng.integers(3, max(4, 3 * n_cols // 4))]))
        cols = rng.integers(0, n_cols, k)
        indices.extend(cols.tolist())
        indptr.append(indptr[-1] + k)
    data = rng.standard_normal(len(indices)) * rng.choice([1e-3, 1.0, 1e3], len(indices))
    return scipy.sparse.csr_array(
        (data.astype(dtype), np.array(indices), np.array(indptr)), shape=(n_rows, n_cols)
    )


def bits(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint64 if a.dtype == np.float64 else np.uint32)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n_vecs", COLUMNS)
def test_kernel_sums_every_column_as_scipy_does(dtype, n_vecs):
    rng = np.random.default_rng(n_vecs)
    a = random_csr(rng, 97, 83, dtype)
    x = rng.standard_normal((83, n_vecs)).astype(dtype)
    x[rng.random(x.shape) < 0.05] = -0.0
    got = CsrOperator(a).matmul(x)
    assert got.dtype == dtype and got.shape == (97, n_vecs) and got.flags.c_contiguous
    np.testing.assert_array_equal(bits(got), bits(a @ x))
    # and each column as reservoirpy computes one robot: W @ x with a 1-D x (csr_matvec)
    for k in (0, n_vecs - 1):
        np.testing.assert_array_equal(bits(got[:, k].copy()), bits(a @ x[:, k].copy()))


def test_non_finite_values_propagate_as_in_scipy():
    rng = np.random.default_rng(1)
    a = random_csr(rng, 40, 40, np.float64)
    x = rng.standard_normal((40, 30))
    x[3, 4], x[7, 9], x[11, 29] = np.nan, np.inf, -np.inf
    np.testing.assert_array_equal(CsrOperator(a).matmul(x), a @ x)  # NaN == NaN here


def test_blocks_the_kernel_cannot_take_go_through_scipy():
    rng = np.random.default_rng(2)
    a = random_csr(rng, 20, 10, np.float64)
    op = CsrOperator(a)
    for x in (
        rng.standard_normal((10, 40))[:, ::2],  # not contiguous
        rng.standard_normal((10, 20)).astype(np.float32),  # other dtype
        rng.standard_normal(10),  # a vector
    ):
        np.testing.assert_array_equal(op.matmul(x), a @ x)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("n_vecs", [3, 30, 65])
def test_a_reservoirs_sum_of_products_adds_as_numpy_does(dtype, n_vecs):
    """W @ x + Win @ u + bias: numpy's ``y = W @ x; y += Win @ u; y += bias``, bit for bit,
    in the kernel's single pass (and through scipy for blocks it does not take)."""
    rng = np.random.default_rng(n_vecs)
    w, win = random_csr(rng, 70, 70, dtype), random_csr(rng, 70, 9, dtype)
    x = rng.standard_normal((70, n_vecs)).astype(dtype)
    u = rng.standard_normal((9, n_vecs)).astype(dtype)
    bias = rng.standard_normal((70, 1)).astype(dtype)
    expected = w @ x
    expected += win @ u
    expected += bias
    got = sparse.sum_of_products([(CsrOperator(w), x), (CsrOperator(win), u)], bias)
    np.testing.assert_array_equal(bits(got), bits(expected))
    no_bias = sparse.sum_of_products([(CsrOperator(w), x), (CsrOperator(win), u)])
    np.testing.assert_array_equal(bits(no_bias), bits(w @ x + win @ u))


def _term(a: scipy.sparse.csr_array, x: np.ndarray) -> tuple:
    matrix = sparse._csr.prepare(a.indptr.astype(np.int32), a.indices.astype(np.int32), a.shape[1])
    return (matrix, a.data, x)


@pytest.mark.skipif(sparse._csr is None, reason="extension not built")
def test_extension_refuses_inconsistent_buffers():
    rng = np.random.default_rng(3)
    a = random_csr(rng, 6, 5, np.float64)
    x, out = np.ones((5, 8)), np.empty((6, 8))
    product = sparse._csr.product
    product(out, None, [_term(a, x)])
    np.testing.assert_array_equal(out, a @ x)
    good = _term(a, x)
    with pytest.raises(TypeError, match="float64 or all float32"):
        product(out, None, [(*good[:2], x.astype(np.float32))])
    with pytest.raises(ValueError, match="n_rows"):
        product(np.empty((5, 8)), None, [good])
    with pytest.raises(ValueError, match="n_cols"):
        product(out, None, [(good[0], good[1], np.ones((4, 8)))])
    with pytest.raises(ValueError, match="inconsistent"):
        product(out, None, [(good[0], a.data[:-1], x)])
    with pytest.raises(ValueError, match="inconsistent"):  # terms of different row counts
        product(out, None, [good, _term(random_csr(rng, 7, 5, np.float64), x)])
    with pytest.raises(ValueError, match="one value per row"):
        product(out, np.ones(5), [good])
    with pytest.raises(TypeError, match="bias"):
        product(out, np.ones(6, np.float32), [good])
    with pytest.raises(ValueError, match="1 to 4"):
        product(out, None, [good] * 5)
    with pytest.raises(ValueError, match="n_cols"):  # terms of different robot counts
        product(out, None, [good, _term(a, np.ones((5, 9)))])
    with pytest.raises(TypeError, match="tuple"):
        product(out, None, [list(good)])
    with pytest.raises(TypeError, match=r"prepare\(\)"):  # raw index arrays are not a matrix
        product(out, None, [(a.indptr.astype(np.int32), a.data, x)])
    ro = np.empty((6, 8))
    ro.flags.writeable = False
    with pytest.raises(ValueError, match=r"writable|read-only"):
        product(ro, None, [good])
    # an out sharing memory with an input would be read after it was written: refused
    y = np.ones((6, 8))  # a square matrix's product written over its own x
    with pytest.raises(ValueError, match="out must share no memory"):
        product(y, None, [_term(random_csr(rng, 6, 6, np.float64), y)])
    buffer = np.ones(54)  # out its first 48 values, bias its last 6
    with pytest.raises(ValueError, match="out must share no memory"):
        product(buffer[:48].reshape(6, 8), buffer[42:48], [good])
    product(buffer[:48].reshape(6, 8), buffer[48:], [good])  # adjacent, not overlapping
    with pytest.raises(ValueError, match="out must share no memory"):
        product(out, None, [(good[0], out.reshape(-1)[: a.nnz], x)])


def _bad_index_arrays() -> list:
    eye = scipy.sparse.csr_array(np.eye(4))
    p, j = eye.indptr.astype(np.int32), eye.indices.astype(np.int32)

    def edited(a: np.ndarray, at: int, value: int) -> np.ndarray:
        a = a.copy()
        a[at] = value
        return a

    return [
        ((p, edited(j, 2, 4), 4), ValueError, r"column index 4 at entry 2 is outside \[0, 4\)"),
        ((p, edited(j, 2, 10**9), 4), ValueError, r"column index 1000000000 at entry 2"),
        ((p, edited(j, 0, -1), 4), ValueError, r"column index -1 at entry 0"),
        ((p, j, 2), ValueError, r"column index 2 at entry 2 is outside \[0, 2\)"),
        ((edited(p, 2, 4), j, 4), ValueError, r"indptr decreases at row 2 \(4 -> 3\)"),
        ((p + 1, j, 4), ValueError, r"run from 0"),
        ((edited(p, 4, 3), j, 4), ValueError, r"run from 0"),
        ((edited(p, 4, 2**30), j, 4), ValueError, r"run from 0"),
        ((p[:1], j[:0], 4), ValueError, r"n_rows \+ 1 >= 2"),
        ((p, j, 0), ValueError, r"n_cols must be in"),
        ((p, j, 2**31), ValueError, r"n_cols must be in"),
        ((p.astype(np.int64), j, 4), TypeError, r"int32"),
        ((p, j.astype(np.float32), 4), TypeError, r"int32"),
        ((p, j[::2], 4), ValueError, r"contiguous"),
    ]


@pytest.mark.skipif(sparse._csr is None, reason="extension not built")
@pytest.mark.parametrize(("args", "error", "match"), _bad_index_arrays())
def test_the_kernel_refuses_bad_index_arrays_on_its_own(args, error, match):
    """Defence in depth: whatever its caller checked, the extension never reads out of
    bounds -- a bad index array is an exception from prepare(), never a crash."""
    with pytest.raises(error, match=match):
        sparse._csr.prepare(*args)


@pytest.mark.skipif(sparse._csr is None, reason="extension not built")
def test_a_prepared_matrix_keeps_its_own_checked_copy():
    rng = np.random.default_rng(5)
    a = random_csr(rng, 30, 20, np.float64)
    indptr, indices = a.indptr.astype(np.int32), a.indices.astype(np.int32)
    matrix = sparse._csr.prepare(indptr, indices, 20)
    indices[:] = 10**6  # a later write to the caller's arrays never reaches the kernel
    indptr[:] = 0
    x = rng.standard_normal((20, 16))
    out = np.empty((30, 16))
    sparse._csr.product(out, None, [(matrix, a.data, x)])
    np.testing.assert_array_equal(bits(out), bits(a @ x))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda a: a.indices.__setitem__(2, 7), r"column index 7 at entry 2 is outside \[0, 4\)"),
        (lambda a: a.indices.__setitem__(0, -3), r"column index -3"),
        (lambda a: a.indptr.__setitem__(2, 4), r"indptr decreases at row 2 \(4 -> 3\)"),
    ],
)
def test_malformed_index_arrays_are_refused_once(edit, match):
    """With or without the extension: scipy's own product does not check the indices."""
    a = scipy.sparse.csr_array(np.eye(4))
    edit(a)
    with pytest.raises(ValueError, match=rf"^CsrOperator: malformed CSR index arrays \(.*{match}"):
        CsrOperator(a)


def test_an_operator_keeps_a_private_read_only_copy():
    rng = np.random.default_rng(6)
    a = random_csr(rng, 30, 20, np.float64)
    op = CsrOperator(a)
    narrow, wide = rng.standard_normal((20, 3)), rng.standard_normal((20, 16))
    expected = [a @ narrow, a @ wide]
    a.indices[:] = 10**6  # the caller's matrix changes after the check
    a.indptr[:] = 0
    for x, want in zip((narrow, wide), expected, strict=True):  # scipy's path, the kernel's
        np.testing.assert_array_equal(bits(op.matmul(x)), bits(want))
    assert not op.matrix.indices.flags.writeable and not op.matrix.data.flags.writeable


def test_the_extensions_are_built_where_a_compiler_is():
    """`pip install` builds both kernels on x86-64 Linux with gcc (CI's machine): a silent
    fallback to scipy and numpy would halve the engine's speed unnoticed."""
    from tmaze.sim import sensors

    if platform.system() != "Linux" or platform.machine() != "x86_64" or not shutil.which("gcc"):
        pytest.skip("no toolchain the build is known to work with")
    assert kernel_isa() in ("avx512f", "avx2", "generic")
    assert sensors._rays is not None


@pytest.mark.parametrize("isa", ["avx2", "generic"])
def test_every_instruction_set_path_gives_scipys_bits(isa):
    """The narrower kernels (what a laptop without AVX-512 runs) on this CPU, in a process
    that asked for them at import."""
    if sparse._csr is None:
        pytest.skip("extension not built")
    code = textwrap.dedent(
        f"""
        import numpy as np
        from tests.test_sparse import COLUMNS, bits, random_csr
        from tmaze.models.sparse import CsrOperator, kernel_isa, sum_of_products
        assert kernel_isa() in ({isa!r}, "generic"), kernel_isa()
        for dtype in (np.float64, np.float32):
            for n in COLUMNS:
                rng = np.random.default_rng(n)
                a = random_csr(rng, 61, 53, dtype)
                x = rng.standard_normal((53, n)).astype(dtype)
                assert np.array_equal(bits(CsrOperator(a).matmul(x)), bits(a @ x)), (dtype, n)
                b = random_csr(rng, 61, 7, dtype)
                u = rng.standard_normal((7, n)).astype(dtype)
                bias = rng.standard_normal(61).astype(dtype)
                expected = a @ x
                expected += b @ u
                expected += bias[:, None]
                got = sum_of_products([(CsrOperator(a), x), (CsrOperator(b), u)], bias)
                assert np.array_equal(bits(got), bits(expected)), (dtype, n, "sum")
        print(kernel_isa())
        """
    )
    env = {**os.environ, "TMAZE_CSR_ISA": isa}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
