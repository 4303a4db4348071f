"""``offboard fly``: fly a flight file against PX4 (UDP / serial) or against the mock FCU.

::

    offboard fly FLIGHT.toml [--mock] [--law hierarchical|geodesic] [--feedforward/--no-feedforward]
                 [--transport pymavlink|mavsdk] [--speed K] [--lockstep] [--saturation S]
                 [--gains FILE] [--url URL] [--seed N] [--logs DIR]

``--mock`` starts the mock FCU (``python -m mock_fcu``) on free loopback ports, with the flight's
``[mock]`` table (airframe, saturation, integrator, noise, seed, speed, lockstep; the options
above override it), flies against it and stops it, also on an error or Ctrl-C. Each flight
gets its own ports and its own log folder, so two can run side by side.

The flight writes ``logs/<flight>-<UTC time>/`` (flight.toml, meta.json, timeseries.csv,
events.log, summary.json) and the CSV export, then prints the summary (yaw overshoot, max |x|,
mean / RMS position error, rotor saturation time) and, as its LAST line, the run folder.

Exit codes: 0 flight completed; 1 aborted (the vehicle was commanded to Hold or Land, see the
log); 2 an error before flying (one line on stderr: a refused flight file, no heartbeat, a
preflight check that failed); 130 interrupted before the flight started.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from offboard.cli import CommandError

__all__ = ["register", "run", "MockFCU", "free_udp_port", "format_summary"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``fly`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    from offboard.flight.config import add_override_arguments, keys_text

    p = subparsers.add_parser(
        "fly",
        help="fly a flight file against PX4 or the mock FCU",
        description="Fly a flight file: connect, preflight checks, arm, OFFBOARD, take off to the start "
        "point, fly the experiment with the thesis's hierarchical or geodesic law, land, disarm. Prints "
        "the summary and, as the last line, the run folder (logs/<flight>-<UTC time>/). Torque mode "
        "(control.setpoint_mode = \"torque\") sends SET_ACTUATOR_CONTROL_TARGET, which PX4 removed in "
        "v1.14: only PX4 <= 1.13, the ANT-X firmware and the mock accept it.",
        epilog=keys_text(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("flight", help="flight file (TOML), e.g. flights/yaw135.toml")
    p.add_argument("--mock", action="store_true",
                   help="start the mock FCU (python -m mock_fcu) on free ports, fly against it, stop it")
    p.add_argument("--logs", default="logs", metavar="DIR", help="parent folder of the run folder (default: logs)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the vehicle's first HEARTBEAT (default: 10)")
    p.add_argument("--landing", choices=("offboard", "command"), default="offboard",
                   help="end of the flight: descend in OFFBOARD with the flight's law (default) or "
                   "command AUTO.LAND")
    p.add_argument("--mock-timeout", type=float, default=20.0, metavar="S", help=argparse.SUPPRESS)
    add_override_arguments(p)
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------------- mock
def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` right now (bound then released).

    Drawn at random from 20000-59999 rather than asked of the kernel (port 0): two flights
    started at the same moment would often be given the same just-released port (seen: the
    second client's bind failed with "Address already in use")."""
    import random

    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(20000, 60000)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class MockFCU:
    """The mock FCU as a child process, started on free ports through its ``--ready-file``.

    Parameters
    ----------
    config : FlightConfig
        Its ``[mock]`` table and airframe are used.
    api_port : int
        Where the mock sends the offboard API link (our ``udpin`` port).
    workdir : path
        Holds the ready file, the mock's output (``mock.log``) and its statistics
        (``mock_stats.json``: CPU, lockstep barriers and timeouts, dropped input), both copied
        into the run's folder at the end.
    extra_args : sequence of str
        More options for ``python -m mock_fcu`` (e.g. ``--lockstep-spin S``).

    The child runs in its own session, so a Ctrl-C in the terminal reaches the client only (which
    then commands Hold / Land through the still running mock).
    """

    def __init__(self, config, api_port: int, workdir: str | Path, extra_args=()):
        self.config = config
        self.extra_args = list(extra_args)
        self.api_port = int(api_port)
        #: where the mock's GCS link sends (a free port nobody listens on: the flight has no GCS;
        #: PX4 SITL's 14550 would mix two flights side by side on one QGroundControl)
        self.gcs_port = free_udp_port()
        self.workdir = Path(workdir)
        self.ready_file = self.workdir / "mock_ready.json"
        self.log_path = self.workdir / "mock.log"
        self.stats_path = self.workdir / "mock_stats.json"
        self.proc: subprocess.Popen | None = None
        self.ready: dict = {}
        self.argv: list[str] = []

    def command(self) -> list[str]:
        """The mock's command line."""
        from offboard.vehicles.airframe import default_airframe_path

        c = self.config
        m = c.mock
        af = c.flight.airframe
        af_path = str(default_airframe_path()) if af == "antx" else af
        argv = [sys.executable, "-m", "mock_fcu", "--api-port", str(self.api_port), "--api-local-port", "0",
                "--gcs-local-port", "0", "--gcs-port", str(self.gcs_port), "--ready-file", str(self.ready_file),
                "--stats-file", str(self.stats_path), "--speed", repr(float(m.speed)),
                "--saturation", repr(float(m.saturation)), "--seed", str(int(m.seed)),
                "--airframe", af_path, "--integrator", m.integrator]
        # what the vehicle does by itself when our setpoints stop (a killed client): the same as
        # the flight's safety.on_breach (COM_OBL_RC_ACT 4 Land, 5 Hold; PX4's default is Position)
        argv += ["--param", f"COM_OBL_RC_ACT={4 if c.safety.on_breach == 'land' else 5}"]
        if m.lockstep:
            # 0.25 s: long enough that a loaded machine never times a barrier out (the default
            # 0.02 s did, making runs differ), short enough that a dead client is noticed.
            argv += ["--lockstep", "--lockstep-timeout", "0.25"]
        # A gains file from `offboard tune` holds PX4 rate-controller parameters: in body-rate
        # mode PX4's rate loop is the inner loop, so the mock starts with them (on a real vehicle
        # they are pushed with `offboard params push GAINS.toml`).
        gains = getattr(c, "gains_path", None)
        if gains:
            from offboard.tuning.gains import read_gains

            for name, value in sorted(read_gains(gains).get("px4", {}).items()):
                argv += ["--param", f"{name}={value!r}"]
        if m.noise:
            argv.append("--noise")
        if c.link.signing_key:
            argv += ["--signing-key", c.link.signing_key]
        # the mock exits (after flying its failsafe) if this process dies without stopping it
        argv += ["--parent-pid", str(os.getpid())]
        return argv + self.extra_args

    def start(self, timeout: float = 20.0) -> dict:
        """Start the mock and wait for its ready file; returns its content (the bound ports).

        Raises
        ------
        CommandError
            The mock exited or did not get ready in time (with the end of its output).
        """
        self.argv = self.command()
        self.workdir.mkdir(parents=True, exist_ok=True)
        try:
            self.ready_file.unlink()
        except FileNotFoundError:
            pass
        out = open(self.log_path, "wb")
        try:
            self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        finally:
            out.close()
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise CommandError(f"the mock FCU exited with code {self.proc.returncode}: {self.tail()}")
            try:
                text = self.ready_file.read_text(encoding="utf-8")
                self.ready = json.loads(text)
                return self.ready
            except (FileNotFoundError, json.JSONDecodeError):
                time.sleep(0.02)
        self.stop()
        raise CommandError(f"the mock FCU did not get ready within {timeout:g} s: {self.tail()}")

    def tail(self, n: int = 3) -> str:
        """The last ``n`` lines of the mock's output, on one line."""
        try:
            lines = self.log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
        except OSError:
            return "(no output)"
        return " | ".join(lines[-n:]) if lines else "(no output)"

    def stop(self, timeout: float = 3.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout`` s; returns the exit code (idempotent)."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            try:
                p.terminate()
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout)
            except ProcessLookupError:
                pass
        return p.returncode


# --------------------------------------------------------------------------------- summary
def _num(v, fmt: str = "%.1f") -> str:
    return "n/a" if v is None else fmt % v


def format_summary(summary: dict, config, transport: str, status: str) -> list[str]:
    """The summary lines printed at the end of a flight."""
    c = config.control
    lines = [f"flight {config.flight.name}: {c.law} law, feedforward {'on' if c.feedforward else 'off'}, "
             f"{c.setpoint_mode}, over {transport}: {status}"]
    steps = summary.get("yaw_steps") or []
    for st in steps:
        lines.append(f"  yaw overshoot      {_num(st.get('overshoot_pct'))} %  (step at t = {st.get('t', 0):g} s)")
    if not steps:
        lines.append("  yaw overshoot      n/a (no yaw step)")
    lines.append(f"  max |x - x_d|      {_num(summary.get('max_abs_x_cm'))} cm  (y {_num(summary.get('max_abs_y_cm'))}, "
                 f"z {_num(summary.get('max_abs_z_cm'))} cm)")
    lines.append(f"  position error     mean {_num(summary.get('pos_err_mean_cm'))} cm, "
                 f"RMS {_num(summary.get('pos_err_rms_cm'))} cm")
    sat_t = summary.get("rotor_saturation_time_s")
    lines.append(f"  rotor saturation   {_num(sat_t, '%.2f')} s, up to {summary.get('max_rotors_saturated', 'n/a')} "
                 f"rotors at once (limit {summary.get('saturation', 'n/a')} T_max, "
                 f"peak {_num(summary.get('max_rotor_thrust_pct'))} %)")
    return lines


# --------------------------------------------------------------------------------- run
def run(args: argparse.Namespace) -> int:
    """Fly ``args.flight``; returns the exit code (see the module docstring)."""

    from offboard.flight.config import FlightFileError, load_flight, overrides_from_args
    from offboard.flight.runner import FlightRunner, run_event_loop
    from offboard.flight.transport import LinkError, make_transport

    overrides = overrides_from_args(args)
    try:
        cfg = load_flight(args.flight, overrides)
    except FlightFileError as exc:
        raise CommandError(" ".join(str(exc).split())) from None
    for w in cfg.warnings:
        print(f"offboard fly: {w}", file=sys.stderr)

    mock = None
    tmp = None
    result = None
    meta: dict = {}
    prev_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):  # outside the flight: make sure the mock is stopped
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        if args.mock:
            port = free_udp_port()
            url = f"udpin://127.0.0.1:{port}"
            tmp = tempfile.mkdtemp(prefix="offboard-mock-")
            mock = MockFCU(cfg, port, tmp)
            ready = mock.start(args.mock_timeout)
            meta["mock_fcu"] = {"argv": mock.argv, "pid": mock.proc.pid, "ready": ready}
        else:
            url = cfg.link.url
        try:
            transport = make_transport(cfg.link.transport, url, cfg.link.target_system, cfg.link.source_system)
        except LinkError as exc:
            raise CommandError(str(exc)) from None
        if cfg.link.signing_key:
            # MAVLink 2 signing (pymavlink only: load_flight refuses a key with MAVSDK v4).
            from offboard.signing import load_key

            transport.setup_signing(load_key(cfg.link.signing_key))
        runner = FlightRunner(cfg, transport, args.logs, mock=bool(args.mock), meta=meta,
                              connect_timeout=args.connect_timeout, landing=args.landing)
        result = run_event_loop(runner.run())
        signal.signal(signal.SIGTERM, on_term)
    finally:
        if mock is not None:
            code = mock.stop()
            run_dir = result.run_dir if result is not None else None
            if run_dir is not None:
                for src in (mock.log_path, mock.stats_path):  # stats: CPU, lockstep timeouts, drops
                    try:
                        shutil.copy(src, Path(run_dir) / src.name)
                    except OSError:
                        pass
            if code not in (None, 0, -signal.SIGTERM) and run_dir is not None:
                print(f"offboard fly: the mock FCU exited with code {code}: {mock.tail()}", file=sys.stderr)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        signal.signal(signal.SIGTERM, prev_term)

    if result.run_dir is None:
        # nothing flew and nothing was logged: one line
        if result.status.startswith("aborted: "):
            print(f"offboard fly: interrupted ({result.status.removeprefix('aborted: ')}) before the flight",
                  file=sys.stderr)
            return 130
        raise CommandError(result.status.removeprefix("error: "))
    from offboard.flight.export import export_csv

    csv_path = None
    try:
        csv_path = export_csv(result.run_dir)
    except Exception as exc:  # the log is there; the CSV can be made later with `offboard export`
        print(f"offboard fly: CSV export failed: {exc}", file=sys.stderr)
    for line in format_summary(result.summary, cfg, cfg.link.transport, result.status):
        print(line)
    if csv_path is not None:
        print(f"  csv                {csv_path}")
    if result.exit_code == 2:
        print(f"offboard fly: error: {result.status.removeprefix('error: ')}", file=sys.stderr)
    print(result.run_dir)
    return result.exit_code
