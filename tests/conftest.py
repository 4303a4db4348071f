"""Suite-wide test configuration: how ``make test`` spreads the suite over pytest-xdist workers.

``make test`` runs the suite in two passes (Makefile, target ``test``):

1. ``pytest -n 4 --dist loadgroup -m "not serial"``: four worker processes on the 2 cores. Most
   tests wait on flights that run in real time (the mock FCU and the client are separate
   processes that sleep between steps), so four at once keep the cores 1.5-1.7 busy (three left
   them idle, five only added load: docs/suite_speed.md);
2. ``pytest -m serial FILES``: the tests marked ``serial`` alone, one at a time, because they measure
   wall time or CPU time against a bound (:data:`SERIAL`); FILES is :func:`serial_files`.

With ``PX4_SITL_DIR`` set (the ``px4`` tier: one PX4 instance at a time, ``tests/_px4.py``) the
Makefile runs everything in one process, as before.

Two collection rules (:func:`pytest_collection_modifyitems`):

- a test that uses a module-scoped fixture of its own module (a flight flown once and checked
  by several tests, a synthesis, ...) is put in that module's ``xdist_group``: under
  ``--dist loadgroup`` the module's tests then go to one worker and the fixture is built once,
  not once per worker;
- a test named in :data:`SERIAL` gets the ``serial`` marker (for modules whose own file cannot
  carry it; a module may also mark its tests ``@pytest.mark.serial`` itself).

Without xdist (``python -m pytest -q``, ``tools/reliability_doc.py``) both marks change nothing:
every test runs, in one process, in file order.

Byte code (:func:`compile_sources`): the suite starts several hundred Python processes (each mock
FCU, each ``offboard fly``, each script of a third-party client), and each imports 30-60 of the
project's modules. With ``PYTHONDONTWRITEBYTECODE`` set (as in some CI shells) or a source newer
than its ``__pycache__`` entry, every one of those processes compiled every module it imported
again: 0.15-0.2 s of CPU per mock start-up (of 0.9-1.0 s) on this machine (issue 16). The
session's first process compiles the project's sources once (:mod:`compileall`, only what is stale),
so every process reads fresh byte code, whatever the environment says about writing it.

Rewritten test modules (:func:`rewrite_test_modules`): pytest rewrites the asserts of every test
module it imports and keeps the result in ``tests/__pycache__/*-pytest-*.pyc``, unless
``PYTHONDONTWRITEBYTECODE`` is set; then each process rewrote all 130 test modules again. That was
8 of the 12 s of CPU each pytest-xdist worker spent collecting before its first test (cProfile,
2026-12-22), for six workers and the serial pass. The session's first process writes the stale
ones once (pytest's own rewrite and cache format); the workers read them.

Module fixtures end with their last test (:func:`pytest_runtest_teardown`): pytest keeps a
module-scoped fixture until the module's last test, so a mock FCU started for a few quick tests
at the top of a module (``idle_mock`` in test_third_party.py, ``idle`` in test_mock_pymavlink.py,
``mock`` in test_params_push.py) kept running in real time, 3-6 % of a core, through every flight
after them (several minutes). In one process (not in a pytest-xdist worker, which does not know
which tests it will get), a module-scoped fixture is finished right after the teardown of the
last selected test of its module that uses it; a later user, if any (another selection order),
would just build it again.

CPU per test (:func:`pytest_runtest_protocol`): with ``OFFBOARD_TEST_CPU=FILE`` set, each test
appends one line to FILE: node id, wall s, CPU s of the pytest process, CPU s of the children it
waited for in that test (the mock FCUs and clients it started and stopped), the 1-minute load
average, the pytest-xdist worker (``gw0``, ..., ``-`` without xdist) and the Unix time at the test's
end (each worker's timeline); tab-separated. Rank the tests by CPU and by wall: under ``make test``'s
workers the CPU is what the 2 cores share, the wall what each worker waits (issue 16).
"""

from __future__ import annotations

import compileall
import os
import resource
import time
import types
from pathlib import Path

import pytest

from offboard.runtime.blas_threads import default_one_thread

# The suite's processes (the pytest workers, the mocks and clients they start) as the commands
# run: one OpenBLAS thread unless the caller set it (set before any test module imports numpy,
# and inherited by every child).
default_one_thread()

#: the repository root (tests/..)
ROOT = Path(__file__).resolve().parents[1]
#: the folders whose modules the suite's processes import (the mock, the client, the tests'
#: helper scripts, the benches and tools some tests run)
SOURCE_DIRS = ("offboard", "mock_fcu", "tests", "bench", "tools")

#: ``file::test`` (any parameters) that must run alone, with the reason: each bounds a wall-clock
#: or CPU-time figure that three workers on two cores would inflate for reasons of their own.
SERIAL: dict[str, str] = {
    "test_allocation.py::test_allocate_is_fast": "20 us per allocation, measured over 20000 calls",
    "test_compare.py::test_run_tasks_parallel_in_order_with_progress": "three tasks at once in < 3.5 s of wall time",
    "test_tuning_synthesis.py::test_three_axes_ten_starts_timing": "< 30 s wall and < 6 s CPU for the synthesis",
    "test_log_full_disk.py::test_row_cost_is_unchanged": "the best of several row appends < 5 us",
    "test_ident_skew.py::test_three_axes_of_sixty_seconds_identify_in_under_five_seconds": "< 10 s of wall time",
    "test_fly_e2e.py::test_killed_client_mock_fails_safe_and_log_is_readable":
        "the log of a SIGKILLed client ends at most 0.2 s of its wall time before the kill",
    "test_companion_quota.py": "cgroup CPU quotas: the rates a client holds at a fraction of a core",
    "test_lean_flight.py::test_lockstep_flight_process_is_lean": "< 10 s of the flight's wall time outside the flight",
    "test_netem.py::test_udp_delay_and_jitter_latency_in_the_tests_event_loop":
        "p99 latency <= 40 ms in the test's own event loop",
    "test_netem.py::test_mock_behind_the_relay_10_percent_loss_then_a_cut_triggers_the_offboard_failsafe":
        "the failsafe 0.4-1.0 s into a 2 s cut, OFFBOARD back within 0.6 s, nothing read during the cut: "
        "the test's own client and relay stream in real time (six workers' load stalled them, 2026-12-22)",
    "test_envelope.py::test_a_speed_the_mock_does_not_reach_is_warned_about_live_and_recorded":
        "the mock at --speed 100 in real time: the speed it reaches and the deadlines it misses go to "
        "docs/reliability.md, and under three workers' load the client aborted the flight",
}


def serial_files() -> list[str]:
    """The test files that hold a :data:`SERIAL` test, as ``tests/test_x.py`` (sorted): what the
    Makefile's ``serial`` pass collects, instead of the whole suite (5-6 s of collection that
    nothing else overlaps). A module that marks its own tests ``@pytest.mark.serial`` must be named
    in :data:`SERIAL` too (tests/test_suite_speed.py checks it)."""
    return sorted({f"tests/{key.split('::', 1)[0]}" for key in SERIAL})


def _serial_reason(nodeid: str) -> str | None:
    """The :data:`SERIAL` reason of ``nodeid`` (``tests/test_x.py::test_y[param]``), or None."""
    base = nodeid.split("[", 1)[0]
    module = base.split("::", 1)[0]
    for key, reason in SERIAL.items():
        for name in (base, module):
            if name == key or name.endswith("/" + key):
                return reason
    return None


def _module_fixture_group(item: pytest.Item) -> str | None:
    """The xdist group of ``item``: its module's node id when it uses a module-scoped fixture
    defined in that module, else None."""
    info = getattr(item, "_fixtureinfo", None)
    module = item.nodeid.split("::", 1)[0]
    if info is None:
        return None
    for defs in info.name2fixturedefs.values():
        for fd in defs:
            if fd.scope == "module" and fd.baseid == module:
                return module
    return None


def compile_sources(root: Path = ROOT) -> bool:
    """Write the byte code of every stale or missing module under :data:`SOURCE_DIRS` of ``root``.

    :func:`compileall.compile_dir` (through :mod:`py_compile`) writes ``__pycache__`` entries
    also when ``PYTHONDONTWRITEBYTECODE`` is set, and only for the sources newer than their entry
    (a stat per file when all are fresh: a few milliseconds). Returns whether all compiled (a
    source with a syntax error is left to the import that will report it).
    """
    ok = True
    for name in SOURCE_DIRS:
        folder = root / name
        if folder.is_dir():
            ok = bool(compileall.compile_dir(str(folder), quiet=2, workers=1)) and ok
    return ok


def rewritten_pyc(fn: Path) -> Path:
    """Where pytest's import hook keeps the assert-rewritten byte code of test module ``fn``."""
    from _pytest.assertion import rewrite as rw

    return rw.get_cache_dir(fn) / (fn.name[:-3] + rw.PYC_TAIL)


def rewrite_test_modules(config: pytest.Config, folder: Path = ROOT / "tests") -> int:
    """Write pytest's assert-rewritten byte code of every test module (and conftest) of ``folder``
    whose cached copy is stale or missing, as pytest's import hook would with byte code writes on;
    returns how many were written. Uses pytest's own (private) rewrite functions: if they are not
    there (another pytest), nothing is written and each process rewrites as before."""
    try:
        from _pytest.assertion import rewrite as rw

        state = config.stash[rw.assertstate_key]
    except (ImportError, AttributeError, KeyError):
        return 0
    written = 0
    for fn in sorted(folder.glob("test_*.py")) + [folder / "conftest.py"]:
        try:
            pyc = rewritten_pyc(fn)
            if rw._read_pyc(fn, pyc, state.trace) is not None:
                continue
            if not rw.try_makedirs(pyc.parent):
                return written
            source_hash, co = rw._rewrite_test(fn, config)
            rw._write_pyc(state, co, source_hash, pyc)
            written += 1
        except (SyntaxError, OSError, AttributeError, TypeError):
            continue  # the import reports a syntax error; anything else: pytest rewrites it itself
    return written


def pytest_configure(config: pytest.Config) -> None:
    """Register ``xdist_group`` also when pytest-xdist is not loaded (``-p no:xdist``, the px4 tier),
    and compile the sources and the rewritten test modules once (:func:`compile_sources`,
    :func:`rewrite_test_modules`: in the session's main process, not in each pytest-xdist worker;
    ``OFFBOARD_TEST_COMPILE=0`` leaves the byte code alone)."""
    config.addinivalue_line("markers", "xdist_group(name): run these tests on one pytest-xdist worker")
    if not hasattr(config, "workerinput") and os.environ.get("OFFBOARD_TEST_COMPILE", "1") != "0":
        compile_sources()
        if config.getoption("assertmode", "rewrite") == "rewrite":
            rewrite_test_modules(config)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark :data:`SERIAL` tests ``serial`` and group module-fixture tests by module (module docstring)."""
    for item in items:
        if item.get_closest_marker("serial") is None and _serial_reason(item.nodeid) is not None:
            item.add_marker(pytest.mark.serial)
        if item.get_closest_marker("xdist_group") is None:
            group = _module_fixture_group(item)
            if group is not None:
                item.add_marker(pytest.mark.xdist_group(group))


#: (module node id, fixture name) -> index in the session's items of the last test using it
_LAST_USER: dict[tuple[str, str], int] = {}
#: id(item) -> its index in the session's items
_INDEX: dict[int, int] = {}


def _module_of(item: pytest.Item) -> str:
    return item.nodeid.split("::", 1)[0]


def pytest_collection_finish(session: pytest.Session) -> None:
    """Note, per module and fixture, the last selected test that uses it (module docstring)."""
    _LAST_USER.clear()
    _INDEX.clear()
    if hasattr(session.config, "workerinput"):
        return  # a pytest-xdist worker: the module's tests it will run are not known here
    for i, item in enumerate(session.items):
        _INDEX[id(item)] = i
        for name in getattr(item, "fixturenames", ()):
            _LAST_USER[(_module_of(item), name)] = i


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item: pytest.Item, nextitem: pytest.Item | None):
    """After ``item``'s teardown: finish the module-scoped fixtures whose last user it was, when the
    module goes on (at the module's end pytest finishes them itself). A fixture's teardown error is
    reported as ``item``'s, as pytest would report it at the module's end."""
    result = yield
    i = _INDEX.get(id(item))
    if i is None or nextitem is None or _module_of(nextitem) != _module_of(item):
        return result
    info = getattr(item, "_fixtureinfo", None)
    for name, defs in (info.name2fixturedefs.items() if info is not None else ()):
        fd = defs[-1]
        if fd.scope == "module" and fd.cached_result is not None and _LAST_USER.get((_module_of(item), name)) == i:
            fd.finish(types.SimpleNamespace(node=item))  # FixtureDef.finish reads request.node only
    return result


def _cpu_s() -> tuple[float, float]:
    """User + system CPU seconds of this process and of its waited-for children."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    """With ``OFFBOARD_TEST_CPU=FILE``: one line per test in FILE (module docstring, "CPU per test")."""
    out = os.environ.get("OFFBOARD_TEST_CPU")
    if not out:
        yield
        return
    w0, (s0, c0) = time.monotonic(), _cpu_s()
    yield
    w1, (s1, c1) = time.monotonic(), _cpu_s()
    with open(out, "a", encoding="utf-8") as fh:
        fh.write(f"{item.nodeid}\t{w1 - w0:.3f}\t{s1 - s0:.3f}\t{c1 - c0:.3f}\t{os.getloadavg()[0]:.2f}"
                 f"\t{getattr(item.config, 'workerinput', {}).get('workerid', '-')}\t{time.time():.1f}\n")


if __name__ == "__main__":  # the Makefile's serial pass: ``python tests/conftest.py serial-files``
    import sys

    if sys.argv[1:] == ["serial-files"]:
        print(" ".join(serial_files()))
    else:
        sys.exit("usage: python tests/conftest.py serial-files")
