"""Manual input on the mock as PX4 does it: MANUAL_CONTROL (QGroundControl's virtual joystick)
and RC_CHANNELS_OVERRIDE move the vehicle in Manual / Stabilized / Acro / Altitude / Position
(mock_fcu/manual_input.py, the commander's manual-control checks and failsafe).

The numbers asserted are PX4's (parameters and source, and what genuine PX4 SITL did with the
same client script: tests/test_px4_manual.py, docs/px4_sitl.md). The physics tests step the
mock's SimulatedPX4 in process (deterministic); the last two fly the real mock over UDP with
pymavlink (tests/_manual_script.py, real time, wide margins).
"""

from __future__ import annotations

import asyncio
import math

import pytest
from _manual_mavsdk import mavsdk_manual_flight
from _manual_script import manual_flight, rc_override_flight

from mock_fcu import manual_input as mi
from mock_fcu.params import ParamStore, default_param_defs
from mock_fcu.px4_autopilot import SimulatedPX4
from mock_fcu.testing import free_udp_port, running_mock
from mock_fcu.vehicle_fsm import MavResult, NavState
from offboard.control import so3
from offboard.vehicles.airframe import load_airframe

ARM = 400
POSCTL, ALTCTL, STAB, ACRO, MANUAL = (1, 3, 0), (1, 2, 0), (1, 7, 0), (1, 5, 0), (1, 1, 0)


# ---------------------------------------------------------------- pure input mapping
def test_manual_control_fields_as_px4_maps_them():
    s = mi.sticks_from_manual_control(1000, -500, 750, 250, 1.0)
    assert (s.pitch, s.roll, s.throttle, s.yaw, s.t) == (1.0, -0.5, 0.5, 0.25, 1.0)
    assert mi.sticks_from_manual_control(0, 0, 0, 0, 0.0).throttle == -1.0  # QGC's 0..1000 throttle
    assert mi.sticks_from_manual_control(0, 0, 500, 0, 0.0).throttle == 0.0
    # out of range: PX4 leaves the field 0 (never clamps to full stick); z below 0 is not "down"
    s = mi.sticks_from_manual_control(32767, -32768, -1, 1001, 0.0)
    assert (s.pitch, s.roll, s.throttle, s.yaw) == (0.0, 0.0, 0.0, 0.0)
    s = mi.sticks_from_manual_control(float("nan"), None, 2000, -1001, 0.0)
    assert (s.pitch, s.roll, s.throttle, s.yaw) == (0.0, 0.0, 0.0, 0.0)


@pytest.fixture
def params():
    af = load_airframe(None)
    return ParamStore(default_param_defs(af, sysid=1), {})


def _map_rc(params, mode=0):
    for n, v in (("COM_RC_IN_MODE", mode), ("RC_CHAN_CNT", 8), ("RC_MAP_ROLL", 1), ("RC_MAP_PITCH", 2),
                 ("RC_MAP_THROTTLE", 3), ("RC_MAP_YAW", 4)):
        params.set(n, v)


def test_rc_override_channels_through_rc_map_and_calibration(params):
    vals = [2000, 1250, 1000, 1500] + [65535] * 14
    assert mi.rc_channel_count(vals) == 4
    assert mi.sticks_from_rc_channels(vals, params, 0.0) is None  # RC_CHAN_CNT 0: not calibrated
    _map_rc(params)
    s = mi.sticks_from_rc_channels(vals, params, 0.0)
    assert (s.roll, s.pitch, s.throttle, s.yaw, s.source) == (1.0, -0.5, -1.0, 0.0, mi.SOURCE_RC)
    params.set("RC2_REV", -1.0)
    params.set("RC3_TRIM", 1000.0)  # trim at the minimum: PX4 centres the throttle trim
    s = mi.sticks_from_rc_channels([2000, 1250, 1250, 1500, 900, 2100], params, 0.0)
    assert (s.pitch, s.throttle) == (0.5, -0.5)
    assert mi.sticks_from_rc_channels([1500, 1500, 1500], params, 0.0) is None  # < 4 channels
    assert mi.rc_channel_count([1500] * 8 + [0] * 10) == 8  # channels 9-18 at 0 are ignored


def test_selector_com_rc_in_mode_and_timeout(params):
    sel = mi.ManualControlSelector(params)
    joy = mi.sticks_from_manual_control(0, 0, 500, 0, 1.0)
    rc = mi.Sticks(0.0, 0.0, 0.0, 0.0, 1.0, mi.SOURCE_RC)
    assert sel.update(1.0, rc) is None  # PX4 SITL's COM_RC_IN_MODE 1: the RC override is ignored
    assert sel.update(1.0, joy) is joy
    assert sel.valid(1.49) and not sel.valid(1.5)  # COM_RC_LOSS_T 0.5 s
    params.set("COM_RC_IN_MODE", 0)
    sel = mi.ManualControlSelector(params)
    assert sel.update(1.0, joy) is None and sel.update(1.0, rc) is rc
    params.set("COM_RC_IN_MODE", 4)
    assert mi.ManualControlSelector(params).update(1.0, rc) is None


def test_curves_as_px4_mathlib():
    assert mi.deadzone(0.1, 0.1) == 0.0 and mi.deadzone(1.0, 0.1) == 1.0
    assert mi.deadzone(0.55, 0.1) == pytest.approx(0.5)
    assert mi.expo(0.5, 0.6) == pytest.approx(0.4 * 0.5 + 0.6 * 0.125)
    assert mi.superexpo(1.0, 0.3, 0.5) == pytest.approx(1.0)


# ---------------------------------------------------------------- flying the SimulatedPX4
class Pilot:
    """SimulatedPX4 with a virtual joystick at 20 Hz (as QGroundControl's, 10-25 Hz)."""

    def __init__(self, **param):
        af = load_airframe(None)
        self.P = ParamStore(default_param_defs(af, sysid=1), {})
        for k, v in param.items():
            self.P.set(k, v)
        self.sim = SimulatedPX4(af, self.P, seed=1)
        self.sticks: tuple | None = (0, 0, 500, 0)
        self.trace: list[tuple] = []
        self._next = 0.0

    def fly(self, seconds: float, sticks="keep", rc=None):
        if sticks != "keep":
            self.sticks = sticks
        sim = self.sim
        t_end = sim.t + seconds
        while sim.t < t_end - 1e-9:
            if sim.t >= self._next - 1e-9:
                self._next += 0.05
                if self.sticks is not None:
                    sim.manual_control(*self.sticks)
                if rc is not None:
                    sim.rc_override(rc)
                st = sim.mr.state
                self.trace.append((sim.t, *st.p, *st.v, *so3.rot_to_euler(st.R), *sim.mr.body_rate))
            sim.step()
        return sim.mr.state

    def texts(self):
        return [t for _, t in self.sim.commander.pop_statustexts()]

    def arm_in(self, mode):
        assert self.sim.set_mode(*mode) == MavResult.ACCEPTED
        return self.sim.command(ARM, (1, 0, 0, 0, 0, 0, 0))

    def airborne(self, alt=12.0):
        """Armed in Position and climbed by the stick to ``alt`` m, then centred."""
        self.fly(0.3)
        assert self.arm_in(POSCTL) == MavResult.ACCEPTED
        self.fly(1.0)
        self.sticks = (0, 0, 1000, 0)
        while -self.sim.mr.state.p[2] < alt - 1.0:
            self.fly(0.1)
            assert self.sim.t < 60.0
        self.fly(4.0, (0, 0, 500, 0))


def test_arming_needs_manual_control_and_the_throttle_where_px4_wants_it():
    p = Pilot()
    p.sticks = None
    p.fly(0.3)
    assert p.sim.set_mode(*POSCTL) == MavResult.ACCEPTED  # disarmed: accepted, as PX4 SITL
    assert p.sim.command(ARM, (1,)) == MavResult.TEMPORARILY_REJECTED
    assert "Arming denied: Resolve system health failures first" in p.texts()
    p.fly(0.3, (0, 0, 800, 0))  # throttle stick at 0.6 (above 0.2)
    assert p.sim.command(ARM, (1,)) == MavResult.TEMPORARILY_REJECTED
    assert "Arming denied: throttle above center" in p.texts()
    p.fly(0.3, (0, 0, 500, 0))
    assert p.sim.set_mode(*STAB) == MavResult.ACCEPTED
    assert p.sim.command(ARM, (1,)) == MavResult.TEMPORARILY_REJECTED  # Stabilized: throttle not low
    assert "Arming denied: high throttle" in p.texts()
    p.fly(0.3, (0, 0, 0, 0))
    assert p.sim.command(ARM, (1,)) == MavResult.ACCEPTED
    assert p.sim.armed and p.sim.nav_state == NavState.STAB


def test_position_takeoff_climb_speed_brake_and_hold():
    p = Pilot()
    p.fly(0.3)
    assert p.arm_in(POSCTL) == MavResult.ACCEPTED
    st = p.fly(3.0)
    assert st.p[2] == pytest.approx(0.0, abs=0.01)  # throttle centred: stays on the ground
    n = len(p.trace)
    p.fly(5.0, (0, 0, 1000, 0))
    vz = [tr[6] for tr in p.trace[n:]]
    # below MPC_LAND_ALT2 (5 m) the climb is limited to MPC_TKO_SPEED 1.5 (_respectGroundSlowdown);
    # PX4 SITL: 1.42 m/s
    assert 1.2 < -min(vz) <= 1.5 + 0.05
    while -p.sim.mr.state.p[2] < 11.0:
        p.fly(0.1)
    p.fly(4.0, (0, 0, 500, 0))
    z0 = p.sim.mr.state.p[2]
    p.fly(3.0)
    assert abs(p.sim.mr.state.p[2] - z0) < 0.15  # centred stick: altitude held
    n = len(p.trace)
    st = p.fly(8.0, (1000, 0, 500, 0))  # full forward stick
    vx = [tr[4] for tr in p.trace[n:]]
    # MPC_VEL_MANUAL 10 with the drag law: the setpoint 9.9 m/s after 8 s; PX4 SITL flew 9.34-9.35,
    # the mock's vehicle lags 1.0 m/s behind (its drag), 8.8
    assert 8.3 < max(vx) < 10.0 and max(vx) <= float(p.P["MPC_VEL_MANUAL"])
    pitch = [math.degrees(tr[8]) for tr in p.trace[n:]]
    assert -45.5 < min(pitch) < -20.0  # within MPC_TILTMAX_AIR
    x0 = st.p[0]
    n = len(p.trace)
    p.fly(10.0, (0, 0, 500, 0))
    stop = next(tr for tr in p.trace[n:] if abs(tr[4]) < 0.2)
    # PX4 SITL: 14.4-15.7 m, 4.4-4.5 s to below 0.2 m/s; the mock 14.4-14.5 m, 4.6 s
    assert 12.5 < stop[1] - x0 < 17.0 and 3.5 < stop[0] - p.trace[n][0] < 5.5
    assert abs(p.sim.mr.state.v[0]) < 0.1 and abs(p.sim.mr.state.p[2] - z0) < 0.6


def test_altitude_climb_rate_is_mpc_z_vel_max_up_above_mpc_land_alt1():
    p = Pilot()
    p.airborne(12.0)
    assert p.sim.set_mode(*ALTCTL) == MavResult.ACCEPTED
    n = len(p.trace)
    p.fly(3.0, (0, 0, 1000, 0))
    assert -min(tr[6] for tr in p.trace[n:]) == pytest.approx(float(p.P["MPC_Z_VEL_MAX_UP"]), abs=0.1)
    n = len(p.trace)
    p.fly(3.0, (0, 0, 0, 0))
    assert max(tr[6] for tr in p.trace[n:]) == pytest.approx(float(p.P["MPC_Z_VEL_MAX_DN"]), abs=0.1)
    p.fly(3.0, (0, 0, 500, 0))
    z0 = p.sim.mr.state.p[2]
    p.fly(3.0)
    assert abs(p.sim.mr.state.p[2] - z0) < 0.15


@pytest.mark.parametrize("tilt_max", [35.0, 20.0])
def test_stabilized_full_stick_tilts_mpc_man_tilt_max(tilt_max):
    p = Pilot(MPC_MAN_TILT_MAX=tilt_max)
    p.airborne(20.0)
    assert p.sim.set_mode(*STAB) == MavResult.ACCEPTED
    n = len(p.trace)
    p.fly(1.5, (0, 1000, 650, 0))
    roll = [math.degrees(tr[7]) for tr in p.trace[n:]]
    assert max(roll) == pytest.approx(tilt_max, abs=1.5)  # PX4 SITL (35): 34.96-35.13 deg
    assert roll[-1] == pytest.approx(tilt_max, abs=1.0)
    n = len(p.trace)
    p.fly(1.5, (-1000, 0, 650, 0))  # pitch stick back: nose up
    pitch = [math.degrees(tr[8]) for tr in p.trace[n:]]
    assert max(pitch) == pytest.approx(tilt_max, abs=1.5)


def test_acro_stick_is_a_rate_mc_acro_r_max():
    p = Pilot()
    p.airborne(30.0)
    p.fly(0.3, (0, 0, 0, 0))
    assert p.sim.set_mode(*ACRO) == MavResult.ACCEPTED
    n = len(p.trace)
    p.fly(0.6, (0, 500, 600, 0))  # half roll stick: 50 deg/s with MC_ACRO_EXPO 0
    rate = [math.degrees(tr[10]) for tr in p.trace[n:]]
    assert sum(rate[-5:]) / 5 == pytest.approx(0.5 * float(p.P["MC_ACRO_R_MAX"]), abs=5.0)


def test_manual_control_loss_holds_then_returns_and_needs_a_mode_change():
    p = Pilot()
    p.airborne(12.0)
    p.texts()
    t0 = p.sim.t
    p.fly(0.4, None)
    assert p.sim.nav_state == NavState.POSCTL
    p.fly(0.3)  # COM_RC_LOSS_T 0.5 s after the last sample: Hold first (COM_FAIL_ACT_T)
    assert p.sim.nav_state == NavState.AUTO_LOITER
    assert p.texts() == ["Failsafe activated: entering Hold for 5 seconds"]
    p.fly(0.5, (0, 0, 500, 0))  # the joystick is back: the failsafe stays (OnModeChangeOrDisarm)
    assert p.sim.nav_state == NavState.AUTO_LOITER
    p.fly(t0 + 0.5 + 5.0 - p.sim.t)
    assert p.sim.nav_state == NavState.AUTO_RTL  # NAV_RCL_ACT 2: Return, after 5 s of Hold
    assert p.texts()[0] == "Failsafe activated"
    assert p.sim.set_mode(*POSCTL) == MavResult.ACCEPTED  # the user takes over
    p.fly(0.5)
    assert p.sim.nav_state == NavState.POSCTL and not p.sim.commander.failsafe


def test_no_joystick_at_arming_no_rc_loss_failsafe():
    """Armed in Hold without manual control (offboard use): PX4 then ignores its absence."""
    p = Pilot()
    p.sticks = None
    p.fly(0.3)
    assert p.sim.command(22, (math.nan,) * 7) == MavResult.ACCEPTED  # takeoff to MIS_TAKEOFF_ALT
    assert p.sim.command(ARM, (1,)) == MavResult.ACCEPTED
    p.fly(12.0)
    assert p.sim.armed and p.sim.mr.state.p[2] < -2.0
    assert p.sim.nav_state == NavState.AUTO_LOITER and not p.sim.commander.failsafe
    assert p.sim.set_mode(*POSCTL) == MavResult.TEMPORARILY_REJECTED  # Position needs sticks
    p.fly(0.5, (0, 0, 500, 0))
    assert p.sim.set_mode(*POSCTL) == MavResult.ACCEPTED


def test_rc_override_flies_position_with_com_rc_in_mode_0():
    p = Pilot()
    p.sticks = None
    rc = [1500, 1500, 1500, 1500, 1500, 1500, 1500, 1500]
    p.fly(0.5, rc=rc)
    assert p.arm_in(POSCTL) == MavResult.TEMPORARILY_REJECTED  # COM_RC_IN_MODE 1: RC ignored
    _map_rc(p.P)
    p.fly(0.5, rc=rc)
    assert p.sim.command(ARM, (1,)) == MavResult.ACCEPTED
    p.fly(1.0, rc=rc)
    rc[2] = 2000
    n = len(p.trace)
    p.fly(5.0, rc=rc)
    assert 1.2 < -min(tr[6] for tr in p.trace[n:]) <= 1.55  # PX4 SITL: 1.30 m/s (MPC_TKO_SPEED)
    assert p.sim.rc_input[2] == 8 and p.sim.rc_input[1][2] == 2000


def test_hostile_manual_input_never_moves_the_vehicle_unsafely():
    p = Pilot()
    p.airborne(12.0)
    z0, x0 = p.sim.mr.state.p[2], p.sim.mr.state.p[0]
    p.fly(3.0, (32767, -32768, -32768, 32767))  # every field out of range: centred, as PX4
    assert p.sim.nav_state == NavState.POSCTL
    assert abs(p.sim.mr.state.p[2] - z0) < 0.15 and abs(p.sim.mr.state.p[0] - x0) < 0.15
    p.fly(2.0, (0, 0, 500, 0), rc=[0xFFFF] * 18)  # an empty override: no input_rc channels
    assert p.sim.rc_input[2] == 0 and p.sim.nonfinite_guards == 0


# ---------------------------------------------------------------- over UDP (real time)
def test_joystick_flight_over_udp_with_pymavlink():
    with running_mock() as mock:
        r = manual_flight(mock.api_port, 1)
    assert not r["rc_present_before"] and r["rc_present_with"] and r["rc_health_with"]
    assert r["rc_channels_with_joystick"] == 0  # PX4 streams RC_CHANNELS only from an input_rc
    assert r["posctl_disarmed_no_stick"] == 0 and r["arm_no_stick"] == 1
    assert "".join(r["arm_no_stick_texts"]).startswith("Arming denied: Resolve system health failures")
    assert (r["posctl"], r["arm"], r["altctl"], r["stab"], r["posctl2"]) == (0, 0, 0, 0, 0)
    assert 1.1 < r["climb_rate"] < 1.6  # PX4 SITL 1.42
    assert 7.8 < r["max_speed"] < 10.0  # PX4 SITL 9.34-9.35
    assert 11.0 < r["stop_distance"] < 18.0  # PX4 SITL 14.4-15.7 m
    assert 1.8 < r["alt_climb_rate"] < 2.6  # PX4 SITL 2.07-2.15 (between MPC_LAND_ALT2 and ALT1)
    assert 33.0 < r["stab_max_roll_deg"] < 37.5  # PX4 SITL 34.96-35.13
    assert r["loss_mode"] == (4, 3) or list(r["loss_mode"]) == [4, 3]  # Hold first
    assert r["loss_texts"][:2] == ["Failsafe activated: entering Hold for 5 seconds", "Failsafe activated"]
    assert [m[1] for m in r["loss_modes"]][-1] in ((4, 5), [4, 5])  # then Return
    assert r["disarmed_at_end"]


def test_rc_override_over_udp_streams_rc_channels():
    with running_mock() as mock:
        r = rc_override_flight(mock.api_port, 1)
    assert r["rc_channels_per_s_mode1"] > 12  # one RC_CHANNELS per override (PX4 SITL 16-19.5/s)
    assert not r["rc_present_mode1"] and r["arm_mode1"] == 1  # COM_RC_IN_MODE 1: not a manual control
    assert r["rc_present_mode0"] and r["rc_health_mode0"] and r["arm_mode0"] == 0
    assert 1.1 < r["rc_climb_rate"] < 1.6  # PX4 SITL 1.30
    assert r["disarmed_at_end"]


def test_mavsdk_manual_control_plugin_flies_position():
    """MAVSDK v4's ManualControl plugin in its example's order (tests/_manual_mavsdk.py)."""
    port = free_udp_port()
    with running_mock(api_port=port):
        r = asyncio.run(mavsdk_manual_flight(port))
    assert r["rc_before"] == (False, False) or list(r["rc_before"]) == [False, False]  # no RC: none
    assert tuple(r["rc_with"]) == (True, True)  # the joystick is an RC to MAVSDK, as with PX4 SITL
    assert r["mode"] == "POSCTL"
    assert 7.0 < r["max_north_speed_6s"] < 9.5  # PX4 SITL 8.98 m/s
    assert abs(r["north_speed_after_release"]) < 0.8 and r["disarmed_at_end"]


def test_offboard_loss_position_action_with_a_joystick_flies_position():
    """COM_OBL_RC_ACT 0 (Position) with manual control present: Position, not NAV_RCL_ACT."""
    p = Pilot()
    p.airborne(10.0)
    c = p.sim.commander
    c.offboard_setpoint(p.sim.t)
    assert p.sim.set_mode(1, 6, 0) == MavResult.ACCEPTED
    p.fly(float(p.P["COM_OF_LOSS_T"]) + 0.3)  # no more setpoints
    assert p.sim.nav_state == NavState.POSCTL and c.failsafe


def test_manual_input_for_another_system_is_dropped_over_udp():
    """handle_message_manual_control / _rc_channels_override: target 0 or ours, else dropped."""
    from _manual_script import RC_BIT, JoystickClient

    with running_mock() as mock:
        c = JoystickClient(mock.api_port, 1)
        try:
            c.start()
            c.stick_target = 7  # the joystick addresses system 7
            c.sticks = (0, 0, 500, 0)
            for _ in range(30):
                c.conn.mav.rc_channels_override_send(7, 1, *([1500] * 8))
                c.pump(0.05)
            c.pump(0.5)
            assert not c.sys_status.onboard_control_sensors_present & RC_BIT
            assert c.rc_channels == 0
            c.stick_target = 0
            for _ in range(30):
                c.conn.mav.rc_channels_override_send(0, 0, *([1500] * 8))  # broadcast
                c.pump(0.05)
            c.pump(0.5)
            assert c.sys_status.onboard_control_sensors_present & RC_BIT and c.rc_channels > 10
        finally:
            c.close()
