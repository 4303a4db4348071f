"""The mock's OFFBOARD position controller is PX4's ``PositionControl`` (issue 14, point 6).

PX4's own unit tests (``src/modules/mc_pos_control/PositionControl/PositionControlTest.cpp``,
main 02e73e3b: gains P 1, velocity P/I/D 20, velocity limits 1 m/s, thrust 0.1-0.9, horizontal
margin 0.3, tilt 1 rad, hover 0.5, one update of 0.1 s, state at rest at the origin) run on
:class:`mock_fcu.px4_autopilot.PX4PositionControl` with the numbers PX4 expects. The flown
behaviour (the 5 m step, the descent) against PX4 SITL is in test_third_party.py.
"""

from __future__ import annotations

import math

import pytest

from mock_fcu.px4_autopilot import PX4PositionControl
from offboard.control.position import desired_attitude_px4

NAN3 = (math.nan, math.nan, math.nan)
MAX_THRUST, MARGIN = 0.9, 0.3


def _basic() -> PX4PositionControl:
    """PositionControlBasicTest's set-up."""
    pc = PX4PositionControl()
    pc.kp = (1.0, 1.0, 1.0)
    pc.vp = pc.vi = pc.vd = (20.0, 20.0, 20.0)
    pc.lim_xy = pc.lim_up = pc.lim_dn = 1.0
    pc.thr_min, pc.thr_max, pc.margin = 0.1, MAX_THRUST, MARGIN
    pc.tilt, pc.hover = 1.0, 0.5
    pc.reset()
    return pc


def _run(pc, p=NAN3, v=NAN3, a=NAN3):
    thr = pc.update((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), p, v, a, 0.1)
    R, T = desired_attitude_px4(thr, 0.0)
    return thr, R, T


def test_max_thrust_limit_keeps_the_horizontal_margin():
    """PositionControlMaxThrustLimit: thrust (0.3/sqrt2, 0.3/sqrt2, -sqrt(0.81 - 0.09)),
    collective 0.9, roll asin(0.3/sqrt2 / 0.9)."""
    thr, R, T = _run(_basic(), p=(10.0, 10.0, -10.0))
    assert math.sqrt(sum(x * x for x in thr)) == pytest.approx(MAX_THRUST, rel=1e-6)
    assert thr[0] == pytest.approx(MARGIN / math.sqrt(2.0), rel=1e-6)
    assert thr[1] == pytest.approx(MARGIN / math.sqrt(2.0), rel=1e-6)
    assert thr[2] == pytest.approx(-math.sqrt(MAX_THRUST ** 2 - MARGIN ** 2), rel=1e-6)
    assert T == pytest.approx(MAX_THRUST, rel=1e-6)
    roll = math.atan2(R[2][1], R[2][2])
    assert roll == pytest.approx(math.asin(MARGIN / math.sqrt(2.0) / MAX_THRUST), rel=1e-5)


def test_min_thrust_limit_and_the_tilt_limit():
    """PositionControlMinThrustLimit: a setpoint 10 m ahead and 10 m down gives the minimum
    collective 0.1 at the tilt limit (pitch -1 rad); TiltLimit: the tilt stays within it."""
    thr, R, T = _run(_basic(), p=(10.0, 0.0, 10.0))
    assert T == pytest.approx(0.1, rel=1e-6)
    pitch = math.asin(-R[2][0])
    assert pitch == pytest.approx(-1.0, rel=1e-5)
    assert math.atan2(R[2][1], R[2][2]) == pytest.approx(0.0, abs=1e-9)
    for lim in (1.0, 0.5):
        pc = _basic()
        pc.tilt = lim
        _, R, _ = _run(pc, p=(10.0, 10.0, 0.0))
        assert 0.0 < math.acos(R[2][2]) <= lim + 1e-5


def test_velocity_limit_and_idle_thrust():
    """VelocityLimit: |v_sp xy| <= 1, |v_sp z| <= 1; IdleThrustInput: an acceleration of
    100 m/s^2 down is the minimum thrust straight up (PX4's "not taken off" setpoint)."""
    pc = _basic()
    _run(pc, p=(10.0, 10.0, -10.0))
    assert math.hypot(pc.vel_sp[0], pc.vel_sp[1]) == pytest.approx(1.0, rel=1e-6)
    assert pc.vel_sp[2] == pytest.approx(-1.0)
    thr, _, _ = _run(_basic(), a=(0.0, 0.0, 100.0))
    assert thr == pytest.approx([0.0, 0.0, -0.1])


def test_input_combinations_position_and_velocity():
    """InputCombinationsPositionVelocity: velocity in xy, position in z: v_sp xy is the
    velocity given, z from the position loop; everything finite."""
    pc = _basic()
    thr, _, _ = _run(pc, p=(math.nan, math.nan, 0.3), v=(0.1, 0.2, math.nan))
    assert pc.vel_sp[:2] == pytest.approx([0.1, 0.2])
    assert pc.vel_sp[2] == pytest.approx(0.3)
    assert all(math.isfinite(x) for x in thr + pc.acc_sp)


def test_horizontal_feedforward_yields_to_the_position_term():
    """ControlMath::constrainXY: at the speed limit the position term keeps its direction and
    the feedforward fills what is left (v0 (0.6, 0), v1 (0, 1), limit 1 -> (0.6, 0.8))."""
    pc = _basic()
    pc.kp = (0.6, 0.6, 1.0)
    _run(pc, p=(1.0, 0.0, 0.0), v=(0.0, 1.0, 0.0))
    assert pc.vel_sp[:2] == pytest.approx([0.6, 0.8], rel=1e-6)
