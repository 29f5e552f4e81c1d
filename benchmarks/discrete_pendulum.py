"""The discrete-time pendulum of the verification literature, certified with both region definitions.

    python benchmarks/discrete_pendulum.py [--quick]

Setting (Yang et al. 2024's pendulum): m = 0.15 kg, L = 0.5 m, b = 0.1, dt = 0.05 s (Euler),
|u| <= 6 N m, box |theta|, |theta_dot| <= 12. Controller: the discrete-time LQR of the Euler map
(Bryson weights on the box and the torque range), V = x^T S x its Riccati solution, both written
as plain modules. Prints one JSON line per region definition: the certified level, the smallest
level where that definition's claim fails (with the witness), their ratio, the certified volume
fraction, and the wall time.
"""

from __future__ import annotations

import json
import time

import numpy as np
import scipy.linalg as sla
import torch
from torch import nn

import systems
from certify import BaBSettings, CertifySettings, RoASettings, certify
from adaptcert.plumbing import Parser

XI = {"m": 0.15, "L": 0.5, "b": 0.1}
DT, U_MAX, X_MAX = 0.05, 6.0, 12.0
BOX = ([-X_MAX, -X_MAX], [X_MAX, X_MAX])
U_BOUNDS = ([-U_MAX], [U_MAX])


class Gain(nn.Module):
    """pi(x) = -K x."""

    def __init__(self, K: np.ndarray):
        super().__init__()
        self.register_buffer("K", torch.as_tensor(K, dtype=torch.float64))

    def forward(self, x):
        return -(x @ self.K.T)


class QuadV(nn.Module):
    """V(x) = x^T S x."""

    def __init__(self, S: np.ndarray):
        super().__init__()
        self.register_buffer("S", torch.as_tensor(S, dtype=torch.float64))

    def forward(self, x):
        return ((x @ self.S) * x).sum(-1)


def design() -> tuple[systems.System, torch.Tensor, Gain, QuadV]:
    """The discrete LQR of x+ = x + dt (A x + B u) at the benchmark's parameters."""
    s = systems.get("pendulum")
    xi = s.xi(**XI)
    A, B = (np.asarray(M, dtype=np.float64) for M in s.linearize(xi))
    Ad, Bd = np.eye(2) + DT * A, DT * B
    Q, R = np.diag([1.0 / X_MAX**2] * 2), np.diag([1.0 / U_MAX**2])
    S = sla.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    return s, xi, Gain(K), QuadV(S / S.max())  # scaled: levels of order 1


def settings(region: str, quick: bool) -> CertifySettings:
    bab = BaBSettings(time_limit=1e9, max_boxes=400_000 if quick else 2_000_000, batch_size=4096, n_samples=2048)
    roa = RoASettings(bab=bab, region=region, time_budget=1e9, gap_tol=0.002, max_bisections=12 if quick else 16,
                      volume_samples=20000, sim_samples=200)
    return CertifySettings(roa=roa, margins=None)


def main(argv: list[str] | None = None) -> int:
    p = Parser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="smaller budgets")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    s, xi, pi, V = design()
    for region in ("inside", "invariant"):
        t0 = time.perf_counter()
        cert = certify(V, pi, s, xi, box=BOX, u_bounds=U_BOUNDS, time="discrete", dt=DT, settings=settings(region, args.quick))
        up = cert.figure("roa.rho_upper")
        print(json.dumps({"figure": f"discrete pendulum, region {region}", "rho": cert.value("roa.rho"),
                          "evidence": str(cert.evidence("roa.rho")), "rho_upper": None if up is None else up.value,
                          "ratio": cert.derived["roa.ratio"]["value"], "witness": None if up is None else up.state,
                          "claim": None if up is None else up.get("claim"),
                          "volume_fraction": cert.value("roa.volume_fraction"),
                          "empirical_fraction": cert.value("roa.empirical_fraction"),
                          "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
