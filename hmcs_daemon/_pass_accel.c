/*
 * Compiled twin of the common case of NodePipeline._process_frames' per-frame loop
 * (hmcs_daemon/pipeline.py holds the reference and the rules; hmcs_daemon/clock.py the clock mapping).
 *
 *   frames(pipe, clock, t_dev, seq, t_host, start, idx, t_mapped, counters, dts) -> int
 *
 * Takes the frames start, start + 1, ... of one chunk (t_dev, seq: lists of float / int; t_host: the
 * chunk's arrival time) for as long as each is the common case, and does for each exactly what the
 * Python loop does: the counters, the time step, the sequence gaps, the device-to-host clock mapping
 * (ClockMapper.update; where a window closes, its own _close_window is called), and appends the frame's
 * index, mapped time, counters (a tuple in the counters' order) and time step to the lists given. It
 * returns the index of the first frame it did not take (len(t_dev) when it took them all): the first
 * after a (re)start, a time step out of (0, gap_reset_s], a silence of the arrivals or a non-finite
 * time; the Python loop handles that frame and calls again. The pipeline's and the clock's state is read from
 * their attributes at the call and written back before it returns, so both loops share one state. The
 * same double operations in the same order (no fused multiply-add): the same values to the bit.
 *
 *   chunk(...)      a whole chunk through that loop, the filter call and its NodeBlock (below)
 *   read_pass(...)  a pass of the shared I/O thread over its ready links: read, decode, fuse (below)
 *   settle(...)     the node counters and latencies of a pass once the outputs have its blocks
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <math.h>
#include <time.h>
#include <sys/epoll.h>
#include <unistd.h>

#include "../drivers/formats/_slots.h"

#ifdef HMCS_NUMPY  /* setup.py builds with numpy's headers: a chunk's states array made without a Python call */
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#endif

#define SEQ_MODULUS 65536
#define MAX_KEYS 32

static PyObject *s_prev_t_dev, *s_prev_t_host, *s_prev_seq, *s_pending_reinit, *s_gap_reset_s,
    *s_silence_reset_s, *s_counters, *s_samples, *s_outputs, *s_seq_gaps, *s_lost, *s_win_start, *s_window_s,
    *s_win_min, *s_t_ref, *s_a, *s_b, *s_close_window;

/*
 * The pipeline's and its clock's own attributes, read and written in their __dict__ (Plain): what getattr
 * and setattr do with a name that is no data descriptor of the class, without the class lookup each of
 * them takes (about two thirds of their instructions, and a dozen of them per chunk). plain_open checks
 * once per class that it is such a class (the generic getattr and setattr, a __dict__, and none of the
 * names this file uses a property, slot or other data descriptor of it); for any other object `dict` is
 * NULL and every access goes by getattr / setattr. A name missing from the dict (a class attribute) is
 * read by getattr too.
 */
typedef struct { PyObject *obj, *dict; } Plain;

static PyObject *const *plain_names;  /* every name read or written through a Plain (module init) */
static int n_plain_names;
#define PLAIN_TYPES 16
static PyTypeObject *plain_ok[PLAIN_TYPES], *plain_not[PLAIN_TYPES];  /* classes checked: yes / no */

static int plain_class(PyTypeObject *t)
{
    for (int k = 0; k < PLAIN_TYPES; k++) {
        if (plain_ok[k] == t) return 1;
        if (plain_not[k] == t) return 0;
    }
    int ok = t->tp_getattro == PyObject_GenericGetAttr && t->tp_setattro == PyObject_GenericSetAttr
             && t->tp_dictoffset != 0;
    for (int k = 0; ok && k < n_plain_names; k++) {
        PyObject *d = PyObject_GetAttr((PyObject *)t, plain_names[k]);
        if (d == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_AttributeError)) return -1;
            PyErr_Clear();  /* an instance attribute only */
            continue;
        }
        ok = Py_TYPE(d)->tp_descr_set == NULL;  /* a property, slot or other data descriptor: by getattr */
        Py_DECREF(d);
    }
    PyTypeObject **memo = ok ? plain_ok : plain_not;
    for (int k = 0; k < PLAIN_TYPES; k++)
        if (memo[k] == NULL) { memo[k] = t; break; }
    return ok;
}

/* 0, or -1 with an exception; plain_close releases it */
static int plain_open(Plain *p, PyObject *obj)
{
    p->obj = obj;
    p->dict = NULL;
    int ok = plain_class(Py_TYPE(obj));
    if (ok < 0) return -1;
    if (ok && (p->dict = PyObject_GenericGetDict(obj, NULL)) == NULL) return -1;
    if (p->dict != NULL && !PyDict_CheckExact(p->dict)) Py_CLEAR(p->dict);
    return 0;
}

static void plain_close(Plain *p) { Py_CLEAR(p->dict); }

/* obj.name (a new reference), or NULL with an exception */
static PyObject *plain_get(const Plain *p, PyObject *name)
{
    if (p->dict != NULL) {
        PyObject *v = PyDict_GetItemWithError(p->dict, name);  /* borrowed */
        if (v != NULL) { Py_INCREF(v); return v; }
        if (PyErr_Occurred()) return NULL;
    }
    return PyObject_GetAttr(p->obj, name);
}

/* obj.name = v: 0, or -1 with an exception */
static int plain_set(const Plain *p, PyObject *name, PyObject *v)
{
    return p->dict != NULL ? PyDict_SetItem(p->dict, name, v) : PyObject_SetAttr(p->obj, name, v);
}

/* the clock's window minimum written back as ClockMapper keeps it: a tuple (host time, offset) */
static int set_win_min(const Plain *clock, double t, double d)
{
    PyObject *wt = PyFloat_FromDouble(t), *wd = PyFloat_FromDouble(d);
    PyObject *wm = wt != NULL && wd != NULL ? PyTuple_Pack(2, wt, wd) : NULL;
    int r;
    Py_XDECREF(wt);
    Py_XDECREF(wd);
    if (wm == NULL) return -1;
    r = plain_set(clock, s_win_min, wm);
    Py_DECREF(wm);
    return r;
}

static int get_double(const Plain *obj, PyObject *name, double *out)
{
    PyObject *v = plain_get(obj, name);
    if (v == NULL) return -1;
    if (!PyFloat_CheckExact(v)) {  /* an int or another number: let the Python loop handle it */
        int ok = PyLong_CheckExact(v);
        if (ok) {
            *out = PyLong_AsDouble(v);
            Py_DECREF(v);
            if (*out == -1.0 && PyErr_Occurred()) return -1;
            return 0;
        }
        Py_DECREF(v);
        return 1;
    }
    *out = PyFloat_AS_DOUBLE(v);
    Py_DECREF(v);
    return 0;
}

static int set_double(const Plain *obj, PyObject *name, double value)
{
    PyObject *v = PyFloat_FromDouble(value);
    if (v == NULL) return -1;
    int r = plain_set(obj, name, v);
    Py_DECREF(v);
    return r;
}

static int append_new(PyObject *list, PyObject *item)
{
    if (item == NULL) return -1;
    int r = PyList_Append(list, item);
    Py_DECREF(item);
    return r;
}


/*
 * The counters of a compiled chunk's rows (NodeBlock.counters): the sequence of one tuple per row, in the
 * counters' order, that the Python loop makes, with the tuples made when read (by index, iteration or
 * comparison). A chunk's rows differ only in the four counts the loop changes (samples, outputs, seq_gaps,
 * lost), so it holds the other values once and those four per row: one object a chunk instead of a list,
 * a tuple per row and their ints, made and freed for every chunk whether or not anything reads them.
 * Equal to a list or tuple of the same tuples; pickled as that list. RowCounters(rows) holds a list of
 * rows made otherwise (the Python loop's: NodeBlock.__init__ wraps its counters so), so that every block's
 * counters are of one type.
 */
typedef union { PyObject *o; long long v; } Cell;
typedef struct {
    PyObject_VAR_HEAD
    Py_ssize_t n;  /* rows */
    PyObject *rows;  /* RowCounters(rows): that list, the rest unused; else NULL */
    int nk, kv[4];  /* keys; the indices of samples, outputs, seq_gaps, lost */
    Cell cell[1];  /* nk values (the four counts' entries unused), then 4 counts per row */
} RowCounters;

static PyTypeObject RowCountersType;

/* capacity for `rows` rows of nk keys; vals[k] taken (new references) for every k not in kv */
static RowCounters *rc_new(int nk, const int kv[4], PyObject *const *vals, Py_ssize_t rows)
{
    RowCounters *rc = PyObject_NewVar(RowCounters, &RowCountersType, nk + 4 * rows);
    if (rc == NULL) return NULL;
    rc->n = 0;
    rc->rows = NULL;
    rc->nk = nk;
    memcpy(rc->kv, kv, sizeof rc->kv);
    for (int k = 0; k < nk; k++) {
        int varies = k == kv[0] || k == kv[1] || k == kv[2] || k == kv[3];
        rc->cell[k].o = varies ? NULL : vals[k];
        Py_XINCREF(rc->cell[k].o);
    }
    return rc;
}

/* RowCounters(rows): the list of the rows' tuples as it is (another iterable: as a list) */
static PyObject *rc_py_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    PyObject *rows;
    if (kwds != NULL && PyDict_GET_SIZE(kwds) != 0) {
        PyErr_SetString(PyExc_TypeError, "RowCounters(rows) takes no keyword arguments");
        return NULL;
    }
    if (!PyArg_ParseTuple(args, "O:RowCounters", &rows)) return NULL;
    rows = PyList_CheckExact(rows) ? Py_NewRef(rows) : PySequence_List(rows);
    if (rows == NULL) return NULL;
    RowCounters *rc = PyObject_NewVar(RowCounters, type, 0);
    if (rc == NULL) { Py_DECREF(rows); return NULL; }
    rc->rows = rows;
    rc->n = PyList_GET_SIZE(rows);
    rc->nk = 0;
    return (PyObject *)rc;
}

static void rc_dealloc(RowCounters *rc)
{
    for (int k = 0; k < rc->nk; k++) Py_XDECREF(rc->cell[k].o);
    Py_XDECREF(rc->rows);
    PyObject_Free(rc);
}

static Py_ssize_t rc_len(RowCounters *rc) { return rc->rows != NULL ? PyList_GET_SIZE(rc->rows) : rc->n; }

/* row i's tuple (a new reference) */
static PyObject *rc_item(RowCounters *rc, Py_ssize_t i)
{
    if (rc->rows != NULL) {
        PyObject *x = PyList_GetItem(rc->rows, i);
        return x == NULL ? NULL : Py_NewRef(x);
    }
    if (i < 0 || i >= rc->n) {
        PyErr_SetString(PyExc_IndexError, "counters index out of range");
        return NULL;
    }
    PyObject *row = PyTuple_New(rc->nk);
    if (row == NULL) return NULL;
    const Cell *c = rc->cell + rc->nk + 4 * i;
    for (int k = 0; k < rc->nk; k++) {
        PyObject *x = rc->cell[k].o;
        if (x != NULL) Py_INCREF(x);
        else {
            int j = k == rc->kv[0] ? 0 : k == rc->kv[1] ? 1 : k == rc->kv[2] ? 2 : 3;
            if ((x = PyLong_FromLongLong(c[j].v)) == NULL) { Py_DECREF(row); return NULL; }
        }
        PyTuple_SET_ITEM(row, k, x);
    }
    return row;
}

/* the rows as a list of tuples (a new reference) */
static PyObject *rc_list(RowCounters *rc)
{
    if (rc->rows != NULL) return PyList_GetSlice(rc->rows, 0, PyList_GET_SIZE(rc->rows));
    PyObject *out = PyList_New(rc->n);
    for (Py_ssize_t i = 0; out != NULL && i < rc->n; i++) {
        PyObject *row = rc_item(rc, i);
        if (row == NULL) Py_CLEAR(out);
        else PyList_SET_ITEM(out, i, row);
    }
    return out;
}

static PyObject *rc_richcompare(PyObject *a, PyObject *b, int op)
{
    if ((op != Py_EQ && op != Py_NE) || !Py_IS_TYPE(a, &RowCountersType)
        || !(PyList_Check(b) || PyTuple_Check(b) || Py_IS_TYPE(b, &RowCountersType)))
        Py_RETURN_NOTIMPLEMENTED;
    PyObject *la = rc_list((RowCounters *)a);
    PyObject *lb = la == NULL ? NULL : Py_IS_TYPE(b, &RowCountersType) ? rc_list((RowCounters *)b)
                                                                       : PySequence_List(b);
    PyObject *res = lb == NULL ? NULL : PyObject_RichCompare(la, lb, op);
    Py_XDECREF(la);
    Py_XDECREF(lb);
    return res;
}

static PyObject *rc_reduce(RowCounters *rc, PyObject *Py_UNUSED(ignored))
{
    PyObject *l = rc_list(rc);
    return l == NULL ? NULL : Py_BuildValue("(O(N))", (PyObject *)&PyList_Type, l);
}

static PyObject *rc_repr(RowCounters *rc)
{
    PyObject *l = rc_list(rc);
    if (l == NULL) return NULL;
    PyObject *r = PyUnicode_FromFormat("RowCounters(%R)", l);
    Py_DECREF(l);
    return r;
}

static PySequenceMethods rc_as_sequence = {
    .sq_length = (lenfunc)rc_len,
    .sq_item = (ssizeargfunc)rc_item,
};

static PyMethodDef rc_methods[] = {
    {"__reduce__", (PyCFunction)rc_reduce, METH_NOARGS, "pickled as the list of its tuples"},
    {NULL, NULL, 0, NULL}
};

static PyTypeObject RowCountersType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "hmcs_daemon._pass_accel.RowCounters",
    .tp_basicsize = offsetof(RowCounters, cell),
    .tp_itemsize = sizeof(Cell),
    .tp_dealloc = (destructor)rc_dealloc,
    .tp_repr = (reprfunc)rc_repr,
    .tp_as_sequence = &rc_as_sequence,
    .tp_hash = PyObject_HashNotImplemented,
    .tp_richcompare = rc_richcompare,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The counters of a compiled chunk's rows: a sequence of one tuple per row (see the source).",
    .tp_methods = rc_methods,
    .tp_new = rc_py_new,
};

/* The loop (see the top of the file): the index of the first frame not taken, or -1 with an exception.
   idx NULL: the indices are not listed (they are start, start + 1, ...); keys not NULL: *keys is set to
   the counters' keys as a tuple (a new reference) once they are read, else left NULL. */
static Py_ssize_t take_plain(const Plain *P, const Plain *C, PyObject *t_devs, PyObject *seqs, double t_host,
                             Py_ssize_t start, PyObject *idx, PyObject *t_mapped, PyObject *counters, PyObject *dts,
                             PyObject **keys_out, PyObject **rc_out);

/* take_plain with the pipeline's attributes open already */
static Py_ssize_t take_open(const Plain *P, PyObject *clock, PyObject *t_devs, PyObject *seqs, double t_host,
                            Py_ssize_t start, PyObject *idx, PyObject *t_mapped, PyObject *counters, PyObject *dts,
                            PyObject **keys_out, PyObject **rc_out)
{
    Plain C;  /* the clock's attributes */
    if (plain_open(&C, clock) < 0) return -1;
    Py_ssize_t r = take_plain(P, &C, t_devs, seqs, t_host, start, idx, t_mapped, counters, dts, keys_out, rc_out);
    plain_close(&C);
    return r;
}

static Py_ssize_t take(PyObject *pipe, PyObject *clock, PyObject *t_devs, PyObject *seqs, double t_host,
                       Py_ssize_t start, PyObject *idx, PyObject *t_mapped, PyObject *counters, PyObject *dts,
                       PyObject **keys_out)
{
    Plain P;  /* the pipeline's attributes */
    if (plain_open(&P, pipe) < 0) return -1;
    Py_ssize_t r = take_open(&P, clock, t_devs, seqs, t_host, start, idx, t_mapped, counters, dts, keys_out, NULL);
    plain_close(&P);
    return r;
}

static Py_ssize_t take_plain(const Plain *P, const Plain *C, PyObject *t_devs, PyObject *seqs, double t_host,
                             Py_ssize_t start, PyObject *idx, PyObject *t_mapped, PyObject *counters, PyObject *dts,
                             PyObject **keys_out, PyObject **rc_out)
{
    RowCounters *rc = NULL;  /* counters NULL: the rows' counters go to a RowCounters, *rc_out */
    Py_ssize_t n = PyList_GET_SIZE(t_devs);
    if (PyList_GET_SIZE(seqs) != n) {
        PyErr_SetString(PyExc_ValueError, "t_dev and seq differ in length");
        return -1;
    }
    if (start < 0 || start >= n || !isfinite(t_host)) return start < 0 ? 0 : start;

    double prev_t_dev, prev_t_host, gap_reset_s, silence_reset_s;
    double win_start, window_s, win_min_d, t_ref, a, b;
    long long prev_seq, clock_samples;
    int r;
    if ((r = get_double(P, s_prev_t_dev, &prev_t_dev)) != 0
        || (r = get_double(P, s_prev_t_host, &prev_t_host)) != 0
        || (r = get_double(P, s_gap_reset_s, &gap_reset_s)) != 0
        || (r = get_double(P, s_silence_reset_s, &silence_reset_s)) != 0
        || (r = get_double(C, s_win_start, &win_start)) != 0
        || (r = get_double(C, s_window_s, &window_s)) != 0
        || (r = get_double(C, s_t_ref, &t_ref)) != 0
        || (r = get_double(C, s_a, &a)) != 0
        || (r = get_double(C, s_b, &b)) != 0)
        return r < 0 ? -1 : start;
    if (prev_t_dev != prev_t_dev) return start;  /* the first sample after a (re)start */

    /* the sequence number and the clock's sample count */
    PyObject *v = plain_get(P, s_prev_seq);
    if (v == NULL) return -1;
    int seq_ok = PyLong_CheckExact(v);
    prev_seq = seq_ok ? PyLong_AsLongLong(v) : 0;
    Py_DECREF(v);
    if (!seq_ok) return start;  /* None: no previous sequence number */
    if (prev_seq == -1 && PyErr_Occurred()) return -1;
    v = plain_get(C, s_samples);
    if (v == NULL) return -1;
    int cs_ok = PyLong_CheckExact(v);
    clock_samples = cs_ok ? PyLong_AsLongLong(v) : 0;
    Py_DECREF(v);
    if (!cs_ok || clock_samples <= 0) {
        if (PyErr_Occurred()) return -1;
        return start;
    }
    PyObject *win_min = plain_get(C, s_win_min);  /* (t_dev, d) of the current window's minimum */
    if (win_min == NULL) return -1;
    if (!PyTuple_CheckExact(win_min) || PyTuple_GET_SIZE(win_min) != 2
        || !PyFloat_CheckExact(PyTuple_GET_ITEM(win_min, 1))) {
        Py_DECREF(win_min);
        return start;
    }
    win_min_d = PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(win_min, 1));

    /* the counters, in their order: the four this loop changes found by name */
    PyObject *cdict = plain_get(P, s_counters);
    if (cdict == NULL) { Py_DECREF(win_min); return -1; }
    PyObject *keys[MAX_KEYS], *vals[MAX_KEYS];
    long long cv[MAX_KEYS];
    int nk = 0, k_samples = -1, k_outputs = -1, k_gaps = -1, k_lost = -1, usable = PyDict_CheckExact(cdict);
    Py_ssize_t pos = 0;
    PyObject *key, *val;
    while (usable && PyDict_Next(cdict, &pos, &key, &val)) {
        if (nk == MAX_KEYS || !PyLong_CheckExact(val) || !PyUnicode_CheckExact(key)) { usable = 0; break; }
        cv[nk] = PyLong_AsLongLong(val);
        if (cv[nk] == -1 && PyErr_Occurred()) { usable = 0; PyErr_Clear(); break; }
        keys[nk] = key;
        vals[nk] = val;
        /* the keys are the pipeline's interned string literals: the same objects as these */
        if (key == s_samples) k_samples = nk;
        else if (key == s_outputs) k_outputs = nk;
        else if (key == s_seq_gaps) k_gaps = nk;
        else if (key == s_lost) k_lost = nk;
        nk++;
    }
    for (int k = 0; usable && (k_samples < 0 || k_outputs < 0 || k_gaps < 0 || k_lost < 0) && k < nk; k++) {
        /* not found so: equal strings that are other objects */
        if (PyUnicode_Compare(keys[k], s_samples) == 0) k_samples = k;
        else if (PyUnicode_Compare(keys[k], s_outputs) == 0) k_outputs = k;
        else if (PyUnicode_Compare(keys[k], s_seq_gaps) == 0) k_gaps = k;
        else if (PyUnicode_Compare(keys[k], s_lost) == 0) k_lost = k;
    }
    if (!usable || k_samples < 0 || k_outputs < 0 || k_gaps < 0 || k_lost < 0) {
        Py_DECREF(cdict);
        Py_DECREF(win_min);
        if (PyErr_Occurred()) return -1;
        return start;
    }
    for (int k = 0; k < nk; k++) Py_INCREF(vals[k]);  /* the row tuples share the unchanged values */
    long long made[MAX_KEYS];  /* the value each vals[k] holds: a new int only when a count changed */
    PyObject *orig[MAX_KEYS];  /* the dict's values (it holds them): written back only when changed */
    for (int k = 0; k < nk; k++) { made[k] = cv[k]; orig[k] = vals[k]; }

    /* a row that carries reinit = 1 (the first after a restart, which the Python loop takes anyway) */
    v = plain_get(P, s_pending_reinit);
    if (v == NULL) goto error;
    int pending = PyObject_IsTrue(v);
    Py_DECREF(v);
    if (pending != 0) {
        for (int k = 0; k < nk; k++) Py_DECREF(vals[k]);
        Py_DECREF(cdict);
        Py_DECREF(win_min);
        if (pending < 0) return -1;
        return start;
    }

    if (counters == NULL) {
        const int kv[4] = {k_samples, k_outputs, k_gaps, k_lost};
        if ((rc = rc_new(nk, kv, vals, n - start)) == NULL) goto error;
    }
    double new_win_t = NAN;
    int win_changed = 0, a_changed = 0;  /* _a written back only when this loop changed it */
    Py_ssize_t i = start;
    for (; i < n; i++) {
        PyObject *td = PyList_GET_ITEM(t_devs, i), *sq = PyList_GET_ITEM(seqs, i);
        if (!PyFloat_CheckExact(td) || !PyLong_CheckExact(sq)) break;
        double t_dev = PyFloat_AS_DOUBLE(td);
        double dt = t_dev - prev_t_dev;
        double gap = t_host - prev_t_host;
        if (!(0.0 < dt && dt <= gap_reset_s) || gap > silence_reset_s) break;  /* stale, a gap, a silence */
        if (!isfinite(t_dev)) break;
        int closes = t_dev - win_start >= window_s;  /* the clock closes a window at this frame */
        long long seq = PyLong_AsLongLong(sq);
        if (seq == -1 && PyErr_Occurred()) goto error;
        /* from here on the frame is taken */
        cv[k_samples] += 1;
        long long step = (seq - prev_seq) % SEQ_MODULUS;
        if (step < 0) step += SEQ_MODULUS;
        if (step > 1) {
            cv[k_gaps] += 1;
            cv[k_lost] += step - 1;
        }
        prev_seq = seq;
        prev_t_dev = t_dev;
        prev_t_host = t_host;
        /* ClockMapper.update */
        double d = t_host - t_dev;
        clock_samples += 1;
        if (closes) {
            /* ClockMapper._close_window itself (Python: the fit of the window minima), with the clock's
               state of this loop written back first and read again after */
            if (win_changed) {
                if (set_win_min(C, new_win_t, win_min_d) < 0) goto error;
                win_changed = 0;
            }
            if (a_changed && set_double(C, s_a, a) < 0) goto error;
            a_changed = 0;  /* read again below */
            PyObject *res = PyObject_CallMethodOneArg(C->obj, s_close_window, td);
            if (res == NULL) goto error;
            Py_DECREF(res);
            PyObject *wm = plain_get(C, s_win_min);
            if (wm == NULL) goto error;
            int ok = PyTuple_CheckExact(wm) && PyTuple_GET_SIZE(wm) == 2 && PyFloat_CheckExact(PyTuple_GET_ITEM(wm, 1));
            if (ok) win_min_d = PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(wm, 1));
            Py_DECREF(wm);
            if (!ok || get_double(C, s_win_start, &win_start) != 0 || get_double(C, s_t_ref, &t_ref) != 0
                || get_double(C, s_a, &a) != 0 || get_double(C, s_b, &b) != 0) {
                if (!PyErr_Occurred())
                    PyErr_SetString(PyExc_TypeError, "ClockMapper._close_window left a state that is not floats");
                goto error;
            }
        }
        if (d < win_min_d) {
            win_min_d = d;
            new_win_t = t_dev;
            win_changed = 1;
        }
        double off = a + b * (t_dev - t_ref);
        double below = off - d;
        if (below > 0.0) {
            a -= below;
            a_changed = 1;
            off = a + b * (t_dev - t_ref);
        }
        double tm = t_dev + off;
        cv[k_outputs] += 1;
        if (rc != NULL) {  /* the four counts of the row */
            Cell *c = rc->cell + nk + 4 * rc->n++;
            c[0].v = cv[k_samples]; c[1].v = cv[k_outputs]; c[2].v = cv[k_gaps]; c[3].v = cv[k_lost];
            if ((idx != NULL && append_new(idx, PyLong_FromSsize_t(i)) < 0)
                || append_new(t_mapped, PyFloat_FromDouble(tm)) < 0 || append_new(dts, PyFloat_FromDouble(dt)) < 0)
                goto error;
            continue;
        }
        PyObject *row = PyTuple_New(nk);
        if (row == NULL) goto error;
        for (int k = 0; k < nk; k++) {
            PyObject *x;
            if ((k == k_samples || k == k_outputs || k == k_gaps || k == k_lost) && cv[k] != made[k]) {
                x = PyLong_FromLongLong(cv[k]);
                if (x == NULL) { Py_DECREF(row); goto error; }
                Py_DECREF(vals[k]);
                vals[k] = x;
                made[k] = cv[k];
            }
            Py_INCREF(vals[k]);
            PyTuple_SET_ITEM(row, k, vals[k]);
        }
        if (append_new(counters, row) < 0 || (idx != NULL && append_new(idx, PyLong_FromSsize_t(i)) < 0)
            || append_new(t_mapped, PyFloat_FromDouble(tm)) < 0 || append_new(dts, PyFloat_FromDouble(dt)) < 0)
            goto error;
    }
    if (i > start) {  /* write the state back */
        for (int k = 0; k < nk; k++) {
            if (!(k == k_samples || k == k_outputs || k == k_gaps || k == k_lost)) continue;
            if (cv[k] != made[k]) {  /* (the rows' tuples were not made: a RowCounters has them) */
                PyObject *x = PyLong_FromLongLong(cv[k]);
                if (x == NULL) goto error;
                Py_DECREF(vals[k]);
                vals[k] = x;
                made[k] = cv[k];
            }
            if (vals[k] != orig[k] && PyDict_SetItem(cdict, keys[k], vals[k]) < 0) goto error;
        }
        PyObject *ps = PyLong_FromLongLong(prev_seq), *cs = PyLong_FromLongLong(clock_samples);
        if (ps == NULL || cs == NULL || plain_set(P, s_prev_seq, ps) < 0
            || plain_set(C, s_samples, cs) < 0) {
            Py_XDECREF(ps);
            Py_XDECREF(cs);
            goto error;
        }
        Py_DECREF(ps);
        Py_DECREF(cs);
        if (set_double(P, s_prev_t_dev, prev_t_dev) < 0 || set_double(P, s_prev_t_host, prev_t_host) < 0
            || (a_changed && set_double(C, s_a, a) < 0))
            goto error;
        if (win_changed && set_win_min(C, new_win_t, win_min_d) < 0)
            goto error;
    }
    if (keys_out != NULL && *keys_out == NULL) {  /* the keys, in the counters' order */
        PyObject *kt = PyTuple_New(nk);
        if (kt == NULL) goto error;
        for (int k = 0; k < nk; k++) {
            Py_INCREF(keys[k]);
            PyTuple_SET_ITEM(kt, k, keys[k]);
        }
        *keys_out = kt;
    }
    for (int k = 0; k < nk; k++) Py_DECREF(vals[k]);
    Py_DECREF(cdict);
    Py_DECREF(win_min);
    if (rc_out != NULL) *rc_out = (PyObject *)rc;
    else Py_XDECREF(rc);
    return i;
error:
    for (int k = 0; k < nk; k++) Py_DECREF(vals[k]);
    Py_DECREF(cdict);
    Py_DECREF(win_min);
    Py_XDECREF(rc);
    return -1;
}

static PyObject *frames(PyObject *self, PyObject *args)
{
    PyObject *pipe, *clock, *t_devs, *seqs, *idx, *t_mapped, *counters, *dts;
    double t_host;
    Py_ssize_t start;
    if (!PyArg_ParseTuple(args, "OOO!O!dnO!O!O!O!", &pipe, &clock, &PyList_Type, &t_devs, &PyList_Type, &seqs,
                          &t_host, &start, &PyList_Type, &idx, &PyList_Type, &t_mapped, &PyList_Type, &counters,
                          &PyList_Type, &dts))
        return NULL;
    Py_ssize_t i = take(pipe, clock, t_devs, seqs, t_host, start, idx, t_mapped, counters, dts, NULL);
    return i < 0 ? NULL : PyLong_FromSsize_t(i);
}

#define N_FR 9
static PyObject *S_FR[N_FR];  /* FrameRows' attributes read */
static const char *FR_NAMES[N_FR] = {"t_dev", "seq", "t_host", "gyr", "acc", "mag", "has_mag", "n", "node"};
enum { F_T_DEV, F_SEQ, F_T_HOST, F_GYR, F_ACC, F_MAG, F_HAS_MAG, F_N, F_NODE };
static Slots fr_slots;  /* ... as slots of the decoder's FrameRows (another class: by name) */
#define N_BLOCK 20
static PyObject *S_BL[N_BLOCK];
static Slots bl_slots;  /* NodeBlock's slots, in BL_NAMES' order (every slot __init__ sets) */
static const char *BL_NAMES[N_BLOCK] = {"node", "segment", "_samples", "t_mapped", "t_arrival", "q_sensor",
                                        "q_segment", "states", "internals_kind", "internals", "counter_keys",
                                        "counters", "reinit", "aligned", "bias_valid", "link", "_rows", "frames",
                                        "index", "n"};
enum { B_FRAMES = 17, B_N = 19 };
static PyObject *s_name, *s_segment, *s_empty, *s_q_index, *s_one, *s_zero;

/* obj's attribute names[k] (a new reference): from its slot when obj is of the class s has the slots of,
   else by name */
static inline PyObject *attr_of(const Slots *s, PyObject *obj, int k, PyObject *const *names)
{
    return Py_TYPE(obj) == s->type ? slot_get(s, obj, k) : PyObject_GetAttr(obj, names[k]);
}

/* frames' attribute k of FR_NAMES (a new reference); the first frames seen give fr_slots its class (the
   decoder's FrameRows; read_pass sets it from its frame_rows argument) */
static PyObject *frames_attr(PyObject *fr, int k)
{
    if (fr_slots.type == NULL && slots_init(&fr_slots, (PyObject *)Py_TYPE(fr), S_FR, N_FR) < 0)
        PyErr_Clear();  /* not a class with those slots: by name */
    return attr_of(&fr_slots, fr, k, S_FR);
}

/* chunk(pipe, clock, frames, arrays_fn, width, kind, keys, link, empty, block_cls) -> the chunk's block,
   or (next, idx, t_mapped, counters, dts) when the loop did not take every frame (the Python loop goes on).
   When it took them all: states = empty((n, width)); arrays_fn(gyr, acc, mag, has_mag, dts, None, states);
   the block (block_cls, NodeBlock, its attributes set as NodeBlock.__init__ sets them) with q = states[:, :4]
   as q_sensor and q_segment (the caller passes no aligner), every row's arrival the chunk's. */
static PyObject *chunk_impl(PyObject *const *args, const Plain *P_open)
{
    Plain P_own = {NULL, NULL};  /* the pipeline's attributes (P_open: the caller's, open already) */
    const Plain *P = P_open;
    if (P == NULL) {
        if (plain_open(&P_own, args[0]) < 0) return NULL;
        P = &P_own;
    }
    PyObject *clock = args[1], *fr = args[2], *arrays_fn = args[3], *width = args[4];
    PyObject *block_cls = args[9], *empty = args[8], *keys = args[6], *keys_read = NULL;
    if (!PyType_Check(block_cls)) { PyErr_SetString(PyExc_TypeError, "chunk: block_cls must be a class"); return NULL; }
    PyObject *col[7] = {NULL};
    PyObject *idx = NULL, *t_mapped = NULL, *counters = NULL, *dts = NULL, *res = NULL;
    for (int k = 0; k < 7; k++)
        if ((col[k] = frames_attr(fr, k)) == NULL) goto done;
    if (!PyList_CheckExact(col[0]) || !PyList_CheckExact(col[1]) || !PyFloat_CheckExact(col[2])) {
        PyErr_SetString(PyExc_TypeError, "chunk: frames.t_dev and .seq must be lists, .t_host a float");
        goto done;
    }
    double t_host = PyFloat_AS_DOUBLE(col[2]);
    Py_ssize_t n = PyList_GET_SIZE(col[0]);
    t_mapped = PyList_New(0); dts = PyList_New(0);
    if (!t_mapped || !dts) goto done;
    /* the rows' counters as a RowCounters (a list of tuples for the Python loop when it goes on) */
    Py_ssize_t nxt = take_open(P, clock, col[0], col[1], t_host, 0, NULL, t_mapped, NULL, dts,
                               keys == NULL ? &keys_read : NULL, &counters);
    if (nxt < 0) goto done;
    if (nxt < n || n == 0) {  /* the frames 0 .. nxt - 1 taken */
        PyObject *rc = counters;
        counters = rc != NULL ? rc_list((RowCounters *)rc) : PyList_New(0);
        Py_XDECREF(rc);
        if (counters == NULL) goto done;
        if ((idx = PyList_New(nxt)) == NULL) goto done;
        for (Py_ssize_t i = 0; i < nxt; i++) {
            PyObject *x = PyLong_FromSsize_t(i);
            if (x == NULL) goto done;
            PyList_SET_ITEM(idx, i, x);
        }
        res = Py_BuildValue("(nOOOO)", nxt, idx, t_mapped, counters, dts);
        goto done;
    }
    if (keys == NULL) {  /* the counters' keys, as the loop read them (else from the counters now) */
        PyObject *cdict = keys_read == NULL ? plain_get(P, s_counters) : NULL;
        if (keys_read == NULL && (cdict == NULL || (keys_read = PySequence_Tuple(cdict)) == NULL)) {
            Py_XDECREF(cdict);
            goto done;
        }
        Py_XDECREF(cdict);
        keys = keys_read;
    }
    {
        PyObject *states = NULL, *q = NULL;
        Py_ssize_t w = PyLong_Check(width) ? PyLong_AsSsize_t(width) : -1;
        if (w == -1 && PyErr_Occurred()) goto done;
#ifdef HMCS_NUMPY
        if (w >= 4) {  /* empty((n, width)), as np.empty makes it */
            npy_intp dims[2] = {n, w};
            states = PyArray_SimpleNew(2, dims, NPY_DOUBLE);
        } else
#endif
        {
            PyObject *shape = Py_BuildValue("(nO)", n, width);
            if (shape == NULL) goto done;
            states = PyObject_CallOneArg(empty, shape);
            Py_DECREF(shape);
        }
        if (states == NULL) goto done;
        PyObject *fargs[7] = {col[3], col[4], col[5], col[6], dts, Py_None, states};
        PyObject *r = PyObject_Vectorcall(arrays_fn, fargs, 7, NULL);
        if (r == NULL) { Py_DECREF(states); goto done; }
        Py_DECREF(r);
#ifdef HMCS_NUMPY
        if (w >= 4 && PyArray_CheckExact(states)) {  /* states[:, :4], the same view slicing makes */
            PyArrayObject *st = (PyArrayObject *)states;
            npy_intp dims[2] = {n, 4};
            PyArray_Descr *descr = PyArray_DESCR(st);
            Py_INCREF(descr);
            q = PyArray_NewFromDescr(&PyArray_Type, descr, 2, dims, PyArray_STRIDES(st), PyArray_DATA(st),
                                     NPY_ARRAY_WRITEABLE, NULL);
            Py_INCREF(states);
            if (q != NULL && PyArray_SetBaseObject((PyArrayObject *)q, states) < 0) Py_CLEAR(q);  /* steals */
            else if (q == NULL) Py_DECREF(states);
        } else
#endif
        q = PyObject_GetItem(states, s_q_index);
        PyObject *arrival = PyList_New(n);
        PyObject *name = plain_get(P, s_name), *segment = plain_get(P, s_segment);
        PyObject *nn = PyLong_FromSsize_t(n);
        PyObject *obj = NULL;
        if (q && arrival && name && segment && nn) {
            for (Py_ssize_t i = 0; i < n; i++) {
                Py_INCREF(col[2]);
                PyList_SET_ITEM(arrival, i, col[2]);
            }
            if (slots_of(&bl_slots, block_cls, S_BL, N_BLOCK) == 0) {
                PyObject *vals[N_BLOCK] = {name, segment, Py_None, t_mapped, arrival, q, q, states, args[5], Py_None,
                                           keys, counters, s_empty, s_one, Py_None, args[7], Py_None, fr, Py_None,
                                           nn};
                obj = slots_new(&bl_slots, vals);
            }
        }
        Py_XDECREF(q); Py_XDECREF(arrival); Py_XDECREF(name); Py_XDECREF(segment); Py_XDECREF(nn);
        Py_DECREF(states);
        res = obj;
    }
done:
    for (int k = 0; k < 7; k++) Py_XDECREF(col[k]);
    Py_XDECREF(idx); Py_XDECREF(t_mapped); Py_XDECREF(counters); Py_XDECREF(dts); Py_XDECREF(keys_read);
    plain_close(&P_own);
    return res;
}

static PyObject *chunk(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError,
                        "chunk(pipe, clock, frames, arrays_fn, width, kind, keys, link, empty, block_cls)");
        return NULL;
    }
    return chunk_impl(args, NULL);
}

/*
 * The shared I/O thread's pass over its ready links (hmcs_daemon/supervisor.py, Supervisor._io_loop, holds
 * the reference: _Link.pump -> SerialTransport.read -> _Link.chunk -> _Link.route_frames, then
 * Supervisor._fuse_item at the end of the pass):
 *
 *   read_pass(sup, events, conns, live, blocks, done, slow, clock, frame_rows, clock_cls, empty, block_cls)
 *
 * events: epoll's [(fd, mask)] of the pass; conns: fd -> _Link. A link whose ``fast`` is a _FastRead
 * (supervisor.py: a device read with one read(2), no recorder, and what the pass needs of the connection,
 * looked up once: see _Link.fast_read) is read here, its
 * chunk stamped with CLOCK_MONOTONIC (time.monotonic) rounded to whole nanoseconds as _Link.chunk does,
 * decoded with its decoder's feed_rows, the watchdog's last_valid set (clock None: time.monotonic, read at
 * the read), and, in the common case of route_frames (one node known to the
 * link, still live, room in its queue bound), fused at once: the link's counters as
 * Supervisor._link_counters builds them, then the compiled chunk (NodePipeline.process_block's case with
 * no calibration, bias tracking or aligner), NodePipeline._process_frames where that stopped short, or
 * NodePipeline.process_block itself when the pipeline is not that case. Its block goes to ``blocks`` and
 * (nh, frames, block) to ``done`` (settle() finishes them once the outputs have the blocks). Anything
 * else goes the Python way: a link without ``fast``, or whose read(2) gave an end or an error, is appended
 * to ``slow`` (the caller pumps it: the read says again what happened); a chunk not of the common case
 * goes to link.route_frames (into the pass buffer, fused at the end of the pass). The caller holds the
 * worker's lock (one fusion worker, fused in the I/O thread).
 */
#define N_RP 47
static PyObject *S_RP[N_RP];
static const char *RP_NAMES[N_RP] = {
    "fast", "lh", "bytes_in", "t_last", "feed_rows", "last_valid", "backoff", "_n", "node", "accept_any",
    "route", "_work", "nh", "queued", "processed", "queue_size", "drops", "reconnects", "watchdog_trips",
    "decoder", "stats", "crc_errors", "resyncs", "pipe", "failed", "_kind", "filter", "update_rows_arrays",
    "corrector", "bias_tracker", "aligner", "startup_aligner", "frames_compiled", "clock", "route_frames",
    "process_block", "_process_frames", "outputs", "last_block", "latencies", "extend", "n", "t_arrival",
    "frames", "t_host", "worker", "t_dev"};
enum {
    R_FAST, R_LH, R_BYTES_IN, R_T_LAST, R_FEED_ROWS, R_LAST_VALID, R_BACKOFF, R_N_, R_NODE, R_ACCEPT_ANY,
    R_ROUTE, R_WORK, R_NH, R_QUEUED, R_PROCESSED, R_QUEUE_SIZE, R_DROPS, R_RECONNECTS, R_WATCHDOG_TRIPS,
    R_DECODER, R_STATS, R_CRC_ERRORS, R_RESYNCS, R_PIPE, R_FAILED, R_KIND, R_FILTER, R_UPDATE_ROWS_ARRAYS,
    R_CORRECTOR, R_BIAS_TRACKER, R_ALIGNER, R_STARTUP_ALIGNER, R_FRAMES_COMPILED, R_CLOCK, R_ROUTE_FRAMES,
    R_PROCESS_BLOCK, R_PROCESS_FRAMES, R_OUTPUTS, R_LAST_BLOCK, R_LATENCIES, R_EXTEND, R_NN, R_T_ARRIVAL,
    R_FRAMES, R_T_HOST, R_WORKER, R_T_DEV};

typedef struct {
    PyObject *mod, *sup, *live, *blocks, *done, *slow, *clock, *frame_rows, *clock_cls, *empty, *block_cls;
    PyObject *work;  /* sup._work: node name -> _NodeWork */
    long long queue_size;
} Pass;

static char read_buf[65536];  /* used under the interpreter lock only */

#define N_SV 10
static PyObject *S_SV[N_SV];  /* what serve reads of the supervisor */
static const char *SV_NAMES[N_SV] = {"_stop", "is_set", "acquire", "release", "_io_new", "read_pass_s",
                                     "read_timeout_s", "outputs", "handle_blocks", "measure_latency"};
enum { V_STOP, V_IS_SET, V_ACQUIRE, V_RELEASE, V_IO_NEW, V_READ_PASS_S, V_READ_TIMEOUT_S, V_OUTPUTS,
       V_HANDLE_BLOCKS, V_MEASURE_LATENCY };
static PyObject *s_clock_attr;  /* "_clock" */

/* a value got (a new reference, released here) as a C integer: 0; 1 (not an int: the caller goes the
   Python way); -1 with an exception (v NULL: the getter's exception stays) */
static int ll_of(PyObject *v, long long *out)
{
    if (v == NULL) return -1;
    int ok = PyLong_CheckExact(v);
    if (ok) *out = PyLong_AsLongLong(v);
    Py_DECREF(v);
    if (!ok) return 1;
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

/* ll_of of a Plain's attribute, and the attribute set from a C integer (the health counters: NodeHealth,
   LinkHealth, DecoderStats, Backoff) */
static int plain_ll(const Plain *p, PyObject *name, long long *out)
{
    return ll_of(plain_get(p, name), out);
}

static int plain_set_ll(const Plain *p, PyObject *name, long long value)
{
    PyObject *v = PyLong_FromLongLong(value);
    if (v == NULL) return -1;
    int r = plain_set(p, name, v);
    Py_DECREF(v);
    return r;
}

/* Supervisor._link_counters(nh), the same entries in the same order; ds: the decoder's stats (the object
   its ``stats`` property gives, taken when the link was handed to the I/O thread). prev: NULL, or the
   dict this made for the node's last chunk, given back (a new reference) while every value is the same
   object (a block does not change its ``link``: blocks may share it) */
static PyObject *link_counters(const Plain *nh, const Plain *lh, const Plain *ds, PyObject *prev)
{
    const Plain *src[5] = {nh, lh, lh, ds, ds};
    static const int names[5] = {R_DROPS, R_RECONNECTS, R_WATCHDOG_TRIPS, R_CRC_ERRORS, R_RESYNCS};
    PyObject *v[5] = {NULL}, *d = NULL;
    int same = prev != NULL && PyDict_CheckExact(prev) && PyDict_GET_SIZE(prev) == 5;
    Py_ssize_t pos = 0;
    for (int k = 0; k < 5; k++) {
        if ((v[k] = plain_get(src[k], S_RP[names[k]])) == NULL) goto done;
        if (same) {  /* prev's entries in their order (this function made it): the same keys and objects */
            PyObject *key, *old;
            same = PyDict_Next(prev, &pos, &key, &old) && key == S_RP[names[k]] && old == v[k];
        }
    }
    if (same) {
        d = prev;
        Py_INCREF(d);
        goto done;
    }
    if ((d = PyDict_New()) == NULL) goto done;
    for (int k = 0; k < 5; k++)
        if (PyDict_SetItem(d, S_RP[names[k]], v[k]) < 0) { Py_CLEAR(d); goto done; }
done:
    for (int k = 0; k < 5; k++) Py_XDECREF(v[k]);
    return d;
}

/* NodePipeline.process_block(frames, lc, failed): the compiled chunk when the pipeline is its case */
static PyObject *fuse(Pass *p, PyObject *pipe, PyObject *frames, PyObject *lc, PyObject *failed)
{
    PyObject *kind = NULL, *filt = NULL, *arrays_fn = NULL, *clock = NULL, *t_dev = NULL, *fc = NULL;
    PyObject *res = NULL;
    int fast = 1;
    Plain P, F = {NULL, NULL};  /* the pipeline's and its filter's attributes */
    if (plain_open(&P, pipe) < 0) return NULL;
    if ((kind = plain_get(&P, S_RP[R_KIND])) == NULL) goto done;
    if (!PyTuple_CheckExact(kind) || PyTuple_GET_SIZE(kind) != 2) fast = 0;  /* not yet known, or False */
    if (fast) {
        if ((filt = plain_get(&P, S_RP[R_FILTER])) == NULL || plain_open(&F, filt) < 0) goto done;
        if ((arrays_fn = plain_get(&F, S_RP[R_UPDATE_ROWS_ARRAYS])) == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_AttributeError)) goto done;
            PyErr_Clear();  /* a filter without it: process_block goes row by row */
            fast = 0;
        }
    }
    static const int must_be_none[4] = {R_CORRECTOR, R_BIAS_TRACKER, R_ALIGNER, R_STARTUP_ALIGNER};
    for (int k = 0; fast && k < 4; k++) {
        PyObject *v = plain_get(&P, S_RP[must_be_none[k]]);
        if (v == NULL) goto done;
        fast = v == Py_None;
        Py_DECREF(v);
    }
    if (fast) {
        if ((fc = plain_get(&P, S_RP[R_FRAMES_COMPILED])) == NULL) goto done;
        if ((clock = plain_get(&P, S_RP[R_CLOCK])) == NULL) goto done;
        if ((t_dev = frames_attr(frames, F_T_DEV)) == NULL) goto done;
        fast = fc == p->mod && (PyObject *)Py_TYPE(clock) == p->clock_cls && PyList_CheckExact(t_dev);
    }
    if (!fast) {
        PyObject *a[4] = {pipe, frames, lc, failed};
        res = PyObject_VectorcallMethod(S_RP[R_PROCESS_BLOCK], a, 4, NULL);
        goto done;
    }
    {
        /* keys NULL: the counters' keys as the loop reads them */
        PyObject *args[10] = {pipe, clock, frames, arrays_fn, PyTuple_GET_ITEM(kind, 1), PyTuple_GET_ITEM(kind, 0),
                              NULL, lc, p->empty, p->block_cls};
        PyObject *got = chunk_impl(args, &P);
        if (got == NULL || (PyObject *)Py_TYPE(got) == p->block_cls) {
            res = got;
            goto done;
        }
        PyObject *a[6] = {pipe, frames, arrays_fn, lc, failed, got};
        res = PyObject_VectorcallMethod(S_RP[R_PROCESS_FRAMES], a, 6, NULL);
        Py_DECREF(got);
    }
done:
    Py_XDECREF(kind); Py_XDECREF(filt); Py_XDECREF(arrays_fn); Py_XDECREF(clock); Py_XDECREF(t_dev);
    Py_XDECREF(fc);
    plain_close(&P);
    plain_close(&F);
    return res;
}

/* The slots read by offset: _Link's (fast, t_last, last_valid), _FastRead's (supervisor.py: what the pass
   needs of a connection, looked up once when it was handed over) and _NodeWork's. Their classes are
   taken from the first link the pass sees (read_pass checks each link's class against them). */
#define N_LK 3
static PyObject *S_LK[N_LK];
static const char *LK_NAMES[N_LK] = {"fast", "t_last", "last_valid"};
enum { L_FAST, L_T_LAST, L_LAST_VALID };
static Slots lk_slots;
#define N_FA 11
static PyObject *S_FA[N_FA];
static const char *FA_NAMES[N_FA] = {"fd", "read_size", "stats", "lh", "feed_rows", "backoff", "node_id", "name",
                                     "work", "failed", "link_counters"};
enum { A_FD, A_READ_SIZE, A_STATS, A_LH, A_FEED_ROWS, A_BACKOFF, A_NODE_ID, A_NAME, A_WORK, A_FAILED,
       A_LINK_COUNTERS };
static Slots fa_slots;
#define N_WK 3
static PyObject *S_WK[N_WK];
static const char *WK_NAMES[N_WK] = {"worker", "nh", "pipe"};
enum { W_WORKER, W_NH, W_PIPE };
static Slots wk_slots;

/* the slot k of an object whose class s has the slots of (checked by the caller), borrowed (NULL: unset) */
#define SLOT(s, obj, k) (*(PyObject **)((char *)(obj) + (s).off[k]))

/* route_frames' common case (see the top): 1 taken, 0 not (the caller calls route_frames), -1 error */
static int take_chunk(Pass *p, PyObject *link, PyObject *fast, PyObject *frames)
{
    PyObject *name = NULL, *w = NULL, *failed = NULL, *nh = NULL, *lc = NULL, *pipe = NULL, *block = NULL;
    PyObject *lh = SLOT(fa_slots, fast, A_LH), *ds = SLOT(fa_slots, fast, A_STATS);
    Plain NH = {NULL, NULL}, LH = {NULL, NULL}, DS = {NULL, NULL};
    int ret = -1, one = 0;
    long long node = 0, queued = 0, processed = 0, n = 0, node_id = 0;
    int r;
    if ((r = ll_of(frames_attr(frames, F_NODE), &node)) != 0) return r < 0 ? -1 : 0;
    if ((r = ll_of(attr_of(&fa_slots, fast, A_NODE_ID, S_FA), &node_id)) != 0) return r < 0 ? -1 : 0;
    if (node_id == -1 || (node_id >= 0 && node == node_id)) {  /* the link's one node */
        name = SLOT(fa_slots, fast, A_NAME);
        w = SLOT(fa_slots, fast, A_WORK);
        failed = SLOT(fa_slots, fast, A_FAILED);
        if (name == NULL || w == NULL || failed == NULL || w == Py_None) return 0;
        Py_INCREF(name);
        Py_INCREF(w);
        Py_INCREF(failed);
        one = 1;
    } else {  /* a link of several nodes: by the chunk's node id, as route_frames */
        if (node_id >= 0 || node < 0) return 0;  /* a node id nobody on this link has, or several nodes */
        PyObject *route = PyObject_GetAttr(link, S_RP[R_ROUTE]), *key = PyLong_FromLongLong(node);
        if (route == NULL || key == NULL || !PyDict_CheckExact(route)) {
            Py_XDECREF(route); Py_XDECREF(key);
            return PyErr_Occurred() ? -1 : 0;
        }
        name = PyDict_GetItemWithError(route, key);  /* borrowed */
        Py_XINCREF(name);
        Py_DECREF(route);
        Py_DECREF(key);
        if (name == NULL) return PyErr_Occurred() ? -1 : 0;  /* a node id nobody has */
        w = PyDict_GetItemWithError(p->work, name);  /* borrowed */
        if (w == NULL) { ret = PyErr_Occurred() ? -1 : 0; goto done; }
        Py_INCREF(w);
        if ((failed = PyObject_GetAttr(w, S_RP[R_FAILED])) == NULL) goto done;
    }
    if (slots_of(&wk_slots, (PyObject *)Py_TYPE(w), S_WK, N_WK) < 0) goto done;
    long long worker = 0;
    if ((r = ll_of(slot_get(&wk_slots, w, W_WORKER), &worker)) != 0) { ret = r < 0 ? -1 : 0; goto done; }
    if (worker != 0 || (r = PySet_Contains(p->live, name)) != 1) { ret = r < 0 ? -1 : 0; goto done; }
    if ((nh = slot_get(&wk_slots, w, W_NH)) == NULL || plain_open(&NH, nh) < 0) goto done;
    if ((r = plain_ll(&NH, S_RP[R_QUEUED], &queued)) != 0 || (r = plain_ll(&NH, S_RP[R_PROCESSED], &processed)) != 0
        || (r = ll_of(frames_attr(frames, F_N), &n)) != 0) {
        ret = r < 0 ? -1 : 0;
        goto done;
    }
    if (p->queue_size - (queued - processed) < n) { ret = 0; goto done; }  /* no room: drops or back-pressure */
    if (plain_set_ll(&NH, S_RP[R_QUEUED], queued + n) < 0) goto done;
    /* the link's one node: its last chunk's link counters, kept in `fast`, while unchanged */
    PyObject *prev = one ? SLOT(fa_slots, fast, A_LINK_COUNTERS) : NULL;
    if (plain_open(&LH, lh) < 0 || plain_open(&DS, ds) < 0
        || (lc = link_counters(&NH, &LH, &DS, prev == Py_None ? NULL : prev)) == NULL
        || (pipe = slot_get(&wk_slots, w, W_PIPE)) == NULL)
        goto done;
    if (one && lc != prev) slot_set(&fa_slots, fast, A_LINK_COUNTERS, lc);
    if ((block = fuse(p, pipe, frames, lc, failed)) == NULL) goto done;
    if (block != Py_None && PyList_Append(p->blocks, block) < 0) goto done;
    PyObject *item = PyTuple_Pack(3, nh, frames, block);
    if (item == NULL || append_new(p->done, item) < 0) goto done;
    ret = 1;
done:
    Py_XDECREF(name); Py_XDECREF(w); Py_XDECREF(failed); Py_XDECREF(nh); Py_XDECREF(lc); Py_XDECREF(pipe);
    Py_XDECREF(block);
    plain_close(&NH); plain_close(&LH); plain_close(&DS);
    return ret;
}

static int read_chunk(Pass *p, PyObject *link, PyObject *fast, int fd, Py_ssize_t size);

/* One ready link (see the top): 0 or -1 with an exception */
static int read_link(Pass *p, PyObject *link)
{
    if (slots_of(&lk_slots, (PyObject *)Py_TYPE(link), S_LK, N_LK) < 0) return -1;
    PyObject *fast = SLOT(lk_slots, link, L_FAST);  /* borrowed: the link holds it during the call */
    if (fast == NULL || fast == Py_None) return PyList_Append(p->slow, link);
    if (slots_of(&fa_slots, (PyObject *)Py_TYPE(fast), S_FA, N_FA) < 0) return -1;
    Py_INCREF(fast);
    long fd = PyLong_AsLong(SLOT(fa_slots, fast, A_FD));
    Py_ssize_t size = PyLong_AsSsize_t(SLOT(fa_slots, fast, A_READ_SIZE));
    int ret = -1;
    if ((fd == -1 || size == -1) && PyErr_Occurred()) goto done;
    for (int k = 0; k < N_FA; k++)  /* every slot set (fast_read sets them all) */
        if (SLOT(fa_slots, fast, k) == NULL) {
            PyErr_Format(PyExc_AttributeError, "read_pass: _FastRead.%U is not set", S_FA[k]);
            goto done;
        }
    ret = read_chunk(p, link, fast, (int)fd, size);
done:
    Py_DECREF(fast);
    return ret;
}

static int read_chunk(Pass *p, PyObject *link, PyObject *fast, int fd, Py_ssize_t size)
{
    if (size > (Py_ssize_t)sizeof read_buf) size = sizeof read_buf;
    ssize_t got;
    do {
        got = read(fd, read_buf, (size_t)size);
    } while (got < 0 && errno == EINTR);
    if (got < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) return 0;  /* readiness without data */
    if (got <= 0) return PyList_Append(p->slow, link);  /* the end, or an error: the Python read reports it */
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);  /* time.monotonic() */
    double t_read = (double)((long long)ts.tv_sec * 1000000000LL + ts.tv_nsec) / 1e9;
    double t = nearbyint(t_read * 1e9) / 1e9;  /* whole nanoseconds, as _Link.chunk rounds (half to even) */

    int ret = -1;
    PyObject *lh = SLOT(fa_slots, fast, A_LH);  /* borrowed: `fast` holds them */
    PyObject *tf = NULL, *data = NULL, *frames = NULL, *now = NULL;
    long long bytes_in;
    int r;
    Plain LH = {NULL, NULL}, BO = {NULL, NULL};
    if (plain_open(&LH, lh) < 0) goto done;
    if ((r = plain_ll(&LH, S_RP[R_BYTES_IN], &bytes_in)) != 0) {
        if (r > 0) PyErr_SetString(PyExc_TypeError, "read_pass: LinkHealth.bytes_in is not an int");
        goto done;
    }
    if (plain_set_ll(&LH, S_RP[R_BYTES_IN], bytes_in + got) < 0) goto done;
    if ((tf = PyFloat_FromDouble(t)) == NULL) goto done;
    slot_set(&lk_slots, link, L_T_LAST, tf);
    if ((data = PyBytes_FromStringAndSize(read_buf, got)) == NULL) goto done;
    {
        PyObject *a[3] = {data, tf, p->frame_rows};
        if ((frames = PyObject_Vectorcall(SLOT(fa_slots, fast, A_FEED_ROWS), a, 3, NULL)) == NULL) goto done;
    }
    if (frames == Py_None) { ret = 0; goto done; }
    /* route_frames: the watchdog sees valid data (on the supervisor's clock; None: time.monotonic, the
       read's time), the backoff starts again */
    now = p->clock == Py_None ? PyFloat_FromDouble(t_read) : PyObject_CallNoArgs(p->clock);
    if (now == NULL) goto done;
    slot_set(&lk_slots, link, L_LAST_VALID, now);
    {  /* Backoff.reset(): _n = 0 (written only when it is not 0 already) */
        if (plain_open(&BO, SLOT(fa_slots, fast, A_BACKOFF)) < 0) goto done;
        PyObject *bn = plain_get(&BO, S_RP[R_N_]);
        if (bn == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_AttributeError)) goto done;
            PyErr_Clear();
        }
        int zero = bn == s_zero;  /* the int 0 (Python's small ints are one object each) */
        Py_XDECREF(bn);
        if (!zero && plain_set(&BO, S_RP[R_N_], s_zero) < 0) goto done;
    }
    if ((r = take_chunk(p, link, fast, frames)) < 0) goto done;
    if (r == 0) {
        PyObject *res = PyObject_CallMethodOneArg(link, S_RP[R_ROUTE_FRAMES], frames);
        if (res == NULL) goto done;
        Py_DECREF(res);
    }
    ret = 0;
done:
    Py_XDECREF(tf); Py_XDECREF(data); Py_XDECREF(frames); Py_XDECREF(now);
    plain_close(&LH); plain_close(&BO);
    return ret;
}

/* the per-pass lookups of the supervisor (sup.queue_size, sup._work): 0, or -1 with an exception */
static int pass_begin(Pass *p)
{
    /* the slots of the decoder's FrameRows and of NodeBlock, looked up once */
    if (slots_of(&fr_slots, p->frame_rows, S_FR, N_FR) < 0 || slots_of(&bl_slots, p->block_cls, S_BL, N_BLOCK) < 0)
        return -1;
    if (ll_of(PyObject_GetAttr(p->sup, S_RP[R_QUEUE_SIZE]), &p->queue_size) != 0) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "read_pass: sup.queue_size is not an int");
        return -1;
    }
    if ((p->work = PyObject_GetAttr(p->sup, S_RP[R_WORK])) == NULL) return -1;
    if (!PyDict_CheckExact(p->work)) {
        Py_CLEAR(p->work);
        PyErr_SetString(PyExc_TypeError, "read_pass: sup._work is not a dict");
        return -1;
    }
    return 0;
}

/* the link of descriptor `fd` (an int object) read, if conns still has it: 0, or -1 with an exception */
static int pass_fd(Pass *p, PyObject *conns, PyObject *fd)
{
    PyObject *link = PyDict_GetItemWithError(conns, fd);  /* borrowed */
    if (link == NULL) return PyErr_Occurred() ? -1 : 0;  /* handed back in this pass already */
    Py_INCREF(link);
    int r = read_link(p, link);
    Py_DECREF(link);
    return r;
}

static int pass_checks(Pass *p, PyObject *events, PyObject *conns)
{
    if ((events != NULL && !PyList_CheckExact(events)) || !PyDict_CheckExact(conns) || !PyList_CheckExact(p->blocks)
        || !PyList_CheckExact(p->done) || !PyList_CheckExact(p->slow) || !PyAnySet_Check(p->live)
        || !PyType_Check(p->block_cls)) {
        PyErr_SetString(PyExc_TypeError, "read_pass: events, blocks, done, slow must be lists, conns a dict, "
                                         "live a set");
        return -1;
    }
    return 0;
}

static PyObject *read_pass(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError, "read_pass(sup, events, conns, live, blocks, done, slow, clock, frame_rows, "
                                         "clock_cls, empty, block_cls)");
        return NULL;
    }
    Pass p = {self, args[0], args[3], args[4], args[5], args[6], args[7], args[8], args[9], args[10], args[11],
              NULL, 0};
    PyObject *events = args[1], *conns = args[2];
    if (pass_checks(&p, events, conns) < 0 || pass_begin(&p) < 0) return NULL;
    Py_ssize_t m = PyList_GET_SIZE(events);
    for (Py_ssize_t i = 0; i < m; i++) {
        PyObject *ev = PyList_GET_ITEM(events, i);
        if (!PyTuple_CheckExact(ev) || PyTuple_GET_SIZE(ev) < 1) continue;
        if (pass_fd(&p, conns, PyTuple_GET_ITEM(ev, 0)) < 0) goto error;
    }
    Py_DECREF(p.work);
    Py_RETURN_NONE;
error:
    Py_DECREF(p.work);
    return NULL;
}

static double monotonic_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);  /* time.monotonic() */
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

#define SERVE_MAX_EVENTS 1024

/*
 * The shared I/O thread's loop itself, pass after pass, while nothing needs its Python part
 * (hmcs_daemon/supervisor.py, Supervisor._io_loop, holds the reference and calls this):
 *
 *   serve(sup, epfd, conns, live, lock, done, slow, pending, settle, next_pass, next_watch,
 *         clock, frame_rows, clock_cls, empty, block_cls) -> next_pass
 *
 * Each pass is what the loop does in Python with the compiled pass: sleep until next_pass (the
 * interpreter lock released; an absolute deadline on CLOCK_MONOTONIC, as time.sleep), epoll_wait on
 * epfd for at most sup.read_timeout_s (rounded up to whole ms, as select.epoll.poll) and len(conns)
 * events, next_pass = time.monotonic() + sup.read_pass_s, then under `lock` (the fusion worker's) the
 * ready links' read_pass, every output's handle_blocks(blocks) of a pass with blocks (a new list for each
 * such pass: the outputs may keep the one they were handed), settle(done, sup._clock() if
 * sup.measure_latency and blocks else None) (`settle`: the module's settle or a wrapper of it), done
 * cleared. It returns the next pass's time after a pass that left anything to the Python loop (a link in
 * `slow`, a chunk in `pending`), when next_pass >= next_watch (the watchdog's look is due; inf: never),
 * and before a pass (not the first: the caller has just checked) when sup._stop is set, sup._io_new holds
 * links, or conns is empty. An exception leaves `done` cleared and `lock` released.
 */
static PyObject *serve(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 16) {
        PyErr_SetString(PyExc_TypeError, "serve(sup, epfd, conns, live, lock, done, slow, pending, settle, next_pass, "
                                         "next_watch, clock, frame_rows, clock_cls, empty, block_cls)");
        return NULL;
    }
    PyObject *sup = args[0], *conns = args[2], *lock = args[4], *pending = args[7], *settle_fn = args[8];
    long epfd = PyLong_AsLong(args[1]);
    double next_pass = PyFloat_AsDouble(args[9]), next_watch = PyFloat_AsDouble(args[10]);
    if (PyErr_Occurred()) return NULL;
    if (!PyDict_Check(pending)) {
        PyErr_SetString(PyExc_TypeError, "serve: pending must be a dict");
        return NULL;
    }
    Pass p = {self, sup, args[3], NULL, args[5], args[6], args[11], args[12], args[13], args[14], args[15], NULL, 0};
    PyObject *stop = NULL, *is_set = NULL, *acquire = NULL, *release = NULL, *blocks = NULL, *res = NULL;
    double pass_s, timeout_s;
    struct epoll_event evs[SERVE_MAX_EVENTS];
    if ((blocks = PyList_New(0)) == NULL) return NULL;
    p.blocks = blocks;
    if (pass_checks(&p, NULL, conns) < 0) goto done;
    if ((stop = PyObject_GetAttr(sup, S_SV[V_STOP])) == NULL || (is_set = PyObject_GetAttr(stop, S_SV[V_IS_SET])) == NULL
        || (acquire = PyObject_GetAttr(lock, S_SV[V_ACQUIRE])) == NULL
        || (release = PyObject_GetAttr(lock, S_SV[V_RELEASE])) == NULL)
        goto done;
    for (int first = 1;; first = 0) {
        if (!first) {  /* what the Python loop checks before each pass */
            PyObject *v = PyObject_CallNoArgs(is_set);
            int stopped = v == NULL ? -1 : PyObject_IsTrue(v);
            Py_XDECREF(v);
            if (stopped < 0) goto done;
            if (stopped) break;
            PyObject *io_new = PyObject_GetAttr(sup, S_SV[V_IO_NEW]);
            int more = io_new == NULL ? -1 : PyObject_IsTrue(io_new);
            Py_XDECREF(io_new);
            if (more < 0) goto done;
            if (more || PyDict_GET_SIZE(conns) == 0) break;
        }
        /* read per pass, as the Python loop reads them */
        PyObject *v = PyObject_GetAttr(sup, S_SV[V_READ_PASS_S]);
        pass_s = v == NULL ? -1.0 : PyFloat_AsDouble(v);
        Py_XDECREF(v);
        if (v == NULL || (pass_s == -1.0 && PyErr_Occurred())) goto done;
        v = PyObject_GetAttr(sup, S_SV[V_READ_TIMEOUT_S]);
        timeout_s = v == NULL ? -1.0 : PyFloat_AsDouble(v);
        Py_XDECREF(v);
        if (v == NULL || (timeout_s == -1.0 && PyErr_Occurred())) goto done;

        /* time.sleep(next_pass - now) (to an absolute deadline on CLOCK_MONOTONIC, as time.sleep), then
           ep.poll(read_timeout_s, len(conns)): both in one release of the interpreter lock */
        int maxevents = (int)(PyDict_GET_SIZE(conns) < SERVE_MAX_EVENTS ? PyDict_GET_SIZE(conns) : SERVE_MAX_EVENTS);
        if (maxevents < 1) maxevents = 1;
        int got, err = 0;
        Py_BEGIN_ALLOW_THREADS
        double wait = next_pass - monotonic_s();
        if (wait > 0) {
            struct timespec ts;
            clock_gettime(CLOCK_MONOTONIC, &ts);
            long long ns = (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec + (long long)ceil(wait * 1e9);
            ts.tv_sec = (time_t)(ns / 1000000000LL);
            ts.tv_nsec = (long)(ns % 1000000000LL);
            while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
                ;
        }
        int ms = timeout_s < 0 ? -1 : (int)ceil(timeout_s * 1e3);  /* whole ms, rounded up */
        double deadline = monotonic_s() + timeout_s;
        for (;;) {
            got = epoll_wait((int)epfd, evs, maxevents, ms);
            if (got >= 0 || (err = errno) != EINTR) break;
            if (ms >= 0) {  /* interrupted: the rest of the timeout */
                double left = deadline - monotonic_s();
                ms = left > 0 ? (int)ceil(left * 1e3) : 0;
            }
        }
        next_pass = monotonic_s() + pass_s;
        Py_END_ALLOW_THREADS
        if (got < 0) {
            errno = err;
            PyErr_SetFromErrno(PyExc_OSError);
            goto done;
        }

        /* with lock: read_pass, the outputs' handle_blocks, settle; done cleared in any case */
        PyObject *lr = PyObject_CallNoArgs(acquire);
        if (lr == NULL) goto done;
        Py_DECREF(lr);
        int ok = pass_begin(&p) == 0;
        for (int i = 0; ok && i < got; i++) {
            PyObject *fd = PyLong_FromLong((long)evs[i].data.fd);
            ok = fd != NULL && pass_fd(&p, conns, fd) == 0;
            Py_XDECREF(fd);
        }
        Py_CLEAR(p.work);
        Py_ssize_t nb = PyList_GET_SIZE(blocks);
        if (ok && nb) {
            PyObject *outputs = PyObject_GetAttr(sup, S_SV[V_OUTPUTS]), *seq = NULL;
            ok = outputs != NULL && (seq = PySequence_Fast(outputs, "serve: sup.outputs")) != NULL;
            for (Py_ssize_t k = 0; ok && k < PySequence_Fast_GET_SIZE(seq); k++) {
                PyObject *a[2] = {PySequence_Fast_GET_ITEM(seq, k), blocks};
                PyObject *r = PyObject_VectorcallMethod(S_SV[V_HANDLE_BLOCKS], a, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET,
                                                        NULL);
                ok = r != NULL;
                Py_XDECREF(r);
            }
            Py_XDECREF(seq);
            Py_XDECREF(outputs);
        }
        if (ok) {
            PyObject *now = NULL;
            int measure = 0;
            if (nb) {
                PyObject *ml = PyObject_GetAttr(sup, S_SV[V_MEASURE_LATENCY]);
                measure = ml == NULL ? -1 : PyObject_IsTrue(ml);
                Py_XDECREF(ml);
            }
            if (measure > 0) {
                PyObject *clk = PyObject_GetAttr(sup, s_clock_attr);
                now = clk == NULL ? NULL : PyObject_CallNoArgs(clk);
                Py_XDECREF(clk);
            } else if (measure == 0) {
                now = Py_NewRef(Py_None);
            }
            if (now == NULL) ok = 0;
            else {
                PyObject *a[2] = {p.done, now};
                PyObject *r = PyObject_Vectorcall(settle_fn, a, 2, NULL);
                ok = r != NULL;
                Py_XDECREF(r);
                Py_DECREF(now);
            }
        }
        /* finally: a new list after a pass with blocks; done cleared; the lock released */
        PyObject *et, *ev, *tb;
        PyErr_Fetch(&et, &ev, &tb);
        if (nb) {
            PyObject *fresh = PyList_New(0);
            if (fresh == NULL) ok = 0;
            else {
                Py_SETREF(blocks, fresh);
                p.blocks = blocks;
            }
        }
        if (PyList_SetSlice(p.done, 0, PyList_GET_SIZE(p.done), NULL) < 0) ok = 0;
        lr = PyObject_CallNoArgs(release);
        if (lr == NULL) ok = 0;
        Py_XDECREF(lr);
        if (et != NULL) {
            PyErr_Restore(et, ev, tb);  /* the pass's own exception first */
            goto done;
        }
        if (!ok) goto done;
        if (PyList_GET_SIZE(p.slow) || PyDict_GET_SIZE(pending) || next_pass >= next_watch) break;
    }
    res = PyFloat_FromDouble(next_pass);
done:
    Py_XDECREF(blocks); Py_XDECREF(stop); Py_XDECREF(is_set); Py_XDECREF(acquire); Py_XDECREF(release);
    return res;
}

/* settle(done, now): for each (nh, frames, block) of a pass, what Supervisor._fuse_item does once the
   outputs have the blocks: nh.outputs += block.n, nh.last_block = block, the latencies (now - arrival,
   one per row; now None: none), and nh.processed += frames.n. */
static PyObject *settle(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2 || !PyList_CheckExact(args[0])) {
        PyErr_SetString(PyExc_TypeError, "settle(done: list, now: float | None)");
        return NULL;
    }
    PyObject *done = args[0], *now_obj = args[1];
    double now = 0.0;
    int measure = now_obj != Py_None;
    if (measure) {
        now = PyFloat_AsDouble(now_obj);
        if (now == -1.0 && PyErr_Occurred()) return NULL;
    }
    Py_ssize_t m = PyList_GET_SIZE(done);
    for (Py_ssize_t i = 0; i < m; i++) {
        PyObject *item = PyList_GET_ITEM(done, i);
        if (!PyTuple_CheckExact(item) || PyTuple_GET_SIZE(item) != 3) {
            PyErr_SetString(PyExc_TypeError, "settle: done holds (nh, frames, block) tuples");
            return NULL;
        }
        PyObject *nh = PyTuple_GET_ITEM(item, 0), *frames = PyTuple_GET_ITEM(item, 1), *block = PyTuple_GET_ITEM(item, 2);
        long long v, rows, n;
        Plain NH;
        if (plain_open(&NH, nh) < 0) return NULL;
        if (block != Py_None) {
            if (ll_of(attr_of(&bl_slots, block, B_N, S_BL), &rows) != 0 || plain_ll(&NH, s_outputs, &v) != 0) goto bad;
            if (plain_set_ll(&NH, s_outputs, v + rows) < 0 || plain_set(&NH, S_RP[R_LAST_BLOCK], block) < 0) goto fail;
            if (measure) {
                PyObject *fr = attr_of(&bl_slots, block, B_FRAMES, S_BL), *lat = NULL;
                if (fr == NULL) goto fail;
                if (fr != Py_None) {  /* one chunk: one arrival time */
                    double t = 0.0;
                    PyObject *th = frames_attr(fr, F_T_HOST);
                    if (th != NULL) t = PyFloat_AsDouble(th);
                    Py_XDECREF(th);
                    if (th == NULL || (t == -1.0 && PyErr_Occurred())) { Py_DECREF(fr); goto fail; }
                    PyObject *x = PyFloat_FromDouble(now - t);
                    lat = x == NULL ? NULL : PyList_New((Py_ssize_t)rows);
                    if (lat != NULL)
                        for (Py_ssize_t k = 0; k < rows; k++) {
                            Py_INCREF(x);
                            PyList_SET_ITEM(lat, k, x);
                        }
                    Py_XDECREF(x);
                } else {
                    PyObject *arr = PyObject_GetAttr(block, S_RP[R_T_ARRIVAL]);
                    PyObject *seq = arr == NULL ? NULL : PySequence_Fast(arr, "settle: block.t_arrival");
                    Py_XDECREF(arr);
                    if (seq != NULL) {
                        Py_ssize_t k, len = PySequence_Fast_GET_SIZE(seq);
                        lat = PyList_New(len);
                        for (k = 0; lat != NULL && k < len; k++) {
                            double t = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, k));
                            PyObject *x = (t == -1.0 && PyErr_Occurred()) ? NULL : PyFloat_FromDouble(now - t);
                            if (x == NULL) { Py_CLEAR(lat); break; }
                            PyList_SET_ITEM(lat, k, x);
                        }
                        Py_DECREF(seq);
                    }
                }
                Py_DECREF(fr);
                if (lat == NULL) goto fail;
                PyObject *lats = plain_get(&NH, S_RP[R_LATENCIES]);
                PyObject *res = lats == NULL ? NULL : PyObject_CallMethodOneArg(lats, S_RP[R_EXTEND], lat);
                Py_XDECREF(lats);
                Py_DECREF(lat);
                if (res == NULL) goto fail;
                Py_DECREF(res);
            }
        }
        if (ll_of(frames_attr(frames, F_N), &n) != 0 || plain_ll(&NH, S_RP[R_PROCESSED], &v) != 0) goto bad;
        if (plain_set_ll(&NH, S_RP[R_PROCESSED], v + n) < 0) goto fail;
        plain_close(&NH);
        continue;
bad:
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_TypeError, "settle: a count is not an int");
fail:
        plain_close(&NH);
        return NULL;
    }
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"chunk", (PyCFunction)(void (*)(void))chunk, METH_FASTCALL,
     "chunk(pipe, clock, frames, arrays_fn, width, kind, keys, link, empty, block_cls) -> the chunk's block, "
     "or (next, idx, t_mapped, counters, dts) for the Python loop to go on (see the source)"},
    {"read_pass", (PyCFunction)(void (*)(void))read_pass, METH_FASTCALL,
     "read_pass(sup, events, conns, live, blocks, done, slow, clock, frame_rows, clock_cls, empty, block_cls): "
     "read, decode and fuse the ready links of one pass of the shared I/O thread (see the source)"},
    {"serve", (PyCFunction)(void (*)(void))serve, METH_FASTCALL,
     "serve(sup, epfd, conns, live, lock, done, slow, pending, settle, next_pass, next_watch, clock, frame_rows, "
     "clock_cls, empty, block_cls) -> next_pass: the shared I/O thread's passes until one needs its Python "
     "loop (see the source)"},
    {"settle", (PyCFunction)(void (*)(void))settle, METH_FASTCALL,
     "settle(done, now): the node counters and latencies of a pass's blocks once the outputs have them"},
    {"frames", frames, METH_VARARGS,
     "frames(pipe, clock, t_dev, seq, t_host, start, idx, t_mapped, counters, dts) -> index of the first frame "
     "not taken (see the module's source)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_pass_accel",
    "Compiled twin of the common case of NodePipeline._process_frames' per-frame loop, and of the shared I/O "
    "thread's pass over its ready links (Supervisor._io_loop).", -1, methods,
};

PyMODINIT_FUNC PyInit__pass_accel(void)
{
#define INTERN(var, text) if ((var = PyUnicode_InternFromString(text)) == NULL) return NULL
    INTERN(s_prev_t_dev, "_prev_t_dev");
    INTERN(s_prev_t_host, "_prev_t_host");
    INTERN(s_prev_seq, "_prev_seq");
    INTERN(s_pending_reinit, "_pending_reinit");
    INTERN(s_gap_reset_s, "gap_reset_s");
    INTERN(s_silence_reset_s, "silence_reset_s");
    INTERN(s_counters, "counters");
    INTERN(s_samples, "samples");
    INTERN(s_outputs, "outputs");
    INTERN(s_seq_gaps, "seq_gaps");
    INTERN(s_lost, "lost");
    INTERN(s_win_start, "_win_start");
    INTERN(s_window_s, "window_s");
    INTERN(s_win_min, "_win_min");
    INTERN(s_t_ref, "_t_ref");
    INTERN(s_a, "_a");
    INTERN(s_b, "_b");
    INTERN(s_close_window, "_close_window");
    INTERN(s_name, "name");
    INTERN(s_segment, "segment");
    for (int k = 0; k < N_FR; k++) INTERN(S_FR[k], FR_NAMES[k]);
    for (int k = 0; k < N_BLOCK; k++) INTERN(S_BL[k], BL_NAMES[k]);
    for (int k = 0; k < N_RP; k++) INTERN(S_RP[k], RP_NAMES[k]);
    for (int k = 0; k < N_LK; k++) INTERN(S_LK[k], LK_NAMES[k]);
    for (int k = 0; k < N_FA; k++) INTERN(S_FA[k], FA_NAMES[k]);
    for (int k = 0; k < N_WK; k++) INTERN(S_WK[k], WK_NAMES[k]);
    for (int k = 0; k < N_SV; k++) INTERN(S_SV[k], SV_NAMES[k]);
    INTERN(s_clock_attr, "_clock");
#undef INTERN
    /* the names read and written through a Plain (the pipeline's, its clock's and its filter's) */
    static PyObject *plain[48];
    PyObject *const from_rp[] = {S_RP[R_KIND], S_RP[R_FILTER], S_RP[R_UPDATE_ROWS_ARRAYS], S_RP[R_CORRECTOR],
                                 S_RP[R_BIAS_TRACKER], S_RP[R_ALIGNER], S_RP[R_STARTUP_ALIGNER],
                                 S_RP[R_FRAMES_COMPILED], S_RP[R_CLOCK], s_prev_t_dev, s_prev_t_host, s_prev_seq,
                                 s_pending_reinit, s_gap_reset_s, s_silence_reset_s, s_counters, s_samples,
                                 s_win_start, s_window_s, s_win_min, s_t_ref, s_a, s_b,
                                 /* the health counters' (NodeHealth, LinkHealth, DecoderStats, Backoff) */
                                 S_RP[R_QUEUED], S_RP[R_PROCESSED], S_RP[R_DROPS], S_RP[R_RECONNECTS],
                                 S_RP[R_WATCHDOG_TRIPS], S_RP[R_CRC_ERRORS], S_RP[R_RESYNCS], S_RP[R_BYTES_IN],
                                 S_RP[R_N_], S_RP[R_LAST_BLOCK], S_RP[R_LATENCIES], s_outputs,
                                 s_name, s_segment};
    n_plain_names = (int)(sizeof from_rp / sizeof from_rp[0]);
    for (int k = 0; k < n_plain_names; k++) plain[k] = from_rp[k];
    plain_names = plain;
#ifdef HMCS_NUMPY
    import_array();
#endif
    if ((s_empty = PyTuple_New(0)) == NULL || (s_one = PyLong_FromLong(1)) == NULL
        || (s_zero = PyLong_FromLong(0)) == NULL) return NULL;
    PyObject *all = PySlice_New(NULL, NULL, NULL), *four = PyLong_FromLong(4);
    PyObject *first4 = four ? PySlice_New(NULL, four, NULL) : NULL;
    Py_XDECREF(four);
    if (all == NULL || first4 == NULL) { Py_XDECREF(all); Py_XDECREF(first4); return NULL; }
    s_q_index = PyTuple_Pack(2, all, first4);  /* states[:, :4] */
    Py_DECREF(all);
    Py_DECREF(first4);
    if (s_q_index == NULL) return NULL;
    if (PyType_Ready(&RowCountersType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m != NULL && PyModule_AddObjectRef(m, "RowCounters", (PyObject *)&RowCountersType) < 0) Py_CLEAR(m);
    return m;
}
