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
    double qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    double n2 = qw * qw + qx * qx + qy * qy + qz * qz;
    double r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / (n2 != 0.0 ? n2 : 1.0);
    if (r22 < tilt_cos) Py_RETURN_FALSE;
    double w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    if (w2 > rate2) Py_RETURN_FALSE;
    for (int i = 0; i < 3; i++)
        if (!(lo[i] <= p[i] && p[i] <= hi[i])) Py_RETURN_FALSE;
    Py_RETURN_TRUE;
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
    p = PyObject_GetAttr(s, k_p);
    v = p ? PyObject_GetAttr(s, k_v) : NULL;
    q = v ? PyObject_GetAttr(s, k_q) : NULL;
    w = q ? PyObject_GetAttr(s, k_w) : NULL;
    if (w == NULL) goto fail;
    double roll, pitch, yaw;
    if (quat_to_euler(q, &roll, &pitch, &yaw) < 0) goto fail;
    m = PyObject_GetAttr(st, k_motors);
    if (m == NULL) goto fail;
    /* mt = round((s.t - st.motors_vehicle_t) * 1e3, 6) */
    double st_t, mvt;
    tmp = PyObject_GetAttr(s, k_t);
    if (tmp == NULL) goto fail;
    st_t = PyFloat_AsDouble(tmp);
    Py_CLEAR(tmp);
    if (st_t == -1.0 && PyErr_Occurred()) goto fail;
    tmp = PyObject_GetAttr(st, k_motors_vehicle_t);
    if (tmp == NULL) goto fail;
    mvt = PyFloat_AsDouble(tmp);
    Py_CLEAR(tmp);
    if (mvt == -1.0 && PyErr_Occurred()) goto fail;
    tmp = PyFloat_FromDouble((st_t - mvt) * 1e3);
    if (tmp == NULL) goto fail;
    PyObject *mt = PyObject_CallMethodOneArg(tmp, k_round, SIX);
    Py_CLEAR(tmp);
    if (mt == NULL) goto fail;
    items[NCOL - 1] = mt;
    tmp = PyObject_GetAttr(s, k_t_rx);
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
        tmp = PyObject_GetAttr(cmd, k_p_d);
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
        ed = PyObject_GetAttr(cmd, k_euler_d);
        if (ed == NULL) goto fail;
        PUTITEM(ed, 0); PUTITEM(ed, 1); PUTITEM(ed, 2);
    }
    PUTITEM(w, 0); PUTITEM(w, 1); PUTITEM(w, 2);
    if (cmd == Py_None) {
        PUTREF(NAN_OBJ); PUTREF(NAN_OBJ); PUTREF(NAN_OBJ);
        PUTREF(idle ? ZERO_OBJ : NAN_OBJ);
    } else {
        wv = PyObject_GetAttr(cmd, k_w_v_floats);
        if (wv == NULL) goto fail;
        if (PySequence_Size(wv) != 3) {
            PyErr_SetString(PyExc_ValueError, "w_v_floats must have 3 items");
            goto fail;
        }
        PUTITEM(wv, 0); PUTITEM(wv, 1); PUTITEM(wv, 2);
        PUT(PyObject_GetAttr(cmd, k_thrust_norm));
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
    PUT(PyObject_GetAttr(st, k_mode));
    PUTREF(phase_value);
    if (cmd == Py_None) {
        for (int i = 0; i < 6; i++) PUTREF(NAN_OBJ);
    } else {
        PUT(PyObject_GetAttr(cmd, k_yaw_sp));
        PUT(PyObject_GetAttr(cmd, k_att_err));
        PUT(PyObject_GetAttr(cmd, k_T_c));
        tmp = PyObject_GetAttr(cmd, k_torque_norm);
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

static PyMethodDef module_methods[] = {
    {"inside", (PyCFunction)(void (*)(void))step_inside, METH_FASTCALL,
     "inside(p, q, w, max_tilt_cos, max_rate2, lo, hi): the state within tilt, rate and the geofence box."},
    {"row", (PyCFunction)(void (*)(void))step_row, METH_FASTCALL,
     "row(t, s, cmd, phase_value, idle, status, t_start, t_sent, exc_now): FlightRunner._row."},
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
#undef I
    NAN_OBJ = PyFloat_FromDouble(Py_NAN);
    ZERO_OBJ = PyFloat_FromDouble(0.0);
    SIX = PyLong_FromLong(6);
    if (NAN_OBJ == NULL || ZERO_OBJ == NULL || SIX == NULL) return NULL;
    return PyModule_Create(&step_module);
}
