"""offboard identify end to end on run folders flown by offboard fly on the mock FCU (lockstep,
pymavlink, gyro noise on): body-rate mode, so the commanded torque is recomputed from the rotor
commands the mock reports (ACTUATOR_OUTPUT_STATUS -> motor1..4) through the run's X allocation.

The excitation flight here is a CSV trajectory (a multisine in yaw, 0.3-3.1 Hz, 0.2 rad, and a
slow one in x, y), no [excitation] table (the flight files' own excitation, flights/ident_*.toml,
is tested in tests/test_excitation_e2e.py): the reference is the rate setpoint. The yaw
axis is excited directly; roll and pitch only through the position loop and the noise. Measured
(24 s): yaw DC gain within 0.5 %, pole within 1 % of 130/(s+2.648) times the rotor lag, roll/pitch
DC within 3 %, pole within 7 %, held-out VAF >= 99.9 %; since the torque is lined up by the rotor
outputs' vehicle time and corrected for the mock's 1 kHz rate loop (docs/identification.md, "The
torque between two samples"), three runs: roll DC -0.8 / -1.8 / -1.3 %, pole +0.9 / +2.0 / +1.3 %,
pitch and yaw within 1.2 %: roll and pitch now held to 5 % on the pole too (10 % before).
yaw30 (a step, no excitation): VAF a few per cent, refused (nothing written).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.cli import main
from offboard.vehicles.airframe import load_airframe
from offboard.vehicles.multirotor import Multirotor

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard.cli"]
T_EXC = 24.0


def _excitation_flight(folder: Path, T_EXC: float = T_EXC) -> Path:
    """The CSV excitation flight (module doc) of ``T_EXC`` s written into ``folder``."""
    rng = np.random.default_rng(3)
    t = np.arange(0.0, T_EXC + 1e-9, 0.05)

    def ms(freqs, amp):
        x = sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi)) for f in freqs)
        w = np.clip(np.minimum(t, T_EXC - t) / 2.0, 0.0, 1.0)
        return amp * x / np.max(np.abs(x)) * w * w * (3 - 2 * w)  # rest to rest

    cols = (t, ms([0.2, 0.35, 0.5, 0.65], 0.15), ms([0.25, 0.4, 0.55, 0.7], 0.15), -1.5 + 0 * t,
            ms([0.3, 0.7, 1.1, 1.7, 2.3, 3.1], 0.2))
    (folder / "exc.csv").write_text("t,x,y,z,yaw\n" + "".join(
        ",".join(f"{v:.6f}" for v in row) + "\n" for row in zip(*cols)))
    s = (REPO / "flights" / "csv_helix.toml").read_text()
    s = s.replace('name = "csv_helix"', 'name = "ident_exc"')
    s = re.sub(r"duration = 14\.0", f"duration = {T_EXC}", s)
    s = s.replace('file = "csv_helix.csv"', 'file = "exc.csv"').replace("noise = false", "noise = true")
    (folder / "exc.toml").write_text(s)
    return folder / "exc.toml"


def _fly(flight: Path, logs: Path) -> Path:
    p = subprocess.run(OFFBOARD + ["fly", str(flight), "--mock", "--lockstep", "--logs", str(logs)],
                       cwd=REPO, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-2000:]
    return Path(p.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def exc_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("identfly")
    return _fly(_excitation_flight(folder), folder / "logs")


def _dc_pole(P):
    dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
    return dc, float(np.max(np.linalg.eigvals(P.A).real))


def test_identify_a_mock_excitation_flight(exc_run, tmp_path, capsys):
    out = tmp_path / "antx_identified.toml"
    figs = tmp_path / "figs"
    rc = main(["identify", str(exc_run), "--out", str(out), "--figures", str(figs)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "motor1..4" in text and "250.0 Hz" in text
    vafs = [float(line.split()[-4]) for line in text.splitlines() if line.split()[:1] in (["roll"], ["pitch"], ["yaw"])]
    assert len(vafs) == 3 and min(vafs) >= 99.0, text
    af = load_airframe(out)  # as mock-fcu --airframe, offboard tune and offboard fly load it
    Multirotor(af)  # the mock's physics takes it
    assert af.rotor_tau == 0.0 and af.mass == 0.31
    for axis, num, tol_dc, tol_pole in (("roll", 450.71, 0.05, 0.05), ("pitch", 450.71, 0.05, 0.05),
                                        ("yaw", 130.0, 0.05, 0.05)):
        dc, pole = _dc_pole(af.plants[axis])
        print(f"{axis}: DC {(dc / (num / 2.648) - 1) * 100:+.2f} %, pole {(pole / -2.648 - 1) * 100:+.2f} %")
        assert abs(dc / (num / 2.648) - 1.0) < tol_dc, (axis, dc)
        assert abs(pole / -2.648 - 1.0) < tol_pole, (axis, pole)
    assert sorted(f.name for f in figs.iterdir()) == sorted(
        f"ident_{a}_{k}.png" for a in ("roll", "pitch", "yaw") for k in ("bode", "residuals"))
    side = tmp_path / "antx_identified.ident.json"
    import json

    j = json.loads(side.read_text())
    assert j["axes"]["yaw"]["discrete"]["dt"] == pytest.approx(0.004)
    assert j["reference"].startswith("p_d")


def test_a_flight_without_excitation_is_refused(tmp_path, capsys):
    run = _fly(REPO / "flights" / "yaw30.toml", tmp_path / "logs")
    out = tmp_path / "af.toml"
    rc = main(["identify", str(run), "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 2
    line = cap.err.strip()
    # refused for its low held-out VAF, or (since PBSID checks the regressor, tests/test_ident_pe.py)
    # because a step is not persistently exciting: either way one line that names the cause
    assert len(line.splitlines()) == 1 and "nothing written" in line
    assert "held-out VAF" in line or "not persistently exciting" in line, line
    assert not out.exists()


def test_bad_run_folders(exc_run, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(exc_run, bad)
    ts = bad / "timeseries.csv"
    lines = ts.read_text().splitlines()
    header = lines[0].split(",")
    # body-rate log without rotor outputs: no commanded torque
    i = [header.index(f"motor{k}") for k in range(1, 5)]
    rows = [line.split(",") for line in lines[1:]]
    for r in rows:
        for k in i:
            r[k] = "nan"
    ts.write_text("\n".join([lines[0]] + [",".join(r) for r in rows]) + "\n")
    out = tmp_path / "x.toml"
    assert main(["identify", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "columns tau_x..z and motor1..4: no commanded torque logged" in err and len(err.splitlines()) == 1
    assert not out.exists()
    assert main(["identify", str(tmp_path / "nowhere")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    assert main(["identify", str(exc_run), "--axes", "roll,spin"]) == 2
    assert "--axes: spin" in capsys.readouterr().err
    assert main(["identify", str(exc_run), "--order", "x"]) == 2
    assert "--order" in capsys.readouterr().err
