"""Helpers shared by the test modules (no test module imports another one; what two of them share lives here).

- this module: the repository's paths (``ROOT``, the CI checkpoint, the committed checkpoints) and
  random states and inputs of a plant;
- :mod:`tests.helpers.boxes`: random boxes, samples in them, containment;
- :mod:`tests.helpers.loops`: small hand-made closed loops (quadratic V, linear pi, a linear family
  with closed-form margins) and an LQR task checkpoint;
- :mod:`tests.helpers.certificates`: the CI checkpoint's certificates with small settings, and a
  tamperer's edits of a certificate and its proof file;
- :mod:`tests.helpers.tamper`: the honest certificates tests/check/test_tamper.py tampers with;
- :mod:`tests.helpers.flint`: arb-ball verdicts (python-flint) of the independent oracles.
"""

from __future__ import annotations

import pathlib

import torch

#: the repository's root (tests/helpers/__init__.py is two folders below it)
ROOT = pathlib.Path(__file__).resolve().parents[2]
#: test data files (tests/data)
DATA = ROOT / "tests" / "data"
#: the committed quick-trained pendulum checkpoint CI certifies (configs/ci)
CI_CKPT = ROOT / "configs" / "ci" / "pendulum_adapted.pt"
#: the committed checkpoints and certificates of results/certificates
COMMITTED = ROOT / "results" / "certificates"

SYSTEM_NAMES = ("pendulum", "car", "uav", "pvtol")


def committed(name: str):
    """The committed checkpoint ``results/certificates/<name>.pt`` (e.g. ``uav_reptile``), loaded."""
    from train.checkpoint import load

    return load(COMMITTED / f"{name}.pt")


def random_states(s, n, gen, scale=1.0):
    """n states uniform in the (scaled) state box, float64."""
    lo, hi = s.box
    return scale * (lo + (hi - lo) * torch.rand(n, s.n_x, generator=gen, dtype=torch.float64))


def random_inputs(s, n, gen):
    """n inputs uniform within the input bounds, float64."""
    return s.u_low + (s.u_high - s.u_low) * torch.rand(n, s.n_u, generator=gen, dtype=torch.float64)
