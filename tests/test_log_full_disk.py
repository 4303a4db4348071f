"""A full or failing log disk (issue 12, point 5) and a bad ``--logs`` root (point 7).

The file-system tests run on real small tmpfs mounts (``mount -t tmpfs -o size=...``; the tests
are skipped with the reason when the mount is refused, e.g. not root): a full tmpfs fails
``write`` with ``ENOSPC`` exactly as a full SD card of a companion computer does.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from offboard.flight.config import load_flight
from offboard.flight.export import read_run, read_timeseries
from offboard.flight.log import COLUMNS, FlightLog, LogRootError, estimate_log_bytes, prepare_log_root, run_folder_name

from _figures import record
from _shared import REPO, FakeClock, shipped_flight

OFFBOARD = Path(sys.executable).with_name("offboard")


@pytest.fixture(scope="module")
def cfg():
    return load_flight(REPO / "flights" / "yaw30.toml", load_airframe=False)


def _row(k: int) -> tuple:
    return tuple("OFFBOARD" if c == "mode" else "EXPERIMENT" if c == "phase" else
                 (0.004 * k if c == "t" else 0.123456789 * (i + 1) + k) for i, c in enumerate(COLUMNS))


@pytest.fixture
def tmpfs(tmp_path):
    """``tmpfs(size)``: a fresh tmpfs of ``size`` (e.g. "200k") mounted in tmp_path."""
    mounted = []

    def make(size: str) -> Path:
        d = tmp_path / f"fs{len(mounted)}"
        d.mkdir()
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                           capture_output=True, text=True)
        if p.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs (needs root): {p.stderr.strip()}")
        mounted.append(d)
        return d

    yield make
    for d in reversed(mounted):
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(folder: Path, leave: int = 0) -> Path:
    """Fill the file system of ``folder`` with a filler file, leaving about ``leave`` bytes."""
    filler = folder / "filler"
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    with open(filler, "wb") as fh:
        try:
            fh.write(b"\0" * max(0, free - leave))
            fh.flush()
        except OSError:
            pass
    return filler


def _fly_rows(log: FlightLog, clock: FakeClock, k0: int, n: int) -> None:
    for k in range(k0, k0 + n):
        clock.now = 0.004 * k
        log.append_values(_row(k))


# ---------------------------------------------------------------------------------------- FlightLog
def test_full_disk_drops_rows_warns_once_and_still_writes_the_summary(tmpfs, cfg):
    root = tmpfs("200k")
    warnings: list[str] = []
    clock = FakeClock()
    log = FlightLog(cfg, root, clock=clock, warn=warnings.append)
    log.event("TAKEOFF", "climbing", t=0.0)
    _fly_rows(log, clock, 0, 5000)                 # 20 s at 250 Hz: ~1.8 MB, the disk holds ~0.1 MB
    log.event("LAND", "landing", t=20.0)            # an event on a full disk: no exception
    assert log.lost_rows > 4000 and isinstance(log.lost_rows, int)
    assert "No space left on device" in log.write_error
    summary = log.close(summary={"flight": {"name": "yaw30"}}, status="completed")
    # one warning line, with the flight time of the failure and the errno text
    assert len(warnings) == 1 and "\n" not in warnings[0], warnings
    assert "log write failed at t=" in warnings[0] and "[Errno 28]" in warnings[0]
    _, cols, dropped = read_timeseries(log.path / "timeseries.csv")
    on_disk = cols["t"].size
    assert dropped == 0                              # no half line: a short write is cut back
    assert on_disk + log.lost_rows == 5000 and on_disk > 100
    assert summary["log_lost_rows"] == log.lost_rows and summary["rows"] == 5000
    assert summary["log_write_error"] == log.write_error
    assert summary["summary_written"] is True        # the space reserve made room for it
    assert json.loads((log.path / "summary.json").read_text()) == summary
    gaps = summary["log_gaps"]
    assert gaps[0][0] == pytest.approx(cols["t"][-1] + 0.004) and gaps[-1][1] == pytest.approx(0.004 * 4999)
    assert sum(g[2] for g in gaps) == log.lost_rows
    # the events written late are in order, the CLOSED one last
    states = [ln.split()[2] for ln in (log.path / "events.log").read_text().splitlines()]
    assert states[0] == "TAKEOFF" and "LAND" in states and states[-1] == "CLOSED"
    assert summary["log_lost_events"] == log.lost_events == 0
    assert not any(p.name.startswith(".") for p in log.path.iterdir())   # the reserve is gone


def test_disk_freed_mid_flight_resumes_within_a_second_and_retries_are_rare(tmpfs, cfg):
    # room after the freeing for the 500 rows that follow (2 s at about 460 bytes a row, the
    # motors_age_ms column included: 400k left the last 17 rows without room, a second hole)
    root = tmpfs("512k")
    warnings: list[str] = []
    clock = FakeClock()
    log = FlightLog(cfg, root, clock=clock, warn=warnings.append)
    _fly_rows(log, clock, 0, 250)                    # 1 s written
    filler = _fill(root)
    _fly_rows(log, clock, 250, 2500)                 # 10 s of a full disk
    assert log.lost_rows > 2000
    # at most one try a second (10 s: <= 11 failed writes), never one per row or per batch
    assert 1 <= log.write_failures <= 11, log.write_failures
    log.event("ABORT", "geofence", t=11.0)           # queued while the disk is full
    filler.unlink()
    _fly_rows(log, clock, 2750, 500)                 # the disk has room again
    out = log.close(summary={}, status="completed")
    assert len(warnings) == 1, warnings            # the resumption is an events.log line
    _, cols, dropped = read_timeseries(log.path / "timeseries.csv")
    t = cols["t"]
    assert dropped == 0 and t.size + log.lost_rows == 3250
    (g0, g1, n), = out["log_gaps"]                  # one hole, the rest is there
    # the hole starts with the batch still in memory when the disk filled (<= flush_interval)
    assert 1.0 - 0.1 - 1e-9 <= g0 <= 1.0 + 1e-9 and n == log.lost_rows
    assert t[-1] == pytest.approx(0.004 * 3249)      # everything after the resume is on disk
    assert g1 - 11.0 < 1.0 + 0.1                     # resumed within a retry interval of the freeing
    events = (log.path / "events.log").read_text()
    assert "ABORT geofence" in events and "LOG log write failed: [Errno 28]" in events
    assert f"LOG log writes resumed: {n} rows lost, t = {g0:.3f} .. {g1:.3f} s" in events
    assert events.index("log write failed") < events.index("ABORT geofence") < events.index("resumed")
    assert out["log_lost_events"] == 0


def test_full_disk_without_room_for_the_summary_never_raises(tmpfs, cfg):
    # inodes for the root, the run folder and its 4 files only: no space reserve can be made
    # and no summary.json created, the blocks fill up with rows
    root = tmpfs("300k,nr_inodes=6")
    clock = FakeClock()
    warnings: list[str] = []
    log = FlightLog(cfg, root, clock=clock, warn=warnings.append)
    assert sorted(p.name for p in log.path.iterdir()) == ["events.log", "flight.toml", "meta.json",
                                                          "timeseries.csv"]
    _fly_rows(log, clock, 0, 3000)
    log.event("ABORT", "stale telemetry", t=12.0)
    out = log.close(status="aborted: stale telemetry")    # default summary: read back from the disk
    assert out["summary_written"] is False and out["status"] == "aborted: stale telemetry"
    assert out["log_lost_rows"] == log.lost_rows >= 1500
    # LOG (the failure), ABORT and CLOSED: on disk (short event lines can fit in the file's last
    # block, which the cut-back rows left partly free) or counted as lost
    states = [ln.split()[2] for ln in (log.path / "events.log").read_text().splitlines()]
    assert out["log_lost_events"] == log.lost_events == 3 - len(states)
    assert states == ["LOG", "ABORT", "CLOSED"][: len(states)]
    assert "No space left on device" in out["log_write_error"]
    assert out["experiment"]["rows"] + log.lost_rows == 3000   # the summary of what is on disk
    assert len(warnings) == 1
    assert sorted(p.name for p in log.path.iterdir()) == ["events.log", "flight.toml", "meta.json",
                                                          "timeseries.csv"]


def test_summary_path_taken_is_reported_not_raised(tmp_path, cfg):
    log = FlightLog(cfg, tmp_path, clock=FakeClock(), warn=lambda m: None)
    (log.path / "summary.json").mkdir()
    out = log.close(summary={"a": 1})
    assert out["summary_written"] is False and out["a"] == 1 and out["log_lost_rows"] == 0
    assert out["log_write_error"] is None or "summary.json" in out["log_write_error"]


def test_full_disk_at_start_is_one_line_error(tmpfs, cfg):
    root = tmpfs("64k")
    _fill(root)
    with pytest.raises(LogRootError) as ei:
        FlightLog(cfg, root, clock=FakeClock())
    msg = str(ei.value)
    assert "\n" not in msg and str(root) in msg and "No space left" in msg
    assert sorted(p.name for p in root.iterdir()) == ["filler"]   # nothing half made is left


def test_row_cost_is_unchanged(tmp_path, cfg):
    """The hot path: append_values a row (tuple, list append, clock read) and the batch write.
    Before this change: 0.55 us/row append, 17.5 us/row flush (idle machine); bounds wide."""
    log = FlightLog(cfg, tmp_path, flush_interval=1e9)
    row = _row(1)
    n = 20000
    best_app = best_fl = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _k in range(n):
            log.append_values(row)
        t1 = time.perf_counter()
        log.flush()
        t2 = time.perf_counter()
        best_app, best_fl = min(best_app, (t1 - t0) / n), min(best_fl, (t2 - t1) / n)
    log.close(summary={})
    print(f"append {best_app * 1e6:.3f} us/row, flush {best_fl * 1e6:.3f} us/row")
    assert best_app < 5e-6 and best_fl < 100e-6
    record("log_append_us_per_row", best_app * 1e6, unit="us")  # docs/reliability.md, section 4
    record("log_flush_us_per_row", best_fl * 1e6, unit="us")


# ---------------------------------------------------------------------------------- the log root
def test_prepare_log_root_refuses_what_is_not_a_writable_directory(tmp_path, tmpfs):
    made = prepare_log_root(tmp_path / "a" / "b")
    assert made == tmp_path / "a" / "b" and made.is_dir()
    f = tmp_path / "file"
    f.write_text("x")
    cases = {
        str(f): "is a file, not a directory",
        str(f / "sub"): "is a file, not a directory",
        "/proc/foo": "/proc",
        "/sys/offboard-logs": "/sys",
        "/dev/null": "character device",
    }
    small = tmpfs("64k")
    cases[str(small)] = "free"
    ro = tmpfs("1m")
    subprocess.run(["mount", "-o", "remount,ro", str(ro)], check=True)
    cases[str(ro)] = "Read-only file system"
    for path, reason in cases.items():
        with pytest.raises(LogRootError) as ei:
            prepare_log_root(path)
        msg = str(ei.value)
        assert msg.startswith(f"--logs {path}: ") and reason in msg and "\n" not in msg, msg
    assert not Path("/proc/foo").exists() and f.read_text() == "x"
    subprocess.run(["mount", "-o", "remount,rw", str(ro)], check=True)


def test_prepare_log_root_warns_below_the_flight_estimate(tmpfs):
    need = estimate_log_bytes(250.0, 20.0)
    # a yaw30 flight (19 s of rows at 250 Hz) wrote 1.72 MB of timeseries.csv and as much CSV,
    # and flight.ulg at 433 bytes a row (offboard.flight.ulog)
    wrote = 2 * 1.72e6 + 4747 * 433
    assert wrote < need < wrote * 1.5
    assert estimate_log_bytes(250.0, 20.0, ulog=False) < need - 250 * 20 * 400
    root = tmpfs("1m")
    warnings: list[str] = []
    assert prepare_log_root(root, need_bytes=need, warn=warnings.append) == root
    assert len(warnings) == 1 and str(root) in warnings[0] and "free" in warnings[0]
    warnings.clear()
    prepare_log_root(root, need_bytes=100_000, warn=warnings.append)
    assert warnings == []


def test_run_folder_of_a_long_or_odd_flight_name(tmp_path, cfg):
    start = None
    for name in ("x" * 300, "é" * 200, "a/b/../c", "..", "\x00ab\n"):
        c = dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, name=name))
        log = FlightLog(c, tmp_path, clock=FakeClock(), start=start)
        start = log.start
        assert log.path.parent == tmp_path and len(log.path.name.encode()) <= 255
        assert "/" not in log.path.name and "\x00" not in log.path.name and log.path.name not in (".", "..")
        log.close(summary={})
    # the same name and second twice: a suffix, not an error
    log1 = FlightLog(cfg, tmp_path, clock=FakeClock(), start=start)
    log2 = FlightLog(cfg, tmp_path, clock=FakeClock(), start=start)
    assert log2.path.name == log1.path.name + "-2"
    assert len(run_folder_name("y" * 1000, start).encode()) <= 255


# ---------------------------------------------------------------------------------------- e2e
def test_fly_on_a_full_log_disk_lands_with_one_warning_and_counts_the_loss(tmpfs, tmp_path):
    root = tmpfs("200k")
    flight = shipped_flight("yaw30", tmp_path / "f")
    p = subprocess.run([str(OFFBOARD), "fly", str(flight), "--mock", "--lockstep", "--logs", str(root)],
                       capture_output=True, text=True, timeout=180)
    err = p.stderr
    assert "Traceback" not in err and "OSError" not in err, err[-3000:]
    # stderr has the status lines (the runner prints the log's warning as a WARNING event) and
    # the lines of offboard itself (not the flight file's warnings): the free space below the
    # estimate, the CSV export that does not fit either, the exit status, maybe a real-time one
    lines = err.splitlines()
    assert sum("log write failed at t=" in ln for ln in lines) == 1, err
    said = [ln for ln in lines if ln.startswith("offboard") and str(flight) not in ln]
    assert 2 <= len(said) <= 5, said
    assert any(f"--logs {root}: 0.20 MiB free" in ln for ln in said), said
    run = Path(p.stdout.strip().splitlines()[-1])
    assert run.parent == root
    events = (run / "events.log").read_text()
    assert "LANDED" in events or "DISARMED" in events, events
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed"
    assert summary["log_lost_rows"] > 1000 and "No space left" in summary["log_write_error"]
    r = read_run(run)
    assert r.rows + summary["log_lost_rows"] == summary["rows"]
    # about one failed write a second of the flight (rows and events share the retry time), not
    # one per row (~250/s before)
    assert 1 <= summary["log_write_failures"] <= summary["wall_duration_s"] + 4, summary
    print(f"lost {summary['log_lost_rows']} of {summary['rows']} rows, {summary['log_write_failures']} failed "
          f"writes in {summary['wall_duration_s']:.1f} s")
    # exit 3: completed, but the log is incomplete (engineer B's rule, offboard/flight/runner.py;
    # update here if that rule changes)
    assert p.returncode == 3, (p.returncode, err)
    # the CSV export that did not fit left nothing half written
    assert not list(run.glob("*.tmp")) and not list(run.glob(".*"))
    record_full_disk_flight(p.returncode, err, summary)


def record_full_disk_flight(rc: int, err: str, summary: dict) -> None:
    """docs/reliability.md, section 4: what a yaw30 flight on a 200 KiB log disk lost (also
    recorded by tests/test_full_disk.py: the document quotes the range)."""
    m = re.search(r"log write failed at t=([0-9.]+) s", err)
    record("fulldisk_first_failure_t_s", float(m.group(1)), unit="s")
    record("fulldisk_lost_rows", summary["log_lost_rows"])
    record("fulldisk_rows", summary["rows"])
    record("fulldisk_write_failures", summary["log_write_failures"])
    record("fulldisk_wall_s", summary["wall_duration_s"], unit="s")
    record("fulldisk_warning_lines", sum("log write failed at t=" in ln for ln in err.splitlines()))
    record("fulldisk_exit", rc)


def test_abort_on_a_full_log_disk_lands_and_its_events_reach_the_log(tmpfs, tmp_path):
    """A SIGINT (``[safety] on_interrupt = "land"``) once the disk is full: the abort's events and
    LAND commands must not raise (they did, and ended the LAND retry loop); they wait in memory
    and are written at close, when the space reserve is released."""
    root = tmpfs("200k")
    flight = shipped_flight("yaw30", tmp_path / "f")
    proc = subprocess.Popen([str(OFFBOARD), "fly", str(flight), "--mock", "--lockstep", "--logs", str(root)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    err_lines = []
    try:
        for line in proc.stderr:          # the status lines; the log's failure is one of them
            err_lines.append(line)
            if "log write failed at t=" in line:
                proc.send_signal(signal.SIGINT)
                break
        out, rest = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = "".join(err_lines) + rest
    assert "Traceback" not in err and "OSError" not in err, err[-3000:]
    assert sum("log write failed at t=" in ln for ln in err.splitlines()) == 1, err
    run = Path(out.strip().splitlines()[-1])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"].startswith("aborted: "), summary["status"]
    assert summary["log_lost_rows"] > 500
    states = [ln.split()[2] for ln in (run / "events.log").read_text().splitlines()]
    # the abort came after the failure, and its events are on disk, in order, up to CLOSED
    assert "LOG" in states and "INTERRUPT" in states and states[-1] == "CLOSED", states
    assert states.index("LOG") < states.index("INTERRUPT")
    assert "ABORTED" in states and ("DISARMED" in states or "LANDED" in states), states
    assert summary["log_lost_events"] == 0
    assert proc.returncode == 1, (proc.returncode, err)   # aborted (engineer B's exit codes)
