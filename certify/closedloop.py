"""The closed loop of one task, traced and converted once: ``x' = f(x, sat(pi(x)); xi)``.

Every step of a certificate (the LMI, Proposition 2, the decrease proof, the region of attraction,
the simulated region) and the reports evaluate the same object:

- on bound objects (:class:`~certify.intervals.Interval`, :class:`~certify.jets.Jet`):
  ``f(X) = f(X, clamp(pi(X), u_low, u_high); xi)`` through the traced ``V`` and ``pi``
  (:class:`~certify.graph.BoundGraph`, built once here);
- on float64 tensors: ``f64(x)`` with frozen float64 copies ``V64``, ``pi64`` of the modules (a
  float32 weight converts exactly, so the copy computes the real-arithmetic network the bounds
  enclose, up to float64 rounding);
- output shapes, normalised once here for both forms: V gives (N,) (a V returning (N, 1) is
  squeezed), pi gives (N, n_u) (a pi returning (N,) is unsqueezed, which only fits n_u = 1); any
  other shape, or a module mixing the states of a batch, is refused when the loop is built;
- its linearisation at x = 0 (``jacobian_at_zero``: first-order interval AD, a sound enclosure).

``time`` is "continuous" (``Vdot = grad V . f``) or "discrete" (the Euler step ``x + dt f`` of the
training data); ``box`` is the state box the certificate is about. ``xi`` is a parameter vector,
or an Interval of parameters (then bounds hold for every xi in it, point evaluation uses its
midpoint).
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import torch
from torch import nn

from certify.graph import BoundGraph, fit_output
from certify.intervals import DTYPE, Interval, as_box
from certify.jets import Jet
from certify.ops import UnsupportedOperation
from systems import System

TIMES = ("continuous", "discrete")


#: Output ranks: V is one number per state, (N,); pi one control vector, (N, n_u).
V_RANK, PI_RANK = 0, 1


def float64_copy(module: nn.Module) -> nn.Module:
    """A frozen float64 deep copy of ``module`` (its weights convert exactly)."""
    m = copy.deepcopy(module).to(DTYPE)
    m.requires_grad_(False)
    return m.eval()


class Fitted(nn.Module):
    """A float64 copy whose output has the per-state shape :func:`~certify.graph.fit_output` gives,
    exactly as the bound graph of the same module (``BoundGraph(module, rank)``) has it."""

    def __init__(self, module: nn.Module, rank: int):
        super().__init__()
        self.net, self.rank = float64_copy(module), rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return fit_output(self.net(x), x, self.rank)


def check_per_state(net: nn.Module, probe: torch.Tensor, shape: tuple[int, ...], what: str) -> None:
    """``net`` maps each state of a batch (N, n) to an output of ``shape`` (after fitting), alone:
    a module that mixes the states of a batch (a sum over dim 0, ``x.view(-1)``) has no per-state
    bound. UnsupportedOperation otherwise. Its outputs on the probe states are compared one by one."""
    with torch.no_grad():
        y = net(probe)
        if tuple(y.shape) != (probe.shape[0], *shape):
            raise UnsupportedOperation(f"{what} returns shape {tuple(y.shape)} for states {tuple(probe.shape)}; "
                                       f"expected {(probe.shape[0], *shape)} (one {'value' if not shape else 'row'} "
                                       "per state)")
        alone = torch.cat([net(probe[i : i + 1]) for i in range(probe.shape[0])])
    if not torch.allclose(y, alone, rtol=1e-9, atol=1e-12, equal_nan=True):
        raise UnsupportedOperation(f"{what} mixes the states of a batch (its value for one state depends on the others)")


def _probe(box: Interval) -> torch.Tensor:
    """Four states of the box (lo, centre, hi, a mixed corner): the shape check's inputs."""
    lo, hi = box.lo.reshape(-1), box.hi.reshape(-1)
    return torch.stack([lo, 0.5 * (lo + hi), hi, torch.where(torch.arange(lo.numel()) % 2 == 0, lo, hi)])


class TracedV:
    """A Lyapunov candidate traced and converted once: ``V`` (BoundGraph), ``V64``, ``V_module``.

    Both return one value per state, (N,): a V written to return (N, 1) is squeezed (V_RANK).
    A :class:`ClosedLoop` carries the same three attributes, so either serves where only V is needed.
    """

    def __init__(self, V: nn.Module):
        self.V_module, self.V, self.V64 = V, BoundGraph(V, V_RANK), Fitted(V, V_RANK)


def traced(V: "nn.Module | TracedV | ClosedLoop") -> "TracedV | ClosedLoop":
    """V as an object with ``V``, ``V64`` and ``V_module`` (tracing a plain module once)."""
    return V if isinstance(V, (TracedV, ClosedLoop)) else TracedV(V)


class ClosedLoop:
    """One task's closed loop with its Lyapunov candidate (module docstring).

    ``V`` may be None where only the loop is needed (the LMI step); ``u_bounds`` (lo, hi) replaces
    the system's input bounds; ``box`` (lo, hi) or an Interval defaults to the system's state box.
    """

    def __init__(self, system: System, V: nn.Module | None, pi: nn.Module, xi: Any, time: str = "continuous",
                 dt: float | None = None, box: Any = None, u_bounds: Any = None):
        if time not in TIMES:
            raise ValueError(f"time must be one of {TIMES}, got {time!r}")
        if u_bounds is not None:
            lo, hi = (torch.as_tensor(b, dtype=DTYPE).reshape(-1) for b in u_bounds)
            system = dataclasses.replace(system, u_low=lo, u_high=hi)
        self.system, self.time = system, time
        self.dt = float(system.dt if dt is None else dt)
        self.xi = xi if isinstance(xi, Interval) else torch.as_tensor(xi, dtype=DTYPE).reshape(-1)
        dom = system.box if box is None else box
        self.box = dom if isinstance(dom, Interval) else as_box(*dom)
        self.u_low, self.u_high = system.u_low.to(DTYPE), system.u_high.to(DTYPE)
        self.V_module, self.pi_module = V, pi
        self.V: BoundGraph | None = None if V is None else BoundGraph(V, V_RANK)
        self.pi: BoundGraph = BoundGraph(pi, PI_RANK)
        self.V64 = None if V is None else Fitted(V, V_RANK)
        self.pi64 = Fitted(pi, PI_RANK)
        probe = _probe(self.box)
        if V is not None:
            check_per_state(self.V64, probe, (), "V")
        check_per_state(self.pi64, probe, (system.n_u,), "pi")

    # ---- facts -----------------------------------------------------------------------------
    @property
    def n_x(self) -> int:
        return self.system.n_x

    @property
    def xi_point(self) -> torch.Tensor:
        """xi itself, or the midpoint of an Interval of parameters."""
        return self.xi.mid if isinstance(self.xi, Interval) else self.xi

    # ---- bound objects ---------------------------------------------------------------------
    def u(self, x: Any, refine: dict | None = None) -> Any:
        """sat(pi(X)) = clamp(pi(X), u_low, u_high) on bound objects (``refine``: see BoundGraph)."""
        return self.pi(x, refine=refine).clamp(self.u_low, self.u_high)

    def f(self, x: Any, xi: Any = None, refine: dict | None = None) -> Any:
        """f(X, sat(pi(X)); xi) on bound objects (xi defaults to the loop's; ``refine`` narrows
        nodes of pi, valid only for the states it was computed for: the proven core's ellipsoid)."""
        return self.system.f(x, self.u(x, refine), self.xi if xi is None else xi)

    def jacobian_at_zero(self) -> tuple[Interval, Interval]:
        """Enclosures of d f_cl / dx at 0 (n, n) and of f_cl(0) (n,); NotSmooth if pi kinks at 0."""
        zero = Interval.point(torch.zeros(1, self.n_x, dtype=DTYPE))
        return self.f(Jet.seed(zero, 1)).grad[0], self.f(zero)[0]

    # ---- float64 points ----------------------------------------------------------------------
    def u64(self, x: torch.Tensor) -> torch.Tensor:
        """sat(pi(x)) in float64 (differentiable in x: the counterexample search follows it)."""
        return self.system.saturate(self.pi64(x.to(DTYPE)))

    def f64(self, x: torch.Tensor, xi: Any = None) -> torch.Tensor:
        """f(x, sat(pi(x)); xi) in float64 (xi defaults to the loop's point xi)."""
        x = x.to(DTYPE)
        return self.system.f(x, self.u64(x), self.xi_point if xi is None else xi)

    def step64(self, x: torch.Tensor) -> torch.Tensor:
        """The Euler step x + dt f_cl(x) in float64."""
        return x.to(DTYPE) + self.dt * self.f64(x)

    def V_and_grad64(self, x: torch.Tensor, create_graph: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """V(x) and grad V(x) in float64 (differentiable in x when create_graph)."""
        with torch.enable_grad():
            xg = x if x.requires_grad else x.detach().to(DTYPE).requires_grad_(True)
            V = self.V64(xg)
            (gV,) = torch.autograd.grad(V.sum(), xg, create_graph=create_graph)
        return (V, gV) if create_graph else (V.detach(), gV.detach())
