"""The closed loop of one task, traced and converted once: ``x' = f(x, sat(pi(x)); xi)``.

Every step of a certificate (the LMI, Proposition 2, the decrease proof, the region of attraction,
the simulated region) and the reports evaluate the same object:

- on bound objects (:class:`~certify.bounds.intervals.Interval`, :class:`~certify.bounds.jets.Jet`):
  ``f(X) = f(X, clamp(pi(X), u_low, u_high); xi)`` through the traced ``V`` and ``pi``
  (:class:`~certify.bounds.graph.BoundGraph`, built once here);
- on float64 tensors: ``f64(x)`` with frozen float64 copies ``V64``, ``pi64`` of the modules (a
  float32 weight converts exactly, so the copy computes the real-arithmetic network the bounds
  enclose, up to float64 rounding);
- output shapes, normalised once here for both forms: V gives (N,) (a V returning (N, 1) is
  squeezed), pi gives (N, n_u) (a pi returning (N,) is unsqueezed, which only fits n_u = 1); any
  other shape, or a module mixing the states of a batch (decided on the traced graph:
  :func:`certify.bounds.graph.check_per_state_graph`, and by a probe of single states), is refused when the
  loop is built;
- its linearisation at x = 0 (``jacobian_at_zero``: first-order interval AD, a sound enclosure).

One mode: V and pi are the float64 copies, put in eval mode once (:data:`MODULE_MODE`), and that one
eval-mode function is traced for the bounds and evaluated for sampling, IPOPT, the simulations and the
reports. A module whose forward computes another function in training mode (it reads
``self.training``) is named in ``mode_dependent``; the certificate's identity records the mode.

The plant's dynamics are checked when the loop is built: on point bounds and on float64 states of
the box (an operation the bounds cannot follow, or one undefined at a state of the box, is a
:class:`ModelError` naming the operation and the user's line), and they are evaluated on bounds
within :func:`certify.bounds.intervals.strict_domain` (a sqrt whose argument's enclosure reaches below 0 is
refused, never bounded on its defined part alone).

``time`` is "continuous" (``Vdot = grad V . f``) or "discrete" (the Euler step ``x + dt f`` of the
training data); ``box`` is the state box the certificate is about. ``xi`` is a parameter vector,
or an Interval of parameters (then bounds hold for every xi in it, point evaluation uses its
midpoint).
"""

from __future__ import annotations

import copy
import dataclasses
import re
import traceback
from typing import Any

import torch
import torch.fx as fx
from torch import nn
from torch.overrides import TorchFunctionMode

from adaptcert.plumbing import UsageError, first_line
from certify.bounds.graph import BoundGraph, fx_trace, called_user_location, check_per_state_graph, fit_output, user_location
from certify.bounds.intervals import DTYPE, Interval, IntervalError, as_box, strict_domain
from certify.bounds.jets import Jet, NotSmooth
from certify.bounds.ops import UnsupportedOperation
from systems import System

TIMES = ("continuous", "discrete")
#: the mode V and pi are evaluated and traced in, everywhere (module docstring)
MODULE_MODE = "eval"


class ModelError(UsageError):
    """The plant, V or pi cannot be certified as written: an operation the bounds cannot follow, or one
    that is not defined (or not bounded) on part of the box. One line naming it and the user's line."""


#: Output ranks: V is one number per state, (N,); pi one control vector, (N, n_u).
V_RANK, PI_RANK = 0, 1


def float64_copy(module: nn.Module) -> nn.Module:
    """A frozen float64 deep copy of ``module`` in eval mode (its weights convert exactly)."""
    m = copy.deepcopy(module).to(DTYPE)
    m.requires_grad_(False)
    return m.eval()


class Fitted(nn.Module):
    """A float64 copy whose output has the per-state shape :func:`~certify.bounds.graph.fit_output` gives,
    exactly as the bound graph of the same module (``BoundGraph(module, rank)``) has it. ``copy=False``
    takes ``module`` as the copy (already float64 and in eval mode). A single state (n,) is evaluated
    as a batch of one, so every caller sees the batched module (a V written with ``x[:, 0]`` too)."""

    def __init__(self, module: nn.Module, rank: int, copy: bool = True):
        super().__init__()
        self.net, self.rank = float64_copy(module) if copy else module, rank

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim == 1:
            return self.forward(x.unsqueeze(0))[0]
        return fit_output(self.net(x), x, self.rank)


def mode_dependent(module: nn.Module, traced: BoundGraph, probe: torch.Tensor) -> bool:
    """Whether ``module`` (an eval-mode float64 copy, traced as ``traced``) computes another function in
    training mode: its graph traced in training mode differs (a forward reading ``self.training``), or
    its outputs on the probe states do (a layer whose forward depends on the mode)."""
    train = copy.deepcopy(module).train()
    try:
        if not _same_graph(fx_trace(train), traced.gm):
            return True
        with torch.no_grad():
            a, b = train(probe), module(probe)
    except Exception:
        return True
    return not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.shape == b.shape
                and torch.allclose(a, b, rtol=0.0, atol=0.0, equal_nan=True))


def graph_agrees(graph: BoundGraph, net: "Fitted", states: torch.Tensor, what: str) -> None:
    """UnsupportedOperation unless the traced graph (what the bounds are of) encloses the module's own
    forward (what sampling, IPOPT, simulation and deployment run) at the box states, called twice, with
    and without autograd: a forward that branches on being traced, on the grad mode or on hidden state
    computes another function than the one certified."""
    with torch.no_grad():
        bound = graph(Interval.point(states))
        runs = [net(states), net(states)]
    with torch.enable_grad():
        runs.append(net(states.clone().requires_grad_(True)).detach())
    lo, hi = bound.lo.reshape(states.shape[0], -1), bound.hi.reshape(states.shape[0], -1)
    for y in runs:
        y = y.reshape(states.shape[0], -1)
        tol = 1e-9 * (1.0 + y.abs())
        bad = ~((lo - tol <= y) & (y <= hi + tol)).all(-1) if y.shape == lo.shape else torch.ones(y.shape[0], dtype=torch.bool)
        if bool(bad.any()):
            i = int(torch.nonzero(bad)[0])
            raise UnsupportedOperation(
                f"{what}'s traced graph and its forward compute different functions at x = "
                f"{[float(f'{v:.4g}') for v in states[i].tolist()]} ({y[i].tolist()} against the graph's "
                f"[{lo[i].tolist()}, {hi[i].tolist()}]): a forward that depends on being traced, on the grad mode or "
                "on state kept between calls cannot be certified")


def _same_graph(a: fx.GraphModule, b: fx.GraphModule) -> bool:
    """The same code and the same constants (the tracer's ``_tensor_constantN`` renumbered in order)."""
    def signature(gm: fx.GraphModule) -> tuple[str, list]:
        names: dict[str, str] = {}
        code = re.sub(r"_tensor_constant\d+", lambda m: names.setdefault(m.group(0), f"_constant{len(names)}"), gm.code)
        consts = []
        for node in gm.graph.nodes:
            if node.op == "get_attr":
                v: Any = gm
                for part in node.target.split("."):
                    v = getattr(v, part)
                consts.append(v)
        return code, consts

    (ca, xa), (cb, xb) = signature(a), signature(b)
    if ca != cb or len(xa) != len(xb):
        return False
    for u, v in zip(xa, xb):
        if isinstance(u, torch.Tensor) or isinstance(v, torch.Tensor):
            if not (isinstance(u, torch.Tensor) and isinstance(v, torch.Tensor) and u.shape == v.shape
                    and u.dtype == v.dtype and torch.equal(u, v)):
                return False
        elif not isinstance(u, nn.Module) and u != v:
            return False
    return True


# ---- the user's model: its errors as one line naming the operation and the line ------------------------
def _where(loc: tuple[str, str]) -> str:
    return f"{loc[0]} (`{loc[1]}`)" if loc[1] else loc[0]


def _hint(err: BaseException) -> str:
    """What an error of the dynamics on bound values means, in words."""
    text = first_line(err)
    if "does not support ufuncs" in text or "__array__" in text:
        return ("a numpy function on a state value: numpy cannot bound it; use the torch function (torch.sin(x)) or "
                "ops.sin(x)")
    if "must be real number" in text:
        return "a math-module function on a state value: use the torch function (torch.sin(x)) or ops.sin(x)"
    if "no truth value" in text or "not supported between instances" in text or "Boolean value of Tensor" in text:
        return ("Python control flow (if, while, and/or, a comparison) on a value computed from the state: the "
                "certifier evaluates the dynamics on bounds of many states at once; write them as one expression "
                "(torch.clamp, torch.abs, ...)")
    if any(f"attribute '{a}'" in text for a in ("item", "tolist", "numpy", "cpu", "detach")) or "float() argument" in text \
            or "a Tensor with" in text and "cannot be converted to Scalar" in text:
        return (".item(), float(), .tolist() or .numpy() of a value computed from the state: the dynamics run on bounds "
                "of the states, not on numbers; keep it a tensor expression")
    if "Multiple dispatch failed for" in text:
        name = text.split("'")[1] if text.count("'") >= 2 else "this function"
        return (f"{name} has no bound rule (on bounds a plant may use the functions of certify.bounds.ops.REGISTRY: torch.sin, "
                "torch.cos, torch.tan, torch.tanh, torch.exp, torch.sqrt, torch.abs, torch.clamp, ...)")
    return f"{type(err).__name__}: {text}"


def dynamics_error(err: BaseException, on: str = "bounds") -> ModelError | None:
    """``err``, raised by the dynamics' own code when certify called it, as a ModelError naming the line
    (None when no line of the user's code raised it)."""
    loc = called_user_location(err)
    if loc is None:
        return None
    return ModelError(f"certify: the dynamics at {_where(loc)} cannot be evaluated on {on}: {_hint(err)}")


_DOMAIN_TEXT = {"division": "its denominator's enclosure contains 0, so no bound exists there",
                "tan": "its argument reaches a pole pi/2 + k pi",
                "sqrt": "its argument reaches {reach:.3g}"}


def model_error(err: ArithmeticError) -> ModelError | None:
    """An arithmetic error of the bound evaluation (division by an interval holding 0, sqrt below 0, tan
    at a pole) as a ModelError naming the operation and the user's line (the dynamics' line, or the
    traced node of V or pi); None when it names neither."""
    op, reach = getattr(err, "op", "") or "operation", getattr(err, "reach", None)
    detail = _DOMAIN_TEXT.get(op, "{text}").format(reach=reach if reach is not None else float("nan"),
                                                   text=first_line(err))
    claim = "has no derivative bound" if isinstance(err, NotSmooth) else "is not defined"
    loc = called_user_location(err)
    if loc is not None:
        return ModelError(f"certify: the dynamics' {op} at {_where(loc)} {claim} on part of the box ({detail})")
    text = first_line(err)
    if " at call_" in text:  # a node of V's or pi's graph (certify.bounds.graph names it)
        return ModelError(f"certify: {text}: {claim.removeprefix('is ').removeprefix('has ')} on part of the box "
                          f"({detail})")
    return None


class _FirstNonFinite(TorchFunctionMode):
    """Records the first torch operation whose result is not finite although its operands are, with
    the user's line that called it."""

    def __init__(self) -> None:
        super().__init__()
        self.found: tuple | None = None

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        if self.found is None and isinstance(out, torch.Tensor) and out.is_floating_point() \
                and not bool(torch.isfinite(out).all()):
            ins = [a for a in list(args) + list(kwargs.values()) if isinstance(a, torch.Tensor) and a.is_floating_point()]
            if all(bool(torch.isfinite(a).all()) for a in ins):
                loc = user_location((f.filename, f.lineno, f.line) for f in traceback.extract_stack())
                self.found = (getattr(func, "__name__", str(func)), ins, loc)
        return out


def _non_finite(fn, what: str, where: str) -> ModelError:
    """The ModelError of ``fn()`` (which evaluated to a value that is not finite): the operation that made
    it and the user's line, found by evaluating it once more under :class:`_FirstNonFinite`."""
    mode = _FirstNonFinite()
    with torch.no_grad(), mode:
        try:
            fn()
        except Exception:
            pass
    if mode.found is None or mode.found[2] is None:
        return ModelError(f"certify: {what} is not finite at {where}")
    name, ins, loc = mode.found
    name = name.strip("_").replace("true_divide", "div").replace("truediv", "div").removeprefix("r")
    if name in ("div", "divide", "reciprocal"):
        op, detail = "division", "its denominator reaches 0"
    elif ins:
        op, detail = name, f"its argument reaches {float(ins[0].min()):.3g}"
    else:
        op, detail = name, "it returns a value that is not finite"
    return ModelError(f"certify: {what}'s {op} at {_where(loc)} is not defined on part of the box ({detail}, at {where})")


class GuardedDynamics:
    """A plant's dynamics as the closed loop evaluates them: on bound values within
    :func:`~certify.bounds.intervals.strict_domain`, with an error of the dynamics' own code there (a numpy
    function, ``.item()``, an ``if`` on a state value, a function without a bound rule) raised as a
    :class:`ModelError` naming the line; on tensors unchanged."""

    def __init__(self, inner: Any):
        self.inner = inner.inner if isinstance(inner, GuardedDynamics) else inner

    def __call__(self, x: Any, u: Any, xi: Any, ops: Any) -> Any:
        if getattr(ops, "name", None) != "bounds":
            return self.inner(x, u, xi, ops)
        with strict_domain():
            try:
                return self.inner(x, u, xi, ops)
            except (UsageError, ArithmeticError):
                raise
            except (TypeError, AttributeError, LookupError, ValueError, RuntimeError) as e:
                err = dynamics_error(e)
                if err is None:
                    raise
                raise err from e


def guarded(system: System) -> System:
    """``system`` with its dynamics guarded (:class:`GuardedDynamics`); itself when they already are."""
    if isinstance(system.dynamics, GuardedDynamics):
        return system
    return dataclasses.replace(system, dynamics=GuardedDynamics(system.dynamics))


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
    return torch.stack([lo, 0.5 * (lo + hi), hi, torch.where(torch.arange(lo.numel(), device=lo.device) % 2 == 0, lo, hi)])


def box_states(box: Interval, n: int = 256, seed: int = 0) -> torch.Tensor:
    """States of the box for the checks of the model: the probe's four, n seeded uniform ones, the
    corners (up to 10 dimensions)."""
    lo, hi = box.lo.reshape(-1), box.hi.reshape(-1)
    d = lo.numel()
    gen = torch.Generator().manual_seed(seed)
    parts = [_probe(box), lo + (hi - lo) * torch.rand(n, d, generator=gen, dtype=DTYPE, device="cpu").to(lo.device)]
    if d <= 10:
        bits = (torch.arange(2**d, device=lo.device).unsqueeze(-1) >> torch.arange(d, device=lo.device)) & 1
        parts.append(torch.where(bits.bool(), hi, lo))
    return torch.cat(parts)


class TracedV:
    """A Lyapunov candidate traced and converted once: ``V`` (BoundGraph), ``V64``, ``V_module``.

    Both return one value per state, (N,): a V written to return (N, 1) is squeezed (V_RANK).
    A :class:`ClosedLoop` carries the same three attributes, so either serves where only V is needed.
    """

    def __init__(self, V: nn.Module):
        m = float64_copy(V)  # one eval-mode float64 copy, traced and evaluated (ClosedLoop's docstring)
        self.V_module, self.V, self.V64 = m, BoundGraph(m, V_RANK), Fitted(m, V_RANK, copy=False)


def traced(V: "nn.Module | TracedV | ClosedLoop") -> "TracedV | ClosedLoop":
    """V as an object with ``V``, ``V64`` and ``V_module`` (tracing a plain module once)."""
    return V if isinstance(V, (TracedV, ClosedLoop)) else TracedV(V)


class ClosedLoop:
    """One task's closed loop with its Lyapunov candidate (module docstring).

    ``V`` may be None where only the loop is needed (the LMI step); ``u_bounds`` (lo, hi) replaces
    the system's input bounds; ``box`` (lo, hi) or an Interval defaults to the system's state box.
    ``V_module`` and ``pi_module`` are the eval-mode float64 copies the loop traces and evaluates
    (``module_mode``); ``mode_dependent`` names those of V and pi whose forward differs in training mode.
    """

    def __init__(self, system: System, V: nn.Module | None, pi: nn.Module, xi: Any, time: str = "continuous",
                 dt: float | None = None, box: Any = None, u_bounds: Any = None):
        if time not in TIMES:
            raise ValueError(f"time must be one of {TIMES}, got {time!r}")
        if u_bounds is not None:
            lo, hi = (torch.as_tensor(b, dtype=DTYPE).reshape(-1) for b in u_bounds)
            system = dataclasses.replace(system, u_low=lo, u_high=hi)
        self.system, self.time = guarded(system), time
        self.dt = float(system.dt if dt is None else dt)
        self.xi = xi if isinstance(xi, Interval) else torch.as_tensor(xi, dtype=DTYPE).reshape(-1)
        dom = system.box if box is None else box
        self.box = dom if isinstance(dom, Interval) else as_box(*dom)
        self.u_low, self.u_high = system.u_low.to(DTYPE), system.u_high.to(DTYPE)
        # one eval-mode float64 copy of each module: the function traced, evaluated and certified
        V, pi = (None if V is None else float64_copy(V)), float64_copy(pi)
        self.V_module, self.pi_module, self.module_mode = V, pi, MODULE_MODE
        self.V: BoundGraph | None = None if V is None else BoundGraph(V, V_RANK)
        self.pi: BoundGraph = BoundGraph(pi, PI_RANK)
        self.V64 = None if V is None else Fitted(V, V_RANK, copy=False)
        self.pi64 = Fitted(pi, PI_RANK, copy=False)
        probe, states = _probe(self.box), box_states(self.box)
        for name, graph in (("V", self.V), ("pi", self.pi)):
            if graph is not None:
                check_per_state_graph(graph.gm, states, name)
        if V is not None:
            check_per_state(self.V64, probe, (), "V")
        check_per_state(self.pi64, probe, (system.n_u,), "pi")
        self.mode_dependent = tuple(name for name, m, g in (("V", V, self.V), ("pi", pi, self.pi))
                                    if m is not None and mode_dependent(m, g, probe))
        for name, graph, net in (("V", self.V, self.V64), ("pi", self.pi, self.pi64)):
            if graph is not None:
                graph_agrees(graph, net, states, name)
        self._check_model(states)

    def _check_model(self, states: torch.Tensor) -> None:
        """V, pi and the dynamics at states of the box: finite in float64, and the dynamics evaluable on
        point bounds (ModelError naming the operation and the user's line otherwise; module docstring)."""
        def state(i: int) -> str:
            return f"the box state x = {[float(f'{v:.4g}') for v in states[i].tolist()]}"

        with torch.no_grad():
            for what, net in (("V", self.V64), ("pi", self.pi64)):
                if net is None:
                    continue
                y = net(states)
                bad = ~torch.isfinite(y.reshape(y.shape[0], -1)).all(-1)
                if bool(bad.any()):
                    i = int(torch.nonzero(bad)[0])
                    raise _non_finite(lambda net=net, i=i: net(states[i : i + 1]), what, state(i))
        try:  # the bound evaluation at points of the box (its type errors; its domain at those states)
            self.f(Interval.point(states[:8]))
            self.f(Jet.seed(Interval.point(states[:2]), 1))
        except NotSmooth:
            pass
        except IntervalError as e:
            err = model_error(e)
            if err is None:
                raise
            raise err from e
        gen = torch.Generator().manual_seed(1)
        u_rand = self.u_low + (self.u_high - self.u_low) * torch.rand(
            states.shape[0], self.u_low.numel(), generator=gen, dtype=DTYPE, device="cpu").to(self.u_low.device)
        finite_u = bool(torch.isfinite(u_rand).all())
        xis = [self.xi_point] + ([self.xi.lo.reshape(-1), self.xi.hi.reshape(-1)] if isinstance(self.xi, Interval) else [])
        with torch.no_grad():
            u_pi = self.u64(states)
            for u in [u_pi] + ([u_rand] if finite_u else []):
                for xi in xis:
                    try:
                        F = self.system.f(states, u, xi)
                    except (UsageError, UnsupportedOperation):
                        raise
                    except Exception as e:
                        err = dynamics_error(e, "float64 states")
                        if err is None:
                            raise
                        raise err from e
                    bad = ~torch.isfinite(F).all(-1)
                    if bool(bad.any()):
                        i = int(torch.nonzero(bad)[0])
                        raise _non_finite(lambda i=i, u=u, xi=xi: self.system.f(states[i : i + 1], u[i : i + 1], xi),
                                          "the dynamics", f"{state(i)}, u = {[float(f'{v:.4g}') for v in u[i].tolist()]}")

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
