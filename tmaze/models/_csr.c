/* The batched engine's sparse product, Y = A @ X for a CSR matrix A and a C-ordered
 * (n_cols, n_vecs) block X, summed exactly as scipy's csr_matvecs (and so reservoirpy's
 * W @ x) sums it: every output starts at 0 and adds its row's products a_jj * x_j in stored
 * order, each product and each sum rounded on its own (never fused into an FMA: build with
 * -ffp-contract=off). Only the robots (columns of X) are computed side by side, in SIMD
 * lanes, which changes no sum; that is the whole speed-up (about 2x on a 500-unit reservoir).
 *
 * matmat(indptr, indices, data, n_cols, x, out) -> None
 *     indptr, indices: int32 buffers; data, x, out: float64 or float32 buffers, all
 *     C-contiguous; x holds n_cols * n_vecs values and out (len(indptr) - 1) * n_vecs.
 *     Buffer sizes are checked here; that every index lies in [0, n_cols) and indptr rises
 *     from 0 to len(indices) is the caller's to check once (tmaze.models.sparse).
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

typedef void (*kernel_f64)(int64_t, int64_t, const int32_t *, const int32_t *, const double *,
                           const double *, double *);
typedef void (*kernel_f32)(int64_t, int64_t, const int32_t *, const int32_t *, const float *,
                           const float *, float *);

/* Portable kernels: the same sums, one output at a time. */
#define GENERIC(NAME, T)                                                                      \
    static void NAME(int64_t n_rows, int64_t nv, const int32_t *Ap, const int32_t *Aj,       \
                     const T *Ax, const T *X, T *Y) {                                         \
        for (int64_t i = 0; i < n_rows; i++) {                                                \
            T *y = Y + i * nv;                                                                \
            for (int64_t k = 0; k < nv; k++) y[k] = 0;                                       \
            for (int32_t jj = Ap[i]; jj < Ap[i + 1]; jj++) {                                 \
                const T a = Ax[jj];                                                           \
                const T *x = X + (int64_t)Aj[jj] * nv;                                        \
                for (int64_t k = 0; k < nv; k++) {                                           \
                    const T p = a * x[k];                                                     \
                    y[k] = y[k] + p;                                                          \
                }                                                                             \
            }                                                                                 \
        }                                                                                     \
    }
GENERIC(generic_f64, double)
GENERIC(generic_f32, float)

#ifdef TMAZE_X86
/* AVX-512: a row's 4 accumulators hold 32 robots (float64) or 64 (float32); X rows past the
 * last robot are masked off, so no read leaves the buffer. */
__attribute__((target("avx512f"))) static inline __mmask8 mask8(int64_t left) {
    return left >= 8 ? (__mmask8)0xFF : left <= 0 ? (__mmask8)0 : (__mmask8)((1u << left) - 1);
}
__attribute__((target("avx512f"))) static inline __mmask16 mask16(int64_t left) {
    return left >= 16 ? (__mmask16)0xFFFF
                      : left <= 0 ? (__mmask16)0 : (__mmask16)((1u << left) - 1);
}

__attribute__((target("avx512f"))) static void avx512_f64(int64_t n_rows, int64_t nv,
                                                          const int32_t *Ap, const int32_t *Aj,
                                                          const double *Ax, const double *X,
                                                          double *Y) {
    for (int64_t k = 0; k < nv; k += 32) {
        const __mmask8 m0 = mask8(nv - k), m1 = mask8(nv - k - 8), m2 = mask8(nv - k - 16),
                       m3 = mask8(nv - k - 24);
        for (int64_t i = 0; i < n_rows; i++) {
            __m512d a0 = _mm512_setzero_pd(), a1 = a0, a2 = a0, a3 = a0;
            for (int32_t jj = Ap[i]; jj < Ap[i + 1]; jj++) {
                const __m512d a = _mm512_set1_pd(Ax[jj]);
                const double *x = X + (int64_t)Aj[jj] * nv + k;
                a0 = _mm512_add_pd(a0, _mm512_mul_pd(a, _mm512_maskz_loadu_pd(m0, x)));
                a1 = _mm512_add_pd(a1, _mm512_mul_pd(a, _mm512_maskz_loadu_pd(m1, x + 8)));
                a2 = _mm512_add_pd(a2, _mm512_mul_pd(a, _mm512_maskz_loadu_pd(m2, x + 16)));
                a3 = _mm512_add_pd(a3, _mm512_mul_pd(a, _mm512_maskz_loadu_pd(m3, x + 24)));
            }
            double *y = Y + i * nv + k;
            _mm512_mask_storeu_pd(y, m0, a0);
            _mm512_mask_storeu_pd(y + 8, m1, a1);
            _mm512_mask_storeu_pd(y + 16, m2, a2);
            _mm512_mask_storeu_pd(y + 24, m3, a3);
        }
    }
}

__attribute__((target("avx512f"))) static void avx512_f32(int64_t n_rows, int64_t nv,
                                                          const int32_t *Ap, const int32_t *Aj,
                                                          const float *Ax, const float *X,
                                                          float *Y) {
    for (int64_t k = 0; k < nv; k += 64) {
        const __mmask16 m0 = mask16(nv - k), m1 = mask16(nv - k - 16),
                        m2 = mask16(nv - k - 32), m3 = mask16(nv - k - 48);
        for (int64_t i = 0; i < n_rows; i++) {
            __m512 a0 = _mm512_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
            for (int32_t jj = Ap[i]; jj < Ap[i + 1]; jj++) {
                const __m512 a = _mm512_set1_ps(Ax[jj]);
                const float *x = X + (int64_t)Aj[jj] * nv + k;
                a0 = _mm512_add_ps(a0, _mm512_mul_ps(a, _mm512_maskz_loadu_ps(m0, x)));
                a1 = _mm512_add_ps(a1, _mm512_mul_ps(a, _mm512_maskz_loadu_ps(m1, x + 16)));
                a2 = _mm512_add_ps(a2, _mm512_mul_ps(a, _mm512_maskz_loadu_ps(m2, x + 32)));
                a3 = _mm512_add_ps(a3, _mm512_mul_ps(a, _mm512_maskz_loadu_ps(m3, x + 48)));
            }
            float *y = Y + i * nv + k;
            _mm512_mask_storeu_ps(y, m0, a0);
            _mm512_mask_storeu_ps(y + 16, m1, a1);
            _mm512_mask_storeu_ps(y + 32, m2, a2);
            _mm512_mask_storeu_ps(y + 48, m3, a3);
        }
    }
}

/* AVX2: 4 accumulators of 4 (float64) or 8 (float32) robots; masked loads and stores. */
__attribute__((target("avx2"))) static inline __m256i lanes64(int64_t left) {
    const __m256i index = _mm256_setr_epi64x(0, 1, 2, 3);
    return _mm256_cmpgt_epi64(_mm256_set1_epi64x(left), index);
}
__attribute__((target("avx2"))) static inline __m256i lanes32(int64_t left) {
    const __m256i index = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    const int32_t clipped = left > 8 ? 8 : left < 0 ? 0 : (int32_t)left;
    return _mm256_cmpgt_epi32(_mm256_set1_epi32(clipped), index);
}

__attribute__((target("avx2"))) static void avx2_f64(int64_t n_rows, int64_t nv,
                                                     const int32_t *Ap, const int32_t *Aj,
                                                     const double *Ax, const double *X,
                                                     double *Y) {
    for (int64_t k = 0; k < nv; k += 16) {
        const __m256i m0 = lanes64(nv - k), m1 = lanes64(nv - k - 4), m2 = lanes64(nv - k - 8),
                      m3 = lanes64(nv - k - 12);
        for (int64_t i = 0; i < n_rows; i++) {
            __m256d a0 = _mm256_setzero_pd(), a1 = a0, a2 = a0, a3 = a0;
            for (int32_t jj = Ap[i]; jj < Ap[i + 1]; jj++) {
                const __m256d a = _mm256_set1_pd(Ax[jj]);
                const double *x = X + (int64_t)Aj[jj] * nv + k;
                a0 = _mm256_add_pd(a0, _mm256_mul_pd(a, _mm256_maskload_pd(x, m0)));
                a1 = _mm256_add_pd(a1, _mm256_mul_pd(a, _mm256_maskload_pd(x + 4, m1)));
                a2 = _mm256_add_pd(a2, _mm256_mul_pd(a, _mm256_maskload_pd(x + 8, m2)));
                a3 = _mm256_add_pd(a3, _mm256_mul_pd(a, _mm256_maskload_pd(x + 12, m3)));
            }
            double *y = Y + i * nv + k;
            _mm256_maskstore_pd(y, m0, a0);
            _mm256_maskstore_pd(y + 4, m1, a1);
            _mm256_maskstore_pd(y + 8, m2, a2);
            _mm256_maskstore_pd(y + 12, m3, a3);
        }
    }
}

__attribute__((target("avx2"))) static void avx2_f32(int64_t n_rows, int64_t nv,
                                                     const int32_t *Ap, const int32_t *Aj,
                                                     const float *Ax, const float *X,
                                                     float *Y) {
    for (int64_t k = 0; k < nv; k += 32) {
        const __m256i m0 = lanes32(nv - k), m1 = lanes32(nv - k - 8), m2 = lanes32(nv - k - 16),
                      m3 = lanes32(nv - k - 24);
        for (int64_t i = 0; i < n_rows; i++) {
            __m256 a0 = _mm256_setzero_ps(), a1 = a0, a2 = a0, a3 = a0;
            for (int32_t jj = Ap[i]; jj < Ap[i + 1]; jj++) {
                const __m256 a = _mm256_set1_ps(Ax[jj]);
                const float *x = X + (int64_t)Aj[jj] * nv + k;
                a0 = _mm256_add_ps(a0, _mm256_mul_ps(a, _mm256_maskload_ps(x, m0)));
                a1 = _mm256_add_ps(a1, _mm256_mul_ps(a, _mm256_maskload_ps(x + 8, m1)));
                a2 = _mm256_add_ps(a2, _mm256_mul_ps(a, _mm256_maskload_ps(x + 16, m2)));
                a3 = _mm256_add_ps(a3, _mm256_mul_ps(a, _mm256_maskload_ps(x + 24, m3)));
            }
            float *y = Y + i * nv + k;
            _mm256_maskstore_ps(y, m0, a0);
            _mm256_maskstore_ps(y + 8, m1, a1);
            _mm256_maskstore_ps(y + 16, m2, a2);
            _mm256_maskstore_ps(y + 24, m3, a3);
        }
    }
}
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

static PyObject *matmat(PyObject *self, PyObject *args) {
    PyObject *objects[5];
    Py_ssize_t n_cols;
    if (!PyArg_ParseTuple(args, "OOOnOO", &objects[0], &objects[1], &objects[2], &n_cols,
                          &objects[3], &objects[4]))
        return NULL;
    Py_buffer views[5]; /* indptr, indices, data, x, out */
    int got = 0;
    for (; got < 5; got++) {
        const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (got == 4 ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(objects[got], &views[got], flags) != 0) break;
    }
    PyObject *result = NULL;
    if (got == 5) {
        const Py_buffer *indptr = &views[0], *indices = &views[1], *data = &views[2],
                        *x = &views[3], *out = &views[4];
        const int kind = float_kind(data);
        const Py_ssize_t n_rows = indptr->len / 4 - 1;
        if (!is_int32(indptr) || !is_int32(indices)) {
            PyErr_SetString(PyExc_TypeError, "indptr and indices must be int32");
        } else if (kind == 0 || float_kind(x) != kind || float_kind(out) != kind) {
            PyErr_SetString(PyExc_TypeError, "data, x and out must be all float64 or all float32");
        } else if (n_rows < 1 || n_cols <= 0 || data->len / kind != indices->len / 4) {
            PyErr_SetString(PyExc_ValueError, "inconsistent CSR arrays");
        } else if ((x->len / kind) % n_cols != 0) {
            PyErr_SetString(PyExc_ValueError, "x must hold n_cols * n_vecs values");
        } else {
            const int64_t nv = (int64_t)((x->len / kind) / n_cols);
            const int32_t *Ap = (const int32_t *)indptr->buf;
            const int32_t *Aj = (const int32_t *)indices->buf;
            if ((int64_t)(out->len / kind) != (int64_t)n_rows * nv) {
                PyErr_SetString(PyExc_ValueError, "out must hold n_rows * n_vecs values");
            } else if (Ap[0] != 0 || (int64_t)Ap[n_rows] != (int64_t)(indices->len / 4)) {
                PyErr_SetString(PyExc_ValueError, "indptr must run from 0 to len(indices)");
            } else {
                Py_BEGIN_ALLOW_THREADS;
                if (kind == 8)
                    chosen_f64((int64_t)n_rows, nv, Ap, Aj, (const double *)data->buf,
                               (const double *)x->buf, (double *)out->buf);
                else
                    chosen_f32((int64_t)n_rows, nv, Ap, Aj, (const float *)data->buf,
                               (const float *)x->buf, (float *)out->buf);
                Py_END_ALLOW_THREADS;
                result = Py_None;
                Py_INCREF(result);
            }
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&views[i]);
    return result;
}

static PyObject *isa(PyObject *self, PyObject *noargs) { return PyUnicode_FromString(chosen_isa); }

static PyMethodDef methods[] = {
    {"matmat", matmat, METH_VARARGS,
     "matmat(indptr, indices, data, n_cols, x, out): out = A @ x in scipy's summation order."},
    {"isa", isa, METH_NOARGS, "isa() -> the instruction set the kernels use on this CPU."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_csr", NULL, -1, methods};

PyMODINIT_FUNC PyInit__csr(void) {
    choose_kernels();
    return PyModule_Create(&module);
}
