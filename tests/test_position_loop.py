"""Issue 15's position loop on the mock: every shipped step flight, both laws, in lockstep.

Each of ``flights/yaw30.toml``, ``yaw120.toml``, ``yaw90_sat70.toml`` and ``yaw135.toml`` is
flown as a user flies it (``offboard fly FLIGHT --mock --lockstep [--law geodesic]``: the real
client, the real mock FCU over UDP, pymavlink) and its run folder is read back:

- the experiment starts at the start point at rest (``summary.json`` ``start``: settled, within
  3 cm, below 0.05 m/s; measured 0.0-0.1 cm, 0.000-0.003 m/s);
- from 5 s after the position step to the end of the experiment the distance to the step's
  target stays below 5 cm (measured 0.8-2.2 cm at 5 s, 0.4-0.9 cm at the end, within 5 cm
  from 3.2-3.8 s after the step on; before the fix 38-44 cm 5 s after the step and 14-16 cm at
  the end);
- per axis with a step, the largest excursion past the target is at most 5 % of the step
  (measured below 0.8 %; before: 8.6-8.9 % in y, 14-17 % in z).

The yaw step itself (the thesis's attitude experiment) is not softened: its overshoot (6.6)
stays that of docs/results.md (checked loosely here, the report checks the comparisons).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from _shared import fly_both_laws, shipped_flight

STEP_FLIGHTS = ("yaw30", "yaw120", "yaw90_sat70", "yaw135")
#: yaw overshoot (6.6) of the shipped flights, % (docs/results.md; hierarchical, geodesic)
YAW_OVERSHOOT = {"yaw30": (21.5, 0.4), "yaw120": (27.9, 6.6), "yaw90_sat70": (20.6, 17.2), "yaw135": (22.9, 3.9)}


def _experiment(run: Path):
    with open(run / "timeseries.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "EXPERIMENT"]
    t = np.array([float(r["t"]) for r in rows])
    p = np.array([[float(r[k]) for k in "xyz"] for r in rows])
    return t - t[0], p


@pytest.mark.slow
@pytest.mark.parametrize("name", STEP_FLIGHTS)
def test_step_flight_converges_without_windup(tmp_path, name):
    from offboard.flight.config import load_flight

    flight = shipped_flight(name, tmp_path)
    cfg = load_flight(flight, load_airframe=False)
    assert cfg.control.position.anti_windup == "px4"
    (step,) = cfg.trajectory.steps
    p0, p1 = np.array(cfg.trajectory.start), np.array(step.position)
    runs = fly_both_laws(flight, tmp_path / "logs")
    for law, run in runs.items():
        summary = json.loads((run / "summary.json").read_text())
        assert summary["status"] == "completed"
        start = summary["start"]
        assert start["settled"] and start["distance_cm"] < 3.0 and start["speed_m_s"] < 0.05, (law, start)
        t, p = _experiment(run)
        err = np.linalg.norm(p - p1, axis=1)
        late = t >= step.t + 5.0
        assert late.sum() > 0.8 * 250 * (cfg.flight.duration - step.t - 5.0)  # the rows are there
        assert err[late].max() < 0.05, (law, float(err[late].max()))
        after = t >= step.t
        for i, axis in enumerate("xyz"):
            d = p1[i] - p0[i]
            if d == 0.0:
                continue
            overshoot = float(np.max((p[after, i] - p0[i]) / d) - 1.0)
            assert overshoot <= 0.05, (law, axis, overshoot)
        # the yaw step is the thesis's, not softened: its overshoot is docs/results.md's
        ref = YAW_OVERSHOOT[name][0 if law == "hierarchical" else 1]
        assert summary["yaw_overshoot_pct"] == pytest.approx(ref, abs=2.0), law
        assert math.isfinite(summary["max_abs_x_cm"])
