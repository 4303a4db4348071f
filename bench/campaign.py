"""Campaign throughput: 1 vs 2 pool workers vs a local Ray (2 CPUs), whole processes, side by side.

What the user waits for: ``offboard campaign campaigns/antx_robustness.toml --workers W [--ray
auto]`` as a process (the shipped campaign: the 10 s yaw30 flight at 250 Hz with 1 kHz physics,
500 trials x 3 gain sets = 1500 runs on the inproc engine, figures and all), each backend once
per round, in an order that alternates between rounds, a fresh output folder each; the median
over the rounds. ``os.getloadavg()`` is recorded beside each figure (the machine may be shared:
wall-clock figures mean something on a quiet one only; the CPU figures much less load-sensitive).
Per process:

- ``wall_s``: the whole process (imports, the pool's or Ray's start-up, the runs, statistics,
  ``campaign.json``, figures); ``runs_per_s_whole`` = runs / that;
- ``campaign_s``: :func:`~offboard.campaign.runner.run_campaign`'s own wall time (``meta.json``'s
  ``elapsed_s``: from the campaign's set-up to the last record, the pool's or Ray's start-up
  included), ``runs_per_s`` = runs / that: the campaign's throughput, the issue's figure;
- ``startup_s``: from the process start to the first record (the first progress line on stderr:
  imports, ``ray.init`` or the fork server, the first run);
- ``steady_runs_per_s``: from the progress lines (one a second), runs between the first line past
  10 % of the runs and the last before 90 % over the time between them: what a long campaign runs
  at, the start-up and the last wave outside it;
- ``cpu_s``: CPU of the process and every descendant (the fork server and the pool's workers; Ray's
  daemons and workers), each process's own utime + stime read from /proc every 0.2 s (the last
  0.2 s of each may be missed); ``cpu_ms_per_run``.

Reports the 2-worker speed-up over 1 worker (issue 19: >= 1.8) and Ray against the pool (within
15 %) on each figure, and AdaptiveQuadBench's 1.33 simulations/s (5 s flights, rotorpy, a
multiprocessing pool) beside ours. Ray is skipped (with the reason) when it is not installed.

Settings (environment): ``BENCH_CAMPAIGN_TRIALS`` (default 500, the shipped campaign's),
``BENCH_CAMPAIGN_ROUNDS`` (default 3), ``BENCH_CAMPAIGN_BACKENDS`` (default
``pool_1,pool_2,ray_2``). The full default run takes about 40 min on the 2-core machine.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

DESCRIPTION = ("offboard campaign as processes: 1 vs 2 workers vs local Ray, whole / campaign / steady "
               "runs per s, start-up, CPU per run (2 workers >= 1.8x, Ray within 15 %)")

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGN = ROOT / "campaigns" / "antx_robustness.toml"
AQB_RUNS_PER_S = 1.33  # AdaptiveQuadBench (issue 19), 5 s flights
SAMPLE_S = 0.2
BACKENDS = {"pool_1": ["--workers", "1"], "pool_2": ["--workers", "2"], "ray_2": ["--workers", "2", "--ray", "auto"]}
_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
_PROGRESS = re.compile(r"campaign: (\d+)/(\d+) runs")


def _settings() -> tuple[int, int, list[str]]:
    trials = int(os.environ.get("BENCH_CAMPAIGN_TRIALS", "500"))
    rounds = int(os.environ.get("BENCH_CAMPAIGN_ROUNDS", "3"))
    names = [b.strip() for b in os.environ.get("BENCH_CAMPAIGN_BACKENDS", ",".join(BACKENDS)).split(",") if b.strip()]
    unknown = [b for b in names if b not in BACKENDS]
    if unknown:
        raise ValueError(f"BENCH_CAMPAIGN_BACKENDS: unknown {', '.join(unknown)} (known: {', '.join(BACKENDS)})")
    return trials, rounds, names


def _proc_table() -> dict[int, tuple[int, float]]:
    """pid -> (ppid, own CPU s) of every process, from /proc."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
        except OSError:
            continue
        out[int(name)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / _TCK)
    return out


def _tree_cpu(root: int, seen: dict[int, float]) -> None:
    """Update ``seen`` (pid -> own CPU s) with ``root`` and its descendants' current CPU."""
    table = _proc_table()
    kids: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        kids.setdefault(ppid, []).append(pid)
    todo = [root]
    while todo:
        pid = todo.pop()
        if pid in table:
            seen[pid] = max(seen.get(pid, 0.0), table[pid][1])
        todo += kids.get(pid, [])


def steady_rate(progress: list[tuple[float, int]], total: int) -> float | None:
    """Runs per second between the first progress line past 10 % of ``total`` runs and the last
    one before 90 %: ``(d2 - d1) / (t2 - t1)`` for lines ``(t, done)``; None when too few."""
    mid = [(t, d) for t, d in progress if 0.1 * total <= d <= 0.9 * total]
    if len(mid) < 2 or mid[-1][0] <= mid[0][0]:
        return None
    return (mid[-1][1] - mid[0][1]) / (mid[-1][0] - mid[0][0])


def run_once(backend: str, trials: int, out: Path) -> dict:
    """One ``offboard campaign`` process of ``backend``; its figures (see the module doc)."""
    argv = [sys.executable, "-m", "offboard", "campaign", str(CAMPAIGN), "--trials", str(trials),
            "--out", str(out), *BACKENDS[backend]]
    load0 = os.getloadavg()[0]
    progress: list[tuple[float, int]] = []
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    tail: list[str] = []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            m = _PROGRESS.search(line)
            if m:
                progress.append((time.perf_counter() - t0, int(m.group(1))))
            else:
                tail[:] = (tail + [line.rstrip()])[-3:]

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    cpu: dict[int, float] = {}
    while proc.poll() is None:
        _tree_cpu(proc.pid, cpu)
        time.sleep(SAMPLE_S)
    wall = time.perf_counter() - t0
    reader.join(timeout=5.0)
    runs = trials * 3
    res: dict = {"wall_s": wall, "exit_code": proc.returncode, "runs": runs, "load_before": load0,
                 "load_after": os.getloadavg()[0], "cpu_s": sum(cpu.values()), "processes": len(cpu)}
    if proc.returncode != 0:
        res["output_tail"] = tail
        return res
    meta = json.loads((out / "meta.json").read_text())
    recs = [json.loads(ln) for ln in (out / "trials.jsonl").read_text().splitlines() if ln.strip()]
    res["runs"] = runs = len(recs)
    res["completed"] = sum(r["status"] == "completed" for r in recs)
    res["campaign_s"] = float(meta["elapsed_s"])
    res["runs_per_s"] = runs / res["campaign_s"]
    res["runs_per_s_whole"] = runs / wall
    res["startup_s"] = progress[0][0] if progress else None
    res["steady_runs_per_s"] = steady_rate(progress, runs)
    res["cpu_ms_per_run"] = 1e3 * res["cpu_s"] / runs
    res["run_wall_s_median"] = statistics.median(r["wall_s"] for r in recs if r.get("wall_s"))
    return res


def _backends(names: list[str]) -> tuple[list[str], str | None]:
    if "ray_2" not in names:
        return names, None
    try:
        import ray  # noqa: F401
    except ImportError:
        return [b for b in names if b != "ray_2"], "ray is not installed"
    return names, None


def run() -> dict:
    trials, rounds, names = _settings()
    names, ray_skipped = _backends(names)
    rows: dict[str, list[dict]] = {name: [] for name in names}
    root = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    try:
        for r in range(rounds):
            for name in (names if r % 2 == 0 else names[::-1]):
                out = root / f"{name}-{r}"
                rows[name].append(run_once(name, trials, out))
                shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    res: dict = {"campaign": str(CAMPAIGN.relative_to(ROOT)), "trials": trials, "gain_sets": 3, "rounds": rounds,
                 "cpu_count": os.cpu_count(), "flight_s": 10.0, "backends": rows}
    for key in ("runs_per_s", "runs_per_s_whole", "steady_runs_per_s", "startup_s", "wall_s", "cpu_ms_per_run"):
        med = {}
        for name, v in rows.items():
            vals = [x[key] for x in v if x.get(key) is not None]
            if vals:
                med[name] = statistics.median(vals)
        res[key] = med
    for key, tag in (("runs_per_s", ""), ("runs_per_s_whole", "_whole"), ("steady_runs_per_s", "_steady")):
        med = res[key]
        res["speedup_2_over_1" + tag] = med["pool_2"] / med["pool_1"] if "pool_1" in med and "pool_2" in med else None
        res["ray_over_pool" + tag] = med["ray_2"] / med["pool_2"] if "ray_2" in med and "pool_2" in med else None
    if ray_skipped:
        res["ray_skipped"] = ray_skipped
    res["adaptivequadbench_runs_per_s"] = AQB_RUNS_PER_S
    loads = [x[k] for v in rows.values() for x in v for k in ("load_before", "load_after")]
    res["load_min"], res["load_max"] = (min(loads), max(loads)) if loads else (None, None)
    return res
