"""Instability proofs: an unstable loop is proven unstable, a stable or marginal one never is.

Every `proven` is checked against the truth (numpy eigenvalues of the exact linear loop), and the
proven rate must not exceed the true one (max Re lambda, or the Euler map's spectral radius).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import systems
from certify.api import closed_loop
from certify.bounds.closedloop import ClosedLoop
from certify.search.instability import candidate_P, positive_direction, prove_unstable, sym_lambda_min_lower
from certify.bounds.intervals import Interval
from systems._base import ParamSpace, System, as_vector
from train import checkpoint, lqr
from tests.helpers import COMMITTED

D64 = torch.float64
TIMES = ("continuous", "discrete")
CAR_REPTILE = COMMITTED / "car_reptile.pt"
CAR_LQR = COMMITTED / "car_lqr.pt"


class Zero(nn.Module):
    """pi(x) = 0 (the plant's own dynamics are the closed loop)."""

    def forward(self, x):
        return x[:, :1] * 0.0


def linear_system(A: np.ndarray, dt: float = 0.01, b: float = 0.0) -> System:
    """xdot = A x + b 1 + e_1 u, with the float entries of A as exact constants (u = 0 under Zero)."""
    A = [[float(a) for a in row] for row in np.asarray(A)]
    n = len(A)

    def dynamics(x, u, xi, ops):
        (v,) = u
        rows = [sum(A[i][j] * x[j] for j in range(n)) + b for i in range(n)]
        return [rows[0] + v, *rows[1:]]

    params = ParamSpace(names=("p",), units=("",), nominal=as_vector([0.0]), low=as_vector([-1.0]), high=as_vector([1.0]))
    return System(name=f"linear{n}", description="linear test plant", state_names=tuple(f"x{i}" for i in range(n)),
                  state_units=("",) * n, input_names=("v",), input_units=("",), params=params,
                  box=(as_vector([-1.0] * n), as_vector([1.0] * n)), u_low=as_vector([-1e6]), u_high=as_vector([1e6]), dt=dt, horizon=100,
                  dynamics=dynamics, trim=lambda xi: torch.zeros(*xi.shape[:-1], 1, dtype=xi.dtype))


def linear_proof(A: np.ndarray, time: str, dt: float = 0.01, b: float = 0.0):
    s = linear_system(A, dt, b)
    return prove_unstable(ClosedLoop(s, None, Zero(), s.params.nominal, time))


def true_growth(A: np.ndarray, time: str, dt: float) -> float:
    """max Re lambda(A) (continuous) or rho(I + dt A) (discrete)."""
    if time == "continuous":
        return float(np.linalg.eigvals(A).real.max())
    return float(np.abs(np.linalg.eigvals(np.eye(len(A)) + dt * np.asarray(A))).max())


def assert_sound(proof, A: np.ndarray, time: str, dt: float) -> None:
    """proven => truly unstable, and the proven rate is below the true one."""
    if proof.proven:
        g = true_growth(A, time, dt)
        assert (g > 0) if time == "continuous" else (g > 1), (proof.reason, g)
        assert proof.rate <= g * (1 + 1e-9) + 1e-15, (proof.rate, g)


# ---- the theorems on known matrices -------------------------------------------------------------
@pytest.mark.parametrize("time", TIMES)
def test_inertia_sign_convention(time):
    """With A^T P + P A = I (A_d^T P A_d - P = I), P has as many positive eigenvalues as A has
    eigenvalues with Re > 0 (|lambda| > 1): Ostrowski-Schneider and Stein inertia theorems."""
    rng = np.random.default_rng(0)
    dt = 0.1
    for _ in range(50):
        n = int(rng.integers(1, 5))
        A = rng.normal(size=(n, n)) * 2
        P = candidate_P(A, time, dt)
        eig = np.linalg.eigvals(A if time == "continuous" else np.eye(n) + dt * A)
        n_unstable = int((eig.real > 0).sum()) if time == "continuous" else int((np.abs(eig) > 1).sum())
        assert int((np.linalg.eigvalsh(P) > 0).sum()) == n_unstable
        _, vPv = positive_direction(P)
        assert (vPv > 0) == (n_unstable > 0)
    # scalar check of the sign: a > 0 gives 2 a P = 1, P = 1 / (2 a) > 0
    assert candidate_P(np.array([[2.0]]), "continuous", dt)[0, 0] == pytest.approx(0.25)
    assert candidate_P(np.array([[-2.0]]), "continuous", dt)[0, 0] == pytest.approx(-0.25)


def test_sym_lambda_min_lower_is_a_lower_bound():
    rng = np.random.default_rng(1)
    for _ in range(30):
        C = rng.normal(size=(4, 4))
        C = C + C.T
        R = np.abs(rng.normal(size=(4, 4))) * 1e-3
        R = R + R.T
        N = Interval(torch.as_tensor(C - R), torch.as_tensor(C + R))
        lb = sym_lambda_min_lower(N)
        for _ in range(20):
            E = rng.uniform(-1, 1, size=(4, 4)) * R
            E = 0.5 * (E + E.T)
            assert lb <= np.linalg.eigvalsh(C + E).min()


# ---- (a) and (b): the pendulum ------------------------------------------------------------------
@pytest.fixture(scope="module")
def pendulum():
    return systems.get("pendulum")


@pytest.mark.parametrize("time", TIMES)
def test_wrong_sign_gain_is_proven_unstable(pendulum, time):
    s, xi = pendulum, pendulum.params.nominal
    pi, _ = lqr.controller(s, xi)
    with torch.no_grad():
        pi.K.mul_(-1.0)
    cl = ClosedLoop(s, None, pi, xi, time)
    p = prove_unstable(cl)
    assert p.proven, p.reason
    assert p.distance < 1e-6 and p.rate > (0 if time == "continuous" else 1)
    # the true linearisation at 0 agrees (x* = 0 for the pendulum; J(0) within J(X))
    A = cl.jacobian_at_zero()[0].mid.numpy()
    assert p.rate <= true_growth(A, time, cl.dt)
    d = p.to_dict()
    assert d["proven"] and len(d["box"][0]) == 2 and d["P"] is not None


@pytest.mark.parametrize("time", TIMES)
def test_stable_lqr_is_never_proven_unstable(pendulum, time):
    s, xi = pendulum, pendulum.params.nominal
    pi, _ = lqr.controller(s, xi)
    p = prove_unstable(ClosedLoop(s, None, pi, xi, time))
    assert not p.proven and p.rate is None


# ---- (c) marginal cases ----------------------------------------------------------------------------
def rotation(a: float) -> np.ndarray:
    """Eigenvalues a +- i."""
    return np.array([[a, -1.0], [1.0, a]])


@pytest.mark.parametrize("a", [0.0, -1e-9, 1e-9, -1e-12, 1e-3])
def test_marginal_continuous(a):
    A = rotation(a)
    p = linear_proof(A, "continuous")
    assert_sound(p, A, "continuous", 0.01)
    if a <= 0:
        assert not p.proven
    if a == 1e-3:
        assert p.proven  # resolved: the box is tiny, J(X) is exact for a linear loop


@pytest.mark.parametrize("da", [0.0, -1e-9, 1e-9, 1e-4])
def test_marginal_discrete(da):
    """Euler: |1 + dt (a +- i)|^2 = (1 + dt a)^2 + dt^2 is 1 at a* = (sqrt(1 - dt^2) - 1) / dt; so
    a = -1e-9 is an unstable Euler map, and a* - 1e-9 a stable one."""
    dt = 0.01
    a = (math.sqrt(1 - dt * dt) - 1) / dt + da
    A = rotation(a)
    p = linear_proof(A, "discrete", dt)
    assert_sound(p, A, "discrete", dt)
    if true_growth(A, "discrete", dt) < 1 - 1e-12:
        assert not p.proven
    if da == 1e-4:
        assert p.proven
    assert linear_proof(rotation(-1e-9), "discrete", dt).proven  # the Euler map of a stable focus can be unstable


@pytest.mark.parametrize("time", TIMES)
def test_displaced_equilibrium_is_found_by_newton(time):
    """xdot = A x + b: the equilibrium x* = -A^-1 b = (-1.25e-4, 1.25e-5) is outside every box around 0
    that is tried, so the proof is about the box around the float Newton iterate, which holds x*."""
    A = np.array([[1.0, 2.0], [0.5, -3.0]])
    b = 1e-4
    p = linear_proof(A, time, 0.01, b)
    assert p.proven, p.reason
    x_star = -np.linalg.solve(A, [b, b])
    lo, hi = map(np.array, p.box)
    assert np.all(lo <= x_star) and np.all(x_star <= hi) and p.distance >= np.abs(x_star).max()
    assert np.all(hi - lo < 1e-5)  # a box around the Newton iterate, not around 0
    assert_sound(p, A, time, 0.01)


# ---- (d) random linear loops --------------------------------------------------------------------
@st.composite
def linear_cases(draw):
    n = draw(st.integers(2, 4))
    time = draw(st.sampled_from(TIMES))
    seed = draw(st.integers(0, 2**31 - 1))
    delta = draw(st.sampled_from([-1e-2, -1e-9, 0.0, 1e-9, 1e-6, 1e-2, 0.5]))
    rng = np.random.default_rng(seed)
    A0 = rng.normal(size=(n, n)) * draw(st.sampled_from([0.3, 1.0, 3.0]))
    dt = 0.05
    if time == "continuous":  # move the rightmost eigenvalue to Re = delta
        A = A0 - (np.linalg.eigvals(A0).real.max() - delta) * np.eye(n)
    else:  # scale the Euler map to spectral radius 1 + delta
        Ad = np.eye(n) + dt * A0
        Ad = Ad * (1 + delta) / np.abs(np.linalg.eigvals(Ad)).max()
        A = (Ad - np.eye(n)) / dt
    return A, time, dt


@pytest.mark.slow
@settings(max_examples=40, deadline=None, derandomize=True)
@given(linear_cases())
def test_random_linear_loops_proven_only_if_unstable(case):
    A, time, dt = case
    p = linear_proof(A, time, dt)
    assert_sound(p, A, time, dt)
    g = true_growth(A, time, dt)
    if (time == "continuous" and g <= -1e-12) or (time == "discrete" and g <= 1 - 1e-12):
        assert not p.proven


# ---- (e) the car's Reptile-adapted checkpoint -------------------------------------------------------
@pytest.mark.skipif(not CAR_REPTILE.is_file(), reason="the paper run's car checkpoint is not in the repository")
def test_car_reptile_adapted_loop_is_proven_unstable():
    ck = checkpoint.load(CAR_REPTILE)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    p = prove_unstable(cl)
    assert p.proven, p.reason
    eig = np.array(p.eigenvalues)
    assert eig.real.max() == pytest.approx(0.0982, abs=1e-3)  # the pair 0.0982 +- 1.232 i
    assert p.distance <= 1e-8 and 0 < p.rate <= eig.real.max()
    cl_d = copy.copy(cl)
    cl_d.time = "discrete"  # the same traced loop, Euler map x + dt f_cl(x)
    p_d = prove_unstable(cl_d)
    assert p_d.proven and p_d.rate > 1


@pytest.mark.skipif(not CAR_LQR.is_file(), reason="the car LQR checkpoint is not in the repository")
def test_car_lqr_is_not_proven_unstable():
    ck = checkpoint.load(CAR_LQR)
    p = prove_unstable(closed_loop(ck.V, ck.pi, ck.system, ck.xi))
    assert not p.proven
