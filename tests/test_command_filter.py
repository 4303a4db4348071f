"""Geometric command filter (2.37)-(2.38): tracking, steady rate, frequency response (3.69)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from offboard.control.command_filter import GeometricCommandFilter
from offboard.control.so3 import expm_so3, hat, is_rotation, rotation_angle, vee

R0 = expm_so3(np.array([0.7, -1.2, 2.1]))


def _angle(R):
    """Rotation angle by atan2 (accurate near 0, unlike acos of the trace)."""
    v = vee(R - R.T)
    return math.atan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(R) - 1.0))


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("use_reset", [False, True])
def test_constant_Rd_from_Rd_stays_exactly(use_reset):
    f = GeometricCommandFilter(30.0)
    if use_reset:
        f.reset(R0)
    R_f, w_f, dw_f = f.update(R0, 0.004)  # first call without reset: initializes on R_d
    np.testing.assert_array_equal(R_f, R0)
    np.testing.assert_array_equal(w_f, np.zeros(3))
    np.testing.assert_array_equal(dw_f, np.zeros(3))
    for _ in range(2000):
        R_f, w_f, dw_f = f.update(R0, 0.004)
    np.testing.assert_array_equal(R_f, R0)
    np.testing.assert_array_equal(w_f, np.zeros(3))
    np.testing.assert_array_equal(dw_f, np.zeros(3))


@pytest.mark.parametrize("dt", [0.004, 0.001])
def test_converges_from_90_deg(dt):
    """omega_n = 30 rad/s, xi = 1: from 90 deg away with zero rate the error falls below 1e-6."""
    f = GeometricCommandFilter(30.0, 1.0)
    n = _unit([1.0, -2.0, 0.5])
    f.reset(R0 @ expm_so3(0.5 * math.pi * n))
    T = 1.5
    errs = []
    for _ in range(int(round(T / dt))):
        R_f, w_f, dw_f = f.update(R0, dt)
        errs.append(_angle(R0.T @ R_f))
    errs = np.array(errs)
    assert errs[-1] < 1e-6 and np.linalg.norm(w_f) < 1e-6 and np.linalg.norm(dw_f) < 1e-4
    # critically damped, from rest: the error decreases monotonically (no overshoot)
    live = errs > 1e-12
    assert np.all(np.diff(errs[live]) < 0.0)
    assert is_rotation(R_f, 1e-12)


def test_unconditionally_stable_at_large_omega_n_dt():
    """omega_n dt = 2, where semi-implicit Euler diverges (|det| = |1 - 2 xi wn dt| = 3): the
    exponential integrator converges, without overshoot."""
    f = GeometricCommandFilter(100.0, 1.0)
    f.reset(R0 @ expm_so3(np.array([0.3, 0.2, -0.4])))
    errs = []
    for _ in range(200):
        R_f, w_f, _ = f.update(R0, 0.02)
        errs.append(_angle(R0.T @ R_f))
    assert errs[-1] < 1e-12 and np.linalg.norm(w_f) < 1e-10
    errs = np.array(errs)
    assert np.all(np.diff(errs[errs > 1e-13]) < 0.0)


@pytest.mark.parametrize("dt", [0.004, 0.001])
def test_constant_rate_Rd_gives_w_f_equal_w0(dt):
    """R_d = R0 expm(t S(w0)): w_f -> w0, dw_f -> 0, and the filter lags by a fixed rotation
    with S^-1(skew(R_e^f)) = -2 xi w0 / omega_n (the steady state of (2.37b))."""
    wn, xi = 30.0, 1.0
    w0 = np.array([0.5, -0.3, 0.8])
    f = GeometricCommandFilter(wn, xi)
    T = 3.0
    N = int(round(T / dt))
    for k in range(N + 1):
        R_d = R0 @ expm_so3(w0 * (k * dt))
        R_f, w_f, dw_f = f.update(R_d, dt)
    np.testing.assert_allclose(w_f, w0, atol=1e-9)
    np.testing.assert_allclose(dw_f, 0.0, atol=1e-7)
    R_e = R_d.T @ R_f
    np.testing.assert_allclose(vee(0.5 * (R_e - R_e.T)), -2 * xi * w0 / wn, atol=1e-9)


def _freq_point(wn, xi, dt, W, amp=1e-3, settle=0.6, periods=4):
    """Drive theta_d = amp sin(W t) about a fixed axis (left of R0), fit w_f, return z/F(jW)."""
    n = _unit([0.3, 1.0, -0.6])
    f = GeometricCommandFilter(wn, xi)
    T = settle + periods * 2 * math.pi / W
    N = int(math.ceil(T / dt))
    t = np.arange(N + 1) * dt
    w_par = np.empty(N + 1)
    w_perp = np.empty(N + 1)
    for k in range(N + 1):
        _, w_f, _ = f.update(R0 @ expm_so3(n * (amp * math.sin(W * t[k]))), dt)
        w_par[k] = w_f @ n
        w_perp[k] = np.linalg.norm(w_f - w_par[k] * n)
    m = t >= t[-1] - periods * 2 * math.pi / W
    M = np.column_stack([np.sin(W * t[m]), np.cos(W * t[m])])
    (s, c), *_ = np.linalg.lstsq(M, w_par[m], rcond=None)
    meas = complex(s, c) / amp  # w_f = amp |z| sin(W t + arg z)
    F = control.tf([wn * wn, 0.0], [1.0, 2 * xi * wn, wn * wn])  # (3.69)
    ratio = meas / complex(F(1j * W))
    return abs(ratio) - 1.0, math.degrees(np.angle(ratio)), np.max(w_perp[m]) / abs(meas * amp)


@pytest.mark.parametrize(
    "dt, gain_tol, phase_tol_deg", [(0.004, 0.01, 0.05), (0.001, 1e-3, 0.01)]
)
@pytest.mark.parametrize("W", [2.0, 10.0, 30.0, 60.0])
def test_linearized_frequency_response_matches_F_w(dt, gain_tol, phase_tol_deg, W):
    """Small sinusoidal theta_d: gain and phase of w_f against (3.69),
    F_w(jW) = jW wn^2 / (wn^2 - W^2 + 2 xi wn jW)."""
    gain_err, phase_err, leak = _freq_point(30.0, 1.0, dt, W)
    assert abs(gain_err) < gain_tol, gain_err
    assert abs(phase_err) < phase_tol_deg, phase_err
    assert leak < 1e-6


@pytest.mark.parametrize("xi", [0.4, 2.0])
def test_frequency_response_other_damping(xi):
    """The closed-form transition also holds for under- and over-damped filters."""
    for W in (5.0, 30.0):
        gain_err, phase_err, _ = _freq_point(30.0, xi, 0.004, W)
        assert abs(gain_err) < 0.01 and abs(phase_err) < 0.05


def _continuous_reference(wn, xi, Rd_fun, R_f0, T, t_eval):
    """(2.37)-(2.38) integrated with scipy (RK45, tight tolerances) on (R_f, w_f)."""

    def rhs(t, y):
        R = y[:9].reshape(3, 3)
        w = y[9:]
        Re = Rd_fun(t).T @ R
        dw = -wn * wn * vee(0.5 * (Re - Re.T)) - 2 * xi * wn * w
        return np.concatenate([(R @ hat(w)).ravel(), dw])

    y0 = np.concatenate([R_f0.ravel(), np.zeros(3)])
    sol = solve_ivp(rhs, (0.0, T), y0, t_eval=t_eval, rtol=1e-11, atol=1e-12)
    assert sol.success
    return sol.y[:9].T.reshape(-1, 3, 3), sol.y[9:].T


def _discrete_run(wn, xi, Rd_fun, R_f0, dt, N):
    f = GeometricCommandFilter(wn, xi)
    f.reset(R_f0)
    Rs, ws = [R_f0], [np.zeros(3)]
    for k in range(1, N + 1):
        R_f, w_f, _ = f.update(Rd_fun(k * dt), dt)
        Rs.append(R_f)
        ws.append(w_f)
    return np.array(Rs), np.array(ws)


def test_matches_continuous_filter_on_smooth_maneuver():
    """A smooth 3-axis R_d(t) (up to 0.5 rad, 2 rad/s): the sampled filter follows the
    continuous (2.37) with errors that shrink ~ dt^2 (exact in the linear regime)."""
    amp = np.array([0.5, -0.4, 0.3])
    om = np.array([1.3, 2.0, 0.7])

    def Rd_fun(t):
        return R0 @ expm_so3(amp * np.sin(om * t))

    wn, xi, T = 30.0, 1.0, 2.0
    errs = {}
    for dt in (0.004, 0.002):
        N = int(round(T / dt))
        t = np.arange(N + 1) * dt
        R_ref, w_ref = _continuous_reference(wn, xi, Rd_fun, Rd_fun(0.0), T, t)
        R_dis, w_dis = _discrete_run(wn, xi, Rd_fun, Rd_fun(0.0), dt, N)
        e_R = max(rotation_angle(a.T @ b) for a, b in zip(R_ref, R_dis))
        e_w = float(np.max(np.linalg.norm(w_ref - w_dis, axis=1)))
        errs[dt] = (e_R, e_w)
    # measured: 2.3e-6 rad and 4.5e-6 rad/s (of 1 rad/s) at 250 Hz; halving dt quarters them
    assert errs[0.004][0] < 1e-5 and errs[0.004][1] < 2e-5
    assert errs[0.004][0] / errs[0.002][0] > 3.5 and errs[0.004][1] / errs[0.002][1] > 3.5


def _smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


def test_large_lag_maneuver_second_order():
    """A fast 3-axis maneuver (90 deg in 0.1 s, 29 rad/s peak) that the filter lags by about
    64 deg: the nonlinear regime still converges as dt^2 to the continuous (2.37)."""
    n1, n2 = _unit([1.0, 1.0, -1.0]), _unit([0.0, 1.0, 2.0])

    def Rd_fun(t):
        return (
            R0
            @ expm_so3(n1 * (0.5 * math.pi * _smoothstep(t / 0.1)))
            @ expm_so3(n2 * _smoothstep((t - 0.05) / 0.15))
        )

    T = 0.6
    res = {}
    for dt in (0.004, 0.002):
        N = int(round(T / dt))
        t = np.arange(N + 1) * dt
        R_ref, w_ref = _continuous_reference(30.0, 1.0, Rd_fun, Rd_fun(0.0), T, t)
        R_dis, w_dis = _discrete_run(30.0, 1.0, Rd_fun, Rd_fun(0.0), dt, N)
        lag = max(rotation_angle(Rd_fun(tk).T @ Rk) for tk, Rk in zip(t, R_ref))
        e_R = max(rotation_angle(a.T @ b) for a, b in zip(R_ref, R_dis))
        e_w = float(np.max(np.linalg.norm(w_ref - w_dis, axis=1)))
        res[dt] = (e_R, e_w, float(np.max(np.linalg.norm(w_ref, axis=1))), lag)
    e_R, e_w, w_peak, lag = res[0.004]
    # measured at 250 Hz: 3.9e-4 rad and 0.0117 rad/s of a 12.5 rad/s peak (0.09 %)
    assert lag > math.radians(60.0)
    assert e_R < 1e-3 and e_w < 2e-3 * w_peak
    assert e_w / res[0.002][1] > 3.5


@pytest.mark.parametrize("angle_deg", [30.0, 120.0, 170.0])
def test_step_command_matches_continuous_filter(angle_deg):
    """A jump of R_d between two samples (a yaw step, section 6.2.4) is taken as the
    first-order-hold ramp over that sample and integrated in substeps: the response matches
    the continuous filter driven by the same ramp, and its integral is the jump."""
    n = _unit([0.2, -0.1, 1.0])
    jump = math.radians(angle_deg)
    dt, T = 0.004, 1.0

    def Rd_fun(t):
        return R0 @ expm_so3(n * (jump * min(t / dt, 1.0)))

    N = int(round(T / dt))
    t = np.arange(N + 1) * dt
    R_ref, w_ref = _continuous_reference(30.0, 1.0, Rd_fun, R0, T, t)
    R_dis, w_dis = _discrete_run(30.0, 1.0, Rd_fun, R0, dt, N)
    e_R = max(rotation_angle(a.T @ b) for a, b in zip(R_ref, R_dis))
    w_peak = float(np.max(np.linalg.norm(w_ref, axis=1)))
    e_w = float(np.max(np.linalg.norm(w_ref - w_dis, axis=1)))
    # measured: below 0.05 % of the peak rate at 250 Hz
    assert e_R < 1e-3 and e_w < 2e-3 * w_peak
    # the rate pulse integrates to the commanded rotation (trapezoid, single axis)
    area = float(np.sum(0.5 * (w_dis[1:] + w_dis[:-1]) @ n) * dt)
    assert abs(area - jump) < 1e-3 * jump
    assert rotation_angle(R0.T @ R_dis[-1] @ expm_so3(-jump * n)) < 1e-4


def test_dw_f_is_the_derivative_of_w_f():
    """dw_f from (2.37b) agrees with the rate of change of the returned w_f."""
    amp = np.array([0.4, 0.3, -0.5])
    om = np.array([2.0, 1.1, 1.7])
    f = GeometricCommandFilter(30.0)
    dt = 0.001
    ws, dws = [], []
    for k in range(1500):
        _, w_f, dw_f = f.update(R0 @ expm_so3(amp * np.sin(om * k * dt)), dt)
        ws.append(w_f)
        dws.append(dw_f)
    ws, dws = np.array(ws), np.array(dws)
    fd = (ws[2:] - ws[:-2]) / (2 * dt)
    scale = np.max(np.abs(dws[500:]))
    err = np.max(np.abs(fd[500:] - dws[501:-1]))
    assert err < 0.01 * scale, err / scale


def test_invalid_arguments():
    with pytest.raises(ValueError):
        GeometricCommandFilter(0.0)
    with pytest.raises(ValueError):
        GeometricCommandFilter(30.0, xi=-1.0)
    f = GeometricCommandFilter(30.0)
    f.update(R0, 0.004)
    with pytest.raises(ValueError):
        f.update(R0, 0.0)
    with pytest.raises(RuntimeError):
        GeometricCommandFilter(30.0).state
    # reset(R_d, w): R_f = R_d, w_f = w
    w = np.array([0.1, -0.2, 0.3])
    f.reset(R0, w)
    R_f, w_f = f.state
    np.testing.assert_array_equal(R_f, R0)
    np.testing.assert_array_equal(w_f, w)


def test_outputs_are_the_state_and_dw_f_is_2_37b_at_it():
    """After each update: ``state`` is the returned (R_f, w_f), R_f is a rotation, and dw_f is
    (2.37b) evaluated with the matrices, -wn^2 S^-1(skew(R_d^T R_f)) - 2 xi wn w_f; also
    across a step command (substeps) and at a half-turn jump."""
    wn, xi = 30.0, 0.8
    f = GeometricCommandFilter(wn, xi)
    rng = np.random.default_rng(5)
    R_d = R0
    worst = 0.0
    for k in range(600):
        if k == 200:
            R_d = R_d @ expm_so3(np.radians(120.0) * _unit([0.3, 0.1, 1.0]))  # substeps
        elif k == 400:
            R_d = R_d @ expm_so3((math.pi - 1e-3) * _unit([1.0, -0.4, 0.2]))  # near a half turn
        else:
            R_d = R_d @ expm_so3(rng.normal(size=3) * 0.01)
        R_f, w_f, dw_f = f.update(R_d, 0.004)
        S_R, S_w = f.state
        np.testing.assert_array_equal(S_R, R_f)
        np.testing.assert_array_equal(S_w, w_f)
        assert is_rotation(R_f, tol=1e-12)
        R_e = R_d.T @ R_f
        ref = -wn * wn * vee(0.5 * (R_e - R_e.T)) - 2.0 * xi * wn * w_f
        # error in units of the attitude term: wn^2 times a rotation-vector error (rad)
        worst = max(worst, float(np.max(np.abs(dw_f - ref))) / (wn * wn))
    assert worst < 1e-14, worst  # measured 1.4e-15


def test_returned_arrays_do_not_alias_the_filter_and_lists_are_accepted():
    """Writing into the returned arrays does not change the filter; a nested-list R_d gives
    the same numbers as the ndarray."""
    a, b = GeometricCommandFilter(30.0), GeometricCommandFilter(30.0)
    rng = np.random.default_rng(6)
    R_d = R0
    for k in range(50):
        R_d = R_d @ expm_so3(rng.normal(size=3) * 0.02)
        out_a = a.update(R_d, 0.004)
        out_b = b.update(R_d.tolist(), 0.004)
        for x, y, shape in zip(out_a, out_b, ((3, 3), (3,), (3,))):
            assert type(y) is np.ndarray and y.shape == shape and y.flags.writeable
            np.testing.assert_array_equal(x, y)
        R_f, w_f, dw_f = out_a
        keep_w, keep_dw = w_f.copy(), dw_f.copy()
        R_f[:] = np.nan  # must touch neither the other outputs nor the state
        np.testing.assert_array_equal(w_f, keep_w)
        np.testing.assert_array_equal(dw_f, keep_dw)
        w_f[:] = np.nan
        dw_f[:] = np.nan
    np.testing.assert_array_equal(a.state[0], b.state[0])
    np.testing.assert_array_equal(a.state[1], b.state[1])
