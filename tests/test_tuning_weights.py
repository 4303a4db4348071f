"""makeweight (thesis section 3.2.1, Table 6.1): the three magnitude conditions and the shape."""

import math

import numpy as np
import pytest

from offboard.tuning.weights import flat_weight, makeweight

TABLE_6_1 = {"roll": (1e-4, 21.0, 1.0, 1.7), "pitch": (1e-4, 21.0, 1.0, 1.7), "yaw": (1e-4, 13.0, 1.0, 1.5)}


def mag(W, w):
    return float(np.abs(np.asarray(W(1j * w)).ravel()[0]))


@pytest.mark.parametrize("axis", sorted(TABLE_6_1))
def test_table_6_1_weights_meet_dc_freq_hf(axis):
    dc, freq, m, hf = TABLE_6_1[axis]
    W = makeweight(dc, freq, m, hf)
    assert abs(float(np.real(W(0j))) - dc) <= 1e-12 * dc + 1e-15
    assert mag(W, freq) == pytest.approx(m, rel=1e-12)
    assert mag(W, 1e12) == pytest.approx(hf, rel=1e-9)
    # first order, stable and minimum phase: W^-1 is a proper stable weight too
    assert len(W.poles()) == 1 and len(W.zeros()) == 1
    assert W.poles()[0].real < 0 and W.zeros()[0].real < 0


def test_roll_weight_corner_frequencies_closed_form():
    # |W(jw)|^2 = (hf^2 w^2 + w0^2 dc^2)/(w^2 + w0^2) = 1 at w = 21 -> w0 = 21 sqrt(hf^2-1) / sqrt(1-dc^2)
    W = makeweight(1e-4, 21.0, 1.0, 1.7)
    w0 = 21.0 * math.sqrt(1.7 ** 2 - 1.0) / math.sqrt(1.0 - 1e-8)
    assert -W.poles()[0].real == pytest.approx(w0, rel=1e-12)
    assert -W.zeros()[0].real == pytest.approx(w0 * 1e-4 / 1.7, rel=1e-12)


def test_weight_is_monotonic_between_dc_and_hf():
    W = makeweight(1e-4, 21.0, 1.0, 1.7)
    w = np.logspace(-6, 6, 400)
    m = np.abs(np.asarray(W(1j * w)).ravel())
    assert np.all(np.diff(m) > 0)
    assert m[0] == pytest.approx(1e-4, rel=1e-3) and m[-1] == pytest.approx(1.7, rel=1e-3)


def test_decreasing_weight():
    W = makeweight(2.0, 50.0, 0.5, 1e-3)
    assert mag(W, 0.0) == pytest.approx(2.0)
    assert mag(W, 50.0) == pytest.approx(0.5, rel=1e-12)
    assert mag(W, 1e12) == pytest.approx(1e-3, rel=1e-6)


@pytest.mark.parametrize("args", [(1e-4, 21.0, 2.0, 1.7), (1e-4, 21.0, 1e-5, 1.7), (0.0, 21.0, 1.0, 1.7),
                                  (1e-4, -1.0, 1.0, 1.7), (1e-4, 21.0, 1.0, float("inf")), (1.0, 1.0, 1.0, 1.0)])
def test_bad_makeweight_arguments(args):
    with pytest.raises(ValueError):
        makeweight(*args)


def test_flat_weight():
    W = flat_weight(0.06)
    assert mag(W, 0.0) == pytest.approx(0.06) and mag(W, 1e6) == pytest.approx(0.06)
    with pytest.raises(ValueError):
        flat_weight(0.0)
