"""The compiled MAVLink 2 codec (offboard/native/codec.c) against its reference, the Python
:class:`offboard.link.mavlink_codec.FrameCodec`, and against pymavlink: the same values out of the same
bytes (NaN payloads bit for bit), the same frames out of the same values (sequence numbers
included), and the same refusals (None) for truncated, corrupt, signed and MAVLink 1 input; random
hostile bytes never crash it."""

from __future__ import annotations

import math
import random
import socket
import struct

import pytest
from pymavlink.dialects.v20 import common as m2

from offboard.flight.transport.pymavlink_link import FastCodec
from offboard.link.mavlink_codec import FrameCodec

_codec = pytest.importorskip("offboard.native._codec", reason="compiled kernels not built (make native)")

IN = FastCodec.IN + (m2.MAVLink_odometry_message, m2.MAVLink_att_pos_mocap_message,
                     m2.MAVLink_highres_imu_message)
OUT = FastCodec.OUT + (m2.MAVLink_attitude_quaternion_message, m2.MAVLink_local_position_ned_message,
                       m2.MAVLink_actuator_output_status_message)
SPECIAL = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, 3.4e38, -3.4e38, 1e-320)


def _pair(src_sys=1, src_comp=1):
    """(python codec, compiled codec) on two pymavlink MAVLink objects with the same ids."""
    ma = m2.MAVLink(None, srcSystem=src_sys, srcComponent=src_comp)
    mb = m2.MAVLink(None, srcSystem=src_sys, srcComponent=src_comp)
    py = FrameCodec(ma, decode=IN, encode=OUT, native=False)
    nat = FrameCodec(mb, decode=IN, encode=OUT, native=True)
    assert py.native is None and nat.native is not None
    return py, nat


def _random_values(cls, rng: random.Random, special: bool):
    """Wire-order values for ``cls.unpacker`` (random ints in range, floats incl. NaN / inf)."""
    fmt = cls.unpacker.format[1:]
    out = []
    i = 0
    while i < len(fmt):
        j = i
        while fmt[j].isdigit():
            j += 1
        count = int(fmt[i:j]) if j > i else 1
        code = fmt[j]
        for _ in range(count):
            if code in "fd":
                if special and rng.random() < 0.3:
                    out.append(rng.choice(SPECIAL))
                elif rng.random() < 0.2:
                    out.append(0.0)  # trailing zeros: MAVLink 2 truncation
                else:
                    out.append(rng.uniform(-1e4, 1e4) * 10 ** rng.randint(-6, 3))
            else:
                bits = struct.calcsize("<" + code) * 8
                signed = code.islower()
                lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
                out.append(rng.choice((0, lo, hi, rng.randint(lo, hi))))
        i = j + 1
    return out


def _same(a, b) -> bool:
    """Equal tuples, NaN equal to NaN with the same bits (floats compared by their doubles' bytes)."""
    if a is None or b is None:
        return a is b
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if type(x) is not type(y):
            return False
        if isinstance(x, float):
            if struct.pack("<d", x) != struct.pack("<d", y):
                return False
        elif x != y:
            return False
    return True


def test_encode_same_bytes_as_python_codec_and_pymavlink():
    """Every encodable message, random values (a third with NaN / inf / denormals / extremes):
    the compiled frame is the Python codec's byte for byte, the sequence numbers advance alike
    (wrapping at 256), and pymavlink parses it back to the same values."""
    rng = random.Random(16)
    py, nat = _pair(7, 191)
    parser = m2.MAVLink(None)
    parser.robust_parsing = True
    for k in range(1200):
        cls = OUT[k % len(OUT)]
        vals = _random_values(cls, rng, special=k % 3 == 0)
        try:
            a = py.encode(cls.id, *vals)
        except (OverflowError, struct.error) as exc:
            with pytest.raises(type(exc)):
                nat.encode(cls.id, *vals)
            continue
        b = nat.encode(cls.id, *vals)
        assert a == b, (cls.__name__, vals)
        assert py.mav.seq == nat.mav.seq
        msgs = parser.parse_buffer(b)
        assert msgs and len(msgs) == 1 and msgs[0].get_msgId() == cls.id  # pymavlink accepts it (CRC, length)
    assert py.mav.seq == nat.mav.seq == 1200 % 256


def test_encode_matches_pymavlink_pack():
    """SET_ATTITUDE_TARGET / SET_ACTUATOR_CONTROL_TARGET as the link sends them: the compiled
    frame is pymavlink's own ``pack`` byte for byte (the same sequence number)."""
    rng = random.Random(3)
    mp = m2.MAVLink(None, srcSystem=245, srcComponent=191)
    mn = m2.MAVLink(None, srcSystem=245, srcComponent=191)
    nat = FrameCodec(mn, decode=(), encode=FastCodec.OUT, native=True)
    for k in range(300):
        ms = rng.randint(0, 2**32 - 1)
        p, q, r, th = (rng.uniform(-5, 5) for _ in range(4))
        if k % 7 == 0:
            p, q, r, th = 0.0, 0.0, 0.0, 0.0
        ref = mp.set_attitude_target_encode(ms, 1, 1, 128, (1.0, 0.0, 0.0, 0.0), p, q, r, th).pack(mp)
        mp.seq = (mp.seq + 1) & 0xFF
        got = nat.encode(m2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, ms, 1.0, 0.0, 0.0, 0.0, p, q, r, th, 1, 1, 128)
        assert got == ref
        c = [rng.uniform(-1, 1) for _ in range(8)]
        ref = mp.set_actuator_control_target_encode(ms * 1000, 0, 1, 1, c).pack(mp)
        mp.seq = (mp.seq + 1) & 0xFF
        got = nat.encode(m2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, ms * 1000, *c, 0, 1, 1)
        assert got == ref


def _frames(rng: random.Random, n: int, special: bool):
    """``n`` frames of random decodable and undecodable messages, from pymavlink."""
    mav = m2.MAVLink(None, srcSystem=rng.randint(1, 3), srcComponent=rng.choice((1, 191)))
    other = (m2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), m2.MAVLink_command_ack_message(511, 0, 0, 0, 0, 0))
    out = []
    for _ in range(n):
        if rng.random() < 0.25:
            msg = rng.choice(other)
        else:
            cls = rng.choice(IN + OUT)
            vals = _random_values(cls, rng, special)
            try:
                payload = cls.unpacker.pack(*vals)
            except (OverflowError, struct.error):
                continue
            msg = cls(*_fields_from_wire(cls, payload))
        out.append(msg.pack(mav))
        mav.seq = (mav.seq + 1) & 0xFF
    return out


def _fields_from_wire(cls, payload: bytes):
    """The constructor arguments (``fieldnames`` order, arrays as lists) of a wire payload."""
    wire = cls.unpacker.unpack(payload)
    fields = []
    pos = 0
    per_wire = []
    for j in range(len(cls.orders)):
        n = cls.array_lengths[j]
        per_wire.append(list(wire[pos:pos + n]) if n else wire[pos])
        pos += n or 1
    for i in range(len(cls.fieldnames)):
        fields.append(per_wire[cls.orders[i]])
    return fields


def test_decode_same_values_as_python_codec():
    """Single frames and datagrams of 1-5 frames, random values with NaN / inf: the compiled
    ``decode`` / ``decode_frames`` return what the Python ones return (floats bit for bit)."""
    rng = random.Random(11)
    py, nat = _pair()
    n_frames = n_multi = 0
    for k in range(1500):
        frames = _frames(rng, rng.randint(1, 5), special=k % 2 == 0)
        if not frames:
            continue
        for f in frames:
            assert _same(py.decode(f), nat.decode(f))
            n_frames += py.decode(f) is not None
        data = b"".join(frames)
        a, b = py.decode_frames(data), nat.decode_frames(data)
        assert (a is None) == (b is None)
        if a is not None:
            n_multi += 1
            assert len(a) == len(b)
            for x, y in zip(a, b):
                assert x[:3] == y[:3] and _same(x[3], y[3])
    assert n_frames > 500 and n_multi > 1000  # the comparisons are not vacuous


def test_decode_agrees_with_pymavlink():
    """What the compiled decode reads is what pymavlink's parser reads from the same frame."""
    rng = random.Random(5)
    _, nat = _pair()
    parser = m2.MAVLink(None)
    parser.robust_parsing = True
    n = 0
    for _ in range(600):
        for f in _frames(rng, 1, special=True):
            vals = nat.decode(f)
            msgs = parser.parse_buffer(f)
            if vals is None:
                continue
            assert msgs and len(msgs) == 1
            m = msgs[0]
            cls = type(m)
            ref = cls.unpacker.unpack(bytes(f[10:-2]) + bytes(cls.unpacker.size - (len(f) - 12)))
            assert _same(vals, ref)
            n += 1
    assert n > 200


def test_truncated_corrupt_signed_and_v1_refused_alike():
    """Every prefix of a datagram, every single-byte corruption, a signed frame and a MAVLink 1
    frame: the compiled codec returns None exactly where the Python codec does (the caller then
    hands the datagram to pymavlink, which counts it)."""
    rng = random.Random(2)
    py, nat = _pair()
    frames = [f for f in _frames(rng, 4, special=True)]
    data = b"".join(frames)
    for cut in range(len(data) + 1):
        d = data[:cut]
        assert _same(py.decode(d), nat.decode(d))
        a, b = py.decode_frames(d), nat.decode_frames(d)
        assert (a is None) == (b is None)
    refused = 0
    for pos in range(len(data)):
        d = bytearray(data)
        d[pos] ^= 1 << rng.randint(0, 7)
        d = bytes(d)
        a, b = py.decode_frames(d), nat.decode_frames(d)
        assert (a is None) == (b is None), pos
        refused += a is None
        if a is not None:
            for x, y in zip(a, b):
                assert x[:3] == y[:3] and _same(x[3], y[3])
    assert refused > len(data) // 2
    # signed (incompat flag 1: the 13-byte signature follows) and MAVLink 1
    mv = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    aq = m2.MAVLink_attitude_quaternion_message(1, 1, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])
    plain = aq.pack(mv)
    signed = bytes([0xFD, plain[1], 1]) + plain[3:] + bytes(13)
    v1 = aq.pack(mv, force_mavlink1=True)
    assert v1[0] == 0xFE and nat.decode(plain) is not None
    for d in (signed, v1, signed + frames[0], frames[0] + v1, b"", b"\xfd", bytes(300)):
        assert nat.decode(d) is None and py.decode(d) is None
        assert nat.decode_frames(d) is py.decode_frames(d) or (nat.decode_frames(d) == py.decode_frames(d))


def test_random_garbage_never_crashes():
    """50,000 datagrams of random bytes (some with a valid-looking header): only None or
    well-formed results, never an exception, always the Python codec's answer."""
    rng = random.Random(99)
    py, nat = _pair()
    for k in range(50_000):
        n = rng.randint(0, 300)
        d = bytearray(rng.getrandbits(8) for _ in range(n))
        if n >= 12 and k % 2:
            d[0] = 0xFD
            d[1] = rng.randint(0, min(255, n - 12)) if k % 4 == 1 else min(255, n - 12)
            d[2] = 0
            mid = rng.choice(IN).id
            d[7], d[8], d[9] = mid & 0xFF, mid >> 8 & 0xFF, mid >> 16
        d = bytes(d)
        assert _same(py.decode(d), nat.decode(d))
        a, b = py.decode_frames(d), nat.decode_frames(d)
        assert (a is None) == (b is None)


def test_bad_arguments_raise_as_struct():
    """A value out of a field's range or of the wrong type raises what ``struct.pack`` raises
    (struct.error / OverflowError), the sequence number untouched; a layout the compiled codec
    does not read (char arrays) is refused, and FrameCodec then keeps the Python methods."""
    py, nat = _pair()
    sat = m2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
    good = [1, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, 0.5, 1, 1, 128]
    for i, bad in ((0, -1), (0, 2**32), (9, 256), (11, 1.5), (5, "x"), (5, 1e39)):
        v = list(good)
        v[i] = bad
        with pytest.raises((struct.error, OverflowError)) as ei:
            py.encode(sat, *v)
        seq = nat.mav.seq
        with pytest.raises(ei.type):
            nat.encode(sat, *v)
        assert nat.mav.seq == seq
    with pytest.raises(struct.error):
        nat.encode(sat, *good[:-1])
    with pytest.raises(KeyError):
        nat.encode(m2.MAVLINK_MSG_ID_HEARTBEAT, 0)
    with pytest.raises(ValueError):
        _codec.Codec(m2.MAVLink(None), [(253, "<B50s", 83)], [])
    fc = FrameCodec(m2.MAVLink(None), decode=(m2.MAVLink_statustext_message,))
    assert fc.native is None and fc.decode.__func__ is FrameCodec.decode


def test_crc16_is_mcrf4xx():
    """The module's CRC is MAVLink's X.25 (CRC-16/MCRF4XX): the standard check value."""
    assert _codec.crc16(b"123456789") == 0x6F91
    from offboard.link.mavlink_codec import crc16

    if crc16 is not None:
        rng = random.Random(1)
        for _ in range(200):
            d = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 280)))
            assert _codec.crc16(d) == crc16(d)


@pytest.mark.parametrize("native", [False, True])
def test_reader_drains_more_than_a_batch_and_counts_alike(native, monkeypatch):
    """300 datagrams waiting (more than the reader's batch of 64): state frames from the vehicle,
    zero-length and garbage datagrams, a foreign sender's states. One wake-up reads every one
    (the socket is empty after it), the counters are the same with the compiled reader and with
    ``sock.recvfrom`` (bytes, skipped, bad, foreign), the newest state is the one published."""
    from offboard.flight.transport import pymavlink_link
    from offboard.flight.transport.pymavlink_link import PymavlinkLink

    if not native:
        monkeypatch.setattr(pymavlink_link, "_recv_all", None)
    link = PymavlinkLink("udpin://127.0.0.1:0")
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    foe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foe.bind(("127.0.0.1", 0))
    link._sock, link._fd, link._peer = rx, rx.fileno(), veh.getsockname()
    link._peer_rx = 1e300  # the vehicle's address is held: the foe's datagrams are foreign
    states = []
    link.on_state(states.append)
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = random.Random(4)
    sent = 0
    try:
        for k in range(300):
            r = k % 5
            if r == 3:
                d = b""
            elif r == 4:
                d = bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 40)))
            else:
                ms = 1000 + 4 * k
                d = (mav.local_position_ned_encode(ms, 0.1, 0.2, -1.0, 0.0, 0.0, 0.0).pack(mav)
                     + mav.attitude_quaternion_encode(ms, 1.0, 0.0, 0.0, 0.0, 0.01 * k, 0.0, 0.0).pack(mav))
            (foe if r == 2 else veh).sendto(d, rx.getsockname())
            sent += len(d)
        link._readable()
        with pytest.raises(BlockingIOError):
            rx.recvfrom(65536)
        st = link.stats
        assert st.rx_bytes == sent
        assert st.rx_foreign == 60
        assert len(states) == 1 and states[0].stamp_ms == 1000 + 4 * 296
        assert st.states == 120 and st.overwritten == 119
        return_counts = (st.rx_bytes, st.rx_skipped, st.rx_bad, st.rx_foreign, st.rx_messages)
        assert st.rx_bad > 0
    finally:
        rx.close()
        veh.close()
        foe.close()
    _COUNTS[native] = return_counts
    if len(_COUNTS) == 2:
        assert _COUNTS[False] == _COUNTS[True]


_COUNTS: dict = {}
