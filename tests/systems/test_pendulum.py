"""Pendulum against physics that does not come from the code: energy, linearisation, torque limit."""

import itertools

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import torch

import systems
from systems.pendulum import G

pend = systems.get("pendulum")


@pytest.mark.parametrize("m, L", [(1.0, 1.0), (0.5, 2.0), (2.0, 0.7)])
def test_undamped_pendulum_conserves_energy(m, L):
    """E = m L^2 theta_dot^2 / 2 + m g L cos(theta) is constant when b = 0 and u = 0."""
    xi = pend.xi(m=m, L=L, b=0.0)

    def rhs(_t, y):
        return pend.f(torch.tensor(y), torch.zeros(1, dtype=torch.float64), xi).numpy()

    def energy(y):
        return 0.5 * m * L**2 * y[1] ** 2 + m * G * L * np.cos(y[0])

    y0 = np.array([0.3, 1.7])
    sol = scipy.integrate.solve_ivp(rhs, (0.0, 10.0), y0, method="DOP853", rtol=1e-12, atol=1e-12, dense_output=True)
    assert sol.success
    E = energy(sol.sol(np.linspace(0.0, 10.0, 400)))
    assert np.max(np.abs(E - energy(y0))) < 1e-8 * (abs(energy(y0)) + m * G * L)
    # and the motion is not trivial: the pendulum swings over (theta grows past pi)
    assert np.max(np.abs(sol.y[0])) > 1.0


def test_linearisation_matches_hand_derivation():
    """At theta = 0: A = [[0, 1], [g/L, -b/(m L^2)]], B = [0, 1/(m L^2)]."""
    m, L, b = 1.3, 0.8, 0.4
    A, B = pend.linearize(pend.xi(m=m, L=L, b=b))
    np.testing.assert_allclose(A, [[0.0, 1.0], [G / L, -b / (m * L**2)]], rtol=1e-14)
    np.testing.assert_allclose(B, [[0.0], [1.0 / (m * L**2)]], rtol=1e-14)


def _lqr_gain(A, B, Q, R):
    P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    return np.linalg.solve(R, B.T @ P)


@pytest.mark.slow
def test_every_plant_is_stabilisable_within_the_torque_limit():
    """LQR (on each plant's own linearisation) with saturation at the torque limit brings every
    state of a grid on |theta|, |theta_dot| <= 2 to the upright equilibrium, for the corners and
    centre of the training box, the in-range test plants and the OOD plant."""
    p = pend.params
    corners = [torch.tensor(c, dtype=torch.float64) for c in itertools.product(*zip(p.low.tolist(), p.high.tolist()))]
    plants = corners + [p.nominal, *p.in_range.values(), *p.ood.values()]
    grid = torch.linspace(-2.0, 2.0, 9, dtype=torch.float64)
    x0 = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    for xi in plants:
        A, B = pend.linearize(xi)
        K = torch.tensor(_lqr_gain(A, B, np.diag([10.0, 1.0]), np.array([[0.01]])))
        r = pend.rollout(lambda x: -x @ K.T, x0, xi, horizon=800)
        final = r.x[-1].norm(dim=-1)
        assert final.max().item() < 1e-3, f"xi={xi.tolist()} not stabilised from some |x0| <= 2"
        assert r.u.abs().max().item() <= float(pend.u_high[0])


def test_torque_limit_is_not_idle():
    """The limit matters: with a fifth of it the heaviest, longest plant cannot be saved from (2, 2)."""
    xi = pend.xi(m=2.0, L=2.0, b=0.2)
    A, B = pend.linearize(xi)
    K = torch.tensor(_lqr_gain(A, B, np.diag([10.0, 1.0]), np.array([[0.01]])))
    weak = float(pend.u_high[0]) / 5
    r = pend.rollout(lambda x: torch.clamp(-x @ K.T, -weak, weak), torch.tensor([[2.0, 2.0]], dtype=torch.float64), xi, horizon=800)
    assert r.x[-1].norm().item() > 1.0
