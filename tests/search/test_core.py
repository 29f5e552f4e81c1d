"""The proven core (certify.search.core): every per-box rate is a lower bound of the true pointwise
margin of the matrix condition, a verified ellipsoid holds that condition at every sampled state
of it, its trajectories stay in it and converge, and an unstable loop is never given a core."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import systems
from certify.certificate.document import Evidence
from certify.bounds.closedloop import ClosedLoop
from certify.search.core import CoreSettings, _exact_symmetric, _gamma_continuous, _gamma_discrete, core_certificate
from certify.bounds.intervals import Interval
from certify.bounds.jets import Jet
from certify.search.lmi import local_certificate
from train import lqr
from train.nets import LinearPolicy
from tests.helpers import committed

D64 = torch.float64
SETTINGS = CoreSettings(max_boxes=4096, refine_steps=4)


@pytest.fixture(scope="module")
def loop():
    s = systems.get("pendulum")
    xi = s.xi(m=3, L=1, b=1)
    pi, V = lqr.controller(s, xi, design_xi=xi)
    return s, xi, pi, V


def _jacobians(cl: ClosedLoop, x: torch.Tensor) -> torch.Tensor:
    """Df at each state, by autograd (float64)."""
    return torch.stack([torch.autograd.functional.jacobian(lambda z: cl.f64(z.unsqueeze(0))[0], xi) for xi in x])


def _margin(A: torch.Tensor, P: torch.Tensor, time: str, dt: float) -> torch.Tensor:
    """-lambda_max of the matrix condition at each Jacobian (the true pointwise rate)."""
    if time == "continuous":
        N = A.transpose(-1, -2) @ P + P @ A
    else:
        Ad = torch.eye(A.shape[-1], dtype=D64) + dt * A
        N = Ad.transpose(-1, -2) @ P @ Ad - P
    return -torch.linalg.eigvalsh(0.5 * (N + N.transpose(-1, -2)))[..., -1]


@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_per_box_rate_is_below_the_pointwise_margin(loop, time):
    s, xi, pi, V = loop
    cl = ClosedLoop(s, V, pi, xi, time=time)
    P = V.P.detach().to(D64)
    g = torch.Generator().manual_seed(0)
    centre = (torch.rand(64, 2, generator=g, dtype=D64) - 0.5) * torch.tensor([1.0, 3.0], dtype=D64)
    half = torch.rand(64, 2, generator=g, dtype=D64) * torch.tensor([0.2, 0.6], dtype=D64)
    X = Interval(centre - half, centre + half)
    A = cl.f(Jet.seed(X, 1)).grad
    gb = _gamma_continuous(A, P) if time == "continuous" else _gamma_discrete(A, P, cl.dt)
    for b in range(64):
        pts = X.lo[b] + (X.hi[b] - X.lo[b]) * torch.rand(40, 2, generator=g, dtype=D64)
        true = _margin(_jacobians(cl, pts), P, time, cl.dt)
        assert float(gb[b]) <= float(true.min()) + 1e-12, (b, float(gb[b]), float(true.min()))
    assert bool((gb > 0).any()) and bool((gb < 0).any())  # both outcomes occur: the check is not vacuous


@pytest.mark.slow
@pytest.mark.parametrize("time", ["continuous", "discrete"])
def test_a_verified_core_holds_everywhere_it_claims(loop, time):
    s, xi, pi, V = loop
    cl = ClosedLoop(s, V, pi, xi, time=time)
    lmi = local_certificate(cl)
    core = core_certificate(cl, lmi.P, lmi.c, SETTINGS)
    assert core.status == "verified" and core.c >= lmi.c  # grown from the LMI's level (2.5x here in continuous time)
    P = torch.as_tensor(core.P)
    # states of E_c (uniform in it): the pointwise matrix condition holds at every one
    g = torch.Generator().manual_seed(1)
    L = torch.linalg.cholesky(P)
    u = torch.randn(3000, 2, generator=g, dtype=D64)
    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(3000, 1, generator=g, dtype=D64).sqrt()
    x = torch.linalg.solve_triangular(L.T, (math.sqrt(core.c) * u).T, upper=True).T  # x^T P x = c |u|^2
    assert float(((x @ P) * x).sum(-1).max()) <= core.c * (1 + 1e-9)
    assert float(_margin(_jacobians(cl, x[:400]), P, time, cl.dt).min()) > 0
    # and its trajectories stay in it and converge (Euler map of the certificate, or RK4 of the flow)
    with torch.no_grad():
        W0 = ((x @ P) * x).sum(-1)
        for _ in range(600):
            x = cl.step64(x) if time == "discrete" else s.step_rk4(x, cl.u64(x), cl.xi_point, 0.002)
            W = ((x @ P) * x).sum(-1)
            assert bool((W <= core.c * (1 + 1e-9)).all())
        assert float(W.max()) < 0.05 * float(W0.max())


@pytest.mark.slow
def test_an_unstable_loop_gets_no_core(loop):
    s, xi, pi, V = loop
    bad = LinearPolicy(-pi.K.detach().clone(), pi.u_trim, s.u_low, s.u_high)  # positive feedback
    cl = ClosedLoop(s, V, bad, xi)
    core = core_certificate(cl, V.P.detach().numpy(), 1e-3, SETTINGS)
    assert core.status == "undecided" and core.c == 0.0


@pytest.mark.slow
def test_one_box_levels_below_the_halvings_are_kept_when_splitting_proves_none(loop):
    """max_boxes = 1 (no splitting) and one halving: only the deep one-box search finds a level, and
    it is a level the default search proves too (so below the largest)."""
    s, xi, pi, V = loop
    cl = ClosedLoop(s, V, pi, xi)
    P = V.P.detach().double().numpy()
    shallow = CoreSettings(max_halvings=1, max_boxes=1, deep_halvings=0, refine_steps=2)
    assert core_certificate(cl, P, math.inf, shallow).status == "undecided"
    deep = core_certificate(cl, P, math.inf, CoreSettings(max_halvings=1, max_boxes=1, refine_steps=2))
    full = core_certificate(cl, P, math.inf, SETTINGS)
    assert deep.status == "verified" and full.status == "verified" and 0 < deep.c <= full.c


@pytest.mark.slow
def test_without_an_lmi_ellipsoid_the_core_is_tried_in_a_quadratic_Vs_own_matrix(loop, monkeypatch):
    """The LMI finds no ellipsoid and its P gives no core (an offset loop, e.g. the Reptile-adapted UAV
    with V from certify.search.lyapunov): the core in V's own S gives rho0."""
    from certify.search import roa
    from certify.search.lmi import LocalCertificate
    from tests.search.test_roa import SMALL

    real = roa.local_certificate

    def no_lmi(cl, settings, P_x=None):
        if P_x is not None:
            return real(cl, settings, P_x=P_x)
        return LocalCertificate(Evidence.UNDECIDED, "planted: no ellipsoid", cl.time, P=-np.eye(cl.n_x))

    monkeypatch.setattr(roa, "local_certificate", no_lmi)
    s, xi, pi, V = loop
    r = roa.region_of_attraction(ClosedLoop(s, V, pi, xi), SMALL)
    assert r.core is not None and r.core.status == "verified"
    assert np.allclose(r.core.P, V.P.detach().double().numpy(), rtol=1e-12, atol=0)
    assert r.status == "verified" and r.rho0 > 0 and r.rho >= r.rho0


def test_the_root_box_holds_E_c_by_a_margin_the_checker_proves():
    """For the Reptile-adapted UAV's P (V from pi's linearisation; condition number ~1600) the core's
    root box faces lie outside E_c by a margin certify.check's test proves on every face (at 1e-6 it
    failed along x_9), widened only along the coordinates that need it."""

    from certify.check import above_on_hyperplane
    from certify.search.core import root_half_widths
    from certify.search.lyapunov import linearised_P

    ck = committed("uav_reptile")
    P = _exact_symmetric(linearised_P(ClosedLoop(ck.system, ck.V, ck.pi, ck.xi), *lqr.weights(ck.system)))
    for c in (1e-4, 0.0012243177604903495, 0.02):
        half = root_half_widths(P, c)
        assert all(above_on_hyperplane(P, d, float(s * half[d]), c) > 0 for d in range(12) for s in (-1.0, 1.0))
    # (and a well-conditioned P keeps the 1e-6 of before, so earlier partitions are unchanged)
    s = systems.get("pendulum")
    _, V = lqr.controller(s)
    S = _exact_symmetric(V.P.double().numpy())
    assert np.array_equal(root_half_widths(S, 0.01), np.sqrt(0.01 * np.diag(np.linalg.inv(S))) * (1 + 1e-6))


@pytest.mark.slow
def test_the_pipeline_uses_the_core_when_it_beats_the_lmi(loop):
    from certify.search.roa import CORE, RoASettings, region_of_attraction
    from tests.search.test_roa import SMALL

    s, xi, pi, V = loop
    r = region_of_attraction(ClosedLoop(s, V, pi, xi), SMALL)
    assert r.core is not None and r.core.status == "verified"
    assert r.inner.method == CORE and r.rho0 > r.local.c
    off = region_of_attraction(ClosedLoop(s, V, pi, xi), RoASettings(**{**SMALL.__dict__, "core": None}))
    assert off.core is None and off.rho0 < r.rho0 and r.rho >= off.rho * (1 - 1e-9)
    assert np.isfinite(r.rho)


def _saturation_level(pi: LinearPolicy, P: np.ndarray) -> float:
    """The largest c at which the LQR's u_trim - K x reaches no lower input bound on E_c."""
    K = pi.K.double().numpy()
    return float(min((np.asarray(pi.u_trim - pi.u_low) / np.sqrt(np.einsum("ij,jk,ik->i", K, np.linalg.inv(P), K))) ** 2))


@pytest.mark.slow
@pytest.mark.parametrize("system", ["pendulum", "uav"])
def test_ellipsoid_refinement_encloses_the_jacobian_at_every_state_of_the_ellipsoid(system):
    """pi's affine nodes clipped to their range over E_c: the Jacobian enclosure of a box stays
    sound at the box's states inside E_c, even where the box itself reaches a saturation."""
    from certify.search.core import ellipsoid_refinement
    from certify.bounds.quadratic import affine_nodes

    s = systems.get(system)
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)
    cl = ClosedLoop(s, V, pi, xi)
    assert affine_nodes(cl.pi.gm, s.n_x)  # the LQR's pre-saturation value is recognised as affine
    P = V.P.detach().to(D64).numpy()
    P = np.triu(P) + np.triu(P, 1).T
    c_sat = _saturation_level(pi, P)
    g = torch.Generator().manual_seed(3)
    for c in (0.5 * c_sat, 2.0 * c_sat):  # without, then with saturating states in E_c
        ref = ellipsoid_refinement(cl, P, c)
        half = torch.as_tensor(np.sqrt(c * np.diag(np.linalg.inv(P))), dtype=D64)
        X = Interval(-half.unsqueeze(0), half.unsqueeze(0))
        A = cl.f(Jet.seed(X, 1), refine=ref).grad[0]
        u = torch.randn(300, s.n_x, generator=g, dtype=D64)
        u = u / u.norm(dim=-1, keepdim=True) * torch.rand(300, 1, generator=g, dtype=D64) ** (1 / s.n_x)
        L = np.linalg.cholesky(P)
        x = torch.as_tensor(np.linalg.solve(L.T, (math.sqrt(c) * u.numpy()).T).T)
        J = _jacobians(cl, x)
        assert bool(((J >= A.lo - 1e-12) & (J <= A.hi + 1e-12)).all()), c
    # below saturation the refined enclosure is much tighter than the plain one over the same box
    c = 0.5 * c_sat
    half = torch.as_tensor(np.sqrt(c * np.diag(np.linalg.inv(P))), dtype=D64)
    X = Interval(-half.unsqueeze(0), half.unsqueeze(0))
    plain = cl.f(Jet.seed(X, 1)).grad[0]
    tight = cl.f(Jet.seed(X, 1), refine=ellipsoid_refinement(cl, P, c)).grad[0]
    assert float((tight.hi - tight.lo).max()) <= float((plain.hi - plain.lo).max())


@pytest.mark.slow
@pytest.mark.parametrize("system", ["pendulum", "uav"])
def test_the_taylor_rate_is_below_the_pointwise_margin_at_the_states_of_box_and_ellipsoid(system):
    """The first-order Jacobian model (certify.search.core._gamma_continuous_taylor) is a lower bound of
    -lambda_max(A^T P + P A) at every sampled state of each box inside E_c, with pi's saturation
    reachable in the boxes (the refinement then keeps only E_c's states), and it is not vacuous."""
    from certify.search.core import _gamma_continuous_taylor, ellipsoid_factor, ellipsoid_refinement

    s = systems.get(system)
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)
    cl = ClosedLoop(s, V, pi, xi)
    P = V.P.detach().to(D64).numpy()
    P = np.triu(P) + np.triu(P, 1).T
    Pt = torch.as_tensor(P)
    c = min(0.5 * _saturation_level(pi, P), 4e-3)
    g = torch.Generator().manual_seed(4)
    n = s.n_x
    Pinv_half = torch.as_tensor(np.sqrt(c * np.diag(np.linalg.inv(P))))
    centre = (torch.rand(48, n, generator=g, dtype=D64) - 0.5) * Pinv_half
    half = torch.rand(48, n, generator=g, dtype=D64) * 0.5 * Pinv_half
    X = Interval(centre - half, centre + half)
    gb = _gamma_continuous_taylor(cl, X, Pt, c, ellipsoid_refinement(cl, P, c), ellipsoid_factor(P))
    checked = 0
    for b in range(48):
        pts = X.lo[b] + (X.hi[b] - X.lo[b]) * torch.rand(400, n, generator=g, dtype=D64)
        pts = pts[((pts @ Pt) * pts).sum(-1) <= c][:40]
        if len(pts) == 0:
            continue
        checked += 1
        true = _margin(_jacobians(cl, pts), Pt, "continuous", cl.dt)
        assert float(gb[b]) <= float(true.min()) + 1e-12, (b, float(gb[b]), float(true.min()))
    assert checked >= 24 and bool((gb > 0).any())


@pytest.mark.slow
def test_a_core_clipped_to_the_box_holds_on_its_states_and_its_faces():
    """With the face condition, the core's ellipsoid may reach past the box (here the pendulum's box
    cut to |omega| <= 1): the proven set K = {x in box : x^T S x <= c} holds the matrix condition at
    sampled states, the flow enters the box at sampled face points of K, trajectories from K stay in
    K and converge; a face check that fails keeps the core inside the box."""
    from certify.api import closed_loop
    from certify.bounds.quadratic import quadratic_form
    from certify.search.roa import RoASettings, own_faces

    s = systems.get("pendulum")
    xi = s.params.nominal
    pi, V = lqr.controller(s, xi)
    cl = closed_loop(V, pi, s, xi, box=([-math.pi, -1.0], [math.pi, 1.0]))
    Q = quadratic_form(cl)
    inside = core_certificate(cl, Q.S, 1e-4, SETTINGS)
    core = core_certificate(cl, Q.S, 1e-4, SETTINGS, faces=own_faces(cl, Q, cl.box, RoASettings().bab))
    assert core.status == "verified" and core.clipped and not inside.clipped and core.c > 2 * inside.c
    refused = core_certificate(cl, Q.S, 1e-4, SETTINGS, faces=lambda c: False)
    assert not refused.clipped and refused.c <= inside.c * (1 + 1e-9)
    P = torch.as_tensor(core.P)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(20000, 2, generator=g, dtype=D64) * torch.tensor([2 * math.pi, 2.0], dtype=D64) - torch.tensor([math.pi, 1.0], dtype=D64)
    x = x[((x @ P) * x).sum(-1) <= core.c][:2000]
    assert len(x) > 500 and float(x[:, 1].abs().max()) > 0.9  # K reaches the faces omega = +-1
    assert float(_margin(_jacobians(cl, x[:300]), P, "continuous", cl.dt).min()) > 0
    for w in (-1.0, 1.0):  # face points of K: the flow points into the box
        theta = torch.linspace(-math.pi, math.pi, 4001, dtype=D64)
        face = torch.stack([theta, torch.full_like(theta, w)], -1)
        face = face[((face @ P) * face).sum(-1) <= core.c]
        assert len(face) > 0 and bool((cl.f64(face)[:, 1] * w < 0).all())
    with torch.no_grad():
        W0 = ((x @ P) * x).sum(-1)
        for _ in range(2000):
            x = s.step_rk4(x, cl.u64(x), cl.xi_point, 0.002)
            assert bool((((x @ P) * x).sum(-1) <= core.c * (1 + 1e-9)).all()) and bool((x[:, 1].abs() <= 1.0).all())
        assert float(((x @ P) * x).sum(-1).max()) < 0.05 * float(W0.max())
