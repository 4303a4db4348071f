"""MAVLink 2 signing: key files, the verifier (signature, replay), and the mock FCU's PX4 policy.

pymavlink's own signing code (``MAVLinkMessage.pack`` with a key, ``MAVLink.check_signature``)
and MAVProxy's passphrase hashing are the independent references.
"""

from __future__ import annotations

import hashlib
import select
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.signing import UNSIGNED_ALLOWED, SigningPolicy
from offboard.link.signing import (
    NEW_STREAM_WINDOW,
    KeyFileError,
    SignatureVerifier,
    Verdict,
    frame_signature_fields,
    key_from_passphrase,
    load_key,
    sign_frame,
    signing_timestamp,
)

from _figures import record

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(100, 132))
T0 = 300_000_000_000  # a signing timestamp (10 us units since 2015): late 2024


def signed_mav(key: bytes, sysid: int = 255, compid: int = 190, link_id: int = 0, ts: int = T0):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = ts
    return mav


def arm_frame(mav, arm: float = 1.0) -> bytes:
    buf = mav.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, 0, 0, 0, 0, 0, 0).pack(mav)
    mav.seq = (mav.seq + 1) & 0xFF
    return buf


# ============================================================================ key files
def test_key_file_hex_and_passphrase_match_mavproxy(tmp_path):
    hexfile = tmp_path / "k.hex"
    hexfile.write_text(KEY.hex().upper() + "\n")
    assert load_key(hexfile) == KEY
    from MAVProxy.modules.mavproxy_signing import SigningModule

    for phrase in ("correct horse battery staple", "x"):
        f = tmp_path / "k.txt"
        f.write_text(f"  {phrase}\n")
        expect = SigningModule.passphrase_to_key(None, phrase)  # MAVProxy's own hashing
        assert load_key(f) == expect == hashlib.sha256(phrase.encode()).digest()
        assert len(expect) == 32
    # 64 characters that are not hex are a passphrase, not an error
    f.write_text("z" * 64)
    assert load_key(f) == key_from_passphrase("z" * 64)
    f.write_text(" \n")
    with pytest.raises(KeyFileError, match="empty"):
        load_key(f)
    with pytest.raises(KeyFileError, match="missing"):
        load_key(tmp_path / "missing")


def test_signing_timestamp_epoch_and_units():
    assert signing_timestamp(1420070400.0) == 0
    assert signing_timestamp(1420070400.0 + 1.5) == 150_000  # 10 us units
    assert abs(signing_timestamp() - (time.time() - 1420070400) * 1e5) < 1e5


# ============================================================================ verifier
def test_sign_frame_is_bit_exact_with_pymavlink():
    mav = signed_mav(KEY, link_id=3)
    ref = arm_frame(mav)
    plain = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    unsigned = arm_frame(plain)
    assert not unsigned[2] & 1 and ref[2] & 1
    assert sign_frame(KEY, unsigned, 3, T0) == ref
    assert frame_signature_fields(ref) == (255, 190, 3, T0)


def test_verifier_signature_replay_and_new_stream_window():
    mav = signed_mav(KEY)
    f1, f2 = arm_frame(mav), arm_frame(mav)
    v = SignatureVerifier(KEY, timestamp=T0)
    assert v.check(f1) == Verdict.OK and v.streams[(255, 190, 0)] == T0
    assert v.check(f1) == Verdict.REPLAY  # same timestamp again
    assert v.check(f2) == Verdict.OK and v.timestamp == T0 + 1
    assert v.check(f1) == Verdict.REPLAY  # older than the stream's last
    # every single-bit flip of the signed part or of the signature is refused
    for i in range(len(f2)):
        for bit in (0, 7):
            bad = bytearray(f2)
            bad[i] ^= 1 << bit
            r = SignatureVerifier(KEY, timestamp=T0).check(bytes(bad))
            assert r in (Verdict.BAD_SIGNATURE, Verdict.UNSIGNED), (i, bit)
    assert SignatureVerifier(OTHER_KEY, timestamp=T0).check(f2) == Verdict.BAD_SIGNATURE
    plain = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    assert v.check(arm_frame(plain)) == Verdict.UNSIGNED
    # a new stream may be at most one minute (6e6 x 10 us) behind our timestamp
    ours = T0 + NEW_STREAM_WINDOW
    assert SignatureVerifier(KEY, timestamp=ours).check(f1) == Verdict.OK
    assert SignatureVerifier(KEY, timestamp=ours + 1).check(f1) == Verdict.STALE_STREAM
    # streams are per (sysid, compid, link_id): the same timestamp on another link id is new
    assert v.check(arm_frame(signed_mav(KEY, link_id=1, ts=T0))) == Verdict.OK


def test_forged_future_timestamp_does_not_block_the_genuine_stream():
    """A frame with a far-future timestamp and a wrong signature (no key needed to make it)."""
    mav = signed_mav(KEY)
    genuine = [arm_frame(mav) for _ in range(3)]
    forged = sign_frame(OTHER_KEY, arm_frame(mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)),
                        0, T0 + 10**9)
    ours = SignatureVerifier(KEY, timestamp=T0)
    assert ours.check(genuine[0]) == Verdict.OK
    assert ours.check(forged) == Verdict.BAD_SIGNATURE
    assert [ours.check(f) for f in genuine[1:]] == [Verdict.OK, Verdict.OK]
    # pymavlink 2.4.x records the timestamp before checking the signature: it is blocked
    pm = mavlink2.MAVLink(None)
    pm.signing.secret_key = KEY
    pm.signing.timestamp = T0
    assert pm.check_signature(bytearray(genuine[0]), 255, 190)
    assert not pm.check_signature(bytearray(forged), 255, 190)
    assert not pm.check_signature(bytearray(genuine[1]), 255, 190)  # the hole this module avoids


def test_policy_allow_list_is_px4s():
    pol = SigningPolicy(KEY, timestamp=T0)
    plain = mavlink2.MAVLink(None, srcSystem=3, srcComponent=68)
    radio = plain.radio_status_encode(200, 190, 50, 10, 5, 0, 0).pack(plain)
    hb = plain.heartbeat_encode(6, 8, 0, 0, 4).pack(plain)
    assert UNSIGNED_ALLOWED == {mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, mavlink2.MAVLINK_MSG_ID_ADSB_VEHICLE,
                                mavlink2.MAVLINK_MSG_ID_COLLISION}
    assert pol.accept(mavlink2.MAVLINK_MSG_ID_RADIO_STATUS, radio)
    assert not pol.accept(mavlink2.MAVLINK_MSG_ID_HEARTBEAT, hb)  # PX4: HEARTBEAT must be signed too
    mav = signed_mav(KEY)
    f = arm_frame(mav)
    assert pol.accept(mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, f)
    assert not pol.accept(mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, f)
    assert pol.counts == {"accepted": 1, "allowed_unsigned": 1, "unsigned": 1, "bad_signature": 0,
                          "replay": 1, "stale_stream": 0}
    assert pol.refused == 2


# ============================================================================ the mock FCU
class Udp:
    """A test endpoint: a socket, an encoder (signed with ``key`` if given) and a verifying decoder."""

    def __init__(self, key: bytes | None, rx_key: bytes = KEY, sysid: int = 255, compid: int = 190,
                 port: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.mav = signed_mav(key, sysid, compid, ts=signing_timestamp()) if key is not None else \
            mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)
        self.rx.robust_parsing = True
        self.rx.signing.secret_key = rx_key  # pymavlink verifies what the mock sends
        self.rx.signing.timestamp = signing_timestamp() - 100_000
        self.msgs: list = []
        self.raw: list[bytes] = []

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def send(self, msg, to) -> bytes:
        buf = self.pack(msg)
        self.sock.sendto(buf, to)
        return buf

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if not select.select([self.sock], [], [], left)[0]:
                continue
            while True:
                try:
                    data, _ = self.sock.recvfrom(65535)
                except BlockingIOError:
                    break
                self.raw.append(data)
                for m in self.rx.parse_buffer(data) or []:
                    if m.get_type() != "BAD_DATA":
                        self.msgs.append((time.monotonic(), m))

    def of(self, name: str, since: float = -1.0):
        return [m for t, m in self.msgs if m.get_type() == name and t >= since]

    def close(self):
        self.sock.close()


def arm_msg(mav, arm: float):
    return mav.command_long_encode(1, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, 0, 0, 0, 0, 0, 0)


def rate_sp(mav, thrust: float, yaw_rate: float):
    return mav.set_attitude_target_encode(0, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, yaw_rate, thrust)


@pytest.mark.slow
def test_mock_with_a_key_refuses_unsigned_wrong_and_replayed_and_obeys_signed(tmp_path):
    from mock_fcu.testing import running_mock

    keyfile = tmp_path / "key"
    keyfile.write_text(KEY.hex())
    a = Udp(KEY)                      # the flying client: signs
    g = Udp(None)                     # watches the GCS link (nobody talks to it)
    b = Udp(None, sysid=254, compid=1)  # a second sender, unsigned
    w = Udp(OTHER_KEY, sysid=253)     # signs with the wrong key
    try:
        with running_mock("--signing-key", str(keyfile), "--param", "COM_DISARM_PRFLT=0",
                          api_port=a.port, gcs_port=g.port) as mock:
            api = ("127.0.0.1", mock.api_local_port)
            g.pump(1.5)
            hb = g.of("HEARTBEAT")
            assert hb and all(m.get_signed() for m in hb)
            # every datagram the mock sent is signed, and pymavlink verifies each with the key
            assert g.rx.signing.goodsig_count == len(g.msgs) > 0 and g.rx.signing.badsig_count == 0
            assert all(d[2] & 1 for d in g.raw)

            def mark():  # read what the GCS link queued so far, then the time
                g.pump(0.01)
                return time.monotonic()

            def armed(since):
                # the 1 Hz heartbeats since `since`; on a loaded machine the real-time mock can be
                # late with the next one, so wait for one (up to 5 s) rather than fail
                t_end = time.monotonic() + 5.0
                while not (h := [m for t, m in g.msgs if m.get_type() == "HEARTBEAT" and t >= since]) \
                        and time.monotonic() < t_end:
                    g.pump(0.1)
                assert h, "no heartbeat on the GCS link"
                return {bool(m.base_mode & 128) for m in h}

            # unsigned and wrongly signed arm commands: no answer, still disarmed
            t = mark()
            for _ in range(3):
                b.send(arm_msg(b.mav, 1.0), api)
                w.send(arm_msg(w.mav, 1.0), api)
            b.pump(1.2)
            w.pump(0.1)
            g.pump(0.1)
            assert b.of("COMMAND_ACK") == [] and w.msgs == [] and b.msgs == []
            assert armed(t) == {False}
            # the signed one works
            a.pump(0.2)
            f_arm = a.send(arm_msg(a.mav, 1.0), api)
            a.pump(0.5)
            acks = a.of("COMMAND_ACK")
            assert [(m.command, m.result) for m in acks] == [(400, 0)] and acks[0].get_signed()
            t = mark()
            g.pump(1.1)
            assert armed(t) == {True}
            a.send(arm_msg(a.mav, 0.0), api)  # signed disarm
            a.pump(0.5)
            t = mark()
            g.pump(1.1)
            assert armed(t) == {False}
            # the recorded signed arm, replayed from another address: refused
            for _ in range(3):
                b.sock.sendto(f_arm, api)
            a.pump(0.3)
            t = mark()
            g.pump(1.1)
            assert armed(t) == {False} and len(a.of("COMMAND_ACK")) == 2

            # OFFBOARD with the client's signed body-rate setpoints; the second sender's
            # unsigned setpoints (twice the rate) change nothing
            a.send(arm_msg(a.mav, 1.0), api)
            t_sp = time.monotonic()
            sent_b = 0
            mode_sent = False
            while time.monotonic() - t_sp < 3.5:  # 2.5 s would do on an idle machine
                a.send(rate_sp(a.mav, 0.25, 0.0), api)
                b.send(rate_sp(b.mav, 0.9, 1.0), api)
                b.send(rate_sp(b.mav, 0.9, 1.0), api)
                sent_b += 2
                if not mode_sent and time.monotonic() - t_sp > 0.5:
                    a.send(a.mav.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
                           api)
                    mode_sent = True
                a.pump(0.015)
                g.pump(0.005)
            at = [m for t, m in a.msgs if m.get_type() == "ATTITUDE_TARGET" and t > t_sp + 1.5]
            assert len(at) >= 10
            assert all(m.thrust == pytest.approx(0.25, abs=1e-6) and m.body_yaw_rate == 0.0 for m in at)
            hb_mode = [m.custom_mode for t, m in g.msgs if m.get_type() == "HEARTBEAT" and t > t_sp + 1.5]
            assert hb_mode and set(hb_mode) == {6 << 16}  # OFFBOARD
            # the second sender, now signing with the key, is obeyed
            b.mav = signed_mav(KEY, 254, 1, ts=signing_timestamp())
            t_b = time.monotonic()
            while time.monotonic() - t_b < 1.0:
                b.send(rate_sp(b.mav, 0.3, 0.5), api)
                b.pump(0.02)
            at_b = [m for t, m in b.msgs if m.get_type() == "ATTITUDE_TARGET" and t > t_b + 0.3]
            assert len(at_b) >= 3
            assert all(m.thrust == pytest.approx(0.3, abs=1e-6) and m.body_yaw_rate == pytest.approx(0.5)
                       for m in at_b)
        stats = mock.stats()
    finally:
        for e in (a, g, b, w):
            e.close()
    sig = stats["signing"]
    print(f"mock signing counters: {sig}; second sender sent {sent_b} unsigned setpoints")
    assert sig["unsigned"] >= 3 + sent_b
    assert sig["bad_signature"] >= 3 and sig["replay"] >= 3
    assert stats["rx_drops"]["signing"] == sig["unsigned"] + sig["bad_signature"] + sig["replay"] + \
        sig["stale_stream"]
    record("signing_replay", sig["replay"])
    record("signing_unsigned_setpoints", sent_b)



def test_without_signing_only_the_flying_client_flies_offboard():
    """No key: in OFFBOARD the setpoints of a second sender (another system id) are dropped and
    counted; only the client whose command switched to OFFBOARD flies the vehicle."""
    from mock_fcu.testing import running_mock

    a = Udp(None)                       # the flying client (sysid 255)
    g = Udp(None)                       # watches the GCS link
    b = Udp(None, sysid=254, compid=1)  # a second sender
    for e in (a, g, b):
        e.rx.signing.secret_key = None  # the mock sends unsigned frames here
    try:
        with running_mock("--param", "COM_DISARM_PRFLT=0", api_port=a.port, gcs_port=g.port) as mock:
            api = ("127.0.0.1", mock.api_local_port)
            g.pump(1.2)
            a.send(arm_msg(a.mav, 1.0), api)
            t_sp = time.monotonic()
            mode_sent = False
            sent_b = 0
            while time.monotonic() - t_sp < 3.5:  # 2.5 s would do on an idle machine
                a.send(rate_sp(a.mav, 0.25, 0.0), api)
                if mode_sent:  # the second sender starts once the client is in OFFBOARD
                    b.send(rate_sp(b.mav, 0.9, 1.0), api)
                    sent_b += 1
                if not mode_sent and time.monotonic() - t_sp > 0.5:
                    a.send(a.mav.command_long_encode(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
                           api)
                    mode_sent = True
                a.pump(0.015)
                g.pump(0.005)
            at = [m for t, m in a.msgs if m.get_type() == "ATTITUDE_TARGET" and t > t_sp + 1.5]
            assert len(at) >= 10
            assert all(m.thrust == pytest.approx(0.25, abs=1e-6) and m.body_yaw_rate == 0.0 for m in at)
            hb_mode = [m.custom_mode for t, m in g.msgs if m.get_type() == "HEARTBEAT" and t > t_sp + 1.5]
            assert hb_mode and set(hb_mode) == {6 << 16}  # OFFBOARD throughout
        stats = mock.stats()
    finally:
        for e in (a, g, b):
            e.close()
    dropped = stats["rx_drops"]["not_flying_client"]
    print(f"second sender: {sent_b} setpoints sent in OFFBOARD, {dropped} dropped")
    assert sent_b > 50 and dropped >= 0.8 * sent_b
    record("unsigned_others_sent", sent_b)
    record("unsigned_others_dropped", dropped)


# ============================================================================ the client
async def test_client_drops_unsigned_forged_and_replayed_telemetry():
    import asyncio

    from offboard.flight.transport.pymavlink_link import PymavlinkLink
    from offboard.link.linkurl import free_udp_port

    port = free_udp_port()
    to = ("127.0.0.1", port)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    good = signed_mav(KEY, 1, 1, ts=signing_timestamp())
    plain = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    link = PymavlinkLink(f"udpin://127.0.0.1:{port}")
    link.setup_signing(KEY)
    states = []
    link.on_state(states.append)

    def pack(mav, msg):
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        return buf

    def state(mav, ms):
        return [pack(mav, mav.local_position_ned_encode(ms, 0.1, 0.2, -1.0, 0, 0, 0)),
                pack(mav, mav.attitude_quaternion_encode(ms, 1.0, 0, 0, 0, 0, 0, 0, [0] * 4))]

    async def beat():
        while True:
            vehicle.sendto(pack(good, good.heartbeat_encode(2, 12, 1, 4 << 16, 3)), to)
            await asyncio.sleep(0.05)

    task = asyncio.ensure_future(beat())
    try:
        await link.connect(5.0)
        task.cancel()
        bad0 = link.stats.rx_bad
        for f in state(plain, 1000):  # unsigned, from the vehicle's own address
            vehicle.sendto(f, to)
        await asyncio.sleep(0.05)
        assert states == [] and link.stats.rx_bad == bad0 + 2
        # a forged far-future frame (wrong key) must not block the genuine stream
        forged = sign_frame(OTHER_KEY, state(plain, 1500)[1], 0, good.signing.timestamp + 10**9)
        vehicle.sendto(forged, to)
        genuine = state(good, 2000)
        for f in genuine:
            vehicle.sendto(f, to)
        await asyncio.sleep(0.05)
        assert [s.stamp_ms for s in states] == [2000] and link.stats.rx_bad == bad0 + 3
        for f in genuine:  # replayed
            vehicle.sendto(f, to)
        await asyncio.sleep(0.05)
        assert len(states) == 1 and link.stats.rx_bad == bad0 + 5
        for f in state(good, 3000):
            vehicle.sendto(f, to)
        await asyncio.sleep(0.05)
        assert [s.stamp_ms for s in states] == [2000, 3000]
    finally:
        task.cancel()
        await link.close()
        vehicle.close()
