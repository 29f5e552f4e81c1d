"""Certify modules trained in another project: a ReLU controller and a quadratic V, as that project
writes and saves them (plain ``nn.Module`` classes, ``torch.save`` of their state dicts).

    python examples/external_models.py --out external/      # about a minute on 2 cores

Step 1 stands for the other project: it fits a ReLU network to the LQR controller of the Duffing
oscillator (examples/duffing.py) at m = 1.2 and takes V = x^T (eps I + R^T R) x with R from the LQR's
cost-to-go, then saves both state dicts. Step 2 is what a user of adaptcert does with such files:
build the same module classes, load the weights safely (``weights_only=True``), and call
:func:`certify.certify`, which traces the modules (any of the usual layers and forms: ``.T``,
``transpose``, ``torch.eye(..., dtype=x.dtype)``, ``keepdim`` outputs) and writes the certificate,
its proof file and the HTML report. (The independent checker, ``python -m certify.check``, replays
proofs for the network types of ``train.nets`` read from a checkpoint; for modules of your own it
answers that it has no checkpoint to read them from: re-derive such certificates by saving V and pi as
those types, e.g. ``train.nets.QuadraticV`` for this V.)
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

import torch
from torch import nn

import certify
import systems

PLANT = str(pathlib.Path(__file__).with_name("duffing.py")) + ":make"


class QuadraticLyapunov(nn.Module):
    """V(x) = x^T (eps I + R^T R) x, as another project writes it."""

    def __init__(self, n: int, eps: float = 1e-3):
        super().__init__()
        self.R = nn.Parameter(torch.eye(n, dtype=torch.float64))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        P = self.eps * torch.eye(x.shape[1], dtype=x.dtype) + self.R.T @ self.R
        return ((x @ P) * x).sum(-1, keepdim=True)


class ReLUController(nn.Module):
    """u = W3 relu(W2 relu(W1 x + b1) + b2) + b3 (the plant's input bounds saturate it)."""

    def __init__(self, n: int, m: int, hidden: int = 16):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, m))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def train_elsewhere(plant: systems.System, xi: torch.Tensor, path: pathlib.Path, steps: int = 400) -> None:
    """The other project: a ReLU network fitted to the LQR controller, V from the LQR's cost-to-go."""
    from train import lqr

    K, S = lqr.design(plant, xi)
    torch.manual_seed(0)
    pi = ReLUController(plant.n_x, plant.n_u).double()
    lo, hi = plant.box
    x = lo + (hi - lo) * torch.rand(4096, plant.n_x, dtype=torch.float64)
    target = -x @ torch.as_tensor(K, dtype=torch.float64).T
    opt = torch.optim.Adam(pi.parameters(), lr=1e-2)
    for _ in range(steps):
        opt.zero_grad()
        loss = ((pi(x) - pi(torch.zeros(1, plant.n_x, dtype=torch.float64)) - target) ** 2).mean()
        loss.backward()
        opt.step()
    with torch.no_grad():  # u(0) = 0: the origin stays the equilibrium
        pi.net[-1].bias -= pi(torch.zeros(1, plant.n_x, dtype=torch.float64))[0]
    V = QuadraticLyapunov(plant.n_x)
    with torch.no_grad():
        V.R.copy_(torch.linalg.cholesky(torch.as_tensor(S, dtype=torch.float64)).T)
    torch.save({"V": V.state_dict(), "pi": pi.state_dict()}, path)


def load_modules(path: pathlib.Path, plant: systems.System) -> tuple[nn.Module, nn.Module]:
    """The saved modules, loaded safely into their classes."""
    state = torch.load(path, weights_only=True)
    V, pi = QuadraticLyapunov(plant.n_x), ReLUController(plant.n_x, plant.n_u).double()
    V.load_state_dict(state["V"])
    pi.load_state_dict(state["pi"])
    return V.eval(), pi.eval()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("external"), help="output folder (default external/)")
    ap.add_argument("--m", type=float, default=1.2, help="the task's mass (default 1.2)")
    ap.add_argument("--quick", action="store_true", help="small settings (seconds): two levels, no Proposition 2")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    plant = systems.get(PLANT)
    xi = plant.params.vector(m=args.m)
    weights = args.out / "external_models.pt"
    train_elsewhere(plant, xi, weights)
    V, pi = load_modules(weights, plant)
    settings = certify.CertifySettings()
    if args.quick:
        settings = dataclasses.replace(settings, margins=None, roa=dataclasses.replace(settings.roa, max_bisections=2))
    cert = certify.certify(V, pi, plant, xi, settings=settings, progress=lambda msg: print(msg, file=sys.stderr))
    cert.save(args.out / "cert.json")
    from certify.api import closed_loop
    from reports.certificate import write_report

    write_report(cert, args.out / "report.html", closed_loop(V, pi, plant, xi))  # (the model draws the level sets)
    print(cert.summary())
    print(f"wrote {args.out / 'cert.json'} and {args.out / 'report.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
