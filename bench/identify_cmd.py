"""``offboard identify`` timed as a process, beside its inner figure, and the ULog's cost (issue 18).

A run folder of 60 s at 250 Hz on 3 axes is built once (``offboard.ident.sim.closed_loop_experiment``:
the ANT-X under PX4's rate PID, PRBS 0.5 rad/s / clock 0.2 s on each axis's rate setpoint, gyro
noise on, seed 3; written as ``timeseries.csv`` with every column of :data:`offboard.flight.log.COLUMNS`,
the ones the experiment does not give filled with noise so the files have a flight's size), and
its ``flight.ulg`` (:func:`offboard.flight.ulog.run_to_ulog`). Then, alternating, ``N`` rounds of:

- ``python_pass``: ``python -c pass`` (the interpreter's start);
- ``offboard_check``: ``offboard check flights/ident_roll.toml`` (a light command of the same CLI:
  the package's and numpy's imports, a flight file read and checked), the baseline a user feels;
- ``identify_run``: ``offboard identify RUN`` (all 3 axes, the default PBSID) as a child process;
- ``identify_ulog``: ``offboard identify RUN/flight.ulg``;
- ``inner``: :func:`offboard.ident.identify_axis` on the 3 axes in this process (the README's
  figure, here on this log);
- ``write_ulog``: :func:`~offboard.flight.ulog.run_to_ulog` of the run folder (reads the CSV back,
  writes the ULog), in this process.

Per item the median wall and CPU (the child's user + system, ``resource.RUSAGE_CHILDREN``), the
1-minute load before each round (and the machine's core count: the load is shared by them);
``write_ulog`` also as seconds per minute of flight.

``python -m bench identify_cmd`` (``BENCH_IDENTIFY_N`` rounds, default 3) or ``python -m
bench.identify_cmd [--n N] [--no-save]``; the result goes to ``bench/results/identify_cmd.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DESCRIPTION = "offboard identify as a process (run folder and flight.ulg) beside identify_axis; the ULog's cost"


def build_run(folder: Path, seconds: float = 60.0) -> Path:
    """The 3-axis 60 s run folder (module doc); returns its path."""
    from offboard.flight.log import COLUMNS, STRING_COLUMNS
    from offboard.ident.signals import prbs
    from offboard.ident.sim import closed_loop_experiment
    from offboard.vehicles.airframe import default_airframe_path, load_airframe

    dt = 0.004
    exc = np.column_stack([prbs(seconds, dt, 0.2, 0.5, seed=1), prbs(seconds, dt, 0.2, 0.5, seed=77),
                           prbs(seconds, dt, 0.2, 0.5, bits=10, seed=5)])
    e = closed_loop_experiment(load_airframe(default_airframe_path()), exc, seed=3, noise=True)
    n = e["t"].size
    rng = np.random.default_rng(0)
    cols = {c: rng.normal(0.0, 0.1, n) for c in COLUMNS if c not in STRING_COLUMNS}
    cols.update(t=e["t"], p=e["y"][:, 0], q=e["y"][:, 1], r=e["y"][:, 2], tau_x=e["u"][:, 0], tau_y=e["u"][:, 1],
                tau_z=e["u"][:, 2], exc_roll=exc[:, 0], exc_pitch=exc[:, 1], exc_yaw=exc[:, 2], qw=np.ones(n),
                qx=np.zeros(n), qy=np.zeros(n), qz=np.zeros(n))
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "timeseries.csv", "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(COLUMNS)
        for i in range(n):
            w.writerow([("OFFBOARD" if c == "mode" else "EXPERIMENT") if c in STRING_COLUMNS else f"{cols[c][i]:.9g}"
                        for c in COLUMNS])
    (folder / "meta.json").write_text(json.dumps({"mock": True}))
    return folder


def _child(cmd: list[str]) -> tuple[float, float]:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {p.returncode}: {p.stderr[-500:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def _inner(run: Path) -> tuple[float, float]:
    from offboard.commands.identify import load_run_folder
    from offboard.ident import identify_axis

    d = load_run_folder(run)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(3):
        identify_axis(d["u"][:, i], d["y"][:, i], d["dt"])
    return time.perf_counter() - t0, time.process_time() - c0


def _write_ulog(run: Path) -> tuple[float, float]:
    from offboard.flight.ulog import run_to_ulog

    t0, c0 = time.perf_counter(), time.process_time()
    run_to_ulog(run)
    return time.perf_counter() - t0, time.process_time() - c0


def measure(n: int) -> dict:
    """The figures of the module doc over ``n`` alternating rounds."""
    off = [sys.executable, "-m", "offboard.cli"]
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = build_run(Path(tmp) / "ident3-60s")
        rows = len((run_dir / "timeseries.csv").read_text().splitlines()) - 1
        items = {
            "python_pass": lambda: _child([sys.executable, "-c", "pass"]),
            "offboard_check": lambda: _child(off + ["check", str(ROOT / "flights" / "ident_roll.toml")]),
            "identify_run": lambda: _child(off + ["identify", str(run_dir)]),
            "identify_ulog": lambda: _child(off + ["identify", str(run_dir / "flight.ulg")]),
            "inner": lambda: _inner(run_dir),
            "write_ulog": lambda: _write_ulog(run_dir),
        }
        _write_ulog(run_dir)  # flight.ulg for identify_ulog
        res: dict = {k: {"wall_s": [], "cpu_s": []} for k in items}
        loads = []
        for _ in range(max(1, n)):
            loads.append(os.getloadavg()[0])
            for k, f in items.items():
                w, c = f()
                res[k]["wall_s"].append(w)
                res[k]["cpu_s"].append(c)
        size = (run_dir / "flight.ulg").stat().st_size
    out = {"when": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "rounds": n, "rows": rows,
           "flight_s": rows * 0.004, "load_1min": [min(loads), max(loads)], "cores": os.cpu_count(),
           "ulog_bytes": size}
    for k, v in res.items():
        out[k] = {"wall_s_median": statistics.median(v["wall_s"]), "cpu_s_median": statistics.median(v["cpu_s"]),
                  "wall_s": v["wall_s"]}
    out["write_ulog"]["s_per_minute_of_flight"] = out["write_ulog"]["wall_s_median"] / (out["flight_s"] / 60.0)
    out["write_ulog"]["cpu_s_per_minute_of_flight"] = out["write_ulog"]["cpu_s_median"] / (out["flight_s"] / 60.0)
    return out


def run() -> dict:
    """``python -m bench identify_cmd``: ``BENCH_IDENTIFY_N`` rounds (default 3)."""
    return measure(int(os.environ.get("BENCH_IDENTIFY_N", "3")))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=DESCRIPTION)
    ap.add_argument("--n", type=int, default=int(os.environ.get("BENCH_IDENTIFY_N", "3")))
    ap.add_argument("--no-save", action="store_true")
    a = ap.parse_args(argv)
    out = measure(a.n)
    print(json.dumps(out, indent=2))
    if not a.no_save:
        from bench import save_result

        print(f"saved {save_result('identify_cmd', out)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
