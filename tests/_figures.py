"""The figures of docs/reliability.md, recorded by the tests that measure them (issue 12).

A test that measures a figure the document quotes calls::

    from _figures import record
    record("sigkill_lost_log_ms", lost * 1e3, unit="ms")

When the environment variable ``OFFBOARD_FIGURES`` names a file, each call appends one JSON
line to it::

    {"name": "sigkill_lost_log_ms", "value": 62.0, "unit": "ms",
     "test": "tests/test_x.py::test_y[param]", "pid": 1234, "time": 1766260000.0}

(the test id is pytest's ``PYTEST_CURRENT_TEST``). Otherwise :func:`record` returns at once and
does nothing: it changes neither what a test does nor how long it takes. ``make reliability-doc``
(``tools/reliability_doc.py``) runs the recording tests with the variable set and writes the
values into the document between its ``<!-- fig:NAME -->...<!-- /fig -->`` markers.

Every figure the document quotes is recorded so, by the test that measures it: none is read
back from what a test prints (the temporary bridge that did, ``PRINTED``, is gone).

Several calls with one name (a parametrized test, several runs) are several values: the
document shows their range. Each line is written with one ``write`` on an ``O_APPEND``
descriptor, so tests in several processes may record into the same file.
"""

from __future__ import annotations

import json
import math
import numbers
import os
import re
import time

__all__ = ["ENV", "NAME_RE", "record"]

#: the environment variable naming the JSON-lines file (unset or empty: record nothing)
ENV = "OFFBOARD_FIGURES"
#: what a figure's name may be (it is the name in the document's marker)
NAME_RE = re.compile(r"[a-z][a-z0-9_]{0,79}\Z")


def record(name: str, value: float, unit: str = "") -> None:
    """Record figure ``name`` = ``value`` (in ``unit``, e.g. "ms", "s", "%", "" for a count)
    for docs/reliability.md, when ``OFFBOARD_FIGURES`` is set; otherwise do nothing.

    Raises
    ------
    ValueError
        (only when recording) ``name`` is not a figure name (:data:`NAME_RE`), or ``value`` is
        not a finite number: a figure the document cannot show is refused where it is made,
        not found later as a stale or missing number.
    OSError
        (only when recording) the file cannot be written: the renderer then sees a failed test
        and leaves the document as it was.
    """
    path = os.environ.get(ENV)
    if not path:
        return
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise ValueError(f"figure name {name!r}: expected lower-case letters, digits and '_' ({NAME_RE.pattern})")
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"figure {name}: expected a number, got {type(value).__name__}")
    value = int(value) if isinstance(value, numbers.Integral) else float(value)  # numpy scalars too
    if not math.isfinite(value):
        raise ValueError(f"figure {name}: {value!r} is not a finite number")
    _append(path, name, value, unit, os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" (", 1)[0])


def _append(path: str, name: str, value: float, unit: str, test: str) -> None:
    line = json.dumps({"name": name, "value": value, "unit": str(unit), "test": test, "pid": os.getpid(),
                       "time": round(time.time(), 3)}) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        os.write(fd, line.encode("utf-8"))
    finally:
        os.close(fd)
