"""The published JSON Schema (certify/certificate/certificate.schema.json) is the one the code
generates, every committed certificate satisfies it, and it refuses what the loader refuses."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest

from certify.certificate import CertificateError, schema
from certify.certificate.document import validate
from tests.helpers import ROOT

COMMITTED = sorted(p for p in [*ROOT.glob("results/**/*.cert.json"), ROOT / "configs/ci/baseline.json",
                               ROOT / "tests/data/schema1_certificate.json"] if p.is_file())


def test_the_committed_schema_file_is_the_generated_one():
    assert schema.PATH.read_text() == schema.text(), "run python -m certify.certificate.schema"


def test_the_schema_is_a_valid_draft_2020_12_schema():
    jsonschema.Draft202012Validator.check_schema(schema.SCHEMA)


def test_there_are_committed_certificates():
    assert len(COMMITTED) >= 10


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_committed_certificate_satisfies_the_schema(path):
    jsonschema.validate(json.loads(path.read_text()), schema.SCHEMA, cls=jsonschema.Draft202012Validator)


def _doc() -> dict:
    return json.loads((ROOT / "configs/ci/baseline.json").read_text())


BROKEN = {
    "wrong kind": lambda d: d.update(kind="something-else"),
    "schema from the future": lambda d: d.update(schema_version=99),
    "no system": lambda d: d["identity"].pop("system"),
    "unknown evidence": lambda d: next(iter(d["figures"].values())).update(evidence="proven"),
    "sampled without n": lambda d: d["figures"].update(x={"value": 1.0, "evidence": "sampled", "method": "m"}),
    "figure without value": lambda d: d["figures"].update(x={"evidence": "verified"}),
    "counterexamples not a list": lambda d: d.update(counterexamples={}),
}


@pytest.mark.parametrize("why", sorted(BROKEN))
def test_the_schema_and_the_loader_both_refuse(why):
    doc = copy.deepcopy(_doc())
    BROKEN[why](doc)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(doc, schema.SCHEMA, cls=jsonschema.Draft202012Validator)
    with pytest.raises(CertificateError):
        validate(doc)


def test_a_sampled_derived_figure_needs_no_n():
    doc = _doc()
    doc["figures"]["x"] = {"value": 0.5, "evidence": "sampled", "method": "m", "kind": "sampled-derived"}
    jsonschema.validate(doc, schema.SCHEMA, cls=jsonschema.Draft202012Validator)
    validate(doc)
