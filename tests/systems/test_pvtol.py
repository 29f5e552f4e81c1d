"""PVTOL (planar quadrotor) against an independent numpy model, its trim, linearisation, LQR and bounds."""

import casadi as ca
import numpy as np
import pytest
import torch

import certify  # noqa: F401  (registers the dynamics backend)
import systems
from certify import Interval
from systems import pvtol as pvtol_module
from tests.helpers import random_inputs, random_states
from train import lqr, metrics

pvtol = systems.get("pvtol")
G = 9.8


def reference_f(x, u, xi):
    """Hand-written planar quadrotor: thrust T = u1 + u2 along (-sin theta, cos theta), torque arm (u1 - u2)."""
    _, _, theta, vx, vy, omega = x
    u1, u2 = u
    m, inertia, arm = xi
    T = u1 + u2
    return np.array([vx, vy, omega, -T * np.sin(theta) / m, T * np.cos(theta) / m - G, arm * (u1 - u2) / inertia])


def _samples(n, seed):
    gen = torch.Generator().manual_seed(seed)
    x, u = random_states(pvtol, n, gen), random_inputs(pvtol, n, gen)
    xi = torch.cat([pvtol.params.sample(n - 1, gen), pvtol.params.ood["m1.5"][None]])
    return x, u, xi


def test_torch_matches_numpy_reference():
    x, u, xi = _samples(50, 31)
    ours = pvtol.f(x, u, xi).numpy()
    for i in range(len(x)):
        np.testing.assert_allclose(ours[i], reference_f(x[i].numpy(), u[i].numpy(), xi[i].numpy()), rtol=1e-13, atol=1e-12)


def test_casadi_matches_numpy_reference():
    xs, us, ps = ca.SX.sym("x", 6), ca.SX.sym("u", 2), ca.SX.sym("xi", 3)
    fn = ca.Function("f", [xs, us, ps], [pvtol.f(xs, us, ps)])
    x, u, xi = _samples(50, 32)
    for i in range(len(x)):
        xn, un, pn = x[i].numpy(), u[i].numpy(), xi[i].numpy()
        np.testing.assert_allclose(np.array(fn(xn, un, pn)).ravel(), reference_f(xn, un, pn), rtol=1e-13, atol=1e-12)


def test_sign_convention():
    """Tilted by +theta at hover thrust the vehicle accelerates to -px; u1 > u2 spins it to +theta."""
    x = torch.zeros(6, dtype=torch.float64)
    x[2] = 0.2
    f = pvtol.f(x, pvtol.u_eq(), pvtol.params.nominal)
    assert f[3].item() == pytest.approx(-2 * 19.6 * np.sin(0.2) / 4.0, rel=1e-14) and f[3].item() < 0
    u = pvtol.u_eq() + torch.tensor([1.0, -1.0], dtype=torch.float64)
    f = pvtol.f(pvtol.x_eq, u, pvtol.params.nominal)
    assert f[5].item() == pytest.approx(2 * 0.25 / 0.0475, rel=1e-14)


def test_trim_is_an_equilibrium_over_the_training_box():
    p = pvtol.params
    corners = torch.stack([torch.where(torch.tensor([(k >> j) & 1 for j in range(3)], dtype=torch.bool), p.high, p.low)
                           for k in range(8)])
    xis = torch.cat([p.sample(256, torch.Generator().manual_seed(33)), corners, p.ood["m1.5"][None]])
    u = pvtol.u_eq(xis)
    torch.testing.assert_close(u, (xis[:, :1] * G / 2).expand(-1, 2))
    assert bool(((u > pvtol.u_low) & (u < pvtol.u_high)).all())
    assert pvtol.f(pvtol.x_eq.expand(len(xis), -1), u, xis).abs().max().item() < 1e-12


def test_ood_mass_lies_outside_the_training_box():
    p = pvtol.params
    ood = p.ood["m1.5"]
    assert ood[0] == 1.5 * p.nominal[0] and ood[0] > p.high[0]
    assert torch.equal(ood[1:], p.nominal[1:])


def test_every_parameter_changes_f():
    x, u, _ = _samples(32, 34)
    base = pvtol.f(x, u, pvtol.params.nominal)
    for i, name in enumerate(pvtol.params.names):
        xi = pvtol.params.nominal.clone()
        xi[i] *= 1.1
        assert (pvtol.f(x, u, xi) - base).abs().max().item() > 1e-3, f"f does not depend on {name}"


def test_linearisation_matches_finite_differences():
    gen = torch.Generator().manual_seed(35)
    for xi in (pvtol.params.nominal, pvtol.params.sample(1, gen)[0]):
        x0, u0 = random_states(pvtol, 1, gen, 0.5)[0], random_inputs(pvtol, 1, gen)[0]
        for x, u in ((None, None), (x0, u0)):
            A, B = pvtol.linearize(xi, x, u)
            xn = (pvtol.x_eq if x is None else x).numpy()
            un = (pvtol.u_eq(xi) if u is None else u).numpy()
            h = 1e-6
            Afd = np.stack([(reference_f(xn + h * e, un, xi.numpy()) - reference_f(xn - h * e, un, xi.numpy())) / (2 * h)
                            for e in np.eye(6)], axis=1)
            Bfd = np.stack([(reference_f(xn, un + h * e, xi.numpy()) - reference_f(xn, un - h * e, xi.numpy())) / (2 * h)
                            for e in np.eye(2)], axis=1)
            np.testing.assert_allclose(A, Afd, atol=1e-6)
            np.testing.assert_allclose(B, Bfd, atol=1e-6)


def test_lqr_keeps_the_closed_loop_slow_enough_for_euler():
    A, B = pvtol.linearize()
    Q, R = lqr.weights(pvtol)
    _, _, E = lqr.lqr(A, B, Q, R)
    assert bool((E.real < 0).all())
    assert np.abs(E).max() * pvtol.dt < 1.0  # about 0.65: well inside Euler's |1 + dt lambda| < 1 for real lambda


@pytest.mark.parametrize("key", ["nominal", "m1.5"])
def test_lqr_stabilises_half_the_box(key):
    """The nominal LQR, trimmed for the task, brings all 64 evaluation states (half the box) to
    |x| <= 0.3 and keeps them there within the horizon (RK4), at nominal and at the OOD mass."""
    xi = pvtol.params.nominal if key == "nominal" else pvtol.params.ood[key]
    pi, _ = lqr.controller(pvtol, xi)
    x0 = metrics.evaluation_states(pvtol)
    assert x0.abs().max().item() <= 0.5
    assert metrics.evaluate(pvtol, pi, xi, x0).success_rate == 1.0


def _inside(iv, n, gen):
    """n uniform samples in each box of ``iv`` plus its two extreme corners: (n + 2, *iv.shape)."""
    r = torch.rand(n, *iv.lo.shape, generator=gen, dtype=torch.float64)
    pts = torch.minimum(torch.maximum(iv.lo + (iv.hi - iv.lo) * r, iv.lo), iv.hi)
    return torch.cat([pts, iv.lo[None], iv.hi[None]])


def test_bounds_enclose_f_on_random_boxes():
    """certify's Interval backend: f on boxes of x, u and xi encloses f at samples (and corners) of them."""
    gen = torch.Generator().manual_seed(36)
    lo, hi = pvtol.box
    for rel in (1e-3, 0.1, 0.5):
        c = lo + (hi - lo) * torch.rand(16, 6, generator=gen, dtype=torch.float64)
        half = 0.5 * rel * (hi - lo) * torch.rand(16, 6, generator=gen, dtype=torch.float64)
        bx = Interval(torch.maximum(c - half, lo), torch.minimum(c + half, hi))
        cu = pvtol.u_low + (pvtol.u_high - pvtol.u_low) * torch.rand(16, 2, generator=gen, dtype=torch.float64)
        bu = Interval(cu - rel, cu + rel)
        xi0 = pvtol.params.sample(16, gen)
        bxi = Interval(xi0 * (1 - 0.05 * rel), xi0 * (1 + 0.05 * rel))
        x, u, xi = (_inside(iv, 64, gen) for iv in (bx, bu, bxi))
        out = pvtol.f(bx, bu, bxi)
        v = pvtol.f(x, u, xi)
        assert bool(((out.lo <= v) & (v <= out.hi)).all())


def test_module_constants_match_the_system():
    assert float(pvtol.u_high[0]) == pvtol_module.U_MAX == pytest.approx(4.0 * G)
    assert pvtol.lqr_r == pvtol_module.LQR_R and pvtol.report_slices == pvtol_module.REPORT_SLICES
