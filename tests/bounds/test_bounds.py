"""Soundness of the bound propagation: every sampled value lies inside the computed bounds.

A wrong bound is the worst bug of the certifier, so each test draws random intervals, networks,
boxes and parameters (hypothesis, fixed seeds, small sizes) and checks dense samples evaluated in
plain float64 torch against the enclosures, for both methods.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import certify  # noqa: F401  (registers the dynamics backend)
import systems
from certify import Interval, IntervalError, Jet, UnsupportedOperation
from certify.bounds.network import bounds, grad_bounds, interval_bounds
from certify.bounds.closedloop import ClosedLoop
from certify.search.decrease import Decrease
from tests.helpers.boxes import inside, random_boxes, samples_in
from train.nets import DerivativeNet, LyapunovNet, PolicyNet

D64 = torch.float64
FAST = settings(max_examples=25, deadline=None, derandomize=True)


# ---- elementary functions ------------------------------------------------------------------------
SPECIAL = [0.0, math.pi / 2, -math.pi / 2, math.pi, 2 * math.pi, -3 * math.pi / 2, 5 * math.pi / 2]
centres = st.one_of(
    st.floats(-20, 20),
    st.builds(lambda s, e: s + e, st.sampled_from(SPECIAL), st.floats(-1e-3, 1e-3)),
)
half_widths = st.one_of(st.floats(0, 1e-6), st.floats(0, 0.5), st.floats(0, 8))


@FAST
@given(centres, half_widths, st.sampled_from(["sin", "cos", "tanh", "sigmoid", "exp", "relu", "abs", "square", "sqrt"]))
def test_unary_functions_enclose_samples(c, h, name):
    iv = Interval(torch.tensor([c - h], dtype=D64), torch.tensor([c + h], dtype=D64))
    if name == "exp":
        iv = Interval(iv.lo.clamp(max=30), iv.hi.clamp(max=30))
    if name == "sqrt":
        iv = Interval(iv.lo.abs().minimum(iv.hi.abs()), iv.lo.abs().maximum(iv.hi.abs()))
    x = (torch.linspace(0, 1, 2001, dtype=D64) * (iv.hi - iv.lo) + iv.lo).clamp(iv.lo, iv.hi)
    x = torch.cat([x, iv.lo, iv.hi])
    out = getattr(iv, name)()
    assert inside(out, getattr(torch, name)(x))


def test_periodic_extrema_are_reached():
    iv = Interval(torch.tensor([1.5, -1.6, 3.1, 0.1], dtype=D64), torch.tensor([1.6, -1.5, 3.2, 0.2], dtype=D64))
    s, c = iv.sin(), iv.cos()
    assert s.hi[0] == 1.0 and s.lo[1] == -1.0 and c.lo[2] == -1.0
    assert s.hi[3] < 0.2 and c.hi[3] < 1.0  # monotone pieces are not widened to the range


@FAST
@given(st.floats(-3, 3), st.floats(0, 2))
def test_tan_inside_branch_or_raises(c, h):
    lo, hi = c - h, c + h
    k = round(c / math.pi)
    iv = Interval(torch.tensor([lo], dtype=D64), torch.tensor([hi], dtype=D64))
    if lo - k * math.pi > -math.pi / 2 + 1e-6 and hi - k * math.pi < math.pi / 2 - 1e-6:
        x = torch.linspace(lo, hi, 2001, dtype=D64).clamp(lo, hi)
        assert inside(iv.tan(), torch.tan(x))
    elif any(lo <= math.pi / 2 + j * math.pi <= hi for j in range(-3, 3)):
        with pytest.raises(IntervalError):
            iv.tan()


intervals = st.tuples(st.floats(-5, 5), st.floats(0, 4)).map(lambda t: (t[0], t[0] + t[1]))


@FAST
@given(intervals, intervals, st.sampled_from(["+", "-", "*", "/"]))
def test_binary_operations_enclose_samples(a, b, op):
    A = Interval(torch.tensor([a[0]], dtype=D64), torch.tensor([a[1]], dtype=D64))
    B = Interval(torch.tensor([b[0]], dtype=D64), torch.tensor([b[1]], dtype=D64))
    xa = torch.linspace(a[0], a[1], 61, dtype=D64).clamp(a[0], a[1])[:, None]
    xb = torch.linspace(b[0], b[1], 61, dtype=D64).clamp(b[0], b[1])[None, :]
    fn = {"+": lambda p, q: p + q, "-": lambda p, q: p - q, "*": lambda p, q: p * q, "/": lambda p, q: p / q}[op]
    if op == "/" and b[0] <= 0 <= b[1]:
        with pytest.raises(IntervalError):
            fn(A, B)
        return
    assert inside(fn(A, B), fn(xa, xb))


@FAST
@given(intervals, st.integers(0, 5))
def test_integer_powers(a, k):
    A = Interval(torch.tensor([a[0]], dtype=D64), torch.tensor([a[1]], dtype=D64))
    x = torch.linspace(a[0], a[1], 2001, dtype=D64).clamp(a[0], a[1])
    P = A**k
    assert inside(P, x**k)
    if k % 2 == 0 and k > 0 and a[0] < 0 < a[1]:
        assert P.lo.item() == 0.0


def test_square_of_same_variable_and_mixing():
    X = Interval(torch.tensor([-1.0], dtype=D64), torch.tensor([2.0], dtype=D64))
    assert (X * X).lo.item() == 0.0  # the same variable twice is a square
    assert (X * Interval(X.lo, X.hi)).lo.item() < 0  # two independent ones are not
    t = torch.tensor([3.0], dtype=D64)
    for r in (X + 1.0, 1.0 + X, X - t, t - X, 2.0 * X, X * t, t / (X + 5.0), np.float64(2.0) * X, -X):
        assert isinstance(r, Interval)
    s = sum([X, X, X])  # starts at int 0
    assert inside(s, torch.tensor([-3.0, 6.0], dtype=D64))
    with pytest.raises(IntervalError):
        1.0 / X
    with pytest.raises(IntervalError):
        X**-1
    assert inside(X.clamp(-0.5, 0.5), torch.tensor([-0.5, 0.5], dtype=D64))
    assert inside(X.leaky_relu(0.1), torch.tensor([-0.1, 0.0, 2.0], dtype=D64))


def _four_products(A: Interval, B: Interval) -> Interval:
    """The product rule as first written: all four end-point products, 0 * inf = 0, one ulp out."""
    def times(a, b):
        p = a * b
        return torch.where(((a == 0) & torch.isinf(b)) | ((b == 0) & torch.isinf(a)), torch.zeros_like(p), p)
    p = torch.stack(torch.broadcast_tensors(*(times(a, b) for a in (A.lo, A.hi) for b in (B.lo, B.hi))))
    inf = torch.tensor(math.inf, dtype=D64)
    return Interval(torch.nextafter(p.amin(0), -inf), torch.nextafter(p.amax(0), inf))


@pytest.mark.parametrize("seed", range(4))
def test_products_equal_the_four_product_rule_bitwise(seed):
    """The product's fast paths (a point factor: two products; no 0 * inf: no masking) give the
    same floats as the four-product rule, on signs, zeros, infinities, points and broadcasting."""
    g = torch.Generator().manual_seed(seed)
    vals = torch.tensor([-math.inf, -3.0, -1e-300, 0.0, 0.0, 2.5e-7, 1.0, 7.0, math.inf], dtype=D64)

    def draw(shape):
        a = torch.where(torch.rand(shape, generator=g) < 0.3, vals[torch.randint(len(vals), shape, generator=g)],
                        torch.randn(shape, generator=g, dtype=D64))
        b = torch.where(torch.rand(shape, generator=g) < 0.3, vals[torch.randint(len(vals), shape, generator=g)],
                        torch.randn(shape, generator=g, dtype=D64))
        return Interval(torch.minimum(a, b), torch.maximum(a, b))

    A, B = draw((64, 5)), draw((64, 5))
    P, Q = Interval.point(draw((64, 5)).lo), Interval.point(torch.randn(1, 5, generator=g, dtype=D64))
    for X, Y in ((A, B), (A, P), (P, A), (P, Interval.point(P.lo.clone())), (A, Q), (Q, B), (A[:, :1], B), (A, 2.0), (0.0, B)):
        got = X * Y if isinstance(X, Interval) else Y * X
        ref = _four_products(Interval.lift(X), Interval.lift(Y))
        assert torch.equal(got.lo, ref.lo) and torch.equal(got.hi, ref.hi)
    Z = Interval.point(torch.zeros(64, 5, dtype=D64))  # 0 times unbounded ends is exactly 0
    U = Interval(torch.full((64, 5), -math.inf, dtype=D64), torch.full((64, 5), math.inf, dtype=D64))
    assert bool(((Z * U).lo <= 0).all() and ((Z * U).hi >= 0).all() and torch.isfinite((Z * U).lo).all())


@pytest.mark.parametrize("eq,sa,sb", [("ij,jk->ik", (4, 5), (5, 3)), ("...ij,...jk->...ik", (5, 5), (7, 5, 5)),
                                       ("mk,bkij->bmij", (3, 4), (6, 4, 2, 2)), ("bij,bj->bi", (6, 3, 8), (6, 8))])
@pytest.mark.parametrize("seed", range(3))
def test_interval_einsum_encloses_exact_contractions(eq, sa, sb, seed):
    """certify.bounds.intervals.einsum: the exact (rational) contraction of sampled end points and of random
    points inside lies in the enclosure; it is at most 1.5 x as wide as the elementwise interval
    products' sum (up to rounding), and as wide with a point factor; unbounded operands give [-inf, inf]."""
    from certify.bounds.intervals import einsum

    g = torch.Generator().manual_seed(seed)

    def draw(shape, point=False):
        c = torch.randn(shape, generator=g, dtype=D64) * 10.0 ** torch.randint(-2, 3, shape, generator=g)
        r = 0 * c if point else torch.rand(shape, generator=g, dtype=D64) * c.abs()
        return Interval(c - r, c + r)

    for point in (False, True):
        A, B = draw(sa, point), draw(sb)
        Y = einsum(eq, A, B)
        for _ in range(4):
            a = A.lo + (A.hi - A.lo) * torch.rand(sa, generator=g, dtype=D64)
            b = torch.where(torch.rand(sb, generator=g) < 0.5, B.lo, B.hi)
            exact = np.einsum(eq, np.vectorize(_exact, otypes=[object])(a.numpy()), np.vectorize(_exact, otypes=[object])(b.numpy()))
            lo, hi = np.vectorize(_exact, otypes=[object])(Y.lo.numpy()), np.vectorize(_exact, otypes=[object])(Y.hi.numpy())
            assert bool(np.all(lo <= exact)) and bool(np.all(exact <= hi))
        if eq == "ij,jk->ik":  # against the elementwise interval products' sum, for the width
            E = (A.unsqueeze(-1) * B.unsqueeze(-3)).sum(-2)
            ratio = 1.0 if point else 1.5
            assert bool(((Y.hi - Y.lo) <= ratio * (E.hi - E.lo) * (1 + 1e-9) + 1e-12 * (E.hi.abs() + E.lo.abs()) + 1e-300).all())
    W = Interval(torch.randn(4, 5, dtype=D64), None)
    X = draw((5, 3))
    Yw, Ew = einsum("ij,jk->ik", W, X), (W.unsqueeze(-1) * X.unsqueeze(-3)).sum(-2)
    mag = W.lo.abs() @ torch.maximum(X.lo.abs(), X.hi.abs())
    assert bool(((Yw.hi - Ew.hi).abs() <= 1e-12 * mag).all() and ((Yw.lo - Ew.lo).abs() <= 1e-12 * mag).all())
    U = Interval(torch.full((5, 3), -math.inf, dtype=D64), torch.full((5, 3), math.inf, dtype=D64))
    Yu = einsum("ij,jk->ik", W, U)
    assert bool((Yu.lo == -math.inf).all() and (Yu.hi == math.inf).all())


def _exact(x) -> Fraction:
    return Fraction(float(x))


@FAST
@given(st.integers(0, 10_000))
def test_rounding_is_enclosed_exactly(seed):
    """Against exact rational arithmetic: the true real result lies inside (outward rounding)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(6, generator=g, dtype=D64) * 10.0 ** torch.randint(-3, 4, (6,), generator=g)
    b = torch.randn(6, generator=g, dtype=D64)
    A, B = Interval.point(a), Interval.point(b)
    for op, res in ((lambda p, q: p + q, A + B), (lambda p, q: p * q, A * B), (lambda p, q: p / q, A / B)):
        for i in range(6):
            exact = op(_exact(a[i]), _exact(b[i]))
            assert _exact(res.lo[i]) <= exact <= _exact(res.hi[i])
    W = torch.randn(3, 6, generator=g, dtype=D64)
    bias = torch.randn(3, generator=g, dtype=D64)
    y = A.linear(W, bias)
    s = A.sum(-1)
    assert _exact(s.lo) <= sum(_exact(v) for v in a) <= _exact(s.hi)
    for j in range(3):
        exact = sum(_exact(W[j, i]) * _exact(a[i]) for i in range(6)) + _exact(bias[j])
        assert _exact(y.lo[j]) <= exact <= _exact(y.hi[j])


# ---- networks ----------------------------------------------------------------------------------------
class Custom(nn.Module):
    """A bring-your-own module exercising the traced operations."""

    def __init__(self, n: int, act: nn.Module):
        super().__init__()
        self.l1, self.act, self.l2 = nn.Linear(n, 6), act, nn.Linear(6, 3)
        self.register_buffer("zero", torch.zeros(n))
        self.register_buffer("P", torch.eye(n) + 0.1)

    def forward(self, x):
        y = self.l2(self.act(self.l1(x))) - self.l2(self.act(self.l1(self.zero)))
        a = torch.abs(y[..., 0]) + torch.clamp(y[..., 1], -0.5, 0.5) + y[..., 2] * y[..., 0]
        z = torch.cat([x, y], dim=-1)
        q = (z**2).sum(-1) / 3.0 + F.relu(x).sum(-1) - 2 * x.mean(-1) + (x @ self.P * x).sum(-1)
        return a + 0.5 * torch.norm(z + 3.0, dim=-1) + q + y.tanh().sum(-1, keepdim=True).squeeze(-1)


ACTS = {"tanh": nn.Tanh, "relu": nn.ReLU, "leaky": lambda: nn.LeakyReLU(0.1)}


def _net(kind: str, n: int, width: int, act: str, seed: int) -> nn.Module:
    torch.manual_seed(seed)
    scale = torch.rand(n, dtype=D64) * 3 + 0.5
    if kind == "V_pd":
        return LyapunovNet(scale, hidden=(width, width), n_features=3)
    if kind == "V_plain":
        return LyapunovNet(scale, hidden=(width,), form="plain")
    if kind == "pi":
        return PolicyNet(scale, torch.zeros(2), -torch.ones(2), torch.ones(2) * 2, hidden=(width,))
    return Custom(n, ACTS[act]())


@pytest.mark.slow
@FAST
@given(
    st.sampled_from(["V_pd", "V_plain", "pi", "custom"]),
    st.integers(1, 4),
    st.integers(2, 8),
    st.sampled_from(list(ACTS)),
    st.integers(0, 10_000),
    st.sampled_from([1e-4, 0.05, 1.0, 4.0]),
)
def test_network_bounds_enclose_samples(kind, n, width, act, seed, rel):
    net = _net(kind, n, width, act, seed)
    g = torch.Generator().manual_seed(seed)
    box = random_boxes(-3 * torch.ones(n, dtype=D64), 3 * torch.ones(n, dtype=D64), 8, rel, g)
    x = samples_in(box, 64, g)
    ref = net.double()(x)
    plain = bounds(net, box, method="interval")
    tight = bounds(net, box, method="mean_value")
    assert inside(plain, ref) and inside(tight, ref)
    assert bool((tight.hi - tight.lo <= plain.hi - plain.lo).all())  # intersected: never looser


@FAST
@given(st.integers(1, 3), st.integers(1, 2), st.integers(2, 8), st.integers(0, 10_000), st.sampled_from([1e-3, 0.3, 2.0]))
def test_derivative_net_bounds(n_x, n_u, width, seed, rel):
    torch.manual_seed(seed)
    D = DerivativeNet(torch.ones(n_x) * 2, torch.zeros(n_u), torch.ones(n_u) * 3, hidden=(width, width))
    g = torch.Generator().manual_seed(seed)
    bx = random_boxes(-2 * torch.ones(n_x, dtype=D64), 2 * torch.ones(n_x, dtype=D64), 6, rel, g)
    bu = random_boxes(-3 * torch.ones(n_u, dtype=D64), 3 * torch.ones(n_u, dtype=D64), 6, rel, g)
    r = torch.rand(50, 6, 1, generator=g, dtype=D64)
    x = torch.minimum(bx.lo + (bx.hi - bx.lo) * torch.rand(50, 6, n_x, generator=g, dtype=D64), bx.hi)
    u = torch.minimum(bu.lo + (bu.hi - bu.lo) * r.expand(50, 6, n_u), bu.hi)
    ref = D.double()(x, u)
    for method in ("interval", "mean_value"):
        assert inside(bounds(D, bx, bu, method=method), ref)


@pytest.mark.slow
@FAST
@given(st.sampled_from(["V_pd", "V_plain", "custom"]), st.integers(1, 4), st.sampled_from(list(ACTS)), st.integers(0, 10_000), st.sampled_from([1e-3, 0.2, 2.0]))
def test_grad_V_bounds_enclose_autograd(kind, n, act, seed, rel):
    net = _net(kind, n, 5, act, seed).double()
    g = torch.Generator().manual_seed(seed)
    box = random_boxes(-3 * torch.ones(n, dtype=D64), 3 * torch.ones(n, dtype=D64), 6, rel, g)
    x = samples_in(box, 48, g).requires_grad_(True)
    (grad,) = torch.autograd.grad(net(x).sum(), x)
    for method in ("interval", "mean_value"):
        assert inside(grad_bounds(net, box, method=method), grad)


def test_unsupported_operation_is_named():
    class Sorter(nn.Module):
        def forward(self, x):
            return torch.sort(x, dim=-1).values.sum(-1)

    class Conv(nn.Module):
        def __init__(self):
            super().__init__()
            self.c = nn.Conv1d(1, 1, 1)

        def forward(self, x):
            return self.c(x)

    with pytest.raises(UnsupportedOperation, match="sort"):
        interval_bounds(Sorter(), Interval.point(torch.zeros(2, 3)))
    with pytest.raises(UnsupportedOperation, match="Conv1d"):
        interval_bounds(Conv(), Interval.point(torch.zeros(2, 1, 3)))


# ---- dynamics ----------------------------------------------------------------------------------------
def _jacobian(fn, x: torch.Tensor) -> torch.Tensor:
    """Per-row Jacobian of a row-wise function: (B, n_out, n_in)."""
    x = x.detach().requires_grad_(True)
    y = fn(x)
    rows = [torch.autograd.grad(y[:, i].sum(), x, retain_graph=True)[0] for i in range(y.shape[-1])]
    return torch.stack(rows, -2)


@pytest.mark.parametrize("name", ["pendulum", "car", "uav"])
@pytest.mark.parametrize("rel", [1e-3, 0.1, 0.5])
def test_dynamics_on_boxes_enclose_samples(name, rel):
    s = systems.get(name)
    g = torch.Generator().manual_seed(7)
    lo, hi = s.box
    bx = random_boxes(lo, hi, 16, rel, g)
    bu = random_boxes(s.u_low, s.u_high, 16, rel, g)
    xi0 = s.params.sample(16, g)
    bxi = Interval(xi0 * (1 - 0.05 * rel), xi0 * (1 + 0.05 * rel))
    x, u = samples_in(bx, 40, g), samples_in(bu, 40, g)
    xi = torch.minimum(bxi.lo + (bxi.hi - bxi.lo) * torch.rand(x.shape[0], 16, s.params.dim, generator=g, dtype=D64), bxi.hi)
    assert inside(s.f(bx, bu, xi0), s.f(x, u, xi0))
    assert inside(s.f(bx, bu, bxi), s.f(x, u, xi))
    assert inside(s.f(bx, u[0], xi0[0]), s.f(x[:1], u[:1], xi0[0]))  # plain tensors mix in
    # forward-mode Jets through the same dynamics: value and Jacobian in x
    J = s.f(Jet.seed(bx, 1), bu, xi0)
    assert inside(J.val, s.f(x, u, xi0))
    jac = _jacobian(lambda z: s.f(z, u.reshape(-1, s.n_u), xi0.repeat(x.shape[0], 1)), x.reshape(-1, s.n_x))
    assert inside(J.grad, jac.reshape(*x.shape[:2], s.n_x, s.n_x))


# ---- decrease conditions -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["pendulum", "car", "uav"])
@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_decrease_bounds_enclose_samples(name, time):
    s = systems.get(name)
    torch.manual_seed(3)
    lo, hi = s.box
    scale = 0.5 * (hi - lo)
    V = LyapunovNet(scale, hidden=(6, 6), n_features=3)
    pi = PolicyNet(scale, s.u_eq(), s.u_low, s.u_high, hidden=(5,))
    prop = Decrease(ClosedLoop(s, V, pi, s.params.nominal, time=time), kappa=0.3)
    g = torch.Generator().manual_seed(11)
    for rel in (1e-3, 0.05, 0.3):
        box = random_boxes(lo, hi, 12, rel, g)
        x = samples_in(box, 24, g)
        Vx, gx = prop.evaluate(x.reshape(-1, s.n_x))
        out = {}
        for method in ("interval", "mean_value"):
            Vb, gb = prop.bounds(box, method)
            assert inside(Vb, Vx.reshape(x.shape[:2])) and inside(gb, gx.reshape(x.shape[:2]))
            out[method] = gb
        assert bool((out["mean_value"].width <= out["interval"].width).all())


def test_tighter_form_is_measurably_tighter_on_small_boxes():
    s = systems.get("pendulum")
    torch.manual_seed(0)
    lo, hi = s.box
    scale = 0.5 * (hi - lo)
    V = LyapunovNet(scale, hidden=(16, 16), n_features=4)
    pi = PolicyNet(scale, s.u_eq(), s.u_low, s.u_high, hidden=(8,))
    box = random_boxes(lo * 0.5, hi * 0.5, 256, 1e-2, torch.Generator().manual_seed(0))
    wV = bounds(V, box, method="mean_value").width / bounds(V, box, method="interval").width
    assert float(wV.median()) < 0.5
    prop = Decrease(ClosedLoop(s, V, pi, s.params.nominal))
    ratio = prop.bounds(box, "mean_value")[1].width / prop.bounds(box, "interval")[1].width
    assert float(ratio.median()) < 0.5
