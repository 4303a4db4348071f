"""The torque between two log samples (issue 18, ground truth on a second plant).

In body-rate mode the torque is recomputed from ONE rotor-output report per log sample, while the
autopilot's rate loop runs faster (the mock: 1 kHz). In process, the project's physics under the
airframe's PX4 rate PID at 1 kHz on the true rate, the measured rate and the last output of each
4 ms interval logged (what the mock reports), PRBS 0.5 rad/s / 0.2 s on roll, 20 s, gyro noise on,
585.92/(s + 3.972) (antx_other_plant): measured, seed 1 / 2, slow pole +4.51 / +4.44 %, DC -0.3 /
-0.2 % (the theory, ``offboard.ident.intersample``: ``1 / (1 - delta b Kp) - 1`` = +4.2 % for
delta 1.5 ms); the interval's mean torque logged instead: pole +0.13 %; the last output corrected
(``intersample_correction``): pole -0.15 / -0.16 %, DC -0.15 / -0.12 %.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from offboard.control.inner_loop import RatePID
from offboard.ident import identify_axis
from offboard.ident.intersample import align_outputs, intersample_correction, report_offset
from offboard.ident.signals import prbs
from offboard.vehicles.airframe import load_airframe
from offboard.vehicles.multirotor import Multirotor

REPO = Path(__file__).resolve().parents[1]
OTHER = REPO / "offboard" / "vehicles" / "airframes" / "antx_other_plant.toml"


def _fast_loop(af, T: float, seed: int, sub: int = 4):
    """PID every 1 ms on the true rate, the measured rate and the interval's last / mean output at 250 Hz."""
    h = 0.004 / sub
    veh = Multirotor(af, seed=seed, noise=True)
    veh.reset(p=(0.0, 0.0, -1e4))
    g = af.rate_gains()
    pid = RatePID.from_gains(g, h)
    n = int(round(T * 250))
    e = prbs(T, 0.004, 0.2, 0.5, bits=10, seed=seed)[:n]
    last, mean, y = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    thr = af.hover_thrust_norm
    for k in range(n):
        y[k] = veh.measurement_floats()[2]
        us = []
        for _ in range(sub):
            tq = np.array(pid.update(np.array([e[k], 0.0, 0.0]), np.array(veh.body_rate)))
            us.append(tq)
            veh.step_normalized(thr, tq, h)
        last[k], mean[k] = us[-1], np.mean(us, axis=0)
    return last, mean, y, g


def _errors(af, u, y):
    P = af.plants["roll"]
    dc_t = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
    pole_t = float(np.max(np.linalg.eigvals(P.A).real))
    r = identify_axis(u[:, 0], y[:, 0], 0.004, min_delay=-0.02)
    pole = max(p.real for p in r.poles)
    return r.dc_gain / dc_t - 1.0, pole / pole_t - 1.0


@pytest.fixture(scope="module")
def fast():
    af = load_airframe(OTHER)
    return af, _fast_loop(af, 20.0, 1)


def test_one_report_per_sample_of_a_faster_loop_biases_the_pole_and_the_correction_removes_it(fast):
    af, (last, mean, y, g) = fast
    dc, pole = _errors(af, last, y)
    assert 0.03 < pole < 0.06 and abs(dc) < 0.01, (dc, pole)  # measured +4.5 %, DC -0.3 %
    dc, pole = _errors(af, mean, y)
    assert abs(pole) < 0.01 and abs(dc) < 0.01, (dc, pole)
    dc, pole = _errors(af, intersample_correction(last, y, 0.004, g, 0.001), y)
    assert abs(pole) < 0.01 and abs(dc) < 0.01, (dc, pole)  # measured -0.15 %, -0.15 %


def test_the_correction_leaves_a_loop_as_fast_as_the_log_alone():
    u = np.random.default_rng(0).standard_normal((100, 3))
    w = np.random.default_rng(1).standard_normal((100, 3))
    g = {"Kp": np.ones(3), "Kd": np.zeros(3), "N": np.full(3, 100.0), "k": np.ones(3)}
    assert np.array_equal(intersample_correction(u, w, 0.004, g, 0.004), u)
    # a report at the interval's start of a loop as fast as the log: delta 0
    assert np.allclose(intersample_correction(u, w, 0.004, g, 0.004, stamp_offset=np.zeros(100)), u)
    assert report_offset(0.004, 0.001) == pytest.approx(0.0015)  # the mock: the last of four


def test_outputs_are_aligned_by_their_stamp_not_by_arrival():
    dt = 0.004
    t = np.arange(200) * dt
    true = np.sin(np.arange(200) * 0.3)[:, None] * np.ones((1, 4))
    # the output of interval k, stamped 3 ms into it (the mock's last of four); it reaches the log one
    # row late on most rows and two rows late on some (arrival jitter): by arrival the torque's delay
    # would jitter between one and two samples
    stamps = t + 0.003
    late = np.where(np.arange(200) % 7 == 0, 2, 1)
    rows_idx = np.clip(np.arange(200) - late, 0, None)
    got, off = align_outputs(t, stamps[rows_idx], true[rows_idx], dt)
    ok = np.isfinite(got[:, 0])
    logged = np.isin(np.arange(200), rows_idx)  # an output overtaken by the next never reached the log
    assert np.array_equal(ok, logged) and ok.sum() > 150
    assert np.array_equal(got[ok], true[ok])
    assert np.allclose(off[ok], 0.003)
    # PX4: one output per gyro sample, stamped just after it: the output of the row's own sample
    got, off = align_outputs(t, t + 0.0003, true, dt)
    assert np.array_equal(got, true) and np.allclose(off, 0.0003)
