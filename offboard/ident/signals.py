"""Excitation signals for identification flights (pure functions, no I/O).

Each returns the samples of a signal held over the control period ``dt`` (zero-order hold, the
way a setpoint is streamed). Amplitudes are in the unit of the channel they are added to: rad/s
on the rate setpoint in body-rate mode, normalized torque in torque mode.

References
----------
- PRBS: L. Ljung, *System Identification: Theory for the User*, 2nd ed., 1999, section 13.3
  (maximum-length shift-register sequences).
- Multisine: M. R. Schroeder, "Synthesis of low-peak-factor signals and binary sequences with
  low autocorrelation", IEEE Trans. Inf. Theory 16(1), 1970, eq. (11) (phases
  ``phi_k = -pi k (k - 1) / K`` for a flat spectrum).
- 3-2-1-1: R. V. Jategaonkar, *Flight Vehicle System Identification*, AIAA 2006, section 2.5
  (the 3-2-1-1 multistep of pulse widths 3, 2, 1, 1 time units with alternating sign).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["prbs", "multisine", "doublet_3211", "MLS_TAPS"]

#: Feedback taps (1-based, Fibonacci LFSR) of maximum-length sequences of period 2^n - 1.
MLS_TAPS = {3: (3, 2), 4: (4, 3), 5: (5, 3), 6: (6, 5), 7: (7, 6), 8: (8, 6, 5, 4), 9: (9, 5),
            10: (10, 7), 11: (11, 9), 12: (12, 11, 10, 4), 13: (13, 12, 11, 8), 14: (14, 13, 12, 2),
            15: (15, 14), 16: (16, 15, 13, 4)}


def _count(duration: float, dt: float) -> int:
    if not (math.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration must be a finite number > 0 s, got {duration!r}")
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a finite number > 0 s, got {dt!r}")
    return int(round(duration / dt))


def prbs(duration: float, dt: float, clock_period: float, amplitude: float, *, bits: int = 9,
         seed: int = 1) -> np.ndarray:
    """Maximum-length pseudo-random binary sequence, values ``+-amplitude``.

    Parameters
    ----------
    duration : float
        Length of the signal, s.
    dt : float
        Sample (control) period, s.
    clock_period : float
        Time between possible switches, s (rounded to a whole number of samples, at least 1).
        The spectrum is flat to about ``0.44 / clock_period`` Hz (first null at ``1 / clock_period``).
    amplitude : float
        Level, in the unit of the excited channel.
    bits : int
        Shift-register length n (3..16): the sequence repeats every ``2^n - 1`` clock periods.
    seed : int
        Non-zero initial register state (any seed gives the same sequence, shifted).

    Returns
    -------
    ndarray, shape (round(duration / dt),)
    """
    n = _count(duration, dt)
    if bits not in MLS_TAPS:
        raise ValueError(f"bits must be one of {sorted(MLS_TAPS)}, got {bits!r}")
    m = max(1, int(round(clock_period / dt)))
    state = (int(seed) % ((1 << bits) - 1)) + 1
    taps = MLS_TAPS[bits]
    chips = []
    for _ in range(-(-n // m)):
        bit = 0
        for t in taps:
            bit ^= (state >> (bits - t)) & 1
        chips.append(state & 1)
        state = (state >> 1) | (bit << (bits - 1))
    levels = np.where(np.repeat(np.array(chips, dtype=np.int8), m)[:n] == 1, 1.0, -1.0)
    return float(amplitude) * levels


def multisine(duration: float, dt: float, f_lo: float, f_hi: float, amplitude: float, *,
              period: float | None = None) -> np.ndarray:
    """Schroeder-phased multisine with a flat amplitude spectrum over ``[f_lo, f_hi]`` Hz.

    The harmonics of ``f0 = 1 / period`` inside the band, equal amplitudes, phases
    ``phi_k = -pi k (k - 1) / K`` (Schroeder 1970, eq. (11)), scaled so the peak is ``amplitude``.

    Parameters
    ----------
    duration : float
        Length, s (a whole number of periods gives a periodic excitation: leakage-free DFT).
    dt : float
        Sample period, s.
    f_lo, f_hi : float
        Band, Hz (``0 < f_lo <= f_hi < 1 / (2 dt)``).
    amplitude : float
        Peak value, in the unit of the excited channel.
    period : float, optional
        Period of the multisine, s (default: ``duration``); the frequency resolution is ``1/period``.

    Returns
    -------
    ndarray, shape (round(duration / dt),)
    """
    n = _count(duration, dt)
    T = float(duration if period is None else period)
    if not (0.0 < f_lo <= f_hi < 0.5 / dt):
        raise ValueError(f"need 0 < f_lo <= f_hi < Nyquist {0.5 / dt:g} Hz, got [{f_lo!r}, {f_hi!r}]")
    k = np.arange(max(1, math.ceil(f_lo * T - 1e-9)), math.floor(f_hi * T + 1e-9) + 1)
    if k.size == 0:
        raise ValueError(f"no harmonic of 1/period = {1.0 / T:g} Hz lies in [{f_lo:g}, {f_hi:g}] Hz")
    K = k.size
    j = np.arange(1, K + 1)
    phi = -math.pi * j * (j - 1) / K
    t = np.arange(n) * dt
    x = np.cos(2.0 * math.pi * np.outer(t, k / T) + phi).sum(axis=1)
    peak = float(np.max(np.abs(x)))
    return float(amplitude) * x / peak


def doublet_3211(dt: float, unit: float, amplitude: float, *, lead: float = 0.0,
                 tail: float = 0.0) -> np.ndarray:
    """The 3-2-1-1 multistep: ``+A`` for 3 units, ``-A`` for 2, ``+A`` for 1, ``-A`` for 1.

    Parameters
    ----------
    dt : float
        Sample period, s.
    unit : float
        Time unit, s (rounded to whole samples, at least 1); the energy lies around
        ``1 / (7 unit)`` .. ``1 / (2 unit)`` Hz (Jategaonkar 2006, section 2.5).
    amplitude : float
        Level A.
    lead, tail : float
        Zeros before and after, s.

    Returns
    -------
    ndarray
    """
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a finite number > 0 s, got {dt!r}")
    m = max(1, int(round(unit / dt)))
    steps = np.concatenate([np.full(3 * m, 1.0), np.full(2 * m, -1.0), np.full(m, 1.0), np.full(m, -1.0)])
    return np.concatenate([np.zeros(int(round(lead / dt))), float(amplitude) * steps,
                           np.zeros(int(round(tail / dt)))])
