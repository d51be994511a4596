/* The gyroscope board's per-tick RK4 stepper (firmware_sim/gyro/plant.py, make_stepper) in C.
 *
 * Optional: without a compiler make_stepper returns the same stepper in Python.  The two
 * give the same bits: the same IEEE double operations in the same order (no FMA: built
 * with -ffp-contract=off).  tests/test_plant_gyro.py compares them state for state.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

typedef struct {
    PyObject_HEAD
    /* make_stepper's locals: stiffness, damping + Coriolis, sub-step and its fractions */
    double kxx, kxy, kyy, cxx, cxy, cyx, cyy, h, h2, h6;
    long substeps;
} Stepper;

static PyObject *Stepper_step(Stepper *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) {
        PyErr_Format(PyExc_TypeError, "step(s, fx, fy) takes 3 arguments, %zd given", nargs);
        return NULL;
    }
    /* any sequence of 4, as Python's unpacking takes it; the board passes a tuple */
    PyObject *st = PySequence_Fast(args[0], "gyro state needs a sequence of 4 values");
    if (st == NULL) return NULL;
    if (PySequence_Fast_GET_SIZE(st) != 4) {
        Py_DECREF(st);
        PyErr_SetString(PyExc_ValueError, "gyro state needs 4 values");
        return NULL;
    }
    double v[4];
    for (int i = 0; i < 4; i++) {
        v[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(st, i));
        if (v[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(st);
            return NULL;
        }
    }
    Py_DECREF(st);
    double fx = PyFloat_AsDouble(args[1]);
    if (fx == -1.0 && PyErr_Occurred()) return NULL;
    double fy = PyFloat_AsDouble(args[2]);
    if (fy == -1.0 && PyErr_Occurred()) return NULL;

    const double kxx = s->kxx, kxy = s->kxy, kyy = s->kyy;
    const double cxx = s->cxx, cxy = s->cxy, cyx = s->cyx, cyy = s->cyy;
    const double h = s->h, h2 = s->h2, h6 = s->h6;
    double qx = v[0], qy = v[1], vx = v[2], vy = v[3];
    for (long n = 0; n < s->substeps; n++) {
        double a1x = fx - kxx * qx - kxy * qy - cxx * vx - cxy * vy;
        double a1y = fy - kxy * qx - kyy * qy - cyx * vx - cyy * vy;
        double px = qx + h2 * vx, py = qy + h2 * vy, ux = vx + h2 * a1x, uy = vy + h2 * a1y;
        double a2x = fx - kxx * px - kxy * py - cxx * ux - cxy * uy;
        double a2y = fy - kxy * px - kyy * py - cyx * ux - cyy * uy;
        px = qx + h2 * ux;
        py = qy + h2 * uy;
        double wx = vx + h2 * a2x, wy = vy + h2 * a2y;
        double a3x = fx - kxx * px - kxy * py - cxx * wx - cxy * wy;
        double a3y = fy - kxy * px - kyy * py - cyx * wx - cyy * wy;
        px = qx + h * wx;
        py = qy + h * wy;
        double zx = vx + h * a3x, zy = vy + h * a3y;
        double a4x = fx - kxx * px - kxy * py - cxx * zx - cxy * zy;
        double a4y = fy - kxy * px - kyy * py - cyx * zx - cyy * zy;
        qx += h6 * (vx + 2.0 * (ux + wx) + zx);
        qy += h6 * (vy + 2.0 * (uy + wy) + zy);
        vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x);
        vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y);
    }
    return Py_BuildValue("(dddd)", qx, qy, vx, vy);
}

static PyObject *Stepper_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Stepper *s = (Stepper *)type->tp_alloc(type, 0);
    if (s == NULL) return NULL;
    if (!PyArg_ParseTuple(args, "(ddddddd)(ddd)l:Stepper", &s->kxx, &s->kxy, &s->kyy, &s->cxx,
                          &s->cxy, &s->cyx, &s->cyy, &s->h, &s->h2, &s->h6, &s->substeps)) {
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
     "step(s, fx, fy) -> the state one tick later (fx and fy held)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "firmware_sim.gyro._stepper.Stepper",
    .tp_basicsize = sizeof(Stepper),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Stepper((kxx, kxy, kyy, cxx, cxy, cyx, cyy), (h, h2, h6), substeps)",
    .tp_new = Stepper_new,
    .tp_methods = Stepper_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_stepper", "The gyroscope board's per-tick stepper in C.", -1, NULL,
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
