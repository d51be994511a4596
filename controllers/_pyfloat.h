/* Python's float arithmetic in C, for the laws' C cores (controllers/gyro/_law.c and its kin).
 *
 * The cores give the Python laws' bits: the same IEEE double operations in the same order
 * (built with -ffp-contract=off: no FMA), and where Python does more than one operation these
 * helpers do what CPython 3.11 does: float ** (float_pow: its special cases, then libm pow,
 * OverflowError on overflow), math.exp (libm exp, OverflowError on overflow), float division
 * (ZeroDivisionError), min(a, b) and max(a, b) (the first of equals, NaN as CPython compares).
 */
#ifndef CONTROLLERS_PYFLOAT_H
#define CONTROLLERS_PYFLOAT_H

#include <Python.h>
#include <errno.h>
#include <math.h>

/* min(a, b) and max(a, b): b replaces a only if it compares below (above) it */
static inline double py_min(double a, double b) { return b < a ? b : a; }
static inline double py_max(double a, double b) { return b > a ? b : a; }

static inline int py_div(double num, double den, double *out) {
    if (den == 0.0) {
        PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");
        return -1;
    }
    *out = num / den;
    return 0;
}

/* libm's pow, called: compilers turn pow(x, 2.0) into x * x, which is not always its bits */
static double (*volatile libm_pow)(double, double) = pow;

/* v ** w for a finite, non-zero integral w (what the laws raise to: 2, 3), as float_pow */
static inline int py_ipow(double v, double w, double *out) {
    int odd = fmod(fabs(w), 2.0) == 1.0, negate = 0;
    if (isnan(v)) { *out = v; return 0; }
    if (isinf(v)) {
        *out = w > 0.0 ? (odd ? v : fabs(v)) : (odd ? copysign(0.0, v) : 0.0);
        return 0;
    }
    if (v == 0.0) {
        if (w < 0.0) {
            PyErr_SetString(PyExc_ZeroDivisionError, "0.0 cannot be raised to a negative power");
            return -1;
        }
        *out = odd ? v : 0.0;
        return 0;
    }
    if (v < 0.0) {
        v = -v;
        negate = odd;
    }
    if (v == 1.0) { *out = negate ? -1.0 : 1.0; return 0; }
    errno = 0;
    double r = libm_pow(v, w);
    if (errno == 0) {
        if (r == HUGE_VAL || r == -HUGE_VAL) errno = ERANGE;
    } else if (errno == ERANGE && r == 0.0) {
        errno = 0;  /* underflow is not an error */
    }
    if (negate) r = -r;
    if (errno != 0) {
        PyErr_SetFromErrno(errno == ERANGE ? PyExc_OverflowError : PyExc_ValueError);
        return -1;
    }
    *out = r;
    return 0;
}

/* math.exp(x) */
static inline int py_exp(double x, double *out) {
    double r = exp(x);
    if (isinf(r) && isfinite(x)) {
        PyErr_SetString(PyExc_OverflowError, "math range error");
        return -1;
    }
    *out = r;
    return 0;
}

/* a Python number as a double (ints as float() converts them) */
static inline int py_double(PyObject *o, double *out) {
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* a sequence of n numbers into out[] */
static inline int py_doubles(PyObject *seq, Py_ssize_t n, double *out, const char *what) {
    PyObject *fast = PySequence_Fast(seq, what);
    if (fast == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values, got %zd", what, n,
                     PySequence_Fast_GET_SIZE(fast));
        Py_DECREF(fast);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < n; i++) {
        if (py_double(items[i], &out[i]) < 0) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

static inline PyObject *py_list(const double *v, Py_ssize_t n) {
    PyObject *out = PyList_New(n);
    if (out == NULL) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, f);
    }
    return out;
}

/* the n names as interned strings, made once (dict keys) */
static inline PyObject **py_keys(const char *const *names, Py_ssize_t n) {
    PyObject **keys = PyMem_Calloc(n, sizeof(PyObject *));
    if (keys == NULL) return (PyObject **)PyErr_NoMemory();
    for (Py_ssize_t i = 0; i < n; i++) {
        keys[i] = PyUnicode_InternFromString(names[i]);
        if (keys[i] == NULL) return NULL;
    }
    return keys;
}

/* dict(zip(keys, values)) */
static inline PyObject *py_dict(PyObject *const *keys, const double *values, Py_ssize_t n) {
    PyObject *d = _PyDict_NewPresized(n);
    if (d == NULL) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(values[i]);
        if (f == NULL || PyDict_SetItem(d, keys[i], f) < 0) {
            Py_XDECREF(f);
            Py_DECREF(d);
            return NULL;
        }
        Py_DECREF(f);
    }
    return d;
}

/* a setter's v == NULL (del obj.name): AttributeError */
static inline int py_no_delete(PyObject *v, const char *name) {
    if (v == NULL) PyErr_Format(PyExc_AttributeError, "cannot delete %s", name);
    return v == NULL ? -1 : 0;
}

/* a law's `last`: the last step's n values as a new dict, {} before the first (has == 0) */
static inline PyObject *py_last(int has, PyObject *const *keys, const double *values, Py_ssize_t n) {
    return has ? py_dict(keys, values, n) : PyDict_New();
}

/* writing a law's `last`: only {} (its reset), which clears *has */
static inline int py_clear_last(PyObject *v, int *has, const char *law) {
    if (py_no_delete(v, "last") < 0) return -1;
    if (!PyDict_Check(v) || PyDict_GET_SIZE(v) != 0) {
        PyErr_Format(PyExc_ValueError, "%s last: only {} (reset) can be written", law);
        return -1;
    }
    *has = 0;
    return 0;
}

#endif
