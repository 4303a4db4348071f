"""The input logged late (issue 18's PBSID bias in body-rate mode) and the identification's speed.

In body-rate mode the commanded torque is recomputed from the rotor outputs the autopilot reports
(ACTUATOR_OUTPUT_STATUS), and the log row that carries them is written after the rate it is
logged beside: measured on the shipped mock flights (lockstep), the rotor outputs of row k are
those applied about two control periods (8 ms at 250 Hz) before the row's rate. With the input
late, the "delay" from the logged torque to the rate is NEGATIVE; a delay scan from 0 up forced
a causal model onto it, and PBSID (whose VARX predictor sees the late input regress on the rate
the loop already answered) came out biased: ident_roll DC -57 % at +1 sample, -9.5 % at 0,
-0.4 % at -2 samples (N4SID -7.6 / -2.3 / -0.3 %). :func:`offboard.ident.identify_axis` now
scans the delay from ``min_delay`` (default -0.02 s) and re-aligns the record.

Here: the project's physics under PX4's rate loop in process (offboard.ident.sim), the logged
torque made two samples late, the default identification against the airframe's plant.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from test_ident_pe import _loop

from offboard.ident import identify_axis, prbs
from offboard.ident.sim import closed_loop_experiment
from offboard.vehicles.airframe import default_airframe_path, load_airframe

DT = 0.004


@pytest.fixture(scope="module")
def experiment():
    T = 30.0
    exc = np.column_stack([prbs(T, DT, 0.2, 0.5, seed=1), prbs(T, DT, 0.2, 0.5, seed=77),
                           prbs(T, DT, 0.2, 0.5, bits=10, seed=5)])
    return closed_loop_experiment(load_airframe(default_airframe_path()), exc, seed=3, noise=True)


def _late(u: np.ndarray, k: int) -> np.ndarray:
    """``u`` logged ``k`` samples late: row i holds ``u[i - k]`` (the first rows repeat ``u[0]``)."""
    return np.concatenate([np.repeat(u[:1], k), u[:-k]]) if k else u


@pytest.mark.parametrize("late", [0, 2])
def test_a_torque_logged_late_is_realigned_and_identifies_the_plant(experiment, late):
    d = experiment
    u, y = _late(d["u"][:, 0], late), d["y"][:, 0]
    res = identify_axis(u, y, DT)
    dc_true = 450.71 / 2.648
    slow = float(np.max(np.real(res.poles)))
    assert abs(res.dc_gain / dc_true - 1.0) < 0.05, (res.dc_gain, res.delay_scan)
    assert abs(slow / -2.648 - 1.0) < 0.05, res.poles
    # the physics' own 1.5-2 ms of effective delay, less the lateness, within one sample
    assert abs(res.delay - (0.002 - late * DT)) <= DT + 1e-9, res.delay_scan
    assert res.vaf > 99.0
    # the written model's delay is never negative (a late log is not a plant that answers early)
    assert res.tf_delay >= 0.0 and res.model.delay >= 0.0


def _linear_closed_loop(T: float, dt: float, gain: float, pole: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A fast stand-in log (tests/test_ident_pe.py's linear loop): ``gain / (s + pole)``, 25 ms rotor
    lag, PI rate loop, PRBS 0.5 rad/s / 0.2 s on the setpoint, 0.002 rad/s gyro noise."""
    assert dt == DT
    return _loop(prbs(T, dt, 0.2, 0.5, seed=seed + 1), seed=seed, gain=gain, pole=pole)


def test_three_axes_of_sixty_seconds_identify_in_under_five_seconds():
    """Issue 18: 3 axes x 60 s at 250 Hz in under 5 s. Asserted on this process's CPU time, which
    the machine's load does not stretch as it does the wall time (with one BLAS thread the quiet
    wall time is about the CPU time; README has the quiet figure). Measured under load 24-25 on
    this 2-core machine: wall 6.5-17 s with one BLAS thread, 88 s with OpenBLAS's default
    threads (before: 15.1 s under load 4-7)."""
    logs = [_linear_closed_loop(60.0, DT, g, 2.648, s) for g, s in ((450.71, 1), (450.71, 2), (130.0, 3))]
    t0, c0 = time.perf_counter(), time.process_time()
    res = [identify_axis(u, y, DT) for u, y in logs]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    load = os.getloadavg()[0]
    for (g, _), r_ in zip(((450.71, 1), (450.71, 2), (130.0, 3)), res):
        assert abs(r_.dc_gain / (g / 2.648) - 1.0) < 0.05, r_.dc_gain
    assert cpu < 5.0, f"CPU {cpu:.1f} s, wall {wall:.1f} s for 3 axes x 60 s (load {load:.1f})"
