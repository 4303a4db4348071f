"""Outer (attitude) loops of the hierarchical controller, ``(R, w, R_d, w_d, dw_d) -> w_v, dw_v``.

Two attitude stabilizers ``gamma_R(R_e)`` plug into the same outer loop (2.23)::

    R_e   = R_d^T R                                           (2.21a)
    w_v   = gamma_R(R_e) + R_e^T w_d                          (2.23a)
    dw_v  = gamma_R' - S(gamma_R - w_e) R_e^T w_d + R_e^T dw_d (2.23b), (A.11b)

with ``gamma_R - w_e = w - R_e^T w_d`` (3.40) and ``R_e' = R_e S(w - R_e^T w_d)`` (A.7), so
``dw_v`` is the exact time derivative of ``w_v`` along the measured motion:

- :class:`HierarchicalOuterLoop`: ``gamma_R = -S^-1(skew(K_r R_e))`` (Proposition 2.2) and
  its analytic derivative (2.30).
- :class:`GeodesicOuterLoop`: the body-frame geodesic law (4.20)-(4.24) with the variable
  gain ``k(Psi)`` (4.21), or the classic constant ``k`` of (4.13) (chapter 5).

Gain helpers: :func:`check_prop22` (conditions of Proposition 2.2), :func:`kbar_to_kr` and
:func:`kr_to_kbar` (linearized gains, sections 3.1.2 and 3.2.2), :func:`geodesic_gain`.

Checked against finite differences (tests/test_outer_loop.py): (2.30) is right as printed,
with ``gamma_R - w_e = w - R_e^T w_d``; (4.23) is printed with ``k`` and ``k'`` swapped and
(4.24b) prints ``Psi' = sin(theta)/2 = r_e'^T e1``, which is neither ``dPsi/dtheta`` times
``theta'`` nor the right sign and factor: ``Psi' = -1/2 a^T R_e' a`` (DESIGN.md, known
misprints); the corrected forms are used.

Hot path: both loops are written in plain float arithmetic (no small numpy calls) in their
``evaluate``, which takes and returns Python floats only (for a caller that chains the stages
itself, :class:`offboard.flight.controller.FlightController`); ``__call__`` reads ``ndarray``
inputs with ``tolist()`` and builds the five output arrays as views of one (7, 3) array made
by a single ``np.fromiter`` (rows ``w_v``, ``dw_v``, ``R_e`` (3 rows), ``gamma``,
``gamma_dot``).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .so3 import rt_mul_flat

__all__ = [
    "OuterLoopOutput",
    "HierarchicalOuterLoop",
    "GeodesicOuterLoop",
    "Prop22Check",
    "Prop22Warning",
    "check_prop22",
    "kbar_to_kr",
    "kr_to_kbar",
    "KBAR_TO_KR",
    "geodesic_psi",
    "geodesic_gain",
    "geodesic_gain_slope",
]


class OuterLoopOutput(NamedTuple):
    """Outer-loop output, all in body-frame components.

    The loops return new arrays on every call: the five fields are views of the rows of one
    (7, 3) array (writable, disjoint).

    Attributes
    ----------
    w_v : ndarray, shape (3,)
        Virtual angular velocity command (2.23a), rad/s.
    dw_v : ndarray, shape (3,)
        Its time derivative (2.23b), rad/s^2.
    R_e : ndarray, shape (3, 3)
        Attitude error ``R_d^T R`` (2.21a).
    gamma : ndarray, shape (3,)
        Attitude stabilizer ``gamma_R(R_e)``, rad/s.
    gamma_dot : ndarray, shape (3,)
        Its time derivative, rad/s^2.
    """

    w_v: np.ndarray
    dw_v: np.ndarray
    R_e: np.ndarray
    gamma: np.ndarray
    gamma_dot: np.ndarray


_ndarray = np.ndarray
_fromiter = np.fromiter
_tuple_new = tuple.__new__  # builds an OuterLoopOutput without its Python-level __new__


def _rows(R) -> list[list[float]]:
    """A 3x3 matrix that is not exactly an ``ndarray`` (nested sequences) as Python floats.

    The hot path reads an ``ndarray`` with ``R.tolist()`` and calls this for anything else.
    """
    if isinstance(R, _ndarray):  # a subclass
        return np.asarray(R, dtype=float).tolist()
    (a, b, c), (d, e, f), (g, h, i) = R
    return [[float(a), float(b), float(c)], [float(d), float(e), float(f)],
            [float(g), float(h), float(i)]]



def _flat(R) -> tuple:
    """A 3x3 matrix (``ndarray`` or nested sequences) as 9 Python floats, row by row."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist() if type(R) is _ndarray else _rows(R)
    return (a, b, c, d, e, f, g, h, i)


def _floats3(w) -> list:
    return w.tolist() if type(w) is _ndarray else _vec(w)


def _vec(w) -> list[float]:
    """A 3-vector that is not exactly an ``ndarray`` as Python floats (see :func:`_rows`)."""
    x, y, z = w
    return [float(x), float(y), float(z)]


# --------------------------------------------------------------------------- gains
KBAR_TO_KR = np.array(((-1.0, 1.0, 1.0), (1.0, -1.0, 1.0), (1.0, 1.0, -1.0)))
"""``M`` of section 3.2.2: ``K_r = M K_bar`` (diagonal gains); ``M^-1 = (1 1^T - I) / 2``."""


def _as_gain_matrix(K, name: str) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape == (3,):
        return np.diag(K)
    if K.shape == (3, 3):
        return K.copy()
    raise ValueError(f"{name} must have shape (3,) (diagonal) or (3, 3), got {K.shape}")


def kbar_to_kr(K_bar) -> np.ndarray:
    """Nonlinear gain ``K_r`` from the linearized outer-loop gain ``K_bar`` (section 3.2.2).

    For diagonal gains ``K_r = M K_bar`` with ``M = [[-1, 1, 1], [1, -1, 1], [1, 1, -1]]``;
    a (3, 3) ``K_bar`` maps to ``K_r = tr(K_bar) I - 2 K_bar``, the inverse of
    ``K_bar = (tr(K_r) I - K_r) / 2`` (3.28b). Table 6.3 ``(10, 10, 3)`` gives Table 6.4
    ``(3, 3, 17)``.

    Parameters
    ----------
    K_bar : array_like, shape (3,) or (3, 3)
        Linearized gain, rad/s per rad (1/s).

    Returns
    -------
    ndarray, same shape as ``K_bar``.
    """
    Kb = np.asarray(K_bar, dtype=float)
    if Kb.shape == (3,):
        return KBAR_TO_KR @ Kb
    Kb = _as_gain_matrix(Kb, "K_bar")
    return np.trace(Kb) * np.eye(3) - 2.0 * Kb


def kr_to_kbar(K_r) -> np.ndarray:
    """Linearized gain ``K_bar = (tr(K_r) I - K_r) / 2`` of Eq. (3.28b) (section 3.1.2).

    For diagonal ``K_r``: ``K_bar_i = (tr K_r - K_r,i) / 2 = (K_r,j + K_r,k) / 2``, so that
    ``gamma_R(expm(S(theta_e))) ~ -K_bar theta_e`` (3.28c). Inverse of :func:`kbar_to_kr`.

    Parameters
    ----------
    K_r : array_like, shape (3,) or (3, 3)

    Returns
    -------
    ndarray, same shape as ``K_r``.
    """
    Kr = np.asarray(K_r, dtype=float)
    if Kr.shape == (3,):
        return 0.5 * (Kr.sum() - Kr)
    Kr = _as_gain_matrix(Kr, "K_r")
    return 0.5 * (np.trace(Kr) * np.eye(3) - Kr)


class Prop22Warning(UserWarning):
    """A gain that Proposition 2.2 does not cover but that is still stabilizing locally."""


@dataclass
class Prop22Check:
    """Result of :func:`check_prop22`.

    Attributes
    ----------
    errors : list of str
        Strict violations (not finite, not symmetric, ``tr(K_r) I - K_r`` not positive definite).
    warnings : list of str
        Conditions of Proposition 2.2 that are not met but do not break local stability
        (eigenvalues not distinct, as Table 6.4's ``(3, 3, 17)``).
    eigenvalues : ndarray, shape (3,)
        Eigenvalues of the symmetric part of ``K_r``, ascending.
    K_bar_eigenvalues : ndarray, shape (3,)
        Eigenvalues of ``(tr(K_r) I - K_r) / 2``, the local convergence rates (1/s).
    """

    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    eigenvalues: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    K_bar_eigenvalues: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))

    @property
    def ok(self) -> bool:
        """True when there is no strict violation."""
        return not self.errors


def check_prop22(K_r, *, rtol: float = 1e-9, distinct_rtol: float = 1e-6) -> Prop22Check:
    """Check ``K_r`` against Proposition 2.2.

    The proposition asks for ``K_r`` symmetric with distinct eigenvalues and
    ``tr(K_r) I - K_r`` positive definite. The first and last are needed for ``R_e = I`` to
    be a stable equilibrium of ``R_e' = R_e S(gamma_R)`` (the linearization (3.28) has rates
    ``eig((tr K_r I - K_r)/2)``) and are reported as errors; distinct eigenvalues only make
    the other equilibria (half turns) isolated saddles, so equal eigenvalues (Table 6.4,
    ``(3, 3, 17)``) are reported as a warning.

    Parameters
    ----------
    K_r : array_like, shape (3,) or (3, 3)
        Diagonal or full gain, 1/s.
    rtol : float
        Relative tolerance for symmetry and for positive definiteness.
    distinct_rtol : float
        Two eigenvalues closer than ``distinct_rtol * max|eig|`` count as equal.

    Returns
    -------
    Prop22Check
    """
    res = Prop22Check()
    try:
        K = _as_gain_matrix(K_r, "K_r")
    except ValueError as exc:
        res.errors.append(str(exc))
        return res
    if not np.all(np.isfinite(K)):
        res.errors.append("K_r has non-finite entries")
        return res
    scale = max(1.0, float(np.max(np.abs(K))))
    asym = float(np.max(np.abs(K - K.T)))
    if asym > rtol * scale:
        res.errors.append(f"K_r is not symmetric (max |K_r - K_r^T| = {asym:.3g})")
    Ks = 0.5 * (K + K.T)
    eig = np.linalg.eigvalsh(Ks)
    res.eigenvalues = eig
    kbar = np.linalg.eigvalsh(0.5 * (np.trace(Ks) * np.eye(3) - Ks))
    res.K_bar_eigenvalues = kbar
    if kbar[0] <= rtol * scale:
        res.errors.append(
            "tr(K_r) I - K_r is not positive definite "
            f"(eigenvalues of (tr(K_r) I - K_r)/2: {np.array2string(kbar, precision=4)})"
        )
    gap = float(np.min(np.diff(eig)))
    if gap <= distinct_rtol * max(float(np.max(np.abs(eig))), 1e-300):
        res.warnings.append(
            "K_r eigenvalues are not distinct "
            f"({np.array2string(eig, precision=4)}): Proposition 2.2 assumes distinct "
            "eigenvalues (the half-turn equilibria are then not isolated); R_e = I is "
            "still locally exponentially stable"
        )
    return res


# ------------------------------------------------------------------ hierarchical
class _OuterLoop:
    """What the outer loops share: the law on arrays (:meth:`__call__`) is the subclass's
    :meth:`evaluate` on Python floats, read back into an :class:`OuterLoopOutput`."""

    def evaluate(self, R, w, R_d, w_d, dw_d) -> tuple:  # pragma: no cover - abstract
        """:meth:`__call__` on Python floats: the same law, the same numbers, no array.

        Parameters
        ----------
        R, R_d : sequence of 9 floats
            Attitude and desired attitude, row by row.
        w, w_d, dw_d : sequence of 3 floats
            Measured and desired body rate (rad/s), derivative of the desired rate (rad/s^2).

        Returns
        -------
        tuple of 21 floats
            ``w_v`` (3), ``dw_v`` (3), ``R_e`` row by row (9), ``gamma`` (3), ``gamma_dot`` (3):
            the rows of :meth:`__call__`'s (7, 3) array.
        """
        raise NotImplementedError

    def __call__(self, R, w, R_d, w_d, dw_d) -> OuterLoopOutput:
        """Evaluate the law (the equations of the class docstring).

        Parameters
        ----------
        R : ndarray, shape (3, 3)
            Attitude (body -> world).
        w : ndarray, shape (3,)
            Measured body rate, rad/s.
        R_d : ndarray, shape (3, 3)
            Desired attitude (unfiltered, DESIGN.md).
        w_d, dw_d : ndarray, shape (3,)
            Desired body rate (rad/s) and its derivative (rad/s^2), e.g. from the command
            filter; zeros for "no feedforward".

        Returns
        -------
        OuterLoopOutput
        """
        # ndarray inputs read with tolist() (hot path), other sequences with float()
        A = _fromiter(self.evaluate(_flat(R), _floats3(w), _flat(R_d), _floats3(w_d), _floats3(dw_d)),
                      float, 21).reshape(7, 3)
        return _tuple_new(OuterLoopOutput, (A[0], A[1], A[2:5], A[5], A[6]))


class HierarchicalOuterLoop(_OuterLoop):
    """Hierarchical outer loop, Eq. (2.23) with ``gamma_R`` of Proposition 2.2 and (2.30).

    Called as ``loop(R, w, R_d, w_d, dw_d)``: (2.21a), (2.23a), (2.30), (2.23b).

    ``gamma_R(R_e) = -S^-1(skew(K_r R_e))`` and its analytic derivative (2.30)::

        gamma_R' = -1/2 (tr(R_e^T K_r) I - R_e^T K_r) (gamma_R - w_e),
        gamma_R - w_e = w - R_e^T w_d                                   (3.40)

    (2.30) is correct as printed; it follows from (2.25)-(2.29) with the identity
    ``A^T S(x) + S(x) A = S((tr(A) I - A) x)``, ``A = R_e^T K_r``, and agrees with finite
    differences.

    Parameters
    ----------
    K_r : array_like, shape (3,) or (3, 3)
        Gain (1/s), diagonal or full symmetric. Thesis Table 6.4: ``(3, 3, 17)``;
        ``kbar_to_kr`` converts linearized gains (Table 6.3).

    Raises
    ------
    ValueError
        If ``K_r`` violates Proposition 2.2 strictly (see :func:`check_prop22`); equal
        eigenvalues only emit a :class:`Prop22Warning`.
    """

    def __init__(self, K_r) -> None:
        chk = check_prop22(K_r)
        if chk.errors:
            raise ValueError("K_r violates Proposition 2.2: " + "; ".join(chk.errors))
        for msg in chk.warnings:
            warnings.warn(msg, Prop22Warning, stacklevel=2)
        K = _as_gain_matrix(K_r, "K_r")
        K = 0.5 * (K + K.T)
        self.K_r = K
        self.K_bar = kr_to_kbar(K)
        self.check = chk
        self._K = tuple(float(v) for v in K.ravel())
        # hot path: a diagonal K_r (Table 6.4) skips the zero products of R_e^T K_r
        diagonal = not np.any(K - np.diag(np.diag(K)))
        self._K_diag = tuple(float(v) for v in np.diag(K)) if diagonal else None

    def evaluate(self, R, w, R_d, w_d, dw_d) -> tuple:
        """:meth:`_OuterLoop.evaluate`: the hierarchical law on Python floats."""
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = rt_mul_flat(R_d, R)  # R_e = R_d^T R (2.21a)
        wx, wy, wz = w
        ax, ay, az = w_d
        bx, by, bz = dw_d
        # A = R_e^T K_r = (K_r R_e)^T for symmetric K_r
        if self._K_diag is not None:
            # diagonal K_r: A_ij = (R_e)_ji k_j, the general form without its zero products
            k0, k1, k2 = self._K_diag
            A00, A01, A02 = e00 * k0, e10 * k1, e20 * k2
            A10, A11, A12 = e01 * k0, e11 * k1, e21 * k2
            A20, A21, A22 = e02 * k0, e12 * k1, e22 * k2
        else:
            k00, k01, k02, k10, k11, k12, k20, k21, k22 = self._K
            A00 = e00 * k00 + e10 * k10 + e20 * k20
            A01 = e00 * k01 + e10 * k11 + e20 * k21
            A02 = e00 * k02 + e10 * k12 + e20 * k22
            A10 = e01 * k00 + e11 * k10 + e21 * k20
            A11 = e01 * k01 + e11 * k11 + e21 * k21
            A12 = e01 * k02 + e11 * k12 + e21 * k22
            A20 = e02 * k00 + e12 * k10 + e22 * k20
            A21 = e02 * k01 + e12 * k11 + e22 * k21
            A22 = e02 * k02 + e12 * k12 + e22 * k22
        # gamma_R = -S^-1(skew(K_r R_e)) = S^-1(skew(A))  (Prop. 2.2)
        gx = 0.5 * (A21 - A12)
        gy = 0.5 * (A02 - A20)
        gz = 0.5 * (A10 - A01)
        # q = R_e^T w_d, u = gamma_R - w_e = w - R_e^T w_d (3.40)
        qx = e00 * ax + e10 * ay + e20 * az
        qy = e01 * ax + e11 * ay + e21 * az
        qz = e02 * ax + e12 * ay + e22 * az
        ux, uy, uz = wx - qx, wy - qy, wz - qz
        # gamma_R' = -1/2 (tr(A) I - A) u (2.30)
        tr = A00 + A11 + A22
        hx = -0.5 * (tr * ux - (A00 * ux + A01 * uy + A02 * uz))
        hy = -0.5 * (tr * uy - (A10 * ux + A11 * uy + A12 * uz))
        hz = -0.5 * (tr * uz - (A20 * ux + A21 * uy + A22 * uz))
        # dw_v = gamma_R' - S(u) q + R_e^T dw_d (2.23b)
        dvx = hx - (uy * qz - uz * qy) + (e00 * bx + e10 * by + e20 * bz)
        dvy = hy - (uz * qx - ux * qz) + (e01 * bx + e11 * by + e21 * bz)
        dvz = hz - (ux * qy - uy * qx) + (e02 * bx + e12 * by + e22 * bz)
        return (
            gx + qx, gy + qy, gz + qz,  # w_v
            dvx, dvy, dvz,  # dw_v
            e00, e01, e02, e10, e11, e12, e20, e21, e22,  # R_e
            gx, gy, gz,  # gamma
            hx, hy, hz,  # gamma_dot
        )


# ---------------------------------------------------------------------- geodesic
def geodesic_psi(theta):
    """``Psi = (1 - cos(theta)) / 2`` (4.22a) of the reduced-attitude angle ``theta`` (rad)."""
    return 0.5 * (1.0 - np.cos(theta))


def geodesic_gain(psi, k_max: float, k_min: float, n: float = 4):
    """Variable gain ``k(Psi) = k_max (1 - Psi)^n + k_min Psi^n`` (4.21).

    ``n`` is not given in the thesis; ``n = 4`` (the default, DESIGN.md) matches Figure 5.5
    (``k`` near ``k_min`` from about 110 to 180 deg; ``n = 2`` does not). For ``k`` against the
    angle ``theta`` use ``geodesic_gain(geodesic_psi(theta), ...)``.

    ``k_min`` is not the minimum of (4.21), as the thesis calls it: for ``n > 1`` ``k`` dips
    below it, to ``k_max k_min / (k_max^(1/(n-1)) + k_min^(1/(n-1)))^(n-1)`` at
    ``(1 - Psi) / Psi = (k_min / k_max)^(1/(n-1))`` (0.0056 at 130 deg for ``(1, 0.01, 4)``),
    and rises back to ``k_min`` at 180 deg. It stays positive, which is what (4.13) needs.

    Parameters
    ----------
    psi : float or ndarray
        ``Psi`` in ``[0, 1]``.
    k_max, k_min : float
        Gain at ``theta = 0`` and at ``theta = pi``.
    n : float
        Exponent (>= 1).
    """
    psi = np.clip(psi, 0.0, 1.0)
    return k_max * (1.0 - psi) ** n + k_min * psi**n


def geodesic_gain_slope(psi, k_max: float, k_min: float, n: float = 4):
    """``dk/dPsi = n (k_min Psi^(n-1) - k_max (1 - Psi)^(n-1))``, the bracket of (4.24a)."""
    psi = np.clip(psi, 0.0, 1.0)
    return n * (k_min * psi ** (n - 1) - k_max * (1.0 - psi) ** (n - 1))


class GeodesicOuterLoop(_OuterLoop):
    """Geodesic outer loop, Eqs. (4.20)-(4.24) inside the hierarchical loop (2.23).

    Called as ``loop(R, w, R_d, w_d, dw_d)``: (2.21a), (4.20)-(4.24) and (2.23).

    ::

        S(gamma)  = k2 (R_e^T P - P R_e) + k(Psi) Q (R_e^T - R_e) Q              (4.20)
        k(Psi)    = k_max (1 - Psi)^n + k_min Psi^n,  Psi = (1 - a^T R_e a)/2   (4.21)-(4.22)
        S(gamma') = k2 (R_e'^T P - P R_e') + k Q (R_e'^T - R_e') Q
                    + k' Q (R_e^T - R_e) Q                                     (4.23), corrected
        k'        = n (k_min Psi^(n-1) - k_max (1 - Psi)^(n-1)) Psi'           (4.24a)
        Psi'      = -1/2 a^T R_e' a,  R_e' = R_e S(w - R_e^T w_d)    (4.24b) corrected, (A.7)

    with ``P = a a^T`` for the reduced-attitude unit axis ``a`` (thrust axis ``e3`` for a
    multirotor, (5.9) corrected to ``e3 e3^T``) and ``Q = I - P``. Misprints corrected
    (DESIGN.md): (4.23) prints ``k`` and ``k'`` swapped, and (4.24b) prints
    ``Psi' = sin(theta)/2``. In closed form, with ``c = R_e^T a`` and
    ``v = S^-1(skew(R_e))``: ``gamma = k2 a x c - 2 k (a . v) a`` (``Q S(v) Q = (a . v) S(a)``).
    The reduced attitude ``r_e = R_e a`` then obeys ``r_e' = k2 (a - (a . r_e) r_e)`` (4.16e):
    it moves to ``a`` along a great circle whatever ``k``.

    The feedforward is ``w_v = gamma + mask * (R_e^T w_d)`` (2.23a) and ``dw_v`` its exact
    derivative ``gamma' + mask * (-S(w - R_e^T w_d) R_e^T w_d + R_e^T dw_d)`` (2.23b);
    section 6.2.4 uses ``mask = (1, 1, 0)`` on the UAV (no yaw feedforward).

    Parameters
    ----------
    k2 : float
        Reduced-attitude gain, 1/s (thesis (5.8): 2, (6.4): 5).
    k_max, k_min : float
        Bounds of the full-attitude gain ``k(Psi)``, 1/s ((5.8): 1, 0.01; (6.4): 3, 0.01).
    n : float, optional
        Exponent of (4.21), default 4 (DESIGN.md).
    axis : array_like, shape (3,), optional
        Reduced-attitude axis ``a`` in body axes (normalized), default ``e3``.
    feedforward_mask : array_like, shape (3,), optional
        Per-axis weight of the feedforward ``R_e^T w_d``, default ``(1, 1, 1)``.
    variable_k : bool, optional
        ``True`` (default): ``k = k(Psi)`` of (4.21). ``False``: the classic constant
        ``k = k_max`` of (4.13) (chapter 5's comparison), ``k' = 0``.
    """

    def __init__(
        self,
        k2: float,
        k_max: float,
        k_min: float,
        n: float = 4,
        axis=(0.0, 0.0, 1.0),
        feedforward_mask=(1.0, 1.0, 1.0),
        variable_k: bool = True,
    ) -> None:
        k2, k_max, k_min, n = float(k2), float(k_max), float(k_min), float(n)
        if not (k2 > 0.0 and math.isfinite(k2)):
            raise ValueError(f"k2 must be positive and finite, got {k2}")
        if not (k_max > 0.0 and math.isfinite(k_max)):
            raise ValueError(f"k_max must be positive and finite, got {k_max}")
        if not (k_min >= 0.0 and math.isfinite(k_min)):
            raise ValueError(f"k_min must be >= 0 and finite, got {k_min}")
        if not n >= 1.0:
            raise ValueError(f"n must be >= 1, got {n}")
        a = np.asarray(axis, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
            raise ValueError(f"axis must be a non-zero 3-vector, got {axis!r}")
        a = a / np.linalg.norm(a)
        m = np.asarray(feedforward_mask, dtype=float)
        if m.shape != (3,) or not np.all(np.isfinite(m)):
            raise ValueError(
                f"feedforward_mask must be a finite 3-vector, got {feedforward_mask!r}"
            )
        self.k2, self.k_max, self.k_min, self.n = k2, k_max, k_min, n
        self.variable_k = bool(variable_k)
        self.axis = a
        self.P = np.outer(a, a)
        self.Q = np.eye(3) - self.P
        self.feedforward_mask = m
        self._a = tuple(a.tolist())
        # hot path: a = e3 (a multirotor's thrust axis) skips the zero products of the general form
        self._e3 = self._a == (0.0, 0.0, 1.0)
        self._m = tuple(m.tolist())
        self._n_int = int(n) if n == int(n) else n
        self._n1 = self._n_int - 1

    def k(self, psi):
        """``k(Psi)`` (4.21) of this loop (``k_max`` in constant-k mode)."""
        if not self.variable_k:
            return np.full_like(np.asarray(psi, dtype=float), self.k_max)
        return geodesic_gain(psi, self.k_max, self.k_min, self.n)

    def k_of_angle(self, theta):
        """``k`` against the reduced-attitude angle ``theta`` (rad), as in Figure 5.5."""
        return self.k(geodesic_psi(theta))

    def evaluate(self, R, w, R_d, w_d, dw_d) -> tuple:
        """:meth:`_OuterLoop.evaluate`: the geodesic law on Python floats."""
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = rt_mul_flat(R_d, R)  # R_e = R_d^T R (2.21a)
        wx, wy, wz = w
        fx, fy, fz = w_d
        bx, by, bz = dw_d
        # Where a = e3 (self._e3) the formulas are those of the general a with a = (0, 0, 1)
        # substituted, i.e. without their zero products: the same numbers (up to the sign
        # of zero results) in fewer operations.
        e3 = self._e3
        ax, ay, az = self._a
        # c = R_e^T a ; cos(theta) = a^T R_e a = a . c (4.22b); Psi (4.22a)
        # a . S^-1(skew(R_e)) (the full-attitude term, Q S(v) Q = (a . v) S(a))
        if e3:
            cx, cy, cz = e20, e21, e22
            psi = 0.5 * (1.0 - cz)
            av = 0.5 * (e10 - e01)
        else:
            cx = e00 * ax + e10 * ay + e20 * az
            cy = e01 * ax + e11 * ay + e21 * az
            cz = e02 * ax + e12 * ay + e22 * az
            psi = 0.5 * (1.0 - (ax * cx + ay * cy + az * cz))
            av = 0.5 * (ax * (e21 - e12) + ay * (e02 - e20) + az * (e10 - e01))
        psi = 0.0 if psi < 0.0 else (1.0 if psi > 1.0 else psi)
        # q = R_e^T w_d, u = w - R_e^T w_d, R_e' = R_e S(u) (A.7)
        qx = e00 * fx + e10 * fy + e20 * fz
        qy = e01 * fx + e11 * fy + e21 * fz
        qz = e02 * fx + e12 * fy + e22 * fz
        ux, uy, uz = wx - qx, wy - qy, wz - qz
        # c' = R_e'^T a = -S(u) c = c x u
        px = cy * uz - cz * uy
        py = cz * ux - cx * uz
        pz = cx * uy - cy * ux
        # a . S^-1(skew(R_e S(u))) = a . (tr(R_e) u - R_e^T u) / 2
        tr = e00 + e11 + e22
        if e3:
            av_dot = 0.5 * (tr * uz - (e02 * ux + e12 * uy + e22 * uz))
        else:
            av_dot = 0.5 * (
                tr * (ax * ux + ay * uy + az * uz)
                - (
                    (e00 * ax + e01 * ay + e02 * az) * ux  # a . R_e^T u = (R_e a) . u
                    + (e10 * ax + e11 * ay + e12 * az) * uy
                    + (e20 * ax + e21 * ay + e22 * az) * uz
                )
            )
        k2 = self.k2
        if self.variable_k:
            n = self._n_int
            kmax, kmin = self.k_max, self.k_min
            om = 1.0 - psi
            k = kmax * om**n + kmin * psi**n
            # Psi' = -1/2 a^T R_e' a = -1/2 a . c' (4.24b corrected); k' (4.24a)
            psi_dot = -0.5 * pz if e3 else -0.5 * (ax * px + ay * py + az * pz)
            n1 = self._n1  # n - 1
            k_dot = n * (kmin * psi**n1 - kmax * om**n1) * psi_dot
        else:
            k = self.k_max
            k_dot = 0.0
        # gamma = k2 a x c - 2 k (a . v) a (4.20)
        # gamma' = k2 a x c' - 2 k (a . v') a - 2 k' (a . v) a (4.23 corrected)
        s = -2.0 * k * av
        t = -2.0 * (k * av_dot + k_dot * av)
        if e3:
            gx, gy, gz = -k2 * cy, k2 * cx, s
            hx, hy, hz = -k2 * py, k2 * px, t
        else:
            gx = k2 * (ay * cz - az * cy) + s * ax
            gy = k2 * (az * cx - ax * cz) + s * ay
            gz = k2 * (ax * cy - ay * cx) + s * az
            hx = k2 * (ay * pz - az * py) + t * ax
            hy = k2 * (az * px - ax * pz) + t * ay
            hz = k2 * (ax * py - ay * px) + t * az
        # feedforward (2.23a)-(2.23b), masked per body axis
        mx, my, mz = self._m
        dx = -(uy * qz - uz * qy) + (e00 * bx + e10 * by + e20 * bz)
        dy = -(uz * qx - ux * qz) + (e01 * bx + e11 * by + e21 * bz)
        dz = -(ux * qy - uy * qx) + (e02 * bx + e12 * by + e22 * bz)
        return (
            gx + mx * qx, gy + my * qy, gz + mz * qz,  # w_v
            hx + mx * dx, hy + my * dy, hz + mz * dz,  # dw_v
            e00, e01, e02, e10, e11, e12, e20, e21, e22,  # R_e
            gx, gy, gz,  # gamma
            hx, hy, hz,  # gamma_dot
        )
