"""The mock FCU's parameters: PX4 names, PX4 types, PX4's MAVLink encoding.

PX4 keeps every parameter as a 32-bit float (``MAV_PARAM_TYPE_REAL32`` = 9) or a 32-bit
integer (``MAV_PARAM_TYPE_INT32`` = 6). Over MAVLink both travel in the float field
``param_value`` of ``PARAM_VALUE`` / ``PARAM_SET``; PX4 copies an integer's four bytes into
that field unchanged ("bytewise" encoding, ``MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE``),
and on ``PARAM_SET`` it copies the four bytes into the parameter when the client's
``param_type`` is the parameter's own; any other type is refused with PARAM_ERROR
(``TYPE_MISMATCH``, or ``TYPE_UNSUPPORTED`` for a type other than INT32 / REAL32) and
nothing is written (``src/modules/mavlink/mavlink_parameters.cpp``; the server checks the
type, this store reads the bytes by the parameter's type). Use :func:`encode_value` to send
integers.

Parameter list (sorted by name, as PX4's ``param_for_used_index`` walks them):

* rate controller (``src/modules/mc_rate_control``, Eq. (2.36)): ``MC_ROLLRATE_P/I/D/FF/K``,
  ``MC_PITCHRATE_*``, ``MC_YAWRATE_*``, ``MC_RR_INT_LIM``, ``MC_PR_INT_LIM``, ``MC_YR_INT_LIM``,
  ``IMU_DGYRO_CUTOFF`` (names of PX4 v1.14 and later), ``MC_YAW_TQ_CUTOFF`` (the yaw torque
  low-pass of ``MulticopterRateControl``, Hz, 0 = off). Defaults: the airframe file's
  ``[params]``, else PX4's defaults.
* attitude controller (``mc_att_control``): ``MC_ROLL_P``, ``MC_PITCH_P``, ``MC_YAW_P``,
  ``MC_YAW_WEIGHT``, ``MC_ROLLRATE_MAX``, ``MC_PITCHRATE_MAX``, ``MC_YAWRATE_MAX`` (deg/s).
* Hold / Land / Takeoff (``mc_pos_control``, navigator): ``MPC_XY_P``, ``MPC_Z_P``,
  ``MPC_XY_VEL_P_ACC``, ``MPC_XY_VEL_I_ACC``, ``MPC_Z_VEL_P_ACC``, ``MPC_Z_VEL_I_ACC``,
  ``MPC_TILTMAX_AIR`` (deg), ``MPC_THR_MIN``, ``MPC_THR_MAX``, ``MPC_THR_HOVER``,
  ``MPC_LAND_SPEED``, ``MPC_LAND_ALT1``, ``MPC_LAND_ALT2``, ``MPC_LAND_ALT3``,
  ``MPC_LAND_CRWL``, ``MPC_Z_V_AUTO_DN``,
  ``MPC_TKO_SPEED``, ``MPC_XY_CRUISE``, ``MPC_ACC_HOR``, ``MPC_ACC_UP_MAX``,
  ``MPC_ACC_DOWN_MAX``, ``MPC_JERK_AUTO``, ``MPC_XY_TRAJ_P``, ``MPC_XY_ERR_MAX``,
  ``MPC_Z_V_AUTO_UP``, ``MPC_TKO_RAMP_T`` (the jerk-limited trajectory of PX4's
  ``FlightTaskAuto``, ``mock_fcu.trajectory_smoothing``), ``MIS_TAKEOFF_ALT``;
  ``MPC_XY_VEL_MAX``, ``MPC_Z_VEL_MAX_UP``,
  ``MPC_Z_VEL_MAX_DN`` (PX4's velocity setpoint limits); OFFBOARD position / velocity /
  acceleration setpoints fly PX4's ``PositionControl`` itself with these and
  ``MPC_XY_VEL_D_ACC``, ``MPC_Z_VEL_D_ACC``, ``MPC_THR_XY_MARG``, ``MPC_VELD_LP``
  (``mock_fcu.px4_autopilot.PX4PositionControl``).
* commander: ``COM_OF_LOSS_T`` (s), ``COM_OBL_RC_ACT`` (0 Position, 1 Altitude,
  2 Stabilized, 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm, as PX4's
  ``offboard_loss_failsafe_mode``), ``COM_DISARM_LAND`` (s), ``COM_DISARM_PRFLT`` (s).
* land detector (``land_detector``): ``LNDMC_Z_VEL_MAX``, ``LNDMC_XY_VEL_MAX``,
  ``LNDMC_ROT_MAX`` (deg/s), ``LNDMC_LOW_T_THR``.
* system: ``MAV_SYS_ID``, ``MAV_COMP_ID``, ``MAV_TYPE``, ``SYS_FAILURE_EN`` (enables
  ``MAV_CMD_INJECT_FAILURE``, as PX4).
* Return (navigator): ``RTL_RETURN_ALT``, ``RTL_DESCEND_ALT``, ``RTL_LAND_DELAY``,
  ``RTL_MIN_DIST``, ``RTL_CONE_ANG``, ``RTL_TYPE`` (0 only), ``NAV_ACC_RAD``, ``NAV_MC_ALT_RAD``.
* what ground stations read on connect, with PX4 SITL SIH's values, reported and not acted
  on: ``SYS_AUTOSTART`` (10040), ``SYS_AUTOCONFIG``, ``SYS_HITL``, ``SYS_HAS_*``, ``BAT1_*``,
  ``BAT_*_THR``, ``COM_LOW_BAT_ACT``, ``CAL_{ACC,GYRO,MAG,BARO}0_ID``, ``RC_MAP_*``,
  ``COM_FLTMODE1..6``, ``COM_RC_IN_MODE``, ``COM_RC_LOSS_T``, ``COM_DL_LOSS_T``,
  ``NAV_DLL_ACT``, ``GF_ACTION``, ``GF_MAX_HOR_DIST``, ``GF_MAX_VER_DIST``. ``_HASH_CHECK``
  (not a parameter: the CRC of all values, sent first in a list, read-only).
* the mock's own ``SIM_*``: ``SIM_SAT`` (usable fraction of T_max, the thesis's 0.7 / 1.0),
  ``SIM_RATE_INT`` (rate-controller integrator: 0 = PX4 anti-windup, 1 = ANT-X clamp),
  ``SIM_NOISE`` (telemetry noise on/off), ``SIM_WIND_N/E/D`` (m/s), ``SIM_FORCE_N/E/D``
  (external force, N, world NED), ``SIM_FAIL_ARM`` (injected preflight failure:
  0 none, 1 gyro, 2 accelerometer, 3 magnetometer, 4 battery), ``SIM_GPS_FAIL`` (1: GPS lost,
  global position invalid; Hold and Return then cannot run).

Everything here is pure: no I/O, no MAVLink objects.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

from offboard.control.inner_loop import PX4_RATE_DEFAULTS

__all__ = [
    "MAV_PARAM_TYPE_REAL32",
    "MAV_PARAM_TYPE_INT32",
    "MAV_PARAM_TYPE_UINT32",
    "ParamDef",
    "ParamStore",
    "ParamError",
    "encode_value",
    "decode_value",
    "encode_bytes",
    "decode_bytes",
    "default_param_defs",
    "RATE_PARAM_NAMES",
    "PX4_YAW_TQ_CUTOFF",
    "OBL_ACTIONS",
    "FAIL_ARM_REASONS",
]

MAV_PARAM_TYPE_UINT32 = 5
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9

#: COM_OBL_RC_ACT values (PX4 ``Failsafe::offboard_loss_failsafe_mode``).
OBL_ACTIONS = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return", 4: "Land",
               5: "Hold", 6: "Terminate", 7: "Disarm"}

#: SIM_FAIL_ARM values -> (SYS_STATUS component that turns unhealthy, PX4-style message).
FAIL_ARM_REASONS = {
    1: ("gyro", "Preflight Fail: Gyro Sensor 0 missing"),
    2: ("accel", "Preflight Fail: Accel Sensor 0 missing"),
    3: ("mag", "Preflight Fail: Compass Sensor 0 missing"),
    4: ("battery", "Preflight Fail: Low battery"),
}

#: The PX4 rate-controller parameter names (those :meth:`RatePID.from_px4_params` reads).
RATE_PARAM_NAMES = tuple(PX4_RATE_DEFAULTS)

#: PX4's default ``MC_YAW_TQ_CUTOFF``, Hz (``src/modules/mc_rate_control/mc_rate_control_params.c``)
PX4_YAW_TQ_CUTOFF = 2.0


class ParamError(KeyError):
    """An unknown parameter name or a value that cannot be stored."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def _f32(x: float) -> float:
    """``x`` rounded to IEEE single precision, as PX4 stores a REAL32 parameter."""
    return struct.unpack("<f", struct.pack("<f", float(x)))[0]


def encode_value(value: float | int, mav_type: int) -> float:
    """The ``param_value`` float field PX4 sends for ``value`` of type ``mav_type``.

    REAL32: the value itself (single precision). INT32 / UINT32: the integer's four bytes
    reinterpreted as a float ("bytewise" encoding, PX4's ``PARAM_ENCODE_BYTEWISE``).
    """
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return _f32(value)
    fmt = "<i" if mav_type == MAV_PARAM_TYPE_INT32 else "<I"
    return struct.unpack("<f", struct.pack(fmt, int(value)))[0]


def decode_value(field: float, mav_type: int) -> float | int:
    """Inverse of :func:`encode_value`: the value a ``param_value`` field carries."""
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return _f32(field)
    fmt = "<i" if mav_type == MAV_PARAM_TYPE_INT32 else "<I"
    return struct.unpack(fmt, struct.pack("<f", float(field)))[0]


def encode_bytes(value: float | int, mav_type: int) -> bytes:
    """The four little-endian bytes PX4 puts in ``param_value`` for ``value`` of ``mav_type``.

    REAL32: the single-precision float; INT32 / UINT32: the integer itself. Unlike
    :func:`encode_value` this never goes through a Python float, so every int32 survives,
    also those whose bit pattern is a signalling NaN as a float (-8388607..-4194305 and
    2139095041..2143289343), which a float round trip quiets (sets bit 22).
    """
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return struct.pack("<f", float(value))
    return struct.pack("<i" if mav_type == MAV_PARAM_TYPE_INT32 else "<I", int(value))


def decode_bytes(raw: bytes, mav_type: int) -> float | int:
    """Inverse of :func:`encode_bytes`: the value the 4 bytes of ``param_value`` carry."""
    if len(raw) != 4:
        raise ValueError(f"param_value is 4 bytes, got {len(raw)}")
    if mav_type == MAV_PARAM_TYPE_REAL32:
        return struct.unpack("<f", raw)[0]
    return struct.unpack("<i" if mav_type == MAV_PARAM_TYPE_INT32 else "<I", raw)[0]


@dataclass(frozen=True)
class ParamDef:
    """One parameter: PX4 name (<= 16 characters), default, type and meaning.

    Attributes
    ----------
    name : str
    default : float or int
    mav_type : int
        ``MAV_PARAM_TYPE_REAL32`` or ``MAV_PARAM_TYPE_INT32``.
    description : str
        Meaning and unit.
    limit : float, optional
        Largest magnitude a PARAM_SET may give (None: any finite value, as PX4, which does
        not enforce its parameter ranges over MAVLink). Set for the mock's own ``SIM_*``
        environment parameters only: a wind or force of 3e38 would make the physics diverge.
    """

    name: str
    default: float | int
    mav_type: int
    description: str
    limit: float | None = None

    def __post_init__(self) -> None:
        if not (0 < len(self.name) <= 16):
            raise ValueError(f"PX4 parameter names are 1-16 characters: {self.name!r}")
        if self.mav_type not in (MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT32):
            raise ValueError(f"{self.name}: unsupported type {self.mav_type}")


def _F(name: str, default: float, description: str, limit: float | None = None) -> ParamDef:
    return ParamDef(name, _f32(default), MAV_PARAM_TYPE_REAL32, description, limit)


def _I(name: str, default: int, description: str) -> ParamDef:
    return ParamDef(name, int(default), MAV_PARAM_TYPE_INT32, description)


_RATE_DESCRIPTIONS = {
    "P": "proportional gain, normalized torque per rad/s",
    "I": "integral gain, normalized torque per rad",
    "D": "derivative gain (on the measured rate), normalized torque per rad/s^2",
    "FF": "feedforward gain, normalized torque per rad/s of setpoint",
    "K": "controller gain multiplying P, I and D",
}


def default_param_defs(airframe=None, *, saturation: float | None = None,
                       integrator: str | None = None, noise: bool = False,
                       sysid: int = 1) -> list[ParamDef]:
    """All parameters of the mock with their defaults.

    Parameters
    ----------
    airframe : offboard.vehicles.Airframe, optional
        Supplies the rate-controller gains and ``MC_YAW_TQ_CUTOFF`` (its ``params``, PX4
        names; PX4's defaults for those it leaves out), the saturation,
        the integrator mode and the hover thrust (``MPC_THR_HOVER``).
    saturation : float, optional
        ``SIM_SAT`` default (overrides the airframe's).
    integrator : {"px4", "antx"}, optional
        ``SIM_RATE_INT`` default (overrides the airframe's; the ANT-X airframe says "antx").
    noise : bool
        ``SIM_NOISE`` default.
    sysid : int
        ``MAV_SYS_ID`` default.

    Returns
    -------
    list of ParamDef, sorted by name.
    """
    af_params: Mapping[str, float] = getattr(airframe, "params", {}) or {}
    rate = {n: float(af_params.get(n, d)) for n, d in PX4_RATE_DEFAULTS.items()}
    sat = saturation if saturation is not None else float(getattr(airframe, "saturation", 1.0))
    integ = integrator if integrator is not None else str(getattr(airframe, "integrator", "px4"))
    hover = float(getattr(airframe, "hover_thrust_norm", 0.5))
    defs: list[ParamDef] = []
    for axis, lim in (("ROLL", "MC_RR_INT_LIM"), ("PITCH", "MC_PR_INT_LIM"), ("YAW", "MC_YR_INT_LIM")):
        for s in ("P", "I", "D", "FF", "K"):
            n = f"MC_{axis}RATE_{s}"
            defs.append(_F(n, rate[n], f"{axis.lower()} rate {_RATE_DESCRIPTIONS[s]}"))
        defs.append(_F(lim, rate[lim], f"{axis.lower()} rate integrator limit, normalized torque"))
    defs += [
        _F("IMU_DGYRO_CUTOFF", rate["IMU_DGYRO_CUTOFF"],
           "cutoff of the D-term (angular acceleration) low-pass filter, Hz (0: none)"),
        # PX4 mc_rate_control_params.c: default 2 Hz, @min 0 @max 10 (not enforced over MAVLink)
        _F("MC_YAW_TQ_CUTOFF", float(af_params.get("MC_YAW_TQ_CUTOFF", PX4_YAW_TQ_CUTOFF)),
           "low-pass cutoff of the yaw torque setpoint (reduces vibrations by lowering high "
           "frequency torque caused by rotor acceleration), Hz, 0..10 (0: no filter)"),
        _F("MC_ROLL_P", 6.5, "roll attitude P gain, rad/s per rad"),
        _F("MC_PITCH_P", 6.5, "pitch attitude P gain, rad/s per rad"),
        _F("MC_YAW_P", 2.8, "yaw attitude P gain, rad/s per rad"),
        _F("MC_YAW_WEIGHT", 0.4, "yaw weight of the attitude error (0..1)"),
        _F("MC_ROLLRATE_MAX", 220.0, "largest roll rate setpoint of the attitude loop, deg/s"),
        _F("MC_PITCHRATE_MAX", 220.0, "largest pitch rate setpoint of the attitude loop, deg/s"),
        _F("MC_YAWRATE_MAX", 200.0, "largest yaw rate setpoint of the attitude loop, deg/s"),
        _F("MPC_XY_P", 0.95, "horizontal position P gain, 1/s"),
        _F("MPC_Z_P", 1.0, "vertical position P gain, 1/s"),
        _F("MPC_XY_VEL_P_ACC", 1.8, "horizontal velocity P gain, m/s^2 per m/s"),
        _F("MPC_XY_VEL_I_ACC", 0.4, "horizontal velocity I gain, m/s^2 per m"),
        _F("MPC_Z_VEL_P_ACC", 4.0, "vertical velocity P gain, m/s^2 per m/s"),
        _F("MPC_Z_VEL_I_ACC", 2.0, "vertical velocity I gain, m/s^2 per m"),
        _F("MPC_TILTMAX_AIR", 45.0, "largest tilt in Hold / Land / Takeoff, deg"),
        _F("MPC_THR_MIN", 0.12, "smallest collective thrust in the automatic modes, 0..1"),
        _F("MPC_THR_MAX", 1.0, "largest collective thrust in the automatic modes, 0..1"),
        _F("MPC_THR_HOVER", hover, "hover thrust (virtual centred throttle stick), 0..1"),
        _F("MPC_LAND_SPEED", 0.7, "descent speed below MPC_LAND_ALT2, m/s"),
        _F("MPC_LAND_ALT1", 10.0, "altitude above which Land descends at MPC_Z_V_AUTO_DN, m"),
        _F("MPC_LAND_ALT2", 5.0, "altitude below which Land descends at MPC_LAND_SPEED, m"),
        _F("MPC_LAND_ALT3", 1.0, "height (range finder) below which Land descends at MPC_LAND_CRWL, m"),
        _F("MPC_LAND_CRWL", 0.3, "descent speed below MPC_LAND_ALT3, m/s"),
        _F("MPC_Z_V_AUTO_DN", 1.5, "automatic descent speed, m/s"),
        _F("MPC_TKO_SPEED", 1.5, "takeoff climb speed, m/s"),
        _F("MPC_Z_V_AUTO_UP", 3.0, "automatic climb speed (Return's climb), m/s"),
        _F("MPC_XY_CRUISE", 5.0, "horizontal speed limit of the automatic modes, m/s"),
        _I("MPC_YAW_MODE", 0, "heading of the automatic modes: 0 (and 4) toward the waypoint, 1 toward home, "
                              "2 away from home, 3 along the trajectory, 5 fixed"),
        _F("MPC_YAWRAUTO_MAX", 60.0, "heading rate limit of the automatic modes, deg/s"),
        _F("MPC_YAWRAUTO_ACC", 20.0, "heading acceleration limit of the automatic modes, deg/s^2"),
        _F("MPC_XY_VEL_MAX", 12.0, "horizontal velocity setpoint limit (offboard position / velocity), m/s"),
        _F("MPC_Z_VEL_MAX_UP", 3.0, "climb velocity setpoint limit (offboard position / velocity), m/s"),
        _F("MPC_Z_VEL_MAX_DN", 1.5, "descent velocity setpoint limit (offboard position / velocity), m/s"),
        # PX4 multicopter_position_control_gain_params.c / _params.c defaults (main 02e73e3b);
        # the offboard position / velocity loop (mock_fcu.px4_autopilot.PX4PositionControl)
        _F("MPC_XY_VEL_D_ACC", 0.2, "horizontal velocity D gain (on the filtered acceleration), m/s^2 per m/s^2"),
        _F("MPC_Z_VEL_D_ACC", 0.0, "vertical velocity D gain (on the filtered acceleration), m/s^2 per m/s^2"),
        _F("MPC_THR_XY_MARG", 0.3, "horizontal thrust kept when the vertical thrust saturates, 0..0.5"),
        _F("MPC_VELD_LP", 5.0, "low-pass cutoff of the velocity derivative (D term), Hz"),
        _F("MPC_TILTMAX_LND", 12.0, "largest tilt during the smooth takeoff (until flying), deg"),
        _F("MPC_TKO_RAMP_T", 3.0, "smooth takeoff ramp time (climb limit from -g / MPC_Z_VEL_P_ACC "
                                  "to MPC_Z_VEL_MAX_UP), s"),
        _F("COM_SPOOLUP_TIME", 1.0, "motor spool-up time after arming before a takeoff may start, s"),
        _F("MPC_ACC_HOR", 3.0, "horizontal acceleration limit of the automatic modes, m/s^2"),
        _F("MPC_ACC_UP_MAX", 4.0, "upward acceleration limit, m/s^2"),
        _F("MPC_ACC_DOWN_MAX", 3.0, "downward acceleration limit, m/s^2"),
        # PX4 multicopter_autonomous_params.c (main 02e73e3b): the automatic modes' trajectory
        # (mock_fcu.trajectory_smoothing, FlightTaskAuto)
        _F("MPC_JERK_AUTO", 4.0, "jerk limit of the automatic modes' trajectory, m/s^3"),
        _F("MPC_XY_TRAJ_P", 0.5, "share of MPC_ACC_HOR used for the speed at a waypoint turn"),
        _F("MPC_XY_ERR_MAX", 2.0, "horizontal lag behind the trajectory at which it stops, m"),
        _F("MIS_TAKEOFF_ALT", 2.5, "takeoff altitude above home, m"),
        _F("COM_OF_LOSS_T", 1.0, "offboard setpoint timeout, s"),
        _I("COM_OBL_RC_ACT", 0, "offboard loss action: 0 Position, 1 Altitude, 2 Stabilized, "
                                "3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm"),
        _I("NAV_RCL_ACT", 2, "RC loss action, also taken by a manual COM_OBL_RC_ACT (0-2) without RC: "
                             "0 Disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm"),
        _F("COM_DISARM_LAND", 2.0, "auto-disarm delay after landing, s (<= 0: off)"),
        _F("COM_DISARM_PRFLT", 10.0, "auto-disarm delay after arming without takeoff, s (<= 0: off)"),
        _F("LNDMC_Z_VEL_MAX", 0.25, "land detector: largest vertical speed on the ground, m/s"),
        _F("LNDMC_XY_VEL_MAX", 1.5, "land detector: largest horizontal speed on the ground, m/s"),
        _F("LNDMC_ROT_MAX", 20.0, "land detector: largest body rate on the ground, deg/s"),
        _F("LNDMC_LOW_T_THR", 0.3, "land detector: low-thrust threshold, fraction of hover above MPC_THR_MIN"),
        _I("MAV_SYS_ID", sysid, "MAVLink system id"),
        _I("MAV_COMP_ID", 1, "MAVLink component id"),
        # Return (navigator rtl_params.c; PX4 SITL's values: rc.mc_defaults sets 30 / 10)
        _F("RTL_RETURN_ALT", 30.0, "Return: climb to at least this altitude above home before returning, m"),
        _F("RTL_DESCEND_ALT", 10.0, "Return: descend to this altitude above home at the return position, m"),
        _F("RTL_LAND_DELAY", 0.0, "Return: wait this long at RTL_DESCEND_ALT before landing, s "
                                  "(< 0: stay there)"),
        _F("RTL_MIN_DIST", 10.0, "Return: horizontal distance from home within which the return "
                                 "altitude is lowered toward the current altitude (RTL_CONE_ANG), m"),
        _I("RTL_TYPE", 0, "Return type: 0 home via the direct path (the only one the mock flies)"),
        _I("RTL_CONE_ANG", 45, "Return: half angle of the cone above home that sets the return "
                               "altitude near home, deg (0: always RTL_RETURN_ALT)"),
        _F("NAV_ACC_RAD", 2.0, "navigator acceptance radius (horizontal), m"),
        _F("NAV_MC_ALT_RAD", 0.8, "navigator acceptance altitude radius (multicopter), m"),
        # read by ground stations (QGroundControl's setup pages), PX4 SITL SIH's values; the
        # mock reports them and does not act on them
        _I("SYS_AUTOSTART", 10040, "airframe id (10040: SIH quadrotor X, as PX4 SITL sihsim_quadx); "
                                   "shown, not used by the mock"),
        _I("SYS_AUTOCONFIG", 0, "reset parameters on boot (0 keep); not used by the mock"),
        _I("SYS_HITL", 0, "hardware-in-the-loop (0 off)"),
        _I("SYS_HAS_GPS", 1, "GPS expected (1)"),
        _I("SYS_HAS_MAG", 1, "magnetometers expected (1)"),
        _I("SYS_HAS_BARO", 1, "barometer expected (1)"),
        _I("BAT1_N_CELLS", 4, "battery 1 cells in series (the mock's battery is a 4S LiPo)"),
        _F("BAT1_V_CHARGED", 4.05, "battery 1 full cell voltage, V (shown; the mock's model spans 3.6-4.2)"),
        _F("BAT1_V_EMPTY", 3.6, "battery 1 empty cell voltage, V"),
        _F("BAT1_CAPACITY", -1.0, "battery 1 capacity, mAh (-1: unknown)"),
        _I("BAT1_SOURCE", 0, "battery 1 monitoring source (0 power module)"),
        _F("BAT1_R_INTERNAL", -1.0, "battery 1 internal resistance, Ohm (-1: estimated)"),
        _F("BAT_LOW_THR", 0.15, "low battery threshold, fraction (shown; the mock never goes below 50 %)"),
        _F("BAT_CRIT_THR", 0.07, "critical battery threshold, fraction"),
        _F("BAT_EMERGEN_THR", 0.05, "emergency battery threshold, fraction"),
        _I("COM_LOW_BAT_ACT", 3, "low battery action (3 Return at critical, Land at emergency); "
                                 "never triggered on the mock"),
        _I("CAL_ACC0_ID", 1310988, "accelerometer 0 device id (calibrated, as PX4 SITL's)"),
        _I("CAL_GYRO0_ID", 1310988, "gyro 0 device id (calibrated, as PX4 SITL's)"),
        _I("CAL_MAG0_ID", 197388, "magnetometer 0 device id (calibrated, as PX4 SITL's)"),
        _I("CAL_BARO0_ID", 6620172, "barometer 0 device id (as PX4 SITL's)"),
        _I("RC_MAP_ROLL", 0, "RC channel of roll (0: none; RC_CHANNELS_OVERRIDE needs it mapped)"),
        _I("RC_MAP_PITCH", 0, "RC channel of pitch (0: none)"),
        _I("RC_MAP_YAW", 0, "RC channel of yaw (0: none)"),
        _I("RC_MAP_THROTTLE", 0, "RC channel of throttle (0: none)"),
        _I("RC_MAP_FLTMODE", 0, "RC channel of the flight-mode switch (0: none)"),
        _I("RC_MAP_KILL_SW", 0, "RC channel of the kill switch (0: none)"),
        _I("RC_MAP_ARM_SW", 0, "RC channel of the arm switch (0: none)"),
        *[_I(f"COM_FLTMODE{i}", -1, f"flight mode of switch position {i} (-1: unassigned)") for i in range(1, 7)],
        _I("COM_RC_IN_MODE", 1, "manual control input: 0 RC (RC_CHANNELS_OVERRIDE) only, 1 MAVLink "
                                "(MANUAL_CONTROL) only (PX4 SITL's rcS), 2 either with fallback, "
                                "3 keep the first, 4 disabled"),
        _F("COM_RC_LOSS_T", 0.5, "manual control (joystick / RC) loss timeout, s"),
        _F("COM_FAIL_ACT_T", 5.0, "delay of a manual-control-loss failsafe action, in Hold first, s"),
        _I("COM_RCL_EXCEPT", 0, "RC loss exceptions, bitmask (mock: ignored, no Mission)"),
        _I("RC_CHAN_CNT", 0, "number of calibrated RC channels (0: RC not calibrated, "
                             "RC_CHANNELS_OVERRIDE then gives no manual control)"),
        *[d for k in range(1, 19) for d in (
            _F(f"RC{k}_MIN", 1000.0, f"RC channel {k} minimum, us"),
            _F(f"RC{k}_TRIM", 1500.0, f"RC channel {k} trim (centre), us"),
            _F(f"RC{k}_MAX", 2000.0, f"RC channel {k} maximum, us"),
            _F(f"RC{k}_REV", 1.0, f"RC channel {k} reverse (-1) or not (1)"))],
        # manual modes (PX4 mc_att_control, mc_rate_control, flight_mode_manager, manual_control)
        _F("MAN_DEADZONE", 0.1, "stick deadzone of the assisted modes (roll, pitch, yaw, throttle), 0..1"),
        _F("MPC_MAN_TILT_MAX", 35.0, "largest tilt of Stabilized / Altitude at full stick, deg"),
        _F("MPC_MAN_Y_MAX", 150.0, "yaw rate at full yaw stick (manual modes), deg/s"),
        _F("MPC_MAN_Y_TAU", 0.08, "time constant of the yaw-stick filter, s"),
        _F("MC_MAN_TILT_TAU", 0.0, "time constant of the roll / pitch stick filter, s"),
        _I("MPC_THR_CURVE", 0, "throttle curve of Manual / Stabilized: 0 hover thrust at centre "
                               "(estimate), 1 linear, 2 MPC_THR_HOVER at centre"),
        _F("MPC_MANTHR_MIN", 0.08, "smallest collective thrust of Manual / Stabilized, 0..1"),
        _F("MC_ACRO_R_MAX", 100.0, "Acro roll rate at full stick, deg/s"),
        _F("MC_ACRO_P_MAX", 100.0, "Acro pitch rate at full stick, deg/s"),
        _F("MC_ACRO_Y_MAX", 100.0, "Acro yaw rate at full stick, deg/s"),
        _F("MC_ACRO_EXPO", 0.0, "Acro roll / pitch expo, 0..1"),
        _F("MC_ACRO_EXPO_Y", 0.0, "Acro yaw expo, 0..1"),
        _F("MC_ACRO_SUPEXPO", 0.0, "Acro roll / pitch super-expo, 0..0.95"),
        _F("MC_ACRO_SUPEXPOY", 0.0, "Acro yaw super-expo, 0..0.95"),
        _I("MPC_POS_MODE", 4, "Position mode stick input: 4 acceleration based (the only one the mock has)"),
        _F("MPC_VEL_MANUAL", 10.0, "largest horizontal speed of Position mode, m/s"),
        _F("MPC_VEL_MAN_SIDE", -1.0, "largest sideways speed of Position mode, m/s (-1: MPC_VEL_MANUAL)"),
        _F("MPC_VEL_MAN_BACK", -1.0, "largest backward speed of Position mode, m/s (-1: MPC_VEL_MANUAL)"),
        _F("MPC_JERK_MAX", 8.0, "jerk limit of the manual position / altitude setpoints, m/s^3"),
        _F("MPC_HOLD_MAX_Z", 0.6, "vertical speed below which Altitude / Position lock the altitude, m/s"),
        _I("COM_DL_LOSS_T", 10, "data link loss timeout, s (NAV_DLL_ACT 0: no action)"),
        _I("NAV_DLL_ACT", 0, "data link loss action (0 disabled: the only one the mock has)"),
        _I("GF_ACTION", 2, "geofence breach action: 0 none, 1 warning, 2 Hold, 3 Return, 4 terminate, 5 Land"),
        _F("GF_MAX_HOR_DIST", 0.0, "geofence largest horizontal distance from home, m (0: none)"),
        _F("GF_MAX_VER_DIST", 0.0, "geofence largest height above home, m (0: none)"),
        _I("MAV_TYPE", 2, "MAVLink vehicle type (2: quadrotor)"),
        _I("SYS_FAILURE_EN", 0, "enable MAV_CMD_INJECT_FAILURE (1)"),
        _F("SIM_SAT", sat, "mock: usable fraction of the rotor's largest thrust, (0, 1]"),
        _I("SIM_RATE_INT", 1 if integ == "antx" else 0,
           "mock: rate integrator, 0 PX4 anti-windup, 1 ANT-X clamp only"),
        _I("SIM_NOISE", 1 if noise else 0, "mock: telemetry sensor noise off (0) / on (1)"),
        _F("SIM_WIND_N", 0.0, "mock: (|v| <= 100) wind velocity north, m/s", limit=100.0),
        _F("SIM_WIND_E", 0.0, "mock: (|v| <= 100) wind velocity east, m/s", limit=100.0),
        _F("SIM_WIND_D", 0.0, "mock: (|v| <= 100) wind velocity down, m/s", limit=100.0),
        _F("SIM_FORCE_N", 0.0, "mock: (|f| <= 100) external force north, N", limit=100.0),
        _F("SIM_FORCE_E", 0.0, "mock: (|f| <= 100) external force east, N", limit=100.0),
        _F("SIM_FORCE_D", 0.0, "mock: (|f| <= 100) external force down, N", limit=100.0),
        _I("SIM_FAIL_ARM", 0, "mock: injected preflight failure, 0 none, 1 gyro, 2 accel, "
                              "3 mag, 4 battery"),
        _I("SIM_GPS_FAIL", 0, "mock: 1 = GPS lost (global position invalid)"),
    ]
    return sorted(defs, key=lambda d: d.name)


class ParamStore:
    """Parameter values by PX4 name, in PX4's index order (sorted by name).

    Parameters
    ----------
    defs : iterable of ParamDef
    overrides : mapping, optional
        Initial values replacing the defaults (same checks as :meth:`set`).

    Notes
    -----
    Values are stored as PX4 stores them: REAL32 rounded to single precision, INT32 as
    Python ints. :meth:`subscribe` registers ``callback(name, value)`` run after each
    change (the mock uses it to rebuild the rate controller when a gain changes).
    """

    def __init__(self, defs: Iterable[ParamDef], overrides: Mapping[str, float] | None = None):
        self._defs = {d.name: d for d in sorted(defs, key=lambda d: d.name)}
        self._names = list(self._defs)
        self._index = {n: i for i, n in enumerate(self._names)}
        self._values: dict[str, float | int] = {n: d.default for n, d in self._defs.items()}
        self._callbacks: list[Callable[[str, float | int], None]] = []
        for n, v in (overrides or {}).items():
            self.set(n, v)

    # -- read --------------------------------------------------------------------------
    def __contains__(self, name: str) -> bool:
        return name in self._defs

    def __getitem__(self, name: str) -> float | int:
        try:
            return self._values[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def __len__(self) -> int:
        return len(self._names)

    @property
    def names(self) -> list[str]:
        """Names in index order."""
        return list(self._names)

    def index(self, name: str) -> int:
        """PX4 ``param_index`` of ``name``."""
        return self._index[name]

    def name_at(self, index: int) -> str:
        """Name of the parameter at ``index`` (IndexError outside ``[0, len)``)."""
        if not 0 <= index < len(self._names):
            raise IndexError(index)
        return self._names[index]

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def mav_type(self, name: str) -> int:
        return self._defs[name].mav_type

    def encoded(self, name: str) -> tuple[float, int]:
        """``(param_value field, param_type)`` for ``PARAM_VALUE``, PX4's encoding."""
        d = self._defs[name]
        return encode_value(self._values[name], d.mav_type), d.mav_type

    def encoded_bytes(self, name: str) -> tuple[bytes, int]:
        """``(param_value bytes, param_type)`` for ``PARAM_VALUE``: the 4 bytes PX4 copies."""
        d = self._defs[name]
        return encode_bytes(self._values[name], d.mav_type), d.mav_type

    def as_dict(self) -> dict[str, float | int]:
        return dict(self._values)

    def hash(self) -> int:
        """CRC32 over names and value bytes (the value of PX4's ``_HASH_CHECK``)."""
        crc = 0
        for n in self._names:
            raw, _ = self.encoded_bytes(n)
            crc = zlib.crc32(n.encode() + raw, crc)
        return crc & 0xFFFFFFFF

    # -- write -------------------------------------------------------------------------
    def subscribe(self, callback: Callable[[str, float | int], None]) -> None:
        """Call ``callback(name, value)`` after every change."""
        self._callbacks.append(callback)

    def set(self, name: str, value: float | int) -> bool:
        """Set a value (already decoded). Returns True if it changed.

        Raises
        ------
        ParamError
            Unknown name, or a non-finite REAL32 value.
        """
        d = self._defs.get(name)
        if d is None:
            raise ParamError(f"unknown parameter {name!r}")
        if d.mav_type == MAV_PARAM_TYPE_REAL32:
            v: float | int = _f32(value)
            if not math.isfinite(v):
                raise ParamError(f"{name}: non-finite value {value!r}")
            if d.limit is not None and abs(v) > d.limit:
                raise ParamError(f"{name}: {value!r} outside +-{d.limit:g}")
        else:
            v = int(value)
            if not -(2 ** 31) <= v < 2 ** 31:
                raise ParamError(f"{name}: {value!r} outside int32")
        if self._values[name] == v:
            return False
        self._values[name] = v
        for cb in self._callbacks:
            cb(name, v)
        return True

    def set_encoded(self, name: str, field: float) -> bool:
        """Set from a ``PARAM_SET`` field, decoded by the parameter's own type (as PX4)."""
        d = self._defs.get(name)
        if d is None:
            raise ParamError(f"unknown parameter {name!r}")
        return self.set(name, decode_value(field, d.mav_type))

    def set_bytes(self, name: str, raw: bytes) -> bool:
        """Set from the 4 raw bytes of a ``PARAM_SET`` ``param_value``, read by the
        parameter's own type whatever ``param_type`` says (PX4 copies the bytes)."""
        d = self._defs.get(name)
        if d is None:
            raise ParamError(f"unknown parameter {name!r}")
        return self.set(name, decode_bytes(bytes(raw), d.mav_type))
