"""The properties branch-and-bound proves: a claim g(x) < 0 on a region {rho0 <= level(x) <= rho}.

A property exposes ``domain`` (a box), ``bounds(box, method) -> (level, g)`` (sound enclosures
over each box) and ``evaluate(x) -> (level, g)`` (plain float64 torch, differentiable, used to
find and to check counterexamples).

:class:`Decrease` is the Lyapunov decrease condition along the saturated closed loop
u = sat(pi(x)), level = V:

- continuous time: g(x) = Vdot(x) + kappa V(x),  Vdot = grad V(x) . f(x, u; xi);
- discrete time (explicit Euler, x+ = x + dt f(x, u; xi)):
  g(x) = max(V(x+) - V(x) + kappa V(x), e(x+)),  e(y) = max_i max(y_i - hi_i, lo_i - y_i),
  so g < 0 also says that x+ stays inside the domain.

Methods: "interval", "mean_value" (centred forms from jets, with a Taylor form in discrete
time) and "linear" (every node, grad V included, bounded by affine functions of x:
:mod:`certify.bounds.linear`).

:class:`Positivity` is V(x) > 0 away from the origin: level = |x|_inf, g = -V(x).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from certify.bounds.network import bounds, check_method
from certify.bounds.closedloop import ClosedLoop, TracedV, traced
from certify.bounds.intervals import DTYPE, Interval, as_box
from certify.bounds.jets import Jet, NotSmooth, mean_value, outer_self

def deployed_error(cl: ClosedLoop, u_error: Any, box: Interval) -> torch.Tensor:
    """Per box and state component: a bound on |f(x, u_deployed) - f(x, sat(pi(x)))| over the box,
    for a deployed controller within u_error of sat(pi) (:func:`certify.kernels.float32.deployed_error`)."""
    from certify.kernels.float32 import deployed_error as bound

    lo, hi = box.lo.reshape(-1, box.shape[-1]), box.hi.reshape(-1, box.shape[-1])
    e = bound(cl.system, cl.xi_point.numpy(), cl.u_low.numpy(), cl.u_high.numpy(), u_error, lo.numpy(), hi.numpy())
    return torch.as_tensor(e, dtype=DTYPE).reshape(box.shape)


def deployed_slack(cl: ClosedLoop, u_error: Any, box: Interval, weight: Interval) -> torch.Tensor:
    """sum_i sup |weight_i| * deployed_error_i over each box, rounded up (the slack a bound gains)."""
    w = torch.maximum(weight.lo.abs(), weight.hi.abs())
    return (w * deployed_error(cl, u_error, box)).sum(-1) * (1 + 1e-12) + 1e-300


def _enclosure(v: Any) -> Interval:
    """An Affine value's enclosure over its box (an Interval stays itself)."""
    return v if isinstance(v, Interval) else v.interval()


def _amax(iv: Interval) -> Interval:
    """max over the last dimension (exact)."""
    return Interval(iv.lo.amax(-1), iv.hi.amax(-1))


def _excursion(xp: Interval, domain: Interval) -> Interval:
    """e(x+) = max_i max(x+_i - hi_i, lo_i - x+_i): <= 0 iff x+ is inside the domain."""
    return _amax((xp - domain.hi).maximum(domain.lo - xp))


class Decrease:
    """V decreases along the closed loop ``cl`` at rate kappa (continuous or discrete time).

    ``cl.xi`` may be an Interval of parameters (then the claim holds for every xi in it;
    counterexamples are checked at its midpoint). ``domain`` defaults to the loop's box.
    ``u_error`` (per input; continuous time): the claim is about the deployed controller, which
    may differ from sat(pi(x)) by up to u_error (float32 rounding, :mod:`certify.kernels.float32`); each
    box's bound of Vdot gains sum_i sup |dV/dx_i| |f_i(x, u_deployed) - f_i(x, sat(pi(x)))|.
    """

    def __init__(self, cl: ClosedLoop, kappa: float = 0.0, domain: tuple[torch.Tensor, torch.Tensor] | Interval | None = None,
                 u_error: Any = None):
        if kappa < 0:
            raise ValueError("kappa must be >= 0")
        if cl.V is None:
            raise ValueError("the decrease claim needs the closed loop's V")
        self.cl, self.kappa = cl, float(kappa)
        self.system, self.time, self.dt, self.xi = cl.system, cl.time, cl.dt, cl.xi
        dom = cl.box if domain is None else domain
        self.domain = dom if isinstance(dom, Interval) else as_box(*dom)
        self.V, self.pi, self.V64, self.pi64 = cl.V, cl.pi, cl.V64, cl.pi64
        if u_error is not None and (cl.time != "continuous" or isinstance(cl.xi, Interval)):
            raise ValueError("a deployed controller's error bound needs continuous time and a point xi")
        self.u_error = u_error

    @property
    def n_x(self) -> int:
        return self.system.n_x

    # ---- the closed loop on bound objects ------------------------------------------------------
    def _f(self, x: Any) -> Any:
        return self.cl.f(x)

    def bounds(self, box: Interval, method: str = "mean_value") -> tuple[Interval, Interval]:
        """Enclosures (V(X), g(X)) for a batch of boxes X (B, n)."""
        check_method(method)
        if self.time == "continuous":
            V, F = self._continuous(box, method)
            if self.u_error is not None:
                F = Interval(F.lo, F.hi + deployed_slack(self.cl, self.u_error, box, self.V(Jet.seed(box, 1)).grad))
            return V, F
        return self._discrete(box, method)

    def _continuous(self, X: Interval, method: str) -> tuple[Interval, Interval]:
        if method == "linear":
            return self._continuous_linear(X)
        if method == "mean_value":
            try:
                return self._continuous_mean_value(X)
            except NotSmooth:  # grad V has a kink in some box (or at a centre): first order for this batch
                pass
        try:
            Vj = self.V(Jet.seed(X, 1))
        except NotSmooth:  # grad V itself unbounded somewhere (a norm at 0): no bound on Vdot here
            inf = torch.full(X.shape[:-1], torch.inf, dtype=DTYPE)
            return self.V(X), Interval(-inf, inf)
        F = (Vj.grad * self._f(X)).sum(-1) + self.kappa * Vj.val
        return Vj.val, F

    def _continuous_mean_value(self, X: Interval) -> tuple[Interval, Interval]:
        k = self.kappa
        V2 = self.V(Jet.seed(X, 2))
        fj = self._f(Jet.seed(X, 1))
        V1 = Jet(V2.val, V2.grad)
        Fj = (Jet(V2.grad, V2.hess) * fj).sum(-1) + k * V1
        c = X.mid
        C = Interval.point(c)
        Vc = self.V(Jet.seed(C, 1))
        Fc = (Vc.grad * self._f(C)).sum(-1) + k * Vc.val
        return mean_value(V1, Vc.val, X, c), mean_value(Fj, Fc, X, c)

    def _continuous_linear(self, X: Interval) -> tuple[Interval, Interval]:
        """Vdot + kappa V with V, grad V (jets with Affine parts) and f bounded by affine functions
        of x; grad V . f by the product rule of :mod:`certify.bounds.linear`."""
        from certify.bounds.linear import Affine, affine_jet

        try:
            Vj = self.V(affine_jet(X))
        except NotSmooth:  # grad V unbounded somewhere (a norm at 0): as the interval method
            return self._continuous(X, "interval")
        f = self._f(Affine.seed(X))
        F = (Vj.grad * f).sum(-1) + self.kappa * Vj.val
        return _enclosure(Vj.val), _enclosure(F)

    def _discrete(self, X: Interval, method: str) -> tuple[Interval, Interval]:
        k, dt = self.kappa, self.dt
        if method == "linear":
            return self._discrete_linear(X)
        if method == "mean_value":
            try:
                return self._discrete_mean_value(X)
            except NotSmooth:
                pass
        V = self.V(X)
        Xp = X + dt * self._f(X)
        F = self.V(Xp) - (1.0 - k) * V
        return V, F.maximum(_excursion(Xp, self.domain))

    def _discrete_mean_value(self, X: Interval) -> tuple[Interval, Interval]:
        k, dt = self.kappa, self.dt
        xj = Jet.seed(X, 1)
        fj = self._f(xj)
        xpj = xj + dt * fj
        Vj = self.V(xj)
        Fj = self.V(xpj) - (1.0 - k) * Vj
        c = X.mid
        C = Interval.point(c)
        fc = self._f(C)
        Cp = C + dt * fc
        Vc = self.V(C)
        F = mean_value(Fj, self.V(Cp) - (1.0 - k) * Vc, X, c)
        Xp = mean_value(xpj, Cp, X, c)
        F = F.intersect(self._taylor(X, Xp, fj, fc, C, c))
        return mean_value(Vj, Vc, X, c), F.maximum(_excursion(Xp, self.domain))

    def _discrete_linear(self, X: Interval) -> tuple[Interval, Interval]:
        """V(x+) - (1 - kappa) V(x) with x, x+ = x + dt f(x) and both V values bounded by affine
        functions of x (their common linear part cancels in the difference)."""
        from certify.bounds.linear import Affine

        k, dt = self.kappa, self.dt
        x = Affine.seed(X)
        xp = x + dt * self._f(x)
        V = self.V(x)
        F = self.V(xp) - (1.0 - k) * V
        return _enclosure(V), _enclosure(F).maximum(_excursion(_enclosure(xp), self.domain))

    def _taylor(self, X, Xp, fj, fc, C, c) -> Interval:
        """F(x) in [dt grad V(x) . f(x) + kappa V(x)] + dt^2/2 f(x)^T H(xi) f(x), xi in hull(X, X+).

        The bracket is enclosed by its mean-value form; the remainder (Taylor with Lagrange
        remainder along the segment x -> x+, inside the convex hull box) is O(dt^2), which is why
        this beats differencing V(x+) - V(x) directly. Unbounded where V is not twice smooth.
        """
        k, dt = self.kappa, self.dt
        try:
            V2 = self.V(Jet.seed(X, 2))
            H = self.V(Jet.seed(Interval.hull(X, Xp), 2)).hess
        except NotSmooth:
            inf = torch.full(X.shape[:-1], torch.inf, dtype=DTYPE)
            return Interval(-inf, inf)
        Gj = dt * (Jet(V2.grad, V2.hess) * fj).sum(-1) + k * Jet(V2.val, V2.grad)
        Vc = self.V(Jet.seed(C, 1))
        Gc = dt * (Vc.grad * fc).sum(-1) + k * Vc.val
        R = (0.5 * dt * dt) * (outer_self(fj.val) * H).sum((-2, -1))
        return mean_value(Gj, Gc, X, c) + R

    # ---- plain evaluation ----------------------------------------------------------------------
    def evaluate(self, x: torch.Tensor, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(V(x), g(x)) in float64 torch; differentiable in x when create_graph."""
        x = x.to(DTYPE)
        if self.time == "continuous":
            V, gV = self.cl.V_and_grad64(x, create_graph)
            F = (gV * self.cl.f64(x)).sum(-1) + self.kappa * V
            return V, F
        xp = self.cl.step64(x)
        V = self.V64(x)
        F = self.V64(xp) - V + self.kappa * V
        e = torch.maximum(xp - self.domain.hi, self.domain.lo - xp).amax(-1)
        return V, torch.maximum(F, e)


class Positivity:
    """V(x) > 0 for x in the domain with |x|_inf >= rho0 (level = |x|_inf, g = -V)."""

    def __init__(self, V: nn.Module | TracedV | ClosedLoop, domain: tuple[torch.Tensor, torch.Tensor] | Interval):
        self.domain = domain if isinstance(domain, Interval) else as_box(*domain)
        t = traced(V)
        self.V, self.V64 = t.V, t.V64

    @property
    def n_x(self) -> int:
        return self.domain.shape[-1]

    def bounds(self, box: Interval, method: str = "mean_value") -> tuple[Interval, Interval]:
        return _amax(box.abs()), -bounds(self.V, box, method=method)

    def evaluate(self, x: torch.Tensor, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        x = x.to(DTYPE)
        return x.abs().amax(-1), -self.V64(x)
