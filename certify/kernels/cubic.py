"""The cubic curvature bound of the shell proof, verified in the checker's numpy arithmetic.

**The claim.** For the whitened closed loop (certify.search.shell: V = |z|^2 up to delta, the quadratic part
of Vdot + kappa V at most sum_i m_i z_i^2) let c(z) = sum_m z_m z^T C_m z be the cubic part that the
Hessian at 0 contributes to 2 z.p(z) = 2 z^T K r(W z): C_m = sum_k K_mk W^T H0_k W, H0_k the
Hessian of f_cl,k at x = 0 (C is given as an interval tensor that holds the exact one). Then

    z^T diag(m) z + c(z) <= z^T diag(d) z        for every |z| <= s1,

with d >= m. As z = s u (|u| = 1, 0 <= s <= s1) turns the left minus the right into
s^2 [sum_i (m_i - d_i) u_i^2 + s c(u)], affine in s and <= 0 at s = 0 (d >= m), it suffices that

    g(u) = sum_i (m_i - d_i) u_i^2 + s1 c(u) <= 0    on the unit sphere.

**The certificate** (an SOS decomposition, found by certify.search.cubic with an SDP; nothing of it is
trusted here): a float Gram matrix G over the monomials b(u) of degree <= 2 (1, u_i, u_i u_j with
i <= j), a float polynomial lambda(u) of degree <= 2 and a margin t > 0, so that the residual

    rho(u) = -g(u) - t - b(u)^T G b(u) - lambda(u) (1 - |u|^2)

has small coefficients. Every coefficient of rho is enclosed here: g's from the intervals of m, d
and C (outward rounded), the Gram and lambda sums by ``math.fsum`` (correctly rounded) widened by
one ulp. On the unit sphere lambda's term vanishes, |u^alpha| <= 1 and 2 <= |b(u)|^2 <= 3, so

    -g(u) = t + b^T G b + rho(u) >= t + min(2 l, 3 l) - sum_alpha |rho_alpha|,

l a lower bound of the smallest eigenvalue of G (eigvalsh of the exactly symmetric float matrix,
less a backward-error margin 1e3 N eps |G|_F, as in certify.search.shell). The claim holds when that
bound is > 0.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from certify.kernels.arith import Iv

#: the smallest eigenvalue's backward-error margin, in units of N eps |G|_F (as certify.search.shell's)
EIG_MARGIN = 1e3


@lru_cache(maxsize=8)
def tables(n: int) -> dict:
    """The monomial bookkeeping for n variables: ``basis`` (exponent tuples of degree <= 2, the
    Gram basis and lambda's), ``monos`` (degree <= 4, sorted index tuples), ``pair_mono`` (N, N)
    the monomial index of b_a b_b, ``lam_plus`` (N,) of b_q, ``lam_minus`` (N, n) of b_q u_i^2,
    ``sq`` (n,) the index of u_i^2, ``cubic`` (n, n, n) the index of u_m u_i u_j."""
    basis = [()] + [(i,) for i in range(n)] + [(i, j) for i in range(n) for j in range(i, n)]
    monos: dict[tuple, int] = {}

    def idx(t) -> int:
        t = tuple(sorted(t))
        if t not in monos:
            monos[t] = len(monos)
        return monos[t]

    N = len(basis)
    pair = np.array([[idx(basis[a] + basis[b]) for b in range(N)] for a in range(N)])
    plus = np.array([idx(b) for b in basis])
    minus = np.array([[idx(b + (i, i)) for i in range(n)] for b in basis])
    sq = np.array([idx((i, i)) for i in range(n)])
    cubic = np.array([[[idx((a, b, c)) for c in range(n)] for b in range(n)] for a in range(n)])
    return {"basis": basis, "n_monos": len(monos), "pair_mono": pair, "lam_plus": plus, "lam_minus": minus,
            "sq": sq, "cubic": cubic, "const": monos[()]}


def _interval_sums(index: np.ndarray, lo: np.ndarray, hi: np.ndarray, size: int) -> Iv:
    """Per monomial k, an enclosure of sum of [lo_e, hi_e] over the entries e with index[e] == k
    (fsum, correctly rounded, then one ulp outward)."""
    out_lo, out_hi = np.zeros(size), np.zeros(size)
    order = np.argsort(index, kind="stable")
    keys, starts = np.unique(index[order], return_index=True)
    ends = list(starts[1:]) + [order.size]
    for k, s, e in zip(keys, starts, ends):
        sel = order[s:e]
        out_lo[k] = np.nextafter(math.fsum(lo[sel].tolist()), -np.inf)
        out_hi[k] = np.nextafter(math.fsum(hi[sel].tolist()), np.inf)
    return Iv(out_lo, out_hi)


def target(m: np.ndarray, d: np.ndarray, C_lo: np.ndarray, C_hi: np.ndarray, s1: float, t: float) -> Iv:
    """The coefficients of -g(u) - t (module docstring), enclosed, over the monomials of :func:`tables`:
    -s1 sum C over each cubic monomial's index arrangements, d_i - m_i at u_i^2, -t at 1."""
    tb = tables(m.shape[0])
    out = Iv(np.zeros(tb["n_monos"])) - _interval_sums(tb["cubic"].ravel(), C_lo.ravel(), C_hi.ravel(), tb["n_monos"]) * Iv(np.float64(s1))
    lo, hi = out.lo.copy(), out.hi.copy()
    sq = Iv(lo[tb["sq"]], hi[tb["sq"]]) + (Iv(d) - Iv(m))
    lo[tb["sq"]], hi[tb["sq"]] = sq.lo, sq.hi
    c = Iv(lo[tb["const"]], hi[tb["const"]]) - Iv(np.float64(t))
    lo[tb["const"]], hi[tb["const"]] = c.lo, c.hi
    return Iv(lo, hi)


def lambda_min_lower(G: np.ndarray) -> float:
    """A lower bound of the smallest eigenvalue of the symmetric matrix G (module docstring); -inf
    where G is not finite."""
    if not np.isfinite(G).all():
        return -math.inf
    N = G.shape[0]
    lam = float(np.linalg.eigvalsh(G)[0])
    fro = float(np.sqrt((G * G).sum()))
    return lam - EIG_MARGIN * N * 2.0**-52 * fro * (1 + 1e-9) - 1e-300


def margin(m: np.ndarray, d: np.ndarray, C_lo: np.ndarray, C_hi: np.ndarray, s1: float,
           G: np.ndarray, lam: np.ndarray, t: float) -> float:
    """A lower bound of min over the unit sphere of -g(u) (module docstring): the claim
    z^T diag(m) z + c(z) <= z^T diag(d) z on |z| <= s1 holds when it is > 0 (and d >= m);
    -inf when the inputs do not have the certificate's shapes or are not finite."""
    m, d = np.asarray(m, dtype=np.float64), np.asarray(d, dtype=np.float64)
    n = m.shape[0]
    tb = tables(n)
    N = len(tb["basis"])
    G, lam = np.asarray(G, dtype=np.float64), np.asarray(lam, dtype=np.float64)
    if G.shape != (N, N) or lam.shape != (N,) or d.shape != (n,) or C_lo.shape != (n, n, n) or C_hi.shape != (n, n, n):
        return -math.inf
    vals = [m, d, C_lo, C_hi, G, lam, np.float64(s1), np.float64(t)]
    if not all(np.isfinite(v).all() for v in vals) or not (d >= m).all() or not t > 0 or not s1 >= 0:
        return -math.inf
    Gs = np.triu(G) + np.triu(G, 1).T  # exactly symmetric
    # b^T Gs b + lambda (1 - |u|^2): the float terms of each monomial, summed exactly rounded
    idx = np.concatenate([tb["pair_mono"].ravel(), tb["lam_plus"], tb["lam_minus"].ravel()])
    terms = np.concatenate([Gs.ravel(), lam, -np.repeat(lam, n)])
    S = _interval_sums(idx, terms, terms, tb["n_monos"])
    rho = target(m, d, C_lo, C_hi, s1, t) - S
    R = np.nextafter(math.fsum(rho.mag().tolist()), np.inf)
    lmin = lambda_min_lower(Gs)
    low = 2 * lmin if lmin >= 0 else 3 * lmin
    return float((Iv(np.float64(t)) + Iv(np.float64(low)) - Iv(np.float64(R))).lo)
