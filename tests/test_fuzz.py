"""Hostile input: 100,000 random and mutated MAVLink frames at the mock's and at the client's port.

Both must keep running and answering, count what they dropped, and let nothing of it change
the flight. The frames (seeded): random bytes, well-formed frames of every message id with
random payloads and ids (valid CRC), the same with bits flipped / cut short / lengthened /
a bogus signature block, several frames per datagram, and datagrams above 1600 bytes.
"""

from __future__ import annotations

import asyncio
import math
import random
import select
import socket
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from offboard.link.linkurl import free_udp_port

from _figures import record

N_FRAMES = 100_000
_IDS = sorted(mavlink2.mavlink_map)


def frame(rng: random.Random, sysid: int | None = None, compid: int | None = None, mid: int | None = None,
          payload: bytes | None = None) -> bytes:
    """One well-formed MAVLink 2 frame (right CRC) of message ``mid`` with a random payload."""
    mid = rng.choice(_IDS) if mid is None else mid
    cls = mavlink2.mavlink_map[mid]
    if payload is None:
        payload = rng.randbytes(rng.randint(1, cls.unpacker.size))
    sysid = rng.randint(0, 255) if sysid is None else sysid
    compid = rng.randint(0, 255) if compid is None else compid
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randint(0, 255), sysid, compid,
                      mid & 0xFFFF, mid >> 16)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate(bytes((cls.crc_extra,)))
    return hdr + payload + struct.pack("<H", crc.crc)


def mutate(rng: random.Random, f: bytes) -> bytes:
    """A damaged copy: bit flips, cut short, extended, a bogus signature, a bad length byte."""
    b = bytearray(f)
    kind = rng.randrange(5)
    if kind == 0:
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif kind == 1:
        b = b[:rng.randrange(1, len(b))]
    elif kind == 2:
        b += rng.randbytes(rng.randint(1, 40))
    elif kind == 3:
        b[2] |= 1  # flagged signed, with 13 random bytes as the "signature"
        b += rng.randbytes(13)
    else:
        b[1] = rng.randint(0, 255)
    return bytes(b)


def hostile_datagrams(rng: random.Random, n: int, *, sysid=None, compid=None, oversized=True) -> list[bytes]:
    """``n`` datagrams: 20 % random bytes, 30 % well-formed, 40 % damaged, 5 % several frames,
    5 % longer than 1600 bytes (when ``oversized``)."""
    out = []
    for _ in range(n):
        u = rng.random()
        if u < 0.20:
            d = rng.randbytes(rng.randint(0, 300))
            if d and rng.random() < 0.5:
                d = bytes((0xFD,)) + d[1:]
        elif u < 0.50:
            d = frame(rng, sysid, compid)
        elif u < 0.90:
            d = mutate(rng, frame(rng, sysid, compid))
        elif u < 0.95 or not oversized:
            d = b"".join(mutate(rng, frame(rng, sysid, compid)) if rng.random() < 0.5 else frame(rng, sysid, compid)
                         for _ in range(rng.randint(2, 6)))
        else:
            d = rng.randbytes(rng.randint(1601, 8000))
        out.append(d)
    return out


def reference_count(datagrams: list[bytes]) -> tuple[int, int, int, int]:
    """(messages, datagrams with no message, oversized, unknown ids) as a fresh pymavlink
    parser per datagram sees them (pymavlink is the reference decoder; a frame of an id it
    has no definition of comes out as MAVLink_unknown, unchecked: the mock drops it)."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    good = empty = big = unknown = 0
    for d in datagrams:
        if len(d) > 1600:
            big += 1
            continue
        mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, 8
        try:
            msgs = [m for m in (mav.parse_buffer(d) or []) if m.get_type() != "BAD_DATA"]
        except Exception:
            msgs = []
        n_unknown = sum(isinstance(m, mavlink2.MAVLink_unknown) for m in msgs)
        unknown += n_unknown
        good += len(msgs) - n_unknown
        empty += len(msgs) == n_unknown
    return good, empty, big, unknown


# ============================================================================ the mock FCU
def _recv_all(sock, rx, into: list) -> None:
    while True:
        try:
            data, _ = sock.recvfrom(65535)
        except BlockingIOError:
            return
        for m in rx.parse_buffer(data) or []:
            if m.get_type() != "BAD_DATA":
                into.append(m)


def _ask_param(sock, mav, rx, to, name: bytes, timeout: float = 2.0):
    """PARAM_REQUEST_READ; the PARAM_VALUE answer (or None). Everything received is drained."""
    sock.sendto(mav.param_request_read_encode(1, 1, name, -1).pack(mav), to)
    end = time.monotonic() + timeout
    got: list = []
    while time.monotonic() < end:
        select.select([sock], [], [], 0.05)
        _recv_all(sock, rx, got)
        for m in got:
            if m.get_type() == "PARAM_VALUE" and m.param_id == name.decode():
                return m
    return None


@pytest.mark.slow
def test_mock_survives_100k_hostile_frames_and_counts_them():
    from mock_fcu.testing import running_mock

    rng = random.Random(20261213)
    grams = hostile_datagrams(rng, N_FRAMES)
    good, empty, big, unknown = reference_count(grams)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    pings = 0
    try:
        with running_mock(api_port=sock.getsockname()[1]) as mock:
            api = ("127.0.0.1", mock.api_local_port)
            assert _ask_param(sock, mav, rx, api, b"MAV_SYS_ID") is not None
            pings += 1
            t0 = time.perf_counter()
            for k in range(0, len(grams), 400):
                for d in grams[k:k + 400]:
                    sock.sendto(d, api)
                # flow control: the answer comes after every datagram before it was handled,
                # so the mock's socket buffer never overflows (the counts below are exact)
                pv = _ask_param(sock, mav, rx, api, b"MAV_SYS_ID")
                pings += 1
                assert pv is not None, f"no answer after {k + 400} datagrams"
            t_fuzz = time.perf_counter() - t0
            assert mock.proc.poll() is None
            # still the same vehicle, still streaming
            pv = _ask_param(sock, mav, rx, api, b"MAV_SYS_ID")
            pings += 1
            assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 1  # PX4's int32 bytewise
            got: list = []
            end = time.monotonic() + 3.0  # 1.5 s would do on an idle machine
            while time.monotonic() < end:
                select.select([sock], [], [], 0.05)
                _recv_all(sock, rx, got)
            hb = [m for m in got if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
            att = [m for m in got if m.get_type() == "ATTITUDE_QUATERNION"]
            assert len(hb) >= 1 and len(att) >= 50  # 1 Hz heartbeat, 50 Hz attitude
            code = mock.stop()
        stats = mock.stats()
    finally:
        sock.close()
    assert code == 0
    drops = stats["rx_drops"]
    print(f"\n{N_FRAMES} datagrams in {t_fuzz:.2f} s: reference {good} messages, {empty} empty, {big} "
          f"oversized, {unknown} of unknown ids; mock received {stats['messages_received']}, drops {drops}")
    assert drops["oversized"] == big and drops["unknown_id"] == unknown
    # every message pymavlink finds was received (nothing lost in the socket), nothing else
    assert stats["messages_received"] == good + pings
    # every datagram without a message was counted as dropped at least once
    assert drops["bad_data"] + drops["truncated"] + drops["unknown_id"] >= empty
    assert drops["wrong_target"] > 1000  # random target ids
    assert stats["deadlines_missed"] / stats["steps"] < 0.5
    # docs/reliability.md, section 2
    record("fuzz_mock_datagrams", len(grams))
    record("fuzz_mock_s", t_fuzz, unit="s")
    record("fuzz_mock_requests", pings)
    record("fuzz_mock_reference_messages", good)
    record("fuzz_mock_received", stats["messages_received"])
    record("fuzz_mock_oversized", drops["oversized"])
    record("fuzz_mock_bad_data", drops["bad_data"])
    record("fuzz_mock_truncated", drops["truncated"])
    record("fuzz_mock_wrong_target", drops["wrong_target"])
    record("fuzz_mock_non_finite", drops["non_finite"])
    record("fuzz_mock_unknown_id", drops["unknown_id"])
    record("fuzz_mock_handler_error", drops["handler_error"])
    record("fuzz_mock_after_heartbeats", len(hb))
    record("fuzz_mock_after_attitudes", len(att))


# ============================================================================ the client
@pytest.mark.slow
async def test_client_transport_survives_100k_hostile_frames_and_counts_them():
    from offboard.flight.transport.pymavlink_link import PymavlinkLink

    rng = random.Random(7)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    hostile = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    hostile.bind(("127.0.0.1", 0))
    port = free_udp_port()
    link = PymavlinkLink(f"udpin://127.0.0.1:{port}")
    vmav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    to = ("127.0.0.1", port)

    def hb():
        vehicle.sendto(vmav.heartbeat_encode(2, 12, 1, 4 << 16, 3).pack(vmav), to)

    states = []
    link.on_state(states.append)

    async def beat():
        while True:
            hb()
            await asyncio.sleep(0.05)

    task = asyncio.ensure_future(beat())
    try:
        await link.connect(5.0)
        task.cancel()
        # a state before the fuzz: one sample
        vehicle.sendto(vmav.local_position_ned_encode(1000, 0.1, 0.2, -1.0, 0, 0, 0).pack(vmav), to)
        vehicle.sendto(vmav.attitude_quaternion_encode(1000, 1.0, 0, 0, 0, 0, 0, 0, [0] * 4).pack(vmav), to)
        await asyncio.sleep(0.05)
        assert len(states) == 1
        st0 = link.stats
        base = (st0.rx_bad, st0.rx_foreign, st0.rx_skipped, st0.states, link.status.heartbeats)
        # half from another address (anything, even well-formed vehicle frames), half from the
        # vehicle's own address (link noise: damaged frames, other systems' frames, NaN states)
        n_half = N_FRAMES // 2
        from_hostile = hostile_datagrams(rng, n_half // 2, sysid=1, compid=1) + hostile_datagrams(rng, n_half // 2)
        noise = []
        while len(noise) < n_half:  # exactly n_half hostile datagrams: valid vehicle frames are redrawn
            u = rng.random()
            if u < 0.45:
                d = mutate(rng, frame(rng, 1, 1))
            elif u < 0.65:
                d = rng.randbytes(rng.randint(0, 300))
            elif u < 0.9:
                d = frame(rng, rng.randint(2, 255), rng.randint(0, 255))  # other systems
            elif u < 0.95:
                d = frame(rng, 1, rng.choice((0, 2, 100, 191, 250)))  # other components of system 1
            else:
                nan = math.nan
                d = vmav.attitude_quaternion_encode(2000 + len(noise), nan, 0, 0, 0, nan, 0, 0,
                                                    [0] * 4).pack(vmav)
            if not _is_valid_vehicle_frame(d):
                noise.append(d)
        assert len(from_hostile) + len(noise) == N_FRAMES
        # the vehicle keeps talking, as a real one streams: a SYS_STATUS now and every 500
        # datagrams. The link lets a vehicle move to a new address after PEER_HOLD = 2 s of
        # silence from its own (a rebooted vehicle); on a loaded machine, building the datagrams
        # above took more than 2 s in one run, and the hostile sender's well-formed vehicle frames
        # then got the link by that rule (with the flight long aborted on stale telemetry), not
        # by a fault. Signing (tests/test_signing.py) is what refuses such frames in any case.
        sys_status = vmav.sys_status_encode(0, 0, 0, 0, 16000, 0, 100, 0, 0, 0, 0, 0, 0).pack(vmav)
        vehicle.sendto(sys_status, to)
        await asyncio.sleep(0.01)
        t0 = time.perf_counter()
        for k in range(0, max(len(from_hostile), len(noise)), 50):
            for d in from_hostile[k:k + 50]:
                hostile.sendto(d, to)
            for d in noise[k:k + 50]:
                vehicle.sendto(d, to)
            if k % 250 == 0:
                vehicle.sendto(sys_status, to)
            await asyncio.sleep(0)  # let the reader drain (same loop)
        await asyncio.sleep(0.1)
        t_fuzz = time.perf_counter() - t0
        st = link.stats
        n_bad, n_foreign, n_skipped = st.rx_bad - base[0], st.rx_foreign - base[1], st.rx_skipped - base[2]
        print(f"\nclient: {len(from_hostile)} hostile + {len(noise)} noise datagrams in {t_fuzz:.2f} s: "
              f"rx_bad {n_bad}, rx_foreign {n_foreign}, rx_skipped {n_skipped}")
        # nothing of it changed the flight: no state, no heartbeat, same mode
        assert st.states == base[3] and len(states) == 1
        assert link.status.heartbeats == base[4] and link.status.mode == px4_mode()
        assert n_foreign >= len(from_hostile)  # every datagram from another address
        assert n_bad + n_foreign + n_skipped >= len(from_hostile) + len(noise)
        assert n_bad > 0.4 * len(noise)
        # and it still works: a heartbeat and a new state are decoded
        hb()
        vehicle.sendto(vmav.local_position_ned_encode(3000, 0.5, 0.6, -1.5, 0, 0, 0).pack(vmav), to)
        vehicle.sendto(vmav.attitude_quaternion_encode(3000, 1.0, 0, 0, 0, 0.1, 0, 0, [0] * 4).pack(vmav), to)
        await asyncio.sleep(0.05)
        assert link.status.heartbeats == base[4] + 1
        assert len(states) == 2 and states[-1].stamp_ms == 3000
        assert states[-1].p == pytest.approx((0.5, 0.6, -1.5)) and states[-1].w[0] == pytest.approx(0.1)
        record("fuzz_client_hostile", len(from_hostile))  # docs/reliability.md, section 2
        record("fuzz_client_noise", len(noise))
        record("fuzz_client_s", t_fuzz, unit="s")
        record("fuzz_client_rx_foreign", n_foreign)
        record("fuzz_client_rx_bad", n_bad)
        record("fuzz_client_rx_skipped", n_skipped)
    finally:
        task.cancel()
        await link.close()
        vehicle.close()
        hostile.close()


def px4_mode() -> str:
    from offboard.flight.transport.base import px4_mode_name

    return px4_mode_name(4 << 16)


def _is_valid_vehicle_frame(d: bytes) -> bool:
    """True if pymavlink finds a message of system 1 component 1 (other than the NaN states we
    send on purpose) in a datagram: such a "noise" datagram would be genuine vehicle data."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    try:
        msgs = mav.parse_buffer(d) or []
    except Exception:
        return False
    for m in msgs:
        if m.get_type() == "BAD_DATA" or m.get_srcSystem() != 1 or m.get_srcComponent() != 1:
            continue
        if m.get_type() == "ATTITUDE_QUATERNION" and not math.isfinite(m.q1):
            continue
        return True
    return False


# ============================================================================ the mock FCU, flying
#: every message the mock FCU handles (mock_fcu.server.MockFCU._handlers) and its share of
#: the frames: PARAM_REQUEST_LIST answers with the whole list (~100 messages), so it is rare
HANDLED = {"HEARTBEAT": 4, "COMMAND_LONG": 14, "COMMAND_INT": 8, "SET_MODE": 4, "SET_ATTITUDE_TARGET": 14,
           "SET_ACTUATOR_CONTROL_TARGET": 6, "SET_POSITION_TARGET_LOCAL_NED": 12,
           "SET_POSITION_TARGET_GLOBAL_INT": 8, "PARAM_REQUEST_LIST": 0.1, "PARAM_REQUEST_READ": 3,
           "PARAM_SET": 8, "MISSION_REQUEST_LIST": 2, "MISSION_CLEAR_ALL": 2, "MISSION_COUNT": 2,
           "MISSION_REQUEST_INT": 2, "MISSION_REQUEST": 2, "TIMESYNC": 3, "PING": 3}
F32_MAX = 3.4028234663852886e38
EXTREME_FLOATS = (math.nan, -math.nan, math.inf, -math.inf, 1e38, -1e38, F32_MAX, -F32_MAX, 0.0, -0.0,
                  1e-45, -1e-45, 1.0, -1.0, 1e9, -1e9, 21196.0)
#: the commands the mock acts on (server._dispatch, vehicle_fsm.Commander.command)
COMMANDS = (400, 176, 22, 21, 192, 20, 300, 185, 179, 512, 511, 510, 520, 519, 410, 528, 525, 420, 246)
INT_RANGE = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
             "uint32_t": (0, 2 ** 32 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1),
             "uint64_t": (0, 2 ** 64 - 1), "int64_t": (-2 ** 63, 2 ** 63 - 1)}


def _int(rng, ctype):
    lo, hi = INT_RANGE[ctype]
    return rng.choice((lo, hi, 0, 1, hi - 1, lo + 1, -1 if lo < 0 else 2, rng.randint(lo, hi)))


def extreme_message(rng: random.Random, mav, name: str, param_names: list[str]):
    """One well-formed message ``name`` whose fields are extreme: NaN, +-inf, +-1e38, the
    float32 limits, 0, tiny, huge, the min / max of each integer type; addressed to the mock
    (system 1 or broadcast, component 1 or 0) most of the time, real command numbers and
    parameter names half of the time."""
    cls = getattr(mavlink2, f"MAVLink_{name.lower()}_message")
    args = []
    for i, (fname, ctype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
        n = cls.array_lengths[cls.orders[i]]
        if fname == "param_id":
            args.append(rng.choice(param_names).encode() if rng.random() < 0.7
                        else rng.choice((b"", b"\xff" * 16, b"_HASH_CHECK", rng.randbytes(16))))
        elif fname == "target_system":
            args.append(rng.choice((1, 1, 1, 0, 0, 255, 2)))
        elif fname == "target_component":
            args.append(rng.choice((1, 1, 0, 0, 255, 190)))
        elif fname == "command":
            args.append(rng.choice(COMMANDS) if rng.random() < 0.8 else _int(rng, ctype))
        elif fname == "coordinate_frame":
            args.append(rng.choice((1, 8, 5, 6, 0, 255)))
        elif ctype == "float":
            vals = [rng.choice(EXTREME_FLOATS) if rng.random() < 0.7 else rng.uniform(-10, 10)
                    for _ in range(max(n, 1))]
            args.append(vals if n else vals[0])
        elif ctype == "char":
            args.append(rng.randbytes(max(n, 1)))
        else:
            vals = [_int(rng, ctype) for _ in range(max(n, 1))]
            args.append(vals if n else vals[0])
    return cls(*args)


@pytest.mark.slow
def test_mock_flying_offboard_survives_100k_well_formed_extreme_frames():
    """100,000 well-formed frames (right CRC, addressed to the mock) of every message the mock
    handles, with extreme and non-finite field values, half from the flying client's own
    socket and identity (245/191) and half from another address (the client's identity and
    others), in bursts while the vehicle hovers in OFFBOARD. Afterwards the mock and the client
    run, heartbeats and states keep coming, every state is finite, and the drops are counted."""
    from test_mock_hostile import Endpoint, _mock_flight

    from mock_fcu.params import default_param_defs
    from offboard.vehicles.airframe import load_airframe

    rng = random.Random(20261220)
    names = [d.name for d in default_param_defs(load_airframe(None))]
    kinds = list(HANDLED)
    weights = [HANDLED[k] for k in kinds]
    mock, fl, api = _mock_flight()
    others = [Endpoint(245, 191), Endpoint(255, 190), Endpoint(1, 1), Endpoint(0, 0)]
    pv_seen = []
    sent = {k: 0 for k in kinds}
    try:
        fl.take_off(api)
        fl.pump(0.3)
        grams = []
        for _ in range(N_FRAMES):
            kind = rng.choices(kinds, weights)[0]
            src = fl if rng.random() < 0.5 else rng.choice(others)
            grams.append((src, src.pack(extreme_message(rng, src.mav, kind, names))))
            sent[kind] += 1
        t0 = time.perf_counter()
        states0 = fl.states
        handle = fl.handle
        for k in range(0, len(grams), 200):
            for src, d in grams[k:k + 200]:
                src.sock.sendto(d, api)
            # flow control: the answer to our PING (a sequence number no hostile frame has) comes
            # after every frame before it was handled, so the socket buffers never overflow (the
            # count below is exact); the client flies on meanwhile
            tag = 0x5A5A0000 + k
            fl.send(fl.mav.ping_encode(tag, tag, 0, 0), api)
            end = time.monotonic() + 5.0
            got = False
            while not got and time.monotonic() < end:
                select.select([fl.sock], [], [], 0.05)
                msgs = fl.read()
                handle(msgs)
                got = any(m.get_type() == "PING" and m.seq == tag and m.time_usec == tag for m in msgs)
            pv_seen.append(got)
            for o in others:
                o.read()  # the others get nothing (the link is latched); drain anyway
            assert mock.proc.poll() is None, f"the mock died after {k + 200} frames"
        t_fuzz = time.perf_counter() - t0
        states_fuzz = fl.states - states0
        # afterwards: alive, streaming, finite
        hb0, n0, bad0 = fl.heartbeats, fl.states, fl.nonfinite
        fl.pump(3.0)
        hb, n, bad = fl.heartbeats - hb0, fl.states - n0, fl.nonfinite - bad0
        alive = mock.proc.poll() is None
        code = mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        fl.close()
        for o in others:
            o.close()
    drops = st["rx_drops"]
    print(f"\n{N_FRAMES} extreme well-formed frames in {t_fuzz:.1f} s ({sent}); {states_fuzz} states "
          f"flown meanwhile; after: {hb} heartbeats, {n} states in 3 s ({bad} not finite); "
          f"mock received {st['messages_received']}, drops {drops}, tx_errors {st['tx_errors']}, "
          f"nonfinite_guards {st['nonfinite_guards']}, other senders {st['other_senders']}; "
          f"PING answers {sum(pv_seen)}/{len(pv_seen)}; vehicle at {fl.p}")
    assert alive and code == 0
    assert hb >= 2 and n >= 50 and bad == 0 and fl.nonfinite == 0
    assert all(math.isfinite(x) for x in (*fl.p, *fl.v, *fl.q, *fl.w))
    assert sum(pv_seen) >= 0.9 * len(pv_seen)
    assert drops["handler_error"] == 0
    assert drops["non_finite"] > 1000 and drops["wrong_target"] > 1000
    # nothing lost in the sockets, nothing refused as noise: every hostile frame and ping, and
    # the client's own setpoints and commands
    assert st["messages_received"] >= N_FRAMES + len(pv_seen)
    # docs/reliability.md, section 2
    record("fuzz_extreme_frames", len(grams))
    record("fuzz_extreme_kinds", len(kinds))
    record("fuzz_extreme_s", t_fuzz, unit="s")
    record("fuzz_extreme_pings", len(pv_seen))
    record("fuzz_extreme_pings_answered", sum(pv_seen))
    record("fuzz_extreme_received", st["messages_received"])
    record("fuzz_extreme_wrong_target", drops["wrong_target"])
    record("fuzz_extreme_non_finite", drops["non_finite"])
    record("fuzz_extreme_invalid", drops["invalid"])
    record("fuzz_extreme_not_flying_client", drops["not_flying_client"])
    record("fuzz_extreme_other_senders", st["other_senders"])
    record("fuzz_extreme_handler_error", drops["handler_error"])
    record("fuzz_extreme_tx_errors", st["tx_errors"])
    record("fuzz_extreme_nonfinite_guards", st["nonfinite_guards"])
    record("fuzz_extreme_after_heartbeats", hb)
    record("fuzz_extreme_after_states", n)
