"""Dryden turbulence (MIL-F-8785C): a pure, seeded, exactly discretized shaping filter.

The continuous Dryden model of MIL-F-8785C (section 3.7.2.2, "Dryden form") gives the one-sided
power spectral densities of the three gust velocity components over the temporal angular
frequency ``omega`` (rad/s), for a vehicle flying at airspeed ``V`` through frozen turbulence of
intensities ``sigma_u, sigma_v, sigma_w`` (m/s) and scale lengths ``L_u, L_v, L_w`` (m)::

    Phi_u(omega) = sigma_u^2 (2 L_u / (pi V)) / (1 + (L_u omega / V)^2)
    Phi_v(omega) = sigma_v^2 (L_v / (pi V)) (1 + 3 (L_v omega / V)^2) / (1 + (L_v omega / V)^2)^2
    Phi_w(omega) = sigma_w^2 (L_w / (pi V)) (1 + 3 (L_w omega / V)^2) / (1 + (L_w omega / V)^2)^2

each integrating to ``sigma^2`` over ``[0, inf)``. They are the spectra of unit-intensity white
noise (``E[n(t) n(t')] = pi delta(t - t')``, so that ``Phi = |H(j omega)|^2``) through

    H_u(s) = sigma_u sqrt(2 L_u / (pi V)) / (1 + (L_u / V) s)
    H_v(s) = sigma_v sqrt(L_v / (pi V)) (1 + sqrt(3) (L_v / V) s) / (1 + (L_v / V) s)^2

(``H_w`` as ``H_v`` with ``L_w``, ``sigma_w``): the forms of MIL-HDBK-1797 and of MATLAB's
"Dryden Wind Turbulence Model (Continuous)" block. Here each filter is discretized exactly
(state transition ``exp(A dt)`` and the discrete noise covariance by Van Loan's method), and
started from its stationary distribution, so the sampled process has exactly the Dryden
autocovariance at every lag ``k dt`` whatever ``dt`` is: the filter is not an Euler
approximation and its variance does not depend on the step.

Low altitude (below 1000 ft, MIL-F-8785C 3.7.2.3) the scales and intensities follow from the
height ``h`` and the wind speed at 20 ft ``W20`` (:func:`low_altitude`), in feet inside the
standard and in metres here::

    L_w = h,  L_u = L_v = h / (0.177 + 0.000823 h)^1.2,
    sigma_w = 0.1 W20,  sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4

Components: ``u`` along the mean wind (horizontal; north if there is none), ``v`` across it
(90 deg to the right, seen from above), ``w`` down (NED). Pure computation, no I/O; the draws
come from a ``numpy`` generator seeded by the caller.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DrydenTurbulence", "dryden_psd", "dryden_filters", "low_altitude", "FT"]

#: metres per foot
FT = 0.3048


def low_altitude(height: float, w20: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """MIL-F-8785C low-altitude Dryden intensities and scales (3.7.2.3), SI in and out.

    Parameters
    ----------
    height : float
        Height above ground, m; taken in ``[10 ft, 1000 ft]`` (the range the low-altitude
        model is given for: a hovering quadrotor at 1 m gets the 10 ft values).
    w20 : float
        Wind speed at 20 ft (6.1 m), m/s (light turbulence 15 kt = 7.7 m/s, moderate 30 kt).

    Returns
    -------
    sigma : (sigma_u, sigma_v, sigma_w), m/s
    L : (L_u, L_v, L_w), m
    """
    if not (math.isfinite(height) and math.isfinite(w20) and w20 >= 0.0):
        raise ValueError(f"height and w20 must be finite, w20 >= 0; got {height!r}, {w20!r}")
    h = min(max(height / FT, 10.0), 1000.0)  # ft
    k = 0.177 + 0.000823 * h
    L_w = h * FT
    L_uv = h / k ** 1.2 * FT
    s_w = 0.1 * w20
    s_uv = s_w / k ** 0.4
    return (s_uv, s_uv, s_w), (L_uv, L_uv, L_w)


def dryden_psd(omega, sigma, L, airspeed: float) -> np.ndarray:
    """The one-sided Dryden PSDs ``Phi_u, Phi_v, Phi_w`` (m^2/s^2 per rad/s) at ``omega`` (rad/s).

    Parameters
    ----------
    omega : array_like
        Temporal angular frequency, rad/s (>= 0).
    sigma, L : array_like, shape (3,)
        Intensities (m/s) and scale lengths (m) of u, v, w.
    airspeed : float
        V, m/s (> 0).

    Returns
    -------
    ndarray, shape (3, len(omega))
    """
    w = np.asarray(omega, dtype=float)
    s = np.asarray(sigma, dtype=float).reshape(3)
    Ls = np.asarray(L, dtype=float).reshape(3)
    V = float(airspeed)
    out = np.empty((3, w.size))
    x = (Ls[0] * w.ravel() / V) ** 2
    out[0] = s[0] ** 2 * 2.0 * Ls[0] / (math.pi * V) / (1.0 + x)
    for i in (1, 2):
        x = (Ls[i] * w.ravel() / V) ** 2
        out[i] = s[i] ** 2 * Ls[i] / (math.pi * V) * (1.0 + 3.0 * x) / (1.0 + x) ** 2
    return out


def dryden_filters(sigma, L, airspeed: float) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Continuous state-space ``(A, B, C)`` of ``H_u, H_v, H_w`` (module docstring), one per axis.

    Driven by white noise of intensity ``pi`` (``Phi = |H|^2``). ``H_u``: first order,
    ``A = -1/T``, ``B = 1``, ``C = K/T`` (``T = L_u/V``, ``K = sigma_u sqrt(2 L_u/(pi V))``);
    ``H_v``, ``H_w``: controllable canonical form of ``(K/T^2)(sqrt3 T s + 1)/(s + 1/T)^2``.
    """
    s = np.asarray(sigma, dtype=float).reshape(3)
    Ls = np.asarray(L, dtype=float).reshape(3)
    V = float(airspeed)
    out = []
    T = Ls[0] / V
    K = s[0] * math.sqrt(2.0 * Ls[0] / (math.pi * V))
    out.append((np.array([[-1.0 / T]]), np.array([[1.0]]), np.array([[K / T]])))
    for i in (1, 2):
        T = Ls[i] / V
        K = s[i] * math.sqrt(Ls[i] / (math.pi * V))
        A = np.array([[0.0, 1.0], [-1.0 / T ** 2, -2.0 / T]])
        out.append((A, np.array([[0.0], [1.0]]), np.array([[K / T ** 2, K * math.sqrt(3.0) / T]])))
    return out


def _sqrt_psd(Q: np.ndarray) -> np.ndarray:
    """A square root ``S`` with ``S S^T = Q`` for a symmetric positive semi-definite ``Q``."""
    vals, vecs = np.linalg.eigh(0.5 * (Q + Q.T))
    return vecs * np.sqrt(np.clip(vals, 0.0, None))


class DrydenTurbulence:
    """Seeded Dryden gust velocities (u, v, w), m/s, sampled every ``dt`` s (MIL-F-8785C spectra).

    Parameters
    ----------
    sigma : array_like, shape (3,)
        Intensities ``sigma_u, sigma_v, sigma_w``, m/s (>= 0; 0 switches a component off).
    L : array_like, shape (3,)
        Scale lengths ``L_u, L_v, L_w``, m (> 0).
    airspeed : float
        ``V``, m/s (> 0): the speed at which the frozen turbulence field is crossed (for a
        hovering vehicle the mean wind speed; callers floor it, e.g. at 1 m/s).
    dt : float
        Sample time, s (> 0).
    seed : int or numpy.random.SeedSequence, optional
        Seed of the white noise (the same seed, the same gusts).

    Notes
    -----
    Per axis ``x_k+1 = Ad x_k + S n_k`` (``n_k`` standard normal, ``S S^T = Qd``,
    ``Qd = int_0^dt e^(A t) B pi B^T e^(A^T t) dt`` from Van Loan's block exponential),
    ``y_k = C x_k``; ``x_0`` drawn from the stationary covariance ``P = Ad P Ad^T + Qd``.
    """

    def __init__(self, sigma, L, airspeed: float, dt: float, seed=None):
        s = np.asarray(sigma, dtype=float).reshape(3)
        Ls = np.asarray(L, dtype=float).reshape(3)
        V, dt = float(airspeed), float(dt)
        if not (np.all(np.isfinite(s)) and np.all(s >= 0.0)):
            raise ValueError(f"Dryden sigma must be 3 finite numbers >= 0 m/s, got {sigma!r}")
        if not (np.all(np.isfinite(Ls)) and np.all(Ls > 0.0)):
            raise ValueError(f"Dryden scale lengths L must be 3 finite numbers > 0 m, got {L!r}")
        if not (math.isfinite(V) and V > 0.0):
            raise ValueError(f"Dryden airspeed must be > 0 m/s, got {airspeed!r}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"Dryden dt must be > 0 s, got {dt!r}")
        self.sigma, self.L, self.airspeed, self.dt = tuple(s.tolist()), tuple(Ls.tolist()), V, dt
        self._rng = np.random.default_rng(seed)
        self._axes = []  # per axis: (Ad, S, C) as nested float lists
        import scipy.linalg  # only with turbulence: not on the mock's start-up path (issue 16)

        for A, B, C in dryden_filters(s, Ls, V):
            n = A.shape[0]
            F = np.zeros((2 * n, 2 * n))
            F[:n, :n], F[:n, n:], F[n:, n:] = -A, math.pi * (B @ B.T), A.T
            E = scipy.linalg.expm(F * dt)
            Ad = E[n:, n:].T
            Qd = Ad @ E[:n, n:]
            P = scipy.linalg.solve_discrete_lyapunov(Ad, Qd)
            self._axes.append((Ad, _sqrt_psd(Qd), C[0].copy(), _sqrt_psd(P)))
        self.reset()

    def reset(self) -> None:
        """Draw a new state from the stationary distribution (the next draws of the generator)."""
        x = [Sp @ self._rng.standard_normal(Sp.shape[0]) for _, _, _, Sp in self._axes]
        self._xu = float(x[0][0])
        self._xv = [float(x[1][0]), float(x[1][1])]
        self._xw = [float(x[2][0]), float(x[2][1])]
        (Au, Su, Cu, _), (Av, Sv, Cv, _), (Aw, Sw, Cw, _) = self._axes
        # plain floats for the per-step update (a few hundred ns instead of numpy's tens of us)
        self._cu = (float(Au[0, 0]), float(Su[0, 0]), float(Cu[0]))
        self._cv = tuple(float(v) for v in (*Av.ravel(), *Sv.ravel(), *Cv))
        self._cw = tuple(float(v) for v in (*Aw.ravel(), *Sw.ravel(), *Cw))
        self._z: list[float] = []

    @property
    def value(self) -> tuple[float, float, float]:
        """The current gust ``(u, v, w)``, m/s."""
        cv, cw = self._cv, self._cw
        xv, xw = self._xv, self._xw
        return (self._cu[2] * self._xu, cv[8] * xv[0] + cv[9] * xv[1], cw[8] * xw[0] + cw[9] * xw[1])

    def step(self) -> tuple[float, float, float]:
        """Advance by ``dt``; returns the new gust ``(u, v, w)``, m/s.

        Five standard normals per step, drawn from the generator in blocks of 1000 steps.
        """
        z = self._z
        if not z:
            z.extend(self._rng.standard_normal(5000).tolist()[::-1])
        a, s, _ = self._cu
        self._xu = a * self._xu + s * z.pop()
        for x, c in ((self._xv, self._cv), (self._xw, self._cw)):
            n0, n1 = z.pop(), z.pop()
            x0, x1 = x
            x[0] = c[0] * x0 + c[1] * x1 + c[4] * n0 + c[5] * n1
            x[1] = c[2] * x0 + c[3] * x1 + c[6] * n0 + c[7] * n1
        return self.value

    def sample(self, n: int) -> np.ndarray:
        """``n`` successive :meth:`step` values, shape ``(n, 3)`` (for analysis and tests)."""
        return np.array([self.step() for _ in range(int(n))])
