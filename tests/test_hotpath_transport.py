"""The pymavlink link's per-step hot path: state datagram in -> setpoint out (issue 16).

What one control step costs the link is measured here as the number of Python-level function
calls (``sys.setprofile`` ``call`` / ``c_call`` events) from "socket readable" to the setpoint's
``sendto``: a count does not depend on the machine's load, a time would (the project's VM is
shared). The step is the one the mock FCU sends in lockstep and PX4's UDP transport can bundle:
LOCAL_POSITION_NED + ATTITUDE_QUATERNION + ACTUATOR_OUTPUT_STATUS in one datagram, over a real
UDP socket on loopback, with a state callback that answers with SET_ATTITUDE_TARGET as the
runner does. The values the fast path produces are checked against pymavlink's own decoding
(motor outputs as PWM, as fractions, and non-finite).
"""

from __future__ import annotations

import math
import socket
import sys

import pytest
from pymavlink.dialects.v20 import common as m2

from offboard.flight.transport.base import motor_fractions
from offboard.flight.transport.pymavlink_link import PymavlinkLink

#: Python + C calls of one step through the link (read, decode, assemble, publish, encode,
#: send). Measured: 82 before issue 16's cut (motor_fractions' generators and tuples per
#: ACTUATOR_OUTPUT_STATUS, the per-frame ``_payload`` calls, the setpoint's float/isfinite
#: calls), 43 after it.
MAX_CALLS_PER_STEP = 50


def _frames(k: int, outputs) -> bytes:
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = k & 0xFF
    ms = 1000 + 4 * k
    a = mav.attitude_quaternion_encode(ms, 0.99, 0.01, 0.02, 0.1, 0.01 * k, 0.02, 0.03).pack(mav)
    b = mav.local_position_ned_encode(ms, 0.1, 0.2, -1.0 - 1e-3 * k, 0.01, 0.02, 0.03).pack(mav)
    c = mav.actuator_output_status_encode(ms * 1000, 4, list(outputs) + [0.0] * 28).pack(mav)
    return b + a + c


class _Wired:
    """A link on a real UDP socket with the vehicle's socket as its peer, answering each state."""

    def __init__(self):
        self.link = link = PymavlinkLink("udpin://127.0.0.1:0")
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        self.vehicle = tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.bind(("127.0.0.1", 0))
        tx.settimeout(2.0)
        link._sock, link._fd, link._peer = rx, rx.fileno(), tx.getsockname()
        self.addr = rx.getsockname()
        self.states = []
        link.on_state(self._answer)

    def _answer(self, s):
        self.states.append(s)
        self.link.send_rate_setpoint((0.1, -0.2, 0.3), 0.55, s.stamp_ms)

    def step(self, data: bytes) -> bytes:
        """Send ``data`` from the vehicle, run the link's reader callback, return the setpoint."""
        self.vehicle.sendto(data, self.addr)
        self.link._readable()
        return self.vehicle.recv(1000)

    def close(self):
        self.link._sock.close()
        self.vehicle.close()


def _calls(fn, names=None) -> int:
    n = 0

    def prof(frame, event, arg):
        nonlocal n
        if event in ("call", "c_call"):
            n += 1
            if names is not None and event == "c_call":
                names.append(getattr(arg, "__qualname__", ""))

    sys.setprofile(prof)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return n


def test_step_call_count_and_setpoint_bytes():
    """One bundled state datagram -> one SET_ATTITUDE_TARGET, byte for byte pymavlink's frame,
    in at most MAX_CALLS_PER_STEP calls (the median of 20 steps; the first steps warm up)."""
    w = _Wired()
    try:
        counts = []
        for k in range(30):
            data = _frames(k, (1500.0, 1510.0, 1490.0, 1505.0))
            w.vehicle.sendto(data, w.addr)
            counts.append(_calls(w.link._readable))
            sp = w.vehicle.recv(1000)
            ref = m2.MAVLink(None, srcSystem=w.link.mav.srcSystem, srcComponent=w.link.mav.srcComponent)
            ref.seq = (w.link.mav.seq - 1) & 0xFF
            want = ref.set_attitude_target_encode(1000 + 4 * k, 1, 1, 128, (1.0, 0.0, 0.0, 0.0),
                                                  0.1, -0.2, 0.3, 0.55).pack(ref)
            assert sp == want
        assert len(w.states) == 30
        c = sorted(counts[10:])[len(counts[10:]) // 2]
        assert c <= MAX_CALLS_PER_STEP, f"{c} calls per step (at most {MAX_CALLS_PER_STEP})"
    finally:
        w.close()


@pytest.mark.parametrize("outputs", [
    (1500.0, 1510.0, 1490.0, 1000.0),  # PWM (PX4 SITL)
    (900.0, 900.0, 900.0, 900.0),  # PWM, disarmed
    (2500.0, 950.0, 1000.0, 2000.0),  # PWM clamped to 0..1
    (1234.567, 1999.999, 1000.001, 3.0),
    (0.5, 0.25, 1.0, 0.0),  # fractions (the mock)
    (-1.0, 2.0, -2.0, 0.5),  # at the bounds of "fractions"
    (2.0000002, 0.1, 0.1, 0.1),  # just above: PWM
    (math.nan, 0.5, 0.5, 0.5),  # non-finite kept
    (math.inf, 1500.0, 1500.0, 1500.0),
])
def test_actuator_output_status_fast_path_as_reference(outputs):
    """The fast path's motor fractions are motor_fractions() of pymavlink's decoded actuator[0:4]."""
    w = _Wired()
    try:
        data = _frames(1, outputs)
        w.step(data)
        msgs = m2.MAVLink(None).parse_buffer(data)
        aos = [m for m in msgs if m.get_type() == "ACTUATOR_OUTPUT_STATUS"][0]
        want = motor_fractions(aos.actuator[:4])
        got = w.link.status.motors
        assert len(got) == 4
        for g, e in zip(got, want):
            assert (math.isnan(g) and math.isnan(e)) or g == e
            assert type(g) is float
        assert w.link.status.motors_source == "ACTUATOR_OUTPUT_STATUS"
        # the outputs' own vehicle time (the log's motors_age_ms: offboard identify aligns by it)
        assert w.link.status.motors_vehicle_t == aos.time_usec * 1e-6
    finally:
        w.close()


def test_setpoint_sanitised_on_fast_path():
    """Non-finite rates go out as zeros, thrust clamped to 0..1, as before the cut."""
    w = _Wired()
    try:
        w.link.on_state(lambda s: w.link.send_rate_setpoint((math.nan, 1.0, 2.0), 1.7, s.stamp_ms))
        sp = w.step(_frames(2, (0.5, 0.5, 0.5, 0.5)))
        m = m2.MAVLink(None).parse_buffer(sp)[0]
        assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust) == (0.0, 0.0, 0.0, 1.0)
        w.link.on_state(lambda s: w.link.send_rate_setpoint((0.5, 1.0, 2.0), -0.3, s.stamp_ms))
        sp = w.step(_frames(3, (0.5, 0.5, 0.5, 0.5)))
        m = m2.MAVLink(None).parse_buffer(sp)[0]
        assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate, m.thrust) == (0.5, 1.0, 2.0, 0.0)
        assert m.time_boot_ms == 1012
    finally:
        w.close()


@pytest.mark.parametrize("native", [False, True])
def test_drain_reads_every_waiting_datagram_in_one_wake_up(native, monkeypatch):
    """A wake-up reads until the socket is empty: three datagrams waiting are all read (a
    fourth recvfrom finds none) and give one state, the newest (the others counted
    overwritten); a zero-length datagram between two states does not end the drain (an
    ioctl(FIONREAD) probe that stopped there lost datagrams under a flood: tests/test_fuzz.py).
    The same with the compiled read path (``offboard.native._codec.Reader``, or its
    ``recv_all`` alone): one call per wake-up reads them all."""
    from offboard.flight.transport import pymavlink_link

    if native:
        if pymavlink_link._recv_all is None:
            pytest.skip("compiled kernels not built")
        per = (1, 1, 1)
    else:
        monkeypatch.setattr(pymavlink_link, "_recv_all", None)
        reads = "socket.recvfrom"
        per = (2, 4, 4)
    w = _Wired()
    if native:
        reads = "Reader.read" if w.link._creader is not None else "recv_all"
    try:
        names = []
        w.vehicle.sendto(_frames(0, (0.5,) * 4), w.addr)
        _calls(w.link._readable, names)
        w.vehicle.recv(1000)
        assert names.count(reads) == per[0]
        names.clear()
        for k in (1, 2, 3):
            w.vehicle.sendto(_frames(k, (0.5,) * 4), w.addr)
        _calls(w.link._readable, names)
        assert names.count(reads) == per[1]
        assert [s.stamp_ms for s in w.states] == [1000, 1012]
        assert w.link.stats.overwritten == 2
        w.vehicle.recv(1000)
        w.vehicle.sendto(_frames(4, (0.5,) * 4), w.addr)
        w.vehicle.sendto(b"", w.addr)
        w.vehicle.sendto(_frames(5, (0.5,) * 4), w.addr)
        names.clear()
        _calls(w.link._readable, names)
        assert names.count(reads) == per[2]
        assert [s.stamp_ms for s in w.states][-1] == 1020
    finally:
        w.close()
