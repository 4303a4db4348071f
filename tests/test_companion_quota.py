"""Companion-computer rehearsal (issue 16): the ``offboard fly`` process under the CPU quota of the
ANT-X's Cortex-A7 companion (``bench/companion.py``: ``1 / DEFAULT_RATIO`` of a core, cgroup v1
``cpu.cfs_quota_us`` or v2 ``cpu.max``), the mock FCU outside the quota, 250 Hz in real time.

Needs a writable cgroup (root): skipped with the reason otherwise. The machine is shared: the
same flight is first flown without a quota, and if the machine cannot hold 250 Hz even then
(overloaded), the quota cannot be judged and the test says so instead of failing.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bench import companion

pytestmark = pytest.mark.slow

_OK, _WHY = companion.CpuQuota.available()
needs_cgroup = pytest.mark.skipif(not _OK, reason=f"no CPU-quota cgroup here: {_WHY}")


def _rows(ts, phase="EXPERIMENT", age=0.3, step=100.0):
    return [{"t": repr(t), "phase": phase, "state_age_ms": repr(age), "step_us": repr(step)} for t in ts]


def test_analyse_counts_skipped_and_late_states():
    """The figures from the log: a gap of 3 periods is 2 skipped states; a setpoint that left
    more than one period after its state is late; NaN is late."""
    ts = [k * 0.004 for k in range(10)] + [0.048, 0.052]  # after 0.036: 0.040, 0.044 missing
    rows = _rows(ts)
    rows[3]["state_age_ms"] = "3.8"  # 3.8 ms + 0.1 ms: not late (within one period)
    rows[4]["state_age_ms"] = "3.95"  # 4.05 ms: late
    rows[5]["step_us"] = "nan"
    rows.insert(0, {"t": "-0.004", "phase": "SETTLE", "state_age_ms": "9", "step_us": "9"})
    r = companion.analyse(rows, 250.0)
    assert r["steps"] == 12
    assert r["skipped_states"] == 2
    assert r["late_steps"] == 2
    assert r["late_fraction"] == pytest.approx(2 / 12)
    assert r["achieved_rate_hz"] == pytest.approx(11 / 0.052)
    assert r["latency_ms"]["max"] == pytest.approx(4.05)
    assert not companion.held({"status": "completed", **r}, 250.0)
    ok = companion.analyse(_rows([k * 0.004 for k in range(100)]), 250.0)
    assert companion.held({"status": "completed", **ok}, 250.0)
    assert not companion.held({"status": "aborted: x", **ok}, 250.0)


@needs_cgroup
def test_cgroup_throttles_a_busy_child_and_is_removed():
    """A busy loop in the cgroup gets about its quota (10 % of a core, 100 ms periods), and
    the cgroup is gone afterwards."""
    with companion.CpuQuota(0.1, name="offboard-test") as cg:
        path = cg.path
        p = subprocess.Popen([sys.executable, "-c", "import time\nt = time.time()\nwhile time.time() - t < 1.5: pass"],
                             preexec_fn=cg.add_self)
        p.wait(30)
        st = cg.stat()
    assert not path.exists()
    assert st["nr_throttled"] >= 5, st
    used = st["nr_periods"] * 0.1  # quota 10 ms of each 100 ms period: at most this much CPU
    assert used > 0.0


def _skipped_frac(r):
    return r.get("skipped_states", 0) / max(1, r.get("steps", 0) + r.get("skipped_states", 0))


@pytest.fixture(scope="module")
def baseline():
    """250 Hz without a quota, flown first: the machine's own share of skipped states (a shared
    VM delays wake-ups whatever the quota). Above 2 % the quota cannot be judged: skipped."""
    base = companion.fly_under_quota(None, 250.0, 4.0)
    if base.get("status") != "completed" or _skipped_frac(base) > 0.02 or base.get("late_fraction", 1) >= 0.01:
        pytest.skip(f"machine overloaded (load {os.getloadavg()[0]:.1f}): without a quota the client flew "
                    f"{base.get('achieved_rate_hz', 0):.0f} Hz, {base.get('skipped_states')} states skipped, "
                    f"{100 * base.get('late_fraction', 1):.1f} % late: the quota cannot be judged")
    return base


def _more_skipped_than_the_machine(r, base, p_value=1e-3):
    """True if the flight ``r`` skipped more states than the machine's own share, ``base``, can
    explain. Skipped states on a shared VM are rare events, a Poisson count each flight: with 9
    skipped in the baseline's 1000 states, 14 in the next flight's is within one sigma of the same
    rate (CI, 2026-12-22, load 4-6: 0.9 % and 1.4 % failed a fixed +0.5 % margin). So: the two
    counts are compared by the exact conditional test of two Poisson rates (given the total, the
    quota flight's count is binomial with its share of the states) and only a count the baseline's
    rate makes less likely than ``p_value`` is more; within 0.5 % of the baseline is never more."""
    from scipy.stats import binomtest

    kq, kb = r.get("skipped_states", 0), base.get("skipped_states", 0)
    nq, nb = r.get("steps", 0) + kq, base.get("steps", 0) + kb
    if _skipped_frac(r) <= _skipped_frac(base) + 0.005:
        return False
    return binomtest(kq, kq + kb, nq / max(1, nq + nb), alternative="greater").pvalue < p_value


def test_more_skipped_than_the_machine():
    """The comparison of skipped counts: within 0.5 % is never more; CI's 14 against 9 in about
    1000 states each is noise; 14 against 0, or 40 against 9, is the quota."""
    def fl(k, n=1000):
        return {"skipped_states": k, "steps": n - k}

    assert not _more_skipped_than_the_machine(fl(4), fl(0))
    assert not _more_skipped_than_the_machine(fl(14), fl(9))
    assert _more_skipped_than_the_machine(fl(14), fl(0))
    assert _more_skipped_than_the_machine(fl(40), fl(9))


def _check_held(r, rate, base):
    """Held: completed, < 1 % late, and no state skipped beyond the machine's own share measured
    without a quota in the same module (:func:`_more_skipped_than_the_machine`; on a quiet
    machine, none at all)."""
    q = 1.0 / companion.DEFAULT_RATIO
    assert r["status"] == "completed", r
    assert r["exit_code"] == 0
    assert r["throttled"]["periods"] > 10  # the client ran in the cgroup
    assert r["cgroup_pids"] == [r["client_pid"]] and r["mock_pid"] not in r["cgroup_pids"]
    # the client's CPU time over its whole run is within its quota of the wall time
    assert r["cpu_s"] <= q * r["wall_s"] * 1.1 + 0.5
    assert not _more_skipped_than_the_machine(r, base), (r, base["skipped_states"])
    assert r["late_fraction"] < 0.01, r
    assert r["achieved_rate_hz"] == pytest.approx(rate, rel=0.01 + max(_skipped_frac(base), _skipped_frac(r)))


@needs_cgroup
def test_125hz_held_at_the_companion_quota(baseline):
    """The rate held at 1/DEFAULT_RATIO of a core (pure Python, before the compiled kernels:
    125 Hz held, 200 Hz not): < 1 % of steps late, no state skipped (beyond the machine's own
    share), completed; the cgroup did throttle (the quota was in force) and held only the
    client."""
    r = companion.fly_under_quota(1.0 / companion.DEFAULT_RATIO, 125.0, 4.0)
    _check_held(r, 125.0, baseline)


@needs_cgroup
def test_250hz_held_at_the_companion_quota(baseline):
    """Issue 16's requirement: 250 Hz, whole law, at 1/DEFAULT_RATIO of a core, < 1 % late,
    nothing skipped (with the compiled law, codec and log rows: bench companion 2026-12-21, quiet,
    250 Hz held at 1/5, 1/8 and 1/12 of a core, 0 states skipped; it was 226.6-250 Hz at 1/8 in
    pure Python)."""
    r = companion.fly_under_quota(1.0 / companion.DEFAULT_RATIO, 250.0, 4.0)
    _check_held(r, 250.0, baseline)


@needs_cgroup
def test_short_cfs_period_is_in_force():
    """``period_us`` reaches the cgroup: with 10 ms periods the client's cgroup counts more
    periods than 100 ms periods could give in the same wall time (the flight may or may not
    hold its rate on a loaded machine: not asserted here)."""
    r = companion.fly_under_quota(1.0 / companion.DEFAULT_RATIO, 125.0, 2.0, period_us=companion.SHORT_PERIOD_US)
    assert r["period_us"] == 10_000
    assert r["cgroup_pids"] == [r["client_pid"]]
    assert r["throttled"]["periods"] > 1.5 * r["wall_s"] / 0.1, r


def test_companion_flies_the_fly_latency_flight():
    """The rehearsal's flight file is bench.fly_latency's flight (whole law, hover), as TOML,
    and a valid flight file (offboard check's loader)."""
    import tomllib

    from bench.fly_latency import flight_dict
    from offboard.flight.config import flight_from_dict

    text = companion.flight_toml(250.0, 4.0)
    assert tomllib.loads(text) == flight_dict(250.0, 4.0, name="companion")
    cfg = flight_from_dict(tomllib.loads(text))
    assert cfg.control.rate_hz == 250.0 and cfg.control.law == "hierarchical"
