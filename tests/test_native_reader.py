"""The compiled read path of the pymavlink link (``offboard.native._codec.Reader``) against the
Python one it replaces (``PymavlinkLink._read_datagrams`` and the state assembly), bit for bit.

Two links on real UDP sockets get the same datagrams from the same vehicle sockets: one reads
with the compiled Reader, the other with it switched off (``_creader = None``: the Python
reference). After each batch both run their reader callback, and everything the read path
touches must be equal: every published :class:`StateSample` (all fields, floats compared by
their bits), the motor outputs and their vehicle time, the link counters, the assembly's state
(``_pv``, ``_pending_att``, ``_att_t``, ``_att_tol``, ``_pv_prev_t``, ``_last_t``, ``_seq``) and
the peer. The datagrams are a seeded mix of what a vehicle and a hostile network send: single
state frames and bundles of several (the mock in lockstep, PX4's UDP transport), in and out of
phase, late, repeated and non-finite samples, PWM / fraction / NaN motor outputs, payloads cut
short (MAVLink 2's trailing-zero truncation), bad CRCs, other systems and components, signed and
MAVLink 1 frames, HEARTBEAT / SYS_STATUS / EXTENDED_SYS_STATE / SERVO_OUTPUT_RAW (the codec's
Python fast handlers), acks for pymavlink, garbage, and datagrams from a second address.
"""

from __future__ import annotations

import math
import random
import socket
import struct

import pytest
from pymavlink.dialects.v20 import common as m2

from offboard.flight.transport.pymavlink_link import PymavlinkLink

KEY = bytes(range(32))


def _bits(x):
    """A value with its floats as their IEEE bits (NaN == NaN, -0.0 != 0.0)."""
    if isinstance(x, float):
        return ("f", struct.pack("<d", x))
    if isinstance(x, (tuple, list)):
        return tuple(_bits(v) for v in x)
    return x


def _sample(s):
    return _bits((s.stamp_ms, s.t, s.p, s.v, s.q, s.w, s.t_rx, s.seq, s.source))


def _state(link):
    st, ss = link.status, link.stats
    return _bits((
        link._pv, link._pending_att, link._att_t, link._att_tol, link._pv_prev_t, link._last_t, link._seq,
        link._att_rx, link._peer, link._peer_rx,
        st.motors, st.motors_vehicle_t, st.motors_source, st.heartbeats, st.mode, st.armed, st.custom_mode,
        st.autopilot, st.system_status, st.landed_state, st.sensors_present, st.sensors_enabled, st.sensors_health,
        st.statustext,
        ss.rx_messages, ss.rx_bytes, ss.rx_bad, ss.rx_skipped, ss.rx_foreign, ss.states, ss.overwritten,
    ))


class _Pair:
    """A compiled-path link and a Python-path link, fed by the same vehicle sockets."""

    def __init__(self, scheme: str):
        self.vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle.bind(("127.0.0.1", 0))
        self.stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.stranger.bind(("127.0.0.1", 0))
        self.links = []
        self.samples: list[list] = [[], []]
        for k in range(2):
            link = PymavlinkLink(f"{scheme}://127.0.0.1:14550")
            rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            rx.bind(("127.0.0.1", 0))
            rx.setblocking(False)
            link._sock, link._fd = rx, rx.fileno()
            link._peer = None if scheme == "udpin" else self.vehicle.getsockname()
            if k == 1:
                link._creader = None
            link.on_state(self.samples[k].append)
            self.links.append((link, rx.getsockname()))

    @property
    def compiled(self) -> PymavlinkLink:
        return self.links[0][0]

    def send(self, data: bytes, stranger: bool = False) -> None:
        src = self.stranger if stranger else self.vehicle
        for _, addr in self.links:
            src.sendto(data, addr)

    def read(self, t_rx: float) -> None:
        # the same t_rx for both: a sample's t_rx is part of what is compared
        for link, _ in self.links:
            _read_at(link, t_rx)

    def close(self) -> None:
        for link, _ in self.links:
            link._sock.close()
        self.vehicle.close()
        self.stranger.close()


def _read_at(link: PymavlinkLink, t_rx: float) -> None:
    """``PymavlinkLink._readable`` with its clock read replaced by ``t_rx``."""
    import offboard.flight.transport.pymavlink_link as mod

    real = mod.time.perf_counter
    mod.time.perf_counter = lambda: t_rx
    try:
        link._readable()
    finally:
        mod.time.perf_counter = real


class _Vehicle:
    """Frames of a vehicle (system 1, component 1) with a clock, and of others."""

    def __init__(self, rng: random.Random):
        self.rng = rng
        self.mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.other_sys = m2.MAVLink(None, srcSystem=7, srcComponent=1)
        self.other_comp = m2.MAVLink(None, srcSystem=1, srcComponent=42)
        self.signed = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.signed.signing.secret_key = KEY
        self.signed.signing.sign_outgoing = True
        self.signed.signing.timestamp = 1
        self.ms = 10_000

    def _f(self, scale=1.0):
        r = self.rng.random()
        if r < 0.01:
            return math.nan
        if r < 0.015:
            return math.inf
        if r < 0.03:
            return 0.0
        return self.rng.uniform(-scale, scale)

    def attitude(self, mav=None, ms=None):
        mav = mav or self.mav
        q = [self._f() for _ in range(4)]
        return mav.attitude_quaternion_encode(self.ms if ms is None else ms, *q, self._f(3), self._f(3), self._f(3)
                                              ).pack(mav)

    def position(self, mav=None, ms=None):
        mav = mav or self.mav
        return mav.local_position_ned_encode(self.ms if ms is None else ms, *[self._f(5) for _ in range(6)]).pack(mav)

    def outputs(self, mav=None):
        mav = mav or self.mav
        kind = self.rng.random()
        if kind < 0.4:
            vals = [self.rng.uniform(850.0, 2100.0) for _ in range(4)]
        elif kind < 0.8:
            vals = [self.rng.uniform(-2.0, 2.0) for _ in range(4)]
        elif kind < 0.9:
            vals = [math.nan, 0.5, 0.5, 0.5]
        else:
            vals = [0.0, 0.0, 0.0, 0.0]  # all zero: the payload is cut after `active`
        return mav.actuator_output_status_encode(self.ms * 1000 + self.rng.randrange(3000), 4, vals + [0.0] * 28
                                                 ).pack(mav)

    def tick(self):
        """Advance the vehicle clock: mostly 4 ms, sometimes jitter, a repeat or a step back."""
        r = self.rng.random()
        self.ms += 4 if r < 0.8 else (self.rng.choice([0, -4, 1, 3, 8, 120]))


def _datagrams(v: _Vehicle, rng: random.Random):
    """One tick's datagrams: (bytes, from_stranger)."""
    out = []
    r = rng.random()
    a, p, o = v.attitude(), v.position(), v.outputs()
    if r < 0.45:  # one message per datagram (PX4, the mock in real time), in a random order
        parts = [a, p, o]
        if rng.random() < 0.2:
            parts.remove(rng.choice(parts))  # one missing (the position of the tick, ...)
        rng.shuffle(parts)
        out += [(x, False) for x in parts]
    elif r < 0.75:  # several frames back to back (lockstep mock, PX4's bundles)
        parts = [p, a, o]
        rng.shuffle(parts)
        if rng.random() < 0.3:
            parts.append(m2.MAVLink_heartbeat_message(2, 12, 1, 65536 * 6, 4, 3).pack(v.mav))
            rng.shuffle(parts)
        out.append((b"".join(parts), False))
    else:
        kind = rng.randrange(12)
        if kind == 0:
            out.append((v.attitude(v.other_sys), False))
        elif kind == 1:
            out.append((v.position(v.other_comp), False))
        elif kind == 2:
            out.append((v.attitude(v.signed), False))
        elif kind == 3:
            bad = bytearray(a)
            bad[-1] ^= 0x5A  # bad CRC
            out.append((bytes(bad), False))
        elif kind == 4:
            out.append((m2.MAVLink_heartbeat_message(2, 12, 1, 65536 * 6, 4, 3).pack(v.mav), False))
        elif kind == 5:
            out.append((bytes(rng.randrange(256) for _ in range(rng.randrange(40))), False))
        elif kind == 6:
            out.append((a, True))  # the right frames from another address
            out.append((p, True))
        elif kind == 7:
            bad = bytearray(p + a)
            bad[len(p) + 5] ^= 0xFF  # a bundle whose second frame's CRC fails
            out.append((bytes(bad), False))
        elif kind == 8:
            out.append((p + a[:-3], False))  # a bundle cut short
        elif kind == 9:
            m1 = m2.MAVLink(None, srcSystem=1, srcComponent=1)
            m1.WIRE_PROTOCOL_VERSION = "1.0"
            out.append((m2.MAVLink_heartbeat_message(2, 12, 1, 0, 4, 3).pack(m1, force_mavlink1=True), False))
        elif kind == 10:
            out.append((m2.MAVLink_command_ack_message(176, 0).pack(v.mav), False))
            out.append((m2.MAVLink_extended_sys_state_message(0, rng.randrange(5)).pack(v.mav), False))
            out.append((m2.MAVLink_sys_status_message(*[rng.randrange(2**31) for _ in range(3)], 250, 12000, -1, -1,
                                                      0, 0, 0, 0, 0, 0).pack(v.mav), False))
            out.append((m2.MAVLink_servo_output_raw_message(rng.randrange(2**32), 0, *[rng.randrange(900, 2100)
                                                                                      for _ in range(8)]
                                                            ).pack(v.mav if rng.random() < 0.8 else v.other_comp),
                        False))
        else:
            out.append((b"", False))
            out.append((p, False))
            out.append((a, False))
    v.tick()
    return out


@pytest.mark.parametrize("scheme,seed", [("udpin", 1), ("udpin", 2), ("udpout", 3)])
def test_compiled_reader_is_the_python_read_path_bit_for_bit(scheme, seed):
    pair = _Pair(scheme)
    if pair.compiled._creader is None:
        pair.close()
        pytest.skip("compiled kernels not built")
    rng = random.Random(seed)
    v = _Vehicle(rng)
    t_rx = 100.0
    try:
        n_states = 0
        for _batch in range(400):
            grams = []
            for _ in range(rng.randrange(1, 6)):
                grams += _datagrams(v, rng)
            for data, stranger in grams[:60]:
                pair.send(data, stranger)
            t_rx += rng.choice([0.004, 0.004, 0.001, 2.5])  # 2.5 s: a peer may move (udpin)
            pair.read(t_rx)
            a, b = pair.links[0][0], pair.links[1][0]
            assert [_sample(s) for s in pair.samples[0]] == [_sample(s) for s in pair.samples[1]]
            assert _state(a) == _state(b)
            n_states = len(pair.samples[0])
        ss = pair.compiled.stats
        # the mix exercised every branch: states, skips, foreign, bad, overwritten
        assert n_states > 300 and ss.rx_skipped > 20 and ss.rx_foreign > 5 and ss.rx_bad > 10 and ss.overwritten > 50
    finally:
        pair.close()


def test_the_python_and_compiled_paths_alternate_on_one_link():
    """The compiled reader keeps no state of its own: a link that switches path between wake-ups
    (signing turned on and off, the kernels off) gives the samples one path alone gives."""
    pair = _Pair("udpin")
    if pair.compiled._creader is None:
        pair.close()
        pytest.skip("compiled kernels not built")
    rng = random.Random(9)
    v = _Vehicle(rng)
    creader = pair.compiled._creader
    t_rx = 50.0
    try:
        for k in range(300):
            pair.compiled._creader = creader if k % 3 else None
            for data, stranger in _datagrams(v, rng):
                pair.send(data, stranger)
            t_rx += 0.004
            pair.read(t_rx)
        assert [_sample(s) for s in pair.samples[0]] == [_sample(s) for s in pair.samples[1]]
        assert _state(pair.links[0][0]) == _state(pair.links[1][0])
        assert len(pair.samples[0]) > 150
    finally:
        pair.close()


def test_compiled_rate_setpoint_frame_is_the_python_frame():
    """``Codec.rate_setpoint`` (what ``send_rate_setpoint`` sends when compiled) against the Python
    conversions and encode, byte for byte: NaN / inf rates sent as zero rates, thrust clamped to
    0..1 (NaN: 0), stamps beyond 32 bits masked, ints and numpy floats as values."""
    import numpy as np

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    links = []
    for compiled in (True, False):
        link = PymavlinkLink(f"udpout://127.0.0.1:{rx.getsockname()[1]}")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        link._sock, link._fd, link._peer = s, s.fileno(), rx.getsockname()
        if not compiled:
            link._rate_frame = None
        links.append(link)
    if links[0]._rate_frame is None:
        pytest.skip("compiled kernels not built")
    rng = random.Random(5)
    v = _Vehicle(rng)
    try:
        for k in range(2000):
            w = [v._f(10.0) for _ in range(3)]
            if k % 7 == 0:
                w = np.array(w)
            elif k % 11 == 0:
                w = [1, -2, 0]
            th = rng.choice([v._f(2.0), 0.5, 1.5, -0.1, math.nan, np.float64(0.3), 1])
            stamp = rng.choice([rng.randrange(2**32), 2**32 + rng.randrange(1000), k])
            frames = []
            for link in links:
                link.send_rate_setpoint(w, th, stamp)
                frames.append(rx.recv(1000))
            assert frames[0] == frames[1], (w, th, stamp)
        assert links[0].stats.tx_setpoints == links[1].stats.tx_setpoints == 2000
        assert links[0].mav.seq == links[1].mav.seq
    finally:
        rx.close()
        for link in links:
            link._sock.close()


class _StreamTrio:
    """Three links reading one byte stream (a serial port, TCP) through socket pairs: the compiled
    framer (``Reader.frames``), the Python framer (``_read_frames_stream``) and pymavlink's parser
    alone (the codec off)."""

    def __init__(self):
        self.links, self.tx = [], []
        self.samples: list[list] = [[], [], []]
        for k in range(3):
            link = PymavlinkLink("tcpout://127.0.0.1:5760")
            a, b = socket.socketpair()
            a.setblocking(False)
            link._stream, link._fd = a, a.fileno()
            if k >= 1:
                link._creader = None
            if k == 2:
                link.codec.available = False
            link.on_state(self.samples[k].append)
            self.links.append(link)
            self.tx.append(b)

    def feed(self, chunk: bytes, t_rx: float) -> None:
        for link, b in zip(self.links, self.tx):
            b.sendall(chunk)
            _read_at(link, t_rx)

    def close(self):
        for link, b in zip(self.links, self.tx):
            link._stream.close()
            b.close()


@pytest.mark.parametrize("seed", [11, 12])
def test_stream_framer_compiled_python_and_pymavlink_give_the_same_states(seed):
    """A serial or TCP stream cut at random places (a frame split over reads, several frames in one
    read), with garbage, bad CRCs, MAVLink 1, signed frames and other systems between the frames:
    the compiled and the Python framer agree on everything (samples bit for bit, status, counters,
    the carried partial frame); pymavlink's parser alone gives the same samples and status."""
    trio = _StreamTrio()
    if trio.links[0]._creader is None:
        trio.close()
        pytest.skip("compiled kernels not built")
    rng = random.Random(seed)
    v = _Vehicle(rng)
    stream = bytearray()
    for _ in range(1500):
        for data, stranger in _datagrams(v, rng):
            if not stranger:
                stream += data
    t_rx = 10.0
    i = 0
    try:
        while i < len(stream):
            k = rng.choice([1, 5, 40, 100, 300, 1000])
            trio.feed(bytes(stream[i:i + k]), t_rx)
            i += k
            t_rx += 0.004
            a, b, c = trio.links
            assert [_sample(s) for s in trio.samples[0]] == [_sample(s) for s in trio.samples[1]]
            assert _state(a) == _state(b) and a._sbuf == b._sbuf
        ref = [_sample(s) for s in trio.samples[2]]
        assert [_sample(s) for s in trio.samples[0]] == ref and len(ref) > 200
        st = [(lk.status.motors, lk.status.mode, lk.status.landed_state, lk.status.heartbeats, lk.status.sensors_health)
              for lk in trio.links]
        assert st[0] == st[1] == st[2]
    finally:
        trio.close()


def test_compiled_wake_up_is_readable_bit_for_bit():
    """``Reader.readable`` (what the loop calls when the link is compiled: ``_reader_callback``)
    is ``PymavlinkLink._readable``: the same samples (all but their ``t_rx``: each takes its own
    clock reading) and link state, the samples :class:`StateSample` instances made without its
    ``__init__`` (``fast_new``) yet equal to the ones it makes."""
    import time

    from offboard.flight.transport.base import StateSample

    pair = _Pair("udpin")
    if pair.compiled._creader is None:
        pair.close()
        pytest.skip("compiled kernels not built")
    link = pair.compiled
    assert link._reader_callback() == link._creader.readable
    assert link._creader.fast_new
    rng = random.Random(11)
    v = _Vehicle(rng)
    start = time.perf_counter()
    try:
        for _ in range(300):
            for data, stranger in _datagrams(v, rng):
                pair.send(data, stranger)
            t0 = time.perf_counter()
            link._creader.readable()
            t1 = time.perf_counter()
            _read_at(pair.links[1][0], t1)
        a, b = pair.samples
        assert len(a) > 150
        assert [_sample(s)[:6] + _sample(s)[7:] for s in a] == [_sample(s)[:6] + _sample(s)[7:] for s in b]
        assert all(type(s) is StateSample for s in a)
        assert all(x == StateSample(x.stamp_ms, x.t, x.p, x.v, x.q, x.w, x.t_rx, x.seq, x.source) for x in a)
        assert all(start <= s.t_rx <= t1 for s in a) and t0 >= start  # time.perf_counter's clock
        sa, sb = _state(pair.links[0][0]), _state(pair.links[1][0])
        # all but _att_rx and _peer_rx (clock readings, as t_rx)
        assert sa[:7] + sa[8:9] + sa[10:] == sb[:7] + sb[8:9] + sb[10:]
    finally:
        pair.close()


def test_samples_of_another_type_are_made_by_calling_it():
    """A sample type the Reader cannot fill slot by slot (a subclass with a ``__post_init__``, or
    one without ``__slots__``) is called as the Python path calls it."""
    from offboard.flight.transport import pymavlink_link as mod
    from offboard.flight.transport.base import StateSample

    made = []

    class Checked(StateSample):
        __slots__ = ()

        def __post_init__(self):
            made.append(self.seq)

    class Plain:
        def __init__(self, *a):
            (self.stamp_ms, self.t, self.p, self.v, self.q, self.w, self.t_rx, self.seq, self.source) = a

    link = PymavlinkLink("udpin://127.0.0.1:14550")
    if link._creader is None:
        pytest.skip("compiled kernels not built")
    for cls in (Checked, Plain):
        r = mod._native_codec.Reader(link, link.codec.native, cls, mod.motor_fractions, True, mod.PEER_HOLD,
                                     float(mod._PWM_MIN), float(mod._PWM_SPAN))
        assert not r.fast_new
    assert mod._native_codec.Reader(link, link.codec.native, StateSample, mod.motor_fractions, True, mod.PEER_HOLD,
                                    float(mod._PWM_MIN), float(mod._PWM_SPAN)).fast_new
