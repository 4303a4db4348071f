"""Latency of the flight client, from state received to setpoint sent, and its CPU share.

On loopback against the mock FCU (``python -m mock_fcu``, real time) a hover flight is flown by
the real :class:`~offboard.flight.runner.FlightRunner` with the whole control law (trajectory,
position controller, Lee's R_d, command filter, hierarchical outer loop, Table 6.4 / 6.2 gains,
one log row per step), at 250 Hz and at 1 kHz, with each transport:

- ``pymavlink``: direct MAVLink in the asyncio loop (``loop.add_reader``);
- ``mavsdk``: MAVSDK v4, the step runs in MAVSDK's callback thread;
- ``mavsdk-loop``: MAVSDK v4, the newest sample handed to the asyncio loop;
- ``pymavlink-python``: the pymavlink transport with every compiled kernel off (``offboard.native``:
  the codec, the reader, the log-row formatter, the control law when built), i.e. the pure-Python
  reference path in the same round, for the before / after of the kernels.

Two latencies per control step of the experiment phase:

- ``internal``: from the client's own log, ``state_age_ms + step_us``: for pymavlink, from the
  moment the socket was found readable to the setpoint's ``sendto``; for MAVSDK, from the entry
  of the MAVSDK callback (MAVSDK's own receive and dispatch come before it and are not seen);
- ``external``: measured outside the client by a UDP relay process between the mock and the
  client (same ``CLOCK_MONOTONIC``): from the relay's forwarding of an ATTITUDE_QUATERNION to
  its receipt of the setpoint that answers it (matched by ``time_boot_ms`` for pymavlink, as
  the first new setpoint after the state for MAVSDK, which stamps its own clock). It includes
  two loopback deliveries and the relay's wake-up, so it is an upper bound of "state
  received -> setpoint sent" and the same yardstick for both transports.

CPU share: the client process's CPU time (all threads) over wall time during the experiment.
Targets: p99 < 0.5 ms and < 5 % of a core at 250 Hz on the fastest transport; issue 16's: at
most 3 % of a core and an external p99 at most 0.25x the MAVSDK asyncio loop's (``mavsdk-loop``)
measured in the same round (:func:`run` alternates the transports, ``repeats`` rounds).

Why the README's figures (3.8-4.3 % of a core, p99 0.29-0.36 ms) and issue 16's (10.6-12.2 %,
p99 1.16-1.49 ms) differ: the README quotes the *internal* p99 on a quiet machine, the issue
the *external* one (a relay's two extra loopback deliveries and wake-ups) with the machine
loaded by other work. Load moves both: the same client in lockstep measured 205-435 us of
CPU per step at load averages 5-13 on the 2 cores (2026-12-21), against a step time of about
0.1 ms on the quiet machine of the README's figures (cache and core sharing; the scheduler's
wake-up delays enter the latencies), so every figure here carries its ``loadavg_1min``. Each run also
records the machine's load average before and after it (``loadavg_1min``): on a shared VM the
CPU share of the same client varies by about +-0.4 points between runs.

Also reported: ``achieved_rate_hz`` (control steps per vehicle second) and
``overwritten_samples``: the links keep only the newest sample, so when states arrive faster
than the client wakes up (a loaded machine at 1 kHz) the older ones are skipped and counted;
``mock``: the mock's own CPU share and missed physics deadlines. The client, the mock and the
relay share the machine (on the project's 2-core VM with other work running, the p99 values
are dominated by scheduling; run it on an idle machine for the figures of record).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import select
import shutil
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

DESCRIPTION = ("state -> setpoint latency (p50/p99) and client CPU share, mock on loopback, 250 Hz and 1 kHz, "
               "both transports")

#: experiment length per rate, s
DURATION = {250: 8.0, 1000: 5.0}
VARIANTS = ("pymavlink", "mavsdk", "mavsdk-loop", "pymavlink-python")
#: flown at 250 Hz in every round too, on the mock's port without the relay: the CPU share alone
DIRECT_VARIANTS = ("pymavlink-direct", "mavsdk-loop-direct")
TARGET_P99_MS = 0.5
TARGET_CPU = 0.05
#: issue 16: client CPU at most 3 % of a core, external p99 at most 0.25x the MAVSDK asyncio loop's
TARGET_CPU_16 = 0.03
TARGET_P99_RATIO = 0.25


def flight_dict(rate: float, duration: float, name: str = "bench") -> dict:
    """The bench flight as a flight file's tables: a hover with the whole law at ``rate`` Hz
    (control and telemetry); also flown by ``bench.companion`` (written as TOML)."""
    return {
        "flight": {"name": f"{name}{int(rate)}", "duration": float(duration), "settle_time": 0.5},
        "control": {"rate_hz": float(rate), "law": "hierarchical", "command_filter": {"omega_n": 30.0},
                    "hierarchical": {"K_r": [3.0, 3.0, 17.0]}},
        "link": {"telemetry_hz": float(rate)},
        "trajectory": {"kind": "hover", "start": [0.0, 0.0, -1.0]},
        "safety": {},
        "mock": {},
    }


def _config(rate: float, duration: float):
    from offboard.flight.config import flight_from_dict

    return flight_from_dict(flight_dict(rate, duration))


# ------------------------------------------------------------------------------- relay
def _relay(mock_side_port: int, client_port: int, conn) -> None:
    """Forward mock <-> client; record (time, datagram) both ways until told to stop."""
    m = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    m.bind(("127.0.0.1", mock_side_port))
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.bind(("127.0.0.1", 0))
    m.setblocking(False)
    c.setblocking(False)
    client = ("127.0.0.1", client_port)
    mock_addr = None
    down: list = []  # (t after forwarding to the client, bytes)
    up: list = []  # (t received from the client, bytes)
    conn.send("ready")
    socks = [m, c, conn]
    pc = time.perf_counter
    while True:
        r, _, _ = select.select(socks, [], [], 0.5)
        for s in r:
            if s is conn:
                conn.recv()
                conn.send((down, up))
                return
            while True:
                try:
                    data, addr = s.recvfrom(65536)
                except BlockingIOError:
                    break
                if s is m:
                    mock_addr = addr
                    try:
                        c.sendto(data, client)
                    except OSError:
                        pass
                    down.append((pc(), data))
                else:
                    t = pc()
                    if mock_addr is not None:
                        m.sendto(data, mock_addr)
                    up.append((t, data))


def _external_latencies(down, up, stamped: bool) -> np.ndarray:
    """Seconds from each ATTITUDE_QUATERNION forwarded to the setpoint that answers it."""
    from pymavlink.dialects.v20 import common as mavlink2

    pd = mavlink2.MAVLink(None)
    pu = mavlink2.MAVLink(None)
    states = []  # (t, time_boot_ms)
    for t, data in down:
        for msg in pd.parse_buffer(data) or []:
            if msg.get_type() == "ATTITUDE_QUATERNION":
                states.append((t, msg.time_boot_ms))
    sps = []  # (t, time_boot_ms, values)
    for t, data in up:
        for msg in pu.parse_buffer(data) or []:
            if msg.get_type() == "SET_ATTITUDE_TARGET":
                sps.append((t, msg.time_boot_ms, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate,
                                                  msg.thrust)))
    if not states or not sps:
        return np.array([])
    out = []
    if stamped:
        first = {}
        for t, ms, _ in sps:
            first.setdefault(ms, t)
        for t, ms in states:
            if ms in first and first[ms] >= t:
                out.append(first[ms] - t)
        return np.array(out)
    # unstamped (MAVSDK): the first setpoint after the state, before the next state, that is not a
    # repeat of the previous one (MAVSDK's own resends repeat the last values)
    ts = np.array([s[0] for s in sps])
    vals = [s[2] for s in sps]
    for k in range(len(states) - 1):
        t0, t1 = states[k][0], states[k + 1][0]
        i = int(np.searchsorted(ts, t0))
        while i < len(ts) and ts[i] < t1:
            if i == 0 or vals[i] != vals[i - 1]:
                out.append(ts[i] - t0)
                break
            i += 1
    return np.array(out)


# ------------------------------------------------------------------------------- one run
def _python_only():
    """Switch the client's compiled kernels off in this process (``OFFBOARD_NATIVE=0`` for the
    objects built from now on, and the module-level readers / formatters cached at import);
    returns the function that switches them back on."""
    import offboard.flight.log as log_mod
    import offboard.flight.transport.pymavlink_link as link_mod

    saved_env = os.environ.get("OFFBOARD_NATIVE")
    saved = (link_mod._recv_all, log_mod._logrow)
    os.environ["OFFBOARD_NATIVE"] = "0"
    link_mod._recv_all, log_mod._logrow = None, None

    def undo() -> None:
        link_mod._recv_all, log_mod._logrow = saved
        if saved_env is None:
            os.environ.pop("OFFBOARD_NATIVE", None)
        else:
            os.environ["OFFBOARD_NATIVE"] = saved_env

    return undo


def _fly_once(variant: str, rate: float, duration: float) -> dict:
    """One flight of ``variant`` (:data:`VARIANTS`); a ``-direct`` suffix flies the client on the
    mock's port itself, without the relay (no external latency: the CPU share as ``offboard fly``
    flies, without the relay's wake-ups between every datagram on the same two cores)."""
    from offboard.commands.fly import MockFCU, free_udp_port
    from offboard.flight.export import read_run
    from offboard.flight.runner import FlightRunner, Phase, run_event_loop
    from offboard.flight.transport import make_transport

    direct = variant.endswith("-direct")
    variant = variant.removesuffix("-direct")
    cfg = _config(rate, duration)
    tmp = Path(tempfile.mkdtemp(prefix="bench-fly-"))
    relay_port = free_udp_port()
    client_port = relay_port if direct else free_udp_port()
    stats_file = tmp / "mock_stats.json"
    mock = MockFCU(cfg, relay_port, tmp, extra_args=["--stats-file", str(stats_file)])
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()
    relay = None
    if not direct:
        relay = ctx.Process(target=_relay, args=(relay_port, client_port, child), daemon=True)
        relay.start()
        parent.recv()
    marks: dict = {}
    load0 = os.getloadavg()[0]

    class Runner(FlightRunner):
        def _set_phase(self, phase, message=""):
            if phase in (Phase.EXPERIMENT, Phase.LAND) and phase not in marks:
                marks[phase] = (time.process_time(), time.perf_counter())
            super()._set_phase(phase, message)

    undo = None
    try:
        mock.start()
        if variant == "pymavlink-python":  # after the mock's start: only the client goes without kernels
            undo = _python_only()
        name = "mavsdk" if variant.startswith("mavsdk") else "pymavlink"
        opts = {"callback_thread": variant == "mavsdk"} if name == "mavsdk" else {}
        tr = make_transport(name, f"udpin://127.0.0.1:{client_port}", **opts)
        runner = Runner(cfg, tr, tmp / "logs", mock=True, status_file=None, handle_signals=False)
        res = run_event_loop(runner.run())  # what offboard fly runs it in
    finally:
        if undo is not None:
            undo()
        mock.stop()
        down, up = [], []
        if relay is not None:
            parent.send("stop")
            down, up = parent.recv()
            relay.join(5)
    run = read_run(res.run_dir, load_config=False)
    c = run.columns
    exp = np.asarray(c["phase"]).astype(str) == "EXPERIMENT"
    internal = (c["state_age_ms"][exp] + c["step_us"][exp] * 1e-3)  # ms
    step_us = c["step_us"][exp]
    if Phase.EXPERIMENT not in marks or Phase.LAND not in marks:  # aborted before or in the experiment
        shutil.rmtree(tmp, ignore_errors=True)
        return {"status": res.status, "steps": 0, "internal_ms": {"n": 0}, "external_ms": {"n": 0},
                "cpu_share": None, "loadavg_1min": [load0, os.getloadavg()[0]]}
    t0, t1 = marks[Phase.EXPERIMENT][1], marks[Phase.LAND][1]
    down = [(t, d) for t, d in down if t0 <= t <= t1]
    up = [(t, d) for t, d in up if t0 <= t <= t1 + 0.05]
    external = (_external_latencies(down, up, stamped=(name == "pymavlink")) * 1e3 if not direct
                else np.zeros(0))  # ms
    cpu = (marks[Phase.LAND][0] - marks[Phase.EXPERIMENT][0]) / (t1 - t0)
    vt = c["t"][exp]
    try:
        import json

        ms = json.loads(stats_file.read_text())
        mock_info = {"cpu_share": ms.get("cpu_fraction"), "realtime_factor": ms.get("realtime_factor"),
                     "deadline_miss_fraction": ms.get("deadline_miss_fraction"),
                     "catchup_resets": ms.get("catchup_resets")}
    except (OSError, ValueError):
        mock_info = {}
    shutil.rmtree(tmp, ignore_errors=True)  # the flight's log folder and the mock's files
    out = {
        "status": res.status,
        "mock": mock_info,
        "steps": int(exp.sum()),
        "achieved_rate_hz": float((len(vt) - 1) / (vt[-1] - vt[0])) if len(vt) > 1 else math.nan,
        "internal_ms": _stats(internal),
        "external_ms": _stats(external),
        "step_compute_us": _stats(step_us),
        "cpu_share": float(cpu),
        "overwritten_samples": int(tr.stats.overwritten),
        # the machine's 1-min load average before and after the run (other work shares it)
        "loadavg_1min": [load0, os.getloadavg()[0]],
    }
    return out


def _thread_ticks() -> dict:
    """CPU time (s) of each thread of this process, ``{tid: (user, system)}`` (/proc, Linux)."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                s = f.read()
        except OSError:
            continue
        fields = s[s.rindex(")") + 2:].split()
        out[tid] = (int(fields[11]) / tick, int(fields[12]) / tick)
    return out


def _vm_kb(key: str) -> float:
    """A ``/proc/self/status`` figure (VmRSS, VmHWM), kB; NaN elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    return math.nan


def stages(rate: float = 250.0, duration: float = 8.0, lockstep: bool = True) -> dict:
    """Where the client's CPU goes in one step: the real runner, pymavlink transport and mock.

    One flight of :func:`flight_dict` (whole law), in lockstep by default (deterministic: one
    datagram per step, no wake-up without a state). Counted during the experiment phase with
    ``time.thread_time`` (the main thread's CPU clock, user + system):

    - ``wakeup_us``: per reader wake-up (the link's reader callback, ``Reader.readable`` when
      compiled, else ``PymavlinkLink._readable``: read until EAGAIN, decode, one control step,
      the setpoint's ``sendto``, the log row);
    - ``send_us``: per setpoint, ``PymavlinkLink._write`` (the ``sendto`` syscall); None with the
      compiled step (it sends from C, inside the step);
    - ``step_us``: per control step, the runner's state callback (``Stepper.step`` when
      compiled, else ``FlightRunner._on_state``) without the reading (law, envelope, plan, send,
      log row);
    - ``rest_us``: per step, the main thread's CPU outside the wake-ups (the event loop,
      timers, the heartbeat, the watchdog, the flight sequence's task);
    - ``process_us``: per step, the whole process's CPU (all threads);
    - ``threads``: CPU seconds of each thread over the phase; ``gc_s``: time in the collector;
    - ``rss_mb``: the process's resident set at the end and its peak (VmHWM; this process is
      the bench, i.e. the client and the bench's own imports, numpy among them).

    Each counter costs a ``thread_time`` call (~0.3-1 us), so these totals are slightly above a
    bare run's; :func:`_fly_once` gives the bare figures.
    """
    import gc

    from offboard.commands.fly import MockFCU, free_udp_port
    from offboard.flight.runner import FlightRunner, Phase, run_event_loop
    from offboard.flight.transport import make_transport

    d = flight_dict(rate, duration)
    d["mock"] = {"lockstep": True} if lockstep else {}
    from offboard.flight.config import flight_from_dict

    cfg = flight_from_dict(d)
    tmp = Path(tempfile.mkdtemp(prefix="bench-stages-"))
    port = free_udp_port()
    mock = MockFCU(cfg, port, tmp)
    tt = time.thread_time
    acc = {"wakeup": 0.0, "wakeups": 0, "send": 0.0, "sends": 0, "step": 0.0, "gc": 0.0}
    on = [False]
    marks: dict = {}
    gc_t0 = [0.0]

    def gc_cb(phase, info):
        if not on[0]:
            return
        if phase == "start":
            gc_t0[0] = time.perf_counter()
        else:
            acc["gc"] += time.perf_counter() - gc_t0[0]

    class Runner(FlightRunner):
        def _set_phase(self, phase, message=""):
            if phase in (Phase.EXPERIMENT, Phase.LAND) and phase not in marks:
                marks[phase] = (time.process_time(), tt(), time.perf_counter(), self._steps, dict(acc),
                                _thread_ticks())
                on[0] = phase is Phase.EXPERIMENT
            super()._set_phase(phase, message)

        def _state_callback(self):
            cb = super()._state_callback()  # the compiled step where it applies

            def timed(s):
                t = tt()
                cb(s)
                acc["step"] += tt() - t
            return timed

    gc.callbacks.append(gc_cb)
    mock.start()
    try:
        tr = make_transport("pymavlink", f"udpin://127.0.0.1:{port}")
        reader_callback, write = tr._reader_callback, tr._write

        def counted_reader_callback():
            readable = reader_callback()  # the compiled wake-up where it applies

            def counted_readable():
                t = tt()
                readable()
                acc["wakeup"] += tt() - t
                acc["wakeups"] += 1
            return counted_readable

        def counted_write(buf):
            t = tt()
            write(buf)
            acc["send"] += tt() - t
            acc["sends"] += 1

        tr._reader_callback = counted_reader_callback
        from offboard import native

        if not native.enabled():
            # the Python path: its sends timed on their own (the compiled step sends from C,
            # inside the step: no separate figure, send_us None)
            tr._write = counted_write
        runner = Runner(cfg, tr, tmp / "logs", mock=True, status_file=None, handle_signals=False)
        res = run_event_loop(runner.run())
    finally:
        mock.stop()
        gc.callbacks.remove(gc_cb)
        rss, hwm = _vm_kb("VmRSS"), _vm_kb("VmHWM")
        shutil.rmtree(tmp, ignore_errors=True)
    out = {"rate_hz": rate, "lockstep": lockstep, "status": res.status, "loadavg_1min": os.getloadavg()[0],
           "rss_mb": rss / 1024.0, "peak_rss_mb": hwm / 1024.0}
    if Phase.EXPERIMENT not in marks or Phase.LAND not in marks:
        return out
    (c0, m0, w0, s0, a0, th0), (c1, m1, w1, s1, a1, th1) = marks[Phase.EXPERIMENT], marks[Phase.LAND]
    n = max(1, s1 - s0)
    wk = max(1, a1["wakeups"] - a0["wakeups"])
    snd = max(1, a1["sends"] - a0["sends"])
    wake = a1["wakeup"] - a0["wakeup"]
    out.update({
        "steps": s1 - s0,
        "wall_s": w1 - w0,
        "wakeups_per_step": wk / n,
        "process_us": (c1 - c0) / n * 1e6,
        "main_thread_us": (m1 - m0) / n * 1e6,
        "wakeup_us": wake / wk * 1e6,
        "step_us": (a1["step"] - a0["step"]) / n * 1e6,
        "send_us": (a1["send"] - a0["send"]) / snd * 1e6 if a1["sends"] > a0["sends"] else None,
        "rest_us": ((m1 - m0) - wake) / n * 1e6,
        "gc_s": a1["gc"] - a0["gc"],
        "cpu_share": (c1 - c0) / (w1 - w0) if not lockstep else None,
        "threads": {tid: round(sum(th1[tid]) - sum(th0.get(tid, (0.0, 0.0))), 3) for tid in th1},
    })
    return out


def calls_per_step(rate: float = 250.0, duration: float = 4.0) -> dict:
    """Python-level calls per control step of the lockstep flight of :func:`stages`, by module.

    Counted with ``cProfile`` during the experiment phase (its timings are not used): a
    deterministic measure of the work on the hot path that does not depend on the machine's
    load (the CPU times of :func:`stages` move by 2x between runs on the shared VM). ``by_file``
    groups the calls by the file of the function (``builtins`` for C functions: syscalls,
    ``struct``, the CRC); ``total`` is their sum per step; ``socket_calls`` the socket methods
    (recvfrom, sendto) per step, and ``recv_all`` / ``Reader.read``, the compiled reader's calls
    (each reads every waiting datagram, EAGAIN included), when it is built. With the compiled
    wake-up (``compiled_readable``: the loop calls ``Reader.readable``) and step
    (``compiled_steps``: the experiment's states ``offboard.native._step.Stepper`` took) the
    profiler sees only the Python the step still calls (the trajectory); ``setpoints_per_step``
    counts what was sent (``stats.tx_setpoints``).
    """
    import cProfile
    import pstats

    from offboard.commands.fly import MockFCU, free_udp_port
    from offboard.flight.config import flight_from_dict
    from offboard.flight.runner import FlightRunner, Phase, run_event_loop
    from offboard.flight.transport import make_transport

    d = flight_dict(rate, duration)
    d["mock"] = {"lockstep": True}
    cfg = flight_from_dict(d)
    tmp = Path(tempfile.mkdtemp(prefix="bench-calls-"))
    port = free_udp_port()
    mock = MockFCU(cfg, port, tmp)
    prof = cProfile.Profile()
    marks: dict = {}
    tx: dict = {}

    class Runner(FlightRunner):
        def _set_phase(self, phase, message=""):
            if phase in (Phase.EXPERIMENT, Phase.LAND) and phase not in marks:
                marks[phase] = self._steps
                st = self._stepper
                tx[phase] = (self.transport.stats.tx_setpoints, st.counts()[0] if st is not None else 0)
                if phase is Phase.EXPERIMENT:
                    prof.enable()
                else:
                    prof.disable()
            super()._set_phase(phase, message)

    mock.start()
    try:
        tr = make_transport("pymavlink", f"udpin://127.0.0.1:{port}")
        runner = Runner(cfg, tr, tmp / "logs", mock=True, status_file=None, handle_signals=False)
        res = run_event_loop(runner.run())
    finally:
        prof.disable()
        mock.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict = {"status": res.status, "rate_hz": rate}
    if Phase.EXPERIMENT not in marks or Phase.LAND not in marks:
        return out
    n = max(1, marks[Phase.LAND] - marks[Phase.EXPERIMENT])
    by: dict = {}
    syscalls: dict = {}
    for (file, _line, name), (_cc, nc, _tt, _ct, _callers) in pstats.Stats(prof).stats.items():
        key = "builtins" if file == "~" else os.path.relpath(file, Path(__file__).resolve().parent.parent)
        by[key] = by.get(key, 0) + nc
        for sc in ("recvfrom", "sendto", "recv", "send"):
            if name == f"<method '{sc}' of '_socket.socket' objects>":
                syscalls[sc] = syscalls.get(sc, 0) + nc / max(1, marks[Phase.LAND] - marks[Phase.EXPERIMENT])
        if name.endswith("_codec.recv_all>"):  # the compiled reader: recvfrom until EAGAIN in one call
            syscalls["recv_all"] = syscalls.get("recv_all", 0) + nc / n
        if name == "<method 'read' of 'offboard.native._codec.Reader' objects>":  # the compiled read path
            syscalls["Reader.read"] = syscalls.get("Reader.read", 0) + nc / n
    (tx0, f0), (tx1, f1) = tx[Phase.EXPERIMENT], tx[Phase.LAND]
    out.update({"setpoints_per_step": (tx1 - tx0) / n,
                # the steps the compiled step (offboard.native._step.Stepper) took: its socket
                # calls and its wake-up (Reader.readable, called by the loop) are C calling C,
                # which the profiler does not see
                "compiled_steps": f1 - f0, "compiled_readable": runner.transport._reader_callback() !=
                runner.transport._readable})
    out.update({"steps": n, "total": sum(by.values()) / n, "socket_calls": syscalls,
                "by_file": {k: v / n for k, v in sorted(by.items(), key=lambda kv: -kv[1])}})
    return out


def python_build() -> dict:
    """The interpreter the client runs on: version and how it was built.

    Its build moves every CPU figure here: measured 2026-12-21 at load 22 (3 runs each,
    alternating), the control step of ``bench.control_step`` (hierarchical, hot loop) took a
    median 47-49 us on this venv's pyenv CPython 3.11.7 (``./configure --enable-shared``, no
    PGO, no LTO) against 38-40 us on Debian's CPython 3.11.2 (``/usr/bin/python3.11``, built
    by Debian with profile-guided optimization) with the same site-packages: ~19 % less; the
    whole lockstep client step (:func:`stages`) 494 / 509 / 335 us against 438 / 258 / 474 us
    (within the load's noise). ``configure`` flags as ``sysconfig`` reports them (Debian's
    PGO is applied by its packaging, not by ``--enable-optimizations``, so ``pgo`` False does
    not prove its absence)."""
    import sys
    import sysconfig

    args = sysconfig.get_config_var("CONFIG_ARGS") or ""
    return {"executable": sys.executable, "version": sys.version.split()[0],
            "implementation": sys.implementation.name, "pgo": "--enable-optimizations" in args,
            "lto": "--with-lto" in args, "shared": bool(sysconfig.get_config_var("Py_ENABLE_SHARED"))}


def _stats(x) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "p50": float(np.percentile(x, 50)), "p90": float(np.percentile(x, 90)),
            "p99": float(np.percentile(x, 99)), "max": float(x.max()), "mean": float(x.mean())}


def run(rates=(250, 1000), variants=VARIANTS, repeats: int = 3, with_stages: bool = True,
        direct=DIRECT_VARIANTS) -> dict:
    """Fly every (transport, rate) ``repeats`` times, the transports alternating (one round:
    each variant once), so that each round's runs share the machine's state; see the module
    docstring. JSON-serializable dict.

    ``direct``: variants also flown at 250 Hz in every round without the relay (the CPU share of
    the client as ``offboard fly`` flies it: the relay's process wakes up between every datagram
    on the same two cores); ``issue16["direct_cpu_share_median"]``, ``"meets_direct"``.

    ``runs[KEY]`` is the list of the repeats; ``rounds`` gives per round, at 250 Hz, the CPU
    share of the pymavlink client and its external p99 over the MAVSDK asyncio loop's
    (``mavsdk-loop``) of the same round: issue 16's targets are at most 3 % of a core and at
    most 0.25x (``TARGET_CPU_16``, ``TARGET_P99_RATIO``). Each run records the load average. ``stages``
    (``with_stages``): where the CPU of a 250 Hz step goes, in one lockstep and one real-time
    flight (:func:`stages`).
    """
    result: dict = {"description": DESCRIPTION, "target_p99_ms_at_250hz": TARGET_P99_MS,
                    "target_cpu_share_at_250hz": TARGET_CPU, "issue16_target_cpu_share": TARGET_CPU_16,
                    "issue16_target_p99_ratio_to_mavsdk_loop": TARGET_P99_RATIO, "repeats": repeats,
                    "python": python_build(), "runs": {}, "rounds": []}
    for k in range(repeats):
        rnd: dict = {"round": k}
        for rate in rates:
            for v in variants + (direct if int(rate) == 250 else ()):
                key = f"{v}@{int(rate)}Hz"
                r = _fly_once(v, float(rate), DURATION.get(int(rate), 5.0))
                result["runs"].setdefault(key, []).append(r)
                rnd[key] = r
        a, b = rnd.get("pymavlink@250Hz"), rnd.get("mavsdk-loop@250Hz")
        summary = {"round": k}
        if a and a.get("cpu_share") is not None:
            summary["pymavlink_cpu_share"] = a["cpu_share"]
            summary["pymavlink_external_p99_ms"] = a["external_ms"].get("p99")
            summary["loadavg_1min"] = a["loadavg_1min"]
        if a and b and a["external_ms"].get("n") and b["external_ms"].get("n"):
            summary["mavsdk_loop_external_p99_ms"] = b["external_ms"]["p99"]
            summary["mavsdk_loop_cpu_share"] = b["cpu_share"]
            summary["p99_ratio_to_mavsdk_loop"] = a["external_ms"]["p99"] / b["external_ms"]["p99"]
        for v in direct:
            d = rnd.get(f"{v}@250Hz")
            if d and d.get("cpu_share") is not None:
                summary[f"{v.replace('-', '_')}_cpu_share"] = d["cpu_share"]
        c = rnd.get("pymavlink-python@250Hz")
        if c and c.get("cpu_share") is not None:
            summary["pymavlink_python_cpu_share"] = c["cpu_share"]
            summary["pymavlink_python_external_p99_ms"] = c["external_ms"].get("p99")
        result["rounds"].append(summary)
    ratios = [r["p99_ratio_to_mavsdk_loop"] for r in result["rounds"] if "p99_ratio_to_mavsdk_loop" in r]
    cpus = [r["pymavlink_cpu_share"] for r in result["rounds"] if "pymavlink_cpu_share" in r]
    if ratios and cpus:
        result["issue16"] = {"cpu_share_median": float(np.median(cpus)), "cpu_share_range": [min(cpus), max(cpus)],
                             "p99_ratio_median": float(np.median(ratios)),
                             "p99_ratio_range": [min(ratios), max(ratios)],
                             "meets": bool(np.median(cpus) <= TARGET_CPU_16 and np.median(ratios) <= TARGET_P99_RATIO)}
        dcpus = [r["pymavlink_direct_cpu_share"] for r in result["rounds"] if "pymavlink_direct_cpu_share" in r]
        if dcpus:  # the CPU share as offboard fly flies (no relay), the p99 ratio through the relay
            result["issue16"].update({
                "direct_cpu_share_median": float(np.median(dcpus)), "direct_cpu_share_range": [min(dcpus), max(dcpus)],
                "meets_direct": bool(np.median(dcpus) <= TARGET_CPU_16 and np.median(ratios) <= TARGET_P99_RATIO)})
    if with_stages:
        result["stages"] = {"lockstep": stages(250.0, DURATION[250], lockstep=True),
                            "realtime": stages(250.0, DURATION[250], lockstep=False),
                            "calls_per_step": calls_per_step(250.0, 4.0)}
    pm = [r for r in result["runs"].get("pymavlink@250Hz", []) if r["internal_ms"].get("n")]
    if pm:
        p99 = float(np.median([r["internal_ms"]["p99"] for r in pm]))
        cpu = float(np.median([r["cpu_share"] for r in pm]))
        result["meets_targets_at_250hz"] = bool(p99 < TARGET_P99_MS and cpu < TARGET_CPU)
    return result


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run(), indent=1))
