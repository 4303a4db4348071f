"""The mock FCU's cost: CPU share and missed physics deadlines in real time, speed in lockstep.

A pymavlink client in a separate process (its CPU is not counted) sets ATTITUDE_QUATERNION
to the rate under test, arms in OFFBOARD and flies a hover, answering every
ATTITUDE_QUATERNION with a SET_ATTITUDE_TARGET (body rates, thrust from an altitude loop).

- real time (250 Hz telemetry): the mock's CPU time (user + system, from /proc) over wall
  time during the hover, and the fraction of physics steps (1 kHz) finished more than one
  physics period after their due time, from the mock's own statistics (``--stats-file``).
  Targets: CPU < 15 % of one core, missed < 1 %.
- ``--lockstep`` (250 Hz and PX4's default 50 Hz telemetry): simulated seconds per wall
  second while the client is in the loop. Target: >= 20x.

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
    """Fly a hover answering every ATTITUDE_QUATERNION; report phase start/end on ``q``."""
    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil

    from offboard.vehicles.airframe import load_airframe

    hover = load_airframe().hover_thrust_norm
    c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                   source_component=190, dialect="common")
    c.wait_heartbeat(timeout=20)
    ts = c.target_system
    state = {"z": 0.0, "vz": 0.0, "q": (1.0, 0.0, 0.0, 0.0)}

    def command(cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        c.mav.command_long_send(ts, 1, cmd, 0, *p)
        end = time.monotonic() + 5
        while time.monotonic() < end:
            m = c.recv_match(blocking=True, timeout=0.5)
            if m is not None and m.get_type() == "COMMAND_ACK" and m.command == cmd:
                return m.result
        raise TimeoutError(cmd)

    def answer(m, z_ref):
        w, x, y, zq = m.q1, m.q2, m.q3, m.q4
        roll = math.atan2(2 * (w * x + y * zq), 1 - 2 * (x * x + y * y))
        pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - x * zq))))
        thrust = hover + 0.25 * (state["z"] - z_ref) + 0.3 * state["vz"]
        c.mav.set_attitude_target_send(m.time_boot_ms, ts, 1, 128, [1, 0, 0, 0],
                                       -4.0 * roll, -4.0 * pitch, 0.0, thrust)

    assert command(511, 31, 1e6 / aq_hz) == 0
    assert command(511, 32, 20000) == 0
    c.mav.set_attitude_target_send(0, ts, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.0)
    assert command(176, 1, 6, 0) == 0
    assert command(400, 1) == 0

    def fly(until):
        n = 0
        while True:
            m = c.recv_match(blocking=True, timeout=5)
            if m is None:
                raise TimeoutError("mock silent")
            ty = m.get_type()
            if ty == "LOCAL_POSITION_NED":
                state["z"], state["vz"] = m.z, m.vz
            elif ty == "ATTITUDE_QUATERNION":
                answer(m, -1.0)
                n += 1
                if until(m):
                    return m, n

    m0, _ = fly(lambda m: m.time_boot_ms > 3000)  # climb to 1 m and settle
    w0 = time.monotonic()
    q.put(("start", w0, m0.time_boot_ms))
    if lockstep:
        m1, n = fly(lambda m: m.time_boot_ms >= m0.time_boot_ms + phase * 1000)
    else:
        m1, n = fly(lambda m: time.monotonic() - w0 >= phase)
    w1 = time.monotonic()
    q.put(("end", w1, m1.time_boot_ms, n, state["z"]))
    c.close()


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


def run() -> dict:
    rt = _fly(250.0, lockstep=False)
    ls250 = _fly(250.0, lockstep=True)
    ls50 = _fly(50.0, lockstep=True)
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
        "target_cpu_fraction": TARGET_CPU,
        "target_deadline_miss_fraction": TARGET_MISSED,
        "target_lockstep_factor": TARGET_LOCKSTEP,
        "meets_cpu": rt["mock_cpu_fraction"] < TARGET_CPU,
        "meets_deadlines": rt["deadline_miss_fraction_run"] < TARGET_MISSED,
        "meets_lockstep": ls250["realtime_factor"] >= TARGET_LOCKSTEP,
        "details": {"realtime_250hz": rt, "lockstep_250hz": ls250, "lockstep_50hz": ls50},
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(), indent=1))
