"""Hostile frames against a flying mock FCU: well-formed frames with extreme values, frames that
try to steal the telemetry, an orphaned lockstep mock, degraded real time (issue 12).

Every test flies the real mock (``python -m mock_fcu``) over UDP with a lean pymavlink client
(:class:`Flyer`, the offboard client's identity 245/191, body-rate setpoints answering every
ATTITUDE_QUATERNION: a lockstep partner) and sends the hostile frames from the client's own
socket or from another address while the vehicle hovers in OFFBOARD.
"""

from __future__ import annotations

import json
import math
import os
import random
import select
import signal
import socket
import struct
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.testing import free_udp_port, running_mock, start_mock

OFFBOARD = 6 << 16
HOVER_Z = -1.5


def _finite(*xs) -> bool:
    return all(math.isfinite(float(x)) for x in xs)


class Endpoint:
    """A UDP socket with a MAVLink encoder (``sysid``/``compid``) and a decoder."""

    def __init__(self, sysid: int = 245, compid: int = 191, port: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def send(self, msg, to) -> None:
        self.sock.sendto(self.pack(msg), to)

    def read(self) -> list:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            self.rx.buf, self.rx.buf_index, self.rx.expected_length = bytearray(), 0, 8
            for m in self.rx.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    out.append(m)

    def drain(self, seconds: float) -> list:
        end = time.monotonic() + seconds
        out = []
        while (left := end - time.monotonic()) > 0:
            select.select([self.sock], [], [], left)
            out += self.read()
        return out

    def close(self) -> None:
        self.sock.close()


class Flyer(Endpoint):
    """The flying client: binds the mock's API remote port (``udpin``, as ``offboard fly``),
    arms, switches to OFFBOARD and hovers at ``HOVER_Z`` with body-rate setpoints, one per
    ATTITUDE_QUATERNION (so it is a lockstep partner)."""

    def __init__(self, port: int, hover: float = 0.447):
        super().__init__(245, 191, port)
        self.hover = hover
        self.api = None
        self.t_ms = 0
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.w = (0.0, 0.0, 0.0)
        self.p = (0.0, 0.0, 0.0)
        self.v = (0.0, 0.0, 0.0)
        self.mode = None
        self.armed = False
        self.states = 0
        self.heartbeats = 0
        self.acks: list = []
        self.nonfinite = 0
        self.landed_state = None

    def setpoint(self):
        qw, qx, qy, qz = self.q
        s = 1.0 if qw >= 0 else -1.0
        rates = [-6.0 * s * qx - 0.1 * self.w[0], -6.0 * s * qy - 0.1 * self.w[1], -2.0 * s * qz]
        thrust = self.hover + 0.25 * (self.p[2] - HOVER_Z) + 0.25 * self.v[2]
        thrust = min(max(thrust, 0.1), 0.9)
        return self.mav.set_attitude_target_encode(self.t_ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0],
                                                   *rates, thrust)

    def handle(self, msgs) -> int:
        """Take in the messages; answer each state with a setpoint; returns states seen."""
        n = 0
        for m in msgs:
            t = m.get_type()
            if m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
                continue
            if t == "ATTITUDE_QUATERNION":
                vals = (m.q1, m.q2, m.q3, m.q4, m.rollspeed, m.pitchspeed, m.yawspeed)
                if not _finite(*vals):
                    self.nonfinite += 1
                    continue
                self.t_ms = m.time_boot_ms
                self.q, self.w = vals[:4], vals[4:]
                self.states += 1
                n += 1
                self.send(self.setpoint(), self.api)
            elif t == "LOCAL_POSITION_NED":
                vals = (m.x, m.y, m.z, m.vx, m.vy, m.vz)
                if not _finite(*vals):
                    self.nonfinite += 1
                    continue
                self.p, self.v = vals[:3], vals[3:]
            elif t == "HEARTBEAT":
                self.heartbeats += 1
                self.mode = m.custom_mode
                self.armed = bool(m.base_mode & 128)
            elif t == "COMMAND_ACK":
                self.acks.append((m.command, m.result))
            elif t == "EXTENDED_SYS_STATE":
                self.landed_state = m.landed_state
        return n

    def pump(self, seconds: float) -> int:
        """Fly for ``seconds`` wall seconds; returns the states received."""
        end = time.monotonic() + seconds
        n = 0
        while (left := end - time.monotonic()) > 0:
            select.select([self.sock], [], [], min(left, 0.05))
            n += self.handle(self.read())
        return n

    def command(self, cmd: int, *params) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(1, 1, cmd, 0, *p), self.api)

    def take_off(self, api, timeout: float = 30.0) -> None:
        """Hover in OFFBOARD at HOVER_Z (within 0.3 m), or fail."""
        self.api = api
        end = time.monotonic() + timeout
        # the first setpoint (before any state) starts the stream; states come in reply
        self.send(self.setpoint(), api)
        armed_sent = mode_sent = False
        while time.monotonic() < end:
            self.pump(0.05)
            if self.states == 0:
                self.send(self.setpoint(), api)
            if not armed_sent and self.states > 5:
                self.command(400, 1.0)
                armed_sent = True
            elif armed_sent and not mode_sent and self.armed:
                self.command(176, 1.0, 6.0)
                mode_sent = True
            if self.mode == OFFBOARD and abs(self.p[2] - HOVER_Z) < 0.3 and abs(self.v[2]) < 0.3:
                return
        raise AssertionError(f"no OFFBOARD hover: mode {self.mode}, armed {self.armed}, z {self.p[2]:.2f}")


def _mock_flight(*args, lockstep: bool = False):
    """A mock (real time, or lockstep) whose API link sends to a Flyer: (mock, flyer, api address).

    Real time is the harder case for a telemetry thief: a client whose control loop runs on the
    states it receives (as ``offboard fly``'s) sends nothing once the states go elsewhere, so
    nothing of it would ever move a "last sender" reply address back.
    """
    port = free_udp_port()
    fl = Flyer(port)
    extra = ("--lockstep", "--lockstep-timeout", "0.25") if lockstep else ()
    mock = start_mock(*extra, "--param", "COM_DISARM_PRFLT=0", *args, api_port=port)
    return mock, fl, ("127.0.0.1", mock.api_local_port)


# ============================================================================ point 3: the partner latch
GARBAGE = bytes.fromhex("fe0000c8beaa1234")  # MAVLink 1 header, unknown id, bad CRC (issue 12)


def _attack(mock, fl, api, send_attack, label: str):
    """Hover, run ``send_attack(hostile_endpoint)``, and check that the telemetry stays with
    the client: states keep coming and the vehicle keeps hovering in OFFBOARD."""
    h = Endpoint(sysid=250, compid=190)
    try:
        fl.take_off(api)
        n0 = fl.pump(0.5)
        assert n0 > 5
        send_attack(h)
        n1 = fl.pump(1.5)
        got = h.drain(0.3)
        stolen = [m for m in got if m.get_srcSystem() == 1]
        print(f"\n{label}: {n0} states in 0.5 s before, {n1} in 1.5 s after; the attacker got "
              f"{len(stolen)} messages")
        assert n1 > 10, f"{label}: the client lost its telemetry ({n1} states in 1.5 s)"
        assert stolen == [], f"{label}: telemetry diverted to the attacker"
        assert fl.mode == OFFBOARD and abs(fl.p[2] - HOVER_Z) < 0.3
        assert mock.proc.poll() is None
    finally:
        h.close()


def test_garbage_datagram_does_not_steal_the_telemetry():
    mock, fl, api = _mock_flight()
    try:
        _attack(mock, fl, api, lambda h: h.sock.sendto(GARBAGE, api), "8-byte garbage datagram")
        mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        fl.close()
    assert st["rx_drops"]["unknown_id"] + st["rx_drops"]["bad_data"] >= 1
    assert st["partners"]["api"] == f"127.0.0.1:{fl.port}"


def test_heartbeat_from_another_address_does_not_steal_the_telemetry():
    mock, fl, api = _mock_flight()
    try:
        _attack(mock, fl, api, lambda h: h.send(h.mav.heartbeat_encode(6, 8, 0, 0, 4), api),
                "one HEARTBEAT from another address")
        mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        fl.close()
    assert st["other_senders"] >= 1 and st["partners"]["api"] == f"127.0.0.1:{fl.port}"


def test_with_signing_unsigned_radio_status_does_not_steal_the_telemetry(tmp_path):
    from offboard.signing import signing_timestamp

    key = bytes(range(1, 33))
    keyfile = tmp_path / "key"
    keyfile.write_text(key.hex())
    mock, fl, api = _mock_flight("--signing-key", str(keyfile))
    fl.mav.signing.secret_key = key
    fl.mav.signing.sign_outgoing = True
    fl.mav.signing.timestamp = signing_timestamp()
    fl.rx.signing.secret_key = key  # verify what the mock sends
    fl.rx.signing.timestamp = signing_timestamp() - 100_000

    def radio(h):
        for _ in range(10):
            h.send(h.mav.radio_status_encode(200, 190, 50, 10, 5, 0, 0), api)

    try:
        _attack(mock, fl, api, radio, "10 unsigned RADIO_STATUS with signing on")
        mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        fl.close()
    assert st["signing"]["allowed_unsigned"] >= 10  # PX4's allow-list: handled ...
    assert st["partners"]["api"] == f"127.0.0.1:{fl.port}"  # ... but it does not take the link
