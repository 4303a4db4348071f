"""Running a campaign: jobs, a serial loop, a local process pool or Ray; progress; resume.

A campaign of ``N`` trials and ``G`` gain sets is ``N x G`` runs; trial ``i`` is one vehicle (its
dispersions from ``(seed, i)`` alone, :func:`offboard.campaign.config.sample_trial`) flown with
every gain set (common random numbers: the gain sets meet the same vehicles). Each finished run
is one JSON line appended to ``OUT/trials.jsonl`` (flushed to the OS at once, so a killed
campaign loses none; fsynced at most :data:`FSYNC_EVERY_S` apart and at the end, so a machine
that crashes may lose the records of that last second), so a killed campaign resumes from its
folder (:func:`run_campaign` with ``resume=True``: runs already recorded are
not flown again; the campaign file's digest must match ``OUT/meta.json``'s).

A run's record: ``trial``, ``gains``, ``status`` (``completed`` / ``aborted`` (the flight's own
safety ended it: a breach) / ``timeout`` / ``crash`` / ``invalid`` (the dispersed airframe cannot
exist)), ``metrics`` (the campaign's metrics, numbers or None), ``flight_status``, ``error``,
``wall_s``, ``sim_seed`` and the trial's ``dispersions``.

Backends: ``workers = 1`` runs in this process; ``workers > 1`` a
:class:`concurrent.futures.ProcessPoolExecutor` (``forkserver`` start method with the engines
preloaded, ``spawn`` where there is none: no inherited sockets, threads or signal handlers);
``ray = "auto"`` (a local Ray started with ``workers`` CPUs) or an address (``ray.init(address=...)``,
a cluster) runs the runs as Ray tasks of one CPU, a few runs per task (:func:`ray_chunk_size`),
the metrics put in the object store once. Every process that flies runs does so with one BLAS
thread (:func:`worker_setup`). The record of a run does not depend on the backend (the same
job, the same seeds).
"""

from __future__ import annotations

import json
import math
import os
import re
import sys
import time
import traceback
import uuid
from pathlib import Path
from typing import Callable, Iterable

from offboard.campaign.config import Campaign, CampaignError, sample_trial
from offboard.campaign.engines import ENGINE_SUPPORTS, TrialTimeout, get_engine
from offboard.campaign.trial import TrialJob, disperse_airframe, vehicle_setup

__all__ = ["make_jobs", "run_job", "run_campaign", "read_records", "check_engine", "Progress", "worker_setup",
           "engine_for", "run_scoped", "run_chunk", "ray_chunk_size", "FSYNC_EVERY_S"]

#: s between two fsyncs of ``trials.jsonl`` (each record is flushed to the OS as it comes)
FSYNC_EVERY_S = 1.0


def check_engine(campaign: Campaign, engine: str) -> None:
    """Refuse dispersions the engine cannot fly (one line naming the key)."""
    for name in campaign.dispersions:
        if name not in ENGINE_SUPPORTS[engine]:
            raise CampaignError(campaign.path, f"dispersions.{name}",
                                f"not flown by the {engine} engine (it flies: "
                                f"{', '.join(sorted(ENGINE_SUPPORTS[engine]))})")


def _nominal_airframe(campaign: Campaign):
    from offboard.flight.config import load_flight
    from offboard.vehicles.airframe import load_airframe

    cfg = load_flight(campaign.flight)
    af = cfg.flight.airframe
    return load_airframe(None if af == "antx" else af)


def make_jobs(campaign: Campaign, trials: Iterable[int], engine: str | None = None,
              workdir: str | Path | None = None, keep: bool = False) -> list[tuple[TrialJob | None, dict]]:
    """The runs of the given trials: ``(job, info)`` per trial x gain set.

    ``job`` is None when the dispersed airframe is refused (``info["error"]`` says why).
    ``info`` holds ``trial``, ``gains``, ``sim_seed``, ``dispersions``.
    """
    from offboard.vehicles.airframe import AirframeError

    nominal = _nominal_airframe(campaign)
    out = []
    for i in trials:
        s = sample_trial(campaign, i)
        try:
            af, noise = disperse_airframe(nominal, s["dispersions"], campaign.turbulence, campaign.turbulence_height)
            af_dict, err = af.as_dict(), None
        except (AirframeError, ValueError) as exc:
            af_dict, noise, err = None, False, str(exc)
        vparams, pose, link = vehicle_setup(s["dispersions"])
        for g in campaign.gains:
            info = {"trial": i, "gains": g.name, "sim_seed": s["sim_seed"], "dispersions": s["dispersions"]}
            if err is not None:
                out.append((None, dict(info, error=err)))
                continue
            wd = None if workdir is None else str(Path(workdir) / f"trial{i:05d}-{g.name}")
            out.append((TrialJob(trial=i, gains=g.name, gains_file=g.file, flight=campaign.flight, airframe=af_dict,
                                 noise=noise, sim_seed=s["sim_seed"], timeout_s=campaign.timeout_s, workdir=wd,
                                 keep=keep, vehicle_params=vparams or None, initial_pose=pose,
                                 setpoint_link=link), info))
    return out


def _number(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def metric_value(summary: dict, name: str):
    """A metric of a summary by name: a top-level key or a path such as
    ``position_steps[0].settled_after_s``; None when absent or not a finite number."""
    v = summary
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", name):
        if part.startswith("["):
            i = int(part[1:-1])
            v = v[i] if isinstance(v, list) and i < len(v) else None
        else:
            v = v.get(part) if isinstance(v, dict) else None
        if v is None:
            return None
    return _number(v)


def run_job(engine, job: TrialJob, metrics: tuple[str, ...]) -> dict:
    """Fly one job on ``engine`` (a name: a fresh engine; or an engine, reused by a campaign's
    runs: :func:`engine_for`) and make its record (never raises)."""
    t0 = time.perf_counter()
    rec = {"trial": job.trial, "gains": job.gains, "sim_seed": job.sim_seed}
    try:
        summary = (get_engine(engine) if isinstance(engine, str) else engine).run(job)
        fs = str(summary.get("status"))
        rec["status"] = ("completed" if fs == "completed" else "timeout" if fs.startswith("timeout")
                         else "aborted")
        rec["flight_status"] = fs
        rec["metrics"] = {m: metric_value(summary, m) for m in metrics}
        rec["error"] = None if fs == "completed" else fs
        if "_run_dir" in summary:
            rec["run_dir"] = summary["_run_dir"]
    except TrialTimeout as exc:
        rec.update(status="timeout", metrics={m: None for m in metrics}, error=str(exc))
    except Exception as exc:  # a crashed run is recorded, not lost
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        rec.update(status="crash", metrics={m: None for m in metrics},
                   error=f"{type(exc).__name__}: {' '.join(str(exc).split())}{where}")
    rec["wall_s"] = time.perf_counter() - t0
    return rec


def read_records(path: str | Path) -> list[dict]:
    """The records of a ``trials.jsonl`` (a torn last line, from a kill, is skipped)."""
    p = Path(path)
    if not p.is_file():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "trial" in rec and "gains" in rec:
            out.append(rec)
    return out


class Progress:
    """A one-line progress report: runs done / total, runs per second, ETA (to ``stream``)."""

    def __init__(self, total: int, done: int = 0, stream=None, every_s: float = 1.0):
        self.total, self.done, self.new = total, done, 0
        self.stream = sys.stderr if stream is None else stream
        self.every_s, self.t0, self.last = every_s, time.perf_counter(), 0.0
        self.failed = 0

    def line(self) -> str:
        dt = time.perf_counter() - self.t0
        rate = self.new / dt if dt > 0 else 0.0
        left = self.total - self.done
        eta = f"{left / rate:.0f} s" if rate > 0 else "?"
        return (f"campaign: {self.done}/{self.total} runs, {rate:.2f} runs/s, ETA {eta}"
                + (f", {self.failed} failed" if self.failed else ""))

    def update(self, rec: dict) -> None:
        self.done += 1
        self.new += 1
        if rec.get("status") != "completed":
            self.failed += 1
        now = time.perf_counter()
        if now - self.last >= self.every_s or self.done == self.total:
            self.last = now
            tty = getattr(self.stream, "isatty", lambda: False)()
            print(("\r" if tty else "") + self.line(), end="" if tty and self.done < self.total else "\n",
                  file=self.stream, flush=True)


def _execute(engine: str, jobs: list[TrialJob], metrics, workers: int, ray: str | None,
             on_record: Callable[[dict], None]) -> None:
    if not jobs:
        return
    if ray:
        _execute_ray(engine, jobs, metrics, ray, workers, on_record)
    elif workers <= 1:
        from offboard.ident.blas import single_thread

        _load_blas()
        eng = get_engine(engine)  # one engine for the campaign (it reads the flight files once)
        with single_thread():  # as a worker flies (worker_setup), the caller's setting restored after
            for job in jobs:
                on_record(run_job(eng, job, metrics))
    else:
        import concurrent.futures as cf

        pending = list(jobs)
        scope = uuid.uuid4().hex
        while pending:
            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(),
                                        initializer=_worker_init, initargs=(os.getpid(),)) as pool:
                futs = {pool.submit(run_scoped, engine, job, metrics, scope): job for job in pending}
                pending = []
                broken = False
                for fut in cf.as_completed(futs):
                    job = futs[fut]
                    try:
                        on_record(fut.result())
                    except cf.process.BrokenProcessPool as exc:
                        # a worker died (killed, out of memory, a crash in C): its run is a crash;
                        # the runs not started are flown by a new pool
                        if not broken:
                            broken = True
                            on_record({"trial": job.trial, "gains": job.gains, "sim_seed": job.sim_seed,
                                       "status": "crash", "metrics": {m: None for m in metrics},
                                       "error": f"worker process died: {exc}", "wall_s": None})
                        else:
                            pending.append(job)


def _load_blas() -> None:
    """Load scipy.linalg (the inproc engine's airframe and wind use it: its own OpenBLAS) now, so
    that :func:`offboard.ident.blas.set_single_thread` finds it."""
    try:
        import scipy.linalg  # noqa: F401
    except ImportError:  # pragma: no cover - a dependency of the project
        pass


_SET_UP = False
_ENGINES: dict = {}  # name -> (scope, engine): this process's engine for the campaign ``scope``


def engine_for(name: str, scope: str):
    """This process's engine ``name`` for the campaign ``scope`` (a token per campaign: a worker
    process that flies another campaign, a Ray worker, gets a fresh engine)."""
    hit = _ENGINES.get(name)
    if hit is None or hit[0] != scope:
        hit = _ENGINES[name] = (scope, get_engine(name))
    return hit[1]


def run_scoped(engine: str, job: TrialJob, metrics: tuple[str, ...], scope: str) -> dict:
    """A pool task: :func:`run_job` on this worker's engine of the campaign ``scope``."""
    return run_job(engine_for(engine, scope), job, metrics)


def worker_setup() -> None:
    """What a process that flies runs sets once (a pool worker, a Ray worker; the serial loop the
    same for its duration): every OpenBLAS on one thread.

    A run calls BLAS a few times while it builds its vehicle (``scipy.linalg.expm`` of the plants,
    the Dryden filters' Lyapunov solve); OpenBLAS then keeps its helper threads spinning (about
    0.1 s) waiting for the next call, which never comes: measured, 80 ms of CPU per 250 ms run
    (process CPU 330 ms against 248 ms with one thread, the same metrics). One worker does not
    notice on an idle core; two workers on two cores share them with two spinning threads
    (the pool's 1.6 x instead of 2 x; Ray's workers, started with ``OMP_NUM_THREADS=1``, did not
    spin). The runs' numbers are those of any thread count (3 x 3 products: nothing is split).
    """
    global _SET_UP
    if _SET_UP:
        return
    from offboard.ident.blas import set_single_thread

    _load_blas()
    set_single_thread()
    _SET_UP = True


def _worker_init(campaign_pid: int | None = None) -> None:
    """A pool worker leaves the parent's session (``setsid``), as Ray's workers run outside it.

    Linux's autogroup scheduling (``kernel.sched_autogroup_enabled``, on by default on desktop
    and many server kernels) shares the CPU between sessions, not processes: on a busy machine
    the workers of one session together get one session's share, so a second worker adds
    nothing (measured: 2 workers 0.90 x 1 under load 13, Ray's workers, in their own sessions,
    1.8 x). In its own session each worker gets its own share; on an idle machine nothing
    changes. The parent ends them (the executor's shutdown); a terminal's Ctrl-C reaches the
    parent only, which stops the pool. A parent killed outright (SIGTERM, SIGKILL) cannot: its
    workers (children of the fork server, which stays while they live) would wait on their call
    queue for ever (seen: an idle fork server and two workers left after a SIGTERM), so each
    worker watches ``campaign_pid`` (:func:`_exit_with`) and leaves within a second of it.

    Then :func:`worker_setup` (one BLAS thread).
    """
    try:
        os.setsid()
    except (AttributeError, OSError):  # not POSIX, or already a session leader
        pass
    if campaign_pid is not None:
        _exit_with(campaign_pid)
    worker_setup()


def _exit_with(pid: int, every_s: float = 1.0) -> None:
    """A daemon thread of this worker that ends the process (``os._exit``) once ``pid`` is gone."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(every_s)
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                os._exit(1)
            except OSError:  # alive, not ours to signal
                pass

    threading.Thread(target=watch, name="campaign-parent-watch", daemon=True).start()


def _pool_context():
    """``forkserver`` with the engines preloaded where there is one (POSIX), else ``spawn``.

    A spawned worker imports numpy, scipy, python-control and the flight stack again (seconds
    on a loaded machine, per worker); the fork server imports them once and forks each worker
    from that clean, single-threaded process (no inherited sockets, threads or handlers).
    """
    import multiprocessing as mp

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["offboard.campaign.runner", "offboard.campaign.inproc",
                                    "offboard.flight.config", "scipy.linalg"])
        return ctx
    return mp.get_context("spawn")


def run_chunk(engine: str, jobs: list[TrialJob], metrics: tuple[str, ...], scope: str) -> list[dict]:
    """A Ray task: :func:`worker_setup` (once per worker process), then :func:`run_job` of each
    job in turn on this worker's engine of the campaign ``scope``; their records."""
    worker_setup()
    eng = engine_for(engine, scope)
    return [run_job(eng, job, metrics) for job in jobs]


def ray_chunk_size(runs: int, cpus: int) -> int:
    """Runs per Ray task: up to 8 (a task's overhead, about a millisecond of the driver's, Ray's
    and the worker's CPU, shared by 8 runs of 0.25 s), so few that every CPU still gets at least 4
    tasks (the last wave, which leaves CPUs idle, is then a quarter of a CPU's share or less)."""
    return max(1, min(8, runs // (4 * max(1, cpus))))


def _execute_ray(engine: str, jobs, metrics, address: str, workers: int, on_record) -> None:
    import ray

    if not ray.is_initialized():
        if address == "auto":
            # a local Ray on this machine, ``workers`` CPUs (Ray 2.x has no in-process local_mode)
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    cpus = int(ray.cluster_resources().get("CPU", workers) or workers)
    size = ray_chunk_size(len(jobs), cpus)
    remote = ray.remote(num_cpus=1)(run_chunk)
    metrics_ref = ray.put(tuple(metrics))  # once, not with every task
    scope = uuid.uuid4().hex
    chunks = {remote.remote(engine, jobs[k:k + size], metrics_ref, scope): jobs[k:k + size]
              for k in range(0, len(jobs), size)}
    refs = list(chunks)
    while refs:
        done, refs = ray.wait(refs, num_returns=1)
        for r in done:
            try:
                recs = ray.get(r)
            except Exception as exc:  # its worker died, past Ray's retries (run_job itself never raises)
                recs = [{"trial": job.trial, "gains": job.gains, "sim_seed": job.sim_seed, "status": "crash",
                         "metrics": {m: None for m in metrics},
                         "error": f"Ray task failed: {type(exc).__name__}: {' '.join(str(exc).split())[:300]}",
                         "wall_s": None} for job in chunks[r]]
            for rec in recs:
                on_record(rec)


def run_campaign(campaign: Campaign, out: str | Path, *, engine: str | None = None, workers: int | None = None,
                 ray: str | None = None, resume: bool = False, trials: int | None = None,
                 progress_stream=None, record_hook: Callable[[dict], None] | None = None) -> list[dict]:
    """Fly a campaign into ``out``; returns every record (recorded before and now), sorted.

    ``record_hook(record)``, when given, is called in this process as each run's record is
    written (the benchmark times the completions with it).

    Raises
    ------
    CampaignError
        A dispersion the engine cannot fly; ``out`` holds another campaign (resume) or already a
        campaign without ``resume``.
    """
    engine = engine or campaign.engine
    check_engine(campaign, engine)
    n = campaign.trials if trials is None else int(trials)
    out = Path(out)
    meta_path, rec_path = out / "meta.json", out / "trials.jsonl"
    meta = {"campaign": campaign.path, "digest": campaign.digest, "engine": engine, "trials": n, "elapsed_s": 0.0}
    t_start = time.perf_counter()
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        meta["elapsed_s"] = float(old.get("elapsed_s", 0.0))
        if not resume:
            raise CampaignError(campaign.path, "--out", f"{out} already holds a campaign: --resume to go on, or "
                                                        "another folder")
        if old.get("digest") != campaign.digest:
            raise CampaignError(campaign.path, "--resume", f"{out} holds another campaign (or this file changed: "
                                                           f"digest {old.get('digest')} != {campaign.digest})")
    out.mkdir(parents=True, exist_ok=True)
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    done = {(r["trial"], r["gains"]): r for r in read_records(rec_path) if r.get("trial", n) < n}
    todo = [pair for pair in make_jobs(campaign, range(n)) if (pair[1]["trial"], pair[1]["gains"]) not in done]
    prog = Progress(n * len(campaign.gains), done=len(done), stream=progress_stream)
    records = list(done.values())
    info = {(i["trial"], i["gains"]): i for _, i in todo}
    torn = rec_path.is_file() and rec_path.stat().st_size > 0 and not rec_path.read_bytes().endswith(b"\n")
    with open(rec_path, "a") as fh:
        if torn:  # a line cut by a kill: end it, or the next record would be glued to it and lost
            fh.write("\n")
        synced = [time.perf_counter()]

        def on_record(rec: dict) -> None:
            rec = dict(rec)
            rec.setdefault("dispersions", info[(rec["trial"], rec["gains"])]["dispersions"])
            fh.write(json.dumps(rec, sort_keys=True) + "\n")
            fh.flush()  # in the OS: a killed campaign loses none
            now = time.perf_counter()
            if now - synced[0] >= FSYNC_EVERY_S:  # on the disk: a machine crash loses this last second
                os.fsync(fh.fileno())
                synced[0] = now
            records.append(rec)
            prog.update(rec)
            if record_hook is not None:
                record_hook(rec)

        for job, i in todo:
            if job is None:
                on_record({"trial": i["trial"], "gains": i["gains"], "sim_seed": i["sim_seed"], "status": "invalid",
                           "metrics": {m: None for m in campaign.metrics}, "error": i["error"], "wall_s": 0.0})
        jobs = [job for job, _ in todo if job is not None]
        try:
            _execute(engine, jobs, campaign.metrics, (os.cpu_count() or 1) if workers is None else workers, ray,
                     on_record)
        finally:
            fh.flush()
            os.fsync(fh.fileno())
    # wall time spent flying this campaign, over every invocation (resumed ones add theirs)
    meta["elapsed_s"] += time.perf_counter() - t_start
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    return sorted(records, key=lambda r: (r["trial"], r["gains"]))
