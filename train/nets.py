"""The three networks of D-learning: V(x), D(x, u), pi(x).

All three see the state scaled by the half-widths of the system's box (``x / x_scale``), so one
architecture serves plants whose states differ by orders of magnitude. Their forward passes use
only operations the certifier's bound propagation supports (Linear, tanh, ReLU, products with
constants, squares, sums, differences, concatenation, clamp), and sub-expressions on constant
buffers (``phi(0)``), which it treats as point boxes.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from train.settings import D_FORMS, V_FORMS


def train_dtype() -> torch.dtype:
    """The dtype networks are made, trained and run in: torch's default, float32 unless a caller
    changes it (tests/train/test_fast.py runs whole D-learning iterations in float64)."""
    return torch.get_default_dtype()


def mlp(n_in: int, hidden: Sequence[int], n_out: int, activation: type[nn.Module]) -> nn.Sequential:
    """Linear -> act -> ... -> Linear."""
    layers: list[nn.Module] = []
    width = n_in
    for h in hidden:
        layers += [nn.Linear(width, h), activation()]
        width = h
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class LyapunovNet(nn.Module):
    """Lyapunov candidate V(x), shape (..., n_x) -> (...).

    ``form="pd"`` (default): V(x) = |phi(z) - phi(0)|^2 + eps |z|^2 with z = x / x_scale, positive
    definite by construction (V(0) = 0, V > 0 elsewhere), so the trivial minimiser V = 0 of the
    paper's L_V is out of reach. ``form="plain"``: V(x) = phi(z), the paper's unconstrained scalar
    network, whose positivity only the loss encourages.
    """

    def __init__(
        self,
        x_scale: torch.Tensor,
        hidden: Sequence[int] = (64, 64),
        n_features: int = 16,
        eps: float = 1e-2,
        form: str = "pd",
    ):
        super().__init__()
        if form not in V_FORMS:
            raise ValueError(f"V form must be one of {V_FORMS}, got {form!r}")
        self.config = dict(x_scale=x_scale.detach().clone(), hidden=tuple(hidden), n_features=n_features, eps=eps, form=form)
        self.form = form
        self.eps = float(eps)
        n_x = int(x_scale.shape[-1])
        self.register_buffer("inv_scale", 1.0 / x_scale.detach().clone().to(train_dtype()))
        self.register_buffer("zero", torch.zeros(n_x))
        self.phi = mlp(n_x, hidden, n_features if form == "pd" else 1, nn.Tanh)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = x * self.inv_scale
        if self.form == "plain":
            return self.phi(z).squeeze(-1)
        d = self.phi(z) - self.phi(self.zero)
        return (d * d).sum(-1) + self.eps * (z * z).sum(-1)


class DerivativeNet(nn.Module):
    """Lyapunov-derivative estimator D(x, u) ~ dV/dt along the plant, (..., n_x), (..., n_u) -> (...).

    ``form="generic"``: D = h([z, w]) with z = x / x_scale, w = (u - u_center) / u_scale, the
    paper's network of state and action. ``form="affine"``: D = h_0(z) + h_1(z) . w, exact in
    structure for control-affine plants (Vdot = grad V . (f_0(x) + G(x) u)), which all three
    benchmark families are.
    """

    def __init__(
        self,
        x_scale: torch.Tensor,
        u_center: torch.Tensor,
        u_scale: torch.Tensor,
        hidden: Sequence[int] = (64, 64),
        form: str = "generic",
    ):
        super().__init__()
        if form not in D_FORMS:
            raise ValueError(f"D form must be one of {D_FORMS}, got {form!r}")
        self.config = dict(x_scale=x_scale.detach().clone(), u_center=u_center.detach().clone(),
                           u_scale=u_scale.detach().clone(), hidden=tuple(hidden), form=form)
        self.form = form
        self.register_buffer("inv_x_scale", 1.0 / x_scale.detach().clone().to(train_dtype()))
        self.register_buffer("u_center", u_center.detach().clone().to(train_dtype()))
        self.register_buffer("inv_u_scale", 1.0 / u_scale.detach().clone().to(train_dtype()))
        n_x, n_u = int(x_scale.shape[-1]), int(u_scale.shape[-1])
        if form == "generic":
            self.net = mlp(n_x + n_u, hidden, 1, nn.ReLU)
        else:
            self.net = mlp(n_x, hidden, 1 + n_u, nn.ReLU)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        z = x * self.inv_x_scale
        w = (u - self.u_center) * self.inv_u_scale
        if self.form == "generic":
            return self.net(torch.cat([z, w], dim=-1)).squeeze(-1)
        h = self.net(z)
        return h[..., 0] + (h[..., 1:] * w).sum(-1)


class PolicyNet(nn.Module):
    """Controller pi(x) = clamp(u_trim + u_scale (g(z) - g(0)), u_low, u_high), z = x / x_scale.

    pi(0) = u_trim exactly (the task's trim input, a buffer) and pi respects the input bounds.
    """

    def __init__(
        self,
        x_scale: torch.Tensor,
        u_trim: torch.Tensor,
        u_low: torch.Tensor,
        u_high: torch.Tensor,
        hidden: Sequence[int] = (32,),
    ):
        super().__init__()
        self.config = dict(x_scale=x_scale.detach().clone(), u_trim=u_trim.detach().clone(), u_low=u_low.detach().clone(),
                           u_high=u_high.detach().clone(), hidden=tuple(hidden))
        n_x, n_u = int(x_scale.shape[-1]), int(u_trim.shape[-1])
        self.register_buffer("inv_scale", 1.0 / x_scale.detach().clone().to(train_dtype()))
        self.register_buffer("zero", torch.zeros(n_x))
        self.register_buffer("u_trim", u_trim.detach().clone().to(train_dtype()))
        self.register_buffer("u_scale", (0.5 * (u_high - u_low)).detach().clone().to(train_dtype()))
        self.register_buffer("u_low", u_low.detach().clone().to(train_dtype()))
        self.register_buffer("u_high", u_high.detach().clone().to(train_dtype()))
        self.g = mlp(n_x, hidden, n_u, nn.Tanh)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        raw = self.u_trim + self.u_scale * (self.g(x * self.inv_scale) - self.g(self.zero))
        return torch.clamp(raw, self.u_low, self.u_high)


class QuadraticV(nn.Module):
    """V(x) = x^T P x (e.g. the Riccati solution of an LQR design)."""

    def __init__(self, P: torch.Tensor):
        super().__init__()
        self.config = dict(P=P.detach().clone())
        self.register_buffer("P", P.detach().clone().to(train_dtype()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x @ self.P) * x).sum(-1)


class LinearPolicy(nn.Module):
    """pi(x) = clamp(u_trim - K x, u_low, u_high)."""

    def __init__(self, K: torch.Tensor, u_trim: torch.Tensor, u_low: torch.Tensor, u_high: torch.Tensor):
        super().__init__()
        self.config = dict(K=K.detach().clone(), u_trim=u_trim.detach().clone(), u_low=u_low.detach().clone(),
                           u_high=u_high.detach().clone())
        self.register_buffer("K", K.detach().clone().to(train_dtype()))
        self.register_buffer("u_trim", u_trim.detach().clone().to(train_dtype()))
        self.register_buffer("u_low", u_low.detach().clone().to(train_dtype()))
        self.register_buffer("u_high", u_high.detach().clone().to(train_dtype()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp(self.u_trim - x @ self.K.T, self.u_low, self.u_high)


#: Module types a checkpoint may name, rebuilt from their ``config`` (never unpickled).
REGISTRY: dict[str, type[nn.Module]] = {
    cls.__name__: cls for cls in (LyapunovNet, DerivativeNet, PolicyNet, QuadraticV, LinearPolicy)
}
