"""``offboard check``: validate a flight file without flying.

::

    offboard check FLIGHT.toml [FLIGHT.toml ...] [--law LAW] [--no-feedforward] [--gains FILE] ... [--keys]

Reads each file with the same overrides as ``offboard fly``, prints a short summary of the
resolved configuration (law, gains, rates, trajectory) and ``FILE: OK``; a refused file prints
one line ``offboard check: error: FILE: KEY: REASON``. The exit code is 0 when every file is
valid, 2 when any is refused (``offboard check flights/*.toml``). Warnings (e.g. Proposition
2.2's distinct eigenvalues, which Table 6.4's ``(3, 3, 17)`` does not have) go to stderr.
A file without a ``[flight]`` table that is a chapter 5 scenario (a ``[run]`` table, for
``offboard sim``) or a tuning file (``[roll]``, for ``offboard tune``) is validated as one.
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
    p.add_argument("flight", nargs="*", help="flight file(s) (TOML), e.g. flights/yaw135.toml")
    p.add_argument("--keys", action="store_true", help="print the documentation of every key and exit")
    p.add_argument("--markdown", action="store_true", help="with --keys: as the markdown table of "
                   "docs/flight_schema.md")
    add_override_arguments(p)
    p.set_defaults(func=run)
    return p


def _other_kind(path: str) -> str | None:
    """``"scenario"`` / ``"tuning"`` for a readable TOML file without ``[flight]`` that is one."""
    from offboard.files.userfile import UserFileError, read_toml

    try:
        doc = read_toml(path, "flight")
    except UserFileError:
        return None  # load_flight says why
    if "flight" in doc:
        return None
    if "run" in doc:
        return "scenario"
    if "roll" in doc:
        return "tuning"
    return None


def _check_other(path: str, kind: str) -> str:
    """Validate a scenario or tuning file; the ``OK`` line (CommandError when refused)."""
    if kind == "scenario":
        from offboard.sim.rigidbody import ScenarioError, load_scenario

        try:
            load_scenario(path)
        except ScenarioError as exc:
            raise CommandError(" ".join(str(exc).split())) from None
        return f"{path}: OK (a chapter 5 scenario for offboard sim)"
    from offboard.tuning.config import TuningError, load_tuning

    try:
        load_tuning(path)
    except TuningError as exc:
        raise CommandError(" ".join(str(exc).split())) from None
    return f"{path}: OK (a tuning file for offboard tune)"


def _check_one(path: str, args: argparse.Namespace) -> None:
    from offboard.flight.config import FlightFileError, load_flight, overrides_from_args

    kind = _other_kind(path)
    if kind is not None:
        print(_check_other(path, kind))
        return
    try:
        cfg = load_flight(path, overrides_from_args(args))
    except FlightFileError as exc:
        raise CommandError(" ".join(str(exc).split())) from None
    for w in cfg.warnings:
        print(f"offboard check: {w}", file=sys.stderr)
    print(cfg.summary())
    print(f"{path}: OK")


def run(args: argparse.Namespace) -> int:
    """Validate each of ``args.flight``; return the exit code (0 all valid, 2 one refused)."""
    from offboard.flight.config import keys_markdown, keys_text

    if args.keys:
        print(keys_markdown() if args.markdown else keys_text())
        return 0
    if not args.flight:
        raise CommandError("a flight file is required (or --keys)")
    if len(args.flight) == 1:
        _check_one(args.flight[0], args)
        return 0
    refused = 0
    for path in args.flight:
        try:
            _check_one(path, args)
        except CommandError as exc:  # one line per refused file, then the next file
            print(f"offboard check: error: {exc}", file=sys.stderr)
            refused += 1
        sys.stdout.flush()
    return 2 if refused else 0
