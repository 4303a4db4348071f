"""The mock FCU seen by the real MAVProxy (``mavproxy.py``) on its GCS link.

MAVProxy runs as a subprocess fed on stdin; its console output is read line by line. It
must report the PX4 modes (pymavlink names: Hold is "LOITER"), arming, PX4's COMMAND_ACK
results and the STATUSTEXTs. Mode changes go through ``long DO_SET_MODE`` (cmdlong module):
MAVProxy's own ``mode`` command cannot send a PX4 mode with pymavlink 2.4.x (it passes
pymavlink's ``px4_map`` tuple as a float parameter and fails before sending anything).
"""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import threading
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mock_fcu.testing import free_udp_port, running_mock  # noqa: E402

MAVPROXY = shutil.which("mavproxy.py") or os.path.join(os.path.dirname(os.sys.executable), "mavproxy.py")


class MavProxy:
    """mavproxy.py with a pipe on stdin and a reader thread on stdout."""

    def __init__(self, port: int):
        self.proc = subprocess.Popen(
            [os.sys.executable, MAVPROXY, f"--master=udpin:127.0.0.1:{port}", "--no-state", "--mav20",
             "--source-system=255", "--default-modules=arm,mode,cmdlong"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            bufsize=1, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))

    def expect(self, text: str, timeout: float = 15.0) -> str:
        """Wait for an output line containing ``text`` (also among the lines already read)."""
        for line in self.lines:
            if text in line:
                self.lines.remove(line)
                return line
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            if text in line:
                return line
            self.lines.append(line)
        raise AssertionError(f"MAVProxy never printed {text!r}; it printed: {self.lines[-30:]}")

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(5)


class Streamer(threading.Thread):
    """A pymavlink client on the API link sending body-rate setpoints at 20 Hz (as MAVSDK)."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254,
                                               source_component=191, dialect="common")
        self.running = threading.Event()
        self.stop_flag = threading.Event()

    def run(self):
        self.conn.wait_heartbeat(timeout=15)
        while not self.stop_flag.is_set():
            while self.conn.recv_msg() is not None:
                pass
            if self.running.is_set():
                self.conn.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0)
            time.sleep(0.05)
        self.conn.close()


@pytest.mark.skipif(not os.path.exists(MAVPROXY), reason="mavproxy.py is not installed")
def test_mavproxy_sees_modes_arming_acks_and_the_offboard_failsafe():
    api, gcs = free_udp_port(), free_udp_port()
    streamer = Streamer(api)
    with running_mock(api_port=api, gcs_port=gcs):
        streamer.start()
        mp = MavProxy(gcs)
        try:
            mp.expect("Detected vehicle 1:1", 30)
            mp.expect("Mode LOITER")  # PX4 boots in Hold (AUTO_LOITER)
            mp.send("arm throttle")
            mp.expect("COMPONENT_ARM_DISARM: ACCEPTED")
            mp.expect("ARMED")
            mp.send("long DO_SET_MODE 1 6 0")  # OFFBOARD without a setpoint stream
            mp.expect("Switching to Offboard is currently not possible")
            mp.expect("DO_SET_MODE: TEMPORARILY_REJECTED")
            streamer.running.set()
            time.sleep(0.5)
            mp.send("long DO_SET_MODE 1 6 0")
            mp.expect("DO_SET_MODE: ACCEPTED")
            mp.expect("Mode OFFBOARD")
            streamer.running.clear()  # stream lost: COM_OF_LOSS_T later PX4's default action
            mp.expect("Failsafe activated: No offboard signal", 5)
            # COM_OBL_RC_ACT = 0 (Position) without RC: NAV_RCL_ACT's Return (genuine PX4
            # SITL: Return); on the ground it does nothing (PX4: no RTL when landed)
            mp.expect("Mode RTL")
            mp.send("disarm")
            mp.expect("COMPONENT_ARM_DISARM: ACCEPTED")
            mp.expect("DISARMED")
            mp.send("long 31010")  # unknown command: answered, never silence
            mp.expect("UNSUPPORTED")
        finally:
            mp.close()
            streamer.stop_flag.set()
            streamer.join(5)
