"""Soundness of the centred jets (certify.bounds.jets.centred and the checker's check_arith.centred).

Inside ``centred`` every node's value over a box is intersected with its mean-value form about a
point of the box. A wrong pairing of rows or a wrong centre would give enclosures that miss true
values, so these tests sample states in random boxes of every plant's closed loop and check that
the value, the Jacobian and the Hessian of f_cl at each sample lie in the centred enclosures (both
arithmetics), that the centred ones are no wider than the plain ones, that they are narrower where
correlated terms add up (the quadrotor's total thrust), that an op moving the batch axis ends the
narrowing, and that a planted mispairing of rows is caught by the same sampling.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import systems
from certify import check
from certify.kernels import arith as check_arith
from certify.bounds import jets as jets_mod
from certify.api import closed_loop
from certify.kernels.arith import Iv
from certify.bounds.intervals import Interval
from certify.bounds.jets import Jet, NotSmooth, centred
from train import lqr

D64 = torch.float64


def _loop(name: str):
    s = systems.get(name)
    pi, V = lqr.controller(s, s.params.nominal, design_xi=s.params.nominal)
    return closed_loop(V, pi, s, s.params.nominal), V, pi


def _boxes(cl, n: int, rel: float, seed: int) -> tuple[Interval, torch.Tensor]:
    """n random boxes inside (rel x) the loop's state box, and a random point of each."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = (b.reshape(-1).to(D64) for b in (cl.box.lo, cl.box.hi))
    c = 0.3 * (lo + (hi - lo) * torch.rand(n, lo.numel(), generator=g, dtype=D64))  # (inputs mostly unsaturated)
    half = 0.5 * rel * (hi - lo) * torch.rand(n, lo.numel(), generator=g, dtype=D64)
    X = Interval(torch.maximum(c - half, lo), torch.minimum(c + half, hi))
    p = X.lo + (X.hi - X.lo) * torch.rand(n, lo.numel(), generator=g, dtype=D64)
    return X, p


def _samples(X: Interval, k: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(k, *X.shape, generator=g, dtype=D64)
    corners = torch.where(torch.rand(k, *X.shape, generator=g) < 0.5, X.lo, X.hi)
    return torch.cat([X.lo + (X.hi - X.lo) * r, corners]).clamp(X.lo, X.hi)  # (2k, B, n)


def _derivatives(cl, x: torch.Tensor):
    """f_cl, Df_cl, D2f_cl at float64 states x (m, n), by autograd."""
    f1 = lambda y: cl.f64(y.unsqueeze(0)).squeeze(0)  # noqa: E731
    J = torch.func.vmap(torch.func.jacrev(f1))(x)
    H = torch.func.vmap(torch.func.jacrev(torch.func.jacrev(f1)))(x)
    return cl.f64(x), J, H


def _inside(lo, hi, v, rel: float = 1e-9) -> bool:
    """v in [lo, hi] up to autograd's own float64 rounding (relative to the enclosure's size)."""
    tol = rel * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    return bool(((lo - tol <= v) & (v <= hi + tol)).all())


@pytest.mark.parametrize("name", ["pendulum", "car", "uav", "pvtol"])
@pytest.mark.parametrize("rel", [0.02, 0.3])
def test_centred_jets_enclose_samples_and_are_no_wider(name, rel):
    cl, _, _ = _loop(name)
    X, p = _boxes(cl, 12, rel, seed=3)
    B = X.shape[0]
    try:  # second order where no input saturates in a box, else values and (Clarke) Jacobians
        P = cl.f(Jet.seed(X, 2))
        order = 2
    except NotSmooth:
        P, order = cl.f(Jet.seed(X, 1)), 1
    with centred(X, p, order) as xj:
        F = cl.f(xj)
    xs = _samples(X, 24, seed=4)
    f, J, H = _derivatives(cl, xs.reshape(-1, X.shape[-1]))
    f, J, H = (t.reshape(xs.shape[0], B, *t.shape[1:]).numpy() for t in (f, J, H))
    pairs = [(F.val, P.val, f), (F.grad, P.grad, J)] + ([(F.hess, P.hess, H)] if order == 2 else [])
    for enc, plain, true in pairs:
        lo, hi = enc.lo[:B], enc.hi[:B]
        assert _inside(lo.numpy(), hi.numpy(), true)
        assert bool((hi - lo <= (plain.hi - plain.lo) * (1 + 1e-9) + 1e-12).all())


def test_the_quadrotor_total_thrust_gets_the_range_of_the_sum():
    """Four rotor commands affine in x add up to a thrust whose centred range is that of the sum: the
    Hessian enclosure of the velocity rows narrows (it carries T / m)."""
    cl, _, _ = _loop("uav")
    X, _ = _boxes(cl, 4, 0.05, seed=5)
    p = X.mid
    with centred(X, p, 2) as xj:
        Hc = cl.f(xj).hess[:4]
    Hp = cl.f(Jet.seed(X, 2)).hess
    rows = slice(6, 9)  # vx, vy, vz
    wc = (Hc.hi - Hc.lo)[:, rows].sum()
    wp = (Hp.hi - Hp.lo)[:, rows].sum()
    assert float(wc) < 0.6 * float(wp)


def test_an_op_on_the_batch_axis_ends_the_narrowing():
    """Summing over the batch axis inside the context mixes boxes: from there on nothing is narrowed
    (a later node equals the plain evaluation), and the enclosures still hold the true values."""
    X = Interval(torch.tensor([[0.0, 1.0], [2.0, 3.0]], dtype=D64), torch.tensor([[0.5, 1.5], [2.5, 3.5]], dtype=D64))
    p = X.mid

    def fn(x):
        a = x[:, 0] * x[:, 1]
        tot = a.sum(0)  # touches the batch axis
        return (x[:, 0] - x[:, 1]) * (x[:, 0] + x[:, 1]) + tot * 0.0

    with centred(X, p, 1) as xj:
        Fc = fn(xj)
    assert not jets_mod._CENTRING  # the context closed
    F = fn(Jet.seed(X, 1))
    assert torch.equal(Fc.val.lo[:2], F.val.lo) and torch.equal(Fc.val.hi[:2], F.val.hi)


def test_a_mispaired_centre_is_caught_by_the_samples(monkeypatch):
    """A planted bug: each box narrowed about the next box's centre. The containment test above
    fails on it (the sampling has power)."""
    orig = jets_mod._tighten

    def wrong(val, grad):
        ctx = jets_mod._CENTRING[-1]
        B = ctx.B
        if val.ndim >= 1 and val.shape[0] == 2 * B:
            perm = torch.cat([torch.roll(torch.arange(B), 1), B + torch.roll(torch.arange(B), 1)])
            val = Interval(val.lo.clone(), val.hi.clone())
            val.lo[B:], val.hi[B:] = val.lo[perm[B:]], val.hi[perm[B:]]
        return orig(val, grad)

    monkeypatch.setattr(jets_mod, "_tighten", wrong)
    cl, _, _ = _loop("uav")
    X, p = _boxes(cl, 12, 0.3, seed=3)
    with centred(X, p, 1) as xj:
        F = cl.f(xj)
    xs = _samples(X, 24, seed=4)
    f = cl.f64(xs.reshape(-1, X.shape[-1])).reshape(xs.shape[0], 12, -1).numpy()
    assert not _inside(F.val.lo[:12].numpy(), F.val.hi[:12].numpy(), f)


@pytest.mark.parametrize("name", ["pendulum", "uav", "pvtol"])
def test_the_checkers_centred_jets_enclose_samples(name):
    """The checker's own copy (numpy arithmetic): values, gradients and Hessians of f_cl contain the
    sampled ones and are no wider than its plain jets."""
    cl, V, pi = _loop(name)
    s = cl.system
    loop = check.Loop(s, check.network(V, "V"), check.network(pi, "pi"), s.params.nominal.numpy(),
                      (s.u_low.double().numpy(), s.u_high.double().numpy()))
    X, p = _boxes(cl, 8, 0.3, seed=6)
    Xi = Iv(X.lo.numpy(), X.hi.numpy())
    B = X.shape[0]
    try:
        P, order = loop.f(check_arith.Jet.seed(Xi, 2)), 2
    except check_arith.Kink:
        P, order = loop.f(check_arith.Jet.seed(Xi, 1)), 1
    with check_arith.centred(Xi, p.numpy(), order) as xj:
        F = loop.f(xj)
    xs = _samples(X, 16, seed=7)
    f, J, H = _derivatives(cl, xs.reshape(-1, X.shape[-1]))
    f, J, H = (t.reshape(xs.shape[0], B, *t.shape[1:]).numpy() for t in (f, J, H))
    for enc, plain, true in [(F.v, P.v, f), (F.g, P.g, J)] + ([(F.h, P.h, H)] if order == 2 else []):
        lo, hi = enc.lo[:B], enc.hi[:B]
        assert _inside(lo, hi, true)
        assert bool((hi - lo <= (plain.hi - plain.lo) * (1 + 1e-9) + 1e-12).all())


def test_the_checkers_narrowing_is_active():
    """The checker's copy narrows too (its loop's constant xi, indexed on its only axis, must not end
    the narrowing): the quadrotor's velocity rows of the Hessian, as in the search's test."""
    cl, V, pi = _loop("uav")
    s = cl.system
    loop = check.Loop(s, check.network(V, "V"), check.network(pi, "pi"), s.params.nominal.numpy(),
                      (s.u_low.double().numpy(), s.u_high.double().numpy()))
    X, _ = _boxes(cl, 4, 0.05, seed=5)
    Xi = Iv(X.lo.numpy(), X.hi.numpy())
    with check_arith.centred(Xi, X.mid.numpy(), 2) as xj:
        Hc = loop.f(xj).h
    Hp = loop.f(check_arith.Jet.seed(Xi, 2)).h
    wc = (Hc.hi[:4] - Hc.lo[:4])[:, 6:9].sum()
    wp = (Hp.hi - Hp.lo)[:, 6:9].sum()
    assert wc < 0.6 * wp
