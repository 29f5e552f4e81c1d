"""The shell proof's certified level per LQR checkpoint, with a Monte Carlo audit; one JSON line each.

For the car, UAV and PVTOL LQR checkpoints (results/certificates/{car,uav,pvtol}_lqr.pt), in
continuous time: the bisection of :func:`certify.search.roa.certified_level` (the face condition and, for
the decrease on {rho0 <= V <= rho}, the shell proof of :mod:`certify.search.shell`, no fallback to
branch-and-bound over x-boxes) between the committed certificate's rho0 (a verified figure: the
proven core's level) and its upper limit. Each line: the verified level, its ratio to the sampled
level and to the upper limit, the boxes and seconds of the last proven level, the bisection log,
and the audit: ``--audit`` states drawn uniformly from the certified set S = {x in box : V <= rho}
(uniform in the ellipsoid, kept in the box), simulated with RK4 on the true plant
(:func:`certify.search.roa.converges`); the fraction that stays in the box and converges.

  python benchmarks/shell_levels.py [--plants car uav pvtol] [--budget 300] [--level-limit 120] [--audit 300]

``--levels RHO ...`` proves each level on its own instead (face condition, then the shell proof over the
whole shell {rho0 <= V <= rho}, as a stack of shells of ratio <= ``--stack``; inf: one shell); ``--no-split`` turns off the saturation split of the shell bound
(certify.search.shell.sat), ``--no-centred`` the centred jets (certify.bounds.jets.centred) and ``--no-cubic`` the cubic curvature
bound (certify.search.cubic), for the figures before them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import pathlib
import time

import numpy as np
import torch

from adaptcert.plumbing import set_threads
from certify.api import closed_loop
from certify.search.bab import BaBSettings
from certify.search.decrease import Decrease
from certify.bounds.intervals import DTYPE
from certify.bounds.quadratic import quadratic_form
from certify.search.roa import RoASettings, certified_level, converges, region_boundary
from certify.search.shell import ShellProblem, ShellSettings, prove_stacked

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "results" / "certificates"


def plant(name: str):
    """(closed loop, committed certificate's figures) of the plant's LQR checkpoint."""
    from train.checkpoint import load  # a benchmark may read checkpoints, like the CLIs

    ck = load(DOCS / f"{name}_lqr.pt")
    cert = json.loads((DOCS / f"{name}_lqr.cert.json").read_text())
    return closed_loop(ck.V, ck.pi, ck.system, ck.xi), cert["figures"]


def audit(cl, rho: float, n: int, seed: int = 0) -> dict:
    """States uniform in {x^T S x <= rho} (kept in the box), RK4 on the true plant."""
    Q = quadratic_form(cl)
    g = torch.Generator().manual_seed(seed)
    d = cl.n_x
    L = np.linalg.cholesky(0.5 * (Q.S + Q.S.T))
    u = torch.randn(20 * n, d, generator=g, dtype=DTYPE)
    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(20 * n, 1, generator=g, dtype=DTYPE) ** (1.0 / d)
    x = torch.as_tensor(np.linalg.solve(L.T, (math.sqrt(rho) * u.numpy()).T).T)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    x = x[((x >= lo) & (x <= hi)).all(-1)][:n]
    ok = converges(cl, x)
    return {"audit_n": int(x.shape[0]), "audit_converged": float(ok.double().mean()) if x.shape[0] else None}


def run(name: str, args) -> dict:
    cl, figs = plant(name)
    prop = Decrease(cl)
    rho0 = float(figs["roa.rho0"]["value"])
    upper = float(figs["roa.rho_upper"]["value"])
    sampled = figs["roa.rho_sampled"]["value"]
    shell_cert = DOCS / f"{name}_lqr_shell.cert.json"  # its upper limit may be lower (face witnesses)
    upper_shell = json.loads(shell_cert.read_text())["figures"]["roa.rho_upper"]["value"] if shell_cert.exists() else None
    settings = RoASettings(bab=BaBSettings(time_limit=10.0, batch_size=4096, n_samples=2048), time_budget=args.budget,
                           max_bisections=args.bisections, gap_tol=args.gap,
                           shell=ShellSettings(time_limit=args.level_limit, max_boxes=args.max_boxes, fallback=False,
                                               split=not args.no_split, centred=not args.no_centred, cubic=not args.no_cubic,
                                               stack=args.stack, centred_probe=args.centred_probe))
    t0 = time.perf_counter()
    rho, dec, bnd, log, wits = certified_level(prop, rho0, upper, settings)
    wall = time.perf_counter() - t0
    row = {"plant": name, "time": "continuous", "rho0": rho0, "rho": rho, "rho_upper": upper, "rho_sampled": sampled,
           "ratio_sampled": rho / sampled if sampled else None, "ratio_upper": rho / upper,
           "rho_upper_shell_cert": upper_shell, "ratio_upper_shell_cert": rho / upper_shell if upper_shell else None,
           "split": not args.no_split, "centred": not args.no_centred, "cubic": not args.no_cubic,
           "rho_committed": figs["roa.rho"]["value"], "improved": rho > rho0,
           "n_boxes": None if dec is None else dec.n_boxes, "level_seconds": None if dec is None else dec.wall_time,
           "face_boxes": None if bnd is None else bnd.n_boxes, "seconds": wall, "bisection": log,
           "witnesses": [w.to_dict() for w in wits], "load_average": os.getloadavg()[0]}
    if args.audit > 0:
        row.update(audit(cl, rho, args.audit))
    return row


def levels(name: str, args) -> list[dict]:
    """``--levels``: each level on its own (no bisection): the face condition (certify.search.roa.region_boundary)
    and the shell proof of the decrease on the whole shell {rho0 <= V <= rho} (no fallback), with the
    audit where both are verified."""
    cl, figs = plant(name)
    prop = Decrease(cl)
    rho0 = float(figs["roa.rho0"]["value"])
    sampled = figs["roa.rho_sampled"]["value"]
    shell_cert = DOCS / f"{name}_lqr_shell.cert.json"
    upper = json.loads(shell_cert.read_text())["figures"]["roa.rho_upper"]["value"] if shell_cert.exists() else figs["roa.rho_upper"]["value"]
    sp = ShellProblem(prop, split=not args.no_split, centred=not args.no_centred, probe=args.centred_probe)
    rows = []
    for rho in args.levels:
        t0 = time.perf_counter()
        bnd = region_boundary(prop, rho, BaBSettings(time_limit=30.0, batch_size=4096, n_samples=2048), "invariant")
        tb = time.perf_counter() - t0
        res = prove_stacked(prop, rho, rho0, ShellSettings(time_limit=args.level_limit, max_boxes=args.max_boxes, fallback=False,
                                                           split=not args.no_split, centred=not args.no_centred,
                                                           cubic=not args.no_cubic, stack=args.stack, centred_probe=args.centred_probe),
                            record=True, problem=sp)
        rules = None if res.z_leaves is None else torch.bincount(res.z_leaves[2].long(), minlength=5).tolist()
        cub = res.cubic
        row = {"plant": name, "rho": rho, "rho0": rho0, "split": sp.split is not None, "centred": sp.centred,
               "cubic": None if cub is None else {"s1": cub.s1, "d_over_m": (cub.d / sp.m.numpy()).round(4).tolist(),
                                                  "proven_margin": cub.proven, "sos_seconds": cub.seconds},
               "faces": bnd.status,
               "face_seconds": tb, "decrease": res.status, "undecided_fraction": res.undecided_fraction,
               "n_boxes": res.n_boxes, "decrease_seconds": res.wall_time, "leaf_rules": rules, "stack": args.stack,
               "shells": [{"rho0": q.rho0, "rho": q.rho, "n_boxes": q.n_boxes, "seconds": q.wall_time} for q in res.parts]
               + [{"rho0": res.shell_rho0, "rho": res.rho, "status": res.status,
                   "n_boxes": res.n_boxes - sum(q.n_boxes for q in res.parts)}],  # (no lower level given: all boxes here)
               "ratio_upper": rho / upper, "rho_upper": upper, "ratio_sampled": rho / sampled if sampled else None,
               "load_average": os.getloadavg()[0], "date": f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}"}
        if args.audit > 0 and bnd.status == "verified" and res.status == "verified":
            row.update(audit(cl, rho, args.audit))
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plants", nargs="+", default=["car", "uav", "pvtol"], choices=["car", "uav", "pvtol"])
    p.add_argument("--budget", type=float, default=300.0, help="seconds of bisection per plant")
    p.add_argument("--level-limit", type=float, default=120.0, help="seconds of the shell proof per level")
    p.add_argument("--max-boxes", type=int, default=400_000)
    p.add_argument("--bisections", type=int, default=12)
    p.add_argument("--gap", type=float, default=0.02)
    p.add_argument("--audit", type=int, default=300)
    p.add_argument("--levels", type=float, nargs="+", help="prove these levels one by one instead of the bisection")
    p.add_argument("--no-split", action="store_true", help="the shell bound without the saturation split (as before)")
    p.add_argument("--no-centred", action="store_true", help="the shell's jets without the centred values (as before)")
    p.add_argument("--no-cubic", action="store_true", help="the shell bound without the cubic curvature bound (as before)")
    p.add_argument("--stack", type=float, default=ShellSettings().stack,
                   help="the largest ratio of one shell of the stack (certify.search.shell.prove_stacked; inf: one shell, as before)")
    p.add_argument("--centred-probe", action="store_true", help="decide the centred jets once by a probe of the first open boxes (as before)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default=str(ROOT / "results" / f"shell_levels_{datetime.date.today():%Y-%m-%d}.jsonl"))
    args = p.parse_args()
    set_threads(args.threads)
    lines = []
    for name in args.plants:
        if args.levels:
            lines += [json.dumps(r) for r in levels(name, args)]
            continue
        row = run(name, args)
        print(json.dumps({k: v for k, v in row.items() if k not in ("bisection", "witnesses")}), flush=True)
        lines.append(json.dumps(row))
    out = pathlib.Path(args.out)
    tmp = out.with_suffix(".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, out)


if __name__ == "__main__":
    main()
