"""Training outcomes of plain D-learning with ``dlearning.kernels = "autograd"`` and ``"fused"``
(train/fast.py), same seeds: are they statistically the same?

Pendulum task ``--xi`` (default the in-range m = 2), the D-learning authors' sizes (2000 states,
V and D hidden 64-64, pi hidden 32; 1000 V, 1000 D and 500 pi Adam steps), pi regressed onto the
nominal LQR first, the project's other pendulum defaults; ``--iterations`` iterations per run.
Per seed and path: the three losses of the last iteration, the convergence steps to |x| <= 0.3
from the plant's test initial states (RK4, dt = 0.01; None = not converged), the success rate
from the protocol's 64 evaluation states, and the seconds per iteration (wall time on a shared
machine: the load average is recorded). Then per path the mean and standard deviation over seeds.
The two paths' runs of a seed start from the same parameters and generator state; they differ by
float rounding, which training amplifies, so the comparison is statistical, not run by run.

A rounding control (``--paths autograd_ulp``: autograd from initial parameters one ulp away)
shows how far rounding alone moves the outcomes, for comparison with fused vs autograd.

  python benchmarks/dlearning_kernels_outcomes.py [--seeds 0 1 2] [--iterations 4] [--paths ...] [--out FILE]
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import statistics

import torch

import systems
from adaptcert.plumbing import Parser, parse_assignments, write_text
from train import learn, metrics
from train.settings import for_system

PATHS = ("autograd", "fused", "autograd_ulp")
LOSSES = ("loss_V", "loss_D", "loss_pi")


def run(seed: int, path: str, iterations: int, xi: dict) -> dict:
    """One run; path "autograd_ulp" is the rounding control: autograd from the initial
    parameters moved by one ulp each (``torch.nextafter``), a perturbation of rounding size."""
    st = for_system("pendulum", seed=seed, iterations=iterations, xi=xi)
    st.nets = dataclasses.replace(st.nets, v_hidden=(64, 64), d_hidden=(64, 64), pi_hidden=(32,))
    kernels = "fused" if path == "fused" else "autograd"
    st.dlearning = dataclasses.replace(st.dlearning, samples=2000, v_steps=1000, d_steps=1000, pi_steps=500, kernels=kernels)
    state = None
    if path == "autograd_ulp":
        _, state = learn.initial_state(st)
        state.theta = {n: {k: torch.nextafter(v, torch.full_like(v, float("inf"))) for k, v in d.items()} for n, d in state.theta.items()}
    ckpt = learn.dlearning(st, state)
    sysm = systems.get("pendulum")
    xi_t = sysm.xi(**xi)
    steps = metrics.evaluate(sysm, ckpt.pi, xi_t, sysm.initial_states).steps[0.3]
    ev = metrics.summary(metrics.evaluate(sysm, ckpt.pi, xi_t, metrics.evaluation_states(sysm)))
    last = ckpt.meta["history"][-1]
    return {"seed": seed, "path": path, **{k: last[k] for k in LOSSES}, "steps_to_0.3": steps, **ev,
            "seconds_per_iteration": statistics.mean(h["seconds"] for h in ckpt.meta["history"]),
            "load_1min": os.getloadavg()[0]}


def _mean_sd(values: list[float]) -> dict:
    return {"mean": statistics.mean(values), "sd": statistics.stdev(values) if len(values) > 1 else 0.0, "n": len(values)}


def summarise(runs: list[dict]) -> dict:
    out = {}
    for path in dict.fromkeys(r["path"] for r in runs):
        rows = [r for r in runs if r["path"] == path]
        steps = [s for r in rows for s in r["steps_to_0.3"]]
        converged = [s for s in steps if s is not None]
        out[path] = {
            **{k: _mean_sd([r[k] for r in rows]) for k in (*LOSSES, "success_rate", "seconds_per_iteration")},
            "steps_to_0.3": _mean_sd(converged) if converged else None,
            "not_converged": len(steps) - len(converged),
        }
        per_seed = {r["seed"]: _seed_mean(r) for r in rows}
        if None not in per_seed.values():
            out[path]["steps_to_0.3_seed_means"] = _mean_sd(list(per_seed.values()))
            base = {r["seed"]: _seed_mean(r) for r in runs if r["path"] == "autograd"}
            paired = [abs(v - base[k]) for k, v in per_seed.items() if base.get(k) is not None]
            if path != "autograd" and paired:  # how far this path's seed lands from autograd's, same seed
                out[path]["abs_steps_difference_to_autograd_same_seed"] = _mean_sd(paired)
    return out


def _seed_mean(r: dict) -> float | None:
    """Mean steps to 0.3 over the initial states of one run (None if one did not converge)."""
    steps = r["steps_to_0.3"]
    return None if None in steps else statistics.mean(steps)


def main() -> None:
    p = Parser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--xi", default="m=2,L=1,b=0.5", help="the task, as name=value pairs")
    p.add_argument("--paths", nargs="+", choices=PATHS, default=["autograd", "fused"],
                   help="autograd_ulp: the rounding control (autograd from parameters one ulp away)")
    p.add_argument("--merge", nargs="*", default=[], help="earlier output files whose runs join the summary (a seed and path run now replaces theirs)")
    p.add_argument("--out", default=None, help="write the runs and the summary to this JSON file")
    args = p.parse_args()
    torch.set_num_threads(1)
    xi = parse_assignments(args.xi)
    planned = {(seed, path) for seed in args.seeds for path in args.paths}
    runs = [r for f in args.merge for r in json.loads(pathlib.Path(f).read_text())["runs"] if (r["seed"], r["path"]) not in planned]
    for seed in args.seeds:
        for path in args.paths:
            runs.append(run(seed, path, args.iterations, xi))
            print(json.dumps(runs[-1]), flush=True)
    summary = {"figure": "dlearning_kernels_outcomes", "xi": xi, "iterations": args.iterations,
               "seeds": sorted({r["seed"] for r in runs}),
               "summary": summarise(runs)}
    print(json.dumps(summary), flush=True)
    if args.out:
        write_text(args.out, json.dumps({**summary, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
