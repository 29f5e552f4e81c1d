"""The proven core's level per plant, with and without the first-order Jacobian model, and a
Monte Carlo audit of each proven set; one JSON line per (plant, variant).

For the nominal LQR loops of the pendulum and the PVTOL (``train.lqr``) and the committed car and
UAV LQR checkpoints (results/certificates), in continuous time: the core
(:func:`certify.search.core.core_certificate`, default CoreSettings unless changed below) in V's own
quadratic form S, from the interval Jacobian alone (``taylor = False``: congruence-weighted
interval enclosures), with the first-order model (``taylor = True``, the default), and with the
face condition that lets E_c reach past the box (``faces``: the proven set is then the box's part
of E_c, as in the certificates). Each line
has the level c, its ratio to the sampled level of the committed certificate where one exists,
the boxes of the last proven level, the seconds, and the audit: ``--audit`` states drawn uniformly
from E_c (in the box), simulated with RK4 on the true plant for ``--horizon`` seconds; the
fraction that stays in E_c and the box throughout and the largest final x^T S x / c (should be ~0).

  python benchmarks/core_levels.py [--plants pendulum pvtol car uav] [--budget 15] [--audit 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import time

import numpy as np
import torch

import systems
from adaptcert.plumbing import set_threads
from certify.api import closed_loop
from certify.search.core import CoreSettings, core_certificate
from certify.bounds.quadratic import quadratic_form
from certify.search.roa import RoASettings, own_faces
from train import lqr

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "results" / "certificates"


def plant_loop(name: str):
    """(closed loop, sampled level or None) of the plant's LQR loop."""
    if name in ("car", "uav"):
        from train.checkpoint import load  # a benchmark may read checkpoints, like the CLIs

        ck = load(DOCS / f"{name}_lqr.pt")
        cert = json.loads((DOCS / f"{name}_lqr.cert.json").read_text())
        return closed_loop(ck.V, ck.pi, ck.system, ck.xi), cert["figures"]["roa.rho_sampled"]["value"]
    s = systems.get(name)
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)  # (the PVTOL's float32 trim offsets the equilibrium: the core's ultimate set)
    return closed_loop(V, pi, s, xi), None


def audit(cl, S: np.ndarray, c: float, n: int, horizon: float, seed: int = 0) -> dict:
    """States uniform in E_c = {x^T S x <= c} (and in the box), RK4 on the true plant at dt = 2 ms."""
    g = torch.Generator().manual_seed(seed)
    d = cl.n_x
    L = np.linalg.cholesky(S)
    u = torch.randn(4 * n, d, generator=g, dtype=torch.float64)
    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(4 * n, 1, generator=g, dtype=torch.float64) ** (1.0 / d)
    x = torch.as_tensor(np.linalg.solve(L.T, (math.sqrt(c) * u.numpy()).T).T)
    lo, hi = cl.box.lo.reshape(-1), cl.box.hi.reshape(-1)
    x = x[((x >= lo) & (x <= hi)).all(-1)][:n]
    St = torch.as_tensor(S)

    def W(z):
        return ((z @ St) * z).sum(-1)

    stays = torch.ones(len(x), dtype=torch.bool)
    dt = 0.002
    with torch.no_grad():
        for _ in range(int(horizon / dt)):
            x = cl.system.step_rk4(x, cl.u64(x), cl.xi_point, dt)
            stays &= (W(x) <= c * (1 + 1e-9)) & ((x >= lo) & (x <= hi)).all(-1)
    return {"audit_n": len(stays), "audit_stays": float(stays.double().mean()),
            "audit_final_W_over_c": float(W(x).max() / c)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", nargs="+", default=["pendulum", "pvtol", "car", "uav"])
    ap.add_argument("--budget", type=float, default=15.0, help="core time budget per run (s)")
    ap.add_argument("--audit", type=int, default=300, help="audited states per proven set (0: none)")
    ap.add_argument("--horizon", type=float, default=20.0, help="simulated seconds per audited state")
    args = ap.parse_args()
    set_threads(1)
    for name in args.plants:
        cl, sampled = plant_loop(name)
        Q = quadratic_form(cl)
        for taylor, faces in ((False, False), (True, False), (True, True)):
            settings = dataclasses.replace(CoreSettings(), taylor=taylor, time_budget=args.budget)
            t0 = time.perf_counter()
            core = core_certificate(cl, Q.S, 1e-4, settings, faces=own_faces(cl, Q, cl.box, RoASettings().bab) if faces else None)
            line = {"figure": "core_level", "plant": name, "n_x": cl.n_x, "taylor": taylor, "faces": faces,
                    "clipped": core.clipped, "status": core.status.value,
                    "c": core.c if core.status.value == "verified" else None, "reason": core.reason,
                    "decay": core.decay, "sampled_level": sampled, "wall_s": round(time.perf_counter() - t0, 1)}
            if line["c"] and sampled:
                line["ratio_to_sampled"] = line["c"] / sampled
            if line["c"] and args.audit:
                line.update(audit(cl, Q.S, core.c, args.audit, args.horizon))
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
