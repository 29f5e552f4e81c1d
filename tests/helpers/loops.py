"""Small hand-made closed loops: V = x^T P x and pi = -K x as plain torch modules, the bounding box
of an ellipse, the pendulum's LQR loop as a task checkpoint, and a linear family whose
Proposition 2 margins have closed forms."""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import torch
from torch import nn

import systems
from certify.search.margins import MarginSettings
from systems._base import ParamSpace, System, as_vector
from train import lqr
from train.checkpoint import Checkpoint

D64 = torch.float64


class Quadratic(nn.Module):
    """V(x) = x^T P x."""

    def __init__(self, P):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(P, dtype=D64))

    def forward(self, x):
        return (x @ self.P * x).sum(-1)


class Linear(nn.Module):
    """pi(x) = -K x."""

    def __init__(self, K):
        super().__init__()
        self.register_buffer("minus_KT", -torch.as_tensor(K, dtype=D64).T)

    def forward(self, x):
        return x @ self.minus_KT


def ellipse_box(P, rho, pad=1.02):
    """The bounding box of {x^T P x <= rho}: half-widths sqrt(rho (P^-1)_ii)."""
    half = torch.as_tensor(np.sqrt(rho * np.diag(np.linalg.inv(P))) * pad, dtype=D64)
    return -half, half


def task_checkpoint(d):
    """The pendulum's LQR loop at m = 3, L = 1, b = 1 as a task checkpoint in folder d."""
    s = systems.get("pendulum")
    xi = s.xi(m=3, L=1, b=1)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    Checkpoint(V=V, D=None, pi=pi, system=s, xi=xi, meta={"method": "lqr", "seed": 0}).save(d / "task.pt")
    return d / "task.pt"


# ---- a linear family with closed-form margins (tests/search/test_margins.py) ---------------------
#: the gain of pi = -K x
K = np.array([[6.0, 3.0]])
A_MEAN, B_MEAN = 2.0, 0.6  # the mean of U[1, 3] and U[0.2, 1.0]


#: Proposition 2's settings for this family
MARGINS = MarginSettings(n_samples=2048, time_limit=20.0, max_boxes=100_000, rel_tol=0.01)


def linear_family():
    """xdot = (x2, a x1 - b x2 + u), xi = (a, b) ~ U[1, 3] x U[0.2, 1]; f is linear in xi, so the
    3-node Gauss rule gives fbar exactly: (x2, 2 x1 - 0.6 x2 + u)."""
    def dynamics(x, u, xi, ops):
        x1, x2 = x
        (v,) = u
        a, b = xi
        return [x2, a * x1 - b * x2 + v]

    params = ParamSpace(names=("a", "b"), units=("1/s^2", "1/s"), nominal=as_vector([A_MEAN, B_MEAN]),
                        low=as_vector([1.0, 0.2]), high=as_vector([3.0, 1.0]))
    return System(name="linear2", description="linear test family", state_names=("x1", "x2"), state_units=("", ""),
                  input_names=("v",), input_units=("",), params=params, box=(as_vector([-2.0, -3.0]), as_vector([2.0, 3.0])),
                  u_low=as_vector([-1e6]), u_high=as_vector([1e6]), dt=0.01, horizon=100, dynamics=dynamics,
                  trim=lambda xi: torch.zeros(*xi.shape[:-1], 1, dtype=xi.dtype))


def closed_form(xi_new):
    """True eta0, c_delta, L_V, eps_delta for V = x^T P x, A_bar_cl^T P + P A_bar_cl = -I."""
    Abar = np.array([[0.0, 1.0], [A_MEAN - K[0, 0], -B_MEAN - K[0, 1]]])
    P = sla.solve_continuous_lyapunov(Abar.T, -np.eye(2))
    Delta = np.array([[0.0, 0.0], [xi_new[0] - A_MEAN, -(xi_new[1] - B_MEAN)]])
    M = P @ Delta + Delta.T @ P  # grad V . delta = x^T M x, homogeneous: the ball does not matter
    verts = np.array([[sx * 2.0, sy * 3.0] for sx in (-1, 1) for sy in (-1, 1)])
    return P, {
        "eta0": 1.0,
        "c_delta": float(np.abs(np.linalg.eigvalsh(M)).max()),
        "L_V": float(np.linalg.norm(2 * verts @ P, axis=1).max()),  # convex: the max is at a vertex
        "eps_delta": float(np.linalg.norm(verts @ Delta.T, axis=1).max()),
    }
