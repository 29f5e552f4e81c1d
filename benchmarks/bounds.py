"""Bound-propagation figures, one JSON line each: python benchmarks/bounds.py

1. throughput (boxes/s) of the decrease-condition bounds on the pendulum, plain intervals vs the
   mean-value form, for a D-learning-sized V (2 x 64 tanh) and pi (32 tanh), random weights;
2. width ratio mean-value / interval of those bounds on random boxes of several sizes;
3. branch-and-bound time and boxes to verify the pendulum LQR quadratic V level set, per method,
   continuous and discrete time (30 s budget each).
"""

from __future__ import annotations

import json
import time

import numpy as np
import scipy.linalg as sla
import torch
from torch import nn

import certify  # noqa: F401
import systems
from certify import BaBSettings, Decrease, Interval, verify_decrease
from train.nets import LyapunovNet, PolicyNet

D64 = torch.float64


class Quadratic(nn.Module):
    def __init__(self, P):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(P, dtype=D64))

    def forward(self, x):
        return (x @ self.P * x).sum(-1)


class Linear(nn.Module):
    def __init__(self, K):
        super().__init__()
        self.register_buffer("minus_KT", -torch.as_tensor(K, dtype=D64).T)

    def forward(self, x):
        return x @ self.minus_KT


def emit(**row) -> None:
    print(json.dumps(row), flush=True)


def boxes(lo, hi, n, rel, gen) -> Interval:
    c = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=gen, dtype=D64)
    half = 0.5 * rel * (hi - lo)
    return Interval(torch.maximum(c - half, lo), torch.minimum(c + half, hi))


def main() -> None:
    torch.set_num_threads(1)
    s = systems.get("pendulum")
    lo, hi = s.box
    scale = 0.5 * (hi - lo)
    torch.manual_seed(0)
    V = LyapunovNet(scale)
    pi = PolicyNet(scale, s.u_eq(), s.u_low, s.u_high)
    gen = torch.Generator().manual_seed(0)
    for time_ in ("continuous", "discrete"):
        prop = Decrease(s, V, pi, s.params.nominal, time=time_)
        box = boxes(lo, hi, 4096, 0.01, gen)
        for method in ("interval", "mean_value"):
            prop.bounds(box, method)  # warm-up
            t = time.perf_counter()
            reps = 3
            for _ in range(reps):
                prop.bounds(box, method)
            dt = (time.perf_counter() - t) / reps
            emit(figure="throughput", system="pendulum", condition=time_, method=method,
                 batch=4096, boxes_per_s=round(4096 / dt), threads=1)
        for rel in (1e-3, 1e-2, 1e-1, 0.5):
            box = boxes(lo, hi, 1024, rel, gen)
            Vi, gi = prop.bounds(box, "interval")
            Vm, gm = prop.bounds(box, "mean_value")
            emit(figure="width_ratio", system="pendulum", condition=time_, rel_width=rel,
                 V_median=float((Vm.width / Vi.width).median()), g_median=float((gm.width / gi.width).median()))

    xi = s.params.nominal
    A, B = s.linearize(xi)
    P = sla.solve_continuous_are(A, B, np.eye(2), np.eye(1))
    K = B.T @ P
    rho, rho0 = 5.0, 0.05
    half = torch.as_tensor(np.sqrt(rho * np.diag(np.linalg.inv(P))) * 1.02, dtype=D64)
    for time_ in ("continuous", "discrete"):
        for method in ("interval", "mean_value"):
            r = verify_decrease(s, Quadratic(P), Linear(K), xi, rho, rho0, time=time_, domain=(-half, half),
                                settings=BaBSettings(method=method, time_limit=30.0))
            emit(figure="bab_lqr", system="pendulum", condition=time_, method=method, rho=rho, rho0=rho0,
                 status=r.status, boxes=r.n_boxes, seconds=round(r.wall_time, 2),
                 undecided_fraction=r.undecided_fraction)


if __name__ == "__main__":
    main()
