"""The ``inproc`` campaign engine against the real stack, side by side (issue 19: >= 50x real time per core).

Flies ``flights/yaw30.toml`` (a 10 s experiment at 250 Hz, 1 kHz physics, after the take-off and
a 2 s settle) alternately with :func:`offboard.campaign.inproc.fly_inproc` (one process, no
sockets) and with ``offboard fly --mock --lockstep`` (the client and the mock FCU over UDP, the
``mavlink`` engine's flight), ``ROUNDS`` times each, and reports for each engine the vehicle
seconds flown per wall second (x real time) and per CPU second (x real time per core: the
figure a loaded machine changes least), the trials per second of one core, the 1-minute load
average at each run (the machine is shared: say "under load L"), and the cost of the inproc
engine's parts (one control period of :class:`mock_fcu.px4_autopilot.SimulatedPX4`, compiled and
pure Python, its control cycle, one physics step, one :meth:`FlightController.step`), beside
AdaptiveQuadBench's 1.33 simulations per second (5 s flights, rotorpy, a process pool).
The inproc flight also measures the law's own CPU time and gives the figure without it and with
a compiled law of :data:`COMPILED_LAW_US` (an assumption until helper H1's law.c is merged).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DESCRIPTION = "inproc engine vs offboard fly --mock --lockstep: x real time per core (target >= 50), trials/s"

REPO = Path(__file__).resolve().parents[1]
FLIGHT = REPO / "flights" / "yaw30.toml"
ROUNDS = 2
#: AdaptiveQuadBench (rotorpy + multiprocessing), simulations per second of 5 s flights, as reported
ADAPTIVEQUADBENCH_TRIALS_S = 1.33
#: an assumed cost of one control step once the law is compiled (helper H1's offboard/native/law.c,
#: not merged when this was written): the projection "with a compiled law" uses it
COMPILED_LAW_US = 5.0


def _load() -> float:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return float("nan")


def _inproc(cfg) -> dict:
    """One inproc flight; the law's own CPU time is measured beside the whole (a wrapper around
    each controller's ``step``, set per instance after ``__init__`` since the compiled law replaces
    ``step`` on the instance; about 0.5 us of its own per call, counted in the law's)."""
    from offboard.campaign.inproc import fly_inproc
    from offboard.flight.controller import FlightController

    law = {"cpu_s": 0.0, "calls": 0}
    orig_init = FlightController.__init__

    def init(self, *a, **k):  # time each instance's own step (the compiled law replaces it per instance)
        orig_init(self, *a, **k)
        step = self.step

        def timed(*a, **k):
            c = time.process_time()
            try:
                return step(*a, **k)
            finally:
                law["cpu_s"] += time.process_time() - c
                law["calls"] += 1

        self.step = timed

    load = _load()
    FlightController.__init__ = init  # type: ignore[method-assign]
    try:
        w0, c0 = time.perf_counter(), time.process_time()
        r = fly_inproc(cfg)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    finally:
        FlightController.__init__ = orig_init  # type: ignore[method-assign]
    sim = float(r["sim_time_s"])
    rest = cpu - law["cpu_s"]
    return {"status": r["status"], "sim_s": sim, "wall_s": wall, "cpu_s": cpu, "x_realtime": sim / wall,
            "x_realtime_per_core": sim / cpu, "trials_s_per_core": 1.0 / cpu, "load": load,
            "law_cpu_s": law["cpu_s"], "law_calls": law["calls"],
            "law_cpu_us_per_step": 1e6 * law["cpu_s"] / max(law["calls"], 1),
            # everything but the law (the physics, the mock's PX4, the engine's loop and log)
            "x_realtime_per_core_without_law": sim / rest,
            "x_realtime_per_core_with_compiled_law": sim / (rest + law["calls"] * COMPILED_LAW_US * 1e-6),
            "yaw_overshoot_pct": r["yaw_overshoot_pct"]}


def _mavlink() -> dict:
    load = _load()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with tempfile.TemporaryDirectory(prefix="bench-inproc-") as d:
        cmd = [sys.executable, "-c", "import sys; from offboard.cli import main; sys.exit(main(sys.argv[1:]))",
               "fly", str(FLIGHT), "--mock", "--lockstep", "--logs", d]
        w0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
        wall = time.perf_counter() - w0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if p.returncode != 0:
            return {"status": f"exit {p.returncode}", "load": load, "wall_s": wall}
        run = Path(p.stdout.strip().splitlines()[-1])
        s = json.loads((run / "summary.json").read_text(encoding="utf-8"))
        t_end = None
        with open(run / "timeseries.csv", encoding="utf-8") as fh:
            next(fh)
            for line in fh:
                t_end = line.split(",", 1)[0]
        sim = float(t_end)  # vehicle seconds from the first state to the last row
    return {"status": s["status"], "sim_s": sim, "wall_s": wall, "cpu_s": cpu, "x_realtime": sim / wall,
            "x_realtime_per_core": sim / cpu, "trials_s_per_core": 1.0 / cpu, "load": load,
            "yaw_overshoot_pct": s.get("yaw_overshoot_pct")}


def _parts(cfg) -> dict:
    """CPU microseconds of the engine's parts, in OFFBOARD flight (hovering, body rates): one
    control period of :class:`SimulatedPX4` (its control cycle + 4 physics steps,
    ``step_many(4)``), compiled and pure Python; one physics step (4 per call, no control cycle
    between); the control cycle (the period less 4 physics steps); one
    :meth:`FlightController.step`; one snapshot."""
    from mock_fcu.px4_autopilot import SimulatedPX4
    from mock_fcu.vehicle_fsm import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE
    from offboard.campaign.inproc import _mock_airframe, mock_params
    from offboard.flight.controller import FlightController
    from offboard.flight.trajectory import make_trajectory

    af = _mock_airframe(cfg)

    def flying(native_on: bool) -> SimulatedPX4:
        sim = SimulatedPX4(af, mock_params(cfg, af), seed=1)
        if not native_on:
            sim._kern = None
            sim.mr._native = None
        for _ in range(260):
            sim.offboard_body_rate((0.0, 0.0, 0.0), 0.0)
            sim.step_many(4)
        sim.command(CMD_COMPONENT_ARM_DISARM, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        sim.command(CMD_DO_SET_MODE, (1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        sim.offboard_body_rate((0.0, 0.0, 0.0), 0.6)
        while sim.mr.position[2] > -1.0:
            sim.step_many(4)
        sim.offboard_body_rate((0.0, 0.0, 0.0), af.mass * af.g / (4.0 * af.T_max))
        return sim

    n = 2500
    out: dict = {}
    for tag, native_on in (("", True), ("_python", False)):
        sim = flying(native_on)
        c0 = time.process_time()
        for _ in range(n):
            sim.step_many(4)
        period = (time.process_time() - c0) / n
        # the physics steps alone: 4 per call, no control cycle in between
        div, sim.control_div = sim.control_div, 1 << 62
        sim._k = 1
        kern = sim._kern
        c0 = time.process_time()
        for _ in range(n):
            if kern is not None:
                kern.px4_steps(sim, 4)
            else:
                for _ in range(4):
                    sim._physics_step()
        phys = (time.process_time() - c0) / (4 * n)
        sim.control_div = div
        out["control_period_cpu_us" + tag] = period * 1e6
        out["physics_step_cpu_us" + tag] = phys * 1e6
        if native_on:  # the same Python control cycle in both (the difference of two noisy figures)
            out["control_cycle_cpu_us"] = (period - 4 * phys) * 1e6
    ctrl = FlightController.from_config(cfg)

    class S:
        p, v, q, w = (0.0, 0.0, -1.0), (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)

    sp = make_trajectory(cfg.trajectory)(1.5)
    c0 = time.process_time()
    for _ in range(n):
        ctrl.step(S, sp, 0.004)
    law = (time.process_time() - c0) / n
    c0 = time.process_time()
    for _ in range(n):
        sim.snapshot()
    snap = (time.process_time() - c0) / n
    out.update({"control_step_cpu_us": law * 1e6, "snapshot_cpu_us": snap * 1e6,
                "per_vehicle_second_cpu_ms": 250 * (out["control_period_cpu_us"] + 1e6 * (law + snap)) * 1e-3,
                "load": _load()})
    return out


def run() -> dict:
    from offboard.flight.config import load_flight

    cfg = load_flight(FLIGHT)
    runs: dict = {"inproc": [], "mavlink": []}
    for _ in range(ROUNDS):  # alternating, so that both see the same load
        runs["inproc"].append(_inproc(cfg))
        runs["mavlink"].append(_mavlink())
    out: dict = {"flight": "flights/yaw30.toml (10 s experiment, 250 Hz, 1 kHz physics)", "rounds": ROUNDS}
    for name, rs in runs.items():
        ok = [r for r in rs if "x_realtime_per_core" in r]
        best = max(ok, key=lambda r: r["x_realtime_per_core"]) if ok else {}
        out[name] = {"runs": rs, "best_x_realtime_per_core": best.get("x_realtime_per_core"),
                     "best_x_realtime": max((r["x_realtime"] for r in ok), default=None),
                     "trials_s_per_core": best.get("trials_s_per_core")}
    a, b = out["inproc"]["best_x_realtime_per_core"], out["mavlink"]["best_x_realtime_per_core"]
    out["inproc_over_mavlink_per_core"] = a / b if a and b else None
    out["target_x_realtime_per_core"] = 50.0
    ok = [r for r in runs["inproc"] if "x_realtime_per_core_without_law" in r]
    out["inproc"]["best_x_realtime_per_core_without_law"] = max((r["x_realtime_per_core_without_law"] for r in ok),
                                                                default=None)
    out["inproc"]["best_x_realtime_per_core_with_compiled_law"] = max(
        (r["x_realtime_per_core_with_compiled_law"] for r in ok), default=None)
    out["compiled_law_us_assumed"] = COMPILED_LAW_US
    out["adaptivequadbench_trials_s"] = ADAPTIVEQUADBENCH_TRIALS_S
    out["parts"] = _parts(cfg)
    return out
