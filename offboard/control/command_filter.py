"""Geometric second-order command filter on SO(3) (thesis section 2.3.5, Eqs. (2.37)-(2.38)).

The filter turns a sampled desired attitude ``R_d`` (from the position controller) into a
smooth desired body rate ``w_d^f`` and its derivative, for the outer loop's feedforward::

    R_f'  = R_f S(w_f)                                              (2.37a)
    w_f'  = -omega_n^2 S^-1(skew(R_e^f)) - 2 xi omega_n w_f          (2.37b)
    R_e^f = R_d^T R_f                                               (2.38)

(2.37b) prints ``skew(R_e)``: it is the filter error ``R_e^f`` of (2.38), not the outer loop's
``R_e``. Linearized about ``R_d = I`` (section 3.1.3) with ``R_d = I + S(theta_d)`` and
``R_f = I + S(theta_f)``, ``S^-1(skew(R_e^f)) = theta_f - theta_d``, so::

    theta_f'' + 2 xi omega_n theta_f' + omega_n^2 theta_f = omega_n^2 theta_d
    F_w(s) = w_f / theta_d = s omega_n^2 / (s^2 + 2 xi omega_n s + omega_n^2)      (3.69)

i.e. the sign printed in (2.37b) is the right one (the filter is stable and ``R_f`` tracks
``R_d``); (3.68a) prints ``-omega_n^2 (theta_d - theta_d^f)``, which has the sign flipped
(it would be unstable) and must read ``+omega_n^2 (theta_d - theta_d^f)``.

Discretization
--------------
The state is the filter error as a rotation vector, ``eps = log(R_d^T R_f)``, and ``w_f``.
Between two samples the desired attitude is interpolated along the geodesic (first-order
hold): ``R_d(t) = R_d,k expm(S(u) (t - t_k))``, ``u = log(R_d,k^T R_d,k+1) / dt``. The exact
error dynamics are then::

    eps' = J_r^-1(eps) (w - expm(-S(eps)) u)          (R_e^f' = R_e^f S(w - R_e^f^T u))
    w'   = -wn^2 sin(|eps|)/|eps| eps - 2 xi wn w      ((2.37b), S^-1 skew(expm(S(eps))))

that is, the linear model of (3.68) (``eps' = w - u``, ``w' = -wn^2 eps - 2 xi wn w``) plus
remainders of second order in ``eps``. One step is a second-order exponential integrator
(ETD2RK, Cox and Matthews 2002): the linear part is integrated exactly with the closed-form
2x2 ``Phi = expm(A dt)`` (same for the three axes), the remainders by a predictor-corrector;
then ``R_f = R_d,k+1 expm(S(eps))`` (exponential map, always a rotation). A sample in which
``R_d`` moves by more than ``max_substep_angle`` (a step command) is integrated in equal
substeps along the same geodesic, so a 120 deg jump costs about 40 substeps once.

Properties (tests/test_command_filter.py):

- the linear part is unconditionally stable (discrete poles ``exp(lambda dt)`` for any
  ``omega_n dt``; it converges at ``omega_n dt = 2``, where semi-implicit Euler diverges);
- a constant ``R_d`` is an exact fixed point (the filter started on it never moves) and a
  constant-rate ``R_d = R0 expm(t S(w0))`` gives ``w_f = w0`` exactly in steady state, with
  ``S^-1(skew(R_e^f)) = -2 xi w0 / omega_n``;
- the sampled frequency response has no phase error against (3.69) and a gain error of about
  ``-(w dt)^2 / 12`` (-0.12 % at 30 rad/s and 250 Hz); semi-implicit Euler, for comparison,
  lags by about ``w dt`` rad (7 deg at 30 rad/s, 250 Hz);
- against the continuous (2.37) the error is second order in ``dt``, also at large errors
  (a 64 deg lag) and for step commands (compared with the continuous filter driven by the
  same first-order-hold ramp).

Hot path: :meth:`GeometricCommandFilter.update` runs every control step. It is written in
plain float arithmetic (no small numpy calls): ``R_d`` is read with ``tolist()`` and the state
is kept as Python floats; the logarithm of the sample-to-sample rotation is written out
inline, both remainder evaluations of the ETD2 step share one plain-float function
(``_remainder``, as law.c's ``filter_remainder``), the step's coefficients of ``|eps|``
(:func:`offboard.control.so3.jacobian_coefficients`) serve both ``expm(S(eps))`` and the next
step's remainders, ``R_f`` and ``dw_f`` are formed once per sample (not per substep), and the
three outputs are views of one (5, 3) array.
:meth:`GeometricCommandFilter.update_floats` is the same step on Python floats (no array in
or out), for a caller that chains the stages itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .so3 import jacobian_coefficients, logm_floats, rt_mul_flat

__all__ = ["GeometricCommandFilter"]


_ndarray = np.ndarray
_fromiter = np.fromiter
_PI2 = math.pi * math.pi
#: ``(sin(th)/th, (1 - cos th)/th^2, 1/th^2 - (1 + cos th)/(2 th sin th))`` at ``th = 0``
#: (the series of :meth:`GeometricCommandFilter._advance` at ``th^2 = 0``)
_RC0 = (1.0, 0.5, 1.0 / 12.0)


def _rows(R) -> list[list[float]]:
    """A 3x3 matrix that is not exactly an ``ndarray`` (nested sequences) as Python floats.

    The hot path reads an ``ndarray`` with ``R.tolist()`` and calls this for anything else.
    """
    if isinstance(R, _ndarray):  # a subclass
        return np.asarray(R, dtype=float).tolist()
    return [[float(v) for v in row] for row in R]


def _vec(w) -> list[float]:
    try:
        return w.tolist()
    except AttributeError:
        return [float(v) for v in w]


def _remainder(ex: float, ey: float, ez: float, cx: float, cy: float, cz: float, ux: float, uy: float,
               uz: float, s: float, cb: float, cj: float) -> tuple[float, float, float]:
    """The remainder of the ``eps'`` equation at ``(eps, w) = (e, c)`` for the desired rate ``u``:
    ``J_r^-1(e) (c - expm(-S(e)) u) - (c - u)``, with ``s, cb, cj`` of ``|e|``
    (:func:`offboard.control.so3.jacobian_coefficients`), written out (both evaluations of
    :meth:`GeometricCommandFilter._advance`; ``filter_remainder`` in offboard/native/law.c)."""
    px = ey * uz - ez * uy  # e x u
    py = ez * ux - ex * uz
    pz = ex * uy - ey * ux
    qx = ey * pz - ez * py  # e x (e x u)
    qy = ez * px - ex * pz
    qz = ex * py - ey * px
    rx, ry, rz = cx - ux, cy - uy, cz - uz  # c - u
    vx = rx + s * px - cb * qx  # v = c - expm(-S(e)) u
    vy = ry + s * py - cb * qy
    vz = rz + s * pz - cb * qz
    px = ey * vz - ez * vy  # e x v
    py = ez * vx - ex * vz
    pz = ex * vy - ey * vx
    qx = ey * pz - ez * py  # e x (e x v)
    qy = ez * px - ex * pz
    qz = ex * py - ey * px
    return vx + 0.5 * px + cj * qx - rx, vy + 0.5 * py + cj * qy - ry, vz + 0.5 * pz + cj * qz - rz


class GeometricCommandFilter:
    """Second-order geometric command filter of Eqs. (2.37)-(2.38).

    Parameters
    ----------
    omega_n : float
        Natural frequency, rad/s (thesis: 20 rad/s in section 6.2.2, 30 rad/s in 6.2.4).
    xi : float, optional
        Damping ratio (thesis: 1, critically damped).
    max_substep_angle : float, optional
        Largest desired-attitude change (rad) integrated in one step; bigger jumps of
        ``R_d`` between two samples are split into substeps (default 0.05 rad).

    Notes
    -----
    ``update`` returns the filtered attitude ``R_f = R_d^f``, the body-frame rate
    ``w_f = w_d^f`` (rad/s) and its derivative ``dw_f`` (rad/s^2). Per DESIGN.md the outer
    loop should take ``R_e`` from the *unfiltered* ``R_d`` and use only ``w_f`` and ``dw_f``
    from this filter as the feedforward ``w_d``, ``dw_d``. The three arrays are new on every
    call (views of one (5, 3) array); writing into them does not affect the filter.

    The first ``update`` after construction (without ``reset``) initializes the filter on the
    given ``R_d`` with zero rate, so there is no start-up transient. See the module docstring
    for the discretization (exponential integrator, exact on the linearization, second order
    on (2.37), first-order hold of ``R_d`` between samples, stable for any ``omega_n dt``).
    """

    def __init__(self, omega_n: float, xi: float = 1.0, max_substep_angle: float = 0.05) -> None:
        omega_n = float(omega_n)
        xi = float(xi)
        if not (omega_n > 0.0 and math.isfinite(omega_n)):
            raise ValueError(f"omega_n must be a positive finite rad/s, got {omega_n}")
        if not (xi > 0.0 and math.isfinite(xi)):
            raise ValueError(f"xi must be positive and finite, got {xi}")
        self.omega_n = omega_n
        self.xi = xi
        self._wn2 = omega_n * omega_n
        self._2xwn = 2.0 * xi * omega_n
        max_substep_angle = float(max_substep_angle)
        if not max_substep_angle > 0.0:
            raise ValueError(f"max_substep_angle must be positive, got {max_substep_angle}")
        self.max_substep_angle = max_substep_angle
        self._sub2 = max_substep_angle * max_substep_angle
        self._coefs: dict[float, tuple[float, ...]] = {}  # step -> transition coefficients
        self._out: tuple[float, ...] | None = None  # outputs (R_f row-major, w_f, dw_f): 15 floats
        self._Rd: tuple[float, ...] | None = None  # last R_d sample, 9 floats row by row
        self._eps: tuple[float, float, float] = (0.0, 0.0, 0.0)  # log(R_d^T R_f), rad, at the current state
        self._rc: tuple[float, float, float] = _RC0  # remainder coefficients (s, cb, cj) of the current eps
        self._w: tuple[float, ...] = (0.0, 0.0, 0.0)  # w_f, rad/s

    # ------------------------------------------------------------------ state
    @property
    def initialized(self) -> bool:
        """True once ``reset`` or a first ``update`` has set the state."""
        return self._out is not None

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Current ``(R_f, w_f)`` (copies); raises if the filter is not initialized."""
        if self._out is None:
            raise RuntimeError("filter not initialized: call reset() or update() first")
        return np.array(self._out[:9]).reshape(3, 3), np.array(self._w)

    def reset(self, R_d: np.ndarray | Sequence[Sequence[float]], w: np.ndarray | Sequence[float] | None = None) -> None:
        """Set ``R_f := R_d`` and ``w_f := w`` (rad/s, body) or zero.

        ``R_d`` is also taken as the previous desired-attitude sample for the first-order
        hold of the next ``update``.
        """
        rows = R_d.tolist() if type(R_d) is _ndarray else _rows(R_d)
        R = [[float(v) for v in row] for row in rows]
        if len(R) != 3 or any(len(row) != 3 for row in R):
            raise ValueError("R_d must be 3x3")
        w3 = (0.0, 0.0, 0.0) if w is None else tuple(float(v) for v in _vec(w))
        if len(w3) != 3:
            raise ValueError("w must have 3 components")
        self._Rd = (*R[0], *R[1], *R[2])
        self._eps = (0.0, 0.0, 0.0)
        self._rc = _RC0
        self._w = w3
        # (2.37b) at the reset state: the error is zero, only the damping term remains.
        c = self._2xwn
        self._out = (*R[0], *R[1], *R[2], *w3, -c * w3[0], -c * w3[1], -c * w3[2])

    def _outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(R_f, w_f, dw_f)``: views of one (5, 3) array made from ``self._out``."""
        # numpy's stubs refuse the builtin float as a dtype (the same float64); _out is set by reset()
        out = _fromiter(self._out, float, 15).reshape(5, 3)  # type: ignore[type-var, arg-type]
        return out[0:3], out[3], out[4]

    # ------------------------------------------------------------ discretization
    def _transition(self, dt: float) -> tuple[float, ...]:
        """Closed-form coefficients of one exponential-integrator step of length ``dt``.

        Linear part ``A = [[0, 1], [-wn^2, -2 xi wn]]`` (linearized (2.37), (3.68)), input
        ``B = (-1, 0)`` (the desired rate), nonlinear remainder entering ``G = (0, 1)``:

        - ``Phi = expm(A dt) = exp(tau dt/2) [(C - tau/2 S) I + S A]`` (2x2, trace ``tau``,
          ``mu^2 = tau^2/4 - det A``, ``C = cosh(mu dt)``, ``S = sinh(mu dt)/mu``);
        - ``Gamma = A^-1 (Phi - I) B``, ``Gamma_N = A^-1 (Phi - I) G`` (input held over the step);
        - ``A^-2 (Phi - I - dt A) / dt`` times ``(1, 0)`` and ``G`` (ETD2 corrector: the
          remainders varying linearly over the step).

        The remainder in ``eps'`` enters through ``(1, 0) = -B``, so its ETD1 coefficient is
        ``-Gamma``.
        """
        wn2, c = self._wn2, self._2xwn
        tau = -c
        mu2 = 0.25 * tau * tau - wn2  # wn^2 (xi^2 - 1)
        x = mu2 * dt * dt
        if abs(x) < 1e-8:
            C = 1.0 + 0.5 * x
            S = dt * (1.0 + x / 6.0)
        elif mu2 > 0.0:
            mu = math.sqrt(mu2)
            C = math.cosh(mu * dt)
            S = math.sinh(mu * dt) / mu
        else:
            mu = math.sqrt(-mu2)
            C = math.cos(mu * dt)
            S = math.sin(mu * dt) / mu
        g = math.exp(0.5 * tau * dt)
        d = C - 0.5 * tau * S
        p11 = g * d
        p12 = g * S
        p21 = -g * S * wn2
        p22 = g * (d + S * tau)

        def ainv(x1: float, x2: float) -> tuple[float, float]:
            # A^-1 = [[-2 xi wn, -1], [wn^2, 0]] / wn^2
            return ((-c * x1 - x2) / wn2, x1)

        g1, g2 = ainv(1.0 - p11, -p21)  # (Phi - I) B, B = (-1, 0): the desired rate
        n1, n2 = ainv(p12, p22 - 1.0)  # (Phi - I) G, G = (0, 1): remainder in w'
        if max(self.omega_n, c) * dt > 0.01:
            l1, l2 = ainv(*ainv(p11 - 1.0, p21 + dt * wn2))  # (Phi - I - dt A) (1, 0)
            m1, m2 = ainv(*ainv(p12 - dt, p22 - 1.0 + dt * c))  # (Phi - I - dt A) (0, 1)
            l1, l2, m1, m2 = l1 / dt, l2 / dt, m1 / dt, m2 / dt
        else:
            # short steps (substeps of a jump): Phi - I - dt A cancels, use the series
            # A^-2 (Phi - I - dt A) / dt = dt sum_k (A dt)^k / (k + 2)!
            a12, a21, a22 = dt, -wn2 * dt, -c * dt
            t11, t12, t21, t22 = 1.0, 0.0, 0.0, 1.0
            s11 = s12 = s21 = s22 = 0.0
            fac = 2.0
            for k in range(8):
                s11 += t11 / fac
                s12 += t12 / fac
                s21 += t21 / fac
                s22 += t22 / fac
                t11, t12, t21, t22 = (
                    t12 * a21,
                    t11 * a12 + t12 * a22,
                    t22 * a21,
                    t21 * a12 + t22 * a22,
                )
                fac *= k + 3
            l1, l2, m1, m2 = dt * s11, dt * s21, dt * s12, dt * s22
        return (p11, p12, p21, p22, g1, g2, n1, n2, l1, l2, m1, m2)

    # -------------------------------------------------------------------- step
    def update(self, R_d: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance the filter (2.37)-(2.38) by ``dt`` towards the new sample ``R_d``.

        Parameters
        ----------
        R_d : ndarray, shape (3, 3)
            Desired attitude at the end of the step (body -> world).
        dt : float
            Step, s (> 0). Ignored on the initializing first call.

        Returns
        -------
        R_f : ndarray, shape (3, 3)
            Filtered desired attitude ``R_d^f``.
        w_f : ndarray, shape (3,)
            Filtered desired body rate ``w_d^f``, rad/s.
        dw_f : ndarray, shape (3,)
            Its derivative from (2.37b) at the new state, rad/s^2.
        """
        if self._out is None:
            self.reset(R_d)
            return self._outputs()
        (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = R_d.tolist() if type(R_d) is _ndarray else _rows(R_d)
        vals = self.update_floats((d00, d01, d02, d10, d11, d12, d20, d21, d22), dt)
        out = _fromiter(vals, float, 15).reshape(5, 3)  # as _outputs
        return out[0:3], out[3], out[4]

    def update_floats(self, R_d, dt: float) -> tuple[float, ...]:
        """:meth:`update` on Python floats: the same step, the same numbers, no array.

        Parameters
        ----------
        R_d : sequence of 9 floats
            Desired attitude at the end of the step, row by row.
        dt : float
            Step, s (> 0). Ignored on the initializing first call.

        Returns
        -------
        tuple of 15 floats
            ``R_f`` row by row (9), ``w_f`` (3, rad/s) and ``dw_f`` (3, rad/s^2).
        """
        if self._out is None:
            d00, d01, d02, d10, d11, d12, d20, d21, d22 = R_d
            self.reset([[d00, d01, d02], [d10, d11, d12], [d20, d21, d22]])
            return self._out  # type: ignore[return-value]  # reset() has set it
        if not dt > 0.0:
            raise ValueError(f"dt must be positive, got {dt}")
        # hot path, plain float math (see the module docstring)
        d00, d01, d02, d10, d11, d12, d20, d21, d22 = R_d
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = self._Rd  # type: ignore[misc]  # set by reset()
        # delta = log(M), M = R_d,k^T R_d,k+1: desired rotation over the step (first-order
        # hold). theta = atan2(sin, cos) (acos loses half the digits near 0); near a half
        # turn the skew part no longer gives the axis and so3.logm_so3 is used.
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = M = rt_mul_flat(self._Rd, R_d)
        c = 0.5 * (m00 + m11 + m22 - 1.0)  # cos(theta)
        if c < -0.9:
            dx, dy, dz = logm_floats(*M)
        else:
            vx, vy, vz = m21 - m12, m02 - m20, m10 - m01
            s = 0.5 * math.sqrt(vx * vx + vy * vy + vz * vz)  # sin(theta)
            th = math.atan2(s, c)
            f = 0.5 + th * th / 12.0 if th < 1e-5 else 0.5 * th / s
            dx, dy, dz = f * vx, f * vy, f * vz
        # desired body rate of the ramp R_d(t) = R_d,k expm(S(u) (t - t_k))
        v = 1.0 / dt
        ux, uy, uz = dx * v, dy * v, dz * v
        ang2 = dx * dx + dy * dy + dz * dz
        if ang2 <= self._sub2:
            a, b = self._advance(ux, uy, uz, dt)
        else:
            # a jump of R_d: integrate the same ramp in m substeps of at most
            # max_substep_angle (the error dynamics involve the ramp only through u)
            m = int(math.ceil(math.sqrt(ang2) / self.max_substep_angle))
            h = dt / m
            for _ in range(m):
                a, b = self._advance(ux, uy, uz, h)
        self._Rd = (d00, d01, d02, d10, d11, d12, d20, d21, d22)
        # R_f = R_d,k+1 expm(S(eps)), expm(S(eps)) = I + a S(eps) + b S(eps)^2 (Eq. (2.2))
        x, y, z = self._eps
        xx, yy, zz = x * x, y * y, z * z
        bx_ = b * x
        bxy, bxz, byz = bx_ * y, bx_ * z, b * y * z
        ax, ay, az = a * x, a * y, a * z
        E00 = 1.0 - b * (yy + zz)
        E11 = 1.0 - b * (xx + zz)
        E22 = 1.0 - b * (xx + yy)
        E01, E10 = bxy - az, bxy + az
        E02, E20 = bxz + ay, bxz - ay
        E12, E21 = byz - ax, byz + ax
        wx, wy, wz = self._w
        # (2.37b) at the new state: S^-1(skew(expm(S(eps)))) = sin(th)/th eps = a eps
        c, g = self._2xwn, -self._wn2 * a
        vals = self._out = (
            d00 * E00 + d01 * E10 + d02 * E20,  # R_f, row-major
            d00 * E01 + d01 * E11 + d02 * E21,
            d00 * E02 + d01 * E12 + d02 * E22,
            d10 * E00 + d11 * E10 + d12 * E20,
            d10 * E01 + d11 * E11 + d12 * E21,
            d10 * E02 + d11 * E12 + d12 * E22,
            d20 * E00 + d21 * E10 + d22 * E20,
            d20 * E01 + d21 * E11 + d22 * E21,
            d20 * E02 + d21 * E12 + d22 * E22,
            wx, wy, wz,  # w_f
            g * x - c * wx, g * y - c * wy, g * z - c * wz,  # dw_f
        )
        return vals

    def _advance(self, ux: float, uy: float, uz: float, h: float) -> tuple[float, float]:
        """One ETD2 step of length ``h`` of ``(eps, w_f)`` for the desired rate ``u`` (rad/s).

        Nonlinear remainders of (2.37)-(2.38) in log coordinates ``eps = log(R_d^T R_f)``:
        with ``R_d' = R_d S(u)`` the exact error dynamics are
        ``eps' = J_r^-1(eps) (w - expm(-S(eps)) u)`` and
        ``w' = -wn^2 sin(th)/th eps - 2 xi wn w`` (``th = |eps|``). The remainders
        ``N(eps, w) = (eps' - (w - u), w' - (-wn^2 eps - 2 xi wn w))`` are what the linear model
        ``eps' = w - u, w' = -wn^2 eps - 2 xi wn w`` leaves out: the first is of order
        ``|eps| |w|``, ``|eps| |u|`` (zero when ``eps``, ``w`` and ``u`` are parallel), the
        second of order ``|eps|^3``. They are evaluated twice per step, at the start
        (``E, W``) and at the predictor (``F, V``), by :func:`_remainder` (plain floats) with::

            expm(-S(eps)) u = u - s eps x u + cb eps x (eps x u)
            J_r^-1(eps) v   = v + 1/2 eps x v + cj eps x (eps x v)
            s = sin(th)/th, cb = (1 - cos th)/th^2, cj = 1/th^2 - (1 + cos th)/(2 th sin th)

        (series below ``th^2 = 1e-4``). ``s``, ``cb``, ``cj`` at the start of a step are those
        computed at the end of the previous one (``self._rc``), together with the Rodrigues
        coefficients of ``expm(S(eps))`` (Eq. (2.2)), which share ``th``.

        Returns
        -------
        a, b : float
            ``sin(th)/th`` and ``(1 - cos th)/th^2`` of the new ``eps``, for
            ``R_f = R_d expm(S(eps))``.
        """
        coef = self._coefs.get(h)
        if coef is None:
            if len(self._coefs) > 8:
                self._coefs.clear()
            coef = self._coefs[h] = self._transition(float(h))
        p11, p12, p21, p22, g1, g2, n1, n2, l1, l2, m1, m2 = coef
        wn2 = self._wn2
        # state: eps = log(R_d^T R_f) (rad) and w_f, at the start of the step
        ex, ey, ez = self._eps
        wx, wy, wz = self._w
        # --- remainders at the start of the step: (E, W) = N(eps, w)
        s, cb, cj = self._rc
        Ex, Ey, Ez = _remainder(ex, ey, ez, wx, wy, wz, ux, uy, uz, s, cb, cj)
        f = wn2 * (1.0 - s)
        Wx, Wy, Wz = f * ex, f * ey, f * ez
        # predictor: exact linear step with u and the remainders held (ETD1)
        ix, iy, iz = ux - Ex, uy - Ey, uz - Ez  # input of the eps' equation, held
        bx = p11 * ex + p12 * wx + g1 * ix + n1 * Wx
        by = p11 * ey + p12 * wy + g1 * iy + n1 * Wy
        bz = p11 * ez + p12 * wz + g1 * iz + n1 * Wz
        cx = p21 * ex + p22 * wx + g2 * ix + n2 * Wx
        cy = p21 * ey + p22 * wy + g2 * iy + n2 * Wy
        cz = p21 * ez + p22 * wz + g2 * iz + n2 * Wz
        # --- remainders at the predictor: (F, V) = N(b, c), same formulas
        s, cb, cj = jacobian_coefficients(bx * bx + by * by + bz * bz)
        Fx, Fy, Fz = _remainder(bx, by, bz, cx, cy, cz, ux, uy, uz, s, cb, cj)
        f = wn2 * (1.0 - s)
        # corrector: remainders varying linearly over the step (ETD2), increments F - E, V - W
        Fx, Fy, Fz = Fx - Ex, Fy - Ey, Fz - Ez
        Vx, Vy, Vz = f * bx - Wx, f * by - Wy, f * bz - Wz
        x = bx + l1 * Fx + m1 * Vx
        y = by + l1 * Fy + m1 * Vy
        z = bz + l1 * Fz + m1 * Vz
        wx = cx + l2 * Fx + m2 * Vx
        wy = cy + l2 * Fy + m2 * Vy
        wz = cz + l2 * Fz + m2 * Vz
        # keep |eps| <= pi (same rotation; (2.37b) is unchanged by the wrap)
        th2 = x * x + y * y + z * z
        if th2 > _PI2:
            k = 1.0 - 2.0 * math.pi / math.sqrt(th2)
            x, y, z = k * x, k * y, k * z
            th2 = x * x + y * y + z * z
        # th = |eps|: remainder coefficients of the next step and Rodrigues' a, b (a = s and
        # b = cb where both are the closed forms; Rodrigues' series is used below 1e-12)
        s, cb, cj = jacobian_coefficients(th2)
        if th2 < 1e-12:
            a = 1.0 - th2 / 6.0
            b = 0.5 - th2 / 24.0
        elif th2 < 1e-4:
            th = math.sqrt(th2)
            a = math.sin(th) / th
            b = (1.0 - math.cos(th)) / th2
        else:
            a, b = s, cb
        self._rc = (s, cb, cj)
        self._eps = (x, y, z)
        self._w = (wx, wy, wz)
        return a, b
