/* The 1 kHz physics step compiled: Multirotor._substep and SimulatedPX4.step's rate loop.
 *
 * Reference (pure Python, the same arithmetic in the same order, so the results are equal bit
 * for bit under -ffp-contract=off; tests/test_native_physics.py holds them to ==):
 *
 *   offboard/vehicles/multirotor.py  Multirotor._substep, _accel, _mul_expm (scalar plants)
 *   mock_fcu/px4_autopilot.py        SimulatedPX4.step, RateController.filter_yaw
 *   offboard/control/inner_loop.py   RatePID.update_floats (PX4 mc_rate_control's PID)
 *   offboard/control/allocation.py   XAllocation.allocate_normalized_floats (clip only),
 *                                    saturation_flags
 *
 * The state stays in the Python objects (their attributes are the one state: every reader of
 * the Python classes keeps working); a call loads it into C locals, runs n steps and stores it
 * back, so the attribute traffic is paid once per call, not per step. What is rare or needs a
 * Python object is called back, exactly as the reference does it: the Gauss-Markov gusts'
 * random.Random.gauss, DrydenTurbulence.step, the SO(3) re-projection every 1000 rotations
 * (numpy, Multirotor._reproject) and the touchdown (Multirotor._touchdown).
 *
 * Functions:
 *   multirotor_steps(mr, u0, u1, u2, u3, n) -> None   n substeps, commands already clipped
 *   px4_steps(sim, n) -> int   up to n SimulatedPX4 physics steps; stops before a step that
 *                              needs a control cycle (k % control_div == 0, but for the first);
 *                              -1 without touching anything when the configuration is not the
 *                              one compiled (then the caller runs the Python reference)
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#define FLT_EPS_F 1.1920929e-07 /* offboard.control.allocation._FLT_EPSILON */
#define ACHIEVED_SQ 1e-6        /* offboard.control.allocation._ACHIEVED_SQ */
#define REPROJECT_EVERY 1000    /* offboard.vehicles.multirotor._REPROJECT_EVERY */

/* interned attribute names */
enum {
    A_T, A_p, A_v, A_Rl, A_R, A_w, A_dw, A_a, A_xs, A_k, A_k0, A_t, A_landed, A_nrot, A_wind,
    A_gust, A_dry, A_dryden, A_dryden_k, A_dryden_every, A_dry_dir, A_delay_steps, A_delay_i,
    A_delay_buf, A_lag_c, A_lag_e, A_mix, A_tu, A_inv_m, A_g, A_Cp_m, A_ca_m, A_fe_m, A_wind_mean,
    A_pl, A_scalar, A_gusty, A_markov, A_gust_phi, A_gust_k, A_gust_rng, A_dt_physics, A_T_hi,
    A_reproject, A_touchdown, A_gauss, A_step, A_kconf, A_gusts_pending, A_start_gusts,
    /* SimulatedPX4 */
    A_mr, A_control_div, A_steps, A_motors_off, A_torque_direct, A_rate_sp, A_thrust_sp,
    A_landed_any, A_nonfinite_guards, A_T_cmd, A_rate, A_alloc,
    /* RateController / RatePID */
    A_sat_pos, A_sat_neg, A_yaw_alpha, A_yaw_state, A_pid, A_pp, A_pi, A_pd, A_ff, A_c1, A_c2,
    A_dwf, A_int, A_lim, A_w_prev, A_dt, A_px4,
    /* XAllocation */
    A_unit, A_T_max, A_Binv, A_B, A_T_upper, A_desaturation,
    A_N
};
static const char *NAMES[A_N] = {
    "_T", "_p", "_v", "_Rl", "_R", "_w", "_dw", "_a", "_xs", "_k", "_k0", "_t", "_landed", "_nrot", "_wind",
    "_gust", "_dry", "_dryden", "_dryden_k", "_dryden_every", "_dry_dir", "delay_steps", "_delay_i",
    "_delay_buf", "_lag_c", "_lag_e", "_mix", "_tu", "_inv_m", "_g", "_Cp_m", "_ca_m", "_fe_m", "_wind_mean",
    "_pl", "_scalar", "_gusty", "_markov", "_gust_phi", "_gust_k", "_gust_rng", "dt_physics", "_T_hi",
    "_reproject", "_touchdown", "gauss", "step", "_kconf", "_gusts_pending", "_start_gusts",
    "mr", "control_div", "steps", "_motors_off", "_torque_direct", "_rate_sp", "_thrust_sp",
    "_landed_any", "nonfinite_guards", "_T_cmd", "rate", "_alloc",
    "_sat_pos", "_sat_neg", "yaw_alpha", "yaw_state", "pid", "_p", "_i", "_d", "_ff", "_c1", "_c2",
    "_dwf", "_int", "_lim", "_w_prev", "dt", "_px4",
    "_unit", "T_max", "_Binv", "_B", "T_upper", "desaturation",
};
static PyObject *S[A_N];

/* ---------------------------------------------------------------- small helpers */
static PyObject *get(PyObject *o, int a) { return PyObject_GetAttr(o, S[a]); }

static int get_double(PyObject *o, int a, double *out) {
    PyObject *x = get(o, a);
    if (!x) return -1;
    *out = PyFloat_AsDouble(x);
    Py_DECREF(x);
    return (*out == -1.0 && PyErr_Occurred()) ? -1 : 0;
}

static int get_long(PyObject *o, int a, long long *out) {
    PyObject *x = get(o, a);
    if (!x) return -1;
    *out = PyLong_AsLongLong(x);
    Py_DECREF(x);
    return (*out == -1 && PyErr_Occurred()) ? -1 : 0;
}

static int get_bool(PyObject *o, int a, int *out) {
    PyObject *x = get(o, a);
    if (!x) return -1;
    *out = PyObject_IsTrue(x);
    Py_DECREF(x);
    return *out < 0 ? -1 : 0;
}

/* n floats from a sequence (list / tuple / anything indexable) */
static int seq_doubles(PyObject *s, double *out, Py_ssize_t n) {
    PyObject *f = PySequence_Fast(s, "expected a sequence of floats");
    if (!f) return -1;
    if (PySequence_Fast_GET_SIZE(f) != n) {
        Py_DECREF(f);
        PyErr_Format(PyExc_ValueError, "expected %zd floats", n);
        return -1;
    }
    PyObject **it = PySequence_Fast_ITEMS(f);
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyFloat_AsDouble(it[i]);
        if (out[i] == -1.0 && PyErr_Occurred()) { Py_DECREF(f); return -1; }
    }
    Py_DECREF(f);
    return 0;
}

static int seq_bools(PyObject *s, int *out, Py_ssize_t n) {
    PyObject *f = PySequence_Fast(s, "expected a sequence of bools");
    if (!f) return -1;
    if (PySequence_Fast_GET_SIZE(f) != n) { Py_DECREF(f); PyErr_SetString(PyExc_ValueError, "expected 3 flags"); return -1; }
    for (Py_ssize_t i = 0; i < n; i++) {
        out[i] = PyObject_IsTrue(PySequence_Fast_ITEMS(f)[i]);
        if (out[i] < 0) { Py_DECREF(f); return -1; }
    }
    Py_DECREF(f);
    return 0;
}

static int attr_doubles(PyObject *o, int a, double *out, Py_ssize_t n) {
    PyObject *x = get(o, a);
    if (!x) return -1;
    int r = seq_doubles(x, out, n);
    Py_DECREF(x);
    return r;
}

/* nested rows: m rows of n floats */
static int attr_rows(PyObject *o, int a, double *out, Py_ssize_t m, Py_ssize_t n) {
    PyObject *x = get(o, a);
    if (!x) return -1;
    PyObject *f = PySequence_Fast(x, "expected rows");
    Py_DECREF(x);
    if (!f) return -1;
    if (PySequence_Fast_GET_SIZE(f) != m) { Py_DECREF(f); PyErr_SetString(PyExc_ValueError, "bad row count"); return -1; }
    for (Py_ssize_t i = 0; i < m; i++) {
        if (seq_doubles(PySequence_Fast_ITEMS(f)[i], out + i * n, n) < 0) { Py_DECREF(f); return -1; }
    }
    Py_DECREF(f);
    return 0;
}

/* n floats as a new list (tuple = 0) or tuple (tuple = 1) */
static PyObject *floats_of(const double *x, Py_ssize_t n, int tuple) {
    PyObject *s = tuple ? PyTuple_New(n) : PyList_New(n);
    if (!s) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(x[i]);
        if (!f) { Py_DECREF(s); return NULL; }
        if (tuple) PyTuple_SET_ITEM(s, i, f);
        else PyList_SET_ITEM(s, i, f);
    }
    return s;
}
#define list_of(x, n) floats_of((x), (n), 0)
#define tuple_of(x, n) floats_of((x), (n), 1)

/* a 3 x 3 matrix (row-major) as nested lists, as Multirotor._Rl */
static PyObject *rows_of(const double *R) {
    PyObject *rows = PyList_New(3);
    if (!rows) return NULL;
    for (int i = 0; i < 3; i++) {
        PyObject *r = list_of(R + 3 * i, 3);
        if (!r) { Py_DECREF(rows); return NULL; }
        PyList_SET_ITEM(rows, i, r);
    }
    return rows;
}

static PyObject *bools_of(const int *x, Py_ssize_t n) {
    PyObject *t = PyTuple_New(n);
    if (!t) return NULL;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *b = x[i] ? Py_True : Py_False;
        Py_INCREF(b);
        PyTuple_SET_ITEM(t, i, b);
    }
    return t;
}

static int set_steal(PyObject *o, int a, PyObject *v) {
    if (!v) return -1;
    int r = PyObject_SetAttr(o, S[a], v);
    Py_DECREF(v);
    return r;
}

static int set_double(PyObject *o, int a, double x) { return set_steal(o, a, PyFloat_FromDouble(x)); }
static int set_long(PyObject *o, int a, long long x) { return set_steal(o, a, PyLong_FromLongLong(x)); }

/* Python's min / max of two floats: the first argument unless the second is strictly
 * smaller / larger (so NaN propagates as CPython's builtins do it, unlike fmin / fmax) */
static inline double pymin(double a, double b) { return b < a ? b : a; }
static inline double pymax(double a, double b) { return b > a ? b : a; }

/* ---------------------------------------------------------------- Multirotor */
/* The configuration of a Multirotor: what only its setters change (__init__, set_saturation,
 * set_wind, set_external_force). Each of them gives the object a new token ``_kconf``; the
 * parsed configuration is cached here by the token's identity (a strong reference is held, so
 * the address cannot be reused by another object while the entry lives). */
typedef struct {
    double h, lag_c, lag_e, mix[4][4], tu[3], inv_m, g, Cp_m[3], ca_m, fe_m[3], wind_mean[3];
    double pl[3][8], T_hi;
    int gusty, markov, has_dryden, gusts_pending;
    double gust_phi, gust_k[3], dry_dir[2];
    long long dryden_every;
    long long delay_steps;
    PyObject *gauss;      /* owned: _gust_rng.gauss, when markov */
    PyObject *dryden;     /* owned: _dryden, when present */
} MRConf;

typedef struct {
    PyObject *obj;        /* the Multirotor (borrowed) */
    MRConf c;             /* a copy; c.gauss / c.dryden owned by this struct for the call */
    PyObject *delay_buf;  /* owned reference to the list (mutated in place, as the reference) */
    /* state */
    double k0, t;
    long long k, nrot, dryden_k, delay_i;
    int landed, rotated;
    double T[4], p[3], v[3], R[9], w[3], dw[3], a[3], xs[3], wind[3], gust[3], dry[3];
} MR;

#define NCACHE 8
typedef struct { PyObject *key; PyObject *key2; int valid; } CacheKey;
static CacheKey mr_keys[NCACHE];
static MRConf mr_confs[NCACHE];
static int mr_next;

static void mr_release(MR *m) {
    Py_CLEAR(m->delay_buf);
    Py_CLEAR(m->c.gauss);
    Py_CLEAR(m->c.dryden);
}

/* 1 if the configuration is the compiled one (scalar plants), 0 if not, -1 on error */
static int mr_supported(PyObject *mr) {
    int scalar;
    if (get_bool(mr, A_scalar, &scalar) < 0) return -1;
    return scalar;
}

static int mr_load_state(MR *m) {
    PyObject *o = m->obj;
    int landed;
    if (attr_doubles(o, A_T, m->T, 4) < 0 || attr_doubles(o, A_p, m->p, 3) < 0 ||
        attr_doubles(o, A_v, m->v, 3) < 0 || attr_rows(o, A_Rl, m->R, 3, 3) < 0 ||
        attr_doubles(o, A_w, m->w, 3) < 0 || attr_doubles(o, A_dw, m->dw, 3) < 0 ||
        attr_doubles(o, A_a, m->a, 3) < 0 || attr_doubles(o, A_xs, m->xs, 3) < 0 ||
        attr_doubles(o, A_wind, m->wind, 3) < 0 || attr_doubles(o, A_gust, m->gust, 3) < 0 ||
        attr_doubles(o, A_dry, m->dry, 3) < 0 ||
        get_long(o, A_k, &m->k) < 0 || get_double(o, A_k0, &m->k0) < 0 || get_double(o, A_t, &m->t) < 0 ||
        get_bool(o, A_landed, &landed) < 0 || get_long(o, A_nrot, &m->nrot) < 0 ||
        get_long(o, A_delay_i, &m->delay_i) < 0)
        return -1;
    m->landed = landed;
    m->rotated = 0;
    if (m->c.has_dryden && get_long(o, A_dryden_k, &m->dryden_k) < 0) return -1;
    return 0;
}

static int mrconf_parse(MRConf *c, PyObject *o) {
    memset(c, 0, sizeof(*c));
    if (get_double(o, A_dt_physics, &c->h) < 0 || get_double(o, A_lag_c, &c->lag_c) < 0 ||
        get_double(o, A_lag_e, &c->lag_e) < 0 || attr_rows(o, A_mix, &c->mix[0][0], 4, 4) < 0 ||
        attr_doubles(o, A_tu, c->tu, 3) < 0 || get_double(o, A_inv_m, &c->inv_m) < 0 ||
        get_double(o, A_g, &c->g) < 0 || attr_doubles(o, A_Cp_m, c->Cp_m, 3) < 0 ||
        get_double(o, A_ca_m, &c->ca_m) < 0 || attr_doubles(o, A_fe_m, c->fe_m, 3) < 0 ||
        attr_doubles(o, A_wind_mean, c->wind_mean, 3) < 0 || attr_rows(o, A_pl, &c->pl[0][0], 3, 8) < 0 ||
        get_double(o, A_T_hi, &c->T_hi) < 0 || get_bool(o, A_gusty, &c->gusty) < 0 ||
        get_bool(o, A_markov, &c->markov) < 0 || get_long(o, A_delay_steps, &c->delay_steps) < 0 ||
        get_bool(o, A_gusts_pending, &c->gusts_pending) < 0)
        return -1;
    if (c->delay_steps < 0) { PyErr_SetString(PyExc_ValueError, "delay_steps < 0"); return -1; }
    if (c->gusty || c->gusts_pending) {
        if (c->markov) {
            if (get_double(o, A_gust_phi, &c->gust_phi) < 0 || attr_doubles(o, A_gust_k, c->gust_k, 3) < 0) return -1;
            PyObject *rng = get(o, A_gust_rng);
            if (!rng) return -1;
            c->gauss = get(rng, A_gauss);
            Py_DECREF(rng);
            if (!c->gauss) return -1;
        }
        PyObject *d = get(o, A_dryden);
        if (!d) { Py_CLEAR(c->gauss); return -1; }
        if (d != Py_None) {
            c->has_dryden = 1;
            c->dryden = d;
            if (get_long(o, A_dryden_every, &c->dryden_every) < 0 || attr_doubles(o, A_dry_dir, c->dry_dir, 2) < 0) {
                Py_CLEAR(c->gauss);
                Py_CLEAR(c->dryden);
                return -1;
            }
        } else {
            Py_DECREF(d);
        }
    }
    return 0;
}

/* the configuration of m->obj from the cache (parsed on a new token) into m->c */
static int mr_conf(MR *m) {
    PyObject *tok = get(m->obj, A_kconf);
    if (!tok) return -1;
    int slot = -1;
    for (int i = 0; i < NCACHE; i++)
        if (mr_keys[i].valid && mr_keys[i].key == tok) { slot = i; break; }
    if (slot < 0) {
        MRConf c;
        if (mrconf_parse(&c, m->obj) < 0) { Py_DECREF(tok); return -1; }
        slot = mr_next;
        mr_next = (mr_next + 1) % NCACHE;
        if (mr_keys[slot].valid) {
            Py_CLEAR(mr_keys[slot].key);
            Py_CLEAR(mr_confs[slot].gauss);
            Py_CLEAR(mr_confs[slot].dryden);
        }
        mr_confs[slot] = c;        /* the cache owns c's references */
        mr_keys[slot].key = tok;   /* and the token's */
        mr_keys[slot].valid = 1;
    } else {
        Py_DECREF(tok);
    }
    Py_CLEAR(m->c.gauss);
    Py_CLEAR(m->c.dryden);
    m->c = mr_confs[slot];
    Py_XINCREF(m->c.gauss);
    Py_XINCREF(m->c.dryden);
    return 0;
}

static int mr_load(MR *m, PyObject *mr) {
    memset(m, 0, sizeof(*m));
    m->obj = mr;
    if (mr_conf(m) < 0) return -1;
    if (m->c.delay_steps > 0) {
        m->delay_buf = get(mr, A_delay_buf);
        if (!m->delay_buf) return -1;
        if (!PyList_Check(m->delay_buf) || PyList_GET_SIZE(m->delay_buf) != m->c.delay_steps) {
            PyErr_SetString(PyExc_ValueError, "_delay_buf is not a list of delay_steps entries");
            return -1;
        }
    }
    return mr_load_state(m);
}

static int mr_store(MR *m) {
    PyObject *o = m->obj;
    PyObject *rows = rows_of(m->R);
    if (!rows) return -1;
    if (set_steal(o, A_T, list_of(m->T, 4)) < 0 || set_steal(o, A_p, list_of(m->p, 3)) < 0 ||
        set_steal(o, A_v, list_of(m->v, 3)) < 0 || set_steal(o, A_Rl, rows) < 0 ||
        set_steal(o, A_w, list_of(m->w, 3)) < 0 || set_steal(o, A_dw, list_of(m->dw, 3)) < 0 ||
        set_steal(o, A_a, list_of(m->a, 3)) < 0 || set_steal(o, A_xs, list_of(m->xs, 3)) < 0 ||
        set_steal(o, A_wind, tuple_of(m->wind, 3)) < 0 || set_steal(o, A_dry, tuple_of(m->dry, 3)) < 0 ||
        set_long(o, A_k, m->k) < 0 || set_double(o, A_t, m->t) < 0 ||
        set_steal(o, A_landed, PyBool_FromLong(m->landed)) < 0 || set_long(o, A_nrot, m->nrot) < 0 ||
        set_long(o, A_delay_i, m->delay_i) < 0)
        return -1;
    if (m->c.gusty) {
        /* the reference mutates _gust in place */
        PyObject *g = get(o, A_gust);
        if (!g) return -1;
        if (PyList_Check(g) && PyList_GET_SIZE(g) == 3) {
            for (int j = 0; j < 3; j++) {
                PyObject *f = PyFloat_FromDouble(m->gust[j]);
                if (!f) { Py_DECREF(g); return -1; }
                PyList_SetItem(g, j, f);
            }
            Py_DECREF(g);
        } else {
            Py_DECREF(g);
            if (set_steal(o, A_gust, list_of(m->gust, 3)) < 0) return -1;
        }
    }
    if (m->c.has_dryden && set_long(o, A_dryden_k, m->dryden_k) < 0) return -1;
    if (m->rotated) {
        if (PyObject_SetAttr(o, S[A_R], Py_None) < 0) return -1; /* the ndarray is built on demand */
        m->rotated = 0;
    }
    return 0;
}

/* Multirotor._accel */
static inline void mr_accel(const MR *m, double vx, double vy, double vz, const double *R, double Tc,
                            double *out) {
    double rx = vx - m->wind[0], ry = vy - m->wind[1], rz = vz - m->wind[2];
    double r00 = R[0], r01 = R[1], r02 = R[2], r10 = R[3], r11 = R[4], r12 = R[5], r20 = R[6], r21 = R[7], r22 = R[8];
    double bx = (r00 * rx + r10 * ry + r20 * rz) * m->c.Cp_m[0];
    double by = (r01 * rx + r11 * ry + r21 * rz) * m->c.Cp_m[1];
    double bz = (r02 * rx + r12 * ry + r22 * rz) * m->c.Cp_m[2];
    double s = m->c.ca_m * sqrt(rx * rx + ry * ry + rz * rz);
    double k = Tc * m->c.inv_m;
    out[0] = -k * r02 - (r00 * bx + r01 * by + r02 * bz) - s * rx + m->c.fe_m[0];
    out[1] = -k * r12 - (r10 * bx + r11 * by + r12 * bz) - s * ry + m->c.fe_m[1];
    out[2] = m->c.g - k * r22 - (r20 * bx + r21 * by + r22 * bz) - s * rz + m->c.fe_m[2];
}

/* multirotor._mul_expm: R exp(S(x, y, z)), rows */
static inline void mul_expm(const double *R, double x, double y, double z, double *out) {
    double th2 = x * x + y * y + z * z, a, b;
    if (th2 < 1e-12) {
        a = 1.0 - th2 / 6.0;
        b = 0.5 - th2 / 24.0;
    } else {
        double th = sqrt(th2);
        a = sin(th) / th;
        double hh = sin(0.5 * th) / (0.5 * th);
        b = 0.5 * hh * hh;
    }
    double e00 = 1.0 - b * (y * y + z * z), e01 = b * x * y - a * z, e02 = b * x * z + a * y;
    double e10 = b * x * y + a * z, e11 = 1.0 - b * (x * x + z * z), e12 = b * y * z - a * x;
    double e20 = b * x * z - a * y, e21 = b * y * z + a * x, e22 = 1.0 - b * (x * x + y * y);
    for (int i = 0; i < 3; i++) {
        double r0 = R[3 * i], r1 = R[3 * i + 1], r2 = R[3 * i + 2];
        out[3 * i] = r0 * e00 + r1 * e10 + r2 * e20;
        out[3 * i + 1] = r0 * e01 + r1 * e11 + r2 * e21;
        out[3 * i + 2] = r0 * e02 + r1 * e12 + r2 * e22;
    }
}

/* Python callback: Multirotor._reproject(R rows) -> rows (numpy: the reference's own) */
static int mr_reproject(MR *m, double *R) {
    PyObject *rows = rows_of(R);
    if (!rows) return -1;
    PyObject *res = PyObject_CallMethodOneArg(m->obj, S[A_reproject], rows);
    Py_DECREF(rows);
    if (!res) return -1;
    PyObject *f = PySequence_Fast(res, "_reproject must return rows");
    Py_DECREF(res);
    if (!f) return -1;
    int ok = PySequence_Fast_GET_SIZE(f) == 3;
    for (int i = 0; ok && i < 3; i++)
        ok = seq_doubles(PySequence_Fast_ITEMS(f)[i], R + 3 * i, 3) == 0;
    Py_DECREF(f);
    if (!ok && !PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "_reproject: 3 rows");
    return ok ? 0 : -1;
}

/* Multirotor._substep (scalar plants); returns 0, or -1 with an exception set */
static int mr_substep(MR *m, double u0, double u1, double u2, double u3) {
    const double h = m->c.h;
    /* 1. rotor lag */
    double T0 = m->T[0], T1 = m->T[1], T2 = m->T[2], T3 = m->T[3];
    double c = m->c.lag_c, e = m->c.lag_e;
    double m0 = u0 + (T0 - u0) * c, m1 = u1 + (T1 - u1) * c, m2 = u2 + (T2 - u2) * c, m3 = u3 + (T3 - u3) * c;
    m->T[0] = u0 + (T0 - u0) * e;
    m->T[1] = u1 + (T1 - u1) * e;
    m->T[2] = u2 + (T2 - u2) * e;
    m->T[3] = u3 + (T3 - u3) * e;
    /* 2. mix */
    const double (*M)[4] = m->c.mix;
    double Tc = M[0][0] * m0 + M[0][1] * m1 + M[0][2] * m2 + M[0][3] * m3;
    double n0 = (M[1][0] * m0 + M[1][1] * m1 + M[1][2] * m2 + M[1][3] * m3) / m->c.tu[0];
    double n1 = (M[2][0] * m0 + M[2][1] * m1 + M[2][2] * m2 + M[2][3] * m3) / m->c.tu[1];
    double n2 = (M[3][0] * m0 + M[3][1] * m1 + M[3][2] * m2 + M[3][3] * m3) / m->c.tu[2];
    if (m->c.delay_steps) {
        Py_ssize_t i = (Py_ssize_t)m->delay_i;
        PyObject *old = PyList_GET_ITEM(m->delay_buf, i);
        double o3[3];
        if (seq_doubles(old, o3, 3) < 0) return -1;
        double nn[3] = {n0, n1, n2};
        PyObject *nt = tuple_of(nn, 3);
        if (!nt) return -1;
        PyList_SetItem(m->delay_buf, i, nt); /* steals nt, releases old */
        n0 = o3[0]; n1 = o3[1]; n2 = o3[2];
        m->delay_i = (m->delay_i + 1) % m->c.delay_steps;
    }
    if (m->c.gusty) {
        if (m->c.markov) {
            for (int j = 0; j < 3; j++) {
                if (m->c.gust_k[j] != 0.0) {
                    PyObject *r = PyObject_CallFunction(m->c.gauss, "dd", 0.0, 1.0);
                    if (!r) return -1;
                    double z = PyFloat_AsDouble(r);
                    Py_DECREF(r);
                    if (z == -1.0 && PyErr_Occurred()) return -1;
                    m->gust[j] = m->c.gust_phi * m->gust[j] + m->c.gust_k[j] * z;
                }
            }
        }
        if (m->c.has_dryden) {
            m->dryden_k += 1;
            if (m->dryden_k >= m->c.dryden_every) {
                m->dryden_k = 0;
                PyObject *r = PyObject_CallMethodNoArgs(m->c.dryden, S[A_step]);
                if (!r) return -1;
                double uvw[3];
                int bad = seq_doubles(r, uvw, 3);
                Py_DECREF(r);
                if (bad < 0) return -1;
                double cd = m->c.dry_dir[0], sd = m->c.dry_dir[1];  /* Multirotor._dryden_ned */
                m->dry[0] = cd * uvw[0] - sd * uvw[1];
                m->dry[1] = sd * uvw[0] + cd * uvw[1];
                m->dry[2] = uvw[2];
            }
        }
        for (int j = 0; j < 3; j++) m->wind[j] = m->c.wind_mean[j] + m->gust[j] + m->dry[j];
    }
    m->k += 1;
    m->t = m->k0 + (double)m->k * h;

    double R0[9];
    memcpy(R0, m->R, sizeof R0);
    if (m->landed) {
        double acc[3];
        mr_accel(m, 0.0, 0.0, 0.0, R0, Tc, acc);
        if (acc[2] >= 0.0) return 0;
        m->landed = 0;
        if (m->c.gusts_pending) {
            /* the first lift-off after hold_gusts: the reference's _start_gusts, then its
             * configuration (it changes only that and the Dryden sample counter) */
            PyObject *r = PyObject_CallMethodNoArgs(m->obj, S[A_start_gusts]);
            if (!r) return -1;
            Py_DECREF(r);
            if (mr_conf(m) < 0) return -1;
            if (m->c.has_dryden && get_long(m->obj, A_dryden_k, &m->dryden_k) < 0) return -1;
        }
    }
    /* 3. plants */
    double nu[3] = {n0, n1, n2}, rot[3];
    for (int j = 0; j < 3; j++) {
        const double *q = m->c.pl[j]; /* ad, bd, cc, dd, cq, dq, ca, cb */
        double x = m->xs[j], u = nu[j];
        rot[j] = q[4] * x + q[5] * u;
        x = q[0] * x + q[1] * u;
        m->xs[j] = x;
        m->w[j] = q[2] * x + q[3] * u;
        m->dw[j] = q[6] * x + q[7] * u;
    }
    /* 4. attitude */
    double R1[9];
    if (rot[0] != 0.0 || rot[1] != 0.0 || rot[2] != 0.0) {
        mul_expm(R0, rot[0], rot[1], rot[2], R1);
        m->nrot += 1;
        if (m->nrot >= REPROJECT_EVERY) {
            if (mr_reproject(m, R1) < 0) return -1;
            m->nrot = 0;
        }
        memcpy(m->R, R1, sizeof R1);
        m->rotated = 1;
    } else {
        memcpy(R1, R0, sizeof R1);
    }
    /* 5. translation */
    double vx = m->v[0], vy = m->v[1], vz = m->v[2], a1[3], a2[3];
    mr_accel(m, vx, vy, vz, R0, Tc, a1);
    mr_accel(m, vx + h * a1[0], vy + h * a1[1], vz + h * a1[2], R1, Tc, a2);
    double ax = 0.5 * (a1[0] + a2[0]), ay = 0.5 * (a1[1] + a2[1]), az = 0.5 * (a1[2] + a2[2]);
    double wx = vx + h * ax, wy = vy + h * ay, wz = vz + h * az;
    double pz = m->p[2] + 0.5 * h * (vz + wz);
    m->p[0] = m->p[0] + 0.5 * h * (vx + wx);
    m->p[1] = m->p[1] + 0.5 * h * (vy + wy);
    m->p[2] = pz;
    if (pz >= 0.0) {
        /* 6. touchdown: the reference's own (Multirotor._touchdown), then the state again */
        if (mr_store(m) < 0) return -1;
        PyObject *r = PyObject_CallMethodNoArgs(m->obj, S[A_touchdown]);
        if (!r) return -1;
        Py_DECREF(r);
        return mr_load_state(m);
    }
    m->v[0] = wx; m->v[1] = wy; m->v[2] = wz;
    m->a[0] = ax; m->a[1] = ay; m->a[2] = az;
    return 0;
}

static PyObject *multirotor_steps(PyObject *self, PyObject *args) {
    PyObject *mr;
    double u0, u1, u2, u3;
    long long n;
    if (!PyArg_ParseTuple(args, "OddddL", &mr, &u0, &u1, &u2, &u3, &n)) return NULL;
    MR m;
    int sup = mr_supported(mr);
    if (sup < 0) return NULL;
    if (!sup) { PyErr_SetString(PyExc_ValueError, "multirotor_steps: only scalar (first-order) plants are compiled"); return NULL; }
    if (mr_load(&m, mr) < 0) { mr_release(&m); return NULL; }
    int err = 0;
    for (long long i = 0; i < n && !err; i++) err = mr_substep(&m, u0, u1, u2, u3) < 0;
    if (mr_store(&m) < 0) err = 1;
    mr_release(&m);
    if (err) return NULL;
    Py_RETURN_NONE;
}

/* ---------------------------------------------------------------- SimulatedPX4.step */
typedef struct {
    /* RatePID */
    double p[3], i[3], d[3], ff[3], c1[3], c2[3], dwf[3], integ[3], lim[3], wprev[3], dt;
    int has_wprev, px4;
    /* RateController */
    int sat_pos[3], sat_neg[3];
    double yaw_alpha, yaw_state;
    /* XAllocation */
    double un[3], T_max, Binv[4][4], B[4][4], T_upper;
} PX;

/* RatePID.update_floats + RateController.filter_yaw */
static void rate_update(PX *x, const double *ws, const double *wm, int landed, double *out) {
    const double *wp = x->has_wprev ? x->wprev : wm;
    for (int i = 0; i < 3; i++) {
        double e = ws[i] - wm[i];
        double y = x->c1[i] * x->dwf[i] + x->c2[i] * (wm[i] - wp[i]);
        x->dwf[i] = y;
        out[i] = x->p[i] * e + x->integ[i] - x->d[i] * y + x->ff[i] * ws[i];
        if (landed) continue;
        if (x->px4) {
            if (x->sat_pos[i]) e = pymin(e, 0.0);
            if (x->sat_neg[i]) e = pymax(e, 0.0);
            double f = e / (400.0 * (M_PI / 180.0));  /* math.radians(400.0): x * (pi / 180) in CPython */
            f = pymax(0.0, 1.0 - f * f);
            double v = x->integ[i] + f * x->i[i] * e * x->dt;
            if (isfinite(v)) x->integ[i] = pymin(pymax(v, -x->lim[i]), x->lim[i]);
        } else {
            double v = x->integ[i] + x->i[i] * e * x->dt;
            x->integ[i] = pymin(pymax(v, -x->lim[i]), x->lim[i]);
        }
    }
    memcpy(x->wprev, wm, 3 * sizeof(double));
    x->has_wprev = 1;
    /* filter_yaw */
    double a = x->yaw_alpha, tz = out[2];
    double yv = a == 1.0 ? tz : x->yaw_state + a * (tz - x->yaw_state);
    x->yaw_state = isfinite(yv) ? yv : 0.0;
    out[2] = yv;
}

/* the RatePID gains and the XAllocation's matrices, set only by their constructors: cached by
 * the identity of the two objects (strong references held) */
typedef struct {
    double p[3], i[3], d[3], ff[3], c1[3], c2[3], lim[3], dt;
    int px4;
    double un[3], T_max, Binv[4][4], B[4][4], T_upper;
} PXConf;
static CacheKey px_keys[NCACHE];
static PXConf px_confs[NCACHE];
static int px_next;

static int pxconf_parse(PXConf *c, PyObject *pid, PyObject *alloc) {
    if (attr_doubles(pid, A_pp, c->p, 3) < 0 || attr_doubles(pid, A_pi, c->i, 3) < 0 ||
        attr_doubles(pid, A_pd, c->d, 3) < 0 || attr_doubles(pid, A_ff, c->ff, 3) < 0 ||
        attr_doubles(pid, A_c1, c->c1, 3) < 0 || attr_doubles(pid, A_c2, c->c2, 3) < 0 ||
        attr_doubles(pid, A_lim, c->lim, 3) < 0 || get_double(pid, A_dt, &c->dt) < 0 ||
        get_bool(pid, A_px4, &c->px4) < 0)
        return -1;
    if (attr_doubles(alloc, A_unit, c->un, 3) < 0 || get_double(alloc, A_T_max, &c->T_max) < 0 ||
        attr_rows(alloc, A_Binv, &c->Binv[0][0], 4, 4) < 0 || attr_rows(alloc, A_B, &c->B[0][0], 4, 4) < 0 ||
        get_double(alloc, A_T_upper, &c->T_upper) < 0)
        return -1;
    return 0;
}

static int px_load(PX *x, PyObject *rate, PyObject *pid, PyObject *alloc) {
    PyObject *wp;
    int slot = -1;
    for (int i = 0; i < NCACHE; i++)
        if (px_keys[i].valid && px_keys[i].key == pid && px_keys[i].key2 == alloc) { slot = i; break; }
    if (slot < 0) {
        PXConf c;
        if (pxconf_parse(&c, pid, alloc) < 0) return -1;
        slot = px_next;
        px_next = (px_next + 1) % NCACHE;
        if (px_keys[slot].valid) { Py_CLEAR(px_keys[slot].key); Py_CLEAR(px_keys[slot].key2); }
        Py_INCREF(pid);
        Py_INCREF(alloc);
        px_keys[slot].key = pid;
        px_keys[slot].key2 = alloc;
        px_keys[slot].valid = 1;
        px_confs[slot] = c;
    }
    const PXConf *c = &px_confs[slot];
    memcpy(x->p, c->p, sizeof x->p); memcpy(x->i, c->i, sizeof x->i); memcpy(x->d, c->d, sizeof x->d);
    memcpy(x->ff, c->ff, sizeof x->ff); memcpy(x->c1, c->c1, sizeof x->c1); memcpy(x->c2, c->c2, sizeof x->c2);
    memcpy(x->lim, c->lim, sizeof x->lim);
    x->dt = c->dt; x->px4 = c->px4;
    memcpy(x->un, c->un, sizeof x->un); x->T_max = c->T_max; x->T_upper = c->T_upper;
    memcpy(x->Binv, c->Binv, sizeof x->Binv); memcpy(x->B, c->B, sizeof x->B);
    if (attr_doubles(pid, A_dwf, x->dwf, 3) < 0 || attr_doubles(pid, A_int, x->integ, 3) < 0) return -1;
    if (!(wp = get(pid, A_w_prev))) return -1;
    x->has_wprev = wp != Py_None;
    int r = x->has_wprev ? seq_doubles(wp, x->wprev, 3) : 0;
    Py_DECREF(wp);
    if (r < 0) return -1;
    PyObject *sp = get(rate, A_sat_pos), *sn = NULL;
    if (!sp) return -1;
    r = seq_bools(sp, x->sat_pos, 3);
    Py_DECREF(sp);
    if (r < 0 || !(sn = get(rate, A_sat_neg))) return -1;
    r = seq_bools(sn, x->sat_neg, 3);
    Py_DECREF(sn);
    if (r < 0 || get_double(rate, A_yaw_alpha, &x->yaw_alpha) < 0 || get_double(rate, A_yaw_state, &x->yaw_state) < 0)
        return -1;
    return 0;
}

static int px_store(const PX *x, PyObject *rate, PyObject *pid) {
    if (set_steal(pid, A_dwf, list_of(x->dwf, 3)) < 0 || set_steal(pid, A_int, list_of(x->integ, 3)) < 0)
        return -1;
    if (x->has_wprev && set_steal(pid, A_w_prev, tuple_of(x->wprev, 3)) < 0) return -1;
    if (set_steal(rate, A_sat_pos, bools_of(x->sat_pos, 3)) < 0 || set_steal(rate, A_sat_neg, bools_of(x->sat_neg, 3)) < 0 ||
        set_double(rate, A_yaw_state, x->yaw_state) < 0)
        return -1;
    return 0;
}

static PyObject *px4_steps(PyObject *self, PyObject *args) {
    PyObject *sim;
    long long n;
    if (!PyArg_ParseTuple(args, "OL", &sim, &n)) return NULL;
    PyObject *mr = NULL, *rate = NULL, *pid = NULL, *alloc = NULL, *tdir = NULL, *rsp = NULL, *des = NULL;
    PyObject *result = NULL;
    MR m;
    PX x;
    memset(&m, 0, sizeof m);
    long long k, steps, guards, div;
    int motors_off, landed_any, have_tdir;
    double rate_sp[3] = {0, 0, 0}, thrust_sp, tdirect[3] = {0, 0, 0}, Tcmd[4] = {0, 0, 0, 0};
    int wrote_T = 0;

    if (!(mr = get(sim, A_mr)) || !(rate = get(sim, A_rate)) || !(alloc = get(sim, A_alloc))) goto done;
    if (!(pid = get(rate, A_pid)) || !(des = get(alloc, A_desaturation))) goto done;
    int sup = mr_supported(mr);
    if (sup < 0) goto done;
    if (!sup || des != Py_None) { result = PyLong_FromLong(-1); goto done; }  /* not compiled: Python */
    if (get_long(sim, A_k, &k) < 0 || get_long(sim, A_steps, &steps) < 0 ||
        get_long(sim, A_nonfinite_guards, &guards) < 0 || get_long(sim, A_control_div, &div) < 0 ||
        get_bool(sim, A_motors_off, &motors_off) < 0 || get_bool(sim, A_landed_any, &landed_any) < 0 ||
        get_double(sim, A_thrust_sp, &thrust_sp) < 0)
        goto done;
    if (!(tdir = get(sim, A_torque_direct))) goto done;
    have_tdir = tdir != Py_None;
    if (have_tdir && seq_doubles(tdir, tdirect, 3) < 0) goto done;
    if (!(rsp = get(sim, A_rate_sp)) || seq_doubles(rsp, rate_sp, 3) < 0) goto done;
    if (px_load(&x, rate, pid, alloc) < 0) goto done;
    if (mr_load(&m, mr) < 0) goto done;

    long long i;
    int err = 0;
    for (i = 0; i < n; i++) {
        if (i > 0 && div > 0 && k % div == 0) break;  /* the caller runs the control cycle */
        k += 1;
        steps += 1;
        if (motors_off) {
            Tcmd[0] = Tcmd[1] = Tcmd[2] = Tcmd[3] = 0.0;
            wrote_T = 2;  /* _ZERO4 */
            if (mr_substep(&m, 0.0, 0.0, 0.0, 0.0) < 0) { err = 1; break; }
            continue;
        }
        double tau[3];
        if (!have_tdir) {
            double r[3] = {rate_sp[0], rate_sp[1], rate_sp[2]}, w[3] = {m.w[0], m.w[1], m.w[2]};
            if (!(isfinite(r[0]) && isfinite(r[1]) && isfinite(r[2]))) {
                guards += 1;
                for (int j = 0; j < 3; j++) if (!isfinite(r[j])) r[j] = w[j];
            }
            rate_update(&x, r, w, landed_any, tau);
        } else {
            tau[0] = tdirect[0]; tau[1] = tdirect[1]; tau[2] = tdirect[2];
        }
        double t0 = tau[0], t1 = tau[1], t2 = tau[2], thr = thrust_sp;
        if (!(isfinite(t0) && isfinite(t1) && isfinite(t2) && isfinite(thr))) {
            guards += 1;
            if (!isfinite(t0)) t0 = 0.0;
            if (!isfinite(t1)) t1 = 0.0;
            if (!isfinite(t2)) t2 = 0.0;
            if (!isfinite(thr)) thr = 0.0;
        }
        /* XAllocation.allocate_normalized_floats, clip only */
        double c[4] = {thr * 4.0 * x.T_max, t0 * x.un[0], t1 * x.un[1], t2 * x.un[2]}, T[4], rr[4];
        for (int j = 0; j < 4; j++) {
            double v = x.Binv[j][0] * c[0] + x.Binv[j][1] * c[1] + x.Binv[j][2] * c[2] + x.Binv[j][3] * c[3];
            T[j] = v < 0.0 ? 0.0 : (v > x.T_upper ? x.T_upper : v);
        }
        for (int j = 0; j < 4; j++)
            rr[j] = x.B[j][0] * T[0] + x.B[j][1] * T[1] + x.B[j][2] * T[2] + x.B[j][3] * T[3];
        if (x.px4) {  /* saturation_flags(tau, tau_real) */
            double u0 = t0 - rr[1] / x.un[0], u1 = t1 - rr[2] / x.un[1], u2 = t2 - rr[3] / x.un[2];
            if (u0 * u0 + u1 * u1 + u2 * u2 < ACHIEVED_SQ) {
                for (int j = 0; j < 3; j++) x.sat_pos[j] = x.sat_neg[j] = 0;
            } else {
                double u[3] = {u0, u1, u2};
                for (int j = 0; j < 3; j++) { x.sat_pos[j] = u[j] > FLT_EPS_F; x.sat_neg[j] = u[j] < -FLT_EPS_F; }
            }
        }
        memcpy(Tcmd, T, sizeof T);
        wrote_T = 1;
        /* Multirotor.step_rotors: inside [0, T_hi] straight on; otherwise step()'s checks */
        double hi = m.c.T_hi;
        if (!(0.0 <= T[0] && T[0] <= hi && 0.0 <= T[1] && T[1] <= hi && 0.0 <= T[2] && T[2] <= hi &&
              0.0 <= T[3] && T[3] <= hi)) {
            int nan = 0;
            for (int j = 0; j < 4; j++) {
                if (!isfinite(T[j])) nan = 1;
                else T[j] = T[j] < 0.0 ? 0.0 : (T[j] > hi ? hi : T[j]);
            }
            if (nan) {
                PyObject *tt = tuple_of(Tcmd, 4);
                if (tt) { PyErr_Format(PyExc_ValueError, "rotor thrust command is not finite: %R", tt); Py_DECREF(tt); }
                err = 1;
                i += 1;
                break;
            }
        }
        if (mr_substep(&m, T[0], T[1], T[2], T[3]) < 0) { err = 1; i += 1; break; }
    }
    /* store everything, also after an error (the steps done are done) */
    int serr = mr_store(&m) < 0;
    if (!serr) serr = px_store(&x, rate, pid) < 0;
    if (!serr) serr = set_long(sim, A_k, k) < 0 || set_long(sim, A_steps, steps) < 0 ||
                      set_long(sim, A_nonfinite_guards, guards) < 0;
    if (!serr && wrote_T == 1) serr = set_steal(sim, A_T_cmd, list_of(Tcmd, 4)) < 0;
    if (!serr && wrote_T == 2) {
        PyObject *z = tuple_of(Tcmd, 4);  /* _ZERO4: a tuple, as the reference */
        serr = set_steal(sim, A_T_cmd, z) < 0;
    }
    if (!err && !serr) result = PyLong_FromLongLong(i);
done:
    mr_release(&m);
    Py_XDECREF(mr); Py_XDECREF(rate); Py_XDECREF(pid); Py_XDECREF(alloc); Py_XDECREF(tdir);
    Py_XDECREF(rsp); Py_XDECREF(des);
    return result;
}

static PyMethodDef methods[] = {
    {"multirotor_steps", multirotor_steps, METH_VARARGS,
     "multirotor_steps(mr, u0, u1, u2, u3, n): n Multirotor substeps with clipped commands held (N)."},
    {"px4_steps", px4_steps, METH_VARARGS,
     "px4_steps(sim, n) -> int: up to n SimulatedPX4 physics steps (rate PID, allocation, Multirotor), "
     "stopping before the next control cycle; -1 (nothing done) if the configuration is not compiled."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_physics",
                                    "The 1 kHz physics step compiled (offboard/native/physics.c).", -1, methods};

PyMODINIT_FUNC PyInit__physics(void) {
    for (int i = 0; i < A_N; i++) {
        S[i] = PyUnicode_InternFromString(NAMES[i]);
        if (!S[i]) return NULL;
    }
    return PyModule_Create(&module);
}
