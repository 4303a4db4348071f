"""The mock FCU's I/O: two MAVLink 2 UDP links the way PX4 SITL has them, and the clock.

Links (PX4 SITL ``px4-rc.mavlink``): the *offboard API* link binds local port 14580 and
sends to 127.0.0.1:14540 (MAVSDK's ``udpin://0.0.0.0:14540``) with PX4's "onboard" default
stream rates; the *GCS* link binds 18570 and sends to 127.0.0.1:14550 with PX4's "normal"
rates. Each link latches its partner as PX4 does: the sender of the first accepted message
(decodable, a known id with its CRC right and, with ``--signing-key``, correctly signed)
gets the replies and the streams for good; messages from other addresses are handled but
never answered there, so garbage, unknown ids, other senders' valid frames and (with signing)
unsigned frames cannot divert the flying client's telemetry (:meth:`Link.latch`). On the GCS
link too (genuine PX4 SITL: a second ground tool from another port gets no answers): ground
tools run one after another must listen on the port the link sends to (``udpin://`` on
14550), as they must with PX4. See
docs/reliability.md for the input hardening and the drop counters. One plain non-blocking UDP socket
and one pymavlink encoder / decoder per link, in one ``select`` loop; no threads.

Clock: every time field (``time_boot_ms``, ``time_usec``) and every stream schedule is the
*simulation* clock. Modes:

* real time (default): the simulation is kept a little ahead of the wall clock, never
  behind it: the loop wakes when the lead has dropped to ``slack`` physics steps and computes
  ``batch`` more (default 2 and 4: a lead of 2-6 ms at 1 kHz), ending a batch early right
  after an ATTITUDE_QUATERNION so that the setpoint answering it applies from the next step.
  The slack absorbs scheduling delays; a step finished more than one physics period after
  the wall clock reached its end time counts as a missed deadline; a late loop catches up in
  bursts of at most ``max_burst`` steps (then drops the backlog). ``batch`` 1 and ``slack``
  0 keep the lead below one step (more wake-ups, more CPU);
* ``speed`` K: the same with K simulated seconds per wall second;
* ``lockstep``: from the client's first setpoint (and always in OFFBOARD) the simulation
  stops after each ATTITUDE_QUATERNION sent on the API link (ATTITUDE if that stream is off)
  until a setpoint answers it (a SET_ATTITUDE_TARGET / SET_ACTUATOR_CONTROL_TARGET /
  SET_POSITION_TARGET_* received after it was sent), or until ``lockstep_timeout`` wall
  seconds. The barrier first polls for the answer for ``lockstep_spin`` wall seconds
  (yielding the core between polls), then sleeps: a sleeping process's wake-up costs tens of
  microseconds on a VM, a third of a step. Before the first setpoint, and outside OFFBOARD
  after a barrier timed out, it runs in real time (times ``speed``), so connecting, setting
  parameters and arming work with any client. Messages are handled only at the barriers (the
  physics of one telemetry period runs without reading), so the arming and the switch to
  OFFBOARD of a client that pre-streams setpoints (PX4 requires it) take effect at a telemetry
  instant, and with a client that answers every state the run is reproducible bit for bit
  from its first setpoint: streams are scheduled on the grid ``k * interval`` of the
  simulation clock, and noise and gusts come from the Multirotor's seeded generators. The
  client's turn ends with its answer: a command sent before the setpoint acts at this
  barrier, one sent after it at the next, whenever it arrives (the order of the client's own
  sends decides, not timing). The replies to a turn (COMMAND_ACK, PARAM_VALUE, STATUSTEXT)
  are held and go out with the next state, as PX4's mavlink module sends them in its next
  cycle in lockstep SITL: the client sees an ack together with the first state after it
  took effect, never alone before it. A partner that stops answering does not freeze the
  vehicle: after ``LOCKSTEP_GIVE_UP`` (1 s) wall of barrier timeouts in a row, and at once
  when the mock is orphaned (``--parent-pid`` gone), the mock leaves lockstep and runs in
  real time (until the next setpoint; for good when orphaned), so that the offboard-loss
  failsafe (``COM_OF_LOSS_T``, ``COM_OBL_RC_ACT``) lands the vehicle within
  ``--orphan-grace`` (PX4 SITL without its lockstep simulator would stall instead).

Real-time health: a stretch of real time that misses more than 1 % of its physics deadlines,
or runs below 0.9 of ``--speed`` (vehicle seconds per wall second), is warned about once on
stderr while it runs (or at exit, for a short run), and the stats file records
``missed_deadline_frac``, ``speed_asked``, ``speed_achieved``, ``realtime_wall_s`` and
``degraded`` for the client's summary.

Datagrams: one MAVLink frame per datagram in real time; in lockstep the frames of one
simulation batch go out as one datagram (PX4's UDP transport bundles frames too), which
halves the system calls; ``--bundle`` overrides.

The MAVLink behaviour (which command gets which COMMAND_ACK, parameters, streams) follows
PX4; see :mod:`mock_fcu` and DESIGN.md, "Mock FCU".
"""

from __future__ import annotations

import collections
import gc
import json
import logging
import math
import os
import select
import shutil
import socket
import struct
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from offboard.control.so3 import euler_to_rot, rot_z
from offboard.link.mavlink_codec import FrameCodec
from offboard.vehicles.airframe import Airframe, load_airframe

from .fence import FenceTransfer
from .ftp import FtpServer, populate_px4_root
from .odid import GpsFix, location_fields, system_fields
from .params import (
    MAV_PARAM_TYPE_INT32,
    MAV_PARAM_TYPE_REAL32,
    MAV_PARAM_TYPE_UINT32,
    ParamError,
    ParamStore,
    default_param_defs,
)
from .ports import bind_error_text
from .px4_autopilot import GeoReference, SimulatedPX4
from .signing import SigningPolicy
from .vehicle_fsm import MavResult

__all__ = ["Config", "Link", "MockFCU", "STREAMS", "PX4_VERSION"]

log = logging.getLogger("mock_fcu")

#: MAVLink FTP burst packets sent per link and physics step (239 data bytes each: 0.96 MB/s
#: of vehicle time at 1 kHz)
FTP_BURST_PER_STEP = 4

#: SensorGpsSim's accuracies with a fix (src/modules/simulation/sensor_gps_sim/SensorGpsSim.cpp):
#: eph, epv (m) and s_variance (m/s), as the Remote ID messages report them
ODID_GPS_EPH, ODID_GPS_EPV, ODID_GPS_S_VARIANCE = 0.9, 1.78, 0.4

#: Largest datagram the links send, bytes: frames are bundled up to this (Ethernet MTU minus
#: IP and UDP headers), as PX4 bundles them up to its network buffer.
MAX_DATAGRAM = 1472

#: Longest datagram read, bytes: PX4's MavlinkReceiver reads UDP into a 1600-byte buffer;
#: longer ones (which no MAVLink sender produces: a frame has at most 280 bytes) are dropped.
MAX_RX_DATAGRAM = 1600

#: Wall seconds of lockstep timeouts in a row after which the mock leaves lockstep and runs in
#: real time until the client answers again (its offboard-loss failsafe then flies).
LOCKSTEP_GIVE_UP = 1.0

#: PX4 version the mock reports: v1.14.0, official (major << 24 | minor << 16 | patch << 8 | 255).
PX4_VERSION = (1 << 24) | (14 << 16) | (0 << 8) | 255

# MAV_CMD numbers handled by the MAVLink layer (PX4 MavlinkReceiver::handle_message_command_both)
CMD_REQUEST_MESSAGE = 512
CMD_SET_MESSAGE_INTERVAL = 511
CMD_GET_MESSAGE_INTERVAL = 510
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
CMD_REQUEST_PROTOCOL_VERSION = 519
CMD_GET_HOME_POSITION = 410
CMD_REQUEST_FLIGHT_INFORMATION = 528
CMD_REQUEST_STORAGE_INFORMATION = 525
CMD_INJECT_FAILURE = 420
CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246

# MAV_PARAM_ERROR (PARAM_ERROR.error; 6 and 7 are newer than pymavlink 2.4's common.xml)
PARAM_ERROR_DOES_NOT_EXIST, PARAM_ERROR_READ_ONLY = 1, 5
PARAM_ERROR_TYPE_UNSUPPORTED, PARAM_ERROR_TYPE_MISMATCH = 6, 7

MSG_PROTOCOL_VERSION = 300
_PROTOCOL_VERSION_CRC = 217

# AUTOPILOT_VERSION capabilities: the bits of genuine PX4 SITL's 0xe8ff (main 02e73e3b,
# Mavlink::send_autopilot_capabilities) that the mock really serves, one per line, plus
# SET_ACTUATOR_TARGET: all of them. MISSION_FENCE / MISSION_RALLY: fence and rally items are
# stored and returned as PX4 does (mock_fcu.fence), a breach acted on (mock_fcu.geofence), though
# Return does not use rally points. = 0xecff.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT  # mission protocol, empty plan only
                | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT  # PARAM_* messages
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # MISSION_*_INT: empty plan only
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT  # COMMAND_INT as COMMAND_LONG
                | mavlink.MAV_PROTOCOL_CAPABILITY_FTP  # MAVLink FTP on both links (mock_fcu.ftp)
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE  # geofence items (mock_fcu.fence)
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY  # rally points (mock_fcu.fence)
                | 16  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE: INT32 bytes in param_value
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET  # body rates / attitude offboard
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED  # position / velocity offboard
                | 1024  # SET_ACTUATOR_TARGET (now RESERVED3): torque offboard, as PX4 <= 1.13; not PX4 main
                | mavlink.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION  # MAV_CMD_DO_FLIGHTTERMINATION
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)  # MAVLink 2 framing (and signing)

# MAV_SYS_STATUS_SENSOR bits (SYS_STATUS.hpp: fillOutComponent per health component)
S_GYRO, S_ACCEL, S_MAG, S_BARO, S_GPS = 1, 2, 4, 8, 32
S_ATT_STAB, S_XY_POS, S_MOTORS, S_RC = 1 << 11, 1 << 14, 1 << 15, 1 << 16
S_AHRS, S_LOGGING, S_BATTERY, S_PREARM = 1 << 21, 1 << 24, 1 << 25, 1 << 28
_COMPONENTS = {"gyro": S_GYRO, "accel": S_ACCEL, "mag": S_MAG, "baro": S_BARO, "gps": S_GPS,
               "attitude": S_ATT_STAB | S_AHRS, "local_position": S_XY_POS, "battery": S_BATTERY,
               "logging": S_LOGGING}
_FAIL_ARM_COMPONENT = {1: "gyro", 2: "accel", 3: "mag", 4: "battery"}
# Every component PX4 reports on (present or not).
_ALL_COMPONENTS = (S_GYRO | S_ACCEL | S_MAG | S_BARO | S_GPS | S_ATT_STAB | S_XY_POS
                   | S_MOTORS | S_RC | S_AHRS | S_LOGGING | S_BATTERY | 16)  # 16: diff pressure


@dataclass(frozen=True)
class StreamSpec:
    """A message PX4 streams: name and default rate (Hz) in the onboard / normal link modes."""

    name: str
    onboard: float
    normal: float


#: Streams by message id, with PX4's defaults (Mavlink::configure_streams_to_default);
#: GPS_RAW_INT "unlimited" = every GPS sample: SIH's SensorGpsSim runs at 8 Hz
#: (``ScheduleOnInterval(125_ms)``), so 8 Hz, and at most 8 Hz whatever rate is asked for
#: (:data:`_STREAM_MIN_INTERVAL`). ACTUATOR_OUTPUT_STATUS at 10 Hz on the
#: API link is the mock's addition (PX4 streams it only on request: genuine PX4 SITL sent none
#: until asked). Asked for 250 Hz on the onboard link, genuine PX4 SITL SIH delivered (vehicle
#: time) HIGHRES_IMU and ACTUATOR_OUTPUT_STATUS 249 Hz, ATTITUDE / ATTITUDE_QUATERNION 241 Hz,
#: LOCAL_POSITION_NED / ODOMETRY 125 Hz (EKF2's output rate); asked 100 Hz, all 100 Hz. The
#: mock delivers every rate asked for (up to its physics rate): a documented difference.
STREAMS: dict[int, StreamSpec] = {
    mavlink.MAVLINK_MSG_ID_ATTITUDE: StreamSpec("ATTITUDE", 100.0, 15.0),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: StreamSpec("ATTITUDE_QUATERNION", 50.0, 0.0),
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: StreamSpec("LOCAL_POSITION_NED", 30.0, 1.0),
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: StreamSpec("GLOBAL_POSITION_INT", 50.0, 5.0),
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: StreamSpec("GPS_RAW_INT", 8.0, 1.0),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: StreamSpec("SYS_STATUS", 5.0, 1.0),
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: StreamSpec("EXTENDED_SYS_STATE", 5.0, 1.0),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: StreamSpec("HOME_POSITION", 0.5, 0.5),
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: StreamSpec("BATTERY_STATUS", 0.5, 0.5),
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: StreamSpec("HIGHRES_IMU", 50.0, 0.0),
    mavlink.MAVLINK_MSG_ID_ODOMETRY: StreamSpec("ODOMETRY", 30.0, 0.0),
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: StreamSpec("SERVO_OUTPUT_RAW_0", 10.0, 1.0),
    mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: StreamSpec("ACTUATOR_OUTPUT_STATUS", 10.0, 0.0),
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: StreamSpec("ATTITUDE_TARGET", 10.0, 2.0),
    mavlink.MAVLINK_MSG_ID_VFR_HUD: StreamSpec("VFR_HUD", 10.0, 4.0),
    mavlink.MAVLINK_MSG_ID_ALTITUDE: StreamSpec("ALTITUDE", 10.0, 1.0),
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: StreamSpec("GPS_GLOBAL_ORIGIN", 1.0, 0.1),
    mavlink.MAVLINK_MSG_ID_PING: StreamSpec("PING", 1.0, 0.1),
    mavlink.MAVLINK_MSG_ID_TIMESYNC: StreamSpec("TIMESYNC", 10.0, 0.0),
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: StreamSpec("SYSTEM_TIME", 1.0, 0.0),
    # Seen on genuine PX4 SITL SIH's onboard link, no RC (instance 3, 10 s, vehicle time):
    # ESTIMATOR_STATUS 1.0, VIBRATION 0.5, POSITION_TARGET_LOCAL_NED 10, SCALED_PRESSURE 1.0,
    # DISTANCE_SENSOR 10 (SIH's downward range finder), MISSION_CURRENT 1.0 (the mission
    # manager's, every link: not a stream, see _MISSION_CURRENT_ID), no RC_CHANNELS (PX4
    # streams it only with an RC: a
    # SET_MESSAGE_INTERVAL is ACCEPTED and nothing comes), SCALED_IMU only when asked
    # (ACCEPTED, then delivered), RAW_IMU not a PX4 stream (FAILED). FLIGHT_INFORMATION only
    # on request. Normal-link rates from PX4's configure_streams_to_default "normal".
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: StreamSpec("ESTIMATOR_STATUS", 1.0, 0.5),
    mavlink.MAVLINK_MSG_ID_VIBRATION: StreamSpec("VIBRATION", 0.5, 0.1),
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: StreamSpec("POSITION_TARGET_LOCAL_NED", 10.0, 1.5),
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: StreamSpec("SCALED_PRESSURE", 1.0, 1.0),
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: StreamSpec("DISTANCE_SENSOR", 10.0, 0.5),
    mavlink.MAVLINK_MSG_ID_RC_CHANNELS: StreamSpec("RC_CHANNELS", 20.0, 5.0),
    mavlink.MAVLINK_MSG_ID_SCALED_IMU: StreamSpec("SCALED_IMU", 0.0, 0.0),
    mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION: StreamSpec("FLIGHT_INFORMATION", 0.0, 0.0),
    # Remote ID (mock_fcu.odid): 1 Hz on both links, as measured on genuine PX4 SITL SIH
    # (instance 3, 12 s: 12 of each on the onboard and the normal link with GPS; LOCATION
    # alone with the motion-capture estimator, no GPS). No OPEN_DRONE_ID_ARM_STATUS (SITL has
    # no transponder), no BASIC_ID (no default stream).
    mavlink.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION: StreamSpec("OPEN_DRONE_ID_LOCATION", 1.0, 1.0),
    mavlink.MAVLINK_MSG_ID_OPEN_DRONE_ID_SYSTEM: StreamSpec("OPEN_DRONE_ID_SYSTEM", 1.0, 1.0),
}
_HEARTBEAT_ID = mavlink.MAVLINK_MSG_ID_HEARTBEAT
#: MISSION_CURRENT is no stream on PX4: the mission manager sends it on every link at 1 Hz
#: (``MavlinkMissionManager::send``, ``_slow_rate_limiter`` 1 s), so SET_MESSAGE_INTERVAL for it
#: is FAILED and REQUEST_MESSAGE DENIED (``mavlink_receiver.cpp``: no stream of that id); the
#: mock schedules it as it does HEARTBEAT.
_MISSION_CURRENT_ID = mavlink.MAVLINK_MSG_ID_MISSION_CURRENT
#: the shortest interval of a stream, s: GPS_RAW_INT sends each GPS sample once (SIH's 8 Hz)
_STREAM_MIN_INTERVAL = {mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 0.125}
#: Streams whose builders return ``(msg_id, fields)`` for :class:`FrameCodec` (the frequent ones)
#: and the setpoints read without pymavlink's parser (unsigned links only; see Link.receive).
_FAST_OUT = (mavlink.MAVLink_attitude_message, mavlink.MAVLink_attitude_quaternion_message,
             mavlink.MAVLink_local_position_ned_message, mavlink.MAVLink_global_position_int_message,
             mavlink.MAVLink_highres_imu_message, mavlink.MAVLink_odometry_message,
             mavlink.MAVLink_actuator_output_status_message)
_FAST_IN = (mavlink.MAVLink_set_attitude_target_message, mavlink.MAVLink_set_actuator_control_target_message)
_THRUST_BODY_SET = 32  # ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (newer than pymavlink 2.4.x)
_ID_ATT, _ID_AQ = mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_ID_LPOS, _ID_GPI = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
_ID_HRIMU, _ID_ODOM = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ODOMETRY
_ID_AOS = mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
_ZERO4 = (0.0, 0.0, 0.0, 0.0)
# ACTUATOR_OUTPUT_STATUS's 32 values as PX4 SITL sends them (MockFCU.pwm_outputs): disarmed, and
# the 28 after the four motors when armed
_AOS_DISARMED = [900.0] * 16 + [0.0] * 16
_AOS_ARMED_TAIL = [900.0] * 12 + [0.0] * 16
# Messages built without the state snapshot.
_NO_SNAPSHOT = frozenset((mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                          mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_PING,
                          mavlink.MAVLINK_MSG_ID_TIMESYNC, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
                          mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
                          mavlink.MAVLINK_MSG_ID_VIBRATION, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT,
                          mavlink.MAVLINK_MSG_ID_RC_CHANNELS, mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION,
                          mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED))
_SETPOINT_IDS = frozenset((mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
                           mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET,
                           mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
                           mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT))
# Earth magnetic field at PX4 SITL's home (Zurich), gauss, NED (WMM, rounded).
_MAG_NED = (0.216, 0.013, 0.424)


#: mission types whose items the mock stores (mock_fcu.fence)
_GEO_TYPES = (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY)


def _src(msg) -> tuple[int, int]:
    """A message's sender, (sysid, compid)."""
    return msg.get_srcSystem(), msg.get_srcComponent()


class _BytewiseParamValue(mavlink.MAVLink_param_value_message):
    """PARAM_VALUE whose ``param_value`` field is 4 given bytes, copied as PX4 copies them.

    pymavlink packs the field from a Python float, which quiets an int32 whose bit pattern
    is a signalling NaN; here the payload gets the raw bytes (pymavlink still adds the
    header, CRC and, when enabled, the signature).
    """

    def __init__(self, raw: bytes, param_id: bytes, param_type: int, param_count: int, param_index: int):
        super().__init__(param_id, struct.unpack("<f", raw)[0], param_type, param_count, param_index)
        self._raw_value = bytes(raw)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        payload = self._raw_value + self.unpacker.pack(0.0, self.param_count, self.param_index,
                                                       self._param_id_raw, self.param_type)[4:]
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


def _param_value_bytes(msg) -> bytes:
    """The 4 bytes of ``param_value`` (payload offset 0) of a received PARAM_SET, as sent."""
    buf = bytes(msg.get_msgbuf())
    start = 10 if buf[:1] == b"\xfd" else 6  # MAVLink 2 / MAVLink 1 header
    n = buf[1] if len(buf) > 1 else 0
    raw = buf[start:start + min(n, 4)]
    return raw + b"\0" * (4 - len(raw))  # MAVLink 2 strips trailing zero bytes of a payload


#: the ``mock-fcu`` option that sets each link's local port (named in a bind error)
_BIND_OPTION = {"api": "--api-local-port", "gcs": "--gcs-local-port"}


class LinkBindError(OSError):
    """A link's UDP port could not be bound; ``str()`` names the link, the address, the
    option that sets it and, for a port in use, the processes holding it
    (:func:`mock_fcu.ports.bind_error_text`)."""

    def __str__(self) -> str:
        return str(self.strerror)


@dataclass
class Config:
    """Everything the mock is started with (the command line of ``mock-fcu``)."""

    api_port: int = 14540
    gcs_port: int = 14550
    api_local_port: int = 14580
    gcs_local_port: int = 18570
    remote_host: str = "127.0.0.1"
    bind: str = "127.0.0.1"
    airframe: str | None = None
    saturation: float | None = None
    integrator: str | None = None
    sysid: int = 1
    seed: int | None = None
    noise: bool = False
    speed: float = 1.0
    lockstep: bool = False
    lockstep_timeout: float = 0.02
    #: exit ``orphan_grace`` wall seconds after this process is no longer our parent (None:
    #: never); ``offboard fly --mock`` passes its pid, so a killed client leaves no mock behind
    parent_pid: int | None = None
    orphan_grace: float = 30.0
    #: wall seconds a lockstep barrier polls for the answer before it sleeps (0: sleep at once)
    lockstep_spin: float = 0.0005
    duration: float | None = None
    physics_rate: float = 1000.0
    control_rate: float = 250.0
    ready_file: str | None = None
    stats_file: str | None = None
    params: dict = field(default_factory=dict)
    home: tuple = (47.397742, 8.545594, 488.0)
    max_burst: int = 50
    batch: int = 4
    slack: int = 2
    #: frames per datagram: "auto" bundles them in lockstep (fewer system calls; PX4 bundles
    #: too) and sends one frame per datagram otherwise (what relays and loss tests that count
    #: datagrams expect); "on" / "off" force it
    bundle: str = "auto"
    #: MAVLink 2 signing key file (offboard.link.signing.KEY_FILE_FORMAT): sign everything sent,
    #: refuse unsigned / wrongly signed / replayed messages as PX4 does (mock_fcu.signing)
    signing_key: str | None = None
    #: (host, port) the true pose is sent to as ODOMETRY (MAV_ESTIMATOR_TYPE_VISION), a motion-capture
    #: system for ``link.position_source = "mocap"`` (None: none); ``mocap_rate`` Hz of vehicle time
    mocap_out: tuple | None = None
    mocap_rate: float = 100.0
    #: where the vehicle rests at boot (``--initial-pose N,E,YAW_DEG[,ROLL_DEG,PITCH_DEG]``): m north,
    #: m east of the local origin, heading in deg; on the ground, level or tilted by roll and pitch
    #: (:func:`place_on_ground`). None: the origin, heading north, level
    initial_pose: tuple | None = None
    #: the setpoints' latency, jitter (s) and loss fraction in vehicle time (``--setpoint-link``,
    #: :class:`offboard.link.netem.SetpointLink`, seeded by ``seed``); None: none
    setpoint_link: tuple | None = None
    #: the directory MAVLink FTP serves as ``/`` (``--ftp-root``; nothing outside it is reached);
    #: None: a private folder laid out as PX4 SITL's (mock_fcu.ftp.populate_px4_root), removed
    #: at close
    ftp_root: str | None = None


def place_on_ground(sim: SimulatedPX4, pose) -> None:
    """Put the vehicle of ``sim`` at rest on the ground at ``pose = (N, E, YAW_DEG)``: local
    position ``(N, E, 0)`` m NED, level, heading ``YAW_DEG`` (deg from north, clockwise), rotors
    still (:meth:`offboard.vehicles.multirotor.Multirotor.reset`). With ``(N, E, YAW_DEG,
    ROLL_DEG, PITCH_DEG)`` it rests tilted, at ``Rz(yaw) Ry(pitch) Rx(roll)`` (PX4's ZYX Euler
    angles: a sloped or uneven pad), until it lifts off. PX4 takes its home where the vehicle is
    armed (``SimulatedPX4``), so nothing else moves. The inproc campaign engine places its vehicle
    with this same function."""
    n, e, yaw_deg, *tilt = (float(x) for x in pose)
    if len(tilt) == 2 and (tilt[0] or tilt[1]):
        R = euler_to_rot(math.radians(tilt[0]), math.radians(tilt[1]), math.radians(yaw_deg))
        sim.mr.reset(p=(n, e, 0.0), R=R, t=sim.mr.t, level=False)
    else:
        sim.mr.reset(p=(n, e, 0.0), R=rot_z(math.radians(yaw_deg)), t=sim.mr.t)


class Link:
    """One MAVLink 2 link over a non-blocking UDP socket.

    Parameters
    ----------
    name : str
        ``"api"`` or ``"gcs"``.
    mode : {"onboard", "normal"}
        Which PX4 default stream rates it starts with.
    bind, local_port : str, int
        Address and port to bind (0: ephemeral).
    remote : (str, int)
        Where to send until a client talks to the link; then the latched partner
        (:meth:`latch`, called by :meth:`MockFCU._receive`).
    sysid : int
    """

    def __init__(self, name: str, mode: str, bind: str, local_port: int, remote, sysid: int):
        self.name = name
        self.mode = mode
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        try:
            self.sock.bind((bind, local_port))
        except OSError as exc:
            self.sock.close()
            raise LinkBindError(exc.errno, bind_error_text(exc, name, bind, local_port,
                                                           _BIND_OPTION.get(name, "the local port"))) from exc
        self.local_port = self.sock.getsockname()[1]
        self.remote = (remote[0], int(remote[1]))
        #: the latched partner address (None until the first accepted message): see :meth:`latch`
        self.client: tuple | None = None
        #: accepted messages from an address other than the latched partner (handled, not
        #: answered: the telemetry stays with the partner)
        self.other_senders = 0
        #: True: the partner is latched for good, as PX4 does (both links). False: it follows
        #: the sender of the last accepted message (not PX4; the GCS link did so until issue 13)
        self.strict_partner = True
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.robust_parsing = True
        #: struct-based frames of the frequent messages (same bytes as pymavlink's)
        self.codec = FrameCodec(self.mav, decode=_FAST_IN, encode=_FAST_OUT)
        #: read setpoint-only datagrams with the codec (off with signing: every frame is verified)
        self.fast_rx = self.codec.available
        # per message: fieldnames -> (wire position, array length); wire position -> offset
        self._fast_cls = {c.id: (c, tuple((c.orders[i], c.array_lengths[c.orders[i]])
                                          for i in range(len(c.fieldnames))),
                                 tuple(sum(max(n, 1) for n in c.array_lengths[:j]) for j in range(len(c.orders))))
                          for c in _FAST_IN}
        self.intervals: dict[int, float] = {}
        self.next_due: dict[int, float] = {}
        self.next_k: dict[int, int] = {}
        self.next_any = 0.0
        for mid in STREAMS:
            self.set_default(mid, 0.0)
        self.set_interval(_HEARTBEAT_ID, 1.0, 0.0)
        self.set_interval(_MISSION_CURRENT_ID, 1.0, 0.0)  # (the mission manager's, not a stream)
        self.sent = 0
        self.received = 0
        self.datagrams = 0
        self._out = bytearray()
        #: messages read from the socket but not handled yet (see MockFCU._receive)
        self.pending: collections.deque = collections.deque()
        #: incoming data dropped, by reason: oversized datagrams, undecodable frames / bytes
        #: (one per BAD_DATA chunk pymavlink reports), frames cut short by the datagram's end
        self.drops = {"oversized": 0, "bad_data": 0, "truncated": 0, "unknown_id": 0}
        #: several frames per datagram (PX4's UDP transport does so); see Config.bundle
        self.bundle = False
        #: frames packed by one telemetry instant, sent together by :meth:`release` (None: send each
        #: at once); see :meth:`hold`
        self._held: list | None = None

    def latch(self, addr, move: bool = False) -> bool:
        """Take ``addr`` as the link's partner if it has none yet (or ``move``); True if
        ``addr`` is it (now).

        PX4 (``MavlinkReceiver::run``, UDP): the link sends to ``127.0.0.1:<remote port>``
        (``-o``) until the partner is known; the source address of the first datagram
        received then becomes the partner (``_src_addr``, ``_src_addr_initialized``) for the
        life of the process, and nothing ever moves it: messages from other addresses are
        still handled, the replies and the streams go to the partner. The mock latches the
        same way, but only on an *accepted* message (decodable, of a known id with its CRC
        right, and correctly signed with ``--signing-key``): garbage, unknown ids and
        unsigned frames cannot claim the link either (PX4 latches on any first datagram).
        With signing on, a correctly signed message (not one of PX4's unsigned allow-list,
        not a replay) moves the partner (``move``): the key is the authority, as it is for who
        may fly (a key holder restarting on a new port gets the link back); PX4 never moves it.
        """
        if self.client is None or (move and addr != self.client):
            self.client = self.remote = (addr[0], int(addr[1]))
            log.info("%s link: partner %s:%d", self.name, *self.client)
            return True
        if addr == self.client:
            return True
        self.other_senders += 1
        return False

    def default_interval(self, mid: int) -> float:
        spec = STREAMS[mid]
        hz = spec.onboard if self.mode == "onboard" else spec.normal
        return 1.0 / hz if hz > 0.0 else 0.0

    def set_default(self, mid: int, t: float) -> None:
        self.set_interval(mid, self.default_interval(mid), t)

    def set_interval(self, mid: int, interval: float, t: float) -> None:
        """Stream ``mid`` every ``interval`` s (0: off), on the grid ``k * interval`` of the
        simulation clock from the first grid point at or after ``t``: the instants a message
        is sent do not depend on when the rate was set (lockstep runs are reproducible)."""
        if not (interval > 0.0 and math.isfinite(interval) and t / interval < 2.0 ** 62):
            interval = 0.0  # off: no schedule could be computed for it
        self.intervals[mid] = interval
        if interval > 0.0:
            k = math.ceil(t / interval - 1e-9)
            self.next_k[mid] = k
            self.next_due[mid] = k * interval
            self.next_any = min(self.next_any, k * interval)
        else:
            self.next_due.pop(mid, None)
            self.next_k.pop(mid, None)

    def advance(self, mid: int, t: float) -> None:
        """Schedule the next ``mid`` after one was due at ``t``: the next grid point after ``t``."""
        interval = self.intervals[mid]
        k = self.next_k[mid] + 1
        if k * interval <= t:
            k = math.floor(t / interval + 1e-9) + 1
        self.next_k[mid] = k
        self.next_due[mid] = k * interval

    def refresh_next(self) -> None:
        self.next_any = min(self.next_due.values()) if self.next_due else math.inf

    def send(self, msg) -> None:
        """Queue a message (a pymavlink message, or ``(msg_id, fields)`` of a message in
        ``_FAST_OUT`` with the fields in ``<name>_encode`` order); :meth:`flush` sends the queue
        as one datagram.

        ``pack`` does not advance the MAVLink sequence number (``MAVLink.send`` would);
        clients estimate link loss from its gaps, so it is advanced here (the codec does it).
        """
        if type(msg) is tuple:
            if self.codec.available and self.mav.signing.secret_key is None:
                self.send_bytes(self.codec.encode_fields(msg[0], *msg[1]))
                return
            msg = mavlink.mavlink_map[msg[0]](*msg[1])
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.send_bytes(frame)

    def send_bytes(self, frame: bytes) -> None:
        """Send one packed MAVLink frame: at once (one frame per datagram), or, when
        :attr:`bundle` is on, queued until :meth:`flush` or until the datagram would exceed
        the MTU."""
        if not self.bundle:
            held = self._held
            if held is not None:
                held.append(frame)
            else:
                self._sendto(frame)
            self.sent += 1
            return
        if len(self._out) + len(frame) > MAX_DATAGRAM:
            self.flush()
        self._out += frame
        self.sent += 1

    def _sendto(self, frame: bytes) -> None:
        try:
            self.sock.sendto(frame, self.remote)
            self.datagrams += 1
        except OSError as exc:  # EAGAIN (buffer full), unreachable network: drop, as UDP does
            log.debug("%s: send failed: %s", self.name, exc)

    def hold(self) -> None:
        """Pack the frames of one telemetry instant first and send them together (:meth:`release`),
        each in its own datagram (unbundled, as PX4's ``Mavlink::send_finish`` per message).

        PX4's mavlink thread builds a message in a microsecond or two, so the datagrams of one
        instant (ATTITUDE_QUATERNION, LOCAL_POSITION_NED, ACTUATOR_OUTPUT_STATUS) leave it a few
        microseconds apart; this process takes tens of microseconds to pack each, and the client
        took the gaps for separate arrivals (a wake-up per datagram)."""
        if self._held is None:
            self._held = []

    def release(self) -> None:
        """Send the frames held since :meth:`hold`, in order, back to back."""
        held, self._held = self._held, None
        if held:
            for frame in held:
                self._sendto(frame)

    def flush(self) -> None:
        """Send the queued frames as one UDP datagram, as PX4's UDP transport does
        (``Mavlink::send_finish``): several MAVLink frames per datagram, below the MTU."""
        if not self._out:
            return
        try:
            self.sock.sendto(self._out, self.remote)
            self.datagrams += 1
        except OSError as exc:  # EAGAIN (buffer full), unreachable network: drop, as UDP does
            log.debug("%s: send failed: %s", self.name, exc)
        self._out = bytearray()

    def messages(self):
        """The messages waiting, ``(msg, addr)``, in arrival order: first those left in
        :attr:`pending`, then each datagram's as it is read. Messages read but not taken
        when the caller stops iterating stay in :attr:`pending` for the next call, and
        datagrams not read yet stay in the socket."""
        pending = self.pending
        while True:
            while pending:
                yield pending.popleft()
            got = self._read_datagram()
            if not got:
                return
            pending.extend(got)

    def _read_datagram(self):
        """The messages of the next datagram, ``[(msg, addr)]`` (empty if it held none that
        decodes), or None when nothing is waiting."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                continue  # an ICMP error reported on the socket: not a datagram
            except OSError as exc:
                log.debug("%s: recv failed: %s", self.name, exc)
                return None
            # The reply address moves to the sender only once a message of the datagram is
            # accepted (MockFCU._receive): garbage or refused frames cannot divert the telemetry.
            if len(data) > MAX_RX_DATAGRAM:  # PX4 reads at most 1600 bytes of a datagram
                self.drops["oversized"] += 1
                continue
            if self.fast_rx:
                msgs = self._fast_decode(data)
                if msgs is not None:
                    self.received += len(msgs)
                    return [(m, addr) for m in msgs]
            # each datagram is parsed on its own: a truncated frame must not swallow the
            # beginning of the next datagram
            p = self.parser
            p.buf = bytearray()
            p.buf_index = 0
            p.expected_length = 8  # HEADER_LEN_V1 + 2, pymavlink's initial value
            try:
                msgs = p.parse_buffer(data)
            except Exception as exc:  # pymavlink raises MAVError on malformed input
                log.debug("%s: bad datagram from %s: %s", self.name, addr, exc)
                self.drops["bad_data"] += 1
                continue
            for m in msgs or ():
                if m.get_type() == "BAD_DATA":
                    self.drops["bad_data"] += 1
                elif isinstance(m, mavlink.MAVLink_unknown):
                    # an id pymavlink has no definition of: its CRC cannot be checked (no
                    # CRC_EXTRA), so it is noise, not a message (PX4's parser drops it too)
                    self.drops["unknown_id"] += 1
                else:
                    self.received += 1
                    out.append((m, addr))
            if p.buf_len() > 0:  # a frame cut short at the end of the datagram: discarded
                self.drops["truncated"] += 1
            return out

    def _fast_decode(self, data: bytes):
        """The setpoints of a datagram holding only unsigned MAVLink 2 setpoint frames, as
        pymavlink message objects (what ``parse_buffer`` would return), or None (anything
        else: pymavlink parses it and counts what is wrong)."""
        frames = self.codec.decode_frames(data)
        if not frames:
            return None
        out = []
        seq0 = 0
        for mid, sysid, compid, vals in frames:
            if vals is None:
                return None
            cls, plan, starts = self._fast_cls[mid]
            args = []
            for j, n in plan:
                k = starts[j]
                args.append(list(vals[k:k + n]) if n else vals[k])
            m = cls(*args)
            m._header = mavlink.MAVLink_header(mid, 0, 0, 0, seq0, sysid, compid)
            out.append(m)
        return out

    def close(self) -> None:
        self.sock.close()


class MocapOut:
    """A motion-capture system watching the mock: the TRUE position (the simulator's state, no
    telemetry noise) as MAVLink ODOMETRY (MAV_FRAME_LOCAL_NED, MAV_ESTIMATOR_TYPE_VISION, what a
    lab's bridge sends PX4 and :class:`offboard.flight.mocap.MocapSource` reads) to one UDP
    address, every ``1 / rate`` s of vehicle time (``mock-fcu --mocap-out HOST:PORT``).

    Parameters
    ----------
    addr : (str, int)
        Where to send.
    rate : float
        Poses per second of vehicle time (1-1000).
    sysid : int
        Source system id (the vehicle's: the motion capture tracks it), component 197
        (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    """

    def __init__(self, addr: tuple, rate: float, sysid: int) -> None:
        if not (math.isfinite(rate) and 1.0 <= rate <= 1000.0):
            raise ValueError(f"mocap rate {rate!r}: expected 1-1000 Hz")
        self.addr = (str(addr[0]), int(addr[1]))
        self.period = 1.0 / rate
        self.next_t = 0.0
        self.sent = 0
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=197)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._nan21 = [math.nan] * 21

    def send(self, time_usec: int, t: float, p, v) -> None:
        """Send the pose ``p`` (m, NED) of vehicle time ``t`` (s) and schedule the next."""
        self.next_t = max(self.next_t + self.period, t - self.period) if self.sent else t + self.period
        nan = math.nan
        msg = mavlink.MAVLink_odometry_message(
            int(time_usec), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, p[0], p[1], p[2],
            [1.0, 0.0, 0.0, 0.0], nan, nan, nan, nan, nan, nan, self._nan21, self._nan21, 0,
            mavlink.MAV_ESTIMATOR_TYPE_VISION, 100)
        try:
            self.sock.sendto(msg.pack(self.mav), self.addr)
            self.sent += 1
        except OSError:
            pass  # nobody listening yet (ECONNREFUSED on the loopback): the next pose goes on

    def close(self) -> None:
        self.sock.close()


class MockFCU:
    """The mock flight controller: :class:`SimulatedPX4` behind two PX4-like MAVLink links.

    Parameters
    ----------
    config : Config
    airframe : Airframe, optional
        Overrides ``config.airframe`` (a path).
    """

    def __init__(self, config: Config, airframe: Airframe | None = None):
        self.cfg = config
        self.airframe = airframe if airframe is not None else load_airframe(config.airframe)
        defs = default_param_defs(self.airframe, saturation=config.saturation,
                                  integrator=config.integrator, noise=config.noise,
                                  sysid=config.sysid)
        self.params = ParamStore(defs, config.params)
        self.sysid = int(self.params["MAV_SYS_ID"])
        dt = 1.0 / float(config.physics_rate)
        div = max(1, int(round(config.physics_rate / config.control_rate)))
        self.sim = SimulatedPX4(self.airframe, self.params, seed=config.seed, dt=dt,
                                control_div=div, geo=GeoReference(*config.home))
        if config.initial_pose is not None:
            place_on_ground(self.sim, config.initial_pose)
        #: the setpoints' vehicle-time latency / jitter / loss (None: none)
        self.setpoint_link = None
        if config.setpoint_link is not None:
            from offboard.link.netem import SetpointLink

            self.setpoint_link = SetpointLink(self.sim, *config.setpoint_link, seed=int(config.seed or 0))
        self.dt = self.sim.dt
        api = Link("api", "onboard", config.bind, config.api_local_port,
                   (config.remote_host, config.api_port), self.sysid)
        try:
            gcs = Link("gcs", "normal", config.bind, config.gcs_local_port,
                       (config.remote_host, config.gcs_port), self.sysid)
        except OSError:
            api.sock.close()  # the API port is free again for the next try
            raise
        self.links = [api, gcs]
        #: the motion capture (Config.mocap_out): a plain UDP socket, the true pose as ODOMETRY
        self._mocap = None
        if config.mocap_out is not None:
            self._mocap = MocapOut(tuple(config.mocap_out), float(config.mocap_rate), self.sysid)
        bundle = config.bundle == "on" or (config.bundle == "auto" and config.lockstep)
        for link in self.links:
            link.bundle = bundle
        self.api = self.links[0]
        #: MAVLink 2 signing (None: off): PX4's policy, and our encoders sign (mock_fcu.signing)
        self.signing = SigningPolicy.from_file(config.signing_key) if config.signing_key else None
        if self.signing is not None:
            for i, link in enumerate(self.links):
                self.signing.setup_encoder(link.mav, link_id=i)
                link.fast_rx = False  # every frame goes through the verifier
        #: accepted-frame messages not acted on, by reason (the links count undecodable input)
        self.rx_drops = {"signing": 0, "wrong_target": 0, "handler_error": 0, "non_finite": 0,
                         "invalid": 0, "not_flying_client": 0}
        #: (sysid, compid) of the client whose command switched to OFFBOARD (None: nobody yet)
        self._offboard_owner: tuple[int, int] | None = None
        self._socks = [l.sock for l in self.links]
        self._link_of = {l.sock: l for l in self.links}
        self._stop = False
        self._snap = None
        self._snap_k = -1
        self._ping_seq = 0
        self._statustext_id = 0
        # lockstep
        self._ls_active = False
        self._answering = False  # a setpoint came since the last barrier timeout outside OFFBOARD
        #: lockstep suspended: the partner is gone (orphaned mock, for good) or has not answered
        #: for LOCKSTEP_GIVE_UP wall seconds (until its next setpoint); see _lockstep_on
        self._ls_fallback = False
        self._orphaned = False
        self._ls_silent_since: float | None = None  # wall time of the first timeout in a row
        self._barrier = False
        self._barrier_ms = -1
        self._barrier_wall = 0.0
        self._att_sent = False
        # statistics
        self.stats = {"steps": 0, "deadlines_missed": 0, "catchup_resets": 0,
                      "lockstep_timeouts": 0, "lockstep_barriers": 0, "lockstep_fallbacks": 0,
                      "tx_errors": 0, "rt_steps": 0}
        self._degraded_warned = False
        self._rt = {"wall": 0.0, "sim": 0.0, "win": (0.0, 0.0, 0.0, 0, 0)}
        self._load = 0.0
        self._late_hist = [0] * 41
        self._bat_used = 0.0
        self._bat_t = 0.0
        self._ftp_busy = False  # an FTP session is open on a link (FtpServer.busy)
        #: the geofence items and their transfers (PX4's mission manager for MISSION_TYPE_FENCE)
        self.fence = FenceTransfer()
        self.sim.fence_items = lambda: self.fence.items  # the navigator's geofence acts on them
        self._fence_busy = False
        self._fence_link: Link | None = None
        self._ftp_target: dict[str, tuple[int, int]] = {}  # per link: who a burst goes to
        self._rc_sent_t = -math.inf
        self._handlers = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "SET_ACTUATOR_CONTROL_TARGET": self._on_set_actuator_control_target,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_ACK": self._on_mission_ack,
            "TIMESYNC": self._on_timesync,
            "PING": self._on_ping,
            "FILE_TRANSFER_PROTOCOL": self._on_file_transfer_protocol,
            "MANUAL_CONTROL": self._on_manual_control,
            "RC_CHANNELS_OVERRIDE": self._on_rc_channels_override,
        }
        # MAVLink FTP: one server per link over one root, as PX4 has one MavlinkFTP per
        # instance; made at the first request (_ftp_servers), so a mock nobody asks leaves no folder
        self._ftp_tmp: str | None = None
        self._ftp: dict[str, FtpServer] = {}
        self._builders = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._msg_heartbeat,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position_ned,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position_int,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw_int,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._msg_battery_status,
            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: self._msg_highres_imu,
            mavlink.MAVLINK_MSG_ID_ODOMETRY: self._msg_odometry,
            mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._msg_servo_output_raw,
            mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._msg_actuator_output_status,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._msg_attitude_target,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._msg_vfr_hud,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: self._msg_altitude,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._msg_gps_global_origin,
            mavlink.MAVLINK_MSG_ID_PING: self._msg_ping,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._msg_timesync,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._msg_system_time,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
            mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self._msg_estimator_status,
            mavlink.MAVLINK_MSG_ID_VIBRATION: self._msg_vibration,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._msg_position_target_local_ned,
            mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: self._msg_scaled_pressure,
            mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: self._msg_distance_sensor,
            mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: self._msg_mission_current,
            mavlink.MAVLINK_MSG_ID_RC_CHANNELS: self._msg_rc_channels,
            mavlink.MAVLINK_MSG_ID_SCALED_IMU: self._msg_scaled_imu,
            mavlink.MAVLINK_MSG_ID_FLIGHT_INFORMATION: self._msg_flight_information,
            mavlink.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION: self._msg_open_drone_id_location,
            mavlink.MAVLINK_MSG_ID_OPEN_DRONE_ID_SYSTEM: self._msg_open_drone_id_system,
        }

    # ================================================================== lifecycle
    @property
    def ports(self) -> dict:
        """Bound and remote ports (what ``--ready-file`` writes)."""
        return {"api_local_port": self.api.local_port, "gcs_local_port": self.links[1].local_port,
                "api_port": self.api.remote[1], "gcs_port": self.links[1].remote[1],
                "sysid": self.sysid, "pid": os.getpid()}

    def rx_drop_counts(self) -> dict:
        """Incoming data dropped so far, by reason: the links' (``oversized``, ``bad_data``,
        ``truncated``) summed, and the dispatcher's (``signing``, ``wrong_target``, ``handler_error``,
        ``non_finite``)."""
        out = {k: sum(l.drops[k] for l in self.links) for k in self.links[0].drops}
        out.update(self.rx_drops)
        return out

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop = True

    def close(self) -> None:
        for l in self.links:
            l.close()
        for f in self._ftp.values():
            f.close()
        if self._ftp_tmp is not None:
            shutil.rmtree(self._ftp_tmp, ignore_errors=True)
            self._ftp_tmp = None
        if self._mocap is not None:
            self._mocap.close()

    def _write_ready(self) -> None:
        path = self.cfg.ready_file
        if not path:
            return
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as fh:
            json.dump(self.ports, fh)
        os.replace(tmp, path)

    def _realtime_summary(self) -> dict:
        """The real-time health fields of the stats file (for the client's summary):
        ``missed_deadline_frac`` (missed / real-time physics steps), ``speed_asked``
        (``--speed``), ``speed_achieved`` (vehicle seconds per wall second over the real-time
        stretches; null if they lasted < 0.2 s, e.g. a lockstep run), ``realtime_wall_s``,
        ``degraded`` (missed fraction > 1 % or speed reached < 0.9 x asked over >= 1 s)."""
        rt = self._rt
        frac, speed, degraded = self._realtime_health(rt["wall"], rt["sim"], self.stats["rt_steps"],
                                                      self.stats["deadlines_missed"])
        return {"missed_deadline_frac": frac, "speed_asked": float(self.cfg.speed),
                "speed_achieved": speed if rt["wall"] >= 0.2 and math.isfinite(speed) else None,
                "realtime_wall_s": rt["wall"], "degraded": bool(degraded or self._degraded_warned)}

    def _write_stats(self, wall: float, cpu: float) -> None:
        s = dict(self.stats)
        h, n = self._late_hist, sum(self._late_hist)
        p99 = next((0.25 * (i + 1) for i in range(41) if sum(h[:i + 1]) >= 0.99 * n), math.nan) if n else math.nan
        s.update(lateness_p99_ms=p99, lateness_hist_quarter_ms=h,
                 sim_time=self.sim.t, wall_time=wall, cpu_time=cpu,
                 cpu_fraction=cpu / wall if wall > 0 else math.nan,
                 deadline_miss_fraction=s["deadlines_missed"] / s["steps"] if s["steps"] else 0.0,
                 realtime_factor=self.sim.t / wall if wall > 0 else math.nan,
                 messages_sent=sum(l.sent for l in self.links),
                 datagrams_sent=sum(l.datagrams for l in self.links),
                 messages_received=sum(l.received for l in self.links),
                 rx_drops=self.rx_drop_counts(),
                 **self._realtime_summary(),
                 nonfinite_guards=self.sim.nonfinite_guards,
                 partners={l.name: (f"{l.client[0]}:{l.client[1]}" if l.client else None) for l in self.links},
                 other_senders=sum(l.other_senders for l in self.links),
                 signing=dict(self.signing.counts) if self.signing is not None else None)
        log.info("stats: %s", json.dumps(s))
        if self.cfg.stats_file:
            Path(self.cfg.stats_file).write_text(json.dumps(s, indent=1))

    # ================================================================== main loop
    def run(self) -> int:
        """Serve until :meth:`stop` or ``duration`` simulated seconds; returns the exit code."""
        cfg = self.cfg
        self._write_ready()
        log.info("mock FCU sysid %d: API link %d -> %s:%d, GCS link %d -> %s:%d%s",
                 self.sysid, self.api.local_port, *self.api.remote, self.links[1].local_port,
                 *self.links[1].remote, " (lockstep)" if cfg.lockstep else "")
        gc.collect()
        gc.freeze()  # the long-lived objects: fewer, shorter collections in the loop
        wall0 = time.perf_counter()
        cpu0 = time.process_time()
        self._anchor = (wall0, self.sim.t)
        self._busy = 0.0
        self._load_mark = (wall0, 0.0)
        ready = self._socks
        try:
            parent = cfg.parent_pid
            next_check = wall0
            orphaned = None
            rt = self._rt = {"wall": 0.0, "sim": 0.0, "win": (wall0, 0.0, 0.0, 0, 0)}
            prev = (wall0, self.sim.t)
            next_health = wall0 + 1.0
            while not self._stop and not self._done():
                t_iter = time.perf_counter()
                if not self._ls_active:  # real-time (times --speed) stretches: the speed reached
                    rt["wall"] += t_iter - prev[0]
                    rt["sim"] += self.sim.t - prev[1]
                prev = (t_iter, self.sim.t)
                if t_iter >= next_health:
                    next_health = t_iter + 1.0
                    self._check_realtime(t_iter)
                if parent is not None and t_iter >= next_check:
                    next_check = t_iter + 0.5
                    if orphaned is None and os.getppid() != parent:
                        orphaned = t_iter
                        # no partner to wait for any more: real time from now on, so that the
                        # failsafe lands the vehicle within the grace
                        self._orphaned = self._ls_fallback = True
                        log.warning("parent process %d is gone: the vehicle flies its failsafe, the "
                                    "mock exits in %g s", parent, cfg.orphan_grace)
                    if orphaned is not None and t_iter - orphaned >= cfg.orphan_grace:
                        break
                if ready or self._pending():
                    self._receive(ready)
                ls = self._lockstep_on()
                if ls != self._ls_active:
                    self._ls_active = ls
                    self._barrier = False
                    self._anchor = (time.perf_counter(), self.sim.t)
                ready = self._lockstep_iteration(t_iter) if ls else self._realtime_iteration(t_iter)
        finally:
            for link in self.links:
                link.flush()
            wall = time.perf_counter() - wall0
            cpu = time.process_time() - cpu0
            gc.unfreeze()
            rt = self._rt
            frac, speed, degraded = self._realtime_health(rt["wall"], rt["sim"], self.stats["rt_steps"],
                                                          self.stats["deadlines_missed"])
            if degraded and not self._degraded_warned:  # a run too short for the live check
                self._warn_degraded(frac, speed)
            self._write_stats(wall, cpu)
        return 0

    #: real time counts as degraded above this fraction of missed physics deadlines ...
    DEGRADED_MISSED = 0.01
    #: ... or below this fraction of the --speed asked (vehicle time / wall time)
    DEGRADED_SPEED = 0.9

    def _realtime_health(self, wall: float, sim: float, steps: int, missed: int) -> tuple:
        """(missed fraction, speed reached, degraded) of a real-time stretch."""
        frac = missed / steps if steps else 0.0
        speed = sim / wall if wall > 0 else math.nan
        degraded = frac > self.DEGRADED_MISSED or (
            wall >= 1.0 and math.isfinite(speed) and speed < self.DEGRADED_SPEED * float(self.cfg.speed))
        return frac, speed, degraded

    def _check_realtime(self, now: float) -> None:
        """Once a second: warn (once, one line on stderr) when the last second of real time
        missed more than 1 % of its physics deadlines or ran below 0.9 of ``--speed``."""
        rt = self._rt
        w0, rw0, rs0, st0, mi0 = rt["win"]
        steps, missed = self.stats["rt_steps"], self.stats["deadlines_missed"]
        rt["win"] = (now, rt["wall"], rt["sim"], steps, missed)
        dwall = rt["wall"] - rw0
        if dwall < 0.5 * (now - w0) or steps - st0 < 100 or self._degraded_warned:
            return  # mostly lockstep (or nothing run): real time is not what decides the pace
        frac, speed, degraded = self._realtime_health(dwall, rt["sim"] - rs0, steps - st0, missed - mi0)
        if degraded:
            self._warn_degraded(frac, speed)

    def _warn_degraded(self, frac: float, speed: float) -> None:
        """The one warning line (stderr, through the log, or printed if warnings are off)."""
        self._degraded_warned = True
        msg = (f"real time degraded: {100 * frac:.1f} % of the physics deadlines missed, "
               f"{speed:.2f}x reached of {float(self.cfg.speed):g}x asked (machine too loaded or "
               f"--speed too high; the stats file says degraded)")
        if log.isEnabledFor(logging.WARNING):
            log.warning("%s", msg)
        else:
            print(f"mock-fcu: WARNING {msg}", file=sys.stderr, flush=True)

    def _done(self) -> bool:
        d = self.cfg.duration
        return d is not None and self.sim.t >= d - 1e-9

    def _lockstep_iteration(self, t_iter: float):
        """Wait at the barrier for the answer (or the timeout), else step up to the next
        attitude message; returns the sockets ready to read."""
        cfg = self.cfg
        if self._barrier:
            waited = time.perf_counter() - self._barrier_wall
            if waited < cfg.lockstep_timeout:
                self._busy += time.perf_counter() - t_iter
                # the replies to what the client sent in its turn (COMMAND_ACK, PARAM_VALUE, ...)
                # go out with the next state, as PX4's mavlink module sends them in its next
                # cycle in lockstep SITL: the client then always sees an ack together with the
                # state of the instant it took effect, never alone before it (which would let
                # the order of the two in the client, and so the run, depend on timing)
                return self._wait(cfg.lockstep_timeout - waited, hold_api=True)
            self.stats["lockstep_timeouts"] += 1
            self._barrier = False
            now = time.perf_counter()
            if self._ls_silent_since is None:
                self._ls_silent_since = now - waited
            if not self._ls_fallback and now - self._ls_silent_since >= LOCKSTEP_GIVE_UP:
                # PX4 SITL without its lockstep partner would stall for good; the mock runs on in
                # real time, so that the offboard-loss failsafe (COM_OBL_RC_ACT) flies
                self._ls_fallback = True
                self.stats["lockstep_fallbacks"] += 1
                log.warning("lockstep: no answer for %.1f s: running in real time until the client "
                            "answers again (the offboard-loss failsafe flies)", now - self._ls_silent_since)
            log.info("lockstep: no answer to the state of t = %d ms within %g s (%s)", self._barrier_ms,
                     cfg.lockstep_timeout, self.sim.commander.nav_state.name)
            if not self.sim.in_offboard:
                self._answering = False  # not answered: real time until the next setpoint
        n = 0
        sim = self.sim
        while not self._barrier and n < 1000 and self._lockstep_on() and not self._done():
            # the steps that end before the next telemetry instant emit nothing: one call
            quiet = self._quiet_steps(1000 - n)
            if quiet > 0:
                done = sim.step_many(quiet)
                self.stats["steps"] += done
                n += done
                if sim.commander.has_statustexts:
                    self._flush_texts()
                continue
            self._step()
            n += 1
        self._busy += time.perf_counter() - t_iter
        # send the state and wait for the answer; select returns as soon as it is there
        return self._wait(cfg.lockstep_timeout if self._barrier else 0.0)

    def _lockstep_on(self) -> bool:
        """Lockstep applies now: ``--lockstep``, and in OFFBOARD or while the client answers
        the states with setpoints (from its first setpoint until a barrier times out)."""
        return self.cfg.lockstep and not self._ls_fallback and (self._answering or self.sim.in_offboard)

    def _quiet_steps(self, limit: int, mocap: bool = False) -> int:
        """Physics steps (<= ``limit``) that surely end before any stream is due and before
        ``duration``: the step ending just before a due time is left to :meth:`_step`.
        ``mocap``: also before the motion-capture output is due (real time; in lockstep it goes
        out with the telemetry instants, as it always has)."""
        sim = self.sim
        t = sim.t
        nxt = min(link.next_any for link in self.links)
        if mocap and self._mocap is not None:
            nxt = min(nxt, self._mocap.next_t)
        if self.cfg.duration is not None:
            nxt = min(nxt, self.cfg.duration)
        if nxt == math.inf:
            return limit
        # floor of the steps left (4 ms / 1 ms is 3.9999...: the 1e-6 keeps it 4), minus the last
        return max(0, min(limit, int((nxt - t) / sim.dt + 1e-6) - 1))

    def _realtime_iteration(self, t_iter: float):
        """Compute the next batch when the lead over the wall clock has dropped to the slack,
        count late steps, then sleep until the lead drops to the slack again."""
        cfg = self.cfg
        dt = self.dt
        speed = float(cfg.speed)
        slack_t = max(int(cfg.slack), 0) * dt
        lead_hi = (max(int(cfg.batch), 1) + max(int(cfg.slack), 0)) * dt
        anchor_wall, anchor_sim = self._anchor
        now = time.perf_counter()
        target = anchor_sim + (now - anchor_wall) * speed  # the wall clock, in sim time
        if self.sim.t - target <= slack_t + 1e-12:
            n = 0
            sim = self.sim
            # the steps of the batch that emit nothing go in one call, as in lockstep (3 of 4 at
            # 250 Hz telemetry): the same steps in the same order, the setpoints read between
            # batches as before; not while FTP / the fence protocol are served per step
            quiet_ok = not (self._ftp_busy or self._fence_busy or self._lockstep_on())
            while sim.t < target + lead_hi - 0.5 * dt and n < cfg.max_burst:
                if quiet_ok:
                    left = int(math.ceil((target + lead_hi - 0.5 * dt - sim.t) / dt - 1e-9))
                    quiet = self._quiet_steps(min(left, cfg.max_burst - n), mocap=True)
                    if quiet > 0:
                        t_first = sim.t
                        done = sim.step_many(quiet)
                        n += done
                        self.stats["steps"] += done
                        self.stats["rt_steps"] += done
                        now = time.perf_counter()
                        for j in range(1, done + 1):
                            self._count_late(now - (anchor_wall + (t_first + j * dt - anchor_sim) / speed), dt / speed)
                        if sim.commander.has_statustexts:
                            self._flush_texts()
                        continue
                due = anchor_wall + (self.sim.t + dt - anchor_sim) / speed
                self._step()
                n += 1
                self.stats["rt_steps"] += 1
                self._count_late(time.perf_counter() - due, dt / speed)
                if self._lockstep_on():
                    break
                if self._att_sent and self.sim.t >= target + slack_t + dt - 1e-12:
                    break  # end the batch with the state the client answers
        now = time.perf_counter()
        if anchor_sim + (now - anchor_wall) * speed - self.sim.t > max(cfg.max_burst * dt, 0.1):
            # too far behind: drop the backlog rather than run in ever longer bursts
            self.stats["catchup_resets"] += 1
            anchor_wall, anchor_sim = self._anchor = (now, self.sim.t)
        self._busy += now - t_iter
        t0, busy0 = self._load_mark
        if now - t0 >= 1.0:
            self._load = (self._busy - busy0) / (now - t0)
            self._load_mark = (now, self._busy)
        return self._wait(anchor_wall + (self.sim.t - slack_t - anchor_sim) / speed - now)

    def _count_late(self, late: float, period: float) -> None:
        """Count one physics step computed ``late`` s after its wall-clock deadline (negative:
        ahead of it): a missed deadline beyond one ``period`` (s of wall time a step), and its
        0.25 ms bin of the lateness histogram (the last bin: 10 ms and more)."""
        if late > period:
            self.stats["deadlines_missed"] += 1
        b = int(late * 4000.0)  # 0.25 ms bins
        self._late_hist[b if 0 <= b < 40 else (0 if b < 0 else 40)] += 1

    def _pending(self) -> bool:
        """Messages read but not handled yet (the client's next turn, see :meth:`_receive`)."""
        links = self.links
        return bool(links[0].pending or links[1].pending)

    def _wait(self, timeout: float, hold_api: bool = False):
        """Send what is queued (on the API link only if not ``hold_api``), then wait up to
        ``timeout`` s for datagrams; the ready sockets (at once if messages are pending)."""
        api = self.api
        for link in self.links:
            if not (hold_api and link is api):
                link.flush()
        if self._pending():
            timeout = 0.0
        spin = self.cfg.lockstep_spin
        if self._barrier and spin > 0.0 and timeout > 0.0:
            # poll for the answer before sleeping: saves the wake-up of a sleeping process
            # (tens of us on a VM) per step; each poll yields the core to anyone waiting for it.
            # When the spin runs out, sleep in select for the rest of the timeout: returning
            # empty-handed made the caller spin again, a busy wait for as long as the client
            # took (83-94 % of a core behind an 8 ms relay, docs/suite_speed.md)
            t0 = time.perf_counter()
            end = t0 + min(spin, timeout)
            socks = self._socks
            while True:
                r = select.select(socks, [], [], 0.0)[0]
                if r:
                    return r
                now = time.perf_counter()
                if now > end:
                    break
                os.sched_yield()
            timeout -= now - t0
        return select.select(self._socks, [], [], timeout if timeout > 0.0 else 0.0)[0]

    def _step(self) -> None:
        """One physics step and the telemetry due at its end time."""
        self._att_sent = False
        self.sim.step()
        self.stats["steps"] += 1
        self._emit()
        if self._ftp_busy:
            self._ftp_service()
        if self._fence_busy:
            self._fence_service()
        if self.sim.commander.has_statustexts:
            self._flush_texts()

    # ================================================================== telemetry
    def _snapshot(self):
        k = self.sim.steps
        if self._snap_k != k:
            self._snap = self.sim.snapshot()
            self._snap_k = k
        return self._snap

    def _emit(self) -> None:
        t = self.sim.t + 1e-9
        mc = self._mocap
        if mc is not None and t >= mc.next_t:
            # before the telemetry of this instant: in lockstep the client has the pose when the
            # state that answers it arrives (one datagram ahead on the loopback)
            mr = self.sim.mr
            mc.send(self.sim.time_usec, t, mr.position, mr.velocity)
        api = self.api
        builders = self._builders
        for link in self.links:
            if t < link.next_any:
                continue
            link.hold()
            try:
                self._emit_link(link, t, api, builders)
            finally:
                link.release()
            link.refresh_next()

    def _emit_link(self, link, t: float, api, builders) -> None:
        """The messages of ``link`` due at ``t`` (held: :meth:`Link.hold`)."""
        barrier_id = None
        for mid in [mid for mid, due in link.next_due.items() if due <= t]:
            try:
                msg = builders[mid](None if mid in _NO_SNAPSHOT else self._snapshot())
                if msg is not None:
                    link.send(msg)
            except (struct.error, ValueError, OverflowError, TypeError) as exc:
                # a value the message cannot carry (e.g. an int32 field): that message is
                # skipped and counted, the vehicle and the other streams go on
                self.stats["tx_errors"] += 1
                log.debug("%s: cannot send message %d: %s", link.name, mid, exc)
                msg = None
            if msg is not None:
                if link is api:
                    if barrier_id is None:
                        barrier_id = self._barrier_id()
                    if mid == barrier_id:
                        self._att_sent = True
                        if self._ls_active:
                            self._barrier = True
                            self._barrier_ms = self.sim.time_boot_ms
                            self._barrier_wall = time.perf_counter()
                            self.stats["lockstep_barriers"] += 1
            link.advance(mid, t)

    def _barrier_id(self) -> int:
        iv = self.api.intervals
        if iv.get(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 0.0) > 0.0:
            return mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
        return mavlink.MAVLINK_MSG_ID_ATTITUDE

    def _send_all(self, msg) -> None:
        for l in self.links:
            l.send(msg)

    def _flush_texts(self) -> None:
        for sev, text in self.sim.commander.pop_statustexts():
            self.statustext(int(sev), text)

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link (chunked above 50 characters, as MAVLink 2 allows)."""
        log.info("STATUSTEXT %d: %s", severity, text)
        data = text.encode("utf-8", "replace")
        if len(data) <= 50:
            self._send_all(self.api.mav.statustext_encode(severity, data))
            return
        self._statustext_id = (self._statustext_id % 0xFFFF) + 1
        for seq, i in enumerate(range(0, len(data), 50)):
            self._send_all(self.api.mav.statustext_encode(severity, data[i:i + 50],
                                                          self._statustext_id, seq))

    # --- message builders (snapshot -> MAVLink message, or None when not available) ---
    def _msg_heartbeat(self, s):
        base, custom, status = self.sim.commander.heartbeat()
        return self.api.mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                             base, custom, status)

    def _msg_attitude(self, s):
        r, p, y = s.euler
        w = s.w
        return (_ID_ATT, (self.sim.time_boot_ms, r, p, y, w[0], w[1], w[2]))

    def _msg_attitude_quaternion(self, s):
        q, w = s.q, s.w
        return (_ID_AQ, (self.sim.time_boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], _ZERO4))

    def _msg_local_position_ned(self, s):
        p, v = s.p, s.v
        return (_ID_LPOS, (self.sim.time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2]))

    def _gps_ok(self) -> bool:
        return int(self.params["SIM_GPS_FAIL"]) == 0

    def _heading_cdeg(self, s) -> int:
        return int(round(math.degrees(s.euler[2]) * 100.0)) % 36000

    def _msg_global_position_int(self, s):
        if not self._gps_ok():
            return None
        p, v = s.p, s.v
        lat, lon, alt = self.sim.geo.to_global(float(p[0]), float(p[1]), float(p[2]))
        rel = self.sim.home[2] - float(p[2])
        return (_ID_GPI, (
            self.sim.time_boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)),
            int(round(alt * 1000.0)), int(round(rel * 1000.0)),
            int(round(v[0] * 100.0)), int(round(v[1] * 100.0)), int(round(v[2] * 100.0)),
            self._heading_cdeg(s)))

    def _msg_gps_raw_int(self, s):
        if not self._gps_ok():
            return self.api.mav.gps_raw_int_encode(self.sim.time_usec, mavlink.GPS_FIX_TYPE_NO_GPS,
                                                   0, 0, 0, 65535, 65535, 65535, 65535, 0)
        p, v = s.p, s.v
        lat, lon, alt = self.sim.geo.to_global(float(p[0]), float(p[1]), float(p[2]))
        gs = math.hypot(float(v[0]), float(v[1]))
        cog = int(round(math.degrees(math.atan2(float(v[1]), float(v[0]))) * 100.0)) % 36000 if gs > 0.1 else 0
        return self.api.mav.gps_raw_int_encode(
            self.sim.time_usec, mavlink.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
            int(round(lon * 1e7)), int(round(alt * 1000.0)), 70, 100, int(round(gs * 100.0)),
            cog, 10, int(round(alt * 1000.0)), 500, 800, 300, 0, 0)

    def sys_status_bits(self) -> tuple[int, int, int]:
        """(present, enabled, health) as PX4's SYS_STATUS stream builds them (SITL, no RC).

        Genuine PX4 SITL SIH (main 02e73e3b) without RC, ready to arm: present 0x200402f
        (gyro, accel, mag, baro, GPS, xy position, battery), enabled 0x201402f (the same and
        the RC receiver), health 0x1320c83f (every component but the RC receiver, and
        MAV_SYS_STATUS_PREARM_CHECK): the RC receiver is enabled and unhealthy, as PX4 is
        without RC (``COM_RC_IN_MODE`` does not clear it), and the prearm bit says whether
        PX4 would arm. A client must follow the prearm bit, not "every enabled sensor
        healthy".
        """
        present = S_GYRO | S_ACCEL | S_MAG | S_BARO | S_GPS | S_XY_POS | S_BATTERY
        bad = 0
        fail = int(self.params["SIM_FAIL_ARM"])
        if fail in _FAIL_ARM_COMPONENT:
            bad |= _COMPONENTS[_FAIL_ARM_COMPONENT[fail]]
        if not self._gps_ok():
            bad |= S_GPS
        health = _ALL_COMPONENTS & ~bad & ~S_RC
        enabled = present | S_RC | bad
        cmd = self.sim.commander
        if cmd.manual_control_ok:
            # rcAndDataLinkCheck: a valid manual control (joystick or RC) makes the
            # remote_control health component present (and healthy)
            present |= S_RC
            health |= S_RC
        if not cmd.arming_failures(self.sim.t):
            health |= S_PREARM
        return present, enabled, health

    def _battery(self, s):
        """A simple battery: 4S LiPo, 1 % per minute armed, never below 50 % (PX4 SITL's
        SIM_BAT_MIN_PCT); cell voltage linear 3.6-4.2 V in the charge; current 0.4 A idle plus
        10 A at full thrust. Returns (remaining 0..1, cell voltage V, current A)."""
        if self.sim.commander.armed:
            self._bat_used += (self.sim.t - self._bat_t) / 6000.0
        self._bat_t = self.sim.t
        remaining = max(0.5, 1.0 - self._bat_used)
        cell = 3.6 + 0.6 * remaining
        current = 0.4 + 10.0 * sum(s.rotor_frac) / 4.0 if s.armed else 0.4
        return remaining, cell, current

    def _msg_sys_status(self, s):
        present, enabled, health = self.sys_status_bits()
        remaining, cell, current = self._battery(s)
        return self.api.mav.sys_status_encode(
            present, enabled, health, int(min(self._load, 1.0) * 1000), int(cell * 4 * 1000),
            int(current * 100), int(math.ceil(remaining * 100)), 0, 0, 0, 0, 0, 0)

    def _msg_extended_sys_state(self, s):
        # PX4 (streams/EXTENDED_SYS_STATE.hpp) sets vtol_state only on a VTOL: UNDEFINED (0) for a multicopter
        return self.api.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, s.landed_state)

    def _msg_home_position(self, s):
        hx, hy, hz = self.sim.home
        lat, lon, alt = self.sim.geo.to_global(hx, hy, hz)
        return self.api.mav.home_position_encode(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000.0)),
            hx, hy, hz, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.sim.time_usec)

    def _msg_battery_status(self, s):
        remaining, cell, current = self._battery(s)
        mv = int(cell * 1000)
        return self.api.mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
            [mv] * 4 + [65535] * 6, int(current * 100), int(self._bat_used * 5000.0), -1,
            int(math.ceil(remaining * 100)), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK)

    def _msg_highres_imu(self, s):
        a, w, R = s.accel, s.w, s.R
        mag = [R[0][i] * _MAG_NED[0] + R[1][i] * _MAG_NED[1] + R[2][i] * _MAG_NED[2] for i in range(3)]
        alt = self.sim.geo.alt - float(s.p[2])
        press = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return (_ID_HRIMU, (
            self.sim.time_usec, float(a[0]), float(a[1]), float(a[2]),
            float(w[0]), float(w[1]), float(w[2]), mag[0], mag[1], mag[2],
            press, 0.0, alt, 15.0 - 0.0065 * alt, 0x1BFF, 0))

    def _msg_odometry(self, s):
        """PX4's ODOMETRY of the EKF output: pose in MAV_FRAME_LOCAL_NED, velocity in
        MAV_FRAME_LOCAL_NED (EKF2 publishes VELOCITY_FRAME_NED), covariances NaN except the
        variances (the noise levels squared), estimator type AUTOPILOT."""
        p, v, q, w = s.p, s.v, s.q, s.w
        ns = self.airframe.noise
        nan = math.nan
        pose = [nan] * 21
        vel = [nan] * 21
        for j in (0, 6, 11):
            pose[j] = ns.position ** 2
            vel[j] = ns.velocity ** 2
        for j in (15, 18, 20):
            pose[j] = ns.attitude ** 2
        return (_ID_ODOM, (
            self.sim.time_usec, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED,
            p[0], p[1], p[2], q, v[0], v[1], v[2], w[0], w[1], w[2],
            pose, vel, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 0))

    @staticmethod
    def pwm_outputs(s) -> list[int]:
        """The 16 main outputs as PX4 SITL reports them (SERVO_OUTPUT_RAW), microseconds.

        Genuine PX4 SITL SIH (``PWMSim``, PWM_MAIN_MIN / MAX 1000 / 2000, disarmed 900)
        reports all 16 channels: 900 on every channel while disarmed, and armed
        ``1000 + 1000 u`` on the four motors (SIH's rotor thrust is ``T_MAX u``, so ``u`` is
        the thrust fraction) and 900 on the unused twelve (seen: 900 x 16 disarmed, 1000 x 4
        armed at zero thrust, 1702-1797 at a 0.75 collective).
        """
        if not s.armed:
            return [900] * 16
        return [int(1000.5 + 1000.0 * min(max(f, 0.0), 1.0)) for f in s.rotor_frac] + [900] * 12

    def _msg_servo_output_raw(self, s):
        return self.api.mav.servo_output_raw_encode(self.sim.time_usec & 0xFFFFFFFF, 0,
                                                    *self.pwm_outputs(s))

    def _msg_actuator_output_status(self, s):
        """What genuine PX4 SITL sends (streams/ACTUATOR_OUTPUT_STATUS.hpp of actuator_outputs):
        ``active`` 16 and the PWM values of :meth:`pwm_outputs` (900 disarmed, 1000 + 1000 u
        armed on the motors), then zeros; a client normalises them with PWM_MAIN_MIN / MAX.

        ``time_usec`` is, as PX4's ``act.timestamp``, the time the outputs were computed and
        began to act: the start of the physics step that applied them (one ``dt`` before the
        snapshot's instant), not the instant of the message. A client lines the outputs up with
        the rate by it (``offboard identify``: the log's ``motors_age_ms``), not by arrival: PX4
        streams them after or before the attitude of the same instant, in no fixed order."""
        sim = self.sim
        t_us = max(0, sim.time_usec - int(round(sim.dt * 1e6)))
        if not s.armed:
            return (_ID_AOS, (t_us, 16, _AOS_DISARMED))
        # the same values as pwm_outputs, built for the 250 Hz stream a flying client asks for
        # (through FrameCodec: 6 us a frame against pymavlink's 26 us for its 32 floats, issue 16)
        return (_ID_AOS, (t_us, 16,
                          [float(int(1000.5 + 1000.0 * (0.0 if f < 0.0 else 1.0 if f > 1.0 else f)))
                           for f in s.rotor_frac] + _AOS_ARMED_TAIL))

    def _msg_attitude_target(self, s):
        rate_only = self.sim.in_offboard and self.sim.commander.offboard_kind in ("body_rate", "actuator")
        return self.api.mav.attitude_target_encode(
            self.sim.time_boot_ms, mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE if rate_only else 0,
            [float(x) for x in s.q_sp], *s.rate_sp, s.thrust_sp)

    def _msg_vfr_hud(self, s):
        v, wind = s.v, s.wind
        air = math.sqrt(sum((float(v[i]) - float(wind[i])) ** 2 for i in range(3)))
        alt = self.sim.geo.alt - float(s.p[2])
        return self.api.mav.vfr_hud_encode(air, math.hypot(float(v[0]), float(v[1])),
                                           self._heading_cdeg(s) // 100,
                                           int(round(min(max(s.thrust_sp, 0.0), 1.0) * 100)),
                                           alt, -float(v[2]))

    def _msg_altitude(self, s):
        z = float(s.p[2])
        amsl = self.sim.geo.alt - z
        return self.api.mav.altitude_encode(self.sim.time_usec, amsl, amsl, -z,
                                            self.sim.home[2] - z, math.nan, math.nan)

    def _msg_gps_global_origin(self, s):
        g = self.sim.geo
        return self.api.mav.gps_global_origin_encode(int(round(g.lat * 1e7)), int(round(g.lon * 1e7)),
                                                     int(round(g.alt * 1000.0)), self.sim.time_usec)

    def _msg_ping(self, s):
        self._ping_seq = (self._ping_seq + 1) & 0xFFFFFFFF
        return self.api.mav.ping_encode(self.sim.time_usec, self._ping_seq, 0, 0)

    def _msg_timesync(self, s):
        return self.api.mav.timesync_encode(0, self.sim.time_usec * 1000)

    def _msg_system_time(self, s):
        return self.api.mav.system_time_encode(int(time.time() * 1e6), self.sim.time_boot_ms)

    def _msg_estimator_status(self, s):
        """EKF2's health (streams/ESTIMATOR_STATUS.hpp) as PX4 SITL sends it on the ground once
        GPS is fused: flags 447 (ATTITUDE, VEL_HORIZ, VEL_VERT, POS_HORIZ_REL, POS_HORIZ_ABS,
        POS_VERT_ABS, CONST_POS_MODE, PRED_POS_HORIZ_REL; 431, without POS_HORIZ_ABS, in the
        first seconds after boot); the mock's estimate is the truth: innovation test ratios
        0, accuracies the noise levels."""
        ns = self.airframe.noise
        acc = ns.position if self.sim.mr.noise else 0.0
        return self.api.mav.estimator_status_encode(self.sim.time_usec, 447, 0.0, 0.0, 0.0, 0.0,
                                                    math.nan, math.nan, acc, acc)

    def _msg_vibration(self, s):
        """streams/VIBRATION.hpp: accelerometer vibration metrics (m/s^2) and clip counts; the
        mock's IMU has no vibration (0), no clipping."""
        return self.api.mav.vibration_encode(self.sim.time_usec, 0.0, 0.0, 0.0, 0, 0, 0)

    def _msg_position_target_local_ned(self, s):
        """PX4's ``vehicle_local_position_setpoint`` (:meth:`SimulatedPX4.position_target`);
        not sent while no position controller runs, as PX4 publishes none then."""
        tgt = self.sim.position_target()
        if tgt is None:
            return None
        (x, y, z), (vx, vy, vz), (ax, ay, az), yaw, yr = tgt
        mask = 0
        for bit, val in ((1, x), (2, y), (4, z), (8, vx), (16, vy), (32, vz), (64, ax), (128, ay), (256, az),
                         (1024, yaw), (2048, yr)):
            if not math.isfinite(val):
                mask |= bit
        return self.api.mav.position_target_local_ned_encode(
            self.sim.time_boot_ms, mavlink.MAV_FRAME_LOCAL_NED, mask, x, y, z, vx, vy, vz, ax, ay, az, yaw, yr)

    def _msg_scaled_pressure(self, s):
        """The barometer as HIGHRES_IMU's (ISA), hPa and cdegC (PX4 SITL: 955.8 hPa, 1182 at
        its 488 m home)."""
        alt = self.sim.geo.alt - float(s.p[2])
        press = 1013.25 * (1.0 - 2.25577e-5 * alt) ** 5.25588
        return self.api.mav.scaled_pressure_encode(self.sim.time_boot_ms, press, 0.0,
                                                   int(round(100.0 * (15.0 - 0.0065 * alt))), 0)

    def _msg_distance_sensor(self, s):
        """SIH's downward range finder as PX4 SITL streams it (laser, PITCH_270, 0-100 m, 0 cm
        on the ground): the height above home, cm."""
        h = min(max(self.sim.home[2] - float(s.p[2]), 0.0), 100.0)
        return self.api.mav.distance_sensor_encode(self.sim.time_boot_ms, 0, 10000, int(round(h * 100.0)),
                                                   mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
                                                   mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0)

    def _msg_mission_current(self, s):
        """The mission manager's MISSION_CURRENT without a mission, as PX4 SITL sends it: seq 0,
        total 65535 (none), state NO_MISSION (1), mode 2 (not in mission mode)."""
        return self.api.mav.mission_current_encode(0, 65535, mavlink.MISSION_STATE_NO_MISSION, 2)

    def _msg_rc_channels(self, s):
        """streams/RC_CHANNELS.hpp: one RC_CHANNELS per new ``input_rc`` sample (in SITL only
        from RC_CHANNELS_OVERRIDE; a joystick's MANUAL_CONTROL is no ``input_rc``): the raw
        values, 65535 beyond ``chancount``, rssi 255 (``RSSI_MAX``)."""
        rc = self.sim.rc_input
        if rc is None or rc[0] <= self._rc_sent_t:
            return None
        self._rc_sent_t = rc[0]
        t, vals, n = rc
        chans = [vals[i] if i < n and i < len(vals) else 0xFFFF for i in range(18)]
        return self.api.mav.rc_channels_encode(int(t * 1000.0), n, *chans, 255 if n > 0 else 0)

    def _msg_scaled_imu(self, s):
        """streams/SCALED_IMU.hpp: accelerometer mG, gyro mrad/s, magnetometer mgauss, cdegC
        (what HIGHRES_IMU carries, scaled)."""
        a, w, R = s.accel, s.w, s.R
        mag = [R[0][i] * _MAG_NED[0] + R[1][i] * _MAG_NED[1] + R[2][i] * _MAG_NED[2] for i in range(3)]
        mg = 1000.0 / 9.80665
        return self.api.mav.scaled_imu_encode(
            self.sim.time_boot_ms, *(int(round(float(a[i]) * mg)) for i in range(3)),
            *(int(round(float(w[i]) * 1000.0)) for i in range(3)), *(int(round(m * 1000.0)) for m in mag), 1500)

    def _msg_flight_information(self, s):
        """streams/FLIGHT_INFORMATION.hpp: ``arming_time_utc`` / ``takeoff_time_utc`` are PX4's
        ``vehicle_status.armed_time`` / ``takeoff_time`` (boot-clock us, 0 before the first),
        ``flight_uuid`` COM_FLIGHT_UUID (0 on a fresh SITL)."""
        return self.api.mav.flight_information_encode(self.sim.time_boot_ms, self.sim.armed_time_us, 0, 0)

    def _odid_gps(self, s) -> GpsFix | None:
        """The GPS sample behind the Remote ID messages: the vehicle's position and velocity
        with SensorGpsSim's accuracies (eph 0.9 m, epv 1.78 m, s_variance 0.4 m/s), no UTC;
        None while SIM_GPS_FAIL."""
        if not self._gps_ok():
            return None
        lat, lon, alt = self.sim.geo.to_global(float(s.p[0]), float(s.p[1]), float(s.p[2]))
        return GpsFix(3, lat, lon, alt, alt, (float(s.v[0]), float(s.v[1]), float(s.v[2])),
                      ODID_GPS_EPH, ODID_GPS_EPV, ODID_GPS_S_VARIANCE)

    def _msg_open_drone_id_location(self, s):
        """streams/OPEN_DRONE_ID_LOCATION.hpp (mock_fcu.odid.location_fields)."""
        z = float(s.p[2])
        emergency = bool(self.sim.commander.failsafe and s.armed)
        f = location_fields(s.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND, emergency,
                            self._odid_gps(s), self.sim.geo.alt - z, self.sim.home[2] - z)
        return self.api.mav.open_drone_id_location_encode(0, 0, [0] * 20, **f)

    def _msg_open_drone_id_system(self, s):
        """streams/OPEN_DRONE_ID_SYSTEM.hpp: only with a 3D fix (mock_fcu.odid.system_fields)."""
        hx, hy, hz = self.sim.home
        lat, lon, alt = self.sim.geo.to_global(hx, hy, hz)
        f = system_fields(self._odid_gps(s), lat, lon, alt)
        return None if f is None else self.api.mav.open_drone_id_system_encode(0, 0, [0] * 20, **f)

    def _msg_autopilot_version(self, s):
        custom = list(b"mockfcu\0")
        return self.api.mav.autopilot_version_encode(
            CAPABILITIES, PX4_VERSION, PX4_VERSION, 0, 0, custom, custom, [0] * 8, 0, 0,
            0x4D4F434B00000000 + self.sysid, [0] * 18)

    def _protocol_version_bytes(self, link: Link) -> bytes:
        """PROTOCOL_VERSION (id 300), packed by hand: pymavlink 2.4.x has no definition of it."""
        payload = struct.pack("<HHH8s8s", 200, 100, 200, b"\0" * 8, b"\0" * 8).rstrip(b"\0")
        mav = link.mav
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem,
                          mav.srcComponent, MSG_PROTOCOL_VERSION & 0xFFFF, MSG_PROTOCOL_VERSION >> 16)
        mav.seq = (mav.seq + 1) % 256
        from pymavlink.generator.mavcrc import x25crc
        crc = x25crc(hdr[1:] + payload)
        crc.accumulate(struct.pack("B", _PROTOCOL_VERSION_CRC))
        return hdr + payload + struct.pack("<H", crc.crc)

    # ================================================================== receive
    def _receive(self, ready=None) -> None:
        """Handle every datagram waiting on the links in ``ready`` (default: all)."""
        signing = self.signing
        drops = self.rx_drops
        if ready is None:
            links = self.links
        else:
            links = [link for link in self.links if link.pending or link.sock in ready]
        for link in links:
            for msg, addr in link.messages():
                mid = msg.get_msgId()
                if signing is not None and not signing.accept(mid, msg.get_msgbuf()):
                    drops["signing"] += 1
                    continue
                src = (msg.get_srcSystem(), msg.get_srcComponent())
                if (signing is None and mid in _SETPOINT_IDS and self.sim.in_offboard
                        and self._offboard_owner not in (None, src)):
                    # without signing, in OFFBOARD only the client that switched to it flies the
                    # vehicle: another sender's setpoints are dropped (commands, e.g. a GCS's
                    # LAND, still act, as in PX4). With signing the key is the authority.
                    # (dropped before it can move the reply address below)
                    drops["not_flying_client"] += 1
                    continue
                # the first accepted message latches the link's partner, as PX4 does
                # (Link.latch); with signing on only a correctly signed one (not PX4's unsigned
                # allow-list). Messages from other addresses are handled, never answered there.
                if signing is None:
                    link.latch(addr, move=not link.strict_partner)
                elif signing.last_signed:
                    link.latch(addr, move=True)  # the key is the authority: its holder may take the link
                elif link.client is not None and addr != link.client:
                    link.other_senders += 1
                h = self._handlers.get(msg.get_type())
                if h is None:
                    continue
                ts = getattr(msg, "target_system", 0)
                if ts != 0 and ts != self.sysid:  # addressed to another system: not ours to act on
                    drops["wrong_target"] += 1
                    continue
                was_offboard = self.sim.in_offboard
                try:
                    h(link, msg)
                except Exception:  # a malformed message must not stop the vehicle
                    drops["handler_error"] += 1
                    log.debug("handling %s from %s", msg.get_type(), addr, exc_info=True)
                if not was_offboard and self.sim.in_offboard and mid not in _SETPOINT_IDS:
                    self._offboard_owner = src  # the sender of the accepted switch to OFFBOARD
                if mid in _SETPOINT_IDS and not self._stale_answer(msg):
                    self._barrier = False
                    self._answering = True
                    self._ls_silent_since = None
                    if self._ls_fallback and not self._orphaned:
                        self._ls_fallback = False  # the client is back: lockstep again
                    if self._ls_active:
                        # the answer ends the client's turn: what it sent after the setpoint is
                        # handled at the next barrier, whenever it arrives (deterministic)
                        break
        if self.sim.commander.has_statustexts:
            self._flush_texts()

    def _stale_answer(self, msg) -> bool:
        """A setpoint stamped with the time of a state older than the one the barrier waits
        for (a client working through a backlog of states): it applies, but does not release
        the barrier. Setpoints with any other stamp (0, the client's own clock) release it."""
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET:
            stamp = msg.time_usec // 1000
        else:
            stamp = msg.time_boot_ms
        return self._barrier and self._barrier_ms - 2000 <= stamp < self._barrier_ms

    def _for_us(self, target_system: int, target_component: int, allow_broadcast: bool = True) -> bool:
        if allow_broadcast:
            return target_system in (0, self.sysid) and target_component in (0, 1)
        return target_system == self.sysid and target_component in (0, 1)

    def _on_heartbeat(self, link, msg) -> None:
        pass

    # --- manual input ---
    def _on_manual_control(self, link, msg) -> None:
        """MANUAL_CONTROL (``handle_message_manual_control``): target 0 or ours, else dropped."""
        if msg.target not in (0, self.sysid):
            return
        self.sim.manual_control(msg.x, msg.y, msg.z, msg.r)

    def _on_rc_channels_override(self, link, msg) -> None:
        """RC_CHANNELS_OVERRIDE (``handle_message_rc_channels_override``): target system 0 or
        ours (the component is not checked), 18 channels (MAVLink 1 frames carry 8)."""
        if msg.target_system not in (0, self.sysid):
            return
        vals = [getattr(msg, f"chan{i}_raw", 0) for i in range(1, 19)]
        self.sim.rc_override(vals)

    # --- commands ---
    def _ack(self, link: Link, msg, command: int, result: int) -> None:
        link.send(link.mav.command_ack_encode(command, int(result), 0, 0,
                                              msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_command_long(self, link, msg) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(link, msg, msg.command, msg.target_system, msg.target_component, p)

    def _on_command_int(self, link, msg) -> None:
        if msg.x == 2147483647 and msg.y == 2147483647:
            x = y = math.nan
        else:
            x, y = msg.x / 1e7, msg.y / 1e7
        p = (msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z)
        self._command(link, msg, msg.command, msg.target_system, msg.target_component, p)

    def _command(self, link, msg, command, target_system, target_component, p) -> None:
        # PX4: capabilities / protocol version accept any component; everything else must be
        # addressed to this system and to component 1 or 0; others are ignored (no ack).
        if command in (CMD_REQUEST_AUTOPILOT_CAPABILITIES, CMD_REQUEST_PROTOCOL_VERSION):
            if target_system not in (0, self.sysid):
                return
        elif not (target_system == self.sysid and target_component in (0, 1)):
            return
        result = self._dispatch(link, msg, command, p)
        self._flush_texts()  # the reason (if any) before the answer
        if result is not None:
            self._ack(link, msg, command, result)

    def _dispatch(self, link, msg, command, p):
        t = self.sim.t
        if command == CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            link.send(self._msg_autopilot_version(None))
            return MavResult.ACCEPTED
        if command == CMD_REQUEST_PROTOCOL_VERSION:
            link.send_bytes(self._protocol_version_bytes(link))
            return MavResult.ACCEPTED
        if command == CMD_GET_HOME_POSITION:
            link.send(self._msg_home_position(self._snapshot()))
            return MavResult.ACCEPTED
        if command == CMD_REQUEST_FLIGHT_INFORMATION:
            link.send(self._msg_flight_information(None))
            return MavResult.ACCEPTED
        if command == CMD_REQUEST_STORAGE_INFORMATION:
            return MavResult.DENIED
        if command == CMD_SET_MESSAGE_INTERVAL:
            mid = int(p[0] + 0.5) if math.isfinite(p[0]) else -1
            extra = [x for x in (p[2], p[3], p[6]) if math.isfinite(x) and int(x + 0.5) != 0]
            if mid == _HEARTBEAT_ID or mid not in STREAMS or extra:
                return MavResult.FAILED
            iv = p[1]
            # PX4 (set_message_interval): < -1e-5 us off, > 1e-5 us a rate of 1e6 / interval
            # (so +inf is a rate of 0: off), else (0, NaN) the default rate
            if iv < -1e-5 or iv == math.inf:
                link.set_interval(mid, 0.0, t)
            elif iv > 1e-5:
                link.set_interval(mid, max(iv * 1e-6, _STREAM_MIN_INTERVAL.get(mid, 0.0)), t)
            else:
                link.set_default(mid, t)
            return MavResult.ACCEPTED
        if command == CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0] + 0.5) if math.isfinite(p[0]) else -1
            if not 0 <= mid <= 0xFFFF:
                return MavResult.FAILED  # not a message id MESSAGE_INTERVAL can name
            iv = link.intervals.get(mid, 0.0)
            link.send(link.mav.message_interval_encode(mid, min(int(round(iv * 1e6)), 2 ** 31 - 1)))
            return MavResult.ACCEPTED
        if command == CMD_REQUEST_MESSAGE:
            mid = int(round(p[0])) if math.isfinite(p[0]) else -1
            if mid == MSG_PROTOCOL_VERSION:
                link.send_bytes(self._protocol_version_bytes(link))
                return MavResult.ACCEPTED
            b = self._builders.get(mid)
            if b is None or mid == _MISSION_CURRENT_ID:  # (no stream of that id on PX4)
                return MavResult.DENIED
            m = b(self._snapshot())
            if m is None:
                return MavResult.DENIED
            link.send(m)
            return MavResult.ACCEPTED
        if command == CMD_INJECT_FAILURE:
            if int(self.params["SYS_FAILURE_EN"]) != 1:
                return MavResult.DENIED
            unit, ftype = (int(x) if math.isfinite(x) else -1 for x in p[:2])
            if unit != mavlink.FAILURE_UNIT_SENSOR_GPS or ftype not in (mavlink.FAILURE_TYPE_OK,
                                                                        mavlink.FAILURE_TYPE_OFF):
                return MavResult.UNSUPPORTED
            self.params.set("SIM_GPS_FAIL", 1 if ftype == mavlink.FAILURE_TYPE_OFF else 0)
            self._send_param_value_all("SIM_GPS_FAIL")
            return MavResult.ACCEPTED
        if command == CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            return MavResult.ACCEPTED if p[0] == 0 else MavResult.DENIED
        return self.sim.command(command, p)

    def _on_set_mode(self, link, msg) -> None:
        if msg.target_system != self.sysid:
            return
        cm = int(msg.custom_mode)
        r = self.sim.set_mode(msg.base_mode, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF)
        self._flush_texts()
        self._ack(link, msg, mavlink.MAV_CMD_DO_SET_MODE, r)

    # --- setpoints ---
    def _on_set_attitude_target(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mask = int(msg.type_mask)
        attitude = not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE)
        rates = not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE) and \
            not (mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE)
        if mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            thrust = None
        elif mask & _THRUST_BODY_SET:
            tb = getattr(msg, "thrust_body", None) or (0.0, 0.0, -msg.thrust)
            thrust = -float(tb[2])
        else:
            thrust = float(msg.thrust)
        yaw_ignored = bool(mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
        used = ((thrust,) if thrust is not None else ()) + (tuple(msg.q) if attitude else ()) + \
            ((msg.body_roll_rate, msg.body_pitch_rate) if rates and not attitude else ()) + \
            ((msg.body_yaw_rate,) if not yaw_ignored else ())
        if not all(math.isfinite(x) for x in used):
            self.rx_drops["non_finite"] += 1  # a NaN / inf setpoint is dropped, not flown
            return
        if attitude:
            # PX4 copies q into the attitude setpoint and mc_att_control normalizes it: a
            # zero (or denormal) quaternion becomes NaN there. Refused here (SimulatedPX4)
            if not self.sim.offboard_attitude(msg.q, thrust, math.nan if yaw_ignored else float(msg.body_yaw_rate)):
                self.rx_drops["invalid"] += 1
        elif rates:
            self.sim.offboard_body_rate((msg.body_roll_rate, msg.body_pitch_rate,
                                         None if yaw_ignored else msg.body_yaw_rate), thrust)

    def _on_set_actuator_control_target(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component) or msg.group_mlx != 0:
            return
        if not all(math.isfinite(c) for c in msg.controls):
            self.rx_drops["non_finite"] += 1
            return
        self.sim.offboard_actuator(msg.controls)

    def _position_target(self, msg, p, v, a, frame) -> None:
        """A SET_POSITION_TARGET_* setpoint, field by field as PX4 reads it.

        PX4 (``MavlinkReceiver::handle_message_set_position_target_local_ned``): each field
        whose ``type_mask`` bit is set becomes NaN ("not controlled"); in MAV_FRAME_BODY_NED
        the velocity (ignored components 0) is rotated to NED and the position is NaN; with
        nothing finite the message is "invalid" and ignored (no offboard signal either); with
        ``FORCE_SET`` (512) and an acceleration it is refused ("force not supported"). The
        position controller then takes NaN / inf as not set and checks the setpoint
        (``PositionControl::_inputValid``): every axis needs a finite position, velocity or
        acceleration, and x and y come in pairs; an invalid setpoint makes PX4 fly its
        failsafe (``MulticopterPositionControl::failsafe``: zero velocity, i.e. brake and
        hover). The mock does the same: an invalid setpoint is counted (``invalid``) and
        flown as a zero-velocity setpoint. Finite setpoints of any size are flown, within
        PX4's PositionControl with its limits (:class:`mock_fcu.px4_autopilot.PX4PositionControl`).
        """
        mask = int(msg.type_mask)

        def field(bit, x):
            x = float(x)
            return math.nan if mask & bit or not math.isfinite(x) else x

        pos = [field(1 << i, p[i]) for i in range(3)]
        vel = [field(8 << i, v[i]) for i in range(3)]
        acc = [field(64 << i, a[i]) for i in range(3)]
        yaw = field(1024, msg.yaw)
        yaw_rate = field(2048, msg.yaw_rate)
        if frame == mavlink.MAV_FRAME_BODY_NED:
            pos = [math.nan] * 3
            if mask & 0b111000 != 0b111000:
                bv = [0.0 if math.isnan(x) else x for x in vel]
                c, s = math.cos(self._snapshot().euler[2]), math.sin(self._snapshot().euler[2])
                vel = [c * bv[0] - s * bv[1], s * bv[0] + c * bv[1], bv[2]]
        fin = math.isfinite
        if not any(fin(x) for x in pos + vel + acc):
            self.rx_drops["invalid"] += 1  # PX4: "SET_POSITION_TARGET_LOCAL_NED invalid"
            return
        if mask & 512 and any(fin(x) for x in acc):
            self.rx_drops["invalid"] += 1  # PX4: "force not supported"
            return
        valid = all(fin(pos[i]) or fin(vel[i]) or fin(acc[i]) for i in range(3)) and \
            fin(pos[0]) == fin(pos[1]) and fin(vel[0]) == fin(vel[1]) and fin(acc[0]) == fin(acc[1])
        if not valid:
            self.rx_drops["invalid"] += 1
            self.sim.offboard_position(None, (0.0, 0.0, 0.0), None, math.nan, math.nan)
            return
        self.sim.offboard_position(pos, vel, acc, yaw, yaw_rate)

    def _on_set_position_target_local(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return
        self._position_target(msg, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                              (msg.afx, msg.afy, msg.afz), msg.coordinate_frame)

    def _on_set_position_target_global(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        g = self.sim.geo
        if msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT:
            alt = msg.alt
        elif msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            alt = g.alt - self.sim.home[2] + msg.alt
        else:
            return
        p = g.to_local(msg.lat_int / 1e7, msg.lon_int / 1e7, alt)
        self._position_target(msg, p, (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz),
                              mavlink.MAV_FRAME_LOCAL_NED)

    # --- parameters ---
    def _param_value(self, link: Link, name: str):
        raw, ptype = self.params.encoded_bytes(name)
        return _BytewiseParamValue(raw, name.encode(), ptype, len(self.params), self.params.index(name))

    def _send_param_value_all(self, name: str) -> None:
        for l in self.links:
            l.send(self._param_value(l, name))

    def _hash_check_value(self):
        """``_HASH_CHECK`` as PX4 sends it: UINT32, param_index -1 (65535 on the wire)."""
        return _BytewiseParamValue(struct.pack("<I", self.params.hash()), b"_HASH_CHECK",
                                   MAV_PARAM_TYPE_UINT32, len(self.params), 65535)

    def _on_param_request_list(self, link, msg) -> None:
        """The hash first (QGroundControl compares it with its cache), then every parameter
        in index order (PX4 ``MavlinkParametersManager::send_params``)."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        link.send(self._hash_check_value())
        for name in self.params.names:
            link.send(self._param_value(link, name))

    def _on_param_request_read(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if msg.param_index >= 0:
            try:
                name = self.params.name_at(msg.param_index)
            except IndexError:
                self._param_error(link, msg, PARAM_ERROR_DOES_NOT_EXIST, "", msg.param_index)
                return
        else:
            name = msg.param_id
            if name == "_HASH_CHECK":
                link.send(self._hash_check_value())
                return
            if name not in self.params:
                self._param_error(link, msg, PARAM_ERROR_DOES_NOT_EXIST, name)
                return
        link.send(self._param_value(link, name))

    def _param_error(self, link: Link, msg, error: int, name: str = "", index: int = -1) -> None:
        """PARAM_ERROR to the sender, as PX4's ``MavlinkParametersManager::send_error``
        (``src/modules/mavlink/mavlink_parameters.cpp``; PX4 leaves ``param_index``
        uninitialised when it names the parameter: the mock sends -1, as the spec asks)."""
        link.send(link.mav.param_error_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                              name.encode()[:16], index, error))

    def _on_param_set(self, link, msg) -> None:
        """PARAM_SET as PX4's ``mavlink_parameters.cpp``: ``_HASH_CHECK`` is read-only, an
        unknown name, a ``param_type`` other than INT32 / REAL32, or one that is not the
        parameter's own, is answered with PARAM_ERROR (DOES_NOT_EXIST, TYPE_UNSUPPORTED,
        TYPE_MISMATCH) and nothing is written (genuine PX4 SITL: no PARAM_VALUE, no STATUSTEXT).
        Otherwise the 4 bytes are stored and echoed with PARAM_VALUE."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = msg.param_id
        if name == "_HASH_CHECK":
            self._param_error(link, msg, PARAM_ERROR_READ_ONLY, name)
            return
        if name not in self.params:
            # PX4 main sends only the PARAM_ERROR (older PX4: a "[pm] unknown param" STATUSTEXT)
            self._param_error(link, msg, PARAM_ERROR_DOES_NOT_EXIST, name)
            return
        if msg.param_type not in (MAV_PARAM_TYPE_INT32, MAV_PARAM_TYPE_REAL32):
            self._param_error(link, msg, PARAM_ERROR_TYPE_UNSUPPORTED, name)
            return
        if msg.param_type != self.params.mav_type(name):
            self._param_error(link, msg, PARAM_ERROR_TYPE_MISMATCH, name)
            return
        try:
            self.params.set_bytes(name, _param_value_bytes(msg))
        except ParamError as exc:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, f"[pm] {exc}")
        self._send_param_value_all(name)

    # --- missions (none; geofence items: mock_fcu.fence), time sync, ping ---
    def _mission_reply(self, link: Link, replies: list) -> None:
        self._fence_link = link
        for name, fields in replies:
            link.send(getattr(link.mav, name.lower() + "_encode")(**fields))
        self._fence_busy = self.fence.busy

    def _fence_service(self) -> None:
        """While a geofence transfer runs: re-requests and the download timeout (FenceTransfer.poll)."""
        link = self._fence_link or self.api
        self._mission_reply(link, self.fence.poll(self.sim.t))

    def _on_mission_request_list(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mt = getattr(msg, "mission_type", 0)
        if mt in _GEO_TYPES:
            self._mission_reply(link, self.fence.on_request_list(_src(msg), self.sim.t, mt))
            return
        link.send(link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0, mt))

    def _on_mission_clear_all(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mt = getattr(msg, "mission_type", 0)
        if mt in _GEO_TYPES:
            self._mission_reply(link, self.fence.on_clear_all(_src(msg), mt))
            return
        link.send(link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                              mavlink.MAV_MISSION_ACCEPTED, getattr(msg, "mission_type", 0)))

    def _on_mission_count(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mt = getattr(msg, "mission_type", 0)
        if mt in _GEO_TYPES or (mt == 0 and self.fence.busy):
            # (a MISSION_COUNT while a fence / rally upload waits for its first item: PX4's one
            # mission manager asks for that item again, whatever the type)
            self._mission_reply(link, self.fence.on_count(_src(msg), int(msg.count), self.sim.t, mt))
            return
        result = mavlink.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink.MAV_MISSION_UNSUPPORTED
        link.send(link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                              getattr(msg, "mission_type", 0)))

    def _on_mission_request(self, link, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        mt = getattr(msg, "mission_type", 0)
        if mt in _GEO_TYPES:
            is_int = msg.get_type() == "MISSION_REQUEST_INT"
            self._mission_reply(link, self.fence.on_request(_src(msg), int(msg.seq), is_int, self.sim.t, mt))
            return
        link.send(link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                              mavlink.MAV_MISSION_INVALID_SEQUENCE,
                                              getattr(msg, "mission_type", 0)))

    def _on_mission_item(self, link, msg) -> None:
        """MISSION_ITEM(_INT): geofence uploads (mock_fcu.fence); other types are refused at
        MISSION_COUNT, so an item of theirs belongs to no transfer (PX4: ERROR)."""
        if not self._for_us(msg.target_system, msg.target_component):
            return
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        fields = {k: getattr(msg, k) for k in ("seq", "frame", "command", "param1", "x", "y", "z", "autocontinue")}
        fields["mission_type"] = getattr(msg, "mission_type", 0)
        if fields["mission_type"] in _GEO_TYPES or self.fence.busy:
            self._mission_reply(link, self.fence.on_item(_src(msg), fields, is_int, self.sim.t))
        else:
            link.send(link.mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  mavlink.MAV_MISSION_ERROR, fields["mission_type"]))

    def _on_mission_ack(self, link, msg) -> None:
        if self._for_us(msg.target_system, msg.target_component) and getattr(msg, "mission_type", 0) in _GEO_TYPES:
            self.fence.on_ack(_src(msg))
            self._fence_busy = self.fence.busy

    # --- MAVLink FTP ---
    def _on_file_transfer_protocol(self, link, msg) -> None:
        """A FILE_TRANSFER_PROTOCOL request: PX4's MavlinkFTP (mock_fcu.ftp) answers on the link
        it came on, addressed to its sender."""
        ftp = self._ftp_servers()[link.name]
        if not ftp.accepts(msg.target_system, msg.target_component):
            return
        for payload in ftp.handle(msg.payload, self.sim.t):
            link.send(link.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(),
                                                             msg.get_srcComponent(), payload))
        if ftp.streaming:
            self._ftp_target[link.name] = (msg.get_srcSystem(), msg.get_srcComponent())
        self._ftp_busy = any(f.busy for f in self._ftp.values())

    def _ftp_servers(self) -> dict:
        """The links' FTP servers, made at the first request: over ``--ftp-root``, or over a
        private folder laid out as PX4 SITL's (removed at :meth:`close`)."""
        if not self._ftp:
            if self.cfg.ftp_root is not None:
                root = jail = Path(self.cfg.ftp_root)
            else:
                self._ftp_tmp = tempfile.mkdtemp(prefix="mockfcu-ftp-")
                jail = Path(self._ftp_tmp)
                root = populate_px4_root(jail)
            self._ftp = {l.name: FtpServer(root, self.sysid, 1, jail=jail) for l in self.links}
        return self._ftp

    def _ftp_service(self) -> None:
        """Each physics step while a session is open: burst packets (FTP_BURST_PER_STEP per
        link, as PX4's MavlinkFTP::send fills its transmit buffer each cycle) and the session
        timeout."""
        t = self.sim.t
        for link in self.links:
            ftp = self._ftp[link.name]
            if ftp.streaming:
                ts, tc = self._ftp_target.get(link.name, (0, 0))
                for payload in ftp.burst(FTP_BURST_PER_STEP):
                    link.send(link.mav.file_transfer_protocol_encode(0, ts, tc, payload))
            ftp.poll(t)
        self._ftp_busy = any(f.busy for f in self._ftp.values())

    def _on_timesync(self, link, msg) -> None:
        if msg.tc1 == 0:
            link.send(link.mav.timesync_encode(self.sim.time_usec * 1000, msg.ts1))

    def _on_ping(self, link, msg) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            link.send(link.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                           msg.get_srcComponent()))
