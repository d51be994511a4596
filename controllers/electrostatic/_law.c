/* The electrostatic output-feedback law (controllers/electrostatic/observer.py), one tick in C.
 *
 * Optional: without a compiler the laws run in Python, which stays the reference.  Core is
 * BlfOutputFeedback.step's arithmetic (and so QuadOutputFeedback's: the barrier's s = 0)
 * after the low-pass filter and with the output limits lo, hi computed in Python from y.
 * It owns the law's state (theta, rho, xi, Xi, lam, last), which the law exposes.
 * The same bits as Python: see ../_pyfloat.h.  tests/test_law_electrostatic.py compares them.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "../_pyfloat.h"

typedef struct {
    PyObject_HEAD
    double c0, c1, c2, gamma, gamma_rho, ko1, ko2;  /* Gains */
    double ka2, kb2, s, floor;                     /* Barrier, laws.FLOOR */
    double corr[2], beta_nominal, projection;      /* w_c = corr s; estimates' floor */
    double ad[2][2], gd[2][2];                     /* the filters over the tick (set_zoh) */
    /* state */
    double theta[3], rho, xi[2], Xi[4], lam[2];
    int has_xi, has_last;
    double last[10];
} Core;

static PyObject **last_keys;
static const char *const LAST_NAMES[] = {"yd", "y", "z1", "z2", "v", "x2_hat", "a2_hat", "a1_hat",
                                         "beta_hat", "rho_hat"};
#define N_LAST 10

/* BlfOutputFeedback._advance */
static void advance(const Core *c, const double x0, const double x1, double u0, double u1, double out[2]) {
    out[0] = c->ad[0][0] * x0 + c->ad[0][1] * x1 + c->gd[0][0] * u0 + c->gd[0][1] * u1;
    out[1] = c->ad[1][0] * x0 + c->ad[1][1] * x1 + c->gd[1][0] * u0 + c->gd[1][1] * u1;
}

/* step(y, (yd, yd', yd'', ...), dt, lo, hi) -> v */
static PyObject *Core_step(Core *c, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5) {
        PyErr_Format(PyExc_TypeError, "step(y, reference, dt, lo, hi) takes 5 arguments, %zd given",
                     nargs);
        return NULL;
    }
    double y, dt, lo, hi, ref[3];
    if (py_double(args[0], &y) < 0 || py_double(args[2], &dt) < 0 || py_double(args[3], &lo) < 0
        || py_double(args[4], &hi) < 0)
        return NULL;
    PyObject *r = PySequence_Fast(args[1], "electrostatic reference sample");
    if (r == NULL) return NULL;
    if (PySequence_Fast_GET_SIZE(r) < 3) {
        PyErr_SetString(PyExc_ValueError, "electrostatic reference sample: expected (yd, yd', yd'', ...)");
        Py_DECREF(r);
        return NULL;
    }
    for (int i = 0; i < 3; i++) {
        if (py_double(PySequence_Fast_GET_ITEM(r, i), &ref[i]) < 0) {
            Py_DECREF(r);
            return NULL;
        }
    }
    Py_DECREF(r);
    if (!c->has_xi) {  /* X^(0) = (y, 0) */
        c->xi[0] = y;
        c->xi[1] = 0.0;
        c->has_xi = 1;
    }
    double yd = ref[0], dyd = ref[1], ddyd = ref[2];
    double th1 = c->theta[0], th2 = c->theta[1], th3 = c->theta[2], rho = c->rho;
    const double *xi = c->xi, *Xi = c->Xi, *lam = c->lam;
    double ko1 = c->ko1, ko2 = c->ko2, t = 0.0, t2 = 0.0;
    /* psi(y) = -0.5 / (y * y) + 0.5 / ((2.0 - y) ** 2) */
    double ps = 0.0;
    if (py_div(-0.5, y * y, &ps) < 0 || py_ipow(2.0 - y, 2.0, &t) < 0 || py_div(0.5, t, &t) < 0)
        return NULL;
    ps = ps + t;
    double wb1 = Xi[2] - ps, wb2 = Xi[3];
    double z1 = y - yd;
    /* Barrier.terms(z1) */
    double big = z1 > 0.0 ? c->kb2 : c->ka2, zz = z1 * z1;
    double den = py_max(big - c->s * zz, c->floor * big), w_b = 0.0;
    if (py_div(z1, den, &w_b) < 0) return NULL;
    double gz = den * zz * z1, dgz = (3.0 * big - 5.0 * c->s * zz) * zz;
    double alpha = dyd - xi[1] - wb1 * th1 - wb2 * th2 - c->c0 * z1 - c->c1 * gz;
    double z2 = lam[1] - rho * alpha;
    double dg = c->c0 + c->c1 * dgz;
    /* damping_shape(y) = 1.0 / y ** 3 + 1.0 / (2.0 - y) ** 3 */
    double dshape;
    if (py_ipow(y, 3.0, &t) < 0 || py_div(1.0, t, &t) < 0 || py_ipow(2.0 - y, 3.0, &t2) < 0
        || py_div(1.0, t2, &t2) < 0)
        return NULL;
    dshape = t + t2;
    double da_dy = th1 * dshape - dg;
    double s = w_b - rho * z2 * da_dy;
    double wc1 = c->corr[0] * s, wc2 = c->corr[1] * s;
    double tau[3] = {w_b * wb1 - rho * da_dy * wb1 * z2,
                     w_b * wb2 - rho * da_dy * wb2 * z2,
                     w_b * z2 - rho * da_dy * lam[1] * z2};
    double dth[3] = {c->gamma * tau[0], c->gamma * tau[1], c->gamma * tau[2]};
    double drho = -c->gamma_rho * alpha * w_b;
    double dxi2 = -ko2 * xi[0] + ko2 * y + wc2;
    double dXi21 = -ko2 * Xi[0], dXi22 = -ko2 * Xi[1] - (y - 1.0);
    double known = (da_dy * (xi[1] + wb1 * th1 + wb2 * th2 + lam[1] * th3)
                    - dxi2 - th1 * dXi21 - th2 * dXi22 - wb1 * dth[0] - wb2 * dth[1]
                    + dg * dyd + ddyd);
    double v = ko2 * lam[0] + drho * alpha + rho * known - c->c2 * z2 - w_b * th3;
    v = py_min(py_max(v, lo), hi);  /* _Law._clip */
    double rho_floor = 0.0;
    if (py_div(c->projection, c->beta_nominal, &rho_floor) < 0) return NULL;
    double x2_hat = xi[1] + Xi[2] * th1 + Xi[3] * th2 + th3 * lam[1] - th1 * ps;
    double nxi[2], col1[2], col2[2], nlam[2];
    advance(c, xi[0], xi[1], ko1 * y + wc1, ko2 * y + wc2, nxi);
    advance(c, Xi[0], Xi[2], -ps, 0.0, col1);
    advance(c, Xi[1], Xi[3], 0.0, 1.0 - y, col2);
    advance(c, lam[0], lam[1], 0.0, v, nlam);
    double last[N_LAST] = {yd, y, z1, z2, v, x2_hat, th1, th2, th3, rho};
    memcpy(c->xi, nxi, sizeof nxi);
    c->Xi[0] = col1[0];
    c->Xi[1] = col2[0];
    c->Xi[2] = col1[1];
    c->Xi[3] = col2[1];
    memcpy(c->lam, nlam, sizeof nlam);
    c->theta[0] = th1 + dt * dth[0];
    c->theta[1] = th2 + dt * dth[1];
    c->theta[2] = py_max(th3 + dt * dth[2], c->projection * c->beta_nominal);
    c->rho = py_max(rho + dt * drho, rho_floor);
    memcpy(c->last, last, sizeof last);
    c->has_last = 1;
    return PyFloat_FromDouble(v);
}

/* set_zoh(ad, gd): the filters' exp(A0 dt) and its integral (2 x 2 each) */
static PyObject *Core_set_zoh(Core *c, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "set_zoh(ad, gd) takes 2 arguments");
        return NULL;
    }
    double m[2][2][2];
    for (int k = 0; k < 2; k++) {
        PyObject *fast = PySequence_Fast(args[k], "electrostatic filter matrix: 2 rows of 2");
        if (fast == NULL) return NULL;
        int bad = PySequence_Fast_GET_SIZE(fast) != 2;
        for (int i = 0; !bad && i < 2; i++)
            bad = py_doubles(PySequence_Fast_GET_ITEM(fast, i), 2, m[k][i], "electrostatic filter row") < 0;
        Py_DECREF(fast);
        if (bad) {
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "electrostatic filter matrix: 2 rows of 2");
            return NULL;
        }
    }
    memcpy(c->ad, m[0], sizeof c->ad);
    memcpy(c->gd, m[1], sizeof c->gd);
    Py_RETURN_NONE;
}

static PyObject *Core_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Core *c = (Core *)type->tp_alloc(type, 0);
    if (c == NULL) return NULL;
    if (!PyArg_ParseTuple(args, "(ddddddd)(dddd)(dddd):Core", &c->c0, &c->c1, &c->c2, &c->gamma,
                          &c->gamma_rho, &c->ko1, &c->ko2, &c->ka2, &c->kb2, &c->s, &c->floor,
                          &c->corr[0], &c->corr[1], &c->beta_nominal, &c->projection)) {
        Py_DECREF(c);
        return NULL;
    }
    return (PyObject *)c;
}

#define LIST(name, n)                                                                  \
    static PyObject *get_##name(Core *c, void *closure) { return py_list(c->name, n); } \
    static int set_##name(Core *c, PyObject *v, void *closure) {                       \
        double x[n];                                                                   \
        if (py_no_delete(v, #name) < 0 || py_doubles(v, n, x, "electrostatic " #name) < 0) \
            return -1;                                                                 \
        memcpy(c->name, x, sizeof x);                                                  \
        return 0;                                                                      \
    }
LIST(theta, 3)
LIST(Xi, 4)
LIST(lam, 2)

static PyObject *get_xi(Core *c, void *closure) {
    if (!c->has_xi) Py_RETURN_NONE;
    return py_list(c->xi, 2);
}
static int set_xi(Core *c, PyObject *v, void *closure) {
    double x[2];
    if (py_no_delete(v, "xi") < 0) return -1;
    if (v == Py_None) {
        c->has_xi = 0;
        return 0;
    }
    if (py_doubles(v, 2, x, "electrostatic xi") < 0) return -1;
    memcpy(c->xi, x, sizeof x);
    c->has_xi = 1;
    return 0;
}

static PyObject *get_rho(Core *c, void *closure) { return PyFloat_FromDouble(c->rho); }
static int set_rho(Core *c, PyObject *v, void *closure) {
    return py_no_delete(v, "rho") < 0 ? -1 : py_double(v, &c->rho);
}

static PyObject *get_last(Core *c, void *closure) {
    return py_last(c->has_last, last_keys, c->last, N_LAST);
}
static int set_last(Core *c, PyObject *v, void *closure) {
    return py_clear_last(v, &c->has_last, "electrostatic");
}

static PyGetSetDef Core_getset[] = {
    {"theta", (getter)get_theta, (setter)set_theta, "(a2^, a1^, beta^)", NULL},
    {"rho", (getter)get_rho, (setter)set_rho, "rho^, the estimate of 1/beta", NULL},
    {"xi", (getter)get_xi, (setter)set_xi, "the K-filter xi; None before the first step", NULL},
    {"Xi", (getter)get_Xi, (setter)set_Xi, "Xi11, Xi12, Xi21, Xi22", NULL},
    {"lam", (getter)get_lam, (setter)set_lam, "the input filter lambda", NULL},
    {"last", (getter)get_last, (setter)set_last, "the last step's values (a new dict)", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyMethodDef Core_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Core_step, METH_FASTCALL,
     "step(y, reference, dt, lo, hi) -> v: BlfOutputFeedback.step after the filter"},
    {"set_zoh", (PyCFunction)(void (*)(void))Core_set_zoh, METH_FASTCALL,
     "set_zoh(ad, gd): the filters' transition over the tick"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "controllers.electrostatic._law.Core",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Core((c0, c1, c2, gamma, gamma_rho, ko1, ko2), (ka2, kb2, s, floor), "
              "(corr1, corr2, beta_nominal, projection))",
    .tp_new = Core_new,
    .tp_methods = Core_methods,
    .tp_getset = Core_getset,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_law", "The electrostatic output-feedback law in C.", -1,
    NULL, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__law(void) {
    last_keys = py_keys(LAST_NAMES, N_LAST);
    if (last_keys == NULL) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddType(m, &CoreType) < 0) {  /* readies the type, adds it under its own name */
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
