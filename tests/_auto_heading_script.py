"""The auto modes' heading script run against the mock and PX4 SITL (tests/test_mock_auto_heading.py):
take off, DO_REPOSITION 20 m east (no yaw given), then Return; the heading over time."""

from __future__ import annotations

import math

from test_third_party import HOLD_MODE, MAV, Timeline, _param_set, wait_armable

#: the goto: m east of the takeoff point, at the takeoff height
EAST = 20.0


def _deg(a: float) -> float:
    return math.degrees(a) % 360.0


def script_heading(peer) -> dict:
    """Arm, take off (MIS_TAKEOFF_ALT), 2 s of Hold, DO_REPOSITION EAST m east (param4 NaN:
    PX4 turns toward it, MPC_YAW_MODE 0), until there and slow, then Return (RTL_RETURN_ALT 10)
    until disarmed. Headings (deg 0-360) at the events and the largest yaw rate of the turns."""
    tl = Timeline(peer)
    wait_armable(tl)
    _param_set(tl, "RTL_RETURN_ALT", 10.0, MAV.MAV_PARAM_TYPE_REAL32)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    home = tl.track[-1][1:4]
    yaw0 = tl.att[-1][3]
    assert tl.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    assert tl.pump(30.0, lambda s: s.mode == HOLD_MODE and s.track[-1][3] < home[2] - 1.5), "takeoff"
    tl.pump(3.0)
    yaw_hold = tl.att[-1][3]
    g = tl.gpi
    lat = g.lat / 1e7
    lon = g.lon / 1e7 + EAST / (111_195.0 * math.cos(math.radians(lat)))
    t_rep = tl.t
    assert tl.command(MAV.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, lat, lon, g.alt / 1000.0) == 0
    assert tl.pump(40.0, lambda s: abs(s.track[-1][2] - home[1] - EAST) < 0.6
                   and math.hypot(*s.track[-1][4:6]) < 0.3), "reposition"
    tl.pump(1.0)
    t_rtl = tl.t
    assert tl.command(MAV.MAV_CMD_NAV_RETURN_TO_LAUNCH) == MAV.MAV_RESULT_ACCEPTED
    tl.pump(90.0, lambda s: s.hb is not None and not s.armed)

    def rate(t0, t1):
        a = [r for r in tl.att if t0 <= r[0] <= t1]
        return max((abs(math.remainder(b[3] - c[3], 2 * math.pi)) / (b[0] - c[0])
                    for c, b in zip(a, a[1:]) if b[0] - c[0] > 1e-3), default=0.0)

    def yaw_at(t):
        return _deg(min(tl.att, key=lambda r: abs(r[0] - t))[3])

    def first_within(t0, t1, target, tol=5.0):
        return next((r[0] - t0 for r in tl.att if t0 <= r[0] <= t1
                     and abs(math.remainder(math.radians(_deg(r[3]) - target), 2 * math.pi)) < math.radians(tol)),
                    None)
    t_end = tl.t
    return {
        "yaw_arm": _deg(yaw0), "yaw_hold": _deg(yaw_hold),
        "yaw_rep_1s": yaw_at(t_rep + 1.0), "yaw_rep_3s": yaw_at(t_rep + 3.0),
        "yaw_rep_end": yaw_at(t_rtl), "t_rep_to_90": first_within(t_rep, t_rtl, 90.0),
        "rate_rep_max": math.degrees(rate(t_rep, t_rtl)),
        "t_rtl_to_270": first_within(t_rtl, t_end, 270.0),
        "yaw_rtl_min_max": (min(_deg(r[3]) for r in tl.att if r[0] >= t_rtl),
                            max(_deg(r[3]) for r in tl.att if r[0] >= t_rtl)),
        "rate_rtl_max": math.degrees(rate(t_rtl, t_end)),
        "yaw_end": _deg(tl.att[-1][3]),
        "t_rep": t_rep, "t_rtl": t_rtl,
        "yaw_track": [(round(r[0] - t_rep, 2), round(_deg(r[3]), 1)) for r in tl.att[::25] if r[0] >= t_rep],
    }
