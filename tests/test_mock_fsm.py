"""The mock FCU's pure parts without sockets: commander state machine (modes, arming,
failsafes, auto-disarm), PX4 encodings, parameters, land detector, attitude law, geodesy."""

from __future__ import annotations

import math
import struct

import control
import numpy as np
import pytest

from mock_fcu.params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    ParamError,
    ParamStore,
    decode_value,
    default_param_defs,
    encode_value,
)
from mock_fcu.px4_autopilot import GeoReference, LandDetector, SimulatedPX4, px4_attitude_control, px4_position_gains
from mock_fcu.vehicle_fsm import Commander, MavResult, NavState, custom_mode_of, nav_state_of_custom_mode
from offboard.control import so3
from offboard.vehicles.airframe import load_airframe

ARM, SET_MODE, TAKEOFF, LAND, TERMINATE, RTL, MISSION_START = 400, 176, 22, 21, 185, 20, 300
NAN7 = (math.nan,) * 7


@pytest.fixture(scope="module")
def antx():
    return load_airframe()


@pytest.fixture
def params(antx):
    return ParamStore(default_param_defs(antx))


def texts(cmd: Commander) -> list[str]:
    return [t for _, t in cmd.pop_statustexts()]


def offboard_armed_in_air(params, t_sp=10.0) -> Commander:
    """A commander flying in OFFBOARD with setpoints up to ``t_sp``."""
    c = Commander(params)
    c.update(0.0, True, True)
    c.offboard_setpoint(0.5, "body_rate")
    assert c.set_mode(0.5, 1, 6, 0) == MavResult.ACCEPTED
    assert c.arm(0.6) == MavResult.ACCEPTED
    t = 0.6
    while t < t_sp - 1e-9:
        t = round(t + 0.05, 6)
        c.offboard_setpoint(t, "body_rate")
        c.update(t, False, False)
    assert c.nav_state == NavState.OFFBOARD and c.armed and c.have_taken_off
    c.pop_statustexts()
    c.pop_events()
    return c


# ---------------------------------------------------------------- encodings (DESIGN.md)

def test_custom_mode_encoding_matches_px4():
    assert custom_mode_of(NavState.OFFBOARD) == 0x00060000
    assert custom_mode_of(NavState.AUTO_LOITER) == 0x03040000
    assert custom_mode_of(NavState.AUTO_LAND) == 0x06040000
    assert custom_mode_of(NavState.AUTO_TAKEOFF) == 0x02040000
    assert custom_mode_of(NavState.POSCTL) == 3 << 16
    assert custom_mode_of(NavState.MANUAL) == 1 << 16
    for nav in NavState:
        back = nav_state_of_custom_mode(custom_mode_of(nav))
        expected = NavState.AUTO_LAND if nav == NavState.DESCEND else (
            NavState.MANUAL if nav == NavState.TERMINATION else nav)
        assert back == expected


def test_boot_heartbeat_is_px4_hold_standby(params):
    c = Commander(params)
    base, custom, status = c.heartbeat()
    assert c.nav_state == NavState.AUTO_LOITER and not c.armed
    assert base == 1 | 4 | 8 | 16  # CUSTOM | AUTO | GUIDED | STABILIZE (auto mode flags)
    assert custom == 0x03040000 and status == 3  # MAV_STATE_STANDBY


@pytest.mark.parametrize("mode,flags", [
    ((1, 1, 0), 1 | 64 | 16),   # MANUAL: manual input + stabilize (multicopter)
    ((1, 7, 0), 1 | 64 | 16),   # STABILIZED
    ((1, 2, 0), 1 | 64 | 16),   # ALTCTL
    ((1, 3, 0), 1 | 64 | 16),   # POSCTL
    ((1, 5, 0), 1 | 64),        # ACRO: rates only
    ((1, 4, 3), 1 | 4 | 8 | 16),  # HOLD
    ((1, 4, 6), 1 | 4 | 8 | 16),  # LAND
])
def test_base_mode_flags_per_mode_and_armed_bit(params, mode, flags):
    c = Commander(params)
    # a joystick, throttle where PX4 lets one arm (down; centre is enough in Altitude / Position)
    c.set_manual_control(0.0, True, -1.0)
    assert c.set_mode(0.0, *mode) == MavResult.ACCEPTED
    assert c.base_mode() == flags
    if mode[1] != 4 or mode[2] != 6:  # arming is impossible in LAND
        assert c.arm(0.1) == MavResult.ACCEPTED
        assert c.base_mode() == flags | 128
        assert c.system_status() == 4  # ACTIVE


def test_offboard_base_mode_depends_on_setpoint_kind(params):
    c = Commander(params)
    c.offboard_setpoint(0.0, "body_rate")
    assert c.set_mode(0.0, 1, 6, 0) == MavResult.ACCEPTED
    assert c.heartbeat()[:2] == (1, 0x00060000)  # body rates: only rates enabled -> no flag
    c.offboard_setpoint(0.1, "attitude")
    assert c.base_mode() == 1 | 16


# ---------------------------------------------------------------- offboard entry

@pytest.mark.parametrize("loss_t", [0.5, 1.0, 2.0])
def test_offboard_needs_a_setpoint_newer_than_com_of_loss_t(params, loss_t):
    params.set("COM_OF_LOSS_T", loss_t)
    c = Commander(params)
    assert c.set_mode(5.0, 1, 6, 0) == MavResult.TEMPORARILY_REJECTED
    assert any("Offboard" in t for t in texts(c))
    c.offboard_setpoint(5.0, "body_rate")
    assert c.set_mode(5.0 + loss_t + 0.001, 1, 6, 0) == MavResult.TEMPORARILY_REJECTED  # stale
    assert c.nav_state == NavState.AUTO_LOITER
    assert c.set_mode(5.0 + loss_t - 0.001, 1, 6, 0) == MavResult.ACCEPTED  # fresh
    assert c.nav_state == NavState.OFFBOARD


def test_offboard_rejected_when_armed_without_stream_accepted_with(params):
    c = Commander(params)
    assert c.arm(0.0) == MavResult.ACCEPTED
    assert c.set_mode(1.0, 1, 6, 0) == MavResult.TEMPORARILY_REJECTED
    c.offboard_setpoint(1.0)
    assert c.set_mode(1.2, 1, 6, 0) == MavResult.ACCEPTED


# ---------------------------------------------------------------- arming

@pytest.mark.parametrize("fail,word", [(1, "Gyro"), (2, "Accel"), (3, "Compass"), (4, "battery")])
def test_arming_refused_by_injected_preflight_failure(params, fail, word):
    params.set("SIM_FAIL_ARM", fail)
    c = Commander(params)
    assert c.arm(0.0) == MavResult.TEMPORARILY_REJECTED
    msgs = texts(c)
    assert any(m.startswith("Preflight Fail") and word in m for m in msgs)
    assert not c.armed
    # PX4 runs the checks for MAVLink commands even with the 21196 force code
    assert c.command(0.1, ARM, (1, 21196)) == MavResult.TEMPORARILY_REJECTED
    params.set("SIM_FAIL_ARM", 0)
    assert c.command(0.2, ARM, (1, 0)) == MavResult.ACCEPTED
    assert "Armed by external command" in texts(c)


def test_arming_refused_in_land_and_without_gps_in_hold(params):
    c = Commander(params)
    assert c.land(0.0) == MavResult.ACCEPTED
    assert c.arm(0.1) == MavResult.TEMPORARILY_REJECTED
    assert any("Land" in t for t in texts(c))
    params.set("SIM_GPS_FAIL", 1)
    c2 = Commander(params)
    # Hold cannot run without global position: disarmed, PX4 takes no failsafe action (the
    # mode stays the intention, Hold), and arming is refused since Hold cannot run
    assert c2.nav_state == NavState.AUTO_LOITER
    assert c2.arm(0.0) == MavResult.TEMPORARILY_REJECTED
    assert "Arming denied: Hold mode not available" in texts(c2)


def test_disarmed_after_an_offboard_loss_the_mode_is_the_intention_again(params):
    """Genuine PX4 SITL: offboard loss -> Return -> landed -> "Disarmed by landing", then its
    heartbeat said OFFBOARD (disarmed); arming is refused until setpoints come. Before: the
    mock stayed in Land."""
    params.set("COM_OBL_RC_ACT", 4)
    c = offboard_armed_in_air(params, t_sp=10.0)
    c.update(11.01, False, False)
    assert c.nav_state == NavState.AUTO_LAND and c.failsafe
    assert c.command(11.5, ARM, (0, 21196)) == MavResult.ACCEPTED
    c.update(11.6, True, True)
    assert c.nav_state == NavState.OFFBOARD and not c.failsafe and not c.armed
    assert c.arm(11.7) == MavResult.TEMPORARILY_REJECTED
    c.offboard_setpoint(11.8)
    assert c.arm(11.9) == MavResult.ACCEPTED and c.nav_state == NavState.OFFBOARD


def test_disarm_in_air_needs_force(params):
    c = offboard_armed_in_air(params)
    assert c.command(10.0, ARM, (0, 0)) == MavResult.TEMPORARILY_REJECTED
    assert "Disarming denied: not landed" in texts(c)
    assert c.command(10.0, ARM, (0, 21196)) == MavResult.ACCEPTED
    assert not c.armed


def test_arm_disarm_are_idempotent_and_bad_param_unsupported(params):
    c = Commander(params)
    assert c.command(0.0, ARM, (0,)) == MavResult.ACCEPTED  # already disarmed
    assert c.command(0.0, ARM, (0.5,)) == MavResult.ACCEPTED  # lroundf(0.5) = 1: arms
    assert c.armed
    assert c.command(0.0, ARM, (1,)) == MavResult.ACCEPTED  # already armed
    assert c.command(0.0, ARM, (2.5,)) == MavResult.UNSUPPORTED
    assert any("Unsupported ARM_DISARM param" in t for t in texts(c))


def test_unknown_commands_are_unsupported_never_silent(params):
    c = Commander(params)
    for cmd in (31000, 183, 200, 3000):
        assert c.command(0.0, cmd, (0,) * 7) == MavResult.UNSUPPORTED
    assert c.command(0.0, MISSION_START, (0,) * 7) == MavResult.DENIED
    assert c.command(0.0, RTL, (0,) * 7) == MavResult.ACCEPTED  # Return is flown (PX4: accepted)
    assert c.nav_state == NavState.AUTO_RTL


# ---------------------------------------------------------------- mode commands

def test_set_mode_details_as_px4(params):
    c = Commander(params)
    assert c.set_mode(0.0, 1, 8, 0) == MavResult.ACCEPTED  # unknown main mode: no change
    assert c.nav_state == NavState.AUTO_LOITER
    assert c.set_mode(0.0, 1, 4, 1) == MavResult.TEMPORARILY_REJECTED  # AUTO READY: unsupported
    assert "Unsupported auto mode" in texts(c)
    assert c.set_mode(0.0, 1, 4, 4) == MavResult.TEMPORARILY_REJECTED  # Mission: none loaded
    assert c.set_mode(0.0, 64 | 16, 0, 0) == MavResult.ACCEPTED  # base mode only
    assert c.nav_state == NavState.STAB
    assert c.set_mode(0.0, 64 | 8, 0, 0) == MavResult.ACCEPTED
    assert c.nav_state == NavState.POSCTL
    assert c.command(0.0, SET_MODE, (1, 4, 3)) == MavResult.ACCEPTED
    assert c.nav_state == NavState.AUTO_LOITER


def test_takeoff_then_hold_and_land_then_previous_mode_after_disarm(params):
    c = Commander(params)
    assert c.arm(0.0) == MavResult.ACCEPTED
    assert c.command(0.1, TAKEOFF, NAN7) == MavResult.ACCEPTED
    ev = c.pop_events()
    assert any(e.kind == "takeoff" and math.isnan(e.data) for e in ev)
    assert any(e.kind == "mode" and e.data == (NavState.AUTO_LOITER, NavState.AUTO_TAKEOFF) for e in ev)
    c.update(0.5, False, False)
    c.takeoff_complete(3.0)
    assert c.nav_state == NavState.AUTO_LOITER and c.user_intended == NavState.AUTO_LOITER
    assert c.command(5.0, LAND, NAN7) == MavResult.ACCEPTED
    assert c.nav_state == NavState.AUTO_LAND
    c.update(8.0, True, True)
    c.update(8.0 + params["COM_DISARM_LAND"] + 0.01, True, True)
    assert not c.armed
    assert c.nav_state == NavState.AUTO_LOITER  # Land prevents arming: back to the mode before


# ---------------------------------------------------------------- failsafes

@pytest.mark.parametrize("act,nav", [
    # Position / Altitude / Stabilized need RC: without it (always, on the mock) PX4 takes
    # NAV_RCL_ACT's action (default 2 Return, as genuine PX4 SITL flew it)
    (0, NavState.AUTO_RTL), (1, NavState.AUTO_RTL), (2, NavState.AUTO_RTL),
    (3, NavState.AUTO_RTL),
    (4, NavState.AUTO_LAND), (5, NavState.AUTO_LOITER), (6, NavState.TERMINATION),
])
def test_offboard_loss_action_com_obl_rc_act(params, act, nav):
    params.set("COM_OBL_RC_ACT", act)
    c = offboard_armed_in_air(params, t_sp=10.0)
    loss = params["COM_OF_LOSS_T"]
    c.update(10.0 + loss - 0.002, False, False)
    assert c.nav_state == NavState.OFFBOARD and not c.failsafe
    c.update(10.0 + loss + 0.002, False, False)
    assert c.nav_state == nav and c.failsafe
    assert c.system_status() == (8 if nav == NavState.TERMINATION else 5)  # CRITICAL
    assert any(t.startswith("Failsafe activated: No offboard signal") for t in texts(c))
    assert c.user_intended == NavState.OFFBOARD  # PX4 keeps the intention


@pytest.mark.parametrize("rcl,nav", [(0, NavState.AUTO_RTL), (1, NavState.AUTO_LOITER),
                                     (2, NavState.AUTO_RTL), (3, NavState.AUTO_LAND),
                                     (5, NavState.TERMINATION)])
def test_offboard_loss_manual_action_without_rc_takes_nav_rcl_act(params, rcl, nav):
    """PX4 Failsafe::checkModeFallback: COM_OBL_RC_ACT 0 (Position, PX4's default) with
    manual_control_signal_lost is NAV_RCL_ACT's action; genuine PX4 SITL SIH (no RC) went to
    Return. Before: the mock switched to Position and hovered for ever."""
    params.set("COM_OBL_RC_ACT", 0)
    params.set("NAV_RCL_ACT", rcl)
    c = offboard_armed_in_air(params, t_sp=10.0)
    c.update(11.01, False, False)
    assert c.nav_state == nav and c.failsafe and c.armed


def test_offboard_loss_manual_action_nav_rcl_act_disarm(params):
    params.set("COM_OBL_RC_ACT", 1)
    params.set("NAV_RCL_ACT", 6)
    c = offboard_armed_in_air(params, t_sp=10.0)
    c.update(11.01, False, False)
    assert not c.armed


def test_offboard_loss_disarm_action(params):
    params.set("COM_OBL_RC_ACT", 7)
    c = offboard_armed_in_air(params, t_sp=10.0)
    c.update(11.01, False, False)
    assert not c.armed
    assert "Disarmed by failsafe" in texts(c)


def test_offboard_loss_lands_when_hold_cannot_run(params):
    params.set("COM_OBL_RC_ACT", 5)
    c = offboard_armed_in_air(params, t_sp=10.0)
    params.set("SIM_GPS_FAIL", 1)
    c.update(11.01, False, False)
    assert c.nav_state == NavState.AUTO_LAND and c.failsafe


def test_offboard_resumes_when_setpoints_return_and_user_can_take_over(params):
    params.set("COM_OBL_RC_ACT", 5)
    c = offboard_armed_in_air(params, t_sp=10.0)
    c.update(11.1, False, False)
    assert c.nav_state == NavState.AUTO_LOITER
    c.offboard_setpoint(12.0)
    assert c.nav_state == NavState.OFFBOARD and not c.failsafe
    assert "Failsafe cleared" in texts(c)
    c.update(13.5, False, False)
    assert c.nav_state == NavState.AUTO_LOITER
    assert c.set_mode(13.6, 1, 3, 0) == MavResult.TEMPORARILY_REJECTED  # no sticks: Position cannot run
    c.set_manual_control(13.6, True, 0.0)  # a joystick connects
    assert c.set_mode(13.6, 1, 3, 0) == MavResult.ACCEPTED  # pilot takes over: Position
    assert c.nav_state == NavState.POSCTL and not c.failsafe


def test_termination_is_final(params):
    c = offboard_armed_in_air(params)
    assert c.command(10.0, TERMINATE, (1,)) == MavResult.ACCEPTED
    assert c.nav_state == NavState.TERMINATION and c.system_status() == 8
    assert c.set_mode(10.1, 1, 4, 3) == MavResult.TEMPORARILY_REJECTED
    assert c.nav_state == NavState.TERMINATION
    assert Commander(params).command(0.0, TERMINATE, (1,)) == MavResult.DENIED  # disarmed


# ---------------------------------------------------------------- auto-disarm

@pytest.mark.parametrize("delay", [1.0, 2.0, 3.5])
def test_auto_disarm_after_landing_com_disarm_land(params, delay):
    params.set("COM_DISARM_LAND", delay)
    c = offboard_armed_in_air(params, t_sp=10.0)
    c.set_mode(10.0, 1, 4, 3)  # Hold, so no failsafe interferes
    c.update(20.0, True, True)  # touchdown at 20 s
    c.update(20.0 + delay - 0.004, True, True)
    assert c.armed
    c.update(20.0 + delay + 0.004, True, True)
    assert not c.armed and "Disarmed by landing" in texts(c)


def test_landing_disarm_timer_restarts_after_a_bounce(params):
    c = offboard_armed_in_air(params)
    c.set_mode(10.0, 1, 4, 3)
    c.update(20.0, True, True)
    c.update(21.5, False, False)  # lifted again
    c.update(21.6, True, True)
    c.update(23.5, True, True)
    assert c.armed  # only 1.9 s landed
    c.update(23.61, True, True)
    assert not c.armed


@pytest.mark.parametrize("delay", [0.0, 5.0, 10.0])
def test_preflight_auto_disarm_com_disarm_prflt(params, delay):
    params.set("COM_DISARM_PRFLT", delay)
    c = Commander(params)
    c.arm(1.0)
    t = 1.0
    while t < 30.0:
        t += 0.1
        c.update(t, True, True)
        if not c.armed:
            break
    if delay <= 0.0:
        assert c.armed
    else:
        assert not c.armed and abs(t - (1.0 + delay)) < 0.11
        assert "Disarmed by auto preflight disarming" in texts(c)


# ---------------------------------------------------------------- parameters

def test_param_encoding_is_px4_bytewise():
    for v in (0, 1, 4, -7, 2 ** 31 - 1, -(2 ** 31)):
        f = encode_value(v, MAV_PARAM_TYPE_INT32)
        assert struct.pack("<f", f) == struct.pack("<i", v)
        assert decode_value(f, MAV_PARAM_TYPE_INT32) == v
    assert decode_value(4.0, MAV_PARAM_TYPE_INT32) == 0x40800000  # a float sent for an int
    assert encode_value(0.1, MAV_PARAM_TYPE_REAL32) == struct.unpack("<f", struct.pack("<f", 0.1))[0]


def test_param_store_defaults_order_and_set(antx):
    P = ParamStore(default_param_defs(antx))
    assert P.names == sorted(P.names) and len(set(P.names)) == len(P)
    assert P["MC_ROLLRATE_P"] == pytest.approx(antx.params["MC_ROLLRATE_P"], rel=1e-6)
    assert P["SIM_RATE_INT"] == 1  # the ANT-X airframe's integrator is the clamp
    assert P.mav_type("COM_OBL_RC_ACT") == MAV_PARAM_TYPE_INT32
    assert P.mav_type("COM_OF_LOSS_T") == MAV_PARAM_TYPE_REAL32
    seen = []
    P.subscribe(lambda n, v: seen.append((n, v)))
    h = P.hash()
    assert P.set_encoded("COM_OBL_RC_ACT", encode_value(4, MAV_PARAM_TYPE_INT32))
    assert P["COM_OBL_RC_ACT"] == 4 and seen == [("COM_OBL_RC_ACT", 4)] and P.hash() != h
    assert not P.set("COM_OBL_RC_ACT", 4)  # unchanged: no callback
    with pytest.raises(ParamError):
        P.set("NOT_A_PARAM", 1)
    with pytest.raises(ParamError):
        P.set("MC_ROLLRATE_P", math.nan)
    assert P.name_at(P.index("MPC_LAND_SPEED")) == "MPC_LAND_SPEED"


# ---------------------------------------------------------------- land detector

def _detector(params):
    d = LandDetector(params)
    d.update(0.0, False, (0, 0, 0), (0, 0, 0), 0.0, False)
    return d


def test_land_detector_hysteresis_chain(params):
    d = _detector(params)
    t, dt = 0.0, 0.004
    # flying: thrust at hover, climbing -> nothing
    for _ in range(100):
        t += dt
        assert d.update(t, True, (0, 0, -1.0), (0, 0, 0), 0.45, False) == (False, False, False)
    # touchdown with minimal thrust at t0: ground contact after 0.35 s, maybe after +0.25, landed +0.3
    t0 = t + dt
    states = []
    for k in range(300):
        t = t0 + k * dt
        states.append((t - t0, *d.update(t, True, (0, 0, 0), (0, 0, 0), 0.10, True)))
    first = [next(s[0] for s in states if s[i]) for i in (1, 2, 3)]
    assert first[0] == pytest.approx(0.35, abs=dt + 1e-9)
    assert first[1] == pytest.approx(0.60, abs=2 * dt + 1e-9)
    assert first[2] == pytest.approx(0.90, abs=3 * dt + 1e-9)
    # vertical movement above 2.5 LNDMC_Z_VEL_MAX (the widened threshold once landed) ends it at once
    assert d.update(t + dt, True, (0, 0, -0.7), (0, 0, 0), 0.10, False) == (False, False, False)


def test_land_detector_thresholds(params):
    """PX4 v1.14: with climb-rate control, ground contact = low thrust AND commanded descent
    (>= 1.1 LNDMC_Z_VEL_MAX); without it (rates, attitude), low thrust alone; roll / pitch
    rate (not yaw) above LNDMC_ROT_MAX blocks maybe-landed."""
    hover, tmin = params["MPC_THR_HOVER"], params["MPC_THR_MIN"]
    low = tmin + (hover - tmin) * params["LNDMC_LOW_T_THR"]

    def flying():
        d = _detector(params)  # disarmed: all states true, as PX4 starts
        assert d.update(0.004, True, (0, 0, -1.0), (0, 0, 0), hover, False) == (False, False, False)
        return d

    def run(thrust, descend, climb_rate=True, w=(0, 0, 0), n=500):
        d = flying()
        for k in range(n):
            out = d.update(0.008 + k * 0.004, True, (0, 0, 0), w, thrust, descend, climb_rate)
        return out

    assert not run(low - 0.01, False)[0]  # low thrust, no commanded descent
    assert not run(low + 0.01, True)[0]  # commanded descent, thrust above the low threshold
    gc, maybe, _ = run(low - 0.01, True)
    assert gc and not maybe  # ground contact, but not maybe-landed above minimal thrust
    assert run(low - 0.01, False, climb_rate=False)[0]  # rate / attitude modes: thrust only
    assert run(0.0, True, w=(0, 0, math.radians(25)))[1]  # yaw rate is not considered
    assert not run(0.0, True, w=(math.radians(15), math.radians(15), 0))[1]  # 21 deg/s roll+pitch
    d = LandDetector(params)
    vz = params["LNDMC_Z_VEL_MAX"]
    assert d.descent_commanded(1.1 * vz + 1e-6) and not d.descent_commanded(1.1 * vz - 1e-6)
    assert not d.descent_commanded(math.nan)
    # once maybe-landed, vertical speed and rotation thresholds widen by 2.5
    d = flying()
    for k in range(300):
        d.update(0.008 + k * 0.004, True, (0, 0, 0), (0, 0, 0), 0.0, True)
    assert d.maybe_landed
    assert d.update(1.204, True, (0, 0, 2.0 * vz), (math.radians(40), 0, 0), 0.0, False)[1]
    assert not d.update(1.208, True, (0, 0, 2.6 * vz), (0, 0, 0), 0.0, False)[0]
    d2 = _detector(params)
    assert d2.update(3.0, False, (0, 0, -3), (1, 1, 1), 1.0, False) == (True, True, True)  # disarmed


# ---------------------------------------------------------------- PX4 attitude P law

GAINS = (6.5, 6.5, 2.8)
RMAX = tuple(math.radians(x) for x in (220.0, 220.0, 200.0))


def test_attitude_law_axis_errors_closed_form():
    q = (1.0, 0.0, 0.0, 0.0)
    for th in (0.05, 0.3, 1.0):
        qd = tuple(so3.rot_to_quat(so3.euler_to_rot(th, 0.0, 0.0)))
        r = px4_attitude_control(q, qd, math.nan, GAINS, 0.4, (100.0,) * 3)
        assert r[0] == pytest.approx(2.0 * math.sin(th / 2) * GAINS[0], rel=1e-9)
        assert abs(r[1]) < 1e-12 and abs(r[2]) < 1e-12
    for psi, w in ((0.2, 0.4), (1.5, 0.4), (0.7, 1.0)):
        qd = tuple(so3.rot_to_quat(so3.rot_z(psi)))
        r = px4_attitude_control(q, qd, math.nan, GAINS, w, (100.0,) * 3)
        # yaw corrected with weight w, gain divided by w (AttitudeControl::setProportionalGain)
        assert r[2] == pytest.approx(2.0 * math.sin(w * psi / 2) * GAINS[2] / w, rel=1e-9)
    assert px4_attitude_control(q, q, math.nan, GAINS, 0.4, RMAX) == (0.0, 0.0, 0.0)
    r = px4_attitude_control(q, q, 0.8, GAINS, 0.4, RMAX)  # yaw-rate feedforward, level
    assert r == pytest.approx((0.0, 0.0, 0.8))
    qd = tuple(so3.rot_to_quat(so3.euler_to_rot(1.5, 0.0, 0.0)))
    assert px4_attitude_control(q, qd, math.nan, GAINS, 0.4, RMAX)[0] == pytest.approx(RMAX[0])


def test_attitude_law_converges_from_random_attitudes():
    rng = np.random.default_rng(3)
    dt = 0.004
    for _ in range(5):
        R = so3.expm_so3(rng.normal(size=3) * 0.9)
        Rd = so3.expm_so3(rng.normal(size=3) * 0.9)
        qd = tuple(so3.rot_to_quat(Rd))
        angles = []
        for _ in range(1000):
            w = px4_attitude_control(tuple(so3.rot_to_quat(R)), qd, math.nan, GAINS, 0.4, RMAX)
            R = so3.integrate_body(R, np.array(w), dt)  # perfect rate tracking
            angles.append(so3.rotation_angle(Rd.T @ R))
        assert angles[-1] < 1e-3
        assert all(b <= a + 1e-9 for a, b in zip(angles, angles[1:]))  # monotone decrease


# ---------------------------------------------------------------- position gains

def test_position_gains_equal_px4_cascade_poles(params):
    """Folded PID on a double integrator has the poles of PX4's position->velocity cascade."""
    kp, kd, ki = px4_position_gains(params)
    s = control.tf("s")
    for axis, (P, Pv, Iv) in enumerate(((params["MPC_XY_P"], params["MPC_XY_VEL_P_ACC"], params["MPC_XY_VEL_I_ACC"]),
                                        (params["MPC_Z_P"], params["MPC_Z_VEL_P_ACC"], params["MPC_Z_VEL_I_ACC"]))):
        vel_loop = control.feedback((Pv + Iv / s) * (1 / s), 1)           # v_sp -> v
        cascade = control.feedback(P * vel_loop * (1 / s), 1)             # p_sp -> p
        i = 0 if axis == 0 else 2
        pid = control.feedback((kp[i] + ki[i] / s + kd[i] * s) / s ** 2, 1)
        p1 = np.sort_complex(control.poles(control.minreal(cascade, verbose=False)))
        p2 = np.sort_complex(control.poles(control.minreal(pid, verbose=False)))
        assert np.allclose(p1, p2, atol=1e-9)


# ---------------------------------------------------------------- geodesy

def test_geo_reference_round_trip_and_scale():
    g = GeoReference()
    for x, y, z in ((0, 0, 0), (100.0, -250.0, -30.0), (5000.0, 8000.0, 12.0)):
        lat, lon, alt = g.to_global(x, y, z)
        assert g.to_local(lat, lon, alt) == pytest.approx((x, y, z), abs=1e-6)
    lat, _, alt = g.to_global(1000.0, 0.0, -10.0)
    assert (lat - g.lat) * math.pi / 180 * g.R_EARTH == pytest.approx(1000.0, rel=1e-6)
    assert alt == pytest.approx(g.alt + 10.0)


# ---------------------------------------------------------------- PX4's own flight modes, in-process

def _sim(antx, **params):
    P = ParamStore(default_param_defs(antx), params)
    sim = SimulatedPX4(antx, P, seed=1)
    sim.run(0.2)
    return sim, P


def _fly(sim, seconds):
    """Run and record (t, z, vz, nav) every control cycle."""
    out = []
    for _ in range(int(round(seconds / sim.dt_control))):
        sim.run(sim.t + sim.dt_control)
        st = sim.mr.state
        out.append((sim.t, float(st.p[2]), float(st.v[2]), sim.nav_state, sim.armed, st.p.copy()))
    return out


def test_takeoff_climbs_at_mpc_tko_speed_to_mis_takeoff_alt_then_holds(antx):
    sim, P = _sim(antx)
    assert sim.command(ARM, (1,)) == MavResult.ACCEPTED
    assert sim.command(TAKEOFF, NAN7) == MavResult.ACCEPTED
    rec = _fly(sim, 14.0)
    vz = [r[2] for r in rec if r[3] == NavState.AUTO_TAKEOFF]
    # PX4's trajectory (FlightTaskAuto, takeoff below MPC_LAND_ALT1): MPC_TKO_SPEED at
    # MPC_TKO_SPEED / MPC_TKO_RAMP_T = 0.5 m/s^2 and MPC_JERK_AUTO, stopping at 2.5 m, so the
    # climb peaks near 1 m/s (PX4 SITL: 0.93-1.00 m/s; was 1.5 m/s on the mock before)
    assert 0.85 <= -min(vz) <= 1.15
    hold = [r for r in rec if r[3] == NavState.AUTO_LOITER]
    # takeoff done -> Hold once above the target less NAV_MC_ALT_RAD (PX4 SITL: at 1.73-2.03 m,
    # 6.5-7.5 s after the command in a 1 Hz heartbeat); Hold goes on to the target
    assert hold and 4.5 <= hold[0][0] - rec[0][0] <= 7.0
    assert -hold[0][1] == pytest.approx(P["MIS_TAKEOFF_ALT"] - P["NAV_MC_ALT_RAD"], abs=0.05)
    assert rec[-1][1] == pytest.approx(-P["MIS_TAKEOFF_ALT"], abs=0.03)
    assert max(-r[1] for r in rec) < P["MIS_TAKEOFF_ALT"] + 0.1  # little overshoot
    assert sim.landed_state() == 2  # IN_AIR


def test_land_descends_at_mpc_land_speed_and_disarms_after_com_disarm_land(antx):
    sim, P = _sim(antx, MIS_TAKEOFF_ALT=4.0)
    sim.command(ARM, (1,))
    sim.command(TAKEOFF, NAN7)
    _fly(sim, 9.0)
    assert sim.command(LAND, NAN7) == MavResult.ACCEPTED
    rec = _fly(sim, 12.0)
    below_alt2 = [r[2] for r in rec if -3.0 < r[1] < -1.0]  # below MPC_LAND_ALT2 = 5 m
    assert np.mean(below_alt2) == pytest.approx(P["MPC_LAND_SPEED"], rel=0.05)
    touch = next(r[0] for r in rec if r[1] > -0.001)
    off = next(r[0] for r in rec if not r[4])
    # detector: ground contact 0.35 s + maybe landed 0.25 s + landed 0.3 s, then COM_DISARM_LAND;
    # the thrust first falls to the low threshold: below MPC_LAND_ALT3 (SIH's range finder) PX4
    # crawls at MPC_LAND_CRWL 0.3 m/s, so that takes 1.6 s more than at 0.7 m/s (1.4 -> 3.0 s)
    assert P["COM_DISARM_LAND"] + 0.9 <= off - touch <= P["COM_DISARM_LAND"] + 3.0
    assert sim.nav_state == NavState.AUTO_LOITER  # Land prevents arming: back to Hold


def test_reposition_flies_to_the_given_position_and_holds(antx):
    sim, P = _sim(antx)
    sim.command(ARM, (1,))
    sim.command(TAKEOFF, NAN7)
    _fly(sim, 6.0)
    lat, lon, alt = sim.geo.to_global(8.0, -6.0, -4.0)
    assert sim.command(192, (2.0, 1, 0, math.nan, lat, lon, alt)) == MavResult.ACCEPTED
    rec = _fly(sim, 12.0)
    assert np.allclose(rec[-1][5], (8.0, -6.0, -4.0), atol=0.1)  # PX4's slow integrator tail
    xy = np.array([r[5][:2] for r in rec])
    speeds = np.linalg.norm(np.diff(xy, axis=0), axis=1) / sim.dt_control
    assert max(speeds) == pytest.approx(2.0, rel=0.15)  # the requested ground speed (2 m/s)
    assert sim.command(192, (2.0, 0, 0, math.nan, lat, lon, alt)) == MavResult.UNSUPPORTED


def test_rate_gain_change_rebuilds_the_controller_keeping_the_integrator(antx):
    sim, P = _sim(antx)
    sim.rate.pid.reset(integral=(0.05, -0.02, 0.01))
    P.set("MC_ROLLRATE_P", 0.2)
    assert sim.rate.pid.Kp[0] == pytest.approx(0.2) and sim.rate.anti_windup == "antx"
    assert np.allclose(sim.rate.pid.integral, (0.05, -0.02, 0.01))
    P.set("SIM_RATE_INT", 0)
    assert sim.rate.anti_windup == "px4"
    P.set("SIM_SAT", 0.7)
    assert sim.mr.saturation == pytest.approx(0.7) and sim._alloc.T_upper == pytest.approx(0.7 * antx.T_max)


def _takeoff_low(antx, alt):
    sim, P = _sim(antx, MIS_TAKEOFF_ALT=alt)
    sim.command(ARM, (1,))
    sim.command(TAKEOFF, NAN7)
    _fly(sim, 4.0)
    return sim, P


def _land_and_watch(sim, seconds=15.0):
    """LAND now; per control cycle (t, touched down, ground contact, maybe, thrust sp, armed)."""
    assert sim.command(LAND, NAN7) == MavResult.ACCEPTED
    rec = []
    for _ in range(int(round(seconds / sim.dt_control))):
        sim.run(sim.t + sim.dt_control)
        rec.append((sim.t, sim.mr.landed, sim.land.ground_contact, sim.land.maybe_landed,
                    sim._thrust_sp, sim.armed, sim.mr.state.p.copy()))
        if not sim.armed:
            break
    return rec


@pytest.mark.parametrize("case", ["sideways_1mps", "yaw_spin"])
def test_land_with_residual_motion_at_touchdown_disarms(antx, case):
    """Touchdown off the land setpoint (moving 1 m/s sideways at LAND) or still yawing: PX4's
    position controller levels the vehicle at MPC_THR_MIN on ground contact, so the detector
    reaches landed and the commander disarms COM_DISARM_LAND later (it never did before)."""
    if case == "sideways_1mps":
        sim, P = _takeoff_low(antx, 1.0)
        lat, lon, alt = sim.geo.to_global(0.0, 20.0, -1.0)
        sim.command(192, (1.0, 1, 0, math.nan, lat, lon, alt))  # reposition at 1 m/s east
        _fly(sim, 4.0)  # at MPC_JERK_AUTO 4 m/s^3 the 1 m/s take 1 s, the controller follows
        assert math.hypot(*sim.mr.state.v[:2]) == pytest.approx(1.0, abs=0.05)
    else:
        sim, P = _takeoff_low(antx, 0.3)
        hover = antx.hover_thrust_norm
        sim.offboard_body_rate((0.0, 0.0, 6.0), hover)
        assert sim.set_mode(1, 6, 0) == MavResult.ACCEPTED
        for _ in range(125):  # 0.5 s of a 6 rad/s yaw-rate step in OFFBOARD
            sim.offboard_body_rate((0.0, 0.0, 6.0), hover)
            sim.run(sim.t + sim.dt_control)
        assert sim.mr.state.w[2] > 5.0
    rec = _land_and_watch(sim)
    touch = next(r[0] for r in rec if r[1])
    off = next((r[0] for r in rec if not r[5]), math.inf)
    delay = P["COM_DISARM_LAND"]
    # thrust has to fall to the low threshold (at the MPC_LAND_CRWL 0.3 m/s crawl), then
    # 0.35 + 0.25 + 0.3 s of hysteresis
    assert delay + 0.9 <= off - touch <= delay + 3.5
    gc_only = [r[4] for r in rec if r[2] and not r[3]]
    assert gc_only and all(x == pytest.approx(P["MPC_THR_MIN"]) for x in gc_only)
    assert sim.landed_state() == 1  # ON_GROUND
    p_touch = next(r[6] for r in rec if r[1])
    assert np.allclose(rec[-1][6], p_touch, atol=1e-9)  # rests where it touched down


@pytest.mark.parametrize("value", [-5000000, -8388607, -4194305, 2139095041, 2143289343])
def test_int32_params_are_stored_and_encoded_bytewise(antx, value):
    """Signalling-NaN bit patterns: a float round trip flips bit 22, the byte path does not."""
    P = ParamStore(default_param_defs(antx))
    raw = struct.pack("<i", value)
    assert P.set_bytes("MAV_TYPE", raw) and P["MAV_TYPE"] == value
    assert P.encoded_bytes("MAV_TYPE") == (raw, MAV_PARAM_TYPE_INT32)
    via_float = struct.unpack("<i", struct.pack("<f", struct.unpack("<f", raw)[0]))[0]
    assert via_float == value | (1 << 22)  # what the float path did (bit 22 set)
    # REAL32 parameters read the same bytes as a float, whatever param_type the client sent
    assert P.set_bytes("SIM_SAT", struct.pack("<f", 0.7)) and P["SIM_SAT"] == pytest.approx(0.7)
    with pytest.raises(ParamError):
        P.set_bytes("SIM_SAT", raw)  # a NaN pattern is not a valid REAL32 value


# ---------------------------------------------------------------- Return (navigator RtlDirect)

def test_return_altitude_is_px4s_compute_return_altitude():
    """RTL::computeReturnAltitude (rtl.cpp), cone 45 deg, NAV_ACC_RAD 2, RTL_MIN_DIST 10."""
    from mock_fcu.px4_autopilot import rtl_return_altitude as f
    assert f(3.0, 1.5, 30.0, 45, 2.0, 10.0) == 3.0  # within NAV_ACC_RAD: 2 d = 3 -> current 3
    assert f(0.5, 1.5, 30.0, 45, 2.0, 10.0) == 3.0  # 2 d, above the current altitude
    assert f(2.0, 6.0, 30.0, 45, 2.0, 10.0) == pytest.approx(6.0)  # the cone: d / tan 45
    assert f(2.0, 3.0, 30.0, 45, 2.0, 10.0) == pytest.approx(4.0)  # at least 2 NAV_ACC_RAD
    assert f(2.0, 11.0, 30.0, 45, 2.0, 10.0) == 30.0  # beyond RTL_MIN_DIST: RTL_RETURN_ALT
    assert f(40.0, 11.0, 30.0, 45, 2.0, 10.0) == 40.0  # above it: not lower (constrain's min wins)
    assert f(2.0, 1.0, 30.0, 0, 2.0, 10.0) == 30.0  # no cone: max(current, RTL_RETURN_ALT)


def test_return_near_home_lands_in_place_and_with_a_land_delay_loiters_first(antx):
    """Hovering at home (the offboard-loss case seen on PX4 SITL: Return, then LANDING ~1.2 s
    later): no climb. RTL_LAND_DELAY < 0: descend to RTL_DESCEND_ALT and stay ("RTL:
    completed, loitering")."""
    sim, P = _sim(antx, MIS_TAKEOFF_ALT=4.0)
    sim.command(ARM, (1,))
    sim.command(TAKEOFF, NAN7)
    _fly(sim, 8.0)
    assert sim.command(RTL, NAN7) == MavResult.ACCEPTED and sim.nav_state == NavState.AUTO_RTL
    rec = _fly(sim, 1.0)
    assert sim.landed_state() == 4  # LANDING at once: within NAV_ACC_RAD of home
    assert min(-r[1] for r in rec) < 4.0 and max(-r[1] for r in rec) < 4.05  # no climb
    rec = _fly(sim, 14.0)
    assert not sim.armed and sim.nav_state == NavState.AUTO_LOITER
    assert np.allclose(rec[-1][5][:2], (0.0, 0.0), atol=0.05)
    # with a land delay of -1: down to RTL_DESCEND_ALT (here 6 m, from 12 m) and stay there
    sim, P = _sim(antx, MIS_TAKEOFF_ALT=12.0, RTL_LAND_DELAY=-1.0, RTL_DESCEND_ALT=6.0)
    sim.command(ARM, (1,))
    sim.command(TAKEOFF, NAN7)
    _fly(sim, 14.0)
    lat, lon, alt = sim.geo.to_global(15.0, 0.0, -12.0)
    sim.command(192, (-1.0, 1, 0, math.nan, lat, lon, alt))
    _fly(sim, 8.0)
    sim.commander.pop_statustexts()
    sim.command(RTL, NAN7)
    rec = _fly(sim, 25.0)
    said = [t for _, t in sim.commander.pop_statustexts()]
    assert any(t.startswith("RTL: start return at") and t.endswith("(30 m above destination)") for t in said)
    assert max(-r[1] for r in rec) == pytest.approx(30.0, abs=0.3)  # 15 m out: RTL_RETURN_ALT
    rec = _fly(sim, 25.0)
    said += [t for _, t in sim.commander.pop_statustexts()]
    assert "RTL: completed, loitering" in said and "RTL: land at destination" not in said
    assert sim.armed and sim.nav_state == NavState.AUTO_RTL and sim.landed_state() == 2
    assert np.allclose(rec[-1][5], (0.0, 0.0, -6.0), atol=0.15)
