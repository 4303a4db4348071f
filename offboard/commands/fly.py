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

Exit codes:

- 0 flight completed, log complete;
- 1 aborted (the vehicle was commanded to Hold or Land, disarmed in flight, left OFFBOARD,
  was lost; ``summary.json`` says why);
- 2 an error before flying (one line on stderr: a refused flight file or option, a log folder
  that cannot be written, no heartbeat, a preflight check that failed); nothing was flown;
- 3 flight completed, but its log is incomplete (it could not be written, e.g. a full disk:
  one WARNING line during the flight, ``log_lost_rows`` / ``log_lost_events`` in the summary
  when it could be written). A lab scripting flights wants this apart from 0: the flight
  itself is fine and need not be flown again for safety, but its data are not whole and a
  script that collects results must not take them as such; apart from 1, because nothing
  went wrong in the air;
- 130 interrupted before the flight started.

``--px4-sitl DIR`` starts genuine PX4 SITL with SIH from a PX4 build (``bin/px4``, ``etc/``)
instead, as instance ``--px4-instance N`` (URL ``udpin://0.0.0.0:14540+N``, system N+1) at
``--px4-speed K``, with the flight's airframe mapped to SIH's parameters, its rate gains,
``COM_OBL_RC_ACT`` from ``safety.on_breach`` and each ``--px4-param NAME=VALUE``
(:mod:`offboard.sitl.px4`, docs/px4_sitl.md); ``meta.json`` records it under ``vehicle``
(version, git hash, build folder, instance, speed, the parameters set) and the run folder gets
``px4_console.log``. PX4 dies with this process (PR_SET_PDEATHSIG). The environment variable
PX4_SITL_DIR is *not* read here (a flight against a real vehicle must never start a
simulator by accident); the test tier reads it.

The mock's work folder (ready file, output, statistics) is
``$TMPDIR/offboard-mock-<pid of offboard fly>-XXXX``, removed at the end of the flight; one
left behind by a killed ``offboard fly`` (SIGKILL) is removed by the next ``offboard fly
--mock`` once both its owner and its mock have exited. The mock's output and statistics are
copied into the run folder, and its real-time figures (``missed_deadline_frac``,
``speed_asked``, ``speed_achieved``, ``degraded``) go into ``summary.json`` (``mock_realtime``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

from mock_fcu.launch import MockLauncher, MockStartError
from offboard.cli import CommandError
from offboard.link.linkurl import free_udp_port, reserve_udp_port  # the one free-port policy (re-exported)
from offboard.sitl.process import pid_alive as _pid_alive

__all__ = ["register", "run", "MockFCU", "free_udp_port", "format_summary", "clean_stale_mock_dirs",
           "MOCK_DIR_PREFIX"]

#: prefix of the mock's work folder in the temporary directory (``<prefix><owner pid>-XXXX``)
MOCK_DIR_PREFIX = "offboard-mock-"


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
        "v1.14: only PX4 <= 1.13, the ANT-X firmware and the mock accept it. Exit codes: 0 completed; 1 aborted "
        "(Hold / Land commanded, disarmed in flight, vehicle lost: summary.json says why); 2 an error before "
        "flying; 3 completed but the log is incomplete (e.g. a full disk); 130 interrupted before the flight.",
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
    m = p.add_argument_group("the mock's vehicle (with --mock; a campaign's dispersed vehicle, docs/robustness.md)")
    m.add_argument("--mock-airframe", metavar="FILE",
                   help="the airframe the mock FCU simulates (default: the flight's); the controller keeps flying "
                   "the flight's airframe, as it would a real vehicle it was designed for")
    m.add_argument("--mock-initial-pose", metavar="N,E,YAW_DEG[,ROLL_DEG,PITCH_DEG]",
                   help="where the mock's vehicle rests at boot: m north, m east, heading in deg (default 0,0,0); "
                   "with roll and pitch (at most 30 deg) it rests tilted until it lifts off")
    m.add_argument("--mock-setpoint-link", metavar="LATENCY_S,JITTER_S,LOSS",
                   help="the mock delays our setpoints by LATENCY +- JITTER s of vehicle time and loses a fraction "
                   "LOSS of them, seeded by the flight's seed (mock-fcu --setpoint-link)")
    m.add_argument("--mock-param", action="append", default=[], metavar="NAME=VALUE",
                   help="a mock FCU parameter set at start (repeatable; after the flight's), e.g. SIM_SAT=0.8")
    g = p.add_argument_group("genuine PX4 SITL (SIH), see docs/px4_sitl.md")
    g.add_argument("--px4-sitl", metavar="DIR",
                   help="start genuine PX4 SITL with SIH from DIR (a PX4 build, PX4-Autopilot/build/px4_sitl_default: "
                   "bin/px4 and etc/), configured as the flight's airframe as far as SIH allows, fly against it "
                   "(udpin://0.0.0.0:14540+N, system N+1), stop it; its console goes to the run folder "
                   "(px4_console.log). Not with --mock or --url")
    g.add_argument("--px4-instance", type=int, default=0, metavar="N",
                   help="PX4's instance number -i N (default 0): ports 14540+N / 14550+N, MAV_SYS_ID N+1")
    g.add_argument("--px4-speed", type=float, default=1.0, metavar="K",
                   help="PX4_SIM_SPEED_FACTOR: PX4 runs K x real time (default 1)")
    g.add_argument("--px4-param", action="append", default=[], metavar="NAME=VALUE",
                   help="a PX4 parameter set at start (PX4_PARAM_NAME=VALUE); repeatable; overrides the mapped ones")
    g.add_argument("--px4-keep-ulog", action="store_true",
                   help="let PX4 write its ULog (arming to disarm) and copy it into the run folder (default: "
                   "SDLOG_BACKEND=0, no logger: SDLOG_MODE=-1 does not stop it)")
    g.add_argument("--px4-estimator", choices=("mocap", "gps"), default="mocap",
                   help="what PX4's EKF2 fuses: mocap (default) = a motion-capture system as in the thesis's arena "
                   "(SIH's ground truth with mm noise relayed as external vision by its own process; the truth goes "
                   "to the run folder's truth.csv); gps = SIH's simulated GPS, baro, magnetometer (PX4's default)")
    g.add_argument("--px4-convert-gains", action="store_true",
                   help="convert the flight's rate gains from the ANT-X's normalised torque to PX4's allocator unit "
                   "(x0.63 roll/pitch, x0.45 yaw on the ANT-X) so that the designed rate loop flies (default: pushed "
                   "as they are, a 1.58/2.24x stiffer loop on PX4; see docs/px4_sitl.md)")
    g.add_argument("--px4-timeout", type=float, default=30.0, metavar="S", help=argparse.SUPPRESS)
    add_override_arguments(p)
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------------- mock
class MockFCU(MockLauncher):
    """The mock FCU of a flight as a child process, started on free ports through its
    ``--ready-file`` by the one mock launcher (:class:`mock_fcu.launch.MockLauncher`).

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
        #: where the mock's GCS link sends (a free port nobody listens on: the flight has no GCS;
        #: PX4 SITL's 14550 would mix two flights side by side on one QGroundControl)
        super().__init__(api_port, free_udp_port(), workdir, extra_args=extra_args, ready_name="mock_ready.json",
                         stats_name="mock_stats.json", log_name="mock.log", new_session=True)

    def options(self) -> list[str]:
        """The flight's ``[mock]`` table, airframe, gains and link as the mock's options."""
        c = self.config
        m = c.mock
        af = c.flight.airframe
        # the packaged file (offboard.vehicles.airframe.default_airframe_path), found without
        # importing that module: it loads python-control (issue 16)
        af_path = str(resources.files("offboard.vehicles").joinpath("airframes", "antx.toml")) if af == "antx" else af
        argv = ["--speed", repr(float(m.speed)), "--saturation", repr(float(m.saturation)), "--seed", str(int(m.seed)),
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
            from offboard.flight.config import read_gains_file  # not the tuning stack (issue 17)

            for name, value in sorted(read_gains_file(gains).get("px4", {}).items()):
                argv += ["--param", f"{name}={value!r}"]
        if m.noise:
            argv.append("--noise")
        if c.link.signing_key:
            argv += ["--signing-key", c.link.signing_key]
        if getattr(c.link, "position_source", "px4") == "mocap":
            # the mock plays the motion capture too: its true pose to link.mocap_url
            from offboard.link.linkurl import parse_url

            argv += ["--mocap-out", f"127.0.0.1:{parse_url(c.link.mocap_url).port}"]
        # then --parent-pid (MockLauncher): the mock exits (after flying its failsafe) if this
        # process dies without stopping it
        return argv

    def start(self, timeout: float = 20.0) -> dict:
        """Start the mock and wait for its ready file; returns its content (the bound ports).

        :meth:`launch` then :meth:`wait_ready`: ``offboard fly`` does its own imports between
        the two, while the mock starts (issue 16).

        Raises
        ------
        CommandError
            The mock exited or did not get ready in time (with the end of its output).
        """
        self.launch()
        return self.wait_ready(timeout)

    def wait_ready(self, timeout: float = 20.0) -> dict:
        """:meth:`MockLauncher.wait_ready`, its refusal a :class:`CommandError`."""
        try:
            return super().wait_ready(timeout)
        except MockStartError as exc:
            raise CommandError(str(exc)) from None


def clean_stale_mock_dirs(tmpdir: str | Path | None = None, min_age: float = 60.0) -> list[Path]:
    """Remove the mock work folders that a killed ``offboard fly`` left behind; returns them.

    A folder ``offboard-mock-<pid>-XXXX`` is stale when the ``offboard fly`` of that pid has
    exited and so has its mock (the pid in its ``mock_ready.json``; the mock outlives a
    killed client by its orphan grace and still writes its statistics there). A folder of
    the older form ``offboard-mock-XXXX`` (no owner pid) is stale when its mock has exited
    and it is older than ``min_age`` s.
    """
    root = Path(tmpdir or tempfile.gettempdir())
    removed = []
    try:
        candidates = list(root.glob(MOCK_DIR_PREFIX + "*"))
    except OSError:
        return removed
    now = time.time()
    for d in candidates:
        try:
            if not d.is_dir() or d.is_symlink() or d.stat().st_uid != os.getuid():
                continue
            owner = d.name[len(MOCK_DIR_PREFIX):].split("-", 1)[0]
            mock_pid = None
            try:
                mock_pid = json.loads((d / "mock_ready.json").read_text(encoding="utf-8")).get("pid")
            except (OSError, ValueError, AttributeError):
                pass
            if mock_pid is not None and _pid_alive(mock_pid):
                continue
            if owner.isdigit():
                if _pid_alive(owner):
                    continue
            elif now - d.stat().st_mtime < min_age:
                continue
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
        except OSError:
            continue
    return removed


def _positive_seconds(name: str, value) -> float:
    """A finite, positive number of seconds (at most a day), or a one-line CommandError."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise CommandError(f"{name}: expected a number of seconds, not {value!r}") from None
    if not math.isfinite(v) or v <= 0.0 or v > 86400.0:
        raise CommandError(f"{name}: expected a finite number of seconds in (0, 86400], not {value!r}")
    return v


def _prepare_logs(path, cfg=None) -> Path:
    """The ``--logs`` folder, ready to write in (created if needed), or a one-line CommandError.

    :func:`offboard.flight.log.prepare_log_root` decides (and warns when the free space is less
    than the flight is expected to write: its rate times the settle and experiment time + 30 s
    for take-off and landing)."""
    from offboard.flight.log import LogRootError, estimate_log_bytes, prepare_log_root

    need = None
    if cfg is not None:
        need = estimate_log_bytes(cfg.control.rate_hz, cfg.flight.duration + cfg.flight.settle_time + 30.0)
    try:
        return Path(prepare_log_root(path, need_bytes=need))
    except LogRootError as exc:
        raise CommandError(" ".join(str(exc).split())) from None


def _mock_realtime(stats_path: Path) -> dict | None:
    """The mock's real-time figures from its statistics file (fields may be missing)."""
    try:
        stats = json.loads(Path(stats_path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(stats, dict):
        return None
    out = {}
    for k in ("missed_deadline_frac", "speed_asked", "speed_achieved", "degraded", "realtime_factor",
              "lockstep", "lockstep_timeouts"):
        v = stats.get(k)
        if isinstance(v, bool) or (isinstance(v, (int, float)) and math.isfinite(v)):
            out[k] = v
    return out


# --------------------------------------------------------------------------------- PX4 SITL
def _make_px4(args, cfg):
    """The :class:`offboard.sitl.px4.PX4SITL` of ``--px4-sitl`` for ``cfg`` (not started).

    Its parameters, in this order (later ones win): the airframe mapped to SIH
    (:func:`~offboard.sitl.px4.sih_params`), the flight's rate gains (the airframe's
    ``[params]``, then ``--gains``' ``[px4]`` table) as they are, or converted to PX4's torque
    unit with ``--px4-convert-gains`` (:func:`~offboard.sitl.px4.px4_unit_rate_params`),
    ``COM_OBL_RC_ACT`` from
    ``safety.on_breach`` (4 Land, 5 Hold: what PX4 does when our setpoints stop, as with
    ``--mock``), ``SDLOG_BACKEND = 0`` (no ULog) unless ``--px4-keep-ulog``, and each ``--px4-param``.
    An unknown ``--px4-param`` name (per the build's parameters.json) is refused; a value
    outside PX4's range is flown with a warning.

    The gains' unit: the rate gains (Table 6.2, ``offboard tune``) are torque per rate error in
    the normalised torque of DESIGN.md (the ANT-X's allocation: one unit = 4 d T_h roll / pitch,
    T_h the hover thrust per rotor), the unit of the identified plant. PX4's allocator
    normalises its own effectiveness matrix (T_max based): one unit of PX4's torque setpoint is
    1.58 x (roll / pitch) and 2.24 x (yaw) the ANT-X's on this airframe, so the numbers as given
    make a 1.58 / 2.24 x stiffer rate loop than the one designed; ``--px4-convert-gains`` flies
    the designed loop (the same N m per rad/s as the mock). Why "as given" is the default
    (measured on PX4 SITL, motion capture, yaw135, end error PX4's estimate / SIH's truth): as
    given hierarchical 3.1 / 4.2 cm, geodesic 2.9 / 4.2 cm; converted 5.9 / 7.5 cm and 8.2 / 11.4
    cm: SIH's simulated IMU (noise hard-coded in sih.cpp, 1.4 deg RMS of true attitude jitter in
    hover) needs the stiffer loop to hold within 5 cm, and the px4 tier's figures were taken with
    it; a PX4 user's MC_*RATE_* values are PX4's unit as typed. The chapter-6 comparisons on PX4
    (docs/px4_sitl.md's rigid-body comparison) fly converted gains."""
    from offboard.sitl.px4 import (
        PX4SITL,
        PX4SITLError,
        check_params,
        param_metadata,
        parse_param_arg,
        px4_unit_rate_params,
        rate_params,
        sih_params,
        validate_build_dir,
    )

    if args.mock:
        raise CommandError("--px4-sitl and --mock exclude each other (one vehicle per flight)")
    if getattr(args, "url", None):
        raise CommandError("--px4-sitl and --url exclude each other (PX4 SITL instance N is "
                           "udpin://0.0.0.0:14540+N)")
    try:
        build = validate_build_dir(args.px4_sitl)
        user = dict(parse_param_arg(t) for t in args.px4_param)
    except (PX4SITLError, ValueError) as exc:
        raise CommandError(str(exc)) from None
    meta = param_metadata(build)
    bad = [w for w in check_params(user, meta) if "not a parameter" in w]
    if bad:
        raise CommandError(f"--px4-param {bad[0]} ({build})")
    af = cfg.airframe
    params, notes = sih_params(af)
    gains = None
    if getattr(cfg, "gains_path", None):
        from offboard.tuning.gains import read_gains

        gains = read_gains(cfg.gains_path).get("px4", {})
    raw = not bool(getattr(args, "px4_convert_gains", False))
    params.update(rate_params(af, gains) if raw else px4_unit_rate_params(af, gains))
    params["COM_OBL_RC_ACT"] = 4 if cfg.safety.on_breach == "land" else 5
    if not args.px4_keep_ulog:
        params["SDLOG_BACKEND"] = 0
    params.update(user)
    try:
        px4 = PX4SITL(build, instance=args.px4_instance, speed=args.px4_speed, params=params,
                      keep_ulog=bool(args.px4_keep_ulog), estimator=getattr(args, "px4_estimator", "mocap"))
    except PX4SITLError as exc:
        raise CommandError(str(exc)) from None
    if getattr(cfg.link, "position_source", "px4") == "mocap":
        if px4.estimator != "mocap":
            raise CommandError("link.position_source = \"mocap\" needs --px4-estimator mocap (the "
                               "motion-capture relay)")
        from offboard.link.linkurl import parse_url

        px4.mocap_forward = parse_url(cfg.link.mocap_url).port  # the relay sends the client its poses too
    px4.sih_notes = notes
    px4.gains_unit = ("as given (the ANT-X's normalised torque per rad/s)" if raw else
                      "converted to PX4's torque unit (--px4-convert-gains, px4_unit_rate_params)")
    px4.param_warnings = check_params(params, meta)
    return px4


def _px4_config(cfg, px4):
    """``cfg`` with the link of PX4 SITL instance N (URL udpin://0.0.0.0:14540+N, system N+1),
    so the flight file as flown says what was flown."""
    import dataclasses

    link = dataclasses.replace(cfg.link, url=px4.url, target_system=px4.target_system)
    if link.source_system == link.target_system:
        raise CommandError(f"--px4-instance {px4.instance}: PX4's system id {px4.target_system} equals "
                           f"link.source_system; choose another instance")
    return dataclasses.replace(cfg, link=link)


# --------------------------------------------------------------------------------- summary
def format_summary(summary: dict, config, transport: str, status: str) -> list[str]:
    """The summary lines printed at the end of a flight."""
    from offboard.flight.metrics import summary_lines

    lines = summary_lines(summary, config, transport, status)
    asked, flown = summary.get("state_rate_hz_asked"), summary.get("state_rate_hz_flown")
    if asked and flown and flown < 0.8 * asked:
        lines.append(f"  state rate         {flown:g} Hz flown, {asked:g} Hz asked for (the link carried no more)")
    rt = summary.get("realtime") or {}
    mrt = summary.get("mock_realtime") or {}
    # a lockstep flight (no speed expected) has no real time to keep: the mock's figures are
    # recorded, not warned about
    if rt.get("degraded") or (mrt.get("degraded") and rt.get("speed_expected") is not None):
        parts = []
        if rt.get("speed_mean") is not None and rt.get("speed_expected"):
            parts.append(f"vehicle clock at {rt['speed_mean']:.2f} x real time, {rt['speed_expected']:g} x expected")
        if mrt.get("missed_deadline_frac") is not None:
            parts.append(f"mock missed {100.0 * mrt['missed_deadline_frac']:.2f} % of its physics deadlines")
        if mrt.get("speed_achieved") is not None and mrt.get("speed_asked") is not None:
            parts.append(f"mock speed {mrt['speed_achieved']:.2f} x of {mrt['speed_asked']:g} x asked")
        lines.append(f"  real time          DEGRADED: {'; '.join(parts) or 'see summary.json'}")
    lost_r, lost_e = summary.get("log_lost_rows") or 0, summary.get("log_lost_events") or 0
    if lost_r or lost_e or summary.get("log_write_error"):
        lines.append(f"  log                INCOMPLETE: {lost_r} rows and {lost_e} events lost "
                     f"({summary.get('log_write_error') or 'write error'})")
    return lines


def _export(result) -> Path | None:
    """The run's CSV (:func:`offboard.flight.export.export_csv`), or None: no run folder, or the
    export failed (one line on stderr; the log is there, ``offboard export`` makes it later)."""
    if result is None or result.run_dir is None:
        return None
    from offboard.flight.export import export_csv

    try:
        path = export_csv(result.run_dir)
    except Exception as exc:
        print(f"offboard fly: CSV export failed: {exc}", file=sys.stderr)
        path = None
    _ulog(result)
    return path


def _ulog(result) -> Path | None:
    """``RUN/flight.ulg``, the flight as a PX4 ULog (:func:`offboard.flight.ulog.run_to_ulog`), written
    from the run folder after the flight; None if it failed (one line on stderr, the run folder
    is whole without it)."""
    from offboard.flight.ulog import run_to_ulog

    try:
        path = run_to_ulog(result.run_dir)["path"]
        return None if path is None else Path(path)
    except Exception as exc:
        print(f"offboard fly: ULog export failed: {exc}", file=sys.stderr)
        return None


def _mock_vehicle_args(args: argparse.Namespace) -> list[str]:
    """The mock FCU options of ``--mock-airframe``, ``--mock-initial-pose``, ``--mock-param``,
    ``--mock-setpoint-link``,
    checked before anything starts (one-line :class:`CommandError`); the mock itself refuses an
    airframe file or parameter it cannot use (exit 2, its one line in the error)."""
    af, pose, params = getattr(args, "mock_airframe", None), getattr(args, "mock_initial_pose", None), \
        list(getattr(args, "mock_param", None) or [])
    link = getattr(args, "mock_setpoint_link", None)
    if not (af or pose or params or link):
        return []
    if not args.mock:
        raise CommandError("--mock-airframe / --mock-initial-pose / --mock-setpoint-link / --mock-param: only with "
                           "--mock")
    if link:
        from offboard.link.netem import parse_setpoint_link

        try:
            vals = parse_setpoint_link(link)
        except ValueError as exc:
            raise CommandError(f"--mock-setpoint-link: {exc}") from None
        link_args = ["--setpoint-link=" + ",".join(repr(v) for v in vals)]
    else:
        link_args = []
    out: list[str] = []
    if af:
        if not Path(af).is_file():
            raise CommandError(f"--mock-airframe: {af}: airframe file not found")
        out += ["--airframe", str(Path(af).resolve())]  # after the flight's --airframe: the mock takes the last
    if pose:
        parts = str(pose).split(",")
        try:
            vals = [float(x) for x in parts]
        except ValueError:
            vals = []
        if (len(vals) not in (3, 5) or not all(math.isfinite(v) for v in vals)
                or max(abs(vals[0]), abs(vals[1])) > 1e5 or max((abs(v) for v in vals[3:]), default=0.0) > 30.0):
            raise CommandError(f"--mock-initial-pose: expected N,E,YAW_DEG[,ROLL_DEG,PITCH_DEG] (finite numbers, "
                               f"|N|, |E| <= 1e5 m, |ROLL|, |PITCH| <= 30 deg: mock-fcu --initial-pose), not {pose!r}")
        out.append("--initial-pose=" + ",".join(repr(v) for v in vals))  # one token: "-1,..." is no option
    for item in params:
        name, sep, value = str(item).partition("=")
        try:
            v = float(value)
        except ValueError:
            v = math.nan
        if not sep or not name.strip() or not math.isfinite(v):
            raise CommandError(f"--mock-param: expected NAME=VALUE with a finite number, not {item!r}")
        out += ["--param", f"{name.strip()}={v!r}"]
    return out + link_args


# --------------------------------------------------------------------------------- run
def run(args: argparse.Namespace) -> int:
    """Fly ``args.flight``; returns the exit code (see the module docstring)."""

    from offboard.flight.config import FlightFileError, load_flight, overrides_from_args

    connect_timeout = _positive_seconds("--connect-timeout", args.connect_timeout)
    mock_timeout = _positive_seconds("--mock-timeout", args.mock_timeout)
    mock_vehicle = _mock_vehicle_args(args)  # before anything starts: one line, exit 2
    overrides = overrides_from_args(args)
    try:
        cfg = load_flight(args.flight, overrides)
    except FlightFileError as exc:
        raise CommandError(" ".join(str(exc).split())) from None
    for w in cfg.warnings:
        print(f"offboard fly: {w}", file=sys.stderr)
    logs = _prepare_logs(args.logs, cfg)  # before anything starts: a bad --logs is one line, exit 2

    px4 = None
    if getattr(args, "px4_sitl", None):
        px4 = _make_px4(args, cfg)  # validated before anything starts: one line, exit 2
        cfg = _px4_config(cfg, px4)
    mock = None
    tmp = None
    result = None
    reservation = None  # the udpin port of a --mock flight until its link binds it
    csv_path = None
    meta: dict = {}
    speed = None  # how fast the vehicle's clock must run (set below)
    prev_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):  # outside the flight: make sure the mock is stopped
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        if args.mock:
            clean_stale_mock_dirs()
            # the port stays taken until the link binds it (several flights at once: the suite)
            port, reservation = reserve_udp_port()
            url = f"udpin://127.0.0.1:{port}"
            tmp = tempfile.mkdtemp(prefix=f"{MOCK_DIR_PREFIX}{os.getpid()}-")
            mock = MockFCU(cfg, port, tmp, extra_args=mock_vehicle)
            mock.launch()
        # the flight's own modules are imported while the mock starts (issue 16: the two
        # start-ups overlap instead of adding up)
        from offboard.flight.runner import FlightRunner, run_event_loop
        from offboard.flight.transport import TRANSPORTS, LinkError, make_transport

        if cfg.link.transport in TRANSPORTS:
            import importlib

            importlib.import_module(TRANSPORTS[cfg.link.transport].split(":")[0])
        if mock is not None:
            ready = mock.wait_ready(mock_timeout)
            meta["mock_fcu"] = {"argv": mock.argv, "pid": mock.proc.pid, "ready": ready}
        elif px4 is not None:
            from offboard.sitl.px4 import PX4SITLError

            try:
                vehicle = px4.start(_positive_seconds("--px4-timeout", args.px4_timeout))
            except PX4SITLError as exc:
                raise CommandError(str(exc)) from None
            vehicle["sih_notes"] = px4.sih_notes
            vehicle["rate_gains"] = px4.gains_unit
            vehicle["param_warnings"] = px4.param_warnings
            meta["vehicle"] = vehicle
            for w in vehicle["param_warnings"]:
                print(f"offboard fly: warning: PX4 parameter {w}", file=sys.stderr)
            if vehicle.get("params_not_found"):
                print("offboard fly: warning: PX4 did not know the parameters "
                      f"{', '.join(vehicle['params_not_found'])}", file=sys.stderr)
            url = cfg.link.url
        else:
            url = cfg.link.url
        try:
            transport = make_transport(cfg.link.transport, url, cfg.link.target_system, cfg.link.source_system)
        except LinkError as exc:
            raise CommandError(str(exc)) from None
        if reservation is not None:
            if hasattr(transport, "port_reservation"):  # it binds the port beside the reservation
                transport.port_reservation, reservation = reservation, None
            else:  # MAVSDK binds on its own: release the port right before it does
                reservation.close()
                reservation = None
        if cfg.link.signing_key:
            # MAVLink 2 signing (pymavlink only: load_flight refuses a key with MAVSDK v4).
            from offboard.link.signing import load_key

            transport.setup_signing(load_key(cfg.link.signing_key))
        # how fast the vehicle's clock must run: a vehicle 1 x, a mock its --speed, lockstep: any
        if args.mock:
            speed = None if cfg.mock.lockstep else float(cfg.mock.speed)
        elif px4 is not None:
            speed = px4.speed
        else:
            speed = 1.0
        runner = FlightRunner(cfg, transport, logs, mock=bool(args.mock), meta=meta,
                              connect_timeout=connect_timeout, landing=args.landing, realtime_speed=speed)
        result = run_event_loop(runner.run())
        signal.signal(signal.SIGTERM, on_term)
    finally:
        if reservation is not None:
            reservation.close()
        if px4 is not None:
            run_dir = result.run_dir if result is not None else None
            if run_dir is not None:
                px4.console_path = Path(run_dir) / "px4_console.log"
            code = px4.stop()
            if run_dir is not None and px4.estimator == "mocap":
                from offboard.flight.runner import update_summary
                from offboard.sitl.truth import truth_summary

                mocap = {"relay": px4.mocap_stats, **truth_summary(Path(run_dir))}
                result.summary["mocap"] = mocap
                update_summary(run_dir, {"mocap": mocap})
            if code not in (None, 0, -signal.SIGTERM, -signal.SIGKILL) and run_dir is not None:
                print(f"offboard fly: PX4 SITL exited with code {code}: {px4.tail()}", file=sys.stderr)
        if mock is not None:
            # the mock writes its statistics and exits while the CSV is exported (issue 16)
            mock.terminate()
            csv_path = _export(result)
            code = mock.stop()
            run_dir = result.run_dir if result is not None else None
            if run_dir is not None:
                from offboard.flight.runner import update_summary

                for src in (mock.log_path, mock.stats_path):  # stats: CPU, lockstep timeouts, drops
                    try:
                        shutil.copy(src, Path(run_dir) / src.name)
                    except OSError:
                        pass
                mrt = _mock_realtime(mock.stats_path)
                if mrt is not None:
                    result.summary["mock_realtime"] = mrt
                    update_summary(run_dir, {"mock_realtime": mrt})
                    if mrt.get("degraded") and speed is not None:
                        print("offboard fly: warning: the mock FCU did not keep real time "
                              f"(missed_deadline_frac {mrt.get('missed_deadline_frac', 'n/a')}, speed "
                              f"{mrt.get('speed_achieved', 'n/a')} x of {mrt.get('speed_asked', 'n/a')} x asked): "
                              "the flight is not what a real-time one would be", file=sys.stderr)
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
    if mock is None:
        csv_path = _export(result)
    for line in format_summary(result.summary, cfg, cfg.link.transport, result.status):
        print(line)
    mc = result.summary.get("mocap") or {}
    if mc.get("estimate_vs_truth_rms_m") is not None:
        end = ""
        # the position the loop flew on: PX4's estimate, or the motion capture fused (link.position_source)
        flown = "the fused motion capture" if cfg.link.position_source == "mocap" else "PX4's estimate"
        if mc.get("end_error_true_m") is not None:
            end = (f"end {mc['end_error_true_m'] * 100:.1f} cm from the target ({flown} says "
                   f"{mc['end_error_estimated_m'] * 100:.1f}), ")
        print(f"  ground truth       {end}{flown} {mc['estimate_vs_truth_rms_m'] * 100:.1f} cm RMS "
              f"from SIH's truth (truth.csv)")
    if csv_path is not None:
        print(f"  csv                {csv_path}")
    if result.exit_code == 2:
        print(f"offboard fly: error: {result.status.removeprefix('error: ')}", file=sys.stderr)
    elif result.exit_code == 3:
        sm = result.summary
        print(f"offboard fly: warning: the flight completed but its log is incomplete "
              f"({sm.get('log_lost_rows', 0)} rows, {sm.get('log_lost_events', 0)} events lost: "
              f"{sm.get('log_write_error') or 'write error'}); exit code 3", file=sys.stderr)
    print(result.run_dir)
    return result.exit_code
