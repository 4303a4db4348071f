/* Compiled MAVLink 2 frame codec: offboard.native._codec, the fast form of offboard.link.mavlink_codec.
 *
 * The reference is offboard/link/mavlink_codec.py (FrameCodec: one struct call per frame); this module
 * does the same work with the same results, value for value and byte for byte:
 *
 *   Codec(mav, decode=[(msg_id, struct_format, crc_extra), ...], encode=[...])
 *   .decode(data)         -> wire-order values of a datagram of exactly one decodable frame, or None
 *   .decode_frames(data)  -> [(msg_id, sysid, compid, values or None), ...] or None
 *   .encode(msg_id, *values) -> one unsigned MAVLink 2 frame (trailing zeros of the payload cut),
 *                            sequence number from and advanced in mav.seq, ids mav.srcSystem /
 *                            mav.srcComponent (as pymavlink's MAVLink.send)
 *
 * Why: the Python codec costs 4-6 us per frame in (slicing, bytes concatenation, the CRC call, the
 * unpack, the list and tuple) and 8-13 us per setpoint out, measured in the 250 Hz client step
 * (bench/fly_latency.py); here the CRC (CRC-16/MCRF4XX with CRC_EXTRA, as MAVLink's
 * crc_accumulate) runs over the datagram in place and the values are built straight from the bytes.
 * Formats: struct's little-endian codes b B h H i I q Q f d with counts (every message the client
 * and the mock read at 250 Hz); a format with anything else (char arrays 's') is refused by the
 * constructor and the caller keeps the Python codec. Floats go through PyFloat_Pack4 / Unpack4 as
 * struct's do (the same rounding, the same OverflowError for a finite double beyond float range),
 * integers are range-checked as struct does (struct.error).
 *
 *   recv_all(fd, max_count) -> [(data, (host, port)), ...]
 *
 * The datagrams waiting on a non-blocking AF_INET UDP socket, until EAGAIN or max_count: what the
 * link's Python loop of sock.recvfrom(65536) until BlockingIOError reads, without its costs there
 * (measured under load 8: 12 us for the recvfrom that ends the loop, most of it the 64 KiB bytes
 * object allocated per call and the exception, against ~1.5 us for the bare syscall). The
 * address tuple of the previous datagram is reused when the sender is the same (the vehicle).
 * Any error ends the read as the Python loop's `except OSError: break` does.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <stdint.h>
#include <string.h>
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>

#define MAX_FIELDS 64
#define MAX_PAYLOAD 255

typedef struct {
    int present;
    uint8_t crc_extra;
    int size;      /* wire size of the payload, bytes */
    int nvals;     /* number of values (arrays flattened) */
    char codes[MAX_FIELDS];
} Layout;

typedef struct {
    PyObject_HEAD
    PyObject *mav;
    /* message ids are 24 bit; the tables are small: a linear list of (id, layout) */
    int ndec, nenc;
    uint32_t dec_id[16], enc_id[16];
    Layout dec[16], enc[16];
} CodecObject;

static PyObject *StructError = NULL;
static PyObject *s_seq = NULL, *s_src_system = NULL, *s_src_component = NULL;

static uint16_t crc_bytes(uint16_t crc, const uint8_t *p, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        uint8_t tmp = p[i] ^ (uint8_t)(crc & 0xFF);
        tmp ^= (uint8_t)(tmp << 4);
        crc = (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
    }
    return crc;
}

static int code_size(char c)
{
    switch (c) {
    case 'b': case 'B': return 1;
    case 'h': case 'H': return 2;
    case 'i': case 'I': case 'f': return 4;
    case 'q': case 'Q': case 'd': return 8;
    default: return 0;
    }
}

/* Parse a struct format "<Ifff4f" into a layout; -1 (ValueError set) if unsupported. */
static int parse_layout(PyObject *fmt_obj, int crc_extra, Layout *out)
{
    const char *fmt = PyUnicode_Check(fmt_obj) ? PyUnicode_AsUTF8(fmt_obj) : NULL;
    if (fmt == NULL) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_TypeError, "struct format must be a str");
        return -1;
    }
    if (*fmt != '<') {
        PyErr_Format(PyExc_ValueError, "format %s is not little-endian standard size", fmt);
        return -1;
    }
    fmt++;
    int n = 0, size = 0;
    while (*fmt) {
        int count = 0, has = 0;
        while (*fmt >= '0' && *fmt <= '9') {
            count = count * 10 + (*fmt - '0');
            fmt++;
            has = 1;
            if (count > MAX_FIELDS) break;
        }
        if (!has) count = 1;
        int sz = code_size(*fmt);
        if (sz == 0 || n + count > MAX_FIELDS) {
            PyErr_Format(PyExc_ValueError, "format code %c not supported by the compiled codec", *fmt ? *fmt : '?');
            return -1;
        }
        for (int k = 0; k < count; k++) out->codes[n++] = *fmt;
        size += sz * count;
        fmt++;
    }
    if (size > MAX_PAYLOAD) {
        PyErr_SetString(PyExc_ValueError, "payload longer than 255 bytes");
        return -1;
    }
    out->present = 1;
    out->crc_extra = (uint8_t)crc_extra;
    out->size = size;
    out->nvals = n;
    return 0;
}

static int fill_table(PyObject *seq, uint32_t *ids, Layout *lay, int *count)
{
    *count = 0;
    if (seq == NULL || seq == Py_None) return 0;
    PyObject *fast = PySequence_Fast(seq, "decode / encode must be a sequence of (id, format, crc_extra)");
    if (fast == NULL) return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    if (n > 16) {
        Py_DECREF(fast);
        PyErr_SetString(PyExc_ValueError, "at most 16 messages each way");
        return -1;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *item = PySequence_Fast_GET_ITEM(fast, i);
        unsigned long mid;
        PyObject *fmt;
        int extra;
        if (!PyArg_ParseTuple(item, "kUi", &mid, &fmt, &extra)) {
            Py_DECREF(fast);
            return -1;
        }
        memset(&lay[i], 0, sizeof(Layout));
        if (parse_layout(fmt, extra, &lay[i]) < 0) {
            Py_DECREF(fast);
            return -1;
        }
        ids[i] = (uint32_t)mid;
        (*count)++;
    }
    Py_DECREF(fast);
    return 0;
}

static const Layout *find(const uint32_t *ids, const Layout *lay, int n, uint32_t mid)
{
    for (int i = 0; i < n; i++)
        if (ids[i] == mid) return &lay[i];
    return NULL;
}

/* The values of a payload (plen bytes at p, zero-extended / cut to the layout's size). */
static PyObject *unpack(const Layout *L, const uint8_t *p, int plen)
{
    uint8_t buf[MAX_PAYLOAD + 1];
    int size = L->size;
    if (plen >= size) {
        memcpy(buf, p, size);
    } else {
        memcpy(buf, p, plen);
        memset(buf + plen, 0, size - plen);
    }
    PyObject *t = PyTuple_New(L->nvals);
    if (t == NULL) return NULL;
    const uint8_t *q = buf;
    for (int k = 0; k < L->nvals; k++) {
        PyObject *v;
        switch (L->codes[k]) {
        case 'f': {
            double d = PyFloat_Unpack4((const char *)q, 1);
            v = PyFloat_FromDouble(d);
            q += 4;
            break;
        }
        case 'd': {
            double d = PyFloat_Unpack8((const char *)q, 1);
            v = PyFloat_FromDouble(d);
            q += 8;
            break;
        }
        case 'B': v = PyLong_FromLong(q[0]); q += 1; break;
        case 'b': v = PyLong_FromLong((int8_t)q[0]); q += 1; break;
        case 'H': v = PyLong_FromLong((long)(q[0] | q[1] << 8)); q += 2; break;
        case 'h': v = PyLong_FromLong((int16_t)(q[0] | q[1] << 8)); q += 2; break;
        case 'I': {
            uint32_t u = (uint32_t)q[0] | (uint32_t)q[1] << 8 | (uint32_t)q[2] << 16 | (uint32_t)q[3] << 24;
            v = PyLong_FromUnsignedLong(u);
            q += 4;
            break;
        }
        case 'i': {
            uint32_t u = (uint32_t)q[0] | (uint32_t)q[1] << 8 | (uint32_t)q[2] << 16 | (uint32_t)q[3] << 24;
            v = PyLong_FromLong((int32_t)u);
            q += 4;
            break;
        }
        case 'Q': case 'q': {
            uint64_t u = 0;
            for (int b = 7; b >= 0; b--) u = u << 8 | q[b];
            v = L->codes[k] == 'Q' ? PyLong_FromUnsignedLongLong(u) : PyLong_FromLongLong((int64_t)u);
            q += 8;
            break;
        }
        default:
            v = NULL;
            PyErr_SetString(PyExc_SystemError, "bad layout");
        }
        if (v == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, k, v);
    }
    return t;
}

/* CRC of the frame at d[start..end) (end = index of the two CRC bytes) against its CRC_EXTRA. */
static int crc_ok(const uint8_t *d, Py_ssize_t start, Py_ssize_t pend, uint8_t extra)
{
    uint16_t crc = crc_bytes(0xFFFF, d + start + 1, pend - start - 1);
    crc = crc_bytes(crc, &extra, 1);
    return crc == (uint16_t)(d[pend] | d[pend + 1] << 8);
}

static PyObject *Codec_decode(CodecObject *self, PyObject *arg)
{
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    const uint8_t *d = (const uint8_t *)view.buf;
    Py_ssize_t n = view.len;
    PyObject *res = NULL;
    if (n < 12 || d[0] != 0xFD || (d[2] & 1) || n != 12 + d[1]) goto none;
    uint32_t mid = (uint32_t)d[7] | (uint32_t)d[8] << 8 | (uint32_t)d[9] << 16;
    const Layout *L = find(self->dec_id, self->dec, self->ndec, mid);
    if (L == NULL) goto none;
    int plen = d[1];
    if (!crc_ok(d, 0, 10 + plen, L->crc_extra)) goto none;
    res = unpack(L, d + 10, plen);
    PyBuffer_Release(&view);
    return res;
none:
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
}

static PyObject *Codec_decode_frames(CodecObject *self, PyObject *arg)
{
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    const uint8_t *d = (const uint8_t *)view.buf;
    Py_ssize_t n = view.len, i = 0;
    PyObject *out = PyList_New(0);
    if (out == NULL) goto fail;
    while (i < n) {
        if (n - i < 12 || d[i] != 0xFD || (d[i + 2] & 1)) goto none;
        int plen = d[i + 1];
        Py_ssize_t end = i + 12 + plen;
        if (end > n) goto none;
        uint32_t mid = (uint32_t)d[i + 7] | (uint32_t)d[i + 8] << 8 | (uint32_t)d[i + 9] << 16;
        const Layout *L = find(self->dec_id, self->dec, self->ndec, mid);
        PyObject *vals;
        if (L == NULL) {
            vals = Py_None;
            Py_INCREF(vals);
        } else {
            if (!crc_ok(d, i, end - 2, L->crc_extra)) goto none;
            vals = unpack(L, d + i + 10, plen);
            if (vals == NULL) goto fail;
        }
        PyObject *item = Py_BuildValue("(kiiN)", (unsigned long)mid, (int)d[i + 5], (int)d[i + 6], vals);
        if (item == NULL) goto fail;
        if (PyList_Append(out, item) < 0) {
            Py_DECREF(item);
            goto fail;
        }
        Py_DECREF(item);
        i = end;
    }
    PyBuffer_Release(&view);
    return out;
none:
    Py_XDECREF(out);
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
fail:
    Py_XDECREF(out);
    PyBuffer_Release(&view);
    return NULL;
}

/* struct's integer range check: struct.error "argument out of range" (or not an integer). */
static int pack_int(PyObject *v, char code, uint8_t *q)
{
    if (!PyLong_Check(v)) {
        PyObject *idx = PyNumber_Index(v);
        if (idx == NULL) {
            PyErr_Clear();
            PyErr_SetString(StructError, "required argument is not an integer");
            return -1;
        }
        int r = pack_int(idx, code, q);
        Py_DECREF(idx);
        return r;
    }
    int overflow = 0;
    long long x = PyLong_AsLongLongAndOverflow(v, &overflow);
    if (x == -1 && PyErr_Occurred()) return -1;
    uint64_t u;
    int sz = code_size(code);
    if (code == 'Q') {
        if (overflow < 0 || (overflow == 0 && x < 0)) goto range;
        if (overflow > 0) {
            unsigned long long ux = PyLong_AsUnsignedLongLong(v);
            if (ux == (unsigned long long)-1 && PyErr_Occurred()) {
                PyErr_Clear();
                goto range;
            }
            u = ux;
        } else {
            u = (uint64_t)x;
        }
    } else {
        if (overflow) goto range;
        long long lo, hi;
        switch (code) {
        case 'B': lo = 0; hi = 0xFF; break;
        case 'b': lo = -128; hi = 127; break;
        case 'H': lo = 0; hi = 0xFFFF; break;
        case 'h': lo = -32768; hi = 32767; break;
        case 'I': lo = 0; hi = 0xFFFFFFFFLL; break;
        case 'i': lo = -2147483648LL; hi = 2147483647LL; break;
        default: lo = INT64_MIN; hi = INT64_MAX; break; /* 'q' */
        }
        if (x < lo || x > hi) goto range;
        u = (uint64_t)x;
    }
    for (int b = 0; b < sz; b++) q[b] = (uint8_t)(u >> (8 * b));
    return 0;
range:
    PyErr_Format(StructError, "argument out of range for format code %c", code);
    return -1;
}

static long get_small_int(PyObject *obj, PyObject *name)
{
    PyObject *v = PyObject_GetAttr(obj, name);
    if (v == NULL) return -1;
    long x = PyLong_AsLong(v);
    Py_DECREF(v);
    return x;
}

static PyObject *Codec_encode(CodecObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 1) {
        PyErr_SetString(PyExc_TypeError, "encode(msg_id, *values)");
        return NULL;
    }
    unsigned long mid = PyLong_AsUnsignedLong(args[0]);
    if (mid == (unsigned long)-1 && PyErr_Occurred()) return NULL;
    const Layout *L = find(self->enc_id, self->enc, self->nenc, (uint32_t)mid);
    if (L == NULL) {
        PyErr_Format(PyExc_KeyError, "%lu", mid);
        return NULL;
    }
    if (nargs - 1 != L->nvals) {
        PyErr_Format(StructError, "pack expected %d items for packing (got %zd)", L->nvals, nargs - 1);
        return NULL;
    }
    uint8_t frame[12 + MAX_PAYLOAD];
    uint8_t *q = frame + 10;
    for (int k = 0; k < L->nvals; k++) {
        PyObject *v = args[k + 1];
        char c = L->codes[k];
        if (c == 'f' || c == 'd') {
            double x = PyFloat_AsDouble(v);
            if (x == -1.0 && PyErr_Occurred()) {
                if (PyErr_ExceptionMatches(PyExc_TypeError)) {
                    PyErr_Clear();
                    PyErr_SetString(StructError, "required argument is not a float");
                }
                return NULL;
            }
            if (c == 'f') {
                if (PyFloat_Pack4(x, (char *)q, 1) < 0) return NULL;
                q += 4;
            } else {
                if (PyFloat_Pack8(x, (char *)q, 1) < 0) return NULL;
                q += 8;
            }
        } else {
            if (pack_int(v, c, q) < 0) return NULL;
            q += code_size(c);
        }
    }
    int plen = L->size;
    while (plen > 1 && frame[10 + plen - 1] == 0) plen--;  /* MAVLink 2 truncation, at least 1 byte */
    long seq = get_small_int(self->mav, s_seq);
    if (seq == -1 && PyErr_Occurred()) return NULL;
    long sysid = get_small_int(self->mav, s_src_system);
    if (sysid == -1 && PyErr_Occurred()) return NULL;
    long compid = get_small_int(self->mav, s_src_component);
    if (compid == -1 && PyErr_Occurred()) return NULL;
    if (seq < 0 || seq > 255 || sysid < 0 || sysid > 255 || compid < 0 || compid > 255) {
        PyErr_SetString(StructError, "ubyte format requires 0 <= number <= 255");
        return NULL;
    }
    PyObject *nseq = PyLong_FromLong((seq + 1) & 0xFF);
    if (nseq == NULL) return NULL;
    int r = PyObject_SetAttr(self->mav, s_seq, nseq);
    Py_DECREF(nseq);
    if (r < 0) return NULL;
    frame[0] = 0xFD;
    frame[1] = (uint8_t)plen;
    frame[2] = 0;
    frame[3] = 0;
    frame[4] = (uint8_t)seq;
    frame[5] = (uint8_t)sysid;
    frame[6] = (uint8_t)compid;
    frame[7] = (uint8_t)(mid & 0xFF);
    frame[8] = (uint8_t)((mid >> 8) & 0xFF);
    frame[9] = (uint8_t)((mid >> 16) & 0xFF);
    uint16_t crc = crc_bytes(0xFFFF, frame + 1, 9 + plen);
    crc = crc_bytes(crc, &L->crc_extra, 1);
    frame[10 + plen] = (uint8_t)(crc & 0xFF);
    frame[11 + plen] = (uint8_t)(crc >> 8);
    return PyBytes_FromStringAndSize((const char *)frame, 12 + plen);
}

static unsigned char rx_buf[65536];
static struct sockaddr_in last_sa;
static PyObject *last_addr = NULL;

static PyObject *codec_recv_all(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "recv_all(fd, max_count)");
        return NULL;
    }
    int fd = (int)PyLong_AsLong(args[0]);
    if (fd == -1 && PyErr_Occurred()) return NULL;
    Py_ssize_t maxn = PyLong_AsSsize_t(args[1]);
    if (maxn == -1 && PyErr_Occurred()) return NULL;
    PyObject *out = PyList_New(0);
    if (out == NULL) return NULL;
    while (PyList_GET_SIZE(out) < maxn) {
        struct sockaddr_storage ss;
        socklen_t slen = sizeof(ss);
        ssize_t n = recvfrom(fd, rx_buf, sizeof(rx_buf), MSG_DONTWAIT, (struct sockaddr *)&ss, &slen);
        if (n < 0) {
            if (errno == EINTR && PyErr_CheckSignals() < 0) {
                Py_DECREF(out);
                return NULL;
            }
            break; /* EAGAIN, EINTR, ECONNREFUSED, ...: nothing (more) to read now */
        }
        PyObject *addr;
        if (ss.ss_family == AF_INET) {
            struct sockaddr_in *sa = (struct sockaddr_in *)&ss;
            if (last_addr != NULL && sa->sin_port == last_sa.sin_port && sa->sin_addr.s_addr == last_sa.sin_addr.s_addr) {
                addr = last_addr;
                Py_INCREF(addr);
            } else {
                char host[INET_ADDRSTRLEN];
                if (inet_ntop(AF_INET, &sa->sin_addr, host, sizeof(host)) == NULL) host[0] = 0;
                addr = Py_BuildValue("(si)", host, (int)ntohs(sa->sin_port));
                if (addr == NULL) {
                    Py_DECREF(out);
                    return NULL;
                }
                Py_XSETREF(last_addr, addr);
                Py_INCREF(addr);
                last_sa = *sa;
            }
        } else {
            addr = Py_None;
            Py_INCREF(addr);
        }
        PyObject *data = PyBytes_FromStringAndSize((const char *)rx_buf, n);
        if (data == NULL) {
            Py_DECREF(addr);
            Py_DECREF(out);
            return NULL;
        }
        PyObject *item = PyTuple_Pack(2, data, addr);
        Py_DECREF(data);
        Py_DECREF(addr);
        if (item == NULL || PyList_Append(out, item) < 0) {
            Py_XDECREF(item);
            Py_DECREF(out);
            return NULL;
        }
        Py_DECREF(item);
    }
    return out;
}

static PyObject *codec_crc16(PyObject *mod, PyObject *arg)
{
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    uint16_t crc = crc_bytes(0xFFFF, (const uint8_t *)view.buf, view.len);
    PyBuffer_Release(&view);
    return PyLong_FromLong(crc);
}

static int Codec_init(CodecObject *self, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"mav", "decode", "encode", NULL};
    PyObject *mav, *dec = NULL, *enc = NULL;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O|OO", kwlist, &mav, &dec, &enc)) return -1;
    if (fill_table(dec, self->dec_id, self->dec, &self->ndec) < 0) return -1;
    if (fill_table(enc, self->enc_id, self->enc, &self->nenc) < 0) return -1;
    Py_INCREF(mav);
    Py_XSETREF(self->mav, mav);
    return 0;
}

static void Codec_dealloc(CodecObject *self)
{
    Py_XDECREF(self->mav);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyMethodDef Codec_methods[] = {
    {"decode", (PyCFunction)Codec_decode, METH_O,
     "Wire-order values of a datagram of exactly one unsigned MAVLink 2 frame of a decodable message, or None."},
    {"decode_frames", (PyCFunction)Codec_decode_frames, METH_O,
     "[(msg_id, sysid, compid, values or None)] of a datagram of unsigned MAVLink 2 frames that tile it, or None."},
    {"encode", (PyCFunction)(void (*)(void))Codec_encode, METH_FASTCALL,
     "encode(msg_id, *values): one unsigned MAVLink 2 frame (wire-order values), mav.seq advanced."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject CodecType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "offboard.native._codec.Codec",
    .tp_basicsize = sizeof(CodecObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Compiled MAVLink 2 codec of a fixed set of messages (see offboard.link.mavlink_codec.FrameCodec).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Codec_init,
    .tp_dealloc = (destructor)Codec_dealloc,
    .tp_methods = Codec_methods,
};

static PyMethodDef module_methods[] = {
    {"crc16", codec_crc16, METH_O, "CRC-16/MCRF4XX (MAVLink's X.25) of a bytes-like object."},
    {"recv_all", (PyCFunction)(void (*)(void))codec_recv_all, METH_FASTCALL,
     "recv_all(fd, max_count): [(data, (host, port))] of the datagrams waiting on a non-blocking UDP socket."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef codec_module = {
    PyModuleDef_HEAD_INIT, "_codec",
    "Compiled MAVLink 2 frame codec (reference: offboard.link.mavlink_codec.FrameCodec).", -1, module_methods};

PyMODINIT_FUNC PyInit__codec(void)
{
    if (PyType_Ready(&CodecType) < 0) return NULL;
    PyObject *st = PyImport_ImportModule("struct");
    if (st == NULL) return NULL;
    StructError = PyObject_GetAttrString(st, "error");
    Py_DECREF(st);
    if (StructError == NULL) return NULL;
    s_seq = PyUnicode_InternFromString("seq");
    s_src_system = PyUnicode_InternFromString("srcSystem");
    s_src_component = PyUnicode_InternFromString("srcComponent");
    if (!s_seq || !s_src_system || !s_src_component) return NULL;
    PyObject *m = PyModule_Create(&codec_module);
    if (m == NULL) return NULL;
    Py_INCREF(&CodecType);
    if (PyModule_AddObject(m, "Codec", (PyObject *)&CodecType) < 0) {
        Py_DECREF(&CodecType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
