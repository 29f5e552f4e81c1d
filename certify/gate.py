"""python -m certify.gate: fail when a candidate certificate is weaker than the baseline.

Example:
  python -m certify.gate --baseline configs/ci/baseline.json --candidate cert.json --tolerance 0.02
A regression is: the certified volume fraction or the certified rho below (1 - tolerance) x the
baseline's (relative), or any baseline figure whose evidence level dropped in the candidate
(verified > sampled > undecided > falsified) or that the candidate lacks. ``--check`` first replays
the candidate's stored proof with ``certify.check`` (optionally against ``--ckpt``) and fails unless
it is ``valid``. Exit 0: no regression; 1: regression or a candidate whose proof does not check (the
output says which); 2: bad input.
"""

from __future__ import annotations

import argparse
import math
import sys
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
    p.add_argument("--candidate", required=True, help="the certificate to check against it (JSON)")
    p.add_argument("--tolerance", type=float, default=0.02, help="relative shrink allowed, in [0, 1) (default 0.02)")
    p.add_argument("--check", action="store_true", help="replay the candidate's stored proof (certify.check) before comparing")
    p.add_argument("--ckpt", help="with --check: the candidate's checkpoint (default: the path it records)")
    add_common_arguments(p, progress=False)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_main(lambda: _gate(args), threads=args.threads)


def _gate(args: argparse.Namespace) -> int:
    """Compare the two certificates, print the table; 0 pass, 1 regression."""
    if not 0.0 <= args.tolerance < 1.0:  # (NaN fails too)
        raise CertificateError(f"--tolerance must be in [0, 1); got {args.tolerance}")
    base, cand = load_certificate(args.baseline), load_certificate(args.candidate)
    if args.check:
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


if __name__ == "__main__":
    sys.exit(main())
