"""End a command-line process without the interpreter's teardown (issue 16: no work at exit that
the user did not ask for).

When a Python program returns from its ``main``, the interpreter then tears itself down: it
joins the non-daemon threads, runs the ``atexit`` hooks, and then frees every module and object
one by one (numpy, scipy, pymavlink's 300 message classes, ...). The last step does nothing a
user can see, and it costs 0.1-0.15 s of CPU per process on the 2-core reference machine
(measured under load: ``import mock_fcu.server`` then a normal exit, 0.76 s of CPU, then
``os._exit``, 0.63 s; median of 6). The mock FCU and ``offboard fly`` are started once per
flight (and several hundred times by the test suite), so :func:`leave` does the first two
steps, flushes the standard streams, and ends the process with ``os._exit``.

Only for a process's own entry point (``python -m mock_fcu``, the ``offboard`` command):
never from a library call, which must return to its caller.
"""

from __future__ import annotations

import atexit
import os
import sys
import threading
from typing import NoReturn

__all__ = ["leave"]


def leave(code: int | None) -> NoReturn:
    """End the process with exit status ``code`` (None: 0) as a normal exit would, minus the
    interpreter's freeing of every object.

    In the interpreter's own order (``Py_FinalizeEx``): wait for the non-daemon threads (and
    the hooks registered with ``threading._register_atexit``, e.g. ``concurrent.futures``'s),
    run the :mod:`atexit` hooks (MAVSDK's server, :mod:`logging`'s flush), flush
    ``sys.stdout`` / ``sys.stderr``, then ``os._exit``. A stream that cannot be flushed (a
    closed pipe) is the same error a normal exit would report: exit status 120.

    Parameters
    ----------
    code : int or None
        The exit status (what ``sys.exit(code)`` would give for an int or None).
    """
    status = int(code or 0)
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is not None:
        shutdown()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):
            status = 120  # what CPython's exit gives when flushing stdout fails
    os._exit(status)
