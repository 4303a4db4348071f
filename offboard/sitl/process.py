"""Process helpers shared by the simulator launchers (the PX4 SITL one here, the mock's in
:mod:`offboard.commands.fly`): no I/O beyond signals."""

from __future__ import annotations

import os

__all__ = ["pid_alive"]


def pid_alive(pid) -> bool:
    """Whether a process of this pid exists (``kill(pid, 0)``); a pid that is not a positive
    integer is not alive. Another user's process (EPERM) counts as alive."""
    try:
        pid = int(pid)
    except (TypeError, ValueError):
        return False
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    except OSError:
        return False
    return True
