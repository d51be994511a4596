/* The servo valve board's per-tick stepper (firmware_sim/hydraulic/plant.py) in C.
 *
 * Optional: without a compiler HydraulicPlant runs the same stepper in Python.  The two
 * give the same bits: the same IEEE double operations in the same order (no FMA: built
 * with -ffp-contract=off), libm's sqrt and tanh as Python's math module calls them, and a
 * zero divisor raises ZeroDivisionError as Python's float division does.
 * tests/test_plant_hydraulic.py compares them state for state.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

typedef struct {
    PyObject_HEAD
    /* make_rates' constants, in plant._rate_constants' order */
    double m, A1, A2, b, Vh, beta, Ps, Pr, Ci, L, kq, d02, Fc, vc, F_load;
    /* the sub-step and the spool's exact half-step and full-step transitions */
    double h, a11, a12, a21, a22, b11, b12, b21, b22;
    long substeps;
} Stepper;

static int divide(double num, double den, double *out) {
    if (den == 0.0) {
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    *out = num / den;
    return 0;
}

/* plant.make_rates' rates(): (dxp, dvp, dP1, dP2) */
static int rates(const Stepper *s, double xp, double vp, double P1, double P2, double xv,
                 double fd, double k[4]) {
    double d1, d2, Q1, Q2, dP1, dP2, c1, c2, t;
    if (xv >= 0.0) {
        d1 = s->Ps - P1;
        d2 = P2 - s->Pr;
    } else {
        d1 = P1 - s->Pr;
        d2 = s->Ps - P2;
    }
    double q = s->kq * xv;
    if (divide(q * d1, sqrt(sqrt(d1 * d1 + s->d02)), &Q1) < 0) return -1;
    if (divide(q * d2, sqrt(sqrt(d2 * d2 + s->d02)), &Q2) < 0) return -1;
    double leak = s->Ci * (P1 - P2);
    if (divide(s->beta, s->Vh + s->A1 * xp, &c1) < 0) return -1;
    if (divide(s->beta, s->Vh + s->A2 * (s->L - xp), &c2) < 0) return -1;
    dP1 = c1 * (Q1 - s->A1 * vp - leak);
    dP2 = c2 * (s->A2 * vp + leak - Q2);
    if ((P1 >= s->Ps && dP1 > 0.0) || (P1 <= s->Pr && dP1 < 0.0)) dP1 = 0.0;
    if ((P2 >= s->Ps && dP2 > 0.0) || (P2 <= s->Pr && dP2 < 0.0)) dP2 = 0.0;
    double force = s->A1 * P1 - s->A2 * P2 - s->b * vp - s->F_load - fd;
    if (s->Fc != 0.0) {  /* Python's `if Fc:` (NaN is true there too) */
        if (divide(vp, s->vc, &t) < 0) return -1;
        force -= s->Fc * tanh(t);
    }
    k[0] = vp;
    k[2] = dP1;
    k[3] = dP2;
    if ((xp <= 0.0 && vp <= 0.0 && force < 0.0) || (xp >= s->L && vp >= 0.0 && force > 0.0)) {
        k[1] = 0.0;
        return 0;
    }
    return divide(force, s->m, &k[1]);
}

static PyObject *Stepper_step(Stepper *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "step(x, u, fd) takes 3 arguments, %zd given", nargs);
        return NULL;
    }
    PyObject *x = args[0];
    if (!PyTuple_Check(x) || PyTuple_GET_SIZE(x) != 6) {
        PyErr_SetString(PyExc_ValueError, "hydraulic state needs a tuple of 6 values");
        return NULL;
    }
    double v[6];
    for (int i = 0; i < 6; i++) {
        v[i] = PyFloat_AsDouble(PyTuple_GET_ITEM(x, i));
        if (v[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    double u = PyFloat_AsDouble(args[1]);
    if (u == -1.0 && PyErr_Occurred()) return NULL;
    double fd = PyFloat_AsDouble(args[2]);
    if (fd == -1.0 && PyErr_Occurred()) return NULL;

    double xp = v[0], vp = v[1], P1 = v[2], P2 = v[3], xv = v[4], xvd = v[5];
    const double h = s->h, h2 = 0.5 * h, h6 = h / 6.0, L = s->L, Ps = s->Ps, Pr = s->Pr;
    double k1[4], k2[4], k3[4], k4[4];
    double y = xv - u;  /* spool deviation from its held target: linear, solved exactly */
    for (long n = 0; n < s->substeps; n++) {
        double xv_mid = u + s->a11 * y + s->a12 * xvd;
        double y2 = s->b11 * y + s->b12 * xvd;
        xvd = s->b21 * y + s->b22 * xvd;
        y = y2;
        double xv_end = u + y;
        if (rates(s, xp, vp, P1, P2, xv, fd, k1) < 0) return NULL;
        if (rates(s, xp + h2 * k1[0], vp + h2 * k1[1], P1 + h2 * k1[2], P2 + h2 * k1[3], xv_mid,
                  fd, k2) < 0) return NULL;
        if (rates(s, xp + h2 * k2[0], vp + h2 * k2[1], P1 + h2 * k2[2], P2 + h2 * k2[3], xv_mid,
                  fd, k3) < 0) return NULL;
        if (rates(s, xp + h * k3[0], vp + h * k3[1], P1 + h * k3[2], P2 + h * k3[3], xv_end,
                  fd, k4) < 0) return NULL;
        xp += h6 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0]);
        vp += h6 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1]);
        P1 += h6 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2]);
        P2 += h6 * (k1[3] + 2.0 * (k2[3] + k3[3]) + k4[3]);
        xv = xv_end;
        if (xp <= 0.0) {
            xp = 0.0;
            if (vp < 0.0) vp = 0.0;
        } else if (xp >= L) {
            xp = L;
            if (vp > 0.0) vp = 0.0;
        }
        P1 = P1 < Pr ? Pr : (P1 > Ps ? Ps : P1);
        P2 = P2 < Pr ? Pr : (P2 > Ps ? Ps : P2);
    }
    return Py_BuildValue("(dddddd)", xp, vp, P1, P2, xv, xvd);
}

static PyObject *Stepper_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Stepper *s = (Stepper *)type->tp_alloc(type, 0);
    if (s == NULL) return NULL;
    if (!PyArg_ParseTuple(args, "(ddddddddddddddd)(ddddddddd)l:Stepper",
                          &s->m, &s->A1, &s->A2, &s->b, &s->Vh, &s->beta, &s->Ps, &s->Pr, &s->Ci,
                          &s->L, &s->kq, &s->d02, &s->Fc, &s->vc, &s->F_load,
                          &s->h, &s->a11, &s->a12, &s->a21, &s->a22,
                          &s->b11, &s->b12, &s->b21, &s->b22, &s->substeps)) {
        Py_DECREF(s);
        return NULL;
    }
    if (s->substeps < 1) {
        PyErr_SetString(PyExc_ValueError, "substeps must be >= 1");
        Py_DECREF(s);
        return NULL;
    }
    return (PyObject *)s;
}

static PyMethodDef Stepper_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Stepper_step, METH_FASTCALL,
     "step(x, u, fd) -> the state one tick later (u and fd held)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_sim.hydraulic._stepper.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Stepper(rate_constants, (h, half..., full...), substeps)",
    .tp_new = Stepper_new,
    .tp_methods = Stepper_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_stepper", "The servo valve board's per-tick stepper in C.", -1, NULL,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__stepper(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddType(m, &StepperType) < 0) {  /* readies the type, adds it under its own name */
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
