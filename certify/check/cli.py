"""``python -m certify.check``: the command line of the independent checker."""

from __future__ import annotations
import argparse
from adaptcert.plumbing import add_common_arguments, make_parser, run_main
from certify.check.verdict import check


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m certify.check", __doc__)
    p.add_argument("certificate", help="the certificate (JSON) whose stored proof to replay")
    p.add_argument("--ckpt", help="the checkpoint it certifies (default: the recorded path); its sha256 must match")
    p.add_argument("--system", metavar="FILE.py:FUNCTION|MODULE:FUNCTION",
                   help="the plant file of a plant of your own (the checker never runs plant code a checkpoint points "
                        "at; the file's sha256 must be the certificate's identity.system_source)")
    p.add_argument("--accept-incomplete", action="store_true",
                   help="exit 0 also when the answer is 'incomplete' (every claim it checked holds, but some verified "
                        "figures were not re-derived: they are listed); 'invalid' always exits 1")
    add_common_arguments(p, progress=False)
    return p


def _main(args: argparse.Namespace) -> int:
    rep = check(args.certificate, args.ckpt, args.system)
    print(rep.text())
    print(f"({rep.wall_time:.2f} s)")
    if rep.status == "valid":
        return 0
    return 0 if rep.status == "incomplete" and args.accept_incomplete else 1


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_main(lambda: _main(args), threads=args.threads)


