"""Budgets by boxes (certify.search.progress): respected exactly, deterministic, recorded in the
certificate, never a wrong proof when spent; bad values are one-line errors (exit 2)."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
import scipy.linalg as sla
import torch

import systems
from certify import BaBSettings, Decrease, branch_and_bound, run
from certify.search import progress
from certify.bounds.closedloop import ClosedLoop
from certify.search.progress import BoxBudget, Meter, metered
from train import lqr as lqr_design
from tests.helpers.loops import Linear, Quadratic, ellipse_box, task_checkpoint

D64 = torch.float64
#: torch's thread count restored after each test (run.main sets one thread)
pytestmark = pytest.mark.usefixtures("keep_threads")
#: small batches, so a budget can stop a search inside a batch; no time limit
SETTINGS = BaBSettings(time_limit=math.inf, batch_size=256, max_boxes=200_000)


@pytest.fixture(scope="module")
def loop():
    """The pendulum at nominal xi with its LQR controller and Riccati V (a true decrease claim)."""
    s = systems.get("pendulum")
    xi = s.params.nominal
    A, B = s.linearize(xi)
    P = sla.solve_continuous_are(A, B, np.eye(2), np.eye(1))
    return ClosedLoop(s, Quadratic(P), Linear(B.T @ P), xi), ellipse_box(P, 5.0), P


def _prove(loop, budget=None, rho=5.0, stage=None):
    cl, dom, _ = loop
    prop = Decrease(cl, domain=dom)
    if budget is None:
        return branch_and_bound(prop, rho, 0.05, SETTINGS), None
    meter = Meter(budget)
    with metered(meter), progress.stage(stage or "decrease"):
        r = branch_and_bound(prop, rho, 0.05, SETTINGS)
    return r, meter


@pytest.mark.slow
def test_budget_is_respected_and_a_spent_search_is_undecided(loop):
    full, _ = _prove(loop)
    assert full.status == "verified" and full.n_boxes > 600
    for n in (1, 257, full.n_boxes // 3, full.n_boxes - 1):  # (inside a batch, at its edge, ...)
        r, meter = _prove(loop, BoxBudget(boxes=n))
        assert r.status == "undecided" and r.undecided_fraction > 0
        assert r.n_boxes == meter.total == n and meter.used == {"decrease": n}
        assert meter.spent == ["decrease"]
    # enough boxes: the very proof of the search without a budget
    r, meter = _prove(loop, BoxBudget(boxes=full.n_boxes))
    assert r.status == "verified" and r.n_boxes == full.n_boxes == meter.total and meter.spent == []


def test_stage_budget_caps_its_stage_only(loop):
    r, meter = _prove(loop, BoxBudget(stages={"decrease": 300}))
    assert r.status == "undecided" and r.n_boxes == 300 and meter.used["decrease"] == 300
    r, meter = _prove(loop, BoxBudget(stages={"decrease": 300}), stage="faces")  # another stage's cap
    assert r.status == "verified" and meter.spent == []
    r, meter = _prove(loop, BoxBudget(boxes=200, stages={"decrease": 300}))  # the total comes first
    assert r.n_boxes == 200 and meter.spent == ["decrease"]


def test_spent_budget_never_verifies_a_false_claim(loop):
    """rho far above the level the LQR loop decreases on: no budget may turn that into a proof."""
    cl, dom, P = loop
    wide = (3 * dom[0], 3 * dom[1])
    prop = Decrease(cl, domain=wide)
    s = BaBSettings(time_limit=math.inf, batch_size=64, max_boxes=50_000, n_samples=4, attack_steps=0)
    for n in (1, 10, 100, 1000, 5000):
        with metered(Meter(BoxBudget(boxes=n))) as meter:
            r = branch_and_bound(prop, 400.0, 0.05, s)
        assert r.status != "verified" and meter.total <= n


@pytest.mark.slow
@pytest.mark.parametrize("n", [1, 200])
def test_core_margins_and_reach_respect_the_budget_and_stay_sound(n):
    """Each stage that counts boxes elsewhere (core, Proposition 2's sups, reach) stops within the
    budget; a sup stopped early is still an upper bound of the true one (or none at all)."""
    from certify.search.core import CoreSettings, core_certificate
    from certify.search.lmi import local_certificate
    from certify.search.margins import proposition2
    from certify.search.reach import ReachSettings, Target, reach_boxes
    from tests.helpers.loops import MARGINS as MS, K, closed_form, linear_family

    s = systems.get("pendulum")
    xi = s.xi(m=3, L=1, b=1)
    pi, V = lqr_design.controller(s, xi, design_xi=xi)
    cl = ClosedLoop(s, V, pi, xi)
    lmi = local_certificate(cl)
    with metered(Meter(BoxBudget(boxes=n))) as meter, progress.stage("core"):
        core = core_certificate(cl, lmi.P, lmi.c, CoreSettings(max_boxes=4096, time_budget=math.inf))
    assert 0 < meter.total <= n and core.status.value in ("verified", "undecided")

    P, true = closed_form((2.4, 0.5))
    loop = ClosedLoop(linear_family(), Quadratic(P), Linear(K), torch.tensor((2.4, 0.5), dtype=D64))
    with metered(Meter(BoxBudget(stages={"margins": n}))) as meter, progress.stage("margins"):
        m = proposition2(loop, settings=MS)
    assert meter.used["margins"] <= n
    for key in ("c_delta", "L_V", "eps_delta"):
        assert m.sups[key].verified >= true[key] * (1 - 1e-9), key  # inf when nothing was bounded
    assert -m.sups["minus_eta0"].verified <= true["eta0"] * (1 + 1e-9)

    target = Target("ellipsoid", 1.0, np.linalg.inv(np.diag([4.0, 50.0])), "test ellipsoid")
    with metered(Meter(BoxBudget(boxes=n))) as meter, progress.stage("reach"):
        res = reach_boxes(cl, target, ReachSettings(horizon=0.5, h=0.01, grid=4, max_depth=3, max_boxes=400, time_limit=0))
    assert res.tried == meter.total <= n


@pytest.mark.parametrize("kw", [{"boxes": 0}, {"boxes": -3}, {"boxes": 2.5}, {"boxes": True},
                                {"stages": {"nowhere": 3}}, {"stages": {"core": 0}}])
def test_bad_budgets_are_refused(kw):
    with pytest.raises(ValueError):
        BoxBudget(**kw)


def test_meter_without_budget_grants_everything_and_counts():
    m = Meter()
    with metered(m):
        with progress.stage("core"):
            assert progress.take(5) == 5 and progress.room(10**12)
        assert progress.take(3) == 3
    assert m.total == 8 and m.used == {"core": 5, "other": 3}
    assert progress.take(7) == 7 and progress.left() is None  # no meter active: no counting
    rec = m.record(time_limits=True)
    assert rec["kind"] == "time" and not rec["deterministic"]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_shows_boxes_rate_undecided_and_estimate(loop, monkeypatch):
    cl, dom, _ = loop
    term = _Terminal()
    monkeypatch.setattr("sys.stderr", term)
    meter = Meter(BoxBudget(boxes=5000), bar=True)
    with metered(meter), progress.stage("decrease"):
        branch_and_bound(Decrease(cl, domain=dom), 5.0, 0.05, SETTINGS)
        meter._bar.refresh()
        text = term.getvalue()
    assert "decrease" in text and "box/s" in text and "undecided" in text
    assert "/5.00k" in text and "<" in text  # boxes of the budget, and the time left estimated from it
    quiet = _Terminal()
    monkeypatch.setattr("sys.stderr", quiet)
    with metered(Meter(BoxBudget(boxes=5000), bar=False)):
        branch_and_bound(Decrease(cl, domain=dom), 5.0, 0.05, SETTINGS)
    assert quiet.getvalue() == ""


# ---- the command line ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return task_checkpoint(tmp_path_factory.mktemp("ckpt"))


QUICK = ["--quick", "--no-margins", "--quiet"]


def _certify(ckpt, out, *extra):
    assert run.main(["--ckpt", str(ckpt), "--out", str(out), *QUICK, *extra]) == 0
    return json.loads(out.read_text())


def _same_proof(a, b):
    """Two certificates state the same figures from the same proof (times and dates aside)."""
    assert a["figures"] == b["figures"] and a["counterexamples"] == b["counterexamples"]
    strip = [{k: v for k, v in e.items() if k != "wall_time"} for e in a["details"]["roa"]["bisection"]]
    assert strip == [{k: v for k, v in e.items() if k != "wall_time"} for e in b["details"]["roa"]["bisection"]]
    assert a["identity"]["budget"] == b["identity"]["budget"] and a["identity"]["settings"] == b["identity"]["settings"]


@pytest.mark.slow
def test_box_budget_certificate_is_deterministic_and_recorded(ckpt, tmp_path):
    args = ["--box-budget", "4000", "--stage-budget", "core=2500"]
    a = _certify(ckpt, tmp_path / "a.json", *args)
    b = _certify(ckpt, tmp_path / "b.json", *args)
    _same_proof(a, b)
    pa, pb = (np.load(tmp_path / f"{n}.proof.npz") for n in "ab")
    assert sorted(pa.files) == sorted(pb.files) and all(np.array_equal(pa[k], pb[k]) for k in pa.files)
    bud = a["identity"]["budget"]
    assert bud["kind"] == "boxes" and bud["deterministic"] and not bud["time_limits"]
    assert bud["boxes"] == 4000 and bud["stages"] == {"core": 2500}
    assert bud["used"] == sum(bud["used_by_stage"].values()) <= 4000 and bud["used_by_stage"]["core"] <= 2500
    assert bud["used_by_stage"]["decrease"] > 0  # the bisection had boxes left
    assert a["figures"]["roa.rho"]["evidence"] == "verified"
    assert a["identity"]["settings"]["budget"] == {"boxes": 4000, "stages": {"core": 2500}}
    # the time limits are off with a box budget alone
    assert a["identity"]["settings"]["roa"]["time_budget"] >= progress.NO_LIMIT


@pytest.mark.slow
def test_small_box_budget_is_spent_and_says_so(ckpt, tmp_path):
    doc = _certify(ckpt, tmp_path / "c.json", "--box-budget", "700")
    bud = doc["identity"]["budget"]
    assert bud["used"] <= 700 and bud["spent_in"] and doc["details"]["roa"]["bisection"] == []
    # what is certified without the level search is rho0 alone, still proven
    assert doc["figures"]["roa.rho"]["value"] == doc["figures"]["roa.rho0"]["value"]


@pytest.mark.slow
def test_box_budget_with_time_budget_names_both(ckpt, tmp_path):
    doc = _certify(ckpt, tmp_path / "d.json", "--box-budget", "100000", "--budget", "30")
    bud = doc["identity"]["budget"]
    assert bud["kind"] == "boxes and time" and bud["time_limits"] and not bud["deterministic"]


@pytest.mark.parametrize("args, message", [
    (["--box-budget", "0"], "--box-budget must be a positive integer"),
    (["--box-budget", "-5"], "--box-budget must be a positive integer"),
    (["--box-budget", "2.5"], "--box-budget must be a positive integer"),
    (["--box-budget", "lots"], "--box-budget must be a positive integer"),
    (["--stage-budget", "core=0"], "--stage-budget core must be"),
    (["--stage-budget", "core"], "STAGE=N"),
    (["--stage-budget", "nowhere=5"], "unknown budget stage"),
    (["--budget-file", "{d}/none.toml"], "budget file not found"),
    (["--budget-file", "{d}/bad.toml"], "malformed TOML"),
    (["--budget-file", "{d}/other.toml"], "unknown: roa"),
    (["--budget-file", "{d}/zero.toml"], "budget.boxes must be"),
])
def test_bad_budget_options_exit_2_with_one_line(ckpt, tmp_path, capsys, args, message):
    (tmp_path / "bad.toml").write_text("[budget\nboxes = 3")
    (tmp_path / "other.toml").write_text("[budget]\nboxes = 3\n[roa]\nx = 1\n")
    (tmp_path / "zero.toml").write_text("[budget]\nboxes = 0\n")
    out = tmp_path / "cert.json"
    code = run.main(["--ckpt", str(ckpt), "--out", str(out), *QUICK, *[a.format(d=tmp_path) for a in args]])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not out.exists()


def test_budget_file_sets_the_budget(ckpt, tmp_path):
    (tmp_path / "b.toml").write_text("[budget]\nboxes = 3000\n[budget.stages]\ncore = 1000\n")
    args = run.build_parser().parse_args(["--ckpt", "c.pt", "--out", "o.json", "--budget-file", str(tmp_path / "b.toml")])
    assert run.box_budget(args) == BoxBudget(boxes=3000, stages={"core": 1000})
    args.box_budget = "5000"  # the option wins over the file
    assert run.box_budget(args) == BoxBudget(boxes=5000, stages={"core": 1000})


def test_help_says_which_budget_wins():
    text = " ".join(run.build_parser().format_help().split())
    assert "--box-budget N" in text and "whichever runs out first" in text and "time limits are then off" in text
