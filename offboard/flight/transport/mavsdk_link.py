"""Link through MAVSDK v4, the native ctypes binding (``pip install mavsdk`` >= 4, not the gRPC one).

Facts of the binding this module is built around (read in ``site-packages/mavsdk``):

- a ``Mavsdk`` instance owns the connection (``add_any_connection("udpin://0.0.0.0:14540")``);
  plugins (``Telemetry``, ``Offboard``, ``Action``, ``MavlinkDirect``) are built from a
  ``System`` (``first_autopilot``);
- every subscription callback runs on ONE MAVSDK callback thread; a blocking MAVSDK call made
  inside a callback waits for that same thread and deadlocks. So callbacks here only copy data
  and call the non-waiting ``Offboard.set_attitude_rate`` / ``set_actuator_control``; every
  call that waits for an ack (arm, mode, stream rates) runs in an executor thread;
- the package's asyncio wrapper feeds an unbounded ``asyncio.Queue`` per subscription (a slow
  consumer falls behind without bound); here the newest sample replaces an unprocessed one;
- ``AttitudeRate`` is in deg/s (thrust 0..1); MAVSDK repeats the last offboard setpoint at 20 Hz
  by itself and stamps ``time_boot_ms`` with its own clock (the state's stamp cannot be echoed:
  a lockstep simulator must accept any fresh setpoint from this link);
- the Python ``Odometry.from_c_struct`` maps ``frame_id`` through an enum that lacks
  MAV_FRAME_LOCAL_NED (1) and MAV_FRAME_BODY_FRD (12), the frames PX4 sends, and the error is
  swallowed by the wrapper's callback; so the odometry and position subscriptions here read the
  C structs with the binding's own ctypes types (faster, too: no covariance lists are built);
- MAVSDK v4 drops user callbacks itself when they queue up ("a subscriber is not keeping up");
- the offboard plugin keeps resending the last setpoint at 20 Hz whenever the client pauses for
  50 ms, until the mode leaves OFFBOARD or ``Offboard.stop`` is called: a client that stops
  streaming (an abort) must call :meth:`MavsdkLink.stop_setpoints`, or PX4's offboard-loss
  failsafe never sees the loss;
- MAVSDK v4 has no message signing.

State samples, as the pymavlink link: one per ATTITUDE_QUATERNION, with the position and
velocity of the LOCAL_POSITION_NED of the same tick (both received whole through
``MavlinkDirect``, as JSON: the telemetry plugin splits the attitude into two callbacks and
drops the position's time); ODOMETRY alone when no ATTITUDE_QUATERNION arrives. The stream intervals
are requested one at a time, each answered by its own ack (see :meth:`MavsdkLink.request_streams`);
MAVSDK matches COMMAND_ACKs to commands itself, by command id only, so the link starts a command
only when the previous one of its id can get no more acks (:meth:`MavsdkLink._request`).

Where the state callback runs (``callback_thread``): ``True`` (default) calls the client's
``on_state`` on MAVSDK's callback thread, the lowest latency; the client must then be thread
safe (the flight runner holds a lock around each step). ``False`` hands the newest sample to the
asyncio loop with ``call_soon_threadsafe`` (at most one pending hand-over; newer samples replace
the pending one).
"""

from __future__ import annotations

import asyncio
import atexit
import ctypes
import json
import math
import threading
import time
from typing import Sequence

from .base import (
    DUPLICATE_ACK_WINDOW,
    LATE_ACK_WINDOW,
    LATE_ACK_WINDOW_MAX,
    MAV_AUTOPILOT_PX4,
    MAV_RESULT_NAMES,
    PX4_DOUBLE_ACKED,
    CommandRejected,
    LinkError,
    LinkTimeout,
    Mode,
    StateSample,
    Transport,
    motor_fractions,
    parse_url,
    px4_mode_name,
)

__all__ = ["MavsdkLink"]

_RAD2DEG = 180.0 / math.pi
_WORLD_VELOCITY_FRAMES = (1, 20)  # MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_MAV_CMD_COMPONENT_ARM_DISARM = 400
_MAV_CMD_DO_SET_MODE = 176
_MAV_CMD_NAV_LAND = 21
#: MAVSDK's MavlinkCommandSender: 0.5 s per try, 3 retries (Work.timeout_s, retries_to_do)
MAVSDK_TIMEOUT = 0.5
MAVSDK_TRIES = 4
#: commands MAVSDK 4.1 sends by itself as the plugins start (seen: SET_MESSAGE_INTERVAL
#: EXTENDED_SYS_STATE 1 Hz; REQUEST_MESSAGE AUTOPILOT_VERSION and HOME_POSITION), with how many
#: requests of each: their acks (late ones too) must not answer this link's first requests
_MAVSDK_STARTUP = {511: 1, 512: 2}


class _AckWatch:
    """What the MAVSDK link saw of one command id's COMMAND_ACKs (see :meth:`MavsdkLink._request`).

    ``results``: ``(time.monotonic(), MAV_RESULT)`` of each ack since the last request of the id
    started; ``tries`` / ``dups``: the acks that request may get (one per try MAVSDK sent, and
    the second acks of a vehicle that answers twice); ``t_end``: when it returned.
    """

    __slots__ = ("lock", "results", "tries", "dups", "t_end", "active", "duplicates", "label", "stream",
                 "foreign", "t_foreign")

    def __init__(self) -> None:
        self.lock = asyncio.Lock()
        self.results: list = []
        self.tries = 0
        self.dups = 0
        self.t_end = -math.inf
        self.active = False
        self.duplicates = False
        self.label = ""
        self.stream = None
        self.foreign = 0  # requests MAVSDK itself sent (at start-up), not answered yet
        self.t_foreign = -math.inf  # when they were sent (about)

# Telemetry.set_rate_* for the messages MAVSDK knows by name; the others go through
# MavlinkDirect as MAV_CMD_SET_MESSAGE_INTERVAL.
_SET_RATE = {
    "ODOMETRY": "set_rate_odometry",
    "ATTITUDE_QUATERNION": "set_rate_attitude_quaternion",
    "LOCAL_POSITION_NED": "set_rate_position_velocity_ned",
    "EXTENDED_SYS_STATE": "set_rate_landed_state",
    "ACTUATOR_OUTPUT_STATUS": "set_rate_actuator_output_status",
}

#: MAVSDK ActionResult / OffboardResult names that are a refusal, as the MAV_RESULT they stand for
_MAV_RESULT_OF = {"COMMAND_DENIED": 2, "COMMAND_DENIED_LANDED_STATE_UNKNOWN": 2, "COMMAND_DENIED_NOT_LANDED": 2,
                  "UNSUPPORTED": 3, "FAILED": 4, "BUSY": 1}

_log_hooked = False


def _quiet_mavsdk_logs() -> None:
    """Route MAVSDK's own log lines away from stdout (warnings and errors to stderr)."""
    global _log_hooked
    if _log_hooked:
        return
    import sys

    from mavsdk import LogLevel, log_subscribe

    def handler(level, message, file, line):
        if level >= LogLevel.WARN:
            print(f"mavsdk: {message}", file=sys.stderr)
        return True

    log_subscribe(handler)
    _log_hooked = True


class MavsdkLink(Transport):
    """Vehicle link through MAVSDK v4 (see the module docstring).

    Parameters
    ----------
    url : str
        ``udpin://HOST:PORT``, ``udpout://HOST:PORT`` or ``serial:///dev/DEV:BAUD`` (MAVSDK syntax).
    target_system, source_system, source_component : int
        As :class:`~offboard.flight.transport.base.Transport`.
    callback_thread : bool
        Run ``on_state`` on MAVSDK's callback thread (True) or in the asyncio loop (False).
    """

    name = "mavsdk"
    state_streams = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
    unused_streams = ("ATTITUDE", "HIGHRES_IMU")  # MAVSDK's plugins may use the others

    def __init__(self, url: str, target_system: int = 1, source_system: int = 245, source_component: int = 191,
                 callback_thread: bool = True):
        super().__init__(url, target_system, source_system, source_component)
        parse_url(url)  # one-line error for a malformed URL before MAVSDK sees it
        self.callback_thread = bool(callback_thread)
        self._mavsdk = None
        self._system = None
        self._telemetry = None
        self._offboard = None
        #: set when MAVSDK's Offboard.stop (which ends by asking for Hold) has completed
        self._stop_done: threading.Event | None = None
        self._action = None
        self._direct = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closed = False
        self._last_t = -math.inf
        self._seq = 0
        self._pending_lock = threading.Lock()
        self._pending: StateSample | None = None
        self._hb_event = None
        self._keep = []  # ctypes callbacks that must stay alive
        self._AttitudeRate = None
        self._ActuatorControl = None
        self._ActuatorControlGroup = None
        self._MavlinkMessage = None
        self._watches: dict[int, _AckWatch] = {}  # command id -> its acks (see _request)
        self._rtt = 0.0  # longest time of a command answered in its first try, s

    # ================================================================= lifecycle
    async def connect(self, timeout: float) -> None:
        """Create the Mavsdk instance, add the connection and wait for the autopilot.

        Raises
        ------
        LinkTimeout
            ``"no heartbeat from URL within N s"``.
        LinkError
            MAVSDK refused the URL (bind error, bad device, ...).
        """
        from mavsdk import ComponentType, Configuration, Mavsdk
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.mavlink_direct import MavlinkDirect, MavlinkMessage
        from mavsdk.plugins.offboard import ActuatorControl, ActuatorControlGroup, AttitudeRate, Offboard
        from mavsdk.plugins.telemetry import Telemetry

        _quiet_mavsdk_logs()
        self._loop = loop = asyncio.get_running_loop()
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        cfg.system_id = self.source_system
        cfg.component_id = self.source_component
        self._mavsdk = Mavsdk(cfg)
        cfg.destroy()
        atexit.register(self._release)  # runs before the binding's own exit hook (LIFO)
        result = await loop.run_in_executor(None, self._mavsdk.add_any_connection, self.url)
        if int(result) != 0:
            raise LinkError(f"cannot open {self.url}: MAVSDK {getattr(result, 'name', result)}")

        fut = loop.create_future()

        def on_autopilot(system):  # MAVSDK callback thread
            loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(system))

        handle = self._mavsdk.first_autopilot_async(float(timeout), on_autopilot)
        try:
            system = await asyncio.wait_for(fut, timeout + 1.0)
        except asyncio.TimeoutError:
            system = None
        finally:
            self._mavsdk.cancel_first_autopilot(handle)
        if system is None:
            raise LinkTimeout(f"no heartbeat from {self.url} within {timeout:g} s")
        if system.get_system_id() != self.target_system:
            raise LinkError(f"the autopilot on {self.url} is system {system.get_system_id()}, "
                            f"not the target_system {self.target_system}")
        self._system = system
        self._telemetry = Telemetry(system)
        self._offboard = Offboard(system)
        self._action = Action(system)
        self._direct = MavlinkDirect(system)
        self._AttitudeRate = AttitudeRate
        self._MavlinkMessage = MavlinkMessage
        self._ActuatorControl = ActuatorControl
        self._ActuatorControlGroup = ActuatorControlGroup
        self._subscribe()
        t_sub = time.monotonic()
        for command, n in _MAVSDK_STARTUP.items():  # what MAVSDK now sends by itself (see _settle)
            w = self._watches[command] = _AckWatch()
            w.label, w.foreign, w.t_foreign, w.active = f"MAVSDK's own command {command}", n, t_sub, True
        # the autopilot was found by its heartbeat: count it as the first one
        self.status.heartbeat_time = time.monotonic()
        await self.wait_heartbeat(max(timeout, 1.5))

    def _subscribe(self) -> None:
        from mavsdk.plugins.telemetry import telemetry as tm

        tel = self._telemetry
        lib = tm._cmavsdk_lib
        # Odometry straight from the C struct (see the module docstring); registered in the
        # plugin's own table so that its destroy() unsubscribes it.
        cb = tm.OdometryCallback(self._c_odometry)
        h = lib.mavsdk_telemetry_subscribe_odometry(tel._require_handle(), cb, None)
        tel._subscriptions[h] = (cb, lib.mavsdk_telemetry_unsubscribe_odometry)
        self._odom_destroy = lib.mavsdk_telemetry_odometry_destroy
        self._keep.append(cb)

        cb2 = tm.ActuatorOutputStatusCallback(self._c_actuator_output_status)
        h2 = lib.mavsdk_telemetry_subscribe_actuator_output_status(tel._require_handle(), cb2, None)
        tel._subscriptions[h2] = (cb2, lib.mavsdk_telemetry_unsubscribe_actuator_output_status)
        self._aos_destroy = lib.mavsdk_telemetry_actuator_output_status_destroy
        self._keep.append(cb2)

        tel.subscribe_landed_state(self._on_landed_state)
        d = self._direct
        d.subscribe_message("ATTITUDE_QUATERNION", self._on_attitude_quaternion)
        d.subscribe_message("LOCAL_POSITION_NED", self._on_local_position_ned)
        d.subscribe_message("HEARTBEAT", self._on_heartbeat)
        d.subscribe_message("SYS_STATUS", self._on_sys_status)
        d.subscribe_message("STATUSTEXT", self._on_statustext)
        d.subscribe_message("AUTOPILOT_VERSION", self._on_autopilot_version)
        d.subscribe_message("COMMAND_ACK", self._on_command_ack)

    def _release(self) -> None:
        """Destroy plugins, system, then the Mavsdk instance, in that order (idempotent).

        The binding aborts the process if a Mavsdk instance is destroyed (also at exit) while a
        System or a plugin it handed out is still referenced.
        """
        self._closed = True
        self._on_state = None  # no callback into plugins that are being destroyed
        for name in ("_telemetry", "_offboard", "_action", "_direct"):
            plugin = getattr(self, name)
            setattr(self, name, None)
            if plugin is not None:
                plugin.destroy()
        system, self._system = self._system, None
        if system is not None:
            system.destroy()
        m, self._mavsdk = self._mavsdk, None
        if m is not None:
            m.destroy()
        try:
            atexit.unregister(self._release)
        except Exception:
            pass

    async def close(self) -> None:
        if self._mavsdk is None and self._closed:
            return
        # destroy() unsubscribes (waiting for a running callback): not on the loop thread, and
        # never from a MAVSDK callback.
        await asyncio.get_running_loop().run_in_executor(None, self._release)

    # ================================================================= callbacks (MAVSDK thread)
    def _on_attitude_quaternion(self, msg, _ud) -> None:
        try:
            t_rx = time.perf_counter()
            if msg.system_id != self.target_system or msg.component_id != 1:
                return
            f = json.loads(msg.fields_json)
            ms = int(f["time_boot_ms"])
            self._state_attitude(ms * 1e-3, ms, (f["q1"], f["q2"], f["q3"], f["q4"]),
                                 (f["rollspeed"], f["pitchspeed"], f["yawspeed"]), t_rx)
        except Exception as exc:
            self._callback_error(exc)

    def _on_local_position_ned(self, msg, _ud) -> None:
        try:
            if msg.system_id != self.target_system or msg.component_id != 1:
                return
            f = json.loads(msg.fields_json)
            self._state_position(int(f["time_boot_ms"]) * 1e-3, (f["x"], f["y"], f["z"]), (f["vx"], f["vy"], f["vz"]))
        except Exception as exc:
            self._callback_error(exc)

    def _publish(self, t, stamp_ms, p, v, q, w, t_rx, source) -> None:
        if t <= self._last_t:
            return
        self._last_t = t
        self._seq += 1
        s = StateSample(stamp_ms, t, p, v, q, w, t_rx, self._seq, source)
        self._state = s
        self.stats.states += 1
        cb = self._on_state
        if cb is None:
            return
        if self.callback_thread:
            cb(s)
        else:
            with self._pending_lock:
                had = self._pending is not None
                self._pending = s
            if had:
                self.stats.overwritten += 1
            else:
                self._loop.call_soon_threadsafe(self._dispatch)

    def _c_odometry(self, c, _ud) -> None:
        try:
            t_rx = time.perf_counter()
            q = c.q
            qw, qx, qy, qz = q.w, q.x, q.y, q.z
            n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) or 1.0
            qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
            vb = c.velocity_body
            vx, vy, vz = vb.x_m_s, vb.y_m_s, vb.z_m_s
            if c.child_frame_id not in _WORLD_VELOCITY_FRAMES:
                vx, vy, vz = (
                    (1 - 2 * (qy * qy + qz * qz)) * vx + 2 * (qx * qy - qw * qz) * vy + 2 * (qx * qz + qw * qy) * vz,
                    2 * (qx * qy + qw * qz) * vx + (1 - 2 * (qx * qx + qz * qz)) * vy + 2 * (qy * qz - qw * qx) * vz,
                    2 * (qx * qz - qw * qy) * vx + 2 * (qy * qz + qw * qx) * vy + (1 - 2 * (qx * qx + qy * qy)) * vz,
                )
            pb = c.position_body
            wb = c.angular_velocity_body
            t_us = int(c.time_usec)
            p = (pb.x_m, pb.y_m, pb.z_m)
            w = (wb.roll_rad_s, wb.pitch_rad_s, wb.yaw_rad_s)
            self._odom_destroy(ctypes.byref(c))
            self._state_position(t_us * 1e-6, p, (vx, vy, vz))
            if t_rx - self._att_rx > 0.2:  # no attitude stream: ODOMETRY alone is the state
                self._publish(t_us * 1e-6, t_us // 1000, p, (vx, vy, vz), (qw, qx, qy, qz), w, t_rx, "ODOMETRY")
        except Exception as exc:  # an exception must not vanish in the binding's print()
            self._callback_error(exc)

    def _dispatch(self) -> None:  # asyncio loop
        with self._pending_lock:
            s, self._pending = self._pending, None
        cb = self._on_state
        if s is not None and cb is not None:
            cb(s)

    def _callback_error(self, exc: BaseException) -> None:
        import sys
        import traceback

        self.stats.rx_bad += 1
        if self.stats.rx_bad <= 3:
            print(f"mavsdk link: error in the state callback: {exc!r}", file=sys.stderr)
            traceback.print_exception(exc, file=sys.stderr)

    def _c_actuator_output_status(self, c, _ud) -> None:
        try:
            n = int(c.actuator_size)
            a = tuple(float(c.actuator[i]) for i in range(min(n, 4)))
            self._aos_destroy(ctypes.byref(c))
            if len(a) == 4:
                st = self.status
                st.motors = motor_fractions(a)
                st.motors_time = time.monotonic()
                st.motors_source = "ACTUATOR_OUTPUT_STATUS"
        except Exception as exc:
            self._callback_error(exc)

    def _on_landed_state(self, state, _ud) -> None:
        self.status.landed_state = int(state)
        self.status.extended_time = time.monotonic()

    def _on_heartbeat(self, msg, _ud) -> None:
        if msg.system_id != self.target_system or msg.component_id != 1:
            return
        f = json.loads(msg.fields_json)
        st = self.status
        st.heartbeat_time = time.monotonic()
        st.heartbeats += 1
        st.autopilot = int(f.get("autopilot", -1))
        st.armed = bool(int(f["base_mode"]) & 128)
        st.custom_mode = int(f["custom_mode"])
        st.mode = px4_mode_name(st.custom_mode)
        st.system_status = int(f["system_status"])

    def _on_sys_status(self, msg, _ud) -> None:
        if msg.system_id != self.target_system:
            return
        f = json.loads(msg.fields_json)
        st = self.status
        st.sensors_present = int(f["onboard_control_sensors_present"])
        st.sensors_enabled = int(f["onboard_control_sensors_enabled"])
        st.sensors_health = int(f["onboard_control_sensors_health"])
        st.sys_status_time = time.monotonic()

    def _on_autopilot_version(self, msg, _ud) -> None:
        if msg.system_id != self.target_system:
            return
        f = json.loads(msg.fields_json)
        st = self.status
        st.flight_sw_version = int(f.get("flight_sw_version", 0))
        st.capabilities = int(f.get("capabilities", 0))
        st.version_time = time.monotonic()

    async def request_autopilot_version(self, timeout: float = 1.5) -> bool:
        t0 = time.monotonic()
        try:
            await self._command_long(512, (148.0,), "REQUEST_MESSAGE AUTOPILOT_VERSION")
        except LinkError:
            pass
        while self.status.version_time < t0 and time.monotonic() - t0 < timeout:
            await asyncio.sleep(0.02)
        return self.status.version_time >= t0

    def _on_statustext(self, msg, _ud) -> None:
        if msg.system_id != self.target_system:
            return
        f = json.loads(msg.fields_json)
        text = f.get("text", "")
        if isinstance(text, list):
            text = bytes(int(x) & 0xFF for x in text).decode("utf-8", "replace")
        lst = self.status.statustext
        lst.append((time.monotonic(), int(f.get("severity", 6)), str(text).rstrip("\x00")))
        del lst[:-20]

    # ================================================================= setpoints
    def send_rate_setpoint(self, w_v: Sequence[float], thrust: float, stamp_ms: int) -> None:
        """``Offboard.set_attitude_rate`` (deg/s, thrust 0..1); MAVSDK stamps and repeats it at 20 Hz."""
        p, q, r = float(w_v[0]), float(w_v[1]), float(w_v[2])
        if not (math.isfinite(p) and math.isfinite(q) and math.isfinite(r)):
            p = q = r = 0.0
        th = float(thrust)
        th = 0.0 if not math.isfinite(th) else (0.0 if th < 0.0 else (1.0 if th > 1.0 else th))
        self._offboard.set_attitude_rate(self._AttitudeRate(p * _RAD2DEG, q * _RAD2DEG, r * _RAD2DEG, th))
        self.stats.tx_setpoints += 1

    def stop_setpoints(self) -> None:
        """Stop MAVSDK's own 20 Hz resending of the last setpoint now (``Offboard.stop_async``).

        MAVSDK then also asks for Hold; the caller commands what it wants next. Non-blocking:
        safe on MAVSDK's callback thread.
        """
        if self._offboard is not None:
            done = threading.Event()
            self._stop_done = done
            try:
                self._offboard.stop_async(lambda result, ud: done.set())
            except Exception:
                done.set()

    def send_torque_setpoint(self, torque: Sequence[float], thrust: float, stamp_ms: int) -> None:
        """SET_ACTUATOR_CONTROL_TARGET group 0 = (roll, pitch, yaw, thrust) (PX4 <= 1.13 / ANT-X / mock).

        MAVSDK v4's ``Offboard.set_actuator_control`` does not send at once: it only restarts the
        plugin's 20 Hz sender, so a client that calls it faster than 20 Hz sends nothing at all
        (measured: 5 messages for 250 calls in 1 s). The message therefore goes out through
        ``MavlinkDirect`` (stamped ``time_usec = stamp_ms * 1000``); ``set_actuator_control`` is
        still called with the same values, so that ``Offboard.start`` finds a setpoint and the
        plugin's own resending (after a 50 ms pause) repeats the newest one.
        """
        c = [0.0] * 8
        for i in range(3):
            v = float(torque[i])
            c[i] = 0.0 if not math.isfinite(v) else (-1.0 if v < -1.0 else (1.0 if v > 1.0 else v))
        th = float(thrust)
        c[3] = 0.0 if not math.isfinite(th) else (0.0 if th < 0.0 else (1.0 if th > 1.0 else th))
        self._offboard.set_actuator_control(self._ActuatorControl([self._ActuatorControlGroup(c)]))
        fields = ('{"time_usec":%d,"group_mlx":0,"target_system":%d,"target_component":1,"controls":[%s]}'
                  % (int(stamp_ms) * 1000, self.target_system, ",".join("%.9g" % x for x in c)))
        self._direct.send_message(self._MavlinkMessage("SET_ACTUATOR_CONTROL_TARGET", self.source_system,
                                                       self.source_component, self.target_system, 1, fields))
        self.stats.tx_setpoints += 1

    # ================================================================= commands (executor threads)
    async def _blocking(self, fn, name: str):
        loop = asyncio.get_running_loop()
        self.stats.tx_commands += 1
        try:
            return await loop.run_in_executor(None, fn)
        except Exception as exc:
            result = getattr(exc, "result", None)
            rname = getattr(result, "name", str(result))
            if rname == "TIMEOUT":
                raise LinkTimeout(f"{name}: no COMMAND_ACK from {self.url} (MAVSDK: the first try and "
                                  f"{MAVSDK_TRIES - 1} tries again, {MAVSDK_TIMEOUT:g} s apart)") from None
            if rname in _MAV_RESULT_OF:
                raise CommandRejected(name, _MAV_RESULT_OF[rname]) from None
            if result is not None:
                raise LinkError(f"{name} failed: MAVSDK {rname}") from None
            raise

    # ----------------------------------------------------------------- acks (see _request)
    def _on_command_ack(self, msg, _ud) -> None:  # MAVSDK callback thread: hand over to the loop
        try:
            if msg.system_id != self.target_system:
                return
            f = json.loads(msg.fields_json)
            if int(f.get("target_system", 0)) not in (0, self.source_system) or \
                    int(f.get("target_component", 0)) not in (0, self.source_component):
                return
            loop = self._loop
            if loop is not None and not self._closed:
                loop.call_soon_threadsafe(self._ack_seen, int(f["command"]), int(f["result"]), time.monotonic())
        except Exception as exc:
            self._callback_error(exc)

    def _ack_seen(self, command: int, result: int, t: float) -> None:
        """A COMMAND_ACK as MAVSDK got it (it matches it itself): counted for the request of its
        command id it belongs to (see :meth:`_request`)."""
        w = self._watches.get(command)
        rname = MAV_RESULT_NAMES.get(result, str(result))
        stats = self.stats
        if w is None:
            stats.stray_acks += 1
            self._note_ack(f"COMMAND_ACK {command} {rname}: no request of this command")
            return
        w.results.append((t, result))
        n = len(w.results)
        if n <= w.foreign:
            return  # an answer to MAVSDK's own start-up request of this id
        if n == 1:
            # The answer MAVSDK took for the link's request: counted in command_answers. MAVSDK
            # matches acks to its commands itself; the request completes when MAVSDK's blocking
            # call returns in an executor thread, which reaches the loop on its own path, in no
            # fixed order with this count. So here the runner's deferral (states handled in the
            # loop, callback_thread=False) orders the setpoint after a sequence step only when
            # the call's return came first, and with callback_thread=True (the default) the
            # runner steps on MAVSDK's thread and never defers; a MAVSDK flight is not bit-for-bit
            # repeatable anyway (MAVSDK resends setpoints on its own clock).
            self.command_answers += 1
            return
        second = n == 2 and not w.foreign and t - w.results[0][0] < DUPLICATE_ACK_WINDOW
        if second:
            stats.second_acks += 1
            w.duplicates = True
            self._note_ack(f"{w.label}: second ack {rname}" + (
                f" (the first said {MAV_RESULT_NAMES.get(w.results[0][1], w.results[0][1])})"
                if result != w.results[0][1] else ""))
        elif w.active or n <= w.tries + w.dups:
            stats.late_acks += 1
            self._note_ack(f"{w.label}: late ack {rname}" + ("" if w.active else ", after the request had ended"))
            if w.stream is not None and self.stream_report.get(w.stream, "").startswith("no COMMAND_ACK"):
                self.stream_report[w.stream] += f", late: {rname}"
        else:
            stats.stray_acks += 1
            self._note_ack(f"COMMAND_ACK {command} {rname}: no request waiting")

    def _note_ack(self, text: str) -> None:
        log = self.ack_log
        log.append((time.monotonic(), text))
        del log[:-50]

    @property
    def late_ack_window(self) -> float:
        """As the pymavlink link's (``LATE_ACK_WINDOW``, twice the longest first-try answer time)."""
        return min(LATE_ACK_WINDOW_MAX, max(LATE_ACK_WINDOW, 2.0 * self._rtt))

    def _expects_duplicate(self, w, command: int) -> bool:
        return w.duplicates or (command in PX4_DOUBLE_ACKED and self.status.autopilot == MAV_AUTOPILOT_PX4)

    async def _settle(self, w) -> None:
        """Wait until the acks the last request of this command id may still get came, or could
        not come any more (see :meth:`_request`). The requests MAVSDK sent by itself at start-up
        (``_MAVSDK_STARTUP``) count as one earlier request: answered, or given up by MAVSDK
        (``MAVSDK_TRIES`` tries), with one try per 0.5 s until their last answer."""
        if w.foreign:
            t_giveup = w.t_foreign + MAVSDK_TRIES * MAVSDK_TIMEOUT + 0.1
            while len(w.results) < w.foreign and time.monotonic() < t_giveup and not self._closed:
                await asyncio.sleep(0.005)
            t_last = w.results[-1][0] if w.results else time.monotonic()
            w.tries = w.foreign * min(MAVSDK_TRIES, 1 + int((t_last - w.t_foreign) / MAVSDK_TIMEOUT))
            w.dups, w.t_end, w.active, w.foreign = 0, t_last, False, 0
        while not self._closed:
            now = time.monotonic()
            n = len(w.results)
            if n >= w.tries + w.dups:
                return
            if n >= w.tries and now >= w.t_end + DUPLICATE_ACK_WINDOW:
                return
            if now >= w.t_end + self.late_ack_window:
                return
            await asyncio.sleep(0.005)

    async def _request(self, command: int, fn, name: str, stream: str | None = None):
        """One MAVSDK call that sends ``command`` (MAVSDK's command sender retries and matches
        the ack itself), so that its ack is its own.

        MAVSDK's MavlinkCommandSender (src/mavsdk/core/mavlink_command_sender.cpp) sends one
        command of an id at a time, resends it every 0.5 s (``MAVSDK_TRIES`` sends in all) and
        gives the first COMMAND_ACK of that id from the target to the oldest waiting command of
        that id: a late ack of a try of a finished (answered or timed-out) command is taken by
        the next command of the id, and PX4's second DO_SET_MODE ack by the next mode change,
        as the pymavlink link did before (issue 12). MAVSDK cannot be told otherwise, so this
        link keeps the condition under which its matching is right: it watches every
        COMMAND_ACK (MavlinkDirect) and starts a command only when the previous one of the same
        id can get no more acks: one per try it sent (estimated from the time it took: MAVSDK
        resends every 0.5 s), two per try for a vehicle that answers twice (PX4's DO_SET_MODE,
        or seen), or until the window of the pymavlink link passed. A vehicle seen answering
        twice gets its second ack waited for (up to ``DUPLICATE_ACK_WINDOW``) after MAVSDK
        reported success, and a refusal there is the verdict (PX4's commander).
        """
        w = self._watches.get(command)
        if w is None:
            w = self._watches[command] = _AckWatch()
        async with w.lock:
            await self._settle(w)
            w.results = []
            w.label, w.stream, w.active = name, stream, True
            t0 = time.monotonic()
            answered = timed_out = cancelled = False
            try:
                out = await self._blocking(fn, name)
                answered = True
            except CommandRejected:
                answered = True
                raise
            except LinkTimeout:
                timed_out = True
                raise
            except asyncio.CancelledError:
                cancelled = True  # the executor call goes on
                raise
            finally:
                t1 = time.monotonic()
                if answered:
                    tries = min(MAVSDK_TRIES, 1 + int((t1 - t0) / MAVSDK_TIMEOUT))
                    if tries == 1:
                        self._rtt = max(self._rtt, t1 - t0)
                elif timed_out:
                    tries = MAVSDK_TRIES
                elif cancelled:  # the tries sent so far (MAVSDK goes on until an answer: it then has one)
                    tries = min(MAVSDK_TRIES, 1 + int((t1 - t0) / MAVSDK_TIMEOUT))
                else:
                    tries = 0  # nothing sent (MAVSDK refused the call itself)
                w.tries = tries
                w.dups = tries if self._expects_duplicate(w, command) else 0
                w.t_end = t1
                w.active = False
            if w.duplicates:
                # the second ack is the verdict (PX4's commander after mavlink_receiver's ACCEPTED)
                t_dup = time.monotonic() + DUPLICATE_ACK_WINDOW
                while len(w.results) < 2 and time.monotonic() < t_dup and not self._closed:
                    await asyncio.sleep(0.002)
                if len(w.results) >= 2 and w.results[1][1] not in (0, 5):
                    raise CommandRejected(name, w.results[1][1], "the vehicle's second answer")
            return out

    async def arm(self, force: bool = False) -> None:
        if force:
            await self._command_long(_MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 21196.0), "arm (forced)")
        else:
            await self._request(_MAV_CMD_COMPONENT_ARM_DISARM, self._action.arm, "arm")

    async def disarm(self, force: bool = False) -> None:
        if force:
            await self._command_long(_MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0), "disarm (forced)")
        else:
            await self._request(_MAV_CMD_COMPONENT_ARM_DISARM, self._action.disarm, "disarm")

    async def set_mode(self, mode: Mode) -> None:
        """OFFBOARD: ``Offboard.start`` (a setpoint must have been sent); HOLD: ``Action.hold``
        (both MAV_CMD_DO_SET_MODE); LAND: ``Action.land`` (MAV_CMD_NAV_LAND)."""
        fn = {Mode.OFFBOARD: self._offboard.start, Mode.HOLD: self._action.hold, Mode.LAND: self._action.land}[mode]
        done = self._stop_done
        if done is not None and not done.is_set():
            # Offboard.stop asks for Hold when it completes: let it finish first, or its Hold would
            # override the mode commanded here (seen: Ctrl-C -> LAND accepted, then HOLD)
            await asyncio.get_running_loop().run_in_executor(None, done.wait, 3.0)
        command = _MAV_CMD_NAV_LAND if mode is Mode.LAND else _MAV_CMD_DO_SET_MODE
        await self._request(command, fn, f"set mode {mode.name}")

    async def _command_long(self, command: int, params: Sequence[float], name: str, stream: str | None = None) -> int:
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        fields = {"target_system": self.target_system, "target_component": 1, "command": int(command),
                  "confirmation": 0, **{f"param{i + 1}": p[i] for i in range(7)}}
        msg = MavlinkMessage("COMMAND_LONG", self.source_system, self.source_component,
                             self.target_system, 1, json.dumps(fields))
        ack = await self._request(command, lambda: self._direct.send_command(msg), name, stream)
        result = int(json.loads(ack.fields_json).get("result", -1))
        if result != 0:
            raise CommandRejected(name, result)
        return result

    async def _set_interval(self, name: str, hz: float) -> bool:
        """One stream's rate, through ``Telemetry.set_rate_*`` for the messages MAVSDK names, else
        SET_MESSAGE_INTERVAL through MavlinkDirect; recorded in ``stream_report``."""
        from pymavlink.dialects.v20 import common as mavlink2

        meth = _SET_RATE.get(name)
        try:
            if meth is not None and hz > 0:
                await self._request(_MAV_CMD_SET_MESSAGE_INTERVAL,
                                    lambda m=meth, r=hz: getattr(self._telemetry, m)(float(r)),
                                    f"set rate {name}", stream=name)
            else:
                msg_id = int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"))
                await self._command_long(_MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, -1.0 if hz <= 0 else 1e6 / float(hz)),
                                         f"SET_MESSAGE_INTERVAL {name}", stream=name)
        except CommandRejected as exc:
            self.stream_report[name] = MAV_RESULT_NAMES.get(exc.result, str(exc.result))
            return False
        except LinkTimeout:
            self.stream_report[name] = (f"no COMMAND_ACK (MAVSDK: the first try and {MAVSDK_TRIES - 1} tries again, "
                                        f"{MAVSDK_TIMEOUT:g} s apart)")
            return False
        except LinkError as exc:
            self.stream_report[name] = str(exc)
            return False
        self.stream_report[name] = "ACCEPTED"
        return True

    async def request_streams(self, rates_hz: dict[str, float]) -> dict[str, bool]:
        """The state streams, then the others, one request at a time, each answered by its own ack.

        MAVSDK matches a COMMAND_ACK to the first command of the same id waiting for one
        (``MavlinkCommandSender::receive_command_ack`` compares the command id and the
        target only) and COMMAND_ACK names no parameter, so two SET_MESSAGE_INTERVAL in flight
        at once, or a late ack of a finished one, swap answers: a lost request then counts as
        accepted, a refusal is reported for another message (issue 12). Each request therefore
        goes out alone, once the previous one can get no more acks (:meth:`_request`); the
        position stream may so start up to one round trip after the attitude on a vehicle that
        starts a schedule when the command arrives (PX4; the mock schedules on a fixed grid),
        which the state assembly copes with (:meth:`Transport._state_attitude`). The flight
        runner confirms the rate by what arrives; ``stream_report`` says what each got.
        """
        state = [n for n in rates_hz if n in self.state_streams]
        out = {}
        for name in state + [n for n in rates_hz if n not in state]:
            out[name] = await self._set_interval(name, rates_hz[name])
        return {n: out[n] for n in rates_hz}

    def describe(self) -> dict:
        d = super().describe()
        d["callback_thread"] = self.callback_thread
        try:
            d["mavsdk_version"] = self._mavsdk.version() if self._mavsdk is not None else None
        except Exception:
            d["mavsdk_version"] = None
        return d
