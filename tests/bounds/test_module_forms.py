"""Modules as people write them: transposes of parameters (.T, .t(), transpose, torch.transpose),
a matrix built from parameters and ``torch.eye(x.shape[1], dtype=x.dtype)``, keepdim outputs; a
quadratic V is recognised however its matrix is computed, and where it is not, the reason is given."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import systems
from certify.api import closed_loop
from certify.bounds.graph import BoundGraph, UnsupportedOperation
from certify.bounds.intervals import Interval
from certify.bounds.quadratic import quadratic_form, why_not_quadratic

R0 = torch.tensor([[2.0, 0.5], [0.0, 1.5]], dtype=torch.float64)
FORMS = {
    "attr_T": lambda R: R.T @ R,
    "method_t": lambda R: R.t() @ R,
    "method_transpose": lambda R: R.transpose(0, 1) @ R,
    "torch_transpose": lambda R: torch.transpose(R, 0, 1) @ R,
    "torch_t": lambda R: torch.t(R) @ R,
}


class QuadV(nn.Module):
    def __init__(self, form, eye: bool):
        super().__init__()
        self.R = nn.Parameter(R0.clone())
        self.form, self.eye = form, eye

    def forward(self, x):
        P = self.form(self.R)
        if self.eye:
            P = 1e-3 * torch.eye(x.shape[1], dtype=x.dtype) + P
        return ((x @ P) * x).sum(-1, keepdim=True)


@pytest.mark.parametrize("eye", [False, True])
@pytest.mark.parametrize("name", sorted(FORMS))
def test_a_quadratic_v_is_recognised_however_its_matrix_is_computed(name, eye):
    V = QuadV(FORMS[name], eye)
    cl = closed_loop(V, nn.Linear(2, 1).double(), systems.get("pendulum"), systems.get("pendulum").params.nominal)
    q = quadratic_form(cl)
    want = (R0.T @ R0).numpy() + (1e-3 * np.eye(2) if eye else 0)
    assert q is not None and np.abs(q.S - want).max() <= 1e-15 and q.err <= 1e-15
    assert why_not_quadratic(cl) is None


def test_the_reason_is_given_when_v_is_not_quadratic():
    class Quartic(nn.Module):
        def forward(self, x):
            return (x ** 4).sum(-1)

    class Tanh(nn.Module):
        def forward(self, x):
            return torch.tanh(x).pow(2).sum(-1)

    assert "degree" in why_not_quadratic(Quartic(), 3)
    assert "tanh" in why_not_quadratic(Tanh(), 3)


def test_a_transpose_of_a_bounded_value_is_refused_naming_it():
    class Bad(nn.Module):
        def forward(self, x):
            return (x.transpose(0, 1) ** 2).sum(0)

    with pytest.raises(UnsupportedOperation, match="transpose"):
        BoundGraph(Bad())(Interval(-torch.ones(4, 2, dtype=torch.float64), torch.ones(4, 2, dtype=torch.float64)))
