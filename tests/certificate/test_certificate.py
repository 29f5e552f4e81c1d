"""Certificates: evidence per figure, identity, re-checkable witnesses, JSON round trip, strict loader."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from torch import nn

import systems
from certify.bounds.closedloop import ClosedLoop
from certify import (Certificate, CertificateError, CertifySettings, Decrease, certify, load_certificate)
from certify.certificate.document import EVIDENCE, SCHEMA_VERSION
from tests.helpers import DATA, ROOT
from tests.helpers.certificates import BOX, SMALL, U_BOUNDS
from train import lqr

D64 = torch.float64


class MyV(nn.Module):
    """A bring-your-own Lyapunov candidate: x^T P x + 0.002 sum tanh(x)^2 (not a project class)."""

    def __init__(self, P):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(P, dtype=torch.float32))

    def forward(self, x):
        t = torch.tanh(x)
        return ((x @ self.P) * x).sum(-1) + 0.002 * (t * t).sum(-1)


@pytest.fixture(scope="module")
def case():
    s = systems.get("pendulum")
    xi = s.xi(m=3, L=1, b=1)
    K, S = lqr.design(s, xi)
    pi = nn.Sequential(nn.Linear(2, 1, bias=False))
    with torch.no_grad():
        pi[0].weight.copy_(-torch.as_tensor(K, dtype=torch.float32))
    V = MyV(S)
    torch.set_num_threads(1)
    cert = certify(V, pi, s, {"m": 3, "L": 1, "b": 1}, box=BOX, u_bounds=U_BOUNDS, settings=SMALL,
                   checkpoint={"path": "byo", "sha256": None})
    return s, xi, V, pi, cert


@pytest.mark.slow
def test_every_figure_has_evidence_and_sampled_ones_their_n(case):
    *_, cert = case
    assert cert.figures
    for name, f in cert.figures.items():
        assert f["evidence"] in EVIDENCE and f.get("method"), name
        if f["evidence"] == "sampled":
            assert f["n"] > 0 and f["scenario_bound"] == pytest.approx(math.log(1 / f["beta"]) / f["n"]), name
        if f["evidence"] == "falsified" and name != "margins.verdict":
            assert f.get("state") is not None, name
    v = cert.figures["roa.volume_fraction"]
    assert v["evidence"] == "sampled" and v["ci"][0] <= v["value"] <= v["ci"][1]


@pytest.mark.slow
def test_verified_rho_rests_on_all_three_proofs(case):
    s, xi, V, pi, cert = case
    rho = cert.figures["roa.rho"]
    assert rho["evidence"] == "verified"
    d = cert.document["details"]
    assert d["lmi"]["status"] == "verified"
    assert d["roa"]["inner"]["status"] == "verified" and d["roa"]["inner"]["undecided_fraction"] == 0.0
    assert d["roa"]["decrease"]["status"] == "verified" and d["roa"]["decrease"]["undecided_fraction"] == 0.0
    assert d["roa"]["boundary"]["status"] == "verified"
    assert d["roa"]["decrease"]["rho"] == rho["value"]
    assert cert.figures["roa.rho0"]["value"] < rho["value"] <= cert.figures["roa.rho_upper"]["value"]


@pytest.mark.slow
def test_identity_holds_the_overrides(case):
    s, xi, *_, cert = case
    ident = cert.identity
    assert ident["system"] == "pendulum" and ident["xi"] == {"m": 3.0, "L": 1.0, "b": 1.0}
    assert ident["box"] == [BOX[0], BOX[1]] and ident["u_bounds"] == [U_BOUNDS[0], U_BOUNDS[1]]
    assert ident["time"] == "continuous" and ident["dt"] == s.dt
    assert ident["checkpoint"] == {"path": "byo", "sha256": None}
    assert ident["code_version"] and ident["wall_time"] > 0 and ident["created"]
    assert ident["settings"]["roa"]["seed"] == 0 and ident["settings"]["margins"]["n_samples"] == 512


@pytest.mark.slow
def test_counterexamples_recheck(case):
    s, xi, V, pi, cert = case
    s40 = systems.get("pendulum")
    import dataclasses

    s40 = dataclasses.replace(s40, u_low=torch.tensor([-40.0], dtype=D64), u_high=torch.tensor([40.0], dtype=D64))
    prop = Decrease(ClosedLoop(s40, V, pi, xi), domain=(torch.tensor(BOX[0], dtype=D64), torch.tensor(BOX[1], dtype=D64)))
    assert cert.counterexamples
    for w in cert.counterexamples:
        x = torch.tensor(w["x"], dtype=D64)
        assert x.shape == (2,)
        if w["claim"].startswith("V decreases"):
            v, g = prop.evaluate(x.unsqueeze(0))
            assert float(g[0]) > 0 and float(v[0]) == pytest.approx(w["V"], rel=1e-12)
        elif "inside the box" in w["claim"]:
            assert float(V.to(D64)(x)) == pytest.approx(w["V"], rel=1e-12)
            assert bool(((x == prop.domain.lo) | (x == prop.domain.hi)).any())


@pytest.mark.slow
def test_states_in_the_verified_roa_converge(case):
    import dataclasses

    from certify.search.roa import converges

    s, xi, V, pi, cert = case
    s40 = dataclasses.replace(s, u_low=torch.tensor([-40.0], dtype=D64), u_high=torch.tensor([40.0], dtype=D64))
    lo, hi = torch.tensor(BOX[0], dtype=D64), torch.tensor(BOX[1], dtype=D64)
    x = lo + (hi - lo) * torch.rand(20000, 2, generator=torch.Generator().manual_seed(5), dtype=D64)
    with torch.no_grad():
        x0 = x[V.to(D64)(x) <= cert.value("roa.rho")][:64]
    assert x0.shape[0] == 64
    ok = converges(ClosedLoop(s40, None, pi, xi), x0, horizon=800, radius=0.05, domain=cert_box(lo, hi))
    assert bool(ok.all())


def cert_box(lo, hi):
    from certify.bounds.intervals import as_box

    return as_box(lo, hi)


@pytest.mark.slow
def test_json_round_trip(case, tmp_path):
    *_, cert = case
    p = tmp_path / "cert.json"
    cert.save(p)
    back = load_certificate(p)
    assert back.document == json.loads(cert.to_json())
    assert back.to_json() == cert.to_json()
    assert back.value("roa.rho") == cert.value("roa.rho") and back.evidence("roa.rho") == "verified"


def _write(tmp_path, doc, name="c.json"):
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


@pytest.mark.slow
def test_loader_refuses_bad_files(case, tmp_path):
    *_, cert = case
    good = json.loads(cert.to_json())
    newer = dict(good, schema_version=SCHEMA_VERSION + 1)
    with pytest.raises(CertificateError, match="newer"):
        load_certificate(_write(tmp_path, newer))
    with pytest.raises(CertificateError, match="not valid JSON"):
        load_certificate(_write(tmp_path, '{"kind": "adaptcert-certificate", '))
    with pytest.raises(CertificateError, match="not an adaptcert certificate"):
        load_certificate(_write(tmp_path, {"kind": "something-else"}))
    with pytest.raises(CertificateError, match="not found"):
        load_certificate(tmp_path / "missing.json")
    bad_ev = json.loads(cert.to_json())
    bad_ev["figures"]["roa.rho"]["evidence"] = "proven-ish"
    with pytest.raises(CertificateError, match="roa.rho"):
        load_certificate(_write(tmp_path, bad_ev))
    no_n = json.loads(cert.to_json())
    del no_n["figures"]["roa.volume_fraction"]["n"]
    with pytest.raises(CertificateError, match="sample count"):
        load_certificate(_write(tmp_path, no_n))
    with pytest.raises(CertificateError, match="schema_version"):
        load_certificate(_write(tmp_path, dict(good, schema_version="1")))
    with pytest.raises(CertificateError, match="figures"):
        load_certificate(_write(tmp_path, {k: v for k, v in good.items() if k != "figures"}))


def test_unstable_loop_never_certified():
    s = systems.get("pendulum")
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)
    with torch.no_grad():
        pi.K.mul_(-1.0)
    cert = certify(V, pi, "pendulum", xi, settings=CertifySettings(roa=SMALL.roa, margins=None))
    assert cert.evidence("roa.rho") != "verified" and cert.value("roa.rho") is None
    # the instability is proven (certify.search.instability), not left undecided: an equilibrium x* within
    # the stored box and a Lyapunov inequality over its Jacobian enclosure
    assert cert.evidence("lmi.ellipsoid_c") == "falsified" and cert.evidence("roa.rho") == "falsified"
    inst = cert.details["instability"]
    assert inst["proven"] and inst["rate"] > 0 and inst["distance"] < 1e-6
    x = torch.tensor([cert.figure("lmi.ellipsoid_c").state], dtype=D64)
    A = torch.autograd.functional.jacobian(lambda z: s.f(z, pi(z.float()).double(), xi)[0], x)[:, 0, :]
    assert float(torch.linalg.eigvals(A).real.max()) >= inst["rate"]  # the proven bound holds for the true loop
    assert cert.value("roa.volume_fraction") == 0.0 and cert.evidence("roa.volume_fraction") != "sampled"
    assert "not stable" in cert.document["details"]["lmi"]["reason"]
    assert cert.figures["roa.empirical_fraction"]["value"] < 0.1
    assert isinstance(Certificate.from_document(json.loads(cert.to_json())).figures, dict)


def test_bad_arguments_are_refused():
    s = systems.get("pendulum")
    pi, V = lqr.controller(s)
    with pytest.raises(ValueError, match="unknown parameter"):
        certify(V, pi, s, {"mass": 2.0})
    with pytest.raises(ValueError, match="positive"):
        certify(V, pi, s, [-1.0, 1.0, 0.5])
    with pytest.raises(ValueError, match="time"):
        certify(V, pi, s, s.params.nominal, time="hybrid")
    with pytest.raises(ValueError, match="box"):
        certify(V, pi, s, s.params.nominal, box=([1.0, -1.0], [-1.0, 1.0]))
    assert np.isfinite(s.dt)


# ---- the typed certificate, schema 2 and the migration of schema 1 ----------------------------
def test_evidence_enum_and_names():
    from certify.certificate.document import RANK, Evidence, Name

    assert [e.value for e in Evidence] == list(EVIDENCE) == ["verified", "sampled", "undecided", "falsified"]
    assert [e.rank for e in Evidence] == [3, 2, 1, 0] and RANK["sampled"] == Evidence.SAMPLED.rank
    assert Evidence("verified") is Evidence.VERIFIED and Evidence.VERIFIED == "verified"
    assert Name.margin("c_delta", "verified") == "margins.c_delta.verified"
    with pytest.raises(KeyError):
        Name.margin("c_delta", "guessed")
    assert set(Name.GUARDED) == {Name.RHO, Name.VOLUME}


def test_figure_round_trip_keeps_every_key():
    from certify.certificate.document import Evidence, Figure

    d = {"value": 0.25, "evidence": "sampled", "method": "m", "n": 400, "beta": 1e-3, "scenario_bound": 0.0173,
         "state": [0.1, -0.2], "ci": [0.2, 0.3], "confidence": 0.999}
    f = Figure.from_dict(d)
    assert f.evidence is Evidence.SAMPLED and f.n == 400 and f.extra == {"ci": [0.2, 0.3], "confidence": 0.999}
    assert f.to_dict() == d and f["ci"] == [0.2, 0.3] and f.get("missing", 7) == 7 and "state" in f
    s = Figure.sampled(0.5, "m", 1000, 1e-3)
    assert s.scenario_bound == pytest.approx(math.log(1e3) / 1000) and s.evidence == "sampled"
    with pytest.raises(ValueError):
        Figure(1.0, "guessed")


@pytest.mark.slow
def test_a_fresh_certificate_is_schema_2_with_typed_figures(case):
    from certify.certificate.document import Evidence, Figure, Name

    *_, cert = case
    assert cert.schema_version == SCHEMA_VERSION == 2 and cert.document["schema_version"] == 2
    assert all(isinstance(f, Figure) and isinstance(f.evidence, Evidence) for f in cert.figures.values())
    assert cert.figure(Name.RHO).evidence is Evidence.VERIFIED
    assert cert.document["details"]["lmi"]["status"] in ("verified", "undecided")


def _schema1(tmp_path):
    """A schema-1 file (the CI baseline as it was committed until 2026-12-25, kept in tests/data); make it
    one with a failed LMI too."""

    base = DATA / "schema1_certificate.json"
    doc = json.loads(base.read_text())
    assert doc["schema_version"] == 1
    failed = json.loads(json.dumps(doc))
    failed["details"]["lmi"]["status"] = "failed"
    failed["figures"]["lmi.ellipsoid_c"] = {"value": None, "evidence": "undecided", "method": "LMI", "reason": "not stable"}
    return base, doc, _write(tmp_path, failed, "failed.json")


def test_schema_1_files_are_read_and_migrated(tmp_path):
    from certify.certificate.document import Evidence, migrate

    base, doc, failed = _schema1(tmp_path)
    cert = load_certificate(base)
    assert cert.schema_version == 2 and cert.document["schema_version"] == 2
    # the figures are carried over unchanged: every key and value
    assert {k: f.to_dict() for k, f in cert.figures.items()} == doc["figures"]
    assert cert.identity == doc["identity"] and cert.counterexamples == doc["counterexamples"]
    # the one vocabulary: schema 1's LMI "failed" reads as "undecided"
    back = load_certificate(failed)
    assert back.details["lmi"]["status"] == Evidence.UNDECIDED.value
    assert migrate(json.loads(failed.read_text()))["details"]["lmi"]["status"] == "undecided"
    assert json.loads(failed.read_text())["details"]["lmi"]["status"] == "failed"  # migrate copies, never edits the input
    # a migrated file saves as schema 2 and reads back the same
    out = tmp_path / "migrated.json"
    back.save(out)
    again = load_certificate(out)
    assert json.loads(out.read_text())["schema_version"] == 2 and again.document == back.document


def test_every_committed_certificate_still_loads():
    files = [p for p in (ROOT / "results").rglob("*.json") if '"adaptcert-certificate"' in p.read_text()[:200]]
    assert len(files) >= 10
    for p in files:
        cert = load_certificate(p)
        assert cert.schema_version == 2 and cert.figure("roa.rho") is not None, p


@pytest.mark.slow
def test_the_gate_compares_a_schema_2_candidate_with_the_schema_1_baseline(case, tmp_path):
    from certify import gate

    base, doc, _ = _schema1(tmp_path)
    same = load_certificate(base)
    same.save(tmp_path / "cand.json")
    assert gate.main(["--baseline", str(base), "--candidate", str(tmp_path / "cand.json")]) == 0
    worse = load_certificate(base)
    from certify.certificate.document import Figure, Name

    f = worse.figure(Name.RHO)
    worse.figures[Name.RHO] = Figure(f.value * 0.5, f.evidence, f.method, extra=f.extra)
    worse.save(tmp_path / "worse.json")
    assert gate.main(["--baseline", str(base), "--candidate", str(tmp_path / "worse.json")]) == 1
