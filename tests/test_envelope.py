"""The flight client watches the whole envelope and always ends with the true reason (issue 12,
points 2, 4, 6, 11): an in-air disarm, a mode change from a ground station, a dead vehicle, a
signal while the flight is already ending, an exception in the control step, bad options.

Each test flies the real mock FCU (``python -m mock_fcu``, mostly ``--lockstep``) over UDP
with the real client (``offboard fly --url ...``, or :class:`FlightRunner` in this process
where the test must give the flight a value ``offboard check`` refuses).
"""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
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

from mock_fcu.testing import free_udp_port, start_mock
from offboard.flight.runner import VEHICLE_LOST_S, FlightRunner

from _figures import record
from _shared import fly_mock_args, hover_flight, shipped_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]



def mock_args(*extra: str) -> list[str]:
    """What ``offboard fly --mock`` gives the mock, in lockstep."""
    return fly_mock_args("--lockstep", "--lockstep-timeout", "0.25", *extra)


def hover_file(tmp_path: Path, name: str) -> Path:
    return hover_flight(tmp_path, name, 30.0)


def wait_events(logs: Path, needle: str, timeout: float) -> Path:
    """The run folder once its events.log holds ``needle``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        for d in logs.glob("*") if logs.exists() else []:
            ev = d / "events.log"
            if ev.exists() and needle in ev.read_text(encoding="utf-8", errors="replace"):
                return d
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {needle!r} in {logs}")


def read_run(run_dir: Path):
    from offboard.flight.export import read_run as _read

    run = _read(run_dir, load_config=False)
    summary = json.loads((run_dir / "summary.json").read_text())
    events = (run_dir / "events.log").read_text()
    return run, summary, events


class Gcs:
    """A ground station on the mock's GCS link (system 255): sends commands, collects acks."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.vehicle = None

    def command(self, command: int, *params: float, tries: int = 20) -> int | None:
        """COMMAND_LONG until its COMMAND_ACK comes back (the result), at most ``tries`` x 0.25 s."""
        p = list(params) + [0.0] * (7 - len(params))
        rx = mavlink2.MAVLink(None)
        for _ in range(tries):
            self.sock.sendto(self.mav.command_long_encode(1, 1, command, 0, *p).pack(self.mav), self.vehicle)
            t_end = time.monotonic() + 0.25
            while time.monotonic() < t_end:
                try:
                    data = self.sock.recv(65536)
                except socket.timeout:
                    continue
                for m in rx.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_ACK" and m.command == command:
                        return int(m.result)
        return None

    def close(self):
        self.sock.close()


def fly_with_mock(tmp_path: Path, flight: Path, *mock_extra: str, gcs: Gcs | None = None,
                  transport: str = "pymavlink"):
    port = free_udp_port()
    mock = start_mock(*mock_args(*mock_extra), api_port=port, gcs_port=gcs.port if gcs else None)
    if gcs is not None:
        gcs.vehicle = ("127.0.0.1", mock.gcs_local_port)
    logs = tmp_path / "logs"
    client = subprocess.Popen([*OFFBOARD, "fly", str(flight), "--logs", str(logs), "--url", f"udpin://127.0.0.1:{port}",
                               "--transport", transport], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    return mock, client, logs


# ------------------------------------------------------------------------ point 2: in-air disarm, mode
@pytest.mark.slow
@pytest.mark.parametrize("what,transport", [("force_disarm", "pymavlink"), ("hold", "pymavlink"),
                                            ("force_disarm", "mavsdk")])
def test_a_ground_station_ending_the_flight_is_noticed_with_the_true_reason(tmp_path, what, transport):
    """A ground station force-disarms the hovering vehicle (MAV_CMD_COMPONENT_ARM_DISARM 0,
    21196) or switches it to HOLD: the client stops its setpoints within a heartbeat and ends
    with that reason and exit 1, instead of flying its 30 s experiment against a vehicle lying
    on the ground and calling it completed (exit 0, before)."""
    gcs = Gcs()
    mock, client, logs = fly_with_mock(tmp_path, hover_file(tmp_path, what), gcs=gcs, transport=transport)
    try:
        wait_events(logs, " EXPERIMENT ", 60)
        if what == "force_disarm":
            res = gcs.command(400, 0.0, 21196.0)
        else:
            res = gcs.command(176, 1.0, 4.0, 3.0)
        assert res == 0, res
        out, err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            client.kill()
        mock.stop()
        gcs.close()
    run_dir = Path(out.strip().splitlines()[-1])
    run, summary, events = read_run(run_dir)
    print(f"{what} ({transport}): exit {client.returncode}, {summary['status']}")
    assert client.returncode == 1, err[-2000:]
    c = run.columns
    phase = np.asarray(c["phase"]).astype(str)
    exp = phase == "EXPERIMENT"
    if what == "force_disarm":
        assert summary["status"] == "aborted: the vehicle disarmed in flight (Disarmed by external command)"
        assert " ABORT the vehicle disarmed in flight" in events
        ab_phase = "ABORT"
    else:
        assert summary["status"] == "aborted: the vehicle left OFFBOARD (now HOLD)"
        ab_phase = "ABORT_HOLD"
    assert "landed and disarmed by the vehicle" not in events and "flight complete" not in events
    # noticed within a heartbeat period or two (1 Hz) of vehicle time: at most 3 s of the
    # experiment's 30 s flown (the command went out right after EXPERIMENT began)
    t = np.asarray(c["t"], dtype=float)
    assert exp.any() and t[exp][-1] - t[exp][0] < 3.0, t[exp][-1] - t[exp][0]
    # no setpoint after the abort (the flight ends at once: nothing to command, nothing to follow)
    after = np.arange(len(phase)) > np.flatnonzero(exp)[-1]
    assert not (phase[after] == "LAND").any() and np.all(np.isnan(np.asarray(c["p_d"], dtype=float)[after]))
    assert f" {ab_phase} " in events
    if what == "force_disarm":  # docs/reliability.md, section 6: how much of the experiment was flown
        record("envelope_disarm_experiment_s", t[exp][-1] - t[exp][0], unit="s")
        record("envelope_disarm_exit", client.returncode)
    else:
        record("envelope_hold_exit", client.returncode)


# ------------------------------------------------------------------------ point 4: a dead vehicle, signals
@pytest.mark.slow
def test_a_dead_vehicle_ends_the_flight_after_a_bounded_wait(tmp_path):
    """kill -9 of the mock mid-flight: stale telemetry, ABORT_LAND, LAND tried and not
    acknowledged, then given up once no heartbeat came for VEHICLE_LOST_S (10 s): exit 1 with
    summary.json saying so (before: "LAND not accepted" every 2 s, for ever)."""
    mock, client, logs = fly_with_mock(tmp_path, hover_file(tmp_path, "dead"))
    try:
        wait_events(logs, " EXPERIMENT ", 60)
        time.sleep(0.5)
        mock.proc.kill()
        t_kill = time.monotonic()
        out, err = client.communicate(timeout=VEHICLE_LOST_S + 40)
        took = time.monotonic() - t_kill
    finally:
        if client.poll() is None:
            client.kill()
        mock.stop()
    run_dir = Path(out.strip().splitlines()[-1])
    _, summary, events = read_run(run_dir)
    tries = events.count("LAND not accepted (try ")
    print(f"dead vehicle: ended {took:.1f} s after the kill, {tries} LAND tries; {summary['status']}")
    assert client.returncode == 1, err[-2000:]
    assert summary["status"].startswith("aborted: stale telemetry")
    assert "; vehicle lost: no heartbeat for " in summary["status"]
    assert summary["vehicle_lost"].startswith("vehicle lost: no heartbeat for ")
    assert " LOST vehicle lost: no heartbeat for " in events
    assert 1 <= tries <= 10
    # the last heartbeat came at most 1 s before the kill; given up 10 s after it, plus one
    # LAND try (3 x 0.5 s): a wide margin for a loaded machine
    assert VEHICLE_LOST_S - 1.5 < took < VEHICLE_LOST_S + 15.0, took
    # docs/reliability.md, section 6
    record("envelope_dead_ended_s", took, unit="s")
    record("envelope_dead_land_tries", tries)
    record("envelope_dead_no_heartbeat_s",
           float(re.search(r"no heartbeat for ([0-9.]+) s", summary["vehicle_lost"]).group(1)), unit="s")


@pytest.mark.slow
def test_sigterm_while_the_client_retries_land_ends_the_flight_at_once(tmp_path):
    """The first SIGTERM while the client is commanding LAND to a dead vehicle is logged and
    ends the flight within one command try (before: ignored, not logged, no summary until a
    second signal)."""
    mock, client, logs = fly_with_mock(tmp_path, hover_file(tmp_path, "term"))
    try:
        run_dir = wait_events(logs, " EXPERIMENT ", 60)
        time.sleep(0.3)
        mock.proc.kill()
        wait_events(logs, "LAND not accepted (try 1)", 20)
        client.send_signal(signal.SIGTERM)
        t_sig = time.monotonic()
        out, err = client.communicate(timeout=30)
        took = time.monotonic() - t_sig
    finally:
        if client.poll() is None:
            client.kill()
        mock.stop()
    _, summary, events = read_run(run_dir)
    print(f"SIGTERM during the LAND retries: ended {took:.2f} s after it; {summary['status']}")
    assert client.returncode == 1, err[-2000:]
    assert " INTERRUPT SIGTERM: ending now (the flight was already ending)" in events
    assert summary["status"].startswith("aborted: stale telemetry")
    # one LAND try in progress (3 x 0.5 s) at most, far below the 10 s after which the
    # client gives a lost vehicle up by itself
    assert took < 4.0, took
    assert out.strip().splitlines()[-1] == str(run_dir)
    record("envelope_sigterm_ended_s", took, unit="s")  # docs/reliability.md, section 6


# ------------------------------------------------------------------------ point 6: the control step raises
async def test_an_exception_in_the_control_step_aborts_at_once_with_the_true_reason(tmp_path):
    """control.command_filter.omega_n = 1e-300 (a value a config check may refuse: the runner
    must not depend on it, so the config is built here, past validation): the command filter
    divides by omega_n^2 = 0 at the first take-off step. The flight aborts at that step with
    "control step failed: ZeroDivisionError: ..." and commands LAND (safety.on_breach), the
    traceback goes to events.log only, exit code 1 (before: every state callback raised into
    the event loop, the setpoints stopped silently, the reason reported was stale telemetry or
    the vehicle leaving OFFBOARD)."""
    from offboard.flight.config import load_flight
    from offboard.flight.transport import make_transport

    cfg = load_flight(shipped_flight("yaw30", tmp_path, "omega"))
    cf = dataclasses.replace(cfg.control.command_filter, omega_n=1e-300)
    cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, command_filter=cf))
    port = free_udp_port()
    mock = start_mock(*mock_args(), api_port=port)
    status = io.StringIO()
    loop = asyncio.get_running_loop()
    errors = []
    loop.set_exception_handler(lambda lp, ctx: errors.append(ctx))
    try:
        runner = FlightRunner(cfg, make_transport("pymavlink", f"udpin://127.0.0.1:{port}"), tmp_path / "logs",
                              status_file=status, handle_signals=False)
        result = await runner.run()
    finally:
        mock.stop()
    text = status.getvalue()
    print(result.status)
    assert result.exit_code == 1
    assert result.status.startswith("aborted: control step failed: ZeroDivisionError: float division by zero at t = ")
    assert result.status.endswith("(TAKEOFF)")
    run, summary, events = read_run(result.run_dir)
    assert summary["status"] == result.status
    assert " ABORT_LAND control step failed: ZeroDivisionError" in events and "LAND accepted" in events
    assert "TRACEBACK" in events and "command_filter.py" in events and "ZeroDivisionError" in events
    assert "Traceback" not in text and "TRACEBACK" not in text  # not on the status stream
    assert not errors, errors  # nothing raised into the event loop
    phase = np.asarray(run.columns["phase"]).astype(str)
    assert (phase == "TAKEOFF").sum() <= 1  # aborted at the first step that failed
    assert np.all(np.isnan(np.asarray(run.columns["p_d"], dtype=float)[phase == "ABORT_LAND"]))
    # docs/reliability.md, section 6: the flight time of the first failing step
    record("envelope_step_fail_t_s", float(re.search(r" at t = ([0-9.]+) s", result.status).group(1)), unit="s")


# ------------------------------------------------------------------------ point 11: options
@pytest.mark.parametrize("value", ["nan", "inf", "-1", "0"])
def test_a_bad_connect_timeout_is_one_line_and_exit_2(tmp_path, value):
    flight = hover_file(tmp_path, "cto")
    p = subprocess.run([*OFFBOARD, "fly", str(flight), "--mock", "--logs", str(tmp_path / "logs"),
                        f"--connect-timeout={value}"], cwd=REPO, capture_output=True, text=True, timeout=30)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert lines[-1].startswith("offboard fly: error: --connect-timeout: expected a finite number of seconds"), p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_stale_mock_folders_are_removed_once_owner_and_mock_are_gone(tmp_path):
    from offboard.commands.fly import MOCK_DIR_PREFIX, clean_stale_mock_dirs

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    d_dead = tmp_path / f"{MOCK_DIR_PREFIX}{dead.pid}-abc"       # owner and mock dead: stale
    d_live = tmp_path / f"{MOCK_DIR_PREFIX}{os.getpid()}-def"    # owner alive: kept
    d_mock = tmp_path / f"{MOCK_DIR_PREFIX}{dead.pid}-ghi"       # owner dead, its mock alive: kept
    d_old = tmp_path / f"{MOCK_DIR_PREFIX}xyz12"                 # old form, mock dead, old: stale
    for d in (d_dead, d_live, d_mock, d_old):
        d.mkdir()
        (d / "mock.log").write_text("x")
    (d_dead / "mock_ready.json").write_text(json.dumps({"pid": dead.pid}))
    (d_mock / "mock_ready.json").write_text(json.dumps({"pid": os.getpid()}))
    (d_old / "mock_ready.json").write_text(json.dumps({"pid": dead.pid}))
    old = time.time() - 3600
    os.utime(d_old, (old, old))
    removed = clean_stale_mock_dirs(tmp_path)
    assert sorted(removed) == sorted([d_dead, d_old])
    assert not d_dead.exists() and not d_old.exists() and d_live.exists() and d_mock.exists()


# ------------------------------------------------------------------------ point 11: degraded real time
@pytest.mark.slow
def test_a_speed_the_mock_does_not_reach_is_warned_about_live_and_recorded(tmp_path):
    """``--speed 100`` (real time x 100, not lockstep; 50 x is nearly held now): the mock cannot run 100 x 1 kHz
    steps per second, its clock falls behind; the client compares the states' vehicle time with
    the wall clock and says so live (REALTIME event) and in summary.json (``realtime``); the
    mock's own figures go to ``mock_realtime`` (before: no word of it, a normal "completed")."""
    path = hover_flight(tmp_path, "fast", 300.0)
    p = subprocess.run([*OFFBOARD, "fly", str(path), "--mock", "--speed", "100", "--logs", str(tmp_path / "logs")],
                       cwd=REPO, capture_output=True, text=True, timeout=180)
    assert "Traceback" not in p.stderr
    run_dir = Path(p.stdout.strip().splitlines()[-1])
    _, summary, events = read_run(run_dir)
    rt = summary["realtime"]
    print(f"--speed 100: exit {p.returncode}, {summary['status']}; vehicle clock {rt.get('speed_mean')} x "
          f"(slowest 2 s window {rt['speed_min']}), {rt['slow_windows']}/{rt['windows']} windows slow; "
          f"mock {summary.get('mock_realtime')}")
    assert p.returncode in (0, 1), p.stderr[-2000:]
    assert rt["speed_expected"] == 100.0 and rt["degraded"] is True
    assert rt["windows"] >= 1 and rt["slow_windows"] >= 1 and rt["speed_min"] < 90.0
    assert " REALTIME the vehicle's clock ran at " in events and " REALTIME " in p.stderr
    assert "real time          DEGRADED" in p.stdout
    assert isinstance(summary.get("mock_realtime"), dict)
    mrt = summary["mock_realtime"]  # docs/reliability.md, section 6
    record("speed100_achieved_x", mrt["speed_achieved"])
    record("speed100_missed_pct", 100.0 * mrt["missed_deadline_frac"], unit="%")
