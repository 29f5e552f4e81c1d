"""D-learning on N tasks at once: collect -> evaluate (V, then D) -> improve (pi).

Parameters live in plain dicts ``Theta = {"V": {...}, "D": {...}, "pi": {...}}``; a *stacked*
Theta has a leading task dimension N on every tensor, and the networks are evaluated on it with
``torch.func.functional_call`` under ``vmap``. Because the tasks' losses are summed and Adam acts
elementwise, one Adam over the stacked tensors is exactly N independent D-learning runs. Plain
D-learning is the N = 1 case, which :func:`iteration` runs without vmap on module copies that
do what vmap does for a task dimension of 1 (:func:`_bind`), so bitwise the same result; its Adam
is a ``torch._foreach`` transcription of ``torch.optim.Adam``'s default step, also bitwise the same.
``iteration(..., reference=True)`` keeps the earlier path (vmap at every N, ``torch.optim.Adam``)
for ``benchmarks/dlearning_iteration.py`` and the equality tests. ``settings.kernels = "fused"``
replaces the autograd V, D and pi steps by train/fast.py's hand-written forward and backward
passes (equal up to float rounding; the default "autograd" keeps results bit for bit).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import torch
from torch.func import functional_call, vmap

import systems
from train import fast, losses
from train.nets import DerivativeNet, LyapunovNet, PolicyNet, train_dtype
from train.settings import DLearningSettings, NetSettings

Theta = dict[str, dict[str, torch.Tensor]]
NETS = ("V", "D", "pi")


class Family:
    """The V, D, pi architecture for one plant family (templates for functional calls)."""

    def __init__(self, system: systems.System, nets: NetSettings, seed: int = 0):
        self.system = system
        self.settings = nets
        lo, hi = system.box
        self.x_scale = (0.5 * (hi - lo)).to(train_dtype())
        self.u_scale = (0.5 * (system.u_high - system.u_low)).to(train_dtype())
        self.u_nominal = system.u_eq().to(train_dtype())
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.modules = {
                "V": LyapunovNet(self.x_scale, nets.v_hidden, nets.v_features, nets.v_eps, nets.v_form),
                "D": DerivativeNet(self.x_scale, self.u_nominal, self.u_scale, nets.d_hidden, nets.d_form),
                "pi": PolicyNet(self.x_scale, self.u_nominal, system.u_low.to(train_dtype()), system.u_high.to(train_dtype()), nets.pi_hidden),
            }

    # ---- parameters ---------------------------------------------------------------------------
    def initial_theta(self) -> Theta:
        """The freshly initialised parameters (a copy)."""
        return {k: {n: p.detach().clone() for n, p in m.named_parameters()} for k, m in self.modules.items()}

    def buffers(self, u_trim: torch.Tensor) -> dict[str, dict[str, torch.Tensor]]:
        """Buffers for N tasks (u_trim of shape (N, n_u)), stacked along the task dimension."""
        N = u_trim.shape[0]
        out = {k: {n: b.expand(N, *b.shape) for n, b in m.named_buffers()} for k, m in self.modules.items()}
        out["pi"]["u_trim"] = u_trim.to(train_dtype())
        return out

    def call(self, net: str, params: dict, buffers: dict, *args: torch.Tensor) -> torch.Tensor:
        """Evaluate network ``net`` for N tasks: params, buffers and args all have leading dim N."""
        module = self.modules[net]
        return vmap(lambda p, b, *a: functional_call(module, (p, b), a))(params, buffers, *args)

    def module(self, net: str, params: dict[str, torch.Tensor], u_trim: torch.Tensor | None = None) -> torch.nn.Module:
        """A standalone copy of network ``net`` with (unstacked) parameters ``params``."""
        import copy

        m = copy.deepcopy(self.modules[net])
        m.load_state_dict({**dict(m.named_buffers()), **params}, strict=True)
        if net == "pi" and u_trim is not None:
            m.u_trim.copy_(u_trim.to(train_dtype()))
        return m

    def z2(self, x: torch.Tensor) -> torch.Tensor:
        """|z|^2 with z = x / x_scale."""
        return ((x / self.x_scale) ** 2).sum(-1)


def stack(theta: Theta, n: int) -> Theta:
    """N independent copies of theta (leaf tensors requiring grad)."""
    return {k: {p: v.detach().unsqueeze(0).repeat(n, *([1] * v.dim())).requires_grad_(True) for p, v in d.items()} for k, d in theta.items()}


def unstack(theta: Theta, j: int) -> Theta:
    """Task j's parameters from a stacked theta (detached copies)."""
    return {k: {p: v[j].detach().clone() for p, v in d.items()} for k, d in theta.items()}


def sample_states(
    system: systems.System, n_tasks: int, n: int, gen: torch.Generator, scale: float = 1.0,
    near_fraction: float = 0.0, near_scale: float = 0.2,
) -> torch.Tensor:
    """States uniform in the (scaled) box, shape (N, n, n_x), float32; a fraction ``near_fraction``
    of them is drawn from the box shrunk by ``near_scale`` instead (more data near the equilibrium)."""
    lo, hi = (b.to(train_dtype()) * scale for b in system.box)
    u = torch.rand(n_tasks, n, system.n_x, generator=gen)
    n_near = int(round(near_fraction * n))
    if n_near:
        shrink = torch.ones(n, 1)
        shrink[:n_near] = near_scale
        return (lo + (hi - lo) * u) * shrink
    return lo + (hi - lo) * u


@dataclass
class IterationStats:
    loss_V: float
    loss_D: float
    loss_pi: float
    #: per task, the fraction of the policy step kept by the safeguard (None: safeguard off)
    accepted: torch.Tensor | None = None


class Adam:
    """``torch.optim.Adam`` with its defaults (betas 0.9, 0.999, eps 1e-8, no weight decay), step
    for step and bit for bit, in a few ``torch._foreach`` calls on gradients handed over directly
    (no ``.grad``, no per-tensor Python loop): the same operations in the same order as
    ``torch.optim.Adam``'s single-tensor step, which is what it runs on CPU."""

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.eps = params, lr, eps
        self.beta1, self.beta2 = betas
        self.exp_avg = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
        self.exp_avg_sq = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in params]
        self.t = 0

    @torch.no_grad()
    def step(self, grads: list[torch.Tensor]) -> None:
        self.t += 1
        step = float(self.t)
        torch._foreach_lerp_(self.exp_avg, grads, 1 - self.beta1)
        torch._foreach_mul_(self.exp_avg_sq, self.beta2)
        torch._foreach_addcmul_(self.exp_avg_sq, grads, grads, 1 - self.beta2)
        step_size = self.lr / (1 - self.beta1**step)
        denom = torch._foreach_sqrt(self.exp_avg_sq)
        torch._foreach_div_(denom, (1 - self.beta2**step) ** 0.5)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(self.params, self.exp_avg, denom, -step_size)


def _adam_steps(params: dict[str, torch.Tensor], lr: float, steps: int, loss_fn: Callable[[], torch.Tensor]) -> float:
    """``steps`` Adam steps on ``loss_fn().sum()`` (in place on ``params``); returns the last loss."""
    tensors = list(params.values())
    opt = Adam(tensors, lr)
    value = torch.zeros(())
    for _ in range(steps):
        value = loss_fn().sum()
        opt.step(list(torch.autograd.grad(value, tensors)))
    return float(value.detach())


def _adam_steps_fused(params: dict[str, torch.Tensor], lr: float, steps: int, make_step: Callable) -> float:
    """``steps`` Adam steps with the gradients of a fused step (train/fast.py):
    ``make_step(views, grads)(want_loss) -> (loss or None, gradients)``, the step writing its
    gradients into ``grads``. Adam (:class:`fast.FlatAdam`) runs on one flat copy of ``params``
    (``views`` are its pieces, elementwise the same arithmetic as on the separate tensors) with one
    flat gradient (``grads`` are its pieces), copied back into ``params`` at the end; returns the
    last loss (summed over tasks)."""
    flat = torch.cat([p.detach().reshape(-1) for p in params.values()])
    grad = torch.zeros_like(flat)
    views, grads, at = {}, {}, 0
    for name, p in params.items():
        views[name] = flat[at : at + p.numel()].view_as(p)
        grads[name] = grad[at : at + p.numel()].view_as(p)
        at += p.numel()
    step = make_step(views, grads)
    opt = fast.FlatAdam(flat, lr)
    value = torch.zeros(())
    for i in range(steps):
        loss, _ = step(i == steps - 1)
        opt.step(grad)
        if loss is not None:
            value = loss.sum()
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(views[name])
    return float(value)


def _adam_steps_reference(params: dict[str, torch.Tensor], lr: float, steps: int, loss_fn: Callable[[], torch.Tensor]) -> float:
    """:func:`_adam_steps` with ``torch.optim.Adam`` and ``backward`` (the earlier path)."""
    opt = torch.optim.Adam(list(params.values()), lr=lr)
    value = torch.zeros(())
    for _ in range(steps):
        opt.zero_grad(set_to_none=True)
        value = loss_fn().sum()
        value.backward()
        opt.step()
    return float(value.detach())


class _TaskLinear(torch.nn.Module):
    """``nn.Linear`` on a task dimension of 1 (weight (1, out, in), bias (1, out)), with the
    operations vmap runs for it: bmm, then the bias added. Inputs (1, M, in) or (1, in)."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor):
        super().__init__()
        self.weight, self.bias = weight, bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:  # one vector per task (phi(0), g(0))
            return torch.bmm(x[:, None, :], self.weight.transpose(1, 2))[:, 0, :] + self.bias
        return torch.bmm(x, self.weight.transpose(1, 2)) + self.bias[:, None, :]


def _bind(fam: Family, net: str, params: dict, buffers: dict, vmapped: bool = False) -> Callable[..., torch.Tensor]:
    """Network ``net`` on stacked parameters and buffers (leading task dimension N) as one callable
    of stacked inputs. N > 1 (or ``vmapped``): :meth:`Family.call`. N = 1: a copy of the module
    whose Linear layers are :class:`_TaskLinear` on the given tensors and whose buffers are the
    task's (shape (1, ...)), called directly: vmap's operations without vmap, so bitwise the same
    values (broadcasting a (1, n) buffer against (1, M, n) is right only because N = 1)."""
    if vmapped or next(iter(params.values())).shape[0] != 1:
        return lambda *args: fam.call(net, params, buffers, *args)
    import copy

    m = copy.deepcopy(fam.modules[net])
    linears = [name for name, sub in m.named_modules() if isinstance(sub, torch.nn.Linear)]
    if {f"{name}.{p}" for name in linears for p in ("weight", "bias")} != set(params):
        return lambda *args: fam.call(net, params, buffers, *args)  # parameters outside Linear layers
    for name in linears:
        parent, _, leaf = name.rpartition(".")
        setattr(m.get_submodule(parent), leaf, _TaskLinear(params[f"{name}.weight"], params[f"{name}.bias"]))
    for name, b in buffers.items():
        parent, _, leaf = name.rpartition(".")
        setattr(m.get_submodule(parent), leaf, b)
    return m


class _Nets:
    """V, D and pi bound to a stacked theta for one iteration (see :func:`_bind`); Adam acts on
    theta's own leaf tensors, so the iteration updates theta in place either way."""

    def __init__(self, fam: Family, theta: Theta, buf: dict, vmapped: bool):
        self.fam, self.theta, self.buf, self.vmapped = fam, theta, buf, vmapped
        self.nets = {net: _bind(fam, net, theta[net], buf[net], vmapped) for net in NETS}

    def __call__(self, net: str, *args: torch.Tensor) -> torch.Tensor:
        return self.nets[net](*args)

    def freeze(self, net: str) -> "_Nets":
        """The same networks with ``net``'s parameters detached (no gradient to them)."""
        return _Nets(self.fam, {**self.theta, net: {k: v.detach() for k, v in self.theta[net].items()}}, self.buf, self.vmapped)


def iteration(
    fam: Family,
    theta: Theta,
    xi: torch.Tensor,
    u_trim: torch.Tensor,
    s: DLearningSettings,
    gen: torch.Generator,
    times: dict[str, float] | None = None,
    reference: bool = False,
    extra_states: torch.Tensor | None = None,
) -> IterationStats:
    """One D-learning iteration on N tasks, in place on the stacked leaf tensors of ``theta``.

    collect: x_i ~ U(box), a_i = pi(x_i) + noise (saturated), x_i' = x_i + dt f(x_i, a_i; xi);
    evaluate: Adam on L_V, then on L_D with Vdot_i from the updated V; improve: Adam on L_pi on a
    separate batch of states, only pi's parameters updated (with the optional effort term and
    proximal term); then, if settings.pi_check_steps > 0, :func:`safeguard` keeps, halves or drops
    the policy step per task.

    ``times``, if given, receives the wall seconds of each phase ("data", "V", "D", "pi",
    "safeguard") and the process's CPU seconds in it ("data cpu", ...).
    ``reference=True`` runs the earlier path (vmap at N = 1 too, ``torch.optim.Adam``); the
    default path gives bitwise the same parameters (tests/train/test_train.py checks it).
    ``s.kernels == "fused"`` (and not ``reference``): the three Adam phases take their losses and
    gradients from train/fast.py (tests/train/test_fast.py compares them with autograd's).
    ``extra_states`` (N, k, n_x), if given, is appended to both sampled batches (the evaluation's
    x_i and the improvement's states): the hook through which certified adaptation
    (train/certified.py) trains on the certifier's counterexamples. None leaves the iteration as is.
    """
    sysm, dt = fam.system, fam.system.dt
    N = xi.shape[0]
    buf = fam.buffers(u_trim)
    xi32 = xi.to(train_dtype())[:, None, :]
    nets = _Nets(fam, theta, buf, vmapped=reference)
    adam_steps = _adam_steps_reference if reference else _adam_steps
    clock = [time.perf_counter(), time.process_time()]

    def lap(phase: str) -> None:
        now = [time.perf_counter(), time.process_time()]
        if times is not None:
            times[phase] = times.get(phase, 0.0) + now[0] - clock[0]
            times[f"{phase} cpu"] = times.get(f"{phase} cpu", 0.0) + now[1] - clock[1]
        clock[:] = now

    x = _with(sample_states(sysm, N, s.samples, gen, 1.0, s.near_fraction, s.near_scale), extra_states)
    with torch.no_grad():
        a = nets("pi", x)
        a = a + s.noise * fam.u_scale * torch.randn(a.shape, generator=gen)
        a = sysm.saturate(a)
        x_next = sysm.step(x, a, xi32)
    zero = torch.zeros(N, 1, sysm.n_x)
    u0 = u_trim.to(train_dtype())[:, None, :]
    z2 = fam.z2(x)
    M = x.shape[1]
    x_V = torch.cat([x, x_next, zero], dim=1)
    x_D, a_D = torch.cat([x, zero], 1), torch.cat([a, u0], 1)
    lap("data")

    def l_V():
        V_all = nets("V", x_V)
        return losses.loss_V(V_all[:, :M], V_all[:, M : 2 * M], V_all[:, -1], dt, s.v_loss, s.v_margin, s.v_w0, s.v_wneg, s.v_rate)

    fused = s.kernels == "fused" and not reference
    if fused:
        lv = _adam_steps_fused(theta["V"], s.v_lr, s.v_steps, lambda p, g: fast.VStep(fam.modules["V"], p, buf["V"], x_V, M, dt, s, grads=g))
    else:
        lv = adam_steps(theta["V"], s.v_lr, s.v_steps, l_V)

    with torch.no_grad():
        V_all = nets("V", x_V[:, : 2 * M])
        target = losses.vdot(V_all[:, :M], V_all[:, M:], dt)
    lap("V")

    def l_D():
        D_all = nets("D", x_D, a_D)
        return losses.loss_D(D_all[:, :-1], target, D_all[:, -1], z2, s.lam)

    if fused:
        ld = _adam_steps_fused(theta["D"], s.d_lr, s.d_steps,
                               lambda p, g: fast.DStep(fam.modules["D"], p, buf["D"], x_D, a_D, target, z2, s.lam, grads=g))
    else:
        ld = adam_steps(theta["D"], s.d_lr, s.d_steps, l_D)
    lap("D")

    x_pi = _with(sample_states(sysm, N, s.policy_samples, gen, s.policy_box_scale, s.near_fraction, s.near_scale), extra_states)
    z2_pi = fam.z2(x_pi)
    frozen = nets.freeze("D")

    with torch.no_grad():
        u_before = nets("pi", x_pi)

    def l_pi():
        u = nets("pi", x_pi)
        return losses.policy_objective(frozen("D", x_pi, u), u, u_before, u0, z2_pi, s, fam.u_scale)

    pi_before = {k: v.detach().clone() for k, v in theta["pi"].items()} if s.pi_check_steps > 0 else None
    if fused:
        lp = _adam_steps_fused(theta["pi"], s.pi_lr, s.pi_steps, lambda p, g: fast.PiStep(
            fam.modules["pi"], fam.modules["D"], p, buf, theta["D"], x_pi, z2_pi, u0, u_before, fam.u_scale, s, grads=g))
    else:
        lp = adam_steps(theta["pi"], s.pi_lr, s.pi_steps, l_pi)
    lap("pi")
    accepted = None
    if pi_before is not None:
        accepted = safeguard(fam, theta, pi_before, buf["pi"], xi32, s, gen, reference)
        lap("safeguard")
    return IterationStats(lv, ld, lp, accepted)


def _with(x: torch.Tensor, extra: torch.Tensor | None) -> torch.Tensor:
    """The sampled states x (N, M, n_x) followed by the extra ones (N, k, n_x), if any."""
    return x if extra is None else torch.cat([x, extra.to(x.dtype)], dim=1)


def rollout_success(fam: Family, pi_params: dict, buf_pi: dict, x0: torch.Tensor, xi32: torch.Tensor, steps: int,
                    vmapped: bool = False) -> torch.Tensor:
    """Per task, the fraction of Euler rollouts x_{k+1} = x_k + dt f(x_k, sat(pi(x_k)); xi) from x0
    (N, B, n_x) that stay finite and end with |z_steps| < |z_0|; shape (N,)."""
    sysm = fam.system
    x = x0
    with torch.no_grad():
        pi = _bind(fam, "pi", pi_params, buf_pi, vmapped)
        for _ in range(steps):
            x = sysm.step(x, sysm.saturate(pi(x)), xi32)
            x = torch.nan_to_num(x, nan=1e6, posinf=1e6, neginf=-1e6).clamp(-1e6, 1e6)
        ok = fam.z2(x) < fam.z2(x0)
    return ok.float().mean(-1)


def safeguard(fam: Family, theta: Theta, pi_before: dict, buf_pi: dict, xi32: torch.Tensor, s: DLearningSettings,
              gen: torch.Generator, vmapped: bool = False) -> torch.Tensor:
    """Keep, halve or drop each task's policy step (settings.pi_check_*), in place on theta["pi"].

    Candidates phi_before + alpha (phi_after - phi_before), alpha = 1, 1/2, .., 2^-backtracks, are
    tried in turn on the same rollout states; the first whose success fraction is at least the old
    policy's is kept, else alpha = 0. Returns the accepted alpha per task, shape (N,).
    """
    N = xi32.shape[0]
    x0 = sample_states(fam.system, N, s.pi_check_states, gen, s.pi_check_scale)
    after = {k: v.detach().clone() for k, v in theta["pi"].items()}
    base = rollout_success(fam, pi_before, buf_pi, x0, xi32, s.pi_check_steps, vmapped)
    alpha = torch.zeros(N)
    pending = torch.ones(N, dtype=torch.bool)
    for j in range(s.pi_check_backtracks + 1):
        a = 0.5**j
        cand = {k: pi_before[k] + a * (after[k] - pi_before[k]) for k in after}
        good = pending & (rollout_success(fam, cand, buf_pi, x0, xi32, s.pi_check_steps, vmapped) >= base)
        alpha = torch.where(good, torch.full_like(alpha, a), alpha)
        pending &= ~good
        if not bool(pending.any()):
            break
    with torch.no_grad():
        for k, v in theta["pi"].items():
            shape = (N,) + (1,) * (v.dim() - 1)
            v.copy_(pi_before[k] + alpha.reshape(shape) * (after[k] - pi_before[k]))
    return alpha


def pretrain_policy(fam: Family, theta: Theta, K: torch.Tensor, steps: int, gen: torch.Generator, lr: float = 3e-3) -> float:
    """Regress pi onto the saturated linear controller u_trim - K x (in place); returns the final loss.

    loss = mean |(pi(x) - sat(u_trim - K x)) / u_scale|^2 over states uniform in the box.
    """
    if steps <= 0:
        return 0.0
    sysm = fam.system
    params = {k: v.detach()[None].clone().requires_grad_(True) for k, v in theta["pi"].items()}
    pi = _bind(fam, "pi", params, fam.buffers(fam.u_nominal[None])["pi"])
    x = sample_states(sysm, 1, 4096, gen)
    target = sysm.saturate(fam.u_nominal - x @ K.to(train_dtype()).T)

    def loss():
        return (((pi(x) - target) / fam.u_scale) ** 2).mean()

    value = _adam_steps(params, lr, steps, loss)
    theta["pi"] = {k: v.detach()[0] for k, v in params.items()}
    return value
