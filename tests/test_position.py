"""Position controller (2.16)-(2.19) and desired attitude (2.17): Lee's rule and PX4's."""

import math

import numpy as np
import pytest

from offboard.control.position import (
    PositionController,
    desired_attitude_lee,
    desired_attitude_px4,
)
from offboard.control.so3 import is_rotation, rot_to_euler, rot_z

M, G = 0.31, 9.80665
E3 = np.array((0.0, 0.0, 1.0))
Z = np.zeros(3)


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def tilt_of(f):
    """Angle between the force and straight up (-e3), rad."""
    return math.acos(max(-1.0, min(1.0, -f[2] / np.linalg.norm(f))))


def test_hover_gives_weight_and_level_attitude():
    pc = PositionController(M)
    p = np.array((1.0, -2.0, -3.0))
    f = pc.update(p, Z, p, Z, Z, 0.004)
    assert np.allclose(f, (0.0, 0.0, -M * G), atol=1e-15)
    for yaw in (0.0, 0.7, -2.0, math.pi):
        for build in (desired_attitude_lee, desired_attitude_px4):
            R_d, T_c = build(f, yaw)
            assert T_c == pytest.approx(M * G, rel=1e-15)
            assert np.allclose(R_d, rot_z(yaw), atol=1e-15)


def test_desired_attitude_aligns_b3_and_is_a_rotation():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        f = rng.normal(size=3) * 5
        yaw = rng.uniform(-math.pi, math.pi)
        for build in (desired_attitude_lee, desired_attitude_px4):
            R_d, T_c = build(f, yaw)
            assert is_rotation(R_d, tol=1e-12)
            assert np.allclose(R_d @ E3, -f / np.linalg.norm(f), atol=1e-12)  # (2.17)
            assert T_c == pytest.approx(np.linalg.norm(f), rel=1e-14)


def test_lee_and_px4_share_b3_and_give_the_yaw():
    rng = np.random.default_rng(1)
    for _ in range(2000):
        tilt = rng.uniform(0, math.radians(60))
        az = rng.uniform(-math.pi, math.pi)
        f = -4.0 * np.array((math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az),
                             math.cos(tilt)))
        yaw = rng.uniform(-math.pi, math.pi)
        R_l, _ = desired_attitude_lee(f, yaw)
        R_p, _ = desired_attitude_px4(f, yaw)
        assert np.allclose(R_l[:, 2], R_p[:, 2], atol=1e-14)
        # they differ by a rotation about the common b3 only
        D = R_p.T @ R_l
        assert np.allclose(D @ E3, E3, atol=1e-12)
        # PX4: body_x normal to y_C -> the Euler yaw is exactly yaw_d
        assert abs(wrap(rot_to_euler(R_p)[2] - yaw)) < 1e-12
        # Lee: b1 is b1c projected on the plane normal to b3 -> yaw error <= tan^2(tilt)/2
        err = abs(wrap(rot_to_euler(R_l)[2] - yaw))
        assert err <= 0.5 * math.tan(tilt) ** 2 + 1e-12
        if tilt < math.radians(5):
            assert err < 4e-3


def test_lee_b2_is_normal_to_b1c():
    # Lee's rule b2d = b3d x b1c / |.|: b2d has no component along the yaw direction
    rng = np.random.default_rng(2)
    for _ in range(200):
        f = rng.normal(size=3) + (0, 0, -3)
        yaw = rng.uniform(-3, 3)
        R, _ = desired_attitude_lee(f, yaw)
        assert abs(R[:, 1] @ (math.cos(yaw), math.sin(yaw), 0.0)) < 1e-14


def test_tilt_and_thrust_limits_with_vertical_priority():
    pc = PositionController(M, tilt_max=math.radians(45), thrust_max=6.12)
    # tilt limited: weight plus 20 m/s^2 forward -> horizontal cut to the vertical
    f = pc.update(Z, Z, Z, Z, (20.0, 0.0, 0.0), 0.004)
    assert np.allclose(f, (M * G, 0.0, -M * G), rtol=1e-14)
    assert pc.tilt_limited and not pc.thrust_limited
    # thrust limited straight up: vertical clamped to thrust_max
    pc.reset()
    f = pc.update(Z, Z, Z, Z, (0.0, 0.0, -15.0), 0.004)
    assert np.allclose(f, (0.0, 0.0, -6.12)) and pc.thrust_limited
    # both: vertical 5 N kept, horizontal to sqrt(6.12^2 - 5^2) = 3.529 N along the command
    pc.reset()
    a_z = G - 5.0 / M
    f = pc.update(Z, Z, Z, Z, (3.0 / M, 4.0 / M, a_z), 0.004)
    assert f[2] == pytest.approx(-5.0)
    assert np.hypot(f[0], f[1]) == pytest.approx(math.sqrt(6.12**2 - 25.0))
    assert f[1] / f[0] == pytest.approx(4.0 / 3.0)
    assert np.linalg.norm(f) == pytest.approx(6.12)

    rng = np.random.default_rng(3)
    for _ in range(3000):
        pc.reset()
        p, v, p_d, v_d = (rng.normal(size=3) * 3 for _ in range(4))
        a_d = rng.normal(size=3) * 10
        f = pc.update(p, v, p_d, v_d, a_d, 0.004)
        a = a_d + 4 * (p_d - p) + 4 * (v_d - v)  # first step: integral still zero
        f_cmd = M * (a - G * E3)
        assert np.linalg.norm(f) <= 6.12 * (1 + 1e-12)
        assert tilt_of(f) <= math.radians(45) + 1e-12
        up_cmd = -f_cmd[2]
        if pc.thrust_min <= up_cmd <= 6.12:
            assert -f[2] == pytest.approx(up_cmd, rel=1e-12)  # vertical kept first
        h_cmd, h = f_cmd[:2], f[:2]
        if np.linalg.norm(h) > 1e-9:
            cos = h @ h_cmd / (np.linalg.norm(h) * np.linalg.norm(h_cmd))
            assert cos == pytest.approx(1.0, abs=1e-12)  # direction kept
        assert np.linalg.norm(h) <= np.linalg.norm(h_cmd) * (1 + 1e-12)


def test_integral_clamp():
    pc = PositionController(M, i_limit=1.5)
    for _ in range(5000):
        pc.update(Z, Z, (10.0, -10.0, 10.0), Z, Z, 0.01)
    assert np.allclose(pc.integral, (1.5, -1.5, 1.5))


def simulate_point_mass(pc, p_d, F_ext, T=60.0, dt=0.004):
    """m v' = m g e3 + f_d + F_ext, exact for f_d held over each step."""
    p, v = np.zeros(3), np.zeros(3)
    for _ in range(int(T / dt)):
        f = pc.update(p, v, p_d, Z, Z, dt)
        acc = G * E3 + (f + F_ext) / M
        p = p + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
    return p, v


def test_point_mass_converges_without_steady_state_error_under_constant_force():
    p_d = np.array((1.0, -2.0, -1.5))
    F = np.array((0.3, -0.2, 0.25))  # N, about 1 m/s^2 on 0.31 kg
    pc = PositionController(M)
    p, v = simulate_point_mass(pc, p_d, F)
    assert np.linalg.norm(p - p_d) < 1e-4 and np.linalg.norm(v) < 1e-4
    # the integral carries the disturbance: a_i = -F/m
    assert np.allclose(pc.integral, -F / M, atol=1e-4)
    # without the integral the same force leaves the offset F / (m kp)
    pc0 = PositionController(M, ki=0.0)
    p0, _ = simulate_point_mass(pc0, p_d, F)
    assert np.allclose(p0 - p_d, F / (M * 4.0), atol=1e-4)


def test_for_airframe_thrust_limit():
    pc = PositionController.for_airframe(M, T_max=1.7, saturation=0.7)
    assert pc.thrust_max == pytest.approx(0.9 * 4 * 1.7 * 0.7)
    assert PositionController(M).thrust_max == pytest.approx(0.9 * 4 * 1.7)


def test_sequence_inputs_give_the_ndarray_result_and_clamps_are_exact():
    """Tuples / lists (the flight loop's state and setpoints) give bit-identical forces and
    flags to ndarrays; the integral saturates at exactly +-i_limit and the vertical at
    exactly thrust_min / thrust_max (the clamps of (2.16)-(2.19))."""
    rng = np.random.default_rng(9)
    lim = (0.5, 1.0, 2.0)
    a, b = PositionController(M, i_limit=lim), PositionController(M, i_limit=lim)
    for k in range(3000):
        p, v, p_d, v_d, a_d = rng.normal(size=(5, 3)) * (5.0 if k % 4 == 0 else 1.0)
        f_a = a.update(p, v, p_d, v_d, a_d, 0.01)
        f_b = b.update(tuple(p), list(v), tuple(p_d), list(v_d), tuple(a_d), 0.01)
        assert type(f_b) is np.ndarray and f_b.shape == (3,)
        np.testing.assert_array_equal(f_a, f_b)
        np.testing.assert_array_equal(a.integral, b.integral)
        assert (a.tilt_limited, a.thrust_limited) == (b.tilt_limited, b.thrust_limited)
        assert np.all(np.abs(a.integral) <= lim)
    pc = PositionController(M, i_limit=lim)
    for _ in range(2000):
        pc.update(Z, Z, (3.0, -3.0, 3.0), Z, Z, 0.01)
    assert pc.integral.tolist() == [0.5, -1.0, 2.0]
    pc = PositionController(M, thrust_max=5.0)
    assert pc.update(Z, Z, Z, Z, (0.0, 0.0, -100.0), 0.004)[2] == -5.0  # thrust_max
    assert pc.update(Z, Z, Z, Z, (0.0, 0.0, 100.0), 0.004)[2] == -pc.thrust_min  # free fall


def test_desired_attitude_from_a_list_force_and_a_zero_force():
    f = [0.3, -0.4, -2.9]
    for build in (desired_attitude_lee, desired_attitude_px4):
        R_l, T_l = build(f, 0.4)
        R_a, T_a = build(np.array(f), 0.4)
        np.testing.assert_array_equal(R_l, R_a)
        assert T_l == T_a and type(T_l) is float
        R_0, T_0 = build((0.0, 0.0, 0.0), 0.4)  # zero force: level, zero thrust
        assert T_0 == 0.0 and np.allclose(R_0 @ E3, E3, atol=0.0)
        assert R_0.shape == (3, 3) and is_rotation(R_0, tol=1e-15)
