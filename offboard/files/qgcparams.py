"""QGroundControl ``.params`` files: the one writer and the one reader.

The layout QGC writes (``ParameterManager::_writeLocalParamCache`` / *Parameters > Tools > Save
to file*) and reads back (*Load from file*): ``#`` header lines ending with
``# Vehicle-Id Component-Id Name Value Type``, then one tab-separated line per parameter
``vehicle-id component-id name value type``, the type a MAVLink ``MAV_PARAM_TYPE`` (9 REAL32,
6 INT32, ...). A REAL32 value is the float32 value with 18 decimals, as QGC writes it; an
integer in decimal.

Written by ``offboard tune --qgc`` (:func:`offboard.tuning.gains.write_qgc_params`: every rate
gain a REAL32) and ``offboard params pull --out`` (:func:`offboard.tools.params.format_qgc_params`:
each parameter with the vehicle's type); read by ``offboard params push``.
"""

from __future__ import annotations

import math
import os
import struct
from typing import Iterable

__all__ = ["PARAM_REAL32", "PARAM_REAL64", "PARAM_INT32", "real32_text", "format_qgc_params",
           "read_qgc_params"]

#: MAVLink MAV_PARAM_TYPE_REAL32 / REAL64 / INT32
PARAM_REAL32 = 9
PARAM_REAL64 = 10
PARAM_INT32 = 6
#: MAV_PARAM_TYPE values of MAVLink (1 UINT8 ... 10 REAL64)
_TYPES = range(1, 11)


def real32_text(v: float) -> str:
    """A value as QGC writes a REAL32 parameter: the float32 value with 18 decimals."""
    f = float(v)
    try:
        f = struct.unpack("<f", struct.pack("<f", f))[0]
    except OverflowError:  # beyond float32's range: inf, as numpy's float32 gives
        f = math.copysign(math.inf, f)
    return f"{f:.18f}"


def _check_name(name) -> str:
    # a PX4 parameter id is 16 characters at most (PARAM_VALUE.param_id); a tab, a line break or
    # a space would break the line's fields
    if not (isinstance(name, str) and 0 < len(name) <= 16 and name.isprintable() and " " not in name):
        raise ValueError(f"not a PX4 parameter name: {name!r}")
    return name


def format_qgc_params(rows: Iterable[tuple[str, float | int, int]], vehicle_id: int = 1, component_id: int = 1,
                      version: str = "", vehicle: str | None = "Multi-Rotor", git_revision: str | None = "") -> str:
    """The ``.params`` text of ``(name, value, MAV_PARAM_TYPE)`` rows.

    Parameters
    ----------
    rows : iterable of (str, number, int)
    vehicle_id, component_id : int
        MAVLink system and component of the autopilot (PX4: 1, 1).
    version : str
        The ``# Version:`` header line's text.
    vehicle, git_revision : str or None
        The ``# Vehicle:`` and ``# Git Revision:`` lines QGC writes; None leaves the line out.

    Raises
    ------
    ValueError
        A name that is not 1-16 printable characters without a space, a type that is not a
        MAVLink parameter type.
    """
    lines = [f"# Onboard parameters for Vehicle {int(vehicle_id)}", "#", "# Stack: PX4 Pro"]
    if vehicle is not None:
        lines.append(f"# Vehicle: {vehicle}")
    lines.append(f"# Version: {' '.join(str(version).split())}")
    if git_revision is not None:
        lines.append(f"# Git Revision: {git_revision}")
    lines += ["#", "# Vehicle-Id Component-Id Name Value Type"]
    for name, value, mav_type in rows:
        _check_name(name)
        if mav_type not in _TYPES:
            raise ValueError(f"{name}: not a MAVLink parameter type: {mav_type!r}")
        text = real32_text(value) if mav_type == PARAM_REAL32 else (
            f"{float(value)!r}" if mav_type == PARAM_REAL64 else str(int(value)))
        lines.append("\t".join((str(int(vehicle_id)), str(int(component_id)), name, text, str(mav_type))))
    return "\n".join(lines) + "\n"


def read_qgc_params(path: str | os.PathLike) -> dict:
    """Read a ``.params`` file: ``name -> (value, type, vehicle_id, component_id)``.

    Comment (``#``) and blank lines are skipped; a data line must have five tab-separated fields.
    The file is read by :func:`offboard.files.userfile.read_text` (a regular UTF-8 file of at most
    1 MiB).

    Raises
    ------
    ValueError
        One line: ``"PATH: REASON"`` for the file, ``"PATH:LINE: REASON"`` for a bad line
        (field count, a type or id that is not an integer, a value that is not a number).
    """
    from offboard.files.userfile import read_text

    out = {}
    for n, line in enumerate(read_text(path, "params").splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        f = line.split("\t")
        if len(f) != 5:
            raise ValueError(f"{path}:{n}: expected 5 tab-separated fields, got {len(f)}")
        try:
            typ, sysid, compid = int(f[4]), int(f[0]), int(f[1])
        except ValueError:
            raise ValueError(f"{path}:{n}: vehicle id, component id and type must be integers, "
                             f"got {f[0]!r}, {f[1]!r}, {f[4]!r}") from None
        try:
            val = float(f[3]) if typ in (PARAM_REAL32, PARAM_REAL64) else int(f[3])
        except ValueError:
            raise ValueError(f"{path}:{n}: {f[2]}: value {f[3]!r} is not "
                             f"{'a number' if typ in (PARAM_REAL32, PARAM_REAL64) else 'an integer'}") from None
        out[f[2]] = (val, typ, sysid, compid)
    return out
