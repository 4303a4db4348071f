"""What PX4 runs onboard, wired to the one physics model: the mock FCU's simulation core.

No I/O here: :class:`SimulatedPX4` is stepped by :mod:`mock_fcu.server` (or by a test) and
answers with plain numbers. Per physics step (default 1 kHz):

1. PX4's multicopter rate controller, :class:`RateController` (a wrapper of
   ``offboard.control.inner_loop.RatePID``, Eq. (2.36), built from the ``MC_*RATE_*``
   parameters, integrator "px4" or "antx" by ``SIM_RATE_INT``) turns the rate setpoint into a
   normalized torque, with the saturation flags of the previous allocation fed back for the
   "px4" anti-windup, as ``MulticopterRateControl`` does with ``control_allocator_status``,
   and its yaw torque low-passed at ``MC_YAW_TQ_CUTOFF`` (PX4's ``_output_lpf_yaw``);
2. ``XAllocation`` (the Multirotor's own) turns (thrust, torque) into four rotor thrusts
   clipped at ``SIM_SAT x T_max``; what the clipped rotors give is what the plant gets;
3. ``offboard.vehicles.Multirotor.step`` integrates the vehicle.

In OFFBOARD body-rate mode the last setpoint is held between messages, as PX4 does. In
torque mode (``SET_ACTUATOR_CONTROL_TARGET`` group 0, PX4 <= 1.13 only; PX4 1.14 removed it)
the normalized torque bypasses the rate controller. Disarmed, the rotors get zero thrust.

Every ``control_div`` physics steps (250 Hz by default) a control cycle runs PX4's outer
layers: the commander (:class:`mock_fcu.vehicle_fsm.Commander`), the land detector
(:class:`LandDetector`, after ``MulticopterLandDetector``), in OFFBOARD with position /
velocity / acceleration setpoints PX4's ``PositionControl`` (:class:`PX4PositionControl`:
velocity limits, velocity PID, tilt and thrust limits, anti-windup; no trajectory generator,
as in PX4 main) behind PX4's smooth takeoff (:meth:`SimulatedPX4._update_takeoff`:
spool-up, climb-limit ramp, landing tilt limit), and, in the modes PX4 flies
itself (Hold, Land, Takeoff, Return, Position, Altitude, Descend, Stabilized, ...), PX4's
jerk-limited trajectory of ``FlightTaskAuto`` (:class:`_Reference` around
:class:`mock_fcu.trajectory_smoothing.PositionSmoothing`) followed by a position
controller (``offboard.control.position.PositionController`` with PX4's cascaded gains folded
into one PID, :func:`px4_position_gains`), PX4's thrust-to-attitude rule
(``desired_attitude_px4``) and PX4's attitude P law (:func:`px4_attitude_control`).

The controllers read the true state (the mock's estimator is perfect); sensor noise, when
enabled, is applied to the telemetry only (``Multirotor.measurement``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from offboard import native
from offboard.control import so3
from offboard.control.allocation import saturation_flags
from offboard.control.inner_loop import RatePID
from offboard.control.position import PositionController, desired_attitude_px4
from offboard.vehicles.airframe import AXES, Airframe
from offboard.vehicles.multirotor import Multirotor

from . import manual_input as mi
from .geofence import CHECK_INTERVAL as GF_CHECK_INTERVAL
from .geofence import GeofenceCheck
from .params import RATE_PARAM_NAMES, ParamStore
from .trajectory_smoothing import HeadingSmoothing, PositionSmoothing, braking_distance, max_speed_from_distance
from .vehicle_fsm import Commander, MavResult, NavState

__all__ = [
    "px4_attitude_control",
    "px4_position_gains",
    "PX4PositionControl",
    "RateController",
    "alpha_filter_coefficient",
    "pwm_output_us",
    "PWM_DISARMED_US",
    "LandDetector",
    "GeoReference",
    "Snapshot",
    "SimulatedPX4",
    "LANDED_ON_GROUND",
    "LANDED_TAKEOFF",
    "LANDED_IN_AIR",
    "LANDED_LANDING",
]

# MAV_LANDED_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4

_ZERO4 = (0.0, 0.0, 0.0, 0.0)
#: the compiled physics step (offboard/native/physics.c: SimulatedPX4 physics steps between
#: control cycles), or None; the Python of SimulatedPX4._physics_step is the reference
_PHYSICS = native.load("physics")
_FLT_EPSILON = 1.1920929e-07  # C's FLT_EPSILON, as PX4's AlphaFilter compares with it
# Modes flown by the position controller (its integrator carries over between them).
_POSITION_MODES = frozenset((NavState.AUTO_LOITER, NavState.AUTO_TAKEOFF, NavState.AUTO_LAND,
                             NavState.POSCTL, NavState.ALTCTL, NavState.DESCEND, NavState.AUTO_RTL))
# Modes PX4 flies with one FlightTaskAuto (flight_mode_manager: FlightTaskIndex::Auto): switching
# between them keeps the trajectory, only the navigator's triplet changes
_AUTO_TASK_MODES = frozenset((NavState.AUTO_LOITER, NavState.AUTO_TAKEOFF, NavState.AUTO_LAND,
                              NavState.AUTO_RTL))

# PX4 TakeoffHandling's states (mc_pos_control/Takeoff/Takeoff.hpp, TakeoffState)
TKO_DISARMED, TKO_SPOOLUP, TKO_READY, TKO_RAMPUP, TKO_FLIGHT = range(5)

# Return's phases (PX4 RtlDirect::RTLState, multicopter)
RTL_IDLE, RTL_CLIMB, RTL_MOVE, RTL_LOITER_DOWN, RTL_LOITER_HOLD, RTL_LAND = range(6)


def rtl_return_altitude(alt: float, dist: float, return_alt: float, cone_deg: int, acc_rad: float,
                        min_dist: float) -> float:
    """Return altitude above home, m: PX4 ``RTL::computeReturnAltitude`` (``rtl.cpp``) for a
    multicopter returning home.

    Parameters
    ----------
    alt : float
        Current altitude above home, m.
    dist : float
        Horizontal distance to home, m.
    return_alt, cone_deg, acc_rad, min_dist
        ``RTL_RETURN_ALT`` (m), ``RTL_CONE_ANG`` (deg, 0: no cone), ``NAV_ACC_RAD`` (m),
        ``RTL_MIN_DIST`` (m).

    Notes
    -----
    With the cone: within ``NAV_ACC_RAD`` of home ``2 dist``; else, within ``RTL_MIN_DIST``,
    the cone's ``dist / tan(cone)`` (at most ``RTL_RETURN_ALT``), at least ``2 NAV_ACC_RAD``;
    then constrained to ``[alt, RTL_RETURN_ALT]`` with PX4's ``constrain`` (the current
    altitude wins when above). Without: ``max(alt, RTL_RETURN_ALT)``.
    """
    if cone_deg <= 0:
        return max(alt, return_alt)
    r = return_alt
    if dist <= acc_rad:
        r = 2.0 * dist
    else:
        if dist <= min_dist:
            half = math.radians(min(max(float(cone_deg), 1.0), 89.0))
            r = min(dist / math.tan(half), r)
        r = max(r, 2.0 * acc_rad)
    # math::constrain(val, min, max) = val < min ? min : (val > max ? max : val)
    return alt if r < alt else (return_alt if r > return_alt else r)


def px4_attitude_control(q, q_d, yawspeed_ff: float, gains, yaw_weight: float, rate_max):
    """Body-rate setpoint of PX4's attitude P law (``src/modules/mc_att_control/AttitudeControl``).

    The thrust axis is corrected first and yaw only with the weight ``MC_YAW_WEIGHT``: with
    ``e_z = R e3``, ``e_z,d = R_d e3``, ``q_red = Quat(e_z, e_z,d) q`` (reduced attitude),
    ``q_mix = q_red^-1 q_d`` (canonical), ``q_d' = q_red (cos(w acos q_mix,0), 0, 0,
    sin(w asin q_mix,3))``; then the error ``q_e = q^-1 q_d'``, ``e = 2 Im(canonical q_e)``
    (the sine of half the angle times the axis, times two) and
    ``w_sp = K e + R^T e3 * yawspeed_ff``, each axis clamped to ``+-rate_max``. PX4 divides
    the yaw gain by the yaw weight to keep the yaw loop gain (``setProportionalGain``).

    Parameters
    ----------
    q, q_d : sequence of 4 float
        Attitude and desired attitude, (w, x, y, z), body FRD -> world NED.
    yawspeed_ff : float
        Yaw-rate feedforward about the world z axis, rad/s (NaN: none).
    gains : sequence of 3 float
        ``MC_ROLL_P``, ``MC_PITCH_P``, ``MC_YAW_P``, rad/s per rad.
    yaw_weight : float
        ``MC_YAW_WEIGHT``, 0..1.
    rate_max : sequence of 3 float
        Rate limits, rad/s.

    Returns
    -------
    tuple of 3 float, rad/s, body FRD.
    """
    yw = min(max(float(yaw_weight), 0.0), 1.0)
    kp = (float(gains[0]), float(gains[1]), float(gains[2]) / yw if yw > 1e-4 else float(gains[2]))
    q = so3.quat_normalize(tuple(float(x) for x in q))
    qd = so3.quat_normalize(tuple(float(x) for x in q_d))
    e_z = so3.quat_z_axis(q)
    e_z_d = so3.quat_z_axis(qd)
    q_red = so3.quat_from_two_vectors(e_z, e_z_d)
    if abs(q_red[1]) > 1.0 - 1e-5 or abs(q_red[2]) > 1.0 - 1e-5:
        q_red = qd  # vehicle and thrust point in opposite directions
    else:
        q_red = so3.quat_mul(q_red, q)
    q_mix = so3.quat_mul(so3.quat_conj(q_red), qd)
    if q_mix[0] < 0.0:
        q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
    m0 = min(max(q_mix[0], -1.0), 1.0)
    m3 = min(max(q_mix[3], -1.0), 1.0)
    qd = so3.quat_mul(q_red, (math.cos(yw * math.acos(m0)), 0.0, 0.0, math.sin(yw * math.asin(m3))))
    qe = so3.quat_mul(so3.quat_conj(q), qd)
    if qe[0] < 0.0:
        qe = (-qe[0], -qe[1], -qe[2], -qe[3])
    out = [2.0 * qe[1] * kp[0], 2.0 * qe[2] * kp[1], 2.0 * qe[3] * kp[2]]
    if math.isfinite(yawspeed_ff) and yawspeed_ff != 0.0:
        zb = so3.quat_z_axis(so3.quat_conj(q))  # R^T e3: world z in body axes
        out = [out[i] + zb[i] * yawspeed_ff for i in range(3)]
    return tuple(min(max(out[i], -rate_max[i]), rate_max[i]) for i in range(3))


def px4_position_gains(params) -> tuple[list[float], list[float], list[float]]:
    """PID gains ``(kp, kd, ki)`` per axis (NED) equal to PX4's position -> velocity cascade.

    PX4 (``PositionControl``): ``v_sp = P_pos (p_d - p) + v_d`` and
    ``a = P_vel (v_sp - v) + I_vel int(v_sp - v) + a_d``. With ``v_d = p_d'`` this is
    ``a = a_d + (P_vel P_pos + I_vel) e_p + P_vel e_v + I_vel P_pos int(e_p)`` exactly, i.e. the
    PID of ``PositionController`` with ``kp = P_vel P_pos + I_vel``, ``kd = P_vel``,
    ``ki = I_vel P_pos`` (``MPC_XY_P``, ``MPC_XY_VEL_P_ACC``, ``MPC_XY_VEL_I_ACC`` horizontally,
    the ``MPC_Z_*`` vertically), for the automatic modes (whose reference, :class:`_Reference`,
    carries the speed and acceleration limits). OFFBOARD position / velocity / acceleration
    setpoints fly PX4's cascade itself, :class:`PX4PositionControl`.
    """
    xp, xv, xi = float(params["MPC_XY_P"]), float(params["MPC_XY_VEL_P_ACC"]), float(params["MPC_XY_VEL_I_ACC"])
    zp, zv, zi = float(params["MPC_Z_P"]), float(params["MPC_Z_VEL_P_ACC"]), float(params["MPC_Z_VEL_I_ACC"])
    kp = [xv * xp + xi, xv * xp + xi, zv * zp + zi]
    kd = [xv, xv, zv]
    ki = [xi * xp, xi * xp, zi * zp]
    return kp, kd, ki


def _add_if_not_nan(sp: float, add: float) -> float:
    """PX4 ``ControlMath::addIfNotNan``: ``sp + add`` if both are finite, ``add`` if ``sp`` is
    not, else ``sp``."""
    if math.isfinite(sp):
        return sp + add if math.isfinite(add) else sp
    return add


def _constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float) -> tuple[float, float]:
    """PX4 ``ControlMath::constrainXY``: ``v0 + v1`` limited to the norm ``vmax``, keeping as
    much of ``v0`` (the position term) as fits and filling up along ``v1`` (the feedforward)."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    if math.hypot(v1x - v0x, v1y - v0y) < 0.001:
        return (v0x / n0 * vmax, v0y / n0 * vmax) if n0 > 0.0 else (0.0, 0.0)
    n1 = math.hypot(v1x, v1y)
    if n0 < 0.001:
        return (v1x / n1 * vmax, v1y / n1 * vmax) if n1 > 0.0 else (math.nan, math.nan)
    ux, uy = v1x / n1, v1y / n1
    m = ux * v0x + uy * v0y
    c = v0x * v0x + v0y * v0y - vmax * vmax
    k = -m + math.sqrt(m * m - c)
    return v0x + ux * k, v0y + uy * k


class PX4PositionControl:
    """PX4's ``PositionControl`` (``src/modules/mc_pos_control/PositionControl/PositionControl.cpp``,
    main 02e73e3b), as ``MulticopterPositionControl`` runs it in OFFBOARD: plain floats, NED.

    In PX4 main an offboard ``SET_POSITION_TARGET_LOCAL_NED`` goes to ``trajectory_setpoint``
    as it is (``mavlink_receiver.cpp``); no trajectory generator, no jerk or acceleration
    limit comes between (``GotoControl`` smooths only ``goto_setpoint``). Per cycle:

    1. position P: ``v_sp = K_p (p_sp - p) + v_ff`` (a NaN position or feedforward adds
       nothing); horizontally limited to ``MPC_XY_VEL_MAX`` keeping the position term first
       (``constrainXY``), vertically to ``[-MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN]``;
    2. velocity PID: ``a_sp = a_ff + P_v (v_sp - v) + I - D_v v_dot`` (``v_dot`` the velocity
       derivative low-passed at ``MPC_VELD_LP``), the vertical integral clamped to +-g;
    3. acceleration to thrust (``MPC_ACC_DECOUPLE`` 1, PX4's default): ``body_z`` from
       ``(-a_x, -a_y, g)``, tilt limited to ``MPC_TILTMAX_AIR``; vertical thrust
       ``a_z Th / g - Th`` (``Th`` the hover thrust), projected on ``body_z``, at least
       ``MPC_THR_MIN``;
    4. saturation: vertical first, keeping ``MPC_THR_XY_MARG`` horizontally, the whole at most
       ``MPC_THR_MAX``; vertical integrator frozen when the thrust saturates against the
       error, horizontal tracking anti-windup ``e_v -= 2 / P_v (a_sp - a_produced)``;
    5. ``I += I_v e_v dt``.

    Thrust is normalized (1 = all rotors at T_max), NED: ``thr`` points up (negative z) in
    hover. ``Th`` is the true hover thrust (PX4's hover thrust estimator, ``MPC_USE_HTE``,
    converges to it; the mock's estimate is perfect).
    """

    G = 9.80665  # CONSTANTS_ONE_G, m/s^2

    def __init__(self):
        self.kp = (0.95, 0.95, 1.0)
        self.vp = (1.8, 1.8, 4.0)
        self.vi = (0.4, 0.4, 2.0)
        self.vd = (0.2, 0.2, 0.0)
        self.lim_xy, self.lim_up, self.lim_dn = 12.0, 3.0, 1.5
        self.thr_min, self.thr_max, self.margin = 0.12, 1.0, 0.3
        self.tilt = math.radians(45.0)
        self.hover = 0.5
        self.veld_alpha = 1.0
        self.reset()

    def configure(self, params, hover: float, dt: float) -> None:
        """Gains and limits from the ``MPC_*`` parameters (as ``parameters_update``), the hover
        thrust (normalized) and the control period ``dt`` (s) for the derivative filter."""
        P = params
        xy, z = float(P["MPC_XY_P"]), float(P["MPC_Z_P"])
        self.kp = (xy, xy, z)
        self.vp = (float(P["MPC_XY_VEL_P_ACC"]),) * 2 + (float(P["MPC_Z_VEL_P_ACC"]),)
        self.vi = (float(P["MPC_XY_VEL_I_ACC"]),) * 2 + (float(P["MPC_Z_VEL_I_ACC"]),)
        self.vd = (float(P["MPC_XY_VEL_D_ACC"]),) * 2 + (float(P["MPC_Z_VEL_D_ACC"]),)
        self.lim_xy = max(float(P["MPC_XY_VEL_MAX"]), 0.0)
        self.lim_up = max(float(P["MPC_Z_VEL_MAX_UP"]), 0.0)
        self.lim_dn = max(float(P["MPC_Z_VEL_MAX_DN"]), 0.0)
        self.thr_min = max(float(P["MPC_THR_MIN"]), 10e-4)  # setThrustLimits
        self.thr_max = min(max(float(P["MPC_THR_MAX"]), self.thr_min), 1.0)
        self.margin = min(max(float(P["MPC_THR_XY_MARG"]), 0.0), 0.5)
        self.tilt = math.radians(min(max(float(P["MPC_TILTMAX_AIR"]), 0.0), 89.0))
        self.hover = min(max(float(hover), 0.05), 0.95)
        self.veld_alpha = 1.0 - alpha_filter_coefficient(dt, float(P["MPC_VELD_LP"])) \
            if float(P["MPC_VELD_LP"]) > 0.0 else 0.0  # weight of the previous filter state

    def reset(self) -> None:
        """``resetIntegral`` and the derivative filter (OFFBOARD entered, on the ground)."""
        self.vel_int = [0.0, 0.0, 0.0]
        self._v_prev = None
        self.vel_dot = [0.0, 0.0, 0.0]
        self.vel_sp = [0.0, 0.0, 0.0]
        self.acc_sp = [0.0, 0.0, 0.0]
        self.thr = [0.0, 0.0, -self.hover]

    def update(self, p, v, p_sp, v_sp, a_sp, dt: float) -> list[float]:
        """One cycle; NaN entries of the setpoints are "not given" as in ``trajectory_setpoint``.

        Parameters
        ----------
        p, v : sequence of 3 float
            Position (m) and velocity (m/s), NED.
        p_sp, v_sp, a_sp : sequence of 3 float
            Position (m), velocity feedforward (m/s), acceleration feedforward (m/s^2), NED.
        dt : float
            Control period, s.

        Returns
        -------
        list of 3 float
            Normalized thrust vector, NED.
        """
        G = self.G
        v = [float(v[0]), float(v[1]), float(v[2])]
        # MulticopterPositionControl::set_vehicle_states: d/dt of the velocity, low-passed
        vp = self._v_prev
        vd = self.vel_dot
        if vp is not None and dt > 0.0:
            a = self.veld_alpha
            for i in range(3):
                vd[i] = a * vd[i] + (1.0 - a) * (v[i] - vp[i]) / dt
        self._v_prev = v
        # _positionControl
        kp = self.kp
        vpos = [(float(p_sp[i]) - float(p[i])) * kp[i] for i in range(3)]
        vs = [_add_if_not_nan(float(v_sp[i]), vpos[i]) for i in range(3)]
        vpos = [x if math.isfinite(x) else 0.0 for x in vpos]
        vs[0], vs[1] = _constrain_xy(vpos[0], vpos[1], vs[0] - vpos[0], vs[1] - vpos[1], self.lim_xy)
        z = vs[2]
        vs[2] = -self.lim_up if z < -self.lim_up else (self.lim_dn if z > self.lim_dn else z)
        # _velocityControl
        vi = self.vel_int
        vi[2] = min(max(vi[2], -G), G)
        ve = [vs[i] - v[i] for i in range(3)]
        gp, gi, gd = self.vp, self.vi, self.vd
        acc = [_add_if_not_nan(float(a_sp[i]), ve[i] * gp[i] + vi[i] - vd[i] * gd[i]) for i in range(3)]
        # _accelerationControl (decoupled: z specific force -g)
        bx, by, bz = -acc[0], -acc[1], G
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        ang = min(math.acos(min(max(bz, -1.0), 1.0)), self.tilt)  # ControlMath::limitTilt
        rx, ry = bx, by
        rn = math.hypot(rx, ry)
        if rn * rn < _FLT_EPSILON:
            rx, ry, rn = 1.0, 0.0, 1.0
        s = math.sin(ang)
        bx, by, bz = s * rx / rn, s * ry / rn, math.cos(ang)
        th = self.hover
        thr_z_ned = acc[2] * (th / G) - th
        coll = min(thr_z_ned / bz, -self.thr_min)
        thr = [bx * coll, by * coll, bz * coll]
        # vertical anti-windup
        if (thr[2] >= -self.thr_min and ve[2] >= 0.0) or (thr[2] <= -self.thr_max and ve[2] <= 0.0):
            ve[2] = 0.0
        # saturation: vertical first, horizontal margin
        nxy = math.hypot(thr[0], thr[1])
        tmax2 = self.thr_max * self.thr_max
        alloc = min(nxy, self.margin)
        thr[2] = max(thr[2], -math.sqrt(max(tmax2 - alloc * alloc, 0.0)))
        rem = tmax2 - thr[2] * thr[2]
        txy = math.sqrt(rem) if rem > 0.0 else 0.0
        if nxy > txy:
            thr[0], thr[1] = thr[0] / nxy * txy, thr[1] / nxy * txy
        # horizontal tracking anti-windup (Rundqwist 1990)
        k = G / th
        ax, ay = thr[0] * k, thr[1] * k
        if acc[0] * acc[0] + acc[1] * acc[1] > ax * ax + ay * ay:
            arw = 2.0 / gp[0]
            ve[0] -= arw * (acc[0] - ax)
            ve[1] -= arw * (acc[1] - ay)
        for i in range(3):
            e = ve[i]
            if math.isfinite(e):
                vi[i] += e * gi[i] * dt
        self.vel_sp, self.acc_sp, self.thr = vs, acc, thr
        return thr


# ----------------------------------------------------------------------------------------
# motor outputs
# ----------------------------------------------------------------------------------------
#: PWM of an output while disarmed, us (genuine PX4 SITL SIH, PWMSim)
PWM_DISARMED_US = 900


def pwm_output_us(fraction: float) -> int:
    """The PWM (us) genuine PX4 SITL reports for a motor at ``fraction`` of ``T_max`` while armed:
    ``1000 + 1000 u`` rounded to the microsecond (PWM_MAIN_MIN / MAX 1000 / 2000; SIH's rotor
    thrust is ``T_MAX u``), ``u`` clamped to 0..1 (SERVO_OUTPUT_RAW, ACTUATOR_OUTPUT_STATUS;
    disarmed: :data:`PWM_DISARMED_US`)."""
    return int(1000.5 + 1000.0 * (0.0 if fraction < 0.0 else 1.0 if fraction > 1.0 else fraction))


# ----------------------------------------------------------------------------------------
# rate controller
# ----------------------------------------------------------------------------------------
def alpha_filter_coefficient(dt: float, cutoff_hz: float) -> float:
    """PX4's ``AlphaFilter`` weight of a new sample for a cutoff, as ``update(x, dt)`` uses it.

    ``setCutoffFreq(fc)``: time constant ``tau = 1 / (2 pi fc)``, or 0 for ``fc <= FLT_EPSILON``
    (no filter); ``update(x, dt)`` -> ``setParameters(dt, tau)``: ``alpha = dt / (tau + dt)``,
    then ``y += alpha (x - y)`` (src/lib/mathlib/math/filter/AlphaFilter.hpp). 0 Hz gives
    ``alpha = 1``: the output is the input.

    Parameters
    ----------
    dt : float
        Sample interval, s (> 0).
    cutoff_hz : float
        Cutoff frequency, Hz.

    Returns
    -------
    float
        alpha in (0, 1].
    """
    tau = 1.0 / (2.0 * math.pi * cutoff_hz) if cutoff_hz > _FLT_EPSILON else 0.0
    den = tau + dt
    return dt / den if den > _FLT_EPSILON else 1.0


class RateController:
    """PX4's ``mc_rate_control`` around :class:`RatePID` (Eq. (2.36)).

    Built from the PX4 parameters (:meth:`RatePID.from_px4_params`, PX4's own derivative
    discretization) and ``SIM_RATE_INT`` (0: PX4 anti-windup, 1: the ANT-X clamp). A change of
    any of these parameters rebuilds the controller at once, keeping the integrator (as PX4's
    ``parameters_updated``). The allocator's saturation flags of the previous step feed the
    "px4" anti-windup; the integrator is held while landed and reset while disarmed.

    The yaw torque is then low-passed as ``MulticopterRateControl::Run`` does
    (src/modules/mc_rate_control/MulticopterRateControl.cpp: ``torque_setpoint(2) =
    _output_lpf_yaw.update(torque_setpoint(2), dt)``, after the PID with its integrator and
    anti-windup, before the allocation, which therefore sees, and reports saturation of, the
    filtered torque): an ``AlphaFilter`` at ``MC_YAW_TQ_CUTOFF`` Hz (PX4's default 2 Hz, 0 =
    off) with the rate controller's ``dt``. Its coefficient :attr:`yaw_alpha` is cached and
    recomputed only when the parameter changes (:meth:`set_yaw_cutoff`); the state
    :attr:`yaw_state` is kept across parameter changes (PX4 only sets the time constant) and
    zeroed with the integrator at arming / disarming (where PX4's filter input, the PID output
    of a vehicle at rest with its integrator reset, is zero).

    Parameters
    ----------
    params : ParamStore or mapping
    dt : float
        Control period, s (the physics step). As PX4, the filter uses it constrained to
        [0.125 ms, 20 ms].
    """

    def __init__(self, params, dt: float):
        self.params = params
        self.dt = float(dt)
        self._sat_pos = (False, False, False)
        self._sat_neg = (False, False, False)
        self.pid = self._build()
        #: weight of a new yaw torque sample (1.0: no filter), from MC_YAW_TQ_CUTOFF
        self.yaw_alpha = 1.0
        #: the yaw torque filter's output (normalized torque)
        self.yaw_state = 0.0
        self.set_yaw_cutoff()

    def set_yaw_cutoff(self) -> None:
        """Recompute :attr:`yaw_alpha` from ``MC_YAW_TQ_CUTOFF`` (PX4's ``parameters_updated``:
        ``_output_lpf_yaw.setCutoffFreq``); the filter state is kept."""
        dt = min(max(self.dt, 0.000125), 0.02)  # MulticopterRateControl::Run's dt guard
        self.yaw_alpha = alpha_filter_coefficient(dt, float(self.params["MC_YAW_TQ_CUTOFF"]))

    def filter_yaw(self, torque_z: float) -> float:
        """One step of the yaw torque low-pass: the filtered normalized yaw torque.

        A non-finite input leaves the filter at 0 and is returned as it is (the caller turns it
        into 0, as PX4 publishes a non-finite torque; PX4's own filter would stay NaN)."""
        a = self.yaw_alpha
        y = torque_z if a == 1.0 else self.yaw_state + a * (torque_z - self.yaw_state)
        self.yaw_state = y if math.isfinite(y) else 0.0
        return y

    def _build(self) -> RatePID:
        p = {n: float(self.params[n]) for n in RATE_PARAM_NAMES}
        for n in p:
            if n.endswith("_INT_LIM") and p[n] < 0.0:
                # PX4 takes any value (its constrain(x, -lim, lim) then flips between +-|lim|);
                # the mock reads a negative limit as 0: no integral
                p[n] = 0.0
        mode = "antx" if int(self.params["SIM_RATE_INT"]) == 1 else "px4"
        return RatePID.from_px4_params(p, self.dt, anti_windup=mode, derivative="px4")

    @property
    def anti_windup(self) -> str:
        return self.pid.anti_windup

    def rebuild(self) -> None:
        """Apply changed parameters, keeping the integrator state."""
        integ = self.pid.integral
        self.pid = self._build()
        self.pid.reset(integral=integ)

    def reset(self) -> None:
        self.pid.reset()
        self._sat_pos = self._sat_neg = (False, False, False)
        self.yaw_state = 0.0

    def set_saturation(self, pos, neg) -> None:
        """Allocator saturation per axis (``control_allocator_status``) for the next update."""
        self._sat_pos, self._sat_neg = pos, neg

    def update(self, w_sp, w, landed: bool):
        """Normalized torque (3,) for the rate setpoint ``w_sp`` and measured rate ``w`` (rad/s):
        the PID's, its yaw low-passed (:meth:`filter_yaw`)."""
        tau = np.array(self.pid.update(w_sp, w, self._sat_pos, self._sat_neg, landed), dtype=float)
        tau[2] = self.filter_yaw(float(tau[2]))
        return tau


# ----------------------------------------------------------------------------------------
# land detector
# ----------------------------------------------------------------------------------------
class _Hysteresis:
    """PX4 ``systemlib::Hysteresis`` with a delay only from false to true."""

    def __init__(self, delay: float, state: bool = True):
        self.delay = delay
        self.state = state
        self._since = None

    def update(self, cond: bool, t: float) -> bool:
        if not cond:
            self.state = False
            self._since = None
        elif not self.state:
            if self._since is None:
                self._since = t
            if t - self._since >= self.delay - 1e-9:  # times are on the step grid: exact
                self.state = True
        return self.state

    def force(self, state: bool) -> None:
        self.state = state
        self._since = None


class LandDetector:
    """PX4's multicopter land detector (``src/modules/land_detector/MulticopterLandDetector``, v1.14).

    Conditions, evaluated every control cycle, each then held by PX4's hysteresis (true
    only after the condition held for the delay, false at once):

    * ground contact (0.35 s): ``low thrust and no vertical movement and no horizontal
      movement``, where low thrust is ``T <= MPC_THR_MIN + (MPC_THR_HOVER - MPC_THR_MIN)
      LNDMC_LOW_T_THR``; in the modes with climb-rate control (``climb_rate``: the position
      controlled modes and OFFBOARD position / velocity / acceleration) it also needs a
      commanded descent (``in_descend``: trajectory setpoint ``v_z >= 1.1 LNDMC_Z_VEL_MAX``)
      until maybe-landed; vertical movement ``|v_z| > LNDMC_Z_VEL_MAX`` (2.5 times that once
      maybe-landed), horizontal movement ``|v_xy| > LNDMC_XY_VEL_MAX``;
    * maybe landed (0.25 s): ground contact and minimal thrust
      (``T <= MPC_THR_MIN + 0.1 (MPC_THR_HOVER - MPC_THR_MIN)``) and a roll / pitch rate
      ``|(p, q)| <= LNDMC_ROT_MAX`` (2.5 times that once maybe-landed; yaw is not
      considered);
    * landed (0.3 s): maybe landed.

    Disarmed, all three are true. ``T`` is the commanded collective thrust (0..1). While
    ground contact holds, PX4's position controller commands the minimum thrust level (see
    ``SimulatedPX4``), which is what lets the chain reach maybe-landed.
    """

    GROUND_CONTACT_DELAY = 0.35
    MAYBE_LANDED_DELAY = 0.25
    LANDED_DELAY = 0.30
    #: PX4 ``DESCENT_TRAJECTORY_VZ_THRESHOLD`` ratio: commanded descent >= 1.1 LNDMC_Z_VEL_MAX
    DESCENT_RATIO = 1.1
    #: PX4 widens the vertical-speed and rotation thresholds by this once maybe-landed
    WIDEN_MAYBE = 2.5

    def __init__(self, params):
        self.params = params
        self._gc = _Hysteresis(self.GROUND_CONTACT_DELAY)
        self._maybe = _Hysteresis(self.MAYBE_LANDED_DELAY)
        self._landed = _Hysteresis(self.LANDED_DELAY)

    @property
    def ground_contact(self) -> bool:
        return self._gc.state

    @property
    def maybe_landed(self) -> bool:
        return self._maybe.state

    @property
    def landed(self) -> bool:
        return self._landed.state

    def descent_commanded(self, vz_sp: float) -> bool:
        """PX4 ``_in_descend``: the trajectory setpoint descends at >= 1.1 LNDMC_Z_VEL_MAX (m/s)."""
        return math.isfinite(vz_sp) and vz_sp >= self.DESCENT_RATIO * float(self.params["LNDMC_Z_VEL_MAX"])

    def update(self, t: float, armed: bool, v, w, thrust: float, in_descend: bool,
               climb_rate: bool = True):
        """One detector cycle; returns ``(ground_contact, maybe_landed, landed)``.

        Parameters
        ----------
        t : float
            Time, s.
        armed : bool
        v : sequence of 3 float
            Velocity, m/s, NED.
        w : sequence of 3 float
            Body rate, rad/s, FRD.
        thrust : float
            Commanded collective thrust, 0..1.
        in_descend : bool
            A descent is commanded (:meth:`descent_commanded` of the trajectory setpoint).
        climb_rate : bool
            PX4 ``flag_control_climb_rate_enabled``: then ground contact needs ``in_descend``.
        """
        if not armed:
            for h in (self._gc, self._maybe, self._landed):
                h.force(True)
            return True, True, True
        P = self.params
        thr_min, hover = float(P["MPC_THR_MIN"]), float(P["MPC_THR_HOVER"])
        low = thr_min + (hover - thr_min) * float(P["LNDMC_LOW_T_THR"])
        minimal = thr_min + (hover - thr_min) * 0.1
        was_maybe = self._maybe.state
        widen = self.WIDEN_MAYBE if was_maybe else 1.0
        vert = abs(float(v[2])) > float(P["LNDMC_Z_VEL_MAX"]) * widen
        horiz = math.hypot(float(v[0]), float(v[1])) > float(P["LNDMC_XY_VEL_MAX"])
        gc = thrust <= low
        if climb_rate and not was_maybe and not self._landed.state:
            gc = gc and bool(in_descend)
        gc = self._gc.update(gc and not vert and not horiz, t)
        rot = math.hypot(float(w[0]), float(w[1])) > math.radians(float(P["LNDMC_ROT_MAX"])) * widen
        maybe = self._maybe.update(gc and thrust <= minimal and not rot, t)
        landed = self._landed.update(maybe, t)
        return gc, maybe, landed


# ----------------------------------------------------------------------------------------
# geodetic reference
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GeoReference:
    """Local NED <-> WGS-84 about an origin (PX4 ``map_projection``, azimuthal equidistant).

    Attributes
    ----------
    lat, lon : float
        Origin, deg (default PX4 SITL's home, Zurich: 47.397742, 8.545594).
    alt : float
        Origin altitude AMSL, m (default 488.0).
    """

    lat: float = 47.397742
    lon: float = 8.545594
    alt: float = 488.0

    R_EARTH = 6371000.0

    def to_global(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt AMSL m) of the local NED point (x north, y east, z down, m)."""
        lat0, lon0 = math.radians(self.lat), math.radians(self.lon)
        xr, yr = x / self.R_EARTH, y / self.R_EARTH
        c = math.hypot(xr, yr)
        if c < 1e-15:
            return self.lat, self.lon, self.alt - z
        sc, cc = math.sin(c), math.cos(c)
        lat = math.asin(cc * math.sin(lat0) + xr * sc * math.cos(lat0) / c)
        lon = lon0 + math.atan2(yr * sc, c * math.cos(lat0) * cc - xr * math.sin(lat0) * sc)
        return math.degrees(lat), math.degrees(lon), self.alt - z

    def to_local(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """Inverse of :meth:`to_global`."""
        lat0, lon0 = math.radians(self.lat), math.radians(self.lon)
        la, lo = math.radians(lat), math.radians(lon)
        cos_c = math.sin(lat0) * math.sin(la) + math.cos(lat0) * math.cos(la) * math.cos(lo - lon0)
        cos_c = min(max(cos_c, -1.0), 1.0)
        c = math.acos(cos_c)
        k = 1.0 if abs(c) < 1e-15 else c / math.sin(c)
        x = k * (math.cos(lat0) * math.sin(la) - math.sin(lat0) * math.cos(la) * math.cos(lo - lon0))
        y = k * math.cos(la) * math.sin(lo - lon0)
        return x * self.R_EARTH, y * self.R_EARTH, self.alt - alt


# ----------------------------------------------------------------------------------------
# the simulated autopilot
# ----------------------------------------------------------------------------------------
class Snapshot:
    """What telemetry reports at one instant (SI units, NED / FRD), as plain floats.

    ``q`` (w, x, y, z), ``w``, ``p``, ``v``, ``accel`` (specific force, body) are the
    measurement (noisy when ``SIM_NOISE`` = 1); ``R`` (rows) and ``euler`` (roll, pitch, yaw)
    follow from ``q`` (computed on first use: most messages do not need them).
    ``rotor_cmd`` are the rotor thrust commands sent to the "ESCs" (after clipping), N;
    ``rotor_frac`` the same as a fraction of ``T_max``.
    """

    __slots__ = ("t", "q", "w", "p", "v", "accel", "rotor_cmd", "rotor_frac", "thrust_sp", "rate_sp",
                 "q_sp", "armed", "nav_state", "landed_state", "wind", "_R", "_euler")

    def __init__(self, t: float, q: tuple, w: tuple, p: tuple, v: tuple, accel: tuple,
                 rotor_cmd: tuple, rotor_frac: tuple, thrust_sp: float, rate_sp: tuple, q_sp: tuple,
                 armed: bool, nav_state: NavState, landed_state: int, wind: tuple = (0.0, 0.0, 0.0)):
        self.t, self.q, self.w, self.p, self.v, self.accel = t, q, w, p, v, accel
        self.rotor_cmd, self.rotor_frac, self.thrust_sp, self.rate_sp = rotor_cmd, rotor_frac, thrust_sp, rate_sp
        self.q_sp, self.armed, self.nav_state, self.landed_state, self.wind = q_sp, armed, nav_state, landed_state, wind
        self._R = self._euler = None

    @property
    def R(self) -> tuple:
        """Rotation body -> NED of ``q``, rows of plain floats (Eq. (2.1))."""
        if self._R is None:
            f = so3.unit_quat_flat(self.q)  # q is unit: not normalized again
            self._R = (f[0:3], f[3:6], f[6:9])
        return self._R

    @property
    def euler(self) -> tuple:
        """Roll, pitch, yaw of ``R``, rad (PX4's ZYX convention, ``so3.rows_to_euler``)."""
        if self._euler is None:
            self._euler = so3.rows_to_euler(self.R)
        return self._euler


class _Reference:
    """Setpoints of the automatic modes: PX4's ``FlightTaskAuto`` (``flight_mode_manager/tasks/
    Auto/FlightTaskAuto.cpp``) around :class:`mock_fcu.trajectory_smoothing.PositionSmoothing`.

    ``target`` is the navigator's current triplet (NED, m), ``prev`` its previous one (where
    the vehicle was when the target was set); the jerk-limited trajectory ``p``, ``v``, ``acc``
    goes there at ``MPC_JERK_AUTO``, ``MPC_ACC_HOR``, ``MPC_ACC_UP_MAX`` / ``MPC_ACC_DOWN_MAX``,
    the cruise speed ``v_xy`` (``MPC_XY_CRUISE`` or the commanded one, at most ``MPC_XY_VEL_MAX``)
    and ``MPC_Z_V_AUTO_UP`` / ``_DN`` (``_updateTrajConstraints``: the up or down set by the
    sign of the last unsmoothed vertical velocity), its time stretched when the vehicle lags
    by up to ``MPC_XY_ERR_MAX``. With ``descend`` finite (Land, Return's landing, Descend)
    the vertical axis has no target and follows that speed (``_prepareLandSetpoints``). With
    ``takeoff`` (Takeoff below ``MPC_LAND_ALT1``) the climb is limited to ``MPC_TKO_SPEED``
    at ``MPC_TKO_SPEED / MPC_TKO_RAMP_T`` and the vertical trajectory starts from the vehicle's
    height every cycle. Emergency braking (``_checkEmergencyBraking``) when a mode starts
    faster than 1.3 times ``MPC_XY_VEL_MAX`` / ``MPC_Z_VEL_MAX_*``: to rest at 1 g, 1 g/s.
    """

    def __init__(self):
        self.ps = PositionSmoothing()
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.acc = [0.0, 0.0, 0.0]
        self.target = [0.0, 0.0, 0.0]
        self.prev = [0.0, 0.0, 0.0]
        self.v_xy = 5.0
        self.cruise = 5.0  # MPC_XY_CRUISE
        self.xy_vel_max = 12.0
        self.v_up = 3.0
        self.v_down = 1.5
        self.z_vel_max_up = 3.0
        self.z_vel_max_dn = 1.5
        self.a_xy = 3.0
        self.a_up = 4.0
        self.a_down = 3.0
        self.jerk = 4.0
        self.tko_speed = 1.5
        self.tko_acc = 0.5
        self.land_alt1 = 10.0
        self.ps.max_allowed_horizontal_error = 2.0
        self.ps.vertical_acceptance_radius = 0.8
        self.ps.horizontal_trajectory_gain = 0.5
        self.ps.target_acceptance_radius = 2.0
        self.descend = math.nan
        self.takeoff = False
        self.braking = False
        self._up = False
        self._rest = False

    def reset(self, p, v=None, target=None, a=None):
        """Start at ``p`` with velocity ``v`` and acceleration ``a`` (default 0; PX4
        ``FlightTaskAuto::activate``) toward ``target``; default: Hold's stop point (PX4
        ``Navigator::preproject_stop_point``: the braking distance ahead on the course, at
        ``MPC_JERK_AUTO``, ``MPC_ACC_HOR``; the current height)."""
        self.p = [float(p[0]), float(p[1]), float(p[2])]
        self.v = [0.0, 0.0, 0.0] if v is None else [float(v[0]), float(v[1]), float(v[2])]
        self.acc = [0.0, 0.0, 0.0] if a is None else [float(a[0]), float(a[1]), float(a[2])]
        self.ps.reset(self.acc, self.v, self.p)
        if target is None:
            vx, vy = self.v[0], self.v[1]
            vh = math.hypot(vx, vy)
            s = braking_distance(vh, self.jerk, self.a_xy, 0.6 * self.jerk) / vh if vh > 1e-6 else 0.0
            target = (self.p[0] + vx * s, self.p[1] + vy * s, self.p[2])
        self.set_target(target)
        self.descend = math.nan
        self.braking = False

    def set_target(self, target) -> None:
        """A new current triplet; the previous one is where the trajectory is now."""
        self._rest = False
        self.prev = list(self.p)
        self.target = [float(x) for x in target]

    def reactivate(self, p) -> None:
        """``FlightTaskAuto::reActivate`` (on the ground before the takeoff ramp): at ``p``,
        0.7 m/s down, the target kept."""
        self._rest = False
        self.p, self.v, self.acc = [float(c) for c in p], [0.0, 0.0, 0.7], [0.0, 0.0, 0.0]
        self.ps.reset(self.acc, self.v, self.p)

    def not_below(self, z: float) -> None:
        """Keep the vertical trajectory at or above height ``z`` (NED), not moving down."""
        tz = self.ps.traj[2]
        if tz.x > z:
            self._rest = False
            tz.set_position(z)
            self.p[2] = float(z)
        if tz.v > 0.0:
            self._rest = False
            tz.set_velocity(0.0)
            tz.set_acceleration(min(tz.a, 0.0))

    def force_z(self, z: float) -> None:
        """``forceSetPosition`` of the height (the vehicle rests on the ground)."""
        self._rest = False
        self.ps.traj[2].set_position(z)
        self.p[2] = float(z)

    def update(self, dt: float, position, alt: float = math.inf) -> None:
        """One cycle (``FlightTaskAuto::update``); ``position`` the vehicle's (NED, m), ``alt``
        its height above home (m, ``_dist_to_ground``)."""
        ps = self.ps
        tx, ty, tz = ps.traj
        tgt = self.target
        if self._rest and not self.takeoff and self.descend != self.descend:
            if tx.x == tgt[0] and ty.x == tgt[1] and tz.x == tgt[2]:
                return  # at rest on the target: PX4's trajectory stays there (the hot path's Hold)
            self._rest = False
        # _checkEmergencyBraking
        if not self.braking:
            vz = tz.v
            if vz > 1.3 * self.z_vel_max_dn or vz < -1.3 * self.z_vel_max_up or \
                    math.hypot(tx.v, ty.v) > 1.3 * self.xy_vel_max:
                self.braking = True
        elif abs(tz.v) < 0.01 and math.hypot(tx.v, ty.v) <= 0.01:
            self.braking = False
        # _updateTrajConstraints
        ps.cruise_speed = min(self.v_xy, self.xy_vel_max)
        ps.set_max_acceleration_xy(self.a_xy)
        ps.set_max_velocity_xy(self.xy_vel_max)
        ps.set_max_jerk(self.jerk)
        if self.braking:
            g = 9.80665
            ps.set_max_acceleration_xy(g)
            ps.set_max_acceleration_z(g)
            ps.set_max_jerk(g)
        elif self._up:
            vmax, amax = self.v_up, self.a_up
            if self.takeoff and alt < self.land_alt1:
                vmax, amax = self.tko_speed, min(amax, self.tko_acc)
                tz.set_position(float(position[2]))
            ps.set_max_velocity_z(vmax)
            ps.set_max_acceleration_z(amax)
        else:
            ps.set_max_acceleration_z(self.a_down)
            ps.set_max_velocity_z(self.v_down)
        if math.isfinite(self.descend):
            wp = (tgt[0], tgt[1], math.nan)
            ff = (math.nan, math.nan, self.descend)
        else:
            wp, ff = tgt, (math.nan, math.nan, math.nan)
        ps.generate(position, (self.prev, wp, tgt), ff, dt, self.braking)
        self.p, self.v, self.acc = p, v, a = ps.position, ps.velocity, ps.acceleration
        if not math.isfinite(p[0] + p[1] + p[2] + v[0] + v[1] + v[2] + a[0] + a[1] + a[2]):
            # extreme (finite) MPC_* values can overflow the polynomial: hold where the vehicle is
            hold = [float(c) for c in position]
            ps.reset((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), hold)
            self.p, self.v, self.acc = list(hold), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            self.target = list(hold)
        self._up = ps.unsmoothed_velocity[2] < 0.0
        if wp is tgt and not self.braking and all(abs(tgt[i] - self.p[i]) < 1e-6 and abs(self.v[i]) < 1e-6
                                                    and abs(self.acc[i]) < 1e-6 for i in range(3)):
            # converged (within 1 um, 1 um/s): settle exactly, so Hold costs nothing per cycle
            ps.reset((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), tgt)
            self.p, self.v, self.acc = list(tgt), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            self._rest = True

    def reached(self) -> bool:
        return all(abs(a - b) < 1e-3 for a, b in zip(self.p, self.target)) and \
            all(abs(x) < 1e-3 for x in self.v)


def _body_rate_reader(mr: Multirotor, airframe: Airframe):
    """A cheap function returning the true body rate (rad/s) of ``mr``, read every physics step.

    ``Multirotor.state`` copies the whole state (about 18 us); the rate controller needs only
    ``w``. Use ``Multirotor.body_rate`` if the physics model offers it; otherwise, for plants
    without direct feedthrough (``D = 0``, as identified rate plants are), the plant output
    ``w_axis = C_axis x_axis`` from the public ``plant_states`` (the states of the airframe's own
    state-space plants, Eq. (2.6)); otherwise ``state.w``.
    """
    if hasattr(type(mr), "body_rate"):
        return lambda: mr.body_rate
    Cs = [np.asarray(airframe.plants.matrices(a).C, dtype=float).ravel() for a in AXES]
    Ds = [float(np.asarray(airframe.plants.matrices(a).D, dtype=float).ravel()[0]) for a in AXES]
    if any(d != 0.0 for d in Ds):
        return lambda: mr.state.w
    if all(c.size == 1 for c in Cs):
        c0, c1, c2 = (float(c[0]) for c in Cs)

        def scalar():
            x = mr.plant_states
            return (c0 * float(x[0][0]), c1 * float(x[1][0]), c2 * float(x[2][0]))
        return scalar

    def general():
        x = mr.plant_states
        return (float(Cs[0] @ x[0]), float(Cs[1] @ x[1]), float(Cs[2] @ x[2]))
    return general


class SimulatedPX4:
    """The simulated vehicle and autopilot: physics + PX4's controllers + commander.

    Parameters
    ----------
    airframe : Airframe
    params : ParamStore
        Read live; changes of the rate gains, ``SIM_*`` and ``MPC_*`` take effect at once.
    seed : int, optional
        Seeds the sensor noise and the wind gusts.
    dt : float
        Physics step, s (default 1 ms).
    control_div : int
        Physics steps per control cycle (commander, land detector, attitude and position
        loops); default 4 (250 Hz).
    geo : GeoReference
        Geodetic origin of the local frame (the EKF origin, also the boot home).

    Notes
    -----
    Drive it with :meth:`step` (one physics step) or :meth:`run` (until a time); feed
    commands with :meth:`command` / :meth:`set_mode` and offboard setpoints with
    :meth:`offboard_body_rate`, :meth:`offboard_attitude`, :meth:`offboard_actuator`,
    :meth:`offboard_position`; read :meth:`snapshot`.
    """

    def __init__(self, airframe: Airframe, params: ParamStore, seed: int | None = None,
                 dt: float = 0.001, control_div: int = 4, geo: GeoReference | None = None):
        self.airframe = airframe
        self.params = params
        self.dt = float(dt)
        self.control_div = int(control_div)
        self.dt_control = self.dt * self.control_div
        self.geo = geo or GeoReference()
        self.mr = Multirotor(airframe, seed=seed, noise=bool(int(params["SIM_NOISE"])),
                             dt_physics=self.dt)
        self.mr.set_saturation(float(params["SIM_SAT"]))
        # the airframe's turbulence runs from the first lift-off, not from boot (the flight
        # meets the gusts of its seed whatever the pre-flight's length: Multirotor.hold_gusts)
        self.mr.hold_gusts()
        self._alloc = self.mr.allocation
        self._T_max = float(airframe.T_max)
        self._rates = _body_rate_reader(self.mr, airframe)
        self.commander = Commander(params, t=0.0)
        self.rate = RateController(params, self.dt)
        self.land = LandDetector(params)
        self._build_position()
        self._ref = _Reference()
        self._heading = HeadingSmoothing()
        self._yaw_mode = 0
        self._set_speeds()
        # manual input (MANUAL_CONTROL / RC_CHANNELS_OVERRIDE): PX4's selector and stick tasks
        self.manual = mi.ManualControlSelector(params)
        self._man_traj = mi.ManualTrajectory()
        self._man_yaw = mi.StickYaw()
        self._man_filt = [0.0, 0.0]
        self._man_thr_min = 0.0  # mc_att_control _manual_throttle_minimum (slewed)
        self._man_sp = None  # the trajectory setpoint of Altitude / Position (p, v, a, yaw, yawspeed)
        #: last RC_CHANNELS_OVERRIDE: (time s, channel values us, channel count), None: none
        self.rc_input = None
        self.home = (0.0, 0.0, 0.0)
        self.home_yaw = 0.0
        self._k = 0
        # control outputs held between control cycles
        self._rate_sp = (0.0, 0.0, 0.0)
        self._thrust_sp = 0.0
        self._q_sp = (1.0, 0.0, 0.0, 0.0)
        self._torque_direct: tuple | None = None
        self._motors_off = True
        self._landed_any = True
        self._in_descend = False
        self._T_cmd = _ZERO4
        # offboard setpoint (applied only while in OFFBOARD, as PX4)
        self._ob_kind = None
        self._ob_rates = (0.0, 0.0, 0.0)
        self._ob_thrust = 0.0
        self._ob_q = None
        self._ob_yawrate = math.nan
        self._ob_controls = None
        self._ob_pos = None
        self._yaw_hold = 0.0
        # the automatic modes' heading (FlightTaskAuto: _set_heading_from_mode, _smoothYaw)
        self._yaw_sp = 0.0  # FlightTaskAuto's _yaw_setpoint before the smoothing (held: "locked")
        self._triplet_yaw = math.nan  # the navigator's triplet yaw, rad (NaN: from MPC_YAW_MODE)
        self._yawspeed_ff = 0.0
        self._takeoff_target = None
        self._takeoff_climb = True
        self._pos_idle = True  # the position controller idles on the ground (PX4 not taken off)
        #: time of the last arming, us on the boot clock (0: never armed), FLIGHT_INFORMATION
        self.armed_time_us = 0
        # PX4's smooth takeoff (TakeoffHandling) for OFFBOARD position / velocity / acceleration
        self.takeoff_state = TKO_DISARMED
        self._tko_progress = 0.0
        self._tilt_lim = math.radians(float(params["MPC_TILTMAX_LND"]))  # PX4 _tilt_limit_slew_rate
        # Return: phase, return altitude (NED z), home (x, y, z), cached parameters
        self._rtl_phase = RTL_IDLE
        self._rtl_z = 0.0
        self._rtl_hold_t = 0.0
        self._rtl_cfg = (0.0, 0.0, 0.8, 2.0, 3.0, 5.0)
        #: the stored fence items (the server's mission manager sets it: ``lambda: fence.items``)
        self.fence_items = lambda: ()
        self._geofence = GeofenceCheck(self.geo.to_local)
        self._gf_next = 0.0  # time of the next geofence check, s
        self._gf_breached = False
        self.steps = 0
        #: the compiled physics step (None: the Python reference, :meth:`_physics_step`)
        self._kern = _PHYSICS
        #: physics steps whose rate setpoint, torque or thrust was not finite (replaced as PX4 does)
        self.nonfinite_guards = 0
        self._apply_env()
        params.subscribe(self._on_param)
        self._handle_events()

    # ------------------------------------------------------------------ parameters
    def _build_position(self) -> None:
        P, af = self.params, self.airframe
        kp, kd, ki = px4_position_gains(P)
        # PX4's ranges (parameter metadata: MPC_THR_MAX 0..1, MPC_THR_MIN 0.05..1), which PX4
        # does not enforce over MAVLink; the mock clamps so the controller can be built
        sat = min(max(float(P["SIM_SAT"]), 1e-3), 1.0)  # as Multirotor.set_saturation gets it
        tmax = min(max(float(P["MPC_THR_MAX"]), 0.01), sat) * 4.0 * self._T_max
        tmin = min(max(float(P["MPC_THR_MIN"]), 0.0), 1.0) * 4.0 * self._T_max
        tilt = math.radians(min(max(float(P["MPC_TILTMAX_AIR"]), 1.0), 89.0))
        self.pos_ctl = PositionController(af.mass, kp=kp, kd=kd, ki=ki, tilt_max=tilt,
                                          thrust_max=tmax, g=af.g,
                                          thrust_min=min(tmin, 0.99 * tmax))
        # OFFBOARD position / velocity / acceleration: PX4's PositionControl itself, with the
        # true hover thrust (what PX4's hover thrust estimator converges to)
        if not hasattr(self, "_pxc"):
            self._pxc = PX4PositionControl()
        self._pxc.configure(P, af.mass * af.g / (4.0 * self._T_max), self.dt_control)
        if not hasattr(self, "_pxm"):
            self._pxm = PX4PositionControl()  # Altitude / Position (the manual flight tasks)
        self._pxm.configure(P, af.mass * af.g / (4.0 * self._T_max), self.dt_control)

    def _set_speeds(self) -> None:
        """The trajectory's constraints from PX4's parameters (FlightTaskAuto's), each clamped
        to its range in PX4's parameter metadata (``multicopter_*_params.c``; PX4 does not
        enforce them over MAVLink, but outside them its polynomial overflows: a jerk of 3e38
        gave an acceleration of 1e33 m/s^2)."""
        P, ref = self.params, self._ref

        def rng(name: str, lo: float, hi: float) -> float:
            x = float(P[name])
            return lo if not x >= lo else (hi if x > hi else x)  # NaN -> lo
        ref.v_xy = ref.cruise = rng("MPC_XY_CRUISE", 3.0, 20.0)
        ref.xy_vel_max = rng("MPC_XY_VEL_MAX", 0.0, 20.0)
        ref.v_up = rng("MPC_Z_V_AUTO_UP", 0.5, 8.0)
        ref.v_down = rng("MPC_Z_V_AUTO_DN", 0.5, 4.0)
        ref.z_vel_max_up = rng("MPC_Z_VEL_MAX_UP", 0.5, 8.0)
        ref.z_vel_max_dn = rng("MPC_Z_VEL_MAX_DN", 0.5, 4.0)
        ref.a_xy = rng("MPC_ACC_HOR", 2.0, 15.0)
        ref.a_up = rng("MPC_ACC_UP_MAX", 2.0, 15.0)
        ref.a_down = rng("MPC_ACC_DOWN_MAX", 2.0, 15.0)
        ref.jerk = rng("MPC_JERK_AUTO", 1.0, 80.0)
        ref.tko_speed = rng("MPC_TKO_SPEED", 1.0, 5.0)
        ref.tko_acc = ref.tko_speed / rng("MPC_TKO_RAMP_T", 0.01, 5.0)
        ref.land_alt1 = float(P["MPC_LAND_ALT1"])
        ps = ref.ps
        ps.max_allowed_horizontal_error = rng("MPC_XY_ERR_MAX", 0.1, 10.0)
        ps.vertical_acceptance_radius = rng("NAV_MC_ALT_RAD", 0.05, 200.0)
        ps.horizontal_trajectory_gain = rng("MPC_XY_TRAJ_P", 0.1, 1.0)
        ps.target_acceptance_radius = rng("NAV_ACC_RAD", 0.05, 200.0)
        # the heading (FlightTaskAuto's MPC_YAW_MODE; HeadingSmoothing's limits, their metadata ranges)
        mode = float(P["MPC_YAW_MODE"])
        self._yaw_mode = int(mode) if math.isfinite(mode) else 0
        self._heading.set_limits(math.radians(rng("MPC_YAWRAUTO_MAX", 5.0, 360.0)),
                                 math.radians(rng("MPC_YAWRAUTO_ACC", 5.0, 360.0)))

    def _apply_env(self) -> None:
        P = self.params
        self.mr.set_wind(mean=(float(P["SIM_WIND_N"]), float(P["SIM_WIND_E"]), float(P["SIM_WIND_D"])))
        self.mr.set_external_force((float(P["SIM_FORCE_N"]), float(P["SIM_FORCE_E"]), float(P["SIM_FORCE_D"])))

    def _on_param(self, name: str, value) -> None:
        if name in RATE_PARAM_NAMES or name == "SIM_RATE_INT":
            self.rate.rebuild()
        elif name == "MC_YAW_TQ_CUTOFF":
            self.rate.set_yaw_cutoff()
        elif name == "SIM_SAT":
            self.mr.set_saturation(min(max(float(value), 1e-3), 1.0))
            self._alloc = self.mr.allocation
            self._build_position()
        elif name.startswith("MPC_"):
            self._build_position()
            self._set_speeds()
        elif name == "SIM_NOISE":
            self.mr.noise = bool(int(value))
        elif name.startswith("SIM_WIND_") or name.startswith("SIM_FORCE_"):
            self._apply_env()

    # ------------------------------------------------------------------ time
    @property
    def t(self) -> float:
        """Simulation time, s."""
        return self._k * self.dt

    @property
    def time_boot_ms(self) -> int:
        return int(self._k * self.dt * 1000.0 + 1e-6) & 0xFFFFFFFF

    @property
    def time_usec(self) -> int:
        return int(round(self._k * self.dt * 1e6))

    @property
    def nav_state(self) -> NavState:
        return self.commander.nav_state

    @property
    def armed(self) -> bool:
        return self.commander.armed

    @property
    def in_offboard(self) -> bool:
        return self.commander.nav_state == NavState.OFFBOARD

    # ------------------------------------------------------------------ commands
    def command(self, command: int, params: tuple) -> MavResult:
        """A COMMAND_LONG / COMMAND_INT for the commander (see :meth:`Commander.command`)."""
        r = self.commander.command(self.t, command, params)
        self._handle_events()
        return r

    def set_mode(self, base_mode: int, main_mode: int, sub_mode: int) -> MavResult:
        r = self.commander.set_mode(self.t, base_mode, main_mode, sub_mode)
        self._handle_events()
        return r

    # ------------------------------------------------------------------ offboard setpoints
    def _offboard(self, kind: str) -> bool:
        self.commander.offboard_setpoint(self.t, kind)
        self._handle_events()
        if self.commander.nav_state == NavState.OFFBOARD:
            self._ob_kind = kind
            return True
        return False

    def offboard_body_rate(self, rates, thrust: float | None) -> None:
        """SET_ATTITUDE_TARGET in body-rate mode: rates rad/s FRD (None axis: 0), thrust 0..1."""
        if self._offboard("body_rate"):
            self._ob_rates = tuple(0.0 if r is None or not math.isfinite(r) else float(r) for r in rates)
            if thrust is not None and math.isfinite(thrust):
                self._ob_thrust = min(max(float(thrust), 0.0), 1.0)
            self._apply_offboard_now()

    def offboard_attitude(self, q, thrust: float | None, yaw_rate: float = math.nan) -> None:
        """SET_ATTITUDE_TARGET in attitude mode: q (w, x, y, z), thrust 0..1, yaw rate ff rad/s.

        A quaternion that cannot be normalized (non-finite, or of norm below 1e-6: PX4's
        ``Quatf::normalize`` makes NaN of it) is refused before anything changes: returns
        False. (MulticopterRateControl would replace the resulting NaN rate setpoint by the
        measured rate, i.e. fly with no attitude control; the mock keeps the last setpoint.)
        """
        qf = tuple(float(x) for x in q)
        n2 = sum(x * x for x in qf)
        if not (math.isfinite(n2) and n2 > 1e-12):
            return False
        if not math.isfinite(float(yaw_rate)):
            yaw_rate = math.nan
        if self._offboard("attitude"):
            self._ob_q = so3.quat_normalize(qf)
            self._ob_yawrate = float(yaw_rate)
            if thrust is not None and math.isfinite(thrust):
                self._ob_thrust = min(max(float(thrust), 0.0), 1.0)
        return True

    def offboard_actuator(self, controls) -> None:
        """SET_ACTUATOR_CONTROL_TARGET group 0: controls[0..2] torque -1..1, controls[3] thrust 0..1."""
        if self._offboard("actuator"):
            c = [float(x) if math.isfinite(float(x)) else 0.0 for x in controls[:4]]
            self._ob_controls = (min(max(c[0], -1.0), 1.0), min(max(c[1], -1.0), 1.0),
                                 min(max(c[2], -1.0), 1.0), min(max(c[3], 0.0), 1.0))
            self._apply_offboard_now()

    def offboard_position(self, p=None, v=None, a=None, yaw=math.nan, yaw_rate=math.nan) -> None:
        """SET_POSITION_TARGET_*: position / velocity / acceleration (NED, m, m/s, m/s^2; None:
        ignored; a NaN component: that axis not controlled by it, as PX4's
        ``trajectory_setpoint``), yaw (rad) and yaw rate (rad/s, NaN: ignored).

        The caller checks the setpoint the way PX4's ``PositionControl::_inputValid`` does
        (every axis has some finite setpoint, x and y in pairs); non-finite values become NaN.
        """
        def vec(x):
            if x is None:
                return None
            out = [float(c) if math.isfinite(float(c)) else math.nan for c in x]
            return None if all(math.isnan(c) for c in out) else out

        p, v, a = vec(p), vec(v), vec(a)
        if p is None and v is None and a is None:
            return
        yaw = float(yaw) if math.isfinite(float(yaw)) else math.nan
        yaw_rate = float(yaw_rate) if math.isfinite(float(yaw_rate)) else math.nan
        kind = "position" if p is not None else ("velocity" if v is not None else "acceleration")
        if self._offboard(kind):
            st = self.mr.state
            if self._ob_pos is None:
                self._ref.reset(st.p)
            if p is not None:
                self._ref.p = [p[i] if math.isfinite(p[i]) else self._ref.p[i] for i in range(3)]
            self._ob_pos = (p, v, a, yaw, yaw_rate)

    def manual_control(self, x, y, z, r) -> None:
        """MANUAL_CONTROL (QGroundControl's virtual joystick): x pitch, y roll, r yaw in
        -1000..1000, z throttle 0..1000 (:func:`mock_fcu.manual_input.sticks_from_manual_control`;
        the caller has checked the target system)."""
        self.manual.update(self.t, mi.sticks_from_manual_control(x, y, z, r, self.t))

    def rc_override(self, values) -> None:
        """RC_CHANNELS_OVERRIDE channel values (us; 65535 / 0 ignored as PX4): an RC input,
        through ``RC_MAP_*`` and ``RCn_*`` (:func:`mock_fcu.manual_input.sticks_from_rc_channels`)."""
        vals = [int(v) for v in values]
        n = mi.rc_channel_count(vals)
        vals = [0 if v == 0xFFFF or (i > 7 and v == 0) else v for i, v in enumerate(vals)]
        self.rc_input = (self.t, tuple(vals), n)
        s = mi.sticks_from_rc_channels(vals, self.params, self.t)
        if s is not None:
            self.manual.update(self.t, s)

    def _apply_offboard_now(self) -> None:
        """Body-rate and actuator setpoints act at the next physics step (the rate loop rate)."""
        if self._ob_kind == "body_rate" and self.commander.armed:
            self._rate_sp = self._ob_rates
            self._thrust_sp = self._ob_thrust
            self._torque_direct = None
        elif self._ob_kind == "actuator" and self.commander.armed and self._ob_controls is not None:
            self._torque_direct = self._ob_controls[:3]
            self._thrust_sp = self._ob_controls[3]

    # ------------------------------------------------------------------ events
    def _handle_events(self) -> None:
        for ev in self.commander.pop_events():
            if ev.kind == "armed":
                self.armed_time_us = self.time_usec  # PX4 vehicle_status.armed_time (boot clock)
                st = self.mr.state
                self.home = tuple(float(x) for x in st.p)
                self.home_yaw = so3.rot_to_euler(st.R)[2]
                self.rate.reset()
                self.pos_ctl.reset()
                self._enter_mode(self.commander.nav_state)
            elif ev.kind == "disarmed":
                self.rate.reset()
                self._takeoff_target = None
                self._enter_mode(self.commander.nav_state)
            elif ev.kind == "mode":
                self._enter_mode(ev.data[1], ev.data[0])
            elif ev.kind == "home":
                if ev.data is None:
                    self.home = tuple(float(x) for x in self.mr.state.p)
                else:
                    self.home = self.geo.to_local(*ev.data)
            elif ev.kind == "takeoff":
                self._set_takeoff_target(ev.data)
                if self.commander.nav_state == NavState.AUTO_TAKEOFF:
                    self._enter_mode(NavState.AUTO_TAKEOFF)
            elif ev.kind == "reposition":
                self._reposition(*ev.data)

    def _set_takeoff_target(self, alt_amsl: float, quiet: bool = False) -> None:
        """The takeoff altitude of MAV_CMD_NAV_TAKEOFF, as PX4's ``Takeoff::set_takeoff_position``
        (``src/modules/navigator/takeoff.cpp``): param7 is AMSL; NaN takes ``MIS_TAKEOFF_ALT``
        above the current altitude ("Using default takeoff altitude"); an altitude below the
        current one becomes the current one ("Already higher than takeoff altitude"): PX4 main
        does not clamp it to MIS_TAKEOFF_ALT, so the vehicle stays on the ground in Takeoff
        (``mission_block.cpp``: a takeoff is not reached while landed) until COM_DISARM_PRFLT
        disarms it, as seen on PX4 SITL (there the texts are events, not STATUSTEXT)."""
        z = float(self.mr.state.p[2])
        if math.isfinite(alt_amsl):
            target = self.geo.alt - alt_amsl  # NED z of the AMSL altitude
        else:
            mis = float(self.params["MIS_TAKEOFF_ALT"])
            target = z - mis
            if not quiet:
                self.commander.notify(6, f"Using default takeoff altitude: {mis:.1f} m")
        if target > z:
            target = z
            if not quiet:
                self.commander.notify(2, "Already higher than takeoff altitude")
        self._takeoff_target = target
        self._takeoff_climb = target < z - 1e-3

    def _enter_mode(self, nav: NavState, old: NavState | None = None) -> None:
        """Set the controllers up for a new navigation state (PX4 flight-task activation).

        The position reference restarts from the current position and velocity and, in
        Hold / Position, stops where braking at the acceleration limits ends (PX4's Hold
        brakes); after Takeoff, Hold keeps the takeoff target. The position controller's
        integrator is kept between position-controlled modes and reset when position control
        starts (from OFFBOARD rates, the manual modes, disarmed), as PX4 re-initializes it.
        """
        st = self.mr.state
        self._yaw_hold = so3.rot_to_euler(st.R)[2]
        self._set_speeds()
        if nav == NavState.OFFBOARD:
            self._ob_kind = None  # hold the previous outputs until the first setpoint in OFFBOARD
            self._ob_pos = None
            self._pxc.reset()
            return
        self._torque_direct = None
        if nav in (NavState.ALTCTL, NavState.POSCTL, NavState.MANUAL, NavState.STAB, NavState.ACRO):
            self._man_traj.reset(st.p, st.v, self._yaw_hold)
            self._man_yaw.reset()
            self._man_filt = [0.0, 0.0]
            self._man_sp = None
            self._pxm.reset()
        if old is None or old not in _POSITION_MODES:
            self.pos_ctl.reset()
        if nav in _AUTO_TASK_MODES:
            # the navigator's new triplet: no yaw (Hold, Takeoff: "handled by FlightTaskAuto"),
            # Land the heading now (FlightTaskAuto::_prepareLandSetpoints _land_heading); Return's
            # phases set theirs (_rtl_start)
            self._triplet_yaw = self._yaw_hold if nav == NavState.AUTO_LAND else math.nan
            if old not in _AUTO_TASK_MODES:  # FlightTaskAuto::activate: _yaw_setpoint = _yaw
                self._heading.reset(self._yaw_hold, 0.0)
                self._yaw_sp = self._yaw_hold
        if old == NavState.AUTO_TAKEOFF and nav == NavState.AUTO_LOITER:
            return  # continue to the takeoff target
        if old in _AUTO_TASK_MODES and nav in _AUTO_TASK_MODES:
            # one FlightTaskAuto flies all of them: the trajectory goes on, a new triplet
            # (Hold: the stop point ahead at the current height, as the navigator's loiter)
            ref = self._ref
            ref.descend = math.nan
            vx, vy = ref.v[0], ref.v[1]
            vh = math.hypot(vx, vy)
            s = braking_distance(vh, ref.jerk, ref.a_xy, 0.6 * ref.jerk) / vh if vh > 1e-6 else 0.0
            ref.set_target((float(st.p[0]) + vx * s, float(st.p[1]) + vy * s, float(st.p[2])))
        else:
            self._ref.reset(st.p, st.v)
        if nav == NavState.AUTO_RTL:
            self._rtl_start(st)
        if nav == NavState.AUTO_TAKEOFF:
            if self._takeoff_target is None:
                self._set_takeoff_target(math.nan, quiet=True)  # the command's event follows
            self._ref.set_target((float(st.p[0]), float(st.p[1]), min(self._takeoff_target, float(st.p[2]))))

    def _rtl_start(self, st) -> None:
        """Return activated (PX4 ``RtlDirect::on_activation``, RTL_TYPE 0: home by the direct
        path): the return altitude by :func:`rtl_return_altitude`, then climb there (if
        below), fly home at it (``MPC_XY_CRUISE``), and land (``RTL_LAND_DELAY`` 0) or first
        descend to ``RTL_DESCEND_ALT`` and wait ``RTL_LAND_DELAY`` s (< 0: for ever). Landed:
        nothing (PX4 "for safety reasons don't go into RTL if landed"). The parameters are
        read here, once per activation."""
        P = self.params
        hx, hy, hz = self.home
        x, y, z = float(st.p[0]), float(st.p[1]), float(st.p[2])
        alt, dist = hz - z, math.hypot(x - hx, y - hy)
        rtl_alt = rtl_return_altitude(alt, dist, float(P["RTL_RETURN_ALT"]), int(P["RTL_CONE_ANG"]),
                                      float(P["NAV_ACC_RAD"]), float(P["RTL_MIN_DIST"]))
        self._rtl_z = hz - rtl_alt
        delay = float(P["RTL_LAND_DELAY"])
        descend_z = hz - min(float(P["RTL_DESCEND_ALT"]), rtl_alt)
        #: (land delay s, loiter-down z, altitude acceptance m, acceptance radius m, climb m/s, cruise m/s)
        self._rtl_cfg = (delay, descend_z, float(P["NAV_MC_ALT_RAD"]), float(P["NAV_ACC_RAD"]),
                         float(P["MPC_Z_V_AUTO_UP"]), float(P["MPC_XY_CRUISE"]))
        if self.land.landed:
            self._rtl_phase = RTL_IDLE
            return
        home_amsl = self.geo.alt - hz
        self.commander.notify(6, f"RTL: start return at {math.ceil(home_amsl + rtl_alt)} m "
                                 f"({math.ceil(rtl_alt)} m above destination)")
        ref = self._ref
        if alt < rtl_alt:
            self._rtl_phase = RTL_CLIMB
            ref.set_target((x, y, self._rtl_z))  # RtlDirect: climb at the current position
            self._triplet_yaw = so3.rot_to_euler(st.R)[2]  # (RtlDirect CLIMBING: the heading now)
        else:
            self._rtl_move(x, y)

    def _rtl_move(self, x: float, y: float) -> None:
        """Return's MOVE_TO_LOITER: home at the return altitude, the heading from MPC_YAW_MODE
        (toward home), or home's if closer than RTL_MIN_DIST (``rtl_direct.cpp``)."""
        self._rtl_phase = RTL_MOVE
        hx, hy, _ = self.home
        self._ref.set_target((hx, hy, self._rtl_z))
        close = math.hypot(x - hx, y - hy) < float(self.params["RTL_MIN_DIST"])
        self._triplet_yaw = self.home_yaw if close else math.nan

    def _rtl_cycle(self, st) -> bool:
        """One control cycle of Return: advance the phase (PX4 ``RtlDirect::_updateRtlState``,
        a phase ends when the vehicle is within ``NAV_MC_ALT_RAD`` of its altitude and, moving,
        within ``NAV_ACC_RAD`` of home). True in the landing phase."""
        phase = self._rtl_phase
        if phase == RTL_LAND:
            return True
        delay, descend_z, alt_rad, acc_rad, _, _ = self._rtl_cfg
        hx, hy, hz = self.home
        ref = self._ref
        z = float(st.p[2])
        if phase == RTL_CLIMB:
            if abs(z - self._rtl_z) < alt_rad:
                self._rtl_move(float(st.p[0]), float(st.p[1]))
        elif phase == RTL_MOVE:
            if abs(z - self._rtl_z) < alt_rad and math.hypot(float(st.p[0]) - hx, float(st.p[1]) - hy) < acc_rad:
                self._triplet_yaw = self.home_yaw  # (LOITER_DOWN, LAND: the destination's yaw)
                if delay != 0.0:
                    self._rtl_phase = RTL_LOITER_DOWN
                    ref.set_target((hx, hy, descend_z))
                else:
                    return self._rtl_land()
        elif phase == RTL_LOITER_DOWN:
            if abs(z - descend_z) < alt_rad:
                self._rtl_phase = RTL_LOITER_HOLD
                self._rtl_hold_t = self.t
                if delay < 0.0:
                    self.commander.notify(6, "RTL: completed, loitering")
        elif phase == RTL_LOITER_HOLD:
            if delay > 0.0 and self.t - self._rtl_hold_t >= delay:
                return self._rtl_land()
        return False

    def _rtl_land(self) -> bool:
        self._rtl_phase = RTL_LAND
        self._triplet_yaw = self.home_yaw
        hx, hy, _ = self.home
        self._ref.set_target((hx, hy, self._ref.target[2]))
        self.commander.notify(6, "RTL: land at destination")
        return True

    def _reposition(self, lat: float, lon: float, alt: float, yaw: float, speed: float) -> None:
        """Hold at a new position (MAV_CMD_DO_REPOSITION): NaN coordinates keep the current ones;
        ``yaw`` (param4) in rad as PX4's navigator takes it (``navigator_main.cpp``:
        ``rep->current.yaw = cmd.param4``), NaN: the heading from MPC_YAW_MODE."""
        ref = self._ref
        x, y, z = ref.target
        if math.isfinite(lat) and math.isfinite(lon):
            x, y, _ = self.geo.to_local(lat, lon, self.geo.alt)
        if math.isfinite(alt):
            z = self.geo.alt - alt
        ref.set_target((x, y, z))
        # the triplet's cruising speed (FlightTaskAuto: at most MPC_XY_VEL_MAX)
        # (none, -1: FlightTaskAuto falls back to MPC_XY_CRUISE)
        ref.v_xy = speed if math.isfinite(speed) and speed > 0.0 else ref.cruise
        self._triplet_yaw = float(yaw) if math.isfinite(yaw) else math.nan

    # ------------------------------------------------------------------ control cycle
    def _land_speed(self, z: float) -> float:
        """Descent speed of Land, m/s: PX4 ``FlightTaskAuto::_prepareLandSetpoints``,
        ``interpolate(dist_to_ground, MPC_LAND_ALT2, MPC_LAND_ALT1, MPC_LAND_SPEED,
        MPC_Z_VEL_MAX_DN)`` (``MPC_LAND_ALT1`` at least ``MPC_LAND_ALT2``, ``updateParams``), and
        ``MPC_LAND_CRWL`` within ``MPC_LAND_ALT3`` of the ground by the range finder (SIH has
        one, the mock's DISTANCE_SENSOR: the height above home)."""
        P = self.params
        alt = self.home[2] - z
        a2 = float(P["MPC_LAND_ALT2"])
        a1 = max(float(P["MPC_LAND_ALT1"]), a2)
        vl, vd = float(P["MPC_LAND_SPEED"]), float(P["MPC_Z_VEL_MAX_DN"])
        if alt <= float(P["MPC_LAND_ALT3"]):
            return float(P["MPC_LAND_CRWL"])
        if alt <= a2:
            return vl
        if alt > a1:
            return vd
        return vl + (vd - vl) * (alt - a2) / (a1 - a2)

    def _control_cycle(self) -> None:
        t = self.t
        mr = self.mr
        cmd = self.commander
        sticks = self.manual.update(t)
        cmd.set_manual_control(t, sticks is not None, sticks.throttle if sticks is not None else 0.0)
        # land detector on the last commanded thrust, then the commander
        gc, maybe, landed = self.land.update(t, cmd.armed, mr.velocity, mr.body_rate, self._thrust_sp,
                                             self._in_descend, self._climb_rate_control())
        cmd.update(t, landed, maybe)
        if t >= self._gf_next - 1e-9:
            self._geofence_cycle(t)
        self._handle_events()
        self._update_takeoff(landed)
        if cmd.nav_state == NavState.AUTO_TAKEOFF and cmd.armed and not landed and self._takeoff_reached():
            cmd.takeoff_complete(t)
            self._handle_events()
        self._landed_any = maybe or landed
        nav = cmd.nav_state
        self._motors_off = (not cmd.armed) or nav == NavState.TERMINATION
        self._in_descend = False
        if self._motors_off:
            self._rate_sp, self._thrust_sp, self._torque_direct = (0.0, 0.0, 0.0), 0.0, None
            return
        if nav == NavState.OFFBOARD:
            if self._ob_kind is None or self._ob_kind in ("body_rate", "actuator"):
                return  # held setpoint (or the previous mode's outputs until the first one)
            self._offboard_cycle(mr.state)
            return
        if nav in (NavState.ALTCTL, NavState.POSCTL) and sticks is not None:
            self._manual_position_cycle(nav, mr.state, sticks, landed)
            return
        if nav in (NavState.MANUAL, NavState.STAB, NavState.ACRO) and sticks is not None:
            self._manual_attitude_cycle(nav, mr.state, sticks, landed)
            return
        self._auto_cycle(nav, mr.state, landed, maybe, gc)

    def _geofence_cycle(self, t: float) -> None:
        """PX4 ``Navigator::geofence_breach_check`` (every 0.2 s, ``GF_ACTION`` not 0, with a
        global position): the result to the commander; on a new breach with ``GF_ACTION`` 2
        (Hold) while armed, a reposition to the position of the check (``GF_PREDICT`` 0), which
        the Hold flies to: it brakes beyond that point and comes back."""
        self._gf_next = t + GF_CHECK_INTERVAL
        P = self.params
        act = int(P["GF_ACTION"])
        items = self.fence_items()
        if act == 0 or int(P["SIM_GPS_FAIL"]) != 0 or not (
                items or float(P["GF_MAX_HOR_DIST"]) > 0.0 or float(P["GF_MAX_VER_DIST"]) > 0.0):
            breached = False
        else:
            x, y, z = (float(c) for c in self.mr.state.p)
            finite = math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
            lat, lon = self.geo.to_global(x, y, z)[:2] if items and finite else (math.nan, math.nan)
            breached = self._geofence.check(items, P, x, y, z, lat, lon, self.home).any
        cmd = self.commander
        new = breached and not self._gf_breached
        self._gf_breached = breached
        cmd.set_geofence_breached(t, breached)
        if new and act == 2 and cmd.armed:
            self._handle_events()  # (the switch to Hold first: it starts the trajectory)
            if cmd.nav_state == NavState.AUTO_LOITER:
                st = self.mr.state
                self._ref.set_target((float(st.p[0]), float(st.p[1]), float(st.p[2])))

    def _takeoff_reached(self) -> bool:
        """PX4 ``MissionBlock::is_mission_item_reached`` for a multicopter takeoff: only the
        altitude, above the target less ``NAV_MC_ALT_RAD`` (half the takeoff height when that
        is below the radius); the vehicle goes on to the target in Hold."""
        tgt = self._ref.target[2]
        rad = float(self.params["NAV_MC_ALT_RAD"])
        tko_alt = self.home[2] - tgt
        if 0.0 < tko_alt < rad:
            rad = 0.5 * tko_alt
        return float(self.mr.position[2]) < tgt + rad

    def _climb_rate_control(self) -> bool:
        """PX4 ``vehicle_control_mode.flag_control_climb_rate_enabled`` of the current mode."""
        nav = self.commander.nav_state
        if nav in _POSITION_MODES:
            return True
        return nav == NavState.OFFBOARD and self._ob_kind in ("position", "velocity", "acceleration")

    def _update_takeoff(self, landed: bool) -> None:
        """PX4 ``TakeoffHandling::updateTakeoffState`` (``mc_pos_control/Takeoff/Takeoff.cpp``).

        disarmed -> spoolup (armed) -> ready for takeoff (armed for ``COM_SPOOLUP_TIME``) ->
        rampup (an OFFBOARD setpoint asks to go up: a position above, a climb velocity or an
        upward acceleration, as ``MulticopterPositionControl`` sets ``want_takeoff``) ->
        flight (ramp done after ``MPC_TKO_RAMP_T``); landed in flight -> ready. In the modes
        the mock's automatic controller flies (Takeoff, Hold, ...) a vehicle in the air is
        in flight (their own climb handles the takeoff).
        """
        cmd = self.commander
        st = self.takeoff_state
        if not cmd.armed:
            self.takeoff_state = TKO_DISARMED
            return
        P = self.params
        if st == TKO_DISARMED:
            st = TKO_SPOOLUP
        if st == TKO_SPOOLUP and self.time_usec - self.armed_time_us >= 1e6 * float(P["COM_SPOOLUP_TIME"]):
            st = TKO_READY
        offboard = cmd.nav_state == NavState.OFFBOARD and self._ob_kind in ("position", "velocity", "acceleration")
        manual = cmd.nav_state in (NavState.ALTCTL, NavState.POSCTL) and self._man_sp is not None
        if not offboard and not manual:
            if st >= TKO_READY:
                st = TKO_READY if landed else TKO_FLIGHT
            self.takeoff_state = st
            return
        if st == TKO_READY and (self._man_traj.want_takeoff() if manual else self._offboard_wants_takeoff()):
            st = TKO_RAMPUP
            self._tko_progress = 0.0
        if st == TKO_RAMPUP and self._tko_progress >= 1.0:
            st = TKO_FLIGHT
        if st == TKO_FLIGHT and landed:
            st = TKO_READY
        self.takeoff_state = st

    def _offboard_wants_takeoff(self) -> bool:
        """An OFFBOARD setpoint asks to go up: a position above, a climb velocity or an upward
        acceleration (``MulticopterPositionControl``'s ``want_takeoff``)."""
        if self._ob_pos is None:
            return False
        p, v, a = self._ob_pos[:3]
        z = float(self.mr.state.p[2])
        return bool((p is not None and math.isfinite(p[2]) and p[2] < z)
                    or (v is not None and math.isfinite(v[2]) and v[2] < 0.0)
                    or (a is not None and math.isfinite(a[2]) and a[2] < 0.0))

    def _offboard_cycle(self, st) -> None:
        kind = self._ob_kind
        if kind is None or kind in ("body_rate", "actuator"):
            return  # held setpoint (or the previous mode's outputs until the first one)
        q = so3.rot_to_quat(st.R)
        if kind == "attitude":
            q_d, thrust, yr = self._ob_q, self._ob_thrust, self._ob_yawrate
        else:
            # PX4 main: the setpoint goes to PositionControl as it is (PX4PositionControl)
            p_sp, v_sp, a_sp, yaw, yaw_rate = self._ob_pos
            nan3 = (math.nan, math.nan, math.nan)
            q_d, thrust = self._trajectory_cycle(st, self._pxc, p_sp or nan3, v_sp or nan3, a_sp or nan3,
                                                 yaw, yaw_rate)
            yr = math.nan
        self._q_sp = q_d
        self._rate_sp = self._attitude(q, q_d, yr)
        self._thrust_sp = thrust
        self._torque_direct = None

    def _trajectory_cycle(self, st, pc: PX4PositionControl, ps, vs, as_, yaw: float, yaw_rate: float):
        """A trajectory setpoint through ``MulticopterPositionControl`` (smooth takeoff, tilt
        limit slew) and ``PositionControl`` ``pc``: returns ``(q_d, thrust 0..1)``; the yaw
        hold follows ``yaw`` (or integrates ``yaw_rate``)."""
        dtc = self.dt_control
        nan3 = (math.nan, math.nan, math.nan)
        # MulticopterPositionControl's smooth takeoff around PositionControl
        P, tko = self.params, self.takeoff_state
        flying = tko >= TKO_FLIGHT
        if tko == TKO_RAMPUP and math.isfinite(vs[2]):
            as_ = (as_[0], as_[1], math.nan)  # the ramp is not amended by a feedforward
        if tko < TKO_RAMPUP or (flying and self.land.ground_contact):
            # not flying yet (or on the ground): no corrections, no thrust
            ps, vs, as_ = nan3, nan3, (0.0, 0.0, 100.0)
            pc.reset()
        vmax_up = max(float(P["MPC_Z_VEL_MAX_UP"]), 0.0)
        if tko < TKO_RAMPUP or tko == TKO_RAMPUP:
            vz0 = -PX4PositionControl.G / max(float(P["MPC_Z_VEL_P_ACC"]), 0.01)
            if tko == TKO_RAMPUP:
                ramp_t = float(P["MPC_TKO_RAMP_T"])
                self._tko_progress = self._tko_progress + dtc / ramp_t if ramp_t > dtc else 1.0
                up = vz0 + self._tko_progress * (vmax_up - vz0) if self._tko_progress < 1.0 else vmax_up
            else:
                up = vz0
        else:
            up = vmax_up
        tilt_t = math.radians(float(P["MPC_TILTMAX_AIR" if flying else "MPC_TILTMAX_LND"]))
        d = 0.2 * dtc  # SlewRate 0.2 rad/s on the tilt limit
        self._tilt_lim = min(max(tilt_t, self._tilt_lim - d), self._tilt_lim + d)
        pc.tilt = min(self._tilt_lim, math.radians(89.0))
        pc.lim_up = min(up, vmax_up)
        pc.thr_min = max(float(P["MPC_THR_MIN"]), 10e-4) if flying else 10e-4
        thr = pc.update(st.p, st.v, ps, vs, as_, dtc)
        if math.isfinite(yaw):
            self._yaw_hold = math.remainder(yaw, 2.0 * math.pi)
        elif math.isfinite(yaw_rate):
            self._yaw_hold = math.remainder(self._yaw_hold + yaw_rate * dtc, 2.0 * math.pi)
        k = 4.0 * self._T_max
        R_d, T_c = desired_attitude_px4((thr[0] * k, thr[1] * k, thr[2] * k), self._yaw_hold)
        return tuple(so3.rot_to_quat(R_d)), min(max(T_c / k, 0.0), 1.0)

    def _manual_position_cycle(self, nav: NavState, st, sticks, landed: bool) -> None:
        """Altitude / Position from the sticks (PX4 ``FlightTaskManualAltitude`` /
        ``FlightTaskManualAcceleration``, :class:`mock_fcu.manual_input.ManualTrajectory`)
        through the same takeoff handling and ``PositionControl`` as OFFBOARD position."""
        P = self.params
        yaw = so3.rot_to_euler(st.R)[2]
        pc = self._pxm
        if self.takeoff_state < TKO_RAMPUP:
            self._man_traj.xy.reset()  # on the ground: no horizontal stick integration
        tilt = max(self._tilt_lim, math.radians(1.0))
        p_sp, v_sp, a_sp, yaw_sp, yawspeed = self._man_traj.update(
            sticks, nav == NavState.POSCTL, st.p, st.v, pc.vel_sp[:2], yaw, self.dt_control, P, tilt,
            max(-float(st.p[2]), 0.0))  # the distance sensor: ground at z = 0
        self._man_sp = (p_sp, v_sp, a_sp, yaw_sp, yawspeed)
        self._in_descend = self.land.descent_commanded(v_sp[2])
        if math.isfinite(yaw_sp):
            self._yaw_hold = yaw_sp
        q = so3.rot_to_quat(st.R)
        q_d, thrust = self._trajectory_cycle(st, pc, p_sp, v_sp, a_sp, yaw_sp if math.isfinite(yaw_sp) else math.nan,
                                             yawspeed if not math.isfinite(yaw_sp) else math.nan)
        if not math.isfinite(yaw_sp):
            self._yaw_hold = yaw  # rotating by stick: the setpoint's yaw is the vehicle's
        self._q_sp = q_d
        self._rate_sp = self._attitude(q, q_d, yawspeed)
        self._thrust_sp = thrust
        self._torque_direct = None

    def _manual_attitude_cycle(self, nav: NavState, st, sticks, landed: bool) -> None:
        """Manual / Stabilized (``generate_attitude_setpoint``, ``throttle_curve``) and Acro
        (``MulticopterRateControl``: rates from the sticks, thrust ``(throttle + 1) / 2``)."""
        P = self.params
        dtc = self.dt_control
        self._torque_direct = None
        if nav == NavState.ACRO:
            self._rate_sp = mi.acro_rates(sticks, P)
            self._thrust_sp = min(max(0.5 * (sticks.throttle + 1.0), 0.0), 1.0)
            return
        # _manual_throttle_minimum: 0 while landed, else MPC_MANTHR_MIN, slewed at 5 %/s
        target = 0.0 if landed else float(P["MPC_MANTHR_MIN"])
        self._man_thr_min += min(max(target - self._man_thr_min, -0.05 * dtc), 0.05 * dtc)
        q = so3.rot_to_quat(st.R)
        yaw = so3.rot_to_euler(st.R)[2]
        if sticks.throttle < -0.9:
            self._man_yaw.yaw_sp = math.nan  # arming gesture: no yaw accumulated on the ground
        yawspeed, yaw_sp = self._man_yaw.update(mi.expo(mi.deadzone(sticks.yaw, float(P["MAN_DEADZONE"])), 0.6),
                                                yaw, dtc, P)
        q_d, _ = mi.stabilized_attitude(sticks, yaw, yaw_sp, P, self._man_filt, dtc)
        self._q_sp = q_d
        self._rate_sp = self._attitude(q, q_d, yawspeed)
        self._thrust_sp = mi.throttle_curve(sticks.throttle, P, self._man_thr_min)

    def _attitude(self, q, q_d, yawspeed=math.nan):
        P = self.params
        gains = (float(P["MC_ROLL_P"]), float(P["MC_PITCH_P"]), float(P["MC_YAW_P"]))
        rmax = (math.radians(float(P["MC_ROLLRATE_MAX"])), math.radians(float(P["MC_PITCHRATE_MAX"])),
                math.radians(float(P["MC_YAWRATE_MAX"])))
        return px4_attitude_control(q, q_d, yawspeed, gains, float(P["MC_YAW_WEIGHT"]), rmax)

    def _auto_cycle(self, nav: NavState, st, landed: bool, maybe: bool, ground_contact: bool = False) -> None:
        """Hold / Land / Takeoff / Position / Altitude / Descend / Stabilized / Manual / Acro.

        On the ground the position controller does what PX4's ``MulticopterPositionControl``
        does: landed or maybe-landed, idle (zero thrust, references reset); with ground
        contact after a flight ("flying_but_ground_contact"), no corrections: the setpoint
        becomes an acceleration of 100 m/s^2 down with none horizontally, i.e. level at the
        current yaw and the minimum thrust ``MPC_THR_MIN``, integrators reset. That low,
        level thrust is what lets the land detector reach maybe-landed and landed even when
        the vehicle touched down off its land setpoint or still yawing. The flight task keeps
        commanding the descent meanwhile (the land detector's ``in_descend``).
        """
        self._torque_direct = None
        q = so3.rot_to_quat(st.R)
        dtc = self.dt_control
        if nav in (NavState.MANUAL, NavState.STAB, NavState.ACRO):
            # no manual control input (the commander leaves these modes, which cannot run
            # without one): sticks at rest, throttle down
            self._thrust_sp = 0.0
            if nav == NavState.ACRO:
                self._rate_sp = (0.0, 0.0, 0.0)
            else:
                self._q_sp = tuple(so3.rot_to_quat(so3.rot_z(self._yaw_hold)))
                self._rate_sp = self._attitude(q, self._q_sp)
            return
        ref = self._ref
        want_takeoff = nav == NavState.AUTO_TAKEOFF and self._takeoff_climb
        on_ground = landed or maybe or ground_contact or self.mr.landed
        if nav == NavState.AUTO_LOITER and on_ground:
            # FlightTaskAuto: _want_takeoff = unsmoothed climb > 0.3 m/s; a DO_REPOSITION above an
            # armed vehicle on the ground lifts it off (Loiter::reposition needs only armed)
            dz = float(st.p[2]) - ref.target[2]
            want_takeoff = dz > 0.0 and min(ref.v_up, max_speed_from_distance(ref.jerk, ref.a_up, dz, 0.0)) > 0.3
        self._pos_idle = bool((landed or maybe) and not want_takeoff)
        if self._pos_idle:
            # PX4 idles on the ground (and sets zero thrust when maybe_landed)
            ref.reset(st.p)
            self.pos_ctl.reset()
            self._rate_sp, self._thrust_sp = (0.0, 0.0, 0.0), 0.0
            self._q_sp = tuple(q)
            self._heading_at(so3.rot_to_euler(st.R)[2])
            return
        if want_takeoff and landed and self.takeoff_state < TKO_READY:
            # PX4 TakeoffHandling spools the motors up for COM_SPOOLUP_TIME; meanwhile the flight
            # task is re-activated every cycle (FlightModeManager, FlightTaskAuto::reActivate:
            # at the vehicle, 0.7 m/s down) and the thrust is idle
            ref.reactivate(st.p)
            self.pos_ctl.reset()
            self._rate_sp, self._thrust_sp = (0.0, 0.0, 0.0), 0.0
            self._q_sp = tuple(q)
            return
        if want_takeoff and nav == NavState.AUTO_LOITER and on_ground:
            # lifting off toward a reposition: the trajectory does not dig into the ground
            # (Takeoff forces its vertical trajectory to the vehicle below MPC_LAND_ALT1 itself)
            ref.not_below(float(st.p[2]))
        landing = nav in (NavState.AUTO_LAND, NavState.DESCEND)
        if nav == NavState.AUTO_RTL:
            landing = self._rtl_cycle(st)
        if landing:
            ref.descend = self._land_speed(st.p[2])
            ref.target[2] = ref.p[2]
        else:
            ref.descend = math.nan
        ref.takeoff = nav == NavState.AUTO_TAKEOFF
        if ground_contact and not want_takeoff:
            # PX4 flying_but_ground_contact: level at the current yaw, MPC_THR_MIN, no integrators;
            # the vertical reference stays at the vehicle (PX4's Land flies z by velocity only)
            ref.force_z(float(st.p[2]))
            self._in_descend = self.land.descent_commanded(ref.v[2])
            self.pos_ctl.reset()
            yaw = math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))
            self._q_sp = (math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw))
            self._rate_sp = self._attitude(q, self._q_sp)
            self._thrust_sp = float(self.params["MPC_THR_MIN"])
            return
        ref.update(dtc, st.p, self.home[2] - float(st.p[2]))
        self._in_descend = self.land.descent_commanded(ref.v[2])
        p_d, v_d, a_d = list(ref.p), list(ref.v), list(ref.acc)
        if nav in (NavState.ALTCTL, NavState.DESCEND):
            # no horizontal position control: level, horizontal force only from the z loop
            p_d[0], p_d[1] = float(st.p[0]), float(st.p[1])
            v_d[0], v_d[1] = float(st.v[0]), float(st.v[1])
            a_d[0] = a_d[1] = 0.0
        f = self.pos_ctl.update(st.p, st.v, p_d, v_d, a_d, dtc)
        yawspeed = math.nan
        if nav in _AUTO_TASK_MODES:
            self._auto_heading(st, dtc)
            yawspeed = self._yawspeed_ff
        R_d, T_c = desired_attitude_px4(f, self._yaw_hold)
        self._q_sp = tuple(so3.rot_to_quat(R_d))
        self._rate_sp = self._attitude(q, self._q_sp, yawspeed)
        self._thrust_sp = T_c / (4.0 * self._T_max)

    def _heading_at(self, yaw: float) -> None:
        """The heading setpoint at the vehicle's (on the ground: PX4's setpoint follows it)."""
        self._heading.reset(yaw, 0.0)
        self._yaw_sp = self._yaw_hold = yaw

    def _auto_heading(self, st, dtc: float) -> None:
        """The automatic modes' heading setpoint (FlightTaskAuto, main 02e73e3b): the triplet's
        yaw if it has one, else ``_set_heading_from_mode`` by ``MPC_YAW_MODE`` (0 and 4 toward the
        triplet's position, 1 toward home, 2 away from home, only while it is farther than the
        acceptance radius ``NAV_ACC_RAD``, else the last one; 3 along the trajectory's velocity,
        ``_generateHeadingAlongTraj``; 5 the last one), then ``_smoothYaw``
        (``HeadingSmoothing`` at ``MPC_YAWRAUTO_MAX`` / ``MPC_YAWRAUTO_ACC``) into the attitude
        setpoint's yaw and yaw-rate feed-forward. (Mode 4 does not wait for the alignment.)"""
        yaw_sp = self._triplet_yaw
        if not math.isfinite(yaw_sp):
            mode = self._yaw_mode
            x, y = float(st.p[0]), float(st.p[1])
            ref = self._ref
            tx, ty = ref.target[0], ref.target[1]
            vx = vy = 0.0
            if mode in (0, 4):
                vx, vy = tx - x, ty - y
            elif mode in (1, 2):
                s = 1.0 if mode == 1 else -1.0
                vx, vy = s * (self.home[0] - x), s * (self.home[1] - y)
            if mode in (0, 1, 2, 4):
                if math.hypot(vx, vy) > ref.ps.target_acceptance_radius:
                    self._yaw_sp = math.atan2(vy, vx)
            elif mode == 3:
                if math.hypot(ref.v[0], ref.v[1]) > 0.1 and math.hypot(tx - x, ty - y) > 2.0:
                    self._yaw_sp = math.atan2(ref.v[1], ref.v[0])
            yaw_sp = self._yaw_sp
        else:
            self._yaw_sp = yaw_sp
        hs = self._heading
        # (settled within 1e-4 rad at rest: no update, the per-cycle cost of a steady heading)
        if not (math.isfinite(yaw_sp) and abs(math.remainder(yaw_sp - hs.heading, 2.0 * math.pi)) < 1e-4
                and abs(hs.rate) < 1e-4):
            if not math.isfinite(yaw_sp):  # (a hostile triplet yaw: hold the heading)
                yaw_sp = hs.heading
            hs.update(yaw_sp, dtc)
        self._yaw_hold, self._yawspeed_ff = hs.heading, hs.rate

    def position_target(self):
        """What PX4 publishes as ``vehicle_local_position_setpoint`` (POSITION_TARGET_LOCAL_NED):
        ``(p, v, a, yaw, yawspeed)`` NED (m, m/s, m/s^2, rad, rad/s; NaN = not set), or None
        when no position controller runs (manual modes, OFFBOARD rates / attitude).

        OFFBOARD position / velocity / acceleration: ``PositionControl::getLocalPositionSetpoint``
        (the position given, the velocity after the position loop and its limits, the
        acceleration after the velocity loop). The automatic modes: the reference the
        controller follows. Disarmed or idle on the ground: PX4's "not taken off" setpoint,
        no position and velocity, an acceleration of 100 m/s^2 down (seen on PX4 SITL:
        type_mask 63, afz 100).
        """
        nav = self.commander.nav_state
        yaw = self._yaw_hold
        if nav == NavState.OFFBOARD:
            if self._ob_kind not in ("position", "velocity", "acceleration") or self._ob_pos is None:
                return None
            pc = self._pxc
            p = self._ob_pos[0] or (math.nan, math.nan, math.nan)
            return tuple(p), tuple(pc.vel_sp), tuple(pc.acc_sp), yaw, 0.0
        if nav not in _POSITION_MODES:
            return None
        if not self.commander.armed or self._pos_idle:
            nan3 = (math.nan, math.nan, math.nan)
            return nan3, nan3, (0.0, 0.0, 100.0), yaw, 0.0
        ref = self._ref
        return tuple(ref.p), tuple(ref.v), tuple(ref.acc), yaw, 0.0

    # ------------------------------------------------------------------ physics step
    def step(self) -> None:
        """One physics step: (control cycle every ``control_div``), rate PID, allocation, plant."""
        if self._k % self.control_div == 0:
            self._control_cycle()
        kern = self._kern
        if kern is None or kern.px4_steps(self, 1) < 0:
            self._physics_step()

    def _physics_step(self) -> None:
        """The physics step after the control cycle: rate PID, yaw filter, allocation, plant.

        The reference of the compiled ``offboard.native._physics.px4_steps``, which does the
        same arithmetic in the same order (``tests/test_native_physics.py``: equal).
        """
        self._k += 1
        self.steps += 1
        if self._motors_off:
            self._T_cmd = _ZERO4
            self.mr.step_rotors(0.0, 0.0, 0.0, 0.0)
            return
        tau = self._torque_direct
        rate = self.rate
        if tau is None:
            sp = self._rate_sp
            w = self._rates()
            r0, r1, r2 = float(sp[0]), float(sp[1]), float(sp[2])
            if not (math.isfinite(r0) and math.isfinite(r1) and math.isfinite(r2)):
                # MulticopterRateControl: a NaN axis of the rate setpoint is the measured rate
                self.nonfinite_guards += 1
                r0, r1, r2 = (r if math.isfinite(r) else w[i] for i, r in enumerate((r0, r1, r2)))
            tau = rate.pid.update_floats(r0, r1, r2, w[0], w[1], w[2],
                                         rate._sat_pos, rate._sat_neg, self._landed_any)
            # MulticopterRateControl.cpp: torque_setpoint(2) = _output_lpf_yaw.update(...),
            # after the PID, before the allocation
            tau = (tau[0], tau[1], rate.filter_yaw(tau[2]))
        t0, t1, t2, thr = float(tau[0]), float(tau[1]), float(tau[2]), float(self._thrust_sp)
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2) and math.isfinite(thr)):
            # PX4 (MulticopterRateControl, actuator_controls): a non-finite output is 0; the
            # vehicle (physics) never gets a NaN
            self.nonfinite_guards += 1
            t0, t1, t2, thr = (x if math.isfinite(x) else 0.0 for x in (t0, t1, t2, thr))
            tau = (t0, t1, t2)
        T, _, tau_real = self._alloc.allocate_normalized_floats(thr, t0, t1, t2)
        if rate.pid.anti_windup == "px4":
            pos, neg = saturation_flags(tau, tau_real)
            rate.set_saturation(pos, neg)
        self._T_cmd = T
        self.mr.step_rotors(T[0], T[1], T[2], T[3])

    def step_many(self, n: int) -> int:
        """Up to ``n`` physics steps in one call (for stretches without telemetry).

        Stops early after a step that changed the navigation state or queued a STATUSTEXT,
        so that the caller can react at the same step as with :meth:`step`. Returns the
        number of steps done (at least 1 when ``n >= 1``).
        """
        cmd = self.commander
        nav = cmd.nav_state
        kern = self._kern
        if kern is None or cmd.has_statustexts:
            step = self.step
            for i in range(n):
                step()
                if cmd.nav_state is not nav or cmd.has_statustexts:
                    return i + 1
            return n
        # compiled: the physics steps between two control cycles in one call (only a control
        # cycle changes the navigation state or queues a STATUSTEXT)
        done = 0
        div = self.control_div
        while done < n:
            if self._k % div == 0:
                self._control_cycle()
                if cmd.nav_state is not nav or cmd.has_statustexts:
                    if kern.px4_steps(self, 1) < 0:
                        self._physics_step()
                    return done + 1
            r = kern.px4_steps(self, n - done)
            if r < 0:
                self._physics_step()
                r = 1
            done += r
        return done

    def run(self, t_end: float) -> None:
        """Step until the simulation time reaches ``t_end`` (s)."""
        n = int(round((t_end - self.t) / self.dt))
        for _ in range(max(n, 0)):
            self.step()

    # ------------------------------------------------------------------ outputs
    def landed_state(self) -> int:
        """MAV_LANDED_STATE as PX4's EXTENDED_SYS_STATE stream derives it."""
        if self.land.landed:
            return LANDED_ON_GROUND
        nav = self.commander.nav_state
        if nav == NavState.AUTO_TAKEOFF:
            return LANDED_TAKEOFF
        if nav in (NavState.AUTO_LAND, NavState.DESCEND) or (nav == NavState.AUTO_RTL and self._rtl_phase == RTL_LAND):
            return LANDED_LANDING
        return LANDED_IN_AIR

    def snapshot(self) -> Snapshot:
        """Telemetry at the current instant (measurement noise when ``SIM_NOISE`` = 1)."""
        t_m, q, w_m, p_m, v_m, acc = self.mr.measurement_floats()
        T = tuple(self._T_cmd)
        inv = 1.0 / self._T_max
        rs = self._rate_sp
        cmd = self.commander
        return Snapshot(
            self.t, q, w_m, p_m, v_m, acc, T, (T[0] * inv, T[1] * inv, T[2] * inv, T[3] * inv),
            float(self._thrust_sp), (float(rs[0]), float(rs[1]), float(rs[2])), tuple(self._q_sp),
            cmd.armed, cmd.nav_state, self.landed_state(), self.mr.wind_floats)
