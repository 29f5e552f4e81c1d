"""One D-learning iteration (N = 1) by phase, the earlier path (vmap, torch.optim.Adam) beside
today's (plain module copies on theta's leaves, foreach Adam), with a compute floor for each phase.

Sizes are the D-learning authors' public code's: 2000 states, V and D hidden 64-64, pi hidden 32,
1000 V, 1000 D and 500 pi Adam steps (``--scale`` multiplies the step counts). The two paths run
alternately in one process on one torch thread, ``--repeats`` times; the figures are medians.
The floor of a phase is the matmul FLOPs of its steps (forward and backward, counted by
``torch.utils.flop_counter`` on one step) over the matmul throughput measured here at the phase's
largest matmul shape (best of 10 bursts, operands hot in cache); elementwise work (tanh, ReLU,
the bias additions, the losses, Adam) and memory traffic are not in it, so it is a lower bound.

  python benchmarks/dlearning_iteration.py [--system pendulum] [--repeats 3] [--scale 1.0]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from train import learn
from train.dlearning import iteration, stack
from train.settings import for_system

PHASES = ("data", "V", "D", "pi")


def settings_for(system: str, scale: float):
    st = for_system(system, pretrain_steps=0)
    st.nets = dataclasses.replace(st.nets, v_hidden=(64, 64), d_hidden=(64, 64), pi_hidden=(32,))
    st.dlearning = dataclasses.replace(st.dlearning, samples=2000, v_steps=round(1000 * scale), d_steps=round(1000 * scale),
                                       pi_steps=round(500 * scale), pi_check_steps=0)
    return st


def one(fam, theta, xi, dl, reference: bool) -> tuple[dict, dict]:
    """Per-phase seconds of one iteration from theta, and the parameters it ends with."""
    T = stack(theta, 1)
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    iteration(fam, T, xi[None], fam.system.u_eq(xi)[None], dl, torch.Generator().manual_seed(0), times, reference)
    times["total"] = time.perf_counter() - t0
    return times, T


def step_flops(fam, theta, xi, dl) -> dict[str, float]:
    """Matmul FLOPs of one step of each phase (one iteration with one step each, counted)."""
    out = {}
    for phase in ("V", "D", "pi"):
        one_step = dataclasses.replace(dl, v_steps=int(phase == "V"), d_steps=int(phase == "D"), pi_steps=int(phase == "pi"))
        none = dataclasses.replace(dl, v_steps=0, d_steps=0, pi_steps=0)
        counts = []
        for s in (one_step, none):
            with FlopCounterMode(display=False) as fc:
                one(fam, theta, xi, s, False)
            counts.append(fc.get_total_flops())
        out[phase] = float(counts[0] - counts[1])
    return out


def matmul_gflops(rows: int, k: int, n: int, repeats: int = 200) -> float:
    """Measured forward bmm throughput (GFLOP/s) at (1, rows, k) @ (1, k, n), one thread."""
    a, b = torch.randn(1, rows, k), torch.randn(1, n, k).transpose(1, 2)
    for _ in range(20):
        torch.bmm(a, b)
    best = float("inf")
    for _ in range(10):
        t0 = time.perf_counter()
        for _ in range(repeats):
            torch.bmm(a, b)
        best = min(best, (time.perf_counter() - t0) / repeats)
    return 2 * rows * k * n / best / 1e9


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="pendulum")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scale", type=float, default=1.0, help="multiplies the 1000 / 1000 / 500 Adam steps")
    args = p.parse_args()
    torch.set_num_threads(1)
    st = settings_for(args.system, args.scale)
    fam, state = learn.initial_state(st)
    xi, dl = fam.system.params.nominal, st.dlearning
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    identical = True
    one(fam, state.theta, xi, dataclasses.replace(dl, v_steps=5, d_steps=5, pi_steps=5), False)  # warm-up
    for r in range(args.repeats):
        order = ("before", "after") if r % 2 == 0 else ("after", "before")
        ends = {}
        for mode in order:
            times, ends[mode] = one(fam, state.theta, xi, dl, mode == "before")
            runs[mode].append(times)
        identical &= all(torch.equal(ends["before"][n][k], ends["after"][n][k]) for n in ends["after"] for k in ends["after"][n])
    med = {mode: {ph: statistics.median(t[ph] for t in runs[mode]) for ph in (*PHASES, "total")} for mode in runs}
    flops = step_flops(fam, state.theta, xi, dl)
    n_x, n_u = fam.system.n_x, fam.system.n_u
    rate = {"V": matmul_gflops(2 * dl.samples + 1, 64, 64), "D": matmul_gflops(dl.samples + 1, 64, 64),
            "pi": matmul_gflops(dl.policy_samples, 64, 64)}
    steps = {"V": dl.v_steps, "D": dl.d_steps, "pi": dl.pi_steps}
    floor = {ph: flops[ph] * steps[ph] / (rate[ph] * 1e9) for ph in steps}
    base = {"figure": "dlearning_iteration", "system": args.system, "n_x": n_x, "n_u": n_u, "samples": dl.samples,
            "policy_samples": dl.policy_samples, "steps": steps, "threads": 1, "repeats": args.repeats}
    for ph in (*PHASES, "total"):
        row = {**base, "phase": ph, "before_s": med["before"][ph], "after_s": med["after"][ph],
               "speedup": med["before"][ph] / max(med["after"][ph], 1e-12)}
        if ph in floor:
            row.update(step_mflop=flops[ph] / 1e6, matmul_gflop_s=rate[ph], floor_s=floor[ph],
                       after_over_floor=med["after"][ph] / floor[ph])
        if ph == "total":
            row.update(floor_s=sum(floor.values()), after_over_floor=med["after"][ph] / sum(floor.values()),
                       before_over_floor=med["before"][ph] / sum(floor.values()))
        print(json.dumps(row), flush=True)
    print(json.dumps({**base, "figure": "dlearning_iteration_identical", "bitwise_identical_parameters": bool(identical)}), flush=True)


if __name__ == "__main__":
    main()
