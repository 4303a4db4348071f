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

A full or failing disk (issue 12) never ends the flight: no write of a row or an event and not
:meth:`FlightLog.close` raises ``OSError``. The first failure is one warning line (stderr, or
the ``warn`` callable) and a ``LOG`` event; the batch that failed is dropped and counted
(:attr:`FlightLog.lost_rows`, its time range in ``log_gaps``), and so is every batch after it
*without a system call* until ``retry_interval`` (1 s) has passed: then one write is tried,
so a disk that frees up takes rows again within a second, and a disk that stays full costs one
failed ``write`` a second, not 250. A short write (a full disk takes part of a batch) is cut
back (``ftruncate``) to the last whole line, so the file never holds half a row. Events that
the disk refuses wait in memory, in order, and go out with the next write that succeeds. The
run folder holds a space reserve (``.space-reserve``, :data:`RESERVE_BYTES`) that
:meth:`close` deletes before it writes the last events and ``summary.json``: a disk filled by
the rows still gets the summary, which records what was lost (``log_lost_rows``,
``log_lost_events``, ``log_write_error``, ``log_gaps``, ``summary_written``).

Before a flight, :func:`prepare_log_root` checks the log root (``--logs``): a writable directory
(not a file, a device, ``/proc`` or ``/sys``) with at least :data:`MIN_FREE_BYTES` free, and
warns when the free space is below :func:`estimate_log_bytes` of the flight.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import math
import os
import platform
import shutil
import stat
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from offboard import native as _native

from .columns import COLUMNS, DESIGN_COLUMNS, EXTRA_COLUMNS, STRING_COLUMNS

__all__ = [
    "DESIGN_COLUMNS",
    "EXTRA_COLUMNS",
    "COLUMNS",
    "STRING_COLUMNS",
    "FlightLog",
    "LogRootError",
    "BYTES_PER_ROW",
    "ULOG_BYTES_PER_ROW",
    "MIN_FREE_BYTES",
    "estimate_log_bytes",
    "prepare_log_root",
    "run_folder_name",
    "versions",
]

#: the compiled row formatter (``offboard/native/logrow.c``), or None: then ``FlightLog._format_python``
_logrow = _native.load("logrow")

#: Typical bytes of one time-series row: 363 in a yaw30 flight (4747 rows, 1.72 MB), rounded up.
BYTES_PER_ROW = 400

#: Bytes of one row in ``flight.ulg`` (:mod:`offboard.flight.ulog`: 433 in an ident_roll flight
#: of 11,994 rows, the ULog's definitions included), rounded up.
ULOG_BYTES_PER_ROW = 500

#: Fixed bytes of a run folder besides the rows: flight.toml, meta.json, events.log, summary.json
#: (about 9 KB in a yaw30 flight, each file at least one 4 KiB block) and the space reserve.
FIXED_BYTES = 32 * 1024

#: Bytes kept free in the run folder (the hidden file ``.space-reserve``) while the flight goes
#: on, released at :meth:`FlightLog.close` so that ``summary.json`` and the last events can be
#: written on a disk the rows filled up.
RESERVE_BYTES = 64 * 1024

#: The least free space of a log root :func:`prepare_log_root` accepts, bytes: the fixed files,
#: the reserve and a few seconds of rows.
MIN_FREE_BYTES = 128 * 1024

#: Longest wait between two write attempts after a failed one, s (log clock).
RETRY_INTERVAL = 1.0

#: Events kept in memory while the disk refuses them (written, in order, once it takes them).
MAX_PENDING_EVENTS = 1000

#: Room left in a run folder name for the ``-<k>`` suffix of a folder that already exists.
_SUFFIX_ROOM = 6

#: Kernel file systems a log root must not be under (writes there are not a disk's).
_KERNEL_FS = ("/proc", "/sys")


class LogRootError(Exception):
    """The log root (``--logs``) or a run folder cannot be used; ``str`` is one line naming the
    path and the reason (``"--logs /x/y: is a file, not a directory"``)."""


def _oserr(exc: OSError) -> str:
    """``[Errno 28] No space left on device`` (without the file name, which the caller says)."""
    if exc.errno is not None and exc.strerror:
        return f"[Errno {exc.errno}] {exc.strerror}"
    return f"{type(exc).__name__}: {exc}"


def _safe_name(name: str) -> str:
    """A flight name as one path component: separators, NUL and control characters become
    ``_``; an empty name, ``.`` or ``..`` becomes ``flight``."""
    out = "".join("_" if (ch in "/\\" or ord(ch) < 32 or ord(ch) == 127) else ch for ch in str(name)).strip()
    return "flight" if out in ("", ".", "..") else out


def run_folder_name(flight_name: str, start: _dt.datetime, name_max: int = 255) -> str:
    """``<flight>-<UTC yyyymmddTHHMMSSZ>``, at most ``name_max`` bytes (UTF-8) with room left for
    a ``-<k>`` suffix: a longer flight name is cut (on a character boundary) and a name that is
    not one path component is made one (see :func:`_safe_name`)."""
    stamp = f"-{start.astimezone(_dt.timezone.utc):%Y%m%dT%H%M%SZ}"
    room = max(1, name_max - len(stamp) - _SUFFIX_ROOM)
    raw = _safe_name(flight_name).encode("utf-8", "replace")
    name = raw[:room].decode("utf-8", "ignore") or "flight"
    return name + stamp


def _name_max(folder: Path) -> int:
    try:
        return max(32, min(255, int(os.pathconf(folder, "PC_NAME_MAX"))))
    except (OSError, ValueError, TypeError):
        return 255


def estimate_log_bytes(rate_hz: float, seconds: float, *, csv_export: bool = True, ulog: bool = True) -> int:
    """Disk space a flight's run folder needs, bytes.

    Parameters
    ----------
    rate_hz : float
        Rows per second (the control rate).
    seconds : float
        Logged time, s (settle, take-off, experiment and landing).
    csv_export : bool
        ``offboard fly`` also writes the CSV export into the run folder (as large as the rows).
    ulog : bool
        ``offboard fly`` also writes ``flight.ulg`` (:data:`ULOG_BYTES_PER_ROW` a row).

    Returns
    -------
    int
        ``rate_hz * seconds * BYTES_PER_ROW`` (twice with the export) ``+ rate_hz * seconds *
        ULOG_BYTES_PER_ROW`` (with the ULog) ``+ FIXED_BYTES + RESERVE_BYTES``.
    """
    rate_hz, seconds = float(rate_hz), float(seconds)
    if not (math.isfinite(rate_hz) and math.isfinite(seconds)) or rate_hz < 0 or seconds < 0:
        raise ValueError("rate_hz and seconds must be finite and >= 0")
    rows = rate_hz * seconds * (BYTES_PER_ROW * (2 if csv_export else 1) + (ULOG_BYTES_PER_ROW if ulog else 0))
    return int(math.ceil(rows)) + FIXED_BYTES + RESERVE_BYTES


def _kind(mode: int) -> str:
    """``"is a file, not a directory"`` etc. (the wording of :func:`offboard.files.userfile.file_kind`)."""
    from offboard.files.userfile import file_kind

    return f"is {file_kind(mode)}, not a directory"


def _warn_stderr(message: str) -> None:
    try:
        print(f"offboard fly: warning: {message}", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # a closed or broken stderr must not end the flight
        pass


def prepare_log_root(path: str | Path, *, need_bytes: int | None = None,
                     warn: Callable[[str], None] | None = None) -> Path:
    """Check (and create) the parent folder of the run folders, before anything starts.

    Parameters
    ----------
    path : path
        The log root (``--logs``).
    need_bytes : int, optional
        What the flight is expected to write (:func:`estimate_log_bytes`); less free space
        than this is warned about (the flight goes on and drops rows once the disk is full).
    warn : callable, optional
        Receives the warning line (default: printed on stderr, ``offboard fly: warning: ...``).

    Returns
    -------
    Path
        ``path``, now an existing directory.

    Raises
    ------
    LogRootError
        ``path`` (or a folder above it) is not a directory (a file, a device, a FIFO), is
        under ``/proc`` or ``/sys``, cannot be created or written (read-only, permissions),
        or has less than :data:`MIN_FREE_BYTES` free.
    """
    shown = str(path)

    def fail(reason: str):
        raise LogRootError(f"--logs {shown}: {reason}")

    if not shown.strip() or "\x00" in shown:
        fail("not a valid path")
    p = Path(os.path.expanduser(shown))
    real = Path(os.path.realpath(p))
    for k in _KERNEL_FS:
        if real == Path(k) or Path(k) in real.parents:
            fail(f"is under {k} (a kernel file system, not a disk)")
    try:
        st = os.stat(p)
    except (FileNotFoundError, NotADirectoryError):
        st = None
    except OSError as exc:
        fail(f"cannot be read: {_oserr(exc)}")
    if st is not None:
        if not stat.S_ISDIR(st.st_mode):
            fail(_kind(st.st_mode))
    else:
        anc = p
        while anc != anc.parent:
            anc = anc.parent
            try:
                ast = os.stat(anc)
            except (FileNotFoundError, NotADirectoryError):
                continue
            except OSError:
                break
            if not stat.S_ISDIR(ast.st_mode):
                fail(f"{anc} {_kind(ast.st_mode)}")
            break
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            fail(f"cannot create it: {_oserr(exc)}")
    try:
        sv = os.statvfs(p)
    except OSError as exc:
        fail(f"cannot be read: {_oserr(exc)}")
    free = sv.f_bavail * sv.f_frsize
    if free < MIN_FREE_BYTES:
        fail(f"only {free // 1024} KiB free (a flight log needs at least {MIN_FREE_BYTES // 1024} KiB)")
    try:
        fd, probe = tempfile.mkstemp(prefix=".offboard-probe-", dir=p)
        try:
            os.write(fd, b"0")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        fail(f"not writable: {_oserr(exc)}")
    if need_bytes is not None and free < need_bytes:
        (warn or _warn_stderr)(
            f"--logs {shown}: {free / 2**20:.2f} MiB free, the flight's log needs about "
            f"{need_bytes / 2**20:.2f} MiB: rows will be dropped once the disk is full (the flight goes on)")
    return p


class _AppendFile:
    """A file written only at its end by whole records: a write that fails half way (a short
    write on a full disk) is cut back to the last whole record, so a reader never sees half a
    line (unless even that cut fails: then the next write starts on a new line)."""

    __slots__ = ("fd", "size", "torn")

    def __init__(self, path: Path, truncate: bool) -> None:
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        self.fd = os.open(path, flags | (os.O_TRUNC if truncate else 0), 0o644)
        self.size = os.fstat(self.fd).st_size
        self.torn = False

    def write(self, data: bytes) -> None:
        """Write all of ``data`` or raise ``OSError`` (and leave only whole records)."""
        if self.torn:
            self.size = os.fstat(self.fd).st_size
            data = b"\n" + data
        view = memoryview(data)
        try:
            while view:
                n = os.write(self.fd, view)
                if n <= 0:
                    raise OSError(errno.EIO, "write returned 0")
                view = view[n:]
        except OSError:
            try:
                os.ftruncate(self.fd, self.size)
            except OSError:
                self.torn = True
            raise
        self.size += len(data)
        self.torn = False

    def close(self, sync: bool) -> None:
        """``fsync`` (if ``sync``) and close; never raises."""
        fd, self.fd = self.fd, -1
        if fd < 0:
            return
        if sync:
            try:
                os.fsync(fd)
            except OSError:
                pass
        try:
            os.close(fd)
        except OSError:
            pass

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


class FlightLog:
    """Writer of one run folder (see the module docstring).

    Parameters
    ----------
    config : FlightConfig
        The flight as flown.
    root : path
        Parent folder (default ``logs``; :func:`prepare_log_root` checks it before a flight).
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
    warn : callable, optional
        Receives the warning lines of a failing disk (default: printed on stderr,
        ``offboard fly: warning: ...``): one when writes first fail, one when they resume.
    retry_interval : float
        After a failed write, the next is tried this much later (s, ``clock``); rows and
        events in between are dropped (counted) or kept (events, up to
        :data:`MAX_PENDING_EVENTS`) without a system call.
    reserve_bytes : int
        Size of the space reserve (``.space-reserve``, released at :meth:`close`); 0: none.

    Attributes
    ----------
    path : Path
        The run folder.
    rows : int
        Rows appended so far (written or lost).
    lost_rows : int
        Rows not written because the disk refused them.
    lost_events : int
        Events not written (counted at :meth:`close`; before, they may still be pending).
    write_error : str or None
        The first write error (``"[Errno 28] No space left on device"``), None if none.
    write_failures : int
        Write attempts that failed (at most one per ``retry_interval`` once failing).

    Raises
    ------
    LogRootError
        The run folder cannot be made or its first files written (one line; what was made
        of the folder is removed).
    """

    def __init__(self, config, root: str | Path = "logs", *, link: str | None = None,
                 transport: str | None = None, mock: bool = False,
                 meta: Mapping[str, Any] | None = None, columns: Sequence[str] = COLUMNS,
                 flush_interval: float = 0.1, clock: Callable[[], float] = time.monotonic,
                 start: _dt.datetime | None = None, warn: Callable[[str], None] | None = None,
                 retry_interval: float = RETRY_INTERVAL, reserve_bytes: int = RESERVE_BYTES) -> None:
        columns = tuple(columns)
        if columns[: len(DESIGN_COLUMNS)] != DESIGN_COLUMNS:
            raise ValueError("columns must start with DESIGN_COLUMNS")
        if len(set(columns)) != len(columns):
            raise ValueError("duplicate column names")
        if not flush_interval > 0.0:
            raise ValueError("flush_interval must be > 0")
        if not retry_interval >= 0.0:
            raise ValueError("retry_interval must be >= 0")
        self.config = config
        self.columns = columns
        self.mock = bool(mock)
        self.flush_interval = float(flush_interval)
        self.retry_interval = float(retry_interval)
        self._clock = clock
        self._warn = warn or _warn_stderr
        self.start = (start or _dt.datetime.now(_dt.timezone.utc)).astimezone(_dt.timezone.utc)
        self.lost_rows = 0
        self.lost_events = 0
        self.write_error: str | None = None
        self.write_failures = 0
        self._failed = False       # the last write failed: rows are dropped until _retry_at
        self._retry_at = 0.0
        self._gap: list | None = None   # [t first lost, t last lost, rows] of the hole now
        self._gaps: list[list] = []
        self._pending: list[bytes] = []  # events not yet on disk, in order
        self._warned = False
        self._t_row = math.nan  # t of the newest row flushed or lost
        # rows may come from a transport's thread while events come from the event loop's: the
        # shared failure state and the pending events are changed under this lock (taken once
        # per batch or event, never per row)
        self._io_lock = threading.RLock()
        root = Path(root)
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise LogRootError(f"--logs {root}: cannot create it: {_oserr(exc)}") from None
        base = run_folder_name(config.flight.name, self.start, _name_max(root))
        path = root / base
        for k in range(2, 10_002):
            try:
                path.mkdir()
                break
            except FileExistsError:
                path = root / f"{base}-{k}"
            except OSError as exc:
                raise LogRootError(f"--logs {root}: cannot create the run folder {path.name}: "
                                   f"{_oserr(exc)}") from None
        else:
            raise LogRootError(f"--logs {root}: 10000 run folders named {base}[-k] exist already")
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
        #: the same per column for the compiled formatter: s = "%s", G = "%.10g", g = "%.9g"
        self._codes = bytes(ord("s") if c in STRING_COLUMNS else (ord("G") if c == "t" else ord("g"))
                            for c in columns)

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
        self._ts = self._ev = None
        self._reserve: Path | None = None
        try:
            (path / "flight.toml").write_text(config.to_toml(), encoding="utf-8")
            (path / "meta.json").write_text(json.dumps(info, indent=2, default=_json_default) + "\n",
                                            encoding="utf-8")
            self._ev = _AppendFile(path / "events.log", truncate=False)
            self._ts = _AppendFile(path / "timeseries.csv", truncate=True)
            self._ts.write((",".join(columns) + "\n").encode("utf-8"))
        except OSError as exc:
            for f in (self._ts, self._ev):
                if f is not None:
                    f.close(sync=False)
            shutil.rmtree(path, ignore_errors=True)
            raise LogRootError(f"{path}: cannot write the run folder: {_oserr(exc)}") from None
        if reserve_bytes > 0:
            self._reserve = _make_reserve(path / ".space-reserve", int(reserve_bytes))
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
        """Write the buffered rows and hand them to the operating system now.

        Never raises ``OSError``: a refused write drops the batch (counted in
        :attr:`lost_rows`, its time range in the summary's ``log_gaps``); while failing,
        batches are dropped without a system call until ``retry_interval`` has passed.
        """
        with self._io_lock:
            self._flush()

    def _flush(self) -> None:
        buf, self._buf = self._buf, []
        now = self._clock()
        self._last_flush = now
        if self._closed or self._ts is None:
            return
        if buf:
            self._t_row = buf[-1][0]
        if self._failed and now < self._retry_at:
            if buf:
                self._lose(buf)
            return
        data = self._format(buf)
        if not data:
            return
        if self._failed and not self._write_pending(buf[0][0]):
            self._lose(buf)
            return
        try:
            self._ts.write(data)
        except OSError as exc:
            self._fail(exc, buf[0][0])
            self._lose(buf)
            return
        if self._failed:
            self._resume(buf[0][0])

    def _format(self, buf: list[tuple]) -> bytes:
        """The rows as CSV text (UTF-8): the compiled ``offboard.native._logrow.format_rows`` when
        built, the same bytes as :meth:`_format_python` (the reference, tests compare them)."""
        if not buf:
            return b""
        if _logrow is not None:
            return _logrow.format_rows(self._codes, buf, self._format_row)
        return self._format_python(buf)

    def _format_row(self, vals: tuple) -> bytes:
        """One row as :meth:`_format_python` writes it (the compiled formatter's slow path)."""
        if len(vals) != len(self.columns):
            raise ValueError(f"row has {len(vals)} values, expected {len(self.columns)}")
        try:
            text = self._fmt % vals
        except TypeError:
            text = self._format_slow(vals)
        return text.encode("utf-8", "replace")

    def _format_python(self, buf: list[tuple]) -> bytes:
        """The reference formatter: ``fmt % row`` per row (``_format_slow`` for a row it refuses)."""
        if not buf:
            return b""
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
        return "".join(parts).encode("utf-8", "replace")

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

    # ------------------------------------------------------------ a failing disk
    def _fail(self, exc: OSError, t: Any) -> None:
        """A write failed: try again in ``retry_interval``; warn the first time."""
        self.write_failures += 1
        self._retry_at = self._clock() + self.retry_interval
        if self.write_error is None:
            self.write_error = _oserr(exc)
        if not self._failed:
            self._failed = True
            self._pending.append(self._event_line("LOG", f"log write failed: {_oserr(exc)}; rows are "
                                                  "dropped until the disk takes them again", t))
            if not self._warned:
                self._warned = True
                self._warn(f"log write failed at t={_num(t):.2f} s: {_oserr(exc)}; rows are dropped "
                           f"until the disk takes them again (tried every {self.retry_interval:g} s; "
                           "the flight goes on)")

    def _lose(self, buf: list[tuple]) -> None:
        n = len(buf)
        self.lost_rows += n
        g = self._gap
        if g is None:
            self._gap = g = [_num(buf[0][0]), _num(buf[-1][0]), 0]
            self._gaps.append(g)
        g[1] = _num(buf[-1][0])
        g[2] += n

    def _resume(self, t: Any) -> None:
        """A write went through after failures: close the hole, say so (once on stderr)."""
        self._failed = False
        g, self._gap = self._gap, None
        if g is None:
            return
        # an events.log line, not a warning: a disk that takes one batch may refuse the next
        self.event("LOG", f"log writes resumed: {g[2]} rows lost, t = {g[0]:.3f} .. {g[1]:.3f} s", t=_num(t))

    def _write_pending(self, t: Any) -> bool:
        """Write the pending events; False (and the failure recorded) if refused."""
        if not self._pending or self._ev is None:
            return True
        try:
            self._ev.write(b"".join(self._pending))
        except OSError as exc:
            self._fail(exc, t)
            return False
        self._pending.clear()
        return True

    # -------------------------------------------------------------------- events
    def _event_line(self, state: str, message: str, t: float | None) -> bytes:
        now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        t = self.elapsed() if t is None else t
        msg = str(message).replace("\n", " ")
        return (f"{now} {_num(t):10.3f} {state} {msg}".rstrip() + "\n").encode("utf-8", "replace")

    def elapsed(self) -> float:
        """Seconds since the log was opened (monotonic clock)."""
        return self._clock() - self._t0

    def event(self, state: str, message: str = "", t: float | None = None) -> None:
        """Record a state transition or event at once: ``UTC  t  STATE  message``.

        ``t`` is the flight time (s) of the row it belongs to; default :meth:`elapsed`. Never
        raises ``OSError``: on a disk that refuses it, the line waits in memory (in order, up
        to :data:`MAX_PENDING_EVENTS`) for the next write that goes through.
        """
        if self._closed:
            return
        with self._io_lock:
            self._event(state, message, t)

    def _event(self, state: str, message: str, t: float | None) -> None:
        line = self._event_line(state, message, t)
        if len(self._pending) >= MAX_PENDING_EVENTS:
            self.lost_events += 1
        else:
            self._pending.append(line)
        if self._failed and self._clock() < self._retry_at:
            return
        # (after failures, only a batch of rows that goes through ends the hole: see flush)
        self._write_pending(t)

    # -------------------------------------------------------------------- end
    def close(self, summary: Mapping[str, Any] | None = None, status: str = "completed") -> dict:
        """Flush, ``fsync`` and close; write ``summary.json``. Never raises ``OSError``.

        The rows and events still in memory get one more try, then the space reserve is
        released and the events (ending with ``CLOSED``) and ``summary.json`` are written.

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
            What was written to ``summary.json``, with ``log_lost_rows``, ``log_lost_events``,
            ``log_write_error`` (None), ``log_write_failures`` (failed write attempts),
            ``log_gaps`` (``[t_from, t_to, rows]`` of each hole in the time series, s) and
            ``summary_written`` (False if ``summary.json`` could not be written: the caller
            should print the summary).
        """
        with self._io_lock:
            if self._closed:
                return {}
            return self._close(summary, status)

    def _close(self, summary: Mapping[str, Any] | None, status: str) -> dict:
        self._retry_at = -math.inf  # one more try, whatever the retry interval
        error = None
        try:
            self.flush()
        except ValueError as exc:  # a malformed row: the rest of the log still closes
            error = f"log flush failed: {exc}"
        self._closed = True
        if self._ts is not None:
            self._ts.close(sync=True)
        if self._reserve is not None:
            try:
                self._reserve.unlink()
            except OSError:
                pass
            self._reserve = None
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
        if error is not None:
            out.setdefault("error", error)
        out["status"] = status
        out["rows"] = self.rows
        out["end_utc"] = _dt.datetime.now(_dt.timezone.utc).isoformat().replace("+00:00", "Z")
        out["wall_duration_s"] = self.elapsed()
        # the last event, then every pending one gets its try (the reserve made room)
        self._closed = False
        self._retry_at = -math.inf
        t_end = _num(self._t_row)
        self.event("CLOSED", status, t=t_end if math.isfinite(t_end) else None)
        self._closed = True
        self.lost_events += len(self._pending)
        self._pending.clear()
        if self._ev is not None:
            self._ev.close(sync=True)
        out["log_lost_rows"] = self.lost_rows
        out["log_lost_events"] = self.lost_events
        out["log_write_error"] = self.write_error
        out["log_write_failures"] = self.write_failures
        out["log_gaps"] = [list(g) for g in self._gaps]
        out["summary_written"] = True
        dest = self.path / "summary.json"
        tmp = dest.with_name(".summary.json.tmp")
        try:
            text = json.dumps(_finite(out), indent=2, default=_json_default, allow_nan=False) + "\n"
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0), 0o644)
            try:
                f = _AppendFile.__new__(_AppendFile)
                f.fd, f.size, f.torn = fd, 0, False
                f.write(text.encode("utf-8"))
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, dest)
        except (OSError, ValueError, TypeError) as exc:
            out["summary_written"] = False
            why = _oserr(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
            out["log_write_error"] = self.write_error or f"summary.json: {why}"
            try:
                tmp.unlink()
            except OSError:
                pass
            if not self._warned:
                self._warned = True
                self._warn(f"{dest} not written: {why}")
        return out

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._closed:
            status = "completed" if exc_type is None else f"error: {exc_type.__name__}: {exc}"
            self.close(status=status)


def _num(v: Any) -> float:
    """A row's ``t`` as a float (NaN if it is not a number)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _make_reserve(path: Path, size: int) -> Path | None:
    """The space reserve: ``size`` bytes allocated (best effort; None if the disk refuses)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0), 0o600)
    except OSError:
        return None
    try:
        try:
            os.posix_fallocate(fd, 0, size)
        except (AttributeError, OSError) as exc:
            if isinstance(exc, OSError) and exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                raise
            view = memoryview(bytes(size))
            while view:
                view = view[os.write(fd, view):]
        return path
    except OSError:
        try:
            os.unlink(path)
        except OSError:
            pass
        return None
    finally:
        os.close(fd)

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
