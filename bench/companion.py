"""Companion-computer rehearsal: ``offboard fly`` under a CPU quota the size of the ANT-X's companion.

The ANT-X's companion computer is a NanoPi NEO Air (thesis section 6.3.1, fig. 6.51: Allwinner
H3, 4 x Cortex-A7 at 1.2 GHz). This bench runs the real flight client, the ``offboard fly``
process (pymavlink transport, whole law: position loop, Lee's R_d, command filter,
hierarchical outer loop, one log row per step), against the mock FCU in real time, with the
client (and only the client: the mock stands for PX4 and runs outside) in a cgroup whose CPU
quota is ``quota`` of one core (cgroup v1 ``cpu.cfs_quota_us`` / ``cpu.cfs_period_us``, or
cgroup v2 ``cpu.max``; root needed, else the run is skipped with the reason). The client is
moved into the cgroup before it executes (start-up and imports run under the quota too).

What a run measures, from the flight's own log (experiment phase):

- ``achieved_rate_hz``: control steps per second of vehicle time;
- ``skipped_states``: states the vehicle sent that got no control step (a gap of more than
  1.5 periods between two logged steps counts its missing periods; on loopback nothing is
  lost, so these are the states the link replaced before the client woke up: "overwritten");
- ``late_fraction``: steps whose setpoint left more than one period after the state arrived
  (``state_age_ms + step_us`` > 1/rate: the next state was already due);
- ``latency_ms``: p50 / p99 of that time; ``throttled``: the cgroup's ``nr_throttled`` periods
  and ``throttled_time`` over the run; ``cpu_s``: the client's CPU time (whole process run,
  start-up included: about 3 s of it on this VM); ``mock``: the mock's real-time figures (a
  mock that misses its deadlines on a loaded machine sends states in bursts, which the client
  then skips through no fault of its own: the run without a quota, flown first, tells).

Measured 2026-12-21 (the client and the mock at nice -10, 4 s experiments, load 2.1-3.0,
not figures of record): without a quota 249.5 / 250.0 Hz (2 / 0 states skipped); at 1/4 of a
core 249.7 Hz (1 skipped), at 1/5 248.5 Hz (6 skipped, 0.1 % late); at the companion's 1/8,
250 asked, five runs: 239.7, 226.6, 234.0, 249.5 Hz (41, 93, 64, 2 of 1000 states skipped, up
to 1.9 % late) and one held; 188.7 Hz at 200 asked (45 skipped); 125 Hz held (0 skipped, 0
late, twice). So at 1/8 of a core 250 Hz is borderline, not reliably held: the client needs
about 9 % of a core on average at 250 Hz in real time here (0.35 ms of CPU per step at load
3, against 0.2 ms in lockstep: cold caches at every wake-up), and with 100 ms CFS periods a
burst above the quota stalls it for the rest of the period. The machine itself skipped 0-123
of 1000 states without a quota in the same hour (load 2.5-3); under load 6-11 at the default
nice, 385.

A rate is *held* at a quota when the flight completed, fewer than 1 % of the steps were late
and no state was skipped, at a measured rate within 1 % of the asked one.

The quota that stands for the companion: ``1 / ratio`` of a core, ``ratio`` the single-core
speed of this machine over a Cortex-A7 at 1.2 GHz for CPython. How it was sized (issue 16):

- this machine: AMD EPYC (Zen 3, family 25 model 1, ``lscpu``), KVM guest, 2 vCPUs, TSC
  2.445 GHz (BogoMIPS 4890.81); boost clock unknown inside the VM;
- the Cortex-A7: 1.9 DMIPS/MHz (ARM's figure, e.g. Wikipedia's ARM Cortex-A7 page), in-order,
  partial dual issue; at 1.2 GHz 2280 DMIPS;
- clock ratio 2.0-2.9 (2.445 GHz base, up to ~3.5 GHz boost, over 1.2 GHz); per-clock ratio of
  an out-of-order Zen 3 core over the in-order A7 on an interpreter's branchy code: no
  published same-benchmark CPython figure (pyperformance / pystone) for both was found, so
  it is taken as 2.5-4x (Dhrystone-class integer per-clock figures of wide out-of-order
  cores over the A7's 1.9 DMIPS/MHz, CPython gaining more than Dhrystone from the larger
  caches and branch predictor). Product: ``ratio`` 5-12, **8** taken (``DEFAULT_RATIO``),
  i.e. a quota of 12.5 % of a core; the table over quotas (:func:`run`) lets the reader
  take another ratio. Uncertain to about a factor 1.5 either way.

A quota rations CPU time, it does not slow each step down: on the A7 each step would also
take ``ratio`` times longer (about 1 ms instead of 0.1 ms, still a quarter of the 4 ms
period). The CFS period (100 ms here) lets a throttled client stall for up to ``period x (1 -
quota)``: a harder test of "nothing overwritten" than a slower CPU, which spreads the same
work evenly.

The CFS period is a parameter (``period_us`` of :func:`fly_under_quota`): 100 ms, the
kernel's default, is the stress test above; ``SHORT_PERIOD_US`` (10 ms, 2.5 control periods)
is closer to a slower CPU, which never stalls the client for longer than one of its own steps
(a stall of at most ``10 ms x (1 - quota)`` = 8.75 ms at 1/8, two to three states). :func:`run`
flies 250 Hz at the companion's quota with both. Measured 2026-12-21 at load 15-18 (not
figures of record: without a quota the machine itself held only 174 Hz, 302 of 1000 states
skipped, the mock missing 8 % of its deadlines): at 1/8 of a core, 100 ms periods 170.7 and
185.4 Hz (317, 258 skipped), 10 ms periods 197.9 Hz (208 skipped) and one abort (stale
telemetry 0.27 s): the quota cannot be judged on a machine this loaded.

Every run records the machine's load average (the VM is shared); on a loaded machine the
client gets less than its quota when the cores are busy.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DESCRIPTION = ("offboard fly under a CPU quota sized as the ANT-X's Cortex-A7 companion (cgroup): 250 Hz held? "
               "and the rate held at lower quotas")

#: single-core speed of this machine over a Cortex-A7 at 1.2 GHz for CPython (module docstring)
DEFAULT_RATIO = 8.0
RATIO_RANGE = (5.0, 12.0)
#: CFS period, us (the kernel's default)
PERIOD_US = 100_000
#: a short CFS period, us: closer to a slower CPU (module docstring)
SHORT_PERIOD_US = 10_000
#: experiment length, s
DURATION = 6.0
#: rates tried per quota, highest first (Hz)
RATES = (250.0, 200.0, 125.0, 100.0, 50.0)
LATE_LIMIT = 0.01
#: nice value of the client and the mock (:func:`fly_under_quota`)
NICE = -10
CGROUP_NAME = "offboard-companion"


# ------------------------------------------------------------------------------- cgroup
class CpuQuota:
    """A CPU-quota cgroup of this machine (v1 ``cpu`` controller or v2 ``cpu.max``).

    ``CpuQuota.available()`` says whether one can be made here, ``(bool, reason)``. Use as a
    context manager: made on entry (quota ``fraction`` of one core), removed on exit (its
    processes moved back to the root first).
    """

    V1 = Path("/sys/fs/cgroup/cpu")
    V2 = Path("/sys/fs/cgroup")

    def __init__(self, fraction: float, name: str = CGROUP_NAME, period_us: int = PERIOD_US):
        self.fraction = float(fraction)
        self.period_us = int(period_us)
        self.name = f"{name}-{os.getpid()}"
        self.path: Path | None = None
        self.version = 0

    @classmethod
    def available(cls) -> tuple[bool, str]:
        """Can a quota cgroup be made here? ``(answer, reason)``."""
        if not sys.platform.startswith("linux"):
            return False, "cgroups are Linux only"
        if (cls.V1 / "cpu.cfs_quota_us").exists():
            base, what = cls.V1, "cgroup v1 cpu controller"
        elif (cls.V2 / "cgroup.controllers").exists() and "cpu" in (cls.V2 / "cgroup.controllers").read_text().split():
            base, what = cls.V2, "cgroup v2 with cpu.max"
        else:
            return False, "no cgroup v1 cpu controller nor cgroup v2 cpu controller mounted"
        if not os.access(base, os.W_OK):
            return False, f"{base} ({what}) is not writable (needs root)"
        return True, what

    def __enter__(self) -> "CpuQuota":
        ok, why = self.available()
        if not ok:
            raise OSError(why)
        quota = max(1000, int(round(self.fraction * self.period_us)))
        if (self.V1 / "cpu.cfs_quota_us").exists():
            self.version = 1
            self.path = self.V1 / self.name
            self.path.mkdir(exist_ok=True)
            (self.path / "cpu.cfs_period_us").write_text(str(self.period_us))
            (self.path / "cpu.cfs_quota_us").write_text(str(quota))
        else:
            self.version = 2
            self.path = self.V2 / self.name
            self.path.mkdir(exist_ok=True)
            (self.path / "cpu.max").write_text(f"{quota} {self.period_us}")
        return self

    def add_self(self) -> None:
        """Move the calling process into the cgroup (``preexec_fn`` of the child)."""
        (self.path / "cgroup.procs").write_text(str(os.getpid()))

    def stat(self) -> dict:
        """``cpu.stat`` as a dict (nr_periods, nr_throttled, throttled_time ns / throttled_usec)."""
        out = {}
        with contextlib.suppress(OSError):
            for line in (self.path / "cpu.stat").read_text().splitlines():
                k, _, v = line.partition(" ")
                with contextlib.suppress(ValueError):
                    out[k] = int(v)
        return out

    def __exit__(self, *exc) -> None:
        if self.path is None:
            return
        root = self.V1 if self.version == 1 else self.V2
        with contextlib.suppress(OSError):
            for pid in (self.path / "cgroup.procs").read_text().split():
                with contextlib.suppress(OSError):
                    (root / "cgroup.procs").write_text(pid)
        for _ in range(50):
            try:
                self.path.rmdir()
                break
            except OSError:
                time.sleep(0.1)
        self.path = None


# ------------------------------------------------------------------------------- one flight
def flight_toml(rate: float, duration: float) -> str:
    """:func:`bench.fly_latency.flight_dict` (the whole law, hover, ``rate`` Hz) as a flight file."""
    from bench.fly_latency import flight_dict

    def value(v):
        return json.dumps(v)  # strings, floats and lists of floats are written alike in TOML

    lines: list[str] = []

    def table(name: str, d: dict) -> None:
        lines.append(f"[{name}]")
        subs = []
        for k, v in d.items():
            if isinstance(v, dict):
                subs.append((f"{name}.{k}", v))
            else:
                lines.append(f"{k} = {value(v)}")
        lines.append("")
        for n, sub in subs:
            table(n, sub)

    for name, d in flight_dict(rate, duration, name="companion").items():
        table(name, d)
    return "\n".join(lines)


def analyse(rows: list[dict], rate: float) -> dict:
    """The figures of a run from its ``timeseries.csv`` rows (module docstring)."""
    exp = [r for r in rows if r.get("phase") == "EXPERIMENT"]
    if len(exp) < 2:
        return {"steps": len(exp)}
    period = 1.0 / rate
    t = [float(r["t"]) for r in exp]
    lat = []
    for r in exp:
        try:
            lat.append(float(r["state_age_ms"]) + 1e-3 * float(r["step_us"]))
        except (KeyError, ValueError):
            lat.append(math.nan)
    skipped = 0
    for a, b in zip(t, t[1:]):
        dt = b - a
        if dt > 1.5 * period:
            skipped += int(round(dt / period)) - 1
    fin = sorted(x for x in lat if math.isfinite(x))
    late = sum(1 for x in lat if not x <= 1e3 * period)  # NaN counts as late
    return {
        "steps": len(exp),
        "achieved_rate_hz": (len(t) - 1) / (t[-1] - t[0]),
        "skipped_states": skipped,
        "late_steps": late,
        "late_fraction": late / len(exp),
        "latency_ms": {"p50": fin[len(fin) // 2], "p99": fin[min(len(fin) - 1, int(0.99 * len(fin)))],
                       "max": fin[-1]} if fin else {},
    }


def held(res: dict, rate: float) -> bool:
    """250 Hz (or ``rate``) held: completed, < 1 % late, nothing skipped, rate within 1 %."""
    return (res.get("status") == "completed" and res.get("steps", 0) > 0
            and res.get("late_fraction", 1.0) < LATE_LIMIT and res.get("skipped_states", 1) == 0
            and abs(res.get("achieved_rate_hz", 0.0) - rate) <= 0.01 * rate)


def fly_under_quota(quota: float | None, rate: float = 250.0, duration: float = DURATION,
                    timeout: float = 240.0, nice: int | None = NICE, period_us: int = PERIOD_US,
                    native: bool = True) -> dict:
    """One ``offboard fly`` process at ``rate`` Hz against the mock (outside the quota), the
    client in a cgroup of ``quota`` of a core (None: no cgroup). A JSON-able dict.

    ``period_us``: the cgroup's CFS period (the quota is ``quota x period_us`` per period).

    ``native``: False runs the client with ``OFFBOARD_NATIVE=0`` (the pure-Python reference path,
    no compiled kernel: codec, reader, log rows, law), the mock as always.

    ``nice``: the client and the mock run at this nice value (``None``: inherited). On the
    vehicle neither shares its CPU with anything else (the companion runs the client, PX4
    its own processor); on this shared VM, at the default nice, a woken client waits behind
    the other work's time slices (at load 3.5, 8 % of the states skipped with or without a
    quota, the same at 1/8 of a core: the machine, not the quota). A nice value keeps the
    client under its CFS quota (unlike a real-time policy, which the quota does not limit).
    """
    from offboard.commands.fly import MockFCU, free_udp_port
    from offboard.flight.config import load_flight

    tmp = Path(tempfile.mkdtemp(prefix="bench-companion-"))
    flight = tmp / f"companion{int(rate)}.toml"
    flight.write_text(flight_toml(rate, duration))
    cfg = load_flight(flight)
    port = free_udp_port()
    mock = MockFCU(cfg, port, tmp)
    out: dict = {"quota": quota, "rate_hz": rate, "loadavg_1min": [os.getloadavg()[0]]}
    argv = [sys.executable, "-m", "offboard", "fly", str(flight), "--url", f"udpin://127.0.0.1:{port}",
            "--logs", str(tmp / "logs")]
    cg = CpuQuota(quota, period_us=period_us) if quota is not None else contextlib.nullcontext()
    out["period_us"] = period_us if quota is not None else None
    try:
        mock.start()
        if nice is not None:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, mock.proc.pid, nice)
        out["nice"] = nice
        with cg:

            def pre():
                if quota is not None:
                    cg.add_self()
                if nice is not None:
                    with contextlib.suppress(OSError):
                        os.setpriority(os.PRIO_PROCESS, 0, nice)

            r0 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the mock is still running: not in it
            t0 = time.perf_counter()
            env = None if native else dict(os.environ, OFFBOARD_NATIVE="0")
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, preexec_fn=pre,
                                    cwd=str(Path(__file__).resolve().parent.parent), env=env)
            out["native"] = native
            out["client_pid"], out["mock_pid"] = proc.pid, mock.proc.pid
            if quota is not None:  # who is in the quota: the client alone (the mock stands for PX4)
                with contextlib.suppress(OSError, ValueError):
                    out["cgroup_pids"] = [int(x) for x in (cg.path / "cgroup.procs").read_text().split()]
            try:
                text, _ = proc.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                text, _ = proc.communicate()
            out["wall_s"] = time.perf_counter() - t0
            r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            out["cpu_s"] = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)  # whole client run
            out["exit_code"] = proc.returncode
            if quota is not None:
                st = cg.stat()
                out["throttled"] = {"periods": st.get("nr_periods"), "nr_throttled": st.get("nr_throttled"),
                                    "throttled_ms": (st["throttled_time"] * 1e-6 if "throttled_time" in st
                                                     else st.get("throttled_usec", 0) * 1e-3)}
    finally:
        mock.stop()
    try:  # the mock's own real time: a mock that falls behind sends states in bursts (skipped here)
        ms = json.loads(mock.stats_path.read_text())
        out["mock"] = {k: ms.get(k) for k in ("realtime_factor", "deadline_miss_fraction", "catchup_resets",
                                              "cpu_fraction")}
    except (OSError, ValueError):
        out["mock"] = {}
    runs = sorted((tmp / "logs").glob("*/summary.json"))
    if runs:
        run_dir = runs[-1].parent
        summary = json.loads(runs[-1].read_text())
        out["status"] = summary.get("status")
        with open(run_dir / "timeseries.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        out.update(analyse(rows, rate))
    else:
        out["status"] = "no run folder"
        out["output_tail"] = text.decode(errors="replace")[-800:] if isinstance(text, bytes) else str(text)[-800:]
    out["held"] = held(out, rate)
    out["loadavg_1min"].append(os.getloadavg()[0])
    shutil.rmtree(tmp, ignore_errors=True)
    return out


def run(ratio: float = DEFAULT_RATIO, quotas=None, rates=RATES, duration: float = DURATION) -> dict:
    """The rehearsal: 250 Hz at the companion's quota ``1/ratio`` (and without a quota, the
    baseline, in the same run), then for each quota the highest of ``rates`` held."""
    ok, why = CpuQuota.available()
    result: dict = {"description": DESCRIPTION, "ratio": ratio, "ratio_range": list(RATIO_RANGE),
                    "companion_quota": 1.0 / ratio, "cfs_period_us": PERIOD_US, "cgroup": why}
    if not ok:
        result["skipped"] = why
        return result
    if quotas is None:
        quotas = (1.0 / RATIO_RANGE[0], 1.0 / ratio, 1.0 / RATIO_RANGE[1], 0.05, 0.03)
    result["baseline_250hz_no_quota"] = fly_under_quota(None, 250.0, duration)
    table = []
    for q in quotas:
        tried = []
        best = None
        for r in rates:
            res = fly_under_quota(q, r, duration)
            tried.append(res)
            if res["held"]:
                best = r
                break
        table.append({"quota": q, "rate_held_hz": best, "runs": tried})
    result["table"] = table
    first = table[[abs(t["quota"] - 1.0 / ratio) for t in table].index(min(abs(t["quota"] - 1.0 / ratio)
                                                                            for t in table))]
    result["holds_250hz_at_companion_quota"] = first["rate_held_hz"] == 250.0
    short = fly_under_quota(1.0 / ratio, 250.0, duration, period_us=SHORT_PERIOD_US)
    result["companion_250hz_short_period"] = short
    result["holds_250hz_at_companion_quota_short_period"] = short["held"]
    return result


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(run(), indent=1))
