"""The geofence (MISSION_TYPE_FENCE) script run against the mock and PX4 SITL (tests/test_mock_fence.py)."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

MAV = mavutil.mavlink
FENCE = MAV.MAV_MISSION_TYPE_FENCE
HOME = (47.397742, 8.545594)
#: a 4-vertex inclusion polygon around the home (~+-50 m) and a 10 m exclusion circle 20 m north
POLY = [(HOME[0] + dn * 4.5e-4, HOME[1] + de * 6.6e-4) for dn, de in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
CIRCLE = (HOME[0] + 1.8e-4, HOME[1], 10.0)


def _items(poly=POLY, circle=CIRCLE, vertex_count=None, frame=MAV.MAV_FRAME_GLOBAL_INT, command=None) -> list:
    out = []
    for lat, lon in poly:
        out.append(dict(frame=frame, command=command or MAV.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                        param1=float(vertex_count if vertex_count is not None else len(poly)),
                        x=int(round(lat * 1e7)), y=int(round(lon * 1e7)), z=0.0))
    if circle is not None:
        out.append(dict(frame=frame, command=MAV.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, param1=circle[2],
                        x=int(round(circle[0] * 1e7)), y=int(round(circle[1] * 1e7)), z=0.0))
    return out


class FencePeer:
    """The mission protocol for one mission type (default FENCE) towards ``sysid``."""

    def __init__(self, conn, sysid: int, mission_type: int = FENCE):
        self.conn, self.sysid, self.mt = conn, sysid, mission_type

    def drain(self):
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def next(self, types, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(type=types, blocking=True, timeout=0.05)
            if m is not None and m.get_srcSystem() == self.sysid:
                return m
        return None

    def upload(self, items: list, use_int: bool = True) -> list:
        """MISSION_COUNT, answer every request; the vehicle's messages as
        ("REQ_INT"/"REQ", seq) and ("ACK", type)."""
        self.drain()
        self.conn.mav.mission_count_send(self.sysid, 1, len(items), self.mt)
        log = []
        for _ in range(2 * len(items) + 6):
            m = self.next(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
            if m is None:
                log.append(("NONE",))
                break
            if m.get_type() == "MISSION_ACK":
                log.append(("ACK", m.type, m.mission_type))
                break
            entry = ("REQ_INT" if m.get_type() == "MISSION_REQUEST_INT" else "REQ", m.seq, m.mission_type)
            if not log or log[-1] != entry:  # (not a re-request: 0.25 s without the item, under load)
                log.append(entry)
            it = items[m.seq]
            if use_int:
                self.conn.mav.mission_item_int_send(self.sysid, 1, m.seq, it["frame"], it["command"], 0, 1,
                                                    it["param1"], 0, 0, 0, it["x"], it["y"], it["z"], self.mt)
            else:
                self.conn.mav.mission_item_send(self.sysid, 1, m.seq, it["frame"], it["command"], 0, 1,
                                                it["param1"], 0, 0, 0, it["x"] * 1e-7, it["y"] * 1e-7, it["z"], self.mt)
        return log

    def download(self, use_int: bool = True) -> tuple:
        """MISSION_REQUEST_LIST (FENCE), each item; (count, [(frame, command, param1, x, y, z, type)])."""
        self.drain()
        self.conn.mav.mission_request_list_send(self.sysid, 1, self.mt)
        c = self.next(["MISSION_COUNT"])
        if c is None:
            return None, []
        items = []
        for seq in range(c.count):
            if use_int:
                self.conn.mav.mission_request_int_send(self.sysid, 1, seq, self.mt)
                m = self.next(["MISSION_ITEM_INT"])
            else:
                self.conn.mav.mission_request_send(self.sysid, 1, seq, self.mt)
                m = self.next(["MISSION_ITEM"])
            if m is None:
                items.append(None)
                continue
            items.append((m.seq, m.frame, m.command, round(m.param1, 3), m.x if use_int else round(m.x, 7),
                          m.y if use_int else round(m.y, 7), round(m.z, 3), m.mission_type, m.autocontinue))
        self.conn.mav.mission_ack_send(self.sysid, 1, MAV.MAV_MISSION_ACCEPTED, self.mt)
        return c.count, items

    def clear(self) -> list:
        self.drain()
        self.conn.mav.mission_clear_all_send(self.sysid, 1, self.mt)
        m = self.next(["MISSION_ACK"])
        return None if m is None else (m.type, m.mission_type)


def fence_script(peer: FencePeer) -> dict:
    out: dict = {}
    out["clear"] = peer.clear()
    out["download empty"] = peer.download()
    out["upload"] = peer.upload(_items())
    out["download"] = peer.download()
    out["download float"] = peer.download(use_int=False)
    out["upload float items"] = peer.upload(_items(frame=MAV.MAV_FRAME_GLOBAL), use_int=False)
    out["download after float"] = peer.download()
    out["upload relative frame"] = peer.upload(_items(frame=MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
    out["download relative"] = peer.download()[1][:1]
    out["too few vertices"] = peer.upload(_items(poly=POLY[:2], circle=None))
    out["after a failed upload"] = peer.download()[0]
    out["local frame"] = peer.upload(_items(frame=MAV.MAV_FRAME_LOCAL_NED, circle=None))
    out["unknown command"] = peer.upload(_items(command=31999, circle=None))
    out["65 items"] = peer.upload([_items()[0]] * 65)[:2]
    out["64 items"] = peer.upload(_items(poly=[POLY[0]] * 64, circle=None))[-1]
    out["count 0"] = peer.upload([])
    out["after count 0"] = peer.download()[0]
    out["clear again"] = peer.clear()
    return out


RALLY_POINTS = [(HOME[0] + 2e-4, HOME[1], 15.0), (HOME[0], HOME[1] + 3e-4, 20.0)]


def rally_script(peer: FencePeer) -> dict:
    """Rally points (MISSION_TYPE_RALLY): relative-altitude upload, download, limits, clear."""
    rel = MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    pts = [dict(frame=rel, command=MAV.MAV_CMD_NAV_RALLY_POINT, param1=0.0, x=int(round(a * 1e7)),
                y=int(round(b * 1e7)), z=z) for a, b, z in RALLY_POINTS]
    out: dict = {}
    out["clear"] = peer.clear()
    out["upload"] = peer.upload(pts)
    out["download"] = peer.download()
    out["download float"] = peer.download(use_int=False)
    out["absolute frame"] = peer.upload([dict(pts[0], frame=MAV.MAV_FRAME_GLOBAL_INT)])
    out["download absolute"] = peer.download()
    out["a fence vertex as rally item"] = peer.upload(_items(poly=POLY[:2], circle=None))
    out["33 items"] = peer.upload([pts[0]] * 33)[:2]
    out["32 items"] = peer.upload([pts[0]] * 32)[-1]
    out["local frame"] = peer.upload([dict(pts[0], frame=MAV.MAV_FRAME_LOCAL_NED)])
    out["clear again"] = peer.clear()
    out["after clear"] = peer.download()[0]
    # a fence upload left waiting for its first item (one mission manager for every type):
    # a rally MISSION_COUNT, one rally item; the replies, each kind once (the waiting upload is
    # re-requested every 0.25 s: how many requests come is timing)
    peer.conn.mav.mission_count_send(peer.sysid, 1, 2, FENCE)
    time.sleep(0.1)
    peer.drain()
    peer.conn.mav.mission_count_send(peer.sysid, 1, 1, peer.mt)
    first = peer.next(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"])
    it = pts[0]
    peer.conn.mav.mission_item_int_send(peer.sysid, 1, 0, it["frame"], it["command"], 0, 1, it["param1"], 0, 0, 0,
                                        it["x"], it["y"], it["z"], peer.mt)
    ack = peer.next(["MISSION_ACK"])
    out["rally during a fence upload"] = [(first.get_type(), first.seq, first.mission_type) if first else None,
                                          (ack.type, ack.mission_type) if ack else None]
    time.sleep(0.3)
    out["rally clear during a fence upload"] = peer.clear()
    return out
