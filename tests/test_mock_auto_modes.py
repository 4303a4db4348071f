"""Issue 14: the mock's automatic modes (Takeoff, Hold, DO_REPOSITION, Return, Land) fly PX4's
jerk-limited trajectory (FlightTaskAuto + PositionSmoothing, mock_fcu.trajectory_smoothing).

In-process, lockstep (no sockets, no wall clock): the reference the position controller
follows (the mock's POSITION_TARGET_LOCAL_NED) keeps PX4's limits on every control cycle, and
the vehicle's timing and peaks are those PX4 SITL flew with the same commands (the same
flight over MAVLink against both: test_third_party.py ``script_return`` /
``check_auto_trajectory``, PX4 side in test_px4_third_party.py). Before the port the mock had
no jerk limit (the reference's jerk was unbounded: acceleration steps of MPC_ACC_HOR) and
Return took 20.2 s here (PX4 SITL 25.0-30.3 s).
"""

from __future__ import annotations

import math

import pytest

from mock_fcu.params import ParamStore, default_param_defs
from mock_fcu.px4_autopilot import SimulatedPX4
from mock_fcu.vehicle_fsm import NavState
from offboard.vehicles.airframe import load_airframe

ARM, TAKEOFF, LAND, RTL, REPOSITION = 400, 22, 21, 20, 192
NAN7 = (math.nan,) * 7


@pytest.fixture(scope="module")
def flight():
    """Arm, take off (MIS_TAKEOFF_ALT), go 10 m N 5 m E at 6 m, Return (RTL_RETURN_ALT 10):
    per control cycle (t, nav, p, v, reference p, v, a, landed state)."""
    af = load_airframe(None)
    P = ParamStore(default_param_defs(af), {"RTL_RETURN_ALT": 10.0})
    sim = SimulatedPX4(af, P, seed=1)
    sim.run(0.2)
    rec: list = []
    marks = {}

    def fly(seconds, until=None):
        for _ in range(int(round(seconds / sim.dt_control))):
            sim.run(sim.t + sim.dt_control)
            st = sim.mr.state
            ref = sim._ref
            rec.append((sim.t, sim.nav_state, tuple(float(x) for x in st.p), tuple(float(x) for x in st.v),
                        tuple(ref.p), tuple(ref.v), tuple(ref.acc), sim.landed_state(), sim.armed))
            if until is not None and until():
                return

    assert sim.command(ARM, (1,) + (0,) * 6) == 0
    marks["takeoff"] = sim.t
    assert sim.command(TAKEOFF, NAN7) == 0
    fly(12.0)
    lat, lon, alt = sim.geo.to_global(10.0, 5.0, -6.0)
    marks["goto"] = sim.t
    assert sim.command(REPOSITION, (-1.0, 1, 0, math.nan, lat, lon, alt)) == 0
    fly(15.0)
    marks["rtl"] = sim.t
    assert sim.command(RTL, NAN7) == 0
    fly(60.0, until=lambda: not sim.armed)
    return rec, marks, P


def _between(rec, t0, t1=math.inf):
    return [r for r in rec if t0 < r[0] <= t1]


def test_reference_keeps_px4s_jerk_acceleration_and_speed_limits(flight):
    """Finite differences of the reference's acceleration: jerk <= MPC_JERK_AUTO per axis
    (PositionSmoothing limits each axis; the emergency brake never fires here),
    horizontal acceleration <= MPC_ACC_HOR per axis, speed <= MPC_XY_CRUISE (norm within
    0.5 %: the axes are smoothed separately), climb <= MPC_Z_V_AUTO_UP."""
    rec, marks, P = flight
    air = [r for r in _between(rec, marks["takeoff"]) if r[1] != NavState.AUTO_LAND and r[8]]
    dt = air[1][0] - air[0][0]
    jerk = max(abs(b[6][i] - a[6][i]) / dt for a, b in zip(air, air[1:]) for i in range(3)
               if a[1] == b[1] == NavState.AUTO_LOITER or a[1] == b[1] == NavState.AUTO_RTL)
    assert jerk <= P["MPC_JERK_AUTO"] * 1.001
    assert max(abs(r[6][i]) for r in air for i in (0, 1)) <= P["MPC_ACC_HOR"] + 1e-6
    assert max(math.hypot(r[5][0], r[5][1]) for r in air) <= P["MPC_XY_CRUISE"] * 1.005
    assert -min(r[5][2] for r in air) <= P["MPC_Z_V_AUTO_UP"] + 1e-6


def test_takeoff_as_px4(flight):
    """MIS_TAKEOFF_ALT 2.5 m: PX4 SITL climbed at 0.93-1.00 m/s, Hold at 1.73-2.03 m
    (MissionBlock: above the target less NAV_MC_ALT_RAD)."""
    rec, marks, P = flight
    tko = _between(rec, marks["takeoff"], marks["goto"])
    climb = -min(r[3][2] for r in tko)
    assert 0.9 <= climb <= 1.15  # was 1.5 (MPC_TKO_SPEED reached: no acceleration ramp)
    hold = next(r for r in tko if r[1] == NavState.AUTO_LOITER)
    assert -hold[2][2] == pytest.approx(P["MIS_TAKEOFF_ALT"] - P["NAV_MC_ALT_RAD"], abs=0.05)
    assert 4.5 <= hold[0] - marks["takeoff"] <= 6.5  # spool-up 1 s, then the 0.5 m/s^2 climb
    assert tko[-1][2][2] == pytest.approx(-P["MIS_TAKEOFF_ALT"], abs=0.05)


def test_goto_as_px4(flight):
    """DO_REPOSITION 11.2 m (and 3.5 m up): PX4 SITL peaked at 4.20-4.26 m/s (MPC_XY_CRUISE 5 is
    not reached: the speed is capped so it can stop at MPC_JERK_AUTO / MPC_ACC_HOR), no overshoot."""
    rec, marks, P = flight
    rep = _between(rec, marks["goto"], marks["rtl"])
    peak = max(math.hypot(r[3][0], r[3][1]) for r in rep)
    assert 3.8 <= peak <= 4.5  # was 4.97 (acceleration-limited only)
    t1m = next(r[0] for r in rep if math.hypot(r[2][0] - 10.0, r[2][1] - 5.0) < 1.0) - marks["goto"]
    assert 4.5 <= t1m <= 7.0
    along = max((r[2][0] * 10.0 + r[2][1] * 5.0) / math.hypot(10.0, 5.0) for r in rep)
    assert along <= math.hypot(10.0, 5.0) + 0.1  # no overshoot past the target
    assert math.hypot(rep[-1][2][0] - 10.0, rep[-1][2][1] - 5.0) < 0.05
    assert rep[-1][2][2] == pytest.approx(-6.0, abs=0.05)


def test_return_as_px4(flight):
    """From 11.2 m out at 6 m, RTL_RETURN_ALT 10: PX4 SITL LANDING 7.9-9.4 s, on the ground
    23.1-26.2 s, disarmed 25.0-30.3 s after the command; peaks climb 1.84-2.0, horizontal
    4.19-4.3, sink 1.2-1.7 m/s. The mock before: 4.6-5.6, 18.2-19.2, 21.0-21.6 s; 3.0 / 4.97 / 1.51."""
    rec, marks, P = flight
    rtl = _between(rec, marks["rtl"])
    t = marks["rtl"]
    landing = next(r[0] for r in rtl if r[7] == 4) - t
    ground = next(r[0] for r in rtl if r[7] == 1) - t
    off = next(r[0] for r in rtl if not r[8]) - t
    assert 7.0 <= landing <= 10.0
    assert 22.0 <= ground <= 28.0
    assert 24.0 <= off <= 30.0
    assert 1.5 <= -min(r[3][2] for r in rtl) <= 2.2
    assert 3.8 <= max(math.hypot(r[3][0], r[3][1]) for r in rtl) <= 4.5
    assert max(r[3][2] for r in rtl) <= 1.6
    # below MPC_LAND_ALT3 (1 m, SIH's range finder) the descent crawls at MPC_LAND_CRWL
    low = [r[3][2] for r in rtl if -0.4 < r[2][2] < -0.05 and r[7] == 4]
    assert low and max(low) == pytest.approx(P["MPC_LAND_CRWL"], abs=0.05)


@pytest.mark.parametrize("name,value", [("MPC_ACC_HOR", 3e38), ("MPC_JERK_AUTO", 3e38), ("MPC_JERK_AUTO", -1.0),
                                        ("MPC_XY_CRUISE", 3e38), ("MPC_XY_ERR_MAX", -5.0)])
def test_extreme_trajectory_parameters_neither_crash_nor_throw_the_vehicle(name, value):
    """Bad input: PX4's parameter minima/maxima are not enforced over MAVLink; a hostile value
    of a trajectory parameter mid-flight must leave the mock's setpoints finite and the vehicle
    near its goto path (the reference holds where the vehicle is if the polynomial overflows)."""
    af = load_airframe(None)
    P = ParamStore(default_param_defs(af), {"MIS_TAKEOFF_ALT": 3.0})
    sim = SimulatedPX4(af, P, seed=1)
    sim.run(0.2)
    sim.command(ARM, (1,) + (0,) * 6)
    sim.command(TAKEOFF, NAN7)
    sim.run(sim.t + 10.0)
    P.set(name, value)
    lat, lon, alt = sim.geo.to_global(6.0, 0.0, -3.0)
    assert sim.command(REPOSITION, (-1.0, 1, 0, math.nan, lat, lon, alt)) == 0
    for _ in range(2000):  # 8 s
        sim.run(sim.t + sim.dt_control)
        st = sim.mr.state
        assert all(math.isfinite(float(x)) for x in (*st.p, *st.v, *sim._ref.p, *sim._ref.v, *sim._ref.acc))
        assert -1.0 <= float(st.p[0]) <= 7.0 and abs(float(st.p[1])) < 1.0 and -4.5 < float(st.p[2]) < -1.5
    assert sim.nonfinite_guards == 0 and sim.armed
