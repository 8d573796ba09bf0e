/* The correlation pyramid's window lookup (stvo.net.corr.window_lookup), in C.
 *
 * Called through stvo/net/corr.py (window_lookup), which documents the semantics (DROID's
 * corr_index kernel: bilinear windows, every integer corner outside the level contributes zero)
 * and passes C-contiguous float32 volume / coordinates and int64 level sizes. The output is
 * preallocated by the caller. Every buffer's size is checked here (ValueError) before the loop
 * reads through it; corner indices are clamped into their level, so no coordinate reads out of
 * bounds.
 *
 * The arithmetic is the torch implementation's, operation for operation, in float32 (built with
 * -ffp-contract=off: no fused multiply-adds): level coordinate c = x * 2^-l, p0 = floor(c),
 * d = c - p0; corner weights (1 - d) * m_a and d * m_{a+1} (m: 1 inside the level, 0 outside);
 * along x  vx = v_a * w0 + v_{a+1} * w1, then along y the same. The results equal the torch
 * path's bit for bit (tests/net/test_corr_lookup_c.py).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

/* Largest radius the stack buffers hold (DROID: 3). */
#define MAX_RADIUS 15
#define MAX_N (2 * MAX_RADIUS + 2)
/* Level coordinates beyond this magnitude are clamped before the integer conversion: every corner
 * of such a window lies outside any level (masks 0), as with the unclamped value. */
#define COORD_LIMIT 1.0e9f

/* GCC's -Wmaybe-uninitialized flags the y-pass reading vx: every entry it reads (rows 0..2r+1,
 * columns 0..2r) the x-pass wrote just before, which the analysis of the unrolled loops misses. */
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

static inline int64_t clampi(int64_t v, int64_t lo, int64_t hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* One pixel's windows of all levels: out[l * k * k + ix * k + iy], k = 2r + 1. Written once for a
 * radius known at compile time (R > 0: DROID's 3, loops of constant length the compiler unrolls
 * and vectorises) and once for any radius (R = 0: r at run time); the same operations either way. */
#define LOOKUP_PIXEL(NAME, R)                                                                            \
static void NAME(const float *row, const float *xy, const int64_t *hl, const int64_t *wl, const int64_t *off,  \
                 Py_ssize_t levels, int r_run, float *out) {                                             \
    const int r = (R) > 0 ? (R) : r_run;                                                                 \
    const int n = 2 * r + 2, k = 2 * r + 1;                                                              \
    float v[MAX_N * MAX_N], vx[MAX_N * MAX_N], mx[MAX_N], my[MAX_N];                                     \
    int64_t xs[MAX_N], ys[MAX_N];                                                                        \
    for (Py_ssize_t l = 0; l < levels; l++) {                                                            \
        const float scale = ldexpf(1.0f, (int)-l); /* exact power of two */                              \
        float cx = xy[0] * scale, cy = xy[1] * scale;                                                    \
        float px = floorf(cx), py = floorf(cy);                                                          \
        float dx = cx - px, dy = cy - py;                                                                \
        float qx = isfinite(px) ? fminf(fmaxf(px, -COORD_LIMIT), COORD_LIMIT) : 0.0f;                    \
        float qy = isfinite(py) ? fminf(fmaxf(py, -COORD_LIMIT), COORD_LIMIT) : 0.0f;                    \
        int64_t fx0 = (int64_t)qx - r, fy0 = (int64_t)qy - r;                                            \
        for (int a = 0; a < n; a++) {                                                                    \
            int64_t x = fx0 + a, y = fy0 + a;                                                            \
            mx[a] = (x >= 0 && x < wl[l]) ? 1.0f : 0.0f;                                                 \
            my[a] = (y >= 0 && y < hl[l]) ? 1.0f : 0.0f;                                                 \
            xs[a] = clampi(x, 0, wl[l] - 1);                                                             \
            ys[a] = clampi(y, 0, hl[l] - 1);                                                             \
        }                                                                                                \
        const float *lev = row + off[l];                                                                 \
        for (int b = 0; b < n; b++) {                                                                    \
            const float *r_b = lev + ys[b] * wl[l];                                                      \
            for (int a = 0; a < n; a++) v[b * MAX_N + a] = r_b[xs[a]];                                   \
        }                                                                                                \
        const float ox = 1.0f - dx, oy = 1.0f - dy;                                                      \
        float w0x[MAX_N], w1x[MAX_N];                                                                    \
        for (int ix = 0; ix < k; ix++) { w0x[ix] = ox * mx[ix]; w1x[ix] = dx * mx[ix + 1]; }             \
        for (int b = 0; b < n; b++) /* along x: vx[b, ix] */                                             \
            for (int ix = 0; ix < k; ix++) {                                                             \
                float t0 = v[b * MAX_N + ix] * w0x[ix], t1 = v[b * MAX_N + ix + 1] * w1x[ix];            \
                vx[b * MAX_N + ix] = t0 + t1;                                                            \
            }                                                                                            \
        float *o = out + l * k * k;                                                                      \
        for (int iy = 0; iy < k; iy++) { /* along y, stored [ix, iy] */                                  \
            float w0 = oy * my[iy], w1 = dy * my[iy + 1];                                                \
            for (int ix = 0; ix < k; ix++) {                                                             \
                float t0 = vx[iy * MAX_N + ix] * w0, t1 = vx[(iy + 1) * MAX_N + ix] * w1;                \
                o[ix * k + iy] = t0 + t1;                                                                \
            }                                                                                            \
        }                                                                                                \
    }                                                                                                    \
}

LOOKUP_PIXEL(lookup_pixel_r3, 3)
LOOKUP_PIXEL(lookup_pixel_any, 0)

static PyObject *py_window_lookup(PyObject *self, PyObject *args) {
    Py_buffer vol, coords, sizes, out;
    Py_ssize_t P, S, L;
    int r;
    if (!PyArg_ParseTuple(args, "y*y*y*nnniw*", &vol, &coords, &sizes, &P, &S, &L, &r, &out)) return NULL;
    int ok = 1;
    const Py_ssize_t k = 2 * (Py_ssize_t)r + 1;
    if (r < 0 || r > MAX_RADIUS || L < 1 || L > 64 || P < 0 || S < 0) {
        PyErr_SetString(PyExc_ValueError, "window_lookup: radius, levels or sizes out of range");
        ok = 0;
    } else if (vol.len != P * S * (Py_ssize_t)sizeof(float) || coords.len != P * 2 * (Py_ssize_t)sizeof(float)
               || sizes.len != L * 2 * (Py_ssize_t)sizeof(int64_t) || out.len != P * L * k * k * (Py_ssize_t)sizeof(float)) {
        PyErr_SetString(PyExc_ValueError, "window_lookup: a buffer's size does not match P, S, levels, radius");
        ok = 0;
    }
    int64_t hl[64], wl[64], off[64];
    if (ok) {
        const int64_t *sz = (const int64_t *)sizes.buf;
        int64_t total = 0;
        for (Py_ssize_t l = 0; l < L; l++) {
            hl[l] = sz[2 * l];
            wl[l] = sz[2 * l + 1];
            off[l] = total;
            if (hl[l] < 1 || wl[l] < 1) { ok = 0; break; }
            total += hl[l] * wl[l];
        }
        if (!ok || total != S) {
            PyErr_SetString(PyExc_ValueError, "window_lookup: the level sizes do not add up to the volume's row length");
            ok = 0;
        }
    }
    if (ok) {
        const float *V = (const float *)vol.buf, *C = (const float *)coords.buf;
        float *O = (float *)out.buf;
        Py_BEGIN_ALLOW_THREADS
        if (r == 3)
            for (Py_ssize_t p = 0; p < P; p++) lookup_pixel_r3(V + p * S, C + 2 * p, hl, wl, off, L, r, O + p * L * k * k);
        else
            for (Py_ssize_t p = 0; p < P; p++) lookup_pixel_any(V + p * S, C + 2 * p, hl, wl, off, L, r, O + p * L * k * k);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&vol);
    PyBuffer_Release(&coords);
    PyBuffer_Release(&sizes);
    PyBuffer_Release(&out);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"window_lookup", py_window_lookup, METH_VARARGS, "Bilinear correlation windows of every level, into a preallocated array."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_corr_c",
                                    "The correlation lookup of stvo.net.corr (see window_lookup).", -1, methods};

PyMODINIT_FUNC PyInit__corr_c(void) { return PyModule_Create(&module); }
