"""MAML as a cost baseline for Reptile (DESIGN section 1: only its memory and time are studied).

Both use the same differentiable inner step on one task: a gradient step on L_V, then on L_D
(with the Vdot target from the updated V), then on L_pi (D frozen), each with step size alpha:

    theta_V' = theta_V - alpha grad L_V,  psi_D' = psi_D - alpha grad L_D(theta_V'),
    phi' = phi - alpha grad L_pi(psi_D')

K such steps give Theta^K(Theta). Reptile's meta-direction is Theta^K - Theta (first order, no
graph kept). MAML's meta-gradient is d/dTheta of the query loss L(Theta^K(Theta)), second order
through all K steps (``create_graph=True``), so its memory grows with K and the network size.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.func import functional_call

from train import losses
from train.dlearning import Family, Theta, sample_states
from train.nets import train_dtype
from train.settings import DLearningSettings


@dataclass
class TaskData:
    """One task's transitions (x, a, x') and policy states, for the support or the query set."""

    x: torch.Tensor
    a: torch.Tensor
    x_next: torch.Tensor
    x_pi: torch.Tensor


def collect(fam: Family, theta: Theta, xi: torch.Tensor, n: int, n_pi: int, noise: float, gen: torch.Generator) -> TaskData:
    sysm = fam.system
    x = sample_states(sysm, 1, n, gen)[0]
    with torch.no_grad():
        a = _call(fam, "pi", theta["pi"], x, u_trim=sysm.u_eq(xi).to(train_dtype()))
        a = sysm.saturate(a + noise * fam.u_scale * torch.randn(a.shape, generator=gen))
        x_next = sysm.step(x, a, xi.to(train_dtype()))
    return TaskData(x, a, x_next, sample_states(sysm, 1, n_pi, gen)[0])


def _call(fam: Family, net: str, params: dict, *args, u_trim: torch.Tensor | None = None) -> torch.Tensor:
    module = fam.modules[net]
    buffers = dict(module.named_buffers())
    if u_trim is not None:
        buffers["u_trim"] = u_trim
    return functional_call(module, (params, buffers), args)


def task_losses(fam: Family, theta: Theta, d: TaskData, s: DLearningSettings, u_trim: torch.Tensor, which=("V", "D", "pi")) -> dict:
    """{name: L_name} of one task on data d (scalars), only for the names in ``which``."""
    dt, n_x = fam.system.dt, fam.system.n_x
    zero = torch.zeros(1, n_x)
    out = {}
    M = d.x.shape[0]
    if "V" in which or "D" in which:
        V = _call(fam, "V", theta["V"], torch.cat([d.x, d.x_next, zero]))
        if "V" in which:
            out["V"] = losses.loss_V(V[:M], V[M : 2 * M], V[-1], dt, s.v_loss, s.v_margin, s.v_w0, s.v_wneg, s.v_rate)
    if "D" in which:
        target = losses.vdot(V[:M], V[M : 2 * M], dt)
        D = _call(fam, "D", theta["D"], torch.cat([d.x, zero]), torch.cat([d.a, u_trim[None]]))
        out["D"] = losses.loss_D(D[:-1], target, D[-1], fam.z2(d.x), s.lam)
    if "pi" in which:
        u = _call(fam, "pi", theta["pi"], d.x_pi, u_trim=u_trim)
        D_frozen = {k: v.detach() for k, v in theta["D"].items()}
        out["pi"] = losses.loss_pi(_call(fam, "D", D_frozen, d.x_pi, u), fam.z2(d.x_pi), s.lam_pi, s.pi_loss)
    return out


def _sgd(params: dict, loss: torch.Tensor, alpha: float, create_graph: bool) -> dict:
    grads = torch.autograd.grad(loss, list(params.values()), create_graph=create_graph, allow_unused=True)
    return {k: (v - alpha * g if g is not None else v) for (k, v), g in zip(params.items(), grads)}


def inner_loop(fam: Family, theta: Theta, d: TaskData, s: DLearningSettings, u_trim: torch.Tensor, K: int, alpha: float, create_graph: bool) -> Theta:
    """K differentiable inner steps (module docstring); graph kept only if create_graph."""
    cur = {net: dict(p) for net, p in theta.items()}
    for _ in range(K):
        for net in ("V", "D", "pi"):  # evaluate V, then D on the updated V, then improve pi
            loss = task_losses(fam, cur, d, s, u_trim, (net,))[net]
            cur[net] = _sgd(cur[net], loss, alpha, create_graph)
        if not create_graph:
            cur = {net: {k: v.detach().requires_grad_(True) for k, v in p.items()} for net, p in cur.items()}
    return cur


def reptile_direction(fam: Family, theta: Theta, xi: torch.Tensor, s: DLearningSettings, K: int, alpha: float, gen: torch.Generator) -> Theta:
    """Theta^K - Theta for one task (first order)."""
    leaf = {net: {k: v.detach().clone().requires_grad_(True) for k, v in p.items()} for net, p in theta.items()}
    d = collect(fam, theta, xi, s.samples, s.policy_samples, s.noise, gen)
    final = inner_loop(fam, leaf, d, s, fam.system.u_eq(xi).to(train_dtype()), K, alpha, create_graph=False)
    return {net: {k: final[net][k].detach() - theta[net][k] for k in p} for net, p in theta.items()}


def maml_loss(fam: Family, theta: Theta, support: TaskData, query: TaskData, s: DLearningSettings, u_trim: torch.Tensor, K: int, alpha: float) -> torch.Tensor:
    """L_V + L_D + L_pi on the query data after K differentiable inner steps on the support data."""
    final = inner_loop(fam, theta, support, s, u_trim, K, alpha, create_graph=True)
    return sum(task_losses(fam, final, query, s, u_trim).values())


def maml_gradient(fam: Family, theta: Theta, xi: torch.Tensor, s: DLearningSettings, K: int, alpha: float, gen: torch.Generator) -> tuple[Theta, float]:
    """d/dTheta of the query loss L_V + L_D + L_pi after K inner steps (second order)."""
    leaf = {net: {k: v.detach().clone().requires_grad_(True) for k, v in p.items()} for net, p in theta.items()}
    u_trim = fam.system.u_eq(xi).to(train_dtype())
    support = collect(fam, theta, xi, s.samples, s.policy_samples, s.noise, gen)
    query = collect(fam, theta, xi, s.samples, s.policy_samples, s.noise, gen)
    loss = maml_loss(fam, leaf, support, query, s, u_trim, K, alpha)
    flat = [v for p in leaf.values() for v in p.values()]
    grads = torch.autograd.grad(loss, flat, allow_unused=True)
    it = iter(grads)
    out = {net: {k: (g if (g := next(it)) is not None else torch.zeros_like(v)) for k, v in p.items()} for net, p in leaf.items()}
    return out, float(loss.detach())
