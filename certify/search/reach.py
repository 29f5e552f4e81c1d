"""Reach, then Lyapunov: boxes of states whose reach set lands in a certified invariant set.

A certificate proves an invariant set T inside the region of attraction (the level set
S = {x in box : V(x) <= rho}, or at rho = rho0 the proven ellipsoid {x^T P x <= c} of the core or
the LMI, clipped to the box). This module adds boxes B of states outside T for which a sound
enclosure of the reach set after some k <= N steps lies inside T: every trajectory from B enters
T, stays there and converges with it. The claim is "verified" box by box; nothing is sampled.

**The enclosure** (first-order zonotopes, Lohner-style, vectorised over boxes). The set after k
steps is kept as Z_k = {c + G e + d : |e|_inf <= 1, |d| <= r} with a centre c (n,), generators
G (n, n) and an elementwise error radius r (n,). One step of a map F with F(x) in the interval
F(c) + J (x - c), J an interval enclosure of DF over the box hull H of Z_k (first-order jets,
sound across the saturation's kinks as the mean-value rule is), gives, with J = J_m +- J_r,

    F(Z_k) subset F(c) + J_m G e + [ +- (J_r (|G| 1) + |J| r) ],

so G' = J_m G (its float rounding moved into r') and the rest into r'; every operation is
outward-rounded interval arithmetic (:mod:`certify.bounds.intervals`).

- discrete time: F is the loop's own transition x + dt f_cl(x), exactly;
- continuous time, step h: the flow phi_h(x0) = x0 + h f(x0) + int_0^h (f(x(s)) - f(x0)) ds.
  An a-priori enclosure Y of x([0, h]) (Picard: H + [0, h] f(Y) inside Y proves it) bounds the
  integral by (h^2 / 2) Df(Y) f(Y) (f(x(s)) - f(x0) in Df(Y) (x(s) - x0), x(s) - x0 in s f(Y)),
  so phi_h(Z) subset E(Z) + (h^2 / 2) Df(Y) f(Y) with the Euler map E(x) = x + h f(x) enclosed as
  above.

A box is proven when the hull of some Z_k (k = 1..N) lies inside the state box and the target's
bound there (V's mean-value bound, or x^T P x's) is below its level, and (``stay_in_box``, the
default) every hull before it lies inside the state box too: the trajectories never leave the box. A box whose enclosure fails
(no Picard enclosure, the hull leaves the box's neighbourhood) is bisected along its widest side
(relative to the state box) while the budget lasts. Boxes that lie inside T already are not
counted as reach boxes.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch

from certify.certificate import Evidence
from certify.search import progress as meter
from certify.bounds.network import bounds as module_bounds
from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import DTYPE, Interval, up
from certify.bounds.jets import Jet

Progress = Callable[[str], None]


@dataclass(frozen=True)
class ReachSettings:
    """Budget and integrator of the reach step (``certify.run --reach SECONDS``)."""

    #: time horizon in seconds (steps N = horizon / h, or horizon / dt in discrete time)
    horizon: float = 3.0
    #: integration step of the continuous-time enclosure, seconds
    h: float = 0.005
    #: initial boxes per side of the state box's first grid
    grid: int = 8
    #: bisection depth below the first grid
    max_depth: int = 6
    #: boxes tried in all (the budget)
    max_boxes: int = 20000
    #: wall-clock budget in seconds (0: none)
    time_limit: float = 120.0
    #: boxes integrated together
    batch: int = 512
    #: require the enclosure inside the state box at every step (the plant model is trusted on the box
    #: only, and the region then compares with the simulated region, which counts a trajectory that
    #: leaves the box as failing); False: only at the step that enters T
    stay_in_box: bool = True

    def __post_init__(self) -> None:
        if not (self.horizon > 0 and self.h > 0):
            raise ValueError("reach horizon and step must be > 0")
        if self.grid < 1 or self.max_depth < 0 or self.max_boxes < 1 or self.batch < 1:
            raise ValueError("reach grid, batch and max_boxes must be >= 1, max_depth >= 0")
        if self.time_limit < 0:
            raise ValueError("reach time_limit must be >= 0")


@dataclass
class Target:
    """The invariant set T the reach boxes must enter: ``kind`` "V" (V <= level on the box) or
    "ellipsoid" (x^T P x <= level on the box); both intersected with the state box."""

    kind: str
    level: float
    P: np.ndarray | None = None
    description: str = ""

    def upper(self, cl: ClosedLoop, X: Interval) -> torch.Tensor:
        """Sound upper bounds (B,) of the target's function over boxes X (B, n)."""
        if self.kind == "V":
            return module_bounds(cl.V, X).hi
        P = torch.as_tensor(self.P, dtype=DTYPE)
        return ((X @ P) * X).sum(-1).hi


@dataclass
class ReachResult:
    status: Evidence  # verified | falsified | undecided (a string is read as its Evidence)
    reason: str
    target: str
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 0)))  # (K, 2, n): lo, hi
    steps: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # step that entered T
    tried: int = 0
    undecided: int = 0
    horizon: float = 0.0
    h: float = 0.0
    wall_time: float = 0.0
    #: the target's kind ("V" or "ellipsoid"), level and matrix (ellipsoid), for the checker
    kind: str = ""
    level: float = 0.0
    P: np.ndarray | None = None
    stay_in_box: bool = True
    #: the integration steps allowed (the horizon's)
    max_steps: int = 0

    def contains(self, x: torch.Tensor) -> torch.Tensor:
        """Whether each state (N, n) lies in a proven reach box."""
        if len(self.boxes) == 0:
            return torch.zeros(x.shape[0], dtype=torch.bool)
        b = torch.as_tensor(self.boxes, dtype=DTYPE)
        x = x.to(DTYPE)[:, None, :]
        return ((x >= b[None, :, 0]) & (x <= b[None, :, 1])).all(-1).any(-1)

    def to_dict(self) -> dict:
        return {"status": self.status, "reason": self.reason, "target": self.target, "proven_boxes": int(len(self.boxes)),
                "tried": self.tried, "undecided": self.undecided, "horizon": self.horizon, "h": self.h,
                "wall_time": self.wall_time, "kind": self.kind, "level": self.level,
                "P": None if self.P is None else np.asarray(self.P).tolist(), "stay_in_box": self.stay_in_box,
                "max_steps": self.max_steps}

    def __post_init__(self) -> None:
        self.status = Evidence(self.status)



def _outward(c: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.nextafter(c - s, torch.full_like(c, -torch.inf))
    hi = torch.nextafter(c + s, torch.full_like(c, torch.inf))
    return lo, hi


def _recentre(T: Interval) -> tuple[torch.Tensor, torch.Tensor]:
    """A centre and a radius with T inside c +- r."""
    c = T.mid
    return c, up(torch.maximum(T.hi - c, c - T.lo))


def _linear_step(c: torch.Tensor, G: torch.Tensor, r: torch.Tensor, J: Interval, Fc: Interval,
                 extra: Interval | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One zonotope step: F(Z) subset F(c) + J_m G e +- (J_r |G| 1 + |J| r) (+ extra)."""
    Jm = J.mid
    Jr = up(torch.maximum(J.hi - Jm, Jm - J.lo))
    prod = (Interval.point(Jm)[..., :, :, None] * Interval.point(G)[..., None, :, :]).sum(-2)  # (B, n, n)
    G2 = prod.mid
    g_err = up(torch.maximum(prod.hi - G2, G2 - prod.lo))
    absG1 = Interval.point(G.abs()).sum(-1).hi
    Jabs = torch.maximum(J.hi.abs(), J.lo.abs())
    rest = (Interval.point(Jr) * Interval.point(absG1)[..., None, :]).sum(-1) \
        + (Interval.point(Jabs) * Interval.point(r)[..., None, :]).sum(-1) \
        + Interval.point(g_err).sum(-1)
    q = up(rest.hi)
    T = Fc + Interval(-q, q)
    if extra is not None:
        T = T + extra
    c2, r2 = _recentre(T)
    return c2, G2, r2


def _picard(cl: ClosedLoop, H: Interval, h: float) -> tuple[Interval, torch.Tensor]:
    """An enclosure Y of x([0, h]) for x(0) in H, and which boxes it was proven for.

    Y is proven for a box when H + [0, h] f(Y) lies in Y (Picard's operator maps Y into itself,
    so the solution exists on [0, h] and stays in Y); a proven box keeps its Y.
    """
    hI = Interval(torch.zeros((), dtype=DTYPE), torch.tensor(h, dtype=DTYPE))
    ok = torch.zeros(H.shape[0], dtype=torch.bool)
    try:
        Y = H + hI * cl.f(H)
    except ArithmeticError:
        return H, ok
    for _ in range(4):
        c, rad = _recentre(Y)
        rad = up(rad * 1.25 + 1e-12 * (1.0 + c.abs()))
        cand = Interval(*_outward(c, rad))
        keep = ok[:, None]
        Y = Interval(torch.where(keep, Y.lo, cand.lo), torch.where(keep, Y.hi, cand.hi))
        try:
            nxt = H + hI * cl.f(Y)
        except ArithmeticError:
            return Y, ok
        fits = ((nxt.lo >= Y.lo) & (nxt.hi <= Y.hi) & torch.isfinite(nxt.lo) & torch.isfinite(nxt.hi)).all(-1)
        ok = ok | fits
        if bool(ok.all()):
            break
        grown = Interval.hull(Y, nxt)
        keep = ok[:, None]
        Y = Interval(torch.where(keep, Y.lo, grown.lo), torch.where(keep, Y.hi, grown.hi))
    return Y, ok


def _jac(cl: ClosedLoop, X: Interval) -> Interval:
    return cl.f(Jet.seed(X, 1)).grad


def _step(cl: ClosedLoop, c, G, r, h: float):
    """One step of the loop's map on zonotopes; returns (c, G, r, ok)."""
    H = hull(c, G, r)
    C = Interval.point(c)
    n = c.shape[-1]
    eye = torch.eye(n, dtype=DTYPE)
    if cl.time == "discrete":
        dt = cl.dt
        J = Interval.point(eye) + dt * _jac(cl, H)
        Fc = C + dt * cl.f(C)
        c2, G2, r2 = _linear_step(c, G, r, J, Fc)
        return c2, G2, r2, torch.isfinite(r2).all(-1)
    hP = Interval.point(torch.tensor(h, dtype=DTYPE))
    Y, ok = _picard(cl, H, h)
    R = (hP * hP * 0.5) * (_jac(cl, Y) * cl.f(Y)[..., None, :]).sum(-1)
    J = Interval.point(eye) + hP * _jac(cl, H)
    Fc = C + hP * cl.f(C)
    c2, G2, r2 = _linear_step(c, G, r, J, Fc, R)
    return c2, G2, r2, ok & torch.isfinite(r2).all(-1)


def _zonotope(lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The boxes [lo, hi] as zonotopes: centre c, generators diag(radius), error radius 0."""
    c, rad = _recentre(Interval(lo, hi))
    return c, torch.diag_embed(rad), torch.zeros_like(c)


def hull(c: torch.Tensor, G: torch.Tensor, r: torch.Tensor) -> Interval:
    """The box c +- (|G| 1 + r) around a zonotope, rounded outward."""
    return Interval(*_outward(c, up((Interval.point(G.abs()).sum(-1) + Interval.point(r)).hi)))


def enclosures(cl: ClosedLoop, lo: torch.Tensor, hi: torch.Tensor, steps: int, h: float):
    """For boxes [lo, hi] (B, n): yields (k, H_k, ok_k), k = 1..steps, H_k a box around the states
    reached after k steps (time k h; the loop's own steps in discrete time) from every state of the
    box, valid where ok_k (and ok_j for j < k) holds."""
    c, G, r = _zonotope(lo, hi)
    ok = torch.ones(lo.shape[0], dtype=torch.bool)
    for k in range(1, steps + 1):
        c, G, r, ok_k = _step(cl, c, G, r, h)
        ok = ok & ok_k
        yield k, hull(c, G, r), ok


def integrate(cl: ClosedLoop, lo: torch.Tensor, hi: torch.Tensor, target: Target, steps: int, h: float,
              deadline: float | None = None, stay_in_box: bool = True) -> torch.Tensor:
    """For boxes [lo, hi] (B, n): the first step k in 1..steps at which the enclosure lies in the
    state box and in the target (-1 where none does). Boxes whose enclosure fails stop early, and
    with ``stay_in_box`` so do boxes whose enclosure leaves the state box at any step."""
    c, G, r = _zonotope(lo, hi)
    B = lo.shape[0]
    hit = torch.full((B,), -1, dtype=torch.int64)
    alive = torch.ones(B, dtype=torch.bool)
    box_lo, box_hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    width = box_hi - box_lo
    for k in range(1, steps + 1):
        idx = torch.nonzero(alive).reshape(-1)
        if idx.numel() == 0 or (deadline is not None and _time.perf_counter() > deadline):
            break
        c2, G2, r2, ok = _step(cl, c[idx], G[idx], r[idx], h)
        c[idx], G[idx], r[idx] = c2, G2, r2
        H = hull(c2, G2, r2)
        blown = ~ok | ((H.hi - H.lo) > 2.0 * width).any(-1)
        inside = ((H.lo >= box_lo) & (H.hi <= box_hi)).all(-1) & ~blown
        if stay_in_box:
            blown = blown | ~inside
        done = torch.zeros_like(inside)
        if bool(inside.any()):
            sel = torch.nonzero(inside).reshape(-1)
            done[sel] = target.upper(cl, H[sel]) < target.level
        hit[idx[done]] = k
        alive[idx[done | blown]] = False
    return hit


def target_of(res: Any) -> Target | None:
    """The invariant set a region-of-attraction result proves (None when it proves none)."""
    if res.status != Evidence.VERIFIED or res.rho is None:
        return None
    if res.rho0 is not None and res.rho > res.rho0:
        return Target("V", float(res.rho), description=f"S = {{x in box : V(x) <= {res.rho:.6g}}}")
    loc = res.inner_ellipsoid
    if loc is None or loc.P is None or loc.status != Evidence.VERIFIED:
        return None
    return Target("ellipsoid", float(loc.c), np.asarray(loc.P, dtype=np.float64),
                  f"{{x in box : x^T P x <= {loc.c:.6g}}}")


def reach_boxes(cl: ClosedLoop, target: Target, settings: ReachSettings = ReachSettings(),
                progress: Progress = lambda _m: None) -> ReachResult:
    """Boxes of the state box whose trajectories enter ``target`` within the horizon (module doc)."""
    t0 = _time.perf_counter()
    deadline = t0 + settings.time_limit if settings.time_limit else None
    h = cl.dt if cl.time == "discrete" else settings.h
    steps = max(1, int(round(settings.horizon / h)))
    box = cl.box
    lo0, hi0 = box.lo.reshape(-1), box.hi.reshape(-1)
    n = lo0.numel()
    g = max(1, min(settings.grid, int((settings.max_boxes / 4) ** (1.0 / n))))
    idx = torch.stack(torch.meshgrid(*[torch.arange(g) for _ in range(n)], indexing="ij"), -1).reshape(-1, n)
    w = (hi0 - lo0) / g
    queue_lo = lo0 + idx.to(DTYPE) * w
    queue_hi = torch.where(idx == g - 1, hi0, lo0 + (idx + 1).to(DTYPE) * w)
    depth = torch.zeros(queue_lo.shape[0], dtype=torch.int64)
    proven_lo, proven_hi, proven_k = [], [], []
    tried = undecided = 0
    while queue_lo.shape[0] and tried < settings.max_boxes:
        if deadline is not None and _time.perf_counter() > deadline:
            break
        m = meter.take(min(settings.batch, queue_lo.shape[0], settings.max_boxes - tried))  # (box budget: certify.search.progress)
        if m == 0:
            break
        blo, bhi, bd = queue_lo[:m], queue_hi[:m], depth[:m]
        queue_lo, queue_hi, depth = queue_lo[m:], queue_hi[m:], depth[m:]
        tried += m
        X = Interval(blo, bhi)
        already = target.upper(cl, X) < target.level
        todo = ~already
        k = torch.full((m,), -1, dtype=torch.int64)
        if bool(todo.any()):
            sel = torch.nonzero(todo).reshape(-1)
            k[sel] = integrate(cl, blo[sel], bhi[sel], target, steps, h, deadline, settings.stay_in_box)
        ok = k > 0
        proven_lo.append(blo[ok])
        proven_hi.append(bhi[ok])
        proven_k.append(k[ok])
        fail = todo & ~ok
        split = fail & (bd < settings.max_depth)
        undecided += int((fail & ~split).sum())
        if bool(split.any()):
            slo, shi, sd = blo[split], bhi[split], bd[split]
            rel = (shi - slo) / (hi0 - lo0)
            dim = rel.argmax(-1)
            mid = 0.5 * (slo + shi).gather(-1, dim[:, None]).squeeze(-1)
            lo_b, hi_a = slo.clone(), shi.clone()
            hi_a[torch.arange(len(dim)), dim] = mid
            lo_b[torch.arange(len(dim)), dim] = mid
            queue_lo = torch.cat([queue_lo, slo, lo_b])
            queue_hi = torch.cat([queue_hi, hi_a, shi])
            depth = torch.cat([depth, sd + 1, sd + 1])
        progress(f"reach: {sum(len(p) for p in proven_lo)} boxes proven, {tried} tried, {queue_lo.shape[0]} queued")
    undecided += int(queue_lo.shape[0])
    P_lo = torch.cat(proven_lo) if proven_lo else torch.zeros(0, n, dtype=DTYPE)
    P_hi = torch.cat(proven_hi) if proven_hi else torch.zeros(0, n, dtype=DTYPE)
    boxes = torch.stack([P_lo, P_hi], 1).numpy()
    ks = torch.cat(proven_k).numpy() if proven_k else np.zeros(0, dtype=np.int64)
    wall = _time.perf_counter() - t0
    status = Evidence.VERIFIED if len(boxes) else Evidence.UNDECIDED
    reason = (f"{len(boxes)} boxes proven to enter {target.description} within {settings.horizon:g} s"
              f" ({undecided} undecided, {tried} tried)")
    return ReachResult(status, reason, target.description, boxes, ks, tried, undecided, settings.horizon, h, wall,
                       target.kind, target.level, target.P, settings.stay_in_box, steps)
