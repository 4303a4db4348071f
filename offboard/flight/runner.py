"""The flight state machine: connect, check, stream, arm, OFFBOARD, fly the experiment, land.

::

    CONNECT -> PREFLIGHT -> PRESTREAM -> ARM -> OFFBOARD -> TAKEOFF -> SETTLE -> EXPERIMENT
            -> LAND -> DISARMED                 (+ ABORT_HOLD / ABORT_LAND from any armed state)

- CONNECT: the link's first HEARTBEAT; none in time is the one-line error
  ``"no heartbeat from URL within N s"``.
- PREFLIGHT: SET_MESSAGE_INTERVAL for the transport's state messages (ATTITUDE_QUATERNION and
  LOCAL_POSITION_NED) at ``link.telemetry_hz`` and for SYS_STATUS, EXTENDED_SYS_STATE,
  ACTUATOR_OUTPUT_STATUS; then
  the vehicle must send a fresh HEARTBEAT, a SYS_STATUS that passes ``safety.sensor_check``
  (default: the vehicle's own arming verdict, PX4's SYS_STATUS prearm bit, waited for just
  before the arm, where the vehicle reports one, else every enabled sensor healthy) and
  states at (at least 80 % of) the rate asked for, counted in vehicle time. Torque mode is
  refused here, before arming, on a vehicle whose AUTOPILOT_VERSION says it cannot take
  torque setpoints (:func:`~offboard.flight.transport.base.torque_support`). A link that
  carries fewer states (loss, datagrams overtaken by later ones, a PX4 that does not deliver
  the rate: 193 Hz seen for 250 Hz asked) is asked once more, then flown at the rate it
  carries, down to :func:`state_rate_floor` (50 Hz, or a fifth of ``control.rate_hz`` if that
  is more), with a WARNING in ``events.log`` and ``state_rate_hz_asked`` /
  ``state_rate_hz_flown`` in ``summary.json``: the client answers each state, so the control
  rate follows.
- PRESTREAM: setpoints (zero rates, zero thrust) at the control rate for at least 0.5 s before
  OFFBOARD is asked for, as PX4 requires (idle setpoints actually flow from PREFLIGHT on: a
  lockstep simulator advances on them, and PX4 ignores them outside OFFBOARD).
- ARM, OFFBOARD: COMMAND_LONG with ack and retries; then the HEARTBEAT must confirm.
- TAKEOFF: the same law (:class:`~offboard.flight.controller.FlightController`) tracks a ramp
  (``trajectory.takeoff_speed``) from where the vehicle stands to the start point; SETTLE
  holds the start point for ``flight.settle_time`` and until the vehicle is within 3 cm of it
  and slower than 0.05 m/s (at most 10 s more; how it started, settled or not, is
  ``summary.json``'s ``start``); EXPERIMENT flies the trajectory for
  ``flight.duration``; LAND brakes a vehicle still in motion (2 m/s^2: a circle ends at speed),
  then descends in OFFBOARD at the take-off speed (or, with ``landing="command"``, commands
  AUTO.LAND) until the vehicle is on the ground (its land detector, its height, or pressed
  down at low thrust: :meth:`~offboard.flight.plan.FlightPlan.touched_down`), then idles the rotors and disarms.
  The setpoints of TAKEOFF .. LAND and the transitions between them are the flight plan's
  (:class:`~offboard.flight.plan.FlightPlan`, pure and unit-tested); the runner sequences the
  link around it and records what it decides.

The control loop is event driven: the transport calls :meth:`FlightRunner._on_state` once per
fresh state sample (newest only), which runs one controller step, sends the setpoint and
appends one row to the log, all before it returns. All flight phases are timed in vehicle
time (the samples' clock), so ``--speed`` and ``--lockstep`` change nothing but the wall time.

Safety (never silence: every transition and every failed command is in ``events.log`` and on
stderr). While the vehicle flies, the watchdog checks one envelope of what the vehicle
reports: armed state, mode, landed state and the freshness of telemetry and heartbeat:

- stale telemetry (no state for ``safety.telemetry_timeout`` s of wall time), envelope (tilt,
  body rate, geofence box, which also bounds the altitude), a vehicle that stops sending
  HEARTBEATs: the setpoint stream stops and Hold or Land is commanded (``safety.on_breach``);
- a control step that raises or gives a non-finite command: the same, at once, with the
  exception as the reason (``"control step failed: ZeroDivisionError: ... at t = ..."``) and
  its traceback in ``events.log``;
- a vehicle that disarms in the air (a forced disarm from a ground station, a kill switch):
  the setpoints stop, nothing is commanded (a disarmed vehicle cannot fly), the reason names
  who disarmed it when the vehicle said so (STATUSTEXT);
- a vehicle that reports it is on the ground (EXTENDED_SYS_STATE) for 1 s while it should
  hover or fly the experiment: Hold or Land (``safety.on_breach``);
- Ctrl-C / SIGTERM: Hold or Land (``safety.on_interrupt``) and follow the vehicle down; a
  signal while the client is already ending the flight (an abort in progress, a second
  signal) ends it now. Every signal is an ``INTERRUPT`` event;
- a vehicle that leaves OFFBOARD by itself (a failsafe, a pilot): the runner stops streaming and
  does not fight it;
- a mode command that is not acknowledged is retried every 0.5 s, and said so, at most
  ``_MODE_TRIES`` times, and given up once the vehicle has sent no HEARTBEAT for
  :data:`VEHICLE_LOST_S` (``"vehicle lost: no heartbeat for 10.3 s"``);
- the log is closed and complete up to that moment whatever happens (``summary.json`` records
  the status); a log that cannot be written (a full disk) costs one WARNING line and the
  rows, never the flight (``log_lost_rows`` in the summary, exit code 3 for a flight that
  completed with an incomplete log).

Real time: the vehicle's clock (the states' ``time_boot_ms``) is compared with the wall clock
over 2 s windows (``2 / speed`` s, at least 0.5 s, for a mock run faster than real time: a lag
at ``--speed 100`` is seen before it can end the flight); a flight expected to run at ``speed``
x real time (1 for a vehicle, ``--speed`` of the mock, not in lockstep) whose vehicle clock runs
more than 10 % slower is warned about live (``REALTIME`` event) and recorded in ``summary.json`` (``realtime``).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from offboard import native as _native
from offboard.flight.controller import FlightController, quat_to_euler
from offboard.flight.log import COLUMNS, FlightLog
from offboard.flight.plan import FlightPlan, Phase
from offboard.flight.trajectory import make_trajectory
from offboard.flight.transport.base import CommandRejected, LinkError, LinkTimeout, Mode, Transport, torque_support

__all__ = ["Phase", "RunResult", "FlightRunner", "FLYING", "run_flight", "run_event_loop",
           "MAV_LANDED_STATE_ON_GROUND", "VEHICLE_LOST_S", "state_rate_floor", "envelope_breach", "status_text",
           "update_summary"]

_NAN = math.nan
_NAN3 = (_NAN, _NAN, _NAN)
_NAN4 = (_NAN, _NAN, _NAN, _NAN)
_ndarray = np.ndarray
#: the compiled per-step glue (``offboard/native/step.c``: the log row and the envelope's fast
#: check, the same values as :meth:`FlightRunner._row` / :func:`envelope_breach`), or None
_native_step = _native.load("step")
_inside = None if _native_step is None else _native_step.inside
MAV_LANDED_STATE_ON_GROUND = 1
#: watchdog period, s: the watchdog runs at the latest _TICK after its previous run and, when a
#: state arrives in the loop's thread, already in the callback of the first state after
#: _TICK_EARLY (in that wake-up of the process, instead of waking it on a timer of its own: on a
#: VM a wake-up costs more CPU than the check)
#: the methods the compiled step (:meth:`FlightRunner._state_callback`) does in C: a subclass that
#: overrides one of them flies the Python (the ones it calls, e.g. ``_waits_hold``, it calls)
_STEPPER_METHODS = ("_on_state", "_fly", "_envelope", "_row")
_TICK = 0.02
_TICK_EARLY = 0.014
#: while states run the watchdog, its timer stays up to this far ahead (re-armed when it comes
#: within _TICK), s; never more than safety.telemetry_timeout: when the states stop, the timer
#: takes over before they are stale, and the watchdog finds them stale within _TICK, as always
_TICK_HOLD = 0.08
#: FlightRunner._wait re-checks its condition from the watchdog every _POLL_EARLY s (and wakes
#: only when it holds), and by a timer of its own every _POLL s (the watchdog not running)
_POLL = 0.5
_POLL_EARLY = 0.03
#: s of vehicle time at rest on the ground, still armed, after which a Land that ended an
#: aborted flight disarms the vehicle itself: PX4's land detector (0.35 + 0.25 + 0.3 s), its
#: COM_DISARM_LAND (2 s) and the 1 Hz HEARTBEAT that tells us (up to 1 s, more if one is lost;
#: 5 s was too short on a link losing 10 %) all fit in it
_REST_S = 8.0
#: s of wall clock without a HEARTBEAT after which a vehicle the client is commanding (an
#: abort's Hold / Land, following it down) is lost: the client stops trying and ends the
#: flight. Longer than a vehicle paused for a few seconds (a stopped simulator, a link cut of
#: PX4's COM_OF_LOSS_T order), shorter than an operator's patience
VEHICLE_LOST_S = 10.0
#: s of wall time the preflight waits for the vehicle's own arming verdict (PX4's SYS_STATUS
#: prearm bit; PX4 SITL sets it about 5 s after launch)
PREARM_WAIT_S = 10.0
#: tries of an abort's mode command (each 3 x 0.5 s for the ack, then 0.5 s): about 20 s
_MODE_TRIES = 10
#: the lowest state rate a flight is flown at when the link carries less than asked, Hz
#: (PX4's default ATTITUDE_QUATERNION rate on an onboard link is 50 Hz; see state_rate_floor)
_RATE_FLOOR_HZ = 50.0
#: real-time check: window (s of wall clock) and the fraction of the expected speed below
#: which a window is slow
_RT_WINDOW = 2.0
_RT_WINDOW_MIN = 0.5  # s: the shortest window (a mock run at --speed > 4)


def _rt_window(speed: float | None) -> float:
    """Wall-clock s of one real-time window: ``_RT_WINDOW``, or ``_RT_WINDOW / speed`` (at least
    ``_RT_WINDOW_MIN``) for a mock run faster than real time, so that a lag at ``--speed 100``
    is seen (and said) before it can end the flight (a window is then still 50 s of vehicle time)."""
    if speed is not None and speed > 1.0:
        return max(_RT_WINDOW_MIN, _RT_WINDOW / speed)
    return _RT_WINDOW
_RT_SLOW = 0.9
#: s the vehicle must report ON_GROUND in SETTLE / EXPERIMENT before it counts
_GROUND_S = 1.0


def status_text(phase: str, t: float, p, yaw: float, p_at_cmd=None, p_d=None, yaw_sp: float | None = None,
                motors=None, saturation: float = 1.0, *, tilt_limited: bool = False, thrust_limited: bool = False,
                rate_clamped: bool = False, mode: str = "", armed: bool = False) -> str:
    """The live status line (~2 Hz): phase, time, the error to the setpoint, yaw, saturation.

    Parameters
    ----------
    phase : str
        The runner's state.
    t : float
        Vehicle time, s.
    p : (3,) float
        Position, NED m.
    yaw : float
        Measured yaw, rad.
    p_at_cmd, p_d : (3,) float or None
        The position the newest command was computed at and its setpoint ``p_d`` (the step's
        target for ideal steps), NED m; None before the first command.
    yaw_sp : float or None
        The command's yaw setpoint, rad (not wrapped; shown wrapped).
    motors : (4,) float or None
        Rotor outputs, fraction of T_max (None: no motor telemetry).
    saturation : float
        Rotor limit, fraction of T_max (a rotor within
        :data:`~offboard.flight.metrics.SATURATION_EPS` of it counts as saturated).
    tilt_limited, thrust_limited, rate_clamped : bool
        The position loop cut the tilt / the thrust, the rate setpoint was clamped to the envelope.

    Returns
    -------
    str
        E.g. ``"EXPERIMENT t   4.50 s  to p_d  44.4 cm  yaw +134.2 deg (sp +135.0)  sat 2 rotors, tilt
        p (-0.04 +2.34 -2.79) m  OFFBOARD armed"``; ``-`` where a value is not known yet.
    """
    from offboard.flight.metrics import SATURATION_EPS

    if p_at_cmd is None or p_d is None:
        err_txt = "    -   "
    else:
        err_txt = f"{math.dist(tuple(float(x) for x in p_at_cmd), tuple(float(x) for x in p_d)) * 100:6.1f} cm"
    yaw_txt = f"yaw {math.degrees(yaw):+7.1f} deg"
    if yaw_sp is not None and math.isfinite(yaw_sp):
        yaw_txt += f" (sp {math.degrees((yaw_sp + math.pi) % (2 * math.pi) - math.pi):+7.1f})"
    sat = []
    if motors is not None:
        n = sum(1 for m in motors if m is not None and math.isfinite(m) and m >= saturation - SATURATION_EPS)
        if n:
            sat.append(f"{n} rotor{'s' if n > 1 else ''}")
    if tilt_limited:
        sat.append("tilt")
    if thrust_limited:
        sat.append("thrust")
    if rate_clamped:
        sat.append("rate")
    sat_txt = "sat " + (", ".join(sat) if sat else "none")
    if motors is None and not sat:
        sat_txt = "sat ?"
    return (f"{phase:<10} t {t:7.2f} s  to p_d {err_txt}  {yaw_txt}  {sat_txt:<22}"
            f"  p ({p[0]:+6.2f} {p[1]:+6.2f} {p[2]:+6.2f}) m  {mode} {'armed' if armed else 'disarmed'}")


def state_rate_floor(asked_hz: float, control_hz: float) -> float:
    """The lowest state rate (Hz) a flight asked for at ``asked_hz`` is flown at.

    50 Hz (PX4's default attitude rate on an onboard link, at which the law still samples
    the command filter's 30 rad/s bandwidth 10 times per radian), and at least a fifth of
    ``control.rate_hz``: :meth:`FlightController.step` clamps a step's dt to 10 control
    periods, so the floor keeps a margin of two. Never above 80 % of the rate asked for.
    """
    return min(0.8 * float(asked_hz), max(_RATE_FLOOR_HZ, float(control_hz) / 5.0))


def envelope_breach(p, q, w, safety, max_tilt_cos: float, max_rate2: float, lo, hi, landing: bool) -> str | None:
    """The first envelope violation of a state, or None: tilt, body rate, geofence box.

    ``p`` NED m, ``q`` (w, x, y, z), ``w`` rad/s FRD; ``safety`` the flight's ``[safety]`` (for
    the messages); ``max_tilt_cos`` = cos(max tilt), ``max_rate2`` = max rate squared (rad/s)^2,
    ``lo`` / ``hi`` the geofence box's corners (NED m). ``landing``: in the take-off and our
    descent the ground bounds the box from below, not the height estimate: PX4 SITL's EKF2 put a
    vehicle resting on the ground 0.55 m "below" the local origin just after start-up, and a
    landing one 0.51 m below its take-off height (issue 13): the geofence breach turned a normal
    take-off or landing into an abort.
    """
    if _inside is not None and _inside(p, q, w, max_tilt_cos, max_rate2, lo, hi):
        return None  # within on every count (offboard/native/step.c: the checks below, in C)
    qw, qx, qy, qz = q
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy) / (n2 or 1.0)  # b3 . e3 = cos(tilt)
    if r22 < max_tilt_cos:
        return (f"tilt {math.degrees(math.acos(max(-1.0, min(1.0, r22)))):.1f} deg exceeds "
                f"safety.max_tilt_deg = {safety.max_tilt_deg:g}")
    w2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    if w2 > max_rate2:
        return (f"body rate {math.degrees(math.sqrt(w2)):.0f} deg/s exceeds "
                f"safety.max_rate_deg_s = {safety.max_rate_deg_s:g}")
    if lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]:
        return None
    for i, axis in enumerate("xyz"):
        if landing and i == 2 and p[2] > hi[2]:
            continue
        if not lo[i] <= p[i] <= hi[i]:
            return (f"{axis} = {p[i]:.2f} m outside the geofence [{lo[i]:g}, {hi[i]:g}] m")
    return None


def update_summary(run_dir, extra: dict) -> bool:
    """Merge ``extra`` into ``run_dir/summary.json`` (written anew, then renamed over the old
    one); False if it cannot be (no summary, a full disk). NaN / inf become null."""
    path = Path(run_dir) / "summary.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(data, dict):
            return False
        data.update(extra)
        tmp = path.with_name("summary.json.tmp")
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(_finite_json(data), fh, indent=2, default=str, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        return True
    except (OSError, ValueError):
        try:
            (Path(run_dir) / "summary.json.tmp").unlink()
        except OSError:
            pass
        return False


def _finite_json(v):
    if isinstance(v, dict):
        return {k: _finite_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite_json(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _resolve(fut) -> None:
    if not fut.done():
        fut.set_result(None)


#: the order of the values :meth:`FlightRunner._row` builds (= ``offboard.flight.log.COLUMNS``)
_ROW_COLUMNS = (
    "t", "x", "y", "z", "vx", "vy", "vz", "x_d", "y_d", "z_d", "qw", "qx", "qy", "qz",
    "roll", "pitch", "yaw", "roll_d", "pitch_d", "yaw_d", "p", "q", "r", "p_d", "q_d", "r_d",
    "thrust", "motor1", "motor2", "motor3", "motor4", "mode",
    "phase", "yaw_sp", "att_err", "thrust_N", "tau_x", "tau_y", "tau_z", "state_age_ms", "step_us",
    "exc_roll", "exc_pitch", "exc_yaw", "motors_age_ms",
)

#: phases in which the controller flies the vehicle
FLYING = frozenset({Phase.TAKEOFF, Phase.SETTLE, Phase.EXPERIMENT, Phase.LAND})
#: phases in which idle setpoints (zero rates and thrust) are streamed
_IDLE = frozenset({Phase.PREFLIGHT, Phase.PRESTREAM, Phase.ARM, Phase.OFFBOARD, Phase.LANDED})
_ABORT = frozenset({Phase.ABORT_HOLD, Phase.ABORT_LAND, Phase.ABORT})


@dataclass
class RunResult:
    """How a flight ended.

    Attributes
    ----------
    status : str
        ``"completed"``, ``"aborted: REASON"`` or ``"error: REASON"``.
    exit_code : int
        0 completed, 1 aborted (the vehicle was told to hold or land, disarmed in flight, was
        lost), 2 error before flying, 3 completed but the log is incomplete (it could not be
        written, e.g. a full disk: ``log_lost_rows`` in the summary).
    summary : dict
        What ``summary.json`` holds (empty without a log).
    run_dir : Path or None
        The log folder (None when the flight ended before the log was opened).
    events : list of (float, str, str)
        ``(t, state, message)`` as in ``events.log``.
    """

    status: str
    exit_code: int
    summary: dict = field(default_factory=dict)
    run_dir: Path | None = None
    events: list = field(default_factory=list)


class _Abort(Exception):
    def __init__(self, reason: str, action: str | None = None):
        super().__init__(reason)
        self.reason = reason
        self.action = action


class _Fail(Exception):
    """An error before the vehicle flies (nothing to command): exit code 2."""


class FlightRunner:
    """Flies one :class:`~offboard.flight.config.FlightConfig` over a :class:`Transport`.

    Parameters
    ----------
    config : FlightConfig
    transport : Transport
        Not yet connected.
    log_root : path
        Parent of the run folder (``logs``).
    mock : bool
        Flown against the mock FCU (recorded in the log; the thrust limit then refers to
        ``mock.saturation``).
    meta : dict, optional
        Extra entries for ``meta.json``.
    connect_timeout : float
        s to wait for the first HEARTBEAT.
    status_file : text stream or None
        Where the live status line (~2 Hz) and the transitions go (stderr; None: silent).
    landing : {"offboard", "command"}
        Descend in OFFBOARD with the flight's law, or command AUTO.LAND.
    handle_signals : bool
        Install SIGINT / SIGTERM handlers on the loop while flying.
    latency_probe : list, optional
        If given, ``perf_counter`` seconds from "state readable" to "setpoint sent" are appended
        for each step (benchmarks).
    realtime_speed : float or None
        How fast the vehicle's clock should run against the wall clock (1 for a real vehicle,
        ``--speed`` of a mock in real time); None (lockstep, unknown): measured, not warned about.
    """

    def __init__(self, config, transport: Transport, log_root: str | Path = "logs", *, mock: bool = False,
                 meta: dict | None = None, connect_timeout: float = 10.0, status_file: TextIO | None = sys.stderr,
                 landing: str = "offboard", handle_signals: bool = True, latency_probe: list | None = None,
                 realtime_speed: float | None = None):
        if landing not in ("offboard", "command"):
            raise ValueError("landing must be 'offboard' or 'command'")
        self.config = config
        self.transport = transport
        self.log_root = Path(log_root)
        self.mock = bool(mock)
        # the rotor limit the status line counts saturated rotors against, fraction of T_max
        self._saturation_limit = float(config.mock.saturation if self.mock else
                                       getattr(getattr(config, "airframe", None), "saturation", 1.0) or 1.0)
        self.meta = dict(meta or {})
        self.connect_timeout = float(connect_timeout)
        self.status_file = status_file
        self.landing = landing
        self.handle_signals = bool(handle_signals)
        self.latency_probe = latency_probe
        self.realtime_speed = None if realtime_speed is None else float(realtime_speed)
        self._rt_window_s = _rt_window(self.realtime_speed)  # s of wall clock per real-time window
        sat = config.mock.saturation if mock else None
        self.controller = FlightController.from_config(config, saturation=sat)
        self.rate_hz = float(config.control.rate_hz)
        self.telemetry_hz = float(config.link.telemetry_hz)
        self.torque_mode = config.control.setpoint_mode == "torque"
        s = config.safety
        self._max_tilt_cos = math.cos(s.max_tilt)
        self._max_rate2 = s.max_rate ** 2
        self._fence_lo = tuple(float(v) for v in s.geofence_min)
        self._fence_hi = tuple(float(v) for v in s.geofence_max)
        self.log: FlightLog | None = None
        self._logging = False
        self.events: list = []
        self._lock = threading.RLock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = None
        self._main_task = None
        self._interrupted_connect = None
        self._wake: asyncio.Event | None = None
        self._phase = Phase.CONNECT
        self._t0: float | None = None  # vehicle time of the first state (log t = 0)
        self._t_last: float | None = None
        self._t = 0.0  # newest log time
        self._phase_t0 = 0.0  # vehicle time the current phase began
        #: the flight's setpoints, phase by phase (take-off, settle, experiment, landing): pure
        ctrl = self.controller
        self.plan = FlightPlan(config, make_trajectory(config.trajectory), ctrl.hover_command_thrust(),
                               velocity_correction=lambda: self.controller.position.velocity_correction,
                               landing=landing)
        self._pending_abort: _Abort | None = None
        self._interrupts = 0
        self._offboard_confirmed = False
        self._last_rx = time.perf_counter()
        self._steps = 0
        #: [excitation] of the flight (None: none) and the values added at the newest step
        self._exc = getattr(config, "excitation", None)
        self._exc_now = _NAN3
        self._cmd = None  # the newest command and the position it was computed at (status line)
        self._cmd_p = None
        self._last_state = None
        self._confirm_deadline = math.inf
        self._confirm_deadline_t = math.inf
        self._hb_seen = (0, None)  # (transport.status.heartbeats, vehicle time s of the state then)
        if tuple(COLUMNS) != _ROW_COLUMNS:
            raise RuntimeError("offboard.flight.log.COLUMNS changed: update FlightRunner._row")
        # The compiled row (``_native_step.row``) unless a subclass has its own ``_row`` (then
        # theirs runs, in Python).
        cls = type(self)
        self._nrow = _native_step.row if _native_step is not None and cls._row is FlightRunner._row else None
        self._idle_torque = (0.0, 0.0, 0.0)
        self._idle_rates = (0.0, 0.0, 0.0)
        self._tick_fut = None  # the watchdog task waits on this future (see _TICK) ...
        self._tick_handle = None  # ... resolved by this timer
        self._tick_hold = max(_TICK, min(_TICK_HOLD, float(s.telemetry_timeout)))
        self._tick_due = math.inf  # perf_counter time from which a state runs the watchdog instead
        self._next_status = 0.0  # monotonic time of the next status line (a terminal)
        self._next_status_t = 0.0  # flight time of the next status line (a file or a pipe)
        self._waiting: list = []  # (cond, t_end, phase_only) of each _wait in progress
        self._waits_live = False  # a state must check them (_waits_hold)
        self._acks_seen = 0  # transport.command_answers at the last state
        self._poll_due = math.inf  # perf_counter time from which the watchdog re-checks them
        self._ending = False  # the flight is being ended (an abort handled): a signal ends it now
        self._end_now = False  # end at once: stop commanding and following
        self._end_evt: asyncio.Event | None = None
        self._lost: str | None = None  # "vehicle lost: ..." once given up on
        self._log_error: str | None = None  # the first log write error (this side)
        self._log_failures = 0  # log writes that raised (rows and events)
        self._ground_since = None  # (monotonic, vehicle t) ON_GROUND was first seen while flying
        self.state_hz_flown: float | None = None  # the state rate measured in preflight, Hz
        self._rt_ref = None  # (t_rx perf_counter, vehicle t) of the current real-time window
        self._rt_first = None  # the same at the first state
        self._rt_min = math.inf  # slowest window, x real time
        self._rt_windows = 0
        self._rt_slow = 0
        self._rt_warned = -math.inf  # monotonic time of the last REALTIME warning
        #: the motion capture the position loop flies on (link.position_source = "mocap"), opened by run()
        self._mocap = None
        self._stepper = None  # the compiled step, once the link is up (_state_callback)

    # ============================================================ events / status
    def _event(self, state: str, message: str = "", quiet: bool = False) -> None:
        """Record an event (``events.log``) and print it (``quiet``: the log only)."""
        t = self._t
        self.events.append((t, state, message))
        if self.log is not None:
            try:
                self.log.event(state, message, t=t)
            except OSError as exc:  # a full disk must not end the flight (issue 12)
                self._log_failed(exc)
        if self.status_file is not None and not quiet:
            self._clear_status()
            print(f"[{t:8.3f}] {state:<11} {message}".rstrip(), file=self.status_file, flush=True)

    def _log_failed(self, exc: BaseException) -> None:
        """A log write raised: count it; the first one is one WARNING line, the flight goes on.

        (:class:`FlightLog` itself is made not to raise on a full disk and counts what it
        lost; this is the runner's own guard.)"""
        self._log_failures += 1
        if self._log_error is not None:
            return
        err = getattr(exc, "strerror", None) or str(exc)
        self._log_error = f"{type(exc).__name__}: {err}"
        msg = (f"the log cannot be written ({err}): the flight goes on, rows and events from "
               f"t = {self._t:.3f} s may be lost (summary: log_lost_rows)")
        self.events.append((self._t, "WARNING", msg))
        if self.status_file is not None:
            self._clear_status()
            print(f"[{self._t:8.3f}] {'WARNING':<11} {msg}", file=self.status_file, flush=True)

    def _log_warning(self, message: str) -> None:
        """:class:`FlightLog`'s warning (the disk refused a write): one WARNING line."""
        if self._log_error is None:
            self._log_error = str(message)
        self.events.append((self._t, "WARNING", message))
        if self.status_file is not None:
            self._clear_status()
            try:
                print(f"[{self._t:8.3f}] {'WARNING':<11} log: {message}", file=self.status_file, flush=True)
            except (OSError, ValueError):
                pass

    def _control_failed(self, exc: BaseException | None, what: str) -> None:
        """The control step raised or gave a non-finite command: abort at once (lock held).

        The traceback goes to ``events.log`` only (one ``TRACEBACK`` line per line), never as
        a stream of tracebacks on stderr."""
        phase = self._phase
        reason = f"control step failed: {what} at t = {self._t:.3f} s ({phase.value})"
        if exc is not None:
            for block in traceback.format_exception(exc):
                for line in block.rstrip("\n").splitlines():
                    self._event("TRACEBACK", line, quiet=True)
        self._begin_abort(reason, self.config.safety.on_breach)

    def _set_phase(self, phase: Phase, message: str = "") -> None:
        """Enter ``phase`` (call with the lock held or from the only thread running)."""
        with self._lock:
            self._phase = phase
            self._phase_t0 = self._t_last if self._t_last is not None else 0.0
            self._waits_live = True  # a phase_only wait may hold now
        self._event(phase.value, message)
        self._notify()

    def _notify(self) -> None:
        loop, wake = self._loop, self._wake
        if loop is None or wake is None:
            return
        if threading.get_ident() == self._loop_thread:
            wake.set()
        else:
            loop.call_soon_threadsafe(wake.set)

    _status_len = 0

    def _clear_status(self) -> None:
        f = self.status_file
        if f is not None and self._status_len and _isatty(f):
            f.write("\r" + " " * self._status_len + "\r")
            self._status_len = 0

    def _status_line(self) -> None:
        f = self.status_file
        if f is None:
            return
        s = self._last_state
        st = self.transport.status
        if s is None:
            line = f"{self._phase.value:<10} waiting for telemetry  mode {st.mode}"
        else:
            _, _, yaw = quat_to_euler(s.q)
            cmd = self._cmd
            pos = getattr(self.controller, "position", None)
            line = status_text(
                self._phase.value, self._t, s.p, yaw,
                None if cmd is None else self._cmd_p, None if cmd is None else cmd.p_d,
                None if cmd is None else cmd.yaw_sp, st.motors, self._saturation_limit,
                tilt_limited=bool(getattr(pos, "tilt_limited", False)) if cmd is not None else False,
                thrust_limited=bool(getattr(pos, "thrust_limited", False)) if cmd is not None else False,
                rate_clamped=bool(cmd.rate_clamped) if cmd is not None else False,
                mode=st.mode, armed=st.armed)
        if _isatty(f):
            f.write("\r" + line.ljust(self._status_len))
            f.flush()
            self._status_len = len(line)
        else:
            print(line, file=f, flush=True)

    # ============================================================ control loop
    def _on_state(self, s) -> None:
        """One control step for a fresh state sample (transport callback; must not block)."""
        t_start = time.perf_counter()
        with self._lock:
            if self._t0 is None:
                self._t0 = s.t
                self._t_last = s.t
                # the log's flight time t = vehicle time - this (lets a reader line the log up
                # with the vehicle's own clock, e.g. after a crash of this process)
                self._event("CLOCK", f"flight time 0 = vehicle time {s.t:.3f} s")
            # Differences of vehicle times, to the nanosecond: the difference of two absolute
            # times carries a rounding error that depends on them, so without this a flight's
            # numbers would depend on when (in vehicle time) it started (lockstep runs would
            # not repeat bit for bit).
            dt = round(s.t - self._t_last, 9)
            self._t_last = s.t
            self._t = t = round(s.t - self._t0, 9)
            mocap = self._mocap
            if mocap is not None:
                s = mocap.apply(s)  # position and velocity from the motion capture (offboard.flight.mocap)
            self._last_state = s
            self._last_rx = s.t_rx
            phase = self._phase
            cmd = None
            tr = self.transport
            if phase in FLYING:
                breach = self._envelope(s)
                if breach is None and mocap is not None and not mocap.fresh(t_start):
                    breach = (f"motion capture lost: no pose on {mocap.url} for more than "
                              f"{mocap.timeout:g} s")
                if breach is not None:
                    self._begin_abort(breach, self.config.safety.on_breach)
                    phase = self._phase
                else:
                    try:
                        cmd = self._fly(s, phase, dt)
                    except Exception as exc:  # never swallowed: the flight ends with it (issue 12)
                        cmd = None
                        self._fly_failed(exc)
                    else:
                        if cmd is not None:
                            # one sum catches NaN and inf anywhere in the command (x - x is NaN)
                            w = cmd.w_v_floats
                            x = cmd.thrust_norm + w[0] + w[1] + w[2]
                            if self.torque_mode and cmd.torque_norm is not None:
                                tq = cmd.torque_norm  # 3 items: cheaper than np.sum per step
                                x += float(tq[0]) + float(tq[1]) + float(tq[2])
                            if x - x != 0.0:
                                self._nonfinite(cmd)
                                cmd = None
                    phase = self._phase
            # The flight sequence (the asyncio task: arm, OFFBOARD, disarm) reacts to this state
            # before its setpoint goes out: a condition it waits for that holds now, or a
            # COMMAND_ACK that came with this state, wakes it, and the setpoint is sent after
            # its step (call_soon: after the task's wake-up). Its command then reaches the
            # vehicle ahead of the setpoint, in the same turn of a lockstep simulator, and a
            # lockstep run repeats bit for bit; otherwise whether the command went out before
            # or after the setpoint depended on timing. Costs the task's step (tens of us)
            # of latency on the few states where the sequence moves on.
            defer = False
            if threading.get_ident() == self._loop_thread:
                acks = tr.command_answers
                if acks != self._acks_seen:
                    self._acks_seen = acks
                    defer = True
                if self._waits_live and self._waits_hold():
                    self._wake.set()
                    defer = True
            if cmd is not None:
                if self.torque_mode:
                    args = (tr.send_torque_setpoint, cmd.torque_norm, cmd.thrust_norm, s.stamp_ms)
                else:
                    args = (tr.send_rate_setpoint, cmd.w_v_floats, cmd.thrust_norm, s.stamp_ms)
                self._steps += 1
            elif phase in _IDLE:
                if self.torque_mode:
                    args = (tr.send_torque_setpoint, self._idle_torque, 0.0, s.stamp_ms)
                else:
                    args = (tr.send_rate_setpoint, self._idle_rates, 0.0, s.stamp_ms)
            else:
                args = None
            if args is not None:
                if defer:
                    self._loop.call_soon(*args)
                else:
                    args[0](*args[1:])
            t_sent = time.perf_counter()
            if self.latency_probe is not None and (cmd is not None or phase in _IDLE):
                self.latency_probe.append(t_sent - s.t_rx)
            if self._logging:
                try:
                    nrow = self._nrow
                    if nrow is not None:
                        self.log.append_values(nrow(t, s, cmd, phase._value_, phase in _IDLE, tr.status, t_start,
                                                    t_sent, self._exc_now))
                    else:
                        self.log.append_values(self._row(s, t, cmd, phase, t_start, t_sent))
                except OSError as exc:  # a full disk: the setpoint is out, the flight goes on
                    self._log_failed(exc)
        if t_start >= self._tick_due:
            self._early_tick()

    def _fly_failed(self, exc: BaseException) -> None:
        """The control step (the plan's setpoint or the law) raised ``exc``: abort (lock held)."""
        self._control_failed(exc, f"{type(exc).__name__}: {exc}")

    def _nonfinite(self, cmd) -> None:
        """The control step gave a non-finite command: abort (lock held); nothing of it is sent."""
        self._control_failed(None, f"non-finite command (thrust {cmd.thrust_norm!r}, rates {tuple(cmd.w_v_floats)!r})")

    def _state_callback(self):
        """What the transport calls with each fresh state: :meth:`_on_state`, or the same step with
        the experiment's steady state compiled (``offboard.native._step.Stepper``, offboard/native/step.c).

        The compiled step takes a state of the experiment phase that is inside the envelope,
        before the experiment's end, without motion capture, and does what :meth:`_on_state`
        does with it, in the same order (tests/test_native_stepper.py flies both and compares
        the logs bit for bit); every other state goes to :meth:`_on_state` itself. It is used
        when it is built and enabled (``OFFBOARD_NATIVE``), the law is the compiled one, and
        this class, the plan, the controller and the log are the ones it stands in for: a
        subclass that overrides a step it replaces (:data:`_STEPPER_METHODS`) keeps the Python.
        """
        st = _native_step
        if st is None or not hasattr(st, "Stepper") or not _native.enabled() or self._nrow is None:
            return self._on_state
        cls = type(self)
        if any(getattr(cls, name) is not getattr(FlightRunner, name) or name in self.__dict__
               for name in _STEPPER_METHODS):
            return self._on_state
        ctrl, plan = self.controller, self.plan
        if ctrl._native is None or type(plan) is not FlightPlan or plan._exc is not None or self._exc is not None:
            return self._on_state
        tr = self.transport
        # the setpoint built and sent in C as PymavlinkLink.send_rate_setpoint and _write do, when
        # the link is one whose methods those are (else the link's own send_rate_setpoint)
        rate_frame = None
        pl = sys.modules.get("offboard.flight.transport.pymavlink_link")
        if pl is not None and isinstance(tr, pl.PymavlinkLink) and \
                type(tr).send_rate_setpoint is pl.PymavlinkLink.send_rate_setpoint and \
                type(tr)._write is pl.PymavlinkLink._write:
            rate_frame = getattr(tr, "_rate_frame", None)
        stepper = st.Stepper(self, plan, tr, ctrl.step, plan.trajectory, Phase.EXPERIMENT, _IDLE,
                             float(self.config.flight.duration), self._max_tilt_cos, self._max_rate2,
                             self._fence_lo, self._fence_hi, self.torque_mode, rate_frame, FlightLog.append_values)
        self._stepper = stepper
        return stepper.step

    def _early_tick(self) -> None:
        """Run the watchdog now, in this wake-up of the loop, and restart its period (see
        ``_TICK``); only in the loop's thread (MAVSDK's callback thread leaves it to the timer)."""
        self._tick_due = math.inf
        if threading.get_ident() != self._loop_thread:
            return
        fut = self._tick_fut
        if fut is None or fut.done():
            return
        try:
            self._watch()
        except Exception as exc:  # ends the watchdog task, as the same error in its own run would
            fut.set_exception(exc)
            return
        self._tick_due = time.perf_counter() + _TICK_EARLY
        loop = self._loop
        h = self._tick_handle
        if h.when() - loop.time() < _TICK:
            h.cancel()
            self._tick_handle = loop.call_later(self._tick_hold, _resolve, fut)

    def _row(self, s, t, cmd, phase, t_start, t_sent) -> tuple:
        """The log row of a step, in ``COLUMNS`` order (floats; arrays read with ``tolist``)."""
        p, v, q, w = s.p, s.v, s.q, s.w
        roll, pitch, yaw = quat_to_euler(q)
        st = self.transport.status
        m = st.motors
        m1, m2, m3, m4 = (m if m is not None else _NAN4)
        mt = round((s.t - st.motors_vehicle_t) * 1e3, 6)  # the outputs' age at the state, vehicle time, ms
        age = (t_start - s.t_rx) * 1e3
        us = (t_sent - t_start) * 1e6
        if cmd is None:
            return (t, p[0], p[1], p[2], v[0], v[1], v[2], _NAN, _NAN, _NAN, q[0], q[1], q[2], q[3],
                    roll, pitch, yaw, _NAN, _NAN, _NAN, w[0], w[1], w[2],
                    _NAN, _NAN, _NAN, 0.0 if phase in _IDLE else _NAN, m1, m2, m3, m4, st.mode, phase._value_,
                    _NAN, _NAN, _NAN, _NAN, _NAN, _NAN, age, us, _NAN, _NAN, _NAN, mt)
        pd, ed, tq = cmd.p_d, cmd.euler_d, cmd.torque_norm
        pdx, pdy, pdz = pd.tolist() if type(pd) is _ndarray else pd
        wx, wy, wz = cmd.w_v_floats
        tx, ty, tz = _NAN3 if tq is None else (tq.tolist() if type(tq) is _ndarray else tq)
        return (t, p[0], p[1], p[2], v[0], v[1], v[2], pdx, pdy, pdz, q[0], q[1], q[2], q[3],
                roll, pitch, yaw, ed[0], ed[1], ed[2], w[0], w[1], w[2],
                wx, wy, wz, cmd.thrust_norm, m1, m2, m3, m4, st.mode, phase._value_,
                cmd.yaw_sp, cmd.att_err, cmd.T_c, tx, ty, tz, age, us, *self._exc_now, mt)

    def _envelope(self, s) -> str | None:
        """The first envelope violation of a state, or None (:func:`envelope_breach`)."""
        phase = self._phase
        return envelope_breach(s.p, s.q, s.w, self.config.safety, self._max_tilt_cos, self._max_rate2,
                               self._fence_lo, self._fence_hi, phase is Phase.LAND or phase is Phase.TAKEOFF)

    @property
    def start_info(self) -> dict | None:
        """How the experiment started (summary.json "start"): settled or not, distance, speed, wait
        (:attr:`FlightPlan.start_info`)."""
        return self.plan.start_info

    @property
    def _z_ground(self) -> float:
        """NED z of the ground the vehicle took off from (0 if it took off in the air)."""
        return self.plan.z_ground

    @property
    def _land_from(self):
        """Our descent (None: none yet, or AUTO.LAND flies it): :attr:`FlightPlan.land_from`."""
        return self.plan.land_from

    def _vehicle_on_ground(self) -> bool:
        """The vehicle's land detector says ON_GROUND (EXTENDED_SYS_STATE of the last second)."""
        st = self.transport.status
        return st.landed_state == MAV_LANDED_STATE_ON_GROUND and time.monotonic() - st.extended_time < 1.0

    def _fly(self, s, phase: Phase, dt: float):
        """The plan's setpoint and transitions at this state (vehicle time), one controller step."""
        plan = self.plan
        cmd = self._cmd
        step = plan.update(s, self._vehicle_on_ground, None if cmd is None else cmd.thrust_norm)
        for kind, message in step.events:
            if kind.__class__ is Phase:
                self._set_phase(kind, message)
            else:
                self._event(kind, message)
        sp = step.setpoint
        if sp is None:
            return None
        ex = step.excitation
        if self._exc is not None:
            self._exc_now = _NAN3 if ex is None else ex
        cmd = self.controller.step(s, sp, dt, ex)
        if step.phase is Phase.LAND:
            plan.press_down(s, sp, cmd)
        self._cmd, self._cmd_p = cmd, s.p
        return cmd

    # ----------------------------------------------------------------- aborts
    def _begin_abort(self, reason: str, action: str) -> None:
        """Stop the setpoints at once and schedule the Hold / Land command (any thread, lock held)."""
        if self._phase in _ABORT or self._phase in (Phase.DISARMED, Phase.FAILED):
            return
        armed_phase = self._phase in FLYING or self._phase in (Phase.OFFBOARD, Phase.LANDED) or \
            self.transport.status.armed
        if not armed_phase:
            self._pending_abort = _Abort(reason, None)
            self._set_phase(Phase.FAILED, reason)
            return
        self._pending_abort = _Abort(reason, action)
        self._stop_setpoints()
        if action == "none":
            self._set_phase(Phase.ABORT, f"{reason}: setpoints stopped, nothing to command")
            return
        phase = Phase.ABORT_LAND if action == "land" else Phase.ABORT_HOLD
        self._set_phase(phase, f"{reason}: setpoints stopped, commanding {'LAND' if action == 'land' else 'HOLD'}")

    def _stop_setpoints(self) -> None:
        """``transport.stop_setpoints()`` in an executor thread: never under our lock, never in a
        MAVSDK callback (a MAVSDK call there could wait for the thread it runs on)."""
        loop, tr = self._loop, self.transport
        if loop is None:
            tr.stop_setpoints()
            return
        loop.call_soon_threadsafe(lambda: loop.run_in_executor(None, tr.stop_setpoints))

    def _interrupt(self, signame: str) -> None:
        """SIGINT / SIGTERM (in the loop): always an ``INTERRUPT`` event, always acted on.

        The first one while flying ends the flight as ``safety.on_interrupt`` says (Hold /
        Land, then follow the vehicle down); one while the flight is already being ended (an
        abort in progress: commanding Hold / Land, following the vehicle down), or a second
        one, ends it now: no more commands or waits, the log is closed, the exit code says
        how the flight ended."""
        self._interrupts += 1
        if self._interrupts > 1 or self._ending or self._phase in _ABORT:
            self._end_now = True
            self._event("INTERRUPT", f"{'second ' if self._interrupts > 1 else ''}{signame}: ending now"
                        + (" (the flight was already ending)" if self._interrupts == 1 else ""))
            if self._end_evt is not None:
                self._end_evt.set()
            self._notify()
            return
        self._event("INTERRUPT", f"{signame} received in {self._phase.value}")
        if self._phase is Phase.CONNECT and self._main_task is not None:
            self._interrupted_connect = f"{signame} received"
            self._main_task.cancel()  # nothing flies yet: stop waiting for the heartbeat
            return
        with self._lock:
            self._begin_abort(f"{signame} received", self.config.safety.on_interrupt)

    async def _nap(self, seconds: float) -> None:
        """``asyncio.sleep`` that a signal ending the flight cuts short."""
        evt = self._end_evt
        if evt is None:
            await asyncio.sleep(seconds)
            return
        try:
            await asyncio.wait_for(evt.wait(), seconds)
        except asyncio.TimeoutError:
            pass

    def _vehicle_lost(self) -> str | None:
        """``"vehicle lost: no heartbeat for X s"`` once none came for :data:`VEHICLE_LOST_S`."""
        age = self.transport.heartbeat_age
        if age > VEHICLE_LOST_S:
            return f"vehicle lost: no heartbeat for {age:.1f} s"
        return None

    async def _command_mode(self, mode: Mode, why: str) -> bool:
        """Command a mode until acknowledged (retry every 0.5 s, each failure said); True if accepted.

        Bounded: at most ``_MODE_TRIES`` tries, none once the vehicle is lost (no HEARTBEAT
        for :data:`VEHICLE_LOST_S`, then :attr:`_lost` says so), none after a signal that
        ends the flight."""
        tries = 0
        while True:
            tries += 1
            try:
                await self.transport.set_mode(mode)
                self._event("COMMAND", f"{mode.name} accepted ({why})" + (f" after {tries} tries" if tries > 1 else ""))
                return True
            except (LinkTimeout, CommandRejected, LinkError) as exc:
                last = tries >= _MODE_TRIES
                self._event("COMMAND", f"{mode.name} not accepted (try {tries}): {exc}"
                            + ("" if last else "; retrying"))
            if self._end_now:
                return False
            lost = self._vehicle_lost()
            if lost is not None:
                self._lost = lost
                self._event("LOST", f"{lost}: giving up commanding {mode.name} after {tries} tries")
                return False
            if tries >= _MODE_TRIES:
                self._lost = f"{mode.name} not accepted in {tries} tries"
                self._event("COMMAND", f"giving up commanding {mode.name} after {tries} tries")
                return False
            await self._nap(0.5)
            if self._end_now:
                return False

    # ============================================================ asyncio side
    async def _wait(self, cond, timeout: float | None = None, what: str = "", phase_only: bool = False) -> bool:
        """Wait until ``cond()`` (re-checked at every state, every phase change and every 30-50 ms).

        The state callback checks it at every state (in the loop's thread) and, when it holds,
        wakes this task before the state's setpoint goes out (:meth:`_on_state`): what the
        task sends next reaches the vehicle ahead of that setpoint. The periodic re-check is
        the watchdog's (:meth:`_watch`, every ``_POLL_EARLY`` s: the wall-clock conditions and
        timeouts), which wakes this task only when ``cond()`` holds, the timeout has passed or
        an abort is pending; a timer of its own (``_POLL``) re-checks should neither run.

        ``phase_only``: ``cond`` reads nothing but the phase (and the plan's state, which changes
        with it), so the states check it again only after a phase change (:meth:`_waits_hold`);
        the same wake-ups, without a Python call per state for the length of a flight.
        """
        t_end = None if timeout is None else time.monotonic() + timeout
        loop, wake = self._loop, self._wake
        while not cond():
            self._check_abort()
            if t_end is not None and time.monotonic() >= t_end:
                return False
            wake.clear()
            entry = (cond, t_end, phase_only)
            self._waiting.append(entry)
            self._waits_live = True
            self._poll_due = min(self._poll_due, time.perf_counter() + _POLL_EARLY)
            h = loop.call_later(_POLL, wake.set)
            try:
                await wake.wait()
            finally:
                h.cancel()
                self._waiting.remove(entry)
        self._check_abort()
        return True

    def _heartbeat_vehicle_age(self) -> float:
        """Vehicle time (s, from the states) since the last HEARTBEAT was first seen; inf
        before any state or heartbeat."""
        n = self.transport.status.heartbeats
        s = self._last_state
        if s is None:
            return math.inf
        seen_n, seen_t = self._hb_seen
        if n != seen_n or seen_t is None:
            self._hb_seen = (n, s.t)
            return 0.0 if n else math.inf
        return s.t - seen_t

    def _waits_hold(self) -> bool:
        """Whether the condition of a :meth:`_wait` in progress holds (at a state).

        When none holds and each is ``phase_only``, the states stop asking (``_waits_live``)
        until the phase changes or a new wait begins."""
        live = False
        for cond, _, phase_only in self._waiting:
            try:
                if cond():
                    return True
            except Exception:
                return True  # the waiting task evaluates it again and raises there
            if not phase_only:
                live = True
        self._waits_live = live
        return False

    def _poll_waits(self) -> None:
        """The watchdog's re-check of the conditions :meth:`_wait` waits on."""
        ready = self._pending_abort is not None
        now = time.monotonic()
        for cond, t_end, _ in self._waiting:
            if ready:
                break
            try:
                ready = (t_end is not None and now >= t_end) or bool(cond())
            except Exception:
                ready = True  # the waiting task evaluates it again and raises there
        if ready:
            self._wake.set()
        self._poll_due = time.perf_counter() + _POLL_EARLY if self._waiting else math.inf

    def _arm_tick(self) -> None:
        """Start the watchdog's period: its timer in ``_TICK`` s, a state from ``_TICK_EARLY`` s."""
        self._tick_handle = self._loop.call_later(_TICK, _resolve, self._tick_fut)
        self._tick_due = time.perf_counter() + _TICK_EARLY

    def _check_abort(self) -> None:
        a = self._pending_abort
        if a is not None:
            raise a

    async def _watchdog(self) -> None:
        """Stale telemetry, lost heartbeat, vehicle leaving OFFBOARD; the status line (2 Hz).

        Runs :meth:`_watch` every ``_TICK`` s: from its own timer, or, while states arrive in
        the loop's thread, from the state callback (:meth:`_early_tick`).
        """
        loop = self._loop
        self._next_status = time.monotonic()
        while True:
            fut = self._tick_fut = loop.create_future()
            self._arm_tick()
            try:
                await fut
            finally:
                self._tick_fut = None
                self._tick_due = math.inf
                self._tick_handle.cancel()
            self._watch()

    def _watch(self) -> None:
        """One run of the watchdog (see :meth:`_watchdog`)."""
        if time.perf_counter() >= self._poll_due:
            self._poll_waits()
        tr = self.transport
        now = time.monotonic()
        phase = self._phase
        active = phase in FLYING or phase in (Phase.ARM, Phase.OFFBOARD, Phase.PRESTREAM, Phase.LANDED)
        hb_vehicle_age = self._heartbeat_vehicle_age()  # every run: it notes when a new one came
        if active:
            timeout = float(self.config.safety.telemetry_timeout)
            age = time.perf_counter() - self._last_rx
            reason = None
            if age > timeout:
                reason = f"stale telemetry: no state for {age:.2f} s (safety.telemetry_timeout = {timeout:g} s)"
            elif tr.heartbeat_age > 3.0 and hb_vehicle_age > 3.0:
                # 3 s of wall clock and of vehicle time: a lockstep simulator slowed down by a
                # loaded machine sends its 1 Hz heartbeat less often than every 3 wall seconds
                # while its states flow (on a vehicle the two clocks run together)
                reason = f"no HEARTBEAT from the vehicle for {tr.heartbeat_age:.1f} s"
            elif phase in FLYING and not self._offboard_confirmed:
                if tr.status.mode == "OFFBOARD" and tr.status.armed:
                    self._offboard_confirmed = True
                    self._event("CONFIRMED", "the heartbeat says armed, OFFBOARD")
                elif now > self._confirm_deadline and self._t > self._confirm_deadline_t:
                    reason = (f"OFFBOARD and arming accepted, but the heartbeat says {tr.status.mode}, "
                              f"{'armed' if tr.status.armed else 'disarmed'}") + self._torque_hint()
            elif phase in FLYING and not (phase is Phase.LAND and self._land_from is None):
                st = tr.status
                if not st.armed and not self._touching_down():
                    # disarmed in the air (a forced disarm, a kill switch): nothing to command
                    by = self._disarm_text()
                    with self._lock:
                        if self._phase in FLYING:
                            self._begin_abort("the vehicle disarmed in flight" + (f" ({by})" if by else ""), "none")
                    return
                if st.mode != "OFFBOARD":
                    with self._lock:
                        if self._phase in FLYING:
                            self._pending_abort = _Abort(f"the vehicle left OFFBOARD (now {st.mode})"
                                                         + self._torque_hint(), "none")
                            self._stop_setpoints()
                            self._set_phase(Phase.ABORT_HOLD if st.mode == "HOLD" else Phase.ABORT_LAND,
                                            f"the vehicle left OFFBOARD by itself (now {st.mode}): "
                                            "setpoints stopped, not fighting it")
                    return
                reason = self._ground_check(phase, st, now)
            if reason is not None:
                with self._lock:
                    self._begin_abort(reason, self.config.safety.on_breach)
        if phase not in _ABORT and self._last_state is not None:
            self._realtime_check(now, active)
        if self.status_file is not None:
            # a terminal: every 0.5 s of wall time (what the user watches); a file or a pipe: every
            # 2 s of flight time, so a lockstep or sped-up flight logs the same lines as a real-time one
            if _isatty(self.status_file):
                if now >= self._next_status:
                    self._status_line()
                    self._next_status = now + 0.5
            elif self._t >= self._next_status_t:
                self._status_line()
                self._next_status_t = self._t + 2.0

    def _torque_hint(self) -> str:
        """Why a vehicle that leaves OFFBOARD in torque mode likely did, when its version was
        unknown (PX4 >= 1.14 ignores SET_ACTUATOR_CONTROL_TARGET, so its offboard setpoints
        time out and it falls to Hold)."""
        why = getattr(self, "_torque_unknown", "")
        if not why or self.config.control.setpoint_mode != "torque":
            return ""
        return (f": torque setpoints (SET_ACTUATOR_CONTROL_TARGET) not taken, most likely a PX4 >= 1.14, "
                f"which removed them (the version was not known before arming: {why})")

    def _touching_down(self) -> bool:
        """In LAND (our descent), within 15 cm of the ground: a vehicle that disarms now has
        landed (PX4's auto-disarm), which :meth:`FlightPlan.touched_down` and :meth:`_disarm` handle."""
        s = self._last_state
        return self._phase is Phase.LAND and s is not None and s.p[2] > self._z_ground - 0.15

    def _disarm_text(self) -> str:
        """The vehicle's newest STATUSTEXT about a disarm (``"Disarmed by external command"``),
        if one came in the last 5 s, else ``""``."""
        now = time.monotonic()
        for t, _, text in reversed(self.transport.status.statustext):
            if now - t > 5.0:
                break
            if "disarm" in text.lower():
                return text
        return ""

    def _ground_check(self, phase: Phase, st, now: float) -> str | None:
        """A vehicle that reports ON_GROUND (fresh EXTENDED_SYS_STATE) for ``_GROUND_S`` of
        wall clock and vehicle time while it should hover or fly the experiment."""
        s = self._last_state
        if (phase in (Phase.SETTLE, Phase.EXPERIMENT) and st.landed_state == MAV_LANDED_STATE_ON_GROUND
                and now - st.extended_time < 1.0 and s is not None):
            if self._ground_since is None:
                self._ground_since = (now, s.t)
                return None
            w0, t0 = self._ground_since
            if now - w0 >= _GROUND_S and s.t - t0 >= _GROUND_S:
                by = self._disarm_text()
                return (f"the vehicle reports it is on the ground (EXTENDED_SYS_STATE ON_GROUND for "
                        f"{now - w0:.1f} s) in {phase.value}, at z = {s.p[2]:.2f} m"
                        + (f" ({by})" if by else ""))
            return None
        self._ground_since = None
        return None

    def _realtime_check(self, now: float, active: bool) -> None:
        """Vehicle time against wall time, per ``_RT_WINDOW`` (see the module docstring)."""
        s = self._last_state
        ref = self._rt_ref
        if ref is None:
            self._rt_ref = self._rt_first = (s.t_rx, s.t)
            return
        dw = s.t_rx - ref[0]
        if dw < self._rt_window_s:
            return
        speed = (s.t - ref[1]) / dw
        self._rt_ref = (s.t_rx, s.t)
        if time.perf_counter() - s.t_rx > 0.5:
            return  # no states now: stale telemetry is the watchdog's business, not real time
        self._rt_windows += 1
        self._rt_min = min(self._rt_min, speed)
        exp = self.realtime_speed
        if exp is not None and speed < _RT_SLOW * exp:
            self._rt_slow += 1
            if active and now - self._rt_warned >= 10.0:
                self._rt_warned = now
                self._event("REALTIME", f"the vehicle's clock ran at {speed:.2f} x real time over the last "
                                        f"{dw:.1f} s, {exp:g} x expected: the vehicle (simulator) is not keeping "
                                        "up; the flight is not what a real-time one would be")

    def realtime_summary(self) -> dict:
        """What ``summary.json`` records about real time (see the module docstring)."""
        out: dict = {"speed_expected": self.realtime_speed, "windows_s": self._rt_window_s,
                     "windows": self._rt_windows, "slow_windows": self._rt_slow,
                     "speed_min": self._rt_min if self._rt_windows else None}
        s, f = self._last_state, self._rt_first
        if s is not None and f is not None and s.t_rx > f[0]:
            out["speed_mean"] = (s.t - f[1]) / (s.t_rx - f[0])
        out["degraded"] = bool(self.realtime_speed is not None and self._rt_slow > 0)
        return out

    def _open_log(self) -> None:
        tr = self.transport
        meta = {"link_info": tr.describe(), **self.meta}
        kw = {"warn": self._log_warning} if "warn" in _flightlog_params() else {}
        try:
            self.log = FlightLog(self.config, self.log_root, link=tr.url, transport=tr.name, mock=self.mock,
                                 meta=meta, **kw)
        except OSError as exc:  # a full disk, a read-only folder: one line, nothing flown
            raise _Fail(f"cannot write the flight log under {self.log_root}: {exc.strerror or exc}") from None
        except Exception as exc:  # FlightLog's own one-line error (LogRootError)
            raise _Fail(" ".join(str(exc).split()) or type(exc).__name__) from None
        self._logging = True
        for t, state, msg in self.events:
            try:
                self.log.event(state, msg, t=t)
            except OSError as exc:
                self._log_failed(exc)
        # the long form of each warning printed short (Prop. 2.2's equal eigenvalues): the log only
        for detail in getattr(self.config, "warning_details", ()):
            self._event("WARNING", detail, quiet=True)
        self._copy_trajectory_file()

    def _copy_trajectory_file(self) -> None:
        """A csv trajectory's file goes into the run folder (``trajectory.csv``) with its SHA-256
        in ``events.log``: the flight as flown (``flight.toml``) names the file by its path, which
        may change after the flight."""
        csv_cfg = getattr(self.config.trajectory, "csv", None)
        path = getattr(self.log, "path", None)
        if csv_cfg is None or path is None:
            return
        import hashlib
        import shutil

        try:
            data = Path(csv_cfg.file).read_bytes()
            shutil.copyfile(csv_cfg.file, Path(path) / "trajectory.csv")
        except OSError as exc:
            self._event("WARNING", f"trajectory CSV not copied to the run folder: {exc.strerror or exc}")
            return
        self._event("TRAJECTORY", f"{csv_cfg.file} copied as trajectory.csv, sha256 "
                                  f"{hashlib.sha256(data).hexdigest()}", quiet=True)

    async def run(self) -> RunResult:
        """Fly the flight; never raises for a flight problem (see :class:`RunResult`)."""
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._main_task = asyncio.current_task()
        self._wake = asyncio.Event()
        self._end_evt = asyncio.Event()
        installed = []
        if self.handle_signals:
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    self._loop.add_signal_handler(sig, self._interrupt, sig.name)
                    installed.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass
        watchdog = None
        status = "completed"
        code = 0
        try:
            try:
                self._open_mocap()
                await self._connect()
                self._open_log()
                watchdog = asyncio.ensure_future(self._watchdog())
                await self._preflight()
                await self._prestream()
                await self._arm()
                await self._offboard()
                await self._flight()
                await self._disarm()
            except asyncio.CancelledError:
                if self._interrupted_connect is None:
                    raise
                status, code = f"aborted: {self._interrupted_connect}", 1
                self._event("FAILED", f"{self._interrupted_connect} while connecting")
            except _Abort as a:
                status, code = await self._handle_abort(a)
            except _Fail as exc:
                status, code = f"error: {exc}", 2
                with self._lock:
                    if self._phase is not Phase.FAILED:
                        self._phase = Phase.FAILED
                self._event("FAILED", str(exc))
            except (LinkError, CommandRejected) as exc:
                # a link problem while flying: same as an abort
                status, code = await self._abort_on_error(str(exc))
            except Exception as exc:  # a bug must still end the flight safely, with a summary
                for block in traceback.format_exception(exc):
                    for line in block.rstrip("\n").splitlines():
                        self._event("TRACEBACK", line, quiet=True)
                status, code = await self._abort_on_error(f"internal error: {type(exc).__name__}: {exc}")
        finally:
            if watchdog is not None:
                watchdog.cancel()
            self.transport.on_state(None)
            for sig in installed:
                try:
                    self._loop.remove_signal_handler(sig)
                except Exception:
                    pass
            self._clear_status()
            summary: dict = {}
            run_dir = None
            if self.log is not None:
                with self._lock:
                    self._logging = False  # a late callback (MAVSDK's thread) must not write
                    try:
                        summary = dict(self.log.close(status=status) or {})
                    except Exception as exc:  # the flight's outcome must not be lost with the log
                        self._log_failed(exc)
                        summary = {}
                run_dir = self.log.path
                summary, code = self._finish_summary(summary, status, code)
            try:
                await self.transport.close()
            except Exception:
                pass
            if self._mocap is not None:
                self._mocap.close()
        return RunResult(status, code, summary, run_dir, list(self.events))

    def _open_mocap(self) -> None:
        """Listen for the motion capture's poses (``link.position_source = "mocap"``)."""
        link = self.config.link
        if getattr(link, "position_source", "px4") != "mocap":
            return
        from offboard.flight.mocap import MocapSource

        try:
            self._mocap = MocapSource(link.mocap_url, time.perf_counter, timeout=self.config.safety.telemetry_timeout)
        except (OSError, ValueError) as exc:
            raise _Fail(str(exc)) from None
        self._event("MOCAP", f"position and velocity from the motion capture on {link.mocap_url} "
                             f"(complementary filter, {self._mocap.fusion.omega:g} rad/s)")

    async def _abort_on_error(self, reason: str) -> tuple[str, int]:
        """An error while flying ends as an abort (``safety.on_breach``); before, as an error."""
        if self._phase in FLYING or self._phase in _ABORT or self.transport.status.armed:
            with self._lock:
                self._begin_abort(reason, self.config.safety.on_breach)
            a = self._pending_abort or _Abort(reason, self.config.safety.on_breach)
            return await self._handle_abort(a)
        self._event("FAILED", reason)
        return f"error: {reason}", 2

    def _finish_summary(self, summary: dict, status: str, code: int) -> tuple[dict, int]:
        """Add the runner's own facts to the summary (and ``summary.json``): the state rate,
        real time, what of the log was lost; a completed flight with an incomplete log exits 3."""
        log = self.log
        st = self._stepper
        extra: dict = {"state_rate_hz_asked": self.telemetry_hz, "state_rate_hz_flown": self.state_hz_flown,
                       "realtime": self.realtime_summary(),
                       # the states the compiled step took and those it handed to _on_state
                       # (None: the Python reference took them all; _state_callback)
                       "compiled_step": None if st is None else dict(zip(("compiled", "reference"), st.counts()))}
        lost_rows = summary.get("log_lost_rows", getattr(log, "lost_rows", None))
        lost_events = summary.get("log_lost_events", getattr(log, "lost_events", None))
        error = summary.get("log_write_error", getattr(log, "write_error", None)) or self._log_error
        if lost_rows is None and self._log_failures:
            lost_rows = self._log_failures  # a lower bound: this side counts failed writes only
        extra["log_lost_rows"] = int(lost_rows or 0)
        extra["log_lost_events"] = int(lost_events or 0)
        extra["log_write_error"] = error
        if self._lost is not None:
            extra["vehicle_lost"] = self._lost
        if self.start_info is not None:
            extra["start"] = self.start_info
        if self._mocap is not None:
            extra["position_source"] = self._mocap.stats()
        # what each SET_MESSAGE_INTERVAL got, and the acks that came after their request ended
        st = self.transport.stats
        extra["stream_setup"] = dict(self.transport.stream_report)
        extra["command_acks"] = {"late": st.late_acks, "second": st.second_acks, "stray": st.stray_acks}
        incomplete = bool(extra["log_lost_rows"] or extra["log_lost_events"] or error)
        if incomplete:
            extra["log_complete"] = False
            if code == 0:
                code = 3
        summary.update(extra)
        if log is not None and "status" in summary:  # summary.json was written: add to it
            update_summary(log.path, extra)
        return summary, code

    async def _handle_abort(self, a: _Abort) -> tuple[str, int]:
        """Command Hold / Land until acknowledged, then follow the vehicle down (Land); all
        bounded (see :meth:`_command_mode`, :meth:`_follow_landing`). Never raises."""
        self._ending = True
        try:
            return await self._handle_abort_steps(a)
        except Exception as exc:
            for block in traceback.format_exception(exc):
                for line in block.rstrip("\n").splitlines():
                    self._event("TRACEBACK", line, quiet=True)
            self._event("FAILED", f"while ending the flight: {type(exc).__name__}: {exc}")
            return f"aborted: {a.reason}; then {type(exc).__name__}: {exc}", 1

    async def _handle_abort_steps(self, a: _Abort) -> tuple[str, int]:
        if a.action in ("land", "hold"):
            mode = Mode.LAND if a.action == "land" else Mode.HOLD
            tr = self.transport
            for attempt in range(3):
                # an accepted mode can still be overridden (MAVSDK's Offboard.stop ends by asking
                # for Hold): command again until the heartbeat shows it, a few times
                ok = await self._command_mode(mode, a.reason)
                if not ok:
                    break
                t_end = time.monotonic() + 3.0
                while time.monotonic() < t_end and tr.status.mode != mode.name and not self._end_now:
                    await self._nap(0.05)
                if tr.status.mode == mode.name or self._end_now:
                    break
                self._event("COMMAND", f"{mode.name} accepted but the heartbeat says {tr.status.mode}; "
                                       "commanding again")
            if ok:
                self._event("ABORTED", f"vehicle in {tr.status.mode}" if tr.status.mode == mode.name
                            else f"{mode.name} accepted, the heartbeat still says {tr.status.mode}")
                if mode is Mode.LAND and not self._end_now:
                    await self._follow_landing()
        elif a.action == "none":
            pass
        status = f"aborted: {a.reason}"
        if self._lost is not None:
            status += f"; {self._lost}"
        return status, 1

    async def _follow_landing(self) -> None:
        """After AUTO.LAND: log on until the vehicle disarms (at most 60 s), or until it has
        rested on the ground for ``_REST_S`` of vehicle time still armed; then disarm it
        (not forced: PX4 refuses that in the air) and say so."""
        tr = self.transport
        t_end = time.monotonic() + 60.0
        rest_since = None
        commanded = False
        while time.monotonic() < t_end and tr.status.armed and not self._end_now:
            await self._nap(0.1)
            lost = self._vehicle_lost()
            if lost is not None:
                self._lost = lost
                self._event("LOST", f"{lost}: no longer following the landing")
                return
            s = self._last_state
            if s is None:
                continue
            still = (abs(s.p[2] - self._z_ground) < 0.1 and max(abs(x) for x in s.v) < 0.05
                     and max(abs(x) for x in s.w) < 0.05)
            if not still:
                rest_since = None
            elif rest_since is None:
                rest_since = s.t
            elif s.t - rest_since >= _REST_S:
                self._event("WARNING", f"on the ground for {_REST_S:g} s but still armed: the vehicle did not "
                                       "disarm by itself (PX4: COM_DISARM_LAND); disarming it")
                await self._safe_disarm()
                commanded = True
                t_dis = time.monotonic() + 3.0  # the heartbeat that says disarmed
                while tr.status.armed and time.monotonic() < t_dis and not self._end_now:
                    await self._nap(0.05)
                break
        if not tr.status.armed:
            self._event("DISARMED", "landed; disarmed on our command" if commanded
                        else "the vehicle landed and disarmed")
        elif time.monotonic() >= t_end:
            self._event("WARNING", "still armed 60 s after LAND was accepted")

    # ----------------------------------------------------------------- phases
    async def _connect(self) -> None:
        tr = self.transport
        self._event(Phase.CONNECT.value, f"{tr.name} link {tr.url}, waiting for a HEARTBEAT "
                                         f"(up to {self.connect_timeout:g} s)")
        try:
            await tr.connect(self.connect_timeout)
        except LinkError as exc:
            raise _Fail(str(exc)) from None
        st = tr.status
        self._event("CONNECTED", f"system {tr.target_system}, mode {st.mode}, "
                                 f"{'armed' if st.armed else 'disarmed'}")
        tr.on_state(self._state_callback())

    async def _preflight(self) -> None:
        self._set_phase(Phase.PREFLIGHT, f"asking for telemetry at {self.telemetry_hz:g} Hz")
        tr = self.transport
        hz = self.telemetry_hz
        streams = {name: 0.0 for name in tr.unused_streams}
        streams.update({name: hz for name in tr.state_streams})
        # motor outputs for the log (rotor saturation time, the thrust figures): with the state
        # up to 250 Hz, so that every row has the outputs of its own instant (at 100 Hz a row's
        # motors were 0-8 ms old, and which rows saw a saturated rotor depended on the phase
        # of the two streams, i.e. on when the flight started)
        streams.update({"SYS_STATUS": 2.0, "EXTENDED_SYS_STATE": 10.0, "ACTUATOR_OUTPUT_STATUS": min(hz, 250.0)})
        try:
            accepted = await self._abortable(tr.request_streams(streams))
        except LinkError as exc:
            raise _Fail(f"stream setup: {exc}") from None
        refused = [n for n, ok in accepted.items() if not ok]
        if refused:
            # each message's own answer (refused, no ack after N tries, ...), not one word for all
            self._event("WARNING", f"stream set-up: not in force: {tr.stream_report_text(refused)}")
        # states at the rate asked for, counted in vehicle time
        n0 = tr.stats.states
        ok = await self._wait(lambda: tr.stats.states - n0 >= 2, 3.0)
        if not ok:
            raise _Fail(f"no state telemetry (ODOMETRY / ATTITUDE_QUATERNION) from {tr.url} within 3 s")
        ok, rate = await self._measure_state_rate(hz)
        if ok and rate < 0.8 * hz:
            # a request may have been lost for good, or the link carries less: ask again once
            self._event("PREFLIGHT", f"state telemetry at {rate:.0f} Hz (vehicle time), {hz:g} Hz asked for: "
                                     "asking again")
            try:
                await self._abortable(tr.request_streams({name: hz for name in tr.state_streams}))
            except LinkError:
                pass
            ok, rate = await self._measure_state_rate(hz)
        floor = state_rate_floor(hz, self.rate_hz)
        if not ok or rate < floor:
            raise _Fail(f"state telemetry at {rate:.0f} Hz (vehicle time), {hz:g} Hz asked for "
                        f"(flown down to {floor:g} Hz)")
        self.state_hz_flown = round(rate, 1)
        if rate < 0.8 * hz:
            st = tr.stats
            self._event("WARNING", f"the link carries states at {rate:.0f} Hz (vehicle time), not the {hz:g} Hz "
                                   f"asked for: flying at {rate:.0f} Hz (the control rate follows the states; floor "
                                   f"{floor:g} Hz). Link so far: {st.states} states, {st.overwritten} replaced "
                                   f"before use, {st.rx_bad} bad frames (lost or overtaken datagrams, or a vehicle "
                                   "that does not deliver the rate)")
        # a fresh heartbeat: within 1.5 s of wall clock or of vehicle time (a lockstep simulator
        # slower than real time sends its 1 Hz heartbeat less often in wall-clock terms)
        ok = await self._wait(lambda: (tr.heartbeat_age < 1.5 or self._heartbeat_vehicle_age() < 1.5)
                              and math.isfinite(tr.status.sys_status_time), 3.0)
        if not ok:
            raise _Fail("no SYS_STATUS from the vehicle within 3 s" if math.isfinite(tr.status.heartbeat_time)
                        else "no fresh HEARTBEAT")
        await self._check_torque_support()
        mocap = self._mocap
        if mocap is not None and not await self._wait(lambda: mocap.fresh(time.perf_counter()), 3.0):
            raise _Fail(f"no motion-capture pose on {mocap.url} within 3 s (link.position_source = \"mocap\"; "
                        f"{mocap.rejected} datagrams rejected)")
        health = self._check_health()
        self._event("PREFLIGHT_OK", f"telemetry {rate:.0f} Hz, {health}, mode {tr.status.mode}, "
                                    f"landed_state {tr.status.landed_state}")

    def _check_health(self) -> str:
        """The preflight health rule of ``safety.sensor_check`` (see the key); returns what passed.

        ``auto`` follows the vehicle's own verdict where it reports one: PX4 sets
        MAV_SYS_STATUS_PREARM_CHECK in SYS_STATUS health when its arming checks pass for the
        current mode (src/modules/mavlink/streams/SYS_STATUS.hpp, ``can_arm_mode_flags``). The
        verdict depends on the mode (in OFFBOARD it is clear until setpoints flow) and a PX4
        just started needs a few seconds ("Preflight Fail: heading estimate not stable"), so it
        is waited for just before the arm (:meth:`_wait_prearm`), after the setpoints started;
        the arm's COMMAND_ACK and PX4's STATUSTEXT reasons then decide (and are reported).
        PX4's per-sensor bits are not required: PX4 SITL without RC reports the RC receiver
        0x10000 unhealthy and arms. ``all`` also requires every enabled sensor healthy (our
        stricter rule), ``off`` checks nothing.
        """
        st = self.transport.status
        mode = self.config.safety.sensor_check
        if mode == "off":
            return "health not checked (safety.sensor_check = \"off\")"
        verdict = st.prearm_reported
        if mode == "all" or not verdict:
            if not st.health_ok:
                why = ("safety.sensor_check = \"all\"" if mode == "all"
                       else "the vehicle reports no arming verdict of its own")
                raise _Fail(f"vehicle not healthy: SYS_STATUS sensors enabled but unhealthy "
                            f"0x{st.unhealthy_bits():x} (our check: {why}; safety.sensor_check = \"off\" skips it)")
            return "sensors healthy"
        bad = st.unhealthy_bits()
        return (("the vehicle's prearm checks pass" if st.prearm_ok else "the vehicle's prearm checks not passed yet")
                + (f" (sensors reported unhealthy 0x{bad:x}: not required, the vehicle decides)" if bad else ""))

    async def _wait_prearm(self) -> None:
        """Before the arm: wait up to :data:`PREARM_WAIT_S` for the vehicle's own verdict (PX4's
        SYS_STATUS prearm bit) where it reports one; if it stays clear, say so and arm anyway:
        the vehicle's answer decides."""
        tr = self.transport
        st = tr.status
        if self.config.safety.sensor_check == "off" or not st.prearm_reported or st.prearm_ok:
            return
        self._event("PREFLIGHT", "waiting for the vehicle's own arming checks (SYS_STATUS prearm bit)")
        if await self._wait(lambda: tr.status.prearm_ok, PREARM_WAIT_S):
            self._event("PREFLIGHT", "the vehicle's prearm checks pass")
            return
        texts = [t for _, sev, t in st.statustext[-3:] if sev <= 4]
        self._event("WARNING", f"the vehicle's own arming checks fail (SYS_STATUS prearm bit clear for "
                               f"{PREARM_WAIT_S:g} s)" + (f": {'; '.join(texts)}" if texts else "")
                    + "; trying the arm: the vehicle decides")

    async def _check_torque_support(self) -> None:
        """Torque mode on an autopilot that cannot take torque setpoints is refused before arming
        (:func:`~offboard.flight.transport.base.torque_support`); ``self._torque_unknown`` says
        why when the answer is not known (PX4's reaction then tells)."""
        self._torque_unknown = ""
        if self.config.control.setpoint_mode != "torque":
            return
        tr = self.transport
        try:
            await self._abortable(tr.request_autopilot_version())
        except LinkError:
            pass
        st = tr.status
        ok, why = torque_support(st.autopilot, st.flight_sw_version, st.capabilities)
        if ok is False:
            raise _Fail(f"torque mode refused: {why}")
        if ok is None:
            self._torque_unknown = why
            self._event("WARNING", f"torque mode: cannot tell whether the vehicle takes SET_ACTUATOR_CONTROL_TARGET "
                                   f"({why}); flying it, PX4 >= 1.14 will leave OFFBOARD")
        else:
            self._event("PREFLIGHT", f"torque setpoints: {why}")

    async def _abortable(self, coro):
        """Await ``coro``, but raise the pending abort (a signal, a breach) as soon as there is
        one, cancelling it (stream set-up over a dead link takes many ack timeouts)."""
        task = asyncio.ensure_future(coro)
        wake = self._wake
        try:
            while not task.done():
                self._check_abort()
                wake.clear()
                waiter = asyncio.ensure_future(wake.wait())
                try:
                    await asyncio.wait({task, waiter}, timeout=_POLL, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    waiter.cancel()
            self._check_abort()
            return task.result()
        finally:
            if not task.done():
                task.cancel()

    async def _measure_state_rate(self, hz: float) -> tuple[bool, float]:
        """(enough states came, their rate in vehicle time, Hz) over ``max(0.5, 20 / hz)`` s."""
        tr = self.transport
        s0 = tr.latest_state()
        n0 = tr.stats.states
        need_t = max(0.5, 20.0 / hz)
        ok = await self._wait(lambda: tr.latest_state().t - s0.t >= need_t, 5.0)
        s1 = tr.latest_state()
        span = s1.t - s0.t
        rate = (tr.stats.states - n0) / span if span > 0 else 0.0
        return ok, rate

    async def _prestream(self) -> None:
        hz = min(self.rate_hz, self.state_hz_flown or self.rate_hz)
        self._set_phase(Phase.PRESTREAM, f"idle setpoints at {hz:g} Hz before OFFBOARD")
        t0 = self._t
        n0 = self.transport.stats.tx_setpoints
        ok = await self._wait(lambda: self._t - t0 >= 0.5 and self.transport.stats.tx_setpoints - n0 >= 0.5 * hz
                              * 0.8, 5.0)
        if not ok:
            raise _Fail("could not stream setpoints for 0.5 s")

    async def _arm(self) -> None:
        tr = self.transport
        if tr.status.armed:
            self._set_phase(Phase.ARM, "already armed")
            return
        await self._wait_prearm()
        self._set_phase(Phase.ARM, "arming")
        t_arm = time.monotonic()
        try:
            await tr.arm()
        except (CommandRejected, LinkError) as exc:
            # PX4 says why in STATUSTEXT ("Arming denied: ..."), sent with or just after the
            # COMMAND_ACK: wait a little for them, then report the warnings since the command
            await asyncio.sleep(0.5)
            texts = [t for ts, sev, t in tr.status.statustext if sev <= 4 and ts >= t_arm - 1.0][-4:]
            if isinstance(exc, LinkError):
                # no ACK in 3 tries: the command may have gone through and only the ACKs been
                # lost (a lossy link), so the vehicle may be armed; disarm it (PX4 acknowledges
                # a disarm of a disarmed vehicle too) before giving up
                self._event("COMMAND", "arm not acknowledged: disarming in case the vehicle armed")
                await self._safe_disarm()
            raise _Fail(f"{exc}" + (f" ({'; '.join(texts)})" if texts else "")) from None
        self._event("ARMED", "arm accepted")

    async def _offboard(self) -> None:
        tr = self.transport
        self._set_phase(Phase.OFFBOARD, "switching to OFFBOARD")
        try:
            await tr.set_mode(Mode.OFFBOARD)
        except (CommandRejected, LinkError) as exc:
            await self._safe_disarm()
            raise _Fail(f"{exc}") from None
        # PX4 acknowledges a mode it has entered; the next HEARTBEATs (1 Hz) must confirm it
        # (the watchdog aborts otherwise), but the take-off need not wait for them.
        self._confirm_deadline = time.monotonic() + 2.5  # wall clock and vehicle time (see _watch)
        self._confirm_deadline_t = self._t + 2.5
        s = tr.latest_state()
        _, _, yaw = quat_to_euler(s.q)
        with self._lock:
            self.controller.reset()
            self.controller.landed = False
            on_ground = tr.status.landed_state == MAV_LANDED_STATE_ON_GROUND or s.p[2] > -0.2
            # the plan notes where LAND will put it back (NED z of the ground)
            message = self.plan.begin_takeoff(self._t_last if self._t_last is not None else 0.0, s.p, yaw, on_ground)
            self._set_phase(Phase.TAKEOFF, message)

    async def _safe_disarm(self) -> None:
        try:
            await self.transport.disarm()
        except Exception as exc:
            self._event("COMMAND", f"disarm failed: {exc}")

    async def _flight(self) -> None:
        tr = self.transport
        await self._wait(lambda: self._phase is Phase.LANDED or (self._phase is Phase.LAND and self._land_from is None),
                         phase_only=True)
        if self._phase is Phase.LAND:  # landing = "command"
            await self._command_mode(Mode.LAND, "end of the experiment")
            if not await self._wait(lambda: not tr.status.armed, 120.0):
                raise _Abort("AUTO.LAND did not end disarmed within 120 s", "land")

    async def _disarm(self) -> None:
        tr = self.transport
        if not tr.status.armed:
            self._set_phase(Phase.DISARMED, "landed and disarmed by the vehicle")
            return
        # idle setpoints flow in LANDED; wait for the vehicle's land detector (PX4 refuses to
        # disarm in the air), then disarm
        t0 = self._t
        await self._wait(lambda: self._t - t0 >= 0.3 and (
            tr.status.landed_state == MAV_LANDED_STATE_ON_GROUND or self._t - t0 >= 5.0), 15.0)
        for attempt in range(20):
            try:
                await tr.disarm()
                break
            except CommandRejected as exc:
                self._event("COMMAND", f"disarm refused (try {attempt + 1}): {exc}; retrying")
            except LinkError as exc:
                self._event("COMMAND", f"disarm not acknowledged (try {attempt + 1}): {exc}; retrying")
            await asyncio.sleep(0.5)
            self._check_abort()
        else:
            raise _Abort("the vehicle refused to disarm on the ground", "land")
        await self._wait(lambda: not tr.status.armed, 2.0)
        self._set_phase(Phase.DISARMED, "flight complete")


def _flightlog_params() -> frozenset:
    import inspect

    try:
        return frozenset(inspect.signature(FlightLog).parameters)
    except (TypeError, ValueError):
        return frozenset()


def _isatty(f) -> bool:
    try:
        return f.isatty()
    except Exception:
        return False


def run_event_loop(coro):
    """Run a coroutine to completion in a new event loop: uvloop's where it is installed.

    The flight's loop wakes up at every state (250-1000 Hz): on this VM a wake-up of asyncio's
    own selector loop costs 30-50 us of CPU, uvloop's (libuv) less; measured with
    ``bench fly_latency``, pymavlink at 250 Hz, 6 alternating runs each: median 4.8 % of a
    core with asyncio's loop, 4.2 % with uvloop, the same p99 latency. Without uvloop (it
    has no Windows build) the standard loop runs the same code.
    """
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


def run_flight(config, transport: Transport, **kwargs) -> RunResult:
    """``FlightRunner(config, transport, **kwargs).run()`` in :func:`run_event_loop`."""
    return run_event_loop(FlightRunner(config, transport, **kwargs).run())
