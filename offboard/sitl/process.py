"""Process helpers shared by the simulator launchers (the PX4 SITL one here, the mock's in
:mod:`offboard.commands.fly`): no I/O beyond signals."""

from __future__ import annotations

import os
import subprocess

__all__ = ["pid_alive", "signal_group_and_wait"]


def signal_group_and_wait(proc: subprocess.Popen, sig: int, timeout: float) -> int | None:
    """Send ``sig`` to the process group led by ``proc`` and wait at most ``timeout`` s for
    ``proc`` to exit; returns its exit code, None if it still runs. A group that is gone
    already (ESRCH) or not ours (EPERM) is not an error."""
    try:
        os.killpg(proc.pid, sig)
    except OSError:
        pass
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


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
