"""An excitation experiment in process: the project's physics under PX4's rate controller.

The vehicle is :class:`offboard.vehicles.multirotor.Multirotor` (the one physics model, also
the mock FCU's), the rate loop :class:`offboard.control.inner_loop.RatePID` with the
airframe's PX4 gains (the mock's and PX4's loop, eq. (2.36)), the excitation added to a zero
rate setpoint on each axis, the collective held at hover. What is recorded is what a flight log
holds: the commanded normalized torque (the rate controller's output, before allocation and
rotor lag) and the measured (noisy) body rate, one sample per control step. Deterministic for a
given seed. Used by the tests and the documentation's figures; no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from offboard.control.inner_loop import RatePID
from offboard.vehicles.airframe import Airframe
from offboard.vehicles.multirotor import Multirotor

__all__ = ["closed_loop_experiment"]


def closed_loop_experiment(airframe: Airframe, excitation: np.ndarray, rate_hz: float = 250.0, *,
                           seed: int = 0, noise: bool = True, torque_disturbance: float = 0.0,
                           disturbance_tau: float = 0.5) -> dict:
    """Fly ``excitation`` (rad/s on the rate setpoint) with the rate loop closed; record u, y.

    Parameters
    ----------
    airframe : Airframe
    excitation : ndarray, shape (N, 3)
        Rate setpoint per control step, rad/s (roll, pitch, yaw).
    rate_hz : float
        Control rate, Hz (a whole number of 1 ms physics steps per period).
    seed : int
        Seed of the sensor noise and of the disturbance.
    noise : bool
        Gaussian sensor noise of ``airframe.noise`` on the measured rate.
    torque_disturbance : float
        Standard deviation of a first-order low-pass (time constant ``disturbance_tau``, s)
        torque disturbance added to the plant input (normalized torque; NOT recorded), as a
        gusty environment gives.

    Returns
    -------
    dict
        ``t`` (s), ``u`` (N, 3) commanded normalized torque, ``y`` (N, 3) measured rate (rad/s),
        ``r`` (N, 3) the excitation, ``w_true`` (N, 3) the true rate, ``dt``.
    """
    exc = np.asarray(excitation, dtype=float)
    if exc.ndim != 2 or exc.shape[1] != 3:
        raise ValueError(f"excitation must be N x 3 (roll, pitch, yaw), got shape {exc.shape}")
    dt = 1.0 / rate_hz
    veh = Multirotor(airframe, seed=seed, noise=noise)
    veh.reset(p=(0.0, 0.0, -1.0e4))
    pid = RatePID.from_gains(airframe.rate_gains(), dt)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    phi = math.exp(-dt / disturbance_tau)
    dist = np.zeros(3)
    thrust = airframe.hover_thrust_norm
    N = exc.shape[0]
    U = np.empty((N, 3))
    Y = np.empty((N, 3))
    W = np.empty((N, 3))
    for k in range(N):
        m = veh.measurement_floats()
        w = m[2]
        tq = pid.update(exc[k], w)
        U[k] = tq
        Y[k] = w
        W[k] = veh.body_rate
        if torque_disturbance > 0.0:
            dist = phi * dist + torque_disturbance * math.sqrt(1.0 - phi * phi) * rng.standard_normal(3)
            tq = tq + dist
        veh.step_normalized(thrust, tq, dt)
    return {"t": np.arange(N) * dt, "u": U, "y": Y, "r": exc, "w_true": W, "dt": dt}
