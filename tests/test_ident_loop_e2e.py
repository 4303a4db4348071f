"""The thesis's loop end to end (issue 18) on a mock whose plant is NOT the default one:
fly the excitation flights -> ``offboard identify`` -> ``offboard tune`` on the identified model
-> ``offboard params push`` -> fly yaw30, against the same yaw30 flown with the gains tuned on
the TRUE plant (docs/identification.md, "The whole loop").

The vehicle: ``offboard/vehicles/airframes/antx_other_plant.toml`` (the ANT-X with every axis's
torque -> rate gain +30 % and its pole x 1.5: 585.92/(s+3.972) roll/pitch, 169/(s+3.972) yaw),
simulated by the mock (``--mock-airframe`` / ``mock-fcu --airframe``) while the controller flies
the flights' own ANT-X airframe, as it would a vehicle it does not know. The shipped excitation
flights (flights/ident_*.toml) are shortened to 20 s each here (flown side by side, lockstep).
Measured (the numbers are in the asserts' comments).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mock_fcu.testing import start_mock
from offboard.tuning.gains import read_gains
from offboard.vehicles.airframe import load_airframe

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard.cli"]
OTHER = REPO / "offboard" / "vehicles" / "airframes" / "antx_other_plant.toml"
TRUE = {"roll": (585.92 / 3.972, -3.972), "pitch": (585.92 / 3.972, -3.972), "yaw": (169.0 / 3.972, -3.972)}
T_EXC = 20.0


def _run(cmd: list, timeout: float = 300) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, (cmd, p.stdout[-1500:], p.stderr[-1500:])
    return p


def _ident_flight(axis: str, folder: Path) -> Path:
    s = (REPO / "flights" / f"ident_{axis}.toml").read_text()
    s = re.sub(r"(?m)^duration = 40\.0", f"duration = {T_EXC}", s)
    assert s.count(f"duration = {T_EXC}") == 2  # [flight] and [excitation]
    f = folder / f"ident_{axis}.toml"
    f.write_text(s)
    return f


def _dc_pole(P):
    dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
    return dc, float(np.max(np.linalg.eigvals(P.A).real))


def _tune(airframe: Path, folder: Path, name: str) -> tuple[Path, str]:
    text = (REPO / "tuning" / "antx.toml").read_text()
    text, n = re.subn(r'(?m)^airframe = "default"', f'airframe = "{airframe}"', text)
    assert n == 1
    t = folder / f"{name}.toml"
    t.write_text(text)
    out = folder / f"gains_{name}.toml"
    p = _run(OFFBOARD + ["tune", str(t), "--out", str(out), "--starts", "2"])
    return out, p.stdout


def _fly_yaw30(gains: Path, folder: Path) -> dict:
    """A mock simulating OTHER; the gains pushed by ``offboard params push``; yaw30 flown."""
    mock = start_mock("--airframe", str(OTHER), "--lockstep", "--lockstep-timeout", "0.25", "--seed", "1")
    try:
        push = _run(OFFBOARD + ["params", "push", str(gains), "--url", f"udpin://127.0.0.1:{mock.gcs_port}"], 60)
        fly = _run(OFFBOARD + ["fly", str(REPO / "flights" / "yaw30.toml"), "--url",
                               f"udpin://127.0.0.1:{mock.api_port}",
                               "--gains", str(gains), "--logs", str(folder / "logs"), "--connect-timeout", "10"], 150)
    finally:
        mock.stop()
    run = Path(fly.stdout.strip().splitlines()[-1])
    return {"push": push.stdout, "summary": json.loads((run / "summary.json").read_text()), "run": run}


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    d = tmp_path_factory.mktemp("loop")
    runs: dict = {}

    def fly(axis):
        f = _ident_flight(axis, d)
        p = _run(OFFBOARD + ["fly", str(f), "--mock", "--lockstep", "--mock-airframe", str(OTHER),
                             "--logs", str(d / "logs")], 400)
        runs[axis] = Path(p.stdout.strip().splitlines()[-1])

    th = [threading.Thread(target=fly, args=(a,)) for a in ("roll", "pitch", "yaw")]
    for t in th:
        t.start()
    for t in th:
        t.join(450)
    assert set(runs) == {"roll", "pitch", "yaw"}
    # identify axis by axis, each run's model into the previous airframe (--airframe BASE)
    base, texts = None, {}
    for axis in ("roll", "pitch", "yaw"):
        out = d / f"identified_{axis}.toml"
        argv = ["identify", str(runs[axis]), "--axes", axis, "--out", str(out)]
        if base is not None:
            argv += ["--airframe", str(base)]
        p = _run(OFFBOARD + argv, 120)
        texts[axis] = p.stdout
        base = out
    gains_id, tune_id = _tune(base, d, "identified")
    gains_true, tune_true = _tune(OTHER, d, "true")
    return {"d": d, "runs": runs, "identified": base, "ident_out": texts, "gains_id": gains_id,
            "gains_true": gains_true, "tune_id": tune_id, "tune_true": tune_true}


def test_the_identified_airframe_is_the_true_plant(loop):
    af = load_airframe(loop["identified"])
    for axis, (dc_t, pole_t) in TRUE.items():
        dc, pole = _dc_pole(af.plants[axis])
        print(f"{axis}: DC {dc:.2f} ({(dc / dc_t - 1) * 100:+.2f} %), slow pole {pole:.3f} "
              f"({(pole / pole_t - 1) * 100:+.2f} %); {loop['ident_out'][axis].splitlines()[2]}")
        # 20 s flights: before the torque was aligned by the outputs' vehicle time and corrected for the
        # mock's 1 kHz rate loop (offboard.ident.intersample) roll's slow pole measured +4-8 % over 5
        # seeds (+5.9 % in one run of this test); now over 10 seeds of ident_roll on this plant DC -2.8 ..
        # +0.5 %, pole -0.8 .. +3.0 %; pitch (4) and yaw (6) within 2 % (docs/identification.md)
        assert abs(dc / dc_t - 1.0) < 0.05, (axis, dc, loop["ident_out"][axis])
        assert abs(pole / pole_t - 1.0) < 0.05, (axis, pole, loop["ident_out"][axis])
    assert af.rotor_tau == 0.0  # the rotor lag is in the identified model


def test_tune_on_the_identified_model_meets_the_bounds_and_reports_margins(loop):
    gi, gt = read_gains(loop["gains_id"]), read_gains(loop["gains_true"])
    for axis in ("roll", "pitch", "yaw"):
        a, b = gi[axis], gt[axis]
        print(f"{axis}: identified Kp {a['Kp']:.4g} Ki {a['Ki']:.4g} Kd {a['Kd']:.3g} J {a['J']:.3f} "
              f"PM {a['phase_margin_deg']:.1f} deg; true Kp {b['Kp']:.4g} Ki {b['Ki']:.4g} Kd {b['Kd']:.3g} "
              f"J {b['J']:.3f} PM {b['phase_margin_deg']:.1f} deg")
        assert a["feasible"] and a["J"] <= 1.0 and a["J_R"] <= 1.0 + 1e-6, a
        assert a["phase_margin_deg"] > 45.0, a
        # the gains the identified model gives are those of the true plant
        assert abs(a["Kp"] / b["Kp"] - 1.0) < 0.10 and abs(a["Ki"] / b["Ki"] - 1.0) < 0.15, (axis, a, b)
    assert "PM deg" in loop["tune_id"] and "GM dB" in loop["tune_id"]


def test_yaw30_with_the_pushed_identified_gains_flies_as_with_the_true_plants(loop):
    res: dict = {}

    def fly(k):
        res[k] = _fly_yaw30(loop[f"gains_{k}"], loop["d"] / k)

    th = [threading.Thread(target=fly, args=(k,)) for k in ("id", "true")]
    for t in th:
        t.start()
    for t in th:
        t.join(300)
    assert set(res) == {"id", "true"}
    for k, r in res.items():
        assert " ok" in r["push"] or "ok" in r["push"], r["push"]
        s = r["summary"]
        assert s["status"] == "completed", (k, s["status"])
    si, st = res["id"]["summary"], res["true"]["summary"]
    print({k: (r["summary"]["yaw_overshoot_pct"], r["summary"]["max_abs_x_cm"], r["summary"]["pos_err_rms_cm"])
           for k, r in res.items()})
    # the same bounds as the true plant's gains: overshoot and position error within a small margin
    assert 0.0 <= si["yaw_overshoot_pct"] <= st["yaw_overshoot_pct"] + 2.0, (si["yaw_overshoot_pct"],
                                                                            st["yaw_overshoot_pct"])
    assert si["max_abs_x_cm"] <= st["max_abs_x_cm"] * 1.2 + 0.5
    assert si["pos_err_rms_cm"] <= st["pos_err_rms_cm"] * 1.2 + 0.5
