/* The gyroscope's backstepping law on its RBF observer (controllers/gyro), one tick in C.
 *
 * Optional: without a compiler the laws run in Python, which stays the reference.  Core is
 * one RbfObserver with RbfBackstepping's step: observer.correct, half_step, the backstepping
 * loop with _nominal_force and _clip, observer.predict; and coast.  On the paper's path
 * (grid == 0) every node shares one weight row; on the torus (grid n) each of the n^2 nodes
 * has its centre, weight row and filtered Gaussian.
 * It owns the observer's state (the Python observer reads and writes it through properties).
 * The same bits as Python: see ../_pyfloat.h.  tests/test_law_gyro.py compares them.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "../_pyfloat.h"

typedef struct {
    PyObject_HEAD
    double rows[4][8], half[4][8];  /* [Phi | G] over the tick and over half of it */
    double k1, robust, phi, centre, inv2b2, f, kappa, h, lag, lag_in, nodes, sqrt_nodes;
    double a1, a2, u_max;
    double kxx, kxy, kyy, cxx, cxy, cyx, cyy;  /* the nominal model: NOMINAL_K, NOMINAL_C */
    /* observer state: X^, the shared weight row, sigma, its filtered value, the last correct's terms */
    double xhat[4], w[2], sigma, sbar, innov[2], rob[2], fhat[2];
    /* the torus (RbfObserver._centres etc.): n nodes, n == 0 on the paper's path */
    Py_ssize_t n;
    double inv_region[4];
    double *centres, *wg, *sigma_g, *sbar_g;  /* n x 4, n x 2, n, n; one allocation */
} Core;

static PyObject *hypot_fn;     /* math.hypot (CPython's own algorithm, not libm's) */
static PyObject **monitor_keys;
static const char *const MONITOR_NAMES[] = {"xhat", "yhat", "vxhat", "vyhat", "innov_x", "innov_y",
                                            "robust_x", "robust_y", "fhat_x", "fhat_y", "w_norm"};
#define N_MONITOR 11

/* RbfObserver._propagate */
static void propagate(const Core *c, const double r[4][8], const double u[2], double ex, double ey,
                      double out[4]) {
    double ix = u[0] + c->fhat[0] + c->rob[0], iy = u[1] + c->fhat[1] + c->rob[1];
    const double *x = c->xhat;
    for (int i = 0; i < 4; i++)
        out[i] = r[i][0] * x[0] + r[i][1] * x[1] + r[i][2] * x[2] + r[i][3] * x[3]
                 + r[i][4] * ix + r[i][5] * iy + r[i][6] * ex + r[i][7] * ey;
}

/* RbfObserver.correct on the paper's path */
static int correct(Core *c, double y0, double y1) {
    const double *x = c->xhat;
    double ex = y0 - x[0], ey = y1 - x[1];
    c->innov[0] = ex;
    c->innov[1] = ey;
    if (c->phi > 0) {
        c->rob[0] = c->robust * py_max(-1.0, py_min(1.0, ex / c->phi));
        c->rob[1] = c->robust * py_max(-1.0, py_min(1.0, ey / c->phi));
    } else {
        c->rob[0] = ex != 0.0 ? copysign(c->robust, ex) : 0.0;  /* `if ex`: NaN is true too */
        c->rob[1] = ey != 0.0 ? copysign(c->robust, ey) : 0.0;
    }
    if (c->n) {  /* RbfObserver._correct_grid */
        const double *r = c->inv_region;
        double fx = 0.0, fy = 0.0;
        for (Py_ssize_t j = 0; j < c->n; j++) {
            const double *cj = c->centres + 4 * j;
            double d0 = (x[0] - cj[0]) * r[0], d1 = (x[1] - cj[1]) * r[1];
            double d2 = (x[2] - cj[2]) * r[2], d3 = (x[3] - cj[3]) * r[3];
            double s;
            if (py_exp(-(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3) * c->inv2b2, &s) < 0) return -1;
            c->sigma_g[j] = s;
            fx = fx + s * c->wg[2 * j];
            fy = fy + s * c->wg[2 * j + 1];
        }
        c->fhat[0] = fx;
        c->fhat[1] = fy;
        return 0;
    }
    double d[4], dist2;
    for (int i = 0; i < 4; i++)
        if (py_ipow(x[i] - c->centre, 2.0, &d[i]) < 0) return -1;
    dist2 = d[0] + d[1] + d[2] + d[3];
    if (py_exp(-dist2 * c->inv2b2, &c->sigma) < 0) return -1;
    double scale = c->nodes * c->sigma;
    c->fhat[0] = scale * c->w[0];
    c->fhat[1] = scale * c->w[1];
    return 0;
}

/* RbfObserver.predict on the paper's path */
static void predict(Core *c, const double u[2]) {
    double x[4];
    propagate(c, c->rows, u, c->innov[0], c->innov[1], x);
    memcpy(c->xhat, x, sizeof x);
    if (c->n) {
        double hf = c->h * c->f, ex = c->innov[0], ey = c->innov[1];
        for (Py_ssize_t j = 0; j < c->n; j++) {
            double *w = c->wg + 2 * j, sb = c->sbar_g[j];
            w[0] = w[0] + hf * (sb * ex - c->kappa * w[0]);
            w[1] = w[1] + hf * (sb * ey - c->kappa * w[1]);
            c->sbar_g[j] = c->lag * sb + c->lag_in * c->sigma_g[j];
        }
        return;
    }
    if (c->kappa != 0.0) {  /* Python's `if kappa:` (NaN is true too) */
        double keep = 1.0 - c->h * c->f * c->kappa;
        c->w[0] = c->w[0] * keep;
        c->w[1] = c->w[1] * keep;
    }
    if (c->f != 0.0) {
        double step = c->h * c->f * c->sbar;
        c->w[0] = c->w[0] + step * c->innov[0];
        c->w[1] = c->w[1] + step * c->innov[1];
    }
    c->sbar = c->lag * c->sbar + c->lag_in * c->sigma;
}

static int read_pair(PyObject *o, double out[2], const char *what) {
    if (PyTuple_CheckExact(o) && PyTuple_GET_SIZE(o) == 2) {
        return (py_double(PyTuple_GET_ITEM(o, 0), &out[0]) < 0
                || py_double(PyTuple_GET_ITEM(o, 1), &out[1]) < 0) ? -1 : 0;
    }
    return py_doubles(o, 2, out, what);
}

/* RbfBackstepping.step: step(y0, y1, (ref_x, ref_y), u_prev) -> (ux, uy) */
static PyObject *Core_step(Core *c, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_Format(PyExc_TypeError, "step(y0, y1, refs, u) takes 4 arguments, %zd given", nargs);
        return NULL;
    }
    double y0, y1, ref[2][4], up[2];
    if (py_double(args[0], &y0) < 0 || py_double(args[1], &y1) < 0) return NULL;
    PyObject *refs = PySequence_Fast(args[2], "gyro references: a sequence of 2 samples");
    if (refs == NULL) return NULL;
    if (PySequence_Fast_GET_SIZE(refs) != 2) {
        PyErr_SetString(PyExc_ValueError, "gyro references: expected 2 samples (x, y)");
        Py_DECREF(refs);
        return NULL;
    }
    for (int i = 0; i < 2; i++) {
        if (py_doubles(PySequence_Fast_GET_ITEM(refs, i), 4, ref[i], "gyro reference sample") < 0) {
            Py_DECREF(refs);
            return NULL;
        }
    }
    Py_DECREF(refs);
    if (read_pair(args[3], up, "gyro drive") < 0) return NULL;

    if (correct(c, y0, y1) < 0) return NULL;
    double xm[4], u[2];
    propagate(c, c->half, up, c->innov[0], c->innov[1], xm);  /* half_step(self.u) */
    double fk[2] = {c->kxx * xm[0] + c->kxy * xm[1] + c->cxx * xm[2] + c->cxy * xm[3],
                    c->kxy * xm[0] + c->kyy * xm[1] + c->cyx * xm[2] + c->cyy * xm[3]};
    for (int i = 0; i < 2; i++) {
        double r = ref[i][0], r1 = ref[i][1], r2 = ref[i][2];
        double e1 = xm[i] - r;
        double alpha = r1 - c->a1 * e1;
        double p = xm[2 + i] + c->k1 * c->innov[i];
        double e2 = p - alpha;
        double dalpha = r2 - c->a1 * (p - r1);
        double ui = fk[i] - c->fhat[i] - c->rob[i] + dalpha - e1 - c->a2 * e2;
        u[i] = ui > c->u_max ? c->u_max : (ui < -c->u_max ? -c->u_max : ui);  /* _clip */
    }
    predict(c, u);
    return Py_BuildValue("(dd)", u[0], u[1]);
}

/* RbfObserver.coast: coast(u) */
static PyObject *Core_coast(Core *c, PyObject *u_obj) {
    double u[2], x[4];
    if (read_pair(u_obj, u, "gyro drive") < 0) return NULL;
    propagate(c, c->rows, u, 0.0, 0.0, x);
    memcpy(c->xhat, x, sizeof x);
    Py_RETURN_NONE;
}

/* RbfObserver.w_norm: on the torus sqrt of the squares summed in node order; on the paper's
 * path sqrt(nodes) * math.hypot(*w) */
static int w_norm(const Core *c, double *out) {
    if (c->n) {
        double acc = 0.0;
        for (Py_ssize_t j = 0; j < 2 * c->n; j += 2)
            acc = acc + c->wg[j] * c->wg[j] + c->wg[j + 1] * c->wg[j + 1];
        *out = sqrt(acc);
        return 0;
    }
    PyObject *h = PyObject_CallFunction(hypot_fn, "dd", c->w[0], c->w[1]);
    if (h == NULL) return -1;
    double v = PyFloat_AsDouble(h);
    Py_DECREF(h);
    if (v == -1.0 && PyErr_Occurred()) return -1;
    *out = c->sqrt_nodes * v;
    return 0;
}

/* RbfBackstepping.monitor() */
static PyObject *Core_monitor(Core *c, PyObject *unused) {
    double v[N_MONITOR] = {c->xhat[0], c->xhat[1], c->xhat[2], c->xhat[3], c->innov[0], c->innov[1],
                           c->rob[0], c->rob[1], c->fhat[0], c->fhat[1], 0.0};
    if (w_norm(c, &v[10]) < 0) return NULL;
    return py_dict(monitor_keys, v, N_MONITOR);
}

static PyObject *Core_w_norm(Core *c, void *closure) {
    double v;
    return w_norm(c, &v) < 0 ? NULL : PyFloat_FromDouble(v);
}

static int read_rows(PyObject *rows, double out[4][8]) {
    PyObject *fast = PySequence_Fast(rows, "gyro observer rows: 4 rows of 8");
    if (fast == NULL) return -1;
    int bad = PySequence_Fast_GET_SIZE(fast) != 4;
    for (int i = 0; !bad && i < 4; i++)
        bad = py_doubles(PySequence_Fast_GET_ITEM(fast, i), 8, out[i], "gyro observer row") < 0;
    Py_DECREF(fast);
    if (bad && !PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "gyro observer rows: 4 rows of 8");
    return bad ? -1 : 0;
}

/* the torus: (centres, inv_region), centres n rows of 4; allocates the node arrays */
static int read_torus(Core *c, PyObject *torus) {
    PyObject *centres, *inv;
    if (!PyArg_ParseTuple(torus, "OO:gyro torus (centres, inv_region)", &centres, &inv)) return -1;
    if (py_doubles(inv, 4, c->inv_region, "gyro torus inv_region") < 0) return -1;
    PyObject *fast = PySequence_Fast(centres, "gyro torus centres: rows of 4");
    if (fast == NULL) return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    if (n < 1 || n > (1 << 20)) {
        PyErr_Format(PyExc_ValueError, "gyro torus: %zd centres (1 to 2^20)", n);
        Py_DECREF(fast);
        return -1;
    }
    c->centres = PyMem_Calloc((size_t)n, 8 * sizeof(double));  /* centres 4, wg 2, sigma 1, sbar 1 */
    if (c->centres == NULL) {
        Py_DECREF(fast);
        PyErr_NoMemory();
        return -1;
    }
    c->wg = c->centres + 4 * n;
    c->sigma_g = c->wg + 2 * n;
    c->sbar_g = c->sigma_g + n;
    for (Py_ssize_t j = 0; j < n; j++) {
        if (py_doubles(PySequence_Fast_GET_ITEM(fast, j), 4, c->centres + 4 * j, "gyro torus centre") < 0) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    c->n = n;
    return 0;
}

static PyObject *Core_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Core *c = (Core *)type->tp_alloc(type, 0);  /* zeroed: the reset state */
    if (c == NULL) return NULL;
    PyObject *rows, *half, *torus = Py_None;
    if (!PyArg_ParseTuple(args, "OO(dddddddddddd)(ddd)(ddddddd)|O:Core", &rows, &half,
                          &c->k1, &c->robust, &c->phi, &c->centre, &c->inv2b2, &c->f, &c->kappa,
                          &c->h, &c->lag, &c->lag_in, &c->nodes, &c->sqrt_nodes,
                          &c->a1, &c->a2, &c->u_max,
                          &c->kxx, &c->kxy, &c->kyy, &c->cxx, &c->cxy, &c->cyx, &c->cyy, &torus)
        || read_rows(rows, c->rows) < 0 || read_rows(half, c->half) < 0
        || (torus != Py_None && read_torus(c, torus) < 0)) {
        Py_DECREF(c);
        return NULL;
    }
    return (PyObject *)c;
}

static void Core_dealloc(Core *c) {
    PyMem_Free(c->centres);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

/* the torus's per-node state: wg a list of (x, y) rows, sigma_g and sbar_g lists (as
 * RbfObserver keeps them); written whole, n entries */
static PyObject *node_list(const Core *c, const double *v, int width) {
    PyObject *out = PyList_New(c->n);
    for (Py_ssize_t j = 0; out != NULL && j < c->n; j++) {
        PyObject *item = width == 2 ? Py_BuildValue("(dd)", v[2 * j], v[2 * j + 1]) : PyFloat_FromDouble(v[j]);
        if (item == NULL) {
            Py_CLEAR(out);
            break;
        }
        PyList_SET_ITEM(out, j, item);
    }
    return out;
}

static int set_node_list(Core *c, PyObject *v, double *dst, int width, const char *name) {
    if (v == NULL) {
        PyErr_Format(PyExc_AttributeError, "cannot delete %s", name);
        return -1;
    }
    PyObject *fast = PySequence_Fast(v, name);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != c->n) {
        PyErr_Format(PyExc_ValueError, "gyro %s: %zd entries, the torus has %zd nodes", name,
                     PySequence_Fast_GET_SIZE(fast), c->n);
        Py_DECREF(fast);
        return -1;
    }
    double *tmp = PyMem_Malloc(((size_t)c->n + 1) * (size_t)width * sizeof(double));
    int bad = tmp == NULL;
    if (bad) PyErr_NoMemory();
    for (Py_ssize_t j = 0; !bad && j < c->n; j++) {
        PyObject *item = PySequence_Fast_GET_ITEM(fast, j);
        bad = width == 2 ? read_pair(item, tmp + 2 * j, name) < 0 : py_double(item, tmp + j) < 0;
    }
    if (!bad) memcpy(dst, tmp, (size_t)c->n * (size_t)width * sizeof(double));
    PyMem_Free(tmp);
    Py_DECREF(fast);
    return bad ? -1 : 0;
}

static PyObject *get_wg(Core *c, void *closure) { return node_list(c, c->wg, 2); }
static int set_wg(Core *c, PyObject *v, void *closure) { return set_node_list(c, v, c->wg, 2, "wg"); }
static PyObject *get_sigma_g(Core *c, void *closure) { return node_list(c, c->sigma_g, 1); }
static int set_sigma_g(Core *c, PyObject *v, void *closure) {
    return set_node_list(c, v, c->sigma_g, 1, "sigma_g");
}
static PyObject *get_sbar_g(Core *c, void *closure) { return node_list(c, c->sbar_g, 1); }
static int set_sbar_g(Core *c, PyObject *v, void *closure) {
    return set_node_list(c, v, c->sbar_g, 1, "sbar_g");
}

/* state as properties: xhat a list (as RbfObserver keeps it), the pairs tuples */
static PyObject *get_xhat(Core *c, void *closure) { return py_list(c->xhat, 4); }
static int set_xhat(Core *c, PyObject *v, void *closure) {
    double x[4];
    if (v == NULL || py_doubles(v, 4, x, "gyro xhat") < 0) {
        if (v == NULL) PyErr_SetString(PyExc_AttributeError, "cannot delete xhat");
        return -1;
    }
    memcpy(c->xhat, x, sizeof x);
    return 0;
}

#define PAIR(name, field)                                                              \
    static PyObject *get_##name(Core *c, void *closure) {                              \
        return Py_BuildValue("(dd)", c->field[0], c->field[1]);                        \
    }                                                                                  \
    static int set_##name(Core *c, PyObject *v, void *closure) {                       \
        double p[2];                                                                   \
        if (v == NULL) {                                                               \
            PyErr_SetString(PyExc_AttributeError, "cannot delete " #name);             \
            return -1;                                                                 \
        }                                                                              \
        if (read_pair(v, p, "gyro " #name) < 0) return -1;                             \
        c->field[0] = p[0];                                                            \
        c->field[1] = p[1];                                                            \
        return 0;                                                                      \
    }
PAIR(innov, innov)
PAIR(robust, rob)
PAIR(fhat, fhat)
PAIR(w, w)

#define SCALAR(name)                                                                   \
    static PyObject *get_##name(Core *c, void *closure) { return PyFloat_FromDouble(c->name); } \
    static int set_##name(Core *c, PyObject *v, void *closure) {                       \
        if (v == NULL) {                                                               \
            PyErr_SetString(PyExc_AttributeError, "cannot delete " #name);             \
            return -1;                                                                 \
        }                                                                              \
        return py_double(v, &c->name);                                                 \
    }
SCALAR(sigma)
SCALAR(sbar)

static PyGetSetDef Core_getset[] = {
    {"xhat", (getter)get_xhat, (setter)set_xhat, "X^ = [x, y, x', y']", NULL},
    {"innov", (getter)get_innov, (setter)set_innov, "y~ of the last correct", NULL},
    {"robust", (getter)get_robust, (setter)set_robust, "v of the last correct", NULL},
    {"fhat", (getter)get_fhat, (setter)set_fhat, "W^T sigma of the last correct", NULL},
    {"w", (getter)get_w, (setter)set_w, "the weight row every node shares", NULL},
    {"sigma", (getter)get_sigma, (setter)set_sigma, "the Gaussian of the last correct", NULL},
    {"sbar", (getter)get_sbar, (setter)set_sbar, "sigma through L^-1(s)", NULL},
    {"w_norm", (getter)Core_w_norm, NULL, "Frobenius norm of W^", NULL},
    {"wg", (getter)get_wg, (setter)set_wg, "the torus: W^, a row (x, y) per node", NULL},
    {"sigma_g", (getter)get_sigma_g, (setter)set_sigma_g, "the torus: each node's Gaussian", NULL},
    {"sbar_g", (getter)get_sbar_g, (setter)set_sbar_g, "the torus: each node's filtered Gaussian", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMethodDef Core_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Core_step, METH_FASTCALL,
     "step(y0, y1, (ref_x, ref_y), u_prev) -> (ux, uy): RbfBackstepping.step"},
    {"coast", (PyCFunction)Core_coast, METH_O, "coast(u): a tick without a measurement"},
    {"monitor", (PyCFunction)Core_monitor, METH_NOARGS, "RbfBackstepping.monitor()"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "controllers.gyro._law.Core",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Core(rows, rows_half, observer constants, (a1, a2, u_max), nominal K and C[, (centres, inv_region)])",
    .tp_new = Core_new,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_methods = Core_methods,
    .tp_getset = Core_getset,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_law", "The gyroscope's backstepping law on its RBF observer in C.", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__law(void) {
    PyObject *math = PyImport_ImportModule("math");
    if (math == NULL) return NULL;
    hypot_fn = PyObject_GetAttrString(math, "hypot");
    Py_DECREF(math);
    if (hypot_fn == NULL) return NULL;
    monitor_keys = py_keys(MONITOR_NAMES, N_MONITOR);
    if (monitor_keys == NULL) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddType(m, &CoreType) < 0) {  /* readies the type, adds it under its own name */
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
