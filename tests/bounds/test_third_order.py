"""Soundness of the third-order jets (certify.bounds.jets: ``Jet.third``, the mean-value form of the Hessian).

Every rule that builds a third derivative (sums, products, the chain rule of each smooth function,
linear maps, indexing and reshaping) is checked against torch's own third derivatives at sampled
points of random boxes: for each function alone on a nonlinear inner map, for random tanh and
sigmoid networks, and for every plant's closed loop (LQR and the Reptile-adapted UAV's tanh network),
plain and centred; a planted error in one rule is caught by the same sampling.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import systems
from certify.api import closed_loop
from certify.bounds.closedloop import ClosedLoop
from certify.search.decrease import Decrease
from certify.bounds.graph import BoundGraph
from certify.bounds.intervals import Interval
from certify.bounds.jets import Jet, NotSmooth, centred
from certify.kernels.quadform import P_of_record
from certify.bounds.ops import REGISTRY
from certify.search.shell import ShellProblem
from train import lqr
from train.nets import QuadraticV
from tests.helpers import COMMITTED, committed

D64 = torch.float64


def _inside(iv: Interval, v: torch.Tensor, rel: float = 1e-9) -> bool:
    """v in iv (broadcast over the leading sample axis), up to autograd's own float64 rounding."""
    lo, hi = iv.lo.numpy(), iv.hi.numpy()
    tol = rel * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    v = v.detach().numpy()
    return bool(((lo - tol <= v) & (v <= hi + tol)).all())


def _derivs(f, x: torch.Tensor):
    """f and its first three derivatives at the points x (m, n) (f: (n,) -> (k,)), by forward-mode
    autograd (nested reverse mode through a 12-state plant is ~1000x slower and holds GBs)."""
    d1 = torch.func.jacfwd(f)
    d2 = torch.func.jacfwd(d1)
    d3 = torch.func.jacfwd(d2)
    return [torch.func.vmap(g)(x) for g in (f, d1, d2, d3)]


def _samples(X: Interval, k: int, seed: int) -> torch.Tensor:
    """(k, B, n): uniform points and corners of each box."""
    g = torch.Generator().manual_seed(seed)
    r = torch.rand(k, *X.shape, generator=g, dtype=D64)
    corners = torch.where(torch.rand(k, *X.shape, generator=g) < 0.5, X.lo, X.hi)
    return torch.cat([X.lo + (X.hi - X.lo) * r, corners])


def _encloses(F: Jet, f, X: Interval, seed: int = 0, k: int = 16) -> bool:
    """Every sampled value and derivative of f (per point: (n,) -> (m,)) inside F's parts over X (B, n)."""
    xs = _samples(X, k, seed)
    B, n = X.shape
    parts = _derivs(f, xs.reshape(-1, n))
    ok = True
    for enc, true in zip((F.val, F.grad, F.hess, F.third), parts):
        true = true.reshape(xs.shape[0], B, *true.shape[1:])
        ok &= _inside(enc, true)
    return ok


def _random_boxes(n: int, B: int, seed: int, scale: float = 1.0, width: float = 0.3) -> Interval:
    g = torch.Generator().manual_seed(seed)
    c = scale * (2 * torch.rand(B, n, generator=g, dtype=D64) - 1)
    h = width * torch.rand(B, n, generator=g, dtype=D64)
    return Interval(c - h, c + h)


UNARY = {
    "tanh": (torch.tanh, lambda j: j.tanh(), 1.0),
    "sigmoid": (torch.sigmoid, lambda j: j.sigmoid(), 1.0),
    "exp": (torch.exp, lambda j: j.exp(), 1.0),
    "sin": (torch.sin, lambda j: j.sin(), 2.0),
    "cos": (torch.cos, lambda j: j.cos(), 2.0),
    "tan": (torch.tan, lambda j: j.tan(), 0.4),
    "square": (torch.square, lambda j: j.square(), 1.0),
    "cube": (lambda t: t**3, lambda j: j**3, 1.0),
    "pow4": (lambda t: t**4, lambda j: j**4, 1.0),
    "softplus": (torch.nn.functional.softplus, lambda j: j.softplus(), 2.0),
}


@pytest.mark.parametrize("name", sorted(UNARY))
def test_each_function_third_derivative_encloses_autograd(name):
    """phi(u(x)) with u(x) = a.x + x_0 x_1 / 2 (a nonzero gradient and Hessian, so every term of the
    chain rule is exercised) on random boxes in 3-D."""
    f_t, f_j, scale = UNARY[name]
    a = torch.tensor([0.7, -0.4, 0.9], dtype=D64)

    def inner(x):
        return (x * a).sum(-1) + 0.5 * x[..., 0] * x[..., 1]

    X = _random_boxes(3, 24, seed=1, scale=0.5 * scale, width=0.2 * scale)
    F = f_j(_inner_jet(Jet.seed(X, 3), a))
    assert F.third is not None and F.third.shape == (24, 3, 3, 3)
    assert _encloses(F.unsqueeze(-1), lambda x: f_t(inner(x)).reshape(1), X)


def _inner_jet(x: Jet, a: torch.Tensor) -> Jet:
    return x.linear(a.unsqueeze(0)).squeeze(-1) + 0.5 * (x[..., 0] * x[..., 1])


def test_reciprocal_and_sqrt_away_from_zero():
    a = torch.tensor([0.3, 0.2, -0.1], dtype=D64)
    X = _random_boxes(3, 24, seed=2, scale=0.5, width=0.1)

    def u(x):
        return 2.0 + (x * a).sum(-1) + 0.5 * x[..., 0] * x[..., 1]

    uj = _inner_jet(Jet.seed(X, 3), a) + 2.0
    for Fj, ft in ((uj.reciprocal(), lambda x: 1.0 / u(x)), (uj.sqrt(), lambda x: torch.sqrt(u(x))),
                   (Jet.seed(X, 3)[..., 0] / uj, lambda x: x[..., 0] / u(x))):
        assert _encloses(Fj.unsqueeze(-1), lambda x, ft=ft: ft(x).reshape(1), X)


@pytest.mark.parametrize("act", [torch.nn.Tanh, torch.nn.Sigmoid, torch.nn.Softplus])
@pytest.mark.parametrize("seed", [0, 1])
def test_random_networks(act, seed):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), act(), torch.nn.Linear(16, 8), act(), torch.nn.Linear(8, 3)).to(D64)
    net.requires_grad_(False)
    g = BoundGraph(net)
    X = _random_boxes(4, 16, seed=seed, scale=1.0, width=0.15)
    F = g(Jet.seed(X, 3))
    assert _encloses(F, lambda x: net(x.unsqueeze(0)).squeeze(0), X)


def _lqr_loop(name: str, time: str = "continuous") -> ClosedLoop:
    s = systems.get(name)
    pi, V = lqr.controller(s, s.params.nominal, design_xi=s.params.nominal)
    return closed_loop(V, pi, s, s.params.nominal, time=time)


def _reptile_uav(V: torch.nn.Module | None = None) -> ClosedLoop:

    ck = committed("uav_reptile")
    return ClosedLoop(ck.system, ck.V if V is None else V, ck.pi, ck.xi)


def _near_zero_boxes(cl: ClosedLoop, B: int, rel: float, seed: int) -> Interval:
    """Boxes near the equilibrium (inputs unsaturated), rel x the state box in size."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = (b.reshape(-1).to(D64) for b in (cl.box.lo, cl.box.hi))
    c = 0.05 * (lo + (hi - lo) * torch.rand(B, lo.numel(), generator=g, dtype=D64))
    half = 0.5 * rel * (hi - lo) * torch.rand(B, lo.numel(), generator=g, dtype=D64)
    return Interval(c - half, c + half)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pendulum", "car", "uav", "pvtol", "uav-reptile"])
def test_closed_loop_third_derivatives_plain_and_centred(name):
    cl = _reptile_uav() if name == "uav-reptile" else _lqr_loop(name)
    X = _near_zero_boxes(cl, 8, 0.03, seed=3)
    f = lambda x: cl.f64(x.unsqueeze(0)).squeeze(0)  # noqa: E731
    try:
        F = cl.f(Jet.seed(X, 3))
    except NotSmooth:
        pytest.fail("the boxes near 0 should not reach a saturation")
    assert _encloses(F, f, X, k=8)
    p = X.mid
    with centred(X, p, 3) as xj:
        Fc = cl.f(xj)
    B = X.shape[0]
    Fc = Jet(Fc.val[:B], Fc.grad[:B], Fc.hess[:B], Fc.third[:B])
    assert _encloses(Fc, f, X, k=8)


def test_a_wrong_tanh_rule_is_caught(monkeypatch):
    """The tanh rule with the 6 t^2 term dropped (phi^(3) = -2 (1 - t^2)) misses sampled third
    derivatives of a tanh network: the sampling above would catch such a slip."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3)).to(D64)
    net.requires_grad_(False)
    g = BoundGraph(net)
    X = _random_boxes(4, 16, seed=0, scale=1.5, width=0.05)

    def bad_tanh(self):
        t = self.val.tanh()
        d1 = 1.0 - t.square()
        return self._chain(t, lambda: d1, lambda: -2.0 * t * d1, lambda: -2.0 * d1)

    assert _encloses(g(Jet.seed(X, 3)), lambda x: net(x.unsqueeze(0)).squeeze(0), X)
    # the graph takes its rules from the registry (bound when certify.bounds.ops was imported)
    monkeypatch.setitem(REGISTRY["tanh"].rules, "jet", bad_tanh)
    assert not _encloses(g(Jet.seed(X, 3)), lambda x: net(x.unsqueeze(0)).squeeze(0), X)


REMAINDER_CASES = [f"{n}-{t}" for n in ("pendulum", "pvtol", "car", "uav") for t in ("continuous", "discrete")] + ["uav-reptile-continuous"]


def _remainder_loop(case: str) -> ClosedLoop:
    """The case's closed loop: an LQR loop in either time, or the Reptile-adapted UAV's with V from its
    certificate's P (the linearised Lyapunov equation's)."""
    name, time = case.rsplit("-", 1)
    if name == "uav-reptile":
        cert = json.loads((COMMITTED / "uav_reptile_lin.cert.json").read_text())
        return _reptile_uav(QuadraticV(torch.as_tensor(P_of_record(cert["identity"]["lyapunov"], 12), dtype=D64)))
    return _lqr_loop(name, time)


def _remainder_violations(sp, rho: float, seed: int, per_box: int = 24, scale: float = 1.0) -> tuple[int, int]:
    """(sampled states whose |K R3| exceeds the bound of ShellProblem._third_radius, states sampled):
    R3 the remainder of r(W z) (r = f_cl - A x, discrete r_d = x + dt f - A_d x) to second order about
    each box's z_2, computed by forward-mode autograd, at states of the box in the shell's ball and B."""
    n = sp.W.shape[0]
    r0, r1 = sp.radii(rho, 0.5 * rho)
    R = math.sqrt(r1)
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(12, n, generator=g, dtype=D64)
    c = u / u.norm(dim=-1, keepdim=True) * R * (0.3 + 0.6 * torch.rand(12, 1, generator=g, dtype=D64))
    w = R * (0.05 + 0.6 * torch.rand(12, n, generator=g, dtype=D64))
    Z, empty = sp.contract(Interval(c - w / 2, c + w / 2), 2)
    Z = Z[~empty]
    X = sp.x_box(Z).intersect(sp.domain)
    X = Interval(torch.minimum(X.lo, X.hi), torch.maximum(X.lo, X.hi))
    z2 = torch.linalg.solve(sp.Wt, X.mid.unsqueeze(-1)).squeeze(-1)
    ball = float(np.sqrt(r1)) * (1 + 1e-12)
    smooth = []
    for b in range(Z.shape[0]):  # (boxes where pi may saturate have no third derivative: skipped)
        try:
            smooth.append(sp._third_radius(sp.cl, X[b:b + 1], Z[b:b + 1], z2[b:b + 1], None, ball))
        except NotSmooth:
            smooth.append(None)
    K = sp.K.mid
    cl = sp.cl
    step = sp.dt if sp.time == "discrete" else 1.0

    def gz(z):
        # K r(W z) less its linear part (r = f - A x, r_d = x + dt f - A_d x): the same remainder
        return K @ (step * cl.f64((sp.Wt @ z).unsqueeze(0)).squeeze(0))

    bad = total = 0
    lo, hi = sp.domain.lo, sp.domain.hi
    for b in range(Z.shape[0]):
        if smooth[b] is None:
            continue
        bound = smooth[b][0] * (scale * step)  # (_third_radius bounds f's; r_d's is dt times it)
        zs = Z.lo[b] + (Z.hi[b] - Z.lo[b]) * torch.rand(per_box, n, generator=g, dtype=D64)
        xs = zs @ sp.Wt.T
        keep = ((xs >= lo) & (xs <= hi)).all(-1) & ((zs * zs).sum(-1) <= r1)
        if not bool(keep.any()):
            continue
        g2 = gz(z2[b])
        D1 = torch.func.jacfwd(gz)(z2[b])
        D2 = torch.func.jacfwd(torch.func.jacfwd(gz))(z2[b])
        for z in zs[keep]:
            dz = z - z2[b]
            rem = gz(z) - g2 - D1 @ dz - 0.5 * torch.einsum("mij,i,j->m", D2, dz, dz)
            tol = 1e-13 * (g2.abs() + (D1 @ dz).abs() + gz(z).abs() + 1e-300)
            total += 1
            bad += int((rem.abs() > bound + tol).any())
    return bad, total


@pytest.mark.slow
@pytest.mark.parametrize("case", REMAINDER_CASES)
def test_third_order_remainder_bound_of_the_shell_model(case):
    """The model (v)'s remainder bound (certify.search.shell: |K R3| <= sum |K T| h^3 / 6) holds at sampled
    states of random boxes of each plant's shell, both times, and of the Reptile-adapted UAV's; and
    it is not vacuous: a tenth of it is exceeded somewhere (so sampling would catch a factor lost)."""
    sp = ShellProblem(Decrease(_remainder_loop(case)))
    Sinv = np.linalg.inv(sp.S)
    half = sp.domain.hi.numpy()
    rho = float(min(half[i] ** 2 / Sinv[i, i] for i in range(len(half)))) * 0.6
    if case.startswith("uav-reptile"):
        rho = 0.01  # the tanh pi's curvature matters here; its certified level is 0.0023
    bad, total = _remainder_violations(sp, rho, seed=1)
    assert total > 50 and bad == 0, (bad, total)
    if not case.startswith("pendulum"):  # (the pendulum's remainder is tiny at every size sampled)
        bad10, _ = _remainder_violations(sp, rho, seed=1, scale=0.1)
        assert bad10 > 0


# ---- the checker's own third-order jets (certify.kernels.arith) ------------------------------------------------


def _checker_loop(name: str):
    """The checker's closed loop (certify.check.Loop, numpy jets) of an LQR loop or the Reptile UAV, with
    the float64 torch function of the same loop for autograd."""
    from certify import check

    if name == "uav-reptile":

        ck = committed("uav_reptile")
        s, V, pi, xi = ck.system, ck.V, ck.pi, ck.xi
    else:
        s = systems.get(name)
        xi = s.params.nominal
        pi, V = lqr.controller(s, xi, design_xi=xi)
    loop = check.Loop(s, check.network(V, "V"), check.network(pi, "pi"), np.asarray(xi, dtype=np.float64),
                      (s.u_low.double().numpy(), s.u_high.double().numpy()))
    return loop, closed_loop(V, pi, s, xi)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pendulum", "pvtol", "car", "uav", "uav-reptile"])
def test_checker_third_derivatives_enclose_autograd(name):
    """certify.kernels.arith's order-3 jets (its own product and chain rules) of each closed loop contain
    forward-mode autograd's third derivatives at sampled points of boxes near 0; a planted wrong tanh
    rule in the checker is caught on the Reptile UAV's tanh pi."""
    from certify.kernels import arith as ca

    loop, cl = _checker_loop(name)
    X = _near_zero_boxes(cl, 6, 0.03, seed=4)
    f = lambda x: cl.f64(x.unsqueeze(0)).squeeze(0)  # noqa: E731

    def encloses(F) -> bool:
        xs = _samples(X, 8, 0)
        B, n = X.shape
        parts = _derivs(f, xs.reshape(-1, n))
        ok = True
        for enc, true in zip((F.v, F.g, F.h, F.t), parts):
            true = true.reshape(xs.shape[0], B, *true.shape[1:]).detach().numpy()
            tol = 1e-9 * (1.0 + np.maximum(np.abs(enc.lo), np.abs(enc.hi)))
            ok &= bool(((enc.lo - tol <= true) & (true <= enc.hi + tol)).all())
        return ok

    F = loop.f(ca.Jet.seed(ca.Iv(X.lo.numpy(), X.hi.numpy()), 3))
    assert F.t is not None and F.t.shape == (6, cl.n_x, cl.n_x, cl.n_x, cl.n_x)
    assert encloses(F)
    if name == "uav-reptile":
        real = ca.Jet.tanh

        def bad(self):
            t = ca.tanh(self.v)
            d1 = (1.0 - t.sqr()).intersect(ca.Iv(0.0, 1.0))
            return self._unary(t, d1, -2.0 * t * d1, lambda: -2.0 * d1)

        try:
            ca.Jet.tanh = bad
            assert not encloses(loop.f(ca.Jet.seed(ca.Iv(X.lo.numpy(), X.hi.numpy()), 3)))
        finally:
            ca.Jet.tanh = real


def _layer(seed: int, n: int = 4, H: int = 16, k: int = 3):
    torch.manual_seed(seed)
    return torch.randn(H, n, dtype=D64) * 0.8, torch.randn(H, dtype=D64) * 0.3, torch.randn(k, H, dtype=D64)


def test_a_constant_factor_keeps_a_zero_hessian_exactly_zero():
    """x * c (pi's input scaling) on a seed: its Hessian and third derivative stay the point 0, so the
    tanh layer after it takes the flat chain rule and the factored third derivative."""
    from certify.bounds.jets import _is_zero, _ScaledCube

    X = _random_boxes(4, 8, seed=5)
    x = Jet.seed(X, 3) * torch.tensor([2.0, -0.5, 3.0, 1e-3], dtype=D64)
    assert _is_zero(x.hess) and _is_zero(x.third)
    W1, b1, _ = _layer(0)
    t = x.linear(W1, b1).tanh()
    assert isinstance(t._third, _ScaledCube)  # (kept factored until it is used)
    assert t.third.shape == (8, 16, 4, 4, 4) and not isinstance(t._third, _ScaledCube)


@pytest.mark.parametrize("shared", [True, False])
def test_factored_tanh_layer_third_derivative_encloses_autograd(shared):
    """W2 tanh(W1 x + b1) with x = A_b z per box (shared: one A for all boxes, pi's first layer; else a
    different A per box, which the one-cube shortcut must not take): the factored third derivative's
    linear map contains autograd's at sampled z, and is as tight as the full tensor's."""
    n, B = 4, 12
    W1, b1, W2 = _layer(1)
    g = torch.Generator().manual_seed(2)
    A = torch.randn(1 if shared else B, n, n, generator=g, dtype=D64).expand(B, n, n)
    Z = _random_boxes(n, B, seed=3, scale=0.8, width=0.1)

    def net_jet(zj: Jet) -> Jet:
        x = (zj.unsqueeze(-2) * A).sum(-1)  # x_b = A_b z (per-box constant factors)
        return x.linear(W1, b1).tanh().linear(W2)

    from certify.bounds.jets import _ScaledCube

    F = net_jet(Jet.seed(Z, 3))
    t = (Jet.seed(Z, 3).unsqueeze(-2) * A).sum(-1).linear(W1, b1).tanh()
    assert isinstance(t._third, _ScaledCube)  # (the factored form is what is tested)
    xs = _samples(Z, 16, 4)  # (k, B, n)
    for b in range(B):
        f = lambda z, b=b: torch.tanh(A[b] @ z @ W1.T + b1) @ W2.T  # noqa: E731
        one = Jet(F.val[b:b + 1], F.grad[b:b + 1], F.hess[b:b + 1], F.third[b:b + 1])
        assert _encloses(one, f, Z[b:b + 1], seed=b, k=8)
        assert _inside(one.third, _derivs(f, xs[:, b])[3].unsqueeze(1))
    full = Jet(t.val, t.grad, t.hess, t.third).linear(W2).third  # (the tensor built, then mapped)
    w_lazy, w_full = (F.third.hi - F.third.lo).sum(), (full.hi - full.lo).sum()
    assert float(w_lazy) <= float(w_full) * (1 + 1e-9)


def test_a_wrong_factored_linear_map_is_caught(monkeypatch):
    """The factored map with |W| for W (a sign slip in the contraction) misses sampled third
    derivatives of a tanh network."""
    from certify.bounds.jets import _ScaledCube

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 16), torch.nn.Tanh(), torch.nn.Linear(16, 3)).to(D64)
    net.requires_grad_(False)
    g = BoundGraph(net)
    X = _random_boxes(4, 16, seed=0, scale=1.5, width=0.05)
    f = lambda x: net(x.unsqueeze(0)).squeeze(0)  # noqa: E731
    assert _encloses(g(Jet.seed(X, 3)), f, X)
    right = _ScaledCube.linear_map
    monkeypatch.setattr(_ScaledCube, "linear_map", lambda self, W: right(self, torch.as_tensor(W).abs()))
    assert not _encloses(g(Jet.seed(X, 3)), f, X)


@pytest.mark.parametrize("shared", [True, False])
def test_checker_factored_tanh_layer_encloses_autograd(shared, monkeypatch):
    """The checker's own factored tanh layer (certify.kernels.arith._Cube): W2 tanh(W1 A_b z + b1) with one A
    for all boxes (the contraction by dot) or one per box (the full tensor) contains autograd's third
    derivatives at sampled z; the contraction with |W| for W (a sign slip) is caught."""
    from certify.kernels import arith as ca

    n, B = 4, 12
    W1, b1, W2 = (t.numpy() for t in _layer(1))
    g = torch.Generator().manual_seed(2)
    A = torch.randn(1 if shared else B, n, n, generator=g, dtype=D64).expand(B, n, n)
    Z = _random_boxes(n, B, seed=3, scale=0.8, width=0.1)
    Zi = ca.Iv(Z.lo.numpy(), Z.hi.numpy())
    Ai = ca.Iv(np.ascontiguousarray(A.numpy()))

    def third() -> ca.Iv:
        x = ca.Jet((Ai * Zi[:, None, :]).sum(-1), Ai, None, 3)  # x_b = A_b z, derivative A_b in z
        h = x.linear(W1, b1).tanh()
        assert isinstance(h._t, ca._Cube)
        return h.linear(W2).t

    xs = _samples(Z, 16, 4)

    def encloses(T: ca.Iv) -> bool:
        ok = True
        for b in range(B):
            f = lambda z, b=b: torch.tanh(A[b] @ z @ torch.as_tensor(W1).T + torch.as_tensor(b1)) @ torch.as_tensor(W2).T  # noqa: E731
            true = _derivs(f, xs[:, b])[3].detach().numpy()
            lo, hi = T.lo[b], T.hi[b]
            tol = 1e-9 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
            ok &= bool(((lo - tol <= true) & (true <= hi + tol)).all())
        return ok

    assert encloses(third())
    if shared:
        right = ca._Cube.linear
        monkeypatch.setattr(ca._Cube, "linear", lambda self, W: right(self, np.abs(W)))
        assert not encloses(third())
