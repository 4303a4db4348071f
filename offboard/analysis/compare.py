"""Fly flight files on the mock FCU under several settings and put their metrics side by side.

The orchestration behind ``offboard compare`` (and the runs of ``offboard report``):

1. :func:`product` expands flights x laws x feedforward x saturation x integrator x gains into
   :class:`RunSpec` s (in that nesting order, so the result does not depend on timing);
2. :func:`prepare` validates each one (:func:`offboard.flight.config.flight_from_dict`, so a
   bad value stops everything before anything flies) and builds its ``offboard fly FLIGHT
   --mock --lockstep`` command; settings that ``fly`` has no option for (``--set KEY=VALUE``
   edits, and ``mock.integrator`` while :data:`offboard.flight.config.OVERRIDES` lacks
   ``integrator``) go into a copy of the flight file, ``OUT/flights/<id>.toml``, written by
   :meth:`FlightConfig.to_toml` (relative airframe / gains paths resolved);
   Each run is ``python -m offboard fly ...``: ``offboard fly`` itself, whose ``--mock --lockstep``
   starts the mock with ``--lockstep-timeout`` :data:`LOCKSTEP_TIMEOUT` (the mock's default, 0.02 s
   of wall time, is exceeded on a loaded machine: the mock then runs ahead of the client, which
   aborts on stale telemetry). With the pymavlink transport (the
   shipped flights') a lockstep run repeats bit for bit, whatever else the machine runs
   (README, Known limits); with ``link.transport = "mavsdk"`` it does not (MAVSDK calls back
   on its own thread and resends setpoints on its own timer);
3. :func:`run_tasks` runs the commands as subprocesses, up to ``jobs`` at a time, with a
   progress display on stderr (one line per finished run and, on a terminal, a live counter);
4. :func:`collect` reads each run folder (the last line ``fly`` prints) and its
   ``summary.json`` (the metrics of the EXPERIMENT phase: Eqs. (6.2), (6.6), (6.7) and the
   rotor saturation, :func:`offboard.flight.metrics.summarize`);
5. after all runs, :func:`table_markdown` / :func:`table_text`, :func:`write_outputs`
   (``compare.md``, ``compare.json``) and :func:`plot_overlays` (one figure per kind and
   flight, one curve per combination, like the thesis's Figures 6.17-6.48 and 6.52-6.61).

Nothing is plotted while flights run. No metric is computed here: every number comes from a
run's ``summary.json``.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from collections import deque
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from offboard.files.userfile import load_toml

__all__ = [
    "CompareError",
    "METRICS",
    "FIGURE_KINDS",
    "INTEGRATORS",
    "RunSpec",
    "FlyTask",
    "Task",
    "TaskResult",
    "RunResult",
    "Progress",
    "fly_supports",
    "parse_list",
    "parse_bool_list",
    "parse_set",
    "set_key",
    "product",
    "prepare",
    "run_tasks",
    "collect",
    "fly_all",
    "metric_text",
    "table_markdown",
    "table_text",
    "write_outputs",
    "plot_overlays",
    "display_path",
    "utc_stamp",
    "LOCKSTEP_TIMEOUT",
]

#: (summary.json key, column title, printf format) of the comparison table.
METRICS: tuple[tuple[str, str, str], ...] = (
    ("yaw_overshoot_pct", "yaw overshoot %", "%.2f"),        # Eq. (6.6), Table 6.7
    ("max_abs_x_cm", "max |x| cm", "%.2f"),                  # Eq. (6.7), Table 6.8
    ("pos_err_mean_cm", "mean |e| cm", "%.2f"),              # Eq. (6.2), Table 6.5
    ("pos_err_rms_cm", "RMS |e| cm", "%.2f"),                # Eq. (6.2), Table 6.6
    ("rotor_saturation_time_s", "sat. time s", "%.3f"),      # Figures 6.33-6.48, 6.58, 6.61
    ("max_rotors_saturated", "max rotors sat.", "%d"),
)

#: Figures :func:`plot_overlays` can draw.
FIGURE_KINDS = ("attitude", "attitude_error", "trajectory", "position_error", "rotors")

#: Values of ``mock.integrator``.
INTEGRATORS = ("antx", "px4")

#: Wall seconds a lockstep barrier of the mock waits for the client's answer before it steps
#: anyway (``python -m mock_fcu --lockstep-timeout``); >= 0.25 s keeps runs deterministic on a
#: loaded 2-core machine. The value ``offboard fly --mock --lockstep`` passes
#: (``offboard.commands.fly.MockFCU.command``: this library does not import the command;
#: tests/test_compare.py checks a run's mock command line against it).
LOCKSTEP_TIMEOUT = 0.25

_DIMENSIONS = ("law", "feedforward", "saturation", "integrator", "gains")


class CompareError(ValueError):
    """A user error (bad option value, refused flight file): one line, no traceback."""


# ----------------------------------------------------------------------------- helpers
def fly_supports(option: str) -> bool:
    """Whether ``offboard fly`` has the override ``option`` (a name of ``OVERRIDES``)."""
    from offboard.flight.config import OVERRIDES

    return option in OVERRIDES


def display_path(path: str | Path, root: str | Path | None = None) -> str:
    """``path`` relative to ``root`` (default: the current folder) when inside it, else absolute."""
    p = Path(path).absolute()
    base = Path(root if root is not None else os.getcwd()).absolute()
    try:
        return str(p.relative_to(base))
    except ValueError:
        return str(p)


def utc_stamp() -> str:
    """The current UTC time as ``yyyymmddTHHMMSSZ`` (folder names)."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9.]+", "-", text).strip("-")
    return s or "run"


def parse_list(text: str | None, name: str, cast: Callable[[str], Any] = str,
               choices: Sequence[str] | None = None) -> list[Any] | None:
    """``"a,b"`` -> ``[cast("a"), cast("b")]``; None stays None (option not given).

    Raises
    ------
    CompareError
        An empty item, a value ``cast`` refuses, a value outside ``choices``.
    """
    if text is None:
        return None
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(not s for s in items):
        raise CompareError(f"{name}: expected a comma-separated list, got {text!r}")
    out = []
    for s in items:
        if choices is not None and s not in choices:
            raise CompareError(f"{name}: unknown value {s!r} (expected one of: {', '.join(choices)})")
        try:
            out.append(cast(s))
        except (TypeError, ValueError):
            raise CompareError(f"{name}: not a valid value: {s!r}") from None
    return list(dict.fromkeys(out))


_BOOL = {"on": True, "true": True, "yes": True, "1": True, "off": False, "false": False, "no": False, "0": False}


def parse_bool_list(text: str | None, name: str) -> list[bool] | None:
    """``"on,off"`` -> ``[True, False]`` (also true/false, yes/no, 1/0)."""
    if text is None:
        return None
    vals = parse_list(text, name)
    out = []
    for v in vals:
        if v.lower() not in _BOOL:
            raise CompareError(f"{name}: expected on or off, got {v!r}")
        out.append(_BOOL[v.lower()])
    return list(dict.fromkeys(out))


def parse_set(text: str) -> tuple[str, Any]:
    """``"KEY=VALUE"`` -> ``(KEY, value)``; VALUE is read as a TOML value (``4.0``, ``true``,
    ``[1, 2, 3]``, ``"px4"``), or taken as a string when it is not one (``px4``)."""
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or not key or not value:
        raise CompareError(f"--set: expected KEY=VALUE, got {text!r}")
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*(\[\d+\])?(\.[A-Za-z_][A-Za-z0-9_]*(\[\d+\])?)*", key):
        raise CompareError(f"--set: not a flight-file key: {key!r} (e.g. flight.duration, trajectory.steps[0].yaw_deg)")
    try:
        v = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        v = value
    return key, v


def set_key(data: dict, key: str, value: Any) -> None:
    """Set a dotted key (``a.b[0].c``) in a parsed TOML document, creating missing tables.

    Raises
    ------
    CompareError
        An index into something that is not an array of tables, or out of its range.
    """
    parts = key.split(".")
    node: Any = data
    for n, part in enumerate(parts):
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?", part)
        name, idx = m.group(1), m.group(2)
        last = n == len(parts) - 1
        if idx is None:
            if last:
                node[name] = value
                return
            nxt = node.setdefault(name, {})
            if not isinstance(nxt, dict):
                raise CompareError(f"--set {key}: {name!r} is not a table")
            node = nxt
        else:
            arr = node.get(name)
            i = int(idx)
            if not isinstance(arr, list) or not 0 <= i < len(arr):
                size = len(arr) if isinstance(arr, list) else 0
                raise CompareError(f"--set {key}: {name}[{i}] does not exist (the file has {size})")
            if last:
                arr[i] = value
                return
            node = arr[i]


# ----------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class RunSpec:
    """One flight to fly.

    Attributes
    ----------
    key : str
        Unique id (folder names, tables, ``compare.json``): letters, digits, ``.``, ``-``, ``_``.
    flight : Path
        The flight file.
    label : str
        Legend / table label of the combination (the settings that vary).
    law, feedforward, saturation, gains :
        ``offboard fly`` overrides (``--law``, ``--feedforward``, ``--saturation``, ``--gains``);
        None keeps the file's value.
    integrator : str or None
        ``mock.integrator`` (``antx`` | ``px4``); None keeps the file's value.
    sets : tuple of (key, value)
        Flight-file edits applied to a copy of the file (``--set KEY=VALUE``).
    group : str
        Figures are drawn per group (default: the flight file's stem).
    """

    key: str
    flight: Path
    label: str = ""
    law: str | None = None
    feedforward: bool | None = None
    saturation: float | None = None
    integrator: str | None = None
    gains: str | None = None
    sets: tuple[tuple[str, Any], ...] = ()
    group: str = ""

    def overrides(self) -> dict[str, Any]:
        """The ``load_flight`` overrides of the fly options (no None values)."""
        out = {"law": self.law, "feedforward": self.feedforward, "saturation": self.saturation,
               "gains": self.gains}
        return {k: v for k, v in out.items() if v is not None}


def _dim_label(name: str, value: Any) -> str:
    if name == "feedforward":
        return "ff on" if value else "ff off"
    if name == "saturation":
        return f"sat {value:g}"
    if name == "gains":
        return "file gains" if value is None else Path(value).stem
    return str(value)


def product(flights: Sequence[str | Path], *, law: Sequence[str] | None = None,
            feedforward: Sequence[bool] | None = None, saturation: Sequence[float] | None = None,
            integrator: Sequence[str] | None = None, gains: Sequence[str | None] | None = None,
            sets: Iterable[tuple[str, Any]] = ()) -> list[RunSpec]:
    """The cartesian product flights x law x feedforward x saturation x integrator x gains.

    A dimension left at None keeps each file's value. The label of a combination names the
    dimensions with more than one value (all given ones when none varies); a ``gains`` entry
    None stands for the file's own gains.
    """
    dims = {"law": law, "feedforward": feedforward, "saturation": saturation,
            "integrator": integrator, "gains": gains}
    values = {k: (list(v) if v else [None]) for k, v in dims.items()}
    varied = [k for k in _DIMENSIONS if len(values[k]) > 1] or [k for k in _DIMENSIONS if dims[k]]
    sets = tuple(sets)
    specs: list[RunSpec] = []
    flights = [Path(f) for f in flights]
    n = 0
    for f in flights:
        for combo in itertools.product(*(values[k] for k in _DIMENSIONS)):
            c = dict(zip(_DIMENSIONS, combo))
            label = ", ".join(_dim_label(k, c[k]) for k in varied) or "as the file"
            n += 1
            specs.append(RunSpec(key=f"{n:02d}-{_slug(f.stem)}-{_slug(label)}"[:80], flight=f, label=label,
                                 law=c["law"], feedforward=c["feedforward"], saturation=c["saturation"],
                                 integrator=c["integrator"], gains=c["gains"], sets=sets, group=f.stem))
    return specs


@dataclass
class FlyTask:
    """A prepared flight: its command line and what it will fly.

    Attributes
    ----------
    spec : RunSpec
    argv : list of str
        ``python -m offboard fly FILE --mock --lockstep --logs DIR [overrides]``.
    flight_file : Path
        The file flown (the original, or the copy with the edits).
    logs : Path
        The ``--logs`` folder (one per run, so parallel runs never share a folder).
    settings : dict
        The resolved values: law, feedforward, saturation, integrator, setpoint_mode,
        omega_n, gains (path or None), duration.
    """

    spec: RunSpec
    argv: list[str]
    flight_file: Path
    logs: Path
    settings: dict


def prepare(spec: RunSpec, out: str | Path) -> FlyTask:
    """Validate ``spec`` and build its ``offboard fly`` command (see the module docstring).

    Parameters
    ----------
    spec : RunSpec
    out : path
        The comparison folder: the copy goes to ``out/flights/<key>.toml``, the run to
        ``out/runs/<key>/<flight>-<UTC time>/``.

    Raises
    ------
    CompareError
        The flight file, an override or an edit is refused (``FILE: KEY: REASON``).
    """
    from offboard.flight.config import FlightFileError, flight_from_dict

    out = Path(out)
    src = Path(spec.flight)
    if spec.integrator is not None and spec.integrator not in INTEGRATORS:
        raise CompareError(f"--integrator: unknown value {spec.integrator!r} "
                           f"(expected one of: {', '.join(INTEGRATORS)})")
    # the one loader of the flight files (a regular file of at most 1 MiB, UTF-8, TOML at most 32 deep)
    data = load_toml(src, "flight", lambda f, key, reason: CompareError(f"{f}: {key}: {' '.join(reason.split())}"),
                     key="file", not_found="no such flight file")
    edits = list(spec.sets)
    integrator_flag = spec.integrator is not None and fly_supports("integrator")
    if spec.integrator is not None and not integrator_flag:
        edits.append(("mock.integrator", spec.integrator))
    for k, v in edits:
        set_key(data, k, v)
    overrides = spec.overrides()
    if integrator_flag:
        overrides["integrator"] = spec.integrator
    try:
        cfg = flight_from_dict(data, source=str(src), base_dir=src.parent, overrides=overrides)
        flown_cfg = flight_from_dict(data, source=str(src), base_dir=src.parent) if edits else None
    except FlightFileError as exc:
        raise CompareError(" ".join(str(exc).split())) from None
    if edits:
        copy = out / "flights" / f"{spec.key}.toml"
        copy.parent.mkdir(parents=True, exist_ok=True)
        header = f"# {src} with " + ", ".join(f"{k} = {v!r}" for k, v in edits) + " (offboard compare)\n"
        copy.write_text(header + flown_cfg.to_toml(), encoding="utf-8")
        flight_file = copy
    else:
        flight_file = src
    logs = out / "runs" / spec.key
    argv = [sys.executable, "-m", "offboard", "fly", str(flight_file), "--mock", "--lockstep",
            "--logs", str(logs)]
    if spec.law is not None:
        argv += ["--law", spec.law]
    if spec.feedforward is not None:
        argv.append("--feedforward" if spec.feedforward else "--no-feedforward")
    if spec.saturation is not None:
        argv += ["--saturation", repr(float(spec.saturation))]
    if spec.gains is not None:
        argv += ["--gains", str(Path(spec.gains).absolute())]
    if integrator_flag:
        argv += ["--integrator", spec.integrator]
    c = cfg.control
    settings = {
        "law": c.law, "feedforward": bool(c.feedforward), "saturation": float(cfg.mock.saturation),
        "integrator": cfg.mock.integrator, "setpoint_mode": c.setpoint_mode,
        "omega_n": float(c.command_filter.omega_n), "gains": cfg.gains_path and str(cfg.gains_path),
        "duration": float(cfg.flight.duration), "sets": {k: v for k, v in spec.sets},
    }
    return FlyTask(spec=spec, argv=argv, flight_file=flight_file, logs=logs, settings=settings)


# ----------------------------------------------------------------------------- processes
@dataclass
class Task:
    """A command to run as a subprocess (stdout and stderr to files)."""

    name: str
    argv: list[str]
    stdout: Path
    stderr: Path
    cwd: str | None = None


@dataclass
class TaskResult:
    """How a :class:`Task` ended."""

    task: Task
    returncode: int
    wall_s: float

    def stdout_text(self) -> str:
        try:
            return self.task.stdout.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def stderr_text(self) -> str:
        try:
            return self.task.stderr.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def last_line(self) -> str:
        lines = [ln for ln in self.stdout_text().splitlines() if ln.strip()]
        return lines[-1].strip() if lines else ""


class Progress:
    """Progress on a stream (stderr): one line per finished task, and a live counter on a terminal.

    Parameters
    ----------
    total : int
        Number of tasks.
    stream : file, optional
        Default ``sys.stderr``.
    live : bool, optional
        Redraw a counter line in place (default: when ``stream`` is a terminal).
    enabled : bool
        False prints nothing.
    """

    def __init__(self, total: int, stream=None, live: bool | None = None, enabled: bool = True):
        self.total = int(total)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.live = (self.stream.isatty() if hasattr(self.stream, "isatty") else False) if live is None else live
        self.t0 = time.monotonic()
        self.done = 0
        self.failed = 0
        self.running = 0
        self._last_draw = 0.0
        self._drawn = False

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self._drawn = False

    def line(self, text: str, ok: bool = True) -> None:
        """Print one line for a finished task (``[ n/N] text``) and count it."""
        self.done += 1
        self.failed += 0 if ok else 1
        if not self.enabled:
            return
        self._clear()
        w = len(str(self.total))
        self.stream.write(f"[{self.done:{w}d}/{self.total}] {text}\n")
        self.stream.flush()
        self.tick(force=True)

    def tick(self, running: int | None = None, force: bool = False) -> None:
        """Redraw the live counter (at most 4 times a second unless ``force``)."""
        if running is not None:
            self.running = running
        if not (self.enabled and self.live):
            return
        now = time.monotonic()
        if not force and now - self._last_draw < 0.25:
            return
        self._last_draw = now
        fail = f", {self.failed} failed" if self.failed else ""
        self.stream.write(f"\r\x1b[K  {self.done}/{self.total} done, {self.running} running{fail}, "
                          f"{now - self.t0:.0f} s")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self.enabled:
            self._clear()
            self.stream.flush()


def run_tasks(tasks: Sequence[Task], jobs: int, on_done: Callable[[TaskResult], None] | None = None,
              progress: Progress | None = None, poll: float = 0.05) -> list[TaskResult]:
    """Run ``tasks`` as subprocesses, at most ``jobs`` at a time, in list order.

    Each child gets its own session; on KeyboardInterrupt (or SIGTERM of this process, which
    raises it) the running children get SIGTERM (``offboard fly`` then lands and stops its
    mock), are waited for up to 15 s and killed after that, and the interrupt propagates.

    Returns
    -------
    list of TaskResult
        In the order of ``tasks``.
    """
    jobs = max(1, int(jobs))
    pending = deque(range(len(tasks)))
    running: dict[int, tuple[subprocess.Popen, float]] = {}
    results: list[TaskResult | None] = [None] * len(tasks)
    prev_term = signal.getsignal(signal.SIGTERM)
    installed = False

    def on_term(signum, frame):
        raise KeyboardInterrupt

    try:
        try:
            signal.signal(signal.SIGTERM, on_term)
            installed = True
        except ValueError:  # not the main thread
            pass
        while pending or running:
            while pending and len(running) < jobs:
                i = pending.popleft()
                t = tasks[i]
                t.stdout.parent.mkdir(parents=True, exist_ok=True)
                t.stderr.parent.mkdir(parents=True, exist_ok=True)
                with open(t.stdout, "wb") as fo, open(t.stderr, "wb") as fe:
                    p = subprocess.Popen(t.argv, stdin=subprocess.DEVNULL, stdout=fo, stderr=fe, cwd=t.cwd,
                                         start_new_session=True)
                running[i] = (p, time.monotonic())
            for i in list(running):
                p, t0 = running[i]
                if p.poll() is not None:
                    del running[i]
                    res = TaskResult(tasks[i], p.returncode, time.monotonic() - t0)
                    results[i] = res
                    if on_done is not None:
                        on_done(res)
            if progress is not None:
                progress.tick(len(running))
            if running:
                time.sleep(poll)
    except KeyboardInterrupt:
        procs = [p for p, _ in running.values()]
        for p in procs:
            try:
                p.terminate()
            except ProcessLookupError:
                pass
        t_end = time.monotonic() + 15.0
        for p in procs:
            try:
                p.wait(max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        raise
    finally:
        if installed:
            signal.signal(signal.SIGTERM, prev_term)
        if progress is not None:
            progress.close()
    return [r for r in results if r is not None]


# ----------------------------------------------------------------------------- results
@dataclass
class RunResult:
    """One flown run.

    Attributes
    ----------
    spec : RunSpec
    task : FlyTask
    run_dir : Path or None
        The run folder (None when ``fly`` failed before logging anything).
    summary : dict or None
        ``run_dir/summary.json`` (None when missing).
    status : str
        ``summary["status"]`` (``completed``, ``aborted: ...``) or ``error: <fly's message>``.
    exit_code : int
    wall_s : float
    stderr : str
        ``fly``'s stderr (warnings, errors).
    """

    spec: RunSpec
    task: FlyTask
    run_dir: Path | None
    summary: dict | None
    status: str
    exit_code: int
    wall_s: float
    stderr: str = ""

    @property
    def ok(self) -> bool:
        return self.exit_code == 0 and self.summary is not None

    def metric(self, key: str):
        """``summary[key]`` (None when absent or the run has no summary)."""
        return None if self.summary is None else self.summary.get(key)

    def to_dict(self, root: str | Path | None = None) -> dict:
        return {
            "key": self.spec.key,
            "label": self.spec.label,
            "group": self.spec.group,
            "flight": display_path(self.spec.flight, root),
            "flight_flown": display_path(self.task.flight_file, root),
            "settings": self.task.settings,
            "argv": self.task.argv,
            "run_dir": None if self.run_dir is None else display_path(self.run_dir, root),
            "summary_file": None if self.run_dir is None else display_path(self.run_dir / "summary.json", root),
            "status": self.status,
            "exit_code": self.exit_code,
            "wall_s": round(self.wall_s, 3),
            "summary": self.summary,
            "stderr": self.stderr.strip().splitlines()[-5:],
        }


def collect(task: FlyTask, res: TaskResult) -> RunResult:
    """The :class:`RunResult` of a finished ``fly`` subprocess (its last stdout line is the run folder)."""
    err = res.stderr_text()
    last = res.last_line()
    run_dir = Path(last) if last and Path(last).is_dir() else None
    summary = None
    if run_dir is not None:
        try:
            summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            summary = None
    if summary is not None:
        status = str(summary.get("status", "completed"))
    else:
        msg = next((ln for ln in reversed(err.splitlines()) if ln.strip()), f"exit code {res.returncode}")
        status = "error: " + msg.removeprefix("offboard fly: error: ").strip()
    return RunResult(task.spec, task, run_dir, summary, status, res.returncode, res.wall_s, err)


def metric_text(value, fmt: str) -> str:
    """``fmt % value``; ``n/a`` for None / NaN."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    return fmt % value


def _describe(r: RunResult) -> str:
    parts = [f"{r.spec.group}: {r.spec.label}: {r.status}, {r.wall_s:.1f} s"]
    if r.summary is not None:
        m = []
        if r.metric("yaw_overshoot_pct") is not None:
            m.append(f"overshoot {metric_text(r.metric('yaw_overshoot_pct'), '%.1f')} %")
        m.append(f"max |x| {metric_text(r.metric('max_abs_x_cm'), '%.1f')} cm")
        m.append(f"RMS {metric_text(r.metric('pos_err_rms_cm'), '%.1f')} cm")
        parts.append("(" + ", ".join(m) + ")")
    return " ".join(parts)


def fly_all(tasks: Sequence[FlyTask], jobs: int | None = None, *, progress: bool = True,
            extra: Sequence[Task] = (), stream=None,
            on_extra: Callable[[TaskResult], str] | None = None) -> tuple[list[RunResult], list[TaskResult]]:
    """Fly prepared tasks (and run ``extra`` commands) in parallel.

    Parameters
    ----------
    tasks : sequence of FlyTask
    jobs : int, optional
        Parallel processes (default: the number of cores).
    progress : bool
        Show the progress on ``stream`` (default stderr).
    extra : sequence of Task
        Other commands run in the same pool, first (e.g. ``offboard sim``, ``offboard tune``).
    on_extra : callable, optional
        The progress line of a finished extra task.

    Returns
    -------
    (list of RunResult, list of TaskResult)
        The flights in the order of ``tasks``, the extra commands in theirs.
    """
    jobs = jobs or os.cpu_count() or 1
    all_tasks: list[Task] = list(extra)
    for ft in tasks:
        all_tasks.append(Task(name=ft.spec.key, argv=ft.argv, stdout=ft.logs.with_suffix(".out"),
                              stderr=ft.logs.with_suffix(".err")))
    prog = Progress(len(all_tasks), stream=stream, enabled=progress)
    n_extra = len(extra)
    index = {id(t): i for i, t in enumerate(all_tasks)}

    def done(res: TaskResult) -> None:
        i = index[id(res.task)]
        if i < n_extra:
            text = on_extra(res) if on_extra else f"{res.task.name}: exit {res.returncode}, {res.wall_s:.1f} s"
            prog.line(text, ok=res.returncode == 0)
        else:
            r = collect(tasks[i - n_extra], res)
            prog.line(_describe(r), ok=r.ok)

    results = run_tasks(all_tasks, jobs, on_done=done, progress=prog)
    extra_results = results[:n_extra]
    runs = [collect(ft, res) for ft, res in zip(tasks, results[n_extra:])]
    return runs, extra_results


# ----------------------------------------------------------------------------- tables
def _setting_columns(runs: Sequence[RunResult]) -> list[str]:
    """Settings that differ between runs of the same group (shown as table columns)."""
    cols = []
    for name in ("law", "feedforward", "saturation", "integrator", "gains", "setpoint_mode", "omega_n"):
        by_group: dict[str, set] = {}
        for r in runs:
            by_group.setdefault(r.spec.group, set()).add(json.dumps(r.task.settings.get(name)))
        if any(len(v) > 1 for v in by_group.values()) or name in ("law", "feedforward"):
            cols.append(name)
    return cols


def _setting_text(name: str, value) -> str:
    if value is None:
        return "-"
    if name == "feedforward":
        return "on" if value else "off"
    if name == "gains":
        return Path(value).name
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _rows(runs: Sequence[RunResult], root=None, with_run: bool = True) -> tuple[list[str], list[list[str]]]:
    scols = _setting_columns(runs)
    head = ["flight"] + scols + [title for _, title, _ in METRICS] + ["status"] + (["run"] if with_run else [])
    rows = []
    for r in runs:
        row = [r.spec.group] + [_setting_text(c, r.task.settings.get(c)) for c in scols]
        row += [metric_text(r.metric(k), fmt) for k, _, fmt in METRICS]
        row.append(r.status)
        if with_run:
            row.append("-" if r.run_dir is None else display_path(r.run_dir, root))
        rows.append(row)
    return head, rows


def table_markdown(runs: Sequence[RunResult], root=None) -> str:
    """The side-by-side table as Markdown (one row per run, numbers from ``summary.json``)."""
    head, rows = _rows(runs, root)
    lines = ["| " + " | ".join(h.replace("|", "\\|") for h in head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def table_text(runs: Sequence[RunResult]) -> str:
    """The side-by-side table as aligned text (for the terminal; no run folders)."""
    head, rows = _rows(runs, with_run=False)
    w = [max(len(head[j]), *(len(r[j]) for r in rows)) for j in range(len(head))]
    def fmt_row(row):
        return "  ".join(c.rjust(w[j]) if j > 0 and c[:1] in "-0123456789n" else c.ljust(w[j])
                                       for j, c in enumerate(row)).rstrip()
    lines = [fmt_row(head), "  ".join("-" * x for x in w)]
    lines += [fmt_row(r) for r in rows]
    return "\n".join(lines)


def write_outputs(runs: Sequence[RunResult], out: str | Path, figures: Mapping[str, Sequence[Path]],
                  *, command: Sequence[str] | None = None, wall_s: float | None = None,
                  jobs: int | None = None) -> tuple[Path, Path]:
    """Write ``out/compare.md`` (table, figures) and ``out/compare.json`` (every run, its
    settings, command, run folder and summary). Paths inside are relative to ``out``."""
    out = Path(out)
    md = ["# offboard compare", "",
          f"{len(runs)} run(s) on the mock FCU (`offboard fly --mock --lockstep`), "
          f"{utc_stamp()}" + (f", {wall_s:.0f} s wall on {jobs} process(es)" if wall_s is not None else "") + ".",
          "Metrics over the EXPERIMENT phase (`summary.json` of each run): yaw overshoot (6.6), "
          "max |x - x_d| (6.7), mean / RMS of |p - p_d| (6.2; circles after the spin-up), time with "
          "at least one rotor saturated, largest number of rotors saturated at once.", "",
          table_markdown(runs, root=out), ""]
    for group, paths in figures.items():
        md.append(f"## {group}")
        md.append("")
        for p in paths:
            md.append(f"![{group} {Path(p).stem}]({display_path(p, out)})")
        md.append("")
    md_path = out / "compare.md"
    md_path.write_text("\n".join(md), encoding="utf-8")
    doc = {
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": list(command) if command else None,
        "jobs": jobs,
        "wall_s": None if wall_s is None else round(wall_s, 2),
        "paths": "relative to this file's folder",
        "metrics": [{"key": k, "title": t, "format": f} for k, t, f in METRICS],
        "runs": [r.to_dict(root=out) for r in runs],
        "figures": {g: [display_path(p, out) for p in ps] for g, ps in figures.items()},
    }
    js_path = out / "compare.json"
    js_path.write_text(json.dumps(doc, indent=2, default=str) + "\n", encoding="utf-8")
    return md_path, js_path


# ----------------------------------------------------------------------------- figures
@dataclass
class _Curve:
    label: str
    t: np.ndarray
    c: dict
    saturation: float | None


def _load_curve(label: str, run_dir: Path, saturation: float | None) -> _Curve | None:
    from offboard.flight.export import RunError, read_run
    from offboard.flight.metrics import experiment_mask

    try:
        run = read_run(run_dir, load_config=False)
    except RunError:
        return None
    cols = run.columns
    t = np.asarray(cols["t"], dtype=float)
    mask = experiment_mask(cols.get("phase"), t.size)
    if not mask.any():
        return None
    sel = {k: (v[mask] if getattr(v, "shape", None) == t.shape else v) for k, v in cols.items()}
    return _Curve(label, t[mask] - t[mask][0], sel, saturation)


def plot_overlays(curves: Sequence[tuple[str, str | Path, float | None]], out_dir: str | Path, name: str,
                  kinds: Sequence[str] = FIGURE_KINDS, title: str | None = None, dpi: int = 100) -> list[Path]:
    """Overlaid figures of several runs of one flight, one curve (colour) per run.

    Parameters
    ----------
    curves : sequence of (label, run folder, saturation)
        ``saturation`` (fraction of T_max) draws the limit on the rotor figure.
    out_dir : path
    name : str
        File prefix: ``out_dir/<name>_<kind>.png``.
    kinds : sequence of str
        Among :data:`FIGURE_KINDS`: ``attitude`` (roll, pitch, yaw and the desired R_d, deg;
        Figures 6.18, 6.31, 6.52, 6.56), ``attitude_error`` (rotation vector of R_e = R_d^T R
        per body axis, deg, and the index (5.3); Figures 6.19, 6.32), ``trajectory`` (x-y and
        y-z planes; Figures 6.17, 6.29-6.30), ``position_error`` (x - x_d and |p - p_d|, cm;
        Figures 6.53, 6.55, 6.57, 6.60), ``rotors`` (thrust of each rotor, % of T_max, with
        the saturation; Figures 6.33, 6.58, 6.61).
    title : str, optional

    Returns
    -------
    list of Path
        The PNG files written, in ``kinds`` order. Time is counted from the experiment start.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from offboard.flight.plot import attitude_errors, column, unwrap_finite

    unknown = [k for k in kinds if k not in FIGURE_KINDS]
    if unknown:
        raise ValueError(f"unknown figure kind {unknown[0]!r} (expected: {', '.join(FIGURE_KINDS)})")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = [cv for cv in (_load_curve(lbl, Path(d), s) for lbl, d, s in curves) if cv is not None]
    if not data:
        return []
    deg = 180.0 / math.pi
    colors = [f"C{i % 10}" for i in range(len(data))]
    written: list[Path] = []

    def save(fig, kind: str) -> None:
        FigureCanvasAgg(fig)
        if title:
            fig.suptitle(title, fontsize=9)
        path = out / f"{name}_{kind}.png"
        fig.savefig(path, dpi=dpi)
        written.append(path)

    for kind in kinds:
        if kind == "attitude":
            fig = Figure(figsize=(8, 7), layout="constrained")
            axs = fig.subplots(3, 1, sharex=True)
            for ax, ang in zip(axs, ("roll", "pitch", "yaw")):
                if ang == "yaw":
                    d0 = data[0]
                    sp = column(d0.c, "yaw_sp", d0.t.size)
                    if np.isfinite(sp).any():
                        ax.plot(d0.t, sp * deg, ":", color="0.3", lw=1.0, label="trajectory yaw_d")
                for cv, col in zip(data, colors):
                    a = column(cv.c, ang, cv.t.size)
                    d = column(cv.c, f"{ang}_d", cv.t.size)
                    if ang == "yaw":
                        a, d = unwrap_finite(a), unwrap_finite(d)
                    ax.plot(cv.t, d * deg, "--", color=col, lw=0.9, alpha=0.7)
                    ax.plot(cv.t, a * deg, color=col, lw=1.1, label=cv.label)
                ax.set_ylabel(f"{ang} [deg]")
                ax.grid(True, alpha=0.3)
            axs[0].legend(loc="best", fontsize=8, title="solid: flown, dashed: R_d", title_fontsize=7)
            axs[2].legend(loc="best", fontsize=8)
            axs[-1].set_xlabel("t [s] (from the experiment start)")
            save(fig, kind)
        elif kind == "attitude_error":
            fig = Figure(figsize=(8, 7), layout="constrained")
            axs = fig.subplots(4, 1, sharex=True)
            for cv, col in zip(data, colors):
                n = cv.t.size
                q = np.column_stack([column(cv.c, k, n) for k in ("qw", "qx", "qy", "qz")])
                e = np.column_stack([column(cv.c, k, n) for k in ("roll_d", "pitch_d", "yaw_d")])
                theta, index = attitude_errors(q, e)
                for i in range(3):
                    axs[i].plot(cv.t, theta[:, i] * deg, color=col, lw=1.0, label=cv.label)
                axs[3].plot(cv.t, index, color=col, lw=1.0, label=cv.label)
            for i, nm in enumerate(("x (roll)", "y (pitch)", "z (yaw)")):
                axs[i].set_ylabel(f"theta_e {nm} [deg]", fontsize=8)
            axs[3].set_ylabel("||R_e - I||_F / 4  (5.3)", fontsize=8)
            for ax in axs:
                ax.grid(True, alpha=0.3)
            axs[0].legend(loc="best", fontsize=8)
            axs[3].set_xlabel("t [s]")
            save(fig, kind)
        elif kind == "trajectory":
            fig = Figure(figsize=(10, 5), layout="constrained")
            a1, a2 = fig.subplots(1, 2)
            d0 = data[0]
            n0 = d0.t.size
            xd, yd, zd = (column(d0.c, f"{k}_d", n0) for k in "xyz")
            a1.plot(yd, xd, "--", color="k", lw=1.0, label="desired")
            a2.plot(yd, -zd, "--", color="k", lw=1.0, label="desired")
            for cv, col in zip(data, colors):
                x, y, z = (column(cv.c, k, cv.t.size) for k in "xyz")
                a1.plot(y, x, color=col, lw=1.0, label=cv.label)
                a2.plot(y, -z, color=col, lw=1.0, label=cv.label)
            a1.set_xlabel("y (east) [m]")
            a1.set_ylabel("x (north) [m]")
            a1.set_title("x-y plane", fontsize=9)
            a2.set_xlabel("y (east) [m]")
            a2.set_ylabel("altitude -z [m]")
            a2.set_title("y-z plane", fontsize=9)
            def span(v):
                return float(np.nanmax(v) - np.nanmin(v)) if np.isfinite(v).any() else 0.0
            if span(xd) > 0.1 and span(yd) > 0.1:  # a circle: true shape; steps keep the x detail
                a1.set_aspect("equal", adjustable="datalim")
            for ax in (a1, a2):
                ax.grid(True, alpha=0.3)
                ax.legend(loc="best", fontsize=8)
            save(fig, kind)
        elif kind == "position_error":
            fig = Figure(figsize=(8, 5.5), layout="constrained")
            a1, a2 = fig.subplots(2, 1, sharex=True)
            for cv, col in zip(data, colors):
                n = cv.t.size
                err = [(column(cv.c, k, n) - column(cv.c, f"{k}_d", n)) * 100.0 for k in "xyz"]
                a1.plot(cv.t, err[0], color=col, lw=1.0, label=cv.label)
                a2.plot(cv.t, np.sqrt(sum(e * e for e in err)), color=col, lw=1.0, label=cv.label)
            a1.set_ylabel("x - x_d [cm]  (6.7)")
            a2.set_ylabel("|p - p_d| [cm]  (6.2)")
            a2.set_xlabel("t [s]")
            for ax in (a1, a2):
                ax.grid(True, alpha=0.3)
            a1.legend(loc="best", fontsize=8)
            save(fig, kind)
        elif kind == "rotors":
            fig = Figure(figsize=(9, 6), layout="constrained")
            axs = fig.subplots(2, 2, sharex=True, sharey=True).ravel()
            sats = sorted({cv.saturation for cv in data if cv.saturation is not None})
            for i, ax in enumerate(axs, start=1):
                for cv, col in zip(data, colors):
                    ax.plot(cv.t, column(cv.c, f"motor{i}", cv.t.size) * 100.0, color=col, lw=0.9, label=cv.label)
                for s in sats:
                    ax.axhline(s * 100.0, color="k", ls="--", lw=0.8)
                ax.set_title(f"rotor {i}", fontsize=9)
                ax.grid(True, alpha=0.3)
            axs[0].legend(loc="best", fontsize=7)
            for ax in axs[2:]:
                ax.set_xlabel("t [s]")
            for ax in axs[::2]:
                ax.set_ylabel("thrust [% of T_max]")
            save(fig, kind)
    return written
