"""FlightController: the per-step law of a flight, in closed loop with the project's physics.

The vehicle is ``offboard.vehicles.Multirotor`` (ANT-X airframe file) with the mock's rate
controller law (``RatePID``, Table 6.2 gains from the airframe's [params], ANT-X integrator),
stepped at 250 Hz in process: no MAVLink, no sockets.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from offboard.control import so3
from offboard.control.inner_loop import RatePID
from offboard.flight.config import flight_from_dict
from offboard.flight.controller import FlightController, quat_to_rows, rows_to_euler
from offboard.flight.trajectory import Setpoint, make_trajectory
from offboard.vehicles.multirotor import Multirotor

DT = 1.0 / 250.0


def make_config(law="hierarchical", feedforward=True, steps=None, kind="steps", start=(0.0, 0.0, -1.0),
                duration=10.0, setpoint_mode="body_rate", max_rate_deg_s=900.0, saturation=1.0, circle=None,
                drag=None):
    d = {
        "flight": {"name": "unit", "duration": duration, "settle_time": 1.0},
        "control": {"law": law, "feedforward": feedforward, "setpoint_mode": setpoint_mode,
                    "command_filter": {"omega_n": 30.0}, "hierarchical": {"K_r": [3.0, 3.0, 17.0]}},
        "trajectory": {"kind": kind},
        "safety": {"max_rate_deg_s": max_rate_deg_s},
        "mock": {"saturation": saturation},
    }
    if kind == "circle":
        d["trajectory"]["circle"] = circle
    else:
        d["trajectory"]["start"] = list(start)
        if kind == "steps":
            d["trajectory"]["steps"] = steps
    return flight_from_dict(d)


def sample(vehicle):
    st = vehicle.state
    return SimpleNamespace(p=st.p.tolist(), v=st.v.tolist(), q=so3.rot_to_quat(st.R).tolist(), w=st.w.tolist())


def fly(cfg, T, saturation=1.0, controller=None, record=None):
    """Closed loop: FlightController -> RatePID (the mock's law) -> Multirotor, 250 Hz, T seconds."""
    af = cfg.airframe
    mr = Multirotor(af)
    mr.set_saturation(saturation)
    mr.reset(p=cfg.trajectory.start)
    g = af.rate_gains()
    pid = RatePID(g["Kp"], g["Ki"], g["Kd"], g["N"], DT, i_limit=g["i_limit"], anti_windup=g["anti_windup"])
    fc = controller or FlightController.from_config(cfg, saturation=saturation)
    gen = make_trajectory(cfg.trajectory)  # the setpoints (the flight plan's experiment phase)
    rows = []
    n = int(round(T / DT))
    for k in range(n):
        s = sample(mr)
        t = k * DT
        cmd = fc.step(s, gen(t), DT)
        if cfg.control.setpoint_mode == "torque":
            u = cmd.torque_norm
        else:
            u = np.clip(pid.update(cmd.w_v, s.w), -1.0, 1.0)
        mr.step_normalized(cmd.thrust_norm, u, DT)
        st = mr.state
        yaw = rows_to_euler(st.R)[2]
        rows.append((t + DT, *st.p, yaw, *cmd.p_d, cmd.yaw_sp, cmd.thrust_norm))
        if record is not None:
            record.append((s, cmd))
    return np.array(rows), fc


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------ closed loop
def test_hover_holds_position_and_weight():
    cfg = make_config(kind="hover", start=(0.5, -0.5, -1.2))
    rows, fc = fly(cfg, 4.0)
    tail = rows[rows[:, 0] > 3.0]
    err = np.linalg.norm(tail[:, 1:4] - np.array([0.5, -0.5, -1.2]), axis=1)
    assert err.max() < 0.005  # m: it starts there at rest and stays
    assert np.abs(tail[:, 4]).max() < math.radians(0.1)
    # at rest the thrust holds the weight: T_c / (4 T_max) = m g / (4 T_max) = 0.447
    af = cfg.airframe
    assert tail[:, 9].mean() == pytest.approx(af.mass * af.g / (4 * af.T_max), rel=2e-3)


@pytest.mark.parametrize("law", ["hierarchical", "geodesic"])
def test_step_setpoint_is_reached(law):
    steps = [{"t": 0.5, "position": [0.6, 0.3, -1.4], "yaw_deg": 60.0}]
    cfg = make_config(law, steps=steps, duration=10.0)
    rows, _ = fly(cfg, 10.0)
    final = rows[-1]
    assert np.linalg.norm(final[1:4] - np.array([0.6, 0.3, -1.4])) < 0.05
    assert abs(math.degrees(wrap(final[4] - math.radians(60.0)))) < 1.0
    # the vehicle moved: halfway point passed within 2 s of the step
    t_half = rows[np.argmax(rows[:, 1] > 0.3), 0]
    assert 0.5 < t_half < 2.5


def test_yaw120_geodesic_overshoots_less_than_hierarchical():
    """Section 6.2.4, (6.5) with 120 deg: DESIGN.md's reference gives 27.5 / 8.5 % (thesis 32.6 / 5.6 %)."""
    steps = [{"t": 1.0, "position": [0.0, 4.0, -3.0], "yaw_deg": 120.0}]
    out = {}
    for law in ("hierarchical", "geodesic"):
        rows, _ = fly(make_config(law, steps=steps, duration=6.0), 6.0)
        yaw = np.degrees(np.unwrap(rows[:, 4]))
        out[law] = ((yaw.max() - 120.0) / 120.0 * 100.0, 100 * np.abs(rows[:, 1]).max())
    hier, geo = out["hierarchical"], out["geodesic"]
    assert 15.0 < hier[0] < 40.0  # measured 26.4 %
    assert geo[0] < 12.0  # measured 6.7 %
    assert geo[0] < hier[0] / 2.0
    assert geo[1] < hier[1]  # max |x|: measured 9.6 vs 15.0 cm


# ------------------------------------------------------------------------------ the law
def maneuver_records(law, feedforward=True, T=2.0):
    steps = [{"t": 0.2, "position": [1.0, 1.0, -1.5], "yaw_deg": 90.0}]
    rec = []
    fly(make_config(law, feedforward, steps=steps, duration=5.0), T, record=rec)
    return rec


def test_outer_loop_uses_the_unfiltered_desired_attitude():
    rec = maneuver_records("hierarchical")
    moving = 0
    for s, cmd in rec:
        R = np.array(quat_to_rows(s.q))
        np.testing.assert_allclose(cmd.R_e, cmd.R_d.T @ R, atol=1e-12)
        if so3.rotation_angle(cmd.R_d.T @ cmd.R_f) > math.radians(2.0):
            moving += 1
    assert moving > 20  # the filter lags R_d by more than 2 deg in many steps: the check means something


@pytest.mark.parametrize("law,mask", [("hierarchical", (1, 1, 1)), ("geodesic", (1, 1, 0))])
def test_feedforward_term_and_geodesic_mask(law, mask):
    """w_v - gamma = mask * (R_e^T w_d) (2.23a); the geodesic law drops the yaw component (6.2.4)."""
    rec = maneuver_records(law)
    big_z = 0
    for s, cmd in rec:
        if cmd.rate_clamped:
            continue
        ff = cmd.R_e.T @ cmd.w_d
        np.testing.assert_allclose(cmd.w_v - cmd.gamma, np.array(mask) * ff, atol=1e-12)
        if abs(ff[2]) > 0.05:
            big_z += 1
            if law == "geodesic":
                assert cmd.w_v[2] == pytest.approx(cmd.gamma[2], abs=0.0)
    assert big_z > 10  # there was a yaw feedforward to drop


@pytest.mark.parametrize("law", ["hierarchical", "geodesic"])
def test_feedforward_off_gives_w_v_equal_gamma(law):
    rec = maneuver_records(law, feedforward=False)
    assert any(np.abs(cmd.gamma).max() > 0.5 for _, cmd in rec)
    for _, cmd in rec:
        np.testing.assert_array_equal(cmd.w_d, 0.0)
        np.testing.assert_array_equal(cmd.dw_d, 0.0)
        np.testing.assert_array_equal(cmd.w_v, cmd.gamma)


def test_thrust_normalization_and_limit():
    """thrust = T_c / (4 T_max) (T_max = 1.7 N), and T_c <= 0.9 * 4 T_max * saturation (0.7 here)."""
    steps = [{"t": 0.1, "position": [0.0, 0.0, -3.5], "yaw_deg": 0.0}]  # a 2.5 m climb: thrust limited
    cfg = make_config(steps=steps, saturation=0.7)
    rec = []
    fly(cfg, 1.5, saturation=0.7, record=rec)
    T_max = cfg.airframe.T_max
    ths = []
    for _, cmd in rec:
        assert cmd.thrust_norm == pytest.approx(min(cmd.T_c / (4 * T_max), 1.0), rel=1e-12)
        assert cmd.T_c <= 0.9 * 4 * T_max * 0.7 * (1 + 1e-12)
        ths.append(cmd.thrust_norm)
    assert max(ths) == pytest.approx(0.9 * 0.7, rel=1e-9)  # the limit was reached


def test_body_rates_clamped_to_the_envelope():
    steps = [{"t": 0.1, "position": [0.0, 0.0, -1.0], "yaw_deg": 150.0}]
    cfg = make_config(steps=steps, max_rate_deg_s=30.0)
    rec = []
    fly(cfg, 1.0, record=rec)
    lim = math.radians(30.0)
    assert any(cmd.rate_clamped for _, cmd in rec)
    for _, cmd in rec:
        assert np.abs(cmd.w_v).max() <= lim + 1e-15
        if not cmd.rate_clamped:
            np.testing.assert_allclose(cmd.w_v, cmd.gamma + cmd.R_e.T @ cmd.w_d, atol=1e-12)


def test_drag_feedforward_is_the_model_drag():
    """f_d(with) - f_d(without) = R C_p R^T v + c_a |v| v (Eq. (2.19)), before any limit."""
    cfg = make_config(kind="hover")
    af = cfg.airframe
    R = so3.euler_to_rot(0.1, -0.05, 0.7)
    v = np.array([1.2, -0.4, 0.3])
    s = SimpleNamespace(p=[0.0, 0.0, -1.0], v=v.tolist(), q=so3.rot_to_quat(R).tolist(), w=[0.0, 0.0, 0.0])
    sp = Setpoint(np.array([0.0, 0.0, -1.0]), np.array(v), np.zeros(3), 0.7, 0.0)  # no velocity error
    a = FlightController.from_config(cfg, drag_compensation=True).step(s, sp, DT)
    b = FlightController.from_config(cfg, drag_compensation=False).step(s, sp, DT)
    drag = R @ (af.C_p * (R.T @ v)) + af.c_a * np.linalg.norm(v) * v
    np.testing.assert_allclose(a.f_d - b.f_d, drag, rtol=1e-9, atol=1e-12)


def test_torque_mode_runs_the_inner_pid_at_the_control_rate():
    steps = [{"t": 0.2, "position": [0.5, 0.0, -1.2], "yaw_deg": 45.0}]
    cfg = make_config(steps=steps, setpoint_mode="torque")
    rec = []
    rows, _ = fly(cfg, 6.0, record=rec)
    i = cfg.control.inner
    pid = RatePID(i.Kp, i.Ki, i.Kd, i.N, DT, i_limit=i.i_limit, anti_windup=i.anti_windup)
    for s, cmd in rec:
        ref = np.clip(pid.update(cmd.w_v, s.w), -1.0, 1.0)
        np.testing.assert_allclose(cmd.torque_norm, ref, atol=1e-12)
    # and it flies: 5.4 cm from the target 5.8 s after the step (the slow tail of the position
    # PID's integral, time constant ~4 s with kp = kd = 4, ki = 0.8)
    assert np.linalg.norm(rows[-1, 1:4] - np.array([0.5, 0.0, -1.2])) < 0.08


def test_euler_of_the_desired_attitude_and_attitude_error_index():
    rec = maneuver_records("geodesic", T=1.0)
    for _, cmd in rec[::10]:
        assert cmd.euler_d == pytest.approx(so3.rot_to_euler(cmd.R_d), abs=1e-12)
        assert cmd.att_err == pytest.approx(so3.attitude_error_index(cmd.R_e), abs=1e-9)
        # (2.17): the thrust axis of R_d is -f_d / |f_d|
        np.testing.assert_allclose(cmd.R_d[:, 2], -cmd.f_d / np.linalg.norm(cmd.f_d), atol=1e-12)


def test_dt_is_clamped():
    cfg = make_config(kind="hover")
    s = SimpleNamespace(p=[0.0, 0.0, -1.0], v=[0.0, 0.0, 0.0], q=[1.0, 0.0, 0.0, 0.0], w=[0.0, 0.0, 0.0])
    fc = FlightController.from_config(cfg)
    sp = make_trajectory(cfg.trajectory)(0.0)
    for dt in (0.0, -1.0, 5.0, float("nan")):
        cmd = fc.step(s, sp, dt)
        assert np.all(np.isfinite(cmd.w_v)) and math.isfinite(cmd.thrust_norm)


@pytest.mark.parametrize("native", [False, True])
def test_the_controller_has_no_trajectory_and_needs_a_setpoint(native):
    """Issue 17: the flight plan owns the setpoints; ``step(state, setpoint, dt)`` tracks the one it is given."""
    from offboard import native as kernels

    if native and kernels.load("law") is None:
        pytest.skip("offboard.native._law not built (or OFFBOARD_NATIVE=0)")
    cfg = make_config(kind="hover")
    fc = FlightController.from_config(cfg, native=native)
    assert fc.native is native
    assert not hasattr(fc, "trajectory") and not hasattr(fc, "config")
    s = SimpleNamespace(p=[0.0, 0.0, -1.0], v=[0.0, 0.0, 0.0], q=[1.0, 0.0, 0.0, 0.0], w=[0.0, 0.0, 0.0])
    with pytest.raises(TypeError):
        fc.step(s, DT)  # no setpoint: no trajectory to fall back on
    with pytest.raises(TypeError, match="needs a setpoint"):
        fc.step(s, None, DT)
    sp = Setpoint(np.array([0.3, 0.0, -1.2]), np.zeros(3), np.zeros(3), 0.5, 0.0)
    cmd = fc.step(s, sp, DT)
    assert cmd.p_d is sp.p_d and cmd.yaw_sp == 0.5
    assert fc.step(s, setpoint=sp, dt=DT).f_d.tolist() != cmd.f_d.tolist()  # keywords; the integral moved on


def test_built_from_explicit_gains_is_from_config():
    """The constructor takes the gain objects; from_config only picks them out of the flight."""
    for law, mode in (("hierarchical", "body_rate"), ("geodesic", "torque")):
        steps = [{"t": 0.1, "position": [0.5, 0.0, -1.2], "yaw_deg": 30.0}]
        cfg = make_config(law=law, setpoint_mode=mode, steps=steps)
        c = cfg.control
        a = FlightController.from_config(cfg, saturation=0.9)
        b = FlightController(c.position, c.command_filter, c.hierarchical if law == "hierarchical" else c.geodesic,
                             cfg.airframe, rate_hz=c.rate_hz, max_rate=cfg.safety.max_rate,
                             inner=c.inner if mode == "torque" else None, attitude_rule=c.attitude_rule,
                             feedforward=c.feedforward, saturation=0.9)
        assert (a.law, a.setpoint_mode, b.law, b.setpoint_mode) == (law, mode, law, mode)
        gen = make_trajectory(cfg.trajectory)
        s = SimpleNamespace(p=[0.1, 0.0, -1.0], v=[0.2, 0.0, 0.0], q=[1.0, 0.0, 0.0, 0.0], w=[0.0, 0.1, 0.0])
        for k in range(50):
            ca, cb = a.step(s, gen(k * DT), DT), b.step(s, gen(k * DT), DT)
            assert (ca.w_v_floats, ca.thrust_norm, ca.T_c) == (cb.w_v_floats, cb.thrust_norm, cb.T_c)
            if mode == "torque":
                assert ca.torque_norm.tolist() == cb.torque_norm.tolist()
    with pytest.raises(TypeError):
        FlightController(c.position, c.command_filter, c.inner, cfg.airframe, rate_hz=250.0, max_rate=10.0)
