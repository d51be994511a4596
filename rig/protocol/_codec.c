/* The codec's common case (rig/protocol/codec.py) in C: one message layout, compiled.
 *
 * Optional: without a compiler the codec runs in Python only.  Python is the reference:
 * whenever a call is not the common case (a mapping that is not a dict, a signal the frame
 * lacks, a value that is neither int nor float, one outside its range or NaN, a counter
 * that is no int, another length) this returns None and the Python codec does the call,
 * so the errors, the saturation and its counts stay in one place.  The common case gives
 * the same bits: the same double operations in the same order (built with
 * -ffp-contract=off), round-half-even as Python's round(), and the CRC table the Python
 * module computes.  tests/test_protocol_codec.py compares the two.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#define MAX_BYTES 8
#define EXACT (9007199254740992.0) /* 2^53: an int beyond it is left to Python */

typedef struct {
    PyObject *name;
    int start;
    uint64_t mask;
    double scale, offset, lo, hi;
    PyObject *dflt;
} EncSig;

typedef struct {
    PyObject *name;
    int start;
    uint64_t mask, half;
    int raw; /* the raw integer, no scaling */
    double scale, offset;
} DecSig;

typedef struct {
    PyObject_HEAD
    Py_ssize_t length, n_enc, n_dec;
    EncSig *enc;
    DecSig *dec;
    PyObject *known;   /* frozenset of every signal name */
    PyObject *counter; /* "Counter", or NULL without E2E */
    long long modulus;
    int crc_init, xorout;
    unsigned char table[256];
    /* the Python codec's encode and decode, called where this is not the common case (they
     * reach the codec, which holds this layout's methods: a cycle, hence the GC support) */
    PyObject *enc_fb, *dec_fb;
} Layout;

static int Layout_traverse(Layout *s, visitproc visit, void *arg) {
    Py_VISIT(s->enc_fb);
    Py_VISIT(s->dec_fb);
    return 0;
}

static int Layout_clear(Layout *s) {
    Py_CLEAR(s->enc_fb);
    Py_CLEAR(s->dec_fb);
    return 0;
}

static void Layout_dealloc(Layout *s) {
    PyObject_GC_UnTrack(s);
    Layout_clear(s);
    for (Py_ssize_t i = 0; i < s->n_enc; i++) {
        Py_XDECREF(s->enc[i].name);
        Py_XDECREF(s->enc[i].dflt);
    }
    for (Py_ssize_t i = 0; i < s->n_dec; i++) Py_XDECREF(s->dec[i].name);
    PyMem_Free(s->enc);
    PyMem_Free(s->dec);
    Py_XDECREF(s->known);
    Py_XDECREF(s->counter);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static int check_bits(int start, uint64_t mask) {
    /* within the 8 bytes, at most 53 bits: every raw value is an exact double */
    if (start < 0 || mask == 0 || mask > ((1ULL << 53) - 1) || (mask & (mask + 1)) != 0) return -1;
    int bits = 0;
    for (uint64_t m = mask; m; m >>= 1) bits++;
    return start + bits <= 64 ? 0 : -1;
}

/* Layout(length, enc_rows, dec_rows, known, counter_name | None, modulus, crc_table | None,
 *        crc_init, xorout); rows as codec._build's tables */
static PyObject *Layout_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    Py_ssize_t length;
    long long modulus;
    int crc_init, xorout;
    PyObject *enc_rows, *dec_rows, *known, *counter, *table;
    if (!PyArg_ParseTuple(args, "nO!O!O!OLOii:Layout", &length, &PyList_Type, &enc_rows, &PyList_Type,
                          &dec_rows, &PyFrozenSet_Type, &known, &counter, &modulus, &table, &crc_init,
                          &xorout))
        return NULL;
    if (length < 1 || length > MAX_BYTES) {
        PyErr_SetString(PyExc_ValueError, "a compiled layout has 1 to 8 bytes");
        return NULL;
    }
    Layout *s = (Layout *)type->tp_alloc(type, 0);
    if (s == NULL) return NULL;
    s->length = length;
    s->modulus = modulus;
    s->crc_init = crc_init;
    s->xorout = xorout;
    Py_INCREF(known);
    s->known = known;
    if (counter != Py_None) {
        if (!PyUnicode_Check(counter) || !PyBytes_Check(table) || PyBytes_GET_SIZE(table) != 256 ||
            modulus < 1 || length < 2) {
            PyErr_SetString(PyExc_ValueError, "E2E needs a counter name, a 256-byte CRC table, a modulus");
            goto fail;
        }
        Py_INCREF(counter);
        s->counter = counter;
        memcpy(s->table, PyBytes_AS_STRING(table), 256);
    }
    Py_ssize_t ne = PyList_GET_SIZE(enc_rows), nd = PyList_GET_SIZE(dec_rows);
    s->enc = PyMem_Calloc(ne ? ne : 1, sizeof(EncSig));
    s->dec = PyMem_Calloc(nd ? nd : 1, sizeof(DecSig));
    if (s->enc == NULL || s->dec == NULL) {
        PyErr_NoMemory();
        goto fail;
    }
    for (Py_ssize_t i = 0; i < ne; i++) {
        EncSig *e = &s->enc[i];
        PyObject *name, *dflt;
        unsigned long long mask;
        if (!PyArg_ParseTuple(PyList_GET_ITEM(enc_rows, i), "UiKddddO!:encode row", &name, &e->start,
                              &mask, &e->scale, &e->offset, &e->lo, &e->hi, &PyFloat_Type, &dflt))
            goto fail;
        e->mask = mask;
        if (check_bits(e->start, e->mask) < 0 || e->scale == 0.0) {
            PyErr_Format(PyExc_ValueError, "signal %U cannot be compiled", name);
            goto fail;
        }
        Py_INCREF(name);
        Py_INCREF(dflt);
        e->name = name;
        e->dflt = dflt;
        s->n_enc = i + 1;
    }
    for (Py_ssize_t i = 0; i < nd; i++) {
        DecSig *d = &s->dec[i];
        PyObject *name, *scale;
        unsigned long long mask, half;
        if (!PyArg_ParseTuple(PyList_GET_ITEM(dec_rows, i), "UiKKOd:decode row", &name, &d->start, &mask,
                              &half, &scale, &d->offset))
            goto fail;
        d->mask = mask;
        d->half = half;
        if (check_bits(d->start, d->mask) < 0 || (d->half && d->half != (d->mask >> 1) + 1)) {
            PyErr_Format(PyExc_ValueError, "signal %U cannot be compiled", name);
            goto fail;
        }
        d->raw = scale == Py_None;
        if (!d->raw) {
            d->scale = PyFloat_AsDouble(scale);
            if (d->scale == -1.0 && PyErr_Occurred()) goto fail;
        }
        Py_INCREF(name);
        d->name = name;
        s->n_dec = i + 1;
    }
    return (PyObject *)s;
fail:
    Py_DECREF(s);
    return NULL;
}

/* the value as a double, or -1 with no error set: not the common case */
static int as_double(PyObject *x, double *out) {
    if (PyFloat_CheckExact(x)) {
        *out = PyFloat_AS_DOUBLE(x);
        return 0;
    }
    if (PyLong_Check(x)) { /* int and bool */
        int overflow;
        long long v = PyLong_AsLongLongAndOverflow(x, &overflow);
        if (overflow || (v == -1 && PyErr_Occurred())) {
            PyErr_Clear();
            return -1;
        }
        if ((double)v > EXACT || (double)v < -EXACT) return -1;
        *out = (double)v;
        return 0;
    }
    return -1;
}

/* the common case's bytes, or None (a new reference either way), or NULL with an error */
static PyObject *encode_common(Layout *s, PyObject *values, PyObject *counter) {
    if (!PyDict_CheckExact(values)) Py_RETURN_NONE;
    Py_ssize_t pos = 0;
    PyObject *key, *val;
    while (PyDict_Next(values, &pos, &key, &val)) {
        int has = PySet_Contains(s->known, key);
        if (has != 1) { /* a signal the frame lacks, or an unhashable key */
            PyErr_Clear();
            Py_RETURN_NONE;
        }
    }
    uint64_t word = 0;
    for (Py_ssize_t i = 0; i < s->n_enc; i++) {
        const EncSig *e = &s->enc[i];
        PyObject *x = PyDict_GetItemWithError(values, e->name);
        double v;
        if (x == NULL) {
            if (PyErr_Occurred()) return NULL;
            x = e->dflt;
        }
        if (as_double(x, &v) < 0 || !(e->lo <= v && v <= e->hi)) Py_RETURN_NONE; /* NaN too */
        double r = nearbyint((v - e->offset) / e->scale); /* round half to even, as round() */
        word |= ((uint64_t)(int64_t)r & e->mask) << e->start;
    }
    unsigned char buf[MAX_BYTES];
    if (s->counter != NULL) {
        PyObject *c = counter;
        if (c == Py_None) {
            c = PyDict_GetItemWithError(values, s->counter);
            if (c == NULL && PyErr_Occurred()) return NULL;
        }
        long long k = 0;
        if (c != NULL) {
            if (!PyLong_Check(c)) Py_RETURN_NONE;
            int overflow;
            k = PyLong_AsLongLongAndOverflow(c, &overflow);
            if (overflow || (k == -1 && PyErr_Occurred())) {
                PyErr_Clear();
                Py_RETURN_NONE;
            }
        }
        k %= s->modulus;
        if (k < 0) k += s->modulus; /* Python's %: the sign of the divisor */
        word |= (uint64_t)k << 8;
    }
    for (Py_ssize_t i = 0; i < s->length; i++) buf[i] = (unsigned char)(word >> (8 * i));
    if (s->counter != NULL) {
        unsigned c = (unsigned)s->crc_init;
        for (Py_ssize_t i = 1; i < s->length; i++) c = s->table[(c ^ buf[i]) & 0xFF];
        buf[0] |= (unsigned char)(c ^ (unsigned)s->xorout);
    }
    return PyBytes_FromStringAndSize((const char *)buf, s->length);
}

static PyObject *Layout_encode(Layout *s, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs < 1 || nargs > 2) {
        PyErr_SetString(PyExc_TypeError, "encode(values, counter=None)");
        return NULL;
    }
    return encode_common(s, args[0], nargs > 1 ? args[1] : Py_None);
}

/* encode_or_fallback(values, counter=None): the common case, else the Python codec's encode */
static PyObject *Layout_encode_or_fallback(Layout *s, PyObject *const *args, Py_ssize_t nargs,
                                           PyObject *kwnames) {
    PyObject *values = NULL, *counter = Py_None;
    Py_ssize_t nkw = kwnames ? PyTuple_GET_SIZE(kwnames) : 0;
    if (nargs >= 1) values = args[0];
    if (nargs == 2) counter = args[1];
    for (Py_ssize_t i = 0; i < nkw; i++) {
        PyObject *key = PyTuple_GET_ITEM(kwnames, i);
        if (PyUnicode_CompareWithASCIIString(key, "counter") == 0 && nargs < 2) {
            counter = args[nargs + i];
        } else if (PyUnicode_CompareWithASCIIString(key, "values") == 0 && nargs < 1) {
            values = args[nargs + i];
        } else {
            PyErr_Format(PyExc_TypeError, "encode() got an unexpected keyword argument %R", key);
            return NULL;
        }
    }
    if (values == NULL || nargs > 2) {
        PyErr_SetString(PyExc_TypeError, "encode(values, counter=None)");
        return NULL;
    }
    PyObject *out = encode_common(s, values, counter);
    if (out != Py_None || s->enc_fb == NULL) return out;
    Py_DECREF(out);
    PyObject *call[2] = {values, counter};
    return PyObject_Vectorcall(s->enc_fb, call, 2, NULL);
}

static PyObject *decode_common(Layout *s, PyObject *data);

/* decode_or_fallback(data): the common case, else the Python codec's decode */
static PyObject *Layout_decode_or_fallback(Layout *s, PyObject *data) {
    PyObject *out = decode_common(s, data);
    if (out != Py_None || s->dec_fb == NULL) return out;
    Py_DECREF(out);
    return PyObject_CallOneArg(s->dec_fb, data);
}

/* fall_back_to(encode, decode): what *_or_fallback call outside the common case */
static PyObject *Layout_fall_back_to(Layout *s, PyObject *args) {
    PyObject *enc, *dec;
    if (!PyArg_ParseTuple(args, "OO:fall_back_to", &enc, &dec)) return NULL;
    if (!PyCallable_Check(enc) || !PyCallable_Check(dec)) {
        PyErr_SetString(PyExc_TypeError, "fall_back_to(encode, decode) takes two callables");
        return NULL;
    }
    Py_INCREF(enc);
    Py_INCREF(dec);
    Py_XSETREF(s->enc_fb, enc);
    Py_XSETREF(s->dec_fb, dec);
    Py_RETURN_NONE;
}

static PyObject *Layout_decode(Layout *s, PyObject *data) { return decode_common(s, data); }

static PyObject *decode_common(Layout *s, PyObject *data) {
    const unsigned char *p;
    Py_ssize_t n;
    if (PyBytes_Check(data)) {
        p = (const unsigned char *)PyBytes_AS_STRING(data);
        n = PyBytes_GET_SIZE(data);
    } else if (PyByteArray_Check(data)) {
        p = (const unsigned char *)PyByteArray_AS_STRING(data);
        n = PyByteArray_GET_SIZE(data);
    } else {
        Py_RETURN_NONE;
    }
    if (n != s->length) Py_RETURN_NONE;
    uint64_t word = 0;
    for (Py_ssize_t i = 0; i < n; i++) word |= (uint64_t)p[i] << (8 * i);
    PyObject *out = PyDict_New();
    if (out == NULL) return NULL;
    for (Py_ssize_t i = 0; i < s->n_dec; i++) {
        const DecSig *d = &s->dec[i];
        uint64_t u = (word >> d->start) & d->mask;
        int64_t raw = d->half ? (int64_t)(u ^ d->half) - (int64_t)d->half : (int64_t)u;
        PyObject *v;
        if (d->raw) {
            v = PyLong_FromLongLong(raw);
        } else {
            double f = (double)raw * d->scale;
            if (d->offset != 0.0) f = f + d->offset;
            v = PyFloat_FromDouble(f);
        }
        if (v == NULL || PyDict_SetItem(out, d->name, v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(v);
    }
    return out;
}

/* crc(table, state, xorout, length, data): e2e.crc_function's CRC, byte-wise */
static PyObject *crc(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 5 || !PyBytes_Check(args[0]) || PyBytes_GET_SIZE(args[0]) != 256) {
        PyErr_SetString(PyExc_TypeError, "crc(table: 256 bytes, state, xorout, length, data)");
        return NULL;
    }
    long state = PyLong_AsLong(args[1]), xorout = PyLong_AsLong(args[2]);
    Py_ssize_t length = PyLong_AsSsize_t(args[3]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer view;
    if (PyObject_GetBuffer(args[4], &view, PyBUF_SIMPLE) < 0) return NULL;
    if (view.len != length) {
        PyBuffer_Release(&view);
        PyErr_Format(PyExc_ValueError, "a CRC of %zd-byte frames given %zd bytes", length, view.len);
        return NULL;
    }
    const unsigned char *t = (const unsigned char *)PyBytes_AS_STRING(args[0]);
    const unsigned char *p = view.buf;
    unsigned c = (unsigned)state & 0xFF;
    for (Py_ssize_t i = 1; i < view.len; i++) c = t[(c ^ p[i]) & 0xFF];
    PyBuffer_Release(&view);
    return PyLong_FromLong((long)((c ^ (unsigned)xorout) & 0xFF));
}

static PyMethodDef module_methods[] = {
    {"crc", (PyCFunction)(void (*)(void))crc, METH_FASTCALL,
     "crc(table, state, xorout, length, data) -> the E2E CRC of data (byte 0 skipped)"},
    {NULL, NULL, 0, NULL},
};

static PyMethodDef Layout_methods[] = {
    {"encode", (PyCFunction)(void (*)(void))Layout_encode, METH_FASTCALL,
     "encode(values, counter=None) -> bytes, or None: not the common case (the Python codec does it)"},
    {"decode", (PyCFunction)Layout_decode, METH_O,
     "decode(data) -> {signal: value}, or None: not the common case"},
    {"encode_or_fallback", (PyCFunction)(void (*)(void))Layout_encode_or_fallback,
     METH_FASTCALL | METH_KEYWORDS,
     "encode_or_fallback(values, counter=None) -> bytes: the common case, else fall_back_to's encode"},
    {"decode_or_fallback", (PyCFunction)Layout_decode_or_fallback, METH_O,
     "decode_or_fallback(data) -> {signal: value}: the common case, else fall_back_to's decode"},
    {"fall_back_to", (PyCFunction)Layout_fall_back_to, METH_VARARGS,
     "fall_back_to(encode, decode): the Python codec's pair, for everything but the common case"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LayoutType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rig.protocol._codec.Layout",
    .tp_basicsize = sizeof(Layout),
    .tp_dealloc = (destructor)Layout_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_traverse = (traverseproc)Layout_traverse,
    .tp_clear = (inquiry)Layout_clear,
    .tp_doc = "Layout(length, enc_rows, dec_rows, known, counter, modulus, crc_table, crc_init, xorout)",
    .tp_new = Layout_new,
    .tp_methods = Layout_methods,
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_codec", "The codec's common case in C.", -1, module_methods, NULL, NULL, NULL,
    NULL,
};

PyMODINIT_FUNC PyInit__codec(void) {
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddType(m, &LayoutType) < 0) {  /* readies the type, adds it under its own name */
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
