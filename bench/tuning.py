"""Structured H-inf tuning of the three ANT-X rate loops: 3 axes x 10 starts (target < 10 s).

Times ``offboard.tuning.gains.tune`` on the shipped ``tuning/antx.toml`` (Table 6.1 weights,
control-effort bound, 10 seeded starts per axis), twice, and reports the faster run, the per-axis
time and evaluation count, the tuned gains beside Table 6.2, J and J_R, the spread of J over
the starts, and the structured optimum of the stacked problem beside python-control's
full-order ``hinfsyn`` bound.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

from offboard.tuning.config import AXES, load_tuning
from offboard.tuning.synthesis import full_order_bound, tune_axis

DESCRIPTION = "H-inf tuning, 3 axes x 10 starts (target < 10 s), gains vs Table 6.2, hinfsyn ratio"

TUNING = Path(__file__).resolve().parents[1] / "tuning" / "antx.toml"
TABLE_6_2 = {"roll": (0.046, 0.038, 1e-3, 108.76), "pitch": (0.046, 0.024, 1e-3, 104.67),
             "yaw": (0.077, 0.32, 1.5e-3, 99.82)}


def run() -> dict:
    cfg = load_tuning(TUNING)
    problems = cfg.problems()
    runs = []
    for _ in range(2):
        t0 = time.perf_counter()
        res = {a: tune_axis(problems[a], starts=10, seed=cfg.seed, maxiter=cfg.maxiter) for a in AXES}
        runs.append((time.perf_counter() - t0, res))
    seconds, res = min(runs, key=lambda r: r[0])
    out: dict = {"total_s": seconds, "target_s": 10.0, "starts_per_axis": 10}
    for a in AXES:
        r = res[a]
        Js = [s.J for s in r.starts if s.feasible]
        prob = problems[a]
        b = full_order_bound(prob.plant, prob.W_S, prob.W_R)
        st = tune_axis(dataclasses.replace(prob, objective="stacked"), starts=10, seed=cfg.seed)
        out[a] = {
            "seconds": r.seconds, "evaluations": r.evaluations,
            "Kp": r.gains.Kp, "Ki": r.gains.Ki, "Kd": r.gains.Kd, "N": r.gains.N,
            "table_6_2_Kp_Ki_Kd_N": list(TABLE_6_2[a]),
            "J": r.J, "J_R": r.J_R, "starts_feasible": len(Js),
            "J_spread_rel": (max(Js) - min(Js)) / min(Js),
            "stacked_pid": st.J, "stacked_full_order": b["gamma"], "stacked_ratio": st.J / b["gamma"],
        }
    return out
