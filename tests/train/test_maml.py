"""MAML (cost baseline): its meta-gradient is the true second-order derivative through K steps."""

import torch

import systems
from train import maml
from train.dlearning import Family
from train.settings import TrainSettings, quick


def _data(s, gen, n=32):
    lo, hi = (b.double() for b in s.box)
    x = lo + (hi - lo) * torch.rand(n, s.n_x, generator=gen, dtype=torch.float64)
    a = s.u_low + (s.u_high - s.u_low) * torch.rand(n, s.n_u, generator=gen, dtype=torch.float64)
    x_pi = lo + (hi - lo) * torch.rand(n, s.n_x, generator=gen, dtype=torch.float64)
    return maml.TaskData(x, a, s.step(x, a, s.params.nominal), x_pi)


def test_maml_gradient_matches_finite_differences_through_two_steps():
    """Second order through K = 2 inner steps: d L_net(Theta^K) / d theta_net against central
    differences, for each network's own loss (the losses' stop-gradients make cross terms,
    e.g. L_D through the Vdot target, zero by definition, so each block is checked alone)."""
    s = systems.get("pendulum")
    settings = quick(TrainSettings())
    fam = Family(s, settings.nets, seed=0)
    for m in fam.modules.values():
        m.double()  # float64 buffers too, for a finite-difference check
    gen = torch.Generator().manual_seed(0)
    theta = {net: {k: v.double() for k, v in p.items()} for net, p in fam.initial_theta().items()}
    support, query = _data(s, gen), _data(s, gen)
    u_trim = s.u_eq().double()
    dl, K, alpha = settings.dlearning, 2, 1e-3

    def outer(th, net):
        final = maml.inner_loop(fam, th, support, dl, u_trim, K, alpha, create_graph=True)
        return maml.task_losses(fam, final, query, dl, u_trim, (net,))[net]

    for net in ("V", "D", "pi"):
        leaf = {n: {k: v.clone().requires_grad_(True) for k, v in p.items()} for n, p in theta.items()}
        grads = torch.autograd.grad(outer(leaf, net), list(leaf[net].values()))
        direction = {k: torch.randn(v.shape, generator=gen, dtype=torch.float64) for k, v in theta[net].items()}
        analytic = sum((g * direction[k]).sum() for g, k in zip(grads, leaf[net])).item()
        h = 1e-6

        def shifted(sign):
            th = {n: {k: v.clone().requires_grad_(True) for k, v in p.items()} for n, p in theta.items()}
            th[net] = {k: (v + sign * h * direction[k]).requires_grad_(True) for k, v in theta[net].items()}
            return th

        numeric = (outer(shifted(+1), net).item() - outer(shifted(-1), net).item()) / (2 * h)
        assert abs(analytic - numeric) <= 1e-5 * max(1.0, abs(numeric)), (net, analytic, numeric)
    # and the second-order terms matter: MAML's gradient differs from the first-order one
    leaf = {n: {k: v.clone().requires_grad_(True) for k, v in p.items()} for n, p in theta.items()}
    full = torch.autograd.grad(outer(leaf, "V"), list(leaf["V"].values()))
    first_order = maml.inner_loop(fam, leaf, support, dl, u_trim, K, alpha, create_graph=False)
    fo = torch.autograd.grad(maml.task_losses(fam, first_order, query, dl, u_trim, ("V",))["V"], list(first_order["V"].values()))
    assert max((a - b).abs().max().item() for a, b in zip(full, fo)) > 1e-9


def test_reptile_direction_is_first_order_and_moves_all_networks():
    s = systems.get("pendulum")
    settings = quick(TrainSettings())
    fam = Family(s, settings.nets, seed=0)
    theta = fam.initial_theta()
    delta = maml.reptile_direction(fam, theta, s.params.nominal, settings.dlearning, 2, 1e-3, torch.Generator().manual_seed(1))
    for net in ("V", "D", "pi"):
        assert any(v.abs().max() > 0 for v in delta[net].values()), net
        assert all(not v.requires_grad for v in delta[net].values())
