"""How far the proven core's bound is from the truth it bounds (issue 13: what limits the UAV).

The core (certify.search.core) proves lambda_max(T^T (P Df(x) + Df(x)^T P) T) < 0 for every x of the
ellipsoid E_c = {x^T P x <= c}, in the congruence T = (-N_0)^(-1/2), N_0 = P Df(0) + Df(0)^T P, so
that the condition reads -1 + (deviation of Df(x) from Df(0)) < 0. This script measures, for a
plant's LQR checkpoint (float64, autograd; none of it is a proof):

- the true worst deviation over E_c: lambda_max found by gradient ascent from 256 random starts
  (a lower bound on the sup), at several levels c;
- its first-order part sum_k x_k H_k(0): the exact sup over the unit ball of lambda_max(sum_j z_j S'_j)
  (ascent again) against the bound the core uses (min of the Frobenius and Cauchy-Schwarz norms);
- its second-order part Df(x) - Df(0) - sum_k x_k H_k(0): its largest norm found (ascent), against
  the bound of the core's Taylor rule on the one box around E_c (|Z + Z^T| in
  certify.search.core._congruence_rate), with plain and with centred jets (certify.bounds.jets.centred).

  python benchmarks/core_gap.py [--plant uav] [--levels 0.0087 0.02 0.069] [--starts 256]
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib

import numpy as np
import torch

import certify.search.core as core
from certify.api import closed_loop
from certify.bounds.intervals import Interval
from certify.bounds.quadratic import quadratic_form

ROOT = pathlib.Path(__file__).resolve().parent.parent


def ascend(fn, n: int, starts: int, steps: int, seed: int) -> float:
    """max of fn(z) over |z| <= 1 (z scaled back into the ball), by Adam from random starts."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(starts, n, generator=g, dtype=torch.float64)
    z = (z / z.norm(dim=1, keepdim=True)).requires_grad_(True)
    opt = torch.optim.Adam([z], lr=0.05)
    for _ in range(steps):
        val = fn(z / torch.clamp(z.norm(dim=1, keepdim=True), min=1.0))
        opt.zero_grad()
        (-val.sum()).backward()
        opt.step()
    with torch.no_grad():
        return float(fn(z / torch.clamp(z.norm(dim=1, keepdim=True), min=1.0)).max())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plant", default="uav", choices=["uav", "car", "pvtol"])
    p.add_argument("--levels", nargs="+", type=float, default=[0.0087, 0.02, 0.069])
    p.add_argument("--starts", type=int, default=256)
    p.add_argument("--steps", type=int, default=150)
    args = p.parse_args()
    torch.set_num_threads(1)
    from train.checkpoint import load  # a benchmark may read checkpoints, like the CLIs

    ck = load(ROOT / "results" / "certificates" / f"{args.plant}_lqr.pt")
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    Q = quadratic_form(cl)
    P = 0.5 * (Q.S + Q.S.T)
    n = P.shape[0]
    L = np.linalg.cholesky(np.linalg.inv(P))
    f1 = lambda y: cl.f64(y.unsqueeze(0)).squeeze(0)  # noqa: E731
    jac = torch.func.vmap(torch.func.jacrev(f1))
    zero = torch.zeros(n, dtype=torch.float64)
    J0 = torch.func.jacrev(f1)(zero)
    H0 = torch.func.jacrev(torch.func.jacrev(f1))(zero)  # (o, j, k)
    Pt, Lt = torch.as_tensor(P), torch.as_tensor(L)
    N0 = (Pt @ J0 + J0.T @ Pt).numpy()
    w, U = np.linalg.eigh(-N0)
    T = torch.as_tensor(U @ np.diag(w ** -0.5) @ U.T)
    C, scale = core.ellipsoid_factor(P)
    # the first-order part per unit radius: S'_j = sum_k C_kj S_k, S_k = sym(T^T P H_k(0) T)
    Yk = torch.einsum("io,ojk,jm->kim", T @ Pt, H0, T)
    Sp = torch.einsum("kj,kim->jim", C, Yk + Yk.transpose(1, 2))
    lin_true = ascend(lambda z: torch.linalg.eigvalsh(torch.einsum("bj,jim->bim", z, Sp))[:, -1], n, args.starts,
                      2 * args.steps, 1)
    lin_bound = float(core._linear_map_norm((Yk + Yk.transpose(1, 2)).unsqueeze(0), C)[0])
    for c in args.levels:
        r = math.sqrt(c * scale)

        def worst(z, c=c):
            J = jac((z * math.sqrt(c)) @ Lt.T)
            return torch.linalg.eigvalsh(T @ (Pt @ J + J.transpose(1, 2) @ Pt) @ T)[:, -1]

        def second(z, c=c):
            x = (z * math.sqrt(c)) @ Lt.T
            E = jac(x) - J0 - torch.einsum("ojk,bk->boj", H0, x)
            return torch.linalg.matrix_norm(T @ (Pt @ E + E.transpose(1, 2) @ Pt) @ T, 2)

        half = torch.as_tensor(np.sqrt(c * np.diag(np.linalg.inv(P))) * (1 + 1e-6))
        X = Interval(-half.unsqueeze(0), half.unsqueeze(0))
        refine = core.ellipsoid_refinement(cl, P, c)
        zs = {}
        orig = core._congruence_rate

        def spy(T_, K, Z, s=0.0):
            zs["Z"] = float(core._norm2_bound(Z + Z.transpose(-1, -2))[0])
            return orig(T_, K, Z, s)

        core._congruence_rate = spy
        try:
            rates = {}
            for cen in (False, True):
                rates[cen] = float(core._gamma_continuous_taylor(cl, X, Pt, c, refine, (C, scale), cen)[0])
                zs[cen] = zs["Z"]
        finally:
            core._congruence_rate = orig
        row = {"plant": args.plant, "c": c, "worst_true": ascend(worst, n, args.starts, args.steps, 0),
               "first_order_true": lin_true * r, "first_order_bound": lin_bound * r,
               "second_order_true": ascend(second, n, args.starts, args.steps, 2),
               "second_order_bound_plain": zs[False], "second_order_bound_centred": zs[True],
               "one_box_rate_plain": rates[False], "one_box_rate_centred": rates[True]}
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
