"""Vehicle links: one small interface (:mod:`.base`), two implementations.

- ``pymavlink`` (:class:`~.pymavlink_link.PymavlinkLink`): direct MAVLink in the asyncio loop,
  the lowest latency, echoes the state's ``time_boot_ms`` in each setpoint, optional signing.
- ``mavsdk`` (:class:`~.mavsdk_link.MavsdkLink`): MAVSDK v4's native binding.

Both are imported lazily by :func:`make_transport`, so a pymavlink flight never loads MAVSDK.
"""

from __future__ import annotations

from .base import (
    CommandRejected,
    LinkError,
    LinkStats,
    LinkTimeout,
    Mode,
    StateSample,
    Transport,
    VehicleStatus,
    parse_url,
    px4_mode_name,
)

__all__ = [
    "TRANSPORTS",
    "make_transport",
    "CommandRejected",
    "LinkError",
    "LinkStats",
    "LinkTimeout",
    "Mode",
    "StateSample",
    "Transport",
    "VehicleStatus",
    "parse_url",
    "px4_mode_name",
]

#: transport name -> "module:class"
TRANSPORTS = {
    "pymavlink": "offboard.flight.transport.pymavlink_link:PymavlinkLink",
    "mavsdk": "offboard.flight.transport.mavsdk_link:MavsdkLink",
}


def make_transport(name: str, url: str, target_system: int = 1, source_system: int = 245,
                   source_component: int = 191, **options) -> Transport:
    """Build the transport called ``name`` (``"pymavlink"`` or ``"mavsdk"``) for ``url``.

    ``options`` go to the implementation (e.g. ``callback_thread`` for MAVSDK).

    Raises
    ------
    LinkError
        Unknown transport name or malformed URL.
    """
    import importlib

    try:
        target = TRANSPORTS[name]
    except KeyError:
        raise LinkError(f"unknown transport {name!r} (one of: {', '.join(TRANSPORTS)})") from None
    try:
        parse_url(url)
    except ValueError as exc:
        raise LinkError(str(exc)) from None
    mod, cls = target.split(":")
    return getattr(importlib.import_module(mod), cls)(url, target_system, source_system, source_component, **options)
