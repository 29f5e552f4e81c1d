"""The certificate document: JSON with a schema version, figures with evidence, identity, witnesses.

Layout (schema 1)::

    {"kind": "adaptcert-certificate", "schema_version": 1,
     "identity": {"system", "xi": {name: value}, "time", "dt", "box", "u_bounds", "checkpoint",
                  "settings", "code_version", "created", "wall_time"},
     "figures": {"roa.rho": {"value": 0.0049, "evidence": "verified", "method": "...", ...}, ...},
     "counterexamples": [{"claim": "...", "x": [...], "V": ..., "g": ...}, ...],
     "details": {...}}   # LMI, bisection log, BaB statistics: informative, not compared

Every figure holds ``value`` and ``evidence`` (one of :data:`EVIDENCE`) and ``method``; random-sample
figures add ``n``, ``beta`` and the scenario bound ``P(violation) <= ln(1/beta)/n``; a falsified one
adds the ``state`` that refutes it.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any

from adaptcert.plumbing import UsageError, write_text

SCHEMA_VERSION = 1
KIND = "adaptcert-certificate"
#: evidence levels, strongest first; "undecided" marks a proof attempt that neither proved nor refuted
EVIDENCE = ("verified", "sampled", "undecided", "falsified")
RANK = {"verified": 3, "sampled": 2, "undecided": 1, "falsified": 0}


class CertificateError(UsageError):
    """A certificate file that cannot be used (a one-line reason)."""


def _clean(v: Any) -> Any:
    """JSON-safe: tuples to lists, non-finite floats to None, tensors and arrays to lists."""
    if hasattr(v, "tolist") and not isinstance(v, (str, bytes)):
        v = v.tolist()
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


@dataclass
class Certificate:
    """A certificate document (see the module docstring); ``document`` is plain JSON data."""

    document: dict = field(default_factory=dict)

    @property
    def identity(self) -> dict:
        return self.document["identity"]

    @property
    def figures(self) -> dict[str, dict]:
        return self.document["figures"]

    @property
    def counterexamples(self) -> list[dict]:
        return self.document.get("counterexamples", [])

    def value(self, name: str) -> Any:
        return self.figures[name]["value"]

    def evidence(self, name: str) -> str:
        return self.figures[name]["evidence"]

    def to_json(self) -> str:
        return json.dumps(_clean(self.document), indent=2, allow_nan=False)

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically: a temporary file beside the target, then a rename."""
        write_text(path, self.to_json())

    def summary(self) -> str:
        """One line per figure: name, value, evidence."""
        rows = []
        for name, f in self.figures.items():
            v = f.get("value")
            vs = f"{v:.6g}" if isinstance(v, float) else str(v)
            rows.append(f"{name:<28} {vs:>14}  {f.get('evidence')}")
        return "\n".join(rows)


def validate(doc: Any, where: str = "certificate") -> dict:
    """Check the structure; CertificateError naming the first problem."""
    if not isinstance(doc, dict):
        raise CertificateError(f"{where}: not a JSON object")
    if doc.get("kind") != KIND:
        raise CertificateError(f"{where}: not an adaptcert certificate (kind {doc.get('kind')!r})")
    schema = doc.get("schema_version")
    if not isinstance(schema, int) or isinstance(schema, bool):
        raise CertificateError(f"{where}: schema_version must be an integer, got {schema!r}")
    if schema > SCHEMA_VERSION:
        raise CertificateError(f"{where}: certificate schema {schema} is newer than this adaptcert reads ({SCHEMA_VERSION}); upgrade adaptcert")
    if schema < 1:
        raise CertificateError(f"{where}: invalid schema_version {schema}")
    ident = doc.get("identity")
    if not isinstance(ident, dict) or not isinstance(ident.get("system"), str):
        raise CertificateError(f"{where}: identity with a system name is missing")
    figs = doc.get("figures")
    if not isinstance(figs, dict):
        raise CertificateError(f"{where}: figures are missing")
    for name, f in figs.items():
        if not isinstance(f, dict) or "value" not in f or f.get("evidence") not in EVIDENCE:
            raise CertificateError(f"{where}: figure {name!r} needs a value and an evidence level in {EVIDENCE}")
        if f["evidence"] == "sampled" and f.get("n") is None and f.get("kind") != "sampled-derived":
            raise CertificateError(f"{where}: sampled figure {name!r} lacks its sample count n")
    if not isinstance(doc.get("counterexamples", []), list):
        raise CertificateError(f"{where}: counterexamples must be a list")
    return doc


def load_certificate(path: str | os.PathLike) -> Certificate:
    """Read and validate a certificate file; CertificateError with a one-line reason otherwise."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CertificateError(f"certificate not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CertificateError(f"{path} is not valid JSON ({err.__class__.__name__}: {str(err).splitlines()[0]})") from None
    return Certificate(validate(doc, str(path)))
