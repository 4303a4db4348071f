"""Geofence and rally items (MISSION_TYPE_FENCE / RALLY) on the mock as PX4 (issue 14, point 8:
"Geofence upload returns a generic ERROR although the capabilities advertise MISSION_FENCE").

Two scripts (:mod:`_fence_script`, raw pymavlink mission protocol) run against the mock and, in
the px4 tier, genuine PX4 SITL; :data:`PX4_FENCE` and :data:`PX4_RALLY` are what PX4 SITL (main
02e73e3b, SIH, instance 3) answered. MAVSDK v4's native Geofence plugin uploads, downloads and
clears a fence on both.

Before: a fence or rally upload was answered MAV_MISSION_UNSUPPORTED at MISSION_COUNT (no items
were stored; the capabilities then left MISSION_FENCE and MISSION_RALLY out).
"""

from __future__ import annotations

import asyncio
import os

from _fence_script import CIRCLE, POLY, FencePeer, fence_script, rally_script

from _px4 import px4_dir, px4_instance, px4_tier, start_px4  # noqa: F401 (fixtures)

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mock_fcu.fence import FenceTransfer  # noqa: E402
from mock_fcu.testing import free_udp_port, running_mock  # noqa: E402


def _poly_items(frame: int) -> list:
    xs = [(473981920, 85462540), (473981920, 85449340), (473972920, 85449340), (473972920, 85462540)]
    return [(i, frame, 5001, 4.0, x, y, 0.0, 1, 0) for i, (x, y) in enumerate(xs)]


#: genuine PX4 SITL's answers ("ACK", MAV_MISSION_RESULT, mission_type), ("REQ_INT", seq, type)
PX4_FENCE = {
    "clear": (0, 1),
    "download empty": (0, []),
    "upload": [("REQ_INT", i, 1) for i in range(5)] + [("ACK", 0, 1)],
    "download": (5, _poly_items(5) + [(4, 5, 5004, 10.0, 473979220, 85455940, 0.0, 1, 0)]),
    "download float": (5, [(0, 0, 5001, 4.0, 47.3981934, 8.5462542, 0.0, 1, 0),
                           (1, 0, 5001, 4.0, 47.3981934, 8.5449343, 0.0, 1, 0),
                           (2, 0, 5001, 4.0, 47.3972931, 8.5449343, 0.0, 1, 0),
                           (3, 0, 5001, 4.0, 47.3972931, 8.5462542, 0.0, 1, 0),
                           (4, 0, 5004, 10.0, 47.3979225, 8.5455942, 0.0, 1, 0)]),
    "upload float items": [("REQ", i, 1) for i in range(5)] + [("ACK", 0, 1)],
    # float32 latitudes of the float upload, back as int (PX4 keeps them as doubles)
    "download after float": (5, [(0, 5, 5001, 4.0, 473981934, 85462542, 0.0, 1, 0),
                                 (1, 5, 5001, 4.0, 473981934, 85449343, 0.0, 1, 0),
                                 (2, 5, 5001, 4.0, 473972931, 85449343, 0.0, 1, 0),
                                 (3, 5, 5001, 4.0, 473972931, 85462542, 0.0, 1, 0),
                                 (4, 5, 5004, 10.0, 473979225, 85455942, 0.0, 1, 0)]),
    "upload relative frame": [("REQ_INT", i, 1) for i in range(5)] + [("ACK", 0, 1)],
    "download relative": [(0, 5, 5001, 4.0, 473981920, 85462540, 0.0, 1, 0)],  # back in GLOBAL_INT
    "too few vertices": [("REQ_INT", 0, 1), ("ACK", 1, 1)],  # MAV_MISSION_ERROR
    "after a failed upload": 5,  # the previous fence stays
    "local frame": [("REQ_INT", 0, 1), ("ACK", 2, 1)],  # MAV_MISSION_UNSUPPORTED_FRAME
    "unknown command": [("REQ_INT", 0, 1), ("ACK", 3, 1)],  # MAV_MISSION_UNSUPPORTED
    "65 items": [("ACK", 4, 1)],  # MAV_MISSION_NO_SPACE, nothing requested
    "64 items": ("ACK", 0, 1),
    "count 0": [("ACK", 0, 1)],
    "after count 0": 0,
    "clear again": (0, 1),
}


#: genuine PX4 SITL's answers to :func:`_fence_script.rally_script` (rally points keep their
#: relative-altitude frame and autocontinue; the float download left PX4 in float mode, so the
#: next upload was requested with MISSION_REQUEST; no vertex check for rally items; 32 at most;
#: a rally upload while a fence upload waits gets the fence's request again and its item ERROR
#: in the fence's type; a clear meanwhile is ignored)
PX4_RALLY = {
    "clear": (0, 2),
    "upload": [("REQ_INT", 0, 2), ("REQ_INT", 1, 2), ("ACK", 0, 2)],
    "download": (2, [(0, 6, 5100, 0.0, 473979420, 85455940, 15.0, 2, 1),
                     (1, 6, 5100, 0.0, 473977420, 85458940, 20.0, 2, 1)]),
    "download float": (2, [(0, 3, 5100, 0.0, 47.3979416, 8.5455942, 15.0, 2, 1),
                           (1, 3, 5100, 0.0, 47.3977432, 8.5458937, 20.0, 2, 1)]),
    "absolute frame": [("REQ", 0, 2), ("ACK", 0, 2)],
    "download absolute": (1, [(0, 5, 5100, 0.0, 473979420, 85455940, 15.0, 2, 1)]),
    "a fence vertex as rally item": [("REQ_INT", 0, 2), ("REQ_INT", 1, 2), ("ACK", 0, 2)],
    "33 items": [("ACK", 4, 2)],
    "32 items": ("ACK", 0, 2),
    "local frame": [("REQ_INT", 0, 2), ("ACK", 2, 2)],
    "clear again": (0, 2),
    "after clear": 0,
    "rally during a fence upload": [("MISSION_REQUEST_INT", 0, 1), (1, 1)],
    "rally clear during a fence upload": None,
}


def _scripts(port: int, sysid: int) -> tuple:
    """The fence script, then the rally script, from a client listening on ``port``."""
    c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=246, dialect="common")
    try:
        c.wait_heartbeat(timeout=30)
        return fence_script(FencePeer(c, sysid)), rally_script(FencePeer(c, sysid, 2))
    finally:
        c.close()


def test_fence_and_rally_scripts_against_the_mock_as_px4():
    port = free_udp_port()
    with running_mock("--speed", "1", api_port=port, ready_timeout=60.0):
        fence, rally = _scripts(port, 1)
    assert fence == PX4_FENCE
    assert rally == PX4_RALLY


def test_fence_transfer_re_requests_a_lost_item_and_survives_hostile_items():
    f = FenceTransfer()
    src = (255, 190)
    assert f.on_count(src, 2, now=0.0)[0][0] == "MISSION_REQUEST_INT"
    assert f.poll(0.1) == []
    (name, fields), = f.poll(0.3)  # 0.25 s without the item: asked again
    assert (name, fields["seq"]) == ("MISSION_REQUEST_INT", 0)
    assert f.on_count((9, 9), 3, now=0.4)[0][1]["type"] == 1  # another partner while busy: ERROR
    bad = {"seq": 0, "frame": 5, "command": 5001, "param1": float("nan"), "x": 0, "y": 0, "z": 0.0, "mission_type": 1}
    (name, fields), = f.on_item(src, bad, True, now=0.5)
    assert (name, fields["type"]) == ("MISSION_ACK", 1) and f.items == [] and not f.busy
    for p1 in (float("inf"), -1e30, 1e30):
        f.on_count(src, 1, now=1.0)
        f.on_item(src, dict(bad, param1=p1, command=5003), True, now=1.1)
    assert len(f.items) == 1
    f.on_count(src, 1, now=2.0)
    (name, fields), = f.on_item(src, dict(bad, frame=0, param1=4.0, x=float("nan")), False, now=2.1)
    assert fields["type"] == 1 and len(f.items) == 1  # a NaN latitude (float mode) is refused
    f.on_request_list(src, now=3.0)
    (name, fields), = f.on_request(src, 0, True, now=3.1)
    assert name == "MISSION_ITEM_INT" and fields["param1"] == 1e30


async def _mavsdk_geofence(port: int) -> dict:
    from mavsdk.asyncio.plugins.geofence import GeofenceAsync
    from mavsdk.plugins.geofence import Circle, FenceType, GeofenceData, Point, Polygon
    from test_third_party_mavsdk import drone_at

    out: dict = {}
    async with drone_at(port) as d:
        g = GeofenceAsync(d.system)
        try:
            poly = Polygon([Point(lat, lon) for lat, lon in POLY], FenceType.INCLUSION)
            circle = Circle(Point(CIRCLE[0], CIRCLE[1]), CIRCLE[2], FenceType.EXCLUSION)
            out["upload"] = getattr(await g.upload_geofence(GeofenceData([poly], [circle])), "name", None)
            d = await g.download_geofence()
            out["download"] = ([(p.fence_type.name, [(round(q.latitude_deg, 6), round(q.longitude_deg, 6))
                                                     for q in p.points]) for p in d.polygons],
                               [(c.fence_type.name, round(c.point.latitude_deg, 6), round(c.point.longitude_deg, 6),
                                 c.radius) for c in d.circles])
            out["clear"] = getattr(await g.clear_geofence(), "name", None)
            d = await g.download_geofence()
            out["download after clear"] = (len(d.polygons), len(d.circles))
        finally:
            g.destroy()
    return out


#: MAVSDK's view of the fence it uploaded, back from the vehicle
MAVSDK_FENCE = {
    "upload": "SUCCESS", "clear": "SUCCESS", "download after clear": (0, 0),
    "download": ([("INCLUSION", [(round(a, 6), round(b, 6)) for a, b in POLY])],
                 [("EXCLUSION", round(CIRCLE[0], 6), round(CIRCLE[1], 6), CIRCLE[2])]),
}


def test_mavsdk_geofence_upload_against_the_mock():
    """MAVSDK v4's Geofence plugin: upload (a polygon and a circle), download, clear."""
    port = free_udp_port()
    with running_mock("--speed", "1", api_port=port, ready_timeout=60.0):
        out = asyncio.run(asyncio.wait_for(_mavsdk_geofence(port), 60.0))
    assert out == MAVSDK_FENCE


@px4_tier
def test_mavsdk_geofence_upload_against_px4_sitl(px4_dir, px4_instance, tmp_path):  # noqa: F811
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        out = asyncio.run(asyncio.wait_for(_mavsdk_geofence(px4.api_port), 60.0))
    assert out == MAVSDK_FENCE


@px4_tier
def test_fence_and_rally_scripts_against_px4_sitl(px4_dir, px4_instance, tmp_path):  # noqa: F811
    with start_px4(px4_dir, px4_instance, tmp_path) as px4:
        fence, rally = _scripts(px4.api_port, px4.target_system)
    assert fence == PX4_FENCE
    assert rally == PX4_RALLY
