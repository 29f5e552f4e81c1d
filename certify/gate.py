"""python -m certify.gate: fail when a candidate certificate is weaker than the baseline.

Example:
  python -m certify.gate --baseline configs/ci/baseline.json --candidate cert.json --tolerance 0.02
A regression is: the certified volume fraction or the certified rho below (1 - tolerance) x the
baseline's (relative), or any baseline figure whose evidence level dropped in the candidate
(verified > sampled > undecided > falsified) or that the candidate lacks. ``--check`` first replays
the candidate's stored proof with ``certify.check`` (optionally against ``--ckpt``) and fails unless
it is ``valid``. Exit 0: no regression; 1: regression or a candidate whose proof does not check (the
output says which); 2: bad input.

The candidate may be a checkpoint that carries its certificate (``train.adapt --certify``):
  python -m certify.gate --baseline configs/ci/baseline.json --candidate adapted.pt [--check] [--recertify]
The embedded certificate is used only if it was computed for the checkpoint's own V, pi, system
and xi (their sha256, ``train.checkpoint.model_sha256``); a stale one fails the gate. ``--check``
replays its embedded proof against the checkpoint's networks; ``--recertify`` certifies the
checkpoint afresh with the settings the certificate records, fails when the embedded figures claim
more than that gives, and compares the fresh certificate with the baseline.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import sys
import tempfile
from dataclasses import dataclass

from adaptcert.plumbing import add_common_arguments, make_parser, run_main
from certify.certificate import Certificate, CertificateError, Evidence, Name, load_certificate

#: figures whose value must not shrink (larger is better)
GUARDED = Name.GUARDED


@dataclass
class Row:
    name: str
    base_value: object
    cand_value: object
    base_evidence: Evidence
    cand_evidence: Evidence | None
    problem: str  # "" when fine

    def cells(self) -> list[str]:
        return [self.name, _fmt(self.base_value), _fmt(self.cand_value), _change(self.base_value, self.cand_value),
                f"{self.base_evidence.value} -> {self.cand_evidence.value if self.cand_evidence else 'missing'}", self.problem or "ok"]


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[...]"
    return str(v)


def _change(a: object, b: object) -> str:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and a != 0:
        return f"{(b - a) / abs(a) * 100:+.2f}%"
    return ""


def compare(base: Certificate, cand: Certificate, tolerance: float = 0.02) -> list[Row]:
    """One row per baseline figure, with the regression it shows ("" if none)."""
    rows = []
    for name, bf in base.figures.items():
        cf = cand.figures.get(name)
        if cf is None:
            rows.append(Row(name, bf.value, None, bf.evidence, None, "missing in candidate"))
            continue
        problem = ""
        if cf.evidence.rank < bf.evidence.rank:
            problem = f"evidence dropped ({bf.evidence.value} -> {cf.evidence.value})"
        if name in GUARDED:
            bv, cv = bf.value, cf.value
            if isinstance(bv, (int, float)) and bv > 0:
                if not isinstance(cv, (int, float)) or not math.isfinite(cv):
                    problem = problem or "no value in candidate"
                elif cv < (1.0 - tolerance) * bv:
                    problem = (problem + "; " if problem else "") + f"shrank beyond tolerance {tolerance:g}"
        rows.append(Row(name, bf.value, cf.value, bf.evidence, cf.evidence, problem))
    return rows


def table(rows: list[Row]) -> str:
    head = ["figure", "baseline", "candidate", "change", "evidence", "status"]
    data = [head] + [r.cells() for r in rows]
    widths = [max(len(r[i]) for r in data) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in data)


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m certify.gate", __doc__)
    p.add_argument("--baseline", required=True, help="the baseline certificate (JSON)")
    p.add_argument("--candidate", required=True, help="the certificate to check against it (JSON), or a checkpoint "
                   "that carries its certificate (train.adapt --certify)")
    p.add_argument("--tolerance", type=float, default=0.02, help="relative shrink allowed, in [0, 1) (default 0.02)")
    p.add_argument("--check", action="store_true", help="replay the candidate's stored proof (certify.check) before comparing")
    p.add_argument("--ckpt", help="with --check: the candidate's checkpoint (default: the path it records)")
    p.add_argument("--recertify", action="store_true", help="candidate checkpoint: certify it afresh and compare that")
    add_common_arguments(p, progress=False)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_main(lambda: _gate(args), threads=args.threads)


def _gate(args: argparse.Namespace) -> int:
    """Compare the two certificates, print the table; 0 pass, 1 regression."""
    if not 0.0 <= args.tolerance < 1.0:  # (NaN fails too)
        raise CertificateError(f"--tolerance must be in [0, 1); got {args.tolerance}")
    base = load_certificate(args.baseline)
    if is_checkpoint(args.candidate):
        cand, problem = embedded(args, base)
        if problem:
            print(f"gate: FAIL ({problem})")
            return 1
    else:
        if args.recertify:
            raise CertificateError("--recertify needs a checkpoint as --candidate")
        cand = load_certificate(args.candidate)
    if args.check and not is_checkpoint(args.candidate):
        from certify.check import check  # the independent checker (a command may use it)

        rep = check(args.candidate, args.ckpt)
        print(rep.text())
        if rep.status != "valid":
            print(f"gate: FAIL (the candidate's proof is {rep.status})")
            return 1
    bs, cs = base.identity.get("system"), cand.identity.get("system")
    if bs != cs:
        raise CertificateError(f"the certificates are for different systems ({bs} vs {cs})")
    notes = []
    for key in ("xi", "time", "box"):
        if base.identity.get(key) != cand.identity.get(key):
            notes.append(f"note: {key} differs ({base.identity.get(key)} vs {cand.identity.get(key)})")
    rows = compare(base, cand, args.tolerance)
    print(table(rows))
    for n in notes:
        print(n)
    bad = [r for r in rows if r.problem]
    if bad:
        print(f"gate: FAIL ({len(bad)} regression(s): {', '.join(r.name for r in bad)})")
        return 1
    print("gate: pass")
    return 0


def is_checkpoint(path: str) -> bool:
    """A torch checkpoint (a zip archive) rather than a JSON certificate."""
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def embedded(args: argparse.Namespace, base: Certificate) -> tuple[Certificate, str]:
    """The candidate checkpoint's certificate, checked as the options ask; (certificate, problem)
    with problem "" when it may be compared."""
    from train.checkpoint import StaleCertificate, embedded_certificate, load  # a command may read checkpoints

    if args.ckpt:
        raise CertificateError("--ckpt is for a JSON candidate; a checkpoint candidate is its own checkpoint")
    ckpt = load(args.candidate)
    try:
        document, proof = embedded_certificate(ckpt)
    except StaleCertificate as err:
        return None, str(err)
    cert = Certificate.from_document(document, f"{args.candidate} (embedded certificate)")
    print(f"embedded certificate bound to the checkpoint's V and pi (model sha256 {ckpt.meta['certificate']['model_sha256'][:12]}...)")
    if args.check:
        from certify.check import check

        with tempfile.TemporaryDirectory() as tmp:
            path = pathlib.Path(tmp) / "embedded.json"
            cert.proof_arrays = proof or None
            cert.identity["checkpoint"] = {**(cert.identity.get("checkpoint") or {}), "path": str(args.candidate),
                                           "sha256": ckpt.meta["sha256"]}
            cert.save(path)
            rep = check(path, args.candidate)
        print(rep.text())
        if rep.status != "valid":
            return cert, f"the candidate's embedded proof is {rep.status}"
    if args.recertify:
        fresh = recertify(ckpt, cert)
        over = [r for r in compare(cert, fresh, args.tolerance) if r.problem]
        print("re-certified; the embedded certificate against the fresh one:")
        print(table(compare(cert, fresh, args.tolerance)))
        if over:
            return fresh, f"the embedded certificate claims more than re-certification gives ({', '.join(r.name for r in over)})"
        cert = fresh
    return cert, ""


def settings_of(cls: type, data: dict):
    """A settings dataclass from its ``dataclasses.asdict`` (nested settings rebuilt, lists as tuples)."""
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v, default = data[f.name], getattr(cls(), f.name)
        if isinstance(v, dict) and dataclasses.is_dataclass(default):
            v = settings_of(type(default), v)
        elif isinstance(v, list):
            v = tuple(v)
        values[f.name] = v
    return cls(**values)


def recertify(ckpt, cert: Certificate) -> Certificate:
    """The checkpoint's closed loop certified afresh with the certificate's recorded settings."""
    from certify.api import CertifySettings, certify
    from certify.margins import MarginSettings

    ident = cert.identity
    recorded = dict(ident.get("settings") or {})
    margins = recorded.pop("margins", None)
    settings = settings_of(CertifySettings, recorded)
    settings = dataclasses.replace(settings, margins=None if margins is None else settings_of(MarginSettings, margins))
    return certify(ckpt.V, ckpt.pi, ckpt.system, ident["xi"], box=ident.get("box"), time=ident.get("time", "continuous"),
                   dt=ident.get("dt"), D=ckpt.D, settings=settings)


if __name__ == "__main__":
    sys.exit(main())
