"""``offboard fly`` end to end, and the two transports it flies with.

Part 1 (fast): each transport against a scripted MAVLink peer on loopback UDP (a few lines of
pymavlink playing the vehicle): newest sample only, the state's stamp in every setpoint, the
1 Hz heartbeat, COMMAND_LONG retries, signing, units.

Part 2 (``slow``): the real CLI (``offboard fly ... --mock``) against the real mock
FCU (``python -m mock_fcu``) over UDP, with EACH transport where it matters; ``--lockstep``
keeps each flight to a few wall seconds.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.testing import start_mock
from offboard.flight.transport import LinkTimeout, Mode, make_transport
from offboard.flight.transport.base import CommandRejected, px4_custom_mode, px4_mode_name
from offboard.link.linkurl import free_udp_port

from _figures import record
from _shared import shipped_flight

REPO = Path(__file__).resolve().parents[1]
TRANSPORTS = ["pymavlink", "mavsdk"]
#: the ``offboard`` console script, wherever the project is installed (``python -m offboard.cli``
#: would load the CLI module twice, as ``__main__`` and as ``offboard.cli``)
OFFBOARD = [sys.executable, "-m", "offboard"]


# ==================================================================================== part 1
class Peer:
    """A scripted vehicle: system 1 component 1 on a loopback UDP socket, in the test's loop."""

    def __init__(self, client_port: int, *, ack_after: int = 1, ack_result: int = 0, key: bytes | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.client = ("127.0.0.1", client_port)
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        if key is not None:
            self.rx.signing.secret_key = key
            self.rx.signing.allow_unsigned_callback = None
        self.received: list = []  # (perf_counter, message)
        self.ack_after = ack_after
        self.ack_result = ack_result
        self.commands: dict[int, int] = {}
        self.custom_mode = px4_custom_mode(4, 3)
        self.armed = False
        self.loop = asyncio.get_running_loop()
        self.loop.add_reader(self.sock.fileno(), self._readable)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.client)

    def send_many(self, msgs) -> None:
        for m in msgs:
            self.send(m)

    def heartbeat(self):
        base = 1 | (128 if self.armed else 0)
        return self.mav.heartbeat_encode(2, 12, base, self.custom_mode, 4 if self.armed else 3)

    def odometry(self, t_us: int, p=(0.0, 0.0, -1.0), v_body=(0.0, 0.0, 0.0), q=(1.0, 0.0, 0.0, 0.0),
                 w=(0.0, 0.0, 0.0)):
        nan = [math.nan] * 21
        return self.mav.odometry_encode(t_us, 1, 12, *p, list(q), *v_body, *w, nan, nan, 0, 0, 100)

    def _readable(self) -> None:
        while True:
            try:
                data, _ = self.sock.recvfrom(4096)
            except BlockingIOError:
                return
            for m in self.rx.parse_buffer(data) or []:
                self.received.append((time.perf_counter(), m))
                if m.get_type() == "COMMAND_LONG":
                    n = self.commands.get(m.command, 0) + 1
                    self.commands[m.command] = n
                    if n >= self.ack_after:
                        self.send(self.mav.command_ack_encode(m.command, self.ack_result, 0, 0,
                                                              m.get_srcSystem(), m.get_srcComponent()))
                        if self.ack_result == 0 and m.command == 176:
                            self.custom_mode = px4_custom_mode(int(m.param2), int(m.param3))

    def of_type(self, name: str) -> list:
        return [m for _, m in self.received if m.get_type() == name]

    def close(self) -> None:
        self.loop.remove_reader(self.sock.fileno())
        self.sock.close()


async def connected(transport_name: str, **peer_kw):
    port = free_udp_port()
    link = make_transport(transport_name, f"udpin://127.0.0.1:{port}")
    peer = Peer(port, **peer_kw)

    async def beat():
        while True:
            peer.send(peer.heartbeat())
            await asyncio.sleep(0.05)

    task = asyncio.ensure_future(beat())
    await link.connect(5.0)
    return link, peer, task


async def until(pred, timeout: float = 5.0) -> None:
    """Let the loop run until ``pred()`` holds (MAVSDK delivers on its own thread, which a loaded
    machine can make late), at most ``timeout`` s; the caller's assertion then says what is wrong."""
    t_end = time.monotonic() + timeout
    while not pred() and time.monotonic() < t_end:
        await asyncio.sleep(0.01)


async def shutdown(link, peer, task) -> None:
    task.cancel()
    await link.close()
    peer.close()


def test_px4_mode_names():
    assert px4_mode_name(Mode.OFFBOARD.custom_mode) == "OFFBOARD"
    assert Mode.OFFBOARD.custom_mode == 0x00060000
    assert Mode.HOLD.custom_mode == 0x03040000 and px4_mode_name(0x03040000) == "HOLD"
    assert Mode.LAND.custom_mode == 0x06040000 and px4_mode_name(0x06040000) == "LAND"
    assert px4_mode_name(px4_custom_mode(3)) == "POSCTL"


async def test_pymavlink_newest_sample_only_and_stamp_echo():
    link, peer, task = await connected("pymavlink")
    got = []

    def on_state(s):
        got.append(s)
        link.send_rate_setpoint((0.1, -0.2, 0.3), 0.45, s.stamp_ms)

    link.on_state(on_state)
    # a burst of 50 states: the link must not queue them
    peer.send_many(peer.odometry(1_000_000 + 4000 * k, p=(0.0, 0.0, -1.0 - 0.001 * k)) for k in range(50))
    await asyncio.sleep(0.3)
    assert 1 <= len(got) < 50
    assert got[-1].stamp_ms == (1_000_000 + 4000 * 49) // 1000
    assert got[-1].p[2] == pytest.approx(-1.049, abs=1e-6)
    assert link.stats.states == 50 and link.stats.overwritten == 50 - len(got)
    # an older or repeated sample is not a fresh state
    peer.send(peer.odometry(1_000_000))
    await asyncio.sleep(0.1)
    assert len(got) == len(set(s.stamp_ms for s in got))
    sats = peer.of_type("SET_ATTITUDE_TARGET")
    assert [m.time_boot_ms for m in sats] == [s.stamp_ms for s in got]
    m = sats[-1]
    assert m.type_mask == 128 and (m.body_roll_rate, m.body_pitch_rate,
                                   m.body_yaw_rate) == pytest.approx((0.1, -0.2, 0.3))
    assert m.thrust == pytest.approx(0.45) and m.target_system == 1
    await shutdown(link, peer, task)


@pytest.mark.parametrize("name", TRANSPORTS)
async def test_sample_takes_the_position_of_its_own_tick(name):
    """ATTITUDE_QUATERNION then LOCAL_POSITION_NED of one tick, in separate datagrams: one sample
    with both; a slower position stream is used as it is once an attitude was overtaken; back
    at one position per attitude, samples pair with their own tick again."""
    link, peer, task = await connected(name)
    got = []
    link.on_state(got.append)

    def aq(ms, yaw_rate):
        return peer.mav.attitude_quaternion_encode(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate, [0.0] * 4)

    def lpos(ms, z):
        return peer.mav.local_position_ned_encode(ms, 0.0, 0.0, z, 0.0, 0.0, 0.1 * z)

    peer.send(lpos(996, -1.0))
    await asyncio.sleep(0.05)
    for k in range(1, 6):  # each tick: attitude, a pause, then its position
        ms = 996 + 4 * k
        peer.send(aq(ms, 0.01 * k))
        await asyncio.sleep(0.03)
        peer.send(lpos(ms, -1.0 - k))
        await asyncio.sleep(0.03)
    await until(lambda: len(got) >= 5)
    assert [s.stamp_ms for s in got] == [1000, 1004, 1008, 1012, 1016]
    assert [s.p[2] for s in got] == pytest.approx([-2.0, -3.0, -4.0, -5.0, -6.0])
    assert [s.w[2] for s in got] == pytest.approx([0.01 * k for k in range(1, 6)])
    # position at a third of the rate: the first attitude waits, is overtaken, then none waits
    got.clear()
    for k in range(6, 15):
        ms = 996 + 4 * k
        peer.send(aq(ms, 0.0))
        await asyncio.sleep(0.02)
        if k % 3 == 0:
            peer.send(lpos(ms, -7.0))
            await asyncio.sleep(0.02)
    await until(lambda: got and got[-1].stamp_ms == 996 + 4 * 14)
    assert [s.stamp_ms for s in got][-6:] == [996 + 4 * k for k in range(9, 15)]
    # back to one position per attitude: after two ticks in step, each sample has its own
    # tick's position again (the decision looks at the last two ticks only; a flag that stopped
    # all waiting once an attitude had been overtaken, e.g. while the streams were being set
    # up, made the whole flight use positions one tick old)
    got.clear()
    for k in range(15, 22):
        ms = 996 + 4 * k
        peer.send(aq(ms, 0.0))
        await asyncio.sleep(0.02)
        peer.send(lpos(ms, -float(k)))
        await asyncio.sleep(0.02)
    await until(lambda: got and got[-1].stamp_ms == 996 + 4 * 21)
    own = {s.stamp_ms: s.p[2] for s in got}
    assert [own[996 + 4 * k] for k in range(17, 22)] == pytest.approx([-float(k) for k in range(17, 22)])
    await shutdown(link, peer, task)


def test_fast_codec_is_bit_exact_with_pymavlink():
    """The hot-path encoder / decoder produce and accept exactly pymavlink's MAVLink 2 frames."""
    from pymavlink.dialects.v20 import common as m2

    from offboard.flight.transport.pymavlink_link import FastCodec

    a = m2.MAVLink(None, srcSystem=245, srcComponent=191)
    b = m2.MAVLink(None, srcSystem=245, srcComponent=191)
    codec = FastCodec(b)
    rng = np.random.default_rng(3)
    for k in range(200):
        w = rng.normal(size=3).tolist() if k % 7 else [0.0, 0.0, 0.0]
        th = float(rng.uniform()) if k % 5 else 0.0
        ref = a.set_attitude_target_encode(1000 + k, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], *w, th).pack(a)
        a.seq = (a.seq + 1) % 256  # what MAVLink.send does after pack
        assert codec.encode(m2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, 1000 + k, 1.0, 0.0, 0.0, 0.0, *w, th, 1,
                            1, 128) == ref
        c = rng.uniform(-1, 1, 8).tolist()
        ref = a.set_actuator_control_target_encode(5000 + k, 0, 1, 1, c).pack(a)
        a.seq = (a.seq + 1) % 256
        assert codec.encode(m2.MAVLINK_MSG_ID_SET_ACTUATOR_CONTROL_TARGET, 5000 + k, *c, 0, 1, 1) == ref
    v = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(200):
        q = rng.normal(size=4)
        q = (q / np.linalg.norm(q)).tolist()
        w = rng.normal(size=3).tolist() if k % 3 else [0.0, 0.0, 0.0]
        frame = v.attitude_quaternion_encode(k, *q, *w, [0.0] * 4).pack(v)
        ref = m2.MAVLink(None).parse_buffer(frame)[0]
        vals = codec.decode(frame)
        assert vals[:8] == (ref.time_boot_ms, ref.q1, ref.q2, ref.q3, ref.q4, ref.rollspeed, ref.pitchspeed,
                            ref.yawspeed)
        frame = v.local_position_ned_encode(k, *rng.normal(size=6).tolist()).pack(v)
        ref = m2.MAVLink(None).parse_buffer(frame)[0]
        assert codec.decode(frame) == (ref.time_boot_ms, ref.x, ref.y, ref.z, ref.vx, ref.vy, ref.vz)
    bad = bytearray(frame)
    bad[12] ^= 0x40  # a flipped bit: the CRC rejects it
    assert codec.decode(bytes(bad)) is None


@pytest.mark.parametrize("kind", ["serial", "tcpin"])
async def test_pymavlink_stream_links(kind):
    """The same link over a serial port (a pseudo-terminal) and over TCP: a state in, a setpoint out."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mavlink2.MAVLink(None)
    if kind == "serial":
        import tty

        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: a serial line
        os.set_blocking(master, False)
        url = f"serial://{os.ttyname(slave)}:921600"
        write = lambda b: os.write(master, b)  # noqa: E731

        def read():
            try:
                return os.read(master, 4096)
            except BlockingIOError:
                return b""
    else:
        port = free_udp_port()
        url = f"tcpin://127.0.0.1:{port}"
    link = make_transport("pymavlink", url)
    connect = asyncio.ensure_future(link.connect(3.0))
    if kind == "tcpin":
        await asyncio.sleep(0.1)
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        write = writer.write

        def read():
            return b""
    got = []
    link.on_state(lambda st: (got.append(st), link.send_rate_setpoint((0.1, 0.2, 0.3), 0.5, st.stamp_ms)))
    for k in range(10):
        # one heartbeat split over two writes: a byte stream, not datagrams
        hb = mav.heartbeat_encode(2, 12, 1, 0, 3).pack(mav)
        write(hb[:5])
        await asyncio.sleep(0.005)
        write(hb[5:])
        await asyncio.sleep(0.02)
        if connect.done():
            break
    await connect
    write(mav.local_position_ned_encode(2000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0).pack(mav)
          + mav.attitude_quaternion_encode(2000, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4).pack(mav))
    data = b""
    for _ in range(20):
        await asyncio.sleep(0.02)
        data += read() if kind == "serial" else b""
    if kind == "tcpin":
        data = await asyncio.wait_for(reader.read(4096), 1.0)
    assert len(got) == 1 and got[0].p == pytest.approx((1.0, 2.0, -3.0)) and got[0].stamp_ms == 2000
    sats = [m for m in rx.parse_buffer(data) or [] if m.get_type() == "SET_ATTITUDE_TARGET"]
    assert sats and sats[0].time_boot_ms == 2000 and sats[0].thrust == pytest.approx(0.5)
    await link.close()
    if kind == "serial":
        os.close(master)
        os.close(slave)
    else:
        writer.close()


async def test_pymavlink_body_velocity_rotated_to_ned():
    link, peer, task = await connected("pymavlink")
    yaw = math.radians(90.0)
    q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    peer.send(peer.odometry(2_000_000, v_body=(1.0, 0.0, 0.5), q=q))  # forward = east
    await asyncio.sleep(0.1)
    s = link.latest_state()
    assert s.v == pytest.approx((0.0, 1.0, 0.5), abs=1e-6)
    await shutdown(link, peer, task)


async def test_pymavlink_heartbeat_at_1hz():
    link, peer, task = await connected("pymavlink")
    t0 = time.perf_counter()
    await asyncio.sleep(2.2)
    hbs = [(t, m) for t, m in peer.received if m.get_type() == "HEARTBEAT" and t >= t0]
    assert len(hbs) in (2, 3)
    assert all(m.type == 18 and m.get_srcComponent() == 191 and m.get_srcSystem() == 245 for _, m in hbs)
    dts = np.diff([t for t, _ in hbs])
    assert np.all(np.abs(dts - 1.0) < 0.3)  # 1 Hz; the margin is for a loaded machine's timers
    await shutdown(link, peer, task)


async def test_pymavlink_command_retries_as_mavsdk():
    link, peer, task = await connected("pymavlink", ack_after=3)
    t0 = time.perf_counter()
    await link.set_mode(Mode.OFFBOARD)
    dt = time.perf_counter() - t0
    cmds = [m for m in peer.of_type("COMMAND_LONG") if m.command == 176]
    assert [m.confirmation for m in cmds] == [0, 1, 2]
    assert (cmds[-1].param2, cmds[-1].param3) == (6, 0)
    assert 0.95 < dt < 2.0  # two silent tries of 0.5 s (the upper bound leaves room for a loaded machine)
    await shutdown(link, peer, task)


async def test_pymavlink_no_ack_is_a_clear_timeout_and_rejection_is_reported():
    link, peer, task = await connected("pymavlink", ack_after=99)
    t0 = time.perf_counter()
    with pytest.raises(LinkTimeout, match=r"no COMMAND_ACK .* after 3 tries of 0.5 s"):
        await link.arm()
    assert 1.45 < time.perf_counter() - t0 < 2.5  # 3 x 0.5 s, and room for a loaded machine
    peer.ack_after, peer.ack_result = 1, 1
    with pytest.raises(CommandRejected, match="TEMPORARILY_REJECTED"):
        await link.set_mode(Mode.LAND)
    await shutdown(link, peer, task)


async def test_pymavlink_signing_hook():
    key = bytes(range(32))
    link, peer, task = await connected("pymavlink", key=key)
    link.setup_signing(key)
    link.send_rate_setpoint((0.0, 0.0, 0.0), 0.2, 1234)
    await asyncio.sleep(0.1)
    sat = peer.of_type("SET_ATTITUDE_TARGET")[-1]
    assert sat._signed and sat.time_boot_ms == 1234  # verified with the shared key by the peer's parser
    assert peer.rx.signing.goodsig_count >= 1 and peer.rx.signing.badsig_count == 0
    await shutdown(link, peer, task)


async def test_mavsdk_units_newest_only_and_loop_handover():
    link, peer, task = await connected("mavsdk", ack_after=1)
    got = []
    link.callback_thread = False  # hand samples to the asyncio loop
    loop_thread = None

    def on_state(s):
        nonlocal loop_thread
        import threading

        loop_thread = threading.get_ident()
        got.append(s)

    link.on_state(on_state)
    await asyncio.sleep(0.2)
    # 40 states while the loop is busy (blocked): MAVSDK's thread delivers them, the hand-over
    # keeps only the newest, the loop runs one step for it
    for k in range(40):
        peer.send(peer.odometry(3_000_000 + 4000 * k))
        time.sleep(0.002)
    t_end = time.monotonic() + 5.0  # still blocking the loop: until MAVSDK's thread has had them all
    while link.stats.states < 40 and time.monotonic() < t_end:
        time.sleep(0.01)
    await asyncio.sleep(0.2)
    import threading

    assert loop_thread == threading.get_ident()  # ran in the loop, not on MAVSDK's thread
    assert link.stats.states == 40
    assert len(got) == 1 and got[0].stamp_ms == (3_000_000 + 4000 * 39) // 1000
    assert link.stats.overwritten == 39
    # AttitudeRate is deg/s in MAVSDK: the vehicle must receive rad/s again
    link.send_rate_setpoint((0.5, -1.0, 2.0), 0.6, 0)
    await asyncio.sleep(0.2)
    sat = peer.of_type("SET_ATTITUDE_TARGET")[-1]
    assert (sat.body_roll_rate, sat.body_pitch_rate, sat.body_yaw_rate) == pytest.approx((0.5, -1.0, 2.0), rel=1e-6)
    assert sat.thrust == pytest.approx(0.6) and sat.type_mask & 128
    await shutdown(link, peer, task)


@pytest.mark.parametrize("name", TRANSPORTS)
async def test_no_heartbeat_is_one_clear_error(name):
    port = free_udp_port()
    link = make_transport(name, f"udpin://127.0.0.1:{port}")
    t0 = time.perf_counter()
    with pytest.raises(LinkTimeout) as exc:
        await link.connect(0.5)
    assert str(exc.value) == f"no heartbeat from udpin://127.0.0.1:{port} within 0.5 s"
    assert time.perf_counter() - t0 < 2.0
    await link.close()


# ==================================================================================== part 2
def flight_file(tmp_path: Path, name: str, body: str) -> Path:
    """A flight file from the keys that matter (every other key takes its default)."""
    path = tmp_path / f"{name}.toml"
    path.write_text(f'[flight]\nname = "{name}"\n' + body, encoding="utf-8")
    return path


_LAW = """
[control]
law = "hierarchical"
[control.command_filter]
omega_n = 30.0
[control.hierarchical]
K_r = [3.0, 3.1, 17.0]
"""


def fly_cli(flight, logs: Path, *args, timeout: float = 90.0):
    """Run ``offboard fly`` as a user would; returns (returncode, stdout lines, stderr, run dir)."""
    cmd = [*OFFBOARD, "fly", str(flight), "--logs", str(logs), *args]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    out = p.stdout.strip().splitlines()
    run_dir = Path(out[-1]) if out and Path(out[-1]).is_dir() else None
    return p.returncode, out, p.stderr, run_dir


def fly_cli_together(runs, timeout: float = 120.0):
    """Several ``offboard fly`` side by side (each its own mock, ports and run folder)."""
    procs = []
    for flight, logs, args in runs:
        cmd = [*OFFBOARD, "fly", str(flight), "--logs", str(logs), *args]
        procs.append(subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            lines = out.strip().splitlines()
            run_dir = Path(lines[-1]) if lines and Path(lines[-1]).is_dir() else None
            results.append((p.returncode, lines, err, run_dir))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return results


def load_run(run_dir: Path):
    from offboard.flight.export import read_run

    run = read_run(run_dir, load_config=False)
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else None
    events = (run_dir / "events.log").read_text()
    return run, summary, events


def phase_rows(run, phase: str) -> np.ndarray:
    return np.asarray(run.columns["phase"]).astype(str) == phase


def wrap_deg(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


@pytest.mark.slow
@pytest.mark.parametrize("transport", TRANSPORTS)
def test_reaches_every_commanded_position(tmp_path, transport):
    flight = flight_file(tmp_path, "reach", """duration = 13.5
settle_time = 1.0
""" + _LAW + """
[trajectory]
kind = "steps"
start = [0.0, 0.0, -1.0]
[[trajectory.steps]]
t = 0.5
position = [0.5, 0.0, -1.3]
yaw_deg = 60.0
[[trajectory.steps]]
t = 7.0
position = [0.0, 0.5, -1.0]
yaw_deg = -30.0
[safety]
telemetry_timeout = 1.0  # lockstep on a shared machine (see _shared.shipped_flight)
""")
    rc, out, err, run_dir = fly_cli(flight, tmp_path / "logs", "--mock", "--lockstep", "--speed", "3",
                                    "--transport", transport)
    assert rc == 0, err
    run, summary, events = load_run(run_dir)
    assert summary["status"] == "completed"
    order = [e for e in ("CONNECT", "PREFLIGHT", "PRESTREAM", "ARM", "OFFBOARD", "TAKEOFF", "SETTLE",
                         "EXPERIMENT", "LAND", "LANDED", "DISARMED", "CLOSED") if f" {e} " in events]
    assert order == ["CONNECT", "PREFLIGHT", "PRESTREAM", "ARM", "OFFBOARD", "TAKEOFF", "SETTLE",
                     "EXPERIMENT", "LAND", "LANDED", "DISARMED", "CLOSED"]
    c = run.columns
    exp = phase_rows(run, "EXPERIMENT")
    t = c["t"][exp] - c["t"][exp][0]
    for t_end, target, yaw in ((6.9, (0.5, 0.0, -1.3), 60.0), (13.4, (0.0, 0.5, -1.0), -30.0)):
        i = int(np.searchsorted(t, t_end))
        p = np.array([c["x"][exp][i], c["y"][exp][i], c["z"][exp][i]])
        err_p = np.linalg.norm(p - np.array(target))
        err_yaw = abs(wrap_deg(np.degrees(c["yaw"][exp][i]) - yaw))
        assert err_p < 0.1 and err_yaw < 3.0, (t_end, err_p, err_yaw)
    # one row per control step at 250 Hz, the vehicle's mode and the setpoints logged
    assert np.diff(c["t"][exp]).mean() == pytest.approx(0.004, rel=0.02)
    assert set(np.asarray(c["mode"])[exp]) == {"OFFBOARD"}
    assert np.all(np.isfinite(c["p_d"][exp])) and np.all(np.isfinite(c["motor1"][exp]))
    # the CSV export and the last line
    csv = run_dir / f"{run_dir.name}.csv"
    assert any(line.strip() == f"csv                {csv}" for line in out)
    header = csv.read_text().splitlines()[0].split(",")
    from offboard.flight.log import DESIGN_COLUMNS

    assert header[: len(DESIGN_COLUMNS)] == list(DESIGN_COLUMNS)
    assert out[-1] == str(run_dir)
    # the summary (metrics.summary_lines): the step's target error, (6.7) per axis labelled, (6.2)
    assert any(line.startswith("  position step") and "off the target 5 s after it" in line for line in out)
    assert any(line.startswith("  max |e| per axis") and "the ideal step itself included" in line for line in out)
    assert any(line.startswith("  |p - p_d|") for line in out)


@pytest.mark.slow
@pytest.mark.parametrize("transport", TRANSPORTS)
def test_torque_mode_flies(tmp_path, transport):
    """SET_ACTUATOR_CONTROL_TARGET at 250 Hz with the inner PID (2.36) on our side (PX4 <= 1.13 only)."""
    flight = flight_file(tmp_path, "torque", """duration = 6.0
settle_time = 0.5
""" + _LAW.replace('law = "hierarchical"', 'law = "geodesic"\nsetpoint_mode = "torque"') + """
[trajectory]
kind = "steps"
start = [0.0, 0.0, -1.0]
[[trajectory.steps]]
t = 0.5
position = [0.3, 0.0, -1.2]
yaw_deg = 45.0
[safety]
telemetry_timeout = 1.0  # lockstep on a shared machine (see _shared.shipped_flight)
""")
    rc, out, err, run_dir = fly_cli(flight, tmp_path / "logs", "--mock", "--lockstep", "--speed", "3",
                                    "--transport", transport)
    assert rc == 0, err
    run, summary, _ = load_run(run_dir)
    c = run.columns
    exp = phase_rows(run, "EXPERIMENT")
    tau = np.column_stack([c["tau_x"][exp], c["tau_y"][exp], c["tau_z"][exp]])
    assert np.all(np.isfinite(tau)) and np.abs(tau).max() <= 1.0 and np.abs(tau).max() > 0.05
    assert np.diff(c["t"][exp]).mean() == pytest.approx(0.004, rel=0.02)  # one answer per state
    p_end = np.array([c["x"][exp][-1], c["y"][exp][-1], c["z"][exp][-1]])
    assert np.linalg.norm(p_end - np.array([0.3, 0.0, -1.2])) < 0.1
    assert abs(wrap_deg(np.degrees(c["yaw"][exp][-1]) - 45.0)) < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("flight,transport", [("yaw120", "pymavlink"), ("yaw135", "mavsdk")])
def test_geodesic_yaw_overshoot_below_hierarchical(tmp_path, flight, transport):
    """Table 6.7 (120 deg) and section 6.3.3 (135 deg): the geodesic law overshoots less.

    The shipped flight with 3 s after the step instead of 9 (duration 10 -> 4 s): the yaw peaks
    0.5-0.8 s after the step with either law (yaw120 / yaw135, lockstep, seed 1), so the
    overshoot (6.6) is the same number; the rest of the hover only cost CPU (issue 16)."""
    laws = ("hierarchical", "geodesic")
    path = shipped_flight(flight, tmp_path)
    text = path.read_text(encoding="utf-8")
    assert text.count("duration = 10.0") == 1
    path.write_text(text.replace("duration = 10.0", "duration = 4.0"), encoding="utf-8")
    # both laws side by side: two mocks, two clients, two run folders
    runs = fly_cli_together([(path, tmp_path / "logs",
                              ("--mock", "--lockstep", "--speed", "3", "--law", law, "--transport", transport))
                             for law in laws])
    res = {}
    for law, (rc, out, err, run_dir) in zip(laws, runs):
        assert rc == 0, err
        _, summary, _ = load_run(run_dir)
        assert summary["flight"]["law"] == law
        res[law] = summary
    assert runs[0][3] != runs[1][3]
    hier, geo = res["hierarchical"]["yaw_overshoot_pct"], res["geodesic"]["yaw_overshoot_pct"]
    # measured (lockstep, seed 1): yaw120 28.0 / 6.8 %, yaw135 23.0 / 4.0 %
    # (DESIGN.md reference 27.5 / 8.5 and 23.0 / 6.1 %; thesis 32.6 / 5.6 %)
    assert hier > 15.0 and geo < 10.0 and geo < hier / 2.0, (hier, geo)


@pytest.mark.slow
def test_feedforward_lowers_the_circle_tracking_error(tmp_path):
    """The shipped circle_2p5 files (2.5 rad/s, command filter omega_n = 30 rad/s, (6.9)):
    docs/results.md row C17 measures RMS 6.44 cm with, 20.51 cm without feedforward (row C5,
    Table 6.6's omega_n = 20 rad/s set by the report, 7.84 / 20.51 cm). Flown here with 6 s on
    the circle after the 3 s spin-up instead of 12 s (2.4 laps at 2.5 rad/s; the ratio asserted is
    the same; issue 16)."""
    rms = {}
    names = ("circle_2p5", "circle_2p5_noff")
    paths = []
    for n in names:
        path = shipped_flight(n, tmp_path)
        text = path.read_text(encoding="utf-8")
        assert text.count("duration = 15.0") == 1
        path.write_text(text.replace("duration = 15.0", "duration = 9.0"), encoding="utf-8")
        paths.append(path)
    runs = fly_cli_together([(p, tmp_path / "logs", ("--mock", "--lockstep", "--speed", "3")) for p in paths])
    for name, (rc, out, err, run_dir) in zip(names, runs):
        assert rc == 0, err
        _, summary, _ = load_run(run_dir)
        rms[name] = summary["pos_err_rms_cm"]
    assert rms["circle_2p5"] < 0.6 * rms["circle_2p5_noff"], rms


def wait_for(pred, timeout: float, what: str):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def run_folder(logs: Path):
    dirs = [d for d in logs.glob("*") if (d / "events.log").exists()] if logs.exists() else []
    return dirs[0] if dirs else None


_HOVER = """duration = 30.0
settle_time = 0.5
""" + _LAW + """
[trajectory]
kind = "hover"
start = [0.0, 0.0, -1.0]
[safety]
telemetry_timeout = 1.0  # a shared machine (see _shared.shipped_flight)
"""


@pytest.mark.slow
def test_killed_client_mock_fails_safe_and_log_is_readable(tmp_path):
    port = free_udp_port()
    # offboard loss -> Land (COM_OBL_RC_ACT = 4; PX4's default 0 without RC takes NAV_RCL_ACT's
    # Return, which the mock flies as Land)
    mock = start_mock("--speed", "2", "--param", "COM_OBL_RC_ACT=4", api_port=port)  # the one test launcher
    client = None
    try:
        flight = flight_file(tmp_path, "kill", _HOVER)
        logs = tmp_path / "logs"
        client = subprocess.Popen([*OFFBOARD, "fly", str(flight), "--logs", str(logs),
                                   "--url", f"udpin://127.0.0.1:{port}"], cwd=REPO,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        run_dir = wait_for(lambda: (d := run_folder(logs)) and " EXPERIMENT " in (d / "events.log").read_text() and d,
                           40, "the experiment")
        # 1 s wall = 2 s of vehicle time = 500 steps at 250 Hz when the mock keeps up; a CI run with
        # 0.3 s here logged only 58 experiment rows (a loaded machine slows the --speed 2 mock)
        time.sleep(1.0)
        client.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        client.wait(5)
        # listen where the client was: the mock keeps sending its telemetry there
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", port))
        s.settimeout(0.2)
        mav = mavlink2.MAVLink(None)
        modes = []
        vehicle_t_at_kill = None
        while time.monotonic() - t_kill < 5.0:
            try:
                data = s.recv(65536)
            except socket.timeout:
                continue
            t_recv = time.monotonic()
            for m in mav.parse_buffer(data) or []:
                if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    modes.append((t_recv - t_kill, px4_mode_name(m.custom_mode)))
                if m.get_type() == "ATTITUDE_QUATERNION" and vehicle_t_at_kill is None:
                    # the vehicle's clock at the kill: this sample's time less what ran since
                    # (the mock runs at --speed 2); an overestimate by the socket's latency
                    vehicle_t_at_kill = m.time_boot_ms * 1e-3 - 2.0 * (t_recv - t_kill)
            if modes and modes[-1][1] in ("HOLD", "LAND"):
                break
        s.close()
        assert modes and modes[-1][1] == "LAND", modes
        # COM_OF_LOSS_T = 1 s of simulated time (0.5 s wall at --speed 2): not at once, and soon
        switched = next(t for t, m in modes if m == "LAND")
        assert 0.2 < switched < 3.0, modes
        # the log is readable up to the kill
        run, summary, events = load_run(run_dir)
        assert summary is None  # killed: no summary, but the rows are there
        exp = phase_rows(run, "EXPERIMENT")
        assert exp.sum() > 100
        assert np.asarray(run.columns["mode"])[exp][-1] == "OFFBOARD"
        from offboard.flight.export import export_csv, read_timeseries

        csv_path = export_csv(run_dir)
        assert csv_path.stat().st_size > 1000
        # the CSV holds every step up to at most 0.2 s (of the client's wall time) before the kill
        clock = re.search(r"CLOCK\s+flight time 0 = vehicle time ([0-9.]+) s", events)
        assert clock, events
        _, cols, _ = read_timeseries(csv_path)
        t_rows = np.asarray(cols["t"], dtype=float)
        gaps = np.diff(t_rows)
        assert np.all(gaps > 0) and gaps.max() < 0.1, gaps.max()  # one row per step, no hole
        lost_wall = (vehicle_t_at_kill - float(clock.group(1)) - t_rows[-1]) / 2.0
        print(f"SIGKILL: the CSV ends {lost_wall * 1e3:.0f} ms (client wall time) before the kill")
        assert lost_wall <= 0.2, lost_wall
        record("sigkill_lost_log_ms", lost_wall * 1e3, unit="ms")
    finally:
        if client is not None and client.poll() is None:
            client.kill()
        mock.stop()


@pytest.mark.slow
def test_stale_telemetry_ends_in_land(tmp_path):
    flight = flight_file(tmp_path, "stale", _HOVER)
    logs = tmp_path / "logs"
    client = subprocess.Popen([*OFFBOARD, "fly", str(flight), "--logs", str(logs), "--mock", "--speed", "2"],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mock_pid = None
    try:
        run_dir = wait_for(lambda: (d := run_folder(logs)) and " EXPERIMENT " in (d / "events.log").read_text() and d,
                           40, "the experiment")
        mock_pid = json.loads((run_dir / "meta.json").read_text())["mock_fcu"]["pid"]
        time.sleep(0.3)
        # the vehicle goes silent for longer than the 1 s telemetry timeout plus one command's 3 x 0.5 s
        os.kill(mock_pid, signal.SIGSTOP)
        time.sleep(4.0)
        os.kill(mock_pid, signal.SIGCONT)
        out, err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            client.kill()
        if mock_pid is not None:
            try:
                os.kill(mock_pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
    assert client.returncode == 1, err
    run, summary, events = load_run(run_dir)
    assert summary["status"].startswith("aborted: stale telemetry")
    assert " ABORT_LAND stale telemetry" in events
    assert "LAND not accepted (try 1)" in events  # the silent vehicle: retried, and said so
    assert "LAND accepted" in events
    modes = np.asarray(run.columns["mode"])
    assert modes[-1] == "LAND" or "landed and disarmed" in events
    assert out.strip().splitlines()[-1] == str(run_dir)


@pytest.mark.slow
def test_geofence_breach_ends_in_hold(tmp_path):
    """MAVSDK: its own 20 Hz resending must stop with ours (Offboard.stop), then HOLD."""
    flight = flight_file(tmp_path, "fence", """duration = 8.0
settle_time = 0.5
""" + _LAW + """
[trajectory]
kind = "steps"
start = [0.0, 0.0, -1.0]
[[trajectory.steps]]
t = 0.5
position = [0.0, 1.0, -1.0]
[safety]
geofence_min = [-1.0, -1.0, -2.0]
geofence_max = [1.0, 1.005, 0.5]
on_breach = "hold"
telemetry_timeout = 1.0  # lockstep on a shared machine (see _shared.shipped_flight)
""")
    rc, out, err, run_dir = fly_cli(flight, tmp_path / "logs", "--mock", "--lockstep", "--speed", "3",
                                    "--transport", "mavsdk")
    assert rc == 1, err
    run, summary, events = load_run(run_dir)
    assert summary["status"].startswith("aborted: y = 1.0")
    assert "outside the geofence [-1, 1.005] m" in summary["status"]
    assert " ABORT_HOLD " in events and "HOLD accepted" in events
    c = run.columns
    ab = phase_rows(run, "ABORT_HOLD")
    assert ab.any() and np.asarray(c["mode"])[ab][-1] == "HOLD"
    # no setpoint after the breach
    assert np.all(np.isnan(c["p_d"][ab]))
    i = np.argmax(ab)
    assert c["y"][i - 1] <= 1.005 < c["y"][i]


@pytest.mark.slow
@pytest.mark.parametrize("transport", TRANSPORTS)
def test_ctrl_c_commands_land(tmp_path, transport):
    flight = flight_file(tmp_path, "ctrlc", _HOVER)
    logs = tmp_path / "logs"
    client = subprocess.Popen([*OFFBOARD, "fly", str(flight), "--logs", str(logs), "--mock", "--speed", "2",
                               "--transport", transport], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    try:
        run_dir = wait_for(lambda: (d := run_folder(logs)) and " EXPERIMENT " in (d / "events.log").read_text() and d,
                           40, "the experiment")
        client.send_signal(signal.SIGINT)
        out, err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            client.kill()
    assert client.returncode == 1, err
    run, summary, events = load_run(run_dir)
    assert summary["status"] == "aborted: SIGINT received"  # on_interrupt = "land" (default)
    assert " ABORT_LAND SIGINT received" in events and "LAND accepted" in events
    assert "landed and disarmed" in events
    c = run.columns
    ab = phase_rows(run, "ABORT_LAND")
    assert np.all(np.isnan(c["p_d"][ab]))  # no setpoint after the interrupt
    assert c["z"][ab][-1] > -0.05  # on the ground
    assert out.strip().splitlines()[-1] == str(run_dir)


@pytest.mark.parametrize("transport", TRANSPORTS)
def test_unreachable_url_is_one_clear_error(tmp_path, transport):
    flight = flight_file(tmp_path, "nobody", _HOVER)
    port = free_udp_port()
    rc, out, err, run_dir = fly_cli(flight, tmp_path / "logs", "--url", f"udpin://127.0.0.1:{port}",
                                    "--connect-timeout", "1", "--transport", transport, timeout=30)
    assert rc == 2
    assert out == []
    assert err.strip().splitlines()[-1] == f"offboard fly: error: no heartbeat from udpin://127.0.0.1:{port} within 1 s"
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


_STEP_SHORT = """duration = 3.0
settle_time = 0.5
""" + _LAW + """
[trajectory]
kind = "steps"
start = [0.0, 0.0, -1.0]
[[trajectory.steps]]
t = 0.5
position = [0.5, 0.0, -1.2]
yaw_deg = 60.0
[safety]
telemetry_timeout = 1.0  # lockstep on a shared machine (see _shared.shipped_flight)
"""


def test_lockstep_flights_side_by_side_repeat(tmp_path):
    """Two ``offboard fly --mock --lockstep`` of the same file at once, each starting at a
    different vehicle time (their start-up runs in real time until the first setpoint), are
    identical bit for bit from the ARM row through the descent: every logged number but the
    wall-clock columns and the heartbeat's mode.

    What makes it so: the mock steps only on answers and holds its replies for the next state;
    the client reacts to a state (a condition of the sequence that holds, an ack that came
    with it) before it sends the setpoint, waits for the position of the attitude's own tick
    by a rule that looks at the last two ticks only, and takes vehicle-time differences to the
    ns. The ``mode`` column comes from the 1 Hz HEARTBEAT, whose phase depends on the vehicle
    time the flight started at, and so does the end of LAND and the rows after it (the
    touchdown may come from the 10 Hz landed state, and the disarm waits for it)."""
    import csv

    flight = flight_file(tmp_path, "det", _STEP_SHORT)
    res = fly_cli_together([(flight, tmp_path / f"logs{i}", ["--mock", "--lockstep"]) for i in range(2)])
    runs = []
    for code, lines, err, run_dir in res:
        assert code == 0, err[-2000:]
        stats = json.loads((run_dir / "mock_stats.json").read_text())  # kept with the run
        rows = list(csv.reader(open(run_dir / "timeseries.csv", encoding="utf-8")))
        head, body = rows[0], rows[1:]
        ip = head.index("phase")
        first = next(k for k, r in enumerate(body) if r[ip] == "ARM")
        last = max(k for k, r in enumerate(body) if r[ip] == "LAND")
        keep = [j for j, h in enumerate(head) if h not in ("t", "mode", "state_age_ms", "step_us")]
        flown = [[r[j] for j in keep] for r in body[first:last + 1]]
        exp = sum(1 for r in body if r[ip] == "EXPERIMENT")
        phases = [(ph, len(list(g))) for ph, g in itertools.groupby(r[ip] for r in body)]
        runs.append((flown, exp, json.loads((run_dir / "summary.json").read_text()), stats, phases))
    (a, na, sa, ma, pa), (b, nb, sb, mb, pb) = runs
    assert na == nb > 600
    # The descent ends at touchdown, which the vehicle's land detector may report first: its
    # EXTENDED_SYS_STATE comes at 10 Hz on a phase set by the vehicle time the flight started
    # at, so LAND can end one or a few rows apart (seen: 447 vs 448 rows); every row both runs
    # have is identical, and they end within one 10 Hz period (25 rows at 250 Hz).
    assert abs(len(a) - len(b)) <= 25, (pa[4:], pb[4:])
    diff = [(k, x, y) for k, (x, y) in enumerate(zip(a, b)) if x != y]
    assert not diff, f"{len(diff)} of {len(a)} rows differ, the first: {diff[0]}"
    for k in ("yaw_overshoot_pct", "max_abs_x_cm", "pos_err_mean_cm", "pos_err_rms_cm"):
        assert sa[k] == sb[k], k
    print(f"lockstep side by side: {len(a)} rows ARM..LAND bit-identical; {na} experiment rows; "
          f"yaw overshoot {sa['yaw_overshoot_pct']:.6f} %; lockstep barriers timed out "
          f"{ma['lockstep_timeouts']} / {mb['lockstep_timeouts']}")
