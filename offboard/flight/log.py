"""The flight log: a run folder written as the flight goes, readable after a crash.

``FlightLog(config)`` creates ``logs/<flight>-<UTC yyyymmddTHHMMSSZ>/`` with

- ``flight.toml``: the file as flown (:meth:`FlightConfig.to_toml`: every key resolved,
  overrides and gains file applied),
- ``meta.json``: versions (offboard, pymavlink, mavsdk, numpy, Python), link, transport,
  airframe and plant (``Airframe.as_dict``), seed, start time, columns,
- ``timeseries.csv``: the header first, then one row per control step (:data:`COLUMNS`),
- ``events.log``: one line per state-machine transition or event, written at once,
- ``summary.json``: at :meth:`FlightLog.close` (the indices of :mod:`offboard.flight.metrics`).

Crash safety: rows are buffered in memory (appending costs a tuple and a clock read) and
written and flushed to the operating system in one batch at least every ``flush_interval``
(0.1 s) of wall time, so a killed process (SIGKILL, power kept) loses at most the last
0.1 s and, at worst, leaves a truncated last line; :meth:`close` also ``os.fsync``\\ s the files.
:mod:`offboard.flight.export` reads such a folder (truncated last line, no ``summary.json``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

__all__ = [
    "DESIGN_COLUMNS",
    "EXTRA_COLUMNS",
    "COLUMNS",
    "STRING_COLUMNS",
    "FlightLog",
    "run_folder_name",
    "versions",
]

#: Columns every log and CSV export starts with, in this order (DESIGN.md "Logs"). SI units,
#: NED/FRD; angles rad; ``roll_d pitch_d yaw_d`` = Euler angles of the unfiltered ``R_d``;
#: ``p_d q_d r_d`` = the commanded ``w_v``; ``thrust`` = collective 0..1; ``motor1..4`` = rotor
#: thrust as a fraction of ``T_max`` (NaN without motor telemetry); ``mode`` = flight mode name.
DESIGN_COLUMNS: tuple[str, ...] = (
    "t", "x", "y", "z", "vx", "vy", "vz", "x_d", "y_d", "z_d", "qw", "qx", "qy", "qz",
    "roll", "pitch", "yaw", "roll_d", "pitch_d", "yaw_d", "p", "q", "r", "p_d", "q_d", "r_d",
    "thrust", "motor1", "motor2", "motor3", "motor4", "mode",
)

#: Extra columns after the DESIGN ones: ``phase`` (runner state), ``yaw_sp`` (the trajectory's
#: yaw_d, rad, not wrapped), ``att_err`` (index (5.3)), ``thrust_N`` (T_c, N), ``tau_x..z``
#: (normalized torque, torque mode), ``state_age_ms`` (age of the newest telemetry sample),
#: ``step_us`` (compute time of the control step).
EXTRA_COLUMNS: tuple[str, ...] = (
    "phase", "yaw_sp", "att_err", "thrust_N", "tau_x", "tau_y", "tau_z", "state_age_ms", "step_us",
)

COLUMNS: tuple[str, ...] = DESIGN_COLUMNS + EXTRA_COLUMNS

#: Columns holding text; every other column is a float.
STRING_COLUMNS = frozenset({"mode", "phase"})


def run_folder_name(flight_name: str, start: _dt.datetime) -> str:
    """``<flight>-<UTC yyyymmddTHHMMSSZ>``."""
    return f"{flight_name}-{start.astimezone(_dt.timezone.utc):%Y%m%dT%H%M%SZ}"


def versions() -> dict[str, str | None]:
    """Versions of offboard and the libraries a flight depends on (None if not installed)."""
    from importlib import metadata

    import offboard

    out: dict[str, str | None] = {"offboard": offboard.__version__, "python": platform.python_version()}
    for dist in ("pymavlink", "mavsdk", "numpy", "scipy", "control"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def _fsync(fh) -> None:
    fh.flush()
    try:
        os.fsync(fh.fileno())
    except OSError:  # pragma: no cover - e.g. a pipe
        pass


class FlightLog:
    """Writer of one run folder (see the module docstring).

    Parameters
    ----------
    config : FlightConfig
        The flight as flown.
    root : path
        Parent folder (default ``logs``).
    link : str, optional
        Link actually used (default ``config.link.url``; ``--mock`` passes the mock's URL).
    transport : str, optional
        Default ``config.link.transport``.
    mock : bool
        Flown against the mock FCU (recorded; decides the saturation used by the summary).
    meta : mapping, optional
        More entries for ``meta.json`` (e.g. the mock's command line, PX4 version).
    columns : sequence of str
        Row columns; must start with :data:`DESIGN_COLUMNS` (default :data:`COLUMNS`; more
        extras may follow).
    flush_interval : float
        Longest time rows stay in memory, s (wall clock).
    clock : callable
        Monotonic clock, s (tests may pass their own).
    start : datetime, optional
        Start time (UTC) naming the folder; default now.

    Attributes
    ----------
    path : Path
        The run folder.
    rows : int
        Rows appended so far.
    """

    def __init__(self, config, root: str | Path = "logs", *, link: str | None = None,
                 transport: str | None = None, mock: bool = False,
                 meta: Mapping[str, Any] | None = None, columns: Sequence[str] = COLUMNS,
                 flush_interval: float = 0.1, clock: Callable[[], float] = time.monotonic,
                 start: _dt.datetime | None = None) -> None:
        columns = tuple(columns)
        if columns[: len(DESIGN_COLUMNS)] != DESIGN_COLUMNS:
            raise ValueError("columns must start with DESIGN_COLUMNS")
        if len(set(columns)) != len(columns):
            raise ValueError("duplicate column names")
        if not flush_interval > 0.0:
            raise ValueError("flush_interval must be > 0")
        self.config = config
        self.columns = columns
        self.mock = bool(mock)
        self.flush_interval = float(flush_interval)
        self._clock = clock
        self.start = (start or _dt.datetime.now(_dt.timezone.utc)).astimezone(_dt.timezone.utc)
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        base = run_folder_name(config.flight.name, self.start)
        path = root / base
        k = 1
        while True:
            try:
                path.mkdir()
                break
            except FileExistsError:
                k += 1
                path = root / f"{base}-{k}"
        self.path = path
        self._t0 = clock()
        self.rows = 0
        self._closed = False
        self._buf: list[tuple] = []
        self._checked = False
        self._colset = frozenset(columns)
        self._defaults = tuple("" if c in STRING_COLUMNS else math.nan for c in columns)
        self._fmt = ",".join("%s" if c in STRING_COLUMNS else ("%.10g" if c == "t" else "%.9g")
                             for c in columns) + "\n"

        (path / "flight.toml").write_text(config.to_toml(), encoding="utf-8")
        af = getattr(config, "airframe", None)
        info: dict[str, Any] = {
            "flight": config.flight.name,
            "flight_file": str(config.path),
            "start_utc": self.start.isoformat().replace("+00:00", "Z"),
            "versions": versions(),
            "host": {"platform": platform.platform(), "python": sys.executable},
            "link": link or config.link.url,
            "transport": transport or config.link.transport,
            "mock": self.mock,
            "seed": config.mock.seed,
            "law": config.control.law,
            "feedforward": config.control.feedforward,
            "setpoint_mode": config.control.setpoint_mode,
            "overrides": dict(config.overrides),
            "gains_file": config.gains_path,
            "warnings": list(config.warnings),
            "airframe": af.as_dict() if af is not None and hasattr(af, "as_dict") else config.flight.airframe,
            "columns": list(columns),
            "flush_interval_s": self.flush_interval,
        }
        if meta:
            info.update(meta)
        (path / "meta.json").write_text(json.dumps(info, indent=2, default=_json_default) + "\n",
                                        encoding="utf-8")
        self._events = open(path / "events.log", "a", encoding="utf-8")
        self._ts = open(path / "timeseries.csv", "w", encoding="utf-8", newline="")
        self._ts.write(",".join(columns) + "\n")
        self._ts.flush()
        self._last_flush = self._clock()

    # -------------------------------------------------------------------- rows
    def append(self, row: Mapping[str, Any]) -> None:
        """Add one row given by column name; absent columns are NaN (text columns empty).

        The first row's names are checked against :attr:`columns` (an unknown name raises
        ``KeyError``, so a misspelt column cannot silently vanish).
        """
        if not self._checked:
            unknown = set(row) - self._colset
            if unknown:
                raise KeyError(f"unknown log columns: {sorted(unknown)}")
            self._checked = True
        get = row.get
        self.append_values(tuple(get(c, d) for c, d in zip(self.columns, self._defaults)))

    def append_values(self, values: Sequence[Any]) -> None:
        """Add one row given in :attr:`columns` order (the cheapest form)."""
        if self._closed:
            raise ValueError("the log is closed")
        self._buf.append(tuple(values))
        self.rows += 1
        if self._clock() - self._last_flush >= self.flush_interval:
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows and flush them to the operating system now."""
        buf, self._buf = self._buf, []
        if buf:
            fmt = self._fmt
            n = len(self.columns)
            parts = []
            for vals in buf:
                if len(vals) != n:
                    raise ValueError(f"row has {len(vals)} values, expected {n}")
                try:
                    parts.append(fmt % vals)
                except TypeError:
                    parts.append(self._format_slow(vals))
            self._ts.write("".join(parts))
        self._ts.flush()
        self._last_flush = self._clock()

    def _format_slow(self, vals: Sequence[Any]) -> str:
        out = []
        for c, v in zip(self.columns, vals):
            if c in STRING_COLUMNS:
                out.append("" if v is None else str(v).replace(",", ";").replace("\n", " "))
            elif v is None:
                out.append("nan")
            elif isinstance(v, bool):
                out.append("1" if v else "0")
            else:
                try:
                    out.append("%.9g" % float(v))
                except (TypeError, ValueError):
                    out.append("nan")
        return ",".join(out) + "\n"

    # -------------------------------------------------------------------- events
    def elapsed(self) -> float:
        """Seconds since the log was opened (monotonic clock)."""
        return self._clock() - self._t0

    def event(self, state: str, message: str = "", t: float | None = None) -> None:
        """Record a state transition or event at once: ``UTC  t  STATE  message``.

        ``t`` is the flight time (s) of the row it belongs to; default :meth:`elapsed`.
        """
        if self._closed:
            return
        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        t = self.elapsed() if t is None else t
        msg = str(message).replace("\n", " ")
        self._events.write(f"{now} {t:10.3f} {state} {msg}".rstrip() + "\n")
        self._events.flush()

    # -------------------------------------------------------------------- end
    def close(self, summary: Mapping[str, Any] | None = None, status: str = "completed") -> dict:
        """Flush, ``fsync`` and close; write ``summary.json``.

        Parameters
        ----------
        summary : mapping, optional
            The summary to write; default :func:`offboard.flight.metrics.summarize` of the
            time series as written (a failure to compute it is recorded, never raised).
        status : str
            How the flight ended (``"completed"``, ``"aborted: ..."``, ``"error: ..."``).

        Returns
        -------
        dict
            What was written to ``summary.json``.
        """
        if self._closed:
            return {}
        self.flush()
        _fsync(self._ts)
        self._ts.close()
        self._closed = True
        out: dict[str, Any] = {}
        if summary is None:
            try:
                from offboard.flight.export import read_timeseries
                from offboard.flight.metrics import summarize

                _, cols, _ = read_timeseries(self.path / "timeseries.csv")
                sat = None if self.mock else getattr(getattr(self.config, "airframe", None), "saturation", 1.0)
                out.update(summarize(cols, self.config, saturation=sat))
            except Exception as exc:  # the log must survive a bad summary
                out["error"] = f"summary failed: {type(exc).__name__}: {exc}"
        else:
            out.update(summary)
        out["status"] = status
        out["rows"] = self.rows
        out["end_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat().replace("+00:00", "Z")
        out["wall_duration_s"] = self.elapsed()
        with open(self.path / "summary.json", "w", encoding="utf-8") as fh:
            json.dump(_finite(out), fh, indent=2, default=_json_default, allow_nan=False)
            fh.write("\n")
            _fsync(fh)
        self._closed = False  # let the last event through
        self.event("CLOSED", status)
        self._closed = True
        _fsync(self._events)
        self._events.close()
        return out

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._closed:
            status = "completed" if exc_type is None else f"error: {exc_type.__name__}: {exc}"
            self.close(status=status)


def _finite(v):
    """NaN / inf -> None, recursively (JSON has no NaN); arrays become lists."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    if isinstance(v, Mapping):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _json_default(v):
    try:
        import numpy as np

        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, np.generic):
            return v.item()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)
