"""The level search's stopping rule: past gap_tol it refines towards fine_gap_tol while the dearest
level so far fits in the time left, and the certificate states why it stopped and its final gap.

The faces and the decrease are stand-ins (proven iff rho <= THRESHOLD, each level reporting a chosen
wall time), so the rule is tested without timing the machine."""

from __future__ import annotations


from certify.search import roa
from certify.search.bab import BaBResult, BaBSettings
from certify.search.decrease import Decrease
import systems
from certify.bounds.closedloop import ClosedLoop
from tests.helpers import CI_CKPT
from train.checkpoint import load

THRESHOLD = 0.6


def pendulum_lqr_loop() -> ClosedLoop:
    """The CI checkpoint's closed loop (2 states: plain bisection, no shell proof)."""
    ck = load(CI_CKPT)
    return ClosedLoop(systems.get("pendulum"), ck.V, ck.pi, ck.xi)


def _search(monkeypatch, seconds_per_level: float, **settings):
    def boundary(prop, rho, *a, **k):
        return roa.BoundaryCheck("verified", rho, 1, seconds_per_level)

    def decrease(prop, rho, rho0, *a, **k):
        ok = rho <= THRESHOLD
        return BaBResult(status="verified" if ok else "undecided", counterexample=None, counterexample_g=None,
                         n_boxes=1, undecided_fraction=0.0 if ok else 1.0, proven_fraction=1.0 if ok else 0.0,
                         wall_time=0.0, margin=0.0, method="bab", rho=rho, rho0=rho0)

    monkeypatch.setattr(roa, "region_boundary", boundary)
    monkeypatch.setattr(roa, "decrease_proof", decrease)
    prop = Decrease(pendulum_lqr_loop())
    outcome: dict = {}
    s = roa.RoASettings(bab=BaBSettings(time_limit=1.0), shell=None, **settings)
    rho, _, _, log, _ = roa.certified_level(prop, 0.01, 1.0, s, outcome=outcome)
    return rho, log, outcome


def test_a_cheap_search_goes_on_to_the_fine_gap(monkeypatch):
    rho, log, out = _search(monkeypatch, 0.0, time_budget=60.0, max_bisections=20, fine_share=100.0)
    assert out["gap"] <= 1e-4 and "fine_gap_tol" in out["stop"]
    assert THRESHOLD * (1 - 1e-4) <= rho <= THRESHOLD
    assert all((e["decrease"] == "verified") == (e["rho"] <= THRESHOLD) for e in log)


def test_a_dear_search_stops_at_gap_tol_and_says_why(monkeypatch):
    """Each level reporting more seconds than the whole budget: past gap_tol the search stops."""
    rho, log, out = _search(monkeypatch, 20.0, time_budget=15.0, gap_tol=0.5)
    assert out["gap"] <= 0.5 and out["gap"] > 1e-4
    assert "gap_tol" in out["stop"] and "would not fit" in out["stop"]
    assert rho <= THRESHOLD


def test_the_refinement_spends_at_most_fine_share_of_the_boxes_before_it(monkeypatch):
    """Each stand-in level bounds 1 box: past gap_tol, at most fine_share times the boxes spent so far."""
    rho, log, out = _search(monkeypatch, 0.0, time_budget=60.0, max_bisections=20, fine_share=0.5)
    gaps = []
    lo, hi = 0.01, 1.0
    for i, e in enumerate(log):
        gaps.append((hi - lo) / hi)
        lo, hi = (e["rho"], hi) if e["decrease"] == "verified" else (lo, e["rho"])
    reached = next(i for i, g in enumerate(gaps) if g <= 0.01)  # levels tried before the gap reached gap_tol
    assert len(log) - reached <= 0.5 * reached and "fine_share" in out["stop"]
    assert out["gap"] <= 0.01


def test_max_bisections_caps_the_fine_phase(monkeypatch):
    rho, log, out = _search(monkeypatch, 0.0, time_budget=60.0, max_bisections=4, fine_share=100.0)
    assert len(log) == 4 and out["stop"] == "max_bisections"


def test_the_certificate_states_the_gap_and_the_stop():
    from certify.api import CertifySettings, certify_loop
    from certify.certificate import Name

    cl = pendulum_lqr_loop()
    settings = CertifySettings(margins=None, roa=roa.RoASettings(
        bab=BaBSettings(time_limit=1e9, n_samples=256, max_boxes=200_000), core=None, n_samples=512, n_starts=4,
        ipopt_iter=40, face_samples=128, max_bisections=12, volume_samples=500, sim_samples=16, surface_samples=256,
        time_budget=1e9))
    cert = certify_loop(cl, settings=settings)
    rho = cert.figure(Name.RHO)
    gap, stop = rho.get("gap"), rho.get("stop")
    assert stop is not None and cert.details["roa"]["stop"] == stop and cert.details["roa"]["gap"] == gap
    if rho.value > cert.value(Name.RHO0):
        assert gap is not None and 0 <= gap <= 0.01
