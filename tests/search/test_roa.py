"""Region of attraction: verified levels are real (simulation), false claims never come out verified."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

import systems
from certify.bounds.closedloop import ClosedLoop
from certify import BaBSettings, Decrease, verify_decrease
from certify.bounds.intervals import as_box
from certify.search.lmi import LMISettings, _solve_lmi, local_certificate
from certify.search.roa import (RoASettings, boundary_inside, clopper_pearson, converges, region_of_attraction,
                         upper_level, volume_fraction)
from train import lqr

D64 = torch.float64
SMALL = RoASettings(
    bab=BaBSettings(time_limit=math.inf, batch_size=2048, n_samples=512, max_boxes=300_000),
    n_samples=1024, n_starts=4, ipopt_iter=40, face_samples=64, gap_tol=0.05, max_bisections=4,
    time_budget=math.inf, surface_samples=256, volume_samples=4000, sim_samples=64, sim_horizon=600,
)


@pytest.fixture(scope="module")
def pendulum():
    return systems.get("pendulum")


def sample_in_sublevel(V, rho, box, n, seed):
    """n states uniform in {x in box : V(x) <= rho} (rejection sampling)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = box
    x = lo + (hi - lo) * torch.rand(200 * n, lo.numel(), generator=g, dtype=D64)
    with torch.no_grad():
        inside = x[copy.deepcopy(V).to(D64)(x) <= rho]
    assert inside.shape[0] >= n
    return inside[:n]


@pytest.mark.slow
@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_lqr_roa_is_verified_bounded_by_upper_and_converges(pendulum, time):
    s = pendulum
    xi = s.xi(m=3, L=1, b=1)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    r = region_of_attraction(ClosedLoop(s, V, pi, xi, time=time), settings=SMALL)
    assert r.status == "verified", r.reason
    assert r.local.status == "verified" and r.inner.status == "verified"
    assert r.decrease is not None and r.decrease.status == "verified" and r.decrease.undecided_fraction == 0.0
    assert r.boundary.status == "verified"
    assert 0 < r.rho0 < r.rho <= r.rho_upper
    # the upper limit is attained by a stored witness that re-checks
    prop = Decrease(ClosedLoop(s, V, pi, xi, time=time))
    w = torch.tensor(r.upper_witness.x, dtype=D64)
    v, g = prop.evaluate(w.unsqueeze(0))
    assert abs(float(v[0]) - r.rho_upper) <= 1e-12 * r.rho_upper
    if "decrease" in r.upper_witness.claim:
        assert float(g[0]) > 0 and float(v[0]) >= r.rho0
    else:
        assert bool(((w == s.box[0]) | (w == s.box[1])).any())
    assert r.ratio >= 0.9
    # states inside the verified RoA converge in RK4 simulations of the true plant (and stay in the box)
    x0 = sample_in_sublevel(V, r.rho, s.box, 64, seed=1)
    assert bool(converges(ClosedLoop(s, None, pi, xi), x0, horizon=800, radius=0.05).all())
    # and so do states of the inner level (inside the ellipsoid it was proven in: the LMI's or the core's)
    from certify.search.roa import CORE

    ell = r.core if r.inner.method == CORE else r.local
    half = torch.as_tensor(np.sqrt(ell.c * np.diag(np.linalg.inv(ell.P))), dtype=D64)
    x0 = sample_in_sublevel(V, r.rho0, (-half, half), 32, seed=2)
    assert bool((ell.W(x0) <= ell.c).all())
    assert bool(converges(ClosedLoop(s, None, pi, xi), x0, horizon=800, radius=0.05).all())
    # volumes: the certified set is a strict subset of what simulation finds
    assert 0 < r.volume.value < 1 and r.volume.low <= r.volume.value <= r.volume.high
    assert r.empirical.value >= r.volume.low


def test_wrong_sign_gain_is_falsified_with_witness(pendulum):
    s = pendulum
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)
    with torch.no_grad():
        pi.K.mul_(-1.0)  # positive feedback: the upright equilibrium is unstable
    r = verify_decrease(ClosedLoop(s, V, pi, xi), rho=0.05, rho0=0.001, settings=BaBSettings(time_limit=math.inf, max_boxes=200_000))
    assert r.status == "falsified"
    v, g = Decrease(ClosedLoop(s, V, pi, xi)).evaluate(r.counterexample.unsqueeze(0))
    assert float(g[0]) > 0 and 0.001 <= float(v[0]) <= 0.05
    # the local step refuses it honestly, and so does the whole pipeline
    loc = local_certificate(ClosedLoop(s, None, pi, xi))
    assert loc.status == "undecided" and "not stable" in loc.reason and loc.P is None
    res = region_of_attraction(ClosedLoop(s, V, pi, xi), settings=SMALL)
    assert res.status != "verified" and res.rho is None and res.volume is None


def test_lmi_is_infeasible_for_an_unstable_linearisation():
    A = np.array([[0.0, 1.0], [2.0, -0.5]])  # eigenvalues 1.19 and -1.69
    for time in ("continuous", "discrete"):
        P, msg = _solve_lmi(A, time, 0.01, LMISettings().solver)
        assert P is None and "infeasible" in msg


def test_lmi_ellipsoid_is_invariant_on_samples(pendulum):
    s = pendulum
    xi = s.params.nominal
    pi, _ = lqr.controller(s, xi)
    loc = local_certificate(ClosedLoop(s, None, pi, xi))
    assert loc.status == "verified" and loc.c > 0 and loc.decay > 0
    # on the ellipsoid's surface, W = x^T P x strictly decreases along the true closed loop
    g = torch.Generator().manual_seed(0)
    u = torch.randn(500, 2, generator=g, dtype=D64)
    L = np.linalg.cholesky(loc.P)
    x = math.sqrt(loc.c) * torch.as_tensor(np.linalg.solve(L.T, u.numpy().T).T, dtype=D64) / u.norm(dim=-1, keepdim=True)
    f = s.f(x, s.saturate(pi.to(D64)(x)), xi)
    P = torch.as_tensor(loc.P, dtype=D64)
    Wdot = 2.0 * ((x @ P) * f).sum(-1)
    assert bool((Wdot < 0).all())


class Elongated(nn.Module):
    """V = theta^2 + 1e-4 theta_dot^2: its level sets reach the theta_dot faces of the box early."""

    def forward(self, x):
        return x[..., 0] ** 2 + 1e-4 * x[..., 1] ** 2


def test_level_set_leaving_the_box_is_refused(pendulum):
    s = pendulum
    dom = as_box(*s.box)
    V = Elongated()
    rho = 0.01  # {V <= 0.01} holds theta_dot up to 10 > 8: it meets the box boundary
    chk = boundary_inside(V, dom, rho, BaBSettings(time_limit=math.inf, max_boxes=200_000))
    assert chk.status == "falsified"
    w = torch.tensor(chk.witness.x, dtype=D64)
    assert float(V(w)) <= rho and bool(((w == s.box[0]) | (w == s.box[1])).any())
    # a level below the boundary minimum (V = 0.0064 at theta = 0, theta_dot = 8) is proven
    assert boundary_inside(V, dom, 0.006, BaBSettings(time_limit=math.inf, max_boxes=200_000)).status == "verified"
    # the upper limit never exceeds the boundary's minimum of V
    xi = s.params.nominal
    pi, _ = lqr.controller(s, xi)
    up, _ = upper_level(Decrease(ClosedLoop(s, V, pi, xi)), 0.0, SMALL, torch.Generator().manual_seed(0))
    assert up <= 0.0064 + 1e-12


def test_volume_fraction_ci_holds_the_ellipse_area():
    P = np.array([[2.0, 0.5], [0.5, 1.0]])

    class Q(nn.Module):
        def forward(self, x):
            return ((x @ torch.as_tensor(P)) * x).sum(-1)

    rho = 0.8
    dom = as_box(torch.tensor([-1.0, -1.0], dtype=D64), torch.tensor([1.0, 1.0], dtype=D64))
    # the ellipse fits the box: half-widths sqrt(rho (P^-1)_ii) < 1
    assert np.all(np.sqrt(rho * np.diag(np.linalg.inv(P))) < 1)
    truth = math.pi * rho / math.sqrt(np.linalg.det(P)) / 4.0
    hits = 0
    for seed in range(20):
        f = volume_fraction(Q(), rho, dom, 4000, 0.01, torch.Generator().manual_seed(seed))
        assert f.low <= f.value <= f.high and f.n == 4000
        hits += f.low <= truth <= f.high
    assert hits >= 19  # a 99% interval: at most a rare miss in 20 seeded runs
    big = volume_fraction(Q(), rho, dom, 40000, 1e-3, torch.Generator().manual_seed(99))
    assert big.low <= truth <= big.high and big.high - big.low < 0.02


def test_clopper_pearson_edges():
    f = clopper_pearson(0, 100, 0.05)
    assert f.low == 0.0 and f.high == pytest.approx(1 - 0.025 ** (1 / 100), rel=1e-9)
    f = clopper_pearson(100, 100, 0.05)
    assert f.high == 1.0 and f.low == pytest.approx(0.025 ** (1 / 100), rel=1e-9)


# ---- closed forms for a quadratic V ----------------------------------------------------------------
def _random_spd(n, gen, cond=50.0):
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=D64))
    ev = torch.logspace(0, math.log10(cond), n, dtype=D64)
    return (Q * ev) @ Q.T


def _on_ellipsoid(S, rho, n_pts, gen):
    """Points with x^T S x = rho (uniform directions mapped by S^-1/2)."""
    L = torch.linalg.cholesky(S)
    u = torch.randn(n_pts, S.shape[0], generator=gen, dtype=D64)
    u = u / u.norm(dim=-1, keepdim=True)
    return math.sqrt(rho) * torch.linalg.solve_triangular(L.T, u.T, upper=True).T


@pytest.mark.parametrize("n", [2, 4, 7])
def test_quadratic_inner_level_is_an_inclusion_and_nearly_tight(n):
    from certify.search.roa import quadratic_inner_level

    gen = torch.Generator().manual_seed(n)
    S, P = _random_spd(n, gen), _random_spd(n, gen, cond=200.0)
    c = 0.37
    rho0 = quadratic_inner_level(S.numpy(), P.numpy(), c)
    assert rho0 is not None and rho0 > 0
    x = _on_ellipsoid(S, rho0, 20000, gen)
    assert float(((x @ P) * x).sum(-1).max()) <= c  # {V <= rho0} inside {x^T P x <= c}
    # 1% more is not included: the worst direction is the top generalised eigenvector
    Linv = torch.linalg.inv(torch.linalg.cholesky(S))
    w, U = torch.linalg.eigh(Linv @ P @ Linv.T)
    v = Linv.T @ U[:, -1]
    v = v * math.sqrt(1.01 * rho0 / float(v @ S @ v))
    assert float(v @ P @ v) > c


def test_quadratic_hyperplane_and_region_box():
    from certify.bounds.intervals import as_box
    from certify.search.roa import quadratic_above_on_hyperplane, quadratic_region_box

    gen = torch.Generator().manual_seed(3)
    S = _random_spd(5, gen)
    Sinv = torch.linalg.inv(S)
    for d in range(5):
        b = 0.7
        exact = b * b / float(Sinv[d, d])  # min of x^T S x on x_d = b
        assert quadratic_above_on_hyperplane(S.numpy(), d, b, 0.999 * exact)
        assert not quadratic_above_on_hyperplane(S.numpy(), d, b, 1.001 * exact)
    dom = as_box(-torch.ones(5, dtype=D64), torch.ones(5, dtype=D64))
    box = quadratic_region_box(S.numpy(), 0.05, dom)
    x = _on_ellipsoid(S, 0.05, 20000, gen)
    assert bool(((x >= box.lo) & (x <= box.hi)).all())
    h = torch.sqrt(0.05 * torch.diagonal(Sinv))
    torch.testing.assert_close(box.hi.reshape(-1), torch.minimum(h * 1.0101, torch.ones(5, dtype=D64)), rtol=0.011, atol=0)


def test_quadratic_shortcuts_only_for_the_known_modules():
    from certify.search.roa import Quadratic, quadratic_matrix
    from train.nets import QuadraticV

    P = torch.eye(2, dtype=D64)
    assert quadratic_matrix(QuadraticV(P)) is not None and quadratic_matrix(Quadratic(P)) is not None

    class Tampered(QuadraticV):  # same buffer, another forward: must not be taken for x^T P x
        def forward(self, x):
            return super().forward(x) - 1.0

    assert quadratic_matrix(Tampered(P)) is None


def test_recorded_bab_boxes_bound_the_decrease():
    """record=True: every kept box's sup g really bounds g at dense samples inside it."""
    s = systems.get("pendulum")
    xi = s.xi(m=3.0, L=1.0, b=1.0)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    prop = Decrease(ClosedLoop(s, V, pi, xi))
    from certify.search.bab import branch_and_bound

    r = branch_and_bound(prop, 0.01, 1e-4, BaBSettings(time_limit=math.inf, max_boxes=200_000, seed=0), record=True)
    assert r.status == "verified" and r.proven is not None and r.proven_g.shape[0] == r.proven.lo.shape[0] > 10
    gen = torch.Generator().manual_seed(0)
    idx = torch.randperm(r.proven_g.shape[0], generator=gen)[:200]
    lo, hi = r.proven.lo[idx], r.proven.hi[idx]
    x = lo[:, None] + (hi - lo)[:, None] * torch.rand(200, 64, 2, generator=gen, dtype=D64)
    _, g = prop.evaluate(x.reshape(-1, 2))
    assert bool((g.reshape(200, 64) <= r.proven_g[idx, None]).all())
    assert bool((r.proven_g < 0).all())


@pytest.mark.slow
def test_sampled_level_lies_between_the_verified_and_the_upper_level(pendulum):
    from certify.search.roa import sampled_level

    s = pendulum
    xi = s.xi(m=3, L=1, b=1)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    r = region_of_attraction(ClosedLoop(s, V, pi, xi), settings=SMALL)
    assert r.status == "verified" and r.sampled_n > 0
    assert r.rho <= r.rho_sampled <= r.rho_upper
    # a planted failure: with a wrong-sign gain the sampled level drops below the first failing sample
    bad = copy.deepcopy(pi)
    bad.K.mul_(-1.0)
    prop = Decrease(ClosedLoop(s, V, bad, xi))
    rho_s, n = sampled_level(prop, 1e-6, r.rho_upper, 4096, torch.Generator().manual_seed(0))
    assert rho_s < r.rho_upper


@pytest.mark.slow
@pytest.mark.parametrize("own", [False, True], ids=["lmi-P", "V's-own-S"])
def test_uav_local_certificate_with_a_float32_trim_has_a_sound_ultimate_bound(own):
    """The LQR policy stores m g / 4 in float32, so f_cl(0) = -4.5e-7 in v_z: x = 0 is not an
    equilibrium. The LMI step must not pretend it is: it proves E invariant with an ultimate set
    {W <= c_u}, and simulation from E's boundary ends inside that set (and stays in E)."""
    s = systems.get("uav")
    xi = s.params.nominal.to(D64)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    from certify.search.roa import quadratic_matrix

    loc = local_certificate(ClosedLoop(s, None, pi, xi), P_x=quadratic_matrix(V) if own else None)
    assert loc.status == "verified" and loc.offset > 0 and 0 < loc.ultimate_c <= 0.25 * loc.c
    gen = torch.Generator().manual_seed(0)
    L = np.linalg.cholesky(loc.P)
    u = torch.randn(64, s.n_x, generator=gen, dtype=D64)
    u = u / u.norm(dim=-1, keepdim=True)
    x0 = math.sqrt(loc.c) * 0.999 * torch.as_tensor(np.linalg.solve(L.T, u.numpy().T).T, dtype=D64)
    roll = s.rollout(copy.deepcopy(pi).to(D64), x0, xi, horizon=3000, method="rk4")
    W = loc.W(roll.x)
    assert bool((W <= loc.c).all())  # invariant
    assert bool((W[-1] <= loc.ultimate_c).all())  # and ends in the ultimate set
    # the equilibrium really is off 0 (so a claim of convergence to 0 itself would be false)
    assert float(W[-1].min()) > 0


def test_positive_definite_check_covers_the_rounding_of_the_terms():
    """A difference that is positive only within the rounding of its terms is not 'proven'."""
    from certify.search.roa import proven_positive_definite

    big = 1e8 * np.eye(3)
    tiny = 1e-9 * np.eye(3)  # far below eps * 1e8
    M = (big + tiny) - big  # may come out as 0, or as a rounding artefact of either sign
    assert not proven_positive_definite(M, 2 * np.linalg.norm(big))
    assert proven_positive_definite(np.eye(3), 1.0)
