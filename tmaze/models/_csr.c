/* The batched engine's sparse products, Y = A @ X for a CSR matrix A and a C-ordered
 * (n_cols, n_vecs) block X, summed exactly as scipy's csr_matvecs (and so reservoirpy's
 * W @ x) sums it: every output starts at 0 and adds its row's products a_jj * x_j in stored
 * order, each product and each sum rounded on its own (never fused into an FMA: build with
 * -ffp-contract=off). Only the robots (columns of X) are computed side by side, in SIMD
 * lanes, which changes no sum; that is the whole speed-up (about 2x on a 500-unit reservoir).
 *
 * prepare(indptr, indices, n_cols) -> matrix
 *     A CSR matrix's index arrays, checked once and copied into memory of its own (so no later
 *     write to the arrays can reach the kernels): indptr, indices int32, C-contiguous; indptr
 *     holds n_rows + 1 >= 2 values rising (never falling) from 0 to len(indices), and every
 *     column index lies in [0, n_cols), n_cols in [1, 2**31). Anything else is a ValueError
 *     or TypeError naming what is wrong -- the kernels never index out of bounds, whatever
 *     the caller passes (tmaze.models.sparse checks the same before, with its own message).
 * product(out, bias, terms) -> None
 *     out = (A_0 @ x_0 + A_1 @ x_1 + ...) + bias[:, None], in that order: what numpy computes
 *     for `out = A_0 @ x_0; out += A_1 @ x_1; out += bias` (a reservoir's W @ x + Win @ u +
 *     bias). terms: 1 to 4 tuples (matrix, data, x), matrix from prepare(); data, x, out (and
 *     bias, or None) all float64 or all float32, C-contiguous; data holds one value per
 *     entry, every x n_cols * n_vecs values, out n_rows * n_vecs, and out shares no memory
 *     with any input (the sums would read what they already wrote). Every size is checked
 *     here on each call (a few comparisons); the index arrays were checked by prepare().
 * isa() -> str
 *     The instruction set the kernels use on this CPU: "avx512f", "avx2" or "generic"
 *     (TMAZE_CSR_ISA=avx2|generic in the environment at import asks for a narrower one).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define TMAZE_X86 1
#include <immintrin.h>
#endif

/* One product term A @ X of a sum (X has the output's n_vecs columns). */
typedef struct {
    const int32_t *Ap, *Aj;
    const void *Ax, *X;
} term_t;

/* Y = (A_0 @ X_0 + A_1 @ X_1 + ...) + bias, summed as numpy sums `y = A_0 @ X_0;
 * y += A_1 @ X_1; y += bias[:, None]` (bias may be NULL). */
typedef void (*kernel_f64)(int64_t, int64_t, int, const term_t *, const double *, double *);
typedef void (*kernel_f32)(int64_t, int64_t, int, const term_t *, const float *, float *);

/* Portable kernels: the same sums, one output at a time. */
#define GENERIC(NAME, T)                                                                      \
    static void NAME(int64_t n_rows, int64_t nv, int n_terms, const term_t *terms,           \
                     const T *bias, T *Y) {                                                   \
        for (int64_t i = 0; i < n_rows; i++) {                                                \
            for (int64_t k = 0; k < nv; k++) {                                               \
                T out = 0;                                                                    \
                for (int q = 0; q < n_terms; q++) {                                           \
                    const T *Ax = (const T *)terms[q].Ax, *X = (const T *)terms[q].X;         \
                    T sum = 0;                                                                \
                    for (int32_t jj = terms[q].Ap[i]; jj < terms[q].Ap[i + 1]; jj++) {        \
                        const T p = Ax[jj] * X[(int64_t)terms[q].Aj[jj] * nv + k];            \
                        sum = sum + p;                                                        \
                    }                                                                         \
                    out = q == 0 ? sum : out + sum;                                           \
                }                                                                             \
                if (bias != NULL) out = out + bias[i];                                        \
                Y[i * nv + k] = out;                                                          \
            }                                                                                 \
        }                                                                                     \
    }
GENERIC(generic_f64, double)
GENERIC(generic_f32, float)

#ifdef TMAZE_X86
/* SIMD kernels: a row's 4 accumulators hold 4 * LANES robots while its entries go by; lanes
 * past the last robot are masked off, so no read leaves a buffer. One template, four
 * instantiations (AVX-512 and AVX2, float64 and float32). */
#define SIMD_KERNEL(NAME, TARGET, T, VEC, LANES, MASK_T, MASK, ZERO, SET1, LOAD, MUL, ADD,     \
                    STORE)                                                                    \
    TARGET static void NAME(int64_t n_rows, int64_t nv, int n_terms, const term_t *terms,    \
                            const T *bias, T *Y) {                                            \
        for (int64_t k = 0; k < nv; k += 4 * LANES) {                                        \
            const MASK_T m0 = MASK(nv - k), m1 = MASK(nv - k - LANES),                        \
                         m2 = MASK(nv - k - 2 * LANES), m3 = MASK(nv - k - 3 * LANES);        \
            for (int64_t i = 0; i < n_rows; i++) {                                            \
                VEC s0 = ZERO, s1 = s0, s2 = s0, s3 = s0;                                     \
                for (int q = 0; q < n_terms; q++) {                                           \
                    const T *Ax = (const T *)terms[q].Ax, *X = (const T *)terms[q].X + k;     \
                    const int32_t *Aj = terms[q].Aj;                                          \
                    VEC a0 = ZERO, a1 = a0, a2 = a0, a3 = a0;                                 \
                    for (int32_t jj = terms[q].Ap[i]; jj < terms[q].Ap[i + 1]; jj++) {        \
                        const VEC a = SET1(Ax[jj]);                                           \
                        const T *x = X + (int64_t)Aj[jj] * nv;                                \
                        a0 = ADD(a0, MUL(a, LOAD(m0, x)));                                    \
                        a1 = ADD(a1, MUL(a, LOAD(m1, x + LANES)));                            \
                        a2 = ADD(a2, MUL(a, LOAD(m2, x + 2 * LANES)));                        \
                        a3 = ADD(a3, MUL(a, LOAD(m3, x + 3 * LANES)));                        \
                    }                                                                         \
                    if (q == 0) {                                                             \
                        s0 = a0, s1 = a1, s2 = a2, s3 = a3;                                   \
                    } else {                                                                  \
                        s0 = ADD(s0, a0), s1 = ADD(s1, a1), s2 = ADD(s2, a2), s3 = ADD(s3, a3); \
                    }                                                                         \
                }                                                                             \
                if (bias != NULL) {                                                           \
                    const VEC b = SET1(bias[i]);                                              \
                    s0 = ADD(s0, b), s1 = ADD(s1, b), s2 = ADD(s2, b), s3 = ADD(s3, b);       \
                }                                                                             \
                T *y = Y + i * nv + k;                                                        \
                STORE(y, m0, s0);                                                             \
                STORE(y + LANES, m1, s1);                                                     \
                STORE(y + 2 * LANES, m2, s2);                                                 \
                STORE(y + 3 * LANES, m3, s3);                                                 \
            }                                                                                 \
        }                                                                                     \
    }

#define AVX512 __attribute__((target("avx512f")))
#define AVX2 __attribute__((target("avx2")))

AVX512 static inline __mmask8 mask8(int64_t left) {
    return left >= 8 ? (__mmask8)0xFF : left <= 0 ? (__mmask8)0 : (__mmask8)((1u << left) - 1);
}
AVX512 static inline __mmask16 mask16(int64_t left) {
    return left >= 16 ? (__mmask16)0xFFFF
                      : left <= 0 ? (__mmask16)0 : (__mmask16)((1u << left) - 1);
}
AVX2 static inline __m256i lanes64(int64_t left) {
    const __m256i index = _mm256_setr_epi64x(0, 1, 2, 3);
    return _mm256_cmpgt_epi64(_mm256_set1_epi64x(left), index);
}
AVX2 static inline __m256i lanes32(int64_t left) {
    const __m256i index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const int32_t clipped = left > 8 ? 8 : left < 0 ? 0 : (int32_t)left;
    return _mm256_cmpgt_epi32(_mm256_set1_epi32(clipped), index);
}

#define LOAD512D(m, p) _mm512_maskz_loadu_pd(m, p)
#define STORE512D(p, m, v) _mm512_mask_storeu_pd(p, m, v)
#define LOAD512S(m, p) _mm512_maskz_loadu_ps(m, p)
#define STORE512S(p, m, v) _mm512_mask_storeu_ps(p, m, v)
#define LOAD256D(m, p) _mm256_maskload_pd(p, m)
#define STORE256D(p, m, v) _mm256_maskstore_pd(p, m, v)
#define LOAD256S(m, p) _mm256_maskload_ps(p, m)
#define STORE256S(p, m, v) _mm256_maskstore_ps(p, m, v)

SIMD_KERNEL(avx512_f64, AVX512, double, __m512d, 8, __mmask8, mask8, _mm512_setzero_pd(),
            _mm512_set1_pd, LOAD512D, _mm512_mul_pd, _mm512_add_pd, STORE512D)
SIMD_KERNEL(avx512_f32, AVX512, float, __m512, 16, __mmask16, mask16, _mm512_setzero_ps(),
            _mm512_set1_ps, LOAD512S, _mm512_mul_ps, _mm512_add_ps, STORE512S)
SIMD_KERNEL(avx2_f64, AVX2, double, __m256d, 4, __m256i, lanes64, _mm256_setzero_pd(),
            _mm256_set1_pd, LOAD256D, _mm256_mul_pd, _mm256_add_pd, STORE256D)
SIMD_KERNEL(avx2_f32, AVX2, float, __m256, 8, __m256i, lanes32, _mm256_setzero_ps(),
            _mm256_set1_ps, LOAD256S, _mm256_mul_ps, _mm256_add_ps, STORE256S)
#endif

static kernel_f64 chosen_f64 = generic_f64;
static kernel_f32 chosen_f32 = generic_f32;
static const char *chosen_isa = "generic";

/* The widest instruction set this CPU has, or a narrower one named by the environment
 * variable TMAZE_CSR_ISA ("avx2", "generic"), so that tests can check every path. */
static void choose_kernels(void) {
    const char *wanted = getenv("TMAZE_CSR_ISA");
    if (wanted != NULL && strcmp(wanted, "generic") == 0) return;
#ifdef TMAZE_X86
    __builtin_cpu_init();
    const int narrow = wanted != NULL && strcmp(wanted, "avx2") == 0;
    if (!narrow && __builtin_cpu_supports("avx512f")) {
        chosen_f64 = avx512_f64;
        chosen_f32 = avx512_f32;
        chosen_isa = "avx512f";
    } else if (__builtin_cpu_supports("avx2")) {
        chosen_f64 = avx2_f64;
        chosen_f32 = avx2_f32;
        chosen_isa = "avx2";
    }
#endif
}

static int float_kind(const Py_buffer *b) {
    /* 8: float64, 4: float32, 0: neither */
    const char *f = b->format ? b->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    if (f[0] == 'd' && f[1] == 0 && b->itemsize == 8) return 8;
    if (f[0] == 'f' && f[1] == 0 && b->itemsize == 4) return 4;
    return 0;
}

static int is_int32(const Py_buffer *b) {
    const char *f = b->format ? b->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    return b->itemsize == 4 && (f[0] == 'i' || f[0] == 'l') && f[1] == 0;
}

#define MAX_TERMS 4

/* A CSR matrix's index arrays, checked by prepare() and owned by its capsule. */
typedef struct {
    Py_ssize_t n_rows, n_cols, nnz;
    int32_t *Ap, *Aj;
} csr_t;

#define CSR_CAPSULE "tmaze.models._csr.matrix"

static void csr_free(PyObject *capsule) {
    csr_t *m = (csr_t *)PyCapsule_GetPointer(capsule, CSR_CAPSULE);
    if (m == NULL) return;
    free(m->Ap);
    free(m->Aj);
    free(m);
}

/* Whether two buffers share a byte. */
static int overlap(const Py_buffer *a, const Py_buffer *b) {
    const uintptr_t a0 = (uintptr_t)a->buf, b0 = (uintptr_t)b->buf;
    return a->len > 0 && b->len > 0 && a0 < b0 + (uintptr_t)b->len &&
           b0 < a0 + (uintptr_t)a->len;
}

/* Get a C-contiguous buffer of `o` with its format (writable if asked); -1 with an error set. */
static int view_of(PyObject *o, Py_buffer *view, int writable) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    return PyObject_GetBuffer(o, view, flags);
}

static PyObject *prepare(PyObject *self, PyObject *args) {
    PyObject *indptr_obj, *indices_obj;
    Py_ssize_t n_cols;
    if (!PyArg_ParseTuple(args, "OOn", &indptr_obj, &indices_obj, &n_cols)) return NULL;
    Py_buffer p, j;
    if (view_of(indptr_obj, &p, 0) != 0) return NULL;
    if (view_of(indices_obj, &j, 0) != 0) {
        PyBuffer_Release(&p);
        return NULL;
    }
    PyObject *result = NULL;
    csr_t *m = NULL;
    if (!is_int32(&p) || !is_int32(&j)) {
        PyErr_SetString(PyExc_TypeError, "indptr and indices must be int32");
        goto done;
    }
    const Py_ssize_t n_rows = p.len / 4 - 1, nnz = j.len / 4;
    const int32_t *Ap = (const int32_t *)p.buf, *Aj = (const int32_t *)j.buf;
    if (n_rows < 1) {
        PyErr_SetString(PyExc_ValueError, "indptr must hold n_rows + 1 >= 2 values");
        goto done;
    }
    if (n_cols <= 0 || n_cols > INT32_MAX) {
        PyErr_SetString(PyExc_ValueError, "n_cols must be in [1, 2**31)");
        goto done;
    }
    if (Ap[0] != 0 || (Py_ssize_t)Ap[n_rows] != nnz) {
        PyErr_SetString(PyExc_ValueError, "indptr must run from 0 to len(indices)");
        goto done;
    }
    for (Py_ssize_t i = 0; i < n_rows; i++) {
        if (Ap[i + 1] < Ap[i]) {
            PyErr_Format(PyExc_ValueError, "indptr decreases at row %zd (%d -> %d)", i,
                         (int)Ap[i], (int)Ap[i + 1]);
            goto done;
        }
    }
    for (Py_ssize_t jj = 0; jj < nnz; jj++) {
        if (Aj[jj] < 0 || (Py_ssize_t)Aj[jj] >= n_cols) {
            PyErr_Format(PyExc_ValueError, "column index %d at entry %zd is outside [0, %zd)",
                         (int)Aj[jj], jj, n_cols);
            goto done;
        }
    }
    m = (csr_t *)calloc(1, sizeof(csr_t));
    if (m != NULL) {
        m->Ap = (int32_t *)malloc((size_t)(n_rows + 1) * sizeof(int32_t));
        m->Aj = (int32_t *)malloc((size_t)(nnz > 0 ? nnz : 1) * sizeof(int32_t));
    }
    if (m == NULL || m->Ap == NULL || m->Aj == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    memcpy(m->Ap, Ap, (size_t)(n_rows + 1) * sizeof(int32_t));
    if (nnz > 0) memcpy(m->Aj, Aj, (size_t)nnz * sizeof(int32_t));
    m->n_rows = n_rows;
    m->n_cols = n_cols;
    m->nnz = nnz;
    result = PyCapsule_New(m, CSR_CAPSULE, csr_free);
    if (result != NULL) m = NULL; /* the capsule owns it now */
done:
    if (m != NULL) {
        free(m->Ap);
        free(m->Aj);
        free(m);
    }
    PyBuffer_Release(&j);
    PyBuffer_Release(&p);
    return result;
}

static PyObject *product(PyObject *self, PyObject *args) {
    PyObject *out_obj, *bias_obj, *terms_obj;
    if (!PyArg_ParseTuple(args, "OOO", &out_obj, &bias_obj, &terms_obj)) return NULL;
    PyObject *terms_seq = PySequence_Fast(terms_obj, "terms must be a sequence");
    if (terms_seq == NULL) return NULL;
    const Py_ssize_t n_terms = PySequence_Fast_GET_SIZE(terms_seq);
    Py_buffer views[2 + 2 * MAX_TERMS];
    int got = 0;
    PyObject *result = NULL;
    PyObject *held[MAX_TERMS]; /* the matrices' capsules, held while the kernel runs */
    const csr_t *mats[MAX_TERMS];
    int n_held = 0;
    if (n_terms < 1 || n_terms > MAX_TERMS) {
        PyErr_SetString(PyExc_ValueError, "need 1 to 4 product terms");
        goto done;
    }
    if (view_of(out_obj, &views[got], 1) != 0) goto done;
    got++;
    const int has_bias = bias_obj != Py_None;
    if (has_bias) {
        if (view_of(bias_obj, &views[got], 0) != 0) goto done;
        got++;
    }
    for (Py_ssize_t q = 0; q < n_terms; q++) {
        PyObject *term = PySequence_Fast_GET_ITEM(terms_seq, q);
        if (!PyTuple_Check(term) || PyTuple_GET_SIZE(term) != 3) {
            PyErr_SetString(PyExc_TypeError, "a term is a tuple (matrix, data, x)");
            goto done;
        }
        PyObject *matrix = PyTuple_GET_ITEM(term, 0);
        if (!PyCapsule_IsValid(matrix, CSR_CAPSULE)) {
            PyErr_SetString(PyExc_TypeError, "a term's matrix must come from prepare()");
            goto done;
        }
        mats[q] = (const csr_t *)PyCapsule_GetPointer(matrix, CSR_CAPSULE);
        Py_INCREF(matrix);
        held[n_held++] = matrix;
        for (int j = 1; j < 3; j++) {
            if (view_of(PyTuple_GET_ITEM(term, j), &views[got], 0) != 0) goto done;
            got++;
        }
    }
    const Py_buffer *out = &views[0], *bias = has_bias ? &views[1] : NULL;
    const int kind = float_kind(out);
    if (kind == 0) {
        PyErr_SetString(PyExc_TypeError, "out must be float64 or float32");
        goto done;
    }
    if (bias != NULL && float_kind(bias) != kind) {
        PyErr_SetString(PyExc_TypeError, "bias must have out's dtype");
        goto done;
    }
    term_t terms[MAX_TERMS];
    Py_ssize_t n_rows = -1;
    int64_t nv = -1;
    for (Py_ssize_t q = 0; q < n_terms; q++) {
        const Py_buffer *data = &views[(has_bias ? 2 : 1) + 2 * q], *x = data + 1;
        const csr_t *m = mats[q];
        if (float_kind(data) != kind || float_kind(x) != kind) {
            PyErr_SetString(PyExc_TypeError, "data, x and out must be all float64 or all float32");
            goto done;
        }
        if (data->len / kind != m->nnz || (n_rows >= 0 && m->n_rows != n_rows)) {
            PyErr_SetString(PyExc_ValueError,
                            "inconsistent CSR arrays (data must hold one value per entry, "
                            "every matrix the same rows)");
            goto done;
        }
        n_rows = m->n_rows;
        if ((x->len / kind) % m->n_cols != 0 ||
            (nv >= 0 && (int64_t)((x->len / kind) / m->n_cols) != nv)) {
            PyErr_SetString(PyExc_ValueError, "x must hold n_cols * n_vecs values");
            goto done;
        }
        nv = (int64_t)((x->len / kind) / m->n_cols);
        terms[q] = (term_t){m->Ap, m->Aj, data->buf, x->buf};
    }
    if ((int64_t)(out->len / kind) != (int64_t)n_rows * nv) {
        PyErr_SetString(PyExc_ValueError, "out must hold n_rows * n_vecs values");
        goto done;
    }
    if (bias != NULL && bias->len / kind != n_rows) {
        PyErr_SetString(PyExc_ValueError, "bias must hold one value per row");
        goto done;
    }
    for (int i = 1; i < got; i++) {
        if (overlap(out, &views[i])) {
            PyErr_SetString(PyExc_ValueError, "out must share no memory with bias, data or x");
            goto done;
        }
    }
    Py_BEGIN_ALLOW_THREADS;
    if (kind == 8)
        chosen_f64((int64_t)n_rows, nv, (int)n_terms, terms,
                   bias ? (const double *)bias->buf : NULL, (double *)out->buf);
    else
        chosen_f32((int64_t)n_rows, nv, (int)n_terms, terms,
                   bias ? (const float *)bias->buf : NULL, (float *)out->buf);
    Py_END_ALLOW_THREADS;
    result = Py_None;
    Py_INCREF(result);
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&views[i]);
    for (int i = 0; i < n_held; i++) Py_DECREF(held[i]);
    Py_DECREF(terms_seq);
    return result;
}

static PyObject *isa(PyObject *self, PyObject *noargs) { return PyUnicode_FromString(chosen_isa); }

static PyMethodDef methods[] = {
    {"prepare", prepare, METH_VARARGS,
     "prepare(indptr, indices, n_cols) -> matrix: a CSR matrix's index arrays, checked "
     "(indptr rising from 0 to len(indices), every index in [0, n_cols)) and copied."},
    {"product", product, METH_VARARGS,
     "product(out, bias, terms): out = (A0 @ x0 + A1 @ x1 + ...) + bias in numpy's and "
     "scipy's summation order; a term is (matrix, data, x), matrix from prepare()."},
    {"isa", isa, METH_NOARGS, "isa() -> the instruction set the kernels use on this CPU."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_csr", NULL, -1, methods};

PyMODINIT_FUNC PyInit__csr(void) {
    choose_kernels();
    return PyModule_Create(&module);
}
