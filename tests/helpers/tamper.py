"""Builders of the honest certificates tests/check/test_tamper.py tampers with, and the tamperer's tools.

The tamperer knows the format: after editing the proof arrays the sha256 in ``details.proof`` is
recomputed (:func:`tests.helpers.certificates.edit_proof`), and after swapping a checkpoint the JSON's
``identity.checkpoint`` is updated to the new file's path and sha256 (:func:`swap_checkpoint`).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import shutil

import numpy as np
import torch

from adaptcert.plumbing import UsageError, sha256
from certify import check
from certify.api import CertifySettings, certify_loop, closed_loop
from certify.certificate.document import proof_path
from tests.helpers import COMMITTED
from tests.helpers.certificates import CKPT, CORE_SETTINGS, DISCRETE_SETTINGS, SETTINGS, certificate, edit_json
from train.checkpoint import Checkpoint, load

DOCS = COMMITTED


# ---- the honest certificates ----------------------------------------------------------------------
def lqr_checkpoint(path: pathlib.Path, xi: dict, trim_offset: float = 0.0) -> pathlib.Path:
    """A pendulum LQR checkpoint (V = x^T S x, pi = clamp(u_trim - K x)); ``trim_offset`` added to
    u_trim moves the closed loop's equilibrium off x = 0 (f_cl(0) != 0)."""
    import systems
    from train import lqr

    s = systems.get("pendulum")
    xi_t = s.xi(**xi)
    pi, V = lqr.controller(s, xi_t, design_xi=xi_t)
    if trim_offset:
        pi.u_trim += trim_offset
    Checkpoint(V=V, D=None, pi=pi, system=s, xi=xi_t, meta={"method": "lqr", "seed": 0}).save(path)
    return path


def _certify(ckpt: pathlib.Path, out: pathlib.Path, settings: CertifySettings, box=None, time: str = "continuous",
             lyapunov: bool = False) -> pathlib.Path:
    ck = load(ckpt)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi, box=box, time=time)
    record, learned = None, cl
    if lyapunov:  # certify.run --lyapunov linearised: V = x^T P x from pi's linearisation, P in identity.lyapunov
        from certify.search.lyapunov import linearised_P, record_of
        from train.lqr import weights
        from train.nets import QuadraticV

        V = QuadraticV(torch.as_tensor(linearised_P(cl, *weights(ck.system)), dtype=torch.float64))
        record = record_of(V.P.to(torch.float64).numpy(), cl.time)
        cl = closed_loop(V, ck.pi, ck.system, ck.xi, box=box, time=time)
    cert = certify_loop(cl, settings=settings, checkpoint={"path": str(ckpt), "sha256": ck.meta["sha256"]},
                        margins_loop=learned, lyapunov=record)
    cert.save(out)
    return out


def clipped_certificate(d: pathlib.Path) -> pathlib.Path:
    """tests/check/test_check.py's clipped core: pendulum LQR on |theta_dot| <= 0.3, the core clipped to the box."""
    from certify.search.lmi import LMISettings

    ckpt = lqr_checkpoint(d / "lqr.pt", {"m": 1, "L": 1, "b": 1})
    settings = dataclasses.replace(CORE_SETTINGS, roa=dataclasses.replace(CORE_SETTINGS.roa, lmi=LMISettings(max_halvings=0)))
    return _certify(ckpt, d / "clipped.json", settings, box=([-3.14159, -0.3], [3.14159, 0.3]))


def float32_certificate(d: pathlib.Path) -> pathlib.Path:
    """The CI pendulum checkpoint with pi deployed in float32 (identity.arithmetic.pi = float32)."""
    from certify.run import deployed

    ck = load(CKPT)
    cl = closed_loop(ck.V, ck.pi, ck.system, ck.xi)
    cert = certify_loop(cl, settings=deployed(SETTINGS, cl, ck.pi), checkpoint={"path": str(CKPT), "sha256": ck.meta["sha256"]})
    cert.save(d / "f32.json")
    return d / "f32.json"


def lyapunov_certificate(d: pathlib.Path) -> pathlib.Path:
    """The CI pendulum checkpoint certified with V = x^T P x from pi's linearisation (identity.lyapunov)."""
    return _certify(CKPT, d / "lyap.json", SETTINGS, lyapunov=True)


def reach_certificate(d: pathlib.Path) -> pathlib.Path:
    """tests/search/test_reach.py's certificate: pendulum LQR with reach boxes (details.reach, target V <= rho)."""
    from certify.search.bab import BaBSettings
    from certify.search.reach import ReachSettings
    from certify.search.roa import RoASettings

    ckpt = lqr_checkpoint(d / "lqr.pt", {"m": 1.0, "L": 1.0, "b": 0.5})
    roa = RoASettings(bab=BaBSettings(time_limit=20.0, n_samples=512), time_budget=20.0, n_samples=1024, n_starts=3,
                      face_samples=64, max_bisections=4, volume_samples=4000, sim_samples=50, surface_samples=128, core=None)
    settings = CertifySettings(roa=roa, margins=None,
                               reach=ReachSettings(horizon=1.0, grid=4, max_depth=2, max_boxes=64, time_limit=0))
    return _certify(ckpt, d / "reach.json", settings)


def offset_certificate(d: pathlib.Path) -> pathlib.Path:
    """A pendulum LQR whose u_trim is off by 0.01 N m: the equilibrium is not x = 0, so the LMI's and the
    core's ultimate levels are positive (f_cl(0) != 0)."""
    ckpt = lqr_checkpoint(d / "lqr.pt", {"m": 1.0, "L": 1.0, "b": 1.0}, trim_offset=0.01)
    return _certify(ckpt, d / "offset.json", CORE_SETTINGS)


def continuous_certificate(d: pathlib.Path) -> pathlib.Path:
    return certificate(d / "cert.json")


def forged_kappa_certificate(out: pathlib.Path, kappa: float) -> pathlib.Path:
    """The CI pendulum checkpoint certified in discrete time with a decay rate kappa the search refuses
    (its ``kappa >= 0`` guard in certify.search.decrease.Decrease bypassed, as a tamperer who runs their own copy
    of the search can): a stored proof of V(x+) < (1 - kappa) V(x), written to ``out``."""
    from certify.search import decrease

    honest = decrease.Decrease.__init__

    def init(self, cl, kappa: float = 0.0, domain=None, u_error=None):
        honest(self, cl, 0.0, domain, u_error)
        self.kappa = float(kappa)

    settings = dataclasses.replace(DISCRETE_SETTINGS, roa=dataclasses.replace(DISCRETE_SETTINGS.roa, kappa=kappa))
    decrease.Decrease.__init__ = init
    try:
        return certificate(out, settings, "discrete")
    finally:
        decrease.Decrease.__init__ = honest


# ---- the tamperer's tools -------------------------------------------------------------------------
def copy_cert(src: pathlib.Path, dst_dir: pathlib.Path, ckpt: pathlib.Path | None = None) -> pathlib.Path:
    """The certificate and its proof file copied into ``dst_dir`` (as cert.json); with ``ckpt``, the
    checkpoint too, and identity.checkpoint.path pointed at the copy (the path is not sha-bound)."""
    out = dst_dir / "cert.json"
    shutil.copy(src, out)
    shutil.copy(proof_path(src), proof_path(out))
    if ckpt is not None:
        local = dst_dir / ckpt.name
        shutil.copy(ckpt, local)
        edit_json(out, lambda d: d["identity"]["checkpoint"].update(path=str(local)))
    return out


def checkpoint_of(path: pathlib.Path) -> pathlib.Path:
    """The checkpoint a certificate names (resolved as certify.check does)."""
    doc = json.loads(path.read_text())
    p = pathlib.Path(doc["identity"]["checkpoint"]["path"])
    if not p.is_file() and (path.parent / p).is_file():
        p = path.parent / p
    return p


def write_checkpoint(src: pathlib.Path, dst: pathlib.Path, edit) -> pathlib.Path:
    """A copy of checkpoint ``src`` whose raw data ``edit`` changed (the nets' state dicts:
    data["nets"]["pi"]["state"][name], ...), written with torch.save as train.checkpoint does."""
    data = torch.load(src, map_location="cpu", weights_only=True)
    edit(data)
    torch.save(data, dst)
    return dst


def swap_checkpoint(path: pathlib.Path, ckpt: pathlib.Path) -> None:
    """identity.checkpoint pointed at ``ckpt`` and its sha256 (what a tamperer who swaps the file does)."""
    edit_json(path, lambda d: d["identity"]["checkpoint"].update(path=str(ckpt), sha256=sha256(ckpt)))


def outcome(path: pathlib.Path, ckpt: str | None = None) -> tuple[str, str]:
    """(status, text): valid / invalid / incomplete from certify.check, or 'refused' (a UsageError)."""
    try:
        rep = check.check(path, ckpt)
    except UsageError as err:
        return "refused", str(err)
    return rep.status, rep.text()


def leaf_positions(codes: np.ndarray, rule: int | None = None) -> np.ndarray:
    """Indices of a tree's leaf codes (with ``rule``: closed by that rule)."""
    if rule is None:
        return np.nonzero(codes >= check.LEAF_BASE)[0]
    return np.nonzero(codes == check.LEAF_BASE + rule)[0]
