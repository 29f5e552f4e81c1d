"""certify.search.lyapunov: V = x^T P x from pi's linearisation, certified by certify.run --lyapunov linearised
and rebuilt by certify.check from the certificate's P."""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest
import torch

import systems
from certify import check, run
from certify.api import closed_loop
from certify.certificate.document import proof_path
from certify.kernels.quadform import P_of_record, record_of
from certify.search.lyapunov import NotHurwitz, linearised_P
from train import lqr
from train.nets import LinearPolicy, QuadraticV
from tests.helpers import CI_CKPT

CKPT = CI_CKPT


def lqr_loop(name: str, time: str = "continuous"):
    s = systems.get(name)
    pi, V = lqr.controller(s)
    return closed_loop(V, pi, s, s.params.nominal, time=time), V


@pytest.mark.parametrize("name", ["pendulum", "car", "uav", "pvtol"])
def test_for_the_lqr_controller_P_is_its_riccati_solution(name):
    """The LQR's gain K = R^-1 B^T S makes S solve A_cl^T S + S A_cl = -(Q + K^T R K): P = S (up to
    the float32 gain)."""
    cl, V = lqr_loop(name)
    P, S = linearised_P(cl, *lqr.weights(cl.system)), V.P.double().numpy()
    assert np.abs(P - S).max() <= 1e-6 * np.abs(S).max()


@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_P_solves_its_equation_and_is_positive_definite(time):
    cl, _ = lqr_loop("pvtol", time)
    P = linearised_P(cl, *lqr.weights(cl.system))
    x0 = torch.zeros(cl.n_x, dtype=torch.float64)
    A = torch.func.jacrev(lambda x: cl.f64(x[None])[0])(x0).numpy()
    K = -torch.func.jacrev(lambda x: cl.u64(x[None])[0])(x0).numpy()
    Q, R = lqr.weights(cl.system)
    C = Q + K.T @ R @ K
    if time == "continuous":
        res = A.T @ P + P @ A + C
    else:
        Ad = np.eye(cl.n_x) + cl.dt * A
        res = Ad.T @ P @ Ad - P + cl.dt * C
    assert np.abs(res).max() <= 1e-8 * np.abs(C).max()
    assert np.array_equal(P, P.T) and np.linalg.eigvalsh(P)[0] > 0


def test_an_unstable_linearisation_has_no_P():
    s = systems.get("pendulum")  # upright pendulum without feedback: unstable
    pi = LinearPolicy(torch.zeros(s.n_u, s.n_x), s.u_eq(), s.u_low, s.u_high)
    cl = closed_loop(QuadraticV(torch.eye(s.n_x)), pi, s, s.params.nominal)
    with pytest.raises(NotHurwitz, match="not stable"):
        linearised_P(cl, *lqr.weights(s))


def test_the_record_gives_back_the_same_P_and_rejects_a_bad_one():
    cl, _ = lqr_loop("uav")
    P = QuadraticV(torch.as_tensor(linearised_P(cl, *lqr.weights(cl.system)))).P.double().numpy()
    rec = json.loads(json.dumps(record_of(P, "continuous")))  # through JSON, as in the certificate
    assert np.array_equal(P_of_record(rec, 12), P)
    for bad in ({**rec, "source": "checkpoint"}, {**rec, "P": rec["P"][:11]}, {**rec, "P": "none"},
                {**rec, "P": (np.array(rec["P"]) + np.triu(np.ones((12, 12)), 1) * 1e-3).tolist()}):
        with pytest.raises(ValueError):
            P_of_record(bad, 12)


@pytest.fixture(scope="module")
def cert_file(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("lyap") / "cert.json"
    assert run.main(["--ckpt", str(CKPT), "--lyapunov", "linearised", "--quick", "--no-margins", "--quiet",
                     "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_the_certificate_stores_P_and_checks_valid(cert_file):
    doc = json.loads(cert_file.read_text())
    rec = doc["identity"]["lyapunov"]
    assert rec["source"] == "linearised" and np.array(rec["P"]).shape == (2, 2)
    assert doc["figures"]["roa.rho"]["evidence"] == "verified"
    assert check.check(cert_file).status == "valid"


@pytest.mark.slow
def test_a_changed_P_is_not_valid(cert_file, tmp_path):
    """Another V than the certified one (P's off-diagonal negated): the proofs do not hold for it."""
    out = tmp_path / "cert.json"
    shutil.copy(cert_file, out)
    shutil.copy(proof_path(cert_file), proof_path(out))
    doc = json.loads(out.read_text())
    P = doc["identity"]["lyapunov"]["P"]
    P[0][1], P[1][0] = -P[0][1], -P[1][0]
    out.write_text(json.dumps(doc))
    assert check.check(out).status == "invalid"
    assert check.main([str(out)]) == 1


def test_linearised_on_an_unstable_loop_is_a_usage_error(tmp_path, capsys):
    from train.checkpoint import Checkpoint

    s = systems.get("pendulum")
    ck = Checkpoint(V=QuadraticV(torch.eye(2)), D=None, pi=LinearPolicy(torch.zeros(1, 2), s.u_eq(), s.u_low, s.u_high),
                    system=s, xi=s.params.nominal, meta={"method": "lqr"})
    ck.save(tmp_path / "open.pt")
    out = tmp_path / "cert.json"
    assert run.main(["--ckpt", str(tmp_path / "open.pt"), "--lyapunov", "linearised", "--quick", "--no-margins",
                     "--quiet", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "not stable" in err and "Traceback" not in err and not out.exists()


@pytest.mark.slow
def test_the_report_names_the_certified_V_and_draws_it(cert_file, tmp_path):
    """The standalone report (python -m reports.certificate) rebuilds the loop with the stored P, and
    its identity table says which V was certified."""
    from reports import certificate as report

    out = tmp_path / "report.html"
    assert report.main([str(cert_file), "--ckpt", str(CKPT), "--out", str(out)]) == 0
    html = out.read_text()
    assert "Lyapunov candidate V" in html
    assert any(f"x^T P x from pi{q}s linearisation" in html for q in ("'", "&#x27;", "&#39;"))

