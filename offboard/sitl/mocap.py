"""A motion-capture system for PX4 SITL: SIH's ground truth relayed to EKF2 as external vision.

The thesis's flights were flown in the FlyART arena with an OptiTrack motion capture system
whose poses the companion passes to PX4 (section 6.3.1): EKF2 then estimates the position from
millimetre-grade external vision instead of GPS, barometer and magnetometer. PX4 SITL with SIH
has no motion capture; by default its EKF2 fuses SIH's simulated GPS, barometer and
magnetometer (noise hard-coded in ``sih.cpp``), and its position estimate wanders 0.05-0.2 m/s
with jumps of 12 cm in a second (docs/px4_sitl.md): no controller can settle to centimetres on
that. :class:`MocapRelay` plays the OptiTrack: it reads SIH's ground truth on PX4's GCS link
(HIL_STATE_QUATERNION, PX4's ``streams/HIL_STATE_QUATERNION.hpp``: the
``vehicle_*_groundtruth`` topics SIH publishes), adds the noise of a motion-capture system
(seeded, default 0.5 mm and 0.1 deg, 1-sigma), sets EKF2's global origin to where the vehicle
stood (SET_GPS_GLOBAL_ORIGIN, as MAVROS does for a motion-capture lab: without an origin PX4 has
no global position nor home, and refuses to arm) and sends each sample back as ODOMETRY with
``estimator_type = MAV_ESTIMATOR_TYPE_VISION`` in ``MAV_FRAME_LOCAL_NED`` (PX4's
``mavlink_receiver.cpp`` ``handle_message_odometry`` publishes it as ``vehicle_visual_odometry``,
which EKF2 fuses; ``MAV_ESTIMATOR_TYPE_MOCAP`` would go to ``mocap_odometry``, which EKF2 does
not read). :data:`EKF2_MOCAP_PARAMS` configures EKF2 as a motion-capture lab does (PX4 docs,
"Using Vision or Motion Capture Systems"): external vision for horizontal and vertical position
and yaw, no GPS, barometer or magnetometer.

The relay is its own process (``python -m offboard.sitl.mocap``), as the motion-capture system
is its own machine: the flight client's process and its hot path are the same as against a real
vehicle. Its frame is NED with the origin where the vehicle stood when the relay started (the
arena's origin); PX4's time stamps the samples on receipt (no TIMESYNC is answered, so PX4's
``Timesync::sync_stamp`` uses the arrival time), so the latency is the relay's, about 1 ms.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time

import numpy as np

from offboard.flight.mocap import quat_mul

__all__ = ["EKF2_MOCAP_PARAMS", "EKF2_MOCAP_VELOCITY_PARAMS", "EARTH_RADIUS", "ned_from_geodetic", "MocapNoise",
           "MocapRelay", "main"]

#: PX4's ``CONSTANTS_RADIUS_OF_EARTH`` (m), the radius of its map projection (``geo.h``)
EARTH_RADIUS = 6371000.0

#: EKF2 as a motion-capture lab sets it (PX4 docs "Using Vision or Motion Capture Systems",
#: EKF2 parameter reference): external vision horizontal + vertical position + yaw
#: (EKF2_EV_CTRL bits 0, 1, 3) as the height reference, no GNSS / baro / magnetometer / range
#: finder fusion (SIH simulates all four; SYS_HAS_GPS / SYS_HAS_MAG 0 so their absence is no
#: arming failure), the noise from the parameters (mm-grade: PX4's lower bounds), and a short
#: fusion horizon: EKF2 fuses at EKF2_DELAY_MAX behind the newest IMU sample (raised to the
#: largest sensor delay, GPS's 110 ms and airspeed's 100 ms included even when unused:
#: EKF2.cpp), and its output predictor integrates SIH's noisy IMU over that horizon: with the
#: default 200 ms PX4's estimate was 4.9-5.1 cm RMS from the truth in yaw135, the motion
#: capture's samples notwithstanding. EKF2_EV_DELAY 4 ms: the mean age of a sample when the
#: relay sends it (HIL_STATE_QUATERNION comes every 8 ms) plus the loopback.
#: EKF2_GYR_NOISE / EKF2_ACC_NOISE: the IMU's noise, as a lab sets them from its IMU's data sheet or
#: a recorded hover. SIH's armed IMU (``sih.cpp``) has white gyro noise 0.14 / 0.07 / 0.03 rad/s and
#: accelerometer noise 0.5 / 1.7 / 1.4 m/s^2 (x / y / z); PX4's defaults (0.015 rad/s, 0.35 m/s^2)
#: are tuned for a real IMU 2-9 x quieter, so EKF2 trusted its IMU prediction over the motion
#: capture and PX4's position and attitude ran centimetres / degrees off the truth. Set to the
#: largest values PX4 accepts (``module.yaml``: 0.1 rad/s, 1.0 m/s^2). Measured on yaw135 (real
#: time under load 12-28, by SIH's truth, from 5 s after the step, alternating with the defaults,
#: docs/px4_sitl.md "Estimator"): PX4's position 2.0-3.3 cm RMS from the truth with the defaults
#: (4 runs), 1.6-2.3 cm with these (6 runs); the true end error 3.4-9.3 -> 3.0-6.9 cm.
EKF2_MOCAP_PARAMS = {
    "EKF2_EV_CTRL": 11,
    "EKF2_HGT_REF": 3,
    "EKF2_GPS_CTRL": 0,
    "EKF2_BARO_CTRL": 0,
    "EKF2_MAG_TYPE": 5,
    "EKF2_EV_NOISE_MD": 1,
    "EKF2_EVP_NOISE": 0.01,
    "EKF2_EVA_NOISE": 0.05,
    "EKF2_EV_DELAY": 4.0,
    "EKF2_DELAY_MAX": 20.0,
    "EKF2_GPS_DELAY": 0.0,
    "EKF2_ASP_DELAY": 0.0,
    "EKF2_RNG_CTRL": 0,
    "SYS_HAS_GPS": 0,
    "SYS_HAS_MAG": 0,
    "EKF2_GYR_NOISE": 0.1,
    "EKF2_ACC_NOISE": 1.0,
}

#: added when EKF2_EV_CTRL asks for the vision velocity (bit 2, e.g. 15; the relay then sends it:
#: :class:`MocapRelay` ``velocity``): EKF2_EVV_NOISE 0.02 m/s (the relayed velocity's 1 cm/s noise
#: plus HIL_STATE_QUATERNION's 1 cm/s quantisation, with margin; PX4's lower bound is 0.01)
EKF2_MOCAP_VELOCITY_PARAMS = {"EKF2_EVV_NOISE": 0.02}


def ned_from_geodetic(lat_deg: float, lon_deg: float, alt_m: float,
                      lat0_deg: float, lon0_deg: float, alt0_m: float) -> tuple[float, float, float]:
    """North, east, down (m) of a geodetic point from an origin: PX4's azimuthal equidistant
    map projection (``MapProjection::project``, ``src/lib/geo/geo.cpp``), down = -(alt - alt0).

    Parameters
    ----------
    lat_deg, lon_deg : float
        The point (deg, WGS-84 as PX4 reports it).
    alt_m : float
        Its altitude (m, AMSL).
    lat0_deg, lon0_deg, alt0_m : float
        The origin (deg, deg, m).
    """
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    lat0, lon0 = math.radians(lat0_deg), math.radians(lon0_deg)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    cos_d_lon = math.cos(lon - lon0)
    arg = max(-1.0, min(1.0, math.sin(lat0) * sin_lat + math.cos(lat0) * cos_lat * cos_d_lon))
    c = math.acos(arg)
    k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
    north = k * (math.cos(lat0) * sin_lat - math.sin(lat0) * cos_lat * cos_d_lon) * EARTH_RADIUS
    east = k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS
    return north, east, -(alt_m - alt0_m)


class QuantisedPositionFilter:
    """SIH's true position from HIL_STATE_QUATERNION's quantised fields: a complementary filter.

    HIL_STATE_QUATERNION carries the latitude and longitude as int32 degE7 (1.11 cm north,
    0.75 cm east at 47 deg), the altitude in mm and the velocity in cm/s. Integrating the velocity
    and pulling slowly towards the quantised position removes the staircase:
    ``p += v dt + (dt / tau) (p_q - p)``; the residual is the velocity quantisation integrated
    over ``tau`` (about 0.5 cm/s x 0.3 s = 1.5 mm) plus the filtered position quantisation
    (a few mm).

    Parameters
    ----------
    tau : float
        Time constant of the pull towards the quantised position, s.
    """

    def __init__(self, tau: float = 0.3) -> None:
        self.tau = float(tau)
        self.p: np.ndarray | None = None
        self.t: float | None = None

    def update(self, t: float, p_q, v) -> np.ndarray:
        """The filtered position (m) at vehicle time ``t`` (s) from the quantised position ``p_q``
        (m) and velocity ``v`` (m/s)."""
        p_q = np.asarray(p_q, dtype=float)
        if self.p is None or self.t is None or not (0.0 < t - self.t < 0.5):
            self.p, self.t = p_q.copy(), t  # first sample, or a gap / clock jump: restart
            return self.p.copy()
        dt = t - self.t
        self.t = t
        self.p = self.p + np.asarray(v, dtype=float) * dt
        self.p += min(1.0, dt / self.tau) * (p_q - self.p)
        return self.p.copy()


class MocapNoise:
    """White measurement noise of a motion-capture system, seeded.

    Parameters
    ----------
    pos_std : float
        Position noise, 1-sigma per axis (m). Default 0.5 mm (OptiTrack's typical residual).
    att_std_deg : float
        Attitude noise, 1-sigma per axis of a small rotation (deg). Default 0.1 deg.
    seed : int
        Seed of the generator (the same seed gives the same noise sequence).
    vel_std : float
        Velocity noise, 1-sigma per axis (m/s), of the relayed velocity (:class:`MocapRelay`
        ``velocity``). Default 1 cm/s: a motion-capture pipeline's filtered derivative.
    """

    def __init__(self, pos_std: float = 5e-4, att_std_deg: float = 0.1, seed: int = 0, vel_std: float = 0.01) -> None:
        if not all(math.isfinite(v) and v >= 0 for v in (pos_std, att_std_deg, vel_std)):
            raise ValueError("mocap noise: expected finite standard deviations >= 0")
        self.vel_std = float(vel_std)
        self.pos_std = float(pos_std)
        self.att_std = math.radians(att_std_deg)
        self.rng = np.random.default_rng(seed)

    def position(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """``p`` plus the position noise (m)."""
        if self.pos_std == 0.0:
            return p
        n = self.rng.normal(0.0, self.pos_std, 3)
        return p[0] + n[0], p[1] + n[1], p[2] + n[2]

    def velocity(self, v: tuple[float, float, float]) -> tuple[float, float, float]:
        """``v`` plus the velocity noise (m/s)."""
        if self.vel_std == 0.0:
            return v
        n = self.rng.normal(0.0, self.vel_std, 3)
        return v[0] + n[0], v[1] + n[1], v[2] + n[2]

    def attitude(self, q: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """``q`` (w, x, y, z, body to NED) times a small random rotation of the attitude noise."""
        if self.att_std == 0.0:
            return q
        d = self.rng.normal(0.0, self.att_std, 3) * 0.5  # the small-angle quaternion (1, d/2)
        w, x, y, z = quat_mul(q, (1.0, float(d[0]), float(d[1]), float(d[2])))
        s = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
        return w * s, x * s, y * s, z * s


class MocapRelay:
    """SIH ground truth -> ODOMETRY (external vision) on PX4's GCS link (see the module doc).

    Parameters
    ----------
    url : str
        pymavlink URL of PX4's SIH-display link, ``udpin:0.0.0.0:19410+N`` for instance N
        (PX4 sends there; the relay answers to where it hears PX4 from).
    target_system : int
        PX4's MAV_SYS_ID.
    rate : float
        Samples per second asked for (HIL_STATE_QUATERNION's interval), Hz. Default 100.
    noise : MocapNoise, optional
        Default :class:`MocapNoise` with seed 0.
    speed : float
        PX4's speed factor (``PX4_SIM_SPEED_FACTOR``): vehicle seconds per wall second.
    truth_path : path, optional
        Where the ground truth of every sample (without the noise) is written as CSV: ``t``
        (PX4's clock, s: :meth:`vehicle_time`), ``x, y, z`` (m, NED from the origin), ``qw, qx, qy, qz``, ``vx, vy, vz``
        (m/s, NED), ``p, q, r`` (rad/s, body).
    forward : sequence of (str, int), optional
        More UDP addresses each ODOMETRY frame is sent to, byte for byte the one PX4 gets: the
        flight client with ``link.position_source = "mocap"`` (:mod:`offboard.flight.mocap`), as
        a lab's motion-capture bridge serves both the autopilot and the companion.
    velocity : bool
        Also send the true velocity (HIL_STATE_QUATERNION's cm/s, NED, plus the noise's
        ``vel_std``) in ODOMETRY's vx, vy, vz (``child_frame_id`` MAV_FRAME_LOCAL_NED: PX4 takes it
        as a NED velocity), as a lab's motion-capture bridge forwards the twist; EKF2 fuses it with
        EKF2_EV_CTRL bit 2. Default False: NaN (position and yaw only).
    """

    #: the ground-truth CSV's columns
    TRUTH_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "vx", "vy", "vz", "p", "q", "r")

    #: MAVLink ids used
    HIL_STATE_QUATERNION = 115
    ATTITUDE = 30
    HIL_ACTUATOR_CONTROLS = 93
    MAV_CMD_SET_MESSAGE_INTERVAL = 511
    MAV_FRAME_LOCAL_NED = 1
    MAV_ESTIMATOR_TYPE_VISION = 3

    def __init__(self, url: str, target_system: int, rate: float = 100.0, noise: MocapNoise | None = None,
                 truth_path=None, speed: float = 1.0, velocity: bool = False, forward=()) -> None:
        if not (math.isfinite(rate) and 1.0 <= rate <= 500.0):
            raise ValueError(f"mocap rate {rate!r}: expected 1-500 Hz")
        self.url = url
        self.target_system = int(target_system)
        self.rate = float(rate)
        self.noise = noise if noise is not None else MocapNoise()
        self.origin: tuple[float, float, float] | None = None
        self.sent = 0
        self.received = 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.last_ned: tuple[float, float, float] | None = None
        self.truth_path = truth_path
        self.velocity = bool(velocity)
        self.forward = [(str(h), int(p)) for h, p in forward]
        self.forwarded = 0
        self.speed = float(speed)
        self.filter = QuantisedPositionFilter()
        self._clock: tuple[float, float] | None = None
        self.origin_sent = 0
        self.requested = 0
        self._stop = False
        self._conn = None

    def stop(self) -> None:
        self._stop = True

    def truth(self, msg, t: float) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """The true pose of one HIL_STATE_QUATERNION at vehicle time ``t`` (s): NED position from
        the origin (the first sample's position, m; through :class:`QuantisedPositionFilter`)
        and the body-to-NED quaternion (w, x, y, z)."""
        lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3
        if self.origin is None:
            self.origin = (lat, lon, alt)
        p_q = ned_from_geodetic(lat, lon, alt, *self.origin)
        p = self.filter.update(t, p_q, (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01))
        return (float(p[0]), float(p[1]), float(p[2])), tuple(float(v) for v in msg.attitude_quaternion)

    def vehicle_time(self, now: float) -> float:
        """PX4's clock (s) at our monotonic time ``now``: the newest ``time_boot_ms`` seen on the
        link plus the wall time since, times the speed factor (HIL_STATE_QUATERNION's own
        ``time_usec`` is 0 in this PX4: the stream does not fill it)."""
        if self._clock is None:
            return 0.0
        tv, tm = self._clock
        return tv + (now - tm) * self.speed

    def _request_stream(self, conn) -> None:
        for msg_id, interval in ((self.HIL_STATE_QUATERNION, 1e6 / self.rate), (self.ATTITUDE, 1e6 / self.rate),
                                 (self.HIL_ACTUATOR_CONTROLS, -1)):  # ATTITUDE: PX4's clock (time_boot_ms)
            conn.mav.command_long_send(self.target_system, 1, self.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       msg_id, interval, 0, 0, 0, 0, 0)

    def run(self, duration: float | None = None) -> dict:
        """Relay until :meth:`stop` (or SIGTERM in :func:`main`) or ``duration`` s; returns :meth:`stats`."""
        os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY's estimator_type and quality are MAVLink 2 extensions
        from pymavlink import mavutil

        # source component 197: MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
        conn = mavutil.mavlink_connection(self.url, source_system=250, source_component=197,
                                          autoreconnect=False, dialect="common")
        self._conn = conn
        nan = float("nan")
        cov_pose = [nan] + [0.0] * 20  # unknown: EKF2_EV_NOISE_MD = 1 takes the parameters
        cov_vel = [nan] + [0.0] * 20
        t_end = None if duration is None else time.monotonic() + duration
        t_req = t_origin = 0.0
        fwd = None
        if self.forward:
            import socket

            fwd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        truth = open(self.truth_path, "w", encoding="ascii", buffering=1 << 16) if self.truth_path else None
        if truth is not None:
            truth.write(",".join(self.TRUTH_COLUMNS) + "\n")
        try:
            while not self._stop and (t_end is None or time.monotonic() < t_end):
                now = time.monotonic()
                heard = bool(getattr(conn, "clients", None)) or getattr(conn, "last_address", None) is not None
                if heard and (not self.requested or (self._clock is None and now - t_req > 0.5)):
                    # ask (again) until ATTITUDE comes, once PX4 is heard (udpin answers where it heard)
                    conn.mav.heartbeat_send(18, 8, 0, 0, 0)  # MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID
                    self._request_stream(conn)
                    self.requested += 1
                    t_req = now
                msg = conn.recv_match(type=["HIL_STATE_QUATERNION", "ATTITUDE"], blocking=True, timeout=0.2)
                if msg is None or msg.get_srcSystem() != self.target_system:
                    continue
                now = time.monotonic()
                if msg.get_type() == "ATTITUDE":
                    self._clock = (msg.time_boot_ms * 1e-3, now)
                    continue
                if self._clock is None:
                    continue  # no vehicle time yet
                self.received += 1
                t_v = self.vehicle_time(now)
                p_true, q_true = self.truth(msg, t_v)
                if self.origin_sent < 3 and (self.origin_sent == 0 or now - t_origin > 1.0):
                    # EKF2's global origin, as a mocap lab's MAVROS sets it: without it PX4 has no
                    # global position nor home and refuses to arm (health: global position estimate)
                    # at altitude 0: with vision as its height reference this EKF2 takes the altitude
                    # as -z of the vision frame (ev_height_control.cpp resetAltitudeTo(-measurement)),
                    # so an origin at the true 489 m would put the local z at +489 m
                    lat0, lon0, _ = self.origin
                    conn.mav.set_gps_global_origin_send(self.target_system, int(round(lat0 * 1e7)),
                                                        int(round(lon0 * 1e7)), 0, int(t_v * 1e6))
                    self.origin_sent += 1
                    t_origin = now
                (x, y, z), q = self.noise.position(p_true), self.noise.attitude(q_true)
                if self.velocity:
                    vx, vy, vz = self.noise.velocity((msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01))
                else:
                    vx = vy = vz = nan
                if not all(math.isfinite(v) for v in (x, y, z, *q)):
                    continue
                if truth is not None:
                    truth.write(f"{t_v:.4f},{p_true[0]:.5f},{p_true[1]:.5f},{p_true[2]:.5f},"
                                f"{q_true[0]:.6f},{q_true[1]:.6f},{q_true[2]:.6f},{q_true[3]:.6f},"
                                f"{msg.vx * 0.01:.2f},{msg.vy * 0.01:.2f},{msg.vz * 0.01:.2f},"
                                f"{msg.rollspeed:.5f},{msg.pitchspeed:.5f},{msg.yawspeed:.5f}\n")
                odom = conn.mav.odometry_encode(int(t_v * 1e6), self.MAV_FRAME_LOCAL_NED, self.MAV_FRAME_LOCAL_NED,
                                                x, y, z, list(q), vx, vy, vz, nan, nan, nan, cov_pose, cov_vel,
                                                0, self.MAV_ESTIMATOR_TYPE_VISION, 100)
                conn.mav.send(odom)  # what odometry_send does
                if fwd is not None:
                    frame = odom.get_msgbuf()  # the bytes PX4 got
                    for addr in self.forward:
                        try:
                            fwd.sendto(frame, addr)
                            self.forwarded += 1
                        except OSError:
                            pass  # the client not listening (yet): PX4's copy went out
                self.sent += 1
                self.last_ned = (x, y, z)
                if self.t_first is None:
                    self.t_first = now
                self.t_last = now
        finally:
            conn.close()
            if fwd is not None:
                fwd.close()
            if truth is not None:
                truth.close()
        return self.stats()

    def stats(self) -> dict:
        """Samples received and sent, the mean rate (Hz of wall time) and the origin."""
        span = (self.t_last - self.t_first) if self.t_first is not None and self.t_last is not None else 0.0
        return {"received": self.received, "sent": self.sent,
                "rate_hz": round((self.sent - 1) / span, 1) if span > 0 and self.sent > 1 else None,
                "origin_lat_lon_alt": self.origin, "origin_sent": self.origin_sent, "last_ned": self.last_ned,
                "noise": {"pos_std_m": self.noise.pos_std, "att_std_deg": math.degrees(self.noise.att_std),
                          "vel_std_m_s": self.noise.vel_std}, "velocity": self.velocity,
                "forwarded": self.forwarded}


def main(argv: list[str] | None = None) -> int:
    """``python -m offboard.sitl.mocap --url udpin:0.0.0.0:19411 --system 2 [--rate 100]
    [--pos-std M] [--att-std DEG] [--vel-std M/S] [--velocity] [--seed N] [--stats FILE] [--truth CSV]
    [--speed K] [--parent-pid PID]``:
    relay until SIGTERM / SIGINT (or the parent's death); the statistics go to FILE (JSON) at
    the end, the ground truth to CSV as it comes."""
    p = argparse.ArgumentParser(prog="python -m offboard.sitl.mocap", description=__doc__.splitlines()[0])
    p.add_argument("--url", required=True)
    p.add_argument("--system", type=int, required=True)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--pos-std", type=float, default=5e-4)
    p.add_argument("--att-std", type=float, default=0.1)
    p.add_argument("--vel-std", type=float, default=0.01)
    p.add_argument("--velocity", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stats", default=None)
    p.add_argument("--truth", default=None)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--parent-pid", type=int, default=None)
    p.add_argument("--forward", action="append", default=[], metavar="HOST:PORT",
                   help="also send every pose to HOST:PORT (repeatable): the flight client's link.mocap_url")
    a = p.parse_args(argv)
    try:
        forward = []
        for item in a.forward:
            host, sep, port = item.rpartition(":")
            if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
                raise ValueError(f"--forward {item!r}: expected HOST:PORT")
            forward.append((host, int(port)))
        relay = MocapRelay(a.url, a.system, a.rate, MocapNoise(a.pos_std, a.att_std, a.seed, a.vel_std), a.truth,
                           a.speed, velocity=a.velocity, forward=forward)
    except ValueError as exc:
        print(f"mocap: {exc}", file=sys.stderr)
        return 2

    def _stop(*_):
        relay.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if a.parent_pid is not None:
        try:
            import ctypes
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
        if os.getppid() != a.parent_pid:
            return 1
    stats = relay.run()
    if a.stats:
        try:
            with open(a.stats, "w", encoding="utf-8") as f:
                json.dump(stats, f)
        except OSError:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
