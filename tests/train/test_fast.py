"""The fused D-learning steps (train/fast.py) against autograd: losses and gradients in float64
on small sizes (every loss form, both V and D forms, N = 1 and N = 2), and whole iterations of
both kernel settings in float32 and in float64 (train.nets.train_dtype: equal up to rounding)."""

import dataclasses

import pytest
import torch

from train import fast, learn, losses
from train.dlearning import iteration, sample_states, stack
from train.settings import SettingsError, apply_overrides, for_system, quick

#: float64 gradients of the fused steps agree with autograd's to this relative tolerance (the
#: only differences are summation order and 1/(|z|^2 + lam) multiplied instead of divided)
RTOL64 = 1e-10


def _setup(name: str, N: int, changes: dict, seed: int = 0):
    settings = quick(for_system(name, seed=seed))
    for key, value in changes.items():
        section, field = key.split(".")
        setattr(getattr(settings, section), field, value)
    fam, state = learn.initial_state(settings)
    xi = fam.system.params.sample(N, torch.Generator().manual_seed(1))
    theta = {net: {k: v.double().requires_grad_(True) for k, v in d.items()} for net, d in stack(state.theta, N).items()}
    buf = {net: {k: b.double() for k, b in d.items()} for net, d in fam.buffers(fam.system.u_eq(xi)).items()}
    return settings.dlearning, fam, theta, buf, xi


def _call(fam, net, theta, buf, *args):
    """Network ``net`` through torch.func (vmap over tasks), float64: the autograd reference."""
    return fam.call(net, theta[net], buf[net], *args)


def _close(fused: list[torch.Tensor], ref: tuple[torch.Tensor, ...], names: list[str]) -> None:
    scale = max(float(g.abs().max()) for g in ref)
    for name, a, b in zip(names, fused, ref):
        torch.testing.assert_close(a, b, rtol=RTOL64, atol=RTOL64 * scale, msg=lambda m: f"{name}: {m}")


CASES = [
    ("pendulum", 1, {}),
    ("pendulum", 2, {"dlearning.v_loss": "paper"}),
    ("car", 1, {"nets.v_form": "plain", "nets.d_form": "affine", "dlearning.v_loss": "paper"}),
    ("uav", 2, {"dlearning.v_loss": "rate", "dlearning.pi_loss": "sharp", "dlearning.pi_effort": 0.1, "dlearning.pi_prox": 0.5}),
    ("pendulum", 1, {"nets.d_form": "affine", "dlearning.pi_effort": 0.2, "dlearning.pi_prox": 0.3}),
]


def _batches(s, fam, theta, buf, xi, M: int = 48, P: int = 40):
    gen = torch.Generator().manual_seed(3)
    sysm = fam.system
    x = sample_states(sysm, xi.shape[0], M, gen).double()
    with torch.no_grad():
        a = sysm.saturate(_call(fam, "pi", theta, buf, x) + 0.3 * fam.u_scale * torch.randn(x.shape[0], M, sysm.n_u, generator=gen))
        x_next = sysm.step(x, a, xi.double()[:, None, :])
    zero = torch.zeros(x.shape[0], 1, sysm.n_x, dtype=torch.float64)
    x_pi = sample_states(sysm, xi.shape[0], P, gen, 0.75).double()
    return x, a, x_next, zero, x_pi


@pytest.mark.parametrize("sparse_below", [0.0, 1.0])  # dense backward; only the rows with dL/dV != 0
@pytest.mark.parametrize("name, N, changes", CASES)
def test_fused_V_step_equals_autograd_in_float64(name, N, changes, sparse_below):
    s, fam, theta, buf, xi = _setup(name, N, changes)
    x, _, x_next, zero, _ = _batches(s, fam, theta, buf, xi)
    M, dt = x.shape[1], fam.system.dt
    x_V = torch.cat([x, x_next, zero], 1)
    V = _call(fam, "V", theta, buf, x_V)
    L = losses.loss_V(V[:, :M], V[:, M : 2 * M], V[:, -1], dt, s.v_loss, s.v_margin, s.v_w0, s.v_wneg, s.v_rate)
    ref = torch.autograd.grad(L.sum(), list(theta["V"].values()))
    step = fast.VStep(fam.modules["V"], theta["V"], buf["V"], x_V, M, dt, s, sparse_below)
    loss, grads = step(True)
    torch.testing.assert_close(loss, L.detach(), rtol=RTOL64, atol=0)
    _close(grads, ref, list(theta["V"]))
    assert any(float(g.abs().max()) > 0 for g in grads)
    if sparse_below == 1.0 and name == "pendulum" and N == 1:  # the sparse case really leaves rows out
        V = step.values()
        g = torch.cat(fast.grad_V(V[:, :M], V[:, M : 2 * M], V[:, -1:], dt, s), 1)
        assert 0 < int((g != 0).sum()) < g.shape[1] - 1


@pytest.mark.parametrize("name, N, changes", CASES)
def test_fused_D_step_equals_autograd_in_float64(name, N, changes):
    s, fam, theta, buf, xi = _setup(name, N, changes)
    x, a, x_next, zero, _ = _batches(s, fam, theta, buf, xi)
    dt = fam.system.dt
    with torch.no_grad():
        target = losses.vdot(_call(fam, "V", theta, buf, x), _call(fam, "V", theta, buf, x_next), dt)
    x_D, a_D = torch.cat([x, zero], 1), torch.cat([a, buf["pi"]["u_trim"][:, None, :]], 1)
    z2 = fam.z2(x).double()
    D = _call(fam, "D", theta, buf, x_D, a_D)
    L = losses.loss_D(D[:, :-1], target, D[:, -1], z2, s.lam)
    ref = torch.autograd.grad(L.sum(), list(theta["D"].values()))
    loss, grads = fast.DStep(fam.modules["D"], theta["D"], buf["D"], x_D, a_D, target, z2, s.lam)(True)
    torch.testing.assert_close(loss, L.detach(), rtol=RTOL64, atol=0)
    _close(grads, ref, list(theta["D"]))


@pytest.mark.parametrize("name, N, changes", CASES)
def test_fused_pi_step_equals_autograd_in_float64(name, N, changes):
    s, fam, theta, buf, xi = _setup(name, N, changes)
    *_, x_pi = _batches(s, fam, theta, buf, xi)
    z2 = fam.z2(x_pi).double()
    u0 = buf["pi"]["u_trim"][:, None, :]
    u_scale = fam.u_scale.double()
    with torch.no_grad():  # a policy that has moved since the data (the proximal term is not 0)
        u_before = _call(fam, "pi", theta, buf, x_pi) + 0.05 * u_scale * torch.randn(x_pi.shape[:2] + (fam.system.n_u,), dtype=torch.float64)
    D_frozen = {k: v.detach() for k, v in theta["D"].items()}
    u = _call(fam, "pi", theta, buf, x_pi)
    saturated = ((u == buf["pi"]["u_low"][:, None, :]) | (u == buf["pi"]["u_high"][:, None, :])).any()
    L = losses.policy_objective(fam.call("D", D_frozen, buf["D"], x_pi, u), u, u_before, u0, z2, s, u_scale)
    ref = torch.autograd.grad(L.sum(), list(theta["pi"].values()))
    step = fast.PiStep(fam.modules["pi"], fam.modules["D"], theta["pi"], buf, theta["D"], x_pi, z2, u0, u_before, u_scale, s)
    loss, grads = step(True)
    torch.testing.assert_close(loss, L.detach(), rtol=RTOL64, atol=0)
    _close(grads, ref, list(theta["pi"]))
    assert float(grads[0].abs().max()) > 0, "pi's first layer gets a gradient"
    if name == "uav":
        assert saturated, "the uav case exercises the clamp (saturated inputs get no gradient)"


def _iterate(name: str, N: int, changes: dict, kernels: str, iterations: int = 2):
    settings = quick(for_system(name, seed=0))
    for key, value in changes.items():
        section, field = key.split(".")
        setattr(getattr(settings, section), field, value)
    dl = dataclasses.replace(settings.dlearning, v_steps=15, d_steps=15, pi_steps=8, kernels=kernels)
    fam, state = learn.initial_state(settings)
    xi = fam.system.params.sample(N, torch.Generator().manual_seed(1))
    T, gen = stack(state.theta, N), torch.Generator().manual_seed(5)
    extra = torch.zeros(N, 3, fam.system.n_x) + 0.1
    stats = [iteration(fam, T, xi, fam.system.u_eq(xi), dl, gen, extra_states=extra) for _ in range(iterations)]
    x = sample_states(fam.system, N, 64, torch.Generator().manual_seed(9))
    buf = fam.buffers(fam.system.u_eq(xi))
    with torch.no_grad():
        u = fam.call("pi", T["pi"], buf["pi"], x)
        values = {"V": fam.call("V", T["V"], buf["V"], x), "D": fam.call("D", T["D"], buf["D"], x, u), "pi": u}
    return T, stats, values


ITERATION_CASES = [
    ("pendulum", 1, {}),
    ("pendulum", 3, {"dlearning.pi_check_steps": 10}),
    ("car", 1, {"nets.v_form": "plain", "nets.d_form": "affine", "dlearning.v_loss": "paper"}),
]


@pytest.mark.parametrize("name, N, changes", ITERATION_CASES[:2])
def test_fused_iterations_equal_the_autograd_ones_up_to_rounding(name, N, changes):
    """Two float32 iterations (with extra states, and the safeguard on): the losses and the
    learned V, D and pi (on 64 states) of the two kernel settings agree to float32 rounding as it
    grows over 2 x (15 + 15 + 8) Adam steps (single parameters may differ more: Adam's step is
    about lr sign(g) where a gradient is near 0, so rounding noise there moves a weight by ~lr).
    The car's case runs in float64 only (below): its float32 trajectory passes a ReLU within
    float32 rounding of its kink, so equivalent roundings may take either side."""
    (A, sa, va), (B, sb, vb) = _iterate(name, N, changes, "autograd"), _iterate(name, N, changes, "fused")
    for x, y in zip(sa, sb):
        assert (x.loss_V, x.loss_D, x.loss_pi) == pytest.approx((y.loss_V, y.loss_D, y.loss_pi), rel=1e-4, abs=1e-6)
        assert (x.accepted is None) == (y.accepted is None) and (x.accepted is None or torch.equal(x.accepted, y.accepted))
    for net in va:
        torch.testing.assert_close(vb[net], va[net], rtol=1e-3, atol=1e-3 * float(va[net].abs().max()), msg=net)
    assert any(not torch.equal(A[n][k], B[n][k]) for n in A for k in A[n]), "the fused path really ran"


@pytest.fixture
def float64_training():
    """Networks made and trained in float64 (train.nets.train_dtype is torch's default dtype)."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


@pytest.mark.slow
@pytest.mark.parametrize("name, N, changes", ITERATION_CASES)
def test_fused_iterations_equal_the_autograd_ones_in_float64(name, N, changes, float64_training):
    """The same two iterations in float64: the rounding differences are about 1e-16 relative (a ReLU
    input would have to lie that close to its kink to take another branch), so the two kernel
    settings agree to 1e-9 in the losses and in the learned V, D and pi (on 64 states), and every
    parameter to 1e-7."""
    (A, sa, va), (B, sb, vb) = _iterate(name, N, changes, "autograd"), _iterate(name, N, changes, "fused")
    assert all(p.dtype == torch.float64 for T in (A, B) for n in T for p in T[n].values())
    for x, y in zip(sa, sb):
        assert (x.loss_V, x.loss_D, x.loss_pi) == pytest.approx((y.loss_V, y.loss_D, y.loss_pi), rel=1e-9, abs=1e-12)
        assert (x.accepted is None) == (y.accepted is None) and (x.accepted is None or torch.equal(x.accepted, y.accepted))
    for net in va:
        assert va[net].dtype == torch.float64
        torch.testing.assert_close(vb[net], va[net], rtol=1e-9, atol=1e-9 * float(va[net].abs().max()), msg=net)
    for n in A:
        for k in A[n]:
            torch.testing.assert_close(B[n][k], A[n][k], rtol=1e-7, atol=1e-9, msg=f"{n}.{k}")
    assert any(not torch.equal(A[n][k], B[n][k]) for n in A for k in A[n]), "the fused path really ran"


def test_kernels_setting_from_overrides():
    settings = for_system("pendulum")
    assert settings.dlearning.kernels == "autograd"
    settings = apply_overrides(settings, ["dlearning.kernels=fused"])
    assert settings.dlearning.kernels == "fused"
    with pytest.raises(SettingsError, match="kernels"):
        apply_overrides(settings, ["dlearning.kernels=jit"])


def test_fused_mlp_rejects_other_layers():
    seq = torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.Sigmoid(), torch.nn.Linear(4, 1))
    params = {f"{k}": v[None] for k, v in seq.named_parameters()}
    with pytest.raises(ValueError, match="fused kernels"):
        fast._MLP(seq, "", params, 5)


def test_reference_flag_ignores_the_kernels_setting():
    """``reference=True`` (the benchmark's and equality tests' earlier path) is autograd whatever
    ``kernels`` says: bit for bit the same parameters with either setting."""
    settings = quick(for_system("pendulum", seed=0))
    fam, state = learn.initial_state(settings)
    xi = fam.system.params.nominal[None]
    ends = []
    for kernels in ("autograd", "fused"):
        dl = dataclasses.replace(settings.dlearning, v_steps=5, d_steps=5, pi_steps=3, kernels=kernels)
        T = stack(state.theta, 1)
        iteration(fam, T, xi, fam.system.u_eq(xi), dl, torch.Generator().manual_seed(2), reference=True)
        ends.append(T)
    assert all(torch.equal(ends[0][n][k], ends[1][n][k]) for n in ends[0] for k in ends[0][n])
