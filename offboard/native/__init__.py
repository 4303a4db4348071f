"""Compiled kernels for the hot paths, each beside the pure-Python reference it is tested against.

The flight client on the ANT-X's companion (a NanoPi NEO Air, 4 x Cortex-A7) and the in-process
campaign engine spend their time in CPython's per-operation overhead on 3-vectors, not in any one
function (README, "Measured"). The kernels here are small C modules (CPython API, no third-party
build tool: ``setup.py`` compiles every ``offboard/native/*.c`` at ``pip install``) that do the same
arithmetic in the same order as the readable Python they replace; the Python stays the reference
and the tests compare the two on the same inputs.

``load(name)`` returns the compiled module ``offboard.native._<name>``, or None when it was not
built (no C compiler) or when ``OFFBOARD_NATIVE=0`` is set in the environment (force the reference
path, e.g. to compare, or to rule the kernels out when chasing a fault).
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

__all__ = ["enabled", "load"]


def enabled() -> bool:
    """True unless ``OFFBOARD_NATIVE`` is set to ``0`` (or ``no`` / ``false`` / ``off``)."""
    return os.environ.get("OFFBOARD_NATIVE", "1").strip().lower() not in ("0", "no", "false", "off")


def load(name: str) -> ModuleType | None:
    """The compiled kernel ``offboard.native._<name>``, or None (not built, or disabled).

    Parameters
    ----------
    name : str
        The kernel's name, the stem of its ``offboard/native/<name>.c``.
    """
    if not enabled():
        return None
    try:
        return importlib.import_module(f"offboard.native._{name}")
    except ImportError:
        return None
