"""The geofence breach script run against the mock and PX4 SITL (tests/test_mock_geofence_breach.py):
an inclusion circle around the home, take off, fly out of it in OFFBOARD (velocity setpoints
north), see what the autopilot does."""

from __future__ import annotations

import math

from _fence_script import FencePeer
from test_third_party import HOLD_MODE, MAV, Timeline, wait_armable

OFFBOARD_MODE = 0x00060000
#: the inclusion circle's radius, m, and the offboard speed north, m/s
RADIUS, SPEED = 12.0, 2.0


def _velocity(tl: Timeline, vn: float) -> None:
    tl.peer.conn.mav.set_position_target_local_ned_send(0, tl.peer.sysid, 1, MAV.MAV_FRAME_LOCAL_NED,
                                                        0b0000110111000111, 0, 0, 0, vn, 0, 0, 0, 0, 0, 0, 0)


def _t_brake(track, t_off: float):
    fast = False
    for r in track:
        if r[0] < t_off:
            continue
        fast = fast or r[4] > SPEED - 0.1
        if fast and r[4] < SPEED - 0.3:
            return r[0] - t_off
    return None


def script_breach(peer) -> dict:
    """Upload a RADIUS m inclusion circle at the home (GF_ACTION default 2 Hold), arm, take off,
    OFFBOARD at SPEED m/s north for up to 20 s (setpoints go on after the breach), then 6 s
    more; the switch to Hold: time, distance from home, the texts, where it stopped."""
    tl = Timeline(peer)
    wait_armable(tl)
    tl.pump(1.0)
    g = tl.gpi
    lat, lon = g.lat / 1e7, g.lon / 1e7
    fp = FencePeer(peer.conn, peer.sysid)
    up = fp.upload([dict(frame=MAV.MAV_FRAME_GLOBAL_INT, command=MAV.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                         param1=RADIUS, x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=0.0)])
    tl.pump(1.0)
    assert tl.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    home = tl.track[-1][1:4]
    t_tko = tl.t
    assert tl.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    assert tl.pump(30.0, lambda s: s.mode == HOLD_MODE and s.track[-1][3] < home[2] - 1.5), "takeoff"
    tl.pump(2.0)
    for _ in range(20):
        _velocity(tl, 0.0)
        tl.pump(0.05)
    assert tl.command(MAV.MAV_CMD_DO_SET_MODE, 1, 6, 0) == MAV.MAV_RESULT_ACCEPTED
    t0 = tl.t
    n0 = len(tl.events)
    while tl.t < t0 + 20.0 and not (tl.mode != OFFBOARD_MODE and tl.t > t0 + 1.0):
        _velocity(tl, SPEED)
        tl.pump(0.05)
    t_end = tl.t + 6.0
    while tl.t < t_end:
        _velocity(tl, SPEED)
        tl.pump(0.05)

    def north(t):
        return min(tl.track, key=lambda r: abs(r[0] - t))[1] - home[0]
    off = tl.first("mode", lambda e: e[2] == OFFBOARD_MODE, after=t_tko)
    hold = tl.first("mode", lambda e: e[2] == HOLD_MODE, after=t0)
    t_off = off[0] if off is not None else t0
    out = {
        "upload": up[-1],
        "modes": [e[2] for e in tl.events[n0:] if e[1] == "mode"],
        "t_hold": None if hold is None else hold[0] - t_off,
        "north_at_hold": None if hold is None else north(hold[0]),
        "north_end": tl.track[-1][1] - home[0],
        "north_max": max(r[1] for r in tl.track) - home[0],
        # the braking starts: north speed below SPEED - 0.3 m/s after it was reached
        "t_brake": _t_brake(tl.track, t_off),
        # the crossing of the circle (its centre: the GPS position before arming ~ the home)
        "t_cross": next((r[0] - t_off for r in tl.track if r[0] >= t_off and r[1] - home[0] >= RADIUS), None),
        "speed_end": math.hypot(*tl.track[-1][4:6]),
        "texts": [(e[2], e[3]) for e in tl.events[n0:] if e[1] == "text"],
        "system_status": None if tl.hb is None else tl.hb.system_status,
    }
    assert tl.command(MAV.MAV_CMD_NAV_LAND) is not None
    tl.pump(25.0, lambda s: not s.armed)
    return out
