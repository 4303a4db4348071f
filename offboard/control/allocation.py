"""Control allocation of a quadrotor in X configuration: (T_c, torque) <-> 4 rotor thrusts.

Geometry and rotor order are PX4's quad X (motor numbering of the PX4 airframe reference;
body FRD, x forward, y right, z down), ``d = arm / sqrt(2)``::

    rotor  position (x, y)   spin   yaw torque
      1    (+d, +d)  front-right  CCW   +k_yaw T_1
      2    (-d, -d)  rear-left    CCW   +k_yaw T_2
      3    (+d, -d)  front-left   CW    -k_yaw T_3
      4    (-d, +d)  rear-right   CW    -k_yaw T_4

A rotor at ``r_i = (x_i, y_i, 0)`` pushing ``-T_i e3`` gives the torque ``r_i x (-T_i e3) =
(-y_i T_i, x_i T_i, 0)``; so a positive roll torque (right side down) comes from the left
rotors 2, 3, positive pitch (nose up) from the front rotors 1, 3 and positive yaw (nose
right) from the CCW rotors 1, 2, whose drag torque on the body is clockwise seen from above.
Collective thrust ``T_c = sum T_i`` (2.11).

The default allocation is the thesis's ANT-X one (DESIGN.md): invert the 4x4 mixing matrix,
clip each rotor to ``[0, saturation * T_max]`` and report the thrust and torque the clipped
rotors really give; no desaturation. PX4's sequential desaturation
(``ControlAllocationSequentialDesaturation.cpp``, ``MC_AIRMODE`` 0, 1, 2) is an option.

Normalized units at the PX4 boundary (docs/ARCHITECTURE.md): collective thrust
``T_c / (4 T_max)`` (0..1, independent of ``saturation``) and torque ``tau / torque_unit``
with ``torque_unit = (4 d T_h, 4 d T_h, 4 k_yaw T_h)``, ``T_h = m g / 4`` -- the largest
torque the allocation gives around hover with the collective held.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "XAllocation",
    "AllocationResult",
    "saturation_flags",
    "ROTOR_POSITIONS_UNIT",
    "ROTOR_SPIN",
]

#: Rotor positions / d (x forward, y right) in PX4's quad-X order.
ROTOR_POSITIONS_UNIT = ((1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0))
#: +1 for CCW rotors (yaw torque +k_yaw T on the body), -1 for CW.
ROTOR_SPIN = (1.0, 1.0, -1.0, -1.0)

# PX4 ControlAllocator.cpp: torque_setpoint_achieved = |unallocated|^2 < 1e-6 (normalized);
# MulticopterRateControl.cpp: saturated when unallocated > FLT_EPSILON.
_ACHIEVED_SQ = 1e-6
_FLT_EPSILON = 1.1920929e-07


class AllocationResult(NamedTuple):
    """Everything one allocation step produced (see :meth:`XAllocation.allocate_report`)."""

    T_rotors: np.ndarray  #: (4,) rotor thrusts after clipping, N
    T_c: float  #: collective thrust the clipped rotors give, N
    tau: np.ndarray  #: (3,) torque the clipped rotors give, N m
    rotor_upper: np.ndarray  #: (4,) bool, rotor at (or above, before clipping) saturation*T_max
    rotor_lower: np.ndarray  #: (4,) bool, rotor at (or below, before clipping) 0
    saturation_pos: np.ndarray  #: (3,) bool per axis, more positive torque not delivered
    saturation_neg: np.ndarray  #: (3,) bool per axis, more negative torque not delivered


def saturation_flags(torque_norm_cmd, torque_norm_real):
    """PX4's per-axis saturation flags from commanded and delivered normalized torque.

    ``unallocated = cmd - real`` (``ControlAllocator::publish_control_allocator_status``);
    if ``|unallocated|^2 >= 1e-6`` (torque setpoint not achieved), an axis is saturated
    positive when ``unallocated > FLT_EPSILON`` and negative when ``< -FLT_EPSILON``
    (``MulticopterRateControl::Run``). These feed :meth:`RatePID.update`.

    Returns
    -------
    (saturation_pos, saturation_neg) : two tuples of 3 bool.
    """
    u = [float(torque_norm_cmd[i]) - float(torque_norm_real[i]) for i in range(3)]
    if u[0] * u[0] + u[1] * u[1] + u[2] * u[2] < _ACHIEVED_SQ:
        return (False, False, False), (False, False, False)
    return (
        tuple(x > _FLT_EPSILON for x in u),
        tuple(x < -_FLT_EPSILON for x in u),
    )


class XAllocation:
    """Quad-X allocation (T_c, tau) -> rotor thrusts, with clipping (PX4 rotor order).

    Parameters
    ----------
    arm : float
        Rotor distance from the centre of mass, m (ANT-X 0.07).
    k_yaw : float
        Yaw torque per newton of thrust ``k_m / k_f``, m (ANT-X 0.02).
    T_max : float
        Maximum thrust per rotor, N (ANT-X 1.7).
    saturation : float
        Fraction of ``T_max`` the rotors may give (0..1], the thesis's propeller saturation.
    mass : float, optional
        Vehicle mass, kg (ANT-X 0.31); fixes the hover thrust ``T_h = m g / 4`` of the
        normalized torque unit. Without it ``T_h = saturation T_max / 2`` (mid range).
    g : float
        Gravity, m/s^2.
    desaturation : {None, 0, 1, 2}
        ``None`` (default): clip only, as the thesis's ANT-X. 0, 1, 2: PX4's sequential
        desaturation with ``MC_AIRMODE`` = 0 (disabled: thrust may only be reduced, then
        roll/pitch, yaw last), 1 (roll/pitch airmode: thrust raised or lowered to keep
        roll/pitch) or 2 (roll/pitch/yaw airmode).
    """

    def __init__(
        self,
        arm: float,
        k_yaw: float,
        T_max: float,
        saturation: float = 1.0,
        mass: float | None = None,
        g: float = 9.80665,
        desaturation: int | None = None,
    ):
        if arm <= 0.0 or k_yaw <= 0.0 or T_max <= 0.0:
            raise ValueError("arm, k_yaw and T_max must be positive")
        if not 0.0 < saturation <= 1.0:
            raise ValueError("saturation must be in (0, 1]")
        if desaturation not in (None, 0, 1, 2):
            raise ValueError("desaturation must be None, 0, 1 or 2 (PX4 MC_AIRMODE)")
        self.arm = float(arm)
        self.k_yaw = float(k_yaw)
        self.T_max = float(T_max)
        self.saturation = float(saturation)
        self.mass = None if mass is None else float(mass)
        self.g = float(g)
        self.desaturation = desaturation
        self.d = self.arm / math.sqrt(2.0)
        self.T_upper = self.saturation * self.T_max

        d, k = self.d, self.k_yaw
        # Mixing ("effectiveness") matrix: (T_c, tau_x, tau_y, tau_z) = B T.
        B = np.empty((4, 4))
        for i, ((x, y), s) in enumerate(zip(ROTOR_POSITIONS_UNIT, ROTOR_SPIN)):
            B[:, i] = (1.0, -y * d, x * d, s * k)
        self.B = B
        self.B_inv = np.linalg.inv(B)
        self._B = B.tolist()
        self._Binv = self.B_inv.tolist()

        T_h = self.mass * self.g / 4.0 if self.mass is not None else self.T_upper / 2.0
        self.T_hover = T_h
        self.torque_unit = np.array((4.0 * d * T_h, 4.0 * d * T_h, 4.0 * k * T_h))
        self._unit = self.torque_unit.tolist()

        # Desaturation directions (PX4 getDesaturationVector: columns of the inverse),
        # scaled to unit max-abs entry; PX4's thrust_z axis points up-negative, so its
        # column is -B_inv[:, 0].
        def col(j, sign=1.0):
            c = sign * self.B_inv[:, j]
            return (c / np.max(np.abs(c))).tolist()

        self._v_thrust_z = col(0, -1.0)
        self._v_roll, self._v_pitch, self._v_yaw = col(1), col(2), col(3)

    # -- mixing --------------------------------------------------------------------------

    def mix(self, T_rotors):
        """Collective thrust (N) and torque (N m) of given rotor thrusts (Eq. (2.11), X geometry)."""
        B = self._B
        t = [float(v) for v in T_rotors]
        r = [B[j][0] * t[0] + B[j][1] * t[1] + B[j][2] * t[2] + B[j][3] * t[3] for j in range(4)]
        return r[0], np.array(r[1:])

    def unclipped(self, T_c, tau) -> np.ndarray:
        """Rotor thrusts ``B^-1 (T_c, tau)`` before clipping, N."""
        Bi = self._Binv
        u = (float(T_c), float(tau[0]), float(tau[1]), float(tau[2]))
        return np.array(
            [Bi[i][0] * u[0] + Bi[i][1] * u[1] + Bi[i][2] * u[2] + Bi[i][3] * u[3] for i in range(4)]
        )

    def _rotors(self, T_c, tau) -> list[float]:
        """Rotor thrusts after (optional) desaturation and clipping, as floats."""
        Bi = self._Binv
        c = (float(T_c), float(tau[0]), float(tau[1]), float(tau[2]))
        hi = self.T_upper
        if self.desaturation is None:
            out = []
            for i in range(4):
                b = Bi[i]
                v = b[0] * c[0] + b[1] * c[1] + b[2] * c[2] + b[3] * c[3]
                out.append(0.0 if v < 0.0 else (hi if v > hi else v))
            return out
        u = self._desaturate_px4(c)
        return [0.0 if v < 0.0 else (hi if v > hi else v) for v in u]

    def allocate(self, T_c, tau):
        """Rotor thrusts for a collective thrust and a torque, and what they really give.

        Parameters
        ----------
        T_c : float
            Collective thrust, N (2.11), along -b3.
        tau : array_like, shape (3,)
            Body torque, N m (FRD).

        Returns
        -------
        T_rotors : ndarray, shape (4,)
            Rotor thrusts (N) in PX4 order, clipped to ``[0, saturation T_max]``.
        T_c_real : float
            Collective thrust the clipped rotors give, N.
        tau_real : ndarray, shape (3,)
            Torque the clipped rotors give, N m.
        """
        t = self._rotors(T_c, tau)
        B = self._B
        r = [B[j][0] * t[0] + B[j][1] * t[1] + B[j][2] * t[2] + B[j][3] * t[3] for j in range(4)]
        return np.array(t), r[0], np.array(r[1:])

    def allocate_normalized(self, thrust_norm, torque_norm):
        """:meth:`allocate` in PX4's normalized units.

        Parameters
        ----------
        thrust_norm : float
            Collective thrust ``T_c / (4 T_max)``, 0..1.
        torque_norm : array_like, shape (3,)
            Torque ``tau / torque_unit``, -1..1 per axis.

        Returns
        -------
        T_rotors : ndarray, shape (4,)
            Rotor thrusts, N (clipped).
        thrust_norm_real : float
            Delivered collective, normalized.
        torque_norm_real : ndarray, shape (3,)
            Delivered torque, normalized.
        """
        T, Tc, tr = self.allocate_normalized_floats(float(thrust_norm), float(torque_norm[0]),
                                                    float(torque_norm[1]), float(torque_norm[2]))
        return np.array(T), Tc, np.array(tr)

    def allocate_normalized_floats(self, thrust_norm: float, n0: float, n1: float, n2: float):
        """:meth:`allocate_normalized` on plain floats: ``(rotor thrusts N as a list,
        delivered collective, delivered torque as a tuple)``, normalized; the per-step form."""
        un = self._unit
        t = self._rotors(thrust_norm * 4.0 * self.T_max, (n0 * un[0], n1 * un[1], n2 * un[2]))
        B = self._B
        r = [B[j][0] * t[0] + B[j][1] * t[1] + B[j][2] * t[2] + B[j][3] * t[3] for j in range(4)]
        return t, r[0] / (4.0 * self.T_max), (r[1] / un[0], r[2] / un[1], r[3] / un[2])

    def allocate_report(self, T_c, tau) -> AllocationResult:
        """:meth:`allocate` plus which rotors saturated and PX4's per-axis saturation flags.

        Rotor flags compare the (desaturated) setpoint before clipping with the limits
        (PX4 ``actuator_saturation`` UPPER/LOWER). Axis flags are :func:`saturation_flags` of
        the commanded and delivered torque in normalized units, for
        :meth:`RatePID.update`'s ``saturation_pos`` / ``saturation_neg``.
        """
        c = (float(T_c), float(tau[0]), float(tau[1]), float(tau[2]))
        if self.desaturation is None:
            raw = self.unclipped(c[0], c[1:])
        else:
            raw = np.array(self._desaturate_px4(c))
        T, Tc, tr = self.allocate(T_c, tau)
        eps = 1e-12 * self.T_max
        upper = raw >= self.T_upper - eps
        lower = raw <= eps
        un = self.torque_unit
        pos, neg = saturation_flags(np.array(c[1:]) / un, tr / un)
        return AllocationResult(T, Tc, tr, upper, lower, np.array(pos), np.array(neg))

    # -- PX4 sequential desaturation -----------------------------------------------------

    def _gain(self, vec, u, lo, hi) -> float:
        """PX4 ``computeDesaturationGain``: ``k_min + k_max`` over the out-of-range rotors."""
        k_min = 0.0
        k_max = 0.0
        for i in range(4):
            v = vec[i]
            if abs(v) < 0.2:  # PX4: skip weakly effective actuators (vectors are max-abs 1)
                continue
            if u[i] < lo:
                k = (lo - u[i]) / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
            if u[i] > hi:
                k = (hi - u[i]) / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
        return k_min + k_max

    def _desat(self, u, vec, lo, hi, increase_only=False) -> None:
        """PX4 ``desaturateActuators``: one full and one half step along ``vec`` (in place)."""
        k = self._gain(vec, u, lo, hi)
        if increase_only and k < 0.0:
            return
        for i in range(4):
            u[i] += k * vec[i]
        k = 0.5 * self._gain(vec, u, lo, hi)
        for i in range(4):
            u[i] += k * vec[i]

    def _desaturate_px4(self, c) -> list[float]:
        """``ControlAllocationSequentialDesaturation::allocate`` for ``MC_AIRMODE`` 0/1/2.

        Works in newtons with the actuator range ``[0, saturation T_max]``; the result is
        clipped afterwards by the caller (PX4 ``clipActuatorSetpoint``).
        """
        Bi = self._Binv
        lo, hi = 0.0, self.T_upper
        mode = self.desaturation
        with_yaw = mode == 2
        u = [Bi[i][0] * c[0] + Bi[i][1] * c[1] + Bi[i][2] * c[2]
             + (Bi[i][3] * c[3] if with_yaw else 0.0) for i in range(4)]
        if mode == 2:
            self._desat(u, self._v_thrust_z, lo, hi)
            self._desat(u, self._v_yaw, lo, hi)
            return u
        if mode == 1:
            self._desat(u, self._v_thrust_z, lo, hi)
        else:  # airmode disabled: only reduce thrust, then give up roll, then pitch
            self._desat(u, self._v_thrust_z, lo, hi, increase_only=True)
            self._desat(u, self._v_roll, lo, hi)
            self._desat(u, self._v_pitch, lo, hi)
        # mixYaw: add yaw, desaturate it with 15 % headroom above max, then reduce thrust only
        for i in range(4):
            u[i] += Bi[i][3] * c[3]
        self._desat(u, self._v_yaw, lo, hi + (hi - lo) * 0.15)
        self._desat(u, self._v_thrust_z, lo, hi, increase_only=True)
        return u
