"""``offboard fly`` with a log disk that is full, or fills during the flight (issue 12, point 5).

The log root is a small tmpfs (``mount -t tmpfs -o size=200k``; the test needs root, and is
skipped with the reason when the mount is not permitted), unmounted in the teardown. The
flight itself is the real client against the real mock FCU in lockstep.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_log_full_disk import record_full_disk_flight

from _shared import shipped_flight

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard"]


@pytest.fixture
def small_disk(tmp_path):
    """A 200 KiB tmpfs, mounted for the test and unmounted after it."""
    d = tmp_path / "small"
    d.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(d)],
                           capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        pytest.skip(f"cannot mount a tmpfs: {exc}")
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root): {r.stderr.strip() or r.returncode}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], capture_output=True, timeout=10)
        subprocess.run(["umount", "-l", str(d)], capture_output=True, timeout=10)


def _fly(flight: Path, logs: Path, timeout: float = 120.0):
    p = subprocess.run([*OFFBOARD, "fly", str(flight), "--mock", "--lockstep", "--logs", str(logs)],
                       cwd=REPO, capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


@pytest.mark.slow
def test_a_log_disk_that_fills_up_mid_flight_costs_rows_not_the_flight(tmp_path, small_disk):
    """yaw30 writes about 1.7 MB of rows; on 200 KiB the disk is full during the take-off.
    The flight completes (the setpoint goes out before its row), one WARNING line says the log
    cannot be written, no traceback, summary.json says how many rows were lost, and the exit
    code is 3: completed, log incomplete (before: ~250 tracebacks per second, exit 1, no
    summary)."""
    flight = shipped_flight("yaw30", tmp_path, "disk")
    rc, out, err = _fly(flight, small_disk)
    lines = out.strip().splitlines()
    print(f"\nexit {rc}; stderr lines: {len(err.splitlines())}")
    assert "Traceback" not in err, err[-3000:]
    assert rc == 3, err[-3000:]
    run_dir = Path(lines[-1])
    assert run_dir.parent == small_disk
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"status {summary['status']}; rows {summary['rows']}, lost {summary['log_lost_rows']} rows, "
          f"{summary['log_lost_events']} events; {summary['log_write_error']}")
    assert summary["status"] == "completed"
    # (all rows can be lost: the first buffered write may already not fit, as in 1 of 3 runs)
    assert summary["log_lost_rows"] > 1000 and summary["log_lost_rows"] <= summary["rows"]
    assert "No space left on device" in str(summary["log_write_error"])
    assert summary["log_complete"] is False
    # the log warning is said once, not per row
    log_warnings = [ln for ln in err.splitlines() if "WARNING" in ln and "log" in ln]
    assert 1 <= len(log_warnings) <= 2, log_warnings
    assert any(ln.startswith("  log                INCOMPLETE: ") for ln in lines), lines
    assert "exit code 3" in err
    events = (run_dir / "events.log").read_text()
    assert " CLOSED completed" in events
    record_full_disk_flight(rc, err, summary)  # docs/reliability.md, section 4


def test_a_full_log_disk_at_start_is_one_line_and_nothing_flies(tmp_path, small_disk):
    """The disk is full before the flight: one line, exit 2, no mock started, nothing written."""
    with open(small_disk / "filler", "wb") as fh:
        try:
            fh.write(b"\0" * (200 * 1024))
        except OSError:
            pass
    flight = shipped_flight("yaw30", tmp_path, "fullstart")
    rc, out, err = _fly(flight, small_disk, timeout=60)
    assert rc == 2
    assert out == ""
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"offboard fly: error: --logs {small_disk}: "), err
    assert [p.name for p in small_disk.iterdir()] == ["filler"]
