"""What a user reads while and after flying: the live status line, the K_r warning, Ctrl-C.

- :func:`offboard.flight.runner.status_text` (pure): phase, time, the error to the setpoint
  (the step's target for ideal steps), yaw and its setpoint, what saturates (rotors, the
  position loop's tilt / thrust limit, the rate envelope), position, mode;
- a flight on the mock (lockstep, the real client over UDP): each status line's error is the
  log's ``|p - p_d|`` at that time; the Prop. 2.2 warning that opens every hierarchical flight
  is one short line on stderr, its long form in ``events.log``;
- Ctrl-C before the experiment: ``summary.json`` lists the yaw step as cut short (the summary
  said "yaw overshoot n/a (no yaw step)").
"""

from __future__ import annotations

import csv
import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from offboard.flight.runner import status_text

from _shared import REPO, shipped_flight

OFFBOARD = [sys.executable, "-m", "offboard"]


def test_status_text_fields():
    line = status_text("EXPERIMENT", 4.5, (-0.04, 2.34, -2.79), math.radians(134.2), (-0.04, 2.34, -2.79),
                       (0.0, 2.0, -2.5), math.radians(135.0), (1.0, 0.62, 0.998, 0.4), 1.0,
                       tilt_limited=True, mode="OFFBOARD", armed=True)
    err = math.dist((-0.04, 2.34, -2.79), (0.0, 2.0, -2.5)) * 100  # 44.9 cm
    assert f"{err:.1f}" == "44.9"
    assert line.startswith("EXPERIMENT t    4.50 s  to p_d   44.9 cm  yaw  +134.2 deg (sp  +135.0)  "
                           "sat 2 rotors, tilt")
    assert line.endswith("p ( -0.04  +2.34  -2.79) m  OFFBOARD armed")
    # the yaw setpoint is shown wrapped (the trajectory's is not: 225 deg is -135)
    assert "(sp  -135.0)" in status_text("EXPERIMENT", 1.0, (0, 0, -1), 0.0, (0, 0, -1), (0, 0, -1),
                                         math.radians(225.0), None)
    # nothing saturated; saturation 0.7 counts against 0.7 T_max
    line = status_text("SETTLE", 1.0, (0, 0, -1), 0.0, (0, 0, -1), (0, 0, -1), 0.0, (0.5, 0.5, 0.5, 0.5), 1.0,
                       mode="OFFBOARD", armed=True)
    assert "sat none" in line and "to p_d    0.0 cm" in line
    assert "sat 1 rotor " in status_text("EXPERIMENT", 1.0, (0, 0, -1), 0.0, (0, 0, -1), (0, 0, -1), 0.0,
                                         (0.5, 0.698, 0.5, 0.5), 0.7)
    line = status_text("EXPERIMENT", 1.0, (0, 0, -1), 0.0, (0, 0, -1), (0, 0, -1), 0.0, None,
                       thrust_limited=True, rate_clamped=True)
    assert "sat thrust, rate" in line
    # before the first command: no error, no setpoint yaw; no motor telemetry: unknown
    line = status_text("PREFLIGHT", 0.06, (0, 0, 0), 0.0, mode="HOLD")
    assert "to p_d     -     yaw    +0.0 deg  sat ?" in line and line.endswith("HOLD disarmed")


def _rows(run: Path):
    with open(run / "timeseries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["t"]) for r in rows])
    e = np.array([math.dist([float(r[k]) for k in "xyz"], [float(r[f"{k}_d"]) for k in "xyz"])
                  if r["x_d"] not in ("", "nan") else math.nan for r in rows])
    return t, e


@pytest.mark.slow
def test_status_lines_and_the_kr_warning_on_a_mock_flight(tmp_path):
    flight = shipped_flight("yaw30", tmp_path)
    proc = subprocess.run([*OFFBOARD, "fly", str(flight), "--mock", "--lockstep", "--logs", str(tmp_path / "logs")],
                          cwd=REPO, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    run = Path(proc.stdout.strip().splitlines()[-1])
    err_lines = proc.stderr.splitlines()
    # the K_r warning: one short line (it was 300 characters), the long form in the log only
    kr = [ln for ln in err_lines if "control.hierarchical.K_r: warning" in ln]
    assert len(kr) == 1 and len(kr[0]) - len(str(flight)) < 125, kr
    assert kr[0].endswith("equal eigenvalues [3, 3, 17] (Prop. 2.2 only warns; see the log)")
    assert "Proposition 2.2 assumes distinct" not in proc.stderr
    events = (run / "events.log").read_text()
    assert "Proposition 2.2 assumes distinct eigenvalues" in events and "locally exponentially stable" in events
    # status lines (every 2 s when stderr is not a terminal): phase, error, yaw, saturation
    pat = re.compile(r"^(\w+)\s+t\s+([\d.]+) s  to p_d\s+([\d.]+) cm  yaw\s+([+-][\d.]+) deg \(sp\s+([+-][\d.]+)\)"
                     r"  sat (\S.*?)\s+p \(")
    st = [m for m in map(pat.match, err_lines) if m]
    exp = [m for m in st if m.group(1) == "EXPERIMENT"]
    assert len(exp) >= 1, "\n".join(err_lines)
    t, e = _rows(run)
    for m in st:
        # the line's t is rounded to 10 ms and its sample may be a control step (4 ms) from the
        # nearest row: during the step the error moves ~1 cm in 5 ms (it failed once at 1.04 cm
        # off the nearest row), so the shown error must lie within the rows of t +- 9 ms (+ its 0.1 cm)
        ts, shown = float(m.group(2)), float(m.group(3))
        near = (np.abs(t - ts) <= 0.009) & np.isfinite(e)
        if near.any():
            lo, hi = float(e[near].min() * 100), float(e[near].max() * 100)
            assert lo - 0.15 <= shown <= hi + 0.15, (m.group(0), lo, hi)
    checked = 0
    for m in st:
        ts = float(m.group(2))
        k = int(np.argmin(np.abs(t - ts)))
        checked += abs(t[k] - ts) < 0.02 and math.isfinite(e[k])
    assert checked >= 1
    # after the 30 deg yaw step (t = 1 s into the experiment) the setpoint shown is 30 deg
    t0 = next(float(ln[1:ln.index("]")]) for ln in err_lines if "] EXPERIMENT " in ln)
    late = [m for m in exp if float(m.group(2)) > t0 + 1.1]
    assert late and all(m.group(5) == "+30.0" for m in late)


@pytest.mark.slow
def test_ctrl_c_before_the_yaw_step_reports_it_cut_short(tmp_path):
    flight = shipped_flight("yaw30", tmp_path)
    proc = subprocess.Popen([*OFFBOARD, "fly", str(flight), "--mock", "--lockstep", "--logs", str(tmp_path / "logs")],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 180
        for line in proc.stderr:  # interrupt while it hovers at the start point
            if "] SETTLE " in line:
                proc.send_signal(signal.SIGINT)
                break
            assert time.monotonic() < t_end
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    run = Path(out.strip().splitlines()[-1])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"].startswith("aborted"), summary["status"]
    (ys,) = summary["yaw_steps"]
    assert ys["t"] == 1.0 and ys["cut_short"] is True and ys["overshoot_pct"] is None
    from offboard.flight.config import load_flight
    from offboard.flight.metrics import summary_lines

    text = "\n".join(summary_lines(summary, load_flight(run / "flight.toml"), "pymavlink", summary["status"]))
    assert "no yaw step" not in text and "yaw overshoot      cut short (step at t = 1 s;" in text
