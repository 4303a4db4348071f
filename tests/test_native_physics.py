"""The compiled 1 kHz physics step (offboard/native/physics.c) against its pure-Python reference.

``offboard.native._physics`` does ``Multirotor._substep`` and ``SimulatedPX4._physics_step``
(PX4's rate PID, the yaw torque filter, the allocation and its saturation flags) with the same
arithmetic in the same order (``-ffp-contract=off``), so every number is equal (``==``, 0 ulp):
no bound is needed. The draws of the gusts, the Dryden filter, the SO(3) re-projection and the
touchdown are the reference's own Python, called back. Long seeded random flights, with
saturation, non-finite and extreme setpoints, Dryden turbulence, Gauss-Markov gusts, an input
delay, a touchdown and the re-projection, compare the whole state after every step.
"""

from __future__ import annotations

import dataclasses
import math
import random

import pytest

import mock_fcu.px4_autopilot as px4_autopilot
import offboard.vehicles.multirotor as multirotor
from mock_fcu.params import ParamStore, default_param_defs
from mock_fcu.px4_autopilot import SimulatedPX4
from mock_fcu.vehicle_fsm import CMD_COMPONENT_ARM_DISARM, CMD_DO_SET_MODE, MavResult
from offboard import native
from offboard.vehicles.airframe import WindSpec, load_airframe
from offboard.vehicles.multirotor import Multirotor

KERNEL = native.load("physics")
pytestmark = pytest.mark.skipif(KERNEL is None and not native.enabled(), reason="OFFBOARD_NATIVE=0")


def test_kernel_is_built_and_used():
    """The kernel is built (``make native``) and both the mock's autopilot and Multirotor use it."""
    assert KERNEL is not None, "offboard.native._physics is not built: make native"
    af = load_airframe()
    sim = SimulatedPX4(af, ParamStore(default_param_defs(af, sysid=1), {}), seed=1)
    assert sim._kern is KERNEL and sim.mr._native is KERNEL


@pytest.fixture(scope="module")
def antx():
    return load_airframe()


def _sim(af, native_on: bool, params=None, seed=1, gusts=None):
    sim = SimulatedPX4(af, ParamStore(default_param_defs(af, sysid=1), params or {}), seed=seed)
    if not native_on:
        sim._kern = None
        sim.mr._native = None
    if gusts is not None:
        sim.mr.set_wind(*gusts)
    return sim


def _state(s: SimulatedPX4) -> tuple:
    mr, rate = s.mr, s.rate
    pid = rate.pid
    return (s._k, s.steps, s.nonfinite_guards, tuple(s._T_cmd), s.t,
            tuple(mr._p), tuple(mr._v), tuple(map(tuple, mr._Rl)), tuple(mr._w), tuple(mr._dw), tuple(mr._a),
            tuple(mr._T), tuple(mr._xs), tuple(mr._wind), mr._landed, mr._t, mr._t_touch, mr._nrot,
            tuple(mr._gust), tuple(mr._dry), getattr(mr, "_dryden_k", None), mr._delay_i, tuple(mr._delay_buf),
            tuple(pid._int), tuple(pid._dwf), pid._w_prev, tuple(rate._sat_pos), tuple(rate._sat_neg),
            rate.yaw_state, tuple(mr.state.R.ravel()))


def _offboard(s: SimulatedPX4) -> None:
    for _ in range(300):
        s.offboard_body_rate((0.0, 0.0, 0.0), 0.0)
        s.step_many(4)
    assert s.command(CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0)) == MavResult.ACCEPTED
    assert s.command(CMD_DO_SET_MODE, (1.0, 6.0, 0, 0, 0, 0, 0)) == MavResult.ACCEPTED and s.in_offboard


def _ops(seed: int, n: int) -> list:
    """Setpoints for n control periods: hover-ish, aggressive, saturating, non-finite, torque."""
    rng = random.Random(seed)
    nan, inf = math.nan, math.inf
    out = []
    mode = "hover"
    for j in range(n):
        if j % 250 == 0:
            mode = rng.choice(["hover", "hover", "wild", "drop", "torque"])
        r = rng.random()
        if mode == "drop":  # falls to the ground: touchdown, rest, lift-off again
            out.append(("rate", (0.0, 0.0, 0.0), 0.0 if j % 250 < 200 else 0.7))
        elif mode == "torque" and r < 0.5:
            tz = inf if r < 0.05 else rng.uniform(-1.5, 1.5)
            out.append(("act", (rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), tz, rng.uniform(0.3, 0.6))))
        elif mode == "wild" and r < 0.03:  # what the guards catch (PX4: NaN axis -> measured, output -> 0)
            out.append(("poke", rng.choice([(nan, 0.5, 0.0), (0.5, inf, -inf)]), rng.choice([nan, 0.5, inf])))
        elif mode == "wild" and r < 0.6:
            rates = (rng.uniform(-40.0, 40.0), nan if r < 0.05 else rng.uniform(-40.0, 40.0),
                     rng.choice([rng.uniform(-8.0, 8.0), 1e300]))
            out.append(("rate", rates, rng.choice([0.0, 1.0, 1e300, inf, nan, rng.random()])))
        elif r < 0.5:
            out.append(("rate", (rng.gauss(0.0, 0.5), rng.gauss(0.0, 0.5), rng.gauss(0.0, 0.3)),
                        0.46 + rng.gauss(0.0, 0.05)))
        else:
            out.append(None)
    return out


def _fly_both(a: SimulatedPX4, b: SimulatedPX4, ops: list) -> dict:
    """Fly both the same way (step and step_many mixed) and compare the state after every call."""
    seen = {"landed": 0, "guards": 0, "reprojected": 0, "airborne": 0}
    nrot_prev = a.mr._nrot
    i = 0
    for op in ops:
        for s in (a, b):
            if op is not None:
                if op[0] == "rate":
                    s.offboard_body_rate(op[1], op[2])
                elif op[0] == "poke":  # straight into the held setpoint, past offboard_body_rate's checks
                    s._rate_sp, s._thrust_sp = op[1], op[2]
                else:
                    s.offboard_actuator(op[1])
        n = 4
        while n > 0:
            # step_many over whole periods and single steps, alternating
            k = 1 if (i + n) % 3 else n
            ra, rb = a.step_many(k) if k > 1 else (a.step(), 1)[1], b.step_many(k) if k > 1 else (b.step(), 1)[1]
            assert ra == rb
            n -= ra
            sa, sb = _state(a), _state(b)
            assert sa == sb, next((j, x, y) for j, (x, y) in enumerate(zip(sa, sb)) if x != y)
        i += 1
        seen["landed"] += a.mr.landed
        seen["airborne"] += not a.mr.landed
        if a.mr._nrot < nrot_prev:
            seen["reprojected"] += 1
        nrot_prev = a.mr._nrot
    seen["guards"] = a.nonfinite_guards
    return seen


@pytest.mark.parametrize("seed,case", [(1, "plain"), (2, "sat07_px4"), (3, "dryden_delay_markov"), (4, "antx_clamp")])
def test_px4_steps_equal_python_reference(antx, seed, case):
    """5000 control periods (20 s of flight at 1 kHz) each: the compiled steps == the Python."""
    af, params, gusts = antx, {}, None
    if case == "sat07_px4":
        params = {"SIM_SAT": 0.7, "MC_YAW_TQ_CUTOFF": 5.0}
    elif case == "dryden_delay_markov":
        af = dataclasses.replace(antx, wind=WindSpec(mean=(2.0, 1.0, 0.0), dryden_sigma=(1.0, 1.0, 0.5)),
                                 delay=0.004)
        gusts = ((0.5, -0.3, 0.0), (0.4, 0.4, 0.1), 0.7)
    elif case == "antx_clamp":
        params = {"SIM_RATE_INT": 1, "MC_YAW_TQ_CUTOFF": 0.0}
    a, b = _sim(af, True, params, gusts=gusts), _sim(af, False, params, gusts=gusts)
    assert a._kern is KERNEL and b._kern is None and b.mr._native is None
    for s in (a, b):
        _offboard(s)
    assert _state(a) == _state(b)
    seen = _fly_both(a, b, _ops(seed, 5000))
    # the run covered what it claims to
    assert seen["airborne"] > 1000 and seen["landed"] > 10, seen
    assert seen["reprojected"] >= 1, seen
    assert seen["guards"] > 0, seen
    if case == "sat07_px4":
        assert any(a.rate._sat_pos) or any(a.rate._sat_neg) or seen["guards"] > 0


def test_multirotor_steps_equal_python_reference(antx):
    """Multirotor alone (step with dt, step_rotors, clipping of out-of-range commands), == per call."""
    af = dataclasses.replace(antx, wind=WindSpec(mean=(1.0, 0.0, 0.0), dryden_sigma=(0.8, 0.8, 0.3)), delay=0.003)
    a, b = Multirotor(af, seed=4), Multirotor(af, seed=4)
    b._native = None
    assert a._native is KERNEL
    for m in (a, b):
        m.reset(p=(0.0, 0.0, -2.0))
        m.set_wind((0.3, 0.2, 0.0), 0.5, 0.5)
    rng = random.Random(11)
    hi = a._T_hi
    for i in range(6000):
        u = [rng.uniform(-0.2 * hi, 1.2 * hi) for _ in range(4)] if i % 7 == 0 else \
            [af.hover_thrust * (1.0 + rng.gauss(0.0, 0.05)) for _ in range(4)]
        if i % 3:
            a.step_rotors(*u)
            b.step_rotors(*u)
        else:
            a.step(u, dt=0.003)
            b.step(u, dt=0.003)
        assert (a._p, a._v, a._Rl, a._w, a._T, a._xs, a._wind, a._landed, a._t, a._k) == \
            (b._p, b._v, b._Rl, b._w, b._T, b._xs, b._wind, b._landed, b._t, b._k)
    assert a.measurement_floats() == b.measurement_floats()
    # a non-finite command: the same error, nothing moved
    before = (list(a._p), a._k)
    with pytest.raises(ValueError, match="not finite"):
        a.step_rotors(math.nan, 0.0, 0.0, 0.0)
    assert (a._p, a._k) == tuple(before)


def test_px4_steps_declines_what_is_not_compiled(antx):
    """PX4's desaturation (MC_AIRMODE) and higher-order plants run the Python reference."""
    sim = _sim(antx, True)
    sim.mr.allocation.desaturation = 1  # (as Multirotor(desaturation=1) builds it)
    sim._alloc = sim.mr.allocation
    k = sim._k
    assert KERNEL.px4_steps(sim, 3) == -1 and sim._k == k  # nothing done
    sim.step()  # falls back to the reference
    assert sim._k == k + 1
    import control

    second = dataclasses.replace(antx, plants={**antx.plants,
                                               "roll": control.ss(control.tf([900.0], [1.0, 40.0, 300.0]))})
    mr = Multirotor(second)
    assert not mr._scalar and mr._native is None
    mr.step_rotors(0.1, 0.1, 0.1, 0.1)  # the numpy path


def test_inproc_flight_identical_with_and_without_kernel(monkeypatch):
    """A whole inproc flight (yaw30, take-off, settle, experiment): the same log row by row."""
    from offboard.campaign.inproc import fly_inproc
    from offboard.flight.config import load_flight

    cfg = load_flight(multirotor.__file__.rsplit("/offboard/", 1)[0] + "/flights/yaw30.toml")
    r1 = fly_inproc(cfg, timeseries=True, max_time=6.0)
    monkeypatch.setattr(px4_autopilot, "_PHYSICS", None)
    monkeypatch.setattr(multirotor, "_PHYSICS", None)
    r0 = fly_inproc(cfg, timeseries=True, max_time=6.0)
    assert r1["rows"] == r0["rows"] > 1000
    for k, v in r1["timeseries"].items():
        assert (v == r0["timeseries"][k]).all() or (k != "phase" and
                                                    ((v == r0["timeseries"][k]) | (v != v)).all()), k


@pytest.mark.parametrize("native_on", [True, False])
def test_gusts_run_from_the_lift_off_whatever_the_preflight(antx, native_on):
    """The mock's turbulence is held at its stationary initial draw while the vehicle rests
    before its first lift-off, and runs from there: two pre-flights of different lengths meet
    the same gusts from the lift-off on (the campaign engines' pre-flights differ)."""
    af = dataclasses.replace(antx, wind=WindSpec(mean=(2.0, 0.0, 0.0), dryden_sigma=(1.0, 1.0, 0.5)))

    def fly(pre_periods: int):
        s = _sim(af, native_on, seed=7)
        s.mr.set_wind((0.0, 0.5, 0.0), 0.3, 0.5)  # Gauss-Markov gusts on top (SIM_WIND_*-like)
        held = s.mr.wind_floats
        for _ in range(pre_periods):
            s.offboard_body_rate((0.0, 0.0, 0.0), 0.0)
            s.step_many(4)
            assert s.mr.wind_floats == held
        assert s.command(CMD_COMPONENT_ARM_DISARM, (1.0, 0, 0, 0, 0, 0, 0)) == MavResult.ACCEPTED
        assert s.command(CMD_DO_SET_MODE, (1.0, 6.0, 0, 0, 0, 0, 0)) == MavResult.ACCEPTED
        s.offboard_body_rate((0.0, 0.0, 0.0), 0.7)
        n = 0
        while s.mr.landed:
            s.step()
            n += 1
            assert s.mr.wind_floats == held and n < 2000
        winds = []
        for _ in range(3000):
            s.step()
            winds.append(s.mr.wind_floats)
        return held, n, winds

    h1, n1, w1 = fly(260)
    h2, n2, w2 = fly(900)
    assert h1 == h2 and n1 == n2 and w1 == w2
    assert len(set(w1)) > 1000  # they do run (Gauss-Markov every step, Dryden every 10 ms)
