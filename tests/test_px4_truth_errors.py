"""The true error series of a PX4 SITL flight (:func:`offboard.sitl.truth.true_errors`) and the
EKF2 noise the motion-capture set-up gives PX4 (:data:`offboard.sitl.mocap.EKF2_MOCAP_PARAMS`).

Normal tier: a synthetic run folder (timeseries.csv, truth.csv, events.log) with known numbers,
and the parameters PX4SITL sets on a fake build (no PX4 is started).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.sitl.mocap import EKF2_MOCAP_PARAMS
from offboard.sitl.truth import true_errors

_HEAD = "t,x,y,z,x_d,y_d,z_d,phase\n"


def _run(folder, offset=5.0):
    """A 10 s experiment at 100 Hz hovering on (0, 2, -2.5): the estimate 1 cm east of the target,
    the truth 3 cm north of the estimate for t in [6, 7) s of the experiment, on it otherwise."""
    folder.mkdir()
    ts, tr = [_HEAD], ["t,x,y,z,qw,qx,qy,qz,vx,vy,vz,p,q,r\n"]
    for k in range(200):  # 1 s take-off row block, then 10 s of experiment (flight time 1.00-10.99 s)
        t = k * 0.01
        ts.append(f"{t:.2f},0,0,-2.5,0,2,-2.5,TAKEOFF\n")
    for k in range(1000):
        t = 2.0 + k * 0.01
        ts.append(f"{t:.2f},0,2.01,-2.5,0,2,-2.5,EXPERIMENT\n")
    for k in range(1400):  # truth from vehicle time 4.5 s, 100 Hz
        tv = 4.5 + k * 0.01
        te = tv - offset - 2.0  # experiment time
        dx = 0.03 if 6.0 <= te < 7.0 else 0.0
        tr.append(f"{tv:.4f},{dx:.5f},2.01000,-2.50000,1,0,0,0,0,0,0,0,0,0\n")
    (folder / "timeseries.csv").write_text("".join(ts))
    (folder / "truth.csv").write_text("".join(tr))
    (folder / "events.log").write_text(f"2026-12-21T00:00:00.000Z      0.000 CLOCK flight time 0 = vehicle time "
                                       f"{offset:.3f} s\n")
    return folder


def test_true_errors_follow_the_truth_on_the_experiment_clock(tmp_path):
    t, err_true, err_est = true_errors(_run(tmp_path / "run"))
    assert len(t) == 1000 and t[0] == 0.0 and t[-1] == pytest.approx(9.99)
    assert np.allclose(err_est, 0.01)  # the estimate: 1 cm east of the target all along
    inside = (t >= 6.02) & (t < 6.98)
    assert np.allclose(err_true[inside], math.hypot(0.03, 0.01), atol=1e-6)
    outside = (t < 5.98) | (t >= 7.02)
    assert np.allclose(err_true[outside], 0.01, atol=1e-6)


def test_true_errors_without_truth_is_empty(tmp_path):
    run = _run(tmp_path / "run")
    (run / "truth.csv").unlink()
    t, a, b = true_errors(run)
    assert len(t) == len(a) == len(b) == 0
    run2 = tmp_path / "run2"
    run2.mkdir()
    (run2 / "timeseries.csv").write_text(_HEAD + "0.0,nan,oops,1,2,3,EXPERIMENT\n")
    (run2 / "truth.csv").write_text("t,x,y,z\nbad\n")
    assert all(len(a) == 0 for a in true_errors(run2))  # hostile files: empty, no exception


def test_ekf2_is_told_sih_s_imu_noise():
    # SIH (sih.cpp, armed): gyro white noise std 0.14 / 0.07 / 0.03 rad/s, accelerometer 0.5 / 1.7 /
    # 1.4 m/s^2; PX4's defaults 0.015 rad/s and 0.35 m/s^2 are 2-9 x below them. The set-up asks for
    # the largest values PX4 accepts (module.yaml: EKF2_GYR_NOISE max 0.1, EKF2_ACC_NOISE max 1.0).
    assert EKF2_MOCAP_PARAMS["EKF2_GYR_NOISE"] == pytest.approx(0.1)
    assert EKF2_MOCAP_PARAMS["EKF2_ACC_NOISE"] == pytest.approx(1.0)


def test_relay_sends_the_velocity_only_when_asked(tmp_path):

    from test_mocap import _relay_against_fake

    from offboard.sitl.mocap import MocapNoise

    got = {}
    for velocity in (False, True):
        relay, fake = _relay_against_fake(2.0, noise=MocapNoise(5e-4, 0.1, seed=3, vel_std=0.0), velocity=velocity)
        got[velocity] = fake.got["ODOMETRY"]
        assert relay.stats()["velocity"] is velocity
    assert len(got[False]) > 50 and all(math.isnan(o.vx) and math.isnan(o.vz) for o in got[False])
    odo = got[True]
    assert len(odo) > 50
    # the fake's HIL_STATE_QUATERNION velocity: vx = round(50 cos t) cm/s, vy = 25 cm/s, vz = 0 (NED)
    assert all(o.vy == pytest.approx(0.25, abs=1e-6) and o.vz == 0.0 and abs(o.vx) <= 0.5 + 1e-6 for o in odo)
    assert {o.child_frame_id for o in odo} == {1}  # MAV_FRAME_LOCAL_NED: PX4 takes vx, vy, vz as NED
    n = MocapNoise(vel_std=0.01, seed=1)
    dv = np.array([n.velocity((1.0, 2.0, 3.0)) for _ in range(4000)]) - (1.0, 2.0, 3.0)
    assert dv.std(axis=0) == pytest.approx([0.01] * 3, rel=0.08)
    with pytest.raises(ValueError):
        MocapNoise(vel_std=-1.0)


def test_px4_sitl_relays_the_velocity_when_ekf2_fuses_it(tmp_path):
    from test_px4_sitl import FAKE_INSTANCE, fake_build

    from offboard.sitl.px4 import PX4SITL

    b = fake_build(tmp_path, "exit 1\n")
    default = PX4SITL(b, instance=FAKE_INSTANCE)
    assert default.params["EKF2_EV_CTRL"] == 11 and not default.mocap_velocity
    assert "EKF2_EVV_NOISE" not in default.params
    vel = PX4SITL(b, instance=FAKE_INSTANCE, params={"EKF2_EV_CTRL": 15})
    assert vel.mocap_velocity and vel.params["EKF2_EVV_NOISE"] == pytest.approx(0.02)
    own = PX4SITL(b, instance=FAKE_INSTANCE, params={"EKF2_EV_CTRL": 15, "EKF2_EVV_NOISE": 0.05})
    assert own.params["EKF2_EVV_NOISE"] == 0.05  # the user's value wins
    assert not PX4SITL(b, instance=FAKE_INSTANCE, params={"EKF2_EV_CTRL": 15}, estimator="gps").mocap_velocity
    assert not PX4SITL(b, instance=FAKE_INSTANCE, params={"EKF2_EV_CTRL": "x"}).mocap_velocity
