"""px4 tier: the shipped step flights (yaw30, yaw120, yaw90_sat70, yaw135: sections 6.2.4, 6.3.3) on
genuine PX4 SITL (SIH), judged by SIH's ground truth (the default motion-capture estimator writes it
to the run folder's truth.csv; :func:`offboard.sitl.truth.true_errors`): issue 13's "ends within
0.1 m and 3 deg" and issue 15's position loop.

Run with ``PX4_SITL_DIR=.../build/px4_sitl_default PX4_SITL_INSTANCE=N .venv/bin/python -m
pytest -q -m px4 tests/test_px4_position.py`` (instance N is used); skipped without a build.
18 PX4 flights of 45-55 s (:data:`MATRIX`): every step flight x both laws x both transports on the motion
capture, yaw135 x both laws on PX4's estimate.

Every flight: it completes and the take-off settles; over the last 2 s the TRUE position is within
0.1 m of the target (mean of |p_truth - p_d|), and so is the flown position; the yaw within 3 deg;
the flown position within 5 cm RMS of the truth in flight.

On the motion capture (``link.position_source = "mocap"``: the relay's poses straight into our
position loop, :mod:`offboard.flight.mocap`; the thesis's configuration, section 6.3.1: OptiTrack
poses to the companion computer), issue 15's line: from 5 s after the step to the end every true
error sample (SIH's truth, ~100 Hz) stays below 5 cm (and so does its 1 s running mean), and per
axis with a step the true position passes the target by at most 5 % of the step.

Measured 2026-12-21 15:15-15:23 (instance 0, quiet: load 0.2-3), the 16 motion-capture flights,
16 passed: worst true sample from step + 5 s 2.0-2.8 cm over pymavlink and 2.0-4.0 cm over MAVSDK
(1 s running mean 1.5-3.2 cm), end error 0.8-1.7 cm, overshoot at most 1.5 % of the step (z).
On PX4's estimate (yaw135 only, the old way) the
figures are printed and only the loose bound holds (1 s mean below 0.2 m: against a slow tail
such as item 13's old 57-64 cm), since the loop then follows EKF2's 1-1.3 cm / 3 cm/s wander.

Measured (real time, instance 7, load 8-30 on the 2 shared cores from other sessions: under load),
docs/px4_sitl.md "The attitude from the motion capture, and the late state": with the motion
capture's attitude correcting PX4's (offboard/flight/mocap.py) every pymavlink flight that had its
states on time peaked at 1.4-2.5 cm (1 s running mean from step + 5 s; worst sample 1.8-3.1 cm;
before: 2.2-6.0 cm), z -0.6 to -1.7 cm; the one pymavlink miss in 24 was a load event (states 0.17-0.32
s apart, 9.5 cm). Over MAVSDK NOT reliably met under this load: its states come 22-39 ms (up to
150 ms) behind the poses and the take-offs went unstable (tilt past 70 deg) in 2-7 of 8 flights per
run; with the final code 6 of 8 passed (misses 10.5 cm, a 7.1 % z overshoot). On PX4's estimate
the 1 s mean peaked 4.6-13.1 cm.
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

from offboard.link.linkurl import free_udp_port
from offboard.sitl.truth import clock_offset, read_truth, true_errors

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)
from _shared import REPO, shipped_flight

OFFBOARD = [sys.executable, "-m", "offboard"]

#: (flight, law, transport, position source) flown: every shipped step flight with both laws over
#: both transports on the motion capture (issue 15's line asserted), and yaw135 on PX4's estimate
#: (the old way: figures printed, the loose bounds asserted). 18 PX4 flights, 45-55 s each.
STEP_FLIGHTS = ("yaw30", "yaw120", "yaw90_sat70", "yaw135")
MATRIX = ([(f, law, tr, "mocap") for tr in ("pymavlink", "mavsdk") for f in STEP_FLIGHTS
           for law in ("hierarchical", "geodesic")]
          + [("yaw135", law, "pymavlink", "px4") for law in ("hierarchical", "geodesic")])


@px4_tier
@pytest.mark.parametrize("name, law, transport, source", MATRIX, ids=["-".join(m) for m in MATRIX])
def test_step_flight_on_px4_sitl(px4_dir, px4_instance, tmp_path, name, law, transport, source):
    from offboard.flight.config import load_flight

    flight = shipped_flight(name, tmp_path)
    cfg = load_flight(flight, load_airframe=False)
    (step,) = cfg.trajectory.steps
    p0, target = np.array(cfg.trajectory.start), np.array(step.position)
    psi = math.radians(step.yaw_deg)
    cmd = [*OFFBOARD, "fly", str(flight), "--px4-sitl", str(px4_dir), "--px4-instance", str(px4_instance),
           "--law", law, "--transport", transport, "--logs", str(tmp_path / "logs"),
           "--position-source", source, "--mocap-url", f"udpin://127.0.0.1:{free_udp_port()}"]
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
    err = np.linalg.norm(p - target, axis=1)
    last = t >= t[-1] - 2.0  # the end: the last 2 s
    end_err = float(err[last].mean())
    end_yaw = float(np.degrees(np.abs(np.angle(np.exp(1j * (yaw[last] - psi))))).mean())
    tag = f"{name}, {law}, {transport}, position from {source}"
    mc = summary["mocap"]  # the default estimator: the motion capture, SIH's truth in truth.csv
    te, err_true, _ = true_errors(run)
    assert len(te) > 500, "no truth for the experiment (truth.csv)"
    tail = te >= te[-1] - 2.0
    true_end = float(err_true[tail].mean())
    after = te >= step.t + 5.0  # from 5 s after the step to the end
    k = max(1, int(round(1.0 / float(np.median(np.diff(te))))))
    run_mean = np.convolve(err_true, np.ones(k) / k, mode="valid")  # over [te[i], te[i + k - 1]]
    run_mean_after = run_mean[te[: len(run_mean)] >= step.t + 5.0]
    # the true overshoot per axis with a step (% of the step), from truth.csv on the log's clock
    tr = read_truth(run / "truth.csv")
    t_exp0 = float(next(float(x["t"]) for x in rows)) + float(clock_offset(run / "events.log"))
    in_exp = (tr["t"] >= t_exp0 + step.t) & (tr["t"] <= t_exp0 + t[-1])
    overshoot = {}
    for i, axis in enumerate("xyz"):
        d = target[i] - p0[i]
        if d != 0.0:
            overshoot[axis] = float(np.max((tr[axis][in_exp] - p0[i]) / d) - 1.0) * 100.0
    ov = ", ".join(f"{a} {v:.1f} %" for a, v in overshoot.items())
    late = (tr["t"] >= t_exp0 + step.t + 5.0) & (tr["t"] <= t_exp0 + t[-1])
    z_off = float(np.mean(tr["z"][late] - target[2])) * 100.0  # the slow z residual, cm
    print(f"\n[{tag}] truth: end {true_end * 100:.1f} cm; from step + 5 s: {np.mean(err_true[after] < 0.05) * 100:.0f} "
          f"% of the time below 5 cm, max {err_true[after].max() * 100:.1f} cm, 1 s running mean max "
          f"{run_mean_after.max() * 100:.1f} cm; z {z_off:+.1f} cm; overshoot {ov}; "
          f"flown position {mc['estimate_vs_truth_rms_m'] * 100:.1f} cm RMS from the truth; yaw {end_yaw:.2f} deg "
          f"at the end, overshoot {summary['yaw_overshoot_pct']:.1f} %; take-off {summary['start']}")
    assert end_yaw < 3.0
    assert end_err < 0.10
    assert true_end < 0.10, f"true end error {true_end * 100:.1f} cm (issue 13: within 0.1 m)"
    assert mc["estimate_vs_truth_rms_m"] < 0.05
    assert summary["start"]["settled"], summary["start"]  # 3 cm and 0.05 m/s within 12 s
    if source == "px4":
        # on PX4's estimate: the loose bound only (measured 5.4-13.6 cm; issue 15's line is not met)
        assert run_mean_after.max() < 0.20, f"true error's 1 s mean reached {run_mean_after.max() * 100:.1f} cm"
        return
    assert summary["position_source"]["poses"] > 1000 and summary["position_source"]["rejected"] == 0
    # issue 15's line, by SIH's truth, sample by sample: below 5 cm within 5 s of the step and stays
    # there (every truth sample from step + 5 s to the end), overshoot at most 5 % of the step per axis
    assert err_true[after].max() < 0.05, f"{tag}: true error reached {err_true[after].max() * 100:.1f} cm"
    assert run_mean_after.max() < 0.05, f"{tag}: true error's 1 s mean reached {run_mean_after.max() * 100:.1f} cm"
    for axis, v in overshoot.items():
        assert v <= 5.0, f"{tag}: true overshoot {axis} {v:.1f} % of the step"
