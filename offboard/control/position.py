"""Position controller and desired attitude from a desired force (thesis section 2.2.2).

The translational model used for control is (2.19) without drag and disturbance, NED::

    m v' = m g e3 + f_d                                                (2.16)-(2.19)

The controller commands an acceleration ``a`` (PID on the position error, the reference
simulation of DESIGN.md), asks for the force ``f_d = m (a - g e3)``, limits its tilt and
size, and the attitude layer aligns the thrust with it: ``T_c = |f_d|``,
``R_d e3 = b_d3 = -f_d / |f_d|`` (2.17). The desired attitude around ``b_d3`` is completed
from a yaw either by Lee's rule (what the thesis flew) or by PX4's ``bodyzToAttitude``.

World NED (z down), body FRD; m, m/s, m/s^2, N, rad.

Hot path: :meth:`PositionController.update`, :func:`desired_attitude_lee` and
:func:`desired_attitude_px4` run every control step; they are written in plain float
arithmetic (the three axes unrolled, inputs read with ``tolist()``, clamps as conditional
expressions that reproduce ``min``/``max`` exactly) and build one array each, at the end.
Their float cores :meth:`PositionController.update_floats`, :func:`attitude_lee_floats` and
:func:`attitude_px4_floats` take and return Python floats only (no array at all), for a caller
that chains the stages itself (:class:`offboard.flight.controller.FlightController`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["PositionController", "desired_attitude_lee", "desired_attitude_px4", "attitude_lee_floats",
           "attitude_px4_floats"]

_G = 9.80665
_ndarray = np.ndarray
_array = np.array
_fromiter = np.fromiter


def _floats3(x) -> list[float]:
    """A 3-vector that is not an ``ndarray`` as three Python floats (hot-path reader)."""
    return [float(x[0]), float(x[1]), float(x[2])]


def _vec3(x, name: str) -> list[float]:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return [float(a)] * 3
    if a.shape != (3,):
        raise ValueError(f"{name} must be a scalar or have shape (3,); got {a.shape}")
    return a.tolist()


class PositionController:
    """PID position controller producing the desired force ``f_d`` (Eqs. (2.16)-(2.19)).

    Per step (``e_p = p_d - p``, ``e_v = v_d - v``, world NED)::

        a   = a_d + kp e_p + kd e_v + a_i                 a_i = ki int(e_p) dt, clamped
        f   = m (a - g e3)                                so that m v' = m g e3 + f  ->  v' = a
        f_d = f with tilt <= tilt_max and |f_d| <= thrust_max, vertical priority

    The integral term is kept as the acceleration ``a_i`` (m/s^2) it contributes and is
    clamped per axis to ``+-i_limit`` (anti-windup). Forward Euler: step ``k`` uses
    ``a_i,k``, then ``a_i,k+1 = clamp(a_i,k + ki e_p,k dt)``.

    Limits, in this order, both keeping the vertical component and cutting the horizontal:
    the upward component ``-f_z`` is clamped to ``[thrust_min, thrust_max]``; the horizontal
    magnitude to ``min(-f_z tan(tilt_max), sqrt(thrust_max^2 - f_z^2))``, its direction kept.

    Parameters
    ----------
    mass : float
        Vehicle mass, kg (ANT-X 0.31).
    kp, kd, ki : float or array_like, shape (3,)
        Gains, 1/s^2, 1/s, 1/s^3 (DESIGN.md's reference simulation: 4, 4, 0.8).
    tilt_max : float
        Largest angle between the thrust and the vertical, rad (default 45 deg).
    thrust_max : float, optional
        Largest collective thrust, N. Default ``0.9 * 4 * 1.7`` N = 0.9 of the ANT-X's
        available thrust at saturation 1; use :meth:`for_airframe` for other airframes.
    g : float
        Gravity, m/s^2.
    i_limit : float or array_like, shape (3,)
        Clamp of the integral acceleration, m/s^2 (default 3, about 0.3 g).
    thrust_min : float, optional
        Smallest collective thrust, N (default ``0.1 m g``), so that ``f_d`` always points up.
    """

    def __init__(
        self,
        mass: float,
        kp=4.0,
        kd=4.0,
        ki=0.8,
        tilt_max: float = math.radians(45.0),
        thrust_max: float | None = None,
        g: float = _G,
        i_limit=3.0,
        thrust_min: float | None = None,
    ):
        if mass <= 0.0:
            raise ValueError("mass must be positive")
        if not 0.0 < tilt_max < math.pi / 2.0:
            raise ValueError("tilt_max must be in (0, pi/2)")
        self.mass = float(mass)
        self.g = float(g)
        self.kp = _vec3(kp, "kp")
        self.kd = _vec3(kd, "kd")
        self.ki = _vec3(ki, "ki")
        self.i_limit = _vec3(i_limit, "i_limit")
        self.tilt_max = float(tilt_max)
        self._tan_tilt = math.tan(self.tilt_max)
        self.thrust_max = 0.9 * 4.0 * 1.7 if thrust_max is None else float(thrust_max)
        self.thrust_min = 0.1 * self.mass * self.g if thrust_min is None else float(thrust_min)
        if not 0.0 <= self.thrust_min < self.thrust_max:
            raise ValueError("need 0 <= thrust_min < thrust_max")
        self.reset()

    @classmethod
    def for_airframe(cls, mass: float, T_max: float, saturation: float = 1.0,
                     margin: float = 0.9, **kwargs) -> "PositionController":
        """Controller whose thrust limit is ``margin * 4 * T_max * saturation`` (N)."""
        return cls(mass, thrust_max=margin * 4.0 * T_max * saturation, **kwargs)

    def reset(self, integral=None) -> None:
        """Zero the integral acceleration (or set it, m/s^2).

        ``tilt_limited`` / ``thrust_limited`` tell whether the last :meth:`update` cut the
        force by the tilt limit, or by the thrust limit after the tilt limit.
        """
        self._ai = [0.0, 0.0, 0.0] if integral is None else _vec3(integral, "integral")
        self.tilt_limited = False
        self.thrust_limited = False

    @property
    def integral(self) -> np.ndarray:
        """Integral acceleration ``a_i`` (m/s^2, NED)."""
        return np.array(self._ai)

    def update(self, p, v, p_d, v_d, a_d, dt: float) -> np.ndarray:
        """Desired force for one step (Eqs. (2.16)-(2.19)).

        Parameters
        ----------
        p, v : array_like, shape (3,)
            Position (m) and velocity (m/s), NED.
        p_d, v_d, a_d : array_like, shape (3,)
            Desired position, velocity, acceleration (feedforward), NED.
        dt : float
            Step, s (integrates the position error).

        Returns
        -------
        ndarray, shape (3,)
            ``f_d``, N, world NED (points up, ``f_d[2] < 0``); ``T_c = |f_d|``.
        """
        # Hot path, plain float math (see the module docstring): ndarray inputs are read with
        # tolist(), other sequences with float().
        return _array(self.update_floats(
            p.tolist() if type(p) is _ndarray else _floats3(p), v.tolist() if type(v) is _ndarray else _floats3(v),
            p_d.tolist() if type(p_d) is _ndarray else _floats3(p_d),
            v_d.tolist() if type(v_d) is _ndarray else _floats3(v_d),
            a_d.tolist() if type(a_d) is _ndarray else _floats3(a_d), dt))

    def update_floats(self, p, v, p_d, v_d, a_d, dt: float) -> tuple[float, float, float]:
        """:meth:`update` on Python floats: the same law, the same numbers, no array.

        Parameters
        ----------
        p, v, p_d, v_d, a_d : sequence of 3 floats
            As in :meth:`update`, each already three Python floats (m, m/s, m/s^2, NED).
        dt : float
            Step, s.

        Returns
        -------
        tuple of 3 floats
            ``f_d``, N, world NED (Eqs. (2.16)-(2.19)).
        """
        # the three axes unrolled (hot path)
        px, py, pz = p
        vx, vy, vz = v
        pdx, pdy, pdz = p_d
        vdx, vdy, vdz = v_d
        adx, ady, adz = a_d
        kpx, kpy, kpz = self.kp
        kdx, kdy, kdz = self.kd
        kix, kiy, kiz = self.ki
        lx, ly, lz = self.i_limit
        aix, aiy, aiz = self._ai
        # e_p = p_d - p, e_v = v_d - v; a = a_d + kp e_p + kd e_v + a_i
        epx, epy, epz = pdx - px, pdy - py, pdz - pz
        ax = adx + kpx * epx + kdx * (vdx - vx) + aix
        ay = ady + kpy * epy + kdy * (vdy - vy) + aiy
        az = adz + kpz * epz + kdz * (vdz - vz) + aiz
        # a_i,k+1 = clamp(a_i,k + ki e_p dt, +-i_limit); "t = c if t < c else t" is max(t, c)
        # and "t = c if t > c else t" is min(t, c), including NaN and signed zeros
        t = aix + kix * epx * dt
        t = -lx if t < -lx else t
        aix = lx if t > lx else t
        t = aiy + kiy * epy * dt
        t = -ly if t < -ly else t
        aiy = ly if t > ly else t
        t = aiz + kiz * epz * dt
        t = -lz if t < -lz else t
        aiz = lz if t > lz else t
        self._ai = [aix, aiy, aiz]
        # f = m (a - g e3) (2.19); tilt and thrust limits with vertical priority
        m = self.mass
        fx, fy = m * ax, m * ay
        up = -m * (az - self.g)  # upward component of f, N
        tmin, tmax = self.thrust_min, self.thrust_max
        up_c = tmin if up < tmin else up
        up_c = tmax if up_c > tmax else up_c
        h = math.hypot(fx, fy)
        h_tilt = up_c * self._tan_tilt
        d = tmax * tmax - up_c * up_c
        h_thrust = math.sqrt(0.0 if d < 0.0 else d)
        h_max = h_thrust if h_thrust < h_tilt else h_tilt
        self.tilt_limited = h > h_tilt
        self.thrust_limited = up > tmax or (h_tilt if h_tilt < h else h) > h_thrust
        if h > h_max:
            s = h_max / h
            fx, fy = fx * s, fy * s
        return (fx, fy, -up_c)


def desired_attitude_lee(f_d, yaw_d: float):
    """Desired attitude from the desired force by Lee's rule (Eq. (2.17)); what the thesis flew.

    ``b3d = -f_d/|f_d|`` (2.17), ``b1c = (cos yaw_d, sin yaw_d, 0)``,
    ``b2d = b3d x b1c / |b3d x b1c|``, ``b1d = b2d x b3d``, ``R_d = [b1d b2d b3d]``:
    ``b1d`` is ``b1c`` projected on the plane normal to ``b3d``, so the heading of ``b1d``
    differs from ``yaw_d`` by second order in the tilt. Where ``b3d`` is parallel to
    ``b1c`` (90 deg pitch) the rule is undefined and PX4's construction is used.

    Parameters
    ----------
    f_d : array_like, shape (3,)
        Desired force, N, world NED. A zero force gives a level attitude and ``T_c = 0``.
    yaw_d : float
        Desired yaw, rad.

    Returns
    -------
    R_d : ndarray, shape (3, 3)
        Desired attitude (body FRD to NED), ``R_d e3 = b3d``.
    T_c : float
        Collective thrust ``|f_d|``, N.
    """
    fx, fy, fz = f_d.tolist() if type(f_d) is _ndarray else _floats3(f_d)
    R_d, T_c = attitude_lee_floats(fx, fy, fz, yaw_d)
    return _fromiter(R_d, float, 9).reshape(3, 3), T_c


def attitude_lee_floats(fx: float, fy: float, fz: float, yaw_d: float) -> tuple[tuple, float]:
    """:func:`desired_attitude_lee` on Python floats (Eq. (2.17), Lee's rule), no array.

    Parameters
    ----------
    fx, fy, fz : float
        Desired force, N, world NED.
    yaw_d : float
        Desired yaw, rad.

    Returns
    -------
    R_d : tuple of 9 floats
        The desired attitude, row by row.
    T_c : float
        ``|f_d|``, N.
    """
    # Hot path, plain float math. The cross products are written out, with b1c_z = 0 kept
    # in them so that signed zeros are those of the vector formula.
    # b3d = -f_d / |f_d| (2.17), T_c = |f_d|; level for a zero force
    T_c = math.sqrt(fx * fx + fy * fy + fz * fz)
    if T_c < 1e-12:
        b3x, b3y, b3z, T_c = 0.0, 0.0, 1.0, 0.0
    else:
        b3x, b3y, b3z = -fx / T_c, -fy / T_c, -fz / T_c
    cx, cy, cz = math.cos(yaw_d), math.sin(yaw_d), 0.0  # b1c
    # b2d = b3d x b1c / |b3d x b1c|
    b2x = b3y * cz - b3z * cy
    b2y = b3z * cx - b3x * cz
    b2z = b3x * cy - b3y * cx
    n2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
    if n2 < 1e-9:
        return attitude_px4_floats(fx, fy, fz, yaw_d)
    b2x, b2y, b2z = b2x / n2, b2y / n2, b2z / n2
    # b1d = b2d x b3d
    b1x = b2y * b3z - b2z * b3y
    b1y = b2z * b3x - b2x * b3z
    b1z = b2x * b3y - b2y * b3x
    # R_d = [b1d b2d b3d] (columns), row by row
    return (b1x, b2x, b3x, b1y, b2y, b3y, b1z, b2z, b3z), T_c


def desired_attitude_px4(f_d, yaw_d: float):
    """Desired attitude from the desired force as PX4's ``bodyzToAttitude`` (Eq. (2.17) for b3).

    ``src/modules/mc_pos_control/PositionControl/ControlMath.cpp``: ``body_z = -thr_sp``
    normalized (here ``b3d = -f_d/|f_d|``), ``y_C = (-sin yaw_d, cos yaw_d, 0)``,
    ``body_x = y_C x body_z`` (negated when ``body_z`` points up, i.e. inverted; set to
    ``(0, 0, 1)`` when ``body_z`` is horizontal), normalized, ``body_y = body_z x body_x``.
    ``body_x`` is normal to ``y_C``, so the Euler (ZYX) yaw of ``R_d`` is exactly ``yaw_d``
    for any tilt below 90 deg.

    Parameters
    ----------
    f_d : array_like, shape (3,)
        Desired force, N, world NED.
    yaw_d : float
        Desired yaw, rad.

    Returns
    -------
    R_d : ndarray, shape (3, 3)
    T_c : float
        ``|f_d|``, N.
    """
    fx, fy, fz = f_d.tolist() if type(f_d) is _ndarray else _floats3(f_d)
    R_d, T_c = attitude_px4_floats(fx, fy, fz, yaw_d)
    return _fromiter(R_d, float, 9).reshape(3, 3), T_c


def attitude_px4_floats(fx: float, fy: float, fz: float, yaw_d: float) -> tuple[tuple, float]:
    """:func:`desired_attitude_px4` on Python floats (Eq. (2.17) for b3, PX4's
    ``bodyzToAttitude``), no array: ``(R_d row by row as 9 floats, T_c)``."""
    # hot path, plain float math (as attitude_lee_floats); b3d = -f_d / |f_d| (2.17), level
    # for a zero force
    n = math.sqrt(fx * fx + fy * fy + fz * fz)
    if n < 1e-12:
        b3x, b3y, b3z, T_c = 0.0, 0.0, 1.0, 0.0
    else:
        b3x, b3y, b3z, T_c = -fx / n, -fy / n, -fz / n, n
    yx, yy, yz = -math.sin(yaw_d), math.cos(yaw_d), 0.0  # y_C
    # body_x = y_C x body_z, flipped when inverted, e3 when body_z is horizontal
    b1x = yy * b3z - yz * b3y
    b1y = yz * b3x - yx * b3z
    b1z = yx * b3y - yy * b3x
    if b3z < 0.0:
        b1x, b1y, b1z = -b1x, -b1y, -b1z
    if abs(b3z) < 1e-6:
        b1x, b1y, b1z = 0.0, 0.0, 1.0
    n = math.sqrt(b1x * b1x + b1y * b1y + b1z * b1z)
    b1x, b1y, b1z = b1x / n, b1y / n, b1z / n
    # body_y = body_z x body_x
    b2x = b3y * b1z - b3z * b1y
    b2y = b3z * b1x - b3x * b1z
    b2z = b3x * b1y - b3y * b1x
    return (b1x, b2x, b3x, b1y, b2y, b3y, b1z, b2z, b3z), T_c
