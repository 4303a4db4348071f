"""The commanded torque between two log samples: the correction for a rate loop faster than the log.

In body-rate mode the torque is recomputed from the rotor outputs the autopilot reports
(ACTUATOR_OUTPUT_STATUS), one report per log sample (250 Hz), while the autopilot's rate loop
runs faster (the mock: every 1 ms physics step; PX4: at ``IMU_GYRO_RATEMAX``, 400 Hz by default,
SIH's loop 400 Hz). Over one log interval ``[t_k, t_k + dt)`` the plant is driven by several
outputs; the report is ONE of them. The rate setpoint changes only at ``t_k`` (it is the
offboard setpoint), so between the outputs of one interval only the feedback part of the law
moves, ``v = -C(s) w`` (``C`` the rate PID's P and D terms on the measured rate; the integrator
moves by ``K I e dt``, negligible). A report stamped ``delta`` after the interval's mean output
time therefore differs from the interval's mean torque by about ``delta dv/dt``::

    u_reported = u_mean + delta dv/dt = u_mean - delta s C(s) w

so the model fitted from the reported torque is ``G_id = G / (1 - delta s C G)``: for a first
order plant ``b / (s + p)`` and a P gain ``Kp``, the pole and the gain above it are scaled by
``1 / (1 - delta b Kp)`` and the DC gain is unchanged. On the mock (rate loop 1 kHz, the report
the last output of four, ``delta`` = 1.5 ms), measured in process (tests/test_ident_intersample.py):
the slow pole +4.5 % on 585.92/(s + 3.972) (``delta b Kp`` = 0.040), +3.5 % on the ANT-X's
450.71/(s + 2.648) (0.031); with the last output replaced by the interval's mean, or by this
correction, within 0.2 %. The correction :func:`intersample_correction` adds ``-delta dv/dt``
back, ``dv/dt`` from the measured rate through the autopilot's own law (its P, D, ``K`` and
derivative filter; the yaw torque low-pass ``MC_YAW_TQ_CUTOFF`` when on), so the model keeps
its structure (no extra poles). It needs the rate-loop gains in force during the flight and
the loop's period ``h``: ``delta = stamp - (t_k + (dt - h) / 2)`` per sample, the report's
vehicle time against the mean time of the interval's outputs.

Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["align_outputs", "feedback_torque", "intersample_correction", "report_offset"]


def feedback_torque(w: np.ndarray, dt: float, gains: dict, yaw_cutoff_hz: float = 0.0) -> np.ndarray:
    """The rate law's feedback part ``v = -K (P w + D dw_f)`` per axis, at the log's period: the P
    and D terms of the rate PID on the measured rate, Eq. (2.36) (PX4's form, as
    :class:`offboard.control.inner_loop.RatePID`; body rate in FRD, rad/s; torque normalized).

    Parameters
    ----------
    w : (N, 3) measured body rate, rad/s
    dt : float
        Sample period of ``w``, s.
    gains : dict
        ``Kp, Kd, N, k`` arrays over (roll, pitch, yaw)
        (:meth:`offboard.vehicles.airframe.Airframe.rate_gains`).
    yaw_cutoff_hz : float
        PX4's ``MC_YAW_TQ_CUTOFF`` (0: off): the yaw output's first-order low-pass.

    Returns
    -------
    (N, 3) normalized torque.
    """
    w = np.asarray(w, dtype=float)
    v = np.empty_like(w)
    for j in range(w.shape[1]):
        kp, kd, n, k = (float(np.asarray(gains[key])[j]) for key in ("Kp", "Kd", "N", "k"))
        x = w[:, j]
        out = kp * x
        if kd != 0.0:
            # PX4's derivative of the measured rate: a backward difference through a first-order
            # low-pass at N rad/s (exact pole; the mock's form differs only in the coefficients)
            dx = np.concatenate([[0.0], np.diff(x)]) / dt
            a = math.exp(-n * dt) if n > 0.0 and math.isfinite(n) else 0.0
            f = np.empty_like(dx)
            acc = 0.0
            for i in range(dx.size):
                acc = a * acc + (1.0 - a) * dx[i]
                f[i] = acc
            out = out + kd * f
        out = -k * out
        if j == 2 and yaw_cutoff_hz > 0.0:
            rc = 1.0 / (2.0 * math.pi * yaw_cutoff_hz)
            al = dt / (dt + rc)  # AlphaFilter::setCutoffFreq
            y = np.empty_like(out)
            acc = out[0]
            for i in range(out.size):
                acc = acc + al * (out[i] - acc)
                y[i] = acc
            out = y
        v[:, j] = out
    return v


def report_offset(dt: float, loop_dt: float, stamp_offset: np.ndarray | float | None = None) -> np.ndarray | float:
    """``delta``: the report's time after the mean time of the outputs in force over its interval, s.

    ``stamp_offset`` is the report's vehicle time minus the interval's start ``t_k`` (None: the
    report is taken as the last output of its interval, ``dt - loop_dt``). The outputs of the
    interval are computed at spacing ``loop_dt``, the first at ``t_k``: their mean time is
    ``t_k + (dt - loop_dt) / 2``.
    """
    if stamp_offset is None:
        stamp_offset = dt - loop_dt
    return np.asarray(stamp_offset, dtype=float) - 0.5 * (dt - loop_dt)


def intersample_correction(u: np.ndarray, w: np.ndarray, dt: float, gains: dict, loop_dt: float, *,
                           stamp_offset: np.ndarray | None = None, yaw_cutoff_hz: float = 0.0) -> np.ndarray:
    """The reported torque ``u`` (N, 3) corrected to the mean torque of each log interval.

    ``u_mean = u - delta dv/dt`` with ``v`` = :func:`feedback_torque` of the measured rate ``w``
    and ``delta`` = :func:`report_offset` (per sample when ``stamp_offset`` is given). A loop as
    fast as the log (``loop_dt >= dt``) and a report at ``t_k`` leave ``u`` as it is.
    """
    u = np.asarray(u, dtype=float)
    if not loop_dt > 0.0 or (loop_dt >= dt - 1e-12 and stamp_offset is None):
        return u.copy()
    delta = report_offset(dt, loop_dt, stamp_offset)
    v = feedback_torque(w, dt, gains, yaw_cutoff_hz)
    dv = np.gradient(v, dt, axis=0)
    d = np.asarray(delta, dtype=float)
    if d.ndim == 1:
        d = d[:, None]
    return u - d * dv


def align_outputs(t: np.ndarray, t_out: np.ndarray, out: np.ndarray, dt: float | None = None):
    """The reported outputs that stand for each sample interval, chosen by their own vehicle time.

    A log row holds the newest outputs the link had when its state arrived, which need not be
    those of the state's instant: the autopilot streams ACTUATOR_OUTPUT_STATUS and the attitude
    in no fixed order, and, stamped as PX4 stamps them, the outputs of a row's instant acted
    before it (the mock: the last output of the interval that ENDS at the row). By arrival the
    torque is one or two samples late, and by how much may change during a flight. Each output
    is stamped with the vehicle time it was computed at (``t_out``: the row's ``t`` minus the log's
    ``motors_age_ms``;
    ACTUATOR_OUTPUT_STATUS.time_usec, which genuine PX4 fills with ``actuator_outputs.timestamp``,
    published by the output module right after the allocator; the mock with the start of the
    physics step that applied them). The discrete model's input ``u_k`` is the torque held over
    ``[t_k, t_k + dt)``; it is taken as the output whose stamp is nearest the middle of that
    interval, among all the log's outputs (a row of another phase may carry it). On PX4 with its
    rate loop once per gyro sample that is the output computed from the rate at ``t_k``; on the
    mock (1 kHz loop, one report in four) the interval's last output, which
    :func:`intersample_correction` then corrects to the interval's mean. Good to about 1 ms of
    stamp error (PX4's ATTITUDE_QUATERNION time is whole milliseconds).

    Parameters
    ----------
    t : (N,) the sample times (the log rows' ``t``), s, the log's clock
    t_out : (N,) each row's outputs' vehicle time on the same clock (NaN: not stamped)
    out : (N, m) each row's outputs
    dt : float, optional
        Sample period (default the median step of ``t``).

    Returns
    -------
    (N, m) outputs and (N,) their stamps minus ``t`` (s); NaN for a sample with no stamped
    output within ``0.7 dt`` of its interval's middle (its output never reached the log).
    """
    t = np.asarray(t, dtype=float)
    out = np.asarray(out, dtype=float)
    t_out = np.asarray(t_out, dtype=float)
    ok = np.isfinite(t_out) & np.all(np.isfinite(out), axis=1)
    ts, vals = t_out[ok], out[ok]
    res = np.full(out.shape, np.nan)
    off = np.full(t.size, np.nan)
    if ts.size < 2 or t.size < 2:
        return res, off
    order = np.argsort(ts, kind="stable")
    ts, vals = ts[order], vals[order]
    keep = np.concatenate([np.diff(ts) > 0, [True]])  # one per stamp
    ts, vals = ts[keep], vals[keep]
    if dt is None:
        tf = t[np.isfinite(t)]
        dt = float(np.median(np.diff(tf)))
    mid = t + 0.5 * dt
    j = np.clip(np.searchsorted(ts, mid), 1, ts.size - 1)
    j = np.where(np.abs(ts[j - 1] - mid) <= np.abs(ts[j] - mid), j - 1, j)
    near = np.abs(ts[j] - mid) <= 0.7 * dt  # the mock's is 1 ms off, PX4's < dt / 2
    res[near] = vals[j[near]]
    off[near] = ts[j[near]] - t[near]
    return res, off
