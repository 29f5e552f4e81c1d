"""Branch-and-bound: true claims are verified, false ones refuted with a re-checkable witness."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
import torch

import systems
from certify.bounds.closedloop import ClosedLoop
from certify import BaBSettings, Decrease, Positivity, branch_and_bound, verify_decrease
from tests.helpers.loops import Linear, Quadratic, ellipse_box

D64 = torch.float64


@pytest.fixture(scope="module")
def lqr():
    """Pendulum at nominal xi, continuous LQR (Q = I, R = 1): K, Riccati P."""
    s = systems.get("pendulum")
    xi = s.params.nominal
    A, B = s.linearize(xi)
    P = sla.solve_continuous_are(A, B, np.eye(2), np.eye(1))
    K = B.T @ P
    return s, xi, K, P


#: box budgets only (no time limit), so the outcome does not depend on the machine's load
SETTINGS = BaBSettings(time_limit=math.inf, batch_size=2048, max_boxes=200_000)


def _dense_check(prop, rho, rho0, n=20000, seed=0):
    """The proven claim holds at dense samples of the region (a sanity check of a proof)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = prop.domain.lo, prop.domain.hi
    x = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=g, dtype=D64)
    level, val = prop.evaluate(x)
    region = (level >= rho0) & (level <= rho)
    assert int(region.sum()) > 1000
    assert bool((val[region] < 0).all())


@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_lqr_level_set_is_verified(lqr, time):
    s, xi, K, P = lqr
    rho, rho0 = 5.0, 0.05
    V, pi = Quadratic(P), Linear(K)
    r = verify_decrease(ClosedLoop(s, V, pi, xi, time=time), rho, rho0, domain=ellipse_box(P, rho), settings=SETTINGS)
    assert r.status == "verified", r
    assert r.counterexample is None and r.undecided_fraction == 0.0 and r.n_boxes > 1
    assert r.margin == SETTINGS.margin and r.wall_time > 0
    _dense_check(Decrease(ClosedLoop(s, V, pi, xi, time=time), domain=ellipse_box(P, rho)), rho, rho0)


def test_verified_region_converges_in_simulation(lqr):
    s, xi, K, P = lqr
    rho = 5.0
    V, pi = Quadratic(P), Linear(K)
    r = verify_decrease(ClosedLoop(s, V, pi, xi), rho, 0.05, domain=ellipse_box(P, rho), settings=SETTINGS)
    assert r.status == "verified"
    g = torch.Generator().manual_seed(1)
    lo, hi = ellipse_box(P, rho)
    x0 = lo + (hi - lo) * torch.rand(4000, 2, generator=g, dtype=D64)
    x0 = x0[V(x0) <= rho][:200]
    assert x0.shape[0] == 200
    traj = s.rollout(pi, x0, xi, horizon=800)  # RK4, 8 s
    assert bool((V(traj.x) <= rho * (1 + 1e-9)).all())  # the level set is invariant
    assert float(traj.x[-1].norm(dim=-1).max()) < 1e-2


def _witness_vdot(s, xi, K, P, x):
    """Vdot = 2 x^T P f(x, sat(-K x)) computed independently of the certifier."""
    x = x.reshape(1, -1)
    u = s.saturate(-x @ torch.as_tensor(K, dtype=D64).T)
    f = s.f(x, u, xi)
    return float(2.0 * (x @ torch.as_tensor(P, dtype=D64) * f).sum())


@pytest.mark.parametrize("K_bad", [[[5.0, 1.0]], "wrong_sign"])
def test_unstable_closed_loop_is_falsified(lqr, K_bad):
    """Too weak a gain (5 < m g L = 9.81) or the wrong sign: the upright pendulum is unstable."""
    s, xi, K, P = lqr
    K_bad = -K if K_bad == "wrong_sign" else np.array(K_bad)
    rho = 5.0
    r = verify_decrease(ClosedLoop(s, Quadratic(P), Linear(K_bad), xi), rho, 0.05, domain=ellipse_box(P, rho), settings=SETTINGS)
    assert r.status == "falsified"
    x = r.counterexample
    v = float(x @ torch.as_tensor(P, dtype=D64) @ x)
    assert 0.05 <= v <= rho
    assert _witness_vdot(s, xi, K_bad, P, x) > 0 and r.counterexample_g > 0
    assert r.n_boxes == 0  # fails fast: refuted by the sampled states, before any box is bounded


def test_too_large_level_is_falsified(lqr):
    """Beyond the torque limit the quadratic V stops decreasing: the claim at rho = 200 is false."""
    s, xi, K, P = lqr
    rho = 200.0
    r = verify_decrease(ClosedLoop(s, Quadratic(P), Linear(K), xi), rho, 1.0, domain=ellipse_box(P, rho), settings=SETTINGS)
    assert r.status == "falsified"
    assert _witness_vdot(s, xi, K, P, r.counterexample) > 0


def test_discrete_witness_fails_euler_decrease(lqr):
    s, xi, K, P = lqr
    K_bad = np.array([[5.0, 1.0]])
    rho = 5.0
    prop = Decrease(ClosedLoop(s, Quadratic(P), Linear(K_bad), xi, time="discrete"), domain=ellipse_box(P, rho))
    r = branch_and_bound(prop, rho, 0.05, SETTINGS)
    assert r.status == "falsified"
    x = r.counterexample.reshape(1, 2)
    Pt = torch.as_tensor(P, dtype=D64)
    xp = s.step(x, s.saturate(-x @ torch.as_tensor(K_bad, dtype=D64).T), xi)
    inside = bool(((prop.domain.lo <= xp) & (xp <= prop.domain.hi)).all())
    assert float((xp @ Pt * xp).sum() - (x @ Pt * x).sum()) > 0 or not inside


def test_indefinite_V_is_falsified(lqr):
    """A V that is negative somewhere: positivity fails, and so does its decrease claim."""
    s, xi, K, P = lqr
    P_bad = np.array([[1.0, 0.0], [0.0, -0.2]])
    dom = (-torch.ones(2, dtype=D64), torch.ones(2, dtype=D64))
    r = branch_and_bound(Positivity(Quadratic(P_bad), dom), rho=np.inf, rho0=0.1, settings=SETTINGS)
    assert r.status == "falsified"
    x = r.counterexample
    assert float(x @ torch.as_tensor(P_bad, dtype=D64) @ x) < 0 and float(x.abs().max()) >= 0.1
    ok = branch_and_bound(Positivity(Quadratic(P), dom), rho=np.inf, rho0=0.1, settings=SETTINGS)
    assert ok.status == "verified"
    r = verify_decrease(ClosedLoop(s, Quadratic(P_bad), Linear(K), xi), 0.5, 0.01, domain=dom, settings=SETTINGS)
    assert r.status == "falsified"


def test_mean_value_needs_fewer_boxes_than_intervals(lqr):
    s, xi, K, P = lqr
    rho = 1.0
    n = {}
    for method in ("interval", "mean_value"):
        r = verify_decrease(
            ClosedLoop(s, Quadratic(P), Linear(K), xi), rho, 0.01 * rho, domain=ellipse_box(P, rho),
            settings=BaBSettings(method=method, time_limit=math.inf, max_boxes=200_000),
        )
        assert r.status == "verified"
        n[method] = r.n_boxes
    assert n["mean_value"] * 4 < n["interval"]


def test_budget_exhausted_is_undecided(lqr):
    s, xi, K, P = lqr
    rho = 5.0
    r = verify_decrease(
        ClosedLoop(s, Quadratic(P), Linear(K), xi), rho, 0.05, domain=ellipse_box(P, rho),
        settings=BaBSettings(method="interval", max_boxes=64, batch_size=32),
    )
    assert r.status == "undecided" and r.counterexample is None
    assert 0.0 < r.undecided_fraction <= 1.0 and r.n_boxes <= 64 + 32
    # the undecided boxes plus the proven volume never exceed the domain
    assert r.undecided_fraction + r.proven_fraction <= 1.0 + 1e-12


def test_kappa_rate_is_part_of_the_claim(lqr):
    """A decrease rate far above what LQR achieves is refuted; a small one is verified."""
    s, xi, K, P = lqr
    rho = 1.0
    dom = ellipse_box(P, rho)
    eig = np.linalg.eigvalsh(np.eye(2) + K.T @ K)
    rate = float(eig.min() / np.linalg.eigvalsh(P).max())  # Vdot <= -rate V for the linearisation
    V, pi = Quadratic(P), Linear(K)
    assert verify_decrease(ClosedLoop(s, V, pi, xi), rho, 0.01, kappa=0.5 * rate, domain=dom, settings=SETTINGS).status == "verified"
    assert verify_decrease(ClosedLoop(s, V, pi, xi), rho, 0.01, kappa=20.0, domain=dom, settings=SETTINGS).status == "falsified"
