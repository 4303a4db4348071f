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

Tests in files this recorder's author does not own print their figures but do not call
:func:`record` yet; :data:`PRINTED` reads those figures from the test's captured output
(a pytest plugin hook, active only when the renderer loads this module with ``-p _figures``
and the variable is set), until their owners replace each entry by a ``record`` call.

Several calls with one name (a parametrized test, several runs) are several values: the
document shows their range. Each line is written with one ``write`` on an ``O_APPEND``
descriptor, so tests in several processes may record into the same file.
"""

from __future__ import annotations

import json
import math
from typing import NamedTuple
import numbers
import os
import re
import time

__all__ = ["ENV", "NAME_RE", "PRINTED", "Printed", "record"]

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


# --------------------------------------------------------------------------- printed figures
class Printed(NamedTuple):
    """A figure a test prints: the first group of ``pattern`` in the test's captured stdout,
    times ``scale``."""

    name: str
    unit: str
    test: str
    pattern: str
    scale: float = 1.0


_E2E = "tests/test_fly_e2e.py::test_killed_client_mock_fails_safe_and_log_is_readable"
_NETEM = "tests/test_netem.py::test_mock_behind_the_relay_10_percent_loss_then_a_cut_triggers_the_offboard_failsafe"
_SIGNED = "tests/test_signing.py::test_mock_with_a_key_refuses_unsigned_wrong_and_replayed_and_obeys_signed"
_UNSIGNED = "tests/test_signing.py::test_without_signing_only_the_flying_client_flies_offboard"

#: the figures of docs/reliability.md read from what their tests print (see the module's doc)
PRINTED = (
    Printed("sigkill_lost_log_ms", "ms", _E2E, r"SIGKILL: the CSV ends (-?\d+) ms"),
    Printed("netem_loss_pct", "%", _NETEM, r"client-measured loss ([0-9.]+) over", 100.0),
    Printed("netem_loss_messages", "", _NETEM, r"client-measured loss [0-9.]+ over (\d+) messages"),
    Printed("netem_cut_down", "", _NETEM, r"relay cut down (\d+), up"),
    Printed("netem_cut_up", "", _NETEM, r"relay cut down \d+, up (\d+)"),
    Printed("netem_failsafe_s", "s", _NETEM, r"failsafe ([0-9.]+) s after the cut started"),
    Printed("netem_back_s", "s", _NETEM, r"OFFBOARD again (-?[0-9.]+) s after it ended"),
    Printed("netem_altitude_m", "m", _NETEM, r"altitude after the cut: ([0-9.]+) m"),
    Printed("signing_replay", "", _SIGNED, r"'replay': (\d+)"),
    Printed("signing_unsigned_setpoints", "", _SIGNED, r"second sender sent (\d+) unsigned setpoints"),
    Printed("unsigned_others_sent", "", _UNSIGNED, r"second sender: (\d+) setpoints sent in OFFBOARD"),
    Printed("unsigned_others_dropped", "", _UNSIGNED, r"setpoints sent in OFFBOARD, (\d+) dropped"),
)


def pytest_runtest_logreport(report) -> None:
    """pytest plugin hook (``-p _figures``): record the :data:`PRINTED` figures of a test that
    passed from its captured stdout, when ``OFFBOARD_FIGURES`` is set."""
    path = os.environ.get(ENV)
    if not path or report.when != "call" or not report.passed:
        return
    base = report.nodeid.split("[", 1)[0]
    out = report.capstdout
    for p in PRINTED:
        if p.test == base:
            m = re.search(p.pattern, out)
            if m:
                v = float(m.group(1)) * p.scale
                _append(path, p.name, int(v) if p.scale == 1 and m.group(1).lstrip("-").isdigit() else v, p.unit,
                        report.nodeid)
