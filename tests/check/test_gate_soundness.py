"""certify.gate --check relies only on what the check re-derived: forged figures do not pass.

An adversarial review found the gate passing (a) a candidate whose roa.volume_fraction was raised in
the JSON and (b) one carrying margin figures pasted from another certificate. The gate now re-samples
the guarded sampled figure itself (the candidate's V, the re-derived rho, a fixed seed) and fails on
any verified figure the check did not re-derive. One small certificate (tests/helpers/certificates.py's
settings) backs every test.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
import torch

from adaptcert.plumbing import UsageError
from certify import gate
from certify.certificate.document import Evidence, Name, load_certificate
from certify.search.roa import clopper_pearson
from tests.helpers import ROOT
from tests.helpers.certificates import certificate, copy, edit_json

#: another certificate (the CI baseline: the same system and box, margins enabled) to paste figures from
OTHER = ROOT / "configs" / "ci" / "baseline.json"


@pytest.fixture(scope="module")
def cert_file(tmp_path_factory) -> pathlib.Path:
    return certificate(tmp_path_factory.mktemp("gate") / "cert.json")


def run_gate(capsys, *argv: str) -> tuple[int, str]:
    code = gate.main(list(argv))
    return code, capsys.readouterr().out


def fail_line(out: str) -> str:
    lines = [ln for ln in out.splitlines() if ln.startswith("gate: ")]
    assert lines, out
    return lines[-1]


def test_honest_candidate_passes_against_its_own_baseline(cert_file, capsys):
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(cert_file), "--check")
    assert code == 0, out
    assert fail_line(out) == "gate: pass"
    assert f"note: {Name.VOLUME}: re-sampled by the gate: " in out and "(seed 0)" in out
    assert "the baseline re-sampled at the same states" in out
    assert "not re-derived by the check" not in out


@pytest.mark.parametrize("raised", [0.95, "one_ci_up"])
def test_raised_volume_fraction_fails(cert_file, tmp_path, capsys, raised):
    """The reviewer's forgery (0.51 -> 0.95, its interval rewritten to match), and a subtler one: the
    stated value moved just past its own Clopper-Pearson interval."""
    path = copy(cert_file, tmp_path)
    f = json.loads(cert_file.read_text())["figures"][Name.VOLUME]
    n, beta = f["n"], f["beta"]
    value = raised if isinstance(raised, float) else round(min(1.0, f["ci"][1] + 0.05) * n) / n
    forged = clopper_pearson(round(value * n), n, beta)
    edit_json(path, lambda d: d["figures"][Name.VOLUME].update(value=forged.value, ci=[forged.low, forged.high]))
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(path), "--check")
    assert code == 1, out
    assert fail_line(out) == f"gate: FAIL (1 regression(s): {Name.VOLUME})"
    assert "is outside the re-sampled interval" in out and "(a forged figure)" in out
    # without --check the gate compares the figures as stated, and says so
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(path))
    assert code == 0 and "compared as stated (no --check)" in out, out


def _paste_margins(path: pathlib.Path) -> list[str]:
    """The margin figures (margins.*) of another certificate pasted into ``path``; their names."""
    other = json.loads(OTHER.read_text())["figures"]
    margins = {k: v for k, v in other.items() if k.startswith("margins.")}
    assert any(f["evidence"] == "verified" for f in margins.values())
    edit_json(path, lambda d: d["figures"].update(margins))
    return [k for k, f in margins.items() if f["evidence"] == "verified"]


@pytest.mark.parametrize("baseline_has_them", [True, False])
def test_pasted_margin_figures_fail(cert_file, tmp_path, capsys, baseline_has_them):
    """Whether the baseline holds the margin figures (their evidence is compared) or not, and whether
    the check calls the certificate incomplete or not: the gate does not pass it."""
    path = copy(cert_file, tmp_path)
    names = _paste_margins(path)
    base = cert_file
    if baseline_has_them:
        base = tmp_path / "base.json"
        base.write_text(cert_file.read_text())
        _paste_margins(base)
    code, out = run_gate(capsys, "--baseline", str(base), "--candidate", str(path), "--check")
    assert code == 1, out
    last = fail_line(out)
    assert "gate: pass" not in out
    if last == "gate: FAIL (the candidate's proof is incomplete)":  # the checker itself refuses them
        assert all(n in out for n in names), out
    else:
        assert last.startswith("gate: FAIL (") and all(n in last for n in names), last
        assert all(f"{n}  " in out for n in names) and "not re-derived by the check" in out


@pytest.mark.slow
def test_the_same_checkpoint_sampled_with_another_seed_passes(cert_file, tmp_path, capsys):
    """The gate's own seed changed, and a candidate whose fraction was sampled with another seed (an
    honest restatement: the same V, rho and box): both pass."""
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(cert_file), "--check",
                         "--sample-seed", "7")
    assert code == 0 and fail_line(out) == "gate: pass" and "(seed 7)" in out, out
    from certify.api import closed_loop
    from certify.bounds.intervals import Interval
    from certify.search.roa import volume_fraction
    from train.checkpoint import load

    cert = load_certificate(cert_file)
    ck = load(cert.identity["checkpoint"]["path"])
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in cert.identity["box"])
    f = cert.figure(Name.VOLUME)
    fr = volume_fraction(cl, cert.value(Name.RHO), Interval(lo, hi), f.n, f.beta, torch.Generator().manual_seed(12345))
    path = copy(cert_file, tmp_path)
    edit_json(path, lambda d: d["figures"][Name.VOLUME].update(value=fr.value, ci=[fr.low, fr.high]))
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(path), "--check")
    assert code == 0 and fail_line(out) == "gate: pass", out
    assert f"stated {fr.value:.6g} (n = {f.n}" in out


@pytest.fixture
def report_says(monkeypatch, cert_file):
    """certify.check.check replaced by the real one whose report is then made ``valid`` with the given
    ``rederived`` (a function of the certificate's verified figures): the gate's side alone."""
    from certify import check

    real = check.check

    def install(edit):
        def fake(*a, **k):
            rep = real(*a, **k)
            cert = load_certificate(a[0])
            verified = {n: f.value for n, f in cert.figures.items() if f.evidence is Evidence.VERIFIED}
            rep.status, rep.failure, rep.rederived = "valid", None, edit(verified)
            return rep

        monkeypatch.setattr(check, "check", fake)

    return install


@pytest.mark.slow
@pytest.mark.parametrize("case", ["rho_missing", "rho_lower", "other_missing"])
def test_a_verified_figure_the_check_did_not_rederive_fails(cert_file, capsys, report_says, case):
    if case == "rho_missing":
        report_says(lambda v: {k: x for k, x in v.items() if k != Name.RHO})
        name, why = Name.RHO, "not re-derived by the check"
    elif case == "rho_lower":
        report_says(lambda v: {**v, Name.RHO: 0.9 * v[Name.RHO]})
        name, why = Name.RHO, "the check re-derived"
    else:
        report_says(lambda v: {k: x for k, x in v.items() if k != Name.RHO0})
        name, why = Name.RHO0, "not re-derived by the check"
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(cert_file), "--check")
    assert code == 1, out
    last = fail_line(out)
    assert last.startswith("gate: FAIL (") and name in last and why in out, out
    if case == "rho_missing":  # no re-derived rho: the fraction is not re-sampled either
        assert Name.VOLUME in last and "the check re-derived no rho" in out


def test_a_candidate_whose_V_cannot_be_rebuilt_leaves_the_fraction_unguarded(cert_file, capsys, monkeypatch, report_says):
    report_says(lambda v: dict(v))

    def refuse(*a, **k):
        raise UsageError("checkpoint not found: nowhere.pt (give --ckpt)")

    monkeypatch.setattr(gate, "level_sampler", refuse)
    code, out = run_gate(capsys, "--baseline", str(cert_file), "--candidate", str(cert_file), "--check")
    assert code == 0 and fail_line(out) == "gate: pass", out
    assert f"note: {Name.VOLUME} is not guarded: the candidate's V cannot be re-sampled (checkpoint not found" in out


def test_the_sampler_evaluates_the_certificates_own_V(cert_file, tmp_path):
    """A certificate of the quadratic V = x^T P x (identity.lyapunov) is re-sampled with that V, not the
    checkpoint's network; the network's V otherwise."""
    from certify.search.lyapunov import record_of
    from train.checkpoint import load

    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    path = copy(cert_file, tmp_path)
    edit_json(path, lambda d: d["identity"].update(lyapunov=record_of(P, "continuous")))
    x = np.random.default_rng(0).normal(size=(50, 2))
    quad = gate.level_sampler(load_certificate(path), path, None)(x)
    assert np.allclose(quad, np.einsum("bi,ij,bj->b", x, P, x), rtol=1e-12)
    net = gate.level_sampler(load_certificate(cert_file), cert_file, None)(x)
    ck = load(load_certificate(cert_file).identity["checkpoint"]["path"])
    with torch.no_grad():
        ref = ck.V.double()(torch.as_tensor(x)).reshape(-1).numpy()
    assert np.allclose(net, ref, rtol=1e-9, atol=1e-12)


def test_the_sampler_refuses_a_checkpoint_that_is_not_the_certified_one(cert_file, tmp_path):
    ck = tmp_path / "other.pt"
    data = torch.load(load_certificate(cert_file).identity["checkpoint"]["path"], weights_only=True)
    data["nets"]["V"]["state"] = {k: v + 1e-3 if v.is_floating_point() else v for k, v in data["nets"]["V"]["state"].items()}
    torch.save(data, ck)
    with pytest.raises(UsageError, match="not the certified one"):
        gate.level_sampler(load_certificate(cert_file), cert_file, str(ck))
