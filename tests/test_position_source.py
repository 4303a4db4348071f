"""``link.position_source = "mocap"``: the motion-capture pose into our position loop.

The filter (:class:`offboard.flight.mocap.MocapFusion`) is checked on synthetic signals: it
removes a slow velocity error of the vehicle's estimate (what EKF2 on SIH has at 0.1-1 Hz) and
follows the motion capture. The I/O layer (:class:`~offboard.flight.mocap.MocapSource`) takes
ODOMETRY and ATT_POS_MOCAP frames from a real UDP socket and refuses hostile ones. The flight
option is validated like every key. End to end, in lockstep, the real client flies yaw135 on the
real mock FCU over UDP with ``mock-fcu --mocap-out`` playing the motion capture (the true pose)
and telemetry noise on: the loop flies on the poses (the logged position's sample-to-sample noise
is that of the filter, not the telemetry's), issue 15's line holds, and the yaw step of chapter 6
is the one flown with PX4's estimate (the option changes nothing of the thesis's comparison).
"""

from __future__ import annotations

import concurrent.futures
import csv
import json
import math
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from offboard.flight.config import FlightFileError, load_flight
from offboard.flight.mocap import MocapFusion, MocapSource
from offboard.flight.transport.base import StateSample
from offboard.link.linkurl import free_udp_port

from _shared import OFFBOARD, REPO, fly_mock_args, shipped_flight


# ------------------------------------------------------------------------------- the filter
def test_fusion_removes_a_slow_velocity_error_and_follows_the_poses():
    """True motion p = 0.3 sin(0.5 t) per axis; the estimate's velocity is off by 3 cm/s plus
    3 cm/s at 0.3 Hz (EKF2 on SIH); poses at 100 Hz with 0.5 mm noise, states at 250 Hz. After
    1 s the fused position is within 2 mm and the velocity within 1 cm/s of the truth, where the
    estimate alone (integrated) drifts by centimetres."""
    rng = np.random.default_rng(3)
    f = MocapFusion()
    dt, t, t_pose = 0.004, 0.0, 0.0
    p_est = np.zeros(3)
    ep, ev, ee = [], [], []
    while t < 20.0:
        t += dt
        p_true = 0.3 * np.sin(0.5 * t) * np.ones(3)
        v_true = 0.15 * np.cos(0.5 * t) * np.ones(3)
        v_est = v_true + 0.03 + 0.03 * np.sin(2 * math.pi * 0.3 * t)
        f.predict(t, v_est)
        p_est += v_est * dt
        if t - t_pose >= 0.01 - 1e-9:
            t_pose = t
            f.correct(t, p_true + rng.normal(0.0, 5e-4, 3))
        if t > 1.0:
            p, v = f.state(v_est)
            ep.append(np.array(p) - p_true)
            ev.append(np.array(v) - v_true)
            ee.append(v_est - v_true)
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    assert np.abs(ep).max() < 0.002, np.abs(ep).max()
    assert rms(ev) < 0.2 * rms(ee), (rms(ev), rms(ee))  # measured 0.36 vs 3.7 cm/s
    assert np.abs(p_est - 0.3 * np.sin(0.5 * t)).max() > 0.3  # the estimate alone: 0.6 m off after 20 s


@pytest.mark.parametrize("stamped", [True, False])
def test_fusion_takes_a_late_pose_at_its_own_time(stamped):
    """Flying at 2 m/s, poses 60 ms late (the relay under load): stamped in vehicle time they are
    compared with the fused position of their instant and the fused position stays within 1 mm
    of the truth; unstamped (another clock), the filter is pulled back along the path (the
    uncompensated case: centimetres)."""
    f = MocapFusion()
    v = (2.0, 0.0, 0.0)
    worst = 0.0
    for k in range(1, 1000):
        t = k * 0.004
        f.predict(t, v)
        if k % 3 == 0:
            t_pose = t - 0.06
            f.correct(t_pose if stamped else 1000.0 + t, (2.0 * t_pose, 0.0, 0.0))
        if t > 1.0:
            worst = max(worst, abs(f.state(v)[0][0] - 2.0 * t))
    if stamped:
        assert worst < 0.001 and f.delayed > 200, (worst, f.delayed)
    else:
        assert worst > 0.05 and f.delayed == 0, worst


def test_fusion_holds_a_pose_ahead_of_the_states():
    """States that come 60 ms late (MAVSDK's queue) while the poses are on time: each pose waits
    for the state of its instant, so the fused position at a state is the truth at THAT state's
    time (within 1 mm), not pulled ahead (before this: up to 0.3 m off, a 70 deg tilt abort on
    the mock)."""
    f = MocapFusion()
    v = (2.0, 0.0, 0.0)
    worst = 0.0
    for k in range(1, 1000):
        t = k * 0.004  # the state's time
        f.predict(t, v)
        if k % 3 == 0:
            t_pose = t + 0.06  # arrives with this (late) state, stamped 60 ms later
            f.correct(t_pose, (2.0 * t_pose, 0.0, 0.0))
        if t > 1.0:
            worst = max(worst, abs(f.state(v)[0][0] - 2.0 * t))
    assert worst < 0.001 and f.held > 300, (worst, f.held)


def test_fusion_restarts_after_a_gap_and_refuses_bad_settings():
    f = MocapFusion()
    assert f.state((0.0, 0.0, 0.0)) is None
    f.correct(1.0, (1.0, 2.0, 3.0))
    assert f.state((0.0, 0.0, 0.0)) == ((1.0, 2.0, 3.0), (0.0, 0.0, 0.0))
    f.correct(2.0, (5.0, 5.0, 5.0))  # 1 s gap: a restart, not a 4 m correction through the gains
    assert f.state((0.1, 0.0, 0.0)) == ((5.0, 5.0, 5.0), (0.1, 0.0, 0.0))
    f.predict(2.0, (0.0, 0.0, 0.0))
    f.predict(12.0, (1.0, 1.0, 1.0))  # a clock jump: not integrated
    assert f.p == [5.0, 5.0, 5.0]
    for bad in ((0.0, 1.0), (-1.0, 1.0), (math.nan, 1.0), (20.0, 0.0), (20.0, math.inf)):
        with pytest.raises(ValueError):
            MocapFusion(*bad)


def _tilt_and_yaw(t):
    """The true attitude (w, x, y, z) at t: yawing at 1 rad/s, rolling +-10 deg at 0.5 Hz."""
    from offboard.flight.mocap import quat_exp, quat_mul

    return quat_mul(quat_exp((0.0, 0.0, 1.0 * t)), quat_exp((math.radians(10.0) * math.sin(math.pi * t), 0.0, 0.0)))


def _angle_deg(a, b) -> float:
    from offboard.flight.mocap import quat_mul, rotvec

    return math.degrees(float(np.linalg.norm(rotvec(quat_mul(a, (b[0], -b[1], -b[2], -b[3]))))))


@pytest.mark.parametrize("late", [0.0, 0.06])
def test_fusion_takes_the_attitude_from_the_motion_capture_below_omega_att(late):
    """The vehicle's attitude estimate is off the truth by a world-frame tilt of 0.3 deg plus 0.4
    deg at 0.2 Hz (EKF2 on SIH: 0.2-0.3 deg RMS at 0.1-1 Hz, 1 deg after a step); the poses carry
    the true attitude with 0.1 deg of noise at 100 Hz, on time or 60 ms late, while the vehicle yaws
    at 1 rad/s and rolls +-10 deg. From 1 s on the corrected attitude is within 0.2 deg of the
    truth (the estimate: 0.76 deg); the late poses are compared with the estimate of their own
    instant (compared with the newest, the 1 rad/s yaw would put 3.4 deg of error in)."""
    from offboard.flight.mocap import quat_exp, quat_mul

    rng = np.random.default_rng(5)
    f = MocapFusion()
    worst, worst_est = 0.0, 0.0

    def est(t):
        err = quat_exp((math.radians(0.3 + 0.4 * math.sin(2 * math.pi * 0.2 * t)), math.radians(0.3), 0.0))
        return quat_mul(err, _tilt_and_yaw(t))

    for k in range(1, 2500):
        t = k * 0.004
        q_est = est(t)
        f.predict(t, (0.0, 0.0, 0.0), q_est)
        if k % 3 == 0 and t > late:
            t_pose = t - late
            noise = quat_exp(tuple(rng.normal(0.0, math.radians(0.1), 3)))
            f.correct(t_pose, (0.0, 0.0, 0.0), quat_mul(_tilt_and_yaw(t_pose), noise))
        if t > 1.0:
            worst = max(worst, _angle_deg(f.attitude(q_est), _tilt_and_yaw(t)))
            worst_est = max(worst_est, _angle_deg(q_est, _tilt_and_yaw(t)))
    assert worst < 0.2 and worst_est > 0.6, (worst, worst_est)  # measured 0.12 / 0.15 (late) vs 0.76
    assert f.att_poses > 800 and f.att_rejected == 0


def test_fusion_attitude_ignores_null_hostile_and_far_attitudes():
    """A pose without an attitude (the null rotation, what a position-only bridge fills in), a
    non-finite or non-unit quaternion, or one 30 deg from the estimate: its position is fused, its
    attitude is not (the correction stays 0, counted); with omega_att = 0 none is used."""
    from offboard.flight.mocap import pose_attitude, quat_exp

    assert pose_attitude((1.0, 0.0, 0.0, 0.0)) is None
    assert pose_attitude((math.nan, 0.0, 0.0, 0.0)) is None and pose_attitude((5.0, 0.0, 0.0, 0.0)) is None
    assert pose_attitude("junk") is None and pose_attitude((0.0,)) is None
    assert pose_attitude((0.0, 1.0, 0.0, 0.0)) == (0.0, 1.0, 0.0, 0.0)
    q_est = quat_exp((0.0, 0.0, 1.0))
    for omega_att, q_m, rejected in ((10.0, quat_exp((math.radians(30.0), 0.0, 0.0)), 19), (10.0, None, 0),
                                     (0.0, quat_exp((0.01, 0.0, 0.0)), 0)):
        f = MocapFusion(omega_att=omega_att)
        for k in range(1, 100):
            f.predict(k * 0.004, (0.0, 0.0, 0.0), q_est)
            if k % 5 == 0:
                f.correct(k * 0.004, (1.0, 2.0, 3.0), q_m)
        assert f.eps == [0.0, 0.0, 0.0] and f.attitude(q_est) == pytest.approx(q_est)
        assert f.att_rejected == rejected and f.state((0.0, 0.0, 0.0))[0] == pytest.approx((1.0, 2.0, 3.0))
    with pytest.raises(ValueError):
        MocapFusion(omega_att=-1.0)


def test_source_predicts_a_late_state_to_the_newest_pose():
    """States 60 ms behind the poses (MAVSDK's queue under load: 30-170 ms), flying at 2 m/s and
    yawing at 1 rad/s: the attitude the loop gets is predicted to the newest pose's time with the
    state's own body rate (within 0.2 deg of the truth at that time; without: 3.4 deg old); the
    position stays the fused one of the state's own time (within 2 mm), as its time does."""
    from offboard.flight.mocap import quat_exp, rotvec

    now = [0.0]
    src = MocapSource(f"udpin://127.0.0.1:{free_udp_port()}", lambda: now[0], timeout=0.25)
    yaw = lambda t: quat_exp((0.0, 0.0, 1.0 * t))  # noqa: E731
    try:
        worst_p = worst_q = 0.0
        for k in range(1, 500):
            t = k * 0.004  # the state's time; the poses are 60 ms ahead of it
            s = StateSample(k, t, (2.0 * t, 0.0, 0.0), (2.0, 0.0, 0.0), yaw(t), (0.0, 0.0, 1.0))
            if k % 3 == 0:
                t_pose = t + 0.06
                src.fusion.correct(t_pose, (2.0 * t_pose, 0.0, 0.0), yaw(t_pose))
                src.t_last = now[0]
            out = src.apply(s)
            assert out.t == t and out.w == s.w
            if t > 1.0:
                t_new = src.fusion.t_pose_newest
                worst_p = max(worst_p, abs(out.p[0] - 2.0 * t))
                worst_q = max(worst_q, abs(math.degrees(rotvec(out.q)[2]) - math.degrees(t_new)))
        assert worst_p < 0.002 and worst_q < 0.2, (worst_p, worst_q)
        st = src.stats()["state_lead_ms"]
        assert 55.0 <= st["mean"] <= 65.0 and st["max"] <= 64.0, st
    finally:
        src.close()


def test_fusion_lead_is_bounded_and_zero_without_poses_ahead():
    f = MocapFusion()
    assert f.lead() == 0.0
    f.predict(1.0, (0.0, 0.0, 0.0))
    f.correct(1.0, (0.0, 0.0, 0.0))
    f.predict(1.004, (0.0, 0.0, 0.0))
    assert f.lead() == 0.0  # the pose behind the state: nothing to predict
    f.correct(1.5, (0.0, 0.0, 0.0))  # 0.5 s ahead: a stalled link, bounded
    assert f.lead() == MocapFusion.MAX_LEAD
    f.correct(50.0, (0.0, 0.0, 0.0))  # another clock: not a lead
    assert f.t_pose_newest == 1.5


# ----------------------------------------------------------------------------- the I/O layer
def _odometry(x, y, z, t_us=0, frame=mavlink.MAV_FRAME_LOCAL_NED) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
    nan = math.nan
    return mavlink.MAVLink_odometry_message(t_us, frame, frame, x, y, z, [1.0, 0.0, 0.0, 0.0], nan, nan, nan,
                                            nan, nan, nan, [nan] * 21, [nan] * 21, 0,
                                            mavlink.MAV_ESTIMATOR_TYPE_VISION, 100).pack(mav)


def _wait_poll(src: MocapSource, n: int) -> None:
    t_end = time.monotonic() + 2.0
    while src.received + src.rejected < n and time.monotonic() < t_end:
        src.poll()
        time.sleep(0.001)


def test_source_takes_odometry_and_att_pos_mocap_and_refuses_hostile_datagrams():
    port = free_udp_port()
    now = [100.0]
    src = MocapSource(f"udpin://127.0.0.1:{port}", lambda: now[0], timeout=0.25)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        state = StateSample(1, 5.0, (9.0, 9.0, 9.0), (0.5, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert src.apply(state) is state  # no pose yet: the vehicle's estimate, untouched
        hostile = [b"", b"\xfd" * 300, _odometry(math.nan, 0.0, 0.0), _odometry(0.0, math.inf, 0.0),
                   _odometry(0.0, 0.0, 1e6), _odometry(1.0, 1.0, 1.0, frame=mavlink.MAV_FRAME_BODY_FRD),
                   _odometry(1.0, 2.0, 3.0)[:-5], bytes(range(256)) * 4]
        for d in hostile:
            tx.sendto(d, ("127.0.0.1", port))
        _wait_poll(src, len(hostile))
        assert src.received == 0 and src.rejected == len(hostile)
        assert src.apply(state) is state
        tx.sendto(_odometry(1.0, 2.0, -3.0, t_us=1_000_000), ("127.0.0.1", port))
        _wait_poll(src, len(hostile) + 1)
        s2 = src.apply(state)
        assert s2.p == pytest.approx((1.0, 2.0, -3.0)) and s2.v == pytest.approx((0.5, 0.0, 0.0))
        assert (s2.q, s2.w, s2.t) == (state.q, state.w, state.t)  # attitude and rates: the vehicle's
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=197)
        tx.sendto(mavlink.MAVLink_att_pos_mocap_message(1_010_000, [1.0, 0.0, 0.0, 0.0], 1.1, 2.0, -3.0,
                                                        [math.nan] * 21).pack(mav), ("127.0.0.1", port))
        _wait_poll(src, len(hostile) + 2)
        assert src.received == 2
        # MAVLink 1 (pymavlink's parser, not the one-frame fast path): the same pose
        tx.sendto(mavlink.MAVLink_att_pos_mocap_message(1_020_000, [1.0, 0.0, 0.0, 0.0], 1.2, 2.0, -3.0,
                                                        [math.nan] * 21).pack(mav, force_mavlink1=True),
                  ("127.0.0.1", port))
        _wait_poll(src, len(hostile) + 3)
        assert src.received == 3 and src.fusion.poses == 3
        assert src.fresh(now[0])
        now[0] += 0.3  # no pose for longer than the timeout: stale, the estimate again
        assert not src.fresh(now[0])
        assert src.apply(state) is state
    finally:
        tx.close()
        src.close()


def test_source_refuses_a_url_it_cannot_listen_on():
    with pytest.raises(ValueError, match="udpin"):
        MocapSource("udpout://127.0.0.1:14600", time.perf_counter)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(OSError, match=f"port {port}"):
            MocapSource(f"udpin://127.0.0.1:{port}", time.perf_counter)


# ------------------------------------------------------------------------------- the key
@pytest.mark.parametrize("source, url, reason", [
    ("optitrack", "udpin://0.0.0.0:14600", "position_source"),
    ("mocap", "udpout://127.0.0.1:14600", "mocap_url"),
    ("mocap", "udpin://0.0.0.0:0", "mocap_url"),
    ("mocap", "udpin://0.0.0.0:14540", "link.url's"),
    ("mocap", "tcp://nowhere", "mocap_url"),
])
def test_flight_key_is_validated(tmp_path, source, url, reason):
    flight = shipped_flight("yaw135", tmp_path)
    with pytest.raises(FlightFileError, match=reason):
        load_flight(flight, {"position_source": source, "mocap_url": url}, load_airframe=False)


def test_flight_key_default_and_round_trip(tmp_path):
    flight = shipped_flight("yaw135", tmp_path)
    cfg = load_flight(flight, load_airframe=False)
    assert cfg.link.position_source == "px4" and "position_source" not in cfg.to_dict()["link"]
    cfg = load_flight(flight, {"position_source": "mocap", "mocap_url": "udpin://127.0.0.1:24999"},
                      load_airframe=False)
    assert (cfg.link.position_source, cfg.link.mocap_url) == ("mocap", "udpin://127.0.0.1:24999")
    assert cfg.to_dict()["link"]["position_source"] == "mocap"
    assert "motion capture on udpin://127.0.0.1:24999" in cfg.summary()


# ------------------------------------------------------------------------------- end to end
def _fly(flight: Path, logs: Path, *extra: str) -> Path:
    r = subprocess.run([*OFFBOARD, "fly", str(flight), "--mock", "--lockstep", "--logs", str(logs), *extra],
                       cwd=REPO, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return Path(r.stdout.strip().splitlines()[-1])


def _experiment(run: Path):
    with open(run / "timeseries.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "EXPERIMENT"]
    t = np.array([float(r["t"]) for r in rows])
    return t - t[0], np.array([[float(r[k]) for k in "xyz"] for r in rows])


@pytest.mark.slow
def test_yaw135_flies_on_the_motion_capture_on_the_mock(tmp_path):
    """yaw135 (hierarchical) with the mock's telemetry noise on, once on PX4's (the mock's)
    estimate and once on the motion capture (the mock's true pose, 100 Hz)."""
    flight = shipped_flight("yaw135", tmp_path)
    text = flight.read_text().replace("noise = false", "noise = true")
    flight.write_text(text)
    port = free_udp_port()
    # side by side (lockstep: each flight is what it would be alone)
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        px4 = pool.submit(_fly, flight, tmp_path / "px4")
        mocap = pool.submit(_fly, flight, tmp_path / "mocap", "--position-source", "mocap",
                            "--mocap-url", f"udpin://127.0.0.1:{port}")
        runs = {"px4": px4.result(), "mocap": mocap.result()}
    s = {k: json.loads((r / "summary.json").read_text()) for k, r in runs.items()}
    assert s["mocap"]["status"] == "completed"
    ps = s["mocap"]["position_source"]
    assert ps["rejected"] == 0 and ps["url"] == f"udpin://127.0.0.1:{port}"
    t, p = _experiment(runs["mocap"])
    assert ps["poses"] > 0.9 * 100 * (t[-1] + 6.0)  # 100 Hz from before the take-off on
    assert "px4" not in s["px4"].get("position_source", {})  # the default flies without it
    # the loop flew on the poses: sample-to-sample the logged position moves by the filter's
    # residual (measured 0.04 mm RMS), not by the telemetry's 2 mm white noise (2.8 mm RMS)
    jitter = {k: float(np.std(np.diff(_experiment(r)[1][-1000:], axis=0))) for k, r in runs.items()}
    assert jitter["px4"] > 1.5e-3 and jitter["mocap"] < 0.3e-3, jitter
    # issue 15's line, by the true pose: below 5 cm from step + 5 s (1 s running mean), overshoot <= 5 %
    target, start = np.array((0.0, 2.0, -2.5)), np.array((0.0, -2.0, -0.5))
    err = np.linalg.norm(p - target, axis=1)
    k = 250
    run_mean = np.convolve(err, np.ones(k) / k, mode="valid")
    assert run_mean[t[: len(run_mean)] >= 6.0].max() < 0.05
    for i in (1, 2):
        assert float(np.max((p[t >= 1.0, i] - start[i]) / (target[i] - start[i])) - 1.0) <= 0.05
    # chapter 6's yaw step is the one flown on the estimate
    assert s["mocap"]["yaw_overshoot_pct"] == pytest.approx(s["px4"]["yaw_overshoot_pct"], abs=0.3)


def test_no_pose_no_flight(tmp_path):
    """position_source mocap with no pose arriving (the mock's motion capture sends elsewhere):
    the flight ends in preflight, never armed, with a one-line reason naming the URL."""
    from mock_fcu.testing import running_mock

    flight = shipped_flight("yaw135", tmp_path)
    port, api, elsewhere = free_udp_port(), free_udp_port(), free_udp_port()
    with running_mock(*fly_mock_args("--mocap-out", f"127.0.0.1:{elsewhere}"), api_port=api):
        r = subprocess.run([*OFFBOARD, "fly", str(flight), "--url", f"udpin://127.0.0.1:{api}",
                            "--logs", str(tmp_path / "logs"), "--position-source", "mocap",
                            "--mocap-url", f"udpin://127.0.0.1:{port}"],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
    out = r.stdout + r.stderr
    assert r.returncode == 2, out[-2000:]
    assert f"no motion-capture pose on udpin://127.0.0.1:{port} within 3 s" in out, out[-2000:]
    assert "ARMED" not in out
