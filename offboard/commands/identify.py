"""``offboard identify``: per-axis plant identification from a flight log (thesis eq. (2.5)-(2.6)).

::

    offboard identify LOG [--axes roll,pitch,yaw] [--order N|auto] [--method pbsid|arx|n4sid]
                      [--out AIRFRAME.toml] [--figures DIR] [--airframe BASE.toml]
                      [--max-delay S] [--min-delay S] [--past P] [--validation F] [--loop-rate HZ]

LOG is a run folder of ``offboard fly`` (``logs/<run>/timeseries.csv``) or a PX4 ULog
(``.ulg``, read with pyulog). Per axis the input is the COMMANDED normalized torque and the
output the measured body rate:

- run folder: ``tau_x, tau_y, tau_z`` (logged in torque mode); in body-rate mode, where the
  onboard law does not compute a torque, the torque is recomputed from the rotor commands the
  autopilot reports (``motor1..4``, ACTUATOR_OUTPUT_STATUS, fractions of ``T_max``) through the
  X allocation of the run's airframe (``meta.json``): ``tau = mix(T_max motor) / torque_unit``
  (PX4 SITL / the mock send these quantized to 1 us of PWM: 1e-3 of ``T_max``), lined up with
  the rate by their own vehicle time (the log's ``motors_age_ms``) and corrected to each sample's
  mean torque for a rate loop faster than the log (``--loop-rate``, default the mock's physics
  rate on a mock run: :mod:`offboard.ident.intersample`). The rate is
  ``p, q, r``. The reference for the empirical frequency response is the logged excitation
  ``exc_roll / exc_pitch / exc_yaw`` when the flight has one, else the rate setpoint
  ``p_d, q_d, r_d``. Rows of the EXPERIMENT phase are used (all airborne phases if it is short).
- ULog: ``vehicle_torque_setpoint`` (``xyz``; ``actuator_controls_0`` ``control[0..2]`` on
  PX4 <= 1.13) and ``vehicle_angular_velocity`` (``xyz``), the reference
  ``vehicle_rates_setpoint``; the span where ``vehicle_land_detected`` says airborne. Both
  must be logged at >= 100 Hz (PX4's default logger profile logs them at 50 Hz: set
  ``SDLOG_PROFILE`` bit 3, system identification, for full rate). ``--ulog-input motors``
  takes the torque from ``actuator_motors`` (what the rotors were told, after PX4's allocator
  and its desaturation) through the X allocation of ``--airframe`` (default the ANT-X): on
  genuine PX4 SITL this explains the rates far better than ``vehicle_torque_setpoint``
  (docs/identification.md). The delay scan starts at 0 on a PX4 ULog (``--min-delay``'s default:
  both topics on one clock; -0.02 s on a run folder, whose rotor outputs are logged late), and the
  PX4 order 4 falls back to ``auto`` when its model is non-minimum-phase (docs/identification.md,
  "Order and delay").

Both are resampled onto a uniform grid at the torque's median sample period (torque held,
rate interpolated linearly). The model (:func:`offboard.ident.identify_axis`) includes every
lag between the commanded torque and the measured rate (rotor lag, ESC, delay), so the written
airframe sets ``rotors.tau = 0`` (the lag is not counted twice; README, "If your identified
model already includes the motor dynamics").

Output: a table per axis on stdout; ``--out`` an airframe file (the run's airframe, or
``--airframe``, or the default ANT-X, with ``[plant]`` replaced for the identified axes:
continuous transfer functions and, in ``[plant.<axis>.discrete]``, their zero-order hold at the
log's period as A, B, C, D, dt; one ``plant.delay`` = the mean of the axes' delays, each axis's
delay in the comments) that ``mock-fcu --airframe``,
``offboard tune`` and ``offboard fly`` load as they are, plus ``<out>.ident.json`` beside it
(discrete innovation form A, B, C, D, K and dt, continuous A, B, C, D, validation, residual
tests, singular values, the delay scan); ``--figures`` PNGs (Bode with the 99 % jackknife
band beside the empirical response and coherence, residual autocorrelation, validation).
Bad input is one line naming the file, the column / topic and the reason, exit 2; nothing is
written. So is a log that does not identify the plant: an axis whose held-out VAF is below
``--min-vaf`` (50 %) refuses ``--out`` and ``--figures`` (the table is still printed).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from offboard.cli import CommandError
from offboard.files.userfile import dump_toml

__all__ = ["register", "run", "load_run_folder", "load_ulog", "to_toml", "MIN_RATE_HZ"]

AXES = ("roll", "pitch", "yaw")

#: ``--order auto`` on a PX4 ULog whose gyro low-pass is on: rigid body, rotor lag, the filter's two poles
PX4_ULOG_ORDER = 4
#: ``--min-delay`` on a run folder (and our flight.ulg): its rotor outputs are logged up to 8 ms late, s
MIN_DELAY_RUN = -0.02
#: lowest sample rate of the torque and rate accepted, Hz
MIN_RATE_HZ = 100.0
_RATE_COLS = ("p", "q", "r")
_TAU_COLS = ("tau_x", "tau_y", "tau_z")
_SP_COLS = ("p_d", "q_d", "r_d")
_EXC_COLS = ("exc_roll", "exc_pitch", "exc_yaw")
_AIRBORNE = ("TAKEOFF", "SETTLE", "EXPERIMENT")


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``identify`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "identify",
        help="identify the per-axis torque -> rate plant from a flight log (PBSID)",
        description="Identify G(s) from commanded normalized torque to body rate per axis (thesis eq. "
        "2.5-2.6) from a run folder or a PX4 ULog: PBSID (closed-loop consistent), ARX or N4SID, the "
        "input delay by best fit, validation on held-out data, residual whiteness, Bode with a 99 % "
        "jackknife band; writes an airframe file the mock, tune and fly take as they are.",
    )
    p.add_argument("log", help="run folder (logs/<run>) or PX4 ULog (.ulg)")
    p.add_argument("--axes", default="roll,pitch,yaw", help="comma-separated axes (default roll,pitch,yaw)")
    p.add_argument("--order", default="auto", help="model order N or 'auto' (singular values; default)")
    p.add_argument("--method", default="pbsid", choices=("pbsid", "arx", "n4sid"), help="default pbsid")
    p.add_argument("--out", metavar="AIRFRAME.toml",
                   help="write the identified airframe here (and AIRFRAME.ident.json)")
    p.add_argument("--figures", metavar="DIR", help="write Bode / residual / validation PNGs here")
    p.add_argument("--airframe", metavar="BASE.toml",
                   help="airframe whose non-plant sections --out copies (default: the run's, else the ANT-X)")
    p.add_argument("--max-delay", type=float, default=0.05, metavar="S",
                   help="largest input delay tried, s (default 0.05)")
    p.add_argument("--min-delay", type=float, default=None, metavar="S",
                   help="smallest input delay tried, s (default -0.02 on a run folder or our flight.ulg: a negative "
                   "delay is a torque logged late, as ACTUATOR_OUTPUT_STATUS's rotor outputs are; 0 on a PX4 ULog, "
                   "whose torque setpoint and rate are logged on one clock; docs/identification.md)")
    p.add_argument("--past", type=int, default=20, metavar="P", help="PBSID past window, samples (default 20)")
    p.add_argument("--validation", type=float, default=0.3, metavar="F",
                   help="held-out fraction at the end of the record (default 0.3)")
    p.add_argument("--ulog-input", choices=("torque", "motors"), default="torque",
                   help="ULog input: vehicle_torque_setpoint (default) or actuator_motors through the X "
                   "allocation of --airframe (default the ANT-X): what the rotors were told")
    p.add_argument("--loop-rate", type=float, default=None, metavar="HZ",
                   help="run folder in body-rate mode: the autopilot's rate-loop rate, for the correction of the "
                   "one reported rotor output per log sample to the sample's mean torque (default: the mock's "
                   "physics rate on a mock run, off otherwise; PX4: IMU_GYRO_RATEMAX; 0: off)")
    p.add_argument("--min-vaf", type=float, default=50.0, metavar="PCT",
                   help="refuse to write --out when an axis's held-out VAF is below this (default 50)")
    p.set_defaults(func=run)
    return p


# ---- reading ---------------------------------------------------------------------------------
def _uniform(t: np.ndarray, u: np.ndarray, y: np.ndarray, r: np.ndarray | None, src: str):
    """Resample onto a uniform grid at the median period: u held (previous sample), y and r linear."""
    order = np.argsort(t, kind="stable")
    t, u, y = t[order], u[order], y[order]
    r = None if r is None else r[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, u, y = t[keep], u[keep], y[keep]
    r = None if r is None else r[keep]
    if t.size < 50:
        raise CommandError(f"{src}: only {t.size} samples: too short to identify anything")
    dt = float(np.median(np.diff(t)))
    rate = 1.0 / dt
    if rate < MIN_RATE_HZ:
        raise CommandError(f"{src}: logging rate too low: {rate:.1f} Hz < {MIN_RATE_HZ:.0f} Hz "
                           "(PX4: set SDLOG_PROFILE bit 3, system identification, for full-rate topics)")
    grid = np.arange(t[0], t[-1], dt)
    idx = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 1)
    U = u[idx]
    Y = np.column_stack([np.interp(grid, t, y[:, i]) for i in range(y.shape[1])])
    R = None if r is None else np.column_stack([np.interp(grid, t, r[:, i]) for i in range(r.shape[1])])
    return dt, U, Y, R


def _phase_rows(phase: np.ndarray) -> np.ndarray:
    """Rows identified from: the EXPERIMENT phase, or every airborne phase when it has fewer than 500."""
    sel = phase == "EXPERIMENT"
    return sel if sel.sum() >= 500 else np.isin(phase, _AIRBORNE)


def load_run_folder(path: Path, loop_rate_hz: float | None = None) -> dict:
    """Read a run folder: ``dt``, ``u`` (N, 3) commanded normalized torque, ``y`` (N, 3) rate,
    ``r`` (N, 3) reference, ``source`` (what u is), ``airframe`` (the run's, a dict or None).

    In body-rate mode ``u`` is :func:`offboard.flight.ulog.body_rate_torque` (the rotor outputs
    aligned by their own vehicle time, corrected to each interval's mean torque for a rate loop
    faster than the log: ``loop_rate_hz``, default the mock's physics rate on a mock run)."""
    from offboard.flight.export import RunError, read_run

    try:
        run_ = read_run(path, load_config=False)
    except RunError as exc:
        raise CommandError(str(exc)) from None
    ts = run_.path / "timeseries.csv"
    cols = run_.columns
    for c in ("t",) + _RATE_COLS:
        if c not in cols:
            raise CommandError(f"{ts}: column {c}: missing (not a flight log of offboard fly)")
    phase = cols.get("phase")
    n = cols["t"].size
    sel = _phase_rows(phase) if phase is not None else np.ones(n, dtype=bool)
    af_dict = run_.meta.get("airframe") if isinstance(run_.meta, dict) else None
    af_dict = af_dict if isinstance(af_dict, dict) else None
    t = cols["t"][sel]
    y = np.column_stack([cols[c][sel] for c in _RATE_COLS])
    tau = [cols.get(c) for c in _TAU_COLS]
    if all(x is not None for x in tau) and np.mean(np.isfinite(np.column_stack([x[sel] for x in tau]))) > 0.9:
        u = np.column_stack([x[sel] for x in tau])
        source = "tau_x..z (torque mode: the onboard law's commanded torque)"
    else:
        motors = [cols.get(f"motor{i}") for i in range(1, 5)]
        if any(m is None for m in motors):
            raise CommandError(f"{ts}: columns tau_x..z and motor1..4: no commanded torque logged")
        M = np.column_stack([m[sel] for m in motors])
        if np.mean(np.all(np.isfinite(M), axis=1)) < 0.9:
            raise CommandError(f"{ts}: columns tau_x..z and motor1..4: no commanded torque logged "
                               "(tau is NaN in body-rate mode and the rotor outputs are missing; "
                               "ask the autopilot for ACTUATOR_OUTPUT_STATUS)")
        if af_dict is None:
            raise CommandError(f"{run_.path / 'meta.json'}: key airframe: missing, "
                               "needed to turn motor1..4 into torque")
        u, how = _body_rate_torque(cols, run_.meta, str(run_.path / "meta.json"), loop_rate_hz)
        u = u[sel]
        source = f"motor1..4 through the run airframe's X allocation (body-rate mode: PX4's rotor commands){how}"
    ok = np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(y), axis=1) & np.isfinite(t)
    exc = [cols.get(c) for c in _EXC_COLS]
    if all(x is not None for x in exc) and np.any(np.isfinite(exc[0][sel])):
        r = np.column_stack([np.nan_to_num(x[sel]) for x in exc])
        rsrc = "exc_roll..yaw"
    elif all(c in cols for c in _SP_COLS):
        r = np.column_stack([cols[c][sel] for c in _SP_COLS])
        ok &= np.all(np.isfinite(r), axis=1)
        rsrc = "p_d, q_d, r_d (rate setpoint)"
    else:
        r, rsrc = None, None
    if ok.sum() < 50:
        raise CommandError(f"{ts}: only {int(ok.sum())} airborne rows with torque and rate: nothing to identify")
    dt, U, Y, R = _uniform(t[ok], u[ok], y[ok], None if r is None else r[ok], str(ts))
    return {"dt": dt, "u": U, "y": Y, "r": R, "source": source, "reference": rsrc, "airframe": af_dict,
            "log": str(run_.path)}


def _body_rate_torque(cols: dict, meta, src: str, loop_rate_hz: float | None):
    from offboard.flight.ulog import body_rate_torque
    from offboard.vehicles.airframe import AirframeError

    try:
        return body_rate_torque(cols, meta if isinstance(meta, dict) else {}, src, loop_rate_hz)
    except AirframeError as exc:
        raise CommandError(str(exc)) from None


def _motor_torque(M: np.ndarray, af_dict: dict, src: str) -> np.ndarray:
    """Normalized torque of rotor commands ``M`` (N x 4, fractions of T_max) by the airframe's X
    allocation (:func:`offboard.flight.ulog.motor_torque`; a bad airframe is a CommandError)."""
    from offboard.flight.ulog import motor_torque
    from offboard.vehicles.airframe import AirframeError

    try:
        return motor_torque(M, af_dict, src)
    except AirframeError as exc:
        raise CommandError(str(exc)) from None


def run_span(folder: Path) -> tuple[float, float] | None:
    """The vehicle-time span (s, the autopilot's boot clock, as its ULog's timestamps) of the rows a
    run folder is identified from (EXPERIMENT, :func:`_phase_rows`), by the ``CLOCK`` event of its
    ``events.log`` (log ``t`` = vehicle time - offset, :func:`offboard.sitl.truth.clock_offset`);
    None when ``folder`` is not such a run."""
    from offboard.flight.export import RunError, read_timeseries
    from offboard.sitl.truth import clock_offset

    try:
        off = clock_offset(folder / "events.log")
    except (OSError, ValueError):
        return None
    if off is None or not math.isfinite(off):
        return None
    try:
        _, cols, _ = read_timeseries(folder / "timeseries.csv")
    except RunError:
        return None
    if "phase" not in cols or "t" not in cols:
        return None
    t = cols["t"][_phase_rows(cols["phase"])]
    return (float(t.min()) + off, float(t.max()) + off) if t.size >= 50 else None


def load_ulog(path: Path, input_: str = "torque", airframe: dict | None = None,
              span: tuple[float, float] | None = None) -> dict:
    """Read a PX4 ULog (see the module doc); same keys as :func:`load_run_folder`.

    ``span``: the vehicle-time range (s) to identify from (:func:`run_span` of the run folder a
    PX4 ULog was copied into: its EXPERIMENT phase) instead of the airborne span of
    ``vehicle_land_detected``.

    ``input_ = "motors"``: the torque from ``actuator_motors`` (``control[0..3]``, fractions of
    ``T_max``, PX4 rotor order) through the X allocation of ``airframe`` (a parsed airframe table).
    """
    try:
        from pyulog import ULog
    except ImportError:  # pragma: no cover - a dependency
        raise CommandError("reading a ULog needs pyulog (pip install 'pyulog>=1.0,<2')") from None
    topics = ["vehicle_torque_setpoint", "actuator_controls_0", "vehicle_angular_velocity",
              "vehicle_rates_setpoint", "vehicle_land_detected", "actuator_motors", "offboard_log"]
    try:
        ulog = ULog(str(path), topics)
    except Exception as exc:  # pyulog raises many kinds on a damaged file
        raise CommandError(f"{path}: not a readable ULog: {' '.join(str(exc).split()) or type(exc).__name__}") from None
    data = {}
    for d in ulog.data_list:
        if d.multi_id == 0 and d.name not in data:
            data[d.name] = d.data
    if input_ == "motors":
        if "actuator_motors" not in data:
            raise CommandError(f"{path}: topic actuator_motors: missing (--ulog-input motors)")
        tq = data["actuator_motors"]
        tname, fields = "actuator_motors", ("control[0]", "control[1]", "control[2]", "control[3]")
    elif "vehicle_torque_setpoint" in data:
        tq = data["vehicle_torque_setpoint"]
        tname, fields = "vehicle_torque_setpoint", ("xyz[0]", "xyz[1]", "xyz[2]")
    elif "actuator_controls_0" in data:
        tq = data["actuator_controls_0"]
        tname, fields = "actuator_controls_0", ("control[0]", "control[1]", "control[2]")
    else:
        raise CommandError(f"{path}: topic vehicle_torque_setpoint: missing (nor actuator_controls_0): "
                           "no commanded torque logged")
    if "vehicle_angular_velocity" not in data:
        raise CommandError(f"{path}: topic vehicle_angular_velocity: missing: no body rate logged")
    av = data["vehicle_angular_velocity"]
    for name, d, fl in ((tname, tq, fields), ("vehicle_angular_velocity", av, ("xyz[0]", "xyz[1]", "xyz[2]"))):
        for f in ("timestamp",) + fl:
            if f not in d:
                raise CommandError(f"{path}: topic {name}: field {f} missing")
        if len(d["timestamp"]) < 2:
            raise CommandError(f"{path}: topic {name}: fewer than 2 samples")
        rate = 1e6 / float(np.median(np.diff(d["timestamp"].astype(float))))
        if not rate >= MIN_RATE_HZ:
            raise CommandError(f"{path}: topic {name}: logging rate too low: {rate:.1f} Hz < {MIN_RATE_HZ:.0f} Hz "
                               "(set SDLOG_PROFILE bit 3, system identification, for full-rate topics)")
    tt = tq["timestamp"].astype(float) * 1e-6
    u = np.column_stack([tq[f].astype(float) for f in fields])
    source = f"{tname} (PX4's commanded torque)"
    if input_ == "motors":
        u = _motor_torque(u, airframe, str(path))
        source = "actuator_motors through the X allocation of the airframe (what the rotors were told)"
    ta = av["timestamp"].astype(float) * 1e-6
    y_raw = np.column_stack([av[f].astype(float) for f in ("xyz[0]", "xyz[1]", "xyz[2]")])
    lo, hi = max(tt[0], ta[0]), min(tt[-1], ta[-1])
    ol = data.get("offboard_log")
    ours = ol is not None and "phase" in ol and len(ol["timestamp"]) > 1
    if ours:  # our own ULog (offboard.flight.ulog): the run folder's rows, by its phase column
        names = np.array(str(ulog.msg_info_dict.get("offboard_phases", "")).split(","))
        k = np.clip(np.searchsorted(ol["timestamp"].astype(float) * 1e-6, tt, side="right") - 1, 0, None)
        ph = names[np.clip(ol["phase"].astype(int)[k], 0, names.size - 1)]
        m = _phase_rows(ph) & (tt >= lo) & (tt <= hi)
    elif span is not None:
        lo, hi = max(lo, span[0]), min(hi, span[1])
    elif "vehicle_land_detected" in data and "landed" in data["vehicle_land_detected"]:
        ld = data["vehicle_land_detected"]
        air = ld["timestamp"][ld["landed"] == 0].astype(float) * 1e-6
        if air.size:
            lo, hi = max(lo, air[0] + 1.0), min(hi, air[-1])
    if not ours:
        m = (tt >= lo) & (tt <= hi)
    else:
        source = f"{tname} of offboard's flight.ulg (the run folder's commanded torque)"
    if span is not None and not ours:
        source += (f", over the run folder's EXPERIMENT phase (vehicle time {span[0]:.3f}-{span[1]:.3f} s "
                   "by its clock offset)")
    if m.sum() < 50:
        raise CommandError(f"{path}: topic vehicle_torque_setpoint: fewer than 50 samples while airborne")
    tt, u = tt[m], u[m]
    y = np.column_stack([np.interp(tt, ta, y_raw[:, i]) for i in range(3)])
    r = None
    rsrc = None
    if ours and all(f"exc_{a}" in ol for a in AXES) and np.any(np.isfinite(ol["exc_roll"])):
        k = np.clip(np.searchsorted(ol["timestamp"].astype(float) * 1e-6, tt, side="right") - 1, 0, None)
        r = np.column_stack([np.nan_to_num(ol[f"exc_{a}"].astype(float)[k]) for a in AXES])
        rsrc = "offboard_log exc_roll..yaw"
    elif "vehicle_rates_setpoint" in data:
        rs = data["vehicle_rates_setpoint"]
        if all(f in rs for f in ("roll", "pitch", "yaw")) and len(rs["timestamp"]) > 1:
            ts_ = rs["timestamp"].astype(float) * 1e-6
            r = np.column_stack([np.interp(tt, ts_, rs[f].astype(float)) for f in ("roll", "pitch", "yaw")])
            rsrc = "vehicle_rates_setpoint"
    ok = np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(y), axis=1)
    dt, U, Y, R = _uniform(tt[ok], u[ok], y[ok], None if r is None else r[ok], f"{path}: topic {tname}")
    return {"dt": dt, "u": U, "y": Y, "r": R, "source": source, "reference": rsrc,
            "airframe": airframe if input_ == "motors" else None, "log": str(path),
            "gyro_cutoff_hz": None if ours else _gyro_cutoff(ulog), "same_clock": not ours}


def _gyro_cutoff(ulog) -> float | None:
    """PX4's ``IMU_GYRO_CUTOFF`` (Hz) of a ULog, None when absent or off (<= 0)."""
    v = ulog.initial_parameters.get("IMU_GYRO_CUTOFF")
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def _is_ulog(path: Path) -> bool:
    from offboard.flight.ulog import is_ulog

    return is_ulog(path)


# ---- writing ---------------------------------------------------------------------------------
def to_toml(data: dict, comments: dict[str, list[str]] | None = None, header: list[str] | None = None) -> str:
    """An airframe table as TOML by the one writer, :func:`offboard.files.userfile.dump_toml` (non-finite refused)."""
    return dump_toml(data, header=header or (), comments=comments, finite=True)


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=str(path.parent), prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _fmt_poly(c) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in c) + "]"


def _airframe_text(base: dict, results: dict, data: dict, method: str) -> tuple[str, dict]:
    import copy

    out = copy.deepcopy(base)
    out.pop("description", None)
    plant = out.setdefault("plant", {})
    delays = [res.tf_delay for res in results.values()]
    plant["delay"] = round(float(np.mean(delays)), 4)
    comments = {"plant": [f"Identified by offboard identify ({method}) from {data['log']}",
                          f"input: {data['source']}; dt = {data['dt'] * 1e3:.3f} ms",
                          "delay = mean of the identified axes' delays: "
                          + ", ".join(f"{a} {r.tf_delay * 1e3:.1f} ms" for a, r in results.items())
                          + " (zeros beyond Nyquist folded in as delay)"]}
    from offboard.vehicles.airframe import AirframeError, plant_from_tf, zoh_discretize

    for axis, res in results.items():
        num, den = [float(x) for x in res.num], [float(x) for x in res.den]
        m = res.model
        entry: dict = {"num": num, "den": den}
        try:  # the loader's state space of num/den, held over the log's period: [plant.<axis>.discrete]
            P = plant_from_tf(num, den, key=f"plant.{axis}")
            dt = round(float(m.dt), 9)  # the log's period to the nanosecond (a median of time steps)
            Ad, Bd, Cd, Dd = zoh_discretize(P.A, P.B, P.C, P.D, dt)
            entry["discrete"] = {"A": Ad.tolist(), "B": Bd.tolist(), "C": Cd.tolist(), "D": Dd.tolist(),
                                 "dt": dt}
        except AirframeError:
            pass  # the loader refuses the plant itself below, naming the key
        plant[axis] = entry
        comments[f"plant.{axis}"] = [
            f"order {m.order}, poles {', '.join(f'{p:.4g}' for p in res.poles)} rad/s, DC gain {res.dc_gain:.5g}",
            f"held-out VAF {res.vaf:.2f} %, fit {res.fit:.2f} %, delay {res.delay * 1e3:.2f} ms"
            + (" (negative: the input advanced, re-aligned)" if res.delay < 0 else "") + "; "
            f"residual autocorrelation {res.whiteness['outside']} of {len(res.whiteness['rho'])} lags "
            "outside the 99 % band",
            f"[plant.{axis}.discrete]: num/den's state space (controllable canonical form, as the loader "
            f"builds it) held over dt = {round(float(m.dt), 9):g} s (zero-order hold, plant.delay not included); the "
            "identified discrete innovation form (A, B, C, D, K) is in the .ident.json",
        ]
    rot = out.setdefault("rotors", {})
    rot["tau"] = 0.0
    comments["rotors"] = ["tau = 0: the identified plant is from the COMMANDED torque, so it includes the rotor lag"]
    header = [f"Airframe with the plant identified by `offboard identify {data['log']}` ({method}).",
              "Non-plant sections copied from the base airframe; rotors.tau set 0 (see [rotors])."]
    return to_toml(out, comments, header), out


# ---- the command -----------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    """Identify, print the table, write the outputs; return 0 (errors raise CommandError)."""
    from offboard.ident import IdentError, identify_axis
    from offboard.ident.axis import rhp_zeros

    path = Path(args.log)
    axes = [a.strip() for a in str(args.axes).split(",") if a.strip()]
    bad = [a for a in axes if a not in AXES]
    if not axes or bad:
        what = ",".join(bad) if bad else repr(args.axes)
        raise CommandError(f"--axes: {what}: not an axis (roll, pitch, yaw)")
    order: int | str = "auto"
    if str(args.order) != "auto":
        try:
            order = int(args.order)
        except ValueError:
            raise CommandError(f"--order: {args.order!r}: must be a whole number 1..8 or 'auto'") from None
        if not 1 <= order <= 8:
            raise CommandError(f"--order: {order}: must be 1..8 or 'auto'")
    if not (math.isfinite(args.max_delay) and 0.0 <= args.max_delay <= 0.5):
        raise CommandError(f"--max-delay: {args.max_delay!r}: must be in [0, 0.5] s")
    if args.min_delay is not None and not (math.isfinite(args.min_delay)
                                           and -0.2 <= args.min_delay <= min(0.0, args.max_delay)):
        raise CommandError(f"--min-delay: {args.min_delay!r}: must be in [-0.2, 0] s")
    if not 2 <= args.past <= 200:
        raise CommandError(f"--past: {args.past}: must be 2..200 samples")
    if args.loop_rate is not None and not (math.isfinite(args.loop_rate) and 0.0 <= args.loop_rate <= 100_000.0):
        raise CommandError(f"--loop-rate: {args.loop_rate!r}: must be 0 (off) or a rate-loop rate in Hz, up to 100000")
    if not (math.isfinite(args.min_vaf) and 0.0 <= args.min_vaf <= 100.0):
        raise CommandError(f"--min-vaf: {args.min_vaf!r}: must be in [0, 100] %")
    if not (math.isfinite(args.validation) and 0.05 <= args.validation <= 0.6):
        raise CommandError(f"--validation: {args.validation!r}: must be in [0.05, 0.6]")
    base = None
    if args.airframe:
        from offboard.files.userfile import UserFileError, read_toml
        from offboard.vehicles.airframe import AirframeError, load_airframe

        try:
            load_airframe(args.airframe)
            base = read_toml(args.airframe, "airframe")
        except (AirframeError, UserFileError) as exc:
            raise CommandError(str(exc)) from None
    if _is_ulog(path):
        af_in = base
        if args.ulog_input == "motors" and af_in is None:
            from offboard.files.userfile import read_toml
            from offboard.vehicles.airframe import default_airframe_path

            af_in = read_toml(default_airframe_path(), "airframe")
        span = run_span(path.parent) if path.name != "flight.ulg" else None
        data = load_ulog(path, args.ulog_input, af_in, span)
    else:
        data = load_run_folder(path, args.loop_rate)
    min_delay = args.min_delay
    if min_delay is None:
        # PX4's own ULog: vehicle_torque_setpoint and vehicle_angular_velocity carry one clock's
        # timestamps (SIH: timestamp = timestamp_sample on both), the torque of a sample computed from
        # that sample's rate: a negative delay there is no late log but the controller's reaction to
        # the rate, which an order-4 model fitted with right-half-plane zeros (docs/identification.md,
        # "Order and delay")
        min_delay = 0.0 if data.get("same_clock") else MIN_DELAY_RUN
    px4_order = order == "auto" and bool(data.get("gyro_cutoff_hz"))
    if px4_order:
        # PX4's measured rate is the gyro through its second-order IMU_GYRO_CUTOFF low-pass: rigid
        # body + rotor lag + filter = 4 states; the singular values and the held-out VAF do not
        # tell orders 2-4 apart there, the DC gain does (docs/identification.md, "PX4's ULog")
        order = PX4_ULOG_ORDER
        print(f"offboard identify: {path}: order {order} (rigid body, rotor lag and PX4's second-order gyro "
              f"low-pass, IMU_GYRO_CUTOFF = {data['gyro_cutoff_hz']:g} Hz; an axis without a usable order-{order} "
              "model as --order auto; --order N to choose)")
    results = {}
    for axis in axes:
        i = AXES.index(axis)
        u, y = data["u"][:, i], data["y"][:, i]
        if float(np.std(u)) <= 0.0 or float(np.std(y)) <= 0.0:
            raise CommandError(f"{data['log']}: axis {axis}: the torque or the rate is constant: "
                               "the axis was not excited")
        kw = dict(r=None if data["r"] is None else data["r"][:, i], method=args.method, max_delay=args.max_delay,
                  min_delay=min_delay, p=args.past, validation=args.validation)
        try:
            try:
                results[axis] = identify_axis(u, y, data["dt"], order=order, **kw)
                if px4_order and rhp_zeros(results[axis].model).size:
                    raise IdentError("non-minimum-phase")
            except IdentError:
                if not px4_order:
                    raise
                # the PX4 order has no usable model on this axis (not excited, or every delay's model
                # with a right-half-plane zero, which the airframe loader refuses): as --order auto
                results[axis] = identify_axis(u, y, data["dt"], order="auto", **kw)
        except IdentError as exc:
            raise CommandError(f"{data['log']}: axis {axis}: {exc}; nothing written") from None
    print(f"offboard identify: {data['log']}: {data['u'].shape[0]} samples at {1.0 / data['dt']:.1f} Hz "
          f"({data['u'].shape[0] * data['dt']:.1f} s); torque from {data['source']}")
    print(f"{'axis':6} {'method':6} {'n':>2} {'delay ms':>8} {'DC gain':>9} {'poles rad/s':30} {'VAF %':>7} "
          f"{'fit %':>7} {'white':>6} {'s':>5}")
    for axis, r in results.items():
        poles = ", ".join(f"{p.real:.4g}" + (f"{p.imag:+.3g}j" if abs(p.imag) > 1e-9 else "") for p in r.poles)
        print(f"{axis:6} {args.method:6} {r.model.order:2d} {r.delay * 1e3:8.2f} {r.dc_gain:9.4g} {poles:30} "
              f"{r.vaf:7.2f} {r.fit:7.2f} {r.whiteness['outside']:3d}/{len(r.whiteness['rho']):<2d} {r.seconds:5.2f}")
    low = [(a, r.vaf) for a, r in results.items() if not r.vaf >= args.min_vaf]
    if low and (args.out or args.figures):
        a, v = low[0]
        raise CommandError(f"{data['log']}: axis {a}: held-out VAF {v:.1f} % < {args.min_vaf:g} %: the log does "
                           "not identify the plant (was the axis excited? fly an excitation flight); nothing written")
    if args.out:
        out = Path(args.out)
        if base is None:
            base = data["airframe"]
        if base is None:
            from offboard.files.userfile import read_toml
            from offboard.vehicles.airframe import default_airframe_path

            base = read_toml(default_airframe_path(), "airframe")
        try:
            text, table = _airframe_text(base, results, data, args.method)
        except ValueError as exc:
            raise CommandError(f"{out}: cannot write the airframe: {exc}") from None
        from offboard.vehicles.airframe import AirframeError, airframe_from_dict

        try:
            airframe_from_dict(table, source=str(out))
        except AirframeError as exc:
            raise CommandError(f"{out}: the identified airframe is refused, nothing written: {exc}") from None
        side = out.with_name(out.stem + ".ident.json")
        try:
            _atomic_write(side, json.dumps(_sidecar(results, data, args), indent=1, allow_nan=True) + "\n")
            _atomic_write(out, text)
        except OSError as exc:
            raise CommandError(f"{out}: cannot write: {exc.strerror or exc}") from None
        print(f"wrote {side}")
        print(f"wrote {out}")
    if args.figures:
        try:
            files = _figures(results, Path(args.figures), args.method)
        except OSError as exc:
            raise CommandError(f"{args.figures}: cannot write figures: {exc.strerror or exc}") from None
        for f in files:
            print(f"wrote {f}")
    return 0


def _sidecar(results: dict, data: dict, args) -> dict:
    out = {"log": data["log"], "input": data["source"], "reference": data["reference"], "dt": data["dt"],
           "method": args.method, "axes": {}}
    for axis, r in results.items():
        m = r.model
        try:
            Ac, Bc, Cc, Dc = m.to_continuous()
            cont = {"A": Ac.tolist(), "B": Bc.tolist(), "C": Cc.tolist(), "D": Dc.tolist()}
        except Exception:  # noqa: BLE001 - recorded, not fatal
            cont = None
        sel = (r.w >= 1.0) & (r.w <= 30.0)
        out["axes"][axis] = {
            "order": m.order, "delay_s": r.delay, "tf_delay_s": r.tf_delay, "num": r.num.tolist(),
            "den": r.den.tolist(),
            "poles_rad_s": [[p.real, p.imag] for p in r.poles], "dc_gain": r.dc_gain,
            "discrete": {"A": m.A.tolist(), "B": m.B.tolist(), "C": m.C.tolist(), "D": m.D.tolist(),
                         "K": m.K.tolist(), "dt": m.dt},
            "continuous": cont, "vaf_percent": r.vaf, "fit_percent": r.fit,
            "whiteness": {k: v for k, v in r.whiteness.items()}, "xcorr_outside": r.xcorr["outside"],
            "info": m.info, "delay_scan": r.delay_scan, "order_vaf": r.order_vaf, "seconds": r.seconds,
            "jackknife": {"members": len(r.members), "z": float(r.band["z"]),
                          "num": [list(map(float, n)) for n, _ in r.members],
                          "den": [list(map(float, d)) for _, d in r.members]},
            "band_99_max_1_30_rad_s": {"gain_db": float(np.nanmax(r.band["gain_db_se"][sel] * r.band["z"]))
                                       if sel.any() else None,
                                       "phase_deg": float(np.nanmax(r.band["phase_deg_se"][sel] * r.band["z"]))
                                       if sel.any() else None},
        }
    return out


def _figures(results: dict, folder: Path, method: str) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for axis, r in results.items():
        fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
        g = 20 * np.log10(np.abs(r.G))
        ph = np.degrees(np.unwrap(np.angle(r.G)))
        zg = r.band["gain_db_se"] * r.band["z"]
        zp = r.band["phase_deg_se"] * r.band["z"]
        ax[0].semilogx(r.w, g, "C0", label=f"{method} model (order {r.model.order})")
        ax[0].fill_between(r.w, g - zg, g + zg, color="C0", alpha=0.25, label="99 % jackknife band")
        ax[1].semilogx(r.w, ph, "C0")
        ax[1].fill_between(r.w, ph - zp, ph + zp, color="C0", alpha=0.25)
        if r.frf is not None:
            w, G = r.frf["w"], r.frf["G"]
            k = (w > 0) & (w <= r.w[-1])
            ax[0].semilogx(w[k], 20 * np.log10(np.abs(G[k])), "k.", ms=3, label="empirical S_ry/S_ru")
            ax[1].semilogx(w[k], np.degrees(np.unwrap(np.angle(G[k]))), "k.", ms=3)
            ax[2].semilogx(w[k], r.frf["coherence"][k], "k")
        ax[0].set_ylabel("gain, dB (rad/s per unit torque)")
        ax[1].set_ylabel("phase, deg")
        ax[2].set_ylabel("coherence r-y")
        ax[2].set_xlabel("rad/s")
        ax[0].legend(fontsize=8)
        ax[0].set_title(f"{axis}: commanded torque -> rate")
        for a in ax:
            a.grid(True, which="both", alpha=0.3)
        f = folder / f"ident_{axis}_bode.png"
        fig.tight_layout()
        fig.savefig(f, dpi=100)
        plt.close(fig)
        files.append(f)
        fig, ax = plt.subplots(1, 1, figsize=(7, 3))
        rho = np.asarray(r.whiteness["rho"])
        ax.stem(np.arange(1, rho.size + 1), rho)
        ax.axhline(r.whiteness["band"], color="r", ls="--")
        ax.axhline(-r.whiteness["band"], color="r", ls="--", label="99 % band")
        ax.set_xlabel("lag, samples")
        ax.set_ylabel("residual autocorrelation")
        ax.legend(fontsize=8)
        fig.tight_layout()
        f = folder / f"ident_{axis}_residuals.png"
        fig.savefig(f, dpi=100)
        plt.close(fig)
        files.append(f)
    return files
