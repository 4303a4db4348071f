"""``offboard sim``: the in-process rigid-body simulation of chapter 5.

::

    offboard sim flights/rigidbody_spinup.toml [--out DIR] [--variants a,b] [--no-plots] [--jobs N]

Runs the variants of the scenario file (:mod:`offboard.sim.rigidbody`), in parallel processes
when more than one core is available, prints a table of indices, writes ``DIR/<variant>.csv``
(columns :data:`offboard.sim.rigidbody.COLUMNS`), ``DIR/indices.json``, a copy of the scenario
file and the PNG figures 5.2-5.15, and prints the output folder as the last line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from offboard.cli import CommandError

__all__ = ["register", "run", "format_table"]

#: (index key, column title, format) of the printed table.
_TABLE = (
    ("t_05", "t<0.05 s", "{:8.2f}"),
    ("t_01", "t<0.01 s", "{:8.2f}"),
    ("att_final", "final", "{:9.2e}"),
    ("att_peak_step", "peak>t_step", "{:11.4f}"),
    ("t_rec_01", "recover s", "{:9.2f}"),
    ("tau_peak", "tau_peak Nm", "{:11.2f}"),
    ("d1", "d_th1 rad", "{:9.3f}"),
    ("d2", "d_th2 rad", "{:9.3f}"),
    ("d3", "d_th3 rad", "{:9.3f}"),
)


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``sim`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "sim",
        help="in-process simulation (chapter 5 rigid body)",
        description="Chapter 5 of the thesis: hierarchical and geodesic attitude control of an ideal "
        "rigid body (J = diag(1, 2, 3)); writes one CSV per variant, indices and figures 5.2-5.15.",
    )
    p.add_argument("scenario", help="scenario file (TOML), e.g. flights/rigidbody_spinup.toml")
    p.add_argument("--out", metavar="DIR", help="output folder (default: logs/chapter5-<UTC time>/)")
    p.add_argument(
        "--variants",
        metavar="A,B",
        help="comma-separated subset of the variants (default: the scenario's run.variants)",
    )
    p.add_argument("--no-plots", action="store_true", help="do not draw the PNG figures")
    p.add_argument(
        "--jobs",
        type=int,
        default=None,
        metavar="N",
        help="parallel processes (default: min(2, CPUs, variants))",
    )
    p.set_defaults(func=run)
    return p


def format_table(rows: dict[str, dict[str, float]]) -> str:
    """The index table printed by ``offboard sim`` (one line per variant)."""
    name_w = max([len("variant")] + [len(v) for v in rows])
    head = "variant".ljust(name_w) + "  " + "  ".join(title.rjust(len(fmt.format(0.0))) for _, title, fmt in _TABLE)
    lines = [head, "-" * len(head)]
    for variant, idx in rows.items():
        cells = []
        for key, _, fmt in _TABLE:
            x = idx[key]
            width = len(fmt.format(0.0))
            cells.append(("never" if key.startswith("t_") else "nan").rjust(width) if math.isnan(x) else fmt.format(x))
        lines.append(variant.ljust(name_w) + "  " + "  ".join(cells))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``offboard sim``; returns the exit code (user errors raise :class:`CommandError`)."""
    from offboard.sim import rigidbody

    try:
        scenario = rigidbody.load_scenario(args.scenario)
    except rigidbody.ScenarioError as exc:
        raise CommandError(str(exc)) from None

    if args.variants:
        variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
        unknown = [v for v in variants if v not in rigidbody.VARIANTS]
        if unknown or not variants:
            what = f"unknown variant {unknown[0]!r}" if unknown else "empty list"
            raise CommandError(f"--variants: {what} (known: {', '.join(rigidbody.VARIANTS)})")
        variants = tuple(dict.fromkeys(variants))
    else:
        variants = scenario.variants
    if args.jobs is not None and args.jobs < 1:
        raise CommandError(f"--jobs must be >= 1, got {args.jobs}")

    if args.out:
        out = Path(args.out)
    else:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        out = Path("logs") / f"chapter5-{stamp}"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CommandError(f"--out {out}: cannot create the folder: {exc.strerror or exc}") from None

    jobs = min(args.jobs or min(2, os.cpu_count() or 1), len(variants))
    t0 = time.perf_counter()
    results = rigidbody.simulate_all(scenario, variants, jobs)
    t_sim = time.perf_counter() - t0

    stride = scenario.output_stride
    table: dict[str, dict[str, float]] = {}
    for v, res in results.items():
        rigidbody.write_csv(res, out / f"{v}.csv", stride)
        table[v] = rigidbody.indices(res, scenario)
    with (out / "indices.json").open("w", encoding="utf-8") as fh:
        json.dump(
            {
                "scenario": scenario.source,
                "dt_s": scenario.dt,
                "csv_rate_hz": scenario.output_rate,
                "indices": {v: {k: (None if math.isnan(x) else x) for k, x in idx.items()} for v, idx in table.items()},
            },
            fh,
            indent=2,
        )
    try:
        shutil.copyfile(scenario.source, out / "scenario.toml")
    except shutil.SameFileError:
        pass

    figures = []
    if not args.no_plots:
        from offboard.control.outer_loop import GeodesicOuterLoop

        geo = GeodesicOuterLoop(k2=scenario.k2, k_max=scenario.k_max, k_min=scenario.k_min, n=scenario.n)
        figures = rigidbody.plot_figures(results, scenario, out, k_of_psi=lambda psi: float(geo.k(psi)))

    print(
        f"chapter 5 rigid body: {len(variants)} variant(s), {scenario.duration:g} s at dt = {scenario.dt * 1e3:g} ms, "
        f"{t_sim:.1f} s wall on {jobs} process(es); att_err < 0.05 / 0.01 are first crossings"
    )
    print(format_table(table))
    print(f"wrote {len(results)} CSV file(s) at {scenario.output_rate:g} Hz, indices.json, {len(figures)} figure(s)")
    print(out)
    sys.stdout.flush()
    return 0
