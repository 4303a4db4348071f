"""``python -m bench [NAME ...] [--list] [--no-save]``: run the benchmarks of ``bench/``."""

from __future__ import annotations

import argparse
import sys

from bench import discover, format_result, run_benchmark, save_result


def main(argv: list[str] | None = None) -> int:
    """Run the named benchmarks (all when none is named); returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument("names", nargs="*", metavar="NAME", help="benchmarks to run (default: all)")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    parser.add_argument("--no-save", action="store_true", help="do not write bench/results/<name>.json")
    args = parser.parse_args(argv)

    available = discover()
    if args.list:
        for name in available:
            print(name)
        return 0
    names = args.names or available
    unknown = [n for n in names if n not in available]
    if unknown:
        print(
            f"python -m bench: error: no benchmark {unknown[0]!r} (available: {', '.join(available) or 'none'})",
            file=sys.stderr,
        )
        return 2
    for name in names:
        result = run_benchmark(name)
        print(format_result(name, result))
        if not args.no_save:
            print(f"saved {save_result(name, result)}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
