"""One client script flying by MANUAL_CONTROL (QGroundControl's virtual joystick), run against
the mock (tests/test_mock_manual.py) and against genuine PX4 SITL (tests/test_px4_manual.py).

pymavlink, real time: a thread sends MANUAL_CONTROL at 20 Hz (QGC sends 10-25 Hz) with the
sticks the script sets; the script reads LOCAL_POSITION_NED / ATTITUDE / SYS_STATUS /
RC_CHANNELS / HEARTBEAT / STATUSTEXT and returns what it measured (a dict of numbers).
"""

from __future__ import annotations

import math
import struct
import threading
import time

from pymavlink import mavutil

RC_BIT = 1 << 16  # MAV_SYS_STATUS_SENSOR_RC_RECEIVER
POSCTL, ALTCTL, STAB = (1, 3, 0), (1, 2, 0), (1, 7, 0)


class JoystickClient:
    """A GCS with a virtual joystick on ``udpin:127.0.0.1:port`` talking to system ``target``."""

    def __init__(self, port: int, target: int = 1, host: str = "127.0.0.1"):
        self.conn = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=255,
                                               source_component=190, dialect="common")
        self.target = target
        self.stick_target = target  # MANUAL_CONTROL.target
        self.sticks = None  # (x, y, z, r) or None: joystick off
        self.lpos = None
        self.att = None
        self.sys_status = None
        self.hb = None
        self.rc_channels = 0
        self.texts: list[str] = []
        self._stop = False
        self._lock = threading.Lock()
        self.trace: list[tuple[float, float, float, float, float, float, float]] = []
        self._tx = threading.Thread(target=self._send_loop, daemon=True)

    def start(self, timeout: float = 30.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcSystem() == self.target and m.get_srcComponent() == 1:
                break
        else:
            raise TimeoutError("no HEARTBEAT")
        self._tx.start()

    def close(self) -> None:
        self._stop = True
        self._tx.join(timeout=2.0)
        self.conn.close()

    def _send_loop(self) -> None:
        nxt = time.monotonic()
        hb = 0.0
        while not self._stop:
            now = time.monotonic()
            if now - hb >= 1.0:
                hb = now
                self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, 0)
            s = self.sticks
            if s is not None:
                with self._lock:
                    self.conn.mav.manual_control_send(self.stick_target, int(s[0]), int(s[1]), int(s[2]), int(s[3]), 0)
            nxt += 0.05
            time.sleep(max(nxt - time.monotonic(), 0.0))

    def pump(self, seconds: float) -> None:
        """Read everything for ``seconds`` (wall clock), updating the last values."""
        t_end = time.monotonic() + seconds
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.1))
            if m is None or m.get_srcSystem() != self.target:
                continue
            t = m.get_type()
            if t == "LOCAL_POSITION_NED":
                self.lpos = m
                if self.att is not None:
                    self.trace.append((time.monotonic(), m.x, m.y, m.z, m.vx, m.vz, self.att.roll))
            elif t == "ATTITUDE":
                self.att = m
            elif t == "SYS_STATUS":
                self.sys_status = m
            elif t == "HEARTBEAT" and m.get_srcComponent() == 1:
                self.hb = m
            elif t == "RC_CHANNELS":
                self.rc_channels += 1
            elif t == "STATUSTEXT":
                self.texts.append(m.text)

    def command(self, cmd: int, *p: float, timeout: float = 3.0) -> int:
        p = tuple(p) + (0.0,) * (7 - len(p))
        with self._lock:
            self.conn.mav.command_long_send(self.target, 1, cmd, 0, *p)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() != self.target:
                continue
            t = m.get_type()
            if t == "STATUSTEXT":
                self.texts.append(m.text)
            elif t == "LOCAL_POSITION_NED":
                self.lpos = m
            elif t == "COMMAND_ACK" and m.command == cmd:
                return int(m.result)
        return -1

    def set_mode(self, mode) -> int:
        return self.command(176, *mode)

    def arm(self, on: bool = True) -> int:
        return self.command(400, 1.0 if on else 0.0)

    def custom_main(self) -> int:
        return (self.hb.custom_mode >> 16) & 0xFF if self.hb is not None else -1


def manual_flight(port: int, target: int = 1) -> dict:
    """The joystick flight: returns the measured numbers.

    Steps: without a joystick, Position accepted disarmed and arming refused; joystick on
    (RC bit in SYS_STATUS, no RC_CHANNELS); arm in Position (throttle centred), full throttle
    4 s (largest climb rate), centre 4 s; full forward stick 8 s (largest speed), release
    (stopping distance until < 0.2 m/s); Altitude full throttle 2 s; Stabilized 60 % roll stick
    1.5 s at 70 % throttle (largest roll); back to Position; the joystick stops: the mode
    PX4 switches to and after how long; then land and disarm.
    """
    c = JoystickClient(port, target)
    out: dict = {}
    try:
        c.start()
        c.pump(2.0)
        out["rc_present_before"] = bool(c.sys_status.onboard_control_sensors_present & RC_BIT)
        out["rc_health_before"] = bool(c.sys_status.onboard_control_sensors_health & RC_BIT)
        out["posctl_disarmed_no_stick"] = c.set_mode(POSCTL)
        n = len(c.texts)
        out["arm_no_stick"] = c.arm()
        c.pump(0.5)
        out["arm_no_stick_texts"] = c.texts[n:]
        c.arm(False)
        c.sticks = (0, 0, 500, 0)
        c.pump(1.5)
        rc0 = c.rc_channels
        c.pump(1.0)
        out["rc_channels_with_joystick"] = c.rc_channels - rc0
        out["rc_present_with"] = bool(c.sys_status.onboard_control_sensors_present & RC_BIT)
        out["rc_health_with"] = bool(c.sys_status.onboard_control_sensors_health & RC_BIT)
        out["posctl"] = c.set_mode(POSCTL)
        out["arm"] = c.arm()
        c.pump(1.5)
        # take-off and climb by the throttle stick
        c.sticks = (0, 0, 1000, 0)
        c.trace.clear()
        c.pump(5.0)
        out["climb_rate"] = -min(tr[5] for tr in c.trace)
        c.sticks = (0, 0, 500, 0)
        c.pump(4.0)
        out["alt_after_climb"] = -c.lpos.z
        # full forward stick
        c.trace.clear()
        c.sticks = (1000, 0, 500, 0)
        c.pump(8.0)
        out["max_speed"] = max(tr[4] for tr in c.trace)
        x0 = c.lpos.x
        c.sticks = (0, 0, 500, 0)
        c.trace.clear()
        t0 = time.monotonic()
        stop_t = math.nan
        while time.monotonic() - t0 < 10.0:
            c.pump(0.1)
            if abs(c.lpos.vx) < 0.2 and math.isnan(stop_t):
                stop_t = time.monotonic() - t0
                out["stop_distance"] = c.lpos.x - x0
        out["stop_time"] = stop_t
        out["stop_final"] = c.lpos.x - x0
        # Altitude: full throttle
        out["altctl"] = c.set_mode(ALTCTL)
        c.trace.clear()
        c.sticks = (0, 0, 1000, 0)
        c.pump(3.0)
        out["alt_climb_rate"] = -min(tr[5] for tr in c.trace)
        c.sticks = (0, 0, 500, 0)
        c.pump(2.0)
        # Stabilized: roll stick
        out["stab"] = c.set_mode(STAB)
        c.trace.clear()
        c.sticks = (0, 1000, 650, 0)
        c.pump(1.2)
        out["stab_max_roll_deg"] = math.degrees(max(tr[6] for tr in c.trace))
        c.sticks = (0, 0, 550, 0)
        c.pump(0.5)
        out["posctl2"] = c.set_mode(POSCTL)
        c.sticks = (0, 0, 500, 0)
        c.pump(3.0)
        # joystick lost
        n = len(c.texts)
        c.sticks = None
        t0 = time.monotonic()
        main0 = c.custom_main()
        lost_t, lost_mode, text_t = math.nan, None, math.nan
        modes = []
        while time.monotonic() - t0 < 9.0:
            c.pump(0.05)
            if c.custom_main() != main0 and lost_mode is None:
                lost_t, lost_mode = time.monotonic() - t0, (c.hb.custom_mode >> 16 & 0xFF, c.hb.custom_mode >> 24)
            if math.isnan(text_t) and any(x.startswith("Failsafe") for x in c.texts[n:]):
                text_t = time.monotonic() - t0
            m = (c.hb.custom_mode >> 16 & 0xFF, c.hb.custom_mode >> 24)
            if not modes or modes[-1][1] != m:
                modes.append((round(time.monotonic() - t0, 2), m))
        out["loss_time"] = lost_t  # s, by the 1 Hz HEARTBEAT
        out["loss_text_time"] = text_t  # s, the first "Failsafe" STATUSTEXT
        out["loss_mode"] = lost_mode
        out["loss_modes"] = modes
        out["loss_texts"] = c.texts[n:]
        c.command(21)  # land
        t0 = time.monotonic()
        while time.monotonic() - t0 < 40.0 and (c.hb.base_mode & 128):
            c.pump(0.5)
        out["disarmed_at_end"] = not (c.hb.base_mode & 128)
    finally:
        c.close()
    return out


def rc_override_flight(port: int, target: int = 1) -> dict:
    """RC_CHANNELS_OVERRIDE (a GCS-side RC): with PX4 SITL's COM_RC_IN_MODE 1 (MAVLink joystick
    only) and then with COM_RC_IN_MODE 0, RC_CHAN_CNT 8, RC_MAP_ROLL/PITCH/THROTTLE/YAW 1-4:
    RC_CHANNELS streamed?, the RC bit, arming in Position, the climb at full throttle."""
    c = JoystickClient(port, target)
    out: dict = {}
    chans = [1500, 1500, 1000, 1500, 1500, 1500, 1500, 1500]
    stop = False

    def rc_loop():
        while not stop:
            with c._lock:
                c.conn.mav.rc_channels_override_send(target, 1, *chans)
            time.sleep(0.05)
    try:
        c.start()
        th = threading.Thread(target=rc_loop, daemon=True)
        th.start()
        c.pump(1.0)
        rc0 = c.rc_channels
        c.pump(2.0)
        out["rc_channels_per_s_mode1"] = (c.rc_channels - rc0) / 2.0
        out["rc_present_mode1"] = bool(c.sys_status.onboard_control_sensors_present & RC_BIT)
        out["posctl_mode1"] = c.set_mode(POSCTL)
        out["arm_mode1"] = c.arm()
        c.arm(False)
        for name, value in (("COM_RC_IN_MODE", 0), ("RC_CHAN_CNT", 8), ("RC_MAP_ROLL", 1), ("RC_MAP_PITCH", 2),
                            ("RC_MAP_THROTTLE", 3), ("RC_MAP_YAW", 4)):
            with c._lock:
                # INT32 bytewise in the float field, as PX4 (and the mock) read it
                c.conn.mav.param_set_send(target, 1, name.encode(), struct.unpack("<f", struct.pack("<i", value))[0],
                                          mavutil.mavlink.MAV_PARAM_TYPE_INT32)
            c.pump(0.2)
        chans[2] = 1500
        c.pump(2.0)
        out["rc_present_mode0"] = bool(c.sys_status.onboard_control_sensors_present & RC_BIT)
        out["rc_health_mode0"] = bool(c.sys_status.onboard_control_sensors_health & RC_BIT)
        out["posctl_mode0"] = c.set_mode(POSCTL)
        out["arm_mode0"] = c.arm()
        c.pump(1.5)
        chans[2] = 2000
        c.trace.clear()
        c.pump(5.0)
        out["rc_climb_rate"] = -min(tr[5] for tr in c.trace) if c.trace else math.nan
        out["rc_alt"] = -c.lpos.z
        out["rc_texts"] = list(c.texts)
        chans[2] = 1500
        c.pump(1.0)
        c.command(21)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30.0 and (c.hb.base_mode & 128):
            c.pump(0.5)
        out["disarmed_at_end"] = not (c.hb.base_mode & 128)
    finally:
        stop = True
        c.close()
    return out
