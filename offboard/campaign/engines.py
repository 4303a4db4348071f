"""The engines that fly one campaign run: ``inproc`` (one process) and ``mavlink`` (the real stack).

Both take a :class:`~offboard.campaign.trial.TrialJob` and return the metrics dict that
``offboard fly`` writes as ``summary.json`` (:mod:`offboard.flight.metrics`), so a campaign's
numbers do not depend on the engine but through the engine's fidelity:

* :class:`MavlinkEngine`: the dispersed airframe is written to the run's folder
  (``airframe.toml``) beside a flight file (``flight.toml``: the campaign's flight with its
  relative paths made absolute, its airframe the NOMINAL one), then ``python -m offboard fly
  flight.toml --mock --lockstep --seed S [--gains G] --mock-airframe airframe.toml
  [--mock-initial-pose N,E,YAW[,ROLL,PITCH]] [--mock-setpoint-link L,J,P] [--mock-param SIM_SAT=s] --logs
  DIR`` runs as a process (the mock FCU as its child simulating the dispersed airframe, the
  wind and the turbulence in its ``[wind]``, the noise by ``mock.noise``, the setpoint link in
  vehicle time; the controller flies the nominal airframe), and the run folder's
  ``summary.json`` is read back. With ``keep`` (``offboard campaign --replay I``) the
  folder stays.
* :class:`InprocEngine`: :func:`offboard.campaign.inproc.fly_inproc` (the same FlightController,
  PX4 autopilot model and Multirotor in one process, no sockets, no asyncio) with the dispersed
  :class:`~offboard.vehicles.airframe.Airframe` object as the vehicle, the flight's airframe as
  the controller's model, the same parameters, initial pose and setpoint link.

So on both engines the controller knows only the nominal airframe (its mass, ``T_max``,
saturation, drag and model), as a real controller flying a vehicle it was not tuned on; every
dispersion reaches the vehicle only.

An engine raises :class:`TrialTimeout` when a run exceeds its wall-clock limit and any other
exception when it crashes; :func:`offboard.campaign.runner.run_job` records either as such.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Protocol, runtime_checkable

from offboard.campaign.trial import TrialJob

__all__ = ["Engine", "MavlinkEngine", "InprocEngine", "TrialTimeout", "TrialCrash", "get_engine", "ENGINE_SUPPORTS"]

#: Dispersions each engine can fly (the others are refused when the campaign is loaded).
_AIRFRAME_DISPERSIONS = frozenset({"plant_gain", "plant_pole", "delay", "mass", "inertia", "rotor_tau", "T_max",
                                   "saturation", "wind_speed", "wind_direction_deg", "sensor_noise",
                                   "initial_yaw_deg", "initial_position", "link_latency", "link_jitter",
                                   "link_loss", "initial_roll_deg", "initial_pitch_deg"})
ENGINE_SUPPORTS = {"mavlink": _AIRFRAME_DISPERSIONS, "inproc": _AIRFRAME_DISPERSIONS}


class TrialTimeout(Exception):
    """The run exceeded its wall-clock limit."""


class TrialCrash(Exception):
    """The run ended without metrics (a process exit, an exception); the message says how."""


@runtime_checkable
class Engine(Protocol):
    """What the campaign runner needs of an engine."""

    name: str
    supports: frozenset

    def run(self, job: TrialJob) -> dict:
        """Fly the job; the ``summary.json`` metrics dict. Raises TrialTimeout / any exception."""
        ...


def _abs_paths(data: dict, base: Path) -> None:
    """Make the flight file's relative file paths absolute (it is rewritten in another folder)."""
    for table, key in (("control", "gains"), ("link", "signing_key")):
        t = data.get(table)
        if isinstance(t, dict) and isinstance(t.get(key), str) and not Path(t[key]).is_absolute():
            t[key] = str((base / t[key]).resolve())
    csv = data.get("trajectory", {}).get("csv") if isinstance(data.get("trajectory"), dict) else None
    if isinstance(csv, dict) and isinstance(csv.get("file"), str) and not Path(csv["file"]).is_absolute():
        csv["file"] = str((base / csv["file"]).resolve())


def write_trial_files(job: TrialJob, folder: Path) -> tuple[Path, Path]:
    """Write ``airframe.toml`` (the vehicle) and ``flight.toml`` (the flight, its airframe the
    nominal one, as a resolved path or packaged name) of the job into ``folder``; their paths."""
    from offboard.files.userfile import read_toml
    from offboard.flight.config import load_flight, to_toml

    folder.mkdir(parents=True, exist_ok=True)
    af_path = folder / "airframe.toml"
    af_path.write_text("# dispersed airframe of a campaign trial (offboard/campaign/trial.py)\n"
                       + to_toml(job.airframe))
    data = read_toml(job.flight, "flight")
    _abs_paths(data, Path(job.flight).resolve().parent)
    data.setdefault("flight", {})["airframe"] = load_flight(job.flight).flight.airframe  # resolved, or "antx"
    if job.noise:
        data.setdefault("mock", {})["noise"] = True
    fl_path = folder / "flight.toml"
    fl_path.write_text(f"# {job.flight} for campaign trial {job.trial} (gains {job.gains}); the vehicle: "
                       f"airframe.toml (--mock-airframe)\n" + to_toml(data))
    return af_path, fl_path


class MavlinkEngine:
    """The real stack: ``offboard fly --mock --lockstep`` as a process per run (see the module doc)."""

    name = "mavlink"
    supports = ENGINE_SUPPORTS["mavlink"]

    def command(self, job: TrialJob, flight: Path, logs: Path) -> list[str]:
        """The ``offboard fly`` command line of a run."""
        argv = [sys.executable, "-m", "offboard", "fly", str(flight), "--mock", "--lockstep", "--seed",
                str(job.sim_seed), "--logs", str(logs)]
        if job.gains_file:
            argv += ["--gains", job.gains_file]
        argv += ["--mock-airframe", str(flight.parent / "airframe.toml")]
        if job.initial_pose is not None:
            # one token: a pose starting with "-" would read as an option
            argv.append("--mock-initial-pose=" + ",".join(repr(float(x)) for x in job.initial_pose))
        if job.setpoint_link is not None:
            argv.append("--mock-setpoint-link=" + ",".join(repr(float(x)) for x in job.setpoint_link))
        for name, value in sorted((job.vehicle_params or {}).items()):
            argv += ["--mock-param", f"{name}={float(value)!r}"]
        return argv

    def run(self, job: TrialJob) -> dict:
        tmp = None
        if job.workdir:
            folder = Path(job.workdir)
        else:
            tmp = folder = Path(tempfile.mkdtemp(prefix="offboard-campaign-"))
        try:
            _, flight = write_trial_files(job, folder)
            logs = folder / "logs"
            argv = self.command(job, flight, logs)
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, start_new_session=True)
            try:
                out, err = proc.communicate(timeout=job.timeout_s)
            except subprocess.TimeoutExpired:
                # its own session: the flight and its mock FCU go together
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except OSError:
                    pass
                proc.communicate()
                raise TrialTimeout(f"offboard fly did not end within {job.timeout_s:g} s") from None
            (folder / "fly.out").write_text(out + err)
            lines = [ln for ln in out.splitlines() if ln.strip()]
            run_dir = Path(lines[-1].strip()) if lines else None
            if run_dir is None or not (run_dir / "summary.json").is_file():
                tail = " ".join((err or out).strip().splitlines()[-3:])
                raise TrialCrash(f"offboard fly exited with code {proc.returncode} without a summary: {tail}")
            summary = json.loads((run_dir / "summary.json").read_text())
            summary["_exit_code"] = proc.returncode
            if job.keep:
                summary["_run_dir"] = str(run_dir)
            return summary
        finally:
            if tmp is not None and not job.keep:
                shutil.rmtree(tmp, ignore_errors=True)


class _AlarmFired(BaseException):
    """Raised by the SIGALRM handler: a BaseException, so that the flight's own ``except
    Exception`` (a failed control step ends the flight as aborted) does not take it for one;
    :class:`_Alarm` turns it into :class:`TrialTimeout` when it leaves the run."""


class _Alarm:
    """SIGALRM-based wall-clock limit for a run in this process's main thread (POSIX)."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.active = hasattr(signal, "setitimer") and _in_main_thread()

    def _fire(self, signum, frame):
        raise _AlarmFired()

    def __enter__(self):
        if self.active:
            self.old = signal.signal(signal.SIGALRM, self._fire)
            signal.setitimer(signal.ITIMER_REAL, self.seconds)
        return self

    def __exit__(self, exc_type, exc, tb):
        if self.active:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, self.old)
        if exc_type is _AlarmFired:
            raise TrialTimeout(f"the run did not end within {self.seconds:g} s") from None
        return False


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


class InprocEngine:
    """:func:`offboard.campaign.inproc.fly_inproc` with the dispersed airframe (see the module doc).

    An engine reads each flight file (with its gains file and airframe) once: the runs of a
    campaign differ in the seed only (``mock.seed``, set on the loaded flight:
    :meth:`flight_config`), so one engine flies one campaign (the runner makes one per campaign
    and process: the serial loop, each pool worker, each Ray worker per campaign), a file
    changed meanwhile is read by the next campaign.
    """

    name = "inproc"
    supports = ENGINE_SUPPORTS["inproc"]

    def __init__(self) -> None:
        self._flights: dict = {}

    def flight_config(self, job: TrialJob):
        """``load_flight(job.flight, {"seed": job.sim_seed, "lockstep": True, "gains": ..., "mock.noise": ...})``,
        the file read and validated at the first run of a (flight, gains, noise) only (3 ms of a 250 ms
        run); an equal :class:`~offboard.flight.config.FlightConfig` with the same ``overrides``."""
        import dataclasses

        from offboard.flight.config import load_flight

        key = (job.flight, job.gains_file, bool(job.noise))
        base = self._flights.get(key)
        if base is None:
            overrides: dict = {"seed": 1, "lockstep": True}  # the seed is the run's: set below
            if job.gains_file:
                overrides["gains"] = job.gains_file
            if job.noise:
                overrides["mock.noise"] = True
            base = self._flights[key] = load_flight(job.flight, overrides)
        applied = dict(base.overrides)
        applied["mock.seed"] = job.sim_seed
        return dataclasses.replace(base, mock=dataclasses.replace(base.mock, seed=job.sim_seed), overrides=applied)

    def run(self, job: TrialJob) -> dict:
        from offboard.campaign.inproc import fly_inproc
        from offboard.vehicles.airframe import airframe_from_dict

        af = airframe_from_dict(job.airframe, source=f"campaign trial {job.trial}")
        cfg = self.flight_config(job)
        opts = {"params": dict(job.vehicle_params)} if job.vehicle_params else None
        with _Alarm(job.timeout_s):
            return fly_inproc(cfg, airframe=af, seed=job.sim_seed, mock_options=opts, initial_pose=job.initial_pose,
                              setpoint_link=job.setpoint_link)


_ENGINES = {"mavlink": MavlinkEngine, "inproc": InprocEngine}


def get_engine(name: str) -> Engine:
    """A fresh engine by name (``"inproc"`` or ``"mavlink"``)."""
    return _ENGINES[name]()

