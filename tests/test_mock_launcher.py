"""The test launcher (mock_fcu.testing.start_mock) leaves no mock behind a killed test run.

A pytest run killed with SIGKILL (a CI timeout, a lead's kill -9) cannot stop the mocks its
fixtures started; before, such a lockstep mock with no client kept running for hours (seen:
46 min at 5 % of a core). start_mock now passes its own pid as ``--parent-pid``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

from test_px4_sitl import _alive  # running and not a zombie

from _shared import REPO


def test_a_killed_test_process_leaves_no_mock_running():
    code = textwrap.dedent("""
        import os, sys
        from mock_fcu.testing import start_mock
        m = start_mock("--lockstep", "--orphan-grace", "1")
        print(m.proc.pid, flush=True)
        print(" ".join(m.proc.args), flush=True)
        os.kill(os.getpid(), 9)  # as SIGKILL does to pytest: no fixture teardown
    """)
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == -9, p.stderr
    pid_line, argv = p.stdout.splitlines()[:2]
    pid = int(pid_line)
    assert "--parent-pid" in argv.split()
    deadline = time.monotonic() + 20.0  # 1 s grace + the check period, wide for a loaded machine
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = _alive(pid)
    if alive:
        os.kill(pid, 9)
    assert not alive, "the orphaned mock was still running 20 s after its parent was killed"
