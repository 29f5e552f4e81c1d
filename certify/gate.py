"""python -m certify.gate: fail when a candidate certificate is weaker than the baseline.

Example:
  python -m certify.gate --baseline configs/ci/baseline.json --candidate cert.json --tolerance 0.02
A regression is: the certified volume fraction or the certified rho below (1 - tolerance) x the
baseline's (relative), or any baseline figure whose evidence level dropped in the candidate
(verified > sampled > undecided > falsified) or that the candidate lacks. ``--check`` first replays
the candidate's stored proof with ``certify.check`` (optionally against ``--ckpt``) and fails unless
it is ``valid``. Exit 0: no regression; 1: regression or a candidate whose proof does not check (the
output says which); 2: bad input.

With ``--check`` the gate relies only on what the check re-derived (:func:`rely`), not on the
candidate's word: a verified figure counts at the value the check re-derived (``Report.rederived``);
one it did not re-derive is not relied on (it fails the gate, named "not re-derived by the
check", whether or not it is guarded or the baseline holds it). The guarded sampled figure
``roa.volume_fraction`` is re-sampled by the gate (:func:`resample`: the candidate's checkpoint V,
as certify.check rebuilds it, at the re-derived rho on ``identity.box``; ``--sample-seed``, at least
``MIN_SAMPLES`` states, Clopper-Pearson at the figure's confidence); a stated value whose interval
misses the re-sampled one is forged and fails, and the re-sampled value is what is compared with
the baseline's (re-sampled at the same states from the baseline's own checkpoint when that loads,
else its stated value). Where the candidate's checkpoint cannot be re-sampled the fraction is not
guarded, and the gate says so. Without ``--check`` the figures are compared as stated.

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
import re
import sys
import tempfile
from dataclasses import dataclass, field

import numpy as np

from adaptcert.plumbing import UsageError, add_common_arguments, make_parser, run_main
from certify.certificate import Certificate, CertificateError, Evidence, Figure, Name, load_certificate

#: figures whose value must not shrink (larger is better)
GUARDED = Name.GUARDED
#: the gate's own seed for re-sampling sampled figures (``--sample-seed``), and its least sample count
SAMPLE_SEED = 0
MIN_SAMPLES = 20000


@dataclass
class Row:
    name: str
    base_value: object
    cand_value: object
    base_evidence: Evidence | None
    cand_evidence: Evidence | None
    problem: str  # "" when fine

    def cells(self) -> list[str]:
        ev = [e.value if e else "missing" for e in (self.base_evidence, self.cand_evidence)]
        return [self.name, _fmt(self.base_value), _fmt(self.cand_value), _change(self.base_value, self.cand_value),
                f"{ev[0]} -> {ev[1]}", self.problem or "ok"]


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


def compare(base: Certificate, cand: Certificate, tolerance: float = 0.02, guarded: tuple = GUARDED) -> list[Row]:
    """One row per baseline figure, with the regression it shows ("" if none); the values of the
    ``guarded`` figures must not shrink."""
    rows = []
    for name, bf in base.figures.items():
        cf = cand.figures.get(name)
        if cf is None:
            rows.append(Row(name, bf.value, None, bf.evidence, None, "missing in candidate"))
            continue
        problem = ""
        if cf.evidence.rank < bf.evidence.rank:
            problem = f"evidence dropped ({bf.evidence.value} -> {cf.evidence.value})"
        if name in guarded:
            bv, cv = bf.value, cf.value
            if isinstance(bv, (int, float)) and bv > 0:
                if not isinstance(cv, (int, float)) or not math.isfinite(cv):
                    problem = problem or "no value in candidate"
                elif cv < (1.0 - tolerance) * bv:
                    problem = (problem + "; " if problem else "") + f"shrank beyond tolerance {tolerance:g}"
        rows.append(Row(name, bf.value, cf.value, bf.evidence, cf.evidence, problem))
    return rows


# ---- what the gate relies on in a checked candidate ---------------------------------------------
@dataclass
class Reliance:
    """The candidate as the gate relies on it after certify.check replayed it (:func:`rely`)."""

    #: the candidate with re-derived values, the re-sampled fraction, figures not re-derived as undecided
    cand: Certificate
    #: the baseline, its sampled guarded figure re-sampled at the same states where its checkpoint loads
    base: Certificate
    #: the guarded figures whose values are compared (a fraction that cannot be re-sampled is not)
    guarded: tuple
    problems: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


#: certify.check's report lines, read where its Report has no ``rederived`` (:func:`rederived_of`)
_CHECKED = re.compile(r"checked  ([\w.]+)")
_NAME = re.compile(r"([\w.]+)")
_WEAKER = re.compile(r"([\w.]+) = \S+ \(the checker's own, (?:slightly )?wider bounds prove ([-+0-9.eE]+|inf)\b")


def _number(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def rederived_of(rep, cand: Certificate) -> tuple[dict[str, float], bool]:
    """The verified figures the check re-derived in this run, with their values, and whether they
    were read from the report's lines: ``rep.rederived`` where the checker reports it; otherwise
    (a checker without it) a figure of a ``checked`` line that no ``not re-checked`` entry names, at
    its stated value; one the checker re-proves only more weakly, at the checker's value; and, the
    report being ``valid``, roa.rho and roa.rho0 (a valid report rests on no unchecked claim of rho)."""
    got = getattr(rep, "rederived", None)
    if got is not None:
        return {str(k): v for k, v in dict(got).items()}, False
    if rep.status != "valid":
        return {}, True
    verified = {k for k, f in cand.figures.items() if f.evidence is Evidence.VERIFIED}
    unchecked = {m.group(1) for u in rep.unchecked if (m := _NAME.match(u))}
    out: dict[str, float] = {}
    for line in rep.lines:
        m = _CHECKED.match(line)
        if m and m.group(1) in verified and m.group(1) not in unchecked:
            out[m.group(1)] = cand.value(m.group(1))
    for u in rep.unchecked:
        m = _WEAKER.match(u)
        if m and m.group(1) in verified:
            out[m.group(1)] = float(m.group(2))
    for name in (Name.RHO, Name.RHO0):
        if name in verified and name not in unchecked:
            out[name] = cand.value(name)
    return out, True


def level_sampler(cert: Certificate, cert_path: str | pathlib.Path, ckpt: str | None):
    """V of the certificate as certify.check rebuilds it (:func:`certify.check.load_loop`: its
    checkpoint, refused when the sha256 is not the certificate's; the quadratic V of
    ``identity.lyapunov`` where it holds one), as a function of states (N, n) to upper bounds of V
    (the checker's outward-rounded arithmetic); UsageError when it cannot be rebuilt."""
    from certify.check import load_loop
    from certify.check_arith import Iv, Jet

    loop = load_loop(cert, pathlib.Path(cert_path), ckpt)

    def V(x: np.ndarray) -> np.ndarray:
        out = np.empty(x.shape[0])
        for i in range(0, x.shape[0], 4096):
            part = x[i:i + 4096]
            out[i:i + part.shape[0]] = np.broadcast_to(loop.V(Jet(Iv(part))).v.hi, (part.shape[0],))
        return out

    return V


def resample(V, box, rho: float, n: int, beta: float, seed: int):
    """The fraction of n uniform states of ``box`` (the gate's generator at ``seed``) with V <= rho,
    with its Clopper-Pearson interval at confidence 1 - beta (:class:`certify.roa.Fraction`). The
    same seed, n and dimension give the same states (scaled to each box)."""
    from certify.roa import clopper_pearson

    lo, hi = (np.asarray(b, dtype=np.float64).reshape(-1) for b in box)
    u = np.random.default_rng(seed).random((n, lo.size))
    v = V(lo + (hi - lo) * u)
    return clopper_pearson(int(np.count_nonzero(v <= rho)), n, beta)


def _stated_interval(f):
    """The Clopper-Pearson interval of a stated fraction (value, n, beta); None when it is not one."""
    from certify.roa import clopper_pearson

    n, beta = f.n, f.beta
    if not (isinstance(n, int) and not isinstance(n, bool) and n > 0 and _number(f.value) and 0.0 <= f.value <= 1.0
            and _number(beta) and 0.0 < beta < 1.0):
        return None
    return clopper_pearson(int(round(f.value * n)), n, float(beta))


def rely(base: Certificate, cand: Certificate, rep, cand_V, base_V, seed: int = SAMPLE_SEED) -> Reliance:
    """What the gate may rely on in ``cand``, replayed by certify.check into ``rep`` (``valid``).

    Every verified figure counts at the value the check re-derived (:func:`rederived_of`); one it did
    not re-derive is not relied on: it counts as undecided and is a problem, named (whether or not it
    is guarded or the baseline holds it: a verified claim nothing re-derived, such as figures pasted
    from another certificate, does not pass); a guarded one stated above its re-derived value is a
    problem. ``roa.volume_fraction`` is re-sampled with ``cand_V`` (:func:`level_sampler`, or the
    reason it could not be built: then it is not guarded) at the re-derived rho; the stated value is
    forged (a problem) when its own interval misses the re-sampled one, and the re-sampled value is
    compared with the baseline's, re-sampled at the same states with ``base_V`` and the baseline's rho
    where that loads (else the baseline's stated value)."""
    rederived, inferred = rederived_of(rep, cand)
    figs, problems, notes = dict(cand.figures), {}, []
    base_figs, guarded = dict(base.figures), tuple(GUARDED)
    if inferred:
        notes.append("note: this certify.check reports no re-derived figures (Report.rederived); the gate reads them "
                     "from its 'checked' lines")
    ignored = []
    for name, f in cand.figures.items():
        if f.evidence is not Evidence.VERIFIED:
            continue
        if name not in rederived:
            ignored.append(name)
            figs[name] = Figure(f.value, Evidence.UNDECIDED, f"{f.method} [verified, not re-derived by the check]",
                                extra=dict(f.extra))
            problems[name] = "verified in the candidate, not re-derived by the check (not relied on)"
            continue
        r = rederived[name]
        if _number(f.value) and _number(r) and r != f.value:
            if name in GUARDED and not r >= f.value:
                problems[name] = f"stated {f.value:.9g}, the check re-derived {r:.9g}"
            figs[name] = dataclasses.replace(f, value=float(r))
    if ignored:
        notes.append(f"note: not relied on (verified in the candidate, not re-derived by the check): {', '.join(ignored)}")
    vf = cand.figure(Name.VOLUME)
    if vf is not None and vf.evidence is Evidence.SAMPLED:
        rho = rederived.get(Name.RHO)
        stated = _stated_interval(vf)
        if not _number(rho):
            problems.setdefault(Name.VOLUME, "not re-sampled: the check re-derived no rho")
        elif stated is None:
            problems[Name.VOLUME] = "the stated figure is not a sampled fraction (value in [0, 1], n, beta)"
        elif isinstance(cand_V, str):
            guarded = tuple(g for g in guarded if g != Name.VOLUME)
            notes.append(f"note: {Name.VOLUME} is not guarded: the candidate's V cannot be re-sampled ({cand_V})")
        else:
            bf = base.figure(Name.VOLUME)
            n = max(MIN_SAMPLES, vf.n, bf.n if bf is not None and isinstance(bf.n, int) else 0)
            fr = resample(cand_V, cand.identity["box"], float(rho), n, stated.beta, seed)
            how = (f"re-sampled by the gate: {round(fr.value * n)}/{n} states (seed {seed}) with V <= rho = {float(rho):.6g}, "
                   f"Clopper-Pearson [{fr.low:.4g}, {fr.high:.4g}] at confidence {1 - fr.beta:g}")
            notes.append(f"note: {Name.VOLUME}: {how}; stated {vf.value:.6g} (n = {vf.n}, [{stated.low:.4g}, {stated.high:.4g}])")
            if stated.high < fr.low or stated.low > fr.high:
                problems[Name.VOLUME] = (f"stated {vf.value:.6g} (n = {vf.n}) is outside the re-sampled interval "
                                         f"[{fr.low:.4g}, {fr.high:.4g}] (a forged figure)")
            figs[Name.VOLUME] = Figure.sampled(fr.value, how, n, fr.beta, ci=[fr.low, fr.high], confidence=1 - fr.beta)
            brho = base.value(Name.RHO) if base.evidence(Name.RHO) is Evidence.VERIFIED else None
            if bf is not None and bf.evidence is Evidence.SAMPLED and _number(brho) and not isinstance(base_V, str):
                bfr = resample(base_V, base.identity.get("box") or cand.identity["box"], float(brho), n, fr.beta, seed)
                base_figs[Name.VOLUME] = dataclasses.replace(bf, value=bfr.value)
                notes.append(f"note: {Name.VOLUME}: the baseline re-sampled at the same states (its V, rho = {float(brho):.6g}): "
                             f"{bfr.value:.6g} (stated {bf.value:.6g})")
            elif bf is not None:
                why = base_V if isinstance(base_V, str) else "no verified rho or sampled fraction"
                notes.append(f"note: {Name.VOLUME}: compared with the baseline's stated value (not re-sampled: {why})")
    return Reliance(dataclasses.replace(cand, figures=figs), dataclasses.replace(base, figures=base_figs), guarded,
                    problems, notes)


def _merge(rows: list[Row], rel: Reliance) -> list[Row]:
    """The comparison's rows with the problems of :func:`rely` (a row of its own where the baseline lacks the figure)."""
    by = {r.name: r for r in rows}
    for name, why in rel.problems.items():
        if name in by:
            by[name].problem = why + (f"; {by[name].problem}" if by[name].problem else "")
        else:
            cf = rel.cand.figure(name)
            rows.append(Row(name, None, cf.value if cf else None, None, cf.evidence if cf else None, why))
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
    p.add_argument("--sample-seed", type=int, default=SAMPLE_SEED, metavar="N",
                   help=f"with --check: the seed of the gate's re-sampling of {Name.VOLUME} (default {SAMPLE_SEED})")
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
    rep = cand_V = None
    if is_checkpoint(args.candidate):
        cand, problem, rep = embedded(args, base)
        if problem:
            print(f"gate: FAIL ({problem})")
            return 1
        if rep is not None:
            cand_V = _sampler(cand, args.candidate, args.candidate)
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
        cand_V = _sampler(cand, args.candidate, args.ckpt)
    bs, cs = base.identity.get("system"), cand.identity.get("system")
    if bs != cs:
        raise CertificateError(f"the certificates are for different systems ({bs} vs {cs})")
    notes = []
    for key in ("xi", "time", "box"):
        if base.identity.get(key) != cand.identity.get(key):
            notes.append(f"note: {key} differs ({base.identity.get(key)} vs {cand.identity.get(key)})")
    rel = None
    if rep is not None:  # --check (a re-certified candidate is the gate's own: rep is None then)
        rel = rely(base, cand, rep, cand_V, _sampler(base, args.baseline, None), args.sample_seed)
        rows = _merge(compare(rel.base, rel.cand, args.tolerance, rel.guarded), rel)
        notes += rel.notes
    else:
        rows = compare(base, cand, args.tolerance)
        if not args.recertify:
            notes.append("note: the candidate's figures are compared as stated (no --check)")
    print(table(rows))
    for n in notes:
        print(n)
    bad = [r for r in rows if r.problem]
    if bad:
        print(f"gate: FAIL ({len(bad)} regression(s): {', '.join(r.name for r in bad)})")
        return 1
    print("gate: pass")
    return 0


def _sampler(cert: Certificate, cert_path: str, ckpt: str | None):
    """:func:`level_sampler`, or why it cannot be built (a string)."""
    try:
        return level_sampler(cert, cert_path, ckpt)
    except (UsageError, OSError, ValueError, KeyError, TypeError) as err:
        return str(err).splitlines()[0] if str(err) else type(err).__name__


def is_checkpoint(path: str) -> bool:
    """A torch checkpoint (a zip archive) rather than a JSON certificate."""
    try:
        with open(path, "rb") as fh:
            return fh.read(4) == b"PK\x03\x04"
    except OSError:
        return False


def embedded(args: argparse.Namespace, base: Certificate) -> tuple[Certificate, str, object]:
    """The candidate checkpoint's certificate, checked as the options ask; (certificate, problem,
    report) with problem "" when it may be compared and report certify.check's (``--check``; None
    otherwise, and for a re-certified candidate: its figures are the gate's own)."""
    from train.checkpoint import StaleCertificate, embedded_certificate, load  # a command may read checkpoints

    if args.ckpt:
        raise CertificateError("--ckpt is for a JSON candidate; a checkpoint candidate is its own checkpoint")
    ckpt = load(args.candidate)
    try:
        document, proof = embedded_certificate(ckpt)
    except StaleCertificate as err:
        return None, str(err), None
    cert = Certificate.from_document(document, f"{args.candidate} (embedded certificate)")
    print(f"embedded certificate bound to the checkpoint's V and pi (model sha256 {ckpt.meta['certificate']['model_sha256'][:12]}...)")
    rep = None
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
            return cert, f"the candidate's embedded proof is {rep.status}", rep
    if args.recertify:
        fresh = recertify(ckpt, cert)
        over = [r for r in compare(cert, fresh, args.tolerance) if r.problem]
        print("re-certified; the embedded certificate against the fresh one:")
        print(table(compare(cert, fresh, args.tolerance)))
        if over:
            return fresh, f"the embedded certificate claims more than re-certification gives ({', '.join(r.name for r in over)})", None
        cert, rep = fresh, None
    return cert, "", rep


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
