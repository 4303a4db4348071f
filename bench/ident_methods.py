"""PBSID vs ARX vs N4SID: the time of each method on the same data (docs/identification.md's table).

The data of the side-by-side table ("Numbers measured", in process; tests/test_ident_core.py's
``flights`` fixture): :func:`offboard.ident.sim.closed_loop_experiment` of the ANT-X and of
300/(s+4) with 10 ms delay under PX4's rate PID, PRBS 0.5 rad/s / clock 0.02 s on each axis's rate
setpoint, gyro noise on, 40 s at 250 Hz, seed 3. Per airframe, axis (roll, yaw) and method, the
call the table's row stands for, all in this process and on the same arrays:

- ``pbsid``: ``identify_axis(u, y, dt, r=r)`` (the default: order auto, delay scan -20..50 ms);
- ``arx``: ``identify_axis(u, y, dt, r=r, method="arx", order=2, min_delay=0)`` (ARX(2), causal
  delays as tests/test_ident_core.py);
- ``n4sid``: ``identify_axis(u, y, dt, r=r, method="n4sid")``.

Each is the whole of :func:`offboard.ident.identify_axis` (the delay scan, the held-out
validation, the jackknife band, the Bode grid), not the estimator alone; ``fit_s`` is the
estimator alone once (``fit_model(method, [(u, y)], dt, order=2)``, delay 0, one BLAS thread). Rounds
alternate the methods; the median of ``N`` rounds of wall and CPU (``time.process_time``, this
process), with the 1-minute load before each round.

``python -m bench ident_methods`` (``BENCH_IDENT_METHODS_N`` rounds, default 3) or
``python -m bench.ident_methods [--n N] [--no-save]``.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
import tomllib

import numpy as np

DESCRIPTION = "identify_axis per method (pbsid, arx, n4sid) on the same in-process closed-loop data"

DT = 0.004
T = 40.0
AXES = (("roll", 0), ("yaw", 2))
METHODS = {
    "pbsid": {},
    "arx": {"method": "arx", "order": 2, "min_delay": 0.0},
    "n4sid": {"method": "n4sid"},
}


def _flights() -> dict:
    from offboard.ident.signals import prbs
    from offboard.ident.sim import closed_loop_experiment
    from offboard.vehicles.airframe import airframe_from_dict, default_airframe_path

    base = tomllib.load(open(default_airframe_path(), "rb"))
    other = copy.deepcopy(base)
    other["plant"]["delay"] = 0.010
    for a in ("roll", "pitch", "yaw"):
        other["plant"][a] = {"num": [300.0], "den": [1.0, 4.0]}
    exc = np.column_stack([prbs(T, DT, 0.02, 0.5, seed=1), prbs(T, DT, 0.02, 0.5, seed=77),
                           prbs(T, DT, 0.02, 0.5, bits=10, seed=5)])
    return {name: closed_loop_experiment(airframe_from_dict(raw), exc, seed=3, noise=True)
            for name, raw in (("antx", base), ("300/(s+4)+10ms", other))}


def run(n: int | None = None) -> dict:
    from offboard.ident import fit_model, identify_axis
    from offboard.ident.blas import single_thread

    n = int(os.environ.get("BENCH_IDENT_METHODS_N", "3")) if n is None else n
    flights = _flights()
    samples: dict[str, dict[str, list[float]]] = {}
    loads = []
    detail = {}
    for _ in range(n):
        loads.append(os.getloadavg()[0])
        for name, d in flights.items():
            for axis, i in AXES:
                u, y, r = d["u"][:, i], d["y"][:, i], d["r"][:, i]
                for method, kw in METHODS.items():
                    key = f"{name} {axis} {method}"
                    w0, c0 = time.perf_counter(), time.process_time()
                    res = identify_axis(u, y, DT, r=r, **kw)
                    w1, c1 = time.perf_counter(), time.process_time()
                    with single_thread():
                        fit_model(method, [(u, y)], DT, order=2)
                    w2 = time.perf_counter()
                    s = samples.setdefault(key, {"wall_s": [], "cpu_s": [], "fit_s": []})
                    s["wall_s"].append(w1 - w0)
                    s["cpu_s"].append(c1 - c0)
                    s["fit_s"].append(w2 - w1)
                    detail[key] = {"order": res.model.order, "delay_ms": round(res.delay * 1e3, 1),
                                   "dc_gain": round(float(res.dc_gain), 2), "vaf": round(float(res.vaf), 2)}
    out = {"rounds": n, "load_1min_before_rounds": loads, "cpus": os.cpu_count()}
    for key, s in samples.items():
        out[key] = {k: statistics.median(v) for k, v in s.items()} | detail[key]
    per_method = {}
    for method in METHODS:
        keys = [k for k in samples if k.endswith(" " + method)]
        per_method[method] = {"median_wall_s": statistics.median(statistics.median(samples[k]["wall_s"]) for k in keys),
                              "median_cpu_s": statistics.median(statistics.median(samples[k]["cpu_s"]) for k in keys)}
    out["per_method"] = per_method
    return out


def main(argv=None) -> int:
    from bench import format_result, save_result

    p = argparse.ArgumentParser(prog="python -m bench.ident_methods", description=DESCRIPTION)
    p.add_argument("--n", type=int, default=None, help="rounds (default BENCH_IDENT_METHODS_N or 3)")
    p.add_argument("--no-save", action="store_true")
    args = p.parse_args(argv)
    result = run(args.n)
    print(format_result("ident_methods", result))
    if not args.no_save:
        print(f"saved {save_result('ident_methods', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
