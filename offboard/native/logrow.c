/* Compiled formatter of the flight log's rows: offboard.native._logrow, the fast form of
 * offboard.flight.log.FlightLog._format (reference: ``fmt % row`` per row, joined, UTF-8).
 *
 *   format_rows(codes, rows, slow) -> bytes
 *
 * ``codes`` is a bytes object with one code per column: 's' (a string column: str(v)), 'g' (a
 * float column, "%.9g"), 'G' ("%.10g", the time column). Each row (a tuple of len(codes)) is
 * written as the values joined by ',' and ended by '\n'. A float column's value goes through
 * PyFloat_AsDouble and PyOS_double_to_string(x, 'g', prec, 0, NULL): exactly what CPython's
 * ``"%.9g" % v`` does (Objects/unicodeobject.c formatfloat), so the text is the same, "nan" /
 * "inf" / "-inf" included. A row this code does not write exactly as the reference would (a value
 * that is not a float or int, a non-ASCII or non-str string) is handed to ``slow(row)``, which
 * returns its bytes (the Python path: ``fmt % row`` or ``_format_slow``); a row of the wrong
 * length raises ValueError as the reference does.
 *
 * Why: formatting is the log's whole cost per row (44 columns: 13-20 us per row in Python, most
 * of it the %-operator's per-value objects, measured in bench/fly_latency.py's 250 Hz client);
 * here the digits come from the same dtoa into one buffer.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>
#include <math.h>

typedef struct {
    char *p;
    Py_ssize_t len, cap;
} Buf;

/* room for n more bytes */
static int buf_reserve(Buf *b, Py_ssize_t n)
{
    if (b->len + n <= b->cap) return 0;
    Py_ssize_t cap = b->cap ? b->cap : 4096;
    while (cap < b->len + n) cap *= 2;
    char *q = PyMem_Realloc(b->p, cap);
    if (q == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    b->p = q;
    b->cap = cap;
    return 0;
}

static int buf_put(Buf *b, const char *s, Py_ssize_t n)
{
    if (buf_reserve(b, n) < 0) return -1;
    memcpy(b->p + b->len, s, n);
    b->len += n;
    return 0;
}

/* ---- "%.<P>g" % x without dtoa, for P = 9 and 10 (the log's two float codes).
 *
 * The P significant digits are N = x * 10^k rounded to the nearest integer, 10^(P-1) <= N < 10^P:
 * the product is exact as a sum hi + lo (Dekker's two-product with an exact power of ten,
 * 0 <= k <= 22; for -22 <= k < 0 the quotient by 10^-k and its exact remainder), so N is the
 * correctly rounded integer unless x * 10^k is within 1e-6 of a half-integer: then (about 2 in a
 * million values), and for |x| outside the exponent range, this returns -1 and the caller uses
 * PyOS_double_to_string, whose text this is otherwise character for character (C99's %g: the
 * exponent form below 1e-4 and from 10^P, trailing zeros dropped, an exponent of at least two
 * digits). tests/test_native_logrow.py compares the two over random doubles of every range and
 * over the edge cases (ties, powers of ten, carries to the next decade).
 *
 * Why: PyOS_double_to_string (dtoa, its allocations and the string's copy) was 30 % of the
 * flight client's instructions per 250 Hz step (callgrind, bench/fly_latency.py's flight). */

static void two_prod(double a, double b, double *hi, double *lo)
{
    const double S = 134217729.0; /* 2^27 + 1: Dekker's split */
    double p = a * b;
    double ta = S * a, ah = ta - (ta - a), al = a - ah;
    double tb = S * b, bh = tb - (tb - b), bl = b - bh;
    *hi = p;
    *lo = ((ah * bh - p) + ah * bl + al * bh) + al * bl;
}

static const double POW10[23] = {1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11,
                                 1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

/* "%.<P>g" % x into out (at least 32 bytes); its length, or -1: use PyOS_double_to_string */
static int fmt_g(double x, int P, char *out)
{
    char *o = out;
    if (x != x) {
        memcpy(out, "nan", 3);
        return 3;
    }
    if (signbit(x)) *o++ = '-';
    double a = fabs(x);
    if (a == 0.0) {
        *o++ = '0';
        return (int)(o - out);
    }
    if (isinf(a)) {
        memcpy(o, "inf", 3);
        return (int)(o - out) + 3;
    }
    if (!(a >= 1e-13 && a < 1e30)) return -1;
    int e = (int)floor(log10(a));
    long long N = 0;
    for (int attempt = 0;; attempt++) {
        if (attempt == 3) return -1;
        int k = P - 1 - e;
        double hi, lo;
        if (k >= 0) {
            if (k > 22) return -1;
            two_prod(a, POW10[k], &hi, &lo);
        } else {
            if (k < -22) return -1;
            double p = POW10[-k], h, l;
            hi = a / p;
            two_prod(hi, p, &h, &l);
            lo = ((a - h) - l) / p;
        }
        double r = nearbyint(hi);
        double f = (hi - r) + lo;
        if (f > 0.5) {
            r += 1.0;
            f -= 1.0;
        } else if (f < -0.5) {
            r -= 1.0;
            f += 1.0;
        }
        if (fabs(fabs(f) - 0.5) < 1e-6) return -1; /* near a tie: dtoa decides */
        N = (long long)r;
        long long lo_n = (long long)POW10[P - 1], hi_n = (long long)POW10[P];
        if (N >= hi_n) {
            e++;
            continue;
        }
        if (N < lo_n) {
            e--;
            continue;
        }
        break;
    }
    char d[12];
    for (int i = P - 1; i >= 0; i--) {
        d[i] = (char)('0' + N % 10);
        N /= 10;
    }
    int nd = P;
    while (nd > 1 && d[nd - 1] == '0') nd--;
    if (e < -4 || e >= P) {
        *o++ = d[0];
        if (nd > 1) {
            *o++ = '.';
            memcpy(o, d + 1, (size_t)(nd - 1));
            o += nd - 1;
        }
        *o++ = 'e';
        int ex = e;
        *o++ = ex < 0 ? '-' : '+';
        if (ex < 0) ex = -ex;
        if (ex >= 100) *o++ = (char)('0' + ex / 100);
        *o++ = (char)('0' + (ex / 10) % 10);
        *o++ = (char)('0' + ex % 10);
    } else if (e >= 0) {
        for (int i = 0; i <= e; i++) *o++ = i < nd ? d[i] : '0';
        if (nd > e + 1) {
            *o++ = '.';
            memcpy(o, d + e + 1, (size_t)(nd - e - 1));
            o += nd - e - 1;
        }
    } else {
        *o++ = '0';
        *o++ = '.';
        for (int i = 0; i < -e - 1; i++) *o++ = '0';
        memcpy(o, d, (size_t)nd);
        o += nd;
    }
    return (int)(o - out);
}

/* "%.<P>g" % x appended to b (fmt_g, else CPython's own) */
static int put_g(Buf *b, double x, int P)
{
    char tmp[40];
    int n = fmt_g(x, P, tmp);
    if (n >= 0) return buf_put(b, tmp, n);
    char *s = PyOS_double_to_string(x, 'g', P, 0, NULL);
    if (s == NULL) return -1;
    int r = buf_put(b, s, (Py_ssize_t)strlen(s));
    PyMem_Free(s);
    return r;
}

/* One row into b; 1 if written, 0 if it needs the slow path (b unchanged), -1 on error. */
/* room for a float column: fmt_g writes at most 17 characters ("-1.234567891e+100"), asks for 32 */
#define G_MAX 32

static int put_row(Buf *b, const char *codes, Py_ssize_t ncol, PyObject *row)
{
    Py_ssize_t start = b->len;
    for (Py_ssize_t j = 0; j < ncol; j++) {
        PyObject *v = PyTuple_GET_ITEM(row, j);
        if (codes[j] == 's') {
            if (!PyUnicode_CheckExact(v) || !PyUnicode_IS_ASCII(v)) goto slow;
            Py_ssize_t n = PyUnicode_GET_LENGTH(v);
            if (buf_reserve(b, n + 2) < 0) return -1;
            if (j > 0) b->p[b->len++] = ',';
            memcpy(b->p + b->len, PyUnicode_DATA(v), (size_t)n);
            b->len += n;
        } else {
            double x;
            if (PyFloat_CheckExact(v)) {
                x = PyFloat_AS_DOUBLE(v);
            } else if (PyLong_CheckExact(v)) {
                x = PyLong_AsDouble(v);
                if (x == -1.0 && PyErr_Occurred()) {
                    PyErr_Clear();
                    goto slow;
                }
            } else {
                goto slow; /* numpy scalars, bool, None, ...: the reference's own handling */
            }
            int P = codes[j] == 'G' ? 10 : 9;
            if (buf_reserve(b, G_MAX + 2) < 0) return -1;
            int n = fmt_g(x, P, b->p + b->len + (j > 0));
            if (n >= 0) {
                if (j > 0) b->p[b->len] = ',';
                b->len += n + (j > 0);
            } else {
                if (j > 0 && buf_put(b, ",", 1) < 0) return -1;
                if (put_g(b, x, P) < 0) return -1;
            }
        }
    }
    if (buf_put(b, "\n", 1) < 0) return -1;
    return 1;
slow:
    b->len = start;
    return 0;
}

static PyObject *format_rows(PyObject *mod, PyObject *args)
{
    PyObject *codes_obj, *rows, *slow;
    if (!PyArg_ParseTuple(args, "SOO", &codes_obj, &rows, &slow)) return NULL;
    const char *codes = PyBytes_AS_STRING(codes_obj);
    Py_ssize_t ncol = PyBytes_GET_SIZE(codes_obj);
    PyObject *fast = PySequence_Fast(rows, "rows must be a sequence");
    if (fast == NULL) return NULL;
    Py_ssize_t nrows = PySequence_Fast_GET_SIZE(fast);
    Buf b = {NULL, 0, 0};
    for (Py_ssize_t i = 0; i < nrows; i++) {
        PyObject *row = PySequence_Fast_GET_ITEM(fast, i);
        int r = 0;
        if (PyTuple_CheckExact(row)) {
            if (PyTuple_GET_SIZE(row) != ncol) {
                PyErr_Format(PyExc_ValueError, "row has %zd values, expected %zd", PyTuple_GET_SIZE(row), ncol);
                goto fail;
            }
            r = put_row(&b, codes, ncol, row);
            if (r < 0) goto fail;
        }
        if (r == 0) {
            PyObject *out = PyObject_CallOneArg(slow, row);
            if (out == NULL) goto fail;
            if (!PyBytes_Check(out)) {
                Py_DECREF(out);
                PyErr_SetString(PyExc_TypeError, "slow(row) must return bytes");
                goto fail;
            }
            int e = buf_put(&b, PyBytes_AS_STRING(out), PyBytes_GET_SIZE(out));
            Py_DECREF(out);
            if (e < 0) goto fail;
        }
    }
    Py_DECREF(fast);
    PyObject *res = PyBytes_FromStringAndSize(b.p ? b.p : "", b.len);
    PyMem_Free(b.p);
    return res;
fail:
    Py_DECREF(fast);
    PyMem_Free(b.p);
    return NULL;
}

/* (x, precision) of format_g / fast_g: a double and 9 or 10 */
static int parse_g(PyObject *args, double *x, int *P)
{
    if (!PyArg_ParseTuple(args, "di", x, P)) return -1;
    if (*P != 9 && *P != 10) {
        PyErr_SetString(PyExc_ValueError, "precision must be 9 or 10");
        return -1;
    }
    return 0;
}

/* format_g(x, precision): "%.<precision>g" % x as put_g writes it (precision 9 or 10; tests) */
static PyObject *format_g(PyObject *mod, PyObject *args)
{
    double x;
    int P;
    if (parse_g(args, &x, &P) < 0) return NULL;
    Buf b = {NULL, 0, 0};
    if (put_g(&b, x, P) < 0) {
        PyMem_Free(b.p);
        return NULL;
    }
    PyObject *res = PyUnicode_FromStringAndSize(b.p, b.len);
    PyMem_Free(b.p);
    return res;
}

/* fast_g(x, precision): fmt_g's own text, or None where it hands the value to dtoa (tests) */
static PyObject *fast_g(PyObject *mod, PyObject *args)
{
    double x;
    int P;
    if (parse_g(args, &x, &P) < 0) return NULL;
    char tmp[40];
    int n = fmt_g(x, P, tmp);
    if (n < 0) Py_RETURN_NONE;
    return PyUnicode_FromStringAndSize(tmp, n);
}

static PyMethodDef methods[] = {
    {"format_g", format_g, METH_VARARGS, "format_g(x, precision): '%.<precision>g' % x as format_rows writes it."},
    {"fast_g", fast_g, METH_VARARGS, "fast_g(x, precision): the dtoa-free text, or None where dtoa decides."},
    {"format_rows", format_rows, METH_VARARGS,
     "format_rows(codes, rows, slow) -> bytes: the log rows as CSV text, as ''.join(fmt % r for r in rows)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef logrow_module = {
    PyModuleDef_HEAD_INIT, "_logrow", "Compiled formatter of the flight log's rows (reference: FlightLog._format).",
    -1, methods};

PyMODINIT_FUNC PyInit__logrow(void)
{
    return PyModule_Create(&logrow_module);
}
