"""The shared interface of systems.get(...): names, parameters, shapes, backends, equilibria."""

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
import torch

import systems
from tests.helpers import SYSTEM_NAMES, random_inputs, random_states


def test_names_and_unknown_system():
    assert set(SYSTEM_NAMES) <= set(systems.names())
    with pytest.raises(ValueError, match="valid systems: car, pendulum, pvtol, uav"):
        systems.get("cartpole")


def test_public_attributes(system):
    s = system
    assert s.name in SYSTEM_NAMES
    assert len(s.state_names) == s.n_x and len(s.input_names) == s.n_u
    lo, hi = s.box
    assert lo.shape == hi.shape == (s.n_x,) and bool((lo < 0).all() and (hi > 0).all())
    assert s.u_low.shape == s.u_high.shape == (s.n_u,)
    assert s.dt > 0 and s.horizon > 0
    p = s.params
    assert len(p.names) == p.nominal.shape[0] == p.low.shape[0] == p.high.shape[0]
    assert bool(((p.low <= p.nominal) & (p.nominal <= p.high)).all())
    assert len(p.ood) >= 1
    u_eq = s.u_eq(p.nominal)
    assert bool(((s.u_low < u_eq) & (u_eq < s.u_high)).all()), "trim must lie strictly inside the input bounds"
    text = str(s)
    for name in (*s.state_names, *s.input_names, *p.names):
        assert name in text


def test_xi_builder(system):
    p = system.params
    first = p.names[0]
    xi = system.xi(**{first: float(p.high[0])})
    assert xi[0] == p.high[0]
    assert torch.equal(xi[1:], p.nominal[1:])
    assert torch.equal(system.xi(), p.nominal)
    with pytest.raises(ValueError, match="unknown parameter name.*valid names"):
        system.xi(nonsense=1.0)
    with pytest.raises(ValueError, match="must be positive"):
        system.xi(m=-1.0) if "m" in p.names else system.xi(a=-1.0)


def test_sampler_stays_in_box_and_is_seeded(system):
    p = system.params
    a = p.sample(500, torch.Generator().manual_seed(3))
    b = p.sample(500, torch.Generator().manual_seed(3))
    assert a.shape == (500, p.dim) and torch.equal(a, b)
    assert bool(((a >= p.low) & (a <= p.high)).all())


def test_equilibrium_has_zero_derivative(system):
    s = system
    xis = torch.cat([s.params.sample(64, torch.Generator().manual_seed(0)), torch.stack(list(s.params.ood.values()))])
    f = s.f(s.x_eq.expand(len(xis), -1), s.u_eq(xis), xis)
    assert f.abs().max().item() < 1e-12


def test_every_parameter_changes_f(system):
    """Perturbing any one parameter by 10% changes f at generic states (the p_dy1 caveat)."""
    s = system
    gen = torch.Generator().manual_seed(1)
    x, u = random_states(s, 32, gen, 0.5), random_inputs(s, 32, gen)
    base = s.f(x, u, s.params.nominal)
    for i, name in enumerate(s.params.names):
        xi = s.params.nominal.clone()
        xi[i] *= 1.1
        change = (s.f(x, u, xi) - base).abs().max().item()
        assert change > 1e-6 * (1 + base.abs().max().item()), f"{s.name}: f does not depend on {name}"


def test_batch_broadcasting_tasks_by_states(system):
    """x (N, M, n) with xi (N, 1, p) equals N separate evaluations."""
    s = system
    gen = torch.Generator().manual_seed(2)
    N, M = 3, 5
    x = random_states(s, N * M, gen).reshape(N, M, s.n_x)
    u = random_inputs(s, N * M, gen).reshape(N, M, s.n_u)
    xi = s.params.sample(N, gen)
    batched = s.f(x, u, xi[:, None, :])
    assert batched.shape == (N, M, s.n_x)
    for j in range(N):
        torch.testing.assert_close(batched[j], s.f(x[j], u[j], xi[j]), rtol=1e-14, atol=1e-14)


def test_dtype_follows_state_and_bad_shape_is_reported(system):
    s = system
    x32 = torch.zeros(4, s.n_x, dtype=torch.float32)
    out = s.f(x32, s.u_eq().float().expand(4, -1), s.params.nominal)
    assert out.dtype == torch.float32
    with pytest.raises(ValueError, match="last dimension"):
        s.f(torch.zeros(4, s.n_x + 1, dtype=torch.float64), s.u_eq(), s.params.nominal)


def test_torch_and_casadi_agree(system):
    s = system
    xs, us, ps = ca.SX.sym("x", s.n_x), ca.SX.sym("u", s.n_u), ca.SX.sym("xi", s.params.dim)
    fn = ca.Function("f", [xs, us, ps], [s.f(xs, us, ps)])
    gen = torch.Generator().manual_seed(4)
    x, u = random_states(s, 50, gen), random_inputs(s, 50, gen)
    xi = torch.cat([s.params.sample(48, gen), torch.stack(list(s.params.ood.values()))])[:50]
    xi = torch.cat([xi, s.params.sample(50 - len(xi), gen)]) if len(xi) < 50 else xi
    ft = s.f(x, u, xi).numpy()
    fc = np.array(fn(x.numpy().T, u.numpy().T, xi.numpy().T)).T
    scale = 1 + np.abs(ft)
    assert np.max(np.abs(ft - fc) / scale) < 1e-10
    # numeric xi (not symbols) is accepted by the CasADi backend too
    f0 = s.f(xs, us, s.params.nominal)
    assert ca.depends_on(f0, xs) and not ca.depends_on(f0, ps)


def test_linearize_matches_casadi_jacobian(system):
    s = system
    xi = s.params.sample(1, torch.Generator().manual_seed(5))[0]
    A, B = s.linearize(xi)
    xs, us = ca.SX.sym("x", s.n_x), ca.SX.sym("u", s.n_u)
    f = s.f(xs, us, xi)
    jac = ca.Function("J", [xs, us], [ca.jacobian(f, xs), ca.jacobian(f, us)])
    Ac, Bc = (np.array(m) for m in jac(s.x_eq.numpy(), s.u_eq(xi).numpy()))
    np.testing.assert_allclose(A, Ac, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(B, Bc, rtol=1e-12, atol=1e-12)
    assert A.shape == (s.n_x, s.n_x) and B.shape == (s.n_x, s.n_u)


def test_euler_step_and_rollout_saturate(system):
    s = system
    gen = torch.Generator().manual_seed(6)
    x0 = random_states(s, 8, gen, 0.1)
    xi = s.params.nominal
    u = s.u_eq(xi).expand(8, -1)
    torch.testing.assert_close(s.step(x0, u, xi), x0 + s.dt * s.f(x0, u, xi))

    def huge(x):
        return torch.full((*x.shape[:-1], s.n_u), 1e6, dtype=x.dtype)

    r = s.rollout(huge, x0, xi, horizon=3, method="euler")
    assert r.x.shape == (4, 8, s.n_x) and r.u.shape == (3, 8, s.n_u)
    assert torch.equal(r.u, s.u_high.expand(3, 8, -1))
    torch.testing.assert_close(r.x[1], s.step(x0, s.u_high.expand(8, -1), xi))
    with pytest.raises(ValueError, match="method"):
        s.rollout(huge, x0, xi, horizon=1, method="midpoint")


def test_rk4_is_fourth_order(system):
    """Halving dt cuts the RK4 error over a fixed interval about 16-fold (against a fine reference)."""
    s = system
    gen = torch.Generator().manual_seed(7)
    x0 = random_states(s, 4, gen, 0.5)
    xi = s.params.nominal
    u = s.u_eq(xi) + 0.01 * (s.u_high - s.u_low)
    interval = 0.2

    def integrate(n):
        x = x0
        for _ in range(n):
            x = s.step_rk4(x, u, xi, dt=interval / n)
        return x

    ref = integrate(1024)
    coarse, fine = ((integrate(n) - ref).abs().max().item() for n in (16, 32))
    assert 14 < coarse / fine < 19


@pytest.mark.slow
def test_cli_prints_summaries_and_rejects_unknown():
    ok = subprocess.run([sys.executable, "-m", "systems", "pendulum"], capture_output=True, text=True)
    assert ok.returncode == 0 and "theta_dot" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "systems", "rocket"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown system 'rocket'" in bad.stderr and "Traceback" not in bad.stderr
