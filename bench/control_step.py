"""Cost of one control step of the UAV flights, without the inner PID (target < 20 us).

The step timed is the whole per-step law that runs on the companion computer in body-rate mode
(DESIGN.md, "Data flow"), with the thesis's section 6.2 settings::

    f_d            = PositionController.update(p, v, p_d, v_d, a_d, dt)      (2.16)-(2.19)
    R_d, T_c       = desired_attitude_lee(f_d, yaw_d)                        (2.17), Lee's rule
    R_f, w_f, dw_f = GeometricCommandFilter(30 rad/s).update(R_d, dt)        (2.37)-(2.38)
    out            = GeodesicOuterLoop(k2 5, k_max 3, k_min 0.01, mask (1,1,0))(R, w, R_d, w_f, dw_f)
                     (4.20)-(4.24), (6.4)   -- or HierarchicalOuterLoop(K_r = (3, 3, 17)), Table 6.4

at 250 Hz. The inputs come from a closed-loop run along a realistic trajectory (a 1 m circle at
1.5 rad/s, section 6.2.3, with +-30 deg yaw steps every 10 s, section 6.2.4) on a simple
stand-in vehicle (translation (2.15) without drag, body rate following ``w_v`` with a 30 ms
lag); the run is recorded first and then replayed into fresh controllers, so only the law is
timed (the same inputs reproduce the same internal states). Each step is timed with
``time.perf_counter_ns``; the result gives median, p90, p99 and max, the share of each stage
(timed in a separate pass) and the top functions of a ``cProfile`` pass.

``flight_controller_step`` (per law, same run): the whole step the flights fly,
:meth:`offboard.flight.controller.FlightController.step` of ``flights/yaw30.toml`` (with the law
overridden; drag feedforward on, the clipped thrust, the envelope, the Command) on the same
recorded inputs, once in Python (``native=False``, what ``OFFBOARD_NATIVE=0`` flies) and once
compiled (``native=True``, ``offboard/native/law.c``), alternating three passes of each; the
outputs of the two are checked bit for bit on every step (``bit_identical``). Target of the
compiled step: median < 3 us (issue 16).
"""

from __future__ import annotations

import cProfile
import gc
import math
import pstats
import time
import warnings

import numpy as np

from offboard.control import so3
from offboard.control.command_filter import GeometricCommandFilter
from offboard.control.outer_loop import GeodesicOuterLoop, HierarchicalOuterLoop, Prop22Warning
from offboard.control.position import PositionController, desired_attitude_lee

DESCRIPTION = "one control step: position + Lee attitude + command filter + outer loop (no inner PID)"

#: Number of timed steps per law (80 s of flight at 250 Hz).
N_STEPS = 20000
#: Control period, s (250 Hz, the ANT-X rate).
DT = 1.0 / 250.0
#: Target per step, us.
TARGET_US = 20.0
#: Target of the compiled FlightController.step, us (issue 16).
NATIVE_TARGET_US = 3.0

_MASS = 0.31  # kg, ANT-X
_G = 9.80665
_RADIUS, _OMEGA, _ALT = 1.0, 1.5, -1.0  # m, rad/s, m (NED: 1 m up)
_YAW_STEP, _YAW_PERIOD = math.radians(30.0), 10.0  # rad, s
_RATE_LAG = 0.03  # s, stand-in for the inner loop + airframe


def _reference(t: float):
    """Circle (section 6.2.3) and yaw steps (section 6.2.4): p_d, v_d, a_d (NED), yaw_d."""
    c, s = math.cos(_OMEGA * t), math.sin(_OMEGA * t)
    p_d = np.array((_RADIUS * c, _RADIUS * s, _ALT))
    v_d = np.array((-_RADIUS * _OMEGA * s, _RADIUS * _OMEGA * c, 0.0))
    a_d = np.array((-_RADIUS * _OMEGA**2 * c, -_RADIUS * _OMEGA**2 * s, 0.0))
    yaw_d = _YAW_STEP if int(t // _YAW_PERIOD) % 2 else 0.0
    return p_d, v_d, a_d, yaw_d


def _make_law(kind: str):
    """Fresh controller objects for ``kind`` in {"geodesic", "hierarchical"}."""
    pos = PositionController(_MASS, kp=4.0, kd=4.0, ki=0.8, anti_windup="px4")  # what the flights fly
    filt = GeometricCommandFilter(omega_n=30.0, xi=1.0)
    if kind == "geodesic":
        outer = GeodesicOuterLoop(k2=5.0, k_max=3.0, k_min=0.01, n=4, feedforward_mask=(1.0, 1.0, 0.0))
    elif kind == "hierarchical":
        outer = HierarchicalOuterLoop((3.0, 3.0, 17.0))
    else:
        raise ValueError(kind)
    return pos, filt, outer


def _step(pos, filt, outer, p, v, R, w, p_d, v_d, a_d, yaw_d, dt):
    """The timed control step; returns the outer-loop output and the collective thrust (N)."""
    f_d = pos.update(p, v, p_d, v_d, a_d, dt)
    R_d, T_c = desired_attitude_lee(f_d, yaw_d)
    _, w_f, dw_f = filt.update(R_d, dt)
    return outer(R, w, R_d, w_f, dw_f), T_c


def record_inputs(kind: str, n: int = N_STEPS, dt: float = DT) -> tuple[list[tuple], dict[str, float]]:
    """Close the loop on the stand-in vehicle and record the controller inputs of each step.

    Returns
    -------
    inputs : list of tuple
        ``(p, v, R, w, p_d, v_d, a_d, yaw_d)`` per step.
    flight : dict
        What the recorded flight looks like: largest position error after the first 5 s (m),
        largest tilt (deg), largest body rate (rad/s).
    """
    pos, filt, outer = _make_law(kind)
    p = np.array((_RADIUS, 0.0, _ALT))
    v = np.zeros(3)
    R = np.eye(3)
    w = np.zeros(3)
    e3 = np.array((0.0, 0.0, 1.0))
    lag = 1.0 - math.exp(-dt / _RATE_LAG)
    inputs = []
    pos_err, tilt, rate = 0.0, 0.0, 0.0
    for k in range(n):
        p_d, v_d, a_d, yaw_d = _reference(k * dt)
        inputs.append((p.copy(), v.copy(), R.copy(), w.copy(), p_d, v_d, a_d, yaw_d))
        if k * dt >= 5.0:
            pos_err = max(pos_err, float(np.linalg.norm(p - p_d)))
        tilt = max(tilt, math.degrees(math.acos(max(-1.0, min(1.0, R[2, 2])))))
        rate = max(rate, float(np.linalg.norm(w)))
        out, T_c = _step(pos, filt, outer, p, v, R, w, p_d, v_d, a_d, yaw_d, dt)
        w_next = w + lag * (out.w_v - w)
        R = so3.integrate_body(R, 0.5 * (w + w_next), dt)
        w = w_next
        acc = _G * e3 - (T_c / _MASS) * (R @ e3)
        v = v + dt * acc
        p = p + dt * v
    flight = {"max_pos_err_after_5s_m": pos_err, "max_tilt_deg": tilt, "max_rate_rad_s": rate}
    return inputs, flight


def _percentiles(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1000.0
    return {
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
    }


def time_steps(kind: str, inputs: list[tuple], dt: float = DT) -> np.ndarray:
    """Per-step wall time (ns) of the control step replayed on ``inputs``."""
    pos, filt, outer = _make_law(kind)
    clock = time.perf_counter_ns
    out = np.empty(len(inputs), dtype=np.int64)
    for k, (p, v, R, w, p_d, v_d, a_d, yaw_d) in enumerate(inputs):
        t0 = clock()
        f_d = pos.update(p, v, p_d, v_d, a_d, dt)
        R_d, _ = desired_attitude_lee(f_d, yaw_d)
        _, w_f, dw_f = filt.update(R_d, dt)
        outer(R, w, R_d, w_f, dw_f)
        out[k] = clock() - t0
    return out


def time_stages(kind: str, inputs: list[tuple], dt: float = DT) -> dict[str, float]:
    """Median wall time (us) of each stage of the step (a separate pass, timer between stages)."""
    pos, filt, outer = _make_law(kind)
    clock = time.perf_counter_ns
    st = np.empty((len(inputs), 4), dtype=np.int64)
    for k, (p, v, R, w, p_d, v_d, a_d, yaw_d) in enumerate(inputs):
        t0 = clock()
        f_d = pos.update(p, v, p_d, v_d, a_d, dt)
        t1 = clock()
        R_d, _ = desired_attitude_lee(f_d, yaw_d)
        t2 = clock()
        _, w_f, dw_f = filt.update(R_d, dt)
        t3 = clock()
        outer(R, w, R_d, w_f, dw_f)
        t4 = clock()
        st[k] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3)
    med = np.median(st, axis=0) / 1000.0
    names = ("position_update", "desired_attitude_lee", "command_filter_update", f"{kind}_outer_loop")
    return {f"{n}_us": float(x) for n, x in zip(names, med)}


def profile(kind: str, inputs: list[tuple], dt: float = DT, top: int = 8) -> list[dict]:
    """``cProfile`` of the replay: the ``top`` functions by own time, us per call (profiler inflated)."""
    pos, filt, outer = _make_law(kind)
    prof = cProfile.Profile()
    prof.enable()
    for p, v, R, w, p_d, v_d, a_d, yaw_d in inputs:
        f_d = pos.update(p, v, p_d, v_d, a_d, dt)
        R_d, _ = desired_attitude_lee(f_d, yaw_d)
        _, w_f, dw_f = filt.update(R_d, dt)
        outer(R, w, R_d, w_f, dw_f)
    prof.disable()
    stats = pstats.Stats(prof)
    rows = []
    for (filename, line, func), (cc, nc, tt, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        rows.append((tt, func, filename, line, nc, ct))
    rows.sort(reverse=True)
    n = len(inputs)
    out = []
    for tt, func, filename, line, nc, ct in rows[:top]:
        short = filename.split("/offboard/")[-1] if "/offboard/" in filename else filename.rsplit("/", 1)[-1]
        out.append(
            {
                "function": f"{short}:{line}({func})",
                "calls_per_step": round(nc / n, 3),
                "own_us_per_step": round(tt / n * 1e6, 3),
                "cum_us_per_step": round(ct / n * 1e6, 3),
            }
        )
    return out


def _timer_overhead_ns(n: int = 20000) -> float:
    clock = time.perf_counter_ns
    d = np.empty(n, dtype=np.int64)
    for k in range(n):
        t0 = clock()
        d[k] = clock() - t0
    return float(np.median(d))


def _measure(kind: str, inputs: list[tuple], profile_steps: int) -> dict:
    """Percentiles of the step, stage medians and the profile for one law."""
    time_steps(kind, inputs[:2000])  # warm-up
    gc.collect()
    stats: dict = _percentiles(time_steps(kind, inputs))
    stats["meets_target"] = bool(stats["median_us"] < TARGET_US)
    stats["stages_median"] = time_stages(kind, inputs)
    stats["profile_top"] = profile(kind, inputs[:profile_steps])
    return stats


class _State:
    __slots__ = ("p", "v", "q", "w")

    def __init__(self, p, v, q, w) -> None:
        self.p, self.v, self.q, self.w = p, v, q, w


def time_flight_controller(kind: str, inputs: list[tuple], dt: float = DT, passes: int = 3) -> dict:
    """``FlightController.step`` in Python and compiled on ``inputs`` (see the module docstring).

    Returns percentiles (us) of each, the ratio of the medians, and whether every output was the
    same bit for bit (``None`` when the compiled law is not built).
    """
    from pathlib import Path

    from offboard.control.so3 import rot_to_quat_rows
    from offboard.flight.config import load_flight
    from offboard.flight.controller import FlightController
    from offboard.flight.trajectory import Setpoint

    cfg = load_flight(Path(__file__).resolve().parents[1] / "flights" / "yaw30.toml", {"control.law": kind})
    rows = [(_State(tuple(p.tolist()), tuple(v.tolist()), rot_to_quat_rows(R), tuple(w.tolist())),
             Setpoint(p_d, v_d, a_d, float(yaw_d), 0.0)) for p, v, R, w, p_d, v_d, a_d, yaw_d in inputs]
    probe = FlightController.from_config(cfg)
    modes = [False, True] if probe.native else [False]
    clock = time.perf_counter_ns
    times: dict = {m: [] for m in modes}
    cpu: dict = {m: [] for m in modes}
    outs: dict = {}
    for _ in range(passes):
        for m in modes:
            ctrl = FlightController.from_config(cfg, native=m)
            step = ctrl.step
            d = np.empty(len(rows), dtype=np.int64)
            res = []
            gc.collect()
            c0 = time.process_time_ns()
            for k, (st, sp) in enumerate(rows):
                t0 = clock()
                c = step(st, sp, dt)
                d[k] = clock() - t0
                res.append(c)
            cpu[m].append((time.process_time_ns() - c0) / len(rows) / 1000.0)
            times[m].append(d)
            outs[m] = res
    out: dict = {"python": _percentiles(np.concatenate(times[False]))}
    # CPU time of a whole pass per step (timer included): less inflated than the wall-clock
    # percentiles when the machine is shared (another process holding the core is not counted)
    out["python"]["cpu_us_per_step"] = float(np.median(cpu[False]))
    if True in times:
        out["native"] = _percentiles(np.concatenate(times[True]))
        out["native"]["cpu_us_per_step"] = float(np.median(cpu[True]))
        out["speedup_median"] = out["python"]["median_us"] / out["native"]["median_us"]
        out["native_meets_target"] = bool(out["native"]["median_us"] < NATIVE_TARGET_US)
        fields = ("w_v_floats", "thrust_norm", "att_err", "T_c", "euler_d")
        same = all(getattr(a, f) == getattr(b, f) for a, b in zip(outs[False], outs[True]) for f in fields)
        same = same and all(np.array_equal(a.R_e, b.R_e) and np.array_equal(a.dw_v, b.dw_v)
                            and np.array_equal(a.w_d, b.w_d) for a, b in zip(outs[False], outs[True]))
        out["bit_identical"] = bool(same)
    else:
        out["native"] = None
        out["bit_identical"] = None
    return out


def run(n_steps: int = N_STEPS, profile_steps: int = 5000) -> dict:
    """Benchmark both laws; see the module docstring. Returns a JSON-serializable dict."""
    result: dict = {
        "description": DESCRIPTION,
        "steps": n_steps,
        "dt_s": DT,
        "target_us": TARGET_US,
        "native_target_us": NATIVE_TARGET_US,
        "timer_overhead_ns": _timer_overhead_ns(),
    }
    for kind in ("geodesic", "hierarchical"):
        with warnings.catch_warnings():
            # Table 6.4's K_r = (3, 3, 17) has two equal eigenvalues (Prop22Warning): expected.
            warnings.simplefilter("ignore", Prop22Warning)
            inputs, flight = record_inputs(kind, n_steps)
            stats = _measure(kind, inputs, profile_steps)
            stats["flight_controller_step"] = time_flight_controller(kind, inputs)
        stats["flight"] = flight
        result[kind] = stats
    return result
