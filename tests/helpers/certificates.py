"""Certificates for the tests: the CI checkpoint certified with small settings (continuous, with
the core, in discrete time, with Proposition 2's margins), a tamperer's edits of a certificate's
JSON and of its proof file, and the small hand case of a bring-your-own V and pi.

Every setting here has a box budget and no effective time limit, so what a certificate proves does
not depend on the machine's speed."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil

import numpy as np

from adaptcert.plumbing import sha256
from certify.api import CertifySettings, certify_loop, closed_loop
from certify.certificate.document import proof_path
from certify.search.bab import BaBSettings
from certify.search.core import CoreSettings
from certify.search.margins import MarginSettings
from certify.search.roa import RoASettings
from tests.helpers import CI_CKPT
from train.checkpoint import load

CKPT = CI_CKPT
#: small effort: one level just below the upper limit (certified at once for this checkpoint)
SETTINGS = CertifySettings(margins=None, roa=RoASettings(
    bab=BaBSettings(time_limit=1e9, n_samples=256, attack_boxes=8, attack_steps=2, max_boxes=200_000),
    core=None, n_samples=512, n_starts=6, ipopt_iter=80, face_samples=128, max_bisections=1, volume_samples=500,
    sim_samples=16, surface_samples=256, time_budget=1e9))
#: the default pendulum certificate's rho0 comes from the core; small effort (one bisection step of
#: the core's level, no level above rho0, a short IPOPT run)
CORE_SETTINGS = dataclasses.replace(SETTINGS, roa=dataclasses.replace(
    SETTINGS.roa, core=CoreSettings(time_budget=1e9, max_boxes=128, refine_steps=1), max_bisections=0, n_starts=2,
    ipopt_iter=10))
#: discrete time: the core's settings and two bisection steps
DISCRETE_SETTINGS = dataclasses.replace(CORE_SETTINGS, roa=dataclasses.replace(CORE_SETTINGS.roa, max_bisections=2))
#: verified sups on the half-size box within a few thousand boxes (deterministic: no time limit)
MARGIN_SETTINGS = dataclasses.replace(SETTINGS, margins=MarginSettings(n_samples=256, max_boxes=6000, time_limit=1e9, rel_tol=0.05,
                                                                         domain_scale=0.5),
                                      roa=dataclasses.replace(SETTINGS.roa, max_bisections=0))


def certificate(out: pathlib.Path, settings: CertifySettings = SETTINGS, time: str = "continuous") -> pathlib.Path:
    """The CI checkpoint certified with ``settings``, saved to ``out`` (its proof file beside it)."""
    ck = load(CKPT)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi, time=time)
    cert = certify_loop(cl, settings=settings, checkpoint={"path": str(CKPT), "sha256": ck.meta["sha256"]})
    cert.save(out)
    return out


def copy(cert_file: pathlib.Path, tmp_path: pathlib.Path) -> pathlib.Path:
    """A copy of a certificate and its proof file in tmp_path."""
    out = tmp_path / "cert.json"
    shutil.copy(cert_file, out)
    shutil.copy(proof_path(cert_file), proof_path(out))
    return out


def edit_json(path: pathlib.Path, fn) -> None:
    doc = json.loads(path.read_text())
    fn(doc)
    path.write_text(json.dumps(doc))


def edit_proof(path: pathlib.Path, fn) -> None:
    """Change the proof's arrays and record the new file's sha256 (a tamperer who knows the format)."""
    npz = proof_path(path)
    with np.load(npz, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    fn(arrays)
    with open(npz, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    edit_json(path, lambda d: d["details"]["proof"].update(sha256=sha256(npz)))


# ---- the hand case of tests/certificate/test_certificate.py: the pendulum at m = 3, L = 1, b = 1 ----
SMALL = CertifySettings(
    roa=RoASettings(bab=BaBSettings(time_limit=20.0, batch_size=2048, n_samples=512), n_samples=1024, n_starts=4,
                    ipopt_iter=40, face_samples=64, gap_tol=0.05, max_bisections=4, surface_samples=256,
                    volume_samples=4000, sim_samples=48, sim_horizon=500),
    margins=MarginSettings(n_samples=512, max_boxes=4000, time_limit=5.0, rel_tol=0.05),
)
BOX = ([-2.0, -6.0], [2.0, 6.0])
U_BOUNDS = ([-40.0], [40.0])
