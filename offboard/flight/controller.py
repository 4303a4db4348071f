"""The whole per-step control law of a flight (pure: no I/O, no clock, no MAVLink).

One :meth:`FlightController.step` is DESIGN.md's "Data flow"::

    setpoint (the flight plan's: take-off ramp, ...)    p_d, v_d, a_d, yaw_d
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

import numpy as np

from offboard.control.command_filter import GeometricCommandFilter
from offboard.control.inner_loop import RatePID
from offboard.control.outer_loop import GeodesicOuterLoop, HierarchicalOuterLoop, Prop22Warning
from offboard.control.position import PositionController, attitude_lee_floats, attitude_px4_floats
from offboard.control.so3 import logm_floats as _logm_floats
from offboard.control.so3 import quat_flat as _quat_flat
from offboard.control.so3 import quat_to_euler, quat_to_rows, rows_to_euler

__all__ = ["Command", "FlightController", "quat_to_rows", "rows_to_euler", "quat_to_euler"]

_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False
_ZEROS = (0.0, 0.0, 0.0)
_ndarray = np.ndarray
_array = np.array
_fromiter = np.fromiter
_sqrt, _asin, _atan2 = math.sqrt, math.asin, math.atan2
#: the TypeError of a step without a setpoint (the same text as the compiled law's)
_NO_SETPOINT = "step() needs a setpoint: the controller has no trajectory (the flight plan gives the setpoints)"


def _floats3(x):
    """A 3-vector as Python floats: an ndarray read with ``tolist()``, a tuple as it is."""
    t = type(x)
    if t is tuple:
        return x
    if t is _ndarray:
        return x.tolist()
    return (float(x[0]), float(x[1]), float(x[2]))


def _limit(v) -> float:
    """A speed limit of the flight file (m/s; 0 = none) as :class:`PositionController` takes it."""
    v = float(v)
    return math.inf if v <= 0.0 else v


class _Array:
    """A :class:`Command` field kept as Python floats and made an ``ndarray`` when first read."""

    def __init__(self, build) -> None:
        self.build = build

    def __set_name__(self, owner, name: str) -> None:
        self.cache = "_c" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        try:
            return getattr(obj, self.cache)
        except AttributeError:
            value = self.build(obj)
            setattr(obj, self.cache, value)
            return value


def _floats_array(x, n: int) -> np.ndarray:
    """``n`` floats as a new (writable) array: a tuple of the Python step, or the compiled step's
    ``bytes`` (the same doubles, packed)."""
    if type(x) is bytes:
        return np.frombuffer(x, float, n).copy()
    return _fromiter(x, float, n)


def _filter_rows(c):
    F = c._F  # R_f (9), w_f, dw_f, as the command filter's own outputs: views of one (5, 3) array
    if F is None:
        return None
    A = _floats_array(F, 15).reshape(5, 3)
    return A[0:3], A[3], A[4]


def _outer_rows(c):
    A = _floats_array(c._O, 21).reshape(7, 3)  # as OuterLoopOutput: w_v, dw_v, R_e, gamma, gamma_dot
    return A[1], A[2:5], A[5]


class Command:
    """Output of one control step and everything the flight log needs from it.

    The control step computes in Python floats; the array fields are made from them when first
    read (and then kept), so a step whose command is only sent and logged builds none of them.
    :attr:`w_v_floats` is the setpoint as sent. Fields are attributes (not a tuple).

    Attributes
    ----------
    w_v : ndarray, shape (3,)
        Body-rate setpoint (2.23a), rad/s FRD, clamped to the envelope.
    w_v_floats : tuple of 3 floats
        The same, as Python floats.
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
    p_d, v_d : ndarray (or sequence), shape (3,)
        Position (m) and velocity (m/s) setpoint, NED, as the setpoint gave them.
    yaw_sp : float
        The setpoint's yaw ``yaw_d``, rad (not wrapped).
    rate_clamped : bool
        ``w_v`` was clamped to the envelope.
    """

    __slots__ = ("w_v_floats", "thrust_norm", "torque_norm", "att_err", "T_c", "euler_d", "p_d", "v_d", "yaw_sp",
                 "rate_clamped", "_f", "_rd", "_F", "_O",
                 "_cw_v", "_cR_d", "_cf_d", "_c_filt", "_c_outer")  # the _Array caches

    def __init__(self, w_v, thrust_norm, torque_norm, att_err, T_c, euler_d, p_d, v_d, yaw_sp, rate_clamped,
                 f_d, R_d, filtered, outer) -> None:
        self.w_v_floats = w_v
        self.thrust_norm = thrust_norm
        self.torque_norm = torque_norm
        self.att_err = att_err
        self.T_c = T_c
        self.euler_d = euler_d
        self.p_d = p_d
        self.v_d = v_d
        self.yaw_sp = yaw_sp
        self.rate_clamped = rate_clamped
        # (the compiled step, offboard/native/law.c, makes a Command without __init__ and gives
        # _rd, _F and _O as bytes of the same doubles)
        self._f = f_d  # 3 floats
        self._rd = R_d  # 9 floats, row by row
        self._F = filtered  # the filter's 15 floats, or None (no feedforward)
        self._O = outer  # the outer loop's 21 floats

    w_v = _Array(lambda c: _array(c.w_v_floats))
    f_d = _Array(lambda c: _array(c._f))
    R_d = _Array(lambda c: _floats_array(c._rd, 9).reshape(3, 3))
    _filt = _Array(_filter_rows)
    _outer = _Array(_outer_rows)

    @property
    def R_f(self) -> np.ndarray:
        f = self._filt
        return self.R_d if f is None else f[0]

    @property
    def w_d(self) -> np.ndarray:
        f = self._filt
        return _ZERO3 if f is None else f[1]

    @property
    def dw_d(self) -> np.ndarray:
        f = self._filt
        return _ZERO3 if f is None else f[2]

    @property
    def dw_v(self) -> np.ndarray:
        return self._outer[0]

    @property
    def R_e(self) -> np.ndarray:
        return self._outer[1]

    @property
    def gamma(self) -> np.ndarray:
        return self._outer[2]

    def __repr__(self) -> str:
        return (f"Command(w_v={self.w_v_floats}, thrust_norm={self.thrust_norm!r}, att_err={self.att_err!r}, "
                f"T_c={self.T_c!r}, rate_clamped={self.rate_clamped})")


class FlightController:
    """The per-step law of a flight (see the module docstring), built from explicit gains.

    The constructor takes the gain and limit objects themselves (the flight file's sections, as
    :func:`~offboard.flight.config.load_flight` validated them, or built by hand);
    :meth:`from_config` picks them out of a whole flight. The controller has no trajectory and
    no clock: :meth:`step` tracks the setpoint it is given (the flight plan's,
    :class:`~offboard.flight.plan.FlightPlan`).

    Why the constructor takes the gains rather than the flight: the law depends on them only
    (not on the trajectory, the link, the log or the mock), so what it reads is in its
    signature, a caller that tunes or tests one gain builds it from the objects themselves,
    and :meth:`from_config` is the one place that maps a flight file's sections onto them.

    Parameters
    ----------
    position : offboard.flight.config.PositionConfig
        The position controller's gains and limits ``[control.position]``: ``kp``, ``kd``,
        ``ki``, ``i_limit``, ``tilt_max``, ``thrust_max``, ``anti_windup``, ``i_speed``,
        ``vel_max_*`` (and ``drag_compensation``, see below).
    command_filter : offboard.flight.config.CommandFilterConfig
        ``omega_n``, ``xi`` of the geometric command filter (2.37).
    outer : offboard.flight.config.HierarchicalConfig or offboard.flight.config.GeodesicConfig
        The outer loop's gains; their type selects the law (hierarchical: ``K_r``; geodesic:
        ``k2``, ``k_max``, ``k_min``, ``n``, ``feedforward_mask``).
    airframe : offboard.vehicles.airframe.Airframe
        Mass, ``g``, ``T_max`` (thrust scaling), the drag terms ``C_p``, ``c_a`` and, in torque
        mode, the geometry of the allocation.
    rate_hz : float
        The control rate (``control.rate_hz``): the nominal step the dt clamp and the rate PID
        refer to.
    max_rate : float
        The body-rate envelope, rad/s (``safety.max_rate``): ``w_v`` is clamped to it.
    inner : offboard.flight.config.InnerConfig, optional
        The rate PID (2.36) of torque mode (``control.setpoint_mode = "torque"``); None: body-rate
        mode.
    attitude_rule : {"lee", "px4"}
        How ``R_d`` is built from ``f_d`` and the yaw (``control.attitude_rule``).
    feedforward : bool
        Feed the command filter's ``w_d``, ``dw_d`` forward (``control.feedforward``).
    saturation : float, optional
        Usable fraction of ``T_max`` the thrust limit of the position controller refers to
        (``position.thrust_max`` is a fraction of ``4 T_max saturation``). Default: the
        airframe's; ``offboard fly --mock`` passes the mock's ``mock.saturation``.
    drag_compensation : bool, optional
        Feed the airframe's drag of (2.19) forward (module docstring). Default:
        ``position.drag_compensation`` if it has one, else True.
    native : bool, optional
        None: the compiled law when it is built and covers the configuration; True: require it;
        False: the Python step.

    Notes
    -----
    The position controller's integral clamp: the flight file gives ``i_limit`` as a clamp of
    the position-error integral (m s); :class:`~offboard.control.position.PositionController`
    clamps the integral *acceleration* ``ki int e`` (m/s^2), so it receives ``ki * i_limit``.
    ``position.anti_windup`` (default ``"px4"``: PX4's velocity-loop cascade with conditional
    integration, see :class:`~offboard.control.position.PositionController`), ``i_speed`` and
    the speed limits ``vel_max_*`` (0 in the file: none) are passed on.
    """

    def __init__(self, position, command_filter, outer, airframe, *, rate_hz: float, max_rate: float,
                 inner=None, attitude_rule: str = "lee", feedforward: bool = True, saturation: float | None = None,
                 drag_compensation: bool | None = None, native: bool | None = None):
        from offboard.flight.config import GeodesicConfig, HierarchicalConfig

        af = airframe
        self.airframe = af
        self.rate_hz = float(rate_hz)
        self.dt_nominal = 1.0 / self.rate_hz
        self.T_max = float(af.T_max)
        self._inv_4tmax = 1.0 / (4.0 * self.T_max)
        self.saturation = float(af.saturation if saturation is None else saturation)
        pc = position
        ki = np.asarray(pc.ki, dtype=float)
        self._position = PositionController(
            af.mass, kp=pc.kp, kd=pc.kd, ki=pc.ki, tilt_max=pc.tilt_max,
            thrust_max=pc.thrust_max * 4.0 * self.T_max * self.saturation, g=af.g,
            i_limit=ki * float(pc.i_limit), anti_windup=pc.anti_windup, i_speed=pc.i_speed,
            vel_max_xy=_limit(pc.vel_max_xy), vel_max_up=_limit(pc.vel_max_up), vel_max_down=_limit(pc.vel_max_down),
        )
        if drag_compensation is None:
            drag_compensation = bool(getattr(pc, "drag_compensation", True))
        self.drag_compensation = bool(drag_compensation)
        self._inv_m = 1.0 / float(af.mass)
        self._Cp = tuple(float(x) for x in af.C_p)
        self._ca = float(af.c_a)
        if attitude_rule not in ("lee", "px4"):
            raise ValueError(f"unknown attitude rule {attitude_rule!r}")
        self.attitude_rule = attitude_rule
        self._desired = attitude_lee_floats if attitude_rule == "lee" else attitude_px4_floats
        self._filter = GeometricCommandFilter(command_filter.omega_n, command_filter.xi)
        self.feedforward = bool(feedforward)
        if isinstance(outer, HierarchicalConfig):
            self.law = "hierarchical"
            with warnings.catch_warnings():
                # Table 6.4's (3, 3, 17) has equal eigenvalues: load_flight reported it already.
                warnings.simplefilter("ignore", Prop22Warning)
                self.outer = HierarchicalOuterLoop(outer.K_r_matrix)
        elif isinstance(outer, GeodesicConfig):
            g = outer
            self.law = "geodesic"
            self.outer = GeodesicOuterLoop(g.k2, g.k_max, g.k_min, n=g.n, axis=(0.0, 0.0, 1.0),
                                           feedforward_mask=g.feedforward_mask)
        else:
            raise TypeError(f"outer: HierarchicalConfig or GeodesicConfig gains, not {type(outer).__name__}")
        self.max_rate = float(max_rate)
        self.setpoint_mode = "body_rate" if inner is None else "torque"
        self._inner: RatePID | None = None
        self._alloc = None
        if inner is not None:
            i = inner
            self._inner = RatePID(i.Kp, i.Ki, i.Kd, i.N, self.dt_nominal, i_limit=i.i_limit,
                                  anti_windup=i.anti_windup)
            if i.anti_windup == "px4":
                from offboard.control.allocation import XAllocation

                self._alloc = XAllocation(af.arm, af.k_yaw, af.T_max, saturation=self.saturation,
                                          mass=af.mass, g=af.g)
        self._native = None
        if native or native is None:
            self._native = self._make_native()
            if native and self._native is None:
                raise RuntimeError("the compiled law (offboard.native._law) is not available for this flight")
        if self._native is not None:
            # the kernel's step is FlightController.step itself (same arguments), without a
            # Python frame in between; `landed` is forwarded to it
            self.step = self._native.step  # type: ignore[method-assign]
        self.landed = False  # torque mode: hold the rate integrator on the ground (PX4)

    @classmethod
    def from_config(cls, config, airframe=None, saturation: float | None = None,
                    drag_compensation: bool | None = None, native: bool | None = None) -> FlightController:
        """The controller of a flight: the gains of its ``control`` section, ``safety.max_rate``.

        Parameters
        ----------
        config : offboard.flight.config.FlightConfig
            The flight (its ``control`` and ``safety`` sections are used: not its trajectory,
            which the flight plan flies).
        airframe : offboard.vehicles.airframe.Airframe, optional
            Default ``config.airframe`` (the default airframe file when the flight has none).
        saturation, drag_compensation, native
            As the constructor's.
        """
        af = config.airframe if airframe is None else airframe
        if af is None:
            from offboard.vehicles.airframe import load_airframe

            af = load_airframe(None)
        c = config.control
        if c.law == "hierarchical":
            outer = c.hierarchical
        elif c.law == "geodesic":
            outer = c.geodesic
        else:
            raise ValueError(f"unknown law {c.law!r}")
        return cls(c.position, c.command_filter, outer, af, rate_hz=c.rate_hz, max_rate=config.safety.max_rate,
                   inner=c.inner if c.setpoint_mode == "torque" else None, attitude_rule=c.attitude_rule,
                   feedforward=c.feedforward, saturation=saturation, drag_compensation=drag_compensation,
                   native=native)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the integrators and the filter (at take-off): position integral, filter, rate PID."""
        self._position.reset()
        self._filter = GeometricCommandFilter(self._filter.omega_n, self._filter.xi)
        if self._inner is not None:
            self._inner.reset()
        if self._native is not None:
            self._native.reset()

    # The stages' objects. With the compiled law the state lives in the kernel: reading one of
    # these copies the kernel's state into it first (a snapshot; writing into it does not
    # reach the kernel: reset() does).
    @property
    def position(self) -> PositionController:
        """The position controller (its integral, velocity correction and limit flags)."""
        if self._native is not None:
            st = self._native.get_state()
            p = self._position
            p._ai = list(st["ai"])
            p._s4 = st["s4"]
            p.tilt_limited = st["tilt_limited"]
            p.thrust_limited = st["thrust_limited"]
        return self._position

    @property
    def filter(self) -> GeometricCommandFilter:
        """The geometric command filter (2.37)-(2.38)."""
        if self._native is not None:
            st = self._native.get_state()
            f = self._filter
            f._out = st["f_out"]
            if f._out is not None:
                f._Rd, f._eps, f._rc, f._w = st["f_Rd"], st["f_eps"], st["f_rc"], st["f_w"]
        return self._filter

    @property
    def inner(self) -> RatePID | None:
        """The inner rate PID (torque mode), or None."""
        i = self._inner
        if self._native is not None and i is not None:
            st = self._native.get_state()
            i._int, i._dwf, i._w_prev = list(st["i_int"]), list(st["i_dwf"]), st["i_wprev"]
            last = st["last_torque"]
            self._last_torque = None if last is None else _array(last)
        return i

    @property
    def landed(self) -> bool:
        """Torque mode: hold the rate integrator on the ground (PX4 ``update(..., landed)``)."""
        return self._landed

    @landed.setter
    def landed(self, value) -> None:
        self._landed = bool(value)
        if self._native is not None:
            self._native.landed = self._landed

    @property
    def native(self) -> bool:
        """True when :meth:`step` runs the compiled law (``offboard.native.load("law")``)."""
        return self._native is not None

    def _make_native(self):
        """The compiled law for this configuration, or None (not built, disabled, or a
        configuration the kernel does not cover: then the Python step flies all of it)."""
        from offboard import native

        mod = native.load("law")
        if mod is None:
            return None
        pos, filt, outer = self._position, self._filter, self.outer
        if type(pos) is not PositionController or type(filt) is not GeometricCommandFilter:
            return None
        cfg: dict = {
            "dtn": self.dt_nominal, "drag": self.drag_compensation, "inv_m": self._inv_m, "Cp": self._Cp,
            "ca": self._ca, "mass": pos.mass, "g": pos.g, "kp": pos.kp, "kd": pos.kd, "ki": pos.ki,
            "i_limit": pos.i_limit, "tan_tilt": pos._tan_tilt, "thrust_min": pos.thrust_min,
            "thrust_max": pos.thrust_max, "px4": pos._px4, "lee": self._desired is attitude_lee_floats,
            "feedforward": self.feedforward, "omega_n": filt.omega_n, "wn2": filt._wn2, "c2xwn": filt._2xwn,
            "sub2": filt._sub2, "max_substep_angle": filt.max_substep_angle,
            "geodesic": type(outer) is GeodesicOuterLoop, "max_rate": self.max_rate,
            "inv_4tmax": self._inv_4tmax, "torque": self._inner is not None,
        }
        if pos._px4:
            k4 = pos._k4
            nan = math.nan
            cfg.update(kpp=pos._kpp, c=pos._c, v_tau=pos.v_tau, inv_is2=pos._inv_ispeed2,
                       vel_lim=(nan if k4[8] is None else k4[8], nan if k4[9] is None else k4[9], k4[10]))
        if type(outer) is GeodesicOuterLoop:
            if not outer._e3:  # a multirotor's axis is e3; another axis stays in Python
                return None
            cfg.update(k2=outer.k2, k_max=outer.k_max, k_min=outer.k_min, n=float(outer._n_int),
                       n1=float(outer._n1), mask=outer._m, variable_k=outer.variable_k)
        elif type(outer) is HierarchicalOuterLoop:
            kd = outer._K_diag
            cfg.update(K=outer._K, K_is_diag=kd is not None, K_diag=kd if kd is not None else (0.0, 0.0, 0.0))
        else:
            return None
        i = self._inner
        if i is not None:
            if type(i) is not RatePID:
                return None
            cfg.update(r_p=i._p, r_i=i._i, r_d=i._d, r_ff=i._ff, r_lim=i._lim, r_c1=i._c1, r_c2=i._c2,
                       r_dt=i.dt, r_px4=i._px4, alloc=self._alloc is not None)
            al = self._alloc
            if al is not None:
                if al.desaturation is not None:
                    return None
                cfg.update(Binv=[x for row in al._Binv for x in row], B=[x for row in al._B for x in row],
                           T_upper=al.T_upper, unit=al._unit)
        try:
            return mod.Law(cfg, _logm_floats, Command, _array)
        except ValueError:  # e.g. omega_n**2 == 0: the Python step flies it (and raises as it does)
            return None

    def hover_command_thrust(self) -> float:
        """Normalized thrust that holds the weight, ``m g / (4 T_max)``."""
        return self.airframe.mass * self.airframe.g * self._inv_4tmax

    # ------------------------------------------------------------------ step
    def step(self, state, setpoint, dt: float, excitation=None) -> Command:
        """One control step (the compiled law when :attr:`native`, else :meth:`step_python`).

        Parameters
        ----------
        state
            Anything with ``p``, ``v`` (NED m, m/s), ``q`` (w, x, y, z) and ``w`` (rad/s FRD),
            e.g. :class:`~offboard.flight.transport.base.StateSample`.
        setpoint : Setpoint
            What to track now: ``p_d``, ``v_d``, ``a_d`` (NED), ``yaw_d`` (rad), e.g. the flight
            plan's (take-off ramp, settle, experiment, landing). Required: the controller has no
            trajectory of its own (None is a TypeError).
        dt : float
            Time since the previous step, s (vehicle clock); clamped to
            ``[0.1, 10] / rate_hz`` so that a lost sample or a repeated stamp cannot
            destabilize the filter and the integrators.
        excitation : tuple of 3 floats, optional
            A designed signal added (identification flights, ``[excitation]``): to ``w_v``, rad/s,
            before the envelope clamp in body-rate mode; to the inner PID's normalized torque
            before its [-1, 1] clip in torque mode. The envelope is enforced on the sum.

        Returns
        -------
        Command
        """
        k = self._native
        if k is None:
            return self.step_python(state, setpoint, dt, excitation)
        return k.step(state, setpoint, dt, excitation)

    def step_python(self, state, setpoint, dt: float, excitation=None) -> Command:
        """:meth:`step` in Python: the readable reference of the compiled law (offboard/native/law.c),
        which gives the same Command, bit for bit (tests/test_native_law.py)."""
        if self._native is not None:
            raise RuntimeError("step_python on a controller that runs the compiled law (its state is in the kernel)")
        if setpoint is None:
            raise TypeError(_NO_SETPOINT)
        dtn = self.dt_nominal
        if not dt >= 0.1 * dtn:
            dt = 0.1 * dtn
        elif dt > 10.0 * dtn:
            dt = 10.0 * dtn
        sp = setpoint
        # Hot path, Python floats only: each stage's float core (the same law as its array
        # interface); the Command makes arrays only of what is read.
        p_d, v_d = sp.p_d, sp.v_d
        R = _quat_flat(state.q)
        v = _floats3(state.v)
        w = _floats3(state.w)
        a_d = _floats3(sp.a_d)
        if self.drag_compensation:
            a_d = self._drag_feedforward(R, v, a_d)
        f_d = self._position.update_floats(_floats3(state.p), v, _floats3(p_d), _floats3(v_d), a_d, dt)
        yaw_d = float(sp.yaw_d)
        R_d, T_c = self._desired(f_d[0], f_d[1], f_d[2], yaw_d)
        if self.feedforward:
            F = self._filter.update_floats(R_d, dt)
            w_d, dw_d = F[9:12], F[12:15]
        else:
            F = None
            w_d = dw_d = _ZEROS
        O = self.outer.evaluate(R, w, R_d, w_d, dw_d)
        a, b, c = wv = O[0:3]
        if excitation is not None and self._inner is None:
            a += excitation[0]
            b += excitation[1]
            c += excitation[2]
            wv = (a, b, c)
        m = self.max_rate
        clamped = False
        if a > m or a < -m or b > m or b < -m or c > m or c < -m:
            clamped = True
            a = m if a > m else (-m if a < -m else a)
            b = m if b > m else (-m if b < -m else b)
            c = m if c > m else (-m if c < -m else c)
            wv = (a, b, c)
        th = T_c * self._inv_4tmax
        th = 0.0 if th < 0.0 else (1.0 if th > 1.0 else th)
        torque = None
        if self._inner is not None:
            sat_pos = sat_neg = None
            if self._alloc is not None and self._last_torque is not None:
                rep = self._alloc.allocate_report(T_c, self._last_torque * self._alloc.torque_unit)
                sat_pos, sat_neg = rep.saturation_pos, rep.saturation_neg
            u = self._inner.update(wv, w, sat_pos, sat_neg, landed=self._landed)
            x, y, z = u.tolist() if type(u) is _ndarray else (float(u[0]), float(u[1]), float(u[2]))
            if excitation is not None:
                x += excitation[0]
                y += excitation[1]
                z += excitation[2]
            # np.clip(u, -1, 1) in plain floats (NaN kept, as np.clip does)
            torque = _array((-1.0 if x < -1.0 else (1.0 if x > 1.0 else x),
                             -1.0 if y < -1.0 else (1.0 if y > 1.0 else y),
                             -1.0 if z < -1.0 else (1.0 if z > 1.0 else z)))
            self._last_torque = torque
        # index (5.3) from the trace, ||R_e - I||_F^2 = 6 - 2 tr(R_e) (R_e = O[6:15])
        x = 6.0 - 2.0 * (O[6] + O[10] + O[14])
        att_err = 0.25 * _sqrt(0.0 if 0.0 > x else x)  # = max(x, 0.0), NaN kept
        # roll, pitch, yaw of R_d (rows_to_euler on the row-major entries)
        r20 = R_d[6]
        euler_d = (_atan2(R_d[7], R_d[8]), _asin(-1.0 if r20 > 1.0 else (1.0 if r20 < -1.0 else -r20)),
                   _atan2(R_d[3], R_d[0]))
        return Command(wv, th, torque, att_err, T_c, euler_d, p_d, v_d, yaw_d, clamped, f_d, R_d, F, O)

    _last_torque = None

    def _drag_feedforward(self, R, v, a_d) -> tuple[float, float, float]:
        """``a_d + (R C_p R^T v + c_a |v| v) / m``: the drag of (2.12), (2.14) in (2.19), m/s^2 NED.

        ``R`` is 9 floats row by row, ``v`` and ``a_d`` 3 floats each.
        """
        vx, vy, vz = v
        ax, ay, az = a_d
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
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
