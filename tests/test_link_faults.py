"""The yaw-step flight of section 6.2.4 over a bad link (offboard.link.netem.Relay between the
mock FCU and ``offboard fly``), against the same flight over a clean relay.

Faults (both directions): 10 % loss, 20 ms +- 10 ms delay (uniform), 1 % duplicates. The
flight must complete with a position error (Eq. (6.2), RMS over the experiment) within twice
the clean run's, or else the client must have failed safe as the flight file says
(``safety.on_breach`` / stale telemetry -> Land). The 2 s cut and the mock's offboard-loss
failsafe are tested in tests/test_netem.py
(``test_mock_behind_the_relay_10_percent_loss_then_a_cut_triggers_the_offboard_failsafe``).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mock_fcu.testing import free_udp_port, start_mock
from offboard.link.netem import Faults, Relay

from _figures import record
from _shared import fly_mock_args, shipped_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]
#: the issue's faults (both directions). "fifo": the delay varies but the order is kept (a radio / serial link,
#: netem with a rate limit); "reorder": each datagram delayed independently, so datagrams
#: 4 ms apart (250 Hz) overtake each other
BAD_LINKS = {
    "fifo": Faults(drop=0.10, delay=0.020, jitter=0.010, duplicate=0.01, keep_order=True),
    "reorder": Faults(drop=0.10, delay=0.020, jitter=0.010, duplicate=0.01),
}


def mock_args() -> list[str]:
    """What ``offboard fly --mock`` gives the mock for yaw30."""
    return fly_mock_args()


def events_of(run_dir: Path) -> list[str]:
    """The event kinds of a run's events.log, in order."""
    return [ln.split()[2] for ln in (run_dir / "events.log").read_text().splitlines() if len(ln.split()) > 2]


def fly_side_by_side(tmp_path: Path, links: dict[str, Faults], results: dict) -> None:
    """Fly flights/yaw30.toml once per link of ``links``, side by side, each through its own
    relay to its own mock (real time); ``results[name]`` = (exit code, run folder or None,
    stderr, the relay's stats)."""
    runs = {}
    try:
        for name, faults in links.items():
            port = free_udp_port()
            relay = Relay(client=("127.0.0.1", port), faults=faults, seed=11)
            relay.start_thread()
            runs[name] = (relay, None, None)
            mock = start_mock(*mock_args(), api_port=relay.vehicle_side_port)
            runs[name] = (relay, mock, None)
            logs = tmp_path / f"logs_{name}"
            # flights/yaw30.toml with a 1 s stale-telemetry timeout (10 % loss alone makes a
            # 0.25 s gap at 250 Hz telemetry a (0.1)^62 event)
            flight = shipped_flight("yaw30", tmp_path, f"yaw30_{name}")
            cmd = [*OFFBOARD, "fly", str(flight), "--logs", str(logs),
                   "--url", f"udpin://127.0.0.1:{port}"]
            proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            runs[name] = (relay, mock, proc)
        for name, (relay, mock, proc) in runs.items():
            out, err = proc.communicate(timeout=120)
            lines = out.strip().splitlines()
            run_dir = Path(lines[-1]) if lines and Path(lines[-1]).is_dir() else None
            results[name] = (proc.returncode, run_dir, err, relay.stats)
    finally:
        for name, (relay, mock, proc) in runs.items():
            if proc is not None and proc.poll() is None:
                proc.kill()
            if mock is not None:
                mock.stop()
            relay.close()


def peak_tilt_deg(run_dir: Path) -> float | None:
    """The largest tilt of a run's logged attitude, deg (the angle between the body z axis and
    the vertical, cos = 1 - 2 (qx^2 + qy^2) / |q|^2, as the client's safety.max_tilt_deg check in
    offboard/flight/runner.py); None for a run with no finite attitude row (or an empty log)."""
    from offboard.flight.export import RunError, read_timeseries

    try:
        _, cols, _ = read_timeseries(run_dir / "timeseries.csv")
    except RunError:
        return None
    q = np.column_stack([np.asarray(cols[k], dtype=float) for k in ("qw", "qx", "qy", "qz")])
    q = q[np.all(np.isfinite(q), axis=1)]
    n2 = np.sum(q * q, axis=1)
    q, n2 = q[n2 > 0], n2[n2 > 0]
    if not q.size:
        return None
    cos_tilt = np.clip(1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2) / n2, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos_tilt.min())))


@pytest.mark.slow
def test_yaw_step_over_loss_delay_and_duplicates_within_twice_the_clean_error(tmp_path):
    # the clean reference flies alone, then the two bad links side by side: with all three at once
    # on 2 loaded cores the clean client ran its 250 Hz loop at ~150 Hz and its own step tilted
    # the vehicle past 70 deg (71.7 deg, aborted; 58 deg when it keeps up)
    results = {}
    fly_side_by_side(tmp_path, {"clean": Faults()}, results)
    fly_side_by_side(tmp_path, BAD_LINKS, results)
    rc_c, dir_c, err_c, _ = results["clean"]
    assert rc_c == 0 and dir_c is not None, err_c
    clean = json.loads((dir_c / "summary.json").read_text())
    print(f"\nclean: position error RMS {clean['pos_err_rms_cm']:.2f} cm, yaw overshoot "
          f"{clean['yaw_overshoot_pct']:.1f} %")
    tilt_clean = peak_tilt_deg(dir_c)
    record("linkfault_clean_pos_rms_cm", clean["pos_err_rms_cm"], unit="cm")
    record("linkfault_clean_yaw_overshoot_pct", clean["yaw_overshoot_pct"], unit="%")
    record("linkfault_clean_peak_tilt_deg", tilt_clean, unit="deg")
    for name in BAD_LINKS:
        rc_b, dir_b, err_b, st = results[name]
        assert dir_b is not None, err_b
        status = json.loads((dir_b / "summary.json").read_text())["status"]
        print(f"{name}: exit {rc_b} ({status}); relay down {st.down.dropped}/{st.down.received} dropped "
              f"({st.down.dropped / st.down.received:.3f}), {st.down.duplicated} duplicated, "
              f"{st.down.reordered} reordered; up {st.up.dropped}/{st.up.received} "
              f"({st.up.dropped / st.up.received:.3f}), {st.up.duplicated} duplicated")
        # the faults were really applied, at their rates (binomial 4 sigma). A flight refused
        # before arming sends little upstream (heartbeats, commands: 70 datagrams in one run on a
        # heavily loaded machine), hence the low floor on the count
        for n, k in ((st.down.received, st.down.dropped), (st.up.received, st.up.dropped)):
            assert n > 30 and abs(k / n - 0.10) < 4 * np.sqrt(0.09 / n), (n, k)
        assert st.down.duplicated > 0
        ev = events_of(dir_b)
        summary_b = json.loads((dir_b / "summary.json").read_text())
        rate_b = summary_b.get("state_rate_hz_flown")  # None: refused before its preflight ended
        tilt_b = peak_tilt_deg(dir_b) if "ARMED" in ev else None
        print(f"  preflight state rate {rate_b} of {summary_b.get('state_rate_hz_asked')} Hz; peak tilt {tilt_b} deg")
        if tilt_b is not None:  # both bad links: the document shows the range
            record("linkfault_bad_peak_tilt_deg", tilt_b, unit="deg")
        if name == "fifo":
            record("linkfault_fifo_down_dropped", st.down.dropped)
            record("linkfault_fifo_down_received", st.down.received)
            record("linkfault_fifo_up_dropped", st.up.dropped)
            record("linkfault_fifo_up_received", st.up.received)
            record("linkfault_fifo_down_duplicated", st.down.duplicated)
            record("linkfault_fifo_up_duplicated", st.up.duplicated)
            record("linkfault_fifo_down_loss_pct", 100.0 * st.down.dropped / st.down.received, unit="%")
            record("linkfault_fifo_up_loss_pct", 100.0 * st.up.dropped / st.up.received, unit="%")
            if rate_b is not None:
                record("linkfault_fifo_state_hz", rate_b, unit="Hz")
        else:
            if rate_b is not None:
                record("linkfault_reorder_state_hz", rate_b, unit="Hz")
        if rc_b == 0:
            bad = json.loads((dir_b / "summary.json").read_text())
            print(f"  flown: position error RMS {bad['pos_err_rms_cm']:.2f} cm "
                  f"({bad['pos_err_rms_cm'] / clean['pos_err_rms_cm']:.2f} x clean), yaw overshoot "
                  f"{bad['yaw_overshoot_pct']:.1f} %")
            assert ev[-2:] == ["DISARMED", "CLOSED"]
            assert bad["pos_err_rms_cm"] <= 2.0 * clean["pos_err_rms_cm"]
        else:
            # failed safe by the rules: refused before arming (telemetry below 0.8 x the asked
            # rate), or aborted in flight (safety.max_tilt_deg, stale telemetry, geofence) and
            # landed and disarmed as safety.on_breach = "land" says
            summary = json.loads((dir_b / "summary.json").read_text())
            print(f"  failed safe: {summary['status']}; events {' '.join(ev)}")
            if "ARMED" in ev and "no COMMAND_ACK" in summary["status"]:
                # the OFFBOARD switch's ACKs lost 3 times (~0.7 % at 10 % loss each way): the
                # client disarms on the ground and stops
                assert summary["status"].startswith("error: ") and ev[-2:] == ["FAILED", "CLOSED"]
            elif "ARMED" in ev:
                assert summary["status"].startswith("aborted: ") and "ABORTED" in ev
                assert ev[-2:] == ["DISARMED", "CLOSED"]
            else:
                # refused before flying: the telemetry rate, or an arm command whose ACKs the link
                # lost 3 times (then disarmed in case it went through)
                st_ = summary["status"]
                assert "FAILED" in ev and (st_.startswith("error: state telemetry at ") or (
                    st_.startswith("error: arm: no COMMAND_ACK") and "disarming in case the vehicle armed"
                    in (dir_b / "events.log").read_text())), st_


@pytest.mark.slow
def test_slow_lockstep_flight_is_not_taken_for_a_lost_heartbeat(tmp_path):
    """A lockstep mock behind a relay that delays each datagram by 8 ms runs at about a fifth
    of real time: its 1 Hz HEARTBEAT comes every 3-5 s of wall clock while its states flow.
    The flight must go through (the heartbeat checks count vehicle time too) and repeat the
    clean lockstep flight bit for bit, the relay's delay making no difference to what is flown.

    The flight: yaw30 with 2 s of experiment (the 4 m / 30 deg step at t = 1 s), flown level at
    1 m (the step's 2 m climb left out) after a 2 m/s take-off: 7-8 s of vehicle time, of which the
    delayed run flies each second in 4-5 s of wall clock, the mock busy most of a core at its barrier
    (docs/suite_speed.md; issue 16: 44 s of CPU with the climb, a 1 m/s take-off and 3 m to land from)."""
    path = tmp_path / "slow.toml"
    text = (REPO / "flights" / "yaw30.toml").read_text(encoding="utf-8")
    for a, b in (("duration = 10.0", "duration = 2.0"), ("settle_time = 2.0", "settle_time = 0.5"),
                 ("position = [0.0, 4.0, -3.0]", "position = [0.0, 4.0, -1.0]"),
                 ("takeoff_speed = 1.0", "takeoff_speed = 2.0"), ('name = "yaw30"', 'name = "slow"')):
        assert a in text
        text = text.replace(a, b)
    path.write_text(text, encoding="utf-8")
    results = {}
    for name, faults in (("delayed", Faults(delay=0.008, keep_order=True)), ("clean", Faults())):
        port = free_udp_port()
        relay = Relay(client=("127.0.0.1", port), faults=faults, seed=1)
        relay.start_thread()
        mock = start_mock(*mock_args(), "--lockstep", "--lockstep-timeout", "1.0", api_port=relay.vehicle_side_port)
        try:
            proc = subprocess.run([*OFFBOARD, "fly", str(path), "--logs", str(tmp_path / name),
                                   "--url", f"udpin://127.0.0.1:{port}"], cwd=REPO, capture_output=True,
                                  text=True, timeout=300)
        finally:
            mock.stop()
            relay.close()
        assert proc.returncode == 0, proc.stderr[-3000:]
        run_dir = Path(proc.stdout.strip().splitlines()[-1])
        stats = mock.stats()
        results[name] = (run_dir, stats)
    run_dir, stats = results["delayed"]
    print(f"\ndelayed: {stats['realtime_factor']:.2f} x real time, {stats['lockstep_timeouts']} barrier timeouts")
    assert stats["realtime_factor"] < 0.4  # the heartbeat came less often than every 2.5 s of wall clock
    assert "no HEARTBEAT" not in (run_dir / "events.log").read_text()
    summaries = [json.loads((results[n][0] / "summary.json").read_text()) for n in ("delayed", "clean")]
    for k in ("yaw_overshoot_pct", "max_abs_x_cm", "pos_err_rms_cm"):
        assert summaries[0][k] == summaries[1][k], k


@pytest.mark.slow
def test_aborted_flight_that_the_vehicle_does_not_disarm_is_disarmed_by_the_client(tmp_path):
    """A body rate beyond safety.max_rate_deg_s (the yaw step's) ends in Land; the vehicle's
    auto-disarm is off (COM_DISARM_LAND 0), so after resting on the ground for 8 s of vehicle time
    still armed, the client disarms it (not forced) and the log says so: WARNING, then DISARMED."""
    path = tmp_path / "rate.toml"
    text = (REPO / "flights" / "yaw30.toml").read_text(encoding="utf-8")
    for a, b in (("max_rate_deg_s = 900.0", "max_rate_deg_s = 60.0"),
                 ("settle_time = 2.0", "settle_time = 0.5"), ('name = "yaw30"', 'name = "rate"')):
        assert a in text
        text = text.replace(a, b)
    path.write_text(text, encoding="utf-8")
    port = free_udp_port()
    mock = start_mock(*mock_args(), "--param", "COM_DISARM_LAND=0", api_port=port)
    try:
        proc = subprocess.run([*OFFBOARD, "fly", str(path), "--logs", str(tmp_path / "logs"),
                               "--url", f"udpin://127.0.0.1:{port}"], cwd=REPO, capture_output=True,
                              text=True, timeout=120)
    finally:
        mock.stop()
    assert proc.returncode == 1, proc.stderr[-3000:]
    run_dir = Path(proc.stdout.strip().splitlines()[-1])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"].startswith("aborted: body rate ") and "max_rate_deg_s = 60" in summary["status"]
    ev = events_of(run_dir)
    assert ev[-4:] == ["ABORTED", "WARNING", "DISARMED", "CLOSED"], ev
    log = (run_dir / "events.log").read_text()
    assert "on the ground for 8 s but still armed" in log and "disarmed on our command" in log


class ArmAckEater:
    """A UDP proxy on the API link (mock <-> client) that loses every COMMAND_ACK of an arm
    command (MAV_CMD_COMPONENT_ARM_DISARM with param1 = 1) and passes all else: the arm goes
    through, the client never hears so. Records the vehicle's HEARTBEAT armed flags."""

    def __init__(self, client_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.client = ("127.0.0.1", client_port)
        self.vehicle = None
        self.up, self.down = mavlink2.MAVLink(None), mavlink2.MAVLink(None)
        self.arming = False
        self.eaten = 0
        self.t_arm: float | None = None          # time.monotonic() of the first arm command, s
        self.t_disarm_ack: float | None = None   # ... of the first disarm's COMMAND_ACK passed on, s
        self.armed: list[bool] = []  # the vehicle's HEARTBEAT armed flag, in order
        self.texts: list[str] = []   # its STATUSTEXTs
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            if addr == self.client:
                for m in self.up.parse_buffer(data) or []:
                    if m.get_type() == "COMMAND_LONG" and m.command == 400:
                        self.arming = m.param1 == 1.0
                        if self.arming and self.t_arm is None:
                            self.t_arm = time.monotonic()
                if self.vehicle is not None:
                    self.sock.sendto(data, self.vehicle)
                continue
            self.vehicle = addr
            drop = False
            for m in self.down.parse_buffer(data) or []:
                if m.get_type() == "COMMAND_ACK" and m.command == 400 and self.arming:
                    drop = True
                elif m.get_type() == "COMMAND_ACK" and m.command == 400 and self.t_disarm_ack is None \
                        and self.t_arm is not None:
                    self.t_disarm_ack = time.monotonic()
                elif m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1:
                    self.armed.append(bool(m.base_mode & 128))
                elif m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
            if drop:
                self.eaten += 1
            else:
                self.sock.sendto(data, self.client)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.sock.close()


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["pymavlink", "mavsdk"])
def test_arm_whose_acks_are_lost_is_undone(tmp_path, transport):
    """The arm command reaches the vehicle but its ACKs are lost (3 tries of 0.5 s): the client
    cannot know whether the vehicle armed, so it disarms it before it gives up with a clear
    error; nothing is flown and the vehicle ends disarmed well before PX4's own preflight
    auto-disarm (COM_DISARM_PRFLT, 10 s)."""
    port = free_udp_port()
    proxy = ArmAckEater(port)
    mock = start_mock(*mock_args(), api_port=proxy.port)
    try:
        proc = subprocess.run([*OFFBOARD, "fly", str(shipped_flight("yaw30", tmp_path, "noack")), "--logs",
                               str(tmp_path / "logs"),
                               "--url", f"udpin://127.0.0.1:{port}", "--transport", transport], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        t_exit = time.monotonic()
        n_exit = len(proxy.armed)
        while len(proxy.armed) < n_exit + 2 and time.monotonic() - t_exit < 5.0:  # two more heartbeats
            time.sleep(0.05)
    finally:
        proxy.close()
        mock.stop()
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert proc.stderr.strip().splitlines()[-1].startswith("offboard fly: error: arm: no COMMAND_ACK"), proc.stderr
    run_dir = Path(proc.stdout.strip().splitlines()[-1])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"].startswith("error: arm: no COMMAND_ACK") and "3 tries" in summary["status"]
    ev = events_of(run_dir)
    assert "ARMED" not in ev and ev[-2:] == ["FAILED", "CLOSED"], ev
    assert "disarming in case the vehicle armed" in (run_dir / "events.log").read_text()
    assert proxy.eaten >= 3  # one ACK per try
    # the vehicle did arm (the command went through), and was disarmed by the client: the last
    # heartbeats (within 5 s of the client's exit; PX4's own auto-disarm would take 10 s) say so
    assert True in proxy.armed, proxy.armed
    assert proxy.armed[n_exit:] and not any(proxy.armed[n_exit:]), proxy.armed
    assert any(t.startswith("Disarmed by external command") for t in proxy.texts), proxy.texts
    assert proxy.t_arm is not None and proxy.t_disarm_ack is not None
    print(f"disarm acknowledged {proxy.t_disarm_ack - proxy.t_arm:.3f} s after the first arm try")
    record("lostarm_disarm_ack_s", proxy.t_disarm_ack - proxy.t_arm, unit="s")
