"""Airframe description: the parameters of the physics model and their validation.

An airframe file (TOML) gives the rigid-body and rotor constants of a quadrotor, the
identified per-axis attitude plant ``G(s)`` of Eq. (2.5b)-(2.6) (normalized torque -> body
rate), the drag coefficients of Eq. (2.12)-(2.14), sensor-noise levels and the defaults of the
PX4 rate controller (Eq. (2.36), PX4 parameter names). The default ANT-X file is
``offboard/vehicles/airframes/antx.toml``; every assumed value is commented there.

Layout of a file (all keys SI units)::

    name = "ANT-X"
    [body]      mass, arm, frame = "x", g (optional, default 9.80665)
    [rotors]    T_max, saturation (fraction of T_max, in (0, 1]), tau (lag, s), k_yaw (k_m/k_f, m)
    [drag]      C_p = [Cpx, Cpy, Cpz] (N s/m), c_a (N s^2/m^2)
    [plant]     delay (s)
    [plant.roll] / [plant.pitch] / [plant.yaw], one of
                {num = [...], den = [...]}                 transfer function in s
                {A, B, C, D [, dt]}                          state space (D optional, 0)
                {mat = "file.mat", A = "A_roll", ... [, dt]} variables of a MATLAB .mat file
                (dt: the matrices are discrete-time with that sample time, zoh; a number or,
                with mat, the name of a variable such as "Ts")
    [plant.roll.discrete] (optional, with any form above) A, B, C, D, dt: the same plant's
                zero-order-hold discretization at dt (s), ``plant.delay`` not included, as
                ``offboard identify`` writes it; checked against the continuous plant (its
                Markov parameters within 1e-6), kept as ``LinearPlant.discrete``
    [noise]     gyro (rad/s), attitude (rad), position (m), velocity (m/s), accel (m/s^2)
    [rate_controller] integrator = "antx" | "px4", derivative_filter_N = [Nr, Np, Ny] (rad/s)
    [params]    NAME = value (PX4 parameters, e.g. MC_ROLLRATE_P)
    [wind]      mean = [N, E, D] (m/s): a constant wind of the vehicle's environment, added to
                what ``Multirotor.set_wind`` sets (the mock's SIM_WIND_*)
    [wind.dryden] sigma = [su, sv, sw] (m/s), L = [Lu, Lv, Lw] (m), airspeed (m/s, default
                max(|mean|, 1)), dt (s, default 0.01): MIL-F-8785C Dryden turbulence
                (``offboard.vehicles.wind``), seeded by the vehicle's seed

A bad file is refused with :class:`AirframeError`, whose message names the file, the key and
the reason.
"""

from __future__ import annotations

import dataclasses
import io
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from offboard.control.lti import StateSpace
from offboard.files.userfile import KeyedFileError, KeyedReader, load_toml, number_reason


class LinearPlant(StateSpace):
    """A continuous SISO state-space plant ``(A, B, C, D)`` held as numpy arrays (no python-control):
    an :class:`offboard.control.lti.StateSpace` that remembers the transfer function it came from.

    What the mock's physics (:class:`~offboard.vehicles.multirotor.Multirotor`), the flight
    client and the tuning need of a plant; :attr:`Airframe.plants` turns it into a
    ``control.StateSpace`` of the same system when first indexed (tests, identification), so that
    flying and tuning import neither python-control nor scipy.signal (issue 16).
    """

    dt = 0

    def __init__(self, A, B, C, D, tf=None):
        super().__init__(A, B, C, D)
        #: (num, den) of a plant given as a transfer function: python-control realizes it itself
        #: (control.ss(control.tf(num, den)), as before), so its users see the same system
        self.tf = tf
        #: (Ad, Bd, Cd, Dd, dt) of a ``[plant.<axis>.discrete]`` table (checked: the zero-order
        #: hold of this plant at dt), None without one
        self.discrete: tuple | None = None


class PlantMap(dict):
    """``axis -> control.StateSpace``, built from :class:`LinearPlant` on first access (importing
    python-control then); :meth:`matrices` gives the :class:`LinearPlant` without it."""

    def __init__(self, plants):
        super().__init__()
        self._linear = {}
        for axis, P in dict(plants).items():
            if isinstance(P, LinearPlant):
                self._linear[axis] = P
                super().__setitem__(axis, None)
            else:  # a control.StateSpace given directly (tests, identification)
                self._linear[axis] = LinearPlant(P.A, P.B, P.C, P.D) if _is_siso_ss(P) else P
                super().__setitem__(axis, P)

    def matrices(self, axis: str) -> LinearPlant:
        return self._linear[axis]

    def __getitem__(self, axis):
        P = super().__getitem__(axis)
        if P is None:
            import control

            L = self._linear[axis]
            P = control.ss(control.tf(*L.tf)) if L.tf is not None else control.ss(L.A, L.B, L.C, L.D)
            super().__setitem__(axis, P)
        return P

    def __iter__(self):  # not dict's own: dict(plant_map) and {**plant_map} then go through __getitem__
        return iter(list(dict.keys(self)))

    def copy(self):
        return PlantMap({a: self._linear[a] if dict.__getitem__(self, a) is None else dict.__getitem__(self, a)
                         for a in self})

    def get(self, axis, default=None):
        return self[axis] if axis in self else default

    def values(self):
        return [self[a] for a in self]

    def items(self):
        return [(a, self[a]) for a in self]


def _is_siso_ss(P) -> bool:
    return all(hasattr(P, m) for m in "ABCD") and getattr(P, "dt", 0) in (0, None)


__all__ = [
    "AXES",
    "plant_from_tf",
    "zoh_discretize",
    "AirframeError",
    "Airframe",
    "NoiseSpec",
    "WindSpec",
    "LinearPlant",
    "PlantMap",
    "load_airframe",
    "airframe_from_dict",
    "default_airframe_path",
]

AXES = ("roll", "pitch", "yaw")
INTEGRATOR_MODES = ("antx", "px4")
STANDARD_GRAVITY = 9.80665

# PX4 parameter names of the per-axis rate controller (src/modules/mc_rate_control).
_PX4_AXIS = {"roll": ("MC_ROLLRATE", "MC_RR_INT_LIM"),
             "pitch": ("MC_PITCHRATE", "MC_PR_INT_LIM"),
             "yaw": ("MC_YAWRATE", "MC_YR_INT_LIM")}

# Dataclass field -> key of the airframe file (for error messages of value checks).
_FIELD_KEY = {
    "mass": "body.mass", "arm": "body.arm", "frame": "body.frame", "g": "body.g",
    "T_max": "rotors.T_max", "saturation": "rotors.saturation", "rotor_tau": "rotors.tau",
    "k_yaw": "rotors.k_yaw", "C_p": "drag.C_p", "c_a": "drag.c_a", "delay": "plant.delay",
    "integrator": "rate_controller.integrator",
    "derivative_filter_N": "rate_controller.derivative_filter_N",
}


class AirframeError(KeyedFileError):
    """A refused airframe file: ``"<file>: <key>: <reason>"`` (:class:`offboard.files.userfile.KeyedFileError`).

    Attributes
    ----------
    file : str
        The airframe file (or ``"<dict>"`` for an in-memory description).
    key : str
        Dotted key in the file, e.g. ``"plant.roll.den"``.
    reason : str
        Why it was refused.
    """


@dataclass(frozen=True)
class NoiseSpec:
    """Standard deviations of the Gaussian sensor noise (used only when noise is on).

    Attributes
    ----------
    gyro : float
        Body-rate noise, rad/s, per axis.
    attitude : float
        Attitude noise, rad, per axis of a small body-frame rotation.
    position : float
        Position noise, m, per axis.
    velocity : float
        Velocity noise, m/s, per axis.
    accel : float
        Accelerometer (specific force) noise, m/s^2, per axis.
    """

    gyro: float = 0.0
    attitude: float = 0.0
    position: float = 0.0
    velocity: float = 0.0
    accel: float = 0.0


@dataclass(frozen=True)
class WindSpec:
    """The wind of the vehicle's environment (``[wind]``): a constant mean plus Dryden turbulence.

    Attributes
    ----------
    mean : tuple of 3 floats
        Constant wind velocity, m/s, NED (added to ``Multirotor.set_wind``'s).
    dryden_sigma : tuple of 3 floats
        Dryden intensities ``sigma_u, sigma_v, sigma_w``, m/s (all 0: no turbulence).
    dryden_L : tuple of 3 floats
        Dryden scale lengths ``L_u, L_v, L_w``, m.
    airspeed : float or None
        ``V`` of the Dryden spectra, m/s; None: ``max(|mean|, 1)``.
    dt : float
        Sample time of the turbulence filter, s (an integer multiple of the physics step; the
        gust is held in between).
    """

    mean: tuple = (0.0, 0.0, 0.0)
    dryden_sigma: tuple = (0.0, 0.0, 0.0)
    dryden_L: tuple = (200.0, 200.0, 50.0)
    airspeed: float | None = None
    dt: float = 0.01

    @property
    def turbulent(self) -> bool:
        """True when any Dryden intensity is above zero."""
        return any(s > 0.0 for s in self.dryden_sigma)

    @property
    def dryden_airspeed(self) -> float:
        """``V`` used in the spectra, m/s."""
        if self.airspeed is not None:
            return float(self.airspeed)
        return max(math.sqrt(sum(m * m for m in self.mean)), 1.0)


@dataclass(frozen=True, eq=False)
class Airframe:
    """Constants of the quadrotor model (Eq. (2.5)-(2.15)); validated on construction.

    Attributes
    ----------
    name : str
    mass : float
        m, kg.
    arm : float
        Distance from the centre to each rotor hub, m (X frame: ``d = arm / sqrt 2`` to the axes).
    T_max : float
        Largest thrust of one rotor, N.
    saturation : float
        Usable fraction of ``T_max`` in (0, 1] (the thesis flew 0.7 and 1.0).
    rotor_tau : float
        Time constant of the first-order rotor lag, s (0: no lag).
    k_yaw : float
        Yaw torque per unit thrust ``k_m / k_f``, m.
    C_p : ndarray, shape (3,)
        Rotor drag ``diag(Cpx, Cpy, Cpz)`` of Eq. (2.12), N s/m, body frame.
    c_a : float
        Body drag of Eq. (2.14), N s^2/m^2.
    plants : dict[str, control.StateSpace]
        Per axis (``"roll"``, ``"pitch"``, ``"yaw"``) the continuous SISO plant of Eq. (2.6),
        input normalized torque, output body rate (rad/s).
    delay : float
        Transport delay of the torque input, s.
    noise : NoiseSpec
    wind : WindSpec
        Constant wind and Dryden turbulence of the environment (``[wind]``; none by default).
    params : dict[str, float]
        PX4 parameters (rate-controller defaults, ...), by PX4 name.
    integrator : str
        Rate-controller integrator behaviour, ``"antx"`` or ``"px4"``.
    derivative_filter_N : ndarray or None, shape (3,)
        Per-axis derivative filter coefficient N of ``Kd s / (s/N + 1)``, rad/s (Table 6.2);
        None: ``2 pi IMU_DGYRO_CUTOFF`` on every axis.
    g : float
        Gravity, m/s^2.
    frame : str
        Only ``"x"`` (PX4 quad X) is supported.
    source : str
        The file it came from (for error messages and logs).
    """

    name: str
    mass: float
    arm: float
    T_max: float
    saturation: float
    rotor_tau: float
    k_yaw: float
    C_p: np.ndarray
    c_a: float
    plants: PlantMap  # axis -> control.StateSpace (built on first access); .matrices(axis) without it
    delay: float = 0.0
    noise: NoiseSpec = field(default_factory=NoiseSpec)
    wind: WindSpec = field(default_factory=WindSpec)
    params: dict[str, float] = field(default_factory=dict)
    integrator: str = "antx"
    derivative_filter_N: np.ndarray | None = None
    g: float = STANDARD_GRAVITY
    frame: str = "x"
    source: str = "<dict>"

    def __post_init__(self) -> None:
        src = self.source
        for name in ("mass", "arm", "T_max", "k_yaw", "g"):
            _check_number(src, _FIELD_KEY[name], getattr(self, name), positive=True)
        for name in ("rotor_tau", "c_a", "delay"):
            _check_number(src, _FIELD_KEY[name], getattr(self, name), nonnegative=True)
        sat = _check_number(src, "rotors.saturation", self.saturation)
        if not 0.0 < sat <= 1.0:
            raise AirframeError(src, "rotors.saturation", f"must be in (0, 1] (a fraction of T_max), got {sat:g}")
        if self.frame != "x":
            raise AirframeError(src, "body.frame", f"only 'x' (PX4 quad X) is supported, got {self.frame!r}")
        C_p = np.asarray(self.C_p, dtype=float)
        if C_p.shape != (3,) or not np.all(np.isfinite(C_p)) or np.any(C_p < 0.0):
            raise AirframeError(src, "drag.C_p", f"must be 3 finite numbers >= 0, got {self.C_p!r}")
        object.__setattr__(self, "C_p", C_p)
        if self.integrator not in INTEGRATOR_MODES:
            raise AirframeError(src, "rate_controller.integrator",
                                f"must be one of {INTEGRATOR_MODES}, got {self.integrator!r}")
        if self.derivative_filter_N is not None:
            N = np.asarray(self.derivative_filter_N, dtype=float)
            if N.shape != (3,) or not np.all(np.isfinite(N)) or np.any(N <= 0.0):
                raise AirframeError(src, "rate_controller.derivative_filter_N",
                                    f"must be 3 finite numbers > 0 (rad/s), got {self.derivative_filter_N!r}")
            object.__setattr__(self, "derivative_filter_N", N)
        for name in ("gyro", "attitude", "position", "velocity", "accel"):
            _check_number(src, f"noise.{name}", getattr(self.noise, name), nonnegative=True)
        for name, value in self.params.items():
            _check_param(src, name, value)
        object.__setattr__(self, "wind", _check_wind(src, self.wind))
        if self.hover_thrust > self.saturation * self.T_max:
            raise AirframeError(
                src, "body.mass",
                f"cannot hover: m g / 4 = {self.hover_thrust:.4g} N per rotor exceeds "
                f"saturation x T_max = {self.saturation * self.T_max:.4g} N")
        if not isinstance(self.plants, PlantMap):
            if not isinstance(self.plants, dict):
                raise AirframeError(src, "plant", f"must be a dict of plants, got {type(self.plants).__name__}")
            for axis, P in self.plants.items():
                if not isinstance(P, LinearPlant) and not all(hasattr(P, m) for m in "ABCD"):
                    raise AirframeError(src, f"plant.{axis}", f"must be a control.StateSpace, got {type(P).__name__}")
            object.__setattr__(self, "plants", PlantMap(self.plants))
        if set(self.plants) != set(AXES):
            missing = [a for a in AXES if a not in self.plants]
            extra = [a for a in self.plants if a not in AXES]
            raise AirframeError(src, "plant", f"needs exactly the axes {AXES}; missing {missing}, unknown {extra}")
        for axis in AXES:
            _check_plant(src, f"plant.{axis}", self.plants.matrices(axis))

    # ---- derived quantities -------------------------------------------------------------
    @property
    def hover_thrust(self) -> float:
        """Per-rotor hover thrust ``T_h = m g / 4``, N (assumption of Eq. (2.12))."""
        return self.mass * self.g / 4.0

    @property
    def hover_thrust_norm(self) -> float:
        """Normalized collective thrust that hovers, ``m g / (4 T_max)`` (0..1)."""
        return self.mass * self.g / (4.0 * self.T_max)

    @property
    def torque_unit(self) -> np.ndarray:
        """Torque of one normalized unit, N m, shape (3,): roll/pitch ``4 d T_h``, yaw ``4 k_yaw T_h``.

        ``d = arm / sqrt 2`` is the X-frame moment arm about the body x and y axes; one unit is
        the largest torque the allocation gives around hover with the collective held
        (DESIGN.md, "The plant the mock integrates").
        """
        d = self.arm / math.sqrt(2.0)
        T_h = self.hover_thrust
        return np.array((4.0 * d * T_h, 4.0 * d * T_h, 4.0 * self.k_yaw * T_h))

    @property
    def high_frequency_gain(self) -> np.ndarray:
        """Per axis ``C B`` of the plant, rad/s^2 per normalized torque unit, shape (3,).

        The initial angular acceleration of a unit torque step, i.e. ``lim s G(s)`` for a
        strictly proper plant (450.71 for the default roll plant). NaN for a plant with a
        direct feedthrough ``D != 0``.
        """
        out = np.empty(3)
        for i, axis in enumerate(AXES):
            P = self.plants.matrices(axis)
            out[i] = float((P.C @ P.B)[0, 0]) if float(P.D[0, 0]) == 0.0 else math.nan
        return out

    @property
    def implied_inertia(self) -> np.ndarray:
        """Inertia implied by the plant, ``J_axis = torque_unit / (C B)``, kg m^2 (informational).

        A rigid body ``J w' = tau`` with ``tau = torque_unit * u`` has ``w'/u = torque_unit / J``
        at the first instant of a step, which the identified plant gives as ``C B``. NaN where
        ``C B <= 0`` (relative degree above one) or ``D != 0``.
        """
        hf = self.high_frequency_gain
        with np.errstate(divide="ignore", invalid="ignore"):
            J = np.where(hf > 0.0, self.torque_unit / np.where(hf > 0.0, hf, 1.0), math.nan)
        return J

    def rate_gains(self) -> dict[str, Any]:
        """Rate-controller defaults (Eq. (2.36), Table 6.2) as arrays over (roll, pitch, yaw).

        Returns
        -------
        dict
            ``Kp, Ki, Kd`` (normalized torque per rad/s, per rad, per rad/s^2), ``N`` (rad/s),
            ``i_limit``, ``k``, ``ff`` (shape (3,) each) and ``anti_windup`` (str); the keys of
            ``offboard.control.inner_loop.RatePID`` except ``dt``. A missing PX4 parameter takes
            PX4's default. ``N`` is ``derivative_filter_N`` when given, else
            ``2 pi IMU_DGYRO_CUTOFF`` on all three axes (PX4 has one cutoff).
        """
        defaults = {"P": (0.15, 0.15, 0.2), "I": (0.2, 0.2, 0.1), "D": (0.003, 0.003, 0.0),
                    "K": (1.0, 1.0, 1.0), "FF": (0.0, 0.0, 0.0)}
        out: dict[str, Any] = {}
        for key, name in (("Kp", "P"), ("Ki", "I"), ("Kd", "D"), ("k", "K"), ("ff", "FF")):
            out[key] = np.array([float(self.params.get(f"{_PX4_AXIS[a][0]}_{name}", defaults[name][i]))
                                 for i, a in enumerate(AXES)])
        out["i_limit"] = np.array([float(self.params.get(_PX4_AXIS[a][1], 0.3)) for a in AXES])
        if self.derivative_filter_N is not None:
            out["N"] = np.array(self.derivative_filter_N, dtype=float)
        else:
            out["N"] = np.full(3, 2.0 * math.pi * float(self.params.get("IMU_DGYRO_CUTOFF", 30.0)))
        out["anti_windup"] = self.integrator
        return out

    def as_dict(self) -> dict[str, Any]:
        """A description in the airframe-file layout (plants as continuous A, B, C, D).

        For log metadata; :func:`airframe_from_dict` of it rebuilds the same airframe.
        """
        return {
            "name": self.name,
            "body": {"mass": self.mass, "arm": self.arm, "frame": self.frame, "g": self.g},
            "rotors": {"T_max": self.T_max, "saturation": self.saturation, "tau": self.rotor_tau,
                       "k_yaw": self.k_yaw},
            "drag": {"C_p": self.C_p.tolist(), "c_a": self.c_a},
            "plant": {"delay": self.delay,
                      **{a: {m: getattr(self.plants.matrices(a), m).tolist() for m in "ABCD"} for a in AXES}},
            "noise": dataclasses.asdict(self.noise),
            **({} if self.wind == WindSpec() else {"wind": _wind_dict(self.wind)}),
            "rate_controller": {"integrator": self.integrator,
                                **({} if self.derivative_filter_N is None
                                   else {"derivative_filter_N": self.derivative_filter_N.tolist()})},
            "params": dict(self.params),
        }


# ---- value checks ------------------------------------------------------------------------
def _check_number(src: str, key: str, value: Any, positive: bool = False, nonnegative: bool = False) -> float:
    why = number_reason(value)
    if why is not None:
        raise AirframeError(src, key, why)
    v = float(value)
    if positive and v <= 0.0:
        raise AirframeError(src, key, f"must be > 0, got {v:g}" + (" (negative)" if v < 0 else ""))
    if nonnegative and v < 0.0:
        raise AirframeError(src, key, f"must be >= 0, got {v:g} (negative)")
    return v


def _wind_dict(w: WindSpec) -> dict:
    out: dict[str, Any] = {"mean": list(w.mean)}
    if w.turbulent:
        out["dryden"] = {"sigma": list(w.dryden_sigma), "L": list(w.dryden_L), "dt": w.dt,
                         **({} if w.airspeed is None else {"airspeed": w.airspeed})}
    return out


def _check_wind(src: str, w: Any) -> WindSpec:
    """The :class:`WindSpec` with float tuples; refuses non-finite, negative or misshapen values."""
    if not isinstance(w, WindSpec):
        raise AirframeError(src, "wind", f"must be a WindSpec, got {type(w).__name__}")
    vecs = []
    for key, vec, lo in (("wind.mean", w.mean, None), ("wind.dryden.sigma", w.dryden_sigma, 0.0),
                         ("wind.dryden.L", w.dryden_L, "positive")):
        if isinstance(vec, (str, bytes)) or not hasattr(vec, "__len__") or len(vec) != 3:
            raise AirframeError(src, key, f"must be 3 numbers, got {vec!r}")
        vecs.append(tuple(_check_number(src, f"{key}[{i}]", x, positive=lo == "positive", nonnegative=lo == 0.0)
                          for i, x in enumerate(vec)))
    airspeed = None if w.airspeed is None else _check_number(src, "wind.dryden.airspeed", w.airspeed, positive=True)
    dt = _check_number(src, "wind.dryden.dt", w.dt, positive=True)
    return WindSpec(mean=vecs[0], dryden_sigma=vecs[1], dryden_L=vecs[2], airspeed=airspeed, dt=dt)


def _check_param(src: str, name: str, value: Any) -> None:
    key = f"params.{name}"
    if not (isinstance(name, str) and 0 < len(name) <= 16
            and all(c.isupper() or c.isdigit() or c == "_" for c in name)):
        raise AirframeError(src, key, "a PX4 parameter name is 1-16 characters of A-Z, 0-9, _")
    _check_number(src, key, value)


def _check_plant(src: str, key: str, P: Any) -> None:
    """Refuse a plant that is not a stable, proper, continuous SISO system with positive gain."""
    if not all(hasattr(P, m) for m in "ABCD"):
        raise AirframeError(src, key, f"must be a control.StateSpace, got {type(P).__name__}")
    if P.dt not in (0, None):
        raise AirframeError(src, key, f"must be continuous-time (dt = 0), got dt = {P.dt}")
    if P.ninputs != 1 or P.noutputs != 1:
        raise AirframeError(src, key, f"must be SISO (1 input normalized torque, 1 output body rate), "
                                      f"got {P.noutputs} outputs x {P.ninputs} inputs")
    n = P.nstates
    if n < 1:
        raise AirframeError(src, key, "has no dynamics (order 0): the body rate cannot follow the torque statically")
    for m in "ABCD":
        if not np.all(np.isfinite(getattr(P, m))):
            raise AirframeError(src, key, f"matrix {m} has non-finite entries")
    poles = np.linalg.eigvals(P.A)
    scale = 1.0 + float(np.max(np.abs(poles)))
    tol = 1e-9 * scale
    worst = poles[int(np.argmax(poles.real))]
    if worst.real > tol:
        raise AirframeError(src, key, f"unstable plant: pole at {worst:.6g} has a positive real part "
                                      "(if the matrices are discrete-time, give dt = sample time)")
    axis = [p for p in poles if abs(p.real) <= tol]
    for i, p in enumerate(axis):
        if any(abs(p - q) <= 1e-6 * scale for q in axis[i + 1:]):
            raise AirframeError(src, key, f"unstable plant: repeated pole on the imaginary axis at {p:.6g}")
    # First non-zero Markov parameter D, CB, CAB, ...: a positive torque must give a positive rate.
    markov = [float(P.D[0, 0])]
    v = P.B
    for _ in range(n):
        markov.append(float((P.C @ v)[0, 0]))
        v = P.A @ v
    mscale = max(abs(x) for x in markov)
    if mscale == 0.0:
        raise AirframeError(src, key, "the plant is identically zero (no path from torque to rate)")
    first = next(x for x in markov if abs(x) > 1e-12 * mscale)
    if first < 0.0:
        raise AirframeError(src, key, "negative gain: a positive normalized torque must give a "
                                      "positive body rate (FRD)")


# ---- loading -----------------------------------------------------------------------------
_TOP_KEYS = {"name", "description", "body", "rotors", "drag", "plant", "noise", "rate_controller", "params",
             "wind"}
_SECTIONS = {
    "body": {"mass", "arm", "frame", "g"},
    "rotors": {"T_max", "saturation", "tau", "k_yaw"},
    "drag": {"C_p", "c_a"},
    "noise": {"gyro", "attitude", "position", "velocity", "accel"},
    "rate_controller": {"integrator", "derivative_filter_N"},
}


class _Reader(KeyedReader):
    """Typed access to a parsed airframe table, naming the file and the key on every error
    (:class:`offboard.files.userfile.KeyedReader`: ``err``, ``unknown``, ``table``)."""

    error = AirframeError
    missing_table = "missing key (a table)"

    def __init__(self, src: str, base_dir: Path | None):
        super().__init__(src)
        self.base_dir = base_dir

    def get(self, table: dict, key: str, path: str) -> Any:
        """``table[key]``; an absent key is ``"PATH: missing key"``."""
        if key not in table:
            raise self.err(path, "missing key")
        return table[key]

    def number(self, table: dict, key: str, path: str, default: float | None = None) -> float:
        if key not in table and default is not None:
            return default
        return _check_number(self.src, path, self.get(table, key, path))

    def string(self, table: dict, key: str, path: str, default: str | None = None) -> str:
        if key not in table and default is not None:
            return default
        value = self.get(table, key, path)
        if not isinstance(value, str):
            raise self.err(path, f"must be a string, got {type(value).__name__} {value!r}")
        return value

    def vector(self, table: dict, key: str, path: str, length: int | None = None) -> np.ndarray:
        value = self.get(table, key, path)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, list) or not value:
            raise self.err(path, f"must be a non-empty list of numbers, got {value!r}")
        for i, x in enumerate(value):
            _check_number(self.src, f"{path}[{i}]", x)
        if length is not None and len(value) != length:
            raise self.err(path, f"must have {length} numbers, got {len(value)}")
        return np.array(value, dtype=float)

    def matrix(self, value: Any, path: str) -> np.ndarray:
        """A number, a list (row) or a list of equal-length lists, as a 2-D float array."""
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [[value]]
        elif isinstance(value, list) and value and not isinstance(value[0], list):
            value = [value]
        if not isinstance(value, list) or not value or not all(isinstance(r, list) for r in value):
            raise self.err(path, f"must be a matrix (a number, a list or a list of lists), got {value!r}")
        if len({len(r) for r in value}) != 1:
            raise self.err(path, "rows of different lengths")
        for i, row in enumerate(value):
            for j, x in enumerate(row):
                _check_number(self.src, f"{path}[{i}][{j}]", x)
        return np.array(value, dtype=float)


def _tf_plant(r: _Reader, tbl: dict, key: str) -> LinearPlant:
    """Transfer function ``num(s)/den(s)`` (descending powers of s) -> state space."""
    r.unknown(tbl, {"num", "den"}, f"{key}.")
    num = r.vector(tbl, "num", f"{key}.num")
    den = r.vector(tbl, "den", f"{key}.den")
    num = np.trim_zeros(num, "f")
    den = np.trim_zeros(den, "f")
    if den.size == 0:
        raise r.err(f"{key}.den", "the denominator is zero")
    if num.size == 0:
        raise r.err(f"{key}.num", "the numerator is zero (no path from torque to rate)")
    if num.size > den.size:
        raise r.err(f"{key}.num", f"improper plant: numerator degree {num.size - 1} exceeds "
                                  f"denominator degree {den.size - 1}")
    if den.size == 1:
        raise r.err(f"{key}.den", "has no dynamics (order 0): the denominator must have degree >= 1")
    # controllable canonical form of num/den (scipy.signal.tf2ss's), normalized by den[0]
    n = den.size - 1
    a = den / den[0]
    b = np.concatenate((np.zeros(den.size - num.size), num)) / den[0]
    A = np.zeros((n, n))
    A[0, :] = -a[1:]
    A[1:, :-1] = np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = (b[1:] - b[0] * a[1:]).reshape(1, n)
    return LinearPlant(A, B, C, [[b[0]]], tf=(num.tolist(), den.tolist()))


def _d2c(r: _Reader, key: str, A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Continuous (A, B) whose zero-order-hold discretization at ``Ts`` is the given (A, B).

    Inverse of ``expm([[A, B], [0, 0]] Ts) = [[Ad, Bd], [0, I]]`` by the matrix logarithm.
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:], M[n:, n:] = A, B, np.eye(m)
    ev = np.linalg.eigvals(A)
    if np.any(np.abs(ev) < 1e-12) or np.any((np.abs(ev.imag) < 1e-12) & (ev.real < 0.0)):
        raise r.err(f"{key}.A", "discrete-time plant with a pole at 0 or on the negative real axis: "
                                "it has no continuous zero-order-hold equivalent")
    import scipy.linalg

    L = scipy.linalg.logm(M) / Ts
    L = np.asarray(L)
    if np.iscomplexobj(L):
        if np.max(np.abs(L.imag)) > 1e-8 * (1.0 + np.max(np.abs(L.real))):
            raise r.err(f"{key}.A", "discrete-time plant has no real continuous equivalent")
        L = L.real
    return L[:n, :n], L[:n, n:]


def _ss_plant(r: _Reader, key: str, mats: dict[str, np.ndarray], Ts: float | None) -> LinearPlant:
    A, B, C = mats["A"], mats["B"], mats["C"]
    D = mats.get("D")
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise r.err(f"{key}.A", f"must be a square n x n matrix, got shape {A.shape}")
    n = A.shape[0]
    if B.ndim == 2 and B.shape == (1, n) and n > 1:
        B = B.T  # a row given for the column input vector
    if B.ndim != 2 or B.shape[0] != n:
        raise r.err(f"{key}.B", f"must have {n} rows (A is {n}x{n}), got shape {B.shape}")
    if B.shape[1] != 1:
        raise r.err(f"{key}.B", f"non-SISO: must be {n}x1 (one input, normalized torque), got shape {B.shape}")
    if C.ndim != 2 or C.shape[1] != n:
        raise r.err(f"{key}.C", f"must have {n} columns (A is {n}x{n}), got shape {C.shape}")
    if C.shape[0] != 1:
        raise r.err(f"{key}.C", f"non-SISO: must be 1x{n} (one output, body rate), got shape {C.shape}")
    if D is None:
        D = np.zeros((1, 1))
    if D.shape != (1, 1):
        raise r.err(f"{key}.D", f"non-SISO: must be 1x1, got shape {D.shape}")
    if Ts is not None:
        A, B = _d2c(r, key, A, B, Ts)
    return LinearPlant(A, B, C, D)


def plant_from_tf(num, den, source: str = "<tf>", key: str = "plant") -> LinearPlant:
    """The :class:`LinearPlant` the loader makes of ``{num, den}`` (controllable canonical form);
    :class:`AirframeError` for a transfer function it refuses."""
    return _tf_plant(_Reader(source, None), {"num": list(map(float, num)), "den": list(map(float, den))}, key)


def zoh_discretize(A, B, C, D, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Zero-order-hold discretization ``(Ad, Bd, C, D)`` of a continuous plant at ``dt``:
    ``expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]`` (:func:`offboard.control.lti.expm`)."""
    from offboard.control.lti import expm

    A, B = np.atleast_2d(np.asarray(A, dtype=float)), np.asarray(B, dtype=float).reshape(-1, 1)
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * float(dt))
    return E[:n, :n], E[:n, n:], np.atleast_2d(np.asarray(C, dtype=float)), np.atleast_2d(np.asarray(D, dtype=float))


#: relative tolerance of a ``[plant.<axis>.discrete]`` table against the ZOH of the continuous plant
DISCRETE_RTOL = 1e-6


def _markov(A, B, C, D, k: int) -> np.ndarray:
    out = [float(np.asarray(D).ravel()[0])]
    v = B
    for _ in range(k):
        out.append(float((C @ v).ravel()[0]))
        v = A @ v
    return np.array(out)


def _discrete(r: _Reader, tbl: Any, key: str, P: LinearPlant) -> tuple:
    """A ``[plant.<axis>.discrete]`` table ``{A, B, C, D, dt}``: the plant's zero-order-hold
    discretization at ``dt`` (excluding ``plant.delay``), written by ``offboard identify``; it must
    be that of the continuous plant given beside it (any state basis: the Markov parameters
    ``D, C B, C A B, ...`` of the first ``2 n`` steps agree within :data:`DISCRETE_RTOL` of the
    largest)."""
    if not isinstance(tbl, dict):
        raise r.err(key, f"must be a table {{A, B, C, D, dt}}, got {type(tbl).__name__}")
    r.unknown(tbl, {"A", "B", "C", "D", "dt"}, f"{key}.")
    for m in ("A", "B", "C", "D", "dt"):
        if m not in tbl:
            raise r.err(f"{key}.{m}", "missing key")
    dt = r.number(tbl, "dt", f"{key}.dt")
    if dt <= 0.0:
        raise r.err(f"{key}.dt", f"the sample time must be > 0, got {dt:g}")
    mats = {m: r.matrix(tbl[m], f"{key}.{m}") for m in "ABCD"}
    A, B, C, D = mats["A"], mats["B"], mats["C"], mats["D"]
    n = P.A.shape[0]
    if A.shape != (n, n):
        raise r.err(f"{key}.A", f"must be {n}x{n} (the continuous plant's order is {n}), got shape {A.shape}")
    if B.shape == (1, n) and n > 1:
        B = B.T
    if B.shape != (n, 1):
        raise r.err(f"{key}.B", f"must be {n}x1, got shape {B.shape}")
    if C.shape != (1, n):
        raise r.err(f"{key}.C", f"must be 1x{n}, got shape {C.shape}")
    if D.shape != (1, 1):
        raise r.err(f"{key}.D", f"must be 1x1, got shape {D.shape}")
    want = _markov(*zoh_discretize(P.A, P.B, P.C, P.D, dt), 2 * n)
    got = _markov(A, B, C, D, 2 * n)
    scale = float(np.max(np.abs(want))) or 1.0
    k = int(np.argmax(np.abs(got - want)))
    if abs(got[k] - want[k]) > DISCRETE_RTOL * scale:
        raise r.err(key, f"is not the zero-order-hold discretization of the continuous plant at dt = {dt:g} s "
                         f"(Markov parameter {k}: {got[k]:.9g}, the continuous plant gives {want[k]:.9g})")
    return A, B, C, D, dt


def _plant(r: _Reader, tbl: dict, key: str) -> LinearPlant:
    disc = tbl.get("discrete")
    if disc is not None:
        tbl = {k: v for k, v in tbl.items() if k != "discrete"}
        P = _plant(r, tbl, key)
        P.discrete = _discrete(r, disc, f"{key}.discrete", P)
        return P
    forms = [f for f, keys in (("tf", {"num", "den"}), ("ss", {"A", "B", "C"}), ("mat", {"mat"}))
             if keys & set(tbl)]
    if "mat" in forms:
        forms = ["mat"]
    if len(forms) != 1:
        raise r.err(key, "give exactly one plant form: {num, den}, {A, B, C, D} or {mat = \"file.mat\", ...}"
                    + (f"; found keys {sorted(tbl)}" if tbl else "; the table is empty"))
    form = forms[0]
    if form == "tf":
        return _tf_plant(r, tbl, key)
    Ts: float | None = None
    if form == "ss":
        r.unknown(tbl, {"A", "B", "C", "D", "dt"}, f"{key}.")
        mats = {m: r.matrix(tbl[m], f"{key}.{m}") for m in "ABCD" if m in tbl}
        for m in "ABC":
            if m not in mats:
                raise r.err(f"{key}.{m}", "missing key")
        if "dt" in tbl:
            Ts = r.number(tbl, "dt", f"{key}.dt")
    else:
        r.unknown(tbl, {"mat", "A", "B", "C", "D", "dt"}, f"{key}.")
        fname = r.string(tbl, "mat", f"{key}.mat")
        path = Path(fname)
        if not path.is_absolute() and r.base_dir is not None:
            path = r.base_dir / path
        from offboard.files.userfile import UserFileError, read_bytes

        try:
            raw = read_bytes(path, "mat")  # a regular file of at most 64 MiB, read once
        except UserFileError as exc:
            raise r.err(f"{key}.mat", f"file not found: {path}" if exc.reason == "not found"
                        else f"{path}: {exc.reason}") from None
        try:
            import scipy.io

            content = scipy.io.loadmat(io.BytesIO(raw))
        except NotImplementedError:
            raise r.err(f"{key}.mat", f"{path}: MATLAB v7.3 (HDF5) files are not supported; save with -v7") from None
        except Exception as exc:  # scipy raises ValueError / TypeError / OSError on bad files
            raise r.err(f"{key}.mat", f"{path}: cannot read: {exc}") from None
        mats = {}
        for m in "ABCD":
            var = r.string(tbl, m, f"{key}.{m}", default=m)
            if var not in content:
                if m == "D" and m not in tbl:
                    continue  # D defaults to 0 when the file has none and none is named
                raise r.err(f"{key}.{m}", f"variable {var!r} not found in {path} "
                                          f"(has: {', '.join(k for k in content if not k.startswith('__'))})")
            arr = content[var]
            if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu" or arr.ndim > 2:
                raise r.err(f"{key}.{m}", f"variable {var!r} in {path} is not a real numeric matrix")
            mats[m] = np.atleast_2d(arr.astype(float))
            if not np.all(np.isfinite(mats[m])):
                raise r.err(f"{key}.{m}", f"variable {var!r} in {path} has non-finite entries")
        if "dt" in tbl:
            dt = tbl["dt"]
            if isinstance(dt, str):
                if dt not in content:
                    raise r.err(f"{key}.dt", f"variable {dt!r} not found in {path}")
                arr = np.asarray(content[dt], dtype=float)
                if arr.size != 1:
                    raise r.err(f"{key}.dt", f"variable {dt!r} in {path} must be a scalar")
                Ts = _check_number(r.src, f"{key}.dt", float(arr.ravel()[0]))
            else:
                Ts = r.number(tbl, "dt", f"{key}.dt")
    if Ts is not None and Ts <= 0.0:
        raise r.err(f"{key}.dt", f"the sample time must be > 0, got {Ts:g}")
    return _ss_plant(r, key, mats, Ts)


def airframe_from_dict(data: dict, source: str = "<dict>", base_dir: str | Path | None = None) -> Airframe:
    """Build and validate an :class:`Airframe` from a parsed airframe table (layout in the module doc).

    Parameters
    ----------
    data : dict
        The parsed TOML.
    source : str
        Name used in error messages.
    base_dir : path, optional
        Directory against which relative ``.mat`` paths are resolved.

    Raises
    ------
    AirframeError
        Naming ``source``, the key and the reason.
    """
    r = _Reader(source, Path(base_dir) if base_dir is not None else None)
    if not isinstance(data, dict):
        raise r.err("<top>", "must be a table")
    r.unknown(data, _TOP_KEYS, "")
    body, rotors, drag = r.table(data, "body"), r.table(data, "rotors"), r.table(data, "drag")
    plant_tbl = r.table(data, "plant")
    noise_tbl = r.table(data, "noise", required=False)
    rc = r.table(data, "rate_controller", required=False)
    params_tbl = r.table(data, "params", required=False)
    for name in _SECTIONS:
        r.unknown(r.table(data, name, required=False), _SECTIONS[name], f"{name}.")
    r.unknown(plant_tbl, {"delay", *AXES}, "plant.")

    plants = {axis: _plant(r, r.table(plant_tbl, axis, key=f"plant.{axis}"), f"plant.{axis}") for axis in AXES}
    noise = NoiseSpec(**{k: r.number(noise_tbl, k, f"noise.{k}", default=0.0) for k in _SECTIONS["noise"]})
    params = {}
    for name, value in params_tbl.items():
        _check_param(source, name, value)
        params[name] = float(value)
    N = r.vector(rc, "derivative_filter_N", "rate_controller.derivative_filter_N", 3) \
        if "derivative_filter_N" in rc else None
    wind = _wind(r, r.table(data, "wind", required=False))
    return Airframe(
        name=r.string(data, "name", "name", default="airframe"),
        mass=r.number(body, "mass", "body.mass"),
        arm=r.number(body, "arm", "body.arm"),
        frame=r.string(body, "frame", "body.frame", default="x"),
        g=r.number(body, "g", "body.g", default=STANDARD_GRAVITY),
        T_max=r.number(rotors, "T_max", "rotors.T_max"),
        saturation=r.number(rotors, "saturation", "rotors.saturation", default=1.0),
        rotor_tau=r.number(rotors, "tau", "rotors.tau"),
        k_yaw=r.number(rotors, "k_yaw", "rotors.k_yaw"),
        C_p=r.vector(drag, "C_p", "drag.C_p", 3),
        c_a=r.number(drag, "c_a", "drag.c_a"),
        plants=plants,  # type: ignore[arg-type]  # a dict of plants: __post_init__ makes it a PlantMap
        delay=r.number(plant_tbl, "delay", "plant.delay", default=0.0),
        noise=noise,
        wind=wind,
        params=params,
        integrator=r.string(rc, "integrator", "rate_controller.integrator", default="antx"),
        derivative_filter_N=N,
        source=source,
    )


def _wind(r: _Reader, tbl: dict) -> WindSpec:
    """``[wind]`` -> :class:`WindSpec` (``mean``, ``[wind.dryden]`` sigma, L, airspeed, dt)."""
    r.unknown(tbl, {"mean", "dryden"}, "wind.")
    mean = tuple(r.vector(tbl, "mean", "wind.mean", 3).tolist()) if "mean" in tbl else (0.0, 0.0, 0.0)
    dry = r.table(tbl, "dryden", required=False, key="wind.dryden")
    r.unknown(dry, {"sigma", "L", "airspeed", "dt"}, "wind.dryden.")
    if not dry:
        return WindSpec(mean=mean)
    airspeed = r.number(dry, "airspeed", "wind.dryden.airspeed") if "airspeed" in dry else None
    return WindSpec(mean=mean, dryden_sigma=tuple(r.vector(dry, "sigma", "wind.dryden.sigma", 3).tolist()),
                    dryden_L=tuple(r.vector(dry, "L", "wind.dryden.L", 3).tolist()),
                    airspeed=airspeed, dt=r.number(dry, "dt", "wind.dryden.dt", default=0.01))


def default_airframe_path() -> Path:
    """Path of the packaged default ANT-X airframe file (``airframes/antx.toml``)."""
    return Path(str(resources.files("offboard.vehicles").joinpath("airframes", "antx.toml")))


def load_airframe(path: str | Path | None = None) -> Airframe:
    """Read and validate an airframe TOML file.

    Parameters
    ----------
    path : path, optional
        The file; ``None`` loads the packaged default ANT-X airframe (found with
        ``importlib.resources``). Relative ``.mat`` paths inside it are relative to the file.

    Returns
    -------
    Airframe

    Raises
    ------
    AirframeError
        Naming the file, the key and the reason (missing file, TOML syntax, missing key, wrong
        type, out-of-range value, improper / unstable / non-SISO plant, ...).
    """
    if path is None:
        ref = resources.files("offboard.vehicles").joinpath("airframes", "antx.toml")
        with resources.as_file(ref) as p:
            return _load_file(Path(p))
    return _load_file(Path(path))


def _load_file(path: Path) -> Airframe:
    src = str(path)
    data = load_toml(src, "airframe", AirframeError)  # a regular file of at most 1 MiB, UTF-8, TOML
    return airframe_from_dict(data, source=src, base_dir=path.parent)
