"""The automatic modes' heading (issue 14; docs/px4_sitl.md item 40): PX4 turns toward the
waypoint (MPC_YAW_MODE 0) at most MPC_YAWRAUTO_MAX 60 deg/s, MPC_YAWRAUTO_ACC 20 deg/s^2
(FlightTaskAuto ``_set_heading_from_mode``, ``_smoothYaw``, HeadingSmoothing); Return climbs at
its heading, turns toward home, and takes home's heading for the landing (rtl_direct.cpp).
The script (tests/_auto_heading_script.py): take off, DO_REPOSITION 20 m east without a yaw,
then Return. Genuine PX4 SITL SIH (main 02e73e3b, GPS estimator, instance 7, two runs, under
load): 90 deg 3.57-3.64 s after the reposition (8.9-10.4 deg at 1 s, 73.2-73.8 at 3 s), fastest
43.5-45.6 deg/s (ATTITUDE's yaw differences), 90.0-99.5 deg at the end (the heading locks inside
NAV_ACC_RAD 2 m, where the vector to the target pointed then); Return: the climb at that heading,
270 deg (toward home) 10.45-11.07 s after the command, fastest 61.1-62.4 deg/s, home's heading
(359.5-359.9, the one at arming) at the end. The mock: 90 deg at 3.55 s (9.0 at 1 s, 74.5 at
3 s), fastest 44.5 deg/s, 90.7 at the end; 270 deg at 10.24 s, fastest 61.0 deg/s, 0.0 at the
end. The old mock: 0.0 deg throughout (t_rep_to_90 None).
"""

from __future__ import annotations

import math

import pytest
from _auto_heading_script import script_heading
from test_px4_third_party import px4_peer  # noqa: F401 (fixture: SIH's GPS estimator)
from test_third_party import _on_a_fresh_mock

from mock_fcu.trajectory_smoothing import HeadingSmoothing

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)


def _near(a: float, b: float, tol: float) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) <= tol


def check_heading(out: dict) -> None:
    """PX4 SITL's numbers (module docstring) with margins: the turn's timing within 0.8 s, its
    rate at MPC_YAWRAUTO_MAX (the ATTITUDE yaw's differences, noisy on PX4)."""
    assert _near(out["yaw_hold"], out["yaw_arm"], 5.0)  # the takeoff keeps the heading
    assert _near(out["yaw_rep_1s"], out["yaw_hold"] + 9.0, 6.0)  # accelerating at 20 deg/s^2
    assert out["t_rep_to_90"] is not None and 2.8 <= out["t_rep_to_90"] <= 4.4
    assert 35.0 <= out["rate_rep_max"] <= 62.0
    assert _near(out["yaw_rep_end"], 90.0, 15.0)
    assert out["t_rtl_to_270"] is not None and 9.0 <= out["t_rtl_to_270"] <= 12.0
    assert 50.0 <= out["rate_rtl_max"] <= 70.0
    assert _near(out["yaw_end"], out["yaw_arm"], 5.0)  # home's heading (the one at arming)


def test_goto_and_return_turn_toward_the_waypoint_as_px4():
    out = _on_a_fresh_mock(script_heading)
    out.pop("yaw_track")
    print(out)
    check_heading(out)


@px4_tier
def test_px4_goto_and_return_turn_toward_the_waypoint(px4_peer):  # noqa: F811
    _, peer = px4_peer
    out = script_heading(peer)
    out.pop("yaw_track")
    print(out)
    check_heading(out)


def test_heading_smoothing_as_px4s():
    """HeadingSmoothing: the short way round, at most the rate limit, the acceleration limit
    to start, ends on the setpoint at rest; a 90 deg turn at 60 deg/s, 20 deg/s^2 takes
    4.5 s (3 s to 60 deg/s would overshoot: the profile peaks at sqrt(90 * 20) = 42.4 deg/s,
    2 * 42.4 / 20 = 4.24 s)."""
    hs = HeadingSmoothing()
    hs.set_limits(math.radians(60.0), math.radians(20.0))
    hs.reset(math.radians(170.0))
    peak, t, dt = 0.0, 0.0, 0.004
    while t < 10.0:
        hs.update(math.radians(-100.0), dt)  # 170 -> 260 (= -100): +90, across +-180
        peak = max(peak, abs(hs.rate))
        t += dt
        if abs(math.remainder(hs.heading - math.radians(-100.0), 2 * math.pi)) < 1e-3 and abs(hs.rate) < 1e-3:
            break
    assert hs.rate >= 0.0 and math.degrees(peak) == pytest.approx(42.4, abs=0.5)
    assert t == pytest.approx(4.24, abs=0.1)
    hs.reset(0.0)
    for _ in range(2000):
        hs.update(math.radians(179.0), dt)
        assert abs(hs.rate) <= math.radians(60.0) + 1e-9
    assert math.degrees(hs.heading) == pytest.approx(179.0, abs=0.1)
