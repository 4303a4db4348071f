"""ULog out and in: a run folder's flight as a PX4 ULog, and a ULog back to our CSV columns.

Out (:func:`write_ulog`, :func:`run_to_ulog`): after the flight (never in the control loop: it
reads the run folder's ``timeseries.csv`` back) the log's rows become uORB messages in PX4's
names, fields and types, so PX4 Flight Review, PlotJuggler and pyulog open the flight as they
open PX4's. The writer is this module's own (``ULog`` file format, PX4 docs
``dev_log/ulog_file_format.md``: header, flag bits, format ``F``, info ``I``, subscription ``A``,
data ``D`` messages, little-endian, packed). pyulog 1.3's ``ULog.write_ulog`` rewrites a parsed
log and packs every field of every sample with its own ``struct.pack`` call, about 40 times
slower than one ``numpy`` record array per row; it is the reader the tests check with.

Topics (one message of each per log row, ``timestamp`` = the row's ``t``; ``timestamp_sample``
equal to it; fields and types those of PX4's ``msg/*.msg`` at upstream main 02e73e3b, only the
fields listed here, in the ``.msg``'s order):

=========================== =====================================================================
``vehicle_attitude``        ``q`` = ``qw, qx, qy, qz`` (FRD body to NED, Hamilton, as PX4)
``vehicle_local_position``  ``x y z vx vy vz``, ``heading`` = ``yaw``, the ``*_valid`` flags
``vehicle_angular_velocity`` ``xyz`` = ``p q r``
``vehicle_rates_setpoint``  ``roll pitch yaw`` = ``p_d q_d r_d``, ``thrust_body`` = (0, 0, -thrust)
``vehicle_attitude_setpoint`` ``q_d`` of ``roll_d pitch_d yaw_d`` (ZYX), ``thrust_body``
``vehicle_thrust_setpoint`` ``xyz`` = (0, 0, -thrust)
``vehicle_torque_setpoint`` ``xyz`` = ``tau_x..z`` (torque mode), else the torque of
                            ``motor1..4`` through the run airframe's X allocation (body-rate
                            mode: what PX4's rotors were told; lined up with the rows by
                            ``motors_age_ms`` and corrected for a rate loop faster than the log,
                            :func:`body_rate_torque`), in the AIRFRAME's normalized
                            torque unit (not PX4's allocator unit: 0.632 of it on the ANT-X)
``actuator_motors``         ``control[0..3]`` = ``motor1..4`` (fraction of ``T_max``), the rest NaN
``trajectory_setpoint``     ``position`` = ``x_d y_d z_d``, ``yaw`` = ``yaw_sp``
``vehicle_local_position_setpoint`` ``x y z`` = ``x_d y_d z_d``, ``yaw`` = ``yaw_sp``, ``vx vy vz`` NaN
                            (Flight Review draws it beside the position)
``vehicle_status``          ``nav_state`` of ``mode`` (PX4's ``NAVIGATION_STATE_*``), ``arming_state``;
                            written at the first row and at every change of mode or phase
``vehicle_land_detected``   ``landed`` = phase not airborne; at the first row and at changes
``offboard_log``            our own topic: ``phase`` and ``mode`` (indices into the info
                            messages ``offboard_phases`` / ``offboard_modes``) and every other
                            numeric column of the log by its name (``exc_roll``, ``att_err``, ...)
=========================== =====================================================================

Besides the topics: the parameter ``MAV_TYPE`` = 2 (quadrotor, :data:`ULOG_PARAMETERS`) and every
``events.log`` line as a logged message (ULog ``L``, :func:`event_messages`: Flight Review's
"Logged Messages", PlotJuggler's log view), so a flight's events sit on its time line.

Checked by hand on 2026-12-21 with the viewers' own code: PX4 Flight Review's page builder
(PX4/flight_review 26c87079, ``app/plot_app``: ``load_ulog_file``, ``PX4ULog``,
``generate_plots`` and the PID-analysis page, run headless with bokeh 3.8.2) draws the attitude,
rate, position (with setpoint), velocity, actuator, motor, FFT and PSD plots and the step responses
of a run's ``flight.ulg``; PlotJuggler's ULog parser (facontidavide/PlotJuggler ddcbd05b,
``plotjuggler_plugins/DataLoadULog/ulog_parser.cpp``, compiled alone) reads every topic, the
parameters and the logged messages. Neither is a dependency, and no test runs them.

Values are float32 as PX4 logs them (about 7 significant digits): the CSV from
:func:`ulog_columns` is the log's within float32 rounding (``t`` to the microsecond).

In (:func:`ulog_columns`): a ULog (PX4's or ours) to the DESIGN.md columns, one row per
``vehicle_angular_velocity`` sample, every other topic sampled and held (its last message at or
before the row's time, NaN before its first). ``roll pitch yaw`` (and ``_d``) are computed from the
quaternions (ZYX, :func:`offboard.control.so3.rot_to_euler`'s convention). ``t``: our own ULog's
``t`` (the ``offboard_t_offset_us`` info message); a PX4 ULog's timestamps in s, PX4's boot clock
(the vehicle time of a run folder's ``CLOCK`` event: log ``t`` + offset).
"""

from __future__ import annotations

import contextlib
import math
import os
import struct
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

__all__ = ["ULogError", "ULOG_MAGIC", "TOPICS", "NAV_STATE", "write_ulog", "run_to_ulog", "ulog_columns",
           "REQUIRED_TOPICS", "motor_torque", "event_messages", "ULOG_PARAMETERS", "EVENT_LEVEL", "ulog_to_csv",
           "is_ulog", "quat_from_euler", "euler_from_quat"]

#: The file's first 7 bytes (then the version byte, 1).
ULOG_MAGIC = b"ULog\x01\x12\x35"

_NP = {"uint64_t": "<u8", "int64_t": "<i8", "uint32_t": "<u4", "int32_t": "<i4", "uint16_t": "<u2",
       "int16_t": "<i2", "uint8_t": "u1", "int8_t": "i1", "bool": "u1", "float": "<f4", "double": "<f8"}

_TS = [("uint64_t", 0, "timestamp"), ("uint64_t", 0, "timestamp_sample")]

#: Topic -> fields ``(ULog type, array length or 0, name)``: PX4's names and types (msg/*.msg,
#: upstream main 02e73e3b), the ones this writer fills, in the .msg's order (a field the log has
#: nothing for, e.g. ``xyz_derivative``, is left out: a ULog names its fields, readers look
#: them up by name; about 470 bytes a row instead of 540).
TOPICS: dict[str, list[tuple[str, int, str]]] = {
    "vehicle_attitude": _TS + [("float", 4, "q")],
    "vehicle_local_position": _TS + [
        ("bool", 0, "xy_valid"), ("bool", 0, "z_valid"), ("bool", 0, "v_xy_valid"), ("bool", 0, "v_z_valid"),
        ("float", 0, "x"), ("float", 0, "y"), ("float", 0, "z"), ("float", 0, "vx"), ("float", 0, "vy"),
        ("float", 0, "vz"), ("float", 0, "heading"), ("bool", 0, "xy_global"), ("bool", 0, "z_global")],
    "vehicle_angular_velocity": _TS + [("float", 3, "xyz")],
    "vehicle_rates_setpoint": [("uint64_t", 0, "timestamp"), ("float", 0, "roll"), ("float", 0, "pitch"),
                               ("float", 0, "yaw"), ("float", 3, "thrust_body"), ("bool", 0, "reset_integral")],
    "vehicle_attitude_setpoint": [("uint64_t", 0, "timestamp"), ("float", 4, "q_d"), ("float", 3, "thrust_body")],
    "vehicle_thrust_setpoint": _TS + [("float", 3, "xyz")],
    "vehicle_torque_setpoint": _TS + [("float", 3, "xyz")],
    "actuator_motors": _TS + [("uint16_t", 0, "reversible_flags"), ("float", 12, "control")],
    "trajectory_setpoint": [("uint64_t", 0, "timestamp"), ("float", 3, "position"), ("float", 0, "yaw")],
    "vehicle_local_position_setpoint": [("uint64_t", 0, "timestamp"), ("float", 0, "x"), ("float", 0, "y"),
                                        ("float", 0, "z"), ("float", 0, "vx"), ("float", 0, "vy"),
                                        ("float", 0, "vz"), ("float", 0, "yaw")],
    "vehicle_status": [("uint64_t", 0, "timestamp"), ("uint64_t", 0, "armed_time"), ("uint64_t", 0, "takeoff_time"),
                       ("uint8_t", 0, "arming_state"), ("uint8_t", 0, "nav_state"), ("uint8_t", 0, "vehicle_type")],
    "vehicle_land_detected": [("uint64_t", 0, "timestamp"), ("bool", 0, "ground_contact"),
                              ("bool", 0, "maybe_landed"), ("bool", 0, "landed")],
}

#: Mode name (:func:`offboard.flight.transport.base.px4_mode_name`) -> PX4 ``nav_state``
#: (msg/versioned/VehicleStatus.msg ``NAVIGATION_STATE_*``).
NAV_STATE: dict[str, int] = {"MANUAL": 0, "ALTCTL": 1, "POSCTL": 2, "MISSION": 3, "HOLD": 4, "RTL": 5,
                             "ACRO": 10, "DESCEND": 12, "TERMINATION": 13, "OFFBOARD": 14, "STABILIZED": 15,
                             "TAKEOFF": 17, "LAND": 18, "FOLLOW": 19, "PRECLAND": 20}
_NAV_NAME = {v: k for k, v in NAV_STATE.items()}
_NAV_UNKNOWN = 255

#: Phases of the runner (:class:`offboard.flight.plan.Phase`) in which the vehicle flies (the
#: runner's ``FLYING`` and the aborts'); the rest are ``landed`` in vehicle_land_detected.
_AIRBORNE = ("TAKEOFF", "SETTLE", "EXPERIMENT", "LAND", "ABORT_HOLD", "ABORT_LAND")
#: Phases before arming and after disarming (``arming_state`` DISARMED).
_DISARMED = ("CONNECT", "PREFLIGHT", "PRESTREAM", "ARM", "DISARMED", "")
_ROW_TOPICS = ("vehicle_attitude", "vehicle_local_position", "vehicle_angular_velocity", "vehicle_rates_setpoint",
               "vehicle_attitude_setpoint", "vehicle_thrust_setpoint", "vehicle_torque_setpoint", "actuator_motors",
               "trajectory_setpoint", "vehicle_local_position_setpoint")
_EVENT_TOPICS = ("vehicle_status", "vehicle_land_detected")

#: Topics :func:`ulog_columns` cannot do without (the rows and the state).
REQUIRED_TOPICS = ("vehicle_angular_velocity", "vehicle_attitude", "vehicle_local_position")


class ULogError(ValueError):
    """A ULog that cannot be written or read as a flight; ``str`` is one line naming the file and
    the topic or the reason."""


# ---- rotations, vectorized ---------------------------------------------------------------------
def quat_from_euler(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Quaternions ``(w, x, y, z)`` (N x 4) of ``Rz(yaw) Ry(pitch) Rx(roll)`` (the ZYX convention of
    :func:`offboard.control.so3.euler_to_rot`), angles in rad; NaN in, NaN out."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.column_stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def euler_from_quat(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch, yaw (rad) of quaternions ``q`` (N x 4, ``w, x, y, z``, normalized first), as
    :func:`offboard.control.so3.rot_to_euler` of their rotation matrices."""
    q = np.asarray(q, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    r20 = 2 * (x * z - w * y)
    r21, r22 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    r10, r00 = 2 * (x * y + w * z), 1 - 2 * (y * y + z * z)
    return np.arctan2(r21, r22), np.arcsin(np.clip(-r20, -1.0, 1.0)), np.arctan2(r10, r00)


# ---- writing -----------------------------------------------------------------------------------
def _msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


@contextlib.contextmanager
def _replacing(dest: Path, mode: str):
    """A file object on ``.<dest>.tmp`` that replaces ``dest`` when the block ends; on any error
    (a full disk) the temporary file is removed and ``dest`` left as it was."""
    tmp = dest.with_name(f".{dest.name}.tmp")
    try:
        with (open(tmp, "wb") if mode == "wb" else open(tmp, "w", encoding="utf-8", newline="")) as fh:
            yield fh
        os.replace(tmp, dest)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def _info(key_type: str, key: str, value) -> bytes:
    k = f"{key_type} {key}".encode("utf-8")
    if key_type.startswith("char["):
        v = value
    else:
        v = struct.pack("<" + {"int32_t": "i", "int64_t": "q", "uint32_t": "I", "float": "f"}[key_type], value)
    return _msg(b"I", struct.pack("<B", len(k)) + k + v)


def _info_str(key: str, value: str) -> bytes:
    v = value.encode("utf-8")[:200]
    return _info(f"char[{len(v)}]", key, v)


def _dtype(fields: Sequence[tuple[str, int, str]], msg_id: bool = True) -> np.dtype:
    """Packed little-endian record of one data message: ``size, type, msg_id`` then the fields."""
    spec: list = [("_size", "<u2"), ("_type", "u1"), ("_msg_id", "<u2")] if msg_id else []
    for typ, n, name in fields:
        spec.append((name, _NP[typ], (n,)) if n else (name, _NP[typ]))
    return np.dtype(spec)


def _f32(a: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: +-inf, as PX4 would hold it
        return np.asarray(a, dtype=float).astype(np.float32)


def _flag(a: np.ndarray) -> np.ndarray:
    return np.isfinite(np.asarray(a, dtype=float)).astype(np.uint8)


def _col(cols: Mapping[str, np.ndarray], name: str, n: int) -> np.ndarray:
    c = cols.get(name)
    return np.full(n, np.nan) if c is None else np.asarray(c, dtype=float)


def write_ulog(path: str | Path, columns: Mapping[str, np.ndarray], *, torque: np.ndarray | None = None,
               info: Mapping[str, str] | None = None, parameters: Mapping[str, float] | None = None,
               messages: Sequence[tuple[float, int, str]] | None = None) -> dict:
    """Write the log's columns as a PX4 ULog (see the module doc).

    Parameters
    ----------
    path : path
        The ``.ulg`` to write (atomically: a temporary file renamed).
    columns : mapping
        Column -> 1-D array, as :func:`offboard.flight.export.read_timeseries` gives them (``t`` in
        s, the DESIGN.md columns, ``mode`` / ``phase`` as strings, any extras).
    torque : ndarray (N x 3), optional
        The commanded normalized torque for ``vehicle_torque_setpoint`` (default ``tau_x..z``).
    info : mapping, optional
        Extra ``char[]`` info messages (``sys_name`` ... are set).
    parameters : mapping, optional
        Parameters written as ULog parameter messages: an ``int`` as PX4's INT32 parameters
        (``int32_t``, e.g. ``MAV_TYPE``), anything else as ``float``.
    messages : sequence of (t, level, text), optional
        Logged messages (ULog ``L``: what Flight Review lists under "Logged Messages"), ``t`` on
        the columns' clock (s), ``level`` PX4's 0 (emergency) .. 7 (debug), 6 = info, 4 = warning.

    Returns
    -------
    dict
        ``rows``, ``bytes``, ``topics`` (names), ``t_offset_us``.
    """
    t = np.asarray(columns["t"], dtype=float)
    keep = np.isfinite(t)
    if keep.all():  # every row (a flight's log): the columns as they are, no copy (peak memory, issue 16)
        cols = {k: np.asarray(v) for k, v in columns.items()}
    else:
        cols = {k: np.asarray(v)[keep] for k, v in columns.items()}
        t = t[keep]
    n = int(t.size)
    if n == 0:
        raise ULogError(f"{path}: no row with a finite t: nothing to write")
    t_us = np.round(t * 1e6).astype(np.int64)
    offset = int(max(0, -int(t_us.min())))
    ts = (t_us + offset).astype(np.uint64)
    mode = np.asarray(cols.get("mode", np.full(n, "")), dtype=str)
    phase = np.asarray(cols.get("phase", np.full(n, "")), dtype=str)
    modes = sorted(set(mode.tolist()))
    phases = sorted(set(phase.tolist()))
    from .columns import DESIGN_COLUMNS, STRING_COLUMNS

    extras = [c for c in cols if c not in DESIGN_COLUMNS and c not in STRING_COLUMNS]
    topics = dict(TOPICS)
    topics["offboard_log"] = [("uint64_t", 0, "timestamp"), ("uint8_t", 0, "phase"), ("uint8_t", 0, "mode")] + \
        [("float", 0, c) for c in extras]
    if len(modes) > 255 or len(phases) > 255:
        raise ULogError(f"{path}: more than 255 distinct modes or phases")
    ids = {name: i for i, name in enumerate(topics)}
    row_topics = list(_ROW_TOPICS) + ["offboard_log"]
    # one record per row holding every per-row topic's message, back to back
    sub = {name: _dtype(topics[name]) for name in topics}
    row = np.zeros(n, dtype=np.dtype([(name, sub[name]) for name in row_topics]))
    for name in row_topics:
        rec = row[name]
        rec["_size"] = sub[name].itemsize - 3
        rec["_type"] = ord("D")
        rec["_msg_id"] = ids[name]
        rec["timestamp"] = ts
        if "timestamp_sample" in (sub[name].names or ()):
            rec["timestamp_sample"] = ts
    c = lambda name: _col(cols, name, n)  # noqa: E731
    thrust = c("thrust")
    tb = np.column_stack([np.zeros(n), np.zeros(n), -thrust])
    va = row["vehicle_attitude"]
    va["q"] = _f32(np.column_stack([c("qw"), c("qx"), c("qy"), c("qz")]))
    lp = row["vehicle_local_position"]
    for f in ("x", "y", "z", "vx", "vy", "vz"):
        lp[f] = _f32(c(f))
    lp["heading"] = _f32(c("yaw"))
    lp["xy_valid"] = _flag(c("x")) & _flag(c("y"))
    lp["z_valid"] = _flag(c("z"))
    lp["v_xy_valid"] = _flag(c("vx")) & _flag(c("vy"))
    lp["v_z_valid"] = _flag(c("vz"))
    av = row["vehicle_angular_velocity"]
    av["xyz"] = _f32(np.column_stack([c("p"), c("q"), c("r")]))
    rs = row["vehicle_rates_setpoint"]
    rs["roll"], rs["pitch"], rs["yaw"] = _f32(c("p_d")), _f32(c("q_d")), _f32(c("r_d"))
    rs["thrust_body"] = _f32(tb)
    ats = row["vehicle_attitude_setpoint"]
    ats["q_d"] = _f32(quat_from_euler(c("roll_d"), c("pitch_d"), c("yaw_d")))
    ats["thrust_body"] = _f32(tb)
    row["vehicle_thrust_setpoint"]["xyz"] = _f32(tb)
    tq = np.column_stack([c("tau_x"), c("tau_y"), c("tau_z")]) if torque is None else np.asarray(torque)[keep]
    row["vehicle_torque_setpoint"]["xyz"] = _f32(tq)
    am = row["actuator_motors"]
    motors = np.full((n, 12), np.nan)
    for i in range(4):
        motors[:, i] = c(f"motor{i + 1}")
    am["control"] = _f32(motors)
    tsp = row["trajectory_setpoint"]
    tsp["position"] = _f32(np.column_stack([c("x_d"), c("y_d"), c("z_d")]))
    tsp["yaw"] = _f32(c("yaw_sp"))
    lps = row["vehicle_local_position_setpoint"]  # what Flight Review draws beside the position
    lps["x"], lps["y"], lps["z"] = _f32(c("x_d")), _f32(c("y_d")), _f32(c("z_d"))
    lps["vx"] = lps["vy"] = lps["vz"] = np.float32(np.nan)  # not logged: NaN, PX4's "not set"
    lps["yaw"] = _f32(c("yaw_sp"))
    ol = row["offboard_log"]
    ol["phase"] = np.searchsorted(np.array(phases), phase) if phases else 0
    ol["mode"] = np.searchsorted(np.array(modes), mode) if modes else 0
    for f in extras:
        ol[f] = _f32(c(f))
    # event topics: the first row and every change of mode or phase
    change = np.ones(n, dtype=bool)
    change[1:] = (mode[1:] != mode[:-1]) | (phase[1:] != phase[:-1])
    ev_idx = np.nonzero(change)[0]
    landed = ~np.isin(phase, list(_AIRBORNE))
    armed = ~np.isin(phase, list(_DISARMED))
    armed_at = int(ts[np.argmax(armed)]) if armed.any() else 0
    air_at = int(ts[np.argmax(~landed)]) if (~landed).any() else 0
    vs = np.zeros(ev_idx.size, dtype=sub["vehicle_status"])
    vs["_size"], vs["_type"], vs["_msg_id"] = sub["vehicle_status"].itemsize - 3, ord("D"), ids["vehicle_status"]
    vs["timestamp"] = ts[ev_idx]
    vs["armed_time"], vs["takeoff_time"] = armed_at, air_at
    vs["arming_state"] = np.where(armed[ev_idx], 2, 1)  # ARMING_STATE_ARMED / _DISARMED
    vs["nav_state"] = [NAV_STATE.get(m, _NAV_UNKNOWN) for m in mode[ev_idx]]
    vs["vehicle_type"] = 1  # VEHICLE_TYPE_ROTARY_WING
    ld = np.zeros(ev_idx.size, dtype=sub["vehicle_land_detected"])
    ld["_size"], ld["_type"], ld["_msg_id"] = (sub["vehicle_land_detected"].itemsize - 3, ord("D"),
                                               ids["vehicle_land_detected"])
    ld["timestamp"] = ts[ev_idx]
    ld["landed"] = ld["ground_contact"] = ld["maybe_landed"] = landed[ev_idx]
    events = [vs[i].tobytes() + ld[i].tobytes() for i in range(ev_idx.size)]

    head = bytearray(ULOG_MAGIC + b"\x01" + struct.pack("<Q", int(ts[0])))
    head += _msg(b"B", bytes(16) + bytes(24))  # flag bits: no compat / incompat flags, no appended data
    for name, fields in topics.items():
        body = "".join(f"{typ}[{k}] {f};" if k else f"{typ} {f};" for typ, k, f in fields)
        head += _msg(b"F", f"{name}:{body}".encode("utf-8"))
    from offboard import __version__

    meta = {"sys_name": "offboard", "ver_hw": "OFFBOARD_LOG", "ver_sw": str(__version__),
            "offboard_phases": ",".join(phases), "offboard_modes": ",".join(modes)}
    meta.update(info or {})
    for k, v in meta.items():
        head += _info_str(k, str(v))
    head += _info("int32_t", "offboard_t_offset_us", offset) if offset < 2**31 else b""
    for pname, pval in (parameters or {}).items():
        if isinstance(pval, bool) or not isinstance(pval, (int, float)) or not math.isfinite(float(pval)):
            continue
        if isinstance(pval, int) and -2**31 <= pval < 2**31:  # PX4's INT32 parameters (MAV_TYPE ...)
            kb = f"int32_t {pname}".encode("utf-8")
            head += _msg(b"P", struct.pack("<B", len(kb)) + kb + struct.pack("<i", pval))
        else:
            kb = f"float {pname}".encode("utf-8")
            head += _msg(b"P", struct.pack("<B", len(kb)) + kb + struct.pack("<f", float(pval)))
    for name in topics:
        head += _msg(b"A", struct.pack("<BH", 0, ids[name]) + name.encode("utf-8"))
    # logged messages ('L': PX4's log_level '0'..'7', timestamp, text) at their rows: each before the
    # first row at or after its time
    for t_msg, level, text in messages or ():
        if not math.isfinite(t_msg):
            continue
        i = int(np.searchsorted(t, t_msg, side="left"))
        us = int(round(t_msg * 1e6)) + offset
        m = _msg(b"L", struct.pack("<BQ", 0x30 + max(0, min(7, int(level))), max(0, us)) + text.encode("utf-8")[:1000])
        events.append(m)
        ev_idx = np.append(ev_idx, min(i, n))
    order = np.argsort(ev_idx, kind="stable")
    dest = Path(path)
    raw = row.view(np.uint8)  # the records' bytes, without a copy (row.tobytes() doubled the peak)
    size = row.dtype.itemsize
    with _replacing(dest, "wb") as fh:
        fh.write(head)
        start = 0
        for k in order.tolist():  # each event before its row's messages
            i = int(ev_idx[k])
            fh.write(raw[start * size:i * size])
            fh.write(events[k])
            start = i
        fh.write(raw[start * size:])
    return {"rows": n, "bytes": dest.stat().st_size, "topics": list(topics), "t_offset_us": offset}


def run_to_ulog(run: str | Path, out: str | Path | None = None) -> dict:
    """Write ``RUN/flight.ulg`` (or ``out``) from the run folder's ``timeseries.csv`` and ``meta.json``.

    In body-rate mode (``tau_x..z`` NaN) ``vehicle_torque_setpoint`` holds the torque of
    ``motor1..4`` through the run airframe's X allocation (as ``offboard identify`` computes it from
    the run folder). Returns :func:`write_ulog`'s dict plus ``path`` and ``seconds`` (the time taken).
    """
    import time

    from .export import _json, _run_folder, read_timeseries

    t0 = time.perf_counter()
    folder, ts_path = _run_folder(run)
    _, cols, _ = read_timeseries(ts_path)
    meta = _json(folder / "meta.json") or {}
    n = cols["t"].size
    if not np.isfinite(cols["t"]).any():  # a flight that logged no row: no ULog, nothing said
        return {"rows": 0, "bytes": 0, "topics": [], "t_offset_us": 0, "path": None,
                "seconds": time.perf_counter() - t0}
    tau = np.column_stack([_col(cols, f"tau_{a}", n) for a in "xyz"])
    torque = None
    af = meta.get("airframe")
    if n and np.mean(np.isfinite(tau).all(axis=1)) < 0.5 and isinstance(af, dict) and all(
            f"motor{i}" in cols for i in range(1, 5)):
        torque, _ = body_rate_torque(cols, meta, str(folder / "meta.json"))
    info = {"offboard_run": folder.name}
    for k in ("transport", "link", "mock"):
        if k in meta:
            info[f"offboard_{k}"] = str(meta[k])
    from .export import MAX_SIDE_FILE_BYTES, _open_regular

    try:
        with _open_regular(folder / "events.log", MAX_SIDE_FILE_BYTES) as fh:
            lines = fh.read(MAX_SIDE_FILE_BYTES).decode("utf-8", errors="replace").splitlines()
    except (OSError, ValueError):  # no events.log (or not a regular file): the rows alone
        lines = []
    res = write_ulog(Path(out) if out is not None else folder / "flight.ulg", cols, torque=torque, info=info,
                     parameters=ULOG_PARAMETERS, messages=event_messages(lines))
    res["path"] = str(Path(out) if out is not None else folder / "flight.ulg")
    res["seconds"] = time.perf_counter() - t0
    return res


#: Parameters every ULog of ours carries: ``MAV_TYPE`` 2 (MAV_TYPE_QUADROTOR, INT32 as PX4's), from
#: which Flight Review and pyulog's ``PX4ULog.get_mav_type`` name the vehicle.
ULOG_PARAMETERS: dict[str, int] = {"MAV_TYPE": 2}

#: events.log states -> PX4 log level (ULog ``L``: 3 error, 4 warning, 5 notice, 6 info, 7 debug).
EVENT_LEVEL: dict[str, int] = {"FAILED": 3, "ABORTED": 3, "LOST": 3, "TRACEBACK": 3, "WARNING": 4,
                               "REALTIME": 4, "INTERRUPT": 5, "CLOCK": 7}


def event_messages(lines: Sequence[str]) -> list[tuple[float, int, str]]:
    """``events.log`` lines (``ISO-time  t  STATE  text``, :mod:`offboard.flight.log`) as ULog
    logged messages ``(t, level, "STATE text")`` (levels :data:`EVENT_LEVEL`, else 6 = info); a
    line that does not parse is skipped (the events log is the record, this is a view of it)."""
    out = []
    for line in lines:
        parts = line.split(None, 3)
        if len(parts) < 3:
            continue
        try:
            t = float(parts[1])
        except ValueError:
            continue
        if not math.isfinite(t):
            continue
        state = parts[2]
        out.append((t, EVENT_LEVEL.get(state, 6), " ".join(parts[2:])))
    return out


def motor_torque(M: np.ndarray, af_dict: dict, source: str = "airframe") -> np.ndarray:
    """Normalized torque (N x 3) of rotor commands ``M`` (N x 4, fractions of ``T_max``, PX4's
    rotor order) through the airframe's X allocation: ``tau = B[1:] (T_max M) / torque_unit``
    (Eq. (2.11), :class:`offboard.control.allocation.XAllocation`'s mixing matrix); a row with a
    non-finite command is NaN.

    Raises
    ------
    offboard.vehicles.airframe.AirframeError
        ``af_dict`` is not an airframe.
    """
    from offboard.control.allocation import XAllocation
    from offboard.vehicles.airframe import airframe_from_dict

    af = airframe_from_dict(af_dict, source=source)
    alloc = XAllocation(af.arm, af.k_yaw, af.T_max, af.saturation, mass=af.mass, g=af.g)
    M = np.asarray(M, dtype=float)
    out = (M * af.T_max) @ alloc.B[1:].T / af.torque_unit
    out[~np.all(np.isfinite(M), axis=1)] = np.nan
    return out


#: PX4's default ``MC_YAW_TQ_CUTOFF``, Hz (the yaw torque low-pass of mc_rate_control)
_PX4_YAW_TQ_CUTOFF = 2.0


def mock_loop_rate(meta: dict) -> float | None:
    """The rate loop's rate (Hz) of the vehicle a run folder flew: the mock's ``--physics-rate``
    (default 1000: its rate PID runs every physics step) when ``meta`` says mock, else None
    (unknown: PX4 runs it at ``IMU_GYRO_RATEMAX``, which the run folder does not record)."""
    if not meta.get("mock"):
        return None
    argv = (meta.get("mock_fcu") or {}).get("argv") if isinstance(meta.get("mock_fcu"), dict) else None
    rate = 1000.0
    if isinstance(argv, list):
        for i, a in enumerate(argv[:-1]):
            if a == "--physics-rate":
                try:
                    rate = float(argv[i + 1])
                except ValueError:
                    pass
    return rate if rate > 0.0 and math.isfinite(rate) else None


def body_rate_torque(cols: dict, meta: dict, source: str = "meta.json",
                     loop_rate_hz: float | None = None) -> tuple[np.ndarray, str]:
    """The commanded torque (N x 3) of a body-rate run folder's rows, and a note of how it was made.

    ``motor1..4`` through the run airframe's X allocation (:func:`motor_torque`); with the log's
    ``motors_age_ms`` (the outputs' age at the row's state, vehicle time) the outputs are first lined up with the rows'
    sample intervals (:func:`offboard.ident.intersample.align_outputs`), and for a rate loop faster
    than the log (``loop_rate_hz``; default :func:`mock_loop_rate`, 0: off) corrected to each
    interval's mean torque (:func:`offboard.ident.intersample.intersample_correction`) with the run
    airframe's rate gains (those the mock flies unless its parameters were changed). Without
    ``motors_age_ms`` (older logs, MAVSDK) the outputs stay as they arrived, taken as the last of their
    interval. ``offboard identify`` and ``flight.ulg``'s ``vehicle_torque_setpoint`` use this.
    """
    from offboard.ident.intersample import align_outputs, intersample_correction
    from offboard.vehicles.airframe import airframe_from_dict

    af_dict = meta.get("airframe")
    n = cols["t"].size
    M = np.column_stack([np.asarray(cols[f"motor{i}"], dtype=float) for i in range(1, 5)])
    t = np.asarray(cols["t"], dtype=float)
    age = cols.get("motors_age_ms")
    off = None
    notes = []
    if age is not None and n and np.mean(np.isfinite(age)) > 0.5:
        M, off = align_outputs(t, t - 1e-3 * np.asarray(age, dtype=float), M)
        notes.append("aligned by their own vehicle time (motors_age_ms)")
    u = motor_torque(M, af_dict, source)
    rate = mock_loop_rate(meta) if loop_rate_hz is None else float(loop_rate_hz)
    if rate and rate > 0.0 and n > 2:
        tf = t[np.isfinite(t)]
        dt = float(np.median(np.diff(tf))) if tf.size > 2 else math.nan
        if math.isfinite(dt) and dt > 0.0 and 1.0 / rate < dt - 1e-9:
            af = airframe_from_dict(af_dict, source=source)
            w = np.column_stack([np.asarray(cols[c], dtype=float) for c in ("p", "q", "r")])
            good = np.all(np.isfinite(w), axis=1)
            cutoff = float(af.params.get("MC_YAW_TQ_CUTOFF", _PX4_YAW_TQ_CUTOFF))
            corr = intersample_correction(u, np.where(good[:, None], w, 0.0), dt, af.rate_gains(), 1.0 / rate,
                                          stamp_offset=off, yaw_cutoff_hz=cutoff)
            u = np.where(good[:, None] & np.isfinite(corr), corr, u)
            notes.append(f"corrected to each {dt * 1e3:.3g} ms interval's mean torque "
                         f"(rate loop {rate:g} Hz, the run airframe's gains)")
    return u, ("; " + ", ".join(notes)) if notes else ""


def is_ulog(path: str | Path) -> bool:
    """A regular file whose first bytes are the ULog magic (:data:`ULOG_MAGIC`)."""
    try:
        p = Path(path)
        if not p.is_file():
            return False
        with open(p, "rb") as fh:
            return fh.read(len(ULOG_MAGIC)) == ULOG_MAGIC
    except OSError:
        return False


# ---- reading -----------------------------------------------------------------------------------
def _hold(t_rows: np.ndarray, t_src: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``v`` at ``t_rows``: the last sample at or before each time (NaN before the first)."""
    i = np.searchsorted(t_src, t_rows, side="right") - 1
    out = np.asarray(v, dtype=float)[np.clip(i, 0, None)]
    out[i < 0] = np.nan
    return out


def ulog_columns(path: str | Path) -> tuple[list[str], dict[str, np.ndarray], list[str]]:
    """A ULog (PX4's or one :func:`write_ulog` wrote) as our log's columns (see the module doc).

    Returns
    -------
    (header, columns, missing)
        The DESIGN.md columns then the extras (``tau_x..z``, ``phase`` and ``offboard_log``'s
        columns when present), column -> array, and the optional topics the log lacks (their
        columns are NaN).

    Raises
    ------
    ULogError
        Not a readable ULog, or one of :data:`REQUIRED_TOPICS` (or a field of it) missing.
    """
    from .columns import DESIGN_COLUMNS

    try:
        from pyulog import ULog
    except ImportError:  # pragma: no cover - a dependency
        raise ULogError("reading a ULog needs pyulog (pip install 'pyulog>=1.0,<2')") from None
    p = Path(path)
    wanted = list(TOPICS) + ["offboard_log"]
    try:
        ulog = ULog(str(p), wanted)
    except Exception as exc:  # pyulog raises many kinds on a damaged file
        raise ULogError(f"{p}: not a readable ULog: {' '.join(str(exc).split()) or type(exc).__name__}") from None
    data: dict[str, dict] = {}
    for d in ulog.data_list:
        if d.multi_id == 0 and d.name not in data and len(d.data.get("timestamp", ())) > 0:
            data[d.name] = d.data
    for name in REQUIRED_TOPICS:
        if name not in data:
            raise ULogError(f"{p}: topic {name}: missing (needed for the rows and the state)")

    def need(topic: str, *fields: str) -> dict:
        d = data[topic]
        for f in fields:
            if f not in d:
                raise ULogError(f"{p}: topic {topic}: field {f} missing")
        return d

    av = need("vehicle_angular_velocity", "xyz[0]", "xyz[1]", "xyz[2]")
    t_rows = av["timestamp"].astype(np.int64)
    order = np.argsort(t_rows, kind="stable")
    t_rows = t_rows[order]
    n = t_rows.size
    info = ulog.msg_info_dict
    off = info.get("offboard_t_offset_us")
    t0 = int(off) if isinstance(off, (int, np.integer)) else 0  # PX4's: t = its boot clock
    cols: dict[str, np.ndarray] = {"t": (t_rows - t0) * 1e-6}
    missing: list[str] = []

    def get(topic: str, field: str) -> np.ndarray:
        d = data.get(topic)
        if d is None or field not in d:
            return np.full(n, np.nan)
        ts = d["timestamp"].astype(np.int64)
        o = np.argsort(ts, kind="stable")
        return _hold(t_rows, ts[o], d[field].astype(float)[o])

    for name in TOPICS:
        if name not in data:
            missing.append(name)
    need("vehicle_attitude", "q[0]", "q[1]", "q[2]", "q[3]")
    need("vehicle_local_position", "x", "y", "z", "vx", "vy", "vz")
    for c_, f in (("x", "x"), ("y", "y"), ("z", "z"), ("vx", "vx"), ("vy", "vy"), ("vz", "vz")):
        cols[c_] = get("vehicle_local_position", f)
    for c_, i in (("x_d", 0), ("y_d", 1), ("z_d", 2)):
        cols[c_] = get("trajectory_setpoint", f"position[{i}]")
    q = np.column_stack([get("vehicle_attitude", f"q[{i}]") for i in range(4)])
    for i, c_ in enumerate(("qw", "qx", "qy", "qz")):
        cols[c_] = q[:, i]
    cols["roll"], cols["pitch"], cols["yaw"] = euler_from_quat(q)
    qd = np.column_stack([get("vehicle_attitude_setpoint", f"q_d[{i}]") for i in range(4)])
    cols["roll_d"], cols["pitch_d"], cols["yaw_d"] = euler_from_quat(qd)
    for i, c_ in enumerate(("p", "q", "r")):
        cols[c_] = av[f"xyz[{i}]"].astype(float)[order]
    for c_, f in (("p_d", "roll"), ("q_d", "pitch"), ("r_d", "yaw")):
        cols[c_] = get("vehicle_rates_setpoint", f)
    cols["thrust"] = -get("vehicle_thrust_setpoint", "xyz[2]")
    for i in range(4):
        cols[f"motor{i + 1}"] = get("actuator_motors", f"control[{i}]")
    ol = data.get("offboard_log")
    if ol is not None:
        modes = str(info.get("offboard_modes", "")).split(",")
        phases = str(info.get("offboard_phases", "")).split(",")
        idx_m = get("offboard_log", "mode")
        idx_p = get("offboard_log", "phase")
        cols["mode"] = np.array([modes[int(k)] if np.isfinite(k) and int(k) < len(modes) else "" for k in idx_m])
        cols["phase"] = np.array([phases[int(k)] if np.isfinite(k) and int(k) < len(phases) else "" for k in idx_p])
    else:
        nav = get("vehicle_status", "nav_state")
        cols["mode"] = np.array([_NAV_NAME.get(int(k), f"NAV_STATE_{int(k)}") if np.isfinite(k) else "" for k in nav])
    for i, a in enumerate("xyz"):
        cols[f"tau_{a}"] = get("vehicle_torque_setpoint", f"xyz[{i}]")
    if ol is not None:  # the log's own columns (tau_x..z as logged: NaN in body-rate mode)
        for f in ol:
            if f not in ("timestamp", "phase", "mode"):
                cols[f] = get("offboard_log", f)
    header = list(DESIGN_COLUMNS) + [c_ for c_ in cols if c_ not in DESIGN_COLUMNS]
    return header, {h: cols[h] for h in header}, missing


def ulog_to_csv(path: str | Path, out: str | Path | None = None) -> tuple[Path, int, list[str]]:
    """Write :func:`ulog_columns` of a ULog as our CSV (``t`` to the microsecond, the float32
    values with 9 significant digits, which round-trip them; the header as ``timeseries.csv``'s,
    so :func:`offboard.flight.export.read_run` and ``offboard plot`` read it).

    Parameters
    ----------
    path : path
        The ULog.
    out : path, optional
        The CSV (default ``<ULog's folder>/<ULog's stem>/timeseries.csv``: a run folder
        ``offboard plot`` takes). Written atomically.

    Returns
    -------
    (Path, int, list of str)
        The CSV, its rows, the optional topics the ULog lacks.
    """
    import csv

    from .columns import STRING_COLUMNS

    p = Path(path)
    header, cols, missing = ulog_columns(p)
    dest = Path(out) if out is not None else p.with_suffix("") / "timeseries.csv"
    n = cols["t"].size
    text: list[list[str]] = []
    for c in header:
        v = cols[c]
        if c in STRING_COLUMNS:
            text.append([str(x) for x in v])
        elif c == "t":
            text.append([f"{x:.6f}" for x in v])
        else:
            text.append([f"{x:.9g}" if np.isfinite(x) else ("nan" if np.isnan(x) else ("inf" if x > 0 else "-inf"))
                         for x in v.tolist()])
    dest.parent.mkdir(parents=True, exist_ok=True)
    with _replacing(dest, "w") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(header)
        if n:
            w.writerows(zip(*text))
    return dest, n, missing
