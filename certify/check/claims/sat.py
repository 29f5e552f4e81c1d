"""The checker's saturation split (the shell proof's leaf rule ``saturation``, :mod:`certify.check.claims.shell`),
written again from its argument in the checker's numpy arithmetic (:mod:`certify.kernels.arith`); no
search code is imported.

For a continuous-time loop whose pi is ``clamp(v(x), a, b)`` with v(x) = A_v x + b_v (the checkpoint's
LinearPolicy: A_v = -K, b_v = u_trim, float constants exactly) and the plant's input bounds [c, d],
the applied input is sat(v) = clamp(v, lo, hi), lo = max(a, c), hi = min(b, d) (lo <= hi required:
two nested clamps with overlapping ranges are one clamp). Then, exactly,

    f_cl(x) = f_u(x) + G(x) d(x),    f_u(x) = f(x, v(x)),    d = sat(v) - v,

G(x) = int_0^1 df/du (x, v + t d) dt (mean-value theorem in u with x fixed, per component of f):
enclosed by the interval Jacobian df/du over the state box X = (W Z) cap B and the hull U of v's
range V and sat(V). With v in V = [v_lo, v_hi], d = sat(v) - v is non-increasing in v, so
d in [min(0, hi - v_hi), max(0, lo - v_lo)]. v's range over the shell's states of a z-box Z
(|z|^2 <= r1, x = W z) is the box range (A_v W) Z + b_v intersected, per input and each direction
+-a (a the row of A_v W), with the weak-duality bound, for lambda > 0,

    sup_{z in Z, |z|^2 <= r1} a.z <= lambda r1 + sum_i sup_{z_i in Z_i} (a_i z_i - lambda z_i^2),

lambda = m |a| / (2 sqrt(r1)), m in {0.5, 1, 2} (any lambda > 0 is sound), each term a concave
parabola bounded in closed form (:func:`certify.check.claims.shell.parabola_sup`). As p = W^T S r_cl(W z)
and r_cl = r_u + G d (r_u = f_u - A x with the checker's A), the shell's models are built from f_u
(smooth: no clamp) and the interval K G d (K = W^T S) is added to their P; the rule holds on a box
when the resulting bound of Vdot + kappa V is < 0.
"""

from __future__ import annotations

import math

import numpy as np

from certify.kernels.arith import TINY, Iv, Jet


class UnclampedLoop:
    """The loop x' = f(x, v(x); xi) with pi's clamp and the plant's input bounds removed (f_u), on the
    checker's jets; ``pi.affine`` as for the checker's LinearPolicy (clipped by the second-order model)."""

    def __init__(self, loop, A: np.ndarray, b: np.ndarray):
        self.system, self.xi, self.time, self.dt, self.u_err = loop.system, loop.xi, "continuous", 0.0, None
        self.A, self.b = A, b

        def v(x: Jet, bounds=None) -> Jet:
            z = x.linear(A, b)
            if bounds is None:
                return z
            L, U = bounds
            return Jet(Iv(np.minimum(np.maximum(z.v.lo, L), U), np.maximum(np.minimum(z.v.hi, U), L)), z.g, z.h, z.order)

        v.affine = (A, b, False)
        self.pi = v

    def f(self, x: Jet, bounds=None) -> Jet:
        """f_u(x) = f(x, A_v x + b_v; xi)."""
        return self.system.f(x, self.pi(x, bounds), self.xi)


class SatSplit:
    """The split for one checker loop (module docstring); ``why`` says why it does not apply."""

    def __init__(self, loop):
        self.why = None
        clamp = getattr(loop.pi, "clamp_affine", None)
        if loop.time != "continuous":
            self.why = "the saturation rule holds in continuous time only"
            return
        if clamp is None or getattr(loop, "u_err", None) is not None:
            self.why = "the saturation rule needs pi = clamp(A x + b) (a LinearPolicy) in real arithmetic"
            return
        A, b, pa, pb = (np.asarray(t, dtype=np.float64) for t in clamp)
        self.A, self.b = A, b.reshape(-1)
        self.lo = np.maximum(pa.reshape(-1), loop.u_lo.reshape(-1))
        self.hi = np.minimum(pb.reshape(-1), loop.u_hi.reshape(-1))
        if not (np.all(pa <= pb) and np.all(self.lo <= self.hi)):
            self.why = "pi's limits and the plant's input bounds do not overlap"
            return
        self.loop_u = UnclampedLoop(loop, A, self.b)

    def v_range(self, AW: Iv, lo: np.ndarray, hi: np.ndarray, r1: float) -> Iv:
        """An enclosure of v(W z) = (A_v W) z + b_v over z in [lo, hi] with |z|^2 <= r1 (module docstring)."""
        Z = Iv(lo, hi)
        box = (AW[None, :, :] * Z[:, None, :]).sum(-1) + self.b  # (B, n_u)
        vlo, vhi = box.lo, box.hi
        a = AW.mag()
        norm = np.sqrt((a * a).sum(-1))  # (any lambda > 0 is sound: no rounding matters here)
        for mult in (0.5, 1.0, 2.0):
            lam = np.maximum(mult * norm / (2.0 * math.sqrt(r1)), 1e-300)
            up = dual_sup(AW.lo, AW.hi, lo, hi, r1, lam)  # >= sup a.z
            down = dual_sup(-AW.hi, -AW.lo, lo, hi, r1, lam)  # >= sup -a.z
            vhi = np.minimum(vhi, (Iv(up) + self.b).hi)
            vlo = np.maximum(vlo, (Iv(self.b) - Iv(down)).lo)
        return Iv(np.minimum(vlo, vhi), vhi)  # (a box that misses the ball: any value is sound)

    def correction(self, X: Iv, V: Iv) -> tuple[Iv, Iv]:
        """(G d, d) per box: d = sat(v) - v in [min(0, hi - v_hi), max(0, lo - v_lo)], G = df/du over X
        and the hull of V and sat(V) (module docstring); (B, n) and (B, n_u)."""
        lo, hi = self.lo, self.hi
        d = Iv(np.minimum(0.0, (Iv(hi) - Iv(V.hi)).lo), np.maximum(0.0, (Iv(lo) - Iv(V.lo)).hi))
        sat = V.clamp(lo, hi)
        U = Iv(np.minimum(V.lo, sat.lo), np.maximum(V.hi, sat.hi))
        G = self.loop_u.system.f(Jet(X), Jet.seed(U, 1), self.loop_u.xi).g  # (B, n, n_u): df/du
        zero = (d.lo == 0) & (d.hi == 0)  # (an exactly zero d contributes exactly 0, even where G is not finite)
        G = Iv(np.where(zero[:, None, :], 0.0, G.lo), np.where(zero[:, None, :], 0.0, G.hi))
        return (G * d[:, None, :]).sum(-1), d


def dual_sup(a_lo: np.ndarray, a_hi: np.ndarray, lo: np.ndarray, hi: np.ndarray, r1: float, lam: np.ndarray) -> np.ndarray:
    """An upper bound (rounded up) of sup a.z over a in [a_lo, a_hi] (k, n), z in [lo, hi] (B, n),
    |z|^2 <= r1, per row k: lambda_k r1 + sum_i sup_{z_i} (a_ki z_i - lambda_k z_i^2) (weak duality,
    lambda > 0; each term the parabola -lambda t^2 + 2 t (a / 2)); (B, k)."""

    B, n = lo.shape
    k = a_lo.shape[0]
    shape = (B, k, n)
    plo = np.nextafter(0.5 * a_lo, -np.inf)  # (a / 2 enclosed: the halving of a subnormal rounds)
    phi = np.nextafter(0.5 * a_hi, np.inf)
    s = parabola_sup(np.broadcast_to(-lam[:, None], shape), np.broadcast_to(lo[:, None, :], shape),
                     np.broadcast_to(hi[:, None, :], shape), np.broadcast_to(plo, shape), np.broadcast_to(phi, shape))
    return (Iv(s).sum(-1) + (Iv(lam) * r1).hi + TINY).hi

def parabola_sup(a: np.ndarray, lo: np.ndarray, hi: np.ndarray, plo: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """An upper bound (rounded up) of sup a t^2 + 2 t p over t in [lo, hi], p in [plo, phi].

    Linear in p: t >= 0 takes phi, t <= 0 takes plo. On an interval a fixed-p parabola peaks at an
    end point or, concave (a < 0) with its vertex -p / a possibly inside, at the vertex, value
    p^2 / (-a), which bounds it everywhere."""
    a = np.broadcast_to(a, lo.shape)
    out = np.full(lo.shape, -np.inf)
    concave = a < 0
    neg = Iv(np.where(concave, a, -1.0))
    for s, e, p in ((np.maximum(lo, 0.0), hi, phi), (lo, np.minimum(hi, 0.0), plo)):
        P = Iv(p)
        best = np.maximum(*((Iv(a) * Iv(t).sqr() + 2.0 * Iv(t) * P).hi for t in (s, e)))
        v = -P / neg
        inside = concave & (v.hi >= s) & (v.lo <= e)
        best = np.where(inside, np.maximum(best, (P.sqr() / -neg).hi), best)
        out = np.where(s <= e, np.maximum(out, best), out)
    return out
