"""The rules of a gains file (``offboard tune``'s output), without the tuning stack.

One validator, :func:`check_gains`, used by :func:`offboard.tuning.gains.read_gains` (``offboard
params push``, the tuning tools) and by :func:`offboard.flight.config.read_gains_file` (a flight's
``control.gains``): flying must not import python-control (issue 17), so the rules live here,
beside no numerics. Each caller gives its own ``refuse(key, reason) -> Exception`` (its
``FILE: KEY: REASON`` error).

The rules: tables ``[roll]``, ``[pitch]``, ``[yaw]`` each with ``Kp``, ``Ki``, ``N`` and ``K_bar``
finite and ``> 0`` (the rate PID (2.36) and the outer gain of Table 6.3), ``Kd`` finite and
``>= 0`` (0 removes the D term), ``K_r`` a finite number (Table 6.4); a ``[px4]`` table, when
present, of finite numbers (PX4 parameter name -> value).
"""

from __future__ import annotations

import math
from typing import Any, Callable

__all__ = ["AXES", "GAIN_RULES", "check_gains"]

AXES = ("roll", "pitch", "yaw")

#: gains-file key -> (test, what it must be) in each of [roll], [pitch], [yaw]
GAIN_RULES: dict[str, tuple[Callable[[float], bool], str]] = {
    **{k: ((lambda v: v > 0.0), "> 0") for k in ("Kp", "Ki", "N", "K_bar")},
    "Kd": ((lambda v: v >= 0.0), ">= 0"),
    "K_r": ((lambda v: True), "a number"),
}
#: the order the keys are checked in (the first bad one is named)
_ORDER = ("Kp", "Ki", "Kd", "N", "K_bar", "K_r")


def check_gains(doc: dict[str, Any], refuse: Callable[[str, str], Exception]) -> dict[str, Any]:
    """Check a parsed gains document; returns it unchanged.

    Parameters
    ----------
    doc : dict
        The TOML document.
    refuse : callable
        ``refuse(key, reason)`` -> the exception to raise, e.g. ``GainsError(file, key, reason)``.

    Raises
    ------
    Exception
        What ``refuse`` gives, for the first bad key: ``roll`` "missing table (a gains file has
        [roll], [pitch], [yaw])", ``roll.Kp`` "missing or not a number", "must be finite, got
        nan", "must be > 0, got -1"; ``px4`` "must be a table", ``px4.NAME`` "must be a finite
        number, got 'x'".
    """
    for axis in AXES:
        table = doc.get(axis)
        if not isinstance(table, dict):
            raise refuse(axis, "missing table (a gains file has [roll], [pitch], [yaw])")
        for key in _ORDER:
            ok, must = GAIN_RULES[key]
            v = table.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise refuse(f"{axis}.{key}", "missing or not a number")
            if not math.isfinite(v):
                raise refuse(f"{axis}.{key}", f"must be finite, got {v}")
            if not ok(v):
                raise refuse(f"{axis}.{key}", f"must be {must}, got {v:g}")
    px4 = doc.get("px4", {})
    if not isinstance(px4, dict):
        raise refuse("px4", "must be a table")
    for name, v in px4.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise refuse(f"px4.{name}", f"must be a finite number, got {v!r}")
    return doc
