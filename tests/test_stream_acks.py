"""Each COMMAND_ACK is matched to its own request, also when it comes late or twice (issue 12).

MAVLink's COMMAND_ACK names the command id but no parameter and (for COMMAND_LONG) no
sequence number. The pymavlink link matched the acks of one command id first in, first out,
so an ack that came after its try had timed out (a link slower than the 0.5 s timeout) was
taken by the NEXT request of that id: another message "set", a refusal reported for the wrong
message. Genuine PX4 (main since 01abe35) acks DO_SET_MODE twice, ACCEPTED as mavlink_receiver
receives it, then with the commander's verdict 1-8 ms later (docs/px4_sitl.md), so the second
ack of one mode change could confirm the next one.

The vehicles here: the real mock FCU behind a relay that delays each datagram (offboard.link.netem),
and a small PX4-like responder (HEARTBEAT, COMMAND_ACKs as PX4 sends them, with a delay or
twice) for what the mock does not do. The component under test, the client's transport, is
the real one over UDP.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.testing import free_udp_port, start_mock
from offboard.flight.transport import make_transport
from offboard.flight.transport.base import CommandRejected, Mode
from offboard.link.netem import Faults, Relay

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401 (fixtures)

_ACCEPTED, _TEMPORARILY_REJECTED, _DENIED = 0, 1, 2


class _PX4Like(asyncio.DatagramProtocol):
    """A vehicle (system 1, component 1, autopilot PX4) that answers COMMAND_LONG as PX4 does.

    Parameters
    ----------
    client_port : int
        The link's udpin port (HEARTBEATs at 5 Hz go there).
    ack_delay : float
        Every COMMAND_ACK goes out this long after its command came, s (a slow link).
    interval_results : dict
        SET_MESSAGE_INTERVAL result per message id (default ACCEPTED).
    mode_verdicts : dict
        DO_SET_MODE: the commander's result per (main, sub) mode (or a list: one per request,
        the last one repeated); each DO_SET_MODE is acked
        ACCEPTED at once (mavlink_receiver.cpp) and then with this verdict ``dup_delay`` later
        (Commander.cpp answer_command), as PX4 main does.
    """

    def __init__(self, client_port: int, ack_delay: float = 0.0, interval_results=None, mode_verdicts=None,
                 dup_delay: float = 0.005):
        self.client = ("127.0.0.1", client_port)
        self.ack_delay = ack_delay
        self.interval_results = dict(interval_results or {})
        self.mode_verdicts = dict(mode_verdicts or {})
        self.dup_delay = dup_delay
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.commands = []  # (monotonic time, command, param1, param2, confirmation)
        self.acks = []  # (monotonic time, command, result) as sent
        self.transport = None
        self._hb = None

    def connection_made(self, transport):
        self.transport = transport
        self._heartbeat()

    def _heartbeat(self):
        self._send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 3))
        self._hb = asyncio.get_running_loop().call_later(0.2, self._heartbeat)

    def _send(self, msg):
        if self.transport is not None:
            self.transport.sendto(msg.pack(self.mav), self.client)

    def _ack(self, delay, command, result, sysid, compid):
        def send():
            self.acks.append((time.monotonic(), command, result))
            self._send(self.mav.command_ack_encode(command, result, 0, 0, sysid, compid))
        asyncio.get_running_loop().call_later(delay, send)

    def datagram_received(self, data, addr):
        try:
            msgs = self.parser.parse_buffer(data) or []
        except Exception:
            return
        for m in msgs:
            if m.get_type() != "COMMAND_LONG" or m.target_system != 1:
                continue
            src = (m.get_srcSystem(), m.get_srcComponent())
            self.commands.append((time.monotonic(), m.command, m.param1, m.param2, m.confirmation))
            if m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                self._ack(self.ack_delay, m.command, self.interval_results.get(int(m.param1 + 0.5), _ACCEPTED), *src)
            elif m.command == mavlink2.MAV_CMD_DO_SET_MODE:
                self._ack(self.ack_delay, m.command, _ACCEPTED, *src)
                verdict = self.mode_verdicts.get((int(m.param2), int(m.param3)), _ACCEPTED)
                if isinstance(verdict, list):  # one per request, the last one repeats
                    verdict = verdict.pop(0) if len(verdict) > 1 else verdict[0]
                self._ack(self.ack_delay + self.dup_delay, m.command, verdict, *src)
            else:
                self._ack(self.ack_delay, m.command, _ACCEPTED, *src)

    def close(self):
        if self._hb is not None:
            self._hb.cancel()
        if self.transport is not None:
            self.transport.close()


async def _with_px4_like(transport="pymavlink", **kw):
    port = free_udp_port()
    loop = asyncio.get_running_loop()
    _, vehicle = await loop.create_datagram_endpoint(lambda: _PX4Like(port, **kw), local_addr=("127.0.0.1", 0),
                                                     family=socket.AF_INET)
    link = make_transport(transport, f"udpin://127.0.0.1:{port}")
    await link.connect(5.0)
    link.send_rate_setpoint((0.0, 0.0, 0.0), 0.0, 0)  # MAVSDK's Offboard.start needs one
    return vehicle, link


_TRANSPORTS = pytest.mark.parametrize("transport", ["pymavlink", "mavsdk"])


@_TRANSPORTS
async def test_a_late_ack_does_not_confirm_the_next_request_nor_move_a_refusal(transport):
    """Acks 0.6 s late (over the 0.5 s timeout): the first request is answered by its first
    try's ack while its second try is out; that second try's ack used to be taken by the next
    request (HIGHRES_IMU, which the vehicle DENIES) and reported it as set. Failed before:
    ``{'ATTITUDE': True, 'HIGHRES_IMU': True, 'GPS_RAW_INT': False}`` (the refusal moved on).
    MAVSDK matches acks itself the same way; its link now starts a request only when the
    previous one of the id (also MAVSDK's own, at start-up) can get no more acks."""
    vehicle, link = await _with_px4_like(transport, ack_delay=0.6,
                                         interval_results={mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU: _DENIED})
    try:
        t0 = time.monotonic()
        accepted = await link.request_streams({"ATTITUDE": 0.0, "HIGHRES_IMU": 0.0, "GPS_RAW_INT": 0.0})
        took = time.monotonic() - t0
    finally:
        await link.close()
        vehicle.close()
    print(f"\n{accepted} in {took:.2f} s; report {getattr(link, 'stream_report', None)}; "
          f"late {getattr(link.stats, 'late_acks', None)}, stray {getattr(link.stats, 'stray_acks', None)}")
    for t, text in getattr(link, "ack_log", ()):
        print(f"  {t - t0:6.3f} {text}")
    assert accepted == {"ATTITUDE": True, "HIGHRES_IMU": False, "GPS_RAW_INT": True}
    assert link.stream_report == {"ATTITUDE": "ACCEPTED", "HIGHRES_IMU": "DENIED", "GPS_RAW_INT": "ACCEPTED"}
    # each request's second try was answered after the request had its answer: owed, not taken
    assert link.stats.late_acks >= 2
    # a request goes out only once the acks owed by the one before came: every ack the
    # vehicle sent for message k reached the client before message k+1 was first sent
    firsts = {}
    for t, cmd, p1, _, _ in vehicle.commands:
        firsts.setdefault(int(p1), t)
    order = [mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT]
    for prev, nxt in zip(order, order[1:]):
        tries = [c[0] for c in vehicle.commands if int(c[2]) == prev]
        assert len(tries) >= 2, "the first try of each request timed out (0.6 s > 0.5 s)"
        assert firsts[nxt] >= tries[-1] + 0.6 - 0.05, (prev, nxt)
    # bounded: about one round trip and one timeout per request (3 x 1.1 s), wide margin
    assert took < 8.0


@_TRANSPORTS
async def test_a_second_do_set_mode_ack_does_not_confirm_the_next_mode_change(transport):
    """PX4 acks each DO_SET_MODE twice (ACCEPTED on receipt, then the commander's verdict 5 ms
    later here). A mode change right after another used to take the first one's second ack as
    its own: HOLD, which this vehicle's commander refuses, was reported accepted. Now the second
    ack is owed to the first request, and once the vehicle is known to answer twice the second
    ack is the verdict."""
    vehicle, link = await _with_px4_like(transport, mode_verdicts={(4, 3): _TEMPORARILY_REJECTED})
    try:
        await link.set_mode(Mode.OFFBOARD)
        with pytest.raises(CommandRejected) as exc:
            await link.set_mode(Mode.HOLD)
        await asyncio.sleep(0.05)
    finally:
        await link.close()
        vehicle.close()
    print(f"\n{exc.value}; late {link.stats.late_acks}, stray {link.stats.stray_acks}")
    for _, text in link.ack_log:
        print(f"  {text}")
    assert exc.value.result == _TEMPORARILY_REJECTED
    assert "set mode HOLD" in str(exc.value)
    modes = [c for c in vehicle.commands if c[1] == mavlink2.MAV_CMD_DO_SET_MODE]
    assert len(modes) == 2  # one try each: nothing timed out
    # the OFFBOARD request's second ack was taken as owed, not by HOLD; HOLD's is its verdict
    assert link.stats.second_acks == 2
    if transport == "pymavlink":  # (MAVSDK's own start-up commands add late acks on its link)
        assert link.stats.late_acks == 0 and link.stats.stray_acks == 0
    assert any("set mode HOLD: second ack TEMPORARILY_REJECTED (the first said ACCEPTED)" in t
               for _, t in link.ack_log)


@_TRANSPORTS
async def test_a_refused_mode_change_on_a_double_acking_px4_is_reported_refused(transport):
    """Once the link has seen the vehicle answer DO_SET_MODE twice, a mode change whose first
    ack says ACCEPTED (mavlink_receiver) and whose second says TEMPORARILY_REJECTED (the
    commander) is refused; an accepted one still returns after its second ack, within 0.2 s.
    Failed before: the second HOLD was reported accepted."""
    vehicle, link = await _with_px4_like(transport, mode_verdicts={(4, 3): [_ACCEPTED, _TEMPORARILY_REJECTED]})
    try:
        await link.set_mode(Mode.HOLD)
        await asyncio.sleep(0.1)  # its second ack came: learned
        t0 = time.monotonic()
        await link.set_mode(Mode.OFFBOARD)
        took = time.monotonic() - t0
        await asyncio.sleep(0.1)
        with pytest.raises(CommandRejected) as exc:
            await link.set_mode(Mode.HOLD)
    finally:
        await link.close()
        vehicle.close()
    assert exc.value.result == _TEMPORARILY_REJECTED
    assert took < 0.2, took
    assert link.stats.second_acks == 3
    if transport == "pymavlink":
        assert link.stats.late_acks == link.stats.stray_acks == 0


@_TRANSPORTS
async def test_stream_setup_over_a_slow_link_reports_each_messages_own_answer(transport):
    """The real mock FCU behind a relay that delays every datagram 0.28 s each way (a round
    trip of 0.56 s, over the 0.5 s timeout). The mock refuses RAW_IMU (FAILED: no such
    stream) and accepts the others. Failed before: the FAILED was reported for the message
    after RAW_IMU, and RAW_IMU was "set" by the previous request's late ACCEPTED."""
    port = free_udp_port()
    relay = Relay(client=("127.0.0.1", port), up=Faults(delay=0.28, keep_order=True),
                  down=Faults(delay=0.28, keep_order=True), seed=1)
    relay.start_thread()
    mock = start_mock(api_port=relay.vehicle_side_port)
    link = make_transport(transport, f"udpin://127.0.0.1:{port}")
    try:
        await link.connect(10.0)
        t0 = time.monotonic()
        asked = {"ATTITUDE": 0.0, "RAW_IMU": 0.0, "HIGHRES_IMU": 0.0, "GPS_RAW_INT": 0.0}
        accepted = await link.request_streams(asked)
        took = time.monotonic() - t0
    finally:
        await link.close()
        mock.stop()
        relay.close()
    print(f"\n{transport}: {accepted} in {took:.2f} s; {getattr(link, 'stream_report', None)}; "
          f"late {getattr(link.stats, 'late_acks', None)}")
    assert accepted == {"ATTITUDE": True, "RAW_IMU": False, "HIGHRES_IMU": True, "GPS_RAW_INT": True}
    assert link.stream_report["RAW_IMU"] == "FAILED"
    assert all(link.stream_report[n] == "ACCEPTED" for n in ("ATTITUDE", "HIGHRES_IMU", "GPS_RAW_INT"))
    assert took < 12.0


# ------------------------------------------------------------------ genuine PX4 SITL

#: what the flight runner asks for in preflight at 250 Hz (FlightRunner._preflight)
_RUNNER_STREAMS = {**{n: 0.0 for n in ("ATTITUDE", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "ODOMETRY", "VFR_HUD",
                                       "ALTITUDE", "ATTITUDE_TARGET", "TIMESYNC", "GPS_RAW_INT")},
                   "ATTITUDE_QUATERNION": 250.0, "LOCAL_POSITION_NED": 250.0,
                   "SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 10.0, "ACTUATOR_OUTPUT_STATUS": 250.0}


@px4_tier
async def test_px4_sitl_answers_each_stream_request_once_and_each_mode_change_twice(px4_dir, px4_instance, tmp_path):
    """Genuine PX4 SITL: every SET_MESSAGE_INTERVAL of the runner's set-up gets one ack, in
    its own try (nothing late, nothing stray); each DO_SET_MODE gets two (mavlink_receiver's
    ACCEPTED, then the commander's verdict): the first mode change's second ack is taken as
    owed, and from then on a mode the commander refuses (main mode 99: "Unsupported main
    mode") is reported TEMPORARILY_REJECTED although its first ack says ACCEPTED."""
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        link = make_transport("pymavlink", px4.url, target_system=px4.target_system)
        acks = []  # (monotonic time, command, result) of every COMMAND_ACK the link got
        on_ack = link._handlers[mavlink2.MAVLINK_MSG_ID_COMMAND_ACK]

        def record(m, t_rx):
            acks.append((time.monotonic(), int(m.command), int(m.result)))
            on_ack(m, t_rx)

        link._handlers[mavlink2.MAVLINK_MSG_ID_COMMAND_ACK] = record
        try:
            await link.connect(30.0)
            t0 = time.monotonic()
            accepted = await link.request_streams(dict(_RUNNER_STREAMS))
            t_streams = time.monotonic() - t0
            n_set = sum(1 for a in acks if a[1] == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL)
            modes = []
            for mode in (Mode.HOLD, Mode.OFFBOARD, Mode.HOLD):
                t1 = time.monotonic()
                await link.set_mode(mode)
                modes.append(time.monotonic() - t1)
                await asyncio.sleep(0.1)
            unsupported = await link.command_long(mavlink2.MAV_CMD_DO_SET_MODE, (1.0, 99.0, 0.0), "set mode 99")
            await asyncio.sleep(0.3)
        finally:
            await link.close()
    mode_acks = [a for a in acks if a[1] == mavlink2.MAV_CMD_DO_SET_MODE]
    gaps = [round((b[0] - a[0]) * 1e3, 1) for a, b in zip(mode_acks[::2], mode_acks[1::2])]
    print(f"\nstreams: {t_streams:.3f} s, {n_set} SET_MESSAGE_INTERVAL acks for {len(_RUNNER_STREAMS)} requests, "
          f"{link.stats.command_retries} retries; {link.stream_report_text()}")
    print(f"mode changes {[round(x * 1e3, 1) for x in modes]} ms; DO_SET_MODE acks "
          f"{[(round((a[0] - t0), 3), a[2]) for a in mode_acks]}; pairs {gaps} ms apart; 99 -> {unsupported}")
    print(f"late {link.stats.late_acks}, second {link.stats.second_acks}, stray {link.stats.stray_acks}")
    for t, text in link.ack_log:
        print(f"  {t - t0:7.3f} {text}")
    assert n_set == len(_RUNNER_STREAMS) and link.stats.command_retries == 0
    assert all(accepted[n] for n in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SYS_STATUS",
                                     "EXTENDED_SYS_STATE", "ACTUATOR_OUTPUT_STATUS")), accepted
    assert len(mode_acks) == 8  # two per DO_SET_MODE
    assert [a[2] for a in mode_acks[-2:]] == [_ACCEPTED, _TEMPORARILY_REJECTED]
    assert unsupported == _TEMPORARILY_REJECTED
    assert link.stats.second_acks == 4 and link.stats.late_acks == link.stats.stray_acks == 0
    # once known, the verdict is waited for, and it came within a few ms (not the 0.2 s window)
    assert max(modes[1:]) < 0.1, modes


@px4_tier
async def test_px4_sitl_mavsdk_link_takes_the_commanders_verdict(px4_dir, px4_instance, tmp_path):
    """The MAVSDK link against PX4 SITL: the runner's stream set-up all ACCEPTED, nothing late
    or stray; mode changes answered twice (MAVSDK takes the first ACCEPTED; the link then
    waits for the second, the commander's); main mode 99 is refused by the commander although
    MAVSDK reports success from the first ack."""
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        link = make_transport("mavsdk", px4.url, target_system=px4.target_system)
        try:
            await link.connect(30.0)
            t0 = time.monotonic()
            accepted = await link.request_streams(dict(_RUNNER_STREAMS))
            t_streams = time.monotonic() - t0
            link.send_rate_setpoint((0.0, 0.0, 0.0), 0.0, 0)
            modes = []
            for mode in (Mode.HOLD, Mode.OFFBOARD, Mode.HOLD):
                t1 = time.monotonic()
                await link.set_mode(mode)
                modes.append(time.monotonic() - t1)
                await asyncio.sleep(0.1)
            with pytest.raises(CommandRejected) as exc:
                await link._command_long(mavlink2.MAV_CMD_DO_SET_MODE, (1.0, 99.0, 0.0), "set mode 99")
            await asyncio.sleep(0.3)
        finally:
            await link.close()
    print(f"\nstreams {t_streams:.3f} s: {link.stream_report_text()}")
    print(f"modes {[round(x * 1e3, 1) for x in modes]} ms; 99: {exc.value}; late {link.stats.late_acks}, "
          f"second {link.stats.second_acks}, stray {link.stats.stray_acks}")
    for t, text in link.ack_log:
        print(f"  {t - t0:7.3f} {text}")
    assert all(accepted.values()), link.stream_report
    assert exc.value.result == _TEMPORARILY_REJECTED
    assert link.stats.second_acks == 4
    assert max(modes[1:]) < 0.3, modes
