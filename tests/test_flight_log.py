"""Flight log: run folder contents, batching, crash survival (SIGKILL of a 250 Hz writer),
export of a truncated log, `offboard export` / `offboard plot`."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from offboard.control.so3 import euler_to_rot, expm_so3, rot_to_quat
from offboard.flight.config import load_flight
from offboard.flight.export import export_csv, read_run, read_timeseries
from offboard.flight.log import COLUMNS, DESIGN_COLUMNS, EXTRA_COLUMNS, FlightLog
from offboard.flight.plot import FIGURES, attitude_errors, plot_run

from _figures import record
from _shared import FakeClock

ROOT = Path(__file__).resolve().parents[1]
FLIGHTS = ROOT / "flights"
OFFBOARD = Path(sys.executable).with_name("offboard")


def make_row(k: int, t: float, phase: str = "EXPERIMENT") -> dict:
    """A row with every column, deterministic in k."""
    roll, pitch, yaw = 0.1 * math.sin(k / 50), 0.05 * math.cos(k / 40), math.radians(100) * math.tanh(k / 200)
    q = rot_to_quat(euler_to_rot(roll, pitch, yaw))
    row = {c: float(k) + 0.125 for c in COLUMNS if c not in ("mode", "phase")}
    row.update(t=t, qw=q[0], qx=q[1], qy=q[2], qz=q[3], roll=roll, pitch=pitch, yaw=yaw,
               roll_d=0.0, pitch_d=0.0, yaw_d=yaw, mode="OFFBOARD", phase=phase,
               x=0.01 * math.sin(k / 30), x_d=0.0, y=0.0, y_d=0.0, z=-1.0, z_d=-1.0,
               motor1=0.5, motor2=0.5, motor3=0.5, motor4=0.5 + 0.5 * (k % 100 < 10))
    return row


@pytest.fixture(scope="module")
def cfg():
    return load_flight(FLIGHTS / "yaw135.toml")


def test_run_folder_contents_and_round_trip(tmp_path, cfg):
    clock = FakeClock()
    log = FlightLog(cfg, tmp_path, mock=True, clock=clock, meta={"mock_cmd": "python -m mock_fcu"})
    assert log.path.parent == tmp_path and log.path.name.startswith("yaw135-")
    assert len(log.path.name) == len("yaw135-20260101T120000Z")
    log.event("TAKEOFF", "climbing", t=0.0)
    rows = [make_row(k, 0.004 * k) for k in range(500)]
    for row in rows:
        log.append(row)
        clock.now += 0.004
    log.event("LAND")
    summary = log.close(status="completed")
    # the file as flown is the same flight
    again = load_flight(log.path / "flight.toml", load_airframe=False)
    assert again == cfg
    meta = json.loads((log.path / "meta.json").read_text())
    assert meta["versions"]["numpy"] == np.__version__ and meta["versions"]["offboard"]
    assert {"pymavlink", "mavsdk"} <= set(meta["versions"])
    assert (meta["seed"], meta["link"], meta["transport"], meta["mock"]) == (1, cfg.link.url, "pymavlink", True)
    assert meta["airframe"]["body"]["mass"] == pytest.approx(0.31) and "plant" in meta["airframe"]
    assert meta["columns"] == list(COLUMNS) and meta["mock_cmd"] == "python -m mock_fcu"
    events = (log.path / "events.log").read_text().splitlines()
    assert [e.split()[2] for e in events] == ["TAKEOFF", "LAND", "CLOSED"]
    assert json.loads((log.path / "summary.json").read_text()) == summary
    assert summary["status"] == "completed" and summary["rows"] == 500
    assert summary["max_abs_x_cm"] == pytest.approx(100 * max(abs(r["x"]) for r in rows), rel=1e-8)
    # rows: every column back as written, to the 9 significant digits of the log
    header, cols, dropped = read_timeseries(log.path / "timeseries.csv")
    assert header == list(COLUMNS) and dropped == 0
    for c in COLUMNS:
        if c in ("mode", "phase"):
            assert list(cols[c]) == [r[c] for r in rows]
        else:
            np.testing.assert_allclose(cols[c], [r[c] for r in rows], rtol=1e-8, atol=1e-12, err_msg=c)


def test_rows_are_batched_and_flushed_every_flush_interval(tmp_path, cfg):
    clock = FakeClock()
    log = FlightLog(cfg, tmp_path, clock=clock, flush_interval=0.1)
    ts = log.path / "timeseries.csv"

    def lines_on_disk():
        return ts.read_text().count("\n") - 1

    assert lines_on_disk() == 0                      # header written at once
    for k in range(25):                               # 0 .. 0.096 s at 250 Hz: still in memory
        clock.now = 0.004 * k
        log.append(make_row(k, clock.now))
    assert lines_on_disk() == 0
    clock.now = 0.1                                   # 0.1 s since the last flush: one batch
    log.append(make_row(25, 0.1))
    assert lines_on_disk() == 26
    clock.now = 0.15
    log.append_values(tuple(make_row(26, 0.15)[c] for c in COLUMNS))
    assert lines_on_disk() == 26
    log.flush()
    assert lines_on_disk() == 27
    with pytest.raises(KeyError, match="colour"):
        FlightLog(cfg, tmp_path, clock=clock).append({"t": 0.0, "colour": 1})
    # absent columns are NaN, None becomes NaN
    log.append({"t": 1.0, "x": None, "mode": "HOLD"})
    log.close()
    _, cols, _ = read_timeseries(ts)
    assert math.isnan(cols["x"][-1]) and math.isnan(cols["motor1"][-1]) and cols["mode"][-1] == "HOLD"


WRITER = r"""
import sys, time
from offboard.flight.config import load_flight
from offboard.flight.log import COLUMNS, FlightLog
cfg = load_flight(sys.argv[1], load_airframe=False)
log = FlightLog(cfg, sys.argv[2])
print(log.path, flush=True)
row = {c: 0.5 for c in COLUMNS}
row.update(mode="OFFBOARD", phase="EXPERIMENT")
period = 1.0 / 250.0
k = 0
t_next = time.monotonic()
while True:
    row["t"] = time.monotonic()          # system-wide clock, comparable with the parent's
    row["x"] = float(k)
    log.append(row)
    k += 1
    t_next += period
    time.sleep(max(0.0, t_next - time.monotonic()))
"""


def test_log_survives_sigkill_of_a_250_hz_writer(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(FLIGHTS / "yaw135.toml"), str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        run = Path(proc.stdout.readline().strip())
        time.sleep(1.5)
        t_kill = time.monotonic()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (run / "summary.json").exists()
    r = read_run(run)
    assert r.summary is None and r.rows > 0
    t = r.columns["t"]
    x = r.columns["x"]
    # every row up to shortly before the kill is on disk: the writer flushes every 0.1 s (an idle
    # machine loses < 0.1 s); the bound leaves room for a writer descheduled on a loaded machine
    assert t[-1] >= t_kill - 0.4, (t_kill - t[-1])
    np.testing.assert_array_equal(x, np.arange(x.size))           # no row missing before that
    assert x.size >= 0.6 * 250 * 1.4                                # ~250 rows per second were written
    out = export_csv(r, tmp_path / "crash.csv")
    _, cols, dropped = read_timeseries(out)
    assert dropped == 0 and cols["x"].size == x.size
    record("log_sigkill_lost_ms", (t_kill - t[-1]) * 1e3, unit="ms")  # the rows the kill cost, in time


def test_export_of_a_truncated_log_without_summary(tmp_path, cfg):
    log = FlightLog(cfg, tmp_path, clock=FakeClock())
    for k in range(40):
        log.append(make_row(k, 0.004 * k))
    log.flush()
    ts = log.path / "timeseries.csv"
    complete = ts.read_text()
    # simulate a crash in the middle of a write: half a line at the end, no summary.json
    partial = "9.9,1.25,0.5,3"
    with open(ts, "a") as fh:
        fh.write(partial)
    r = read_run(log.path)
    assert (r.rows, r.truncated, r.dropped, r.summary) == (40, True, 1, None)
    out = export_csv(r)
    assert out == log.path / f"{log.path.name}.csv"
    lines = out.read_text().splitlines()
    assert lines[0].split(",") == list(DESIGN_COLUMNS) + list(EXTRA_COLUMNS)
    assert len(lines) == 41
    # values copied as logged
    logged = complete.splitlines()
    assert lines[1:] == logged[1:]
    # DESIGN columns come first even if the log has them in another order, missing ones are NaN
    other = tmp_path / "other"
    other.mkdir()
    (other / "timeseries.csv").write_text("phase,t,x,mode,extra\nEXPERIMENT,0.0,1.5,OFFBOARD,7\n"
                                          "EXPERIMENT,0.004,1.6,OFFBOARD,8\n")
    out = export_csv(other)
    head, row1 = out.read_text().splitlines()[:2]
    assert head.split(",") == list(DESIGN_COLUMNS) + ["phase", "extra"]
    vals = dict(zip(head.split(","), row1.split(",")))
    assert (vals["t"], vals["x"], vals["mode"], vals["phase"], vals["extra"], vals["y"]) == \
        ("0.0", "1.5", "OFFBOARD", "EXPERIMENT", "7", "nan")


def test_offboard_export_command_prints_the_csv_path_last(tmp_path, cfg):
    log = FlightLog(cfg, tmp_path, clock=FakeClock())
    for k in range(30):
        log.append(make_row(k, 0.004 * k))
    log.flush()  # no close: as after a crash
    with open(log.path / "timeseries.csv", "a") as fh:
        fh.write("0.12,3")
    out_file = tmp_path / "exported.csv"
    p = subprocess.run([str(OFFBOARD), "export", str(log.path), "--csv", "--out", str(out_file), "--metrics"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == str(out_file)
    assert "dropped" in p.stderr and "no summary.json" in p.stderr
    metrics = json.loads(p.stdout[: p.stdout.rindex("}") + 1])
    assert metrics["experiment"]["rows"] == 30
    assert len(out_file.read_text().splitlines()) == 31
    p = subprocess.run([str(OFFBOARD), "export", str(tmp_path / "nothing")], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "not a run folder" in p.stderr


def test_attitude_errors_recover_known_rotations():
    rng = np.random.default_rng(3)
    n = 50
    eul = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-3, 3, n)])
    theta = rng.normal(size=(n, 3))
    theta *= (rng.uniform(0, 3.0, n) / np.linalg.norm(theta, axis=1))[:, None]   # angles up to 3 rad
    q = np.array([rot_to_quat(euler_to_rot(*e) @ expm_so3(th)) for e, th in zip(eul, theta)])
    got, index = attitude_errors(q, eul)
    np.testing.assert_allclose(got, theta, atol=1e-9)
    R_e = [expm_so3(th) for th in theta]
    np.testing.assert_allclose(index, [0.25 * np.linalg.norm(R - np.eye(3)) for R in R_e], atol=1e-12)  # (5.3)
    assert np.all(index <= 1 / math.sqrt(2) + 1e-12)


def test_plot_run_and_offboard_plot(tmp_path, cfg, capsys):
    log = FlightLog(cfg, tmp_path, mock=True, clock=FakeClock())
    for k in range(300):
        log.append(make_row(k, 0.004 * k, phase="TAKEOFF" if k < 50 else "EXPERIMENT"))
    log.close()
    from offboard.cli import main

    assert main(["plot", str(log.path), "--out", str(tmp_path / "png"), "--dpi", "50"]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / "png" / f"{f}.png") for f in FIGURES]
    for f in printed:
        data = Path(f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    # the default folder, and the whole flight
    paths = plot_run(log.path, all_phases=True, dpi=40)
    assert [p.parent for p in paths] == [log.path / "plots"] * len(FIGURES)
    assert main(["plot", str(tmp_path / "missing")]) == 2
