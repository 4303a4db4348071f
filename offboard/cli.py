"""The ``offboard`` command: a thin dispatcher over the subcommand modules.

Each subcommand lives in ``offboard/commands/<name>.py`` and provides
``register(subparsers) -> argparse.ArgumentParser``; the parser's ``func`` default
is called with the parsed arguments and returns the process exit code. Modules are
imported only when their subcommand runs, so ``offboard check`` does not pay for
matplotlib or MAVSDK.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from offboard import __version__

#: subcommand name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("offboard.commands.sim", "in-process simulation (chapter 5 rigid body)"),
    "fly": ("offboard.commands.fly", "fly a flight file against PX4 or the mock FCU"),
    "check": ("offboard.commands.check", "validate a flight file without flying"),
    "export": ("offboard.commands.export", "export a flight log to CSV"),
    "plot": ("offboard.commands.plot", "plot a flight log as PNG figures"),
    "tune": ("offboard.commands.tune", "mixed-sensitivity H-infinity tuning of the gains"),
    "params": ("offboard.commands.params", "push / pull PX4 parameters over MAVLink"),
    "relay": ("offboard.commands.relay", "fault-injecting UDP relay between a vehicle and a MAVLink client"),
    "compare": ("offboard.commands.compare", "fly flights with several laws / settings on the mock, side by side"),
    "report": ("offboard.commands.report", "regenerate docs/results.md (chapters 5 and 6 against the thesis)"),
    "identify": ("offboard.commands.identify", "identify the per-axis torque -> rate plant from a flight log (PBSID)"),
    "campaign": ("offboard.commands.campaign",
                 "seeded Monte Carlo robustness campaign (gain sets x dispersed vehicles, pool or Ray)"),
}


class CommandError(Exception):
    """A user-facing error: printed as one line, exit code 2, no traceback."""


def _available() -> dict[str, str]:
    out = {}
    for name, (mod, _) in SUBCOMMANDS.items():
        if importlib.util.find_spec(mod) is not None:
            out[name] = mod
    return out


def build_parser(argv_command: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="offboard",
        description="ANT-X offboard: the thesis's hierarchical / geodesic attitude law on a companion computer.",
    )
    parser.add_argument("--version", action="version", version=f"offboard {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    available = _available()
    for name, (mod, help_) in SUBCOMMANDS.items():
        if name not in available:
            continue
        if argv_command is None or argv_command == name:
            importlib.import_module(mod).register(sub)
        else:
            sub.add_parser(name, help=help_)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``offboard`` command; returns its exit code.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (without the program name): the command is run in this process and its
        exit code returned, as a library call. None (the ``offboard`` console script,
        ``python -m offboard``): the process's own command line, and the process ends here
        once the command returned (:func:`offboard.runtime.process_exit.leave`: no interpreter
        teardown, 0.1-0.15 s of CPU, issue 16).
    """
    if argv is None:  # the process's own entry point: one BLAS thread unless the user set it
        from offboard.runtime.blas_threads import default_one_thread

        default_one_thread()
    code = _run(sys.argv[1:] if argv is None else argv)
    if argv is None:
        from offboard.runtime.process_exit import leave

        leave(code)
    return code


def _run(argv: list[str]) -> int:
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except CommandError as exc:
        print(f"offboard {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"offboard {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    # Run as ``python -m offboard.cli`` this file is ``__main__``: dispatch through the
    # importable module so that ``CommandError`` raised by subcommands is the class caught.
    from offboard.cli import main as _main

    sys.exit(_main())
