"""One Reptile meta-iteration with N tasks: the inner loops batched (vmap over stacked parameters)
vs run one task after another. Prints one JSON line per mode, one with the ratio, and one with the
best speedup batching could give here (the fixed per-task cost, measured at a tiny batch, paid once).

  python benchmarks/reptile_batched.py [--system pendulum] [--tasks 8] [--inner 1] [--threads 2]
"""

from __future__ import annotations

import dataclasses
import json
import time

import torch

from train import learn
from train.settings import for_system
from adaptcert.plumbing import Parser


def main() -> None:
    p = Parser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="pendulum")
    p.add_argument("--tasks", type=int, default=8)
    p.add_argument("--inner", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--tiny", type=int, default=16, help="batch size at which the time is all fixed cost (default 16)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    def timed(batched: bool, samples: int | None = None) -> float:
        settings = for_system(args.system, pretrain_steps=0)
        settings.reptile = dataclasses.replace(settings.reptile, tasks=args.tasks, inner=args.inner, batched=batched)
        if samples is not None:
            settings.dlearning = dataclasses.replace(settings.dlearning, samples=samples)
        fam, state = learn.initial_state(settings)
        learn.meta_step(fam, state, dataclasses.replace(settings, reptile=dataclasses.replace(settings.reptile, tasks=1, inner=1)))  # warm-up
        t0 = time.perf_counter()
        learn.meta_step(fam, state, settings)
        return time.perf_counter() - t0

    seconds = {}
    for batched in (True, False):
        seconds[batched] = timed(batched)
        print(json.dumps({"figure": "reptile_meta_iteration", "system": args.system, "tasks": args.tasks, "inner": args.inner,
                          "mode": "batched" if batched else "sequential", "seconds": seconds[batched], "threads": args.threads}), flush=True)
    print(json.dumps({"figure": "batched_speedup", "system": args.system, "tasks": args.tasks, "threads": args.threads,
                      "sequential_over_batched": seconds[False] / seconds[True]}), flush=True)
    # What batching can remove is the fixed cost per task and step (Python, dispatch, autograd
    # bookkeeping), not the arithmetic, which grows with N either way. The fixed cost is measured as
    # the sequential time at a tiny batch; the best a batched form can do is pay it once.
    tiny = timed(False, samples=args.tiny)
    fixed_share = tiny / seconds[False]
    best = seconds[False] / max(seconds[False] - (args.tasks - 1) / args.tasks * tiny, 1e-9)
    print(json.dumps({"figure": "batching_bound", "system": args.system, "tasks": args.tasks, "threads": args.threads,
                      "sequential_seconds_at_tiny_batch": tiny, "tiny_batch": args.tiny, "fixed_cost_share": fixed_share,
                      "best_possible_speedup": best}), flush=True)

if __name__ == "__main__":
    main()
