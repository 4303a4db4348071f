"""Read a run folder (also one cut off by a crash) and export its time series to CSV.

:func:`read_timeseries` tolerates what a killed writer leaves: a last line without its newline
(dropped), NUL padding after a power loss (skipped), a line with the wrong number of fields, an
unparsable number, bytes that are not UTF-8 or a line longer than :data:`MAX_LINE_BYTES`
(dropped and counted). It refuses, with a :class:`RunError` naming the file and the reason, what
is not a flight log's time series at all: not a regular file (a directory, a FIFO, a device),
larger than :data:`MAX_TIMESERIES_BYTES`, or a first line that is not a header of column names
with a ``t`` (a binary or UTF-16 file, random bytes, one huge line). The file is read line by
line, each line at most :data:`MAX_LINE_BYTES`. :func:`read_run` adds ``flight.toml``,
``meta.json``, ``summary.json`` (None when missing or unreadable) and ``events.log``.
:func:`export_csv` writes the DESIGN.md columns first, in their order (a column the log lacks is
NaN), then the log's other columns in the log's order; values are copied as the log wrote them
(no re-rounding).

Rows the writer could not write (a full disk: ``log_gaps`` in ``summary.json``, see
:class:`~offboard.flight.log.FlightLog`) are not in the file: the export is the rows that are,
each whole, with a hole in ``t``; :attr:`Run.gaps` says which time ranges are missing.
"""

from __future__ import annotations

import codecs
import csv
import json
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .columns import DESIGN_COLUMNS, STRING_COLUMNS

__all__ = ["Run", "RunError", "read_timeseries", "read_run", "export_csv", "experiment_time",
           "MAX_TIMESERIES_BYTES", "MAX_LINE_BYTES"]

#: Largest ``timeseries.csv`` read, bytes: about 11 minutes of rows at 250 Hz (~400 bytes a row).
#: Read back, a row costs about nine times its size in memory (a 128 MiB file of 296,000 rows
#: took 1.19 GB peak RSS and 37 s on a loaded 2-core machine), hence the limit.
MAX_TIMESERIES_BYTES = 64 * 2**20

#: Longest line of a time series, bytes (a row of the log is about 400, its header about 330).
MAX_LINE_BYTES = 64 * 1024

#: Largest ``meta.json`` / ``summary.json`` / ``events.log`` read, bytes.
MAX_SIDE_FILE_BYTES = 16 * 2**20

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_.]*\Z")


class RunError(ValueError):
    """A folder that is not a readable run (no ``timeseries.csv``, no header, not a time
    series); ``str`` is one line naming the file and the reason."""


@dataclass
class Run:
    """A run folder as read back.

    Attributes
    ----------
    path : Path
    header : list of str
        Columns of ``timeseries.csv`` in file order.
    columns : dict
        Column -> ndarray (float; ``mode`` / ``phase`` as str arrays).
    raw_rows : list of list of str
        The accepted rows as written (for a lossless export).
    dropped : int
        Lines dropped (truncated last line, malformed lines).
    truncated : bool
        The file ended in the middle of a line (the writer was killed while writing).
    meta, summary : dict or None
        ``meta.json`` and ``summary.json``; None when missing or unreadable.
    config : FlightConfig or None
        ``flight.toml`` loaded again (None when missing or refused; see ``config_error``).
    config_error : str or None
    events : list of str
        Lines of ``events.log``.
    gaps : list of (float, float, int)
        Time ranges (``t`` from, to, s) and row counts the writer could not write (a full
        disk), from ``summary.json``'s ``log_gaps``; empty without a summary.
    """

    path: Path
    header: list[str]
    columns: dict[str, np.ndarray]
    raw_rows: list[list[str]] = field(repr=False)
    dropped: int = 0
    truncated: bool = False
    meta: dict | None = None
    summary: dict | None = None
    config: Any = None
    config_error: str | None = None
    events: list[str] = field(default_factory=list)
    gaps: list[tuple[float, float, int]] = field(default_factory=list)

    @property
    def rows(self) -> int:
        return len(self.raw_rows)


def _oserr(exc: OSError) -> str:
    return f"[Errno {exc.errno}] {exc.strerror}" if exc.errno is not None and exc.strerror else str(exc)


def _open_regular(path: Path, limit: int):
    """``path`` opened for binary reading if it is a regular file of at most ``limit`` bytes
    (a FIFO is not waited on, a device not read); else :class:`RunError`."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise RunError(f"{path}: no such file") from None
    except OSError as exc:
        raise RunError(f"{path}: cannot be read: {_oserr(exc)}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            from offboard.files.userfile import file_kind

            raise RunError(f"{path}: is {file_kind(st.st_mode)}, not a regular file")
        if st.st_size > limit:
            raise RunError(f"{path}: {st.st_size} bytes, more than the {limit} read at most")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _header(path: Path, line: bytes) -> list[str]:
    """The column names of line 1, or :class:`RunError` saying why it is not a header."""
    body = line.rstrip(b"\r\n")
    if body.startswith(codecs.BOM_UTF8):
        body = body[len(codecs.BOM_UTF8):]
    if body.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)) or b"\x00" in body:
        raise RunError(f"{path}: line 1 has NUL bytes (a binary or UTF-16 file?): not a time-series header")
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise RunError(f"{path}: line 1 is not UTF-8 text: not a time-series header") from None
    names = text.split(",")
    for name in names:
        if not _NAME.match(name):
            shown = name if len(name) <= 40 else name[:40] + "..."
            raise RunError(f"{path}: line 1 is not a time-series header (column name {shown!r})")
    seen = set()
    for name in names:
        if name in seen:
            raise RunError(f"{path}: line 1 names the column {name!r} twice")
        seen.add(name)
    if "t" not in seen:
        raise RunError(f"{path}: line 1 has no 't' column: not a time-series header")
    return names


class _Lines:
    """The accepted rows of a time series, one at a time (``for fields, text in _Lines(path)``).

    The rules of the module docstring: a line cut off at the end, NUL padding, a line with the
    wrong number of fields, bytes that are not UTF-8 and lines longer than
    :data:`MAX_LINE_BYTES` are skipped and counted in :attr:`dropped` (:attr:`truncated`: the
    last line had no newline). ``text`` is the line as written, without its line ending. The
    header is read (or refused with :class:`RunError`) on construction; nothing else is kept in
    memory, so that reading back a long log costs its columns, not its rows as strings.
    """

    def __init__(self, path: Path):
        self.path = path
        self.fh = _open_regular(path, MAX_TIMESERIES_BYTES)
        try:
            limit = MAX_LINE_BYTES + 1
            first = self.fh.readline(limit)
            if not first.strip(b"\x00"):
                raise RunError(f"{path}: empty (no header)")
            if not first.endswith(b"\n"):
                if len(first) >= limit:
                    raise RunError(f"{path}: line 1 is longer than {MAX_LINE_BYTES} bytes: not a time-series header")
                raise RunError(f"{path}: the header line is incomplete (no newline): no rows")
            self.header = _header(path, first)
        except BaseException:
            self.fh.close()
            raise
        self.total = len(first)
        self.dropped = 0
        self.truncated = False

    def _readline(self, limit: int) -> bytes:
        line = self.fh.readline(limit)
        self.total += len(line)
        if self.total > MAX_TIMESERIES_BYTES:  # a file that grows while it is read
            raise RunError(f"{self.path}: more than the {MAX_TIMESERIES_BYTES} bytes read at most")
        return line

    def __iter__(self):
        limit = MAX_LINE_BYTES + 1
        n = len(self.header)
        try:
            for line in iter(lambda: self._readline(limit), b""):
                if not line.endswith(b"\n"):
                    if len(line) >= limit:  # too long: drop it, up to its end
                        self.dropped += 1
                        while line and not line.endswith(b"\n"):
                            line = self._readline(limit)
                        continue
                    if line.strip(b"\x00"):  # the last line, cut off (NULs alone: power-loss padding)
                        self.truncated = True
                        self.dropped += 1
                    break
                body = line[:-1]
                if b"\x00" in body:
                    if body.strip(b"\x00"):
                        self.dropped += 1
                    continue
                try:
                    text = body.decode("utf-8")
                except UnicodeDecodeError:
                    self.dropped += 1
                    continue
                if text.endswith("\r"):
                    text = text[:-1]
                if '"' in text:
                    try:
                        fields = next(csv.reader([text]), [])
                    except csv.Error:
                        self.dropped += 1
                        continue
                else:
                    fields = text.split(",")
                if len(fields) != n:
                    self.dropped += 1
                    continue
                yield fields, text
        finally:
            self.fh.close()


def _parse(path: Path) -> tuple[list[str], list[list[str]], int, bool]:
    lines = _Lines(path)
    rows = [fields for fields, _ in lines]
    return lines.header, rows, lines.dropped, lines.truncated


def _columns(header: list[str], rows: list[list[str]]) -> tuple[dict[str, np.ndarray], list[list[str]], int]:
    """Convert to arrays; rows with an unparsable number are dropped."""
    num_idx = [i for i, c in enumerate(header) if c not in STRING_COLUMNS]
    bad = 0
    if rows:
        table = np.array(rows, dtype=object)
        try:
            nums = table[:, num_idx].astype(float) if num_idx else np.empty((len(rows), 0))
        except ValueError:
            keep = []
            for r in rows:
                try:
                    [float(r[i]) for i in num_idx]
                    keep.append(r)
                except ValueError:
                    bad += 1
            rows = keep
            table = np.array(rows, dtype=object) if rows else np.empty((0, len(header)), dtype=object)
            nums = table[:, num_idx].astype(float) if rows else np.empty((0, len(num_idx)))
    else:
        table = np.empty((0, len(header)), dtype=object)
        nums = np.empty((0, len(num_idx)))
    cols: dict[str, np.ndarray] = {}
    j = 0
    for i, c in enumerate(header):
        if c in STRING_COLUMNS:
            cols[c] = table[:, i].astype(str) if len(rows) else np.empty(0, dtype=str)
        else:
            cols[c] = nums[:, j].copy()
            j += 1
    return cols, rows, bad


def read_timeseries(path: str | Path) -> tuple[list[str], dict[str, np.ndarray], int]:
    """Read ``timeseries.csv`` (or any CSV the log wrote).

    Row by row: the numbers go straight into one float64 buffer, so the memory it takes is
    the columns' (8 bytes a value), not the rows' as Python strings (about 70 bytes a value:
    a 20,000-row log took 95 MB more peak memory read that way, the summary at the end of
    every flight among them; issue 16).

    Returns
    -------
    (header, columns, dropped)
        The header, column -> ndarray, and the number of lines dropped (a row with an
        unparsable number is dropped, as by :func:`read_run`).

    Raises
    ------
    RunError
        Missing or empty file.
    """
    from array import array

    lines = _Lines(Path(path))
    header = lines.header
    num_idx = [i for i, c in enumerate(header) if c not in STRING_COLUMNS]
    str_idx = [i for i, c in enumerate(header) if c in STRING_COLUMNS]
    nums = array("d")
    strs: list[list[str]] = [[] for _ in str_idx]
    intern: dict[str, str] = {}
    bad = 0
    for fields, _ in lines:
        try:
            values = [float(fields[i]) for i in num_idx]
        except ValueError:
            bad += 1
            continue
        nums.extend(values)
        for col, i in zip(strs, str_idx):
            v = fields[i]
            col.append(intern.setdefault(v, v))
    table = np.frombuffer(nums, dtype=float).reshape(-1, len(num_idx)) if num_idx else None
    cols: dict[str, np.ndarray] = {}
    j = k = 0
    rows = len(strs[0]) if strs else (table.shape[0] if table is not None else 0)
    for c in header:
        if c in STRING_COLUMNS:
            cols[c] = np.array(strs[k], dtype=str) if rows else np.empty(0, dtype=str)
            k += 1
        else:
            cols[c] = table[:, j].copy()
            j += 1
    return header, cols, lines.dropped + bad


def _json(path: Path) -> dict | None:
    """A JSON object file, or None (missing, not a regular file, too large, not JSON, not an
    object)."""
    try:
        with _open_regular(path, MAX_SIDE_FILE_BYTES) as fh:
            data = json.loads(fh.read(MAX_SIDE_FILE_BYTES).decode("utf-8"))
    except (OSError, ValueError, RecursionError, RunError):
        return None
    return data if isinstance(data, dict) else None


def _gaps(summary: dict | None) -> list[tuple[float, float, int]]:
    out = []
    for g in (summary or {}).get("log_gaps") or []:
        try:
            a, b, n = g
            out.append((float("nan") if a is None else float(a), float("nan") if b is None else float(b), int(n)))
        except (TypeError, ValueError):
            continue
    return out


def _run_folder(run: str | Path) -> tuple[Path, Path]:
    """The run folder and its ``timeseries.csv`` (a folder or its timeseries.csv given), or
    :class:`RunError` saying why it is not a run folder."""
    p = Path(run)
    try:
        if p.is_file() and p.name == "timeseries.csv":
            p = p.parent
        if not p.exists():
            raise RunError(f"{p}: no such folder (not a run folder)")
        if not p.is_dir():
            raise RunError(f"{p}: not a folder (not a run folder)")
        ts = p / "timeseries.csv"
        if not ts.exists():
            raise RunError(f"{p}: no timeseries.csv (not a run folder)")
    except OSError as exc:  # e.g. a name too long, a loop of symlinks
        raise RunError(f"{p}: cannot be read: {_oserr(exc)}") from None
    return p, ts


def read_run(run: str | Path, load_config: bool = True) -> Run:
    """Read a run folder written by :class:`~offboard.flight.log.FlightLog`.

    Parameters
    ----------
    run : path
        The folder (or its ``timeseries.csv``).
    load_config : bool
        Load ``flight.toml`` again (without the airframe) for the metrics.

    Raises
    ------
    RunError
        Not a folder with a readable ``timeseries.csv``.
    """
    p, ts = _run_folder(run)
    header, rows, dropped, truncated = _parse(ts)
    cols, rows, bad = _columns(header, rows)
    out = Run(path=p, header=header, columns=cols, raw_rows=rows, dropped=dropped + bad,
              truncated=truncated, meta=_json(p / "meta.json"), summary=_json(p / "summary.json"))
    out.gaps = _gaps(out.summary)
    try:
        with _open_regular(p / "events.log", MAX_SIDE_FILE_BYTES) as fh:
            out.events = fh.read(MAX_SIDE_FILE_BYTES).decode("utf-8", errors="replace").splitlines()
    except (OSError, RunError):
        out.events = []
    if load_config and (p / "flight.toml").is_file():
        from .config import load_flight

        try:
            out.config = load_flight(p / "flight.toml", load_airframe=False)
        except Exception as exc:  # FlightFileError, or anything a damaged file provokes
            out.config_error = " ".join(str(exc).split()) or type(exc).__name__
    return out


def experiment_time(run: Run) -> float | None:
    """Flight time (s, the ``t`` column) of the first row of the experiment phase, or None."""
    from .metrics import experiment_mask

    t = run.columns.get("t")
    if t is None or t.size == 0:
        return None
    mask = experiment_mask(run.columns.get("phase"), t.size) if "phase" in run.columns else None
    if mask is None or not mask.any():
        return None
    return float(t[np.argmax(mask)])


def export_csv(run: str | Path | Run, out: str | Path | None = None) -> Path:
    """Write the run's time series as CSV: the DESIGN.md columns first, then the extras.

    Parameters
    ----------
    run : path or Run
        The run folder (possibly cut off by a crash).
    out : path, optional
        Output file (default ``<run>/<run folder name>.csv``).

    Returns
    -------
    Path
        The CSV written (one row per control step, as logged).
    """
    if isinstance(run, Run):
        folder, header, source = run.path, run.header, None
    else:  # streamed from the file: the rows are never all in memory (issue 16)
        folder, ts = _run_folder(run)
        source = _Lines(ts)
        header = source.header
    dest = Path(out) if out is not None else folder / f"{folder.name}.csv"
    order = list(DESIGN_COLUMNS) + [c for c in header if c not in DESIGN_COLUMNS]
    index = {c: i for i, c in enumerate(header)}
    fill = {c: ("" if c in STRING_COLUMNS else "nan") for c in order}
    picks = [index.get(c) for c in order]
    num_idx = [i for i, c in enumerate(header) if c not in STRING_COLUMNS]
    verbatim = order == header  # the log's own order: a row is written as the log wrote it
    src = folder / "timeseries.csv"
    try:
        same = dest.exists() and os.path.samefile(dest, src)
    except OSError:
        same = False
    if same:
        if source is not None:
            source.fh.close()
        raise RunError(f"{dest}: is the run's own timeseries.csv: not overwritten")
    tmp = dest.with_name(dest.name + ".tmp")
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(order)
            if source is None:
                for row in run.raw_rows:
                    w.writerow([row[i] if i is not None else fill[c] for c, i in zip(order, picks)])
            else:
                for row, text in source:
                    try:  # what read_run accepts: every number parses
                        for i in num_idx:
                            float(row[i])
                    except ValueError:
                        continue
                    if verbatim and '"' not in text and "\r" not in text:
                        fh.write(text)
                        fh.write("\n")
                    else:
                        w.writerow([row[i] if i is not None else fill[c] for c, i in zip(order, picks)])
        tmp.replace(dest)
    except BaseException:  # a full disk: no half-written file left behind, the old one kept
        if source is not None:
            source.fh.close()
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    return dest
