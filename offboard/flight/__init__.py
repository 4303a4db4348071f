"""Flights of chapter 6: flight files, setpoints, the per-step law, the link, the logs.

Pure parts (no I/O): ``config`` (flight files: key table, validation, the file as flown),
``trajectory`` (setpoint generators, Eq. (6.5), (6.10)-(6.11), circles of section 6.2.3, the
take-off ramp), ``metrics`` (Eq. (6.2), (6.6), (6.7), rotor saturation), ``controller`` (the
whole per-step law of DESIGN.md "Data flow").

I/O parts: ``log`` (the run folder written as the flight goes), ``export`` (read a run, also a
crashed one; CSV), ``plot`` (PNG figures), ``transport`` (pymavlink / MAVSDK links), ``runner``
(the asyncio state machine of ``offboard fly``).

The flight-file contract is ``docs/flight_schema.md``; its key table is generated from
:data:`offboard.flight.config.KEYS`.
"""

from .config import FlightConfig, FlightFileError, load_flight

__all__ = ["FlightConfig", "FlightFileError", "load_flight"]
