"""Setpoint generators: values of (6.5), (6.10)-(6.11), derivatives by finite differences,
closed forms of the prefilter and of the circle, the take-off ramp."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from offboard.flight.config import load_flight
from offboard.flight.trajectory import (
    Circle,
    Hover,
    Steps,
    TakeoffRamp,
    make_takeoff,
    make_trajectory,
    prefilter_step,
    smoothstep5,
)

FLIGHTS = Path(__file__).resolve().parents[1] / "flights"


def fd(gen, t, h=1e-5):
    """Central differences of p_d, v_d and yaw_d at t."""
    a, b = gen(t - h), gen(t + h)
    return ((b.p_d - a.p_d) / (2 * h), (b.v_d - a.v_d) / (2 * h), (b.yaw_d - a.yaw_d) / (2 * h))


def test_ideal_steps_are_eq_6_5():
    cfg = load_flight(FLIGHTS / "yaw120.toml", load_airframe=False)
    gen = make_trajectory(cfg.trajectory)
    for t in (0.0, 0.5, 0.999999):
        sp = gen(t)
        np.testing.assert_array_equal(sp.p_d, (0.0, 0.0, -1.0))
        assert sp.yaw_d == 0.0
    for t in (1.0, 1.5, 9.9):  # step(t - 1) with step(0) = 1
        sp = gen(t)
        np.testing.assert_array_equal(sp.p_d, (0.0, 4.0, -3.0))
        assert sp.yaw_d == pytest.approx(math.radians(120.0))
        np.testing.assert_array_equal(sp.v_d, 0.0)
        np.testing.assert_array_equal(sp.a_d, 0.0)
        assert sp.yaw_rate_d == 0.0
    # constant segments reuse read-only arrays (nothing allocated in the control loop)
    assert gen(2.0).p_d is gen(3.0).p_d
    with pytest.raises(ValueError):
        gen(2.0).p_d[0] = 1.0


def test_eq_6_10_6_11_from_the_main_demo_flight():
    gen = make_trajectory(load_flight(FLIGHTS / "yaw135.toml", load_airframe=False).trajectory)
    np.testing.assert_array_equal(gen(0.0).p_d, (0.0, -2.0, -0.5))
    np.testing.assert_array_equal(gen(1.0).p_d, (0.0, 2.0, -2.5))
    assert gen(1.0).yaw_d == pytest.approx(3 * math.pi / 4)  # not wrapped


def test_prefilter_closed_form_against_ode():
    """h is the unit-step response of 1/(tau s + 1)^2: check against a fine RK4 integration."""
    tau = 0.4
    A = np.array([[0.0, 1.0], [-1.0 / tau**2, -2.0 / tau]])
    b = np.array([0.0, 1.0 / tau**2])
    x = np.zeros(2)
    dt = 1e-3
    for k in range(1, 3001):
        f = lambda x: A @ x + b  # noqa: E731
        k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if k % 500 == 0:
            h, dh, ddh = prefilter_step(k * dt, tau)
            assert h == pytest.approx(x[0], abs=1e-9)
            assert dh == pytest.approx(x[1], abs=1e-8)
            assert ddh == pytest.approx(float(A[1] @ x + b[1]), abs=1e-7)
    assert prefilter_step(-0.1, tau) == (0.0, 0.0, 0.0)
    assert prefilter_step(0.0, tau) == (0.0, 0.0, pytest.approx(1 / tau**2))
    assert prefilter_step(0.3, 0.0) == (1.0, 0.0, 0.0)


def test_smoothed_steps_derivatives_and_peak_speed():
    tau, ytau = 0.3, 0.2
    gen = Steps((0, 0, -1), 0.0, [(1.0, (0, 4, -3), math.radians(120)), (4.0, (1, 4, -3), math.radians(90))],
                tau=tau, yaw_tau=ytau)
    for t in np.linspace(1.01, 7.0, 40):
        if abs(t - 4.0) < 1e-3:
            continue
        sp = gen(t)
        dp, dv, dyaw = fd(gen, t)
        np.testing.assert_allclose(sp.v_d, dp, atol=1e-6)
        np.testing.assert_allclose(sp.a_d, dv, atol=1e-4)
        assert sp.yaw_rate_d == pytest.approx(dyaw, abs=1e-6)
    # continuous position and velocity at the step, acceleration jumps by D / tau^2
    before, after = gen(1.0 - 1e-9), gen(1.0)
    np.testing.assert_allclose(after.p_d, before.p_d, atol=1e-12)
    np.testing.assert_allclose(after.v_d, 0.0, atol=1e-12)
    np.testing.assert_allclose(after.a_d, np.array((0, 4, -2)) / tau**2)
    # largest speed |D| / (e tau) at tau after the step
    speeds = [np.linalg.norm(gen(1.0 + s).v_d) for s in np.linspace(0, 2, 2001)]
    assert max(speeds) == pytest.approx(math.hypot(4, 2) / (math.e * tau), rel=1e-6)
    assert np.argmax(speeds) * 1e-3 == pytest.approx(tau, abs=1e-3)
    # settles on the final setpoint (superposition of both steps)
    np.testing.assert_allclose(gen(30.0).p_d, (1, 4, -3), atol=1e-9)
    assert gen(30.0).yaw_d == pytest.approx(math.radians(90))


def test_circle_steady_closed_form():
    c = np.array((0.5, -0.2, -1.5))
    r, om = 1.0, 2.5
    gen = Circle(c, r, om, yaw=0.3, phase=math.radians(30))
    for t in np.linspace(0, 10, 37):
        sp = gen(t)
        rel = sp.p_d - c
        assert rel[2] == 0.0
        assert np.linalg.norm(rel) == pytest.approx(r)
        assert np.linalg.norm(sp.v_d) == pytest.approx(r * om)               # |v| = r Omega
        np.testing.assert_allclose(sp.a_d, -om**2 * rel, atol=1e-12)        # centripetal
        assert float(rel @ sp.v_d) == pytest.approx(0.0, abs=1e-12)
        phi = math.radians(30) + om * t
        np.testing.assert_allclose(rel[:2], (r * math.cos(phi), r * math.sin(phi)), atol=1e-12)
        assert (sp.yaw_d, sp.yaw_rate_d) == (0.3, 0.0)
    # positive omega goes from north towards east
    assert Circle((0, 0, -1), 1.0, 1.0)(0.0).v_d[1] > 0


def test_circle_spinup_is_smooth_and_consistent():
    T, om = 3.0, 2.0
    gen = Circle((0, 0, -1.5), 1.0, om, spinup=T)
    np.testing.assert_allclose(gen(0.0).v_d, 0.0, atol=1e-15)   # starts at rest
    np.testing.assert_allclose(gen(0.0).a_d, 0.0, atol=1e-15)
    np.testing.assert_allclose(gen(-1.0).p_d, gen(0.0).p_d)
    for t in np.linspace(0.05, 6.0, 50):
        sp = gen(t)
        dp, dv, _ = fd(gen, t)
        np.testing.assert_allclose(sp.v_d, dp, atol=1e-6)
        np.testing.assert_allclose(sp.a_d, dv, atol=1e-4)
    # continuity at the end of the spin-up, then phi = omega (t - T/2)
    for attr in ("p_d", "v_d", "a_d"):
        np.testing.assert_allclose(getattr(gen(T - 1e-9), attr), getattr(gen(T + 1e-9), attr), atol=1e-7)
    phi, dphi, ddphi = gen.angle(5.0)
    assert (phi, dphi, ddphi) == (pytest.approx(om * (5.0 - T / 2)), om, 0.0)
    # the smoothstep integral is the integral of the smoothstep
    u = np.linspace(0, 1, 20001)
    sig = np.array([smoothstep5(x)[0] for x in u])
    assert smoothstep5(1.0)[2] == 0.5
    assert np.trapezoid(sig, u) == pytest.approx(0.5, abs=1e-9)


def test_circle_flight_file_starts_on_its_first_point():
    cfg = load_flight(FLIGHTS / "circle_2p5.toml", load_airframe=False)
    gen = make_trajectory(cfg.trajectory)
    np.testing.assert_allclose(gen(0.0).p_d, cfg.trajectory.start, atol=1e-12)
    assert np.linalg.norm(gen(10.0).v_d) == pytest.approx(2.5)


def test_takeoff_ramp_climbs_then_flies_the_leg():
    p0, tgt, v = (0.3, 0.1, 0.0), (0.0, -2.0, -0.5), 0.8
    ramp = TakeoffRamp(p0, tgt, v, yaw0=math.radians(170), yaw_target=math.radians(-170))
    # a quintic smoothstep at most v fast (15/8 x the constant-speed time) and at most 2 m/s^2
    # (10/sqrt3 D / T^2): the 0.5 m climb is acceleration-bound, the 2.1 m leg speed-bound
    t_climb = math.sqrt(10.0 / math.sqrt(3.0) * 0.5 / 2.0)
    assert t_climb > 1.875 * 0.5 / v
    t_leg = 1.875 * math.hypot(0.3, 2.1) / v
    assert ramp.duration == pytest.approx(t_climb + t_leg)
    np.testing.assert_allclose(ramp(0.0).p_d, p0)
    np.testing.assert_allclose(ramp(t_climb).p_d, (0.3, 0.1, -0.5), atol=1e-12)   # straight up first
    np.testing.assert_allclose(ramp(ramp.duration).p_d, tgt)
    np.testing.assert_allclose(ramp(ramp.duration + 5).p_d, tgt)
    speeds = []
    for t in np.linspace(0.01, ramp.duration - 0.01, 41):
        if abs(t - t_climb) < 1e-3:
            continue
        sp = ramp(t)
        dp, dv, dyaw = fd(ramp, t)
        np.testing.assert_allclose(sp.v_d, dp, atol=1e-6)
        np.testing.assert_allclose(sp.a_d, dv, atol=1e-5)
        assert sp.yaw_rate_d == pytest.approx(dyaw, abs=1e-7)
        speeds.append(np.linalg.norm(sp.v_d))
        if t < t_climb:
            np.testing.assert_allclose(sp.p_d[:2], p0[:2])
    # at most v fast, reached in the middle of each segment; from rest, through the corner and
    # to the start point at rest (v_d = a_d = 0)
    assert max(speeds) <= v * (1 + 1e-12) and max(speeds) > 0.99 * v
    assert ramp(0.5 * t_climb).v_d[2] == pytest.approx(-1.875 * 0.5 / t_climb)
    for t in (0.0, t_climb, ramp.duration - 1e-9, ramp.duration):
        assert np.linalg.norm(ramp(t).v_d) < 1e-6 and np.linalg.norm(ramp(t).a_d) < 1e-5
    # the yaw turns the short way (+20 deg across 180, not -340) and ends exactly on the target
    assert ramp.yaw_target == math.radians(-170)
    assert ramp(ramp.duration).yaw_d == math.radians(-170)
    assert ramp(0.5 * ramp.duration).yaw_rate_d * ramp.duration == pytest.approx(1.875 * math.radians(20))
    assert math.cos(ramp(0.0).yaw_d - math.radians(170)) == pytest.approx(1.0)


def test_takeoff_ramp_short_leg_is_acceleration_bound():
    """A 15 cm leg (where PX4 SITL's estimate put the vehicle on the ground) at 1 m/s asked
    11 m/s^2 with the speed bound alone; the ramp keeps |a_d| <= accel (2 m/s^2)."""
    ramp = TakeoffRamp((0.107, -0.108, 0.14), (0.0, 0.0, -1.0), 1.0)
    acc = [np.linalg.norm(ramp(t).a_d) for t in np.linspace(0.0, ramp.duration, 4001)]
    assert max(acc) <= 2.0 * (1 + 1e-9) and max(acc) > 0.99 * 2.0
    assert ramp.t_leg == pytest.approx(math.sqrt(10.0 / math.sqrt(3.0) * math.hypot(0.107, 0.108) / 2.0))
    assert ramp.t_climb == pytest.approx(1.875 * 1.14)  # the 1.14 m climb stays speed-bound
    with pytest.raises(ValueError, match="accel"):
        TakeoffRamp((0, 0, 0), (0, 0, -1), 1.0, accel=0.0)


def test_make_takeoff_from_config_and_hover():
    cfg = load_flight(FLIGHTS / "yaw30.toml", load_airframe=False)
    ramp = make_takeoff(cfg.trajectory, (0, 0, 0), 0.0)
    assert ramp.duration == pytest.approx(1.875 * 1.0 / cfg.trajectory.takeoff_speed)
    np.testing.assert_allclose(ramp(0.5 * ramp.duration).p_d, (0, 0, -0.5))
    np.testing.assert_allclose(ramp(0.5 * ramp.duration).v_d, (0, 0, -1.0))
    h = Hover((1, 2, -3), 0.5)
    assert h(0.0) is h(100.0) and h(7.0).yaw_d == 0.5
