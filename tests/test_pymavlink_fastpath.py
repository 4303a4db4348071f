"""The pymavlink link's fast path for datagrams of several MAVLink 2 frames (PX4's UDP transport
and the mock in lockstep bundle frames): the same states, status and counters as pymavlink's
parser, with the state frames read by :class:`offboard.link.mavlink_codec.FrameCodec` and only the
other needed frames (HEARTBEAT, SYS_STATUS, ...) given to pymavlink.

Two links listen on loopback; one vehicle socket sends both the same datagrams. The reference
link has the codec switched off (``codec.available = False``: every datagram through pymavlink,
as with signing), the other takes the fast path.
"""

from __future__ import annotations

import asyncio
import socket

import pytest
from pymavlink.dialects.v20 import common as m2

from offboard.flight.transport.base import px4_custom_mode
from offboard.flight.transport.pymavlink_link import PymavlinkLink
from offboard.link.linkurl import free_udp_port
from offboard.link.signing import signing_timestamp

KEY = bytes(range(32))


class _Counting:
    """Wraps a link's pymavlink parser: the bytes it was given."""

    def __init__(self, link: PymavlinkLink):
        self.bytes: list[bytes] = []
        parse = link._parser.parse_buffer

        def parse_buffer(data):
            self.bytes.append(bytes(data))
            return parse(data)

        link._parser.parse_buffer = parse_buffer


async def _links(*, signing: bool = False):
    """A vehicle socket and two connected links: (vehicle, send, fast, reference)."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    mav = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    if signing:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp()
    links = []
    for fast in (True, False):
        port = free_udp_port()
        link = PymavlinkLink(f"udpin://127.0.0.1:{port}")
        if signing:
            link.setup_signing(KEY)
        if not fast:
            link.codec.available = False
        links.append((link, ("127.0.0.1", port)))

    def send(data: bytes) -> None:
        for _, addr in links:
            vehicle.sendto(data, addr)

    hb = m2.MAVLink_heartbeat_message(2, 12, 1, px4_custom_mode(4, 3), 3, 3)
    connects = [asyncio.ensure_future(link.connect(3.0)) for link, _ in links]
    for _ in range(100):
        send(hb.pack(mav))
        await asyncio.sleep(0.02)
        if all(c.done() for c in connects):
            break
    for c in connects:
        await c
    return vehicle, mav, send, links[0][0], links[1][0]


def _sample(s):
    return (s.stamp_ms, s.t, s.p, s.v, s.q, s.w, s.seq, s.source)


def _status(link):
    st = link.status
    return (st.heartbeats, st.armed, st.mode, st.custom_mode, st.system_status, st.motors, st.motors_source,
            st.landed_state, st.sensors_present, st.sensors_enabled, st.sensors_health)


def _counters(link):
    st = link.stats
    return (st.rx_messages, st.rx_bad, st.rx_skipped, st.rx_foreign, st.states, st.overwritten)


def _tick_messages(ms: int, armed: bool = True):
    """One tick of a vehicle in OFFBOARD: the state pair, motors, heartbeat, landed state, health."""
    lpos = m2.MAVLink_local_position_ned_message(ms, 0.25, -0.5, -1.5, 0.125, -0.0625, 0.03125)
    aq = m2.MAVLink_attitude_quaternion_message(ms, 0.9950041652780258, 0.0, 0.09983341664682815, 0.0,
                                                0.01, -0.02, 0.03, [0.0] * 4)
    aos = m2.MAVLink_actuator_output_status_message(ms * 1000, 4, [0.5, 0.52, 0.48, 0.51] + [0.0] * 28)
    hb = m2.MAVLink_heartbeat_message(2, 12, 1 | (128 if armed else 0), px4_custom_mode(6, 0),
                                      4 if armed else 3, 3)
    ext = m2.MAVLink_extended_sys_state_message(0, 2)
    sys_status = m2.MAVLink_sys_status_message(0x2F, 0x2F, 0x2F, 250, 12000, -1, -1, 0, 0, 0, 0, 0, 0)
    return lpos, aq, aos, hb, ext, sys_status


async def _close(vehicle, *links):
    for link in links:
        await link.close()
    vehicle.close()


@pytest.mark.parametrize("order", ["position_first", "attitude_first"])
async def test_bundled_datagram_same_state_and_status_as_pymavlink(order):
    vehicle, mav, send, fast, ref = await _links()
    try:
        got = {fast: [], ref: []}
        fast.on_state(got[fast].append)
        ref.on_state(got[ref].append)
        counting = _Counting(fast)
        send(_tick_messages(1000)[0].pack(mav))  # a first position: every attitude below completes a state
        await asyncio.sleep(0.03)
        c0 = {lk: _counters(lk) for lk in (fast, ref)}
        for k in range(1, 6):
            lpos, aq, aos, hb, ext, sys_status = _tick_messages(1000 + 4 * k)
            state = [lpos, aq] if order == "position_first" else [aq, lpos]
            text = m2.MAVLink_statustext_message(6, b"tick three")
            msgs = state + [aos] + ([hb, ext, sys_status, text] if k == 3 else [])
            frames = [m.pack(mav) for m in msgs]
            send(b"".join(frames))
            await asyncio.sleep(0.03)
            if k == 3:
                slow = frames[6:]
        assert len(got[fast]) == len(got[ref]) == 5
        assert [_sample(s) for s in got[fast]] == [_sample(s) for s in got[ref]]
        s = got[fast][-1]
        assert s.stamp_ms == 1020 and s.p == (0.25, -0.5, -1.5) and s.w == pytest.approx((0.01, -0.02, 0.03))
        assert s.v == (0.125, -0.0625, pytest.approx(0.03125)) and s.source == "ATTITUDE_QUATERNION"
        assert _status(fast) == _status(ref)
        assert fast.status.mode == "OFFBOARD" and fast.status.armed and fast.status.landed_state == 2
        assert fast.status.motors == pytest.approx((0.5, 0.52, 0.48, 0.51))
        d_fast = [a - b for a, b in zip(_counters(fast), c0[fast])]
        d_ref = [a - b for a, b in zip(_counters(ref), c0[ref])]
        assert d_fast == d_ref == [5 * 3 + 4, 0, 0, 0, 5, 0]
        assert fast.status.statustext[-1][1:] == ref.status.statustext[-1][1:] == (6, "tick three")
        # pymavlink saw only the frame the codec does not read (the STATUSTEXT; the codec reads the
        # state, HEARTBEAT, EXTENDED_SYS_STATE, SYS_STATUS and the outputs), on its own
        assert counting.bytes == slow
    finally:
        await _close(vehicle, fast, ref)


async def test_bundled_datagram_skips_unused_and_other_systems_without_decoding():
    vehicle, mav, send, fast, ref = await _links()
    try:
        got = {fast: [], ref: []}
        fast.on_state(got[fast].append)
        ref.on_state(got[ref].append)
        counting = _Counting(fast)
        other = m2.MAVLink(None, srcSystem=2, srcComponent=1)
        c0 = {lk: _counters(lk) for lk in (fast, ref)}
        lpos, aq, *_ = _tick_messages(2000)
        unused = m2.MAVLink_vfr_hud_message(1.0, 1.0, 90, 50, -1.5, 0.0)  # a message the link does not use
        foreign = m2.MAVLink_attitude_quaternion_message(2000, 0.0, 1.0, 0.0, 0.0, 5.0, 5.0, 5.0, [0.0] * 4)
        send(lpos.pack(mav) + unused.pack(mav) + foreign.pack(other) + aq.pack(mav))
        await asyncio.sleep(0.05)
        assert [_sample(s) for s in got[fast]] == [_sample(s) for s in got[ref]]
        assert len(got[fast]) == 1 and got[fast][0].q == pytest.approx((0.9950041652780258, 0.0, 0.0998334166, 0.0))
        d_fast = [a - b for a, b in zip(_counters(fast), c0[fast])]
        d_ref = [a - b for a, b in zip(_counters(ref), c0[ref])]
        # fast: two frames skipped undecoded; pymavlink: decodes all four, one is another system's
        assert d_fast == [2, 0, 2, 0, 1, 0]
        assert d_ref == [4, 0, 0, 1, 1, 0]
        assert counting.bytes == []
    finally:
        await _close(vehicle, fast, ref)


async def test_bundled_datagram_with_a_bad_state_frame_goes_whole_to_pymavlink():
    vehicle, mav, send, fast, ref = await _links()
    try:
        got = {fast: [], ref: []}
        fast.on_state(got[fast].append)
        ref.on_state(got[ref].append)
        counting = _Counting(fast)
        c0 = {lk: _counters(lk) for lk in (fast, ref)}
        hb0 = fast.status.heartbeats
        lpos, aq, aos, hb, *_ = _tick_messages(3000)
        bad = bytearray(aq.pack(mav))
        bad[14] ^= 0x10  # a flipped payload bit: the CRC fails
        data = lpos.pack(mav) + bytes(bad) + hb.pack(mav)
        send(data)
        await asyncio.sleep(0.05)
        assert got[fast] == got[ref] == []
        assert _status(fast) == _status(ref) and fast.status.heartbeats == hb0 + 1
        d_fast = [a - b for a, b in zip(_counters(fast), c0[fast])]
        d_ref = [a - b for a, b in zip(_counters(ref), c0[ref])]
        assert d_fast == d_ref == [2, 1, 0, 0, 0, 0]
        assert counting.bytes == [data]
    finally:
        await _close(vehicle, fast, ref)


async def test_signed_bundles_always_go_through_pymavlink_and_the_verifier():
    vehicle, mav, send, fast, ref = await _links(signing=True)
    try:
        got = []
        fast.on_state(got.append)
        counting = _Counting(fast)
        lpos, aq, aos, *_ = _tick_messages(4000)
        signed = lpos.pack(mav) + aq.pack(mav) + aos.pack(mav)
        send(signed)
        await asyncio.sleep(0.05)
        assert len(got) == 1 and got[0].stamp_ms == 4000 and got[0].p == (0.25, -0.5, -1.5)
        assert counting.bytes == [signed]
        bad0 = fast.stats.rx_bad
        plain = m2.MAVLink(None, srcSystem=1, srcComponent=1)
        lpos, aq, aos, *_ = _tick_messages(4004)
        send(lpos.pack(plain) + aq.pack(plain) + aos.pack(plain))  # unsigned: dropped
        await asyncio.sleep(0.05)
        assert len(got) == 1 and fast.stats.rx_bad == bad0 + 3
    finally:
        await _close(vehicle, fast, ref)
