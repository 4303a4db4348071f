"""``python -m offboard.sitl.side_by_side``: every shipped flight on the mock and on genuine PX4
SITL, both laws, and the generated part of ``docs/px4_sitl.md`` (issue 13).

What it does, for each shipped flight (``flights/*.toml`` that ``offboard fly`` flies; the
chapter 5 scenario ``rigidbody_spinup.toml`` is an ``offboard sim`` input, not a flight, and is
left out with that reason) and each law:

- flies it on the mock, ``offboard fly F --mock --lockstep --law L`` (deterministic), and on
  PX4 SITL, ``offboard fly F --px4-sitl DIR --px4-instance N --law L`` (real time), ``--jobs``
  PX4 instances at once (instance numbers ``--px4-instance-base``, +1, ...);
- reads each run folder's ``summary.json`` and ``timeseries.csv`` and renders one table per
  flight (:func:`flight_figures`, :func:`render_flight_table`): status, states flown (Hz), yaw
  overshoot (6.6), final position and yaw error, settling time, max ``|x|`` (6.7), max tilt,
  rotor saturation time and peak;
- the rigid-body comparison (:func:`rigid_body_flight`, :func:`compare_runs`): the mock set to
  SIH's rigid body (airframe ``sih_quadx``, PX4's integrator, no noise) and PX4 SITL with the
  same physical rate loop (:func:`offboard.sitl.px4.px4_unit_rate_params`), flown on the same
  flight; both runs time-aligned on the experiment's ``t = 0``, resampled on one grid, RMS and
  max difference per channel (position, attitude, body rate), and the same for two PX4 runs of
  the same flight (PX4's own run-to-run spread: what EKF2 on SIH's simulated sensors gives);
- rewrites the text between the markers of ``--out`` (default ``docs/px4_sitl.md``): the
  tables (:data:`TABLES_BEGIN` ... :data:`TABLES_END`, one section per flight, so a ``--flights``
  subset replaces only its own sections) and the rigid-body comparison (:data:`RIGID_BEGIN` ...
  :data:`RIGID_END`). Everything outside the markers (the hand-written list of differences)
  is kept as it is.

Without a PX4 SITL build (``--px4-sitl DIR``, default ``$PX4_SITL_DIR``) it refuses with one
line and flies nothing. The pure part (figures, alignment, resampling, RMS, rendering, marker
rewriting) has no I/O beyond reading a run folder and is tested in the normal tier
(``tests/test_side_by_side.py``).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import math
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from offboard.files.userfile import UserFileError, read_toml

__all__ = ["LAWS", "TABLES_BEGIN", "TABLES_END", "RIGID_BEGIN", "RIGID_END", "SETTLE_BAND_M", "CHANNELS",
           "shipped_flights", "flight_figures", "settling_time", "max_tilt_deg", "aligned_series", "resample",
           "compare_runs", "rigid_body_flight", "render_flight_table", "render_rigid", "replace_block",
           "merge_flight_sections", "main"]

REPO = Path(__file__).resolve().parents[2]
LAWS = ("hierarchical", "geodesic")
TABLES_BEGIN = ("<!-- BEGIN GENERATED side-by-side tables: `python -m offboard.sitl.side_by_side` rewrites "
                "the text up to END; edit outside -->")
TABLES_END = "<!-- END GENERATED side-by-side tables -->"
RIGID_BEGIN = ("<!-- BEGIN GENERATED rigid-body comparison: `python -m offboard.sitl.side_by_side` rewrites "
               "the text up to END; edit outside -->")
RIGID_END = "<!-- END GENERATED rigid-body comparison -->"
_SECTION_RE = re.compile(r"<!-- flight (\S+) -->\n(.*?)<!-- /flight \1 -->\n?", re.S)

#: position band of the settling time, m (the last entry into |p - p_d| <= band for good)
SETTLE_BAND_M = 0.10
#: the compared channels: name -> (unit, kind); kind "pos" m, "ang" deg (wrapped), "rate" deg/s
CHANNELS = {"x": ("m", "pos"), "y": ("m", "pos"), "z": ("m", "pos"),
            "roll": ("deg", "ang"), "pitch": ("deg", "ang"), "yaw": ("deg", "ang"),
            "p": ("deg/s", "rate"), "q": ("deg/s", "rate"), "r": ("deg/s", "rate")}
#: the rigid-body comparison's flight and the resampling step (s)
RIGID_FLIGHT = "yaw30"
RESAMPLE_DT = 0.01
#: PX4 filters the mock does not have, switched off for the rigid-body comparison: the gyro
#: low-pass (IMU_GYRO_CUTOFF, 40 Hz; LowPassFilter2p: 0 disables) and the yaw torque low-pass
#: (MC_YAW_TQ_CUTOFF, 2 Hz, MulticopterRateControl.cpp ``_output_lpf_yaw``; 0 disables)
RIGID_PX4_FILTERS_OFF = {"IMU_GYRO_CUTOFF": 0, "MC_YAW_TQ_CUTOFF": 0}
#: the mock's airframe equal to SIH's rigid body (ANT-X mapped)
SIH_AIRFRAME = REPO / "offboard" / "vehicles" / "airframes" / "sih_quadx.toml"


class SideBySideError(Exception):
    """Bad input of the command: one line naming the option or file and the reason."""


# ============================================================================= pure part
def shipped_flights(folder=None) -> tuple[list[Path], dict[str, str]]:
    """The shipped flight files ``offboard fly`` flies, and those left out with the reason.

    A file whose top level has no ``[flight]`` table (the chapter 5 scenario of ``offboard
    sim``: ``[run]``, ``[body]``, ...) is not a flight; one with an ``[excitation]`` table is
    an identification flight (``offboard identify``'s input), not a tracking experiment."""
    folder = Path(folder) if folder is not None else REPO / "flights"
    flights, skipped = [], {}
    for p in sorted(folder.glob("*.toml")):
        try:
            data = read_toml(p, "flight")  # the one reader of the project's files
        except UserFileError as exc:
            skipped[p.stem] = f"not readable as TOML ({exc})"
            continue
        if not isinstance(data.get("flight"), dict):
            skipped[p.stem] = ("a chapter 5 scenario for `offboard sim` (an ideal rigid body in-process, no "
                               "autopilot), not a flight: `offboard fly` refuses it")
            continue
        if isinstance(data.get("excitation"), dict):
            skipped[p.stem] = ("an identification flight (an [excitation] on the rate setpoint, for `offboard "
                               "identify`), not a tracking experiment")
            continue
        flights.append(p)
    return flights, skipped


def _wrap_deg(a):
    return (np.asarray(a, dtype=float) + 180.0) % 360.0 - 180.0


def max_tilt_deg(roll, pitch) -> float:
    """Largest tilt ``acos(cos(roll) cos(pitch))`` (the angle of the body z axis from the
    vertical: ``R_33 = cos(roll) cos(pitch)`` for ZYX Euler angles), deg; NaN for no samples."""
    roll, pitch = np.asarray(roll, dtype=float), np.asarray(pitch, dtype=float)
    c = np.cos(roll) * np.cos(pitch)
    c = c[np.isfinite(c)]
    if c.size == 0:
        return math.nan
    return float(np.degrees(np.arccos(np.clip(c.min(), -1.0, 1.0))))


def settling_time(t, err, band: float = SETTLE_BAND_M) -> float | None:
    """Time (the ``t`` axis, s) from which ``err <= band`` holds to the last sample: the first
    sample after the last one outside the band; ``t[0]`` if never outside, None if the last
    sample is outside (not settled). NaN errors count as outside."""
    t, err = np.asarray(t, dtype=float), np.asarray(err, dtype=float)
    if t.size == 0:
        return None
    outside = ~(err <= band)
    if not outside.any():
        return float(t[0])
    last = int(np.flatnonzero(outside)[-1])
    if last == t.size - 1:
        return None
    return float(t[last + 1])


def _experiment(run):
    """(mask of the experiment rows, t_start) of a :class:`offboard.flight.export.Run`."""
    from offboard.flight.metrics import experiment_mask

    t = run.columns["t"]
    mask = experiment_mask(run.columns.get("phase"), t.size) if "phase" in run.columns else np.ones(t.size, bool)
    t_start = None
    if mask.any():
        t_start = float(t[np.argmax(mask)])
    s = (run.summary or {}).get("experiment") or {}
    if isinstance(s.get("t_start"), (int, float)) and math.isfinite(s["t_start"]):
        t_start = float(s["t_start"])
    return mask, t_start


def flight_figures(run_dir) -> dict:
    """The figures of one run folder that the side-by-side tables show.

    From ``summary.json``: ``status``, ``rate_hz`` (states flown), ``yaw_overshoot_pct``,
    ``max_abs_x_cm``, ``pos_err_rms_cm``, ``sat_s`` (rotor saturation time), ``peak_pct``
    (largest rotor thrust, % of T_max), ``truth_end_err_cm`` (PX4 SITL with the motion capture:
    the end error by SIH's truth, ``mocap.end_error_true_m``). From the experiment rows of ``timeseries.csv``:
    ``final_pos_err_cm`` (``|p - p_d|`` at the last row), ``final_yaw_err_deg`` (``yaw -
    yaw_sp`` there, wrapped), ``settling_s`` (:func:`settling_time` of ``|p - p_d|`` in
    :data:`SETTLE_BAND_M`, s after the experiment's t = 0; None: not settled), ``max_tilt_deg``.
    A missing figure is None; ``error`` says why a folder could not be read."""
    from offboard.flight.export import RunError, read_run

    out = {k: None for k in ("status", "rate_hz", "yaw_overshoot_pct", "max_abs_x_cm", "pos_err_rms_cm",
                             "sat_s", "peak_pct", "final_pos_err_cm", "final_yaw_err_deg", "settling_s",
                             "max_tilt_deg", "duration_s", "truth_end_err_cm", "error")}
    try:
        run = read_run(run_dir, load_config=False)
    except RunError as exc:
        out["error"] = str(exc)
        return out
    s = run.summary or {}

    def num(key):
        v = s.get(key)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None

    out["status"] = s.get("status") if isinstance(s.get("status"), str) else None
    out["rate_hz"] = num("state_rate_hz_flown")
    out["yaw_overshoot_pct"] = num("yaw_overshoot_pct")
    out["max_abs_x_cm"] = num("max_abs_x_cm")
    out["pos_err_rms_cm"] = num("pos_err_rms_cm")
    out["sat_s"] = num("rotor_saturation_time_s")
    out["peak_pct"] = num("max_rotor_thrust_pct")
    mc = s.get("mocap") if isinstance(s.get("mocap"), dict) else {}
    v = mc.get("end_error_true_m")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
        out["truth_end_err_cm"] = 100.0 * float(v)  # PX4 SITL with the motion capture: SIH's truth
    c = run.columns
    need = ("t", "x", "y", "z", "x_d", "y_d", "z_d")
    if not all(k in c for k in need):
        out["error"] = f"{run.path}: timeseries.csv lacks {[k for k in need if k not in c]}"
        return out
    mask, t0 = _experiment(run)
    if not mask.any() or t0 is None:
        out["error"] = f"{run.path}: no experiment rows"
        return out
    t = c["t"][mask] - t0
    e = np.sqrt(sum((c[a][mask] - c[a + "_d"][mask]) ** 2 for a in "xyz"))
    out["final_pos_err_cm"] = float(100.0 * e[-1]) if np.isfinite(e[-1]) else None
    if "yaw" in c and "yaw_sp" in c:
        ye = _wrap_deg(np.degrees(c["yaw"][mask][-1] - c["yaw_sp"][mask][-1]))
        out["final_yaw_err_deg"] = float(ye) if np.isfinite(ye) else None
    out["settling_s"] = settling_time(t, e)
    if "roll" in c and "pitch" in c:
        mt = max_tilt_deg(c["roll"][mask], c["pitch"][mask])
        out["max_tilt_deg"] = None if math.isnan(mt) else mt
    out["duration_s"] = float(t[-1])
    return out


def aligned_series(run_dir) -> dict:
    """A run's experiment rows on its own time axis ``t`` (s from the experiment's t = 0, the
    first EXPERIMENT row or ``summary.json``'s ``experiment.t_start``), with the channels of
    :data:`CHANNELS` in their units (m; deg unwrapped; deg/s) and ``quat`` (N, 4) (w, x, y, z)
    with consecutive samples in one hemisphere. Raises :class:`SideBySideError` (one line)."""
    from offboard.flight.export import RunError, read_run

    try:
        run = read_run(run_dir, load_config=False)
    except RunError as exc:
        raise SideBySideError(str(exc)) from None
    c = run.columns
    need = ["t", "x", "y", "z", "roll", "pitch", "yaw", "p", "q", "r"]
    miss = [k for k in need if k not in c]
    if miss:
        raise SideBySideError(f"{run.path}/timeseries.csv: no column {miss[0]} (not a flight log)")
    mask, t0 = _experiment(run)
    if t0 is None or not mask.any():
        raise SideBySideError(f"{run.path}/timeseries.csv: no EXPERIMENT rows (the flight did not reach t = 0)")
    t = c["t"][mask] - t0
    keep = np.isfinite(t)
    keep[1:] &= np.diff(t) > 0.0  # a strictly increasing axis (a repeated time row is dropped)
    out = {"t": t[keep]}
    for name, (_, kind) in CHANNELS.items():
        v = np.asarray(c[name][mask], dtype=float)[keep]
        if kind == "ang":
            v = np.degrees(np.unwrap(v))
        elif kind == "rate":
            v = np.degrees(v)
        out[name] = v
    if all(k in c for k in ("qw", "qx", "qy", "qz")):
        q = np.stack([c[k][mask] for k in ("qw", "qx", "qy", "qz")], axis=1)[keep]
        for i in range(1, len(q)):
            if float(np.dot(q[i], q[i - 1])) < 0.0:
                q[i] = -q[i]
        out["quat"] = q
    return out


def resample(t, y, grid):
    """Linear interpolation of the samples ``(t, y)`` (``t`` increasing) at ``grid``; NaN
    outside ``[t[0], t[-1]]`` (no extrapolation). ``y`` may be (N,) or (N, k)."""
    t, y, grid = np.asarray(t, float), np.asarray(y, float), np.asarray(grid, float)
    if y.ndim == 1:
        out = np.interp(grid, t, y)
        out[(grid < t[0]) | (grid > t[-1])] = np.nan
        return out
    return np.stack([resample(t, y[:, k], grid) for k in range(y.shape[1])], axis=1)


def _stats(d) -> dict:
    d = np.asarray(d, float)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"rms": None, "max": None}
    return {"rms": float(np.sqrt(np.mean(d * d))), "max": float(np.max(np.abs(d)))}


def compare_runs(run_a, run_b, dt: float = RESAMPLE_DT, t_end: float | None = None) -> dict:
    """Trajectories of two run folders, time-aligned on the experiment's t = 0 and compared.

    Both are resampled (:func:`resample`) on ``0, dt, 2 dt, ...`` up to the shorter experiment
    (or ``t_end``); per channel of :data:`CHANNELS` the difference ``b - a`` (angles wrapped to
    +-180 deg) gives ``rms`` and ``max`` (of ``|b - a|``), plus ``att`` (deg): the angle of the
    relative rotation ``q_a^-1 q_b`` from the quaternions, and ``pos`` (m): ``|p_b - p_a|``.

    Returns
    -------
    dict
        ``{"channels": {name: {"unit", "rms", "max"}}, "t_end": s, "samples": n, "dt": dt}``.
    """
    a, b = aligned_series(run_a), aligned_series(run_b)
    end = min(a["t"][-1], b["t"][-1])
    if t_end is not None:
        end = min(end, float(t_end))
    if not end > 0.0:
        raise SideBySideError(f"{run_a} / {run_b}: no common experiment time to compare")
    n = int(math.floor(end / dt + 1e-9)) + 1
    grid = np.arange(n) * dt
    ch: dict = {}
    for name, (unit, kind) in CHANNELS.items():
        d = resample(b["t"], b[name], grid) - resample(a["t"], a[name], grid)
        if kind == "ang":
            d = _wrap_deg(d)
        ch[name] = {"unit": unit, **_stats(d)}
    pa = np.stack([resample(a["t"], a[k], grid) for k in "xyz"], axis=1)
    pb = np.stack([resample(b["t"], b[k], grid) for k in "xyz"], axis=1)
    ch["pos"] = {"unit": "m", **_stats(np.linalg.norm(pb - pa, axis=1))}
    if "quat" in a and "quat" in b:
        qa, qb = resample(a["t"], a["quat"], grid), resample(b["t"], b["quat"], grid)
        qa /= np.linalg.norm(qa, axis=1, keepdims=True)
        qb /= np.linalg.norm(qb, axis=1, keepdims=True)
        dot = np.clip(np.abs(np.sum(qa * qb, axis=1)), 0.0, 1.0)
        ch["att"] = {"unit": "deg", **_stats(np.degrees(2.0 * np.arccos(dot)))}
    return {"channels": ch, "t_end": float(grid[-1]), "samples": n, "dt": dt}


def rigid_body_flight(flight_path, out_path) -> Path:
    """A copy of the flight file with the mock set to SIH's rigid body: airframe ``sih_quadx``
    (``offboard/vehicles/airframes/sih_quadx.toml``), PX4's integrator, noise off, saturation
    1, lockstep on (the mock side), name ``<name>_sih``. Returns ``out_path``."""
    from offboard.flight.config import to_toml

    data = read_toml(flight_path, "flight")
    data["flight"]["airframe"] = str(SIH_AIRFRAME)
    data["flight"]["name"] = (str(data["flight"].get("name", Path(flight_path).stem)) + "_sih")[:64]
    mock = dict(data.get("mock") or {})
    mock.update({"integrator": "px4", "noise": False, "saturation": 1.0, "lockstep": True})
    data["mock"] = mock
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(f"# {Path(flight_path).name} with the mock set to SIH's rigid body "
                        "(python -m offboard.sitl.side_by_side)\n\n" + to_toml(data), encoding="utf-8")
    return out_path


# ----------------------------------------------------------------------------- rendering
def _f(v, fmt: str, none: str = "-") -> str:
    return none if v is None else format(v, fmt)


def render_flight_table(name: str, runs: dict, stamp: str) -> str:
    """One flight's section (between its ``<!-- flight NAME -->`` markers).

    ``runs``: ``(vehicle, law) -> figures`` (:func:`flight_figures`), vehicle "mock" / "PX4 SITL"."""
    lines = [f"<!-- flight {name} -->", f"#### {name}", "", stamp, "",
             "| vehicle | law | status | states Hz | yaw overshoot % | final pos. err cm | truth: end err cm "
             f"| final yaw err deg | settled (<= {100 * SETTLE_BAND_M:g} cm) s | max \\|x\\| cm | max tilt deg "
             "| rotor sat. s | peak rotor % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (vehicle, law), f in runs.items():
        if f.get("error") and f.get("status") is None:
            status = "no run folder: " + " ".join(str(f["error"]).split())[:200]
        else:
            status = f.get("status") or "?"
        settled = _f(f.get("settling_s"), ".2f", "not settled" if f.get("final_pos_err_cm") is not None else "-")
        lines.append(f"| {vehicle} | {law} | {status.replace('|', '/')} | {_f(f.get('rate_hz'), '.0f')} "
                     f"| {_f(f.get('yaw_overshoot_pct'), '.1f')} | {_f(f.get('final_pos_err_cm'), '.1f')} "
                     f"| {_f(f.get('truth_end_err_cm'), '.1f')} | {_f(f.get('final_yaw_err_deg'), '.2f')} | {settled} "
                     f"| {_f(f.get('max_abs_x_cm'), '.1f')} "
                     f"| {_f(f.get('max_tilt_deg'), '.1f')} | {_f(f.get('sat_s'), '.2f')} "
                     f"| {_f(f.get('peak_pct'), '.0f')} |")
    lines.append(f"<!-- /flight {name} -->")
    return "\n".join(lines) + "\n"


def merge_flight_sections(old_inner: str, new_sections: dict, order: list[str] | None = None) -> str:
    """The flight sections of the generated block: those of ``old_inner`` kept, those in
    ``new_sections`` (name -> text from :func:`render_flight_table`) replaced or added; in
    ``order`` (names) where given, then the old order, then the new ones."""
    old = {m.group(1): m.group(0) for m in _SECTION_RE.finditer(old_inner or "")}
    names = list(order or [])
    for n in list(old) + list(new_sections):
        if n not in names:
            names.append(n)
    parts = []
    for n in names:
        txt = new_sections.get(n) or old.get(n)
        if txt:
            parts.append(txt if txt.endswith("\n") else txt + "\n")
    return "\n".join(parts)


def replace_block(text: str, begin: str, end: str, inner: str) -> str:
    """``text`` with what lies between the ``begin`` and ``end`` marker lines replaced by
    ``inner`` (the markers kept); without the markers the block is appended at the end.
    Raises :class:`SideBySideError` if only one marker, or END before BEGIN, is found."""
    i, j = text.find(begin), text.find(end)
    body = begin + "\n" + inner.rstrip("\n") + "\n" + end
    if i < 0 and j < 0:
        return text.rstrip("\n") + "\n\n" + body + "\n"
    if i < 0 or j < 0 or j < i:
        raise SideBySideError(f"the markers {begin[:40]!r}... / {end!r} are incomplete or out of order")
    return text[:i] + body + text[j + len(end):]


def block_inner(text: str, begin: str, end: str) -> str:
    """What lies between the markers ('' without them)."""
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < i:
        return ""
    return text[i + len(begin):j].strip("\n")


def render_rigid(result: dict) -> str:
    """The rigid-body comparison's generated text: the flights and the per-channel table."""
    ch_names = ["x", "y", "z", "pos", "roll", "pitch", "yaw", "att", "p", "q", "r"]
    lines = [result["stamp"], ""]
    lines += [f"- {line}" for line in result["setup"]]
    lines += ["", "| channel | unit | " + " | ".join(f"{lbl} RMS | {lbl} max" for lbl in result["pair_labels"])
              + " | tolerance RMS / max |",
              "|---|---|" + "---|---|" * len(result["pair_labels"]) + "---|"]
    for n in ch_names:
        cells = []
        unit = "-"
        for cmp in result["pairs"]:
            c = (cmp or {}).get("channels", {}).get(n)
            if c is None:
                cells += ["-", "-"]
                continue
            unit = c["unit"]
            fmt = ".3f" if unit == "m" else ".2f"
            cells += [_f(c["rms"], fmt), _f(c["max"], fmt)]
        tol = result.get("tolerance", {}).get(n)
        tol_txt = "-" if tol is None else f"{tol[0]:g} / {tol[1]:g}"
        lines.append(f"| {n} | {unit} | " + " | ".join(cells) + f" | {tol_txt} |")
    if result.get("verdict"):
        lines += ["", result["verdict"]]
    return "\n".join(lines) + "\n"


#: the tolerance stated for the mock (set to SIH's rigid body) vs PX4 SITL on yaw30: channel ->
#: (RMS, max) of the difference over the experiment (docs/px4_sitl.md, "The same rigid body":
#: the measured values and what dominates them; position: EKF2's estimate on SIH's sensors,
#: attitude and rate maxima: the saturated transient of the y step, where the mock clips each
#: rotor and PX4's allocator desaturates)
TOLERANCE = {"pos": (0.50, 0.90), "z": (0.20, 0.40), "att": (7.0, 25.0), "yaw": (4.0, 20.0),
             "p": (35.0, 170.0), "q": (35.0, 170.0), "r": (15.0, 80.0)}


def within_tolerance(cmp: dict, tol: dict | None = None) -> list[str]:
    """Channels of a :func:`compare_runs` result outside ``tol`` (default :data:`TOLERANCE`:
    channel -> (RMS bound, max bound)), one line each (empty: within)."""
    tol = TOLERANCE if tol is None else tol
    out = []
    for n, (lim_rms, lim_max) in tol.items():
        c = cmp["channels"].get(n)
        if c is None or c["max"] is None:
            out.append(f"{n}: no data")
            continue
        if c["rms"] > lim_rms:
            out.append(f"{n}: RMS difference {c['rms']:.3g} {c['unit']} > {lim_rms:g}")
        if c["max"] > lim_max:
            out.append(f"{n}: max |difference| {c['max']:.3g} {c['unit']} > {lim_max:g}")
    return out


# ============================================================================= flying
def _git_stamp() -> str:
    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True, timeout=20).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    h = git("rev-parse", "--short=10", "HEAD") or "unknown"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return h + (" (+ uncommitted changes)" if dirty else "")


def _px4_stamp(run_dirs) -> str:
    import json

    for d in run_dirs:
        try:
            v = json.loads((Path(d) / "meta.json").read_text(encoding="utf-8")).get("vehicle") or {}
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(v, dict) and v.get("vehicle", "").startswith("PX4"):
            gh = (v.get("git_hash") or v.get("vehicle_git_hash_prefix") or "?")[:10]
            return f"PX4 {v.get('version') or '?'} (git {gh}{', ' + v['git_branch'] if v.get('git_branch') else ''})"
    return "PX4 (no PX4 run folder)"


def _fly(argv: list[str], logs: Path, timeout: float) -> tuple[int, Path | None, str]:
    """``offboard fly ARGV --logs LOGS`` as a child; (exit code, run folder or None, stderr tail).
    On timeout: SIGTERM (it lands, PX4 stops), SIGKILL 60 s later."""
    cmd = [sys.executable, "-m", "offboard", "fly", *argv, "--logs", str(logs)]
    logs.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGTERM)
        try:
            out, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        err = (err or "") + f"\nside_by_side: timed out after {timeout:g} s"
    run = None
    lines = [ln.strip() for ln in (out or "").splitlines() if ln.strip()]
    if lines and Path(lines[-1]).is_dir():
        run = Path(lines[-1])
        if not run.is_absolute():
            run = REPO / run
    return p.returncode, run, _reason(err or "")


def _reason(stderr: str) -> str:
    """The lines of a flight's stderr that say why (``error`` lines first, warnings last), on one
    line: what a table row shows for a flight that left no run folder."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error" in ln.lower() or "timed out" in ln]
    return " | ".join((errors or lines)[-3:])


class _Runner:
    """Runs the flights: the mock ones one after the other, then the PX4 ones on ``jobs``
    workers, each owning one PX4 instance number."""

    def __init__(self, args, px4_dir: Path, runs_dir: Path):
        self.args, self.px4_dir, self.runs_dir = args, px4_dir, runs_dir
        self.lock = threading.Lock()

    def log(self, msg: str) -> None:
        with self.lock:
            print(f"side_by_side: {msg}", file=sys.stderr, flush=True)

    def mock(self, flight: Path, law: str, group: str, extra=()) -> dict:
        argv = [str(flight), "--mock", "--lockstep", "--law", law, *extra]
        t0 = time.monotonic()
        rc, run, tail = _fly(argv, self.runs_dir / group, self.args.timeout)
        self.log(f"mock {flight.stem} {law}: exit {rc} in {time.monotonic() - t0:.0f} s -> {run}")
        return {"rc": rc, "run": run, "stderr": tail}

    def px4_many(self, jobs: list[tuple]) -> list[dict]:
        """``jobs``: (flight, law, group, extra argv); results in the same order."""
        insts: queue.Queue = queue.Queue()
        for k in range(self.args.jobs):
            insts.put(self.args.px4_instance_base + k)
        results: list = [None] * len(jobs)
        todo: queue.Queue = queue.Queue()
        for i, j in enumerate(jobs):
            todo.put((i, j))

        def worker():
            while True:
                try:
                    i, (flight, law, group, extra) = todo.get_nowait()
                except queue.Empty:
                    return
                n = insts.get()
                try:
                    argv = [str(flight), "--px4-sitl", str(self.px4_dir), "--px4-instance", str(n), "--law", law,
                            *extra]
                    t0 = time.monotonic()
                    rc, run, tail = _fly(argv, self.runs_dir / group, self.args.timeout)
                    self.log(f"PX4 #{n} {flight.stem} {law}: exit {rc} in {time.monotonic() - t0:.0f} s -> {run}"
                             + (f" ({tail})" if rc not in (0, 1) else ""))
                    results[i] = {"rc": rc, "run": run, "stderr": tail, "instance": n}
                finally:
                    insts.put(n)

        threads = [threading.Thread(target=worker, daemon=True) for _ in range(self.args.jobs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return results


def _figures(res: dict) -> dict:
    if res.get("run") is None:
        f = {k: None for k in ("status", "rate_hz")}
        f["error"] = f"exit {res.get('rc')}: {res.get('stderr') or 'no output'}"
        return f
    return flight_figures(res["run"])


def _parse_args(argv):
    ap = argparse.ArgumentParser(
        prog="python -m offboard.sitl.side_by_side",
        description="Fly every shipped flight on the mock (--lockstep) and on genuine PX4 SITL with each law, "
                    "compare the mock set to SIH's rigid body with PX4 SITL, and rewrite the generated parts of "
                    "docs/px4_sitl.md (between its markers; the rest is kept).")
    ap.add_argument("--px4-sitl", metavar="DIR", default=os.environ.get("PX4_SITL_DIR"),
                    help="PX4 SITL build folder (build/px4_sitl_default); default $PX4_SITL_DIR")
    ap.add_argument("--flights", metavar="A,B", help="subset of the shipped flights by name (default: all)")
    ap.add_argument("--laws", metavar="L,L", default=",".join(LAWS), help="laws (default: hierarchical,geodesic)")
    ap.add_argument("--transports", metavar="T,T", default="pymavlink",
                    help="client transports flown (default pymavlink; pymavlink,mavsdk for both)")
    ap.add_argument("--jobs", type=int, default=1, metavar="N", help="PX4 instances flying at once (default 1)")
    ap.add_argument("--px4-instance-base", type=int, default=0, metavar="N",
                    help="first PX4 instance number (the jobs use N, N+1, ...)")
    ap.add_argument("--out", metavar="FILE", default=str(REPO / "docs" / "px4_sitl.md"),
                    help="the document whose generated parts are rewritten (default docs/px4_sitl.md)")
    ap.add_argument("--runs-dir", metavar="DIR", help="parent of the run folders (default logs/side_by_side-<UTC>)")
    ap.add_argument("--rigid-flight", metavar="NAME", default=RIGID_FLIGHT,
                    help=f"flight of the rigid-body comparison (default {RIGID_FLIGHT}); 'none' skips it")
    ap.add_argument("--rigid-px4-runs", type=int, default=2, metavar="N",
                    help="PX4 flights of the rigid-body comparison (default 2: the second gives PX4's own "
                         "run-to-run spread)")
    ap.add_argument("--no-tables", action="store_true", help="only the rigid-body comparison")
    ap.add_argument("--timeout", type=float, default=900.0, metavar="S", help="wall seconds per flight (default 900)")
    return ap.parse_args(argv)


def _check_args(args) -> tuple[Path, list[Path], list[str], Path]:
    from offboard.sitl.px4 import PX4SITLError, validate_build_dir

    if not args.px4_sitl:
        raise SideBySideError("no PX4 SITL build: give --px4-sitl DIR (PX4-Autopilot/build/px4_sitl_default) "
                              "or set PX4_SITL_DIR; nothing flown")
    try:
        px4_dir = validate_build_dir(args.px4_sitl)
    except PX4SITLError as exc:
        raise SideBySideError(f"{exc}; nothing flown") from None
    flights, _ = shipped_flights()
    by_name = {p.stem: p for p in flights}
    if args.flights:
        names = [s.strip() for s in args.flights.split(",") if s.strip()]
        bad = [n for n in names if n not in by_name]
        if bad:
            raise SideBySideError(f"--flights {bad[0]}: not a shipped flight (one of {', '.join(sorted(by_name))})")
        flights = [by_name[n] for n in names]
    laws = [s.strip() for s in args.laws.split(",") if s.strip()]
    bad = [law for law in laws if law not in LAWS]
    if bad or not laws:
        raise SideBySideError(f"--laws {args.laws}: each must be one of {', '.join(LAWS)}")
    args.transport_list = [t.strip() for t in args.transports.split(",") if t.strip()]
    if not args.transport_list or any(t not in ("pymavlink", "mavsdk") for t in args.transport_list):
        raise SideBySideError(f"--transports {args.transports}: each must be pymavlink or mavsdk")
    if not 1 <= args.jobs <= 8:
        raise SideBySideError(f"--jobs {args.jobs}: expected 1-8 PX4 instances at once")
    if not 0 <= args.px4_instance_base <= 99 - (args.jobs - 1):
        raise SideBySideError(f"--px4-instance-base {args.px4_instance_base}: instances "
                              f"{args.px4_instance_base}..{args.px4_instance_base + args.jobs - 1} must be in 0-99")
    if args.rigid_flight != "none" and args.rigid_flight not in by_name:
        raise SideBySideError(f"--rigid-flight {args.rigid_flight}: not a shipped flight")
    if not 1 <= args.rigid_px4_runs <= 4:
        raise SideBySideError(f"--rigid-px4-runs {args.rigid_px4_runs}: expected 1-4")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise SideBySideError(f"--timeout {args.timeout}: expected seconds > 0")
    out = Path(args.out)
    if out.exists() and not out.is_file():
        raise SideBySideError(f"--out {out}: not a regular file")
    if not out.parent.is_dir():
        raise SideBySideError(f"--out {out}: no folder {out.parent}")
    if out.exists():
        try:
            text = out.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise SideBySideError(f"--out {out}: cannot be read ({exc})") from None
        for b, e in ((TABLES_BEGIN, TABLES_END), (RIGID_BEGIN, RIGID_END)):
            replace_block(text, b, e, "")  # refuses broken markers before anything flies
    return px4_dir, flights, laws, out


def _rigid(runner: _Runner, flight: Path, px4_dir: Path) -> dict:
    """Fly the rigid-body comparison: the mock on ``sih_quadx`` and PX4 SITL twice, same loop."""
    from offboard.sitl.px4 import px4_unit_rate_params
    from offboard.vehicles.airframe import load_airframe

    f_sih = rigid_body_flight(flight, runner.runs_dir / "rigid" / f"{flight.stem}_sih.toml")
    af = load_airframe(SIH_AIRFRAME)
    scaled = px4_unit_rate_params(af)
    scaled.update(RIGID_PX4_FILTERS_OFF)
    extra = [a for k, v in sorted(scaled.items()) for a in ("--px4-param", f"{k}={v:.6g}")]
    law = "hierarchical"
    mock = runner.mock(f_sih, law, "rigid-mock", ["--integrator", "px4"])
    px4 = runner.px4_many([(f_sih, law, "rigid-px4", extra)] * runner.args.rigid_px4_runs)
    pairs, labels = [], []
    todo = [(f"mock vs PX4 #{k + 1}", mock, r) for k, r in enumerate(px4)]
    todo += [(f"PX4 #1 vs PX4 #{k + 1}", px4[0], r) for k, r in enumerate(px4) if k > 0]
    for lbl, a, b in todo:
        labels.append(lbl)
        try:
            if a.get("run") is None or b.get("run") is None:
                raise SideBySideError("a flight left no run folder")
            pairs.append(compare_runs(a["run"], b["run"]))
        except SideBySideError as exc:
            runner.log(f"rigid-body comparison {lbl}: {exc}")
            pairs.append(None)
    figs = {("mock", law): _figures(mock)}
    for k, r in enumerate(px4):
        figs[(f"PX4 SITL #{k + 1}", law)] = _figures(r)
    return {"flight": flight.stem, "file": f_sih, "pairs": pairs, "pair_labels": labels, "figures": figs,
            "scaled": scaled, "runs": {"mock": mock.get("run"), "px4": [r.get("run") for r in px4]}}


def main(argv=None) -> int:
    args = _parse_args(sys.argv[1:] if argv is None else argv)
    try:
        px4_dir, flights, laws, out = _check_args(args)
    except SideBySideError as exc:
        print(f"side_by_side: {exc}", file=sys.stderr)
        return 2
    stamp_t = _dt.datetime.now(_dt.timezone.utc)
    runs_dir = Path(args.runs_dir) if args.runs_dir else REPO / "logs" / f"side_by_side-{stamp_t:%Y%m%dT%H%M%SZ}"
    runs_dir = runs_dir if runs_dir.is_absolute() else Path.cwd() / runs_dir
    runner = _Runner(args, px4_dir, runs_dir)
    t_wall = time.monotonic()
    commit = _git_stamp()
    sections: dict = {}
    tables_json: dict = {}
    all_px4_runs: list = []
    n_px4 = 0
    if not args.no_tables:
        tps = args.transport_list

        def tx(tp):  # the transport's argv and its label in the vehicle column
            return ((["--transport", tp] if tp != "pymavlink" or len(tps) > 1 else []),
                    ("" if len(tps) == 1 else f" ({tp})"))

        mock_res = {(f.stem, law, tp): runner.mock(f, law, "mock", tx(tp)[0])
                    for f in flights for law in laws for tp in tps}
        jobs = [(f, law, "px4", tx(tp)[0]) for f in flights for law in laws for tp in tps]
        keys = [(f.stem, law, tp) for f in flights for law in laws for tp in tps]
        px4_list = runner.px4_many(jobs)
        n_px4 += len(jobs)
        px4_res = dict(zip(keys, px4_list))
        for f in flights:
            runs = {}
            for tp in tps:
                for law in laws:
                    runs[("mock" + tx(tp)[1], law)] = _figures(mock_res[(f.stem, law, tp)])
            for tp in tps:
                for law in laws:
                    runs[("PX4 SITL" + tx(tp)[1], law)] = _figures(px4_res[(f.stem, law, tp)])
            px4_dirs = [px4_res[(f.stem, law, tp)].get("run") for law in laws for tp in tps]
            all_px4_runs += [d for d in px4_dirs if d]
            stamp = (f"Flown {stamp_t:%Y-%m-%d %H:%M} UTC, commit {commit}, {_px4_stamp([d for d in px4_dirs if d])}; "
                     f"mock `offboard fly {f.relative_to(REPO)} --mock --lockstep --law L`, PX4 `--px4-sitl DIR "
                     "--px4-instance N --law L` (real time, ANT-X mapped, motion capture, gains as given). "
                     "Run folders: "
                     f"`{_rel(runs_dir)}`.")
            sections[f.stem] = render_flight_table(f.stem, runs, stamp)
            tables_json[f.stem] = {f"{v} {law}": fig for (v, law), fig in runs.items()}
            print(sections[f.stem])
    if tables_json:
        _write_json(runs_dir / "tables.json", tables_json)
    rigid = None
    if args.rigid_flight != "none":
        rigid = _rigid(runner, REPO / "flights" / f"{args.rigid_flight}.toml", px4_dir)
        n_px4 += args.rigid_px4_runs
        all_px4_runs += [d for d in rigid["runs"]["px4"] if d]
    elapsed = time.monotonic() - t_wall
    text = out.read_text(encoding="utf-8") if out.exists() else "# Flying against genuine PX4 SITL (SIH)\n"
    if sections:
        order = [p.stem for p in shipped_flights()[0]]
        inner = block_inner(text, TABLES_BEGIN, TABLES_END)
        old_sections = "\n".join(m.group(0) for m in _SECTION_RE.finditer(inner))
        head = (f"_Last regeneration: {stamp_t:%Y-%m-%d %H:%M} UTC, {len(sections)} flight(s) x {len(laws)} law(s) "
                f"x {len(args.transport_list)} transport(s), "
                f"{n_px4} PX4 flights at --jobs {args.jobs}, {elapsed / 60:.1f} min of wall time on this machine; "
                f"command: `python -m offboard.sitl.side_by_side --px4-sitl DIR"
                f"{' --flights ' + args.flights if args.flights else ''}"
                f"{' --transports ' + args.transports if args.transports != 'pymavlink' else ''} "
                f"--jobs {args.jobs}`._\n")
        text = replace_block(text, TABLES_BEGIN, TABLES_END,
                             head + "\n" + merge_flight_sections(old_sections, sections, order))
    if rigid is not None:
        setup = [f"flight `{rigid['flight']}` as `{_rel(rigid['file'])}` (airframe `sih_quadx`, hierarchical "
                 "law), the mock with `--lockstep --integrator px4`, PX4 SITL twice in real time with the "
                 "mock's rate gains converted to PX4's normalised torque (" +
                 ", ".join(f"{k} {v:.4g}" for k, v in sorted(rigid["scaled"].items()) if k.endswith("_P")) +
                 ", ...), and PX4's filters the mock has not switched off (IMU_GYRO_CUTOFF 0: no gyro low-pass; "
                 "MC_YAW_TQ_CUTOFF 0: no yaw torque low-pass)",
                 "each vehicle's own report (the mock: its truth; PX4: EKF2's estimate), time-aligned on the "
                 f"experiment's t = 0, resampled every {RESAMPLE_DT * 1000:g} ms over the common experiment; "
                 "angles wrapped, `pos` = |p_b - p_a|, `att` = angle of q_a^-1 q_b"]
        for (veh, law), f in rigid["figures"].items():
            setup.append(f"{veh}: {f.get('status') or f.get('error')}, yaw overshoot "
                         f"{_f(f.get('yaw_overshoot_pct'), '.1f')} %, max |x| {_f(f.get('max_abs_x_cm'), '.1f')} cm, "
                         f"final position error {_f(f.get('final_pos_err_cm'), '.1f')} cm")
        res = {"stamp": f"Flown {stamp_t:%Y-%m-%d %H:%M} UTC, commit {commit}, "
                        f"{_px4_stamp([d for d in rigid['runs']['px4'] if d])}.",
               "setup": setup, "pairs": rigid["pairs"], "pair_labels": rigid["pair_labels"],
               "tolerance": TOLERANCE}
        verdicts = []
        for lbl, cmp in zip(rigid["pair_labels"], rigid["pairs"]):
            if cmp is None:
                verdicts.append(f"{lbl}: not compared (a run is missing)")
            else:
                bad = within_tolerance(cmp)
                verdicts.append(f"{lbl}: "
                                + ("within the stated tolerance" if not bad else "outside: " + "; ".join(bad)))
        res["verdict"] = "Verdict: " + "; ".join(verdicts) + "."
        rig_text = render_rigid(res)
        _write_json(runs_dir / "rigid_body.json", {
            "flight": rigid["flight"], "pair_labels": rigid["pair_labels"], "pairs": rigid["pairs"],
            "tolerance": TOLERANCE, "px4_params": rigid["scaled"],
            "figures": {f"{v} {law}": f for (v, law), f in rigid["figures"].items()},
            "runs": {"mock": _s(rigid["runs"]["mock"]), "px4": [_s(d) for d in rigid["runs"]["px4"]]}})
        print(rig_text)
        text = replace_block(text, RIGID_BEGIN, RIGID_END, rig_text)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, out)
    print(f"side_by_side: {n_px4} PX4 flights, {elapsed / 60:.1f} min; wrote {out}", file=sys.stderr)
    print(out)
    return 0


def _s(p):
    return None if p is None else str(p)


def _write_json(path: Path, data) -> None:
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=str), encoding="utf-8")


def _rel(p) -> str:
    try:
        return str(Path(p).resolve().relative_to(REPO))
    except (ValueError, OSError):
        return str(p)


if __name__ == "__main__":
    sys.exit(main())
