"""Multirotor physics against closed forms: plant step response, rotor lag, free fall, hover, drag,
SO(3) integration, ground contact, wind, external force, sensor noise."""

from __future__ import annotations

import dataclasses
import math

import control
import numpy as np
import pytest

from offboard.control import so3
from offboard.vehicles.airframe import load_airframe
from offboard.vehicles.multirotor import Multirotor

G0 = 9.80665
H = 0.001


@pytest.fixture(scope="module")
def antx():
    return load_airframe()


def airborne(af, **reset):
    mr = Multirotor(af)
    reset.setdefault("p", (0.0, 0.0, -1000.0))
    mr.reset(**reset)
    return mr


# ---- attitude plant ---------------------------------------------------------------------

def test_body_rate_step_matches_plant_transfer_function(antx):
    """Rate loop bypassed, rotor lag off: w(t) = K u / a (1 - exp(-a t)) per axis, dw = K u exp(-a t)."""
    af = dataclasses.replace(antx, rotor_tau=0.0)
    mr = airborne(af)
    u = np.array([0.01, -0.02, 0.03])
    K = np.array([450.71, 450.71, 130.0])
    a = 2.648
    err_w = err_dw = 0.0
    for k in range(1, 2001):
        mr.step_normalized(af.hover_thrust_norm, u)
        t = k * H
        s = mr.state
        w_ref = K * u / a * (1.0 - math.exp(-a * t))
        dw_ref = K * u * math.exp(-a * t)
        err_w = max(err_w, float(np.max(np.abs(s.w - w_ref) / np.abs(K * u / a))))
        err_dw = max(err_dw, float(np.max(np.abs(s.dw - dw_ref) / np.abs(K * u))))
    assert not mr.landed
    assert err_w < 1e-9 and err_dw < 1e-9  # acceptance: 1 %; zoh is exact for a held input


def test_body_rate_step_with_rotor_lag_matches_cascade(antx):
    """Default rotor lag 0.025 s: w/u = K / ((s + a)(tau s + 1)), step response in closed form."""
    mr = airborne(antx)
    u = np.array([0.02, 0.01, -0.03])
    K = np.array([450.71, 450.71, 130.0])
    a, b = 2.648, 1.0 / 0.025
    worst = 0.0
    for k in range(1, 1501):
        mr.step_normalized(antx.hover_thrust_norm, u)
        t = k * H
        ref = K * u / a * (1.0 - (b * math.exp(-a * t) - a * math.exp(-b * t)) / (b - a))
        worst = max(worst, float(np.max(np.abs(mr.state.w - ref) / np.abs(K * u / a))))
    assert worst < 1e-3  # acceptance: 1 % of the final value


def test_second_order_state_space_plant_and_delay(antx, tmp_path):
    """A 2nd-order ss plant (block path) follows control.step_response; a delay shifts it by whole steps."""
    A = np.array([[0.0, 1.0], [-900.0, -45.0]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[12000.0, 450.71]])
    plant = control.ss(A, B, C, 0.0)
    plants = dict(antx.plants, roll=plant)
    af0 = dataclasses.replace(antx, rotor_tau=0.0, plants=plants)
    af1 = dataclasses.replace(af0, delay=0.010)
    u = 0.004
    n = 600
    T = np.arange(1, n + 1) * H
    ref = u * control.step_response(plant, np.r_[0.0, T]).outputs[1:]
    runs = []
    for af in (af0, af1):
        mr = airborne(af)
        assert mr.delay_steps == (0 if af is af0 else 10)
        w = []
        for _ in range(n):
            mr.step_normalized(af.hover_thrust_norm, (u, 0.0, 0.0))
            w.append(mr.state.w[0])
        runs.append(np.array(w))
    scale = np.max(np.abs(ref))
    assert np.max(np.abs(runs[0] - ref)) < 1e-3 * scale  # acceptance: 1 %
    np.testing.assert_allclose(runs[1][10:], runs[0][:-10], rtol=0, atol=1e-12 * scale)
    assert np.all(runs[1][:10] == 0.0)


def test_attitude_is_exact_integral_of_rate_about_one_axis(antx):
    """Yaw torque only (rotor lag off): yaw angle = K u / a (t - (1 - exp(-a t)) / a)."""
    af = dataclasses.replace(antx, rotor_tau=0.0)
    mr = airborne(af)
    u, K, a = 0.05, 130.0, 2.648
    mr.step_normalized(af.hover_thrust_norm, (0.0, 0.0, u), dt=2.0)
    t = mr.t
    psi_ref = K * u / a * (t - (1.0 - math.exp(-a * t)) / a)
    assert psi_ref > math.pi  # more than half a turn: compare modulo 2 pi
    roll, pitch, yaw = so3.rot_to_euler(mr.state.R)
    assert abs(roll) < 1e-12 and abs(pitch) < 1e-12
    assert abs(math.remainder(yaw - psi_ref, 2.0 * math.pi)) < 1e-9


def test_rotation_stays_on_SO3_over_1e5_steps(antx):
    mr = airborne(antx, p=(0.0, 0.0, -1e7))
    tau = np.array([0.3 / 170.2, -0.5 / 170.2, 0.8 / 49.1]) * antx.torque_unit
    T_rotors, _, _ = mr.allocation.allocate(4 * antx.hover_thrust, tau)
    mr.step(T_rotors, dt=5e4 * H)
    R50, w50 = mr.state.R, mr.state.w  # the plant has settled: w is constant from here on
    mr.step(T_rotors, dt=5e4 * H)
    R = mr.state.R
    assert mr.t == pytest.approx(100.0, abs=1e-9)
    assert np.linalg.norm(w50) > 0.5  # it really tumbled
    np.testing.assert_allclose(mr.state.w, w50, rtol=0, atol=1e-12)
    assert np.max(np.abs(R.T @ R - np.eye(3))) < 1e-12
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    # ... and is still the right rotation: R(100) = R(50) exp(S(w) 50 s), 50 rad of turning.
    np.testing.assert_allclose(R, R50 @ so3.expm_so3(w50 * 50.0), rtol=0, atol=1e-9)


# ---- rotors -----------------------------------------------------------------------------

def test_rotor_lag_time_constant_and_clipping(antx):
    mr = airborne(antx)
    T_h = antx.hover_thrust
    u = np.array([T_h + 0.3, T_h + 0.2, T_h + 0.3, T_h + 0.2])  # collective up, pitch torque only
    for k in range(1, 101):
        mr.step(u)
        ref = u + (T_h - u) * math.exp(-k * H / 0.025)
        np.testing.assert_allclose(mr.state.T_rotors, ref, rtol=0, atol=1e-13)
        if k == 25:  # one time constant: 1 - 1/e of the step
            np.testing.assert_allclose((mr.state.T_rotors - T_h) / (u - T_h), 1 - math.exp(-1), rtol=1e-12)
    # Commands beyond [0, saturation T_max] are clipped: 5 N -> 1.7 N, -1 N -> 0.
    mr.step([5.0, -1.0, 5.0, -1.0], dt=0.5)
    np.testing.assert_allclose(mr.state.T_rotors, [1.7, 0.0, 1.7, 0.0], atol=1e-7)
    mr.set_saturation(0.7)
    mr.step([5.0, 5.0, 5.0, 5.0], dt=0.5)
    np.testing.assert_allclose(mr.state.T_rotors, 0.7 * 1.7, atol=1e-7)
    s = mr.state
    assert s.T_c == pytest.approx(4 * 0.7 * 1.7, abs=1e-6)
    np.testing.assert_allclose(s.tau, 0.0, atol=1e-7)


# ---- translation (2.15) -----------------------------------------------------------------

def test_free_fall_without_drag(antx):
    af = dataclasses.replace(antx, C_p=[0.0, 0.0, 0.0], c_a=0.0)
    mr = airborne(af, p=(1.0, 2.0, -100.0), T_rotors=[0.0] * 4)
    for k in range(1, 5):
        mr.step([0.0] * 4, dt=1.0)
        t = float(k)
        s = mr.state
        assert s.p[2] == pytest.approx(-100.0 + G0 * t * t / 2.0, rel=1e-12)
        assert s.v[2] == pytest.approx(G0 * t, rel=1e-12)
        assert s.p[0] == 1.0 and s.p[1] == 2.0
    np.testing.assert_allclose(mr.measurement().accel, 0.0, atol=1e-9)  # weightless


def test_hover_thrust_keeps_the_vehicle_still(antx):
    mr = airborne(antx, p=(3.0, -2.0, -10.0))
    for _ in range(5000):
        mr.step_normalized(antx.hover_thrust_norm, (0.0, 0.0, 0.0))
    s = mr.state
    np.testing.assert_allclose(s.p, [3.0, -2.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(s.v, 0.0, atol=1e-10)
    np.testing.assert_allclose(s.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(s.w, 0.0, atol=1e-12)
    assert s.T_c == pytest.approx(antx.mass * G0, rel=1e-12)
    np.testing.assert_allclose(mr.measurement().accel, [0.0, 0.0, -G0], atol=1e-9)


def test_terminal_velocity_falling_with_zero_thrust(antx):
    """m g = Cpz v + c_a v^2 at terminal speed (level attitude, zero thrust)."""
    mr = airborne(antx, p=(0.0, 0.0, -3000.0), T_rotors=[0.0] * 4)
    mr.step([0.0] * 4, dt=20.0)
    m, g, cz, ca = antx.mass, G0, antx.C_p[2], antx.c_a
    v_t = (-cz + math.sqrt(cz * cz + 4.0 * ca * m * g)) / (2.0 * ca)
    assert mr.state.v[2] == pytest.approx(v_t, rel=1e-6)
    assert 15.0 < v_t < 25.0


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2])
def test_horizontal_rotor_drag_decay_in_body_axes(antx, yaw):
    """Hover, c_a = 0: v(t) = v0 exp(-t Cp_body / m); yawed 90 deg the world x axis is body -y."""
    af = dataclasses.replace(antx, C_p=[0.10, 0.25, 0.05], c_a=0.0)
    mr = airborne(af, p=(0.0, 0.0, -10.0), v=(2.0, 0.0, 0.0), R=so3.rot_z(yaw))
    for _ in range(3000):
        mr.step_normalized(af.hover_thrust_norm, (0.0, 0.0, 0.0))
    c = 0.10 if yaw == 0.0 else 0.25
    assert mr.state.v[0] == pytest.approx(2.0 * math.exp(-3.0 * c / af.mass), rel=1e-6)
    assert abs(mr.state.v[1]) < 1e-9 and abs(mr.state.v[2]) < 1e-9


def test_constant_wind_drags_the_hovering_vehicle_along(antx):
    af = dataclasses.replace(antx, c_a=0.0)
    mr = airborne(af, p=(0.0, 0.0, -10.0))
    wind = np.array([1.0, -0.5, 0.0])
    mr.set_wind(mean=wind)
    mr.step_normalized(af.hover_thrust_norm, (0.0, 0.0, 0.0), dt=4.0)
    tau = af.mass / af.C_p[:2]
    np.testing.assert_allclose(mr.state.v[:2], wind[:2] * (1.0 - np.exp(-4.0 / tau)), rtol=1e-6)


def test_external_force_gives_constant_acceleration(antx):
    af = dataclasses.replace(antx, C_p=[0.0, 0.0, 0.0], c_a=0.0)
    mr = airborne(af, p=(0.0, 0.0, -10.0))
    mr.set_external_force((af.mass * 0.5, 0.0, 0.0))
    mr.step_normalized(af.hover_thrust_norm, (0.0, 0.0, 0.0), dt=2.0)
    assert mr.state.p[0] == pytest.approx(0.25 * 4.0, rel=1e-12)
    assert mr.state.p[2] == pytest.approx(-10.0, abs=1e-9)


def test_wind_gusts_are_seeded_gauss_markov(antx):
    def winds(seed):
        mr = Multirotor(antx, seed=seed)  # landed: the wind process runs anyway
        mr.set_wind(mean=(1.0, 0.0, 0.0), gust_std=0.5, gust_tau=0.05)
        out = np.empty((20000, 3))
        for k in range(20000):
            mr.step([0.0] * 4)
            out[k] = mr.wind
        return out

    a, b, c = winds(3), winds(3), winds(4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    g = a - [1.0, 0.0, 0.0]
    assert np.all(np.abs(g.mean(axis=0)) < 0.1)
    np.testing.assert_allclose(g.std(axis=0), 0.5, rtol=0.15)
    rho = np.mean(g[1:] * g[:-1], axis=0) / np.mean(g * g, axis=0)
    np.testing.assert_allclose(rho, math.exp(-H / 0.05), atol=0.01)


# ---- ground contact ---------------------------------------------------------------------

def test_rests_on_the_ground_below_hover_thrust(antx):
    mr = Multirotor(antx)
    assert mr.landed
    mr.step([0.0] * 4, dt=1.0)
    mr.step_normalized(0.99 * antx.hover_thrust_norm, (0.3, -0.2, 0.5), dt=1.0)  # torques ignored
    s = mr.state
    assert s.landed and s.landed_time == pytest.approx(2.0, abs=1e-12)
    assert np.all(s.p == 0.0) and np.all(s.v == 0.0) and np.all(s.w == 0.0)
    np.testing.assert_allclose(s.R, np.eye(3), atol=0)
    assert all(np.all(x == 0.0) for x in mr.plant_states)
    np.testing.assert_allclose(mr.measurement().accel, [0.0, 0.0, -G0], atol=1e-12)


def test_lifts_off_when_rotor_thrust_exceeds_weight(antx):
    """Rotors spin up from 0 with the lag: lift-off when u (1 - exp(-t/tau)) passes m g / 4."""
    mr = Multirotor(antx)
    u = 1.2 * antx.hover_thrust
    t_off = None
    for k in range(1, 1001):
        mr.step([u] * 4)
        if t_off is None and not mr.landed:
            t_off = mr.t
    t_ref = -0.025 * math.log(1.0 - antx.hover_thrust / u)
    assert t_off is not None and abs(t_off - t_ref) <= 1.5 * H
    s = mr.state
    assert not s.landed and s.landed_time == 0.0 and s.p[2] < -0.1 and s.v[2] < 0.0


def test_touchdown_stops_without_bounce_and_levels(antx):
    af = dataclasses.replace(antx, C_p=[0.0, 0.0, 0.0], c_a=0.0)
    R0 = so3.euler_to_rot(math.radians(10.0), math.radians(-5.0), math.radians(30.0))
    mr = airborne(af, p=(0.5, 0.0, -1.0), R=R0, T_rotors=[0.0] * 4)
    zs = []
    for _ in range(1000):
        mr.step([0.0] * 4)
        zs.append(mr.state.p[2])
    t_touch = math.sqrt(2.0 / G0)
    s = mr.state
    assert s.landed and s.landed_time == pytest.approx(1.0 - t_touch, abs=1.5 * H)
    k_touch = int(np.argmax(np.array(zs) == 0.0))
    assert abs((k_touch + 1) * H - t_touch) <= 1.5 * H
    assert np.all(np.array(zs[k_touch:]) == 0.0)  # stays down: no bounce
    assert np.all(s.v == 0.0) and s.p[0] == 0.5
    np.testing.assert_allclose(s.R, so3.rot_z(math.radians(30.0)), atol=1e-12)  # level, heading kept


# ---- outputs ----------------------------------------------------------------------------

def test_measurement_is_truth_without_noise(antx):
    mr = airborne(antx, w=(0.1, -0.2, 0.3))
    mr.step_normalized(0.5, (0.01, 0.0, -0.01), dt=0.2)
    s, m = mr.state, mr.measurement()
    np.testing.assert_array_equal(m.w, s.w)
    np.testing.assert_array_equal(m.p, s.p)
    np.testing.assert_array_equal(m.v, s.v)
    np.testing.assert_allclose(so3.quat_to_rot(m.q), s.R, atol=1e-15)
    np.testing.assert_allclose(m.accel, s.R.T @ (s.a - [0.0, 0.0, G0]), atol=1e-15)
    # specific force of the thrust alone along -b3 (plus the drag): close to -T_c / m in body z
    assert m.accel[2] == pytest.approx(-s.T_c / antx.mass, rel=0.02)


def test_seeded_noise_on_measurement_only(antx):
    def run(seed):
        mr = Multirotor(antx, seed=seed, noise=True)
        mr.reset(p=(0.0, 0.0, -10.0))
        ms = []
        for _ in range(3000):
            ms.append(mr.measurement())
        return mr, ms

    mr, a = run(11)
    _, b = run(11)
    _, c = run(12)
    W = np.array([m.w for m in a])
    assert np.array_equal(W, np.array([m.w for m in b])) and not np.array_equal(W, np.array([m.w for m in c]))
    ns = antx.noise
    np.testing.assert_allclose(W.std(axis=0), ns.gyro, rtol=0.1)
    np.testing.assert_allclose(np.array([m.p for m in a]).std(axis=0), ns.position, rtol=0.1)
    np.testing.assert_allclose(np.array([m.v for m in a]).std(axis=0), ns.velocity, rtol=0.1)
    np.testing.assert_allclose(np.array([m.accel for m in a]).std(axis=0), ns.accel, rtol=0.1)
    att = np.array([so3.logm_so3(so3.quat_to_rot(m.q)) for m in a])
    np.testing.assert_allclose(att.std(axis=0), ns.attitude, rtol=0.1)
    s = mr.state  # the true state is untouched
    assert np.all(s.w == 0.0) and np.array_equal(s.p, [0.0, 0.0, -10.0]) and np.array_equal(s.R, np.eye(3))


def test_step_dt_is_repeated_physics_steps(antx):
    a, b = airborne(antx), airborne(antx)
    u = [0.8, 0.7, 0.75, 0.79]
    a.step(u, dt=0.004)
    for _ in range(4):
        b.step(u)
    sa, sb = a.state, b.state
    assert sa.t == sb.t
    for f in ("p", "v", "R", "w", "dw", "T_rotors"):
        np.testing.assert_array_equal(getattr(sa, f), getattr(sb, f))
    with pytest.raises(ValueError, match="integer multiple"):
        a.step(u, dt=0.0035)
    with pytest.raises(ValueError, match="not finite"):
        a.step([0.7, math.nan, 0.7, 0.7])


def test_body_rate_is_state_w_for_first_and_higher_order_plants(antx):
    """``body_rate`` = ``state.w`` (plain floats) along a torque step, for the ANT-X first-order
    plants and for a second-order state-space plant (the matrix path), and ~100x cheaper."""
    import timeit

    second = dataclasses.replace(antx, plants={**antx.plants,
                                               "roll": control.ss(control.tf([900.0], [1.0, 40.0, 300.0]))})
    for af in (antx, second):
        mr = airborne(af)
        for _ in range(200):
            mr.step_normalized(0.45, (0.2, -0.1, 0.3))
            br = mr.body_rate
            assert isinstance(br, tuple) and all(type(x) is float for x in br)
            assert br == tuple(mr.state.w.tolist())
        assert abs(br[0]) > 0.1 and abs(br[2]) > 0.1  # really rotating
    n = 2000  # the best of 7 repeats each: a preempted repeat (a loaded machine) does not count
    t_br = min(timeit.repeat(lambda: mr.body_rate, number=n, repeat=7)) / n
    t_st = min(timeit.repeat(lambda: mr.state.w, number=n, repeat=7)) / n
    assert t_br < 0.1 * t_st


@pytest.mark.parametrize("noise", [False, True])
def test_float_readers_equal_the_ndarray_outputs(antx, noise):
    """``measurement_floats`` / ``position`` / ``velocity`` / ``step_rotors`` against
    ``measurement`` / ``state`` / ``step`` on two identically seeded vehicles."""
    a, b = Multirotor(antx, seed=3, noise=noise), Multirotor(antx, seed=3, noise=noise)
    for mr in (a, b):
        mr.reset(p=(0.0, 0.0, -50.0), v=(1.0, -0.5, 0.2))
    u = (0.9, 0.7, 0.75, 0.8)
    for _ in range(300):
        a.step(u)
        b.step_rotors(*u)
    sa, sb = a.state, b.state
    for f in ("p", "v", "R", "w"):
        np.testing.assert_array_equal(getattr(sa, f), getattr(sb, f))
    assert b.position == tuple(sb.p.tolist()) and b.velocity == tuple(sb.v.tolist())
    m = a.measurement()
    t, q, w, p, v, acc = b.measurement_floats()
    assert t == m.t
    np.testing.assert_allclose(q, m.q, atol=1e-15)
    np.testing.assert_allclose(acc, m.accel, atol=1e-12)
    for got, want in ((w, m.w), (p, m.p), (v, m.v)):
        np.testing.assert_array_equal(got, want)
    if not noise:  # the specific force of a vehicle in free flight: R^T (a - g e3)
        a_w = np.array(sb.a) - np.array((0.0, 0.0, G0))
        np.testing.assert_allclose(acc, sb.R.T @ a_w, atol=1e-12)
    # outside [0, saturation T_max] or NaN: step()'s clipping and checks
    with pytest.raises(ValueError, match="not finite"):
        b.step_rotors(0.5, math.nan, 0.5, 0.5)
