/* The embedded bus's per-frame path in C: the steps of direct.py's and
 * client.py's Python path, without the interpreter's cost per step.  Every
 * part is optional: where this module is not built, or declines a frame, the
 * Python path does the same work.
 *
 * Parser(cls, offset=0.0, min_time=0.0)(channel, buf) -> (messages, used)
 *     The FRAME records at the start of `buf` as `cls` (client.EmbeddedMessage)
 *     objects, filled as can.Message.__init__ fills them (data a bytearray,
 *     empty for a remote frame), times plus `offset` (the bus's epoch offset),
 *     and the bytes the whole records take; a valid record cut at the end is
 *     left.  Every record is checked as messages.frame_ok checks it; anything
 *     else is skipped to the next byte that can start a record, as
 *     messages.split_frames does, each run of skipped bytes counted in
 *     `bad_records` (a run may continue into the next call).  Parser(cls)
 *     raises ValueError unless the fields of `cls` are exactly the slots it
 *     fills, python-can 4's twelve and sof_timestamp: the caller then builds
 *     messages through can.Message.__init__.
 *
 * Receiver(fifo, sock, parser, channel)(timeout) -> list | None | False
 *     Sleep in ppoll() until this node's FIFO or the server's socket is
 *     readable or `timeout` s (None: no limit) have passed; read the FIFO and
 *     parse it, and wait on while that gave no whole frame (a record cut by
 *     the read waits inside for its rest).  The messages (never an empty
 *     list), None on timeout, False when only the socket is readable.
 *
 * Sender(busfd, map, own_fd, own_slot, overruns_at, parser, stamp_at=-1, bitrate=0,
 *        own=True)(msg) -> True | False | tuple | float
 *     One node's send of a plain classic frame (11-bit ID, data, DLC <= 8):
 *     flock(busfd) ... write the record to every member's FIFO ... count it
 *     ... unlock, as DirectPort.send does.  In bitrate timing (`stamp_at`, the
 *     offset of the last send time in the map): the frame joins this node's
 *     TX FIFO first (timeline.TxQueue; a float: full until then, nothing
 *     sent), the send time is stamped as DirectPort._stamp does, and the own
 *     copy (own_fd, marked OWN) is written always, its overrun counted only
 *     with `own`.  A full FIFO (EAGAIN) is its
 *     reader's overrun: counted in the u64 at map[overruns_at + 8 * slot] and
 *     in the total, never waited for.  True when the send is done; False when
 *     it does not take the frame (any other kind, or the member table changed
 *     since set_peers()): nothing written, nothing held, and the caller takes
 *     the Python path; or (time, [(index, errno), ...]) with the lock STILL
 *     HELD when some writes failed otherwise (EPIPE: a dead reader): the
 *     caller deals with those, writes the own copy, counts the frame and
 *     unlocks.
 *
 * Timed(fifo, sock, syncfd, map, stamp_at, parser, channel, bitrate, duration, min_time,
 *       keep_own=False)(timeout) -> list | None | False
 *     A bitrate-timed node's timeline and wait (timeline.View and
 *     client._recv_timed in one): it reads its FIFO, runs the arbitration
 *     and bit timing on every record, takes the bus lock to sync when a
 *     decision is due that the records known cannot settle, and hands out
 *     the frames its filter takes at their end of frame, as messages.  The
 *     same floats as the Python View, bit for bit (tests/test_bus_timed.py);
 *     CAN FD slots come from `duration` (timeline.Timeline.duration).
 *
 * classic_bits(arbitration_id, extended, remote, dlc, data) -> int
 *     The bits a classic (not FD) frame holds the bus for, as
 *     bitlen.frame_bits(...).nominal: SOF to EOF and the 3-bit intermission,
 *     the stuff bits counted on its actual bits (CRC-15 included).  The
 *     bitrate timeline asks it for every frame in every member;
 *     tests/test_bus_fast.py compares it with the Python one.
 *
 * The record layout is wire.HEADER, "<BBBHIdd" (25 bytes, little endian);
 * tests/test_bus_fast.py compares both paths' records byte for byte.
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <errno.h>
#include <math.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <string.h>
#include <sys/file.h>
#include <time.h>
#include <unistd.h>

#if !defined(__BYTE_ORDER__) || __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error "the record layout is little endian; the Python path serves other hosts"
#endif

#define HSIZE 25
#define MAX_PAYLOAD 64
#define MAX_CUT (HSIZE + MAX_PAYLOAD) /* what a parse leaves: less than a whole record */
#define TIME_LIMIT 1e12                 /* messages.TIME_LIMIT */
#define MAX_FRAME_S 1.0                 /* messages.MAX_FRAME_S */
#define KIND_FRAME 1
#define FLAG_EXT 1
#define FLAG_RTR 2
#define FLAG_FD 4
#define FLAG_BRS 8
#define FLAG_ESI 16
#define FLAG_OWN 32
#define OFF_GENERATION 8
#define OFF_FRAMES 16
#define OFF_OVERRUNS 24
#define MAP_MIN 32
#define MAX_SLOTS 64
#define READ_SIZE (1 << 16)
#define TX_QUEUE_LIMIT 256 /* timeline.TX_QUEUE_LIMIT: a node's TX FIFO */
#define MAX_PENDING (MAX_SLOTS * TX_QUEUE_LIMIT) /* timeline.MAX_PENDING */

/* a read lands after the previous read's cut record; used with the GIL held only */
static char read_buf[MAX_CUT + READ_SIZE];

/* -- common ------------------------------------------------------------------ */
static int64_t monotonic_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

/* time.monotonic()'s value for the same instant: CPython divides the ns count */
static double ns_to_s(int64_t ns)
{
    if (ns % 1000000000 == 0)
        return (double)(ns / 1000000000);
    return (double)ns / 1e9;
}

/* a python-can timeout (None, or seconds) as a CLOCK_MONOTONIC deadline in ns (-1: none);
 * -1 with an exception set if it is no number.  Beyond 31 years (or NaN) is no limit. */
static int deadline_of(PyObject *timeout, int64_t *deadline)
{
    *deadline = -1;
    if (timeout == Py_None)
        return 0;
    double t = PyFloat_AsDouble(timeout);
    if (t == -1.0 && PyErr_Occurred())
        return -1;
    if (t < 1e9)
        *deadline = monotonic_ns() + (t > 0 ? (int64_t)(t * 1e9) : 0);
    return 0;
}

/* the deadline of a `__call__(timeout)` of `_fast.<name>`; -1 with an exception set if the
 * call is not one positional timeout or the object was not initialised (`ready` 0) */
static int call_deadline(PyObject *args, PyObject *kwds, const char *name, int ready,
                         int64_t *deadline)
{
    PyObject *timeout;
    if (kwds != NULL && PyDict_GET_SIZE(kwds) > 0) {
        PyErr_Format(PyExc_TypeError, "_fast.%s takes no keyword arguments", name);
        return -1;
    }
    if (!PyArg_UnpackTuple(args, name, 1, 1, &timeout))
        return -1;
    if (!ready) {
        PyErr_Format(PyExc_RuntimeError, "_fast.%s was not initialised", name);
        return -1;
    }
    return deadline_of(timeout, deadline);
}

/* A stop from the terminal (SIGTSTP: Ctrl-Z) waits while this process holds a bus lock
 * (rig/bus/embedded/holding.py): a process stopped holding it would stop every member of
 * the bus. `held` counts the locks held or awaited by every thread; whichever of the
 * handler and the last let_go finds both no lock held and the stop pending takes it. */
static int held = 0;
static int stop_pending = 0;

/* the stop itself: SIGTSTP again at its default action (so that, as the kernel's default
 * does, a process group with no parent in its session to continue it is not stopped), then
 * this handler again once continued */
static void stop_now(void)
{
    int saved = errno;
    struct sigaction dfl, mine;
    memset(&dfl, 0, sizeof dfl);
    dfl.sa_handler = SIG_DFL;
    sigemptyset(&dfl.sa_mask);
    sigset_t tstp, old;
    sigemptyset(&tstp);
    sigaddset(&tstp, SIGTSTP);
    if (sigaction(SIGTSTP, &dfl, &mine) == 0) {
        pthread_sigmask(SIG_UNBLOCK, &tstp, &old); /* blocked inside its own handler */
        raise(SIGTSTP);
        pthread_sigmask(SIG_SETMASK, &old, NULL);
        sigaction(SIGTSTP, &mine, NULL);
    }
    errno = saved;
}

static void on_tstp(int sig)
{
    (void)sig;
    __atomic_store_n(&stop_pending, 1, __ATOMIC_SEQ_CST);
    if (__atomic_load_n(&held, __ATOMIC_SEQ_CST) == 0
            && __atomic_exchange_n(&stop_pending, 0, __ATOMIC_SEQ_CST))
        stop_now();
}

static void hold_lock(void)
{
    __atomic_add_fetch(&held, 1, __ATOMIC_SEQ_CST);
}

static void let_go_lock(void)
{
    if (__atomic_sub_fetch(&held, 1, __ATOMIC_SEQ_CST) == 0
            && __atomic_exchange_n(&stop_pending, 0, __ATOMIC_SEQ_CST))
        stop_now();
}

/* flock; when another node holds it, sleep without the GIL; EINTR runs the
 * signal handlers (PEP 475) */
static int lock_bus(int fd)
{
    hold_lock();
    if (flock(fd, LOCK_EX | LOCK_NB) == 0)
        return 0; /* free: most sends, and releasing the GIL costs more than the lock */
    for (;;) {
        int r;
        Py_BEGIN_ALLOW_THREADS
        r = flock(fd, LOCK_EX);
        Py_END_ALLOW_THREADS
        if (r == 0)
            return 0;
        int err = errno;
        if (err == EINTR && PyErr_CheckSignals() == 0)
            continue;
        if (err != EINTR) {
            errno = err;
            PyErr_SetFromErrno(PyExc_OSError);
        }
        let_go_lock();
        return -1;
    }
}

static void unlock_bus(int fd)
{
    while (flock(fd, LOCK_UN) != 0 && errno == EINTR)
        ;
    let_go_lock();
}

static PyObject *py_hold(PyObject *Py_UNUSED(mod), PyObject *Py_UNUSED(arg))
{
    hold_lock();
    Py_RETURN_NONE;
}

static PyObject *py_let_go(PyObject *Py_UNUSED(mod), PyObject *Py_UNUSED(arg))
{
    let_go_lock();
    Py_RETURN_NONE;
}

/* install on_tstp where SIGTSTP has its default action; True if it is (now) installed */
static PyObject *defer_job_stop(PyObject *Py_UNUSED(mod), PyObject *Py_UNUSED(arg))
{
    struct sigaction now;
    if (sigaction(SIGTSTP, NULL, &now) != 0)
        return PyErr_SetFromErrno(PyExc_OSError);
    if (now.sa_handler == on_tstp)
        Py_RETURN_TRUE;
    if (now.sa_handler != SIG_DFL)
        Py_RETURN_FALSE; /* the program has its own: kept */
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_tstp;
    sa.sa_flags = SA_RESTART;
    sigemptyset(&sa.sa_mask);
    if (sigaction(SIGTSTP, &sa, NULL) != 0)
        return PyErr_SetFromErrno(PyExc_OSError);
    Py_RETURN_TRUE;
}

/* The lock's priority ceiling (rig/bus/embedded/ceiling.py): a thread on the normal
 * scheduler holds the lock at SCHED_FIFO `ceiling_prio`, from before it takes it until it
 * has let go; 0: off, and once SCHED_FIFO was refused (EPERM) */
static int ceiling_prio = 0;

typedef struct { int raised, policy; } Boost;

static void boost_raise(Boost *b)
{
    b->raised = 0;
    if (ceiling_prio <= 0)
        return;
    int policy = sched_getscheduler(0);
    if (policy < 0 || (policy & ~SCHED_RESET_ON_FORK) == SCHED_FIFO
            || (policy & ~SCHED_RESET_ON_FORK) == SCHED_RR)
        return;
    struct sched_param p = {.sched_priority = ceiling_prio};
    int saved = errno;
    if (sched_setscheduler(0, SCHED_FIFO, &p) == 0) {
        b->raised = 1;
        b->policy = policy;
    } else if (errno == EPERM) {
        ceiling_prio = 0;
    }
    errno = saved;
}

static void boost_drop(Boost *b)
{
    if (!b->raised)
        return;
    struct sched_param p = {.sched_priority = 0};
    int saved = errno;
    sched_setscheduler(0, b->policy, &p);
    errno = saved;
    b->raised = 0;
}

static PyObject *set_ceiling(PyObject *Py_UNUSED(mod), PyObject *arg)
{
    long prio = PyLong_AsLong(arg);
    if (prio == -1 && PyErr_Occurred())
        return NULL;
    if (prio < 0 || prio > 99) {
        PyErr_SetString(PyExc_ValueError, "set_ceiling: a priority 0..99 (0: off)");
        return NULL;
    }
    ceiling_prio = (int)prio;
    Py_RETURN_NONE;
}

static int write_record(int fd, const char *rec, size_t n)
{
    for (;;) {
        if (write(fd, rec, n) >= 0)
            return 0;
        if (errno != EINTR)
            return errno;
    }
}

/* the bits a classic frame holds the bus for (see classic_bits, below) */
static long classic_count(unsigned long aid, int extended, int remote, int dlc,
                          const unsigned char *p, Py_ssize_t n);

/* -- messages ---------------------------------------------------------------- */
enum { F_TIMESTAMP, F_ID, F_EXT, F_REMOTE, F_ERROR, F_CHANNEL, F_DLC, F_DATA, F_FD, F_RX,
       F_BRS, F_ESI, F_SOF, N_FIELDS };
#define N_CAN_FIELDS F_SOF /* can.Message's own; sof_timestamp is EmbeddedMessage's */
static const char *field_names[N_FIELDS] = {
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
    "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator",
    "sof_timestamp"};
static PyObject *field_str[N_FIELDS]; /* the names, interned */

typedef struct {
    PyObject_HEAD
    PyTypeObject *cls;           /* the received messages' class */
    PyTypeObject *base;          /* its base holding can.Message's slots, or NULL */
    Py_ssize_t offset[N_FIELDS]; /* of each field's slot in a `cls` object */
    double epoch;                /* added to every record's times */
    double min_time;             /* a record starting earlier is not valid */
    unsigned long long bad;      /* runs of skipped bytes */
    int skipping;                /* the last parse ended inside such a run */
} Parser;

/* the number of slot names the classes of `cls`'s MRO declare, or -1 if one has a
 * __dict__ or a slot this file does not know */
static Py_ssize_t count_slots(PyTypeObject *cls)
{
    PyObject *mro = cls->tp_mro;
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(mro); i++) {
        PyTypeObject *t = (PyTypeObject *)PyTuple_GET_ITEM(mro, i);
        if (t == &PyBaseObject_Type)
            continue;
        PyObject *slots = PyDict_GetItemString(t->tp_dict, "__slots__");
        if (slots == NULL || PyUnicode_Check(slots))
            return -1; /* no __slots__: its objects have a __dict__ */
        PyObject *seq = PySequence_Fast(slots, "__slots__");
        if (seq == NULL) {
            PyErr_Clear();
            return -1;
        }
        for (Py_ssize_t k = 0; k < PySequence_Fast_GET_SIZE(seq); k++) {
            PyObject *name = PySequence_Fast_GET_ITEM(seq, k);
            int known = 0;
            if (!PyUnicode_Check(name))
                known = -1;
            else if (PyUnicode_CompareWithASCIIString(name, "__weakref__") == 0)
                continue;
            for (int f = 0; f < N_FIELDS && known == 0; f++)
                known = PyUnicode_CompareWithASCIIString(name, field_names[f]) == 0;
            if (known != 1) {
                Py_DECREF(seq);
                return -1;
            }
            count++;
        }
        Py_DECREF(seq);
    }
    return count;
}

static int parser_init(Parser *self, PyObject *args, PyObject *kwds)
{
    PyObject *cls;
    double epoch = 0.0, min_time = 0.0;
    static char *kw[] = {"cls", "offset", "min_time", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!|dd:Parser", kw, &PyType_Type, &cls,
                                     &epoch, &min_time))
        return -1;
    self->epoch = epoch;
    self->min_time = min_time;
    self->bad = 0;
    self->skipping = 0;
    PyTypeObject *t = (PyTypeObject *)cls, *base = t->tp_base;
    if (count_slots(t) != N_FIELDS) {
        PyErr_Format(PyExc_ValueError, "%R has other fields than can.Message's and "
                     "sof_timestamp", cls);
        return -1;
    }
    for (int f = 0; f < N_FIELDS; f++) {
        PyObject *d = PyObject_GetAttr(cls, field_str[f]);
        if (d == NULL)
            return -1;
        int ok = Py_IS_TYPE(d, &PyMemberDescr_Type)
            && ((PyMemberDescrObject *)d)->d_member->type == T_OBJECT_EX
            && !(((PyMemberDescrObject *)d)->d_member->flags & READONLY);
        if (ok)
            self->offset[f] = ((PyMemberDescrObject *)d)->d_member->offset;
        /* a can.Message of the base class has these slots where `cls` has them */
        if (f < N_CAN_FIELDS && base != NULL
                && PyDict_GetItemWithError(base->tp_dict, field_str[f]) != d)
            base = NULL;
        Py_DECREF(d);
        if (!ok) {
            PyErr_Format(PyExc_ValueError, "%R.%s is not a plain slot", cls, field_names[f]);
            return -1;
        }
    }
    if (PyErr_Occurred())
        return -1;
    Py_XSETREF(self->cls, (PyTypeObject *)Py_NewRef(cls));
    Py_XSETREF(self->base, (PyTypeObject *)Py_XNewRef(base));
    return 0;
}

static void parser_dealloc(Parser *self)
{
    Py_XDECREF(self->cls);
    Py_XDECREF(self->base);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* a record header's fields after kind, flags and dlc (r[0..2]) */
typedef struct {
    uint16_t length;
    uint32_t aid;
    double sof, eof;
} Header;

static Header read_header(const unsigned char *r)
{
    Header h;
    memcpy(&h.length, r + 3, 2);
    memcpy(&h.aid, r + 5, 4);
    memcpy(&h.sof, r + 9, 8);
    memcpy(&h.eof, r + 17, 8);
    return h;
}

/* a message of a frame's fields, bus times plus the parser's epoch offset */
static PyObject *message_of(Parser *self, PyObject *channel, unsigned flags, unsigned dlc,
                            uint32_t aid, double sof, double eof, const unsigned char *data,
                            Py_ssize_t length)
{
    PyObject *m = self->cls->tp_alloc(self->cls, 0);
    if (m == NULL)
        return NULL;
    PyObject *v[N_FIELDS];
    v[F_TIMESTAMP] = PyFloat_FromDouble(eof + self->epoch);
    v[F_ID] = PyLong_FromUnsignedLong(aid);
    v[F_EXT] = PyBool_FromLong(flags & FLAG_EXT);
    v[F_REMOTE] = PyBool_FromLong(flags & FLAG_RTR);
    v[F_ERROR] = Py_NewRef(Py_False);
    v[F_CHANNEL] = Py_NewRef(channel);
    v[F_DLC] = PyLong_FromLong(dlc);
    /* can.Message.__init__: a remote frame's data is an empty bytearray */
    v[F_DATA] = PyByteArray_FromStringAndSize((const char *)data, flags & FLAG_RTR ? 0 : length);
    v[F_FD] = PyBool_FromLong(flags & FLAG_FD);
    v[F_RX] = PyBool_FromLong(!(flags & FLAG_OWN));
    v[F_BRS] = PyBool_FromLong(flags & FLAG_BRS);
    v[F_ESI] = PyBool_FromLong(flags & FLAG_ESI);
    v[F_SOF] = PyFloat_FromDouble(sof + self->epoch);
    int failed = 0;
    for (int f = 0; f < N_FIELDS; f++) {
        PyObject **slot = (PyObject **)((char *)m + self->offset[f]);
        failed |= v[f] == NULL;
        Py_XSETREF(*slot, v[f]);
    }
    if (failed) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}

static PyObject *new_message(Parser *self, PyObject *channel, const unsigned char *r)
{
    Header h = read_header(r);
    return message_of(self, channel, r[1], r[2], h.aid, h.sof, h.eof, r + HSIZE, h.length);
}

static int fd_length(unsigned n)
{
    return n <= 8 || n == 12 || n == 16 || n == 20 || n == 24 || n == 32 || n == 48 || n == 64;
}

/* messages.frame_ok of the header at r: a FRAME record a node may receive */
static int frame_ok(const unsigned char *r, double min_time)
{
    unsigned flags = r[1], dlc = r[2];
    Header h = read_header(r);
    unsigned length = h.length;
    if (r[0] != KIND_FRAME || !(min_time <= h.sof && h.sof <= h.eof
                                && h.eof <= h.sof + MAX_FRAME_S && h.eof < TIME_LIMIT))
        return 0; /* NaN fails every comparison */
    if (flags & ~(FLAG_EXT | FLAG_RTR | FLAG_FD | FLAG_BRS | FLAG_ESI | FLAG_OWN))
        return 0;
    if (h.aid > (flags & FLAG_EXT ? 0x1FFFFFFFu : 0x7FFu))
        return 0;
    if (flags & FLAG_FD)
        return !(flags & FLAG_RTR) && fd_length(length) && dlc == length;
    if (flags & (FLAG_BRS | FLAG_ESI) || dlc > 8)
        return 0;
    return flags & FLAG_RTR ? length == 0 : length == dlc;
}

/* the messages of the whole valid records in b[0:n]; *used: the bytes they
 * take and the bytes skipped (messages.split_frames) */
/* the length of the next whole valid record, at b[*off] once it returns, or -1 when no
 * whole one is left (*off: where the bytes left begin); what is no valid record is skipped
 * to the next byte that can start one, each run counted in *bad (messages.split_frames) */
static Py_ssize_t next_record(const unsigned char *b, Py_ssize_t n, Py_ssize_t *off,
                              double min_time, unsigned long long *bad, int *skipping)
{
    while (n - *off >= HSIZE) {
        if (!frame_ok(b + *off, min_time)) {
            if (!*skipping) {
                (*bad)++;
                *skipping = 1;
            }
            const unsigned char *next = memchr(b + *off + 1, KIND_FRAME, (size_t)(n - *off - 1));
            *off = next == NULL ? n : next - b;
            continue;
        }
        *skipping = 0;
        uint16_t length;
        memcpy(&length, b + *off + 3, 2);
        return *off + HSIZE + length > n ? -1 : HSIZE + length;
    }
    return -1;
}

static PyObject *parse_records(Parser *self, PyObject *channel, const unsigned char *b,
                               Py_ssize_t n, Py_ssize_t *used)
{
    PyObject *out = PyList_New(0);
    Py_ssize_t off = 0, size;
    if (out == NULL)
        return NULL;
    while ((size = next_record(b, n, &off, self->min_time, &self->bad, &self->skipping)) >= 0) {
        PyObject *m = new_message(self, channel, b + off);
        if (m == NULL || PyList_Append(out, m) < 0) {
            Py_XDECREF(m);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(m);
        off += size;
    }
    *used = off;
    return out;
}

static PyObject *parser_call(Parser *self, PyObject *args, PyObject *kwds)
{
    PyObject *channel, *bufobj, *result = NULL;
    if (kwds != NULL || !PyArg_UnpackTuple(args, "Parser", 2, 2, &channel, &bufobj))
        return NULL;
    if (self->cls == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "_fast.Parser was not initialised");
        return NULL;
    }
    Py_buffer buf;
    if (PyObject_GetBuffer(bufobj, &buf, PyBUF_SIMPLE) < 0)
        return NULL;
    Py_ssize_t used;
    PyObject *out = parse_records(self, channel, buf.buf, buf.len, &used);
    if (out != NULL) {
        PyObject *n = PyLong_FromSsize_t(used);
        if (n != NULL)
            result = PyTuple_Pack(2, out, n);
        Py_XDECREF(n);
        Py_DECREF(out);
    }
    PyBuffer_Release(&buf);
    return result;
}

static PyMemberDef parser_members[] = {
    {"bad_records", T_ULONGLONG, offsetof(Parser, bad), READONLY,
     "runs of bytes skipped because they were no valid FRAME record"},
    {"offset", T_DOUBLE, offsetof(Parser, epoch), READONLY, "added to every record's times"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject ParserType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rig.bus.embedded._fast.Parser",
    .tp_basicsize = sizeof(Parser),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Parser(cls, offset=0.0, min_time=0.0)(channel, buf) -> (messages, used)",
    .tp_members = parser_members,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)parser_init,
    .tp_dealloc = (destructor)parser_dealloc,
    .tp_call = (ternaryfunc)parser_call,
};

/* -- receiving --------------------------------------------------------------- */
typedef struct {
    PyObject_HEAD
    int fifo, sock;
    Parser *parser;
    PyObject *channel;
    char *cut;          /* what the last parse left (a cut record), MAX_CUT bytes */
    Py_ssize_t ncut;
} Receiver;

static int receiver_init(Receiver *self, PyObject *args, PyObject *kwds)
{
    PyObject *parser, *channel;
    static char *kw[] = {"fifo", "sock", "parser", "channel", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iiO!O:Receiver", kw, &self->fifo,
                                     &self->sock, &ParserType, &parser, &channel))
        return -1;
    if (((Parser *)parser)->cls == NULL) {
        PyErr_SetString(PyExc_ValueError, "_fast.Receiver: the parser was not initialised");
        return -1;
    }
    if (self->cut == NULL && (self->cut = PyMem_Malloc(MAX_CUT)) == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    self->ncut = 0;
    Py_XSETREF(self->parser, (Parser *)Py_NewRef(parser));
    Py_XSETREF(self->channel, Py_NewRef(channel));
    return 0;
}

static void receiver_dealloc(Receiver *self)
{
    Py_XDECREF(self->parser);
    Py_XDECREF(self->channel);
    PyMem_Free(self->cut);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* ppoll() the fds until one is ready (> 0) or the deadline (ns, -1: none) passes (0),
 * without the GIL; EINTR runs the signal handlers (PEP 475); -1 on an error */
static int poll_until(struct pollfd *p, nfds_t n, int64_t deadline)
{
    for (;;) {
        struct timespec ts, *tsp = NULL;
        if (deadline >= 0) {
            int64_t left = deadline - monotonic_ns();
            if (left < 0)
                left = 0;
            ts.tv_sec = (time_t)(left / 1000000000);
            ts.tv_nsec = (long)(left % 1000000000);
            tsp = &ts;
        }
        int r;
        Py_BEGIN_ALLOW_THREADS
        r = ppoll(p, n, tsp, NULL);
        Py_END_ALLOW_THREADS
        if (r >= 0)
            return r;
        if (errno != EINTR) {
            PyErr_SetFromErrno(PyExc_OSError);
            return -1;
        }
        if (PyErr_CheckSignals() < 0)
            return -1;
    }
}

/* sleep until the FIFO (1) or only the server's socket (2) is readable, or the
 * deadline (ns, -1: none) passes (0); -1 on an error */
static int wait_readable(int fifo, int sock, int64_t deadline)
{
    struct pollfd p[2] = {{fifo, POLLIN, 0}, {sock, POLLIN, 0}};
    int r = poll_until(p, 2, deadline);
    return r <= 0 ? r : p[0].revents ? 1 : 2;
}

/* the frames of one read of the FIFO (after the record the last read cut) */
static PyObject *read_frames(Receiver *self)
{
    ssize_t got;
    memcpy(read_buf, self->cut, (size_t)self->ncut);
    while ((got = read(self->fifo, read_buf + self->ncut, READ_SIZE)) < 0) {
        if (errno == EAGAIN)
            return PyList_New(0); /* another thread of this node took them */
        if (errno != EINTR)
            return PyErr_SetFromErrno(PyExc_OSError);
        if (PyErr_CheckSignals() < 0)
            return NULL;
    }
    Py_ssize_t n = self->ncut + got, used;
    PyObject *out = parse_records(self->parser, self->channel,
                                  (const unsigned char *)read_buf, n, &used);
    if (out != NULL) { /* a parse leaves less than MAX_CUT: it fits */
        self->ncut = n - used;
        memcpy(self->cut, read_buf + used, (size_t)self->ncut);
    }
    return out;
}

static PyObject *receiver_call(Receiver *self, PyObject *args, PyObject *kwds)
{
    int64_t deadline;
    if (call_deadline(args, kwds, "Receiver", self->parser != NULL, &deadline) < 0)
        return NULL;
    for (;;) {
        int w = wait_readable(self->fifo, self->sock, deadline);
        if (w <= 0)
            return w < 0 ? NULL : Py_NewRef(Py_None);
        if (w == 2)
            Py_RETURN_FALSE; /* only the server's socket: the caller looks at it */
        PyObject *out = read_frames(self);
        if (out == NULL || PyList_GET_SIZE(out) > 0)
            return out;
        Py_DECREF(out); /* no whole frame yet (or another thread took it): wait on */
    }
}

static PyTypeObject ReceiverType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rig.bus.embedded._fast.Receiver",
    .tp_basicsize = sizeof(Receiver),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Receiver(fifo, sock, parser, channel)(timeout) -> list | None | False",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)receiver_init,
    .tp_dealloc = (destructor)receiver_dealloc,
    .tp_call = (ternaryfunc)receiver_call,
};

/* -- sending ----------------------------------------------------------------- */
typedef struct {
    PyObject_HEAD
    int busfd;
    int own_fd;           /* this node's FIFO (receive_own_messages), else -1 */
    int own_slot;         /* this node's slot: its own FIFO's overruns count there */
    Py_ssize_t overruns_at; /* the per-slot overrun counters' offset in the map */
    int has_map;
    Py_buffer map;        /* the bus file's table, held until close() */
    PyObject *fds;        /* tuple: the other members' FIFOs */
    PyObject *slots;      /* tuple: their slots, index for index */
    long long generation; /* the table's generation `fds` was read at; -1: none */
    Parser *parser;       /* its slot offsets read a message's fields; or NULL */
    /* bitrate timing: the last send time at map[stamp_at] (else -1), the bitrate, and
     * whether a full own FIFO is an overrun (receive_own_messages) */
    Py_ssize_t stamp_at;
    double bitrate;
    int own;
    double tx_ends[TX_QUEUE_LIMIT]; /* its frames' slot ends, as if alone on the bus */
    int tx_head, tx_n;
} Sender;

/* timeline.TxQueue.queue: the frame's slot joins the TX FIFO (-1.0), or the FIFO is full
 * until the time returned */
static double tx_queue(Sender *self, double now, double slot)
{
    while (self->tx_n && self->tx_ends[self->tx_head] <= now) {
        self->tx_head = (self->tx_head + 1) % TX_QUEUE_LIMIT;
        self->tx_n--;
    }
    if (self->tx_n >= TX_QUEUE_LIMIT)
        return self->tx_ends[self->tx_head];
    double last = self->tx_n ? self->tx_ends[(self->tx_head + self->tx_n - 1) % TX_QUEUE_LIMIT]
                             : now;
    self->tx_ends[(self->tx_head + self->tx_n) % TX_QUEUE_LIMIT] = (last > now ? last : now) + slot;
    self->tx_n++;
    return -1.0;
}

static int sender_init(Sender *self, PyObject *args, PyObject *kwds)
{
    PyObject *map, *parser;
    long bitrate = 0;
    static char *kw[] = {"busfd", "map", "own_fd", "own_slot", "overruns_at", "parser",
                         "stamp_at", "bitrate", "own", NULL};
    self->stamp_at = -1;
    self->own = 1;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iOiinO|nlp:Sender", kw, &self->busfd, &map,
                                     &self->own_fd, &self->own_slot, &self->overruns_at,
                                     &parser, &self->stamp_at, &bitrate, &self->own))
        return -1;
    self->bitrate = (double)bitrate;
    self->tx_head = self->tx_n = 0;
    if (parser != Py_None && !Py_IS_TYPE(parser, &ParserType)) {
        PyErr_SetString(PyExc_TypeError, "_fast.Sender: parser must be a Parser or None");
        return -1;
    }
    if (self->has_map) {
        PyBuffer_Release(&self->map);
        self->has_map = 0;
    }
    if (PyObject_GetBuffer(map, &self->map, PyBUF_WRITABLE) < 0)
        return -1;
    self->has_map = 1;
    if (self->map.len < MAP_MIN || self->overruns_at < MAP_MIN
            || self->map.len < self->overruns_at + 8 * MAX_SLOTS
            || self->own_slot < 0 || self->own_slot >= MAX_SLOTS
            || (self->stamp_at >= 0 && (self->map.len < self->stamp_at + 8 || bitrate <= 0
                                        || self->own_fd < 0))) {
        PyErr_SetString(PyExc_ValueError, "_fast.Sender: the bus map is too short for its "
                        "counters, the slot is out of range, or a timed sender lacks its "
                        "bitrate or own FIFO");
        return -1;
    }
    Py_XSETREF(self->parser, parser == Py_None ? NULL : (Parser *)Py_NewRef(parser));
    Py_XSETREF(self->fds, PyTuple_New(0));
    Py_XSETREF(self->slots, PyTuple_New(0));
    self->generation = -1;
    return self->fds == NULL || self->slots == NULL ? -1 : 0;
}

/* one frame lost by the reader of `slot` (under the lock) */
static void count_overrun(Sender *self, long slot)
{
    char *at = (char *)self->map.buf + self->overruns_at + 8 * slot;
    uint64_t n;
    memcpy(&n, at, 8);
    n += 1;
    memcpy(at, &n, 8);
}

static void sender_dealloc(Sender *self)
{
    if (self->has_map)
        PyBuffer_Release(&self->map);
    Py_XDECREF(self->fds);
    Py_XDECREF(self->slots);
    Py_XDECREF(self->parser);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *sender_set_peers(Sender *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3 || !PyTuple_Check(args[0]) || !PyTuple_Check(args[2])
            || PyTuple_GET_SIZE(args[0]) != PyTuple_GET_SIZE(args[2])) {
        PyErr_SetString(PyExc_TypeError, "set_peers(fds: tuple, generation: int, "
                        "slots: tuple of the same length)");
        return NULL;
    }
    long long generation = PyLong_AsLongLong(args[1]);
    if (generation == -1 && PyErr_Occurred())
        return NULL;
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(args[2]); i++) {
        long slot = PyLong_AsLong(PyTuple_GET_ITEM(args[2], i));
        if (slot == -1 && PyErr_Occurred())
            return NULL;
        if (slot < 0 || slot >= MAX_SLOTS) {
            PyErr_SetString(PyExc_ValueError, "set_peers: a slot is out of range");
            return NULL;
        }
    }
    Py_XSETREF(self->fds, Py_NewRef(args[0]));
    Py_XSETREF(self->slots, Py_NewRef(args[2]));
    self->generation = generation;
    Py_RETURN_NONE;
}

static PyObject *sender_close(Sender *self, PyObject *unused)
{
    if (self->has_map) {
        PyBuffer_Release(&self->map);
        self->has_map = 0;
    }
    Py_RETURN_NONE;
}

/* a field of `msg` (new reference), or NULL, no exception set, if it has none:
 * straight from its slot for the parser's classes, else by attribute */
static PyObject *field(Sender *self, PyObject *msg, int f)
{
    Parser *p = self->parser;
    if (p != NULL && (Py_TYPE(msg) == p->cls || Py_TYPE(msg) == p->base))
        return Py_XNewRef(*(PyObject **)((char *)msg + p->offset[f]));
    PyObject *v = PyObject_GetAttr(msg, field_str[f]);
    if (v == NULL)
        PyErr_Clear(); /* the Python path raises it where the user expects it */
    return v;
}

/* an int field in 0..limit, else -1 */
static long small_int(Sender *self, PyObject *msg, int f, long limit)
{
    PyObject *v = field(self, msg, f);
    long out = -1;
    if (v != NULL && PyLong_CheckExact(v)) {
        out = PyLong_AsLong(v);
        if (out == -1 && PyErr_Occurred())
            PyErr_Clear();
    }
    Py_XDECREF(v);
    return out <= limit ? out : -1;
}

/* 1 and `data` filled if `msg` is a classic data frame with an 11-bit ID and
 * `dlc` <= 8 data bytes; 0 for anything else (the Python path checks it and
 * says what is wrong); -1 on an error */
static int plain_frame(Sender *self, PyObject *msg, long *aid, long *dlc, Py_buffer *data)
{
    static const int flags[] = {F_EXT, F_REMOTE, F_ERROR, F_FD, F_BRS, F_ESI};
    for (size_t i = 0; i < sizeof flags / sizeof flags[0]; i++) {
        PyObject *v = field(self, msg, flags[i]);
        Py_XDECREF(v); /* only the pointer is compared from here */
        if (v != Py_False)
            return 0;
    }
    if ((*aid = small_int(self, msg, F_ID, 0x7FF)) < 0
            || (*dlc = small_int(self, msg, F_DLC, 8)) < 0)
        return 0;
    PyObject *v = field(self, msg, F_DATA);
    if (v == NULL || !(PyByteArray_CheckExact(v) || PyBytes_CheckExact(v))) {
        Py_XDECREF(v);
        return 0;
    }
    int got = PyObject_GetBuffer(v, data, PyBUF_SIMPLE);
    Py_DECREF(v); /* the buffer holds its own reference */
    if (got < 0)
        return -1;
    if (data->len != *dlc) {
        PyBuffer_Release(data);
        return 0;
    }
    return 1;
}

static PyObject *sender_call(Sender *self, PyObject *args, PyObject *kwds)
{
    PyObject *msg, *failed = NULL, *result = NULL;
    long aid, dlc;
    Py_buffer data;
    char rec[HSIZE + MAX_PAYLOAD];
    Boost boost = {0, 0};

    if (kwds != NULL || !PyArg_UnpackTuple(args, "Sender", 1, 1, &msg))
        return NULL;
    if (!self->has_map)
        Py_RETURN_FALSE;
    int plain = plain_frame(self, msg, &aid, &dlc, &data);
    if (plain <= 0)
        return plain < 0 ? NULL : Py_NewRef(Py_False);

    char *m = (char *)self->map.buf;
    if (self->stamp_at >= 0) { /* bitrate timing: its TX FIFO first */
        long bits = classic_count((unsigned long)aid, 0, 0, (int)dlc, data.buf, data.len);
        double free = tx_queue(self, ns_to_s(monotonic_ns()), (double)bits / self->bitrate);
        if (free >= 0.0) {
            PyBuffer_Release(&data);
            return PyFloat_FromDouble(free);
        }
    }
    /* set_peers may run while the lock is awaited: this send keeps the pair it began with */
    PyObject *fds = Py_NewRef(self->fds), *slots = Py_NewRef(self->slots);
    Py_ssize_t n = PyTuple_GET_SIZE(fds);
    uint64_t lost = 0;
    size_t size = HSIZE + (size_t)data.len;
    uint16_t length = (uint16_t)data.len;
    uint32_t id32 = (uint32_t)aid;

    boost_raise(&boost); /* held at the ceiling: a preempted holder stalls every sender */
    if (lock_bus(self->busfd) < 0)
        goto done;
    uint64_t gen;
    memcpy(&gen, m + OFF_GENERATION, 8);
    if (gen != (uint64_t)self->generation) { /* the Python path refreshes the table */
        unlock_bus(self->busfd);
        if (self->stamp_at >= 0)
            self->tx_n--; /* and queues the frame itself */
        result = Py_NewRef(Py_False);
        goto done;
    }
    double now = ns_to_s(monotonic_ns());
    if (self->stamp_at >= 0) { /* DirectPort._stamp: strictly after every stamp before */
        double last;
        memcpy(&last, m + self->stamp_at, 8);
        if (!(now > last))
            now = nextafter(last, INFINITY);
        memcpy(m + self->stamp_at, &now, 8);
    }
    rec[0] = KIND_FRAME;
    rec[1] = 0;
    rec[2] = (char)dlc;
    memcpy(rec + 3, &length, 2);
    memcpy(rec + 5, &id32, 4);
    memcpy(rec + 9, &now, 8);
    memcpy(rec + 17, &now, 8);
    memcpy(rec + HSIZE, data.buf, (size_t)data.len);

    for (Py_ssize_t i = 0; i < n; i++) {
        long fd = PyLong_AsLong(PyTuple_GET_ITEM(fds, i));
        if (fd == -1 && PyErr_Occurred())
            goto fail_locked;
        int err = fd < 0 ? EBADF : write_record((int)fd, rec, size);
        if (!err)
            continue;
        if (err == EAGAIN) { /* that reader is behind: it alone loses the frame */
            count_overrun(self, PyLong_AsLong(PyTuple_GET_ITEM(slots, i)));
            lost += 1;
            continue;
        }
        if (failed == NULL && (failed = PyList_New(0)) == NULL)
            goto fail_locked;
        PyObject *item = Py_BuildValue("(ni)", i, err);
        if (item == NULL || PyList_Append(failed, item) < 0) {
            Py_XDECREF(item);
            goto fail_locked;
        }
        Py_DECREF(item);
    }
    uint64_t frames, overruns;
    if (failed != NULL) { /* the lock stays held: the caller finishes and unlocks */
        result = Py_BuildValue("(dO)", now, failed);
        if (result == NULL)
            goto fail_locked;
        memcpy(&overruns, m + OFF_OVERRUNS, 8);
        overruns += lost; /* the caller counts the frame and its own losses */
        memcpy(m + OFF_OVERRUNS, &overruns, 8);
        goto done;
    }
    if (self->own_fd >= 0) {
        rec[1] = FLAG_OWN;
        int err = write_record(self->own_fd, rec, size);
        if (err == EAGAIN) { /* this node does not read its own FIFO */
            if (self->own) { /* a timed node that only sends never reads: no loss */
                count_overrun(self, self->own_slot);
                lost += 1;
            }
        } else if (err) {
            errno = err;
            PyErr_SetFromErrno(PyExc_OSError);
            goto fail_locked;
        }
    }
    memcpy(&frames, m + OFF_FRAMES, 8);
    memcpy(&overruns, m + OFF_OVERRUNS, 8);
    frames += 1;
    overruns += lost;
    memcpy(m + OFF_FRAMES, &frames, 8);
    memcpy(m + OFF_OVERRUNS, &overruns, 8);
    unlock_bus(self->busfd);
    result = Py_NewRef(Py_True);
    goto done;

fail_locked:
    unlock_bus(self->busfd);
done: /* a failed write's finish (DirectPort.finish) holds the lock at its own ceiling */
    boost_drop(&boost);
    Py_DECREF(fds);
    Py_DECREF(slots);
    Py_XDECREF(failed);
    PyBuffer_Release(&data);
    return result;
}

static PyObject *sender_queue(Sender *self, PyObject *args)
{
    double now, slot;
    if (!PyArg_ParseTuple(args, "dd:queue", &now, &slot))
        return NULL;
    double free = tx_queue(self, now, slot);
    return free < 0.0 ? Py_NewRef(Py_None) : PyFloat_FromDouble(free);
}

static PyMethodDef sender_methods[] = {
    {"queue", (PyCFunction)sender_queue, METH_VARARGS,
     "queue(now, slot) -> None | float: timeline.TxQueue.queue on this sender's TX FIFO"},
    {"set_peers", (PyCFunction)(void (*)(void))sender_set_peers, METH_FASTCALL,
     "set_peers(fds, generation, slots): the members' FIFOs and slots as of that generation"},
    {"close", (PyCFunction)sender_close, METH_NOARGS, "release the bus map"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject SenderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rig.bus.embedded._fast.Sender",
    .tp_basicsize = sizeof(Sender),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Sender(busfd, map, own_fd, own_slot, overruns_at, parser, stamp_at=-1, bitrate=0, "
              "own=True)(msg) -> True | False | tuple | float",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)sender_init,
    .tp_dealloc = (destructor)sender_dealloc,
    .tp_call = (ternaryfunc)sender_call,
    .tp_methods = sender_methods,
};

/* -- classic_bits -------------------------------------------------------------- */
typedef struct { uint8_t bits[160]; int n; } BitString;

static void put_bits(BitString *b, uint32_t value, int width)
{
    for (int i = width - 1; i >= 0; i--)
        b->bits[b->n++] = (value >> i) & 1;
}

/* bitlen.frame_bits(...).nominal of a classic frame (n <= 8 data bytes, checked) */
static long classic_count(unsigned long aid, int extended, int remote, int dlc,
                          const unsigned char *p, Py_ssize_t n)
{
    BitString b = {.n = 0};
    b.bits[b.n++] = 0;                                   /* SOF */
    if (extended) {
        put_bits(&b, (uint32_t)(aid >> 18), 11);
        put_bits(&b, 3, 2);                              /* SRR, IDE */
        put_bits(&b, (uint32_t)(aid & 0x3FFFF), 18);
        b.bits[b.n++] = remote ? 1 : 0;                  /* RTR */
        put_bits(&b, 0, 2);                              /* r1 r0 */
    } else {
        put_bits(&b, (uint32_t)aid, 11);
        b.bits[b.n++] = remote ? 1 : 0;                  /* RTR */
        put_bits(&b, 0, 2);                              /* IDE r0 */
    }
    put_bits(&b, (uint32_t)dlc, 4);
    for (Py_ssize_t i = 0; i < n; i++)
        put_bits(&b, p[i], 8);
    uint32_t crc = 0;                                    /* CRC-15, polynomial 0x4599 */
    for (int i = 0; i < b.n; i++) {
        uint32_t top = ((crc >> 14) & 1) ^ b.bits[i];
        crc = (crc << 1) & 0x7FFF;
        if (top)
            crc ^= 0x4599;
    }
    put_bits(&b, crc, 15);
    long stuff = 0;                                      /* a stuff bit starts the next run */
    int run_bit = -1, run = 0;
    for (int i = 0; i < b.n; i++) {
        if (b.bits[i] == run_bit) {
            run++;
        } else {
            run_bit = b.bits[i];
            run = 1;
        }
        if (run == 5) {
            stuff++;
            run_bit = !run_bit;
            run = 1;
        }
    }
    return b.n + stuff + 13;                           /* CRC delim, ACK, ACK delim, EOF, IFS */
}

static PyObject *classic_bits(PyObject *unused, PyObject *args)
{
    unsigned long aid;
    int extended, remote, dlc;
    Py_buffer data;
    if (!PyArg_ParseTuple(args, "kppiy*", &aid, &extended, &remote, &dlc, &data))
        return NULL;
    Py_ssize_t n = remote ? 0 : data.len;
    if (n > 8 || dlc < 0 || dlc > 15 || aid > (extended ? 0x1FFFFFFFUL : 0x7FFUL)) {
        PyBuffer_Release(&data);
        PyErr_SetString(PyExc_ValueError, "not a classic frame");
        return NULL;
    }
    long bits = classic_count(aid, extended, remote, dlc, data.buf, n);
    PyBuffer_Release(&data);
    return PyLong_FromLong(bits);
}

/* -- the bitrate timeline: timeline.Timeline and View, and client._recv_timed ------- */
typedef struct {
    double t0;           /* waiting: its send time; decided: its start of frame */
    double t1;           /* waiting: its slot; decided: its end of frame */
    uint64_t key, seq;   /* arbitration (lower wins), then submission order */
    uint32_t aid;
    uint16_t length;
    uint8_t flags, dlc, tag, wanted;
    unsigned char data[MAX_PAYLOAD];
} TFrame;

typedef struct { TFrame *a; size_t cap, head, n; } Ring;  /* first in, first out */
typedef struct { TFrame *a; size_t cap, n; } Heap;         /* by (key, seq) */

static int grow(TFrame **a, size_t *cap, size_t n, size_t head)
{
    size_t more = *cap ? 2 * *cap : 64;
    TFrame *b = PyMem_Malloc(more * sizeof *b);
    if (b == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    for (size_t i = 0; i < n; i++)
        b[i] = (*a)[(head + i) % (*cap ? *cap : 1)];
    PyMem_Free(*a);
    *a = b;
    *cap = more;
    return 0;
}

static int ring_push(Ring *r, const TFrame *f)
{
    if (r->n == r->cap) {
        if (grow(&r->a, &r->cap, r->n, r->head) < 0)
            return -1;
        r->head = 0;
    }
    r->a[(r->head + r->n) % r->cap] = *f;
    r->n++;
    return 0;
}

static TFrame *ring_at(Ring *r, size_t i) { return &r->a[(r->head + i) % r->cap]; }

static void ring_pop(Ring *r)
{
    r->head = (r->head + 1) % r->cap;
    r->n--;
}

static int heap_before(const TFrame *x, const TFrame *y)
{
    return x->key < y->key || (x->key == y->key && x->seq < y->seq);
}

static int heap_push(Heap *h, const TFrame *f)
{
    if (h->n == h->cap && grow(&h->a, &h->cap, h->n, 0) < 0)
        return -1;
    size_t i = h->n++;
    while (i > 0 && heap_before(f, &h->a[(i - 1) / 2])) {
        h->a[i] = h->a[(i - 1) / 2];
        i = (i - 1) / 2;
    }
    h->a[i] = *f;
    return 0;
}

static void heap_pop(Heap *h, TFrame *out)
{
    *out = h->a[0];
    TFrame last = h->a[--h->n];
    size_t i = 0;
    for (;;) {
        size_t c = 2 * i + 1;
        if (c >= h->n)
            break;
        if (c + 1 < h->n && heap_before(&h->a[c + 1], &h->a[c]))
            c++;
        if (!heap_before(&h->a[c], &last))
            break;
        h->a[i] = h->a[c];
        i = c;
    }
    if (h->n)
        h->a[i] = last;
}

/* wire.arbitration_key */
static uint64_t arbitration_key(uint32_t aid, unsigned flags)
{
    uint64_t rtr = (flags & FLAG_RTR) && !(flags & FLAG_FD) ? 1 : 0;
    if (flags & FLAG_EXT)
        return (((uint64_t)(aid >> 18) << 2 | 3) << 19) | (uint64_t)(aid & 0x3FFFF) << 1 | rtr;
    return ((uint64_t)aid << 2 | rtr << 1) << 19;
}

typedef struct {
    PyObject_HEAD
    int fifo, sock, syncfd;
    int has_map;
    Py_buffer map;          /* the bus file's table: the last send time at stamp_at */
    Py_ssize_t stamp_at;
    Parser *parser;         /* builds the messages (its class, the epoch offset) */
    PyObject *channel;
    PyObject *duration;     /* the slot of a CAN FD record (flags, dlc, aid, data), seconds */
    PyObject *accept;       /* the filter, (aid, flags) -> bool, for extended IDs; or NULL */
    unsigned char bits[257]; /* the filter's standard IDs (257th byte unused) */
    int filtered, keep_own;
    double bitrate, min_time;
    Ring arrivals, decided;
    Heap contending;
    uint64_t seq;
    double bus_free, horizon, last;
    Py_ssize_t wanted_pending; /* frames submitted, not yet decided, that it hands out */
    unsigned char *buf;     /* bytes read that are no whole record yet */
    Py_ssize_t nbuf, capbuf;
    int skipping;
    unsigned long long bad;
} Timed;

static int timed_init(Timed *self, PyObject *args, PyObject *kwds)
{
    PyObject *map, *parser, *channel, *duration;
    long bitrate;
    static char *kw[] = {"fifo", "sock", "syncfd", "map", "stamp_at", "parser", "channel",
                         "bitrate", "duration", "min_time", "keep_own", NULL};
    if (self->parser != NULL) {
        PyErr_SetString(PyExc_RuntimeError, "_fast.Timed is initialised once");
        return -1;
    }
    self->keep_own = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iiiOnO!OlOd|p:Timed", kw, &self->fifo,
                                     &self->sock, &self->syncfd, &map, &self->stamp_at,
                                     &ParserType, &parser, &channel, &bitrate, &duration,
                                     &self->min_time, &self->keep_own))
        return -1;
    if (((Parser *)parser)->cls == NULL || bitrate <= 0 || !PyCallable_Check(duration)) {
        PyErr_SetString(PyExc_ValueError, "_fast.Timed: an initialised parser, a positive "
                        "bitrate and a callable duration");
        return -1;
    }
    if (PyObject_GetBuffer(map, &self->map, PyBUF_WRITABLE) < 0)
        return -1;
    self->has_map = 1;
    if (self->stamp_at < 0 || self->map.len < self->stamp_at + 8) {
        PyErr_SetString(PyExc_ValueError, "_fast.Timed: the bus map is too short");
        return -1;
    }
    self->parser = (Parser *)Py_NewRef(parser);
    self->channel = Py_NewRef(channel);
    self->duration = Py_NewRef(duration);
    self->bitrate = (double)bitrate;
    return 0;
}

static void timed_dealloc(Timed *self)
{
    if (self->has_map)
        PyBuffer_Release(&self->map);
    Py_XDECREF(self->parser);
    Py_XDECREF(self->channel);
    Py_XDECREF(self->duration);
    Py_XDECREF(self->accept);
    PyMem_Free(self->arrivals.a);
    PyMem_Free(self->decided.a);
    PyMem_Free(self->contending.a);
    PyMem_Free(self->buf);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* View._hands_out: 1 if this node hands the frame out, 0 if not, -1 on an error */
static int hands_out(Timed *self, const TFrame *f)
{
    if (f->tag && !self->keep_own)
        return 0;
    if (!self->filtered)
        return 1;
    if (!(f->flags & FLAG_EXT))
        return (self->bits[f->aid >> 3] >> (f->aid & 7)) & 1;
    PyObject *r = PyObject_CallFunction(self->accept, "kI", (unsigned long)f->aid,
                                        (unsigned)f->flags);
    if (r == NULL)
        return -1;
    int yes = PyObject_IsTrue(r);
    Py_DECREF(r);
    return yes;
}

/* Timeline.duration */
static int slot_of(Timed *self, TFrame *f)
{
    if (!(f->flags & FLAG_FD)) {
        long bits = classic_count(f->aid, f->flags & FLAG_EXT, (f->flags & FLAG_RTR) != 0,
                                  f->dlc, f->data, f->flags & FLAG_RTR ? 0 : f->length);
        f->t1 = (double)bits / self->bitrate;
        return 0;
    }
    PyObject *r = PyObject_CallFunction(self->duration, "((IIky#))", (unsigned)f->flags,
                                        (unsigned)f->dlc, (unsigned long)f->aid,
                                        (const char *)f->data, (Py_ssize_t)f->length);
    if (r == NULL)
        return -1;
    f->t1 = PyFloat_AsDouble(r);
    Py_DECREF(r);
    return f->t1 == -1.0 && PyErr_Occurred() ? -1 : 0;
}

/* Timeline.next_decision: 1 and *t, or 0 when nothing waits */
static int next_decision(Timed *self, double *t)
{
    if (self->contending.n) {
        *t = self->bus_free;
        return 1;
    }
    if (self->arrivals.n) {
        double ready = ring_at(&self->arrivals, 0)->t0;
        *t = self->bus_free >= ready ? self->bus_free : ready;
        return 1;
    }
    return 0;
}

/* Timeline.advance and View._decide: every start at or before `horizon` */
static int decide(Timed *self, double horizon)
{
    double t;
    TFrame f;
    while (next_decision(self, &t) && t <= horizon) {
        while (self->arrivals.n && ring_at(&self->arrivals, 0)->t0 <= t) {
            if (heap_push(&self->contending, ring_at(&self->arrivals, 0)) < 0)
                return -1;
            ring_pop(&self->arrivals);
        }
        heap_pop(&self->contending, &f);
        double eof = t + f.t1;
        self->bus_free = eof;
        if (f.wanted) {
            f.t0 = t;
            f.t1 = eof;
            if (ring_push(&self->decided, &f) < 0)
                return -1;
            self->wanted_pending--;
        }
    }
    return 0;
}

/* View.feed of the bytes in buf (read already): the records that hand out, or -1 */
static Py_ssize_t parse_fed(Timed *self, int have_now, double now)
{
    const unsigned char *b = self->buf;
    Py_ssize_t n = self->nbuf, off = 0, taken = 0, size;
    double last = self->last;
    int any = 0;
    while ((size = next_record(b, n, &off, self->min_time, &self->bad, &self->skipping)) >= 0) {
        Header h = read_header(b + off);
        if (self->arrivals.n + self->contending.n >= MAX_PENDING) {
            self->bad++; /* every member's TX FIFO is full already: forged, skipped */
            off += size;
            continue;
        }
        if (!have_now) {
            now = ns_to_s(monotonic_ns());
            have_now = 1;
        }
        /* writers stamp under the bus lock, so honest times rise along the FIFO; any
         * other joins at the last one's: it moves no decision, nor the horizon */
        if (last < h.sof && h.sof <= now)
            last = h.sof;
        TFrame f;
        f.t0 = last;
        f.seq = ++self->seq;
        f.aid = h.aid;
        f.length = h.length;
        f.tag = b[off + 1] & FLAG_OWN;
        f.flags = b[off + 1] & ~FLAG_OWN;
        f.dlc = b[off + 2];
        f.key = arbitration_key(f.aid, f.flags);
        memcpy(f.data, b + off + HSIZE, h.length);
        int yes = hands_out(self, &f);
        if (yes < 0 || slot_of(self, &f) < 0)
            goto fail;
        f.wanted = (uint8_t)yes;
        if (ring_push(&self->arrivals, &f) < 0)
            goto fail;
        self->wanted_pending += yes;
        taken += yes;
        any = 1;
        off += size;
    }
    memmove(self->buf, b + off, (size_t)(n - off));
    self->nbuf = n - off;
    if (any) {
        self->last = last;
        if (last > self->horizon)
            self->horizon = last;
    }
    return decide(self, self->horizon) < 0 ? -1 : taken;
fail:
    memmove(self->buf, b + off, (size_t)(n - off));
    self->nbuf = n - off;
    return -1;
}

static int reserve(Timed *self, Py_ssize_t more)
{
    if (self->capbuf - self->nbuf >= more)
        return 0;
    Py_ssize_t cap = self->capbuf ? self->capbuf : 4096;
    while (cap - self->nbuf < more)
        cap *= 2;
    unsigned char *b = PyMem_Realloc(self->buf, (size_t)cap);
    if (b == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    self->buf = b;
    self->capbuf = cap;
    return 0;
}

/* read what the FIFO holds (DirectPort.drain) into buf: bytes read, or -1 */
static Py_ssize_t drain_fifo(Timed *self)
{
    Py_ssize_t total = 0;
    for (;;) {
        if (reserve(self, READ_SIZE) < 0)
            return -1;
        ssize_t got = read(self->fifo, self->buf + self->nbuf, READ_SIZE);
        if (got < 0) {
            if (errno == EINTR) {
                if (PyErr_CheckSignals() < 0)
                    return -1;
                continue;
            }
            if (errno == EAGAIN)
                return total;
            PyErr_SetFromErrno(PyExc_OSError);
            return -1;
        }
        self->nbuf += got;
        total += got;
        if (got < READ_SIZE)
            return total;
    }
}

/* View.sync: hold the bus lock, stamp now, read the FIFO: every frame sent by now is known */
static int timed_sync(Timed *self)
{
    if (!self->has_map) {
        PyErr_SetString(PyExc_OSError, "the embedded bus port is closed");
        return -1;
    }
    Boost boost;
    boost_raise(&boost);
    if (lock_bus(self->syncfd) < 0) {
        boost_drop(&boost);
        return -1;
    }
    double now = ns_to_s(monotonic_ns()), last;
    char *at = (char *)self->map.buf + self->stamp_at;
    memcpy(&last, at, 8);
    if (!(now > last))
        now = nextafter(last, INFINITY);
    memcpy(at, &now, 8);
    Py_ssize_t got = drain_fifo(self);
    unlock_bus(self->syncfd);
    boost_drop(&boost);
    if (got < 0 || (got > 0 && parse_fed(self, 1, now) < 0))
        return -1;
    if (now > self->horizon)
        self->horizon = now;
    return decide(self, self->horizon);
}

/* View.due as messages; NULL on an error */
static PyObject *due_messages(Timed *self, double now)
{
    PyObject *out = PyList_New(0);
    while (out != NULL && self->decided.n && ring_at(&self->decided, 0)->t1 <= now) {
        TFrame *f = ring_at(&self->decided, 0);
        PyObject *m = message_of(self->parser, self->channel, f->flags | f->tag, f->dlc, f->aid,
                                 f->t0, f->t1, f->data, f->length);
        if (m == NULL || PyList_Append(out, m) < 0)
            Py_CLEAR(out);
        Py_XDECREF(m);
        ring_pop(&self->decided);
    }
    return out;
}

/* sleep until the deadline (ns), woken by nothing but a signal */
static int sleep_until(int64_t deadline)
{
    return poll_until(NULL, 0, deadline) < 0 ? -1 : 0;
}

/* client._recv_timed in one call: the frames whose slot ended (a list, never empty),
 * None when `timeout` s passed first, False when only the server's socket spoke */
static PyObject *timed_call(Timed *self, PyObject *args, PyObject *kwds)
{
    int64_t deadline;
    if (call_deadline(args, kwds, "Timed", self->parser != NULL, &deadline) < 0)
        return NULL;
    for (int first = 1;; first = 0) {
        int64_t now_ns = monotonic_ns();
        double now = ns_to_s(now_ns), t;
        /* the bus fell idle with frames waiting: who else sent? */
        if (next_decision(self, &t) && self->horizon < t && t <= now && timed_sync(self) < 0)
            return NULL;
        PyObject *out = due_messages(self, now);
        if (out == NULL || PyList_GET_SIZE(out) > 0)
            return out;
        Py_DECREF(out);
        if (deadline >= 0 && deadline <= now_ns && !first)
            Py_RETURN_NONE;
        /* the next time this node needs attention without a new record */
        int64_t until = deadline;
        if (self->wanted_pending > 0 && next_decision(self, &t)) {
            int64_t at = now_ns + (int64_t)((t - now) * 1e9);
            until = until < 0 || at < until ? at : until;
        }
        if (self->decided.n) {
            int64_t at = now_ns + (int64_t)((ring_at(&self->decided, 0)->t1 - now) * 1e9);
            until = until < 0 || at < until ? at : until;
        }
        if (self->decided.n && until > now_ns) {
            /* a frame decided ends first whatever comes meanwhile: sleep to its eof unwoken */
            if (sleep_until(until) < 0)
                return NULL;
            continue;
        }
        Py_ssize_t got = drain_fifo(self);
        if (got < 0 || (got > 0 && parse_fed(self, 0, 0.0) < 0))
            return NULL;
        if (got > 0)
            continue; /* decisions may have moved, or a frame to hand out came */
        int w = wait_readable(self->fifo, self->sock, until);
        if (w < 0)
            return NULL;
        if (w == 2)
            Py_RETURN_FALSE; /* only the server's socket: the caller looks at it */
    }
}

static PyObject *timed_feed(Timed *self, PyObject *args)
{
    Py_buffer data;
    PyObject *now = Py_None;
    if (!PyArg_ParseTuple(args, "y*|O:feed", &data, &now))
        return NULL;
    unsigned long long bad = self->bad;
    double t = now == Py_None ? 0.0 : PyFloat_AsDouble(now);
    Py_ssize_t r = -1;
    if (!(t == -1.0 && PyErr_Occurred()) && reserve(self, data.len) == 0) {
        memcpy(self->buf + self->nbuf, data.buf, (size_t)data.len);
        self->nbuf += data.len;
        r = data.len ? parse_fed(self, now != Py_None, t) : 0;
    }
    PyBuffer_Release(&data);
    return r < 0 ? NULL : PyLong_FromUnsignedLongLong(self->bad - bad);
}

static PyObject *timed_settle(Timed *self, PyObject *arg)
{
    double h = PyFloat_AsDouble(arg);
    if (h == -1.0 && PyErr_Occurred())
        return NULL;
    if (h > self->horizon)
        self->horizon = h;
    if (decide(self, self->horizon) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *timed_take(Timed *self, PyObject *arg)
{
    double now = PyFloat_AsDouble(arg);
    if (now == -1.0 && PyErr_Occurred())
        return NULL;
    PyObject *out = PyList_New(0);
    while (out != NULL && self->decided.n && ring_at(&self->decided, 0)->t1 <= now) {
        TFrame *f = ring_at(&self->decided, 0);
        PyObject *item = Py_BuildValue("(IIkddy#)", (unsigned)(f->flags | f->tag),
                                       (unsigned)f->dlc, (unsigned long)f->aid, f->t0, f->t1,
                                       (const char *)f->data, (Py_ssize_t)f->length);
        if (item == NULL || PyList_Append(out, item) < 0)
            Py_CLEAR(out);
        Py_XDECREF(item);
        ring_pop(&self->decided);
    }
    return out;
}

/* the hands-out flag of every frame waiting, anew */
static int recount(Timed *self)
{
    self->wanted_pending = 0;
    for (size_t i = 0; i < self->arrivals.n + self->contending.n; i++) {
        TFrame *f = i < self->arrivals.n ? ring_at(&self->arrivals, i)
                                          : &self->contending.a[i - self->arrivals.n];
        int yes = hands_out(self, f);
        if (yes < 0)
            return -1;
        f->wanted = (uint8_t)yes;
        self->wanted_pending += yes;
    }
    return 0;
}

static PyObject *timed_set_filter(Timed *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "set_filter(map, accept): both, or both None");
        return NULL;
    }
    if (args[0] == Py_None) {
        self->filtered = 0;
        Py_CLEAR(self->accept);
    } else {
        Py_buffer b;
        if (PyObject_GetBuffer(args[0], &b, PyBUF_SIMPLE) < 0)
            return NULL;
        int ok = b.len == 257 && PyCallable_Check(args[1]);
        if (ok)
            memcpy(self->bits, b.buf, 257);
        PyBuffer_Release(&b);
        if (!ok) {
            PyErr_SetString(PyExc_ValueError, "set_filter: a 257-byte map and a callable");
            return NULL;
        }
        self->filtered = 1;
        Py_XSETREF(self->accept, Py_NewRef(args[1]));
    }
    if (recount(self) < 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyObject *timed_close(Timed *self, PyObject *unused)
{
    if (self->has_map) {
        PyBuffer_Release(&self->map);
        self->has_map = 0;
    }
    Py_RETURN_NONE;
}

static PyObject *timed_pending(Timed *self, void *unused)
{
    return PyLong_FromSize_t(self->arrivals.n + self->contending.n);
}

static PyMethodDef timed_methods[] = {
    {"feed", (PyCFunction)timed_feed, METH_VARARGS,
     "feed(data, now=None) -> bad runs: records read from the FIFO (View.feed)"},
    {"settle", (PyCFunction)timed_settle, METH_O,
     "settle(horizon): every frame sent by then is known; decide up to it"},
    {"take", (PyCFunction)timed_take, METH_O,
     "take(now) -> [(flags, dlc, aid, sof, eof, data)]: the frames decided that ended by then"},
    {"set_filter", (PyCFunction)(void (*)(void))timed_set_filter, METH_FASTCALL,
     "set_filter(map, accept): Acceptance.map and the Acceptance (None, None: every frame)"},
    {"close", (PyCFunction)timed_close, METH_NOARGS, "release the bus map (no sync after it)"},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef timed_members[] = {
    {"bad", T_ULONGLONG, offsetof(Timed, bad), READONLY, "runs of bytes that were no valid record"},
    {"horizon", T_DOUBLE, offsetof(Timed, horizon), READONLY, "every frame sent by then is known"},
    {"bus_free", T_DOUBLE, offsetof(Timed, bus_free), READONLY, "when the last decided slot ends"},
    {NULL, 0, 0, 0, NULL},
};

static PyGetSetDef timed_getset[] = {
    {"pending", (getter)timed_pending, NULL, "frames submitted and not yet on the wire", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject TimedType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "rig.bus.embedded._fast.Timed",
    .tp_basicsize = sizeof(Timed),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Timed(fifo, sock, syncfd, map, stamp_at, parser, channel, bitrate, duration, "
              "min_time, keep_own=False)(timeout) -> list | None | False",
    .tp_methods = timed_methods,
    .tp_members = timed_members,
    .tp_getset = timed_getset,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)timed_init,
    .tp_dealloc = (destructor)timed_dealloc,
    .tp_call = (ternaryfunc)timed_call,
};

static PyMethodDef module_methods[] = {
    {"classic_bits", classic_bits, METH_VARARGS,
     "classic_bits(arbitration_id, extended, remote, dlc, data) -> bits on the wire"},
    {"set_ceiling", set_ceiling, METH_O,
     "set_ceiling(priority): the bus lock's SCHED_FIFO ceiling for threads on the normal scheduler (0: off)"},
    {"hold", py_hold, METH_NOARGS,
     "hold(): this process is about to take a bus lock (a stop from the terminal waits for let_go)"},
    {"let_go", py_let_go, METH_NOARGS,
     "let_go(): this process let go of a bus lock it counted with hold()"},
    {"defer_job_stop", defer_job_stop, METH_NOARGS,
     "defer_job_stop() -> bool: SIGTSTP waits while a bus lock is held (where SIGTSTP has its default)"},
    {NULL, NULL, 0, NULL},
};

/* -- the module -------------------------------------------------------------- */
static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "rig.bus.embedded._fast",
    "The embedded bus's per-frame path in C (see _fast.c).", -1, module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__fast(void)
{
    for (int f = 0; f < N_FIELDS; f++)
        if ((field_str[f] = PyUnicode_InternFromString(field_names[f])) == NULL)
            return NULL;
    PyTypeObject *types[] = {&ParserType, &ReceiverType, &SenderType, &TimedType};
    for (size_t i = 0; i < sizeof types / sizeof types[0]; i++)
        if (PyType_Ready(types[i]) < 0)
            return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "Parser", (PyObject *)&ParserType) < 0
            || PyModule_AddObjectRef(m, "Receiver", (PyObject *)&ReceiverType) < 0
            || PyModule_AddObjectRef(m, "Sender", (PyObject *)&SenderType) < 0
            || PyModule_AddObjectRef(m, "Timed", (PyObject *)&TimedType) < 0
            /* wire.FAST_API: raised with every change of what Python asks of this module */
            || PyModule_AddIntConstant(m, "API", 2) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
