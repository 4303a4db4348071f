"""The same pymavlink scripts against the mock (normal tier) and genuine PX4 SITL SIH (px4 tier).

Each script talks to a vehicle as a companion computer does (listening on the port the
vehicle sends its onboard link to, as one must with PX4, which latches its partner) and
asserts what genuine PX4 SITL SIH (main 02e73e3b, airframe 10040_sihsim_quadx, no RC) was
seen to do; the mock must do the same. The px4 tier runs only when ``PX4_SITL_DIR`` names a
``build/px4_sitl_default`` (``bin/px4`` and ``etc/``): it starts PX4 instance 9 (onboard link
PX4 port 14589 -> 127.0.0.1:14549, MAV_SYS_ID 10) and stops it afterwards.

Seen on genuine PX4 (recorded for docs/px4_sitl.md):

- SERVO_OUTPUT_RAW: all 16 channels 900 us disarmed; armed, motors 1000 us at zero thrust
  and 1000 + 1000 u (1702-1797 at a 0.75 collective), the other 12 at 900.
- EXTENDED_SYS_STATE: vtol_state 0 (UNDEFINED) on a multicopter.
- AUTOPILOT_VERSION: capabilities 0xe8ff (PARAM_ENCODE_BYTEWISE, FTP, FLIGHT_TERMINATION, no
  SET_ACTUATOR_TARGET); flight_sw_version 0x000000ff for a build without a git tag.
- HEARTBEAT 1 Hz; a DO_SET_MODE is acknowledged at once (twice, a few ms apart), the
  heartbeat shows the mode up to 1 s later (0.98 s seen), the armed flag 0.49 s after the ACK.
- Offboard loss with PX4's defaults (COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT 0 Position) and no
  RC: Return (NAV_RCL_ACT 2) about 1.2 s after the last setpoint, landing, "Disarmed by
  landing" 2 s after landed (COM_DISARM_LAND).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from mock_fcu.testing import free_udp_port, running_mock

PX4_INSTANCE = 9
MAV = mavutil.mavlink
HOLD, OFFBOARD, LAND, RTL = 0x03040000, 0x00060000, 0x06040000, 0x05040000


def _px4_dir() -> Path | None:
    d = os.environ.get("PX4_SITL_DIR")
    if d and (Path(d) / "bin" / "px4").is_file() and (Path(d) / "etc").is_dir():
        return Path(d)
    return None


px4 = pytest.mark.skipif(_px4_dir() is None,
                         reason="px4 tier: PX4_SITL_DIR does not name a PX4 SITL build (bin/px4, etc/)")


class Vehicle:
    """A companion-computer pymavlink connection and the little state the scripts need."""

    def __init__(self, listen_port: int, sysid: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{listen_port}", source_system=245,
                                               source_component=190)
        # the vehicle streams at full rate and this script reads in Python: with 4 test workers on
        # 2 cores it can be descheduled for longer than the default 208 KiB of receive buffer holds,
        # and a COMMAND_ACK was lost with the telemetry (.ci/run, 2026-12-21)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sysid = sysid
        self.hb: list[tuple[float, object]] = []
        self.last: dict[str, object] = {}
        self.acks: list[tuple[float, object]] = []

    def pump(self, seconds: float, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.conn.recv_match(blocking=True, timeout=0.02)
            if m is None:
                continue
            t = m.get_type()
            if m.get_srcSystem() != self.sysid:
                continue
            self.last[t] = m
            if t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.hb.append((time.monotonic(), m))
            elif t == "COMMAND_ACK":
                self.acks.append((time.monotonic(), m))
            if until is not None and until(m):
                return m
        return None

    def wait_heartbeat(self, timeout: float = 30.0):
        m = self.pump(timeout, lambda m: m.get_type() == "HEARTBEAT")
        assert m is not None, "no heartbeat"
        return m

    def command(self, cmd: int, *p: float, stream_thrust: float | None = None) -> int | None:
        p = list(p) + [0.0] * (7 - len(p))
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        m = self.pump(3.0, lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        return None if m is None else m.result

    def setpoint(self, thrust: float):
        self.conn.mav.set_attitude_target_send(0, self.sysid, 1, 128, [1, 0, 0, 0], 0, 0, 0, thrust)

    def stream(self, thrust: float, seconds: float, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.setpoint(thrust)
            m = self.pump(0.02, until)
            if m is not None:
                return m
        return None

    @property
    def mode(self):
        return self.hb[-1][1].custom_mode if self.hb else None

    @property
    def armed(self):
        return bool(self.hb[-1][1].base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED) if self.hb else None

    def close(self):
        self.conn.close()


def _start_px4(tmp: Path, *params: str):
    d = _px4_dir()
    work = tmp / f"px4-{PX4_INSTANCE}"
    env = {**os.environ, "PX4_SIMULATOR": "sihsim", "PX4_SIM_MODEL": "sihsim_quadx",
           "PX4_PARAM_SDLOG_MODE": "-1"}
    for p in params:
        k, v = p.split("=", 1)
        env[f"PX4_PARAM_{k}"] = v
    log = open(tmp / "px4.log", "wb")
    proc = subprocess.Popen([str(d / "bin" / "px4"), "-d", "-i", str(PX4_INSTANCE), "-w", str(work),
                             str((d / "etc").resolve())], cwd=tmp, stdout=log, stderr=subprocess.STDOUT,
                            env=env, start_new_session=True)
    return proc, log


def _stop_px4(proc, log):
    for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(wait)
        except subprocess.TimeoutExpired:
            pass
    log.close()


@pytest.fixture(params=["mock", pytest.param("px4", marks=[pytest.mark.px4, px4])])
def vehicle(request, tmp_path):
    """A Vehicle against the mock (real time) or PX4 SITL SIH (instance 9)."""
    if request.param == "mock":
        port = free_udp_port()
        with running_mock(api_port=port):
            v = Vehicle(port, 1)
            v.kind = "mock"
            try:
                yield v
            finally:
                v.close()
    else:
        tmp = Path(tempfile.mkdtemp(prefix="px4t-", dir=tmp_path))
        proc, log = _start_px4(tmp)
        v = Vehicle(14540 + PX4_INSTANCE, PX4_INSTANCE + 1)
        v.kind = "px4"
        try:
            v.wait_heartbeat(30.0)
            # armable about 5 s after launch: wait for the prearm bit (SYS_STATUS)
            v.pump(30.0, lambda m: m.get_type() == "SYS_STATUS"
                   and m.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK)
            yield v
        finally:
            v.close()
            _stop_px4(proc, log)


def test_outputs_vtol_state_and_capabilities_as_px4(vehicle):
    """SERVO_OUTPUT_RAW (16 channels, 900 disarmed / 1000 + 1000 u armed), vtol_state
    UNDEFINED, AUTOPILOT_VERSION capabilities. Before: the mock sent 1000 disarmed on 4
    channels and 0 on the rest, vtol_state MC, no PARAM_ENCODE_BYTEWISE."""
    v = vehicle
    v.wait_heartbeat()
    v.pump(2.5)
    so = v.last["SERVO_OUTPUT_RAW"]
    raw = [getattr(so, f"servo{i}_raw") for i in range(1, 17)]
    assert raw == [900] * 16, raw
    es = v.last["EXTENDED_SYS_STATE"]
    assert (es.vtol_state, es.landed_state) == (MAV.MAV_VTOL_STATE_UNDEFINED, MAV.MAV_LANDED_STATE_ON_GROUND)
    assert v.command(512, 148) == MAV.MAV_RESULT_ACCEPTED
    v.pump(0.5)
    caps = v.last["AUTOPILOT_VERSION"].capabilities
    for bit in (MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, 16,  # PARAM_ENCODE_BYTEWISE
                MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                MAV.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                MAV.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION, MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
        assert caps & bit, (hex(caps), bit)
    # heartbeat at 1 Hz
    n0 = len(v.hb)
    v.pump(4.0)
    assert 3 <= len(v.hb) - n0 <= 5
    # armed in OFFBOARD: motors at 1000 at zero thrust, 1000 + 1000 u under thrust, others 900
    v.stream(0.0, 1.0)
    assert v.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    v.stream(0.0, 0.3)
    assert v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    v.stream(0.0, 1.2)
    so = v.last["SERVO_OUTPUT_RAW"]
    raw = [getattr(so, f"servo{i}_raw") for i in range(1, 17)]
    assert v.armed and raw == [1000] * 4 + [900] * 12, raw
    v.stream(0.7, 0.6)
    so = v.last["SERVO_OUTPUT_RAW"]
    raw = [getattr(so, f"servo{i}_raw") for i in range(1, 17)]
    print(v.kind, "servo at 0.7 collective", raw[:4])
    assert all(1550 <= x <= 1850 for x in raw[:4]) and raw[4:] == [900] * 12, raw
    v.stream(0.0, 0.2)
    v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)


def test_offboard_loss_with_default_params_returns_or_lands_and_disarms(vehicle):
    """PX4's defaults (COM_OBL_RC_ACT 0 Position) without RC: NAV_RCL_ACT's Return, on PX4 and
    on the mock (which flies Return as PX4's RtlDirect since 0f55522; before, as Land), about
    1-1.5 s after the last setpoint; then landed and disarmed. Before eb9b1f2: the mock switched
    to Position and hovered for ever."""
    v = vehicle
    v.wait_heartbeat()
    v.stream(0.0, 1.0)
    assert v.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    assert v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    air = v.stream(0.72, 8.0, lambda m: m.get_type() == "EXTENDED_SYS_STATE"
                   and m.landed_state == MAV.MAV_LANDED_STATE_IN_AIR)
    assert air is not None, "no take-off"
    v.stream(0.72, 0.8)
    v.stream(0.5, 0.5)
    t_last = time.monotonic()
    # no more setpoints: the failsafe's mode shows in the next heartbeats
    m = v.pump(4.0, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
               and m.custom_mode != OFFBOARD)
    assert m is not None, "still OFFBOARD 4 s after the last setpoint"
    dt = v.hb[-1][0] - t_last
    expect = RTL
    print(v.kind, f"offboard loss -> {m.custom_mode:#x} in the heartbeat {dt:.2f} s after the last setpoint")
    assert m.custom_mode == expect and v.armed
    assert 0.9 <= dt <= 2.6  # COM_OF_LOSS_T 1 s + up to one 1 Hz heartbeat + a loaded machine
    m = v.pump(90.0, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
               and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
    assert m is not None, "not disarmed after landing"
    print(v.kind, f"disarmed {v.hb[-1][0] - t_last:.1f} s after the last setpoint, mode {m.custom_mode:#x}")
    # disarmed, the failsafe is over: the mode is the user's intention again (PX4: OFFBOARD)
    m = v.pump(2.5, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1)
    assert m.custom_mode == OFFBOARD and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, hex(m.custom_mode)


def test_sys_status_rc_enabled_unhealthy_and_prearm_bit(vehicle):
    """SYS_STATUS as PX4 SITL without RC: the RC receiver (0x10000) enabled, not present,
    unhealthy; every other enabled component healthy; MAV_SYS_STATUS_PREARM_CHECK set while
    PX4 would arm (and it arms). Before: the mock reported the RC receiver healthy and
    attitude / AHRS / logging present (PX4 reports them only in health)."""
    v = vehicle
    v.wait_heartbeat()
    m = v.pump(3.0, lambda m: m.get_type() == "SYS_STATUS")
    assert m is not None
    present, enabled, health = (m.onboard_control_sensors_present, m.onboard_control_sensors_enabled,
                                m.onboard_control_sensors_health)
    print(v.kind, f"SYS_STATUS present {present:#x} enabled {enabled:#x} health {health:#x}")
    rc = MAV.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    assert enabled & rc and not present & rc and not health & rc
    assert enabled & ~health & ~MAV.MAV_SYS_STATUS_PREARM_CHECK == rc
    assert present == 0x200402f and enabled == 0x201402f
    assert health & MAV.MAV_SYS_STATUS_PREARM_CHECK
    v.stream(0.0, 1.0)
    assert v.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    assert v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    v.stream(0.0, 0.3)
    v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)


def test_actuator_output_status_pwm_as_px4(vehicle):
    """ACTUATOR_OUTPUT_STATUS as genuine PX4 SITL sends it once asked for (SET_MESSAGE_INTERVAL):
    active 16, PWM microseconds (900 disarmed; armed 1000 at zero thrust on the 4 motors,
    900 on the rest). Before: the mock sent active 4 and thrust fractions."""
    v = vehicle
    v.wait_heartbeat()
    assert v.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 375,  # ACTUATOR_OUTPUT_STATUS
                     20000) == MAV.MAV_RESULT_ACCEPTED
    v.pump(1.0)
    a = v.last["ACTUATOR_OUTPUT_STATUS"]
    assert a.active == 16 and list(a.actuator[:16]) == [900.0] * 16, (a.active, a.actuator[:16])
    v.stream(0.0, 1.0)
    assert v.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    assert v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    v.stream(0.0, 1.0)
    a = v.last["ACTUATOR_OUTPUT_STATUS"]
    assert a.active == 16 and list(a.actuator[:16]) == [1000.0] * 4 + [900.0] * 12, a.actuator[:16]
    v.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)


# ------------------------------------------------------------------ the same rigid body
from _px4 import px4_dir, px4_instance, px4_tier  # noqa: E402,F401 (fixtures)


@px4_tier
def test_mock_set_to_sihs_rigid_body_flies_px4s_trajectory_within_tolerance(px4_dir, px4_instance, tmp_path):
    """Issue 13: the mock set to SIH's rigid body (airframe sih_quadx, PX4's integrator, no
    noise, lockstep) and PX4 SITL (the same physical rate loop: gains in PX4's torque unit, its
    gyro and yaw-torque low-passes off) fly yaw30; time-aligned on the experiment's t = 0 the
    two reported trajectories agree within the stated tolerance (offboard.sitl.side_by_side
    TOLERANCE: 0.6 m position, 12 deg attitude, 150 deg/s rate, max over the experiment),
    dominated by EKF2's estimate on SIH's simulated sensors."""
    import json
    import sys

    from offboard.sitl import side_by_side as sbs

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "doc.md"
    out.write_text("# doc\n\nprose\n")
    runs = tmp_path / "runs"
    p = subprocess.run([sys.executable, "-m", "offboard.sitl.side_by_side", "--px4-sitl", str(px4_dir),
                        "--no-tables", "--rigid-px4-runs", "1", "--px4-instance-base", str(px4_instance),
                        "--out", str(out), "--runs-dir", str(runs)], cwd=repo, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads((runs / "rigid_body.json").read_text())
    cmp = res["pairs"][0]
    assert cmp is not None, p.stderr[-2000:]
    assert cmp["t_end"] > 9.0 and cmp["samples"] > 900  # the whole 10 s experiment compared
    assert sbs.within_tolerance(cmp) == [], json.dumps(cmp["channels"], indent=1)
    figs = res["figures"]
    assert figs["mock hierarchical"]["status"] == "completed" == figs["PX4 SITL #1 hierarchical"]["status"]
    # docs/px4_sitl.md item 28: with PX4's 2 Hz yaw torque low-pass off (MC_YAW_TQ_CUTOFF 0) the
    # hierarchical yaw overshoot is the mock's (0.2-6.2 % measured, mock 0.0 %); with it 16.8-21.4 %
    assert res["px4_params"]["MC_YAW_TQ_CUTOFF"] == 0
    assert figs["PX4 SITL #1 hierarchical"]["yaw_overshoot_pct"] < 10.0
    text = out.read_text()
    assert text.startswith("# doc\n\nprose\n") and sbs.RIGID_BEGIN in text and "mock vs PX4 #1" in text
