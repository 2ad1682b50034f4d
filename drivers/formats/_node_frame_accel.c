/*
 * Compiled twin of the HMCS node-frame decoder's byte loop (drivers/formats/node_frame.py holds the
 * reference and the rules; docs/protocol.md the format). One call decodes a whole chunk: sync search,
 * CRC, resynchronisation, sequence and device-clock state per node id, scaling, remaps and the
 * counters, and makes the same Sample objects the Python decoder makes (the same values to the bit:
 * the same double operations in the same order, no fused multiply-add).
 *
 *   Core(stats, sample_cls, frame_scales, warn, node_id, max_payload, temp_scale, temp_offset, board, mag,
 *        node_mags)
 *       stats: the decoder's DecoderStats, whose fields this core keeps up to date after every call;
 *       sample_cls: drivers.sample.Sample; frame_scales: node_frame.frame_scales (asked once per
 *       full-scale byte); warn: called with a node id the first time a frame of an unexpected id comes
 *       (node_id >= 0 filters, -1 accepts every id); temp_scale, temp_offset: degrees C per count and
 *       at count 0; board, mag: None or (perm, signs), the board's and
 *       the magnetometer's remap; node_mags: None or {node id: None or (perm, signs)}.
 *   feed(data, t_host) -> list of Samples;  flush(t_host) -> list;  reset();  buffered -> int.
 *   feed_rows(data, t_host[, cls]) -> None or the same frames as columns (drivers/formats/frames.py:
 *       FrameRows; with cls = FrameRows, that object itself).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>
#include <stdint.h>
#include <string.h>

#include "_slots.h"

#define HEADER_SIZE 11
#define CRC_SIZE 2
#define IMU_PAYLOAD 22
#define VER_SHIFTED 0x10
#define TYPE_IMU 1
#define FLAG_MAG_FRESH 0x01
#define FLAG_MAG_OVERFLOW 0x02
#define FLAG_MAG_QMC 0x08
#define HMC_OVERFLOW (-4096)

enum { ST_BYTES_IN, ST_FRAMES, ST_CRC, ST_RESYNCS, ST_DISCARDED, ST_SEQ_GAPS, ST_LOST, ST_DUPLICATES,
       ST_BAD, ST_OTHER, ST_MAG_OVF, ST_CLOCK_RESETS, ST_N };
static const char *STAT_NAMES[ST_N] = {"bytes_in", "frames", "crc_errors", "resyncs", "bytes_discarded",
                                       "seq_gaps", "lost_frames", "duplicates", "bad_frames", "other",
                                       "mag_overflows", "clock_resets"};

typedef struct { int present; int perm[3]; double sign[3]; } Remap;
typedef struct { int has_seq; int seq; int has_t; uint32_t t_raw; int64_t epoch_us; } NodeSt;
typedef struct { int known; int has_mag; double sa, sg, sm; } Scales;

typedef struct {
    PyObject_HEAD
    PyObject *stats, *sample_cls, *frame_scales, *warn;
    int node_id, max_payload, aligned, any_node_mag;
    double temp_scale, temp_offset;
    Remap board, mag, node_mag[256];
    unsigned char node_mag_set[256], warned[256];
    NodeSt nodes[256];
    Scales scales[512];
    long long count[ST_N], synced[ST_N];
    unsigned char *buf;
    Py_ssize_t len, cap;
} Core;

static uint16_t CRC_TABLE[256];

static void crc_init(void)
{
    for (int i = 0; i < 256; i++) {
        uint16_t c = (uint16_t)(i << 8);
        for (int k = 0; k < 8; k++) c = (uint16_t)((c & 0x8000) ? (c << 1) ^ 0x1021 : c << 1);
        CRC_TABLE[i] = c;
    }
}

static uint16_t crc16(const unsigned char *p, Py_ssize_t n)
{
    uint16_t c = 0xFFFF;
    for (Py_ssize_t i = 0; i < n; i++) c = (uint16_t)((c << 8) ^ CRC_TABLE[((c >> 8) ^ p[i]) & 0xFF]);
    return c;
}

/* None or (perm, signs) -> r; 0 ok, -1 error set */
static int parse_remap(PyObject *o, Remap *r)
{
    r->present = 0;
    if (o == Py_None) return 0;
    PyObject *perm, *signs;
    if (!PyArg_ParseTuple(o, "OO", &perm, &signs)) return -1;
    for (int i = 0; i < 3; i++) {
        PyObject *p = PySequence_GetItem(perm, i), *s = PySequence_GetItem(signs, i);
        if (p == NULL || s == NULL) { Py_XDECREF(p); Py_XDECREF(s); return -1; }
        long pv = PyLong_AsLong(p);
        double sv = PyFloat_AsDouble(s);
        Py_DECREF(p); Py_DECREF(s);
        if (PyErr_Occurred()) return -1;
        if (pv < 0 || pv > 2) { PyErr_SetString(PyExc_ValueError, "remap axis out of range"); return -1; }
        r->perm[i] = (int)pv;
        r->sign[i] = sv;
    }
    r->present = 1;
    return 0;
}

static void apply(const Remap *r, double v[3])
{
    double x = v[0], y = v[1], z = v[2];
    double t[3] = {x, y, z};
    v[0] = t[r->perm[0]] * r->sign[0];
    v[1] = t[r->perm[1]] * r->sign[1];
    v[2] = t[r->perm[2]] * r->sign[2];
}

static PyObject *S_ST[ST_N];  /* STAT_NAMES interned (module init) */

/* 1 when setattr on an instance of t is a store into its __dict__ for every name of S_ST (the generic
   setattr, a __dict__, none of the names a data descriptor of the class: DecoderStats, a dataclass), 0 if
   not, -1 with an exception; remembered for the last class asked about */
static int stats_plain(PyTypeObject *t)
{
    static PyTypeObject *known;
    static int answer;
    if (t == known) return answer;
    int ok = t->tp_setattro == PyObject_GenericSetAttr && t->tp_dictoffset != 0;
    for (int i = 0; ok && i < ST_N; i++) {
        PyObject *d = PyObject_GetAttr((PyObject *)t, S_ST[i]);
        if (d == NULL) {
            if (!PyErr_ExceptionMatches(PyExc_AttributeError)) return -1;
            PyErr_Clear();
            continue;
        }
        ok = Py_TYPE(d)->tp_descr_set == NULL;
        Py_DECREF(d);
    }
    Py_XINCREF(t);  /* kept: no other class can come to its address */
    Py_XSETREF(known, t);
    answer = ok;
    return ok;
}

static int sync_stats(Core *c)
{
    PyObject *dict = NULL;  /* the stats' __dict__ when setattr is a store into it (no class lookup a name) */
    int plain = -2;
    for (int i = 0; i < ST_N; i++) {
        if (c->count[i] == c->synced[i]) continue;
        if (plain == -2) {
            if ((plain = stats_plain(Py_TYPE(c->stats))) < 0) return -1;
            if (plain && (dict = PyObject_GenericGetDict(c->stats, NULL)) == NULL) return -1;
            if (dict != NULL && !PyDict_CheckExact(dict)) Py_CLEAR(dict);
        }
        PyObject *v = PyLong_FromLongLong(c->count[i]);
        if (v == NULL) { Py_XDECREF(dict); return -1; }
        int rc = dict != NULL ? PyDict_SetItem(dict, S_ST[i], v) : PyObject_SetAttr(c->stats, S_ST[i], v);
        Py_DECREF(v);
        if (rc < 0) { Py_XDECREF(dict); return -1; }
        c->synced[i] = c->count[i];
    }
    Py_XDECREF(dict);
    return 0;
}

static PyObject *vec3(const double v[3])
{
    npy_intp dims[1] = {3};
    PyObject *a = PyArray_SimpleNew(1, dims, NPY_DOUBLE);
    if (a == NULL) return NULL;
    double *d = (double *)PyArray_DATA((PyArrayObject *)a);
    d[0] = v[0]; d[1] = v[1]; d[2] = v[2];
    return a;
}

static inline int be16(const unsigned char *p) { return (int16_t)(uint16_t)((p[0] << 8) | p[1]); }

static const Scales *scales_of(Core *c, int fs, int flags)
{
    int key = fs | ((flags & FLAG_MAG_QMC) << 5);
    Scales *s = &c->scales[key];
    if (s->known) return s;
    PyObject *r = PyObject_CallFunction(c->frame_scales, "iO", fs, (flags & FLAG_MAG_QMC) ? Py_True : Py_False);
    if (r == NULL) return NULL;
    PyObject *sa, *sg, *sm;
    if (!PyArg_ParseTuple(r, "OOO", &sa, &sg, &sm)) { Py_DECREF(r); return NULL; }
    s->sa = PyFloat_AsDouble(sa);
    s->sg = PyFloat_AsDouble(sg);
    s->has_mag = sm != Py_None;
    s->sm = s->has_mag ? PyFloat_AsDouble(sm) : 0.0;
    Py_DECREF(r);
    if (PyErr_Occurred()) return NULL;
    s->known = 1;
    return s;
}

/* One decoded IMU frame (what a Sample holds, in SI units) */
typedef struct { int node, seq, flags, has_mag; double t_dev, temp, gyr[3], acc[3], mag[3]; } Row;

/* Rows of one feed_rows call, grown as needed: first the caller's buffer (ROWS_LOCAL rows on its stack: a
   read pass's chunk holds a few frames), then the heap (heap = 1) */
#define ROWS_LOCAL 16
typedef struct { Row *rows; Py_ssize_t n, cap; int heap; } RowBuf;

/* One type-1 frame at p (CRC checked) -> *r; 1 decoded, 0 dropped (counted), -1 error. */
static int imu_decode(Core *c, const unsigned char *p, Row *r)
{
    int node = p[4];
    int seq = p[5] | (p[6] << 8);
    uint32_t t_us = (uint32_t)p[7] | ((uint32_t)p[8] << 8) | ((uint32_t)p[9] << 16) | ((uint32_t)p[10] << 24);
    const unsigned char *q = p + HEADER_SIZE;
    int ax = be16(q), ay = be16(q + 2), az = be16(q + 4), tc = be16(q + 6);
    int gx = be16(q + 8), gy = be16(q + 10), gz = be16(q + 12);
    int mx = be16(q + 14), mz = be16(q + 16), my = be16(q + 18);
    int flags = q[20], fs = q[21];
    if (c->node_id >= 0 && node != c->node_id) {
        c->count[ST_OTHER]++;
        if (!c->warned[node]) {
            c->warned[node] = 1;
            PyObject *w = PyObject_CallFunction(c->warn, "i", node);
            if (w == NULL) return -1;
            Py_DECREF(w);
        }
        return 0;
    }
    NodeSt *st = &c->nodes[node];
    if (st->has_seq) {
        int d = (seq - st->seq) & 0xFFFF;
        if (d != 1) {
            if (d == 0) {
                c->count[ST_DUPLICATES]++;
                return 0;
            }
            c->count[ST_SEQ_GAPS]++;
            if (d < 0x8000) c->count[ST_LOST] += d - 1;
        }
    }
    st->seq = seq;
    st->has_seq = 1;
    if (st->has_t && t_us < st->t_raw) {
        if (st->t_raw - t_us > 0x80000000u) {
            st->epoch_us += (int64_t)1 << 32;
        } else {
            st->epoch_us += (int64_t)(st->t_raw - t_us);
            c->count[ST_CLOCK_RESETS]++;
        }
    }
    st->t_raw = t_us;
    st->has_t = 1;
    const Scales *sc = scales_of(c, fs, flags);
    if (sc == NULL) return -1;
    double acc[3] = {(double)ax * sc->sa, (double)ay * sc->sa, (double)az * sc->sa};
    double gyr[3] = {(double)gx * sc->sg, (double)gy * sc->sg, (double)gz * sc->sg};
    int has_mag = 0;
    double mag[3] = {0.0, 0.0, 0.0};
    if (flags & FLAG_MAG_FRESH) {
        int qmc = flags & FLAG_MAG_QMC;
        if ((flags & FLAG_MAG_OVERFLOW) || (!qmc && (mx == HMC_OVERFLOW || my == HMC_OVERFLOW || mz == HMC_OVERFLOW))) {
            flags |= FLAG_MAG_OVERFLOW;
            c->count[ST_MAG_OVF]++;
        } else if (sc->has_mag) {
            mag[0] = (double)mx * sc->sm;
            mag[1] = (double)my * sc->sm;
            mag[2] = (double)mz * sc->sm;
            const Remap *mr = (c->any_node_mag && c->node_mag_set[node]) ? &c->node_mag[node] : &c->mag;
            if (mr->present) apply(mr, mag);
            has_mag = 1;
        }
    }
    if (c->board.present) {
        apply(&c->board, acc);
        apply(&c->board, gyr);
    }
    c->count[ST_FRAMES]++;
    r->node = node;
    r->seq = seq;
    r->flags = flags;
    r->has_mag = has_mag;
    r->t_dev = (double)(st->epoch_us + (int64_t)t_us) / 1000000.0;
    r->temp = (double)tc * c->temp_scale + c->temp_offset;
    memcpy(r->gyr, gyr, sizeof gyr);
    memcpy(r->acc, acc, sizeof acc);
    memcpy(r->mag, mag, sizeof mag);
    return 1;
}

/* One type-1 frame at p (CRC checked) -> a new Sample, Py_None (borrowed, dropped) or NULL (error). */
static PyObject *imu_sample(Core *c, const unsigned char *p, PyObject *t_host)
{
    Row r;
    int k = imu_decode(c, p, &r);
    if (k < 0) return NULL;
    if (k == 0) return Py_None;
    PyObject *args[9] = {NULL};
    PyObject *res = NULL;
    args[0] = PyLong_FromLong(r.node);
    args[1] = PyLong_FromLong(r.seq);
    args[2] = PyFloat_FromDouble(r.t_dev);
    args[3] = t_host;
    Py_INCREF(t_host);
    args[4] = vec3(r.gyr);
    args[5] = vec3(r.acc);
    if (r.has_mag) {
        args[6] = vec3(r.mag);
    } else {
        args[6] = Py_None;
        Py_INCREF(Py_None);
    }
    args[7] = PyFloat_FromDouble(r.temp);
    args[8] = PyLong_FromLong(r.flags);
    for (int i = 0; i < 9; i++)
        if (args[i] == NULL) goto done;
    res = PyObject_Vectorcall(c->sample_cls, args, 9, NULL);
done:
    for (int i = 0; i < 9; i++) Py_XDECREF(args[i]);
    return res;
}

static int grow(Core *c, Py_ssize_t need)
{
    if (need <= c->cap) return 0;
    Py_ssize_t cap = c->cap ? c->cap : 512;
    while (cap < need) cap *= 2;
    unsigned char *b = PyMem_Realloc(c->buf, (size_t)cap);
    if (b == NULL) { PyErr_NoMemory(); return -1; }
    c->buf = b;
    c->cap = cap;
    return 0;
}

/* The bytes of data (any object with the buffer protocol) counted and appended to the buffer, as
   NodeFrameDecoder.feed begins: 0, or -1 with an exception */
static int take(Core *c, PyObject *data)
{
    Py_buffer view;
    if (PyObject_GetBuffer(data, &view, PyBUF_SIMPLE) < 0) return -1;
    c->count[ST_BYTES_IN] += view.len;
    if (grow(c, c->len + view.len) < 0) { PyBuffer_Release(&view); return -1; }
    memcpy(c->buf + c->len, view.buf, (size_t)view.len);
    c->len += view.len;
    PyBuffer_Release(&view);
    return 0;
}

/* The byte loop of NodeFrameDecoder.feed over what is buffered; appends samples to out, or (rb not
   NULL) the decoded rows to rb. */
static int scan(Core *c, PyObject *out, PyObject *t_host, RowBuf *rb)
{
    unsigned char *buf = c->buf;
    Py_ssize_t n_buf = c->len, pos = 0;
    int rc = 0;
    for (;;) {
        Py_ssize_t i = -1;
        for (Py_ssize_t k = pos; k + 1 < n_buf; k++) {
            const unsigned char *hit = memchr(buf + k, 0xA5, (size_t)(n_buf - 1 - k));
            if (hit == NULL) break;
            k = hit - buf;
            if (buf[k + 1] == 0x5A) { i = k; break; }
        }
        if (i < 0) {
            /* keep a trailing first sync byte: its partner may come in the next chunk */
            Py_ssize_t end = (n_buf > pos && buf[n_buf - 1] == 0xA5) ? n_buf - 1 : n_buf;
            if (end > pos) {
                c->count[ST_DISCARDED] += end - pos;
                c->aligned = 0;
                pos = end;
            }
            break;
        }
        if (i > pos) {
            c->count[ST_DISCARDED] += i - pos;
            c->aligned = 0;
            pos = i;
        }
        if (n_buf - pos < 4) break;
        int vt = buf[pos + 2], n = buf[pos + 3];
        if ((vt & 0xF0) != VER_SHIFTED || n > c->max_payload) {
            c->count[ST_DISCARDED]++;
            c->aligned = 0;
            pos++;
            continue;
        }
        Py_ssize_t end = pos + HEADER_SIZE + n + CRC_SIZE;
        if (end > n_buf) break;
        if (crc16(buf + pos + 2, end - 2 - (pos + 2)) != (buf[end - 2] | (buf[end - 1] << 8))) {
            c->count[ST_CRC]++;
            c->count[ST_DISCARDED]++;
            c->aligned = 0;
            pos++;
            continue;
        }
        if (!c->aligned) {
            c->count[ST_RESYNCS]++;
            c->aligned = 1;
        }
        if (vt == (VER_SHIFTED | TYPE_IMU)) {
            if (n == IMU_PAYLOAD && rb != NULL) {
                if (rb->n == rb->cap) {
                    Py_ssize_t cap = rb->cap ? 2 * rb->cap : 16;
                    Row *nr = rb->heap ? PyMem_Realloc(rb->rows, (size_t)cap * sizeof(Row))
                                       : PyMem_Malloc((size_t)cap * sizeof(Row));
                    if (nr == NULL) { PyErr_NoMemory(); rc = -1; pos = end; break; }
                    if (!rb->heap && rb->n > 0) memcpy(nr, rb->rows, (size_t)rb->n * sizeof(Row));
                    rb->rows = nr;
                    rb->cap = cap;
                    rb->heap = 1;
                }
                int k = imu_decode(c, buf + pos, &rb->rows[rb->n]);
                if (k < 0) { rc = -1; pos = end; break; }
                rb->n += k;
            } else if (n == IMU_PAYLOAD) {
                PyObject *s = imu_sample(c, buf + pos, t_host);
                if (s == NULL) { rc = -1; pos = end; break; }
                if (s != Py_None) {
                    int r = PyList_Append(out, s);
                    Py_DECREF(s);
                    if (r < 0) { rc = -1; pos = end; break; }
                }
            } else {
                c->count[ST_BAD]++;
            }
        } else {
            c->count[ST_OTHER]++;
        }
        pos = end;
    }
    if (pos) {
        memmove(buf, buf + pos, (size_t)(n_buf - pos));
        c->len = n_buf - pos;
    }
    return rc;
}

static PyObject *Core_feed(Core *c, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) { PyErr_SetString(PyExc_TypeError, "feed(data, t_host)"); return NULL; }
    if (take(c, args[0]) < 0) return NULL;
    PyObject *out = PyList_New(0);
    if (out == NULL) return NULL;
    int rc = scan(c, out, args[1], NULL);
    if (sync_stats(c) < 0 || rc < 0) { Py_DECREF(out); return NULL; }
    return out;
}

static PyObject *rows_array(Py_ssize_t n, const RowBuf *rb, int which)
{
    npy_intp dims[2] = {n, 3};
    PyObject *a = PyArray_SimpleNew(2, dims, NPY_DOUBLE);
    if (a == NULL) return NULL;
    double *d = (double *)PyArray_DATA((PyArrayObject *)a);
    for (Py_ssize_t i = 0; i < n; i++) {
        const Row *r = &rb->rows[i];
        const double *v = which == 0 ? r->gyr : which == 1 ? r->acc : r->mag;
        d[3 * i] = v[0]; d[3 * i + 1] = v[1]; d[3 * i + 2] = v[2];
    }
    return a;
}

/* feed_rows(data, t_host) -> None (no IMU frame completed) or the frames as columns:
   (node, nodes, seq, t_dev, gyr, acc, mag, has_mag, temp, flags): node the one node id of every frame
   or -1 when they differ, nodes bytes (one id per frame), seq/flags lists of int, t_dev/temp lists of
   float, gyr/acc/mag (n, 3) float64 (mag's row is zeros where has_mag, bytes of 0/1, is 0): the
   values feed() puts in its Samples, bit for bit. */
/* With a third argument cls (drivers.formats.frames.FrameRows): that object, its slots set here as
   FrameRows.__init__ sets them (the columns, t_host, n, _samples = None) instead of the tuple. */
static PyObject *S_FR[13];  /* the slots' names, interned at module init */
static const char *FR_NAMES[13] = {"node", "nodes", "seq", "t_dev", "gyr", "acc", "mag", "has_mag", "temp", "flags",
                                   "t_host", "n", "_samples"};
static Slots fr_slots;  /* FrameRows' slots (looked up again if another class is passed) */

static PyObject *Core_feed_rows(Core *c, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2 && nargs != 3) { PyErr_SetString(PyExc_TypeError, "feed_rows(data, t_host[, cls])"); return NULL; }
    if (take(c, args[0]) < 0) return NULL;
    Row local[ROWS_LOCAL];
    RowBuf rb = {local, 0, ROWS_LOCAL, 0};
    int rc = scan(c, NULL, args[1], &rb);
    PyObject *res = NULL;
    if (sync_stats(c) < 0 || rc < 0) goto done;
    if (rb.n == 0) { res = Py_None; Py_INCREF(res); goto done; }
    {
        Py_ssize_t n = rb.n;
        int node = rb.rows[0].node;
        PyObject *nodes = PyBytes_FromStringAndSize(NULL, n);
        PyObject *seq = PyList_New(n), *t_dev = PyList_New(n), *temp = PyList_New(n), *flags = PyList_New(n);
        PyObject *has = PyBytes_FromStringAndSize(NULL, n);
        PyObject *gyr = rows_array(n, &rb, 0), *acc = rows_array(n, &rb, 1), *mag = rows_array(n, &rb, 2);
        if (!nodes || !seq || !t_dev || !temp || !flags || !has || !gyr || !acc || !mag) goto cols_fail;
        char *nb = PyBytes_AS_STRING(nodes), *hb = PyBytes_AS_STRING(has);
        for (Py_ssize_t i = 0; i < n; i++) {
            const Row *r = &rb.rows[i];
            PyObject *a = PyLong_FromLong(r->seq), *b = PyFloat_FromDouble(r->t_dev);
            PyObject *t = PyFloat_FromDouble(r->temp), *f = PyLong_FromLong(r->flags);
            if (!a || !b || !t || !f) { Py_XDECREF(a); Py_XDECREF(b); Py_XDECREF(t); Py_XDECREF(f); goto cols_fail; }
            PyList_SET_ITEM(seq, i, a);
            PyList_SET_ITEM(t_dev, i, b);
            PyList_SET_ITEM(temp, i, t);
            PyList_SET_ITEM(flags, i, f);
            nb[i] = (char)r->node;
            hb[i] = (char)(r->has_mag != 0);
            if (r->node != node) node = -1;
        }
        if (nargs == 3) {
            PyObject *nd = PyLong_FromLong(node), *nn = PyLong_FromSsize_t(n);
            if (nd != NULL && nn != NULL && slots_of(&fr_slots, args[2], S_FR, 13) == 0) {
                PyObject *vals[13] = {nd, nodes, seq, t_dev, gyr, acc, mag, has, temp, flags, args[1], nn, Py_None};
                res = slots_new(&fr_slots, vals);
            }
            Py_XDECREF(nd); Py_XDECREF(nn);
            Py_DECREF(nodes); Py_DECREF(seq); Py_DECREF(t_dev); Py_DECREF(gyr); Py_DECREF(acc); Py_DECREF(mag);
            Py_DECREF(has); Py_DECREF(temp); Py_DECREF(flags);
        } else {
            res = Py_BuildValue("(iNNNNNNNNN)", node, nodes, seq, t_dev, gyr, acc, mag, has, temp, flags);
        }
        goto done;
cols_fail:
        Py_XDECREF(nodes); Py_XDECREF(seq); Py_XDECREF(t_dev); Py_XDECREF(temp); Py_XDECREF(flags);
        Py_XDECREF(has); Py_XDECREF(gyr); Py_XDECREF(acc); Py_XDECREF(mag);
    }
done:
    if (rb.heap) PyMem_Free(rb.rows);
    return res;
}

static PyObject *Core_flush(Core *c, PyObject *t_host)
{
    PyObject *out = PyList_New(0);
    if (out == NULL) return NULL;
    while (c->len > 0) {
        /* the candidate at the front can never complete: slide past it one byte, as a failed CRC does */
        memmove(c->buf, c->buf + 1, (size_t)(c->len - 1));
        c->len--;
        c->count[ST_DISCARDED]++;
        c->aligned = 0;
        if (scan(c, out, t_host, NULL) < 0) { sync_stats(c); Py_DECREF(out); return NULL; }
    }
    if (sync_stats(c) < 0) { Py_DECREF(out); return NULL; }
    return out;
}

static PyObject *Core_reset(Core *c, PyObject *Py_UNUSED(ignored))
{
    c->len = 0;
    c->aligned = 1;
    for (int i = 0; i < 256; i++) c->nodes[i].has_seq = 0; /* a reconnect may skip frames: not a gap */
    Py_RETURN_NONE;
}

static PyObject *Core_buffered(Core *c, void *Py_UNUSED(closure)) { return PyLong_FromSsize_t(c->len); }

static int Core_init(Core *c, PyObject *args, PyObject *kwds)
{
    PyObject *stats, *sample_cls, *frame_scales, *warn, *board, *mag, *node_mags;
    int node_id, max_payload;
    double temp_scale, temp_offset;
    if (!PyArg_ParseTuple(args, "OOOOiiddOOO", &stats, &sample_cls, &frame_scales, &warn, &node_id, &max_payload,
                          &temp_scale, &temp_offset, &board, &mag, &node_mags))
        return -1;
    if (node_id < -1 || node_id > 255 || max_payload < IMU_PAYLOAD || max_payload > 255) {
        PyErr_SetString(PyExc_ValueError, "node_id must be -1..255 and max_payload 22..255");
        return -1;
    }
    Py_INCREF(stats); Py_XSETREF(c->stats, stats);
    Py_INCREF(sample_cls); Py_XSETREF(c->sample_cls, sample_cls);
    Py_INCREF(frame_scales); Py_XSETREF(c->frame_scales, frame_scales);
    Py_INCREF(warn); Py_XSETREF(c->warn, warn);
    c->node_id = node_id;
    c->max_payload = max_payload;
    c->temp_scale = temp_scale;
    c->temp_offset = temp_offset;
    c->aligned = 1;
    c->len = 0;
    memset(c->nodes, 0, sizeof c->nodes);
    memset(c->scales, 0, sizeof c->scales);
    memset(c->warned, 0, sizeof c->warned);
    memset(c->node_mag_set, 0, sizeof c->node_mag_set);
    c->any_node_mag = 0;
    if (parse_remap(board, &c->board) < 0 || parse_remap(mag, &c->mag) < 0) return -1;
    if (node_mags != Py_None) {
        PyObject *key, *value;
        Py_ssize_t it = 0;
        if (!PyDict_Check(node_mags)) { PyErr_SetString(PyExc_TypeError, "node_mags must be a dict or None"); return -1; }
        while (PyDict_Next(node_mags, &it, &key, &value)) {
            long nid = PyLong_AsLong(key);
            if (PyErr_Occurred()) return -1;
            if (nid < 0 || nid > 255) { PyErr_SetString(PyExc_ValueError, "node id out of range"); return -1; }
            if (parse_remap(value, &c->node_mag[nid]) < 0) return -1;
            c->node_mag_set[nid] = 1;
            c->any_node_mag = 1;
        }
    }
    for (int i = 0; i < ST_N; i++) {
        PyObject *v = PyObject_GetAttrString(stats, STAT_NAMES[i]);
        if (v == NULL) return -1;
        c->count[i] = c->synced[i] = PyLong_AsLongLong(v);
        Py_DECREF(v);
        if (PyErr_Occurred()) return -1;
    }
    return 0;
}

static int Core_traverse(Core *c, visitproc visit, void *arg)
{
    Py_VISIT(c->stats); Py_VISIT(c->sample_cls); Py_VISIT(c->frame_scales); Py_VISIT(c->warn);
    return 0;
}

static int Core_clear(Core *c)
{
    Py_CLEAR(c->stats); Py_CLEAR(c->sample_cls); Py_CLEAR(c->frame_scales); Py_CLEAR(c->warn);
    return 0;
}

static void Core_dealloc(Core *c)
{
    PyObject_GC_UnTrack(c);
    Core_clear(c);
    PyMem_Free(c->buf);
    Py_TYPE(c)->tp_free((PyObject *)c);
}

static PyMethodDef Core_methods[] = {
    {"feed", (PyCFunction)(void (*)(void))Core_feed, METH_FASTCALL, "feed(data, t_host): the completed samples."},
    {"feed_rows", (PyCFunction)(void (*)(void))Core_feed_rows, METH_FASTCALL,
     "feed_rows(data, t_host[, cls]): the completed IMU frames as columns (see the source), or None."},
    {"flush", (PyCFunction)Core_flush, METH_O, "flush(t_host): the end of the data (see NodeFrameDecoder.flush)."},
    {"reset", (PyCFunction)Core_reset, METH_NOARGS, "Forget buffered bytes and sequence state; counters are kept."},
    {NULL, NULL, 0, NULL}
};

static PyGetSetDef Core_getset[] = {
    {"buffered", (getter)Core_buffered, NULL, "bytes held for the rest of a frame", NULL},
    {NULL, NULL, NULL, NULL, NULL}
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "drivers.formats._node_frame_accel.Core",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The node-frame decoder's state and byte loop (see drivers/formats/node_frame.py).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Core_init,
    .tp_dealloc = (destructor)Core_dealloc,
    .tp_traverse = (traverseproc)Core_traverse,
    .tp_clear = (inquiry)Core_clear,
    .tp_methods = Core_methods,
    .tp_getset = Core_getset,
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_node_frame_accel",
    "Compiled byte loop of the HMCS node-frame decoder (drivers/formats/node_frame.py is its twin).", -1, NULL,
};

PyMODINIT_FUNC PyInit__node_frame_accel(void)
{
    import_array();
    crc_init();
    for (int k = 0; k < ST_N; k++)
        if ((S_ST[k] = PyUnicode_InternFromString(STAT_NAMES[k])) == NULL) return NULL;
    for (int k = 0; k < 13; k++)
        if ((S_FR[k] = PyUnicode_InternFromString(FR_NAMES[k])) == NULL) return NULL;
    if (PyType_Ready(&CoreType) < 0) return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL) return NULL;
    Py_INCREF(&CoreType);
    if (PyModule_AddObject(m, "Core", (PyObject *)&CoreType) < 0) {
        Py_DECREF(&CoreType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
