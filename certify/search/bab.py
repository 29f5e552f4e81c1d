"""Branch-and-bound: prove or refute g(x) < 0 on {x in domain : rho0 <= level(x) <= rho}.

Boxes are processed in batches. For each box X with sound enclosures level(X), g(X):
- level(X) > rho or level(X) < rho0 entirely: outside the region, discarded;
- sup g(X) < -margin: proven;
- otherwise: bisected along the widest side relative to the domain (a box too small to split
  stays undecided).
Each batch also evaluates g at the centres of the undecided boxes and runs a few steps of
projected sign-gradient ascent inside the most suspicious ones, so a false claim ends with a
counterexample: a state x in the region with g(x) > 0 in plain float64 evaluation.

"verified" is returned only when every part of the domain was discarded or proven; children of a
split share the split plane exactly, so the boxes always cover the domain.

Budgets: ``max_boxes`` and ``time_limit`` stop one search; the active box budget
(:mod:`certify.search.progress`) grants each batch and the search bounds only the boxes it is granted, so it
never exceeds the budget; a stopped search is "undecided" (its unbounded boxes stay undecided).

Device: every tensor the search creates follows the device of ``prop.domain`` (random states are
drawn on the CPU from the seeded generator and moved, so a search draws the same states on any
device); the result's boxes and counterexample are moved to the CPU.
"""

from __future__ import annotations

import math
from time import perf_counter
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from certify.search import progress
from certify.bounds.network import check_method
from certify.bounds.closedloop import ClosedLoop
from certify.search.decrease import Decrease
from certify.bounds.intervals import DTYPE, Interval
from certify.certificate import Evidence
from certify.certificate.format import LEAF_BASE, LEAF_RULES


class Property(Protocol):
    domain: Interval

    def bounds(self, box: Interval, method: str) -> tuple[Interval, Interval]: ...

    def evaluate(self, x: torch.Tensor, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class BaBSettings:
    """Budgets and search effort. ``margin`` >= 0 is required of a proof: sup g(X) < -margin.
    ``method``: the bounds of each box, one of :data:`certify.bounds.network.METHODS` ("interval",
    "mean_value", "linear": certify.bounds.linear)."""

    method: str = "mean_value"
    margin: float = 0.0
    batch_size: int = 4096
    max_boxes: int = 2_000_000
    time_limit: float = 60.0
    #: boxes narrower than this fraction of the domain (on every side) are not split further
    min_width: float = 1e-7
    seed: int = 0
    n_samples: int = 4096
    attack_boxes: int = 64
    attack_steps: int = 8

    def __post_init__(self) -> None:
        check_method(self.method)


@dataclass
class BaBResult:
    """Outcome. ``counterexample`` is a state (n_x,) with rho0 <= level <= rho and g > 0."""

    status: Evidence  # verified | falsified | undecided (a string is read as its Evidence)
    counterexample: torch.Tensor | None
    counterexample_g: float | None
    n_boxes: int
    undecided_fraction: float
    proven_fraction: float
    wall_time: float
    margin: float
    method: str
    rho: float
    rho0: float
    undecided: Interval | None = field(default=None, repr=False)
    #: with ``record=True``: the proven boxes and the sound upper bound sup g over each (for maps)
    proven: Interval | None = field(default=None, repr=False)
    proven_g: torch.Tensor | None = field(default=None, repr=False)
    #: with ``record=True`` and "verified": the bisection tree the result stands on (the proof file,
    #: certify.check) as (root lo, root hi, codes): one uint8 per node in breadth-first order, left
    #: child before right; code d < LEAF_BASE splits the node along x_d at 0.5 lo_d + 0.5 hi_d,
    #: LEAF_BASE + rule closes a leaf by the rule (:data:`LEAF_RULES`)
    tree: tuple[torch.Tensor, torch.Tensor, "np.ndarray"] | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.status = Evidence(self.status)



class TreeRecord:
    """The bisection tree of a search, node by node: every box carries an id; a split records its
    dimension and its children's ids (left, left + 1), a closed box its leaf code."""

    def __init__(self) -> None:
        self.next_id = 1
        self.ids: list[torch.Tensor] = []
        self.codes: list[torch.Tensor] = []
        self.parents: list[torch.Tensor] = []
        self.children: list[torch.Tensor] = []

    def close(self, ids: torch.Tensor, rule: torch.Tensor) -> None:
        self.ids.append(ids)
        self.codes.append(rule.to(torch.int64) + LEAF_BASE)

    def split(self, ids: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Record the split of boxes ``ids`` along ``d``; the ids of their (left, right) children."""
        k = ids.numel()
        left = self.next_id + 2 * torch.arange(k, dtype=torch.int64, device=ids.device)
        self.next_id += 2 * k
        self.ids.append(ids)
        self.codes.append(d.reshape(-1).to(torch.int64))
        self.parents.append(ids)
        self.children.append(left)
        return left, left + 1

    def breadth_first(self) -> "np.ndarray":
        """The codes in breadth-first order (every node must have been closed or split)."""
        n = self.next_id
        code = np.full(n, -1, dtype=np.int64)
        code[torch.cat(self.ids).cpu().numpy()] = torch.cat(self.codes).cpu().numpy()
        child = np.full(n, -1, dtype=np.int64)
        if self.parents:
            child[torch.cat(self.parents).cpu().numpy()] = torch.cat(self.children).cpu().numpy()
        if (code < 0).any():
            raise ValueError("a node of the tree was neither closed nor split")
        out, level = [], np.zeros(1, dtype=np.int64)
        while level.size:
            c = code[level]
            out.append(c)
            inner = child[level[c < LEAF_BASE]]
            level = np.stack([inner, inner + 1], -1).reshape(-1)
        return np.concatenate(out).astype(np.uint8)


def _volume(lo: torch.Tensor, hi: torch.Tensor, scale: torch.Tensor) -> float:
    return float(((hi - lo) / scale).prod(-1).sum())


def uniform(shape: tuple, gen: torch.Generator, device: torch.device) -> torch.Tensor:
    """U[0, 1) float64 numbers drawn on the CPU from ``gen`` and moved to ``device`` (the same
    numbers on every device)."""
    return torch.rand(shape, generator=gen, dtype=DTYPE, device="cpu").to(device)


def _cpu(iv: Interval | None) -> Interval | None:
    return None if iv is None else Interval(iv.lo.cpu(), iv.hi.cpu())


class _Search:
    """Counterexample search: sampling and projected sign-gradient ascent inside boxes."""

    def __init__(self, prop: Property, rho: float, rho0: float, gen: torch.Generator):
        self.prop, self.rho, self.rho0, self.gen = prop, rho, rho0, gen

    def check(self, x: torch.Tensor) -> tuple[torch.Tensor, float] | None:
        """A witness among x: in the region and g > 0 (plain float64 evaluation)."""
        if x.shape[0] == 0:
            return None
        with torch.no_grad():
            level, g = self.prop.evaluate(x)
        ok = (level >= self.rho0) & (level <= self.rho) & (g > 0)
        if not bool(ok.any()):
            return None
        i = int(torch.where(ok, g, -torch.inf).argmax())
        return x[i].detach().clone(), float(g[i])

    def ascend(self, lo: torch.Tensor, hi: torch.Tensor, steps: int) -> tuple[torch.Tensor, float] | None:
        """Sign-gradient ascent on g minus a penalty for leaving the region, projected on [lo, hi]."""
        x = lo + (hi - lo) * uniform(lo.shape, self.gen, lo.device)
        step = 0.25 * (hi - lo)
        for _ in range(steps):
            hit = self.check(x)
            if hit is not None:
                return hit
            x = x.detach().requires_grad_(True)
            level, g = self.prop.evaluate(x, create_graph=True)
            scale = g.detach().abs().mean() + 1e-12
            lvl = level.detach().abs().mean() + 1e-12
            penalty = torch.relu(level - self.rho) + torch.relu(self.rho0 - level)
            obj = g / scale - 10.0 * penalty / lvl
            (grad,) = torch.autograd.grad(obj.sum(), x)
            x = torch.minimum(torch.maximum(x.detach() + step * torch.sign(grad), lo), hi)
            step = 0.7 * step
        return self.check(x)


def branch_and_bound(prop: Property, rho: float, rho0: float = 0.0, settings: BaBSettings = BaBSettings(),
                     record: bool | str = False) -> BaBResult:
    """Prove or refute g < 0 on {x in prop.domain : rho0 <= level(x) <= rho} (module docstring).

    ``record`` keeps the bisection tree with the rule that closed each leaf (``tree``: a few bytes
    per box) and, unless it is ``"tree"``, every proven box with its bound sup g(X) (``proven``,
    for maps; memory grows with the box count)."""
    t0 = perf_counter()
    gen = torch.Generator().manual_seed(settings.seed)
    dom = prop.domain
    dlo, dhi = dom.lo.reshape(-1), dom.hi.reshape(-1)
    dev = dlo.device
    scale = dhi - dlo
    search = _Search(prop, rho, rho0, gen)

    def result(status: str, hit=None, n=0, undecided=None) -> BaBResult:
        und = 0.0 if undecided is None else _volume(undecided.lo, undecided.hi, scale)
        return BaBResult(
            status=status,
            counterexample=None if hit is None else hit[0].cpu(),
            counterexample_g=None if hit is None else hit[1],
            n_boxes=n,
            undecided_fraction=und,
            proven_fraction=proven_vol,
            wall_time=perf_counter() - t0,
            margin=settings.margin,
            method=settings.method,
            rho=rho,
            rho0=rho0,
            undecided=_cpu(undecided),
            proven=_cpu(Interval(torch.cat(kept_lo), torch.cat(kept_hi))) if record and kept_lo else None,
            proven_g=torch.cat(kept_g).cpu() if record and kept_g else None,
            tree=(dlo.cpu().clone(), dhi.cpu().clone(), tree.breadth_first()) if record and status == Evidence.VERIFIED else None,
        )

    proven_vol = outside_vol = 0.0
    kept_lo: list[torch.Tensor] = []
    kept_hi: list[torch.Tensor] = []
    kept_g: list[torch.Tensor] = []
    tree = TreeRecord()
    # falsify first: a false claim should fail fast
    x0 = dlo + scale * uniform((settings.n_samples, dlo.numel()), gen, dev)
    hit = search.check(x0)
    if hit is None and settings.attack_steps > 0:
        n = min(settings.attack_boxes, settings.n_samples)
        hit = search.ascend(dlo.expand(n, -1), dhi.expand(n, -1), 2 * settings.attack_steps)
    if hit is not None:
        return result(Evidence.FALSIFIED, hit)

    lo_stack, hi_stack = dlo.unsqueeze(0), dhi.unsqueeze(0)
    id_stack = torch.zeros(1, dtype=torch.int64, device=dev)  # (the tree's node ids, with record)
    stuck_lo, stuck_hi = [], []
    n_boxes = 0
    while lo_stack.shape[0] > 0:
        if n_boxes >= settings.max_boxes:
            break
        if perf_counter() - t0 > settings.time_limit:
            progress.time_stop(progress.current_stage())
            break
        b = progress.take(min(settings.batch_size, lo_stack.shape[0]))
        if b == 0:  # the box budget is spent
            break
        lo, hi = lo_stack[-b:], hi_stack[-b:]
        lo_stack, hi_stack = lo_stack[:-b], hi_stack[:-b]
        ids, id_stack = id_stack[-b:], id_stack[:-b]
        n_boxes += b
        level, g = prop.bounds(Interval(lo, hi), settings.method)
        # written as positive comparisons: a NaN bound never discards or proves a box
        outside = (level.lo > rho) | (level.hi < rho0)
        proven = ~outside & (g.hi < -settings.margin)
        open_ = ~(outside | proven)
        proven_vol += _volume(lo[proven], hi[proven], scale)
        outside_vol += _volume(lo[outside], hi[outside], scale)
        progress.report(max(0.0, 1.0 - proven_vol - outside_vol))
        if record:
            if record != "tree":
                kept_lo.append(lo[proven])
                kept_hi.append(hi[proven])
                kept_g.append(g.hi[proven])
            closed = outside | proven
            rule = torch.where(level.lo > rho, LEAF_RULES["above"],
                               torch.where(level.hi < rho0, LEAF_RULES["below"], LEAF_RULES["proven"]))
            if settings.method == "linear":  # closed by the linear rules: certify.check re-proves such leaves its own way
                rule = torch.full_like(rule, LEAF_RULES["linear"])
            tree.close(ids[closed], rule[closed])
        lo, hi, g_hi = lo[open_], hi[open_], g.hi[open_]
        ids = ids[open_] if record else ids
        if lo.shape[0] == 0:
            continue
        hit = search.check(0.5 * lo + 0.5 * hi)
        if hit is None and settings.attack_steps > 0:
            worst = torch.argsort(torch.nan_to_num(g_hi, nan=math.inf), descending=True)[: settings.attack_boxes]
            hit = search.ascend(lo[worst], hi[worst], settings.attack_steps)
        if hit is not None:
            und = Interval(torch.cat([lo_stack, lo]), torch.cat([hi_stack, hi]))
            return result(Evidence.FALSIFIED, hit, n_boxes, und)
        # bisect the widest side (relative to the domain)
        rel = (hi - lo) / scale
        small = rel.amax(-1) < settings.min_width
        if bool(small.any()):
            stuck_lo.append(lo[small])
            stuck_hi.append(hi[small])
            lo, hi, rel = lo[~small], hi[~small], rel[~small]
            ids = ids[~small] if record else ids
        d = rel.argmax(-1, keepdim=True)
        a, z = lo.gather(-1, d), hi.gather(-1, d)
        m = (0.5 * a + 0.5 * z).clamp(a, z)
        stuck = ((m <= a) | (m >= z)).squeeze(-1)  # no float strictly between: cannot split
        if bool(stuck.any()):
            stuck_lo.append(lo[stuck])
            stuck_hi.append(hi[stuck])
            lo, hi, d, m = lo[~stuck], hi[~stuck], d[~stuck], m[~stuck]
            ids = ids[~stuck] if record else ids
        left_hi = hi.scatter(-1, d, m)
        right_lo = lo.scatter(-1, d, m)
        lo_stack = torch.cat([lo_stack, lo, right_lo])
        hi_stack = torch.cat([hi_stack, left_hi, hi])
        if record:
            left, right = tree.split(ids, d)
            id_stack = torch.cat([id_stack, left, right])

    und_lo = torch.cat([lo_stack, *stuck_lo]) if stuck_lo else lo_stack
    und_hi = torch.cat([hi_stack, *stuck_hi]) if stuck_hi else hi_stack
    if und_lo.shape[0] == 0:
        return result(Evidence.VERIFIED, None, n_boxes, None)
    return result(Evidence.UNDECIDED, None, n_boxes, Interval(und_lo, und_hi))


def verify_decrease(
    cl: ClosedLoop,
    rho: float,
    rho0: float = 0.0,
    kappa: float = 0.0,
    domain: Any = None,
    settings: BaBSettings = BaBSettings(),
) -> BaBResult:
    """Prove or refute the decrease of V on {rho0 <= V <= rho} for the closed loop u = sat(pi(x))."""
    prop = Decrease(cl, kappa=kappa, domain=domain)
    return branch_and_bound(prop, rho, rho0, settings)
