"""The geofence breach action (GF_ACTION) on the mock as on PX4 SITL (issue 14; docs/px4_sitl.md
item 39): an inclusion circle of 12 m around the home uploaded, take off, OFFBOARD at 2 m/s
north (tests/_geofence_breach_script.py).

Genuine PX4 SITL SIH (main 02e73e3b, GPS estimator, instance 7, six runs, under load): Hold
(GF_ACTION 2) in the 1 Hz heartbeat 6.0-8.0 s after OFFBOARD's, 0.3-1.1 s after the crossing
of the circle; the braking (north speed 0.3 m/s below 2) 0.74-0.90 s after the crossing (the
four runs that measured it), at most 14.02-14.45 m north, back to 11.9-12.9 m 6 s later (the
breach point, where the navigator's reposition put the Hold); the setpoints that go on do not
bring OFFBOARD back; system_status CRITICAL; the texts "Geofence: approaching or outside
geofence" and "Failsafe activated" are events on PX4 main (console), no STATUSTEXT. The mock:
Hold seen 1.07 s and braking 0.47 s after the crossing, at most 13.54 m, back to 12.21 m, the
two texts as STATUSTEXT. Before this the mock flew on out of the fence in OFFBOARD (the mock
test failed on modes == [OFFBOARD]).
"""

from __future__ import annotations

import math

import pytest
from _geofence_breach_script import OFFBOARD_MODE, RADIUS, script_breach
from test_px4_third_party import px4_peer  # noqa: F401 (fixture: SIH's GPS estimator)
from test_third_party import HOLD_MODE, _on_a_fresh_mock

from mock_fcu.fence import CIRCLE_INCLUSION, POLY_EXCLUSION, POLY_INCLUSION, FencePoint
from mock_fcu.geofence import GeofenceCheck, inside_polygon
from mock_fcu.px4_autopilot import GeoReference

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)


def check_breach(out: dict) -> None:
    """PX4 SITL's numbers (module docstring), with wide margins: the switch within 1.2 s of the
    crossing (check every 0.2 s + the 1 Hz heartbeat), the braking within 1 s of the crossing at
    2 m/s, the stop point within 3 m beyond the fence, back near the breach point."""
    assert out["upload"] == ("ACK", 0, 1)
    assert out["modes"] == [OFFBOARD_MODE, HOLD_MODE], [hex(m) for m in out["modes"]]
    # PX4 SITL: the braking (speed 0.3 m/s down) 0.80 s after the crossing
    assert out["t_cross"] is not None and out["t_brake"] is not None
    assert 0.2 <= out["t_brake"] - out["t_cross"] <= 1.5
    # the Hold in the 1 Hz heartbeat (PX4 SITL 0.3-1.1 s after the crossing; it may come before
    # the braking criterion is met)
    assert out["t_hold"] is not None and 0.0 <= out["t_hold"] - out["t_cross"] <= 2.0
    assert RADIUS <= out["north_max"] <= RADIUS + 3.0
    assert RADIUS - 1.5 <= out["north_end"] <= RADIUS + 1.5
    assert out["system_status"] == 5  # MAV_STATE_CRITICAL: armed in a failsafe


def test_offboard_out_of_an_inclusion_circle_holds_as_px4():
    out = _on_a_fresh_mock(script_breach)
    print(out)
    check_breach(out)
    texts = [t for _, t in out["texts"]]
    assert texts.count("Geofence: approaching or outside geofence") == 1
    assert texts.count("Failsafe activated") == 1


@px4_tier
def test_px4_offboard_out_of_an_inclusion_circle_holds(px4_peer):  # noqa: F811
    _, peer = px4_peer
    out = script_breach(peer)
    print(out)
    check_breach(out)


def test_geofence_check_as_px4s_geofence_cpp():
    """Polygons (PNPOLY on lat / lon), circles, exclusions, GF_MAX_HOR_DIST / GF_MAX_VER_DIST;
    hostile positions pass (no breach), as PX4 checks no invalid position."""
    geo = GeoReference()
    g = GeofenceCheck(geo.to_local)
    P = {"GF_MAX_HOR_DIST": 0.0, "GF_MAX_VER_DIST": 0.0}

    def at(items, x, y, z=-5.0, params=P, home=(0.0, 0.0, 0.0)):
        finite = math.isfinite(x) and math.isfinite(y)
        lat, lon, _ = geo.to_global(x, y, z) if finite else (math.nan, math.nan, 0.0)
        return g.check(items, params, x, y, z, lat, lon, home)

    square = [FencePoint(POLY_INCLUSION, *geo.to_global(n, e, 0.0)[:2], 0.0, vertex_count=4)
              for n, e in ((20, 20), (20, -20), (-20, -20), (-20, 20))]
    assert not at(square, 19.0, 0.0).any and at(square, 21.0, 0.0) == (False, False, True)
    assert inside_polygon(square, geo.lat, geo.lon)
    hole = [FencePoint(POLY_EXCLUSION, p.lat, p.lon, 0.0, vertex_count=4) for p in square]
    assert at(hole, 0.0, 0.0).any and not at(hole, 25.0, 0.0).any
    circle = [FencePoint(CIRCLE_INCLUSION, *geo.to_global(10.0, 0.0, 0.0)[:2], 0.0, radius=5.0)]
    assert not at(circle, 14.9, 0.0).any and at(circle, 15.1, 0.0).any and at(circle, 10.0, 5.1).any
    assert not at([], 1e5, 1e5).any  # an empty fence accepts every point
    lim = {"GF_MAX_HOR_DIST": 30.0, "GF_MAX_VER_DIST": 10.0}
    assert at([], 29.0, 0.0, -9.0, lim) == (False, False, False)
    assert at([], 30.0, 0.0, -10.0, lim) == (True, True, False)
    assert at([], 30.0, 0.0, -10.0, lim, home=None) == (False, False, False)  # no home: not checked
    for bad in (math.nan, math.inf, -math.inf):
        assert not at(square, bad, 0.0).any and not at([], 0.0, bad, -1.0, lim).any


@pytest.mark.parametrize("action, modes", [(0, []), (1, []), (2, ["hold"]), (3, ["rtl"]),
                                           (4, ["term"]), (5, ["land"])])
def test_commander_takes_gf_action_as_px4s_failsafe(action, modes):
    """Failsafe::fromGfActParam: 0 None, 1 Warning (the text only), 2 Hold, 3 Return and 5 Land
    after COM_FAIL_ACT_T s of Hold, 4 Terminate; held until a mode change (not Terminate)."""
    from mock_fcu.params import ParamStore, default_param_defs
    from mock_fcu.vehicle_fsm import Commander, NavState
    from offboard.vehicles.airframe import load_airframe

    names = {NavState.AUTO_LOITER: "hold", NavState.AUTO_RTL: "rtl", NavState.TERMINATION: "term",
             NavState.AUTO_LAND: "land"}
    P = ParamStore(default_param_defs(load_airframe(None)), {"GF_ACTION": action})
    c = Commander(P)
    assert c.arm(0.0) == 0
    c.update(0.1, False, False)
    c.pop_events(), c.pop_statustexts()
    seen = []
    for k in range(40):  # 8 s of checks, the breach from 1 s on
        t = 0.3 + 0.2 * k
        c.set_geofence_breached(t, t >= 1.0)
        c.update(t, False, False)
        ev = [e for e in c.pop_events() if e.kind == "mode"]
        seen += [names.get(e.data[1], "other") for e in ev]
        if ev and action in (3, 5):  # (from Hold: the delayed Hold is no mode change)
            assert ev[0].t >= 1.0 + 5.0 - 0.2 - 1e-9
    texts = [s for _, s in c.pop_statustexts()]
    if action == 2:  # (in Hold already: the failsafe keeps it)
        modes = []
    assert seen == modes
    assert texts.count("Geofence: approaching or outside geofence") == (action != 0)
    assert c.failsafe == (action >= 2)
    if action in (3, 5):
        assert "Failsafe activated: entering Hold for 5 seconds" in texts
    if action in (2, 3, 5):  # a mode change takes over; the still-breached fence does not re-trigger
        assert c.set_mode(9.0, 1, 4, 6) == 0 and c.nav_state == NavState.AUTO_LAND
        c.set_geofence_breached(9.2, True)
        c.update(9.2, False, False)
        assert not c.failsafe
