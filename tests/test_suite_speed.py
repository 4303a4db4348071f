"""The suite's own speed machinery (tests/conftest.py, docs/suite_speed.md, issue 16):

- byte code: the session compiles the sources once (:func:`conftest.compile_sources`), so that with
  ``PYTHONDONTWRITEBYTECODE`` set each mock FCU and ``offboard fly`` a test starts does not compile
  every module it imports again (0.1-0.2 s of CPU of a mock's start-up on this machine);
- rewritten test modules: the session writes pytest's assert-rewritten byte code of the test
  modules once (:func:`conftest.rewrite_test_modules`), so the workers do not each rewrite 130
  modules (8 of their 12 s of collection CPU);
- ``OFFBOARD_TEST_CPU=FILE``: each test's wall and CPU time in FILE;
- a module-scoped fixture ends after the last test of its module that uses it.
"""

from __future__ import annotations

import importlib.util
import os
import re
import struct
from pathlib import Path

import pytest
from conftest import ROOT, SOURCE_DIRS, compile_sources, rewrite_test_modules, rewritten_pyc

#: modules every mock FCU and every ``offboard fly --mock`` imports
STARTUP_MODULES = ("mock_fcu/server.py", "mock_fcu/px4_autopilot.py", "mock_fcu/__main__.py",
                   "offboard/flight/runner.py", "offboard/flight/config.py", "offboard/commands/fly.py",
                   "offboard/vehicles/multirotor.py", "offboard/link/mavlink_codec.py")


def fresh(source: Path) -> bool:
    """Whether ``source``'s ``__pycache__`` entry exists and is the one an import would use (PEP 552:
    a timestamp entry whose recorded mtime and size are the source's)."""
    cache = Path(importlib.util.cache_from_source(str(source)))
    if not cache.exists():
        return False
    head = cache.read_bytes()[:16]
    if head[:4] != importlib.util.MAGIC_NUMBER:
        return False
    flags, mtime, size = struct.unpack("<III", head[4:16])
    st = source.stat()
    return flags == 0 and mtime == (int(st.st_mtime) & 0xFFFFFFFF) and size == (st.st_size & 0xFFFFFFFF)


def test_the_session_compiled_the_start_up_modules():
    """The session's start (pytest_configure) left fresh byte code for what a mock and a client import."""
    stale = [m for m in STARTUP_MODULES if not fresh(ROOT / m)]
    assert not stale, stale


def test_compile_sources_writes_byte_code_even_when_told_not_to(tmp_path, monkeypatch):
    """PYTHONDONTWRITEBYTECODE (sys.dont_write_bytecode) does not stop it, and a stale entry is
    rewritten, a fresh one left alone."""
    monkeypatch.setattr("sys.dont_write_bytecode", True)
    pkg = tmp_path / SOURCE_DIRS[0]
    pkg.mkdir()
    src = pkg / "m.py"
    src.write_text("X = 1\n")
    assert not fresh(src)
    assert compile_sources(tmp_path)
    assert fresh(src)
    cache = Path(importlib.util.cache_from_source(str(src)))
    before = cache.stat().st_mtime_ns
    assert compile_sources(tmp_path)
    assert cache.stat().st_mtime_ns == before  # fresh: not written again
    src.write_text("X = 22\n")
    st = src.stat()
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 10**10))  # edited 10 s later (compileall compares mtimes)
    assert not fresh(src)
    assert compile_sources(tmp_path)
    assert fresh(src)


def test_rewritten_test_modules_are_written_once_and_used(tmp_path, pytestconfig, monkeypatch):
    """With byte code writes off, the session writes a test module's rewritten code; it is the code
    pytest's import hook reads (its asserts explain themselves), fresh after that, written again
    when the source changes."""
    from _pytest.assertion import rewrite as rw

    monkeypatch.setattr("sys.dont_write_bytecode", True)
    src = tmp_path / "test_probe.py"
    src.write_text("def test_x():\n    x = 1\n    assert x == 2\n")
    (tmp_path / "conftest.py").write_text("")
    assert rewrite_test_modules(pytestconfig, tmp_path) == 2
    co = rw._read_pyc(src, rewritten_pyc(src), lambda *a: None)
    assert co is not None
    ns: dict = {}
    exec(co, ns)
    with pytest.raises(AssertionError, match=r"assert 1 == 2"):
        ns["test_x"]()
    assert rewrite_test_modules(pytestconfig, tmp_path) == 0  # fresh: nothing written
    src.write_text("def test_x():\n    assert 3 == 3\n")
    assert rewrite_test_modules(pytestconfig, tmp_path) == 1


@pytest.mark.skipif(os.environ.get("OFFBOARD_TEST_COMPILE", "1") == "0", reason="OFFBOARD_TEST_COMPILE=0: left alone")
def test_the_session_rewrote_this_suites_test_modules(pytestconfig):
    """Every test module of the suite had its rewritten byte code when the session started (this
    test's own module was imported from it)."""
    from _pytest.assertion import rewrite as rw

    stale = [fn.name for fn in sorted((ROOT / "tests").glob("test_*.py"))
             if rw._read_pyc(fn, rewritten_pyc(fn), lambda *a: None) is None]
    assert not stale, stale


@pytest.mark.parametrize("name", SOURCE_DIRS)
def test_source_dirs_exist(name):
    assert (ROOT / name).is_dir()


def test_serial_files_hold_every_serial_test():
    """The Makefile's serial pass collects only :func:`conftest.serial_files`: every file named there
    exists, and no other test module marks a test ``serial`` itself (it would never run in ``make test``)."""
    from conftest import serial_files

    files = serial_files()
    assert files and all((ROOT / f).is_file() for f in files), files
    uses = re.compile(r"^\s*(@pytest\.mark\.serial\b|pytestmark\b.*\bmark\.serial\b)", re.M)
    marked = [p.name for p in (ROOT / "tests").glob("test_*.py") if uses.search(p.read_text(encoding="utf-8"))]
    assert not [m for m in marked if f"tests/{m}" not in files], marked


def test_cpu_per_test_is_written_when_asked(tmp_path):
    """OFFBOARD_TEST_CPU=FILE: a line per test with its wall and CPU figures (tests/conftest.py)."""
    import subprocess
    import sys

    out = tmp_path / "cpu.tsv"
    test = tmp_path / "test_burn.py"
    test.write_text("import subprocess, sys\n"
                    "def test_child():\n"
                    "    subprocess.run([sys.executable, '-c', 'sum(range(9_000_000))'], check=True)\n"
                    "def test_nothing():\n"
                    "    pass\n")
    path = os.pathsep.join([str(ROOT / "tests"), str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "OFFBOARD_TEST_CPU": str(out), "OFFBOARD_TEST_COMPILE": "0", "PYTHONPATH": path}
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:randomly",
                        "-p", "no:cacheprovider", str(test)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    rows = [ln.split("\t") for ln in out.read_text().splitlines()]
    assert [r[0].rsplit("::", 1)[1] for r in rows] == ["test_child", "test_nothing"]
    child, nothing = ([float(x) for x in r[1:5]] for r in rows)
    assert child[2] > 0.05 and nothing[2] == 0.0  # the child's CPU is counted in its test only
    assert [r[5] for r in rows] == ["-", "-"]  # no pytest-xdist worker
    assert 0.0 <= float(rows[1][6]) - float(rows[0][6]) < 60.0  # the end times, in order


EARLY = '''
import pytest
from pathlib import Path
LOG = Path(__file__).with_name("order.txt")

def note(s):
    with open(LOG, "a") as fh:
        fh.write(s + "\\n")

@pytest.fixture(scope="module")
def fx():
    note("setup fx")
    yield 1
    note("teardown fx")

@pytest.fixture(scope="module")
def dep(fx):
    note("setup dep")
    yield fx + 1
    note("teardown dep")

def test_1(fx):
    note("t1")

def test_2(dep):
    note("t2")

def test_3():
    note("t3")

def test_4(LATER):
    note("t4")
'''


@pytest.mark.parametrize("later", [False, True])
def test_module_fixtures_end_with_their_last_test(tmp_path, later):
    """tests/conftest.py: a module-scoped fixture (and what depends on it) is finished after its last
    user, not at the module's end; one used again later lives on until then."""
    import subprocess
    import sys

    test = tmp_path / "test_early.py"
    test.write_text(EARLY.replace("LATER", "fx" if later else "tmp_path"))
    path = os.pathsep.join([str(ROOT / "tests"), str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "OFFBOARD_TEST_COMPILE": "0", "PYTHONPATH": path}
    env.pop("OFFBOARD_TEST_CPU", None)
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:randomly",
                        "-p", "no:cacheprovider", "-p", "no:xdist", str(test)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    order = (tmp_path / "order.txt").read_text().split("\n")[:-1]
    if later:
        assert order == ["setup fx", "t1", "setup dep", "t2", "teardown dep", "t3", "t4", "teardown fx"]
    else:
        assert order == ["setup fx", "t1", "setup dep", "t2", "teardown dep", "teardown fx", "t3", "t4"]
