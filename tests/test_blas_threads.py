"""One OpenBLAS thread by default in the command-line processes (offboard/runtime/blas_threads.py):
the entry points set ``OPENBLAS_NUM_THREADS=1`` before numpy loads, and keep a user's value."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT

_PROBE = """
import atexit, os, sys
def report():
    from offboard.ident.blas import thread_counts
    counts = ",".join(map(str, thread_counts()))
    print("BLAS", os.environ.get("OPENBLAS_NUM_THREADS"), counts, len(os.listdir("/proc/self/task")))
atexit.register(report)
sys.argv = [sys.argv[0]] + {argv!r}
{entry}
"""


def _probe(entry: str, argv: list[str], value: str | None) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if value is not None:
        env["OPENBLAS_NUM_THREADS"] = value
    code = _PROBE.format(argv=argv, entry=entry)
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=60)
    line = [x for x in p.stdout.splitlines() if x.startswith("BLAS ")]
    assert len(line) == 1, (p.stdout, p.stderr)
    return line[0].split()[1:]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and OpenBLAS's entry points")
@pytest.mark.parametrize("entry, argv", [
    ("import numpy\nfrom offboard.cli import main\nmain()", ["check", "flights/yaw30.toml"]),
    ("import numpy\nfrom mock_fcu.__main__ import main\nfrom offboard.runtime.process_exit import leave\n"
     "leave(main())", ["--duration", "0.01", "--api-local-port", "0", "--gcs-local-port", "0", "--log-level", "ERROR"]),
], ids=["offboard", "mock_fcu"])
def test_entry_points_default_to_one_blas_thread_and_keep_the_users(entry, argv):
    # numpy imported before the entry point: only the environment (the children's) is set
    out = _probe(entry, argv, None)
    assert out[0] == "1", out
    # the entry point first: numpy then loads on one thread (the process has one thread)
    entry1 = entry.replace("import numpy\n", "") + "\n"
    out = _probe(entry1, argv, None)
    assert out[0] == "1" and set(out[1].split(",")) == {"1"} and out[2] == "1", out
    # the user's value is kept
    out = _probe(entry1, argv, "2")
    assert out[0] == "2" and set(out[1].split(",")) == {"2"}, out


def test_default_one_thread_reports_whether_it_took_effect(monkeypatch):
    from offboard.runtime import blas_threads

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    assert blas_threads.default_one_thread() is False and os.environ["OPENBLAS_NUM_THREADS"] == "3"
    monkeypatch.delenv("OPENBLAS_NUM_THREADS")
    import numpy  # noqa: F401 - loaded: too late for this process, set for its children

    assert blas_threads.default_one_thread() is False and os.environ["OPENBLAS_NUM_THREADS"] == "1"
