"""A lockstep flight with the compiled kernels (``offboard.native``: the MAVLink codec and reader,
the log-row formatter, the control law when built) against the same flight on the pure-Python
reference path (``OFFBOARD_NATIVE=0``), side by side as two ``offboard fly --mock --lockstep``
processes: every logged number from the ARM row through the descent is the same, bit for bit (as
tests/test_fly_e2e.py asserts for two runs of one path), and so are the summary's figures."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-c", "import sys; from offboard.cli import main; sys.exit(main(sys.argv[1:]))"]

FLIGHT = """[flight]
name = "native"
duration = 3.0
settle_time = 0.5
[control]
law = "hierarchical"
[control.command_filter]
omega_n = 30.0
[control.hierarchical]
K_r = [3.0, 3.1, 17.0]
[trajectory]
kind = "steps"
start = [0.0, 0.0, -1.0]
[[trajectory.steps]]
t = 0.5
position = [0.5, 0.0, -1.2]
yaw_deg = 60.0
[safety]
telemetry_timeout = 1.0  # lockstep on a shared machine
"""


def test_native_and_python_lockstep_flights_are_identical(tmp_path):
    pytest.importorskip("offboard.native._codec", reason="compiled kernels not built (make native)")
    flight = tmp_path / "native.toml"
    flight.write_text(FLIGHT, encoding="utf-8")
    procs = []
    for native in ("1", "0"):
        env = dict(os.environ, OFFBOARD_NATIVE=native)
        cmd = [*OFFBOARD, "fly", str(flight), "--logs", str(tmp_path / f"logs{native}"), "--mock", "--lockstep"]
        procs.append(subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                      text=True))
    runs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=180)
            assert p.returncode == 0, err[-2000:]
            run_dir = Path(out.strip().splitlines()[-1])
            rows = list(csv.reader(open(run_dir / "timeseries.csv", encoding="utf-8")))
            head, body = rows[0], rows[1:]
            ip = head.index("phase")
            first = next(k for k, r in enumerate(body) if r[ip] == "ARM")
            last = max(k for k, r in enumerate(body) if r[ip] == "LAND")
            # wall-clock columns and the 1 Hz heartbeat's mode differ between any two runs
            keep = [j for j, h in enumerate(head) if h not in ("t", "mode", "state_age_ms", "step_us")]
            runs.append(([[r[j] for j in keep] for r in body[first:last + 1]],
                         sum(1 for r in body if r[ip] == "EXPERIMENT"),
                         json.loads((run_dir / "summary.json").read_text())))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    (a, na, sa), (b, nb, sb) = runs
    assert na == nb > 600
    assert abs(len(a) - len(b)) <= 25  # the touchdown's 10 Hz landed state (tests/test_fly_e2e.py)
    diff = [(k, x, y) for k, (x, y) in enumerate(zip(a, b)) if x != y]
    assert not diff, f"{len(diff)} of {len(a)} rows differ, the first: {diff[0]}"
    for k in ("yaw_overshoot_pct", "max_abs_x_cm", "pos_err_mean_cm", "pos_err_rms_cm"):
        assert sa[k] == sb[k], k
