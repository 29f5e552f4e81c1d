"""The certificate: typed figures with their evidence, the identity, witnesses; JSON on disk.

Layout on disk (schema 2)::

    {"kind": "adaptcert-certificate", "schema_version": 2,
     "identity": {"system", "xi": {name: value}, "time", "dt", "box", "u_bounds", "checkpoint",
                  "settings", "code_version", "created", "wall_time"},
     "figures": {"roa.rho": {"value": 0.0049, "evidence": "verified", "method": "...", ...}, ...},
     "derived": {"roa.ratio": {"value": ..., "of": "..."}},
     "counterexamples": [{"claim": "...", "x": [...], "V": ..., "g": ...}, ...],
     "details": {...}}   # LMI, bisection log, BaB statistics, recorded boxes: informative, not compared

Every figure (:class:`Figure`) holds ``value``, ``evidence`` (an :class:`Evidence`) and ``method``;
random-sample figures add ``n``, ``beta`` and the scenario bound ``P(violation) <= ln(1/beta)/n``; a
falsified one adds the ``state`` that refutes it. Figure names are defined once, in :class:`Name`.

Schema history: 1 had the same figures; its ``details.lmi.status`` said ``"failed"`` where every
other step says ``"undecided"``, and it recorded no branch-and-bound boxes. :func:`migrate` reads
schema 1 as schema 2 (tested), so older certificates (the CI baseline, ``docs/``) stay readable.
An optional ``details.proof`` (:mod:`certify.search.proof`) names the proof file written beside the JSON
(``<name>.proof.npz``) and its sha256; certificates without it load as before.
"""

from __future__ import annotations

import enum
import json
import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any, Iterator

from adaptcert.plumbing import UsageError, atomic_write, sha256, write_text

SCHEMA_VERSION = 2
KIND = "adaptcert-certificate"


class CertificateError(UsageError):
    """A certificate file that cannot be used (a one-line reason)."""


class Evidence(str, enum.Enum):
    """How a figure was obtained (DESIGN section 3), strongest first.

    ``undecided`` marks a proof attempt that neither proved nor refuted its claim.
    """

    VERIFIED = "verified"
    SAMPLED = "sampled"
    UNDECIDED = "undecided"
    FALSIFIED = "falsified"

    @property
    def rank(self) -> int:
        """verified 3 > sampled 2 > undecided 1 > falsified 0 (the gate's order)."""
        return {"verified": 3, "sampled": 2, "undecided": 1, "falsified": 0}[self.value]

    def __str__(self) -> str:
        return self.value


EVIDENCE = tuple(e.value for e in Evidence)
RANK = {e.value: e.rank for e in Evidence}


class Name:
    """Every figure name of a certificate, defined once."""

    LMI_C = "lmi.ellipsoid_c"
    LMI_ULTIMATE = "lmi.ultimate_c"
    CORE_C = "core.ellipsoid_c"
    CORE_ULTIMATE = "core.ultimate_c"
    RHO = "roa.rho"
    RHO0 = "roa.rho0"
    RHO_UPPER = "roa.rho_upper"
    RHO_SAMPLED = "roa.rho_sampled"
    VOLUME = "roa.volume_fraction"
    EMPIRICAL = "roa.empirical_fraction"
    RATIO = "roa.ratio"  # derived: RHO / RHO_UPPER
    #: the answer for a given level (certify.run --level RHO): its value the level, its evidence the answer
    LEVEL = "roa.level"
    #: reach, then Lyapunov (certify.search.reach): boxes proven to enter the certified invariant set
    REACH_BOXES = "reach.boxes"
    REACH_VOLUME = "reach.volume_fraction"
    #: Proposition 2's quantities; each has a sampled and a verified figure (:meth:`margin`)
    MARGIN_QUANTITIES = ("eta0", "c_delta", "L_V", "eps_delta")
    VERDICT = "margins.verdict"
    C_DELTA_COARSE = "margins.c_delta_coarse"
    D_FIT = "margins.D_fit"
    #: figures whose value must not shrink between a baseline and a candidate (the CI gate)
    GUARDED = (VOLUME, RHO)

    @staticmethod
    def margin(quantity: str, level: str) -> str:
        """``margins.<quantity>.<sampled|verified>``."""
        if quantity not in Name.MARGIN_QUANTITIES or level not in ("sampled", "verified"):
            raise KeyError(f"no margin figure {quantity}.{level}")
        return f"margins.{quantity}.{level}"


#: the keys a Figure holds as attributes; any other key of a figure's JSON goes to ``extra``
_FIELDS = ("value", "evidence", "method", "n", "beta", "scenario_bound", "state")


@dataclass(frozen=True)
class Figure:
    """One figure: its value, how it was obtained, and the statistics or state behind it.

    A figure reads like its JSON object too (``f["value"]``, ``f.get("ci")``), so code that takes
    either a figure or a stored dict needs no branch.
    """

    value: Any
    evidence: Evidence
    method: str = ""
    n: int | None = None
    beta: float | None = None
    scenario_bound: float | None = None
    state: list | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "evidence", Evidence(self.evidence))

    @classmethod
    def sampled(cls, value: Any, method: str, n: int, beta: float, state: list | None = None, **extra: Any) -> "Figure":
        """A random-sample figure with its scenario bound ln(1/beta)/n (and the state attaining it)."""
        bound = math.log(1.0 / beta) / n if n else None
        return cls(value, Evidence.SAMPLED, method, n=n, beta=beta, scenario_bound=bound, state=state, extra=extra)

    def to_dict(self) -> dict:
        out = {"value": self.value, "evidence": self.evidence.value, "method": self.method}
        for key in ("n", "beta", "scenario_bound", "state"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return {**out, **self.extra}

    @classmethod
    def from_dict(cls, d: dict) -> "Figure":
        return cls(**{k: d.get(k) for k in _FIELDS if k in d}, extra={k: v for k, v in d.items() if k not in _FIELDS})

    # ---- read like the JSON object ------------------------------------------------------------
    def get(self, key: str, default: Any = None) -> Any:
        return self.to_dict().get(key, default)

    def __getitem__(self, key: str) -> Any:
        return self.to_dict()[key]

    def __contains__(self, key: str) -> bool:
        return key in self.to_dict()

    def __iter__(self) -> Iterator[str]:
        return iter(self.to_dict())


def _clean(v: Any) -> Any:
    """JSON-safe: tuples to lists, non-finite floats to None, tensors and arrays to lists, enums to values."""
    if isinstance(v, Figure):
        v = v.to_dict()
    if isinstance(v, enum.Enum):
        v = v.value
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
    """A certificate (module docstring): typed figures, the identity and the witnesses."""

    identity: dict
    figures: dict[str, Figure]
    derived: dict = field(default_factory=dict)
    counterexamples: list[dict] = field(default_factory=list)
    details: dict = field(default_factory=dict)
    schema_version: int = SCHEMA_VERSION
    #: the proof file's arrays (certify.search.proof), written beside the JSON by :meth:`save`; not in the document
    proof_arrays: dict | None = field(default=None, repr=False, compare=False)

    def figure(self, name: str) -> Figure | None:
        return self.figures.get(name)

    def value(self, name: str) -> Any:
        f = self.figures.get(name)
        return None if f is None else f.value

    def evidence(self, name: str) -> Evidence | None:
        f = self.figures.get(name)
        return None if f is None else f.evidence

    @property
    def document(self) -> dict:
        """The JSON document (plain data)."""
        return _clean({"kind": KIND, "schema_version": self.schema_version, "identity": self.identity,
                       "figures": self.figures, "derived": self.derived, "counterexamples": self.counterexamples,
                       "details": self.details})

    def to_json(self) -> str:
        return json.dumps(self.document, indent=2, allow_nan=False)

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically (a temporary file beside the target, fsync, rename); with proof arrays,
        the proof file first (:func:`proof_path`), its name and sha256 then go into ``details.proof``."""
        path = pathlib.Path(path)
        if self.proof_arrays is not None and isinstance(self.details.get("proof"), dict):
            import numpy as np

            npz = proof_path(path)

            def write(tmp: str) -> None:
                with open(tmp, "wb") as fh:
                    np.savez_compressed(fh, **self.proof_arrays)

            atomic_write(npz, write)
            self.details["proof"].update(file=npz.name, sha256=sha256(npz))
        write_text(path, self.to_json())

    def summary(self) -> str:
        """One line per figure: name, value, evidence."""
        rows = []
        for name, f in self.figures.items():
            vs = f"{f.value:.6g}" if isinstance(f.value, float) else str(f.value)
            rows.append(f"{name:<28} {vs:>14}  {f.evidence.value}")
        return "\n".join(rows)

    @classmethod
    def from_document(cls, doc: Any, where: str = "certificate") -> "Certificate":
        """Validate (CertificateError naming the first problem), migrate to this schema, type."""
        doc = migrate(validate(doc, where))
        return cls(identity=doc["identity"], figures={k: Figure.from_dict(f) for k, f in doc["figures"].items()},
                   derived=doc.get("derived") or {}, counterexamples=doc.get("counterexamples") or [],
                   details=doc.get("details") or {}, schema_version=SCHEMA_VERSION)


def proof_path(cert_path: str | os.PathLike) -> pathlib.Path:
    """The proof file beside a certificate: ``cert.json`` -> ``cert.proof.npz``."""
    p = pathlib.Path(cert_path)
    return p.with_name(p.stem + ".proof.npz")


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


def migrate(doc: dict) -> dict:
    """A validated document of any schema this code reads, as a schema-2 document (a copy).

    1 -> 2: ``details.lmi.status`` "failed" becomes "undecided" (the one evidence vocabulary)."""
    doc = json.loads(json.dumps(doc))
    if doc["schema_version"] == 1:
        lmi = (doc.get("details") or {}).get("lmi")
        if isinstance(lmi, dict) and lmi.get("status") == "failed":
            lmi["status"] = Evidence.UNDECIDED.value
        doc["schema_version"] = 2
    return doc


def as_certificate(doc: "Certificate | dict") -> Certificate:
    """A Certificate as it is, or a JSON document validated, migrated and typed."""
    return doc if isinstance(doc, Certificate) else Certificate.from_document(doc)


def load_certificate(path: str | os.PathLike) -> Certificate:
    """Read, validate and migrate a certificate file; CertificateError with a one-line reason otherwise."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CertificateError(f"certificate not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CertificateError(f"{path} is not valid JSON ({err.__class__.__name__}: {str(err).splitlines()[0]})") from None
    return Certificate.from_document(doc, str(path))
