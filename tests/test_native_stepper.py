"""The compiled step (``offboard.native._step.Stepper``) against its reference, ``FlightRunner._on_state``.

Each flight here is flown twice in lockstep against the real mock FCU over UDP, with the real
pymavlink link and runner: once with the compiled step (what ``offboard fly`` uses) and once with
the Python reference (the runner's ``_state_callback`` handing every state to ``_on_state``). A
lockstep flight repeats bit for bit, so the two logs must be identical from ARM through the
descent in every logged number but the wall-clock columns (``state_age_ms``, ``step_us``), the
flight time ``t`` and the heartbeat's ``mode`` (both set by the vehicle time the flight started
at, see tests/test_fly_e2e.py::test_lockstep_flights_side_by_side_repeat), and the compiled step
must have taken the experiment's states. Besides the plain flight: torque mode, a trajectory that
raises, one that gives a non-finite command and one that leaves the geofence: each ends the same
way, at the same row, with the same event.
"""

from __future__ import annotations

import csv
import itertools
import math
import random
import re
import struct

import pytest

from offboard import native
from offboard.commands.fly import MockFCU, free_udp_port
from offboard.flight.config import flight_from_dict
from offboard.flight.runner import FlightRunner, run_event_loop
from offboard.flight.trajectory import Setpoint
from offboard.flight.transport import make_transport

_step = native.load("step")
pytestmark = pytest.mark.skipif(_step is None or not hasattr(_step, "Stepper"),
                                reason="offboard.native._step not built")

#: columns the two runs may differ in: wall-clock timings, and what the start's vehicle time sets
_FREE = ("t", "mode", "state_age_ms", "step_us")


def _flight(**over) -> dict:
    d = {
        "flight": {"name": "stepper", "duration": 1.6, "settle_time": 0.5},
        "control": {"rate_hz": 250.0, "law": "hierarchical", "command_filter": {"omega_n": 30.0},
                    "hierarchical": {"K_r": [3.0, 3.1, 17.0]}},
        "link": {"telemetry_hz": 250.0},
        "trajectory": {"kind": "steps", "start": [0.0, 0.0, -1.0],
                       "steps": [{"t": 0.5, "position": [0.5, 0.0, -1.2], "yaw_deg": 60.0}]},
        "safety": {"telemetry_timeout": 1.0},  # lockstep on a shared machine
        "mock": {"lockstep": True},
    }
    for k, v in over.items():
        d[k].update(v)
    return d


class _Raises:
    """The flight's trajectory, raising from experiment time ``at`` s on."""

    def __init__(self, traj, at: float):
        self.traj, self.at = traj, at

    def __call__(self, t: float) -> Setpoint:
        if t >= self.at:
            raise RuntimeError("trajectory fault injected by the test")
        return self.traj(t)


class _NaNThrust:
    """The flight's controller step, its command's thrust NaN from the ``at``-th experiment step on."""

    def __init__(self, runner, at: int):
        self.runner, self.step, self.at, self.n = runner, runner.controller.step, at, 0

    def __call__(self, s, sp, dt, ex=None):
        cmd = self.step(s, sp, dt, ex)
        if self.runner._phase.value == "EXPERIMENT":
            self.n += 1
            if self.n >= self.at:
                cmd.thrust_norm = math.nan
        return cmd


class _Away(_Raises):
    """The flight's trajectory, a target 4 m beyond the geofence's +x side from ``at`` s on."""

    def __call__(self, t: float) -> Setpoint:
        sp = self.traj(t)
        return sp._replace(p_d=(10.0, 0.0, -1.0)) if t >= self.at else sp


def _fly(tmp_path, d: dict, compiled: bool, wrap=None, wrap_step=None):
    """One lockstep flight; (rows from ARM through the last LAND row or the first abort row, header, result,
    the states the compiled step took, the events from the experiment on)."""
    cfg = flight_from_dict(d)
    tag = "c" if compiled else "py"
    port = free_udp_port()
    mock = MockFCU(cfg, port, tmp_path / f"mock-{tag}")

    class Runner(FlightRunner):
        def _state_callback(self):
            return super()._state_callback() if compiled else self._on_state

    mock.start()
    try:
        tr = make_transport("pymavlink", f"udpin://127.0.0.1:{port}")
        runner = Runner(cfg, tr, tmp_path / f"logs-{tag}", mock=True, status_file=None, handle_signals=False)
        if wrap is not None:
            runner.plan.trajectory = wrap(runner.plan.trajectory)
        if wrap_step is not None:
            runner.controller.step = wrap_step(runner)
        res = run_event_loop(runner.run())
    finally:
        mock.stop()
    rows = list(csv.reader(open(res.run_dir / "timeseries.csv", encoding="utf-8")))
    head, body = rows[0], rows[1:]
    ip = head.index("phase")
    first = next(k for k, r in enumerate(body) if r[ip] == "ARM")
    last = max(k for k, r in enumerate(body) if r[ip] in ("LAND", "EXPERIMENT", "ARM"))
    # an abort: through its first row (the state it was decided at); after it the vehicle's
    # own LAND flies, commanded from an executor thread, at a wall-clock time
    last = next((k for k, r in enumerate(body) if r[ip].startswith("ABORT")), last)
    keep = [j for j, h in enumerate(head) if h not in _FREE]
    flown = [[r[j] for j in keep] for r in body[first:last + 1]]
    fast = runner._stepper.counts()[0] if runner._stepper is not None else 0
    cs = res.summary.get("compiled_step")
    assert (cs is None) if runner._stepper is None else (cs["compiled"] == fast and cs["reference"] > 0), cs
    exp = [(round(t, 3), kind, msg) for t, kind, msg in res.events
           if kind in ("EXPERIMENT", "LAND", "ABORT_LAND", "TRACEBACK", "COMMAND")]
    return flown, head, res, fast, exp, [r[ip] for r in body]


def _compare(tmp_path, d, wrap=None, wrap_step=None, hold=False):
    if hold:  # an abort commands Hold: the flight ends there (no 10 s descent in real time)
        d["safety"]["on_breach"] = "hold"
    a, head, ra, fast, ea, pa = _fly(tmp_path, d, True, wrap, wrap_step)
    b, _, rb, fast_py, eb, pb = _fly(tmp_path, d, False, wrap, wrap_step)
    assert fast_py == 0
    # the same ending (its flight time "at t = ..." is set by the start's vehicle time: the rows
    # below show it is the same row)
    assert re.sub(r"at t = [0-9.]+ s", "", ra.status) == re.sub(r"at t = [0-9.]+ s", "", rb.status), \
        (ra.status, rb.status)
    n_exp = pa.count("EXPERIMENT")
    assert n_exp == pb.count("EXPERIMENT") > 50
    assert fast >= n_exp - 1, (fast, n_exp)  # every experiment state but the one that ends it
    # the landing's end may come from the 10 Hz landed state (its phase is the start's): compare
    # every row both runs have, through the experiment and the descent
    assert abs(len(a) - len(b)) <= 25, ([(ph, len(list(g))) for ph, g in itertools.groupby(pa)],
                                        [(ph, len(list(g))) for ph, g in itertools.groupby(pb)])
    diff = [(k, x, y) for k, (x, y) in enumerate(zip(a, b)) if x != y]
    assert not diff, f"{len(diff)} of {min(len(a), len(b))} rows differ, the first: {diff[0]}"
    # the events of the experiment and its end: the same, at the same flight times relative to
    # the experiment's start
    t0a, t0b = ea[0][0], eb[0][0]
    def rel(events, t0):
        # a COMMAND's answer comes at a wall-clock time (sent from an executor thread)
        return [(None if k == "COMMAND" else round(t - t0, 3), k, re.sub(r"at t = [0-9.]+ s", "", m))
                for t, k, m in events]

    # a traceback shows the frames that ran (the compiled step has no _on_state / _fly / update
    # frames): the same exception, the same last line
    tb_a = [m for _, k, m in ea if k == "TRACEBACK"]
    tb_b = [m for _, k, m in eb if k == "TRACEBACK"]
    assert bool(tb_a) == bool(tb_b) and tb_a[-1:] == tb_b[-1:], (tb_a, tb_b)
    assert [e for e in rel(ea, t0a) if e[1] != "TRACEBACK"] == [e for e in rel(eb, t0b) if e[1] != "TRACEBACK"]
    return ra, ea, n_exp, fast


def test_compiled_step_flies_the_reference_bit_for_bit(tmp_path):
    ra, _, n_exp, fast = _compare(tmp_path, _flight())
    assert ra.status == "completed"
    assert n_exp >= 380 and fast >= n_exp - 1


def test_compiled_step_in_torque_mode(tmp_path):
    ra, _, _, _ = _compare(tmp_path, _flight(control={"setpoint_mode": "torque"}))
    assert ra.status == "completed"


def test_a_trajectory_that_raises_aborts_at_the_same_row(tmp_path):
    ra, events, n_exp, _ = _compare(tmp_path, _flight(), wrap=lambda tr: _Raises(tr, 0.6), hold=True)
    assert ra.status.startswith("aborted: control step failed: RuntimeError: trajectory fault injected")
    assert any(k == "TRACEBACK" and "trajectory fault injected" in m for _, k, m in events)
    assert 140 <= n_exp <= 160  # 0.6 s at 250 Hz


def test_a_non_finite_command_aborts_at_the_same_row(tmp_path):
    ra, _, n_exp, _ = _compare(tmp_path, _flight(), wrap_step=lambda runner: _NaNThrust(runner, 150), hold=True)
    assert "non-finite command (thrust nan" in ra.status, ra.status
    assert n_exp == 149  # the 150th state is the abort's (logged as ABORT_LAND)


def test_a_geofence_breach_aborts_at_the_same_row(tmp_path):
    ra, _, n_exp, _ = _compare(tmp_path, _flight(flight={"duration": 6.0}), wrap=lambda tr: _Away(tr, 0.2), hold=True)
    assert "outside the geofence" in ra.status, ra.status
    assert n_exp < 6.0 * 250


def _random_double(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.2:
        return struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0]
    if r < 0.5:
        return rng.uniform(-1, 1) * 10 ** rng.uniform(-12, 7)
    if r < 0.75:  # on and beside the half-way points of the 9th decimal (ties)
        return rng.randint(-10 ** 9, 10 ** 9) / 1e9 + rng.choice((0.0, 5e-10, -5e-10, 4.9999e-10))
    if r < 0.9:  # the same for the 6th
        return rng.randint(-10 ** 7, 10 ** 7) / 1e6 + rng.choice((5e-7, -5e-7))
    return rng.uniform(0.0, 1e4) - rng.uniform(0.0, 1e4)  # differences of vehicle times


@pytest.mark.parametrize("seed", range(4))
def test_round_is_float_round_bit_for_bit(seed):
    """The step's rounding of vehicle-time differences (``round(x, 9)``) and of the outputs'
    age (``round(x, 6)``) is CPython's, sign of zero, NaN and infinities included."""
    rng = random.Random(seed)
    xs = [_random_double(rng) for _ in range(50_000)]
    xs += [0.0, -0.0, math.inf, -math.inf, math.nan, 2.5e-9, 5e-7, 1e15, -1e-12, 1.0000000005]
    for nd in (6, 9):
        for x in xs:
            want, got = round(x, nd), _step.round_(x, nd)
            if want != want:
                assert got != got, x
            else:
                assert struct.pack("<d", got) == struct.pack("<d", want), (x, nd, got, want)
    with pytest.raises(ValueError):
        _step.round_(1.0, 3)


def test_a_subclass_with_its_own_step_flies_the_python(tmp_path):
    """A runner subclass that overrides a step the compiled one does in C keeps its own."""
    seen = []

    class Mine(FlightRunner):
        def _fly(self, s, phase, dt):
            seen.append(phase)
            return super()._fly(s, phase, dt)

    cfg = flight_from_dict(_flight(flight={"duration": 0.6}))
    port = free_udp_port()
    mock = MockFCU(cfg, port, tmp_path / "mock")
    mock.start()
    try:
        runner = Mine(cfg, make_transport("pymavlink", f"udpin://127.0.0.1:{port}"), tmp_path / "logs",
                      mock=True, status_file=None, handle_signals=False)
        res = run_event_loop(runner.run())
    finally:
        mock.stop()
    assert res.status == "completed"
    assert runner._stepper is None
    assert sum(1 for p in seen if p.value == "EXPERIMENT") >= 120
