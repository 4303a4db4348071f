"""Why a smooth multisine fails PBSID (issue 18), and the clear refusal that replaces a wrong model.

In closed loop the controller's output is a linear, noise-free function of the measured rates and
the reference: ``u = C(q) (r - y)``. The VARX of PBSID regresses ``y_k`` on ``p`` past samples of
``[u; y]``; the gyro noise makes the ``y`` lags independent, but the ``u`` lags are then fixed by
the ``y`` lags up to the reference's part, so the regressor has full rank only if the reference
is persistently exciting over the window ``p dt``. A band-limited signal spans about
``2 f_hi p dt + 1`` dimensions of that window (a 0.2-3 Hz multisine at 250 Hz, p = 20: about 1.5
of 40); a PRBS's sinc^2 spectrum reaches the Nyquist frequency and spans them all. Measured on a
linear closed loop (450.71/(s+2.648), 25 ms rotor lag, PI, 0.002 rad/s gyro noise, 40 s):

================  ===============================  ==========================
excitation        regressor s_min / s_max (p 20)   PBSID (delay 0, order 2)
================  ===============================  ==========================
PRBS 0.2 s        9.2e-4                           DC +0.1 %, VAF 100 %
multisine 0.2-3   2.4e-15                          pole on the negative axis
multisine 0.2-60  1.6e-8                           unstable model
multisine 0.1-124 5.1e-3                           DC -0.2 %, VAF 99.9 %
================  ===============================  ==========================

A longer window makes it worse (p = 60 / 100 / 200: DC -20 / -54 / -61 %); noise-free data fit
(any solution of the singular regression explains exact data). :func:`offboard.ident.pbsid`
now refuses a regression whose condition says it is not identifiable (s_min / s_max < 1e-6 with
a residual that is not exact), naming the remedy.
"""

from __future__ import annotations

import numpy as np
import pytest

from offboard.ident import IdentError, identify_axis, multisine, pbsid, prbs

DT = 0.004


def _loop(r: np.ndarray, noise_sd: float = 0.002, seed: int = 1, gain: float = 450.71,
          pole: float = 2.648) -> tuple[np.ndarray, np.ndarray]:
    """``gain / (s + pole)`` (ZOH), 25 ms rotor lag, PI (Kp 0.05, Ki 0.1) on the measured rate
    (``noise_sd`` rad/s of gyro noise); the setpoint ``r`` (rad/s) at DT. Returns (torque, rate)."""
    rng = np.random.default_rng(seed)
    a, b = np.exp(-pole * DT), gain / pole * (1.0 - np.exp(-pole * DT))
    ar = np.exp(-DT / 0.025)
    u, y = np.zeros(r.size), np.zeros(r.size)
    x = m = integ = 0.0
    noise = noise_sd * rng.standard_normal(r.size)
    for k in range(r.size):
        y[k] = x + noise[k]
        e = r[k] - y[k]
        integ += 0.1 * e * DT
        u[k] = 0.05 * e + integ
        x = a * x + b * m
        m = ar * m + (1.0 - ar) * u[k]
    return u, y


def test_a_smooth_multisine_is_refused_naming_the_cause():
    u, y = _loop(multisine(40.0, DT, 0.2, 3.0, 0.5, period=10.0))
    with pytest.raises(IdentError, match="persistently exciting"):
        pbsid([(u, y)], DT, order=2)
    with pytest.raises(IdentError, match="PRBS"):
        identify_axis(u, y, DT)


@pytest.mark.parametrize("signal", ["prbs", "multisine to Nyquist"])
def test_rich_excitations_identify(signal):
    r = prbs(40.0, DT, 0.2, 0.5, seed=2) if signal == "prbs" else multisine(40.0, DT, 0.1, 124.0, 0.5, period=10.0)
    u, y = _loop(r)
    res = identify_axis(u, y, DT, delay=0.0, order=2)
    assert abs(res.dc_gain / (450.71 / 2.648) - 1.0) < 0.02 and res.vaf > 99.0


def test_noise_free_smooth_multisine_still_fits():
    """Exact data: the singular regression's solution explains them (no refusal)."""
    u, y = _loop(multisine(40.0, DT, 0.2, 3.0, 0.5, period=10.0), noise_sd=0.0)
    res = identify_axis(u, y, DT, delay=0.0, order=2)
    assert abs(res.dc_gain / (450.71 / 2.648) - 1.0) < 0.02
