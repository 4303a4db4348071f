"""The ``inproc`` campaign engine: one flight in one process, no sockets, no asyncio.

:func:`fly_inproc` flies a flight file the way ``offboard fly --mock --lockstep`` does, with the
same parts, stepped by one loop instead of two processes talking MAVLink over UDP:

- the flight plan (:class:`~offboard.flight.plan.FlightPlan`: take-off, settle, experiment,
  landing) and the law (:class:`~offboard.flight.controller.FlightController`), as the runner
  (:mod:`offboard.flight.runner`) steps them at each state, with the runner's envelope
  (:func:`~offboard.flight.runner.envelope_breach`);
- the mock's autopilot and physics (:class:`mock_fcu.px4_autopilot.SimulatedPX4`: the commander,
  land detector, PX4's rate controller and yaw torque filter, allocation, and
  :class:`~offboard.vehicles.multirotor.Multirotor` at 1 kHz), with the parameters the mock FCU
  starts with (:func:`mock_fcu.params.default_param_defs` + those ``offboard fly --mock`` passes).

What the link does to the numbers is reproduced where it changes them (the lockstep mock and
the pymavlink transport, ``mock_fcu/server.py`` and ``offboard/flight/transport``):

- the state is the snapshot at the end of the physics step at each telemetry instant (the grid
  ``k / telemetry_hz`` of the simulation clock), carried as ATTITUDE_QUATERNION (``time_boot_ms``
  uint32, ``q``, body rates: float32) and LOCAL_POSITION_NED (position, velocity: float32); the
  vehicle time is ``time_boot_ms * 1e-3``;
- the rotor outputs of the log are ACTUATOR_OUTPUT_STATUS's: ``int(1000.5 + 1000 f)`` us of the
  same instant, read back as ``(pwm - 1000) / 1000``;
- the answer (SET_ATTITUDE_TARGET: body rates and thrust as float32; SET_ACTUATOR_CONTROL_TARGET
  in torque mode: controls float32) acts from the next physics step, as at a lockstep barrier;
- the log's values are what ``timeseries.csv`` holds (``%.9g``, ``t`` ``%.10g``), from which
  :func:`offboard.flight.metrics.summarize` computes ``summary.json``'s metrics.

So on a deterministic flight (no noise, seeded) the metrics are those of ``offboard fly --mock
--lockstep`` to 1e-6 (``tests/test_campaign_inproc.py``). What the engine leaves out: the
pre-flight (stream set-up, rate measurement, prearm wait: the vehicle rests on the ground in
them; here it is armed at ``t = 1 s`` and switched to OFFBOARD 0.1 s later), the wall clock
(the runner's stale-telemetry and heartbeat watchdogs, real-time checks) and the disarm after
landing; by default the flight ends with the experiment (``land=True`` flies the descent too).

Dependencies: ``offboard.campaign`` imports the pure classes of ``mock_fcu`` (the autopilot,
its parameter store), the one exception to "nothing in ``offboard`` imports ``mock_fcu``"
(docs/ARCHITECTURE.md); there is no cycle: ``mock_fcu`` never imports ``offboard.campaign``.
"""

from __future__ import annotations

import math
import struct
from typing import Any, Mapping

import numpy as np

from mock_fcu.params import ParamStore, default_param_defs
from mock_fcu.px4_autopilot import LANDED_ON_GROUND, GeoReference, SimulatedPX4, pwm_output_us
from mock_fcu.vehicle_fsm import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, MavResult
from offboard.flight.controller import FlightController, quat_to_euler
from offboard.flight.metrics import summarize
from offboard.flight.plan import FlightPlan, Phase
from offboard.flight.runner import envelope_breach
from offboard.flight.trajectory import make_trajectory
from offboard.flight.transport.base import PWM_MAX_US, PWM_MIN_US

__all__ = ["fly_inproc", "mock_params", "LOG_COLUMNS"]

#: the columns :func:`fly_inproc` logs (those :func:`~offboard.flight.metrics.summarize` reads)
LOG_COLUMNS = ("t", "x", "y", "z", "x_d", "y_d", "z_d", "yaw", "yaw_sp", "motor1", "motor2", "motor3", "motor4",
               "phase")
#: vehicle time (s) of the arm and of the switch to OFFBOARD (the vehicle rests before both)
T_ARM = 1.0
T_OFFBOARD = 1.1
#: s the vehicle may report ON_GROUND in SETTLE / EXPERIMENT before the flight is aborted (the runner's)
_GROUND_S = 1.0
#: PX4's custom main mode OFFBOARD and base mode CUSTOM_MODE_ENABLED (DESIGN.md)
_MAIN_OFFBOARD = 6.0
_BASE_CUSTOM = 1.0
_HOME = (47.397742, 8.545594, 488.0)  # mock_fcu.server.Config.home
_f32 = struct.Struct("<3f")
_f32_4 = struct.Struct("<4f")
_PWM_SPAN = PWM_MAX_US - PWM_MIN_US
_FLYING = frozenset({Phase.TAKEOFF, Phase.SETTLE, Phase.EXPERIMENT, Phase.LAND})


class _State:
    """A state sample as the transport gives it (:class:`~offboard.flight.transport.base.StateSample`)."""

    __slots__ = ("stamp_ms", "t", "p", "v", "q", "w")

    def __init__(self, stamp_ms, t, p, v, q, w):
        self.stamp_ms, self.t, self.p, self.v, self.q, self.w = stamp_ms, t, p, v, q, w


def mock_params(config, airframe, mock_options: Mapping[str, Any] | None = None) -> ParamStore:
    """The parameters ``offboard fly --mock`` starts the mock FCU with (``OffboardMock.command``).

    The mock's defaults for the airframe (:func:`mock_fcu.params.default_param_defs` with the
    flight's ``[mock]`` saturation, integrator and noise), then ``COM_OBL_RC_ACT`` from
    ``safety.on_breach``, then a gains file's ``[px4]`` table (``--gains``), then
    ``mock_options["params"]`` (NAME -> value, as ``--param``).
    """
    m = config.mock
    opts = dict(mock_options or {})
    defs = default_param_defs(airframe, saturation=float(opts.get("saturation", m.saturation)),
                              integrator=opts.get("integrator", m.integrator),
                              noise=bool(opts.get("noise", m.noise)), sysid=1)
    params: dict = {"COM_OBL_RC_ACT": 4 if config.safety.on_breach == "land" else 5}
    gains = getattr(config, "gains_path", None)
    if gains:
        from offboard.flight.config import read_gains_file  # as offboard fly --mock: not the tuning stack

        params.update(sorted(read_gains_file(gains).get("px4", {}).items()))
    params.update(opts.get("params") or {})
    return ParamStore(defs, params)


def _mock_airframe(config):
    """The airframe the mock loads for the flight (``--airframe``: the flight's file)."""
    from offboard.vehicles.airframe import default_airframe_path, load_airframe

    af = config.flight.airframe
    return load_airframe(str(default_airframe_path()) if af == "antx" else af)


#: the columns logged as ``timeseries.csv`` holds them (``%.9g``) and the metrics read them back
#: (converted once at the end of the flight: the values are logged raw meanwhile)
_G9_COLUMNS = ("x", "y", "z", "x_d", "y_d", "z_d", "yaw", "yaw_sp")


def fly_inproc(config, *, airframe=None, mock_options: Mapping[str, Any] | None = None, seed: int | None = None,
               timeseries: bool = False, land: bool = False, max_time: float | None = None,
               initial_pose=None, setpoint_link=None) -> dict:
    """Fly ``config`` in this process (see the module docstring); returns its metrics.

    Parameters
    ----------
    config : FlightConfig
        The flight (``offboard.flight.config.load_flight``); the controller flies its
        ``airframe`` (the model), as ``offboard fly`` does.
    airframe : Airframe, optional
        The vehicle the physics integrates (a campaign's dispersed plant); default the flight's
        airframe file, as the mock loads it.
    mock_options : mapping, optional
        The mock's settings beyond the flight's ``[mock]`` table: ``saturation``, ``integrator``,
        ``noise``, ``seed``, ``params`` (NAME -> value, as ``mock-fcu --param``), ``physics_rate``
        (Hz, default 1000), ``home`` (lat, lon, alt).
    seed : int, optional
        Seeds the physics (noise, gusts); default ``mock_options["seed"]``, else ``[mock] seed``.
    timeseries : bool
        Also return the logged columns (:data:`LOG_COLUMNS`) as ``"timeseries"`` (arrays).
    land : bool
        Fly the descent after the experiment until the plan says LANDED (default: stop at the
        end of the experiment, which is all the metrics judge).
    max_time : float, optional
        Vehicle seconds after which the flight is cut off as ``"timeout"`` (default: the
        take-off, settle and experiment times plus 60 s).
    initial_pose : tuple, optional
        ``(N, E, YAW_DEG)``: the vehicle rests there at boot (m, m, deg), as ``mock-fcu
        --initial-pose`` puts it (:func:`mock_fcu.server.place_on_ground`); default the origin,
        heading north; ``(N, E, YAW_DEG, ROLL_DEG, PITCH_DEG)``: tilted.
    setpoint_link : tuple, optional
        ``(latency_s, jitter_s, loss)``: the setpoints reach the vehicle late or not at all, in
        vehicle time, seeded by ``seed``, as ``mock-fcu --setpoint-link`` does
        (:class:`offboard.link.netem.SetpointLink`).

    Returns
    -------
    dict
        :func:`offboard.flight.metrics.summarize` of the rows (``summary.json``'s metrics), plus
        ``status`` (``"completed"``, ``"aborted: REASON"``, ``"timeout: ..."``), ``rows``,
        ``start`` (how the experiment started), ``engine`` (``"inproc"``), ``sim_time_s`` (vehicle
        seconds flown) and, with ``timeseries``, the columns.
    """
    opts = dict(mock_options or {})
    vehicle = airframe if airframe is not None else _mock_airframe(config)
    params = mock_params(config, vehicle, opts)
    if seed is None:
        seed = opts.get("seed", config.mock.seed)
    physics_hz = float(opts.get("physics_rate", 1000.0))
    telemetry_hz = float(config.link.telemetry_hz)
    div = max(1, int(round(physics_hz / 250.0)))  # mock-fcu --control-rate 250 (its default)
    sim = SimulatedPX4(vehicle, params, seed=None if seed is None else int(seed), dt=1.0 / physics_hz,
                       control_div=div, geo=GeoReference(*opts.get("home", _HOME)))
    if initial_pose is not None:
        from mock_fcu.server import place_on_ground  # the mock's own placement

        place_on_ground(sim, initial_pose)
    if setpoint_link is not None:
        from offboard.link.netem import SetpointLink  # the mock's own (mock_fcu.server.MockFCU)

        SetpointLink(sim, *setpoint_link, seed=int(seed or 0))
    # the telemetry grid: one state per 1 / telemetry_hz s (mock_fcu.server.Link.set_interval)
    n_per = int(round(physics_hz / telemetry_hz))
    if n_per < 1 or abs(n_per / physics_hz - 1.0 / telemetry_hz) > 1e-12:
        raise ValueError(f"link.telemetry_hz = {telemetry_hz:g} is not a whole fraction of the physics rate "
                         f"{physics_hz:g} Hz (the inproc engine steps whole physics steps per state)")
    saturation = float(opts.get("saturation", config.mock.saturation))
    ctrl = FlightController.from_config(config, saturation=saturation)
    plan = FlightPlan(config, make_trajectory(config.trajectory), ctrl.hover_command_thrust(),
                      velocity_correction=lambda: ctrl.position.velocity_correction)
    safety = config.safety
    tilt_cos, rate2 = math.cos(safety.max_tilt), safety.max_rate ** 2
    lo, hi = tuple(float(v) for v in safety.geofence_min), tuple(float(v) for v in safety.geofence_max)
    torque_mode = config.control.setpoint_mode == "torque"
    if max_time is None:
        tr = config.trajectory
        max_time = T_OFFBOARD + 60.0 + float(config.flight.settle_time) + float(config.flight.duration) + \
            2.0 * math.dist((0.0, 0.0, 0.0), tuple(tr.start)) / max(float(tr.takeoff_speed), 0.05)
    if land:
        max_time += 60.0

    cols: dict[str, list] = {c: [] for c in LOG_COLUMNS}
    ct, cx, cy, cz = cols["t"], cols["x"], cols["y"], cols["z"]
    cxd, cyd, czd, cyaw, cysp = cols["x_d"], cols["y_d"], cols["z_d"], cols["yaw"], cols["yaw_sp"]
    cm = (cols["motor1"], cols["motor2"], cols["motor3"], cols["motor4"])
    cph = cols["phase"]
    pack3, unpack3 = _f32.pack, _f32.unpack
    pack4, unpack4 = _f32_4.pack, _f32_4.unpack
    inv_tmax = 1.0 / float(vehicle.T_max)

    phase = Phase.PRESTREAM  # idle setpoints flow from the start (the runner: from PREFLIGHT on)
    status = "completed"
    t0 = None
    t_last = None
    armed_tried = offboard_tried = False
    ground_since = None
    cmd = None
    last_thrust = None  # the thrust of the newest command (the plan's pressed-down rule)
    step_many = sim.step_many  # (after SetpointLink, which wraps it)
    commander = sim.commander
    while True:
        # physics up to the next telemetry instant (step_many stops early after a navigation
        # change: go on to the instant); the state at its end
        done = 0
        while done < n_per:
            done += step_many(n_per - done)
            if commander.has_statustexts:
                commander.pop_statustexts()  # the mock sends them; nothing here reads them
        snap = sim.snapshot()
        ms = sim.time_boot_ms
        t_v = ms * 1e-3
        q = unpack4(pack4(*snap.q))
        w = unpack3(pack3(*snap.w))
        p = unpack3(pack3(*snap.p))
        v = unpack3(pack3(*snap.v))
        s = _State(ms, t_v, p, v, q, w)
        if t0 is None:
            t0 = t_last = t_v
        dt = round(t_v - t_last, 9)
        t_last = t_v
        t = round(t_v - t0, 9)
        # the runner's sequence, reduced to what changes the vehicle: arm, OFFBOARD, take-off
        if phase is Phase.PRESTREAM and t_v >= T_ARM - 1e-9 and not armed_tried:
            armed_tried = True
            if sim.command(CMD_COMPONENT_ARM_DISARM, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)) != MavResult.ACCEPTED:
                status = "error: arm refused by the simulated vehicle"
                break
            phase = Phase.ARM
        elif phase is Phase.ARM and t_v >= T_OFFBOARD - 1e-9 and not offboard_tried:
            offboard_tried = True
            r = sim.command(CMD_DO_SET_MODE, (_BASE_CUSTOM, _MAIN_OFFBOARD, 0.0, 0.0, 0.0, 0.0, 0.0))
            if r != MavResult.ACCEPTED or not sim.in_offboard:
                status = f"error: OFFBOARD refused by the simulated vehicle ({MavResult(r).name})"
                break
            ctrl.reset()
            ctrl.landed = False
            on_ground = sim.landed_state() == LANDED_ON_GROUND or s.p[2] > -0.2
            _, _, yaw0 = quat_to_euler(s.q)
            plan.begin_takeoff(t_v, s.p, yaw0, on_ground)
            phase = Phase.TAKEOFF
            # this state's answer is still the idle one (the runner's: computed before the switch)
            _send_idle(sim, torque_mode)
            _log_idle(cols, t, s, snap, inv_tmax, phase, cmd_phase=Phase.OFFBOARD)
            continue
        cmd = None
        if phase in _FLYING:
            breach = envelope_breach(s.p, s.q, s.w, safety, tilt_cos, rate2, lo, hi,
                                     phase is Phase.LAND or phase is Phase.TAKEOFF)
            if breach is None and (phase is Phase.SETTLE or phase is Phase.EXPERIMENT):
                if sim.landed_state() == LANDED_ON_GROUND:
                    if ground_since is None:
                        ground_since = t_v
                    elif t_v - ground_since >= _GROUND_S:
                        breach = (f"the vehicle reports it is on the ground for {t_v - ground_since:.1f} s "
                                  f"in {phase.value}, at z = {s.p[2]:.2f} m")
                else:
                    ground_since = None
            if breach is not None:
                status = f"aborted: {breach}"
                _log_idle(cols, t, s, snap, inv_tmax, phase, cmd_phase=phase)
                break
            ps = plan.update(s, lambda: sim.landed_state() == LANDED_ON_GROUND, last_thrust)
            new_phase = ps.phase
            if new_phase is not phase and new_phase is Phase.LAND and not land:
                break  # the experiment is over: all the metrics judge is flown
            phase = new_phase
            sp = ps.setpoint
            if sp is not None:
                try:
                    cmd = ctrl.step(s, sp, dt, ps.excitation)
                except Exception as e:  # the runner: the flight ends with it
                    status = f"aborted: control step failed: {type(e).__name__}: {e} at t = {t:.3f} s ({phase.value})"
                    break
                if phase is Phase.LAND:
                    plan.press_down(s, sp, cmd)
                wv = cmd.w_v_floats
                x = cmd.thrust_norm + wv[0] + wv[1] + wv[2]
                if torque_mode and cmd.torque_norm is not None:
                    tq = cmd.torque_norm
                    x += float(tq[0]) + float(tq[1]) + float(tq[2])
                if x - x != 0.0:
                    status = (f"aborted: control step failed: non-finite command (thrust {cmd.thrust_norm!r}, "
                              f"rates {tuple(wv)!r}) at t = {t:.3f} s ({phase.value})")
                    break
            if phase is Phase.LANDED:
                _send_idle(sim, torque_mode)
                _log_idle(cols, t, s, snap, inv_tmax, phase, cmd_phase=phase)
                break
        if cmd is not None:
            last_thrust = th = cmd.thrust_norm
            th = 0.0 if not math.isfinite(th) else (0.0 if th < 0.0 else (1.0 if th > 1.0 else th))
            if torque_mode:
                tq = cmd.torque_norm
                c = unpack4(pack4(*(0.0 if not math.isfinite(float(x)) else min(max(float(x), -1.0), 1.0)
                                    for x in tq), th))
                sim.offboard_actuator(c)
            else:
                wv = cmd.w_v_floats
                r0, r1, r2, th = unpack4(pack4(wv[0], wv[1], wv[2], th))
                sim.offboard_body_rate((r0, r1, r2), th)
            # the row (FlightRunner._row: the columns the metrics read), as timeseries.csv holds it
            ct.append(float("%.10g" % t))
            cx.append(p[0])
            cy.append(p[1])
            cz.append(p[2])
            pd = cmd.p_d
            cxd.append(float(pd[0]))
            cyd.append(float(pd[1]))
            czd.append(float(pd[2]))
            cyaw.append(quat_to_euler(q)[2])
            cysp.append(float(cmd.yaw_sp))
            _motors(cm, snap, inv_tmax)
            cph.append(phase.value)
        else:
            _send_idle(sim, torque_mode)
            _log_idle(cols, t, s, snap, inv_tmax, phase, cmd_phase=phase)
        if t_v >= max_time:
            status = f"timeout: {max_time:.1f} s of vehicle time in {phase.value}"
            break
    for k in _G9_COLUMNS:  # as timeseries.csv holds them (%.9g), in one pass at the end
        cols[k] = [float("%.9g" % x) for x in cols[k]]
    out = summarize(cols, config, saturation=saturation)
    out["status"] = status
    out["rows"] = len(ct)
    out["start"] = plan.start_info
    out["engine"] = "inproc"
    out["sim_time_s"] = sim.t
    out["physics_steps"] = sim.steps
    if timeseries:
        out["timeseries"] = {k: (np.asarray(v, dtype=float) if k != "phase" else np.asarray(v, dtype=str))
                             for k, v in cols.items()}
    return out



def _send_idle(sim: SimulatedPX4, torque_mode: bool) -> None:
    """The runner's idle answer: zero rates (or torque) and zero thrust."""
    if torque_mode:
        sim.offboard_actuator((0.0, 0.0, 0.0, 0.0))
    else:
        sim.offboard_body_rate((0.0, 0.0, 0.0), 0.0)


def _motors(cm, snap, inv_tmax: float) -> None:
    """ACTUATOR_OUTPUT_STATUS's rotor outputs as the client reads them: the PWM of each motor
    (:func:`mock_fcu.px4_autopilot.pwm_output_us`, ``PWM_DISARMED_US`` disarmed) through
    :func:`offboard.flight.transport.base.motor_fractions` (PWM in [1000, 2000] us armed, so
    ``(pwm - PWM_MIN_US) / span`` needs no clamp; disarmed 900 us -> 0; NaN kept): its
    arithmetic written out, the same numbers without the generic checks."""
    if snap.armed:
        for c, f in zip(cm, snap.rotor_frac):
            c.append((float(pwm_output_us(f)) - PWM_MIN_US) / _PWM_SPAN if f - f == 0.0 else math.nan)
    else:
        for c in cm:
            c.append(0.0)


def _log_idle(cols, t, s, snap, inv_tmax, phase, cmd_phase) -> None:
    """A row without a command (idle phases, the step a flight ends in)."""
    nan = math.nan
    cols["t"].append(float("%.10g" % t))
    cols["x"].append(s.p[0])
    cols["y"].append(s.p[1])
    cols["z"].append(s.p[2])
    for k in ("x_d", "y_d", "z_d", "yaw_sp"):
        cols[k].append(nan)
    cols["yaw"].append(quat_to_euler(s.q)[2])
    _motors((cols["motor1"], cols["motor2"], cols["motor3"], cols["motor4"]), snap, inv_tmax)
    cols["phase"].append(cmd_phase.value)
