"""python -m train.adapt: adapt a checkpoint to a new task with K' D-learning iterations.

Example:
  python -m train.adapt --ckpt meta.pt --xi m=3,L=1,b=1 --iterations 5 --out adapted.pt
The same command fine-tunes a D-learning checkpoint (transfer-and-finetune).

With --certify (train/certified.py) every iteration is followed by certification of the closed
loop, and a step is kept only if the certified volume fraction of the box does not shrink (the
best of the candidate V's: the previous, the adapted and the refitted one); the adapted checkpoint
carries its certificate (``python -m certify.gate --candidate adapted.pt`` checks it):
  python -m train.adapt --ckpt meta.pt --xi m=3,L=1,b=1 --iterations 5 --certify --out adapted.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

from train import learn
from train.certified import CANDIDATES, CertifiedSettings, Certifier, Verdict, certified_adapt
from train.checkpoint import Checkpoint, embedded_certificate, load, model_sha256
from adaptcert.plumbing import UsageError, add_common_arguments, check_number, check_output, make_parser, sha256
from train.cli import main_guard, parse_xi, warn_xi, write_record
from train.settings import apply_overrides, to_dict


def certify_settings(seed: int = 0, quick: bool = True, budget: float = 45.0, no_core: bool = False,
                     no_time_limits: bool = False, margins: bool = False):
    """The CertifySettings ``python -m certify.run`` uses for the same options (``--quick`` by
    default, Proposition 2 off unless ``margins``)."""
    from certify.run import build_parser, settings_from_args

    argv = ["--ckpt", "-", "--out", "-", "--seed", str(seed), "--budget", str(budget)]
    argv += [flag for flag, on in (("--quick", quick), ("--no-time-limits", no_time_limits), ("--no-core", no_core),
                                   ("--no-margins", not margins)) if on]
    return settings_from_args(build_parser().parse_args(argv))  # certify.run's own defaults for every other option


def verdict_of(cert) -> Verdict:
    """What certified adaptation reads from a :class:`certify.Certificate`."""
    from certify.certificate.document import Name

    vol = cert.value(Name.VOLUME)
    states = []
    for c in cert.counterexamples:
        x = c.get("x")
        if isinstance(x, list) and x and all(isinstance(v, (int, float)) for v in x):
            states.append([float(v) for v in x])
    figures = {"rho": cert.value(Name.RHO), "rho_evidence": cert.evidence(Name.RHO).value,
               "empirical_fraction": cert.value(Name.EMPIRICAL), "seconds": cert.identity.get("wall_time")}
    return Verdict(float(vol) if isinstance(vol, (int, float)) else 0.0, states, cert.document, cert.proof_arrays, figures)


def certifier(settings) -> Certifier:
    """certify.certify on a checkpoint's V and pi (its xi, continuous time, the system's box and
    input bounds) as a :data:`train.certified.Certifier`; the certificate names the checkpoint by
    its model sha256."""
    from certify.api import certify

    def run(ck: Checkpoint) -> Verdict:
        cert = certify(ck.V, ck.pi, ck.system, ck.xi, D=ck.D, settings=settings)
        cert.identity["checkpoint"] = {"model_sha256": model_sha256(ck), "method": ck.meta.get("method")}
        return verdict_of(cert)

    return run


def build_parser() -> argparse.ArgumentParser:
    p = make_parser("python -m train.adapt", __doc__)
    p.add_argument("--ckpt", required=True, help="checkpoint to start from (meta or D-learning)")
    p.add_argument("--xi", required=True, metavar="NAME=VALUE,...", help="the new task's parameters (others nominal)")
    p.add_argument("--iterations", type=int, default=5, help="D-learning iterations K', >= 0 (default 5)")
    p.add_argument("--out", required=True, help="adapted checkpoint to write")
    p.add_argument("--seed", type=int, default=0, help="random seed of the adaptation data, >= 0 (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting of the checkpoint's, e.g. --set dlearning.d_steps=500")
    c = p.add_argument_group("certified adaptation")
    c.add_argument("--certify", action="store_true", help="keep a step only if the certified region does not shrink")
    c.add_argument("--certify-full", action="store_true", help="certify.run's default sizes instead of its --quick preset")
    c.add_argument("--certify-budget", type=float, default=45.0, metavar="S", help="seconds for each rho bisection, > 0 (default 45)")
    c.add_argument("--certify-no-core", action="store_true", help="rho0 from the LMI ellipsoid only (faster)")
    c.add_argument("--certify-no-time-limits", action="store_true", help="budgets by box and step counts only (deterministic)")
    c.add_argument("--certify-margins", action="store_true", help="also Proposition 2's margins in each certificate (slower)")
    c.add_argument("--candidates", default=",".join(CANDIDATES), metavar="NAME,...",
                   help=f"candidate V's, from {', '.join(CANDIDATES)} (default all; ties go to the first)")
    c.add_argument("--refit-steps", type=int, metavar="N", help="Adam steps on L_V of the refit candidate (default dlearning.v_steps)")
    c.add_argument("--witness-copies", type=int, default=16, metavar="N",
                   help="training states per counterexample: itself and N-1 neighbours, >= 1 (default 16)")
    c.add_argument("--cert-out", metavar="PATH", help="also write the final certificate as a file (JSON and its proof)")
    add_common_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return main_guard(lambda: _run(args), args.threads)


CERTIFY_ONLY = ("certify_full", "certify_no_core", "certify_no_time_limits", "certify_margins", "refit_steps", "cert_out")


def certified_options(args: argparse.Namespace) -> CertifiedSettings:
    """The --certify options checked (UsageError naming the option)."""
    given = [name for name in CERTIFY_ONLY if getattr(args, name) not in (None, False)]
    if not args.certify and given:
        raise UsageError(f"--{given[0].replace('_', '-')} needs --certify")
    check_number("--certify-budget", args.certify_budget, 0, strict=True)
    check_number("--witness-copies", args.witness_copies, 1)
    if args.refit_steps is not None:
        check_number("--refit-steps", args.refit_steps, 0)
    names = tuple(n.strip() for n in args.candidates.split(",") if n.strip())
    if not names or set(names) - set(CANDIDATES) or len(set(names)) != len(names):
        raise UsageError(f"--candidates must name distinct ones of {', '.join(CANDIDATES)}; got {args.candidates!r}")
    return CertifiedSettings(candidates=names, refit_steps=args.refit_steps, witness_copies=args.witness_copies)


def _run(args: argparse.Namespace) -> int:
    out = check_output(args.out)
    cert_out = check_output(args.cert_out) if args.cert_out else None
    check_number("--iterations", args.iterations, 0)
    check_number("--seed", args.seed, 0)
    options = certified_options(args)
    given_xi = parse_xi(args.xi)  # its form before the file; its names and values against the plant after
    ckpt = load(args.ckpt)
    xi = ckpt.system.xi(**given_xi)
    _, base = learn.family_of(ckpt)
    settings = apply_overrides(dataclasses.replace(base, seed=args.seed), args.overrides)
    warn_xi(ckpt.system, given_xi)
    t0 = time.perf_counter()
    if args.certify:
        cs = certify_settings(args.seed, quick=not args.certify_full, budget=args.certify_budget, no_core=args.certify_no_core,
                              no_time_limits=args.certify_no_time_limits, margins=args.certify_margins)
        say = None if args.no_progress else (lambda m: print(f"[{time.perf_counter() - t0:6.1f} s] {m}", file=sys.stderr, flush=True))
        adapted = certified_adapt(ckpt, xi, args.iterations, certifier(cs), args.seed, settings, options, progress=say)
    else:
        adapted = learn.adapt(ckpt, xi, args.iterations, args.seed, settings, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    adapted.meta["wall_seconds"] = wall
    adapted.save(out)
    record = {"command": "train.adapt", "source": str(args.ckpt), "source_sha256": ckpt.meta["sha256"],
              "xi": dict(zip(ckpt.system.params.names, xi.tolist())), "iterations": args.iterations,
              "seed": args.seed, "wall_seconds": wall, "settings": to_dict(settings)}
    if args.certify:
        record["certified_adaptation"] = adapted.meta["certified_adaptation"]
    write_record(out, record)
    print(f"wrote {out} ({ckpt.system.name}, {args.iterations} iterations from {ckpt.meta.get('method')}, {wall:.1f} s)")
    if args.certify:
        log = adapted.meta["certified_adaptation"]
        steps = " -> ".join(f"{r['volume_fraction']:.4g}" for r in log)
        print(f"certified volume fraction {steps}; "
              f"{sum(not r['kept'] for r in log)} of {args.iterations} steps rejected")
        if cert_out is not None:
            write_certificate(adapted, cert_out, args.out)
            print(f"wrote {cert_out}")
    return 0


def write_certificate(adapted, path, ckpt_path) -> None:
    """The embedded certificate as a file (with its proof file), naming the written checkpoint."""
    from certify.certificate.document import Certificate

    saved = load(ckpt_path)
    document, proof = embedded_certificate(saved)
    cert = Certificate.from_document(document)
    cert.proof_arrays = proof or None
    cert.identity["checkpoint"] = {**(cert.identity.get("checkpoint") or {}), "path": str(ckpt_path),
                                   "sha256": sha256(ckpt_path)}
    cert.save(path)


if __name__ == "__main__":
    sys.exit(main())
