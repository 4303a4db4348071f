"""``offboard export``: a flight log (run folder) to CSV.

::

    offboard export RUN [--csv] [--out FILE] [--metrics]
    offboard export FLIGHT.ulg [--csv] [--out FILE]

A ULog (PX4's, or the ``flight.ulg`` of a run folder) becomes the same columns
(:func:`offboard.flight.ulog.ulog_to_csv`: one row per ``vehicle_angular_velocity`` sample, the
other topics sampled and held), by default into ``FLIGHT/timeseries.csv`` beside it, a folder
``offboard plot`` draws; a missing state topic is one line naming it, exit 2; a missing optional
topic is a note and NaN columns.

Reads ``RUN/timeseries.csv`` (also one cut off by a crash: a truncated last line is dropped,
``summary.json`` may be missing) and writes a CSV with the DESIGN.md columns first
(``t, x, y, z, ..., motor4, mode``) and the extra columns after; the CSV's path is the last
line printed. ``--metrics`` also prints the indices of chapter 6 (Eq. (6.2), (6.6), (6.7),
rotor saturation) recomputed from the log, as JSON.

Rows the log could not write (a full disk) are named on stderr by their time range; the CSV
holds the rows that were written, each whole. A file that is not a flight log's time series
(binary, UTF-16, one huge line, a FIFO or a device, too large) is one line and exit 2; nothing
is overwritten.
"""

from __future__ import annotations

import argparse
import json
import sys

from offboard.cli import CommandError

__all__ = ["register", "run", "gaps_note"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``export`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "export",
        help="export a flight log to CSV",
        description="Export a run folder logs/<flight>-<UTC time>/ (also a crashed one) or a PX4 ULog to "
        "CSV: the DESIGN.md columns first, extras after. The CSV's path is printed as the last line.",
    )
    p.add_argument("run", help="run folder, e.g. logs/yaw135-20260101T120000Z, or a ULog (PX4's or a run "
                   "folder's flight.ulg): its CSV goes to ULOG_STEM/timeseries.csv, a folder offboard plot takes")
    p.add_argument("--csv", action="store_true", help="CSV output (the only format; the default)")
    p.add_argument("--out", metavar="FILE", help="output file (default RUN/<run name>.csv)")
    p.add_argument("--metrics", action="store_true",
                   help="also print the chapter 6 indices recomputed from the log (JSON)")
    p.set_defaults(func=run)
    return p


def _run_ulog(args: argparse.Namespace) -> int:
    """``offboard export FLIGHT.ulg --csv``: a ULog (PX4's or ours) to our CSV columns."""
    from offboard.flight.ulog import ULogError, ulog_to_csv

    if args.metrics:
        raise CommandError(f"{args.run}: --metrics: only for a run folder (export the ULog, then "
                           "offboard export the folder written)")
    try:
        path, rows, missing = ulog_to_csv(args.run, args.out)
    except ULogError as exc:
        raise CommandError(str(exc)) from None
    except OSError as exc:
        raise CommandError(f"cannot write {args.out or 'the CSV'}: {exc}") from None
    if missing:
        print(f"offboard export: note: {args.run}: topics {', '.join(missing)}: missing (their columns are NaN)",
              file=sys.stderr)
    print(f"{rows} rows (one per vehicle_angular_velocity sample), from {args.run}")
    print(path)
    return 0


def run(args: argparse.Namespace) -> int:
    """Export ``args.run``; return 0 (errors raise CommandError)."""
    from offboard.flight.export import RunError, export_csv, read_run
    from offboard.flight.ulog import is_ulog

    if is_ulog(args.run):
        return _run_ulog(args)

    try:
        r = read_run(args.run, load_config=args.metrics)
    except RunError as exc:
        raise CommandError(str(exc)) from None
    ts = r.path / "timeseries.csv"
    if r.rows == 0 and r.dropped:
        raise CommandError(f"{ts}: no readable row ({r.dropped} damaged line(s) dropped): not a flight log")
    if r.truncated or r.dropped:
        print(f"offboard export: note: {r.dropped} incomplete line(s) dropped"
              + (" (the log ends mid-line: the writer stopped while writing)" if r.truncated else ""),
              file=sys.stderr)
    if r.summary is None:
        print("offboard export: note: no summary.json (the flight did not end normally)", file=sys.stderr)
    note = gaps_note(r)
    if note:
        print(f"offboard export: note: {note}", file=sys.stderr)
    if args.metrics:
        from offboard.flight.metrics import summarize

        if r.config_error:
            print(f"offboard export: note: flight.toml refused ({r.config_error}); "
                  "yaw steps taken from the yaw_sp column", file=sys.stderr)
        sat = None
        if r.config is not None and r.meta is not None and not r.meta.get("mock", True):
            af = r.meta.get("airframe")
            sat = af.get("rotors", {}).get("saturation") if isinstance(af, dict) else None
            sat = sat if isinstance(sat, (int, float)) and not isinstance(sat, bool) else None
        try:
            metrics = summarize(r.columns, r.config, saturation=sat)
        except Exception as exc:  # hostile values must not end in a traceback
            raise CommandError(f"{ts}: the indices cannot be computed: {type(exc).__name__}: {exc}") from None
        print(json.dumps(metrics, indent=2, default=str))
    try:
        path = export_csv(r, args.out)
    except RunError as exc:
        raise CommandError(str(exc)) from None
    except OSError as exc:
        raise CommandError(f"cannot write {args.out or 'the CSV'}: {exc}") from None
    print(f"{r.rows} rows, {len(r.header)} columns")
    print(path)
    return 0


def gaps_note(r) -> str | None:
    """One line on the rows the writer could not write (``Run.gaps``), or None."""
    if not r.gaps:
        return None
    lost = sum(n for _, _, n in r.gaps)
    spans = ", ".join(f"t = {a:.3f} .. {b:.3f} s ({n})" for a, b, n in r.gaps[:5])
    more = f" and {len(r.gaps) - 5} more" if len(r.gaps) > 5 else ""
    return (f"{lost} rows were not logged (the log disk refused them; the CSV has a hole there): "
            f"{spans}{more}")
