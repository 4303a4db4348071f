"""Read a run folder (also one cut off by a crash) and export its time series to CSV.

:func:`read_timeseries` tolerates what a killed writer leaves: a last line without its newline
(dropped), NUL padding after a power loss (stripped), a line with the wrong number of fields or
an unparsable number (dropped and counted). :func:`read_run` adds ``flight.toml``,
``meta.json``, ``summary.json`` (None when missing) and ``events.log``. :func:`export_csv` writes
the DESIGN.md columns first, in their order (a column the log lacks is NaN), then the log's
other columns in the log's order; values are copied as the log wrote them (no re-rounding).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .log import DESIGN_COLUMNS, STRING_COLUMNS

__all__ = ["Run", "RunError", "read_timeseries", "read_run", "export_csv", "experiment_time"]


class RunError(ValueError):
    """A folder that is not a readable run (no ``timeseries.csv``, no header)."""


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

    @property
    def rows(self) -> int:
        return len(self.raw_rows)


def _parse(path: Path) -> tuple[list[str], list[list[str]], int, bool]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RunError(f"{path}: no such file") from None
    text = data.replace(b"\x00", b"").decode("utf-8", errors="replace")
    truncated = bool(text) and not text.endswith("\n")
    lines = text.split("\n")
    # split() leaves "" after the final newline; a truncated file leaves the partial line
    lines = lines[:-1]
    if not lines:
        raise RunError(f"{path}: empty (no header)")
    header = next(csv.reader([lines[0]]))
    n = len(header)
    rows: list[list[str]] = []
    dropped = 1 if truncated else 0
    for fields in csv.reader(lines[1:]):
        if len(fields) != n:
            dropped += 1
            continue
        rows.append(fields)
    return header, rows, dropped, truncated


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

    Returns
    -------
    (header, columns, dropped)
        The header, column -> ndarray, and the number of lines dropped.

    Raises
    ------
    RunError
        Missing or empty file.
    """
    header, rows, dropped, _ = _parse(Path(path))
    cols, _, bad = _columns(header, rows)
    return header, cols, dropped + bad


def _json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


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
    p = Path(run)
    if p.is_file() and p.name == "timeseries.csv":
        p = p.parent
    if not p.is_dir():
        raise RunError(f"{p}: not a run folder")
    ts = p / "timeseries.csv"
    if not ts.is_file():
        raise RunError(f"{p}: no timeseries.csv (not a run folder)")
    header, rows, dropped, truncated = _parse(ts)
    cols, rows, bad = _columns(header, rows)
    out = Run(path=p, header=header, columns=cols, raw_rows=rows, dropped=dropped + bad,
              truncated=truncated, meta=_json(p / "meta.json"), summary=_json(p / "summary.json"))
    try:
        out.events = (p / "events.log").read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        out.events = []
    if load_config and (p / "flight.toml").is_file():
        from .config import FlightFileError, load_flight

        try:
            out.config = load_flight(p / "flight.toml", load_airframe=False)
        except FlightFileError as exc:
            out.config_error = str(exc)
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
    r = run if isinstance(run, Run) else read_run(run, load_config=False)
    dest = Path(out) if out is not None else r.path / f"{r.path.name}.csv"
    order = list(DESIGN_COLUMNS) + [c for c in r.header if c not in DESIGN_COLUMNS]
    index = {c: i for i, c in enumerate(r.header)}
    fill = {c: ("" if c in STRING_COLUMNS else "nan") for c in order}
    picks = [index.get(c) for c in order]
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(order)
        for row in r.raw_rows:
            w.writerow([row[i] if i is not None else fill[c] for c, i in zip(order, picks)])
    tmp.replace(dest)
    return dest
