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
#include <structmember.h>
#include "slots.h"
#include <errno.h>
#include <stdint.h>
#include <string.h>
#include <math.h>
#include <time.h>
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

/* the frame around a packed payload (frame + 10): MAVLink 2 truncation, the link's sequence number
 * (mav.seq, advanced), its system and component, the id, the CRC; a new bytes object */
static PyObject *finish_frame(CodecObject *self, const Layout *L, uint32_t mid, uint8_t *frame)
{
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
    return finish_frame(self, L, (uint32_t)mid, frame);
}


/* Codec.rate_setpoint(stamp_ms, w_v, thrust, target_system, target_component): w_v body rates rad/s
 * FRD, thrust normalized 0..1, stamp_ms the answered state's time_boot_ms. The SET_ATTITUDE_TARGET
 * frame of PymavlinkLink.send_rate_setpoint (body rates, ATTITUDE_IGNORE), its conversions included:
 * float() of each value, non-finite rates sent as zero rates, thrust clamped to 0..1 (non-finite: 0),
 * int(stamp_ms) & 0xFFFFFFFF; then encode() (MAVLINK_MSG_ID_SET_ATTITUDE_TARGET must be in the table). */
static PyObject *Codec_rate_setpoint(CodecObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "rate_setpoint(stamp_ms, w_v, thrust, target_system, target_component)");
        return NULL;
    }
    double w[3], th;
    for (int i = 0; i < 3; i++) {
        PyObject *x = PySequence_GetItem(args[1], i);
        PyObject *f = x ? PyNumber_Float(x) : NULL;
        Py_XDECREF(x);
        if (f == NULL) return NULL;
        w[i] = PyFloat_AS_DOUBLE(f);
        Py_DECREF(f);
    }
    PyObject *f = PyNumber_Float(args[2]);
    if (f == NULL) return NULL;
    th = PyFloat_AS_DOUBLE(f);
    Py_DECREF(f);
    if ((w[0] - w[0]) + (w[1] - w[1]) + (w[2] - w[2]) != 0.0) w[0] = w[1] = w[2] = 0.0;
    th = th - th != 0.0 ? 0.0 : (th < 0.0 ? 0.0 : (th > 1.0 ? 1.0 : th));
    PyObject *st = PyNumber_Long(args[0]);
    if (st == NULL) return NULL;
    unsigned long stamp = PyLong_AsUnsignedLongMask(st) & 0xFFFFFFFFUL;
    Py_DECREF(st);
    if (PyErr_Occurred()) return NULL;
    /* the payload packed here (the table's layout of SET_ATTITUDE_TARGET: time_boot_ms, q[4], the
     * three rates, thrust, target system and component, type_mask), as encode() packs it */
    const Layout *L = find(self->enc_id, self->enc, self->nenc, 82u);
    static const char sat[] = "IffffffffBBB";
    if (L != NULL && L->nvals == 12 && memcmp(L->codes, sat, 12) == 0) {
        long ts = PyLong_AsLong(args[3]), tc = ts == -1 && PyErr_Occurred() ? -1 : PyLong_AsLong(args[4]);
        if ((ts == -1 || tc == -1) && PyErr_Occurred()) {
            PyErr_Clear();
        } else if (ts >= 0 && ts <= 255 && tc >= 0 && tc <= 255) {
            uint8_t frame[12 + MAX_PAYLOAD];
            uint8_t *q = frame + 10;
            memset(q, 0, MAX_PAYLOAD);
            for (int b = 0; b < 4; b++) q[b] = (uint8_t)(stamp >> (8 * b));
            const double f[8] = {1.0, 0.0, 0.0, 0.0, w[0], w[1], w[2], th};
            for (int k = 0; k < 8; k++)
                if (PyFloat_Pack4(f[k], (char *)q + 4 + 4 * k, 1) < 0) return NULL;
            q[36] = (uint8_t)ts;
            q[37] = (uint8_t)tc;
            q[38] = 128; /* ATTITUDE_IGNORE */
            return finish_frame(self, L, 82u, frame);
        }
    }
    PyObject *v[13] = {NULL};
    PyObject *res = NULL;
    v[0] = PyLong_FromLong(82); /* MAVLINK_MSG_ID_SET_ATTITUDE_TARGET */
    v[1] = PyLong_FromUnsignedLong(stamp);
    v[2] = PyFloat_FromDouble(1.0);
    v[3] = PyFloat_FromDouble(0.0);
    v[4] = PyFloat_FromDouble(0.0);
    v[5] = PyFloat_FromDouble(0.0);
    v[6] = PyFloat_FromDouble(w[0]);
    v[7] = PyFloat_FromDouble(w[1]);
    v[8] = PyFloat_FromDouble(w[2]);
    v[9] = PyFloat_FromDouble(th);
    v[10] = args[3];
    Py_INCREF(v[10]);
    v[11] = args[4];
    Py_INCREF(v[11]);
    v[12] = PyLong_FromLong(128); /* ATTITUDE_IGNORE */
    for (int i = 0; i < 13; i++)
        if (v[i] == NULL) goto done;
    res = Codec_encode(self, v, 13);
done:
    for (int i = 0; i < 13; i++) Py_XDECREF(v[i]);
    return res;
}

static unsigned char rx_buf[65536];
static struct sockaddr_in last_sa;
static PyObject *last_addr = NULL;

/* The (host, port) of a sender, a new reference: the previous sender's tuple when it is the same
 * (the vehicle), None for a non-IPv4 sender; NULL with an exception. */
static PyObject *addr_of(const struct sockaddr_storage *ss)
{
    PyObject *a;
    if (ss->ss_family == AF_INET) {
        const struct sockaddr_in *sa = (const struct sockaddr_in *)ss;
        if (last_addr != NULL && sa->sin_port == last_sa.sin_port && sa->sin_addr.s_addr == last_sa.sin_addr.s_addr) {
            a = last_addr;
        } else {
            char host[INET_ADDRSTRLEN];
            if (inet_ntop(AF_INET, &sa->sin_addr, host, sizeof(host)) == NULL) host[0] = 0;
            a = Py_BuildValue("(si)", host, (int)ntohs(sa->sin_port));
            if (a == NULL) return NULL;
            Py_XSETREF(last_addr, a);
            last_sa = *sa;
        }
    } else {
        a = Py_None;
    }
    Py_INCREF(a);
    return a;
}

/* One datagram from a non-blocking socket into rx_buf: its length, with *addr its sender
 * (addr_of); 0 and *addr NULL when nothing (more) is waiting (EAGAIN, ECONNREFUSED, ...: the
 * Python loop's `except OSError: break`); -1 with an exception (a signal handler's, or memory). */
static Py_ssize_t recv_one(int fd, PyObject **addr)
{
    struct sockaddr_storage ss;
    socklen_t slen = sizeof(ss);
    *addr = NULL;
    ssize_t n = recvfrom(fd, rx_buf, sizeof(rx_buf), MSG_DONTWAIT, (struct sockaddr *)&ss, &slen);
    if (n < 0) {
        if (errno == EINTR && PyErr_CheckSignals() < 0) return -1;
        return 0;
    }
    *addr = addr_of(&ss);
    return *addr == NULL ? -1 : n; /* a zero-length datagram: 0 with *addr set */
}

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
        PyObject *addr;
        Py_ssize_t n = recv_one(fd, &addr);
        if (n < 0) {
            Py_DECREF(out);
            return NULL;
        }
        if (addr == NULL) break; /* nothing (more) to read now */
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

/* ------------------------------------------------------------------------------------------------
 * Reader: the pymavlink link's whole UDP read path for the state messages, compiled.
 *
 *   Reader(link, codec)          link: the PymavlinkLink; codec: its FastCodec's compiled Codec
 *   .frames(data, t_rx) -> bool  a stream's bytes (serial, TCP) cut into frames, each handled as a
 *                                one-frame datagram (PymavlinkLink._read_frames_stream)
 *   .read(fd, t_rx) -> bool      every datagram waiting on the socket, handled as
 *                                PymavlinkLink._read_datagrams does; False (nothing read) when
 *                                that path does not apply (no AF_INET socket, codec off, signing
 *                                on): then the Python reads
 *
 * Units are the link's (offboard/flight/transport/base.py): positions m and velocities m/s NED,
 * quaternion (w, x, y, z) body FRD -> world NED, body rates rad/s FRD, vehicle time s (time_boot_ms
 * * 1e-3; ACTUATOR_OUTPUT_STATUS time_usec * 1e-6), t_rx perf_counter s, motor outputs 0..1 (PWM
 * microseconds scaled as base.motor_fractions does).
 *
 * The reference is offboard/flight/transport/pymavlink_link.py: _read_datagrams, _read_frames, the
 * three _fast_* handlers, and Transport._state_attitude / _state_position / PymavlinkLink._publish
 * (offboard/flight/transport/base.py). This code does the same steps in the same order on the
 * same state, which stays where the Python keeps it: the link's own attributes (_pv, _pending_att,
 * _att_t, _att_rx, _att_tol, _pv_prev_t, _last_t, _seq, _fresh, _state, _peer, _peer_rx), its
 * LinkStats counters and VehicleStatus motors. So the Python path (a signed or MAVLink 1 frame,
 * ODOMETRY, every message pymavlink parses) and this one can follow each other datagram by
 * datagram. Any datagram the Python would give to pymavlink (link._parse) is given to it here, at
 * the same point in the order. Floats are the wire's float32 widened to double, and every sum and
 * comparison is the Python's, operand for operand (-ffp-contract=off): the samples are bit for bit
 * the reference's (tests/test_native_reader.py).
 *
 * The datagrams are read as the Python reads them: in batches of up to 64 (one recvmmsg each), each
 * batch handled before the next is read, the read over after a batch that is not full.
 * ------------------------------------------------------------------------------------------------ */

static PyTypeObject CodecType;

/* a Reader's receive buffers: one recvmmsg fills up to RX_BATCH datagrams (the Python's batch,
 * pymavlink_link._RX_BATCH); 64 KiB each, the largest UDP datagram. Each Reader has its own (a
 * handler that lets another thread read another link cannot overwrite them), allocated zeroed on
 * the first read: pages never written are not resident. */
#define RX_BATCH 64
typedef struct {
    uint8_t buf[RX_BATCH][65536];
    struct iovec iov[RX_BATCH];
    struct mmsghdr hdr[RX_BATCH];
    struct sockaddr_storage name[RX_BATCH];
    int used; /* headers the last recvmmsg filled */
} MMBufs;

typedef struct {
    PyObject_HEAD
    PyObject *link;     /* the PymavlinkLink */
    PyObject *dict;     /* its __dict__ (the assembly's state) */
    PyObject *codec;    /* CodecObject */
    PyObject *sample_type, *motor_fractions;
    int udpin;
    double peer_hold, pwm_min, pwm_span;
    const Layout *L_aq, *L_lpos, *L_aos;
    /* counters not yet added to link.stats (flushed before any call into Python and at the end) */
    long d_rx_messages, d_rx_bytes, d_rx_bad, d_rx_skipped, d_rx_foreign, d_states, d_overwritten;
    int fam_fd, fam_ok; /* the socket whose family was looked at, and whether it is AF_INET */
    MMBufs *mm;         /* NULL until the first read */
    /* the sample type's 9 slots (stamp_ms, t, p, v, q, w, t_rx, seq, source): a sample is made
     * by filling them, as its dataclass __init__ does, without the Python call; -1: call it */
    Py_ssize_t slot_off[9];
    int fast_new;
} ReaderObject;

static PyObject *k_att_rx, *k_att_t, *k_pending_att, *k_pv, *k_pv_prev_t, *k_att_tol, *k_last_t, *k_seq,
    *k_fresh, *k_state, *k_peer, *k_peer_rx, *k_target_system, *k_stats, *k_status, *k_handlers, *k_parse,
    *k_rx_messages, *k_rx_bytes, *k_rx_bad, *k_rx_skipped, *k_rx_foreign, *k_states, *k_overwritten,
    *k_motors, *k_motors_time, *k_motors_vehicle_t, *k_motors_source, *s_AQ, *s_AOS, *k_sock, *k_codec_attr,
    *k_available, *k_mav, *k_signing, *k_secret_key, *k_fast_in, *k_sbuf;

#define ID_AQ 31u
#define ID_LPOS 32u
#define ID_AOS 375u

/* link.__dict__[key] (borrowed), or NULL with an AttributeError */
static PyObject *dget(ReaderObject *r, PyObject *key)
{
    PyObject *v = PyDict_GetItemWithError(r->dict, key);
    if (v == NULL && !PyErr_Occurred()) PyErr_SetObject(PyExc_AttributeError, key);
    return v;
}

static int dset(ReaderObject *r, PyObject *key, PyObject *v) { return PyDict_SetItem(r->dict, key, v); }

static int dset_double(ReaderObject *r, PyObject *key, double x)
{
    PyObject *v = PyFloat_FromDouble(x);
    if (v == NULL) return -1;
    int rc = PyDict_SetItem(r->dict, key, v);
    Py_DECREF(v);
    return rc;
}

static int add_stat(PyObject *stats, PyObject *name, long d, AttrCache *c)
{
    if (d == 0) return 0;
    PyObject *old = fast_attr(stats, name, c);
    if (old == NULL) return -1;
    PyObject *dv = PyLong_FromLong(d);
    if (dv == NULL) {
        Py_DECREF(old);
        return -1;
    }
    PyObject *nv = PyNumber_Add(old, dv);
    Py_DECREF(old);
    Py_DECREF(dv);
    if (nv == NULL) return -1;
    int rc = fast_setattr(stats, name, nv, c);
    Py_DECREF(nv);
    return rc;
}

static int flush_stats(ReaderObject *r)
{
    if (!(r->d_rx_messages | r->d_rx_bytes | r->d_rx_bad | r->d_rx_skipped | r->d_rx_foreign | r->d_states |
          r->d_overwritten))
        return 0;
    static AttrCache c[7];
    PyObject *stats = PyObject_GetAttr(r->link, k_stats);
    if (stats == NULL) return -1;
    int rc = add_stat(stats, k_rx_messages, r->d_rx_messages, &c[0]) |
             add_stat(stats, k_rx_bytes, r->d_rx_bytes, &c[1]) | add_stat(stats, k_rx_bad, r->d_rx_bad, &c[2]) |
             add_stat(stats, k_rx_skipped, r->d_rx_skipped, &c[3]) |
             add_stat(stats, k_rx_foreign, r->d_rx_foreign, &c[4]) | add_stat(stats, k_states, r->d_states, &c[5]) |
             add_stat(stats, k_overwritten, r->d_overwritten, &c[6]);
    Py_DECREF(stats);
    r->d_rx_messages = r->d_rx_bytes = r->d_rx_bad = r->d_rx_skipped = r->d_rx_foreign = r->d_states =
        r->d_overwritten = 0;
    return rc ? -1 : 0;
}

/* PymavlinkLink._publish(t, stamp_ms, p, v, q, w, t_rx, source); t given as object and double */
static int publish(ReaderObject *r, PyObject *t_obj, double t, PyObject *stamp_ms, PyObject *p, PyObject *v,
                   PyObject *q, PyObject *w, PyObject *t_rx, PyObject *source)
{
    double total = t;
    PyObject *vecs[4] = {p, v, q, w};
    Py_ssize_t lens[4] = {3, 3, 4, 3};
    for (int k = 0; k < 4; k++) {
        for (Py_ssize_t i = 0; i < lens[k]; i++) {
            PyObject *x = PySequence_GetItem(vecs[k], i);
            if (x == NULL) return -1;
            double d = PyFloat_AsDouble(x);
            Py_DECREF(x);
            if (d == -1.0 && PyErr_Occurred()) return -1;
            total = total + d;
        }
    }
    if (total - total != 0.0) {
        r->d_rx_bad++;
        return 0;
    }
    PyObject *lt = dget(r, k_last_t);
    if (lt == NULL) return -1;
    double last_t = PyFloat_AsDouble(lt);
    if (last_t == -1.0 && PyErr_Occurred()) return -1;
    if (t <= last_t) return 0;
    if (dset(r, k_last_t, t_obj) < 0) return -1;
    PyObject *seq = dget(r, k_seq);
    if (seq == NULL) return -1;
    PyObject *one = PyLong_FromLong(1);
    PyObject *nseq = one ? PyNumber_Add(seq, one) : NULL;
    Py_XDECREF(one);
    if (nseq == NULL) return -1;
    if (dset(r, k_seq, nseq) < 0) {
        Py_DECREF(nseq);
        return -1;
    }
    PyObject *args[9] = {stamp_ms, t_obj, p, v, q, w, t_rx, nseq, source};
    PyObject *s;
    if (r->fast_new) {
        PyTypeObject *tp = (PyTypeObject *)r->sample_type;
        s = tp->tp_alloc(tp, 0);
        if (s != NULL)
            for (int i = 0; i < 9; i++) {
                Py_INCREF(args[i]);
                *(PyObject **)((char *)s + r->slot_off[i]) = args[i];
            }
    } else {
        s = PyObject_Vectorcall(r->sample_type, args, 9, NULL);
    }
    Py_DECREF(nseq);
    if (s == NULL) return -1;
    PyObject *fresh = dget(r, k_fresh);
    if (fresh == NULL) {
        Py_DECREF(s);
        return -1;
    }
    if (fresh != Py_None) r->d_overwritten++;
    int rc = dset(r, k_fresh, s) | dset(r, k_state, s);
    Py_DECREF(s);
    r->d_states++;
    return rc ? -1 : 0;
}

static int obj_double(PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

/* Transport._state_attitude(t, stamp_ms, q, w, t_rx) */
static int state_attitude(ReaderObject *r, double t, PyObject *stamp_ms, PyObject *q, PyObject *w, PyObject *t_rx)
{
    int rc = -1;
    PyObject *t_obj = PyFloat_FromDouble(t);
    if (t_obj == NULL) return -1;
    if (dset(r, k_att_rx, t_rx) < 0) goto done;
    PyObject *t_prev_o = dget(r, k_att_t);
    if (t_prev_o == NULL) goto done;
    Py_INCREF(t_prev_o);
    if (dset(r, k_att_t, t_obj) < 0) {
        Py_DECREF(t_prev_o);
        goto done;
    }
    int have_prev = t_prev_o != Py_None;
    double t_prev = 0.0;
    if (have_prev && obj_double(t_prev_o, &t_prev) < 0) {
        Py_DECREF(t_prev_o);
        goto done;
    }
    Py_DECREF(t_prev_o);
    PyObject *pa = dget(r, k_pending_att);
    if (pa == NULL) goto done;
    if (pa != Py_None) { /* overtaken: the position of its tick did not come */
        Py_INCREF(pa);
        if (dset(r, k_pending_att, Py_None) < 0) {
            Py_DECREF(pa);
            goto done;
        }
        PyObject *pv = dget(r, k_pv);
        double pat;
        if (pv == NULL || obj_double(PyTuple_GET_ITEM(pa, 0), &pat) < 0) {
            Py_DECREF(pa);
            goto done;
        }
        if (!PyTuple_Check(pv)) { /* as the Python's pv[1] on None */
            Py_DECREF(pa);
            PyErr_SetString(PyExc_TypeError, "a pending attitude without a position");
            goto done;
        }
        Py_INCREF(pv);
        int e = publish(r, PyTuple_GET_ITEM(pa, 0), pat, PyTuple_GET_ITEM(pa, 1), PyTuple_GET_ITEM(pv, 1),
                        PyTuple_GET_ITEM(pv, 2), PyTuple_GET_ITEM(pa, 2), PyTuple_GET_ITEM(pa, 3),
                        PyTuple_GET_ITEM(pa, 4), s_AQ);
        Py_DECREF(pv);
        Py_DECREF(pa);
        if (e < 0) goto done;
    }
    PyObject *pv = dget(r, k_pv);
    if (pv == NULL) goto done;
    if (pv == Py_None) {
        rc = 0;
        goto done;
    }
    Py_INCREF(pv);
    double d = t - t_prev;
    double period = (have_prev && 0.0 < d && d < 0.1) ? d : 0.004;
    double tol = (0.5 * period > 5e-4) ? 0.5 * period : 5e-4;
    double tp;
    if (dset_double(r, k_att_tol, tol) < 0 || obj_double(PyTuple_GET_ITEM(pv, 0), &tp) < 0) {
        Py_DECREF(pv);
        goto done;
    }
    if (tp >= t - tol) {
        rc = publish(r, t_obj, t, stamp_ms, PyTuple_GET_ITEM(pv, 1), PyTuple_GET_ITEM(pv, 2), q, w, t_rx, s_AQ);
        Py_DECREF(pv);
        goto done;
    }
    PyObject *tpp_o = dget(r, k_pv_prev_t);
    if (tpp_o == NULL) {
        Py_DECREF(pv);
        goto done;
    }
    int in_step;
    if (!have_prev || tpp_o == Py_None) {
        in_step = 1;
    } else {
        double tpp;
        if (obj_double(tpp_o, &tpp) < 0) {
            Py_DECREF(pv);
            goto done;
        }
        in_step = fabs(tp - t_prev) <= tol && fabs((tp - tpp) - period) <= tol;
    }
    if (in_step) {
        PyObject *npa = PyTuple_Pack(5, t_obj, stamp_ms, q, w, t_rx);
        rc = npa ? dset(r, k_pending_att, npa) : -1;
        Py_XDECREF(npa);
    } else {
        rc = publish(r, t_obj, t, stamp_ms, PyTuple_GET_ITEM(pv, 1), PyTuple_GET_ITEM(pv, 2), q, w, t_rx, s_AQ);
    }
    Py_DECREF(pv);
done:
    Py_DECREF(t_obj);
    return rc;
}

/* Transport._state_position(t, p, v) */
static int state_position(ReaderObject *r, double t, PyObject *p, PyObject *v)
{
    PyObject *pv = dget(r, k_pv);
    if (pv == NULL) return -1;
    if (pv != Py_None) {
        double t0;
        if (obj_double(PyTuple_GET_ITEM(pv, 0), &t0) < 0) return -1;
        if (t < t0 - 5e-4) return 0; /* older than what we have */
        if (t > t0 + 5e-4 && dset(r, k_pv_prev_t, PyTuple_GET_ITEM(pv, 0)) < 0) return -1;
    }
    PyObject *t_obj = PyFloat_FromDouble(t);
    if (t_obj == NULL) return -1;
    PyObject *npv = PyTuple_Pack(3, t_obj, p, v);
    if (npv == NULL || dset(r, k_pv, npv) < 0) {
        Py_XDECREF(npv);
        Py_DECREF(t_obj);
        return -1;
    }
    Py_DECREF(npv);
    int rc = 0;
    PyObject *pa = dget(r, k_pending_att);
    if (pa == NULL) {
        rc = -1;
    } else if (pa != Py_None) {
        double pat, tol;
        PyObject *tol_o = dget(r, k_att_tol);
        if (tol_o == NULL || obj_double(PyTuple_GET_ITEM(pa, 0), &pat) < 0 || obj_double(tol_o, &tol) < 0) {
            rc = -1;
        } else if (t >= pat - tol) {
            Py_INCREF(pa);
            rc = dset(r, k_pending_att, Py_None);
            if (rc == 0)
                rc = publish(r, PyTuple_GET_ITEM(pa, 0), pat, PyTuple_GET_ITEM(pa, 1), p, v, PyTuple_GET_ITEM(pa, 2),
                             PyTuple_GET_ITEM(pa, 3), PyTuple_GET_ITEM(pa, 4), s_AQ);
            Py_DECREF(pa);
        }
    }
    Py_DECREF(t_obj);
    return rc;
}

/* the payload of a frame, zero-extended to the layout's size */
static void payload(const Layout *L, const uint8_t *p, int plen, uint8_t *buf)
{
    if (plen >= L->size) {
        memcpy(buf, p, L->size);
    } else {
        memcpy(buf, p, plen);
        memset(buf + plen, 0, L->size - plen);
    }
}

static uint32_t u32le(const uint8_t *q) { return (uint32_t)q[0] | (uint32_t)q[1] << 8 | (uint32_t)q[2] << 16 | (uint32_t)q[3] << 24; }
static double f32le(const uint8_t *q) { return PyFloat_Unpack4((const char *)q, 1); }

static PyObject *tuple_of(const double *x, int n)
{
    PyObject *t = PyTuple_New(n);
    if (t == NULL) return NULL;
    for (int i = 0; i < n; i++) {
        PyObject *v = PyFloat_FromDouble(x[i]);
        if (v == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, v);
    }
    return t;
}

static double monotonic_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)((long long)ts.tv_sec * 1000000000LL + ts.tv_nsec) / 1e9;
}

/* the fast handler of a decodable state frame (payload p of plen bytes): _fast_attitude,
 * _fast_local_position or _fast_actuator_output_status */
static int fast_frame(ReaderObject *r, uint32_t mid, const uint8_t *pl, int plen, PyObject *t_rx)
{
    uint8_t b[MAX_PAYLOAD + 1];
    if (mid == ID_AQ) {
        payload(r->L_aq, pl, plen, b);
        uint32_t ms = u32le(b);
        double q[4] = {f32le(b + 4), f32le(b + 8), f32le(b + 12), f32le(b + 16)};
        double w[3] = {f32le(b + 20), f32le(b + 24), f32le(b + 28)};
        PyObject *ms_o = PyLong_FromUnsignedLong(ms), *qo = tuple_of(q, 4), *wo = tuple_of(w, 3);
        int rc = (ms_o && qo && wo) ? state_attitude(r, (double)ms * 1e-3, ms_o, qo, wo, t_rx) : -1;
        Py_XDECREF(ms_o);
        Py_XDECREF(qo);
        Py_XDECREF(wo);
        return rc;
    }
    if (mid == ID_LPOS) {
        payload(r->L_lpos, pl, plen, b);
        uint32_t ms = u32le(b);
        double p[3] = {f32le(b + 4), f32le(b + 8), f32le(b + 12)};
        double v[3] = {f32le(b + 16), f32le(b + 20), f32le(b + 24)};
        PyObject *po = tuple_of(p, 3), *vo = tuple_of(v, 3);
        int rc = (po && vo) ? state_position(r, (double)ms * 1e-3, po, vo) : -1;
        Py_XDECREF(po);
        Py_XDECREF(vo);
        return rc;
    }
    /* ACTUATOR_OUTPUT_STATUS: time_usec (Q), active (I), actuator[32] (f) */
    payload(r->L_aos, pl, plen, b);
    uint64_t us = 0;
    for (int k = 7; k >= 0; k--) us = us << 8 | b[k];
    double a = f32le(b + 12), bb = f32le(b + 16), c = f32le(b + 20), d = f32le(b + 24);
    PyObject *st = PyObject_GetAttr(r->link, k_status);
    if (st == NULL) return -1;
    PyObject *motors;
    if ((a - a) + (bb - bb) + (c - c) + (d - d) != 0.0) { /* NaN / inf among them */
        double x[4] = {a, bb, c, d};
        PyObject *vals = tuple_of(x, 4);
        motors = vals ? PyObject_CallOneArg(r->motor_fractions, vals) : NULL;
        Py_XDECREF(vals);
    } else if (-2.0 <= a && a <= 2.0 && -2.0 <= bb && bb <= 2.0 && -2.0 <= c && c <= 2.0 && -2.0 <= d && d <= 2.0) {
        double x[4] = {a, bb, c, d};
        motors = tuple_of(x, 4);
    } else { /* PWM microseconds */
        double lo = r->pwm_min, span = r->pwm_span;
        double x[4] = {(a - lo) / span, (bb - lo) / span, (c - lo) / span, (d - lo) / span};
        for (int i = 0; i < 4; i++) {
            x[i] = x[i] > 0.0 ? x[i] : 0.0;
            x[i] = x[i] < 1.0 ? x[i] : 1.0;
        }
        motors = tuple_of(x, 4);
    }
    int rc = -1;
    if (motors != NULL) {
        PyObject *mt = PyFloat_FromDouble(monotonic_s());
        PyObject *vt = PyFloat_FromDouble((double)us * 1e-6);
        static AttrCache c[4];
        if (mt && vt && fast_setattr(st, k_motors, motors, &c[0]) == 0 && fast_setattr(st, k_motors_time, mt, &c[1]) == 0 &&
            fast_setattr(st, k_motors_vehicle_t, vt, &c[2]) == 0 && fast_setattr(st, k_motors_source, s_AOS, &c[3]) == 0)
            rc = 0;
        Py_XDECREF(mt);
        Py_XDECREF(vt);
        Py_DECREF(motors);
    }
    Py_DECREF(st);
    return rc;
}

/* a decodable frame of another message (HEARTBEAT, SYS_STATUS, ...): link._fast_in[mid](values, t_rx),
 * the Python fast handler, with the values FrameCodec.decode gives */
static int py_fast(ReaderObject *r, uint32_t mid, const Layout *L, const uint8_t *pl, int plen, PyObject *t_rx)
{
    if (mid == ID_AQ || mid == ID_LPOS || mid == ID_AOS) return fast_frame(r, mid, pl, plen, t_rx);
    if (flush_stats(r) < 0) return -1;
    PyObject *fast = dget(r, k_fast_in);
    if (fast == NULL) return -1;
    PyObject *key = PyLong_FromUnsignedLong(mid);
    if (key == NULL) return -1;
    PyObject *h = PyObject_GetItem(fast, key); /* KeyError, as the Python's fast[mid] */
    Py_DECREF(key);
    if (h == NULL) return -1;
    PyObject *vals = unpack(L, pl, plen);
    PyObject *res = vals ? PyObject_CallFunctionObjArgs(h, vals, t_rx, NULL) : NULL;
    Py_XDECREF(vals);
    Py_DECREF(h);
    if (res == NULL) return -1;
    Py_DECREF(res);
    return 0;
}

static int handled(PyObject *handlers, uint32_t mid)
{
    PyObject *k = PyLong_FromUnsignedLong(mid);
    if (k == NULL) return -1;
    int rc = PyDict_Contains(handlers, k);
    Py_DECREF(k);
    return rc;
}

/* link._parse(data, addr, t_rx), the counters flushed first */
static int py_parse(ReaderObject *r, const uint8_t *d, Py_ssize_t n, PyObject *addr, PyObject *t_rx)
{
    if (flush_stats(r) < 0) return -1;
    PyObject *data = PyBytes_FromStringAndSize((const char *)d, n);
    if (data == NULL) return -1;
    PyObject *res = PyObject_CallMethodObjArgs(r->link, k_parse, data, addr, t_rx, NULL);
    Py_DECREF(data);
    if (res == NULL) return -1;
    Py_DECREF(res);
    return 0;
}

static int set_peer(ReaderObject *r, PyObject *addr, PyObject *t_rx)
{
    return (dset(r, k_peer, addr) < 0 || dset(r, k_peer_rx, t_rx) < 0) ? -1 : 0;
}

/* PymavlinkLink._read_frames: 1 handled, 0 not a datagram decode_frames reads, -1 error */
static int read_frames(ReaderObject *r, const uint8_t *d, Py_ssize_t n, PyObject *addr, PyObject *t_rx,
                       PyObject *handlers, long tsys)
{
    CodecObject *cd = (CodecObject *)r->codec;
    Py_ssize_t i = 0;
    while (i < n) { /* FrameCodec.decode_frames: frames that tile the datagram, decodable ones with a good CRC */
        if (n - i < 12 || d[i] != 0xFD || (d[i + 2] & 1)) return 0;
        Py_ssize_t end = i + 12 + d[i + 1];
        if (end > n) return 0;
        uint32_t mid = (uint32_t)d[i + 7] | (uint32_t)d[i + 8] << 8 | (uint32_t)d[i + 9] << 16;
        const Layout *L = find(cd->dec_id, cd->dec, cd->ndec, mid);
        if (L != NULL && !crc_ok(d, i, end - 2, L->crc_extra)) return 0;
        i = end;
    }
    int accepted = 0;
    i = 0;
    while (i < n) {
        Py_ssize_t start = i;
        int plen = d[i + 1];
        i += 12 + plen;
        uint32_t mid = (uint32_t)d[start + 7] | (uint32_t)d[start + 8] << 8 | (uint32_t)d[start + 9] << 16;
        int h = handled(handlers, mid);
        if (h < 0) return -1;
        const Layout *L = find(cd->dec_id, cd->dec, cd->ndec, mid);
        if (!h || d[start + 5] != tsys) {
            r->d_rx_skipped++;
        } else if (L != NULL && d[start + 6] == 1) {
            r->d_rx_messages++;
            if (py_fast(r, mid, L, d + start + 10, plen, t_rx) < 0) return -1;
            accepted = 1;
        } else {
            if (py_parse(r, d + start, i - start, addr, t_rx) < 0) return -1;
        }
    }
    if (accepted && r->udpin && set_peer(r, addr, t_rx) < 0) return -1;
    return 1;
}

static int one_frame(ReaderObject *r, const uint8_t *d, Py_ssize_t n, PyObject *addr, PyObject *t_rx,
                     PyObject *handlers, long tsys);

/* one datagram (d, n) from addr: PymavlinkLink._read_datagrams's loop body */
static int read_one(ReaderObject *r, const uint8_t *d, Py_ssize_t n, PyObject *addr, PyObject *t_rx,
                    double t_rx_d, PyObject *handlers, long tsys)
{
    r->d_rx_bytes += (long)n;
    PyObject *peer = dget(r, k_peer);
    if (peer == NULL) return -1;
    if (peer != Py_None && addr != peer) {
        int ne = PyObject_RichCompareBool(addr, peer, Py_NE);
        if (ne < 0) return -1;
        if (ne) {
            int drop = !r->udpin;
            if (!drop) {
                PyObject *prx = dget(r, k_peer_rx);
                double peer_rx;
                if (prx == NULL || obj_double(prx, &peer_rx) < 0) return -1;
                drop = t_rx_d - peer_rx < r->peer_hold;
            }
            if (drop) {
                r->d_rx_foreign++; /* not from the vehicle's address: cannot change the flight */
                return 0;
            }
        }
    }
    return one_frame(r, d, n, addr, t_rx, handlers, tsys);
}

/* a datagram after its peer check, or one frame cut from a stream (addr None): skipped, decoded by
 * the codec, or given to pymavlink (link._parse) */
static int one_frame(ReaderObject *r, const uint8_t *d, Py_ssize_t n, PyObject *addr, PyObject *t_rx,
                     PyObject *handlers, long tsys)
{
    if (n > 8) {
        if (d[0] == 0xFD) {
            if (n == 12 + d[1] + ((d[2] & 1) ? 13 : 0)) {
                uint32_t mid = (uint32_t)d[7] | (uint32_t)d[8] << 8 | (uint32_t)d[9] << 16;
                int h = handled(handlers, mid);
                if (h < 0) return -1;
                if (!h || d[5] != tsys) {
                    r->d_rx_skipped++;
                    return 0;
                }
                if (d[6] == 1 && !(d[2] & 1)) {
                    CodecObject *cd = (CodecObject *)r->codec;
                    const Layout *L = find(cd->dec_id, cd->dec, cd->ndec, mid);
                    if (L != NULL && crc_ok(d, 0, 10 + d[1], L->crc_extra)) {
                        r->d_rx_messages++;
                        if (py_fast(r, mid, L, d + 10, d[1], t_rx) < 0) return -1;
                        if (r->udpin && set_peer(r, addr, t_rx) < 0) return -1;
                        return 0;
                    }
                }
            } else {
                int f = read_frames(r, d, n, addr, t_rx, handlers, tsys);
                if (f != 0) return f < 0 ? -1 : 0;
            }
        } else if (d[0] == 0xFE && n == 8 + d[1]) {
            int h = handled(handlers, d[5]);
            if (h < 0) return -1;
            if (!h || d[3] != tsys) {
                r->d_rx_skipped++;
                return 0;
            }
        }
    }
    return py_parse(r, d, n, addr, t_rx);
}

/* the codec on and signing off (the Python's `self.codec.available and
 * self.mav.signing.secret_key is None`): 1, 0, or -1 with an exception */
static int codec_path(ReaderObject *r)
{
    PyObject *codec = dget(r, k_codec_attr);
    if (codec == NULL) return -1;
    PyObject *avail = PyObject_GetAttr(codec, k_available);
    if (avail == NULL) return -1;
    int on = PyObject_IsTrue(avail);
    Py_DECREF(avail);
    if (on <= 0) return on;
    PyObject *mav = dget(r, k_mav);
    if (mav == NULL) return -1;
    PyObject *signing = PyObject_GetAttr(mav, k_signing);
    PyObject *key = signing ? PyObject_GetAttr(signing, k_secret_key) : NULL;
    Py_XDECREF(signing);
    if (key == NULL) return -1;
    Py_DECREF(key);
    return key == Py_None;
}

/* the link's handlers (new reference) and target system */
static PyObject *handlers_tsys(ReaderObject *r, long *tsys)
{
    PyObject *handlers = dget(r, k_handlers);
    PyObject *ts = handlers ? dget(r, k_target_system) : NULL;
    if (ts == NULL) return NULL;
    *tsys = PyLong_AsLong(ts);
    if (*tsys == -1 && PyErr_Occurred()) return NULL;
    Py_INCREF(handlers);
    return handlers;
}

static PyObject *fail_flushed(ReaderObject *r)
{
    PyObject *et, *ev, *tb;
    PyErr_Fetch(&et, &ev, &tb);
    flush_stats(r);
    PyErr_Restore(et, ev, tb);
    return NULL;
}

/* Reader.frames(data, t_rx): PymavlinkLink._read_frames_stream, the carry in link._sbuf */
static PyObject *Reader_frames(ReaderObject *r, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "frames(data, t_rx)");
        return NULL;
    }
    PyObject *t_rx = args[1];
    int on = codec_path(r);
    if (on < 0) return NULL;
    if (!on) Py_RETURN_FALSE;
    long tsys;
    PyObject *handlers = handlers_tsys(r, &tsys);
    if (handlers == NULL) return NULL;
    PyObject *carry = dget(r, k_sbuf);
    if (carry == NULL) {
        Py_DECREF(handlers);
        return NULL;
    }
    PyObject *buf_obj;
    if (PyBytes_Check(carry) && PyBytes_GET_SIZE(carry) > 0) {
        buf_obj = PyNumber_Add(carry, args[0]);
    } else {
        buf_obj = PyBytes_FromObject(args[0]);
    }
    if (buf_obj == NULL) {
        Py_DECREF(handlers);
        return NULL;
    }
    const uint8_t *b = (const uint8_t *)PyBytes_AS_STRING(buf_obj);
    Py_ssize_t n = PyBytes_GET_SIZE(buf_obj), i = 0;
    int err = 0;
    while (i < n && !err) {
        uint8_t b0 = b[i];
        if (b0 != 0xFD && b0 != 0xFE) { /* a run of bytes before the next start marker */
            Py_ssize_t j = i + 1;
            while (j < n && b[j] != 0xFD && b[j] != 0xFE) j++;
            if (py_parse(r, b + i, j - i, Py_None, t_rx) < 0) err = 1;
            i = j;
            continue;
        }
        if (n - i < 3) break;
        Py_ssize_t end = i + (b0 == 0xFD ? 12 + b[i + 1] + ((b[i + 2] & 1) ? 13 : 0) : 8 + b[i + 1]);
        if (end > n) break;
        if (one_frame(r, b + i, end - i, Py_None, t_rx, handlers, tsys) < 0) err = 1;
        i = end;
    }
    Py_DECREF(handlers);
    PyObject *rest = err ? NULL : PyBytes_FromStringAndSize((const char *)b + i, n - i);
    Py_DECREF(buf_obj);
    if (rest == NULL) return fail_flushed(r);
    int rc = dset(r, k_sbuf, rest);
    Py_DECREF(rest);
    if (rc < 0) return fail_flushed(r);
    if (flush_stats(r) < 0) return NULL;
    Py_RETURN_TRUE;
}

static PyObject *Reader_read(ReaderObject *r, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "read(fd, t_rx)");
        return NULL;
    }
    if (!PyLong_Check(args[0])) Py_RETURN_FALSE; /* no socket yet */
    int fd = (int)PyLong_AsLong(args[0]);
    if (fd == -1 && PyErr_Occurred()) return NULL;
    PyObject *t_rx = args[1];
    double t_rx_d;
    if (obj_double(t_rx, &t_rx_d) < 0) return NULL;
    /* the Python path's conditions (PymavlinkLink._readable / _read_datagrams): a UDP socket
     * (AF_INET), the codec on, signing off; otherwise False and the Python reads */
    PyObject *sock = dget(r, k_sock);
    if (sock == NULL) return NULL;
    if (sock == Py_None) Py_RETURN_FALSE;
    if (fd != r->fam_fd) {
        struct sockaddr_storage ss;
        socklen_t sl = sizeof(ss);
        r->fam_ok = getsockname(fd, (struct sockaddr *)&ss, &sl) == 0 && ss.ss_family == AF_INET;
        r->fam_fd = fd;
    }
    if (!r->fam_ok) Py_RETURN_FALSE;
    int on = codec_path(r);
    if (on < 0) return NULL;
    if (!on) Py_RETURN_FALSE;
    long tsys;
    PyObject *handlers = handlers_tsys(r, &tsys);
    if (handlers == NULL) return NULL;
    int err = 0;
    /* Batches of up to RX_BATCH datagrams, one recvmmsg each, handled in order; a batch that is not
     * full means the socket was empty (the Python's `len(batch) < _RX_BATCH: break`, without the
     * failing recvfrom that ends its drain). */
    if (r->mm == NULL) {
        if ((r->mm = PyMem_Calloc(1, sizeof(MMBufs))) == NULL) {
            Py_DECREF(handlers);
            return PyErr_NoMemory();
        }
        for (int i = 0; i < RX_BATCH; i++) { /* the headers once; a read changes only what is reset below */
            MMBufs *m = r->mm;
            m->iov[i].iov_base = m->buf[i];
            m->iov[i].iov_len = sizeof(m->buf[i]);
            m->hdr[i].msg_hdr.msg_iov = &m->iov[i];
            m->hdr[i].msg_hdr.msg_iovlen = 1;
            m->hdr[i].msg_hdr.msg_name = &m->name[i];
            m->hdr[i].msg_hdr.msg_namelen = sizeof(m->name[i]);
        }
    }
    MMBufs *mm = r->mm;
    for (;;) {
        for (int i = 0; i < mm->used; i++) { /* what recvmmsg wrote into the headers it filled */
            mm->hdr[i].msg_hdr.msg_namelen = sizeof(mm->name[i]);
            mm->hdr[i].msg_hdr.msg_flags = 0;
            mm->hdr[i].msg_len = 0;
        }
        mm->used = 0;
        int got = recvmmsg(fd, mm->hdr, RX_BATCH, MSG_DONTWAIT, NULL);
        if (got > 0) mm->used = got;
        if (got < 0) {
            if (errno == EINTR && PyErr_CheckSignals() < 0) err = 1;
            break; /* EAGAIN, EINTR, ECONNREFUSED, ...: nothing (more) to read now */
        }
        for (int i = 0; i < got && !err; i++) {
            PyObject *addr = addr_of(&mm->name[i]);
            if (addr == NULL || read_one(r, mm->buf[i], (Py_ssize_t)mm->hdr[i].msg_len, addr, t_rx, t_rx_d, handlers,
                                         tsys) < 0)
                err = 1;
            Py_XDECREF(addr);
        }
        if (err || got < RX_BATCH) break;
    }
    Py_DECREF(handlers);
    if (err) return fail_flushed(r);
    if (flush_stats(r) < 0) return NULL;
    Py_RETURN_TRUE;
}

static const Layout *layout_of(CodecObject *cd, uint32_t mid, const char *codes, int nvals)
{
    const Layout *L = find(cd->dec_id, cd->dec, cd->ndec, mid);
    if (L == NULL || L->nvals != nvals || memcmp(L->codes, codes, nvals) != 0) return NULL;
    return L;
}

/* The slot offsets of a sample type that may be made without its __init__: a dataclass with
 * __slots__ exactly (stamp_ms, t, p, v, q, w, t_rx, seq, source) in that order, those fields in
 * that order, no __post_init__, object.__new__, each slot an object member. 1 if so (offsets
 * written), 0 if not (the type is called), -1 on error. */
static int sample_slots(PyObject *st, Py_ssize_t *off)
{
    static const char *names[9] = {"stamp_ms", "t", "p", "v", "q", "w", "t_rx", "seq", "source"};
    if (!PyType_Check(st)) return 0;
    PyTypeObject *tp = (PyTypeObject *)st;
    if (tp->tp_new != PyBaseObject_Type.tp_new || tp->tp_alloc != PyType_GenericAlloc || tp->tp_dictoffset != 0)
        return 0;
    PyObject *d = tp->tp_dict;
    PyObject *slots = PyDict_GetItemString(d, "__slots__");
    PyObject *fields = PyDict_GetItemString(d, "__dataclass_fields__");
    if (slots == NULL || fields == NULL || !PyTuple_Check(slots) || PyTuple_GET_SIZE(slots) != 9 ||
        !PyDict_Check(fields) || PyDict_GET_SIZE(fields) != 9 || PyObject_HasAttrString(st, "__post_init__"))
        return 0;
    Py_ssize_t pos = 0, i = 0;
    PyObject *key, *val;
    while (PyDict_Next(fields, &pos, &key, &val)) {
        if (!PyUnicode_Check(key) || PyUnicode_CompareWithASCIIString(key, names[i]) != 0) return 0;
        i++;
    }
    for (i = 0; i < 9; i++) {
        PyObject *nm = PyTuple_GET_ITEM(slots, i);
        if (!PyUnicode_Check(nm) || PyUnicode_CompareWithASCIIString(nm, names[i]) != 0) return 0;
        PyObject *descr = PyDict_GetItem(d, nm);
        if (descr == NULL || Py_TYPE(descr) != &PyMemberDescr_Type) return 0;
        PyMemberDef *m = ((PyMemberDescrObject *)descr)->d_member;
        if (m->type != T_OBJECT_EX || (m->flags & READONLY)) return 0;
        off[i] = m->offset;
    }
    return 1;
}

static int Reader_init(ReaderObject *r, PyObject *args, PyObject *kwds)
{
    static char *kwlist[] = {"link", "codec", "sample_type", "motor_fractions", "udpin", "peer_hold", "pwm_min",
                             "pwm_span", NULL};
    PyObject *link, *codec, *st, *mf;
    int udpin;
    double hold, lo, span;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OO!OOpddd", kwlist, &link, &CodecType, &codec, &st, &mf, &udpin,
                                     &hold, &lo, &span))
        return -1;
    CodecObject *cd = (CodecObject *)codec;
    static const char aq[] = "Ifffffffffff", lpos[] = "Iffffff";
    char aos[34];
    aos[0] = 'Q';
    aos[1] = 'I';
    memset(aos + 2, 'f', 32);
    r->L_aq = layout_of(cd, ID_AQ, aq, 12);
    r->L_lpos = layout_of(cd, ID_LPOS, lpos, 7);
    r->L_aos = layout_of(cd, ID_AOS, aos, 34);
    if (r->L_aq == NULL || r->L_lpos == NULL || r->L_aos == NULL) {
        PyErr_SetString(PyExc_ValueError, "the codec does not decode ATTITUDE_QUATERNION, LOCAL_POSITION_NED and "
                                          "ACTUATOR_OUTPUT_STATUS with their MAVLink 2 layouts");
        return -1;
    }
    PyObject *dict = PyObject_GetAttrString(link, "__dict__");
    if (dict == NULL) return -1;
    if (!PyDict_CheckExact(dict)) {
        Py_DECREF(dict);
        PyErr_SetString(PyExc_TypeError, "link.__dict__ must be a dict");
        return -1;
    }
    Py_XSETREF(r->dict, dict);
    Py_INCREF(link);
    Py_XSETREF(r->link, link);
    Py_INCREF(codec);
    Py_XSETREF(r->codec, codec);
    Py_INCREF(st);
    Py_XSETREF(r->sample_type, st);
    Py_INCREF(mf);
    Py_XSETREF(r->motor_fractions, mf);
    r->udpin = udpin;
    r->fam_fd = -1;
    r->fam_ok = 0;
    r->fast_new = sample_slots(st, r->slot_off);
    if (r->fast_new < 0) return -1;
    r->peer_hold = hold;
    r->pwm_min = lo;
    r->pwm_span = span;
    return 0;
}

static int Reader_traverse(ReaderObject *r, visitproc visit, void *arg)
{
    Py_VISIT(r->link);
    Py_VISIT(r->dict);
    Py_VISIT(r->codec);
    Py_VISIT(r->sample_type);
    Py_VISIT(r->motor_fractions);
    return 0;
}

static int Reader_clear(ReaderObject *r)
{
    Py_CLEAR(r->link);
    Py_CLEAR(r->dict);
    Py_CLEAR(r->codec);
    Py_CLEAR(r->sample_type);
    Py_CLEAR(r->motor_fractions);
    return 0;
}

static void Reader_dealloc(ReaderObject *r)
{
    PyObject_GC_UnTrack(r);
    Reader_clear(r);
    PyMem_Free(r->mm);
    r->mm = NULL;
    Py_TYPE(r)->tp_free((PyObject *)r);
}

/* time.perf_counter() as CPython computes it on Linux (CLOCK_MONOTONIC), a new float */
static PyObject *perf_now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    int64_t ns = (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
    return PyFloat_FromDouble(ns % 1000000000 == 0 ? (double)(ns / 1000000000) : (double)ns / 1e9);
}

/* readable(): PymavlinkLink._readable, the loop's reader callback: t_rx = time.perf_counter(), read()
 * (or, where it does not apply, the link's _read_python(t_rx)), then the newest sample, if any, to
 * the link's state callback.
 *
 * (A wait in ppoll, up to 100 us, for the position of an attitude left pending, so that both are
 * read in one wake-up, was measured and dropped: the loop woke half as often, yet the process took
 * 10-60 % more CPU per step, 3 alternating rounds: a sleep and its wake-up cost more than the
 * loop's turn that finds the datagram already there.) */
static PyObject *k_read_python, *k_on_state, *k_fd;
static PyObject *Reader_readable(ReaderObject *r, PyObject *unused)
{
    PyObject *t_rx = perf_now();
    if (t_rx == NULL) return NULL;
    PyObject *fd = dget(r, k_fd);
    PyObject *ok = NULL;
    if (fd != NULL) {
        PyObject *a[2] = {fd, t_rx};
        ok = Reader_read(r, a, 2);
    }
    if (ok == Py_False) {
        Py_DECREF(ok);
        PyObject *a[2] = {r->link, t_rx};
        ok = PyObject_VectorcallMethod(k_read_python, a, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    }
    Py_DECREF(t_rx);
    if (ok == NULL) return NULL;
    Py_DECREF(ok);
    PyObject *s = dget(r, k_fresh);
    if (s == NULL) return NULL;
    if (s != Py_None) {
        Py_INCREF(s);
        if (dset(r, k_fresh, Py_None) < 0) {
            Py_DECREF(s);
            return NULL;
        }
        PyObject *cb = dget(r, k_on_state);
        PyObject *res = NULL;
        if (cb != NULL) res = cb == Py_None ? Py_NewRef(Py_None) : PyObject_CallOneArg(cb, s);
        Py_DECREF(s);
        if (res == NULL) return NULL;
        Py_DECREF(res);
    }
    Py_RETURN_NONE;
}

static PyObject *Reader_fast_new(ReaderObject *r, void *unused) { return PyBool_FromLong(r->fast_new); }

static PyGetSetDef Reader_getset[] = {
    {"fast_new", (getter)Reader_fast_new, NULL, "True if samples are made without the sample type's __init__.", NULL},

    {NULL, NULL, NULL, NULL, NULL}};

static PyMethodDef Reader_methods[] = {
    {"readable", (PyCFunction)Reader_readable, METH_NOARGS,
     "readable(): PymavlinkLink._readable (read, then the newest sample to the state callback)."},
    {"frames", (PyCFunction)(void (*)(void))Reader_frames, METH_FASTCALL,
     "frames(data, t_rx): bytes of a stream (serial, TCP) cut into frames and handled as "
     "PymavlinkLink._read_frames_stream does; False (nothing done) with the codec off or signing on."},
    {"read", (PyCFunction)(void (*)(void))Reader_read, METH_FASTCALL,
     "read(fd, t_rx): every datagram waiting on the link's UDP socket, handled as PymavlinkLink._read_datagrams; "
     "False (nothing read) when the Python path must read: no UDP socket, the codec off, or signing on."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject ReaderType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "offboard.native._codec.Reader",
    .tp_basicsize = sizeof(ReaderObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "The pymavlink link's UDP read path, compiled (reference: PymavlinkLink._read_datagrams).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Reader_init,
    .tp_dealloc = (destructor)Reader_dealloc,
    .tp_traverse = (traverseproc)Reader_traverse,
    .tp_clear = (inquiry)Reader_clear,
    .tp_methods = Reader_methods,
    .tp_getset = Reader_getset,
};

static int reader_names(void)
{
#define I(var, s) if ((var = PyUnicode_InternFromString(s)) == NULL) return -1
    I(k_read_python, "_read_python"); I(k_on_state, "_on_state"); I(k_fd, "_fd");
    I(k_att_rx, "_att_rx"); I(k_att_t, "_att_t"); I(k_pending_att, "_pending_att"); I(k_pv, "_pv");
    I(k_pv_prev_t, "_pv_prev_t"); I(k_att_tol, "_att_tol"); I(k_last_t, "_last_t"); I(k_seq, "_seq");
    I(k_fresh, "_fresh"); I(k_state, "_state"); I(k_peer, "_peer"); I(k_peer_rx, "_peer_rx");
    I(k_target_system, "target_system"); I(k_stats, "stats"); I(k_status, "status"); I(k_handlers, "_handlers");
    I(k_parse, "_parse"); I(k_rx_messages, "rx_messages"); I(k_rx_bytes, "rx_bytes"); I(k_rx_bad, "rx_bad");
    I(k_rx_skipped, "rx_skipped"); I(k_rx_foreign, "rx_foreign"); I(k_states, "states");
    I(k_overwritten, "overwritten"); I(k_motors, "motors"); I(k_motors_time, "motors_time");
    I(k_motors_vehicle_t, "motors_vehicle_t"); I(k_motors_source, "motors_source");
    I(s_AQ, "ATTITUDE_QUATERNION"); I(s_AOS, "ACTUATOR_OUTPUT_STATUS"); I(k_sock, "_sock"); I(k_codec_attr, "codec");
    I(k_available, "available"); I(k_mav, "mav"); I(k_signing, "signing"); I(k_secret_key, "secret_key");
    I(k_fast_in, "_fast_in"); I(k_sbuf, "_sbuf");
#undef I
    return 0;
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
    {"rate_setpoint", (PyCFunction)(void (*)(void))Codec_rate_setpoint, METH_FASTCALL,
     "rate_setpoint(stamp_ms, w_v, thrust, target_system, target_component): PymavlinkLink.send_rate_setpoint's frame."},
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
    if (PyType_Ready(&CodecType) < 0 || PyType_Ready(&ReaderType) < 0 || reader_names() < 0) return NULL;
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
    Py_INCREF(&ReaderType);
    if (PyModule_AddObject(m, "Reader", (PyObject *)&ReaderType) < 0) {
        Py_DECREF(&ReaderType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
