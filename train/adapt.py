"""python -m train.adapt: adapt a checkpoint to a new task with K' D-learning iterations.

Example:
  python -m train.adapt --ckpt meta.pt --xi m=3,L=1,b=1 --iterations 5 --out adapted.pt
The same command fine-tunes a D-learning checkpoint (transfer-and-finetune).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from train import learn
from train.checkpoint import load
from adaptcert.plumbing import add_common_arguments, check_number, check_output, make_parser
from train.cli import main_guard, parse_xi, write_record
from train.settings import apply_overrides, to_dict


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m train.adapt", __doc__)
    p.add_argument("--ckpt", required=True, help="checkpoint to start from (meta or D-learning)")
    p.add_argument("--xi", required=True, metavar="NAME=VALUE,...", help="the new task's parameters (others nominal)")
    p.add_argument("--iterations", type=int, default=5, help="D-learning iterations K', >= 0 (default 5)")
    p.add_argument("--out", required=True, help="adapted checkpoint to write")
    p.add_argument("--seed", type=int, default=0, help="random seed of the adaptation data, >= 0 (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting of the checkpoint's, e.g. --set dlearning.d_steps=500")
    add_common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return main_guard(lambda: _run(args), args.threads)


def _run(args: argparse.Namespace) -> int:
    out = check_output(args.out)
    check_number("--iterations", args.iterations, 0)
    check_number("--seed", args.seed, 0)
    ckpt = load(args.ckpt)
    xi = ckpt.system.xi(**parse_xi(args.xi))
    _, base = learn.family_of(ckpt)
    settings = apply_overrides(dataclasses.replace(base, seed=args.seed), args.overrides)
    t0 = time.perf_counter()
    adapted = learn.adapt(ckpt, xi, args.iterations, args.seed, settings, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    adapted.meta["wall_seconds"] = wall
    adapted.save(out)
    write_record(out, {"command": "train.adapt", "source": str(args.ckpt), "source_sha256": ckpt.meta["sha256"],
                       "xi": dict(zip(ckpt.system.params.names, xi.tolist())), "iterations": args.iterations,
                       "seed": args.seed, "wall_seconds": wall, "settings": to_dict(settings)})
    print(f"wrote {out} ({ckpt.system.name}, {args.iterations} iterations from {ckpt.meta.get('method')}, {wall:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
