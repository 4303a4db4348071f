"""Chapter 5 of the thesis: attitude control of an ideal, fully actuated rigid body.

The plant is Eq. (2.3) with ``J = diag(1, 2, 3) kg m^2``, the disturbance is Eq. (5.1), the
desired motion a spin-up ``omega_d(t)`` with ``R_d' = R_d S(omega_d)`` (Eq. (2.20)), the initial
condition Eq. (5.2). Six control laws are compared (sections 5.2-5.3):

==========================  ==================================================================
``proposed``                hierarchical, inner torque (2.32) (corrected form, DESIGN.md)
``feedback_linearizing``    hierarchical, inner torque (2.33) (corrected form)
``saturated``               hierarchical, (2.34) = (2.32) clipped at ``M`` per axis
``pd_like``                 the non-hierarchical PD-like torque (2.35), Table 5.2
``geodesic``                geodesic outer loop (4.20) with variable ``k(Psi)`` (4.21), inner (2.32)
``geodesic_const_k``        the "classic" geodesic law: (4.20) with ``k = k_max``, inner (2.32)
==========================  ==================================================================

The control laws themselves live in :mod:`offboard.control` (outer_loop, inner_loop); this module
only integrates the plant, generates the desired motion, evaluates the indices (5.3), (5.5), (5.7),
(5.10) and writes the CSV files and figures.

Numerical scheme (documented in ``docs/chapter5.md``):

- the controller is sampled every ``dt`` (1 ms in ``flights/rigidbody_spinup.toml``) and its
  torque held over the step (zero-order hold);
- ``omega`` is integrated with classic RK4 over the step (Euler's equations, Eq. (2.3b));
- ``R`` (and ``R_d``) are integrated on SO(3) by :func:`offboard.control.so3.integrate_body` with
  the fourth-order two-point Magnus (coning-corrected) rotation vector
  ``phi = h/2 (w0 + w1) + h^2/12 (w0' - w1') + h^2/12 (w0 x w1)``, so ``R`` stays a rotation to
  rounding and the scheme is fourth order in ``h`` for the held torque (Appendix A.1);
- indices are evaluated at every step; the CSV keeps every ``1 / (output_rate dt)``-th row.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from offboard.control import so3
from offboard.control.inner_loop import RigidBodyInnerLoop, pd_like_torque
from offboard.control.outer_loop import GeodesicOuterLoop, HierarchicalOuterLoop, check_prop22

__all__ = [
    "COLUMNS",
    "VARIANTS",
    "HIERARCHICAL_VARIANTS",
    "ScenarioError",
    "Scenario",
    "SimResult",
    "load_scenario",
    "spinup",
    "disturbance",
    "rigid_body_step",
    "kinematics_step",
    "simulate",
    "simulate_all",
    "indices",
    "write_csv",
    "read_csv",
    "plot_figures",
]

#: CSV columns, in order (SI units, rad): see :func:`simulate`.
COLUMNS: tuple[str, ...] = (
    "t",
    "att_err",
    "omega_err",
    "tau_inf",
    "qw",
    "qx",
    "qy",
    "qz",
    "p",
    "q",
    "r",
    "e_theta1",
    "e_theta2",
    "e_theta3",
    "d_theta1",
    "d_theta2",
    "d_theta3",
)
_COL = {name: i for i, name in enumerate(COLUMNS)}

#: Every variant the simulation knows, in the order of the thesis.
VARIANTS: tuple[str, ...] = (
    "proposed",
    "feedback_linearizing",
    "saturated",
    "pd_like",
    "geodesic",
    "geodesic_const_k",
)
#: The variants of section 5.2 compared in Figures 5.2-5.4.
HIERARCHICAL_VARIANTS: tuple[str, ...] = VARIANTS[:4]

_INNER_VARIANT = {
    "proposed": "proposed",
    "feedback_linearizing": "feedback_linearizing",
    "saturated": "saturated",
    "geodesic": "proposed",
    "geodesic_const_k": "proposed",
}


# --------------------------------------------------------------------------------------------
# Scenario file
# --------------------------------------------------------------------------------------------


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file, the key and the reason."""


class _Bad(Exception):
    """Raised by a field checker with the reason only (the caller adds file and key)."""


def _describe(v: Any) -> str:
    text = repr(v)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{text} ({type(v).__name__})"


def _number(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _Bad(f"expected a number, got {_describe(v)}")
    x = float(v)
    if not math.isfinite(x):
        raise _Bad(f"expected a finite number, got {v!r}")
    return x


def _positive(v: Any) -> float:
    x = _number(v)
    if x <= 0.0:
        raise _Bad(f"must be > 0, got {v!r}")
    return x


def _nonnegative(v: Any) -> float:
    x = _number(v)
    if x < 0.0:
        raise _Bad(f"must be >= 0, got {v!r}")
    return x


def _vector3(v: Any) -> np.ndarray:
    if not isinstance(v, list) or len(v) != 3:
        raise _Bad(f"expected a list of 3 numbers, got {_describe(v)}")
    try:
        return np.array([_number(x) for x in v])
    except _Bad as exc:
        raise _Bad(f"expected a list of 3 numbers: {exc}") from None


def _positive3(v: Any) -> np.ndarray:
    x = _vector3(v)
    if np.any(x <= 0.0):
        raise _Bad(f"every entry must be > 0, got {v!r}")
    return x


def _nonnegative3(v: Any) -> np.ndarray:
    x = _vector3(v)
    if np.any(x < 0.0):
        raise _Bad(f"every entry must be >= 0, got {v!r}")
    return x


def _rotation(v: Any) -> np.ndarray:
    if not isinstance(v, list) or len(v) != 3:
        raise _Bad(f"expected a 3x3 rotation matrix (3 rows of 3 numbers), got {_describe(v)}")
    try:
        R = np.array([_vector3(row) for row in v])
    except _Bad as exc:
        raise _Bad(f"expected a 3x3 rotation matrix: row {exc}") from None
    if not so3.is_rotation(R, tol=1e-6):
        raise _Bad("not a rotation matrix (needs R^T R = I and det R = +1 to 1e-6)")
    # Re-orthonormalize the printed matrix to rounding so the integration starts on SO(3).
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _unit3(v: Any) -> np.ndarray:
    x = _vector3(v)
    n = float(np.linalg.norm(x))
    if n < 1e-9:
        raise _Bad("must be a nonzero vector")
    return x / n


def _positive_int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise _Bad(f"expected an integer >= 1, got {_describe(v)}")
    return int(v)


def _profile(v: Any) -> str:
    if v != "quintic":
        raise _Bad(f'expected "quintic" (the only spin-up profile implemented), got {_describe(v)}')
    return v


def _variant_list(v: Any) -> tuple[str, ...]:
    if not isinstance(v, list) or not v or not all(isinstance(x, str) for x in v):
        raise _Bad(f"expected a non-empty list of variant names, got {_describe(v)}")
    unknown = [x for x in v if x not in VARIANTS]
    if unknown:
        raise _Bad(f"unknown variant {unknown[0]!r} (known: {', '.join(VARIANTS)})")
    if len(set(v)) != len(v):
        raise _Bad("a variant is listed twice")
    return tuple(v)


#: section -> key -> checker; every key is required and no other key is accepted.
_SCHEMA: dict[str, dict[str, Callable[[Any], Any]]] = {
    "run": {"duration": _positive, "dt": _positive, "output_rate": _positive, "variants": _variant_list},
    "body": {"inertia": _positive3},
    "disturbance": {"t_step": _nonnegative, "before": _vector3, "after": _vector3},
    "desired": {"profile": _profile, "omega_steady": _vector3, "t_ramp": _positive, "R0": _rotation},
    "initial": {"R": _rotation, "omega": _vector3},
    "hierarchical": {"K_R": _positive3, "K_i": _positive3, "K_w": _positive3, "M": _positive},
    "pd_like": {"K_R": _nonnegative3, "K_w": _positive3},
    "geodesic": {"k_max": _positive, "k_min": _positive, "k2": _positive, "n": _positive_int, "axis": _unit3},
}


@dataclass(frozen=True)
class Scenario:
    """The chapter 5 scenario as loaded from a TOML file (SI units, rad).

    Attributes
    ----------
    duration, dt : float
        Simulated time and control / integration step, s.
    output_rate : float
        CSV rows per second, Hz; ``1 / (output_rate dt)`` is an integer.
    variants : tuple of str
        Variants run by default (subset of :data:`VARIANTS`).
    inertia : ndarray (3,)
        Principal moments of inertia, kg m^2 (``J = diag(inertia)``, section 5.1).
    t_step, tau_before, tau_after
        Disturbance (5.1): ``tau_before`` (N m) for ``t < t_step`` (s), ``tau_after`` after.
    omega_steady, t_ramp, R_d0
        Desired motion: quintic spin-up to ``omega_steady`` (rad/s) over ``[0, t_ramp]`` s,
        ``R_d(0) = R_d0``.
    R0, omega0
        Initial attitude and body rate (rad/s), Eq. (5.2).
    K_R, K_i, K_w, M
        Table 5.1 (diagonals; ``K_R`` is the diagonal of ``K_r`` in Prop. 2.2) and the
        saturation level of (2.34), N m.
    pd_K_R, pd_K_w
        Table 5.2 (diagonals) for the PD-like law (2.35).
    k_max, k_min, k2, n, axis
        Geodesic law (4.20)-(4.21), (5.8)-(5.9): ``P = axis axis^T``.
    source : str
        The file the scenario was read from.
    """

    duration: float
    dt: float
    output_rate: float
    variants: tuple[str, ...]
    inertia: np.ndarray
    t_step: float
    tau_before: np.ndarray
    tau_after: np.ndarray
    omega_steady: np.ndarray
    t_ramp: float
    R_d0: np.ndarray
    R0: np.ndarray
    omega0: np.ndarray
    K_R: np.ndarray
    K_i: np.ndarray
    K_w: np.ndarray
    M: float
    pd_K_R: np.ndarray
    pd_K_w: np.ndarray
    k_max: float
    k_min: float
    k2: float
    n: int
    axis: np.ndarray
    source: str = ""

    @property
    def J(self) -> np.ndarray:
        """Inertia matrix ``J = diag(inertia)``, kg m^2."""
        return np.diag(self.inertia)

    @property
    def n_steps(self) -> int:
        """Number of integration steps, ``duration / dt``."""
        return int(round(self.duration / self.dt))

    @property
    def output_stride(self) -> int:
        """Steps between two CSV rows, ``1 / (output_rate dt)``."""
        return int(round(1.0 / (self.output_rate * self.dt)))


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a chapter 5 scenario file (TOML, see ``flights/rigidbody_spinup.toml``).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        With a one-line message ``"<file>: key '<section>.<key>': <reason>"`` for an unreadable
        file, a TOML syntax error, a missing, unknown or mistyped key, or inconsistent values.
    """
    from offboard.files.userfile import UserFileError, read_toml

    p = Path(path)
    try:
        # the one reader of user files: a regular UTF-8 TOML file of at most 1 MiB, nested at
        # most 32 deep, with one-line errors
        raw = read_toml(p, "scenario")
    except UserFileError as exc:
        raise ScenarioError(str(exc)) from None

    def err(key: str, reason: str) -> ScenarioError:
        return ScenarioError(f"{p}: key '{key}': {reason}")

    unknown_sections = sorted(set(raw) - set(_SCHEMA))
    if unknown_sections:
        raise err(unknown_sections[0], f"unknown section (expected: {', '.join(_SCHEMA)})")
    v: dict[str, Any] = {}
    for section, fields in _SCHEMA.items():
        table = raw.get(section)
        if table is None:
            raise err(section, "missing section")
        if not isinstance(table, dict):
            raise err(section, f"expected a table [{section}], got {_describe(table)}")
        extra = sorted(set(table) - set(fields))
        if extra:
            raise err(f"{section}.{extra[0]}", f"unknown key (expected: {', '.join(fields)})")
        for key, check in fields.items():
            if key not in table:
                raise err(f"{section}.{key}", "missing")
            try:
                v[f"{section}.{key}"] = check(table[key])
            except _Bad as exc:
                raise err(f"{section}.{key}", str(exc)) from None

    duration, dt = v["run.duration"], v["run.dt"]
    if dt > duration / 10.0:
        raise err("run.dt", f"must be at most duration / 10 = {duration / 10.0:g} s, got {dt:g}")
    if abs(duration / dt - round(duration / dt)) > 1e-6:
        raise err("run.dt", f"must divide run.duration = {duration:g} s")
    stride = 1.0 / (v["run.output_rate"] * dt)
    if stride < 1.0 - 1e-9 or abs(stride - round(stride)) > 1e-6:
        raise err("run.output_rate", f"1 / (output_rate dt) must be an integer >= 1, got {stride:g}")
    if v["geodesic.k_min"] > v["geodesic.k_max"]:
        raise err("geodesic.k_min", f"must be <= geodesic.k_max = {v['geodesic.k_max']:g}")
    for key in ("hierarchical.K_R", "pd_like.K_R"):
        chk = check_prop22(v[key])
        if chk.errors:
            raise err(key, f"violates Prop. 2.2: {'; '.join(chk.errors)}")
    return Scenario(
        duration=duration,
        dt=dt,
        output_rate=v["run.output_rate"],
        variants=v["run.variants"],
        inertia=v["body.inertia"],
        t_step=v["disturbance.t_step"],
        tau_before=v["disturbance.before"],
        tau_after=v["disturbance.after"],
        omega_steady=v["desired.omega_steady"],
        t_ramp=v["desired.t_ramp"],
        R_d0=v["desired.R0"],
        R0=v["initial.R"],
        omega0=v["initial.omega"],
        K_R=v["hierarchical.K_R"],
        K_i=v["hierarchical.K_i"],
        K_w=v["hierarchical.K_w"],
        M=v["hierarchical.M"],
        pd_K_R=v["pd_like.K_R"],
        pd_K_w=v["pd_like.K_w"],
        k_max=v["geodesic.k_max"],
        k_min=v["geodesic.k_min"],
        k2=v["geodesic.k2"],
        n=v["geodesic.n"],
        axis=v["geodesic.axis"],
        source=str(p),
    )


# --------------------------------------------------------------------------------------------
# Desired motion, disturbance, plant
# --------------------------------------------------------------------------------------------


def spinup(t: float, omega_steady: np.ndarray, t_ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """Quintic spin-up of the desired body rate (Figure 5.1; the profile is not printed).

    ``omega_d(t) = s(t / t_ramp) omega_steady`` with the smoothstep ``s(x) = 10x^3 - 15x^4 + 6x^5``
    on ``[0, 1]`` (``s = 0`` before, ``1`` after), so ``omega_d`` and ``omega_d'`` are continuous
    and ``omega_d'(0) = omega_d'(t_ramp) = 0`` (``omega_d`` is C^2, as Prop. 2.1 asks).

    Parameters
    ----------
    t : float
        Time, s.
    omega_steady : ndarray (3,)
        Final desired body rate, rad/s.
    t_ramp : float
        Spin-up duration, s.

    Returns
    -------
    omega_d : ndarray (3,)
        Desired body rate, rad/s.
    domega_d : ndarray (3,)
        Its analytic time derivative, rad/s^2.
    """
    x = t / t_ramp
    if x <= 0.0:
        s, ds = 0.0, 0.0
    elif x >= 1.0:
        s, ds = 1.0, 0.0
    else:
        x2 = x * x
        s = x2 * x * (10.0 + x * (-15.0 + 6.0 * x))
        ds = 30.0 * x2 * (1.0 - x) * (1.0 - x) / t_ramp
    return s * omega_steady, ds * omega_steady


def disturbance(t: float, scenario: Scenario) -> np.ndarray:
    """External torque ``tau_e`` of Eq. (5.1), N m (body frame): ``before`` for ``t < t_step``, else ``after``."""
    return scenario.tau_before if t < scenario.t_step else scenario.tau_after


def _euler_f(x: float, y: float, z: float, tx: float, ty: float, tz: float, Jx: float, Jy: float, Jz: float):
    # Plain-float Euler equations (2.3b) for the integration loop.
    return (tx + (Jy - Jz) * y * z) / Jx, (ty + (Jz - Jx) * z * x) / Jy, (tz + (Jx - Jy) * x * y) / Jz


def kinematics_step(
    R: np.ndarray, w0: np.ndarray, w1: np.ndarray, dw0: np.ndarray, dw1: np.ndarray, h: float
) -> np.ndarray:
    """Advance ``R' = R S(w(t))`` (Eq. (2.3a), (2.20)) over one step on SO(3).

    Uses the fourth-order two-point Magnus expansion (Hermite quadrature plus the coning
    term of strapdown navigation): ``R(t+h) = R exp(S(phi))`` with
    ``phi = h/2 (w0 + w1) + h^2/12 (w0' - w1') + h^2/12 (w0 x w1)``, applied through
    :func:`offboard.control.so3.integrate_body` (Appendix A.1: never by adding matrices).

    Parameters
    ----------
    R : ndarray (3, 3)
        Rotation at the start of the step.
    w0, w1 : ndarray (3,)
        Body rate at the start and the end of the step, rad/s.
    dw0, dw1 : ndarray (3,)
        Their time derivatives, rad/s^2.
    h : float
        Step, s.

    Returns
    -------
    ndarray (3, 3), the rotation at ``t + h``.
    """
    a0, a1, a2 = float(w0[0]), float(w0[1]), float(w0[2])
    b0, b1, b2 = float(w1[0]), float(w1[1]), float(w1[2])
    g, c = 0.5 * h, h * h / 12.0
    phi = (
        g * (a0 + b0) + c * (float(dw0[0]) - float(dw1[0]) + a1 * b2 - a2 * b1),
        g * (a1 + b1) + c * (float(dw0[1]) - float(dw1[1]) + a2 * b0 - a0 * b2),
        g * (a2 + b2) + c * (float(dw0[2]) - float(dw1[2]) + a0 * b1 - a1 * b0),
    )
    return so3.integrate_body(R, (phi[0] / h, phi[1] / h, phi[2] / h), h)


def rigid_body_step(
    R: np.ndarray, w: np.ndarray, tau: np.ndarray, inertia: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray]:
    """One step of the rigid body (2.3) for a torque held constant over the step.

    ``w`` by classic RK4 on Euler's equations, ``R`` by :func:`kinematics_step`: both are
    fourth order in ``h``.

    Parameters
    ----------
    R : ndarray (3, 3)
        Attitude (body to world).
    w : ndarray (3,)
        Body rate, rad/s.
    tau : ndarray (3,)
        Total torque ``tau_c + tau_e`` over the step, N m.
    inertia : ndarray (3,)
        Principal moments, kg m^2.
    h : float
        Step, s.

    Returns
    -------
    (R, w) at ``t + h``.
    """
    Jx, Jy, Jz = float(inertia[0]), float(inertia[1]), float(inertia[2])
    tx, ty, tz = float(tau[0]), float(tau[1]), float(tau[2])
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    a1 = _euler_f(x, y, z, tx, ty, tz, Jx, Jy, Jz)
    g = 0.5 * h
    a2 = _euler_f(x + g * a1[0], y + g * a1[1], z + g * a1[2], tx, ty, tz, Jx, Jy, Jz)
    a3 = _euler_f(x + g * a2[0], y + g * a2[1], z + g * a2[2], tx, ty, tz, Jx, Jy, Jz)
    a4 = _euler_f(x + h * a3[0], y + h * a3[1], z + h * a3[2], tx, ty, tz, Jx, Jy, Jz)
    s = h / 6.0
    x1 = x + s * (a1[0] + 2.0 * a2[0] + 2.0 * a3[0] + a4[0])
    y1 = y + s * (a1[1] + 2.0 * a2[1] + 2.0 * a3[1] + a4[1])
    z1 = z + s * (a1[2] + 2.0 * a2[2] + 2.0 * a3[2] + a4[2])
    w1 = (x1, y1, z1)
    b = _euler_f(x1, y1, z1, tx, ty, tz, Jx, Jy, Jz)  # w' at the end of the step
    return kinematics_step(R, (x, y, z), w1, a1, b, h), np.array(w1)


# --------------------------------------------------------------------------------------------
# Control laws (from offboard.control) per variant
# --------------------------------------------------------------------------------------------


def _make_law(scenario: Scenario, variant: str):
    """Return ``law(R, w, R_d, w_d, dw_d, dt) -> tau_c`` (N m) for one variant.

    The laws are the ones of :mod:`offboard.control.outer_loop` and
    :mod:`offboard.control.inner_loop`; nothing is re-implemented here.
    """
    J = scenario.J
    if variant == "pd_like":
        K_r = np.diag(scenario.pd_K_R)
        K_w = np.diag(scenario.pd_K_w)

        def pd_law(R, w, R_d, w_d, dw_d, dt):
            return pd_like_torque(R_d.T @ R, w, w_d, dw_d, J, K_r, K_w)

        return pd_law
    if variant in ("proposed", "feedback_linearizing", "saturated"):
        outer = HierarchicalOuterLoop(np.diag(scenario.K_R))
    elif variant in ("geodesic", "geodesic_const_k"):
        # (4.20)-(4.24); "geodesic_const_k" is the classic law of section 5.3, k = k_max (4.13)
        outer = GeodesicOuterLoop(
            k2=scenario.k2,
            k_max=scenario.k_max,
            k_min=scenario.k_min,
            n=scenario.n,
            axis=tuple(scenario.axis),
            variable_k=(variant == "geodesic"),
        )
    else:
        raise ValueError(f"unknown variant {variant!r} (known: {', '.join(VARIANTS)})")
    inner_variant = _INNER_VARIANT[variant]
    inner = RigidBodyInnerLoop(
        J,
        np.diag(scenario.K_i),
        np.diag(scenario.K_w),
        variant=inner_variant,
        M=scenario.M if inner_variant == "saturated" else None,
    )
    inner.reset()

    def law(R, w, R_d, w_d, dw_d, dt):
        return inner.update(w, outer(R, w, R_d, w_d, dw_d), dt)

    return law


# --------------------------------------------------------------------------------------------
# Simulation and indices
# --------------------------------------------------------------------------------------------


@dataclass
class SimResult:
    """The time series of one run, one row per integration step.

    Attributes
    ----------
    variant : str
    dt : float
        Step between rows, s.
    data : ndarray (n_steps + 1, len(COLUMNS))
        Columns :data:`COLUMNS`: ``t`` (s); ``att_err`` = (5.3) on ``R_e = R_d^T R``;
        ``omega_err`` = (5.5) ``|w - R_e^T w_d|`` (rad/s); ``tau_inf`` = (5.7) ``max_i |tau_c,i|``
        (N m); ``qw..qz`` attitude ``R`` as a unit quaternion kept continuous in sign;
        ``p, q, r`` body rate (rad/s); ``e_theta1..3`` = (5.10) ``arccos(R_e,ii)`` (rad);
        ``d_theta1..3`` = (5.10) ``int_0^t |R_e' e_i| dt`` (rad) with ``R_e' = R_e S(w - R_e^T w_d)``.
    meta : dict
        Run information (``wall_s``: wall time of the run, s, set by :func:`simulate_all`).
    """

    variant: str
    dt: float
    data: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        """Column ``name`` of :data:`COLUMNS` (full rate)."""
        return self.data[:, _COL[name]]

    @property
    def t(self) -> np.ndarray:
        """Time of each row, s."""
        return self.data[:, 0]


def simulate(scenario: Scenario, variant: str) -> SimResult:
    """Simulate one variant of chapter 5 over ``scenario.duration``.

    At each step ``t_k = k dt`` the control law is evaluated on the sampled state and its torque
    held over ``[t_k, t_k + dt)`` (zero-order hold); the plant (2.3) with the disturbance (5.1) is
    advanced by :func:`rigid_body_step` and ``R_d`` by :func:`kinematics_step` with the analytic
    ``omega_d``, ``omega_d'`` of :func:`spinup`.

    Parameters
    ----------
    scenario : Scenario
    variant : str
        One of :data:`VARIANTS`.

    Returns
    -------
    SimResult
        Row ``k`` holds the state at ``t_k`` and the torque applied from ``t_k`` on.
    """
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} (known: {', '.join(VARIANTS)})")
    law = _make_law(scenario, variant)
    dt, n = scenario.dt, scenario.n_steps
    inertia = scenario.inertia
    w_ss, t_ramp = scenario.omega_steady, scenario.t_ramp
    R = scenario.R0.copy()
    w = scenario.omega0.astype(float).copy()
    R_d = scenario.R_d0.copy()
    R_e_log = np.empty((n + 1, 3, 3))
    w_log = np.empty((n + 1, 3))
    wd_log = np.empty((n + 1, 3))
    tau_log = np.empty((n + 1, 3))
    q_log = np.empty((n + 1, 4))
    w_d, dw_d = spinup(0.0, w_ss, t_ramp)
    for k in range(n + 1):
        t = k * dt
        tau_c = law(R, w, R_d, w_d, dw_d, dt)
        R_e_log[k] = R_d.T @ R
        w_log[k] = w
        wd_log[k] = w_d
        tau_log[k] = tau_c
        q_log[k] = so3.rot_to_quat(R)
        if k == n:
            break
        R, w = rigid_body_step(R, w, tau_c + disturbance(t, scenario), inertia, dt)
        w_d1, dw_d1 = spinup(t + dt, w_ss, t_ramp)
        R_d = kinematics_step(R_d, w_d, w_d1, dw_d, dw_d1, dt)
        w_d, dw_d = w_d1, dw_d1

    data = np.empty((n + 1, len(COLUMNS)))
    data[:, 0] = np.arange(n + 1) * dt
    # (5.3) on R_e = R_d^T R: ||R_e - I||_F / 4 (as so3.attitude_error_index, row by row)
    data[:, 1] = 0.25 * np.linalg.norm(R_e_log - np.eye(3), axis=(1, 2))
    # (5.5): e_w = w - R_e^T w_d, also the body rate of R_e' = R_e S(e_w) (A.7)
    e_w = w_log - np.einsum("kji,kj->ki", R_e_log, wd_log)
    e2 = np.einsum("ki,ki->k", e_w, e_w)
    data[:, 2] = np.sqrt(e2)
    data[:, 3] = np.max(np.abs(tau_log), axis=1)  # (5.7)
    # quaternion sign kept continuous (q and -q are the same attitude)
    flips = np.einsum("ki,ki->k", q_log[1:], q_log[:-1]) < 0.0
    sign = np.concatenate(([1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)))
    data[:, 4:8] = q_log * sign[:, None]
    data[:, 8:11] = w_log
    # (5.10): e_theta_i = arccos(R_e,ii); d_theta_i = int |R_e' e_i| dt = int |e_w x e_i| dt
    data[:, 11:14] = np.arccos(np.clip(np.diagonal(R_e_log, axis1=1, axis2=2), -1.0, 1.0))
    rate = np.sqrt(np.maximum(e2[:, None] - e_w * e_w, 0.0))  # |e_w x e_i| = sqrt(|e_w|^2 - e_w,i^2)
    data[0, 14:17] = 0.0
    data[1:, 14:17] = np.cumsum(0.5 * dt * (rate[1:] + rate[:-1]), axis=0)  # trapezoidal rule
    return SimResult(variant=variant, dt=dt, data=data)


def _simulate_task(task: tuple[Scenario, str]) -> SimResult:
    # Top level so that worker processes can import it.
    scenario, variant = task
    t0 = time.perf_counter()
    result = simulate(scenario, variant)
    result.meta["wall_s"] = time.perf_counter() - t0
    return result


def simulate_all(scenario: Scenario, variants: tuple[str, ...] | None = None,
                 jobs: int | None = None) -> dict[str, SimResult]:
    """Run several variants, in ``jobs`` worker processes (default ``min(2, CPUs, variants)``).

    Parameters
    ----------
    scenario : Scenario
    variants : tuple of str, optional
        Default ``scenario.variants``.
    jobs : int, optional
        Number of processes; 1 runs in this process.

    Returns
    -------
    dict variant -> SimResult, in the order of ``variants``; ``meta["wall_s"]`` is the wall time.
    """
    names = tuple(scenario.variants if variants is None else variants)
    for v in names:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r} (known: {', '.join(VARIANTS)})")
    if jobs is None:
        jobs = min(2, os.cpu_count() or 1, len(names))
    jobs = max(1, min(jobs, len(names)))
    tasks = [(scenario, v) for v in names]
    if jobs == 1:
        return {v: _simulate_task(t) for v, t in zip(names, tasks)}
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        return dict(zip(names, pool.map(_simulate_task, tasks)))


def _first_below(t: np.ndarray, x: np.ndarray, level: float) -> float:
    idx = np.flatnonzero(x < level)
    return float(t[idx[0]]) if idx.size else math.nan


def indices(result: SimResult, scenario: Scenario) -> dict[str, float]:
    """Performance indices of one run (full-rate data).

    Returns
    -------
    dict
        ``t_05``, ``t_01``: first time (s) with ``att_err`` (5.3) below 0.05 and 0.01 (NaN if never);
        ``att_final``: ``att_err`` at the end; ``att_peak_step``: largest ``att_err`` after the
        disturbance step ``t_step``; ``t_rec_01``: time (s) after ``t_step`` from which ``att_err``
        stays below 0.01 to the end (0 if it never exceeds it, NaN if it is above at the end);
        ``tau_peak``: peak of (5.7), N m; ``d1..d3_step`` and ``d1..d3``: ``d_theta_i`` (5.10) at
        ``t_step`` and at the end, rad; ``t_e1_30``..``t_e3_30``: first time ``e_theta_i`` (5.10)
        is below 30 deg.
    """
    t, a = result.t, result["att_err"]
    after = t >= scenario.t_step
    out: dict[str, float] = {
        "t_05": _first_below(t, a, 0.05),
        "t_01": _first_below(t, a, 0.01),
        "att_final": float(a[-1]),
        "att_peak_step": float(np.max(a[after])) if after.any() else math.nan,
    }
    if after.any():
        above = np.flatnonzero(after & (a >= 0.01))
        if above.size == 0:
            out["t_rec_01"] = 0.0
        elif above[-1] == len(a) - 1:
            out["t_rec_01"] = math.nan
        else:
            out["t_rec_01"] = float(t[above[-1] + 1] - scenario.t_step)
    else:
        out["t_rec_01"] = math.nan
    out["tau_peak"] = float(np.max(result["tau_inf"]))
    k_step = int(np.searchsorted(t, scenario.t_step - 0.5 * result.dt))
    k_step = min(k_step, len(t) - 1)
    for i in (1, 2, 3):
        out[f"d{i}_step"] = float(result[f"d_theta{i}"][k_step])
    for i in (1, 2, 3):
        out[f"d{i}"] = float(result[f"d_theta{i}"][-1])
    for i in (1, 2, 3):
        out[f"t_e{i}_30"] = _first_below(t, result[f"e_theta{i}"], math.radians(30.0))
    return out


# --------------------------------------------------------------------------------------------
# Output: CSV and figures
# --------------------------------------------------------------------------------------------


def write_csv(result: SimResult, path: str | Path, stride: int = 1) -> Path:
    """Write every ``stride``-th row of ``result`` to ``path`` with the header :data:`COLUMNS`."""
    p = Path(path)
    rows = result.data[::stride]
    if (len(result.data) - 1) % stride:
        rows = np.vstack([rows, result.data[-1:]])  # always keep the final sample
    np.savetxt(p, rows, delimiter=",", header=",".join(COLUMNS), comments="", fmt="%.10g")
    return p


def read_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """Read a CSV written by :func:`write_csv`: ``(column names, data)``."""
    p = Path(path)
    with p.open(encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
    return header, np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)


_LABEL = {
    "proposed": "proposed (2.32)",
    "feedback_linearizing": "feedback linearizing (2.33)",
    "saturated": "saturated (2.34)",
    "pd_like": "PD-like (2.35)",
    "geodesic": "geodesic, variable k",
    "geodesic_const_k": "geodesic, classic (k = k_max)",
}
_COLOR = {
    "proposed": "tab:green",
    "feedback_linearizing": "tab:red",
    "saturated": "tab:blue",
    "pd_like": "tab:orange",
    "geodesic": "tab:purple",
    "geodesic_const_k": "tab:brown",
}
_INDEX_YLABEL = {
    "att_err": r"$\|R_e\|_{SO(3)}$ (5.3)",
    "omega_err": r"$\|\omega - R_e^T\omega_d\|$ (5.5), rad/s",
    "tau_inf": r"$\|\tau_c\|_\infty$ (5.7), N m",
}


def plot_figures(
    results: dict[str, SimResult],
    scenario: Scenario,
    out_dir: str | Path,
    k_of_psi: Callable[[float], float] | None = None,
) -> list[Path]:
    """Draw Figures 5.2-5.15 of the thesis as PNG files in ``out_dir`` (matplotlib, Agg).

    A figure is drawn when at least one of its variants is in ``results``; Figure 5.5
    (``k`` against ``theta``) needs ``k_of_psi`` (the gain (4.21) as a function of ``Psi``).

    Returns
    -------
    list of Path, the files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    def index_fig(name: str, title: str, column: str, variants: tuple[str, ...], log: bool = True) -> None:
        present = [v for v in variants if v in results]
        if not present:
            return
        fig, ax = plt.subplots(figsize=(7.0, 3.6))
        for v in present:
            r = results[v]
            ax.plot(r.t, r[column], color=_COLOR[v], label=_LABEL[v], lw=1.2)
        if log:
            ax.set_yscale("log")
        ax.axvline(scenario.t_step, color="0.6", ls=":", lw=1.0)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(_INDEX_YLABEL[column])
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        save(fig, name)

    hier = HIERARCHICAL_VARIANTS
    index_fig("fig5_02_att_err.png", "Fig. 5.2: attitude error", "att_err", hier, True)
    index_fig("fig5_03_omega_err.png", "Fig. 5.3: angular velocity error", "omega_err", hier, True)
    index_fig("fig5_04_tau_inf.png", "Fig. 5.4: control torque, infinity norm", "tau_inf", hier, True)

    if k_of_psi is not None:
        theta = np.linspace(0.0, math.pi, 361)
        psi = 0.5 * (1.0 - np.cos(theta))
        k = np.array([k_of_psi(float(x)) for x in psi])
        fig, ax = plt.subplots(figsize=(6.0, 3.4))
        ax.plot(np.degrees(theta), k, color="tab:purple")
        ax.axhline(scenario.k_min, color="0.6", ls=":", lw=1.0)
        ax.set_xlabel(r"$\theta$ (deg), angle between $r_e$ and $e_3$")
        ax.set_ylabel(r"$k(\Psi)$ (4.21)")
        ax.set_title(f"Fig. 5.5: gain k, n = {scenario.n}, k_max = {scenario.k_max:g}, k_min = {scenario.k_min:g}")
        ax.set_xlim(0, 180)
        ax.set_xticks(range(0, 181, 30))
        ax.grid(True, alpha=0.3)
        save(fig, "fig5_05_k_theta.png")

    def axes_fig(name: str, title: str, variant: str, prefix: str, deg: bool) -> None:
        if variant not in results:
            return
        r = results[variant]
        fig, ax = plt.subplots(figsize=(7.0, 3.6))
        for i, c in zip((1, 2, 3), ("tab:blue", "tab:red", "tab:green")):
            y = r[f"{prefix}{i}"]
            ax.plot(r.t, np.degrees(y) if deg else y, color=c, lw=1.2, label=rf"$i = {i}$")
        ax.axvline(scenario.t_step, color="0.6", ls=":", lw=1.0)
        ax.set_xlabel("t (s)")
        if deg:
            ax.set_ylabel(r"$e_{\theta,i} = \arccos(R_{e,ii})$ (deg)")
            ax.set_yticks(range(0, 181, 30))
        else:
            ax.set_ylabel(r"$d_{\theta,i} = \int \|\dot R_e e_i\|$ (rad)")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        save(fig, name)

    axes_fig("fig5_06_e_theta_classic.png", "Fig. 5.6: arccos(R_e,ii), classic (k = k_max)", "geodesic_const_k",
             "e_theta", True)
    axes_fig("fig5_07_d_theta_classic.png", "Fig. 5.7: travelled distance, classic (k = k_max)", "geodesic_const_k",
             "d_theta", False)
    axes_fig("fig5_08_e_theta_variable_k.png", "Fig. 5.8: arccos(R_e,ii), variable k", "geodesic", "e_theta", True)
    axes_fig("fig5_09_d_theta_variable_k.png", "Fig. 5.9: travelled distance, variable k", "geodesic", "d_theta", False)

    geo = ("geodesic_const_k", "geodesic")
    index_fig("fig5_10_att_err_classic_vs_variable.png", "Fig. 5.10: attitude error, classic vs variable k",
              "att_err", geo, True)
    index_fig("fig5_11_omega_err_classic_vs_variable.png", "Fig. 5.11: angular velocity error, classic vs variable k",
              "omega_err", geo, True)
    index_fig("fig5_12_tau_inf_classic_vs_variable.png", "Fig. 5.12: control torque, classic vs variable k",
              "tau_inf", geo, True)
    gh = ("geodesic", "proposed")
    index_fig("fig5_13_att_err_geodesic_vs_hierarchical.png", "Fig. 5.13: attitude error, geodesic vs hierarchical",
              "att_err", gh, True)
    index_fig("fig5_14_omega_err_geodesic_vs_hierarchical.png",
              "Fig. 5.14: angular velocity error, geodesic vs hierarchical", "omega_err", gh, True)
    index_fig("fig5_15_tau_inf_geodesic_vs_hierarchical.png", "Fig. 5.15: control torque, geodesic vs hierarchical",
              "tau_inf", gh, True)
    return written
