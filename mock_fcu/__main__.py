"""``mock-fcu`` / ``python -m mock_fcu``: the mock PX4 flight controller on UDP."""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys

__all__ = ["main", "build_parser", "config_from_args"]

_DESCRIPTION = """\
A SITL-style PX4 stand-in: the ANT-X (or any airframe file) simulated with PX4's rate
controller, commander, land detector and Hold/Land/Takeoff controllers, speaking MAVLink 2
over UDP as PX4 SITL does. The offboard-API link binds --api-local-port (PX4: 14580) and
sends to 127.0.0.1:--api-port (14540, where MAVSDK listens with udpin://0.0.0.0:14540); the
GCS link binds --gcs-local-port (18570) and sends to --gcs-port (14550, QGroundControl,
MAVProxy). Each link latches its partner (the first sender of an accepted message) for good, as
PX4 does: a ground tool should listen on the port the GCS link sends to (udpin://0.0.0.0:14550).

Offboard setpoints: SET_ATTITUDE_TARGET (body rates rad/s FRD + thrust 0..1, or attitude
quaternion + thrust), SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, and
SET_ACTUATOR_CONTROL_TARGET group 0 (normalized roll/pitch/yaw torque -1..1, thrust 0..1)
for torque mode: PX4 accepted it up to v1.13 (and the ANT-X firmware); PX4 v1.14 removed
it, so a real PX4 >= 1.14 will ignore it.

Testing hooks: parameter SIM_FAIL_ARM (1 gyro, 2 accel, 3 mag, 4 battery) makes the
preflight check fail, so arming is refused (COMMAND_ACK TEMPORARILY_REJECTED, PX4's result)
with a STATUSTEXT saying why; SIM_GPS_FAIL=1 (or MAV_CMD_INJECT_FAILURE with
SYS_FAILURE_EN=1) drops the GPS, so Hold cannot run and the offboard-loss failsafe lands.
Any parameter can be set at start with --param NAME=VALUE.
"""

_EPILOG = """\
Time: every MAVLink time field and stream schedule is the simulation clock.
  real time (default): the simulation stays 2-6 ms ahead of the wall clock (--slack,
    --batch), so that scheduling delays of the host do not make it late.
  --speed K: K simulated seconds per wall second. The client must keep up: a setpoint
    stream of N Hz wall time is N/K Hz in simulated time (COM_OF_LOSS_T counts simulated
    time), and its wall-clock timeouts last K times longer in simulated time.
  --lockstep: from the client's first setpoint (and always in OFFBOARD), the simulation
    advances by one ATTITUDE_QUATERNION period only after the client answered the last
    ATTITUDE_QUATERNION with a setpoint (or after --lockstep-timeout wall seconds; it polls
    for --lockstep-spin seconds before sleeping). It assumes a client that answers every
    state message (a pymavlink or in-process control loop, such as offboard fly); MAVSDK,
    which resends its last setpoint at 20 Hz wall time, works but runs at the timeout pace.
    Before the first setpoint it runs in real time (times --speed), so connecting and
    setting parameters work with any client. With a client answering every state, a run is
    reproducible from its first setpoint on (arming and OFFBOARD included). A client that
    stops answering for 1 s (or an orphaned mock, see --parent-pid) puts it back in real
    time, so the offboard-loss failsafe lands the vehicle.
  Degraded real time (> 1 % of the physics deadlines missed, or < 0.9 x --speed reached)
    is warned about once on stderr and recorded in --stats-file ("degraded",
    "missed_deadline_frac", "speed_asked", "speed_achieved").
"""


def _param_assignment(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{name}: not a number: {value!r}") from None


def _port(text: str) -> int:
    v = int(text)
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port out of range: {v}")
    return v


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("expected LAT,LON,ALT")
    return tuple(float(p) for p in parts)  # type: ignore[return-value]


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(":")
    try:
        n = int(port)
    except ValueError:
        n = 0
    if not sep or not host or not 1 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT with a port in 1..65535, not {text!r}")
    return host, n


#: deg, the largest roll or pitch a vehicle rests at (``--initial-pose``: a sloped pad)
MAX_REST_TILT_DEG = 30.0


def _pose(text: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if (len(vals) not in (3, 5) or not all(math.isfinite(v) for v in vals) or max(abs(vals[0]), abs(vals[1])) > 1e5
            or max((abs(v) for v in vals[3:]), default=0.0) > MAX_REST_TILT_DEG):
        raise argparse.ArgumentTypeError(f"expected N,E,YAW_DEG[,ROLL_DEG,PITCH_DEG] (finite numbers, |N|, |E| <= "
                                         f"1e5 m, |ROLL|, |PITCH| <= {MAX_REST_TILT_DEG:g} deg), got {text!r}")
    return vals


def _setpoint_link(text: str) -> tuple[float, float, float]:
    from offboard.link.netem import parse_setpoint_link

    try:
        return parse_setpoint_link(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mock-fcu", description=_DESCRIPTION, epilog=_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("links (UDP, MAVLink 2)")
    g.add_argument("--api-port", type=_port, default=14540,
                   help="remote port of the offboard-API link (default 14540, MAVSDK's)")
    g.add_argument("--gcs-port", type=_port, default=14550,
                   help="remote port of the GCS link (default 14550, QGroundControl's)")
    g.add_argument("--api-local-port", type=_port, default=14580,
                   help="local port the API link binds (default 14580 as PX4 SITL; 0: ephemeral)")
    g.add_argument("--gcs-local-port", type=_port, default=18570,
                   help="local port the GCS link binds (default 18570 as PX4 SITL; 0: ephemeral)")
    g.add_argument("--remote-host", default="127.0.0.1",
                   help="host both links send to until a client talks to them (default 127.0.0.1)")
    g.add_argument("--bind", "--listen", dest="bind", default="127.0.0.1", metavar="ADDR",
                   help="address both links bind (default 127.0.0.1; 0.0.0.0 accepts remote "
                        "clients, as PX4 SITL does)")
    g.add_argument("--sysid", type=int, default=1, help="MAVLink system id (MAV_SYS_ID, default 1)")
    g.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file (64 hex characters, or a passphrase hashed "
                        "with SHA-256 as MAVProxy does): sign everything sent and, as PX4 with a "
                        "key, drop unsigned, wrongly signed and replayed messages (except "
                        "RADIO_STATUS, ADSB_VEHICLE, COLLISION); see docs/reliability.md")
    g.add_argument("--ftp-root", metavar="DIR",
                   help="directory MAVLink FTP serves as / (default: a private folder laid out as "
                        "PX4 SITL's rootfs, removed at exit); no path reaches outside it")
    g.add_argument("--ready-file", metavar="PATH",
                   help="write the bound and remote ports as JSON to PATH once listening")
    v = p.add_argument_group("vehicle")
    v.add_argument("--airframe", metavar="FILE",
                   help="airframe TOML (default: the packaged ANT-X, offboard/vehicles/airframes/antx.toml)")
    v.add_argument("--saturation", type=float, metavar="FRAC",
                   help="usable fraction of the rotor's largest thrust, (0, 1] (SIM_SAT; "
                        "default the airframe's; the thesis flew 0.7 and 1.0)")
    v.add_argument("--integrator", choices=("px4", "antx"),
                   help="rate-controller integrator (SIM_RATE_INT): PX4 anti-windup or the "
                        "ANT-X clamp only (default the airframe's; ANT-X: antx)")
    v.add_argument("--noise", dest="noise", action="store_true", default=False,
                   help="seeded Gaussian sensor noise on the telemetry (SIM_NOISE=1)")
    v.add_argument("--no-noise", dest="noise", action="store_false", help="no noise (default)")
    v.add_argument("--seed", type=int, help="seed of the noise and wind gusts (reproducible runs)")
    v.add_argument("--param", type=_param_assignment, action="append", default=[],
                   metavar="NAME=VALUE", help="set a parameter at start (repeatable), "
                                              "e.g. --param COM_OBL_RC_ACT=4 --param SIM_WIND_N=2")
    v.add_argument("--home", type=_home, default=(47.397742, 8.545594, 488.0), metavar="LAT,LON,ALT",
                   help="geodetic origin / boot home (default PX4 SITL's: 47.397742,8.545594,488.0)")
    v.add_argument("--initial-pose", type=_pose, metavar="N,E,YAW_DEG[,ROLL_DEG,PITCH_DEG]",
                   help="where the vehicle rests at boot: m north, m east of the local origin, heading in deg "
                        "(on the ground, level; default 0,0,0); with ROLL_DEG,PITCH_DEG (at most 30) it rests "
                        "tilted (a sloped pad) until it lifts off")
    v.add_argument("--mocap-out", type=_host_port, metavar="HOST:PORT",
                   help="play a motion-capture system: send the TRUE position (no telemetry noise) as MAVLink "
                        "ODOMETRY (estimator VISION, local NED) to HOST:PORT, for offboard's "
                        "link.position_source = \"mocap\" (default: none)")
    v.add_argument("--mocap-rate", type=float, default=100.0, metavar="HZ",
                   help="poses per second of vehicle time with --mocap-out (1-1000, default 100)")
    v.add_argument("--setpoint-link", type=_setpoint_link, metavar="LATENCY_S,JITTER_S,LOSS",
                   help="delay the offboard setpoints by LATENCY +- JITTER s (uniform) of vehicle time and lose a "
                        "fraction LOSS of them, seeded by --seed (offboard.link.netem.SetpointLink; default none)")
    t = p.add_argument_group("time")
    t.add_argument("--speed", type=float, default=1.0, metavar="K",
                   help="simulated seconds per wall second (default 1); see below")
    t.add_argument("--lockstep", action="store_true",
                   help="once setpoints stream, advance only when the client answered the last state; see below")
    t.add_argument("--lockstep-timeout", type=float, default=0.02, metavar="S",
                   help="wall seconds a lockstep barrier waits for the answer (default 0.02)")
    t.add_argument("--lockstep-spin", type=float, default=0.0005, metavar="S",
                   help="wall seconds a lockstep barrier polls for the answer before it sleeps "
                        "(default 0.0005; 0 sleeps at once)")
    t.add_argument("--parent-pid", type=int, metavar="PID",
                   help="exit --orphan-grace seconds after process PID stops being this process's "
                        "parent (offboard fly --mock passes its own: a killed client leaves no mock "
                        "running, after the vehicle flew its failsafe)")
    t.add_argument("--orphan-grace", type=float, default=30.0, metavar="S",
                   help="wall seconds an orphaned mock keeps running (default 30: the offboard-loss "
                        "failsafe lands the vehicle in that time)")
    t.add_argument("--duration", type=float, metavar="S",
                   help="stop after S simulated seconds (for tests and benchmarks)")
    t.add_argument("--physics-rate", type=float, default=1000.0, metavar="HZ",
                   help="physics and rate-controller rate (default 1000)")
    t.add_argument("--control-rate", type=float, default=250.0, metavar="HZ",
                   help="commander, land detector, attitude and position loops (default 250)")
    t.add_argument("--batch", type=int, default=4, metavar="N",
                   help="real time: physics steps computed per wake-up (default 4)")
    t.add_argument("--slack", type=int, default=2, metavar="N",
                   help="real time: physics steps the simulation stays ahead of the wall clock to "
                        "absorb scheduling delays (default 2; it leads by SLACK..SLACK+BATCH steps)")
    t.add_argument("--bundle", choices=("auto", "on", "off"), default="auto",
                   help="several MAVLink frames per UDP datagram, as PX4 sends them: 'auto' "
                        "(default) in --lockstep only (fewer system calls), one frame per "
                        "datagram otherwise")
    t.add_argument("--stats-file", metavar="PATH",
                   help="write run statistics (steps, missed deadlines, CPU time) as JSON at exit")
    p.add_argument("--profile", metavar="PATH", default=os.environ.get("MOCK_FCU_PROFILE") or None,
                   help="profile the run with cProfile and write the stats to PATH at exit "
                        "(pstats format; also set by the environment variable MOCK_FCU_PROFILE)")
    p.add_argument("--log-level", default="WARNING",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="log level (default WARNING)")
    return p


def config_from_args(args: argparse.Namespace):
    """The :class:`mock_fcu.server.Config` of parsed arguments."""
    from .server import Config

    if args.speed <= 0:
        raise SystemExit("mock-fcu: --speed must be > 0")
    if args.saturation is not None and not 0.0 < args.saturation <= 1.0:
        raise SystemExit("mock-fcu: --saturation must be in (0, 1]")
    if args.ftp_root is not None and not os.path.isdir(args.ftp_root):
        raise SystemExit(f"mock-fcu: --ftp-root {args.ftp_root}: not a directory")
    if not (math.isfinite(args.mocap_rate) and 1.0 <= args.mocap_rate <= 1000.0):
        raise SystemExit("mock-fcu: --mocap-rate must be in 1..1000 Hz")
    if args.physics_rate <= 0 or args.control_rate <= 0 or args.control_rate > args.physics_rate:
        raise SystemExit("mock-fcu: need 0 < --control-rate <= --physics-rate")
    return Config(
        api_port=args.api_port, gcs_port=args.gcs_port, api_local_port=args.api_local_port,
        gcs_local_port=args.gcs_local_port, remote_host=args.remote_host, bind=args.bind,
        airframe=args.airframe, saturation=args.saturation, integrator=args.integrator,
        sysid=args.sysid, seed=args.seed, noise=args.noise, speed=args.speed,
        lockstep=args.lockstep, lockstep_timeout=args.lockstep_timeout,
        lockstep_spin=max(args.lockstep_spin, 0.0), parent_pid=args.parent_pid,
        orphan_grace=max(args.orphan_grace, 0.0), duration=args.duration,
        physics_rate=args.physics_rate, control_rate=args.control_rate,
        ready_file=args.ready_file, stats_file=args.stats_file, params=dict(args.param),
        home=args.home, batch=max(args.batch, 1), slack=max(args.slack, 0), bundle=args.bundle,
        signing_key=args.signing_key, initial_pose=args.initial_pose, setpoint_link=args.setpoint_link,
        ftp_root=args.ftp_root,
        mocap_out=args.mocap_out, mocap_rate=args.mocap_rate)


def main(argv=None) -> int:
    """Entry point of ``mock-fcu``; returns the process exit code. Without ``argv`` (the
    process's own command line), one OpenBLAS thread unless the user set
    ``OPENBLAS_NUM_THREADS`` (:mod:`offboard.runtime.blas_threads`)."""
    if argv is None:
        from offboard.runtime.blas_threads import default_one_thread

        default_one_thread()
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, args.log_level),
                        format="%(asctime)s mock-fcu %(levelname)s %(message)s")
    cfg = config_from_args(args)
    from offboard.link.signing import KeyFileError
    from offboard.vehicles.airframe import AirframeError

    from .params import ParamError
    from .server import MockFCU

    try:
        fcu = MockFCU(cfg)
    except (AirframeError, ParamError, KeyFileError) as exc:
        print(f"mock-fcu: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mock-fcu: cannot open the links: {exc}", file=sys.stderr)
        return 2

    def _stop(signum, frame):
        fcu.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    profiler = None
    if args.profile:
        import cProfile

        profiler = cProfile.Profile()
        profiler.enable()
    try:
        return fcu.run()
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(args.profile)
        fcu.close()


if __name__ == "__main__":
    from offboard.runtime.process_exit import leave

    leave(main())  # the process ends here, without the interpreter's teardown (issue 16)
