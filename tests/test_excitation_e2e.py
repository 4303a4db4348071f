"""The excitation flights (issue 18, first bullet) end to end: the shipped flights/ident_yaw.toml
and ident_roll.toml flown by `offboard fly --mock --lockstep` (pymavlink, the mock's gyro noise
on), then `offboard identify RUN --axes AXIS --out A.toml` on the run folder.

The mock's plant is known: 130/(s + 2.648) (yaw) and 450.71/(s + 2.648) (roll) from normalized
torque to rate, times the rotor lag (tau 0.025 s); DC 49.09 and 170.2. The identified model is
from the COMMANDED torque (PX4's rotor outputs), so it holds the rotor lag as a second pole near
-40 rad/s; its slow pole and DC gain are compared. Measured (40 s, PRBS 0.5 rad/s, clock 0.2 s):

- yaw, PBSID (the default, order auto -> 2): DC 48.77 (-0.65 %), pole -2.649 (+0.04 %), VAF 99.96 %,
  delay 0 ms; seeds 2 and 3 of the flight within 0.3 % / 1.0 %;
- roll, PBSID: DC 170.6 (+0.23 %), pole -2.637 (-0.43 %), delay -6 ms; seeds 2, 3 within 1 %;
  N4SID order 2: DC -0.17 %, pole -0.01 %.

With the torque lined up by the rotor outputs' own vehicle time (``motors_age_ms``) and corrected for
the mock's 1 kHz rate loop (docs/identification.md, "The torque between two samples"). Before
that: yaw -0.15 % / +1.1 %, roll -0.4 % / +3.5 % (the +3.5 % was the one-report-in-four bias,
``delta b Kp`` = 3.1 %), N4SID roll -2.2 % / +4.9 %; and before the delay scan reached negative
delays: yaw -8.7 %, roll DC -35 %, pole +65 % (a causal model forced on a late input).
Also a mock simulating 300/(s + 4) with a 10 ms delay (issue 18's example), ident_roll 40 s.

Also: the excitation columns are logged at the control rate and equal the designed signal, the
rate setpoint carries it, and the envelope clamp applies to the sum (controller level).
"""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from offboard.cli import main
from offboard.flight.config import flight_from_dict, load_flight
from offboard.flight.controller import FlightController
from offboard.flight.log import DESIGN_COLUMNS
from offboard.flight.trajectory import Setpoint
from offboard.vehicles.airframe import load_airframe

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard.cli"]
POLE = -2.648
DC = {"roll": 450.71 / 2.648, "yaw": 130.0 / 2.648}


def _fly(name: str, logs: Path) -> Path:
    p = subprocess.run(OFFBOARD + ["fly", str(REPO / "flights" / f"{name}.toml"), "--mock", "--lockstep",
                                   "--logs", str(logs)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    return Path(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def yaw_run(tmp_path_factory):
    return _fly("ident_yaw", tmp_path_factory.mktemp("identyaw") / "logs")


@pytest.fixture(scope="module")
def roll_run(tmp_path_factory):
    return _fly("ident_roll", tmp_path_factory.mktemp("identroll") / "logs")


def _columns(run: Path) -> dict:
    with open(run / "timeseries.csv", newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    out = {}
    for j, h in enumerate(head):
        vals = [r[j] for r in rows[1:]]
        out[h] = np.array(vals) if h in ("mode", "phase") else np.array([float(v) if v else math.nan for v in vals])
    return out


def _dc_pole(P):
    dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
    return dc, float(np.max(np.linalg.eigvals(P.A).real))


def test_the_excitation_is_logged_at_the_control_rate_and_is_the_designed_signal(yaw_run):
    c = _columns(yaw_run)
    cfg = load_flight(REPO / "flights" / "ident_yaw.toml")
    exp = c["phase"] == "EXPERIMENT"
    t = c["t"][exp]
    assert exp.sum() == 10000  # 40 s at 250 Hz, one row per control step
    np.testing.assert_allclose(np.diff(t), 0.004, atol=1e-6)
    np.testing.assert_array_equal(c["exc_yaw"][exp], cfg.excitation.values)
    assert not c["exc_roll"][exp].any() and not c["exc_pitch"][exp].any()
    assert np.isnan(c["exc_yaw"][~exp]).all() and np.isnan(c["exc_roll"][~exp]).all()
    # the rate setpoint carries it in the same step: at each switch of the PRBS (a jump of
    # +-1 rad/s) r_d jumps by the same, the law's own part moving by a few mrad/s per step
    e, rd = c["exc_yaw"][exp], c["r_d"][exp]
    k = np.flatnonzero(np.diff(e)) + 1
    assert k.size > 50
    np.testing.assert_allclose(np.diff(rd)[k - 1], np.diff(e)[k - 1], atol=0.05)
    # the hover held: the PRBS on yaw does not move the vehicle off its start point by 5 cm
    d = np.sqrt(c["x"][exp] ** 2 + c["y"][exp] ** 2 + (c["z"][exp] + 1.0) ** 2)
    assert d.max() < 0.05
    meta = json.loads((yaw_run / "meta.json").read_text())
    # DESIGN.md's columns first and unchanged, the excitation after every other extra but motors_age_ms
    # (the rotor outputs' age at the state in vehicle time, added after it)
    assert meta["columns"][:len(DESIGN_COLUMNS)] == list(DESIGN_COLUMNS)
    assert meta["columns"][-4:] == ["exc_roll", "exc_pitch", "exc_yaw", "motors_age_ms"]


def test_identify_the_yaw_excitation_flight(yaw_run, tmp_path, capsys):
    out = tmp_path / "A.toml"
    rc = main(["identify", str(yaw_run), "--axes", "yaw", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0, text
    side = json.loads((tmp_path / "A.ident.json").read_text())
    assert side["reference"] == "exc_roll..yaw"
    af = load_airframe(out)
    dc, pole = _dc_pole(af.plants["yaw"])
    # the 5 %: measured -0.65 % / +0.04 % (before the alignment by motors_age_ms -0.15 % / +1.1 %
    # with the torque found 5 ms late; before the scan reached negative delays -8.7 % / +10.4 %)
    assert abs(dc / DC["yaw"] - 1.0) < 0.05, dc
    assert abs(pole / POLE - 1.0) < 0.05, pole
    # the rotor outputs lined up with the rate by their own vehicle time and corrected for the mock's
    # 1 kHz rate loop (docs/identification.md, "The torque between two samples"); the written delay causal
    assert "motors_age_ms" in side["input"] and "mean torque" in side["input"], side["input"]
    assert -0.02 <= side["axes"]["yaw"]["delay_s"] <= 0.01 and side["axes"]["yaw"]["tf_delay_s"] >= 0.0
    vaf = float(next(line for line in text.splitlines() if line.startswith("yaw")).split()[-4])
    assert vaf >= 99.0, text
    # N4SID on the same data meets the 5 % (measured before the alignment -0.4 % / +1.0 %)
    out2 = tmp_path / "B.toml"
    assert main(["identify", str(yaw_run), "--axes", "yaw", "--method", "n4sid", "--order", "2",
                 "--out", str(out2)]) == 0
    capsys.readouterr()
    dc, pole = _dc_pole(load_airframe(out2).plants["yaw"])
    assert abs(dc / DC["yaw"] - 1.0) < 0.05, dc
    assert abs(pole / POLE - 1.0) < 0.05, pole


def test_identify_the_roll_excitation_flight(roll_run, tmp_path, capsys):
    c = _columns(roll_run)
    exp = c["phase"] == "EXPERIMENT"
    np.testing.assert_array_equal(c["exc_roll"][exp],
                                  load_flight(REPO / "flights" / "ident_roll.toml").excitation.values)
    assert not c["exc_yaw"][exp].any()
    out = tmp_path / "A.toml"
    assert main(["identify", str(roll_run), "--axes", "roll", "--method", "n4sid", "--order", "2",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    dc, pole = _dc_pole(load_airframe(out).plants["roll"])
    # measured -0.17 % / -0.01 % (before the alignment and the correction -2.2 % / +4.9 %: 10 % allowed)
    assert abs(dc / DC["roll"] - 1.0) < 0.05, dc
    assert abs(pole / POLE - 1.0) < 0.05, pole
    # the default PBSID: the 5 % (measured +0.23 % / -0.43 %; before -0.4 % / +3.5 %, and
    # before the scan reached negative delays -35 % / +65 %)
    out2 = tmp_path / "B.toml"
    assert main(["identify", str(roll_run), "--axes", "roll", "--out", str(out2)]) == 0
    capsys.readouterr()
    dc, pole = _dc_pole(load_airframe(out2).plants["roll"])
    assert abs(dc / DC["roll"] - 1.0) < 0.05 and abs(pole / POLE - 1.0) < 0.05, (dc, pole)


def _plant_300(tmp_path) -> Path:
    """The ANT-X with roll and yaw 300/(s + 4) and a 10 ms input delay (issue 18's example plant)."""
    text = (REPO / "offboard" / "vehicles" / "airframes" / "antx.toml").read_text()
    text, n0 = re.subn(r"(?m)^delay = 0\.0\b", "delay = 0.01", text, count=1)
    text, n1 = re.subn(r"(?ms)(^\[plant\.roll\]\n(?:#[^\n]*\n)*)num = \[450\.71\]\nden = \[1\.0, 2\.648\]",
                       r"\1num = [300.0]\nden = [1.0, 4.0]", text, count=1)
    text, n2 = re.subn(r"(?ms)(^\[plant\.yaw\]\n(?:#[^\n]*\n)*)num = \[130\.0\]\nden = \[1\.0, 2\.648\]",
                       r"\1num = [300.0]\nden = [1.0, 4.0]", text, count=1)
    assert (n0, n1, n2) == (1, 1, 1)
    p = tmp_path / "antx_300.toml"
    p.write_text(text)
    af = load_airframe(p)
    assert af.delay == 0.01 and af.plants.matrices("roll").A[0, 0] == -4.0
    return p


def test_identify_the_roll_excitation_flight_on_300_over_s_plus_4_with_a_10_ms_delay(tmp_path, capsys):
    """The shipped ident_roll (40 s) on a mock simulating 300/(s + 4) with a 10 ms delay (the flight
    keeps its ANT-X airframe): the default PBSID within the issue's 5 %, VAF >= 90 %. Measured over
    5 seeds (docs/identification.md): DC -0.49 .. +0.11 %, pole -0.28 .. +0.37 %, delay 4-8 ms;
    20 s flights spread to DC -6.5 %, pole +8.3 % (the record too short for this plant)."""
    af = _plant_300(tmp_path)
    p = subprocess.run(OFFBOARD + ["fly", str(REPO / "flights" / "ident_roll.toml"), "--mock", "--lockstep",
                                   "--mock-airframe", str(af), "--logs", str(tmp_path / "logs")],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    run = Path(p.stdout.strip().splitlines()[-1])
    out = tmp_path / "A.toml"
    assert main(["identify", str(run), "--axes", "roll", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    dc, pole = _dc_pole(load_airframe(out).plants["roll"])
    assert abs(dc / 75.0 - 1.0) < 0.05 and abs(pole / -4.0 - 1.0) < 0.05, (dc, pole, text)
    vaf = float(next(line for line in text.splitlines() if line.startswith("roll")).split()[-4])
    assert vaf >= 90.0, text


def test_torque_mode_excitation_flight(tmp_path, capsys):
    """ident_roll in torque mode (the ANT-X firmware / PX4 <= 1.13 path): 0.03 normalized torque
    added to tau_x, the torque computed here (no rotor telemetry in the input). Measured: PBSID DC
    159.7 (-6.2 %), pole -2.829 (+6.8 %); N4SID order 2: 169.9 (-0.2 %), -2.649 (+0.04 %)."""
    text = (REPO / "flights" / "ident_roll.toml").read_text()
    text = text.replace('setpoint_mode = "body_rate"', 'setpoint_mode = "torque"', 1)
    text = text.replace("amplitude = 0.5 ", "amplitude = 0.03 ", 1).replace('name = "ident_roll"', 'name = "tq"')
    flight = tmp_path / "tq.toml"
    flight.write_text(text)
    cfg = load_flight(flight)
    assert cfg.control.setpoint_mode == "torque" and cfg.excitation.amplitude == 0.03
    p = subprocess.run(OFFBOARD + ["fly", str(flight), "--mock", "--lockstep", "--logs", str(tmp_path / "logs")],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    run = Path(p.stdout.strip().splitlines()[-1])
    c = _columns(run)
    exp = c["phase"] == "EXPERIMENT"
    e, tx = c["exc_roll"][exp], c["tau_x"][exp]
    np.testing.assert_array_equal(e, cfg.excitation.values)
    # tau_x jumps by the PRBS's 0.06 at each switch; the PID's own part moves by up to 0.011 in a
    # step (the D term on the noisy gyro), 0.002 typically (measured)
    k = np.flatnonzero(np.diff(e)) + 1
    d = np.diff(tx)[k - 1] - np.diff(e)[k - 1]
    assert np.abs(d).max() < 0.025 and np.median(np.abs(d)) < 0.005, d
    assert np.abs(tx).max() < 0.2  # far inside the [-1, 1] clip
    out = tmp_path / "A.toml"
    assert main(["identify", str(run), "--axes", "roll", "--out", str(out)]) == 0
    assert "tau_x..z" in capsys.readouterr().out
    dc, pole = _dc_pole(load_airframe(out).plants["roll"])
    assert abs(dc / DC["roll"] - 1.0) < 0.15 and abs(pole / POLE - 1.0) < 0.15, (dc, pole)
    out2 = tmp_path / "B.toml"
    assert main(["identify", str(run), "--axes", "roll", "--method", "n4sid", "--order", "2", "--out", str(out2)]) == 0
    capsys.readouterr()
    dc, pole = _dc_pole(load_airframe(out2).plants["roll"])
    assert abs(dc / DC["roll"] - 1.0) < 0.05 and abs(pole / POLE - 1.0) < 0.05, (dc, pole)


# ----------------------------------------------------------------- the envelope still applies
def _config(mode: str, max_rate_deg_s: float = 900.0, amplitude: float = 0.2):
    return flight_from_dict({
        "flight": {"name": "unit", "duration": 5.0, "settle_time": 1.0},
        "control": {"law": "hierarchical", "setpoint_mode": mode, "command_filter": {"omega_n": 30.0},
                    "hierarchical": {"K_r": [3.0, 3.0, 17.0]}},
        "trajectory": {"kind": "hover", "start": [0.0, 0.0, -1.0]},
        "safety": {"max_rate_deg_s": max_rate_deg_s},
        "excitation": {"axis": "yaw", "amplitude": amplitude},
    })


def _state(w=(0.1, -0.05, 0.2)):
    q = (math.cos(0.05), 0.0, 0.0, math.sin(0.05))  # yawed 0.1 rad: the law commands a rate
    return SimpleNamespace(p=[0.0, 0.0, -1.0], v=[0.0, 0.0, 0.0], q=list(q), w=list(w))


def _hover():
    return Setpoint(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.zeros(3), 0.0, 0.0)


def test_body_rate_excitation_is_added_before_the_envelope_clamp():
    cfg = _config("body_rate", max_rate_deg_s=30.0, amplitude=0.1)
    lim = math.radians(30.0)
    s, sp = _state(), _hover()
    base = FlightController.from_config(cfg).step(s, sp, 0.004)
    ex = FlightController.from_config(cfg).step(s, sp, 0.004, (0.0, 0.0, 0.1))
    assert not base.rate_clamped and not ex.rate_clamped
    np.testing.assert_allclose(np.subtract(ex.w_v_floats, base.w_v_floats), (0.0, 0.0, 0.1), atol=1e-15)
    big = FlightController.from_config(cfg).step(s, sp, 0.004, (0.0, 0.0, 5.0))
    assert big.rate_clamped and big.w_v_floats[2] == lim and big.w_v_floats[:2] == base.w_v_floats[:2]


def test_torque_excitation_is_added_before_the_clip():
    cfg = _config("torque", amplitude=0.05)
    s, sp = _state(), _hover()
    base = FlightController.from_config(cfg).step(s, sp, 0.004)
    ex = FlightController.from_config(cfg).step(s, sp, 0.004, (0.0, 0.0, 0.05))
    np.testing.assert_allclose(ex.torque_norm - base.torque_norm, (0.0, 0.0, 0.05), atol=1e-15)
    np.testing.assert_array_equal(ex.w_v_floats, base.w_v_floats)  # the rate setpoint untouched
    big = FlightController.from_config(cfg).step(s, sp, 0.004, (0.0, 0.0, 5.0))
    assert big.torque_norm[2] == 1.0 and big.torque_norm[0] == base.torque_norm[0]
