/* Inner loops of the point bundle adjustment (stvo.geom.point_ba), in C.
 *
 * Called through stvo/geom/point_ba_kernels.py, which documents the conventions and makes the
 * arrays C-contiguous float64 / int64. Arrays are passed by the buffer protocol; outputs are
 * preallocated (zeroed) by the caller. Every buffer's size and every index is checked here
 * (ValueError) before a loop reads through it.
 * Plain IEEE double arithmetic in a fixed order: results are deterministic.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

/* Camera depth below which an observation has no Jacobian (point_ba_kernels.MIN_DEPTH). */
#define MIN_DEPTH 1e-6

typedef struct {
    const double *T, *X, *uv;
    const int64_t *f, *p;
    double fx, fy, cx, cy;
} Obs;

/* Camera point and pixel of observation m (depth clamped to MIN_DEPTH in magnitude for the division). */
static inline void project(const Obs *o, Py_ssize_t m, double *x, double *y, double *z, double *u, double *v) {
    const double *T = o->T + 16 * o->f[m];
    const double *X = o->X + 3 * o->p[m];
    *x = T[0] * X[0] + T[1] * X[1] + T[2] * X[2] + T[3];
    *y = T[4] * X[0] + T[5] * X[1] + T[6] * X[2] + T[7];
    *z = T[8] * X[0] + T[9] * X[1] + T[10] * X[2] + T[11];
    double zs = fabs(*z) < MIN_DEPTH ? MIN_DEPTH : *z;
    *u = o->fx * *x / zs + o->cx;
    *v = o->fy * *y / zs + o->cy;
}

/* 1 if every observation's frame is in [0, N) and its point in [0, P). */
static int obs_in_range(const Obs *o, Py_ssize_t M, Py_ssize_t N, Py_ssize_t P) {
    for (Py_ssize_t m = 0; m < M; m++)
        if (o->f[m] < 0 || o->f[m] >= N || o->p[m] < 0 || o->p[m] >= P) return 0;
    return 1;
}

/* 1 if every free column is in [-1, F) (-1: a fixed frame). */
static int columns_valid(const int64_t *fc, Py_ssize_t M, Py_ssize_t F) {
    for (Py_ssize_t m = 0; m < M; m++)
        if (fc[m] < -1 || fc[m] >= F) return 0;
    return 1;
}

/* 1 if the point groups are a valid CSR over M observations (indptr from 0 to M, non-decreasing;
   order in [0, M)) and every free column valid. */
static int groups_valid(const int64_t *order, const int64_t *indptr, const int64_t *fc, Py_ssize_t M,
                        Py_ssize_t P, Py_ssize_t F) {
    if (indptr[0] != 0 || indptr[P] != M) return 0;
    for (Py_ssize_t q = 0; q < P; q++)
        if (indptr[q + 1] < indptr[q]) return 0;
    for (Py_ssize_t m = 0; m < M; m++)
        if (order[m] < 0 || order[m] >= M) return 0;
    return columns_valid(fc, M, F);
}

static double robust_cost_c(const Obs *o, Py_ssize_t M, double delta) {
    double cost = 0.0, x, y, z, u, v;
    for (Py_ssize_t m = 0; m < M; m++) {
        project(o, m, &x, &y, &z, &u, &v);
        double rx = u - o->uv[2 * m], ry = v - o->uv[2 * m + 1];
        double n = sqrt(rx * rx + ry * ry);
        cost += n <= delta ? 0.5 * n * n : delta * (n - 0.5 * delta);
    }
    return cost;
}

static void normal_equations_c(const Obs *o, Py_ssize_t M, double delta, const int64_t *fc, Py_ssize_t F,
                               double *Hcc, double *gc, double *Hpp, double *gp, double *Hcp) {
    const Py_ssize_t n6 = 6 * F;
    double Jc[2][6], Jp[2][3], x, y, z, u, v;
    for (Py_ssize_t m = 0; m < M; m++) {
        project(o, m, &x, &y, &z, &u, &v);
        if (z <= MIN_DEPTH) continue;
        const double *T = o->T + 16 * o->f[m];
        double rx = u - o->uv[2 * m], ry = v - o->uv[2 * m + 1];
        double n = sqrt(rx * rx + ry * ry);
        double w = n <= delta ? 1.0 : delta / (n > 1e-12 ? n : 1e-12);
        double iz = 1.0 / z, xz = x * iz, yz = y * iz, a = o->fx * iz, b = o->fy * iz;
        /* d (u, v) / d xi = d (u, v) / d Xc [-[Xc]x | I] */
        Jc[0][0] = -o->fx * xz * yz; Jc[0][1] = o->fx * (1.0 + xz * xz); Jc[0][2] = -o->fx * yz;
        Jc[0][3] = a; Jc[0][4] = 0.0; Jc[0][5] = -a * xz;
        Jc[1][0] = -o->fy * (1.0 + yz * yz); Jc[1][1] = o->fy * xz * yz; Jc[1][2] = o->fy * xz;
        Jc[1][3] = 0.0; Jc[1][4] = b; Jc[1][5] = -b * yz;
        /* d (u, v) / d X = d (u, v) / d Xc R */
        for (int i = 0; i < 2; i++)
            for (int j = 0; j < 3; j++)
                Jp[i][j] = Jc[i][3] * T[j] + Jc[i][4] * T[4 + j] + Jc[i][5] * T[8 + j];
        double *Hq = Hpp + 9 * o->p[m], *gq = gp + 3 * o->p[m];
        for (int i = 0; i < 3; i++) {
            gq[i] += w * (Jp[0][i] * rx + Jp[1][i] * ry);
            for (int j = 0; j < 3; j++) Hq[3 * i + j] += w * (Jp[0][i] * Jp[0][j] + Jp[1][i] * Jp[1][j]);
        }
        int64_t c = fc[m];
        if (c < 0) continue;
        Py_ssize_t off = 6 * c;
        double *Hm = Hcp + 18 * m;
        for (int i = 0; i < 6; i++) {
            gc[off + i] += w * (Jc[0][i] * rx + Jc[1][i] * ry);
            for (int j = 0; j < 6; j++)
                Hcc[(off + i) * n6 + off + j] += w * (Jc[0][i] * Jc[0][j] + Jc[1][i] * Jc[1][j]);
            for (int j = 0; j < 3; j++) Hm[3 * i + j] = w * (Jc[0][i] * Jp[0][j] + Jc[1][i] * Jp[1][j]);
        }
    }
}

/* out = (A + lam I)^-1 for a symmetric 3 x 3 A (adjugate over determinant). */
static inline void inv_sym3_damped(const double *A, double lam, double *out) {
    double a = A[0] + lam, b = A[1], c = A[2], d = A[4] + lam, e = A[5], g = A[8] + lam;
    double c00 = d * g - e * e, c01 = c * e - b * g, c02 = b * e - c * d;
    double c11 = a * g - c * c, c12 = b * c - a * e, c22 = a * d - b * b;
    double idet = 1.0 / (a * c00 + b * c01 + c * c02);
    out[0] = c00 * idet; out[1] = c01 * idet; out[2] = c02 * idet;
    out[3] = c01 * idet; out[4] = c11 * idet; out[5] = c12 * idet;
    out[6] = c02 * idet; out[7] = c12 * idet; out[8] = c22 * idet;
}

static void schur_c(const double *Hcp, const double *Hpp, const double *gp, double lam, const int64_t *fc,
                    const int64_t *order, const int64_t *indptr, Py_ssize_t P, Py_ssize_t F, double *red,
                    double *rhs, double *Hinv) {
    const Py_ssize_t n6 = 6 * F;
    double Y[6][3];
    for (Py_ssize_t q = 0; q < P; q++) {
        double *Hi = Hinv + 9 * q;
        const double *g = gp + 3 * q;
        inv_sym3_damped(Hpp + 9 * q, lam, Hi);
        for (int64_t ia = indptr[q]; ia < indptr[q + 1]; ia++) {
            int64_t ma = order[ia], ca = fc[ma];
            if (ca < 0) continue;
            const double *Ha = Hcp + 18 * ma;
            for (int i = 0; i < 6; i++) { /* Y = Hcp_a Hpp^-1 */
                for (int j = 0; j < 3; j++)
                    Y[i][j] = Ha[3 * i] * Hi[j] + Ha[3 * i + 1] * Hi[3 + j] + Ha[3 * i + 2] * Hi[6 + j];
                rhs[6 * ca + i] += Y[i][0] * g[0] + Y[i][1] * g[1] + Y[i][2] * g[2];
            }
            /* blocks (a, b) for the observations b from a on, (b, a) as their transposes (the
               reduction is symmetric; two observations of a point lie in two different frames) */
            for (int64_t ib = ia; ib < indptr[q + 1]; ib++) {
                int64_t mb = order[ib], cb = fc[mb];
                if (cb < 0) continue;
                const double *Hb = Hcp + 18 * mb;
                for (int i = 0; i < 6; i++)
                    for (int j = 0; j < 6; j++) {
                        double val = Y[i][0] * Hb[3 * j] + Y[i][1] * Hb[3 * j + 1] + Y[i][2] * Hb[3 * j + 2];
                        red[(6 * ca + i) * n6 + 6 * cb + j] += val;
                        if (ib != ia) red[(6 * cb + j) * n6 + 6 * ca + i] += val;
                    }
            }
        }
    }
}

static void back_substitute_c(const double *Hcp, const double *Hinv, const double *gp, const double *dc,
                              const int64_t *fc, const int64_t *order, const int64_t *indptr, Py_ssize_t P,
                              double *dX) {
    for (Py_ssize_t q = 0; q < P; q++) {
        double t[3] = {gp[3 * q], gp[3 * q + 1], gp[3 * q + 2]};
        for (int64_t ia = indptr[q]; ia < indptr[q + 1]; ia++) {
            int64_t m = order[ia], c = fc[m];
            if (c < 0) continue;
            const double *H = Hcp + 18 * m, *d = dc + 6 * c;
            for (int j = 0; j < 3; j++) {
                double s = 0.0;
                for (int i = 0; i < 6; i++) s += H[3 * i + j] * d[i];
                t[j] += s;
            }
        }
        const double *Hi = Hinv + 9 * q;
        for (int i = 0; i < 3; i++) dX[3 * q + i] = -(Hi[3 * i] * t[0] + Hi[3 * i + 1] * t[1] + Hi[3 * i + 2] * t[2]);
    }
}

/* ---- Python bindings: buffers in, sizes checked against the declared counts -------------------- */

static int fail(const char *msg) {
    PyErr_SetString(PyExc_ValueError, msg);
    return 0;
}

static int need(Py_buffer *b, Py_ssize_t items, Py_ssize_t itemsize, const char *name) {
    if (b->len != items * itemsize) {
        PyErr_Format(PyExc_ValueError, "%s: %zd bytes, expected %zd", name, b->len, items * itemsize);
        return 0;
    }
    return 1;
}

#define RELEASE(...) do { Py_buffer *_bs[] = {__VA_ARGS__}; \
    for (size_t _i = 0; _i < sizeof(_bs) / sizeof(_bs[0]); _i++) PyBuffer_Release(_bs[_i]); } while (0)

static PyObject *py_robust_cost(PyObject *self, PyObject *args) {
    Py_buffer T, X, f, p, uv;
    Obs o;
    double delta;
    Py_ssize_t N, P, M;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*nnnddddd", &T, &X, &f, &p, &uv, &N, &P, &M, &o.fx, &o.fy, &o.cx, &o.cy,
                          &delta))
        return NULL;
    double cost = 0.0;
    int ok = need(&T, 16 * N, 8, "T") && need(&X, 3 * P, 8, "X") && need(&f, M, 8, "f") && need(&p, M, 8, "p")
             && need(&uv, 2 * M, 8, "uv");
    if (ok) {
        o.T = T.buf; o.X = X.buf; o.uv = uv.buf; o.f = f.buf; o.p = p.buf;
        ok = obs_in_range(&o, M, N, P) || fail("an observation's frame or point index is out of range");
    }
    if (ok) {
        Py_BEGIN_ALLOW_THREADS
        cost = robust_cost_c(&o, M, delta);
        Py_END_ALLOW_THREADS
    }
    RELEASE(&T, &X, &f, &p, &uv);
    return ok ? PyFloat_FromDouble(cost) : NULL;
}

static PyObject *py_normal_equations(PyObject *self, PyObject *args) {
    Py_buffer T, X, f, p, uv, fc, Hcc, gc, Hpp, gp, Hcp;
    Obs o;
    double delta;
    Py_ssize_t N, P, M, F;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*nnnndddddw*w*w*w*w*", &T, &X, &f, &p, &uv, &fc, &N, &P, &M, &F, &o.fx,
                          &o.fy, &o.cx, &o.cy, &delta, &Hcc, &gc, &Hpp, &gp, &Hcp))
        return NULL;
    int ok = need(&T, 16 * N, 8, "T") && need(&X, 3 * P, 8, "X") && need(&f, M, 8, "f") && need(&p, M, 8, "p")
             && need(&uv, 2 * M, 8, "uv") && need(&fc, M, 8, "fc") && need(&Hcc, 36 * F * F, 8, "Hcc")
             && need(&gc, 6 * F, 8, "gc") && need(&Hpp, 9 * P, 8, "Hpp") && need(&gp, 3 * P, 8, "gp")
             && need(&Hcp, 18 * M, 8, "Hcp");
    if (ok) {
        o.T = T.buf; o.X = X.buf; o.uv = uv.buf; o.f = f.buf; o.p = p.buf;
        ok = (obs_in_range(&o, M, N, P) || fail("an observation's frame or point index is out of range"))
             && (columns_valid(fc.buf, M, F) || fail("a free-pose column is out of range"));
    }
    if (ok) {
        Py_BEGIN_ALLOW_THREADS
        normal_equations_c(&o, M, delta, fc.buf, F, Hcc.buf, gc.buf, Hpp.buf, gp.buf, Hcp.buf);
        Py_END_ALLOW_THREADS
    }
    RELEASE(&T, &X, &f, &p, &uv, &fc, &Hcc, &gc, &Hpp, &gp, &Hcp);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_schur_complement(PyObject *self, PyObject *args) {
    Py_buffer Hcp, Hpp, gp, fc, order, indptr, red, rhs, Hinv;
    double lam;
    Py_ssize_t M, P, F;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*nnndw*w*w*", &Hcp, &Hpp, &gp, &fc, &order, &indptr, &M, &P, &F, &lam,
                          &red, &rhs, &Hinv))
        return NULL;
    int ok = need(&Hcp, 18 * M, 8, "Hcp") && need(&Hpp, 9 * P, 8, "Hpp") && need(&gp, 3 * P, 8, "gp")
             && need(&fc, M, 8, "fc") && need(&order, M, 8, "order") && need(&indptr, P + 1, 8, "indptr")
             && need(&red, 36 * F * F, 8, "red") && need(&rhs, 6 * F, 8, "rhs") && need(&Hinv, 9 * P, 8, "Hinv");
    if (ok) ok = groups_valid(order.buf, indptr.buf, fc.buf, M, P, F) || fail("invalid point groups or free columns");
    if (ok) {
        Py_BEGIN_ALLOW_THREADS
        schur_c(Hcp.buf, Hpp.buf, gp.buf, lam, fc.buf, order.buf, indptr.buf, P, F, red.buf, rhs.buf, Hinv.buf);
        Py_END_ALLOW_THREADS
    }
    RELEASE(&Hcp, &Hpp, &gp, &fc, &order, &indptr, &red, &rhs, &Hinv);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyObject *py_back_substitute(PyObject *self, PyObject *args) {
    Py_buffer Hcp, Hinv, gp, dc, fc, order, indptr, dX;
    Py_ssize_t M, P, F;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*nnnw*", &Hcp, &Hinv, &gp, &dc, &fc, &order, &indptr, &M, &P, &F, &dX))
        return NULL;
    int ok = need(&Hcp, 18 * M, 8, "Hcp") && need(&Hinv, 9 * P, 8, "Hinv") && need(&gp, 3 * P, 8, "gp")
             && need(&dc, 6 * F, 8, "dc") && need(&fc, M, 8, "fc") && need(&order, M, 8, "order")
             && need(&indptr, P + 1, 8, "indptr") && need(&dX, 3 * P, 8, "dX");
    if (ok) ok = groups_valid(order.buf, indptr.buf, fc.buf, M, P, F) || fail("invalid point groups or free columns");
    if (ok) {
        Py_BEGIN_ALLOW_THREADS
        back_substitute_c(Hcp.buf, Hinv.buf, gp.buf, dc.buf, fc.buf, order.buf, indptr.buf, P, dX.buf);
        Py_END_ALLOW_THREADS
    }
    RELEASE(&Hcp, &Hinv, &gp, &dc, &fc, &order, &indptr, &dX);
    if (!ok) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"robust_cost", py_robust_cost, METH_VARARGS, "Huber cost of the reprojections."},
    {"normal_equations", py_normal_equations, METH_VARARGS, "IRLS normal equations, into preallocated arrays."},
    {"schur_complement", py_schur_complement, METH_VARARGS, "Points eliminated, into preallocated arrays."},
    {"back_substitute", py_back_substitute, METH_VARARGS, "The points' step, into a preallocated array."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_point_ba_c",
                                    "Inner loops of stvo.geom.point_ba (see point_ba_kernels).", -1, methods};

PyMODINIT_FUNC PyInit__point_ba_c(void) { return PyModule_Create(&module); }
