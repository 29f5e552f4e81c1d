"""An independent oracle for the interval and jet rules: arb balls (python-flint, 256 bits).

Every check demands containment of the TRUE range, decided with certainty:

- a float64 bound is an exact rational, so ``arb(lo)`` is an exact ball (radius 0);
- the true range of a continuous function on [a, b] is [min C, max C] for the finite set C of
  its values at a, b and at the critical points inside [a, b]; each value in C is an arb ball
  (a rigorous enclosure of the exact real);
- arb's ``x <= y`` is True only when it holds for every pair of points of the two balls, so
  ``arb(lo) <= c`` proves lo <= c exactly. [lo, hi] encloses the range iff lo <= c <= hi for all
  c in C. An undecided comparison (a float within 2^-250 of a transcendental value) reads as a
  failure, so the test can only err towards reporting a bug, never towards passing one.

Whether a critical point (pi/2 + k pi, 0, ...) lies inside [a, b] is decided with arb as well;
an interval whose answer arb cannot decide is skipped (never the case for float endpoints and
irrational points, but the test must not guess). Operations that must refuse (tan across a pole,
1/X with 0 in X) are checked to raise IntervalError whenever arb proves the pole is inside.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from certify.bounds.intervals import Interval, IntervalError
from certify.bounds.jets import Jet

flint = pytest.importorskip("flint")
arb = flint.arb
PRECISIONS = (256, 1024, 4096)
flint.ctx.prec = PRECISIONS[0]

from tests.helpers.flint import verdict as flint_verdict  # noqa: E402  (after the importorskip)

D64 = torch.float64
FAST = settings(max_examples=300, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


def _pi():
    return arb.pi()  # at the current precision


# ---- intervals -------------------------------------------------------------------------------
def _interval(centre: float, width: float) -> tuple[float, float]:
    a, b = centre - 0.5 * width, centre + 0.5 * width
    return (a, b) if a <= b else (b, a)


centres = st.one_of(
    st.floats(-10, 10),
    st.floats(-1e-8, 1e-8),  # tiny, around 0
    st.floats(-1e-300, 1e-300),
    st.sampled_from([0.0, -0.0, 0.5 * math.pi, -0.5 * math.pi, math.pi, 2 * math.pi, -math.pi]),
)
widths = st.one_of(st.just(0.0), st.floats(0, 1e-12), st.floats(0, 1), st.floats(0, 12))
intervals = st.builds(_interval, centres, widths)
huge = st.builds(_interval, st.one_of(st.floats(-1.1e6, 1.1e6), st.floats(9.99e5, 1.001e6)), st.floats(0, 4))


def _decided_inside(points: list, a: float, b: float) -> list | None:
    """The balls among points that certainly lie in [a, b]; None if one is undecided."""
    inside = []
    for p in points:
        if bool(arb(a) <= p) and bool(p <= arb(b)):
            inside.append(p)
        elif not (bool(p < arb(a)) or bool(p > arb(b))):
            return None
    return inside


def _grid(phase, period, a: float, b: float) -> list:
    """The points phase + k period near [a, b] (a superset of those inside it)."""
    k0 = math.floor((a - float(phase)) / float(period)) - 1
    k1 = math.ceil((b - float(phase)) / float(period)) + 1
    return [phase + k * period for k in range(k0, k1 + 1)] if k1 - k0 < 64 else None


def _periodic_candidates(fn, a: float, b: float, max_phase, min_phase):
    """Values of sin/cos at a, b and +-1 where a maximum / minimum lies inside; None if undecided."""
    if b - a >= 7.0:
        return [arb(1), arb(-1)]
    cands = [fn(arb(a)), fn(arb(b))]
    for phase, value in ((max_phase, 1), (min_phase, -1)):
        inside = _decided_inside(_grid(phase(), 2 * _pi(), a, b), a, b)
        if inside is None:
            return None
        cands += [arb(value)] * bool(inside)
    return cands


def _box(a: float, b: float) -> Interval:
    return Interval(torch.tensor([a], dtype=D64), torch.tensor([b], dtype=D64))


def _bounds(X: Interval) -> tuple[float, float]:
    return float(X.lo[0]), float(X.hi[0])


def _check(X: Interval, candidates, what: str) -> None:
    """X encloses the range whose candidate values ``candidates()`` gives (None: skip); an
    undecided comparison is retried at higher precision, and fails if still undecided."""
    lo, hi = _bounds(X)
    for prec in PRECISIONS:
        flint.ctx.prec = prec
        try:
            cands = candidates()
            verdict = None if cands is None else flint_verdict(lo, hi, cands)
        finally:
            flint.ctx.prec = PRECISIONS[0]
        if cands is None:
            return
        if verdict is not None:
            break
    assert verdict, f"{what}: [{lo!r}, {hi!r}] misses the true range {cands}"


SIN = (lambda t: t.sin(), lambda: 0.5 * _pi(), lambda: -0.5 * _pi())
COS = (lambda t: t.cos(), lambda: arb(0), _pi)


@FAST
@given(st.one_of(intervals, huge))
def test_sin_cos(ab):
    a, b = ab
    for name, (fn, mx, mn) in (("sin", SIN), ("cos", COS)):
        _check(getattr(_box(a, b), name)(), lambda: _periodic_candidates(fn, a, b, mx, mn), f"{name}[{a!r}, {b!r}]")


MONOTONE = {
    "exp": lambda t: t.exp(),
    "tanh": lambda t: t.tanh(),
    "sigmoid": lambda t: 1 / (1 + (-t).exp()),
}


@FAST
@given(st.one_of(intervals, st.builds(_interval, st.floats(-700, 700), st.floats(0, 50))))
def test_monotone_functions(ab):
    a, b = ab
    for name, fn in MONOTONE.items():
        _check(getattr(_box(a, b), name)(), lambda: [fn(arb(a)), fn(arb(b))], f"{name}[{a!r}, {b!r}]")


@FAST
@given(st.one_of(intervals, st.builds(_interval, st.floats(0, 1e12), st.floats(0, 1e6))))
def test_sqrt(ab):
    a, b = ab
    X = _box(a, b)
    if b < 0:
        with pytest.raises(IntervalError):
            X.sqrt()
        return
    _check(X.sqrt(), lambda: [arb(max(a, 0.0)).sqrt(), arb(b).sqrt()], f"sqrt[{a!r}, {b!r}]")


def _tan_pole_inside(a: float, b: float) -> bool | None:
    grid = _grid(0.5 * _pi(), _pi(), a, b)
    if grid is None:
        return True
    inside = _decided_inside(grid, a, b)
    return None if inside is None else bool(inside)


@FAST
@given(st.one_of(intervals, st.builds(_interval, st.floats(-1.5707963, 1.5707963), st.floats(0, 1e-3))))
def test_tan(ab):
    a, b = ab
    pole = _tan_pole_inside(a, b)
    if pole is None:
        return
    try:
        T = _box(a, b).tan()
    except IntervalError:
        return  # refusing is always sound
    assert not pole, f"tan[{a!r}, {b!r}] crosses a pole but gave {_bounds(T)}"
    _check(T, lambda: [arb(a).tan(), arb(b).tan()], f"tan[{a!r}, {b!r}]")


@FAST
@given(intervals, st.integers(0, 9))
def test_integer_powers_and_square(ab, k):
    a, b = ab
    def cands():
        return [arb(a) ** k, arb(b) ** k] + ([arb(0)] if a <= 0 <= b and k > 0 else [])

    X = _box(a, b)
    _check(X**k, cands, f"[{a!r}, {b!r}]**{k}")
    if k == 2:
        _check(X.square(), cands, f"square[{a!r}, {b!r}]")
        _check(X * X, cands, f"[{a!r}, {b!r}] * itself")


@FAST
@given(intervals, intervals)
@example((0.0, 0.0), (2.225073858507e-311, 2.225073858507e-311))  # 0 / subnormal: 1/Y overflows, 0 * inf must be 0
def test_arithmetic_and_division(ab, cd):
    (a, b), (c, d) = ab, cd
    X, Y = _box(a, b), _box(c, d)
    def corners():
        return [(arb(x), arb(y)) for x in (a, b) for y in (c, d)]

    _check(X + Y, lambda: [x + y for x, y in corners()], "X + Y")
    _check(X - Y, lambda: [x - y for x, y in corners()], "X - Y")
    _check(X * Y, lambda: [x * y for x, y in corners()], "X * Y")
    if c <= 0 <= d:
        with pytest.raises(IntervalError):
            X / Y
        with pytest.raises(IntervalError):
            Y.reciprocal()
        return
    # x / y is monotone in x and in y on a box with y of one sign: its extremes are at corners
    _check(X / Y, lambda: [x / y for x, y in corners()], "X / Y")
    _check(Y.reciprocal(), lambda: [1 / arb(c), 1 / arb(d)], "1 / Y")


# ---- jets: value, first and second derivative parts ------------------------------------------
def _jet(a: float, b: float, name: str) -> Jet:
    return getattr(Jet.seed(_box(a, b).reshape(1, 1), 2), name)()


def _part(j: Jet, which: str) -> Interval:
    part = {"val": j.val, "grad": j.grad, "hess": j.hess}[which]
    return part.reshape(1)


def _atanh():
    return (1 / arb(3).sqrt()).atanh()  # tanh'' = -2 sech^2 tanh has its extremes at +- this


#: name -> the true derivatives' candidate sets on [a, b] (endpoints and interior extrema)
JET_PARTS = {
    "sin": {"grad": lambda a, b: _periodic_candidates(*COS[:1], a, b, *COS[1:]),
            "hess": lambda a, b: _neg(_periodic_candidates(*SIN[:1], a, b, *SIN[1:]))},
    "cos": {"grad": lambda a, b: _neg(_periodic_candidates(*SIN[:1], a, b, *SIN[1:])),
            "hess": lambda a, b: _neg(_periodic_candidates(*COS[:1], a, b, *COS[1:]))},
    "exp": {"grad": lambda a, b: [arb(a).exp(), arb(b).exp()], "hess": lambda a, b: [arb(a).exp(), arb(b).exp()]},
    "tanh": {"grad": lambda a, b: _with_extrema(lambda t: 1 - t.tanh() ** 2, a, b, [arb(0)]),
             "hess": lambda a, b: _with_extrema(lambda t: -2 * t.tanh() * (1 - t.tanh() ** 2), a, b, [_atanh(), -_atanh()])},
    "sigmoid": {"grad": lambda a, b: _with_extrema(lambda t: _sig(t) * (1 - _sig(t)), a, b, [arb(0)])},
}


def _values(name: str, a: float, b: float) -> list | None:
    """The true range's candidates of the function itself (the jet's value part)."""
    if name in MONOTONE:
        return [MONOTONE[name](arb(a)), MONOTONE[name](arb(b))]
    fn, mx, mn = SIN if name == "sin" else COS
    return _periodic_candidates(fn, a, b, mx, mn)


def _sig(t):
    return 1 / (1 + (-t).exp())


def _neg(cands):
    return None if cands is None else [-c for c in cands]


def _with_extrema(fn, a: float, b: float, critical: list) -> list | None:
    inside = _decided_inside(critical, a, b)
    return None if inside is None else [fn(arb(a)), fn(arb(b))] + [fn(p) for p in inside]


jet_intervals = st.builds(_interval, st.one_of(st.floats(-10, 10), st.floats(-1e-6, 1e-6)),
                          st.one_of(st.just(0.0), st.floats(0, 1e-6), st.floats(0, 8)))


@pytest.mark.slow
@FAST
@given(jet_intervals)
def test_jet_derivative_parts(ab):
    a, b = ab
    for name, parts in JET_PARTS.items():
        j = _jet(a, b, name)
        _check(_part(j, "val"), lambda: _values(name, a, b), f"jet {name}.val on [{a!r}, {b!r}]")
        for which, cands in parts.items():
            _check(_part(j, which), lambda: cands(a, b), f"jet {name}.{which} on [{a!r}, {b!r}]")


@pytest.mark.slow
@FAST
@given(st.builds(_interval, st.floats(1e-6, 100), st.floats(0, 1e-6 * 0.9)))
def test_jet_sqrt_and_tan(ab):
    a, b = ab
    j = _jet(a, b, "sqrt")
    _check(_part(j, "grad"), lambda: [1 / (2 * arb(a).sqrt()), 1 / (2 * arb(b).sqrt())], "jet sqrt.grad")
    t = 0.7 * math.tanh(a)  # inside (-pi/2, pi/2)
    jt = _jet(t, t + (b - a), "tan")
    lo, hi = t, t + (b - a)
    _check(_part(jt, "grad"), lambda: _with_extrema(lambda s: 1 + s.tan() ** 2, lo, hi, [arb(0)]), "jet tan.grad")
