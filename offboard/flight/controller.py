"""The whole per-step control law of a flight (pure: no I/O, no clock, no MAVLink).

One :meth:`FlightController.step` is DESIGN.md's "Data flow"::

    setpoint (trajectory, take-off ramp, ...)           p_d, v_d, a_d, yaw_d
    -> position controller, + the airframe's drag      f_d                        (2.16)-(2.19)
    -> desired attitude (Lee's rule | PX4's)           R_d, T_c = |f_d|            (2.17)
    -> geometric command filter on R_d                 (R_d^f, w_d^f, dw_d^f)      (2.37)-(2.38)
    -> outer loop, R_e = R_d^T R with the UNFILTERED R_d
       (hierarchical: gamma_R of Prop. 2.2, (2.23), (2.30) | geodesic: (4.20)-(4.24))
       feedforward w_d = w_d^f, dw_d = dw_d^f (feedforward off: w_d = dw_d = 0)
                                                       w_v, dw_v                   (2.23)
    -> body-rate mode: w_v clamped to the envelope, thrust T_c / (4 T_max) clamped to 0..1
       torque mode:    + the inner 2-DOF rate PID (2.36) at the control rate -> torque -1..1

The position controller is designed on the model (2.19), ``m v' = m g e3 - R C_p R^T v
- c_a |v| v + f_d + d``: the drag terms of the airframe file are known, so they are fed forward
(``f_d += R C_p R^T v + c_a |v| v``, measured ``R`` and ``v``; ``drag_compensation``). The
thesis's position controller (an MRAC + L1 augmentation, section 6.2.2) compensates them
adaptively; the plain PID of DESIGN.md does not, and then on the 2.5 rad/s circle the attitude
lag of the no-feedforward case happens to push forward against the drag (it rotates the
centripetal force backwards), so that feedforward stops paying: with the ANT-X airframe file,
r = 1 m, the RMS position error is 12.6 cm with and 11.9 cm without feedforward; with the drag
fed forward 12.5 cm and 22.7 cm (the thesis's Table 6.6: 5.83 and 12.26 cm). The yaw steps of
section 6.2.4 change by less than 1 point of overshoot and 1 cm of max |x|.

What DESIGN.md's reference simulation of chapter 6 showed decides two choices here: the outer
loop's ``R_e`` is taken from the unfiltered ``R_d`` (the command filter only supplies the
feedforward; with ``R_e`` from ``R_d^f`` the comparison of Table 6.8 reverses), and ``R_d`` is
built by Lee's rule by default (PX4's ``bodyzToAttitude`` raises the 30 deg overshoots of
both laws to 30-40 %). The geodesic law drops the yaw feedforward (mask ``(1, 1, 0)``,
section 6.2.4).

Units: SI, world NED, body FRD, quaternion ``(w, x, y, z)`` body -> world.
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple, Sequence

import numpy as np

from offboard.control.command_filter import GeometricCommandFilter
from offboard.control.inner_loop import RatePID
from offboard.control.outer_loop import GeodesicOuterLoop, HierarchicalOuterLoop, Prop22Warning
from offboard.control.position import PositionController, desired_attitude_lee, desired_attitude_px4

__all__ = ["Command", "FlightController", "quat_to_rows", "rows_to_euler", "quat_to_euler"]

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_ndarray = np.ndarray
_tuple_new = tuple.__new__  # builds a Command without its Python-level __new__ (hot path)
_sqrt, _asin, _atan2 = math.sqrt, math.asin, math.atan2


class Command(NamedTuple):
    """Output of one control step and everything the flight log needs from it.

    Attributes
    ----------
    w_v : ndarray, shape (3,)
        Body-rate setpoint (2.23a), rad/s FRD, clamped to the envelope.
    thrust_norm : float
        Collective thrust ``T_c / (4 T_max)``, clamped to [0, 1].
    torque_norm : ndarray or None, shape (3,)
        Torque mode: rate-PID (2.36) output, normalized -1..1 (clamped); None in body-rate mode.
    R_d : ndarray, shape (3, 3)
        Desired attitude from the position controller (unfiltered; ``R_e = R_d^T R``).
    R_f : ndarray, shape (3, 3)
        Command-filter attitude ``R_d^f`` (2.37a).
    w_d, dw_d : ndarray, shape (3,)
        Feedforward actually used, rad/s and rad/s^2 (zeros with feedforward off).
    dw_v : ndarray, shape (3,)
        Derivative of ``w_v`` (2.23b), rad/s^2.
    gamma : ndarray, shape (3,)
        Attitude stabilizer ``gamma_R(R_e)``, rad/s.
    R_e : ndarray, shape (3, 3)
        Attitude error ``R_d^T R`` (2.21a).
    att_err : float
        Attitude error index ``||R_e - I||_F / 4`` (5.3), in [0, 0.707].
    f_d : ndarray, shape (3,)
        Desired force, N, world NED.
    T_c : float
        ``|f_d|``, N (before the normalization clamp).
    euler_d : tuple of 3 floats
        Roll, pitch, yaw (rad) of the unfiltered ``R_d``.
    p_d, v_d : ndarray, shape (3,)
        Position (m) and velocity (m/s) setpoint, NED.
    yaw_sp : float
        The setpoint's yaw ``yaw_d``, rad (not wrapped).
    rate_clamped : bool
        ``w_v`` was clamped to the envelope.
    """

    w_v: np.ndarray
    thrust_norm: float
    torque_norm: np.ndarray | None
    R_d: np.ndarray
    R_f: np.ndarray
    w_d: np.ndarray
    dw_d: np.ndarray
    dw_v: np.ndarray
    gamma: np.ndarray
    R_e: np.ndarray
    att_err: float
    f_d: np.ndarray
    T_c: float
    euler_d: tuple
    p_d: np.ndarray
    v_d: np.ndarray
    yaw_sp: float
    rate_clamped: bool


def quat_to_rows(q: Sequence[float]) -> list[list[float]]:
    """Rotation matrix (nested lists) of a quaternion ``(w, x, y, z)``, normalized first (Eq. (A.3))."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


def rows_to_euler(R) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (PX4's ZYX), nested lists or array."""
    if type(R) is _ndarray:  # Python floats: indexing an array makes numpy scalars (slow)
        R = R.tolist()
    r20 = R[2][0]
    pitch = _asin(-1.0 if r20 > 1.0 else (1.0 if r20 < -1.0 else -r20))
    return _atan2(R[2][1], R[2][2]), pitch, _atan2(R[1][0], R[0][0])


def quat_to_euler(q: Sequence[float]) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad, PX4's ZYX) of a quaternion ``(w, x, y, z)``: Eq. (A.3), then the angles.

    The same floating-point operations as ``rows_to_euler(quat_to_rows(q))`` (hence the same
    bits), computing only the five matrix entries the angles need.
    """
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = _sqrt(w * w + x * x + y * y + z * z) or 1.0
    w, x, y, z = w / n, x / n, y / n, z / n
    r20 = 2 * (x * z - w * y)
    pitch = _asin(-1.0 if r20 > 1.0 else (1.0 if r20 < -1.0 else -r20))
    return (_atan2(2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), pitch,
            _atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


class FlightController:
    """The per-step law of a flight (see the module docstring).

    Parameters
    ----------
    config : offboard.flight.config.FlightConfig
        The flight (its ``control``, ``trajectory`` and ``safety`` sections are used).
    airframe : offboard.vehicles.airframe.Airframe, optional
        Mass and ``T_max`` (thrust scaling); default ``config.airframe``.
    saturation : float, optional
        Usable fraction of ``T_max`` the thrust limit of the position controller refers to
        (``control.position.thrust_max`` is a fraction of ``4 T_max saturation``). Default: the
        airframe's; ``offboard fly --mock`` passes the mock's ``mock.saturation``.
    trajectory : callable, optional
        ``gen(t) -> Setpoint`` for the experiment; default ``make_trajectory(config.trajectory)``.
    drag_compensation : bool, optional
        Feed the airframe's drag of (2.19) forward (module docstring). Default: the flight
        file's ``control.position.drag_compensation`` if it has one, else True.

    Notes
    -----
    The position controller's integral clamp: the flight file gives ``i_limit`` as a clamp of
    the position-error integral (m s); :class:`~offboard.control.position.PositionController`
    clamps the integral *acceleration* ``ki int e`` (m/s^2), so it receives ``ki * i_limit``.
    """

    def __init__(self, config, airframe=None, saturation: float | None = None, trajectory=None,
                 drag_compensation: bool | None = None):
        af = config.airframe if airframe is None else airframe
        if af is None:
            from offboard.vehicles.airframe import load_airframe

            af = load_airframe(None)
        self.config = config
        self.airframe = af
        c = config.control
        self.rate_hz = float(c.rate_hz)
        self.dt_nominal = 1.0 / self.rate_hz
        self.T_max = float(af.T_max)
        self._inv_4tmax = 1.0 / (4.0 * self.T_max)
        self.saturation = float(af.saturation if saturation is None else saturation)
        pc = c.position
        ki = np.asarray(pc.ki, dtype=float)
        self.position = PositionController(
            af.mass, kp=pc.kp, kd=pc.kd, ki=pc.ki, tilt_max=pc.tilt_max,
            thrust_max=pc.thrust_max * 4.0 * self.T_max * self.saturation, g=af.g,
            i_limit=ki * float(pc.i_limit),
        )
        if drag_compensation is None:
            drag_compensation = bool(getattr(pc, "drag_compensation", True))
        self.drag_compensation = bool(drag_compensation)
        self._inv_m = 1.0 / float(af.mass)
        self._Cp = tuple(float(x) for x in af.C_p)
        self._ca = float(af.c_a)
        self.attitude_rule = c.attitude_rule
        self._desired = desired_attitude_lee if c.attitude_rule == "lee" else desired_attitude_px4
        self.filter = GeometricCommandFilter(c.command_filter.omega_n, c.command_filter.xi)
        self.feedforward = bool(c.feedforward)
        self.law = c.law
        if c.law == "hierarchical":
            with warnings.catch_warnings():
                # Table 6.4's (3, 3, 17) has equal eigenvalues: load_flight reported it already.
                warnings.simplefilter("ignore", Prop22Warning)
                self.outer = HierarchicalOuterLoop(c.hierarchical.K_r_matrix)
        elif c.law == "geodesic":
            g = c.geodesic
            self.outer = GeodesicOuterLoop(g.k2, g.k_max, g.k_min, n=g.n, axis=(0.0, 0.0, 1.0),
                                           feedforward_mask=g.feedforward_mask)
        else:
            raise ValueError(f"unknown law {c.law!r}")
        s = config.safety
        self.max_rate = float(s.max_rate)
        self.setpoint_mode = c.setpoint_mode
        self.inner = None
        self._alloc = None
        if c.setpoint_mode == "torque":
            i = c.inner
            self.inner = RatePID(i.Kp, i.Ki, i.Kd, i.N, self.dt_nominal, i_limit=i.i_limit,
                                 anti_windup=i.anti_windup)
            if i.anti_windup == "px4":
                from offboard.control.allocation import XAllocation

                self._alloc = XAllocation(af.arm, af.k_yaw, af.T_max, saturation=self.saturation,
                                          mass=af.mass, g=af.g)
        if trajectory is None:
            from offboard.flight.trajectory import make_trajectory

            trajectory = make_trajectory(config.trajectory)
        self.trajectory = trajectory
        self.landed = False  # torque mode: hold the rate integrator on the ground (PX4)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the integrators and the filter (at take-off): position integral, filter, rate PID."""
        self.position.reset()
        self.filter = GeometricCommandFilter(self.filter.omega_n, self.filter.xi)
        if self.inner is not None:
            self.inner.reset()

    def hover_command_thrust(self) -> float:
        """Normalized thrust that holds the weight, ``m g / (4 T_max)``."""
        return self.airframe.mass * self.airframe.g * self._inv_4tmax

    # ------------------------------------------------------------------ step
    def step(self, state, t: float, dt: float, setpoint=None) -> Command:
        """One control step.

        Parameters
        ----------
        state
            Anything with ``p``, ``v`` (NED m, m/s), ``q`` (w, x, y, z) and ``w`` (rad/s FRD),
            e.g. :class:`~offboard.flight.transport.base.StateSample`.
        t : float
            Time of the trajectory (s since the experiment start) when ``setpoint`` is None.
        dt : float
            Time since the previous step, s (vehicle clock); clamped to
            ``[0.1, 10] / rate_hz`` so that a lost sample or a repeated stamp cannot
            destabilize the filter and the integrators.
        setpoint : Setpoint, optional
            Use this instead of the trajectory (take-off ramp, hold, landing).

        Returns
        -------
        Command
        """
        dtn = self.dt_nominal
        if not dt >= 0.1 * dtn:
            dt = 0.1 * dtn
        elif dt > 10.0 * dtn:
            dt = 10.0 * dtn
        sp = self.trajectory(t) if setpoint is None else setpoint
        p_d, v_d = sp.p_d, sp.v_d
        R = quat_to_rows(state.q)
        a_d = sp.a_d
        if self.drag_compensation:
            a_d = self._drag_feedforward(R, state.v, a_d)
        f_d = self.position.update(state.p, state.v, p_d, v_d, a_d, dt)
        R_d, T_c = self._desired(f_d, sp.yaw_d)
        if self.feedforward:
            R_f, w_d, dw_d = self.filter.update(R_d, dt)
        else:
            R_f, w_d, dw_d = R_d, _ZERO3, _ZERO3
        out = self.outer(R, state.w, R_d, w_d, dw_d)
        wv = out.w_v
        m = self.max_rate
        a, b, c = wv.tolist()
        clamped = False
        if a > m or a < -m or b > m or b < -m or c > m or c < -m:
            clamped = True
            a = m if a > m else (-m if a < -m else a)
            b = m if b > m else (-m if b < -m else b)
            c = m if c > m else (-m if c < -m else c)
            wv = np.array((a, b, c))
        th = T_c * self._inv_4tmax
        th = 0.0 if th < 0.0 else (1.0 if th > 1.0 else th)
        torque = None
        if self.inner is not None:
            sat_pos = sat_neg = None
            if self._alloc is not None and self._last_torque is not None:
                rep = self._alloc.allocate_report(T_c, self._last_torque * self._alloc.torque_unit)
                sat_pos, sat_neg = rep.saturation_pos, rep.saturation_neg
            u = self.inner.update(wv, state.w, sat_pos, sat_neg, landed=self.landed)
            x, y, z = u.tolist() if type(u) is _ndarray else (float(u[0]), float(u[1]), float(u[2]))
            # np.clip(u, -1, 1) in plain floats (NaN kept, as np.clip does)
            torque = np.array((-1.0 if x < -1.0 else (1.0 if x > 1.0 else x),
                               -1.0 if y < -1.0 else (1.0 if y > 1.0 else y),
                               -1.0 if z < -1.0 else (1.0 if z > 1.0 else z)))
            self._last_torque = torque
        Re = out.R_e
        # index (5.3) from the trace, ||R_e - I||_F^2 = 6 - 2 tr(R_e); item() reads Python floats
        x = 6.0 - 2.0 * (Re.item(0) + Re.item(4) + Re.item(8))
        att_err = 0.25 * _sqrt(0.0 if 0.0 > x else x)  # = max(x, 0.0), NaN kept
        return _tuple_new(Command, (wv, th, torque, R_d, R_f, w_d, dw_d, out.dw_v, out.gamma, Re, att_err, f_d,
                                    T_c, rows_to_euler(R_d), p_d, v_d, float(sp.yaw_d), clamped))

    _last_torque = None

    def _drag_feedforward(self, R, v, a_d) -> tuple[float, float, float]:
        """``a_d + (R C_p R^T v + c_a |v| v) / m``: the drag of (2.12), (2.14) in (2.19), m/s^2 NED."""
        vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
        # an ndarray (the trajectories' a_d) read at once: indexing it makes numpy scalars
        ax, ay, az = a_d.tolist() if type(a_d) is _ndarray else (float(a_d[0]), float(a_d[1]), float(a_d[2]))
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        cx, cy, cz = self._Cp
        bx = cx * (r00 * vx + r10 * vy + r20 * vz)  # C_p R^T v, body
        by = cy * (r01 * vx + r11 * vy + r21 * vz)
        bz = cz * (r02 * vx + r12 * vy + r22 * vz)
        k = self._ca * math.sqrt(vx * vx + vy * vy + vz * vz)
        im = self._inv_m
        return (
            ax + im * (r00 * bx + r01 * by + r02 * bz + k * vx),
            ay + im * (r10 * bx + r11 * by + r12 * bz + k * vy),
            az + im * (r20 * bx + r21 * by + r22 * bz + k * vz),
        )
