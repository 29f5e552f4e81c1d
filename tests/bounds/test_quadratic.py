"""Quadratic V recognised from its traced graph: the right S with a sound err, near-misses refused,
the closed forms sound for every S_true within err, and a plain-module 7-D loop gets its rho0."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import systems
from certify.search.bab import BaBSettings
from certify.search.core import CoreSettings
from certify.bounds.closedloop import ClosedLoop
from certify.bounds.intervals import as_box
from certify.bounds.quadratic import (proven_positive_definite, quadratic_above_on_hyperplane, quadratic_form,
                               quadratic_inner_level, quadratic_matrix, quadratic_region_box)
from certify.search.shell import ShellSettings
from certify.search.roa import CLOSED_FORM, CORE, OWN_ELLIPSOID, Quadratic, RoASettings, region_of_attraction
from train import lqr
from train.nets import QuadraticV

D64 = torch.float64
N = 4


class Fn(nn.Module):
    """V(x) = fn(self, x) with the given buffers (float64 unless given as float32) and submodules."""

    def __init__(self, fn, **buffers):
        super().__init__()
        self.fn = fn
        for k, v in buffers.items():
            if isinstance(v, nn.Module):
                self.add_module(k, v)
            else:
                self.register_buffer(k, torch.as_tensor(v))

    def forward(self, x):
        return self.fn(self, x)


def _mats(seed: int = 0, n: int = N):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(n, n, generator=g, dtype=D64)
    L = torch.randn(n + 1, n, generator=g, dtype=D64)
    return A @ A.T + torch.eye(n, dtype=D64), L, torch.rand(n, generator=g, dtype=D64) + 0.1


M, L, d = _mats()
LINEAR = nn.Linear(N, 3, bias=False).double()
SEQ = nn.Sequential(nn.Linear(N, 5, bias=False), nn.Identity())

#: (name, module, true S)
RECOGNISED = [
    ("train QuadraticV", QuadraticV(M), M.float().double()),
    ("certify Quadratic", Quadratic(M), M),
    ("x @ P * x", Fn(lambda s, x: (x @ s.P * x).sum(-1), P=M), M),
    ("|L x|^2", Fn(lambda s, x: ((x @ s.L.T) ** 2).sum(-1), L=L), L.T @ L),
    ("einsum", Fn(lambda s, x: torch.einsum("bi,ij,bj->b", x, s.M, x), M=M), M),
    ("diagonal", Fn(lambda s, x: x.pow(2) @ s.d, d=d), torch.diag(d)),
    ("F.linear square-sum", Fn(lambda s, x: (F.linear(x, s.L) * F.linear(x, s.L)).sum(dim=1), L=L), L.T @ L),
    ("nn.Linear, (N, 1)", Fn(lambda s, x: s.lin(x).square().sum(-1, keepdim=True), lin=LINEAR), LINEAR.weight.T @ LINEAR.weight),
    ("x - zero x0", Fn(lambda s, x: (((x - s.x0) @ s.P) * (x - s.x0)).sum(-1), P=M, x0=torch.zeros(N, dtype=D64)), M),
    ("sum of scaled terms", Fn(lambda s, x: 2 * (x @ s.P * x).sum(-1) + (x[:, :2] ** 2).sum(-1) / 4 - 0.5 * (x[..., 1] * x[..., 1]),
                               P=M), 2 * M + torch.diag(torch.tensor([0.25, -0.25, 0.0, 0.0], dtype=D64))),
    ("norm squared", Fn(lambda s, x: torch.linalg.norm(x @ s.L.T, dim=-1) ** 2, L=L), L.T @ L),
    ("batched matmul", Fn(lambda s, x: (x.unsqueeze(1) @ s.P @ x.unsqueeze(-1)).squeeze(-1), P=M), M),
    ("tril factor", Fn(lambda s, x: torch.matmul(x, torch.tril(s.A)).square().sum(-1), A=L[:N]),
     torch.tril(L[:N]) @ torch.tril(L[:N]).T),
    ("mean (non-dyadic S)", Fn(lambda s, x: (x * x).mean(-1)), torch.eye(N, dtype=D64) / N),
    ("Sequential float32", Fn(lambda s, x: s.seq(x).pow(2).sum(-1), seq=SEQ), SEQ[0].weight.double().T @ SEQ[0].weight.double()),
    ("transposes", Fn(lambda s, x: (x.T * (s.P @ x.T)).sum(0), P=M), M),
]


@pytest.mark.parametrize("name,V,S_true", RECOGNISED, ids=[r[0] for r in RECOGNISED])
def test_quadratic_forms_are_recognised_with_the_right_matrix(name, V, S_true):
    q = quadratic_form(V, N)
    assert q is not None, name
    S = S_true.detach().double().numpy()
    S = 0.5 * (S + S.T)
    np.testing.assert_allclose(q.S, S, rtol=1e-12, atol=1e-14 * np.linalg.norm(S))
    assert np.array_equal(q.S, q.S.T) and 0 <= q.err <= 1e-14 * np.linalg.norm(S)


def test_own_classes_are_exact_and_the_matrix_wrapper_keeps_working():
    """err = 0 for our own classes (the buffer P is S), so the existing figures stay identical."""
    for V in (QuadraticV(M), Quadratic(M)):
        q = quadratic_form(V, N)
        assert q.err == 0.0
        P = V.P.double().numpy()
        assert np.array_equal(q.S, 0.5 * (P + P.T))
        assert np.array_equal(quadratic_matrix(V), q.S)  # n inferred: x @ P only works at width N
    mean = Fn(lambda s, x: (x * x).mean(-1))
    assert quadratic_form(mean, 3).err > 0 and quadratic_matrix(mean, 3) is None  # S = I / 3 is not a float
    assert quadratic_matrix(mean) is None  # any width works: n is not implied


def _cubic(s, x):
    return torch.linalg.norm(x, dim=-1) ** 3


REFUSED = [
    ("+ 1e-3 x0", lambda s, x: (x @ s.P * x).sum(-1) + 1e-3 * x[..., 0]),
    ("+ tanh", lambda s, x: (x @ s.P * x).sum(-1) + torch.tanh(x).pow(2).sum(-1)),
    ("|x|^3", _cubic),
    ("abs cubed", lambda s, x: (x.abs() ** 3).sum(-1)),
    ("+ constant", lambda s, x: (x @ s.P * x).sum(-1) + 0.5),
    ("nonzero x0", lambda s, x: (((x - s.x1) @ s.P) * (x - s.x1)).sum(-1)),
    ("1-norm squared", lambda s, x: torch.norm(x, p=1, dim=-1) ** 2),
    ("abs", lambda s, x: (x.abs() * x.abs()).sum(-1)),
    ("quartic", lambda s, x: (x @ s.P * x).sum(-1) ** 2),
    ("relu", lambda s, x: torch.relu(x @ s.P).pow(2).sum(-1)),
    ("mixes rows", lambda s, x: (x * x.flip(0)).sum(-1)),
    ("whole batch", lambda s, x: (x * x).sum() * torch.ones(x.shape[0])),
    ("matrix output", lambda s, x: x @ s.P * x),
    ("float32 cast", lambda s, x: (x @ s.P * x).sum(-1).float()),
    ("float32 sum", lambda s, x: (x @ s.P * x).sum(-1, dtype=torch.float32)),
    ("division by x", lambda s, x: (x ** 3).sum(-1) / x[:, 0]),
    ("batch-size hack", lambda s, x: (x.reshape(2, -1) ** 2).sum(-1)),
]


@pytest.mark.parametrize("name,fn", REFUSED, ids=[r[0] for r in REFUSED])
def test_near_misses_are_not_taken_for_quadratic_forms(name, fn):
    V = Fn(fn, P=M, x1=torch.tensor([0.0, 1e-3, 0.0, 0.0], dtype=D64))
    assert quadratic_form(V, N) is None, name


def test_tampered_subclass_is_refused():
    class Tampered(QuadraticV):
        def forward(self, x):
            return super().forward(x) - 1.0

    assert quadratic_form(Tampered(M), N) is None


def test_a_buffer_changed_in_place_is_a_new_form():
    from certify.bounds.graph import BoundGraph

    V = Quadratic(M.clone())
    g = BoundGraph(V)
    assert np.array_equal(quadratic_form(g, N).S, M.numpy())
    with torch.no_grad():
        V.P.mul_(2.0)
    assert np.array_equal(quadratic_form(g, N).S, 2 * M.numpy())


def _random_module(seed: int, n: int, kind: int) -> nn.Module:
    g = torch.Generator().manual_seed(seed)
    k = 1 + seed % 3
    Lr = torch.randn(k, n, generator=g, dtype=D64) * 10.0 ** torch.randint(-3, 3, (1,), generator=g).item()
    Mr = torch.randn(n, n, generator=g, dtype=D64)
    dr = torch.rand(n, generator=g, dtype=D64) / 3.0
    forms = [
        lambda s, x: ((x @ s.L.T) ** 2).sum(-1) + 0.1 * (x @ s.M * x).sum(-1),
        lambda s, x: torch.einsum("bi,ij,bj->b", x, s.M, x) / 7.0 + x.pow(2) @ s.d,
        lambda s, x: (F.linear(x, s.L).square().mean(-1, keepdim=True) * 3.0 - (x[:, :1] * x[:, -1:]) / 3.0),
    ]
    return Fn(forms[kind], L=Lr, M=Mr, d=dr)


@pytest.mark.slow
@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6), kind=st.integers(0, 2))
def test_recognised_forms_enclose_the_float64_values(seed, n, kind):
    """|V64(x) - x^T S x| <= err |x|^2 + (the float64 rounding of both sides) at random states."""
    V = _random_module(seed, n, kind)
    q = quadratic_form(V, n)
    assert q is not None
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(256, n, generator=g, dtype=D64) * 10.0 ** torch.randint(-3, 3, (256, 1), generator=g)
    with torch.no_grad():
        v = V(x).reshape(-1)
    S = torch.as_tensor(q.S)
    xs = ((x @ S) * x).sum(-1)
    sq = (x * x).sum(-1)
    # the rounding of either evaluation is a few eps times the size of its terms
    scale = sq * (torch.linalg.matrix_norm(S, 2) + V.L.norm() ** 2 + V.M.norm() + V.d.norm() + 1.0)
    assert bool(((v - xs).abs() <= q.err * sq + 1e-13 * scale).all())


# ---- the closed forms with err > 0 are sound for every S_true within err ----------------------------
def _spd(n: int, gen: torch.Generator, cond: float = 20.0) -> np.ndarray:
    Q, _ = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=D64))
    ev = torch.logspace(0, math.log10(cond), n, dtype=D64)
    return ((Q * ev) @ Q.T).numpy()


def _within(S: np.ndarray, err: float, gen: torch.Generator) -> list[np.ndarray]:
    """S_true candidates with |S_true - S|_2 <= err: the two extremes and random ones."""
    n = S.shape[0]
    out = [S - err * np.eye(n), S + err * np.eye(n)]
    for _ in range(4):
        E = torch.randn(n, n, generator=gen, dtype=D64).numpy()
        E = 0.5 * (E + E.T)
        out.append(S + err * E / np.linalg.norm(E, 2))
    return out


def test_positive_definite_check_accounts_for_err():
    M5 = np.diag([0.5, 1.0, 2.0])
    assert proven_positive_definite(M5, 2.0, err=0.4)
    assert not proven_positive_definite(M5, 2.0, err=0.5)  # M5 - 0.5 e_1 e_1^T is singular


@pytest.mark.parametrize("n", [2, 5])
def test_inner_level_with_err_is_an_inclusion_for_every_S_true(n):
    gen = torch.Generator().manual_seed(n)
    S, P, c = _spd(n, gen), _spd(n, gen, cond=100.0), 0.3
    err = 0.05 * float(np.linalg.eigvalsh(S).min())
    rho0 = quadratic_inner_level(S, P, c, err)
    assert rho0 is not None
    for S_true in _within(S, err, gen):  # c S_true - rho0 P >= 0: {x^T S_true x <= rho0} inside {x^T P x <= c}
        assert float(np.linalg.eigvalsh(c * S_true - rho0 * P).min()) >= 0
    # ignoring err would claim a level that is false for S_true = S - err I
    rho_plain = quadratic_inner_level(S, P, c)
    assert float(np.linalg.eigvalsh(c * (S - err * np.eye(n)) - rho_plain * P).min()) < 0


def test_hyperplane_and_region_box_with_err_hold_for_every_S_true():
    gen = torch.Generator().manual_seed(7)
    n, b, rho = 4, 0.6, 0.05
    S = _spd(n, gen)
    err = 0.1 * float(np.linalg.eigvalsh(S).min())
    for dd in range(n):
        mins = [b * b / np.linalg.inv(St)[dd, dd] for St in _within(S, err, gen)]  # min x^T S_true x on x_d = b
        for level in np.linspace(0.5, 1.0, 21) * min(mins):
            if quadratic_above_on_hyperplane(S, dd, b, level, err):
                assert level < min(mins)
        assert not quadratic_above_on_hyperplane(S, dd, b, 1.001 * mins[0], err)  # beyond the worst S_true
    dom = as_box(-torch.ones(n, dtype=D64), torch.ones(n, dtype=D64))
    box = quadratic_region_box(S, rho, dom, err)
    assert box is not None
    for S_true in _within(S, err, gen):  # the box holds the widest {x^T S_true x <= rho}
        h = np.sqrt(rho * np.diag(np.linalg.inv(S_true)))
        assert bool((box.hi.numpy() >= h).all() and (box.lo.numpy() <= -h).all())


# ---- the "must show": a 7-D quadratic-V loop written as plain modules -----------------------
class PlainV(nn.Module):
    def __init__(self, L):
        super().__init__()
        self.register_buffer("L", torch.as_tensor(L, dtype=torch.float32))

    def forward(self, x):
        return ((x @ self.L.T) ** 2).sum(-1)


#: box budgets (branch-and-bound, the shell proof, the core), so what is proven does not depend on the
#: machine's speed; the time limits are a safety net only (the whole search: half a minute here)
TINY = RoASettings(
    bab=BaBSettings(time_limit=300.0, batch_size=1024, n_samples=256, max_boxes=20_000),
    n_samples=512, n_starts=2, ipopt_iter=20, face_samples=16, gap_tol=0.05, max_bisections=1,
    time_budget=600.0, surface_samples=128, volume_samples=1000, sim_samples=8, sim_horizon=100, rho0_tries=1,
    shell=ShellSettings(max_boxes=750, time_limit=300.0), core=CoreSettings(time_budget=600.0),
)


@pytest.mark.slow
def test_plain_module_car_lqr_gets_its_rho0_in_closed_form():
    """Car LQR as plain modules (V = |L x|^2, L = chol(S)^T; pi = nn.Linear with the trim as bias):
    before graph recognition, rho0 (hence everything) was not proven; now the closed form proves it."""
    s = systems.get("car")
    xi = s.params.nominal.to(D64)
    K, S = lqr.design(s, xi)
    V = PlainV(np.linalg.cholesky(S).T)
    pi = nn.Linear(s.n_x, K.shape[0])
    with torch.no_grad():
        pi.weight.copy_(torch.as_tensor(-K))
        pi.bias.copy_(s.u_eq(xi))
    cl = ClosedLoop(s, V, pi, xi)
    q = quadratic_form(cl)
    Lf = V.L.double().numpy()
    np.testing.assert_allclose(q.S, Lf.T @ Lf, rtol=1e-12, atol=1e-14)
    assert 0 < q.err < 1e-12 * np.linalg.norm(q.S)
    r = region_of_attraction(cl, settings=TINY)
    assert r.status == "verified" and r.rho0 is not None and r.rho0 > 0
    assert r.inner.status == "verified" and r.inner.method in (CLOSED_FORM, OWN_ELLIPSOID, CORE)
    # {V <= rho0} lies in the proven ellipsoid: check at its worst points (sampled, in float64)
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(4096, s.n_x, generator=gen, dtype=D64)
    Lq = np.linalg.cholesky(q.S - q.err * np.eye(s.n_x))
    x = torch.as_tensor(np.linalg.solve(Lq.T, (u / u.norm(dim=-1, keepdim=True)).numpy().T).T) * math.sqrt(r.rho0)
    assert bool((copy.deepcopy(V).double()(x) <= r.rho0 * (1 + 1e-9)).all())
    ell = r.core if r.inner.method == CORE else r.local  # the ellipsoid rho0 was proven in
    assert bool((ell.W(x) <= ell.c).all())
