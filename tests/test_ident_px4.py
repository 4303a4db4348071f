"""offboard identify against genuine PX4 SITL (SIH).

- Normal tier: ``tests/fixtures/ident/px4_sih_excitation_cut.ulg``, a 7 s cut (296 kB; PX4 is
  BSD-3-Clause) of the ULog PX4 SITL (upstream main 02e73e3b, SIH, ``SDLOG_PROFILE = 9``: default
  + system identification, full-rate topics) wrote while ``offboard fly`` flew the CSV excitation
  flight of tests/test_ident_e2e.py on it (instance 6), cut by pyulog's writer to the topics
  vehicle_torque_setpoint, vehicle_angular_velocity, actuator_motors, vehicle_land_detected.
  It is read at 250 Hz; actuator_motors is a linear image of vehicle_torque_setpoint there
  (the same poles and VAF from both), and the model from it explains the rates poorly
  (held-out VAF 65 / 34 / 6 % roll / pitch / yaw at order 1; the same flight's run folder, whose
  torque comes from ACTUATOR_OUTPUT_STATUS, gives 92 / 95 / 99.9 %; the two torques correlate
  0.995): so --out is refused at order 1. The cause (found: docs/identification.md, "PX4's
  ULog"): PX4's measured rate is the gyro through its 40 Hz low-pass, a 4-state plant with the
  rotor lag; the default order on a PX4 ULog is now 4, and the cut identifies roll within 5 %.
- px4 tier: the excitation flight flown on PX4 SITL, identified from the run folder, against
  SIH's rigid body ``J w' = M - KDW w``: roll ``G = (4 d T_h / J_x) / (s + KDW / J_x)`` =
  450.8/(s + 2.648) (the ANT-X's, by sih_params); yaw (4 k_yaw T_h / J_z)/(s + KDW / J_z) =
  130.0/(s + 1.890). Measured (40 s): roll DC -3 %, pole -2.4 %; pitch +2 %, -4.7 %; yaw DC
  -8.4 %, pole +11 %, rotor pole 39 rad/s (SIH_T_TAU 25 ms); a second flight roll DC -18.7 %,
  pole -1.4 %, pitch +0.6 / -6.3 %, yaw -3.0 / +3.7 %; a third roll +3.2 / -12 %, pitch -8 /
  -0.9 %, yaw -4.5 / +3.8 % (whose yaw model's zero at +1382 rad/s, beyond Nyquist, made the
  loader refuse it until such zeros were folded into the delay); a fourth roll +4.0 / -15.5 %,
  pitch -2.3 / -9.0 %, yaw -2.3 / +1.9 %. The tolerances (roll, pitch: DC 25 %, pole 20 %; yaw
  15 %) cover all four: roll and pitch are excited only through the position loop.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from test_ident_e2e import REPO, _excitation_flight

from offboard.cli import main
from offboard.commands.identify import load_ulog
from offboard.ident import identify_axis
from offboard.vehicles.airframe import load_airframe

from _px4 import px4_dir, px4_instance, px4_tier  # noqa: F401 (fixtures)

FIXTURE = Path(__file__).parent / "fixtures" / "ident" / "px4_sih_excitation_cut.ulg"


def test_genuine_px4_ulog_is_read_and_its_poor_fit_refused(tmp_path, capsys):
    assert FIXTURE.stat().st_size < 300_000
    d = load_ulog(FIXTURE)
    assert d["u"].shape == (1750, 3) and abs(d["dt"] - 0.004) < 1e-9
    assert "vehicle_torque_setpoint" in d["source"]
    af = {"name": "x"} | {k: v for k, v in __import__("tomllib").load(
        open(REPO / "offboard" / "vehicles" / "airframes" / "antx.toml", "rb")).items()}
    m = load_ulog(FIXTURE, "motors", af)
    assert "actuator_motors" in m["source"]
    # actuator_motors = PX4's allocation of the torque setpoint, linear while no rotor saturates
    for i in range(3):
        c = np.corrcoef(d["u"][:, i], m["u"][:, i])[0, 1]
        assert c > 0.999, (i, c)
    r = identify_axis(d["u"][:, 0], d["y"][:, 0], d["dt"], order=1, delay=0.0)
    rm = identify_axis(m["u"][:, 0], m["y"][:, 0], m["dt"], order=1, delay=0.0)
    np.testing.assert_allclose(r.poles, rm.poles, rtol=1e-3)
    out = tmp_path / "px4.toml"
    # a first-order model (what the singular values chose before) explains the rates poorly: refused
    assert main(["identify", str(FIXTURE), "--order", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "held-out VAF" in err and not out.exists()
    # the default on a PX4 ULog: order 4 (rigid body, rotor lag, PX4's 40 Hz gyro low-pass,
    # docs/identification.md "PX4's ULog"); SIH's roll in PX4's torque unit: DC 269.2, pole 2.648.
    # Measured on this 7 s cut: DC 255.6 (-5.0 %), pole -2.358 (-11 %), VAF 86.5 %, delay 16 ms,
    # minimum-phase (zeros -94.6 +- 173.7j). Before the minimum-phase rule (docs/identification.md,
    # "Order and delay"): DC 282.8 (+5.0 %), pole -2.665 (+0.6 %), VAF 89.6 %, but a right-half-plane
    # zero at 246 rad/s (the delay traded against zeros) that the airframe loader refused to write,
    # "negative gain"; now --out writes it
    out4 = tmp_path / "px4_4.toml"
    assert main(["identify", str(FIXTURE), "--axes", "roll", "--out", str(out4), "--min-vaf", "80"]) == 0
    o = capsys.readouterr().out
    assert "order 4" in o and "IMU_GYRO_CUTOFF = 40 Hz" in o and out4.exists()
    assert load_airframe(out4).plants["roll"].A.shape == (4, 4)
    from offboard.ident.axis import rhp_zeros

    for md in (-0.02, 0.0):  # the run folders' scan and the PX4 ULog's default: the same model
        r4 = identify_axis(d["u"][:, 0], d["y"][:, 0], d["dt"], order=4, min_delay=md)
        assert r4.model.order == 4 and rhp_zeros(r4.model).size == 0
        assert abs(r4.dc_gain / 269.2 - 1) < 0.10
        assert abs(float(np.max(r4.poles.real)) / -2.648 - 1) < 0.15


@px4_tier
def test_identify_px4_sitl_excitation_flight_matches_sih_rigid_body(px4_dir, px4_instance, tmp_path, capsys):
    flight = _excitation_flight(tmp_path, 40.0)
    p = subprocess.run([sys.executable, "-m", "offboard.cli", "fly", str(flight), "--px4-sitl", str(px4_dir),
                        "--px4-instance", str(px4_instance), "--px4-keep-ulog", "--px4-param", "SDLOG_PROFILE=9",
                        "--logs", str(tmp_path / "logs")], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    run = Path(p.stdout.strip().splitlines()[-1])
    assert list(run.glob("*.ulg")), "PX4 wrote no ULog"
    out = tmp_path / "sih_identified.toml"
    assert main(["identify", str(run), "--out", str(out)]) == 0, capsys.readouterr().err
    af = load_airframe(out)
    import json

    params = json.loads((run / "meta.json").read_text())
    sih = {}
    for k, v in _walk(params):
        if k.startswith("SIH_"):
            sih[k] = float(v)
    Jx, Jz, kdw = sih.get("SIH_IXX", 3.3386e-4), sih.get("SIH_IZZ", 4.677e-4), sih.get("SIH_KDW", 8.84069e-4)
    ref = load_airframe()
    tu = ref.torque_unit
    # yaw is excited directly; roll and pitch only through the position loop (first-order models
    # that absorb the rotor lag and delay), and the torque recomputed from ACTUATOR_OUTPUT_STATUS
    # is 0-8 ms out of step with the rate (an error in the input that biases the gain). Measured
    # over four flights: roll DC -3 / -18.7 / +3.2 / +4.0 %, pole -2.4 / -1.4 / -12 / -15.5 %;
    # pitch DC +2 / +0.6 / -8 / -2.3 %, pole -4.7 / -6.3 / -0.9 / -9.0 %; yaw DC -8.4 / -3 / -4.5
    # / -2.3 %, pole +11 / +3.7 / +3.8 / +1.9 %
    for axis, J, unit, tol_dc, tol_pole in (("roll", Jx, tu[0], 0.25, 0.20), ("pitch", Jx, tu[1], 0.25, 0.20),
                                            ("yaw", Jz, tu[2], 0.15, 0.15)):
        P = af.plants[axis]
        dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
        slow = float(np.max(np.linalg.eigvals(P.A).real))
        assert abs(dc / (unit / kdw) - 1.0) < tol_dc, (axis, dc, unit / kdw)
        assert abs(slow / (-kdw / J) - 1.0) < tol_pole, (axis, slow, -kdw / J)


def _walk(obj, key=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk(v, k)
    elif isinstance(obj, list):
        for v in obj:
            yield from _walk(v, key)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        yield key, obj
