"""Small continuous SISO systems in numpy: what ``offboard tune`` needs without python-control.

``import control`` costs seconds (it imports scipy.signal, scipy.stats and matplotlib.pyplot);
the tuning run only builds first-order weights, a plant in series with a rotor lag and a Pade
delay, the closed inner loop, and evaluates them on frequency grids. These classes do that with
numpy; python-control stays the reference: ``to_control()`` converts, and the tests check
every value here against python-control's (``tests/test_tuning_synthesis.py``,
``tests/test_tuning_loops.py``, ``tests/test_tuning_robustness.py``).

It lives in :mod:`offboard.control` so that :mod:`offboard.vehicles` (the airframe's plants) and
:mod:`offboard.tuning` both use it without importing each other.

* :class:`StateSpace` ``x' = A x + B u``, ``y = C x + D u`` (one input, one output).
* :class:`TransferFunction` ``num(s) / den(s)`` (coefficients highest power first, the layout
  of python-control's ``tf.num[0][0]``).
* :func:`ss` (either, or any object with ``A, B, C, D``, e.g. a ``control.StateSpace``),
  :func:`series`, :func:`pade` (python-control's ``pade`` coefficients, Golub & Van Loan).
* :func:`expm`, :func:`block_diag`: what the physics model's zero-order hold needs of
  ``scipy.linalg`` (whose import is 0.3-0.6 s of the mock FCU's start-up), tested against it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["StateSpace", "TransferFunction", "ss", "tf", "series", "pade", "freqresp", "expm", "block_diag"]


def freqresp(sys, s) -> np.ndarray:
    """Frequency response of a SISO system at complex points ``s`` (1-D complex array).

    State space (``A, B, C, D`` attributes): ``C (s I - A)^-1 B + D``, one batched
    ``numpy.linalg.solve`` over the points. Transfer function (``num``, ``den``): the ratio of
    the two polynomials (Horner). Works for this module's classes and python-control's.
    """
    s = np.asarray(s, dtype=complex).reshape(-1)
    if hasattr(sys, "A"):
        A = np.asarray(sys.A, dtype=float)
        B = np.asarray(sys.B, dtype=float).reshape(-1, 1)
        C = np.asarray(sys.C, dtype=float).reshape(1, -1)
        d = float(np.asarray(sys.D, dtype=float).ravel()[0])
        n = A.shape[0]
        if n == 0:
            return np.full(s.shape, d, dtype=complex)
        M = s[:, None, None] * np.eye(n) - A
        X = np.linalg.solve(M, np.broadcast_to(B.astype(complex), (len(s), n, 1)))
        return (C @ X)[:, 0, 0] + d
    num = np.asarray(sys.num[0][0], dtype=float)
    den = np.asarray(sys.den[0][0], dtype=float)
    return np.polyval(num, s) / np.polyval(den, s)


def _call(sys, s):
    out = freqresp(sys, s)
    return complex(out[0]) if np.ndim(s) == 0 else out.reshape(np.shape(s))


class StateSpace:
    """Continuous SISO state space (matrices as float arrays: n x n, n x 1, 1 x n, 1 x 1)."""

    ninputs = 1
    noutputs = 1

    def __init__(self, A, B, C, D):
        self.A = np.atleast_2d(np.asarray(A, dtype=float))
        n = 0 if self.A.size == 0 else self.A.shape[0]
        self.A = self.A.reshape(n, n)
        self.B = np.asarray(B, dtype=float).reshape(n, 1)
        self.C = np.asarray(C, dtype=float).reshape(1, n)
        self.D = np.asarray(D, dtype=float).reshape(1, 1)

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    def __call__(self, s):
        """Response at ``s`` (a complex scalar or array), like python-control's ``sys(s)``."""
        return _call(self, s)

    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A) if self.nstates else np.zeros(0, dtype=complex)

    def isctime(self, strict: bool = False) -> bool:
        return True

    def to_control(self):
        """The same system as a ``control.StateSpace`` (imports python-control)."""
        import control

        return control.ss(self.A, self.B, self.C, self.D)

    def __repr__(self) -> str:
        return f"StateSpace(A={self.A.tolist()}, B={self.B.tolist()}, C={self.C.tolist()}, D={self.D.tolist()})"


class TransferFunction:
    """Continuous SISO transfer function ``num(s) / den(s)``; ``num[0][0]`` as python-control."""

    ninputs = 1
    noutputs = 1

    def __init__(self, num, den):
        n = np.trim_zeros(np.atleast_1d(np.asarray(num, dtype=float)), "f")
        d = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=float)), "f")
        if d.size == 0:
            raise ValueError("the denominator of a transfer function must not be zero")
        self.num = [[n if n.size else np.zeros(1)]]
        self.den = [[d]]

    def __call__(self, s):
        return _call(self, s)

    def poles(self) -> np.ndarray:
        return np.roots(self.den[0][0])

    def zeros(self) -> np.ndarray:
        return np.roots(self.num[0][0])

    def isctime(self, strict: bool = False) -> bool:
        return True

    def to_control(self):
        """The same system as a ``control.TransferFunction`` (imports python-control)."""
        import control

        return control.tf(self.num[0][0], self.den[0][0])

    def __repr__(self) -> str:
        return f"TransferFunction({self.num[0][0].tolist()}, {self.den[0][0].tolist()})"


def tf(num, den) -> TransferFunction:
    """``num(s) / den(s)``, coefficients highest power first."""
    return TransferFunction(num, den)


def _tf2ss(num: np.ndarray, den: np.ndarray) -> StateSpace:
    """Controllable canonical realization of a proper ``num / den``."""
    num = np.trim_zeros(np.asarray(num, dtype=float), "f")
    den = np.trim_zeros(np.asarray(den, dtype=float), "f")
    n = len(den) - 1
    if len(num) > len(den):
        raise ValueError("the transfer function must be proper")
    num = np.concatenate([np.zeros(len(den) - len(num)), num]) / den[0]
    den = den / den[0]
    d = num[0]
    if n == 0:
        return StateSpace(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), [[d]])
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = (num[1:] - d * den[1:]).reshape(1, n)
    return StateSpace(A, B, C, [[d]])


def ss(sys, *args) -> StateSpace:
    """A :class:`StateSpace`: from ``(A, B, C, D)``, a transfer function or a state space.

    Any object with ``A, B, C, D`` (this module's or python-control's) or ``num, den``.
    """
    if args:
        return StateSpace(sys, *args)
    if hasattr(sys, "A"):
        if np.asarray(sys.B).shape[1:] not in ((1,), ()) or np.asarray(sys.C).shape[0] != 1:
            raise ValueError("only single-input single-output systems")
        return StateSpace(sys.A, sys.B, sys.C, sys.D)
    return _tf2ss(sys.num[0][0], sys.den[0][0])


def series(P1, P2) -> StateSpace:
    """``P2 P1`` (the output of ``P1`` drives ``P2``), states ``[x1, x2]``."""
    a, b = ss(P1), ss(P2)
    n1, n2 = a.nstates, b.nstates
    A = np.zeros((n1 + n2, n1 + n2))
    A[:n1, :n1] = a.A
    A[n1:, :n1] = b.B @ a.C
    A[n1:, n1:] = b.A
    B = np.vstack([a.B, b.B @ a.D])
    C = np.hstack([b.D @ a.C, b.C])
    D = b.D @ a.D
    return StateSpace(A, B, C, D)


def pade(T: float, n: int = 1) -> tuple[list, list]:
    """``(num, den)`` of the order-``n`` Pade approximation of ``exp(-T s)``.

    The coefficients of python-control's ``control.pade(T, n)`` (Golub & Van Loan,
    *Matrix Computations*, Alg. 11.3.1), normalized to a monic-in-``den[0]`` pair.
    """
    if n < 0:
        raise ValueError("require n >= 0")
    if T == 0:
        return [1.0], [1.0]
    num = [0.0] * (n + 1)
    num[-1] = 1.0
    cn = 1.0
    for k in range(1, n + 1):
        cn *= -T * (n - k + 1) / (n + n - k + 1) / k
        num[n - k] = cn
    den = [0.0] * (n + 1)
    den[-1] = 1.0
    cd = 1.0
    for k in range(1, n + 1):
        cd *= T * (n - k + 1) / (n + n - k + 1) / k
        den[n - k] = cd
    return [c / den[0] for c in num], [c / den[0] for c in den]


#: Pade(13) coefficients of exp (Higham 2005, Table 10.4 of "Functions of Matrices")
_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
           40840800.0, 960960.0, 16380.0, 182.0, 1.0)
#: the 1-norm up to which Pade(13) is accurate to double precision without scaling (Higham 2005)
_THETA13 = 5.371920351148152


def expm(A) -> np.ndarray:
    """Matrix exponential of a small square matrix: Pade(13) with scaling and squaring.

    The algorithm of Higham (2005), "The scaling and squaring method for the matrix exponential
    revisited" (SIAM J. Matrix Anal. Appl. 26(4)), at its highest degree only: ``A / 2^s`` with
    ``||A / 2^s||_1 <= theta_13``, ``r_13 = (V - U)^-1 (V + U)``, squared ``s`` times. It is
    what ``scipy.linalg.expm`` does for a matrix of that norm; here for the zero-order holds of
    the physics model (Eq. (2.6)) without importing scipy (tests/test_lti_expm.py: against
    ``scipy.linalg.expm`` to 1e-13 relative).

    Parameters
    ----------
    A : array_like, shape (n, n)
        Finite real matrix.

    Returns
    -------
    numpy.ndarray, shape (n, n)
        ``exp(A)``.
    """
    A = np.asarray(A, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"expm needs a square matrix, got shape {A.shape}")
    n = A.shape[0]
    if n == 0:
        return np.zeros((0, 0))
    norm = float(np.abs(A).sum(axis=0).max())
    if not np.isfinite(norm):
        raise ValueError("expm needs a finite matrix")
    s = max(0, int(np.ceil(np.log2(norm / _THETA13)))) if norm > _THETA13 else 0
    if s:
        A = A / 2.0 ** s
    b = _PADE13
    eye = np.eye(n)
    A2 = A @ A
    A4 = A2 @ A2
    A6 = A4 @ A2
    U = A @ (A6 @ (b[13] * A6 + b[11] * A4 + b[9] * A2) + b[7] * A6 + b[5] * A4 + b[3] * A2 + b[1] * eye)
    V = A6 @ (b[12] * A6 + b[10] * A4 + b[8] * A2) + b[6] * A6 + b[4] * A4 + b[2] * A2 + b[0] * eye
    R = np.linalg.solve(V - U, V + U)
    for _ in range(s):
        R = R @ R
    return R


def block_diag(*blocks) -> np.ndarray:
    """The block-diagonal matrix of 2-D ``blocks`` (as ``scipy.linalg.block_diag`` of 2-D arrays)."""
    mats = [np.atleast_2d(np.asarray(b, dtype=float)) for b in blocks]
    out = np.zeros((sum(m.shape[0] for m in mats), sum(m.shape[1] for m in mats)))
    r = c = 0
    for m in mats:
        out[r:r + m.shape[0], c:c + m.shape[1]] = m
        r, c = r + m.shape[0], c + m.shape[1]
    return out
