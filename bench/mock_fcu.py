"""The mock FCU's cost: CPU share and missed physics deadlines in real time, speed in lockstep.

A lean MAVLink client in a separate process (its CPU is reported, not counted in the mock's)
sets ATTITUDE_QUATERNION to the rate under test, arms in OFFBOARD and flies a hover, answering
every ATTITUDE_QUATERNION with a SET_ATTITUDE_TARGET (body rates, thrust from an altitude loop):
pymavlink for commands, the shared fast codec (:mod:`offboard.link.mavlink_codec`, what
``offboard fly``'s pymavlink transport uses) for the state and the setpoints.

- real time (250 Hz telemetry): the mock's CPU time (user + system, from /proc) over wall
  time during the hover, and the fraction of physics steps (1 kHz) finished more than one
  physics period after their due time, from the mock's own statistics (``--stats-file``).
  Targets: CPU < 15 % of one core, missed < 1 %.
- ``--lockstep`` (250 Hz and PX4's default 50 Hz telemetry): simulated seconds per wall
  second while the client is in the loop. Target: >= 20x.
- for reference, ``offboard fly flights/yaw30.toml --mock --lockstep`` as a user runs it:
  simulated seconds (its log's rows at 250 Hz) per wall second of the whole process, start-up
  and landing included (the control law, logging and asyncio make its client heavier than
  the lean one above).

The machine's load average is reported with each result: on a shared machine the missed
deadlines are mostly other processes holding both cores.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import time

DESCRIPTION = ("mock FCU: CPU share and missed 1 kHz deadlines in real time at 250 Hz telemetry, "
               "and lockstep speed with a pymavlink client answering every state")

REALTIME_S = 12.0   # hover measured in real time, wall s
LOCKSTEP_SIM_S = 30.0  # simulated seconds flown in lockstep per telemetry rate
TARGET_CPU = 0.15
TARGET_MISSED = 0.01
TARGET_LOCKSTEP = 20.0


def _client(port: int, aq_hz: float, phase: float, lockstep: bool, q) -> None:
    """Fly a hover answering every ATTITUDE_QUATERNION; report phase start/end on ``q``.

    A lean MAVLink client: one UDP socket, pymavlink for the commands and the acks, and
    :class:`offboard.link.mavlink_codec.FrameCodec` for the state and the setpoints (the fast
    path of ``offboard fly``'s pymavlink transport), so that the lockstep figure measures
    the mock rather than the client's parser.
    """
    os.environ["MAVLINK20"] = "1"
    import select
    import socket

    from pymavlink.dialects.v20 import common as m2

    from offboard.link.mavlink_codec import FrameCodec
    from offboard.vehicles.airframe import load_airframe

    hover = load_airframe().hover_thrust_norm
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    codec = FrameCodec(mav, decode=(m2.MAVLink_attitude_quaternion_message,
                                    m2.MAVLink_local_position_ned_message),
                       encode=(m2.MAVLink_set_attitude_target_message,))
    ID_AQ, ID_LPOS = m2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, m2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    ID_SAT = m2.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
    peer = None
    ts = 1
    state = {"z": 0.0, "vz": 0.0}

    def messages(timeout):
        """Decoded pymavlink messages of the next datagram (slow path, for the commands)."""
        nonlocal peer
        if not select.select([sock], [], [], timeout)[0]:
            return []
        data, peer = sock.recvfrom(65536)
        mav.buf, mav.buf_index, mav.expected_length = bytearray(), 0, 8
        return [m for m in (mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]

    def send(msg):
        sock.sendto(msg.pack(mav), peer)
        mav.seq = (mav.seq + 1) & 0xFF

    end = time.monotonic() + 30
    while not any(m.get_type() == "HEARTBEAT" for m in messages(0.5)):
        if time.monotonic() > end:
            raise TimeoutError("no heartbeat")

    def command(cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        send(mav.command_long_encode(ts, 1, cmd, 0, *p))
        end = time.monotonic() + 5
        while time.monotonic() < end:
            for m in messages(0.5):
                if m.get_type() == "COMMAND_ACK" and m.command == cmd:
                    return m.result
        raise TimeoutError(cmd)

    assert command(511, 31, 1e6 / aq_hz) == 0
    assert command(511, 32, 20000) == 0
    send(mav.set_attitude_target_encode(0, ts, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0))
    assert command(176, 1, 6, 0) == 0
    assert command(400, 1) == 0

    def fly(until):
        """Answer every ATTITUDE_QUATERNION until ``until(time_boot_ms)``; (last stamp, answers)."""
        n = 0
        recv, sendto, frames, encode = sock.recvfrom, sock.sendto, codec.decode_frames, codec.encode
        while True:
            if not select.select([sock], [], [], 5.0)[0]:
                raise TimeoutError("mock silent")
            data = recv(65536)[0]
            fr = frames(data)
            if fr is None:
                continue
            for mid, _, _, v in fr:
                if mid == ID_LPOS:
                    state["z"], state["vz"] = v[3], v[6]
                elif mid == ID_AQ:
                    t_ms, w, x, y, zq = v[0], v[1], v[2], v[3], v[4]
                    roll = math.atan2(2 * (w * x + y * zq), 1 - 2 * (x * x + y * y))
                    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - x * zq))))
                    thrust = hover + 0.25 * (state["z"] + 1.0) + 0.3 * state["vz"]
                    sendto(encode(ID_SAT, t_ms, 1.0, 0.0, 0.0, 0.0, -4.0 * roll, -4.0 * pitch, 0.0,
                                  thrust, ts, 1, 128), peer)
                    n += 1
                    if until(t_ms):
                        return t_ms, n

    t0, _ = fly(lambda t: t > 3000)  # climb to 1 m and settle
    w0 = time.monotonic()
    q.put(("start", w0, t0))
    if lockstep:
        t1, n = fly(lambda t: t >= t0 + phase * 1000)
    else:
        t1, n = fly(lambda t: time.monotonic() - w0 >= phase)
    w1 = time.monotonic()
    q.put(("end", w1, t1, n, state["z"]))
    sock.close()


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _fly(aq_hz: float, lockstep: bool) -> dict:
    from mock_fcu.testing import free_udp_port, start_mock

    port = free_udp_port()
    args = ("--lockstep",) if lockstep else ()
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    phase = LOCKSTEP_SIM_S if lockstep else REALTIME_S
    client = ctx.Process(target=_client, args=(port, aq_hz, phase, lockstep, q), daemon=True)
    client.start()
    mock = start_mock(*args, "--seed", "1", api_port=port)
    try:
        start = q.get(timeout=60)
        cpu0 = _proc_cpu(mock.proc.pid)
        load0 = os.getloadavg()[0]
        end = q.get(timeout=600)
        cpu1 = _proc_cpu(mock.proc.pid)
        load1 = os.getloadavg()[0]
    finally:
        mock.stop()
        client.join(10)
        if client.is_alive():
            client.kill()
    stats = mock.stats()
    wall = end[1] - start[1]
    sim = (end[2] - start[2]) / 1000.0
    return {
        "telemetry_hz": aq_hz,
        "wall_s": wall,
        "sim_s": sim,
        "realtime_factor": sim / wall,
        "states_answered_per_s": end[3] / wall,
        "mock_cpu_fraction": (cpu1 - cpu0) / wall,
        "deadline_miss_fraction_run": stats["deadline_miss_fraction"],
        "lateness_p99_ms_run": stats["lateness_p99_ms"],
        "catchup_resets_run": stats["catchup_resets"],
        "lockstep_timeouts_run": stats["lockstep_timeouts"],
        "hover_altitude_m": -end[4],
        "loadavg_1min": 0.5 * (load0 + load1),
    }


def _offboard_fly_lockstep(flight: str = "flights/yaw30.toml") -> dict:
    """``offboard fly FLIGHT --mock --lockstep``, the whole product (start-up, the control law,
    logging, landing): simulated seconds flown (rows at 250 Hz) per wall second of the process."""
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory(prefix="bench-fly-") as logs:
        w0 = time.monotonic()
        out = subprocess.run([sys.executable, "-m", "offboard", "fly", flight, "--mock", "--lockstep",
                              "--logs", logs], cwd=root, capture_output=True, text=True, timeout=600)
        wall = time.monotonic() - w0
        if out.returncode != 0:
            raise RuntimeError(f"offboard fly failed: {out.stderr[-2000:]}")
        run_dir = Path(out.stdout.strip().splitlines()[-1])
        summary = json.loads((run_dir / "summary.json").read_text())
    sim = summary["rows"] / 250.0
    return {"flight": flight, "status": summary["status"], "sim_s": sim, "process_wall_s": wall,
            "sim_s_per_wall_s": sim / wall}


def run() -> dict:
    rt = _fly(250.0, lockstep=False)
    ls250 = _fly(250.0, lockstep=True)
    ls50 = _fly(50.0, lockstep=True)
    fly = _offboard_fly_lockstep()
    return {
        "realtime_250hz_cpu_fraction": rt["mock_cpu_fraction"],
        "realtime_250hz_deadline_miss_fraction": rt["deadline_miss_fraction_run"],
        "realtime_250hz_lateness_p99_ms": rt["lateness_p99_ms_run"],
        "realtime_250hz_states_answered_per_s": rt["states_answered_per_s"],
        "realtime_loadavg_1min": rt["loadavg_1min"],
        "lockstep_250hz_sim_s_per_wall_s": ls250["realtime_factor"],
        "lockstep_50hz_sim_s_per_wall_s": ls50["realtime_factor"],
        "lockstep_250hz_timeouts": ls250["lockstep_timeouts_run"],
        "lockstep_loadavg_1min": 0.5 * (ls250["loadavg_1min"] + ls50["loadavg_1min"]),
        "offboard_fly_lockstep_sim_s_per_wall_s": fly["sim_s_per_wall_s"],
        "target_cpu_fraction": TARGET_CPU,
        "target_deadline_miss_fraction": TARGET_MISSED,
        "target_lockstep_factor": TARGET_LOCKSTEP,
        "meets_cpu": rt["mock_cpu_fraction"] < TARGET_CPU,
        "meets_deadlines": rt["deadline_miss_fraction_run"] < TARGET_MISSED,
        "meets_lockstep": ls250["realtime_factor"] >= TARGET_LOCKSTEP,
        "details": {"realtime_250hz": rt, "lockstep_250hz": ls250, "lockstep_50hz": ls50,
                    "offboard_fly_lockstep": fly},
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=1))
