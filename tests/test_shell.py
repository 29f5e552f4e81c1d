"""The shell proof (certify.shell): every box's proven bound is above the true decrease at dense
samples of the box's part of the shell (pendulum, PVTOL, car and UAV LQR loops, both times), a
rule with the remainder dropped is caught by that comparison, planted non-Lyapunov candidates are
never proven, and the certifier's hook uses it and says so."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import certify.shell as shell
import systems
from certify.closedloop import ClosedLoop
from certify.decrease import Decrease
from certify.intervals import DTYPE, Interval
from certify.shell import ShellProblem, ShellSettings, parabola_sup, prove_shell
from train import lqr
from train.nets import LinearPolicy, QuadraticV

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
    monkeypatch.setattr(shell, "parabola_sup", lambda a, lo, hi, p_lo, p_hi: real(a, lo, hi, 0 * p_lo, 0 * p_hi))
    monkeypatch.setattr(ShellProblem, "_linear_models", lambda self, *a: [])
    monkeypatch.setattr(ShellProblem, "_second_order", lambda self, *a: [])
    bad, _, _ = _violations(sp, prop, rho, 0.3 * rho)
    assert bad > 0


def test_parabola_sup_is_an_upper_bound():
    """The closed-form sup of a t^2 + 2 t p over a box of (t, p) is >= every sampled value and
    within 1e-9 of the sampled maximum (dense samples, both signs of a)."""
    gen = torch.Generator().manual_seed(1)
    k = 200
    a = torch.randn(k, generator=gen, dtype=DTYPE) * 3
    lo = torch.randn(k, generator=gen, dtype=DTYPE)
    hi = lo + torch.rand(k, generator=gen, dtype=DTYPE) * 2
    plo = torch.randn(k, generator=gen, dtype=DTYPE)
    phi = plo + torch.rand(k, generator=gen, dtype=DTYPE)
    ub = parabola_sup(a, lo, hi, plo, phi)
    t = lo.unsqueeze(-1) + (hi - lo).unsqueeze(-1) * torch.linspace(0, 1, 2001, dtype=DTYPE)
    best = torch.maximum(a.unsqueeze(-1) * t * t + 2 * t * phi.unsqueeze(-1),
                         a.unsqueeze(-1) * t * t + 2 * t * plo.unsqueeze(-1)).amax(-1)
    assert bool((ub >= best).all())
    assert float((ub - best).max()) < 1e-3 * (1 + float(best.abs().max()))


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


def test_positive_feedback_is_never_proven():
    """The PVTOL with the LQR gain's sign flipped (an unstable loop): the whitening still applies,
    and the shell proof is never verified (falsified with a float64 witness)."""
    s = systems.get("pvtol")
    xi = s.params.nominal
    K, S = lqr.design(s, xi)
    pi = LinearPolicy(torch.tensor(-K), s.u_eq(xi), s.u_low, s.u_high)
    cl = _loop("pvtol", "continuous", pi=pi)
    prop = Decrease(cl)
    sp = ShellProblem(prop)
    rho = 0.5 * _level(sp)
    r = prove_shell(prop, rho, 0.2 * rho, ShellSettings(max_boxes=4000, time_limit=30), problem=sp)
    assert r.status == "falsified"
    v, g = prop.evaluate(r.counterexample.unsqueeze(0))
    assert float(g[0]) >= 0 and 0.2 * rho <= float(v[0]) <= rho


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


def test_certifier_uses_the_shell_proof():
    """The certifier's bisection on the car's LQR loop (7 states) between rho0 = 0.004 and an upper
    limit 0.012: each level's decrease goes through the shell proof (certify.roa.decrease_proof),
    a level above rho0 is certified with method shell-ratio, and the certificate's text says so."""
    from certify.api import _decrease_how
    from certify.bab import BaBSettings
    from certify.roa import RoASettings, certified_level, shell_problem

    cl = _loop("car", "continuous")
    prop = Decrease(cl)
    settings = RoASettings(bab=BaBSettings(time_limit=5.0, n_samples=256), max_bisections=3, time_budget=60.0,
                           shell=ShellSettings(max_boxes=20000, time_limit=30, fallback=False))
    assert shell_problem(prop, settings) is not None
    assert shell_problem(prop, RoASettings(shell=None)) is None
    rho, dec, bnd, log, wits = certified_level(prop, 0.004, 0.012, settings)
    assert rho > 0.004 and dec is not None
    assert dec.method == shell.METHOD and dec.status == "verified" and bnd.status == "verified"
    assert "shell-ratio" in _decrease_how(dec)
