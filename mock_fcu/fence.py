"""Geofence and rally items (MISSION_TYPE_FENCE / RALLY) over the mission protocol, as PX4's
mission manager stores and returns them.

A pure protocol class: :class:`FenceTransfer` takes the decoded fields of MISSION_COUNT,
MISSION_ITEM(_INT), MISSION_REQUEST_LIST, MISSION_REQUEST(_INT), MISSION_ACK and
MISSION_CLEAR_ALL (mission_type FENCE or RALLY) and returns the replies as ``(message name,
fields)``; the mock's server encodes them. Like PX4's one MavlinkMissionManager it runs one
transfer at a time for both types and shares the int / float mode between them. Behaviour
follows PX4 ``src/modules/mavlink/mavlink_mission.cpp``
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
- MISSION_CLEAR_ALL: the fence is emptied, ACCEPTED (ignored while a transfer runs);
- rally points: at most 32 (``DM_KEY_SAFE_POINTS_MAX``), no vertex check, stored as whole
  mission items, so a download keeps the relative-altitude frame and autocontinue;
- while an upload waits for its first item, a MISSION_COUNT of any type gets that request
  again; an item of the other type is ERROR (in the transfer's type) and the upload goes on.

Difference: an item with a non-finite latitude, longitude or altitude is refused with ERROR
(PX4 stores it).

The mock's navigator acts on a breach as PX4's (per GF_ACTION): :mod:`mock_fcu.geofence`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["FencePoint", "FenceTransfer", "MAX_ITEMS"]

MISSION_TYPE_FENCE, MISSION_TYPE_RALLY = 1, 2
#: items PX4's dataman holds per type (DM_KEY_FENCE_POINTS_MAX, DM_KEY_SAFE_POINTS_MAX)
MAX_ITEMS = {MISSION_TYPE_FENCE: 64, MISSION_TYPE_RALLY: 32}
#: seconds between re-requests of a missing item; without a message, end of a download
RETRY_TIMEOUT, PROTOCOL_TIMEOUT = 0.25, 5.0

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
    """One stored item (PX4's mission_fence_point_s, or the mission_item_s of a rally point):
    MAV_CMD, deg, deg, m, the vertex count (polygons) or radius in m (circles); a rally point
    also keeps its relative-altitude flag and autocontinue."""

    command: int
    lat: float
    lon: float
    alt: float
    vertex_count: int = 0
    radius: float = 0.0
    relative: bool = False
    autocontinue: int = 0

    @property
    def param1(self) -> float:
        if self.command in (POLY_INCLUSION, POLY_EXCLUSION):
            return float(self.vertex_count)
        return float(self.radius) if self.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION) else 0.0


class FenceTransfer:
    """PX4's mission manager for the FENCE and RALLY mission types (one per vehicle)."""

    def __init__(self):
        #: the stored items by mission type
        self.stored: dict[int, list[FencePoint]] = {MISSION_TYPE_FENCE: [], MISSION_TYPE_RALLY: []}
        self._type = MISSION_TYPE_FENCE  # the type of the current / last transfer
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

    @property
    def items(self) -> list[FencePoint]:
        """The stored fence."""
        return self.stored[MISSION_TYPE_FENCE]

    # ------------------------------------------------------------------ upload
    def on_count(self, src: tuple[int, int], count: int, now: float, mission_type: int = MISSION_TYPE_FENCE) -> list:
        """MISSION_COUNT (mission_type FENCE or RALLY) from ``src`` = (sysid, compid)."""
        if self._state == "getlist":
            self._last_recv = now
            if src != self._partner or self._seq != 0:
                return [self._ack(src, ERROR)]
            return [self._request(now)]  # our first request was lost: again
        if self._state != "idle":
            return [self._ack(src, ERROR)]
        self._last_recv = now
        self._partner, self._type = src, mission_type
        if count > MAX_ITEMS[mission_type]:
            return [self._ack(src, NO_SPACE)]
        if count <= 0:
            self.stored[mission_type] = []
            return [self._ack(src, ACCEPTED)]
        self._state, self._seq, self._count, self._incoming = "getlist", 0, int(count), []
        return [self._request(now)]

    def on_item(self, src: tuple[int, int], fields: dict, is_int: bool, now: float) -> list:
        """MISSION_ITEM / MISSION_ITEM_INT (pymavlink field names)."""
        self._int_mode = is_int
        if src != self._partner:
            return []
        if int(fields.get("mission_type", 0)) != self._type:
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
            self.stored[self._type] = self._incoming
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
        rally = self._type == MISSION_TYPE_RALLY
        extra = {"relative": frame in (GLOBAL_RELATIVE_ALT, GLOBAL_RELATIVE_ALT_INT),
                 "autocontinue": int(f.get("autocontinue", 0)) & 0xFF} if rally else {}
        if command in (POLY_INCLUSION, POLY_EXCLUSION):
            vc = int(p1 + 0.5) & 0xFFFF if math.isfinite(p1) and p1 > -0.5 else 0  # (uint16_t)(param1 + 0.5f)
            if vc < 3 and not rally:
                return None, ERROR  # "Fence: too few vertices"
            return FencePoint(command, lat, lon, alt, vertex_count=vc, **extra), ACCEPTED
        return FencePoint(command, lat, lon, alt, radius=p1, **extra), ACCEPTED

    # ------------------------------------------------------------------ download
    def on_request_list(self, src: tuple[int, int], now: float, mission_type: int = MISSION_TYPE_FENCE) -> list:
        """MISSION_REQUEST_LIST (mission_type FENCE or RALLY)."""
        if self._state == "sendlist" and self._seq == len(self.stored[self._type]):
            self._state = "idle"  # everything was sent; the ACK got lost
        if self._state == "idle" or (self._state == "sendlist" and src == self._partner
                                     and mission_type == self._type):
            self._state, self._seq, self._partner, self._last_recv = "sendlist", 0, src, now
            self._type = mission_type
            return [("MISSION_COUNT", {"target_system": src[0], "target_component": src[1],
                                       "count": len(self.stored[mission_type]), "mission_type": mission_type})]
        return []

    def on_request(self, src: tuple[int, int], seq: int, is_int: bool, now: float,
                   mission_type: int = MISSION_TYPE_FENCE) -> list:
        """MISSION_REQUEST / MISSION_REQUEST_INT (mission_type FENCE or RALLY)."""
        self._int_mode = is_int
        if src != self._partner or self._state != "sendlist" or mission_type != self._type:
            return []
        self._last_recv = now
        items = self.stored[self._type]
        if seq == self._seq and self._seq < len(items):
            self._seq += 1
        elif seq != self._seq - 1:
            self._state = "idle"
            return [self._ack(src, ERROR)]
        if not 0 <= seq < len(items):
            self._state = "idle"
            return [self._ack(src, ERROR)]
        p = items[seq]
        x, y = (int(round(p.lat * 1e7)), int(round(p.lon * 1e7))) if is_int else (p.lat, p.lon)
        if p.relative:
            frame = GLOBAL_RELATIVE_ALT_INT if is_int else GLOBAL_RELATIVE_ALT
        else:
            frame = GLOBAL_INT if is_int else GLOBAL
        name = "MISSION_ITEM_INT" if is_int else "MISSION_ITEM"
        return [(name, {"target_system": src[0], "target_component": src[1], "seq": seq,
                        "frame": frame, "command": p.command, "current": 0,
                        "autocontinue": p.autocontinue, "param1": p.param1, "param2": 0.0, "param3": 0.0,
                        "param4": 0.0, "x": x, "y": y, "z": p.alt, "mission_type": self._type})]

    def on_ack(self, src: tuple[int, int]) -> None:
        """MISSION_ACK from the partner: a download is over."""
        if self._state == "sendlist" and src == self._partner:
            self._state = "idle"

    def on_clear_all(self, src: tuple[int, int], mission_type: int = MISSION_TYPE_FENCE) -> list:
        """MISSION_CLEAR_ALL (mission_type FENCE or RALLY)."""
        if self._state != "idle":
            return []
        self._type = mission_type
        self.stored[mission_type] = []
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
                 "mission_type": self._type})

    def _ack(self, dst: tuple[int, int], result: int):
        """MISSION_ACK in the type of the transfer (PX4's _mission_type)."""
        return ("MISSION_ACK", {"target_system": dst[0], "target_component": dst[1], "type": result,
                                "mission_type": self._type})
