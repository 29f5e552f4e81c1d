"""An independent oracle for the checker's own arithmetic (:mod:`certify.kernels.arith`): arb balls
(python-flint) and exact rationals (:class:`fractions.Fraction`).

What a passing test proves, and why the oracle can only err towards reporting a bug:

- a float64 bound is an exact rational, so ``arb(lo)`` is an exact ball (radius 0) and
  ``Fraction(lo)`` is exact;
- the true range of a continuous function on [a, b] is [min C, max C] for the finite set C of its
  values at a, b and at the critical points inside [a, b]; each value in C is an arb ball (a
  rigorous enclosure of the exact real). For monotone pieces C is the endpoints; for sin/cos it is
  the endpoints plus +-1 where arb proves an extremum lies inside. So C holds the extremes of the
  range, not just sample points, and "every c in C inside [lo, hi]" means the checker's interval
  encloses the whole true range;
- arb's ``x <= y`` is True only when it holds for every pair of points of the two balls, so
  ``arb(lo) <= c`` proves lo <= c exactly. An undecided comparison is retried at higher
  precision and counts as a failure if still undecided; a NaN bound is a failure (not an enclosure);
- sums, linear maps and dot products of float intervals have an exactly computable true range
  (sums of corner extremes): compared with :class:`Fraction`, exactly;
- jets (value, gradient, Hessian, third derivatives over a box) are compared with the true
  derivatives at sample points of the box (corners, centre, a random point), computed by a
  truncated multivariate Taylor arithmetic over arb written here (:class:`TP`): univariate
  functions enter only through arb's own power series (``arb_series``), products through
  polynomial multiplication, so no derivative formula of the checker is reused.

Every random test is derandomised (a fixed example sequence) and each example checks a batch of
cases. The planted-bug tests at the end patch one rule to be slightly too tight and assert that the
same oracle functions report it (the oracle has teeth), with the unpatched rule as a control.
"""

from __future__ import annotations

import itertools
import math
import operator
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import certify.kernels.arith as ca
from certify.kernels.arith import Iv, Jet, Kink, centred, dot, mean_value, stack

flint = pytest.importorskip("flint")
arb, arb_series = flint.arb, flint.arb_series
PRECISIONS = (256, 1024, 4096)
flint.ctx.prec = PRECISIONS[0]

N_OPS = 400  # examples per interval-operation test (each a batch of up to 8 cases)
N_JETS = 150  # examples per jet test (each up to 2 boxes x 6 points, every entry of the jet)
PROFILE = settings(max_examples=N_OPS, deadline=None, derandomize=True, database=None,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
JET_PROFILE = settings(PROFILE, max_examples=N_JETS)

from tests.helpers.flint import verdict as _flint_verdict  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")  # overflow to inf is part of the inputs


# ---- the decision procedure --------------------------------------------------------------------
def _verdict(lo: float, hi: float, balls: list) -> bool | None:
    """True if lo <= c <= hi for every ball c, False if some c is certainly outside (or a bound is
    NaN), None if undecided at this precision (tests/bounds/test_flint_oracle.py's procedure)."""
    if math.isnan(lo) or math.isnan(hi):
        return False
    return _flint_verdict(lo, hi, balls)


def _enclosure_failure(lo: float, hi: float, candidates, what: str) -> str | None:
    """None if [lo, hi] encloses every ball of ``candidates()`` (recomputed per precision; None:
    undecidable input, skipped), else a message. Undecided at every precision is a failure."""
    cands = None
    try:
        for prec in PRECISIONS:
            flint.ctx.prec = prec
            cands = candidates()
            if cands is None:
                return None
            verdict = _verdict(lo, hi, cands)
            if verdict is not None:
                break
    finally:
        flint.ctx.prec = PRECISIONS[0]
    return None if verdict else f"{what}: [{lo!r}, {hi!r}] misses {cands}"


def _fraction_failure(lo: float, hi: float, exact_lo: Fraction, exact_hi: Fraction, what: str) -> str | None:
    """None if [lo, hi] contains the exact rational range [exact_lo, exact_hi] (inf bounds allowed)."""
    if math.isnan(lo) or math.isnan(hi):
        return f"{what}: NaN bound [{lo!r}, {hi!r}]"
    ok_lo = lo == -math.inf or (lo != math.inf and Fraction(lo) <= exact_lo)
    ok_hi = hi == math.inf or (hi != -math.inf and Fraction(hi) >= exact_hi)
    return None if ok_lo and ok_hi else f"{what}: [{lo!r}, {hi!r}] misses [{float(exact_lo)!r}, {float(exact_hi)!r}]"


def _assert_none(failures: list) -> None:
    assert not failures, "\n".join(failures[:10])


# ---- random inputs -----------------------------------------------------------------------------
def _nudge(x: float, k: int) -> float:
    """x moved k ulps (k < 0: down), staying finite (the checker's boxes are finite)."""
    for _ in range(abs(k)):
        y = float(np.nextafter(x, math.inf if k > 0 else -math.inf))
        x = y if math.isfinite(y) else x
    return x


def _near_half_pi(k: int, d: int) -> float:
    """The float nearest k pi / 2, moved d ulps: near the zeros, extrema and poles of sin, cos, tan."""
    return _nudge(float(arb.pi() * k / 2), d)


SPECIAL = [0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, -2.2250738585072014e-308, 2.0**-1000,
           1.0, -1.0, 0.1, 0.2, 0.3, 1e300, -1e300, 1.7976931348623157e308, -1.7976931348623157e308,
           math.pi, -math.pi, 0.5 * math.pi, -0.5 * math.pi, 2 * math.pi, 20.0, -20.0, 710.0]

reals = st.one_of(
    st.floats(-10, 10),
    st.floats(-1e-6, 1e-6),  # tiny
    st.floats(-1e-299, 1e-299),  # around TINY = 2^-1000 ~ 9.3e-302
    st.floats(-1e-307, 1e-307),  # subnormal-ish (the smallest normal is 2.2e-308)
    st.floats(-1e6, 1e6),
    st.floats(-1e300, 1e300),  # huge: products overflow
    st.sampled_from(SPECIAL),
    st.builds(_near_half_pi, st.integers(-10**6, 10**6), st.integers(-3, 3)),
)


def _sorted(a: float, b: float) -> tuple[float, float]:
    return (a, b) if a <= b else (b, a)


def _around(c: float, w: float) -> tuple[float, float]:
    return _sorted(c - 0.5 * w, c + 0.5 * w)


intervals = st.one_of(
    st.builds(_sorted, reals, reals),  # often wide and sign-straddling
    reals.map(lambda a: (a, a)),  # degenerate point intervals
    st.builds(lambda a, k: (a, _nudge(a, k)), reals, st.integers(1, 3)),  # a few ulps wide
    st.builds(_around, reals, st.one_of(st.floats(0, 1e-9), st.floats(0, 1), st.floats(0, 10))),
)
batches = st.lists(intervals, min_size=1, max_size=8)


def _arrays(batch) -> tuple[np.ndarray, np.ndarray]:
    return np.array([a for a, _ in batch]), np.array([b for _, b in batch])


def _random_batch(rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A numpy-drawn batch in the spirit of ``intervals`` (for the planted-bug tests)."""
    scale = 10.0 ** rng.integers(-12, 6, size)
    a = rng.uniform(-1, 1, size) * scale
    w = np.where(rng.random(size) < 0.2, 0.0, rng.uniform(0, 1, size) * scale)
    return a, a + w


# ---- interval operations -----------------------------------------------------------------------
HALF_PI = lambda: arb.pi() / 2  # noqa: E731 (at the current precision)


def _extremum_inside(phase: arb, a: float, b: float) -> bool | None:
    """Whether some phase + 2 pi k lies in [a, b] (b - a < 7), decided by arb; None if undecided."""
    period = 2 * arb.pi()
    k0 = int((((arb(a) - phase) / period).mid()).floor().unique_fmpz())
    found = False
    for k in range(k0 - 1, k0 + 3):
        p = phase + k * period
        if bool(arb(a) <= p) and bool(p <= arb(b)):
            found = True
        elif not (bool(p < arb(a)) or bool(p > arb(b))):
            return None
    return found


def _trig(fn, a: float, b: float, top, bottom) -> list | None:
    """sin/cos's candidates on [a, b]: the endpoints, +1 / -1 where a maximum / minimum is inside."""
    if b - a >= 7.0:
        return [arb(1), arb(-1)]
    cands = [fn(arb(a)), fn(arb(b))]
    if a == b:
        return cands
    for phase, value in ((top(), 1), (bottom(), -1)):
        inside = _extremum_inside(phase, a, b)
        if inside is None:
            return None
        if inside:
            cands.append(arb(value))
    return cands


#: name -> (the checker's operation on an Iv, the candidate set of the true range on [a, b])
UNARY = {
    "neg": (lambda X: -X, lambda a, b: [-arb(a), -arb(b)]),
    "sqr": (Iv.sqr, lambda a, b: [arb(a) ** 2, arb(b) ** 2] + ([arb(0)] if a <= 0 <= b else [])),
    "sqrt": (Iv.sqrt, lambda a, b: [arb(max(a, 0.0)).sqrt(), arb(max(b, 0.0)).sqrt()]),  # of the part >= 0
    "tanh": (ca.tanh, lambda a, b: [arb(a).tanh(), arb(b).tanh()]),
    "sin": (ca.sin, lambda a, b: _trig(lambda t: t.sin(), a, b, HALF_PI, lambda: -HALF_PI())),
    "cos": (ca.cos, lambda a, b: _trig(lambda t: t.cos(), a, b, lambda: arb(0), arb.pi)),
}


#: the functions' ranges: a bound at or beyond one holds by mathematics (tanh(1420) = 1 - 2e-1233
#: < 1 cannot be told from 1 by a 4096-bit ball, but tanh < 1 everywhere)
RANGE = {"tanh": (-1.0, 1.0), "sin": (-1.0, 1.0), "cos": (-1.0, 1.0)}


def _unary_failures(name: str, lo: np.ndarray, hi: np.ndarray) -> list:
    fn, cands = UNARY[name]
    Y = fn(Iv(lo, hi))
    rlo, rhi = RANGE.get(name, (-math.inf, math.inf))
    ylo = np.where(Y.lo <= rlo, -math.inf, Y.lo)  # (NaN stays NaN: a failure)
    yhi = np.where(Y.hi >= rhi, math.inf, Y.hi)
    return [m for i, (a, b) in enumerate(zip(lo.tolist(), hi.tolist()))
            if (m := _enclosure_failure(float(ylo[i]), float(yhi[i]), lambda: cands(a, b), f"{name}[{a!r}, {b!r}]"))]


@PROFILE
@given(batches)
def test_unary_operations(batch):
    """neg, sqr, sqrt (of the nonnegative part), tanh, sin, cos enclose the true range on every
    interval: points, ulp-wide, wide, subnormal, huge, and next to the zeros / extrema of sin, cos."""
    lo, hi = _arrays(batch)
    _assert_none([m for name in UNARY for m in _unary_failures(name, lo, hi)])


def _pole_inside(a: float, b: float) -> bool | None:
    """Whether some pi/2 + k pi lies in [a, b], decided by arb (None: undecided or too wide to list)."""
    if b - a >= 4.0:  # (wider than pi)
        return True
    inside = [_extremum_inside(HALF_PI() + s, a, b) for s in (arb(0), arb.pi())]
    return None if None in inside else any(inside)


def _tan_failures(lo: np.ndarray, hi: np.ndarray) -> list:
    edge = 0.5 * math.pi - 1e-9
    ok = (lo > -edge) & (hi < edge)
    failures = []
    for a, b in zip(lo[~ok].tolist(), hi[~ok].tolist()):
        try:
            ca.tan(Iv(a, b))
            failures.append(f"tan[{a!r}, {b!r}] reaches +-pi/2 - 1e-9 but was not refused")
        except ArithmeticError:
            pass
    if ok.any():
        Y = ca.tan(Iv(lo[ok], hi[ok]))
        for i, (a, b) in enumerate(zip(lo[ok].tolist(), hi[ok].tolist())):
            if _pole_inside(a, b) is not False:
                failures.append(f"tan[{a!r}, {b!r}] accepted an interval arb cannot clear of poles")
            elif m := _enclosure_failure(float(Y.lo[i]), float(Y.hi[i]), lambda: [arb(a).tan(), arb(b).tan()],
                                         f"tan[{a!r}, {b!r}]"):
                failures.append(m)
    return failures


near_poles = st.builds(_around, st.one_of(st.floats(-1.5707963, 1.5707963), st.sampled_from([1.5707963, -1.5707963])),
                       st.one_of(st.just(0.0), st.floats(0, 1e-8), st.floats(0, 1e-3)))


@PROFILE
@given(st.lists(st.one_of(intervals, near_poles), min_size=1, max_size=8))
def test_tan(batch):
    """tan encloses the true range on intervals inside (-pi/2 + 1e-9, pi/2 - 1e-9) (proven free of
    poles by arb) and refuses (ArithmeticError) every other interval."""
    _assert_none(_tan_failures(*_arrays(batch)))


BINARY = {
    "+": (operator.add, operator.add),
    "-": (operator.sub, operator.sub),
    "*": (operator.mul, operator.mul),
    "/": (operator.truediv, operator.truediv),
}


def _binary_failures(op: str, X: tuple, Y: tuple) -> list:
    """X op Y elementwise; the true range of + - * / (y of one sign) on a box is at its corners."""
    fn, afn = BINARY[op]
    Z = fn(Iv(*X), Iv(*Y))
    failures = []
    for i, (a, b, c, d) in enumerate(zip(*(np.broadcast_arrays(*X, *Y)))):
        corners = [(x, y) for x in (float(a), float(b)) for y in (float(c), float(d))]
        lo, hi = float(np.broadcast_to(Z.lo, Z.shape)[i]), float(np.broadcast_to(Z.hi, Z.shape)[i])
        m = _enclosure_failure(lo, hi, lambda: [afn(arb(x), arb(y)) for x, y in corners],
                               f"[{a!r}, {b!r}] {op} [{c!r}, {d!r}]")
        failures += [m] if m else []
    return failures


@pytest.mark.slow
@PROFILE
@given(st.lists(st.tuples(intervals, intervals), min_size=1, max_size=8))
def test_binary_operations(pairs):
    """X + Y, X - Y, X * Y and X / Y (Y of one sign) enclose the true range, elementwise; X / Y
    with 0 in some Y raises ZeroDivisionError."""
    X, Y = _arrays([p for p, _ in pairs]), _arrays([q for _, q in pairs])
    failures = [m for op in "+-*" for m in _binary_failures(op, X, Y)]
    signed = (Y[0] > 0) | (Y[1] < 0)
    if signed.any():
        failures += _binary_failures("/", (X[0][signed], X[1][signed]), (Y[0][signed], Y[1][signed]))
    if not signed.all():
        with pytest.raises(ZeroDivisionError):
            Iv(*X) / Iv(*Y)
    _assert_none(failures)


@PROFILE
@given(batches, st.one_of(reals, st.sampled_from([0.1, 3.0, -2.5])))
def test_mixed_scalar_operands(batch, s):
    """Float and ndarray operands (radd, rsub, rmul, rtruediv, ndarray on the left deferring to Iv)
    are treated as point intervals: c + X, c - X, X - c, c * X, arr * X, X / c, c / X enclose the truth."""
    lo, hi = _arrays(batch)
    X = Iv(lo, hi)
    arr = np.full(lo.shape, s)
    cases = [(s + X, operator.add, True), (arr + X, operator.add, True), (s - X, operator.sub, True),
             (X - s, operator.sub, False), (s * X, operator.mul, True), (arr * X, operator.mul, True)]
    if s != 0:
        cases.append((X / s, operator.truediv, False))
    signed = bool(np.all((lo > 0) | (hi < 0)))
    if signed:
        cases.append((s / X, operator.truediv, True))
    failures = []
    for Z, afn, scalar_left in cases:
        for i, (a, b) in enumerate(zip(lo.tolist(), hi.tolist())):
            def cands(a=a, b=b, afn=afn, left=scalar_left):
                return [afn(arb(s), arb(x)) if left else afn(arb(x), arb(s)) for x in (a, b)]
            m = _enclosure_failure(float(Z.lo[i]), float(Z.hi[i]), cands, f"{afn.__name__}({s!r}, [{a!r}, {b!r}])")
            failures += [m] if m else []
    _assert_none(failures)


@pytest.mark.slow
@PROFILE
@given(st.lists(st.tuples(intervals, intervals, st.floats(0, 1)), min_size=1, max_size=8))
def test_exact_operations(rows):
    """intersect, mag and clamp are exact: intersect is [max lo, min hi] and keeps every common
    point; mag is max |x|; clamp(a, b) is [clip lo, clip hi] and contains clip(x) for x in X."""
    X, Y = _arrays([r[0] for r in rows]), _arrays([r[1] for r in rows])
    u = np.array([r[2] for r in rows])
    I = Iv(*X).intersect(Iv(*Y))
    assert np.array_equal(I.lo, np.maximum(X[0], Y[0])) and np.array_equal(I.hi, np.minimum(X[1], Y[1]))
    common = np.clip((1 - u) * I.lo + u * I.hi, I.lo, I.hi)  # a common point where they meet
    meet = I.lo <= I.hi
    assert np.all((X[0] <= common) & (common <= X[1]) & (Y[0] <= common) & (common <= Y[1]) | ~meet)
    M = Iv(*X).mag()
    x = np.clip((1 - u) * X[0] + u * X[1], X[0], X[1])  # (no overflow for huge bounds)
    assert np.array_equal(M, np.maximum(np.abs(X[0]), np.abs(X[1]))) and np.all(np.abs(x) <= M)
    a, b = _sorted(float(Y[0][0]), float(Y[1][-1]))
    C = Iv(*X).clamp(a, b)
    assert np.all((C.lo <= np.clip(x, a, b)) & (np.clip(x, a, b) <= C.hi))
    assert np.array_equal(C.lo, np.clip(X[0], a, b)) and np.array_equal(C.hi, np.clip(X[1], a, b))


# ---- sums, linear maps, dot products: exact rational ranges ------------------------------------
#: magnitudes for the summing operations: up to 1e300, so no sum of these few terms overflows
#: (an overflowing sum gives a NaN bound, see test_overflow_never_gives_a_wrong_finite_bound)
sum_reals = st.one_of(st.floats(-10, 10), st.floats(-1e-6, 1e-6), st.floats(-1e-307, 1e-307),
                      st.floats(-1e300, 1e300), st.sampled_from([0.0, 0.1, 0.2, 0.3, 1.0, -1.0, 1e16, -1e16, 5e-324]))
sum_intervals = st.one_of(st.builds(_sorted, sum_reals, sum_reals), sum_reals.map(lambda a: (a, a)),
                          st.builds(lambda a, k: (a, _nudge(a, k)), sum_reals, st.integers(1, 3)))


def _grid(draw, shape: tuple, elems) -> tuple[np.ndarray, np.ndarray]:
    items = draw(st.lists(elems, min_size=math.prod(shape), max_size=math.prod(shape)))
    lo, hi = _arrays(items)
    return lo.reshape(shape), hi.reshape(shape)


def _frac_product_range(a: float, b: float, c: float, d: float) -> tuple[Fraction, Fraction]:
    p = [Fraction(x) * Fraction(y) for x in (a, b) for y in (c, d)]
    return min(p), max(p)


def _sum_failures(lo: np.ndarray, hi: np.ndarray, axis: int) -> list:
    S = Iv(lo, hi).sum(axis)
    L, H = np.moveaxis(lo, axis, -1), np.moveaxis(hi, axis, -1)
    return [m for i in range(L.shape[0])
            if (m := _fraction_failure(float(S.lo[i]), float(S.hi[i]), sum(map(Fraction, L[i].tolist())),
                                       sum(map(Fraction, H[i].tolist())), f"sum {L[i].tolist()}..{H[i].tolist()}"))]


@pytest.mark.slow
@PROFILE
@given(st.data(), st.integers(1, 4), st.integers(1, 9), st.sampled_from([-1, 0]))
def test_sum(data, rows, n, axis):
    """Iv.sum over either axis contains the exact rational range [sum lo, sum hi], with cancellation
    (1e16 + 0.1 - 1e16), subnormals and huge terms."""
    shape = (rows, n) if axis == -1 else (n, rows)
    _assert_none(_sum_failures(*_grid(data.draw, shape, sum_intervals), axis))


weights = st.one_of(st.floats(-10, 10), st.floats(-1e-8, 1e-8), st.sampled_from([0.0, 1.0, -1.0, 0.1, 3.0]))


def _linear_failures(lo: np.ndarray, hi: np.ndarray, W: np.ndarray, b: np.ndarray | None) -> list:
    Y = Iv(lo, hi).linear(W, b)
    failures = []
    for r, o in itertools.product(range(lo.shape[0]), range(W.shape[0])):
        terms = [_frac_product_range(float(W[o, i]), float(W[o, i]), float(lo[r, i]), float(hi[r, i]))
                 for i in range(W.shape[1])]
        bias = Fraction(0) if b is None else Fraction(float(b[o]))
        m = _fraction_failure(float(Y.lo[r, o]), float(Y.hi[r, o]), sum(t[0] for t in terms) + bias,
                              sum(t[1] for t in terms) + bias, f"linear row {r} out {o}")
        failures += [m] if m else []
    return failures


@pytest.mark.slow
@PROFILE
@given(st.data(), st.integers(1, 3), st.integers(1, 8), st.integers(1, 3), st.booleans())
def test_linear(data, rows, n, out, bias):
    """Iv.linear(W, b) (x @ W.T + b, W a point matrix) contains the exact rational range of each
    output over the box: sum_i min/max(W_oi lo_i, W_oi hi_i) + b_o."""
    lo, hi = _grid(data.draw, (rows, n), sum_intervals)
    W = np.array(data.draw(st.lists(weights, min_size=out * n, max_size=out * n))).reshape(out, n)
    b = np.array(data.draw(st.lists(sum_reals, min_size=out, max_size=out))) if bias else None
    _assert_none(_linear_failures(lo, hi, W, b))


def _dot_failures(X: tuple, A: tuple) -> list:
    """dot(X, A)[r, m] against the exact range sum_k hull(corners of X[r, k] A[m, k]), as a Fraction
    and as an arb sum of the corner-product balls."""
    Z = dot(Iv(*X), Iv(*A))
    failures = []
    for r, m in itertools.product(range(X[0].shape[0]), range(A[0].shape[0])):
        ks = range(A[0].shape[1])
        pts = [((float(X[0][r, k]), float(X[1][r, k])), (float(A[0][m, k]), float(A[1][m, k]))) for k in ks]
        terms = [_frac_product_range(*x, *a) for x, a in pts]
        lo, hi = float(Z.lo[r, m]), float(Z.hi[r, m])
        msg = _fraction_failure(lo, hi, sum(t[0] for t in terms), sum(t[1] for t in terms), f"dot [{r}, {m}]")

        def balls(pts=pts):
            prods = [[arb(x) * arb(a) for x in xs for a in as_] for xs, as_ in pts]
            lo_terms = [min(p, key=lambda z: z.mid()) for p in prods]  # (exact at 256 bits: 106-bit products)
            hi_terms = [max(p, key=lambda z: z.mid()) for p in prods]
            return [sum(lo_terms, arb(0)), sum(hi_terms, arb(0))]
        msg = msg or _enclosure_failure(lo, hi, balls, f"dot [{r}, {m}] (arb)")
        failures += [msg] if msg else []
    return failures


@pytest.mark.slow
@PROFILE
@given(st.data(), st.integers(1, 3), st.integers(1, 6), st.integers(1, 3))
def test_dot(data, rows, k, m):
    """dot(X, A) (interval matrix product, midpoint-radius) contains the exact range of every entry,
    checked as a Fraction and as an arb sum; huge entries that overflow give [-inf, inf], never NaN."""
    X = _grid(data.draw, (rows, k), intervals)
    A = _grid(data.draw, (m, k), intervals)
    _assert_none(_dot_failures(X, A))


def test_overflow_never_gives_a_wrong_finite_bound():
    """Where the float sums overflow, sum and linear return a non-finite bound (inf, or NaN: not an
    enclosure, but every comparison with NaN is False, so the checker's tests `lo > c`, `hi < c`
    fail safe), never a finite bound that misses the true value; dot returns [-inf, inf]."""
    big = np.array([[1e308, 1e308, -1e300]])
    for Y, exact in ((Iv(big).sum(), Fraction(2 * 10**308 - 10**300)),
                     (Iv(big).linear(np.array([[1.0, 1.0, 1.0]])), Fraction(2 * 10**308 - 10**300))):
        lo, hi = float(np.ravel(Y.lo)[0]), float(np.ravel(Y.hi)[0])
        assert math.isnan(lo) or lo == -math.inf or Fraction(lo) <= exact
        assert math.isnan(hi) or hi == math.inf
        assert not (lo > 0) and not (hi < 1e308)  # the checker's comparisons on it fail safe
    Z = dot(Iv(big), Iv(np.array([[1.0, 1.0, 1.0]])))
    assert Z.lo[0, 0] == -math.inf and Z.hi[0, 0] == math.inf


# ---- jets: a truncated Taylor arithmetic over arb (the oracle) ---------------------------------
class _Monomials:
    """The monomials of degree <= 3 in n variables and the product table of their exponents."""

    _cache: dict = {}

    def __init__(self, n: int):
        self.n = n
        self.exps = [e for d in range(4) for e in itertools.product(range(4), repeat=n) if sum(e) == d]
        index = {e: i for i, e in enumerate(self.exps)}
        self.pairs = [(i, j, index[tuple(x + y for x, y in zip(a, b))]) for i, a in enumerate(self.exps)
                      for j, b in enumerate(self.exps) if sum(a) + sum(b) <= 3]
        self.index = index

    @classmethod
    def of(cls, n: int) -> "_Monomials":
        if n not in cls._cache:
            cls._cache[n] = cls(n)
        return cls._cache[n]


class TP:
    """f(x0 + d) truncated after degree 3 in d (n variables), arb coefficients c_alpha = D^alpha f / alpha!."""

    def __init__(self, c: list, mono: _Monomials):
        self.c, self.mono = c, mono

    @staticmethod
    def const(v, mono: _Monomials) -> "TP":
        return TP([arb(v)] + [arb(0)] * (len(mono.exps) - 1), mono)

    @staticmethod
    def var(i: int, x0: float, mono: _Monomials) -> "TP":
        t = TP.const(x0, mono)
        t.c[mono.index[tuple(int(j == i) for j in range(mono.n))]] = arb(1)
        return t

    def _lift(self, o) -> "TP":
        return o if isinstance(o, TP) else TP.const(o, self.mono)

    def __add__(self, o) -> "TP":
        o = self._lift(o)
        return TP([a + b for a, b in zip(self.c, o.c)], self.mono)

    __radd__ = __add__

    def __neg__(self) -> "TP":
        return TP([-a for a in self.c], self.mono)

    def __sub__(self, o) -> "TP":
        return self + (-self._lift(o))

    def __rsub__(self, o) -> "TP":
        return self._lift(o) - self

    def __mul__(self, o) -> "TP":
        if not isinstance(o, TP):
            return TP([a * arb(o) for a in self.c], self.mono)
        out = [arb(0)] * len(self.c)
        for i, j, k in self.mono.pairs:
            out[k] += self.c[i] * o.c[j]
        return TP(out, self.mono)

    __rmul__ = __mul__

    def __pow__(self, k: int) -> "TP":
        out = self
        for _ in range(k - 1):
            out = out * self
        return out

    def compose(self, series: arb_series) -> "TP":
        """phi(self) for phi's Taylor coefficients at self's value (arb's power series: independent of
        the checker's derivative rules): phi(u0 + d) = sum_k phi_k d^k."""
        co = series.coeffs() + [arb(0)] * 4
        d = TP([arb(0)] + self.c[1:], self.mono)
        d2 = d * d
        return TP.const(0, self.mono) + co[0] + d * co[1] + d2 * co[2] + d2 * d * co[3]

    def _s(self) -> arb_series:
        return arb_series([self.c[0], 1], prec=4)

    def tanh(self) -> "TP":
        return self.compose(1 - 2 * ((2 * self._s()).exp() + 1).inv())

    def sin(self) -> "TP":
        return self.compose(self._s().sin())

    def cos(self) -> "TP":
        return self.compose(self._s().cos())

    def tan(self) -> "TP":
        return self.compose(self._s().tan())

    def reciprocal(self) -> "TP":
        return self.compose(self._s().inv())

    def __truediv__(self, o) -> "TP":
        return self * self._lift(o).reciprocal()

    def __rtruediv__(self, o) -> "TP":
        return self._lift(o) * self.reciprocal()

    def clamp(self, a: float, b: float) -> "TP":
        u = self.c[0]
        if bool(u > arb(a)) and bool(u < arb(b)):
            return self
        if bool(u < arb(a)) or bool(u > arb(b)):
            return TP.const(a if bool(u < arb(a)) else b, self.mono)
        raise ValueError("sample point at a kink")

    def deriv(self, idx: tuple) -> arb:
        """D_idx f(x0) for a tuple of variable indices (the mixed partial of that order)."""
        alpha = tuple(idx.count(i) for i in range(self.mono.n))
        return self.c[self.mono.index[alpha]] * math.prod(math.factorial(a) for a in alpha)


class TVec:
    """A vector of TP (the value axis of a Jet), with the Jet operations the networks use."""

    def __init__(self, parts: list):
        self.parts = parts

    @staticmethod
    def seed(x0: list, mono: _Monomials) -> "TVec":
        return TVec([TP.var(i, float(x), mono) for i, x in enumerate(x0)])

    def linear(self, W: np.ndarray, b: np.ndarray | None = None) -> "TVec":
        out = []
        for o in range(W.shape[0]):
            acc = TP.const(0 if b is None else float(b[o]), self.parts[0].mono)
            for i, p in enumerate(self.parts):
                acc = acc + p * float(W[o, i])
            out.append(acc)
        return TVec(out)

    def _map(self, f) -> "TVec":
        return TVec([f(p) for p in self.parts])

    def tanh(self):
        return self._map(TP.tanh)

    def sin(self):
        return self._map(TP.sin)

    def cos(self):
        return self._map(TP.cos)

    def tan(self):
        return self._map(TP.tan)

    def reciprocal(self):
        return self._map(TP.reciprocal)

    def clamp(self, a, b):
        return self._map(lambda p: p.clamp(a, b))

    def __mul__(self, o):
        if isinstance(o, TVec):
            return TVec([p * q for p, q in zip(self.parts, o.parts)])
        return self._map(lambda p: p * o)

    def __add__(self, o):
        return self._map(lambda p: p + o)

    __radd__ = __add__

    def __pow__(self, k):
        return self._map(lambda p: p**k)

    def __getitem__(self, i) -> TP:
        return self.parts[i]

    def sum(self) -> TP:
        acc = self.parts[0]
        for p in self.parts[1:]:
            acc = acc + p
        return acc


# ---- random networks, run by both the checker's Jets and the oracle ----------------------------
ACTS = ("tanh", "sin", "cos", "tan", "recip", "square", "pow3", "clamp_in", "clamp_out")


def _act(name: str, h):
    """One elementwise layer (every rule of Jet; arguments kept where the function is smooth:
    tan of 1.2 tanh stays in (-pi/2, pi/2), 1 / (2 + tanh) away from 0, clamps off their kinks)."""
    if name == "tanh":
        return h.tanh()
    if name == "sin":
        return h.sin()
    if name == "cos":
        return h.cos()
    if name == "tan":
        return (h.tanh() * 1.2).tan()
    if name == "recip":
        return (h.tanh() + 2.0).reciprocal()
    if name == "square":
        return h * h  # (the x * x rule: a square)
    if name == "pow3":
        return h.tanh() ** 3
    if name == "clamp_in":
        return h.tanh().clamp(-2.0, 2.0)  # inside: the identity
    return (h.tanh() + 3.0).clamp(-1.0, 1.0)  # above: the constant 1


def _network(x, P: dict, stacker):
    """Two hidden layers, an output layer and scalar combinations (products, quotients, pow, sum,
    getitem, rsub, rtruediv, stack with a constant), all in the operations Jet and TVec share."""
    h = _act(P["act1"], x.linear(P["W1"], P["b1"]))  # an affine argument: the factored third derivative
    h = _act(P["act2"], h.linear(P["W2"], P["b2"]))
    y = h.linear(P["W3"], P["b3"])
    y0, y1 = y[0], y[1]
    parts = [y0 * y1, y0 / (2.0 + y1.tanh()), 3.0 - (y1 * 0.7).sin() * y0, y0**3 + 1.0 / (2.5 + y0.cos()),
             y.sum(), 1.5]
    return stacker(parts)


def _params(rng: np.random.Generator, n: int, H: int, act1: str, act2: str, scale: float = 1.0) -> dict:
    W = lambda *s: rng.uniform(-scale, scale, s)  # noqa: E731
    return {"act1": act1, "act2": act2, "W1": W(H, n), "b1": W(H), "W2": W(H, H), "b2": W(H), "W3": W(2, H), "b3": W(2)}


def _check_stack(n: int):
    return lambda parts: stack(parts, n)


def _tp_stack(mono: _Monomials):
    return lambda parts: TVec([p if isinstance(p, TP) else TP.const(p, mono) for p in parts])


def _oracle(point: list, P: dict, n: int, prec: int, pre=None) -> list:
    """The network's outputs (TP) at the point, at this precision; ``pre`` maps the seed (x = W z)."""
    flint.ctx.prec = prec
    mono = _Monomials.of(n)
    x = TVec.seed(point, mono)
    return _network(x if pre is None else pre(x), P, _tp_stack(mono)).parts


def _jet_parts(F: Jet, row: int, order: int):
    """(index tuple, lo, hi) for every value / derivative entry of the jet's row."""
    parts = [F.v] + [part for k, part in ((1, F.g), (2, F.h), (3, F.t)) if k <= order]
    for part in parts:  # lo[row] has the axes (output, derivative indices...)
        lo, hi = np.broadcast_to(part.lo, part.shape)[row], np.broadcast_to(part.hi, part.shape)[row]
        for full in np.ndindex(lo.shape):
            yield full[0], full[1:], float(lo[full]), float(hi[full])


def _jet_point_failures(F: Jet, row: int, order: int, point: list, P: dict, n: int, pre=None) -> list:
    """Every entry of the jet's row encloses the true value / derivative at the point (retried at a
    higher precision where undecided; still undecided: a failure)."""
    failures = []
    pending = list(_jet_parts(F, row, order))
    try:
        for prec in PRECISIONS:
            outs = _oracle(point, P, n, prec, pre)
            undecided = []
            for o, idx, lo, hi in pending:
                v = _verdict(lo, hi, [outs[o].deriv(tuple(idx))])
                if v is None:
                    undecided.append((o, idx, lo, hi))
                elif not v:
                    failures.append(f"output {o} D{tuple(idx)} at {point}: [{lo!r}, {hi!r}] misses {outs[o].deriv(tuple(idx))}")
            pending = undecided
            if not pending:
                break
    finally:
        flint.ctx.prec = PRECISIONS[0]
    return failures + [f"undecided output {o} D{tuple(idx)} at {point}" for o, idx, _, _ in pending]


def _sample_points(lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> list:
    """Corners (up to 4), the centre and a random point of the box [lo, hi] (floats inside it)."""
    n = lo.shape[0]
    corners = [np.where(np.array(bits, bool), hi, lo) for bits in itertools.product((0, 1), repeat=n)]
    if len(corners) > 4:
        corners = [corners[i] for i in rng.choice(len(corners), 4, replace=False)]
    pts = corners + [0.5 * lo + 0.5 * hi, lo + rng.random(n) * (hi - lo)]
    return [np.clip(p, lo, hi).tolist() for p in pts]


@st.composite
def networks(draw, max_width: float = 0.5):
    n = draw(st.integers(1, 3))
    H = draw(st.integers(2, 3))
    B = draw(st.integers(1, 2))
    act1, act2 = draw(st.sampled_from(ACTS)), draw(st.sampled_from(ACTS))
    order = draw(st.integers(1, 3))
    width = draw(st.sampled_from([0.0, 1e-9, 1e-3, max_width]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    P = _params(rng, n, H, act1, act2, scale=draw(st.sampled_from([0.5, 1.5])))
    c = rng.uniform(-1.5, 1.5, (B, n))
    w = width * rng.random((B, n))
    return P, c - w, c + w, order, rng


def _network_failures(P: dict, lo: np.ndarray, hi: np.ndarray, order: int, rng: np.random.Generator) -> list:
    B, n = lo.shape
    F = _network(Jet.seed(Iv(lo, hi), order), P, _check_stack(n))
    return [m for b in range(B) for p in _sample_points(lo[b], hi[b], rng)
            for m in _jet_point_failures(F, b, order, p, P, n)]


@pytest.mark.slow
@JET_PROFILE
@given(networks())
def test_jet_networks(net):
    """Random tanh/sin/cos/tan/reciprocal/square/pow/clamp networks built from Jet's rules (order 1,
    2 or 3, the first layer's third derivatives factored): each value, gradient, Hessian and third
    derivative entry over a box encloses the true one at corners, centre and a random point."""
    P, lo, hi, order, rng = net
    _assert_none(_network_failures(P, lo, hi, order, rng))


@pytest.mark.slow
@JET_PROFILE
@given(networks(), st.booleans())
def test_centred_and_mean_value(net, reparametrise):
    """centred(X, c): rows [:B] (values intersected with each node's mean-value form) enclose the
    true values and derivatives on X, rows [B:] those at c; with grad = W0, dz = Z - z_c (x = W0 z,
    W0 per box) the derivatives are with respect to z. mean_value(F, F(c), X, c) encloses f at points of X."""
    P, lo, hi, order, rng = net
    B, n = lo.shape
    if reparametrise:  # x = W0_b z over boxes Z_b, W0_b differing between boxes
        m = int(rng.integers(1, 3))
        W0 = rng.uniform(-1, 1, (B, n, m))  # (rows of the seed's gradient differ: _Cube's full path)
        zc = rng.uniform(-1, 1, (B, m))
        zw = (hi[:, :1] - lo[:, :1]) * rng.random((B, m))
        Zlo, Zhi = zc - zw, zc + zw
        X = [Iv(Zlo[b:b + 1], Zhi[b:b + 1]).linear(W0[b]) for b in range(B)]
        C = [Iv(zc[b:b + 1]).linear(W0[b]) for b in range(B)]
        X = Iv(np.concatenate([x.lo for x in X]), np.concatenate([x.hi for x in X]))
        c = Iv(np.concatenate([x.lo for x in C]), np.concatenate([x.hi for x in C]))
        with centred(X, c, order, grad=Iv(W0), dz=Iv(Zlo, Zhi) - zc) as x:
            F = _network(x, P, _check_stack(m))
        pres = [lambda t, b=b: t.linear(W0[b]) for b in range(B)]
        boxes, centres, nv = (Zlo, Zhi), zc, m
    else:
        cpt = np.clip(lo + rng.random((B, n)) * (hi - lo), lo, hi)
        with centred(Iv(lo, hi), cpt, order) as x:
            F = _network(x, P, _check_stack(n))
        pres, boxes, centres, nv = [None] * B, (lo, hi), cpt, n
    failures = []
    for b in range(B):
        for p in _sample_points(boxes[0][b], boxes[1][b], rng):
            failures += _jet_point_failures(F, b, order, p, P, nv, pres[b])
        failures += _jet_point_failures(F, B + b, order, centres[b].tolist(), P, nv, pres[b])
    if not reparametrise:
        F1 = _network(Jet.seed(Iv(lo, hi), 1), P, _check_stack(n))
        Fc = _network(Jet(Iv(cpt)), P, _check_stack(n)).v
        MV = Jet(mean_value(F1, Fc, Iv(lo, hi), cpt))  # (an order-0 jet: its values are checked)
        failures += [m for b in range(B) for p in _sample_points(lo[b], hi[b], rng)
                     for m in _jet_point_failures(MV, b, 0, p, P, n)]
    _assert_none(failures)


@pytest.mark.slow
@PROFILE
@given(st.lists(st.tuples(st.floats(-3, 3), st.floats(1e-9, 3)), min_size=1, max_size=6), st.floats(-1, 1))
def test_clamp_kink(boxes, kink):
    """clamp across a kink: order >= 2 raises Kink; order 1 gives the value [clip lo, clip hi] and a
    derivative in [0, 1] . g, which encloses the true derivative (1 or 0) at points on either side."""
    lo = np.array([min(kink - 1e-12, c - w) for c, w in boxes])
    hi = np.array([max(kink + 1e-12, c + w) for c, w in boxes])
    X = Iv(lo, hi)[:, None]
    for order in (2, 3):
        with pytest.raises(Kink):
            Jet.seed(X, order).clamp(kink, kink + 10.0)
        with pytest.raises(Kink):
            Jet.seed(X, order).clamp(kink - 10.0, kink)
    J = (Jet.seed(X, 1) * 2.0).clamp(2 * kink, 2 * kink + 10.0)  # d/dx clamp(2x) is 2 or 0
    for i, (a, b) in enumerate(zip(lo, hi)):
        for x in (a, b, 0.5 * a + 0.5 * b, kink - 1e-9, kink + 1e-9):
            if not (a <= x <= b) or 2 * x == 2 * kink:
                continue
            val, der = min(max(2 * x, 2 * kink), 2 * kink + 10.0), (2.0 if 2 * kink < 2 * x < 2 * kink + 10 else 0.0)
            assert J.v.lo[i, 0] <= val <= J.v.hi[i, 0]
            assert J.g.lo[i, 0, 0] <= der <= J.g.hi[i, 0, 0]


def test_clamp_of_a_constant_at_its_kink():
    """A value already clamped to a point at the next clamp's kink (u = a exactly on the box) is a
    constant: no Kink, and the (hull) derivative enclosures still contain the true 0."""
    X = Iv(np.array([[0.2, -0.3]]), np.array([[0.4, 0.1]]))
    J = (Jet.seed(X, 3)[0] * 5.0).clamp(-10.0, -1.0).clamp(-1.0, 0.0)  # u = -1 exactly, then clamp at -1
    assert J.v.lo[0] == J.v.hi[0] == -1.0
    for part in (J.g, J.h, J.t):  # (None: exactly zero)
        assert part is None or (np.all(part.lo <= 0) and np.all(part.hi >= 0))


def test_jetops_backend():
    """The systems backend (JetOps: unstack, stack, sin, cos, tan) builds the same jets as Jet's
    rules: checked against the Taylor oracle at the box's sample points (order 3)."""
    ops = ca.JetOps()
    lo, hi = np.array([[0.1, -0.4]]), np.array([[0.3, -0.2]])
    x0, x1 = ops.unstack(Jet.seed(Iv(lo, hi), 3))
    F = ops.stack([ops.sin(x0) * x1, ops.cos(x1) + ops.tan(x0 * 0.5), 2.0])
    mono = _Monomials.of(2)
    failures = []
    for p in _sample_points(lo[0], hi[0], np.random.default_rng(0)):
        t0, t1 = TVec.seed(p, mono).parts
        outs = [t0.sin() * t1, t1.cos() + (t0 * 0.5).tan(), TP.const(2.0, mono)]
        for o, idx, a, b in _jet_parts(F, 0, 3):
            if not _verdict(a, b, [outs[o].deriv(tuple(idx))]):
                failures.append(f"JetOps output {o} D{tuple(idx)} at {p}: [{a!r}, {b!r}]")
    _assert_none(failures)


def test_refusals():
    """Rules outside their domain refuse rather than guess: reciprocal across 0
    (ZeroDivisionError), tan reaching pi/2 (ArithmeticError), non-positive or non-integer powers."""
    J = Jet.seed(Iv(np.array([[-1.0]]), np.array([[1.0]])), 2)
    with pytest.raises(ZeroDivisionError):
        J.reciprocal()
    with pytest.raises(ArithmeticError):
        (J * 2.0).tan()
    for k in (0, -1, 1.5):
        with pytest.raises(TypeError):
            J**k


def test_sin_cos_extrema_at_large_arguments():
    """Narrow intervals just containing a maximum / minimum of sin or cos at arguments up to 1.3e10
    (where the float period and the float quotient in the extremum test are least accurate) reach
    +-1: a deterministic sweep of 4 x 400 extrema x 4 offsets x 3 widths."""
    rng = np.random.default_rng(7)
    failures = []
    for name, fn, phase, top in (("sin", ca.sin, HALF_PI(), True), ("sin", ca.sin, -HALF_PI(), False),
                                 ("cos", ca.cos, arb(0), True), ("cos", ca.cos, arb.pi(), False)):
        ks = rng.integers(10**5, 2 * 10**9, 400) * np.where(rng.random(400) < 0.5, -1, 1)
        crit = np.array([float(phase + 2 * arb.pi() * int(k)) for k in ks])
        for d in (1, 2, 5, 20):
            lo = crit.copy()
            for _ in range(d):
                lo = np.nextafter(lo, -np.inf)
            for w in (1e-6, 1e-2, 1.0):
                Y = fn(Iv(lo, crit + w))
                bad = (Y.hi < 1.0) if top else (Y.lo > -1.0)
                failures += [f"{name}[{lo[i]!r}, {crit[i] + w!r}] = [{Y.lo[i]!r}, {Y.hi[i]!r}]" for i in np.flatnonzero(bad)]
    _assert_none(failures)


# ---- planted bugs: the oracle has teeth ---------------------------------------------------------
def test_planted_no_outward_rounding_is_caught(monkeypatch):
    """Without the one-ulp outward moves (round_down, round_up the identity), + and * are merely correctly
    rounded, and the oracle reports a bound on the wrong side (0.1 + 0.2 among them)."""
    rng = np.random.default_rng(1)
    X, Y = _random_batch(rng, 64), _random_batch(rng, 64)
    X = (np.append(X[0], 0.1), np.append(X[1], 0.1))
    Y = (np.append(Y[0], 0.2), np.append(Y[1], 0.2))
    assert not _binary_failures("+", X, Y) and not _binary_failures("*", X, Y)  # control
    monkeypatch.setattr(ca, "round_down", lambda a: a)
    monkeypatch.setattr(ca, "round_up", lambda a: a)
    assert any("0.1" in m for m in _binary_failures("+", X, Y))
    assert _binary_failures("*", X, Y)


def test_planted_tight_tanh_is_caught(monkeypatch):
    """tanh shrunk by a relative 1e-12 (inside its 2^-40 ~ 9.1e-13 allowance) is reported."""
    lo, hi = _random_batch(np.random.default_rng(2), 64)
    assert not _unary_failures("tanh", lo, hi)
    tanh = ca.tanh

    def tight(x):
        Y = tanh(x)
        return Iv(Y.lo + np.abs(Y.lo) * 1e-12, Y.hi - np.abs(Y.hi) * 1e-12)
    monkeypatch.setattr(ca, "tanh", tight)
    monkeypatch.setitem(UNARY, "tanh", (tight, UNARY["tanh"][1]))
    assert len(_unary_failures("tanh", lo, hi)) > 32


def test_planted_missed_extremum_is_caught(monkeypatch):
    """sin/cos told that no extremum is ever inside (_hits always False) are reported."""
    lo, hi = np.array([1.0, -2.0, 3.0, 100.0]), np.array([2.0, -1.0, 3.5, 104.0])
    assert not _unary_failures("sin", lo, hi) and not _unary_failures("cos", lo, hi)
    monkeypatch.setattr(ca, "_hits", lambda lo, hi, offset: np.zeros(np.shape(lo), bool))
    assert _unary_failures("sin", lo, hi) and _unary_failures("cos", lo, hi)


def test_planted_no_rounding_allowance_in_sums_is_caught(monkeypatch):
    """With gamma = 0 (no a-priori rounding bound) sums, linear maps and dot products of point
    intervals with cancellation lose the rounding error of the float sum: the exact-rational oracle
    reports it."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (16, 6)) * 10.0 ** rng.integers(0, 16, (16, 6))
    x[:, -1] = -x[:, :-1].sum(-1)  # sums near 0: the rounding error dominates
    W = np.ones((1, 6))
    A = (W, W)
    assert not _sum_failures(x, x, -1) and not _linear_failures(x, x, W, None) and not _dot_failures((x, x), A)
    monkeypatch.setattr(ca, "gamma", lambda n: 0.0)
    assert _sum_failures(x, x, -1) and _linear_failures(x, x, W, None) and _dot_failures((x, x), A)


def test_planted_chain_rule_bug_is_caught(monkeypatch):
    """A third-order chain/product rule missing two of the three symmetrised terms (sym(M_ij g_k)
    reduced to M_ij g_k) is reported by the Taylor oracle on narrow boxes."""
    rng = np.random.default_rng(4)
    P = _params(rng, 2, 3, "tanh", "sin")
    lo = rng.uniform(-1, 1, (2, 2))
    hi = lo + 1e-9
    assert not _network_failures(P, lo, hi, 3, np.random.default_rng(5))
    monkeypatch.setattr(ca, "_sym3", lambda M, g: M[..., :, :, None] * g[..., None, None, :])
    assert _network_failures(P, lo, hi, 3, np.random.default_rng(5))
