"""The flight plan (offboard.flight.plan): phase -> setpoint, unit-tested without a link.

States are plain objects (vehicle time ``t`` s, NED ``p`` m and ``v`` m/s); every number asserted
follows from the flight file and the plan's rules (take-off ramp, settle rule, experiment clock,
braking at 2 m/s^2, descent, pressed-down rule).
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from offboard.flight.config import load_flight
from offboard.flight.controller import FlightController
from offboard.flight.plan import BRAKE, PRESS_DEPTH, SETTLE_MORE, FlightPlan, Phase
from offboard.flight.trajectory import make_takeoff, make_trajectory

FLIGHTS = Path(__file__).resolve().parents[1] / "flights"


def _state(t, p, v=(0.0, 0.0, 0.0)):
    return SimpleNamespace(t=float(t), p=tuple(float(x) for x in p), v=tuple(float(x) for x in v))


def _plan(name="yaw30.toml", landing="offboard"):
    cfg = load_flight(FLIGHTS / name)
    ctrl = FlightController.from_config(cfg)
    return cfg, ctrl, FlightPlan(cfg, make_trajectory(cfg.trajectory), ctrl.hover_command_thrust(), landing=landing)


def _to_experiment(cfg, plan, t0=100.0):
    """Take off from the ground at ``t0`` and settle at once; returns the experiment's t = 0."""
    plan.begin_takeoff(t0, (0.0, 0.0, 0.0), 0.0, on_ground=True)
    start = tuple(cfg.trajectory.start)
    t = t0 + plan.ramp.duration
    assert plan.update(_state(t, start)).phase is Phase.SETTLE
    t += cfg.flight.settle_time
    st = plan.update(_state(t, start))
    assert st.phase is Phase.EXPERIMENT
    return t


def test_takeoff_follows_the_ramp_then_settles_at_the_start_point():
    cfg, ctrl, plan = _plan()
    msg = plan.begin_takeoff(10.0, (0.0, 0.0, 0.0), 0.0, on_ground=True)
    ramp = make_takeoff(cfg.trajectory, (0.0, 0.0, 0.0), 0.0)
    assert msg == f"to (0.0, 0.0, -1.0) at 1 m/s ({ramp.duration:.1f} s)" and plan.z_ground == 0.0
    for tp in (0.0, 0.3, 0.5 * ramp.duration):
        st = plan.update(_state(10.0 + tp, (0.0, 0.0, -0.1)))
        assert st.phase is Phase.TAKEOFF and not st.events
        np.testing.assert_array_equal(np.asarray(st.setpoint.p_d), np.asarray(ramp(tp).p_d))
    # the ramp has ended but the vehicle is 20 cm off: still TAKEOFF
    st = plan.update(_state(10.0 + ramp.duration, (0.0, 0.0, -0.8)))
    assert st.phase is Phase.TAKEOFF
    # within 15 cm: SETTLE, holding the trajectory's t = 0 (the start point [0, 0, -1])
    st = plan.update(_state(10.0 + ramp.duration + 0.004, (0.0, 0.0, -0.9)))
    assert st.phase is Phase.SETTLE
    assert st.events == [(Phase.SETTLE, "at the start point (10.0 cm), hovering 2 s")]
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 0.0, -1.0])
    assert plan.phase_t0 == 10.0 + ramp.duration + 0.004


def test_takeoff_gives_up_waiting_10_s_after_the_ramp_with_a_warning():
    cfg, ctrl, plan = _plan()
    plan.begin_takeoff(0.0, (0.0, 0.0, 0.0), 0.0, on_ground=True)
    d = plan.ramp.duration
    assert plan.update(_state(d + 9.99, (0.0, 0.0, -0.5))).phase is Phase.TAKEOFF
    st = plan.update(_state(d + 10.0, (0.0, 0.0, -0.5)))
    assert st.phase is Phase.SETTLE
    assert st.events[0] == ("WARNING", f"start point not reached after {d + 10.0:.1f} s (still 0.50 m away)")


def test_settle_waits_for_3_cm_and_5_cm_per_s_at_most_10_s_more():
    cfg, ctrl, plan = _plan()
    plan.begin_takeoff(0.0, (0.0, 0.0, 0.0), 0.0, on_ground=True)
    t = plan.ramp.duration
    plan.update(_state(t, (0.0, 0.0, -1.0)))
    settle = cfg.flight.settle_time
    # 4 cm off after the settle time: not settled, SETTLE goes on holding the start point
    st = plan.update(_state(t + settle, (0.04, 0.0, -1.0)))
    assert st.phase is Phase.SETTLE and plan.start_info is None
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 0.0, -1.0])
    # moving at 6 cm/s: not settled either
    assert plan.update(_state(t + settle + 1.0, (0.0, 0.0, -1.0), (0.06, 0.0, 0.0))).phase is Phase.SETTLE
    # SETTLE_MORE s later it goes on, says so, and records it
    st = plan.update(_state(t + settle + SETTLE_MORE, (0.04, 0.0, -1.0)))
    assert st.phase is Phase.EXPERIMENT
    assert st.events[0][0] == "WARNING" and "not settled after 12.0 s (4.0 cm, 0.00 m/s" in st.events[0][1]
    assert plan.start_info["settled"] is False and plan.start_info["distance_cm"] == 4.0
    assert plan.start_info["rule"] == {"distance_cm": 3.0, "speed_m_s": 0.05, "wait_max_s": settle + SETTLE_MORE}
    assert plan.exp_t0 == t + settle + SETTLE_MORE


def test_settle_judges_the_velocity_the_position_loop_feeds_back():
    cfg = load_flight(FLIGHTS / "yaw30.toml")
    ctrl = FlightController.from_config(cfg)
    corr = [(0.0, 0.0, 0.0)]
    plan = FlightPlan(cfg, None, ctrl.hover_command_thrust(), velocity_correction=lambda: corr[0])  # None: the file's
    plan.begin_takeoff(0.0, (0.0, 0.0, 0.0), 0.0, on_ground=True)
    t = plan.ramp.duration
    plan.update(_state(t, (0.0, 0.0, -1.0)))
    corr[0] = (0.0, 0.1, 0.0)  # v + b = 0.1 m/s although the estimate's v is 0
    assert plan.update(_state(t + 2.0, (0.0, 0.0, -1.0))).phase is Phase.SETTLE
    corr[0] = (0.0, 0.0, 0.0)
    st = plan.update(_state(t + 2.004, (0.0, 0.0, -1.0)))
    assert st.phase is Phase.EXPERIMENT and plan.start_info["settled"] is True


def test_experiment_runs_the_trajectory_on_its_own_clock_then_lands():
    cfg, ctrl, plan = _plan()
    t0 = _to_experiment(cfg, plan)
    # yaw30: y 4 m, z -2 m and yaw 30 deg steps at t = 1 s, from [0, 0, -1]
    st = plan.update(_state(t0 + 0.996, (0.0, 0.0, -1.0)))
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 0.0, -1.0])
    st = plan.update(_state(t0 + 1.0, (0.0, 0.0, -1.0)))
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 4.0, -3.0])
    assert st.setpoint.yaw_d == pytest.approx(math.radians(30.0))
    assert st.excitation is None and st.phase is Phase.EXPERIMENT
    # flight.duration after t = 0: LAND, descending at min(takeoff_speed, 1) = 1 m/s from the end point
    st = plan.update(_state(t0 + cfg.flight.duration, (0.0, 4.0, -3.0)))
    assert st.phase is Phase.LAND and st.events[0] == (Phase.LAND, "descending in OFFBOARD at 1 m/s")
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 4.0, -3.0])
    st = plan.update(_state(t0 + cfg.flight.duration + 1.5, (0.0, 4.0, -1.5)))
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 4.0, -1.5])
    assert st.setpoint.v_d == (0.0, 0.0, 1.0)
    # past 30 cm below the ground (3.3 s): a quarter of the speed, down to PRESS_DEPTH at most
    st = plan.update(_state(t0 + cfg.flight.duration + 3.7, (0.0, 4.0, -1.0)))
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 4.0, 0.3 + 0.25 * 0.4])
    assert st.setpoint.v_d == (0.0, 0.0, 0.25)
    st = plan.update(_state(t0 + cfg.flight.duration + 60.0, (0.0, 4.0, -1.0)))
    np.testing.assert_allclose(st.setpoint.p_d, [0.0, 4.0, PRESS_DEPTH])
    assert st.setpoint.v_d == (0.0, 0.0, 0.0)


def test_a_trajectory_ending_in_motion_is_braked_at_2_m_s2():
    cfg, ctrl, plan = _plan("circle_1p5.toml")
    t0 = _to_experiment(cfg, plan)
    last = plan.trajectory(cfg.flight.duration)
    v0 = np.asarray(last.v_d, dtype=float)
    speed = float(np.linalg.norm(v0))
    assert speed > 1.0  # r = 1 m at 1.5 rad/s
    st = plan.update(_state(t0 + cfg.flight.duration, tuple(last.p_d)))
    assert st.phase is Phase.LAND
    t_b = speed / BRAKE
    assert plan.land_from[3] == pytest.approx(t_b)
    assert f"braking from {speed:.1f} m/s for {t_b:.1f} s" in st.events[0][1]
    half = plan.land_setpoint(0.5 * t_b)
    np.testing.assert_allclose(half.v_d, 0.5 * v0, atol=1e-12)
    stop = plan.land_setpoint(t_b)
    np.testing.assert_allclose(stop.p_d[:2], np.asarray(last.p_d)[:2] + v0[:2] * t_b / 2.0, atol=1e-12)


def _landing():
    """A yaw30 plan at the start of LAND (from the end point [0, 4, -3]); (ctrl, plan, LAND's start time)."""
    cfg, ctrl, plan = _plan()
    t0 = _to_experiment(cfg, plan)
    tl = t0 + cfg.flight.duration
    assert plan.update(_state(tl, (0.0, 4.0, -3.0))).phase is Phase.LAND
    return ctrl, plan, tl


def test_touchdown_by_land_detector_by_height_or_pressed_down():
    ctrl, plan, tl = _landing()
    hover = ctrl.hover_command_thrust()
    # the vehicle's land detector: at once
    st = plan.update(_state(tl + 1.0, (0.0, 4.0, -2.0)), on_ground=lambda: True)
    assert st.phase is Phase.LANDED and st.setpoint is None
    assert st.events == [(Phase.LANDED, "on the ground: rotors to idle, disarming")]
    # near the take-off height and slow: after 0.5 s
    ctrl, plan, tl = _landing()
    assert plan.update(_state(tl + 3.0, (0.0, 4.0, -0.05))).phase is Phase.LAND
    assert plan.update(_state(tl + 3.496, (0.0, 4.0, -0.05))).phase is Phase.LAND
    assert plan.update(_state(tl + 3.5, (0.0, 4.0, -0.05))).phase is Phase.LANDED
    # pressed down: the setpoint past the descent's end, thrust < 80 % hover, |v_z| < 0.5, 1 s
    ctrl, plan, tl = _landing()
    z_est = -0.5  # a height estimate 50 cm off on the ground
    assert plan.update(_state(tl + 3.4, (0.0, 4.0, z_est)), last_thrust=0.7 * hover).phase is Phase.LAND
    assert plan.update(_state(tl + 4.0, (0.0, 4.0, z_est)), last_thrust=0.9 * hover).phase is Phase.LAND  # reset
    assert plan.update(_state(tl + 4.1, (0.0, 4.0, z_est)), last_thrust=0.7 * hover).phase is Phase.LAND
    assert plan.update(_state(tl + 5.096, (0.0, 4.0, z_est)), last_thrust=0.7 * hover).phase is Phase.LAND
    st = plan.update(_state(tl + 5.1, (0.0, 4.0, z_est)), last_thrust=0.7 * hover)
    assert st.phase is Phase.LANDED and "pressed down: thrust" in st.events[0][1]
    assert "-0.50 m from the take-off height" in st.events[0][1]


def test_press_down_lowers_the_thrust_to_half_the_hover_thrust_over_1_s():
    ctrl, plan, tl = _landing()
    hover = ctrl.hover_command_thrust()
    cmd = SimpleNamespace(thrust_norm=0.9)
    sp = plan.land_setpoint(1.0)  # still above the descent's end: untouched
    plan.press_down(_state(tl + 1.0, (0.0, 4.0, -2.0)), sp, cmd)
    assert cmd.thrust_norm == 0.9 and plan.press_t0 is None
    sp = plan.land_setpoint(3.5)
    plan.press_down(_state(tl + 3.5, (0.0, 4.0, -0.2)), sp, cmd)
    assert cmd.thrust_norm == hover and plan.press_t0 == tl + 3.5
    cmd.thrust_norm = 0.9
    plan.press_down(_state(tl + 4.0, (0.0, 4.0, -0.2)), sp, cmd)
    assert cmd.thrust_norm == pytest.approx(0.75 * hover)
    cmd.thrust_norm = 0.9
    plan.press_down(_state(tl + 9.0, (0.0, 4.0, -0.2)), sp, cmd)
    assert cmd.thrust_norm == pytest.approx(0.5 * hover)
    cmd.thrust_norm = 0.9  # falling at 0.5 m/s or more: the thrust is left alone
    plan.press_down(_state(tl + 9.0, (0.0, 4.0, -0.2), (0.0, 0.0, 0.6)), sp, cmd)
    assert cmd.thrust_norm == 0.9


def test_landing_by_command_gives_no_setpoint():
    cfg, ctrl, plan = _plan(landing="command")
    t0 = _to_experiment(cfg, plan)
    st = plan.update(_state(t0 + cfg.flight.duration, (0.0, 4.0, -3.0)))
    assert st.phase is Phase.LAND and st.setpoint is None and plan.land_from is None
    assert st.events == [(Phase.LAND, "setpoints stopped, commanding AUTO.LAND")]
    assert plan.update(_state(t0 + cfg.flight.duration + 1.0, (0.0, 4.0, -2.0))).setpoint is None
    with pytest.raises(ValueError):
        FlightPlan(cfg, None, 0.5, landing="auto")


def test_excitation_is_added_on_the_experiment_clock_only():
    cfg, ctrl, plan = _plan("ident_roll.toml")
    e = cfg.excitation
    plan.begin_takeoff(0.0, (0.0, 0.0, 0.0), 0.0, on_ground=True)
    assert plan.update(_state(0.1, (0.0, 0.0, 0.0))).excitation is None  # TAKEOFF
    t0 = _to_experiment(cfg, plan, t0=200.0)
    for te in (0.0, e.start + 0.1, e.start + 1.234, e.start + e.duration - 0.01):
        st = plan.update(_state(t0 + te, tuple(cfg.trajectory.start)))
        ex = [0.0, 0.0, 0.0]
        ex[e.index] = e.at(round(te, 9))
        assert st.excitation == tuple(ex)
    assert any(plan.update(_state(t0 + e.start + k * 0.2, tuple(cfg.trajectory.start))).excitation[e.index] != 0.0
               for k in range(10))


def test_begin_takeoff_in_the_air_lands_back_at_z_0():
    cfg, ctrl, plan = _plan()
    plan.begin_takeoff(0.0, (0.0, 0.0, -2.0), 0.0, on_ground=False)
    assert plan.z_ground == 0.0 and plan.phase is Phase.TAKEOFF
    plan.begin_takeoff(0.0, (0.0, 0.0, 0.05), 0.0, on_ground=True)
    assert plan.z_ground == 0.05
