/*
 * Compiled twin of the common case of NodePipeline._process_frames' per-frame loop
 * (hmcs_daemon/pipeline.py holds the reference and the rules; hmcs_daemon/clock.py the clock mapping).
 *
 *   frames(pipe, clock, t_dev, seq, t_host, start, idx, t_mapped, counters, dts) -> int
 *
 * Takes the frames start, start + 1, ... of one chunk (t_dev, seq: lists of float / int; t_host: the
 * chunk's arrival time) for as long as each is the common case, and does for each exactly what the
 * Python loop does: the counters, the time step, the sequence gaps, the device-to-host clock mapping
 * (ClockMapper.update without a window closing), and appends the frame's index, mapped time, counters
 * (a tuple in the counters' order) and time step to the lists given. It returns the index of the first
 * frame it did not take (len(t_dev) when it took them all): the first after a (re)start, a time step
 * out of (0, gap_reset_s], a silence of the arrivals, a non-finite time, or a clock window that closes;
 * the Python loop handles that frame and calls again. The pipeline's and the clock's state is read from
 * their attributes at the call and written back before it returns, so both loops share one state. The
 * same double operations in the same order (no fused multiply-add): the same values to the bit.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define SEQ_MODULUS 65536
#define MAX_KEYS 32

static PyObject *s_prev_t_dev, *s_prev_t_host, *s_prev_seq, *s_pending_reinit, *s_gap_reset_s,
    *s_silence_reset_s, *s_counters, *s_samples, *s_outputs, *s_seq_gaps, *s_lost, *s_win_start, *s_window_s,
    *s_win_min, *s_t_ref, *s_a, *s_b;

static int get_double(PyObject *obj, PyObject *name, double *out)
{
    PyObject *v = PyObject_GetAttr(obj, name);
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

static int set_double(PyObject *obj, PyObject *name, double value)
{
    PyObject *v = PyFloat_FromDouble(value);
    if (v == NULL) return -1;
    int r = PyObject_SetAttr(obj, name, v);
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

/* The loop (see the top of the file): the index of the first frame not taken, or -1 with an exception. */
static Py_ssize_t take(PyObject *pipe, PyObject *clock, PyObject *t_devs, PyObject *seqs, double t_host,
                       Py_ssize_t start, PyObject *idx, PyObject *t_mapped, PyObject *counters, PyObject *dts)
{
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
    if ((r = get_double(pipe, s_prev_t_dev, &prev_t_dev)) != 0
        || (r = get_double(pipe, s_prev_t_host, &prev_t_host)) != 0
        || (r = get_double(pipe, s_gap_reset_s, &gap_reset_s)) != 0
        || (r = get_double(pipe, s_silence_reset_s, &silence_reset_s)) != 0
        || (r = get_double(clock, s_win_start, &win_start)) != 0
        || (r = get_double(clock, s_window_s, &window_s)) != 0
        || (r = get_double(clock, s_t_ref, &t_ref)) != 0
        || (r = get_double(clock, s_a, &a)) != 0
        || (r = get_double(clock, s_b, &b)) != 0)
        return r < 0 ? -1 : start;
    if (prev_t_dev != prev_t_dev) return start;  /* the first sample after a (re)start */

    /* the sequence number and the clock's sample count */
    PyObject *v = PyObject_GetAttr(pipe, s_prev_seq);
    if (v == NULL) return -1;
    int seq_ok = PyLong_CheckExact(v);
    prev_seq = seq_ok ? PyLong_AsLongLong(v) : 0;
    Py_DECREF(v);
    if (!seq_ok) return start;  /* None: no previous sequence number */
    if (prev_seq == -1 && PyErr_Occurred()) return -1;
    v = PyObject_GetAttr(clock, s_samples);
    if (v == NULL) return -1;
    int cs_ok = PyLong_CheckExact(v);
    clock_samples = cs_ok ? PyLong_AsLongLong(v) : 0;
    Py_DECREF(v);
    if (!cs_ok || clock_samples <= 0) {
        if (PyErr_Occurred()) return -1;
        return start;
    }
    PyObject *win_min = PyObject_GetAttr(clock, s_win_min);  /* (t_dev, d) of the current window's minimum */
    if (win_min == NULL) return -1;
    if (!PyTuple_CheckExact(win_min) || PyTuple_GET_SIZE(win_min) != 2
        || !PyFloat_CheckExact(PyTuple_GET_ITEM(win_min, 1))) {
        Py_DECREF(win_min);
        return start;
    }
    win_min_d = PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(win_min, 1));

    /* the counters, in their order: the four this loop changes found by name */
    PyObject *cdict = PyObject_GetAttr(pipe, s_counters);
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
        if (PyUnicode_Compare(key, s_samples) == 0) k_samples = nk;
        else if (PyUnicode_Compare(key, s_outputs) == 0) k_outputs = nk;
        else if (PyUnicode_Compare(key, s_seq_gaps) == 0) k_gaps = nk;
        else if (PyUnicode_Compare(key, s_lost) == 0) k_lost = nk;
        nk++;
    }
    if (!usable || k_samples < 0 || k_outputs < 0 || k_gaps < 0 || k_lost < 0) {
        Py_DECREF(cdict);
        Py_DECREF(win_min);
        if (PyErr_Occurred()) return -1;
        return start;
    }
    for (int k = 0; k < nk; k++) Py_INCREF(vals[k]);  /* the row tuples share the unchanged values */

    /* a row that carries reinit = 1 (the first after a restart, which the Python loop takes anyway) */
    v = PyObject_GetAttr(pipe, s_pending_reinit);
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

    double new_win_t = NAN;
    int win_changed = 0;
    Py_ssize_t i = start;
    for (; i < n; i++) {
        PyObject *td = PyList_GET_ITEM(t_devs, i), *sq = PyList_GET_ITEM(seqs, i);
        if (!PyFloat_CheckExact(td) || !PyLong_CheckExact(sq)) break;
        double t_dev = PyFloat_AS_DOUBLE(td);
        double dt = t_dev - prev_t_dev;
        double gap = t_host - prev_t_host;
        if (!(0.0 < dt && dt <= gap_reset_s) || gap > silence_reset_s) break;  /* stale, a gap, a silence */
        if (!isfinite(t_dev) || t_dev - win_start >= window_s) break;  /* the clock closes a window */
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
        /* ClockMapper.update, no window closing */
        double d = t_host - t_dev;
        clock_samples += 1;
        if (d < win_min_d) {
            win_min_d = d;
            new_win_t = t_dev;
            win_changed = 1;
        }
        double off = a + b * (t_dev - t_ref);
        double below = off - d;
        if (below > 0.0) {
            a -= below;
            off = a + b * (t_dev - t_ref);
        }
        double tm = t_dev + off;
        cv[k_outputs] += 1;
        PyObject *row = PyTuple_New(nk);
        if (row == NULL) goto error;
        for (int k = 0; k < nk; k++) {
            PyObject *x;
            if (k == k_samples || k == k_outputs || k == k_gaps || k == k_lost) {
                x = PyLong_FromLongLong(cv[k]);
                if (x == NULL) { Py_DECREF(row); goto error; }
                Py_DECREF(vals[k]);
                vals[k] = x;
            }
            Py_INCREF(vals[k]);
            PyTuple_SET_ITEM(row, k, vals[k]);
        }
        if (append_new(counters, row) < 0 || append_new(idx, PyLong_FromSsize_t(i)) < 0
            || append_new(t_mapped, PyFloat_FromDouble(tm)) < 0 || append_new(dts, PyFloat_FromDouble(dt)) < 0)
            goto error;
    }
    if (i > start) {  /* write the state back */
        for (int k = 0; k < nk; k++) {
            if ((k == k_samples || k == k_outputs || k == k_gaps || k == k_lost)
                && PyDict_SetItem(cdict, keys[k], vals[k]) < 0)
                goto error;
        }
        PyObject *ps = PyLong_FromLongLong(prev_seq), *cs = PyLong_FromLongLong(clock_samples);
        if (ps == NULL || cs == NULL || PyObject_SetAttr(pipe, s_prev_seq, ps) < 0
            || PyObject_SetAttr(clock, s_samples, cs) < 0) {
            Py_XDECREF(ps);
            Py_XDECREF(cs);
            goto error;
        }
        Py_DECREF(ps);
        Py_DECREF(cs);
        if (set_double(pipe, s_prev_t_dev, prev_t_dev) < 0 || set_double(pipe, s_prev_t_host, prev_t_host) < 0
            || set_double(clock, s_a, a) < 0)
            goto error;
        if (win_changed) {
            PyObject *wm = Py_BuildValue("(dd)", new_win_t, win_min_d);
            if (wm == NULL || PyObject_SetAttr(clock, s_win_min, wm) < 0) { Py_XDECREF(wm); goto error; }
            Py_DECREF(wm);
        }
    }
    for (int k = 0; k < nk; k++) Py_DECREF(vals[k]);
    Py_DECREF(cdict);
    Py_DECREF(win_min);
    return i;
error:
    for (int k = 0; k < nk; k++) Py_DECREF(vals[k]);
    Py_DECREF(cdict);
    Py_DECREF(win_min);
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
    Py_ssize_t i = take(pipe, clock, t_devs, seqs, t_host, start, idx, t_mapped, counters, dts);
    return i < 0 ? NULL : PyLong_FromSsize_t(i);
}

static PyObject *S_FR[7];  /* FrameRows' attributes read: t_dev, seq, t_host, gyr, acc, mag, has_mag */
static const char *FR_NAMES[7] = {"t_dev", "seq", "t_host", "gyr", "acc", "mag", "has_mag"};
#define N_BLOCK 20
static PyObject *S_BL[N_BLOCK];
static const char *BL_NAMES[N_BLOCK] = {"node", "segment", "_samples", "t_mapped", "t_arrival", "q_sensor",
                                        "q_segment", "states", "internals_kind", "internals", "counter_keys",
                                        "counters", "reinit", "aligned", "bias_valid", "link", "_rows", "frames",
                                        "index", "n"};
static PyObject *s_name, *s_segment, *s_empty, *s_q_index, *s_one;

/* chunk(pipe, clock, frames, arrays_fn, width, kind, keys, link, empty, block_cls) -> the chunk's block,
   or (next, idx, t_mapped, counters, dts) when the loop did not take every frame (the Python loop goes on).
   When it took them all: states = empty((n, width)); arrays_fn(gyr, acc, mag, has_mag, dts, None, states);
   the block (block_cls, NodeBlock, its attributes set as NodeBlock.__init__ sets them) with q = states[:, :4]
   as q_sensor and q_segment (the caller passes no aligner), every row's arrival the chunk's. */
static PyObject *chunk(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 10) {
        PyErr_SetString(PyExc_TypeError,
                        "chunk(pipe, clock, frames, arrays_fn, width, kind, keys, link, empty, block_cls)");
        return NULL;
    }
    PyObject *pipe = args[0], *clock = args[1], *fr = args[2], *arrays_fn = args[3], *width = args[4];
    PyObject *block_cls = args[9], *empty = args[8];
    if (!PyType_Check(block_cls)) { PyErr_SetString(PyExc_TypeError, "chunk: block_cls must be a class"); return NULL; }
    PyObject *col[7] = {NULL};
    PyObject *idx = NULL, *t_mapped = NULL, *counters = NULL, *dts = NULL, *res = NULL;
    for (int k = 0; k < 7; k++)
        if ((col[k] = PyObject_GetAttr(fr, S_FR[k])) == NULL) goto done;
    if (!PyList_CheckExact(col[0]) || !PyList_CheckExact(col[1]) || !PyFloat_CheckExact(col[2])) {
        PyErr_SetString(PyExc_TypeError, "chunk: frames.t_dev and .seq must be lists, .t_host a float");
        goto done;
    }
    double t_host = PyFloat_AS_DOUBLE(col[2]);
    Py_ssize_t n = PyList_GET_SIZE(col[0]);
    idx = PyList_New(0); t_mapped = PyList_New(0); counters = PyList_New(0); dts = PyList_New(0);
    if (!idx || !t_mapped || !counters || !dts) goto done;
    Py_ssize_t nxt = take(pipe, clock, col[0], col[1], t_host, 0, idx, t_mapped, counters, dts);
    if (nxt < 0) goto done;
    if (nxt < n || n == 0) {
        res = Py_BuildValue("(nOOOO)", nxt, idx, t_mapped, counters, dts);
        goto done;
    }
    {
        PyObject *shape = Py_BuildValue("(nO)", n, width);
        if (shape == NULL) goto done;
        PyObject *states = PyObject_CallOneArg(empty, shape);
        Py_DECREF(shape);
        if (states == NULL) goto done;
        PyObject *fargs[7] = {col[3], col[4], col[5], col[6], dts, Py_None, states};
        PyObject *r = PyObject_Vectorcall(arrays_fn, fargs, 7, NULL);
        if (r == NULL) { Py_DECREF(states); goto done; }
        Py_DECREF(r);
        PyObject *q = PyObject_GetItem(states, s_q_index);
        PyObject *arrival = PyList_New(n);
        PyObject *name = PyObject_GetAttr(pipe, s_name), *segment = PyObject_GetAttr(pipe, s_segment);
        PyObject *nn = PyLong_FromSsize_t(n);
        PyObject *obj = NULL;
        if (q && arrival && name && segment && nn) {
            for (Py_ssize_t i = 0; i < n; i++) {
                Py_INCREF(col[2]);
                PyList_SET_ITEM(arrival, i, col[2]);
            }
            obj = PyBaseObject_Type.tp_new((PyTypeObject *)block_cls, s_empty, NULL);
        }
        if (obj != NULL) {
            PyObject *vals[N_BLOCK] = {name, segment, Py_None, t_mapped, arrival, q, q, states, args[5], Py_None,
                                       args[6], counters, s_empty, s_one, Py_None, args[7], Py_None, fr, Py_None,
                                       nn};
            for (int k = 0; k < N_BLOCK; k++) {
                if (PyObject_SetAttr(obj, S_BL[k], vals[k]) < 0) { Py_CLEAR(obj); break; }
            }
        }
        Py_XDECREF(q); Py_XDECREF(arrival); Py_XDECREF(name); Py_XDECREF(segment); Py_XDECREF(nn);
        Py_DECREF(states);
        res = obj;
    }
done:
    for (int k = 0; k < 7; k++) Py_XDECREF(col[k]);
    Py_XDECREF(idx); Py_XDECREF(t_mapped); Py_XDECREF(counters); Py_XDECREF(dts);
    return res;
}

static PyMethodDef methods[] = {
    {"chunk", (PyCFunction)(void (*)(void))chunk, METH_FASTCALL,
     "chunk(pipe, clock, frames, arrays_fn, width, kind, keys, link, empty, block_cls) -> the chunk's block, "
     "or (next, idx, t_mapped, counters, dts) for the Python loop to go on (see the source)"},
    {"frames", frames, METH_VARARGS,
     "frames(pipe, clock, t_dev, seq, t_host, start, idx, t_mapped, counters, dts) -> index of the first frame "
     "not taken (see the module's source)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_pass_accel",
    "Compiled twin of the common case of NodePipeline._process_frames' per-frame loop.", -1, methods,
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
    INTERN(s_name, "name");
    INTERN(s_segment, "segment");
    for (int k = 0; k < 7; k++) INTERN(S_FR[k], FR_NAMES[k]);
    for (int k = 0; k < N_BLOCK; k++) INTERN(S_BL[k], BL_NAMES[k]);
#undef INTERN
    if ((s_empty = PyTuple_New(0)) == NULL || (s_one = PyLong_FromLong(1)) == NULL) return NULL;
    PyObject *all = PySlice_New(NULL, NULL, NULL), *four = PyLong_FromLong(4);
    PyObject *first4 = four ? PySlice_New(NULL, four, NULL) : NULL;
    Py_XDECREF(four);
    if (all == NULL || first4 == NULL) { Py_XDECREF(all); Py_XDECREF(first4); return NULL; }
    s_q_index = PyTuple_Pack(2, all, first4);  /* states[:, :4] */
    Py_DECREF(all);
    Py_DECREF(first4);
    if (s_q_index == NULL) return NULL;
    return PyModule_Create(&moduledef);
}
