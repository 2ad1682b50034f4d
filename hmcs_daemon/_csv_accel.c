/*
 * Compiled whole-table CSV reading and writing for `hmcs fuse` (see hmcs_daemon/csv_columns.py, which
 * holds the pure-Python twin and the rules). Both functions give exactly what the Python code gives:
 *
 *   parse(data, start, ncols, used, line0, columns, first_empty, lines)
 *       data: the bytes from offset start on are the rows after the header line; ncols: fields per
 *       row; used: tuple of the field indices to convert; line0: line number of the first line.
 *       Writes each used field's values into its array of columns (a tuple of 1-D float64 arrays, any
 *       stride, one per used field; an empty cell is NaN), the source line of each row into lines
 *       (int64; its length bounds the rows) and into first_empty (int64, one per used field) the
 *       first row whose cell was empty (-1: none). Returns the number of rows, or a tuple
 *       (reason, line) when the fast path does not apply (quotes, control bytes, field counts, a cell
 *       that is not a plain number); the caller then reads the file with the csv module, which gives
 *       the exact error or the values. One pass over each line: the number is read as the field is
 *       scanned. Numbers: Python's float() syntax without underscores; values correctly rounded
 *       (Clinger's fast path for up to 15 digits and |exponent| <= 22, strtod otherwise), as float()
 *       rounds them.
 *
 *   count_lines(data, start): the number of '\n' in data[start:] (the rows to allocate).
 *
 *   format_into(buffer, columns, kinds, nrows) -> int
 *       The CSV rows written at the start of a bytearray (grown when short, never shrunk); returns
 *       their length. One buffer reused block after block: no new allocation (page faults) per block.
 *       columns: sequence of 1-D arrays (any stride) of nrows; kinds: one letter per column:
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

/* The number token that starts at s (no whitespace before it), read up to the first byte that
 * cannot continue it (at most up to stop). Returns the end of the token with the value in *out, or
 * NULL when the token is not Python float() syntax (or not plain: then the caller falls back). */
static const unsigned char *scan_number(const unsigned char *s, const unsigned char *stop, double *out)
{
    const unsigned char *p = s;
    int neg = 0, digits = 0, sig = 0, exp10 = 0, eneg = 0, edigits = 0, big = 0;
    long e = 0;
    uint64_t m = 0;
    if (p < stop && (*p == '+' || *p == '-')) { neg = *p == '-'; p++; }
    if (p < stop && (*p | 0x20) >= 'a' && (*p | 0x20) <= 'z') {
        const unsigned char *w = p;
        while (p < stop && (*p | 0x20) >= 'a' && (*p | 0x20) <= 'z') p++;
        if (ieq(w, (size_t)(p - w), "inf") || ieq(w, (size_t)(p - w), "infinity")) { *out = neg ? -HUGE_VAL : HUGE_VAL; return p; }
        if (ieq(w, (size_t)(p - w), "nan")) { *out = neg ? -NAN : NAN; return p; }
        return NULL;
    }
    for (; p < stop && *p >= '0' && *p <= '9'; p++) {
        digits++;
        if (sig == 0 && *p == '0') continue;
        if (sig < 19) m = m * 10 + (uint64_t)(*p - '0'); else { big = 1; exp10++; }
        sig++;
    }
    if (p < stop && *p == '.') {
        p++;
        for (; p < stop && *p >= '0' && *p <= '9'; p++) {
            digits++;
            if (sig == 0 && *p == '0') { exp10--; continue; }
            if (sig < 19) { m = m * 10 + (uint64_t)(*p - '0'); exp10--; } else big = 1;
            sig++;
        }
    }
    if (digits == 0) return NULL;
    if (p < stop && (*p == 'e' || *p == 'E')) {
        p++;
        if (p < stop && (*p == '+' || *p == '-')) { eneg = *p == '-'; p++; }
        for (; p < stop && *p >= '0' && *p <= '9'; p++) {
            edigits++;
            if (e < 100000) e = e * 10 + (*p - '0');
        }
        if (edigits == 0) return NULL;
    }
    if (p - s > 128) return NULL;  /* long cells are left to Python */
    {
        long k = exp10 + (eneg ? -e : e);
        if (!big && sig <= 15 && k >= -22 && k <= 22) {
            double v = (double)m;  /* exact: m < 10^15 < 2^53 */
            v = k >= 0 ? v * POW10[k] : v / POW10[-k];  /* one correctly rounded operation */
            *out = neg ? -v : v;
            return p;
        }
    }
    {
        char buf[160];
        char *end;
        size_t n = (size_t)(p - s);
        memcpy(buf, s, n);
        buf[n] = 0;
        *out = strtod(buf, &end);  /* correctly rounded in glibc, as float() */
        return end == buf + n ? p : NULL;
    }
}

/* a byte that makes a line not plain (the csv module would read it otherwise) */
static int is_special(unsigned char c)
{
    return c == '"' || c == '\r' || (c < 0x20 && c != '\t' && c != '\v' && c != '\f');
}

static PyObject *refuse(const char *why, Py_ssize_t line)
{
    return Py_BuildValue("(sn)", why, line);
}

#define MAX_FIELDS 64

static PyObject *py_parse(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer dv, fv, lv, cv[MAX_FIELDS];
    Py_ssize_t start, ncols, line, nused, maxrows, rows = 0, k, ncv = 0;
    Py_ssize_t used_of[MAX_FIELDS];  /* field index -> output column, or -1 */
    char *colp[MAX_FIELDS];
    Py_ssize_t colstep[MAX_FIELDS];
    PyObject *used, *cols, *result = NULL;
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "parse(data, start, ncols, used, line0, columns, first_empty, lines)");
        return NULL;
    }
    start = PyLong_AsSsize_t(args[1]);
    ncols = PyLong_AsSsize_t(args[2]);
    line = PyLong_AsSsize_t(args[4]);
    if (PyErr_Occurred()) return NULL;
    used = args[3];
    cols = args[5];
    if (!PyTuple_Check(used) || !PyTuple_Check(cols) || PyTuple_GET_SIZE(cols) != PyTuple_GET_SIZE(used)) {
        PyErr_SetString(PyExc_TypeError, "used and columns must be tuples of one length");
        return NULL;
    }
    nused = PyTuple_GET_SIZE(used);
    if (ncols < 1 || nused < 1) { PyErr_SetString(PyExc_ValueError, "ncols and used must not be empty"); return NULL; }
    if (ncols > MAX_FIELDS) return refuse("more than 64 columns", line);
    for (k = 0; k < ncols; k++) used_of[k] = -1;
    for (k = 0; k < nused; k++) {
        Py_ssize_t f = PyLong_AsSsize_t(PyTuple_GET_ITEM(used, k));
        if (PyErr_Occurred()) return NULL;
        if (f < 0 || f >= ncols) { PyErr_SetString(PyExc_ValueError, "used index out of range"); return NULL; }
        used_of[f] = k;
    }
    if (PyObject_GetBuffer(args[0], &dv, PyBUF_SIMPLE) < 0) return NULL;
    if (PyObject_GetBuffer(args[6], &fv, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) { PyBuffer_Release(&dv); return NULL; }
    if (PyObject_GetBuffer(args[7], &lv, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) goto fail_f;
    maxrows = lv.len / (Py_ssize_t)sizeof(int64_t);
    if (fv.len != nused * (Py_ssize_t)sizeof(int64_t) || start < 0 || start > dv.len) {
        PyErr_SetString(PyExc_ValueError, "first_empty must hold one int64 per used field; start within data");
        goto fail_l;
    }
    for (k = 0; k < nused; k++) {
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(cols, k), &cv[k], PyBUF_WRITABLE | PyBUF_STRIDES) < 0) goto fail_c;
        ncv++;
        if (cv[k].ndim != 1 || cv[k].itemsize != (Py_ssize_t)sizeof(double) || cv[k].shape[0] < maxrows) {
            PyErr_SetString(PyExc_ValueError, "columns must be 1-D float64 arrays of at least as many rows as lines");
            goto fail_c;
        }
        colp[k] = (char *)cv[k].buf;
        colstep[k] = cv[k].strides[0];
    }
    {
        const unsigned char *p = (const unsigned char *)dv.buf + start, *end = (const unsigned char *)dv.buf + dv.len;
        int64_t *F = (int64_t *)fv.buf, *L = (int64_t *)lv.buf;
        const char *why = NULL;
        for (k = 0; k < nused; k++) F[k] = -1;
        while (p < end) {
            const unsigned char *eol = memchr(p, '\n', (size_t)(end - p));
            const unsigned char *stop = eol ? eol : end, *a;
            uint64_t emask = 0;  /* the used fields empty in this row */
            int nonblank = 0;
            Py_ssize_t field = 0;
            if (stop > p && stop[-1] == '\r') stop--;  /* CRLF */
            for (a = p; a < stop && is_ws(*a); a++) {}
            if (a < stop && *a == '#') {  /* a comment, if it holds only plain bytes */
                for (; a < stop; a++) if (is_special(*a)) { why = "quote or control byte"; break; }
                if (why) break;
                goto next_line;
            }
            if (rows >= maxrows) { why = "more rows than lines"; break; }
            a = p;
            for (;;) {  /* one field from a: a number (used) or anything plain (unused) up to ',' */
                const unsigned char *b;
                if (field >= ncols) {  /* more fields than the header: only a blank line may */
                    for (b = a; b < stop && (is_ws(*b) || *b == ','); b++) {}
                    if (!(b == stop && !nonblank)) why = "field count";
                    break;
                }
                k = used_of[field];
                if (k >= 0) {
                    const unsigned char *s = a;
                    double x;
                    while (s < stop && is_ws(*s)) s++;
                    if (s == stop || *s == ',') {
                        x = NAN;
                        emask |= (uint64_t)1 << k;
                        b = s;
                    } else {
                        b = scan_number(s, stop, &x);
                        if (!b) { why = "not a plain number"; break; }
                        while (b < stop && is_ws(*b)) b++;
                        if (b < stop && *b != ',') { why = "not a plain number"; break; }
                        nonblank = 1;
                    }
                    *(double *)(colp[k] + rows * colstep[k]) = x;
                } else {
                    for (b = a; b < stop && *b != ','; b++) {
                        if (is_special(*b)) { why = "quote or control byte"; break; }
                        if (!is_ws(*b)) nonblank = 1;
                    }
                    if (why) break;
                    if (b - a > 131072) { why = "long field"; break; }  /* the csv module's limit */
                }
                field++;
                if (b >= stop) break;
                a = b + 1;
            }
            if (why) break;
            if (nonblank) {
                if (field != ncols) { why = "field count"; break; }
                while (emask) {  /* rare: note the first empty cell of each field */
                    int j = __builtin_ctzll(emask);
                    if (F[j] < 0) F[j] = rows;
                    emask &= emask - 1;
                }
                L[rows++] = line;
            }
        next_line:
            line++;
            if (!eol) break;
            p = eol + 1;
        }
        result = why ? refuse(why, line) : PyLong_FromSsize_t(rows);
    }
fail_c:
    for (k = 0; k < ncv; k++) PyBuffer_Release(&cv[k]);
fail_l:
    PyBuffer_Release(&lv);
fail_f:
    PyBuffer_Release(&fv);
    PyBuffer_Release(&dv);
    return result;
}

/* the number of '\n' bytes in data[start:] */
static PyObject *py_count_lines(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    Py_buffer dv;
    Py_ssize_t start, n = 0;
    (void)self;
    if (nargs != 2) { PyErr_SetString(PyExc_TypeError, "count_lines(data, start)"); return NULL; }
    start = PyLong_AsSsize_t(args[1]);
    if (PyErr_Occurred()) return NULL;
    if (PyObject_GetBuffer(args[0], &dv, PyBUF_SIMPLE) < 0) return NULL;
    if (start < 0 || start > dv.len) {
        PyBuffer_Release(&dv);
        PyErr_SetString(PyExc_ValueError, "start must be within data");
        return NULL;
    }
    {
        const char *p = (const char *)dv.buf + start, *end = (const char *)dv.buf + dv.len;
        while (p < end && (p = memchr(p, '\n', (size_t)(end - p))) != NULL) { n++; p++; }
    }
    PyBuffer_Release(&dv);
    return PyLong_FromSsize_t(n);
}

/* ----------------------------------------------------------------------------------------- format */

/* the text being written: the caller's bytearray, grown in place, ``p`` its buffer. The row loop reserves ROOM_* bytes a cell before each row, so the fast paths
 * write without checks; only Python's formatting (any length) grows the buffer itself. */
typedef struct { PyObject *obj; char *p; size_t len, cap, row; } Out;

/* the most a fast-path cell writes: '.9g' 15 ("-1.23456789e-05", "-0.000123456789"), '.6f' below 1e9
 * 17, an int64 20 digits and a sign; with the comma before it */
#define ROOM_NUMBER 24u
#define ROOM_BOOL 2u

static int grow(Out *o, size_t need)
{
    if (o->len + need <= o->cap) return 1;
    {
        size_t cap = o->cap ? o->cap : 1 << 16;
        while (cap < o->len + need) cap *= 2;
        if (PyByteArray_Resize(o->obj, (Py_ssize_t)cap) < 0) return 0;
        o->p = PyByteArray_AS_STRING(o->obj);
        o->cap = cap;
    }
    return 1;
}

/* Python's formatting of x with type 'g' or 'f' and the given precision, appended to o (then room
 * for the rest of the row again). */
static int put_python(Out *o, double x, char type, int prec)
{
    char *s = PyOS_double_to_string(x, type, prec, 0, NULL);
    size_t n;
    if (!s) return 0;
    n = strlen(s);
    if (!grow(o, n + o->row)) { PyMem_Free(s); return 0; }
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

/* the trailing zeros of 0..9999 written with four digits (TZ4[0] = 4); filled when the module loads */
static unsigned char TZ4[10000];

static void fill_tz4(void)
{
    int v;
    TZ4[0] = 4;
    for (v = 1; v < 10000; v++) TZ4[v] = v % 1000 == 0 ? 3 : v % 100 == 0 ? 2 : v % 10 == 0 ? 1 : 0;
}

/* format(x, '.9g'): nine significant digits from one scaling by a power of ten (one rounding, so
 * the digits are Python's unless the scaled value is within 1e-6 of a tie, left to Python). Integer
 * arithmetic where libm calls would cost (the exponent from the bits, floor by truncation).
 * The caller has reserved ROOM_NUMBER bytes. */
static int put_g9(Out *o, double x)
{
    double a = fabs(x), scaled = 0.0, frac;
    int E, i, nd, e2;
    uint64_t bits;
    uint32_t D, fl;
    char dig[24], t[24], *w;
    if (a == 0.0) {
        if (signbit(x)) o->p[o->len++] = '-';
        o->p[o->len++] = '0';
        return 1;
    }
    if (!(a >= 1e-13 && a < 1e30)) return put_python(o, x, 'g', 9);
    if (a < 1e9 && a == (double)(uint32_t)a) {  /* a whole number: its digits, as '.9g' writes it */
        w = o->p + o->len;
        if (x < 0) *w++ = '-';
        w = put_uint(w, (uint32_t)a, 0);
        o->len = (size_t)(w - o->p);
        return 1;
    }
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
    {  /* nine digits: one, then four pairs from a table; zeros after them for the fixed-size copies */
        uint32_t hi = D / 100000000u, lo = D % 100000000u, p4 = lo / 10000u, q4 = lo % 10000u;
        dig[0] = (char)('0' + hi);
        memcpy(dig + 1, PAIRS + 2 * (p4 / 100u), 2);
        memcpy(dig + 3, PAIRS + 2 * (p4 % 100u), 2);
        memcpy(dig + 5, PAIRS + 2 * (q4 / 100u), 2);
        memcpy(dig + 7, PAIRS + 2 * (q4 % 100u), 2);
        memset(dig + 9, '0', sizeof dig - 9);
        /* the significant digits: the trailing zeros of the last eight from a table of four */
        nd = 9 - (q4 ? TZ4[q4] : 4 + (p4 ? TZ4[p4] : 4));
    }
    w = o->p + o->len;
    if (x < 0) *w++ = '-';
    /* the text is laid out in t with copies of fixed size (no loop whose length varies from cell to
     * cell) and its length added to w; the caller's room (ROOM_NUMBER) covers the 16 bytes copied */
    if (E >= 0 && E < 9) {  /* dig[0..E], then '.' and the rest of the significant digits if any */
        memcpy(t, dig, 16);
        memcpy(t + E + 2, dig + E + 1, 8);
        t[E + 1] = '.';
        memcpy(w, t, 16);
        w += nd > E + 1 ? nd + 1 : E + 1;
    } else if (E < 0 && E >= -4) {  /* "0.", -E - 1 zeros, the significant digits */
        memcpy(t, "0.000000", 8);
        memcpy(t + 1 - E, dig, 16);
        memcpy(w, t, 16);
        w += 1 - E + nd;
    } else {  /* d[.ddd]e+XX: the exponent has two digits in the range of this path */
        int ae = E < 0 ? -E : E, at = nd > 1 ? nd + 1 : 1;
        t[0] = dig[0];
        t[1] = '.';
        memcpy(t + 2, dig + 1, 8);
        t[at] = 'e';
        t[at + 1] = E < 0 ? '-' : '+';
        memcpy(t + at + 2, PAIRS + 2 * ae, 2);
        memcpy(w, t, 16);
        w += at + 4;
    }
    o->len = (size_t)(w - o->p);
    return 1;
}

/* format(x, '.6f'); the caller has reserved ROOM_NUMBER bytes */
static int put_f6(Out *o, double x)
{
    double a = fabs(x), scaled, fl, frac;
    uint64_t D;
    char *w;
    if (!(a < 1e9)) return put_python(o, x, 'f', 6);  /* also NaN */
    scaled = a * 1e6;  /* one rounding: error <= 2^-53 relative, under 0.06 absolute */
    fl = (double)(uint64_t)scaled;  /* floor: 0 <= scaled < 1e15, so the truncation is exact */
    frac = scaled - fl;
    if (fabs(frac - 0.5) < scaled * 4e-16 + 1e-7) return put_python(o, x, 'f', 6);
    D = (uint64_t)fl + (frac > 0.5);
    w = o->p + o->len;
    if (signbit(x)) *w++ = '-';  /* Python keeps the sign of -0.0 and of values that round to 0 */
    w = put_uint(w, D / 1000000u, 0);
    *w++ = '.';
    {  /* the six decimals: three pairs from the table */
        uint32_t f = (uint32_t)(D % 1000000u), hi = f / 10000u, lo = f % 10000u;
        memcpy(w, PAIRS + 2 * hi, 2);
        memcpy(w + 2, PAIRS + 2 * (lo / 100u), 2);
        memcpy(w + 4, PAIRS + 2 * (lo % 100u), 2);
        w += 6;
    }
    o->len = (size_t)(w - o->p);
    return 1;
}

/* rows copied per tile: the cells of TILE rows are gathered column by column (sequential reads of
 * each column, which the prefetcher follows) before they are written row by row */
#define TILE 64
#define MAX_COLS 128

typedef union { double d; int64_t i; unsigned char b; } Cell;

/* the CSV text of the columns into o; 0 with a Python error set on failure */
static int format_rows(Out *o, Py_buffer *views, const char *kinds, Py_ssize_t ncol, Py_ssize_t nrows)
{
    Cell tile[TILE * MAX_COLS];
    size_t row = 1;  /* the newline */
    Py_ssize_t i0, r, j;
    for (j = 0; j < ncol; j++) row += kinds[j] == 'b' ? ROOM_BOOL : ROOM_NUMBER;
    o->row = row;
    for (i0 = 0; i0 < nrows; i0 += TILE) {
        Py_ssize_t m = nrows - i0 < TILE ? nrows - i0 : TILE;
        for (j = 0; j < ncol; j++) {
            const char *src = (const char *)views[j].buf + i0 * views[j].strides[0];
            const Py_ssize_t step = views[j].strides[0];
            Cell *c = tile + j;
            if (kinds[j] == 'b')
                for (r = 0; r < m; r++, src += step, c += ncol) c->b = *(const unsigned char *)src;
            else
                for (r = 0; r < m; r++, src += step, c += ncol) memcpy(c, src, 8);
        }
        for (r = 0; r < m; r++) {
            const Cell *c = tile + r * ncol;
            if (!grow(o, row)) return 0;
            for (j = 0; j < ncol; j++) {
                const char kind = kinds[j];
                if (j) o->p[o->len++] = ',';
                if (kind == 'b') {
                    o->p[o->len++] = c[j].b ? '1' : '0';
                } else if (kind == 'i') {
                    int64_t v = c[j].i;
                    char *w = o->p + o->len;
                    if (v < 0) { *w++ = '-'; w = put_uint(w, (uint64_t)0 - (uint64_t)v, 0); }
                    else w = put_uint(w, (uint64_t)v, 0);
                    o->len = (size_t)(w - o->p);
                } else {
                    double x = c[j].d;
                    if (kind == 'v' && isnan(x)) continue;
                    if (!(kind == 'f' ? put_f6(o, x) : put_g9(o, x))) return 0;
                }
            }
            o->p[o->len++] = '\n';
        }
    }
    return 1;
}

/* the column buffers (1-D, any stride) of format's arguments; the number acquired in *got */
static int get_columns(PyObject *cols, const char *kinds, Py_ssize_t nk, Py_ssize_t nrows, Py_buffer *views,
                       Py_ssize_t *got)
{
    Py_ssize_t ncol, j;
    *got = 0;
    if (!PySequence_Check(cols) || (ncol = PySequence_Size(cols)) != nk || ncol > MAX_COLS || ncol < 1) {
        PyErr_SetString(PyExc_ValueError, "columns must be 1..128 arrays, one per kind");
        return 0;
    }
    for (j = 0; j < ncol; j++) {
        PyObject *c = PySequence_GetItem(cols, j);
        Py_ssize_t item = kinds[j] == 'b' ? 1 : 8;
        int r;
        if (!c) return 0;
        r = PyObject_GetBuffer(c, &views[j], PyBUF_STRIDES);
        Py_DECREF(c);
        if (r < 0) return 0;
        (*got)++;
        if (!strchr("gvfib", kinds[j])) { PyErr_Format(PyExc_ValueError, "unknown kind %c", kinds[j]); return 0; }
        if (views[j].ndim != 1 || views[j].itemsize != item || views[j].shape[0] != nrows) {
            PyErr_Format(PyExc_ValueError, "column %zd must be 1-D with %zd items of %zd bytes", j, nrows, item);
            return 0;
        }
    }
    return 1;
}

static PyObject *py_format_into(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    PyObject *result = NULL;
    const char *kinds;
    Py_ssize_t nk, nrows, j, got = 0;
    Py_buffer views[MAX_COLS];
    Out o = {NULL, NULL, 0, 0, 0};
    (void)self;
    if (nargs != 4) { PyErr_SetString(PyExc_TypeError, "format_into(buffer, columns, kinds, nrows)"); return NULL; }
    if (!PyByteArray_Check(args[0])) { PyErr_SetString(PyExc_TypeError, "buffer must be a bytearray"); return NULL; }
    kinds = PyUnicode_AsUTF8AndSize(args[2], &nk);
    nrows = PyLong_AsSsize_t(args[3]);
    if (!kinds || PyErr_Occurred()) return NULL;
    o.obj = args[0];
    o.p = PyByteArray_AS_STRING(o.obj);
    o.cap = (size_t)PyByteArray_GET_SIZE(o.obj);
    if (!get_columns(args[1], kinds, nk, nrows, views, &got)) goto done;
    if (format_rows(&o, views, kinds, nk, nrows)) result = PyLong_FromSize_t(o.len);
done:
    for (j = 0; j < got; j++) PyBuffer_Release(&views[j]);
    return result;
}

static PyMethodDef methods[] = {
    {"parse", (PyCFunction)(void (*)(void))py_parse, METH_FASTCALL,
     "parse(data, start, ncols, used, line0, columns, first_empty, lines): rows read, or (reason, line) "
     "to fall back."},
    {"count_lines", (PyCFunction)(void (*)(void))py_count_lines, METH_FASTCALL,
     "count_lines(data, start): the number of newline bytes in data[start:]."},
    {"format_into", (PyCFunction)(void (*)(void))py_format_into, METH_FASTCALL,
     "format_into(buffer, columns, kinds, nrows): the CSV rows written at the start of the bytearray "
     "(grown when short, never shrunk); returns their length."},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_csv_accel",
    "Compiled twin of hmcs_daemon.csv_columns (whole-table CSV reading and writing).", -1, methods,
    NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__csv_accel(void)
{
    fill_tz4();
    return PyModule_Create(&moduledef);
}
