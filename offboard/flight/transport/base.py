"""The small link interface the flight runner talks to (no I/O in this module).

A transport connects to one PX4-like vehicle (PX4 SITL, a real PX4 over UDP or serial, or the
mock FCU) and offers exactly what an offboard attitude-rate client needs:

- ``connect`` / ``wait_heartbeat``: open the link; a vehicle that sends no HEARTBEAT within the
  timeout is a :class:`LinkTimeout` whose message is ``"no heartbeat from URL within N s"``.
- ``request_streams``: SET_MESSAGE_INTERVAL per message name (Hz, 0 stops a stream).
- ``on_state(callback)`` / ``latest_state()``: the newest :class:`StateSample` only. There is no
  queue: a sample that arrives while an older one is still unprocessed replaces it (counted in
  :attr:`LinkStats.overwritten`), so a slow client never falls behind.
- ``send_rate_setpoint(w_v, thrust, stamp_ms)``: SET_ATTITUDE_TARGET with body rates (rad/s,
  FRD) and collective thrust 0..1, stamped with the ``time_boot_ms`` of the state it answers.
- ``send_torque_setpoint(torque, thrust, stamp_ms)``: SET_ACTUATOR_CONTROL_TARGET, group 0
  (torque -1..1, thrust 0..1). PX4 removed this message in v1.14 (torque offboard now needs
  uXRCE-DDS); PX4 <= 1.13, the ANT-X firmware and the mock FCU accept it.
- ``arm`` / ``disarm`` / ``set_mode(OFFBOARD | HOLD | LAND)``: COMMAND_LONG with an ack wait and
  retries; a refusal or a missing ack is a :class:`CommandRejected` / :class:`LinkTimeout`.
- ``command_answers``: how many COMMAND_ACKs so far answered a command request waiting for
  one (a counter; the flight runner defers a setpoint past the command sequence's wake-up when
  it moved, see :class:`Transport`).
- ``status``: the newest HEARTBEAT / SYS_STATUS / EXTENDED_SYS_STATE / motor outputs.

Units: SI (m, m/s, rad, rad/s), NED world, FRD body, quaternion ``(w, x, y, z)`` body->world.
"""

from __future__ import annotations

import abc
import asyncio
import enum
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

__all__ = [
    "Mode",
    "StateSample",
    "VehicleStatus",
    "LinkStats",
    "LinkError",
    "LinkTimeout",
    "CommandRejected",
    "Transport",
    "px4_custom_mode",
    "px4_mode_name",
    "parse_url",
    "DEFAULT_STREAMS",
    "MAV_RESULT_NAMES",
    "MAV_SYS_STATUS_PREARM_CHECK",
    "MAV_AUTOPILOT_PX4",
    "CAP_SET_ACTUATOR_TARGET",
    "motor_fractions",
    "torque_support",
    "LATE_ACK_WINDOW",
    "LATE_ACK_WINDOW_MAX",
    "DUPLICATE_ACK_WINDOW",
    "PX4_DOUBLE_ACKED",
]

#: SYS_STATUS bit PX4 sets in ``onboard_control_sensors_health`` (only there: never in present /
#: enabled) when its own arming checks pass for the current mode (PX4
#: src/modules/mavlink/streams/SYS_STATUS.hpp: ``health_report.can_arm_mode_flags``).
MAV_SYS_STATUS_PREARM_CHECK = 0x10000000
#: HEARTBEAT.autopilot of PX4 (MAV_AUTOPILOT_PX4).
MAV_AUTOPILOT_PX4 = 12
#: AUTOPILOT_VERSION capability MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET (1024; RESERVED3 in
#: today's common.xml). PX4 <= 1.13 announced it; PX4 >= 1.14 removed SET_ACTUATOR_CONTROL_TARGET
#: and the bit with it (PX4 main's mavlink_main.cpp: capabilities 0xE8FF seen from SITL); the
#: mock FCU announces it (it takes torque setpoints).
CAP_SET_ACTUATOR_TARGET = 1024

#: an ack may come this long after its try and still be told apart from the next request's
#: (s): the floor of the window in which the acks still owed by a finished request of a command
#: id are waited for before the next request of that id goes out; the window is twice the
#: longest answer time seen on the link (a slow link), up to ``LATE_ACK_WINDOW_MAX``
LATE_ACK_WINDOW = 1.0
LATE_ACK_WINDOW_MAX = 5.0
#: PX4 (main since 01abe35, April 2025: mavlink_receiver.cpp handle_message_command_both acks
#: MAV_CMD_DO_SET_MODE ACCEPTED as it publishes the vehicle_command, then Commander.cpp
#: answer_command acks it with its verdict) answers each DO_SET_MODE twice, 0.1-9 ms apart in
#: SITL (tests/test_stream_acks.py, px4 tier; sometimes both in one read): the second ack of a
#: request is expected for this long (s)
DUPLICATE_ACK_WINDOW = 0.2
#: commands a PX4 autopilot may answer twice (see DUPLICATE_ACK_WINDOW)
PX4_DOUBLE_ACKED = (176,)  # MAV_CMD_DO_SET_MODE

#: PWM range of a PX4 motor output, us: ACTUATOR_OUTPUT_STATUS / SERVO_OUTPUT_RAW carry PWM, not
#: fractions (PX4 SITL: 900 disarmed, 1000-2000 armed, PWM_SIM_PWM_MIN/MAX_MAGIC of
#: src/modules/simulation/pwm_out_sim/PWMSim.hpp; a real PX4: PWM_MAIN_MINn / PWM_MAIN_MAXn,
#: default 1000 / 2000). SIH's rotor thrust is T_MAX (PWM - 1000) / 1000 (the simulator reads the
#: outputs so scaled, PWMSim::updateOutputs; sih.cpp ``_T_B = -T_MAX sum u``), so the fraction is
#: the fraction of T_max.
PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0


def motor_fractions(values, pwm_min: float = PWM_MIN_US, pwm_max: float = PWM_MAX_US) -> tuple:
    """Rotor outputs as fractions 0..1 of T_max, from what the autopilot reports.

    Outputs already normalised (the mock, ``-1..1`` / ``0..1``) are kept as they are; a set of
    outputs any of which exceeds 2 cannot be fractions and is read as PWM microseconds (PX4
    SITL's ACTUATOR_OUTPUT_STATUS): ``(pwm - pwm_min) / (pwm_max - pwm_min)``, clamped to
    0..1 (the disarmed 900 us is 0). Non-finite values are kept (the log says nan).
    """
    vals = tuple(float(x) for x in values)
    if any(math.isfinite(x) and abs(x) > 2.0 for x in vals):
        span = pwm_max - pwm_min
        return tuple(min(1.0, max(0.0, (x - pwm_min) / span)) if math.isfinite(x) else x for x in vals)
    return vals


def torque_support(autopilot: int, flight_sw_version: int | None, capabilities: int | None) -> tuple[bool | None, str]:
    """Can the vehicle take torque setpoints (SET_ACTUATOR_CONTROL_TARGET)? ``(answer, why)``.

    The rule (documented in docs/flight_schema.md, ``control.setpoint_mode``):

    - AUTOPILOT_VERSION announces MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET: yes (PX4 <= 1.13,
      the mock FCU);
    - a PX4 autopilot (HEARTBEAT ``autopilot`` 12) whose ``flight_sw_version`` is >= 1.14: no
      (PX4 removed the message in v1.14);
    - a PX4 whose version is 1.0 - 1.13: yes;
    - a PX4 without the capability whose version is unknown (no AUTOPILOT_VERSION, or 0.0.0: a
      build without a git tag, as PX4 SITL built from a snapshot): no, since every PX4 that
      takes the message announces the capability;
    - anything else without AUTOPILOT_VERSION: unknown (``None``): flown, and PX4's reaction
      (leaving OFFBOARD) is reported with this as the likely reason.
    """
    if capabilities is not None and capabilities & CAP_SET_ACTUATOR_TARGET:
        return True, "AUTOPILOT_VERSION announces SET_ACTUATOR_TARGET"
    ver = None
    if flight_sw_version:
        major, minor, patch = ((flight_sw_version >> 24) & 0xFF, (flight_sw_version >> 16) & 0xFF,
                               (flight_sw_version >> 8) & 0xFF)
        if major or minor or patch:
            ver = (major, minor, patch)
    vtxt = f"{ver[0]}.{ver[1]}.{ver[2]}" if ver else "unknown"
    if autopilot == MAV_AUTOPILOT_PX4:
        if ver is not None and ver >= (1, 14, 0):
            return False, (f"PX4 {vtxt} (AUTOPILOT_VERSION) has no SET_ACTUATOR_CONTROL_TARGET: PX4 removed "
                           "torque setpoints over MAVLink in v1.14; fly setpoint_mode = \"body_rate\"")
        if ver is not None and ver >= (1, 0, 0):
            return True, f"PX4 {vtxt} (AUTOPILOT_VERSION) takes SET_ACTUATOR_CONTROL_TARGET"
        if capabilities is not None:
            return False, (f"PX4, version {vtxt} (AUTOPILOT_VERSION flight_sw_version "
                           f"0x{flight_sw_version or 0:08x}), does not announce SET_ACTUATOR_TARGET among its "
                           f"capabilities (0x{capabilities:x}): a PX4 >= 1.14, which has no "
                           "SET_ACTUATOR_CONTROL_TARGET; fly setpoint_mode = \"body_rate\"")
        return None, "PX4 of unknown version (no AUTOPILOT_VERSION)"
    if capabilities is None:
        return None, "no AUTOPILOT_VERSION"
    return True, f"not PX4 (autopilot {autopilot}): assumed to take it"


class Mode(enum.Enum):
    """PX4 flight modes a flight commands (``custom_mode = main << 16 | sub << 24``)."""

    OFFBOARD = (6, 0)
    HOLD = (4, 3)  # AUTO_LOITER
    LAND = (4, 6)  # AUTO_LAND

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main, self.sub)


_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
             8: "RATTITUDE"}
_PX4_AUTO = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 ``custom_mode`` of a (main, sub) mode pair, as in the HEARTBEAT (DESIGN.md)."""
    return (int(main) << 16) | (int(sub) << 24)


def px4_mode_name(custom_mode: int) -> str:
    """Readable name of a PX4 ``custom_mode``: ``OFFBOARD``, ``HOLD``, ``LAND``, ``POSCTL``, ...

    AUTO sub-modes are named by the sub-mode alone (AUTO_LOITER is ``HOLD``, as PX4's UI and
    MAVSDK name it); unknown values are ``MODE_0x........``.
    """
    main = (int(custom_mode) >> 16) & 0xFF
    sub = (int(custom_mode) >> 24) & 0xFF
    if main == 4:
        name = _PX4_AUTO.get(sub)
        if name:
            return name
    elif main in _PX4_MAIN:
        return _PX4_MAIN[main]
    return f"MODE_0x{int(custom_mode):08x}"


MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}

#: messages a flight needs, with their rate as a multiple of the telemetry rate (1.0) or in Hz (>1).
DEFAULT_STREAMS: dict[str, float] = {
    "ODOMETRY": 1.0,
    "ATTITUDE_QUATERNION": 1.0,
    "LOCAL_POSITION_NED": 1.0,
    "SYS_STATUS": 2.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ACTUATOR_OUTPUT_STATUS": 50.0,
}


@dataclass(slots=True)
class StateSample:
    """One vehicle state, the newest the link has.

    Attributes
    ----------
    stamp_ms : int
        ``time_boot_ms`` of the vehicle sample (echoed in the setpoint that answers it).
    t : float
        Vehicle time, s (from ``time_usec`` when the message has it, else ``time_boot_ms``).
    p, v : tuple of 3 floats
        Position (m) and velocity (m/s), world NED.
    q : tuple of 4 floats
        Attitude quaternion ``(w, x, y, z)``, body FRD -> world NED.
    w : tuple of 3 floats
        Body angular rate (rad/s), FRD.
    t_rx : float
        ``time.perf_counter()`` (s) at which the link found the datagram readable.
    seq : int
        Count of samples the link has produced (gaps = samples replaced before being used).
    source : str
        Name of the message that completed the sample (``ODOMETRY`` or ``ATTITUDE_QUATERNION``).
    """

    stamp_ms: int
    t: float
    p: tuple
    v: tuple
    q: tuple
    w: tuple
    t_rx: float = 0.0
    seq: int = 0
    source: str = ""


@dataclass(slots=True)
class VehicleStatus:
    """Newest link-level status of the vehicle (times are ``time.monotonic()`` s)."""

    heartbeat_time: float = -math.inf
    heartbeats: int = 0
    armed: bool = False
    custom_mode: int = 0
    mode: str = "UNKNOWN"
    system_status: int = 0
    sys_status_time: float = -math.inf
    sensors_present: int = 0
    sensors_enabled: int = 0
    sensors_health: int = 0
    autopilot: int = -1  # HEARTBEAT.autopilot (12 PX4); -1 before the first heartbeat
    flight_sw_version: int | None = None  # AUTOPILOT_VERSION, None until it came
    capabilities: int | None = None
    version_time: float = -math.inf
    landed_state: int = 0  # MAV_LANDED_STATE: 0 undefined, 1 on ground, 2 in air, 3 takeoff, 4 landing
    extended_time: float = -math.inf
    motors: tuple | None = None  # rotor outputs as reported (ACTUATOR_OUTPUT_STATUS), 0..1
    motors_time: float = -math.inf
    # vehicle time (s) the outputs were computed at: the message's own ``time_usec`` (PX4:
    # ``actuator_outputs.timestamp``); NaN when the link does not give it (MAVSDK)
    motors_vehicle_t: float = math.nan
    motors_source: str = ""
    statustext: list = field(default_factory=list)  # (monotonic time, severity, text), newest last

    @property
    def health_ok(self) -> bool:
        """All enabled sensors healthy (SYS_STATUS ``onboard_control_sensors_*``)."""
        if not math.isfinite(self.sys_status_time):
            return False
        return self.unhealthy_bits() == 0

    def unhealthy_bits(self) -> int:
        return self.sensors_enabled & ~self.sensors_health & ~MAV_SYS_STATUS_PREARM_CHECK

    @property
    def prearm_reported(self) -> bool:
        """The vehicle reports its own arming verdict in SYS_STATUS (a PX4 autopilot, or the
        prearm bit seen)."""
        return self.autopilot == MAV_AUTOPILOT_PX4 or bool(self.sensors_health & MAV_SYS_STATUS_PREARM_CHECK)

    @property
    def prearm_ok(self) -> bool:
        """PX4's own arming checks pass for the current mode (the SYS_STATUS prearm bit)."""
        return math.isfinite(self.sys_status_time) and bool(self.sensors_health & MAV_SYS_STATUS_PREARM_CHECK)


@dataclass(slots=True)
class LinkStats:
    """Counters of a link (for the live status line and meta.json)."""

    rx_messages: int = 0
    rx_bytes: int = 0
    rx_bad: int = 0
    rx_skipped: int = 0  # datagrams of messages the link does not use, not decoded
    rx_foreign: int = 0  # from another address / system / component than the vehicle's: dropped
    states: int = 0
    overwritten: int = 0  # samples replaced by a newer one before the client used them
    tx_setpoints: int = 0
    tx_commands: int = 0
    command_retries: int = 0
    late_acks: int = 0  # COMMAND_ACKs of a try that had timed out, come after its request ended: not taken
    #                     for the next request of the same command
    second_acks: int = 0  # second COMMAND_ACKs of one request (PX4 answers DO_SET_MODE twice)
    stray_acks: int = 0  # COMMAND_ACKs no request waited for and none owed


class LinkError(Exception):
    """A link-level failure the user can act on (one line)."""


class LinkTimeout(LinkError):
    """No heartbeat, no telemetry or no command ack in time."""


class CommandRejected(LinkError):
    """The vehicle answered a command with a result other than ACCEPTED."""

    def __init__(self, command: str, result: int, text: str = ""):
        name = MAV_RESULT_NAMES.get(int(result), str(result))
        super().__init__(f"{command} rejected by the vehicle: {name}" + (f" ({text})" if text else ""))
        self.command = command
        self.result = int(result)


def parse_url(url: str) -> tuple[str, str, int]:
    """Split a link URL into ``(scheme, host_or_device, port_or_baud)``.

    The one URL grammar, :func:`offboard.link.linkurl.parse_url` (MAVSDK's forms: ``udpin://HOST:PORT``
    listen, ``udpout://HOST:PORT`` send to, ``tcpin://`` / ``tcpout://HOST:PORT``,
    ``serial:///dev/ttyS1:921600``; why the strict one, in its module docstring).

    Raises
    ------
    ValueError
        With a one-line reason, for anything else.
    """
    from offboard.link.linkurl import parse_url as parse

    return parse(url).split()


class Transport(abc.ABC):
    """Interface of a vehicle link (see the module docstring).

    Parameters
    ----------
    url : str
        Link URL, see :func:`parse_url`.
    target_system : int
        MAVLink system id of the vehicle.
    source_system, source_component : int
        Our ids (onboard computer: component 191, MAV_COMP_ID_ONBOARD_COMPUTER).

    Attributes
    ----------
    command_answers : int
        COMMAND_ACKs so far that answered a command request of this link waiting for one: a
        counter that only grows, counted by each link where its acks are delivered (the asyncio
        loop). pymavlink: an ack that resolves the waiting try of a request (IN_PROGRESS
        included), or the last ack owed to a finished request that the next request of the same
        command waited for (``PymavlinkLink._on_command_ack``). MAVSDK, which matches acks to
        its commands itself: the first ack of each request of the link (the one MAVSDK took as
        its answer) as the link's own COMMAND_ACK watch hands it to the loop, not those of the
        requests MAVSDK sends by itself at start-up (``MavsdkLink._ack_seen``, which says what
        the runner's deferral can and cannot order there). The flight runner compares it at
        each state it handles in the loop: when it moved, an ack came with this state and the
        task waiting for it (arm, OFFBOARD, disarm) is woken, so the runner sends the state's
        setpoint after that task's step (``call_soon``); in a lockstep simulation the command
        then reaches the vehicle ahead of the setpoint, in the same turn, and the flight repeats
        bit for bit. A plain attribute, not a property: the runner reads it at every state (a
        property costs 40 ns more a read).
    """

    #: short name, as in the flight file's ``link.transport``
    name: str = ""
    #: the messages that make a state sample, asked for at the telemetry rate
    state_streams: tuple = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
    #: streams PX4 sends on an onboard link by default that the link does not use: switched off
    #: in preflight (fewer wake-ups and datagrams for the control loop)
    unused_streams: tuple = ()

    def __init__(self, url: str, target_system: int = 1, source_system: int = 245, source_component: int = 191):
        self.url = url
        self.target_system = int(target_system)
        self.target_component = 1
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self.status = VehicleStatus()
        self.stats = LinkStats()
        self.command_answers = 0  # see the class docstring; each link counts its own
        self._state: StateSample | None = None
        self._on_state: Callable[[StateSample], None] | None = None
        # assembling samples (see _state_attitude / _state_position)
        self._pv = None  # (vehicle time s, p, v) newest position / velocity
        self._pv_prev_t = None  # vehicle time of the position sample before it
        self._pending_att = None  # an attitude waiting for the position of its own tick
        self._att_rx = -math.inf  # perf_counter of the last attitude message
        self._att_t = None  # vehicle time of the last attitude, s
        self._att_tol = 0.002  # s: a position this close to an attitude is of its tick
        #: what the stream set-up did for each message (:meth:`request_streams`): ``ACCEPTED``,
        #: the refusal (``DENIED``, ``FAILED``, ...), or why nothing was confirmed
        self.stream_report: dict[str, str] = {}
        #: the last command answers, ``(time.monotonic(), text)``, newest last (late and second
        #: acks named with the request they answer)
        self.ack_log: list[tuple[float, str]] = []

    # ----------------------------------------------------------------- lifecycle
    @abc.abstractmethod
    async def connect(self, timeout: float) -> None:
        """Open the link and wait for the first vehicle HEARTBEAT (:class:`LinkTimeout`)."""

    async def wait_heartbeat(self, timeout: float) -> None:
        """Wait until a HEARTBEAT newer than the call arrives (:class:`LinkTimeout`)."""
        t0 = time.monotonic()
        n0 = self.status.heartbeats
        while self.status.heartbeats == n0:
            if time.monotonic() - t0 > timeout:
                raise LinkTimeout(f"no heartbeat from {self.url} within {timeout:g} s")
            await asyncio.sleep(0.02)

    @abc.abstractmethod
    async def close(self) -> None:
        """Release the link (idempotent)."""

    # ----------------------------------------------------------------- telemetry
    @abc.abstractmethod
    async def request_streams(self, rates_hz: dict[str, float]) -> dict[str, bool]:
        """Ask for each message (by MAVLink name) at its rate in Hz; returns name -> accepted.

        Each message's own answer decides (an ack is never taken from another request), and
        :attr:`stream_report` says what it was (:meth:`stream_report_text`)."""

    def stream_report_text(self, names=None) -> str:
        """``"NAME: WHAT; ..."`` from :attr:`stream_report` for ``names`` (default: all)."""
        rep = self.stream_report
        names = list(rep) if names is None else list(names)
        return "; ".join(f"{n}: {rep.get(n, 'not asked')}" for n in names)

    async def request_autopilot_version(self, timeout: float = 1.5) -> bool:
        """Ask for AUTOPILOT_VERSION (MAV_CMD_REQUEST_MESSAGE 148) and wait up to ``timeout`` s for
        it (``status.flight_sw_version`` / ``capabilities``); True if it came. A link that cannot
        ask returns False (the version stays unknown)."""
        return False

    def on_state(self, callback: Callable[[StateSample], None] | None) -> None:
        """Call ``callback(sample)`` once for each fresh state, newest only.

        The callback runs synchronously where the sample is decoded (the asyncio loop for the
        pymavlink link; MAVSDK's callback thread or the loop for the MAVSDK link, see there). It
        must not block.
        """
        self._on_state = callback

    def latest_state(self) -> StateSample | None:
        """The newest state sample, or None before the first one."""
        return self._state

    # ----------------------------------------------------------------- setpoints
    @abc.abstractmethod
    def send_rate_setpoint(self, w_v: Sequence[float], thrust: float, stamp_ms: int) -> None:
        """SET_ATTITUDE_TARGET: body rates ``w_v`` (rad/s, FRD), collective thrust 0..1."""

    def stop_setpoints(self) -> None:
        """The client stops streaming (an abort): make sure nothing keeps resending (default: nothing to do)."""

    @abc.abstractmethod
    def send_torque_setpoint(self, torque: Sequence[float], thrust: float, stamp_ms: int) -> None:
        """SET_ACTUATOR_CONTROL_TARGET group 0: normalized torque -1..1 (roll, pitch, yaw), thrust 0..1."""

    # ----------------------------------------------------------------- commands
    @abc.abstractmethod
    async def arm(self, force: bool = False) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM 1 (force: param2 21196)."""

    @abc.abstractmethod
    async def disarm(self, force: bool = False) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM 0 (force: param2 21196, also in the air)."""

    @abc.abstractmethod
    async def set_mode(self, mode: Mode) -> None:
        """MAV_CMD_DO_SET_MODE to a PX4 mode (:class:`Mode`)."""

    # ----------------------------------------------------------------- state samples
    def _publish(self, t: float, stamp_ms: int, p, v, q, w, t_rx: float, source: str) -> None:
        """Deliver one complete sample (link specific: the newest-only hand-over)."""
        raise NotImplementedError

    def _state_attitude(self, t: float, stamp_ms: int, q, w, t_rx: float) -> None:
        """An attitude sample (ATTITUDE_QUATERNION): publish it with the position of the same tick.

        A vehicle sends the attitude and the position of one tick back to back (PX4, the mock;
        in either order). If the newest position is from this tick (within half an attitude
        period) the sample is complete now. If it is not, but the position stream has been
        running in step with the attitude (its last two samples one attitude period apart, the
        newest from the previous attitude's tick; or nothing is known yet), the sample waits for
        the position that follows (:meth:`_state_position`); otherwise (a slower or out-of-phase
        position stream) it goes out at once with the newest position. A waiting attitude
        overtaken by the next one goes out then, with the newest position.

        The decision looks at the last two ticks only, never at a longer history: the same
        messages give the same samples however the link started (a lockstep run repeats bit for
        bit; a flag that, once an attitude had been overtaken while the streams were being set
        up, stopped all waiting made runs differ by one tick of position).
        """
        self._att_rx = t_rx
        t_prev = self._att_t
        self._att_t = t
        pa = self._pending_att
        if pa is not None:  # overtaken: the position of its tick did not come
            self._pending_att = None
            pv = self._pv
            self._publish(pa[0], pa[1], pv[1], pv[2], pa[2], pa[3], pa[4], "ATTITUDE_QUATERNION")
        pv = self._pv
        if pv is None:
            return  # no position yet: not a complete state
        period = t - t_prev if t_prev is not None and 0.0 < t - t_prev < 0.1 else 0.004
        tol = max(5e-4, 0.5 * period)
        self._att_tol = tol
        tp = pv[0]
        if tp >= t - tol:
            self._publish(t, stamp_ms, pv[1], pv[2], q, w, t_rx, "ATTITUDE_QUATERNION")
            return
        tpp = self._pv_prev_t
        in_step = t_prev is None or tpp is None or (
            abs(tp - t_prev) <= tol and abs((tp - tpp) - period) <= tol)
        if in_step:
            self._pending_att = (t, stamp_ms, q, w, t_rx)
        else:
            self._publish(t, stamp_ms, pv[1], pv[2], q, w, t_rx, "ATTITUDE_QUATERNION")

    def _state_position(self, t: float, p, v) -> None:
        """A position / velocity sample (LOCAL_POSITION_NED or ODOMETRY), NED; completes a waiting attitude."""
        pv = self._pv
        if pv is not None:
            if t < pv[0] - 5e-4:
                return  # older than what we have
            if t > pv[0] + 5e-4:
                self._pv_prev_t = pv[0]
        self._pv = (t, p, v)
        pa = self._pending_att
        if pa is not None and t >= pa[0] - self._att_tol:
            self._pending_att = None
            self._publish(pa[0], pa[1], p, v, pa[2], pa[3], pa[4], "ATTITUDE_QUATERNION")

    # ----------------------------------------------------------------- helpers
    @property
    def heartbeat_age(self) -> float:
        """Seconds since the last vehicle HEARTBEAT (inf before the first)."""
        return time.monotonic() - self.status.heartbeat_time

    def describe(self) -> dict:
        """Link facts for meta.json."""
        return {"transport": self.name, "url": self.url, "target_system": self.target_system,
                "source_system": self.source_system, "source_component": self.source_component}
