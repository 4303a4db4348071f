"""``offboard params``: push / pull PX4 parameters over MAVLink (PARAM_SET / PARAM_VALUE).

::

    offboard params push GAINS.toml|FILE.params [--url URL] [--force] [--dry-run] [--timeout S]
    offboard params pull [--url URL] [--out FILE.params] [--names A,B | --prefix MC_] [--timeout S]

``push`` sends the ``[px4]`` table of a gains file (``offboard tune --out``) or the lines of a
QGroundControl ``.params`` file: every name is read first (an unknown one stops the push before
anything changes), then each value is set with the vehicle's own type and read back; the table
``name  old  new  read-back`` is printed, and a read-back that differs from the value sent
(float32 comparison) is an error. While the vehicle's HEARTBEAT says armed, it refuses unless
``--force``. ``pull`` downloads the list (or the given names) and writes a QGC ``.params`` file
(``--out``) or prints it as a table.

Every report and every error after the connection names the vehicle that answered: its system
and component id, its autopilot and type (HEARTBEAT), its firmware version and git hash
(AUTOPILOT_VERSION, asked for with MAV_CMD_REQUEST_MESSAGE), and any other autopilot heard on
the link (a ``udpout`` URL reaches whichever vehicle listens on that port: the README's
``udpout://127.0.0.1:18570`` reached another vehicle of the machine, refused as armed, and the
error did not say which).

URLs: ``udpin://0.0.0.0:14540`` (listen: the PX4 SITL / mock offboard-API link),
``udpout://127.0.0.1:18570`` (send to the SITL / mock GCS link, as QGC), ``serial:///dev/ttyACM0:57600``.
Exit codes: 0 done (and verified); 2 an error (one line on stderr).
"""

from __future__ import annotations

import argparse
import sys

from offboard.cli import CommandError

__all__ = ["register", "run", "format_push_table"]

_DEFAULT_URL = "udpin://0.0.0.0:14540"


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``params`` subcommand to the ``offboard`` parser (see :mod:`offboard.cli`)."""
    p = subparsers.add_parser(
        "params",
        help="push / pull PX4 parameters over MAVLink",
        description="Push a gains file's PX4 parameters to the vehicle (PARAM_SET, verified by the "
        "PARAM_VALUE read back) or pull the vehicle's parameters (PARAM_REQUEST_LIST).",
    )
    sub = p.add_subparsers(dest="params_command", metavar="ACTION")

    def common(q) -> None:
        q.add_argument("--url", default=_DEFAULT_URL,
                       help=f"MAVLink link (default {_DEFAULT_URL}; udpout://HOST:PORT, serial:///dev/DEV:BAUD)")
        q.add_argument("--timeout", type=float, default=1.0, metavar="S",
                       help="seconds to wait for each reply, 3 tries (default 1.0)")
        q.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                       help="seconds to wait for the vehicle's HEARTBEAT (default 10)")
        q.set_defaults(func=run)

    ps = sub.add_parser("push", help="set PX4 parameters from a gains file or a QGC .params file",
                        description="Set the [px4] parameters of a gains file (or a QGC .params file) and "
                        "verify each read-back. Refuses while the vehicle is armed unless --force.")
    ps.add_argument("file", metavar="GAINS.toml", help="gains file of `offboard tune` or QGC .params file")
    ps.add_argument("--force", action="store_true", help="push even while the vehicle is armed")
    ps.add_argument("--dry-run", action="store_true", help="read and show the old values, change nothing")
    common(ps)
    pl = sub.add_parser("pull", help="download PX4 parameters",
                        description="Download the vehicle's parameters (PARAM_REQUEST_LIST; missing "
                        "indices by PARAM_REQUEST_READ) and write a QGC .params file or print them.")
    pl.add_argument("--out", metavar="FILE", help="write a QGroundControl .params file here")
    g = pl.add_mutually_exclusive_group()
    g.add_argument("--names", metavar="A,B", help="only these parameters (read one by one)")
    g.add_argument("--prefix", metavar="MC_", help="only the parameters whose name starts with this")
    common(pl)
    p.set_defaults(func=run)
    return p


def _num(v, mav_type: int) -> str:
    from offboard.tools.params import MAV_PARAM_TYPE_REAL32

    if v is None:
        return "-"
    return f"{v:.9g}" if mav_type == MAV_PARAM_TYPE_REAL32 else str(int(v))


def format_push_table(rows) -> str:
    """``name  old  new  read-back  status`` (9 significant digits: float32 round-trips)."""
    w = max([4] + [len(r.name) for r in rows])
    lines = [f"{'name':<{w}}  {'old':>15}  {'new':>15}  {'read-back':>15}  status"]
    for r in rows:
        status = "dry run" if r.readback is None else ("ok" if r.ok else "MISMATCH")
        lines.append(f"{r.name:<{w}}  {_num(r.old, r.mav_type):>15}  {_num(r.new, r.mav_type):>15}  "
                     f"{_num(r.readback, r.mav_type):>15}  {status}")
    return "\n".join(lines)


def _client(args):
    from offboard.tools.params import ParamClient, ParamsError

    if not args.timeout > 0.0 or not args.connect_timeout > 0.0:
        raise CommandError("--timeout and --connect-timeout must be > 0")
    try:
        c = ParamClient(args.url, timeout=args.timeout)
    except ParamsError as exc:
        raise CommandError(str(exc)) from None
    try:
        c.connect(args.connect_timeout)
    except ParamsError as exc:
        c.close()
        raise CommandError(str(exc)) from None
    return c


def _push(args) -> int:
    from offboard.tools.params import ParamsError, UnknownParameter, VehicleArmed, read_param_file
    try:
        values, types = read_param_file(args.file)
    except ParamsError as exc:
        raise CommandError(str(exc)) from None
    with _client(args) as c:
        who = c.vehicle_text
        if c.armed and args.force and not args.dry_run:
            print(f"offboard params: warning: the vehicle is armed; pushing anyway (--force); vehicle {who}",
                  file=sys.stderr)
        try:
            rows = c.push(values, force=args.force, dry_run=args.dry_run, types=types)
        except (VehicleArmed, UnknownParameter) as exc:
            raise CommandError(f"{exc}; nothing was changed; vehicle {c.vehicle_text}") from None
        except ParamsError as exc:
            raise CommandError(f"{exc}; vehicle {c.vehicle_text}") from None
        who = c.vehicle_text
    print(format_push_table(rows))
    if args.dry_run:
        print(f"dry run: {len(rows)} parameters read from {who}, none changed")
        return 0
    bad = [r.name for r in rows if not r.ok]
    if bad:
        raise CommandError(f"read-back differs from the value sent for {', '.join(bad)}; vehicle {who}")
    print(f"{len(rows)} parameters set on {who}, each read back equal")
    return 0


def _pull(args) -> int:
    from pathlib import Path

    from offboard.tools.params import ParamsError, format_qgc_params

    with _client(args) as c:
        try:
            if args.names:
                names = [n.strip() for n in args.names.split(",") if n.strip()]
                if not names:
                    raise CommandError("--names: no names given")
                params = c.read_many(names)
            else:
                params = c.pull()
                if args.prefix:
                    params = {n: p for n, p in params.items() if n.startswith(args.prefix)}
                    if not params:
                        raise CommandError(f"no parameter starts with {args.prefix!r}; vehicle {c.vehicle_text}")
        except ParamsError as exc:
            raise CommandError(f"{exc}; vehicle {c.vehicle_text}") from None
        sysid, compid = c.target_system, c.target_component
        who = c.vehicle_text
    if args.out:
        out = Path(args.out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(format_qgc_params(params.values(), sysid, compid,
                                             header=f"pulled by offboard params pull from {who}"))
        except OSError as exc:
            raise CommandError(f"cannot write {out}: {exc.strerror or exc}") from None
        print(f"{len(params)} parameters from {who}")
        print(f"wrote {out}")
        return 0
    w = max([4] + [len(n) for n in params])
    print(f"{'name':<{w}}  {'value':>15}  type")
    for p in params.values():
        print(f"{p.name:<{w}}  {_num(p.value, p.mav_type):>15}  {p.type_name}")
    print(f"{len(params)} parameters from {who}", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``offboard params push|pull`` (returns the exit code)."""
    if args.params_command == "push":
        return _push(args)
    if args.params_command == "pull":
        return _pull(args)
    raise CommandError("give an action: offboard params push GAINS.toml | offboard params pull")
