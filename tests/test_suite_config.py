"""How ``make test`` spreads the suite over pytest-xdist workers (tests/conftest.py, issue 16).

A module's tests that share a module-scoped fixture run on one worker, so the fixture is built
once; the tests that bound wall or CPU time are marked ``serial`` and left out of the parallel
pass (the Makefile runs them alone afterwards). Both are checked on a real pytest run.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import conftest

from _shared import REPO

_GROUPED = '''
import os
import pytest

@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = os.environ["SUITE_CONFIG_OUT"]
    with open(os.path.join(out, "built"), "a") as f:
        f.write(os.environ.get("PYTEST_XDIST_WORKER", "-") + "\\n")
    return 1

@pytest.mark.parametrize("i", range(8))
def test_uses_it(built, i):
    with open(os.path.join(os.environ["SUITE_CONFIG_OUT"], f"grouped{i}"), "w") as f:
        f.write(os.environ.get("PYTEST_XDIST_WORKER", "-"))
'''

_FREE = '''
import os
import pytest

@pytest.mark.parametrize("i", range(8))
def test_free(i):
    with open(os.path.join(os.environ["SUITE_CONFIG_OUT"], f"free{i}"), "w") as f:
        f.write(os.environ.get("PYTEST_XDIST_WORKER", "-"))
'''


def _clean_env() -> dict:
    """This process's environment without an xdist worker's variables (PYTEST_XDIST_WORKER would
    make the inner, xdist-less run look as if it ran on a worker: failed under `make test TEST_WORKERS=3`)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_XDIST")}


def _run(args: list[str], cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=240, env={**_clean_env(), **(env or {})})


def test_a_module_fixture_is_built_once_on_one_worker(tmp_path):
    """Under ``-n 2 --dist loadgroup`` the 8 tests of a module with a module-scoped fixture all
    run on one worker and the fixture is built once; the module fixture-less one is spread."""
    suite = tmp_path / "suite"
    suite.mkdir()
    shutil.copy(REPO / "tests" / "conftest.py", suite / "conftest.py")
    (suite / "test_grouped.py").write_text(_GROUPED, encoding="utf-8")
    (suite / "test_free.py").write_text(_FREE, encoding="utf-8")
    out = tmp_path / "out"
    out.mkdir()
    p = _run(["-n", "2", "--dist", "loadgroup", "-o", "addopts=", "."], suite, {"SUITE_CONFIG_OUT": str(out)})
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    assert "16 passed" in p.stdout, p.stdout[-500:]
    built = (out / "built").read_text().split()
    grouped = {(out / f"grouped{i}").read_text() for i in range(8)}
    free = {(out / f"free{i}").read_text() for i in range(8)}
    assert len(built) == 1 and grouped == set(built), (built, grouped)
    assert grouped <= {"gw0", "gw1"} and free <= {"gw0", "gw1"}


def test_serial_marks_exactly_the_listed_tests():
    """``-m serial`` collects the tests of :data:`conftest.SERIAL` and nothing else; every entry
    names tests that exist (a renamed test would silently run in the parallel pass)."""
    files = sorted({"tests/" + key.split("::", 1)[0] for key in conftest.SERIAL})
    p = _run(["--collect-only", "-m", "serial", *files], REPO)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    ids = [line for line in p.stdout.splitlines() if "::" in line]
    for key in conftest.SERIAL:
        assert any(conftest._serial_reason(i) == conftest.SERIAL[key] and key.split("::", 1)[0] in i
                   for i in ids), key
    p = _run(["--collect-only", "-m", "not serial", "tests/test_allocation.py"], REPO)
    assert "test_allocate_is_fast" not in p.stdout and "test_saturated_allocation_stays_in_limits" in p.stdout


def test_without_xdist_the_group_mark_is_known(tmp_path):
    """``-p no:xdist`` (the px4 tier's serial run): the module group is still a registered mark,
    so no PytestUnknownMarkWarning (an error here) and every test runs in the one process."""
    suite = tmp_path / "suite"
    suite.mkdir()
    shutil.copy(REPO / "tests" / "conftest.py", suite / "conftest.py")
    (suite / "test_grouped.py").write_text(_GROUPED, encoding="utf-8")
    out = tmp_path / "out"
    out.mkdir()
    p = _run(["-p", "no:xdist", "-W", "error::pytest.PytestUnknownMarkWarning", "-o", "addopts=", "."], suite,
             {"SUITE_CONFIG_OUT": str(out)})
    assert p.returncode == 0 and "8 passed" in p.stdout, p.stdout[-2000:] + p.stderr[-2000:]
    assert (out / "built").read_text().split() == ["-"]


_FAKE_PYTHON = """#!/bin/sh
echo "$*" >> "$FAKE_LOG"
case "$*" in *"conftest.py serial-files") echo "tests/test_a.py tests/test_b.py"; exit 0 ;; esac
case "$*" in *" -n "*) exit "$FAKE_PAR_RC" ;; esac
exit "$FAKE_SER_RC"
"""


def _make_test(tmp_path: Path, *args: str, par: int = 0, ser: int = 0) -> tuple[int, list[str]]:
    """``make test ARGS`` with ``BIN`` a stand-in whose ``python`` logs its arguments and exits
    with ``par`` (the parallel pass) or ``ser`` (any other run; ``tests/conftest.py serial-files``
    names two files); returns (status, the runs)."""
    fake = tmp_path / "bin"
    fake.mkdir(exist_ok=True)
    (fake / "python").write_text(_FAKE_PYTHON, encoding="utf-8")
    (fake / "python").chmod(0o755)
    stamp = tmp_path / "stamp"
    stamp.touch()  # newer than pyproject.toml: no install
    log = tmp_path / "runs.log"
    log.unlink(missing_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PX4_SITL_DIR", "TEST_WORKERS", "MAKEFLAGS")}
    p = subprocess.run(["make", "-s", "test", f"BIN={fake}", f"STAMP={stamp}", *args], cwd=REPO, capture_output=True,
                       text=True, timeout=60, env={**env, "FAKE_LOG": str(log), "FAKE_PAR_RC": str(par),
                                                   "FAKE_SER_RC": str(ser)})
    return p.returncode, log.read_text().splitlines() if log.exists() else []


def test_make_test_runs_both_passes_and_fails_on_either(tmp_path):
    """``make test`` (6 workers by default) and ``make test TEST_WORKERS=3``: the parallel pass
    without the serial tests, then the serial ones, collected from the files conftest names; both
    always run; make fails when either pass failed, where "no test selected" (pytest's 5) is no
    failure of the serial pass. ``TEST_WORKERS=0`` and the px4 tier: one plain run."""
    files = "tests/conftest.py serial-files"
    ser = "-m pytest -q -m serial tests/test_a.py tests/test_b.py"
    for workers in ((), ("TEST_WORKERS=3",)):
        par = f"-m pytest -q -n {workers[0][-1] if workers else 6} --dist loadgroup -m not serial"
        for p_rc, s_rc, fails in ((0, 0, False), (1, 0, True), (0, 1, True), (0, 5, False), (5, 0, True),
                                  (2, 1, True)):
            rc, runs = _make_test(tmp_path, *workers, par=p_rc, ser=s_rc)
            assert ((rc != 0), runs) == (fails, [par, files, ser]), (workers, p_rc, s_rc, rc, runs)
    rc, runs = _make_test(tmp_path, "TEST_WORKERS=0", ser=1)
    assert rc != 0 and runs == ["-m pytest -q"]
    assert _make_test(tmp_path, "PX4_SITL_DIR=/nowhere") == (0, ["-m pytest -q"])
    assert _make_test(tmp_path, "TEST_WORKERS=3", "PX4_SITL_DIR=/nowhere") == (0, ["-m pytest -q"])
