"""The motion-capture relay for PX4 SITL (offboard/sitl/mocap.py) and the ground-truth summary
(offboard/sitl/truth.py), in the normal tier: the arithmetic, and the relay process's MAVLink
over real UDP against a peer that speaks as PX4's SIH-display link does (HIL_STATE_QUATERNION,
ATTITUDE). What genuine PX4 makes of the relay's ODOMETRY is the px4 tier's
(tests/test_px4_position.py).
"""

from __future__ import annotations

import csv
import math
import os
import threading
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from offboard.link.linkurl import free_udp_port  # noqa: E402
from offboard.sitl.mocap import (  # noqa: E402
    EARTH_RADIUS,
    EKF2_MOCAP_PARAMS,
    MocapNoise,
    MocapRelay,
    QuantisedPositionFilter,
    ned_from_geodetic,
)
from offboard.sitl.truth import align_offset, clock_offset, read_truth, truth_summary  # noqa: E402

LAT0, LON0, ALT0 = 47.397742, 8.545594, 489.4  # SIH's default origin (SIH_LOC_LAT0 / LON0 / H0)


def test_ned_from_geodetic_is_pxs_projection():
    assert ned_from_geodetic(LAT0, LON0, ALT0, LAT0, LON0, ALT0) == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    n, e, d = ned_from_geodetic(LAT0 + 1e-5, LON0, ALT0 + 1.0, LAT0, LON0, ALT0)
    assert n == pytest.approx(EARTH_RADIUS * math.radians(1e-5), rel=1e-6)  # 1.112 m
    assert e == pytest.approx(0.0, abs=1e-9) and d == pytest.approx(-1.0)
    n, e, _ = ned_from_geodetic(LAT0, LON0 + 1e-5, ALT0, LAT0, LON0, ALT0)
    assert e == pytest.approx(EARTH_RADIUS * math.radians(1e-5) * math.cos(math.radians(LAT0)), rel=1e-6)
    assert abs(n) < 1e-6  # the equidistant projection's north of an east offset: micrometres at 0.75 m


def _quantised_track(T=10.0, dt=0.008):
    """A 1 m figure in north/east/down, and the fields HIL_STATE_QUATERNION gives of it."""
    t = np.arange(0.0, T, dt)
    p = np.column_stack([np.sin(t), 0.8 * np.sin(0.7 * t + 1.0), -1.0 - 0.3 * np.sin(1.3 * t)])
    v = np.column_stack([np.cos(t), 0.56 * np.cos(0.7 * t + 1.0), -0.39 * np.cos(1.3 * t)])
    step_n = EARTH_RADIUS * math.radians(1e-7)                      # 1.11 cm: degE7 latitude
    step_e = step_n * math.cos(math.radians(LAT0))                   # 0.75 cm
    pq = np.column_stack([np.round(p[:, 0] / step_n) * step_n, np.round(p[:, 1] / step_e) * step_e,
                          np.round(p[:, 2] * 1e3) / 1e3])
    vq = np.round(v * 100.0) / 100.0                                 # cm/s
    return t, p, pq, vq


def test_quantised_position_filter_removes_the_degE7_staircase():
    t, p, pq, vq = _quantised_track()
    f = QuantisedPositionFilter()
    out = np.array([f.update(ti, a, b) for ti, a, b in zip(t, pq, vq)])
    late = t > 1.0
    raw = np.abs(pq - p)[late, :2]
    err = np.abs(out - p)[late, :2]
    # measured: raw quantisation RMS 2.9 / 2.2 mm (max 5.6 / 3.7), filtered RMS 0.5-0.7 mm (max < 2 mm)
    assert np.sqrt(np.mean(raw ** 2, axis=0)).min() > 2e-3
    assert np.sqrt(np.mean(err ** 2, axis=0)).max() < 1.2e-3
    assert err.max() < 3.5e-3
    # a gap or a clock jump restarts it on the quantised sample
    f.update(t[-1] + 5.0, (9.0, 9.0, 9.0), (0.0, 0.0, 0.0))
    assert f.p.tolist() == [9.0, 9.0, 9.0]


def test_mocap_noise_is_seeded_and_of_its_size():
    a, b = MocapNoise(5e-4, 0.1, seed=7), MocapNoise(5e-4, 0.1, seed=7)
    pa = np.array([a.position((1.0, 2.0, 3.0)) for _ in range(4000)])
    pb = np.array([b.position((1.0, 2.0, 3.0)) for _ in range(4000)])
    assert np.array_equal(pa, pb)
    assert np.std(pa - (1.0, 2.0, 3.0), axis=0) == pytest.approx([5e-4] * 3, rel=0.08)
    q = MocapNoise(0.0, 0.1, seed=1)
    angles = []
    for _ in range(2000):
        w, x, y, z = q.attitude((1.0, 0.0, 0.0, 0.0))
        assert w * w + x * x + y * y + z * z == pytest.approx(1.0, abs=1e-12)
        angles.append(2.0 * math.degrees(math.acos(min(1.0, abs(w)))))
    # the angle of a 3-axis 0.1 deg-per-axis rotation: Maxwell with sigma 0.1 deg, RMS 0.173 deg
    assert float(np.sqrt(np.mean(np.square(angles)))) == pytest.approx(0.1 * math.sqrt(3), rel=0.08)
    assert MocapNoise(0.0, 0.0).position((1.0, 2.0, 3.0)) == (1.0, 2.0, 3.0)
    with pytest.raises(ValueError):
        MocapNoise(float("nan"))


def test_ekf2_parameters_are_a_motion_capture_setup():
    p = EKF2_MOCAP_PARAMS
    assert p["EKF2_EV_CTRL"] == 1 | 2 | 8 and p["EKF2_HGT_REF"] == 3  # hpos, vpos, yaw; vision height
    assert p["EKF2_GPS_CTRL"] == 0 and p["EKF2_BARO_CTRL"] == 0 and p["EKF2_MAG_TYPE"] == 5
    assert p["EKF2_RNG_CTRL"] == 0 and p["SYS_HAS_GPS"] == 0 and p["SYS_HAS_MAG"] == 0
    # the fusion horizon short, and no unused sensor's default delay raising it again (EKF2.cpp)
    assert p["EKF2_DELAY_MAX"] <= 30 and p["EKF2_GPS_DELAY"] == 0 and p["EKF2_ASP_DELAY"] == 0


class _FakeSihLink:
    """PX4's SIH-display link as seen from the relay: sends HIL_STATE_QUATERNION and ATTITUDE
    of a known trajectory (vehicle time from 7 s on), records what comes back."""

    def __init__(self, relay_port: int, system: int = 2) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{relay_port}", source_system=system,
                                               source_component=1)
        self.got: dict[str, list] = {}
        self.stop = False
        self.sent_truth: list[tuple[float, float, float, float]] = []

    def run(self, duration: float = 4.0) -> None:
        t0 = time.monotonic()
        k = 0
        while not self.stop and time.monotonic() - t0 < duration:
            tv = 7.0 + k * 0.01
            north, east, down = 0.5 * math.sin(tv), 0.25 * tv, -1.0
            lat = LAT0 + math.degrees(north / EARTH_RADIUS)
            lon = LON0 + math.degrees(east / (EARTH_RADIUS * math.cos(math.radians(LAT0))))
            yaw = 0.3
            q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
            self.conn.mav.attitude_send(int(tv * 1e3), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
            self.conn.mav.hil_state_quaternion_send(0, q, 0.0, 0.0, 0.0, int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                    int(round((ALT0 - down) * 1e3)),
                                                    int(round(50 * math.cos(tv))), 25, 0, 0, 0, 0, 0, 0, 0)
            self.sent_truth.append((tv, north, east, down))
            k += 1
            while True:
                m = self.conn.recv_match(blocking=False)
                if m is None:
                    break
                self.got.setdefault(m.get_type(), []).append(m)
            time.sleep(0.01)


def _relay_against_fake(seconds: float, **kwargs) -> tuple[MocapRelay, _FakeSihLink]:
    """Run a MocapRelay (``kwargs`` to its constructor, system 2, 100 Hz) against a fake SIH link
    for ``seconds``; the stopped relay and the fake with what it got."""
    port = free_udp_port()
    relay = MocapRelay(f"udpin:127.0.0.1:{port}", 2, rate=100.0, **kwargs)
    th = threading.Thread(target=relay.run, kwargs={"duration": seconds + 1.0}, daemon=True)
    th.start()
    time.sleep(0.3)
    fake = _FakeSihLink(port)
    fake.run(seconds)
    relay.stop()
    th.join(5.0)
    assert not th.is_alive()
    return relay, fake


def test_relay_sends_odometry_origin_and_stream_requests_over_udp(tmp_path):
    truth_csv = tmp_path / "truth.csv"
    relay, fake = _relay_against_fake(4.0, noise=MocapNoise(5e-4, 0.1, seed=3), truth_path=truth_csv)
    st = relay.stats()
    assert st["sent"] > 150 and st["origin_sent"] == 3
    # the stream requests: HIL_STATE_QUATERNION and ATTITUDE at 100 Hz, HIL_ACTUATOR_CONTROLS off
    reqs = {(int(m.param1), m.param2) for m in fake.got.get("COMMAND_LONG", []) if m.command == 511}
    assert {(115, 10000.0), (30, 10000.0), (93, -1.0)} <= reqs
    # the global origin at the first sample's latitude / longitude (one the fake sent in its first
    # half second), altitude 0 (see the module)
    og = fake.got["SET_GPS_GLOBAL_ORIGIN"]
    assert len(og) == 3 and {(o.target_system, o.altitude) for o in og} == {(2, 0)}
    lat0, lon0, alt0 = relay.origin
    assert (og[0].latitude, og[0].longitude) == (round(lat0 * 1e7), round(lon0 * 1e7))
    o_n, o_e, _ = ned_from_geodetic(lat0, lon0, alt0, LAT0, LON0, ALT0)
    early = [(n, e) for t, n, e, d in fake.sent_truth if t < 7.5]
    assert min(math.dist((o_n, o_e), c) for c in early) < 0.012
    odo = fake.got["ODOMETRY"]
    assert len(odo) > 150
    assert {(o.frame_id, o.child_frame_id, o.estimator_type, o.quality) for o in odo} == {(1, 1, 3, 100)}
    assert all(math.isnan(o.vx) for o in odo) and all(math.isnan(o.pose_covariance[0]) for o in odo)
    # positions: from the origin (the first sample), within the noise + quantisation of the truth
    by_t = {round(t, 3): (n - o_n, e - o_e, d - (-1.0)) for t, n, e, d in fake.sent_truth}
    errs = []
    for o in odo[20:]:
        tv = round(o.time_usec * 1e-6, 2)  # the relay's vehicle time (ATTITUDE + wall clock): ms off
        cand = [by_t[k] for k in (round(tv + dk, 3) for dk in (-0.02, -0.01, 0.0, 0.01, 0.02)) if k in by_t]
        if cand:
            errs.append(min(math.dist((o.x, o.y, o.z), c) for c in cand))
    assert len(errs) > 100 and float(np.percentile(errs, 95)) < 0.012
    yaw = [math.atan2(2 * (o.q[0] * o.q[3] + o.q[1] * o.q[2]), 1 - 2 * (o.q[2] ** 2 + o.q[3] ** 2)) for o in odo]
    assert np.degrees(np.abs(np.array(yaw) - 0.3)).max() < 1.0
    # the truth CSV: columns, PX4's clock, no noise
    tr = read_truth(truth_csv)
    assert list(tr) == list(MocapRelay.TRUTH_COLUMNS) and len(tr["t"]) == st["sent"]
    assert 7.0 <= tr["t"][0] < 7.5 and np.all(np.diff(tr["t"]) > 0)


def _write_run(folder, offset: float, truth_bias=(0.0, 0.0, 0.0), clock_event=True):
    """A run folder: timeseries.csv (a 2 m step in y at t = 10 s), truth.csv on PX4's clock."""
    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(0.0, 20.0, 0.004)
    y = np.where(t < 10.0, 0.0, 2.0 * (1 - np.exp(-(t - 10.0) * 2.0)))
    phase = np.where(t < 2.0, "PREFLIGHT", np.where(t < 8.0, "SETTLE", "EXPERIMENT"))
    with open(folder / "timeseries.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "x", "y", "z", "x_d", "y_d", "z_d", "phase"])
        for ti, yi, ph in zip(t, y, phase):
            w.writerow([f"{ti:.3f}", "0.0", f"{yi:.5f}", "-1.0", "0.0", "2.0" if ti >= 10.0 else "0.0", "-1.0", ph])
    tt = np.arange(offset - 1.0, offset + 21.0, 0.008)
    yt = np.interp(tt - offset, t, y) + truth_bias[1]
    with open(folder / "truth.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(MocapRelay.TRUTH_COLUMNS)
        for ti, yi in zip(tt, yt):
            w.writerow([f"{ti:.4f}", f"{truth_bias[0]:.5f}", f"{yi:.5f}", f"{-1.0 + truth_bias[2]:.5f}",
                        1, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    with open(folder / "events.log", "w") as f:
        f.write("2026-12-20T00:00:00Z      0.000 CONNECTED system 2\n")
        if clock_event:
            f.write(f"2026-12-20T00:00:00Z      0.000 CLOCK flight time 0 = vehicle time {offset:.3f} s\n")


def test_truth_summary_uses_the_clock_event_and_measures_the_end(tmp_path):
    run = tmp_path / "run"
    _write_run(run, offset=5.336, truth_bias=(0.03, -0.04, 0.0))
    assert clock_offset(run / "events.log") == pytest.approx(5.336)
    s = truth_summary(run)
    assert s["clock_offset_from"] == "CLOCK event" and s["clock_offset_s"] == pytest.approx(5.336)
    assert s["estimate_vs_truth_rms_m"] == pytest.approx(0.05, abs=2e-3)       # the 3-4 cm bias
    assert s["end_error_true_m"] == pytest.approx(0.05, abs=2e-3)              # truth 5 cm off the target
    assert s["end_error_estimated_m"] < 1e-3                                  # the estimate says on it
    assert truth_summary(tmp_path / "nothing") == {}


def test_truth_alignment_without_the_clock_event_finds_the_offset(tmp_path):
    run = tmp_path / "run"
    _write_run(run, offset=6.2, clock_event=False)
    s = truth_summary(run)
    assert s["clock_offset_from"] == "least-squares alignment"
    assert s["clock_offset_s"] == pytest.approx(6.2, abs=0.005)
    assert s["estimate_vs_truth_rms_m"] < 2e-3
    t = np.linspace(0, 10, 500)
    p = np.column_stack([np.sin(t), np.cos(t), t * 0])
    d, rms = align_offset(t, p, t + 3.0, p)
    assert d == pytest.approx(3.0, abs=0.003) and rms < 1e-3


def test_relay_forwards_the_frames_px4_gets_to_the_client():
    """``forward``: every ODOMETRY frame PX4 gets goes, byte for byte, to the client's
    ``link.mocap_url`` too (the companion receives the same motion capture), and
    :class:`offboard.flight.mocap.MocapSource` takes each one."""
    from offboard.flight.mocap import MocapSource

    port = free_udp_port()
    src = MocapSource(f"udpin://127.0.0.1:{port}", time.perf_counter)
    done = threading.Event()

    def drain():  # as the flight's control steps do (a socket buffer holds ~100 datagrams)
        while not done.is_set():
            src.poll()
            time.sleep(0.005)

    th = threading.Thread(target=drain, daemon=True)
    th.start()
    try:
        relay, fake = _relay_against_fake(2.0, noise=MocapNoise(5e-4, 0.1, seed=3), forward=[("127.0.0.1", port)])
        st = relay.stats()
        time.sleep(0.05)
    finally:
        done.set()
        th.join(2.0)
        src.poll()
        src.close()
    assert st["sent"] > 100 and st["forwarded"] == st["sent"]
    assert src.received == st["sent"] and src.rejected == 0
    last = fake.got["ODOMETRY"][-1]
    assert src.fusion.p == pytest.approx([last.x, last.y, last.z], abs=0.02)
