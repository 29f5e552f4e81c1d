"""Closed-loop metrics of the protocol (README, Protocol), computed on RK4 rollouts.

All take a trajectory tensor ``x`` of shape (T+1, B, n_x) as ``System.rollout`` returns it.
A criterion that is never met is reported as ``None`` (not converged), never as a large number.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

import systems
from systems import CONVERGENCE_RADII
from train.nets import train_dtype

SUCCESS_RADIUS = 0.3


def first_below(norms: torch.Tensor, radius: float) -> list[int | None]:
    """Per trajectory, the first step k with |x_k| <= radius, or None. norms: (T+1, B)."""
    hit = norms <= radius
    idx = torch.argmax(hit.int(), dim=0)
    return [int(i) if bool(hit[:, b].any()) else None for b, i in enumerate(idx)]


def convergence_steps(x: torch.Tensor, radii=CONVERGENCE_RADII) -> dict[float, list[int | None]]:
    """Steps until the state norm first drops to each radius (Table II uses 0.3)."""
    norms = x.norm(dim=-1)
    return {r: first_below(norms, r) for r in radii}


def settle_steps(x: torch.Tensor, radius: float = SUCCESS_RADIUS) -> list[int | None]:
    """Per trajectory, the first step from which |x| stays <= radius to the horizon, or None."""
    inside = x.norm(dim=-1) <= radius  # (T+1, B)
    # stays inside from k on  <=>  all of inside[k:]; scan from the end
    stays = torch.flip(torch.cummin(torch.flip(inside.int(), [0]), dim=0).values, [0]).bool()
    out = []
    for b in range(x.shape[1]):
        col = stays[:, b]
        out.append(int(torch.argmax(col.int())) if bool(col.any()) else None)
    return out


def success_rate(x: torch.Tensor, radius: float = SUCCESS_RADIUS) -> float:
    """Fraction of trajectories that reach the ball |x| <= radius and stay in it to the horizon."""
    steps = settle_steps(x, radius)
    return sum(s is not None for s in steps) / len(steps)


@dataclass
class Evaluation:
    """Summary of a batch of closed-loop runs from given initial states."""

    steps: dict[float, list[int | None]]
    settle: list[int | None]
    success_rate: float
    tracking_error: list[float] | None

    def to_dict(self) -> dict:
        return {
            "steps": {str(r): v for r, v in self.steps.items()},
            "settle": self.settle,
            "success_rate": self.success_rate,
            "tracking_error": self.tracking_error,
        }


def evaluate(
    system: systems.System,
    policy: Callable[[torch.Tensor], torch.Tensor],
    xi: torch.Tensor,
    x0: torch.Tensor,
    horizon: int | None = None,
) -> Evaluation:
    """RK4 closed-loop runs from x0 (B, n_x) in float64 and their metrics (the tracking error
    where the plant has a ``metric_fn``)."""

    def pi64(x: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return policy(x.to(train_dtype())).double()

    r = system.rollout(pi64, x0.double(), xi, horizon=horizon)
    x = torch.nan_to_num(r.x, nan=float("inf"))
    return Evaluation(
        steps=convergence_steps(x),
        settle=settle_steps(x),
        success_rate=success_rate(x),
        tracking_error=system.metric_fn(x).tolist() if system.metric_fn is not None else None,
    )


#: Evaluation initial states of the car and UAV experiments: uniform in the half box, this seed.
EVAL_SEED, EVAL_COUNT, EVAL_BOX_FRACTION = 1234, 64, 0.5


def evaluation_states(system: systems.System, n: int = EVAL_COUNT) -> torch.Tensor:
    """The protocol's fixed initial states: n uniform in EVAL_BOX_FRACTION of the box, (n, n_x) float64."""
    lo, hi = system.box
    r = torch.rand(n, system.n_x, generator=torch.Generator().manual_seed(EVAL_SEED), dtype=torch.float64)
    return EVAL_BOX_FRACTION * (lo + (hi - lo) * r)


def summary(ev: "Evaluation") -> dict:
    """Scalar figures of an evaluation: success rate, mean settle step of the successful runs,
    and for a plant with a tracking error (the car) its mean over all runs (diverging runs included)."""
    settled = [v for v in ev.settle if v is not None]
    out = {"success_rate": ev.success_rate, "mean_settle_steps": sum(settled) / len(settled) if settled else None}
    if ev.tracking_error is not None:
        finite = [e for e in ev.tracking_error if e == e and e != float("inf")]
        out["tracking_error"] = sum(finite) / len(finite) if len(finite) == len(ev.tracking_error) else float("inf")
    return out


def grid_states(system: systems.System, half_widths: list[float], n: int) -> torch.Tensor:
    """A regular grid of n points per axis on [-h_i, h_i], shape (n^d, d) (for 2-state plants)."""
    axes = [torch.linspace(-h, h, n, dtype=torch.float64) for h in half_widths]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))
