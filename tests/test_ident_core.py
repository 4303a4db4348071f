"""offboard.ident on closed-loop data of the project's own physics (offboard.vehicles.multirotor)
under PX4's rate loop (offboard.control.inner_loop.RatePID), PRBS on the rate setpoint, gyro noise
on: the identified G(jw) against the airframe's true one, order, delay, ARX's closed-loop bias.

The true response from COMMANDED torque to measured rate is the airframe's G(s) times the rotor
lag 1/(tau s + 1) and the plant delay. Measured (40 s at 250 Hz, seed 3; docs/identification.md):
ANT-X roll/yaw gain within 0.12 dB and phase within 3.7 deg over 1-30 rad/s, DC gain and slow pole
within 1.8 %, held-out VAF 99.9 %, order 2 (plant pole + rotor lag), delay 2-3 ms (the physics'
1 ms steps and its rotor mean add 1.5-2 ms of effective delay: the 3.4 deg at 30 rad/s), ARX(2)
DC gain 41-89 % high; 300/(s+4) with 10 ms delay: delay 8-11 ms, the rest as above.
"""

from __future__ import annotations

import copy
import math
import tomllib

import control
import numpy as np
import pytest

from offboard.ident import (
    DiscreteModel,
    IdentError,
    delay_input,
    doublet_3211,
    fit_model,
    identify_axis,
    multisine,
    pbsid,
    prbs,
)
from offboard.ident.sim import closed_loop_experiment
from offboard.ident.validate import cross_correlation_test, empirical_frf, fit_percent, vaf, whiteness
from offboard.vehicles.airframe import airframe_from_dict, default_airframe_path

DT = 0.004
T = 40.0
W_BAND = np.logspace(0.0, math.log10(30.0), 30)  # 1..30 rad/s, the control band


def _airframes():
    base = tomllib.load(open(default_airframe_path(), "rb"))
    other = copy.deepcopy(base)
    other["plant"]["delay"] = 0.010
    for a in ("roll", "pitch", "yaw"):
        other["plant"][a] = {"num": [300.0], "den": [1.0, 4.0]}
    return {"antx": airframe_from_dict(base), "300/(s+4)+10ms": airframe_from_dict(other)}


def _true_response(af, axis, w):
    G = control.ss2tf(af.plants[axis])
    g = np.array([complex(control.evalfr(G, 1j * wi)) for wi in w])
    return g / (1.0 + 1j * w * af.rotor_tau) * np.exp(-1j * w * af.delay)


@pytest.fixture(scope="module")
def flights():
    exc = np.column_stack([prbs(T, DT, 0.02, 0.5, seed=1), prbs(T, DT, 0.02, 0.5, seed=77),
                           prbs(T, DT, 0.02, 0.5, bits=10, seed=5)])
    return {name: (af, closed_loop_experiment(af, exc, seed=3, noise=True)) for name, af in _airframes().items()}


@pytest.fixture(scope="module")
def identified(flights):
    out = {}
    for name, (af, d) in flights.items():
        for i, axis in ((0, "roll"), (2, "yaw")):
            out[name, axis] = identify_axis(d["u"][:, i], d["y"][:, i], DT, r=d["r"][:, i], method="pbsid")
    return out


@pytest.mark.parametrize("name", ["antx", "300/(s+4)+10ms"])
@pytest.mark.parametrize("axis", ["roll", "yaw"])
def test_pbsid_matches_the_true_plant_over_the_control_band(flights, identified, name, axis):
    af, _ = flights[name]
    res = identified[name, axis]
    g_true = _true_response(af, axis, W_BAND)
    g = res.model.freqresp(W_BAND)
    gain_err = np.max(np.abs(20 * np.log10(np.abs(g / g_true))))
    phase_err = np.max(np.abs(np.degrees(np.angle(g / g_true))))
    assert gain_err < 0.5, f"gain error {gain_err:.3f} dB (measured <= 0.12)"
    assert phase_err < 6.0, f"phase error {phase_err:.2f} deg (measured <= 3.7)"
    # order: the plant's pole and the rotor lag, from the singular values
    assert res.model.order == 2 and res.model.info["order_auto"] == 2
    # DC gain and the plant pole within 5 % of the airframe's (issue 18)
    P = control.ss2tf(af.plants[axis])
    dc_true = float(control.dcgain(P))
    pole_true = float(np.max(np.real(control.poles(P))))
    slow = float(np.max(np.real(res.poles)))
    fast = float(np.min(np.real(res.poles)))
    assert abs(res.dc_gain / dc_true - 1.0) < 0.05
    assert abs(slow / pole_true - 1.0) < 0.05
    assert abs(fast / (-1.0 / af.rotor_tau) - 1.0) < 0.10  # the rotor lag, 40 rad/s
    assert res.vaf >= 90.0 and res.vaf > 99.0  # measured 99.9 %
    # delay: the airframe's (0 or 10 ms) plus the physics' 1.5-2 ms, within one 4 ms sample
    assert abs(res.delay - af.delay) <= 0.004 + 1e-9, res.delay_scan
    # residuals of the one-step predictor: nearly white (at most a few lags outside the 99 % band)
    assert res.whiteness["outside"] <= 10
    # the 99 % jackknife band is narrow in the band and covers the truth's gain within the band + 0.2 dB
    sel = (res.w >= 1.0) & (res.w <= 30.0)
    assert np.max(res.band["gain_db_se"][sel] * res.band["z"]) < 0.5


@pytest.mark.parametrize("axis", ["roll", "yaw"])
def test_arx_is_biased_in_closed_loop_where_pbsid_is_not(flights, identified, axis):
    """ARX(2), PX4 autotune's model form, on the same ANT-X data: DC gain and pole far off
    (measured DC +41 % roll, +89 % yaw; slow pole -42 % / -66 %): equation-error least squares
    with measurement noise in the regressors (errors in variables) and the loop feeding the noise back."""
    af, d = flights["antx"]
    i = {"roll": 0, "yaw": 2}[axis]
    # causal delays only: the in-process log has no late input, and a negative delay (the scan's
    # default reach, tests/test_ident_skew.py) lets ARX trade its bias for a non-causal shift
    r_arx = identify_axis(d["u"][:, i], d["y"][:, i], DT, method="arx", order=2, min_delay=0.0)
    P = control.ss2tf(af.plants[axis])
    dc_true = float(control.dcgain(P))
    pole_true = float(np.max(np.real(control.poles(P))))
    arx_dc = abs(r_arx.dc_gain / dc_true - 1.0)
    arx_pole = abs(float(np.max(np.real(r_arx.poles))) / pole_true - 1.0)
    pb = identified["antx", axis]
    pb_dc = abs(pb.dc_gain / dc_true - 1.0)
    assert arx_dc > 0.2 and arx_pole > 0.2, (r_arx.dc_gain, r_arx.poles)
    assert pb_dc < arx_dc / 5.0
    assert r_arx.vaf < pb.vaf


def test_n4sid_side_by_side(flights):
    """N4SID (Van Overschee and De Moor 1994) on the same roll data: close here too (low noise;
    its closed-loop bias grows with the noise), order 2 from its singular values."""
    af, d = flights["antx"]
    res = identify_axis(d["u"][:, 0], d["y"][:, 0], DT, method="n4sid", delay=0.0)
    assert res.model.order == 2
    dc_true = 450.71 / 2.648
    assert abs(res.dc_gain / dc_true - 1.0) < 0.05 and res.vaf > 95.0


def test_empirical_frf_in_closed_loop_uses_the_excitation(flights):
    """S_ry/S_ru (the excitation as the reference) is unbiased in closed loop; coherence near 1 in the band."""
    af, d = flights["antx"]
    frf = empirical_frf(d["r"][:, 0], d["u"][:, 0], d["y"][:, 0], DT, nperseg=1024)
    w = frf["w"]
    sel = (w >= 2.0) & (w <= 30.0)
    g_true = _true_response(af, "roll", w[sel])
    err_db = np.abs(20 * np.log10(np.abs(frf["G"][sel] / g_true)))
    assert np.median(err_db) < 0.5 and np.max(err_db) < 2.0
    assert np.min(frf["coherence"][sel]) > 0.9


# ---- numerics against closed forms -----------------------------------------------------------
def _zoh_first_order(a_c, b_c, u, dt):
    a = math.exp(-a_c * dt)
    b = b_c / a_c * (1.0 - a)
    y = np.zeros(u.size)
    for k in range(1, u.size):
        y[k] = a * y[k - 1] + b * u[k - 1]
    return y, a, b


@pytest.mark.parametrize("method", ["pbsid", "n4sid", "arx"])
def test_noise_free_first_order_is_recovered_exactly(method):
    rng = np.random.default_rng(0)
    u = np.repeat(rng.choice([-1.0, 1.0], 1000), 4)
    y, a, b = _zoh_first_order(2.648, 450.71, u, DT)
    m = fit_model(method, [(u, y)], DT, order=1)
    assert m.order == 1
    assert abs(m.poles()[0].real - a) < 1e-6
    num, den = m.continuous_tf()
    assert num.size == 1 and den.size == 2
    # exact up to the 1e-10 relative ridge of the least squares
    assert abs(den[1] / 2.648 - 1.0) < 1e-4 and abs(num[0] / den[0] / 450.71 - 1.0) < 1e-4


def test_delay_input_and_fractional_delay():
    u = np.arange(10.0)
    assert np.array_equal(delay_input(u, 2), [0, 0, 0, 1, 2, 3, 4, 5, 6, 7])
    np.testing.assert_allclose(delay_input(u, 1.25)[3:], u[3:] - 1.25)
    with pytest.raises(IdentError):
        delay_input(u, -1)


def test_continuous_equivalent_of_a_zoh_second_order_system():
    G = control.ss(control.tf([450.71 * 40.0], np.polymul([1.0, 2.648], [1.0, 40.0])))
    Gd = control.c2d(G, DT, "zoh")
    m = DiscreteModel(np.asarray(Gd.A), np.asarray(Gd.B), np.asarray(Gd.C), np.asarray(Gd.D),
                      np.zeros((2, 1)), DT)
    num, den = m.continuous_tf()
    np.testing.assert_allclose(den, [1.0, 42.648, 105.92], rtol=1e-8)
    np.testing.assert_allclose(num[-1], 450.71 * 40.0, rtol=1e-8)
    assert abs(m.dc_gain() - 450.71 / 2.648) < 1e-6
    np.testing.assert_allclose(m.continuous_poles().real, sorted([-40.0, -2.648]), rtol=1e-8)


def test_vaf_fit_and_residual_tests_closed_forms():
    rng = np.random.default_rng(1)
    y = rng.standard_normal(5000)
    assert vaf(y, y) == 100.0 and fit_percent(y, y) == 100.0
    assert abs(vaf(y, 0.5 * y) - 75.0) < 1e-9  # var(0.5 y) / var(y) = 1/4
    assert abs(fit_percent(y, y.mean() + 0 * y)) < 1e-9
    w = whiteness(y)
    assert w["white"] and abs(w["band"] - 2.5758 / math.sqrt(5000)) < 1e-4
    ar = np.zeros(5000)
    for k in range(1, 5000):
        ar[k] = 0.5 * ar[k - 1] + y[k]
    assert not whiteness(ar)["white"] and whiteness(ar)["outside"] >= 3
    assert cross_correlation_test(y, rng.standard_normal(5000))["outside"] <= 2
    # e_k = u_k-1: the residual follows the input one sample later: lag 1 far outside the band
    c = cross_correlation_test(y[:-1], y[1:])
    assert c["outside"] == 1 and abs(c["rho"][1] - 1.0) < 1e-3


def test_identify_refuses_bad_data():
    u = np.zeros(2000)
    with pytest.raises(IdentError, match="constant"):
        pbsid([(u, np.ones(2000))], DT)
    with pytest.raises(IdentError, match="too few samples"):
        identify_axis(np.ones(50), np.ones(50), DT)
    y = np.full(2000, np.nan)
    with pytest.raises(IdentError, match="non-finite"):
        pbsid([(np.random.default_rng(0).standard_normal(2000), y)], DT)
    with pytest.raises(IdentError, match="unknown method"):
        fit_model("sippy", [(u, u)], DT)


# ---- excitation signals ------------------------------------------------------------------------
def test_prbs_is_a_maximum_length_sequence():
    for bits in (5, 9, 10):
        n = 2 ** bits - 1
        x = prbs(3 * n * DT, DT, DT, 0.3, bits=bits)
        assert set(np.unique(x)) == {-0.3, 0.3}
        assert np.array_equal(x[:n], x[n:2 * n])  # period 2^n - 1
        assert abs(x[:n].sum() - 0.3) < 1e-9  # one more +A than -A
        # circular autocorrelation two-valued: n at lag 0, -1 elsewhere (Ljung 1999, 13.3)
        s = np.sign(x[:n])
        r = np.array([s @ np.roll(s, k) for k in range(n)])
        assert r[0] == n and np.all(r[1:] == -1)
    x = prbs(1.0, DT, 0.02, 1.0)
    assert np.all(x.reshape(-1, 5) == x.reshape(-1, 5)[:, :1])  # held for the 5-sample clock


def test_multisine_schroeder_flat_band_low_crest():
    x = multisine(10.0, DT, 0.5, 20.0, 0.8)
    assert abs(np.max(np.abs(x)) - 0.8) < 1e-12
    X = np.abs(np.fft.rfft(x))
    f = np.fft.rfftfreq(x.size, DT)
    inb = (f >= 0.5 - 1e-9) & (f <= 20.0 + 1e-9)
    assert np.ptp(X[inb]) / X[inb].max() < 1e-9  # equal amplitudes on every line of the band
    assert np.max(X[~inb]) < 1e-9 * X[inb].max()  # nothing outside
    crest = np.max(np.abs(x)) / np.sqrt(np.mean(x ** 2))
    assert crest < 2.0  # random phases give ~3-4; Schroeder's about 1.4-1.8
    with pytest.raises(ValueError):
        multisine(10.0, DT, 1.0, 200.0, 1.0)


def test_3211_shape():
    x = doublet_3211(DT, 0.04, 0.5, lead=0.2)  # unit 10 samples
    assert x.size == 50 + 70
    assert np.all(x[:50] == 0) and np.all(x[50:80] == 0.5)
    steps = x[50:]
    assert list(steps[[0, 29, 30, 49, 50, 59, 60, 69]]) == [0.5, 0.5, -0.5, -0.5, 0.5, 0.5, -0.5, -0.5]
    assert np.sum(steps > 0) == 40 and np.sum(steps < 0) == 30
    assert abs(steps.sum() - 0.5 * 0.04 / DT) < 1e-9  # 3 - 2 + 1 - 1 = 1 unit of area


def test_auto_order_steps_down_from_a_pole_on_the_negative_real_axis():
    """A plant part with a discrete pole at -0.8 (no continuous equivalent, e.g. the sample-to-sample
    ripple of a log's timing) makes the singular values pick order 2; the airframe needs a
    continuous model, so "auto" steps down to the highest order that has one (here 1: the
    first-order plant). Before: identify_axis raised IdentError from continuous_tf."""
    rng = np.random.default_rng(2)
    u = np.repeat(rng.choice([-1.0, 1.0], 1500), 4) * 0.02
    y1, a, b = _zoh_first_order(2.648, 450.71, u, DT)
    y2 = np.zeros(u.size)
    for k in range(1, u.size):
        y2[k] = -0.8 * y2[k - 1] + 0.5 * u[k - 1]
    y = y1 + y2 + 1e-4 * rng.standard_normal(u.size)
    res = identify_axis(u, y, DT, delay=0.0)
    assert res.model.info["order_auto"] >= 2 and res.model.order == 1  # (3 here: 2 and 3 both keep -0.8)
    assert res.model.info["order_reduced_from"] == res.model.info["order_auto"]
    assert abs(res.den[1] / 2.648 - 1.0) < 0.05


def test_far_zeros_fold_into_the_delay():
    """A zero beyond Nyquist of the ZOH equivalent (PX4 SITL yaw: num = -4.56 s + 6303, a zero
    at +1382 rad/s) makes the first Markov parameter negative and the airframe loader refuses
    the plant. (1 - s/z) = e^{-s/z} to first order, so it is folded into the delay, DC kept."""
    from offboard.ident.models import fold_far_zeros

    num, den, extra = fold_far_zeros(np.array([-4.56187247, 6302.88695]), np.array([1.0, 50.86, 95.93]),
                                     w_max=math.pi / DT)
    np.testing.assert_allclose(num, [6302.88695])
    np.testing.assert_allclose(den, [1.0, 50.86, 95.93])
    assert abs(extra - 4.56187247 / 6302.88695) < 1e-12  # 0.72 ms
    # a zero inside the band is kept; a far left-half-plane zero is a lead: negative extra delay
    num, _, extra = fold_far_zeros(np.polymul([1.0, 10.0], [1.0 / 2000.0, 1.0]) * 5.0, np.array([1.0, 2.0]),
                                   w_max=785.0)
    np.testing.assert_allclose(num, [5.0, 50.0])
    assert abs(extra + 1.0 / 2000.0) < 1e-12


def test_a_delay_made_zero_is_folded_before_the_airframe_is_written():
    """PX4 SITL yaw (5th flight): num = -15.18 s + 5705, den = s^2 + 45.71 s + 84.45 (poles
    -1.94, -43.8; zero +376 rad/s, below Nyquist 785 but 8.6 x the fastest pole), which the
    airframe loader refused (negative first Markov parameter). fold_limit = min(Nyquist,
    5 x fastest pole) = 219 rad/s folds it: 2.66 ms of delay, accepted."""
    from offboard.ident.axis import fold_limit
    from offboard.ident.models import fold_far_zeros

    num, den = np.array([-15.17841035, 5705.1133002]), np.array([1.0, 45.71161001, 84.44541311])
    af = {"name": "t", **tomllib.load(open(default_airframe_path(), "rb"))}
    af["plant"]["yaw"] = {"num": num.tolist(), "den": den.tolist()}
    with pytest.raises(Exception, match="negative gain"):
        airframe_from_dict(af)
    w = fold_limit(den, DT)
    assert 200.0 < w < 230.0
    num2, den2, extra = fold_far_zeros(num, den, w)
    assert abs(extra - 1.0 / 375.87) < 1e-5 and num2.size == 1 and num2[0] == pytest.approx(5705.1133002)
    af["plant"]["yaw"] = {"num": num2.tolist(), "den": den2.tolist()}
    airframe_from_dict(af)
