"""Validation of an identified model: fit, residual tests, empirical frequency response, band.

References
----------
- VAF: M. Verhaegen and V. Verdult, *Filtering and System Identification*, Cambridge 2007,
  eq. (10.4): ``VAF = max(0, 1 - var(y - y^) / var(y)) 100 %``.
- Fit %: Ljung, *System Identification Toolbox* ``compare``: ``100 (1 - ||y - y^|| / ||y - mean y||)``.
- Whiteness and independence tests: Ljung 1999, section 16.6: the normalized autocorrelation of
  the residuals ``r_e(tau) / r_e(0)`` for ``tau = 1..M`` inside ``+-z / sqrt(N)`` (z = 2.576 for
  the 99 % band), and the cross-correlation of the residuals with past inputs likewise.
- Empirical frequency response in closed loop: with the external excitation r (added to the
  setpoint) as the reference, ``G = S_ry / S_ru`` (the indirect / "joint input-output"
  estimate, Ljung 1999 section 13.5; Pintelon and Schoukens 2012, section 2.6): unbiased in
  closed loop where ``S_uy / S_uu`` is not. Welch averages (:func:`welch_csd`: scipy.signal.csd's
  defaults in numpy, compared with it in tests/test_ident_fast.py). The coherence
  of r and y says where the estimate is worth anything.
- Confidence band of the model's Bode: delete-one-segment jackknife over M contiguous data
  segments (B. Efron, *The Jackknife, the Bootstrap and Other Resampling Plans*, SIAM 1982,
  ch. 3): ``var = (M - 1)/M sum (g_(i) - g_(.))^2`` on the gain (dB) and phase (deg) at each
  frequency, band ``+-z sqrt(var)``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["vaf", "fit_percent", "whiteness", "cross_correlation_test", "empirical_frf",
           "jackknife_band", "welch_csd", "Z99"]

#: two-sided 99 % quantile of the standard normal
Z99 = 2.5758293035489


def vaf(y: np.ndarray, yhat: np.ndarray) -> float:
    """Variance accounted for, percent (Verhaegen and Verdult 2007, eq. (10.4))."""
    y = np.asarray(y, dtype=float)
    v = float(np.var(y))
    if v <= 0.0:
        return math.nan
    return max(0.0, 1.0 - float(np.var(y - np.asarray(yhat, dtype=float))) / v) * 100.0


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    """Normalized root-mean-square fit, percent (100 = exact, 0 = as good as the mean)."""
    y = np.asarray(y, dtype=float)
    d = float(np.linalg.norm(y - y.mean()))
    if d <= 0.0:
        return math.nan
    return (1.0 - float(np.linalg.norm(y - np.asarray(yhat, dtype=float))) / d) * 100.0


def _xcorr(a: np.ndarray, b: np.ndarray, lags: int) -> np.ndarray:
    """``sum_k a_k b_k-tau / N`` for tau = 0..lags (means removed)."""
    a = a - a.mean()
    b = b - b.mean()
    N = a.size
    return np.array([a[t:] @ b[:N - t] / N for t in range(lags + 1)])


def whiteness(e: np.ndarray, lags: int = 25, z: float = Z99) -> dict:
    """Autocorrelation test of the residuals (Ljung 1999, section 16.6).

    Returns
    -------
    dict
        ``rho`` (normalized autocorrelation at lags 1..M), ``band`` (``z / sqrt N``),
        ``outside`` (how many lags fall outside), ``fraction_outside``, ``white``
        (at most 1 % of the lags plus one outside: the 99 % band's own expectation).
    """
    e = np.asarray(e, dtype=float)
    r = _xcorr(e, e, lags)
    rho = r[1:] / r[0] if r[0] > 0 else np.zeros(lags)
    band = z / math.sqrt(e.size)
    out = int(np.sum(np.abs(rho) > band))
    return {"rho": rho.tolist(), "band": band, "outside": out, "fraction_outside": out / lags,
            "white": out <= 1 + int(0.01 * lags)}


def cross_correlation_test(e: np.ndarray, u: np.ndarray, lags: int = 25, z: float = Z99) -> dict:
    """Cross-correlation of the residuals with the past input, tau = 0..M, normalized (99 % band).

    In closed loop the residuals are correlated with FUTURE inputs (the controller feeds them
    back); only ``tau >= 0`` (input before residual) says the model missed something.
    """
    e = np.asarray(e, dtype=float)
    u = np.asarray(u, dtype=float)
    r = _xcorr(e, u, lags)
    s = math.sqrt(float(np.var(e)) * float(np.var(u)))
    rho = r / s if s > 0 else np.zeros(lags + 1)
    band = z / math.sqrt(e.size)
    out = int(np.sum(np.abs(rho) > band))
    return {"rho": rho.tolist(), "band": band, "outside": out, "fraction_outside": out / (lags + 1)}


def welch_csd(x: np.ndarray, y: np.ndarray, fs: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    """Welch cross spectral density ``S_xy`` (``conj(X) Y``), one-sided, density scaling.

    scipy.signal.csd's defaults: periodic Hann window of ``nperseg`` samples, 50 % overlap
    (``nperseg // 2``), each segment's mean removed, the segments' mean; segments that do not
    fit at the end are dropped (no padding). numpy only (``import scipy.signal`` costs 1.6 s).

    Parameters
    ----------
    x, y : ndarray, shape (N,)
    fs : float
        Sample rate, Hz.
    nperseg : int
        Segment length, samples (at most N).

    Returns
    -------
    f : ndarray
        Frequencies, Hz (``nperseg // 2 + 1``).
    Sxy : ndarray, complex
        Units of x times y per Hz.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    nper = int(nperseg)
    if not 1 <= nper <= min(x.size, y.size):
        raise ValueError(f"nperseg {nper} must be in 1..{min(x.size, y.size)}")
    step = nper - nper // 2
    starts = np.arange(0, x.size - nper + 1, step)
    idx = starts[:, None] + np.arange(nper)
    win = 0.5 - 0.5 * np.cos(2.0 * math.pi * np.arange(nper) / nper)
    xs, ys = x[idx], y[idx]
    X = np.fft.rfft((xs - xs.mean(axis=1, keepdims=True)) * win, axis=1)
    Y = np.fft.rfft((ys - ys.mean(axis=1, keepdims=True)) * win, axis=1)
    S = (np.conj(X) * Y).mean(axis=0) / (fs * float(np.sum(win ** 2)))
    if nper % 2:
        S[1:] *= 2.0
    else:
        S[1:-1] *= 2.0
    return np.fft.rfftfreq(nper, 1.0 / fs), S


def empirical_frf(r: np.ndarray, u: np.ndarray, y: np.ndarray, dt: float, *, nperseg: int = 1024) -> dict:
    """Closed-loop empirical frequency response ``G = S_ry / S_ru`` and the coherence of r and y.

    Parameters
    ----------
    r : ndarray
        External excitation (reference), any unit.
    u, y : ndarray
        Plant input (commanded torque) and output (rate).
    dt : float
        Sample period, s.
    nperseg : int
        Welch segment length (Hann window, 50 % overlap).

    Returns
    -------
    dict
        ``w`` (rad/s), ``G`` (complex), ``coherence`` (of r and y, 0..1), ``coherence_u``
        (of r and u).
    """
    fs = 1.0 / dt
    nper = int(min(nperseg, len(y)))
    f, Sry = welch_csd(r, y, fs, nper)
    _, Sru = welch_csd(r, u, fs, nper)
    Srr = welch_csd(r, r, fs, nper)[1].real
    Syy = welch_csd(y, y, fs, nper)[1].real
    Suu = welch_csd(u, u, fs, nper)[1].real
    with np.errstate(divide="ignore", invalid="ignore"):
        G = Sry / Sru
        Cry = np.abs(Sry) ** 2 / Srr / Syy
        Cru = np.abs(Sru) ** 2 / Srr / Suu
    return {"w": 2.0 * math.pi * f, "G": G, "coherence": Cry, "coherence_u": Cru}


def jackknife_band(models_g: list[np.ndarray], z: float = Z99) -> dict:
    """Jackknife standard errors of gain (dB) and phase (deg) from the delete-one fits' responses.

    Parameters
    ----------
    models_g : list of complex ndarray
        ``G_(i)(jw)`` of each delete-one-segment fit, on the same frequency grid.
    z : float
        Band half-width in standard errors (99 %: 2.576).

    Returns
    -------
    dict
        ``gain_db_se``, ``phase_deg_se`` (standard errors), ``z``.
    """
    M = len(models_g)
    G = np.vstack(models_g)
    g = 20.0 * np.log10(np.abs(G))
    ph = np.degrees(np.unwrap(np.angle(G), axis=1))
    var_g = (M - 1) / M * np.sum((g - g.mean(axis=0)) ** 2, axis=0)
    var_p = (M - 1) / M * np.sum((ph - ph.mean(axis=0)) ** 2, axis=0)
    return {"gain_db_se": np.sqrt(var_g), "phase_deg_se": np.sqrt(var_p), "z": z}
