/* The electrostatic board's per-tick stepper (firmware_sim/electrostatic/plant.py, Stepper) in C.
 *
 * Optional: without a compiler Stepper runs its Python step.  The two give the same bits:
 * the same IEEE double operations in the same order (no FMA: built with -ffp-contract=off),
 * libm's sqrt as Python's math.sqrt calls it, the same sub-step count (int() truncation,
 * min with MAX_SUBSTEPS) and contact exits, and the errors Python raises: ZeroDivisionError
 * for a zero divisor, ValueError for sqrt of a negative and int(NaN), OverflowError for
 * int(inf).  tests/test_plant_electrostatic.py compares them tick for tick.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

typedef struct {
    PyObject_HEAD
    /* Coefficients' fields, the tick, and plant.py's MAX_SUBSTEPS and RATE_STEP */
    double ck, cg, cd, ce, lo, hi, dt, max_substeps, rate_step;
} Stepper;

static int divide(double num, double den, double *out) {
    if (den == 0.0) {
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    *out = num / den;
    return 0;
}

/* Stepper.substeps(x1, va2, vb2) as a double: a whole number, or <= 0 where Python's
 * range() would not run */
static int substeps(const Stepper *s, double x1, double va2, double vb2, double *out) {
    double ia, ib, arg, y, n;
    if (divide(1.0, x1, &ia) < 0) return -1;
    if (divide(1.0, 2.0 * s->cg - x1, &ib) < 0) return -1;
    double ia3 = ia * ia * ia, ib3 = ib * ib * ib;
    arg = s->ck + 2.0 * s->ce * (va2 * ia3 + vb2 * ib3);
    if (arg < 0.0) {  /* math.sqrt's domain (NaN passes through there too) */
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    double rate = s->cd * (ia3 + ib3) + sqrt(arg);
    y = s->dt * rate / s->rate_step;
    if (isnan(y)) {
        PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
        return -1;
    }
    if (isinf(y)) {
        PyErr_SetString(PyExc_OverflowError, "cannot convert float infinity to integer");
        return -1;
    }
    n = 1.0 + trunc(y);  /* exact where it matters: below MAX_SUBSTEPS, or its sign */
    *out = n < s->max_substeps ? n : s->max_substeps;
    return 0;
}

/* step's acc(x, v) */
static int acc(double x, double v, double off, double ck, double cd, double g2, double a2,
               double b2, double *out) {
    double ia, ib;
    if (divide(1.0, x, &ia) < 0) return -1;
    if (divide(1.0, g2 - x, &ib) < 0) return -1;
    double ia2 = ia * ia, ib2 = ib * ib;
    *out = off - ck * x - cd * (ia2 * ia + ib2 * ib) * v + b2 * ib2 - a2 * ia2;
    return 0;
}

/* Stepper._contact(x) */
static PyObject *contact(const Stepper *s, double x) {
    if (x <= s->lo) return Py_BuildValue("(ddi)", s->lo, 0.0, -1);
    return Py_BuildValue("(ddi)", s->hi, 0.0, 1);
}

static int arg_double(PyObject *o, double *out) {
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static PyObject *Stepper_step(Stepper *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs < 4 || nargs > 5) {
        PyErr_Format(PyExc_TypeError, "step(x1, v1, va, vb, force=0.0) takes 4 or 5 arguments, "
                     "%zd given", nargs);
        return NULL;
    }
    double x1, v1, va, vb, force = 0.0;
    if (arg_double(args[0], &x1) < 0 || arg_double(args[1], &v1) < 0 ||
        arg_double(args[2], &va) < 0 || arg_double(args[3], &vb) < 0 ||
        (nargs == 5 && arg_double(args[4], &force) < 0))
        return NULL;

    const double ck = s->ck, cg = s->cg, cd = s->cd, ce = s->ce, lo = s->lo, hi = s->hi;
    const double g2 = 2.0 * cg;
    const double a2 = ce * va * va, b2 = ce * vb * vb;
    const double off = ck * cg + force;
    double n, h, k1v, k2v, k3v, k4v;
    if (substeps(s, x1, va * va, vb * vb, &n) < 0) return NULL;
    if (divide(s->dt, n, &h) < 0) return NULL;
    const double hh = 0.5 * h;
    const long count = n > 0.0 ? (long)n : 0;  /* range(n) */
    for (long i = 0; i < count; i++) {
        if (acc(x1, v1, off, ck, cd, g2, a2, b2, &k1v) < 0) return NULL;
        double x2 = x1 + hh * v1, v2 = v1 + hh * k1v;
        if (!(lo < x2 && x2 < hi)) return contact(s, x2);
        if (acc(x2, v2, off, ck, cd, g2, a2, b2, &k2v) < 0) return NULL;
        double x3 = x1 + hh * v2, v3 = v1 + hh * k2v;
        if (!(lo < x3 && x3 < hi)) return contact(s, x3);
        if (acc(x3, v3, off, ck, cd, g2, a2, b2, &k3v) < 0) return NULL;
        double x4 = x1 + h * v3, v4 = v1 + h * k3v;
        if (!(lo < x4 && x4 < hi)) return contact(s, x4);
        if (acc(x4, v4, off, ck, cd, g2, a2, b2, &k4v) < 0) return NULL;
        x1 += h / 6.0 * (v1 + 2.0 * v2 + 2.0 * v3 + v4);
        v1 += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        if (!(lo < x1 && x1 < hi)) return contact(s, x1);
    }
    return Py_BuildValue("(ddi)", x1, v1, 0);
}

static PyObject *Stepper_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Stepper *s = (Stepper *)type->tp_alloc(type, 0);
    if (s == NULL) return NULL;
    if (!PyArg_ParseTuple(args, "(dddddd)ddd:Stepper", &s->ck, &s->cg, &s->cd, &s->ce, &s->lo,
                          &s->hi, &s->dt, &s->max_substeps, &s->rate_step)) {
        Py_DECREF(s);
        return NULL;
    }
    return (PyObject *)s;
}

static PyMethodDef Stepper_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Stepper_step, METH_FASTCALL,
     "step(x1, v1, va, vb, force=0.0) -> (x1, v1, contact) one tick later (voltages held)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_sim.electrostatic._stepper.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Stepper((ck, cg, cd, ce, lo, hi), dt, max_substeps, rate_step)",
    .tp_new = Stepper_new,
    .tp_methods = Stepper_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_stepper", "The electrostatic board's per-tick stepper in C.", -1,
    NULL, NULL, NULL, NULL, NULL,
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
