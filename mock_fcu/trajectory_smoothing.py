"""PX4's jerk-limited trajectory generator of the automatic modes, ported (pure math, no I/O).

:class:`VelocitySmoothing` is PX4's ``src/lib/motion_planning/VelocitySmoothing.{hpp,cpp}``:
one axis driven to a velocity setpoint by a jerk-limited, acceleration-limited polynomial (three
phases: jerk ``+-j_max`` for ``T1``, constant acceleration for ``T2``, jerk of the opposite sign
for ``T3``), recomputed every cycle, with PX4's time synchronisation of several axes.

:class:`PositionSmoothing` is ``PositionSmoothing.{hpp,cpp}``: what ``FlightTaskAuto`` (Hold,
Takeoff, Land, Return, DO_REPOSITION, missions) feeds to the position controller: a velocity
target toward the waypoint, capped so the vehicle can still stop there at ``MPC_JERK_AUTO`` /
``MPC_ACC_HOR`` (``TrajMath.hpp`` ``computeMaxSpeedFromDistance``, ``TrajectoryConstraints.hpp``
``computeXYSpeedFromWaypoints``), smoothed per axis by :class:`VelocitySmoothing`, the time
stretched when the vehicle lags the trajectory by up to ``MPC_XY_ERR_MAX``.

Everything is plain Python floats (PX4 computes in single precision; the difference is far
below what the tests compare). Cited: PX4-Autopilot main 02e73e3b.
"""

from __future__ import annotations

import math

__all__ = [
    "HeadingSmoothing",
    "VelocitySmoothing",
    "PositionSmoothing",
    "max_speed_from_distance",
    "max_speed_in_waypoint",
    "braking_distance",
]

_FLT_EPSILON = 1.1920929e-07


def _sign(x: float) -> int:
    """matrix::sign: -1, 0 or 1."""
    return (x > 0.0) - (x < 0.0)


def max_speed_from_distance(jerk: float, accel: float, braking_distance: float, final_speed: float) -> float:
    """Highest speed, m/s, from which the vehicle still reaches ``final_speed`` within
    ``braking_distance`` (m) at ``accel`` (m/s^2) after a ramp delay ``2 accel / jerk``
    (PX4 ``math::trajectory::computeMaxSpeedFromDistance``, ``lib/mathlib/math/TrajMath.hpp``):
    ``v^2 = v_f^2 + 2 a (d - 2 v a / j)``, at least ``final_speed``."""
    if not jerk > 0.0:
        return final_speed  # C: 0 / 0 is NaN and fmaxf(NaN, v_f) = v_f
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * braking_distance - final_speed * final_speed
    disc = b * b - 4.0 * c
    v = 0.5 * (-b + math.sqrt(disc)) if disc >= 0.0 else math.nan
    return max(v, final_speed) if v == v else final_speed


def max_speed_in_waypoint(alpha: float, accel: float, d: float) -> float:
    """Tangential speed limit, m/s, in the circle tangent to two segments of length ``d`` (m)
    opened by ``alpha`` (rad), at the lateral acceleration ``accel`` (PX4
    ``computeMaxSpeedInWaypoint``, ``TrajMath.hpp``): ``sqrt(accel d tan(alpha / 2))``."""
    return math.sqrt(max(accel * d * math.tan(alpha / 2.0), 0.0))


def braking_distance(velocity: float, jerk: float, accel: float, accel_delay_max: float) -> float:
    """Braking distance, m, from ``velocity`` (m/s) (PX4 ``computeBrakingDistanceFromVelocity``,
    ``TrajMath.hpp``): ``v (v / (2 accel) + accel_delay_max / jerk)``. The navigator's Hold
    stop point uses ``accel = MPC_ACC_HOR``, ``accel_delay_max = 0.6 MPC_JERK_AUTO``
    (``Navigator::preproject_stop_point``, ``navigator_main.cpp``)."""
    return velocity * (velocity / (2.0 * accel) + accel_delay_max / jerk)


class VelocitySmoothing:
    """One axis of PX4's jerk-limited velocity trajectory (``VelocitySmoothing.cpp``).

    Attributes ``j``, ``a``, ``v``, ``x`` are the current jerk (m/s^3), acceleration (m/s^2),
    velocity (m/s) and position (m); ``max_jerk``, ``max_accel``, ``max_vel`` the constraints.
    Call :meth:`update_durations` with the velocity setpoint, then :meth:`update_traj` each
    cycle (PX4 integrates first, then recomputes: ``PositionSmoothing::_generateTrajectory``).
    """

    __slots__ = ("j", "a", "v", "x", "max_jerk", "max_accel", "max_vel", "vel_sp", "direction",
                 "_a0", "_v0", "_x0", "T1", "T2", "T3", "_t")

    def __init__(self, accel: float = 0.0, vel: float = 0.0, pos: float = 0.0):
        self.max_jerk = self.max_accel = self.max_vel = 0.0
        self.vel_sp = 0.0
        self.direction = 0
        self.T1 = self.T2 = self.T3 = 0.0
        self._t = 0.0
        self.reset(accel, vel, pos)

    def reset(self, accel: float, vel: float, pos: float) -> None:
        """State (acceleration, velocity, position); zero jerk."""
        self.j, self.a, self.v, self.x = 0.0, float(accel), float(vel), float(pos)
        self._a0, self._v0, self._x0 = self.a, self.v, self.x

    def set_position(self, pos: float) -> None:
        """``setCurrentPosition``: the position now and at the start of the current segment."""
        self.x = self._x0 = float(pos)

    def set_velocity(self, vel: float) -> None:
        self.v = self._v0 = float(vel)

    def set_acceleration(self, accel: float) -> None:
        self.a = self._a0 = float(accel)

    @property
    def total_time(self) -> float:
        return self.T1 + self.T2 + self.T3

    # ----------------------------------------------------------------- durations
    @staticmethod
    def _saturate_t1(a0: float, j_max: float, T1: float, a_max: float) -> float:
        acc = a0 + j_max * T1
        if acc > a_max:
            return (a_max - a0) / j_max
        if acc < -a_max:
            return (-a_max - a0) / j_max
        return T1

    def _t1(self, a0: float, v3: float, j_max: float, a_max: float) -> float:
        delta = 2.0 * a0 * a0 + 4.0 * j_max * v3
        if delta < 0.0:
            return 0.0
        sq = math.sqrt(delta)
        t1p = (-a0 + 0.5 * sq) / j_max
        t1m = (-a0 - 0.5 * sq) / j_max
        T1 = 0.0
        if t1p >= 0.0 and a0 / j_max + t1p >= 0.0:
            T1 = t1p
        elif t1m >= 0.0 and a0 / j_max + t1m >= 0.0:
            T1 = t1m
        return max(self._saturate_t1(a0, j_max, T1, a_max), 0.0)

    def _t1_given(self, T123: float, a0: float, v3: float, j_max: float, a_max: float) -> float:
        b = j_max * T123 - a0
        delta = T123 * T123 * j_max * j_max + 2.0 * T123 * a0 * j_max - a0 * a0 - 4.0 * j_max * v3
        if delta < 0.0:
            return 0.0
        sq = math.sqrt(delta)
        inv = 1.0 / (-2.0 * j_max)
        t1p = max((-b + sq) * inv, 0.0)
        t1m = max((-b - sq) * inv, 0.0)
        t3p, t3m = a0 / j_max + t1p, a0 / j_max + t1m
        T1 = 0.0
        if t3p >= 0.0 and t1p + t3p <= T123:
            T1 = t1p
        elif t3m >= 0.0 and t1m + t3m <= T123:
            T1 = t1m
        return self._saturate_t1(a0, j_max, T1, a_max)

    @staticmethod
    def _t2(T1: float, T3: float, a0: float, v3: float, j_max: float) -> float:
        den = a0 + j_max * T1
        T2 = 0.0
        if abs(den) > _FLT_EPSILON:
            T2 = (-0.5 * T1 * T1 * j_max - T1 * T3 * j_max - T1 * a0 + 0.5 * T3 * T3 * j_max - T3 * a0 + v3) / den
        return max(T2, 0.0)

    def update_durations(self, vel_setpoint: float) -> None:
        """``updateDurations``: T1, T2, T3 of the minimum-time profile to ``vel_setpoint``
        (clamped to ``+-max_vel``) from the current state."""
        self.vel_sp = min(max(vel_setpoint, -self.max_vel), self.max_vel)
        self._t = 0.0
        self._a0, self._v0, self._x0 = self.a, self.v, self.x
        # computeDirection / computeVelAtZeroAcc
        vz = self.v
        if abs(self.a) > _FLT_EPSILON:
            jz = -_sign(self.a) * self.max_jerk
            if jz != 0.0:
                tz = -self.a / jz
                vz = self.v + self.a * tz + 0.5 * jz * tz * tz
        d = _sign(self.vel_sp - vz)
        if d == 0:
            d = _sign(self.a)
        self.direction = d
        jm = d * self.max_jerk
        if abs(jm) > _FLT_EPSILON:
            dv = self.vel_sp - self.v
            T1 = self._t1(self.a, dv, jm, self.max_accel)
            T3 = max(self.a / jm + T1, 0.0)
            self.T1, self.T3 = T1, T3
            self.T2 = self._t2(T1, T3, self.a, dv, jm)
        else:
            self.T1 = self.T2 = self.T3 = 0.0

    def update_durations_given_total_time(self, T123: float) -> None:
        """``updateDurationsGivenTotalTime``: stretch the profile to last ``T123`` s."""
        jm = self.direction * self.max_jerk
        if abs(jm) > _FLT_EPSILON:
            dv = self.vel_sp - self.v
            T1 = self._t1_given(T123, self.a, dv, jm, self.max_accel)
            T3 = max(self.a / jm + T1, 0.0)
            self.T1, self.T3 = T1, T3
            self.T2 = max(T123 - T1 - T3, 0.0)
        else:
            self.T1 = self.T2 = self.T3 = 0.0

    @staticmethod
    def time_synchronization(trajs, n: int) -> None:
        """``timeSynchronization``: the first ``n`` trajectories end together (the longest)."""
        desired, longest = 0.0, 0
        for i in range(n):
            T = trajs[i].total_time
            if T > desired:
                desired, longest = T, i
        if desired > _FLT_EPSILON:
            for i in range(n):
                if i != longest and trajs[i].total_time < desired:
                    trajs[i].update_durations_given_total_time(desired)

    # ----------------------------------------------------------------- integration
    def update_traj(self, dt: float, time_stretch: float = 1.0) -> None:
        """``updateTraj``: evaluate the profile ``dt * time_stretch`` s further."""
        self._t += dt * time_stretch
        t = self._t
        jm, d = self.max_jerk, self.direction
        # phase 1: jerk d * jm
        t1 = min(t, self.T1)
        jt = d * jm
        a0, v0, x0 = self._a0, self._v0, self._x0
        j = jt
        a = a0 + jt * t1
        v = v0 + a0 * t1 + 0.5 * jt * t1 * t1
        x = x0 + v0 * t1 + 0.5 * a0 * t1 * t1 + jt * t1 * t1 * t1 / 6.0
        t -= t1
        if t > 0.0:
            t2 = min(t, self.T2)
            j = 0.0
            x = x + v * t2 + 0.5 * a * t2 * t2
            v = v + a * t2
            t -= t2
        if t > 0.0:
            t3 = min(t, self.T3)
            j = -jt
            x = x + v * t3 + 0.5 * a * t3 * t3 + j * t3 * t3 * t3 / 6.0
            v = v + a * t3 + 0.5 * j * t3 * t3
            a = a + j * t3
            t -= t3
        if t > 0.0:
            j, a = 0.0, 0.0
            x = x + v * t
        self.j, self.a, self.v, self.x = j, a, v, x


class HeadingSmoothing:
    """PX4's ``src/lib/motion_planning/HeadingSmoothing.{hpp,cpp}``: a heading (rad) driven to a
    heading setpoint by :class:`VelocitySmoothing` ("velocity" = heading, "acceleration" = the
    heading rate, at most ``max_rate``, "jerk" = the heading acceleration, at most ``max_accel``),
    the short way round; FlightTaskAuto's ``_smoothYaw`` with ``MPC_YAWRAUTO_MAX`` /
    ``MPC_YAWRAUTO_ACC``."""

    __slots__ = ("_vs",)

    def __init__(self):
        self._vs = VelocitySmoothing()
        self._vs.max_vel = 2.0 * math.pi  # "2Pi limit is needed for correct angle wrapping"

    def set_limits(self, max_rate: float, max_accel: float) -> None:
        """Heading rate rad/s and heading acceleration rad/s^2 limits."""
        self._vs.max_accel, self._vs.max_jerk = float(max_rate), float(max_accel)

    def reset(self, heading: float, rate: float = 0.0) -> None:
        """At ``heading`` (rad, wrapped) turning at ``rate`` (rad/s; NaN keeps the rate)."""
        self._vs.set_velocity(math.remainder(heading, 2.0 * math.pi))
        if math.isfinite(rate):
            self._vs.set_acceleration(rate)

    def update(self, heading_sp: float, dt: float) -> None:
        """One cycle of ``dt`` s toward ``heading_sp`` (rad)."""
        vs = self._vs
        vs.update_durations(math.remainder(heading_sp - vs.v, 2.0 * math.pi) + vs.v)
        vs.update_traj(dt)
        vs.set_velocity(math.remainder(vs.v, 2.0 * math.pi))

    @property
    def heading(self) -> float:
        """The smoothed heading, rad."""
        return self._vs.v

    @property
    def rate(self) -> float:
        """The smoothed heading rate, rad/s."""
        return self._vs.a


class PositionSmoothing:
    """PX4's ``PositionSmoothing``: jerk-limited position, velocity and acceleration setpoints
    toward a waypoint triplet (previous, current, next), as ``FlightTaskAuto`` uses it.

    Set the constraints (attributes) from PX4's parameters, :meth:`reset` at activation, then
    call :meth:`generate` once per control cycle; read ``position``, ``velocity``,
    ``acceleration``, ``jerk``, ``unsmoothed_velocity`` (3-lists, NED).

    Attributes
    ----------
    max_allowed_horizontal_error : float
        ``MPC_XY_ERR_MAX``, m (time stretch).
    vertical_acceptance_radius : float
        ``NAV_MC_ALT_RAD``, m.
    cruise_speed : float
        Horizontal speed limit of the waypoint logic (``MPC_XY_CRUISE`` or the commanded), m/s.
    horizontal_trajectory_gain : float
        ``MPC_XY_TRAJ_P``.
    target_acceptance_radius : float
        The triplet's acceptance radius (``NAV_ACC_RAD``), m.
    """

    def __init__(self):
        self.traj = (VelocitySmoothing(), VelocitySmoothing(), VelocitySmoothing())
        self.max_allowed_horizontal_error = 0.0
        self.vertical_acceptance_radius = 0.0
        self.cruise_speed = 0.0
        self.horizontal_trajectory_gain = 0.0
        self.target_acceptance_radius = 0.0
        self._max_speed_previous = 0.0
        self.jerk = [0.0, 0.0, 0.0]
        self.acceleration = [0.0, 0.0, 0.0]
        self.velocity = [0.0, 0.0, 0.0]
        self.position = [0.0, 0.0, 0.0]
        self.unsmoothed_velocity = [0.0, 0.0, 0.0]

    # ----------------------------------------------------------------- constraints / state
    def set_max_jerk(self, jerk: float) -> None:
        for t in self.traj:
            t.max_jerk = jerk

    def set_max_acceleration_xy(self, accel: float) -> None:
        self.traj[0].max_accel = self.traj[1].max_accel = accel

    def set_max_acceleration_z(self, accel: float) -> None:
        self.traj[2].max_accel = accel

    def set_max_velocity_xy(self, vel: float) -> None:
        self.traj[0].max_vel = self.traj[1].max_vel = vel

    def set_max_velocity_z(self, vel: float) -> None:
        self.traj[2].max_vel = vel

    def reset(self, acceleration, velocity, position) -> None:
        for i, t in enumerate(self.traj):
            t.reset(acceleration[i], velocity[i], position[i])
        self.jerk = [0.0, 0.0, 0.0]
        self.acceleration = [float(a) for a in acceleration]
        self.velocity = [float(v) for v in velocity]
        self.position = [float(p) for p in position]

    def force_set_position(self, position) -> None:
        """``forceSetPosition``: the finite components replace the trajectory's."""
        for i, t in enumerate(self.traj):
            if math.isfinite(position[i]):
                t.set_position(position[i])

    def force_set_velocity(self, velocity) -> None:
        for i, t in enumerate(self.traj):
            if math.isfinite(velocity[i]):
                t.set_velocity(velocity[i])

    # ----------------------------------------------------------------- helpers
    def _is_turning(self, target) -> bool:
        tx, ty = self.traj[0], self.traj[1]
        vx, vy = tx.v, ty.v
        px, py = target[0] - tx.x, target[1] - ty.x
        nv, npos = math.hypot(vx, vy), math.hypot(px, py)
        cos_align = (vx * px + vy * py) / (nv * npos) if nv > 1e-12 and npos > 1e-12 else 0.0
        return nv > 0.2 and cos_align < 0.98 and npos > self.target_acceptance_radius

    def _start_xy_speed(self, start, target, nxt, exit_speed: float) -> float:
        """TrajectoryConstraints.hpp ``computeStartXYSpeedFromWaypoints``."""
        d_tn = math.hypot(target[0] - nxt[0], target[1] - nxt[1])
        speed_at_target = 0.0
        if d_tn > 0.001 and d_tn >= self.target_acceptance_radius:
            ux, uy = target[0] - start[0], target[1] - start[1]
            wx, wy = target[0] - nxt[0], target[1] - nxt[1]
            nu, nw = math.hypot(ux, uy), math.hypot(wx, wy)
            dot = (ux * wx + uy * wy) / (nu * nw) if nu > 1e-12 and nw > 1e-12 else 0.0
            alpha = min(max(math.acos(min(max(dot, -1.0), 1.0)), 0.0), math.pi - _FLT_EPSILON)
            turn = max_speed_in_waypoint(alpha, self.horizontal_trajectory_gain * self.traj[0].max_accel,
                                         self.target_acceptance_radius)
            speed_at_target = min(turn, exit_speed, self.cruise_speed)
        d = math.hypot(start[0] - target[0], start[1] - target[1])
        v = max_speed_from_distance(self.traj[0].max_jerk, self.traj[0].max_accel, d, speed_at_target)
        return min(self.cruise_speed, v)

    def _max_xy_speed(self, waypoints) -> float:
        """``_getMaxXYSpeed``: ``computeXYSpeedFromWaypoints<3>`` over (trajectory, current, next)."""
        pos = (self.traj[0].x, self.traj[1].x, self.traj[2].x)
        wps = (pos, waypoints[1], waypoints[2])
        s = 0.0
        for i in (1, 0):
            s = self._start_xy_speed(wps[i], wps[i + 1], wps[min(i + 2, 2)], s)
        return s

    def _max_z_speed(self, waypoints) -> float:
        """``_getMaxZSpeed``."""
        tz = self.traj[2]
        start = (math.hypot(self.traj[0].x, self.traj[1].x), tz.x)
        target, nxt = waypoints[1], waypoints[2]
        arrival = 0.0
        if abs(target[2] - nxt[2]) > 0.001:
            t = (math.hypot(target[0], target[1]), target[2])
            n = (math.hypot(nxt[0], nxt[1]), nxt[2])
            ux, uy = t[0] - start[0], t[1] - start[1]
            wx, wy = t[0] - n[0], t[1] - n[1]
            nu, nw = math.hypot(ux, uy), math.hypot(wx, wy)
            dot = (ux * wx + uy * wy) / (nu * nw) if nu > 1e-12 and nw > 1e-12 else 0.0
            alpha = min(max(math.acos(min(max(dot, -1.0), 1.0)), 0.0), math.pi - _FLT_EPSILON)
            arrival = min(max_speed_in_waypoint(alpha, tz.max_accel, self.vertical_acceptance_radius), tz.max_vel)
        d = abs(target[2] - tz.x)
        return min(tz.max_vel, max_speed_from_distance(tz.max_jerk, tz.max_accel, d, arrival))

    def _l1_point(self, waypoints):
        pos = (self.traj[0].x, self.traj[1].x, self.traj[2].x)
        w0, w1 = waypoints[0], waypoints[1]
        u = [w1[i] - w0[i] for i in range(3)]
        n = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        u = [c / n for c in u] if n > 1e-12 else [0.0, 0.0, 0.0]
        s = sum((pos[i] - w0[i]) * u[i] for i in range(3))
        closest = [w0[i] + u[i] * s for i in range(3)]
        cross = math.sqrt(sum((closest[i] - pos[i]) ** 2 for i in range(3)))
        l1 = max(self.target_acceptance_radius, 5.0)
        along = math.sqrt(l1 * l1 - cross * cross) if l1 > cross else 0.0
        return [closest[i] + along * u[i] for i in range(3)]

    def _velocity_setpoint(self, waypoints, single: bool, ff):
        """``_generateVelocitySetpoint``: a velocity target toward the waypoint (plus the finite
        feedforward components); NaN target components leave the feedforward alone."""
        target = waypoints[1]
        xy_valid = math.isfinite(target[0]) and math.isfinite(target[1])
        z_valid = math.isfinite(target[2])
        vel = [float(ff[0]), float(ff[1]), float(ff[2])]
        tx, ty, tz = self.traj
        if xy_valid and z_valid:
            turning = not single and self._is_turning(target)  # (the trajectory is not moved between)
            cp = self._l1_point(waypoints) if turning else target
            d = (cp[0] - tx.x, cp[1] - ty.x, cp[2] - tz.x)
            n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            u = (d[0] / n, d[1] / n, d[2] / n) if n > 1e-12 else (0.0, 0.0, 0.0)
            xy_speed = self._max_xy_speed(waypoints)
            z_speed = self._max_z_speed(waypoints)
            if turning:
                xy_speed = min(self._max_speed_previous, xy_speed)
            else:
                self._max_speed_previous = xy_speed
            s = math.sqrt(xy_speed * xy_speed + z_speed * z_speed)
            c = [u[0] * s, u[1] * s, u[2] * s]
            _clamp_xy_norm(c, xy_speed, 0.5)
            _clamp_z_norm(c, z_speed, 0.5)
            for i in range(3):
                vel[i] = vel[i] + c[i] if math.isfinite(vel[i]) else c[i]
        elif xy_valid:
            cp = target if single or not self._is_turning(target) else self._l1_point(waypoints)
            dx, dy = cp[0] - tx.x, cp[1] - ty.x
            n = math.hypot(dx, dy)
            ux, uy = (dx / n, dy / n) if n > 1e-12 else (0.0, 0.0)
            xy_speed = self._max_xy_speed(waypoints)
            if self._is_turning(target):
                xy_speed = min(self._max_speed_previous, xy_speed)
            else:
                self._max_speed_previous = xy_speed
            for i, c in ((0, ux * xy_speed), (1, uy * xy_speed)):
                vel[i] = vel[i] + c if math.isfinite(vel[i]) else c
        elif z_valid:
            c = _sign(target[2] - tz.x) * self._max_z_speed(waypoints)
            vel[2] = vel[2] + c if math.isfinite(vel[2]) else c
        return vel

    # ----------------------------------------------------------------- one cycle
    def generate(self, position, waypoints, feedforward_velocity, dt: float,
                 force_zero_velocity: bool = False, single: bool = False) -> None:
        """``generateSetpoints``: one cycle of ``dt`` s.

        Parameters
        ----------
        position : sequence of 3 floats
            The vehicle's position (NED, m), for the time stretch.
        waypoints : sequence of three 3-sequences
            (previous, current, next) NED, m; NaN components: no target on that axis.
        feedforward_velocity : sequence of 3 floats
            Added to the velocity target; NaN: none (Land gives its descent speed here).
        force_zero_velocity : bool
            Brake to a stop (emergency braking).
        single : bool
            The single-waypoint overload (no L1 turn logic).
        """
        if force_zero_velocity:
            vel = [0.0, 0.0, 0.0]
        else:
            vel = self._velocity_setpoint(waypoints, single, feedforward_velocity)
        self.unsmoothed_velocity = vel
        if not (math.isfinite(vel[0]) and math.isfinite(vel[1]) and math.isfinite(vel[2])):
            return
        tx, ty, tz = self.traj
        ex, ey = tx.x - float(position[0]), ty.x - float(position[1])
        along = ex * tx.v + ey * ty.v
        stretch = 1.0
        emax = self.max_allowed_horizontal_error
        if emax > _FLT_EPSILON and along >= 0.0:
            stretch = 1.0 - min(max(math.hypot(ex, ey) / emax, 0.0), 1.0)
        if along < 0.0:
            stretch = 1.0
        for t in self.traj:
            t.update_traj(dt, stretch)
        self.jerk = [tx.j, ty.j, tz.j]
        self.acceleration = [tx.a, ty.a, tz.a]
        self.velocity = [tx.v, ty.v, tz.v]
        self.position = [tx.x, ty.x, tz.x]
        tx.update_durations(vel[0])
        ty.update_durations(vel[1])
        tz.update_durations(vel[2])
        VelocitySmoothing.time_synchronization(self.traj, 3)


def _clamp_xy_norm(v: list, max_xy: float, accuracy: float) -> None:
    """TrajectoryConstraints.hpp ``clampToXYNorm`` (in place)."""
    n = math.hypot(v[0], v[1])
    s = max_xy / n if n > _FLT_EPSILON else 1.0
    if s < 1.0:
        if max_xy < accuracy and n < accuracy:
            v[0] *= s
            v[1] *= s
        else:
            v[0] *= s
            v[1] *= s
            v[2] *= s


def _clamp_z_norm(v: list, max_z: float, accuracy: float) -> None:
    """TrajectoryConstraints.hpp ``clampToZNorm`` (in place)."""
    n = abs(v[2])
    s = max_z / n if n > _FLT_EPSILON else 1.0
    if s < 1.0:
        if max_z < accuracy and n < accuracy:
            v[2] *= s
        else:
            v[0] *= s
            v[1] *= s
            v[2] *= s
