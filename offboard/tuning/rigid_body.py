"""Mixed-sensitivity tuning of the ideal rigid body's gains, section 3.2.1.

One axis of the linearized loop (3.74)-(3.75) (:func:`offboard.tuning.loops.rigid_body_classic`)
with the tunable vector ``rho = [K_bar_R, K_I, K_w]`` (3.76), tuned jointly against a
performance weight ``W_S`` and a control-effort weight ``W_R``::

    rho* = argmin J_S(rho) = ||W_S^-1 S(s, rho)||_inf   s.t.   J_R(rho) = ||W_R^-1 R(s, rho)||_inf <= 1

(3.77)-(3.79), with ``S`` the sensitivity ``d -> theta_e,pt`` (``1/(1+L)``) and ``R`` the control
sensitivity ``d -> tau_c``. By Proposition 3.2 the error formulation (3.81) gives the same two
functions (``tests/test_tuning_loops.py``), so the gains are those of either formulation.

The minimax is solved as the UAV tuner does (:mod:`offboard.tuning.synthesis`): epigraph form on a
log frequency grid, SLSQP over ``log(rho)``, seeded multi-start, closed-loop stability enforced.
Pure numerics: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from offboard.tuning.loops import rigid_body_classic

__all__ = ["RigidBodyTuning", "frequency_magnitudes", "tune_rigid_body_axis"]


def _weight_magnitude(W, w: np.ndarray) -> np.ndarray:
    """``|W(j w)|`` of a SISO python-control system on the grid ``w`` (rad/s)."""
    return np.abs(np.asarray(W(1j * w)).reshape(-1))


def frequency_magnitudes(J: float, rho, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``|S(j w)|``, ``|R(j w)|`` and the closed-loop spectral abscissa for gains ``rho``.

    ``S``: ``d -> theta_e,pt`` (N.B. ``|theta_e,pt / d| = |1/(1+L)|``), ``R``: ``d -> tau_c``
    (N m/rad), of :func:`rigid_body_classic` (Eq. (3.74)-(3.75)).
    """
    sys = rigid_body_classic(J, *rho)
    A, B, C, D = sys.A, sys.B, sys.C, sys.D
    n = A.shape[0]
    # C (j w I - A)^-1 B + D for every w at once
    M = 1j * w[:, None, None] * np.eye(n)[None] - A[None]
    X = np.linalg.solve(M, np.broadcast_to(B, (len(w),) + B.shape))
    H = (C[None] @ X)[:, :, 0] + D[:, 0][None]
    return np.abs(H[:, 1]), np.abs(H[:, 2]), float(np.max(np.linalg.eigvals(A).real))


@dataclass(frozen=True)
class RigidBodyTuning:
    """Result for one axis: gains ``K_bar`` (1/s), ``K_I`` (N m/rad), ``K_w`` (N m s/rad), costs."""

    K_bar: float
    K_I: float
    K_w: float
    J_S: float
    J_R: float
    spectral_abscissa: float
    starts_feasible: int


def tune_rigid_body_axis(J: float, W_S, W_R, *, bounds=((1e-2, 1e2), (1e-3, 1e3), (1e-3, 1e3)),
                         starts: int = 8, seed: int = 0, w: np.ndarray | None = None) -> RigidBodyTuning:
    """Tune ``rho = [K_bar, K_I, K_w]`` of one rigid-body axis, Eq. (3.76)-(3.79).

    Parameters
    ----------
    J : float
        Inertia about the axis, kg m^2.
    W_S, W_R : control.TransferFunction
        Bounds on ``|S|`` and ``|R|`` (e.g. ``makeweight``, ``flat_weight``).
    bounds : 3 pairs
        Lower / upper bounds of ``K_bar, K_I, K_w``.
    starts, seed : int
        Number of log-uniform random starts and their seed.
    w : ndarray, optional
        Frequency grid, rad/s (default 400 points, 1e-3..1e3).
    """
    w = np.logspace(-3, 3, 400) if w is None else np.asarray(w, dtype=float)
    inv_ws = 1.0 / _weight_magnitude(W_S, w)
    inv_wr = 1.0 / _weight_magnitude(W_R, w)
    lo = np.log([b[0] for b in bounds])
    hi = np.log([b[1] for b in bounds])

    def peaks(x):
        s, r, alpha = frequency_magnitudes(J, np.exp(x), w)
        return s * inv_ws, r * inv_wr, alpha

    # epigraph form: variables (log rho, t); minimize t s.t. t >= |W_S^-1 S|, 1 >= |W_R^-1 R|, stable
    cons = [
        {"type": "ineq", "fun": lambda z: z[3] - peaks(z[:3])[0]},
        {"type": "ineq", "fun": lambda z: 1.0 - peaks(z[:3])[1]},
        {"type": "ineq", "fun": lambda z: -peaks(z[:3])[2] - 1e-3},
    ]
    rng = np.random.default_rng(seed)
    best = None
    feasible = 0
    for _ in range(starts):
        x0 = rng.uniform(lo, hi)
        s0, _, _ = peaks(x0)
        z0 = np.append(x0, float(np.max(s0)) * 1.1)
        res = minimize(lambda z: z[3], z0, method="SLSQP", constraints=cons,
                       bounds=list(zip(lo, hi)) + [(0.0, None)], options={"maxiter": 300, "ftol": 1e-10})
        s, r, alpha = peaks(res.x[:3])
        J_S, J_R = float(np.max(s)), float(np.max(r))
        if J_R <= 1.0 + 1e-6 and alpha < 0.0:
            feasible += 1
            if best is None or J_S < best[0]:
                best = (J_S, J_R, alpha, res.x[:3])
    if best is None:
        raise ValueError("no start reached a stable loop with J_R <= 1: loosen W_R or the bounds")
    J_S, J_R, alpha, x = best
    K_bar, K_I, K_w = (float(v) for v in np.exp(x))
    return RigidBodyTuning(K_bar, K_I, K_w, J_S, J_R, alpha, feasible)
