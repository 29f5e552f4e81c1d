"""python -m systems [NAME ...]: print the summary of each plant family."""

from __future__ import annotations

import argparse
import sys

import systems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m systems", description=__doc__.split(":", 1)[1].strip())
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"systems to show (default: all of {', '.join(systems.names())})")
    args = parser.parse_args(argv)
    try:
        chosen = [systems.get(n) for n in (args.names or systems.names())]
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print("\n\n".join(str(s) for s in chosen))
    return 0


if __name__ == "__main__":
    sys.exit(main())
