"""The motion-capture pose straight into our position loop (``link.position_source = "mocap"``).

A motion-capture lab (the thesis's FlyART arena with OptiTrack, section 6.3.1) has the pose of
the vehicle at millimetre level on the ground; the usual set-up passes it to PX4, whose EKF2 fuses
it with the IMU, and flies on PX4's fused estimate (``link.position_source = "px4"``, the
default). On PX4 SITL with SIH that estimate is 1-1.3 cm and 3 cm/s off the truth at 0.1-1 Hz
(EKF2 on SIH's noisy IMU, docs/px4_sitl.md "Estimator"), and a position loop that follows it
wanders with it. A lab whose companion also receives the motion capture can close its position
loop on the measurement itself, as the thesis's MRAC / L1 outer loop did: the attitude and the
body rates still come from PX4 (the inner loop needs them at IMU rate), the position and the
velocity from :class:`MocapFusion`.

Why a complementary filter and not the raw pose (measured on PX4 SITL, docs/px4_sitl.md):
the position loop needs a velocity, and a motion-capture system gives none (OptiTrack's NatNet,
VRPN and MAVROS's ``mocap`` plugin forward the pose). Differencing a 100 Hz pose with 0.5 mm
noise gives 7 cm/s of white noise per sample; a tracking filter that smooths it lags the
velocity by ``2 a / omega`` under an acceleration ``a``. :class:`MocapFusion` instead integrates
PX4's velocity estimate (IMU-driven, no lag) between poses and corrects position and a velocity
offset from each pose: the low frequencies (where EKF2 is centimetres off) come from the motion
capture, the high ones from PX4's IMU integration.

Why this route for issue 15's "below 5 cm within 5 s of the step" on PX4 SITL (measured, by SIH's
truth, docs/px4_sitl.md "The position loop on the motion capture"): on PX4's estimate yaw135 was
below 5 cm 13-87 % of the time from step + 5 s (1 s running-mean peaks 4.5-8.6 cm); on the motion
capture 47-100 % for the four step flights, both laws (peaks 2.2-6.0 cm; the line held in 16 of 20
flights, under load). A faster position
integrator (ki 2.0) did not help on the estimate (18-63 %) and would move chapter 6's flights; a
stiffer loop breaks chapter 6's yaw comparisons (issue 15's stop notes).

The attitude too (measured, docs/px4_sitl.md "The attitude from the motion capture, and the late
state"): the flights fly body-rate setpoints, so our attitude loop closes on PX4's attitude, and
EKF2's on SIH is 0.2-0.3 deg off the truth at 0.1-1 Hz (1 deg after a step): a horizontal force of
``g`` times that, which was the 1-4 cm wander. :meth:`MocapFusion.attitude` turns EKF2's attitude
by the low-passed rotation to the pose's (10 rad/s), and a state older than the newest pose
(MAVSDK's queue: 22-39 ms, up to 150 ms under load) has its attitude predicted to the pose's time
with its own body rate (:meth:`MocapFusion.lead`). yaw135 on PX4 SITL: the 0.1-0.3 Hz wander 0.94 /
1.02 cm -> 0.13 / 0.23 cm (x / y); every pymavlink step flight with its states on time peaked at
1.4-2.5 cm from step + 5 s.

:class:`MocapFusion` is the pure filter; :class:`MocapSource` the thin I/O layer: a UDP socket
the motion-capture bridge sends MAVLink ODOMETRY (#331) or ATT_POS_MOCAP (#138) to (the frames a
lab's bridge sends PX4; :mod:`offboard.sitl.mocap` ``--forward`` and ``mock-fcu --mocap-out``
send the same), drained without blocking at every control step.
"""

from __future__ import annotations

import math
import socket
from collections import deque
from dataclasses import replace

from offboard.control.so3 import quat_mul

__all__ = ["MocapFusion", "MocapSource", "MOCAP_MAX_ABS", "quat_mul", "unit_quat", "pose_attitude", "rotvec",
           "quat_exp"]

#: Largest |coordinate| (m) of a pose taken: beyond it a sample is hostile or broken (FlyART is
#: 6 x 12 x 4 m; a geofence wider than 1 km is not a motion-capture volume)
MOCAP_MAX_ABS = 1000.0


def unit_quat(q) -> tuple[float, float, float, float] | None:
    """``q`` (w, x, y, z) normalised, or None when it is not finite or its norm is not within
    10 % of 1 (a broken or hostile sample)."""
    try:
        w, x, y, z = (float(v) for v in q)
    except (TypeError, ValueError):
        return None
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(n) and 0.9 <= n <= 1.1):
        return None
    return w / n, x / n, y / n, z / n


def pose_attitude(q) -> tuple[float, float, float, float] | None:
    """The attitude of a pose: :func:`unit_quat`, or None for exactly the null rotation
    ``(1, 0, 0, 0)``, what a position-only bridge (and ``mock-fcu --mocap-out``) fills in: a
    measured attitude with noise is never exactly it."""
    try:
        if float(q[0]) == 1.0 and float(q[1]) == 0.0 and float(q[2]) == 0.0 and float(q[3]) == 0.0:
            return None
    except (TypeError, ValueError, IndexError):
        return None
    return unit_quat(q)


def rotvec(q) -> tuple[float, float, float]:
    """The rotation vector (rad) of the unit quaternion ``q``, angle in [0, pi]."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return 2.0 * x, 2.0 * y, 2.0 * z
    k = 2.0 * math.atan2(n, w) / n
    return k * x, k * y, k * z


def _nlerp(a, b, u: float) -> tuple[float, float, float, float]:
    """The normalised linear interpolation of unit quaternions ``a`` -> ``b`` at ``u`` in [0, 1]."""
    if a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
    u = min(1.0, max(0.0, u))
    q = [a[i] + u * (b[i] - a[i]) for i in range(4)]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def quat_exp(r) -> tuple[float, float, float, float]:
    """The unit quaternion of the rotation vector ``r`` (rad)."""
    a = math.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
    if a < 1e-12:
        return 1.0, 0.5 * r[0], 0.5 * r[1], 0.5 * r[2]
    k = math.sin(0.5 * a) / a
    return math.cos(0.5 * a), k * r[0], k * r[1], k * r[2]


class MocapFusion:
    """Position and velocity from motion-capture poses and the vehicle's velocity estimate.

    A second-order complementary filter (the position form of a Luenberger observer of
    ``p' = v_est + b``, ``b' = 0``): between poses it predicts ``p += (v_est + b) dt`` with the
    vehicle's own velocity estimate ``v_est`` (PX4's EKF2: IMU-driven, no lag, but centimetres
    per second off at low frequency); at each pose ``p_m`` it corrects ``p += k1 e`` and
    ``b += k2 e`` with ``e = p_m - p``, ``k1 = 1 - exp(-2 zeta omega dt)`` (about ``2 zeta omega dt``),
    ``k2 = omega^2 dt``. The output position follows the motion capture below ``omega`` and
    the velocity is ``v_est + b``: ``b`` cancels the estimate's error below ``omega``. The
    closed-loop error dynamics are ``s^2 + 2 zeta omega s + omega^2``.

    Why ``omega`` = 20 rad/s (3.2 Hz), ``zeta`` = 1: EKF2's velocity error on SIH sits at
    0.1-1 Hz (docs/px4_sitl.md), well below; the position loop's own bandwidth is ~2 rad/s
    (``kp = kd = 4``), 10 x below, so the filter adds no visible lag to chapter 6's
    responses; a 100 Hz pose stream is 30 x faster (``omega dt`` = 0.2: a sampled
    filter well inside its stable range).

    Parameters
    ----------
    omega : float
        Cross-over frequency, rad/s (> 0).
    zeta : float
        Damping of the error dynamics (> 0).
    omega_att : float
        Cut-off (rad/s, >= 0; 0: off) of the attitude correction (:meth:`attitude`): below it
        the attitude is the motion capture's, above it PX4's. 10 rad/s (1.6 Hz): EKF2's tilt
        error on SIH sits at 0.1-1 Hz; 0.1 deg of pose noise at 100 Hz leaves 0.02 deg.
    """

    #: how far back (s) the fused positions are kept for delayed poses: an older pose on the
    #: vehicle's clock (up to 1 s behind) is dropped (``too_old``). With the correction carried
    #: to now, delays up to 0.3 s were stable in simulation (2 m/s, 20 rad/s: 0.6 mm at 20 ms,
    #: 3 mm at 0.1 s, 2.4 cm at 0.3 s late), 0.45 s diverged: 0.2 s keeps a margin
    HISTORY = 0.2
    #: longest pose interval (s) the gains are computed for (``omega dt`` = 0.5)
    MAX_DT = 0.025

    #: longest lead (s) a state is predicted forward by (:meth:`lead`): MAVSDK's states came 35-170
    #: ms behind the poses under load; beyond this the link is stalled, not late
    MAX_LEAD = 0.15
    #: largest attitude innovation (rad) taken: a pose whose attitude is further than this from
    #: the vehicle's estimate (EKF2 fusing the same motion capture: 0.1-1 deg) is a broken or
    #: misaligned sample; its position is still fused
    MAX_ATT_ERR = 0.2

    def __init__(self, omega: float = 20.0, zeta: float = 1.0, omega_att: float = 10.0) -> None:
        if not (math.isfinite(omega) and omega > 0.0 and math.isfinite(zeta) and zeta > 0.0):
            raise ValueError("mocap fusion: expected finite omega > 0 and zeta > 0")
        if not (math.isfinite(omega_att) and omega_att >= 0.0):
            raise ValueError("mocap fusion: expected a finite omega_att >= 0 (0: no attitude correction)")
        self.omega = float(omega)
        self.zeta = float(zeta)
        self.omega_att = float(omega_att)
        self.reset()

    def reset(self) -> None:
        """Forget everything (the next pose starts the filter again)."""
        self.p: list[float] | None = None  # fused position, m (NED)
        self.b = [0.0, 0.0, 0.0]  # velocity offset of the estimate, m/s
        self.t: float | None = None  # time of the last prediction, s (the vehicle's clock)
        self.t_pose: float | None = None  # time of the last pose, s (the source's clock)
        self.poses = 0
        self.delayed = 0  # poses compared with the fused position of their own instant
        self.too_old = 0  # poses 0.2-1 s behind on the vehicle's clock: dropped
        # (t, p - c) of the last HISTORY s, c the sum of the position corrections: the fused
        # position at t as corrected since is then the entry + c (corrections shift it all)
        self._hist: deque = deque()
        self._c = [0.0, 0.0, 0.0]
        # poses stamped ahead of the newest state (a link whose states come late: MAVSDK's
        # queue held them 30-80 ms behind the poses), fused when the states reach their time
        self._ahead: deque = deque()
        self.held = 0  # poses held until the states reached their time
        # the attitude: the world-frame rotation vector (rad) from the vehicle's estimate to the
        # motion capture's attitude, low-passed at omega_att (see :meth:`attitude`)
        self.eps = [0.0, 0.0, 0.0]
        self.q_est: tuple | None = None  # the newest attitude estimate given to predict
        self.att_poses = 0  # poses whose attitude was fused
        self.att_rejected = 0  # poses whose attitude was further than MAX_ATT_ERR from the estimate
        self.t_pose_newest: float | None = None  # the newest pose's time on the vehicle's clock, s
        self.leads = 0  # leads taken (:meth:`lead`), their sum and largest, s
        self.lead_sum = 0.0
        self.lead_max = 0.0

    def predict(self, t: float, v_est, q_est=None) -> None:
        """Advance to time ``t`` (s, the vehicle's clock) with the vehicle's velocity estimate
        ``v_est`` (m/s, NED) and, optionally, its attitude estimate ``q_est`` (w, x, y, z, body
        FRD to NED: kept beside the position for the poses of this instant); a step back or of
        0.5 s or more only moves the clock."""
        t_prev, self.t = self.t, t
        if q_est is not None:
            self.q_est = unit_quat(q_est)
        p = self.p
        if p is None:
            return
        dt = -1.0 if t_prev is None else t - t_prev
        if 0.0 < dt < 0.5:
            b = self.b
            p[0] += (v_est[0] + b[0]) * dt
            p[1] += (v_est[1] + b[1]) * dt
            p[2] += (v_est[2] + b[2]) * dt
        elif dt != 0.0:
            self._hist.clear()
        c, h = self._c, self._hist
        h.append((t, p[0] - c[0], p[1] - c[1], p[2] - c[2], self.q_est if q_est is not None else None))
        while h[0][0] < t - self.HISTORY:
            h.popleft()
        ahead = self._ahead
        while ahead and ahead[0][0] <= t + 1e-6:
            t_pose, p_m, q_m = ahead.popleft()
            self._fuse(t_pose, p_m, q_m)

    def correct(self, t: float, p_m, q_m=None) -> None:
        """Fuse a pose ``p_m`` (m, NED) taken at ``t`` (s). When ``t`` is on the vehicle's clock
        and within :attr:`HISTORY` s behind the last prediction (a motion capture that stamps its
        poses in vehicle time: the SITL relay, the mock), the pose is compared with the fused
        position of that instant, as EKF2 fuses a delayed measurement at its own time horizon:
        a late pose (the relay under load, a lab's network) then does not pull the position back
        along the path flown since. Otherwise (another clock, no stamp) with the newest. Only the
        intervals between poses set the gains. A pose stamped up to 1 s AHEAD of the newest
        state (states that come late: MAVSDK's queue) is held and fused when :meth:`predict`
        reaches its time, so that the loop never mixes a newer pose with an older state (which
        pulled the fused position ahead and, through ``b``, tilted the vehicle past 70 deg on the
        mock). The first pose, or one after a gap of 0.5 s or a clock jump, restarts the filter
        at ``p_m``. The pose's attitude ``q_m`` (w, x, y, z, body FRD to NED; optional) is compared
        with the attitude estimate of the same instant (:meth:`attitude`)."""
        h = self._hist
        if self.p is not None and h and h[-1][0] - 1.0 <= t <= h[-1][0] + 1.0:
            # on the vehicle's clock: the lead of the states (:meth:`lead`)
            if self.t_pose_newest is None or t > self.t_pose_newest:
                self.t_pose_newest = t
        if self.p is not None and h and h[-1][0] + 1e-6 < t <= h[-1][0] + 1.0:
            # ahead of the newest state on the vehicle's clock: held until the states get there
            if len(self._ahead) < 200:
                self._ahead.append((t, (float(p_m[0]), float(p_m[1]), float(p_m[2])), q_m))
                self.held += 1
            return
        self._fuse(t, p_m, q_m)

    def _fuse(self, t: float, p_m, q_m=None) -> None:
        p = self.p
        h = self._hist
        if p is not None and h and h[-1][0] - 1.0 <= t < h[0][0] and h[-1][0] - h[0][0] >= self.HISTORY - 0.02:
            self.too_old += 1  # on the vehicle's clock but older than the history: stale
            return
        dt = None if self.t_pose is None else t - self.t_pose
        self.t_pose = t
        self.poses += 1
        if p is None or dt is None or not (0.0 < dt < 0.5):
            self.p = [float(p_m[0]), float(p_m[1]), float(p_m[2])]
            self.b = [0.0, 0.0, 0.0]
            self._c = [0.0, 0.0, 0.0]
            self._hist.clear()
            self._ahead.clear()
            self.eps = [0.0, 0.0, 0.0]
            self._fuse_attitude(q_m, self.q_est, 1.0)
            return
        ref = p
        age = 0.0
        c = self._c
        q_ref = self.q_est
        if h and h[0][0] <= t <= h[-1][0] + 1e-6:
            while len(h) > 1 and h[1][0] <= t + 1e-6:
                h.popleft()  # the poses come in order: what precedes this one is not needed again
            e0 = h[0]
            ref = [e0[1] + c[0], e0[2] + c[1], e0[3] + c[2]]
            age = max(0.0, h[-1][0] - e0[0])
            self.delayed += 1
            q_ref = e0[4]
            if len(h) > 1 and q_ref is not None and h[1][4] is not None and h[1][0] > e0[0]:
                q_ref = _nlerp(q_ref, h[1][4], (t - e0[0]) / (h[1][0] - e0[0]))
        # the gains of a pose interval of at most MAX_DT: after a stall the relay's poses come
        # bunched with irregular stamps, and omega dt near 1 or above made the sampled filter
        # overcorrect and diverge (PX4 SITL under load: a geofence abort at 9.8 m)
        dt = min(dt, self.MAX_DT)
        k1 = 1.0 - math.exp(-2.0 * self.zeta * self.omega * dt)
        k2 = self.omega * self.omega * dt
        # the correction of the pose's instant carried to now (b acted for ``age`` s), never more
        # than the whole innovation
        kp = min(1.0, k1 + k2 * age)
        b = self.b
        for i in range(3):
            e = p_m[i] - ref[i]
            p[i] += kp * e
            c[i] += kp * e
            b[i] += k2 * e
        self._fuse_attitude(q_m, q_ref, 1.0 - math.exp(-self.omega_att * dt))

    def _fuse_attitude(self, q_m, q_ref, k: float) -> None:
        """Move the attitude correction ``eps`` by ``k`` of the way to the rotation from the
        estimate ``q_ref`` (of the pose's instant) to the pose's attitude ``q_m``."""
        if q_m is None or q_ref is None or self.omega_att == 0.0:
            return
        q_m = unit_quat(q_m)
        if q_m is None:
            self.att_rejected += 1
            return
        w, x, y, z = q_ref
        d = rotvec(quat_mul(q_m, (w, -x, -y, -z)))  # world frame: q_m = exp(d) q_ref
        if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] > self.MAX_ATT_ERR * self.MAX_ATT_ERR:
            self.att_rejected += 1
            return
        eps = self.eps
        for i in range(3):
            eps[i] += k * (d[i] - eps[i])
        self.att_poses += 1

    def lead(self) -> float:
        """How far (s) the newest pose is ahead of the newest state on the vehicle's clock, 0 to
        :attr:`MAX_LEAD`: the age of the state the loop is about to fly on. Over pymavlink it is
        the pose interval's jitter (0-10 ms), over MAVSDK under load 30-170 ms (its queue holds the
        states), enough to destabilise the attitude loop (tilt past 70 deg in the take-off)."""
        tp, t = self.t_pose_newest, self.t
        if tp is None or t is None or tp <= t:
            return 0.0
        d = tp - t
        return self.MAX_LEAD if d > self.MAX_LEAD else d

    def attitude(self, q_est) -> tuple[float, float, float, float]:
        """The attitude ``exp(eps) q_est`` (w, x, y, z, body FRD to NED): the vehicle's estimate
        ``q_est`` (EKF2: IMU-driven, no lag) turned by the low-passed world-frame rotation from
        the estimate to the motion capture. Below ``omega_att`` the attitude is the motion
        capture's, above it the estimate's: EKF2's tilt error on SIH (0.2-0.3 deg RMS at
        0.1-1 Hz, 1 deg after the steps, measured by SIH's truth, docs/px4_sitl.md "The attitude
        from the motion capture") is a horizontal force of ``g`` times it (4-17 cm/s^2) that our
        attitude loop (body-rate setpoints: the loop closes on this attitude) would otherwise
        fly; ``q_est`` itself when the correction is off or before any pose with an attitude."""
        q = unit_quat(q_est)
        if q is None:
            return tuple(q_est)
        e = self.eps
        if self.omega_att == 0.0 or (e[0] == 0.0 and e[1] == 0.0 and e[2] == 0.0):
            return q
        return quat_mul(quat_exp(e), q)

    def state(self, v_est) -> tuple[tuple, tuple] | None:
        """The fused position and velocity ``(p, v)`` (m, m/s) for the estimate ``v_est``, or None
        before the first pose."""
        p, b = self.p, self.b
        if p is None:
            return None
        return (p[0], p[1], p[2]), (v_est[0] + b[0], v_est[1] + b[1], v_est[2] + b[2])


class MocapSource:
    """Motion-capture poses from a UDP socket into :class:`MocapFusion`, drained at each step.

    Parameters
    ----------
    url : str
        ``udpin://HOST:PORT`` to listen on (the bridge sends there).
    clock : callable
        Wall clock, s (``time.perf_counter``): a pose's arrival time, when its ``time_usec`` is 0.
    timeout : float
        A pose older than this (s of the source's clock as seen by the vehicle's) is stale:
        :meth:`fresh` is False.
    fusion : MocapFusion, optional

    Notes
    -----
    A datagram of one unsigned MAVLink 2 frame is decoded with one ``struct`` call
    (:class:`~offboard.link.mavlink_codec.FrameCodec`), anything else (MAVLink 1, several frames,
    signed) by pymavlink, any system id. A
    datagram that is not a valid ODOMETRY / ATT_POS_MOCAP, a non-finite or out-of-range
    (:data:`MOCAP_MAX_ABS`) pose is counted in ``rejected`` and changes nothing. ODOMETRY must be
    in MAV_FRAME_LOCAL_NED (1) or MAV_FRAME_LOCAL_FRD (20, PX4 takes it as NED when the frame is
    aligned, EKF2_EV_CTRL's yaw fusion); others are rejected.
    """

    ODOMETRY = 331
    ATT_POS_MOCAP = 138
    FRAMES = (1, 20)

    def __init__(self, url: str, clock, timeout: float = 0.25, fusion: MocapFusion | None = None) -> None:
        from pymavlink.dialects.v20 import common as mavlink

        from offboard.link.linkurl import parse_url

        u = parse_url(url)
        if u.scheme != "udpin":
            raise ValueError(f"link.mocap_url {url!r}: expected udpin://HOST:PORT")
        self.url = url
        self.clock = clock
        self.timeout = float(timeout)
        self.fusion = fusion if fusion is not None else MocapFusion()
        from offboard.link.mavlink_codec import FrameCodec

        self._mav = mavlink.MAVLink(None)
        self._mav.robust_parsing = True
        #: the fast path: a datagram of one unsigned MAVLink 2 frame (what the bridges send), one
        #: struct call; anything else goes through pymavlink's parser
        self._codec = FrameCodec(self._mav, decode=(mavlink.MAVLink_odometry_message,
                                                    mavlink.MAVLink_att_pos_mocap_message))
        self.sock = socket.socket(socket.AF_INET6 if ":" in u.host else socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((u.host, u.port))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"link.mocap_url {url!r}: cannot listen on UDP port {u.port}: "
                                     f"{exc.strerror}") from None
        self.sock.setblocking(False)
        self.received = 0
        self.rejected = 0
        self.t_last: float | None = None  # wall time of the newest pose taken

    def close(self) -> None:
        self.sock.close()

    def _fast(self, data: bytes) -> tuple | None:
        """``(time_usec, (x, y, z), (qw, qx, qy, qz))`` of a datagram holding one unsigned MAVLink 2 ODOMETRY /
        ATT_POS_MOCAP frame with a good CRC (:class:`~offboard.link.mavlink_codec.FrameCodec`; wire
        order: ODOMETRY ``time_usec, x, y, z, q[4], ...``, ``frame_id`` at 56; ATT_POS_MOCAP
        ``time_usec, q[4], x, y, z``), else None; the attitude None when not a unit quaternion."""
        vals = self._codec.decode(data) if self._codec.available else None
        if vals is None:
            return None
        if len(vals) > 56:  # ODOMETRY
            if vals[56] not in self.FRAMES:
                return (0, None, None)
            return vals[0], (vals[1], vals[2], vals[3]), pose_attitude(vals[4:8])
        return vals[0], (vals[5], vals[6], vals[7]), pose_attitude(vals[1:5])

    def _pose(self, msg) -> tuple | None:
        mid = msg.get_msgId()
        if mid == self.ODOMETRY:
            if msg.frame_id not in self.FRAMES:
                return None
            p = (msg.x, msg.y, msg.z)
        elif mid == self.ATT_POS_MOCAP:
            p = (msg.x, msg.y, msg.z)
        else:
            return None
        for x in p:
            if not (math.isfinite(x) and abs(x) <= MOCAP_MAX_ABS):
                return None
        return msg.time_usec, p, pose_attitude(msg.q)

    def poll(self) -> int:
        """Read every datagram waiting and fuse its poses; the number of poses taken."""
        taken = 0
        recv = self.sock.recv
        while True:
            try:
                data = recv(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            now = self.clock()
            fast = self._fast(data)
            if fast is not None:
                t_us, p, q = fast
                if p is not None and all(math.isfinite(x) and abs(x) <= MOCAP_MAX_ABS for x in p):
                    self.fusion.correct(t_us * 1e-6 if t_us else now, p, q)
                    self.received += 1
                    self.t_last = now
                    taken += 1
                else:
                    self.rejected += 1
                continue
            # a datagram is whole: no bytes of the last one may prefix this one (pymavlink's
            # parser state back to its initial values: expected_length HEADER_LEN_V1 + 2)
            mav = self._mav
            mav.buf, mav.buf_index, mav.expected_length, mav.have_prefix_error = bytearray(), 0, 8, False
            try:
                msgs = mav.parse_buffer(data) or []
            except Exception:  # pymavlink raises its own errors for garbage: never the flight's
                msgs = []
            got = False
            for msg in msgs:
                pose = self._pose(msg)
                if pose is None:
                    continue
                t_us, p, q = pose
                self.fusion.correct(t_us * 1e-6 if t_us else now, p, q)
                self.received += 1
                self.t_last = now
                taken += 1
                got = True
            if not got:
                self.rejected += 1
        return taken

    def fresh(self, now: float) -> bool:
        """A pose came within ``timeout`` s (wall) of ``now``."""
        return self.t_last is not None and now - self.t_last <= self.timeout

    def apply(self, s):
        """The state sample ``s`` with its position, velocity and attitude from the motion capture
        (a new :class:`~offboard.flight.transport.base.StateSample`; the attitude is PX4's turned
        by the filter's low-passed correction, :meth:`MocapFusion.attitude`; the body rates stay
        PX4's), or ``s`` itself while no fresh pose has come. Advances the filter to ``s.t`` with
        ``s.v`` and ``s.q`` (PX4's velocity and attitude) first."""
        f = self.fusion
        f.predict(s.t, s.v, s.q)
        self.poll()
        if not self.fresh(self.clock()):
            return s
        pv = f.state(s.v)
        if pv is None:
            return s
        q = f.attitude(s.q)
        dt = f.lead()
        if dt > 0.0:
            # a state older than the newest pose: its attitude predicted to the pose's time with
            # its own body rates (q exp(w dt), body frame), where the delay costs the attitude loop
            # its phase (30-170 ms at 1-2 Hz: 10-120 deg); the position and velocity stay at the
            # state's time (the 2 rad/s position loop loses 5-20 deg, and the log compares them
            # with the truth at that time)
            w = s.w
            q = quat_mul(q, quat_exp((w[0] * dt, w[1] * dt, w[2] * dt)))
            f.leads += 1
            f.lead_sum += dt
            if dt > f.lead_max:
                f.lead_max = dt
        return replace(s, p=pv[0], v=pv[1], q=q)

    def stats(self) -> dict:
        """Poses taken and datagrams rejected, the filter's settings (the run's summary)."""
        return {"url": self.url, "poses": self.received, "rejected": self.rejected,
                "poses_at_their_time": self.fusion.delayed, "poses_too_old": self.fusion.too_old,
                "poses_held": self.fusion.held, "attitudes_fused": self.fusion.att_poses,
                "attitudes_rejected": self.fusion.att_rejected,
                "attitude_correction_deg": [round(math.degrees(e), 3) for e in self.fusion.eps],
                "state_lead_ms": {"mean": round(1e3 * self.fusion.lead_sum / max(1, self.fusion.leads), 2),
                                  "max": round(1e3 * self.fusion.lead_max, 2), "leads": self.fusion.leads},
                "omega_rad_s": self.fusion.omega, "zeta": self.fusion.zeta, "omega_att_rad_s": self.fusion.omega_att}
