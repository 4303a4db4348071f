"""Remote ID (OPEN_DRONE_ID_*) on the mock as PX4 SITL streams it (issue 14, point 7).

Measured on genuine PX4 SITL SIH (main 02e73e3b, instance 3, 12 s on the ground, disarmed):
with SIH's GPS (estimator "gps") OPEN_DRONE_ID_LOCATION and OPEN_DRONE_ID_SYSTEM at 1.0 Hz
each on the onboard (API) and the normal (GCS) link; LOCATION status 1 (GROUND), lat/lon of
the GPS, altitude_geodetic the rounded GPS altitude, height over the take-off point (~0,
height_reference 0), horizontal/vertical/speed accuracy 12/5/3 (SensorGpsSim's eph 0.9 m, epv
1.78 m, s_variance 0.4 m/s), barometer accuracy 0, timestamp 65535 (no UTC); SYSTEM operator
at the home, area_count 1, radius 0, ceiling/floor -1000, timestamp 2748666496 (UTC 0 minus
the 2019 epoch, wrapped). With the motion-capture estimator (no GPS) LOCATION alone, with
direction 36100, speeds 25500/6300, lat/lon 0, altitude_geodetic -1000 and accuracies 0. No
OPEN_DRONE_ID_ARM_STATUS or BASIC_ID on any link.

One script (:func:`script_odid`) runs against the mock and (px4 tier) PX4 SITL.
Before: the mock sent no OPEN_DRONE_ID_* at all.
"""

from __future__ import annotations

import collections
import os
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mock_fcu.odid import GpsFix, location_fields, system_fields  # noqa: E402
from mock_fcu.testing import free_udp_port, running_mock  # noqa: E402

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: E402, F401 (fixtures)

HOME = (47.397742, 8.545594)
ODID = ("OPEN_DRONE_ID_LOCATION", "OPEN_DRONE_ID_SYSTEM", "OPEN_DRONE_ID_ARM_STATUS", "OPEN_DRONE_ID_BASIC_ID")
#: the fields of PX4 SITL's LOCATION without a GPS (motion-capture estimator), as measured
NO_GPS = {"direction": 36100, "speed_horizontal": 25500, "speed_vertical": 6300, "latitude": 0, "longitude": 0,
          "altitude_geodetic": -1000.0, "horizontal_accuracy": 0, "vertical_accuracy": 0, "speed_accuracy": 0,
          "barometer_accuracy": 0, "timestamp": 65535.0, "timestamp_accuracy": 0, "height_reference": 0}
SYSTEM_FIXED = {"operator_location_type": 0, "classification_type": 0, "area_count": 1, "area_radius": 0,
                "area_ceiling": -1000.0, "area_floor": -1000.0, "category_eu": 0, "class_eu": 0,
                "timestamp": 2748666496}


def script_odid(links: dict, seconds: float = 10.0) -> dict:
    """Count each OPEN_DRONE_ID_* per link for ``seconds`` of vehicle time (each link's
    ATTITUDE clock); the last message of each. ``links``: name -> pymavlink connection."""
    cnt = {n: collections.Counter() for n in links}
    last: dict = {}
    clock: dict = {}
    end = time.monotonic() + 4.0 * seconds + 10.0
    for c in links.values():
        while c.recv_match(blocking=False) is not None:
            pass
    while time.monotonic() < end and not all(n in clock and clock[n][1] - clock[n][0] >= seconds * 1000
                                             for n in links):
        for name, c in links.items():
            m = c.recv_match(blocking=True, timeout=0.01)
            while m is not None:
                k = m.get_type()
                if k == "ATTITUDE":
                    clock.setdefault(name, [m.time_boot_ms, m.time_boot_ms])[1] = m.time_boot_ms
                elif k in ODID and name in clock and clock[name][1] - clock[name][0] < seconds * 1000:
                    cnt[name][k] += 1
                    last[(name, k)] = m.to_dict()
                m = c.recv_match(blocking=False)
    rates = {n: {k: v / ((clock[n][1] - clock[n][0]) / 1000.0) for k, v in cnt[n].items()} for n in links}
    return {"rates": rates, "last": last}


def check_odid(out: dict, gps: bool) -> None:
    """What PX4 SITL streamed (module docstring)."""
    for name, rates in out["rates"].items():
        want = {"OPEN_DRONE_ID_LOCATION": 1.0, **({"OPEN_DRONE_ID_SYSTEM": 1.0} if gps else {})}
        assert set(rates) == set(want), (name, rates)
        for k, hz in want.items():
            assert abs(rates[k] - hz) <= 0.25, (name, k, rates[k])
        loc = out["last"][(name, "OPEN_DRONE_ID_LOCATION")]
        assert loc["status"] == 1 and loc["target_system"] == 0 and loc["target_component"] == 0
        assert abs(loc["height"]) < 0.5 and 480.0 < loc["altitude_barometric"] < 500.0
        if not gps:
            assert {k: loc[k] for k in NO_GPS} == NO_GPS
            continue
        assert abs(loc["latitude"] / 1e7 - HOME[0]) < 2e-5 and abs(loc["longitude"] / 1e7 - HOME[1]) < 2e-5
        assert (loc["horizontal_accuracy"], loc["vertical_accuracy"], loc["speed_accuracy"]) == (12, 5, 3)
        assert (loc["barometer_accuracy"], loc["timestamp"], loc["timestamp_accuracy"], loc["height_reference"]) \
            == (0, 65535.0, 0, 0)
        alt = loc["altitude_geodetic"]
        assert 480.0 <= alt <= 500.0 and alt == round(alt)
        assert loc["speed_horizontal"] < 50 and abs(loc["speed_vertical"]) < 50 and 0 <= loc["direction"] <= 35999
        sysm = out["last"][(name, "OPEN_DRONE_ID_SYSTEM")]
        assert {k: sysm[k] for k in SYSTEM_FIXED} == SYSTEM_FIXED
        assert abs(sysm["operator_latitude"] / 1e7 - HOME[0]) < 2e-5
        assert abs(sysm["operator_longitude"] / 1e7 - HOME[1]) < 2e-5
        assert 480.0 < sysm["operator_altitude_geo"] < 500.0


# ------------------------------------------------------------------------------ pure fields
def test_location_fields_with_gps_as_px4():
    gps = GpsFix(3, 47.3977457, 8.5455959, 489.6, 489.6, (0.0, 0.0, 0.0), 0.9, 1.78, 0.4)
    f = location_fields(True, False, gps, 489.12, -0.045)
    assert f == {"status": 1, "direction": 0, "speed_horizontal": 0, "speed_vertical": 0, "latitude": 473977457,
                 "longitude": 85455959, "altitude_barometric": 489.12, "altitude_geodetic": 490.0,
                 "height_reference": 0, "height": -0.045, "horizontal_accuracy": 12, "vertical_accuracy": 5,
                 "barometer_accuracy": 0, "speed_accuracy": 3, "timestamp": 65535.0, "timestamp_accuracy": 0}
    # flying east, climbing 1 m/s; speeds clamp as PX4's
    f = location_fields(False, False, GpsFix(3, 0, 0, 0, 0, (0.0, 3.0, -1.0), 0.9, 1.78, 0.4), None, 5.0)
    assert (f["status"], f["direction"], f["speed_horizontal"], f["speed_vertical"]) == (2, 9000, 300, 100)
    f = location_fields(False, True, GpsFix(3, 0, 0, 0, 0, (-300.0, -0.0001, 90.0), 0.9, 1.78, 0.4), None, None)
    assert (f["status"], f["direction"], f["speed_horizontal"], f["speed_vertical"]) == (3, 18000, 25425, -6200)
    assert f["height"] == -1000.0


def test_location_fields_without_gps_as_px4_mocap():
    f = location_fields(True, False, None, 489.76, -0.0002)
    assert {k: f[k] for k in NO_GPS} == NO_GPS and f["status"] == 1


def test_system_fields_as_px4():
    gps = GpsFix(3, 47.39, 8.54, 489.6, 489.6, (0.0, 0.0, 0.0), 0.9, 1.78, 0.4)
    f = system_fields(gps, 47.3977447, 8.5455926, 489.66)
    assert {k: f[k] for k in SYSTEM_FIXED} == SYSTEM_FIXED
    # home * 1e7 truncated, as the C assignment to int32 does (47.3977447e7 = 473977446.99...)
    assert (f["operator_latitude"], f["operator_longitude"]) == (473977446, 85455926)
    assert system_fields(None, 0, 0, 0) is None
    assert system_fields(GpsFix(2, 0, 0, 0, 0, (0, 0, 0), 1, 1, 1), 0, 0, 0) is None


# ------------------------------------------------------------------------------ over UDP
def _odid_on_mock(*args: str, seconds: float = 10.0) -> dict:
    """:func:`script_odid` on both links of a fresh mock at 2x started with ``args``."""
    api_port, gcs_port = free_udp_port(), free_udp_port()
    links = {n: mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=246, dialect="common")
             for n, p in (("api", api_port), ("gcs", gcs_port))}
    try:
        with running_mock("--speed", "2", *args, api_port=api_port, gcs_port=gcs_port, ready_timeout=60.0):
            return script_odid(links, seconds)
    finally:
        for c in links.values():
            c.close()


def test_odid_streams_on_both_links_as_px4_with_gps():
    out = _odid_on_mock()
    print(out["rates"])
    check_odid(out, gps=True)


def test_odid_without_gps_as_px4_with_mocap():
    check_odid(_odid_on_mock("--param", "SIM_GPS_FAIL=1", seconds=6.0), gps=False)


# ------------------------------------------------------------------------------ the px4 tier
def _px4_links(px4) -> dict:
    api = mavutil.mavlink_connection(f"udpin:127.0.0.1:{px4.api_port}", source_system=246, dialect="common")
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{px4.gcs_local_port}", source_system=246, dialect="common")
    assert api.wait_heartbeat(timeout=30) is not None
    time.sleep(8.0)  # EKF2's origin and home
    gcs.mav.heartbeat_send(6, 8, 0, 0, 0)  # PX4's GCS link answers whoever talks to it
    assert gcs.wait_heartbeat(timeout=10) is not None
    return {"api": api, "gcs": gcs}


def _odid_on_px4(px4_dir, instance: int, folder: Path, estimator: str, seconds: float) -> dict:
    """:func:`script_odid` on both links of PX4 SITL with ``estimator``."""
    with start_px4(px4_dir, instance, folder, estimator=estimator) as px4:
        links = _px4_links(px4)
        try:
            return script_odid(links, seconds)
        finally:
            for c in links.values():
                c.close()


@px4_tier
def test_odid_against_px4_sitl_with_gps(px4_dir, px4_instance, tmp_path: Path):  # noqa: F811
    out = _odid_on_px4(px4_dir, px4_instance, tmp_path, "gps", 10.0)
    print(out["rates"])
    check_odid(out, gps=True)


@px4_tier
def test_odid_against_px4_sitl_with_mocap(px4_dir, px4_instance, tmp_path: Path):  # noqa: F811
    check_odid(_odid_on_px4(px4_dir, px4_instance, tmp_path, "mocap", 6.0), gps=False)
