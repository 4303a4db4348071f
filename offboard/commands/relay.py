"""``offboard relay``: a fault-injecting UDP relay between a vehicle and a MAVLink client.

::

    offboard relay [--listen HOST:PORT] [--client HOST:PORT] [--vehicle HOST:PORT]
                   [--drop P] [--delay MS] [--jitter MS] [--duplicate P] [--reorder P] [--corrupt P]
                   [--cut-at S --cut-for S] [--down-X ... | --up-X ...] [--seed N]
                   [--stats-every S] [--duration S] [--json]

The vehicle sends to ``--listen`` (start the mock with ``--api-port`` that port, or point the
vehicle's MAVLink UDP output there); the relay forwards to the client's listening port
``--client`` (default 127.0.0.1:14540, so MAVSDK's ``udpin://0.0.0.0:14540`` and
``offboard fly --url udpin://0.0.0.0:14540`` need no change) and sends the client's answers back to the
vehicle's source address. Example, a rehearsal with 10 % loss and a 2 s cut at t = 20 s::

    mock-fcu --api-port 14640 &
    offboard relay --listen 127.0.0.1:14640 --client 127.0.0.1:14540 --drop 10% --cut-at 20 --cut-for 2

Every fault option X applies to both directions; ``--down-X`` (vehicle -> client, telemetry)
and ``--up-X`` (client -> vehicle, commands and setpoints) override it for one direction, e.g.
``--delay 50 --up-drop 0.2``. The counters of each direction are printed when the relay stops
(``--duration``, Ctrl-C or SIGTERM; exit code 0): the table on stdout (``--json``: JSON), the
banner and the ``--stats-every`` lines on stderr. The semantics of each fault are those of
:mod:`offboard.link.netem`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys

from offboard.cli import CommandError

__all__ = ["register", "run", "main", "faults_from_args", "relay_from_args", "FAULT_OPTIONS"]


def _probability(text: str) -> float:
    t = text.strip()
    try:
        v = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a probability: {text!r} (use 0.1 or 10%)") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"probability out of [0, 1] (0 %..100 %): {text!r}")
    return v


def _time_arg(text: str, name: str, unit: str) -> float:
    """A finite time >= 0 of an option, in ``unit`` (its ``name`` for the error)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of {name}: {text!r}") from None
    if not v >= 0.0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"a time >= 0 {unit} is required: {text!r}")
    return v


def _milliseconds(text: str) -> float:
    """An option in ms, as s."""
    return _time_arg(text, "milliseconds", "ms") * 1e-3


def _seconds(text: str) -> float:
    return _time_arg(text, "seconds", "s")


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"an integer >= 1 is required: {text!r}")
    return v


#: (option, Faults field, type, metavar, help); flags have type None. "cut-at"/"cut-for" are
#: collected into Faults.cuts.
FAULT_OPTIONS = (
    ("drop", "drop", _probability, "P", "drop probability (0.1 or 10%%)"),
    ("delay", "delay", _milliseconds, "MS", "added one-way delay, ms"),
    ("jitter", "jitter", _milliseconds, "MS", "delay spread: uniform in [delay - jitter, delay + jitter], ms"),
    ("duplicate", "duplicate", _probability, "P", "duplicate probability (copy sent right after)"),
    ("reorder", "reorder", _probability, "P", "probability to hold a datagram and send it after the next"),
    ("reorder-timeout", "reorder_timeout", _milliseconds, "MS",
     "longest hold of a reordered datagram when nothing follows, ms (default 200)"),
    ("corrupt", "corrupt", _probability, "P",
     "probability to flip bytes (payload / CRC: the receiver's MAVLink CRC rejects the frame)"),
    ("corrupt-bytes", "corrupt_bytes", _count, "N", "bytes flipped per corrupted datagram (default 1)"),
    ("corrupt-header", "corrupt_header", None, None,
     "let corruption hit the MAVLink framing bytes too (a stream parser may then lose the next frame)"),
    ("keep-order", "keep_order", None, None, "jitter never reorders (FIFO delay line)"),
    ("cut-at", None, _seconds, "S", "start of a full link cut, s after the relay started (repeatable)"),
    ("cut-for", None, _seconds, "S", "length of the cut(s), s (one value for all, or one per --cut-at)"),
)


def _add_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("link")
    g.add_argument("--listen", default="127.0.0.1:14640", metavar="HOST:PORT",
                   help="vehicle side: the vehicle sends here (mock-fcu --api-port PORT); port 0: a free "
                        "port (printed). Default 127.0.0.1:14640")
    g.add_argument("--client", default="127.0.0.1:14540", metavar="HOST:PORT",
                   help="where the client listens (MAVSDK udpin://0.0.0.0:14540); the downlink goes "
                        "there. Default 127.0.0.1:14540")
    g.add_argument("--vehicle", metavar="HOST:PORT",
                   help="the vehicle's address, for the uplink until the vehicle has sent something "
                        "(default: learned from its packets)")
    g.add_argument("--client-bind", metavar="HOST:PORT",
                   help="the relay's client side socket (default: a free port, on 127.0.0.1 for a "
                        "loopback --client, else on 0.0.0.0)")
    g.add_argument("--no-follow-client", dest="follow_client", action="store_false",
                   help="always send the downlink to --client, even after a client spoke from elsewhere")
    f = p.add_argument_group(
        "faults", "Each applies to both directions; --down-X (vehicle -> client) and --up-X "
        "(client -> vehicle) set X for one direction only (e.g. --up-drop 20%, --down-delay 50).")
    for opt, _field, typ, metavar, help_ in FAULT_OPTIONS:
        for prefix in ("", "down-", "up-"):
            dest = (prefix + opt).replace("-", "_")
            shown = help_ if not prefix else argparse.SUPPRESS
            if typ is None:
                f.add_argument(f"--{prefix}{opt}", dest=dest, action="store_const", const=True, default=None,
                               help=shown)
            elif opt in ("cut-at", "cut-for"):
                f.add_argument(f"--{prefix}{opt}", dest=dest, type=typ, action="append", metavar=metavar,
                               help=shown)
            else:
                f.add_argument(f"--{prefix}{opt}", dest=dest, type=typ, metavar=metavar, help=shown)
    r = p.add_argument_group("run")
    r.add_argument("--seed", type=int, help="seed of every random decision (default: random, printed)")
    r.add_argument("--duration", type=_seconds, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    r.add_argument("--stats-every", type=_seconds, metavar="S", help="print the counters every S seconds (stderr)")
    r.add_argument("--json", action="store_true", help="print the final counters as JSON")
    r.add_argument("--quiet", action="store_true", help="no banner")


_HELP = "fault-injecting UDP relay between a vehicle and a MAVLink client"
_DESCRIPTION = (
    "A fault-injecting UDP relay for MAVLink links (tests, rehearsals over a bad radio): the vehicle "
    "sends to --listen, the relay forwards to the client at --client and the client's answers back to "
    "the vehicle, dropping, delaying, duplicating, reordering, corrupting or cutting datagrams with a "
    "seeded fault model per direction (see offboard/link/netem.py).")
_EPILOG = __doc__[__doc__.index("The vehicle sends to"):__doc__.index("The semantics")].rstrip()


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``relay`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser("relay", help=_HELP, description=_DESCRIPTION, epilog=_EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def _cuts(at, dur, prefix: str) -> tuple | None:
    if at is None and dur is None:
        return None
    if not at or not dur:
        raise CommandError(f"--{prefix}cut-at and --{prefix}cut-for go together")
    if len(dur) == 1:
        dur = dur * len(at)
    if len(dur) != len(at):
        raise CommandError(f"give one --{prefix}cut-for for all cuts or one per --{prefix}cut-at")
    if any(d <= 0.0 for d in dur):
        raise CommandError(f"--{prefix}cut-for must be > 0 s")
    return tuple(zip(at, dur))


def faults_from_args(args: argparse.Namespace):
    """``{"down": Faults, "up": Faults}`` from the parsed options (per-direction options win)."""
    from offboard.link.netem import DIRECTIONS, Faults

    out = {}
    for d in DIRECTIONS:
        kw = {}
        for opt, field, _typ, _m, _h in FAULT_OPTIONS:
            if field is None:
                continue
            base = opt.replace("-", "_")
            v = getattr(args, f"{d}_{base}", None)
            if v is None:
                v = getattr(args, base, None)
            if v is not None:
                kw[field] = v
        cuts = _cuts(getattr(args, f"{d}_cut_at"), getattr(args, f"{d}_cut_for"), f"{d}-")
        if cuts is None:
            cuts = _cuts(args.cut_at, args.cut_for, "")
        if cuts:
            kw["cuts"] = cuts
        try:
            out[d] = Faults(**kw)
        except ValueError as exc:
            raise CommandError(f"{d}: {exc}") from None
    return out


def relay_from_args(args: argparse.Namespace):
    """The :class:`offboard.link.netem.Relay` of the parsed options (sockets bound)."""
    from offboard.link.netem import DOWN, UP, Relay

    f = faults_from_args(args)
    try:
        return Relay(client=args.client, listen=args.listen, vehicle=args.vehicle, client_bind=args.client_bind,
                     down=f[DOWN], up=f[UP], seed=args.seed, follow_client=args.follow_client)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    except OSError as exc:
        raise CommandError(f"cannot bind the relay's sockets ({args.listen}): {exc.strerror or exc}") from None


def _banner(relay) -> str:
    from offboard.link.netem import DOWN, UP

    vs = relay.vehicle_side
    lines = [
        f"offboard relay: vehicle side {vs[0]}:{vs[1]}  (the vehicle sends here: mock-fcu --api-port {vs[1]})",
        f"offboard relay: client side {relay.client_side[0]}:{relay.client_side[1]} -> client "
        + (f"{relay.client_addr[0]}:{relay.client_addr[1]}" if relay.client_addr else "(the first that talks)"),
        f"offboard relay: down (vehicle->client): {relay.models[DOWN].faults.describe()}",
        f"offboard relay: up   (client->vehicle): {relay.models[UP].faults.describe()}",
        f"offboard relay: seed {relay.seed}",
    ]
    return "\n".join(lines)


async def _serve(relay, args) -> object:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    handled = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            handled.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # pragma: no cover - not the main thread / Windows
            pass
    try:
        async with relay:
            if not args.quiet:
                print(_banner(relay), file=sys.stderr, flush=True)
            t0 = loop.time()
            end = t0 + args.duration if args.duration is not None else None
            every = args.stats_every if args.stats_every else None
            next_stats = t0 + every if every else None
            while not stop.is_set():
                now = loop.time()
                if end is not None and now >= end:
                    break
                wakes = [t for t in (end, next_stats) if t is not None]
                wake = min(wakes) if wakes else None
                try:
                    await asyncio.wait_for(stop.wait(), None if wake is None else max(0.0, wake - now))
                except asyncio.TimeoutError:
                    pass
                if next_stats is not None and loop.time() >= next_stats:
                    print(relay.stats.line(), file=sys.stderr, flush=True)
                    next_stats += every
    finally:
        for sig in handled:
            loop.remove_signal_handler(sig)
    return relay.stats


def run(args: argparse.Namespace) -> int:
    """Relay until ``--duration`` or a signal; print the counters; return 0."""
    relay = relay_from_args(args)
    stats = asyncio.run(_serve(relay, args))
    if args.json:
        print(json.dumps(stats.as_dict(), indent=2))
    else:
        print(stats.table())
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m offboard.commands.relay`` (the same as ``offboard relay``)."""
    p = argparse.ArgumentParser(prog="offboard relay", description=_DESCRIPTION, epilog=_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except CommandError as exc:
        print(f"offboard relay: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
