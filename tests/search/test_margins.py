"""Proposition 2 margins on a hand case with closed-form answers: sampled <= true <= verified (sups)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

import systems
from certify.api import margin_figures
from certify.certificate.document import Name
from certify.bounds.closedloop import ClosedLoop
from certify.search.margins import MarginSettings, d_fit, mean_nodes, proposition2
from tests.helpers.loops import A_MEAN, B_MEAN, K, MARGINS, Linear, Quadratic, closed_form, linear_family

D64 = torch.float64
SETTINGS = MARGINS


@pytest.mark.slow
@pytest.mark.parametrize("xi_new", [(2.4, 0.5), (5.5, 0.2)])
def test_sampled_and_verified_bracket_the_true_margins(xi_new):
    s = linear_family()
    P, true = closed_form(xi_new)
    m = proposition2(ClosedLoop(s, Quadratic(P), Linear(K), torch.tensor(xi_new, dtype=D64)), settings=SETTINGS)
    figs = margin_figures(m)
    f = {q: {lvl: figs[Name.margin(q, lvl)] for lvl in ("sampled", "verified")} for q in Name.MARGIN_QUANTITIES}
    f["verdict"], f["c_delta_coarse"] = figs[Name.VERDICT], figs[Name.C_DELTA_COARSE]
    tol = 1e-9
    for name in ("c_delta", "L_V", "eps_delta"):  # suprema
        sampled, verified = f[name]["sampled"]["value"], f[name]["verified"]["value"]
        assert f[name]["verified"]["evidence"] == "verified"
        assert sampled <= true[name] * (1 + tol) + tol, name
        assert true[name] <= verified * (1 + tol) + tol, name
        assert verified <= 1.05 * true[name] + 1e-6, name  # and the bound is useful, not just sound
    e_s, e_v = f["eta0"]["sampled"]["value"], f["eta0"]["verified"]["value"]  # an infimum
    assert e_v <= true["eta0"] + tol <= e_s + 2 * tol
    assert e_v >= 0.95 * true["eta0"]
    # sampled figures carry N and the scenario bound
    smp = f["c_delta"]["sampled"]
    assert smp["n"] > 1000 and smp["scenario_bound"] == pytest.approx(math.log(1 / smp["beta"]) / smp["n"])
    # the verdict agrees with the closed form, at the strongest level the bounds allow
    v = f["verdict"]
    if true["c_delta"] < 0.9 * true["eta0"]:
        assert v["value"] is True and v["evidence"] == "verified"
    else:
        assert true["c_delta"] > 1.1 * true["eta0"]
        assert v["value"] is False and v["evidence"] == "falsified"
        # the stored states re-check: their ratios show c_delta >= eta0
        xc = np.array(v["states"]["c_delta"])
        xe = np.array(v["states"]["eta0"])
        Abar = np.array([[0.0, 1.0], [A_MEAN - K[0, 0], -B_MEAN - K[0, 1]]])
        Delta = np.array([[0.0, 0.0], [xi_new[0] - A_MEAN, -(xi_new[1] - B_MEAN)]])
        c_at = abs(2 * xc @ P @ Delta @ xc) / (xc @ xc)
        eta_at = -(2 * xe @ P @ Abar @ xe) / (xe @ xe)
        assert c_at >= eta_at
    # coarse bound L_V eps_delta / r^2 is an upper bound of c_delta
    assert f["c_delta_coarse"]["value"] >= true["c_delta"]


def test_mean_dynamics_quadrature():
    s = systems.get("pendulum")
    xis, w, desc = mean_nodes(s)
    assert xis.shape == (27, 3) and float(w.sum()) == pytest.approx(1.0, abs=1e-14)
    assert "Gauss-Legendre" in desc
    # exact for polynomials of degree <= 5 per parameter: E[m^2] on U[0.5, 2] = (2^3 - 0.5^3) / (3 * 1.5)
    assert float((w * xis[:, 0] ** 2).sum()) == pytest.approx((8 - 0.125) / 4.5, rel=1e-12)
    # the pendulum's mean of 1/L (E = log(4) / 1.5) is not polynomial: the rule's error is what
    # "mean dynamics" carries by definition, and it falls fast with the number of nodes
    errs = []
    for nodes in (3, 5):
        x, wn, _ = mean_nodes(s, MarginSettings(nodes=nodes))
        errs.append(abs(float((wn / x[:, 1]).sum()) / (math.log(4) / 1.5) - 1.0))
    assert errs[0] < 2e-3 and errs[1] < 3e-5
    a, wa, _ = mean_nodes(s, MarginSettings(quadrature="samples", samples=16, seed=3))
    b, _, _ = mean_nodes(s, MarginSettings(quadrature="samples", samples=16, seed=3))
    assert torch.equal(a, b) and float(wa.sum()) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        mean_nodes(s, MarginSettings(quadrature="simpson"))


def test_d_fit_error():
    s = linear_family()
    P, _ = closed_form((2.4, 0.5))
    V, pi = Quadratic(P), Linear(K)
    xi = torch.tensor([2.4, 0.5], dtype=D64)
    Pt = torch.as_tensor(P)

    class ExactD(nn.Module):  # D(x, u) = grad V . f(x, u; xi) exactly
        def forward(self, x, u):
            f = torch.stack([x[..., 1], 2.4 * x[..., 0] - 0.5 * x[..., 1] + u[..., 0]], -1)
            return (2 * (x @ Pt) * f).sum(-1)

    class ZeroD(nn.Module):
        def forward(self, x, u):
            return torch.zeros(x.shape[:-1], dtype=x.dtype)

    xs = torch.rand(500, 2, generator=torch.Generator().manual_seed(0), dtype=D64) * 4 - 2
    cl = ClosedLoop(s, V, pi, xi)
    exact = d_fit(cl, ExactD(), xs)
    assert exact.max < 1e-10 and exact.n == 500
    zero = d_fit(cl, ZeroD(), xs)
    x = xs.clone().requires_grad_(True)
    vdot = (2 * (x @ Pt) * s.f(x, pi(x), xi)).sum(-1)
    assert zero.max == pytest.approx(float(vdot.detach().abs().max()), rel=1e-12)
    assert zero.relative_rms == pytest.approx(1.0, rel=1e-12)


@pytest.mark.slow
def test_lockstep_sups_equal_lone_runs_and_shared_nodes():
    """The four sups run in lockstep make the decisions of lone runs (same figures), and fbar from
    one broadcast call over the quadrature nodes equals the per-node sum."""
    from certify.bounds.intervals import Interval, as_box
    from certify.search.margins import SUPS, Terms, _box_uppers, _point_values, _region_samples, sup_over_region

    s = linear_family()
    P, _ = closed_form((2.4, 0.5))
    cl = ClosedLoop(s, Quadratic(P), Linear(K), torch.tensor((2.4, 0.5), dtype=D64))
    xis, w, _ = mean_nodes(s)
    terms = Terms(cl, xis, w)
    dom, r = as_box(cl.box.lo, cl.box.hi), 0.2
    xs = _region_samples(dom, r, 512, torch.Generator().manual_seed(0))
    settings = MarginSettings(max_boxes=3000, time_limit=math.inf, batch_size=256, rel_tol=1e-4)

    def run(names):
        return sup_over_region(lambda x: _point_values(terms, x), lambda X, q: _box_uppers(terms, X, "mean_value", q),
                               names, dom, r, xs, settings)

    together = run(SUPS)
    for q in SUPS:
        alone = run([q])[q]
        assert (alone.sampled, alone.witness, alone.verified, alone.n_boxes) == (
            together[q].sampled, together[q].witness, together[q].verified, together[q].n_boxes)
    X = Interval(torch.tensor([[0.5, -1.0]], dtype=D64), torch.tensor([[0.7, -0.6]], dtype=D64))
    shared = terms.bounds(X, "mean_value")
    terms._f_all_nodes = lambda x, u: None  # the per-node path
    for k, v in terms.bounds(X, "mean_value").items():
        assert torch.equal(v.lo, shared[k].lo) and torch.equal(v.hi, shared[k].hi), k
