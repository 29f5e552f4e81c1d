"""Bring-your-own models: an L1 Lyapunov form with LeakyReLU layers and a clamped controller,
written as plain torch modules (not project classes), go through certify.certify; whatever it
concludes must be consistent with the true closed loop. Unsupported operations are named."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

import systems
from certify.bounds.closedloop import ClosedLoop
from certify import UnsupportedOperation, certify
from certify.bounds.intervals import as_box
from certify.search.roa import converges
from tests.helpers.certificates import BOX, SMALL, U_BOUNDS
from train import lqr

D64 = torch.float64


class L1Lyapunov(nn.Module):
    """V(x) = |phi(x) - phi(0)|_1 + |(eps I + R^T R) x|_1, phi a LeakyReLU network."""

    def __init__(self, R: torch.Tensor, eps: float = 0.1):
        super().__init__()
        torch.manual_seed(0)
        self.phi = nn.Sequential(nn.Linear(2, 8), nn.LeakyReLU(0.1), nn.Linear(8, 4))
        with torch.no_grad():
            for p in self.phi.parameters():
                p.mul_(0.05)
        self.register_buffer("M", eps * torch.eye(2) + R.T @ R)
        self.register_buffer("zero", torch.zeros(2))

    def forward(self, x):
        return (self.phi(x) - self.phi(self.zero)).abs().sum(-1) + (x @ self.M.T).abs().sum(-1)


class ClampedLinear(nn.Module):
    def __init__(self, K: torch.Tensor, limit: float):
        super().__init__()
        self.register_buffer("K", K)
        self.limit = limit

    def forward(self, x):
        return torch.clamp(-(x @ self.K.T), -self.limit, self.limit)


@pytest.fixture(scope="module")
def byo():
    s = systems.get("pendulum")
    xi = s.xi(m=3, L=1, b=1)
    K, S = lqr.design(s, xi)
    R = torch.as_tensor(np.linalg.cholesky(S).T, dtype=torch.float32)
    V, pi = L1Lyapunov(R), ClampedLinear(torch.as_tensor(K, dtype=torch.float32), 40.0)
    cert = certify(V, pi, s, xi, box=BOX, u_bounds=U_BOUNDS, settings=SMALL)
    return s, xi, V, pi, cert


@pytest.mark.slow
def test_l1_lyapunov_certificate_is_consistent_with_simulation(byo):
    s, xi, V, pi, cert = byo
    ev = cert.evidence("roa.rho")
    assert ev in ("verified", "undecided", "falsified")
    lo, hi = torch.tensor(BOX[0], dtype=D64), torch.tensor(BOX[1], dtype=D64)
    if ev == "verified":
        s40 = dataclasses.replace(s, u_low=torch.tensor([-40.0], dtype=D64), u_high=torch.tensor([40.0], dtype=D64))
        x = lo + (hi - lo) * torch.rand(20000, 2, generator=torch.Generator().manual_seed(5), dtype=D64)
        with torch.no_grad():
            x0 = x[V.to(D64)(x) <= cert.value("roa.rho")][:64]
        assert x0.shape[0] > 0
        assert bool(converges(ClosedLoop(s40, None, pi, xi), x0, horizon=800, radius=0.05, domain=as_box(lo, hi)).all())
    for w in cert.counterexamples:  # every stored witness is a real state of the box
        x = torch.tensor(w["x"], dtype=D64)
        assert bool(((x >= lo - 1e-12) & (x <= hi + 1e-12)).all())


def test_unsupported_operation_is_named():
    class Sorted(nn.Module):
        def forward(self, x):
            return torch.sort(x, dim=-1).values.sum(-1)

    s = systems.get("pendulum")
    with pytest.raises(UnsupportedOperation, match="sort"):
        certify(Sorted(), ClampedLinear(torch.zeros(1, 2), 1.0), s, s.params.nominal, settings=SMALL)
