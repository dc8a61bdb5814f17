/* The ray caster's inner loop (tmaze.sim.sensors._nearest_hits) in C: the same IEEE
 * operations in the same order as the numpy version, operand for operand, so the same bits
 * (build with -ffp-contract=off: no fused multiply-adds). numpy computes every (segment, ray,
 * robot) entry in memory and then reduces; here each (ray, robot) keeps its nearest hit as
 * the segments go by, vectorised over robots by the compiler.
 *
 * nearest_hits(ax, ay, ex, ey, ox, oy, dx, dy, max_length, distance, segment) -> None
 *     ax, ay, ex, ey: float64 (S,) segment starts and directions [d.u.]
 *     ox, oy: float64 (B,) ray origins [d.u.]
 *     dx, dy: float64 (R, B) ray directions (cos, sin of the angle)
 *     distance: float64 (R, B) out, nearest hit distance, inf where none within max_length
 *     segment: int64 (R, B) out, its segment index (the lowest on ties), -1 where none
 * Every size, dtype and layout is checked here, whoever the caller (a ValueError naming the
 * array), and neither output may share memory with any other argument (the loop's pointers
 * are restrict-qualified): the loop never reads or writes out of bounds.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(__linux__) && defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define WIDEST __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define WIDEST
#endif

WIDEST
static void cast(Py_ssize_t S, Py_ssize_t R, Py_ssize_t B, const double *restrict ax,
                 const double *restrict ay, const double *restrict ex, const double *restrict ey,
                 const double *restrict ox, const double *restrict oy, const double *restrict dx,
                 const double *restrict dy, double max_length, double *restrict apx,
                 double *restrict apy, double *restrict tnum, double *restrict best,
                 int64_t *restrict segment) {
    /* what depends on the origin only, once per (segment, robot): numpy's (S, B) arrays */
    for (Py_ssize_t k = 0; k < S; k++) {
        for (Py_ssize_t b = 0; b < B; b++) {
            const double px = ax[k] - ox[b], py = ay[k] - oy[b];
            const double a = px * ey[k], c = py * ex[k];
            apx[k * B + b] = px;
            apy[k * B + b] = py;
            tnum[k * B + b] = a - c;
        }
    }
    for (Py_ssize_t r = 0; r < R; r++) {
        const double *drx = dx + r * B, *dry = dy + r * B;
        double *restrict near = best + r * B;
        int64_t *restrict hit = segment + r * B;
        for (Py_ssize_t b = 0; b < B; b++) {
            near[b] = INFINITY;
            hit[b] = -1;
        }
        for (Py_ssize_t k = 0; k < S; k++) {
            const double exk = ex[k], eyk = ey[k];
            const double *px = apx + k * B, *py = apy + k * B, *tn = tnum + k * B;
            for (Py_ssize_t b = 0; b < B; b++) {
                const double p = drx[b] * eyk, q = dry[b] * exk;
                const double denom = p - q;
                const double t = tn[b] / denom;
                const double u = px[b] * dry[b], v = py[b] * drx[b];
                const double s = (u - v) / denom;
                /* a zero denom gives an infinite or NaN t or s: the range tests reject it */
                const int valid = (t >= 0) & (t <= max_length) & (s >= 0) & (s <= 1);
                const int closer = valid & (t < near[b]);
                near[b] = closer ? t : near[b];
                hit[b] = closer ? (int64_t)k : hit[b];
            }
        }
    }
}

/* A C-contiguous buffer of n float64 (want_float) or int64 values; -1 with an error set. */
static int get(PyObject *o, Py_buffer *view, int writable, int want_float, Py_ssize_t n,
               const char *name) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(o, view, flags) != 0) return -1;
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    const int kind_ok = want_float ? f[0] == 'd' : (f[0] == 'l' || f[0] == 'q');
    if (view->itemsize != 8 || !kind_ok || f[1] != 0 || view->len != n * 8) {
        PyErr_Format(PyExc_ValueError, "%s: must be %zd %s values", name, n,
                     want_float ? "float64" : "int64");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* Whether two buffers share a byte. */
static int overlap(const Py_buffer *a, const Py_buffer *b) {
    const uintptr_t a0 = (uintptr_t)a->buf, b0 = (uintptr_t)b->buf;
    return a->len > 0 && b->len > 0 && a0 < b0 + (uintptr_t)b->len &&
           b0 < a0 + (uintptr_t)a->len;
}

static PyObject *nearest_hits(PyObject *self, PyObject *args) {
    PyObject *o[10];
    double max_length;
    if (!PyArg_ParseTuple(args, "OOOOOOOOdOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6],
                          &o[7], &max_length, &o[8], &o[9]))
        return NULL;
    /* sizes from the buffers: S segments, B robots, R * B rays */
    Py_ssize_t sizes[3];
    const int which[3] = {0, 4, 6};
    for (int i = 0; i < 3; i++) {
        Py_buffer probe;
        if (PyObject_GetBuffer(o[which[i]], &probe, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0)
            return NULL;
        sizes[i] = probe.itemsize == 8 ? probe.len / 8 : -1;
        PyBuffer_Release(&probe);
    }
    const Py_ssize_t S = sizes[0], B = sizes[1], RB = sizes[2];
    if (S < 1 || B < 1 || RB < 0 || RB % B != 0) {
        PyErr_SetString(PyExc_ValueError, "need S >= 1 segments, B >= 1 robots, dx of R * B");
        return NULL;
    }
    const Py_ssize_t R = RB / B;
    if (S > PY_SSIZE_T_MAX / 3 / (Py_ssize_t)sizeof(double) / B) {
        PyErr_SetString(PyExc_ValueError, "S * B too large for the scratch arrays");
        return NULL;
    }
    static const char *names[10] = {"ax", "ay", "ex", "ey", "ox", "oy", "dx", "dy", "distance",
                                    "segment"};
    Py_buffer v[10];
    int got = 0;
    for (; got < 10; got++) {
        const Py_ssize_t n = got < 4 ? S : got < 6 ? B : RB;
        if (get(o[got], &v[got], got >= 8, got != 9, n, names[got]) != 0) break;
    }
    int ok = got == 10;
    for (int i = 8; ok && i < 10; i++) {
        for (int j = 0; ok && j < 10; j++) {
            if (j != i && overlap(&v[i], &v[j])) {
                PyErr_Format(PyExc_ValueError, "%s: must share no memory with %s", names[i],
                             names[j]);
                ok = 0;
            }
        }
    }
    PyObject *result = NULL;
    if (ok) {
        double *scratch = malloc(sizeof(double) * 3 * (size_t)S * (size_t)B);
        if (scratch == NULL) {
            PyErr_NoMemory();
        } else {
            Py_BEGIN_ALLOW_THREADS;
            cast(S, R, B, v[0].buf, v[1].buf, v[2].buf, v[3].buf, v[4].buf, v[5].buf, v[6].buf,
                 v[7].buf, max_length, scratch, scratch + S * B, scratch + 2 * S * B, v[8].buf,
                 v[9].buf);
            Py_END_ALLOW_THREADS;
            free(scratch);
            result = Py_None;
            Py_INCREF(result);
        }
    }
    for (int i = 0; i < got; i++) PyBuffer_Release(&v[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"nearest_hits", nearest_hits, METH_VARARGS,
     "nearest_hits(ax, ay, ex, ey, ox, oy, dx, dy, max_length, distance, segment)"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_rays", NULL, -1, methods};

PyMODINIT_FUNC PyInit__rays(void) { return PyModule_Create(&module); }
