"""Proposition 2 margins of the closed loop u = sat(pi(x)) for a new task xi_new.

Mean dynamics: fbar(x, u) = sum_k w_k f(x, u; xi_k), a fixed quadrature of f over p(Xi) (uniform
on the training box): tensor-product Gauss-Legendre with ``nodes`` points per parameter (default),
or the plain average over ``samples`` seeded uniform draws. This finite average *is* what "mean
dynamics" means in a certificate (it is exact for f polynomial in xi of degree < 2 nodes).
delta_new(x) = f(x, u; xi_new) - fbar(x, u). On the region Omega (the margin domain):

- ``region="certified"`` (default, when the region of attraction proved a level rho > rho0): the
  certified set minus the proven ellipsoid, Omega = {x in box : V(x) <= rho} minus {x^T P x < c}
  (E holds {V <= rho0}; Omega lies in the ring {rho0 <= V <= rho} where the decrease is proven, and
  outside the ball |x| < r = sqrt(c / lambda_max(P)) inscribed in E);
- ``region="box"`` (and the fallback when no such level is proven): the domain box (the state box
  scaled by ``domain_scale``) minus the ball |x| < r, r = ``ball_fraction`` x its smallest half-width.

On Omega:

    eta0      = inf  -grad V(x) . fbar(x, u) / |x|^2       (nominal decrease rate)
    c_delta   = sup  |grad V(x) . delta_new(x)| / |x|^2
    L_V       = sup  |grad V(x)|,        eps_delta = sup |delta_new(x)|
    verdict   : c_delta < eta0  =>  Vdot(x) <= -(eta0 - c_delta) |x|^2 < 0 for the new task.

The coarser bound c_delta <= L_V eps_delta / r^2 follows from Cauchy-Schwarz and |x| >= r.
Each figure has a ``sampled`` value (extreme over N seeded states in Omega: a sup is >= nothing
more than this) and a ``verified`` bound (branch-and-bound over boxes covering Omega with sound
enclosures: the true sup is <= it whatever the budget, since it is the max over all kept boxes).
D's fit error |D(x, u) - grad V . f(x, u; xi_new)| is sampled only: D is never used in a proof.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from time import perf_counter
from typing import Any, Callable, Iterable

import numpy as np
import torch
from torch import nn

from certify.search import progress
from certify.search.bab import TreeRecord
from certify.bounds.network import bounds as net_bounds
from certify.certificate.document import Evidence
from certify.bounds.closedloop import ClosedLoop, float64_copy
from certify.bounds.intervals import DTYPE, Interval, IntervalError, as_box
from certify.bounds.jets import Jet, NotSmooth, mean_value
from certify.certificate.format import SUP_RULES
from systems import System


#: the margin domains of MarginSettings.region
REGIONS = ("certified", "box")


@dataclass(frozen=True)
class MarginSettings:
    """Quadrature of fbar, the excluded ball, sampling and bounding effort."""

    quadrature: str = "gauss"  # "gauss" | "samples"
    #: the margin domain (module docstring): "certified" (S minus the proven ellipsoid) or "box"
    region: str = "certified"
    nodes: int = 3
    samples: int = 64
    #: radius of the excluded ball, as a fraction of the smallest half-width of the domain
    ball_fraction: float = 0.1
    #: the domain is the certification box scaled by this factor about 0
    domain_scale: float = 1.0
    n_samples: int = 4096
    method: str = "mean_value"
    batch_size: int = 1024
    max_boxes: int = 200_000
    time_limit: float = 8.0
    #: stop refining a sup when bound - sampled <= rel_tol * |sampled| + abs_tol
    rel_tol: float = 0.02
    abs_tol: float = 1e-9
    beta: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.region not in REGIONS:
            raise ValueError(f"margins region must be one of {REGIONS}, got {self.region!r}")


def mean_nodes(system: System, settings: MarginSettings = MarginSettings()) -> tuple[torch.Tensor, torch.Tensor, str]:
    """(xi_k (K, p), w_k (K,), description) of the fixed quadrature of p(Xi) = U[low, high]."""
    lo, hi = system.params.low, system.params.high
    p = system.params.dim
    if settings.quadrature == "gauss":
        t, w = np.polynomial.legendre.leggauss(settings.nodes)
        t, w = 0.5 * (t + 1.0), 0.5 * w  # on [0, 1], weights summing to 1
        pts = np.array(list(itertools.product(t, repeat=p)))
        wts = np.prod(np.array(list(itertools.product(w, repeat=p))), axis=1)
        xis = lo + (hi - lo) * torch.as_tensor(pts, dtype=DTYPE)
        desc = f"tensor Gauss-Legendre, {settings.nodes} nodes per parameter ({len(wts)} nodes), p(Xi) uniform on the training box"
        return xis, torch.as_tensor(wts, dtype=DTYPE), desc
    if settings.quadrature == "samples":
        gen = torch.Generator().manual_seed(settings.seed)
        xis = system.params.sample(settings.samples, gen)
        desc = f"average over {settings.samples} uniform samples of the training box (seed {settings.seed})"
        return xis, torch.full((settings.samples,), 1.0 / settings.samples, dtype=DTYPE), desc
    raise ValueError(f"quadrature must be 'gauss' or 'samples', got {settings.quadrature!r}")


#: the quantities bounded over boxes, and which need V's jets, f's jets (both for the ratios)
BOX_QUANTITIES = ("vdot_ratio", "q_ratio", "grad_norm", "delta_norm")
NEEDS_V = frozenset({"vdot_ratio", "q_ratio", "grad_norm"})
NEEDS_F = frozenset({"vdot_ratio", "q_ratio", "delta_norm"})
_RATIO_OF = {"vdot": "vdot_nominal", "q": "q_delta"}


class Terms:
    """grad V . fbar, grad V . delta_new, |grad V|, |delta_new| on points and on boxes."""

    QUANTITIES = ("vdot_nominal", "q_delta", "grad_norm", "delta_norm")

    def __init__(self, cl: ClosedLoop, xis: torch.Tensor, w: torch.Tensor):
        self.cl, self.system, self.xis, self.w = cl, cl.system, xis, w
        self.xi_new = cl.xi_point
        self.V, self.V64 = cl.V, cl.V64

    # ---- plain float64 -----------------------------------------------------------------------
    def fbar_delta(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = self.cl.u64(x)
        fbar = (self.w[:, None, None] * self.system.f(x[None], u[None], self.xis[:, None, :])).sum(0)
        return fbar, self.system.f(x, u, self.xi_new) - fbar

    def evaluate(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        x = x.to(DTYPE).detach()
        gV = self.cl.V_and_grad64(x)[1]
        fbar, delta = self.fbar_delta(x)
        return {"vdot_nominal": (gV * fbar).sum(-1), "q_delta": (gV * delta).sum(-1),
                "grad_norm": gV.norm(dim=-1), "delta_norm": delta.norm(dim=-1)}

    # ---- sound enclosures over boxes X (B, n) ------------------------------------------------
    def _f_parts(self, x: Any) -> tuple[Any, Any]:
        """Enclosures of fbar and delta_new over x: fbar = sum_k w_k f(x, u; xi_k), summed in node
        order with outward rounding; each f(x, u; xi_k) is a sound enclosure whether it comes from
        one broadcast call over all nodes or from one call per node."""
        u = self.cl.u(x)
        per_node = self._f_all_nodes(x, u)
        fbar = None
        for k, w_k in enumerate(self.w):
            f_k = per_node[k] if per_node is not None else self.system.f(x, u, self.xis[k])
            term = f_k * Interval.point(w_k)
            fbar = term if fbar is None else fbar + term
        return fbar, self.system.f(x, u, self.xi_new) - fbar

    def _f_all_nodes(self, x: Any, u: Any) -> Any:
        """f(x, u; xi_k) for every node at once, shape (K, *x.shape), the x-only parts (sin theta...)
        computed once; None when the plant's dynamics do not broadcast over a leading node axis."""
        K, p = self.xis.shape
        xi = self.xis.reshape(K, *([1] * (x.ndim - 1)), p)
        try:
            F = self.system.f(x, u, xi)
        except (RuntimeError, ValueError, IndexError, TypeError):
            return None
        return F if tuple(F.shape) == (K, *x.shape) else None

    def bounds(self, X: Interval, method: str, wanted: Iterable[str] = BOX_QUANTITIES) -> dict[str, Interval]:
        """Enclosures over each box of the ``wanted`` quantities (of :data:`BOX_QUANTITIES`) and of
        ``vdot_nominal``/``q_delta`` with their ratios; ``*_ratio`` divide by |x|^2 (X must avoid 0).
        Only the parts the wanted quantities need are computed (V's jets, f's jets or both)."""
        wanted = frozenset(wanted)
        if method == "mean_value":
            try:
                return self._mean_value(X, wanted)
            except NotSmooth:
                pass
        return self._interval(X, wanted)

    def _interval(self, X: Interval, wanted: frozenset) -> dict[str, Interval]:
        out = {}
        grad = self.V(Jet.seed(X, 1)).grad if wanted & NEEDS_V else None
        if wanted & NEEDS_F:
            fbar, delta = self._f_parts(X)
            out["delta_norm"] = _norm(delta)
            if grad is not None:
                nsq = (X * X).sum(-1)
                for name, F in (("vdot", fbar), ("q", delta)):
                    key = _RATIO_OF[name]
                    out[key] = (grad * F).sum(-1)
                    out[f"{name}_ratio"] = out[key] / nsq
        if grad is not None:
            out["grad_norm"] = _norm(grad)
        return out

    def _mean_value(self, X: Interval, wanted: frozenset) -> dict[str, Interval]:
        # the ratios get their own centred form: h = q / |x|^2 is homogeneous of degree 0 for
        # quadratic-like q, and dividing two separate enclosures would lose O(width / |x|)
        c = X.mid
        C = Interval.point(c)
        out = {}
        if wanted & NEEDS_V:
            V2 = self.V(Jet.seed(X, 2))
            G, Vc = Jet(V2.grad, V2.hess), self.V(Jet.seed(C, 1))
            out["grad_norm"] = _norm(mean_value(G, Vc.grad, X, c))
        if wanted & NEEDS_F:
            xj = Jet.seed(X, 1)
            fbar_j, delta_j = self._f_parts(xj)
            fbar_c, delta_c = self._f_parts(C)
            out["delta_norm"] = _norm(mean_value(delta_j, delta_c, X, c))
        if wanted & NEEDS_V and wanted & NEEDS_F:
            nsq_j, nsq_c = (xj * xj).sum(-1), (C * C).sum(-1)
            for name, Fj, Fc in (("vdot", fbar_j, fbar_c), ("q", delta_j, delta_c)):
                qj, qc = (G * Fj).sum(-1), (Vc.grad * Fc).sum(-1)
                key = _RATIO_OF[name]
                out[key] = mean_value(qj, qc, X, c)
                ratio = mean_value(qj / nsq_j, qc / nsq_c, X, c)
                out[f"{name}_ratio"] = ratio.intersect(out[key] / nsq_j.val)
        return out


def _norm(v: Interval) -> Interval:
    return (v * v).sum(-1).sqrt()


@dataclass
class Sup:
    """sup of a function over Omega: sampled (a lower estimate, with its state) and a sound bound."""

    sampled: float
    witness: list
    verified: float  # math.inf when no finite bound was obtained
    n_samples: int
    n_boxes: int
    wall_time: float
    #: the bisection tree of the boxes (root lo, root hi, codes as :attr:`certify.search.bab.BaBResult.tree`,
    #: leaf rules :data:`SUP_RULES`): what ``verified`` is the max over (the proof file, certify.check)
    tree: tuple | None = None


def _region_samples(domain: Interval, r: float, n: int, gen: torch.Generator) -> torch.Tensor:
    lo, hi = domain.lo.reshape(-1), domain.hi.reshape(-1)
    x = lo + (hi - lo) * torch.rand(4 * n, lo.numel(), generator=gen, dtype=DTYPE)
    return x[x.norm(dim=-1) >= r][:n]


#: the relative margin of a verified sup above the max of its boxes' bounds (sup_over_region): the
#: checker's own bounds came out up to 1.4e-9 relative above the search's on the pendulum (its libm
#: widening, 2^-40 against 2^-44, carried through V's second-order jets and the division by |x|^2)
PAD = 1e-7


@dataclass(frozen=True)
class CertifiedSet:
    """The margin domain S minus E: S = {x in box : V(x) <= rho} of the loop ``cl`` (its V), E =
    {x^T P x < c} the proven ellipsoid that holds {V <= rho0}."""

    cl: ClosedLoop
    rho: float
    P: np.ndarray
    c: float

    def radius(self) -> float:
        """r with the ball |x| < r inside E: sqrt(c / lambda_max(P)), lambda_max bounded above."""
        P = 0.5 * (self.P + self.P.T)
        lam = float(np.linalg.eigvalsh(P)[-1]) + 1e-9 * float(np.linalg.norm(P)) + 1e-300
        return math.sqrt(self.c / lam) * (1 - 1e-6)

    def excluded(self, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(outside S, inside E) per box: V > rho on the whole box, x^T P x < c on the whole box."""
        X = Interval(lo, hi)
        try:
            out = net_bounds(self.cl.V, X, method="mean_value").lo > self.rho
        except (NotSmooth, IntervalError):
            out = torch.zeros(lo.shape[0], dtype=torch.bool)
        P = torch.as_tensor(self.P, dtype=DTYPE)
        W = ((X @ P) * X).sum(-1)
        return out, W.hi < self.c

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """Which states lie in Omega (plain float64: for the samples)."""
        with torch.no_grad():
            v = self.cl.V64(x)
            w = ((x @ torch.as_tensor(self.P, dtype=DTYPE)) * x).sum(-1)
        return (v <= self.rho) & (w >= self.c)

#: each sup of Proposition 2: (the point quantity, the box enclosure, and how h is read from them)
SUPS = {
    "minus_eta0": "vdot_ratio",  # sup of Vdot_nominal / |x|^2 = -eta0
    "c_delta": "q_ratio",
    "L_V": "grad_norm",
    "eps_delta": "delta_norm",
}


def _point_values(terms: Terms, x: torch.Tensor) -> dict[str, torch.Tensor]:
    """h at the states x for every sup of :data:`SUPS` (plain float64, one evaluation)."""
    e = terms.evaluate(x)
    nsq = x.norm(dim=-1) ** 2
    return {"minus_eta0": e["vdot_nominal"] / nsq, "c_delta": e["q_delta"].abs() / nsq,
            "L_V": e["grad_norm"], "eps_delta": e["delta_norm"]}


def _box_uppers(terms: Terms, X: Interval, method: str, names: Iterable[str]) -> dict[str, torch.Tensor]:
    """Sound upper bounds of h over each box for the sups ``names`` (one enclosure pass)."""
    b = terms.bounds(X, method, {SUPS[q] for q in names})
    read = {"minus_eta0": lambda: b["vdot_ratio"].hi, "c_delta": lambda: b["q_ratio"].abs().hi,
            "L_V": lambda: b["grad_norm"].hi, "eps_delta": lambda: b["delta_norm"].hi}
    return {q: read[q]() for q in names}


@dataclass
class _Tree:
    """One sup's branch-and-bound: boxes (lo, hi) covering Omega, their upper bounds ``ub`` (inf
    until computed, ``fresh`` marks those), the sampled max ``best`` at ``best_x``."""

    lo: torch.Tensor
    hi: torch.Tensor
    ub: torch.Tensor
    fresh: torch.Tensor
    best: float
    best_x: torch.Tensor
    n_boxes: int = 0
    elapsed: float = 0.0
    bound: float = math.inf
    done: bool = False
    #: the node id of each box and the bisection tree so far (certify.search.bab.TreeRecord)
    ids: torch.Tensor | None = None
    record: TreeRecord | None = None

    @staticmethod
    def start(domain: Interval, hs: torch.Tensor, xs: torch.Tensor) -> "_Tree":
        i = int(torch.nan_to_num(hs, nan=-math.inf).argmax())
        return _Tree(domain.lo.reshape(1, -1).clone(), domain.hi.reshape(1, -1).clone(),
                     torch.full((1,), math.inf, dtype=DTYPE), torch.ones(1, dtype=torch.bool), float(hs[i]), xs[i],
                     ids=torch.zeros(1, dtype=torch.int64), record=TreeRecord())

    def tree(self, domain: Interval) -> tuple:
        """The finished tree: every box still kept is a leaf bounded by ``ub`` (rule 'bounded')."""
        self.record.close(self.ids, torch.full(self.ids.shape, SUP_RULES["bounded"]))
        return domain.lo.reshape(-1).clone(), domain.hi.reshape(-1).clone(), self.record.breadth_first()

    def prune(self, r: float, region: "CertifiedSet | None" = None) -> None:
        """Drop the boxes wholly outside Omega (inside the open ball; with ``region``, outside S or
        inside E); the bound is the max over the rest."""
        far = torch.maximum(self.lo.abs(), self.hi.abs()).norm(dim=-1)
        rule = torch.full(far.shape, -1, dtype=torch.int64)
        rule[far < r] = SUP_RULES["ball"]
        if region is not None and bool((rule < 0).any()):
            todo = torch.where(rule < 0)[0]
            out, inside = region.excluded(self.lo[todo], self.hi[todo])
            rule[todo[inside]] = SUP_RULES["inside_E"]
            rule[todo[out & ~inside]] = SUP_RULES["outside_S"]
        keep = rule < 0
        self.record.close(self.ids[~keep], rule[~keep])
        self.ids = self.ids[keep]
        self.lo, self.hi, self.ub, self.fresh = self.lo[keep], self.hi[keep], self.ub[keep], self.fresh[keep]
        self.bound = float(self.ub.max()) if self.ub.numel() else -math.inf

    def finished(self, s: MarginSettings) -> bool:
        """Within tolerance of the sampled value, or out of budget (boxes or this sup's time)."""
        close = self.bound - self.best <= s.rel_tol * abs(self.best) + s.abs_tol
        return close or self.n_boxes >= s.max_boxes or self.elapsed > s.time_limit

    def split(self, scale: torch.Tensor, s: MarginSettings) -> torch.Tensor:
        """Bisect the worst boxes along their widest side (relative to the domain); their centres."""
        k = min(s.batch_size // 2 or 1, self.ub.numel())
        worst = torch.topk(torch.nan_to_num(self.ub, nan=math.inf), k).indices
        lo, hi = self.lo[worst], self.hi[worst]
        d = ((hi - lo) / scale).argmax(-1, keepdim=True)
        m = 0.5 * (lo.gather(-1, d) + hi.gather(-1, d))
        left_hi, right_lo = hi.scatter(-1, d, m), lo.scatter(-1, d, m)
        rest = torch.ones(self.ub.numel(), dtype=torch.bool)
        rest[worst] = False
        left_id, right_id = self.record.split(self.ids[worst], d)
        self.ids = torch.cat([self.ids[rest], left_id, right_id])
        self.lo = torch.cat([self.lo[rest], lo, right_lo])
        self.hi = torch.cat([self.hi[rest], left_hi, hi])
        self.ub = torch.cat([self.ub[rest], torch.full((2 * k,), math.inf, dtype=DTYPE)])
        self.fresh = torch.cat([self.fresh[rest], torch.ones(2 * k, dtype=torch.bool)])
        return 0.5 * (torch.cat([lo, right_lo]) + torch.cat([left_hi, hi]))

    def see(self, cen: torch.Tensor, hc: torch.Tensor) -> None:
        """Centres of new boxes improve the sampled value (the first maximum, as by argmax)."""
        jc = int(torch.nan_to_num(hc, nan=-math.inf).argmax())
        if float(hc[jc]) > self.best:
            self.best, self.best_x = float(hc[jc]), cen[jc]


def _bound_fresh(trees: dict[str, _Tree], box_fn: Callable, chunk: int) -> None:
    """Upper bounds of every tree's fresh boxes, each distinct box enclosed once for all trees
    that hold it (one ``box_fn(X, names)`` per set of holders); inf where a box holds 0 (|x|^2 has
    no positive lower bound) or its enclosure fails (IntervalError, NaN)."""
    names = list(trees)
    idx = {q: torch.where(t.fresh)[0] for q, t in trees.items()}
    ok = {q: ~((t.lo[idx[q]] <= 0) & (t.hi[idx[q]] >= 0)).all(-1) for q, t in trees.items()}
    rows = torch.cat([torch.cat([t.lo[idx[q]][ok[q]], t.hi[idx[q]][ok[q]]], -1) for q, t in trees.items()])
    uniq, inv = torch.unique(rows, dim=0, return_inverse=True) if rows.shape[0] else (rows, rows[:, 0].long())
    holders = torch.zeros(uniq.shape[0], dtype=torch.long)
    parts = dict(zip(names, inv.split([int(ok[q].sum()) for q in names])))
    for i, q in enumerate(names):
        holders[parts[q]] |= 1 << i
    ub = {q: torch.full((uniq.shape[0],), math.inf, dtype=DTYPE) for q in names}
    n = trees[names[0]].lo.shape[-1]
    for mask in holders.unique().tolist():
        group = [q for i, q in enumerate(names) if mask >> i & 1]
        sel = torch.where(holders == mask)[0]
        for s in range(0, sel.numel(), chunk):
            j = sel[s : s + chunk]
            t0 = perf_counter()
            try:
                vals = box_fn(Interval(uniq[j, :n], uniq[j, n:]), group)
                for q in group:
                    ub[q][j] = torch.where(torch.isnan(vals[q]), math.inf, vals[q])
            except IntervalError:
                pass
            for q in group:
                trees[q].elapsed += (perf_counter() - t0) / len(group)
    for q, t in trees.items():
        got = torch.full((idx[q].numel(),), math.inf, dtype=DTYPE)
        got[ok[q]] = ub[q][parts[q]]
        t.ub[idx[q]] = got
        t.fresh[:] = False
        t.n_boxes += idx[q].numel()


def _see_centres(trees: dict[str, _Tree], centres: dict[str, torch.Tensor], point_fn: Callable, r: float,
                 region: "CertifiedSet | None" = None) -> None:
    """Evaluate each tree's new centres in Omega, once per distinct set of centres."""
    done: list[tuple[torch.Tensor, dict]] = []
    for q, cen in centres.items():
        t0 = perf_counter()
        cen = cen[cen.norm(dim=-1) >= r]
        if region is not None and cen.shape[0]:
            cen = cen[region.contains(cen)]
        if not cen.shape[0]:
            continue
        hit = next((h for c, h in done if c.shape == cen.shape and torch.equal(c, cen)), None)
        if hit is None:
            with torch.no_grad():
                hit = point_fn(cen)
            done.append((cen, hit))
        trees[q].see(cen, hit[q])
        trees[q].elapsed += perf_counter() - t0


def sup_over_region(
    point_fn: Callable[[torch.Tensor], dict[str, torch.Tensor]],
    box_fn: Callable[[Interval, list[str]], dict[str, torch.Tensor]],
    names: Iterable[str],
    domain: Interval,
    r: float,
    x_samples: torch.Tensor,
    settings: MarginSettings,
    region: CertifiedSet | None = None,
) -> dict[str, Sup]:
    """Sampled max and a verified upper bound of each h_q over {x in domain : |x| >= r} (with
    ``region``, also V <= rho and x^T P x >= c: boxes wholly outside S or inside E are dropped).

    ``point_fn(x)`` gives every h_q at states, ``box_fn(X, names)`` upper bounds of the named h_q
    over boxes. One branch-and-bound per q: boxes entirely inside the ball are dropped; every
    other box keeps an upper bound (inf when a box holds 0 or its enclosure fails), and the worst
    boxes are split until the bound is within tolerance of the sampled value or the budget ends.
    The bound is the max over all kept boxes, which cover Omega, so it is sound at any stopping
    point. The trees run in lockstep and a box that several of them hold (the same lo and hi) is
    enclosed once for all: each tree makes the decisions a lone run would, on the same bounds.
    Each q's time is its share of the shared work (``time_limit`` applies per q).
    """
    t0 = perf_counter()
    with torch.no_grad():
        hs = point_fn(x_samples)
    names = list(names)
    trees = {q: _Tree.start(domain, hs[q], x_samples) for q in names}
    for t in trees.values():
        t.elapsed = (perf_counter() - t0) / len(names)
    scale = (domain.hi - domain.lo).reshape(-1)
    active = dict(trees)
    # (the box budget, certify.search.progress: a tree splits only when its new boxes fit, so every box
    # kept is bounded; the boxes are counted per tree, a box two trees share twice)
    fresh = sum(int(t.fresh.sum()) for t in active.values())
    if not progress.room(fresh):
        active = {}
    progress.take(fresh if active else 0)
    while active:
        _bound_fresh(active, box_fn, settings.batch_size * len(active))
        centres, planned = {}, 0
        for q, t in list(active.items()):
            t.prune(r, region)
            new = 2 * min(settings.batch_size // 2 or 1, t.ub.numel())
            if t.finished(settings) or not progress.room(planned + new):
                del active[q]
            else:
                centres[q] = t.split(scale, settings)
                planned += new
        progress.take(planned)
        _see_centres(active, centres, point_fn, r, region)
    # the bound is stated a relative PAD above the max of the boxes' bounds (still an upper bound of
    # the sup), so that an independent checker, whose own rounding is a little wider (certify.check),
    # can confirm it
    return {q: Sup(t.best, t.best_x.tolist(), t.bound + PAD * abs(t.bound), int(x_samples.shape[0]), t.n_boxes, t.elapsed,
                   t.tree(domain)) for q, t in trees.items()}


@dataclass
class DFit:
    """|D(x, sat(pi(x))) - Vdot(x)| over the region's samples (sampled; D is never used in a proof)."""

    max: float
    mean: float
    relative_rms: float
    n: int
    state: list


@dataclass
class Margins:
    """Proposition 2 for one task: the sups (sampled and verified), the verdict, D's fit.

    ``sups`` holds ``minus_eta0`` (sup of Vdot_nominal / |x|^2, so eta0 = -it), ``c_delta``,
    ``L_V`` and ``eps_delta``; ``n`` samples at confidence ``1 - beta``; ``method`` the enclosure.
    """

    sups: dict[str, Sup]
    n: int
    beta: float
    method: str
    verdict: Evidence
    verdict_margin: float | None
    coarse: float | None
    d_fit: DFit | None
    mean_dynamics: str
    radius: float
    domain: list
    wall_time: float
    #: the quadrature of fbar: nodes xi_k (K, p) and weights w_k (the proof file)
    xis: Any = None
    weights: Any = None
    #: the margin domain: {"kind": "certified", "rho", "P", "c", "text"} or {"kind": "box", "text"}
    region: dict | None = None

    @property
    def eta0(self) -> tuple[float, float]:
        """(sampled, verified) eta0: an upper bound of the infimum from samples, a sound lower bound."""
        s = self.sups["minus_eta0"]
        return -s.sampled, -s.verified

    @property
    def holds(self) -> bool | None:
        """The verdict c_delta < eta0: True, False (refuted by samples) or None."""
        return {Evidence.VERIFIED: True, Evidence.SAMPLED: True, Evidence.FALSIFIED: False}.get(self.verdict)


#: fewer states of the certified set minus E than this among at most MAX_REGION_DRAWS uniform draws of
#: the box (in chunks of REGION_CHUNK): the box domain instead
MIN_REGION_SAMPLES, MAX_REGION_DRAWS, REGION_CHUNK = 64, 4_194_304, 65_536


def proposition2(cl: ClosedLoop, D: nn.Module | None = None, settings: MarginSettings = MarginSettings(),
                 certified: CertifiedSet | None = None) -> Margins:
    """eta0, c_delta, L_V, eps_delta and the verdict c_delta < eta0 for the task of ``cl`` about
    its box (module docstring); D's fit error in the loop's time setting when D is given.
    ``certified``: the certified set minus its proven ellipsoid, the domain when ``settings.region``
    is "certified" (without it, or when its draws hold too few states, the box domain, said so in
    ``Margins.region``)."""
    t0 = perf_counter()
    system = cl.system
    lo, hi = cl.box.lo, cl.box.hi
    gen = torch.Generator().manual_seed(settings.seed)
    region, xs, why = None, None, ""
    if settings.region == "certified" and certified is not None:
        dom = as_box(lo.to(DTYPE), hi.to(DTYPE))
        r = certified.radius()
        keep, drawn = [], 0
        while drawn < MAX_REGION_DRAWS and sum(k.shape[0] for k in keep) < settings.n_samples:
            draws = lo + (hi - lo) * torch.rand(REGION_CHUNK, lo.numel(), generator=gen, dtype=DTYPE)
            keep.append(draws[certified.contains(draws)])
            drawn += REGION_CHUNK
        kept = torch.cat(keep)[: settings.n_samples]
        if kept.shape[0] >= MIN_REGION_SAMPLES:
            region, xs = certified, kept
        else:
            why = (f" (the certified set minus E held {kept.shape[0]} of {drawn} uniform draws, fewer than "
                   f"{MIN_REGION_SAMPLES}: too thin to sample)")
    elif settings.region == "certified":
        why = " (no level rho > rho0 was certified)"
    if region is None:
        dom = as_box(settings.domain_scale * lo.to(DTYPE), settings.domain_scale * hi.to(DTYPE))
        half = 0.5 * (dom.hi - dom.lo)
        r = settings.ball_fraction * float(half.min())
        xs = _region_samples(dom, r, settings.n_samples, gen)
        record = {"kind": "box", "text": f"the box {'' if settings.domain_scale == 1 else f'scaled by {settings.domain_scale:g} '}"
                  f"minus the ball |x| < {r:.4g}{why}"}
    else:
        record = {"kind": "certified", "rho": float(certified.rho), "P": np.asarray(certified.P, dtype=np.float64).tolist(),
                  "c": float(certified.c), "text": f"the certified set S = {{x in box : V(x) <= {certified.rho:.6g}}} minus the "
                  f"proven ellipsoid {{x^T P x < {certified.c:.6g}}} (where the decrease is proven; |x| >= {r:.4g} there)"}
    xis, w, desc = mean_nodes(system, settings)
    terms = Terms(cl, xis, w)
    N = int(xs.shape[0])
    m = settings.method

    sups = sup_over_region(lambda x: _point_values(terms, x), lambda X, q: _box_uppers(terms, X, m, q),
                           SUPS, dom, r, xs, settings, region)

    eta0_s, c_s = -sups["minus_eta0"].sampled, sups["c_delta"].sampled
    eta0_v, c_v = -sups["minus_eta0"].verified, sups["c_delta"].verified
    margin = None
    if math.isfinite(eta0_v) and math.isfinite(c_v) and c_v < eta0_v:
        verdict, margin = Evidence.VERIFIED, eta0_v - c_v
    elif c_s >= eta0_s:
        # sampled c_delta <= true c_delta and sampled eta0 >= true eta0: the condition is false
        verdict = Evidence.FALSIFIED
    else:
        verdict = Evidence.SAMPLED
    coarse = sups["L_V"].verified * sups["eps_delta"].verified / r**2 * (1 + 1e-12)  # (its three roundings, upward)
    fit = d_fit(cl, D, xs) if D is not None else None
    return Margins(sups, N, settings.beta, m, verdict, margin, coarse if math.isfinite(coarse) else None, fit, desc, r,
                   [dom.lo.tolist(), dom.hi.tolist()], perf_counter() - t0, xis.numpy(), w.numpy(), record)


def d_fit(cl: ClosedLoop, D: nn.Module, xs: torch.Tensor) -> DFit:
    """|D(x, u) - Vdot(x)| on the sampled states (Vdot = grad V . f, or the Euler difference)."""
    D64 = float64_copy(D)
    u = cl.u64(xs)
    f = cl.f64(xs)
    if cl.time == "continuous":
        vdot = (cl.V_and_grad64(xs)[1] * f).sum(-1)
    else:
        vdot = (cl.V64(xs + cl.dt * f) - cl.V64(xs)) / cl.dt
    with torch.no_grad():
        err = (D64(xs, u) - vdot).abs()
    i = int(err.argmax())
    return DFit(float(err.max()), float(err.mean()), float(err.pow(2).mean().sqrt() / (vdot.pow(2).mean().sqrt() + 1e-300)),
                int(xs.shape[0]), xs[i].tolist())
