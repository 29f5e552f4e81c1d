"""The shell proof with and without the third-order model (v) (certify.search.shell, ShellSettings.third) on the
Reptile-adapted UAV (tanh pi, V from its certificate's P) or an LQR checkpoint (``--plant uav``, ``car``,
``pvtol``: results/certificates/{plant}_lqr.pt with its own V): boxes, seconds and status per shell,
one JSON line each.

  python benchmarks/third_order.py [--plant uav-reptile] [--shells 0.0013,0.0015 0.0016644,0.0022627] [--time-limit 200] [--out F.jsonl]
  python benchmarks/third_order.py --plant uav --shells 0.0729127,0.0876647 0.0876647,0.1054013

The model (v) keeps f's Hessian at each box's centre as a quadratic form in dz and bounds only the
third-order remainder over the box (full third-derivative tensors; certify.bounds.jets third-order jets), where
the models (iii)/(iv) bound the Hessian over the whole box. By default on only for a curved pi
(certify.search.shell.pi_is_curved; ``certify.run --shell-third`` / ``--no-shell-third`` force it; certify.check
replays it); this script measures what it buys, and what it costs for an affine pi.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib

import torch

from adaptcert.plumbing import code_version, set_threads
from certify.api import closed_loop
from certify.search.decrease import Decrease
from certify.kernels.quadform import P_of_record
from certify.search.shell import ShellSettings, prove_shell

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "results" / "certificates"


def reptile_uav():
    """The Reptile-adapted UAV's closed loop with V = x^T P x from its committed certificate."""
    from train.checkpoint import load  # a benchmark may read checkpoints, like the CLIs
    from train.nets import QuadraticV

    ck = load(DOCS / "uav_reptile.pt")
    cert = json.loads((DOCS / "uav_reptile_lin.cert.json").read_text())
    P = P_of_record(cert["identity"]["lyapunov"], ck.system.n_x)
    return closed_loop(QuadraticV(torch.as_tensor(P, dtype=torch.float64)), ck.pi, ck.system, ck.xi)


def lqr(name: str):
    """The plant's committed LQR checkpoint's closed loop, with its own V."""
    from train.checkpoint import load

    ck = load(DOCS / f"{name}_lqr.pt")
    return closed_loop(ck.V, ck.pi, ck.system, ck.xi)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plant", default="uav-reptile", choices=["uav-reptile", "uav", "car", "pvtol"],
                    help="the Reptile-adapted UAV (default) or a plant's LQR checkpoint")
    ap.add_argument("--shells", nargs="+", default=["0.0013,0.0015", "0.0015,0.0017", "0.0016644,0.0022627"],
                    help="shells RHO0,RHO (default: %(default)s)")
    ap.add_argument("--time-limit", type=float, default=200.0, help="seconds per shell proof (default 200)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=pathlib.Path, help="also append the lines to this JSONL file")
    args = ap.parse_args(argv)
    try:
        shells = [tuple(float(v) for v in s.split(",")) for s in args.shells]
        if any(len(s) != 2 or not 0 < s[0] < s[1] for s in shells):
            raise ValueError
    except ValueError:
        ap.error("--shells takes RHO0,RHO pairs with 0 < RHO0 < RHO")
    set_threads(args.threads)
    prop = Decrease(reptile_uav() if args.plant == "uav-reptile" else lqr(args.plant))
    for rho0, rho in shells:
        for third in (False, True):
            st = ShellSettings(time_limit=args.time_limit, third=third, fallback=False)
            r = prove_shell(prop, rho, rho0, st)
            line = {"date": datetime.date.today().isoformat(), "plant": args.plant, "rho0": rho0, "rho": rho,
                    "third": third, "status": r.status, "n_boxes": r.n_boxes, "seconds": round(r.wall_time, 1),
                    "undecided": round(r.undecided_fraction, 4), "threads": args.threads,
                    "code": code_version()}
            print(json.dumps(line), flush=True)
            if args.out:
                with args.out.open("a") as fh:
                    fh.write(json.dumps(line) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
