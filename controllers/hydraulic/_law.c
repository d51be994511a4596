/* The servo valve board's backstepping laws (controllers/hydraulic/laws.py), one tick in C.
 *
 * Optional: without a compiler the laws run in Python, which stays the reference.  Diff is a
 * TrackingDifferentiator (td = 1) or a BackwardDifference (td = 0) with the same attributes and
 * methods; Core is Backstepping.step (and so NumericalBackstepping.step) on four Diffs it shares
 * with the law (law._td_vel etc. read and write the same state).  It owns the law's `last`.
 * The same bits as Python: see ../_pyfloat.h.  tests/test_law_hydraulic.py compares them.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "../_pyfloat.h"

typedef struct {
    PyObject_HEAD
    double wt, dt, c[4], v1, v2;  /* dt, c: the TD's _dt and _c (the coefficients over dt) */
    int td, has_v1, has_c;        /* has_v1 = 0: v1 is None */
} Diff;

static PyTypeObject DiffType;

/* TrackingDifferentiator._coefficients */
static int coefficients(Diff *d, double dt) {
    double w = d->wt, e;
    if (py_exp(-d->wt * dt, &e) < 0) return -1;
    d->c[0] = e * (1.0 + w * dt);
    d->c[1] = e * dt;
    d->c[2] = -e * w * w * dt;
    d->c[3] = e * (1.0 - w * dt);
    d->has_c = 1;
    d->dt = dt;
    return 0;
}

/* TrackingDifferentiator.update / BackwardDifference.update */
static int diff_update(Diff *d, double r, double dt, double *out) {
    if (!d->td) {
        if (d->has_v1 && py_div(r - d->v1, dt, &d->v2) < 0) return -1;
        if (!d->has_v1) d->v2 = 0.0;
        d->v1 = r;
        d->has_v1 = 1;
        *out = d->v2;
        return 0;
    }
    if (!d->has_v1) {  /* start on the input, at rest */
        d->v1 = r;
        d->has_v1 = 1;
        *out = 0.0;
        return 0;
    }
    if (dt != d->dt && coefficients(d, dt) < 0) return -1;
    double dd = d->v1 - r;
    double v1 = r + d->c[0] * dd + d->c[1] * d->v2, v2 = d->c[2] * dd + d->c[3] * d->v2;
    d->v1 = v1;
    d->v2 = v2;
    *out = v2;
    return 0;
}

static PyObject *Diff_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Diff *d = (Diff *)type->tp_alloc(type, 0);  /* zeroed: v1 None, v2 0 */
    if (d == NULL) return NULL;
    if (!PyArg_ParseTuple(args, "pd:Diff", &d->td, &d->wt)) {
        Py_DECREF(d);
        return NULL;
    }
    d->dt = -1.0;
    return (PyObject *)d;
}

static PyObject *Diff_update(Diff *d, PyObject *const *args, Py_ssize_t nargs) {
    double r, dt, out;
    if (nargs != 2) {
        PyErr_Format(PyExc_TypeError, "update(r, dt) takes 2 arguments, %zd given", nargs);
        return NULL;
    }
    if (py_double(args[0], &r) < 0 || py_double(args[1], &dt) < 0 || diff_update(d, r, dt, &out) < 0)
        return NULL;
    return PyFloat_FromDouble(out);
}

static PyObject *Diff_reset(Diff *d, PyObject *unused) {
    d->has_v1 = 0;
    d->v2 = 0.0;
    Py_RETURN_NONE;
}

static PyObject *get_v1(Diff *d, void *closure) {
    if (!d->has_v1) Py_RETURN_NONE;
    return PyFloat_FromDouble(d->v1);
}
static int set_v1(Diff *d, PyObject *v, void *closure) {
    if (py_no_delete(v, "v1") < 0) return -1;
    if (v == Py_None) {
        d->has_v1 = 0;
        return 0;
    }
    if (py_double(v, &d->v1) < 0) return -1;
    d->has_v1 = 1;
    return 0;
}

static PyObject *get_c(Diff *d, void *closure) {
    if (!d->has_c) {
        PyErr_SetString(PyExc_AttributeError, "_c: no coefficients before the first dt");
        return NULL;
    }
    return Py_BuildValue("(dddd)", d->c[0], d->c[1], d->c[2], d->c[3]);
}
static int set_c(Diff *d, PyObject *v, void *closure) {
    double c[4];
    if (py_no_delete(v, "_c") < 0 || py_doubles(v, 4, c, "hydraulic TD coefficients") < 0) return -1;
    memcpy(d->c, c, sizeof c);
    d->has_c = 1;
    return 0;
}

#define SCALAR(type, name, field)                                                              \
    static PyObject *get_##name(type *o, void *closure) { return PyFloat_FromDouble(o->field); } \
    static int set_##name(type *o, PyObject *v, void *closure) {                               \
        return py_no_delete(v, #name) < 0 ? -1 : py_double(v, &o->field);                      \
    }
SCALAR(Diff, v2, v2)
SCALAR(Diff, wt, wt)
SCALAR(Diff, dt, dt)

static PyGetSetDef Diff_getset[] = {
    {"v1", (getter)get_v1, (setter)set_v1, "the filtered input (None before the first update)", NULL},
    {"v2", (getter)get_v2, (setter)set_v2, "the derivative substitute", NULL},
    {"wt", (getter)get_wt, (setter)set_wt, "the TD's bandwidth, rad/s (unused by the difference)", NULL},
    {"_dt", (getter)get_dt, (setter)set_dt, "the dt of _c (-1 before the first)", NULL},
    {"_c", (getter)get_c, (setter)set_c, "the TD's step coefficients over _dt", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMethodDef Diff_methods[] = {
    {"update", (PyCFunction)(void (*)(void))Diff_update, METH_FASTCALL,
     "update(r, dt) -> v2: feed the input r held over dt"},
    {"reset", (PyCFunction)Diff_reset, METH_NOARGS, "v1 = None, v2 = 0"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject DiffType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "controllers.hydraulic._law.Diff",
    .tp_basicsize = sizeof(Diff),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Diff(td, wt): a TrackingDifferentiator (td true) or a BackwardDifference",
    .tp_new = Diff_new,
    .tp_methods = Diff_methods,
    .tp_getset = Diff_getset,
};

typedef struct {
    PyObject_HEAD
    double k1, k2, k3, bm_spread, delta_b, k2r_max, bm_hat, a1m, a2m;
    double Vh, A1, A2, L, Ci, Ps, Pr, dp_reg, nbm, kbm;  /* Backstepping._mo */
    Diff *d[4];                                          /* _td_vel, _td_r, _td_a, _td_b */
    int has_last;
    double last[8];
} Core;

static PyObject **last_keys;
static const char *const LAST_NAMES[] = {"e1", "v_hat", "PL", "alpha", "beta", "e2", "e3", "u_raw"};
#define N_LAST 8

/* seq[i] as a double */
static int item(PyObject *seq, Py_ssize_t i, double *out) {
    if ((PyTuple_CheckExact(seq) && i < PyTuple_GET_SIZE(seq)))
        return py_double(PyTuple_GET_ITEM(seq, i), out);
    PyObject *o = PySequence_GetItem(seq, i);
    if (o == NULL) return -1;
    int rc = py_double(o, out);
    Py_DECREF(o);
    return rc;
}

/* laws._orifice */
static int orifice(double dp, double dp_reg, double *out) {
    return py_div(dp, sqrt(sqrt(dp * dp + dp_reg * dp_reg)), out);
}

/* Backstepping.step: step(measurement, reference_sample, dt) -> u */
static PyObject *Core_step(Core *c, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "step(measurement, reference_sample, dt) takes 3 arguments, "
                     "%zd given", nargs);
        return NULL;
    }
    double y, P1, P2, r, dt;
    if (item(args[0], 0, &y) < 0 || item(args[0], 1, &P1) < 0 || item(args[0], 2, &P2) < 0
        || item(args[1], 0, &r) < 0 || py_double(args[2], &dt) < 0)
        return NULL;
    double x2 = 0.0, vr = 0.0, va = 0.0, vb = 0.0, t = 0.0;
    if (diff_update(c->d[0], y, dt, &x2) < 0) return NULL;
    double x3 = c->a1m * P1 - c->a2m * P2;
    double e1 = y - r;
    if (diff_update(c->d[1], r, dt, &vr) < 0) return NULL;
    double alpha = vr - c->k1 * e1;
    double e2 = x2 - alpha;
    if (py_ipow(c->bm_spread, 2.0, &t) < 0 || py_div(t * x2 * x2, 4.0 * c->delta_b, &t) < 0) return NULL;
    double k2r = py_min(t, c->k2r_max);
    if (diff_update(c->d[2], alpha, dt, &va) < 0) return NULL;
    double beta = -e1 - c->k2 * e2 + c->bm_hat * x2 + va - k2r * e2;
    double e3 = x3 - beta;
    double V1 = c->Vh + c->A1 * y;
    double V2 = c->Vh + c->A2 * (c->L - y);
    double leak = c->Ci * (P1 - P2), f1 = 0.0, f2 = 0.0;
    if (py_div(c->A1 * (c->A1 * x2 + leak), V1, &f1) < 0 || py_div(c->A2 * (c->A2 * x2 + leak), V2, &f2) < 0)
        return NULL;
    double f = c->nbm * (f1 + f2);
    if (diff_update(c->d[3], beta, dt, &vb) < 0) return NULL;
    double num = -e2 - c->k3 * e3 + vb - f, d1, d2, R1 = 0.0, R2 = 0.0, g1 = 0.0, g2 = 0.0;
    if (num >= 0.0) {
        d1 = c->Ps - P1;
        d2 = P2 - c->Pr;
    } else {
        d1 = P1 - c->Pr;
        d2 = c->Ps - P2;
    }
    if (orifice(d1, c->dp_reg, &R1) < 0 || orifice(d2, c->dp_reg, &R2) < 0
        || py_div(c->A1 * R1, V1, &g1) < 0 || py_div(c->A2 * R2, V2, &g2) < 0)
        return NULL;
    double den = c->kbm * (g1 + g2), u = 0.0;
    if (py_div(num, py_max(den, 1e-12), &u) < 0) return NULL;
    double last[N_LAST] = {e1, x2, x3, alpha, beta, e2, e3, u};
    memcpy(c->last, last, sizeof last);
    c->has_last = 1;
    return PyFloat_FromDouble(u);
}

static PyObject *Core_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Core *c = (Core *)type->tp_alloc(type, 0);
    if (c == NULL) return NULL;
    if (!PyArg_ParseTuple(args, "(ddddddddd)(dddddddddd)(O!O!O!O!):Core", &c->k1, &c->k2, &c->k3,
                          &c->bm_spread, &c->delta_b, &c->k2r_max, &c->bm_hat, &c->a1m, &c->a2m,
                          &c->Vh, &c->A1, &c->A2, &c->L, &c->Ci, &c->Ps, &c->Pr, &c->dp_reg,
                          &c->nbm, &c->kbm, &DiffType, &c->d[0], &DiffType, &c->d[1],
                          &DiffType, &c->d[2], &DiffType, &c->d[3])) {
        memset(c->d, 0, sizeof c->d);
        Py_DECREF(c);
        return NULL;
    }
    for (int i = 0; i < 4; i++) Py_INCREF(c->d[i]);
    return (PyObject *)c;
}

static void Core_dealloc(Core *c) {
    for (int i = 0; i < 4; i++) Py_XDECREF(c->d[i]);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

static PyObject *get_last(Core *c, void *closure) {
    return py_last(c->has_last, last_keys, c->last, N_LAST);
}
static int set_last(Core *c, PyObject *v, void *closure) {
    return py_clear_last(v, &c->has_last, "hydraulic");
}

static PyGetSetDef Core_getset[] = {
    {"last", (getter)get_last, (setter)set_last, "the last step's values (a new dict)", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMethodDef Core_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Core_step, METH_FASTCALL,
     "step(measurement, reference_sample, dt) -> u: Backstepping.step"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "controllers.hydraulic._law.Core",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Core((k1, k2, k3, bm_spread, delta_b, k2r_max, bm_hat, a1m, a2m), Backstepping._mo, "
              "(td_vel, td_r, td_a, td_b))",
    .tp_new = Core_new,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_methods = Core_methods,
    .tp_getset = Core_getset,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_law", "The servo valve board's backstepping laws in C.", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__law(void) {
    last_keys = py_keys(LAST_NAMES, N_LAST);
    if (last_keys == NULL) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    /* each readies its type and adds it under its own name */
    if (PyModule_AddType(m, &DiffType) < 0 || PyModule_AddType(m, &CoreType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
