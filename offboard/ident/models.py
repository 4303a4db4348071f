"""The identified model: a discrete innovation-form state space with an input delay.

    x_k+1 = A x_k + B u~_k + K e_k,      y_k = C x_k + D u~_k + e_k,
    u~_k  = u(t_k - delay)  (the held input delayed; fractional delays interpolated, see below)

``dt`` is the sample period (s), ``delay`` the input delay (s). A fractional delay of
``(d + alpha) dt`` is applied to the sampled input as ``(1 - alpha) u_k-d + alpha u_k-d-1``:
exact for the held input integrated by a slow plant, an approximation to first order in
``alpha dt`` times the plant's bandwidth (5e-3 at 250 Hz for the ANT-X's 40 rad/s rotor lag).
The model's responses (:meth:`DiscreteModel.simulate`, :meth:`DiscreteModel.predict`) are
computed from the state space directly, by :func:`ss_response` (Markov parameters by repeated
squaring, one FFT convolution), in numpy: ``scipy.signal.lfilter`` of the transfer function gave
the same numbers (tests/test_ident_fast.py compares them) but ``import scipy.signal`` alone cost
1.6 s CPU of the whole ``offboard identify`` command's 4.8 s. Pure numpy; no I/O (the continuous
equivalent by A's eigenvectors, ``scipy.linalg.logm`` imported only where they do not serve).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["DiscreteModel", "delay_input", "fold_far_zeros", "IdentError", "observability_rows", "ss_response"]


def _tf(A, B, C, D) -> tuple[np.ndarray, np.ndarray]:
    """Discrete SISO ``(b, a)`` in powers of ``z^-1`` (``scipy.signal.lfilter``'s; the tests' reference)."""
    a = np.real(np.poly(np.linalg.eigvals(A)))
    b = np.real(np.poly(np.linalg.eigvals(A - B @ C))) - a + float(D[0, 0]) * a
    return b, a


def observability_rows(A: np.ndarray, C: np.ndarray, N: int) -> np.ndarray:
    """``C A^k`` for ``k = 0..N-1`` stacked, shape ``(N, n)`` (one output row ``C``, 1 x n).

    By repeated squaring: the rows ``0..m-1`` times ``A^m`` are the rows ``m..2m-1``, so
    ``log2 N`` products of an ``(m, n)`` block by an ``(n, n)`` power instead of N steps of a
    recursion. An unstable ``A`` gives the growing rows it should (inf once they overflow).
    """
    A = np.asarray(A, dtype=float)
    R = np.asarray(C, dtype=float).reshape(1, -1)
    if N <= 0:
        return np.zeros((0, R.shape[1]))
    P = A
    with np.errstate(over="ignore", invalid="ignore"):
        while R.shape[0] < N:
            R = np.vstack([R, R @ P])
            if R.shape[0] < N:
                P = P @ P
    return R[:N]


def ss_response(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, u: np.ndarray,
                rows: np.ndarray | None = None) -> np.ndarray:
    """Output of ``x_k+1 = A x_k + B u_k, y_k = C x_k + D u_k`` from ``x_0 = 0``, one output.

    The convolution of the input with the Markov parameters ``h_0 = D``, ``h_k = C A^(k-1) B``
    (:func:`observability_rows`), by FFT: the same numbers as ``scipy.signal.lfilter`` of the
    transfer function to rounding (tests/test_ident_fast.py), without importing scipy.signal.

    Parameters
    ----------
    A, B, C, D : ndarray
        ``n x n``, ``n x m``, ``1 x n``, ``1 x m``.
    u : ndarray, shape (N,) or (N, m)
        Inputs (one column per input).
    rows : ndarray, optional
        ``observability_rows(A, C, N)`` when the caller has them already.

    Returns
    -------
    ndarray, shape (N,)
    """
    U = np.asarray(u, dtype=float)
    U = U.reshape(-1, 1) if U.ndim == 1 else U
    N, m = U.shape
    B = np.asarray(B, dtype=float).reshape(-1, m)
    D = np.asarray(D, dtype=float).reshape(1, m)
    if N == 0:
        return np.zeros(0)
    R = observability_rows(A, C, N) if rows is None else rows[:N]
    with np.errstate(over="ignore", invalid="ignore"):
        H = np.vstack([D, R[:N - 1] @ B])  # (N, m) Markov parameters per input
    nfft = 1 << int(2 * N - 1).bit_length()
    spec = np.sum(np.fft.rfft(H, nfft, axis=0) * np.fft.rfft(U, nfft, axis=0), axis=1)
    return np.fft.irfft(spec, nfft)[:N]


def _zoh_continuous_eig(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``(Ac, Bc)`` with ``expm(Ac dt) = A`` and ``Ac^-1 (A - I) Bc = B`` (zero-order hold), by A's eigenvectors.

    ``Ac = V log(L) V^-1 / dt`` (principal logarithm of each eigenvalue) and, since ``Ac`` and ``A``
    commute, ``Bc = (A - I)^-1 Ac B``: numpy only (``scipy.linalg`` is 0.3 s CPU of the command's
    imports). None (the caller takes ``scipy.linalg.logm`` of the augmented matrix) when ``A`` is
    far from diagonalizable (eigenvector condition number > 1e8: repeated poles), has a pole at
    ``z = 1`` (an integrator: ``A - I`` singular) or the result is not real to 1e-8.
    tests/test_ident_fast.py compares the two.
    """
    n = A.shape[0]
    ev, V = np.linalg.eig(A)
    if np.any(np.abs(ev - 1.0) < 1e-9) or np.linalg.cond(V) > 1e8:
        return None
    Ac = (V * np.log(ev.astype(complex))) @ np.linalg.inv(V) / dt
    if np.max(np.abs(Ac.imag)) > 1e-8 * (1.0 + np.max(np.abs(Ac.real))):
        return None
    Ac = Ac.real
    Bc = np.linalg.solve(A - np.eye(n), Ac @ B)
    return Ac, Bc


class IdentError(ValueError):
    """Identification refused (too few samples, non-finite data, no real continuous equivalent, ...)."""


def delay_input(u: np.ndarray, delay_samples: float) -> np.ndarray:
    """``u`` delayed by ``delay_samples`` (>= 0, may be fractional); the first samples repeat ``u[0]``.

    Parameters
    ----------
    u : ndarray, shape (N,) or (N, m)
    delay_samples : float

    Returns
    -------
    ndarray, same shape as ``u``
    """
    u = np.asarray(u, dtype=float)
    if delay_samples < 0.0 or not math.isfinite(delay_samples):
        raise IdentError(f"delay must be finite and >= 0 samples, got {delay_samples!r}")
    d = int(math.floor(delay_samples + 1e-9))
    a = float(delay_samples - d)
    if a < 1e-9:
        a = 0.0

    def shift(x, k):
        if k == 0:
            return x
        return np.concatenate([np.repeat(x[:1], k, axis=0), x[:-k]], axis=0) if k < len(x) \
            else np.repeat(x[:1], len(x), axis=0)

    out = shift(u, d)
    if a:
        out = (1.0 - a) * out + a * shift(u, d + 1)
    return out


@dataclass
class DiscreteModel:
    """Identified model (see the module doc); SISO or MIMO, matrices as 2-D arrays.

    Attributes
    ----------
    A, B, C, D, K : ndarray
        Innovation form, ``n x n``, ``n x m``, ``l x n``, ``l x m``, ``n x l``.
    dt : float
        Sample period, s.
    delay : float
        Input delay, s.
    method : str
        ``"pbsid"``, ``"arx"``, ``"n4sid"``.
    info : dict
        Method-specific diagnostics (singular values, window, ...).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    K: np.ndarray
    dt: float
    delay: float = 0.0
    method: str = ""
    info: dict = field(default_factory=dict)

    @property
    def order(self) -> int:
        return int(self.A.shape[0])

    @property
    def delay_samples(self) -> float:
        return self.delay / self.dt

    def poles(self) -> np.ndarray:
        """Discrete poles (eigenvalues of A)."""
        return np.linalg.eigvals(self.A)

    def continuous_poles(self) -> np.ndarray:
        """``log(z) / dt``, rad/s (the poles of the zero-order-hold equivalent)."""
        return np.log(self.poles().astype(complex)) / self.dt

    def freqresp(self, w: np.ndarray) -> np.ndarray:
        """``G(e^{j w dt}) e^{-j w delay}`` at angular frequencies ``w`` (rad/s), SISO: shape (len(w),)."""
        w = np.atleast_1d(np.asarray(w, dtype=float))
        n = self.order
        out = np.empty(w.size, dtype=complex)
        I = np.eye(n)
        for i, wi in enumerate(w):
            z = np.exp(1j * wi * self.dt)
            out[i] = (self.C @ np.linalg.solve(z * I - self.A, self.B) + self.D)[0, 0] \
                * np.exp(-1j * wi * self.delay)
        return out

    def dc_gain(self) -> float:
        """``G(1)``, SISO (rate per unit input at steady state)."""
        n = self.order
        return float((self.C @ np.linalg.solve(np.eye(n) - self.A, self.B) + self.D)[0, 0])

    def simulate(self, u: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
        """Output simulated from the input alone (``e = 0``), SISO.

        With ``y`` the initial state is fitted by least squares to ``y`` (the usual practice
        of a validation fit with an unknown initial condition); else it is zero.
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        ud = delay_input(u, self.delay_samples)
        N = u.size
        O = observability_rows(self.A, self.C[:1], N)
        ys = ss_response(self.A, self.B[:, :1], self.C[:1], self.D[:1, :1], ud, rows=O)
        if y is None:
            return ys
        # free response O x0, rows C A^k (k = 0..N-1)
        x0, *_ = np.linalg.lstsq(O, np.asarray(y, dtype=float).reshape(-1) - ys, rcond=None)
        return ys + O @ x0

    def is_stable(self) -> bool:
        """All discrete poles strictly inside the unit circle."""
        return bool(np.all(np.abs(self.poles()) < 1.0))

    def predict(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        """One-step-ahead prediction of the innovation form (the residuals are ``y - predict``), SISO."""
        u = np.asarray(u, dtype=float).reshape(-1)
        y = np.asarray(y, dtype=float).reshape(-1)
        ud = delay_input(u, self.delay_samples)
        At = self.A - self.K[:, :1] @ self.C[:1]
        Bt = self.B[:, :1] - self.K[:, :1] @ self.D[:1, :1]
        # x+ = At x + Bt u~ + K y, y^ = C x + D u~: one system with the two inputs
        return ss_response(At, np.hstack([Bt, self.K[:, :1]]), self.C[:1],
                           np.array([[float(self.D[0, 0]), 0.0]]), np.column_stack([ud, y]))

    def to_continuous(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Continuous ``(Ac, Bc, C, D)`` whose zero-order-hold discretization at ``dt`` is ``(A, B)``.

        The inverse of ``expm([[Ac, Bc], [0, 0]] dt) = [[A, B], [0, I]]`` by the matrix
        logarithm (as ``offboard.vehicles.airframe`` reads a discrete plant).

        Raises
        ------
        IdentError
            A pole at 0 or on the negative real axis (no real continuous equivalent).
        """
        A, B = self.A, self.B
        n, m = B.shape
        ev = np.linalg.eigvals(A)
        if np.any(np.abs(ev) < 1e-12) or np.any((np.abs(ev.imag) < 1e-12) & (ev.real <= 0.0)):
            raise IdentError(f"{self.method} model has a discrete pole at 0 or on the negative real axis "
                             f"({', '.join(f'{p:.4g}' for p in ev)}): no continuous zero-order-hold equivalent; "
                             "try a lower order")
        fast = _zoh_continuous_eig(A, B, self.dt)
        if fast is not None:
            Ac, Bc = fast
        else:
            import scipy.linalg

            M = np.zeros((n + m, n + m))
            M[:n, :n], M[:n, n:], M[n:, n:] = A, B, np.eye(m)
            L = np.asarray(scipy.linalg.logm(M)) / self.dt
            if np.iscomplexobj(L):
                if np.max(np.abs(L.imag)) > 1e-8 * (1.0 + np.max(np.abs(L.real))):
                    raise IdentError(f"{self.method} model has no real continuous equivalent")
                L = L.real
            Ac, Bc = L[:n, :n], L[:n, n:]
        return Ac, Bc, self.C.copy(), self.D.copy()

    def continuous_tf(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` of the continuous equivalent, descending powers of s, ``den[0] = 1`` (SISO)."""
        Ac, Bc, C, D = self.to_continuous()
        den = np.real(np.poly(np.linalg.eigvals(Ac)))
        # numerator from the characteristic polynomials: num = det(sI - Ac + Bc C) - den + D den
        num = np.real(np.poly(np.linalg.eigvals(Ac - Bc @ C))) - den + float(D[0, 0]) * den
        num = num + 0.0  # (D = 0: leading coefficient 0)
        num = np.trim_zeros(np.where(np.abs(num) < 1e-12 * np.max(np.abs(num)), 0.0, num), "f")
        return num, den


def fold_far_zeros(num: np.ndarray, den: np.ndarray, w_max: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Fold the zeros of ``num(s)/den(s)`` beyond ``w_max`` (rad/s) into a delay; DC gain kept.

    The zero-order-hold equivalent of a discrete model with a fractional delay has a zero far
    beyond the Nyquist frequency ``pi / dt``, and a delay the delay scan missed becomes a
    right-half-plane zero well above the poles (PX4 SITL yaw: +376 rad/s with poles 1.9 and 44).
    A right-half-plane one makes the first Markov parameter negative (the airframe loader refuses
    the plant). To first order in ``s / z``,
    ``1 - s/z = e^{-s/z}``, so each far zero z becomes ``-Re(1/z)`` s of delay (negative for a
    left-half-plane zero, a lead) and leaves the numerator.

    Returns
    -------
    num, den : ndarray
        Descending powers of s; ``num(0)`` unchanged.
    extra_delay : float
        s, to add to the input delay.
    """
    num = np.trim_zeros(np.asarray(num, dtype=float), "f")
    den = np.asarray(den, dtype=float)
    if num.size <= 1:
        return num, den, 0.0
    z = np.roots(num)
    far = np.abs(z) > w_max
    if not far.any():
        return num, den, 0.0
    extra = float(np.sum(np.real(1.0 / z[far])))
    near = np.real(np.poly(z[~far])) if (~far).any() else np.array([1.0])
    g0 = num[-1]
    out = near * (g0 / near[-1])
    return out, den, extra
