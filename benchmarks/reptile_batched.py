"""One Reptile meta-iteration with N tasks: the inner loops batched (vmap over stacked parameters)
vs run one task after another. Prints one JSON line per mode and one with the ratio.

  python benchmarks/reptile_batched.py [--system pendulum] [--tasks 8] [--inner 1] [--threads 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from train import learn
from train.settings import for_system


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="pendulum")
    p.add_argument("--tasks", type=int, default=8)
    p.add_argument("--inner", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    seconds = {}
    for batched in (True, False):
        settings = for_system(args.system, pretrain_steps=0)
        settings.reptile = dataclasses.replace(settings.reptile, tasks=args.tasks, inner=args.inner, batched=batched)
        fam, state = learn.initial_state(settings)
        learn.meta_step(fam, state, dataclasses.replace(settings, reptile=dataclasses.replace(settings.reptile, tasks=1, inner=1)))  # warm-up
        t0 = time.perf_counter()
        learn.meta_step(fam, state, settings)
        seconds[batched] = time.perf_counter() - t0
        print(json.dumps({"figure": "reptile_meta_iteration", "system": args.system, "tasks": args.tasks, "inner": args.inner,
                          "mode": "batched" if batched else "sequential", "seconds": seconds[batched], "threads": args.threads}))
    print(json.dumps({"figure": "batched_speedup", "system": args.system, "tasks": args.tasks, "sequential_over_batched": seconds[False] / seconds[True]}))


if __name__ == "__main__":
    main()
