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

import os
import re
import traceback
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


#: Source files that are not the user's: a refusal names the innermost frame outside them.
_LIBRARY_DIRS = (os.path.dirname(torch.__file__), os.path.dirname(__file__))
_FRAME = re.compile(r'File "(?P<file>[^"]+)", line (?P<line>\d+), in [^\n]*\n\s*(?P<code>[^\n]*)')


def _user_frame(frames: list[tuple[str, int, str]]) -> str:
    """``file.py:LINE: code`` of the innermost (file, line, code) outside torch and certify, or ''."""
    for file, line, code in reversed(frames):
        if not os.path.abspath(file).startswith(_LIBRARY_DIRS):
            return f"{os.path.basename(file)}:{line}: {(code or '').strip()}"
    return ""


def _node_line(node: fx.Node) -> str:
    """The user's line that created a node (torch.fx records the stack with record_stack_traces)."""
    stack = node.stack_trace or node.meta.get("stack_trace") or ""
    return _user_frame([(m["file"], int(m["line"]), m["code"]) for m in _FRAME.finditer(stack)])


def _integral(v: Any) -> bool:
    return (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, (tuple, list)) and all(map(_integral, v)))


def _integer_arithmetic(node: fx.Node, args: tuple, kwargs: dict) -> int | None:
    """Python arithmetic on integers (``x.dim() - 1``, ``n // 2`` of shape reads) when its result is an
    integer: exact, so it runs as is; anything else (``n / 3``) is lifted to point intervals."""
    if node.op != "call_function" or kwargs or not all(map(_integral, args)):
        return None
    out = node.target(*args)
    return out if _integral(out) else None


def _describe(node: fx.Node) -> str:
    target = node.target if isinstance(node.target, str) else getattr(node.target, "__name__", repr(node.target))
    line = _node_line(node)
    return f"{node.op} {target!s} (node {node.name!r})" + (f" at {line}" if line else "")


def _trace_error(module: nn.Module, e: Exception) -> UnsupportedOperation:
    """A tracing failure as a refusal naming the user's line; control flow and len() explained."""
    frames = [(f.filename, f.lineno, f.line) for f in traceback.extract_tb(e.__traceback__)]
    line = _user_frame(frames)
    text = str(e)
    if isinstance(e, fx.proxy.TraceError) and "control flow" in text:
        text = "data-dependent control flow (if/while/bool on a value computed from the input) is not supported"
    elif "takes 1 positional argument" in text:  # torch.ones(x.shape[0], 1): torch.fx passes one size only
        text = f"{text} (give a size computed from the input as one tuple: torch.ones((x.shape[0], 1)))"
    elif "'len' is not supported" in text:
        text = "len() of a traced value is not supported: use x.shape[0]"
    return UnsupportedOperation(f"torch.fx cannot trace {type(module).__name__}: {text}" + (f" at {line}" if line else ""))


class _Tracer(fx.Tracer):
    """torch.fx's tracer, with registered module classes as leaves and registered functions recorded;
    every node keeps the stack that created it (for refusals naming the user's line)."""

    def __init__(self) -> None:
        super().__init__(autowrap_functions=REGISTRY.python_functions())
        self.record_stack_traces = True

    def is_leaf_module(self, m: nn.Module, qualname: str) -> bool:
        return type(m) in REGISTRY.module_types() or super().is_leaf_module(m, qualname)


def _trace(module: nn.Module) -> fx.GraphModule:
    """``fx.symbolic_trace`` with :class:`_Tracer`."""
    tracer = _Tracer()
    graph = tracer.trace(module)
    return fx.GraphModule(tracer.root, graph, type(module).__name__)


def fit_output(y: Any, x: Any, rank: int) -> Any:
    """A per-state output of ``rank`` trailing dims (0: V's (N,), 1: pi's (N, n_u)), from the usual
    spellings: a trailing size-1 dim is squeezed for rank 0, a missing one added for rank 1.

    Shape only (exact for tensors, Intervals and Jets alike).
    """
    extra = y.ndim - (x.ndim - 1)
    if rank == 0 and extra == 1 and y.shape[-1] == 1:
        return y.squeeze(-1)
    if rank == 1 and extra == 0:
        return y.unsqueeze(-1)
    return y


class BoundGraph:
    """A module traced with torch.fx, callable on Intervals / Jets (and plain tensors as points).

    ``rank`` (0 for V, 1 for pi) normalises the output's trailing dims with :func:`fit_output`.
    """

    def __init__(self, module: nn.Module, rank: int | None = None):
        self.module, self.rank = module, rank
        try:
            self.gm = _trace(module)
        except Exception as e:  # data-dependent control flow and the like
            raise _trace_error(module, e) from e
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

    def __call__(self, *inputs: Any, refine: dict | None = None) -> Any:
        """Replay the graph on ``inputs``; ``refine`` {node name: fn} replaces a node's value v by
        fn(v) (the proven core intersects affine nodes with their range over an ellipsoid: sound
        for the states of that ellipsoid only)."""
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
                out = fx.node.map_arg(node.args[0], lambda n: env[n.name])
                return out if self.rank is None else fit_output(out, inputs[0], self.rank)
            if node.op == "get_attr":
                env[node.name] = step
                continue
            args = fx.node.map_arg(node.args, lambda n: env[n.name])
            kwargs = fx.node.map_arg(node.kwargs, lambda n: env[n.name])
            op, module_args = step
            if module_args is not None:
                env[node.name] = self._run_module(op, module_args(), args, node)
            else:
                env[node.name] = self._run(op, args, kwargs, node)
            if refine and node.name in refine:
                env[node.name] = refine[node.name](env[node.name])
        raise RuntimeError("graph has no output")

    @staticmethod
    def _run_module(op: BoundOp, module_args: tuple, args: tuple, node: fx.Node) -> Any:
        """A leaf module: its one input (a constant enters as a point interval) and its constants."""
        (x,) = args
        if not is_bound(x):
            x = Interval.point(torch.as_tensor(x, dtype=DTYPE))
        try:
            return op.rule(kind_of((x,)))(x, *module_args)
        except UnsupportedOperation as e:
            raise UnsupportedOperation(f"{e} at {_describe(node)}") from e

    @staticmethod
    def _run(op: BoundOp, args: tuple, kwargs: dict, node: fx.Node) -> Any:
        """The entry's rule for the operands' kind; constants alone: exact torch or point intervals."""
        # defaults that torch.fx records explicitly and that do not change the value
        kwargs = {k: v for k, v in kwargs.items() if not (k in ("out", "dtype", "inplace") and v in (None, False))}
        kind = kind_of(args, kwargs)
        if kind is None:
            if op.structural:
                return op.exact(*args, **kwargs)
            exact = _integer_arithmetic(node, args, kwargs)
            if exact is not None:
                return exact
            args, kind = _lift_first(args), "interval"
        rule = op.rule(kind)
        if isinstance(rule, Refusal):
            raise UnsupportedOperation(f"{rule.reason} at {_describe(node)}")
        try:
            return rule(*args, **kwargs)
        except UnsupportedOperation as e:
            raise UnsupportedOperation(f"{e} at {_describe(node)}") from e
        except TypeError as e:
            raise UnsupportedOperation(f"{_describe(node)} with these arguments: {e}") from e


def _fetch(gm: fx.GraphModule, target: str) -> Any:
    obj: Any = gm
    for part in target.split("."):
        obj = getattr(obj, part)
    return obj
