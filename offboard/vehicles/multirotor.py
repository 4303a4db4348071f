"""The one physics model of the project: a quadrotor with an identified per-axis attitude plant.

Used by the mock PX4 flight controller (``mock_fcu``) and by in-process simulations. Pure
computation: no I/O, no MAVLink, no asyncio, no threads.

Model of one physics step of length ``h`` (default 1 ms), inputs held over the step:

1. rotor thrust commands clipped to ``[0, saturation T_max]``; each rotor a first-order lag
   ``T' = (u - T) / tau_r``, integrated exactly (DESIGN.md, "rotors");
2. the real rotor thrusts mixed back to collective thrust and torque by the X-frame allocation
   (``XAllocation.mix``, Eq. (2.11)), torque normalized by ``Airframe.torque_unit``;
3. per axis the identified plant ``G(s)`` of Eq. (2.5b)-(2.6) (normalized torque -> body rate,
   FRD), zero-order-hold exact (precomputed ``Ad, Bd``), with an optional input delay of an
   integer number of steps; its exact integral over the step gives the rotation vector;
4. attitude ``R' = R S(w)`` (Eq. (2.5a)) on SO(3) by the exponential map
   (Rodrigues in plain floats, as :func:`offboard.control.so3.integrate_body`, Appendix A.1);
5. translation, Eq. (2.15): ``m v' = m g e3 - T_c R e3 - R C_p R^T v_r - c_a |v_r| v_r + f_e``,
   ``v_r = v - v_wind`` (NED), by Heun's method (explicit trapezoidal RK2) for ``v`` and the
   trapezoidal rule for ``p``: exact for constant acceleration (free fall), second order
   otherwise; the thrust direction enters at the start and at the end of the step;
6. ground contact at ``z = 0`` (NED, ground at ``z >= 0``): a landed vehicle rests (``z = 0``,
   ``v = 0``, attitude level with its heading kept, plant states and ``w`` zero) until the
   vertical force would lift it; a touchdown stops it (no bounce).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np

from offboard import native
from offboard.control import so3
from offboard.control.allocation import XAllocation
from offboard.control.lti import block_diag, expm
from offboard.control.so3 import rodrigues_coefficients as _rodrigues
from offboard.vehicles.airframe import AXES, Airframe, load_airframe

__all__ = ["VehicleState", "Measurement", "Multirotor"]

#: Physics steps between projections of R back onto SO(3) (rounding only, see _substep).
_REPROJECT_EVERY = 1000
#: the compiled substep (offboard/native/physics.c), or None: the Python below is the reference
_PHYSICS = native.load("physics")


@dataclass
class VehicleState:
    """True state of the vehicle (copies; changing them does not change the simulation).

    Attributes
    ----------
    t : float
        Simulation time, s.
    p : ndarray, shape (3,)
        Position, m, world NED (ground at ``z = 0``, airborne ``z < 0``).
    v : ndarray, shape (3,)
        Velocity, m/s, world NED.
    R : ndarray, shape (3, 3)
        Attitude, body FRD -> world NED.
    w : ndarray, shape (3,)
        Body rate, rad/s, FRD.
    dw : ndarray, shape (3,)
        Body angular acceleration, rad/s^2, FRD (derivative of the plant output at the end of the step).
    T_rotors : ndarray, shape (4,)
        Real rotor thrusts (after lag), N, PX4 quad-X order.
    T_c : float
        Collective thrust of ``T_rotors``, N (Eq. (2.11)).
    tau : ndarray, shape (3,)
        Torque of ``T_rotors``, N m, FRD.
    landed : bool
        Resting on the ground.
    landed_time : float
        Time since touchdown (or since the reset on the ground), s; 0 when airborne.
    a : ndarray, shape (3,)
        Mean acceleration over the last physics step, m/s^2, world NED.
    """

    t: float
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    w: np.ndarray
    dw: np.ndarray
    T_rotors: np.ndarray
    T_c: float
    tau: np.ndarray
    landed: bool
    landed_time: float
    a: np.ndarray


@dataclass
class Measurement:
    """What an IMU and a state estimator report (noisy when the vehicle was built with ``noise=True``).

    Attributes
    ----------
    t : float
        s.
    q : ndarray, shape (4,)
        Attitude quaternion (w, x, y, z), body FRD -> world NED.
    w : ndarray, shape (3,)
        Gyro body rate, rad/s, FRD.
    p : ndarray, shape (3,)
        Position, m, NED.
    v : ndarray, shape (3,)
        Velocity, m/s, NED.
    accel : ndarray, shape (3,)
        Specific force ``R^T (a - g e3)``, m/s^2, body FRD (``(0, 0, -g)`` at rest).
    """

    t: float
    q: np.ndarray
    w: np.ndarray
    p: np.ndarray
    v: np.ndarray
    accel: np.ndarray


def _discretize(P, h: float):
    """Zero-order-hold discretization of a SISO plant and the exact integral of its output.

    With ``F = [[A, B, 0], [0, 0, 0], [C, D, 0]]``, ``expm(F h) = [[Ad, Bd, 0], [0, 1, 0], [Cq, Dq, 1]]``
    gives ``x(h) = Ad x0 + Bd u`` and ``int_0^h w dt = Cq x0 + Dq u`` for an input ``u`` held over
    the step. Returns ``(Ad, Bd, C, D, Cq, Dq, CA, CB)`` with ``dw = CA x + CB u`` (Eq. (2.6)).
    """
    A, B, C, D = (np.asarray(m, dtype=float) for m in (P.A, P.B, P.C, P.D))
    n = A.shape[0]
    F = np.zeros((n + 2, n + 2))
    F[:n, :n], F[:n, n], F[n + 1, :n], F[n + 1, n] = A, B[:, 0], C[0], D[0, 0]
    E = expm(F * h)
    return (E[:n, :n], E[:n, n], C[0].copy(), float(D[0, 0]), E[n + 1, :n], float(E[n + 1, n]),
            (C @ A)[0], float((C @ B)[0, 0]))


class Multirotor:
    """Quadrotor physics: rotor lag, X allocation, identified attitude plant, SO(3), Eq. (2.15), ground.

    Parameters
    ----------
    airframe : Airframe, optional
        The vehicle; ``None`` loads the default ANT-X airframe.
    seed : int, optional
        Seed of the sensor noise and of the wind gusts (both reproducible when given).
    noise : bool
        Add Gaussian noise (``airframe.noise`` standard deviations) to :meth:`measurement`.
        The true state is never perturbed.
    dt_physics : float
        Physics step ``h``, s; :meth:`step` integrates any integer multiple of it.
    desaturation : {None, 0, 1, 2}
        Allocation of :meth:`step_normalized`: ``None`` clips only (the thesis's ANT-X), 0/1/2
        PX4's sequential desaturation with that ``MC_AIRMODE`` (``XAllocation``).

    Notes
    -----
    Starts landed at the origin, level, heading north; :meth:`reset` places it elsewhere.
    ``airframe.delay`` is rounded to the nearest whole number of physics steps
    (``delay_steps``) and delays the normalized torque entering the plant (not the thrust).
    Cost of one physics step with the default first-order plants: about 6-8 us (CPython 3.11;
    :meth:`step_rotors`, the attitude in plain floats); :attr:`body_rate`, :attr:`position`,
    :attr:`velocity` and :meth:`measurement_floats` read the state without ndarrays.
    """

    def __init__(self, airframe: Airframe | None = None, seed: int | None = None, noise: bool = False,
                 dt_physics: float = 0.001, desaturation: int | None = None):
        self.airframe = af = load_airframe() if airframe is None else airframe
        if not (isinstance(dt_physics, (int, float)) and math.isfinite(dt_physics) and dt_physics > 0.0):
            raise ValueError(f"dt_physics must be a finite number > 0 s, got {dt_physics!r}")
        self.dt_physics = h = float(dt_physics)
        self.noise = bool(noise)
        self.desaturation = desaturation
        ss = np.random.SeedSequence(seed)
        s_noise, s_gust, s_dryden = ss.spawn(3)  # the first two as spawn(2) gave them
        self._rng = np.random.default_rng(s_noise)
        self._gust_rng = random.Random(int(s_gust.generate_state(1)[0]))

        # Rotor lag, exact: T(h) = u + (T0 - u) e, mean over the step u + (T0 - u) c.
        if af.rotor_tau > 0.0:
            self._lag_e = math.exp(-h / af.rotor_tau)
            self._lag_c = af.rotor_tau / h * (1.0 - self._lag_e)
        else:
            self._lag_e = self._lag_c = 0.0
        self._inv_m = 1.0 / af.mass
        self._g = af.g
        self._Cp_m = tuple(float(c) * self._inv_m for c in af.C_p)
        self._ca_m = af.c_a * self._inv_m
        self._tu = tuple(float(x) for x in af.torque_unit)
        self.set_saturation(af.saturation)

        # Plant, per axis, precomputed zoh matrices (Eq. (2.6)).
        parts = [_discretize(af.plants.matrices(a), h) for a in AXES]
        self._orders = tuple(p[0].shape[0] for p in parts)
        self._scalar = all(n == 1 for n in self._orders)
        if self._scalar:
            self._pl = tuple(tuple(float(np.ravel(x)[0]) for x in p) for p in parts)
        else:
            bd = block_diag
            self._Ad = bd(*[p[0] for p in parts])
            self._Bd = bd(*[p[1][:, None] for p in parts])
            self._C = bd(*[p[2][None, :] for p in parts])
            self._Cq = bd(*[p[4][None, :] for p in parts])
            self._CA = bd(*[p[6][None, :] for p in parts])
            self._D = np.diag([p[3] for p in parts])
            self._Dq = np.diag([p[5] for p in parts])
            self._CB = np.diag([p[7] for p in parts])
        self._Cpinv = [np.linalg.pinv(np.asarray(af.plants.matrices(a).C, dtype=float)) for a in AXES]
        #: the compiled substep when it applies (first-order plants), else None (set it to None
        #: to fly the pure-Python reference, e.g. to compare the two)
        self._native = _PHYSICS if self._scalar else None
        self.delay_steps = int(round(af.delay / h))

        self._wind_mean: tuple[float, ...] = (0.0, 0.0, 0.0)
        self._gust_std = (0.0, 0.0, 0.0)
        self._gust_phi = 0.0
        self._gusty = False
        self._gust = [0.0, 0.0, 0.0]
        self._wind: tuple[float, ...] = (0.0, 0.0, 0.0)
        self._fe_m = (0.0, 0.0, 0.0)
        #: gusts held until the first lift-off (hold_gusts)
        self._gusts_pending = False
        # the airframe's environment ([wind]): a constant mean and Dryden turbulence
        # (offboard.vehicles.wind), the same for the mock and the in-process engine
        wspec = af.wind
        self._dryden = None
        self._dry = (0.0, 0.0, 0.0)
        if wspec.turbulent:
            from offboard.vehicles.wind import DrydenTurbulence

            every = int(round(wspec.dt / h))
            if every < 1 or abs(every * h - wspec.dt) > 1e-9 * max(wspec.dt, h):
                raise ValueError(f"wind.dryden.dt = {wspec.dt!r} s is not a positive integer multiple "
                                 f"of dt_physics = {h} s")
            self._dryden = DrydenTurbulence(wspec.dryden_sigma, wspec.dryden_L, wspec.dryden_airspeed,
                                            every * h, seed=s_dryden)
            self._dryden_every = every
            self._dryden_k = 0
        self.set_wind()
        self.reset()

    # ---- configuration ------------------------------------------------------------------
    def set_saturation(self, saturation: float) -> None:
        """Usable fraction of ``T_max`` in (0, 1] (the thesis flew 0.7 and 1.0); rebuilds the allocation."""
        s = float(saturation)
        if not 0.0 < s <= 1.0:
            raise ValueError(f"saturation must be in (0, 1], got {saturation!r}")
        af = self.airframe
        self.saturation = s
        self._T_hi = s * af.T_max
        self.allocation = alloc = XAllocation(arm=af.arm, k_yaw=af.k_yaw, T_max=af.T_max, saturation=s,
                                              mass=af.mass, g=af.g, desaturation=self.desaturation)
        if not np.allclose(np.asarray(alloc.torque_unit, dtype=float), af.torque_unit, rtol=1e-9, atol=0.0):
            raise RuntimeError(f"XAllocation.torque_unit {alloc.torque_unit} differs from the airframe's "
                               f"{af.torque_unit}: the normalized torque would mean two things")
        # XAllocation.mix is linear: its matrix from unit thrusts, checked on one more vector.
        cols = []
        for i in range(4):
            e = np.zeros(4)
            e[i] = 1.0
            T_c, tau = alloc.mix(e)
            cols.append([float(T_c), *np.asarray(tau, dtype=float).tolist()])
        M = np.array(cols).T
        probe = np.array([0.3, 1.1, 0.7, 0.2])
        T_c, tau = alloc.mix(probe)
        if not np.allclose(M @ probe, [float(T_c), *np.asarray(tau, dtype=float)], rtol=1e-12, atol=1e-15):
            raise RuntimeError("XAllocation.mix is not linear in the rotor thrusts")
        self._mix_matrix = M
        self._mix = tuple(tuple(float(x) for x in row) for row in M)
        self._kconf = object()  # the configuration changed (the compiled step's cache key)

    def set_wind(self, mean=(0.0, 0.0, 0.0), gust_std=0.0, gust_tau: float = 1.0) -> None:
        """Wind velocity ``v_W`` (m/s, NED) of Eq. (2.10): constant ``mean`` plus seeded gusts.

        Gusts are a first-order Gauss-Markov process per axis with standard deviation
        ``gust_std`` (m/s, scalar or (3,)) and correlation time ``gust_tau`` (s), discretized
        exactly: ``g_k+1 = phi g_k + std sqrt(1 - phi^2) n_k``, ``phi = exp(-h / gust_tau)``,
        started from its stationary distribution.

        The airframe's own wind (``airframe.wind``: its constant mean and its Dryden
        turbulence, :mod:`offboard.vehicles.wind`) is added on top and is not changed here:
        the total is ``mean + gusts + wind.mean + Dryden``, the Dryden ``u`` component along
        the horizontal direction of ``mean + wind.mean`` (north if none), ``v`` 90 deg to its
        right, ``w`` down.
        """
        mean = np.asarray(mean, dtype=float).reshape(3)
        std = np.broadcast_to(np.asarray(gust_std, dtype=float), (3,))
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0.0)):
            raise ValueError("wind mean must be finite and gust_std finite and >= 0")
        if not (math.isfinite(gust_tau) and gust_tau > 0.0):
            raise ValueError(f"gust_tau must be > 0 s, got {gust_tau!r}")
        wm = self.airframe.wind.mean
        self._wind_mean = tuple(float(m) + float(a) for m, a in zip(mean.tolist(), wm))
        self._gust_std = tuple(std.tolist())
        self._gust_phi = math.exp(-self.dt_physics / gust_tau)
        self._gust_k = tuple(s * math.sqrt(1.0 - self._gust_phi ** 2) for s in self._gust_std)
        self._markov = any(s > 0.0 for s in self._gust_std)
        self._gusty = (self._markov or self._dryden is not None) and not self._gusts_pending
        self._gust = [self._gust_rng.gauss(0.0, s) if s > 0.0 else 0.0 for s in self._gust_std]
        n, e = self._wind_mean[0], self._wind_mean[1]
        hn = math.hypot(n, e)
        self._dry_dir = (n / hn, e / hn) if hn > 0.0 else (1.0, 0.0)
        if self._dryden is not None:
            self._dry = self._dryden_ned(self._dryden.value)
        self._wind = tuple(m + g + d for m, g, d in zip(self._wind_mean, self._gust, self._dry))
        self._kconf = object()  # the configuration changed (the compiled step's cache key)

    def hold_gusts(self) -> None:
        """Hold the gusts (Dryden, Gauss-Markov) at their stationary initial draw while the vehicle
        rests on the ground before its first lift-off; they run from the step it lifts off.

        So the gusts a flight meets are those of its seed from its lift-off on, whatever the
        time spent on the ground before (the mock FCU's pre-flight is longer over MAVLink than
        in the in-process engine): the same turbulence on both campaign engines. The process
        starts stationary, so it is stationary from the lift-off too. The mock's vehicle holds
        them (``SimulatedPX4``); a bare ``Multirotor`` runs them from ``t = 0``, landed or not.
        A vehicle in the air (or put there by :meth:`reset`) runs them at once.
        """
        if self._landed:
            self._gusts_pending = True
            self._gusty = False
            self._kconf = object()

    def _start_gusts(self) -> None:
        """The first lift-off after :meth:`hold_gusts`: the gusts run from the next step on
        (the Dryden filter's 1 / dt sampling counted from here)."""
        self._gusts_pending = False
        self._gusty = self._markov or self._dryden is not None
        if self._dryden is not None:
            self._dryden_k = 0
        self._kconf = object()

    def _dryden_ned(self, uvw) -> tuple[float, float, float]:
        """Dryden ``(u, v, w)`` (along, across to the right, down) -> NED, m/s."""
        c, s = self._dry_dir
        u, v, w = uvw
        return (c * u - s * v, s * u + c * v, w)

    def set_external_force(self, f_e=(0.0, 0.0, 0.0)) -> None:
        """External force ``f_e`` of Eq. (2.13), N, world NED, held until changed."""
        f = np.asarray(f_e, dtype=float).reshape(3)
        if not np.all(np.isfinite(f)):
            raise ValueError("external force must be finite")
        self._fe_m = tuple((f * self._inv_m).tolist())
        self._kconf = object()  # the configuration changed (the compiled step's cache key)

    @property
    def wind(self) -> np.ndarray:
        """Current wind velocity (mean + gust), m/s, NED."""
        return np.array(self._wind)

    @property
    def wind_floats(self) -> tuple[float, float, float]:
        """:attr:`wind` as plain floats, m/s, NED (no ndarray: what telemetry reads every message)."""
        w = self._wind
        return (w[0], w[1], w[2])

    def reset(self, p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), R=None, w=None, T_rotors=None, t: float = 0.0,
              level: bool = True) -> None:
        """Place the vehicle.

        Parameters
        ----------
        p, v : array_like, shape (3,)
            Position (m) and velocity (m/s), NED. ``p[2] >= 0`` puts it landed on the ground
            (``z = 0``, ``v = 0``, level with the heading of ``R``).
        R : ndarray, shape (3, 3), optional
            Attitude (identity if omitted); must be a rotation.
        w : array_like, shape (3,), optional
            Initial body rate, rad/s (airborne only): the plant states are set to the
            minimum-norm ``x`` with ``C x = w``.
        T_rotors : array_like, shape (4,), optional
            Initial rotor thrusts, N; default hover thrust in the air, 0 on the ground.
        t : float
            Initial time, s.
        level : bool
            On the ground, level the attitude (its heading kept: flat ground, the default);
            False keeps ``R`` as given: a vehicle resting on a slope or an uneven pad keeps that
            tilt until it lifts off (the ground holds it still; a later touchdown levels it).
        """
        af = self.airframe
        p = [float(x) for x in np.asarray(p, dtype=float).reshape(3)]
        v = [float(x) for x in np.asarray(v, dtype=float).reshape(3)]
        R = np.eye(3) if R is None else np.array(R, dtype=float)
        if not so3.is_rotation(R, 1e-9):
            raise ValueError("R must be a rotation matrix")
        self._k0, self._k = float(t), 0
        self._t = float(t)
        self._landed = p[2] >= 0.0
        self._X = [np.zeros(n) for n in self._orders]
        self._w = [0.0, 0.0, 0.0]
        self._dw = [0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]
        if self._landed:
            p[2] = 0.0
            v = [0.0, 0.0, 0.0]
            if level:
                R = _level(R)
            T0 = [0.0] * 4
        else:
            T0 = [min(af.hover_thrust, self._T_hi)] * 4
            if w is not None:
                w = np.asarray(w, dtype=float).reshape(3)
                self._X = [(self._Cpinv[i] * w[i]).ravel() for i in range(3)]
                self._w = [float(x) for x in w]
        if T_rotors is not None:
            T0 = [min(max(float(x), 0.0), self._T_hi) for x in np.asarray(T_rotors, dtype=float).reshape(4)]
        self._T = T0
        self._p, self._v = p, v
        self._R = R
        self._Rl = R.tolist()
        self._nrot = 0
        self._t_touch = self._t
        # one of the two is None (self._scalar says which); each is read only under its own branch
        self._plant_vec: np.ndarray = None if self._scalar else np.concatenate(self._X)  # type: ignore[assignment]
        self._xs: list[float] = [float(x[0]) for x in self._X] if self._scalar else None  # type: ignore[assignment]
        self._delay_buf = [(0.0, 0.0, 0.0)] * self.delay_steps
        self._delay_i = 0
        if self._gusts_pending and not self._landed:
            self._start_gusts()  # placed in the air: the gusts run

    # ---- integration --------------------------------------------------------------------
    def _nsteps(self, dt: float | None) -> int:
        if dt is None:
            return 1
        n = int(round(dt / self.dt_physics))
        if n < 1 or abs(n * self.dt_physics - dt) > 1e-9 * max(dt, self.dt_physics):
            raise ValueError(f"dt = {dt!r} s is not a positive integer multiple of dt_physics = {self.dt_physics} s")
        return n

    def step(self, u_rotor_cmd, dt: float | None = None) -> None:
        """Advance by ``dt`` (default one physics step) with rotor thrust commands held.

        Parameters
        ----------
        u_rotor_cmd : array_like, shape (4,)
            Rotor thrust commands, N, PX4 quad-X order; clipped to ``[0, saturation T_max]``.
        dt : float, optional
            Duration, s, an integer multiple of ``dt_physics``.
        """
        if len(u_rotor_cmd) != 4:
            raise ValueError(f"u_rotor_cmd must have 4 rotor thrusts, got {len(u_rotor_cmd)}")
        hi = self._T_hi
        u = []
        for x in u_rotor_cmd:
            x = float(x)
            if not math.isfinite(x):
                raise ValueError(f"rotor thrust command is not finite: {u_rotor_cmd!r}")
            u.append(0.0 if x < 0.0 else (hi if x > hi else x))
        u0, u1, u2, u3 = u
        n = self._nsteps(dt)
        if self._native is not None:
            self._native.multirotor_steps(self, u0, u1, u2, u3, n)
            return
        for _ in range(n):
            self._substep(u0, u1, u2, u3)

    def step_rotors(self, u0: float, u1: float, u2: float, u3: float) -> None:
        """One physics step with four rotor thrust commands (N, PX4 quad-X order) as floats.

        The hot-path form of :meth:`step` for one step: commands already inside
        ``[0, saturation T_max]`` go straight to the integrator; anything else (outside the
        range, NaN) takes :meth:`step`'s clipping and checks.
        """
        hi = self._T_hi
        if 0.0 <= u0 <= hi and 0.0 <= u1 <= hi and 0.0 <= u2 <= hi and 0.0 <= u3 <= hi:
            if self._native is not None:
                self._native.multirotor_steps(self, u0, u1, u2, u3, 1)
            else:
                self._substep(u0, u1, u2, u3)
        else:
            self.step((u0, u1, u2, u3))

    @property
    def position(self) -> tuple[float, float, float]:
        """True position, m, NED, as plain floats (``state.p`` without the copy)."""
        p = self._p
        return (p[0], p[1], p[2])

    @property
    def velocity(self) -> tuple[float, float, float]:
        """True velocity, m/s, NED, as plain floats (``state.v`` without the copy)."""
        v = self._v
        return (v[0], v[1], v[2])

    def step_normalized(self, thrust_norm: float, torque_norm, dt: float | None = None) -> None:
        """Advance with a normalized collective thrust (0..1 of ``4 T_max``) and torque (per axis, -1..1).

        Allocated to rotor thrusts by ``XAllocation.allocate_normalized`` (clipped rotors; PX4's
        desaturation only if the vehicle was built with ``desaturation``), then :meth:`step`.
        """
        self.step(self.allocation.allocate_normalized(thrust_norm, torque_norm)[0], dt)

    def _accel(self, vx: float, vy: float, vz: float, R, Tc: float) -> tuple[float, float, float]:
        """Right-hand side of Eq. (2.15b) divided by m, m/s^2, world NED (plain floats)."""
        wx, wy, wz = self._wind
        rx, ry, rz = vx - wx, vy - wy, vz - wz
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
        cx, cy, cz = self._Cp_m
        bx = (r00 * rx + r10 * ry + r20 * rz) * cx  # C_p R^T v_r / m
        by = (r01 * rx + r11 * ry + r21 * rz) * cy
        bz = (r02 * rx + r12 * ry + r22 * rz) * cz
        s = self._ca_m * math.sqrt(rx * rx + ry * ry + rz * rz)
        k = Tc * self._inv_m
        fx, fy, fz = self._fe_m
        return (-k * r02 - (r00 * bx + r01 * by + r02 * bz) - s * rx + fx,
                -k * r12 - (r10 * bx + r11 * by + r12 * bz) - s * ry + fy,
                self._g - k * r22 - (r20 * bx + r21 * by + r22 * bz) - s * rz + fz)

    def _substep(self, u0: float, u1: float, u2: float, u3: float) -> None:
        h = self.dt_physics
        # 1. rotor lag, exact; the mean thrust over the step drives the rest.
        T0, T1, T2, T3 = self._T
        c, e = self._lag_c, self._lag_e
        m0, m1, m2, m3 = u0 + (T0 - u0) * c, u1 + (T1 - u1) * c, u2 + (T2 - u2) * c, u3 + (T3 - u3) * c
        self._T = [u0 + (T0 - u0) * e, u1 + (T1 - u1) * e, u2 + (T2 - u2) * e, u3 + (T3 - u3) * e]
        # 2. mix back to (T_c, tau), normalize the torque.
        M0, M1, M2, M3 = self._mix
        Tc = M0[0] * m0 + M0[1] * m1 + M0[2] * m2 + M0[3] * m3
        tu = self._tu
        n0 = (M1[0] * m0 + M1[1] * m1 + M1[2] * m2 + M1[3] * m3) / tu[0]
        n1 = (M2[0] * m0 + M2[1] * m1 + M2[2] * m2 + M2[3] * m3) / tu[1]
        n2 = (M3[0] * m0 + M3[1] * m1 + M3[2] * m2 + M3[3] * m3) / tu[2]
        if self.delay_steps:
            i, buf = self._delay_i, self._delay_buf
            old = buf[i]
            buf[i] = (n0, n1, n2)
            n0, n1, n2 = old
            self._delay_i = (i + 1) % self.delay_steps
        if self._gusty:
            gs = self._gust
            if self._markov:
                phi, gr, gk = self._gust_phi, self._gust_rng, self._gust_k
                for j in range(3):
                    if gk[j]:
                        gs[j] = phi * gs[j] + gk[j] * gr.gauss(0.0, 1.0)
            if self._dryden is not None:
                self._dryden_k += 1
                if self._dryden_k >= self._dryden_every:
                    self._dryden_k = 0
                    self._dry = self._dryden_ned(self._dryden.step())
            d, wm = self._dry, self._wind_mean
            self._wind = (wm[0] + gs[0] + d[0], wm[1] + gs[1] + d[1], wm[2] + gs[2] + d[2])
        self._k += 1
        self._t = self._k0 + self._k * h

        R0 = self._Rl
        if self._landed:
            # 6. resting: lift off only when the vertical force would accelerate it upwards.
            if self._accel(0.0, 0.0, 0.0, R0, Tc)[2] >= 0.0:
                return
            self._landed = False
            if self._gusts_pending:
                self._start_gusts()

        # 3. identified plant per axis (zoh exact), rotation vector = exact integral of w.
        if self._scalar:
            xs = self._xs
            w, dw, rot = [0.0] * 3, [0.0] * 3, [0.0] * 3
            for j, u in ((0, n0), (1, n1), (2, n2)):
                ad, bd, cc, dd, cq, dq, ca, cb = self._pl[j]
                x = xs[j]
                rot[j] = cq * x + dq * u
                x = ad * x + bd * u
                xs[j] = x
                w[j] = cc * x + dd * u
                dw[j] = ca * x + cb * u
        else:
            U = np.array((n0, n1, n2))
            X = self._plant_vec
            rot = (self._Cq @ X + self._Dq @ U).tolist()
            X = self._Ad @ X + self._Bd @ U
            self._plant_vec = X
            w = (self._C @ X + self._D @ U).tolist()
            dw = (self._CA @ X + self._CB @ U).tolist()
        self._w, self._dw = w, dw

        # 4. attitude on SO(3), exponential map of the mean rate over the step.
        if rot[0] or rot[1] or rot[2]:
            R1 = _mul_expm(R0, rot[0], rot[1], rot[2])
            self._nrot += 1
            if self._nrot >= _REPROJECT_EVERY:
                R1 = self._reproject(R1)
                self._nrot = 0
            self._Rl = R1
            self._R = None  # the ndarray is built on demand (_R_array)
        else:
            R1 = R0

        # 5. translation (2.15): Heun for v, trapezoid for p.
        vx, vy, vz = self._v
        a1 = self._accel(vx, vy, vz, R0, Tc)
        a2 = self._accel(vx + h * a1[0], vy + h * a1[1], vz + h * a1[2], R1, Tc)
        ax, ay, az = 0.5 * (a1[0] + a2[0]), 0.5 * (a1[1] + a2[1]), 0.5 * (a1[2] + a2[2])
        wx, wy, wz = vx + h * ax, vy + h * ay, vz + h * az
        px, py, pz = self._p
        pz = pz + 0.5 * h * (vz + wz)
        self._p = [px + 0.5 * h * (vx + wx), py + 0.5 * h * (vy + wy), pz]
        if pz >= 0.0:
            self._touchdown()
            return
        self._v = [wx, wy, wz]
        self._a = [ax, ay, az]

    @staticmethod
    def _reproject(R1: list) -> list:
        """``R1`` (rows) projected back onto SO(3): one Newton step of the polar decomposition.

        Rounding of exp(S(.)) repeats coherently at a constant rate (~3e-17 per step with the
        1 - cos form); every :data:`_REPROJECT_EVERY` rotations this removes it (numpy; the
        compiled substep calls this same function).
        """
        R = np.array(R1)
        return (1.5 * R - 0.5 * (R @ R.T @ R)).tolist()

    def _touchdown(self) -> None:
        """Stop on the ground (no bounce): z = 0, v = 0, level attitude with the heading kept."""
        self._landed = True
        self._t_touch = self._t
        self._p[2] = 0.0
        self._v = [0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]
        self._w = [0.0, 0.0, 0.0]
        self._dw = [0.0, 0.0, 0.0]
        self._R = _level(self._R_array())
        self._Rl = self._R.tolist()
        if self._scalar:
            self._xs = [0.0, 0.0, 0.0]
        else:
            self._plant_vec = np.zeros_like(self._plant_vec)

    # ---- outputs ------------------------------------------------------------------------
    def _R_array(self) -> np.ndarray:
        """The attitude as an ndarray (the hot path keeps it as nested lists, ``_Rl``)."""
        if self._R is None:
            self._R = np.array(self._Rl)
        return self._R

    @property
    def t(self) -> float:
        """Simulation time, s."""
        return self._t

    @property
    def landed(self) -> bool:
        """True while resting on the ground."""
        return self._landed

    @property
    def landed_time(self) -> float:
        """Time since touchdown (or since a reset on the ground), s; 0 when airborne."""
        return self._t - self._t_touch if self._landed else 0.0

    @property
    def body_rate(self) -> tuple[float, float, float]:
        """True body rate ``w`` (plant output, Eq. (2.6)), rad/s, FRD, as plain floats.

        The same value as ``state.w`` without copying the whole state into ndarrays (about
        0.1 us against several us): what a rate controller reads every physics step.
        """
        w = self._w
        return (w[0], w[1], w[2])

    @property
    def plant_states(self) -> list[np.ndarray]:
        """Internal states of the three axis plants (roll, pitch, yaw)."""
        if self._scalar:
            return [np.array([x]) for x in self._xs]
        return np.split(self._plant_vec.copy(), np.cumsum(self._orders)[:-1])

    @property
    def state(self) -> VehicleState:
        """A copy of the true state."""
        T = np.array(self._T)
        mixed = self._mix_matrix @ T
        return VehicleState(
            t=self._t, p=np.array(self._p), v=np.array(self._v), R=self._R_array().copy(),
            w=np.array(self._w), dw=np.array(self._dw), T_rotors=T, T_c=float(mixed[0]),
            tau=mixed[1:].copy(), landed=self._landed, landed_time=self.landed_time, a=np.array(self._a))

    def measurement(self) -> Measurement:
        """What an IMU / estimator would report; Gaussian noise (``airframe.noise``) only if ``noise``.

        The attitude noise is a small body-frame rotation ``R exp(S(n))``, ``n ~ N(0, s^2 I)``.
        The accelerometer gives the specific force ``R^T (a - g e3)`` in FRD.
        """
        R = self._R_array()
        w = np.array(self._w)
        p = np.array(self._p)
        v = np.array(self._v)
        a = np.array(self._a)
        a[2] -= self._g
        acc = R.T @ a
        if self.noise:
            ns, rng = self.airframe.noise, self._rng
            z = rng.standard_normal(15)
            R = R @ so3.expm_so3(ns.attitude * z[0:3])
            w = w + ns.gyro * z[3:6]
            p = p + ns.position * z[6:9]
            v = v + ns.velocity * z[9:12]
            acc = acc + ns.accel * z[12:15]
        return Measurement(t=self._t, q=so3.rot_to_quat(R), w=w, p=p, v=v, accel=acc)

    def measurement_floats(self) -> tuple:
        """:meth:`measurement` as plain floats: ``(t, q, w, p, v, accel)``, tuples of 4 / 3.

        The same values (and, with noise, the same draws of the generator) without the
        ndarrays when ``noise`` is off: what a telemetry loop reads every message.
        """
        if self.noise:
            m = self.measurement()
            return (m.t, tuple(m.q.tolist()), _tuple3(m.w), _tuple3(m.p), _tuple3(m.v), _tuple3(m.accel))
        R = self._Rl
        ax, ay, az = self._a
        az -= self._g
        acc = tuple(R[0][i] * ax + R[1][i] * ay + R[2][i] * az for i in range(3))
        q = so3.rot_to_quat_rows(R)
        w, p, v = self._w, self._p, self._v
        return (self._t, q, (w[0], w[1], w[2]), (p[0], p[1], p[2]), (v[0], v[1], v[2]), acc)


def _tuple3(a) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _mul_expm(R, x: float, y: float, z: float) -> list:
    """``R exp(S(phi))`` for the rotation vector ``phi = (x, y, z)`` (rad), in plain floats.

    The exponential map by Rodrigues' formula (Eq. (2.2), Appendix A.1) with the coefficients
    of :func:`offboard.control.so3.expm_so3`, the one float kernel
    :func:`~offboard.control.so3.rodrigues_coefficients` (``(1 - cos th) / th^2`` written as
    ``(sin(th/2) / (th/2))^2 / 2``, free of cancellation), times ``R`` (rows, nested lists): the
    body-frame step ``R' = R S(w)`` of Eq. (2.5a) without ndarray overhead.
    """
    a, b = _rodrigues(x * x + y * y + z * z)
    e00, e01, e02 = 1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y
    e10, e11, e12 = b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x
    e20, e21, e22 = b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)
    return [[r0 * e00 + r1 * e10 + r2 * e20, r0 * e01 + r1 * e11 + r2 * e21, r0 * e02 + r1 * e12 + r2 * e22]
            for r0, r1, r2 in R]


def _level(R: np.ndarray) -> np.ndarray:
    """The level attitude with the heading of ``R`` (yaw of its body x axis)."""
    return so3.rot_z(math.atan2(R[1, 0], R[0, 0]))
