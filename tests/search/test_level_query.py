"""certify.run --level RHO: the answer for one given level, stored as figure roa.level and re-derived
by the checker (verified only where the certified rho reaches it; falsified with a witness state
whose V is at most the level)."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from certify import run
from certify.check import check
from certify.certificate import Name, load_certificate
from tests.helpers import CI_CKPT
from train.checkpoint import load

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("keep_threads")]


def _certify(tmp_path, level: float, name: str):
    out = tmp_path / f"{name}.json"
    assert run.main(["--ckpt", str(CI_CKPT), "--system", "pendulum", "--quick", "--no-margins", "--no-progress",
                     "--seed", "0", "--level", repr(level), "--out", str(out)]) == 0
    return out, load_certificate(out)


@pytest.fixture(scope="module")
def answers(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("levels")
    return {k: _certify(tmp, v, k) for k, v in (("inside", 1.0), ("above", 5.0), ("below", 0.05))}


def test_a_provable_level_is_verified_and_the_checker_rederives_it(answers):
    path, cert = answers["inside"]
    q = cert.figure(Name.LEVEL)
    assert q.value == 1.0 and q.evidence.value == "verified"
    assert cert.value(Name.RHO) >= 1.0 and cert.evidence(Name.RHO).value == "verified"
    rep = check(path)
    assert rep.status == "valid" and rep.rederived[Name.LEVEL] == 1.0


def test_a_level_above_the_upper_limit_is_falsified_with_a_witness_below_it(answers):
    path, cert = answers["above"]
    q = cert.figure(Name.LEVEL)
    assert q.evidence.value == "falsified" and q.state is not None
    V = load(CI_CKPT).V.double()
    with torch.no_grad():
        v = float(V(torch.tensor([q.state], dtype=torch.float64)).reshape(()))
    assert v <= 5.0 and v == pytest.approx(q.get("V"), rel=1e-9)
    assert cert.value(Name.RHO) < 5.0  # (what is certified is stated as usual)
    assert check(path).status == "valid"


def test_a_level_below_rho0_is_verified_by_rho0(answers):
    path, cert = answers["below"]
    assert cert.figure(Name.LEVEL).evidence.value == "verified"
    assert cert.value(Name.RHO0) >= 0.05 and cert.value(Name.RHO) >= 0.05
    assert check(path).status == "valid"


def test_a_verified_level_above_the_certified_rho_is_invalid(answers, tmp_path):
    path, cert = answers["inside"]
    doc = json.loads(path.read_text())
    doc["figures"][Name.LEVEL]["value"] = 1.01 * cert.value(Name.RHO)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    shutil.copy(path.with_name(path.stem + ".proof.npz"), bad.with_name("bad.proof.npz"))
    rep = check(bad)
    assert rep.status == "invalid" and Name.LEVEL in rep.failure


@pytest.mark.parametrize("level", ["0", "-1", "nan"])
def test_a_level_that_is_not_positive_is_refused_in_one_line(tmp_path, capsys, level):
    code = run.main(["--ckpt", str(CI_CKPT), "--system", "pendulum", "--level", level, "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--level" in err
    assert not (tmp_path / "c.json").exists()
