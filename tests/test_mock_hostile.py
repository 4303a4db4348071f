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
import select
import signal
import socket
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.testing import free_udp_port, start_mock

from _figures import record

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
        #: a function returning the setpoint to send per state instead of the hover's (None: hover)
        self.override = None
        self.max_climb = 0.0  # fastest climb seen, m/s (-vz)
        self.min_z = 0.0

    def setpoint(self):
        if self.override is not None:
            return self.override(self)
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
                self.max_climb = max(self.max_climb, -self.v[2])
                self.min_z = min(self.min_z, self.p[2])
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

    def take_off(self, api, timeout: float = 30.0, aq_hz: float | None = None) -> None:
        """Hover in OFFBOARD at HOVER_Z (within 0.3 m), or fail; ``aq_hz``: ask for the states
        (ATTITUDE_QUATERNION) at that rate first, as ``offboard fly`` does (250 Hz)."""
        self.api = api
        end = time.monotonic() + timeout
        if aq_hz:
            self.command(511, 31.0, 1e6 / aq_hz)  # MAV_CMD_SET_MESSAGE_INTERVAL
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
        record("latch_client_states", n1)  # docs/reliability.md: in 1.5 s after the attack
        record("latch_attacker_messages", len(stolen))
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
    from offboard.link.signing import signing_timestamp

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


# ============================================================================ point 1: one frame mid-flight
def _one_frame(make, seconds: float = 2.5, stream: bool = False, lockstep: bool = True,
               vehicle_s: float | None = None):
    """Hover in OFFBOARD, then send the frame ``make(flyer)`` from the client's own socket and
    identity (245/191) once (or, with ``stream``, instead of every hover setpoint for
    ``seconds``; with ``vehicle_s`` too, for at most that much of the vehicle's time), fly on;
    returns (flyer, stats) after checking the mock lived through it and its telemetry stayed
    finite.

    ``vehicle_s`` bounds a stream of setpoints the vehicle refuses: they do not refresh PX4's
    offboard timer, so a stream longer than ``COM_OF_LOSS_T`` (1 s) of vehicle time is PX4's
    offboard-loss failsafe, not the hostile frame's doing. In lockstep the vehicle's time runs
    faster than the wall clock (8-40 x), so a wall-clock stream of 0.3 s was 2-11 s of it once
    the kernels were compiled (the vehicle rightly took its failsafe and descended)."""
    mock, fl, api = _mock_flight(lockstep=lockstep)
    try:
        fl.take_off(api)
        fl.pump(0.3)
        n_before = fl.states
        if stream:
            if vehicle_s is None:
                fl.override = make
            else:
                t_end = fl.t_ms + 1000.0 * vehicle_s

                def bounded(f):
                    if f.t_ms >= t_end:
                        f.override = None
                        return f.setpoint()
                    return make(f)

                fl.override = bounded
            fl.pump(seconds)
            fl.override = None
        else:
            fl.send(make(fl), api)
            fl.pump(seconds)
        fl.command(410)  # MAV_CMD_GET_HOME_POSITION: a HOME_POSITION now
        fl.pump(0.5)
        alive = mock.proc.poll() is None
        n_after = fl.states - n_before
        code = mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        fl.close()
    print(f"\nafter the frame: {n_after} states, mock alive {alive}, exit {code}, z {fl.p[2]:.2f} m, "
          f"fastest climb {fl.max_climb:.2f} m/s, drops {st['rx_drops']}")
    assert alive and code == 0, "the mock died"
    assert n_after > 20 and fl.nonfinite == 0
    assert _finite(*fl.p, *fl.v, *fl.q, *fl.w)
    return fl, st


def test_zero_quaternion_from_the_flying_client_is_refused():
    fl, st = _one_frame(lambda f: f.mav.set_attitude_target_encode(f.t_ms, 1, 1, 0, [0.0, 0.0, 0.0, 0.0],
                                                                   0.0, 0.0, 0.0, 0.5),
                        seconds=0.3, stream=True, vehicle_s=0.3)
    assert st["rx_drops"]["invalid"] >= 5
    assert fl.mode == OFFBOARD and abs(fl.p[2] - HOVER_Z) < 0.3  # it flew on, unharmed
    record("hostile_zero_quat_invalid", st["rx_drops"]["invalid"])  # in 0.3 s (docs/reliability.md)


def test_position_setpoint_with_nan_x_never_reaches_the_vehicle():
    # position only (type_mask: velocity, acceleration, yaw, yaw rate ignored), x = NaN: PX4 takes
    # NaN as "x not controlled", and x without y is an invalid setpoint (PositionControl)
    fl, st = _one_frame(lambda f: f.mav.set_position_target_local_ned_encode(
        f.t_ms, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0b110111111000, math.nan, 0.0, HOVER_Z,
        0, 0, 0, 0, 0, 0, 0, 0), seconds=1.5, stream=True, vehicle_s=0.8)
    assert st["rx_drops"]["invalid"] >= 10
    assert abs(fl.p[2] - HOVER_Z) < 0.5
    record("hostile_nan_x_invalid", st["rx_drops"]["invalid"])  # in 1.5 s (docs/reliability.md)


def test_set_home_with_an_altitude_no_message_can_carry_is_denied():
    fl, st = _one_frame(lambda f: f.mav.command_long_encode(1, 1, 179, 0, 0, 0, 0, 0, 47.3977, 8.5456, 1e30))
    assert (179, 2) in fl.acks  # DENIED, not ACCEPTED


def test_position_far_above_climbs_at_px4s_speed_limit():
    # z = -3e38 (valid float32): PX4 flies it, with the velocity setpoint limited to
    # MPC_Z_VEL_MAX_UP (3 m/s), and nothing overflows (lockstep: vehicle time runs faster
    # than the wall clock, so the height reached is not bounded here, the climb rate is)
    fl, st = _one_frame(lambda f: f.mav.set_position_target_local_ned_encode(
        f.t_ms, 1, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0b110111111000, 0.0, 0.0, -3e38,
        0, 0, 0, 0, 0, 0, 0, 0), seconds=2.5, stream=True)
    assert 2.5 < fl.max_climb < 3.0 * 1.1  # PX4's velocity limit (its loop overshoots a little)
    record("hostile_max_climb_m_s", fl.max_climb, unit="m/s")  # docs/reliability.md


def test_huge_body_rates_are_flown_like_px4_and_stay_finite():
    # PX4 passes offboard body rates to the rate controller unclamped (MulticopterRateControl:
    # only NaN falls back to the measured rate); the torque saturates the allocation and the
    # vehicle tumbles, but every number stays finite and the mock keeps running
    fl, st = _one_frame(lambda f: f.mav.set_attitude_target_encode(f.t_ms, 1, 1, 128, [1.0, 0, 0, 0],
                                                                   1e9, -1e9, 1e9, 0.5),
                        seconds=0.3, stream=True)
    assert st["rx_drops"]["non_finite"] == 0


# ============================================================================ point 11: orphan, real time
_PARENT = """
import os, subprocess, sys, time
subprocess.Popen([sys.executable, "-m", "mock_fcu", "--parent-pid", str(os.getpid()), *sys.argv[1:]],
                 stderr=subprocess.DEVNULL)
time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not reaped yet) counts as gone
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[-1][:1] != "Z"
    except OSError:
        return False


@pytest.mark.slow
def test_orphaned_lockstep_mock_lands_disarms_and_exits_within_the_grace(tmp_path):
    """The client (the mock's parent, as ``offboard fly --mock --lockstep``) is killed with
    SIGKILL mid-hover: the mock leaves lockstep, its offboard-loss failsafe (Land, COM_OBL_RC_ACT
    4) lands and disarms the vehicle, and it exits after --orphan-grace, all in wall time."""
    api_port, gcs_port = free_udp_port(), free_udp_port()
    ready = tmp_path / "ready.json"
    grace = 20.0
    fl = Flyer(api_port)
    gcs = Endpoint(sysid=255, compid=190, port=gcs_port)
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, "--api-port", str(api_port), "--gcs-port",
                               str(gcs_port), "--api-local-port", "0", "--gcs-local-port", "0",
                               "--ready-file", str(ready), "--stats-file", str(tmp_path / "stats.json"),
                               "--lockstep", "--lockstep-timeout", "0.25", "--param", "COM_OBL_RC_ACT=4",
                               "--param", "COM_DISARM_PRFLT=0", "--orphan-grace", str(grace)],
                              cwd=os.getcwd())
    pid = None
    try:
        end = time.monotonic() + 20
        while not ready.exists() and time.monotonic() < end:
            time.sleep(0.05)
        info = json.loads(ready.read_text())
        pid = info["pid"]
        fl.take_off(("127.0.0.1", info["api_local_port"]), aq_hz=250.0)
        fl.pump(0.5)
        gcs.drain(0.05)  # what the GCS link said before: not evidence
        t_kill = time.monotonic()
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        fl.close()  # the client is gone: nobody answers the states any more
        hb = []
        while time.monotonic() - t_kill < grace + 10 and _alive(pid):
            for m in gcs.drain(0.2):
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                    hb.append((time.monotonic() - t_kill, m.custom_mode, bool(m.base_mode & 128)))
        t_exit = time.monotonic() - t_kill
    finally:
        parent.kill()
        gcs.close()
        if pid is not None and _alive(pid):
            os.kill(pid, signal.SIGKILL)
    land = [t for t, mode, armed in hb if mode == 0x06040000]
    disarmed = [t for t, mode, armed in hb if not armed]
    st = json.loads((tmp_path / "stats.json").read_text())
    print(f"\nkilled the client: Land after {land[0] if land else None} s, disarmed after "
          f"{disarmed[0] if disarmed else None} s, mock exited after {t_exit:.1f} s (grace {grace:g} s); "
          f"lockstep fallbacks {st.get('lockstep_fallbacks')}, timeouts {st['lockstep_timeouts']}")
    assert land and disarmed and disarmed[0] > land[0]
    # COM_OF_LOSS_T (1 s) after the mock left lockstep (1 s of timeouts): about 2 s; before the
    # fix a lockstep mock advanced 4 ms per 0.25 s timeout and reached Land after ~60 s
    assert land[0] < 6.0
    assert disarmed[0] < grace
    assert not _alive(pid) and t_exit < grace + 5.0
    record("orphan_land_s", land[0], unit="s")  # docs/reliability.md, section 6
    record("orphan_disarmed_s", disarmed[0], unit="s")
    record("orphan_exit_s", t_exit, unit="s")
    record("orphan_grace_s", grace, unit="s")


def test_speed_not_reached_is_warned_and_recorded():
    """--speed 200 cannot be reached (a physics step costs tens of microseconds): one warning
    line on stderr while it runs, and the stats say degraded, with the speed reached."""
    import tempfile

    with tempfile.TemporaryFile("w+") as err:
        mock = start_mock("--speed", "200", "--duration", "60", log_level="WARNING",
                          stderr=err)  # >= 0.3 s of wall time even at 200x (speed_achieved is null below 0.2 s)
        try:
            code = mock.wait(120)
        finally:
            mock.stop()
        st = mock.stats()
        err.seek(0)
        lines = [ln for ln in err.read().splitlines() if "real time degraded" in ln]
    print(f"\n--speed 200: reached {st['speed_achieved']:.1f}x, missed {100 * st['missed_deadline_frac']:.1f} %"
          f" of the deadlines; warning: {lines[:1]}")
    assert code == 0 and len(lines) == 1
    assert st["degraded"] is True and st["speed_asked"] == 200.0
    assert st["speed_achieved"] < 0.9 * 200 and st["missed_deadline_frac"] > 0.01
    record("speed200_achieved_x", st["speed_achieved"])  # docs/reliability.md, section 6
    record("speed200_missed_pct", 100.0 * st["missed_deadline_frac"], unit="%")


def test_real_time_run_on_an_idle_path_is_not_degraded():
    """A plain real-time run reaches 1x. Its verdict follows the mock's rule: degraded when the
    whole run missed more than 1 % of its deadlines or ran below 0.9x, or when one second of it
    did (the live check, which says so in one warning line on stderr): on a loaded machine a
    run can be degraded in one second and not over the whole (seen: 0.65 % missed overall)."""
    import tempfile

    with tempfile.TemporaryFile("w+") as err:
        mock = start_mock("--duration", "2", log_level="WARNING", stderr=err)
        try:
            code = mock.wait(60)
        finally:
            mock.stop()
        st = mock.stats()
        err.seek(0)
        warned = [ln for ln in err.read().splitlines() if "real time degraded" in ln]
    print(f"\nreal time: {st['speed_achieved']:.3f}x, missed {100 * st['missed_deadline_frac']:.2f} %, "
          f"degraded {st['degraded']}, warned {warned[:1]}")
    assert code == 0 and st["speed_asked"] == 1.0 and 0.9 < st["speed_achieved"] < 1.1
    # a loaded machine may miss deadlines: the verdict then rightly says so, and only then
    whole = st["missed_deadline_frac"] > 0.01 or st["speed_achieved"] < 0.9
    assert len(warned) <= 1
    assert st["degraded"] == (whole or bool(warned))
    record("realtime_achieved_x", st["speed_achieved"])  # docs/reliability.md, section 6
    record("realtime_missed_pct", 100.0 * st["missed_deadline_frac"], unit="%")


def test_lockstep_mock_whose_client_went_silent_flies_its_failsafe():
    """No --parent-pid: the lockstep client just stops answering (a hung or killed pymavlink
    client). After 1 s of barrier timeouts the mock runs in real time, so the offboard-loss
    failsafe (Land) lands and disarms the vehicle in wall seconds, not in minutes."""
    gcs_port = free_udp_port()
    gcs = Endpoint(sysid=255, compid=190, port=gcs_port)
    port = free_udp_port()
    fl = Flyer(port)
    mock = start_mock("--lockstep", "--lockstep-timeout", "0.25", "--param", "COM_DISARM_PRFLT=0",
                      "--param", "COM_OBL_RC_ACT=4", api_port=port, gcs_port=gcs_port)
    try:
        fl.take_off(("127.0.0.1", mock.api_local_port), aq_hz=250.0)
        fl.pump(0.3)
        gcs.drain(0.05)
        t0 = time.monotonic()
        fl.close()  # silent from now on
        hb = []
        while time.monotonic() - t0 < 20.0 and not (hb and not hb[-1][2]):
            for m in gcs.drain(0.2):
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                    hb.append((time.monotonic() - t0, m.custom_mode, bool(m.base_mode & 128)))
        mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        gcs.close()
    land = [t for t, mode, armed in hb if mode == 0x06040000]
    disarmed = [t for t, mode, armed in hb if not armed]
    print(f"\nclient silent: Land after {land[0] if land else None} s, disarmed after "
          f"{disarmed[0] if disarmed else None} s; lockstep fallbacks {st.get('lockstep_fallbacks')}")
    assert land and land[0] < 6.0 and disarmed and disarmed[0] < 15.0
    assert st["lockstep_fallbacks"] == 1
    record("silent_land_s", land[0], unit="s")  # docs/reliability.md, section 6
    record("silent_disarmed_s", disarmed[0], unit="s")


def test_gcs_link_latches_its_first_valid_sender_as_px4():
    """The GCS link latches the first sender of an accepted message for good, as genuine PX4
    SITL does (a second ground tool from another port gets nothing: seen on PX4): an 8-byte
    garbage datagram from elsewhere does not move it, nor does another sender's valid
    HEARTBEAT. Before (issue 12): the valid HEARTBEAT moved it."""
    a, b = Endpoint(255, 190), Endpoint(254, 190)
    mock = start_mock("--param", "COM_DISARM_PRFLT=0")
    gcs = ("127.0.0.1", mock.gcs_local_port)
    try:
        a.send(a.mav.heartbeat_encode(6, 8, 0, 0, 4), gcs)
        a.drain(0.3)
        b.sock.sendto(GARBAGE, gcs)
        hb_a = [m for m in a.drain(2.5) if m.get_type() == "HEARTBEAT"]
        got_b = b.drain(0.1)
        assert len(hb_a) >= 2 and got_b == []
        b.send(b.mav.heartbeat_encode(6, 8, 0, 0, 4), gcs)
        b.send(b.mav.param_request_read_encode(1, 1, b"MAV_SYS_ID", -1), gcs)
        got_b = b.drain(2.5)
        hb_a = [m for m in a.drain(0.5) if m.get_type() == "HEARTBEAT"]
        assert got_b == [] and len(hb_a) >= 2
        mock.stop()
        st = mock.stats()
    finally:
        mock.stop()
        a.close()
        b.close()
    assert st["rx_drops"]["unknown_id"] + st["rx_drops"]["bad_data"] >= 1
    assert st["partners"]["gcs"] == f"127.0.0.1:{a.port}"
