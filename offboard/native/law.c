/* The whole per-step control law of a flight, compiled: offboard.native._law.
 *
 * The reference is the pure-Python FlightController.step (offboard/flight/controller.py) and the
 * float cores it chains: PositionController.update_floats (offboard/control/position.py, both
 * anti-windup modes, PX4's speed limits, ControlMath::constrainXY), attitude_lee_floats /
 * attitude_px4_floats (Eq. (2.17); PX4 ControlMath::bodyzToAttitude), the drag feedforward of
 * (2.19), GeometricCommandFilter.update_floats / _advance / _transition
 * (offboard/control/command_filter.py, Eqs. (2.37)-(2.38)), HierarchicalOuterLoop.evaluate
 * ((2.21a), (2.23), Prop. 2.2, (2.30)) and GeodesicOuterLoop.evaluate ((4.20)-(4.24), a = e3),
 * and in torque mode RatePID.update_floats ((2.36), PX4 rate_control.cpp) with the saturation
 * flags of XAllocation.allocate_report (clip-only allocation, PX4's
 * ControlAllocator::publish_control_allocator_status).
 *
 * Bit for bit: every expression is the Python's, operand by operand in the same order (C and
 * Python both group a + b + c as (a + b) + c and -a * b as (-a) * b), compiled with
 * -ffp-contract=off (no fused multiply-add). The libm functions are those CPython's math module
 * calls (sin, cos, atan2, asin, sqrt, exp, cosh, sinh, pow), wrapped as CPython wraps them
 * (math_1's ValueError / OverflowError, m_atan2's special cases); math.hypot is CPython 3.11's own
 * vector_norm algorithm (not libm's hypot), re-derived here and tested against math.hypot; every
 * division raises ZeroDivisionError on a zero divisor as Python's float division does. The one
 * numpy reduction of the Python path (so3.logm_so3 near a half turn, np.linalg.norm) is not
 * re-implemented: the kernel calls the Python function back (a rare branch: R_d turning by more
 * than 154 deg between two samples).
 *
 * State (position integral and velocity correction, filter, rate PID) lives in the Law object;
 * FlightController copies it into its Python sub-objects when they are read (get_state()).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include "slots.h"
#include <structmember.h>
#include <float.h>
#include <math.h>
#include <string.h>

#define PI 3.141592653589793
#define FLT_EPS_PX4 1.1920929e-07

typedef struct {
    PyObject_HEAD
    /* ---- configuration */
    double dtn;
    int drag;
    double inv_m, Cp[3], ca;
    double mass, g, kp[3], kd[3], ki[3], ilim[3], tan_tilt, tmin, tmax;
    int px4;
    double kpp[3], cw[3], v_tau, inv_is2;
    int has_xy, has_z;
    double lim_xy, lim_up, lim_dn;
    int lee, feedforward;
    double wn, wn2, c2xwn, sub2, msa;
    int geodesic, kdiag;
    double K[9], K3[3];
    double k2, kmax, kmin, n, n1, mask[3];
    int var_k;
    double max_rate, inv4;
    int torque, ipx4, alloc;
    double rp[3], ri[3], rd[3], rff[3], rlim[3], c1[3], c2[3], rdt;
    double Binv[16], B[16], T_upper, unit[3];
    PyObject *logm, *cmd_type, *np_array;
    Py_ssize_t cmd_off[14]; /* offsets of the Command's slots (0: set by name) */
    int landed;
    /* ---- state */
    double ai[3];
    int has_s4, tilt_limited, thrust_limited;
    double s4[6];
    int f_init;
    double f_out[15], f_Rd[9], f_eps[3], f_rc[3], f_w[3];
    int ncoef;
    double coef_h[9], coef[9][12];
    double i_int[3], i_dwf[3], wprev[3];
    int has_wprev, has_last;
    double last[3];
} Law;

/* ------------------------------------------------------------------ CPython's float semantics */

/* a / b as Python's float division: ZeroDivisionError for b == 0 (also for a NaN a) */
#define DIV(dst, a, b)                                                                  \
    do {                                                                                \
        double b_ = (b);                                                                \
        if (b_ == 0.0) {                                                                \
            PyErr_SetString(PyExc_ZeroDivisionError, "float division by zero");         \
            return -1;                                                                  \
        }                                                                               \
        (dst) = (a) / b_;                                                               \
    } while (0)

/* math_1 of Modules/mathmodule.c: NaN out of a non-NaN is a domain error, inf out of a finite
 * argument an OverflowError (can_overflow) or a domain error */
static int m1(double (*f)(double), double x, int can_overflow, double *out)
{
    double r = f(x);
    if (isnan(r) && !isnan(x)) {
        PyErr_SetString(PyExc_ValueError, "math domain error");
        return -1;
    }
    if (isinf(r) && isfinite(x)) {
        PyErr_SetString(can_overflow ? PyExc_OverflowError : PyExc_ValueError,
                        can_overflow ? "math range error" : "math domain error");
        return -1;
    }
    *out = r;
    return 0;
}

#define M1(dst, f, x, ov)                       \
    do {                                        \
        if (m1(f, (x), (ov), &(dst)) < 0)       \
            return -1;                          \
    } while (0)

/* m_atan2 of Modules/mathmodule.c */
static double m_atan2(double y, double x)
{
    if (isnan(x) || isnan(y))
        return NAN;
    if (isinf(y)) {
        if (isinf(x)) {
            if (copysign(1., x) == 1.)
                return copysign(0.25 * PI, y);
            return copysign(0.75 * PI, y);
        }
        return copysign(0.5 * PI, y);
    }
    if (isinf(x) || y == 0.) {
        if (copysign(1., x) == 1.)
            return copysign(0., y);
        return copysign(PI, y);
    }
    return atan2(y, x);
}

/* math.hypot(x, y) of CPython 3.11 (Modules/mathmodule.c, vector_norm with n = 2): the squares
 * are summed in extended precision (Dekker split by 2^27 + 1, compensated sums), the root
 * corrected by one Newton step. */
static double py_hypot(double x, double y)
{
    const double T27 = 134217729.0;
    double vec[2], mx, scale, csum = 1.0, frac1 = 0.0, frac2 = 0.0, frac3 = 0.0, oldcsum;
    double t, hi, lo, h, v;
    int e, i;
    vec[0] = fabs(x);
    vec[1] = fabs(y);
    mx = 0.0;
    for (i = 0; i < 2; i++)
        if (vec[i] > mx)
            mx = vec[i];
    if (isinf(mx))
        return mx;
    if (isnan(vec[0]) || isnan(vec[1]))
        return NAN;
    if (mx == 0.0)
        return mx;
    frexp(mx, &e);
    if (e >= -1023) {
        scale = ldexp(1.0, -e);
        for (i = 0; i < 2; i++) {
            v = vec[i] * scale;
            t = v * T27;
            hi = t - (t - v);
            lo = v - hi;
            v = hi * hi;
            oldcsum = csum;
            csum += v;
            frac1 += (oldcsum - csum) + v;
            v = 2.0 * hi * lo;
            oldcsum = csum;
            csum += v;
            frac2 += (oldcsum - csum) + v;
            frac3 += lo * lo;
        }
        h = sqrt(csum - 1.0 + (frac1 + frac2 + frac3));
        v = h;
        t = v * T27;
        hi = t - (t - v);
        lo = v - hi;
        v = -hi * hi;
        oldcsum = csum;
        csum += v;
        frac1 += (oldcsum - csum) + v;
        v = -2.0 * hi * lo;
        oldcsum = csum;
        csum += v;
        frac2 += (oldcsum - csum) + v;
        v = -lo * lo;
        oldcsum = csum;
        csum += v;
        frac3 += (oldcsum - csum) + v;
        v = csum - 1.0 + (frac1 + frac2 + frac3);
        return (h + v / (2.0 * h)) / scale;
    }
    /* subnormal largest component: the scaling would overflow, divide by it instead */
    for (i = 0; i < 2; i++) {
        v = vec[i] / mx;
        v = v * v;
        oldcsum = csum;
        csum += v;
        frac1 += (oldcsum - csum) + v;
    }
    return mx * sqrt(csum - 1.0 + frac1);
}

/* ------------------------------------------------------------------ position controller */

/* _constrain_xy (PX4 ControlMath::constrainXY for |v0 + v1| > lim) */
static int constrain_xy(double x0, double y0, double x1, double y1, double lim, double *ox, double *oy)
{
    double n0 = py_hypot(x0, y0), n1, ux, uy, b, s, r;
    if (n0 >= lim || py_hypot(x1 - x0, y1 - y0) < 0.001) {
        DIV(*ox, x0 * lim, n0);
        DIV(*oy, y0 * lim, n0);
        return 0;
    }
    if (n0 < 0.001) {
        n1 = py_hypot(x1, y1);
        DIV(*ox, x1 * lim, n1);
        DIV(*oy, y1 * lim, n1);
        return 0;
    }
    n1 = py_hypot(x1, y1);
    DIV(ux, x1, n1);
    DIV(uy, y1, n1);
    b = ux * x0 + uy * y0;
    M1(r, sqrt, b * b - n0 * n0 + lim * lim, 0);
    s = -b + r;
    *ox = x0 + s * ux;
    *oy = y0 + s * uy;
    return 0;
}

/* PositionController.update_floats */
static int position_update(Law *L, const double *p, const double *v, const double *pd, const double *vd,
                           const double *ad, double dt, double *f)
{
    double vx = v[0], vy = v[1], vz = v[2];
    double aix = L->ai[0], aiy = L->ai[1], aiz = L->ai[2];
    double epx = pd[0] - p[0], epy = pd[1] - p[1], epz = pd[2] - p[2];
    double dpx = 0.0, dpy = 0.0, dpz = 0.0, ax, ay, az;
    double m, fx, fy, up, up_c, h, h_tilt, d, h_thrust, h_max, s, ix, iy, iz, t, w, ex, ey, ez;
    int cut;
    if (L->px4) {
        double bx, by, bz, r, sx, sy, sz;
        if (!L->has_s4) {
            dpx = vx * dt;
            dpy = vy * dt;
            dpz = vz * dt;
            bx = by = bz = 0.0;
        } else {
            dpx = p[0] - L->s4[0];
            dpy = p[1] - L->s4[1];
            dpz = p[2] - L->s4[2];
            bx = L->s4[3];
            by = L->s4[4];
            bz = L->s4[5];
        }
        DIV(r, 1.0, L->v_tau + dt);
        bx += (dpx - (vx + bx) * dt) * r;
        by += (dpy - (vy + by) * dt) * r;
        bz += (dpz - (vz + bz) * dt) * r;
        L->s4[0] = p[0];
        L->s4[1] = p[1];
        L->s4[2] = p[2];
        L->s4[3] = bx;
        L->s4[4] = by;
        L->s4[5] = bz;
        L->has_s4 = 1;
        vx += bx;
        vy += by;
        vz += bz;
        sx = L->kpp[0] * epx + vd[0];
        sy = L->kpp[1] * epy + vd[1];
        sz = L->kpp[2] * epz + vd[2];
        if (L->has_xy && sx * sx + sy * sy > L->lim_xy * L->lim_xy) {
            if (constrain_xy(sx - vd[0], sy - vd[1], vd[0], vd[1], L->lim_xy, &sx, &sy) < 0)
                return -1;
        }
        if (L->has_z)
            sz = sz < -L->lim_up ? -L->lim_up : (sz > L->lim_dn ? L->lim_dn : sz);
        ax = ad[0] + L->kd[0] * (sx - vx) + aix;
        ay = ad[1] + L->kd[1] * (sy - vy) + aiy;
        az = ad[2] + L->kd[2] * (sz - vz) + aiz;
    } else {
        ax = ad[0] + L->kp[0] * epx + L->kd[0] * (vd[0] - vx) + aix;
        ay = ad[1] + L->kp[1] * epy + L->kd[1] * (vd[1] - vy) + aiy;
        az = ad[2] + L->kp[2] * epz + L->kd[2] * (vd[2] - vz) + aiz;
    }
    m = L->mass;
    fx = m * ax;
    fy = m * ay;
    up = -m * (az - L->g);
    up_c = up < L->tmin ? L->tmin : up;
    up_c = up_c > L->tmax ? L->tmax : up_c;
    h = py_hypot(fx, fy);
    h_tilt = up_c * L->tan_tilt;
    d = L->tmax * L->tmax - up_c * up_c;
    M1(h_thrust, sqrt, d < 0.0 ? 0.0 : d, 0);
    h_max = h_thrust < h_tilt ? h_thrust : h_tilt;
    L->tilt_limited = h > h_tilt;
    L->thrust_limited = up > L->tmax || (h_tilt < h ? h_tilt : h) > h_thrust;
    cut = h > h_max;
    if (cut) {
        DIV(s, h_max, h);
        fx = fx * s;
        fy = fy * s;
    }
    if (L->px4) {
        ex = vd[0] - vx;
        ey = vd[1] - vy;
        ez = vd[2] - vz;
        w = 1.0 - (ex * ex + ey * ey + ez * ez) * L->inv_is2;
        w = w < 0.0 ? 0.0 : w;
        if (cut) {
            ix = iy = 0.0;
        } else {
            ix = (L->ki[0] * epx * dt + L->cw[0] * (vd[0] * dt - dpx)) * w;
            iy = (L->ki[1] * epy * dt + L->cw[1] * (vd[1] * dt - dpy)) * w;
        }
        iz = (L->ki[2] * epz * dt + L->cw[2] * (vd[2] * dt - dpz)) * w;
        if ((up < L->tmin && iz > 0.0) || (up > L->tmax && iz < 0.0))
            iz = 0.0;
    } else {
        ix = L->ki[0] * epx * dt;
        iy = L->ki[1] * epy * dt;
        iz = L->ki[2] * epz * dt;
    }
    t = aix + ix;
    t = t < -L->ilim[0] ? -L->ilim[0] : t;
    aix = t > L->ilim[0] ? L->ilim[0] : t;
    t = aiy + iy;
    t = t < -L->ilim[1] ? -L->ilim[1] : t;
    aiy = t > L->ilim[1] ? L->ilim[1] : t;
    t = aiz + iz;
    t = t < -L->ilim[2] ? -L->ilim[2] : t;
    aiz = t > L->ilim[2] ? L->ilim[2] : t;
    L->ai[0] = aix;
    L->ai[1] = aiy;
    L->ai[2] = aiz;
    f[0] = fx;
    f[1] = fy;
    f[2] = -up_c;
    return 0;
}

/* ------------------------------------------------------------------ desired attitude (2.17) */

/* b3d = -f_d / |f_d| (2.17) and T_c = |f_d|; level and 0 for a zero force (both rules) */
static int thrust_axis(double fx, double fy, double fz, double *b3, double *T_c)
{
    double n;
    M1(n, sqrt, fx * fx + fy * fy + fz * fz, 0);
    if (n < 1e-12) {
        b3[0] = 0.0, b3[1] = 0.0, b3[2] = 1.0, *T_c = 0.0;
        return 0;
    }
    DIV(b3[0], -fx, n);
    DIV(b3[1], -fy, n);
    DIV(b3[2], -fz, n);
    *T_c = n;
    return 0;
}

/* attitude_px4_floats */
static int attitude_px4(double fx, double fy, double fz, double yaw, double *R, double *T_c)
{
    double n, b3[3], b3x, b3y, b3z, yx, yy, yz = 0.0, b1x, b1y, b1z, sn, cs;
    if (thrust_axis(fx, fy, fz, b3, T_c) < 0)
        return -1;
    b3x = b3[0], b3y = b3[1], b3z = b3[2];
    M1(sn, sin, yaw, 0);
    M1(cs, cos, yaw, 0);
    yx = -sn;
    yy = cs;
    b1x = yy * b3z - yz * b3y;
    b1y = yz * b3x - yx * b3z;
    b1z = yx * b3y - yy * b3x;
    if (b3z < 0.0) {
        b1x = -b1x, b1y = -b1y, b1z = -b1z;
    }
    if (fabs(b3z) < 1e-6) {
        b1x = 0.0, b1y = 0.0, b1z = 1.0;
    }
    M1(n, sqrt, b1x * b1x + b1y * b1y + b1z * b1z, 0);
    DIV(b1x, b1x, n);
    DIV(b1y, b1y, n);
    DIV(b1z, b1z, n);
    R[0] = b1x, R[1] = b3y * b1z - b3z * b1y, R[2] = b3x;
    R[3] = b1y, R[4] = b3z * b1x - b3x * b1z, R[5] = b3y;
    R[6] = b1z, R[7] = b3x * b1y - b3y * b1x, R[8] = b3z;
    return 0;
}

/* attitude_lee_floats */
static int attitude_lee(double fx, double fy, double fz, double yaw, double *R, double *T_c)
{
    double T, b3[3], b3x, b3y, b3z, cx, cy, cz = 0.0, b2x, b2y, b2z, n2;
    if (thrust_axis(fx, fy, fz, b3, &T) < 0)
        return -1;
    b3x = b3[0], b3y = b3[1], b3z = b3[2];
    M1(cx, cos, yaw, 0);
    M1(cy, sin, yaw, 0);
    b2x = b3y * cz - b3z * cy;
    b2y = b3z * cx - b3x * cz;
    b2z = b3x * cy - b3y * cx;
    M1(n2, sqrt, b2x * b2x + b2y * b2y + b2z * b2z, 0);
    if (n2 < 1e-9)
        return attitude_px4(fx, fy, fz, yaw, R, T_c);
    DIV(b2x, b2x, n2);
    DIV(b2y, b2y, n2);
    DIV(b2z, b2z, n2);
    R[0] = b2y * b3z - b2z * b3y, R[1] = b2x, R[2] = b3x;
    R[3] = b2z * b3x - b2x * b3z, R[4] = b2y, R[5] = b3y;
    R[6] = b2x * b3y - b2y * b3x, R[7] = b2z, R[8] = b3z;
    *T_c = T;
    return 0;
}

/* ------------------------------------------------------------------ command filter (2.37)-(2.38) */

static double ainv1(double c, double wn2, double x1, double x2) { return (-c * x1 - x2) / wn2; }

/* GeometricCommandFilter._transition (wn2 > 0, so ainv's division is never by zero) */
static int transition(Law *L, double dt, double *o)
{
    double wn2 = L->wn2, c = L->c2xwn, tau = -c, mu2, x, C, S, mu, g, d, p11, p12, p21, p22;
    double l1, l2, m1_, m2_, t1, t2, mx;
    mu2 = 0.25 * tau * tau - wn2;
    x = mu2 * dt * dt;
    if (fabs(x) < 1e-8) {
        C = 1.0 + 0.5 * x;
        S = dt * (1.0 + x / 6.0);
    } else if (mu2 > 0.0) {
        M1(mu, sqrt, mu2, 0);
        M1(C, cosh, mu * dt, 1);
        M1(S, sinh, mu * dt, 1);
        DIV(S, S, mu);
    } else {
        M1(mu, sqrt, -mu2, 0);
        M1(C, cos, mu * dt, 0);
        M1(S, sin, mu * dt, 0);
        DIV(S, S, mu);
    }
    M1(g, exp, 0.5 * tau * dt, 1);
    d = C - 0.5 * tau * S;
    p11 = g * d;
    p12 = g * S;
    p21 = -g * S * wn2;
    p22 = g * (d + S * tau);
    o[0] = p11, o[1] = p12, o[2] = p21, o[3] = p22;
    o[4] = ainv1(c, wn2, 1.0 - p11, -p21), o[5] = 1.0 - p11;
    o[6] = ainv1(c, wn2, p12, p22 - 1.0), o[7] = p12;
    mx = L->wn;
    if (c > mx)
        mx = c;
    if (mx * dt > 0.01) {
        t1 = ainv1(c, wn2, p11 - 1.0, p21 + dt * wn2), t2 = p11 - 1.0;
        l1 = ainv1(c, wn2, t1, t2), l2 = t1;
        t1 = ainv1(c, wn2, p12 - dt, p22 - 1.0 + dt * c), t2 = p12 - dt;
        m1_ = ainv1(c, wn2, t1, t2), m2_ = t1;
        DIV(l1, l1, dt);
        DIV(l2, l2, dt);
        DIV(m1_, m1_, dt);
        DIV(m2_, m2_, dt);
    } else {
        double a12 = dt, a21 = -wn2 * dt, a22 = -c * dt;
        double t11 = 1.0, t12 = 0.0, t21 = 0.0, t22 = 1.0, s11 = 0.0, s12 = 0.0, s21 = 0.0, s22 = 0.0;
        double fac = 2.0, n11, n12, n21, n22;
        int k;
        for (k = 0; k < 8; k++) {
            s11 += t11 / fac;
            s12 += t12 / fac;
            s21 += t21 / fac;
            s22 += t22 / fac;
            n11 = t12 * a21;
            n12 = t11 * a12 + t12 * a22;
            n21 = t22 * a21;
            n22 = t21 * a12 + t22 * a22;
            t11 = n11, t12 = n12, t21 = n21, t22 = n22;
            fac *= (double)(k + 3);
        }
        l1 = dt * s11, l2 = dt * s21, m1_ = dt * s12, m2_ = dt * s22;
    }
    o[8] = l1, o[9] = l2, o[10] = m1_, o[11] = m2_;
    return 0;
}

/* remainder coefficients s, cb, cj of |eps|^2 = th2 (the series below 1e-4), as _advance */
static int rem_coefs(double th2, double *s, double *cb, double *cj, double *th_out, double *sn_out, double *cs_out)
{
    double th, sn, cs, q;
    if (th2 < 1e-4) {
        *s = 1.0 - th2 / 6.0 * (1.0 - th2 / 20.0);
        *cb = 0.5 - th2 / 24.0;
        *cj = (1.0 + th2 / 60.0) / 12.0;
        return 0;
    }
    M1(th, sqrt, th2, 0);
    M1(sn, sin, th, 0);
    M1(cs, cos, th, 0);
    DIV(*s, sn, th);
    DIV(*cb, 1.0 - cs, th2);
    if (fabs(sn) > 1e-12) {
        DIV(q, 1.0, th2);
        double r;
        DIV(r, 1.0 + cs, 2.0 * th * sn);
        *cj = q - r;
    } else {
        DIV(*cj, 1.0, th2);
    }
    if (th_out) {
        *th_out = th, *sn_out = sn, *cs_out = cs;
    }
    return 1;
}

/* The remainder of the eps' equation, J_r^-1(e) (c - expm(-S(e)) u) - (c - u), written out as in
 * _advance (both of its evaluations): with s, cb, cj of |e| */
static void filter_remainder(double ex, double ey, double ez, double cx, double cy, double cz, double ux, double uy,
                      double uz, double s, double cb, double cj, double *Rx, double *Ry, double *Rz)
{
    double px, py, pz, qx, qy, qz, rx, ry, rz, vx, vy, vz;
    px = ey * uz - ez * uy; /* e x u */
    py = ez * ux - ex * uz;
    pz = ex * uy - ey * ux;
    qx = ey * pz - ez * py; /* e x (e x u) */
    qy = ez * px - ex * pz;
    qz = ex * py - ey * px;
    rx = cx - ux, ry = cy - uy, rz = cz - uz;
    vx = rx + s * px - cb * qx; /* v = c - expm(-S(e)) u */
    vy = ry + s * py - cb * qy;
    vz = rz + s * pz - cb * qz;
    px = ey * vz - ez * vy;
    py = ez * vx - ex * vz;
    pz = ex * vy - ey * vx;
    qx = ey * pz - ez * py;
    qy = ez * px - ex * pz;
    qz = ex * py - ey * px;
    *Rx = vx + 0.5 * px + cj * qx - rx;
    *Ry = vy + 0.5 * py + cj * qy - ry;
    *Rz = vz + 0.5 * pz + cj * qz - rz;
}

/* GeometricCommandFilter._advance: one ETD2 step of (eps, w_f); a, b of the new eps */
static int advance(Law *L, double ux, double uy, double uz, double h, double *a_out, double *b_out)
{
    double *coef = NULL, p11, p12, p21, p22, g1, g2, n1, n2, l1, l2, m1_, m2_, wn2 = L->wn2;
    double ex, ey, ez, wx, wy, wz, s, cb, cj;
    double Ex, Ey, Ez, f, Wx, Wy, Wz, ix, iy, iz, bx, by, bz, cx, cy, cz, th2, Fx, Fy, Fz, Vx, Vy, Vz;
    double x, y, z, k, a, b, th, sn, cs;
    int i, r;
    for (i = 0; i < L->ncoef; i++)
        if (L->coef_h[i] == h) {
            coef = L->coef[i];
            break;
        }
    if (coef == NULL) {
        if (L->ncoef > 8)
            L->ncoef = 0;
        i = L->ncoef;
        if (transition(L, h, L->coef[i]) < 0)
            return -1;
        L->coef_h[i] = h;
        L->ncoef = i + 1;
        coef = L->coef[i];
    }
    p11 = coef[0], p12 = coef[1], p21 = coef[2], p22 = coef[3], g1 = coef[4], g2 = coef[5];
    n1 = coef[6], n2 = coef[7], l1 = coef[8], l2 = coef[9], m1_ = coef[10], m2_ = coef[11];
    ex = L->f_eps[0], ey = L->f_eps[1], ez = L->f_eps[2];
    wx = L->f_w[0], wy = L->f_w[1], wz = L->f_w[2];
    s = L->f_rc[0], cb = L->f_rc[1], cj = L->f_rc[2];
    filter_remainder(ex, ey, ez, wx, wy, wz, ux, uy, uz, s, cb, cj, &Ex, &Ey, &Ez);
    f = wn2 * (1.0 - s);
    Wx = f * ex, Wy = f * ey, Wz = f * ez;
    ix = ux - Ex, iy = uy - Ey, iz = uz - Ez;
    bx = p11 * ex + p12 * wx + g1 * ix + n1 * Wx;
    by = p11 * ey + p12 * wy + g1 * iy + n1 * Wy;
    bz = p11 * ez + p12 * wz + g1 * iz + n1 * Wz;
    cx = p21 * ex + p22 * wx + g2 * ix + n2 * Wx;
    cy = p21 * ey + p22 * wy + g2 * iy + n2 * Wy;
    cz = p21 * ez + p22 * wz + g2 * iz + n2 * Wz;
    th2 = bx * bx + by * by + bz * bz;
    if (rem_coefs(th2, &s, &cb, &cj, NULL, NULL, NULL) < 0)
        return -1;
    filter_remainder(bx, by, bz, cx, cy, cz, ux, uy, uz, s, cb, cj, &Fx, &Fy, &Fz);
    f = wn2 * (1.0 - s);
    Fx = Fx - Ex;
    Fy = Fy - Ey;
    Fz = Fz - Ez;
    Vx = f * bx - Wx, Vy = f * by - Wy, Vz = f * bz - Wz;
    x = bx + l1 * Fx + m1_ * Vx;
    y = by + l1 * Fy + m1_ * Vy;
    z = bz + l1 * Fz + m1_ * Vz;
    wx = cx + l2 * Fx + m2_ * Vx;
    wy = cy + l2 * Fy + m2_ * Vy;
    wz = cz + l2 * Fz + m2_ * Vz;
    th2 = x * x + y * y + z * z;
    if (th2 > PI * PI) {
        double r2, q;
        M1(r2, sqrt, th2, 0);
        DIV(q, 2.0 * PI, r2);
        k = 1.0 - q;
        x = k * x, y = k * y, z = k * z;
        th2 = x * x + y * y + z * z;
    }
    r = rem_coefs(th2, &s, &cb, &cj, &th, &sn, &cs);
    if (r < 0)
        return -1;
    if (r == 0) { /* th2 < 1e-4: the series for s, cb, cj; Rodrigues' a, b */
        if (th2 < 1e-12) {
            a = 1.0 - th2 / 6.0;
            b = 0.5 - th2 / 24.0;
        } else {
            double t_, sn_, cs_;
            M1(t_, sqrt, th2, 0);
            M1(sn_, sin, t_, 0);
            DIV(a, sn_, t_);
            M1(cs_, cos, t_, 0);
            DIV(b, 1.0 - cs_, th2);
        }
    } else {
        a = s;
        b = cb;
    }
    L->f_rc[0] = s, L->f_rc[1] = cb, L->f_rc[2] = cj;
    L->f_eps[0] = x, L->f_eps[1] = y, L->f_eps[2] = z;
    L->f_w[0] = wx, L->f_w[1] = wy, L->f_w[2] = wz;
    *a_out = a;
    *b_out = b;
    return 0;
}

static void filter_reset_on(Law *L, const double *R)
{
    int i;
    double c = L->c2xwn;
    memcpy(L->f_Rd, R, 9 * sizeof(double));
    L->f_eps[0] = L->f_eps[1] = L->f_eps[2] = 0.0;
    L->f_rc[0] = 1.0, L->f_rc[1] = 0.5, L->f_rc[2] = 1.0 / 12.0;
    L->f_w[0] = L->f_w[1] = L->f_w[2] = 0.0;
    memcpy(L->f_out, R, 9 * sizeof(double));
    for (i = 0; i < 3; i++) {
        L->f_out[9 + i] = 0.0;
        L->f_out[12 + i] = -c * 0.0;
    }
    L->f_init = 1;
}

/* GeometricCommandFilter.update_floats; the 15 outputs in L->f_out */
static int filter_update(Law *L, const double *D, double dt)
{
    const double *A = L->f_Rd;
    double m00, m01, m02, m10, m11, m12, m20, m21, m22, c, dx, dy, dz, v, ux, uy, uz, ang2, a = 0.0, b = 0.0;
    double x, y, z, xx, yy, zz, bx_, bxy, bxz, byz, ax, ay, az, E00, E11, E22, E01, E10, E02, E20, E12, E21;
    double wx, wy, wz, cc, g;
    if (!L->f_init) {
        filter_reset_on(L, D);
        return 0;
    }
    if (!(dt > 0.0)) { /* (the step's clamp keeps dt > 0: kept as the Python's check) */
        PyObject *o = PyFloat_FromDouble(dt);
        if (o != NULL)
            PyErr_Format(PyExc_ValueError, "dt must be positive, got %R", o);
        Py_XDECREF(o);
        return -1;
    }
    m00 = A[0] * D[0] + A[3] * D[3] + A[6] * D[6];
    m01 = A[0] * D[1] + A[3] * D[4] + A[6] * D[7];
    m02 = A[0] * D[2] + A[3] * D[5] + A[6] * D[8];
    m10 = A[1] * D[0] + A[4] * D[3] + A[7] * D[6];
    m11 = A[1] * D[1] + A[4] * D[4] + A[7] * D[7];
    m12 = A[1] * D[2] + A[4] * D[5] + A[7] * D[8];
    m20 = A[2] * D[0] + A[5] * D[3] + A[8] * D[6];
    m21 = A[2] * D[1] + A[5] * D[4] + A[8] * D[7];
    m22 = A[2] * D[2] + A[5] * D[5] + A[8] * D[8];
    c = 0.5 * (m00 + m11 + m22 - 1.0);
    if (c < -0.9) {
        PyObject *r = PyObject_CallFunction(L->logm, "ddddddddd", m00, m01, m02, m10, m11, m12, m20, m21, m22);
        if (r == NULL)
            return -1;
        if (!PyTuple_CheckExact(r) || PyTuple_GET_SIZE(r) != 3) {
            Py_DECREF(r);
            PyErr_SetString(PyExc_TypeError, "logm callback must return a tuple of 3 floats");
            return -1;
        }
        dx = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 0));
        dy = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 1));
        dz = PyFloat_AsDouble(PyTuple_GET_ITEM(r, 2));
        Py_DECREF(r);
        if (PyErr_Occurred())
            return -1;
    } else {
        double vx = m21 - m12, vy = m02 - m20, vz = m10 - m01, s, th, f;
        M1(s, sqrt, vx * vx + vy * vy + vz * vz, 0);
        s = 0.5 * s;
        th = m_atan2(s, c);
        if (th < 1e-5)
            f = 0.5 + th * th / 12.0;
        else
            DIV(f, 0.5 * th, s);
        dx = f * vx, dy = f * vy, dz = f * vz;
    }
    DIV(v, 1.0, dt);
    ux = dx * v, uy = dy * v, uz = dz * v;
    ang2 = dx * dx + dy * dy + dz * dz;
    if (ang2 <= L->sub2) {
        if (advance(L, ux, uy, uz, dt, &a, &b) < 0)
            return -1;
    } else {
        double r, q, h;
        long long m, k;
        M1(r, sqrt, ang2, 0);
        DIV(q, r, L->msa);
        q = ceil(q);
        if (isnan(q)) {
            PyErr_SetString(PyExc_ValueError, "cannot convert float NaN to integer");
            return -1;
        }
        if (isinf(q)) {
            PyErr_SetString(PyExc_OverflowError, "cannot convert float infinity to integer");
            return -1;
        }
        if (q > 9.0e15) { /* the Python would loop for ever (a non-rotation R_d): refuse instead */
            PyErr_SetString(PyExc_OverflowError, "command filter: too many substeps");
            return -1;
        }
        m = (long long)q;
        DIV(h, dt, (double)m);
        for (k = 0; k < m; k++)
            if (advance(L, ux, uy, uz, h, &a, &b) < 0)
                return -1;
    }
    memcpy(L->f_Rd, D, 9 * sizeof(double));
    x = L->f_eps[0], y = L->f_eps[1], z = L->f_eps[2];
    xx = x * x, yy = y * y, zz = z * z;
    bx_ = b * x;
    bxy = bx_ * y, bxz = bx_ * z, byz = b * y * z;
    ax = a * x, ay = a * y, az = a * z;
    E00 = 1.0 - b * (yy + zz);
    E11 = 1.0 - b * (xx + zz);
    E22 = 1.0 - b * (xx + yy);
    E01 = bxy - az, E10 = bxy + az;
    E02 = bxz + ay, E20 = bxz - ay;
    E12 = byz - ax, E21 = byz + ax;
    wx = L->f_w[0], wy = L->f_w[1], wz = L->f_w[2];
    cc = L->c2xwn;
    g = -L->wn2 * a;
    {
        double *o = L->f_out;
        o[0] = D[0] * E00 + D[1] * E10 + D[2] * E20;
        o[1] = D[0] * E01 + D[1] * E11 + D[2] * E21;
        o[2] = D[0] * E02 + D[1] * E12 + D[2] * E22;
        o[3] = D[3] * E00 + D[4] * E10 + D[5] * E20;
        o[4] = D[3] * E01 + D[4] * E11 + D[5] * E21;
        o[5] = D[3] * E02 + D[4] * E12 + D[5] * E22;
        o[6] = D[6] * E00 + D[7] * E10 + D[8] * E20;
        o[7] = D[6] * E01 + D[7] * E11 + D[8] * E21;
        o[8] = D[6] * E02 + D[7] * E12 + D[8] * E22;
        o[9] = wx, o[10] = wy, o[11] = wz;
        o[12] = g * x - cc * wx, o[13] = g * y - cc * wy, o[14] = g * z - cc * wz;
    }
    return 0;
}

/* ------------------------------------------------------------------ outer loops */

static void attitude_error(const double *R, const double *D, double *e)
{
    e[0] = D[0] * R[0] + D[3] * R[3] + D[6] * R[6];
    e[1] = D[0] * R[1] + D[3] * R[4] + D[6] * R[7];
    e[2] = D[0] * R[2] + D[3] * R[5] + D[6] * R[8];
    e[3] = D[1] * R[0] + D[4] * R[3] + D[7] * R[6];
    e[4] = D[1] * R[1] + D[4] * R[4] + D[7] * R[7];
    e[5] = D[1] * R[2] + D[4] * R[5] + D[7] * R[8];
    e[6] = D[2] * R[0] + D[5] * R[3] + D[8] * R[6];
    e[7] = D[2] * R[1] + D[5] * R[4] + D[8] * R[7];
    e[8] = D[2] * R[2] + D[5] * R[5] + D[8] * R[8];
}

/* HierarchicalOuterLoop.evaluate: O = w_v, dw_v, R_e (9), gamma, gamma_dot */
static void hierarchical(const Law *L, const double *R, const double *w, const double *D, const double *wd,
                         const double *dwd, double *O)
{
    double e[9], A00, A01, A02, A10, A11, A12, A20, A21, A22, gx, gy, gz, qx, qy, qz, ux, uy, uz, tr, hx, hy, hz;
    double e00, e01, e02, e10, e11, e12, e20, e21, e22, ax = wd[0], ay = wd[1], az = wd[2];
    double bx = dwd[0], by = dwd[1], bz = dwd[2];
    attitude_error(R, D, e);
    e00 = e[0], e01 = e[1], e02 = e[2], e10 = e[3], e11 = e[4], e12 = e[5], e20 = e[6], e21 = e[7], e22 = e[8];
    if (L->kdiag) {
        double k0 = L->K3[0], k1 = L->K3[1], k2 = L->K3[2];
        A00 = e00 * k0, A01 = e10 * k1, A02 = e20 * k2;
        A10 = e01 * k0, A11 = e11 * k1, A12 = e21 * k2;
        A20 = e02 * k0, A21 = e12 * k1, A22 = e22 * k2;
    } else {
        const double *k = L->K;
        A00 = e00 * k[0] + e10 * k[3] + e20 * k[6];
        A01 = e00 * k[1] + e10 * k[4] + e20 * k[7];
        A02 = e00 * k[2] + e10 * k[5] + e20 * k[8];
        A10 = e01 * k[0] + e11 * k[3] + e21 * k[6];
        A11 = e01 * k[1] + e11 * k[4] + e21 * k[7];
        A12 = e01 * k[2] + e11 * k[5] + e21 * k[8];
        A20 = e02 * k[0] + e12 * k[3] + e22 * k[6];
        A21 = e02 * k[1] + e12 * k[4] + e22 * k[7];
        A22 = e02 * k[2] + e12 * k[5] + e22 * k[8];
    }
    gx = 0.5 * (A21 - A12);
    gy = 0.5 * (A02 - A20);
    gz = 0.5 * (A10 - A01);
    qx = e00 * ax + e10 * ay + e20 * az;
    qy = e01 * ax + e11 * ay + e21 * az;
    qz = e02 * ax + e12 * ay + e22 * az;
    ux = w[0] - qx, uy = w[1] - qy, uz = w[2] - qz;
    tr = A00 + A11 + A22;
    hx = -0.5 * (tr * ux - (A00 * ux + A01 * uy + A02 * uz));
    hy = -0.5 * (tr * uy - (A10 * ux + A11 * uy + A12 * uz));
    hz = -0.5 * (tr * uz - (A20 * ux + A21 * uy + A22 * uz));
    O[0] = gx + qx, O[1] = gy + qy, O[2] = gz + qz;
    O[3] = hx - (uy * qz - uz * qy) + (e00 * bx + e10 * by + e20 * bz);
    O[4] = hy - (uz * qx - ux * qz) + (e01 * bx + e11 * by + e21 * bz);
    O[5] = hz - (ux * qy - uy * qx) + (e02 * bx + e12 * by + e22 * bz);
    memcpy(O + 6, e, 9 * sizeof(double));
    O[15] = gx, O[16] = gy, O[17] = gz;
    O[18] = hx, O[19] = hy, O[20] = hz;
}

/* GeodesicOuterLoop.evaluate with a = e3 (the multirotor's thrust axis) */
static int geodesic(const Law *L, const double *R, const double *w, const double *D, const double *wd,
                    const double *dwd, double *O)
{
    double e[9], cx, cy, cz, psi, av, qx, qy, qz, ux, uy, uz, px, py, pz, tr, av_dot, k2 = L->k2, k, k_dot;
    double s, t, gx, gy, gz, hx, hy, hz, dx, dy, dz, fx = wd[0], fy = wd[1], fz = wd[2];
    double bx = dwd[0], by = dwd[1], bz = dwd[2];
    attitude_error(R, D, e);
    cx = e[6], cy = e[7], cz = e[8];
    psi = 0.5 * (1.0 - cz);
    av = 0.5 * (e[3] - e[1]);
    psi = psi < 0.0 ? 0.0 : (psi > 1.0 ? 1.0 : psi);
    qx = e[0] * fx + e[3] * fy + e[6] * fz;
    qy = e[1] * fx + e[4] * fy + e[7] * fz;
    qz = e[2] * fx + e[5] * fy + e[8] * fz;
    ux = w[0] - qx, uy = w[1] - qy, uz = w[2] - qz;
    px = cy * uz - cz * uy;
    py = cz * ux - cx * uz;
    pz = cx * uy - cy * ux;
    tr = e[0] + e[4] + e[8];
    av_dot = 0.5 * (tr * uz - (e[2] * ux + e[5] * uy + e[8] * uz));
    if (L->var_k) {
        /* om**n, psi**n: float_pow on a base in [0, 1] (or NaN) and n >= 1 is C's pow */
        double om = 1.0 - psi, psi_dot;
        k = L->kmax * pow(om, L->n) + L->kmin * pow(psi, L->n);
        psi_dot = -0.5 * pz;
        k_dot = L->n * (L->kmin * pow(psi, L->n1) - L->kmax * pow(om, L->n1)) * psi_dot;
    } else {
        k = L->kmax;
        k_dot = 0.0;
    }
    s = -2.0 * k * av;
    t = -2.0 * (k * av_dot + k_dot * av);
    gx = -k2 * cy, gy = k2 * cx, gz = s;
    hx = -k2 * py, hy = k2 * px, hz = t;
    dx = -(uy * qz - uz * qy) + (e[0] * bx + e[3] * by + e[6] * bz);
    dy = -(uz * qx - ux * qz) + (e[1] * bx + e[4] * by + e[7] * bz);
    dz = -(ux * qy - uy * qx) + (e[2] * bx + e[5] * by + e[8] * bz);
    O[0] = gx + L->mask[0] * qx, O[1] = gy + L->mask[1] * qy, O[2] = gz + L->mask[2] * qz;
    O[3] = hx + L->mask[0] * dx, O[4] = hy + L->mask[1] * dy, O[5] = hz + L->mask[2] * dz;
    memcpy(O + 6, e, 9 * sizeof(double));
    O[15] = gx, O[16] = gy, O[17] = gz;
    O[18] = hx, O[19] = hy, O[20] = hz;
    return 0;
}

/* ------------------------------------------------------------------ inner rate PID, torque mode */

/* saturation flags of XAllocation.allocate_report (clip only) for the last torque */
static void allocation_flags(const Law *L, double T_c, int *pos, int *neg)
{
    double c[4], t[4], r[4], u[3], v;
    int i, j;
    c[0] = T_c;
    for (i = 0; i < 3; i++)
        c[i + 1] = L->last[i] * L->unit[i];
    for (i = 0; i < 4; i++) {
        const double *b = L->Binv + 4 * i;
        v = b[0] * c[0] + b[1] * c[1] + b[2] * c[2] + b[3] * c[3];
        t[i] = v < 0.0 ? 0.0 : (v > L->T_upper ? L->T_upper : v);
    }
    for (j = 0; j < 4; j++) {
        const double *b = L->B + 4 * j;
        r[j] = b[0] * t[0] + b[1] * t[1] + b[2] * t[2] + b[3] * t[3];
    }
    for (i = 0; i < 3; i++)
        u[i] = c[i + 1] / L->unit[i] - r[i + 1] / L->unit[i];
    if (u[0] * u[0] + u[1] * u[1] + u[2] * u[2] < 1e-6) {
        for (i = 0; i < 3; i++)
            pos[i] = neg[i] = 0;
        return;
    }
    for (i = 0; i < 3; i++) {
        pos[i] = u[i] > FLT_EPS_PX4;
        neg[i] = u[i] < -FLT_EPS_PX4;
    }
}

/* RatePID.update_floats */
static void rate_pid(Law *L, const double *ws, const double *wm, const int *sp, const int *sn, int landed,
                     double *out)
{
    const double *wp = L->has_wprev ? L->wprev : wm;
    double e, y, f, v, r;
    int i;
    for (i = 0; i < 3; i++) {
        e = ws[i] - wm[i];
        y = L->c1[i] * L->i_dwf[i] + L->c2[i] * (wm[i] - wp[i]);
        L->i_dwf[i] = y;
        out[i] = L->rp[i] * e + L->i_int[i] - L->rd[i] * y + L->rff[i] * ws[i];
        if (landed)
            continue;
        if (L->ipx4) {
            if (sp != NULL && sp[i])
                e = 0.0 < e ? 0.0 : e; /* min(e, 0.0) */
            if (sn != NULL && sn[i])
                e = 0.0 > e ? 0.0 : e; /* max(e, 0.0) */
            f = e / (400.0 * (PI / 180.0));
            r = 1.0 - f * f;
            f = r > 0.0 ? r : 0.0; /* max(0.0, r) */
            v = L->i_int[i] + f * L->ri[i] * e * L->rdt;
            if (isfinite(v)) {
                v = -L->rlim[i] > v ? -L->rlim[i] : v;
                L->i_int[i] = L->rlim[i] < v ? L->rlim[i] : v;
            }
        } else {
            v = L->i_int[i] + L->ri[i] * e * L->rdt;
            v = -L->rlim[i] > v ? -L->rlim[i] : v;
            L->i_int[i] = L->rlim[i] < v ? L->rlim[i] : v;
        }
    }
    memcpy(L->wprev, wm, 3 * sizeof(double));
    L->has_wprev = 1;
}

/* ------------------------------------------------------------------ argument reading */

static PyObject *ndarray_type; /* numpy.ndarray, or NULL */
static PyObject *s_p, *s_v, *s_q, *s_w, *s_p_d, *s_v_d, *s_a_d, *s_tolist;
static PyObject *s_cmd[14];
static const char *cmd_names[14] = {"w_v_floats", "thrust_norm", "torque_norm", "att_err", "T_c", "euler_d",
                                    "p_d", "v_d", "yaw_sp", "rate_clamped", "_f", "_rd", "_F", "_O"};

/* n floats of x, read as the Python reference reads it, with the same exception types:
 * - a 3-vector (strict): a tuple is unpacked (ValueError unless exactly 3 items, used as they are:
 *   TypeError for a non-number), an ndarray is read with tolist() and unpacked (ValueError unless
 *   3 items; here float64 through the buffer protocol, other dtypes item by item), anything else
 *   as float(x[0]), float(x[1]), float(x[2]) (the object's own IndexError, KeyError, TypeError;
 *   float()'s ValueError for a bad string);
 * - the quaternion (not strict): indexed q[0] .. q[3] and used as it is. */
/* One item of a vector as a double: an exact float as it is; else float(o) (conv: PyNumber_Float, its
 * TypeError / ValueError) or o used as a number (PyFloat_AsDouble, its TypeError). -1 with the
 * exception set on failure. The one item reader of read_vec's three loops. */
static int item_double(PyObject *o, int conv, double *out)
{
    if (PyFloat_CheckExact(o)) {
        *out = PyFloat_AS_DOUBLE(o);
        return 0;
    }
    if (conv) {
        PyObject *f = PyNumber_Float(o);
        if (f == NULL)
            return -1;
        *out = PyFloat_AS_DOUBLE(f);
        Py_DECREF(f);
        return 0;
    }
    *out = PyFloat_AsDouble(o);
    return *out == -1.0 && PyErr_Occurred() ? -1 : 0;
}

static int read_vec(PyObject *x, double *out, Py_ssize_t n, const char *name, int strict, int *defer)
{
    Py_ssize_t i, len;
    int tup = PyTuple_CheckExact(x), conv = strict && !tup;
    if (tup || PyList_CheckExact(x)) {
        len = PySequence_Fast_GET_SIZE(x);
        if (strict && tup && len != n) {
            if (defer != NULL) { /* unpacked later by the Python: raised there (step_core) */
                *defer = 1;
                memset(out, 0, n * sizeof(double));
                return 0;
            }
            PyErr_Format(PyExc_ValueError, "%s must have %zd components, got %zd", name, n, len);
            return -1;
        }
        if (len < n) {
            PyErr_Format(PyExc_IndexError, "%s: index out of range (%zd components)", name, len);
            return -1;
        }
        PyObject **items = PySequence_Fast_ITEMS(x);
        for (i = 0; i < n; i++) {
            if (item_double(items[i], conv, out + i) < 0) {
                if (conv || defer == NULL || !tup)
                    return -1;
                /* a tuple's items are used as they are: the TypeError comes with the arithmetic */
                PyErr_Clear();
                *defer = 2;
                out[i] = 0.0;
            }
        }
        return 0;
    }
    conv = strict;
    if (ndarray_type != NULL && Py_TYPE(x) == (PyTypeObject *)ndarray_type) {
        /* an ndarray (exactly): float64 through the buffer protocol; other dtypes item by item */
        Py_buffer view;
        if (PyObject_GetBuffer(x, &view, PyBUF_RECORDS_RO) == 0) {
            if (view.ndim != 1) {
                /* 3-vector: tolist() then unpacking, ValueError for a wrong count of rows;
                 * quaternion: q[3] of too few rows (or of a 0-d array) is an IndexError */
                PyObject *exc = PyExc_TypeError;
                if (strict && view.ndim >= 2 && view.shape[0] != n)
                    exc = PyExc_ValueError;
                if (!strict && (view.ndim == 0 || view.shape[0] < n))
                    exc = PyExc_IndexError;
                else if (!strict && n == 3) /* the excitation: w_v + rows, compared: "truth value ambiguous" */
                    exc = PyExc_ValueError;
                PyBuffer_Release(&view);
                if (strict && defer != NULL) { /* tolist() now, the unpacking later */
                    *defer = exc == PyExc_ValueError ? 1 : 2;
                    memset(out, 0, n * sizeof(double));
                    return 0;
                }
                PyErr_Format(exc, "%s must be a vector of %zd floats", name, n);
                return -1;
            }
            if (strict ? view.shape[0] != n : view.shape[0] < n) {
                if (strict && defer != NULL) {
                    PyBuffer_Release(&view);
                    *defer = 1;
                    memset(out, 0, n * sizeof(double));
                    return 0;
                }
                PyErr_Format(strict ? PyExc_ValueError : PyExc_IndexError, "%s must have %zd components, got %zd",
                             name, n, view.shape[0]);
                PyBuffer_Release(&view);
                return -1;
            }
            if (view.format != NULL && strcmp(view.format, "d") == 0 && view.itemsize == (Py_ssize_t)sizeof(double)) {
                for (i = 0; i < n; i++)
                    memcpy(out + i, (const char *)view.buf + i * view.strides[0], sizeof(double));
                PyBuffer_Release(&view);
                return 0;
            }
            PyBuffer_Release(&view);
        } else {
            PyErr_Clear();
        }
    }
    /* anything else: x[i] for i < n, then float() (3-vectors) or used as it is (the quaternion),
     * as the Python does: the object's own IndexError / KeyError / TypeError */
    if (!conv) { /* q[0], q[1], q[2], q[3] first, then the arithmetic */
        PyObject *items[4] = {NULL, NULL, NULL, NULL};
        int r = 0;
        for (i = 0; i < n && i < 4 && r == 0; i++) {
            PyObject *k = PyLong_FromSsize_t(i);
            items[i] = k == NULL ? NULL : PyObject_GetItem(x, k);
            Py_XDECREF(k);
            if (items[i] == NULL)
                r = -1;
        }
        for (i = 0; i < n && i < 4 && r == 0; i++)
            r = item_double(items[i], 0, out + i);
        for (i = 0; i < 4; i++)
            Py_XDECREF(items[i]);
        return r;
    }
    for (i = 0; i < n; i++) { /* (conv here) x[i], then float() */
        PyObject *k = PyLong_FromSsize_t(i), *o;
        int r;
        if (k == NULL)
            return -1;
        o = PyObject_GetItem(x, k);
        Py_DECREF(k);
        if (o == NULL)
            return -1;
        r = item_double(o, 1, out + i);
        Py_DECREF(o);
        if (r < 0)
            return -1;
    }
    return 0;
}

static int read_attr_vec(PyObject *obj, PyObject *name, AttrCache *c, double *out, Py_ssize_t n, PyObject **keep,
                         int *defer)
{
    PyObject *x = fast_attr(obj, name, c);
    int r;
    if (x == NULL)
        return -1;
    r = read_vec(x, out, n, PyUnicode_AsUTF8(name), n == 3, defer);
    if (keep != NULL && r == 0)
        *keep = x; /* a new reference */
    else
        Py_DECREF(x);
    return r;
}

static AttrCache ac_1 = {NULL, -1, 0, 0}, ac_2 = {NULL, -1, 0, 0}, ac_3 = {NULL, -1, 0, 0}, ac_4 = {NULL, -1, 0, 0}, ac_5 = {NULL, -1, 0, 0};

static PyObject *floats_tuple(const double *x, Py_ssize_t n)
{
    PyObject *t = PyTuple_New(n);
    Py_ssize_t i;
    if (t == NULL)
        return NULL;
    for (i = 0; i < n; i++) {
        PyObject *f = PyFloat_FromDouble(x[i]);
        if (f == NULL) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

/* ------------------------------------------------------------------ the step */

/* read_vec's deferred errors of a stage's inputs, where the Python meets them: first the
 * unpacking `x, y, z = v` of each (ValueError, code 1), then the arithmetic on a non-number
 * (TypeError, code 2) */
static int unpacked(const int *dfr, const int *which, int n, const char *const *names)
{
    int pass, i;
    for (pass = 1; pass <= 2; pass++)
        for (i = 0; i < n; i++)
            if (dfr[which[i]] == pass) {
                PyErr_Format(pass == 1 ? PyExc_ValueError : PyExc_TypeError,
                             pass == 1 ? "%s must have 3 components" : "%s: not a vector of 3 numbers", names[i]);
                return -1;
            }
    return 0;
}

/* deferred unpacking errors of the inputs, in the Python's order of use */
enum { D_V, D_W, D_AD, D_P, D_PD, D_VD, D_N };

static int step_core(Law *L, const double *q, const double *v_in, const double *w, const double *ad_in,
                     PyObject *st, PyObject *pd_obj, PyObject *vd_obj, int *dfr, PyObject *sp,
                     PyObject **yaw_obj, double dt,
                     PyObject *exc_obj, int landed, double *R_d, double *T_c, double *f, double *O, double *wv,
                     int *clamped, double *th, double *torque, double *att_err, double *euler)
{
    double p[3], pd[3], vd[3], R[9], ad[3], nq, qw, qx, qy, qz, lo = 0.1 * L->dtn, hi = 10.0 * L->dtn, x, r20, mr = L->max_rate;
    const double *wd, *dwd;
    static const double zeros[3] = {0.0, 0.0, 0.0};
    double a, b, c, yaw, exc[3];
    if (!(dt >= lo))
        dt = lo;
    else if (dt > hi)
        dt = hi;
    /* _quat_flat (Eq. (A.3)) */
    qw = q[0], qx = q[1], qy = q[2], qz = q[3];
    M1(nq, sqrt, qw * qw + qx * qx + qy * qy + qz * qz, 0);
    if (nq == 0.0)
        nq = 1.0;
    qw = qw / nq, qx = qx / nq, qy = qy / nq, qz = qz / nq;
    R[0] = 1 - 2 * (qy * qy + qz * qz), R[1] = 2 * (qx * qy - qw * qz), R[2] = 2 * (qx * qz + qw * qy);
    R[3] = 2 * (qx * qy + qw * qz), R[4] = 1 - 2 * (qx * qx + qz * qz), R[5] = 2 * (qy * qz - qw * qx);
    R[6] = 2 * (qx * qz - qw * qy), R[7] = 2 * (qy * qz + qw * qx), R[8] = 1 - 2 * (qx * qx + qy * qy);
    memcpy(ad, ad_in, sizeof ad);
    if (L->drag) { /* FlightController._drag_feedforward */
        static const int which[2] = {D_V, D_AD};
        static const char *const names[2] = {"v", "a_d"};
        if (unpacked(dfr, which, 2, names) < 0)
            return -1;
        double vx = v_in[0], vy = v_in[1], vz = v_in[2], bx, by, bz, k, sq, im = L->inv_m;
        bx = L->Cp[0] * (R[0] * vx + R[3] * vy + R[6] * vz);
        by = L->Cp[1] * (R[1] * vx + R[4] * vy + R[7] * vz);
        bz = L->Cp[2] * (R[2] * vx + R[5] * vy + R[8] * vz);
        M1(sq, sqrt, vx * vx + vy * vy + vz * vz, 0);
        k = L->ca * sq;
        ad[0] = ad_in[0] + im * (R[0] * bx + R[1] * by + R[2] * bz + k * vx);
        ad[1] = ad_in[1] + im * (R[3] * bx + R[4] * by + R[5] * bz + k * vy);
        ad[2] = ad_in[2] + im * (R[6] * bx + R[7] * by + R[8] * bz + k * vz);
    }
    /* _floats3(state.p), _floats3(p_d), _floats3(v_d): the arguments of update_floats */
    if (read_attr_vec(st, s_p, &ac_1, p, 3, NULL, &dfr[D_P]) < 0 || read_vec(pd_obj, pd, 3, "p_d", 1, &dfr[D_PD]) < 0 ||
        read_vec(vd_obj, vd, 3, "v_d", 1, &dfr[D_VD]) < 0)
        return -1;
    {
        static const int which[5] = {D_P, D_V, D_PD, D_VD, D_AD};
        static const char *const names[5] = {"p", "v", "p_d", "v_d", "a_d"};
        if (unpacked(dfr, which, 5, names) < 0)
            return -1;
    }
    if (position_update(L, p, v_in, pd, vd, ad, dt, f) < 0)
        return -1;
    { /* yaw_d = float(sp.yaw_d), after the position step as in the Python */
        PyObject *yf;
        static AttrCache c_yaw = {NULL, -1, 0, 0};
        static PyObject *s_yaw_d = NULL;
        if (s_yaw_d == NULL && (s_yaw_d = PyUnicode_InternFromString("yaw_d")) == NULL)
            return -1;
        *yaw_obj = fast_attr(sp, s_yaw_d, &c_yaw);
        if (*yaw_obj == NULL)
            return -1;
        yf = PyNumber_Float(*yaw_obj);
        if (yf == NULL)
            return -1;
        Py_SETREF(*yaw_obj, yf);
        yaw = PyFloat_AS_DOUBLE(yf);
    }
    if ((L->lee ? attitude_lee : attitude_px4)(f[0], f[1], f[2], yaw, R_d, T_c) < 0)
        return -1;
    if (L->feedforward) {
        if (filter_update(L, R_d, dt) < 0)
            return -1;
        wd = L->f_out + 9;
        dwd = L->f_out + 12;
    } else {
        wd = dwd = zeros;
    }
    {
        static const int which[1] = {D_W};
        static const char *const names[1] = {"w"};
        if (unpacked(dfr, which, 1, names) < 0) /* the outer loop unpacks w */
            return -1;
    }
    if (L->geodesic)
        geodesic(L, R, w, R_d, wd, dwd, O);
    else
        hierarchical(L, R, w, R_d, wd, dwd, O);
    a = O[0], b = O[1], c = O[2];
    if (exc_obj != Py_None && !L->torque) { /* excitation read where the Python reads it */
        if (read_vec(exc_obj, exc, 3, "excitation", 0, NULL) < 0)
            return -1;
        a += exc[0], b += exc[1], c += exc[2];
    }
    *clamped = 0;
    if (a > mr || a < -mr || b > mr || b < -mr || c > mr || c < -mr) {
        *clamped = 1;
        a = a > mr ? mr : (a < -mr ? -mr : a);
        b = b > mr ? mr : (b < -mr ? -mr : b);
        c = c > mr ? mr : (c < -mr ? -mr : c);
    }
    wv[0] = a, wv[1] = b, wv[2] = c;
    x = *T_c * L->inv4;
    *th = x < 0.0 ? 0.0 : (x > 1.0 ? 1.0 : x);
    if (L->torque) {
        int sp[3], sn[3], have = 0, i;
        double u[3];
        if (L->alloc && L->has_last) {
            allocation_flags(L, *T_c, sp, sn);
            have = 1;
        }
        rate_pid(L, wv, w, have ? sp : NULL, have ? sn : NULL, landed, u);
        if (exc_obj != Py_None) {
            if (read_vec(exc_obj, exc, 3, "excitation", 0, NULL) < 0)
                return -1;
            u[0] += exc[0], u[1] += exc[1], u[2] += exc[2];
        }
        for (i = 0; i < 3; i++) {
            torque[i] = u[i] < -1.0 ? -1.0 : (u[i] > 1.0 ? 1.0 : u[i]);
            L->last[i] = torque[i];
        }
        L->has_last = 1;
    }
    x = 6.0 - 2.0 * (O[6] + O[10] + O[14]);
    M1(x, sqrt, 0.0 > x ? 0.0 : x, 0);
    *att_err = 0.25 * x;
    r20 = R_d[6];
    euler[0] = m_atan2(R_d[7], R_d[8]);
    M1(euler[1], asin, r20 > 1.0 ? -1.0 : (r20 < -1.0 ? 1.0 : -r20), 0);
    euler[2] = m_atan2(R_d[3], R_d[0]);
    return 0;
}

/* Law.step(state, setpoint, dt, excitation=None) -> Command: FlightController.step (the setpoint is
   required: the controller has no trajectory, the flight plan gives the setpoints) */
#define STEP_SIG "step(state, setpoint, dt, excitation=None)"
static PyObject *Law_step(Law *L, PyObject *const *args, Py_ssize_t nargs, PyObject *kwnames)
{
    double q[4], v[3], w[3], ad[3], dt, R_d[9], T_c, f[3], O[21], wv[3];
    double th, torque[3], att, euler[3];
    int clamped, landed = L->landed;
    PyObject *pd_obj = NULL, *vd_obj = NULL, *yaw_obj = NULL, *cmd = NULL, *val[14] = {NULL};
    PyObject *a[4] = {NULL, NULL, NULL, Py_None};
    int i;
    Py_ssize_t nkw = kwnames == NULL ? 0 : PyTuple_GET_SIZE(kwnames);
    if (nargs > 4) { /* (fewer: the rest by keyword, checked below) */
        PyErr_SetString(PyExc_TypeError, STEP_SIG);
        return NULL;
    }
    for (i = 0; i < nargs; i++)
        a[i] = args[i];
    for (i = 0; i < nkw; i++) {
        const char *k = PyUnicode_AsUTF8(PyTuple_GET_ITEM(kwnames, i));
        int j = k == NULL ? -1 : strcmp(k, "setpoint") == 0 ? 1 : strcmp(k, "excitation") == 0 ? 3
              : strcmp(k, "state") == 0 ? 0 : strcmp(k, "dt") == 0 ? 2 : -1;
        if (j < 0 || j < nargs) {
            if (!PyErr_Occurred())
                PyErr_Format(PyExc_TypeError, "step() got an unexpected or repeated keyword argument %s", k);
            return NULL;
        }
        a[j] = args[nargs + i];
    }
    if (a[0] == NULL || a[1] == NULL || a[2] == NULL) {
        PyErr_SetString(PyExc_TypeError, STEP_SIG);
        return NULL;
    }
    if (a[1] == Py_None) { /* as FlightController.step_python (controller.py's _NO_SETPOINT) */
        PyErr_SetString(PyExc_TypeError,
                        "step() needs a setpoint: the controller has no trajectory (the flight plan gives the setpoints)");
        return NULL;
    }
    if (PyFloat_CheckExact(a[2])) {
        dt = PyFloat_AS_DOUBLE(a[2]);
    } else { /* the Python's comparisons `not dt >= lo`, `dt > hi` on the object itself */
        PyObject *lim = PyFloat_FromDouble(0.1 * L->dtn);
        int r = lim == NULL ? -1 : PyObject_RichCompareBool(a[2], lim, Py_GE);
        Py_XDECREF(lim);
        if (r < 0)
            return NULL;
        if (r == 0) {
            dt = 0.1 * L->dtn;
        } else {
            lim = PyFloat_FromDouble(10.0 * L->dtn);
            r = lim == NULL ? -1 : PyObject_RichCompareBool(a[2], lim, Py_GT);
            Py_XDECREF(lim);
            if (r < 0)
                return NULL;
            dt = r ? 10.0 * L->dtn : PyFloat_AsDouble(a[2]);
            if (dt == -1.0 && PyErr_Occurred())
                return NULL;
        }
    }
    PyObject *st = a[0], *sp = a[1];
    int dfr[D_N] = {0};
    /* the Python's order: sp.p_d, sp.v_d; state.q, state.v, state.w, sp.a_d; state.p, then p_d, v_d */
    static AttrCache c_pd = {NULL, -1, 0, 0}, c_vd = {NULL, -1, 0, 0};
    pd_obj = fast_attr(sp, s_p_d, &c_pd);
    if (pd_obj == NULL)
        goto fail;
    vd_obj = fast_attr(sp, s_v_d, &c_vd);
    if (vd_obj == NULL)
        goto fail;
    if (read_attr_vec(st, s_q, &ac_2, q, 4, NULL, NULL) < 0 || read_attr_vec(st, s_v, &ac_3, v, 3, NULL, &dfr[D_V]) < 0 ||
        read_attr_vec(st, s_w, &ac_4, w, 3, NULL, &dfr[D_W]) < 0 || read_attr_vec(sp, s_a_d, &ac_5, ad, 3, NULL, &dfr[D_AD]) < 0)
        goto fail;
    if (step_core(L, q, v, w, ad, st, pd_obj, vd_obj, dfr, sp, &yaw_obj, dt, a[3], landed, R_d, &T_c, f, O,
                  wv, &clamped, &th, torque, &att, euler) < 0)
        goto fail;
    /* the Command */
    val[0] = floats_tuple(wv, 3);
    val[1] = PyFloat_FromDouble(th);
    if (L->torque) {
        PyObject *t = floats_tuple(torque, 3);
        if (t == NULL)
            goto fail;
        val[2] = PyObject_CallOneArg(L->np_array, t);
        Py_DECREF(t);
    } else {
        val[2] = Py_NewRef(Py_None);
    }
    val[3] = PyFloat_FromDouble(att);
    val[4] = PyFloat_FromDouble(T_c);
    val[5] = floats_tuple(euler, 3);
    val[6] = pd_obj, pd_obj = NULL;
    val[7] = vd_obj, vd_obj = NULL;
    val[8] = yaw_obj, yaw_obj = NULL;
    val[9] = PyBool_FromLong(clamped);
    val[10] = floats_tuple(f, 3);
    val[11] = PyBytes_FromStringAndSize((const char *)R_d, sizeof R_d);
    val[12] = L->feedforward ? PyBytes_FromStringAndSize((const char *)L->f_out, 15 * sizeof(double))
                             : Py_NewRef(Py_None);
    val[13] = PyBytes_FromStringAndSize((const char *)O, sizeof O);
    for (i = 0; i < 14; i++)
        if (val[i] == NULL)
            goto fail;
    cmd = ((PyTypeObject *)L->cmd_type)->tp_alloc((PyTypeObject *)L->cmd_type, 0);
    if (cmd == NULL)
        goto fail;
    for (i = 0; i < 14; i++) {
        if (L->cmd_off[i] > 0) { /* the slot itself (a fresh object: the slot is empty) */
            *(PyObject **)((char *)cmd + L->cmd_off[i]) = val[i];
            val[i] = NULL;
        } else if (PyObject_SetAttr(cmd, s_cmd[i], val[i]) < 0) {
            Py_CLEAR(cmd);
            goto fail;
        }
    }
fail:
    for (i = 0; i < 14; i++)
        Py_XDECREF(val[i]);
    Py_XDECREF(pd_obj);
    Py_XDECREF(vd_obj);
    Py_XDECREF(yaw_obj);
    return cmd;
}

/* ------------------------------------------------------------------ state, construction */

static void law_reset(Law *L)
{
    int i;
    for (i = 0; i < 3; i++) {
        L->ai[i] = 0.0;
        L->i_int[i] = 0.0;
        L->i_dwf[i] = 0.0;
    }
    L->has_s4 = 0;
    L->tilt_limited = L->thrust_limited = 0;
    L->f_init = 0;
    L->ncoef = 0;
    L->has_wprev = 0;
    /* the last torque is kept, as FlightController.reset keeps _last_torque */
}

static PyObject *Law_reset(Law *L, PyObject *Py_UNUSED(ignored))
{
    law_reset(L);
    Py_RETURN_NONE;
}

#define TUP(x, n) floats_tuple((x), (n))

/* Law.get_state() -> dict: the state as the Python objects keep it */
static PyObject *Law_get_state(Law *L, PyObject *Py_UNUSED(ignored))
{
    PyObject *d = PyDict_New(), *o;
    if (d == NULL)
        return NULL;
#define PUT(key, expr)                                        \
    do {                                                      \
        o = (expr);                                           \
        if (o == NULL || PyDict_SetItemString(d, key, o) < 0) { \
            Py_XDECREF(o);                                    \
            Py_DECREF(d);                                     \
            return NULL;                                      \
        }                                                     \
        Py_DECREF(o);                                         \
    } while (0)
    PUT("ai", TUP(L->ai, 3));
    PUT("s4", L->has_s4 ? TUP(L->s4, 6) : Py_NewRef(Py_None));
    PUT("tilt_limited", PyBool_FromLong(L->tilt_limited));
    PUT("thrust_limited", PyBool_FromLong(L->thrust_limited));
    if (L->f_init) {
        PUT("f_out", TUP(L->f_out, 15));
        PUT("f_Rd", TUP(L->f_Rd, 9));
        PUT("f_eps", TUP(L->f_eps, 3));
        PUT("f_rc", TUP(L->f_rc, 3));
        PUT("f_w", TUP(L->f_w, 3));
    } else {
        PUT("f_out", Py_NewRef(Py_None));
    }
    PUT("i_int", TUP(L->i_int, 3));
    PUT("i_dwf", TUP(L->i_dwf, 3));
    PUT("i_wprev", L->has_wprev ? TUP(L->wprev, 3) : Py_NewRef(Py_None));
    PUT("last_torque", L->has_last ? TUP(L->last, 3) : Py_NewRef(Py_None));
#undef PUT
    return d;
}

static int cfg_d(PyObject *cfg, const char *key, double *out)
{
    PyObject *o = PyDict_GetItemString(cfg, key);
    if (o == NULL) {
        PyErr_Format(PyExc_KeyError, "law config: missing %s", key);
        return -1;
    }
    *out = PyFloat_AsDouble(o);
    if (*out == -1.0 && PyErr_Occurred())
        return -1;
    return 0;
}

static int cfg_i(PyObject *cfg, const char *key, int *out)
{
    double x;
    if (cfg_d(cfg, key, &x) < 0)
        return -1;
    *out = x != 0.0;
    return 0;
}

static int cfg_v(PyObject *cfg, const char *key, double *out, Py_ssize_t n)
{
    PyObject *o = PyDict_GetItemString(cfg, key);
    if (o == NULL) {
        PyErr_Format(PyExc_KeyError, "law config: missing %s", key);
        return -1;
    }
    return read_vec(o, out, n, key, 1, NULL);
}

static PyObject *Law_get_landed(Law *L, void *c) { return PyBool_FromLong(L->landed); }

static int Law_set_landed(Law *L, PyObject *v, void *c)
{
    int b = v == NULL ? 0 : PyObject_IsTrue(v);
    if (b < 0)
        return -1;
    L->landed = b;
    return 0;
}

static PyGetSetDef Law_getset[] = {
    {"landed", (getter)Law_get_landed, (setter)Law_set_landed, "Hold the rate integrator (torque mode).", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static void Law_dealloc(Law *L)
{
    Py_XDECREF(L->logm);
    Py_XDECREF(L->cmd_type);
    Py_XDECREF(L->np_array);
    Py_TYPE(L)->tp_free((PyObject *)L);
}

/* Law(config: dict, logm, command_type, np_array) */
static PyObject *Law_new(PyTypeObject *type, PyObject *args, PyObject *kwds)
{
    PyObject *cfg, *logm, *cmd_type, *np_array;
    Law *L;
    if (!PyArg_ParseTuple(args, "O!OO!O:Law", &PyDict_Type, &cfg, &logm, &PyType_Type, &cmd_type, &np_array))
        return NULL;
    if (!PyCallable_Check(logm) || !PyCallable_Check(np_array)) {
        PyErr_SetString(PyExc_TypeError, "logm and np_array must be callable");
        return NULL;
    }
    if (ndarray_type == NULL) {
        PyObject *np = PyImport_ImportModule("numpy");
        if (np == NULL)
            return NULL;
        ndarray_type = PyObject_GetAttrString(np, "ndarray");
        Py_DECREF(np);
        if (ndarray_type == NULL)
            return NULL;
    }
    L = (Law *)type->tp_alloc(type, 0);
    if (L == NULL)
        return NULL;
    L->logm = Py_NewRef(logm);
    L->cmd_type = Py_NewRef(cmd_type);
    L->np_array = Py_NewRef(np_array);
    if (cfg_d(cfg, "dtn", &L->dtn) < 0 || cfg_i(cfg, "drag", &L->drag) < 0 || cfg_d(cfg, "inv_m", &L->inv_m) < 0 ||
        cfg_v(cfg, "Cp", L->Cp, 3) < 0 || cfg_d(cfg, "ca", &L->ca) < 0 || cfg_d(cfg, "mass", &L->mass) < 0 ||
        cfg_d(cfg, "g", &L->g) < 0 || cfg_v(cfg, "kp", L->kp, 3) < 0 || cfg_v(cfg, "kd", L->kd, 3) < 0 ||
        cfg_v(cfg, "ki", L->ki, 3) < 0 || cfg_v(cfg, "i_limit", L->ilim, 3) < 0 ||
        cfg_d(cfg, "tan_tilt", &L->tan_tilt) < 0 || cfg_d(cfg, "thrust_min", &L->tmin) < 0 ||
        cfg_d(cfg, "thrust_max", &L->tmax) < 0 || cfg_i(cfg, "px4", &L->px4) < 0 ||
        cfg_i(cfg, "lee", &L->lee) < 0 || cfg_i(cfg, "feedforward", &L->feedforward) < 0 ||
        cfg_d(cfg, "omega_n", &L->wn) < 0 || cfg_d(cfg, "wn2", &L->wn2) < 0 || cfg_d(cfg, "c2xwn", &L->c2xwn) < 0 ||
        cfg_d(cfg, "sub2", &L->sub2) < 0 || cfg_d(cfg, "max_substep_angle", &L->msa) < 0 ||
        cfg_i(cfg, "geodesic", &L->geodesic) < 0 || cfg_d(cfg, "max_rate", &L->max_rate) < 0 ||
        cfg_d(cfg, "inv_4tmax", &L->inv4) < 0 || cfg_i(cfg, "torque", &L->torque) < 0)
        goto fail;
    if (L->px4) {
        double lim[3];
        if (cfg_v(cfg, "kpp", L->kpp, 3) < 0 || cfg_v(cfg, "c", L->cw, 3) < 0 || cfg_d(cfg, "v_tau", &L->v_tau) < 0 ||
            cfg_d(cfg, "inv_is2", &L->inv_is2) < 0 || cfg_v(cfg, "vel_lim", lim, 3) < 0)
            goto fail;
        /* NaN: no limit (the Python's None) */
        L->has_xy = !isnan(lim[0]);
        L->lim_xy = lim[0];
        L->has_z = !isnan(lim[1]);
        L->lim_up = lim[1];
        L->lim_dn = lim[2];
    }
    if (L->geodesic) {
        if (cfg_d(cfg, "k2", &L->k2) < 0 || cfg_d(cfg, "k_max", &L->kmax) < 0 || cfg_d(cfg, "k_min", &L->kmin) < 0 ||
            cfg_d(cfg, "n", &L->n) < 0 || cfg_d(cfg, "n1", &L->n1) < 0 || cfg_v(cfg, "mask", L->mask, 3) < 0 ||
            cfg_i(cfg, "variable_k", &L->var_k) < 0)
            goto fail;
    } else {
        if (cfg_v(cfg, "K", L->K, 9) < 0 || cfg_i(cfg, "K_is_diag", &L->kdiag) < 0)
            goto fail;
        if (L->kdiag && cfg_v(cfg, "K_diag", L->K3, 3) < 0)
            goto fail;
    }
    if (L->torque) {
        if (cfg_v(cfg, "r_p", L->rp, 3) < 0 || cfg_v(cfg, "r_i", L->ri, 3) < 0 || cfg_v(cfg, "r_d", L->rd, 3) < 0 ||
            cfg_v(cfg, "r_ff", L->rff, 3) < 0 || cfg_v(cfg, "r_lim", L->rlim, 3) < 0 ||
            cfg_v(cfg, "r_c1", L->c1, 3) < 0 || cfg_v(cfg, "r_c2", L->c2, 3) < 0 || cfg_d(cfg, "r_dt", &L->rdt) < 0 ||
            cfg_i(cfg, "r_px4", &L->ipx4) < 0 || cfg_i(cfg, "alloc", &L->alloc) < 0)
            goto fail;
        if (L->alloc && (cfg_v(cfg, "Binv", L->Binv, 16) < 0 || cfg_v(cfg, "B", L->B, 16) < 0 ||
                         cfg_d(cfg, "T_upper", &L->T_upper) < 0 || cfg_v(cfg, "unit", L->unit, 3) < 0))
            goto fail;
    }
    if (!(L->wn2 > 0.0) || !(L->dtn > 0.0) || !(L->msa > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "law config: omega_n, dtn and max_substep_angle must be positive");
        goto fail;
    }
    /* the Command's __slots__ are member descriptors of its type: write them by offset */
    for (int i = 0; i < 14; i++) {
        PyObject *d = PyDict_GetItemWithError(((PyTypeObject *)cmd_type)->tp_dict, s_cmd[i]);
        L->cmd_off[i] = 0;
        if (d == NULL && PyErr_Occurred())
            goto fail;
        if (d != NULL && Py_IS_TYPE(d, &PyMemberDescr_Type)) {
            PyMemberDef *m = ((PyMemberDescrObject *)d)->d_member;
            if (m->type == T_OBJECT_EX && !(m->flags & READONLY) && m->offset > 0)
                L->cmd_off[i] = m->offset;
        }
    }
    law_reset(L);
    L->has_last = 0;
    return (PyObject *)L;
fail:
    Py_DECREF(L);
    return NULL;
}

static PyMethodDef Law_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Law_step, METH_FASTCALL | METH_KEYWORDS,
     STEP_SIG " -> Command: FlightController.step."},
    {"reset", (PyCFunction)Law_reset, METH_NOARGS, "Forget the integrators and the filter (FlightController.reset)."},
    {"get_state", (PyCFunction)Law_get_state, METH_NOARGS, "The state as a dict of float tuples."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject LawType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "offboard.native._law.Law",
    .tp_basicsize = sizeof(Law),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The per-step control law of FlightController, compiled (see offboard/native/law.c).",
    .tp_new = Law_new,
    .tp_dealloc = (destructor)Law_dealloc,
    .tp_methods = Law_methods,
    .tp_getset = Law_getset,
};

/* hypot(x, y): math.hypot as the kernel computes it (for the tests) */
static PyObject *mod_hypot(PyObject *self, PyObject *args)
{
    double x, y;
    if (!PyArg_ParseTuple(args, "dd:hypot", &x, &y))
        return NULL;
    return PyFloat_FromDouble(py_hypot(x, y));
}

static PyMethodDef mod_methods[] = {
    {"hypot", mod_hypot, METH_VARARGS, "math.hypot(x, y) as the kernel computes it (CPython 3.11's algorithm)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef lawmodule = {
    PyModuleDef_HEAD_INIT, "_law", "The whole per-step control law of a flight, compiled (law.c).", -1, mod_methods,
};

PyMODINIT_FUNC PyInit__law(void)
{
    PyObject *m;
    int i;
    if (PyType_Ready(&LawType) < 0)
        return NULL;
    s_p = PyUnicode_InternFromString("p");
    s_v = PyUnicode_InternFromString("v");
    s_q = PyUnicode_InternFromString("q");
    s_w = PyUnicode_InternFromString("w");
    s_p_d = PyUnicode_InternFromString("p_d");
    s_v_d = PyUnicode_InternFromString("v_d");
    s_a_d = PyUnicode_InternFromString("a_d");
    s_tolist = PyUnicode_InternFromString("tolist");
    for (i = 0; i < 14; i++)
        if ((s_cmd[i] = PyUnicode_InternFromString(cmd_names[i])) == NULL)
            return NULL;
    m = PyModule_Create(&lawmodule);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "Law", (PyObject *)&LawType) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
