"""PX4 ULogs against genuine PX4 SITL (SIH), px4 tier (issue 18).

The shipped flights/ident_roll.toml (PRBS 0.5 rad/s, clock 0.2 s on the roll rate setpoint,
body-rate mode) flown on PX4 SITL with ``--px4-keep-ulog --px4-param SDLOG_PROFILE=9`` (full-rate
vehicle_torque_setpoint / vehicle_angular_velocity). Then:

- ``offboard export PX4.ulg --csv`` gives our columns, which agree with the run folder's (the
  same flight seen over MAVLink) at the run's times shifted by its CLOCK offset, and `offboard
  plot` draws them;
- ``offboard identify PX4.ulg`` identifies SIH's rigid body ``J w' = M - KDW w``: roll in PX4's
  torque unit (offboard.sitl.px4.px4_torque_unit), DC ``unit / KDW`` = 269, pole ``KDW / J_x`` =
  2.648 rad/s.
  Found this stop (docs/identification.md, "PX4's ULog"): the singular values chose order 1 (or
  3) on PX4's measured rate (vehicle_angular_velocity: the gyro with SIH's noise through PX4's
  40 Hz IMU_GYRO_CUTOFF low-pass), held-out VAF 29 %; the default on a PX4 ULog is now order 4
  over the run's EXPERIMENT span. With the delay scan down to -20 ms those models had
  right-half-plane zeros (62 +- 52j rad/s: the input advanced by the scan's edge, the controller's
  reaction to the rate fitted with zeros; DC -8.2 / -7.4 / -2.5 %, pole +4.6 / +5.4 / -0.3 % on
  three flights). Now (docs/identification.md, "Order and delay": PX4's ULog scanned from delay 0,
  non-minimum-phase models never chosen) the same three ULogs: delay 5 / 7 / 5 ms, DC +7.3 / +5.3 /
  +12.9 %, damping pole -9.0 / -7.4 / -13.0 %, and 1/J (the gain above the pole, ``DC x |pole|``
  = ``unit / J``) -2.4 / -2.6 / -1.9 %, VAF 98.4-98.6 %, zeros in the left half-plane (this
  test's flight, 2026-12-21 11:44: DC +3.0 %, pole -4.1 %, 1/J -1.3 %, VAF 98.09 %). The
  tolerances: 15 % on DC and pole, 5 % on 1/J, VAF > 90 %, no right-half-plane zero. Before the
  order-4 default: order 1, DC 78 (-71 %), VAF 29 %; order 3 on another flight, DC +18.7 %, pole
  -21.8 %.
- our own flight.ulg of the same run holds the run folder's rows and torque (the same model).
- PX4's ULog is exported with ``t`` on PX4's boot clock (the run's CLOCK event maps it).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from offboard.flight.export import read_run
from offboard.sitl.truth import clock_offset

from _px4 import px4_build_dir, px4_tier

REPO = Path(__file__).resolve().parents[1]
OFFBOARD = [sys.executable, "-m", "offboard.cli"]


def _cli(*args, timeout=300):
    return subprocess.run(OFFBOARD + [str(a) for a in args], cwd=REPO, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def px4_run(tmp_path_factory):
    d = px4_build_dir()
    if d is None:
        pytest.skip("PX4_SITL_DIR not set")
    inst = os.environ.get("PX4_SITL_INSTANCE", "0")
    logs = tmp_path_factory.mktemp("px4ulog") / "logs"
    p = _cli("fly", REPO / "flights" / "ident_roll.toml", "--px4-sitl", d, "--px4-instance", inst, "--px4-keep-ulog",
             "--px4-param", "SDLOG_PROFILE=9", "--logs", logs, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    run = Path(p.stdout.strip().splitlines()[-1])
    ulgs = sorted(f for f in run.glob("*.ulg") if f.name != "flight.ulg")
    assert ulgs, "PX4 wrote no ULog"
    return run, ulgs[0]


@px4_tier
def test_export_px4_ulog_csv_matches_the_run_folder_and_plots(px4_run, tmp_path):
    run, ulg = px4_run
    out = tmp_path / "px4" / "timeseries.csv"
    p = _cli("export", ulg, "--csv", "--out", out)
    assert p.returncode == 0, p.stderr
    assert "offboard_log" not in p.stderr
    px = read_run(out.parent)
    ours = read_run(run)
    off = clock_offset(run / "events.log")
    assert off is not None
    exp = ours.columns["phase"] == "EXPERIMENT"
    t = ours.columns["t"][exp] + off
    tp = px.columns["t"]
    assert tp[0] < t[0] and tp[-1] > t[-1]
    assert 240 < 1.0 / np.median(np.diff(tp)) < 260  # one row per vehicle_angular_velocity (250 Hz)

    def at(c):
        return np.interp(t, tp, px.columns[c])

    # measured (first flight): max |diff| x 0.4 mm, y 2.4 mm, z 1.1 mm, roll 0.4 mrad, yaw < 0.1 mrad,
    # thrust 0.009 (vehicle_thrust_setpoint at 50 Hz, held); p correlation 0.9999; motor1 median
    # 0.00025 (actuator_motors against ACTUATOR_OUTPUT_STATUS: 1 us of PWM = 1e-3)
    report = {}
    for c, tol in (("x", 0.01), ("y", 0.01), ("z", 0.01), ("roll", 0.005), ("pitch", 0.005), ("yaw", 0.005),
                   ("thrust", 0.03)):
        err = float(np.max(np.abs(at(c) - ours.columns[c][exp])))
        report[c] = err
        assert err < tol, (c, err)
    for c in ("p", "q"):
        r = float(np.corrcoef(at(c), ours.columns[c][exp])[0, 1])
        report[f"{c}_corr"] = r
        assert r > 0.999, (c, r)
    m = float(np.median(np.abs(at("motor1") - ours.columns["motor1"][exp])))
    report["motor1_median_abs"] = m
    assert m < 0.002
    assert "OFFBOARD" in set(px.columns["mode"].tolist())
    print("\n", json.dumps(report))
    p = _cli("plot", out.parent)
    assert p.returncode == 0, p.stderr


@px4_tier
def test_identify_px4_ulog_matches_sih_rigid_body(px4_run, tmp_path):
    from pyulog import ULog

    from offboard.sitl.px4 import px4_torque_unit
    from offboard.vehicles.airframe import load_airframe

    run, ulg = px4_run
    prm = ULog(str(ulg), ["vehicle_status"]).initial_parameters
    kdw, jx = float(prm["SIH_KDW"]), float(prm["SIH_IXX"])
    dc_true, pole_true = px4_torque_unit(load_airframe())[0] / kdw, kdw / jx
    p = _cli("identify", ulg, "--axes", "roll")
    assert p.returncode == 0, p.stderr
    assert "EXPERIMENT phase" in p.stdout and "order 4" in p.stdout
    from offboard.commands.identify import PX4_ULOG_ORDER, load_ulog, run_span
    from offboard.ident import identify_axis

    d = load_ulog(ulg, span=run_span(run))
    r = identify_axis(d["u"][:, 0], d["y"][:, 0], d["dt"], order=PX4_ULOG_ORDER)
    slow = float(np.max(r.poles.real))
    print(f"\nPX4 ULog roll: order {r.model.order}, DC {r.dc_gain:.1f} (true {dc_true:.1f}), pole {slow:.3f} "
          f"(true {-pole_true:.3f}), VAF {r.vaf:.2f}, delay {r.delay * 1e3:.1f} ms")
    from offboard.ident.axis import rhp_zeros

    print(f"1/J: {r.dc_gain * -slow:.1f} (true {dc_true * pole_true:.1f}), zeros {np.roots(r.num)}")
    assert r.vaf > 90.0 and rhp_zeros(r.model).size == 0
    assert abs(r.dc_gain / dc_true - 1.0) < 0.15
    assert abs(-slow / pole_true - 1.0) < 0.15
    assert abs(r.dc_gain * -slow / (dc_true * pole_true) - 1.0) < 0.05


@px4_tier
def test_our_ulog_of_a_px4_flight_identifies_as_its_run_folder(px4_run):
    """The same rows and torque from RUN and RUN/flight.ulg, so the same model (identify_axis
    in process: the run folder's own model on PX4 is not the point here, and can be refused)."""
    from offboard.commands.identify import load_run_folder, load_ulog
    from offboard.ident import identify_axis

    run, _ = px4_run
    a, b = load_run_folder(run), load_ulog(run / "flight.ulg")
    assert a["u"].shape == b["u"].shape and a["dt"] == pytest.approx(b["dt"], rel=1e-6)
    for k in ("u", "y"):
        assert np.allclose(a[k], b[k], rtol=1e-6, atol=1e-6), k
    ra = identify_axis(a["u"][:, 0], a["y"][:, 0], a["dt"], order=2)
    rb = identify_axis(b["u"][:, 0], b["y"][:, 0], b["dt"], order=2)
    assert abs(rb.dc_gain / ra.dc_gain - 1.0) < 1e-3 and ra.delay == rb.delay
