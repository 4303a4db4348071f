"""Figures of a flight log like the thesis's chapter 6 (PNG, matplotlib Agg, no display).

:func:`plot_run` writes into ``<run>/plots/`` (or ``out_dir``):

- ``attitude.png``: roll, pitch, yaw and their desired values (Euler angles of the unfiltered
  ``R_d``; the trajectory's yaw dotted), deg (Figures 6.31, 6.36, 6.41, 6.46);
- ``attitude_error.png``: the error angles ``theta_e = log(R_d^T R)`` per body axis, deg, and
  the index ``||R_e - I||_F / 4`` of Eq. (5.3) (Figures 6.32, 6.37, ...);
- ``position_error.png``: ``p - p_d`` per axis and ``|p - p_d|``, cm (Figures 6.53, 6.55);
- ``trajectory.png``: the x-y plane (north up, east right) and the y-z plane (altitude up),
  flown and desired (Figures 6.17, 6.29-6.30, ...);
- ``rotors.png``: rotor thrust, % of T_max, with the saturation level (Figures 6.33, 6.38, ...).

Time is counted from the start of the experiment; by default only the experiment phase is
drawn (``all_phases=True`` draws the whole flight, take-off and landing included).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .export import Run, read_run
from .metrics import experiment_mask

__all__ = ["attitude_errors", "plot_run", "FIGURES", "column", "unwrap_finite"]

FIGURES = ("attitude", "attitude_error", "position_error", "trajectory", "rotors")


def attitude_errors(q: np.ndarray, euler_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Attitude error of each sample.

    Parameters
    ----------
    q : ndarray, shape (N, 4)
        Attitude quaternions (w, x, y, z), body FRD -> world NED.
    euler_d : ndarray, shape (N, 3)
        Roll, pitch, yaw (rad) of the desired attitude ``R_d = Rz Ry Rx`` (PX4's ZYX).

    Returns
    -------
    theta_e : ndarray, shape (N, 3)
        Rotation vector of ``R_e = R_d^T R`` (Eq. (2.21a)), rad, body axes.
    index : ndarray, shape (N,)
        ``||R_e - I||_F / 4 = sqrt(1 - cos |theta_e|) / 2`` (Eq. (5.3)), in [0, 0.707].
    NaN rows where an input is not finite.
    """
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float)
    e = np.asarray(euler_d, dtype=float)
    n = q.shape[0]
    theta = np.full((n, 3), np.nan)
    ok = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(e), axis=1) & (np.linalg.norm(q, axis=1) > 0)
    if ok.any():
        R = Rotation.from_quat(q[ok][:, [1, 2, 3, 0]])  # scipy: scalar last
        R_d = Rotation.from_euler("ZYX", e[ok][:, [2, 1, 0]])
        theta[ok] = (R_d.inv() * R).as_rotvec()
    ang = np.linalg.norm(theta, axis=1)
    index = np.sqrt(np.clip(1.0 - np.cos(ang), 0.0, None)) / 2.0
    return theta, index


def _select(run: Run, all_phases: bool) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    cols = run.columns
    t = cols["t"]
    mask = experiment_mask(cols.get("phase"), t.size) if "phase" in cols else np.ones(t.size, bool)
    t0 = float(t[np.argmax(mask)]) if mask.any() else (float(t[0]) if t.size else 0.0)
    sel = np.ones(t.size, bool) if (all_phases or not mask.any()) else mask
    out = {k: v[sel] for k, v in cols.items()}
    return t[sel] - t0, out


def column(c: dict, name: str, n: int) -> np.ndarray:
    """Column ``name`` of a run's columns ``c`` as floats, or ``n`` NaN when the log lacks it."""
    v = c.get(name)
    return np.full(n, np.nan) if v is None else np.asarray(v, dtype=float)


def plot_run(run: str | Path | Run, out_dir: str | Path | None = None, all_phases: bool = False,
             dpi: int = 120) -> list[Path]:
    """Write the figures of a run (see the module docstring).

    Parameters
    ----------
    run : path or Run
        The run folder (a crashed one too).
    out_dir : path, optional
        Default ``<run>/plots``.
    all_phases : bool
        Draw the whole flight instead of the experiment only.
    dpi : int

    Returns
    -------
    list of Path
        The PNG files written, in :data:`FIGURES` order.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    r = run if isinstance(run, Run) else read_run(run)
    out = Path(out_dir) if out_dir is not None else r.path / "plots"
    out.mkdir(parents=True, exist_ok=True)
    t, c = _select(r, all_phases)
    n = t.size
    title = r.path.name
    if r.config is not None:
        cfg = r.config
        title += f"  ({cfg.control.law}, feedforward {'on' if cfg.control.feedforward else 'off'})"
    written: list[Path] = []

    def save(fig, name: str) -> None:
        FigureCanvasAgg(fig)
        fig.suptitle(title, fontsize=9)
        path = out / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        written.append(path)

    deg = 180.0 / math.pi

    # attitude
    fig = Figure(figsize=(8, 7), layout="constrained")
    axs = fig.subplots(3, 1, sharex=True)
    for ax, name in zip(axs, ("roll", "pitch", "yaw")):
        a = column(c, name, n)
        d = column(c, f"{name}_d", n)
        if name == "yaw":
            a = unwrap_finite(a)
            d = unwrap_finite(d)
            sp = column(c, "yaw_sp", n)
            if np.isfinite(sp).any():
                ax.plot(t, sp * deg, ":", color="0.4", lw=1.0, label="trajectory yaw_d")
        ax.plot(t, d * deg, "--", lw=1.2, label=f"{name}_d (R_d)")
        ax.plot(t, a * deg, lw=1.0, label=name)
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axs[-1].set_xlabel("t [s] (from the experiment start)")
    save(fig, "attitude")

    # attitude error
    q = np.column_stack([column(c, k, n) for k in ("qw", "qx", "qy", "qz")])
    e = np.column_stack([column(c, k, n) for k in ("roll_d", "pitch_d", "yaw_d")])
    theta, index = attitude_errors(q, e) if n else (np.empty((0, 3)), np.empty(0))
    fig = Figure(figsize=(8, 7), layout="constrained")
    axs = fig.subplots(4, 1, sharex=True)
    for i, (ax, name) in enumerate(zip(axs, ("x (roll)", "y (pitch)", "z (yaw)"))):
        ax.plot(t, theta[:, i] * deg, lw=1.0)
        ax.set_ylabel(f"theta_e {name} [deg]", fontsize=8)
        ax.grid(True, alpha=0.3)
    axs[3].plot(t, index, lw=1.0, color="C3")
    axs[3].set_ylabel("||R_e - I||_F / 4", fontsize=8)
    axs[3].grid(True, alpha=0.3)
    axs[3].set_xlabel("t [s]")
    save(fig, "attitude_error")

    # position error
    fig = Figure(figsize=(8, 7), layout="constrained")
    axs = fig.subplots(4, 1, sharex=True)
    errs = []
    for ax, k in zip(axs, "xyz"):
        err = (column(c, k, n) - column(c, f"{k}_d", n)) * 100.0
        errs.append(err)
        ax.plot(t, err, lw=1.0)
        ax.set_ylabel(f"{k} - {k}_d [cm]")
        ax.grid(True, alpha=0.3)
    axs[3].plot(t, np.sqrt(sum(x * x for x in errs)), lw=1.0, color="C3")
    axs[3].set_ylabel("|p - p_d| [cm]")
    axs[3].grid(True, alpha=0.3)
    axs[3].set_xlabel("t [s]")
    save(fig, "position_error")

    # 2-D trajectory
    fig = Figure(figsize=(10, 5), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    x, y, z = (column(c, k, n) for k in "xyz")
    xd, yd, zd = (column(c, f"{k}_d", n) for k in "xyz")
    a1.plot(yd, xd, "--", lw=1.2, label="desired")
    a1.plot(y, x, lw=1.0, label="flown")
    a1.set_xlabel("y (east) [m]")
    a1.set_ylabel("x (north) [m]")
    a1.set_title("x-y plane", fontsize=9)
    a1.set_aspect("equal", adjustable="datalim")
    a2.plot(yd, -zd, "--", lw=1.2, label="desired")
    a2.plot(y, -z, lw=1.0, label="flown")
    a2.set_xlabel("y (east) [m]")
    a2.set_ylabel("altitude -z [m]")
    a2.set_title("y-z plane", fontsize=9)
    a2.set_aspect("equal", adjustable="datalim")
    for ax in (a1, a2):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    save(fig, "trajectory")

    # rotors
    fig = Figure(figsize=(8, 4.5), layout="constrained")
    ax = fig.subplots(1, 1)
    any_motor = False
    for i in range(1, 5):
        m = column(c, f"motor{i}", n)
        if np.isfinite(m).any():
            any_motor = True
        ax.plot(t, m * 100.0, lw=1.0, label=f"rotor {i}")
    sat = None
    mock = bool(r.meta.get("mock", True)) if r.meta else True
    if mock and r.config is not None:
        sat = r.config.mock.saturation
    elif not mock and isinstance(r.meta.get("airframe"), dict):
        sat = r.meta["airframe"].get("rotors", {}).get("saturation")
    if sat is not None:
        ax.axhline(sat * 100.0, color="k", ls="--", lw=1.0, label=f"saturation {sat * 100:g} %")
    if not any_motor:
        ax.text(0.5, 0.5, "no motor telemetry in this log", transform=ax.transAxes, ha="center")
    ax.set_ylabel("rotor thrust [% of T_max]")
    ax.set_xlabel("t [s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    save(fig, "rotors")
    return written


def unwrap_finite(a: np.ndarray) -> np.ndarray:
    """``np.unwrap`` of the finite samples of an angle (rad); NaN samples stay NaN and are skipped."""
    out = a.copy()
    ok = np.isfinite(a)
    if ok.any():
        out[ok] = np.unwrap(a[ok])
    return out
