"""Inner (angular-velocity) loops: the rigid-body PI-like law and the UAV 2-DOF rate PID.

Three control laws of thesis chapter 2, each a small pure class or function (numpy in,
numpy out, no I/O):

* :class:`RigidBodyInnerLoop` -- the hierarchical inner loop of the ideal rigid body,
  Eqs. (2.22a), (2.31)-(2.34) with the PI-like choice of section 3.2.1
  (``A_c = D_c = 0``, ``B_c = I``, ``C_c = K_I``), in the variants "proposed",
  "feedback_linearizing" and "saturated" of chapter 5.
* :func:`pd_like_torque` -- the non-hierarchical PD-like law (2.35) of chapter 5.
* :class:`RatePID` -- the 2-DOF PID (2.36) of the ANT-X inner loop, discretized at the
  control rate and written as the same law as PX4's multicopter rate controller
  (``src/lib/rate_control/rate_control.cpp``), with the ANT-X or the PX4 integrator.

Frames and units: body FRD, rad/s, rad/s^2, N m; ``RatePID`` works in PX4's normalized
torque (-1..1) since its gains are.
"""

from __future__ import annotations

import math
import re
from typing import Protocol

import numpy as np

from .so3 import vee_skew

__all__ = [
    "RigidBodyInnerLoop",
    "rigid_body_torque",
    "gamma_omega",
    "pd_like_torque",
    "RatePID",
    "PX4_RATE_DEFAULTS",
    "INNER_VARIANTS",
]

INNER_VARIANTS = ("proposed", "feedback_linearizing", "saturated")

#: PX4's default rate-controller parameters, from the parameter files of current PX4 main
#: (``mc_rate_control_params.yaml``, ``imu_gyro_parameters.yaml``), used by
#: :meth:`RatePID.from_px4_params` for any name the caller leaves out. Releases differ in
#: some defaults; pass the target firmware's values.
PX4_RATE_DEFAULTS: dict[str, float] = {
    "MC_ROLLRATE_P": 0.15, "MC_ROLLRATE_I": 0.2, "MC_ROLLRATE_D": 0.003,
    "MC_ROLLRATE_FF": 0.0, "MC_ROLLRATE_K": 1.0, "MC_RR_INT_LIM": 0.3,
    "MC_PITCHRATE_P": 0.15, "MC_PITCHRATE_I": 0.2, "MC_PITCHRATE_D": 0.003,
    "MC_PITCHRATE_FF": 0.0, "MC_PITCHRATE_K": 1.0, "MC_PR_INT_LIM": 0.3,
    "MC_YAWRATE_P": 0.2, "MC_YAWRATE_I": 0.1, "MC_YAWRATE_D": 0.0,
    "MC_YAWRATE_FF": 0.0, "MC_YAWRATE_K": 1.0, "MC_YR_INT_LIM": 0.3,
    "IMU_DGYRO_CUTOFF": 20.0,
}

_AXES = ("ROLL", "PITCH", "YAW")
_INT_LIM = ("MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM")

# names that look like rate-controller parameters (typo guard in from_px4_params)
_RATE_NAME = re.compile(r"^(MC_(ROLL|PITCH|YAW)RATE_|MC_[RPY]R_INT|IMU_DGYRO)")

# PX4 rate_control.cpp: i_factor = max(0, 1 - (e / radians(400))^2)
_PX4_I_FACTOR_RATE = math.radians(400.0)


class _VirtualRate(Protocol):
    """What :meth:`RigidBodyInnerLoop.update` reads from the outer loop (``OuterLoopOutput``)."""

    w_v: np.ndarray
    dw_v: np.ndarray


def _mat3(K, name: str) -> np.ndarray:
    """A gain given as a scalar, a (3,) diagonal or a (3, 3) matrix, as a (3, 3) float array."""
    K = np.asarray(K, dtype=float)
    if K.ndim == 0:
        return float(K) * np.eye(3)
    if K.shape == (3,):
        return np.diag(K)
    if K.shape == (3, 3):
        return K.copy()
    raise ValueError(f"{name} must be a scalar, (3,) or (3, 3); got shape {K.shape}")


def _vec3(x, name: str) -> np.ndarray:
    """A per-axis parameter given as a scalar or (3,), as a (3,) float array."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return np.full(3, float(x))
    if x.shape != (3,):
        raise ValueError(f"{name} must be a scalar or have shape (3,); got {x.shape}")
    return x.copy()


def _cross(a, b) -> np.ndarray:
    """``S(a) b = a x b`` for 3-vectors (plain float math, faster than ``np.cross``)."""
    return np.array(
        (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
    )


# --------------------------------------------------------------------------------------
# Rigid body: hierarchical PI-like inner loop
# --------------------------------------------------------------------------------------


def gamma_omega(x_c, w_e, w_v, J, K_i, K_w) -> np.ndarray:
    """Inner-loop stabilizer ``gamma_w`` of Eq. (2.31b) with the PI-like choice of section 3.2.1.

    ``gamma_w = C_c x_c + (D_c + K_w) w_e + S(w_e) J (w_v - w_e)`` with ``C_c = K_I``,
    ``D_c = 0``. With the (corrected) proposed torque the closed loop is
    ``J w_e' = -gamma_w - tau_e`` (2.24b).

    Parameters
    ----------
    x_c : array_like, shape (3,)
        Controller (integral) state, rad.
    w_e : array_like, shape (3,)
        Rate error ``w_v - w``, rad/s.
    w_v : array_like, shape (3,)
        Virtual (outer-loop) rate, rad/s.
    J : array_like, shape (3, 3)
        Inertia, kg m^2.
    K_i, K_w : array_like, shape (3, 3)
        Integral (N m/rad) and rate (N m s/rad) gains.

    Returns
    -------
    ndarray, shape (3,), N m.
    """
    x_c, w_e, w_v = (np.asarray(v, dtype=float) for v in (x_c, w_e, w_v))
    return K_i @ x_c + K_w @ w_e + _cross(w_e, J @ (w_v - w_e))


def rigid_body_torque(variant, J, K_i, K_w, w, w_v, dw_v, x_c, M=None) -> np.ndarray:
    """Control torque of the rigid-body hierarchical inner loop, Eqs. (2.32)-(2.34).

    With the PI-like stabilizer of section 3.2.1 (``A_c = D_c = 0``, ``B_c = I``,
    ``C_c = K_I``) and ``w_e = w_v - w`` (2.21b):

    * ``"proposed"`` (2.32, **corrected**): ``tau = S(w_v) J w + J w_v' + K_I x_c + K_w w_e``.
      The thesis prints ``S(w_v) J w_v``; with that term the closed loop is *not* (2.24b)
      (it leaves ``S(w_v) J w_e`` over). ``S(w_v) J w`` is what (3.55a) writes and what
      substituting (2.31b) into (2.22a) gives (DESIGN.md, known misprints).
    * ``"feedback_linearizing"`` (2.33, **corrected**): ``tau = S(w) J w + J w_v' + K_I x_c
      + K_w w_e`` (printed ``S(w) J w_v``); it cancels the gyroscopic term of (2.3b), so the
      closed loop is the linear ``J w_e' = -K_I x_c - K_w w_e - tau_e``.
    * ``"saturated"`` (2.34): ``tau = sigma_M(tau_proposed)``, each component clipped to
      ``[-M, M]``.

    Parameters
    ----------
    variant : {"proposed", "feedback_linearizing", "saturated"}
    J, K_i, K_w : ndarray, shape (3, 3)
        Inertia (kg m^2), integral gain (N m/rad), rate gain (N m s/rad).
    w, w_v, dw_v : array_like, shape (3,)
        Body rate and virtual rate (rad/s), virtual rate derivative (rad/s^2).
    x_c : array_like, shape (3,)
        Integral state (rad), ``x_c' = w_e`` (2.31a).
    M : float, optional
        Saturation level (N m) of the "saturated" variant.

    Returns
    -------
    ndarray, shape (3,), N m.
    """
    w = np.asarray(w, dtype=float)
    w_v = np.asarray(w_v, dtype=float)
    w_e = w_v - w
    Jw = J @ w
    base = J @ np.asarray(dw_v, dtype=float) + K_i @ np.asarray(x_c, dtype=float) + K_w @ w_e
    if variant == "feedback_linearizing":
        return _cross(w, Jw) + base
    tau = _cross(w_v, Jw) + base
    if variant == "proposed":
        return tau
    if variant == "saturated":
        if M is None:
            raise ValueError("the saturated variant needs M")
        return np.clip(tau, -M, M)
    raise ValueError(f"unknown variant {variant!r}; expected one of {INNER_VARIANTS}")


class RigidBodyInnerLoop:
    """Hierarchical inner loop of the ideal rigid body (Eqs. (2.22a), (2.31)-(2.34), Prop. 2.3).

    PI-like stabilizer of section 3.2.1: ``x_c' = w_e`` (2.31a with ``A_c = 0``,
    ``B_c = I``), ``gamma_w = K_I x_c + K_w w_e + S(w_e) J (w_v - w_e)`` (2.31b with
    ``C_c = K_I``, ``D_c = 0``), ``w_e = w_v - w`` (2.21b). The torque of each variant is
    :func:`rigid_body_torque` (which documents the corrected misprints of (2.32), (2.33)).

    Parameters
    ----------
    J : array_like, shape (3, 3) or (3,)
        Inertia matrix, kg m^2 (a (3,) array is its diagonal).
    K_i : array_like, shape (3, 3), (3,) or scalar
        Integral gain ``K_I = C_c``, N m/rad (Table 5.1: 1.11, 1.665, 3.33).
    K_w : array_like, shape (3, 3), (3,) or scalar
        Rate gain ``K_w``, N m s/rad (Table 5.1: 3.33, 1.665, 3.33).
    variant : {"proposed", "feedback_linearizing", "saturated"}
    M : float, optional
        Saturation level of the "saturated" variant, N m; default 5.6 (section 5.2).

    Notes
    -----
    :meth:`update` integrates ``x_c`` by forward Euler: the torque of step ``k`` uses
    ``x_c,k`` and then ``x_c,k+1 = x_c,k + dt w_e,k``. For a variable-step ODE solver use
    :func:`rigid_body_torque` with ``x_c`` as a state and ``x_c' = w_v - w``.
    """

    def __init__(self, J, K_i, K_w, variant: str = "proposed", M: float | None = None):
        if variant not in INNER_VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; expected one of {INNER_VARIANTS}")
        self.J = _mat3(J, "J")
        self.K_i = _mat3(K_i, "K_i")
        self.K_w = _mat3(K_w, "K_w")
        self.variant = variant
        if variant == "saturated" and M is None:
            M = 5.6
        if M is not None and M <= 0.0:
            raise ValueError("M must be positive")
        self.M = None if M is None else float(M)
        self._x_c = np.zeros(3)

    @property
    def x_c(self) -> np.ndarray:
        """Integral state ``x_c`` (rad), a copy."""
        return self._x_c.copy()

    def reset(self, x_c=None) -> None:
        """Set the integral state to ``x_c`` (rad; default zero)."""
        self._x_c = np.zeros(3) if x_c is None else _vec3(x_c, "x_c")

    def torque(self, w, w_v, dw_v) -> np.ndarray:
        """Torque (N m) for the current state ``x_c``, without advancing it."""
        return rigid_body_torque(
            self.variant, self.J, self.K_i, self.K_w, w, w_v, dw_v, self._x_c, self.M
        )

    def update(self, w, out: _VirtualRate, dt: float) -> np.ndarray:
        """One control step: torque for the body rate ``w`` and the outer loop's output.

        Parameters
        ----------
        w : array_like, shape (3,)
            Measured body rate, rad/s.
        out : OuterLoopOutput-like
            Anything with ``.w_v`` (rad/s) and ``.dw_v`` (rad/s^2), body frame (2.23).
        dt : float
            Step, s, used to integrate ``x_c' = w_e`` (2.31a).

        Returns
        -------
        ndarray, shape (3,), control torque ``tau_c`` in N m.
        """
        w = np.asarray(w, dtype=float)
        w_v = np.asarray(out.w_v, dtype=float)
        tau = rigid_body_torque(
            self.variant, self.J, self.K_i, self.K_w, w, w_v, out.dw_v, self._x_c, self.M
        )
        self._x_c = self._x_c + dt * (w_v - w)
        return tau


def pd_like_torque(R_e, w, w_d, dw_d, J, K_r, K_w) -> np.ndarray:
    """PD-like (non-hierarchical) attitude torque, Eq. (2.35).

    ``tau = S(R_e^T w_d) J R_e^T w_d + J R_e^T w_d' + gamma_R(R_e) + K_w (R_e^T w_d - w)``
    with ``gamma_R(R_e) = -S^-1(skew(K_r R_e))`` (Prop. 2.2). Chapter 5 uses Table 5.2:
    ``K_r = diag(25, 12.5, 0)``, ``K_w = diag(10, 20, 30)``.

    Parameters
    ----------
    R_e : array_like, shape (3, 3)
        Attitude error ``R_d^T R`` (2.21a).
    w : array_like, shape (3,)
        Body rate, rad/s.
    w_d, dw_d : array_like, shape (3,)
        Desired body rate (rad/s) and its derivative (rad/s^2), desired-body frame (2.20).
    J : array_like, shape (3, 3) or (3,)
        Inertia, kg m^2.
    K_r : array_like, shape (3, 3) or (3,)
        Attitude gain (symmetric), N m/rad.
    K_w : array_like, shape (3, 3) or (3,)
        Rate gain, N m s/rad.

    Returns
    -------
    ndarray, shape (3,), N m.
    """
    R_e = np.asarray(R_e, dtype=float)
    J = _mat3(J, "J")
    K_r = _mat3(K_r, "K_r")
    K_w = _mat3(K_w, "K_w")
    Rt = R_e.T
    wd_b = Rt @ np.asarray(w_d, dtype=float)
    gamma_R = -vee_skew(K_r @ R_e)
    return (
        _cross(wd_b, J @ wd_b)
        + J @ (Rt @ np.asarray(dw_d, dtype=float))
        + gamma_R
        + K_w @ (wd_b - np.asarray(w, dtype=float))
    )


# --------------------------------------------------------------------------------------
# UAV: 2-DOF rate PID == PX4 rate_control
# --------------------------------------------------------------------------------------


class RatePID:
    """2-DOF rate PID of the ANT-X inner loop (Eq. (2.36)), discretized as PX4's rate controller.

    Continuous law, per axis (2.36), with ``N`` the derivative-filter coefficient. (2.36)
    prints ``Kd s / (T_f s + 1)``, but Table 6.2's "T_f" values (about 100) are ``N`` in rad/s,
    a 9.2 ms filter (DESIGN.md)::

        tau(s) = (Kp + Ki/s) (W_sp(s) - W(s)) + Kd s / (s/N + 1) (-W(s))   (+ FF W_sp(s))

    Discrete law, the one of PX4 ``src/lib/rate_control/rate_control.cpp``
    (``RateControl::update`` / ``updateIntegral``) with the gains of
    ``src/modules/mc_rate_control/MulticopterRateControl.cpp`` (``parameters_updated``:
    P, I, D each multiplied by ``MC_*RATE_K``; FF not)::

        e_k     = w_sp,k - w_k
        dw_f,k  = c1 dw_f,k-1 + c2 (w_k - w_k-1)                 derivative of the MEASURED rate
        tau_k   = K P e_k + I_k - K D dw_f,k + FF w_sp,k          (I_k from the previous steps)
        I_k+1   = integrator update (below), clamped to +-i_limit

    The derivative is a backward difference of the measured rate followed by a first-order
    low-pass filter, as PX4's ``VehicleAngularVelocity::FilterAngularAcceleration`` (difference
    then ``AlphaFilter`` with cutoff ``IMU_DGYRO_CUTOFF = N / (2 pi)`` Hz). ``derivative``
    chooses the coefficients:

    * ``"matched"`` (default): exact pole, ``c1 = a = exp(-N dt)``, ``c2 = (1 - a)/dt``; the
      filter pole is the exact image of the continuous one and the slope at DC is exact
      (matched pole-zero discretization of ``s/(s/N + 1)``; it is also ramp-invariant: a
      sampled ramp gives the exact samples of the continuous response). The response from
      ``w_sp`` and ``w`` matches (2.36) within 1.6 % up to a tenth of the sample rate at
      250 Hz (0.4 % at 1 kHz) with Table 6.2's gains.
    * ``"tustin"``: bilinear transform, ``c1 = (2 - N dt)/(2 + N dt)``,
      ``c2 = 2 N/(2 + N dt)`` (1.3 % at 250 Hz, 0.4 % at 1 kHz).
    * ``"px4"``: PX4's own coefficients, ``c1 = 1 - alpha``, ``c2 = alpha/dt``,
      ``alpha = dt/(dt + 1/N)`` (``AlphaFilter::setCutoffFreq``, backward Euler; no filter
      when the cutoff is not below half the sample rate). PX4's recursion (in double
      precision) when the control rate equals the gyro rate; 11 % off (2.36) at a tenth of
      250 Hz, 3.6 % at 1 kHz.

    PX4 differentiates at the raw gyro rate (up to 8 kHz) and the controller samples the
    result at ``IMU_GYRO_RATEMAX``; here both run at ``dt``. Older PX4 releases filtered the
    D term with a second-order Butterworth (``LowPassFilter2p``) at ``IMU_DGYRO_CUTOFF``;
    current main uses the first-order ``AlphaFilter`` modelled here.

    The integrator, by ``anti_windup``:

    * ``"antx"`` (the thesis's ANT-X inner loop): ``I += K Ki e dt``, clamped to
      ``+-i_limit``; nothing else.
    * ``"px4"`` (``RateControl::updateIntegral``): if the allocator reports the axis
      saturated positive, ``e := min(e, 0)``; if negative, ``e := max(e, 0)``; then
      ``i_factor = max(0, 1 - (e / radians(400))^2)``, ``I += i_factor K Ki e dt``, clamped to
      ``+-i_limit`` (``MC_RR_INT_LIM`` ...).

    In both modes the integrator is held while ``landed`` is true (PX4 ``update(..., landed)``;
    default false). PX4 parameter names are those of current PX4 main
    (``MC_ROLLRATE_P/I/D/FF/K``, ``MC_RR_INT_LIM``, ``MC_PR_INT_LIM``, ``MC_YR_INT_LIM``,
    ``IMU_DGYRO_CUTOFF``); PX4 has no ``MC_ROLLRATE_I_LIM``.

    Parameters
    ----------
    Kp, Ki, Kd : array_like, shape (3,) or scalar
        PID gains per axis (roll, pitch, yaw): normalized torque per rad/s, per rad, per
        rad/s^2 (PX4's ``MC_*RATE_P/I/D``; Table 6.2).
    N : array_like, shape (3,) or scalar
        Derivative-filter coefficient, rad/s (Table 6.2's "T_f": 108.76, 104.67, 99.82).
        ``inf`` means no filter (plain backward difference).
    dt : float
        Control period, s.
    i_limit : array_like, shape (3,) or scalar
        Integrator clamp, normalized torque (ANT-X 0.3; PX4 ``MC_*R_INT_LIM``).
    k : array_like, shape (3,) or scalar
        PX4's ``MC_*RATE_K``, multiplies P, I and D.
    ff : array_like, shape (3,) or scalar
        PX4's ``MC_*RATE_FF``, normalized torque per rad/s of setpoint.
    anti_windup : {"antx", "px4"}
    derivative : {"matched", "tustin", "px4"}
    """

    def __init__(
        self,
        Kp,
        Ki,
        Kd,
        N,
        dt: float,
        i_limit=0.3,
        k=1.0,
        ff=0.0,
        anti_windup: str = "antx",
        derivative: str = "matched",
    ):
        if anti_windup not in ("antx", "px4"):
            raise ValueError("anti_windup must be 'antx' or 'px4'")
        if derivative not in ("matched", "tustin", "px4"):
            raise ValueError("derivative must be 'matched', 'tustin' or 'px4'")
        if not dt > 0.0:
            raise ValueError("dt must be positive")
        self.Kp = _vec3(Kp, "Kp")
        self.Ki = _vec3(Ki, "Ki")
        self.Kd = _vec3(Kd, "Kd")
        self.N = _vec3(N, "N")
        self.i_limit = _vec3(i_limit, "i_limit")
        self.k = _vec3(k, "k")
        self.ff = _vec3(ff, "ff")
        if not np.all(self.N > 0.0) or np.any(self.i_limit < 0.0):
            raise ValueError("N must be positive (inf: no filter) and i_limit non-negative")
        self.dt = float(dt)
        self.anti_windup = anti_windup
        self.derivative = derivative
        # Effective gains (PX4: rate_k.emult(P/I/D)), as plain floats for the hot path.
        self._p = (self.k * self.Kp).tolist()
        self._i = (self.k * self.Ki).tolist()
        self._d = (self.k * self.Kd).tolist()
        self._ff = self.ff.tolist()
        self._lim = self.i_limit.tolist()
        self._c1, self._c2 = self._derivative_coefficients()
        self._px4 = anti_windup == "px4"
        self.reset()

    def _derivative_coefficients(self) -> tuple[list[float], list[float]]:
        """``(c1, c2)`` per axis of ``dw_f,k = c1 dw_f,k-1 + c2 (w_k - w_k-1)``."""
        dt = self.dt
        c1, c2 = [], []
        for n in self.N.tolist():
            if math.isinf(n):
                a, b = 0.0, 1.0 / dt  # no filter
            elif self.derivative == "matched":
                a = math.exp(-n * dt)
                b = (1.0 - a) / dt
            elif self.derivative == "tustin":
                a = (2.0 - n * dt) / (2.0 + n * dt)
                b = 2.0 * n / (2.0 + n * dt)
            else:  # "px4": AlphaFilter::setCutoffFreq(1/dt, n/2pi)
                fc, fs = n / (2.0 * math.pi), 1.0 / dt
                alpha = 1.0 if fc >= fs / 2.0 else dt / (dt + 1.0 / (2.0 * math.pi * fc))
                a, b = 1.0 - alpha, alpha / dt
            c1.append(a)
            c2.append(b)
        return c1, c2

    # -- state ---------------------------------------------------------------------------

    def reset(self, w=None, integral=None) -> None:
        """Zero the integrator and the derivative filter.

        Parameters
        ----------
        w : array_like, shape (3,), optional
            Rate the derivative starts from (rad/s). Without it the first :meth:`update`
            takes its own ``w``, so the first derivative is zero (no derivative kick).
        integral : array_like, shape (3,), optional
            Initial integrator value (normalized torque), clamped to ``+-i_limit``.
        """
        self._int = [0.0, 0.0, 0.0]
        if integral is not None:
            for i, v in enumerate(_vec3(integral, "integral").tolist()):
                self._int[i] = min(max(v, -self._lim[i]), self._lim[i])
        self._dwf = [0.0, 0.0, 0.0]
        self._w_prev = None if w is None else _vec3(w, "w").tolist()

    @property
    def integral(self) -> np.ndarray:
        """Integrator state ``I`` (normalized torque), PX4's ``rate_ctrl_status.*speed_integ``."""
        return np.array(self._int)

    @property
    def dw_filtered(self) -> np.ndarray:
        """Filtered derivative of the measured rate (rad/s^2) used by the last update."""
        return np.array(self._dwf)

    # -- step ----------------------------------------------------------------------------

    def update(self, w_sp, w, saturation_pos=None, saturation_neg=None, landed: bool = False):
        """One control step (PX4 ``RateControl::update``).

        Parameters
        ----------
        w_sp : array_like, shape (3,)
            Rate setpoint ``w_v`` (rad/s, body FRD).
        w : array_like, shape (3,)
            Measured body rate (rad/s).
        saturation_pos, saturation_neg : sequence of 3 bool, optional
            Allocator saturation per axis (PX4 ``control_allocator_status``: positive when
            more positive torque cannot be delivered). Used by ``anti_windup="px4"`` only.
        landed : bool
            Hold the integrator (PX4 ``_maybe_landed || _landed``).

        Returns
        -------
        ndarray, shape (3,), normalized torque (not clipped; the allocator clips).
        """
        return np.array(self.update_floats(float(w_sp[0]), float(w_sp[1]), float(w_sp[2]),
                                           float(w[0]), float(w[1]), float(w[2]),
                                           saturation_pos, saturation_neg, landed))

    def update_floats(self, s0: float, s1: float, s2: float, w0: float, w1: float, w2: float,
                      saturation_pos=None, saturation_neg=None, landed: bool = False) -> tuple:
        """:meth:`update` on plain floats (setpoint ``s0..s2``, measured ``w0..w2``, rad/s),
        returning the normalized torque as a tuple: the per-step form for a 1 kHz loop."""
        ws = (s0, s1, s2)
        wm = (w0, w1, w2)
        wp = self._w_prev if self._w_prev is not None else wm
        p, ig, d, ff, c1, c2 = self._p, self._i, self._d, self._ff, self._c1, self._c2
        dwf, integ, lim = self._dwf, self._int, self._lim
        dt = self.dt
        px4 = self._px4
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            e = ws[i] - wm[i]
            y = c1[i] * dwf[i] + c2[i] * (wm[i] - wp[i])
            dwf[i] = y
            out[i] = p[i] * e + integ[i] - d[i] * y + ff[i] * ws[i]
            if landed:
                continue
            if px4:
                if saturation_pos is not None and saturation_pos[i]:
                    e = min(e, 0.0)
                if saturation_neg is not None and saturation_neg[i]:
                    e = max(e, 0.0)
                f = e / _PX4_I_FACTOR_RATE
                f = max(0.0, 1.0 - f * f)
                v = integ[i] + f * ig[i] * e * dt
                if math.isfinite(v):
                    integ[i] = min(max(v, -lim[i]), lim[i])
            else:
                v = integ[i] + ig[i] * e * dt
                integ[i] = min(max(v, -lim[i]), lim[i])
        self._w_prev = wm
        return (out[0], out[1], out[2])

    @classmethod
    def from_gains(cls, gains: dict, dt: float) -> "RatePID":
        """The controller of a gains dict as :meth:`offboard.vehicles.airframe.Airframe.rate_gains`
        gives it (``Kp Ki Kd N k ff i_limit`` over roll, pitch, yaw, ``anti_windup``), at step ``dt`` (s)."""
        return cls(gains["Kp"], gains["Ki"], gains["Kd"], gains["N"], dt, i_limit=gains["i_limit"], k=gains["k"],
                   ff=gains["ff"], anti_windup=gains["anti_windup"])

    # -- PX4 parameters ------------------------------------------------------------------

    @classmethod
    def from_px4_params(
        cls,
        params: dict,
        dt: float,
        anti_windup: str = "px4",
        derivative: str = "px4",
    ) -> "RatePID":
        """Build the controller PX4 would run from its parameters.

        Parameters
        ----------
        params : dict
            PX4 names (current main): ``MC_ROLLRATE_P, _I, _D, _FF, _K``,
            ``MC_PITCHRATE_*``, ``MC_YAWRATE_*``, ``MC_RR_INT_LIM``, ``MC_PR_INT_LIM``,
            ``MC_YR_INT_LIM``, ``IMU_DGYRO_CUTOFF`` (Hz; 0 disables the filter). Missing names
            take :data:`PX4_RATE_DEFAULTS`; other parameters (a full parameter dump) are
            ignored, but a rate-controller-like name PX4 does not have (e.g.
            ``MC_ROLLRATE_I_LIM``) raises ``KeyError``.
        dt : float
            Control period, s (PX4: ``1 / IMU_GYRO_RATEMAX``).
        anti_windup, derivative : str
            As in the constructor; default PX4's behaviour.
        """
        known = set(PX4_RATE_DEFAULTS)
        unknown = [n for n in params if n not in known and _RATE_NAME.match(n)]
        if unknown:
            raise KeyError(f"not PX4 rate-controller parameters: {unknown}")
        p = dict(PX4_RATE_DEFAULTS)
        p.update({n: float(v) for n, v in params.items() if n in known})

        def axes(suffix):
            return [p[f"MC_{a}RATE_{suffix}"] for a in _AXES]

        fc = p["IMU_DGYRO_CUTOFF"]
        N = 2.0 * math.pi * fc if fc > 0.0 else math.inf
        return cls(
            axes("P"), axes("I"), axes("D"), N, dt,
            i_limit=[p[n] for n in _INT_LIM], k=axes("K"), ff=axes("FF"),
            anti_windup=anti_windup, derivative=derivative,
        )

    def to_px4_params(self) -> dict[str, float]:
        """PX4 parameters of this controller (inverse of :meth:`from_px4_params`).

        PX4 has one D-term cutoff for all axes: ``IMU_DGYRO_CUTOFF`` is the mean of ``N``
        over the axes, divided by ``2 pi`` (Table 6.2's 108.76, 104.67, 99.82 rad/s give
        16.62 Hz; each axis is within 5 % of it). If any axis is unfiltered (``N = inf``)
        the result is 0, PX4's "no filter".
        """
        out: dict[str, float] = {}
        for j, a in enumerate(_AXES):
            out[f"MC_{a}RATE_P"] = float(self.Kp[j])
            out[f"MC_{a}RATE_I"] = float(self.Ki[j])
            out[f"MC_{a}RATE_D"] = float(self.Kd[j])
            out[f"MC_{a}RATE_FF"] = float(self.ff[j])
            out[f"MC_{a}RATE_K"] = float(self.k[j])
            out[_INT_LIM[j]] = float(self.i_limit[j])
        finite = self.N[np.isfinite(self.N)]
        out["IMU_DGYRO_CUTOFF"] = (
            float(np.mean(finite)) / (2.0 * math.pi) if finite.size == 3 else 0.0
        )
        return out
