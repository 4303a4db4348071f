"""Quad-X allocation: inverse, clipping, rotor signs, normalized units, PX4 desaturation."""

import math
import time

import numpy as np
import pytest

from offboard.control.allocation import XAllocation, saturation_flags

ANTX = dict(arm=0.07, k_yaw=0.02, T_max=1.7, mass=0.31)


@pytest.fixture
def alloc():
    return XAllocation(**ANTX)


def test_inverse_reproduces_thrust_and_torque_when_nothing_saturates(alloc):
    rng = np.random.default_rng(1)
    n_checked = 0
    for _ in range(2000):
        T_c = rng.uniform(1.0, 5.0)
        tau = rng.uniform(-1, 1, 3) * alloc.torque_unit * 0.3
        raw = alloc.unclipped(T_c, tau)
        if raw.min() <= 0.0 or raw.max() >= alloc.T_upper:
            continue
        T, Tc_real, tau_real = alloc.allocate(T_c, tau)
        assert np.allclose(T, raw, atol=0, rtol=0)
        assert Tc_real == pytest.approx(T_c, abs=1e-12)
        assert np.allclose(tau_real, tau, atol=1e-14)
        # mix() is the forward map of the same geometry
        Tc2, tau2 = alloc.mix(T)
        assert Tc2 == pytest.approx(T_c, abs=1e-12) and np.allclose(tau2, tau, atol=1e-14)
        n_checked += 1
    assert n_checked > 1500


def test_mixing_matrix_is_the_geometry(alloc):
    # Torque of rotor i: r_i x (-T_i e3) with r_i = d (x_i, y_i, 0), plus the drag torque.
    d = 0.07 / math.sqrt(2.0)
    pos = [(d, d), (-d, -d), (d, -d), (-d, d)]
    spin = [1, 1, -1, -1]
    for i in range(4):
        T = np.zeros(4)
        T[i] = 1.0
        Tc, tau = alloc.mix(T)
        r = np.array((*pos[i], 0.0))
        expected = np.cross(r, (0.0, 0.0, -1.0)) + np.array((0.0, 0.0, spin[i] * 0.02))
        assert Tc == 1.0
        assert np.allclose(tau, expected, atol=1e-15)


def test_saturated_allocation_stays_in_limits():
    rng = np.random.default_rng(2)
    for sat in (1.0, 0.7):
        for desat in (None, 0, 1, 2):
            a = XAllocation(**ANTX, saturation=sat, desaturation=desat)
            for _ in range(500):
                T_c = rng.uniform(-2.0, 10.0)
                tau = rng.uniform(-3, 3, 3) * a.torque_unit
                T, Tc_real, tau_real = a.allocate(T_c, tau)
                assert T.min() >= 0.0
                assert T.max() <= sat * 1.7
                # what is reported is what the clipped rotors give
                Tc2, tau2 = a.mix(T)
                assert Tc_real == pytest.approx(Tc2, abs=1e-12)
                assert np.allclose(tau_real, tau2, atol=1e-15)


def test_known_rotor_signs(alloc):
    T_h = 0.31 * 9.80665 / 4
    hover = alloc.unclipped(4 * T_h, np.zeros(3))
    assert np.allclose(hover, T_h)
    small = 0.1
    d_roll = alloc.unclipped(4 * T_h, (small * alloc.torque_unit[0], 0, 0)) - hover
    d_pitch = alloc.unclipped(4 * T_h, (0, small * alloc.torque_unit[1], 0)) - hover
    d_yaw = alloc.unclipped(4 * T_h, (0, 0, small * alloc.torque_unit[2])) - hover
    # +roll raises the left rotors 2, 3 (indices 1, 2); +pitch the front ones 1, 3 (0, 2);
    # +yaw the CCW ones 1, 2 (0, 1); the others go down by the same amount.
    assert np.all(np.sign(d_roll) == (-1, 1, 1, -1))
    assert np.all(np.sign(d_pitch) == (1, -1, 1, -1))
    assert np.all(np.sign(d_yaw) == (1, 1, -1, -1))
    # one tenth of the unit moves each rotor by a tenth of T_h (unit = 4 d T_h: the full
    # unit takes two rotors to 0 and two to 2 T_h)
    for dv in (d_roll, d_pitch, d_yaw):
        assert np.allclose(np.abs(dv), small * T_h, rtol=1e-12)


def test_torque_unit_numbers_for_antx(alloc):
    T_h = 0.31 * 9.80665 / 4  # 0.760015 N
    d = 0.07 / math.sqrt(2)  # 0.0494975 m
    assert T_h == pytest.approx(0.7600154, rel=1e-6)
    assert alloc.torque_unit[0] == pytest.approx(0.150476, rel=1e-5)  # 4 d T_h
    assert alloc.torque_unit[1] == pytest.approx(4 * d * T_h, rel=1e-14)
    assert alloc.torque_unit[2] == pytest.approx(0.0608012, rel=1e-5)  # 4 k_yaw T_h
    # DESIGN.md: with p/delta = 450.71/(s+2.648) this unit is J_x = 3.34e-4 kg m^2,
    # and yaw 130/(s+2.648) gives J_z = 4.7e-4 kg m^2
    assert alloc.torque_unit[0] / 450.71 == pytest.approx(3.34e-4, rel=2e-3)
    assert alloc.torque_unit[2] / 130.0 == pytest.approx(4.68e-4, rel=2e-3)
    # the full unit at hover takes two rotors exactly to 0 and two to 2 T_h (< T_max)
    T, Tc, tau = alloc.allocate(4 * T_h, (alloc.torque_unit[0], 0, 0))
    assert np.allclose(sorted(T), (0, 0, 2 * T_h, 2 * T_h), atol=1e-14)
    assert np.allclose(tau, (alloc.torque_unit[0], 0, 0), atol=1e-15)


def test_normalized_interface(alloc):
    rng = np.random.default_rng(3)
    for _ in range(200):
        thr = rng.uniform(0.2, 0.7)
        tq = rng.uniform(-0.3, 0.3, 3)
        T, thr_real, tq_real = alloc.allocate_normalized(thr, tq)
        T2, Tc2, tau2 = alloc.allocate(thr * 4 * 1.7, tq * alloc.torque_unit)
        assert np.array_equal(T, T2)
        assert thr_real == pytest.approx(Tc2 / (4 * 1.7), rel=1e-14)
        assert np.allclose(tq_real, tau2 / alloc.torque_unit, atol=1e-14)
    # thrust 1.0 is 4 T_max whatever the saturation (ARCHITECTURE.md)
    a = XAllocation(**ANTX, saturation=0.5)
    T, thr_real, _ = a.allocate_normalized(1.0, np.zeros(3))
    assert np.allclose(T, 0.85) and thr_real == pytest.approx(0.5)


def test_clipping_without_desaturation_loses_torque_and_reports_it(alloc):
    # low collective, large roll: rotors 1 and 4 would go negative
    T_c, tau = 0.2, np.array((0.05, 0.0, 0.0))
    raw = alloc.unclipped(T_c, tau)
    d = 0.07 / math.sqrt(2)
    assert raw[0] == pytest.approx(0.05 - 0.05 / (4 * d))
    rep = alloc.allocate_report(T_c, tau)
    assert np.allclose(rep.T_rotors, (0, raw[1], raw[2], 0))
    assert rep.tau[0] == pytest.approx(2 * d * raw[1])  # 0.0300 < 0.05
    assert rep.T_c == pytest.approx(2 * raw[1])
    assert list(rep.rotor_lower) == [True, False, False, True]
    assert not rep.rotor_upper.any()
    assert list(rep.saturation_pos) == [True, False, False]
    assert not rep.saturation_neg.any()


def test_px4_desaturation_modes():
    d = 0.07 / math.sqrt(2)
    T_c, tau = 0.2, np.array((0.05, 0.0, 0.0))
    # MC_AIRMODE 1: thrust raised until the lowest rotors sit at 0 -> full roll delivered
    a1 = XAllocation(**ANTX, desaturation=1)
    T, Tc, tr = a1.allocate(T_c, tau)
    assert np.allclose(tr, tau, atol=1e-12)
    assert np.allclose(T, (0, 0.05 / (2 * d), 0.05 / (2 * d), 0), atol=1e-12)
    assert Tc == pytest.approx(0.05 / d) and Tc > T_c
    # MC_AIRMODE 0: thrust may not rise; roll is cut until the rotors fit, collective kept
    a0 = XAllocation(**ANTX, desaturation=0)
    T, Tc, tr = a0.allocate(T_c, tau)
    assert Tc == pytest.approx(T_c, abs=1e-12)
    assert np.allclose(T, (0, 0.1, 0.1, 0), atol=1e-12)
    assert tr[0] == pytest.approx(0.2 * d) and abs(tr[1]) < 1e-15 and abs(tr[2]) < 1e-15
    # at the top: large collective plus roll -> airmode lowers the thrust to keep the roll
    T_c, tau = 6.5, np.array((0.08, 0.0, 0.0))
    T, Tc, tr = a1.allocate(T_c, tau)
    assert T.max() == pytest.approx(1.7) and np.allclose(tr, tau, atol=1e-12)
    assert Tc < T_c
    # no desaturation needed -> identical to plain inversion in every mode
    for mode in (0, 1, 2):
        a = XAllocation(**ANTX, desaturation=mode)
        T, Tc, tr = a.allocate(3.0, (0.01, -0.01, 0.005))
        assert Tc == pytest.approx(3.0) and np.allclose(tr, (0.01, -0.01, 0.005), atol=1e-14)


def test_saturation_flags_follow_px4_sign_and_tolerance():
    assert saturation_flags((0.5, 0, 0), (0.5, 0, 0)) == ((False,) * 3, (False,) * 3)
    # below the "achieved" tolerance |u|^2 < 1e-6: nothing flagged even if nonzero
    assert saturation_flags((0.0005, 0, 0), (0, 0, 0)) == ((False,) * 3, (False,) * 3)
    pos, neg = saturation_flags((0.5, -0.4, 0.1), (0.3, -0.2, 0.1))
    assert pos == (True, False, False) and neg == (False, True, False)


def test_allocate_is_fast(alloc):
    tau = np.array((0.01, -0.02, 0.003))
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        alloc.allocate(2.9, tau)
    per_call = (time.perf_counter() - t0) / n
    assert per_call < 20e-6  # well under the 1 kHz budget (measured about 3 us)
