"""One D-learning iteration (N = 1) by phase on three paths, with a compute floor for each phase:
"reference" (vmap, torch.optim.Adam: the path before issue 14's item 5), "autograd" (module copies
on theta's leaves, foreach Adam: bitwise the reference; ``dlearning.kernels = "autograd"``) and
"fused" (train/fast.py's hand-written forward and backward passes, equal up to rounding;
``dlearning.kernels = "fused"``).

Sizes are the D-learning authors' public code's: 2000 states, V and D hidden 64-64, pi hidden 32,
1000 V, 1000 D and 500 pi Adam steps (``--scale`` multiplies the step counts). The paths run
alternately (in a rotating order) in one process on one torch thread, ``--repeats`` times; the
figures are medians of wall time and of the process's CPU time (less sensitive to other jobs on a
shared machine; the load average, 1 min, is printed before and after).
The floor of a phase is the matmul FLOPs of its steps (forward and backward, counted by
``torch.utils.flop_counter`` on one step) over the matmul throughput measured here at the phase's
largest matmul shape (best of 10 bursts in CPU time, operands hot in cache); elementwise work (tanh, ReLU,
the bias additions, the losses, Adam) and memory traffic are not in it, so it is a lower bound.

  python benchmarks/dlearning_iteration.py [--system pendulum] [--repeats 3] [--scale 1.0]
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from train import learn
from train.dlearning import iteration, sample_states, stack
from train.settings import for_system
from adaptcert.plumbing import Parser

PHASES = ("data", "V", "D", "pi")


def settings_for(system: str, scale: float):
    st = for_system(system, pretrain_steps=0)
    st.nets = dataclasses.replace(st.nets, v_hidden=(64, 64), d_hidden=(64, 64), pi_hidden=(32,))
    st.dlearning = dataclasses.replace(st.dlearning, samples=2000, v_steps=round(1000 * scale), d_steps=round(1000 * scale),
                                       pi_steps=round(500 * scale), pi_check_steps=0)
    return st


PATHS = ("reference", "autograd", "fused")


def one(fam, theta, xi, dl, path: str) -> tuple[dict, dict]:
    """Per-phase seconds of one iteration from theta on ``path``, and the parameters it ends with."""
    T = stack(theta, 1)
    times: dict[str, float] = {}
    dl = dataclasses.replace(dl, kernels="fused" if path == "fused" else "autograd")
    t0, c0 = time.perf_counter(), time.process_time()
    iteration(fam, T, xi[None], fam.system.u_eq(xi)[None], dl, torch.Generator().manual_seed(0), times, path == "reference")
    times["total"], times["total cpu"] = time.perf_counter() - t0, time.process_time() - c0
    return times, T


def network_difference(fam, xi, a: dict, b: dict, n: int = 2000) -> float:
    """max over V, D, pi of max |net_b - net_a| / max |net_a| on n states uniform in the box
    (D at pi_a's actions): how far two parameter sets are apart as functions. (Single weights
    can differ more without effect, e.g. phi's output bias, which cancels in V.)"""
    x = sample_states(fam.system, 1, n, torch.Generator().manual_seed(7))
    buf = fam.buffers(fam.system.u_eq(xi)[None])
    with torch.no_grad():
        u = fam.call("pi", a["pi"], buf["pi"], x)
        out = [(fam.call("V", t["V"], buf["V"], x), fam.call("D", t["D"], buf["D"], x, u), fam.call("pi", t["pi"], buf["pi"], x))
               for t in (a, b)]
    return max(float((vb - va).abs().max() / va.abs().max().clamp_min(1e-12)) for va, vb in zip(*out))


def step_flops(fam, theta, xi, dl) -> dict[str, float]:
    """Matmul FLOPs of one step of each phase (one iteration with one step each, counted)."""
    out = {}
    for phase in ("V", "D", "pi"):
        one_step = dataclasses.replace(dl, v_steps=int(phase == "V"), d_steps=int(phase == "D"), pi_steps=int(phase == "pi"))
        none = dataclasses.replace(dl, v_steps=0, d_steps=0, pi_steps=0)
        counts = []
        for s in (one_step, none):
            with FlopCounterMode(display=False) as fc:
                one(fam, theta, xi, s, "autograd")
            counts.append(fc.get_total_flops())
        out[phase] = float(counts[0] - counts[1])
    return out


def matmul_gflops(rows: int, k: int, n: int, repeats: int = 200) -> float:
    """Measured forward bmm throughput (GFLOP/s of CPU time) at (1, rows, k) @ (1, k, n), one thread."""
    a, b = torch.randn(1, rows, k), torch.randn(1, n, k).transpose(1, 2)
    for _ in range(20):
        torch.bmm(a, b)
    best = float("inf")
    for _ in range(10):  # CPU time: the machine is shared
        t0 = time.process_time()
        for _ in range(repeats):
            torch.bmm(a, b)
        best = min(best, (time.process_time() - t0) / repeats)
    return 2 * rows * k * n / best / 1e9


def main() -> None:
    p = Parser(description=__doc__.split("\n")[0])
    p.add_argument("--system", default="pendulum")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--scale", type=float, default=1.0, help="multiplies the 1000 / 1000 / 500 Adam steps")
    args = p.parse_args()
    torch.set_num_threads(1)
    st = settings_for(args.system, args.scale)
    fam, state = learn.initial_state(st)
    xi, dl = fam.system.params.nominal, st.dlearning
    runs: dict[str, list[dict]] = {p: [] for p in PATHS}
    identical, fused_diff = True, 0.0
    load_before = os.getloadavg()[0]
    for path in PATHS:  # warm-up
        one(fam, state.theta, xi, dataclasses.replace(dl, v_steps=5, d_steps=5, pi_steps=5), path)
    for r in range(args.repeats):
        order = PATHS[r % 3 :] + PATHS[: r % 3]
        ends = {}
        for path in order:
            times, ends[path] = one(fam, state.theta, xi, dl, path)
            runs[path].append(times)
        ref, auto, fused = ends["reference"], ends["autograd"], ends["fused"]
        identical &= all(torch.equal(ref[n][k], auto[n][k]) for n in auto for k in auto[n])
        fused_diff = max(fused_diff, network_difference(fam, xi, auto, fused))
    # the rounding control: autograd from parameters one ulp away, as far from autograd as functions
    ulp = {n: {k: torch.nextafter(v, torch.full_like(v, float("inf"))) for k, v in d.items()} for n, d in state.theta.items()}
    ulp_diff = network_difference(fam, xi, ends["autograd"], one(fam, ulp, xi, dl, "autograd")[1])
    load_after = os.getloadavg()[0]
    med = {p: {ph: statistics.median(t[ph] for t in runs[p]) for ph in runs[p][0]} for p in runs}
    flops = step_flops(fam, state.theta, xi, dl)
    n_x, n_u = fam.system.n_x, fam.system.n_u
    rate = {"V": matmul_gflops(2 * dl.samples + 1, 64, 64), "D": matmul_gflops(dl.samples + 1, 64, 64),
            "pi": matmul_gflops(dl.policy_samples, 64, 64)}
    steps = {"V": dl.v_steps, "D": dl.d_steps, "pi": dl.pi_steps}
    floor = {ph: flops[ph] * steps[ph] / (rate[ph] * 1e9) for ph in steps}
    floor["total"] = sum(floor.values())
    base = {"figure": "dlearning_iteration", "system": args.system, "n_x": n_x, "n_u": n_u, "samples": dl.samples,
            "policy_samples": dl.policy_samples, "steps": steps, "threads": 1, "repeats": args.repeats,
            "load_1min_before": load_before, "load_1min_after": load_after}
    for ph in (*PHASES, "total"):
        row = {**base, "phase": ph}
        for clock, suffix in (("wall", ""), ("cpu", " cpu")):
            t = {p: med[p][ph + suffix] for p in PATHS}
            tag = "" if clock == "wall" else "cpu_"
            row.update({f"{p}_{tag}s": t[p] for p in PATHS})
            row.update({f"{tag}speedup_fused_vs_reference": t["reference"] / max(t["fused"], 1e-12),
                        f"{tag}speedup_fused_vs_autograd": t["autograd"] / max(t["fused"], 1e-12),
                        f"{tag}speedup_autograd_vs_reference": t["reference"] / max(t["autograd"], 1e-12)})
            if ph in floor:
                row.update({f"{p}_{tag}over_floor": t[p] / floor[ph] for p in PATHS})
        if ph in floor:
            row["floor_s"] = floor[ph]
        if ph in flops:
            row.update(step_mflop=flops[ph] / 1e6, matmul_gflop_s=rate[ph])
        print(json.dumps(row), flush=True)
    print(json.dumps({**base, "figure": "dlearning_iteration_identical", "autograd_bitwise_equals_reference": bool(identical),
                      "fused_max_relative_network_difference": fused_diff,
                      "autograd_one_ulp_away_max_relative_network_difference": ulp_diff}), flush=True)


if __name__ == "__main__":
    main()
