"""``offboard compare``: fly flights under several settings on the mock FCU, side by side.

::

    offboard compare FLIGHT.toml [FLIGHT.toml ...] [--law hierarchical,geodesic]
                     [--feedforward on,off] [--saturation 0.7,1.0] [--integrator antx,px4]
                     [--gains F1,F2] [--set KEY=VALUE ...] [--jobs N] [--out DIR]

Flies the cartesian product of the flights and the listed values (each one ``offboard fly
FLIGHT --mock --lockstep``, up to ``--jobs`` at a time), shows one line per finished run and a
live counter on stderr, then prints the table of the metrics of each run (from its
``summary.json``: yaw overshoot (6.6), max |x - x_d| (6.7), mean / RMS position error (6.2),
rotor saturation time, most rotors saturated at once) and writes ``DIR/compare.md``,
``DIR/compare.json`` and overlaid figures per flight (``DIR/figures/<flight>_<kind>.png``: attitude,
attitude error, trajectory, position error, rotor thrust; one curve per combination). The
last line printed is ``DIR``. Exit code 0 when every run completed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from offboard.cli import CommandError

__all__ = ["register", "run"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``compare`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "compare",
        help="fly flights with several laws / settings on the mock, side by side",
        description="Fly each flight file with every combination of the listed settings on the mock FCU "
        "(offboard fly --mock --lockstep, in parallel), then print and save a side-by-side table of the "
        "metrics and overlaid figures per flight. A setting not listed keeps the flight file's value.",
    )
    p.add_argument("flights", nargs="+", metavar="FLIGHT.toml", help="flight files, e.g. flights/yaw30.toml")
    p.add_argument("--law", metavar="L1,L2", help="control laws: hierarchical,geodesic")
    p.add_argument("--feedforward", metavar="on,off", help="feedforward of the command filter: on, off or on,off")
    p.add_argument("--saturation", metavar="S1,S2", help="mock rotor saturation (fraction of T_max), e.g. 0.7,1.0")
    p.add_argument("--integrator", metavar="I1,I2",
                   help="mock rate-controller integrator: antx (clamp only) and/or px4 (PX4 anti-windup)")
    p.add_argument("--gains", metavar="F1,F2",
                   help="gains files from `offboard tune`; 'none' keeps the flight file's gains. Each file's K_r "
                   "replaces the flight's (hierarchical law) and its rate PID: in body-rate mode the mock is started "
                   "with the file's [px4] rate parameters (MC_ROLLRATE_P ..., as `offboard params push` sets them on "
                   "a vehicle), in torque mode its Kp Ki Kd N run in offboard's inner loop")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="edit a flight-file key for every run (repeatable), e.g. --set flight.duration=4 "
                   "--set trajectory.steps[0].yaw_deg=0")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="flights at a time (default: the number of cores)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: logs/compare-<UTC time>/)")
    p.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``offboard compare``; returns the exit code (user errors raise :class:`CommandError`)."""
    from offboard.analysis import compare as cmp

    try:
        laws = cmp.parse_list(args.law, "--law")
        ff = cmp.parse_bool_list(args.feedforward, "--feedforward")
        sat = cmp.parse_list(args.saturation, "--saturation", float)
        integ = cmp.parse_list(args.integrator, "--integrator", choices=cmp.INTEGRATORS)
        gains = cmp.parse_list(args.gains, "--gains")
        sets = [cmp.parse_set(s) for s in args.sets]
    except cmp.CompareError as exc:
        raise CommandError(str(exc)) from None
    if sat is not None and any(not 0.0 < s <= 1.0 for s in sat):
        raise CommandError(f"--saturation: each value must be in (0, 1], got {args.saturation!r}")
    if gains is not None:
        gains = [None if g.lower() == "none" else g for g in gains]
        missing = [g for g in gains if g is not None and not Path(g).is_file()]
        if missing:
            raise CommandError(f"--gains: no such file: {missing[0]}")
    if args.jobs is not None and args.jobs < 1:
        raise CommandError(f"--jobs must be >= 1, got {args.jobs}")
    stems = [Path(f).stem for f in args.flights]
    if len(set(stems)) != len(stems):
        raise CommandError("two flight files with the same name: " + ", ".join(stems))

    out = Path(args.out) if args.out else Path("logs") / f"compare-{cmp.utc_stamp()}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from None

    specs = cmp.product(args.flights, law=laws, feedforward=ff, saturation=sat, integrator=integ,
                        gains=gains, sets=sets)
    try:
        tasks = [cmp.prepare(s, out) for s in specs]
    except cmp.CompareError as exc:
        raise CommandError(str(exc)) from None
    jobs = min(args.jobs or os.cpu_count() or 1, len(tasks))
    t0 = time.monotonic()
    runs, _ = cmp.fly_all(tasks, jobs, progress=not args.quiet)
    wall = time.monotonic() - t0

    figures: dict[str, list[Path]] = {}
    if not args.no_figures:
        groups: dict[str, list] = {}
        for r in runs:
            groups.setdefault(r.spec.group, []).append(r)
        for group, rs in groups.items():
            curves = [(r.spec.label, r.run_dir, r.task.settings["saturation"]) for r in rs if r.run_dir is not None]
            figures[group] = cmp.plot_overlays(curves, out / "figures", group, title=f"{group}: offboard compare")

    md, js = cmp.write_outputs(runs, out, figures, command=["offboard", "compare", *sys.argv[2:]],
                               wall_s=wall, jobs=jobs)
    print(f"{len(runs)} run(s), {wall:.1f} s wall on {jobs} process(es)")
    print(cmp.table_text(runs))
    n_fig = sum(len(v) for v in figures.values())
    print(f"wrote {md}, {js.name}, {n_fig} figure(s)")
    print(out)
    sys.stdout.flush()
    return 0 if all(r.ok for r in runs) else 1
