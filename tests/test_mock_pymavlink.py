"""The mock FCU as a separate process, driven over UDP by a real pymavlink client.

Flights run with ``--lockstep`` and a client that answers every ATTITUDE_QUATERNION, so they
are deterministic and faster than real time; timings are measured on the simulation clock
(``time_boot_ms``).
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time

import control
import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mock_fcu.testing import free_udp_port, running_mock  # noqa: E402
from offboard.vehicles.airframe import load_airframe  # noqa: E402

AF = load_airframe()
HOVER = AF.hover_thrust_norm
AQ_ID, ATT_ID, LPN_ID = 31, 30, 32
HOLD, LAND, OFFBOARD = 0x03040000, 0x06040000, 0x00060000
# Flights whose client answers every state: a barrier that never times out, even on a busy
# machine, so the responses are exactly those of the lockstep simulation.
STRICT_ARGS = ("--lockstep", "--lockstep-timeout", "2", "--speed", "3", "--seed", "1")
# Flights with a silent phase (offboard loss): a short barrier timeout keeps it quick.
FLIGHT_ARGS = ("--lockstep", "--lockstep-timeout", "0.004", "--speed", "3", "--seed", "1")


class Client:
    """A pymavlink GCS-like client on the mock's API link."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="common")
        # The mock answers PARAM_REQUEST_LIST with all its parameters in one burst (PX4 paces
        # them); 233 small datagrams cost more than the default 208 KiB of receive buffer, so a
        # client not scheduled during the burst (4 test workers on 2 cores) lost some: hold it.
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.texts: list[str] = []
        self._chunks: dict[int, dict[int, str]] = {}

    def close(self) -> None:
        self.conn.close()

    def recv(self, types=None, timeout: float = 5.0):
        """Next message; STATUSTEXT chunks (MAVLink 2: id, chunk_seq) come back joined."""
        while True:
            m = self.conn.recv_match(type=types, blocking=True, timeout=timeout)
            if m is None or m.get_type() != "STATUSTEXT":
                return m
            if m.id:
                parts = self._chunks.setdefault(m.id, {})
                parts[m.chunk_seq] = m.text
                if len(m.text) == 50:
                    continue  # more to come
                m.text = "".join(parts[k] for k in sorted(parts))
                del self._chunks[m.id]
            self.texts.append(m.text)
            return m

    def wait(self, types, cond=lambda m: True, timeout: float = 10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.recv(None, timeout=max(end - time.monotonic(), 0.01))
            if m is not None and m.get_type() in types and cond(m):
                return m
        raise TimeoutError(f"no {types} in {timeout} s")

    def connect(self):
        hb = self.wait(["HEARTBEAT"], lambda m: m.get_srcComponent() == 1, 15)
        self.conn.target_system, self.conn.target_component = hb.get_srcSystem(), 1
        return hb

    def command(self, cmd: int, *params, use_int: bool = False, timeout: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = self.conn.target_system, self.conn.target_component
        if use_int:
            self.conn.mav.command_int_send(ts, tc, 0, cmd, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
        else:
            self.conn.mav.command_long_send(ts, tc, cmd, 0, *p)
        ack = self.wait(["COMMAND_ACK"], lambda m: m.command == cmd, timeout)
        assert (ack.target_system, ack.target_component) == (255, 190)
        return ack.result

    def param_set(self, name: str, value, ptype=mavutil.mavlink.MAV_PARAM_TYPE_REAL32):
        from mock_fcu.params import encode_value
        self.conn.mav.param_set_send(self.conn.target_system, 1, name.encode(),
                                     encode_value(value, ptype), ptype)
        return self.wait(["PARAM_VALUE"], lambda m: m.param_id == name)

    def drain(self, seconds: float) -> None:
        """Read (and drop) for ``seconds``: a client that sleeps overflows its socket buffer."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.recv(None, timeout=0.05)

    def heartbeat(self):
        return self.wait(["HEARTBEAT"], lambda m: m.get_srcComponent() == 1)


@pytest.fixture
def mock_and_client(request):
    args = getattr(request, "param", ())
    port = free_udp_port()
    client = Client(port)
    with running_mock(*args, api_port=port) as mock:
        client.connect()
        yield mock, client
    client.close()


@pytest.fixture(scope="module")
def idle():
    """One mock for the tests that do not fly (params, commands, streams)."""
    port = free_udp_port()
    client = Client(port)
    with running_mock(api_port=port) as mock:
        client.connect()
        yield mock, client
    client.close()


# ----------------------------------------------------------------------------------------
# a pymavlink offboard controller answering every state (lockstep)
# ----------------------------------------------------------------------------------------
def euler(q):
    w, x, y, z = q
    return (math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            math.asin(max(-1.0, min(1.0, 2 * (w * y - x * z)))),
            math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


class Flight:
    """Answers each ATTITUDE_QUATERNION with a setpoint from ``law(self)``; logs the state."""

    def __init__(self, client: Client):
        self.c = client
        self.t = 0.0          # sim time of the last ATTITUDE_QUATERNION, s
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.w = (0.0, 0.0, 0.0)
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.z_ref = 0.0
        self.vz_ref = 0.0
        self.last_sp_t = math.nan
        self.log: list[tuple] = []
        self.landed_states: list[int] = []
        self.entry = 0
        self.hb = None  # the last HEARTBEAT seen while flying

    def hover_law(self):
        r, p, y = euler(self.q)
        thrust = HOVER + 0.25 * (self.p[2] - self.z_ref) + 0.3 * (self.v[2] - self.vz_ref)
        return "rates", (-4.0 * r, -4.0 * p, -2.0 * y), thrust

    def send(self, sp, t_ms):
        c = self.c.conn
        if sp[0] == "rates":
            c.mav.set_attitude_target_send(t_ms, c.target_system, 1, 128, [1, 0, 0, 0], *sp[1], sp[2])
        else:
            c.mav.set_actuator_control_target_send(t_ms * 1000, 0, c.target_system, 1,
                                                   list(sp[1]) + [0.0] * 4)
        self.last_sp_t = t_ms / 1000.0

    def run(self, duration: float, law=None, until=None, on_text=None):
        """Fly ``duration`` simulated seconds (law None: do not answer)."""
        t_end = self.t + duration
        while self.t < t_end:
            m = self.c.recv(None, timeout=5.0)
            assert m is not None, "mock went silent"
            ty = m.get_type()
            if ty == "ATTITUDE_QUATERNION":
                self.t = m.time_boot_ms / 1000.0
                self.q = (m.q1, m.q2, m.q3, m.q4)
                self.w = (m.rollspeed, m.pitchspeed, m.yawspeed)
                self.log.append((self.t, *self.w, *self.p, *self.q))
                if law is not None:
                    self.send(law(self), m.time_boot_ms)
                if until is not None and until(self):
                    return True
            elif ty == "LOCAL_POSITION_NED":
                self.p, self.v = [m.x, m.y, m.z], [m.vx, m.vy, m.vz]
            elif ty == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.hb = m
            elif ty == "EXTENDED_SYS_STATE":
                if not self.landed_states or self.landed_states[-1] != m.landed_state:
                    self.landed_states.append(m.landed_state)
            elif ty == "STATUSTEXT" and on_text is not None:
                on_text(self, m.text)
        return False

    def command(self, cmd: int, *params, law=None, timeout: float = 5.0) -> int:
        """COMMAND_LONG while flying: the states that come before the ack are answered with
        ``law`` (default hover), so that a lockstep barrier never waits for this client."""
        c = self.c
        p = list(params) + [0.0] * (7 - len(params))
        c.conn.mav.command_long_send(c.conn.target_system, c.conn.target_component, cmd, 0, *p)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = c.recv(None, timeout=1.0)
            if m is None:
                continue
            ty = m.get_type()
            if ty == "COMMAND_ACK" and m.command == cmd:
                return m.result
            if ty == "ATTITUDE_QUATERNION":
                self.t = m.time_boot_ms / 1000.0
                self.q = (m.q1, m.q2, m.q3, m.q4)
                self.send((law or Flight.hover_law)(self), m.time_boot_ms)
            elif ty == "LOCAL_POSITION_NED":
                self.p, self.v = [m.x, m.y, m.z], [m.vx, m.vy, m.vz]
        raise TimeoutError(f"no COMMAND_ACK for {cmd}")

    def take_off(self, altitude: float = 2.0):
        """Offboard on the ground, arm, climb at 1 m/s, hover 1 s."""
        c = self.c
        assert c.command(511, AQ_ID, 4000) == 0
        assert c.command(511, LPN_ID, 4000) == 0
        assert c.command(511, 245, 20000) == 0  # EXTENDED_SYS_STATE at 50 Hz
        idle = lambda f: ("rates", (0.0, 0.0, 0.0), 0.0)  # noqa: E731
        self.run(0.3, idle)  # lockstep from the first setpoint
        assert self.command(400, 1, law=idle) == 0  # armed in Hold, idle on the ground
        self.run(0.1, idle)
        assert self.command(176, 1, 6, 0, law=idle) == 0
        self.entry = len(self.log)
        start = self.t

        def climb(f):
            f.z_ref = -min(altitude, (f.t - start) * 1.0)
            f.vz_ref = -1.0 if f.z_ref > -altitude else 0.0
            return f.hover_law()
        self.run(altitude + 2.0, climb)
        assert abs(self.p[2] + altitude) < 0.1 and abs(self.v[2]) < 0.1


def closed_loop_rate_model(Kp, Ki, Kd, fc):
    """Roll-rate loop: airframe plant and rotor lag, PX4's PID with D on the measurement."""
    s = control.tf("s")
    P = control.tf(AF.plants["roll"]) * (1 / (AF.rotor_tau * s + 1))
    N = 2 * math.pi * fc
    C = Kp + Ki / s
    D = Kd * s * N / (s + N)
    return control.minreal(P * C / (1 + P * (C + D)), verbose=False)


# ----------------------------------------------------------------------------------------
# parameters, commands, streams (one idle mock)
# ----------------------------------------------------------------------------------------
def test_parameter_list_count_names_types(idle):
    _, c = idle
    c.conn.mav.param_request_list_send(c.conn.target_system, 1)
    got = {}
    end = time.monotonic() + 10
    while time.monotonic() < end:
        m = c.recv(["PARAM_VALUE"], timeout=2)
        if m is None:
            break
        if m.param_id == "_HASH_CHECK":  # first, as PX4 sends it (index 65535, not counted)
            assert not got and m.param_index == 65535 and m.param_type == 5
            continue
        got[m.param_index] = m
        if len(got) == m.param_count:
            break
    count = next(iter(got.values())).param_count
    assert len(got) == count and set(got) == set(range(count))
    names = [got[i].param_id for i in range(count)]
    assert names == sorted(names)
    by = {m.param_id: m for m in got.values()}
    for n in ("MC_ROLLRATE_P", "MC_ROLLRATE_I", "MC_ROLLRATE_D", "MC_ROLLRATE_K", "MC_ROLLRATE_FF",
              "MC_RR_INT_LIM", "MC_PITCHRATE_P", "MC_PR_INT_LIM", "MC_YAWRATE_P", "MC_YR_INT_LIM",
              "IMU_DGYRO_CUTOFF", "COM_OF_LOSS_T", "COM_DISARM_LAND", "MPC_LAND_SPEED", "SIM_SAT"):
        assert by[n].param_type == mavutil.mavlink.MAV_PARAM_TYPE_REAL32
    for n in ("COM_OBL_RC_ACT", "SIM_RATE_INT", "SIM_FAIL_ARM", "MAV_SYS_ID"):
        assert by[n].param_type == mavutil.mavlink.MAV_PARAM_TYPE_INT32
    from mock_fcu.params import decode_value
    assert by["MC_ROLLRATE_P"].param_value == pytest.approx(AF.params["MC_ROLLRATE_P"], rel=1e-6)
    assert decode_value(by["MAV_SYS_ID"].param_value, 6) == 1  # bytewise int32
    assert decode_value(by["SIM_RATE_INT"].param_value, 6) == 1  # ANT-X: clamp integrator
    # read by name and by index
    c.conn.mav.param_request_read_send(c.conn.target_system, 1, b"COM_OF_LOSS_T", -1)
    m = c.wait(["PARAM_VALUE"], lambda m: m.param_id == "COM_OF_LOSS_T")
    assert m.param_value == pytest.approx(1.0) and m.param_index == names.index("COM_OF_LOSS_T")
    c.conn.mav.param_request_read_send(c.conn.target_system, 1, b"", 3)
    assert c.wait(["PARAM_VALUE"], lambda m: m.param_index == 3).param_id == names[3]
    # set an int32 bytewise, echoed as PX4 does
    m = c.param_set("COM_OBL_RC_ACT", 5, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    assert decode_value(m.param_value, 6) == 5
    m = c.param_set("COM_OBL_RC_ACT", 0, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    assert decode_value(m.param_value, 6) == 0


def _raw_param_set(c: Client, name: str, raw: bytes, ptype: int) -> None:
    """PARAM_SET whose param_value bytes are ``raw`` exactly (pymavlink would pack a float)."""
    from pymavlink.generator.mavcrc import x25crc
    msg = c.conn.mav.param_set_encode(c.conn.target_system, 1, name.encode(), 1.0, ptype)
    buf = bytearray(msg.pack(c.conn.mav))
    assert buf[0] == 0xFD and not buf[2] & 1  # MAVLink 2, unsigned
    n = buf[1]
    buf[10:14] = raw
    crc = x25crc(bytes(buf[1:10 + n]))
    crc.accumulate(bytes([msg.crc_extra]))
    buf[10 + n:12 + n] = struct.pack("<H", crc.crc)
    c.conn.write(bytes(buf))


@pytest.mark.parametrize("value", [-5000000, -8388607, -4194305, 2139095041, 2143289343, -1, 7])
def test_int32_param_bytes_survive_both_directions(idle, value):
    """PX4 copies an INT32's 4 bytes: signalling-NaN bit patterns must not be quieted (a float
    round trip would set bit 22, e.g. -5000000 -> -805696)."""
    _, c = idle
    raw = struct.pack("<i", value)
    _raw_param_set(c, "SYS_FAILURE_EN", raw, mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    m = c.wait(["PARAM_VALUE"], lambda m: m.param_id == "SYS_FAILURE_EN")
    assert bytes(m.get_msgbuf())[10:14] == raw
    c.conn.mav.param_request_read_send(c.conn.target_system, 1, b"SYS_FAILURE_EN", -1)
    m = c.wait(["PARAM_VALUE"], lambda m: m.param_id == "SYS_FAILURE_EN")
    assert struct.unpack("<i", bytes(m.get_msgbuf())[10:14])[0] == value
    _raw_param_set(c, "SYS_FAILURE_EN", struct.pack("<i", 0), mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    m = c.wait(["PARAM_VALUE"], lambda m: m.param_id == "SYS_FAILURE_EN")
    assert bytes(m.get_msgbuf())[10:14] == b"\0\0\0\0"


def test_unknown_command_unsupported_and_autopilot_version(idle):
    _, c = idle
    assert c.command(31010) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
    assert c.command(31010, use_int=True) == mavutil.mavlink.MAV_RESULT_UNSUPPORTED
    c.conn.messages.pop("AUTOPILOT_VERSION", None)
    assert c.command(512, 148) == 0  # REQUEST_MESSAGE AUTOPILOT_VERSION
    av = c.conn.messages["AUTOPILOT_VERSION"]  # sent before the ack, as PX4 does
    for bit in (mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2,
                mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET,
                mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                mavutil.mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                1024):  # SET_ACTUATOR_TARGET
        assert av.capabilities & bit
    assert av.flight_sw_version >> 24 == 1 and (av.flight_sw_version >> 16) & 0xFF == 14
    c.conn.messages.pop("AUTOPILOT_VERSION", None)
    assert c.command(520, 1) == 0  # REQUEST_AUTOPILOT_CAPABILITIES
    assert c.conn.messages["AUTOPILOT_VERSION"].capabilities == av.capabilities
    assert c.command(512, 9999) == mavutil.mavlink.MAV_RESULT_DENIED
    assert c.command(511, 0, 1e5) == mavutil.mavlink.MAV_RESULT_FAILED  # HEARTBEAT interval
    hb = c.heartbeat()
    assert (hb.type, hb.autopilot) == (mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4)
    assert hb.custom_mode == HOLD and hb.system_status == mavutil.mavlink.MAV_STATE_STANDBY
    c.conn.mav.mission_request_list_send(c.conn.target_system, 1)
    assert c.wait(["MISSION_COUNT"]).count == 0


def test_offboard_refused_without_setpoint_stream(idle):
    _, c = idle
    assert c.command(176, 1, 6, 0) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert any("Offboard" in t for t in c.texts)
    ts = c.conn.target_system
    c.conn.mav.set_attitude_target_send(0, ts, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0)
    c.drain(2.0)  # older than COM_OF_LOSS_T = 1 s (of vehicle time: a margin for a slowed mock)
    assert c.command(176, 1, 6, 0) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    c.conn.mav.set_attitude_target_send(0, ts, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0)
    assert c.command(176, 1, 6, 0) == 0
    assert c.command(176, 1, 4, 3) == 0  # back to Hold


def test_arming_refused_when_a_preflight_check_fails(idle):
    _, c = idle
    from mock_fcu.params import decode_value
    assert decode_value(c.param_set("SIM_FAIL_ARM", 1, 6).param_value, 6) == 1
    ss = c.wait(["SYS_STATUS"])
    assert not ss.onboard_control_sensors_health & 1          # gyro unhealthy
    assert not ss.onboard_control_sensors_health & (1 << 28)  # PREARM_CHECK
    c.texts.clear()
    assert c.command(400, 1) == mavutil.mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert any(t.startswith("Preflight Fail") and "Gyro" in t for t in c.texts)  # before the ack
    assert not c.heartbeat().base_mode & 128
    c.param_set("SIM_FAIL_ARM", 0, 6)
    ss = c.wait(["SYS_STATUS"])
    assert ss.onboard_control_sensors_health & 1 and ss.onboard_control_sensors_health & (1 << 28)
    assert c.command(400, 1) == 0
    assert c.wait(["HEARTBEAT"], lambda m: m.base_mode & 128 and m.get_srcComponent() == 1)
    assert c.command(400, 0) == 0  # on the ground: disarm allowed


def test_stream_rates_follow_set_message_interval(idle):
    _, c = idle

    def rate(mid, wall=2.0):
        c.conn.recv_match(blocking=False)
        t_ms = []
        end = time.monotonic() + wall
        name = {AQ_ID: "ATTITUDE_QUATERNION", ATT_ID: "ATTITUDE"}[mid]
        while time.monotonic() < end:
            m = c.recv([name], timeout=0.5)
            if m is not None:
                t_ms.append(m.time_boot_ms)
        if len(t_ms) < 2:
            return 0.0, len(t_ms) / wall
        sim = (len(t_ms) - 1) / ((t_ms[-1] - t_ms[0]) / 1000.0)
        return sim, len(t_ms) / wall

    for hz in (20.0, 100.0, 250.0):
        assert c.command(511, AQ_ID, 1e6 / hz) == 0
        sim, wall = rate(AQ_ID, 0.8)
        # the rate in vehicle time is the setting; in wall time it is that times the mock's speed
        # (1 here), which a loaded machine can lower: a wide margin there
        assert sim == pytest.approx(hz, rel=0.2) and 0.5 * hz < wall < 1.2 * hz, (hz, sim, wall)
    assert c.command(511, AQ_ID, -1) == 0  # disabled
    c.drain(0.1)
    assert rate(AQ_ID, 0.4)[1] == 0.0
    assert c.command(511, AQ_ID, 0) == 0  # default: 50 Hz (PX4 onboard)
    assert rate(AQ_ID, 0.8)[0] == pytest.approx(50.0, rel=0.2)
    assert rate(ATT_ID, 0.8)[0] == pytest.approx(100.0, rel=0.2)  # untouched default


def test_ping_timesync_answered_and_seeded_telemetry_noise(idle):
    _, c = idle
    c.conn.mav.ping_send(123456, 77, 0, 0)  # a ping request: answered to the sender
    m = c.wait(["PING"], lambda m: m.seq == 77)
    assert (m.time_usec, m.target_system, m.target_component) == (123456, 255, 190)
    c.conn.mav.timesync_send(0, 987654321)
    m = c.wait(["TIMESYNC"], lambda m: m.ts1 == 987654321)
    hb_ms = c.wait(["ATTITUDE"]).time_boot_ms
    assert abs(m.tc1 / 1e6 - hb_ms) < 1000  # the simulation clock, ns
    # noise on the telemetry only: at rest the gyro reads N(0, airframe noise.gyro)
    assert c.command(511, AQ_ID, 4000) == 0
    c.param_set("SIM_NOISE", 1, 6)
    w = np.array([c.wait(["ATTITUDE_QUATERNION"]).rollspeed for _ in range(400)])
    c.param_set("SIM_NOISE", 0, 6)
    assert c.command(511, AQ_ID, 0) == 0
    print(f"gyro noise std {w.std():.5f} rad/s (airframe: {AF.noise.gyro})")
    assert w.std() == pytest.approx(AF.noise.gyro, rel=0.25) and abs(w.mean()) < 3 * AF.noise.gyro / 10
    c.drain(0.1)
    quiet = [c.wait(["ATTITUDE_QUATERNION"]).rollspeed for _ in range(20)]
    assert quiet == [0.0] * 20  # the truth at rest


def test_protocol_version_frame_is_valid_mavlink2(tmp_path):
    """PROTOCOL_VERSION (id 300) is packed by hand: check its frame and CRC against the
    MAVLink definition (CRC_EXTRA computed by pymavlink's generator from the XML)."""
    import struct

    from pymavlink.generator import mavcrc, mavparse

    from mock_fcu.server import Config, MockFCU
    xml = tmp_path / "pv.xml"
    xml.write_text("""<?xml version="1.0"?><mavlink><version>3</version><messages>
      <message id="300" name="PROTOCOL_VERSION"><description>x</description>
        <field type="uint16_t" name="version">v</field>
        <field type="uint16_t" name="min_version">v</field>
        <field type="uint16_t" name="max_version">v</field>
        <field type="uint8_t[8]" name="spec_version_hash">v</field>
        <field type="uint8_t[8]" name="library_version_hash">v</field>
      </message></messages></mavlink>""")
    crc_extra = mavparse.MAVXML(str(xml), wire_protocol_version=mavparse.PROTOCOL_2_0).message[0].crc_extra
    fcu = MockFCU(Config(api_local_port=0, gcs_local_port=0))
    try:
        frame = fcu._protocol_version_bytes(fcu.api)
    finally:
        fcu.close()
    magic, length, incompat, compat, seq, sysid, compid, mid_lo, mid_hi = struct.unpack("<BBBBBBBHB", frame[:10])
    assert (magic, incompat, compat, sysid, compid) == (0xFD, 0, 0, 1, 1)
    assert mid_lo | (mid_hi << 16) == 300 and len(frame) == 10 + length + 2
    crc = mavcrc.x25crc(frame[1:10 + length])
    crc.accumulate(bytes([crc_extra]))
    assert struct.unpack("<H", frame[-2:])[0] == crc.crc
    payload = frame[10:10 + length] + b"\0" * (22 - length)  # MAVLink 2 trims trailing zeros
    assert struct.unpack("<HHH", payload[:6]) == (200, 100, 200)


# ----------------------------------------------------------------------------------------
# flights (lockstep)
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("mock_and_client", [STRICT_ARGS], indirect=True)
def test_rate_gain_param_set_changes_body_rate_step_response(mock_and_client):
    """OFFBOARD body-rate mode: a roll-rate step before and after PARAM_SET MC_ROLLRATE_P x3,
    each against the closed loop of the airframe plant with PX4's PID at those gains."""
    _, c = mock_and_client
    f = Flight(c)
    f.take_off(2.0)
    Kp0, Ki, Kd = (AF.params[f"MC_ROLLRATE_{k}"] for k in "PID")
    fc = AF.params["IMU_DGYRO_CUTOFF"]
    results = []
    for Kp in (Kp0, 3 * Kp0):
        if Kp != Kp0:
            assert c.param_set("MC_ROLLRATE_P", Kp).param_value == pytest.approx(Kp, rel=1e-6)
        f.run(1.0, lambda f: ("rates", (0.0, 0.0, 0.0), HOVER + 0.25 * (f.p[2] - f.z_ref) + 0.3 * f.v[2]))
        t0 = f.t
        n0 = len(f.log)
        f.run(0.4, lambda f: ("rates", (0.5, 0.0, 0.0), HOVER + 0.25 * (f.p[2] - f.z_ref) + 0.3 * f.v[2]))
        samples = np.array(f.log[n0:])
        t = samples[:, 0] - t0
        model = closed_loop_rate_model(Kp, Ki, Kd, fc)
        _, y = control.step_response(model, T=t)
        y = 0.5 * np.asarray(y).ravel()
        meas = samples[:, 1] - samples[0, 1]
        rms = float(np.sqrt(np.mean((meas - y) ** 2)))
        results.append((Kp, rms, meas, y, t))
        assert rms < 0.05 * 0.5, f"Kp={Kp}: rms {rms:.4f} rad/s vs the model"
        f.run(1.5, Flight.hover_law)  # level again
    (_, _, m1, _, t1), (_, _, m2, _, t2) = results
    # the higher gain tracks faster: time to 63 % of the step and error integral
    rise = [float(t[np.argmax(m >= 0.63 * 0.5)]) for m, t in ((m1, t1), (m2, t2))]
    assert rise[1] < 0.7 * rise[0]
    iae = [float(np.sum(np.abs(0.5 - m))) for m in (m1, m2)]
    print(f"rate step: rms vs model {results[0][1]:.4f} / {results[1][1]:.4f} rad/s, 63 % rise "
          f"{rise[0]:.3f} -> {rise[1]:.3f} s, IAE {iae[0]:.2f} -> {iae[1]:.2f} (Kp x3)")
    assert iae[1] < 0.7 * iae[0]


@pytest.mark.parametrize("mock_and_client", [STRICT_ARGS], indirect=True)
def test_torque_mode_plant_step_matches_transfer_function(mock_and_client):
    """SET_ACTUATOR_CONTROL_TARGET bypasses the rate loop: each axis' rate step response is the
    airframe's G(s) times the rotor lag, to 1 % of the response, in the commanded sense."""
    _, c = mock_and_client
    f = Flight(c)
    f.take_off(2.0)
    f.run(1.0, lambda f: ("rates", (0.0, 0.0, 0.0), HOVER + 0.25 * (f.p[2] - f.z_ref) + 0.3 * f.v[2]))
    u = (0.01, -0.012, 0.03)
    t0 = f.t
    n0 = len(f.log)
    f.run(0.2, lambda f: ("actuator", (*u, HOVER)))
    samples = np.array(f.log[n0:])
    t = samples[:, 0] - t0
    s = control.tf("s")
    lag = 1 / (AF.rotor_tau * s + 1)
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        _, y = control.step_response(control.tf(AF.plants[axis]) * lag, T=t)
        y = u[i] * np.asarray(y).ravel()
        meas = samples[:, 1 + i] - samples[0, 1 + i]
        assert np.sign(meas[-1]) == np.sign(u[i])
        err = float(np.max(np.abs(meas - y))) / abs(y[-1])
        print(f"torque mode {axis}: max error {err:.2e} of the response")
        assert err < 0.01, axis
    f.run(1.5, Flight.hover_law)  # recovers under rate control
    assert abs(euler(f.q)[0]) < 0.05
    # attitude mode (quaternion + thrust): PX4's attitude P law takes the vehicle there
    roll_d = 0.15
    q_d = [math.cos(roll_d / 2), math.sin(roll_d / 2), 0.0, 0.0]
    ts = c.conn.target_system
    rolls = []

    def attitude_law(fl):
        rolls.append(euler(fl.q)[0])
        return "attitude", q_d, HOVER / math.cos(roll_d) + 0.25 * (fl.p[2] - fl.z_ref) + 0.3 * fl.v[2]
    f.send = (lambda sp, t_ms, send=f.send: c.conn.mav.set_attitude_target_send(
        t_ms, ts, 1, 0b0000111, sp[1], 0, 0, 0, sp[2]) if sp[0] == "attitude" else send(sp, t_ms))
    f.hb = None
    f.run(1.5, attitude_law)
    hb = f.hb  # (a client waiting without answering would stall the lockstep)
    assert hb.custom_mode == OFFBOARD and hb.base_mode & 16  # STABILIZE: attitude offboard
    assert abs(rolls[-1] - roll_d) < 0.01 and max(rolls) < 1.2 * roll_d
    t_63 = next(i for i, r in enumerate(rolls) if r >= 0.63 * roll_d) * 0.004
    print(f"attitude mode: 63 % of a {roll_d} rad roll step in {t_63:.3f} s, final {rolls[-1]:.4f} rad")
    assert t_63 < 0.5


@pytest.mark.parametrize("mock_and_client", [FLIGHT_ARGS + ("--param", "COM_OBL_RC_ACT=5")],
                         indirect=True)
def test_offboard_loss_failsafe_holds_position(mock_and_client):
    _, c = mock_and_client
    f = Flight(c)
    f.take_off(2.0)
    f.run(0.5, Flight.hover_law)
    t_last = f.last_sp_t
    hit = {}

    def on_text(fl, text):
        if text.startswith("Failsafe activated") and "t" not in hit:
            hit["t"], hit["text"] = fl.t, text
    f.run(2.0, None, until=lambda fl: "t" in hit, on_text=on_text)
    assert "t" in hit and "Hold" in hit["text"]
    delay = hit["t"] - t_last
    assert 1.0 <= delay <= 1.5, delay
    hb = c.heartbeat()
    assert hb.custom_mode == HOLD and hb.system_status == mavutil.mavlink.MAV_STATE_CRITICAL
    p0 = np.array(f.p)
    n0 = len(f.log)
    f.run(3.0)
    pos = np.array([row[4:7] for row in f.log[n0:]])
    drift = float(np.max(np.linalg.norm(pos - p0, axis=1)))
    print(f"offboard loss -> Hold after {delay:.3f} s; max distance in Hold {drift:.4f} m")
    assert drift < 0.3


@pytest.mark.parametrize("mock_and_client", [FLIGHT_ARGS + ("--param", "COM_OBL_RC_ACT=4")],
                         indirect=True)
def test_offboard_loss_lands_and_disarms_landed_state_sequence(mock_and_client):
    _, c = mock_and_client
    f = Flight(c)
    f.take_off(2.0)
    f.run(0.5, Flight.hover_law)
    t_last = f.last_sp_t
    hits = []
    f.run(12.0, None, until=lambda fl: any("Disarmed by landing" in h for _, h in hits),
          on_text=lambda fl, text: hits.append((fl.t, text)))
    fs = next(t for t, h in hits if h.startswith("Failsafe activated") and "Land" in h)
    assert 1.0 <= fs - t_last <= 1.5
    t_disarm = next(t for t, h in hits if "Disarmed by landing" in h)
    assert abs(f.p[2]) < 0.05
    on, air, landing = (mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND, mavutil.mavlink.MAV_LANDED_STATE_IN_AIR,
                        mavutil.mavlink.MAV_LANDED_STATE_LANDING)
    seq = f.landed_states
    assert seq[0] == on and seq[-1] == on
    assert seq.index(air) < seq.index(landing) < len(seq) - 1
    # descent at MPC_LAND_SPEED (0.7 m/s): 2 m in about 2.9 s, then detection and COM_DISARM_LAND
    print(f"offboard loss -> Land after {fs - t_last:.3f} s; disarmed {t_disarm - fs:.2f} s later; "
          f"landed states {seq}")
    # from 2 m: 1 m at MPC_LAND_SPEED 0.7 m/s, the last 1 m (MPC_LAND_ALT3, SIH's range finder)
    # at MPC_LAND_CRWL 0.3 m/s, then the land detector (up to 3 s at the crawl) and COM_DISARM_LAND
    assert 1.0 / 0.7 + 1.0 / 0.3 < t_disarm - fs < 1.0 / 0.7 + 1.0 / 0.3 + 3.0 + 2.0
    hb = c.heartbeat()
    assert not hb.base_mode & 128


def _deterministic_flight(port: int):
    client = Client(port)
    try:
        # a barrier that never times out on a busy machine: every state is answered
        with running_mock(*STRICT_ARGS, api_port=port) as mock:
            client.connect()
            f = Flight(client)
            f.take_off(1.0)
            f.run(0.5, lambda fl: ("rates", (0.3, -0.2, 0.1), HOVER))
            log = np.array(f.log[f.entry:])
        assert mock.stats()["lockstep_timeouts"] == 0
        return log
    finally:
        client.close()


def test_lockstep_runs_are_deterministic():
    """Same seed, same client law, two mocks at once on a busy machine: the lockstep runs are
    identical bit for bit from the first setpoint on, arming and the switch to OFFBOARD
    included (they take effect at barriers; the client sends its commands after its setpoint,
    which ends its turn, so they apply at the next barrier whenever they arrive; answers to
    older states do not release a barrier)."""
    from concurrent.futures import ThreadPoolExecutor

    # two distinct ports picked here (two threads calling free_udp_port at once were handed the
    # same just-released port by the kernel: "Address already in use", seen twice under load)
    ports = set()
    while len(ports) < 2:
        ports.add(free_udp_port())
    with ThreadPoolExecutor(2) as pool:  # two independent mocks at once
        a, b = (f.result() for f in [pool.submit(_deterministic_flight, p) for p in sorted(ports)])
    assert len(a) > 500
    assert a[0, 0] == b[0, 0]  # OFFBOARD entered at the same simulation time
    assert a.shape == b.shape
    assert np.array_equal(a, b), np.max(np.abs(a - b))


@pytest.mark.parametrize("mock_and_client", [STRICT_ARGS], indirect=True)
def test_lockstep_replies_come_with_the_next_state(mock_and_client):
    """In lockstep the mock holds its replies to a turn and sends them in the datagram of the
    next state (PX4's mavlink module sends them in its next cycle in lockstep SITL): the client
    never sees an ack alone, before the first state after its command took effect. Whether it
    read an ack alone or with that state had decided the order of its own next sends."""
    from pymavlink.dialects.v20 import common as m2

    mock, client = mock_and_client
    f = Flight(client)
    f.run(0.2, lambda fl: ("rates", (0.0, 0.0, 0.0), 0.0))  # lockstep from the first setpoint
    sock = client.conn.port
    parser = m2.MAVLink(None)

    def datagram(timeout):
        sock.settimeout(timeout)
        try:
            data = sock.recv(65536)
        except (TimeoutError, OSError):
            return None
        return parser.parse_buffer(data) or []

    state = None
    while state is None:  # the mock now waits at the barrier of this state
        msgs = datagram(5.0)
        assert msgs is not None
        state = next((m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION"), None)
    # a command in this turn: its ack is held while the barrier waits for the setpoint
    client.conn.mav.command_long_send(client.conn.target_system, 1, 511, 0, 147, 1e6, 0, 0, 0, 0, 0)
    assert datagram(0.3) is None  # nothing goes out at the barrier (it waits up to 2 s)
    f.send(("rates", (0.0, 0.0, 0.0), 0.0), state.time_boot_ms)
    msgs = datagram(5.0)
    types = [m.get_type() for m in msgs]
    assert "COMMAND_ACK" in types and "ATTITUDE_QUATERNION" in types, types
    ack = next(m for m in msgs if m.get_type() == "COMMAND_ACK")
    nxt = next(m for m in msgs if m.get_type() == "ATTITUDE_QUATERNION")
    assert (ack.command, ack.result) == (511, 0)
    period_ms = round((f.log[-1][0] - f.log[-2][0]) * 1000)  # the default 50 Hz here
    assert nxt.time_boot_ms == state.time_boot_ms + period_ms  # the very next state
    assert types.index("COMMAND_ACK") < types.index("ATTITUDE_QUATERNION")
    mock.stop()
    assert mock.stats()["lockstep_timeouts"] == 0


@pytest.mark.parametrize("mock_and_client", [STRICT_ARGS], indirect=True)
def test_lockstep_streams_keep_their_grid_between_barriers(mock_and_client):
    """Lockstep steps the physics in batches between telemetry instants: no message may be
    skipped or shifted. ATTITUDE (100 Hz, not a multiple of the 4 ms barrier period) and
    HIGHRES_IMU at 7 ms must come exactly on their grids, ATTITUDE_QUATERNION every 4 ms."""
    mock, client = mock_and_client
    f = Flight(client)
    f.take_off(1.0)
    assert f.command(511, 105, 7000) == 0  # HIGHRES_IMU every 7 ms
    seen = {"ATTITUDE_QUATERNION": [], "ATTITUDE": [], "HIGHRES_IMU": []}
    t0 = f.t
    while f.t < t0 + 1.0:
        m = client.recv(None, timeout=5.0)
        assert m is not None
        ty = m.get_type()
        if ty == "ATTITUDE_QUATERNION":
            f.t = m.time_boot_ms / 1000.0
            f.send(f.hover_law(), m.time_boot_ms)
            seen[ty].append(m.time_boot_ms * 1000)
        elif ty == "ATTITUDE":
            seen[ty].append(m.time_boot_ms * 1000)
        elif ty == "HIGHRES_IMU":
            seen[ty].append(m.time_usec)
        elif ty == "LOCAL_POSITION_NED":
            f.p, f.v = [m.x, m.y, m.z], [m.vx, m.vy, m.vz]
    mock.stop()
    assert mock.stats()["lockstep_timeouts"] == 0
    for ty, period_us in (("ATTITUDE_QUATERNION", 4000), ("ATTITUDE", 10000), ("HIGHRES_IMU", 7000)):
        ts = np.array(seen[ty][1:])  # the first may predate the interval change
        assert len(ts) >= 1e6 / period_us * 0.9, ty
        assert np.all(np.diff(ts) == period_us), ty
        assert np.all(ts % period_us == 0), ty


def test_orphaned_mock_exits_after_its_grace_time(tmp_path):
    """``--parent-pid``: a mock whose parent died (a SIGKILLed ``offboard fly --mock``) keeps
    flying for ``--orphan-grace`` wall seconds, then exits by itself."""
    import subprocess
    import sys

    pidfile = tmp_path / "mock.pid"
    starter = (
        "import os, subprocess, sys\n"
        "p = subprocess.Popen([sys.executable, '-m', 'mock_fcu', '--api-port', '0', '--gcs-port', '0',\n"
        "    '--api-local-port', '0', '--gcs-local-port', '0', '--parent-pid', str(os.getpid()),\n"
        "    '--orphan-grace', '1.0', '--log-level', 'ERROR'], start_new_session=True)\n"
        f"open({str(pidfile)!r}, 'w').write(str(p.pid))\n"
        "import time; time.sleep(1.5)\n"  # the mock runs with its parent alive, then the parent ends
    )
    subprocess.run([sys.executable, "-c", starter], check=True, timeout=30)
    pid = int(pidfile.read_text())
    t0 = time.monotonic()
    alive_after_parent = True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        alive_after_parent = False
    assert alive_after_parent  # it did not die with its parent
    while time.monotonic() - t0 < 25.0:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        os.kill(pid, 9)
        raise AssertionError("orphaned mock still running 25 s after its parent exited")
    gone = time.monotonic() - t0
    print(f"orphaned mock exited {gone:.2f} s after its parent (grace 1.0 s)")
    # the grace counts from the mock's first check in its loop: on a loaded machine starting the
    # mock (imports) took several seconds of the parent's 1.5 s, and 8-10 s were measured
    assert 0.5 <= gone <= 20.0
