"""ULog out and in (issue 18): every run folder of `offboard fly` holds flight.ulg, a PX4 ULog of
the flight written after it from the run folder (offboard.flight.ulog), read back by pyulog with
PX4's topic names, field names and types (checked against PX4's msg/*.msg when its source is
here); `offboard export ULOG --csv` turns it (or a PX4 ULog) into our CSV columns within float32
rounding, which `offboard plot` draws; `offboard identify` identifies from our ULog as from the
run folder. A PX4 ULog without the state topics is one line naming the topic, exit 2.

Before this change no run folder had a ULog and `offboard export` refused a .ulg ("no such
folder"): every test here failed.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.flight.export import read_run, read_timeseries
from offboard.flight.log import DESIGN_COLUMNS
from offboard.flight.ulog import TOPICS, euler_from_quat, quat_from_euler, ulog_columns, write_ulog

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard.cli"]
PX4_CUT = REPO / "tests" / "fixtures" / "ident" / "px4_sih_excitation_cut.ulg"
_src = os.environ.get("PX4_SITL_DIR")
PX4_MSG = (Path(_src).resolve().parents[1] / "msg") if _src else Path("/work/px4/PX4-Autopilot/msg")


def _cli(*args, timeout=300):
    return subprocess.run(OFFBOARD + [str(a) for a in args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(REPO)})


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """ident_roll (40 s PRBS on the roll rate, body-rate mode) flown lockstep on the mock."""
    logs = tmp_path_factory.mktemp("ulog") / "logs"
    p = _cli("fly", REPO / "flights" / "ident_roll.toml", "--mock", "--lockstep", "--logs", logs, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return Path(p.stdout.strip().splitlines()[-1])


def _msg_fields(topic: str) -> list[tuple[str, int, str]]:
    """PX4's fields of a topic from its msg/*.msg, as ULog types."""
    camel = "".join(w.capitalize() for w in topic.split("_"))
    path = next(iter(sorted(PX4_MSG.glob(f"**/{camel}.msg"))))
    types = {"float32": "float", "float64": "double", "bool": "bool", "char": "char"}
    out = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        m = re.match(r"([a-z0-9_]+)(?:\[(\d+)\])?\s+([a-z0-9_]+)\s*$", line)
        if not m:
            continue  # a constant (NAME = value) or blank
        t, n, name = m.groups()
        out.append((types.get(t, t + "_t"), int(n or 0), name))
    return out


def test_every_run_folder_holds_a_ulog_that_pyulog_reads_with_px4s_topics(run):
    from pyulog import ULog

    ulg = run / "flight.ulg"
    assert ulg.is_file()
    _, cols, _ = read_timeseries(run / "timeseries.csv")
    n = cols["t"].size
    u = ULog(str(ulg))
    data = {d.name: d.data for d in u.data_list}
    for name in TOPICS:
        assert name in data, name
    for name in ("vehicle_attitude", "vehicle_angular_velocity", "vehicle_local_position", "actuator_motors",
                 "vehicle_rates_setpoint", "vehicle_torque_setpoint", "trajectory_setpoint"):
        assert data[name]["timestamp"].size == n, name
    assert np.array_equal(data["vehicle_angular_velocity"]["timestamp"], np.round(cols["t"] * 1e6).astype(np.uint64))
    # the values are the log's, as float32
    for i, c in enumerate("pqr"):
        assert np.array_equal(data["vehicle_angular_velocity"][f"xyz[{i}]"], cols[c].astype(np.float32))
    for i, c in enumerate(("qw", "qx", "qy", "qz")):
        assert np.array_equal(data["vehicle_attitude"][f"q[{i}]"], cols[c].astype(np.float32))
    assert np.array_equal(data["actuator_motors"]["control[0]"], cols["motor1"].astype(np.float32), equal_nan=True)
    assert np.all(np.isnan(data["actuator_motors"]["control[4]"]))
    # body-rate mode: the torque setpoint is motor1..4 through the allocation, not NaN, while flying
    exp = np.asarray(cols["phase"]) == "EXPERIMENT"
    assert exp.sum() == 10000
    tq = data["vehicle_torque_setpoint"]["xyz[0]"][exp]
    assert np.all(np.isfinite(tq)) and 0.005 < np.std(tq) < 0.1
    # PX4's mode numbers and the landed flag at the changes
    vs = data["vehicle_status"]
    assert set(vs["nav_state"].tolist()) == {4, 14}  # HOLD (AUTO_LOITER), OFFBOARD
    ld = data["vehicle_land_detected"]
    assert ld["landed"][0] == 1 and 0 in ld["landed"].tolist() and ld["landed"][-1] == 1
    assert u.msg_info_dict["sys_name"] == "offboard" and u.msg_info_dict["offboard_run"] == run.name
    # the setpoint Flight Review draws beside the position; velocity not logged: NaN (PX4's "not set")
    lps = data["vehicle_local_position_setpoint"]
    assert np.array_equal(lps["x"], cols["x_d"].astype(np.float32), equal_nan=True)
    assert np.array_equal(lps["z"], cols["z_d"].astype(np.float32), equal_nan=True)
    assert np.all(np.isnan(lps["vx"]))
    # MAV_TYPE (INT32, quadrotor) names the vehicle; every events.log line is a logged message
    assert u.initial_parameters["MAV_TYPE"] == 2 and isinstance(u.initial_parameters["MAV_TYPE"], int)
    from pyulog.px4 import PX4ULog

    assert PX4ULog(u).get_mav_type() == "Quadrotor"
    events = (run / "events.log").read_text().splitlines()
    msgs = u.logged_messages
    assert len(msgs) == len(events) and len(msgs) >= 10
    assert msgs[0].message == " ".join(events[0].split()[2:]) and msgs[0].log_level_str() == "INFO"
    assert [m.message.split()[0] for m in msgs] == [e.split()[2] for e in events]
    t_ev = [float(e.split()[1]) for e in events]
    assert np.allclose([m.timestamp * 1e-6 for m in msgs], t_ev, atol=1e-6)
    warn = [m for m in msgs if m.message.startswith("WARNING")]
    assert all(m.log_level_str() == "WARNING" for m in warn)
    # size: about 470 bytes a row (offboard.flight.log.ULOG_BYTES_PER_ROW = 500 in the disk estimate)
    per_row = ulg.stat().st_size / n
    print(f"\nflight.ulg {ulg.stat().st_size} bytes, {n} rows, {per_row:.0f} bytes a row")
    assert 380 < per_row < 500


@pytest.mark.skipif(not PX4_MSG.is_dir(), reason="PX4 source (msg/*.msg) not here")
def test_the_ulog_topics_have_px4s_field_names_and_types_in_the_msg_order():
    for topic, fields in TOPICS.items():
        px4 = _msg_fields(topic)
        it = iter(px4)
        for f in fields:  # a subsequence of the .msg's fields, same type and array length
            assert any(f == g for g in it), (topic, f, px4)


def test_our_ulog_reads_back_as_the_log_within_float32(run):
    header, got, missing = ulog_columns(run / "flight.ulg")
    _, cols, _ = read_timeseries(run / "timeseries.csv")
    assert missing == []
    assert header[:len(DESIGN_COLUMNS)] == list(DESIGN_COLUMNS)
    assert set(cols) <= set(got)
    assert np.max(np.abs(got["t"] - cols["t"])) < 0.6e-6
    for c, v in cols.items():
        if c in ("mode", "phase"):
            assert np.array_equal(got[c], v), c
            continue
        assert np.array_equal(np.isnan(got[c]), np.isnan(v)), c
        ok = np.isfinite(v)
        # float32 (24-bit mantissa); the Euler angles go through float32 quaternions
        tol = 2e-6 if c in ("roll", "pitch", "yaw", "roll_d", "pitch_d", "yaw_d") else 6e-8
        err = np.max(np.abs(got[c][ok] - v[ok]) / np.maximum(1.0, np.abs(v[ok]))) if ok.any() else 0.0
        assert err < tol, (c, err)


def test_export_ulog_csv_round_trip_and_plot(run, tmp_path):
    out = tmp_path / "ours" / "timeseries.csv"
    p = _cli("export", run / "flight.ulg", "--csv", "--out", out)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip().splitlines()[-1] == str(out)
    back = read_run(out.parent)
    _, cols, _ = read_timeseries(run / "timeseries.csv")
    assert back.header[:len(DESIGN_COLUMNS)] == list(DESIGN_COLUMNS)
    assert back.rows == cols["t"].size
    for c in ("t", "x", "z", "qw", "p", "r_d", "thrust", "motor3", "exc_roll", "yaw", "tau_x"):
        a, b = back.columns[c], cols[c]
        assert np.array_equal(np.isnan(a), np.isnan(b)), c
        ok = np.isfinite(b)
        assert np.allclose(a[ok], b[ok], rtol=2e-6, atol=2e-6), c
    assert np.array_equal(back.columns["phase"], cols["phase"])
    p = _cli("plot", out.parent)
    assert p.returncode == 0, p.stderr
    assert {"attitude.png", "rotors.png"} <= {Path(x).name for x in p.stdout.split()}


def test_identify_from_our_ulog_as_from_the_run_folder(run, tmp_path):
    from offboard.cli import main

    res = {}
    for src in (run, run / "flight.ulg"):
        out = tmp_path / f"{src.name}.toml"
        assert main(["identify", str(src), "--axes", "roll", "--out", str(out)]) == 0
        ident = json.loads(out.with_suffix(".ident.json").read_text())["axes"]["roll"]
        res[src.suffix or "run"] = ident
    a, b = res["run"], res[".ulg"]
    print(f"\nrun folder DC {a['dc_gain']:.4f}, ULog DC {b['dc_gain']:.4f}; delay {a['delay_s']} / {b['delay_s']}")
    assert abs(b["dc_gain"] / a["dc_gain"] - 1) < 0.005
    assert a["order"] == b["order"] and abs(a["delay_s"] - b["delay_s"]) < 1e-9
    pa, pb = sorted(p[0] for p in a["poles_rad_s"]), sorted(p[0] for p in b["poles_rad_s"])
    assert np.allclose(pa, pb, rtol=0.005)
    assert abs(a["vaf_percent"] - b["vaf_percent"]) < 0.05


def test_a_px4_ulog_without_the_state_topics_is_one_line_naming_the_topic(tmp_path):
    p = _cli("export", PX4_CUT, "--csv", "--out", tmp_path / "x.csv")
    assert p.returncode == 2
    assert p.stderr.strip() == f"offboard export: error: {PX4_CUT}: topic vehicle_attitude: missing " \
                               "(needed for the rows and the state)", p.stderr
    assert not (tmp_path / "x.csv").exists()


def test_a_ulog_cut_off_mid_flight_exports_its_rows(tmp_path, run):
    raw = (run / "flight.ulg").read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(raw[:len(raw) // 2 + 7])  # a logger killed mid-message
    p = _cli("export", cut, "--csv")
    assert p.returncode == 0, p.stderr
    back = read_run(cut.with_suffix(""))
    _, cols, _ = read_timeseries(run / "timeseries.csv")
    assert 0.45 * cols["t"].size < back.rows < 0.55 * cols["t"].size
    assert np.allclose(back.columns["p"], cols["p"][:back.rows], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("damage", ["header_cut", "random", "empty"])
def test_a_damaged_ulog_is_one_line(tmp_path, damage, run):
    raw = (run / "flight.ulg").read_bytes()
    bad = tmp_path / "bad.ulg"
    rng = np.random.default_rng(1)
    bad.write_bytes({"header_cut": raw[:700], "random": raw[:16] + rng.bytes(20000), "empty": raw[:16]}[damage])
    p = _cli("export", bad, "--csv", "--out", tmp_path / "bad.csv")
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr
    assert str(bad) in p.stderr


def test_writer_hostile_columns_and_quaternion_helpers(tmp_path):
    n = 50
    t = np.arange(n) * 0.004 - 0.1  # negative times: offset kept in an info message
    cols = {c: np.full(n, np.nan) for c in DESIGN_COLUMNS if c != "mode"}
    cols["t"] = t
    cols["t"][3] = np.nan  # dropped
    cols["qw"] = np.ones(n)
    cols["p"] = np.where(np.arange(n) % 2, np.inf, 1e39)  # not float32-finite
    cols["mode"] = np.array(["OFFBOARD"] * n)
    info = write_ulog(tmp_path / "h.ulg", cols)
    assert info["rows"] == n - 1 and info["t_offset_us"] == 100000
    header, got, _ = ulog_columns(tmp_path / "h.ulg")
    assert np.allclose(got["t"], np.delete(t, 3))
    assert np.all(np.isinf(got["p"]))
    assert got["mode"].tolist() == ["OFFBOARD"] * (n - 1)
    rng = np.random.default_rng(0)
    e = rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(200, 3))
    from offboard.control.so3 import euler_to_rot, rot_to_quat

    q = quat_from_euler(*e.T)
    for i in range(0, 200, 20):
        qr = rot_to_quat(euler_to_rot(*e[i]))
        assert np.allclose(q[i] * np.sign(q[i][0]), qr, atol=1e-12)
    assert np.allclose(np.column_stack(euler_from_quat(q)), e, atol=1e-9)


def test_tune_robustness_on_the_identified_models_jackknife_band(run, tmp_path):
    """Issue 18: `offboard tune --robustness GAINS --band AIRFRAME.ident.json` evaluates the gains
    on the band's plants: the nominal (J as the tune printed), the 8 jackknife refits and the 8
    refits spread to the 99 % band (offboard.tuning.robustness.band_plants)."""
    from offboard.tuning.gains import read_gains

    ident = tmp_path / "id.toml"
    assert _cli("identify", run, "--axes", "roll", "--out", ident).returncode == 0
    side = json.loads(ident.with_suffix(".ident.json").read_text())["axes"]["roll"]
    assert side["jackknife"]["members"] == len(side["jackknife"]["num"]) >= 6
    text = (REPO / "tuning" / "antx.toml").read_text()
    text, k = re.subn(r'(?m)^airframe = "default"', f'airframe = "{ident}"', text)
    assert k == 1
    (tmp_path / "t.toml").write_text(text)
    gains = tmp_path / "gains.toml"
    p = _cli("tune", tmp_path / "t.toml", "--out", gains, "--starts", "1")
    assert p.returncode == 0, p.stderr
    p = _cli("tune", "--robustness", gains, "--band", ident.with_suffix(".ident.json"))
    print("\n" + p.stdout)
    assert p.returncode == 0, p.stderr
    row = next(ln.split() for ln in p.stdout.splitlines() if ln.split()[:1] == ["roll"])
    plants, j_nom, j_worst, pm_min = int(row[1]), float(row[4]), float(row[5]), float(row[8])
    assert plants == 1 + 2 * side["jackknife"]["members"]
    assert abs(j_nom - read_gains(gains)["roll"]["J"]) < 2e-3
    assert j_nom <= j_worst < 1.5 and pm_min > 30.0 and row[-1] == "all"
    # a band of another model than the one the gains were tuned on is refused, naming both DC gains
    doc = json.loads(ident.with_suffix(".ident.json").read_text())
    doc["axes"]["roll"]["num"] = [2.0 * x for x in doc["axes"]["roll"]["num"]]
    other = tmp_path / "other.ident.json"
    other.write_text(json.dumps(doc))
    p = _cli("tune", "--robustness", gains, "--band", other)
    assert p.returncode == 2 and "is not the identified model" in p.stderr, p.stderr


def test_band_plants_spread_the_members_to_the_jackknife_band():
    from offboard.tuning.robustness import band_plants

    rng = np.random.default_rng(4)
    num, den = [450.0 * 40.0], [1.0, 42.648, 2.648 * 40.0]
    m_num = [[num[0] * (1 + 0.01 * rng.normal())] for _ in range(8)]
    m_den = [[1.0, den[1] * (1 + 0.01 * rng.normal()), den[2] * (1 + 0.01 * rng.normal())] for _ in range(8)]
    pl = band_plants(num, den, m_num, m_den, 2.576)
    labels = [p[0] for p in pl]
    assert labels[0] == "nominal" and labels.count("band 1") == 1 and len(pl) == 17
    c = np.array([m[0] for m in m_num])
    se = np.sqrt(7 / 8 * np.sum((c - c.mean()) ** 2))  # jackknife standard error of num[0]
    band = np.array([p[1][-1] for p in pl if p[0].startswith("band")])
    # the band members' spread about the nominal: z standard errors (RMS over the members)
    assert np.isclose(np.sqrt(np.mean((band - num[0]) ** 2)), 2.576 * se, rtol=1e-9)
    member = np.array([p[1][-1] for p in pl if p[0].startswith("member")])
    assert np.allclose(member, c)
