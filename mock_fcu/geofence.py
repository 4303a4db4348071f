"""PX4's geofence check: is a position inside the uploaded fence and the GF_MAX_* limits?

A pure class (no MAVLink, no clock of its own): :class:`GeofenceCheck` takes the stored fence
items (:class:`mock_fcu.fence.FencePoint`), the vehicle's and the home's positions and answers
which of PX4's three ``geofence_result`` flags are set. After PX4 (main 02e73e3b):

- ``src/modules/navigator/navigator_main.cpp`` ``Navigator::geofence_breach_check``: run every
  ``GEOFENCE_CHECK_INTERVAL_US`` (0.2 s, ``GeofenceBreachAvoidance/geofence_breach_avoidance.h``)
  while ``GF_ACTION`` is not 0 (None), on the current position (``GF_PREDICT`` 0, the default;
  the mock does not predict: a ``GF_PREDICT`` 1 is checked as 0);
- ``src/modules/navigator/geofence.cpp``: ``isCloserThanMaxDistToHome`` (horizontal distance
  from home below ``GF_MAX_HOR_DIST`` when that is above 0), ``isBelowMaxAltitude`` (altitude
  above home below ``GF_MAX_VER_DIST`` when above 0), ``isInsidePolygonOrCircle`` (an empty fence
  accepts every point; otherwise inside every inclusion polygon / circle and outside every
  exclusion one; ``insidePolygon`` is W. R. Franklin's PNPOLY on latitude / longitude,
  ``insideCircle`` a squared distance below the squared radius on the local projection).

The action on a breach (``GF_ACTION``: 0 None, 1 Warning, 2 Hold, 3 Return, 4 Terminate,
5 Land; ``failsafe.cpp`` ``Failsafe::fromGfActParam``) is the commander's
(:meth:`mock_fcu.vehicle_fsm.Commander.set_geofence_breached`).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

from .fence import CIRCLE_EXCLUSION, CIRCLE_INCLUSION, POLY_EXCLUSION, POLY_INCLUSION, FencePoint

__all__ = ["CHECK_INTERVAL", "GeofenceCheck", "GeofenceResult", "inside_polygon"]

#: s between two checks (PX4 GEOFENCE_CHECK_INTERVAL_US)
CHECK_INTERVAL = 0.2


class GeofenceResult(tuple):
    """``(max_dist, max_alt, custom_fence)``: PX4 ``geofence_result`` triggered flags."""

    __slots__ = ()

    def __new__(cls, max_dist: bool = False, max_alt: bool = False, custom_fence: bool = False):
        return super().__new__(cls, (bool(max_dist), bool(max_alt), bool(custom_fence)))

    @property
    def any(self) -> bool:
        return self[0] or self[1] or self[2]


def inside_polygon(vertices: Sequence[FencePoint], lat: float, lon: float) -> bool:
    """PX4 ``Geofence::insidePolygon`` (PNPOLY on latitude / longitude, deg)."""
    c = False
    n = len(vertices)
    j = n - 1
    for i in range(n):
        vi, vj = vertices[i], vertices[j]
        if (vi.lon >= lon) != (vj.lon >= lon) and \
                lat <= (vj.lat - vi.lat) * (lon - vi.lon) / (vj.lon - vi.lon) + vi.lat:
            c = not c
        j = i
    return c


class GeofenceCheck:
    """The geofence of PX4's navigator, on the mock's local frame.

    Parameters
    ----------
    to_local : callable
        ``(lat deg, lon deg, alt m) -> (x, y, z)`` local NED, m (the mock's
        :class:`mock_fcu.px4_autopilot.GeoReference`): projects the circles' centres, as PX4
        projects both points on one ``MapProjection``.
    """

    def __init__(self, to_local: Callable[[float, float, float], tuple]):
        self._to_local = to_local
        self._items: object = None  # the item list the shapes below were built from
        self._shapes: list[tuple] = []

    def _build(self, items: Sequence[FencePoint]) -> None:
        """Group the items as PX4's ``Geofence::_updateFence`` (a polygon: vertex_count items)."""
        shapes: list[tuple] = []
        i = 0
        while i < len(items):
            it = items[i]
            if it.command in (POLY_INCLUSION, POLY_EXCLUSION):
                n = max(int(it.vertex_count), 1)
                poly = list(items[i:i + n])
                if len(poly) == n and n >= 3:
                    shapes.append(("poly", it.command == POLY_INCLUSION, poly))
                i += n
                continue
            if it.command in (CIRCLE_INCLUSION, CIRCLE_EXCLUSION):
                x, y, _ = self._to_local(it.lat, it.lon, 0.0)
                shapes.append(("circle", it.command == CIRCLE_INCLUSION, (x, y, float(it.radius))))
            i += 1  # (a return point or another command: not a shape)
        self._items, self._shapes = items, shapes

    def check(self, items: Sequence[FencePoint], params, x: float, y: float, z: float,
              lat: float, lon: float, home: tuple | None) -> GeofenceResult:
        """The three flags for the vehicle at local ``(x, y, z)`` m = ``(lat, lon)`` deg.

        ``params``: ``GF_MAX_HOR_DIST``, ``GF_MAX_VER_DIST`` (m, 0: off); ``home``: local NED
        (x, y, z) m, None without a home (then the GF_MAX_* checks pass, as PX4's without a
        valid home). A non-finite position passes every check (PX4 checks no invalid position).
        """
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return GeofenceResult()
        max_dist = max_alt = False
        if home is not None:
            hor = float(params["GF_MAX_HOR_DIST"])
            if hor > 1.1920929e-07:  # FLT_EPSILON
                max_dist = not math.hypot(x - home[0], y - home[1]) < hor
            ver = float(params["GF_MAX_VER_DIST"])
            if ver > 1.1920929e-07:
                max_alt = not (home[2] - z) < ver
        if items is not self._items:
            self._build(items)
        inside = True
        for kind, inclusion, shape in self._shapes:
            if kind == "poly":
                inn = inside_polygon(shape, lat, lon)
            else:
                cx, cy, r = shape
                dx, dy = x - cx, y - cy
                inn = dx * dx + dy * dy < r * r
            inside = inside and (inn if inclusion else not inn)
        return GeofenceResult(max_dist, max_alt, not inside)
