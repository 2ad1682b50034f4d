/*
 * Compiled whole-table CSV reading and writing for `hmcs fuse` (see hmcs_daemon/csv_columns.py, which
 * holds the pure-Python twin and the rules). Both functions give exactly what the Python code gives:
 *
 *   parse(data, ncols, used, line0, values, empty, lines)
 *       data: the bytes after the header line; ncols: fields per row; used: tuple of the field indices
 *       to convert (one output column each); line0: line number of data's first line. Fills values
 *       (rows x len(used) float64), empty (same, uint8: the cell was blank) and lines (rows, int64:
 *       the source line). Returns the number of rows, or a tuple (reason, line) when the fast path
 *       does not apply (quotes, control bytes, field counts, a cell that is not a plain number); the
 *       caller then reads the file with the csv module, which gives the exact error or the values.
 *       Numbers: Python's float() syntax without underscores; values correctly rounded (Clinger's fast
 *       path for up to 15 digits and |exponent| <= 22, strtod otherwise), as float() rounds them.
 *
 *   format(columns, kinds, nrows) -> bytes
 *       columns: sequence of C-contiguous arrays of nrows; kinds: one letter per column:
 *       'g' float64 as format(x, '.9g'), 'v' the same but NaN as an empty cell, 'f' float64 as
 *       format(x, '.6f'), 'i' int64 as str(x), 'b' bool (uint8) as 0/1. Rows end with '\n'.
 *       Floats take a correctly rounded fast path; anything near a rounding tie, very large or small,
 *       NaN or infinite goes through PyOS_double_to_string, the function Python's format() uses.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static const double POW10[23] = {
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* ------------------------------------------------------------------------------------------ parse */

static int is_ws(unsigned char c) { return c == ' ' || c == '\t' || c == '\v' || c == '\f'; }

static int ieq(const unsigned char *s, size_t n, const char *word)
{
    size_t i;
    if (strlen(word) != n) return 0;
    for (i = 0; i < n; i++) {
        unsigned char c = s[i];
        if (c >= 'A' && c <= 'Z') c = (unsigned char)(c - 'A' + 'a');
        if (c != (unsigned char)word[i]) return 0;
    }
    return 1;
}

/* One stripped cell s[0..n) to *out. 1 = a number, 0 = not Python float() syntax (or not plain). */
static int parse_number(const unsigned char *s, size_t n, double *out)
{
    size_t i = 0;
    int neg = 0, digits = 0, sig = 0, exp10 = 0, eneg = 0, edigits = 0, big = 0;
    long e = 0;
    uint64_t m = 0;
    if (i < n && (s[i] == '+' || s[i] == '-')) { neg = s[i] == '-'; i++; }
    if (i < n && (s[i] | 0x20) >= 'a' && (s[i] | 0x20) <= 'z') {
        if (ieq(s + i, n - i, "inf") || ieq(s + i, n - i, "infinity")) { *out = neg ? -HUGE_VAL : HUGE_VAL; return 1; }
        if (ieq(s + i, n - i, "nan")) { *out = neg ? -NAN : NAN; return 1; }
        return 0;
    }
    for (; i < n && s[i] >= '0' && s[i] <= '9'; i++) {
        digits++;
        if (sig == 0 && s[i] == '0') continue;
        if (sig < 19) m = m * 10 + (uint64_t)(s[i] - '0'); else { big = 1; exp10++; }
        sig++;
    }
    if (i < n && s[i] == '.') {
        i++;
        for (; i < n && s[i] >= '0' && s[i] <= '9'; i++) {
            digits++;
            if (sig == 0 && s[i] == '0') { exp10--; continue; }
            if (sig < 19) { m = m * 10 + (uint64_t)(s[i] - '0'); exp10--; } else big = 1;
            sig++;
        }
    }
    if (digits == 0) return 0;
    if (i < n && (s[i] == 'e' || s[i] == 'E')) {
        i++;
        if (i < n && (s[i] == '+' || s[i] == '-')) { eneg = s[i] == '-'; i++; }
        for (; i < n && s[i] >= '0' && s[i] <= '9'; i++) {
            edigits++;
            if (e < 100000) e = e * 10 + (s[i] - '0');
        }
        if (edigits == 0) return 0;
    }
    if (i != n) return 0;
    {
        long k = exp10 + (eneg ? -e : e);
        if (!big && sig <= 15 && k >= -22 && k <= 22) {
            double v = (double)m;  /* exact: m < 10^15 < 2^53 */
            v = k >= 0 ? v * POW10[k] : v / POW10[-k];  /* one correctly rounded operation */
            *out = neg ? -v : v;
            return 1;
        }
    }
    {
        char buf[160];
        char *end;
        if (n >= sizeof(buf)) return 0;
        memcpy(buf, s, n);
        buf[n] = 0;
        *out = strtod(buf, &end);  /* correctly rounded in glibc, as float() */
        return end == buf + n;
    }
}

static PyObject *refuse(const char *why, Py_ssize_t line)
{
    return Py_BuildValue("(sn)", why, line);
}

static PyObject *py_parse(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer dv, vv, ev, lv;
    Py_ssize_t ncols, line, nused, maxrows, rows = 0, k;
    Py_ssize_t used_of[64];  /* field index -> output column, or -1 */
    PyObject *used, *result = NULL;
    (void)self;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "parse(data, ncols, used, line0, values, empty, lines)");
        return NULL;
    }
    ncols = PyLong_AsSsize_t(args[1]);
    line = PyLong_AsSsize_t(args[3]);
    if (PyErr_Occurred()) return NULL;
    used = args[2];
    if (!PyTuple_Check(used)) { PyErr_SetString(PyExc_TypeError, "used must be a tuple"); return NULL; }
    nused = PyTuple_GET_SIZE(used);
    if (ncols < 1) { PyErr_SetString(PyExc_ValueError, "ncols must be >= 1"); return NULL; }
    if (ncols > 64) return refuse("more than 64 columns", line);
    for (k = 0; k < ncols; k++) used_of[k] = -1;
    for (k = 0; k < nused; k++) {
        Py_ssize_t f = PyLong_AsSsize_t(PyTuple_GET_ITEM(used, k));
        if (PyErr_Occurred()) return NULL;
        if (f < 0 || f >= ncols) { PyErr_SetString(PyExc_ValueError, "used index out of range"); return NULL; }
        used_of[f] = k;
    }
    if (PyObject_GetBuffer(args[0], &dv, PyBUF_SIMPLE) < 0) return NULL;
    if (PyObject_GetBuffer(args[4], &vv, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) { PyBuffer_Release(&dv); return NULL; }
    if (PyObject_GetBuffer(args[5], &ev, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) goto fail_v;
    if (PyObject_GetBuffer(args[6], &lv, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) goto fail_e;
    maxrows = lv.len / (Py_ssize_t)sizeof(int64_t);
    if (nused == 0 || vv.len < maxrows * nused * (Py_ssize_t)sizeof(double) || ev.len < maxrows * nused) {
        PyErr_SetString(PyExc_ValueError, "values, empty and lines must hold the same number of rows");
        goto fail_l;
    }
    {
        const unsigned char *p = (const unsigned char *)dv.buf, *end = p + dv.len;
        double *V = (double *)vv.buf;
        unsigned char *E = (unsigned char *)ev.buf;
        int64_t *L = (int64_t *)lv.buf;
        const char *why = NULL;
        while (p < end) {
            const unsigned char *eol = memchr(p, '\n', (size_t)(end - p)), *q;
            const unsigned char *stop = eol ? eol : end;
            int blank = 1, comment = 0;
            if (stop > p && stop[-1] == '\r') stop--;  /* CRLF */
            for (q = p; q < stop; q++) {
                unsigned char c = *q;
                if (c == '"' || c == '\r' || (c < 0x20 && c != '\t' && c != '\v' && c != '\f')) { why = "quote or control byte"; break; }
                if (blank && !is_ws(c) && c != ',') {
                    if (c == '#') {
                        /* a comment if '#' starts the first field */
                        const unsigned char *r = p;
                        while (r < q && is_ws(*r)) r++;
                        comment = r == q;
                    }
                    blank = 0;
                }
            }
            if (why) break;
            if (!blank && !comment) {
                Py_ssize_t field = 0;
                const unsigned char *a = p;
                if (rows >= maxrows) { why = "more rows than lines"; break; }
                for (;;) {
                    const unsigned char *b = a;
                    while (b < stop && *b != ',') b++;
                    if (field >= ncols) { why = "field count"; break; }
                    k = used_of[field];
                    if (k < 0 && b - a > 131072) { why = "long field"; break; }  /* the csv module's limit */
                    if (k >= 0) {
                        const unsigned char *s = a, *t = b;
                        double x;
                        while (s < t && is_ws(*s)) s++;
                        while (t > s && is_ws(t[-1])) t--;
                        if (t - s > 128) { why = "long cell"; break; }
                        if (s == t) {
                            V[rows * nused + k] = NAN;
                            E[rows * nused + k] = 1;
                        } else {
                            int ok;
                            for (q = s; q < t; q++) if (*q >= 0x80) break;
                            ok = q == t && parse_number(s, (size_t)(t - s), &x);
                            if (!ok) { why = "not a plain number"; break; }
                            V[rows * nused + k] = x;
                            E[rows * nused + k] = 0;
                        }
                    }
                    field++;
                    if (b >= stop) break;
                    a = b + 1;
                }
                if (why) break;
                if (field != ncols) { why = "field count"; break; }
                L[rows++] = line;
            }
            line++;
            if (!eol) break;
            p = eol + 1;
        }
        result = why ? refuse(why, line) : PyLong_FromSsize_t(rows);
    }
fail_l:
    PyBuffer_Release(&lv);
fail_e:
    PyBuffer_Release(&ev);
fail_v:
    PyBuffer_Release(&vv);
    PyBuffer_Release(&dv);
    return result;
}

/* ----------------------------------------------------------------------------------------- format */

/* the text being written: a bytes object grown in place (no copy at the end), ``p`` its buffer */
typedef struct { PyObject *bytes; char *p; size_t len, cap; } Out;

static int grow(Out *o, size_t need)
{
    if (o->len + need <= o->cap) return 1;
    {
        size_t cap = o->cap ? o->cap : 1 << 16;
        while (cap < o->len + need) cap *= 2;
        if (!o->bytes) o->bytes = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)cap);
        else if (_PyBytes_Resize(&o->bytes, (Py_ssize_t)cap) < 0) o->bytes = NULL;
        if (!o->bytes) return 0;
        o->p = PyBytes_AS_STRING(o->bytes);
        o->cap = cap;
    }
    return 1;
}

/* Python's formatting of x with type 'g' or 'f' and the given precision, appended to o. */
static int put_python(Out *o, double x, char type, int prec)
{
    char *s = PyOS_double_to_string(x, type, prec, 0, NULL);
    size_t n;
    if (!s) return 0;
    n = strlen(s);
    if (!grow(o, n)) { PyMem_Free(s); return 0; }
    memcpy(o->p + o->len, s, n);
    o->len += n;
    PyMem_Free(s);
    return 1;
}

static char *put_uint(char *w, uint64_t v, int width)  /* width 0: no padding */
{
    char tmp[24];
    int n = 0;
    do { tmp[n++] = (char)('0' + v % 10); v /= 10; } while (v);
    while (n < width) tmp[n++] = '0';
    while (n) *w++ = tmp[--n];
    return w;
}

/* "00" "01" ... "99": two decimal digits per lookup */
static const char PAIRS[201] =
    "00010203040506070809101112131415161718192021222324252627282930313233343536373839"
    "40414243444546474849505152535455565758596061626364656667686970717273747576777879"
    "8081828384858687888990919293949596979899";

/* format(x, '.9g'): nine significant digits from one scaling by a power of ten (one rounding, so
 * the digits are Python's unless the scaled value is within 1e-6 of a tie, left to Python). Integer
 * arithmetic where libm calls would cost (the exponent from the bits, floor by truncation). */
static int put_g9(Out *o, double x)
{
    double a = fabs(x), scaled = 0.0, frac;
    int E, i, nd, e2;
    uint64_t bits;
    uint32_t D, fl;
    char dig[9], *w;
    if (a == 0.0) {
        if (!grow(o, 2)) return 0;
        if (signbit(x)) o->p[o->len++] = '-';
        o->p[o->len++] = '0';
        return 1;
    }
    if (!(a >= 1e-13 && a < 1e30)) return put_python(o, x, 'g', 9);
    memcpy(&bits, &a, sizeof bits);
    e2 = (int)((bits >> 52) & 0x7FF) - 1023;  /* a in [2^e2, 2^(e2+1)): normal, since a >= 1e-13 */
    /* floor(e2 * log10(2)) (exact for |e2| < 1650; division, not a shift, keeps negatives right) */
    E = e2 >= 0 ? (e2 * 78913) >> 18 : -((-e2 * 78913 + (1 << 18) - 1) >> 18);
    for (i = 0; i < 3; i++) {
        int k = 8 - E;
        if (k < -22 || k > 22) return put_python(o, x, 'g', 9);
        scaled = k >= 0 ? a * POW10[k] : a / POW10[-k];  /* one rounding: error <= 2^-53 relative */
        if (scaled < 1e8) E--;
        else if (scaled >= 1e9) E++;
        else break;
    }
    if (!(scaled >= 1e8 && scaled < 1e9)) return put_python(o, x, 'g', 9);
    fl = (uint32_t)scaled;  /* floor: scaled is positive */
    frac = scaled - (double)fl;  /* exact */
    if (fabs(frac - 0.5) < 1e-6) return put_python(o, x, 'g', 9);  /* too near a tie to decide here */
    D = fl + (frac > 0.5);
    if (D == 1000000000u) { D = 100000000u; E++; }
    {  /* nine digits: one, then four pairs from a table */
        uint32_t hi = D / 100000000u, lo = D % 100000000u, p4 = lo / 10000u, q4 = lo % 10000u;
        dig[0] = (char)('0' + hi);
        memcpy(dig + 1, PAIRS + 2 * (p4 / 100u), 2);
        memcpy(dig + 3, PAIRS + 2 * (p4 % 100u), 2);
        memcpy(dig + 5, PAIRS + 2 * (q4 / 100u), 2);
        memcpy(dig + 7, PAIRS + 2 * (q4 % 100u), 2);
    }
    nd = 9;
    while (nd > 1 && dig[nd - 1] == '0') nd--;
    if (!grow(o, 24)) return 0;
    w = o->p + o->len;
    if (x < 0) *w++ = '-';
    if (E >= -4 && E < 9) {
        if (E >= 0) {
            for (i = 0; i <= E; i++) *w++ = dig[i];
            if (nd > E + 1) { *w++ = '.'; for (i = E + 1; i < nd; i++) *w++ = dig[i]; }
        } else {
            *w++ = '0'; *w++ = '.';
            for (i = 0; i < -E - 1; i++) *w++ = '0';
            for (i = 0; i < nd; i++) *w++ = dig[i];
        }
    } else {
        int ae = E < 0 ? -E : E;
        *w++ = dig[0];
        if (nd > 1) { *w++ = '.'; for (i = 1; i < nd; i++) *w++ = dig[i]; }
        *w++ = 'e';
        *w++ = E < 0 ? '-' : '+';
        w = put_uint(w, (uint64_t)ae, 2);
    }
    o->len = (size_t)(w - o->p);
    return 1;
}

/* format(x, '.6f') */
static int put_f6(Out *o, double x)
{
    double a = fabs(x), scaled, fl, frac;
    uint64_t D;
    char *w;
    if (!(a < 1e9)) return put_python(o, x, 'f', 6);  /* also NaN */
    scaled = a * 1e6;  /* one rounding: error <= 2^-53 relative, under 0.06 absolute */
    fl = floor(scaled);
    frac = scaled - fl;
    if (fabs(frac - 0.5) < scaled * 4e-16 + 1e-7) return put_python(o, x, 'f', 6);
    D = (uint64_t)fl + (frac > 0.5);
    if (!grow(o, 24)) return 0;
    w = o->p + o->len;
    if (signbit(x)) *w++ = '-';  /* Python keeps the sign of -0.0 and of values that round to 0 */
    w = put_uint(w, D / 1000000u, 0);
    *w++ = '.';
    w = put_uint(w, D % 1000000u, 6);
    o->len = (size_t)(w - o->p);
    return 1;
}

static PyObject *py_format(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    PyObject *cols, *result = NULL;
    const char *kinds;
    Py_ssize_t nk, ncol, nrows, i, j, got = 0;
    Py_buffer views[128];
    Out o = {NULL, NULL, 0, 0};
    (void)self;
    if (nargs != 3) { PyErr_SetString(PyExc_TypeError, "format(columns, kinds, nrows)"); return NULL; }
    cols = args[0];
    kinds = PyUnicode_AsUTF8AndSize(args[1], &nk);
    nrows = PyLong_AsSsize_t(args[2]);
    if (!kinds || PyErr_Occurred()) return NULL;
    if (!PySequence_Check(cols) || (ncol = PySequence_Size(cols)) != nk || ncol > 128 || ncol < 1) {
        PyErr_SetString(PyExc_ValueError, "columns must be 1..128 arrays, one per kind");
        return NULL;
    }
    for (j = 0; j < ncol; j++) {
        PyObject *c = PySequence_GetItem(cols, j);
        Py_ssize_t item = kinds[j] == 'b' ? 1 : 8;
        int r;
        if (!c) goto done;
        r = PyObject_GetBuffer(c, &views[j], PyBUF_C_CONTIGUOUS);
        Py_DECREF(c);
        if (r < 0) goto done;
        got++;
        if (!strchr("gvfib", kinds[j])) { PyErr_Format(PyExc_ValueError, "unknown kind %c", kinds[j]); goto done; }
        if (views[j].len != nrows * item) {
            PyErr_Format(PyExc_ValueError, "column %zd must hold %zd items of %zd bytes", j, nrows, item);
            goto done;
        }
    }
    /* room for a typical table at once (12 characters a cell): few resizes, each page written once */
    if (!grow(&o, (size_t)nrows * (size_t)ncol * 12u + 64u)) goto done;
    for (i = 0; i < nrows; i++) {
        for (j = 0; j < ncol; j++) {
            const char kind = kinds[j];
            if (j) {
                if (!grow(&o, 1)) goto done;
                o.p[o.len++] = ',';
            }
            if (kind == 'b') {
                if (!grow(&o, 1)) goto done;
                o.p[o.len++] = ((const unsigned char *)views[j].buf)[i] ? '1' : '0';
            } else if (kind == 'i') {
                int64_t v = ((const int64_t *)views[j].buf)[i];
                char *w;
                if (!grow(&o, 24)) goto done;
                w = o.p + o.len;
                if (v < 0) { *w++ = '-'; w = put_uint(w, (uint64_t)0 - (uint64_t)v, 0); }
                else w = put_uint(w, (uint64_t)v, 0);
                o.len = (size_t)(w - o.p);
            } else {
                double x = ((const double *)views[j].buf)[i];
                if (kind == 'v' && isnan(x)) continue;
                if (!(kind == 'f' ? put_f6(&o, x) : put_g9(&o, x))) goto done;
            }
        }
        if (!grow(&o, 1)) goto done;
        o.p[o.len++] = '\n';
    }
    if (!o.bytes) result = PyBytes_FromStringAndSize("", 0);
    else if (_PyBytes_Resize(&o.bytes, (Py_ssize_t)o.len) == 0) { result = o.bytes; o.bytes = NULL; }
    else o.bytes = NULL;  /* the failed resize freed it */
done:
    for (j = 0; j < got; j++) PyBuffer_Release(&views[j]);
    Py_XDECREF(o.bytes);
    return result;
}

static PyMethodDef methods[] = {
    {"parse", (PyCFunction)(void (*)(void))py_parse, METH_FASTCALL,
     "parse(data, ncols, used, line0, values, empty, lines): rows read, or (reason, line) to fall back."},
    {"format", (PyCFunction)(void (*)(void))py_format, METH_FASTCALL,
     "format(columns, kinds, nrows): the CSV rows as bytes."},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_csv_accel",
    "Compiled twin of hmcs_daemon.csv_columns (whole-table CSV reading and writing).", -1, methods,
    NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__csv_accel(void)
{
    return PyModule_Create(&moduledef);
}
