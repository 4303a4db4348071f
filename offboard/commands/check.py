"""``offboard check``: validate a flight file without flying.

::

    offboard check FLIGHT.toml [--law LAW] [--no-feedforward] [--gains FILE] ... [--keys]

Reads the file with the same overrides as ``offboard fly``, prints a short summary of the
resolved configuration (law, gains, rates, trajectory) and exits 0; a refused file prints one
line ``offboard check: error: FILE: KEY: REASON`` and exits 2. Warnings (e.g. Proposition 2.2's
distinct eigenvalues, which Table 6.4's ``(3, 3, 17)`` does not have) go to stderr.
``--keys`` prints the documentation of every key instead (``--keys --markdown``: the table of
``docs/flight_schema.md``).
"""

from __future__ import annotations

import argparse
import sys

from offboard.cli import CommandError

__all__ = ["register", "run"]


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``check`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    from offboard.flight.config import add_override_arguments, keys_text

    p = subparsers.add_parser(
        "check",
        help="validate a flight file without flying",
        description="Validate a flight file (and the overrides `offboard fly` would apply) without "
        "flying: print the resolved configuration and exit 0, or one error line and exit 2.",
        epilog=keys_text(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("flight", nargs="?", help="flight file (TOML), e.g. flights/yaw135.toml")
    p.add_argument("--keys", action="store_true", help="print the documentation of every key and exit")
    p.add_argument("--markdown", action="store_true", help="with --keys: as the markdown table of "
                   "docs/flight_schema.md")
    add_override_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Validate ``args.flight``; return the exit code (0 valid, 2 refused via CommandError)."""
    from offboard.flight.config import (FlightFileError, keys_markdown, keys_text, load_flight,
                                        overrides_from_args)

    if args.keys:
        print(keys_markdown() if args.markdown else keys_text())
        return 0
    if not args.flight:
        raise CommandError("a flight file is required (or --keys)")
    try:
        cfg = load_flight(args.flight, overrides_from_args(args))
    except FlightFileError as exc:
        raise CommandError(" ".join(str(exc).split())) from None
    for w in cfg.warnings:
        print(f"offboard check: {w}", file=sys.stderr)
    print(cfg.summary())
    print(f"{args.flight}: OK")
    return 0
