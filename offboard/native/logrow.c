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

typedef struct {
    char *p;
    Py_ssize_t len, cap;
} Buf;

static int buf_put(Buf *b, const char *s, Py_ssize_t n)
{
    if (b->len + n > b->cap) {
        Py_ssize_t cap = b->cap ? b->cap : 4096;
        while (cap < b->len + n) cap *= 2;
        char *q = PyMem_Realloc(b->p, cap);
        if (q == NULL) {
            PyErr_NoMemory();
            return -1;
        }
        b->p = q;
        b->cap = cap;
    }
    memcpy(b->p + b->len, s, n);
    b->len += n;
    return 0;
}

/* One row into b; 1 if written, 0 if it needs the slow path (b unchanged), -1 on error. */
static int put_row(Buf *b, const char *codes, Py_ssize_t ncol, PyObject *row)
{
    Py_ssize_t start = b->len;
    for (Py_ssize_t j = 0; j < ncol; j++) {
        PyObject *v = PyTuple_GET_ITEM(row, j);
        if (j > 0 && buf_put(b, ",", 1) < 0) return -1;
        if (codes[j] == 's') {
            if (!PyUnicode_CheckExact(v) || !PyUnicode_IS_ASCII(v)) goto slow;
            if (buf_put(b, (const char *)PyUnicode_DATA(v), PyUnicode_GET_LENGTH(v)) < 0) return -1;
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
            char *s = PyOS_double_to_string(x, 'g', codes[j] == 'G' ? 10 : 9, 0, NULL);
            if (s == NULL) return -1;
            int r = buf_put(b, s, (Py_ssize_t)strlen(s));
            PyMem_Free(s);
            if (r < 0) return -1;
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

static PyMethodDef methods[] = {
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
