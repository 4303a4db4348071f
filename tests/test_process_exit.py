"""``offboard.runtime.process_exit.leave``: a command's process ends as a normal exit would (threads joined,
atexit hooks run, buffered output written, the exit status kept), minus the interpreter's teardown
(issue 16). Used by ``python -m mock_fcu`` and the ``offboard`` command (``offboard.cli.main()``
with no argv), never by a library call."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from mock_fcu.testing import free_udp_port

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import atexit, sys, threading, time
    from pathlib import Path
    from offboard.runtime.process_exit import leave

    out = Path(sys.argv[1])
    def late():
        time.sleep(0.3)
        (out / "thread.txt").write_text("joined")
    threading.Thread(target=late).start()  # non-daemon: a normal exit waits for it
    atexit.register(lambda: (out / "atexit.txt").write_text("ran"))
    sys.stdout.write("no newline, still buffered")  # a pipe: block-buffered
    sys.stderr.write("err")
    leave(int(sys.argv[2]) if sys.argv[2] != "None" else None)
    (out / "after.txt").write_text("leave returned")
""")


@pytest.mark.parametrize("code,status", [(3, 3), (0, 0), (None, 0)])
def test_leave_ends_as_a_normal_exit_would(tmp_path, code, status):
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(code)], capture_output=True, text=True,
                       timeout=60, cwd=REPO)
    assert p.returncode == status, p.stderr
    assert p.stdout == "no newline, still buffered" and p.stderr == "err"
    assert (tmp_path / "thread.txt").read_text() == "joined"
    assert (tmp_path / "atexit.txt").read_text() == "ran"
    assert not (tmp_path / "after.txt").exists()


def test_the_offboard_command_keeps_its_exit_codes_and_output(tmp_path):
    """``python -m offboard`` (main() with no argv: the process leaves through leave()): exit 0 with the
    check's output, exit 2 with its one error line; ``main(argv)`` in a process returns (the
    ``finally`` after it runs)."""
    ok = subprocess.run([sys.executable, "-m", "offboard", "check", "flights/yaw30.toml"], capture_output=True,
                        text=True, timeout=120, cwd=REPO)
    assert ok.returncode == 0 and ok.stdout.rstrip().endswith("flights/yaw30.toml: OK"), ok.stderr
    bad = subprocess.run([sys.executable, "-m", "offboard", "fly", str(tmp_path / "none.toml")], capture_output=True,
                         text=True, timeout=120, cwd=REPO)
    assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("offboard fly: error: ")
    lib = subprocess.run([sys.executable, "-c", "import sys\nfrom offboard.cli import main\ntry:\n"
                          "    rc = main(['check', 'flights/yaw30.toml'])\nfinally:\n    print('returned')\n"
                          "sys.exit(rc + 5)"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert lib.returncode == 5 and lib.stdout.rstrip().endswith("returned")


def test_the_mock_fcu_writes_its_statistics_and_exits_0(tmp_path):
    """``python -m mock_fcu --duration``: the stats file is whole and the exit status 0 (leave())."""
    stats = tmp_path / "stats.json"
    p = subprocess.run([sys.executable, "-m", "mock_fcu", "--api-local-port", "0", "--gcs-local-port", "0",
                        "--api-port", str(free_udp_port()), "--gcs-port", str(free_udp_port()),
                        "--duration", "0.3", "--stats-file", str(stats)], capture_output=True, text=True,
                       timeout=120, cwd=REPO)
    assert p.returncode == 0, p.stderr
    s = json.loads(stats.read_text())
    assert s["sim_time"] >= 0.3 and s["steps"] >= 300
    bad = subprocess.run([sys.executable, "-m", "mock_fcu", "--speed", "0"], capture_output=True, text=True,
                         timeout=120, cwd=REPO)
    assert bad.returncode == 1 and "--speed must be > 0" in bad.stderr
