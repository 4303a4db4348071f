"""``offboard report``: regenerate docs/results.md (chapters 5 and 6 against the thesis).

::

    offboard report [--out docs/results.md] [--runs DIR] [--quick] [--jobs N]

Runs the chapter 5 simulation, the tuning and the chapter 6 flights on the mock (in parallel),
checks the direction of each comparison the thesis makes, and writes the Markdown report,
``results.json`` beside it (for every table cell: the file and key its number comes from) and
the figures in ``<its folder>/figures/results/`` (:mod:`offboard.analysis.report`). Prints the
comparisons with their pass / fail marks, the wall time and, as the last line, the report's
path. Exit code 0 when every run completed, 1 otherwise (the report is written either way).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from offboard.cli import CommandError

__all__ = ["register", "run"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``report`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "report",
        help="regenerate docs/results.md (chapters 5 and 6 against the thesis)",
        description="Run the chapter 5 simulation, the tuning of the default airframe and the chapter 6 "
        "flights on the mock FCU, then write docs/results.md: every table beside the thesis's numbers, the "
        "thesis's comparisons checked in direction (pass / fail from the numbers), the runs that isolate a "
        "direction that fails, and the same comparisons with PX4's rate-integrator anti-windup.",
    )
    p.add_argument("--out", metavar="FILE.md", help="the report (default: docs/results.md of the repository)")
    p.add_argument("--runs", metavar="DIR", help="where the runs go (default: logs/report-<UTC time>/)")
    p.add_argument("--quick", action="store_true",
                   help="a reduced set (yaw30 both laws, one circle pair, shorter flights) for tests")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="parallel processes (default: the cores)")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``offboard report``; returns the exit code (user errors raise :class:`CommandError`)."""
    from offboard.analysis import report

    if args.jobs is not None and args.jobs < 1:
        raise CommandError(f"--jobs must be >= 1, got {args.jobs}")
    if args.out is not None and Path(args.out).suffix.lower() != ".md":
        raise CommandError(f"--out: expected a .md file, got {args.out}")
    try:
        doc = report.generate(args.out, args.runs, quick=args.quick, jobs=args.jobs, progress=not args.quiet)
    except report.ReportError as exc:
        raise CommandError(str(exc)) from None
    for c in doc["checks"]:
        mark = {True: "pass", False: "FAIL", None: "n/a"}[c["pass"]]
        a, b = c["a"]["text"], c["b"]["text"]
        print(f"{c['id']:>4} [{c['integrator']:4}] {mark:4}  {a:>9} < {b:<9}  {c['claim']}")
    print(f"{len(doc['runs'])} flight(s), wall {doc['wall_s']:.0f} s on {doc['jobs']} process(es)"
          + ("" if doc["ok"] else "; some runs did not complete (see the report)"))
    print(doc["md"])
    sys.stdout.flush()
    return 0 if doc["ok"] else 1
