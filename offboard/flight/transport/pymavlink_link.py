"""Direct MAVLink link with pymavlink's MAVLink objects, read in the asyncio loop (lowest latency).

The socket (UDP) or the serial port is non-blocking and registered with ``loop.add_reader``: when
it becomes readable the callback drains every datagram, decodes each message with pymavlink's
MAVLink 2 parser (``pymavlink.dialects.v20.common``), keeps only the newest sample of each message
and, if a fresh state completed, calls the client's ``on_state`` callback once, synchronously, in
the same callback. So the path from "socket readable" to "setpoint sent" has no queue, no task
switch and no thread hop.

What the link does for the client (PX4 / MAVSDK conventions, DESIGN.md):

- HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER (component 191 by default);
- SET_MESSAGE_INTERVAL (MAV_CMD_SET_MESSAGE_INTERVAL, 511) for the streams it needs;
- COMMAND_LONG with an ack wait and retries, 0.5 s x 3 tries (``confirmation`` counts the
  retries; an IN_PROGRESS ack extends the wait without resending); each COMMAND_ACK is matched
  to its own request, also when it comes late or twice (:meth:`PymavlinkLink.command_long`);
- each SET_ATTITUDE_TARGET / SET_ACTUATOR_CONTROL_TARGET carries the ``time_boot_ms`` of the
  state it was computed from (that is how a lockstep simulator knows the client has answered);
- optional MAVLink 2 signing (:meth:`PymavlinkLink.setup_signing`, as pymavlink's mavutil):
  everything sent is signed, and incoming frames that are unsigned, wrongly signed or replayed
  are dropped (:class:`offboard.link.signing.SignatureVerifier`); PX4 gained signing in 2026, the
  mock FCU signs and verifies with ``--signing-key`` (docs/reliability.md);
- hostile input: a datagram from another address than the vehicle's, a message from another
  system or component, a frame that does not decode and a state with NaN / inf are dropped and
  counted (``stats.rx_foreign``, ``stats.rx_bad``); each datagram is parsed on its own.

State samples: each ATTITUDE_QUATERNION (attitude and body rates, the fast part of the state)
triggers one sample, with the position and velocity of the newest LOCAL_POSITION_NED or
ODOMETRY (whichever is newer). This is also the message a lockstep simulator waits on (the
mock FCU stops after each ATTITUDE_QUATERNION until a setpoint answers it). A vehicle that
streams no ATTITUDE_QUATERNION (none for 0.2 s) is served from ODOMETRY alone, which carries the
whole state. A sample whose vehicle time is not newer than the last one is not a fresh state
(one control step per sample). :meth:`PymavlinkLink.request_streams` sends the
SET_MESSAGE_INTERVAL commands of the two state streams back to back, so that a vehicle that
starts each schedule when the command arrives (PX4) sends the position in the same tick as the
attitude, and matches each ack to its own request (one request or group of a command id in
flight at a time; the acks a finished request may still get are waited for before the next).
"""

from __future__ import annotations

import asyncio
import collections
import math
import os
import socket
import time
from typing import Sequence

from pymavlink.dialects.v20 import common as mavlink2

from offboard import native as _native
from offboard.link.mavlink_codec import FrameCodec
from offboard.link.signing import SignatureVerifier, Verdict

from .base import (
    DUPLICATE_ACK_WINDOW,
    LATE_ACK_WINDOW,
    LATE_ACK_WINDOW_MAX,
    MAV_AUTOPILOT_PX4,
    MAV_RESULT_NAMES,
    PWM_MAX_US,
    PWM_MIN_US,
    PX4_DOUBLE_ACKED,
    CommandRejected,
    LinkError,
    LinkTimeout,
    Mode,
    StateSample,
    Transport,
    motor_fractions,
    parse_url,
    px4_mode_name,
)

__all__ = ["PymavlinkLink", "COMMAND_TIMEOUT", "COMMAND_RETRIES", "STREAM_RETRIES", "FastCodec",
           "LATE_ACK_WINDOW", "DUPLICATE_ACK_WINDOW"]

#: ack wait per try (s) and number of tries, as MAVSDK's MavlinkCommandSender
COMMAND_TIMEOUT = 0.5
COMMAND_RETRIES = 3
#: tries of each stream set-up request (SET_MESSAGE_INTERVAL): more than a command's, the
#: flight needs every one and a retry costs only time before arming (30 % uplink loss loses
#: 3 tries of one request in 2.7 % of the requests, 5 tries in 0.24 %)
STREAM_RETRIES = 5

_MAV_TYPE_ONBOARD_CONTROLLER = 18
_MAV_AUTOPILOT_INVALID = 8
_MAV_STATE_ACTIVE = 4
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
_MAV_CMD_DO_SET_MODE = 176
_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_MAV_CMD_REQUEST_MESSAGE = 512
_MAV_RESULT_ACCEPTED = 0
_MAV_RESULT_IN_PROGRESS = 5
_FORCE_MAGIC = 21196.0
_ATTITUDE_IGNORE = 128  # SET_ATTITUDE_TARGET type_mask: use the body rates and the thrust
_Q_UNUSED = (1.0, 0.0, 0.0, 0.0)
#: ODOMETRY child frames whose velocity is already in world (local) axes; any other is body
_WORLD_VELOCITY_FRAMES = (1, 20)  # MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD


class FastCodec(FrameCodec):
    """:class:`offboard.link.mavlink_codec.FrameCodec` for the control loop's own messages.

    pymavlink's byte-by-byte parser costs about 10 us per message and its packer 5 us, most of
    the link's CPU at 250 Hz. ATTITUDE_QUATERNION, LOCAL_POSITION_NED and ACTUATOR_OUTPUT_STATUS
    are read, SET_ATTITUDE_TARGET and SET_ACTUATOR_CONTROL_TARGET written with one ``struct``
    call each, byte for byte as pymavlink would (tests compare both), also inside a datagram of
    several frames (:meth:`FrameCodec.decode_frames`, see :meth:`PymavlinkLink._read_datagrams`).
    Signed frames, MAVLink 1 and a bad CRC go to pymavlink's parser. With the compiled kernels
    built (``offboard/native/codec.c``) the codec's methods are the C ones (the same values and
    bytes; :mod:`offboard.link.mavlink_codec`); with signing on the link does not use the codec at all.
    """

    IN = (mavlink2.MAVLink_attitude_quaternion_message, mavlink2.MAVLink_local_position_ned_message,
          mavlink2.MAVLink_actuator_output_status_message,
          # the status the vehicle streams beside the state (1-10 Hz): through pymavlink's parser
          # each cost 0.2-0.4 ms before the state of the same instant could be handled (the
          # 10 Hz tail of the state's latency, issue 16)
          mavlink2.MAVLink_heartbeat_message, mavlink2.MAVLink_sys_status_message,
          mavlink2.MAVLink_extended_sys_state_message, mavlink2.MAVLink_servo_output_raw_message)
    OUT = (mavlink2.MAVLink_set_attitude_target_message, mavlink2.MAVLink_set_actuator_control_target_message)

    def __init__(self, mav) -> None:
        super().__init__(mav, decode=self.IN, encode=self.OUT)


_ID_AQ = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_ID_LPOS = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_ID_AOS = mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS
_ID_SAT = mavlink2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
_ID_SACT = mavlink2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET
_ID_STATUSTEXT = mavlink2.MAVLINK_MSG_ID_STATUSTEXT
_PWM_MIN, _PWM_SPAN = PWM_MIN_US, PWM_MAX_US - PWM_MIN_US
#: udpin: datagrams from an address other than the vehicle's are dropped (counted in
#: ``stats.rx_foreign``); the vehicle may move to a new address only after this many seconds
#: of silence from the old one (a rebooted vehicle), s
PEER_HOLD = 2.0
#: datagrams read per batch before they are handled (the drain goes on until EAGAIN)
_RX_BATCH = 64
_native_codec = _native.load("codec")
#: the compiled reader (``offboard.native._codec.recv_all``), or None: then ``sock.recvfrom``
_recv_all = None if _native_codec is None else _native_codec.recv_all


class _AckTimeout(Exception):
    """No COMMAND_ACK within one try's timeout (internal to ``command_long``)."""


def _expire(fut) -> None:
    if not fut.done():
        fut.set_exception(_AckTimeout())


def _renew(queue, fut, loop):
    """A new future in place of an expired one in an ack queue (the same place: the acks of one
    request's tries answer that request, whichever try they answer)."""
    new = loop.create_future()
    try:
        queue[queue.index(fut)] = new
    except ValueError:
        queue.appendleft(new)
    return new


class _AckChannel:
    """The COMMAND_ACK bookkeeping of one command id (see :meth:`PymavlinkLink.command_long`).

    Attributes
    ----------
    lock : asyncio.Lock
        One request of this command id at a time (as MAVSDK's MavlinkCommandSender).
    waiters : deque of futures
        The request's futures, answered in order.
    owed : deque of (expiry, label, kind, stream)
        Acks a finished request may still get (a try whose ack did not come in time: ``"try"``;
        the second ack of a vehicle that answers twice: ``"dup"``), each until ``expiry``
        (``time.monotonic()`` s). Such an ack is the finished request's, never the next one's.
    duplicates : bool
        The vehicle was seen to answer one request of this command twice.
    label : str
        The request in progress (or the last one).
    last_final, last_label, last_result
        ``time.monotonic()``, request and MAV_RESULT of the last final ack that answered a request.
    second, second_fut
        The second ack's result of the last request (None before it came), and the future a
        request waiting for it (:meth:`PymavlinkLink._request`) is woken by.
    drained : future or None
        Set when ``owed`` empties (wakes a request waiting in :meth:`PymavlinkLink._settle`).
    """

    __slots__ = ("lock", "waiters", "owed", "duplicates", "label", "last_final", "last_label", "last_result",
                 "second", "second_fut", "drained")

    def __init__(self) -> None:
        self.lock = asyncio.Lock()
        self.waiters: collections.deque = collections.deque()
        self.owed: collections.deque = collections.deque()
        self.duplicates = False
        self.label = ""
        self.last_final = -math.inf
        self.last_label = ""
        self.last_result = -1
        self.second = None
        self.second_fut = None
        self.drained = None

    def expire(self, now: float) -> None:
        owed = self.owed
        if owed and owed[0][0] <= now:
            kept = [e for e in owed if e[0] > now]
            owed.clear()
            owed.extend(kept)

    def next_expiry(self) -> float:
        return min(e[0] for e in self.owed)


def _msg_id(name: str) -> int:
    try:
        return int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name.upper()}"))
    except AttributeError:
        raise LinkError(f"unknown MAVLink message {name!r}") from None


class PymavlinkLink(Transport):
    """MAVLink over UDP or serial with pymavlink, in the asyncio loop (see the module docstring).

    Parameters
    ----------
    url : str
        ``udpin://HOST:PORT`` (listen; the peer is whoever the vehicle's packets come from),
        ``udpout://HOST:PORT`` (send to; binds an ephemeral port), ``tcpin://HOST:PORT`` (accept
        one connection), ``tcpout://HOST:PORT`` (connect), ``serial:///dev/DEV:BAUD``.
    target_system : int
        Vehicle system id (the vehicle's autopilot is component 1).
    source_system, source_component : int
        Our MAVLink ids.
    """

    name = "pymavlink"
    state_streams = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
    unused_streams = ("ATTITUDE", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "ODOMETRY", "VFR_HUD", "ALTITUDE",
                      "ATTITUDE_TARGET", "TIMESYNC", "GPS_RAW_INT")

    def __init__(self, url: str, target_system: int = 1, source_system: int = 245, source_component: int = 191):
        super().__init__(url, target_system, source_system, source_component)
        self.scheme, self.host, self.port = parse_url(url)
        self.mav = mavlink2.MAVLink(None, srcSystem=self.source_system, srcComponent=self.source_component)
        self.mav.robust_parsing = True
        self._sock: socket.socket | None = None
        self._serial = None
        self._stream = None  # connected TCP socket
        self._fd: int | None = None
        self._peer = None
        self._peer_rx = -math.inf  # perf_counter time of the last message from the vehicle's address
        self._parser = self.mav  # decoder (a separate key-less one once signing is on)
        self._verifier: SignatureVerifier | None = None
        self._allow_unsigned = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._hb_handle: asyncio.TimerHandle | None = None
        self._acks: dict[int, _AckChannel] = {}  # command id -> its requests and owed acks
        self._rtt_exact = 0.0  # longest answer time of a request answered in its first try, s
        self._rtt_bound = 0.0  # longest time from a first try to its request's answer, s
        self._closed = False
        self._last_t = -math.inf
        self._seq = 0
        self._handlers = {
            mavlink2.MAVLINK_MSG_ID_ODOMETRY: self._on_odometry,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._on_attitude,
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._on_local_position,
            mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mavlink2.MAVLINK_MSG_ID_COMMAND_ACK: self._on_command_ack,
            mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self._on_sys_status,
            mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._on_extended_sys_state,
            mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._on_actuator_output_status,
            mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._on_servo_output_raw,
            mavlink2.MAVLINK_MSG_ID_STATUSTEXT: self._on_statustext,
            mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._on_autopilot_version,
        }
        self._fresh: StateSample | None = None
        self._drain_fd: int | None = None  # the socket _drain was chosen for
        self._drain = None  # offboard.native._codec.recv_all for an AF_INET socket, else None
        self.codec = FastCodec(self.mav)
        self._fast_in = {_ID_AQ: self._fast_attitude, _ID_LPOS: self._fast_local_position,
                         _ID_AOS: self._fast_actuator_output_status,
                         mavlink2.MAVLINK_MSG_ID_HEARTBEAT: self._fast_heartbeat,
                         mavlink2.MAVLINK_MSG_ID_SYS_STATUS: self._fast_sys_status,
                         mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._fast_extended_sys_state,
                         mavlink2.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: self._fast_servo_output_raw}
        self._sbuf = b""  # a stream's bytes of a frame not complete yet (_read_frames_stream)
        #: a socket holding the udpin port until the link binds it (closed then), or None:
        #: :func:`offboard.link.linkurl.reserve_udp_port`
        self.port_reservation: socket.socket | None = None
        #: the compiled read path (``offboard.native._codec.Reader``), or None: see :meth:`_make_reader`
        self._creader = self._make_reader()
        #: ``offboard.native._codec.Codec.rate_setpoint`` (:meth:`send_rate_setpoint` compiled), or None
        self._rate_frame = getattr(self.codec.native, "rate_setpoint", None)

    #: the Python steps of the UDP read path that ``offboard.native._codec.Reader`` does in C
    _READ_PATH = ("_read_datagrams", "_read_frames", "_read_frames_stream", "_fast_attitude",
                  "_fast_local_position", "_fast_actuator_output_status", "_state_attitude", "_state_position",
                  "_publish")

    def _make_reader(self):
        """The compiled read path, or None (kernels not built or off, or a subclass that overrides a
        step of it).

        ``Reader.read(fd, t_rx)`` does what :meth:`_read_datagrams` does for an AF_INET socket with
        the codec on and signing off: the peer check, the skip of unused messages, the decode of
        ATTITUDE_QUATERNION / LOCAL_POSITION_NED / ACTUATOR_OUTPUT_STATUS (one frame a datagram, or
        several back to back), :meth:`_state_attitude` / :meth:`_state_position` /
        :meth:`_publish`, the motor outputs, the counters; every other datagram or frame goes to
        :meth:`_parse` at its place in the order. It keeps no state of its own: it reads and writes
        this link's attributes, so the Python path and it can alternate. Measured: the reading was
        about 900 of the 2100 Python byte codes of a 250 Hz step (bench ``fly_latency``); the
        samples are the Python's bit for bit (tests/test_native_reader.py). It reads the Python's
        batches of up to 64 datagrams with one ``recvmmsg`` each (no failing ``recvfrom`` to end
        the drain).
        """
        native = self.codec.native
        make = getattr(_native_codec, "Reader", None)
        if native is None or make is None or _recv_all is None:
            return None
        cls = type(self)
        if any(getattr(cls, name) is not getattr(PymavlinkLink, name) for name in self._READ_PATH):
            return None
        try:
            return make(self, native, StateSample, motor_fractions, self.scheme == "udpin", PEER_HOLD,
                        float(_PWM_MIN), float(_PWM_SPAN))
        except (TypeError, ValueError):  # a pymavlink whose layouts differ: the Python path
            return None

    # ================================================================= lifecycle
    async def connect(self, timeout: float) -> None:
        """Open the socket / port, start the 1 Hz heartbeat, wait for the vehicle's HEARTBEAT.

        Raises
        ------
        LinkTimeout
            ``"no heartbeat from URL within N s"``.
        LinkError
            The port cannot be bound / opened.
        """
        self._loop = asyncio.get_running_loop()
        try:
            if self.scheme == "udpin":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                s.bind((self.host, self.port))
                res, self.port_reservation = self.port_reservation, None
                if res is not None:  # the port is ours now (offboard.link.linkurl.reserve_udp_port)
                    res.close()
                self._peer = None
            elif self.scheme == "udpout":
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("0.0.0.0", 0))
                self._peer = (socket.gethostbyname(self.host), self.port)
            elif self.scheme in ("tcpin", "tcpout"):
                s = None
                self._stream = await self._tcp(timeout)
                self._fd = self._stream.fileno()
            else:
                s = None
                try:
                    import serial  # pyserial
                except ImportError:
                    raise LinkError("serial links need pyserial (pip install pyserial)") from None
                self._serial = serial.Serial(self.host, self.port, timeout=0, write_timeout=0)
                self._fd = self._serial.fileno()
        except OSError as exc:
            raise LinkError(f"cannot open {self.url}: {exc.strerror or exc}") from None
        if s is not None:
            s.setblocking(False)
            self._sock = s
            self._fd = s.fileno()
        self._loop.add_reader(self._fd, self._reader_callback())
        self._heartbeat_tick()
        await self.wait_heartbeat(timeout)

    async def _tcp(self, timeout: float) -> socket.socket:
        """A connected non-blocking TCP socket: connect (tcpout) or accept one client (tcpin)."""
        loop = self._loop
        if self.scheme == "tcpout":
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setblocking(False)
            try:
                await asyncio.wait_for(loop.sock_connect(s, (self.host, self.port)), timeout)
            except asyncio.TimeoutError:
                s.close()
                raise LinkTimeout(f"no heartbeat from {self.url} within {timeout:g} s (no TCP connection)") from None
            except OSError:
                s.close()
                raise
        else:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((self.host, self.port))
            ls.listen(1)
            ls.setblocking(False)
            try:
                s, _ = await asyncio.wait_for(loop.sock_accept(ls), timeout)
            except asyncio.TimeoutError:
                raise LinkTimeout(f"no heartbeat from {self.url} within {timeout:g} s (nobody connected)") from None
            finally:
                ls.close()
            s.setblocking(False)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return s

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._hb_handle is not None:
            self._hb_handle.cancel()
        if self._loop is not None and self._fd is not None:
            try:
                self._loop.remove_reader(self._fd)
            except (ValueError, OSError):
                pass
        for ch in self._acks.values():
            for fut in ch.waiters:
                if not fut.done():
                    fut.cancel()
            if ch.drained is not None and not ch.drained.done():
                ch.drained.set_result(None)  # a request settling: nothing more will come
        if self._sock is not None:
            self._sock.close()
        if self._serial is not None:
            self._serial.close()
        if self._stream is not None:
            self._stream.close()

    @property
    def local_port(self) -> int | None:
        """Port the UDP socket is bound to (None for serial)."""
        return self._sock.getsockname()[1] if self._sock is not None else None

    def setup_signing(self, secret_key: bytes, sign_outgoing: bool = True, allow_unsigned_callback=None,
                      initial_timestamp: int | None = None, link_id: int = 0) -> None:
        """Enable MAVLink 2 signing (as ``mavutil.mavfile.setup_signing``).

        Parameters
        ----------
        secret_key : bytes
            32-byte shared key.
        sign_outgoing : bool
            Sign what we send.
        allow_unsigned_callback : callable(mav, msgId) -> bool, optional
            Accept some unsigned incoming messages.
        initial_timestamp : int, optional
            In 10 us units since 2015-01-01; default now.
        link_id : int
            Signing link id.
        """
        if len(secret_key) != 32:
            raise ValueError("a MAVLink 2 signing key has 32 bytes")
        sig = self.mav.signing
        sig.secret_key = bytes(secret_key)
        sig.sign_outgoing = bool(sign_outgoing)
        sig.allow_unsigned_callback = allow_unsigned_callback
        sig.link_id = int(link_id)
        if initial_timestamp is None:
            epoch_offset = 1420070400
            initial_timestamp = int((max(time.time(), epoch_offset) - epoch_offset) * 100 * 1000)
        sig.timestamp = int(initial_timestamp)
        # Incoming frames are verified by offboard.link.signing (signature first, then the replay
        # check), not by pymavlink's decoder, which records a stream's timestamp before checking
        # the signature (a forged frame could then block the vehicle's stream): the parser gets
        # no key, and the encoder (self.mav) keeps it for signing.
        self._parser = mavlink2.MAVLink(None, srcSystem=self.source_system, srcComponent=self.source_component)
        self._parser.robust_parsing = True
        self._verifier = SignatureVerifier(sig.secret_key, timestamp=sig.timestamp)
        self._allow_unsigned = allow_unsigned_callback

    # ================================================================= output
    def _write(self, buf: bytes) -> None:
        if self._sock is not None:
            peer = self._peer
            if peer is None:
                return  # udpin: nobody to talk to until the vehicle's first packet
            try:
                self._sock.sendto(buf, peer)
            except (BlockingIOError, ConnectionRefusedError, OSError):
                # a full buffer or an ICMP port-unreachable from a vanished peer: the
                # next setpoint / retry goes out again; the runner watches the heartbeat.
                pass
        elif self._stream is not None:
            try:
                self._stream.send(buf)
            except (BlockingIOError, OSError):
                pass
        elif self._serial is not None:
            try:
                os.write(self._fd, buf)
            except (BlockingIOError, OSError):
                pass

    def _pack(self, msg) -> bytes:
        """pymavlink's pack (and signature) with the sequence number advanced, as ``MAVLink.send`` does."""
        mav = self.mav
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    def send_message(self, msg) -> None:
        """Pack (and sign if enabled) one pymavlink message and send it to the vehicle."""
        self._write(self._pack(msg))

    def _heartbeat_tick(self) -> None:
        if self._closed:
            return
        self.send_message(self.mav.heartbeat_encode(
            _MAV_TYPE_ONBOARD_CONTROLLER, _MAV_AUTOPILOT_INVALID, 0, 0, _MAV_STATE_ACTIVE))
        self._hb_handle = self._loop.call_later(1.0, self._heartbeat_tick)

    def send_rate_setpoint(self, w_v: Sequence[float], thrust: float, stamp_ms: int) -> None:
        """SET_ATTITUDE_TARGET, type_mask ATTITUDE_IGNORE (128): body rates rad/s FRD, thrust 0..1.

        ``stamp_ms`` is the ``time_boot_ms`` of the state the setpoint answers. Non-finite
        values are sent as zero rates / zero thrust (never NaN to the vehicle).
        """
        rf = self._rate_frame
        if rf is not None and self.codec.available and self.mav.signing.secret_key is None:
            # the conversions and the encode below in one compiled call (``Codec.rate_setpoint``)
            self._write(rf(stamp_ms, w_v, thrust, self.target_system, self.target_component))
            self.stats.tx_setpoints += 1
            return
        p, q, r = float(w_v[0]), float(w_v[1]), float(w_v[2])
        th = float(thrust)
        # x - x is 0.0 for a finite x, NaN for NaN / inf: isfinite without its 4 calls
        if (p - p) + (q - q) + (r - r) != 0.0:
            p = q = r = 0.0
        th = 0.0 if th - th != 0.0 else (0.0 if th < 0.0 else (1.0 if th > 1.0 else th))
        if self.codec.available and self.mav.signing.secret_key is None:
            self._write(self.codec.encode(_ID_SAT, int(stamp_ms) & 0xFFFFFFFF, 1.0, 0.0, 0.0, 0.0, p, q, r, th,
                                          self.target_system, self.target_component, _ATTITUDE_IGNORE))
        else:
            msg = self.mav.set_attitude_target_encode(
                int(stamp_ms) & 0xFFFFFFFF, self.target_system, self.target_component, _ATTITUDE_IGNORE,
                _Q_UNUSED, p, q, r, th)
            self._write(self._pack(msg))
        self.stats.tx_setpoints += 1

    def send_torque_setpoint(self, torque: Sequence[float], thrust: float, stamp_ms: int) -> None:
        """SET_ACTUATOR_CONTROL_TARGET group 0: (roll, pitch, yaw) -1..1, thrust 0..1.

        ``time_usec`` = ``stamp_ms * 1000`` of the state it answers. PX4 >= 1.14 ignores this
        message (torque offboard needs uXRCE-DDS there); PX4 <= 1.13, the ANT-X firmware and
        the mock accept it.
        """
        c = [0.0] * 8
        for i in range(3):
            v = float(torque[i])
            c[i] = 0.0 if not math.isfinite(v) else (-1.0 if v < -1.0 else (1.0 if v > 1.0 else v))
        th = float(thrust)
        c[3] = 0.0 if not math.isfinite(th) else (0.0 if th < 0.0 else (1.0 if th > 1.0 else th))
        if self.codec.available and self.mav.signing.secret_key is None:
            self._write(self.codec.encode(_ID_SACT, int(stamp_ms) * 1000, *c, 0, self.target_system,
                                          self.target_component))
        else:
            msg = self.mav.set_actuator_control_target_encode(
                int(stamp_ms) * 1000, 0, self.target_system, self.target_component, c)
            self._write(self._pack(msg))
        self.stats.tx_setpoints += 1

    # ================================================================= commands
    def _channel(self, command: int) -> _AckChannel:
        ch = self._acks.get(command)
        if ch is None:
            ch = self._acks[command] = _AckChannel()
        return ch

    @property
    def late_ack_window(self) -> float:
        """How long (s) after its last try a finished request's owed acks are waited for:
        ``LATE_ACK_WINDOW``, or twice the longest answer time seen, up to ``LATE_ACK_WINDOW_MAX``.

        The answer time is exact for a request answered in its first try; one answered after
        several tries may have been answered to any of them, so its time from the first try
        (an upper bound) counts only while no exact one was seen (a link slower than the
        timeout: no first try is ever answered in time)."""
        lat = self._rtt_exact if self._rtt_exact > 0.0 else self._rtt_bound
        return min(LATE_ACK_WINDOW_MAX, max(LATE_ACK_WINDOW, 2.0 * lat))

    def _note_latency(self, dt: float, exact: bool) -> None:
        if exact:
            self._rtt_exact = max(self._rtt_exact, dt)
        else:
            self._rtt_bound = max(self._rtt_bound, dt)

    def _expects_duplicate(self, ch: _AckChannel, command: int) -> bool:
        return ch.duplicates or (command in PX4_DOUBLE_ACKED and self.status.autopilot == MAV_AUTOPILOT_PX4)

    def _note_ack(self, text: str) -> None:
        log = self.ack_log
        log.append((time.monotonic(), text))
        del log[:-50]

    async def _settle(self, ch: _AckChannel) -> None:
        """Wait until no ack of an earlier request of this command id can still come: each owed
        ack arrived (taken as the earlier request's, ``stats.late_acks``) or its window passed."""
        loop = self._loop
        while True:
            now = time.monotonic()
            ch.expire(now)
            if not ch.owed or self._closed:
                return
            fut = ch.drained = loop.create_future()
            try:
                await asyncio.wait_for(fut, max(0.0, ch.next_expiry() - now) + 1e-3)
            except asyncio.TimeoutError:
                pass
            finally:
                ch.drained = None

    def _owe(self, ch: _AckChannel, label: str, sent: list, answered: bool, stream: str | None,
             command: int) -> None:
        """After a request: the acks its unanswered tries may still get become owed (see
        :class:`_AckChannel`; the second ack of the answered try is owed by :meth:`_on_command_ack`
        as the first comes, since both may come in one read)."""
        if sent:
            per_try = 2 if self._expects_duplicate(ch, command) else 1
            n = (len(sent) - (1 if answered else 0)) * per_try
            expiry = sent[-1] + self.late_ack_window
            ch.owed.extend((expiry, label, "try", stream) for _ in range(n))

    async def command_long(self, command: int, params: Sequence[float] = (), name: str = "",
                           timeout: float = COMMAND_TIMEOUT, retries: int = COMMAND_RETRIES,
                           stream: str | None = None) -> int:
        """Send COMMAND_LONG and wait for its COMMAND_ACK; resend on silence.

        Returns the MAV_RESULT (ACCEPTED = 0). An IN_PROGRESS ack is not final: the wait goes on
        (without resending) for another ``timeout``.

        How an ack is matched to its request. COMMAND_ACK names the command id and our ids
        (``target_system`` / ``target_component``), but no parameter and, for COMMAND_LONG, no
        sequence number: two requests of one command id cannot be told apart by their acks
        (two SET_MESSAGE_INTERVAL for different messages, two DO_SET_MODE to different modes).
        Matched first in, first out, an ack that came after its try had timed out (a slow link,
        > ``timeout``) was taken by the next request of the same id, and PX4's second ack of a
        DO_SET_MODE by the next mode change: a request "confirmed" by another's answer, a
        refusal reported for the wrong message (issue 12). So, per command id:

        - one request at a time (a lock; MAVSDK's MavlinkCommandSender does the same);
        - the acks of a request's tries all answer that request (its tries are one request);
        - when a request ends, the acks its tries may still get are *owed*: tries without an
          answer (each try that timed out), and the second ack of a vehicle that answers twice
          (PX4's DO_SET_MODE, ``DUPLICATE_ACK_WINDOW``; any command the vehicle was seen
          answering twice). The next request of that id first waits until every owed ack came
          (each is the earlier request's: ``stats.late_acks`` / ``second_acks``, ``ack_log``) or its window
          passed (:attr:`late_ack_window`, from the longest answer time seen), so that every
          ack it then gets is its own. This costs time only after a timeout or a double ack;
          the hot path (setpoints, state) is untouched. An ack no request waits for and none is
          owed is counted in ``stats.stray_acks``;
        - a vehicle seen answering this command twice gets its second ack waited for after an
          ACCEPTED one (up to ``DUPLICATE_ACK_WINDOW``), and that second ack is the verdict:
          PX4 acks DO_SET_MODE ACCEPTED when it receives it and then with the commander's
          verdict (TEMPORARILY_REJECTED for a mode it refuses). The first mode change on a link
          cannot know that yet; the runner confirms the mode in the HEARTBEAT.

        Why not the other ways: PX4 answers in order, but a link with jitter reorders and a lost
        datagram shifts a count; ``confirmation`` is not echoed; reading the state back
        (MESSAGE_INTERVAL, the mode in the HEARTBEAT) costs a round trip or a second per request
        and exists for some commands only. An ack later than the window stays beyond any rule.

        Raises
        ------
        LinkTimeout
            No final ack after ``retries`` tries of ``timeout`` s.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        name = name or f"command {command}"
        ch = self._channel(command)
        async with ch.lock:
            await self._settle(ch)
            result, _ = await self._request(ch, command, name, timeout, retries, stream,
                                            lambda attempt: [self.mav.command_long_encode(
                                                self.target_system, self.target_component, command, attempt, *p)])
            return result

    async def _request(self, ch: _AckChannel, command: int, name: str, timeout: float, retries: int,
                       stream: str | None, encode) -> tuple[int, float]:
        """The tries of one request (the caller holds ``ch.lock`` and has settled); ``(result,
        time of the answer)``. ``encode(attempt)`` gives the message(s) of a try."""
        loop = self._loop
        queue = ch.waiters
        fut = loop.create_future()
        queue.append(fut)
        sent: list[float] = []
        answered = dup_seen = heard = False
        ch.label = name
        ch.second = None
        try:
            for attempt in range(retries):
                if attempt:
                    self.stats.command_retries += 1
                for msg in encode(attempt):
                    self.send_message(msg)
                    self.stats.tx_commands += 1
                sent.append(time.monotonic())
                while True:
                    # the ack wakes this task directly (one hop of the event loop; asyncio's
                    # wait_for + shield took three or four): what the caller sends in reaction
                    # then goes out before the setpoint of the state the ack came with, which
                    # the runner defers for it (lockstep runs depend on that order)
                    expiry = loop.call_later(timeout, _expire, fut)
                    try:
                        ack = await fut
                    except _AckTimeout:
                        fut = _renew(queue, fut, loop)  # a late ack of this try answers this request
                        break
                    finally:
                        expiry.cancel()
                    now = time.monotonic()
                    if not heard:
                        heard = True
                        self._note_latency(now - sent[0], exact=len(sent) == 1)
                    if ack.result == _MAV_RESULT_IN_PROGRESS:
                        # not final: wait on (without resending); the next ack is this command's
                        if fut in queue:
                            queue.remove(fut)
                        fut = loop.create_future()
                        queue.appendleft(fut)
                        continue
                    answered = True
                    result = int(ack.result)
                    if result == _MAV_RESULT_ACCEPTED and ch.duplicates:
                        # this vehicle answers twice: the second ack is the verdict (PX4's commander)
                        if ch.second is None:
                            sf = ch.second_fut = loop.create_future()
                            expiry = loop.call_later(DUPLICATE_ACK_WINDOW, _expire, sf)
                            try:
                                await sf
                            except _AckTimeout:
                                pass
                            finally:
                                expiry.cancel()
                                ch.second_fut = None
                        if ch.second is not None:
                            dup_seen = True
                            if ch.second != _MAV_RESULT_IN_PROGRESS:
                                result = ch.second
                    self._note_ack(f"{name}: {MAV_RESULT_NAMES.get(result, result)}"
                                   + (f" after {attempt + 1} tries" if attempt else "")
                                   + (" (second ack)" if dup_seen else ""))
                    return result, now
            self._note_ack(f"{name}: no COMMAND_ACK after {retries} tries of {timeout:g} s")
            raise LinkTimeout(f"{name}: no COMMAND_ACK from {self.url} after {retries} tries of {timeout:g} s")
        finally:
            if fut in queue:
                queue.remove(fut)
            self._owe(ch, name, sent, answered, stream, command)

    async def _command_ok(self, command: int, params: Sequence[float], name: str) -> None:
        result = await self.command_long(command, params, name)
        if result != _MAV_RESULT_ACCEPTED:
            raise CommandRejected(name, result)

    async def arm(self, force: bool = False) -> None:
        await self._command_ok(_MAV_CMD_COMPONENT_ARM_DISARM, (1.0, _FORCE_MAGIC if force else 0.0), "arm")

    async def disarm(self, force: bool = False) -> None:
        await self._command_ok(_MAV_CMD_COMPONENT_ARM_DISARM, (0.0, _FORCE_MAGIC if force else 0.0), "disarm")

    async def set_mode(self, mode: Mode) -> None:
        base = _MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_MAV_MODE_FLAG_SAFETY_ARMED if self.status.armed else 0)
        await self._command_ok(_MAV_CMD_DO_SET_MODE, (base, mode.main, mode.sub), f"set mode {mode.name}")

    async def set_message_interval(self, name: str, rate_hz: float, retries: int = COMMAND_RETRIES) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL for one message: ``rate_hz`` > 0, or 0 to stop it (-1 us)."""
        return await self._set_interval(name, rate_hz, retries) == _MAV_RESULT_ACCEPTED

    async def _set_interval(self, name: str, rate_hz: float, retries: int) -> int:
        """One SET_MESSAGE_INTERVAL request; its MAV_RESULT, recorded in ``stream_report``."""
        interval = -1.0 if rate_hz <= 0 else 1e6 / float(rate_hz)
        try:
            result = await self.command_long(_MAV_CMD_SET_MESSAGE_INTERVAL, (_msg_id(name), interval),
                                             f"SET_MESSAGE_INTERVAL {name}", retries=retries, stream=name)
        except LinkTimeout:
            self.stream_report[name] = f"no COMMAND_ACK after {retries} tries of {COMMAND_TIMEOUT:g} s"
            raise
        self.stream_report[name] = MAV_RESULT_NAMES.get(result, str(result))
        return result

    async def request_streams(self, rates_hz: dict[str, float]) -> dict[str, bool]:
        """SET_MESSAGE_INTERVAL for each stream, each ack matched to its own request.

        The acks are matched as :meth:`command_long` says (one request of the command id at a
        time, owed acks of timed-out tries waited for before the next request), so a late ack
        never confirms another message and a refusal is reported for its own message. The state
        streams (:attr:`state_streams`) go as one group, back to back, so that a vehicle that
        starts each schedule when the command arrives (PX4) sends the position in the same tick
        as the attitude: the group is taken when each of its requests got an ack in one try and
        all acks say the same (then it does not matter which ack is whose; PX4 answers in
        order, a link may reorder); otherwise its requests are sent again one at a time. The
        other streams follow one at a time, each up to ``STREAM_RETRIES`` tries.

        ``stream_report`` then names, for each message, what happened (``ACCEPTED``,
        ``FAILED``, ``DENIED``, ``no COMMAND_ACK after N tries of T s``, and ``, late: R`` when
        the vehicle's answer came after the request had given up).
        """
        group = {n: hz for n, hz in rates_hz.items() if n in self.state_streams}
        out: dict[str, bool] = {}
        if group:
            out.update(await self._set_intervals_group(group))
        for n, hz in rates_hz.items():
            if n in group:
                continue
            if self.heartbeat_age > 3.0:
                out[n] = False  # the vehicle is silent: no use waiting for each ack in turn
                self.stream_report[n] = "not sent: no HEARTBEAT for 3 s"
                continue
            try:
                out[n] = await self._set_interval(n, hz, STREAM_RETRIES) == _MAV_RESULT_ACCEPTED
            except LinkError:
                out[n] = False
        return {n: out[n] for n in rates_hz}

    async def _set_intervals_group(self, rates_hz: dict[str, float], timeout: float = COMMAND_TIMEOUT,
                                   retries: int = STREAM_RETRIES) -> dict[str, bool]:
        """SET_MESSAGE_INTERVAL for a few messages sent back to back (one phase); if not each
        got its ack in one try, all saying the same, each is asked again on its own (see
        :meth:`request_streams`)."""
        names = list(rates_hz)
        params = [(_msg_id(n), -1.0 if rates_hz[n] <= 0 else 1e6 / float(rates_hz[n])) for n in names]
        loop = self._loop
        ch = self._channel(_MAV_CMD_SET_MESSAGE_INTERVAL)
        results = None
        async with ch.lock:
            await self._settle(ch)
            if not self._expects_duplicate(ch, _MAV_CMD_SET_MESSAGE_INTERVAL) and len(names) > 1:
                futs = [loop.create_future() for _ in names]
                ch.waiters.extend(futs)
                label = "SET_MESSAGE_INTERVAL " + " + ".join(names)
                ch.label = label
                t_sent = time.monotonic()
                try:
                    for mid, interval in params:
                        self.send_message(self.mav.command_long_encode(
                            self.target_system, self.target_component, _MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                            float(mid), float(interval), 0.0, 0.0, 0.0, 0.0, 0.0))
                        self.stats.tx_commands += 1
                    done, _ = await asyncio.wait(futs, timeout=timeout)
                finally:
                    for f in futs:
                        if f in ch.waiters:
                            ch.waiters.remove(f)
                        if not f.done():
                            f.cancel()
                got = [int(f.result().result) for f in futs if f.done() and not f.cancelled()
                       and f.exception() is None]
                if got:
                    self._note_latency(time.monotonic() - t_sent, exact=True)
                missing = len(names) - len(got)
                if missing:
                    expiry = t_sent + self.late_ack_window
                    ch.owed.extend((expiry, label, "try", None) for _ in range(missing))
                if not missing and len(set(got)) == 1:
                    results = {n: got[0] for n in names}
                    self._note_ack(f"{label}: {MAV_RESULT_NAMES.get(got[0], got[0])} each")
                else:
                    self._note_ack(f"{label}: {len(got)} of {len(names)} acks "
                                   f"({', '.join(MAV_RESULT_NAMES.get(r, str(r)) for r in got)}): asked one at a time")
        if results is not None:
            for n, r in results.items():
                self.stream_report[n] = MAV_RESULT_NAMES.get(r, str(r))
            return {n: r == _MAV_RESULT_ACCEPTED for n, r in results.items()}
        out = {}
        for n in names:
            try:
                out[n] = await self._set_interval(n, rates_hz[n], retries) == _MAV_RESULT_ACCEPTED
            except LinkError:
                out[n] = False
        return out

    # ================================================================= input
    def _reader_callback(self):
        """What the loop calls when the socket or port is readable: :meth:`_readable`, or the
        compiled reader's ``readable`` (the same steps in C, offboard/native/codec.c) when there is
        one and neither this class nor this object has a ``_readable`` of its own."""
        cr = self._creader
        if cr is None or type(self)._readable is not PymavlinkLink._readable or "_readable" in self.__dict__:
            return self._readable
        return cr.readable

    def _readable(self) -> None:
        """Reader callback: drain the socket, decode, then one state callback for the newest sample."""
        t_rx = time.perf_counter()
        cr = self._creader
        if cr is None or not cr.read(self._fd, t_rx):  # the compiled path, if it applies (_make_reader)
            self._read_python(t_rx)
        s = self._fresh
        if s is not None:
            self._fresh = None
            cb = self._on_state
            if cb is not None:
                cb(s)

    def _read_python(self, t_rx: float) -> None:
        """Read what is waiting in Python (where the compiled ``Reader.read`` does not apply)."""
        if self._sock is not None:
            self._read_datagrams(self._sock, t_rx)
        else:
            self._read_stream(t_rx)

    def _read_datagrams(self, sock: socket.socket, t_rx: float) -> None:
        """Every datagram waiting on the UDP socket, each parsed on its own.

        Unsigned MAVLink 2 datagrams take the fast path (:class:`FastCodec`): a single frame or
        several frames back to back (the mock in lockstep, PX4's UDP transport). In such a
        datagram a frame of a message the link does not use, or of another system, is skipped
        (``stats.rx_skipped``) without being decoded, one of the state messages of the vehicle
        (system ``target_system``, component 1) is read by the codec, and any other frame
        (HEARTBEAT, COMMAND_ACK, ...) goes alone through pymavlink's parser. Anything else (a
        signed frame, MAVLink 1, bytes that are not whole frames, a bad CRC of a state frame,
        and every datagram once signing is on) is parsed whole by pymavlink.
        """
        stats = self.stats
        handlers = self._handlers
        tsys = self.target_system
        fast = self._fast_in if (self.codec.available and self.mav.signing.secret_key is None) else None
        decode = self.codec.decode
        udpin = self.scheme == "udpin"
        fd = self._fd
        if self._drain_fd != fd:  # sock.family costs an enum conversion: once per socket
            self._drain_fd = fd
            self._drain = _recv_all if sock.family == socket.AF_INET else None
        drain = self._drain
        recvfrom = sock.recvfrom
        # Until recvfrom raises EAGAIN. An ioctl(FIONREAD) probe before each recvfrom was tried
        # (2.5-5.5 us against 10-12 us for the failing recvfrom, within noise for the whole step)
        # and removed: it reads 0 for a zero-length datagram as for none, the drain then stops
        # early, and under a flood the backlog overflowed the socket buffer (tests/test_fuzz.py:
        # 673 of 50,000 hostile datagrams lost, deterministic). The compiled
        # ``offboard.native._codec.recv_all`` reads them in batches of _RX_BATCH without the failing
        # recvfrom's exception and 64 KiB allocation (12 -> 2 us, measured under load 8).
        while True:
            if drain is not None:
                batch = drain(fd, _RX_BATCH)
            else:  # every datagram waiting, then their handling (as the compiled reader's batch)
                batch = []
                append = batch.append
                while True:
                    try:
                        append(recvfrom(65536))
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        # e.g. ECONNREFUSED after an ICMP unreachable: nothing to read now.
                        break
            for data, addr in batch:
                n = len(data)
                stats.rx_bytes += n
                peer = self._peer
                if addr != peer and peer is not None and (not udpin or t_rx - self._peer_rx < PEER_HOLD):
                    stats.rx_foreign += 1  # not from the vehicle's address: cannot change the flight
                    continue
                # A datagram holding exactly one message we do not use is not decoded at all (PX4
                # and the mock send one message per datagram; decoding is most of the link's cost).
                if n > 8:
                    b0 = data[0]
                    if b0 == 0xFD:
                        if n == 12 + data[1] + (13 if data[2] & 1 else 0):
                            mid = data[7] | data[8] << 8 | data[9] << 16
                            if mid not in handlers or data[5] != tsys:
                                stats.rx_skipped += 1
                                continue
                            if fast is not None and data[6] == 1:
                                h = fast.get(mid)
                                if h is not None:
                                    vals = decode(data)
                                    if vals is not None:
                                        stats.rx_messages += 1
                                        h(vals, t_rx)
                                        if udpin:
                                            self._peer = addr
                                            self._peer_rx = t_rx
                                        continue
                        elif fast is not None and self._read_frames(data, addr, t_rx):
                            continue
                    elif b0 == 0xFE and n == 8 + data[1]:
                        if data[5] not in handlers or data[3] != tsys:
                            stats.rx_skipped += 1
                            continue
                self._parse(data, addr, t_rx)
            if drain is None or len(batch) < _RX_BATCH:
                break  # the read ended at EAGAIN

    def _read_frames(self, data: bytes, addr, t_rx: float) -> bool:
        """A datagram of several unsigned MAVLink 2 frames (see :meth:`_read_datagrams`);
        False (nothing done) if it is not one that ``FrameCodec.decode_frames`` reads."""
        frames = self.codec.decode_frames(data)
        if frames is None:
            return False
        stats = self.stats
        handlers = self._handlers
        fast = self._fast_in
        tsys = self.target_system
        accepted = False
        i = 0
        for mid, sysid, compid, vals in frames:
            start = i
            i += 12 + data[i + 1]
            if mid not in handlers or sysid != tsys:
                stats.rx_skipped += 1
            elif vals is not None and compid == 1:
                stats.rx_messages += 1
                fast[mid](vals, t_rx)
                accepted = True
            else:  # a message the link needs that the codec does not read, or another component's
                self._parse(data[start:i], addr, t_rx)
        if accepted and self.scheme == "udpin":
            self._peer = addr
            self._peer_rx = t_rx
        return True

    def _read_stream(self, t_rx: float) -> None:
        """Everything waiting on the TCP socket or the serial port (a byte stream: a frame may
        continue in the next read)."""
        while True:
            try:
                if self._stream is not None:
                    data = self._stream.recv(65536)
                    if not data:  # the vehicle closed the connection: stale telemetry follows
                        self._loop.remove_reader(self._fd)
                        break
                else:
                    data = os.read(self._fd, 4096)
                    if not data:
                        break
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self.stats.rx_bytes += len(data)
            cr = self._creader
            if cr is not None and cr.frames(data, t_rx):
                continue  # the compiled framer (offboard.native._codec.Reader.frames)
            if self.codec.available and self.mav.signing.secret_key is None:
                self._read_frames_stream(data, t_rx)
            else:
                if self._sbuf:  # a partial frame cut before signing went on: pymavlink has the rest
                    data, self._sbuf = self._sbuf + data, b""
                self._parse(data, None, t_rx)

    def _read_frames_stream(self, data: bytes, t_rx: float) -> None:
        """Bytes of a stream (serial, TCP) cut into frames, each handled as a one-frame datagram.

        pymavlink's parser reads a stream byte by byte (about 10 us a message here, several times
        that on a Cortex-A7), so its frames are cut here as pymavlink cuts them: a run of bytes
        before a start marker (0xFD, 0xFE) is one piece, a frame is its header's length (a
        signature's 13 bytes included), and a frame not complete yet waits in ``_sbuf`` for the
        next read. Each frame then goes the way of a datagram of one frame
        (:meth:`_read_datagrams`): a message the link does not use, or of another system, is
        skipped; a state or status frame of the vehicle is decoded by the codec; everything else
        (a garbage run, a bad CRC, MAVLink 1, a signed frame, other messages) goes to pymavlink's
        parser, whole and in order, which then never holds a partial frame. The compiled
        ``Reader.frames`` does the same.
        """
        buf = self._sbuf + data if self._sbuf else data
        handlers = self._handlers
        tsys = self.target_system
        fast = self._fast_in
        decode = self.codec.decode
        stats = self.stats
        n = len(buf)
        i = 0
        while i < n:
            b0 = buf[i]
            if b0 != 0xFD and b0 != 0xFE:  # a run of bytes before the next start marker
                j = i + 1
                while j < n and buf[j] != 0xFD and buf[j] != 0xFE:
                    j += 1
                self._parse(buf[i:j], None, t_rx)
                i = j
                continue
            if n - i < 3:
                break
            end = i + (12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0) if b0 == 0xFD else 8 + buf[i + 1])
            if end > n:
                break
            frame = buf[i:end]
            i = end
            if b0 == 0xFD:
                mid = frame[7] | frame[8] << 8 | frame[9] << 16
                if mid not in handlers or frame[5] != tsys:
                    stats.rx_skipped += 1
                    continue
                if frame[6] == 1:
                    h = fast.get(mid)
                    if h is not None:
                        vals = decode(frame)
                        if vals is not None:
                            stats.rx_messages += 1
                            h(vals, t_rx)
                            continue
            elif len(frame) > 8 and (frame[5] not in handlers or frame[3] != tsys):  # MAVLink 1
                stats.rx_skipped += 1
                continue
            self._parse(frame, None, t_rx)
        self._sbuf = bytes(buf[i:])

    def _parse(self, data: bytes, addr, t_rx: float) -> None:
        """pymavlink's parser over ``data`` (a whole datagram, a frame of one, or a piece of a
        byte stream), then signature, origin and handler of each message."""
        stats = self.stats
        mav = self._parser
        datagram = self._sock is not None
        if datagram:  # a datagram is parsed on its own (no half frame carried over)
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = 8  # HEADER_LEN_V1 + 2, pymavlink's initial value
        try:
            msgs = mav.parse_buffer(data)
        except Exception:  # a corrupt datagram must not end the flight
            stats.rx_bad += 1
            return
        if datagram and mav.buf_len() > 0:
            stats.rx_bad += 1  # a frame cut short by the end of the datagram
        if not msgs:
            return
        verifier = self._verifier
        handlers = self._handlers
        tsys = self.target_system
        for m in msgs:
            mid = m.get_msgId()
            if mid < 0:  # BAD_DATA: bad CRC, bad signature, truncated, unknown id
                stats.rx_bad += 1
                continue
            if verifier is not None:
                v = verifier.check(m.get_msgbuf())
                if v != Verdict.OK and not (v == Verdict.UNSIGNED and self._allow_unsigned is not None
                                            and self._allow_unsigned(mav, mid)):
                    stats.rx_bad += 1  # unsigned, wrongly signed or replayed
                    continue
            stats.rx_messages += 1
            if m.get_srcSystem() != tsys or (m.get_srcComponent() != self.target_component
                                             and mid != _ID_STATUSTEXT):
                stats.rx_foreign += 1  # another system / component: cannot change the flight
                continue
            h = handlers.get(mid)
            if h is not None:
                try:
                    h(m, t_rx)
                except Exception:  # a message that decodes but makes no sense is dropped
                    stats.rx_bad += 1
                    continue
            if addr is not None and self.scheme == "udpin":
                self._peer = addr
                self._peer_rx = t_rx

    def _publish(self, t: float, stamp_ms: int, p, v, q, w, t_rx: float, source: str) -> None:
        # one sum catches NaN and inf in any field (x - x is NaN for both): such a sample is dropped
        total = t + p[0] + p[1] + p[2] + v[0] + v[1] + v[2] + q[0] + q[1] + q[2] + q[3] + w[0] + w[1] + w[2]
        if total - total != 0.0:
            self.stats.rx_bad += 1
            return
        if t <= self._last_t:
            return  # not a fresh state (same or older vehicle time)
        self._last_t = t
        self._seq += 1
        s = StateSample(stamp_ms, t, p, v, q, w, t_rx, self._seq, source)
        if self._fresh is not None:
            self.stats.overwritten += 1
        self._fresh = s
        self._state = s
        self.stats.states += 1

    def _on_odometry(self, m, t_rx: float) -> None:
        qw, qx, qy, qz = m.q
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) or 1.0
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
        vx, vy, vz = m.vx, m.vy, m.vz
        if m.child_frame_id not in _WORLD_VELOCITY_FRAMES:
            # body (FRD) velocity -> world NED: v = R v_b
            vx, vy, vz = (
                (1 - 2 * (qy * qy + qz * qz)) * vx + 2 * (qx * qy - qw * qz) * vy + 2 * (qx * qz + qw * qy) * vz,
                2 * (qx * qy + qw * qz) * vx + (1 - 2 * (qx * qx + qz * qz)) * vy + 2 * (qy * qz - qw * qx) * vz,
                2 * (qx * qz - qw * qy) * vx + 2 * (qy * qz + qw * qx) * vy + (1 - 2 * (qx * qx + qy * qy)) * vz,
            )
        t_us = m.time_usec
        t = t_us * 1e-6
        p, v = (m.x, m.y, m.z), (vx, vy, vz)
        self._state_position(t, p, v)
        if t_rx - self._att_rx > 0.2:  # no attitude stream: ODOMETRY alone is the state
            self._publish(t, t_us // 1000, p, v, (qw, qx, qy, qz),
                          (m.rollspeed, m.pitchspeed, m.yawspeed), t_rx, "ODOMETRY")

    def _on_attitude(self, m, t_rx: float) -> None:
        self._state_attitude(m.time_boot_ms * 1e-3, m.time_boot_ms, (m.q1, m.q2, m.q3, m.q4),
                             (m.rollspeed, m.pitchspeed, m.yawspeed), t_rx)

    def _fast_attitude(self, v, t_rx: float) -> None:
        """ATTITUDE_QUATERNION from :meth:`FastCodec.decode` (time_boot_ms, q1..q4, rates, offset)."""
        ms = v[0]
        self._state_attitude(ms * 1e-3, ms, (v[1], v[2], v[3], v[4]), (v[5], v[6], v[7]), t_rx)

    def _fast_local_position(self, v, t_rx: float) -> None:
        self._state_position(v[0] * 1e-3, (v[1], v[2], v[3]), (v[4], v[5], v[6]))

    def _fast_actuator_output_status(self, v, t_rx: float) -> None:
        """ACTUATOR_OUTPUT_STATUS from :meth:`FastCodec.decode` (time_usec, active, actuator[32]).

        :func:`~offboard.flight.transport.base.motor_fractions` of actuator[0:4] with its
        operations written out for four finite outputs (fractions kept; PWM, as PX4 SITL and
        the mock send it, scaled and clamped as ``min(1, max(0, u))`` does); a non-finite
        output goes to it. Its generators were 20 of the link's 80 calls per step.
        """
        st = self.status
        a, b, c, d = v[2], v[3], v[4], v[5]
        if (a - a) + (b - b) + (c - c) + (d - d) != 0.0:  # NaN / inf among them
            st.motors = motor_fractions((a, b, c, d))
        elif -2.0 <= a <= 2.0 and -2.0 <= b <= 2.0 and -2.0 <= c <= 2.0 and -2.0 <= d <= 2.0:
            st.motors = (a, b, c, d)  # fractions, floats from struct.unpack
        else:  # PWM microseconds
            lo, span = _PWM_MIN, _PWM_SPAN
            a, b, c, d = (a - lo) / span, (b - lo) / span, (c - lo) / span, (d - lo) / span
            a = a if a > 0.0 else 0.0
            b = b if b > 0.0 else 0.0
            c = c if c > 0.0 else 0.0
            d = d if d > 0.0 else 0.0
            st.motors = (a if a < 1.0 else 1.0, b if b < 1.0 else 1.0, c if c < 1.0 else 1.0,
                         d if d < 1.0 else 1.0)
        st.motors_time = time.monotonic()
        st.motors_vehicle_t = v[0] * 1e-6
        st.motors_source = "ACTUATOR_OUTPUT_STATUS"

    def _on_local_position(self, m, t_rx: float) -> None:
        self._state_position(m.time_boot_ms * 1e-3, (m.x, m.y, m.z), (m.vx, m.vy, m.vz))

    def _on_heartbeat(self, m, t_rx: float) -> None:
        if m.get_srcComponent() != self.target_component:
            return
        self._heartbeat(int(m.custom_mode), int(m.autopilot), int(m.base_mode), int(m.system_status))

    def _fast_heartbeat(self, v, t_rx: float) -> None:
        """HEARTBEAT from :meth:`FastCodec.decode` (custom_mode, type, autopilot, base_mode,
        system_status, mavlink_version; the vehicle's component, as :meth:`_on_heartbeat` needs)."""
        self._heartbeat(v[0], v[2], v[3], v[4])

    def _heartbeat(self, custom_mode: int, autopilot: int, base_mode: int, system_status: int) -> None:
        st = self.status
        st.heartbeat_time = time.monotonic()
        st.heartbeats += 1
        st.autopilot = autopilot
        st.armed = bool(base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)
        st.custom_mode = custom_mode
        st.mode = px4_mode_name(custom_mode)
        st.system_status = system_status

    def _on_command_ack(self, m, t_rx: float) -> None:
        """A COMMAND_ACK: owed to a finished request, else the waiting request's, else stray
        (see :meth:`command_long`)."""
        if m.target_system not in (0, self.source_system) or m.target_component not in (0, self.source_component):
            return
        ch = self._acks.get(m.command)
        stats = self.stats
        result = int(m.result)
        rname = MAV_RESULT_NAMES.get(result, str(result))
        if ch is None:
            stats.stray_acks += 1
            self._note_ack(f"COMMAND_ACK {m.command} {rname}: no request of this command")
            return
        now = time.monotonic()
        ch.expire(now)
        if ch.owed:
            _, label, kind, stream = ch.owed.popleft()
            if kind == "dup":
                stats.second_acks += 1
            else:
                stats.late_acks += 1
            if kind == "dup":
                ch.duplicates = True  # this vehicle answers this command twice
                if label == ch.last_label:
                    ch.second = result
                    sf = ch.second_fut
                    if sf is not None and not sf.done():
                        sf.set_result(None)
            if kind == "dup":
                self._note_ack(f"{label}: second ack {rname}" + (
                    f" (the first said {MAV_RESULT_NAMES.get(ch.last_result, ch.last_result)})"
                    if result != ch.last_result and label == ch.last_label else ""))
            else:
                self._note_ack(f"{label}: late ack {rname}, after the request had "
                               f"{'been answered' if kind == 'dup' or label == ch.last_label else 'ended'}")
            if stream is not None and kind == "try" and self.stream_report.get(stream, "").startswith("no COMMAND_ACK"):
                self.stream_report[stream] += f", late: {rname}"
            if not ch.owed and ch.drained is not None and not ch.drained.done():
                ch.drained.set_result(None)
                # the next request of this command waited for it: it goes out now (command_answers,
                # see the runner's defer)
                self.command_answers += 1
            return
        q = ch.waiters
        while q:
            fut = q[0]
            if fut.done():
                q.popleft()
                continue
            fut.set_result(m)
            self.command_answers += 1  # the waiting try's answer (IN_PROGRESS too)
            if result != _MAV_RESULT_IN_PROGRESS:
                q.popleft()
                ch.last_final, ch.last_label, ch.last_result = now, ch.label, result
                if self._expects_duplicate(ch, m.command):
                    # its second ack may come in this same read: owed from now on
                    ch.owed.append((now + DUPLICATE_ACK_WINDOW, ch.label, "dup", None))
            return
        if now - ch.last_final < DUPLICATE_ACK_WINDOW:
            stats.second_acks += 1
            ch.duplicates = True
            self._note_ack(f"{ch.last_label}: second ack {rname}"
                           f" (the first said {MAV_RESULT_NAMES.get(ch.last_result, ch.last_result)})")
        else:
            stats.stray_acks += 1
            self._note_ack(f"COMMAND_ACK {m.command} {rname}: no request waiting")

    def _on_sys_status(self, m, t_rx: float) -> None:
        self._sys_status(int(m.onboard_control_sensors_present), int(m.onboard_control_sensors_enabled),
                         int(m.onboard_control_sensors_health))

    def _fast_sys_status(self, v, t_rx: float) -> None:
        """SYS_STATUS from :meth:`FastCodec.decode` (wire order: present, enabled, health, ...)."""
        self._sys_status(v[0], v[1], v[2])

    def _sys_status(self, present: int, enabled: int, health: int) -> None:
        st = self.status
        st.sys_status_time = time.monotonic()
        st.sensors_present = present
        st.sensors_enabled = enabled
        st.sensors_health = health

    def _on_autopilot_version(self, m, t_rx: float) -> None:
        st = self.status
        st.flight_sw_version = int(m.flight_sw_version)
        st.capabilities = int(m.capabilities)
        st.version_time = time.monotonic()

    async def request_autopilot_version(self, timeout: float = 1.5) -> bool:
        t0 = time.monotonic()
        try:
            await self.command_long(_MAV_CMD_REQUEST_MESSAGE, (148.0,), "REQUEST_MESSAGE AUTOPILOT_VERSION",
                                    retries=2)
        except LinkError:
            pass
        while self.status.version_time < t0 and time.monotonic() - t0 < timeout:
            await asyncio.sleep(0.02)
        return self.status.version_time >= t0

    def _on_extended_sys_state(self, m, t_rx: float) -> None:
        self.status.landed_state = int(m.landed_state)
        self.status.extended_time = time.monotonic()

    def _fast_extended_sys_state(self, v, t_rx: float) -> None:
        """EXTENDED_SYS_STATE from :meth:`FastCodec.decode` (vtol_state, landed_state)."""
        self.status.landed_state = v[1]
        self.status.extended_time = time.monotonic()

    def _on_actuator_output_status(self, m, t_rx: float) -> None:
        a = m.actuator
        st = self.status
        st.motors = motor_fractions((a[0], a[1], a[2], a[3]))
        st.motors_time = time.monotonic()
        st.motors_vehicle_t = m.time_usec * 1e-6
        st.motors_source = "ACTUATOR_OUTPUT_STATUS"

    def _on_servo_output_raw(self, m, t_rx: float) -> None:
        self._servo_outputs((m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw))

    def _fast_servo_output_raw(self, v, t_rx: float) -> None:
        """SERVO_OUTPUT_RAW from :meth:`FastCodec.decode` (time_usec, servo1_raw .. servo8_raw, ...)."""
        self._servo_outputs((v[1], v[2], v[3], v[4]))

    def _servo_outputs(self, pwm) -> None:
        st = self.status
        if st.motors_source == "ACTUATOR_OUTPUT_STATUS":
            return  # the normalized outputs win over PWM
        st.motors = tuple(max(0.0, min(1.0, (x - 1000) / 1000.0)) for x in pwm)
        st.motors_time = time.monotonic()
        st.motors_vehicle_t = math.nan  # its time_usec is 32 bits (wraps after 71 min): not used
        st.motors_source = "SERVO_OUTPUT_RAW"

    def _on_statustext(self, m, t_rx: float) -> None:
        text = m.text if isinstance(m.text, str) else bytes(m.text).decode("utf-8", "replace")
        lst = self.status.statustext
        lst.append((time.monotonic(), int(m.severity), text.rstrip("\x00")))
        del lst[:-20]
