"""The suite's processes read fresh byte code (tests/conftest.py, :func:`conftest.compile_sources`):
with ``PYTHONDONTWRITEBYTECODE`` set, each mock FCU and ``offboard fly`` started by a test would
otherwise compile every module it imports again (issue 16: 0.15-0.2 s of CPU of a mock's 0.9-1.0 s
start-up on this machine)."""

from __future__ import annotations

import importlib.util
import os
import struct
from pathlib import Path

import pytest
from conftest import ROOT, SOURCE_DIRS, compile_sources

#: modules every mock FCU and every ``offboard fly --mock`` imports
STARTUP_MODULES = ("mock_fcu/server.py", "mock_fcu/px4_autopilot.py", "mock_fcu/__main__.py",
                   "offboard/flight/runner.py", "offboard/flight/config.py", "offboard/commands/fly.py",
                   "offboard/vehicles/multirotor.py", "offboard/mavlink_codec.py")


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


@pytest.mark.parametrize("name", SOURCE_DIRS)
def test_source_dirs_exist(name):
    assert (ROOT / name).is_dir()
