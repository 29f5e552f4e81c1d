"""Evaluate a torch module on bound objects: trace it once with torch.fx, interpret the graph.

:class:`BoundGraph` replays a module's forward pass with :class:`~certify.intervals.Interval`
or :class:`~certify.jets.Jet` inputs. Parameters and buffers are exact float64 constants (a float32
weight converts exactly); any arithmetic on constants alone (``self.phi(self.zero)``) runs on point
intervals, so its rounding is enclosed too. Only the operations whose registry entry is exact on
constants (``BoundOp.exact``: indexing, cat, stack, squeeze, neg, abs, relu, clamp...) run on
constants as plain torch.

Supported: exactly the operations of :data:`certify.ops.REGISTRY` (``REGISTRY.supported()`` lists
each with the torch functions, tensor methods and nn.Module classes that map to it), inside any
container that torch.fx traces through; the tracer dispatches through the registry only, and new
operations come in with :func:`certify.ops.register_op`. Anything else raises
:class:`UnsupportedOperation` naming it, when the graph is built.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.fx as fx
from torch import nn

from certify.intervals import DTYPE, Interval
from certify.ops import REGISTRY, BoundOp, Refusal, UnsupportedOperation, is_bound, kind_of


def _lift_first(args: tuple) -> tuple:
    """Make the first numeric argument a point interval, so constant arithmetic is enclosed."""
    out, done = [], False
    for a in args:
        if not done and isinstance(a, (torch.Tensor, float, int)) and not isinstance(a, bool):
            out.append(Interval.point(a))
            done = True
        else:
            out.append(a)
    return tuple(out)


def _describe(node: fx.Node) -> str:
    target = node.target if isinstance(node.target, str) else getattr(node.target, "__name__", repr(node.target))
    return f"{node.op} {target!s} (node {node.name!r})"


class _Tracer(fx.Tracer):
    """torch.fx's tracer, with registered module classes as leaves and registered functions recorded."""

    def __init__(self) -> None:
        super().__init__(autowrap_functions=REGISTRY.python_functions())

    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        return type(m) in REGISTRY.module_types() or super().is_leaf_module(m, qualname)


def _trace(module: nn.Module) -> fx.GraphModule:
    """``fx.symbolic_trace`` with :class:`_Tracer`."""
    tracer = _Tracer()
    graph = tracer.trace(module)
    return fx.GraphModule(tracer.root, graph, type(module).__name__)


class BoundGraph:
    """A module traced with torch.fx, callable on Intervals / Jets (and plain tensors as points)."""

    def __init__(self, module: nn.Module):
        self.module = module
        try:
            self.gm = _trace(module)
        except Exception as e:  # data-dependent control flow and the like
            raise UnsupportedOperation(f"torch.fx cannot trace {type(module).__name__}: {e}") from e
        self._steps = [self._compile(node) for node in self.gm.graph.nodes]

    def _compile(self, node: fx.Node):
        """The registry entry of a node (with the module's argument getter for call_module)."""
        if node.op in ("placeholder", "output"):
            return None
        if node.op == "get_attr":
            value = _fetch(self.gm, node.target)
            if isinstance(value, torch.Tensor):
                value = value.detach().to(DTYPE)
            return value
        if node.op == "call_module":
            sub = self.gm.get_submodule(node.target)
            found = REGISTRY.for_module(sub)
            if found is None:
                raise UnsupportedOperation(f"unsupported module {type(sub).__name__} at {_describe(node)}")
            op, module_args = found
            return op, lambda: module_args(sub)
        if node.op == "call_function":
            op = REGISTRY.for_function(node.target)
            if op is None and node.target is getattr and len(node.args) == 2:
                op = REGISTRY.for_attribute(node.args[1])
        else:  # call_method
            op = REGISTRY.for_method(node.target)
        if op is None:
            raise UnsupportedOperation(f"unsupported operation {_describe(node)}")
        return op, None

    def __call__(self, *inputs: Any) -> Any:
        env: dict[str, Any] = {}
        it = iter(inputs)
        for node, step in zip(self.gm.graph.nodes, self._steps):
            if node.op == "placeholder":
                try:
                    env[node.name] = next(it)
                except StopIteration:
                    if node.args:
                        env[node.name] = node.args[0]
                    else:
                        raise TypeError(f"missing input {node.target!r}") from None
                continue
            if node.op == "output":
                return fx.node.map_arg(node.args[0], lambda n: env[n.name])
            if node.op == "get_attr":
                env[node.name] = step
                continue
            args = fx.node.map_arg(node.args, lambda n: env[n.name])
            kwargs = fx.node.map_arg(node.kwargs, lambda n: env[n.name])
            op, module_args = step
            if module_args is not None:
                env[node.name] = self._run_module(op, module_args(), args)
            else:
                env[node.name] = self._run(op, args, kwargs, node)
        raise RuntimeError("graph has no output")

    @staticmethod
    def _run_module(op: BoundOp, module_args: tuple, args: tuple) -> Any:
        """A leaf module: its one input (a constant enters as a point interval) and its constants."""
        (x,) = args
        if not is_bound(x):
            x = Interval.point(torch.as_tensor(x, dtype=DTYPE))
        return op.rule(kind_of((x,)))(x, *module_args)

    @staticmethod
    def _run(op: BoundOp, args: tuple, kwargs: dict, node: fx.Node) -> Any:
        """The entry's rule for the operands' kind; constants alone: exact torch or point intervals."""
        # defaults that torch.fx records explicitly and that do not change the value
        kwargs = {k: v for k, v in kwargs.items() if not (k in ("out", "dtype", "inplace") and v in (None, False))}
        kind = kind_of(args, kwargs)
        if kind is None:
            if op.structural:
                return op.exact(*args, **kwargs)
            args, kind = _lift_first(args), "interval"
        rule = op.rule(kind)
        if isinstance(rule, Refusal):
            raise UnsupportedOperation(f"{rule.reason} at {_describe(node)}")
        try:
            return rule(*args, **kwargs)
        except UnsupportedOperation:
            raise
        except TypeError as e:
            raise UnsupportedOperation(f"{_describe(node)} with these arguments: {e}") from e


def _fetch(gm: fx.GraphModule, target: str) -> Any:
    obj: Any = gm
    for part in target.split("."):
        obj = getattr(obj, part)
    return obj
