"""Third-party client scripts against the mock (issue 14); their PX4 side is test_px4_third_party.

Each ``script_*`` function talks to a vehicle as a third-party client does (pymavlink doing
what QGroundControl or a user's script does), listening where the vehicle sends its onboard
link, and returns what it saw. The normal tier runs it against the mock and asserts what
genuine PX4 SITL SIH (upstream main 02e73e3b, 10040_sihsim_quadx, no RC) was seen to do;
``tests/test_px4_third_party.py`` runs the same function against PX4 SITL and asserts the
same (px4 tier).

Seen on genuine PX4 SITL (instance 9, 2026-12-20):

- PARAM_SET of the wrong type (REAL32 1.0 to INT32 COM_OBL_RC_ACT, INT32 to REAL32
  MC_ROLLRATE_P): one PARAM_ERROR ``MAV_PARAM_ERROR_TYPE_MISMATCH`` (7) to the sender, no
  PARAM_VALUE, no STATUSTEXT, the value unchanged (``mavlink_parameters.cpp``). A param_type
  other than INT32 / REAL32: PARAM_ERROR ``TYPE_UNSUPPORTED`` (6). An unknown name:
  PARAM_ERROR ``DOES_NOT_EXIST`` (1), also for PARAM_REQUEST_READ. PARAM_SET of
  ``_HASH_CHECK``: PARAM_ERROR ``READ_ONLY`` (5). PX4 leaves ``param_index`` uninitialised in
  these (-5889 seen); the mock sends -1, as the message definition asks.
- AUTOPILOT_VERSION capabilities 0xe8ff: MISSION_FLOAT, PARAM_FLOAT, MISSION_INT, COMMAND_INT,
  PARAM_ENCODE_BYTEWISE, FTP, SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED,
  FLIGHT_TERMINATION, MAVLINK2, MISSION_FENCE, MISSION_RALLY (not SET_POSITION_TARGET_GLOBAL_INT,
  which PX4 takes all the same). The mock announces them all (FTP since mock_fcu.ftp,
  MISSION_FENCE / MISSION_RALLY since mock_fcu.fence) plus SET_ACTUATOR_TARGET (1024: it takes
  torque setpoints, as PX4 <= 1.13): 0xecff.
- PARAM_REQUEST_LIST: the first PARAM_VALUE is ``_HASH_CHECK`` (UINT32, param_index 65535),
  then the parameters (884 in this build). The parameters MAVSDK's Action and QGroundControl's
  setup pages read (:data:`CONNECT_PARAMS`) with PX4 SITL's types and values.
- NAV_TAKEOFF with param7 below the current altitude (MAVProxy's ``takeoff 5``: param7 is AMSL,
  home was 489.4 m): ACCEPTED, the heartbeat shows Takeoff (0x02040000) and stays so on the
  ground (landed state ON_GROUND), no climb, disarmed by COM_DISARM_PRFLT (10 s: 12.1 s after
  the arm in the 1 Hz heartbeat), then Hold. PX4 main does *not* clamp to MIS_TAKEOFF_ALT
  (``takeoff.cpp``: the altitude becomes the current one, "Already higher than takeoff
  altitude", an event only: no STATUSTEXT on the onboard link; ``mission_block.cpp``: a
  takeoff is never reached while landed). Takeoff with NaN: MIS_TAKEOFF_ALT, done (Hold) at
  1.7 m (2.5 - NAV_MC_ALT_RAD 0.8) after about 6 s.
- Return (RTL_RETURN_ALT 10 m, from 10 m N 5 m E of home at 6 m; MAV_CMD_NAV_RETURN_TO_LAUNCH):
  ACCEPTED, heartbeat Return (0x05040000) until disarmed, then Hold; climbs first (to 9.9 m,
  peak 1.7 m/s, 4.8 s), flies home at the return altitude (peak 4.1 m/s), landed state
  LANDING (4) from 2.1 m off home, lands at home (0.4 m off: EKF2), ON_GROUND 26.5 s and
  disarmed 29.3 s after the command (COM_DISARM_LAND 2 s, 1 Hz heartbeat). The mode
  (DO_SET_MODE 1 4 5) and the offboard-loss failsafe (COM_OBL_RC_ACT 3: Return 1.8 s after
  the last setpoint; after the disarm the heartbeat says OFFBOARD again) fly the same. Three
  runs of script_return on PX4 SITL: LANDING 8.5-9.4 s, on the ground 25.5-26.2 s, disarmed
  27.7-28.8 s after the trigger; peaks: climb 1.8-2.0 m/s, horizontal 4.1-4.3 m/s, sink
  1.2-1.35 m/s. The mock before (no jerk limit, MPC_JERK_AUTO): LANDING 4.6-5.6 s, ground
  18.2-19.2 s, disarmed 21.0-21.6 s; peaks 3.0 / 4.97 / 1.51 m/s. Nine later runs of PX4 SITL
  (with the way there measured too, :func:`check_auto_trajectory`): LANDING 7.5-9.1 s, ground
  21.6-26.9 s, disarmed 24.1-28.9 s; climb 1.1-2.0 m/s (EKF2's height drifts up to 2 m during
  the climb: return altitude 8.2-11.0 m), home 3.9-4.4 m/s; Takeoff climbs at 0.92-1.08 m/s, Hold
  6.5-7.5 s after the command at 1.73-2.07 m; DO_REPOSITION peaks at 4.20-4.38 m/s, within 1 m
  after 4.5-5.9 s. The mock now (PX4's FlightTaskAuto / PositionSmoothing ported,
  mock_fcu/trajectory_smoothing.py), three runs: LANDING 8.1-8.8 s, ground 24.7-25.4 s,
  disarmed 26.9-28.0 s; climb 1.76-1.78, home 3.95-3.98 m/s; Takeoff 1.05 m/s, Hold after 5.3 s
  at 1.74-1.77 m; DO_REPOSITION 4.03 m/s, within 1 m after 5.53 s.
- OFFBOARD position step (script_position_step: NAV_TAKEOFF to 5 m, Hold, OFFBOARD at the
  current position, a 5 m north step for 10 s, then a step to home's z; instance 3, three
  runs, a fourth 5.25 m, 2.47 s, 0.10 m, 0.95 m final height): peak 5.34 / 5.47 / 5.49 m, within
  10 cm 2.23-2.30 s after the step, 0.03-0.28 m off
  after 10 s (EKF2's estimate wanders), height held within 0.11-0.22 m, peak speed
  3.41-3.59 m/s, peak tilt 31.0-31.4 deg; the descent sinks at 1.57-1.58 m/s
  (MPC_Z_VEL_MAX_DN 1.5), is below 30 cm 3.6-5.0 s after the step, tilt near the ground
  1.2-4.2 deg; a position setpoint on the ground is not a landing: no landed state, no
  auto-disarm in 25 s. PX4 main passes offboard setpoints to PositionControl unsmoothed
  (``mavlink_receiver.cpp`` -> ``trajectory_setpoint``; no jerk / acceleration limit:
  GotoControl smooths only ``goto_setpoint``). The mock before (a folded PID, velocity limits
  only): peak 6.09 m, 0.19 m off after 10 s, 45.1 deg, sink 1.76 m/s; now with
  PX4PositionControl: 5.38 m, 2.37 s, 0.01 m, 3.17 m/s, 35.3 deg, 1.57 m/s, 3.7 s, 0.01 deg
  (the mock's ANT-X is slower and tilts more than SIH's rigid body: its drag and
  identified attitude loop).
"""

from __future__ import annotations

import math
import os
import struct
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mock_fcu.testing import free_udp_port, running_mock  # noqa: E402

MAV = mavutil.mavlink
ERR_DOES_NOT_EXIST, ERR_READ_ONLY, ERR_TYPE_UNSUPPORTED, ERR_TYPE_MISMATCH = 1, 5, 6, 7


class Peer:
    """A pymavlink client listening where the vehicle's onboard link sends (``port``)."""

    def __init__(self, port: int, host: str = "127.0.0.1"):
        self.conn = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=255,
                                               source_component=190, dialect="common")
        self.sysid = 0

    def connect(self, timeout: float = 30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcComponent() == 1 and m.autopilot == MAV.MAV_AUTOPILOT_PX4:
                self.sysid = m.get_srcSystem()
                return m
        raise TimeoutError("no autopilot HEARTBEAT")

    def collect(self, seconds: float, types, cond=lambda m: True) -> list:
        """Every message of ``types`` from the vehicle for ``seconds``."""
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.conn.recv_match(type=types, blocking=True, timeout=0.05)
            if m is not None and m.get_srcSystem() == self.sysid and cond(m):
                out.append(m)
        return out

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def read_param(self, name: str, timeout: float = 3.0):
        """PARAM_VALUE of ``name`` (3 tries), None on PARAM_ERROR or silence."""
        for _ in range(3):
            self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            got = self.collect_until(timeout / 3, ["PARAM_VALUE", "PARAM_ERROR"], lambda m: m.param_id == name)
            if got is not None:
                return got if got.get_type() == "PARAM_VALUE" else None
        return None

    def collect_until(self, seconds: float, types, cond):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.conn.recv_match(type=types, blocking=True, timeout=0.05)
            if m is not None and m.get_srcSystem() == self.sysid and cond(m):
                return m
        return None

    def close(self) -> None:
        self.conn.close()


def as_int32(field: float) -> int:
    """The INT32 a bytewise ``param_value`` carries."""
    return struct.unpack("<i", struct.pack("<f", field))[0]


# ------------------------------------------------------------------------------------- scripts
def script_param_types(peer: Peer) -> dict:
    """PARAM_SET with the wrong param_type (REAL32 1.0 to an INT32, INT32 3 to a REAL32, type
    UINT8), an unknown name, and ``_HASH_CHECK``; what comes back and what is stored after."""
    out: dict = {}
    before_obl = as_int32(peer.read_param("COM_OBL_RC_ACT").param_value)
    before_p = peer.read_param("MC_ROLLRATE_P").param_value
    cases = {
        "real_to_int": ("COM_OBL_RC_ACT", 1.0, MAV.MAV_PARAM_TYPE_REAL32),
        "int_to_real": ("MC_ROLLRATE_P", struct.unpack("<f", struct.pack("<i", 3))[0], MAV.MAV_PARAM_TYPE_INT32),
        "uint8": ("MC_ROLLRATE_P", 0.1, MAV.MAV_PARAM_TYPE_UINT8),
        "unknown": ("XX_NOPE", 1.0, MAV.MAV_PARAM_TYPE_REAL32),
        "hash": ("_HASH_CHECK", 0.0, MAV.MAV_PARAM_TYPE_INT32),
    }
    for key, (name, value, ptype) in cases.items():
        peer.drain()
        peer.conn.mav.param_set_send(peer.sysid, 1, name.encode(), value, ptype)
        got = peer.collect(1.5, ["PARAM_VALUE", "PARAM_ERROR"], lambda m, n=name: m.param_id == n)
        out[key] = [(m.get_type(), getattr(m, "error", None),
                     (m.target_system, m.target_component) if m.get_type() == "PARAM_ERROR" else None)
                    for m in got]
    out["obl"] = (before_obl, as_int32(peer.read_param("COM_OBL_RC_ACT").param_value))
    out["p"] = (before_p, peer.read_param("MC_ROLLRATE_P").param_value)
    peer.drain()
    peer.conn.mav.param_request_read_send(peer.sysid, 1, b"XX_NOPE", -1)
    got = peer.collect(1.5, ["PARAM_VALUE", "PARAM_ERROR"], lambda m: m.param_id == "XX_NOPE")
    out["read_unknown"] = [(m.get_type(), getattr(m, "error", None)) for m in got]
    # a set of the right type still works and is echoed
    peer.conn.mav.param_set_send(peer.sysid, 1, b"COM_OBL_RC_ACT", struct.unpack("<f", struct.pack("<i", 5))[0],
                                 MAV.MAV_PARAM_TYPE_INT32)
    m = peer.collect_until(2.0, "PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    out["right_type"] = None if m is None else (m.param_type, as_int32(m.param_value))
    peer.conn.mav.param_set_send(peer.sysid, 1, b"COM_OBL_RC_ACT",
                                 struct.unpack("<f", struct.pack("<i", before_obl))[0],
                                 MAV.MAV_PARAM_TYPE_INT32)  # as it was
    m = peer.collect_until(2.0, "PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert m is not None and as_int32(m.param_value) == before_obl
    return out


def check_param_types(out: dict) -> None:
    """What genuine PX4 SITL answered (module docstring)."""
    me = (255, 190)
    assert out["real_to_int"] == [("PARAM_ERROR", ERR_TYPE_MISMATCH, me)]
    assert out["int_to_real"] == [("PARAM_ERROR", ERR_TYPE_MISMATCH, me)]
    assert out["uint8"] == [("PARAM_ERROR", ERR_TYPE_UNSUPPORTED, me)]
    assert out["unknown"] == [("PARAM_ERROR", ERR_DOES_NOT_EXIST, me)]
    assert out["hash"] == [("PARAM_ERROR", ERR_READ_ONLY, me)]
    assert out["read_unknown"] == [("PARAM_ERROR", ERR_DOES_NOT_EXIST)]
    assert out["obl"][0] == out["obl"][1] != 1065353216  # nothing written (1.0's bytes as int)
    assert out["p"][0] == out["p"][1] and math.isfinite(out["p"][1])
    assert out["right_type"] == (MAV.MAV_PARAM_TYPE_INT32, 5)


PX4_CAPABILITIES = 0xE8FF  # genuine PX4 SITL main 02e73e3b
CAP_SET_ACTUATOR_TARGET = 1024


def script_capabilities(peer: Peer) -> int:
    """REQUEST_MESSAGE AUTOPILOT_VERSION (as MAVSDK and QGC do on connect): the capabilities."""
    for _ in range(3):
        peer.conn.mav.command_long_send(peer.sysid, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0,
                                        MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        m = peer.collect_until(2.0, "AUTOPILOT_VERSION", lambda m: True)
        if m is not None:
            return int(m.capabilities)
    raise TimeoutError("no AUTOPILOT_VERSION")


def script_fence_upload(peer: Peer) -> int:
    """A one-item geofence upload (MISSION_COUNT, mission_type FENCE): the MISSION_ACK's type,
    or the item the vehicle asks for (MISSION_REQUEST_INT seq) as -100 - seq."""
    peer.drain()
    peer.conn.mav.mission_count_send(peer.sysid, 1, 1, MAV.MAV_MISSION_TYPE_FENCE)
    m = peer.collect_until(3.0, ["MISSION_ACK", "MISSION_REQUEST_INT", "MISSION_REQUEST"], lambda m: True)
    assert m is not None, "no answer to MISSION_COUNT"
    if m.get_type() == "MISSION_ACK":
        return int(m.type)
    peer.conn.mav.mission_clear_all_send(peer.sysid, 1, MAV.MAV_MISSION_TYPE_FENCE)
    return -100 - int(m.seq)


#: name -> (MAV_PARAM_TYPE, value) as genuine PX4 SITL SIH (10040_sihsim_quadx) lists them: what
#: MAVSDK's Action (takeoff / RTL altitude, maximum speed) and QGroundControl's setup pages
#: (airframe, sensors, radio, flight modes, power, safety) read on connect.
CONNECT_PARAMS = {
    "MIS_TAKEOFF_ALT": (9, 2.5), "RTL_RETURN_ALT": (9, 30.0), "RTL_DESCEND_ALT": (9, 10.0),
    "RTL_LAND_DELAY": (9, 0.0), "RTL_MIN_DIST": (9, 10.0), "RTL_TYPE": (6, 0), "RTL_CONE_ANG": (6, 45),
    "MPC_XY_CRUISE": (9, 5.0), "MPC_LAND_SPEED": (9, 0.7), "MPC_TKO_SPEED": (9, 1.5),
    "SYS_AUTOSTART": (6, 10040), "SYS_AUTOCONFIG": (6, 0), "SYS_HITL": (6, 0),
    "SYS_HAS_GPS": (6, 1), "SYS_HAS_MAG": (6, 1), "SYS_HAS_BARO": (6, 1), "MAV_TYPE": (6, 2),
    "MAV_COMP_ID": (6, 1),
    "BAT1_N_CELLS": (6, 4), "BAT1_V_CHARGED": (9, 4.05), "BAT1_V_EMPTY": (9, 3.6),
    "BAT1_CAPACITY": (9, -1.0), "BAT1_SOURCE": (6, 0), "BAT1_R_INTERNAL": (9, -1.0),
    "BAT_LOW_THR": (9, 0.15), "BAT_CRIT_THR": (9, 0.07), "BAT_EMERGEN_THR": (9, 0.05),
    "CAL_ACC0_ID": (6, 1310988), "CAL_GYRO0_ID": (6, 1310988), "CAL_MAG0_ID": (6, 197388),
    "CAL_BARO0_ID": (6, 6620172),
    "RC_MAP_ROLL": (6, 0), "RC_MAP_PITCH": (6, 0), "RC_MAP_YAW": (6, 0), "RC_MAP_THROTTLE": (6, 0),
    "RC_MAP_FLTMODE": (6, 0), "RC_MAP_KILL_SW": (6, 0), "RC_MAP_ARM_SW": (6, 0),
    "COM_FLTMODE1": (6, -1), "COM_FLTMODE6": (6, -1), "COM_RC_IN_MODE": (6, 1),
    "COM_RC_LOSS_T": (9, 0.5), "COM_DL_LOSS_T": (6, 10), "NAV_DLL_ACT": (6, 0), "NAV_RCL_ACT": (6, 2),
    "COM_LOW_BAT_ACT": (6, 3), "COM_OBL_RC_ACT": (6, 0), "COM_OF_LOSS_T": (9, 1.0),
    "COM_DISARM_LAND": (9, 2.0), "GF_ACTION": (6, 2), "GF_MAX_HOR_DIST": (9, 0.0),
    "GF_MAX_VER_DIST": (9, 0.0), "NAV_ACC_RAD": (9, 2.0), "NAV_MC_ALT_RAD": (9, 0.8),
}


def script_param_list(peer: Peer, quiet: float = 3.0) -> dict:
    """PARAM_REQUEST_LIST as QGroundControl does on connect, then a PARAM_REQUEST_READ of each
    :data:`CONNECT_PARAMS` name the burst lost (UDP). Returns the first PARAM_VALUE's
    (name, type, index), the count, and name -> (type, value) of the names asked for."""
    peer.drain()
    peer.conn.mav.param_request_list_send(peer.sysid, 1)
    first, count, got = None, None, {}
    last = time.monotonic()
    while time.monotonic() - last < quiet:
        m = peer.conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
        if m is None or m.get_srcSystem() != peer.sysid:
            continue
        last = time.monotonic()
        if first is None:
            first = (m.param_id, m.param_type, m.param_index)
        if m.param_id != "_HASH_CHECK":
            count = m.param_count
        got[m.param_id] = m
        if count is not None and len(got) >= count + 1:
            break
    for name in CONNECT_PARAMS:
        if name not in got:
            m = peer.read_param(name)
            if m is not None:
                got[name] = m
    vals = {n: (m.param_type, as_int32(m.param_value) if m.param_type == 6 else m.param_value)
            for n, m in got.items() if n in CONNECT_PARAMS}
    return {"first": first, "count": count, "n": len(got), "params": vals}


def check_param_list(out: dict) -> None:
    assert out["first"] == ("_HASH_CHECK", MAV.MAV_PARAM_TYPE_UINT32, 65535)
    missing = sorted(set(CONNECT_PARAMS) - set(out["params"]))
    assert not missing, f"not listed: {missing}"
    for name, (t, v) in CONNECT_PARAMS.items():
        gt, gv = out["params"][name]
        assert gt == t, (name, gt, t)
        assert (gv == v) if t == 6 else (gv == pytest.approx(v, rel=1e-6, abs=1e-9)), (name, gv, v)


class Timeline:
    """What a ground station sees over time, on the vehicle's clock (``time_boot_ms`` of
    LOCAL_POSITION_NED): mode / armed changes, landed states, STATUSTEXTs, ACKs, positions."""

    def __init__(self, peer: Peer):
        self.peer = peer
        self.t = 0.0
        self.events: list[tuple] = []
        self.track: list[tuple] = []  # (t, x, y, z, vx, vy, vz)
        self.att: list[tuple] = []  # (t, roll, pitch, yaw), rad
        self.hb = None
        self.landed = None
        self.gpi = None
        self._chunks: dict[int, list[str]] = {}

    @property
    def armed(self) -> bool:
        return bool(self.hb is not None and self.hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self):
        return None if self.hb is None else self.hb.custom_mode

    def pump(self, seconds: float, until=None) -> bool:
        """Read for ``seconds`` of wall time, or until ``until(self)``; True if it did."""
        end = time.monotonic() + seconds
        conn = self.peer.conn
        while time.monotonic() < end:
            m = conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_srcSystem() != self.peer.sysid or m.get_srcComponent() != 1:
                continue
            k = m.get_type()
            if k == "LOCAL_POSITION_NED":
                self.t = m.time_boot_ms / 1000.0
                self.track.append((self.t, m.x, m.y, m.z, m.vx, m.vy, m.vz))
            elif k == "ATTITUDE":
                self.att.append((m.time_boot_ms / 1000.0, m.roll, m.pitch, m.yaw))
            elif k == "HEARTBEAT":
                if (self.hb is None
                        or (m.custom_mode, m.base_mode & 128) != (self.hb.custom_mode, self.hb.base_mode & 128)):
                    self.events.append((self.t, "mode", m.custom_mode, bool(m.base_mode & 128)))
                self.hb = m
            elif k == "EXTENDED_SYS_STATE":
                if m.landed_state != self.landed:
                    self.events.append((self.t, "landed", m.landed_state))
                self.landed = m.landed_state
            elif k == "STATUSTEXT":
                text = m.text
                if getattr(m, "id", 0):  # MAVLink 2 chunks of a long text: joined
                    self._chunks.setdefault(m.id, []).append(text)
                    if len(text) == 50:
                        continue
                    text = "".join(self._chunks.pop(m.id))
                self.events.append((self.t, "text", m.severity, text))
            elif k == "COMMAND_ACK":
                self.events.append((self.t, "ack", m.command, m.result))
            elif k == "GLOBAL_POSITION_INT":
                self.gpi = m
            if until is not None and self.track and until(self):
                return True
        return False

    def command(self, cmd: int, *p: float, timeout: float = 5.0):
        """COMMAND_LONG, the result of its ACK (None: no answer)."""
        p = list(p) + [0.0] * (7 - len(p))
        n0 = len(self.events)
        self.peer.conn.mav.command_long_send(self.peer.sysid, 1, cmd, 0, *p)
        self.pump(timeout, lambda s: any(e[1] == "ack" and e[2] == cmd for e in s.events[n0:]))
        acks = [e for e in self.events[n0:] if e[1] == "ack" and e[2] == cmd]
        return acks[0][3] if acks else None

    def first(self, kind: str, pred=lambda e: True, after: float = -1.0):
        """The first event of ``kind`` at or after ``after`` (s) matching ``pred``, or None."""
        return next((e for e in self.events if e[1] == kind and e[0] >= after and pred(e)), None)

    def z_at(self, t: float) -> float:
        return min(self.track, key=lambda r: abs(r[0] - t))[3]


TAKEOFF_MODE, HOLD_MODE, RTL_MODE, LAND_MODE = 0x02040000, 0x03040000, 0x05040000, 0x06040000
ON_GROUND, IN_AIR, TAKING_OFF, LANDING = 1, 2, 3, 4


def wait_armable(tl: Timeline, timeout: float = 40.0) -> None:
    """Until SYS_STATUS reports PX4's prearm checks passed (PX4 SITL: a few s after boot)."""
    conn = tl.peer.conn
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = conn.recv_match(type="SYS_STATUS", blocking=True, timeout=0.5)
        if m is not None and m.onboard_control_sensors_health & MAV.MAV_SYS_STATUS_PREARM_CHECK:
            tl.pump(0.5)
            return
    raise TimeoutError("prearm checks never passed")


def script_takeoff_below_current_altitude(peer: Peer) -> dict:
    """Arm in Hold, MAV_CMD_NAV_TAKEOFF with param7 = 5 m (AMSL, below home: MAVProxy's
    ``takeoff 5``), watch until disarmed (at most 25 s of wall time)."""
    tl = Timeline(peer)
    wait_armable(tl)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    t_arm = tl.t
    z0 = tl.track[-1][3]
    res = tl.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0)
    tl.pump(25.0, lambda s: s.hb is not None and not s.armed and s.t > t_arm + 1.0)
    tl.pump(2.5)
    off = tl.first("mode", lambda e: not e[3], after=t_arm)
    t_to = tl.first("mode", lambda e: e[2] == TAKEOFF_MODE, after=t_arm)
    armed_modes = [e[2] for e in tl.events if e[1] == "mode" and e[3] and t_to is not None and e[0] >= t_to[0]]
    return {"result": res, "armed_modes": armed_modes, "disarm_after": None if off is None else off[0] - t_arm,
            "mode_after": tl.mode, "landed": {e[2] for e in tl.events if e[1] == "landed" and e[0] >= t_arm},
            "climb": z0 - min(r[3] for r in tl.track if r[0] >= t_arm),
            "texts": [e[3] for e in tl.events if e[1] == "text"]}


def check_takeoff_below_current_altitude(out: dict) -> None:
    assert out["result"] == MAV.MAV_RESULT_ACCEPTED
    assert out["armed_modes"] == [TAKEOFF_MODE]  # and no Hold while armed after it
    assert out["landed"] <= {ON_GROUND}  # never took off
    assert out["climb"] < 1.0  # PX4 SITL: 0.16-0.40 m of EKF2 height drift on the ground; the mock 0
    # COM_DISARM_PRFLT 10 s after the arm, seen in a 1 Hz heartbeat (PX4 SITL: 12.1 s)
    assert out["disarm_after"] is not None and 9.5 <= out["disarm_after"] <= 14.0
    assert out["mode_after"] == HOLD_MODE


def _param_set(tl: Timeline, name: str, value, ptype: int) -> None:
    raw = struct.unpack("<f", struct.pack("<i", int(value)))[0] if ptype == MAV.MAV_PARAM_TYPE_INT32 else value
    tl.peer.conn.mav.param_set_send(tl.peer.sysid, 1, name.encode(), raw, ptype)
    tl.pump(1.0)


def _position_setpoint(tl: Timeline, x: float, y: float, z: float) -> None:
    tl.peer.conn.mav.set_position_target_local_ned_send(0, tl.peer.sysid, 1, MAV.MAV_FRAME_LOCAL_NED,
                                                        0b0000111111111000, x, y, z, 0, 0, 0, 0, 0, 0, 0, 0)


def script_return(peer: Peer, trigger: str) -> dict:
    """Take off, go 10 m N 5 m E of home at 6 m (DO_REPOSITION), then Return by ``trigger``:
    ``"command"`` (MAV_CMD_NAV_RETURN_TO_LAUNCH), ``"mode"`` (DO_SET_MODE 1 4 5) or
    ``"offboard_loss"`` (COM_OBL_RC_ACT 3, position setpoints in OFFBOARD, then none); watch
    until disarmed. RTL_RETURN_ALT is set to 10 m first (PX4 SITL's 30 m takes long)."""
    tl = Timeline(peer)
    wait_armable(tl)
    _param_set(tl, "RTL_RETURN_ALT", 10.0, MAV.MAV_PARAM_TYPE_REAL32)
    if trigger == "offboard_loss":
        _param_set(tl, "COM_OBL_RC_ACT", 3, MAV.MAV_PARAM_TYPE_INT32)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    home = tl.track[-1][1:4]
    g = tl.gpi
    t_tko = tl.t
    assert tl.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    assert tl.pump(30.0, lambda s: s.mode == HOLD_MODE and s.track[-1][3] < home[2] - 1.5), "takeoff"
    hold = tl.first("mode", lambda e: e[2] == HOLD_MODE and e[3], after=t_tko)
    tko = [r for r in tl.track if r[0] >= t_tko]
    tl.pump(3.0)  # Hold goes on to MIS_TAKEOFF_ALT
    tko_alt = home[2] - tl.track[-1][3]
    lat, lon = g.lat / 1e7 + 10.0 / 111_195.0, g.lon / 1e7 + 5.0 / (111_195.0 * math.cos(math.radians(g.lat / 1e7)))
    t_rep = tl.t
    assert tl.command(MAV.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, g.alt / 1000.0 + 6.0) == 0
    assert tl.pump(40.0, lambda s: math.hypot(s.track[-1][1] - home[0] - 10.0, s.track[-1][2] - home[1] - 5.0) < 0.6
                   and abs(s.track[-1][3] - home[2] + 6.0) < 0.5 and math.hypot(*s.track[-1][4:6]) < 0.3), "reposition"
    rep = [r for r in tl.track if r[0] >= t_rep]
    start = tl.track[-1][1:4]
    result = None
    if trigger == "command":
        result = tl.command(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH)
    elif trigger == "mode":
        result = tl.command(MAV.MAV_CMD_DO_SET_MODE, 1, 4, 5)
    else:
        x, y, z = start
        for _ in range(20):
            _position_setpoint(tl, x, y, z)
            tl.pump(0.05)
        result = tl.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        for _ in range(40):
            _position_setpoint(tl, x, y, z)
            tl.pump(0.05)
        assert tl.mode == 0x00060000, "not in OFFBOARD"
    t0 = tl.t
    tl.pump(90.0, lambda s: s.hb is not None and not s.armed)
    tl.pump(2.5)
    after = [r for r in tl.track if r[0] >= t0]
    alt = [home[2] - r[3] for r in after]
    i_top = next((i for i, a in enumerate(alt) if a > max(alt) - 1.0), None)  # end of the climb
    landing = tl.first("landed", lambda e: e[2] == LANDING, after=t0)
    ground = tl.first("landed", lambda e: e[2] == ON_GROUND, after=t0)
    off = tl.first("mode", lambda e: not e[3], after=t0)
    rtl = tl.first("mode", lambda e: e[2] == RTL_MODE, after=t0)
    end = after[-1]

    def dist(x, y):
        return math.hypot(x - home[0], y - home[1])
    return {
        "result": result, "trigger": trigger,
        "modes": [e[2] for e in tl.events if e[1] == "mode" and e[3] and e[0] >= t0],
        "t_rtl": None if rtl is None else rtl[0] - t0,
        "max_alt": max(alt), "start_dist": dist(*start[:2]),
        "moved_before_top": (None if i_top is None
                             else math.hypot(after[i_top][1] - start[0], after[i_top][2] - start[1])),
        "landing_dist": None if landing is None else dist(*min(after, key=lambda r: abs(r[0] - landing[0]))[1:3]),
        "t_landing": None if landing is None else landing[0] - t0,
        "t_ground": None if ground is None else ground[0] - t0,
        "t_disarm": None if off is None else off[0] - t0,
        "end_dist": dist(end[1], end[2]),
        "max_hspeed": max(math.hypot(r[4], r[5]) for r in after),
        "max_climb": -min(r[6] for r in after), "max_sink": max(r[6] for r in after),
        "mode_after": tl.mode,
        "texts": [e[3] for e in tl.events if e[1] == "text" and e[0] >= t0],
        # the way there (issue 14, the auto modes' trajectory): Takeoff until Hold, DO_REPOSITION
        "t_takeoff_hold": None if hold is None else hold[0] - t_tko,
        "takeoff_hold_alt": None if hold is None else home[2] - min(tko, key=lambda r: abs(r[0] - hold[0]))[3],
        "takeoff_alt": tko_alt, "takeoff_max_climb": -min(r[6] for r in tko),
        "t_reposition": rep[-1][0] - t_rep, "reposition_max_hspeed": max(math.hypot(r[4], r[5]) for r in rep),
        "t_reposition_1m": next((r[0] - t_rep for r in rep
                                 if math.hypot(r[1] - home[0] - 10.0, r[2] - home[1] - 5.0) < 1.0), None),
    }


def check_return(out: dict) -> None:
    """What genuine PX4 SITL flew (module docstring), with the stated tolerances: heights
    within NAV_MC_ALT_RAD (0.8 m), home within 1 m, speeds within the MPC_* limits, the time
    to disarm 15-45 s (PX4 SITL: 29.3 s)."""
    assert out["result"] == MAV.MAV_RESULT_ACCEPTED
    assert out["modes"] == [RTL_MODE], [hex(m) for m in out["modes"]]  # Return until disarmed, no Land
    assert out["t_rtl"] is not None and out["t_rtl"] <= 3.0  # offboard loss: COM_OF_LOSS_T 1 s + heartbeat
    # RTL_RETURN_ALT 10 m (the start is 11.2 m away: no cone); PX4 SITL 8.18-10.72 m seen: EKF2's
    # height on SIH drifts up to 2 m (docs/px4_sitl.md), the mock 9.88-10.05 m
    assert 7.8 <= out["max_alt"] <= 11.5
    assert out["moved_before_top"] is not None and out["moved_before_top"] < 1.5  # climbs first
    assert out["landing_dist"] is not None and out["landing_dist"] < 3.0  # LANDING once near home
    assert out["end_dist"] < 1.0
    assert 2.0 <= out["max_hspeed"] <= 5.5  # MPC_XY_CRUISE 5 m/s
    assert out["max_climb"] <= 3.3 and out["max_sink"] <= 1.9  # MPC_Z_V_AUTO_UP 3, MPC_Z_V_AUTO_DN 1.5
    assert out["t_ground"] is not None and out["t_disarm"] is not None
    assert 15.0 <= out["t_disarm"] <= 45.0
    assert out["t_ground"] + 1.5 <= out["t_disarm"] <= out["t_ground"] + 4.5  # COM_DISARM_LAND 2 s
    assert out["mode_after"] == (0x00060000 if out["trigger"] == "offboard_loss" else HOLD_MODE)
    check_auto_trajectory(out)


def script_takeoff_10m(peer: Peer) -> dict:
    """MAVSDK's telemetry_takeoff_and_land example over pymavlink: MIS_TAKEOFF_ALT 10, arm,
    NAV_TAKEOFF at once, watch 16 s: the height 10 s after the command, the peak climb, when
    Hold came (1 Hz heartbeat) and the peak height."""
    tl = Timeline(peer)
    wait_armable(tl)
    _param_set(tl, "MIS_TAKEOFF_ALT", 10.0, MAV.MAV_PARAM_TYPE_REAL32)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    home = tl.track[-1][3]
    t0 = tl.t
    assert tl.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    tl.pump(16.0)
    tko = [r for r in tl.track if r[0] >= t0]
    hold = tl.first("mode", lambda e: e[2] == HOLD_MODE and e[3], after=t0)
    return {"alt_10s": home - tl.z_at(t0 + 10.0), "max_alt": max(home - r[3] for r in tko),
            "max_climb": -min(r[6] for r in tko), "t_hold": None if hold is None else hold[0] - t0}


def check_takeoff_10m(out: dict) -> None:
    """PX4 SITL (docs/px4_sitl.md item 38): below MPC_LAND_ALT1 (10 m) the takeoff climbs at
    MPC_TKO_SPEED 1.5 m/s reached at 0.5 m/s^2."""
    assert 1.3 <= out["max_climb"] <= 1.7
    assert 9.5 <= out["max_alt"] <= 10.6


def check_auto_trajectory(out: dict) -> None:
    """Issue 14: the automatic modes' jerk-limited trajectory (PX4 FlightTaskAuto's
    PositionSmoothing at MPC_JERK_AUTO 4 m/s^3, MPC_ACC_HOR 3, MPC_ACC_UP_MAX 4, the takeoff's
    MPC_TKO_SPEED / MPC_TKO_RAMP_T 0.5 m/s^2): the range PX4 SITL flew in 5 runs (docs/px4_sitl.md,
    the last item), widened by about 10 %. Before, the mock had no jerk limit: Return disarmed
    21.0-21.6 s after the trigger (PX4 24.1-28.9), LANDING 4.6-5.6 s (PX4 7.5-9.1), climbed at
    3.0 m/s (PX4 1.1-1.9: EKF2's height on SIH drifts during the climb), flew home at 4.97 m/s
    (PX4 4.03-4.34), the takeoff climbed at 1.5 m/s (PX4 0.93-1.08)."""
    # Takeoff (MIS_TAKEOFF_ALT 2.5): Hold above 2.5 - NAV_MC_ALT_RAD, seen in a 1 Hz heartbeat
    assert 0.8 <= out["takeoff_max_climb"] <= 1.2
    assert out["t_takeoff_hold"] is not None and 4.5 <= out["t_takeoff_hold"] <= 8.5
    assert 1.5 <= out["takeoff_hold_alt"] <= 2.3
    # DO_REPOSITION 11.2 m away at MPC_XY_CRUISE 5: within 1 m (PX4 4.9-5.5 s), peak ground speed
    # (PX4 4.20-4.38 m/s: capped so that it can stop at MPC_JERK_AUTO / MPC_ACC_HOR)
    assert out["t_reposition_1m"] is not None and 4.3 <= out["t_reposition_1m"] <= 6.3
    assert 3.7 <= out["reposition_max_hspeed"] <= 4.8
    # Return: climb 4 m, home 11 m, land
    assert 1.0 <= out["max_climb"] <= 2.3
    assert 3.6 <= out["max_hspeed"] <= 4.8
    assert 6.7 <= out["t_landing"] <= 10.0
    assert 19.5 <= out["t_ground"] <= 29.5
    assert 22.5 <= out["t_disarm"] <= 32.0


# ------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def idle_mock():
    """One mock that does not fly, and a client on its API link."""
    port = free_udp_port()
    peer = Peer(port)
    with running_mock(api_port=port) as mock:
        peer.connect()
        yield mock, peer
    peer.close()


# ------------------------------------------------------------------------------------- tests
def test_param_set_of_the_wrong_type_is_refused_as_px4(idle_mock):
    """Issue 14 (3): REAL32 1.0 sent to INT32 COM_OBL_RC_ACT used to be stored as 1065353216."""
    _, peer = idle_mock
    check_param_types(script_param_types(peer))


def test_capabilities_announce_only_what_the_mock_serves(idle_mock):
    """Issue 14 (5): every bit is one PX4 announces too (but SET_ACTUATOR_TARGET, the mock's
    torque mode) and is backed by a behaviour: FTP (mock_fcu.ftp), fence and rally items
    (mock_fcu.fence, tests/test_mock_fence.py) too, so every bit of PX4's."""
    _, peer = idle_mock
    caps = script_capabilities(peer)
    assert caps == 0xECFF  # FTP (32): mock_fcu.ftp; MISSION_FENCE / RALLY (16384 / 32768): mock_fcu.fence
    assert caps & ~CAP_SET_ACTUATOR_TARGET == PX4_CAPABILITIES
    assert caps & MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert script_fence_upload(peer) == -100  # it stores fences as PX4 does: it asks for item 0


def test_parameters_clients_read_on_connect_as_px4(idle_mock):
    """Issue 14 (1, 7): MAVSDK's takeoff_and_land failed with PARAMETER_ERROR (no RTL_RETURN_ALT);
    QGroundControl's setup pages read SYS_AUTOSTART, BAT*, CAL_*, RC_MAP_*, COM_FLTMODE*; the
    list starts with _HASH_CHECK as PX4's does."""
    _, peer = idle_mock
    out = script_param_list(peer, quiet=1.0)
    check_param_list(out)
    assert out["n"] == out["count"] + 1  # every parameter and the hash, nothing lost locally


def _on_a_fresh_mock(script, *args) -> dict:
    """``script(peer, *args)`` against a fresh mock at 3x (a flight of its own)."""
    port = free_udp_port()
    peer = Peer(port)
    try:
        with running_mock("--speed", "3", api_port=port):
            peer.connect()
            return script(peer, *args)
    finally:
        peer.close()


def test_takeoff_below_the_current_altitude_stays_in_takeoff_on_the_ground_as_px4():
    """Issue 14 (4): the mock switched Takeoff -> Hold 7 ms after the command. PX4 stays in
    Takeoff on the ground until COM_DISARM_PRFLT disarms it, then shows Hold."""
    out = _on_a_fresh_mock(script_takeoff_below_current_altitude)
    check_takeoff_below_current_altitude(out)
    # the mock also names the reason, as PX4's log does (an event only on PX4 main)
    assert out["texts"].count("Already higher than takeoff altitude") == 1
    assert not any("Using default takeoff altitude" in t for t in out["texts"])


@pytest.mark.parametrize("trigger", ["command", "mode", "offboard_loss"])
def test_return_as_px4(trigger):
    """Issue 14 (2): Return was refused ("Switching to Return is currently not possible") and
    the offboard-loss Return flown as Land. Now as PX4 SITL: climb, home, land, disarm."""
    out = _on_a_fresh_mock(script_return, trigger)
    print(out)
    check_return(out)
    # PX4's navigator texts (events only on PX4 main's onboard link; STATUSTEXT on the mock)
    assert any(t.startswith("RTL: start return at ") and t.endswith(" m (10 m above destination)")
               for t in out["texts"])
    assert "RTL: land at destination" in out["texts"]


def test_takeoff_to_10m_as_px4():
    """MAVSDK's telemetry_takeoff_and_land takeoff (10 m) with PX4's takeoff trajectory."""
    out = _on_a_fresh_mock(script_takeoff_10m)
    print(out)
    check_takeoff_10m(out)


# ------------------------------------------------------------------ offboard position step (point 6)
def _stream_position(tl: Timeline, sp, seconds: float, until=None, wall: float = 120.0) -> bool:
    """Stream the position setpoint ``sp`` (NED, m) every 50 ms of wall time for ``seconds`` of
    vehicle time (LOCAL_POSITION_NED's clock), or until ``until(tl)``; True if ``until`` did."""
    t_end, w_end = tl.t + seconds, time.monotonic() + wall
    while tl.t < t_end and time.monotonic() < w_end:
        _position_setpoint(tl, *sp)
        if tl.pump(0.05, until):
            return True
    return False


def _tilt(roll: float, pitch: float) -> float:
    """Tilt of the body z axis from the vertical, deg."""
    return math.degrees(math.acos(max(-1.0, min(1.0, math.cos(roll) * math.cos(pitch)))))


def script_position_step(peer: Peer, height: float = 5.0, step: float = 5.0) -> dict:
    """What a user's offboard script does (MAVSDK's offboard_position_ned, pymavlink):
    take off to ``height`` (NAV_TAKEOFF, param7 AMSL), stream the current position, OFFBOARD,
    then a ``step`` m north step held for 10 s, then a step to the ground (z of home) held
    until disarmed (COM_DISARM_LAND) or 25 s. Returns the step's peak, the time to within
    10 cm and to stay there, the error after 10 s, the descent's peak sink rate, the tilt
    while the vehicle is within 0.3 m of the ground, the peak tilt of the step."""
    tl = Timeline(peer)
    wait_armable(tl)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    home = tl.track[-1][1:4]
    g = tl.gpi
    assert tl.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, g.alt / 1000.0 + height) == 0
    assert tl.pump(60.0, lambda s: s.mode == HOLD_MODE and s.track[-1][3] < home[2] - height + 1.0), "takeoff"
    tl.pump(3.0)  # settle in Hold
    x0, y0, z0 = tl.track[-1][1:4]
    _stream_position(tl, (x0, y0, z0), 1.0)
    assert tl.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    _stream_position(tl, (x0, y0, z0), 2.0)
    assert tl.mode == 0x00060000, "not in OFFBOARD"
    t0 = tl.t
    goal = x0 + step
    _stream_position(tl, (goal, y0, z0), 10.0)
    seg = [r for r in tl.track if r[0] >= t0]
    err = [abs(r[1] - goal) for r in seg]
    outside = [r[0] for r, e in zip(seg, err) if e > 0.10]
    first_in = next((r[0] for r, e in zip(seg, err) if e <= 0.10), None)
    att = [a for a in tl.att if a[0] >= t0]
    out = {"peak": max(r[1] for r in seg) - x0, "t_within_10cm": None if first_in is None else first_in - t0,
           "t_settled_10cm": (outside[-1] - t0) if outside else 0.0,
           "err_10s": abs(seg[-1][1] - goal), "z_dev": max(abs(r[3] - z0) for r in seg),
           "max_hspeed": max(math.hypot(r[4], r[5]) for r in seg),
           "max_tilt_step": max(_tilt(a[1], a[2]) for a in att) if att else None}
    # step to the ground
    t1 = tl.t
    _stream_position(tl, (goal, y0, home[2]), 25.0, lambda s: not s.armed)
    t2 = tl.t
    if tl.armed:  # still streaming: no offboard-loss failsafe before the disarm
        for _ in range(3):
            _position_setpoint(tl, goal, y0, home[2])
            if tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, timeout=1.0) == MAV.MAV_RESULT_ACCEPTED:
                break
    seg = [r for r in tl.track if t1 <= r[0] <= t2]
    low = [r[0] for r in seg if home[2] - r[3] < 0.3]
    t_low = low[0] if low else None
    att = [a for a in tl.att if t_low is not None and t_low <= a[0] <= t_low + 1.0]
    off = tl.first("mode", lambda e: not e[3], after=t1)
    ground = tl.first("landed", lambda e: e[2] == ON_GROUND, after=t1)
    out.update({"max_sink": max(r[6] for r in seg), "t_below_30cm": None if t_low is None else t_low - t1,
                "touchdown_tilt": max(_tilt(a[1], a[2]) for a in att) if att else None,
                "t_ground": None if ground is None or ground[0] > t2 else ground[0] - t1,
                "t_disarm": None if off is None or off[0] > t2 else off[0] - t1,
                "landed_states": sorted({e[2] for e in tl.events if e[1] == "landed" and t1 <= e[0] <= t2}),
                "end_xy_off": math.hypot(seg[-1][1] - goal, seg[-1][2] - y0),
                "end_height": home[2] - seg[-1][3]})
    return out


def check_position_step(out: dict, err_10s: float, end_height: float = 0.3, overshoot: float = 0.6) -> None:
    """What genuine PX4 SITL flew (module docstring, point 6), with the stated tolerances;
    ``err_10s`` the bound of the error 10 s after the step, ``end_height`` that of the
    estimated height at the end (PX4 SITL: EKF2's estimate wanders, 0.03-0.28 m and up to
    0.95 m seen; the mock's estimate is the truth) and ``overshoot`` that of the peak past 5 m."""
    assert 0.15 <= out["peak"] - 5.0 <= overshoot, out["peak"]  # PX4 0.25-0.49 m (mock before: 1.09)
    assert 1.5 <= out["t_within_10cm"] <= 3.2, out  # PX4 2.23-2.47 s
    assert out["err_10s"] <= err_10s, out
    assert out["z_dev"] <= 0.4, out  # PX4 0.21-0.22 m
    assert 2.5 <= out["max_hspeed"] <= 4.5, out  # PX4 3.57-3.59 m/s: MPC_XY_P 0.95 x 5 m, P_vel 1.8
    assert 25.0 <= out["max_tilt_step"] <= 42.0, out  # PX4 31.0-31.4 deg; MPC_TILTMAX_AIR 45 (mock before: 45.1)
    assert 1.3 <= out["max_sink"] <= 1.7, out  # MPC_Z_VEL_MAX_DN 1.5 (PX4 1.58; mock before 1.76)
    assert 3.0 <= out["t_below_30cm"] <= 6.0, out  # PX4 3.57-4.98 s
    assert out["touchdown_tilt"] is not None and out["touchdown_tilt"] <= 10.0, out  # PX4 1.2-4.1 deg
    assert out["end_xy_off"] <= 1.0 and out["end_height"] <= end_height, out
    # PX4: a position setpoint on the ground is not a landing: v_sp = MPC_Z_P e_z fades out, the
    # thrust stays near hover, no landed state, no auto-disarm in 25 s
    assert out["t_disarm"] is None and ON_GROUND not in out["landed_states"], out


def test_offboard_position_step_and_descent_as_px4():
    """Issue 14 (6): a 5 m offboard position step peaked at 6.09 m and was 0.19 m off after
    10 s, tilting to 45 deg; the step to the ground sank at 1.76 m/s. PX4 main flies the
    setpoint through PositionControl as it is (no trajectory generator): 5.34-5.47 m, 3.6 m/s,
    31 deg, 1.58 m/s (module docstring). Same script as tests/test_px4_third_party.py."""
    port = free_udp_port()
    peer = Peer(port)
    try:
        with running_mock("--speed", "3", api_port=port):
            peer.connect()
            out = script_position_step(peer)
    finally:
        peer.close()
    print(out)
    check_position_step(out, err_10s=0.05)


def script_offboard_takeoff(peer: Peer, climb: float = 3.0) -> dict:
    """MAVSDK's offboard examples from the ground: stream the current position, OFFBOARD, arm,
    then a setpoint ``climb`` m up held for 12 s. Returns (from the arm's ACK, vehicle time)
    the time the vehicle leaves the ground (10 cm) and reaches 1 m, the peak climb rate, the
    peak and final height, the peak tilt."""
    tl = Timeline(peer)
    wait_armable(tl)
    x0, y0, z0 = tl.track[-1][1:4]
    _stream_position(tl, (x0, y0, z0), 1.0)
    assert tl.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    _stream_position(tl, (x0, y0, z0), 1.0)
    _position_setpoint(tl, x0, y0, z0)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=1.0) == MAV.MAV_RESULT_ACCEPTED
    t0 = tl.t
    _stream_position(tl, (x0, y0, z0 - climb), 12.0)
    t2 = tl.t
    seg = [r for r in tl.track if t0 <= r[0] <= t2]
    h = [(r[0] - t0, z0 - r[3], -r[6]) for r in seg]
    att = [a for a in tl.att if t0 <= a[0] <= t2]
    out = {"t_leave": next((t for t, z, _ in h if z > 0.1), None), "t_1m": next((t for t, z, _ in h if z > 1.0), None),
           "max_climb": max(c for _, _, c in h), "peak": max(z for _, z, _ in h), "final": h[-1][1],
           "max_tilt": max(_tilt(a[1], a[2]) for a in att), "mode": tl.mode}
    for _ in range(3):
        _position_setpoint(tl, x0, y0, z0 - climb)
        if tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196, timeout=1.0) == MAV.MAV_RESULT_ACCEPTED:
            break
    return out


def check_offboard_takeoff(out: dict) -> None:
    """PX4 SITL (instance 3, three runs): off the ground 2.06-3.37 s after the arm (EKF2's
    baro height: the 10 cm may be noise), 1 m at 3.97-4.06 s, climb peak 1.70-1.76 m/s, peak
    2.97-3.04 m for 3 m, no overshoot: PX4's smooth
    takeoff (COM_SPOOLUP_TIME 1 s, then the climb limit ramps from -g / MPC_Z_VEL_P_ACC to
    MPC_Z_VEL_MAX_UP over MPC_TKO_RAMP_T 3 s, tilt within MPC_TILTMAX_LND 12 deg)."""
    assert out["mode"] == 0x00060000
    assert 1.5 <= out["t_leave"] <= 4.0, out  # mock before: 0.20 s
    assert 3.4 <= out["t_1m"] <= 4.6, out  # mock before: 0.53 s
    assert 1.3 <= out["max_climb"] <= 2.2, out  # mock before: 3.44 m/s
    assert 2.7 <= out["peak"] <= 3.15 and abs(out["final"] - 3.0) <= 0.25, out  # mock before: peak 3.47 m
    assert out["max_tilt"] <= 12.0, out


def test_offboard_takeoff_from_the_ground_as_px4():
    """Issue 14 (6): an OFFBOARD position setpoint 3 m above a vehicle armed on the ground
    left at once and climbed at 3.4 m/s to 3.47 m; PX4 spools up and ramps its climb limit
    (MulticopterPositionControl's TakeoffHandling)."""
    port = free_udp_port()
    peer = Peer(port)
    try:
        with running_mock("--speed", "3", api_port=port):
            peer.connect()
            out = script_offboard_takeoff(peer)
    finally:
        peer.close()
    print(out)
    check_offboard_takeoff(out)
