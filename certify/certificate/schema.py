"""The published JSON Schema of a certificate (draft 2020-12): ``certificate.schema.json`` beside
this module, generated from :data:`SCHEMA` by ``python -m certify.certificate.schema`` (a test keeps
the two equal). It states the document's structure, as :func:`certify.certificate.document.validate`
enforces it, for readers in other languages; what the figures prove is the checker's business
(:mod:`certify.check`), not the schema's.
"""

from __future__ import annotations

import json
import pathlib
import sys

from certify.certificate.document import EVIDENCE, KIND, SCHEMA_VERSION

PATH = pathlib.Path(__file__).with_name("certificate.schema.json")

_NUMBER_OR_NULL = {"type": ["number", "null"]}

FIGURE = {
    "type": "object",
    "description": "One figure: its value, how it was obtained (evidence) and the statistics or state behind it.",
    "required": ["value", "evidence"],
    "properties": {
        "value": {"description": "a number, a boolean verdict, a string, or null when not finite"},
        "evidence": {"enum": list(EVIDENCE), "description": "verified: a sound computation over the whole region; "
                     "sampled: what random samples saw (n, beta); undecided; falsified: a witness refutes it"},
        "method": {"type": "string"},
        "n": {"type": ["integer", "null"], "minimum": 0, "description": "the sample count of a sampled figure"},
        "beta": _NUMBER_OR_NULL,
        "scenario_bound": _NUMBER_OR_NULL,
        "state": {"type": ["array", "null"], "description": "the state attaining a sampled extreme, or a witness"},
        "kind": {"type": "string"},
    },
    "if": {"properties": {"evidence": {"const": "sampled"}, "kind": {"not": {"const": "sampled-derived"}}},
           "required": ["evidence"]},
    "then": {"required": ["n"], "properties": {"n": {"type": "integer"}}},
}

PROOF = {
    "type": "object",
    "description": "details.proof: the proof file beside the certificate (certify.certificate.format, docs/certificate.md)",
    "properties": {
        "format": {"type": "integer", "minimum": 1},
        "file": {"type": "string"},
        "sha256": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
        "claims": {"type": "object"},
        "not_recorded": {"type": "array", "items": {"type": "string"}},
    },
}

SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "https://adaptcert.invalid/certificate.schema.json",
    "title": "adaptcert certificate",
    "description": "A per-task certificate of an adapted closed loop: its identity (plant, xi, box, the networks' "
                   "hashes, settings, code version), its figures with their evidence, derived figures, "
                   "counterexamples and details (the proof file among them).",
    "type": "object",
    "required": ["kind", "schema_version", "identity", "figures"],
    "properties": {
        "kind": {"const": KIND},
        "schema_version": {"type": "integer", "minimum": 1, "maximum": SCHEMA_VERSION},
        "identity": {"type": "object", "required": ["system"], "properties": {"system": {"type": "string"}}},
        "figures": {"type": "object", "additionalProperties": FIGURE},
        "derived": {"type": "object"},
        "counterexamples": {"type": "array", "items": {"type": "object"}},
        "details": {"type": "object", "properties": {"proof": PROOF}},
    },
}


def text() -> str:
    """The schema file's text."""
    return json.dumps(SCHEMA, indent=2) + "\n"


def main() -> int:
    """Write certificate.schema.json beside this module."""
    PATH.write_text(text())
    print(f"wrote {PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
