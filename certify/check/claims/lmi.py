"""Claim ``lmi``: the LMI step's ellipsoid E = {x^T P x <= c} re-derived (decay > 0 on E inside the box)."""

from __future__ import annotations
import math
import numpy as np
from certify.certificate.document import Name
from certify.kernels.arith import Iv, Jet, Kink
from certify.check.claims.level import above_on_hyperplane
from certify.check.loop import Loop, deployed_error
from certify.check.report import Report, SLACK


# ---- the claims --------------------------------------------------------------------------------------
def check_lmi(loop: Loop, P: np.ndarray, c: float, stored: dict, claimed_ultimate: float | None, lo: np.ndarray,
              hi: np.ndarray, rep: Report) -> bool:
    """The LMI step (certify.search.lmi's argument, recomputed): E = {x^T P x <= c} inside the box and
    invariant, its ultimate set no larger than claimed, the stored margins no larger than recomputed."""
    claim = f"{Name.LMI_C} = {c:.6g}"
    n = lo.size
    if not (np.all(lo < 0) and np.all(hi > 0)):
        rep.fail(claim, "x = 0 is not inside the box")
        return False
    s = 0.5 * (hi - lo)
    S, Sinv = np.diag(s), np.diag(1.0 / s)
    zero = Iv(np.zeros((1, n)))
    try:
        F0 = loop.f(Jet.seed(zero, 1))
    except ArithmeticError as err:
        rep.fail(claim, f"the checker cannot enclose the closed loop's Jacobian at 0 ({err})")
        return False
    A_lo, A_hi = F0.g.lo[0], F0.g.hi[0]
    A_mid = 0.5 * A_lo + 0.5 * A_hi
    A_rad = np.nextafter(np.maximum(A_hi - A_mid, A_mid - A_lo), np.inf)
    f0 = F0.v[0].mag()  # |f_cl(0)|, plus the deployed controller's effect anywhere in the box (lmi.f_error)
    if loop.u_err is not None:
        f0 = f0 + deployed_error(loop, Iv(lo[None, :], hi[None, :]))[0]
    delta = 0.0 if not np.any(f0) else float(np.linalg.norm(f0 / s)) * (1 + SLACK)
    Pz = S @ P @ S
    Pz = 0.5 * (Pz + Pz.T)
    fro = np.linalg.norm(Pz)
    ev = np.linalg.eigvalsh(Pz)
    p_min, p_max = ev[0] - SLACK * fro, ev[-1] + SLACK * fro
    if not p_min > 0:
        rep.fail(claim, "P is not positive definite")
        return False
    Az = Sinv @ A_mid @ S
    discrete = loop.time == "discrete"
    if discrete:  # A_d = I + dt A_z: lambda_max(A_d^T P A_d - P) <= -gamma
        dt = loop.dt
        Ad = np.eye(n) + dt * Az
        N = Ad.T @ Pz @ Ad - Pz
        N = 0.5 * (N + N.T)
        gamma_ = -(np.linalg.eigvalsh(N)[-1] + SLACK * (np.linalg.norm(N) + np.linalg.norm(Ad) ** 2 * fro + fro))
        adp = float(np.linalg.norm(Ad.T @ Pz, 2)) * (1 + SLACK) + SLACK * np.linalg.norm(Ad) * fro
        ad_norm = float(np.linalg.norm(Ad, 2)) * (1 + SLACK)
    else:
        N = Az.T @ Pz + Pz @ Az
        N = 0.5 * (N + N.T)
        gamma_ = -(np.linalg.eigvalsh(N)[-1] + SLACK * (np.linalg.norm(N) + 2 * np.linalg.norm(Az) * fro))
    a = float(np.linalg.norm(Sinv @ A_rad @ S)) * (1 + SLACK)
    # E's bounding box, proven: E (convex, around 0) meets no hyperplane z_i = +-zbox_i (closed form)
    # (widened until the closed form proves it: an ill-conditioned P needs more than 1e-6 of slack)
    for widen in (1e-6, 1e-5, 1e-4):
        zbox = np.sqrt(c * np.diag(np.linalg.inv(Pz))) * (1 + widen)
        if all(above_on_hyperplane(Pz, i, float(zbox[i]), c) > 0 for i in range(n)):
            break
    if not all(above_on_hyperplane(Pz, i, float(zbox[i]), c) > 0 for i in range(n)):
        rep.fail(claim, "the ellipsoid's bounding box is not proven (P too ill-conditioned)")
        return False
    if np.any(zbox >= np.minimum(-lo, hi) / s):
        rep.fail(claim, "the ellipsoid is not inside the box")
        return False
    splits = 4 if n <= 3 else (2 if n <= 6 else 1)  # sub-boxes per side for the Hessian bound
    edges = [np.linspace(-zb, zb, splits + 1) for zb in zbox]
    idx = np.stack(np.meshgrid(*[np.arange(splits)] * n, indexing="ij"), -1).reshape(-1, n)
    xlo = np.nextafter(np.stack([edges[j][idx[:, j]] for j in range(n)], -1) * s, -np.inf)
    xhi = np.nextafter(np.stack([edges[j][idx[:, j] + 1] for j in range(n)], -1) * s, np.inf)
    try:
        H = loop.f(Jet.seed(Iv(xlo, xhi), 2)).h
    except Kink:
        rep.fail(claim, "the closed loop is not twice differentiable on the ellipsoid's box (a saturation)")
        return False
    except ArithmeticError as err:
        rep.fail(claim, f"the checker cannot enclose the closed loop's Hessian on the ellipsoid's box ({err})")
        return False
    mag = H.mag().max(0)  # (n_out, n, n)
    Hz = mag * s[None, :, None] * s[None, None, :] / s[:, None, None]
    Hs = np.maximum(Hz, np.transpose(Hz, (0, 2, 1)))
    lam = np.linalg.eigvalsh(Hs)[:, -1] + SLACK * np.sqrt((Hs**2).sum(axis=(1, 2)))
    M = float(np.sqrt((lam**2).sum())) * (1 + SLACK)
    R = math.sqrt(c / p_min) * (1 + SLACK)
    q = (a + 0.5 * M * R) * (1 + SLACK)  # |r(z)| <= q |z| on E
    if discrete:  # W(z+) - W(z) <= -gamma |z|^2 + 2 dt |A_d^T P| q |z|^2 + dt^2 |P| q^2 |z|^2 (+ the offset's terms)
        decay = gamma_ - 2.0 * dt * adp * q - dt * dt * p_max * q * q
    else:
        decay = gamma_ - 2.0 * p_max * q
    if not decay > 0:
        rep.fail(claim, f"recomputed decay {decay:.6g} <= 0 (gamma {gamma_:.6g}, remainder M {M:.6g})")
        return False
    ultimate = 0.0
    if delta > 0 and discrete:  # decrease for |z| > r (the positive root); a step from |z| <= r reaches |z+| <= reach
        b = 2.0 * dt * delta * (adp + dt * p_max * q)
        c0 = dt * dt * p_max * delta * delta
        r = (b + math.sqrt(b * b + 4.0 * decay * c0)) / (2.0 * decay) * (1 + SLACK)
        reach = (ad_norm * r + dt * (q * r + delta)) * (1 + SLACK)
        ultimate = p_max * max(r, reach) ** 2 * (1 + 1e-6)
    elif delta > 0:
        r = 2.0 * p_max * delta / decay
        ultimate = p_max * r * r * (1 + SLACK)
    if delta > 0:
        if ultimate > 0.25 * c:
            rep.fail(claim, f"the offset's ultimate set {ultimate:.3g} is not far inside E")
            return False
    # (to 1e-4 of the linear rate gamma: the checker's own bounds, e.g. E's box and q, are a little wider,
    # and in discrete time the decay is a small difference of such terms)
    v = stored.get("decay")
    if v is not None and v > decay + 1e-4 * gamma_:
        rep.fail(claim, f"the stored margin decay = {v:.9g} exceeds the recomputed {decay:.9g}")
        return False
    rep.ok(claim, f"decay {decay:.4g} > 0 (gamma {gamma_:.4g}, Taylor remainder M {M:.4g} on {splits ** n} boxes), "
                  f"ultimate level {ultimate:.3g}")
    if claimed_ultimate is not None:
        if ultimate <= claimed_ultimate * (1 + 1e-6):
            rep.ok(f"{Name.LMI_ULTIMATE} = {claimed_ultimate:.6g}", f"recomputed {ultimate:.6g}")
            rep.rederived[Name.LMI_ULTIMATE] = claimed_ultimate
        else:  # the checker's own enclosure of f_cl(0) is wider than the search's: a weaker bound only
            rep.unchecked.append(f"{Name.LMI_ULTIMATE} = {claimed_ultimate:.6g} (the checker's own, wider bounds prove "
                                 f"{ultimate:.6g}: trajectories in E end in that set; E's invariance does not depend on it)")
    return True
