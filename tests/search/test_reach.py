"""Reach, then Lyapunov (certify.search.reach): the reach-set enclosures contain the true trajectories,
a deliberately broken rule is caught, and proven boxes really enter the certified set."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from certify.search import reach as reach_mod
from certify.api import closed_loop
from certify.bounds.intervals import DTYPE, Interval
from certify.search.reach import ReachSettings, Target, enclosures, reach_boxes
from train import lqr
import systems

CI_CKPT = "configs/ci/pendulum_adapted.pt"


def _pendulum_lqr(time: str = "continuous"):
    s = systems.get("pendulum")
    xi = s.xi(m=1.0, L=1.0, b=0.5)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    return closed_loop(V, pi, s, xi, time=time)


def _rk4(cl, x: torch.Tensor, h: float, sub: int) -> torch.Tensor:
    """The true flow over time h, by RK4 with `sub` substeps (far more accurate than the enclosures' widths)."""
    d = h / sub
    for _ in range(sub):
        k1 = cl.f64(x)
        k2 = cl.f64(x + 0.5 * d * k1)
        k3 = cl.f64(x + 0.5 * d * k2)
        k4 = cl.f64(x + d * k3)
        x = x + d / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _boxes(cl, n: int, scale: float, width: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    c = scale * (lo + (hi - lo) * torch.rand(n, lo.numel(), generator=g, dtype=DTYPE))
    w = width * (hi - lo)
    return c - w / 2, c + w / 2


def _samples(lo, hi, k: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(lo.shape[0], k, lo.shape[1], generator=g, dtype=DTYPE)
    u[:, 0], u[:, 1] = 0.0, 1.0  # two corners of each box
    return lo[:, None] + (hi - lo)[:, None] * u


def _outside(H: Interval, x: torch.Tensor, ok: torch.Tensor) -> int:
    """States x (B, k, n) outside their box's hull H (B, n), counted where the enclosure is valid."""
    out = ((x < H.lo[:, None]) | (x > H.hi[:, None])).any(-1).any(-1)
    return int((out & ok).sum())


@pytest.mark.parametrize("which", ["ci", "lqr"])
def test_continuous_enclosures_contain_the_true_flow(which):
    if which == "ci":
        from train.checkpoint import load

        ck = load(CI_CKPT)
        cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    else:
        cl = _pendulum_lqr()
    lo, hi = _boxes(cl, 24, 0.8, 0.05)
    x = _samples(lo, hi, 12)
    h = 0.02
    checked = 0
    for k, H, ok in enclosures(cl, lo, hi, 60, h):
        x = _rk4(cl, x.reshape(-1, 2), h, 8).reshape(x.shape)
        assert _outside(H, x, ok) == 0, f"step {k}: a true state escaped its enclosure"
        checked += int(ok.sum())
    assert checked > 24 * 30  # most boxes kept a valid enclosure for most steps


def test_point_states_catch_a_dropped_remainder(monkeypatch):
    """Point boxes: the enclosure must hold the true flow, not only the Euler step. Dropping the
    (h^2/2) Df(Y) f(Y) remainder (a planted bug) lets the true state escape, and the test sees it."""
    cl = _pendulum_lqr()
    lo, hi = _boxes(cl, 16, 0.9, 0.0)
    h = 0.05

    def escapes() -> int:
        x = lo.clone()[:, None]
        n = 0
        for _k, H, ok in enclosures(cl, lo, hi, 20, h):
            x = _rk4(cl, x.reshape(-1, 2), h, 20).reshape(x.shape)
            n += _outside(H, x, ok)
        return n

    assert escapes() == 0
    real_step = reach_mod._linear_step
    monkeypatch.setattr(reach_mod, "_linear_step", lambda c, G, r, J, Fc, extra=None: real_step(c, G, r, J, Fc))
    assert escapes() > 0


def test_discrete_enclosures_contain_the_euler_iterates_and_catch_a_dropped_slope_error(monkeypatch):
    cl = _pendulum_lqr("discrete")
    lo, hi = _boxes(cl, 24, 0.8, 0.08)
    x0 = _samples(lo, hi, 12)

    def escapes() -> int:
        x, n = x0.clone(), 0
        for _k, H, ok in enclosures(cl, lo, hi, 80, cl.dt):
            x = cl.step64(x.reshape(-1, 2)).reshape(x.shape)
            n += _outside(H, x, ok)
        return n

    assert escapes() == 0
    real = reach_mod._linear_step

    def no_spread(c, G, r, J, Fc, extra=None):  # planted bug: the Jacobian's width is ignored
        return real(c, G, r, Interval.point(J.mid), Fc, extra)

    monkeypatch.setattr(reach_mod, "_linear_step", no_spread)
    assert escapes() > 0


@pytest.mark.slow
def test_proven_boxes_enter_the_target_in_simulation():
    cl = _pendulum_lqr()
    S = torch.as_tensor(np.linalg.inv(np.diag([4.0, 50.0])), dtype=DTYPE)  # a small ellipsoid around 0 (the target)
    target = Target("ellipsoid", 1.0, S.numpy(), "test ellipsoid")
    res = reach_boxes(cl, target, ReachSettings(horizon=2.0, h=0.01, grid=4, max_depth=3, max_boxes=400, time_limit=0))
    assert res.status == "verified" and len(res.boxes) > 0
    b = torch.as_tensor(res.boxes)
    x = _samples(b[:, 0], b[:, 1], 8).reshape(-1, 2)
    entered = torch.zeros(x.shape[0], dtype=torch.bool)
    for _ in range(int(2.0 / 0.01)):
        x = _rk4(cl, x, 0.01, 4)
        entered |= ((x @ S) * x).sum(-1) <= 1.0
    assert bool(entered.all())


def test_an_unreachable_target_proves_nothing():
    cl = _pendulum_lqr()
    target = Target("ellipsoid", 1e-6, np.eye(2), "a tiny ball")
    res = reach_boxes(cl, target, ReachSettings(horizon=0.2, h=0.01, grid=3, max_depth=1, max_boxes=50, time_limit=0))
    assert len(res.boxes) == 0 and res.status == "undecided"


def test_settings_are_validated():
    with pytest.raises(ValueError):
        ReachSettings(horizon=0)
    with pytest.raises(ValueError):
        ReachSettings(max_boxes=0)


@pytest.mark.usefixtures("keep_threads")
@pytest.mark.parametrize("extra", [["--reach", "-1"], ["--reach", "2", "--deploy-dtype", "float32"], ["--reach", "2", "--reach-boxes", "0"]])
def test_cli_refuses_bad_reach_options(tmp_path, capsys, extra):
    from certify.run import main

    out = tmp_path / "c.json"
    code = main(["--ckpt", CI_CKPT, "--system", "pendulum", "--out", str(out), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err and "reach" in err and not out.exists()


@pytest.fixture(scope="module")
def reach_certificate(tmp_path_factory):
    """A pendulum LQR checkpoint and its certificate with reach boxes, saved (closed forms keep it fast)."""
    from certify.api import CertifySettings, certify_loop
    from certify.search.bab import BaBSettings
    from certify.search.roa import RoASettings
    from train import learn
    from train.checkpoint import load
    from train.settings import TrainSettings

    d = tmp_path_factory.mktemp("reach")
    learn.lqr_checkpoint(TrainSettings(system="pendulum", xi={"m": 1.0, "L": 1.0, "b": 0.5})).save(d / "lqr.pt")
    ck = load(d / "lqr.pt")
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    roa = RoASettings(bab=BaBSettings(time_limit=20.0, n_samples=512), time_budget=20.0, n_samples=1024, n_starts=3,
                      face_samples=64, max_bisections=4, volume_samples=4000, sim_samples=50, surface_samples=128, core=None)
    cert = certify_loop(cl, settings=CertifySettings(roa=roa, margins=None,
                                                     reach=ReachSettings(horizon=1.0, grid=4, max_depth=2, max_boxes=64,
                                                                         time_limit=0)),
                        checkpoint={"path": str(d / "lqr.pt"), "sha256": ck.meta["sha256"]})
    cert.save(d / "cert.json")
    return d / "cert.json"


@pytest.mark.slow
def test_certificate_records_reach_boxes(reach_certificate):
    """The reach figures sit beside the region's, the boxes in details.reach, and the region with
    reach holds S."""
    doc = json.loads(reach_certificate.read_text())
    rb, rv, vol = (doc["figures"][k] for k in ("reach.boxes", "reach.volume_fraction", "roa.volume_fraction"))
    d = doc["details"]["reach"]
    assert doc["figures"]["roa.rho"]["evidence"] == "verified"
    assert rb["evidence"] == "verified" and rb["value"] == len(d["lo"]) == len(d["steps"]) > 0
    assert rv["evidence"] == "sampled" and rv["value"] >= vol["value"]


def _tampered(src, tmp_path, edit):
    import shutil

    doc = json.loads(src.read_text())
    edit(doc)
    out = tmp_path / "cert.json"
    out.write_text(json.dumps(doc))
    for f in src.parent.iterdir():
        if f.name.startswith("cert.proof"):
            shutil.copy(f, tmp_path / f.name)
    return out


@pytest.mark.slow
def test_checker_replays_the_reach_boxes_and_rejects_tampering(reach_certificate, tmp_path):
    from certify.check import check

    rep = check(reach_certificate)
    assert rep.status == "valid", rep.text()
    assert any(line.startswith("checked  reach.boxes") for line in rep.lines)
    lo = np.array(json.loads(reach_certificate.read_text())["identity"]["box"][0])

    def widen(doc):  # one box stretched to the box's lower corner: states that do not enter S in time
        doc["details"]["reach"]["lo"][0] = lo.tolist()

    def level(doc):  # a target other than the certified level set
        doc["details"]["reach"]["level"] = doc["details"]["reach"]["level"] * 1.01

    def horizon(doc):  # more steps than the horizon stated
        doc["details"]["reach"]["max_steps"] = doc["details"]["reach"]["max_steps"] * 4

    def count(doc):
        doc["figures"]["reach.boxes"]["value"] += 1

    for edit in (widen, level, horizon, count):
        sub = tmp_path / edit.__name__
        sub.mkdir()
        rep = check(_tampered(reach_certificate, sub, edit))
        assert rep.status == "invalid" and "reach" in rep.failure, (edit.__name__, rep.text())
