"""The cubic curvature bound (certify.search.cubic, verified by certify.kernels.cubic): what it claims holds at
sampled points, and certificates of false or altered claims are refused."""

import math

import numpy as np
import pytest

from certify.kernels.cubic import margin, tables
from certify.search.cubic import solve


def _instance(n: int, seed: int, scale: float = 1.0):
    """A slow-fast diagonal m < 0 and a random cubic tensor C (symmetric in its last two indices,
    as K H0 is), as an interval of small width."""
    rng = np.random.default_rng(seed)
    m = -np.sort(np.abs(rng.normal(size=n)) * 10.0 ** rng.uniform(0, 2, size=n))[::-1] - 0.5
    C = rng.normal(size=(n, n, n)) * scale
    C = 0.5 * (C + C.transpose(0, 2, 1))
    return m, C - 1e-9, C + 1e-9


def _lhs_minus_rhs(m, C, d, z):
    """z^T diag(m) z + c(z) - z^T diag(d) z at the rows of z, c(z) = sum_m z_m z^T C_m z."""
    return ((m - d) * z * z).sum(-1) + np.einsum("bm,mij,bi,bj->b", z, C, z, z)


def _ball(n: int, s1: float, k: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(k, n))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * s1 * rng.uniform(size=(k, 1)) ** (1.0 / n)


def _sphere_max(m, C, d, s1, seed: int = 0) -> float:
    """The sampled and locally ascended max of g(u) = sum (m_i - d_i) u_i^2 + s1 c(u) on |u| = 1."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    n = m.size

    def g(v):
        u = v / np.linalg.norm(v)
        return float(((m - d) * u * u).sum() + s1 * np.einsum("m,mij,i,j->", u, C, u, u))

    return max(-minimize(lambda v: -g(v), rng.normal(size=n), method="BFGS").fun for _ in range(40))


@pytest.mark.parametrize("n, seed, s1", [(3, 0, 0.3), (4, 1, 0.2), (5, 2, 0.1)])
def test_a_solved_bound_verifies_and_holds_on_the_ball(n, seed, s1):
    m, Clo, Chi = _instance(n, seed)
    cb = solve(m, Clo, Chi, s1)
    assert cb is not None and cb.proven > 0
    assert (cb.d >= m).all()
    assert margin(m, cb.d, Clo, Chi, s1, cb.G, cb.lam, cb.t) == cb.proven
    z = _ball(n, s1, 20000, seed)
    Cm = 0.5 * (Clo + Chi)
    assert _lhs_minus_rhs(m, Cm, cb.d, z).max() <= 0
    # the proven margin is a lower bound of min -g on the sphere
    assert -_sphere_max(m, Cm, cb.d, s1) >= cb.proven


@pytest.mark.parametrize("n, seed, s1", [(3, 0, 0.3), (5, 2, 0.1)])
def test_the_bound_scaled_to_a_smaller_radius_holds_and_is_tight_at_the_sphere(n, seed, s1):
    """The shells' boxes use c(z) <= (|z| / s1) z^T diag(d - m) z for |z| <= s1 (c homogeneous of
    degree 3): it holds at sampled states of the ball, and no smaller factor than |z| / s1 holds in
    general (at the sphere's worst state the scaled bound is nearly attained)."""
    m, Clo, Chi = _instance(n, seed)
    cb = solve(m, Clo, Chi, s1)
    assert cb is not None
    Cm = 0.5 * (Clo + Chi)
    z = _ball(n, s1, 20000, seed)
    r = np.linalg.norm(z, axis=1)
    c = np.einsum("bm,mij,bi,bj->b", z, Cm, z, z)
    scaled = (r / s1) * ((cb.d - m) * z * z).sum(-1)
    assert (c <= scaled + 1e-15).all()
    # the factor is needed: with (|z| / s1)^2 instead, some sampled state breaks it, unless d = m already holds
    squared = (r / s1) ** 2 * ((cb.d - m) * z * z).sum(-1)
    assert (c > squared).any() or np.allclose(cb.d, m)


def test_a_certificate_for_another_cubic_or_ball_is_refused():
    """The same (d, G, lambda, t) for a cubic 20 x larger, or for a 20 x larger ball, where the claim is
    false (a sampled state breaks it), does not verify; nor one with d lowered to m."""
    n, s1 = 4, 0.2
    m, Clo, Chi = _instance(n, 1)
    cb = solve(m, Clo, Chi, s1)
    assert cb is not None
    Cm = 0.5 * (Clo + Chi)
    for C2, s2 in ((20 * Cm, s1), (Cm, 20 * s1)):
        assert _sphere_max(m, C2, cb.d, s2) > 0  # the claim is false there
        assert margin(m, cb.d, C2 - 1e-9, C2 + 1e-9, s2, cb.G, cb.lam, cb.t) <= 0
    assert margin(m, m.copy(), Clo, Chi, s1, cb.G, cb.lam, cb.t) <= 0
    G2 = cb.G.copy()
    G2[0, 0] += 10 * cb.t  # a Gram matrix that no longer matches the polynomial
    assert margin(m, cb.d, Clo, Chi, s1, G2, cb.lam, cb.t) <= 0


def test_malformed_certificates_are_refused():
    n, s1 = 3, 0.3
    m, Clo, Chi = _instance(n, 0)
    cb = solve(m, Clo, Chi, s1)
    assert cb is not None
    d_below = cb.d.copy()
    d_below[0] = m[0] - 1.0  # d must be >= m
    assert margin(m, d_below, Clo, Chi, s1, cb.G, cb.lam, cb.t) == -math.inf
    assert margin(m, cb.d, Clo, Chi, s1, cb.G[:-1, :-1], cb.lam, cb.t) == -math.inf
    G_nan = cb.G.copy()
    G_nan[1, 2] = np.nan
    assert margin(m, cb.d, Clo, Chi, s1, G_nan, cb.lam, cb.t) == -math.inf
    assert margin(m, cb.d, Clo, Chi, s1, cb.G, cb.lam, 0.0) == -math.inf


def test_monomial_tables_cover_every_product_once():
    n = 4
    tb = tables(n)
    N = len(tb["basis"])
    assert N == 1 + n + n * (n + 1) // 2
    assert tb["n_monos"] == math.comb(n + 4, 4)  # the monomials of degree <= 4
    assert (tb["pair_mono"] == tb["pair_mono"].T).all()
    c = tb["cubic"]
    assert c[0, 1, 2] == c[2, 0, 1] == c[1, 2, 0] and c[0, 0, 1] != c[0, 1, 1]
