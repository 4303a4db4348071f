"""mock_fcu.trajectory_smoothing against PX4's own unit tests (PX4-Autopilot main 02e73e3b,
src/lib/motion_planning/VelocitySmoothingTest.cpp and PositionSmoothingTest.cpp: same
constraints, initial conditions and expectations), plus closed-form numbers of the profile."""

from __future__ import annotations

import math

import pytest

from mock_fcu.trajectory_smoothing import (
    PositionSmoothing,
    VelocitySmoothing,
    braking_distance,
    max_speed_from_distance,
)


def _three(j_max, a_max, v_max, a0=(0, 0, 0), v0=(0, 0, 0), x0=(0, 0, 0)):
    trajs = [VelocitySmoothing() for _ in range(3)]
    for i, t in enumerate(trajs):
        t.max_jerk, t.max_accel, t.max_vel = j_max, a_max, v_max
        t.set_acceleration(a0[i])
        t.set_velocity(v0[i])
        t.set_position(x0[i])
    return trajs


def _update(trajs, dt, sp, n_sync=2):
    """VelocitySmoothingTest::updateTrajectories (limits checked every step)."""
    for t in trajs:
        t.update_traj(dt)
        assert abs(t.j) <= t.max_jerk + 1e-9 and abs(t.a) <= t.max_accel + 1e-6 and abs(t.v) <= t.max_vel + 1e-6
    for t, s in zip(trajs, sp):
        t.update_durations(s)
    VelocitySmoothing.time_synchronization(trajs, n_sync)


def test_all_zero_and_division_by_zero_cases():
    """VelocitySmoothingBasicTest: AllZeroCase, DivisionByZeroComputeT1, ...SaturateT1ForAccel."""
    t = VelocitySmoothing()
    t.update_durations(0.0)
    t.update_traj(0.0)
    assert (t.total_time, t.j, t.a, t.v, t.x) == (0.0, 0.0, 0.0, 0.0, 0.0)
    for a0 in (0.0, 1.0):
        t = VelocitySmoothing(a0, 0.0, 0.0)
        t.max_jerk, t.max_accel, t.max_vel = 0.0, 0.0, 1.0
        t.update_durations(1.0)
        t.update_traj(1.0)
        assert t.total_time == 0.0 and t.j == 0.0 and t.v == 0.0 and t.x == 0.0


def test_time_synchronization():
    """testTimeSynchronization: X and Y end together."""
    trajs = _three(55.2, 6.0, 6.0, a0=(0.22, 0.0, 0.22), v0=(2.47, -5.59e-6, 2.47))
    _update(trajs, 0.0, (-3.0, 1.0, 0.0))
    assert abs(trajs[0].total_time - trajs[1].total_time) <= 1e-4


def test_time_synchronization_same_delta():
    """testTimeSynchronizationSameDelta: the unconstrained (all-zero) z axis spends the whole
    synchronised time in T2."""
    trajs = _three(0.0, 0.0, 0.0, v0=(0.5, -0.2, 0.0))
    # PX4's test leaves the constraints at their defaults (0): only the durations are compared
    for t, s in zip(trajs, (0.8, 0.1, 0.0)):
        t.update_durations(s)
    VelocitySmoothing.time_synchronization(trajs, 3)
    assert trajs[0].total_time == pytest.approx(trajs[1].total_time)
    assert (trajs[0].T1, trajs[0].T2, trajs[0].T3) == pytest.approx((trajs[1].T1, trajs[1].T2, trajs[1].T3))
    assert trajs[2].total_time == pytest.approx(trajs[0].total_time)
    assert trajs[2].T1 == 0.0 and trajs[2].T3 == 0.0


def test_constant_setpoint_reached_with_zero_acceleration():
    """testConstantSetpoint: (-3, 0, -1) m/s reached within the computed total time."""
    trajs = _three(55.2, 6.0, 6.0)
    sp = (-3.0, 0.0, -1.0)
    dt = 0.01
    _update(trajs, 0.0, sp)
    n = math.ceil(trajs[0].total_time / dt)
    for _ in range(n):
        _update(trajs, dt, sp)
    for t, s in zip(trajs, sp):
        assert abs(t.v - s) <= 0.01 and abs(t.a) <= 1e-4


def test_zero_setpoint_stays_zero():
    trajs = _three(0.0, 0.0, 0.0)
    for _ in range(60):
        _update(trajs, 0.01, (0.0, 0.0, 0.0))
    assert all((t.j, t.a, t.v, t.x) == (0.0, 0.0, 0.0, 0.0) for t in trajs)


def test_profile_closed_form():
    """0 -> 5 m/s at j 4, a 3: T1 = T3 = a/j = 0.75 s, T2 = (dv - a^2/j) / a = 0.9167 s; the
    position after the profile is v_f T / 2 (symmetric S-curve): 2.4167 s, 6.042 m."""
    t = VelocitySmoothing()
    t.max_jerk, t.max_accel, t.max_vel = 4.0, 3.0, 10.0
    t.update_durations(5.0)
    assert (t.T1, t.T2, t.T3) == pytest.approx((0.75, 5.0 / 3.0 - 0.75, 0.75))
    t.update_traj(t.total_time)
    assert t.v == pytest.approx(5.0) and t.a == pytest.approx(0.0, abs=1e-12)
    assert t.x == pytest.approx(5.0 * t.total_time / 2.0)
    # without reaching a_max: 0 -> 1 m/s, T1 = T3 = sqrt(dv / j) = 0.5 s
    t = VelocitySmoothing()
    t.max_jerk, t.max_accel, t.max_vel = 4.0, 3.0, 10.0
    t.update_durations(1.0)
    assert (t.T1, t.T2, t.T3) == pytest.approx((0.5, 0.0, 0.5))


def test_trajmath():
    """TrajMath.hpp: v^2 + 4 a^2 v / j = 2 a d + v_f^2; braking distance v (v / 2a + a_d / j)."""
    v = max_speed_from_distance(4.0, 3.0, 10.0, 0.0)
    assert v * v + 4.0 * 9.0 / 4.0 * v == pytest.approx(2.0 * 3.0 * 10.0)
    assert max_speed_from_distance(4.0, 3.0, 0.0, 0.0) == 0.0
    assert max_speed_from_distance(4.0, 3.0, 0.0, 2.0) == 2.0
    assert braking_distance(5.0, 4.0, 3.0, 2.4) == pytest.approx(5.0 * (5.0 / 6.0 + 0.6))


def _ps():
    """PositionSmoothingTest's fixture: jerk 4, acceleration 3, velocity = cruise 5, error 2,
    vertical acceptance 0.8, trajectory gain 0.5, acceptance radius 0.5."""
    ps = PositionSmoothing()
    ps.set_max_jerk(4.0)
    ps.set_max_acceleration_xy(3.0)
    ps.set_max_acceleration_z(3.0)
    ps.set_max_velocity_xy(5.0)
    ps.set_max_velocity_z(5.0)
    ps.max_allowed_horizontal_error = 2.0
    ps.vertical_acceptance_radius = 0.8
    ps.cruise_speed = 5.0
    ps.horizontal_trajectory_gain = 0.5
    ps.target_acceptance_radius = 0.5
    ps.reset((0, 0, 0), (0, 0, 0), (0, 0, 0))
    return ps


def _limits_respected(ps):
    for i in range(3):
        assert abs(ps.velocity[i]) <= 5.0 + 1e-6
        assert abs(ps.acceleration[i]) <= 3.0 + 1e-6
        assert abs(ps.jerk[i]) <= 4.0 + 1e-9


def test_position_smoothing_all_zero():
    ps = PositionSmoothing()
    z = (0.0, 0.0, 0.0)
    ps.generate(z, (z, z, z), z, 0.0)
    assert ps.jerk == ps.acceleration == ps.velocity == ps.position == ps.unsmoothed_velocity == [0.0, 0.0, 0.0]


@pytest.mark.parametrize("integrate", [False, True])
def test_position_smoothing_reaches_target(integrate):
    """reachesTargetPositionSetpoint / reachesTargetVelocityIntegration: (12, 17, 8) m from
    rest within 2000 steps of 20 ms, the limits respected on every step."""
    target = (12.0, 17.0, 8.0)
    ps, pos = _ps(), [0.0, 0.0, 0.0]
    wps = ((0.0, 0.0, 0.0), target, target)
    peak = 0.0
    for it in range(2000):
        ps.generate(pos, wps, (0.0, 0.0, 0.0), 0.02)
        pos = list(ps.position) if not integrate else [p + v * 0.02 for p, v in zip(pos, ps.velocity)]
        _limits_respected(ps)
        peak = max(peak, math.hypot(ps.velocity[0], ps.velocity[1]))
        if all(abs(a - b) < 1e-4 for a, b in zip(pos, target)):
            break
    assert it < 1999
    assert all(abs(a - b) < 1e-4 for a, b in zip(pos, target))
    # the cruise speed is reached on 20.8 m; per-axis smoothing lets the norm pass it by 0.4 %
    assert 4.9 < peak <= 5.03


def test_position_smoothing_initial_velocity():
    """reachesTargetInitialVelocity: a feedforward in the first step only."""
    target = (12.0, 17.0, 8.0)
    ps, pos = _ps(), [0.0, 0.0, 0.0]
    wps = ((0.0, 0.0, 0.0), target, target)
    ff = (1.0, 0.1, 0.3)
    for _ in range(20000):
        ps.generate(pos, wps, ff, 0.02)
        pos = list(ps.position)
        ff = (0.0, 0.0, 0.0)
        _limits_respected(ps)
        if math.hypot(pos[0] - 12.0, pos[1] - 17.0) < 10.0 and abs(pos[2] - 8.0) < 0.8:
            break
    assert math.hypot(pos[0] - 12.0, pos[1] - 17.0) < 10.0 and abs(pos[2] - 8.0) < 0.8


def test_position_smoothing_time_stretch_waits_for_the_vehicle():
    """MPC_XY_ERR_MAX: a vehicle 2 m behind the trajectory stops it (stretch 0)."""
    ps = _ps()
    ps.reset((0, 0, 0), (2.0, 0, 0), (2.0, 0, 0))
    wps = ((0, 0, 0), (20.0, 0, 0), (20.0, 0, 0))
    ps.generate((2.0, 0, 0), wps, (0, 0, 0), 0.0)  # durations
    ps.generate((0.0, 0, 0), wps, (0, 0, 0), 0.1)
    assert ps.position[0] == pytest.approx(2.0)
    ps.generate((1.0, 0, 0), wps, (0, 0, 0), 0.1)  # half the error: half the time
    assert 2.0 + 0.05 * 2.0 * 0.9 < ps.position[0] < 2.0 + 0.05 * 2.0 * 1.3


def test_nan_target_axis_uses_the_feedforward():
    """Land: no z target, the descent speed as feedforward, smoothed at the z limits."""
    ps = _ps()
    nan = math.nan
    wps = ((0, 0, nan), (0, 0, nan), (0, 0, nan))
    for _ in range(200):
        ps.generate((0, 0, 0), wps, (nan, nan, 0.7), 0.02)
    assert ps.velocity[2] == pytest.approx(0.7) and ps.velocity[0] == 0.0
