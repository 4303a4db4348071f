"""Manual input as PX4 turns it into setpoints: sticks -> attitude / rates / trajectory.

Pure (no MAVLink, no sockets, no clock: every call takes the time or the step in seconds).
Ported from PX4 main 02e73e3b (``src/``):

* :func:`sticks_from_manual_control`: ``MavlinkReceiver::handle_message_manual_control``
  (``modules/mavlink/mavlink_receiver.cpp``): pitch ``x / 1000``, roll ``y / 1000``, yaw
  ``r / 1000`` (each taken only in -1000..1000), throttle ``z / 500 - 1`` (taken only in
  0..1000, so QGroundControl's 0..1000 throttle becomes PX4's -1..1); a field out of its
  range is left 0, as PX4's zero-initialised ``manual_control_setpoint``.
* :func:`sticks_from_rc_channels`: ``RCUpdate`` (``modules/rc_update/rc_update.cpp``) for an
  ``RC_CHANNELS_OVERRIDE``: ``RCn_MIN/TRIM/MAX/REV`` piecewise-linear calibration, the
  ``RC_MAP_*`` functions, valid only with ``RC_CHAN_CNT > 0`` and a mapped stick and at least
  4 channels; a channel at 65535 (and channels 9-18 at 0) is "ignored".
* :class:`ManualControlSelector`: ``modules/manual_control/ManualControlSelector.cpp``
  (``COM_RC_IN_MODE``, the timeout ``COM_RC_LOSS_T``).
* :class:`StickYaw`: ``lib/stick_yaw/StickYaw.cpp`` (``MPC_MAN_Y_MAX``, ``MPC_MAN_Y_TAU``,
  yaw lock), without the unaided-heading correction (the mock's yaw estimate is true).
* :func:`stabilized_attitude`: ``MulticopterAttitudeControl::generate_attitude_setpoint`` and
  ``throttle_curve`` (``modules/mc_att_control/mc_att_control_main.cpp``: ``MPC_MAN_TILT_MAX``,
  ``MPC_THR_CURVE``, ``MPC_THR_HOVER``, ``MPC_MANTHR_MIN``, ``MPC_THR_MAX``); Manual and
  Stabilized fly it on a multicopter.
* :func:`acro_rates`: ``MulticopterRateControl::Run`` in Acro (``MC_ACRO_{R,P,Y}_MAX``,
  ``MC_ACRO_EXPO``, ``MC_ACRO_EXPO_Y``, ``MC_ACRO_SUPEXPO``, ``MC_ACRO_SUPEXPOY``).
* :class:`StickAccelerationXY`: ``modules/flight_mode_manager/tasks/Utility/StickAccelerationXY.cpp``
  (Position mode with ``MPC_POS_MODE`` 4, PX4's default: ``MPC_VEL_MANUAL``, ``MPC_ACC_HOR``,
  ``MPC_JERK_MAX``, drag and brake boost, position lock).
* :class:`ManualAltitudeZ`: ``FlightTaskManualAltitude::_scaleSticks`` / ``_updateAltitudeLock``
  (``MPC_Z_VEL_MAX_UP/DN``, ``MPC_HOLD_MAX_Z``) with ``FlightTaskManualAltitudeSmoothVel``'s
  vertical smoothing reduced to a jerk- (``MPC_JERK_MAX``) and acceleration-
  (``MPC_ACC_UP_MAX`` / ``MPC_ACC_DOWN_MAX``) limited velocity (PX4's ``VelocitySmoothing``
  is time-optimal; the limits are the same).
* :class:`ManualTrajectory`: ``FlightTaskManualAltitude`` (Altitude: horizontal from the
  sticks as a tilt, ``StickTiltXY``) and ``FlightTaskManualAcceleration`` (Position).

Sticks are PX4's ``manual_control_setpoint``: roll, pitch, yaw, throttle in -1..1 (throttle
-1 down, 0 centre). Units SI: rad, rad/s, m, m/s, m/s^2, NED world, FRD body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

__all__ = [
    "G",
    "Sticks",
    "SOURCE_RC",
    "SOURCE_MAVLINK_0",
    "sticks_from_manual_control",
    "sticks_from_rc_channels",
    "rc_channel_count",
    "rc_calibrated",
    "ManualControlSelector",
    "expo",
    "superexpo",
    "deadzone",
    "StickYaw",
    "stabilized_attitude",
    "throttle_curve",
    "acro_rates",
    "StickAccelerationXY",
    "ManualAltitudeZ",
    "ManualTrajectory",
]

G = 9.80665  # CONSTANTS_ONE_G, m/s^2
_FLT_EPSILON = 1.1920929e-07

#: manual_control_setpoint.data_source values (msg/ManualControlSetpoint.msg)
SOURCE_RC, SOURCE_MAVLINK_0 = 1, 2


@dataclass(frozen=True)
class Sticks:
    """PX4 ``manual_control_setpoint``: each in -1..1; ``t`` the sample time, s."""

    roll: float
    pitch: float
    yaw: float
    throttle: float
    t: float
    source: int = SOURCE_MAVLINK_0


def _in(v, lo: int, hi: int) -> bool:
    try:
        return lo <= int(v) <= hi
    except (TypeError, ValueError, OverflowError):
        return False


def sticks_from_manual_control(x, y, z, r, t: float) -> Sticks:
    """MANUAL_CONTROL -> sticks, as ``handle_message_manual_control`` (a field out of range: 0)."""
    pitch = int(x) / 1000.0 if _in(x, -1000, 1000) else 0.0
    roll = int(y) / 1000.0 if _in(y, -1000, 1000) else 0.0
    throttle = int(z) / 500.0 - 1.0 if _in(z, 0, 1000) else 0.0
    yaw = int(r) / 1000.0 if _in(r, -1000, 1000) else 0.0
    return Sticks(roll, pitch, yaw, throttle, float(t), SOURCE_MAVLINK_0)


def rc_channel_count(values: Sequence[int]) -> int:
    """``channel_count`` of an RC_CHANNELS_OVERRIDE (``handle_message_rc_channels_override``):
    the last channel not ignored (65535 ignored; channels 9-18 also at 0)."""
    for i in range(len(values) - 1, -1, -1):
        v = int(values[i])
        if v == 0xFFFF or (i > 7 and v == 0):
            continue
        return i + 1
    return 0


def rc_calibrated(params: Mapping[str, float]) -> bool:
    """``RCUpdate::_rc_calibrated``: ``RC_CHAN_CNT > 0`` and a stick function mapped."""
    return int(params["RC_CHAN_CNT"]) > 0 and any(
        int(params[f"RC_MAP_{f}"]) > 0 for f in ("THROTTLE", "ROLL", "PITCH", "YAW"))


def _interp3(v: float, xs: tuple[float, float, float], ys: tuple[float, float, float]) -> float:
    """``math::interpolateNXY`` with 3 points (constant outside)."""
    if v <= xs[0]:
        return ys[0]
    if v >= xs[2]:
        return ys[2]
    i = 0 if v < xs[1] else 1
    den = xs[i + 1] - xs[i]
    if den == 0.0:
        return ys[i + 1]
    return ys[i] + (v - xs[i]) * (ys[i + 1] - ys[i]) / den


def sticks_from_rc_channels(values: Sequence[int], params: Mapping[str, float], t: float) -> Sticks | None:
    """RC_CHANNELS_OVERRIDE channel values (PWM us) -> sticks, or None when PX4 publishes no
    valid manual control from them (fewer than 4 channels, RC not calibrated)."""
    vals = [0 if int(v) == 0xFFFF or (i > 7 and int(v) == 0) else int(v) for i, v in enumerate(values)]
    n = min(rc_channel_count(values), 18)
    if n < 4 or not rc_calibrated(params):
        return None

    def channel(func: str) -> float:
        ch = int(params[f"RC_MAP_{func}"]) - 1
        if ch < 0 or ch >= n:
            return 0.0
        k = ch + 1
        lo, trim, hi = (float(params[f"RC{k}_MIN"]), float(params[f"RC{k}_TRIM"]), float(params[f"RC{k}_MAX"]))
        rev = float(params[f"RC{k}_REV"]) < 0.0
        if func == "THROTTLE" and ((not rev and trim == lo) or (rev and trim == hi)):
            trim = (lo + hi) // 2  # "Center throttle trim when it's set to the minimum" (uint16)
        c = _interp3(float(vals[ch]), (lo, trim, hi), (-1.0, 0.0, 1.0))
        c = -c if rev else c
        return min(max(c if math.isfinite(c) else 0.0, -1.0), 1.0)

    return Sticks(channel("ROLL"), channel("PITCH"), channel("YAW"), channel("THROTTLE"), float(t), SOURCE_RC)


class ManualControlSelector:
    """PX4 ``ManualControlSelector``: which input is the manual control, and its timeout.

    Parameters
    ----------
    params : mapping
        ``COM_RC_IN_MODE`` (0 RC only, 1 MAVLink only, 2 either with fallback, 3 keep the
        first, 4 disabled; 5-8 priorities: treated as 2) and ``COM_RC_LOSS_T`` (s), read at
        every call.
    """

    def __init__(self, params: Mapping[str, float]):
        self.params = params
        self.setpoint: Sticks | None = None
        self._first_source = 0

    def _timeout(self) -> float:
        v = float(self.params["COM_RC_LOSS_T"])
        return v if math.isfinite(v) else 0.5

    def _valid(self, s: Sticks, t: float) -> bool:
        mode = int(self.params["COM_RC_IN_MODE"])
        cur = self.setpoint
        if mode == 0:
            match = s.source == SOURCE_RC
        elif mode == 1:
            match = s.source >= SOURCE_MAVLINK_0 and (cur is None or s.source == cur.source)
        elif mode == 3:
            match = self._first_source in (0, s.source)
        elif mode == 4:
            match = False
        else:
            match = cur is None or s.source == cur.source
        return match and t < s.t + self._timeout()

    def update(self, t: float, sample: Sticks | None = None) -> Sticks | None:
        """Drop the chosen input if timed out, take ``sample`` if it qualifies; the valid
        setpoint (None: manual control lost)."""
        if self.setpoint is not None and not self._valid(self.setpoint, t):
            self.setpoint = None
        if sample is not None and self._valid(sample, t):
            self.setpoint = sample
            if self._first_source == 0:
                self._first_source = sample.source
        return self.setpoint

    def valid(self, t: float) -> bool:
        return self.update(t) is not None


# ------------------------------------------------------------------ curves (mathlib Functions.hpp)
def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


def expo(v: float, e: float) -> float:
    """``math::expo``: ``(1 - e) x + e x^3``."""
    x, ec = _clamp(v, -1.0, 1.0), _clamp(e, 0.0, 1.0)
    return (1.0 - ec) * x + ec * x * x * x


def superexpo(v: float, e: float, g: float) -> float:
    """``math::superexpo``: ``expo(x, e) (1 - g) / (1 - |x| g)``."""
    x, gc = _clamp(v, -1.0, 1.0), _clamp(g, 0.0, 0.99)
    return expo(x, e) * (1.0 - gc) / (1.0 - abs(x) * gc)


def deadzone(v: float, dz: float) -> float:
    """``math::deadzone``: 0 within ``+-dz``, linear and continuous outside."""
    x, d = _clamp(v, -1.0, 1.0), _clamp(dz, 0.0, 0.99)
    if abs(x) <= d:
        return 0.0
    return (x - math.copysign(d, x)) / (1.0 - d)


def _expo_dz(v: float, dz: float, e: float = 0.6) -> float:
    """``Sticks::get*Expo``: ``expo(deadzone(v, MAN_DEADZONE), 0.6)``."""
    return expo(deadzone(v, dz), e)


def _alpha(dt: float, tau: float) -> float:
    """``AlphaFilter::setParameters(dt, tau)`` weight of the new sample."""
    den = tau + dt
    return dt / den if den > _FLT_EPSILON else 1.0


class StickYaw:
    """``StickYaw::generateYawSetpoint``: yaw-rate from the stick through a first-order filter
    (``MPC_MAN_Y_TAU``), scaled by ``MPC_MAN_Y_MAX`` (deg/s); yaw locked when no yaw rate is
    commanded (NaN yaw setpoint while rotating)."""

    def __init__(self):
        self.yawspeed = 0.0
        self.yaw_sp = math.nan

    def reset(self) -> None:
        self.yawspeed = 0.0
        self.yaw_sp = math.nan

    def update(self, stick_yaw: float, yaw: float, dt: float, params: Mapping[str, float]) -> tuple[float, float]:
        """Returns ``(yawspeed_sp rad/s, yaw_sp rad or NaN)``."""
        a = _alpha(dt, float(params["MPC_MAN_Y_TAU"]))
        self.yawspeed += a * (stick_yaw * math.radians(float(params["MPC_MAN_Y_MAX"])) - self.yawspeed)
        if abs(self.yawspeed) > _FLT_EPSILON:
            self.yaw_sp = math.nan
        elif not math.isfinite(self.yaw_sp):
            self.yaw_sp = yaw
        return self.yawspeed, self.yaw_sp


def throttle_curve(throttle: float, params: Mapping[str, float], thr_min: float | None = None) -> float:
    """``MulticopterAttitudeControl::throttle_curve``: stick -1..1 -> collective thrust 0..1.

    ``MPC_THR_CURVE`` 1: linear from the minimum to ``MPC_THR_MAX``; otherwise (0, 2)
    piecewise linear through ``MPC_THR_HOVER`` at the centre (0 uses the hover thrust
    estimate: the mock's is ``MPC_THR_HOVER``). ``thr_min`` is the slewed manual minimum
    (``MPC_MANTHR_MIN`` when None)."""
    lo = float(params["MPC_MANTHR_MIN"]) if thr_min is None else float(thr_min)
    hi = float(params["MPC_THR_MAX"])
    if int(params["MPC_THR_CURVE"]) == 1:
        return lo + (hi - lo) * (_clamp(throttle, -1.0, 1.0) + 1.0) / 2.0
    return _interp3(throttle, (-1.0, 0.0, 1.0), (lo, float(params["MPC_THR_HOVER"]), hi))


def stabilized_attitude(s: Sticks, yaw: float, yaw_sp: float, params: Mapping[str, float],
                        filt: list[float] | None = None, dt: float = 0.004):
    """Attitude setpoint of Manual / Stabilized (``generate_attitude_setpoint``).

    Parameters
    ----------
    s : Sticks
    yaw : float
        Current yaw, rad.
    yaw_sp : float
        The locked yaw (NaN: the current yaw), rad (from :class:`StickYaw`).
    params : mapping
    filt : list of 2 float, optional
        State of the roll / pitch input filters (``MC_MAN_TILT_TAU``), updated in place.
    dt : float
        Step, s.

    Returns
    -------
    (q_d, thrust) : quaternion (w, x, y, z) body -> NED and collective thrust 0..1.
        ``q_d = q_yaw * AxisAngle(roll tilt, -pitch tilt, 0)``, the tilt vector limited to
        ``MPC_MAN_TILT_MAX``.
    """
    tilt_max = math.radians(float(params["MPC_MAN_TILT_MAX"]))
    a = _alpha(dt, float(params["MC_MAN_TILT_TAU"]))
    if filt is None:
        filt = [0.0, 0.0]
    filt[0] += a * (s.roll * tilt_max - filt[0])
    filt[1] += a * (s.pitch * tilt_max - filt[1])
    vx, vy = filt[0], -filt[1]
    n = math.hypot(vx, vy)
    if n > tilt_max:
        vx, vy, n = vx * tilt_max / n, vy * tilt_max / n, tilt_max
    if n > 0.0:
        sh = math.sin(0.5 * n) / n
        q_rp = (math.cos(0.5 * n), vx * sh, vy * sh, 0.0)
    else:
        q_rp = (1.0, 0.0, 0.0, 0.0)
    ys = yaw_sp if math.isfinite(yaw_sp) else yaw
    cy, sy = math.cos(0.5 * ys), math.sin(0.5 * ys)
    w, x, y, z = q_rp
    q = (cy * w - sy * z, cy * x - sy * y, cy * y + sy * x, cy * z + sy * w)
    return q, throttle_curve(s.throttle, params)


def acro_rates(s: Sticks, params: Mapping[str, float]) -> tuple[float, float, float]:
    """Acro body-rate setpoint, rad/s (``MulticopterRateControl``: superexpo of roll, -pitch,
    yaw times ``MC_ACRO_*_MAX``)."""
    e, ge = float(params["MC_ACRO_EXPO"]), float(params["MC_ACRO_SUPEXPO"])
    ey, gy = float(params["MC_ACRO_EXPO_Y"]), float(params["MC_ACRO_SUPEXPOY"])
    return (superexpo(s.roll, e, ge) * math.radians(float(params["MC_ACRO_R_MAX"])),
            superexpo(-s.pitch, e, ge) * math.radians(float(params["MC_ACRO_P_MAX"])),
            superexpo(s.yaw, ey, gy) * math.radians(float(params["MC_ACRO_Y_MAX"])))


def _interp_lin(v: float, x0: float, x1: float, y0: float, y1: float) -> float:
    """``math::interpolate``: ``y0`` below ``x0``, ``y1`` above ``x1``, linear between."""
    if v <= x0:
        return y0
    if v >= x1 or x1 <= x0:
        return y1
    return y0 + (v - x0) * (y1 - y0) / (x1 - x0)


def _slew(value: float, target: float, rate: float, dt: float) -> float:
    """``SlewRate::update``: move toward ``target`` by at most ``rate dt``."""
    d = rate * dt
    return value + _clamp(target - value, -d, d)


def _sign(x: float) -> int:
    return (x > 0.0) - (x < 0.0)


class StickAccelerationXY:
    """Position mode's horizontal setpoints (PX4 ``StickAccelerationXY``, ``MPC_POS_MODE`` 4).

    The stick (pitch forward, roll right; unit length at most; expo 0.6 and
    ``MAN_DEADZONE``) commands an acceleration ``2 MPC_ACC_HOR`` per unit in the heading
    frame; a drag ``2 MPC_ACC_HOR / MPC_VEL_MANUAL v`` limits the speed to
    ``MPC_VEL_MANUAL`` and, the stick released, brakes with a boost (``max(2,
    sqrt(MPC_VEL_MANUAL))``, filter 0.8 s) and the square-root law below 1 m/s; the
    acceleration is jerk-limited (``MPC_JERK_MAX``) and tilt-limited (``tan(tilt) g``), the
    velocity integrated; stopped, the position is locked.
    """

    def __init__(self):
        self.pos = [math.nan, math.nan]
        self.vel = [0.0, 0.0]
        self.acc = [0.0, 0.0]
        self._acc_prev = [0.0, 0.0]
        self._boost = 1.0

    def reset(self, vel=(0.0, 0.0), acc=(0.0, 0.0)) -> None:
        self.pos = [math.nan, math.nan]
        self.vel = [float(vel[0]) if math.isfinite(vel[0]) else 0.0, float(vel[1]) if math.isfinite(vel[1]) else 0.0]
        self.acc = [float(acc[0]) if math.isfinite(acc[0]) else 0.0, float(acc[1]) if math.isfinite(acc[1]) else 0.0]
        self._acc_prev = list(self.acc)
        self._boost = 1.0

    def update(self, stick_fwd: float, stick_right: float, yaw: float, pos_xy, vel_sp_feedback,
               dt: float, params: Mapping[str, float], tilt_limit: float) -> None:
        vman = max(float(params["MPC_VEL_MANUAL"]), 0.01)
        acc_sc = 2.0 * float(params["MPC_ACC_HOR"])  # acceleration scale, "because of drag"
        sx, sy = stick_fwd, stick_right
        n = math.hypot(sx, sy)
        if n > 1.0:
            sx, sy = sx / n, sy / n
        side, back = float(params["MPC_VEL_MAN_SIDE"]), float(params["MPC_VEL_MAN_BACK"])
        if side >= 0.0:
            sy *= side / vman
        if back >= 0.0 and sx < 0.0:
            sx *= back / vman
        c, s = math.cos(yaw), math.sin(yaw)
        sx, sy = c * sx - s * sy, s * sx + c * sy
        ax, ay = sx * acc_sc, sy * acc_sc
        # calculateDrag
        a = _alpha(dt, 0.8)
        no_stick = sx * sx + sy * sy < _FLT_EPSILON
        self._boost += a * ((max(2.0, math.sqrt(vman)) if no_stick else 1.0) - self._boost)
        k = acc_sc / vman * self._boost
        vx, vy = self.vel
        vn = math.hypot(vx, vy)
        root = math.sqrt(vn) if vn < 1.0 else vn  # math::sqrt_linear
        ux, uy = (vx / vn, vy / vn) if vn > 1e-12 else (0.0, 0.0)
        bs = _clamp(self._boost - 1.0, 0.0, 1.0)  # interpolate(boost, 1, 2, 0, 1)
        mx, my = bs * ux * root + (1.0 - bs) * vx, bs * uy * root + (1.0 - bs) * vy
        dx, dy = k * mx, k * my
        if (ax * ax + ay * ay < _FLT_EPSILON or _sign(self._acc_prev[0]) != _sign(ax)
                or _sign(self._acc_prev[1]) != _sign(ay)) and vx * vx + vy * vy < (dx * dx + dy * dy) * dt * dt:
            dx = dy = 0.0
            self.vel = [0.0, 0.0]
        ax, ay = ax - dx, ay - dy
        # applyJerkLimit: per-axis slew of the acceleration along the increment's direction
        jx, jy = ax - self._acc_prev[0], ay - self._acc_prev[1]
        jn = math.hypot(jx, jy)
        jmax = float(params["MPC_JERK_MAX"])
        if jn > 0.0:
            ax = _slew(self._acc_prev[0], ax, abs(jx / jn) * jmax, dt)
            ay = _slew(self._acc_prev[1], ay, abs(jy / jn) * jmax, dt)
        else:
            ax, ay = self._acc_prev
        # applyTiltLimit
        am = math.hypot(ax, ay)
        amax = math.tan(tilt_limit) * G
        if am > amax:
            ax, ay = ax * amax / am, ay * amax / am
        self.vel = [self.vel[0] + ax * dt, self.vel[1] + ay * dt]
        self.acc = [ax, ay]
        # lockPosition
        moving = self.vel[0] ** 2 + self.vel[1] ** 2 > _FLT_EPSILON
        locked = math.isfinite(self.pos[0]) and math.isfinite(self.pos[1])
        if not moving and not locked:
            self.pos = [float(pos_xy[0]), float(pos_xy[1])]
        if moving and locked:
            self.pos = [math.nan, math.nan]
            if all(math.isfinite(float(v)) for v in vel_sp_feedback):
                self.vel = [float(vel_sp_feedback[0]), float(vel_sp_feedback[1])]
        self._acc_prev = [ax, ay]


class ManualAltitudeZ:
    """Vertical setpoints of Altitude and Position (``FlightTaskManualAltitude(SmoothVel)``).

    Stick: ``v_z = -expo(deadzone(throttle)) * (MPC_Z_VEL_MAX_UP if up else MPC_Z_VEL_MAX_DN)``;
    the velocity setpoint follows it at most at ``MPC_ACC_UP_MAX`` / ``MPC_ACC_DOWN_MAX``
    with the acceleration changing at most at ``MPC_JERK_MAX``; the altitude is locked (a
    position setpoint) once the stick is centred and ``|v_z| < MPC_HOLD_MAX_Z``, and the
    position reference integrates the velocity meanwhile (PX4's smoothing keeps a position).
    """

    def __init__(self):
        self.z = math.nan
        self.vz = 0.0
        self.az = 0.0
        self.target = 0.0

    def reset(self, z: float, vz: float = 0.0) -> None:
        self.z = float(z)
        self.vz = float(vz) if math.isfinite(vz) else 0.0
        self.az = 0.0
        self.target = 0.0

    def update(self, throttle: float, z: float, vz_meas: float, dt: float, params: Mapping[str, float],
               dist_to_ground: float = math.nan) -> None:
        """One step: ``throttle`` stick -1..1, vehicle ``z`` (m, NED) and ``vz_meas`` (m/s),
        ``dist_to_ground`` (m, NaN: unknown) for ``_respectGroundSlowdown``."""
        dz = float(params["MAN_DEADZONE"])
        u = _expo_dz(throttle, dz)
        up, dn = max(float(params["MPC_Z_VEL_MAX_UP"]), 0.0), max(float(params["MPC_Z_VEL_MAX_DN"]), 0.0)
        self.target = -u * (up if u > 0.0 else dn)
        if math.isfinite(dist_to_ground):
            # _respectGroundSlowdown: between MPC_LAND_ALT2 and MPC_LAND_ALT1 the limits go from
            # MPC_TKO_SPEED up / MPC_LAND_SPEED down to the full ones
            a1, a2 = float(params["MPC_LAND_ALT1"]), float(params["MPC_LAND_ALT2"])
            lim_dn = _interp_lin(dist_to_ground, a2, a1, float(params["MPC_LAND_SPEED"]), dn)
            lim_up = _interp_lin(dist_to_ground, a2, a1, float(params["MPC_TKO_SPEED"]), up)
            self.target = _clamp(self.target, -lim_up, lim_dn)
        a_up, a_dn = float(params["MPC_ACC_UP_MAX"]), float(params["MPC_ACC_DOWN_MAX"])
        jerk = max(float(params["MPC_JERK_MAX"]), 0.1)
        err = self.target - self.vz
        # acceleration wanted to reach the target without overshoot under the jerk limit
        a_des = math.copysign(min(math.sqrt(2.0 * jerk * abs(err)), a_dn if err > 0.0 else a_up), err)
        self.az = _slew(self.az, a_des, jerk, dt)
        self.az = _clamp(self.az, -a_up, a_dn)
        vz_new = self.vz + self.az * dt
        if (self.vz - self.target) * (vz_new - self.target) < 0.0:
            vz_new, self.az = self.target, 0.0
        self.vz = vz_new
        brake = u == 0.0
        stopped = float(params["MPC_HOLD_MAX_Z"]) < _FLT_EPSILON or abs(vz_meas) < float(params["MPC_HOLD_MAX_Z"])
        if not math.isfinite(self.z):
            self.z = float(z)
        self.z += self.vz * dt
        if brake and stopped and abs(self.vz) < 1e-3:
            self.vz, self.az = 0.0, 0.0
        elif not brake:
            # not locked: the reference stays at the vehicle (PX4: position setpoint NaN)
            self.z = float(z)

    @property
    def locked(self) -> bool:
        return self.vz == 0.0 and self.target == 0.0


class ManualTrajectory:
    """The trajectory setpoint of Altitude (``ALTCTL``) and Position (``POSCTL``) from the sticks.

    :meth:`update` returns ``(p, v, a, yaw, yawspeed)`` as PX4's ``trajectory_setpoint``
    (NaN: not set): Position, horizontal from :class:`StickAccelerationXY`; Altitude,
    horizontal only an acceleration ``stick * tan(MPC_MAN_TILT_MAX) g`` (``StickTiltXY``,
    at most 3 g) in the heading frame, no horizontal position or velocity; vertical from
    :class:`ManualAltitudeZ`; yaw from :class:`StickYaw`.
    """

    def __init__(self):
        self.xy = StickAccelerationXY()
        self.z = ManualAltitudeZ()
        self.yaw = StickYaw()
        self._tilt_filt = [0.0, 0.0]

    def reset(self, p, v, yaw: float) -> None:
        self.xy.reset((float(v[0]), float(v[1])))
        self.z.reset(float(p[2]), float(v[2]))
        self.yaw.reset()
        self._tilt_filt = [0.0, 0.0]

    def update(self, s: Sticks, position_mode: bool, p, v, vel_sp_feedback, yaw: float, dt: float,
               params: Mapping[str, float], tilt_limit: float, dist_to_ground: float = math.nan):
        dz = float(params["MAN_DEADZONE"])
        fwd, right = _expo_dz(s.pitch, dz), _expo_dz(s.roll, dz)
        yawspeed, yaw_sp = self.yaw.update(_expo_dz(s.yaw, dz), yaw, dt, params)
        nan = math.nan
        self.z.update(s.throttle, float(p[2]), float(v[2]), dt, params, dist_to_ground)
        zp = self.z.z if self.z.locked else nan
        if position_mode:
            self.xy.update(fwd, right, yaw_sp if math.isfinite(yaw_sp) else yaw, p, vel_sp_feedback,
                           dt, params, tilt_limit)
            pos = (self.xy.pos[0], self.xy.pos[1], zp)
            vel = (self.xy.vel[0], self.xy.vel[1], self.z.vz)
            acc = (self.xy.acc[0], self.xy.acc[1], self.z.az)
        else:
            # StickTiltXY::generateAccelerationSetpoints (getPitchRoll: no expo, no deadzone)
            sx, sy = s.pitch, s.roll
            n = math.hypot(sx, sy)
            if n > 1.0:
                sx, sy = sx / n, sy / n
            a = _alpha(dt, float(params["MC_MAN_TILT_TAU"]))
            self._tilt_filt[0] += a * (sx - self._tilt_filt[0])
            self._tilt_filt[1] += a * (sy - self._tilt_filt[1])
            sx, sy = self._tilt_filt
            ys = yaw_sp if math.isfinite(yaw_sp) else yaw
            c, sn = math.cos(ys), math.sin(ys)
            amax = _clamp(math.tan(math.radians(_clamp(float(params["MPC_MAN_TILT_MAX"]), 0.0, 89.0))),
                          0.02, 3.0) * G
            pos = (nan, nan, zp)
            vel = (nan, nan, self.z.vz)
            acc = ((c * sx - sn * sy) * amax, (sn * sx + c * sy) * amax, self.z.az)
        return pos, vel, acc, yaw_sp, yawspeed

    def want_takeoff(self) -> bool:
        """``FlightTask::_checkTakeoff``: an upward velocity setpoint below -0.3 m/s."""
        return self.z.vz < -0.3
