"""Performance indices of chapter 6 from a flight's time series (pure: arrays in, numbers out).

- :func:`yaw_overshoot`: the yaw-step overshoot of Eq. (6.6),
  ``(psi_max - psi_hat) / psi_hat * 100`` %, with both ``psi_max`` and ``psi_hat`` measured
  from the yaw *before* the step, on the unwrapped yaw (a 135 deg step that overshoots past
  180 deg reads 166 deg, not -194 deg). Table 6.7.
- :func:`max_abs_error`: ``max |x_NED - x_d|`` in cm, Eq. (6.7) (the thesis's reference is
  ``x_d = 0``). Table 6.8.
- :func:`position_error_stats`: mean and RMS of the position error norm ``|p - p_d|`` in cm,
  Eq. (6.2). Tables 6.5-6.6 (the thesis calls it "angle norm error" but reports cm).
- :func:`rotor_saturation`: time with at least one rotor saturated and the largest number of
  rotors saturated at once (rotor thrust fraction ``>= saturation - eps``), the comparison of
  the propeller-thrust figures (6.33, 6.38, 6.43, 6.48).
- :func:`summarize`: all of them over the experiment phase of a flight, as ``summary.json``.

Columns are those of the log (DESIGN.md): ``t`` (s), ``x y z`` and ``x_d y_d z_d`` (NED m),
``yaw`` (measured, rad, wrapped), ``yaw_sp`` (the trajectory's yaw, rad), ``motor1..4``
(fraction of T_max), ``phase`` (runner state name).
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "EXPERIMENT_PHASE",
    "SATURATION_EPS",
    "experiment_mask",
    "yaw_overshoot",
    "max_abs_error",
    "position_error_stats",
    "rotor_saturation",
    "summarize",
]

#: Value of the ``phase`` column during the experiment (the runner's state name).
EXPERIMENT_PHASE = "EXPERIMENT"

#: A rotor counts as saturated when its thrust fraction is within this of the limit
#: (SERVO_OUTPUT_RAW is quantized to 1 us of a 1000 us range, i.e. 0.001).
SATURATION_EPS = 0.005


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def experiment_mask(phase: Sequence[str] | np.ndarray | None, n: int) -> np.ndarray:
    """Rows of the experiment phase (``phase == "EXPERIMENT"``, case-insensitive).

    Without a ``phase`` column (``None``) every one of the ``n`` rows belongs to it.
    """
    if phase is None:
        return np.ones(n, dtype=bool)
    ph = np.asarray(phase).astype(str)
    return np.char.upper(np.char.strip(ph)) == EXPERIMENT_PHASE


def yaw_overshoot(t: np.ndarray, yaw: np.ndarray, t_step: float, step: float,
                  yaw_sp_before: float | None = None, t_end: float | None = None) -> dict[str, float]:
    """Yaw-step overshoot, Eq. (6.6).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Time, s (any origin, increasing).
    yaw : ndarray, shape (N,)
        Measured yaw, rad, wrapped to (-pi, pi] as telemetry gives it (unwrapped here).
    t_step : float
        Time of the step, s (same origin as ``t``).
    step : float
        Commanded step, rad (``yaw_d`` after minus before, e.g. ``radians(135)``); its sign
        gives the direction.
    yaw_sp_before : float, optional
        The yaw setpoint before the step, rad. With it, the amplitude ``psi_hat`` counts from
        the measured yaw before the step to the setpoint after it (``step`` plus the offset
        wrapped to (-pi, pi]); without it ``psi_hat = step``.
    t_end : float, optional
        End of the response window (excluded), s (the next step; default: the end
        of the series).

    Returns
    -------
    dict
        ``overshoot_pct`` = ``(psi_max - psi_hat)/psi_hat * 100`` (negative if the response
        never reaches ``psi_hat``), ``psi_hat_deg``, ``psi_max_deg`` (both from the yaw before
        the step, signed as the step), ``t_peak`` (s after the step), ``yaw_before_deg``.
        NaN entries when no sample precedes the step or none follows it.
    """
    t = np.asarray(t, dtype=float)
    yaw = np.asarray(yaw, dtype=float)
    nan = {"overshoot_pct": math.nan, "psi_hat_deg": math.nan, "psi_max_deg": math.nan,
           "t_peak": math.nan, "yaw_before_deg": math.nan}
    if step == 0.0:
        raise ValueError("step must be non-zero")
    t_end = math.inf if t_end is None else t_end
    ok = np.isfinite(yaw) & np.isfinite(t)
    before = np.flatnonzero(ok & (t < t_step))
    after = ok & (t >= t_step) & (t < t_end)
    if before.size == 0 or not np.any(after):
        return nan
    i0 = int(before[-1])
    idx = np.concatenate(([i0], np.flatnonzero(after)))
    psi = np.unwrap(yaw[idx])
    psi0 = float(psi[0])
    psi_hat = float(step)
    if yaw_sp_before is not None:
        psi_hat += _wrap_pi(float(yaw_sp_before) - psi0)
    sgn = 1.0 if psi_hat > 0.0 else -1.0
    rel = sgn * (psi[1:] - psi0)
    k = int(np.argmax(rel))
    psi_max = float(rel[k])
    return {
        "overshoot_pct": (psi_max - abs(psi_hat)) / abs(psi_hat) * 100.0,
        "psi_hat_deg": math.degrees(psi_hat),
        "psi_max_deg": math.degrees(sgn * psi_max),
        "t_peak": float(t[idx[1 + k]] - t_step),
        "yaw_before_deg": math.degrees(_wrap_pi(psi0)),
    }


def max_abs_error(x: np.ndarray, x_d: np.ndarray) -> float:
    """``max |x - x_d| * 100``, cm (Eq. (6.7)); NaN rows are skipped, NaN if none is left."""
    e = np.abs(np.asarray(x, dtype=float) - np.asarray(x_d, dtype=float))
    e = e[np.isfinite(e)]
    return float(np.max(e) * 100.0) if e.size else math.nan


def position_error_stats(p: np.ndarray, p_d: np.ndarray) -> tuple[float, float]:
    """Mean and RMS of ``|p_i - p_d,i|`` over the samples, cm (Eq. (6.2)).

    Parameters
    ----------
    p, p_d : ndarray, shape (N, 3)
        Position and setpoint, NED m.

    Returns
    -------
    (mean, rms) : floats, cm; NaN without finite samples.
    """
    e = np.linalg.norm(np.asarray(p, dtype=float) - np.asarray(p_d, dtype=float), axis=1)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.nan, math.nan
    return float(np.mean(e) * 100.0), float(np.sqrt(np.mean(e * e)) * 100.0)


def rotor_saturation(t: np.ndarray, motors: np.ndarray, saturation: float,
                     eps: float = SATURATION_EPS) -> dict[str, float]:
    """Rotor saturation over a series.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Time, s.
    motors : ndarray, shape (N, 4)
        Rotor thrust, fraction of T_max (NaN: no motor telemetry).
    saturation : float
        Usable fraction of T_max (the limit), in (0, 1].
    eps : float
        A rotor is saturated when ``motor >= saturation - eps``.

    Returns
    -------
    dict
        ``time_s``: total time with at least one rotor saturated (each sample counts until the
        next one; the last one for the median period); ``fraction``: that time over the
        series' length; ``max_count``: largest number of rotors saturated in one sample;
        ``max_fraction_pct``: the largest rotor thrust seen, % of T_max. NaN entries when no
        motor sample is finite.
    """
    t = np.asarray(t, dtype=float)
    m = np.asarray(motors, dtype=float)
    finite = np.isfinite(m)
    if t.size == 0 or not finite.any():
        return {"time_s": math.nan, "fraction": math.nan, "max_count": math.nan,
                "max_fraction_pct": math.nan}
    sat = finite & (np.where(finite, m, -np.inf) >= saturation - eps)
    count = sat.sum(axis=1)
    if t.size > 1:
        dt = np.diff(t)
        dt = np.append(dt, np.median(dt))
    else:
        dt = np.zeros(1)
    any_sat = count >= 1
    total = float(np.sum(dt))
    time_s = float(np.sum(dt[any_sat]))
    return {
        "time_s": time_s,
        "fraction": time_s / total if total > 0.0 else math.nan,
        "max_count": int(np.max(count)),
        "max_fraction_pct": float(np.nanmax(m) * 100.0),
    }


def _col(columns: Mapping[str, Any], name: str) -> np.ndarray | None:
    v = columns.get(name)
    return None if v is None else np.asarray(v)


def summarize(columns: Mapping[str, Any], config=None, saturation: float | None = None) -> dict[str, Any]:
    """All indices over the experiment phase of a flight.

    Parameters
    ----------
    columns : mapping
        Column name -> 1-D array (a log's time series, see :mod:`offboard.flight.export`).
    config : FlightConfig, optional
        The flight as flown: gives the yaw steps (time after the experiment start and the
        commanded amplitude) and, for a circle, the spin-up excluded from the tracking
        statistics. Without it, yaw steps are found where ``yaw_sp`` jumps.
    saturation : float, optional
        Rotor limit for :func:`rotor_saturation` (default ``config.mock.saturation``, else 1).

    Returns
    -------
    dict
        JSON-serializable (NaN becomes None): ``experiment`` (start time, duration, rows),
        ``yaw_steps`` (one :func:`yaw_overshoot` dict per yaw step, with ``t``),
        ``yaw_overshoot_pct`` (the first yaw step), ``max_abs_x_cm`` / ``_y_cm`` / ``_z_cm``
        (6.7 per axis), ``pos_err_mean_cm`` and ``pos_err_rms_cm`` (6.2) over
        ``tracking_window`` (s after the experiment start), ``rotor_saturation_time_s``,
        ``rotor_saturation_fraction``, ``max_rotors_saturated``, ``max_rotor_thrust_pct``,
        ``saturation``.
    """
    t_all = np.asarray(columns["t"], dtype=float)
    n = t_all.size
    mask = experiment_mask(columns.get("phase"), n)
    out: dict[str, Any] = {}
    if config is not None:
        out["flight"] = {"name": config.flight.name, "law": config.control.law,
                         "feedforward": config.control.feedforward,
                         "trajectory": config.trajectory.kind}
    if not np.any(mask):
        out["experiment"] = {"t_start": None, "duration": 0.0, "rows": 0}
        out["error"] = "no rows of the experiment phase"
        return _jsonable(out)
    t = t_all[mask]
    t0 = float(t[0])
    # to the nanosecond: the same samples give the same times whatever the clock's offset
    # (a difference of two absolute times carries rounding that depends on them)
    te = np.round(t - t0, 9)
    out["experiment"] = {"t_start": t0, "duration": float(te[-1]), "rows": int(mask.sum())}

    def c(name: str) -> np.ndarray:
        v = _col(columns, name)
        return np.full(mask.sum(), np.nan) if v is None else np.asarray(v, dtype=float)[mask]

    # yaw steps
    steps: list[tuple[float, float, float]] = []  # (t after start, step rad, yaw before rad)
    if config is not None and config.trajectory.kind == "steps":
        prev = math.radians(config.trajectory.start_yaw_deg)
        for st in config.trajectory.steps:
            y = math.radians(st.yaw_deg)
            if y != prev:
                steps.append((st.t, y - prev, prev))
            prev = y
    elif config is None and "yaw_sp" in columns:
        ysp = c("yaw_sp")
        jumps = np.flatnonzero(np.abs(np.diff(ysp)) > math.radians(1.0))
        for j in jumps:
            steps.append((float(te[j + 1]), float(ysp[j + 1] - ysp[j]), float(ysp[j])))
    yaw = c("yaw")
    results = []
    for k, (ts, dy, before) in enumerate(steps):
        t_end = steps[k + 1][0] if k + 1 < len(steps) else None
        r = yaw_overshoot(te, yaw, ts, dy, yaw_sp_before=before, t_end=t_end)
        results.append({"t": ts, **r})
    out["yaw_steps"] = results
    out["yaw_overshoot_pct"] = results[0]["overshoot_pct"] if results else None

    # position errors (6.7) per axis and (6.2)
    for axis in "xyz":
        out[f"max_abs_{axis}_cm"] = max_abs_error(c(axis), c(f"{axis}_d"))
    w0 = 0.0
    if config is not None:  # the spin-up of a circle or a lemniscate
        w0 = float(config.trajectory.tracking_start)
    win = te >= w0 - 1e-9
    p = np.column_stack([c("x"), c("y"), c("z")])[win]
    p_d = np.column_stack([c("x_d"), c("y_d"), c("z_d")])[win]
    mean, rms = position_error_stats(p, p_d)
    out["pos_err_mean_cm"] = mean
    out["pos_err_rms_cm"] = rms
    out["tracking_window"] = [w0, float(te[-1])]

    # rotor saturation
    if saturation is None:
        saturation = config.mock.saturation if config is not None else 1.0
    motors = np.column_stack([c(f"motor{i}") for i in range(1, 5)])
    sat = rotor_saturation(te, motors, saturation)
    out["saturation"] = saturation
    out["rotor_saturation_time_s"] = sat["time_s"]
    out["rotor_saturation_fraction"] = sat["fraction"]
    out["max_rotors_saturated"] = sat["max_count"]
    out["max_rotor_thrust_pct"] = sat["max_fraction_pct"]
    return _jsonable(out)


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return None if not math.isfinite(f) else f
    if isinstance(v, np.integer):
        return int(v)
    return v
