"""The saturation split of the shell proof: f_cl = f_u + G (sat(v) - v), for pi = clamp(affine).

When pi's graph is ``clamp(v(x), a, b)`` with v(x) = A x + b_v affine (float A, b_v exactly) and the
plant clamps again to [c, d], the applied input is sat(v) = clamp(v, lo, hi) with lo = max(a, c),
hi = min(b, d) (two nested clamps with overlapping ranges are one clamp). Then, exactly,

    f_cl(x) = f(x, sat(v(x))) = f_u(x) + G(x) d(x),    f_u(x) = f(x, v(x)),    d = sat(v) - v,

with G(x) = int_0^1 df/du (x, v + t d) dt, enclosed by the interval Jacobian of f in u over the
state box X and the hull of v's range and sat(v)'s range (mean-value theorem in u, x fixed). f_u is
smooth (no kink anywhere), so the shell bound's first- and second-order models apply on every box;
d is 0 wherever the input does not saturate and otherwise bounded by v's range:
d in [min(0, hi - v_hi), max(0, lo - v_lo)] (d is non-increasing in v).

v's range over a z-box Z counts only the shell's states, |z|^2 <= r1, by weak duality:
for any lambda > 0, max_{z in Z, |z|^2 <= r1} a.z <= lambda r1 + sum_i max_{z_i in Z_i} (a_i z_i - lambda z_i^2),
each one-dimensional term a concave parabola bounded in closed form (:func:`certify.search.shell.parabola_sup`);
the box's own range a.Z is kept when it is smaller. This removes the spurious saturation of boxes whose
corners leave the ellipsoid, and is valid only for the states of the shell (all the proof needs).
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import torch
from torch import nn

from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import DTYPE, Interval
from certify.bounds.jets import Jet
from certify.bounds.quadratic import affine_nodes
from certify.search.shell.kernels import parabola_sup


class AffinePolicy(nn.Module):
    """v(x) = x A^T + b (float64 constants): pi with its output clamp removed."""

    def __init__(self, A: torch.Tensor, b: torch.Tensor):
        super().__init__()
        self.register_buffer("A", A.to(DTYPE).clone())
        self.register_buffer("b", b.to(DTYPE).clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.A.T + self.b


def _exact_float(a: np.ndarray) -> np.ndarray | None:
    """The float64 array of rationals a, or None when some entry is not a float64 exactly."""
    f = np.vectorize(float, otypes=[np.float64])(a)
    ok = all(Fraction(float(x)) == Fraction(y) for x, y in zip(f.reshape(-1), a.reshape(-1)))
    return f if ok else None


class SaturationSplit:
    """The pieces of the split for one closed loop (module docstring); :func:`saturation_split`
    builds it or says why not."""

    def __init__(self, cl: ClosedLoop, A: np.ndarray, b: np.ndarray, lo: torch.Tensor, hi: torch.Tensor):
        self.cl = cl
        self.A = torch.as_tensor(A, dtype=DTYPE)
        self.b = torch.as_tensor(b, dtype=DTYPE)
        self.lo, self.hi = lo, hi
        inf = torch.full_like(lo, math.inf)
        #: the loop with the clamp of pi and the plant's input bounds removed: f_u(x) = f(x, v(x))
        self.cl_u = ClosedLoop(cl.system, cl.V_module, AffinePolicy(self.A, self.b), cl.xi, time=cl.time, dt=cl.dt,
                               box=cl.box, u_bounds=(-inf, inf))

    def v_range(self, AW: Interval, Z: Interval, r1: float) -> Interval:
        """An enclosure of v(W z) = (A W) z + b over z in Z with |z|^2 <= r1 (module docstring)."""
        box = (AW * Z.unsqueeze(-2)).sum(-1) + self.b  # (B, n_u)
        lo, hi = box.lo, box.hi
        a_abs = torch.maximum(AW.lo.abs(), AW.hi.abs())  # (n_u, n)
        norm = torch.sqrt((a_abs * a_abs).sum(-1))
        for mult in (0.5, 1.0, 2.0):
            lam = (mult * norm / (2 * math.sqrt(r1)) + 1e-300).to(DTYPE)  # lambda* = |a| / (2 sqrt(r1)) for a ball
            up_ = dual_sup(AW.lo, AW.hi, Z, r1, lam)  # >= sup a . z
            down_ = dual_sup(-AW.hi, -AW.lo, Z, r1, lam)  # >= sup -a . z
            hi = torch.minimum(hi, (up_ + self.b).hi)
            lo = torch.maximum(lo, (Interval.point(self.b) - down_).lo)
        lo = torch.minimum(lo, hi)  # (a box that misses the ball: any value is sound)
        return Interval(lo, hi)

    def correction(self, X: Interval, V: Interval) -> tuple[Interval, Interval]:
        """(G d, d) per box: d = sat(v) - v over v in V, and G d with G = df/du over X and the hull
        of V and sat(V) (module docstring); both (B, n) and (B, n_u) intervals."""
        lo, hi = self.lo, self.hi
        d_lo = torch.minimum(torch.zeros_like(V.hi), (Interval.point(hi) - Interval.point(V.hi)).lo)
        d_hi = torch.maximum(torch.zeros_like(V.lo), (Interval.point(lo) - Interval.point(V.lo)).hi)
        d = Interval(d_lo, d_hi)
        sat = V.clamp(lo, hi)
        U = Interval(torch.minimum(V.lo, sat.lo), torch.maximum(V.hi, sat.hi))
        G = self.cl.system.f(X, Jet.seed(U, 1), self.cl.xi).grad  # (B, n, n_u)
        # (a component whose d is exactly 0 contributes exactly 0, even where G is not finite)
        zero = (d.lo == 0) & (d.hi == 0)
        Gd = (Interval(torch.where(zero.unsqueeze(-2), 0.0, G.lo), torch.where(zero.unsqueeze(-2), 0.0, G.hi))
              * d.unsqueeze(-2)).sum(-1)
        return Gd, d


def dual_sup(a_lo: torch.Tensor, a_hi: torch.Tensor, Z: Interval, r1: float, lam: torch.Tensor) -> Interval:
    """A point interval >= sup of a . z over a in [a_lo, a_hi] (k, n), z in Z (B, n), |z|^2 <= r1, per
    row k: lambda_k r1 + sum_i sup_{z_i in Z_i} (a_ki z_i - lambda_k z_i^2) (weak duality, lambda > 0),
    each term a concave parabola -lambda t^2 + 2 t (a / 2), bounded by parabola_sup; (B, k)."""
    B, n = Z.shape
    k = a_lo.shape[0]
    shape = (B, k, n)
    s = parabola_sup((-lam).unsqueeze(-1).expand(shape), Z.lo.unsqueeze(-2).expand(shape), Z.hi.unsqueeze(-2).expand(shape),
                     (0.5 * a_lo).expand(shape), (0.5 * a_hi).expand(shape))
    tot = Interval(s, s).sum(-1) + Interval.point((Interval.point(lam) * r1).hi)
    return Interval(tot.hi, tot.hi)


def saturation_split(cl: ClosedLoop) -> SaturationSplit | None:
    """The split for a continuous-time loop whose pi is clamp(affine, a, b) with float constants
    (the LQR policies); None otherwise (the shell bound then uses f_cl alone)."""
    if cl.time != "continuous":
        return None
    gm = cl.pi.gm
    nodes = list(gm.graph.nodes)
    out = [nd for nd in nodes if nd.op == "output"]
    if len(out) != 1 or not isinstance(out[0].args[0], torch.fx.Node):
        return None
    last = out[0].args[0]
    if last.op != "call_function" or last.target not in (torch.clamp, torch.clip) or len(last.args) != 3 or last.kwargs:
        return None
    src, a_node, b_node = last.args
    if not all(isinstance(t, torch.fx.Node) and t.op == "get_attr" for t in (a_node, b_node)):
        return None
    aff = affine_nodes(gm, cl.n_x)
    if not isinstance(src, torch.fx.Node) or src.name not in aff:
        return None
    An, bn = aff[src.name]
    A, b = _exact_float(An), _exact_float(bn)
    if A is None or b is None or A.shape[0] != cl.system.n_u:
        return None

    def fetch(node):
        t = gm
        for part in node.target.split("."):
            t = getattr(t, part)
        return torch.as_tensor(t).to(DTYPE).reshape(-1)

    pa, pb = fetch(a_node), fetch(b_node)
    lo, hi = torch.maximum(pa, cl.u_low), torch.minimum(pb, cl.u_high)
    if pa.numel() != A.shape[0] or not bool((pa <= pb).all() and (lo <= hi).all()):
        return None
    return SaturationSplit(cl, A, b, lo, hi)
