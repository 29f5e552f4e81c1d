"""Proposition 2 margins of the closed loop u = sat(pi(x)) for a new task xi_new.

Mean dynamics: fbar(x, u) = sum_k w_k f(x, u; xi_k), a fixed quadrature of f over p(Xi) (uniform
on the training box): tensor-product Gauss-Legendre with ``nodes`` points per parameter (default),
or the plain average over ``samples`` seeded uniform draws. This finite average *is* what "mean
dynamics" means in a certificate (it is exact for f polynomial in xi of degree < 2 nodes).
delta_new(x) = f(x, u; xi_new) - fbar(x, u). On the region Omega = domain minus the ball |x| < r:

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
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from certify.certificate import Evidence
from certify.closedloop import ClosedLoop, float64_copy
from certify.intervals import DTYPE, Interval, IntervalError, as_box
from certify.jets import Jet, NotSmooth, mean_value
from systems import System


@dataclass(frozen=True)
class MarginSettings:
    """Quadrature of fbar, the excluded ball, sampling and bounding effort."""

    quadrature: str = "gauss"  # "gauss" | "samples"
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
        u = self.cl.u(x)
        fbar = None
        for xi_k, w_k in zip(self.xis, self.w):
            term = self.system.f(x, u, xi_k) * Interval.point(w_k)
            fbar = term if fbar is None else fbar + term
        return fbar, self.system.f(x, u, self.xi_new) - fbar

    def bounds(self, X: Interval, method: str) -> dict[str, Interval]:
        """Enclosures over each box; the ratios ``*_ratio`` divide by |x|^2 (X must avoid 0)."""
        if method == "mean_value":
            try:
                return self._mean_value(X)
            except NotSmooth:
                pass
        Vj = self.V(Jet.seed(X, 1))
        fbar, delta = self._f_parts(X)
        vdot, q = (Vj.grad * fbar).sum(-1), (Vj.grad * delta).sum(-1)
        nsq = (X * X).sum(-1)
        return {"vdot_nominal": vdot, "q_delta": q, "vdot_ratio": vdot / nsq, "q_ratio": q / nsq,
                "grad_norm": _norm(Vj.grad), "delta_norm": _norm(delta)}

    def _mean_value(self, X: Interval) -> dict[str, Interval]:
        # the ratios get their own centred form: h = q / |x|^2 is homogeneous of degree 0 for
        # quadratic-like q, and dividing two separate enclosures would lose O(width / |x|)
        V2 = self.V(Jet.seed(X, 2))
        xj = Jet.seed(X, 1)
        fbar_j, delta_j = self._f_parts(xj)
        G = Jet(V2.grad, V2.hess)
        c = X.mid
        C = Interval.point(c)
        Vc = self.V(Jet.seed(C, 1))
        fbar_c, delta_c = self._f_parts(C)
        nsq_j, nsq_c = (xj * xj).sum(-1), (C * C).sum(-1)
        out = {}
        for name, Fj, Fc in (("vdot", fbar_j, fbar_c), ("q", delta_j, delta_c)):
            qj, qc = (G * Fj).sum(-1), (Vc.grad * Fc).sum(-1)
            key = "vdot_nominal" if name == "vdot" else "q_delta"
            out[key] = mean_value(qj, qc, X, c)
            ratio = mean_value(qj / nsq_j, qc / nsq_c, X, c)
            out[f"{name}_ratio"] = ratio.intersect(out[key] / nsq_j.val)
        grad = mean_value(G, Vc.grad, X, c)
        delta = mean_value(delta_j, delta_c, X, c)
        out["grad_norm"], out["delta_norm"] = _norm(grad), _norm(delta)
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


def _region_samples(domain: Interval, r: float, n: int, gen: torch.Generator) -> torch.Tensor:
    lo, hi = domain.lo.reshape(-1), domain.hi.reshape(-1)
    x = lo + (hi - lo) * torch.rand(4 * n, lo.numel(), generator=gen, dtype=DTYPE)
    return x[x.norm(dim=-1) >= r][:n]


def sup_over_region(
    point_fn: Callable[[torch.Tensor], torch.Tensor],
    box_fn: Callable[[Interval], Interval],
    domain: Interval,
    r: float,
    x_samples: torch.Tensor,
    settings: MarginSettings,
) -> Sup:
    """Sampled max and a verified upper bound of h over {x in domain : |x| >= r}.

    Boxes entirely inside the ball are dropped; every other box keeps an upper bound (inf when a
    box holds 0 or its enclosure fails), and the worst boxes are split until the bound is within
    tolerance of the sampled value or the budget ends. The bound is the max over all kept boxes,
    which cover Omega, so it is sound at any stopping point.
    """
    t0 = perf_counter()
    with torch.no_grad():
        hs = point_fn(x_samples)
    i = int(torch.nan_to_num(hs, nan=-math.inf).argmax())
    best, best_x = float(hs[i]), x_samples[i]
    lo_all, hi_all = domain.lo.reshape(1, -1).clone(), domain.hi.reshape(1, -1).clone()
    scale = (hi_all - lo_all)[0]
    ub_all = torch.full((1,), math.inf, dtype=DTYPE)
    fresh = torch.ones(1, dtype=torch.bool)  # boxes whose bound is not computed yet
    n_boxes = 0
    while True:
        idx = torch.where(fresh)[0]
        for s in range(0, idx.numel(), settings.batch_size):
            j = idx[s : s + settings.batch_size]
            ub_all[j] = _box_upper(box_fn, lo_all[j], hi_all[j])
            n_boxes += j.numel()
        fresh[:] = False
        far = torch.maximum(lo_all.abs(), hi_all.abs()).norm(dim=-1)
        keep = ~(far < r)  # boxes wholly inside the open ball are outside Omega
        lo_all, hi_all, ub_all, fresh = lo_all[keep], hi_all[keep], ub_all[keep], fresh[keep]
        bound = float(ub_all.max()) if ub_all.numel() else -math.inf
        if bound - best <= settings.rel_tol * abs(best) + settings.abs_tol:
            break
        if n_boxes >= settings.max_boxes or perf_counter() - t0 > settings.time_limit:
            break
        # split the worst boxes along their widest side (relative to the domain)
        k = min(settings.batch_size // 2 or 1, ub_all.numel())
        worst = torch.topk(torch.nan_to_num(ub_all, nan=math.inf), k).indices
        lo, hi = lo_all[worst], hi_all[worst]
        d = ((hi - lo) / scale).argmax(-1, keepdim=True)
        m = 0.5 * (lo.gather(-1, d) + hi.gather(-1, d))
        left_hi, right_lo = hi.scatter(-1, d, m), lo.scatter(-1, d, m)
        rest = torch.ones(ub_all.numel(), dtype=torch.bool)
        rest[worst] = False
        lo_all = torch.cat([lo_all[rest], lo, right_lo])
        hi_all = torch.cat([hi_all[rest], left_hi, hi])
        ub_all = torch.cat([ub_all[rest], torch.full((2 * k,), math.inf, dtype=DTYPE)])
        fresh = torch.cat([fresh[rest], torch.ones(2 * k, dtype=torch.bool)])
        # centres of the new boxes improve the sampled value
        cen = 0.5 * (torch.cat([lo, right_lo]) + torch.cat([left_hi, hi]))
        cen = cen[cen.norm(dim=-1) >= r]
        if cen.shape[0]:
            with torch.no_grad():
                hc = point_fn(cen)
            jc = int(torch.nan_to_num(hc, nan=-math.inf).argmax())
            if float(hc[jc]) > best:
                best, best_x = float(hc[jc]), cen[jc]
    return Sup(best, best_x.tolist(), bound, int(x_samples.shape[0]), n_boxes, perf_counter() - t0)


def _box_upper(box_fn, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """Upper bounds per box; inf where the box holds 0 (|x|^2 has no positive lower bound)."""
    out = torch.full((lo.shape[0],), math.inf, dtype=DTYPE)
    holds0 = ((lo <= 0) & (hi >= 0)).all(-1)
    ok = ~holds0
    if bool(ok.any()):
        try:
            v = box_fn(Interval(lo[ok], hi[ok])).hi
            out[ok] = torch.where(torch.isnan(v), math.inf, v)
        except IntervalError:
            pass
    return out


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

    @property
    def eta0(self) -> tuple[float, float]:
        """(sampled, verified) eta0: an upper bound of the infimum from samples, a sound lower bound."""
        s = self.sups["minus_eta0"]
        return -s.sampled, -s.verified

    @property
    def holds(self) -> bool | None:
        """The verdict c_delta < eta0: True, False (refuted by samples) or None."""
        return {Evidence.VERIFIED: True, Evidence.SAMPLED: True, Evidence.FALSIFIED: False}.get(self.verdict)


def proposition2(cl: ClosedLoop, D: nn.Module | None = None, settings: MarginSettings = MarginSettings()) -> Margins:
    """eta0, c_delta, L_V, eps_delta and the verdict c_delta < eta0 for the task of ``cl`` about
    its box (module docstring); D's fit error in the loop's time setting when D is given."""
    t0 = perf_counter()
    system = cl.system
    lo, hi = cl.box.lo, cl.box.hi
    dom = as_box(settings.domain_scale * lo.to(DTYPE), settings.domain_scale * hi.to(DTYPE))
    half = 0.5 * (dom.hi - dom.lo)
    r = settings.ball_fraction * float(half.min())
    xis, w, desc = mean_nodes(system, settings)
    terms = Terms(cl, xis, w)
    gen = torch.Generator().manual_seed(settings.seed)
    xs = _region_samples(dom, r, settings.n_samples, gen)
    N = int(xs.shape[0])
    m = settings.method

    specs = {
        # sup of Vdot_nominal / |x|^2 = -eta0
        "minus_eta0": (lambda x: terms.evaluate(x)["vdot_nominal"] / x.norm(dim=-1) ** 2,
                       lambda X: terms.bounds(X, m)["vdot_ratio"]),
        "c_delta": (lambda x: terms.evaluate(x)["q_delta"].abs() / x.norm(dim=-1) ** 2,
                    lambda X: terms.bounds(X, m)["q_ratio"].abs()),
        "L_V": (lambda x: terms.evaluate(x)["grad_norm"], lambda X: terms.bounds(X, m)["grad_norm"]),
        "eps_delta": (lambda x: terms.evaluate(x)["delta_norm"], lambda X: terms.bounds(X, m)["delta_norm"]),
    }
    sups = {k: sup_over_region(p, b, dom, r, xs, settings) for k, (p, b) in specs.items()}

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
    coarse = sups["L_V"].verified * sups["eps_delta"].verified / r**2
    fit = d_fit(cl, D, xs) if D is not None else None
    return Margins(sups, N, settings.beta, m, verdict, margin, coarse if math.isfinite(coarse) else None, fit, desc, r,
                   [dom.lo.tolist(), dom.hi.tolist()], perf_counter() - t0)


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
