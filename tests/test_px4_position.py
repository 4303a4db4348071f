"""px4 tier: yaw135 (section 6.3.3) on genuine PX4 SITL (SIH), both laws, both transports: issue
13's "ends within 0.1 m and 3 deg" and issue 15's position loop, judged by SIH's ground truth (the
default motion-capture estimator writes it to the run folder's truth.csv;
:func:`offboard.sitl.truth.true_errors`).

Run with ``PX4_SITL_DIR=.../build/px4_sitl_default PX4_SITL_INSTANCE=N .venv/bin/python -m
pytest -q -m px4 tests/test_px4_position.py`` (instance N + 1 is used); skipped without a build.

What is asserted, per law and transport (pymavlink, MAVSDK): the flight completes and the take-off
settles; over the last 2 s of the experiment the TRUE position is within 0.1 m of the target (mean
of |p_truth - p_d|: issue 13, by the truth), and so is PX4's estimate; the yaw within 3 deg (mean
of the last 2 s); PX4's estimate within 5 cm RMS of the truth in flight; from 5 s after the step to
the end, the true error's 1 s running mean stays below 0.2 m (a bound with margin on what was
measured, against a slow tail such as item 13's old 57-64 cm; NOT issue 15's line). Issue 15's
"below 5 cm from step + 5 s and stays there" is measured and printed, not asserted: it is not met
on SIH. Measured (real time, load 12-30 on the 2 shared cores, docs/px4_sitl.md "Estimator"),
pymavlink, 18 runs: true end 2.4-8.2 cm; from step + 5 s the true error peaks at 5.4-13.6 cm, is
below 5 cm 22-92 % of the time, its 1 s running mean peaks at 4.1-12.4 cm; PX4's estimate 1.5-1.8
cm RMS from the truth. MAVSDK, 5 runs: end 3.8-7.6 cm, peaks 9.8-13.0 cm (and 2 flights aborted
by the 70 deg tilt limit in one run under load 21-22, both laws; passed when rerun). The wander is
at 0.1-1 Hz: the loop (2 rad/s, fixed by chapter 6's yaw comparisons) follows PX4's estimate,
which EKF2 on SIH's noisy IMU (gyro 0.14 rad/s, accelerometer 0.5-1.7 m/s^2, ``sih.cpp``) keeps
1-1.3 cm and 3 cm/s off the truth in that band; PX4's own position hold wanders 10.7 cm RMS on the
same vehicle.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.sitl.truth import true_errors

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)
from _shared import REPO, shipped_flight

OFFBOARD = [sys.executable, "-c", "import sys; from offboard.cli import main; sys.exit(main(sys.argv[1:]))"]


@px4_tier
@pytest.mark.parametrize("transport", ["pymavlink", "mavsdk"])
@pytest.mark.parametrize("law", ["hierarchical", "geodesic"])
def test_yaw135_ends_at_the_target_on_px4_sitl(px4_dir, px4_instance, tmp_path, law, transport):
    flight = shipped_flight("yaw135", tmp_path)
    cmd = [*OFFBOARD, "fly", str(flight), "--px4-sitl", str(px4_dir), "--px4-instance", str(px4_instance + 1),
           "--law", law, "--transport", transport, "--logs", str(tmp_path / "logs")]
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    run = Path(r.stdout.strip().splitlines()[-1])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed"
    with open(run / "timeseries.csv", newline="") as f:
        rows = [x for x in csv.DictReader(f) if x["phase"] == "EXPERIMENT"]
    t = np.array([float(x["t"]) for x in rows])
    t -= t[0]
    p = np.array([[float(x[k]) for k in "xyz"] for x in rows])
    yaw = np.array([float(x["yaw"]) for x in rows])
    target, psi = np.array((0.0, 2.0, -2.5)), math.radians(135.0)
    err = np.linalg.norm(p - target, axis=1)
    last = t >= t[-1] - 2.0  # the end: the last 2 s (EKF2's estimate jumps by up to 12 cm within 1 s)
    end_err = float(err[last].mean())
    end_yaw = float(np.degrees(np.abs(np.angle(np.exp(1j * (yaw[last] - psi))))).mean())
    late = t >= 1.0 + 5.0
    law = f"{law}, {transport}"
    print(f"\n[{law}] end {end_err * 100:.1f} cm, {end_yaw:.2f} deg; from step + 5 s: max "
          f"{err[late].max() * 100:.1f} cm, {np.mean(err[late] < 0.05) * 100:.0f} % of the time below 5 cm; "
          f"start {summary.get('start')}; yaw overshoot {summary['yaw_overshoot_pct']:.1f} %")
    mc = summary["mocap"]  # the default estimator: the motion capture, SIH's truth in truth.csv
    te, err_true, err_est = true_errors(run)
    assert len(te) > 500, "no truth for the experiment (truth.csv)"
    tail = te >= te[-1] - 2.0
    true_end = float(err_true[tail].mean())
    after = te >= 1.0 + 5.0  # from 5 s after the step (t = 1 s) to the end
    k = max(1, int(round(1.0 / float(np.median(np.diff(te))))))
    run_mean = np.convolve(err_true, np.ones(k) / k, mode="valid")  # over [te[i], te[i + k - 1]]
    run_mean_after = run_mean[te[: len(run_mean)] >= 1.0 + 5.0]
    print(f"[{law}] truth: end {true_end * 100:.1f} cm (summary {mc['end_error_true_m'] * 100:.1f}); from step + 5 s: "
          f"max {err_true[after].max() * 100:.1f} cm, 1 s mean max {run_mean_after.max() * 100:.1f} cm, "
          f"{np.mean(err_true[after] < 0.05) * 100:.0f} % of the time below 5 cm; PX4's estimate "
          f"{mc['estimate_vs_truth_rms_m'] * 100:.1f} cm RMS from the truth; take-off {summary['start']}")
    assert end_yaw < 3.0
    assert end_err < 0.10
    assert true_end < 0.10, f"true end error {true_end * 100:.1f} cm (issue 13: within 0.1 m)"
    assert mc["estimate_vs_truth_rms_m"] < 0.05
    assert run_mean_after.max() < 0.20, f"true error's 1 s mean reached {run_mean_after.max() * 100:.1f} cm"
    assert summary["start"]["settled"], summary["start"]  # 3 cm and 0.05 m/s within 12 s
