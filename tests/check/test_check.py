"""certify.check: a stored proof replayed without the search; tampered certificates are rejected."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np
import pytest
import torch

from adaptcert.plumbing import UsageError
from certify import check
from certify.api import certify_loop, closed_loop
from certify.search.bab import BaBSettings
from certify.certificate.document import Name, proof_path
from certify.search.decrease import Decrease
from certify.bounds.intervals import Interval
from tests.helpers.certificates import (CKPT, CORE_SETTINGS, DISCRETE_SETTINGS, MARGIN_SETTINGS, SETTINGS, certificate,

                                        copy, edit_json, edit_proof)
from train.checkpoint import load


@pytest.fixture(scope="module")
def cert_file(tmp_path_factory) -> pathlib.Path:
    return certificate(tmp_path_factory.mktemp("cert") / "cert.json")


def raise_core_c(d: dict) -> None:
    """The core's level raised 1%: the figure and the proof's record both."""
    c = d["figures"][Name.CORE_C]["value"] * 1.01
    d["figures"][Name.CORE_C]["value"] = c
    d["details"]["proof"]["claims"]["core"]["c"] = c


@pytest.mark.slow
def test_untampered_certificate_is_valid(cert_file, capsys):
    rep = check.check(cert_file)
    assert rep.status == "valid", rep.text()
    text = rep.text()
    for claim in (Name.LMI_C, Name.RHO0, "V decreases", "face x_0", "face x_1"):
        assert f"checked  {claim}" in text or claim in text
    assert check.main([str(cert_file)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-2].startswith("valid")


@pytest.mark.slow
@pytest.mark.parametrize("tamper", ["rho_up_1pct", "leaf_removed", "leaf_moved", "rule_changed", "box_widened",
                                    "margin_changed", "ellipsoid_raised"])
def test_tampered_certificate_is_rejected(cert_file, tmp_path, tamper):
    path = copy(cert_file, tmp_path)
    if tamper == "rho_up_1pct":
        edit_json(path, lambda d: d["figures"][Name.RHO].update(value=d["figures"][Name.RHO]["value"] * 1.01))
    elif tamper == "leaf_removed":  # one leaf's code dropped from the tree
        def drop(a):
            i = int(np.nonzero(a["decrease.tree"] >= check.LEAF_BASE)[0][7])
            a["decrease.tree"] = np.delete(a["decrease.tree"], i)
        edit_proof(path, drop)
    elif tamper == "leaf_moved":  # the tree's box altered: its leaves no longer cover the region's box
        def move(a):
            a["decrease.root"][1, 1] *= 0.99
        edit_proof(path, move)
    elif tamper == "rule_changed":  # a leaf closed as "proven" relabelled "above rho"
        def relabel(a):
            i = int(np.nonzero(a["decrease.tree"] == check.LEAF_BASE + check.PROVEN)[0][0])
            a["decrease.tree"][i] = check.LEAF_BASE + check.ABOVE
        edit_proof(path, relabel)
    elif tamper == "box_widened":
        edit_json(path, lambda d: d["identity"]["box"][1].__setitem__(1, d["identity"]["box"][1][1] * 1.05))
    elif tamper == "margin_changed":  # the LMI's stored decay margin
        edit_json(path, lambda d: d["details"]["proof"]["claims"]["lmi"].update(
            decay=d["details"]["proof"]["claims"]["lmi"]["decay"] * 1.01))
    elif tamper == "ellipsoid_raised":
        edit_json(path, lambda d: d["figures"][Name.LMI_C].update(value=d["figures"][Name.LMI_C]["value"] * 4))
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.text().splitlines()[-1].startswith("invalid: ")
    assert check.main([str(path)]) == 1


@pytest.mark.slow
def test_changed_checkpoint_or_proof_file_is_refused(cert_file, tmp_path, capsys):
    path = copy(cert_file, tmp_path)
    ck = tmp_path / "other.pt"
    data = torch.load(CKPT, weights_only=True)
    data["nets"]["pi"]["state"]["g.2.bias"] = data["nets"]["pi"]["state"]["g.2.bias"] + 1e-3
    torch.save(data, ck)
    with pytest.raises(UsageError, match="not the certified one"):
        check.check(path, str(ck))
    assert check.main([str(path), "--ckpt", str(ck)]) == 2
    assert "refused" in capsys.readouterr().err
    npz = proof_path(path)
    npz.write_bytes(npz.read_bytes() + b"\0")
    with pytest.raises(UsageError, match="has changed since certification"):
        check.check(path)


@pytest.mark.slow
def test_planted_search_bug_is_caught(tmp_path, monkeypatch):
    """A search that 'proves' every wide box (a pruning bug) certifies; the checker rejects it."""
    honest = Decrease.bounds

    def buggy(self, box: Interval, method: str = "mean_value"):
        level, g = honest(self, box, method)
        wide = (box.hi - box.lo)[..., 0] > 1.0  # boxes wider than 1 rad in theta: pretend proven
        return level, Interval(torch.where(wide, -torch.ones_like(g.lo), g.lo), torch.where(wide, -torch.ones_like(g.hi), g.hi))

    monkeypatch.setattr(Decrease, "bounds", buggy)
    path = certificate(tmp_path / "bug.json")
    monkeypatch.setattr(Decrease, "bounds", honest)
    doc = json.loads(path.read_text())
    assert doc["figures"][Name.RHO]["evidence"] == "verified"
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert "V decreases" in rep.failure and "state x = (" in rep.failure


def test_tiling_sweep_is_exact():
    lo = np.array([[0.0, 0.0], [0.5, 0.0], [0.5, 0.5]])
    hi = np.array([[0.5, 1.0], [1.0, 0.5], [1.0, 1.0]])
    b0, b1 = np.zeros(2), np.ones(2)
    assert check.tiling_error(lo, hi, b0, b1) is None
    assert "covered by no leaf" in check.tiling_error(lo, np.where(hi == 0.5, np.nextafter(0.5, 0), hi), b0, b1)
    assert "overlap" in check.tiling_error(lo, np.where(hi == 0.5, np.nextafter(0.5, 1), hi), b0, b1)
    assert "covered by no leaf" in check.tiling_error(lo[:2], hi[:2], b0, b1)
    assert check.tiling_error(lo, hi, b0, np.array([1.0, 1.5])) is not None


def test_float32_bound_contains_float32_evaluations():
    """pi as deployed (float32 state, float32 layers) stays within the a-priori bound at dense samples."""
    import copy

    from certify.kernels import float32
    from train import lqr

    ck = load(CKPT)
    lo, hi = (b.to(torch.float64) for b in ck.system.box)
    g = torch.linspace(0, 1, 301, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    rand = torch.rand(100_000, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = lo + (hi - lo) * torch.cat([grid, rand])
    lin, _ = lqr.controller(ck.system, ck.xi)
    for pi in (ck.pi, lin):
        bound = float32.pi_error(pi, lo.numpy(), hi.numpy())
        with torch.no_grad():
            err = (pi.float()(x.float()).double() - copy.deepcopy(pi).double()(x)).abs().amax(0).numpy()
        assert np.all(err <= bound), (type(pi).__name__, err, bound)
        assert np.all(err > 0) and np.all(bound < 1e-2 * (ck.system.u_high - ck.system.u_low).numpy())


@pytest.mark.slow
def test_float32_as_deployed_certificate_is_checked(tmp_path):
    from certify.run import deployed

    ck = load(CKPT)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    settings = deployed(SETTINGS, cl, ck.pi)
    assert settings.roa.u_error[0] > 0 and settings.roa.core is None
    cert = certify_loop(cl, settings=settings, checkpoint={"path": str(CKPT), "sha256": ck.meta["sha256"]})
    path = tmp_path / "f32.json"
    cert.save(path)
    assert cert.identity["arithmetic"]["pi"] == "float32"
    assert cert.evidence(Name.RHO).value == "verified" and cert.value(Name.LMI_ULTIMATE) > 0
    rep = check.check(path)
    assert rep.status == "valid", rep.text()
    assert "checked  pi in float32 as deployed" in rep.text()


@pytest.mark.slow
def test_gate_check_replays_the_candidate(cert_file, tmp_path, capsys):
    from certify import gate

    args = ["--baseline", str(cert_file), "--candidate", str(cert_file), "--check"]
    assert gate.main(args) == 0
    assert "valid" in capsys.readouterr().out
    bad = copy(cert_file, tmp_path)
    edit_json(bad, lambda d: d["figures"][Name.RHO].update(value=d["figures"][Name.RHO]["value"] * 1.01))
    assert gate.main(["--baseline", str(cert_file), "--candidate", str(bad), "--check"]) == 1
    assert "gate: FAIL (the candidate's proof is invalid)" in capsys.readouterr().out
    assert gate.main(["--baseline", str(cert_file), "--candidate", str(bad)]) == 0  # without --check: larger is fine


@pytest.mark.slow
def test_no_search_code_runs_in_a_check(cert_file, monkeypatch):
    """The search's bound objects and tracer refuse to be built: the check still runs to `valid`."""
    import importlib

    def refuse(*a, **k):
        raise AssertionError("the checker used the search's code")

    mod = importlib.import_module  # (certify.bounds.graph the attribute is a function of certify/__init__)
    for name, cls in (("certify.bounds.intervals", "Interval"), ("certify.bounds.jets", "Jet"), ("certify.bounds.graph", "BoundGraph")):
        monkeypatch.setattr(getattr(mod(name), cls), "__init__", refuse)
    monkeypatch.setattr(mod("certify.search.bab"), "branch_and_bound", refuse)
    assert check.check(cert_file).status == "valid"


@pytest.mark.slow
def test_lqr_certificate_closed_forms_are_rechecked(tmp_path):
    """A quadratic V: rho0, the faces and the decrease proof's smaller box are closed forms, re-checked
    from V's matrix; raising rho0 or rho breaks one of them."""
    import systems
    from train import lqr
    from train.checkpoint import Checkpoint

    s = systems.get("pendulum")
    xi = s.xi(m=3, L=1, b=1)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    Checkpoint(V=V, D=None, pi=pi, system=s, xi=xi, meta={"method": "lqr", "seed": 0}).save(tmp_path / "lqr.pt")
    ck = load(tmp_path / "lqr.pt")
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    cert = certify_loop(cl, settings=SETTINGS, checkpoint={"path": str(tmp_path / "lqr.pt"), "sha256": ck.meta["sha256"]})
    path = tmp_path / "lqr.json"
    cert.save(path)
    rep = check.check(path)
    assert rep.status == "valid", rep.text()
    assert "inside E, closed form): c S - rho0 P positive definite" in rep.text()
    assert rep.text().count("closed form: V > rho on the hyperplane") == 4
    edit_json(path, lambda d: d["figures"][Name.RHO0].update(value=d["figures"][Name.RHO0]["value"] * 1.01))
    rep = check.check(path)
    assert rep.status == "invalid" and "c S - rho0 P is not proven positive definite" in rep.failure


def test_deploy_dtype_float32_needs_continuous_time(tmp_path, capsys):
    from certify import run

    args = ["--ckpt", str(CKPT), "--out", str(tmp_path / "c.json"), "--deploy-dtype", "float32", "--time", "discrete"]
    assert run.main(args) == 2
    assert "continuous time only" in capsys.readouterr().err and not (tmp_path / "c.json").exists()


# ---- the proven core -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def core_file(tmp_path_factory) -> pathlib.Path:
    return certificate(tmp_path_factory.mktemp("core") / "core.json", CORE_SETTINGS)


def test_core_certificate_is_valid(core_file):
    doc = json.loads(core_file.read_text())
    assert "ellipsoid" in doc["details"]["proof"]["claims"]["inner"] and not doc["details"]["proof"]["not_recorded"]
    rep = check.check(core_file)
    assert rep.status == "valid", rep.text()
    assert f"checked  {Name.CORE_C}" in rep.text() and f"checked  {Name.RHO0}" in rep.text()


@pytest.mark.parametrize("tamper", ["box_removed", "c_raised_1pct", "P_altered", "P_swapped", "rule_to_outside"])
def test_tampered_core_is_rejected(core_file, tmp_path, tamper):
    path = copy(core_file, tmp_path)
    if tamper == "box_removed":
        edit_proof(path, lambda a: a.update({f"core.{k}": np.delete(a[f"core.{k}"], 1, axis=0) for k in ("lo", "hi", "rule", "rate")}))
    elif tamper == "c_raised_1pct":  # the figure and the proof's record both
        edit_json(path, raise_core_c)
    elif tamper == "P_altered":  # P scaled down (a larger ellipsoid) in the proof and in details.core
        edit_proof(path, lambda a: a.update({"core.P": a["core.P"] * 0.98}))
        edit_json(path, lambda d: d["details"]["core"].update(P=(np.array(d["details"]["core"]["P"]) * 0.98).tolist()))
    elif tamper == "P_swapped":  # the proof's P only: not the certificate's
        edit_proof(path, lambda a: a.update({"core.P": a["core.P"] * 1.0001}))
    elif tamper == "rule_to_outside":  # a box that meets E_c relabelled 'outside'
        def relabel(a):
            i = int(np.nonzero(a["core.rule"] != check.OUTSIDE)[0][0])
            a["core.rule"][i] = check.OUTSIDE
        edit_proof(path, relabel)
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.failure.startswith(Name.CORE_C), rep.failure


@pytest.mark.slow
def test_planted_core_bug_is_caught(tmp_path, monkeypatch):
    """A core whose rate claims every box (a bug in its matrix rule) certifies a larger ellipsoid; the checker
    rejects it at a box."""
    from certify.search import core

    monkeypatch.setattr(core, "_gamma_continuous", lambda A, P: torch.ones(A.lo.shape[0], dtype=torch.float64))
    path = certificate(tmp_path / "bug.json", CORE_SETTINGS)
    monkeypatch.undo()
    doc = json.loads(path.read_text())
    assert doc["figures"][Name.CORE_C]["evidence"] == "verified"
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.failure.startswith(Name.CORE_C) and "is not closed by its rule 'interval'" in rep.failure
    assert "state x = (" in rep.failure


def test_the_checkers_core_rate_is_below_every_enclosed_jacobians_margin():
    """certify.check.claims.core_rules.interval_rate: gamma_b <= -lambda_max(A^T P + P A) for A sampled in the enclosure."""
    from certify.check.claims import core_rules as check_core

    rng = np.random.default_rng(0)
    n, B = 3, 64
    L = rng.normal(size=(n, n))
    P = L @ L.T + n * np.eye(n)
    A0 = -2 * np.eye(n) + 0.3 * rng.normal(size=(n, n))
    rad = 0.05 * rng.random((B, n, n))
    Alo, Ahi = A0 - rad, A0 + rad
    rate = check_core.interval_rate(Alo, Ahi, P)
    assert (rate > 0).all()
    for _ in range(50):
        A = Alo + (Ahi - Alo) * rng.random((B, n, n))
        N = np.swapaxes(A, -1, -2) @ P + P @ A
        assert (rate <= -np.linalg.eigvalsh(N)[:, -1]).all()
    assert not (check_core.interval_rate(Alo + 5.0, Ahi + 5.0, P) > 0).any()  # an unstable centre: nothing proven


def test_the_checkers_taylor_rate_is_below_the_margin_at_the_states_of_box_and_ellipsoid():
    """certify.check.claims.core_rules.taylor_rate for f(x) = A0 x + q(x, x)/2 (Df(x) = A0 + q . x, Hessian q): gamma_b <=
    -lambda_max(Df(x)^T P + P Df(x)) at sampled x in the box and E_c."""
    from certify.check.claims import core_rules as check_core

    rng = np.random.default_rng(1)
    n = 2
    P = np.array([[2.0, 0.3], [0.3, 1.0]])
    c = 1.0
    A0 = np.array([[-1.0, 0.8], [-0.6, -1.5]])
    q = 0.4 * rng.normal(size=(n, n, n))
    q = 0.5 * (q + np.swapaxes(q, -1, -2))  # q[i, j, k] = d^2 f_i / dx_j dx_k
    g = np.linspace(-0.6, 0.6, 4)
    lo = np.array([[a, b] for a in g[:-1] for b in g[:-1]])
    hi = lo + (g[1] - g[0])
    p = np.clip(0.5 * (lo + hi), lo, hi)
    assert (np.einsum("bi,ij,bj->b", p, P, p) <= c).all()
    Jp = A0 + np.einsum("ijk,bk->bij", q, p)
    H = np.broadcast_to(q, (lo.shape[0], n, n, n))
    rate = check_core.taylor_rate(Jp - 1e-12, Jp + 1e-12, H, H, p, lo, hi, P, c, check_core.ellipsoid_factor(P))
    assert (rate > 0).all()
    for _ in range(200):
        x = lo + (hi - lo) * rng.random(lo.shape)
        inside = np.einsum("bi,ij,bj->b", x, P, x) <= c
        J = A0 + np.einsum("ijk,bk->bij", q, x)
        margin = -np.linalg.eigvalsh(np.swapaxes(J, -1, -2) @ P + P @ J)[:, -1]
        assert (rate[inside] <= margin[inside]).all()


# ---- bisection trees in any dimension -------------------------------------------------------------------
def test_tree_leaves_tile_the_root_and_malformed_trees_are_refused():
    B = check.LEAF_BASE
    root = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 4.0]])
    codes = np.array([2, 0, B + 0, B + 1, 1, B + 2, B + 1], dtype=np.uint8)  # x_2 split, then x_0 left, leaves, x_1 ...
    leaves = list(check.tree_leaves(root, codes))
    lo = np.concatenate([a for a, _, _ in leaves])
    hi = np.concatenate([b for _, b, _ in leaves])
    assert lo.shape == (4, 3) and check.tiling_error(lo, hi, root[0], root[1]) is None
    assert sorted(np.concatenate([r for _, _, r in leaves]).tolist()) == [0, 1, 1, 2]
    for bad, why in ((codes[:-1], "end inside"), (np.append(codes, B), "after the tree"), (np.array([5], dtype=np.uint8), "split along")):
        with pytest.raises(ValueError, match=why):
            list(check.tree_leaves(root, bad))


class _Shell:
    """A toy claim in n dimensions: g = max(0.05 - |x|^2, |x|^2 - 1.5) < 0 on {0.1 <= |x|^2 <= 1} in [-1, 1]^n (splits, all three rules)."""

    def __init__(self, n: int):
        self.domain = Interval(-torch.ones(n, dtype=torch.float64), torch.ones(n, dtype=torch.float64))

    def bounds(self, box: Interval, method: str = "mean_value"):
        level = (box * box).sum(-1)
        return level, (0.05 - level).maximum(level - 1.5)

    def evaluate(self, x: torch.Tensor, create_graph: bool = False):
        level = (x * x).sum(-1)
        return level, torch.maximum(0.05 - level, level - 1.5)


@pytest.mark.parametrize("n", [3, 4])
def test_branch_and_bound_records_its_tree_in_n_dimensions(n):
    """The recorded tree decodes (by the checker's own code) to leaves that tile the domain (the independent
    sweep agrees) and carry the rules the search closed them with."""
    from certify.search.bab import branch_and_bound

    r = branch_and_bound(_Shell(n), 1.0, 0.1, BaBSettings(time_limit=1e9, n_samples=64, attack_steps=0, batch_size=256),
                         record="tree")
    assert r.status == "verified" and r.proven is None
    lo_r, hi_r, codes = r.tree
    leaves = list(check.tree_leaves(np.stack([lo_r.numpy(), hi_r.numpy()]), codes))
    lo = np.concatenate([a for a, _, _ in leaves])
    hi = np.concatenate([b for _, b, _ in leaves])
    rule = np.concatenate([c for _, _, c in leaves])
    assert check.tiling_error(lo, hi, -np.ones(n), np.ones(n)) is None
    assert lo.shape[0] == (codes >= check.LEAF_BASE).sum() and codes.size == 2 * lo.shape[0] - 1
    assert set(rule.tolist()) == {check.ABOVE, check.BELOW, check.PROVEN}
    level = Interval(torch.as_tensor(lo), torch.as_tensor(hi))
    level = (level * level).sum(-1)
    assert bool((level.lo[torch.as_tensor(rule == check.ABOVE)] > 1.0).all())
    assert bool((level.hi[torch.as_tensor(rule == check.BELOW)] < 0.1).all())
    assert codes.nbytes <= 2 * lo.shape[0]  # one byte per node, whatever n


# ---- discrete time: the decrease with x+ in the box, the discrete core and LMI ------------------------------


@pytest.fixture(scope="module")
def discrete_file(tmp_path_factory) -> pathlib.Path:
    return certificate(tmp_path_factory.mktemp("discrete") / "d.json", DISCRETE_SETTINGS, "discrete")


def test_discrete_certificate_is_valid(discrete_file):
    doc = json.loads(discrete_file.read_text())
    assert doc["identity"]["time"] == "discrete" and not doc["details"]["proof"]["not_recorded"]
    assert {"core", "decrease", "inner", "lmi"} <= set(doc["details"]["proof"]["claims"])
    rep = check.check(discrete_file)
    assert rep.status == "valid", rep.text()
    for claim in (Name.LMI_C, Name.CORE_C, Name.RHO0):
        assert f"checked  {claim}" in rep.text()
    assert any(line.startswith(f"checked  {Name.RHO} = ") and "V decreases on" in line for line in rep.lines)
    assert "face x_" not in rep.text()  # (discrete time: no face condition; x+ in the box is part of the decrease)


@pytest.mark.parametrize("tamper", ["rho_up_1pct", "leaf_removed", "rule_changed", "core_c_raised_1pct", "core_box_removed",
                                    "lmi_c_raised"])
def test_tampered_discrete_certificate_is_rejected(discrete_file, tmp_path, tamper):
    path = copy(discrete_file, tmp_path)
    if tamper == "rho_up_1pct":
        edit_json(path, lambda d: d["figures"][Name.RHO].update(value=d["figures"][Name.RHO]["value"] * 1.01))
    elif tamper == "leaf_removed":
        edit_proof(path, lambda a: a.update({"decrease.tree": np.delete(a["decrease.tree"], -1)}))
    elif tamper == "rule_changed":
        def relabel(a):
            i = int(np.nonzero(a["decrease.tree"] == check.LEAF_BASE + check.PROVEN)[0][-1])
            a["decrease.tree"][i] = check.LEAF_BASE + check.BELOW
        edit_proof(path, relabel)
    elif tamper == "core_c_raised_1pct":
        edit_json(path, raise_core_c)
    elif tamper == "core_box_removed":
        edit_proof(path, lambda a: a.update({f"core.{k}": np.delete(a[f"core.{k}"], 0, axis=0) for k in ("lo", "hi", "rule", "rate")}))
    elif tamper == "lmi_c_raised":
        edit_json(path, lambda d: d["figures"][Name.LMI_C].update(value=d["figures"][Name.LMI_C]["value"] * 4))
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()


def test_planted_discrete_core_bug_is_caught(tmp_path, monkeypatch):
    """A discrete core whose matrix rule claims every box certifies a larger ellipsoid; the checker's own
    discrete rule (check_core.discrete_rate) rejects a box."""
    from certify.search import core

    monkeypatch.setattr(core, "_gamma_discrete", lambda A, P, dt: torch.ones(A.lo.shape[0], dtype=torch.float64))
    path = certificate(tmp_path / "bug.json", CORE_SETTINGS, "discrete")
    monkeypatch.undo()
    assert json.loads(path.read_text())["figures"][Name.CORE_C]["evidence"] == "verified"
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.failure.startswith(Name.CORE_C) and "is not closed by its rule 'interval'" in rep.failure


def test_the_checkers_discrete_rate_is_below_every_enclosed_jacobians_margin():
    """certify.check.claims.core_rules.discrete_rate: gamma_b <= -lambda_max(A_d^T P A_d - P), A_d = I + dt A, A sampled in the enclosure."""
    from certify.check.claims import core_rules as check_core

    rng = np.random.default_rng(2)
    n, B, dt = 3, 64, 0.05
    L = rng.normal(size=(n, n))
    P = L @ L.T + n * np.eye(n)
    A0 = -2 * np.eye(n) + 0.3 * rng.normal(size=(n, n))
    rad = 0.05 * rng.random((B, n, n))
    rate = check_core.discrete_rate(A0 - rad, A0 + rad, P, dt)
    assert (rate > 0).all()
    for _ in range(50):
        A = A0 - rad + 2 * rad * rng.random((B, n, n))
        Ad = np.eye(n) + dt * A
        N = np.swapaxes(Ad, -1, -2) @ P @ Ad - P
        assert (rate <= -np.linalg.eigvalsh(N)[:, -1]).all()
    assert not (check_core.discrete_rate(A0 + 5.0 - rad, A0 + 5.0 + rad, P, dt) > 0).any()


# ---- Proposition 2's verified bounds ------------------------------------------------------------------------

@pytest.fixture(scope="module")
def margins_file(tmp_path_factory) -> pathlib.Path:
    return certificate(tmp_path_factory.mktemp("margins") / "m.json", MARGIN_SETTINGS)


@pytest.mark.slow
def test_margins_certificate_is_valid(margins_file):
    rep = check.check(margins_file)
    assert rep.status == "valid", rep.text()
    for q in ("eta0", "c_delta", "L_V", "eps_delta"):
        assert f"checked  {Name.margin(q, 'verified')}" in rep.text(), rep.text()
    assert f"checked  {Name.C_DELTA_COARSE}" in rep.text()


@pytest.mark.slow
@pytest.mark.parametrize("tamper", ["eta0_up_1pct", "c_delta_down_1pct", "leaf_removed", "rule_to_ball", "root_shrunk"])
def test_tampered_margins_are_rejected(margins_file, tmp_path, tamper):
    path = copy(margins_file, tmp_path)
    figs = lambda q: Name.margin(q, "verified")  # noqa: E731
    # a verified figure moved 1% past its sampled value: a state of the box contradicts it, so no sound
    # check, however fine it bisects, can accept it (1% past the verified figure alone may still be true)
    sampled = lambda d, q: d["figures"][Name.margin(q, "sampled")]["value"]  # noqa: E731
    if tamper == "eta0_up_1pct":  # eta0 < 0 here: raised past its sampled value by 1% of its size
        edit_json(path, lambda d: d["figures"][figs("eta0")].update(value=sampled(d, "eta0") + 0.01 * abs(sampled(d, "eta0"))))
    elif tamper == "c_delta_down_1pct":
        edit_json(path, lambda d: d["figures"][figs("c_delta")].update(value=sampled(d, "c_delta") * 0.99))
    elif tamper == "leaf_removed":
        edit_proof(path, lambda a: a.update({"margins.L_V.tree": np.delete(a["margins.L_V.tree"], -1)}))
    elif tamper == "rule_to_ball":  # a bounded leaf outside the ball relabelled 'inside the ball'
        def relabel(a):
            i = int(np.nonzero(a["margins.eps_delta.tree"] == check.LEAF_BASE + check.BOUNDED)[0][0])
            a["margins.eps_delta.tree"][i] = check.LEAF_BASE + check.BALL
        edit_proof(path, relabel)
    elif tamper == "root_shrunk":
        edit_proof(path, lambda a: a["margins.c_delta.root"].__setitem__((1, 0), a["margins.c_delta.root"][1, 0] * 0.9))
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.failure.startswith("margins."), rep.failure


@pytest.mark.slow
def test_planted_margin_bug_is_caught(tmp_path, monkeypatch):
    """A search whose box bounds of |grad V| are half the true ones claims a smaller L_V; the checker rejects it."""
    from certify.search import margins

    honest = margins._box_uppers

    def buggy(terms, X, method, names):
        out = honest(terms, X, method, names)
        return {q: (0.5 * v if q == "L_V" else v) for q, v in out.items()}

    monkeypatch.setattr(margins, "_box_uppers", buggy)
    path = certificate(tmp_path / "bug.json", MARGIN_SETTINGS)
    monkeypatch.undo()
    assert json.loads(path.read_text())["figures"][Name.margin("L_V", "verified")]["evidence"] == "verified"
    rep = check.check(path)
    assert rep.status == "invalid" and rep.failure.startswith(Name.margin("L_V", "verified")), rep.text()
    assert "is not closed by its rule 'bounded'" in rep.failure


# ---- a core clipped to the box: its face proofs ---------------------------------------------------------
@pytest.fixture(scope="module")
def clipped_file(tmp_path_factory) -> pathlib.Path:
    """Pendulum LQR on a box thin in theta_dot (|theta_dot| <= 0.3): the core in V's own S reaches past the
    box and is clipped to it (the LMI is made to give up, so that the core is searched in S with its faces)."""
    import systems
    from certify.search.lmi import LMISettings
    from train import lqr
    from train.checkpoint import Checkpoint

    tmp = tmp_path_factory.mktemp("clipped")
    s = systems.get("pendulum")
    xi = s.xi(m=1, L=1, b=1)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    Checkpoint(V=V, D=None, pi=pi, system=s, xi=xi, meta={"method": "lqr", "seed": 0}).save(tmp / "lqr.pt")
    ck = load(tmp / "lqr.pt")
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi, box=([-3.14159, -0.3], [3.14159, 0.3]))
    settings = dataclasses.replace(CORE_SETTINGS, roa=dataclasses.replace(CORE_SETTINGS.roa, lmi=LMISettings(max_halvings=0)))
    cert = certify_loop(cl, settings=settings, checkpoint={"path": str(tmp / "lqr.pt"), "sha256": ck.meta["sha256"]})
    cert.save(tmp / "clipped.json")
    return tmp / "clipped.json"


def test_clipped_core_is_checked_with_its_faces(clipped_file):
    doc = json.loads(clipped_file.read_text())
    assert doc["details"]["core"]["clipped"] and doc["details"]["proof"]["claims"]["core"]["faces"]["faces"]
    rep = check.check(clipped_file)
    assert rep.status == "valid", rep.text()
    assert "the flow enters K = E_c in the box on its faces" in rep.text() and f"checked  {Name.RHO0}" in rep.text()


@pytest.mark.parametrize("tamper", ["face_leaf_removed", "face_rule_changed", "rho_f_lowered", "faces_dropped", "c_raised_1pct"])
def test_tampered_clipped_core_is_rejected(clipped_file, tmp_path, tamper):
    path = copy(clipped_file, tmp_path)
    if tamper == "face_leaf_removed":
        edit_proof(path, lambda a: a.update({"core.face0.tree": np.delete(a["core.face0.tree"], -1)}))
    elif tamper == "face_rule_changed":
        def relabel(a):
            i = int(np.nonzero(a["core.face0.tree"] >= check.LEAF_BASE)[0][0])
            a["core.face0.tree"][i] = check.LEAF_BASE + check.ABOVE
        edit_proof(path, relabel)
    elif tamper == "rho_f_lowered":  # E_c is no longer inside {V <= rho_f}
        edit_json(path, lambda d: d["details"]["proof"]["claims"]["core"]["faces"].update(
            rho_f=d["details"]["proof"]["claims"]["core"]["faces"]["rho_f"] * 0.99))
    elif tamper == "faces_dropped":
        edit_json(path, lambda d: d["details"]["proof"]["claims"]["core"]["faces"].update(faces=[]))
    elif tamper == "c_raised_1pct":
        edit_json(path, raise_core_c)
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
    assert rep.failure.startswith(Name.CORE_C), rep.failure


# ---- nothing is skipped silently --------------------------------------------------------------------------
@pytest.mark.slow
def test_an_unknown_claim_or_verified_figure_makes_it_incomplete(cert_file, tmp_path):
    path = copy(cert_file, tmp_path)
    edit_json(path, lambda d: d["details"]["proof"]["claims"].update(shell={"rho": 1.0}))
    rep = check.check(path)
    assert rep.status == "incomplete" and "shell: a claim of the proof file this checker has no rule for" in rep.text()
    path = copy(cert_file, tmp_path)
    edit_json(path, lambda d: d["figures"].update({"roa.shell_rho": dict(d["figures"][Name.RHO])}))
    rep = check.check(path)
    assert rep.status == "incomplete" and "roa.shell_rho: a verified figure this checker has no rule for" in rep.text()


def test_a_leaf_the_checker_bounds_too_widely_passes_through_its_parts():
    """A Proposition-2 leaf whose bound, in the checker's wider arithmetic, lies above the figure is
    bisected (check.by_parts): it passes when all its parts pass, and never when some part fails."""
    from certify.kernels.arith import Iv

    X = Iv(np.array([[0.0, 0.0]]), np.array([[1.0, 1.0]]))
    assert check.by_parts(lambda Y: (Y.hi - Y.lo).max(-1) <= 0.25, X, 4).all()
    assert not check.by_parts(lambda Y: (Y.hi - Y.lo).max(-1) <= 0.25, X, 2).any()  # too shallow to get there
    assert not check.by_parts(lambda Y: Y.lo[:, 0] > 0.1, X, 6).any()  # the part at x_0 = 0 never passes
