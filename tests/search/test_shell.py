"""The shell proof (certify.search.shell): every box's proven bound is above the true decrease at dense
samples of the box's part of the shell (pendulum, PVTOL, car and UAV LQR loops, both times), a
rule with the remainder dropped is caught by that comparison, planted non-Lyapunov candidates are
never proven, and the certifier's hook uses it and says so."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

import certify.search.shell as shell
import systems
from certify.search.bab import BaBResult
from certify.bounds.closedloop import ClosedLoop
from certify.search.decrease import Decrease
from certify.bounds.intervals import DTYPE, Interval
from certify.search.shell import ShellProblem, ShellSettings, parabola_sup, prove_shell, prove_stacked, stack_levels
from train import lqr
from train.nets import LinearPolicy, QuadraticV
from tests.helpers import COMMITTED, committed

PLANTS = ("pendulum", "pvtol", "car", "uav")


def _loop(name: str, time: str, V=None, pi=None) -> ClosedLoop:
    s = systems.get(name)
    xi = s.params.nominal
    pi0, V0 = lqr.controller(s, xi)
    return ClosedLoop(s, V0 if V is None else V, pi0 if pi is None else pi, xi, time=time)


def _level(sp: ShellProblem) -> float:
    """A level whose ellipsoid reaches about halfway to the nearest box face (a shell inside and
    across the box is then sampled)."""
    Sinv = np.linalg.inv(sp.S)
    half = sp.domain.hi.numpy()
    return float(min(half[i] ** 2 / Sinv[i, i] for i in range(len(half)))) * 0.6


def _boxes(sp: ShellProblem, rho: float, n_boxes: int, gen: torch.Generator) -> Interval:
    """z-boxes centred near the shell, of random relative widths 0.02-0.4, contracted to the box."""
    n = sp.W.shape[0]
    R = math.sqrt(rho)
    u = torch.randn(n_boxes, n, generator=gen, dtype=DTYPE)
    c = u / u.norm(dim=-1, keepdim=True) * R * (0.55 + 0.45 * torch.rand(n_boxes, 1, generator=gen, dtype=DTYPE))
    w = R * (0.02 + 0.38 * torch.rand(n_boxes, n, generator=gen, dtype=DTYPE))
    Z, empty = sp.contract(Interval(c - w / 2, c + w / 2), 2)
    return Interval(Z.lo[~empty], Z.hi[~empty])


def _true_decrease(prop: Decrease, x: torch.Tensor) -> torch.Tensor:
    """Vdot (continuous) or V(x+) - V(x) (discrete), float64, plus kappa V."""
    if prop.time == "continuous":
        return prop.evaluate(x)[1]
    V = prop.V64(x)
    return prop.V64(prop.cl.step64(x)) - V + prop.kappa * V


def _violations(sp: ShellProblem, prop: Decrease, rho: float, rho0: float, seed: int = 0,
                n_boxes: int = 48, per_box: int = 400) -> tuple[int, int, int]:
    """(boxes whose bound some sample of box ∩ B ∩ shell exceeds, boxes with a finite bound,
    boxes proven); in discrete time a finite bound also says x+ stays in B, checked too."""
    gen = torch.Generator().manual_seed(seed)
    Z = _boxes(sp, rho, n_boxes, gen)
    r0, r1 = sp.radii(rho, rho0)
    ub, _ = sp.bound(Z, r0, r1)
    lo, hi = sp.domain.lo, sp.domain.hi
    bad = finite = 0
    for i in range(Z.shape[0]):
        z = Z.lo[i] + (Z.hi[i] - Z.lo[i]) * torch.rand(per_box, Z.shape[1], generator=gen, dtype=DTYPE)
        x = z @ sp.Wt.T
        with torch.no_grad():
            v = prop.V64(x)
            keep = ((x >= lo) & (x <= hi)).all(-1) & (v >= rho0) & (v <= rho)
            if not bool(keep.any()) or not math.isfinite(float(ub[i])):
                continue
            finite += 1
            g = _true_decrease(prop, x[keep])
            if float(g.max()) > float(ub[i]):
                bad += 1
            if prop.time == "discrete":
                xp = prop.cl.step64(x[keep])
                assert bool(((xp >= lo) & (xp <= hi)).all()), "a finite discrete bound with x+ outside the box"
    return bad, finite, int((ub < 0).sum())


@pytest.mark.parametrize("time", ["continuous", "discrete"])
@pytest.mark.parametrize("name", PLANTS)
def test_box_bounds_enclose_the_true_decrease(name, time):
    """Every box's bound is >= the true decrease at every sample of its part of the shell, and
    the bounds are not vacuous: many boxes have a finite bound and some are proven."""
    torch.manual_seed(0)
    cl = _loop(name, time)
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho = _level(sp)
    bad, finite, proven = _violations(sp, prop, rho, 0.3 * rho)
    assert bad == 0
    assert finite >= 10
    assert proven >= 1


def test_dropping_the_remainder_is_caught(monkeypatch):
    """A broken rule (the remainder p(z) of f = A x + r dropped from every bound) is caught by the
    sample comparison on the car at a level where the remainder matters."""
    cl = _loop("car", "continuous")
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho = 4 * _level(sp)
    bad, _, _ = _violations(sp, prop, rho, 0.3 * rho)
    assert bad == 0
    real = shell.parabola_sup
    monkeypatch.setattr(shell.problem, "parabola_sup", lambda a, lo, hi, p_lo, p_hi: real(a, lo, hi, 0 * p_lo, 0 * p_hi))
    monkeypatch.setattr(ShellProblem, "_linear_models", lambda self, *a: [])
    monkeypatch.setattr(ShellProblem, "_second_order", lambda self, *a: [])
    bad, _, _ = _violations(sp, prop, rho, 0.3 * rho)
    assert bad > 0


def test_parabola_sup_is_an_upper_bound():
    """The closed-form sup of a t^2 + 2 t p over a box of (t, p) is >= every sampled value and
    within 1e-9 of the sampled maximum (dense samples, both signs of a; the samples of t include
    each parabola's vertex -p / a where it lies in [lo, hi], so the sampled maximum is the true one)."""
    gen = torch.Generator().manual_seed(1)
    k = 200
    a = torch.randn(k, generator=gen, dtype=DTYPE) * 3
    lo = torch.randn(k, generator=gen, dtype=DTYPE)
    hi = lo + torch.rand(k, generator=gen, dtype=DTYPE) * 2
    plo = torch.randn(k, generator=gen, dtype=DTYPE)
    phi = plo + torch.rand(k, generator=gen, dtype=DTYPE)
    ub = parabola_sup(a, lo, hi, plo, phi)
    t = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * torch.linspace(0, 1, 2001, dtype=DTYPE)
    # p is at an end (linear in p); for a < 0 each end's parabola peaks at its vertex
    vertices = [torch.where(a < 0, -p / a, lo).clamp(lo, hi) for p in (plo, phi)]
    t = torch.cat([t, torch.stack(vertices, -1)], -1)
    best = torch.maximum(a.unsqueeze(-1) * t * t + 2 * t * phi.unsqueeze(-1),
                         a.unsqueeze(-1) * t * t + 2 * t * plo.unsqueeze(-1)).amax(-1)
    assert bool((ub >= best).all())
    assert float((ub - best).max()) < 1e-9 * (1 + float(best.abs().max()))


@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_proves_a_level_of_the_pvtol(time):
    """A level above rho0 on the PVTOL LQR loop is proven (verified, no undecided volume), its
    leaves tile the root box by volume, and float64 samples of the shell decrease there."""
    cl = _loop("pvtol", time)
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho = 0.5 * _level(sp)
    r = prove_shell(prop, rho, 0.5 * rho, ShellSettings(max_boxes=20000, time_limit=60), record=True, problem=sp)
    assert r.status == "verified", (r.status, r.n_boxes)
    assert r.method == shell.METHOD and r.tree is None
    lo, hi, rule = r.z_leaves
    R = math.sqrt(r.r1) * (1 + 1e-12)
    vol = float(((hi - lo) / (2 * R)).prod(-1).sum())
    assert abs(vol - 1.0) < 1e-9
    assert set(rule.tolist()) <= set(shell.SHELL_RULES.values())


def test_stack_levels_are_geometric_and_as_few_as_the_ratio_allows():
    for rho0, rho, q in ((0.01, 0.069, 2 ** 0.5), (0.01, 0.0141, 2 ** 0.5), (0.5, 3.0, 1.3), (0.01, 0.02, 2.0)):
        lv = stack_levels(rho0, rho, q)
        assert lv[0] == rho0 and lv[-1] == rho and all(b > a for a, b in zip(lv[:-1], lv[1:]))
        ratios = [b / a for a, b in zip(lv[:-1], lv[1:])]
        assert max(ratios) <= q * (1 + 1e-9)
        assert len(lv) - 1 == max(1, math.ceil(math.log(rho / rho0) / math.log(q) - 1e-9))
    assert stack_levels(0.01, 0.5, math.inf) == [0.01, 0.5] and stack_levels(0.0, 0.5, 2.0) == [0.0, 0.5]


@pytest.mark.slow
def test_a_stack_of_shells_proves_the_whole_shell_and_reuses_a_lower_level():
    """The PVTOL's shell [0.1 rho, rho] as a stack of ratio <= 1.5: each shell verified with its own
    partition, chained from rho0 to rho; the stack with ``below`` = the proof of a lower level keeps
    that proof's shells as its inner part and proves only the rest (fewer boxes than from rho0); a
    positive-feedback loop's stack is never verified and reports the shell that failed."""
    cl = _loop("pvtol", "continuous")
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho = 0.5 * _level(sp)
    st = ShellSettings(max_boxes=40000, time_limit=60, stack=1.5)
    r = prove_stacked(prop, rho, 0.1 * rho, st, record=True, problem=sp)
    assert r.status == "verified" and r.rho == rho and r.rho0 == 0.1 * rho
    chain = [(p.rho0, p.rho) for p in r.parts] + [(r.own_rho0, r.rho)]
    assert len(chain) == len(stack_levels(0.1 * rho, rho, 1.5)) - 1 >= 5
    assert chain[0][0] == 0.1 * rho and all(b == a2 for (_, b), (a2, _) in zip(chain[:-1], chain[1:]))
    assert all(p.status == "verified" and p.z_tree is not None and not p.parts for p in r.parts) and r.z_tree is not None
    assert r.n_boxes == sum(p.n_boxes for p in r.parts) + prove_shell(prop, rho, r.own_rho0, st, problem=sp).n_boxes
    low = prove_stacked(prop, 0.4 * rho, 0.1 * rho, st, record=True, problem=sp)
    up = prove_stacked(prop, rho, 0.1 * rho, st, record=True, problem=sp, below=low)
    assert up.status == "verified" and up.rho0 == 0.1 * rho and up.parts[:len(low.parts)] == low.parts
    assert up.parts[len(low.parts)].rho == 0.4 * rho and up.parts[len(low.parts)].rho0 == low.own_rho0
    assert up.n_boxes < r.n_boxes
    # one SOS solve served every shell: the outermost ball's bound first, reused for the smaller balls
    assert len([b for b in sp._cubics.values() if b is not None]) == 1 and up.cubic is r.cubic is low.cubic
    s = systems.get("pvtol")
    K, _ = lqr.design(s, s.params.nominal)
    bad = _loop("pvtol", "continuous", pi=LinearPolicy(torch.tensor(-K), s.u_eq(s.params.nominal), s.u_low, s.u_high))
    rb = prove_stacked(Decrease(bad), rho, 0.1 * rho, replace(st, max_boxes=4000, time_limit=30))
    assert rb.status != "verified" and rb.rho0 >= 0.1 * rho and rb.own_rho0 is None


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pvtol", "car"])
def test_positive_feedback_is_never_proven(name):
    """The PVTOL and the car with the LQR gain's sign flipped (unstable loops): the whitening still
    applies (for the car, with the saturation split active: pi is clamp(affine)), and the shell proof
    is never verified (falsified with a float64 witness, or undecided)."""
    s = systems.get(name)
    xi = s.params.nominal
    K, S = lqr.design(s, xi)
    pi = LinearPolicy(torch.tensor(-K), s.u_eq(xi), s.u_low, s.u_high)
    cl = _loop(name, "continuous", pi=pi)
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    if name == "car":
        assert sp.split is not None
    rho = 0.5 * _level(sp)
    r = prove_shell(prop, rho, 0.2 * rho, ShellSettings(max_boxes=4000, time_limit=30), problem=sp)
    assert r.status != "verified"
    if name == "pvtol":
        assert r.status == "falsified"
    if r.status == "falsified":
        v, g = prop.evaluate(r.counterexample.unsqueeze(0))
        assert float(g[0]) >= 0 and 0.2 * rho <= float(v[0]) <= rho


@pytest.mark.slow
def test_increasing_candidate_is_never_proven():
    """A quadratic V = x^T P x for the car's LQR loop with P A + A^T P indefinite (a diagonal P
    drawn until it is), so that V increases along a direction of the shell (a float64 witness
    there is checked): never verified, in both times."""
    s = systems.get("car")
    half = s.box[1].to(DTYPE).numpy()
    gen = np.random.default_rng(0)
    cl0 = _loop("car", "continuous")
    A = cl0.jacobian_at_zero()[0].mid.numpy()
    for _ in range(200):
        P = np.diag(10.0 ** gen.uniform(-2, 2, half.size) / half**2)
        lam, vec = np.linalg.eigh(P @ A + A.T @ P)
        if lam[-1] > 1e-3 * abs(lam).max():
            break
    else:
        raise AssertionError("no indefinite candidate drawn")
    V = QuadraticV(torch.tensor(P))
    v = vec[:, -1] / math.sqrt(vec[:, -1] @ P @ vec[:, -1])
    rho, rho0 = 1e-4, 1e-5
    for time in ("continuous", "discrete"):
        cl = _loop("car", time, V=V)
        prop = Decrease(cl)
        x = torch.tensor(math.sqrt(0.5 * rho) * v).unsqueeze(0)
        assert float(_true_decrease(prop, x)[0]) > 0  # V increases there: the candidate is false
        r = prove_shell(prop, rho, rho0, ShellSettings(max_boxes=4000, time_limit=20))
        assert r.status != "verified"


@pytest.mark.slow
def test_certifier_uses_the_shell_proof():
    """The certifier's bisection on the car's LQR loop (7 states) between rho0 = 0.004 and an upper
    limit 0.012: each level's decrease goes through the shell proof (certify.search.roa.decrease_proof),
    a level above rho0 is certified with method shell-ratio, and the certificate's text says so."""
    from certify.api import _decrease_how
    from certify.search.bab import BaBSettings
    from certify.search.roa import RoASettings, certified_level, shell_problem

    cl = _loop("car", "continuous")
    prop = Decrease(cl)
    # each level's shell proof stops at its box budget; the time budget is a safety net only (with 60 s,
    # a machine five times slower stopped a level's proof by time)
    settings = RoASettings(bab=BaBSettings(time_limit=5.0, n_samples=256), max_bisections=3, time_budget=600.0,
                           shell=ShellSettings(max_boxes=20000, time_limit=30, fallback=False))
    assert shell_problem(prop, settings) is not None
    assert shell_problem(prop, RoASettings(shell=None)) is None
    rho, dec, bnd, log, wits = certified_level(prop, 0.004, 0.012, settings)
    assert rho > 0.004 and dec is not None
    assert dec.method == shell.METHOD and dec.status == "verified" and bnd.status == "verified"
    assert "shell-ratio" in _decrease_how(dec)


def test_the_bisection_climbs_from_rho0_with_the_shell(monkeypatch):
    """With the shell proof and a wide bracket the level search starts at rho0 (upper / rho0)^(1/4),
    climbs by that factor while levels are proven, takes its root on each failure, and ends within the
    gap of the true threshold; every level it reports proven is below the threshold (a stand-in for the
    faces and the decrease: proven iff rho <= 0.03)."""
    from certify.search import roa
    from certify.search.bab import BaBSettings

    cl = _loop("car", "continuous")
    prop = Decrease(cl)
    tried = []

    def fake_boundary(prop, rho, *a, **k):
        tried.append(rho)
        return roa.BoundaryCheck("verified", rho)

    def fake_decrease(prop, rho, rho0, *a, **k):
        ok = rho <= 0.03
        return BaBResult(status="verified" if ok else "undecided", counterexample=None, counterexample_g=None,
                         n_boxes=1, undecided_fraction=0.0 if ok else 1.0, proven_fraction=1.0 if ok else 0.0,
                         wall_time=0.0, margin=0.0, method=shell.METHOD, rho=rho, rho0=rho0)

    monkeypatch.setattr(roa, "region_boundary", fake_boundary)
    monkeypatch.setattr(roa, "decrease_proof", fake_decrease)
    settings = roa.RoASettings(bab=BaBSettings(time_limit=1.0), max_bisections=20, gap_tol=0.02, time_budget=60.0,
                               shell=ShellSettings())
    rho, _, _, log, _ = roa.certified_level(prop, 0.001, 1.0, settings)
    assert tried[0] == pytest.approx(0.001 * 1000 ** 0.25)
    assert tried[1] == pytest.approx(0.001 * 1000 ** 0.5)  # proven: one more step of the same factor
    assert 0.03 * (1 - 0.02) <= rho <= 0.03
    assert all((e["decrease"] == "verified") == (e["rho"] <= 0.03) for e in log)


@pytest.mark.slow
def test_a_failed_levels_verified_inner_shells_are_certified(monkeypatch):
    """A level whose stack stops at a shell it cannot prove (a stand-in: every shell reaching above
    0.6 L is undecided) still certifies the outer level of the shells it verified below it, once that
    level's boundary holds: the search ends above that prefix, with a chained stack from rho0."""
    from certify.search import roa
    from certify.search.bab import BaBSettings

    cl = _loop("pvtol", "continuous")
    prop = Decrease(cl)
    top = _level(ShellProblem(prop))
    real = shell.prove_shell

    def capped(prop, rho, rho0, settings=ShellSettings(), record=False, problem=None):
        r = real(prop, rho, rho0, settings, record, problem)
        return r if rho <= 0.6 * top else replace(r, status="undecided")

    monkeypatch.setattr(shell.drivers, "prove_shell", capped)  # (prove_stacked's calls)
    settings = roa.RoASettings(bab=BaBSettings(time_limit=20.0, batch_size=4096, n_samples=512), max_bisections=6,
                               gap_tol=0.02, time_budget=600.0, shell=ShellSettings(fallback=False, stack=1.3))
    rho0 = 0.02 * top
    assert shell.verified_prefix(capped(prop, top, rho0)) is None  # (a single shell: nothing below it)
    rho, dec, bnd, log, _ = roa.certified_level(prop, rho0, top, settings)
    kept = [e for e in log if str(e["decrease"]).startswith("verified (the shells")]
    assert kept and rho >= kept[0]["rho"] > rho0 and rho <= 0.6 * top
    assert dec.status == "verified" and bnd.status == "verified" and dec.rho == rho
    levels = [q.rho0 for q in dec.parts] + [dec.shell_rho0]
    assert levels[0] == rho0 and all(q.rho == b for q, b in zip(dec.parts, levels[1:]))


# ---- the saturation split (certify.search.shell.sat) -------------------------------------------------

def _saturated_states(sp: ShellProblem, rho: float, n: int, gen: torch.Generator) -> torch.Tensor:
    """States of the shell {0.5 rho <= V <= rho} inside the box where some input saturates."""
    k = sp.W.shape[0]
    u = torch.randn(20000, k, generator=gen, dtype=DTYPE)
    z = u / u.norm(dim=-1, keepdim=True) * math.sqrt(rho) * (0.72 + 0.28 * torch.rand(20000, 1, generator=gen, dtype=DTYPE))
    x = z @ sp.Wt.T
    v = x @ sp.split.A.T + sp.split.b
    keep = ((x >= sp.domain.lo) & (x <= sp.domain.hi)).all(-1) & ((v > sp.split.hi) | (v < sp.split.lo)).any(-1)
    return x[keep][:n]


def _sat_loop():
    cl = _loop("car", "continuous")
    prop = Decrease(cl)
    return cl, prop, ShellProblem(prop)


def test_saturation_split_is_exact_at_saturated_states():
    """For the car's LQR loop (the steering rate saturates inside the shell above rho = 0.22),
    f_cl(x) - f_u(x) lies in the split's enclosure of G d at every sampled saturated state, and d is
    not zero there (the correction is needed); a split that drops d is caught by the same check."""
    cl, prop, sp = _sat_loop()
    assert sp.split is not None
    x = _saturated_states(sp, 0.5, 300, torch.Generator().manual_seed(3))
    assert x.shape[0] >= 50
    X = Interval.point(x)
    V = Interval.point(x @ sp.split.A.T + sp.split.b)
    Gd, d = sp.split.correction(X, V)
    diff = cl.f64(x) - sp.split.cl_u.f64(x)
    tol = 1e-12 * (1 + cl.f64(x).abs())  # (the float64 evaluations' own rounding)
    bad = ~((Gd.lo - tol <= diff) & (diff <= Gd.hi + tol))
    assert not bool(bad.any()), (diff[bad], Gd.lo[bad], Gd.hi[bad])
    assert float(diff.abs().max()) > 1e-3 and bool((d.hi - d.lo > 0).any() | (d.lo != 0).any())
    zero = Interval(torch.zeros_like(Gd.lo), torch.zeros_like(Gd.hi))
    assert not bool(((zero.lo <= diff) & (diff <= zero.hi)).all())  # the dropped correction misses


def _v_range_misses(sp: ShellProblem, Z: Interval, r1: float, gen: torch.Generator) -> tuple[int, int]:
    """(boxes where a sample z of Z with |z|^2 <= r1 has v(W z) outside the split's range,
    boxes whose range is narrower than the box's own interval range)."""
    Vr = sp.split.v_range(sp.split_AW, Z, r1)
    box = (sp.split_AW * Z.unsqueeze(-2)).sum(-1) + sp.split.b
    miss = 0
    for i in range(Z.shape[0]):
        z = Z.lo[i] + (Z.hi[i] - Z.lo[i]) * torch.rand(4000, Z.shape[1], generator=gen, dtype=DTYPE)
        z = z[(z * z).sum(-1) <= r1]
        v = (z @ sp.Wt.T) @ sp.split.A.T + sp.split.b
        miss += int(((v < Vr.lo[i]) | (v > Vr.hi[i])).any())
    narrower = int(((Vr.hi - Vr.lo) < 0.99 * (box.hi - box.lo)).any(-1).sum())
    return miss, narrower


def test_v_range_on_the_ball_encloses_samples_and_a_break_is_caught(monkeypatch):
    """v's range over Z cap {|z|^2 <= r1} (weak duality) contains v at dense samples of every box's
    part of the ball, and is narrower than the box's range on boxes that leave the ball; the
    duality bound with the lambda r1 term dropped is caught by the samples."""
    import certify.search.shell.sat as shell_sat

    _, _, sp = _sat_loop()
    gen = torch.Generator().manual_seed(4)
    rho = 0.3
    n, R = sp.W.shape[0], math.sqrt(rho)
    u = torch.randn(40, n, generator=gen, dtype=DTYPE)
    c = u / u.norm(dim=-1, keepdim=True) * R * (0.5 + 0.5 * torch.rand(40, 1, generator=gen, dtype=DTYPE))
    w = R * (0.3 + 1.2 * torch.rand(40, n, generator=gen, dtype=DTYPE))
    Z = Interval(c - w / 2, c + w / 2)
    miss, narrower = _v_range_misses(sp, Z, rho, gen)
    assert miss == 0 and narrower >= 5
    real = shell_sat.dual_sup
    monkeypatch.setattr(shell_sat, "dual_sup", lambda a_lo, a_hi, Z, r1, lam: real(a_lo, a_hi, Z, 0.0, lam))
    miss_b, _ = _v_range_misses(sp, Z, rho, gen)
    assert miss_b > 0


def test_split_bounds_enclose_the_true_decrease_where_inputs_saturate(monkeypatch):
    """Boxes around saturated states of the car's shell at rho = 0.5: every box's bound (the split,
    or the plain bound where smaller) is >= the true decrease at samples of its part of the shell,
    the split is chosen on some saturated boxes, and the split with d dropped (G d = 0) is caught."""
    import certify.search.shell.sat as shell_sat

    cl, prop, sp = _sat_loop()
    gen = torch.Generator().manual_seed(5)
    rho, rho0 = 0.5, 0.25
    r0, r1 = sp.radii(rho, rho0)
    xs = _saturated_states(sp, rho, 40, gen)
    zs = torch.linalg.solve(sp.Wt, xs.T).T
    w = 0.02 * math.sqrt(rho)
    Z = Interval(zs - w, zs + w)
    assert sp.cubic_u and sp.use_cubic(r1) is not None  # the model (iv) on f_u too (certify.search.cubic)

    def worst_excess():
        ub, _, rule = sp.bound_rules(Z, r0, r1)
        excess = []
        for i in range(Z.shape[0]):
            z = Z.lo[i] + (Z.hi[i] - Z.lo[i]) * torch.rand(600, Z.shape[1], generator=gen, dtype=DTYPE)
            x = z @ sp.Wt.T
            v = prop.V64(x)
            keep = ((x >= sp.domain.lo) & (x <= sp.domain.hi)).all(-1) & (v >= rho0) & (v <= rho)
            if bool(keep.any()):
                excess.append(float(_true_decrease(prop, x[keep]).max() - ub[i]))
        return max(excess), rule, ub

    ex, rule, ub = worst_excess()
    assert ex <= 0
    assert bool(torch.isfinite(ub).all()) and int((rule == shell.SHELL_RULES["saturation"]).sum()) >= 1
    real = shell_sat.SaturationSplit.correction

    def dropped(self, X, V):
        Gd, d = real(self, X, V)
        z = torch.zeros_like
        return Interval(z(Gd.lo), z(Gd.hi)), Interval(z(d.lo), z(d.hi))

    monkeypatch.setattr(shell_sat.SaturationSplit, "correction", dropped)
    ex_b, _, _ = worst_excess()
    assert ex_b > 0


def _cubic_violations(sp: ShellProblem, prop: Decrease, rho: float, rho0: float, seed: int = 0,
                      n_boxes: int = 48, per_box: int = 300, pick: slice = slice(3, None), count: int = 6,
                      bounds: list | None = None) -> tuple[int, int]:
    """(boxes where the model (iv) alone bounds below some sample of box ∩ B ∩ shell, boxes it bounds
    finitely), the cubic bound active for the shell's r1. ``pick``, ``count``: other models of
    :meth:`ShellProblem._second_order`'s ``count`` (the model (v)'s: the last six with the cubic bound)."""
    gen = torch.Generator().manual_seed(seed)
    Z = _boxes(sp, rho, n_boxes, gen)
    r0, r1 = sp.radii(rho, rho0)
    X = sp.x_box(Z).intersect(sp.domain)
    X = Interval(torch.minimum(X.lo, X.hi), torch.maximum(X.lo, X.hi))
    models = sp._second_order(X, X.mid, Z, r1=r1)
    assert len(models) == count  # (iii)'s three forms, then (iv)'s (then (v)'s and (v) of r3's)
    ub = sp._best(Z, r0, r1, ShellSettings().nu, models[pick], torch.zeros(Z.shape[0], dtype=DTYPE))
    if bounds is not None:
        bounds.append(ub)
    bad = finite = 0
    for i in range(Z.shape[0]):
        z = Z.lo[i] + (Z.hi[i] - Z.lo[i]) * torch.rand(per_box, Z.shape[1], generator=gen, dtype=DTYPE)
        x = z @ sp.Wt.T
        v = prop.V64(x)
        keep = ((x >= sp.domain.lo) & (x <= sp.domain.hi)).all(-1) & (v >= rho0) & (v <= rho)
        if not bool(keep.any()) or not math.isfinite(float(ub[i])):
            continue
        finite += 1
        bad += int(float(_true_decrease(prop, x[keep]).max()) > float(ub[i]))
    return bad, finite


@pytest.mark.parametrize("name", PLANTS[1:3])
def test_the_cubic_model_encloses_the_true_decrease_and_a_false_curvature_is_caught(name):
    """The model (iv) alone (z^T diag(d) z + 2 z.K r3, r3 = r - H0[x, x] / 2, with the verified cubic
    bound of certify.search.cubic) is >= the true Vdot at every sample of each box's part of the shell, and
    finite on many boxes; with the concavity claimed twice as strong (d = 2 m, no SOS behind it) some
    box's bound falls below a sampled Vdot."""
    cl = _loop(name, "continuous")
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho = (4 if name == "car" else 1) * _level(sp)
    r0, r1 = sp.radii(rho, 0.3 * rho)
    cb = sp.use_cubic(r1)
    assert cb is not None and cb.proven > 0 and bool((torch.as_tensor(cb.d) >= sp.m).all())
    bad, finite = _cubic_violations(sp, prop, rho, 0.3 * rho)
    assert bad == 0 and finite >= 10
    sp._cubic_d = 2.0 * sp.m
    bad, _ = _cubic_violations(sp, prop, rho, 0.3 * rho)
    assert bad > 0


def _reptile_uav_loop() -> ClosedLoop:
    """The Reptile-adapted UAV (a tanh pi) with V from its certificate's P (the linearised Lyapunov equation's)."""
    import json

    from certify.kernels.quadform import P_of_record
    from train.checkpoint import load

    d = COMMITTED
    ck = load(d / "uav_reptile.pt")
    P = P_of_record(json.loads((d / "uav_reptile_lin.cert.json").read_text())["identity"]["lyapunov"], 12)
    return ClosedLoop(ck.system, QuadraticV(torch.as_tensor(P, dtype=DTYPE)), ck.pi, ck.xi)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["pvtol", "car", "uav-reptile"])
def test_the_third_order_model_encloses_the_true_decrease_and_a_lost_remainder_is_caught(name):
    """The model (v) alone (f's Hessian at each box's z_2 as a quadratic form in dz, its cubic part and
    the third-order remainder bounded over the box; with the cubic bound also for r3) is >= the true
    Vdot at every sample of each box's part of the shell and finite on many boxes; and its terms
    count: with the Hessian's quadratic form and the remainders dropped the bound is lower on most boxes
    (tests/bounds/test_third_order.py catches a remainder a tenth too small by sampling)."""
    cl = _reptile_uav_loop() if name == "uav-reptile" else _loop(name, "continuous")
    prop = Decrease(cl)
    sp = ShellProblem(prop, third=True)
    rho = 0.004 if name == "uav-reptile" else (4 if name == "car" else 1) * _level(sp)
    r0, r1 = sp.radii(rho, 0.3 * rho)
    assert sp.use_cubic(r1) is not None
    ub: list = []
    bad, finite = _cubic_violations(sp, prop, rho, 0.3 * rho, pick=slice(6, None), count=12, bounds=ub)
    assert bad == 0 and finite >= 10
    sp._third_radius = lambda loop, X, Z, z2, affine, ball: torch.zeros(Z.shape, dtype=DTYPE)
    real = sp._linear_models
    sp._linear_models = lambda L, P, zc, Z, base=None, quad=None, const3=None: real(L, P, zc, Z, base)
    _cubic_violations(sp, prop, rho, 0.3 * rho, pick=slice(6, None), count=12, bounds=ub)
    lower = ub[1] < ub[0]
    assert int(lower.sum()) > 0.5 * lower.numel()


@pytest.mark.slow
def test_the_third_order_model_proves_a_thin_shell_of_the_reptile_uav_in_a_few_boxes():
    """The Reptile-adapted UAV's shell [0.0015, 0.0017]: the model (v) with the cubic bound proves it in
    a few boxes (the whole ball's Taylor model), where without it 300 boxes do not suffice."""
    prop = Decrease(_reptile_uav_loop())
    r = prove_shell(prop, 0.0017, 0.0015, ShellSettings(third=True, time_limit=60, fallback=False))
    assert r.status == "verified" and r.n_boxes <= 8
    r = prove_shell(prop, 0.0017, 0.0015, ShellSettings(third=False, max_boxes=300, time_limit=60, fallback=False))
    assert r.status != "verified"


def test_the_per_coordinate_forms_with_a_base_bound_their_expression():
    """ShellProblem._linear_models with ``base`` (the model (iv): z^T diag(base) z + 2 z.(L dz + p),
    dz = z - z_c): for each returned form (l, P', const), sum_i (m_i + l_i) z_i^2 + 2 z_i p'_i + const is
    >= that expression at sampled z of each box and p of P (p' = p + gamma - l z_c, the same p); the
    quadratic part expanded about the centre instead, base_i (z_i - z_c,i)^2 (a bug this test caught in
    the model (iv): the cubic bound holds for z^T diag(base) z only), falls below it."""
    cl = _loop("pvtol", "continuous")
    sp = ShellProblem(Decrease(cl))
    gen = torch.Generator().manual_seed(3)
    n, B = sp.W.shape[0], 64
    m = sp.m
    zc = torch.randn(B, n, generator=gen, dtype=DTYPE)
    h = 0.05 + 0.3 * torch.rand(B, n, generator=gen, dtype=DTYPE)
    Z = Interval(zc - h, zc + h)
    Lm = 0.3 * torch.randn(B, n, n, generator=gen, dtype=DTYPE)
    L = Interval(Lm - 1e-3, Lm + 1e-3)
    pc = torch.randn(B, n, generator=gen, dtype=DTYPE)
    P = Interval(pc - 0.1, pc + 0.1)
    base = m + 0.5 * m.abs() * torch.rand(n, generator=gen, dtype=DTYPE)  # base >= m
    forms = sp._linear_models(L, P, zc, Z, base=base)
    t = torch.rand(B, 500, n, generator=gen, dtype=DTYPE)
    z = Z.lo.unsqueeze(1) + (Z.hi - Z.lo).unsqueeze(1) * t
    Lr = L.lo.unsqueeze(1) + (L.hi - L.lo).unsqueeze(1) * torch.rand(B, 500, n, n, generator=gen, dtype=DTYPE)
    s = torch.rand(B, 500, n, generator=gen, dtype=DTYPE)
    p = P.lo.unsqueeze(1) + (P.hi - P.lo).unsqueeze(1) * s
    dz = z - zc.unsqueeze(1)
    lhs = (base * z * z).sum(-1) + 2 * (z * (torch.einsum("bsij,bsj->bsi", Lr, dz) + p)).sum(-1)

    def rhs(l, Pp, const):
        pp = Pp.lo.unsqueeze(1) + (Pp.hi - Pp.lo).unsqueeze(1) * s  # the same p, shifted
        return ((m + l).unsqueeze(1) * z * z + 2 * z * pp).sum(-1) + const.unsqueeze(-1)

    for l, Pp, const in forms:
        assert float((lhs - rhs(l, Pp, const)).max()) <= 1e-9 * float(lhs.abs().max())
    l, Pp, const = forms[0]
    ex = base - m
    wrong = (l, Pp - (ex * zc), const + (ex * zc * zc).sum(-1))  # base (z - z_c)^2: the excess about the centre
    assert float((lhs - rhs(*wrong)).max()) > 0


def _reptile_uav() -> tuple[ClosedLoop, Decrease, ShellProblem]:
    """The committed Reptile-adapted UAV's closed loop (a 32-unit tanh pi) with V from pi's
    linearisation (certify.search.lyapunov)."""

    from certify.search.lyapunov import linearised_P

    ck = committed("uav_reptile")
    cl0 = ClosedLoop(ck.system, ck.V, ck.pi, ck.xi)
    V = QuadraticV(torch.as_tensor(linearised_P(cl0, *lqr.weights(ck.system))))
    cl = ClosedLoop(ck.system, V, ck.pi, ck.xi)
    prop = Decrease(cl)
    return cl, prop, ShellProblem(prop)


@pytest.mark.slow
def test_box_bounds_with_a_tanh_network_pi_enclose_the_true_decrease():
    """The bounds of the previous test for a network pi (its affine nodes clipped to their range on the
    segments from z_2 into the ball, certify.search.shell.ShellProblem.refinement), at a level the search
    proves: no sample above its box's bound, and some boxes proven."""
    _, prop, sp = _reptile_uav()
    rho = 0.0015
    sp.use_cubic(sp.radii(rho, 0.8 * rho)[1])
    bad, finite, proven = _violations(sp, prop, rho, 0.8 * rho, n_boxes=32, per_box=300)
    assert bad == 0 and finite >= 10 and proven >= 1


def _segment_misses(sp: ShellProblem, Z: Interval, z2: torch.Tensor, r1: float, gen: torch.Generator) -> int:
    """Samples xi = z_2 + t (z - z_2), z in Z with |z|^2 <= r1, whose affine node values fall outside
    the refinement's ranges."""
    X = sp.x_box(Z)
    ref = sp.refinement(Z, X, None, math.sqrt(r1) * (1 + 1e-15), z2)
    miss = 0
    for name, (_, Af, bf) in sp.affine.items():
        full = torch.full((Z.shape[0], Af.shape[0]), math.inf, dtype=DTYPE)
        rng = ref[name](Interval(-full, full))  # the per-box ranges themselves
        for i in range(Z.shape[0]):
            z = Z.lo[i] + (Z.hi[i] - Z.lo[i]) * torch.rand(2000, Z.shape[1], generator=gen, dtype=DTYPE)
            z = z[(z * z).sum(-1) <= r1]
            t = torch.rand(z.shape[0], 1, generator=gen, dtype=DTYPE)
            xi = z2[i] + t * (z - z2[i])
            v = (xi @ sp.Wt.T) @ Af.T + bf
            miss += int(((v < rng.lo[i]) | (v > rng.hi[i])).any(-1).sum())
    return miss


def test_the_refinement_holds_on_the_segments_into_the_ball_and_a_break_is_caught(monkeypatch):
    """pi's affine nodes clipped to hull(range over Z cap ball, value at z_2) hold at every sampled
    point of the segments [z_2, z] (z_2 in Z, z in Z cap {|z|^2 <= r1}), for boxes across the sphere;
    with the value at z_2 left out (the ball's range alone) some segment point outside the ball is missed."""
    _, _, sp = _reptile_uav()
    gen = torch.Generator().manual_seed(5)
    r1 = 0.0015
    n, R = sp.W.shape[0], math.sqrt(r1)
    u = torch.randn(24, n, generator=gen, dtype=DTYPE)
    c = u / u.norm(dim=-1, keepdim=True) * R * 1.1  # centres just outside the sphere
    w = R * (0.4 + 0.8 * torch.rand(24, n, generator=gen, dtype=DTYPE))
    Z = Interval(c - w / 2, c + w / 2)
    z2 = Z.lo + (Z.hi - Z.lo) * torch.rand(24, n, generator=gen, dtype=DTYPE)
    assert _segment_misses(sp, Z, z2, r1, gen) == 0
    real = ShellProblem.refinement
    monkeypatch.setattr(ShellProblem, "refinement", lambda self, Z, X, affine=None, ball=None, centre=None:
                        real(self, Z, X, affine, ball, None if centre is None else torch.zeros_like(centre)))
    assert _segment_misses(sp, Z, z2, r1, gen) > 0


@pytest.mark.slow
def test_the_shell_third_option_reaches_the_shell_problem():
    """certify.run --shell-third / --no-shell-third set RoASettings.shell.third, and certify.search.roa's shell
    problem (and a stack's) is built with the model (v) on or off; without either it is decided by pi's
    curvature: off for the PVTOL's LQR gain (affine), on for the Reptile UAV's tanh network."""
    from certify.search import roa
    from certify.run import build_parser, settings_from_args
    from certify.search.shell import pi_is_curved

    lqr_prop = Decrease(_loop("pvtol", "continuous"))
    tanh_prop = Decrease(_reptile_uav_loop())
    assert not pi_is_curved(lqr_prop.cl) and pi_is_curved(tanh_prop.cl)
    for argv, setting, lqr_on, tanh_on in (([], None, False, True), (["--shell-third"], True, True, True),
                                           (["--no-shell-third"], False, False, False)):
        st = settings_from_args(build_parser().parse_args(["--ckpt", "x.pt", "--out", "c.json", "--quick", *argv]))
        assert st.roa.shell.third is setting
        assert roa.shell_problem(lqr_prop, st.roa).third is lqr_on
        assert roa.shell_problem(tanh_prop, st.roa).third is tanh_on
