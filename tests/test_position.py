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


# ------------------------------------------------------------ the "px4" integral (anti-windup)
def simulate_lagged(pc, p0, p_d, T=10.0, dt=0.004, tau=0.05, F_ext=Z):
    """Point mass m v' = m g e3 + f + F_ext whose force f follows f_d with a first-order lag
    ``tau`` (s; the attitude loop); returns times, positions and the integral per step."""
    p, v, f = np.array(p0, float), np.zeros(3), np.array((0.0, 0.0, -M * G))
    ts, ps, ais = [], [], []
    a = dt / (tau + dt)
    for k in range(int(T / dt)):
        fd_ = pc.update(p, v, p_d, Z, Z, dt)
        f = f + a * (fd_ - f)
        acc = G * E3 + (f + F_ext) / M
        p = p + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
        ts.append((k + 1) * dt)
        ps.append(p.copy())
        ais.append(pc.integral)
    return np.array(ts), np.array(ps), np.array(ais)


def step_metrics(ts, ps, p0, p_d):
    p0, p_d = np.asarray(p0, float), np.asarray(p_d, float)
    err = np.linalg.norm(ps - p_d, axis=1)
    D = p_d - p0
    over = [float(np.max((ps[:, i] - p0[i]) / D[i]) - 1.0) for i in range(3) if D[i] != 0.0]
    return err, over


STEP0, STEP1 = (0.0, -2.0, -0.5), (0.0, 2.0, -2.5)  # (6.10) -> (6.11), the 4 m / 2 m step


def test_px4_integral_has_no_windup_on_the_4m_step_and_clamp_has():
    """The thesis's step (6.10)-(6.11) on a lagged point mass, both limits active at the step
    (tilt 45 deg, thrust 0.9 x 4 T_max): the "px4" form is within 5 cm 5 s after the step and
    stays there, overshoot <= 5 % per axis; the e_p integral ("clamp") winds up (the tail the
    mock flights showed: issue 15)."""
    res = {}
    for aw in ("px4", "clamp"):
        pc = PositionController(M, kp=4.0, kd=4.0, ki=0.8, i_limit=1.6, anti_windup=aw)
        ts, ps, ais = simulate_lagged(pc, STEP0, STEP1)
        err, over = step_metrics(ts, ps, STEP0, STEP1)
        res[aw] = (float(np.max(err[ts >= 5.0])), max(over), float(np.max(np.abs(ais))), ais[-1])
    e5, over, ai_max, ai_end = res["px4"]
    assert e5 < 0.05 and over <= 0.05
    assert np.all(np.abs(ai_end) < 0.05)  # nothing left to unwind (m/s^2)
    e5c, overc, ai_maxc, _ = res["clamp"]
    assert e5c > 0.2 and overc > 0.05 and ai_maxc == pytest.approx(1.6)  # at its clamp
    assert ai_max < 0.2 * ai_maxc


def test_px4_integral_still_removes_a_constant_force():
    """Steady state as the PID's: the integral carries the disturbance (a_i = -F/m), no offset."""
    F = np.array((0.3, -0.2, 0.25))  # N, about 1 m/s^2 on 0.31 kg
    pc = PositionController(M, anti_windup="px4")
    p_d = np.array((1.0, -2.0, -1.5))
    p, v = simulate_point_mass(pc, p_d, F)
    assert np.linalg.norm(p - p_d) < 1e-4 and np.linalg.norm(v) < 1e-4
    assert np.allclose(pc.integral, -F / M, atol=1e-4)


def test_px4_linear_step_has_no_slow_mode():
    """Below the limits: the integral's zero at -ki/kp cancels the closed-loop pole exactly, the
    step response is kp / (s^2 + (kd - ki/kp) s + kp) (2 rad/s, damping 0.95): no overshoot
    beyond that pair's 0.01 %, nothing left after 5 s. PX4's own mapping (a_i' = (ki kd/kp) e_s)
    leaves a 1.5 % mode at -0.198 1/s: 0.3 % of the step still at 8 s."""
    p0, p1 = (0.0, 0.0, -1.0), (0.2, 0.1, -1.1)
    pc = PositionController(M, anti_windup="px4", i_speed=100.0)  # the weight w = 1 throughout
    ts, ps, ais = simulate_lagged(pc, p0, p1, tau=1e-6)
    err, over = step_metrics(ts, ps, p0, p1)
    step = float(np.linalg.norm(np.subtract(p1, p0)))
    assert max(over) < 1e-3
    assert err[np.searchsorted(ts, 5.0)] < 1e-3 * step and err[np.searchsorted(ts, 8.0)] < 1e-4 * step
    assert np.max(np.abs(ais[-1])) < 1e-4


def test_px4_no_integration_while_limited_or_moving():
    pc = PositionController(M, anti_windup="px4", i_speed=0.3)
    # horizontal force cut by the tilt limit: x, y frozen; z integrates (nothing holds it)
    pc.reset(integral=(0.1, -0.2, 0.05))
    pc.update(Z, Z, (10.0, -10.0, -0.1), Z, Z, 0.01)
    assert pc.tilt_limited
    ai = pc.integral
    assert ai[0] == 0.1 and ai[1] == -0.2 and ai[2] < 0.05
    # thrust on its upper limit and the error asking for more: z frozen (PX4's vertical rule)
    pc.reset(integral=(0.0, 0.0, 0.05))
    pc.update(Z, Z, (0.0, 0.0, -10.0), Z, Z, 0.01)
    assert pc.thrust_limited and pc.integral[2] == 0.05
    # thrust on its lower limit and the error asking for less: frozen
    pc.reset(integral=(0.0, 0.0, 0.05))
    pc.update(Z, Z, (0.0, 0.0, 30.0), Z, Z, 0.01)
    assert pc.integral[2] == 0.05
    # at rest: the increment is w (ki e_p dt + c v_d dt), c = (ki/kp)(kd - ki/kp) = 0.76,
    # w = 1 - (0.05 / 0.3)^2
    pc.reset()
    pc.update(Z, Z, (0.0, 0.1, 0.0), (0.0, 0.05, 0.0), Z, 0.01)
    assert pc.integral[1] == pytest.approx((1 - (0.05 / 0.3) ** 2) * (0.8 * 0.1 + 0.76 * 0.05) * 0.01)
    # moving 0.31 m/s relative to the reference (the rate of the position itself, low-passed
    # over 0.1 s, not the velocity argument): weight 0, nothing integrated
    pc.reset()
    for k in range(200):
        pc.update((0.0, 0.31 * 0.01 * k, 0.0), Z, (0.0, 0.2, 0.0), Z, Z, 0.01)
    before = pc.integral
    pc.update((0.0, 0.31 * 2.0, 0.0), Z, (0.0, 0.2, 0.0), Z, Z, 0.01)
    assert pc.integral.tolist() == before.tolist()
    # a velocity estimate that is off (PX4 SITL's EKF2: 0.3-0.4 m/s off its own position's rate)
    # neither stops the integral nor moves its steady state: the position goes to p_d
    pc = PositionController(M, anti_windup="px4")
    p, v, dt = np.zeros(3), np.zeros(3), 0.004
    for _ in range(int(60.0 / dt)):
        f = pc.update(p, v + (0.0, 0.35, 0.0), (0.0, 0.5, -1.0), Z, Z, dt)
        acc = G * E3 + f / M
        p, v = p + v * dt + 0.5 * acc * dt * dt, v + acc * dt
    assert np.linalg.norm(p - (0.0, 0.5, -1.0)) < 1e-3
    assert pc.velocity_correction == pytest.approx((0.0, -0.35, 0.0), abs=1e-3)  # what the runner's settle uses
    assert PositionController(M).velocity_correction == (0.0, 0.0, 0.0)


def test_px4_speed_limits_as_mpc_vel_max():
    """v_sp limited as PX4's MPC_XY_VEL_MAX (constrainXY: the position part first) and
    MPC_Z_VEL_MAX_UP / DN: a long step cruises at the limit."""
    pc = PositionController(M, anti_windup="px4", vel_max_xy=1.5, vel_max_up=0.8, vel_max_down=0.6)
    f = pc.update(Z, Z, (80.0, 60.0, 0.0), Z, Z, 0.004)  # a_xy = kd |v_sp| = 4 x 1.5 m/s^2
    assert math.hypot(f[0], f[1]) == pytest.approx(M * 4.0 * 1.5)
    pc = PositionController(M, anti_windup="px4", ki=0.0, vel_max_xy=1.5, vel_max_up=0.8, vel_max_down=0.6)
    p, v = np.zeros(3), np.zeros(3)
    dt = 0.004
    vmax_xy = vz_min = 0.0
    for _ in range(int(6.0 / dt)):
        f = pc.update(p, v, (8.0, 6.0, -6.0), Z, Z, dt)
        acc = G * E3 + f / M
        p, v = p + v * dt + 0.5 * acc * dt * dt, v + acc * dt
        vmax_xy, vz_min = max(vmax_xy, math.hypot(v[0], v[1])), min(vz_min, v[2])
    assert vmax_xy == pytest.approx(1.5, abs=0.05) and vz_min == pytest.approx(-0.8, abs=0.03)
    assert math.atan2(v[1], v[0]) == pytest.approx(math.atan2(6.0, 8.0), abs=0.02)  # towards the target
    # the feedforward fills what the position part leaves: |v_sp| = 1.5 with v_d along y
    from offboard.control.position import _constrain_xy
    x, y = _constrain_xy(1.0, 0.0, 0.0, 2.0, 1.5)
    assert math.hypot(x, y) == pytest.approx(1.5) and x == pytest.approx(1.0)
    x, y = _constrain_xy(3.0, 4.0, 1.0, 0.0, 1.5)  # the position part alone is over: it, scaled
    assert (x, y) == pytest.approx((0.9, 1.2))
    with pytest.raises(ValueError):
        PositionController(M, anti_windup="px4", vel_max_xy=0.0)
    with pytest.raises(ValueError):
        PositionController(M, anti_windup="nope")
    with pytest.raises(ValueError):
        PositionController(M, anti_windup="px4", kp=0.0)


def test_px4_form_float_core_equals_array_interface():
    a = PositionController(M, anti_windup="px4", vel_max_xy=2.0)
    b = PositionController(M, anti_windup="px4", vel_max_xy=2.0)
    rng = np.random.default_rng(3)
    for _ in range(200):
        p, v, pd, vd, ad = (rng.normal(size=3) * s for s in (2.0, 1.0, 2.0, 1.0, 3.0))
        fa = a.update(p, v, pd, vd, ad, 0.004)
        fb = b.update_floats(p.tolist(), v.tolist(), pd.tolist(), vd.tolist(), ad.tolist(), 0.004)
        assert fa.tolist() == list(fb)
    assert a.integral.tolist() == b.integral.tolist()
