/* Compiled per-step glue of the flight runner: offboard.native._step, the fast form of two pieces
 * of offboard/flight/runner.py that run at every control step.
 *
 *   inside(p, q, w, max_tilt_cos, max_rate2, lo, hi) -> bool
 *
 * True when the state is within the envelope on every count envelope_breach() checks: tilt
 * (cos of the tilt >= max_tilt_cos), body rate (|w|^2 <= max_rate2) and the geofence box
 * lo <= p <= hi on all three axes; the same operations in the same order as envelope_breach().
 * Units as there: p NED m, q (w, x, y, z) body FRD -> world NED (not necessarily unit: the tilt's
 * cosine is R[2][2] = 1 - 2 (x^2 + y^2) / |q|^2, Eq. (A.3)), w rad/s FRD, max_rate2 (rad/s)^2,
 * lo / hi the geofence box's corners, NED m.
 * True means envelope_breach() returns None; False means the runner asks envelope_breach() itself
 * (which writes the message, and during take-off and landing lets z be below the box).
 *
 *   row(t, s, cmd, phase_value, idle, status, t_start, t_sent, exc_now) -> tuple
 *
 * FlightRunner._row: the log row of a step in COLUMNS order (DESIGN.md's units: m, m/s NED, rad,
 * rad/s FRD; state_age ms, step us, motors_age ms), with so3.quat_to_euler's operations for roll /
 * pitch / yaw (Eq. (A.3), then PX4's ZYX angles, rad; math.atan2's special cases as CPython's
 * m_atan2) and float.__round__ for the outputs' age, so the row is the reference's value for value and bit for bit
 * (tests/test_native_step.py). ``idle``: the phase is one of runner._IDLE (thrust 0.0 without a
 * command, else NaN).
 *
 * Why: the row and the envelope check were about 500 of the 1300 Python byte codes left per
 * 250 Hz step once the read path was compiled (bench/fly_latency.py; issue 16).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include "slots.h"

/* getattr(obj, key) through a cache of its own (slots.h) */
#define FA(obj, key) ({ static AttrCache c_ = {NULL, -1, 0, 0}; fast_attr((obj), (key), &c_); })

static PyObject *k_p, *k_v, *k_q, *k_w, *k_t, *k_t_rx, *k_motors, *k_motors_vehicle_t, *k_mode, *k_p_d, *k_euler_d,
    *k_torque_norm, *k_w_v_floats, *k_thrust_norm, *k_yaw_sp, *k_att_err, *k_T_c, *k_tolist, *k_round, *NAN_OBJ,
    *ZERO_OBJ, *SIX;

/* CPython's m_atan2 (Modules/mathmodule.c): C99 Annex F's special values */
static double m_atan2(double y, double x)
{
    if (isnan(x) || isnan(y)) return Py_NAN;
    if (isinf(y)) {
        if (isinf(x)) {
            if (copysign(1., x) == 1.) return copysign(0.25 * Py_MATH_PI, y);
            return copysign(0.75 * Py_MATH_PI, y);
        }
        return copysign(0.5 * Py_MATH_PI, y);
    }
    if (isinf(x) || y == 0.) {
        if (copysign(1., x) == 1.) return copysign(0., y);
        return copysign(Py_MATH_PI, y);
    }
    return atan2(y, x);
}

static int item_d(PyObject *seq, Py_ssize_t i, double *out)
{
    PyObject *x = PySequence_GetItem(seq, i);
    if (x == NULL) return -1;
    *out = PyFloat_AsDouble(x);
    Py_DECREF(x);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int vec_d(PyObject *seq, int n, double *out)
{
    for (int i = 0; i < n; i++)
        if (item_d(seq, i, &out[i]) < 0) return -1;
    return 0;
}

/* inside()'s test on doubles (p NED m, q (w, x, y, z), w rad/s FRD; the tilt's cosine
 * R[2][2] = 1 - 2 (x^2 + y^2) / |q|^2, Eq. (A.3)): 1 within tilt, rate and the box */
static int within(const double *p, const double *q, const double *w, double tilt_cos, double rate2,
                  const double *lo, const double *hi)
{
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    double n2 = qw * qw + qx * qx + qy * qy + qz * qz;
    double r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / (n2 != 0.0 ? n2 : 1.0);
    if (r22 < tilt_cos) return 0;
    double w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    if (w2 > rate2) return 0;
    for (int i = 0; i < 3; i++)
        if (!(lo[i] <= p[i] && p[i] <= hi[i])) return 0;
    return 1;
}

static PyObject *step_inside(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "inside(p, q, w, max_tilt_cos, max_rate2, lo, hi)");
        return NULL;
    }
    double p[3], q[4], w[3], lo[3], hi[3];
    double tilt_cos = PyFloat_AsDouble(args[3]);
    if (tilt_cos == -1.0 && PyErr_Occurred()) return NULL;
    double rate2 = PyFloat_AsDouble(args[4]);
    if (rate2 == -1.0 && PyErr_Occurred()) return NULL;
    if (vec_d(args[0], 3, p) < 0 || vec_d(args[1], 4, q) < 0 || vec_d(args[2], 3, w) < 0 || vec_d(args[5], 3, lo) < 0 ||
        vec_d(args[6], 3, hi) < 0)
        return NULL;
    return PyBool_FromLong(within(p, q, w, tilt_cos, rate2, lo, hi));
}

/* so3.quat_to_euler(q): roll, pitch, yaw (rad, ZYX) of q (w, x, y, z), Eq. (A.3) then the angles */
static int quat_to_euler(PyObject *qo, double *roll, double *pitch, double *yaw)
{
    double q[4];
    if (vec_d(qo, 4, q) < 0) return -1;
    double w = q[0], x = q[1], y = q[2], z = q[3];
    double n = sqrt(w * w + x * x + y * y + z * z);
    if (n == 0.0) n = 1.0; /* `or 1.0` (NaN is true) */
    w = w / n;
    x = x / n;
    y = y / n;
    z = z / n;
    double r20 = 2.0 * (x * z - w * y);
    double a = r20 > 1.0 ? -1.0 : (r20 < -1.0 ? 1.0 : -r20);
    *pitch = asin(a); /* math.asin: |a| <= 1 or NaN here, no domain error */
    *roll = m_atan2(2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y));
    *yaw = m_atan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z));
    return 0;
}

/* the 3 (or n) items of a command field: ndarray -> tolist(), else the sequence itself */
static PyObject *as_list(PyObject *v)
{
    if (PyTuple_Check(v) || PyList_Check(v)) {
        Py_INCREF(v);
        return v;
    }
    if (PyObject_HasAttr(v, k_tolist)) return PyObject_CallMethodNoArgs(v, k_tolist);
    Py_INCREF(v);
    return v;
}

/* float.__round__(x, nd) for nd = 6 or 9, a new reference: x * 10^nd rounded to the nearest
 * integer N, then N / 10^nd, when that is certainly CPython's result; else CPython's own round.
 * CPython rounds the exact binary value of x to nd decimals (half to even) and reads the decimal
 * back correctly rounded; N / 10^nd is that (both exact doubles, IEEE division correctly rounded)
 * whenever N is the right integer, i.e. when x * 10^nd (off the exact product by at most half an
 * ulp) is further than two ulps from a half-integer. tests/test_native_stepper.py compares the two
 * over ties and random values. */
static PyObject *k_round_ = NULL;
static PyObject *roundn(double x, int nd)
{
    double p = nd == 9 ? 1e9 : 1e6;
    double y = x * p;
    double ay = fabs(y);
    if (ay < 4.0e15) {
        double r = nearbyint(y);
        double ulp = nextafter(ay, INFINITY) - ay;
        if (fabs(y - r) < 0.5 - 2.0 * ulp) return PyFloat_FromDouble(r / p);
    }
    PyObject *xo = PyFloat_FromDouble(x);
    if (xo == NULL) return NULL;
    PyObject *ndo = PyLong_FromLong(nd);
    PyObject *res = ndo ? PyObject_CallMethodOneArg(xo, k_round_, ndo) : NULL;
    Py_XDECREF(ndo);
    Py_DECREF(xo);
    return res;
}

#define NCOL 45

static PyObject *step_row(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "row(t, s, cmd, phase_value, idle, status, t_start, t_sent, exc_now)");
        return NULL;
    }
    PyObject *t = args[0], *s = args[1], *cmd = args[2], *phase_value = args[3], *st = args[5], *exc = args[8];
    int idle = PyObject_IsTrue(args[4]);
    if (idle < 0) return NULL;
    double t_start = PyFloat_AsDouble(args[6]);
    if (t_start == -1.0 && PyErr_Occurred()) return NULL;
    double t_sent = PyFloat_AsDouble(args[7]);
    if (t_sent == -1.0 && PyErr_Occurred()) return NULL;

    PyObject *items[NCOL] = {NULL};
    PyObject *row = NULL;
    PyObject *p = NULL, *v = NULL, *q = NULL, *w = NULL, *m = NULL, *tmp = NULL;
    PyObject *pd = NULL, *ed = NULL, *tq = NULL, *wv = NULL;
    p = FA(s, k_p);
    v = p ? FA(s, k_v) : NULL;
    q = v ? FA(s, k_q) : NULL;
    w = q ? FA(s, k_w) : NULL;
    if (w == NULL) goto fail;
    double roll, pitch, yaw;
    if (quat_to_euler(q, &roll, &pitch, &yaw) < 0) goto fail;
    m = FA(st, k_motors);
    if (m == NULL) goto fail;
    /* mt = round((s.t - st.motors_vehicle_t) * 1e3, 6) */
    double st_t, mvt;
    tmp = FA(s, k_t);
    if (tmp == NULL) goto fail;
    st_t = PyFloat_AsDouble(tmp);
    Py_CLEAR(tmp);
    if (st_t == -1.0 && PyErr_Occurred()) goto fail;
    tmp = FA(st, k_motors_vehicle_t);
    if (tmp == NULL) goto fail;
    mvt = PyFloat_AsDouble(tmp);
    Py_CLEAR(tmp);
    if (mvt == -1.0 && PyErr_Occurred()) goto fail;
    PyObject *mt = roundn((st_t - mvt) * 1e3, 6);
    if (mt == NULL) goto fail;
    items[NCOL - 1] = mt;
    tmp = FA(s, k_t_rx);
    if (tmp == NULL) goto fail;
    double t_rx = PyFloat_AsDouble(tmp);
    Py_CLEAR(tmp);
    if (t_rx == -1.0 && PyErr_Occurred()) goto fail;

    int k = 0;
#define PUT(o) do { PyObject *o_ = (o); if (o_ == NULL) goto fail; items[k++] = o_; } while (0)
#define PUTREF(o) do { PyObject *o_ = (o); Py_INCREF(o_); items[k++] = o_; } while (0)
#define PUTITEM(seq, i) PUT(PySequence_GetItem(seq, i))
    PUTREF(t);
    PUTITEM(p, 0); PUTITEM(p, 1); PUTITEM(p, 2);
    PUTITEM(v, 0); PUTITEM(v, 1); PUTITEM(v, 2);
    if (cmd == Py_None) {
        PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
    } else {
        tmp = FA(cmd, k_p_d);
        if (tmp == NULL) goto fail;
        pd = as_list(tmp);
        Py_CLEAR(tmp);
        if (pd == NULL) goto fail;
        if (PySequence_Size(pd) != 3) {
            PyErr_SetString(PyExc_ValueError, "p_d must have 3 items");
            goto fail;
        }
        PUTITEM(pd, 0); PUTITEM(pd, 1); PUTITEM(pd, 2);
    }
    PUTITEM(q, 0); PUTITEM(q, 1); PUTITEM(q, 2); PUTITEM(q, 3);
    PUT(PyFloat_FromDouble(roll)); PUT(PyFloat_FromDouble(pitch)); PUT(PyFloat_FromDouble(yaw));
    if (cmd == Py_None) {
        PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
    } else {
        ed = FA(cmd, k_euler_d);
        if (ed == NULL) goto fail;
        PUTITEM(ed, 0); PUTITEM(ed, 1); PUTITEM(ed, 2);
    }
    PUTITEM(w, 0); PUTITEM(w, 1); PUTITEM(w, 2);
    if (cmd == Py_None) {
        PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
        PUTREF(idle ? ZERO_OBJ : NAN_OBJ);
    } else {
        wv = FA(cmd, k_w_v_floats);
        if (wv == NULL) goto fail;
        if (PySequence_Size(wv) != 3) {
            PyErr_SetString(PyExc_ValueError, "w_v_floats must have 3 items");
            goto fail;
        }
        PUTITEM(wv, 0); PUTITEM(wv, 1); PUTITEM(wv, 2);
        PUT(FA(cmd, k_thrust_norm));
    }
    if (m == Py_None) {
        PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
    } else {
        if (PySequence_Size(m) != 4) {
            PyErr_SetString(PyExc_ValueError, "motors must have 4 items");
            goto fail;
        }
        PUTITEM(m, 0); PUTITEM(m, 1); PUTITEM(m, 2); PUTITEM(m, 3);
    }
    PUT(FA(st, k_mode));
    PUTREF(phase_value);
    if (cmd == Py_None) {
        for (int i = 0; i < 6; i++) PUTREF(NAN_OBJ);
    } else {
        PUT(FA(cmd, k_yaw_sp));
        PUT(FA(cmd, k_att_err));
        PUT(FA(cmd, k_T_c));
        tmp = FA(cmd, k_torque_norm);
        if (tmp == NULL) goto fail;
        if (tmp == Py_None) {
            Py_CLEAR(tmp);
            PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
        } else {
            tq = as_list(tmp);
            Py_CLEAR(tmp);
            if (tq == NULL) goto fail;
            if (PySequence_Size(tq) != 3) {
                PyErr_SetString(PyExc_ValueError, "torque_norm must have 3 items");
                goto fail;
            }
            PUTITEM(tq, 0); PUTITEM(tq, 1); PUTITEM(tq, 2);
        }
    }
    PUT(PyFloat_FromDouble((t_start - t_rx) * 1e3));
    PUT(PyFloat_FromDouble((t_sent - t_start) * 1e6));
    if (cmd == Py_None) {
        PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
    } else {
        if (PySequence_Size(exc) != 3) {
            PyErr_SetString(PyExc_ValueError, "the excitation must have 3 items");
            goto fail;
        }
        PUTITEM(exc, 0); PUTITEM(exc, 1); PUTITEM(exc, 2);
    }
#undef PUT
#undef PUTREF
#undef PUTITEM
    if (k != NCOL - 1) {
        PyErr_SetString(PyExc_SystemError, "row: wrong column count");
        goto fail;
    }
    row = PyTuple_New(NCOL);
    if (row == NULL) goto fail;
    for (int i = 0; i < NCOL; i++) PyTuple_SET_ITEM(row, i, items[i]);
    Py_DECREF(p);
    Py_DECREF(v);
    Py_DECREF(q);
    Py_DECREF(w);
    Py_DECREF(m);
    Py_XDECREF(pd);
    Py_XDECREF(ed);
    Py_XDECREF(tq);
    Py_XDECREF(wv);
    return row;
fail:
    for (int i = 0; i < NCOL; i++) Py_XDECREF(items[i]);
    Py_XDECREF(p);
    Py_XDECREF(v);
    Py_XDECREF(q);
    Py_XDECREF(w);
    Py_XDECREF(m);
    Py_XDECREF(tmp);
    Py_XDECREF(pd);
    Py_XDECREF(ed);
    Py_XDECREF(tq);
    Py_XDECREF(wv);
    return NULL;
}


/* ======================================================================================= Stepper
 *
 *   Stepper(runner, plan, transport, law, trajectory, experiment, idle, duration, max_tilt_cos,
 *           max_rate2, lo, hi, torque_mode, rate_frame)
 *   .step(s) -> None
 *
 * FlightRunner._on_state for the steady state of the experiment (offboard/flight/runner.py is the
 * reference; tests/test_native_stepper.py flies both and compares the logs bit for bit). A state
 * of that phase, inside the envelope, before the experiment's end, with no motion capture, goes
 * through the same operations in the same order as the reference: the flight times (s, rounded
 * to the ns as float.__round__(x, 9) does), the plan's setpoint (plan.trajectory(t_e)), the law
 * (controller.step, the compiled kernel), the finite check, the sequence's wake-up, the setpoint
 * (SET_ATTITUDE_TARGET built by Codec.rate_setpoint and sent on the link's socket, as
 * PymavlinkLink.send_rate_setpoint and _write do), the log row (row() above) and its append
 * (FlightLog.append_values). Anything else, before any state is changed, goes to the reference
 * itself (runner._on_state): the first state, another phase, a breach, the experiment's end.
 * The rare branches inside call the runner's own Python helpers (_fly_failed, _nonfinite,
 * _waits_hold, _log_failed, _early_tick), so they are the reference's.
 *
 * Units: vehicle times s, rates rad/s FRD, thrust normalized 0..1 (DESIGN.md).
 *
 * Why: once the read path, the law and the row were compiled, the runner's own step was about 550
 * of the 630 Python byte codes left per 250 Hz step (issue 16).
 */

#include <sys/socket.h>
#include <netinet/in.h>
#include <arpa/inet.h>
#include <time.h>
#include <pythread.h>

static PyObject *k_t0, *k_t_last, *k__t, *k_last_state, *k_last_rx, *k_mocap, *k__phase, *k_phase, *k_exp_t0,
    *k_nrow, *k_cmd, *k_cmd_p, *k_loop_thread, *k_command_answers, *k_acks_seen, *k_waits_live, *k_waits_hold,
    *k_wake, *k_set, *k_loop, *k_call_soon, *k_send_rate_setpoint, *k_send_torque_setpoint, *k_steps,
    *k_idle_torque, *k_idle_rates, *k_latency_probe, *k_append, *k_logging, *k_log, *k_status, *k_exc_now,
    *k_value_, *k_log_failed, *k_tick_due, *k_early_tick, *k_fly_failed, *k_nonfinite, *k_acquire, *k_release,
    *k_stamp_ms, *k_sock, *k_fd, *k_peer, *k_codec, *k_available, *k_mav, *k_signing, *k_secret_key,
    *k_target_system, *k_target_component, *k_stats, *k_tx_setpoints, *k_closed, *k_buf, *k_rows, *k_clock,
    *k_last_flush, *k_flush_interval, *k_flush, *k_dict, *k_write, *ONE, *NINE;
static PyObject *monotonic_fn; /* time.monotonic */
static PyObject *flightlog_append; /* FlightLog.append_values (the plain function), set by Stepper() */

/* time.perf_counter() / time.monotonic() on Linux: CLOCK_MONOTONIC as CPython converts it */
static double mono_now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    int64_t ns = (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
    if (ns % 1000000000 == 0) return (double)(ns / 1000000000);
    return (double)ns / 1e9;
}

/* float.__round__(x, 9) (roundn above) */
static PyObject *round9(double x) { return roundn(x, 9); }

typedef struct {
    PyObject_HEAD
    PyObject *runner, *rdict, *plan, *pdict, *tr, *tdict, *law, *traj, *experiment, *idle, *lo_o, *hi_o,
        *rate_frame, *fallback, *lock;
    double duration, tilt_cos, rate2, lo[3], hi[3];
    int torque_mode;
    /* the socket the setpoints go out on (PymavlinkLink._sock, AF_INET) and the peer's address */
    int sock_fd, sock_ok;
    PyObject *peer_obj;
    struct sockaddr_in peer_sa;
    long fast, slow; /* states taken here / handed to the reference */
} StepperObject;

/* d[key] (borrowed) or NULL with an AttributeError */
static PyObject *dg(PyObject *d, PyObject *key)
{
    PyObject *v = PyDict_GetItemWithError(d, key);
    if (v == NULL && !PyErr_Occurred()) PyErr_SetObject(PyExc_AttributeError, key);
    return v;
}

static int as_double(PyObject *o, double *out)
{
    *out = PyFloat_AsDouble(o);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int call_lock(StepperObject *self, PyObject *name)
{
    PyObject *a[1] = {self->lock};
    PyObject *r = PyObject_VectorcallMethod(name, a, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
    if (r == NULL) return -1;
    Py_DECREF(r);
    return 0;
}

/* release the lock keeping the exception being raised, if any */
static void release_keep(StepperObject *self)
{
    PyObject *et, *ev, *tb;
    PyErr_Fetch(&et, &ev, &tb);
    if (call_lock(self, k_release) < 0) {
        if (et != NULL) PyErr_Clear();
        else return;
    }
    if (et != NULL) PyErr_Restore(et, ev, tb);
}

/* runner.<name>(args...) */
static PyObject *rcall(StepperObject *self, PyObject *name, PyObject *arg)
{
    PyObject *a[2] = {self->runner, arg};
    return PyObject_VectorcallMethod(name, a, (arg ? 2 : 1) | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
}

/* obj.attr += 1 */
static int incr_attr(PyObject *obj, PyObject *name)
{
    PyObject *old = PyObject_GetAttr(obj, name);
    if (old == NULL) return -1;
    PyObject *nv = PyNumber_Add(old, ONE);
    Py_DECREF(old);
    if (nv == NULL) return -1;
    int rc = PyObject_SetAttr(obj, name, nv);
    Py_DECREF(nv);
    return rc;
}

static int dincr(PyObject *d, PyObject *key)
{
    PyObject *old = dg(d, key);
    if (old == NULL) return -1;
    PyObject *nv = PyNumber_Add(old, ONE);
    if (nv == NULL) return -1;
    int rc = PyDict_SetItem(d, key, nv);
    Py_DECREF(nv);
    return rc;
}

/* PymavlinkLink.send_rate_setpoint(w_v, thrust, stamp_ms) in C when the link sends on an AF_INET UDP
 * socket with the compiled codec and no signing (its first branch), and _write's sendto; 1 if sent
 * here, 0 if the link's own method must send it, -1 on error. */
static int direct_rate(StepperObject *self, PyObject *wv, PyObject *th, PyObject *stamp)
{
    if (self->rate_frame == Py_None) return 0;
    PyObject *td = self->tdict;
    /* the link's own send when the instance has one of its own (a test's or a bench's wrapper) */
    if (PyDict_GetItemWithError(td, k_send_rate_setpoint) != NULL || PyDict_GetItemWithError(td, k_write) != NULL)
        return 0;
    if (PyErr_Occurred()) return -1;
    PyObject *sock = PyDict_GetItemWithError(td, k_sock);
    if (sock == NULL || sock == Py_None) return PyErr_Occurred() ? -1 : 0;
    PyObject *codec = dg(td, k_codec);
    if (codec == NULL) return -1;
    PyObject *av = PyObject_GetAttr(codec, k_available);
    if (av == NULL) return -1;
    int ok = PyObject_IsTrue(av);
    Py_DECREF(av);
    if (ok <= 0) return ok;
    PyObject *mav = dg(td, k_mav);
    if (mav == NULL) return -1;
    PyObject *sg = PyObject_GetAttr(mav, k_signing);
    PyObject *key = sg ? PyObject_GetAttr(sg, k_secret_key) : NULL;
    Py_XDECREF(sg);
    if (key == NULL) return -1;
    Py_DECREF(key);
    if (key != Py_None) return 0;
    PyObject *fdo = dg(td, k_fd);
    if (fdo == NULL) return -1;
    long fd = PyLong_AsLong(fdo);
    if (fd == -1 && PyErr_Occurred()) return -1;
    if (fd != self->sock_fd) {
        struct sockaddr_storage ss;
        socklen_t sl = sizeof ss;
        self->sock_fd = (int)fd;
        self->sock_ok = getsockname((int)fd, (struct sockaddr *)&ss, &sl) == 0 && ss.ss_family == AF_INET;
    }
    if (!self->sock_ok) return 0;
    PyObject *tsys = dg(td, k_target_system), *tcomp = tsys ? dg(td, k_target_component) : NULL;
    if (tcomp == NULL) return -1;
    PyObject *a[5] = {stamp, wv, th, tsys, tcomp};
    PyObject *frame = PyObject_Vectorcall(self->rate_frame, a, 5, NULL);
    if (frame == NULL) return -1;
    if (!PyBytes_Check(frame)) {
        Py_DECREF(frame);
        PyErr_SetString(PyExc_TypeError, "rate_setpoint must return bytes");
        return -1;
    }
    PyObject *peer = PyDict_GetItemWithError(td, k_peer);
    if (peer == NULL && PyErr_Occurred()) {
        Py_DECREF(frame);
        return -1;
    }
    if (peer != NULL && peer != Py_None) { /* udpin: nobody to talk to until the vehicle's first packet */
        if (peer != self->peer_obj) {
            /* (host, port): an IPv4 address in dotted form, as the link stores it */
            const char *host = NULL;
            long port = -1;
            if (PyTuple_Check(peer) && PyTuple_GET_SIZE(peer) >= 2 && PyUnicode_Check(PyTuple_GET_ITEM(peer, 0))) {
                host = PyUnicode_AsUTF8(PyTuple_GET_ITEM(peer, 0));
                port = PyLong_AsLong(PyTuple_GET_ITEM(peer, 1));
                if (port == -1 && PyErr_Occurred()) PyErr_Clear();
            }
            memset(&self->peer_sa, 0, sizeof self->peer_sa);
            self->peer_sa.sin_family = AF_INET;
            if (host == NULL || port < 0 || port > 65535 || inet_pton(AF_INET, host, &self->peer_sa.sin_addr) != 1) {
                PyErr_Clear();
                Py_DECREF(frame);
                return 0; /* not a numeric IPv4 peer: the link's own sendto */
            }
            self->peer_sa.sin_port = htons((uint16_t)port);
            Py_INCREF(peer);
            Py_XSETREF(self->peer_obj, peer);
        }
        /* errors dropped as _write drops them (a full buffer, an ICMP unreachable) */
        (void)sendto((int)fd, PyBytes_AS_STRING(frame), (size_t)PyBytes_GET_SIZE(frame), MSG_DONTWAIT,
                     (struct sockaddr *)&self->peer_sa, sizeof self->peer_sa);
    }
    Py_DECREF(frame);
    PyObject *stats = dg(td, k_stats);
    if (stats == NULL || incr_attr(stats, k_tx_setpoints) < 0) return -1;
    return 1;
}

/* FlightLog.append_values's body on the log's __dict__ ``ld`` */
static int log_append_own(PyObject *ld, PyObject *log, PyObject *row)
{
    PyObject *closed = dg(ld, k_closed);
    if (closed == NULL) return -1;
    int c = PyObject_IsTrue(closed);
    if (c < 0) return -1;
    if (c) {
        PyErr_SetString(PyExc_ValueError, "the log is closed");
        return -1;
    }
    PyObject *buf = dg(ld, k_buf);
    if (buf == NULL) return -1;
    if (PyList_CheckExact(buf)) {
        if (PyList_Append(buf, row) < 0) return -1;
    } else {
        PyObject *r = PyObject_CallMethodOneArg(buf, k_append, row);
        if (r == NULL) return -1;
        Py_DECREF(r);
    }
    if (dincr(ld, k_rows) < 0) return -1;
    double now = mono_now(), last, iv;
    PyObject *lf = dg(ld, k_last_flush), *fi = lf ? dg(ld, k_flush_interval) : NULL;
    if (fi == NULL || as_double(lf, &last) < 0 || as_double(fi, &iv) < 0) return -1;
    if (now - last >= iv) {
        PyObject *a[1] = {log};
        PyObject *r = PyObject_VectorcallMethod(k_flush, a, 1 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (r == NULL) return -1;
        Py_DECREF(r);
    }
    return 0;
}

/* FlightLog.append_values(row) for a FlightLog whose method and clock are the class's and
 * time.monotonic; else the method itself */
static int log_append(PyObject *log, PyObject *row)
{
    PyObject *m = PyObject_GetAttr((PyObject *)Py_TYPE(log), k_append);
    if (m == NULL) return -1;
    int own = m == flightlog_append;
    Py_DECREF(m);
    PyObject *ld = own ? PyObject_GetAttr(log, k_dict) : NULL;
    if (ld == NULL && PyErr_Occurred()) PyErr_Clear(); /* no __dict__: the method */
    if (ld != NULL && !PyDict_CheckExact(ld)) Py_CLEAR(ld);
    PyObject *clock = ld ? PyDict_GetItemWithError(ld, k_clock) : NULL;
    if (clock == NULL || clock != monotonic_fn) {
        Py_XDECREF(ld);
        if (PyErr_Occurred()) return -1;
        PyObject *a[2] = {log, row};
        PyObject *r = PyObject_VectorcallMethod(k_append, a, 2 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
        if (r == NULL) return -1;
        Py_DECREF(r);
        return 0;
    }
    int rc = log_append_own(ld, log, row);
    Py_DECREF(ld);
    return rc;
}

static int in_set(PyObject *set, PyObject *x) { return PySet_Contains(set, x); }

static PyObject *Stepper_step(StepperObject *self, PyObject *s)
{
    double t_start = mono_now();
    PyObject *rd = self->rdict, *pd = self->pdict;
    if (call_lock(self, k_acquire) < 0) return NULL;
    PyObject *s_t = NULL, *s_p = NULL, *s_q = NULL, *s_w = NULL, *s_trx = NULL, *s_stamp = NULL;
    PyObject *te_o = NULL, *dt_o = NULL, *t_o = NULL, *sp = NULL, *cmd = NULL, *row = NULL;
    PyObject *wv = NULL, *thr = NULL, *tq = NULL;
    PyObject *ret = NULL;

    /* ---- the steady state of the experiment, or the reference (nothing changed yet) */
    PyObject *t0 = PyDict_GetItemWithError(rd, k_t0), *tl = t0 ? PyDict_GetItemWithError(rd, k_t_last) : NULL;
    PyObject *mocap = tl ? PyDict_GetItemWithError(rd, k_mocap) : NULL;
    PyObject *ph = mocap ? PyDict_GetItemWithError(rd, k__phase) : NULL;
    PyObject *pph = ph ? PyDict_GetItemWithError(pd, k_phase) : NULL;
    PyObject *nrow = pph ? PyDict_GetItemWithError(rd, k_nrow) : NULL;
    if (nrow == NULL) {
        if (PyErr_Occurred()) goto error;
        goto reference;
    }
    if (t0 == Py_None || mocap != Py_None || ph != self->experiment || pph != self->experiment || nrow == Py_None)
        goto reference;
    s_t = FA(s, k_t);
    s_p = s_t ? FA(s, k_p) : NULL;
    s_q = s_p ? FA(s, k_q) : NULL;
    s_w = s_q ? FA(s, k_w) : NULL;
    if (s_w == NULL) goto error;
    double st, t0d, tld, exp_t0;
    if (as_double(s_t, &st) < 0 || as_double(t0, &t0d) < 0 || as_double(tl, &tld) < 0) goto error;
    PyObject *e0 = dg(pd, k_exp_t0);
    if (e0 == NULL || as_double(e0, &exp_t0) < 0) goto error;
    {
        double p[3], q[4], w[3];
        if (vec_d(s_p, 3, p) < 0 || vec_d(s_q, 4, q) < 0 || vec_d(s_w, 3, w) < 0) goto error;
        /* envelope_breach's fast exit (inside() above) */
        if (!within(p, q, w, self->tilt_cos, self->rate2, self->lo, self->hi)) goto reference;
    }
    /* FlightPlan.update, EXPERIMENT: te = round(t - exp_t0, 9); the end goes to the reference */
    te_o = round9(st - exp_t0);
    if (te_o == NULL) goto error;
    if (PyFloat_AS_DOUBLE(te_o) >= self->duration) goto reference;

    /* ---- the reference's operations, in its order */
    self->fast++;
    dt_o = round9(st - tld);
    t_o = dt_o ? round9(st - t0d) : NULL;
    if (t_o == NULL) goto error;
    s_trx = FA(s, k_t_rx);
    s_stamp = s_trx ? FA(s, k_stamp_ms) : NULL;
    if (s_stamp == NULL) goto error;
    if (PyDict_SetItem(rd, k_t_last, s_t) < 0 || PyDict_SetItem(rd, k__t, t_o) < 0 ||
        PyDict_SetItem(rd, k_last_state, s) < 0 || PyDict_SetItem(rd, k_last_rx, s_trx) < 0)
        goto error;
    /* _fly: the plan's setpoint, one controller step */
    sp = PyObject_CallOneArg(self->traj, te_o);
    if (sp != NULL) {
        PyObject *a[4] = {s, sp, dt_o, Py_None};
        cmd = PyObject_Vectorcall(self->law, a, 4, NULL);
    }
    if (cmd == NULL) {
        if (!PyErr_ExceptionMatches(PyExc_Exception)) goto error;
        PyObject *et, *ev, *tb;
        PyErr_Fetch(&et, &ev, &tb);
        PyErr_NormalizeException(&et, &ev, &tb);
        if (tb != NULL && ev != NULL) PyException_SetTraceback(ev, tb);
        Py_XDECREF(et);
        Py_XDECREF(tb);
        PyObject *r = rcall(self, k_fly_failed, ev ? ev : Py_None);
        Py_XDECREF(ev);
        if (r == NULL) goto error;
        Py_DECREF(r);
        cmd = Py_NewRef(Py_None);
    } else {
        if (PyDict_SetItem(rd, k_cmd, cmd) < 0 || PyDict_SetItem(rd, k_cmd_p, s_p) < 0) goto error;
        /* one sum catches NaN and inf anywhere in the command */
        wv = FA(cmd, k_w_v_floats);
        thr = wv ? FA(cmd, k_thrust_norm) : NULL;
        if (thr == NULL) goto error;
        double w3[3], x;
        if (as_double(thr, &x) < 0 || vec_d(wv, 3, w3) < 0) goto error;
        x = x + w3[0] + w3[1] + w3[2];
        if (self->torque_mode) {
            tq = FA(cmd, k_torque_norm);
            if (tq == NULL) goto error;
            if (tq != Py_None) {
                double t3[3];
                if (vec_d(tq, 3, t3) < 0) goto error;
                x += t3[0] + t3[1] + t3[2];
            }
        }
        if (x - x != 0.0) {
            PyObject *r = rcall(self, k_nonfinite, cmd);
            if (r == NULL) goto error;
            Py_DECREF(r);
            Py_SETREF(cmd, Py_NewRef(Py_None));
        }
    }
    PyObject *phase = dg(rd, k__phase);
    if (phase == NULL) goto error;
    Py_INCREF(phase);
    /* the flight sequence reacts first (see the reference) */
    int defer = 0;
    {
        PyObject *lt = dg(rd, k_loop_thread);
        if (lt == NULL) goto error_phase;
        if (PyLong_Check(lt) && PyLong_AsUnsignedLong(lt) == PyThread_get_thread_ident()) {
            PyObject *acks = PyObject_GetAttr(self->tr, k_command_answers);
            if (acks == NULL) goto error_phase;
            PyObject *seen = dg(rd, k_acks_seen);
            int ne = seen ? PyObject_RichCompareBool(acks, seen, Py_NE) : -1;
            if (ne > 0 && PyDict_SetItem(rd, k_acks_seen, acks) < 0) ne = -1;
            Py_DECREF(acks);
            if (ne < 0) goto error_phase;
            if (ne) defer = 1;
            PyObject *waiting = dg(rd, k_waits_live);
            if (waiting == NULL) goto error_phase;
            int any = PyObject_IsTrue(waiting);
            if (any < 0) goto error_phase;
            if (any) {
                PyObject *r = rcall(self, k_waits_hold, NULL);
                int hold = r ? PyObject_IsTrue(r) : -1;
                Py_XDECREF(r);
                if (hold < 0) goto error_phase;
                if (hold) {
                    PyObject *wake = dg(rd, k_wake);
                    PyObject *r2 = wake ? PyObject_CallMethodNoArgs(wake, k_set) : NULL;
                    if (r2 == NULL) goto error_phase;
                    Py_DECREF(r2);
                    defer = 1;
                }
            }
        } else if (PyErr_Occurred()) {
            goto error_phase;
        }
    }
    {
        PyObject *fn_name = NULL, *a1 = NULL, *a2 = NULL;
        int idle = in_set(self->idle, phase);
        if (idle < 0) goto error_phase;
        if (cmd != Py_None) {
            if (self->torque_mode) {
                if (tq == NULL && (tq = FA(cmd, k_torque_norm)) == NULL) goto error_phase;
                fn_name = k_send_torque_setpoint;
                a1 = tq;
            } else {
                fn_name = k_send_rate_setpoint;
                a1 = wv;
            }
            a2 = thr;
            Py_INCREF(a1);
            Py_INCREF(a2);
            if (dincr(rd, k_steps) < 0) goto error_args;
        } else if (idle) {
            fn_name = self->torque_mode ? k_send_torque_setpoint : k_send_rate_setpoint;
            a1 = dg(rd, self->torque_mode ? k_idle_torque : k_idle_rates);
            if (a1 == NULL) goto error_phase;
            Py_INCREF(a1);
            a2 = PyFloat_FromDouble(0.0);
            if (a2 == NULL) goto error_args;
        }
        if (fn_name != NULL) {
            int done = 0;
            if (defer) {
                PyObject *loop = dg(rd, k_loop);
                PyObject *fn = loop ? PyObject_GetAttr(self->tr, fn_name) : NULL;
                if (fn == NULL) goto error_args;
                PyObject *a[5] = {loop, fn, a1, a2, s_stamp};
                PyObject *r = PyObject_VectorcallMethod(k_call_soon, a, 5 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
                Py_DECREF(fn);
                if (r == NULL) goto error_args;
                Py_DECREF(r);
                done = 1;
            } else if (fn_name == k_send_rate_setpoint) {
                done = direct_rate(self, a1, a2, s_stamp);
                if (done < 0) goto error_args;
            }
            if (!done) {
                PyObject *a[4] = {self->tr, a1, a2, s_stamp};
                PyObject *r = PyObject_VectorcallMethod(fn_name, a, 4 | PY_VECTORCALL_ARGUMENTS_OFFSET, NULL);
                if (r == NULL) goto error_args;
                Py_DECREF(r);
            }
            Py_DECREF(a1);
            Py_DECREF(a2);
        }
        if (0) {
        error_args:
            Py_XDECREF(a1);
            Py_XDECREF(a2);
            goto error_phase;
        }
        double t_sent = mono_now();
        PyObject *lp = dg(rd, k_latency_probe);
        if (lp == NULL) goto error_phase;
        if (lp != Py_None && (cmd != Py_None || idle)) {
            PyObject *dtx = PyFloat_FromDouble(t_sent - PyFloat_AsDouble(s_trx));
            PyObject *r = dtx ? PyObject_CallMethodOneArg(lp, k_append, dtx) : NULL;
            Py_XDECREF(dtx);
            if (r == NULL) goto error_phase;
            Py_DECREF(r);
        }
        PyObject *logging = dg(rd, k_logging);
        int lg = logging ? PyObject_IsTrue(logging) : -1;
        if (lg < 0) goto error_phase;
        if (lg) {
            PyObject *status = PyObject_GetAttr(self->tr, k_status);
            PyObject *value = status ? PyObject_GetAttr(phase, k_value_) : NULL;
            PyObject *ts = value ? PyFloat_FromDouble(t_start) : NULL;
            PyObject *tse = ts ? PyFloat_FromDouble(t_sent) : NULL;
            PyObject *exc_now = tse ? dg(rd, k_exc_now) : NULL;
            PyObject *log = exc_now ? dg(rd, k_log) : NULL;
            if (log != NULL) {
                PyObject *a[9] = {t_o, s, cmd, value, idle ? Py_True : Py_False, status, ts, tse, exc_now};
                if (nrow != Py_None) row = step_row(NULL, a, 9);
            }
            Py_XDECREF(status);
            Py_XDECREF(value);
            Py_XDECREF(ts);
            Py_XDECREF(tse);
            if (row == NULL) goto error_phase;
            if (log_append(log, row) < 0) {
                if (!PyErr_ExceptionMatches(PyExc_OSError)) goto error_phase;
                PyObject *et, *ev, *tb;
                PyErr_Fetch(&et, &ev, &tb);
                PyErr_NormalizeException(&et, &ev, &tb);
                Py_XDECREF(et);
                Py_XDECREF(tb);
                PyObject *r = rcall(self, k_log_failed, ev ? ev : Py_None);
                Py_XDECREF(ev);
                if (r == NULL) goto error_phase;
                Py_DECREF(r);
            }
        }
    }
    Py_DECREF(phase);
    if (call_lock(self, k_release) < 0) goto error_unlocked;
    {
        PyObject *due = dg(rd, k_tick_due);
        double dued;
        if (due == NULL || as_double(due, &dued) < 0) goto error_unlocked;
        if (t_start >= dued) {
            PyObject *r = rcall(self, k_early_tick, NULL);
            if (r == NULL) goto error_unlocked;
            Py_DECREF(r);
        }
    }
    ret = Py_NewRef(Py_None);
    goto done;

reference:
    self->slow++;
    if (call_lock(self, k_release) < 0) goto error_unlocked;
    ret = PyObject_CallOneArg(self->fallback, s);
    goto done;
error_phase:
    Py_DECREF(phase);
error:
    release_keep(self);
error_unlocked:
    ret = NULL;
done:
    Py_XDECREF(s_t);
    Py_XDECREF(s_p);
    Py_XDECREF(s_q);
    Py_XDECREF(s_w);
    Py_XDECREF(s_trx);
    Py_XDECREF(s_stamp);
    Py_XDECREF(te_o);
    Py_XDECREF(dt_o);
    Py_XDECREF(t_o);
    Py_XDECREF(sp);
    Py_XDECREF(cmd);
    Py_XDECREF(row);
    Py_XDECREF(wv);
    Py_XDECREF(thr);
    Py_XDECREF(tq);
    return ret;
}

static PyObject *instance_dict(PyObject *o)
{
    PyObject *d = PyObject_GetAttr(o, k_dict);
    if (d != NULL && !PyDict_CheckExact(d)) {
        Py_DECREF(d);
        PyErr_SetString(PyExc_TypeError, "Stepper: the runner, plan and transport need a plain __dict__");
        return NULL;
    }
    return d;
}

static int Stepper_init(StepperObject *self, PyObject *args, PyObject *kw)
{
    static char *kwlist[] = {"runner", "plan", "transport", "law", "trajectory", "experiment", "idle", "duration",
                             "max_tilt_cos", "max_rate2", "lo", "hi", "torque_mode", "rate_frame", "append_values",
                             NULL};
    PyObject *runner, *plan, *tr, *law, *traj, *exp, *idle, *lo, *hi, *rf, *app;
    double duration, tilt_cos, rate2;
    int torque;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "OOOOOOOdddOOpOO", kwlist, &runner, &plan, &tr, &law, &traj, &exp,
                                     &idle, &duration, &tilt_cos, &rate2, &lo, &hi, &torque, &rf, &app))
        return -1;
    if (!PyFrozenSet_Check(idle)) {
        PyErr_SetString(PyExc_TypeError, "Stepper: idle must be a frozenset");
        return -1;
    }
    double l[3], h[3];
    if (vec_d(lo, 3, l) < 0 || vec_d(hi, 3, h) < 0) return -1;
    PyObject *rdict = instance_dict(runner), *pdict = rdict ? instance_dict(plan) : NULL;
    PyObject *tdict = pdict ? instance_dict(tr) : NULL;
    PyObject *fallback = tdict ? PyObject_GetAttrString(runner, "_on_state") : NULL;
    PyObject *lock = fallback ? PyObject_GetAttrString(runner, "_lock") : NULL;
    if (lock == NULL) {
        Py_XDECREF(rdict);
        Py_XDECREF(pdict);
        Py_XDECREF(tdict);
        Py_XDECREF(fallback);
        return -1;
    }
    Py_XSETREF(self->rdict, rdict);
    Py_XSETREF(self->pdict, pdict);
    Py_XSETREF(self->tdict, tdict);
    Py_XSETREF(self->fallback, fallback);
    Py_XSETREF(self->lock, lock);
    Py_XSETREF(self->runner, Py_NewRef(runner));
    Py_XSETREF(self->plan, Py_NewRef(plan));
    Py_XSETREF(self->tr, Py_NewRef(tr));
    Py_XSETREF(self->law, Py_NewRef(law));
    Py_XSETREF(self->traj, Py_NewRef(traj));
    Py_XSETREF(self->experiment, Py_NewRef(exp));
    Py_XSETREF(self->idle, Py_NewRef(idle));
    Py_XSETREF(self->lo_o, Py_NewRef(lo));
    Py_XSETREF(self->hi_o, Py_NewRef(hi));
    Py_XSETREF(self->rate_frame, Py_NewRef(rf));
    if (flightlog_append == NULL) flightlog_append = Py_NewRef(app);
    self->duration = duration;
    self->tilt_cos = tilt_cos;
    self->rate2 = rate2;
    for (int i = 0; i < 3; i++) {
        self->lo[i] = l[i];
        self->hi[i] = h[i];
    }
    self->torque_mode = torque;
    self->sock_fd = -1;
    self->sock_ok = 0;
    return 0;
}

static int Stepper_traverse(StepperObject *self, visitproc visit, void *arg)
{
    Py_VISIT(self->runner); Py_VISIT(self->rdict); Py_VISIT(self->plan); Py_VISIT(self->pdict);
    Py_VISIT(self->tr); Py_VISIT(self->tdict); Py_VISIT(self->law); Py_VISIT(self->traj);
    Py_VISIT(self->experiment); Py_VISIT(self->idle); Py_VISIT(self->lo_o); Py_VISIT(self->hi_o);
    Py_VISIT(self->rate_frame); Py_VISIT(self->fallback); Py_VISIT(self->lock); Py_VISIT(self->peer_obj);
    return 0;
}

static int Stepper_clear(StepperObject *self)
{
    Py_CLEAR(self->runner); Py_CLEAR(self->rdict); Py_CLEAR(self->plan); Py_CLEAR(self->pdict);
    Py_CLEAR(self->tr); Py_CLEAR(self->tdict); Py_CLEAR(self->law); Py_CLEAR(self->traj);
    Py_CLEAR(self->experiment); Py_CLEAR(self->idle); Py_CLEAR(self->lo_o); Py_CLEAR(self->hi_o);
    Py_CLEAR(self->rate_frame); Py_CLEAR(self->fallback); Py_CLEAR(self->lock); Py_CLEAR(self->peer_obj);
    return 0;
}

static void Stepper_dealloc(StepperObject *self)
{
    PyObject_GC_UnTrack(self);
    Stepper_clear(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Stepper_counts(StepperObject *self, PyObject *unused)
{
    return Py_BuildValue("(ll)", self->fast, self->slow);
}

static PyObject *Stepper_round(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "round_(x, ndigits)");
        return NULL;
    }
    double d = PyFloat_AsDouble(args[0]);
    if (d == -1.0 && PyErr_Occurred()) return NULL;
    long nd = PyLong_AsLong(args[1]);
    if (nd == -1 && PyErr_Occurred()) return NULL;
    if (nd != 6 && nd != 9) {
        PyErr_SetString(PyExc_ValueError, "ndigits must be 6 or 9");
        return NULL;
    }
    return roundn(d, (int)nd);
}

static PyMethodDef Stepper_methods[] = {
    {"step", (PyCFunction)Stepper_step, METH_O, "step(s): FlightRunner._on_state(s) (the steady state compiled)."},
    {"counts", (PyCFunction)Stepper_counts, METH_NOARGS,
     "counts() -> (states stepped here, states handed to runner._on_state)."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject StepperType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "offboard.native._step.Stepper",
    .tp_basicsize = sizeof(StepperObject),
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_HAVE_GC,
    .tp_doc = "FlightRunner._on_state with the experiment's steady state compiled (see step.c).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Stepper_init,
    .tp_dealloc = (destructor)Stepper_dealloc,
    .tp_traverse = (traverseproc)Stepper_traverse,
    .tp_clear = (inquiry)Stepper_clear,
    .tp_methods = Stepper_methods,
};

static PyMethodDef module_methods[] = {
    {"inside", (PyCFunction)(void (*)(void))step_inside, METH_FASTCALL,
     "inside(p, q, w, max_tilt_cos, max_rate2, lo, hi): the state within tilt, rate and the geofence box."},
    {"row", (PyCFunction)(void (*)(void))step_row, METH_FASTCALL,
     "row(t, s, cmd, phase_value, idle, status, t_start, t_sent, exc_now): FlightRunner._row."},
    {"round_", (PyCFunction)(void (*)(void))Stepper_round, METH_FASTCALL,
     "round_(x, ndigits): round(x, ndigits) for ndigits 6 or 9, as row() and the Stepper compute it."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef step_module = {
    PyModuleDef_HEAD_INIT, "_step", "Compiled per-step glue of the flight runner (reference: offboard/flight/runner.py).",
    -1, module_methods};

PyMODINIT_FUNC PyInit__step(void)
{
#define I(var, s) if ((var = PyUnicode_InternFromString(s)) == NULL) return NULL
    I(k_p, "p"); I(k_v, "v"); I(k_q, "q"); I(k_w, "w"); I(k_t, "t"); I(k_t_rx, "t_rx"); I(k_motors, "motors");
    I(k_motors_vehicle_t, "motors_vehicle_t"); I(k_mode, "mode"); I(k_p_d, "p_d"); I(k_euler_d, "euler_d");
    I(k_torque_norm, "torque_norm"); I(k_w_v_floats, "w_v_floats"); I(k_thrust_norm, "thrust_norm");
    I(k_yaw_sp, "yaw_sp"); I(k_att_err, "att_err"); I(k_T_c, "T_c"); I(k_tolist, "tolist"); I(k_round, "__round__");
    I(k_t0, "_t0"); I(k_t_last, "_t_last"); I(k__t, "_t"); I(k_last_state, "_last_state"); I(k_last_rx, "_last_rx");
    I(k_mocap, "_mocap"); I(k__phase, "_phase"); I(k_phase, "phase"); I(k_exp_t0, "exp_t0"); I(k_nrow, "_nrow");
    I(k_cmd, "_cmd"); I(k_cmd_p, "_cmd_p"); I(k_loop_thread, "_loop_thread"); I(k_command_answers, "command_answers");
    I(k_acks_seen, "_acks_seen"); I(k_waits_live, "_waits_live"); I(k_waits_hold, "_waits_hold"); I(k_wake, "_wake");
    I(k_set, "set"); I(k_loop, "_loop"); I(k_call_soon, "call_soon"); I(k_send_rate_setpoint, "send_rate_setpoint");
    I(k_send_torque_setpoint, "send_torque_setpoint"); I(k_steps, "_steps"); I(k_idle_torque, "_idle_torque");
    I(k_idle_rates, "_idle_rates"); I(k_latency_probe, "latency_probe"); I(k_append, "append_values");
    I(k_logging, "_logging"); I(k_log, "log"); I(k_status, "status"); I(k_exc_now, "_exc_now"); I(k_value_, "_value_");
    I(k_log_failed, "_log_failed"); I(k_tick_due, "_tick_due"); I(k_early_tick, "_early_tick");
    I(k_fly_failed, "_fly_failed"); I(k_nonfinite, "_nonfinite"); I(k_acquire, "acquire"); I(k_release, "release");
    I(k_stamp_ms, "stamp_ms"); I(k_sock, "_sock"); I(k_fd, "_fd"); I(k_peer, "_peer"); I(k_codec, "codec");
    I(k_available, "available"); I(k_mav, "mav"); I(k_signing, "signing"); I(k_secret_key, "secret_key");
    I(k_target_system, "target_system"); I(k_target_component, "target_component"); I(k_stats, "stats");
    I(k_tx_setpoints, "tx_setpoints"); I(k_closed, "_closed"); I(k_buf, "_buf"); I(k_rows, "rows");
    I(k_clock, "_clock"); I(k_last_flush, "_last_flush"); I(k_flush_interval, "flush_interval"); I(k_flush, "flush");
    I(k_dict, "__dict__"); I(k_write, "_write");
#undef I
    k_round_ = k_round;
    NAN_OBJ = PyFloat_FromDouble(Py_NAN);
    ZERO_OBJ = PyFloat_FromDouble(0.0);
    SIX = PyLong_FromLong(6);
    ONE = PyLong_FromLong(1);
    NINE = PyLong_FromLong(9);
    if (NAN_OBJ == NULL || ZERO_OBJ == NULL || SIX == NULL || ONE == NULL || NINE == NULL) return NULL;
    PyObject *time_mod = PyImport_ImportModule("time");
    if (time_mod == NULL) return NULL;
    monotonic_fn = PyObject_GetAttrString(time_mod, "monotonic");
    Py_DECREF(time_mod);
    if (monotonic_fn == NULL) return NULL;
    if (PyType_Ready(&StepperType) < 0) return NULL;
    PyObject *m = PyModule_Create(&step_module);
    if (m == NULL) return NULL;
    Py_INCREF(&StepperType);
    if (PyModule_AddObject(m, "Stepper", (PyObject *)&StepperType) < 0) {
        Py_DECREF(&StepperType);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
