"""Proposition 2 on its default domain: the certified set S minus the proven ellipsoid E (where the
decrease is proven), stated in the figures, re-proven by certify.check, and forgeries of it refused."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from certify import check
from certify.api import certified_set, closed_loop
from certify.certificate.document import Name
from certify.search.margins import SUP_RULES, MarginSettings, proposition2
from tests.helpers.certificates import CKPT, SETTINGS, certificate, copy as copy_cert, edit_json, edit_proof
from train.checkpoint import load

MARGINS = MarginSettings(n_samples=256, max_boxes=6000, time_limit=1e9, rel_tol=0.05)
CERTIFIED = dataclasses.replace(SETTINGS, margins=MARGINS)


@pytest.fixture(scope="module")
def cert_file(tmp_path_factory):
    return certificate(tmp_path_factory.mktemp("margins_domain") / "m.json", CERTIFIED)


@pytest.mark.slow
def test_the_default_domain_is_the_certified_set_minus_E(cert_file):
    doc = json.loads(cert_file.read_text())
    region = doc["details"]["margins"]["region"]
    assert region["kind"] == "certified" and region["rho"] == doc["figures"][Name.RHO]["value"]
    assert "the certified set S" in doc["figures"][Name.margin("eta0", "verified")]["method"]
    rep = check.check(cert_file)
    assert rep.status == "valid", rep.text()
    assert Name.margin("c_delta", "verified") in rep.rederived


@pytest.mark.slow
def test_the_samples_and_witnesses_lie_in_the_domain():
    ck = load(CKPT)
    from certify.search.roa import region_of_attraction

    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    roa = region_of_attraction(cl, SETTINGS.roa)
    region = certified_set(cl, roa)
    assert region is not None
    m = proposition2(cl, None, MARGINS, region)
    assert m.region["kind"] == "certified"
    wit = torch.tensor([m.sups[q].witness for q in m.sups], dtype=torch.float64)
    assert bool(region.contains(wit).all())
    assert m.radius ** 2 * np.linalg.eigvalsh(region.P)[-1] < region.c  # the ball |x| < r inside E
    box = proposition2(cl, None, dataclasses.replace(MARGINS, region="box"), region)
    assert box.region["kind"] == "box" and box.radius != m.radius


def test_without_a_certified_level_the_box_domain_is_used_and_said():
    ck = load(CKPT)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    m = proposition2(cl, None, dataclasses.replace(MARGINS, n_samples=64, max_boxes=200), None)
    assert m.region["kind"] == "box" and "no level rho > rho0 was certified" in m.region["text"]


@pytest.mark.slow
def test_a_forged_margin_domain_is_not_valid(cert_file, tmp_path):
    """The domain's level raised (a larger set): not the level set proven in this run."""
    path = copy_cert(cert_file, tmp_path)

    def raise_rho(d):
        for reg in (d["details"]["margins"]["region"], d["details"]["proof"]["claims"]["margins"]["region"]):
            reg["rho"] *= 2

    edit_json(path, raise_rho)
    rep = check.check(path)
    assert rep.status != "valid" and "margins" in rep.text()


@pytest.mark.slow
def test_a_leaf_relabelled_outside_S_is_invalid(cert_file, tmp_path):
    """A 'bounded' leaf of c_delta's tree relabelled 'outside_S' where V <= rho on it."""
    path = copy_cert(cert_file, tmp_path)
    base = check.LEAF_BASE

    def relabel(a):
        codes = a["margins.c_delta.tree"]
        for i in np.nonzero(codes == base + SUP_RULES["bounded"])[0]:
            codes[i] = base + SUP_RULES["outside_S"]
        a["margins.c_delta.tree"] = codes

    edit_proof(path, relabel)
    rep = check.check(path)
    assert rep.status == "invalid", rep.text()
