"""Campaign throughput: 1 vs 2 pool workers vs a local Ray (2 CPUs), side by side, alternating.

Flies the shipped campaign's first trials (``campaigns/antx_robustness.toml``: the 10 s yaw30
flight at 250 Hz with 1 kHz physics, three gain sets) on the inproc engine, in rounds; each round
runs every backend once on the same runs (a fresh output folder each), in an order that
alternates between rounds, and records ``os.getloadavg()`` beside each figure (the machine may be
shared). Two figures per backend (issue 19 asks for the steady state; a short campaign is ruled
by the start-up):

- ``runs_per_s`` (whole): runs / wall time of ``run_campaign``, start-up and the last wave's
  idle worker included;
- ``steady_runs_per_s``: the runs completed after the first wave (one run per worker) over the
  time from the end of that wave to the last completion (``run_campaign``'s ``record_hook``
  stamps each record as the parent writes it): the pool's (or Ray's) start-up, the workers'
  imports and first-run warm-up and the tail are outside it, what a long campaign runs at.

With ``TRIALS`` x 3 gain sets = 60 runs per backend the start-up is also amortised in the whole
figure. Reports the 2-worker speed-up over 1 worker (>= 1.8) and Ray against the pool (within
15 %) on both figures, the start-up (the first record's time), and AdaptiveQuadBench's 1.33
simulations/s (5 s flights, rotorpy, a multiprocessing pool) beside ours. Ray is skipped (with the
reason) when it is not installed.
"""

from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

DESCRIPTION = "campaign runs/s: 1 vs 2 workers vs local Ray, whole and steady state (2 workers >= 1.8x)"

CAMPAIGN = Path(__file__).resolve().parents[1] / "campaigns" / "antx_robustness.toml"
TRIALS = 20      # x 3 gain sets = 60 runs per backend and round
ROUNDS = 1
AQB_RUNS_PER_S = 1.33  # AdaptiveQuadBench (issue 19), 5 s flights


def _backends():
    out = [("pool_1", {"workers": 1}), ("pool_2", {"workers": 2})]
    try:
        import ray  # noqa: F401

        out.append(("ray_2", {"workers": 2, "ray": "auto"}))
    except ImportError:
        pass
    return out


def steady_rate(stamps: list[float], workers: int) -> float | None:
    """Runs per second after the first wave: ``(n - w) / (t_n - t_w)`` for completion times
    ``stamps`` (s, sorted) and ``w`` workers; None when there are too few."""
    w = max(1, int(workers))
    if len(stamps) <= w:
        return None
    span = stamps[-1] - stamps[w - 1]
    return (len(stamps) - w) / span if span > 0.0 else None


def _one(camp, out: Path, kw: dict, devnull) -> dict:
    from offboard.campaign.runner import run_campaign

    stamps: list[float] = []
    load0 = os.getloadavg()[0]
    c0 = time.process_time()
    t0 = time.perf_counter()
    recs = run_campaign(camp, out, progress_stream=devnull,
                        record_hook=lambda rec: stamps.append(time.perf_counter() - t0), **kw)
    wall = time.perf_counter() - t0
    if kw.get("ray"):
        import ray

        ray.shutdown()
    ok = [x for x in recs if x["status"] == "completed"]
    return {"wall_s": wall, "runs": len(recs), "completed": len(ok), "runs_per_s": len(recs) / wall,
            "steady_runs_per_s": steady_rate(sorted(stamps), kw.get("workers", 1)),
            "first_record_s": stamps[0] if stamps else None, "parent_cpu_s": time.process_time() - c0,
            "load_before": load0, "load_after": os.getloadavg()[0],
            "run_wall_s_median": statistics.median(x["wall_s"] for x in recs)}


def run() -> dict:
    from offboard.campaign.config import load_campaign

    camp = load_campaign(CAMPAIGN, {"trials": TRIALS})
    backends = _backends()
    rows: dict[str, list[dict]] = {name: [] for name, _ in backends}
    devnull = open(os.devnull, "w")
    root = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    try:
        for r in range(ROUNDS):
            order = backends if r % 2 == 0 else backends[::-1]
            for name, kw in order:
                out = root / f"{name}-{r}"
                rows[name].append(_one(camp, out, kw, devnull))
                shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
        devnull.close()
    res: dict = {"trials": TRIALS, "gain_sets": len(camp.gains), "rounds": ROUNDS, "cpu_count": os.cpu_count(),
                 "flight_s": 10.0, "backends": rows}
    for key in ("runs_per_s", "steady_runs_per_s"):
        med = {name: statistics.median(x[key] for x in v if x[key]) for name, v in rows.items()
               if any(x[key] for x in v)}
        res[key] = med
        tag = "" if key == "runs_per_s" else "_steady"
        res["speedup_2_over_1" + tag] = med["pool_2"] / med["pool_1"] if "pool_1" in med and "pool_2" in med else None
        res["ray_over_pool" + tag] = med["ray_2"] / med["pool_2"] if "ray_2" in med and "pool_2" in med else None
    if not any(name == "ray_2" for name, _ in backends):
        res["ray_skipped"] = "ray is not installed"
    # one run is about 15 s of vehicle time (take-off, settle, the 10 s experiment)
    res["run_wall_s_1_worker"] = statistics.median(x["run_wall_s_median"] for x in rows["pool_1"])
    res["adaptivequadbench_runs_per_s"] = AQB_RUNS_PER_S
    res["load_mean"] = statistics.mean(x["load_before"] for v in rows.values() for x in v)
    return res
