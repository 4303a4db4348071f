"""A PX4 SITL flight judged against SIH's ground truth: :func:`truth_summary`.

With ``--px4-estimator mocap`` the run folder holds ``truth.csv`` (:mod:`offboard.sitl.mocap`:
SIH's true pose at ~100 Hz, PX4's clock) beside the client's ``timeseries.csv`` (what PX4
reported, i.e. EKF2's estimate, on the client's clock: vehicle time minus the first state's).
The offset between the two clocks is the runner's ``CLOCK`` event (events.log: "flight time 0
= vehicle time T s"); without it, the offset that best aligns the two position histories
(least squares over a grid, then refined: the estimate is within centimetres of the truth when
EKF2 fuses the motion capture, and the flights' steps make the optimum sharp).
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import numpy as np

__all__ = ["read_truth", "align_offset", "clock_offset", "truth_summary", "true_errors"]

_CLOCK_RE = re.compile(r"CLOCK flight time 0 = vehicle time ([-+0-9.eE]+) s")


def clock_offset(events_path) -> float | None:
    """The vehicle time (s) of the log's t = 0, from the runner's CLOCK event; None without it."""
    try:
        with open(events_path, encoding="utf-8", errors="replace") as f:
            for line in f:
                m = _CLOCK_RE.search(line)
                if m:
                    v = float(m.group(1))
                    return v if math.isfinite(v) else None
    except OSError:
        return None
    return None


def read_truth(path) -> dict[str, np.ndarray]:
    """``truth.csv`` as column arrays (``t`` in s, positions m, NED); rows with a non-finite
    or out-of-order time are dropped."""
    with open(path, newline="", encoding="ascii") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    head, data = rows[0], []
    for r in rows[1:]:
        try:
            data.append([float(v) for v in r])
        except ValueError:
            continue
    a = np.array([r for r in data if len(r) == len(head)], dtype=float).reshape(-1, len(head))
    if a.size:
        keep = np.isfinite(a).all(axis=1)
        a = a[keep]
        if len(a):
            keep = np.concatenate(([True], np.diff(a[:, 0]) > 0))
            a = a[keep]
    return {k: a[:, i] for i, k in enumerate(head)}


def align_offset(t_log: np.ndarray, p_log: np.ndarray, t_truth: np.ndarray, p_truth: np.ndarray) -> tuple[float, float]:
    """The offset ``d`` (s) with ``truth(t_log + d)`` closest to ``p_log`` in the least-squares
    sense, and that RMS distance (m). ``p_*`` are (n, 3) arrays."""
    lo, hi = t_truth[0] - t_log[0], t_truth[-1] - t_log[0]

    def rms(d: float) -> float:
        tt = t_log + d
        m = (tt >= t_truth[0]) & (tt <= t_truth[-1])
        if m.sum() < max(10, 0.5 * len(t_log)):
            return math.inf
        q = np.column_stack([np.interp(tt[m], t_truth, p_truth[:, i]) for i in range(3)])
        return float(np.sqrt(np.mean(np.sum((q - p_log[m]) ** 2, axis=1))))

    best = min(np.arange(lo, hi, 0.05), key=rms, default=lo)
    fine = np.arange(best - 0.06, best + 0.06, 0.002)
    best = min(fine, key=rms)
    return float(best), rms(float(best))


def truth_summary(run_dir) -> dict:
    """What the truth says of a flight: the clock offset, EKF2's estimate against the truth
    in flight (RMS, max, m) and the true error to the target at the end of the experiment
    (mean over its last 2 s, m), beside the estimated one. Empty dict without ``truth.csv``."""
    run_dir = Path(run_dir)
    tp, lp = run_dir / "truth.csv", run_dir / "timeseries.csv"
    if not tp.exists() or not lp.exists():
        return {}
    tr = read_truth(tp)
    if not tr or len(tr.get("t", ())) < 20:
        return {"truth_samples": 0 if not tr else int(len(tr.get("t", ())))}
    with open(lp, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))

    def col(rs, k):
        return np.array([float(r[k]) for r in rs], dtype=float)

    air = [r for r in rows if r.get("phase") not in ("PREFLIGHT", "ARMING", "DISARMED", "DONE")]
    if len(air) < 20:
        return {"truth_samples": int(len(tr["t"]))}
    t_log = col(air, "t")
    p_log = np.column_stack([col(air, k) for k in "xyz"])
    p_truth = np.column_stack([tr[k] for k in "xyz"])
    d = clock_offset(run_dir / "events.log")
    source = "CLOCK event"
    if d is None:
        d, _ = align_offset(t_log, p_log, tr["t"], p_truth)
        source = "least-squares alignment"
    q = np.column_stack([np.interp(t_log + d, tr["t"], p_truth[:, i]) for i in range(3)])
    diff = np.linalg.norm(q - p_log, axis=1)
    out = {"truth_samples": int(len(tr["t"])), "clock_offset_s": round(d, 3), "clock_offset_from": source,
           "estimate_vs_truth_rms_m": round(float(np.sqrt(np.mean(diff ** 2))), 4)}
    out["estimate_vs_truth_max_m"] = round(float(diff.max()), 4)
    exp = [i for i, r in enumerate(air) if r.get("phase") == "EXPERIMENT"]
    if exp:
        te = t_log[exp]
        last = [i for i in exp if t_log[i] >= te[-1] - 2.0]
        pd = np.column_stack([col([air[i] for i in last], k) for k in ("x_d", "y_d", "z_d")])
        if np.isfinite(pd).all():
            out["end_error_true_m"] = round(float(np.linalg.norm(q[last] - pd, axis=1).mean()), 4)
            out["end_error_estimated_m"] = round(float(np.linalg.norm(p_log[last] - pd, axis=1).mean()), 4)
    return out


def true_errors(run_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The experiment's error to the target, by SIH's truth and by PX4's estimate, sample by sample.

    Returns ``(t, err_true, err_est)``: ``t`` the experiment time (s, 0 at its first row of
    ``timeseries.csv``), ``err_true = |p_truth(t) - p_d(t)|`` with the truth interpolated on the
    vehicle clock (the CLOCK event, else :func:`align_offset`), ``err_est = |p - p_d|`` (m, PX4's
    estimate as the client flew it). Three empty arrays without ``truth.csv``, without experiment
    rows or with unreadable files (rows that do not parse are skipped).
    """
    empty = (np.zeros(0), np.zeros(0), np.zeros(0))
    run_dir = Path(run_dir)
    tp, lp = run_dir / "truth.csv", run_dir / "timeseries.csv"
    try:
        tr = read_truth(tp)
        with open(lp, newline="", encoding="utf-8", errors="replace") as f:
            rows = list(csv.DictReader(f))
    except (OSError, ValueError, csv.Error):
        return empty
    if not tr or any(k not in tr for k in "txyz") or len(tr["t"]) < 2:
        return empty
    keys = ("t", "x", "y", "z", "x_d", "y_d", "z_d")
    data = []
    for r in rows:
        if r.get("phase") != "EXPERIMENT":
            continue
        try:
            v = [float(r[k]) for k in keys]
        except (KeyError, TypeError, ValueError):
            continue
        if all(math.isfinite(x) for x in v):
            data.append(v)
    if len(data) < 2:
        return empty
    a = np.array(data)
    t_log, p_log, p_d = a[:, 0], a[:, 1:4], a[:, 4:7]
    p_truth = np.column_stack([tr[k] for k in "xyz"])
    d = clock_offset(run_dir / "events.log")
    if d is None:
        d, _ = align_offset(t_log, p_log, tr["t"], p_truth)
    q = np.column_stack([np.interp(t_log + d, tr["t"], p_truth[:, i]) for i in range(3)])
    return (t_log - t_log[0], np.linalg.norm(q - p_d, axis=1), np.linalg.norm(p_log - p_d, axis=1))
