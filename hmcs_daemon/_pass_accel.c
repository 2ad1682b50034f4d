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

static PyObject *frames(PyObject *self, PyObject *args)
{
    PyObject *pipe, *clock, *t_devs, *seqs, *idx, *t_mapped, *counters, *dts;
    double t_host;
    Py_ssize_t start;
    if (!PyArg_ParseTuple(args, "OOO!O!dnO!O!O!O!", &pipe, &clock, &PyList_Type, &t_devs, &PyList_Type, &seqs,
                          &t_host, &start, &PyList_Type, &idx, &PyList_Type, &t_mapped, &PyList_Type, &counters,
                          &PyList_Type, &dts))
        return NULL;
    Py_ssize_t n = PyList_GET_SIZE(t_devs);
    if (PyList_GET_SIZE(seqs) != n) {
        PyErr_SetString(PyExc_ValueError, "t_dev and seq differ in length");
        return NULL;
    }
    if (start < 0 || start >= n || !isfinite(t_host)) return PyLong_FromSsize_t(start < 0 ? 0 : start);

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
        return r < 0 ? NULL : PyLong_FromSsize_t(start);
    if (prev_t_dev != prev_t_dev) return PyLong_FromSsize_t(start);  /* the first sample after a (re)start */

    /* the sequence number and the clock's sample count */
    PyObject *v = PyObject_GetAttr(pipe, s_prev_seq);
    if (v == NULL) return NULL;
    int seq_ok = PyLong_CheckExact(v);
    prev_seq = seq_ok ? PyLong_AsLongLong(v) : 0;
    Py_DECREF(v);
    if (!seq_ok) return PyLong_FromSsize_t(start);  /* None: no previous sequence number */
    if (prev_seq == -1 && PyErr_Occurred()) return NULL;
    v = PyObject_GetAttr(clock, s_samples);
    if (v == NULL) return NULL;
    int cs_ok = PyLong_CheckExact(v);
    clock_samples = cs_ok ? PyLong_AsLongLong(v) : 0;
    Py_DECREF(v);
    if (!cs_ok || clock_samples <= 0) {
        if (PyErr_Occurred()) return NULL;
        return PyLong_FromSsize_t(start);
    }
    PyObject *win_min = PyObject_GetAttr(clock, s_win_min);  /* (t_dev, d) of the current window's minimum */
    if (win_min == NULL) return NULL;
    if (!PyTuple_CheckExact(win_min) || PyTuple_GET_SIZE(win_min) != 2
        || !PyFloat_CheckExact(PyTuple_GET_ITEM(win_min, 1))) {
        Py_DECREF(win_min);
        return PyLong_FromSsize_t(start);
    }
    win_min_d = PyFloat_AS_DOUBLE(PyTuple_GET_ITEM(win_min, 1));

    /* the counters, in their order: the four this loop changes found by name */
    PyObject *cdict = PyObject_GetAttr(pipe, s_counters);
    if (cdict == NULL) { Py_DECREF(win_min); return NULL; }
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
        if (PyErr_Occurred()) return NULL;
        return PyLong_FromSsize_t(start);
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
        if (pending < 0) return NULL;
        return PyLong_FromSsize_t(start);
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
    return PyLong_FromSsize_t(i);
error:
    for (int k = 0; k < nk; k++) Py_DECREF(vals[k]);
    Py_DECREF(cdict);
    Py_DECREF(win_min);
    return NULL;
}

static PyMethodDef methods[] = {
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
#undef INTERN
    return PyModule_Create(&moduledef);
}
