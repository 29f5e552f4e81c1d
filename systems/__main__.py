"""python -m systems [NAME ...]: print the summary of each plant family."""

from __future__ import annotations

import argparse
import sys

import systems
from adaptcert.plumbing import add_common_arguments, make_parser, run_main


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    def show() -> int:
        chosen = [systems.get(n) for n in (args.names or systems.names())]
        print("\n\n".join(str(s) for s in chosen))
        return 0

    return run_main(show, threads=args.threads)


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m systems", __doc__)
    p.add_argument("names", nargs="*", metavar="NAME", help=f"systems to show (default: all of {', '.join(systems.names())})")
    add_common_arguments(p, progress=False)
    return p


if __name__ == "__main__":
    sys.exit(main())
