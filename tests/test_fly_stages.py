"""Where the flight client's CPU goes per step (issue 16): ``bench.fly_latency.stages`` flies the
real runner with the pymavlink transport against the real mock FCU in lockstep over UDP and
splits the main thread's CPU into the reader wake-up (decode + control step + send + log row),
the control step, the setpoint's ``sendto`` and the rest (event loop, timers, flight sequence).

Timing figures depend on the machine's load: only their structure is asserted (counts exact,
nested stages ordered, the sum identity), never a speed.
"""

from __future__ import annotations

import pytest

from bench import fly_latency


@pytest.fixture(scope="module")
def lockstep():
    return fly_latency.stages(250.0, 2.0, lockstep=True)


def test_stages_lockstep_counts(lockstep):
    """2 s of experiment at 250 Hz in lockstep: 500 steps (one per state, +-2 for the phase
    edges), one reader wake-up per step (the mock sends a state's messages in one datagram),
    the flight completed."""
    r = lockstep
    assert r["status"] == "completed", r
    assert abs(r["steps"] - 500) <= 2, r
    assert 1.0 <= r["wakeups_per_step"] <= 1.1, r


def test_stages_nest_and_sum(lockstep):
    """The stages nest: send < control step < wake-up <= main thread <= process (+ clock
    granularity); the wake-ups plus the rest are the main thread's CPU; the peak resident set
    is known (Linux) and at least the current one."""
    r = lockstep
    assert 0.0 < r["send_us"] < r["step_us"] < r["wakeup_us"], r
    assert r["wakeup_us"] * r["wakeups_per_step"] + r["rest_us"] == pytest.approx(r["main_thread_us"], rel=1e-6)
    assert r["main_thread_us"] <= r["process_us"] * 1.05 + 50.0, r
    assert r["rest_us"] >= -1.0, r
    assert r["peak_rss_mb"] >= r["rss_mb"] > 0.0, r
    assert r["cpu_share"] is None  # lockstep: no real time to share
