"""The streams and replies third-party clients wait for (issue 14, point 7), against the mock;
the same script against genuine PX4 SITL is in tests/test_px4_third_party.py (px4 tier).

Seen on genuine PX4 SITL SIH (main 02e73e3b, ANT-X mapping, no RC; instance 3, 2026-12-20)
on the onboard link, 10 s of vehicle time on the ground, disarmed, in Hold, rates in Hz:
ATTITUDE 100.1, ATTITUDE_QUATERNION 50.0, HIGHRES_IMU 50.1, LOCAL_POSITION_NED 30.0,
ODOMETRY 30.0, ALTITUDE 10.0, ATTITUDE_TARGET 10.0, DISTANCE_SENSOR 10.0,
POSITION_TARGET_LOCAL_NED 10.0 (type_mask 63: no position, no velocity, afz 100 m/s^2, PX4's
"not taken off" setpoint), SERVO_OUTPUT_RAW 10.0, TIMESYNC 10.0, VFR_HUD 10.0, GPS_RAW_INT 8.1 (every GPS sample: SIH's
GPS, SensorGpsSim at 8 Hz; asked for 20 Hz it stays at 8; the mock sent 10 until docs/px4_sitl.md item 41),
EXTENDED_SYS_STATE 5.0, SYS_STATUS 5.0, ESTIMATOR_STATUS 1.0 (flags 431 8 s after boot, 447 = with
POS_HORIZ_ABS once GPS is fused), HEARTBEAT 1.0,
MISSION_CURRENT 1.0 (seq 0, total 65535, NO_MISSION, mode 2), OPEN_DRONE_ID_LOCATION 1.0,
PING 1.0, SCALED_PRESSURE 1.0, SYSTEM_TIME 1.0, BATTERY_STATUS 0.5, VIBRATION 0.5; no
RC_CHANNELS, SCALED_IMU, RAW_IMU, WIND_COV. Asked for: REQUEST_MESSAGE 264 gives a
FLIGHT_INFORMATION (arming time 0) then ACK ACCEPTED; SET_MESSAGE_INTERVAL RC_CHANNELS
ACCEPTED and nothing comes (no RC), SCALED_IMU ACCEPTED and delivered, RAW_IMU FAILED (not a
PX4 stream); LOG_REQUEST_LIST with no log: no answer at all (``mavlink_log_handler.cpp`` sends
LOG_ENTRY only per listed log; the brief's "LOG_ENTRY num_logs 0" is not what PX4 main does).

A second run (the px4-tier test, 8 s after PX4's first heartbeat) saw the same set and
rates plus GLOBAL_POSITION_INT 50.0 and HOME_POSITION 0.5 (EKF2's origin set by then) and
GPS_RAW_INT 8.0.

Differences kept: the mock sends GLOBAL_POSITION_INT, HOME_POSITION and GPS_GLOBAL_ORIGIN from the start (PX4 once EKF2
has its origin, a few s after boot) and ACTUATOR_OUTPUT_STATUS (server.STREAMS);
MISSION_CURRENT is no stream, as on PX4 (its mission manager sends it at 1 Hz by itself:
SET_MESSAGE_INTERVAL for it FAILED, REQUEST_MESSAGE DENIED; the mock accepted both until item 41).
OPEN_DRONE_ID_LOCATION at 1 Hz on both (mock_fcu.odid,
tests/test_mock_odid.py); the mock, whose GPS is on, also sends OPEN_DRONE_ID_SYSTEM, which
PX4 SITL sends only with a GPS fix (estimator "gps", not this tier's motion capture).
"""

from __future__ import annotations

import collections
import math
import time

from test_third_party import MAV, Peer

from mock_fcu.testing import free_udp_port, running_mock

#: genuine PX4 SITL's onboard-link rates (module docstring), Hz
PX4_ONBOARD_RATES = {
    "ATTITUDE": 100.0, "ATTITUDE_QUATERNION": 50.0, "HIGHRES_IMU": 50.0, "LOCAL_POSITION_NED": 30.0,
    "ODOMETRY": 30.0, "ALTITUDE": 10.0, "ATTITUDE_TARGET": 10.0, "DISTANCE_SENSOR": 10.0,
    "POSITION_TARGET_LOCAL_NED": 10.0, "SERVO_OUTPUT_RAW": 10.0, "TIMESYNC": 10.0, "VFR_HUD": 10.0,
    "GPS_RAW_INT": 8.0, "EXTENDED_SYS_STATE": 5.0, "SYS_STATUS": 5.0, "ESTIMATOR_STATUS": 1.0,
    "HEARTBEAT": 1.0, "MISSION_CURRENT": 1.0, "PING": 1.0, "SCALED_PRESSURE": 1.0, "SYSTEM_TIME": 1.0,
    "BATTERY_STATUS": 0.5, "VIBRATION": 0.5, "OPEN_DRONE_ID_LOCATION": 1.0,
}
NEVER_BY_DEFAULT = ("RC_CHANNELS", "SCALED_IMU", "RAW_IMU", "WIND_COV")


def _command(peer: Peer, cmd: int, *p: float, want=(), wait: float = 2.0) -> list:
    """COMMAND_LONG; what came back for ``wait`` s of wall time: ("ACK", result) and
    (type, message) of the ``want`` types."""
    p = list(p) + [0.0] * (7 - len(p))
    peer.drain()
    peer.conn.mav.command_long_send(peer.sysid, 1, cmd, 0, *p)
    got, end = [], time.monotonic() + wait
    while time.monotonic() < end:
        m = peer.conn.recv_match(blocking=True, timeout=0.05)
        if m is None or m.get_srcSystem() != peer.sysid:
            continue
        if m.get_type() == "COMMAND_ACK" and m.command == cmd:
            got.append(("ACK", m.result))
        elif m.get_type() in want:
            got.append((m.get_type(), m))
    return got


def _rate(got: list, name: str) -> float:
    """Messages ``name`` per second of vehicle time (ATTITUDE's clock) among ``got``."""
    t = [m.time_boot_ms for k, m in got if k == "ATTITUDE"]
    n = sum(1 for k, _ in got if k == name)
    return n / ((t[-1] - t[0]) / 1000.0) if len(t) > 1 and t[-1] > t[0] else math.nan


def script_streams(peer: Peer, seconds: float = 10.0, settle: float = 8.0) -> dict:
    """After ``settle`` s of wall time, count each message type for ``seconds`` of vehicle
    time (ATTITUDE's clock), then ask for FLIGHT_INFORMATION, RC_CHANNELS / SCALED_IMU /
    RAW_IMU at 10 Hz and the log list. Returns the rates (Hz), the first message of each
    type, and the answers."""
    time.sleep(settle)
    peer.drain()
    cnt: collections.Counter = collections.Counter()
    first: dict = {}
    t0 = t1 = None
    end = time.monotonic() + 4.0 * seconds + 10.0
    while time.monotonic() < end and (t0 is None or t1 - t0 < seconds * 1000):
        m = peer.conn.recv_match(blocking=True, timeout=0.05)
        if m is None or m.get_srcSystem() != peer.sysid or m.get_srcComponent() != 1:
            continue
        k = m.get_type()
        if k == "ATTITUDE":
            t0 = m.time_boot_ms if t0 is None else t0
            t1 = m.time_boot_ms
        if t0 is None:
            continue
        cnt[k] += 1
        first.setdefault(k, m)
    span = (t1 - t0) / 1000.0
    out = {"span": span, "rates": {k: n / span for k, n in cnt.items()}, "first": first}
    r = _command(peer, MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_FLIGHT_INFORMATION, want=("FLIGHT_INFORMATION",))
    out["flight_information"] = [(k, v.arming_time_utc if k != "ACK" else v) for k, v in r]
    for mid, name in ((65, "RC_CHANNELS"), (26, "SCALED_IMU"), (27, "RAW_IMU")):
        r = _command(peer, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 100000, want=(name,))
        out[f"set_rate_{name}"] = ([v for k, v in r if k == "ACK"], sum(1 for k, _ in r if k == name))
        _command(peer, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 0, wait=0.5)  # back to the default
    # MISSION_CURRENT: no stream on PX4 (the mission manager's, 1 Hz); GPS_RAW_INT: each GPS sample
    r = _command(peer, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 42, 100000, want=("MISSION_CURRENT", "ATTITUDE"))
    out["set_rate_MISSION_CURRENT"] = ([v for k, v in r if k == "ACK"], _rate(r, "MISSION_CURRENT"))
    r = _command(peer, MAV.MAV_CMD_REQUEST_MESSAGE, 42, want=("MISSION_CURRENT",), wait=1.0)
    out["request_MISSION_CURRENT"] = [v for k, v in r if k == "ACK"]
    r = _command(peer, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 24, 50000, want=("GPS_RAW_INT", "ATTITUDE"), wait=3.0)
    out["set_rate_GPS_RAW_INT_20Hz"] = ([v for k, v in r if k == "ACK"], _rate(r, "GPS_RAW_INT"))
    _command(peer, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 24, 0, wait=0.5)
    peer.drain()
    peer.conn.mav.log_request_list_send(peer.sysid, 1, 0, 0xFFFF)
    out["log_entries"] = len(peer.collect(3.0, "LOG_ENTRY"))
    return out


def check_streams(out: dict) -> None:
    """What genuine PX4 SITL sent and answered (module docstring)."""
    rates = out["rates"]
    for name, hz in PX4_ONBOARD_RATES.items():
        got = rates.get(name, 0.0)
        tol = 0.6 if name == "GPS_RAW_INT" else max(0.2 * hz, 0.25)  # (8 Hz, not 10: tighter)
        assert abs(got - hz) <= tol, (name, got, hz)
    for name in NEVER_BY_DEFAULT:
        assert name not in rates, (name, rates.get(name))
    pt = out["first"]["POSITION_TARGET_LOCAL_NED"]
    assert (pt.coordinate_frame, pt.type_mask, pt.afx, pt.afy, pt.afz) == (MAV.MAV_FRAME_LOCAL_NED, 63, 0.0, 0.0, 100.0)
    assert math.isnan(pt.x) and math.isnan(pt.vx)
    mc = out["first"]["MISSION_CURRENT"]
    assert (mc.seq, mc.total, mc.mission_state, mc.mission_mode) == (0, 65535, MAV.MISSION_STATE_NO_MISSION, 2)
    # PX4 SITL: 447 once GPS is fused, 431 (no POS_HORIZ_ABS) in the first seconds after boot;
    # both carry attitude, velocity, relative horizontal and vertical position (47)
    assert out["first"]["ESTIMATOR_STATUS"].flags & 47 == 47
    ds = out["first"]["DISTANCE_SENSOR"]
    assert (ds.orientation, ds.max_distance) == (MAV.MAV_SENSOR_ROTATION_PITCH_270, 10000) and ds.current_distance < 50
    sp = out["first"]["SCALED_PRESSURE"]
    assert 940.0 < sp.press_abs < 970.0 and 1100 < sp.temperature < 1250  # ~489 m AMSL
    assert out["flight_information"] == [("FLIGHT_INFORMATION", 0), ("ACK", MAV.MAV_RESULT_ACCEPTED)]
    acks, n = out["set_rate_RC_CHANNELS"]
    assert acks == [MAV.MAV_RESULT_ACCEPTED] and n == 0  # accepted, no RC: nothing comes
    acks, n = out["set_rate_SCALED_IMU"]
    assert acks == [MAV.MAV_RESULT_ACCEPTED] and n >= 5
    acks, n = out["set_rate_RAW_IMU"]
    assert acks == [MAV.MAV_RESULT_FAILED] and n == 0
    # MISSION_CURRENT is no stream (FAILED, DENIED), its 1 Hz goes on; GPS_RAW_INT at most SIH's 8 Hz
    acks, hz = out["set_rate_MISSION_CURRENT"]
    assert acks == [MAV.MAV_RESULT_FAILED] and hz <= 2.0, (acks, hz)
    assert out["request_MISSION_CURRENT"] == [MAV.MAV_RESULT_DENIED]
    acks, hz = out["set_rate_GPS_RAW_INT_20Hz"]
    assert acks == [MAV.MAV_RESULT_ACCEPTED] and 6.5 <= hz <= 8.7, (acks, hz)
    assert out["log_entries"] == 0  # PX4 main with no log answers LOG_REQUEST_LIST with nothing


def test_onboard_streams_and_replies_as_px4():
    """Issue 14 (7): MISSION_CURRENT, ESTIMATOR_STATUS, VIBRATION, POSITION_TARGET_LOCAL_NED,
    SCALED_PRESSURE and DISTANCE_SENSOR were never sent, FLIGHT_INFORMATION was DENIED and
    set_rate for rc_status answered FAILED. Now the set and the rates of PX4 SITL's onboard
    link (rates on the vehicle clock; the mock at 2x)."""
    port = free_udp_port()
    peer = Peer(port)
    try:
        with running_mock("--speed", "2", api_port=port):
            peer.connect()
            out = script_streams(peer, settle=1.0)
    finally:
        peer.close()
    print({k: round(v, 2) for k, v in sorted(out["rates"].items())})
    check_streams(out)
    assert out["first"]["ESTIMATOR_STATUS"].flags == 447  # the mock's estimate: GPS from the start
