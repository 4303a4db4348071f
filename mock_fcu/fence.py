"""Geofence items (MISSION_TYPE_FENCE) over the mission protocol, as PX4's mission manager
stores and returns them.

A pure protocol class: :class:`FenceTransfer` takes the decoded fields of MISSION_COUNT,
MISSION_ITEM(_INT), MISSION_REQUEST_LIST, MISSION_REQUEST(_INT), MISSION_ACK and
MISSION_CLEAR_ALL (mission_type FENCE) and returns the replies as ``(message name, fields)``;
the mock's server encodes them. Behaviour follows PX4 ``src/modules/mavlink/mavlink_mission.cpp``
(main 02e73e3b), as measured on PX4 SITL (tests/test_mock_fence.py):

- upload: MISSION_COUNT above 64 items (``DM_KEY_FENCE_POINTS_MAX``) is NO_SPACE, 0 clears
  the fence (ACCEPTED); otherwise the items are requested one by one, with MISSION_REQUEST_INT
  in int mode (the default, and after any *_INT message) or MISSION_REQUEST in float mode
  (after MISSION_ITEM / MISSION_REQUEST), re-requested every 0.25 s while one is missing; the
  last item is answered ACCEPTED and the new fence replaces the old one. An item in a frame
  other than GLOBAL(_INT) / GLOBAL_RELATIVE_ALT(_INT) is UNSUPPORTED_FRAME, an unknown command
  UNSUPPORTED, a polygon vertex with a vertex count below 3 ERROR; a failed upload keeps the
  previous fence;
- download: MISSION_COUNT with the stored count, then each item as PX4 stores a fence point
  (command, latitude / longitude, altitude, vertex count or radius in param1), in frame
  GLOBAL_INT (int mode) or GLOBAL (float mode) whatever frame it was uploaded in,
  autocontinue 0; a request out of order ends the transfer with ERROR; 5 s without a request
  ends it silently;
- MISSION_CLEAR_ALL: the fence is emptied, ACCEPTED (ignored while a transfer runs).

Difference: an item with a non-finite latitude, longitude or altitude is refused with ERROR
(PX4 stores it).

The mock stores the fence; it does not act on a breach (PX4's navigator does, per GF_ACTION).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["FencePoint", "FenceTransfer", "MAX_FENCE_ITEMS"]

#: fence items PX4's dataman holds (DM_KEY_FENCE_POINTS_MAX)
MAX_FENCE_ITEMS = 64
#: seconds between re-requests of a missing item; without a message, end of a download
RETRY_TIMEOUT, PROTOCOL_TIMEOUT = 0.25, 5.0

MISSION_TYPE_FENCE = 1
# MAV_MISSION_RESULT
ACCEPTED, ERROR, UNSUPPORTED_FRAME, UNSUPPORTED, NO_SPACE = 0, 1, 2, 3, 4
# MAV_FRAME
GLOBAL, GLOBAL_RELATIVE_ALT, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT = 0, 3, 5, 6
# MAV_CMD
FENCE_RETURN_POINT, POLY_INCLUSION, POLY_EXCLUSION, CIRCLE_INCLUSION, CIRCLE_EXCLUSION = 5000, 5001, 5002, 5003, 5004
#: the commands PX4's parse_mavlink_mission_item knows in a global frame (others: UNSUPPORTED)
_KNOWN_GLOBAL = frozenset((16, 17, 19, 21, 22, 31, 80, 201, 195, 84, 85, 4501, 5000, 5001, 5002, 5003, 5004,
                           5100, 400, 212))


@dataclass(frozen=True)
class FencePoint:
    """One stored fence item (PX4's mission_fence_point_s): MAV_CMD, deg, deg, m, and the
    vertex count (polygons) or radius in m (circles)."""

    command: int
    lat: float
    lon: float
    alt: float
    vertex_count: int = 0
    radius: float = 0.0

    @property
    def param1(self) -> float:
        return float(self.vertex_count) if self.command in (POLY_INCLUSION, POLY_EXCLUSION) else float(self.radius)


class FenceTransfer:
    """PX4's mission manager for the FENCE mission type (one per vehicle)."""

    def __init__(self):
        self.items: list[FencePoint] = []
        self._state = "idle"  # "idle", "getlist", "sendlist"
        self._int_mode = True
        self._partner: tuple[int, int] | None = None
        self._seq = 0
        self._count = 0
        self._incoming: list[FencePoint] = []
        self._last_recv = 0.0
        self._last_sent = 0.0

    @property
    def busy(self) -> bool:
        return self._state != "idle"

    # ------------------------------------------------------------------ upload
    def on_count(self, src: tuple[int, int], count: int, now: float) -> list:
        """MISSION_COUNT (mission_type FENCE) from ``src`` = (sysid, compid)."""
        if self._state == "getlist":
            self._last_recv = now
            if src != self._partner or self._seq != 0:
                return [self._ack(src, ERROR)]
            return [self._request(now)]  # our first request was lost: again
        if self._state != "idle":
            return [self._ack(src, ERROR)]
        self._last_recv = now
        self._partner = src
        if count > MAX_FENCE_ITEMS:
            return [self._ack(src, NO_SPACE)]
        if count <= 0:
            self.items = []
            return [self._ack(src, ACCEPTED)]
        self._state, self._seq, self._count, self._incoming = "getlist", 0, int(count), []
        return [self._request(now)]

    def on_item(self, src: tuple[int, int], fields: dict, is_int: bool, now: float) -> list:
        """MISSION_ITEM / MISSION_ITEM_INT (pymavlink field names)."""
        self._int_mode = is_int
        if src != self._partner:
            return []
        if int(fields.get("mission_type", 0)) != MISSION_TYPE_FENCE:
            return [self._ack(src, ERROR)]
        seq = int(fields["seq"])
        if self._state == "idle":
            return [self._ack(src, ACCEPTED if self._seq == seq + 1 else ERROR)]
        if self._state != "getlist":
            return [self._ack(src, ERROR)]
        self._last_recv = now
        if seq != self._seq:
            return []  # not the item we asked for: ignored
        point, result = self._parse(fields, is_int)
        if point is None:
            self._state = "idle"
            return [self._ack(src, result)]
        self._incoming.append(point)
        self._seq = seq + 1
        if self._seq == self._count:
            self.items = self._incoming
            self._state = "idle"
            return [self._ack(src, ACCEPTED)]
        return [self._request(now)]

    def _parse(self, f: dict, is_int: bool) -> tuple[FencePoint | None, int]:
        frame, command = int(f["frame"]), int(f["command"])
        int_frames = (GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT)
        if frame not in (GLOBAL, GLOBAL_RELATIVE_ALT) and not (is_int and frame in int_frames):
            return None, UNSUPPORTED_FRAME
        if command not in _KNOWN_GLOBAL:
            return None, UNSUPPORTED
        lat = float(f["x"]) * 1e-7 if is_int else float(f["x"])
        lon = float(f["y"]) * 1e-7 if is_int else float(f["y"])
        p1, alt = float(f["param1"]), float(f["z"])
        if not all(math.isfinite(v) for v in (lat, lon, alt)):
            return None, ERROR  # not PX4 (it stores NaN): a non-finite point is refused
        if command in (POLY_INCLUSION, POLY_EXCLUSION):
            vc = int(p1 + 0.5) & 0xFFFF if math.isfinite(p1) and p1 > -0.5 else 0  # (uint16_t)(param1 + 0.5f)
            if vc < 3:
                return None, ERROR  # "Fence: too few vertices"
            return FencePoint(command, lat, lon, alt, vertex_count=vc), ACCEPTED
        return FencePoint(command, lat, lon, alt, radius=p1), ACCEPTED

    # ------------------------------------------------------------------ download
    def on_request_list(self, src: tuple[int, int], now: float) -> list:
        """MISSION_REQUEST_LIST (mission_type FENCE)."""
        if self._state == "sendlist" and self._seq == len(self.items):
            self._state = "idle"  # everything was sent; the ACK got lost
        if self._state == "idle" or (self._state == "sendlist" and src == self._partner):
            self._state, self._seq, self._partner, self._last_recv = "sendlist", 0, src, now
            return [("MISSION_COUNT", {"target_system": src[0], "target_component": src[1],
                                       "count": len(self.items), "mission_type": MISSION_TYPE_FENCE})]
        return []

    def on_request(self, src: tuple[int, int], seq: int, is_int: bool, now: float) -> list:
        """MISSION_REQUEST / MISSION_REQUEST_INT (mission_type FENCE)."""
        self._int_mode = is_int
        if src != self._partner or self._state != "sendlist":
            return []
        self._last_recv = now
        if seq == self._seq and self._seq < len(self.items):
            self._seq += 1
        elif seq != self._seq - 1:
            self._state = "idle"
            return [self._ack(src, ERROR)]
        if not 0 <= seq < len(self.items):
            self._state = "idle"
            return [self._ack(src, ERROR)]
        p = self.items[seq]
        x, y = (int(round(p.lat * 1e7)), int(round(p.lon * 1e7))) if is_int else (p.lat, p.lon)
        name = "MISSION_ITEM_INT" if is_int else "MISSION_ITEM"
        return [(name, {"target_system": src[0], "target_component": src[1], "seq": seq,
                        "frame": GLOBAL_INT if is_int else GLOBAL, "command": p.command, "current": 0,
                        "autocontinue": 0, "param1": p.param1, "param2": 0.0, "param3": 0.0, "param4": 0.0,
                        "x": x, "y": y, "z": p.alt, "mission_type": MISSION_TYPE_FENCE})]

    def on_ack(self, src: tuple[int, int]) -> None:
        """MISSION_ACK from the partner: a download is over."""
        if self._state == "sendlist" and src == self._partner:
            self._state = "idle"

    def on_clear_all(self, src: tuple[int, int]) -> list:
        """MISSION_CLEAR_ALL (mission_type FENCE)."""
        if self._state != "idle":
            return []
        self.items = []
        return [self._ack(src, ACCEPTED)]

    # ------------------------------------------------------------------ time
    def poll(self, now: float) -> list:
        """Re-request a missing item every 0.25 s while uploading (PX4 never gives up then); end
        a download 5 s after the last request."""
        if self._state == "getlist" and now - self._last_sent > RETRY_TIMEOUT:
            return [self._request(now)]
        if self._state == "sendlist" and now - self._last_recv > PROTOCOL_TIMEOUT:
            self._state = "idle"
        return []

    # ------------------------------------------------------------------ replies
    def _request(self, now: float):
        self._last_sent = now
        assert self._partner is not None
        return ("MISSION_REQUEST_INT" if self._int_mode else "MISSION_REQUEST",
                {"target_system": self._partner[0], "target_component": self._partner[1], "seq": self._seq,
                 "mission_type": MISSION_TYPE_FENCE})

    @staticmethod
    def _ack(dst: tuple[int, int], result: int):
        return ("MISSION_ACK", {"target_system": dst[0], "target_component": dst[1], "type": result,
                                "mission_type": MISSION_TYPE_FENCE})
