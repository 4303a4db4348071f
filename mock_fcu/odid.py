"""OPEN_DRONE_ID_LOCATION and OPEN_DRONE_ID_SYSTEM fields as PX4's streams compute them.

Pure functions of plain numbers (no MAVLink, no simulator): the mock's server feeds them its
GPS, home and state and packs the result. PX4 sources (main 02e73e3b):
``src/modules/mavlink/streams/OPEN_DRONE_ID_LOCATION.hpp``, ``OPEN_DRONE_ID_SYSTEM.hpp`` and
``src/modules/mavlink/open_drone_id_translations.cpp``. Both are default streams at 1 Hz on
the normal and onboard links (``Mavlink::configure_streams_to_default``); LOCATION is sent
whenever any of its sources is valid, SYSTEM only with a 3D GPS fix and a valid home.
OPEN_DRONE_ID_ARM_STATUS needs a Remote ID transponder (uORB ``open_drone_id_arm_status``),
which SITL has not: PX4 SITL sends none, and neither does the mock; BASIC_ID is no default
stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["GpsFix", "location_fields", "system_fields", "hor_acc", "ver_acc", "speed_acc",
           "STATUS_GROUND", "STATUS_AIRBORNE", "STATUS_EMERGENCY"]

# MAV_ODID_STATUS
STATUS_UNDECLARED, STATUS_GROUND, STATUS_AIRBORNE, STATUS_EMERGENCY = 0, 1, 2, 3
#: MAV_ODID_HEIGHT_REF_OVER_TAKEOFF
HEIGHT_REF_OVER_TAKEOFF = 0
#: seconds between PX4's UTC epoch of the SYSTEM timestamp (2019-01-01) and the Unix epoch
_UTC_2019 = 1_546_300_800


@dataclass(frozen=True)
class GpsFix:
    """The GPS sample PX4's ``sensor_gps`` carries, in SI units.

    ``fix_type`` GPS_FIX_TYPE; ``lat``/``lon`` deg; ``alt_msl``/``alt_ellipsoid`` m;
    ``vel_ned`` m/s; ``eph``/``epv`` m; ``s_variance`` m/s; ``time_utc_usec`` (0: no UTC, as
    SIH's GPS).
    """

    fix_type: int
    lat: float
    lon: float
    alt_msl: float
    alt_ellipsoid: float
    vel_ned: tuple[float, float, float]
    eph: float
    epv: float
    s_variance: float
    time_utc_usec: int = 0


def _band(x: float, limits: tuple, codes: tuple, unknown: int) -> int:
    for lim, code in zip(limits, codes):
        if x < lim:
            return code
    return unknown


def hor_acc(eph: float) -> int:
    """odidHorAccForEph: MAV_ODID_HOR_ACC (12: < 1 m, 11: < 3 m, 10: < 10 m, 9: < 30 m, else 0)."""
    return _band(eph, (1.0, 3.0, 10.0, 30.0), (12, 11, 10, 9), 0)


def ver_acc(epv: float) -> int:
    """odidVerAccForEpv: MAV_ODID_VER_ACC (6: < 1 m, 5: < 3 m, 4: < 10 m, 3: < 25 m, 2: < 45 m,
    1: < 150 m, else 0)."""
    return _band(epv, (1.0, 3.0, 10.0, 25.0, 45.0, 150.0), (6, 5, 4, 3, 2, 1), 0)


def speed_acc(s_variance: float) -> int:
    """odidSpeedAccForVariance: MAV_ODID_SPEED_ACC (4: < 0.3 m/s, 3: < 1, 2: < 3, 1: < 10, else 0)."""
    return _band(s_variance, (0.3, 1.0, 3.0, 10.0), (4, 3, 2, 1), 0)


def _round_half_away(x: float) -> int:
    """C's roundf: halves away from zero."""
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def location_fields(landed: bool, emergency: bool, gps: GpsFix | None, baro_alt_amsl: float | None,
                    height_over_home: float | None) -> dict:
    """OPEN_DRONE_ID_LOCATION's fields (pymavlink names, without ``id_or_mac``/targets).

    Parameters
    ----------
    landed : bool
        PX4's ``vehicle_land_detected.landed`` (GROUND, else AIRBORNE).
    emergency : bool
        Armed and in failsafe (EMERGENCY, over the former).
    gps : GpsFix or None
        None: no GPS (lat/lon 0, speeds and direction "unknown", as PX4 SITL with the
        motion-capture estimator sends them).
    baro_alt_amsl : float or None
        ``vehicle_air_data.baro_alt_meter``, m.
    height_over_home : float or None
        Local altitude over the home (``-z + ref_alt - home.alt``), m.
    """
    f = {"status": STATUS_GROUND if landed else STATUS_AIRBORNE, "direction": 36100,
         "speed_horizontal": 25500, "speed_vertical": 6300, "latitude": 0, "longitude": 0,
         "altitude_barometric": 0.0, "altitude_geodetic": -1000.0, "height_reference": 0,
         "height": -1000.0, "horizontal_accuracy": 0, "vertical_accuracy": 0,
         "barometer_accuracy": 0, "speed_accuracy": 0, "timestamp": float(0xFFFF),
         "timestamp_accuracy": 0}
    if emergency:
        f["status"] = STATUS_EMERGENCY
    if gps is not None:
        vn, ve, vd = (float(v) for v in gps.vel_ned)
        course = math.atan2(ve, vn) % (2.0 * math.pi)
        f["direction"] = min(max(100 * _round_half_away(math.degrees(course)), 0), 35999)
        f["speed_horizontal"] = min(max(int(math.hypot(vn, ve) * 100.0), 0), 25425)
        f["speed_vertical"] = min(max(_round_half_away(-vd * 100.0), -6200), 6200)
        f["speed_accuracy"] = speed_acc(gps.s_variance)
        if gps.fix_type >= 2:
            f["latitude"] = int(round(gps.lat * 1e7))
            f["longitude"] = int(round(gps.lon * 1e7))
            if gps.fix_type >= 3:
                f["altitude_geodetic"] = float(round(gps.alt_msl))
            f["horizontal_accuracy"] = hor_acc(gps.eph)
            f["vertical_accuracy"] = ver_acc(gps.epv)
        if gps.time_utc_usec:
            f["timestamp"] = float((gps.time_utc_usec // 1000) % 3_600_000) / 1000.0
            f["timestamp_accuracy"] = 1  # MAV_ODID_TIME_ACC_0_1_SECOND: a fresh sample
    if baro_alt_amsl is not None:
        f["altitude_barometric"] = float(baro_alt_amsl)
    if height_over_home is not None:
        f["height"] = float(height_over_home)
        f["height_reference"] = HEIGHT_REF_OVER_TAKEOFF
    return f


def system_fields(gps: GpsFix | None, home_lat: float, home_lon: float, home_alt: float) -> dict | None:
    """OPEN_DRONE_ID_SYSTEM's fields, or None without a 3D fix (PX4 sends nothing then).

    The operator is at the take-off location (the home); ``timestamp`` is the GPS's UTC in
    seconds since 2019-01-01 as a uint32, which for a GPS without UTC (SIH's: 0) wraps to
    2748666496, as PX4 SITL sends it.
    """
    if gps is None or gps.fix_type < 3:
        return None
    return {"operator_location_type": 0, "classification_type": 0,
            "operator_latitude": int(home_lat * 1e7), "operator_longitude": int(home_lon * 1e7),
            "area_count": 1, "area_radius": 0, "area_ceiling": -1000.0, "area_floor": -1000.0,
            "category_eu": 0, "class_eu": 0,
            "operator_altitude_geo": float(home_alt + (gps.alt_ellipsoid - gps.alt_msl)),
            "timestamp": int(gps.time_utc_usec / 1e6 - _UTC_2019) & 0xFFFFFFFF}
