"""The three losses of D-learning, per task (DESIGN section 1).

All take tensors with a leading task dimension N and samples along the last dimension, and
return one loss per task, shape (N,); summing over tasks gives independent gradients.
``z2`` is |z|^2 with z = x / x_scale (the box-scaled state).
"""

from __future__ import annotations

import torch
from torch.nn.functional import relu


def vdot(V_x: torch.Tensor, V_next: torch.Tensor, dt: float) -> torch.Tensor:
    """Vdot_i = (V(x_i') - V(x_i)) / dt."""
    return (V_next - V_x) / dt


def loss_V(V_x, V_next, V_0, dt, form="margin", margin=0.5, w0=100.0, wneg=10.0, rate=1.0):
    """L_V per task.

    paper:  mean[relu(-V(x_i)) + relu(Vdot_i)] + V(0)^2
    margin: w0 V(0)^2 + wneg mean relu(-V(x_i)) + mean relu(Vdot_i + margin)
    rate:   w0 V(0)^2 + wneg mean relu(-V(x_i)) + mean relu(Vdot_i + rate V(x_i))  (exponential decrease)
    """
    Vd = vdot(V_x, V_next, dt)
    if form == "paper":
        return (relu(-V_x) + relu(Vd)).mean(-1) + V_0**2
    if form == "margin":
        return w0 * V_0**2 + wneg * relu(-V_x).mean(-1) + relu(Vd + margin).mean(-1)
    if form == "rate":
        return w0 * V_0**2 + wneg * relu(-V_x).mean(-1) + relu(Vd + rate * V_x).mean(-1)
    raise ValueError(f"unknown V loss {form!r} (paper | margin | rate)")


def loss_D(D_xa, Vdot_target, D_0, z2, lam):
    """L_D = mean[((D(x_i, a_i) - Vdot_i) / (|z_i|^2 + lam))^2] + D(0, 0)^2, Vdot_i a fixed target."""
    r = (D_xa - Vdot_target.detach()) / (z2 + lam)
    return (r * r).mean(-1) + D_0**2


def loss_pi(D_xpi, z2, lam_pi, form="paper"):
    """L_pi per task.

    paper: mean[D(x_i, pi(x_i)) / (|z_i|^2 + lam') + relu(D(x_i, pi(x_i)))]
    sharp: 10 max D + 50 mean D + 100 sum relu(D)   (the D-learning authors' code)
    """
    if form == "paper":
        return (D_xpi / (z2 + lam_pi) + relu(D_xpi)).mean(-1)
    if form == "sharp":
        return 10.0 * D_xpi.amax(-1) + 50.0 * D_xpi.mean(-1) + 100.0 * relu(D_xpi).sum(-1)
    raise ValueError(f"unknown policy loss {form!r} (paper | sharp)")


def effort(w, z2, lam_pi):
    """Input-effort term per task: mean[|w_i|^2 / (|z_i|^2 + lam')], w the scaled input deviation."""
    return ((w * w).sum(-1) / (z2 + lam_pi)).mean(-1)


def policy_objective(D_xpi, u, u_before, u0, z2, s, u_scale):
    """What the policy step minimises, per task: ``loss_pi`` + pi_effort ``effort((u - u0)/u_scale)``
    + pi_prox mean_i |(u_i - u_before_i)/u_scale|^2 (each extra term only when its weight is > 0)."""
    L = loss_pi(D_xpi, z2, s.lam_pi, s.pi_loss)
    if s.pi_effort > 0:
        L = L + s.pi_effort * effort((u - u0) / u_scale, z2, s.lam_pi)
    if s.pi_prox > 0:
        L = L + s.pi_prox * (((u - u_before) / u_scale) ** 2).sum(-1).mean(-1)
    return L
