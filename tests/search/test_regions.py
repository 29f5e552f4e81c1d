"""Region definitions: S = {x in box : V <= rho} is certified by what makes it invariant.

Discrete time needs no face condition (x+ in the box is part of the decrease claim); continuous
time needs, on every face point of S, V > rho or the flow pointing into the box. Each test checks
the new definition proves at least what the old one ("inside": V > rho on every face) did, never
more than is true (a face with outward flow inside {V <= rho} blocks it), and that sampled states
of every certified set stay in the box and converge.
"""

from __future__ import annotations

import math

import pytest
import torch

import systems
from benchmarks.discrete_pendulum import BOX as DBOX
from benchmarks.discrete_pendulum import DT, U_BOUNDS as DU
from benchmarks.discrete_pendulum import design
from certify import BaBSettings, Decrease, RoASettings, branch_and_bound
from certify.bounds.closedloop import ClosedLoop
from certify.search.roa import DECREASE_CLAIM, FACE_CLAIM, InflowOrAbove, converges, region_of_attraction
from train import lqr

D64 = torch.float64
SETTINGS = RoASettings(
    bab=BaBSettings(time_limit=math.inf, batch_size=4096, n_samples=1024, max_boxes=400_000),
    n_samples=2048, n_starts=4, ipopt_iter=60, face_samples=256, gap_tol=0.01, max_bisections=8,
    time_budget=math.inf, surface_samples=256, volume_samples=4000, sim_samples=64, sim_horizon=600,
)
NARROW = (torch.tensor([-0.5, -8.0], dtype=D64), torch.tensor([0.5, 8.0], dtype=D64))


def _in_set(cl: ClosedLoop, rho: float, n: int, seed: int) -> torch.Tensor:
    """n states uniform in S = {x in box : V(x) <= rho} (rejection sampling)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = cl.box.lo, cl.box.hi
    x = lo + (hi - lo) * torch.rand(400 * n, lo.numel(), generator=g, dtype=D64)
    with torch.no_grad():
        inside = x[cl.V64(x) <= rho]
    assert inside.shape[0] >= n
    return inside[:n]


@pytest.fixture(scope="module")
def discrete():
    s, xi, pi, V = design()
    cl = ClosedLoop(s, V, pi, xi, "discrete", DT, tuple(torch.tensor(b, dtype=D64) for b in DBOX),
                    tuple(torch.tensor(b, dtype=D64) for b in DU))
    return cl, {r: region_of_attraction(cl, RoASettings(**{**SETTINGS.__dict__, "region": r})) for r in ("inside", "invariant")}


@pytest.mark.slow
def test_discrete_time_certifies_the_invariant_set_not_just_the_inscribed_one(discrete):
    cl, res = discrete
    old, new = res["inside"], res["invariant"]
    assert old.status == new.status == "verified"
    assert new.rho > 2.0 * old.rho  # the level set of the benchmark's LQR V meets the box
    # within 1% of the smallest level where the claim fails, and the witness refutes it
    assert new.upper_witness is not None and new.rho >= 0.99 * new.rho_upper
    x = torch.tensor([new.upper_witness.x], dtype=D64)
    v, g = Decrease(cl).evaluate(x)
    assert float(g[0]) > 0 and float(v[0]) == pytest.approx(new.rho_upper)


@pytest.mark.slow
def test_discrete_time_sampled_states_of_the_set_stay_in_it_and_converge(discrete):
    """Monte Carlo check of the new definition: the Euler map of the certificate, from 1500
    uniform states of S, stays in the box, never leaves S, and converges."""
    cl, res = discrete
    rho = res["invariant"].rho
    x = _in_set(cl, rho, 1500, 0)
    lo, hi = cl.box.lo, cl.box.hi
    with torch.no_grad():
        for _ in range(400):
            x = cl.step64(x)
            assert bool(((x >= lo) & (x <= hi)).all())
            assert bool((cl.V64(x) <= rho * (1 + 1e-12)).all())
        assert float(x.norm(dim=-1).max()) < 1e-3


@pytest.fixture(scope="module")
def continuous():
    s = systems.get("pendulum")
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)
    cl = ClosedLoop(s, V, pi, xi, box=NARROW)
    return cl, {r: region_of_attraction(cl, RoASettings(**{**SETTINGS.__dict__, "region": r})) for r in ("inside", "invariant")}


def _outward_face_min(cl: ClosedLoop) -> float:
    """min V over the face points of the narrow box where the flow does not point inward (dense grid)."""
    best = math.inf
    w = torch.linspace(-8.0, 8.0, 20001, dtype=D64)
    for value, sign in ((0.5, 1.0), (-0.5, -1.0)):
        x = torch.stack([torch.full_like(w, value), w], -1)
        with torch.no_grad():
            out = sign * cl.f64(x)[:, 0] >= 0
            best = min(best, float(cl.V64(x)[out].min()))
    return best


@pytest.mark.slow
def test_continuous_time_a_face_with_outward_flow_blocks_the_level(continuous):
    cl, res = continuous
    old, new = res["inside"], res["invariant"]
    assert old.status == new.status == "verified"
    cap = _outward_face_min(cl)
    # sound: never at or above a face state of S with outward flow
    assert new.rho < cap
    # and it proves more than the inscribed set, up to within 1% of the true cap (where the
    # flow along the face turns outward); the upper limit found by search is within 1% above it
    assert new.rho > 1.1 * old.rho and new.rho >= 0.99 * cap
    assert cap <= new.rho_upper <= 1.01 * cap
    # the property itself, asked above the cap, is refuted with a face state with outward flow
    lo, hi = NARROW
    prop = InflowOrAbove(cl, lo, hi, 0, 0.5, 1.02 * cap, upper=True)
    r = branch_and_bound(prop, 1.0, -1.0, BaBSettings(time_limit=math.inf, max_boxes=100_000))
    assert r.status == "falsified"
    x = prop.embed(r.counterexample.unsqueeze(0))
    with torch.no_grad():
        assert float(cl.V64(x)[0]) <= 1.02 * cap and float(cl.f64(x)[0, 0]) >= 0
    w = new.upper_witness
    assert w is not None and w.claim in (DECREASE_CLAIM, FACE_CLAIM)
    if w.claim == FACE_CLAIM:  # a face state of S whose flow leaves the box
        xw = torch.tensor([w.x], dtype=D64)
        on_face = abs(abs(w.x[0]) - 0.5) < 1e-12
        with torch.no_grad():
            assert on_face and math.copysign(1.0, w.x[0]) * float(cl.f64(xw)[0, 0]) >= 0


@pytest.mark.slow
def test_continuous_time_sampled_states_of_the_set_stay_in_the_box_and_converge(continuous):
    cl, res = continuous
    x0 = _in_set(cl, res["invariant"].rho, 300, 1)
    ok = converges(cl, x0, horizon=800, radius=0.05, domain=cl.box)
    assert bool(ok.all())


def test_the_region_setting_is_checked():
    with pytest.raises(ValueError, match="region"):
        RoASettings(region="touching")
