"""Pitch and yaw identified from PX4 SITL's own ULog against SIH's rigid body, px4 tier (issue 18).

The shipped ``flights/ident_pitch.toml`` / ``ident_yaw.toml`` (PRBS 0.5 rad/s, clock 0.2 s on that
axis's rate setpoint, body-rate mode, 40 s) flown on PX4 SITL (SIH) with ``--px4-keep-ulog
--px4-param SDLOG_PROFILE=9``; ``offboard identify PX4.ulg --axes AXIS`` on the ULog PX4 wrote (in
the run folder: over the run's EXPERIMENT span; order 4, the causal delay scan and the
minimum-phase rule: docs/identification.md, "Order and delay"). SIH's rigid body
``J w' = M - KDW w`` (simulator_sih/sih.cpp, ``equations_of_motion``: ``_Ma_B = -_KDW * _w_B``) in PX4's
torque unit (:func:`offboard.sitl.px4.px4_torque_unit`): DC ``unit / KDW``, pole ``KDW / J``
(pitch ``SIH_IYY``, yaw ``SIH_IZZ``).

Measured (2026-12-21, one flight each, under load): pitch DC 263.3 (-2.2 %), pole -2.694 (+1.8 %),
1/J (``DC x |pole|`` = ``unit / J``, the gain above the pole) -0.5 %, VAF 99.5 %, delay 4 ms; yaw
DC 155.4 (+1.0 %), pole -1.863 (-1.4 %), 1/J -0.5 %, VAF 99.8 %, delay 0. This test's run (11:40,
load 11-14): pitch DC 274.5 (+2.0 %), pole -2.562 (-3.2 %), 1/J -1.3 %, VAF 99.45 %, delay 3 ms;
yaw DC 150.9 (-1.9 %), pole -1.926 (+1.9 %), 1/J -0.1 %, VAF 99.81 %, delay 0. The same
ULogs with the scan down to -20 ms and no minimum-phase rule (the code before): pitch -8.1 % / +8.0 %
with zeros at +78.7 +- 60.5j rad/s; yaw -3.3 % / +3.3 % with a real zero at +174 rad/s, whose
negative first Markov parameter the airframe loader refuses ("negative gain"). Tolerances: 15 % on
DC and pole for pitch (the same plant as roll, SIH_IYY = SIH_IXX, whose four flights spread to
+12.9 % / -13 %: tests/test_ulog_px4.py), 10 % for yaw (excited directly, the largest rate response
per torque); 1/J within 5 % (roll's four: -0.7 to -2.6 %); VAF > 95 %; no right-half-plane zero;
``--out`` writes an airframe the loader takes.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _px4 import px4_build_dir, px4_tier

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard.cli"]
TOL = {"pitch": 0.15, "yaw": 0.10}
INERTIA = {"pitch": "SIH_IYY", "yaw": "SIH_IZZ"}


def _cli(*args, timeout=300):
    return subprocess.run(OFFBOARD + [str(a) for a in args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module", params=["pitch", "yaw"])
def px4_axis_run(request, tmp_path_factory):
    d = px4_build_dir()
    if d is None:
        pytest.skip("PX4_SITL_DIR not set")
    axis = request.param
    inst = os.environ.get("PX4_SITL_INSTANCE", "0")
    logs = tmp_path_factory.mktemp(f"px4{axis}") / "logs"
    p = _cli("fly", REPO / "flights" / f"ident_{axis}.toml", "--px4-sitl", d, "--px4-instance", inst,
             "--px4-keep-ulog", "--px4-param", "SDLOG_PROFILE=9", "--logs", logs, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    run = Path(p.stdout.strip().splitlines()[-1])
    ulgs = sorted(f for f in run.glob("*.ulg") if f.name != "flight.ulg")
    assert ulgs, "PX4 wrote no ULog"
    return axis, run, ulgs[0]


@px4_tier
def test_identify_px4_ulog_pitch_and_yaw_match_sih_rigid_body(px4_axis_run, tmp_path):
    from pyulog import ULog

    from offboard.commands.identify import PX4_ULOG_ORDER, load_ulog, run_span
    from offboard.ident import identify_axis
    from offboard.ident.axis import rhp_zeros
    from offboard.sitl.px4 import px4_torque_unit
    from offboard.vehicles.airframe import load_airframe

    axis, run, ulg = px4_axis_run
    i = ("roll", "pitch", "yaw").index(axis)
    prm = ULog(str(ulg), ["vehicle_status"]).initial_parameters
    kdw, J = float(prm["SIH_KDW"]), float(prm[INERTIA[axis]])
    dc_true, pole_true = px4_torque_unit(load_airframe())[i] / kdw, kdw / J
    out = tmp_path / f"px4_{axis}.toml"
    p = _cli("identify", ulg, "--axes", axis, "--out", out)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "EXPERIMENT phase" in p.stdout and "order 4" in p.stdout
    P = load_airframe(out).plants[axis]  # the loader takes it: no "negative gain"
    dc = float((P.D - P.C @ np.linalg.solve(P.A, P.B))[0, 0])
    d = load_ulog(ulg, span=run_span(run))
    r = identify_axis(d["u"][:, i], d["y"][:, i], d["dt"], order=PX4_ULOG_ORDER, min_delay=0.0)
    slow = float(np.max(r.poles.real))
    print(f"\nPX4 ULog {axis}: order {r.model.order}, DC {r.dc_gain:.1f} (true {dc_true:.1f}, "
          f"{r.dc_gain / dc_true - 1:+.3f}), pole {slow:.3f} (true {-pole_true:.3f}, {-slow / pole_true - 1:+.3f}), "
          f"1/J {r.dc_gain * -slow / (dc_true * pole_true) - 1:+.3f}, VAF {r.vaf:.2f}, delay {r.delay * 1e3:.1f} ms, "
          f"zeros {np.roots(r.num)}")
    assert abs(dc / r.dc_gain - 1.0) < 1e-3  # the written airframe is the model
    assert r.model.order == 4 and rhp_zeros(r.model).size == 0 and r.delay >= 0.0
    assert r.vaf > 95.0
    assert abs(r.dc_gain / dc_true - 1.0) < TOL[axis]
    assert abs(-slow / pole_true - 1.0) < TOL[axis]
    assert abs(r.dc_gain * -slow / (dc_true * pole_true) - 1.0) < 0.05
