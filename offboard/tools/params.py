"""PX4 parameters over MAVLink: the client side of the PARAM protocol, as QGroundControl does it.

Messages (https://mavlink.io/en/services/parameter.html): ``PARAM_REQUEST_LIST`` (all, streamed
as ``PARAM_VALUE`` with ``param_index`` / ``param_count``), ``PARAM_REQUEST_READ`` (one, by name
with ``param_index = -1``, or by index), ``PARAM_SET`` (answered by the new ``PARAM_VALUE``).
PX4 (``src/modules/mavlink/mavlink_parameters.cpp``) sends no PARAM_VALUE for an unknown name:
PX4 main answers ``PARAM_ERROR`` (``MAV_PARAM_ERROR_DOES_NOT_EXIST``, also for a read), older PX4
only a ``STATUSTEXT "[pm] unknown param: NAME"``; both are taken. A PARAM_SET the vehicle refuses
(PX4 main: ``PARAM_ERROR`` ``TYPE_MISMATCH`` 7, ``TYPE_UNSUPPORTED`` 6, ``READ_ONLY`` 5, nothing
written) ends the push with that reason at once. A client must still retry on silence, as QGC does
(a few tries, about 1 s each; missing list indices are asked for one by one by index).

Encoding: PX4 declares ``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``: every parameter
travels in the float field ``param_value``; an integer parameter's bytes are copied into it
unchanged (``INT32`` 4 -> the float with bit pattern ``0x00000004``, 5.6e-45), and PX4 decodes
a ``PARAM_SET`` by the parameter's own type. :func:`encode_param_bytes` / :func:`decode_param_bytes`
do that conversion; values are always sent with the type the vehicle reported. The field is
handled as 4 raw bytes in both directions, never as a Python float: an integer whose pattern is
a signalling NaN (e.g. INT32 -5000000 = ``0xFFB3B4C0``) would come out quieted (one bit flipped)
from a float32 -> double -> float32 round trip, as through pymavlink's ``param_value``.

:class:`ParamClient` is synchronous (one socket or serial port, ``select`` with timeouts): a
parameter session is a few request/reply exchanges, no event loop is needed.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Mapping

from pymavlink.dialects.v20 import common as mavlink2

__all__ = [
    "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_REAL32",
    "ParamsError",
    "UnknownParameter",
    "VehicleArmed",
    "Param",
    "PushRow",
    "ParamClient",
    "encode_param_bytes",
    "decode_param_bytes",
    "float32",
    "values_equal",
    "format_qgc_params",
    "read_param_file",
]

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
#: integer MAV_PARAM_TYPEs that fit the 4-byte field: struct format of each (bytewise encoding)
_INT_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}
_TYPE_NAMES = {1: "UINT8", 2: "INT8", 3: "UINT16", 4: "INT16", 5: "UINT32", 6: "INT32", 9: "REAL32"}

_MAV_TYPE_GCS = 6
_MAV_AUTOPILOT_INVALID = 8
#: MAV_PARAM_ERROR (PARAM_ERROR.error; 6 and 7 are newer than pymavlink 2.4's common.xml)
_PARAM_ERROR_DOES_NOT_EXIST = 1
_PARAM_ERROR_NAMES = {1: "DOES_NOT_EXIST", 2: "VALUE_OUT_OF_RANGE", 3: "PERMISSION_DENIED",
                      4: "COMPONENT_NOT_FOUND", 5: "READ_ONLY", 6: "TYPE_UNSUPPORTED", 7: "TYPE_MISMATCH",
                      8: "READ_FAIL"}
_MAV_STATE_ACTIVE = 4
#: MAV_CMD_REQUEST_MESSAGE (param1 = message id) and the older MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
_MAV_CMD_REQUEST_MESSAGE = 512
_MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
_MSG_ID_AUTOPILOT_VERSION = 148
#: FIRMWARE_VERSION_TYPE, the low byte of AUTOPILOT_VERSION.flight_sw_version
_FW_TYPES = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "release"}
_SAFETY_ARMED = 128
_HASH_CHECK = "_HASH_CHECK"


class ParamsError(Exception):
    """A one-line, user-facing failure of a parameter session."""


class UnknownParameter(ParamsError):
    """The vehicle has no parameter of these names (``.names``)."""

    def __init__(self, names: Iterable[str], how: str):
        self.names = list(names)
        self.how = how
        s = "s" if len(self.names) > 1 else ""
        super().__init__(f"the vehicle has no parameter{s} {', '.join(self.names)} ({how})")


class VehicleArmed(ParamsError):
    """Refused: the vehicle's HEARTBEAT reports ``MAV_MODE_FLAG_SAFETY_ARMED``."""


# ---- encoding -------------------------------------------------------------------------------

def float32(x: float) -> float:
    """``x`` rounded to IEEE single precision (what a REAL32 parameter can hold)."""
    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def encode_param_bytes(value: float | int, mav_type: int) -> bytes:
    """The 4 bytes of the ``param_value`` field carrying ``value`` of ``mav_type`` (PX4's bytewise encoding).

    Parameters
    ----------
    value : float or int
        REAL32: any finite number (rounded to single precision). Integer types: an integral
        value in the type's range.
    mav_type : int
        ``MAV_PARAM_TYPE`` (9 REAL32, 6 INT32, 5 UINT32, 1-4 the 8/16-bit integers).

    Returns
    -------
    bytes
        Little endian: the IEEE single of a REAL32, the integer's own bytes (zero padded to 4)
        for the integer types.

    Raises
    ------
    ValueError
        A non-finite REAL32, a non-integral or out-of-range value for an integer type, or an
        unsupported type.
    """
    v = float(value)
    if mav_type == MAV_PARAM_TYPE_REAL32:
        if not math.isfinite(v):
            raise ValueError(f"{value!r} is not a finite number")
        return struct.pack("<f", v)
    fmt = _INT_FORMATS.get(int(mav_type))
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {mav_type}")
    if not (math.isfinite(v) and v == int(v)):
        raise ValueError(f"{value!r} is not an integer ({_TYPE_NAMES[mav_type]} parameter)")
    try:
        return struct.pack(fmt, int(v)).ljust(4, b"\0")
    except struct.error:
        raise ValueError(f"{int(v)} is outside the range of {_TYPE_NAMES[mav_type]}") from None


def decode_param_bytes(raw: bytes, mav_type: int) -> float | int:
    """Inverse of :func:`encode_param_bytes`: the value 4 ``param_value`` bytes carry.

    Returns
    -------
    float (REAL32) or int (integer types)
    """
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return struct.unpack("<f", raw[:4])[0]
    fmt = _INT_FORMATS.get(int(mav_type))
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {mav_type}")
    return struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0]


def values_equal(a: float | int, b: float | int, mav_type: int) -> bool:
    """Equality as the vehicle stores the value: float32 for REAL32, exact for integers."""
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return float32(a) == float32(b)
    return int(a) == int(b)


@dataclass(frozen=True)
class Param:
    """One ``PARAM_VALUE`` as received (decoded)."""

    name: str
    value: float | int
    mav_type: int
    index: int
    count: int

    @property
    def type_name(self) -> str:
        return _TYPE_NAMES.get(self.mav_type, str(self.mav_type))


@dataclass(frozen=True)
class PushRow:
    """One line of a push: value before, value sent, value read back (None: not sent, dry run)."""

    name: str
    old: float | int
    new: float | int
    readback: float | int | None
    mav_type: int

    @property
    def ok(self) -> bool:
        return self.readback is not None and values_equal(self.readback, self.new, self.mav_type)


# ---- the link -------------------------------------------------------------------------------

class _Link:
    """A blocking-with-timeout MAVLink 2 link: UDP (in / out) or serial, from a link URL."""

    def __init__(self, url: str, source_system: int, source_component: int):
        from offboard.flight.transport import parse_url

        try:
            self.scheme, self.host, self.port = parse_url(url)
        except ValueError as exc:
            raise ParamsError(str(exc)) from None
        self.url = url
        self.mav = mavlink2.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self.mav.robust_parsing = True
        self._sock = None
        self._serial = None
        self.peer = None
        try:
            if self.scheme == "udpin":
                # no SO_REUSEADDR: a flight client holding the port must make this fail
                self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                self._sock.bind((self.host, self.port))
            elif self.scheme == "udpout":
                self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._sock.bind(("0.0.0.0", 0))
                self.peer = (self.host, self.port)
            else:
                try:
                    import serial  # pyserial
                except ImportError:
                    raise ParamsError("serial links need pyserial (pip install pyserial)") from None
                self._serial = serial.Serial(self.host, self.port, timeout=0, write_timeout=1.0)
        except OSError as exc:
            self.close()
            raise ParamsError(f"cannot open {url}: {exc.strerror or exc}") from None
        self._pending: list = []
        self.latched = False

    def fileno(self) -> int:
        return self._sock.fileno() if self._sock is not None else self._serial.fileno()

    def send(self, msg) -> None:
        self.send_bytes(msg.pack(self.mav))

    def send_bytes(self, buf: bytes) -> None:
        try:
            if self._sock is not None:
                if self.peer is not None:  # udpin: nobody to talk to until the vehicle spoke
                    self._sock.sendto(buf, self.peer)
            else:
                self._serial.write(buf)
        except OSError:
            pass  # nobody listens yet (ICMP unreachable): the retries cover it

    def recv(self, deadline: float):
        """The next message, or None once ``time.monotonic()`` passes ``deadline``."""
        while not self._pending:
            wait = max(0.0, deadline - time.monotonic())  # 0: poll what is already there
            if not select.select([self], [], [], wait)[0]:
                return None
            try:
                if self._sock is not None:
                    data, addr = self._sock.recvfrom(65535)
                    if self.scheme == "udpin" and not self.latched:
                        self.peer = addr
                else:
                    data = self._serial.read(4096)
            except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                continue
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # pymavlink raises MAVError on garbage
                continue
            for m in msgs:
                if m.get_type() != "BAD_DATA":
                    m._offboard_addr = addr if self._sock is not None else None
                    self._pending.append(m)
        return self._pending.pop(0)

    def latch(self, addr) -> None:
        """udpin: send to ``addr`` from now on (the vehicle chosen), not to whoever spoke last:
        with two vehicles sending to one port, requests otherwise alternate between them."""
        if self.scheme == "udpin" and addr is not None:
            self.peer = addr
            self.latched = True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._serial is not None:
            self._serial.close()
            self._serial = None


# ---- the client -----------------------------------------------------------------------------

class ParamClient:
    """PARAM protocol client for one vehicle (the autopilot component of the first HEARTBEAT).

    Parameters
    ----------
    url : str
        ``udpin://HOST:PORT`` (listen, as MAVSDK on 14540), ``udpout://HOST:PORT`` (send to,
        e.g. the mock's or PX4 SITL's GCS port 18570), ``serial:///dev/ttyACM0:57600``.
    timeout : float
        Seconds to wait for each reply (QGC: about 1 s).
    retries : int
        Tries per request before giving up (QGC: a few).
    source_system, source_component : int
        Our MAVLink ids (QGC's: 255, 190 MAV_COMP_ID_MISSIONPLANNER).

    Use as a context manager; :meth:`connect` first.
    """

    def __init__(self, url: str, *, timeout: float = 1.0, retries: int = 3,
                 source_system: int = 255, source_component: int = 190):
        if not timeout > 0.0 or retries < 1:
            raise ValueError("need timeout > 0 and retries >= 1")
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.link = _Link(url, source_system, source_component)
        self.target_system: int | None = None
        self.target_component: int | None = None
        #: the answering vehicle's HEARTBEAT: MAV_AUTOPILOT and MAV_TYPE
        self.autopilot: int | None = None
        self.mav_type: int | None = None
        #: its AUTOPILOT_VERSION (:meth:`identify`): dict or None (no answer)
        self.version: dict | None = None
        #: other autopilots heard on the link: (system, component) -> MAV_AUTOPILOT
        self.others: dict[tuple[int, int], int] = {}
        self.base_mode = 0
        self._hb_sent = -math.inf
        self._unknown: set[str] = set()
        #: name -> MAV_PARAM_ERROR of the newest PARAM_ERROR the vehicle sent about it
        self._param_errors: dict[str, int] = {}
        self.requests_sent = {"PARAM_REQUEST_LIST": 0, "PARAM_REQUEST_READ": 0, "PARAM_SET": 0}

    def __enter__(self) -> "ParamClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.link.close()

    @property
    def armed(self) -> bool:
        """The newest HEARTBEAT's ``MAV_MODE_FLAG_SAFETY_ARMED``."""
        return bool(self.base_mode & _SAFETY_ARMED)

    # -- message pump -----------------------------------------------------------------------
    def _heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._hb_sent >= 1.0:
            self._hb_sent = now
            self.link.send(self.link.mav.heartbeat_encode(_MAV_TYPE_GCS, _MAV_AUTOPILOT_INVALID, 0, 0,
                                                          _MAV_STATE_ACTIVE))

    def _flush(self, max_seconds: float = 0.5) -> None:
        """Consume what queued up while nobody read (a busy link fills the socket buffer and
        then drops the newest datagrams, the replies): heartbeats and STATUSTEXTs still count."""
        end = time.monotonic() + max_seconds
        while time.monotonic() < end:
            m = self.link.recv(0.0)
            if m is None:
                return
            self._note(m)

    def _pump(self, seconds: float, on_message: Callable) -> bool:
        """Feed the target's messages to ``on_message`` until it returns True or time is up."""
        deadline = time.monotonic() + seconds
        while True:
            self._heartbeat()
            m = self.link.recv(min(deadline, time.monotonic() + 0.5))
            if m is None:
                if time.monotonic() >= deadline:
                    return False
                continue
            if self._note(m) and on_message(m):
                return True

    def _note(self, m) -> bool:
        """Track the target's HEARTBEAT and "unknown param" STATUSTEXT; False: not the target."""
        if self.target_system is not None and (m.get_srcSystem() != self.target_system
                                               or m.get_srcComponent() != self.target_component):
            if (m.get_type() == "HEARTBEAT" and m.autopilot != _MAV_AUTOPILOT_INVALID
                    and m.type != _MAV_TYPE_GCS):
                self.others[(m.get_srcSystem(), m.get_srcComponent())] = int(m.autopilot)
            return False
        t = m.get_type()
        if t == "HEARTBEAT":
            if self.target_system is not None:
                self.base_mode = int(m.base_mode)
        elif t == "STATUSTEXT":
            text = str(m.text)
            if "unknown param:" in text:  # PX4 <= 1.16: "[pm] unknown param: NAME"
                self._unknown.add(text.split("unknown param:", 1)[1].strip())
        elif t == "PARAM_ERROR":  # PX4 main (mavlink_parameters.cpp send_error)
            name = str(m.param_id)
            try:
                err = int(m.error)
            except (TypeError, ValueError):
                return True
            self._param_errors[name] = err
            if err == _PARAM_ERROR_DOES_NOT_EXIST:
                self._unknown.add(name)
        return True

    def connect(self, timeout: float = 10.0) -> "ParamClient":
        """Wait for the autopilot's HEARTBEAT (type not GCS, autopilot not INVALID).

        Raises
        ------
        ParamsError
            No heartbeat within ``timeout`` s.
        """
        def is_autopilot(m) -> bool:
            if (m.get_type() == "HEARTBEAT" and m.autopilot != _MAV_AUTOPILOT_INVALID
                    and m.type != _MAV_TYPE_GCS):
                self.target_system, self.target_component = m.get_srcSystem(), m.get_srcComponent()
                self.base_mode = int(m.base_mode)
                self.autopilot, self.mav_type = int(m.autopilot), int(m.type)
                self.link.latch(getattr(m, "_offboard_addr", None))
                return True
            return False

        t0 = time.monotonic()
        if not self._pump(timeout, is_autopilot):
            raise ParamsError(f"no autopilot HEARTBEAT on {self.link.url} within {timeout:g} s")
        # listen one heartbeat period more (PX4: 1 Hz): another autopilot on the link is named
        self._pump(max(0.0, t0 + 1.05 - time.monotonic()), lambda m: False)
        self.identify()
        return self

    def identify(self, timeout: float | None = None) -> dict | None:
        """Ask the vehicle for its AUTOPILOT_VERSION: MAV_CMD_REQUEST_MESSAGE (PX4 >= 1.10), then
        the older MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES; ``timeout`` s each (default
        ``min(self.timeout, 1)``). Sets and returns :attr:`version` (None: no answer, which is not
        an error: the version is for the reports).

        ``flight_sw_version`` is ``major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE``
        and ``middleware_custom_version`` the first 5 bytes of PX4's git hash, little endian, in
        the top bytes of a uint64 (PX4 src/modules/mavlink/mavlink_main.cpp,
        ``Mavlink::send_autopilot_capabilities``).
        """
        self._require_connected()
        wait = min(self.timeout, 1.0) if timeout is None else float(timeout)
        tgt = (self.target_system, self.target_component)

        def on(m) -> bool:
            if m.get_type() != "AUTOPILOT_VERSION":
                return False
            v = int(m.flight_sw_version)
            kind = v & 0xFF
            custom = bytes(m.middleware_custom_version) or bytes(m.flight_custom_version)
            text = custom.rstrip(b"\0")
            if text and all(32 <= b < 127 for b in text):
                git = text.decode("ascii")
            elif any(custom):
                git = format(int.from_bytes(custom[:8].ljust(8, bytes(1)), "little"), "016x")[:10]
            else:
                git = ""
            self.version = {"flight_sw_version": v, "major": v >> 24, "minor": (v >> 16) & 0xFF,
                            "patch": (v >> 8) & 0xFF, "type": _FW_TYPES.get(kind, str(kind)), "git": git,
                            "uid": int(m.uid), "capabilities": int(m.capabilities)}
            return True

        for cmd, p1 in ((_MAV_CMD_REQUEST_MESSAGE, float(_MSG_ID_AUTOPILOT_VERSION)),
                        (_MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0)):
            self.link.send(self.link.mav.command_long_encode(tgt[0], tgt[1], cmd, 0, p1, 0, 0, 0, 0, 0, 0))
            if self._pump(wait, on):
                break
        return self.version

    @property
    def vehicle_text(self) -> str:
        """Who answered: ``"system 1, component 1 (PX4 autopilot, QUADROTOR, firmware 1.14.0 release, git
        02e73e3b1a)"``; ``"firmware unknown (no AUTOPILOT_VERSION)"`` when it did not say."""
        if self.target_system is None:
            return "no vehicle"
        def name(enum: str, v: int | None, prefix: str) -> str:
            e = mavlink2.enums.get(enum, {}).get(v)
            return e.name[len(prefix):] if e is not None and e.name.startswith(prefix) else str(v)

        ap = name("MAV_AUTOPILOT", self.autopilot, "MAV_AUTOPILOT_")
        parts = [f"{ap} autopilot", name("MAV_TYPE", self.mav_type, "MAV_TYPE_")]
        v = self.version
        if v is None:
            parts.append("firmware unknown (no AUTOPILOT_VERSION)")
        else:
            parts.append(f"firmware {v['major']}.{v['minor']}.{v['patch']} {v['type']}"
                         + (f", git {v['git']}" if v["git"] else ""))
        text = f"system {self.target_system}, component {self.target_component} ({', '.join(parts)})"
        if self.others:
            text += "; also heard on this link: " + ", ".join(
                f"system {s} component {c} ({name('MAV_AUTOPILOT', a, 'MAV_AUTOPILOT_')})"
                for (s, c), a in sorted(self.others.items()))
        return text

    def _require_connected(self) -> None:
        if self.target_system is None:
            raise ParamsError("not connected (call connect() first)")

    @staticmethod
    def _decode(m) -> Param:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        name = name.rstrip("\0")
        t = int(m.param_type)
        # param_value is the first payload field on the wire: take its bytes, not the float
        buf = bytes(m.get_msgbuf())
        start = 10 if buf[:1] == b"\xfd" else 6
        raw = buf[start:start + 4]
        try:
            value = decode_param_bytes(raw, t)
        except ValueError:
            value = float(m.param_value)
        return Param(name, value, t, int(m.param_index), int(m.param_count))

    def _param_set_packet(self, name: str, raw: bytes, mav_type: int) -> bytes:
        """A MAVLink 2 PARAM_SET whose ``param_value`` bytes are ``raw`` exactly.

        pymavlink packs the field from a Python float, which would quiet a signalling-NaN
        pattern; the packet is built with a placeholder and the 4 bytes (first payload field)
        and the CRC are replaced.
        """
        from pymavlink.generator.mavcrc import x25crc

        msg = self.link.mav.param_set_encode(self.target_system, self.target_component,
                                             name.encode(), 1.0, mav_type)
        buf = bytearray(msg.pack(self.link.mav))
        if buf[0] != 0xFD or buf[2] & 0x01:  # not MAVLink 2, or signed: keep pymavlink's packet
            return bytes(buf)
        n = buf[1]
        buf[10:14] = raw
        crc = x25crc(bytes(buf[1:10 + n]))
        crc.accumulate(bytes([msg.crc_extra]))
        buf[10 + n:12 + n] = struct.pack("<H", crc.crc)
        return bytes(buf)

    # -- one parameter ----------------------------------------------------------------------
    def _request(self, send: Callable[[], None], match: Callable[[Param], bool],
                 give_up: Callable[[], bool] | None = None) -> Param | None:
        """Send, wait ``timeout`` for a matching PARAM_VALUE; ``retries`` tries.

        Returns None on silence, or at once when ``give_up()`` turns true (checked after
        every message, e.g. PX4's "unknown param" STATUSTEXT).
        """
        found: list[Param] = []

        def on(m) -> bool:
            if give_up is not None and give_up():
                return True
            if m.get_type() == "PARAM_VALUE":
                p = self._decode(m)
                if match(p):
                    found.append(p)
                    return True
            return False

        for _ in range(self.retries):
            self._flush()
            send()
            if self._pump(self.timeout, on):
                return found[0] if found else None
        return None

    def read(self, name: str) -> Param:
        """``PARAM_REQUEST_READ`` by name.

        Raises
        ------
        UnknownParameter
            The vehicle said so (STATUSTEXT) or never answered.
        """
        self._require_connected()
        self._flush()
        self._unknown.discard(name)

        def send() -> None:
            self.requests_sent["PARAM_REQUEST_READ"] += 1
            self.link.send(self.link.mav.param_request_read_encode(
                self.target_system, self.target_component, name.encode(), -1))

        p = self._request(send, lambda p: p.name == name, lambda: name in self._unknown)
        if p is None:
            how = ("the vehicle answered 'unknown param'" if name in self._unknown else
                   f"no PARAM_VALUE after {self.retries} requests of {self.timeout:g} s")
            raise UnknownParameter([name], how)
        return p

    def read_index(self, index: int) -> Param | None:
        """``PARAM_REQUEST_READ`` by index; None if the vehicle never answered."""
        self._require_connected()

        def send() -> None:
            self.requests_sent["PARAM_REQUEST_READ"] += 1
            self.link.send(self.link.mav.param_request_read_encode(
                self.target_system, self.target_component, b"", int(index)))

        return self._request(send, lambda p: p.index == index and p.name != _HASH_CHECK)

    def set(self, name: str, value: float | int, mav_type: int) -> Param:
        """``PARAM_SET`` with the vehicle's type; returns the PARAM_VALUE read back.

        A PARAM_VALUE of ``name`` with another value (e.g. an older broadcast) does not end a
        try early; after the last try the newest value seen is returned, so the caller sees a
        mismatch instead of a timeout when the vehicle did answer.

        Raises
        ------
        ParamsError
            No PARAM_VALUE of ``name`` after all tries.
        ValueError
            ``value`` cannot be encoded as ``mav_type``.
        """
        self._require_connected()
        raw = encode_param_bytes(value, mav_type)
        want = decode_param_bytes(raw, mav_type)
        seen: list[Param] = []

        def send() -> None:
            self.requests_sent["PARAM_SET"] += 1
            self.link.send_bytes(self._param_set_packet(name, raw, mav_type))

        def match(p: Param) -> bool:
            if p.name != name:
                return False
            seen.append(p)
            return values_equal(p.value, want, p.mav_type) if p.mav_type == mav_type else False

        self._param_errors.pop(name, None)
        p = self._request(send, match, lambda: name in self._param_errors)
        if p is not None:
            return p
        if name in self._param_errors:
            err = self._param_errors[name]
            raise ParamsError(f"{name}: the vehicle refused the PARAM_SET: PARAM_ERROR "
                              f"{_PARAM_ERROR_NAMES.get(err, str(err))} ({err}); nothing was written")
        if seen:
            return seen[-1]
        raise ParamsError(f"{name}: no PARAM_VALUE after {self.retries} PARAM_SET of {self.timeout:g} s")

    # -- many ---------------------------------------------------------------------------------
    def read_many(self, names: Iterable[str]) -> dict[str, Param]:
        """Read each name; one :class:`UnknownParameter` naming every unknown one."""
        out, unknown, how = {}, [], ""
        for n in names:
            try:
                out[n] = self.read(n)
            except UnknownParameter as exc:
                unknown.append(n)
                how = exc.how
        if unknown:
            raise UnknownParameter(unknown, how)
        return out

    def pull(self) -> dict[str, Param]:
        """The whole list: ``PARAM_REQUEST_LIST``, then each missing index by ``PARAM_REQUEST_READ``.

        The list is complete when every index below ``param_count`` arrived; collection stops
        after ``timeout`` s without a new PARAM_VALUE. ``_HASH_CHECK`` is not a parameter.

        Returns
        -------
        dict
            ``name -> Param`` in index order.

        Raises
        ------
        ParamsError
            No answer to the list request, or indices still missing after the retries.
        """
        self._require_connected()
        by_index: dict[int, Param] = {}
        count: list[int] = []

        def on(m) -> bool:
            if m.get_type() != "PARAM_VALUE":
                return False
            p = self._decode(m)
            if p.name == _HASH_CHECK or p.index < 0 or p.index >= p.count:
                return False
            by_index[p.index] = p
            if not count:
                count.append(p.count)
            return len(by_index) >= count[0]

        for _ in range(self.retries):
            self._flush()
            self.requests_sent["PARAM_REQUEST_LIST"] += 1
            self.link.send(self.link.mav.param_request_list_encode(self.target_system, self.target_component))
            # first reply within `timeout`, then keep collecting while values keep coming
            while not (count and len(by_index) >= count[0]):
                n_before = len(by_index)
                self._pump(self.timeout, on)
                if len(by_index) == n_before:
                    break
            if count:
                break
        if not count:
            raise ParamsError(f"no PARAM_VALUE after {self.retries} PARAM_REQUEST_LIST of {self.timeout:g} s")
        missing = [i for i in range(count[0]) if i not in by_index]
        still = []
        for i in missing:
            p = self.read_index(i)
            if p is None:
                still.append(i)
            else:
                by_index[p.index] = p
        if still:
            raise ParamsError(f"{len(still)} of {count[0]} parameters never arrived (indices "
                              f"{', '.join(map(str, still[:10]))}{' ...' if len(still) > 10 else ''})")
        return {by_index[i].name: by_index[i] for i in sorted(by_index)}

    def push(self, values: Mapping[str, float | int], *, force: bool = False, dry_run: bool = False,
             types: Mapping[str, int] | None = None) -> list[PushRow]:
        """Set parameters and read each back, QGC style.

        Every name is read first (its old value and the vehicle's type), so an unknown name or
        a value the type cannot hold stops the push before anything is changed.

        Parameters
        ----------
        values : mapping
            ``name -> value``.
        force : bool
            Push even while armed.
        dry_run : bool
            Read the old values only; nothing is sent.
        types : mapping, optional
            ``name -> MAV_PARAM_TYPE`` the values were saved with (a QGC file); a type other
            than the vehicle's is refused, as QGC refuses it.

        Returns
        -------
        list of PushRow

        Raises
        ------
        VehicleArmed, UnknownParameter, ParamsError
        """
        self._require_connected()
        if self.armed and not force and not dry_run:
            raise VehicleArmed("the vehicle is armed: refusing to change parameters "
                               "(disarm first, or --force)")
        old = self.read_many(values)
        for n, v in values.items():
            t = old[n].mav_type
            if types and n in types and int(types[n]) != t:
                raise ParamsError(f"{n}: saved as {_TYPE_NAMES.get(int(types[n]), types[n])}, "
                                  f"the vehicle has it as {old[n].type_name}")
            try:
                encode_param_bytes(v, t)
            except ValueError as exc:
                raise ParamsError(f"{n}: {exc}") from None
        rows = []
        for n, v in values.items():
            t = old[n].mav_type
            new = decode_param_bytes(encode_param_bytes(v, t), t)
            rb = None if dry_run else self.set(n, v, t).value
            rows.append(PushRow(n, old[n].value, new, rb, t))
        return rows


# ---- files ----------------------------------------------------------------------------------

def format_qgc_params(params: Iterable[Param], vehicle_id: int = 1, component_id: int = 1,
                      header: str = "pulled by offboard params pull") -> str:
    """QGroundControl ``.params`` text by the one writer :func:`offboard.files.qgcparams.format_qgc_params`,
    each parameter with its own MAVLink type (REAL32 with 18 decimals, integers in decimal); the
    header without QGC's ``# Vehicle:`` and ``# Git Revision:`` lines (not known from a pull)."""
    from offboard.files.qgcparams import format_qgc_params as fmt

    return fmt(((p.name, p.value, p.mav_type) for p in params), vehicle_id, component_id, version=header,
               vehicle=None, git_revision=None)


def read_param_file(path: str | Path) -> tuple[dict[str, float | int], dict[str, int] | None]:
    """The parameters to push from a gains file or a QGC ``.params`` file.

    A ``.params`` file (by suffix, or a first non-blank line starting with ``#``) gives values and
    their saved types. A TOML file gives its ``[px4]`` table: a gains file of ``offboard tune``
    (validated by :func:`offboard.files.gainsfile.check_gains`, the rules of
    :func:`offboard.tuning.gains.read_gains`) or a hand-written file with only
    ``[px4]`` (names -> numbers).

    Returns
    -------
    (values, types)
        ``types`` is None for TOML (the vehicle's types are used).

    Raises
    ------
    ParamsError
    """
    from offboard.files.gainsfile import check_gains
    from offboard.files.qgcparams import read_qgc_params
    from offboard.files.userfile import UserFileError, parse_toml, read_text

    p = Path(path)
    try:
        # the one reader of user files: a regular UTF-8 file of at most 1 MiB (not a FIFO that
        # hangs, not /dev/zero), with one-line errors
        text = read_text(p, "params")
    except UserFileError as exc:
        raise ParamsError(str(exc)) from None
    first = next((ln for ln in text.splitlines() if ln.strip()), "")
    if p.suffix == ".params" or (first.startswith("#") and "\t" in text):
        try:
            q = read_qgc_params(p)
        except ValueError as exc:
            raise ParamsError(str(exc)) from None
        if not q:
            raise ParamsError(f"{p}: no parameters in the file")
        return {n: v[0] for n, v in q.items()}, {n: v[1] for n, v in q.items()}
    try:
        doc = parse_toml(text, p)  # TOML nested at most 32 deep (tomllib would recurse out of stack)
    except UserFileError as exc:
        raise ParamsError(f"{p}: neither a QGC .params file nor {exc.reason}") from None
    if any(a in doc for a in ("roll", "pitch", "yaw")):
        # a gains file: the rules of offboard.tuning.gains.read_gains, without the tuning stack
        check_gains(doc, lambda key, reason: ParamsError(f"{p}: {key}: {reason}"))
    px4 = doc.get("px4")
    if not isinstance(px4, dict) or not px4:
        raise ParamsError(f"{p}: no [px4] table of PX4 parameters (write one with `offboard tune --out`)")
    for n, v in px4.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ParamsError(f"{p}: px4.{n}: must be a finite number, got {v!r}")
        if not (0 < len(n) <= 16):
            raise ParamsError(f"{p}: px4.{n}: PX4 parameter names are 1-16 characters")
    return dict(px4), None
