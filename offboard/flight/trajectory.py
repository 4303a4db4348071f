"""Setpoint generators for the flights of chapter 6 (pure: no I/O, no clock).

Each generator is a callable ``gen(t) -> Setpoint`` of the time ``t`` (s) since the start of
its phase (the experiment, or the take-off), giving the desired NED position ``p_d`` (m),
velocity ``v_d`` (m/s), acceleration ``a_d`` (m/s^2), yaw ``yaw_d`` (rad, not wrapped) and yaw
rate ``yaw_rate_d`` (rad/s), all consistent: ``v_d = dp_d/dt``, ``a_d = dv_d/dt`` and
``yaw_rate_d = d yaw_d / dt`` wherever the signals are differentiable.

- :class:`Hover`: a constant point.
- :class:`Steps`: ideal steps of position and yaw at given times, Eq. (6.5) and (6.10)-(6.11)
  (``y_d = 4 step(t - 1)`` ...; ``v_d = a_d = 0``), or, with a time constant ``tau > 0``, the
  same steps through the critically damped prefilter ``1 / (tau s + 1)^2`` (analytic, exact:
  ``p = p0 + sum_k D_k (1 - (1 + s_k/tau) e^(-s_k/tau))``, ``s_k = t - t_k``), which makes
  ``p_d`` and ``v_d`` continuous (largest speed ``|D| / (e tau)`` at ``s = tau``).
- :class:`Circle`: the horizontal circle of section 6.2.3 at angular rate ``Omega``, with the
  analytic ``v_d = r phi' t_hat`` and ``a_d = r phi'' t_hat - r phi'^2 n_hat``; an optional
  spin-up ramps ``phi'`` from 0 to ``Omega`` with a quintic smoothstep.
- :class:`Waypoints`: positions and yaws at given times (or timed by speed,
  :func:`waypoint_times`), joined by the minimum-jerk spline (:func:`minimum_jerk_spline`:
  quintic segments, C4 at the joins, rest to rest).
- :class:`CsvTrajectory`: a planner's export (``t, x, y, z, yaw`` and optionally ``v``, ``a``):
  quintic Hermite through (p, v, a) or a clamped cubic spline through p.
- :class:`Lemniscate`: the figure-eight of Gerono, analytic ``v_d``, ``a_d``, optional spin-up.
- :class:`TakeoffRamp`: from the vehicle's position on the ground to the start point, a
  vertical climb then a horizontal leg, each a quintic smoothstep from rest to rest at most
  ``speed`` fast (used by the runner's TAKEOFF state).

The returned vectors are NumPy arrays; generators that return a constant point return the
same read-only arrays at every call (no allocation in the control loop).
"""

from __future__ import annotations

import bisect
import math
from typing import NamedTuple, Sequence

import numpy as np

__all__ = [
    "Setpoint",
    "Hover",
    "Steps",
    "Circle",
    "TakeoffRamp",
    "prefilter_step",
    "smoothstep5",
    "PiecewisePoly",
    "minimum_jerk_spline",
    "quintic_hermite",
    "cubic_spline",
    "Spline",
    "Waypoints",
    "waypoint_times",
    "CsvTrajectory",
    "Lemniscate",
    "make_trajectory",
    "make_takeoff",
]


class Setpoint(NamedTuple):
    """Desired state at one instant (world NED).

    Attributes
    ----------
    p_d : ndarray, shape (3,)
        Position, m.
    v_d : ndarray, shape (3,)
        Velocity, m/s.
    a_d : ndarray, shape (3,)
        Acceleration, m/s^2 (feedforward of the position controller).
    yaw_d : float
        Yaw, rad (not wrapped: a 135 deg step from 0 is +2.356).
    yaw_rate_d : float
        Yaw rate, rad/s.
    """

    p_d: np.ndarray
    v_d: np.ndarray
    a_d: np.ndarray
    yaw_d: float
    yaw_rate_d: float


def _frozen(v) -> np.ndarray:
    a = np.array(v, dtype=float)
    a.flags.writeable = False
    return a


_ZERO = _frozen((0.0, 0.0, 0.0))


def _constant(p, yaw: float) -> Setpoint:
    return Setpoint(_frozen(p), _ZERO, _ZERO, float(yaw), 0.0)


def prefilter_step(s: float, tau: float) -> tuple[float, float, float]:
    """Unit-step response of ``1 / (tau s + 1)^2`` and its first two derivatives.

    Parameters
    ----------
    s : float
        Time since the step, s (``s < 0``: before the step).
    tau : float
        Time constant, s; ``tau <= 0`` gives the ideal step (value 1 from ``s = 0`` on).

    Returns
    -------
    (h, h', h'') : floats
        ``h = 1 - (1 + s/tau) e^(-s/tau)``, ``h' = s/tau^2 e^(-s/tau)``,
        ``h'' = (1 - s/tau)/tau^2 e^(-s/tau)`` (1/s, 1/s^2) for ``s >= 0``; zeros before.
    """
    if s < 0.0:
        return 0.0, 0.0, 0.0
    if tau <= 0.0:
        return 1.0, 0.0, 0.0
    u = s / tau
    if u > 700.0:
        return 1.0, 0.0, 0.0
    e = math.exp(-u)
    return 1.0 - (1.0 + u) * e, u * e / tau, (1.0 - u) * e / (tau * tau)


def smoothstep5(u: float) -> tuple[float, float, float]:
    """Quintic smoothstep ``sigma(u) = 10 u^3 - 15 u^4 + 6 u^5`` on [0, 1] (clamped outside).

    Returns
    -------
    (sigma, sigma', integral) : floats
        The value, its derivative ``30 u^2 - 60 u^3 + 30 u^4`` and ``int_0^u sigma =
        2.5 u^4 - 3 u^5 + u^6`` (0.5 at ``u = 1``; ``0.5 + (u - 1)`` beyond).
    """
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.5 + (u - 1.0)
    u2 = u * u
    u3 = u2 * u
    return (u3 * (10.0 - 15.0 * u + 6.0 * u2),
            30.0 * u2 * (1.0 - 2.0 * u + u2),
            u2 * u2 * (2.5 - 3.0 * u + u2))


class Hover:
    """Hold ``position`` (NED m) at ``yaw`` (rad)."""

    def __init__(self, position: Sequence[float], yaw: float = 0.0) -> None:
        self._sp = _constant(position, yaw)

    def __call__(self, t: float) -> Setpoint:
        return self._sp


class Steps:
    """Position / yaw steps at given times, Eq. (6.5) and (6.10)-(6.11).

    Parameters
    ----------
    start : (3,) float
        Setpoint before the first step, NED m.
    start_yaw : float
        Yaw before the first step, rad.
    steps : sequence of (t, position, yaw)
        At ``t`` (s, strictly increasing) the setpoint becomes ``position`` (NED m) and ``yaw``
        (rad); the step is taken at ``t`` itself (``step(0) = 1``).
    tau : float
        Position prefilter time constant, s: 0 for ideal steps (``v_d = a_d = 0``), else the
        steps pass through ``1/(tau s + 1)^2`` (:func:`prefilter_step`).
    yaw_tau : float
        The same for the yaw.
    """

    def __init__(self, start: Sequence[float], start_yaw: float,
                 steps: Sequence[tuple[float, Sequence[float], float]],
                 tau: float = 0.0, yaw_tau: float = 0.0) -> None:
        times = [float(s[0]) for s in steps]
        if any(b <= a for a, b in zip(times, times[1:])):
            raise ValueError(f"step times must be strictly increasing, got {times}")
        if tau < 0.0 or yaw_tau < 0.0:
            raise ValueError("tau and yaw_tau must be >= 0")
        self.times = times
        self.tau = float(tau)
        self.yaw_tau = float(yaw_tau)
        pos = [tuple(float(x) for x in start)] + [tuple(float(x) for x in s[1]) for s in steps]
        yaw = [float(start_yaw)] + [float(s[2]) for s in steps]
        self._pos, self._yaw = pos, yaw
        # per-step increments for the (linear) prefilter
        self._dp = [tuple(b - a for a, b in zip(pos[k], pos[k + 1])) for k in range(len(steps))]
        self._dyaw = [yaw[k + 1] - yaw[k] for k in range(len(steps))]
        # ideal steps: one constant setpoint per segment
        self._segments = [_constant(p, y) for p, y in zip(pos, yaw)]

    def __call__(self, t: float) -> Setpoint:
        k = bisect.bisect_right(self.times, t)  # number of steps taken at t
        if self.tau <= 0.0 and self.yaw_tau <= 0.0:
            return self._segments[k]
        seg = self._segments[k]
        if self.tau > 0.0:
            p0 = self._pos[0]
            px, py, pz = p0
            vx = vy = vz = ax = ay = az = 0.0
            for j in range(k):
                h, dh, ddh = prefilter_step(t - self.times[j], self.tau)
                dx, dy, dz = self._dp[j]
                px += dx * h
                py += dy * h
                pz += dz * h
                vx += dx * dh
                vy += dy * dh
                vz += dz * dh
                ax += dx * ddh
                ay += dy * ddh
                az += dz * ddh
            p_d = np.array((px, py, pz))
            v_d = np.array((vx, vy, vz))
            a_d = np.array((ax, ay, az))
        else:
            p_d, v_d, a_d = seg.p_d, _ZERO, _ZERO
        if self.yaw_tau > 0.0:
            yaw = self._yaw[0]
            rate = 0.0
            for j in range(k):
                h, dh, _ = prefilter_step(t - self.times[j], self.yaw_tau)
                yaw += self._dyaw[j] * h
                rate += self._dyaw[j] * dh
        else:
            yaw, rate = seg.yaw_d, 0.0
        return Setpoint(p_d, v_d, a_d, yaw, rate)


class Circle:
    """Horizontal circle of section 6.2.3 at angular rate ``omega``.

    ``p_d = c + r (cos phi, sin phi, 0)`` with ``phi(t) = phase + omega * T_s * I(t/T_s)``
    during a spin-up of length ``T_s`` (``phi' = omega sigma(t/T_s)``, :func:`smoothstep5`) and
    ``phi = phase + omega (t - T_s/2)`` after it (``phi = phase + omega t`` without spin-up).

    Parameters
    ----------
    center : (3,) float
        NED centre, m (its z is the altitude).
    radius : float
        m.
    omega : float
        rad/s; positive goes from north (x) towards east (y).
    yaw : float
        Constant yaw setpoint, rad.
    phase : float
        Angle of the first point, rad.
    spinup : float
        Spin-up time ``T_s``, s (0: full rate from ``t = 0``).

    Notes
    -----
    ``v_d = r phi' (-sin phi, cos phi, 0)`` and
    ``a_d = r phi'' (-sin phi, cos phi, 0) - r phi'^2 (cos phi, sin phi, 0)``: on the steady
    circle ``|v_d| = r |omega|`` and ``|a_d| = r omega^2`` towards the centre. Before
    ``t = 0`` the first point is held.
    """

    def __init__(self, center: Sequence[float], radius: float, omega: float, yaw: float = 0.0,
                 phase: float = 0.0, spinup: float = 0.0) -> None:
        if radius <= 0.0:
            raise ValueError(f"radius must be > 0, got {radius}")
        if spinup < 0.0:
            raise ValueError(f"spinup must be >= 0, got {spinup}")
        self.cx, self.cy, self.cz = (float(x) for x in center)
        self.radius = float(radius)
        self.omega = float(omega)
        self.yaw = float(yaw)
        self.phase = float(phase)
        self.spinup = float(spinup)

    def angle(self, t: float) -> tuple[float, float, float]:
        """``(phi, phi', phi'')`` at ``t`` (rad, rad/s, rad/s^2)."""
        if t < 0.0:
            return self.phase, 0.0, 0.0
        T = self.spinup
        if T <= 0.0:
            return self.phase + self.omega * t, self.omega, 0.0
        sig, dsig, integ = smoothstep5(t / T)
        return self.phase + self.omega * T * integ, self.omega * sig, self.omega * dsig / T

    def __call__(self, t: float) -> Setpoint:
        phi, dphi, ddphi = self.angle(t)
        c, s = math.cos(phi), math.sin(phi)
        r = self.radius
        rd2 = r * dphi * dphi
        return Setpoint(
            np.array((self.cx + r * c, self.cy + r * s, self.cz)),
            np.array((-r * dphi * s, r * dphi * c, 0.0)),
            np.array((-r * ddphi * s - rd2 * c, r * ddphi * c - rd2 * s, 0.0)),
            self.yaw,
            0.0,
        )


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class TakeoffRamp:
    """From ``p0`` (the vehicle on the ground) to ``target``: climb vertically to the target's
    altitude, then fly the horizontal leg, each a quintic smoothstep (:func:`smoothstep5`) at
    most ``speed`` fast, with its analytic ``v_d`` and ``a_d``.

    Each segment of length ``D`` takes ``T = max(1.875 D / speed, sqrt(5.774 D / accel))`` (the
    smoothstep's largest slope is 15/8 and its largest curvature ``10 / sqrt 3``) and starts and
    ends at rest (``v_d = a_d = 0``), so the vehicle reaches the start point at rest: a
    constant-speed ramp that stops at once (``v_d`` from ``speed`` to 0) left the PD loop an
    overshoot of ``speed / (e kd/2)``, 14 cm at 1 m/s with kd = 4, still 3 cm and 0.05 m/s 2 s
    later on the mock, when the experiment started. The acceleration bound matters for short
    segments, whose speed-bound time would ask ``a ~ 3 speed^2 / D``: the 15 cm leg from where
    PX4 SITL's estimate put the vehicle on the ground to the hover point asked 11 m/s^2 (a 39 deg
    tilt in 40 ms just after take-off; the rates then passed the 900 deg/s envelope on PX4).

    Parameters
    ----------
    p0 : (3,) float
        Initial position, NED m.
    target : (3,) float
        The start point of the experiment, NED m.
    speed : float
        Largest speed, m/s, > 0.
    accel : float, optional
        Largest acceleration of ``a_d``, m/s^2, > 0 (default :attr:`ACCEL`, 2 m/s^2: below
        PX4's MPC_ACC_HOR 3 m/s^2, an 11 deg tilt).
    yaw0 : float
        Vehicle yaw at ``p0``, rad.
    yaw_target : float, optional
        Yaw at the start point, rad (default ``yaw0``); the yaw turns the short way, by a
        smoothstep over the whole ramp.

    Attributes
    ----------
    duration : float
        Time to reach ``target``, s; the target is held afterwards.
    """

    #: the quintic smoothstep's largest slope, sigma'(1/2) = 15/8
    PEAK = 1.875
    #: its largest |sigma''|, 10 / sqrt 3 at u = (3 -+ sqrt 3) / 6
    PEAK2 = 10.0 / math.sqrt(3.0)
    #: default largest acceleration of the ramp, m/s^2
    ACCEL = 2.0

    def __init__(self, p0: Sequence[float], target: Sequence[float], speed: float,
                 yaw0: float = 0.0, yaw_target: float | None = None, accel: float = ACCEL) -> None:
        if not speed > 0.0:
            raise ValueError(f"speed must be > 0, got {speed}")
        if not accel > 0.0:
            raise ValueError(f"accel must be > 0, got {accel}")
        self.p0 = tuple(float(x) for x in p0)
        self.target = tuple(float(x) for x in target)
        self.speed = float(speed)
        self.corner = (self.p0[0], self.p0[1], self.target[2])
        self.accel = float(accel)
        self.t_climb = self._segment_time(abs(self.target[2] - self.p0[2]))
        self.t_leg = self._segment_time(math.hypot(self.target[0] - self.p0[0], self.target[1] - self.p0[1]))
        self.duration = self.t_climb + self.t_leg
        self.yaw0 = float(yaw0)
        tgt = self.yaw0 if yaw_target is None else float(yaw_target)
        # End exactly on the target yaw (as the experiment's yaw_d will start); begin on the
        # representative of yaw0 (mod 2 pi) that makes the turn the short way.
        self.yaw_target = tgt
        self._dyaw = _wrap_pi(tgt - self.yaw0)
        self._yaw_start = tgt - self._dyaw
        self._end = _constant(self.target, tgt)

    def _segment_time(self, D: float) -> float:
        """Time of a rest-to-rest smoothstep of length ``D`` (m) within the speed and the
        acceleration bound, s."""
        return max(self.PEAK * D / self.speed, math.sqrt(self.PEAK2 * D / self.accel))

    def __call__(self, t: float) -> Setpoint:
        if t >= self.duration:
            return self._end
        t = max(t, 0.0)
        T = self.duration
        sig, dsig, _ = smoothstep5(t / T)
        yaw = self._yaw_start + self._dyaw * sig
        yaw_rate = self._dyaw * dsig / T
        if t < self.t_climb:
            T, a, b = self.t_climb, self.p0, self.corner
            u = t / T
        else:
            T, a, b = self.t_leg, self.corner, self.target
            u = (t - self.t_climb) / T
        h, dh, _ = smoothstep5(u)
        ddh = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u)  # sigma''(u) = 60 u - 180 u^2 + 120 u^3
        d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
        p = (a[0] + d[0] * h, a[1] + d[1] * h, a[2] + d[2] * h)
        k1, k2 = dh / T, ddh / (T * T)
        return Setpoint(np.array(p), np.array((d[0] * k1, d[1] * k1, d[2] * k1)),
                        np.array((d[0] * k2, d[1] * k2, d[2] * k2)), yaw, yaw_rate)


def make_trajectory(cfg) -> Hover | Steps | Circle | Waypoints | CsvTrajectory | Lemniscate:
    """The experiment's generator from a :class:`~offboard.flight.config.TrajectoryConfig`.

    Degrees of the file become rad here.
    """
    start_yaw = math.radians(cfg.start_yaw_deg)
    if cfg.kind == "hover":
        return Hover(cfg.start, start_yaw)
    if cfg.kind == "steps":
        return Steps(cfg.start, start_yaw,
                     [(s.t, s.position, math.radians(s.yaw_deg)) for s in cfg.steps],
                     tau=cfg.smoothing, yaw_tau=cfg.yaw_smoothing)
    if cfg.kind == "circle":
        c = cfg.circle
        return Circle(c.center, c.radius, c.omega, yaw=math.radians(c.yaw_deg),
                      phase=math.radians(c.phase_deg), spinup=c.spinup)
    if cfg.kind == "waypoints":
        w = cfg.waypoints
        return Waypoints(cfg.start, start_yaw, [x.t for x in w], [x.position for x in w],
                         [math.radians(x.yaw_deg) for x in w])
    if cfg.kind == "lemniscate":
        c = cfg.lemniscate
        return Lemniscate(c.center, c.half_length, c.half_width, c.omega, yaw=math.radians(c.yaw_deg),
                          heading=math.radians(c.heading_deg), spinup=c.spinup)
    if cfg.kind == "csv":
        d = cfg.csv
        return CsvTrajectory(d.t, d.p, d.yaw, d.v, d.a, d.yaw_rate)
    raise ValueError(f"unknown trajectory kind {cfg.kind!r}")


def make_takeoff(cfg, p0: Sequence[float], yaw0: float) -> TakeoffRamp:
    """The take-off ramp from ``p0`` (NED m, yaw ``yaw0`` rad) to the trajectory's start point at
    most ``cfg.takeoff_speed`` fast, turning to ``cfg.start_yaw_deg``."""
    return TakeoffRamp(p0, cfg.start, cfg.takeoff_speed, yaw0=yaw0,
                       yaw_target=math.radians(cfg.start_yaw_deg))


# ----------------------------------------------------------------------------- piecewise polynomials
class PiecewisePoly:
    """Piecewise polynomials of the normalized time, one per channel (x, y, z, yaw).

    Segment ``k`` spans ``[knots[k], knots[k+1]]`` (s) and is ``q(s) = sum_j c[k, ch, j] s^j``
    of ``s = (t - knots[k]) / T_k`` in [0, 1]; so ``dq/dt = q'(s) / T_k`` and
    ``d2q/dt2 = q''(s) / T_k^2``. Before the first knot the first point is held, after the
    last the last point (both with zero derivatives).

    Parameters
    ----------
    knots : sequence of float, shape (N + 1,)
        Strictly increasing, s.
    coef : ndarray, shape (N, C, D + 1)
        Normalized coefficients, lowest power first.
    """

    def __init__(self, knots: Sequence[float], coef: np.ndarray) -> None:
        knots = [float(t) for t in knots]
        coef = np.asarray(coef, dtype=float)
        if coef.ndim != 3 or coef.shape[0] != len(knots) - 1 or coef.shape[0] < 1:
            raise ValueError(f"coef of shape {coef.shape} does not match {len(knots)} knots")
        if any(b <= a for a, b in zip(knots, knots[1:])):
            raise ValueError("knots must be strictly increasing")
        self.knots = knots
        self.T = [b - a for a, b in zip(knots, knots[1:])]
        self.coef = coef
        deg = coef.shape[2] - 1
        j = np.arange(deg + 1, dtype=float)
        # derivative coefficients in the normalized time: c'_j = (j+1) c_{j+1}, ...
        self._d1 = coef[:, :, 1:] * j[1:]
        self._d2 = coef[:, :, 2:] * (j[2:] * (j[2:] - 1.0))
        self._deg = deg
        self._first = _frozen(coef[0, :, 0])
        self._last = _frozen(coef[-1].sum(axis=1))
        self._zero = _frozen(np.zeros(coef.shape[1]))

    @property
    def duration(self) -> float:
        """Time of the last knot, s."""
        return self.knots[-1]

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q, dq/dt, d2q/dt2)`` of every channel at ``t`` (s), each shape (C,)."""
        if t < self.knots[0]:
            return self._first, self._zero, self._zero
        if t >= self.knots[-1]:
            return self._last, self._zero, self._zero
        k = bisect.bisect_right(self.knots, t) - 1
        T = self.T[k]
        s = (t - self.knots[k]) / T
        pw = s ** np.arange(self._deg + 1)
        return (self.coef[k] @ pw, (self._d1[k] @ pw[:-1]) / T,
                (self._d2[k] @ pw[:-2]) / (T * T))


def minimum_jerk_spline(knots: Sequence[float], points: np.ndarray) -> np.ndarray:
    """Coefficients of the minimum-jerk spline through ``points`` at ``knots``, rest to rest.

    Minimizing ``int |p'''|^2 dt`` through given points at given times gives, by the
    Euler-Lagrange equation ``p^(6) = 0``, quintic segments whose first four derivatives are
    continuous at every interior knot (the natural conditions of a 3rd-order problem, 2 x 3 - 2
    = 4); with ``v = a = 0`` at both ends the spline starts and ends at rest (Flash & Hogan 1985
    for one segment; Mellinger & Kumar 2011, sec. IV, for the piecewise form). One linear
    system of ``6 N`` equations for ``N`` segments (in the normalized time of each segment,
    which keeps it well conditioned):

    - ``q_k(0) = w_k``, ``q_k(1) = w_{k+1}`` (2 N);
    - ``q_0'(0) = q_0''(0) = 0``, ``q_{N-1}'(1) = q_{N-1}''(1) = 0`` (4);
    - ``q_k^(n)(1) / T_k^n = q_{k+1}^(n)(0) / T_{k+1}^n``, ``n = 1..4`` (4 (N - 1)).

    Parameters
    ----------
    knots : (N + 1,) float
        Times of the points, s, strictly increasing.
    points : ndarray, shape (N + 1, C)
        One row per knot, one column per channel.

    Returns
    -------
    ndarray, shape (N, C, 6)
        Normalized coefficients for :class:`PiecewisePoly`.
    """
    knots = np.asarray(knots, dtype=float)
    w = np.asarray(points, dtype=float)
    n = len(knots) - 1
    if n < 1 or w.shape[0] != n + 1:
        raise ValueError("need at least two knots and one point per knot")
    T = np.diff(knots)
    A = np.zeros((6 * n, 6 * n))
    B = np.zeros((6 * n, w.shape[1]))
    # d^m/ds^m of s^j at s = 1: j!/(j-m)!; at s = 0: m! if j == m
    fall = np.array([[math.perm(j, m) for j in range(6)] for m in range(5)], dtype=float)
    row = 0
    for k in range(n):
        c = 6 * k
        A[row, c] = 1.0
        B[row] = w[k]
        row += 1
        A[row, c:c + 6] = 1.0
        B[row] = w[k + 1]
        row += 1
    A[row, 1] = 1.0
    row += 1
    A[row, 2] = 2.0
    row += 1
    c = 6 * (n - 1)
    A[row, c:c + 6] = fall[1]
    row += 1
    A[row, c:c + 6] = fall[2]
    row += 1
    for k in range(n - 1):
        c = 6 * k
        for m in range(1, 5):
            A[row, c:c + 6] = fall[m]                               # q_k^(m)(1), times T_k^-m ...
            A[row, c + 6 + m] = -math.factorial(m) * (T[k] / T[k + 1]) ** m  # ... = q_{k+1}^(m)(0) T_{k+1}^-m
            row += 1
    sol = np.linalg.solve(A, B)
    return sol.reshape(n, 6, w.shape[1]).transpose(0, 2, 1).copy()


def quintic_hermite(knots: Sequence[float], p: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Coefficients of the quintic Hermite interpolant of samples ``(p, v, a)`` at ``knots``.

    Each segment is the unique quintic with the given value, first and second derivative at
    both ends, so ``p``, ``v = dp/dt`` and ``a = dv/dt`` are continuous and equal the samples at
    the knots (the feedforward of a planner's export that gives v and a).

    Parameters
    ----------
    knots : (N + 1,) float
        s, strictly increasing.
    p, v, a : ndarray, shape (N + 1, C)
        Value, rate (per s) and second rate (per s^2) at each knot.

    Returns
    -------
    ndarray, shape (N, C, 6)
    """
    t = np.asarray(knots, dtype=float)
    T = np.diff(t)[:, None]
    p0, p1 = p[:-1], p[1:]
    v0, v1 = v[:-1] * T, v[1:] * T          # normalized-time derivatives
    a0, a1 = a[:-1] * T * T, a[1:] * T * T
    d = p1 - p0
    c3 = 10.0 * d - 6.0 * v0 - 4.0 * v1 - 1.5 * a0 + 0.5 * a1
    c4 = -15.0 * d + 8.0 * v0 + 7.0 * v1 + 1.5 * a0 - a1
    c5 = 6.0 * d - 3.0 * v0 - 3.0 * v1 - 0.5 * a0 + 0.5 * a1
    return np.stack([p0, v0, 0.5 * a0, c3, c4, c5], axis=2)


def cubic_spline(knots: Sequence[float], p: np.ndarray) -> np.ndarray:
    """Coefficients (degree 5 form, top two zero) of the clamped cubic spline through ``p``.

    Continuous ``p``, ``v`` and ``a`` (C2), ``v = 0`` at both ends (a planner's export of
    positions only; scipy.interpolate.CubicSpline, bc_type "clamped").
    """
    from scipy.interpolate import CubicSpline

    t = np.asarray(knots, dtype=float)
    cs = CubicSpline(t, np.asarray(p, dtype=float), bc_type="clamped", axis=0)
    T = np.diff(t)
    # cs.c: (4, N, C), highest power first, in the local time tau = t - t_k: q(s) = sum c tau^j
    n, C = cs.c.shape[1], cs.c.shape[2]
    out = np.zeros((n, C, 6))
    for j in range(4):
        out[:, :, j] = cs.c[3 - j] * (T ** j)[:, None]
    return out


class Spline:
    """A trajectory through knots: position (3 channels) and yaw (1 channel) of a
    :class:`PiecewisePoly`, with the analytic ``v_d``, ``a_d`` and yaw rate (used by
    :class:`Waypoints` and :class:`CsvTrajectory`)."""

    def __init__(self, poly: PiecewisePoly) -> None:
        if poly.coef.shape[1] != 4:
            raise ValueError("a Spline needs 4 channels (x, y, z, yaw)")
        self.poly = poly
        self.duration = poly.duration

    def __call__(self, t: float) -> Setpoint:
        q, dq, ddq = self.poly.evaluate(t)
        return Setpoint(q[:3], dq[:3], ddq[:3], float(q[3]), float(dq[3]))


#: Mean yaw rate of a waypoint leg timed by its speed, deg/s (a leg that turns more than it
#: moves takes |delta yaw| / this).
WAYPOINT_YAW_RATE_DEG_S = 45.0
#: Shortest leg timed by its speed, s.
WAYPOINT_MIN_LEG_S = 0.5


def waypoint_times(start: Sequence[float], start_yaw_deg: float,
                   waypoints: Sequence[tuple[float | None, Sequence[float], float, float]]) -> list[float]:
    """The time of each waypoint: its own ``t`` or, without one, the previous time plus
    ``max(L / speed, |delta yaw| / WAYPOINT_YAW_RATE_DEG_S, WAYPOINT_MIN_LEG_S)`` (``L`` the
    straight distance from the previous waypoint, m; ``speed`` the leg's mean speed, m/s).

    Parameters
    ----------
    waypoints : sequence of (t or None, position (3,), yaw_deg, speed)
    """
    out: list[float] = []
    prev_t, prev_p, prev_y = 0.0, tuple(start), float(start_yaw_deg)
    for t, p, y, speed in waypoints:
        if t is None:
            L = math.dist(prev_p, p)
            t = prev_t + max(L / speed, abs(y - prev_y) / WAYPOINT_YAW_RATE_DEG_S, WAYPOINT_MIN_LEG_S)
        out.append(float(t))
        prev_t, prev_p, prev_y = float(t), tuple(p), float(y)
    return out


class Waypoints(Spline):
    """Waypoints (position and yaw at given times) joined by the minimum-jerk spline.

    ``t = 0`` is the start point (the vehicle settled there, at rest); the spline passes each
    waypoint at its time without stopping and ends at rest on the last one, which is held. The
    spline is :func:`minimum_jerk_spline` on x, y, z and the yaw (deg -> rad, not wrapped), so
    ``p_d``, ``v_d``, ``a_d`` (and jerk, snap) are continuous; ``v_d``, ``a_d`` and the yaw rate
    are its analytic derivatives.

    Why minimum jerk and not minimum snap: the law's feedforward is ``a_d`` (thrust direction)
    and, through the command filter, its rate; the jerk is what tilts the thrust vector, so
    its integral square is the body-rate effort the law is asked for; minimum snap (Mellinger
    & Kumar) penalizes the angular acceleration instead and needs septic segments (degree 7,
    C6), which wander further between close waypoints for no gain at these speeds.

    Parameters
    ----------
    start : (3,) float
        NED m at ``t = 0``.
    start_yaw : float
        rad.
    times : sequence of float
        Time of each waypoint, s, strictly increasing, > 0.
    positions : sequence of (3,) float
        NED m.
    yaws : sequence of float
        rad.
    """

    def __init__(self, start: Sequence[float], start_yaw: float, times: Sequence[float],
                 positions: Sequence[Sequence[float]], yaws: Sequence[float]) -> None:
        if len(times) < 1 or not (len(times) == len(positions) == len(yaws)):
            raise ValueError("need at least one waypoint with a time, a position and a yaw each")
        knots = [0.0] + [float(t) for t in times]
        if any(b <= a for a, b in zip(knots, knots[1:])):
            raise ValueError(f"waypoint times must be strictly increasing from 0, got {knots[1:]}")
        pts = np.array([[*start, start_yaw]] + [[*p, y] for p, y in zip(positions, yaws)], dtype=float)
        super().__init__(PiecewisePoly(knots, minimum_jerk_spline(knots, pts)))


class CsvTrajectory(Spline):
    """A planner's export: samples ``t, x, y, z, yaw`` (and optionally ``v``, ``a``).

    With ``v`` and ``a`` the samples are joined by :func:`quintic_hermite` (the feedforward
    at each sample is the file's); without them by the clamped :func:`cubic_spline` (``v_d``,
    ``a_d`` its derivatives). The yaw is a clamped cubic spline of the yaw column (its rate
    the derivative) unless a ``yaw_rate`` is given, then quintic Hermite with zero yaw
    acceleration at the samples. Before the first sample the first is held, after the last
    the last (at rest).

    Parameters
    ----------
    t : (N,) float
        s from 0, strictly increasing.
    p : (N, 3) float
        NED m.
    yaw : (N,) float
        rad, not wrapped.
    v, a : (N, 3) float or None
        m/s, m/s^2 (both or neither).
    yaw_rate : (N,) float or None
        rad/s.
    """

    def __init__(self, t, p, yaw, v=None, a=None, yaw_rate=None) -> None:
        t = np.asarray(t, dtype=float)
        p = np.asarray(p, dtype=float).reshape(-1, 3)
        yaw = np.asarray(yaw, dtype=float).reshape(-1, 1)
        if t.size < 2:
            raise ValueError("need at least two samples")
        if (v is None) != (a is None):
            raise ValueError("give v and a together, or neither")
        if v is None:
            cp = cubic_spline(t, p)
        else:
            cp = quintic_hermite(t, p, np.asarray(v, dtype=float).reshape(-1, 3),
                                 np.asarray(a, dtype=float).reshape(-1, 3))
        if yaw_rate is None:
            cy = cubic_spline(t, yaw)
        else:
            yr = np.asarray(yaw_rate, dtype=float).reshape(-1, 1)
            cy = quintic_hermite(t, yaw, yr, np.zeros_like(yr))
        super().__init__(PiecewisePoly(t, np.concatenate([cp, cy], axis=1)))


class Lemniscate:
    """Figure-eight: the lemniscate of Gerono, horizontal, about ``center``.

    In the frame of the long axis (heading ``psi_a`` from north): ``x' = a sin phi``,
    ``y' = w sin 2 phi`` (Gerono's ``x^4 = a^2 (x^2 - y^2)`` for ``w = a/2``), with
    ``phi(t)`` as :class:`Circle`'s angle (optional quintic spin-up of the rate to ``omega``).
    Analytic feedforward: ``x'' = a (cos phi phi'' - sin phi phi'^2)``,
    ``y'' = 2 w (cos 2phi phi'' - 2 sin 2phi phi'^2)``.

    Why Gerono and not Bernoulli: Gerono's curve is a pair of sines of the phase, so its
    derivatives (v_d, a_d) are exact and cheap, and each lobe takes the same time; Bernoulli's
    ``a cos t / (1 + sin^2 t)`` has the same shape to the eye with rational derivatives and a
    speed that varies along the curve for no benefit to the comparison.

    Parameters
    ----------
    center : (3,) float
        NED m (the crossing point, where ``phi = 0``: the first point).
    half_length : float
        ``a``, m (the figure is ``2 a`` long).
    half_width : float
        ``w``, m (each lobe is ``w`` wide from the axis; ``a/2`` is Gerono's own).
    omega : float
        Rate of the phase, rad/s (a full figure takes ``2 pi / omega``).
    yaw : float
        Constant yaw, rad.
    heading : float
        Direction of the long axis, rad from north towards east.
    spinup : float
        s.
    """

    def __init__(self, center: Sequence[float], half_length: float, half_width: float, omega: float,
                 yaw: float = 0.0, heading: float = 0.0, spinup: float = 0.0) -> None:
        if half_length <= 0.0 or half_width <= 0.0:
            raise ValueError("half_length and half_width must be > 0")
        self._angle = Circle((0.0, 0.0, 0.0), 1.0, omega, spinup=spinup).angle
        self.c = tuple(float(x) for x in center)
        self.a, self.w = float(half_length), float(half_width)
        self.yaw = float(yaw)
        self.ch, self.sh = math.cos(heading), math.sin(heading)

    def __call__(self, t: float) -> Setpoint:
        phi, d, dd = self._angle(t)
        s1, c1 = math.sin(phi), math.cos(phi)
        s2, c2 = math.sin(2.0 * phi), math.cos(2.0 * phi)
        a, w = self.a, self.w
        x, y = a * s1, w * s2
        vx, vy = a * c1 * d, 2.0 * w * c2 * d
        ax = a * (c1 * dd - s1 * d * d)
        ay = 2.0 * w * (c2 * dd - 2.0 * s2 * d * d)
        ch, sh = self.ch, self.sh
        return Setpoint(
            np.array((self.c[0] + ch * x - sh * y, self.c[1] + sh * x + ch * y, self.c[2])),
            np.array((ch * vx - sh * vy, sh * vx + ch * vy, 0.0)),
            np.array((ch * ax - sh * ay, sh * ax + ch * ay, 0.0)),
            self.yaw, 0.0)
