"""The flight plan: which setpoint the law tracks in each phase of a flight (pure: no I/O, no clock).

::

    OFFBOARD -> TAKEOFF -> SETTLE -> EXPERIMENT -> LAND -> LANDED

:class:`FlightPlan` is the one owner of a flight's setpoints. Each call of
:meth:`FlightPlan.update` takes one state sample (vehicle time ``t``, NED position and velocity)
and what the vehicle reports, and returns the phase and the setpoint the controller
(:class:`~offboard.flight.controller.FlightController`) tracks at that sample, with the
transitions it made (and the warnings they carry) for the caller to record. It reads no clock
(all times are the samples' vehicle time, s) and sends nothing: the runner
(:mod:`offboard.flight.runner`) sequences the link around it, and the in-process campaign engine
(:mod:`offboard.campaign.inproc`) steps the same plan without one.

- TAKEOFF (:meth:`FlightPlan.begin_takeoff`): the take-off ramp
  (:func:`~offboard.flight.trajectory.make_takeoff`, at ``trajectory.takeoff_speed``) from where
  the vehicle stands to the start point; done once the ramp has ended and the vehicle is within
  15 cm of the start point (or 10 s after the ramp: a WARNING).
- SETTLE: hold the start point (the trajectory at t = 0) for ``flight.settle_time`` and until the
  vehicle is within :data:`SETTLED_M` of it and slower than :data:`SETTLED_MS` (at most
  :data:`SETTLE_MORE` s more, then on with a WARNING); :attr:`FlightPlan.start_info` says how
  (``summary.json``'s ``start``).
- EXPERIMENT: the trajectory at ``t - t_0`` for ``flight.duration`` s, with the flight's
  ``[excitation]`` (issue 18) added at the experiment's clock.
- LAND (``landing = "offboard"``): brake a vehicle still in motion at :data:`BRAKE` m/s^2, then
  descend at ``min(takeoff_speed, 1)`` m/s to 30 cm below the ground, then on at a quarter of the
  speed down to :data:`PRESS_DEPTH` below it; past the end of the descent the thrust is pressed
  down to half the hover thrust (:meth:`FlightPlan.press_down`); on the ground by the vehicle's
  land detector, by height and speed, or pressed down (:meth:`FlightPlan.touched_down`) ->
  LANDED (no setpoint: the rotors idle). With ``landing = "command"`` the plan gives no setpoint
  in LAND (the caller commands AUTO.LAND).

Units: SI, world NED, vehicle time in s.
"""

from __future__ import annotations

import enum
import math
from typing import Callable

from offboard.flight.trajectory import Setpoint, TakeoffRamp, make_takeoff, make_trajectory

__all__ = ["Phase", "FlightPlan", "PlanStep", "BRAKE", "SETTLED_M", "SETTLED_MS", "SETTLE_MORE", "PRESSED_S",
           "PRESS_DEPTH"]

BRAKE = 2.0  # m/s^2, deceleration of LAND when the experiment ends in motion
SETTLED_M = 0.03  # m: SETTLE ends (after flight.settle_time) within this of the start point ...
SETTLED_MS = 0.05  # m/s: ... and slower than this (at rest: the experiment starts from rest)
SETTLE_MORE = 10.0  # s: SETTLE waits at most this long past flight.settle_time, then goes on and says so
#: s the vehicle must stay "pressed down" (see FlightPlan.touched_down) to count as landed
PRESSED_S = 1.0
#: m below the take-off height the landing setpoint presses down to at most (see FlightPlan.land_setpoint)
PRESS_DEPTH = 1.0
_NAN3 = (math.nan, math.nan, math.nan)


class Phase(str, enum.Enum):
    """Flight states (the ``phase`` column of the log); the plan moves among TAKEOFF .. LANDED,
    the runner sets the others."""

    CONNECT = "CONNECT"
    PREFLIGHT = "PREFLIGHT"
    PRESTREAM = "PRESTREAM"
    ARM = "ARM"
    OFFBOARD = "OFFBOARD"
    TAKEOFF = "TAKEOFF"
    SETTLE = "SETTLE"
    EXPERIMENT = "EXPERIMENT"
    LAND = "LAND"
    LANDED = "LANDED"
    DISARMED = "DISARMED"
    ABORT_HOLD = "ABORT_HOLD"
    ABORT_LAND = "ABORT_LAND"
    ABORT = "ABORT"  # aborted, nothing to command (the vehicle disarmed in flight)
    FAILED = "FAILED"

    # Enum's own __hash__ is Python code (hash of the name); ``phase in FLYING`` runs a few
    # times per control step. Name and value are the same string, so this is the same hash.
    __hash__ = str.__hash__


class PlanStep:
    """What :meth:`FlightPlan.update` decided for one state sample.

    Attributes
    ----------
    phase : Phase
        The phase the sample belongs to (after the transitions of this sample).
    setpoint : Setpoint or None
        What the law tracks now; None: no command (LANDED; LAND flown by AUTO.LAND).
    excitation : tuple of 3 floats or None
        ``[excitation]`` added at this sample (EXPERIMENT only; None without one).
    events : list of (Phase or str, str)
        The transitions made (a :class:`Phase` and its message) and warnings (``"WARNING"``,
        message), in order, to record with the sample's time.
    """

    __slots__ = ("phase", "setpoint", "excitation", "events")

    def __init__(self, phase: Phase, setpoint, excitation=None, events=None):
        self.phase = phase
        self.setpoint = setpoint
        self.excitation = excitation
        self.events = events if events is not None else []


class FlightPlan:
    """Phase -> setpoint of one flight (see the module docstring).

    Parameters
    ----------
    config : FlightConfig
        Its ``trajectory`` (start point, take-off speed, kind), ``flight`` (settle time,
        duration) and ``excitation`` sections are used.
    trajectory : callable or None
        ``gen(t) -> Setpoint`` of the experiment; None: the flight file's,
        ``make_trajectory(config.trajectory)``. The plan is its only user (the controller
        has none: it tracks the setpoint each step is given).
    hover_thrust : float
        Normalized thrust that holds the weight, ``m g / (4 T_max)``
        (:meth:`FlightController.hover_command_thrust`).
    velocity_correction : callable, optional
        ``() -> (3,) floats``: the correction the position loop adds to the measured velocity
        (m/s, NED; ``PositionController.velocity_correction``), read when SETTLE judges the
        speed; default zeros.
    landing : {"offboard", "command"}
        Descend in OFFBOARD with the plan's setpoints, or leave LAND to AUTO.LAND.
    """

    def __init__(self, config, trajectory, hover_thrust: float,
                 velocity_correction: Callable[[], tuple] | None = None, landing: str = "offboard"):
        if landing not in ("offboard", "command"):
            raise ValueError("landing must be 'offboard' or 'command'")
        self.config = config
        if trajectory is None:
            trajectory = make_trajectory(config.trajectory)
        self.trajectory = trajectory
        self.hover_thrust = float(hover_thrust)
        self._vcorr = velocity_correction or (lambda: (0.0, 0.0, 0.0))
        self.landing = landing
        self._exc = getattr(config, "excitation", None)
        self.phase = Phase.OFFBOARD
        self.phase_t0 = 0.0  # vehicle time the current phase began, s
        self.exp_t0 = 0.0  # vehicle time of the experiment's t = 0, s
        self.ramp: TakeoffRamp = None  # type: ignore[assignment]  # set by begin_takeoff, before TAKEOFF
        self.takeoff_deadline = math.inf
        self.hold_sp: Setpoint | None = None
        #: (p0, v0, a, t_b, p_stop, yaw, speed, z_end) of our descent; None: none (AUTO.LAND)
        self.land_from: tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], float, tuple[float, ...],
                              float, float, float] | None = None
        #: NED z of the ground (where LAND puts the vehicle back); 0 if it took off in the air
        self.z_ground = 0.0
        self.landed_since: float | None = None
        self.pressed_since: float | None = None
        self.press_t0: float | None = None
        self.touchdown_why = ""
        #: how the experiment started (summary.json "start"): settled or not, distance, speed, wait
        self.start_info: dict | None = None

    # ----------------------------------------------------------------- take-off
    def begin_takeoff(self, t: float, p, yaw: float, on_ground: bool) -> str:
        """Enter TAKEOFF at vehicle time ``t`` (s) from position ``p`` (NED m) and yaw ``yaw``
        (rad); ``on_ground``: the vehicle stands on the ground (its land detector, or less than
        20 cm up), whose z LAND returns to. Returns the transition's message."""
        self.z_ground = float(p[2]) if on_ground else 0.0
        self.ramp = make_takeoff(self.config.trajectory, p, yaw)
        self.takeoff_deadline = self.ramp.duration + 10.0
        self.phase = Phase.TAKEOFF
        self.phase_t0 = t
        return (f"to {tuple(round(v, 3) for v in self.ramp.target)} at "
                f"{self.config.trajectory.takeoff_speed:g} m/s ({self.ramp.duration:.1f} s)")

    def _enter(self, phase: Phase, t: float, message: str, events: list) -> None:
        self.phase = phase
        self.phase_t0 = t
        events.append((phase, message))

    # ----------------------------------------------------------------- one sample
    def update(self, s, on_ground: Callable[[], bool] | bool = False, last_thrust: float | None = None) -> PlanStep:
        """The phase and setpoint at state sample ``s`` (``t`` vehicle time s, ``p``, ``v`` NED).

        Parameters
        ----------
        s
            The state (e.g. :class:`~offboard.flight.transport.base.StateSample`).
        on_ground : bool or callable
            The vehicle's land detector says ON_GROUND (fresh); read in LAND only.
        last_thrust : float or None
            The thrust of the previous command, normalized (LAND's pressed-down rule).

        Returns
        -------
        PlanStep
        """
        phase = self.phase
        events: list = []
        t = s.t
        tp = round(t - self.phase_t0, 9)
        if phase is Phase.TAKEOFF:
            ramp = self.ramp
            sp = ramp(tp)
            d = math.dist(s.p, ramp.target)
            if tp >= ramp.duration and (d < 0.15 or tp >= self.takeoff_deadline):
                if d >= 0.15:
                    events.append(("WARNING", f"start point not reached after {tp:.1f} s (still {d:.2f} m away)"))
                self._enter(Phase.SETTLE, t, f"at the start point ({d * 100:.1f} cm), hovering "
                                             f"{self.config.flight.settle_time:g} s", events)
                self.hold_sp = self.trajectory(0.0)
                sp = self.hold_sp
        elif phase is Phase.SETTLE:
            sp = self.hold_sp  # type: ignore[assignment]  # set on entering SETTLE
            settle = self.config.flight.settle_time
            if tp >= settle:
                # settled: within 3 cm of the start point and slower than 0.05 m/s (the experiment
                # starts from rest, as the thesis's); at most SETTLE_MORE s more, then go on and
                # say so (events.log and summary.json "start")
                d = math.dist(s.p, sp.p_d)
                # the speed of the velocity the position loop feeds back (the estimate made
                # consistent with the position: PX4 SITL's EKF2 velocity was 0.3-0.7 m/s off the
                # rate of its own position while that position stood still)
                bx, by, bz = self._vcorr()
                speed = math.sqrt((s.v[0] + bx) ** 2 + (s.v[1] + by) ** 2 + (s.v[2] + bz) ** 2)
                settled = d < SETTLED_M and speed < SETTLED_MS
                if not settled:
                    if tp < settle + SETTLE_MORE:
                        return PlanStep(phase, self.hold_sp, None, events)
                    events.append(("WARNING", f"not settled after {tp:.1f} s ({d * 100:.1f} cm, {speed:.2f} m/s; "
                                              f"the rule: within {SETTLED_M * 100:g} cm and below "
                                              f"{SETTLED_MS:g} m/s)"))
                self.start_info = {"settled": settled, "distance_cm": round(d * 100.0, 2),
                                   "speed_m_s": round(speed, 3), "settle_s": round(tp, 3),
                                   "rule": {"distance_cm": SETTLED_M * 100.0, "speed_m_s": SETTLED_MS,
                                            "wait_max_s": settle + SETTLE_MORE}}
                self._enter(Phase.EXPERIMENT, t, f"{self.config.trajectory.kind}, "
                                                 f"{self.config.flight.duration:g} s, starting "
                                                 f"{d * 100:.1f} cm from the start point", events)
                self.exp_t0 = t
                sp = self.trajectory(0.0)
        elif phase is Phase.EXPERIMENT:
            te = round(t - self.exp_t0, 9)
            if te >= self.config.flight.duration:
                last = self.trajectory(self.config.flight.duration)
                self._start_landing(t, last, events)
                if self.land_from is None:
                    return PlanStep(self.phase, None, None, events)  # landing = "command": AUTO.LAND flies it
                sp = self.land_setpoint(0.0)
            else:
                sp = self.trajectory(te)
        elif phase is Phase.LAND:
            if self.land_from is None:
                return PlanStep(phase, None, None, events)  # AUTO.LAND flies it
            sp = self.land_setpoint(tp)
            if self.touched_down(s, sp, on_ground, last_thrust):
                self._enter(Phase.LANDED, t, "on the ground: rotors to idle, disarming"
                            + (f" ({self.touchdown_why})" if self.touchdown_why else ""), events)
                return PlanStep(Phase.LANDED, None, None, events)
        else:
            return PlanStep(phase, None, None, events)
        ex: tuple[float, ...] | None = None
        if self._exc is not None and self.phase is Phase.EXPERIMENT:
            # [excitation] (issue 18): exc[k] added to the axis's rate setpoint (body-rate
            # mode) or normalized torque (torque mode) inside the controller, before the
            # envelope clamp; k from the experiment's clock (ExcitationConfig.at)
            e = self._exc
            exl = [0.0, 0.0, 0.0]
            exl[e.index] = e.at(round(t - self.exp_t0, 9))
            ex = tuple(exl)
        return PlanStep(self.phase, sp, ex, events)

    # ----------------------------------------------------------------- landing
    def _start_landing(self, t: float, last: Setpoint, events: list) -> None:
        if self.landing == "command":
            self.land_from = None
            self._enter(Phase.LAND, t, "setpoints stopped, commanding AUTO.LAND", events)
            return
        speed = min(self.config.trajectory.takeoff_speed, 1.0)
        z_end = self.z_ground + 0.3  # 30 cm below the ground: the controller presses it down gently
        p0 = tuple(float(x) for x in last.p_d)
        v0 = tuple(float(x) for x in last.v_d)
        v = math.sqrt(v0[0] ** 2 + v0[1] ** 2 + v0[2] ** 2)
        # a trajectory that ends in motion (a circle) is first braked to rest at BRAKE m/s^2
        t_b = v / BRAKE if v > 0.05 else 0.0
        a = tuple(-BRAKE * x / v for x in v0) if t_b > 0.0 else (0.0, 0.0, 0.0)
        p_stop = tuple(p0[i] + v0[i] * t_b + 0.5 * a[i] * t_b * t_b for i in range(3))
        self.land_from = (p0, v0, a, t_b, p_stop, float(last.yaw_d), speed, z_end)
        self.landed_since = None
        self.pressed_since = None
        self.press_t0 = None
        self._enter(Phase.LAND, t, (f"braking from {v:.1f} m/s for {t_b:.1f} s, then " if t_b else "")
                    + f"descending in OFFBOARD at {speed:g} m/s", events)

    def land_setpoint(self, tp: float) -> Setpoint:
        """The descent's setpoint ``tp`` s after LAND began (braking, descent, pressing down)."""
        p0, v0, a, t_b, p_stop, yaw, speed, z_end = self.land_from  # type: ignore[misc]  # set in LAND
        tp = max(tp, 0.0)
        if tp < t_b:
            p = tuple(p0[i] + v0[i] * tp + 0.5 * a[i] * tp * tp for i in range(3))
            v = tuple(v0[i] + a[i] * tp for i in range(3))
            # tuples: the plan's landing setpoints are 3-sequences of floats, as the controller reads them
            return Setpoint(p, v, a, yaw, 0.0)  # type: ignore[arg-type]
        x, y, z0 = p_stop
        z = z0 + speed * (tp - t_b)
        vz = speed
        if z >= z_end:
            # past the end (30 cm below the ground): on down at a quarter of the speed to
            # PRESS_DEPTH below the ground, so that a vehicle whose height estimate is off
            # (PX4 SITL's EKF2: up to 1 m, issue 13) is still pressed down to low thrust, which
            # PX4's land detector and touched_down recognise; a vehicle still in the air
            # descends on at a quarter of the speed
            t_end = (z_end - z0) / speed
            z = z_end + 0.25 * speed * (tp - t_b - t_end)
            vz = 0.25 * speed
            z_floor = self.z_ground + PRESS_DEPTH
            if z >= z_floor:
                z, vz = z_floor, 0.0
        return Setpoint((x, y, z), (0.0, 0.0, vz), (0.0, 0.0, 0.0), yaw, 0.0)  # type: ignore[arg-type]  # tuples

    def press_down(self, s, sp: Setpoint, cmd) -> None:
        """Past the end of the descent (the setpoint 30 cm below the ground), lower ``cmd``'s
        thrust to half the hover thrust over 1 s, whatever the height estimate says, while the
        vehicle does not descend faster than 0.5 m/s: on the ground this ends the landing in
        about 2 s (PX4 SITL: EKF2's height drifted by 0.2 m/s on the ground and the position
        loop kept the thrust near hover for 10 s); a vehicle still in the air that starts to
        fall gets its thrust back at once (at most 0.5 m/s of descent)."""
        end = self.land_from[7] if self.land_from is not None else math.inf
        if sp.p_d[2] < end:
            self.press_t0 = None
            return
        if self.press_t0 is None:
            self.press_t0 = s.t
        if s.v[2] >= 0.5:
            return
        hover = self.hover_thrust
        cap = hover * max(0.5, 1.0 - 0.5 * (s.t - self.press_t0))
        if cmd.thrust_norm > cap:
            cmd.thrust_norm = cap

    def touched_down(self, s, sp: Setpoint | None, on_ground: Callable[[], bool] | bool = False,
                     last_thrust: float | None = None) -> bool:
        """On the ground, by any of: the vehicle's land detector (``on_ground``: EXTENDED_SYS_STATE
        ON_GROUND, fresh); within 8 cm of the take-off height and slower than 0.15 m/s for 0.5 s;
        or pressed down: the descent setpoint has reached its end (30 cm below the ground), the
        commanded thrust ``last_thrust`` is below 80 % of the hover thrust (``m g / (4 T_max)``)
        and the vertical speed below 0.5 m/s, for :data:`PRESSED_S` s. The last rule does not
        trust the position estimate's height: PX4 SITL's EKF2 was seen to put a vehicle resting
        on the ground 0.3 m below and up to 1.8 m above its take-off height, while its own land
        detector stayed "in air" (our descent's thrust hovered near its low-thrust threshold),
        so the landing never ended (issue 13). A vehicle in the air cannot stay slower than
        0.5 m/s at 80 % of its hover thrust for a second (it falls: 0.2 g for 1 s is 2 m/s)."""
        self.touchdown_why = ""
        gr = on_ground() if callable(on_ground) else bool(on_ground)
        v2 = s.v[0] ** 2 + s.v[1] ** 2 + s.v[2] ** 2
        near = s.p[2] > self.z_ground - 0.08 and v2 < 0.15 ** 2
        if gr or near:
            if self.landed_since is None:
                self.landed_since = s.t
            return gr or s.t - self.landed_since >= 0.5
        self.landed_since = None
        end = self.land_from[7] if self.land_from is not None else math.inf
        pressed = (sp is not None and last_thrust is not None and sp.p_d[2] >= end and abs(s.v[2]) < 0.5
                   and last_thrust < 0.8 * self.hover_thrust)
        if not pressed:
            self.pressed_since = None
            return False
        if self.pressed_since is None:
            self.pressed_since = s.t
        if s.t - self.pressed_since >= PRESSED_S:
            self.touchdown_why = (f"pressed down: thrust {last_thrust:.2f} < 80 % of the hover thrust, "
                                  f"|v_z| < 0.5 m/s for {PRESSED_S:g} s; z estimate "
                                  f"{s.p[2] - self.z_ground:+.2f} m from the take-off height")
            return True
        return False
