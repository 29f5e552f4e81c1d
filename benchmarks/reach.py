"""Reach, then Lyapunov: the certified volume fraction with and without the reach boxes, beside
the simulated region, with a Monte Carlo audit of the reach boxes; one JSON line per checkpoint.

For each checkpoint: ``certify.run``'s default settings with ``--no-margins --no-time-limits --reach H``
(``certify.search.reach``), then 20000 uniform states of the box: the fraction in the certified set S, the
fraction in S or a reach box, the simulated fraction (``certify.search.roa.converges``: RK4 on the true
plant, stays in the box and ends within 0.3 of 0), and the audit: every sampled state of a reach box
simulated; the count that does not converge must be 0.

  python benchmarks/reach.py [--ckpt configs/ci/pendulum_adapted.pt ...] [--horizon 3] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import torch

from adaptcert.plumbing import set_threads
from certify.api import closed_loop, certify_loop
from certify.certificate.document import Name
from certify.search.roa import converges
from certify.run import build_parser, settings_from_args
from train.checkpoint import load

ROOT = pathlib.Path(__file__).resolve().parent.parent
DEFAULT = ["configs/ci/pendulum_adapted.pt", "results/sweep_pendulum/certificates/m3_L1_b1.pt", "lqr:pendulum:m=3,L=1,b=1"]


def _checkpoint(spec: str):
    if spec.startswith("lqr:"):
        from train import learn
        from train.settings import TrainSettings

        _, system, xi = spec.split(":")
        return learn.lqr_checkpoint(TrainSettings(system=system, xi={k: float(v) for k, v in (a.split("=") for a in xi.split(","))}))
    return load(ROOT / spec)


def run(spec: str, horizon: float, n: int) -> dict:
    ck = _checkpoint(spec)
    args = build_parser().parse_args(["--ckpt", "x", "--out", "x", "--no-margins", "--no-time-limits", "--reach", str(horizon)])
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    t0 = time.perf_counter()
    cert = certify_loop(cl, D=ck.D, settings=settings_from_args(args))
    wall = time.perf_counter() - t0
    rho = cert.value(Name.RHO)
    g = torch.Generator().manual_seed(0)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    x = lo + (hi - lo) * torch.rand(n, lo.numel(), generator=g, dtype=torch.float64)
    d = cert.details.get("reach") or {}
    blo = torch.tensor(d.get("lo") or [], dtype=torch.float64).reshape(-1, lo.numel())
    bhi = torch.tensor(d.get("hi") or [], dtype=torch.float64).reshape(-1, lo.numel())
    inR = ((x[:, None] >= blo) & (x[:, None] <= bhi)).all(-1).any(-1) if len(blo) else torch.zeros(n, dtype=torch.bool)
    with torch.no_grad():
        inS = cl.V64(x) <= rho if rho is not None else torch.zeros(n, dtype=torch.bool)
    sim = converges(cl, x)
    return {"checkpoint": spec, "rho": rho, "reach_boxes": cert.value(Name.REACH_BOXES),
            "reach_undecided": (cert.figure(Name.REACH_BOXES).get("undecided") if cert.figure(Name.REACH_BOXES) else None),
            "fraction_S": float(inS.double().mean()), "fraction_S_or_reach": float((inS | inR).double().mean()),
            "fraction_simulated": float(sim.double().mean()), "audit_states": int(inR.sum()),
            "audit_not_converging": int((inR & ~sim).sum()), "horizon": horizon,
            "reach_seconds": d.get("wall_time"), "certify_seconds": wall}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", nargs="+", default=DEFAULT, help="checkpoints, or lqr:SYSTEM:NAME=V,... (default: %(default)s)")
    p.add_argument("--horizon", type=float, default=3.0)
    p.add_argument("--samples", type=int, default=20000)
    p.add_argument("--out", help="append the JSON lines here")
    args = p.parse_args()
    set_threads(1)
    print(f"{'checkpoint':55s} {'rho':>8s} {'boxes':>6s} {'S':>6s} {'S+reach':>8s} {'simulated':>9s} {'audit':>10s} {'reach s':>8s}")
    for spec in args.ckpt:
        r = run(spec, args.horizon, args.samples)
        print(f"{spec:55s} {r['rho'] or 0:8.4g} {r['reach_boxes'] or 0:6d} {r['fraction_S']:6.3f} {r['fraction_S_or_reach']:8.3f} "
              f"{r['fraction_simulated']:9.3f} {r['audit_not_converging']:4d}/{r['audit_states']:<5d} {r['reach_seconds'] or 0:8.1f}",
              flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
