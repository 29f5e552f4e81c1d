"""Soundness of the linear-relaxation bounds (certify.bounds.linear), as hard as the interval tests.

Each Affine result is checked two ways at sampled states x of each box:
- concretised: the float64 value lies in the Affine's interval (as in tests/bounds/test_bounds.py);
- pointwise: the lower and upper affine forms, evaluated EXACTLY (Fractions: every float is a
  rational) at x, lie below / above the true value. The true value is enclosed rigorously by the
  interval rule on the point x (a failure is then a certain violation), or, for networks of
  linear layers, products, squares, ReLU, abs and clamp, computed exactly in rationals.
python-flint arb balls serve as the oracle for the elementary functions' lines (their true values at
the points where a relaxation touches the function). Deliberate breaks of each rule (a dropped
rounding term, a flipped slope, a dropped remainder) must be caught by these checks.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import certify  # noqa: F401  (registers the dynamics backend)
import certify.bounds.linear as lin
import systems
from certify.search.bab import LEAF_BASE, LEAF_RULES, BaBSettings, branch_and_bound
from certify.bounds.network import bounds, grad_bounds
from certify.bounds.closedloop import ClosedLoop
from certify.search.decrease import Decrease
from certify.bounds.graph import BoundGraph
from certify.bounds.intervals import Interval
from certify.bounds.linear import Affine
from certify.bounds.network import affine_bounds, linear_bounds
from certify.bounds.ops import REGISTRY
from tests.bounds.test_ops_registry import EXAMPLES
from tests.helpers.boxes import inside
from train.nets import LyapunovNet, PolicyNet

D64 = torch.float64
FAST = settings(max_examples=25, deadline=None, derandomize=True)


# ---- helpers ------------------------------------------------------------------------------------
def random_boxes(lo: torch.Tensor, hi: torch.Tensor, n: int, rel: float, gen: torch.Generator) -> Interval:
    c = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=gen, dtype=D64)
    half = 0.5 * rel * (hi - lo) * (0.2 + torch.rand(n, lo.numel(), generator=gen, dtype=D64))
    return Interval(torch.maximum(c - half, lo), torch.minimum(c + half, hi))


def samples(box: Interval, k: int, gen: torch.Generator) -> torch.Tensor:
    """k states per box (k, B..., n): random, the two corners and the centre."""
    r = torch.rand(k, *box.shape, generator=gen, dtype=D64)
    pts = (box.lo + (box.hi - box.lo) * r).clamp(box.lo, box.hi)
    return torch.cat([pts, box.lo[None], box.hi[None], box.mid[None]])


def exact_forms(R: Affine, frame: tuple[torch.Tensor, torch.Tensor], x: torch.Tensor):
    """The lower and upper forms at the states x (B, n) in exact rationals: lists over the flattened
    elements of R (B, out...), each [(lower, upper) per box]."""
    c, r = frame
    B = x.shape[0]
    lA = R.lA.reshape(B, -1, R.n).tolist()
    uA = R.uA.reshape(B, -1, R.n).tolist()
    lb, ub = R.lb.reshape(B, -1).tolist(), R.ub.reshape(B, -1).tolist()
    out = []
    for b in range(B):
        t = [Fraction(0) if ri == 0 else (Fraction(xi) - Fraction(ci)) / Fraction(ri)
             for xi, ci, ri in zip(x[b].tolist(), c[b].tolist(), r[b].tolist())]
        assert all(-1 <= ti <= 1 for ti in t)
        row = []
        for j in range(len(lb[b])):
            lo = Fraction(lb[b][j]) + sum(Fraction(a) * ti for a, ti in zip(lA[b][j], t) if a)
            hi = Fraction(ub[b][j]) + sum(Fraction(a) * ti for a, ti in zip(uA[b][j], t) if a)
            row.append((lo, hi))
        out.append(row)
    return out


def forms_violations(R: Affine, frame, x: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> int:
    """How many (state, element) pairs have lower form > hi or upper form < lo, where [lo, hi] is a
    rigorous enclosure of the true value at x (shape (B, out...)) or the exact value (lo = hi)."""
    forms = exact_forms(R, frame, x)
    B = x.shape[0]
    lo, hi = lo.reshape(B, -1).tolist(), hi.reshape(B, -1).tolist()
    bad = 0
    for b in range(B):
        for j, (fl, fu) in enumerate(forms[b]):
            bad += (fl > Fraction(hi[b][j])) + (fu < Fraction(lo[b][j]))
    return bad


def check_affine(R: Affine, frame, xs: torch.Tensor, values: torch.Tensor, point_iv, n_exact: int = 3) -> None:
    """Concretised containment of values (k, B, ...) and, at the first n_exact states, the forms
    against the rigorous point enclosures point_iv(x) -> Interval."""
    assert isinstance(R, Affine)
    assert inside(R.interval(), values), "a sample lies outside the concretised linear bound"
    for x in xs[:n_exact]:
        P = point_iv(x)
        assert forms_violations(R, frame, x, P.lo, P.hi) == 0, "an affine form crosses the true value"


# ---- every registry entry ---------------------------------------------------------------------
def _boxes4(seed: int, n_boxes: int = 4) -> Interval:
    g = torch.Generator().manual_seed(seed)
    c = 2.0 * torch.rand(n_boxes, 4, generator=g, dtype=D64) - 1.0
    r = 0.5 * torch.rand(n_boxes, 4, generator=g, dtype=D64) * torch.rand(n_boxes, 1, generator=g, dtype=D64)
    return Interval((c - r).clamp(-1.0, 1.0), (c + r).clamp(-1.0, 1.0))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_registry_entry_has_a_sound_linear_rule(name, seed):
    op = REGISTRY[name]
    point_fn, example = EXAMPLES[name]
    box = _boxes4(seed)
    gen = torch.Generator().manual_seed(seed + 100)
    xs = samples(box, 40, gen)
    values = torch.stack([example(point_fn, p) for p in xs])
    R = example(op.rules["linear"], Affine.seed(box))
    check_affine(R, Affine.frame(box), xs, values, lambda x: example(op.rules["interval"], Interval.point(x)))


def test_every_registry_entry_has_a_linear_rule():
    for op in REGISTRY.entries():
        assert "linear" in op.rules and callable(op.rules["linear"]), op.name


# ---- random networks on random boxes ------------------------------------------------------------
ACTIVATIONS = {
    "tanh": nn.Tanh, "relu": nn.ReLU, "sigmoid": nn.Sigmoid, "leaky": lambda: nn.LeakyReLU(0.2),
    "softplus": nn.Softplus, "elu": nn.ELU, "silu": nn.SiLU, "hardtanh": nn.Hardtanh,
}


class Mixed(nn.Module):
    """Products, squares, division, sin/cos/exp/abs/clamp and a max on top of an MLP."""

    def __init__(self, n: int, act: str, width: int):
        super().__init__()
        self.a = nn.Linear(n, width)
        self.b = nn.Linear(width, 3)
        self.act = ACTIVATIONS[act]()

    def forward(self, x):
        h = self.b(self.act(self.a(x)))
        p, q, r = h[..., 0], h[..., 1], h[..., 2]
        s = p * q + torch.sin(r) * torch.cos(p) - torch.exp(0.3 * q) + (r * r) / (2.0 + p * p)
        t = torch.clamp(q, -0.5, 0.7).abs() - x.sum(-1) ** 3 / 4.0
        return torch.stack([s, t, torch.amax(h, -1), F.relu(p).sqrt() + torch.tanh(q)], -1)


def _mlp(n: int, act: str, widths: list[int], seed: int) -> nn.Module:
    torch.manual_seed(seed)
    layers, k = [], n
    for w in widths:
        layers += [nn.Linear(k, w), ACTIVATIONS[act]()]
        k = w
    layers.append(nn.Linear(k, 2))
    return nn.Sequential(*layers).to(D64)


@FAST
@given(st.integers(0, 10_000), st.sampled_from(sorted(ACTIVATIONS)), st.integers(1, 4),
       st.lists(st.integers(1, 12), min_size=1, max_size=3), st.sampled_from([1e-6, 1e-2, 0.3, 1.0, 4.0]))
def test_random_networks_on_random_boxes(seed, act, n, widths, rel):
    net = _mlp(n, act, widths, seed)
    gen = torch.Generator().manual_seed(seed)
    scale = 3.0 * torch.ones(n, dtype=D64)
    box = random_boxes(-scale, scale, 5, rel, gen)
    xs = samples(box, 60, gen)
    with torch.no_grad():
        values = net(xs)
    g = BoundGraph(net)
    check_affine(affine_bounds(g, box), Affine.frame(box), xs, values, lambda x: g(Interval.point(x)))
    # never looser than the natural interval extension (each node is intersected with it)
    I, L = bounds(g, box, method="interval"), linear_bounds(g, box)
    assert bool((L.lo >= I.lo).all() and (L.hi <= I.hi).all())


@pytest.mark.slow
@FAST
@given(st.integers(0, 10_000), st.sampled_from(sorted(ACTIVATIONS)), st.sampled_from([1e-4, 0.05, 0.5, 2.0]))
def test_mixed_operations_on_random_boxes(seed, act, rel):
    torch.manual_seed(seed)
    net = Mixed(3, act, 6).to(D64)
    gen = torch.Generator().manual_seed(seed)
    box = random_boxes(-2.0 * torch.ones(3, dtype=D64), 2.0 * torch.ones(3, dtype=D64), 4, rel, gen)
    xs = samples(box, 60, gen)
    with torch.no_grad():
        values = net(xs)
    g = BoundGraph(net)
    check_affine(affine_bounds(g, box), Affine.frame(box), xs, values, lambda x: g(Interval.point(x)))


def test_two_input_modules_and_the_tensor_entry_point():
    """D(x, u)-like modules take one box per input; linear_bounds(fn, lo, hi) takes tensors."""

    class TwoInputs(nn.Module):
        def __init__(self):
            super().__init__()
            self.h = nn.Linear(3, 4)

        def forward(self, x, u):
            return torch.tanh(self.h(torch.cat([x, u], -1))).sum(-1) * u[..., 0]

    torch.manual_seed(0)
    net = TwoInputs().to(D64)
    gen = torch.Generator().manual_seed(0)
    X = random_boxes(-torch.ones(2, dtype=D64), torch.ones(2, dtype=D64), 6, 0.3, gen)
    U = random_boxes(-torch.ones(1, dtype=D64), torch.ones(1, dtype=D64), 6, 0.3, gen)
    xs, us = samples(X, 50, gen), samples(U, 50, gen)
    with torch.no_grad():
        values = net(xs, us)
    assert inside(linear_bounds(net, X, U), values)
    lo, hi = X.lo, X.hi
    single = linear_bounds(nn.Sequential(nn.Linear(2, 1)).to(D64), lo, hi)
    assert isinstance(single, Interval) and single.shape == (6, 1)


# ---- exact oracle: networks computable in rationals -----------------------------------------------
def _exact_net(x: list[Fraction], Ws, bs, kinds, scales) -> list[Fraction]:
    h = x
    for W, b, kind, sc in zip(Ws, bs, kinds, scales):
        if W is not None:
            h = [sum((Fraction(w) * v for w, v in zip(row, h)), Fraction(bi)) for row, bi in zip(W, b)]
        if kind == "relu":
            h = [max(v, Fraction(0)) for v in h]
        elif kind == "abs":
            h = [abs(v) for v in h]
        elif kind == "square":
            h = [v * v for v in h]
        elif kind == "clamp":
            h = [min(max(v, Fraction(-0.5)), Fraction(0.75)) for v in h]
        elif kind == "product":
            h = [v * w for v, w in zip(h, h[1:] + h[:1])]
        elif kind == "scale":
            h = [v * Fraction(s) for v, s in zip(h, sc)]
    return h


class Exact(nn.Module):
    """Linear layers with relu / abs / square / clamp / neighbour products / constant scalings."""

    def __init__(self, Ws, bs, kinds, scales):
        super().__init__()
        self.lins = nn.ModuleList()
        for W, b in zip(Ws, bs):
            if W is None:  # no linear layer before this step
                self.lins.append(nn.Identity())
                continue
            L = nn.Linear(W.shape[1], W.shape[0]).to(D64)
            with torch.no_grad():
                L.weight.copy_(W)
                L.bias.copy_(b)
            self.lins.append(L)
        self.kinds = kinds
        for i, sc in enumerate(scales):
            self.register_buffer(f"scale{i}", sc)

    def forward(self, x):
        h = x
        for i, (L, kind) in enumerate(zip(self.lins, self.kinds)):
            h = L(h)
            if kind == "relu":
                h = torch.relu(h)
            elif kind == "abs":
                h = h.abs()
            elif kind == "square":
                h = h * h
            elif kind == "clamp":
                h = h.clamp(-0.5, 0.75)
            elif kind == "product":
                h = h * torch.cat([h[..., 1:], h[..., :1]], -1)
            elif kind == "scale":
                h = h * getattr(self, f"scale{i}")
        return h


KINDS_EXACT = ["relu", "abs", "square", "clamp", "product", "scale"]


def exact_violations(seed: int, n_boxes: int = 6, n_points: int = 3) -> int:
    """Violations of exact containment (forms and concretisation against rational values) on a
    random exact network with weights that cancel (terms of both signs and many magnitudes).

    seed % 4 = 0: three layers on boxes anywhere; 1: the same without biases on boxes centred at 0
    (the forms' constants are 0, the coefficients' rounding alone decides); 2: one linear layer and
    3: one constant scaling, centred (no other operation's slack can absorb a missing error term).
    Every corner of each box is tested (the worst case of a coefficient's rounding is a corner)."""
    g = torch.Generator().manual_seed(seed)
    mode = seed % 4
    n = 3 if mode < 2 else 5
    widths, kinds = {0: ([16, 8, 2], None), 1: ([16, 8, 2], None), 2: ([4], ["none"]), 3: ([n], ["scale"])}[mode]
    kinds = kinds or [KINDS_EXACT[(seed // 4) % len(KINDS_EXACT)], "scale", "none"]
    centred = mode > 0
    Ws, bs, scales, k = [], [], [], n
    for w in widths:
        W = torch.randn(w, k, generator=g, dtype=D64) * 10.0 ** torch.randint(-1, 3, (w, k), generator=g)
        Ws.append(None if mode == 3 else W)
        bs.append(torch.zeros(w, dtype=D64) if centred else torch.randn(w, generator=g, dtype=D64) / 3.0)
        scales.append(torch.randn(w, generator=g, dtype=D64) / 7.0)
        k = w
    net = Exact(Ws, bs, kinds, scales)
    if centred:
        c = torch.zeros(n_boxes, n, dtype=D64)
        half = torch.rand(n_boxes, n, generator=g, dtype=D64) / 3.0
    else:
        c = 0.1 * torch.randn(n_boxes, n, generator=g, dtype=D64)
        half = 10.0 ** torch.randint(-9, -1, (n_boxes, 1), generator=g).to(D64) * torch.rand(n_boxes, n, generator=g, dtype=D64)
    box = Interval(c - half, c + half)
    R = affine_bounds(net, box)
    frame = Affine.frame(box)
    Wl = [None if W is None else W.tolist() for W in Ws]
    bl, sl = [b.tolist() for b in bs], [v.tolist() for v in scales]
    corners = [torch.where(torch.tensor([(j >> i) & 1 for i in range(n)], dtype=torch.bool), box.hi, box.lo)
               for j in range(2**n)]
    bad = 0
    iv = R.interval()
    for x in list(samples(box, n_points, g)) + corners:
        exact = [_exact_net([Fraction(v) for v in row], Wl, bl, kinds, sl) for row in x.tolist()]
        forms = exact_forms(R, frame, x)
        for b in range(n_boxes):
            for j, y in enumerate(exact[b]):
                fl, fu = forms[b][j]
                bad += (fl > y) + (fu < y) + (Fraction(float(iv.lo[b, j])) > y) + (Fraction(float(iv.hi[b, j])) < y)
    return bad


@pytest.mark.parametrize("seed", range(24))
def test_exact_rational_oracle(seed):
    assert exact_violations(seed) == 0


# ---- elementary functions against arb (python-flint) ----------------------------------------------
try:
    import flint
except ImportError:  # the arb oracle is optional (tests/bounds/test_flint_oracle.py skips the same way)
    flint = None
arb = flint.arb if flint is not None else None
ARB = {
    "tanh": (lambda v: v.tanh(), None), "sigmoid": (lambda v: 1 / (1 + (-v).exp()), None),
    "exp": (lambda v: v.exp(), None), "sin": (lambda v: v.sin(), None), "cos": (lambda v: v.cos(), None),
    "square": (lambda v: v * v, None), "reciprocal": (lambda v: 1 / v, "nonzero"), "sqrt": (lambda v: v.sqrt(), "positive"),
    "softplus": (lambda v: (1 + v.exp()).log(), None), "tan": (lambda v: v.tan(), "tan"),
    "relu": (lambda v: v if v > 0 else arb(0), None), "abs": (lambda v: abs(v), None),
}


def _arb_point_violations(name: str, a: float, b: float) -> int:
    """Exact lower / upper forms of f over [a, b] against f's true value (arb) at the endpoints,
    the midpoint, the pieces' edges and midpoints and 24 grid points: where lines touch f."""
    box = Interval(torch.tensor([[a]], dtype=D64), torch.tensor([[b]], dtype=D64))
    R = getattr(Affine.seed(box), name)()
    c, r = Affine.frame(box)
    la, lb, ua, ub = (float(v.reshape(-1)[0]) for v in (R.lA, R.lb, R.uA, R.ub))
    ivl, ivh = float(R.iv.lo[0, 0]), float(R.iv.hi[0, 0])
    fn = ARB[name][0]
    prec, flint.ctx.prec = flint.ctx.prec, 512  # exact rationals of a few hundred bits, decided
    try:
        return _arb_count(fn, a, b, box, c, r, la, lb, ua, ub, ivl, ivh)
    finally:
        flint.ctx.prec = prec


def _arb_count(fn, a, b, box, c, r, la, lb, ua, ub, ivl, ivh) -> int:
    grid = torch.cat([torch.linspace(a, b, 24, dtype=D64), torch.linspace(a, b, 2 * lin.PIECES + 1, dtype=D64),
                      box.mid.reshape(1)]).clamp(a, b)
    bad = 0
    for x in grid.tolist():
        t = Fraction(0) if float(r) == 0 else (Fraction(x) - Fraction(float(c))) / Fraction(float(r))
        lo_form, hi_form = Fraction(la) * t + Fraction(lb), Fraction(ua) * t + Fraction(ub)
        y = fn(arb(x))
        for bound, above in ((lo_form, False), (hi_form, True), (Fraction(ivl), False), (Fraction(ivh), True)):
            ball = arb(bound.numerator) / arb(bound.denominator)
            ok = bool(ball >= y) if above else bool(ball <= y)
            bad += not ok
    return bad


def _domain_ok(kind, a: float, b: float) -> bool:
    if kind == "positive":
        return a > 1e-3
    if kind == "nonzero":
        return a > 1e-3 or b < -1e-3
    if kind == "tan":
        return -1.5 < a and b < 1.5
    return True


arb_intervals = st.builds(lambda c, w: (c - w, c + w), st.floats(-6, 6), st.one_of(st.floats(0, 1e-7), st.floats(0, 0.5), st.floats(0, 4)))


@pytest.mark.skipif(flint is None, reason="python-flint is not installed")
@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.sampled_from(sorted(ARB)), arb_intervals)
def test_elementary_lines_against_arb(name, ab):
    a, b = ab
    if not _domain_ok(ARB[name][1], a, b):
        return
    assert _arb_point_violations(name, a, b) == 0


# ---- every plant, both times: the closed loop and the decrease condition --------------------------
def _loop(name: str, time: str, seed: int = 0) -> ClosedLoop:
    s = systems.get(name)
    lo, hi = s.box
    torch.manual_seed(seed)
    V = LyapunovNet((hi - lo) / 2, hidden=(8, 8), n_features=3).to(D64)
    xi = s.params.nominal
    pi = PolicyNet((hi - lo) / 2, s.trim(xi), s.u_low, s.u_high, hidden=(6,)).to(D64)
    return ClosedLoop(s, V, pi, xi, time=time)


@pytest.mark.parametrize("name", ["pendulum", "car", "uav", "pvtol"])
@pytest.mark.parametrize("time", ["continuous", "discrete"])
@pytest.mark.parametrize("rel", [0.003, 0.1])
def test_every_plant_closed_loop_and_decrease(name, time, rel):
    cl = _loop(name, time)
    dec = Decrease(cl, kappa=0.1)
    gen = torch.Generator().manual_seed(7)
    box = random_boxes(cl.box.lo, cl.box.hi, 6, rel, gen)
    xs = samples(box, 40, gen)
    # f itself: the dynamics' relaxations (sin, cos, tan, products, division, saturation)
    f_vals = cl.f64(xs.reshape(-1, cl.n_x)).reshape(xs.shape)
    check_affine(cl.f(Affine.seed(box)), Affine.frame(box), xs, f_vals, lambda x: cl.f(Interval.point(x)), n_exact=2)
    # the decrease claim: V and g
    V, G = dec.bounds(box, "linear")
    v, g = dec.evaluate(xs.reshape(-1, cl.n_x))
    assert inside(V, v.reshape(xs.shape[:-1])) and inside(G, g.reshape(xs.shape[:-1]))
    # grad V by jets with Affine parts
    gV = grad_bounds(cl.V, box, method="linear")
    _, grads = cl.V_and_grad64(xs.reshape(-1, cl.n_x))
    assert inside(gV, grads.reshape(xs.shape))


def test_linear_is_tighter_than_intervals_on_small_boxes():
    """Not a soundness claim: a regression guard that the relaxations do their job (uav, 1% boxes)."""
    cl = _loop("uav", "continuous")
    dec = Decrease(cl)
    box = random_boxes(cl.box.lo, cl.box.hi, 8, 0.01, torch.Generator().manual_seed(3))
    _, Gi = dec.bounds(box, "interval")
    _, Gl = dec.bounds(box, "linear")
    assert float((Gl.hi - Gl.lo).mean()) < 0.5 * float((Gi.hi - Gi.lo).mean())


# ---- wiring: branch-and-bound, settings, leaves -------------------------------------------------
class _Quadratic(nn.Module):
    def __init__(self, S):
        super().__init__()
        self.register_buffer("S", torch.as_tensor(S, dtype=D64))

    def forward(self, x):
        return ((x @ self.S) * x).sum(-1)


class _Gain(nn.Module):
    def __init__(self, K):
        super().__init__()
        self.register_buffer("minus_KT", -torch.as_tensor(K, dtype=D64).T)

    def forward(self, x):
        return x @ self.minus_KT


def lqr_loop(time: str = "continuous") -> ClosedLoop:
    """The pendulum's LQR closed loop (nominal xi) with its quadratic V, on a box around 0."""
    import scipy.linalg as sla

    s = systems.get("pendulum")
    A = [[0.0, 1.0], [9.81, -0.5]]
    B = [[0.0], [1.0]]
    S = sla.solve_continuous_are(A, B, [[1.0, 0.0], [0.0, 1.0]], [[0.05]])
    K = [[v / 0.05 for v in row] for row in (torch.tensor(B, dtype=D64).T @ torch.as_tensor(S)).tolist()]
    return ClosedLoop(s, _Quadratic(S), _Gain(K), s.params.nominal, time=time,
                      box=(-0.5 * torch.ones(2), 0.5 * torch.ones(2)))


def test_branch_and_bound_with_linear_bounds_records_linear_leaves():
    prop = Decrease(lqr_loop())
    settings_ = BaBSettings(method="linear", time_limit=60.0, max_boxes=200_000)
    r = branch_and_bound(prop, rho=0.05, rho0=0.001, settings=settings_, record=True)
    assert r.status == "verified" and r.method == "linear"
    codes = np.asarray(r.tree[2])
    leaves = codes[codes >= LEAF_BASE]
    assert leaves.size > 0 and bool((leaves == LEAF_BASE + LEAF_RULES["linear"]).all())
    with pytest.raises(ValueError):
        BaBSettings(method="affine")


def test_checker_reproves_linear_leaves_its_own_way():
    """certify.check has no linear relaxations: a 'linear' leaf passes only when the checker's own rules
    close it, on the leaf or on its bisected parts."""
    from certify.check import LINEAR, RULE_TEXT, with_linear
    from certify.kernels.arith import Iv

    def narrow(X, rule):  # a judge that closes only boxes narrower than 0.1 (with any rule)
        return (X.hi - X.lo).max(-1) < 0.1

    judge = with_linear(narrow, RULE_TEXT)
    X = Iv(np.array([[0.0, 0.0], [0.0, 0.0]]), np.array([[0.05, 0.05], [0.5, 0.5]]))
    assert judge(X, np.array([LINEAR, LINEAR])).all()  # the wide leaf is bisected until it closes
    assert not judge(X, np.array([LINEAR, 2])).all()  # a non-linear rule is judged as recorded: no bisection
    never = with_linear(lambda X, rule: np.zeros(X.lo.shape[0], dtype=bool), RULE_TEXT)
    assert not never(X, np.array([LINEAR, LINEAR])).any()


@pytest.mark.slow
def test_certify_check_accepts_a_certificate_proven_by_linear_bounds(tmp_path):
    from certify.api import CertifySettings, certify_loop
    from certify.check import check
    from certify.search.roa import RoASettings
    from train import learn
    from train.checkpoint import load
    from train.settings import TrainSettings

    learn.lqr_checkpoint(TrainSettings(system="pendulum", xi={"m": 1.0, "L": 1.0, "b": 0.5})).save(tmp_path / "lqr.pt")
    ck = load(tmp_path / "lqr.pt")
    from certify.api import closed_loop

    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    bab = BaBSettings(method="linear", time_limit=30.0, n_samples=512)
    roa = RoASettings(bab=bab, time_budget=30.0, n_samples=1024, n_starts=3, face_samples=64, max_bisections=4,
                      volume_samples=2000, sim_samples=20, surface_samples=128, core=None)
    cert = certify_loop(cl, settings=CertifySettings(roa=roa, margins=None),
                        checkpoint={"path": str(tmp_path / "lqr.pt"), "sha256": ck.meta["sha256"]})
    cert.save(tmp_path / "cert.json")
    rep = check(tmp_path / "cert.json")
    assert rep.status == "valid", rep.text()


def test_certify_run_bounds_option():
    from certify.run import build_parser, settings_from_args

    def bab_method(*extra):
        args = build_parser().parse_args(["--ckpt", "c.pt", "--out", "o.json", *extra])
        return settings_from_args(args).roa.bab.method

    assert bab_method() == "mean_value"  # the default is unchanged
    assert bab_method("--bounds", "linear") == "linear"
    with pytest.raises(SystemExit) as e:
        bab_method("--bounds", "affine")
    assert e.value.code == 2


# ---- deliberate breaks: each must be caught -----------------------------------------------------
def _caught_by_suite() -> bool:
    """True when some check of this file's kinds finds a violation (exact oracle, samples, arb)."""
    try:
        if any(exact_violations(seed) for seed in range(8)):
            return True
        for name in ("tanh", "sin", "square", "relu", "reciprocal", "exp") if flint is not None else ():
            for a, b in ((-2.0, 1.5), (0.3, 0.30001), (-0.2, 0.1), (0.5, 3.0)):
                if _domain_ok(ARB[name][1], a, b) and _arb_point_violations(name, a, b):
                    return True
        for seed, act in ((0, "tanh"), (1, "relu"), (2, "sigmoid"), (3, "leaky")):
            torch.manual_seed(seed)
            net = Mixed(3, act, 6).to(D64)
            gen = torch.Generator().manual_seed(seed)
            box = random_boxes(-2.0 * torch.ones(3, dtype=D64), 2.0 * torch.ones(3, dtype=D64), 4, 0.5, gen)
            xs = samples(box, 60, gen)
            with torch.no_grad():
                values = net(xs)
            g = BoundGraph(net)
            check_affine(affine_bounds(g, box), Affine.frame(box), xs, values, lambda x: g(Interval.point(x)))
    except AssertionError:
        return True
    return False


def _no_slack(b, A, sA=None):
    return torch.zeros_like(b)


def _broken_product(self, o):  # the remainder (x - xm)(y - ym) dropped
    X, Y = self.iv, o.iv
    xm, ym = X.mid, Y.mid
    return self._scale(ym) + o._scale(xm) - Interval.point(xm) * Interval.point(ym)


def _flipped_side(self, s, lower):  # the sign split inverted: negative slopes take y's own side
    A1, b1 = (self.lA, self.lb) if lower else (self.uA, self.ub)
    A, b = A1 * s.unsqueeze(-1), b1 * s
    return A, (lin._down(b, A) if lower else lin._up(b, A)), lin._abs_sum(A)


def _taylor_without_curvature(Y, fn):  # f'' dropped from the pieces' Taylor form
    def no_hess(J):
        out = fn(J)
        if out.hess is not None:
            out = lin.Jet(out.val, out.grad, Interval.point(torch.zeros(out.hess.shape, dtype=D64)))
        return out

    return _smooth_lines_orig(Y, no_hess)


_smooth_lines_orig = lin._smooth_lines
_pwl_orig = Affine._pwl


def _pwl_without_kinks(self, fn_iv, kinks, slopes, fn_pts=None):
    return _pwl_orig(self, fn_iv, [], slopes, fn_pts)


def _square_upper_tangent(self):
    Y = self.iv
    m = Y.mid
    sq = Interval.point(m).square()
    return self._relax(2.0 * m, -sq.hi, 2.0 * m, -sq.lo, Y.square())


def _amax_first_upper(self, dim=-1, keepdim=False):
    d = dim % self.ndim
    first = self[(slice(None),) * d + (0,)]
    out = _amax_orig(self, dim, keepdim)
    return Affine(out.lA, out.lb, first.uA, first.ub, Interval(out.iv.lo, first.iv.hi), concretise=False)


_amax_orig = Affine.amax


def _linear_without_error(self, W, b=None):
    orig = lin.gamma
    try:
        lin.gamma = lambda n: 0.0
        return _linear_orig(self, W, b)
    finally:
        lin.gamma = orig


_linear_orig = Affine.linear

BREAKS = {
    "coefficient rounding not charged": ("_slack", _no_slack, lin),
    "linear layer rounding not charged": ("linear", _linear_without_error, Affine),
    "product remainder dropped": ("_product", _broken_product, Affine),
    "slope sign flipped": ("_side", _flipped_side, Affine),
    "curvature term dropped": ("_smooth_lines", _taylor_without_curvature, lin),
    "kinks not evaluated": ("_pwl", _pwl_without_kinks, Affine),
    "square's upper line a tangent": ("square", _square_upper_tangent, Affine),
    "max's upper form from a non-dominating element": ("amax", _amax_first_upper, Affine),
}


def test_the_suite_passes_unbroken():
    assert not _caught_by_suite()


@pytest.mark.parametrize("what", sorted(BREAKS))
def test_deliberate_breaks_are_caught(what, monkeypatch):
    attr, broken, owner = BREAKS[what]
    monkeypatch.setattr(owner, attr, broken)
    assert _caught_by_suite(), f"a break went unnoticed: {what}"

