"""offboard identify on PX4 ULogs: a ULog written here in PX4's format (the message layout of
PX4's ULog specification, then re-written by pyulog's own writer, ``ULog.write_ulog``), whose
torque and rate come from the project's physics under PX4's rate loop (offboard.ident.sim);
and the bad ones: a missing topic, a too-low logging rate, a damaged file (one line, exit 2,
nothing written)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

pyulog = pytest.importorskip("pyulog")

from offboard.cli import main  # noqa: E402
from offboard.ident import prbs  # noqa: E402
from offboard.ident.sim import closed_loop_experiment  # noqa: E402
from offboard.vehicles.airframe import load_airframe  # noqa: E402

DT = 0.004


def _msg(kind: str, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(path: Path, topics: dict, t0_us: int = 1_000_000) -> None:
    """A minimal ULog (PX4 docs, "ULog File Format"): header, flag bits, formats, info, subscriptions, data.

    ``topics``: name -> (fields [(type, name)], rows [tuple of values, timestamp first]).
    """
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", t0_us))
    out += _msg("B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0))
    codes = {"uint64_t": "Q", "float": "f", "bool": "?", "uint8_t": "B"}
    for name, (fields, _) in topics.items():
        out += _msg("F", (name + ":" + "".join(f"{t} {n};" for t, n in fields)).encode())
    key = b"char[7] sys_name"
    out += _msg("I", bytes([len(key)]) + key + b"PX4-SIH")
    items = []
    for msg_id, (name, (fields, rows)) in enumerate(topics.items()):
        out += _msg("A", struct.pack("<BH", 0, msg_id) + name.encode())
        fmt = "<" + "".join(codes[t.split("[")[0]] * (int(t.split("[")[1][:-1]) if "[" in t else 1)
                            for t, _ in fields)
        for row in rows:
            flat = []
            for v in row:
                flat.extend(v if isinstance(v, (list, tuple)) else [v])
            items.append((row[0], _msg("D", struct.pack("<H", msg_id) + struct.pack(fmt, *flat))))
    items.sort(key=lambda x: x[0])
    for _, b in items:
        out += b
    path.write_bytes(bytes(out))


def _flight_topics(rate_hz: float = 250.0, T: float = 30.0, drop=()):
    af = load_airframe()
    exc = np.column_stack([prbs(T, DT, 0.02, 0.5, seed=1), prbs(T, DT, 0.02, 0.5, seed=77),
                           prbs(T, DT, 0.02, 0.5, bits=10, seed=5)])
    d = closed_loop_experiment(af, exc, seed=4)
    t_us = (2_000_000 + np.arange(d["u"].shape[0]) * 4000).astype(int)
    step = max(1, int(round(250.0 / rate_hz)))
    vec = [("uint64_t", "timestamp"), ("float[3]", "xyz")]
    topics = {
        "vehicle_torque_setpoint": (vec, [(int(t), tuple(map(float, u))) for t, u in
                                          zip(t_us[::step], d["u"][::step])]),
        "vehicle_angular_velocity": (vec, [(int(t), tuple(map(float, y))) for t, y in
                                           zip(t_us[::step], d["y"][::step])]),
        "vehicle_rates_setpoint": ([("uint64_t", "timestamp"), ("float", "roll"), ("float", "pitch"),
                                    ("float", "yaw")],
                                   [(int(t), *map(float, r)) for t, r in zip(t_us[::step], d["r"][::step])]),
        "vehicle_land_detected": ([("uint64_t", "timestamp"), ("bool", "landed")],
                                  [(1_000_000, True), (1_500_000, False), (int(t_us[-1]) + 1000, False)]),
    }
    for k in drop:
        topics.pop(k)
    return topics


@pytest.fixture(scope="module")
def good_ulog(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ulog")
    raw = folder / "raw.ulg"
    write_ulog(raw, _flight_topics())
    # re-written by pyulog's own writer: what Flight Review / PlotJuggler open
    ul = pyulog.ULog(str(raw))
    path = folder / "sih_sysid.ulg"
    ul.write_ulog(str(path))
    return path


def test_pyulog_reads_the_written_ulog(good_ulog):
    ul = pyulog.ULog(str(good_ulog))
    names = {d.name for d in ul.data_list}
    assert {"vehicle_torque_setpoint", "vehicle_angular_velocity", "vehicle_rates_setpoint"} <= names
    tq = ul.get_dataset("vehicle_torque_setpoint").data
    assert len(tq["timestamp"]) == 7500 and np.median(np.diff(tq["timestamp"])) == 4000


def test_identify_ulog_roll_pitch_yaw(good_ulog, tmp_path, capsys):
    out = tmp_path / "af_ulog.toml"
    rc = main(["identify", str(good_ulog), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "vehicle_torque_setpoint" in text and "250.0 Hz" in text
    af = load_airframe(out)  # what mock-fcu --airframe, offboard tune and offboard fly load
    assert af.rotor_tau == 0.0
    for axis, dc_true in (("roll", 450.71 / 2.648), ("pitch", 450.71 / 2.648), ("yaw", 130.0 / 2.648)):
        P = af.plants[axis]
        dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
        assert abs(dc / dc_true - 1.0) < 0.05, (axis, dc)
        slow = float(np.max(np.linalg.eigvals(P.A).real))
        assert abs(slow / -2.648 - 1.0) < 0.05, (axis, slow)
    assert (tmp_path / "af_ulog.ident.json").is_file()


def _run_bad(path, tmp_path, capsys):
    out = tmp_path / "never.toml"
    rc = main(["identify", str(path), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert not out.exists() and not (tmp_path / "never.ident.json").exists()
    return err[0]


def test_missing_topic_is_named(tmp_path, capsys):
    p = tmp_path / "no_rate.ulg"
    write_ulog(p, _flight_topics(T=8.0, drop=("vehicle_angular_velocity",)))
    line = _run_bad(p, tmp_path, capsys)
    assert "topic vehicle_angular_velocity: missing" in line and str(p) in line


def test_missing_torque_is_named(tmp_path, capsys):
    p = tmp_path / "no_torque.ulg"
    write_ulog(p, _flight_topics(T=8.0, drop=("vehicle_torque_setpoint",)))
    line = _run_bad(p, tmp_path, capsys)
    assert "topic vehicle_torque_setpoint: missing" in line


def test_too_low_logging_rate_is_refused(tmp_path, capsys):
    p = tmp_path / "default_profile.ulg"
    write_ulog(p, _flight_topics(rate_hz=50.0, T=8.0))  # PX4's default profile: 50 Hz
    line = _run_bad(p, tmp_path, capsys)
    assert "logging rate too low: 50.0 Hz < 100 Hz" in line and "SDLOG_PROFILE" in line


def test_damaged_ulog_is_one_line(tmp_path, capsys):
    p = tmp_path / "cut.ulg"
    write_ulog(p, _flight_topics(T=8.0))
    data = p.read_bytes()
    p.write_bytes(data[:40] + b"\xff" * 200)
    line = _run_bad(p, tmp_path, capsys)
    assert str(p) in line
