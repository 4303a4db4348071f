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
    """The stages nest: (send <) control step < wake-up <= main thread <= process (+ clock
    granularity); the wake-ups plus the rest are the main thread's CPU; the peak resident set
    is known (Linux) and at least the current one."""
    r = lockstep
    # the send is timed on its own on the Python path only (the compiled step sends from C)
    assert r["send_us"] is None or 0.0 < r["send_us"] < r["step_us"], r
    assert 0.0 < r["step_us"] < r["wakeup_us"], r
    assert r["wakeup_us"] * r["wakeups_per_step"] + r["rest_us"] == pytest.approx(r["main_thread_us"], rel=1e-6)
    assert r["main_thread_us"] <= r["process_us"] * 1.05 + 50.0, r
    assert r["rest_us"] >= -1.0, r
    assert r["peak_rss_mb"] >= r["rss_mb"] > 0.0, r
    assert r["cpu_share"] is None  # lockstep: no real time to share


#: Python-level calls per lockstep step (bench.fly_latency.calls_per_step): 115.5 measured
#: 2026-12-21 (69 of them C functions: the syscalls, struct, CRC, math); the bound lets the hot
#: path grow by ~12 % (the watchdog's wall-clock ticks vary the count by ~1 call per step)
#: before this test asks for a look
CALL_BUDGET = 130.0


@pytest.fixture(scope="module")
def calls():
    return fly_latency.calls_per_step(250.0, 2.0)


def test_calls_per_step_on_the_hot_path(calls):
    """A lockstep step (one datagram of three frames in, one setpoint out): one compiled read
    (``Reader.read``; with only the compiled drain one ``recv_all``; in pure Python two recvfrom:
    the datagram, then EAGAIN), one sendto, one reader wake-up and one control step in the link and
    the runner, and at most ``CALL_BUDGET`` Python-level calls in all: a load-independent
    measure of the work per step (CPU times move 2x between runs on this shared VM)."""
    r = calls
    assert r["status"] == "completed", r
    assert abs(r["steps"] - 500) <= 2, r
    assert r["setpoints_per_step"] == pytest.approx(1.0, abs=0.01), r
    if r["compiled_readable"] and r["compiled_steps"]:
        # the loop calls the compiled wake-up (Reader.readable) and it the compiled step
        # (Stepper.step): every experiment step is taken in C, and the one Python call left per
        # step is the trajectory's (1.5 calls a step measured 2026-12-21; 36 before, 118 with no kernel)
        assert r["compiled_steps"] >= r["steps"] - 1, r
        assert r["total"] <= 4.0, r
        # the watchdog's wall-clock ticks (20 ms; more often per step under load): 0.08-0.8 calls a step
        assert r["by_file"].get("offboard/flight/runner.py", 0.0) <= 2.0, r
        return
    if "Reader.read" in r["socket_calls"]:  # the compiled read path: one call (one recvmmsg) a step
        assert r["socket_calls"]["Reader.read"] == pytest.approx(1.0, abs=0.05), r
        assert r["socket_calls"].get("recvfrom", 0.0) == 0.0 and "recv_all" not in r["socket_calls"], r
        # the read path, the row and the envelope check compiled: 36 calls a step (59 without
        # them, 118 with no kernel)
        assert r["total"] <= 45.0, r
    elif "recv_all" in r["socket_calls"]:  # the compiled reader: one call reads both
        assert r["socket_calls"]["recv_all"] == pytest.approx(1.0, abs=0.05), r
        assert r["socket_calls"].get("recvfrom", 0.0) == 0.0, r
    else:
        assert r["socket_calls"]["recvfrom"] == pytest.approx(2.0, abs=0.1), r
    assert r["socket_calls"]["sendto"] == pytest.approx(1.0, abs=0.05), r
    assert 0.0 < r["total"] <= CALL_BUDGET, r
    assert r["by_file"]["offboard/flight/transport/pymavlink_link.py"] <= 10.0, r
    # the compiled law is the instance's step itself: no Python-level call in controller.py at all
    # (absent from by_file); the pure-Python law makes about 12
    assert r["by_file"].get("offboard/flight/controller.py", 0.0) <= 12.0, r


def test_python_build_is_reported():
    """The bench's JSON names the interpreter and its build flags (they move the CPU figures)."""
    import sys

    b = fly_latency.python_build()
    assert b["executable"] == sys.executable
    assert b["version"] == sys.version.split()[0]
    assert isinstance(b["pgo"], bool) and isinstance(b["lto"], bool) and isinstance(b["shared"], bool)


@pytest.mark.slow
def test_direct_variant_flies_without_the_relay():
    """``pymavlink-direct``: the bench flight on the mock's own port (no relay process): the
    experiment flown and logged, a CPU share measured, no external latency (nothing between the two
    to measure it). Real time on a shared machine: a loaded run skips states (206 of 250 in CI's
    parallel pass), so only half the steps are asserted, as the module asserts no speed."""
    r = fly_latency._fly_once("pymavlink-direct", 250.0, 1.0)
    assert r["status"] == "completed"
    assert r["steps"] >= 125 and 125.0 <= r["achieved_rate_hz"] <= 251.0
    assert 0.0 < r["cpu_share"] < 1.0
    assert r["external_ms"] == {"n": 0} and r["internal_ms"]["n"] == r["steps"]
