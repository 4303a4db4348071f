"""Stream set-up (SET_MESSAGE_INTERVAL) over a lossy uplink, and flights over links that carry
fewer states than asked for (issue 12, point 10).

The SET_MESSAGE_INTERVAL commands all have one command id and MAVLink's COMMAND_ACK carries
no parameter, so an ack cannot say which message it is for. Matched first-in-first-out, a
lost request took the ack of the next one as its own: with 30 % loss on the uplink the state
stream stayed at its default rate and preflight refused with a misleading "state telemetry
at 50 Hz". The pymavlink link now has one request of a kind in flight at a time (the two
state streams go as one group, back to back, retried as a group until each has its ack).
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mock_fcu.testing import free_udp_port, start_mock
from offboard.flight.transport import make_transport
from offboard.link.netem import Faults, Relay

from _figures import record
from _shared import fly_mock_args, hover_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]

#: what the flight runner asks for in preflight at 250 Hz (FlightRunner._preflight)
_STREAMS = {**{n: 0.0 for n in ("ATTITUDE", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "ODOMETRY", "VFR_HUD",
                                 "ALTITUDE", "ATTITUDE_TARGET", "TIMESYNC", "GPS_RAW_INT")},
            "ATTITUDE_QUATERNION": 250.0, "LOCAL_POSITION_NED": 250.0,
            "SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 10.0, "ACTUATOR_OUTPUT_STATUS": 250.0}


async def _setup_over_lossy_uplink(seed: int, transport: str = "pymavlink"):
    port = free_udp_port()
    relay = Relay(client=("127.0.0.1", port), up=Faults(drop=0.3), down=Faults(), seed=seed)
    relay.start_thread()
    mock = start_mock(api_port=relay.vehicle_side_port)
    link = make_transport(transport, f"udpin://127.0.0.1:{port}")
    try:
        await link.connect(10.0)
        accepted = await link.request_streams(dict(_STREAMS))
        # the rate the vehicle now sends, in vehicle time, over 1 s of it
        await asyncio.sleep(0.3)
        s0, n0 = link.latest_state(), link.stats.states
        while link.latest_state() is None or link.latest_state().t - s0.t < 1.0:
            await asyncio.sleep(0.05)
        s1, n1 = link.latest_state(), link.stats.states
        rate = (n1 - n0) / (s1.t - s0.t)
        return accepted, rate, relay.stats.up, link.stats.command_retries
    finally:
        await link.close()
        mock.stop()
        relay.close()


@pytest.mark.parametrize("transport,seed", [("pymavlink", k) for k in range(5)] + [("mavsdk", 0)])
async def test_stream_setup_over_a_lossy_uplink_matches_each_ack_to_its_request(transport, seed):
    """pymavlink: seeds 0 and 1 failed before (a lost request took another's ack). MAVSDK
    matches acks by command id too; its link now also sends one request at a time (these
    seeds did not happen to hit the swap with its former back-to-back pair)."""
    accepted, rate, up, retries = await _setup_over_lossy_uplink(seed, transport)
    print(f"{transport} seed {seed}: uplink {up.dropped}/{up.received} dropped, {retries} retries, "
          f"states at {rate:.1f} Hz, refused: {[n for n, ok in accepted.items() if not ok]}")
    assert up.dropped > 0
    # every request the flight needs answered as accepted (the mock accepts them all; each
    # request has 5 tries: all 5 of one lost is a 0.3^5 = 0.24 % event) ...
    need = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE", "ACTUATOR_OUTPUT_STATUS")
    assert all(accepted[n] for n in need), accepted
    assert sum(accepted.values()) >= len(accepted) - 1, accepted
    # ... and really in force: the state at the rate asked for (the mock's default is 50 Hz)
    assert rate > 0.9 * 250.0, rate
    if transport == "pymavlink":  # docs/reliability.md, section 1
        record("stream_setup_retries", retries)
        record("stream_setup_up_dropped", up.dropped)
        record("stream_setup_up_received", up.received)
        record("stream_setup_state_hz", rate, unit="Hz")




@pytest.mark.slow
def test_a_link_that_carries_fewer_states_is_flown_at_its_rate(tmp_path):
    """50 ms +- 30 ms of delay on each datagram down (datagrams 4 ms apart overtake each other:
    an overtaken, older state is not a new one): about 90 of the 250 states per second are
    fresh. Preflight refused this ("state telemetry at 88 Hz ... 250 Hz asked for"); it now
    flies at the rate the link carries (above the 50 Hz floor), says so in events.log and
    records both rates in summary.json."""
    port = free_udp_port()
    relay = Relay(client=("127.0.0.1", port), down=Faults(delay=0.05, jitter=0.03), up=Faults(), seed=3)
    relay.start_thread()
    mock = start_mock(*fly_mock_args(), api_port=relay.vehicle_side_port)
    path = hover_flight(tmp_path, "slowlink", 3.0)
    try:
        p = subprocess.run([*OFFBOARD, "fly", str(path), "--logs", str(tmp_path / "logs"),
                            "--url", f"udpin://127.0.0.1:{port}"], cwd=REPO, capture_output=True, text=True,
                           timeout=180)
    finally:
        mock.stop()
        relay.close()
    run_dir = Path(p.stdout.strip().splitlines()[-1])
    summary = json.loads((run_dir / "summary.json").read_text())
    events = (run_dir / "events.log").read_text()
    print(f"\nexit {p.returncode}: {summary['status']}; states asked {summary.get('state_rate_hz_asked')} Hz, "
          f"flown {summary.get('state_rate_hz_flown')} Hz")
    assert not summary["status"].startswith("error: state telemetry"), summary["status"]
    assert " ARMED " in events
    assert summary["state_rate_hz_asked"] == 250.0
    assert 50.0 <= summary["state_rate_hz_flown"] < 200.0
    assert " WARNING the link carries states at " in events and "flying at" in events
    if p.returncode == 0:
        assert summary["status"] == "completed"
    else:  # failed safe in the air by the flight's rules (the delay is large), never refused
        assert p.returncode == 1 and summary["status"].startswith("aborted: ")
    record("slowlink_state_hz_flown", summary["state_rate_hz_flown"], unit="Hz")  # docs/reliability.md
    record("slowlink_exit", p.returncode)
    if p.returncode == 0:  # a failed-safe flight has no hover figure to quote
        record("slowlink_pos_rms_cm", summary["pos_err_rms_cm"], unit="cm")
