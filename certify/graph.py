"""Evaluate a torch module on bound objects: trace it once with torch.fx, interpret the graph.

:class:`BoundGraph` replays a module's forward pass with :class:`~certify.intervals.Interval`
or :class:`~certify.jets.Jet` inputs. Parameters and buffers are exact float64 constants (a float32
weight converts exactly); any arithmetic on constants alone (``self.phi(self.zero)``) runs on point
intervals, so its rounding is enclosed too. Only structural operations (indexing, cat, squeeze)
and exact ones (neg, abs, relu, clamp) run on constants as plain torch.

Supported: nn.Linear / Tanh / ReLU / LeakyReLU / Sigmoid / Hardtanh / Identity (and any container
that torch.fx traces through), + - * / by constants and between bounded terms, integer powers,
square, sqrt, norm (p = 2 or 1), sum, mean, cat, stack, squeeze, unsqueeze, indexing, matmul by a
constant matrix, F.linear, abs, clamp / clip, relu, leaky_relu, tanh, sigmoid, exp, sin, cos, tan.
Anything else raises :class:`UnsupportedOperation` naming it, when the graph is built.
"""

from __future__ import annotations

import operator
from typing import Any, Callable

import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from certify.intervals import DTYPE, Interval
from certify.jets import Jet


class UnsupportedOperation(TypeError):
    """The module uses an operation the bound propagation does not implement."""


def is_bound(v: Any) -> bool:
    return isinstance(v, (Interval, Jet))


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


def _any_bound(args: tuple, kwargs: dict) -> bool:
    flat = list(args) + list(kwargs.values())
    for a in flat:
        if is_bound(a) or (isinstance(a, (list, tuple)) and any(is_bound(b) for b in a)):
            return True
    return False


# ---- operations on bound values ---------------------------------------------------------------
def _add(a, b, alpha=None):
    if alpha not in (None, 1):
        b = b * alpha
    return a + b


def _sub(a, b, alpha=None):
    if alpha not in (None, 1):
        b = b * alpha
    return a - b


def _pow(a, k):
    if is_bound(k):
        raise UnsupportedOperation("pow with a bounded exponent")
    return a**k


def _matmul(a, b):
    if is_bound(a) and isinstance(b, torch.Tensor):
        return a.matmul(b.to(DTYPE))
    if isinstance(a, Interval) and isinstance(b, Interval):
        return a @ b
    raise UnsupportedOperation("matmul: only bounded @ constant matrix (or Interval @ Interval) is supported")


def _linear(x, weight, bias=None):
    return x.linear(weight.to(DTYPE), None if bias is None else bias.to(DTYPE))


def _sum(x, dim=None, keepdim=False, dtype=None):
    return x.sum(dim, keepdim)


def _mean(x, dim=None, keepdim=False, dtype=None):
    dims = tuple(range(x.ndim)) if dim is None else (dim if isinstance(dim, (tuple, list)) else (dim,))
    n = 1
    for d in dims:
        n *= x.shape[d]
    return x.sum(dim, keepdim) / float(n)


def _norm(x, p="fro", dim=None, keepdim=False, dtype=None, ord=None):
    p = ord if ord is not None else p
    if p in ("fro", 2, 2.0, None):
        return (x * x).sum(dim, keepdim).sqrt()
    if p in (1, 1.0):
        return x.abs().sum(dim, keepdim)
    raise UnsupportedOperation(f"norm with p={p!r} (only 2 and 1)")


def _clamp(x, min=None, max=None):
    for bnd in (min, max):
        if is_bound(bnd):
            raise UnsupportedOperation("clamp with bounded (non-constant) limits")
    return x.clamp(min, max)


def _leaky_relu(x, negative_slope=0.01, inplace=False):
    return x.leaky_relu(float(negative_slope))


def _relu(x, inplace=False):
    return x.relu()


def _cat(parts, dim=0, axis=None):
    dim = axis if axis is not None else dim
    if any(isinstance(p, Jet) for p in parts):
        return Jet.cat(parts, dim)
    return Interval.cat(parts, dim)


def _stack(parts, dim=0):
    if any(isinstance(p, Jet) for p in parts):
        return Jet.stack(parts, dim)
    return Interval.stack(parts, dim)


def _squeeze(x, dim=None):
    if dim is None:
        raise UnsupportedOperation("squeeze without a dim (give the dimension explicitly)")
    return x.squeeze(dim)


def _unary(name: str) -> Callable:
    def f(x, *args, **kwargs):
        return getattr(x, name)()

    f.__name__ = name
    return f


_OPS: dict[str, Callable] = {
    "add": _add,
    "sub": _sub,
    "rsub": lambda a, b, alpha=None: b - a,
    "mul": lambda a, b: a * b,
    "div": lambda a, b, rounding_mode=None: a / b,
    "neg": lambda a: -a,
    "pow": _pow,
    "matmul": _matmul,
    "linear": _linear,
    "getitem": lambda a, idx: a[idx],
    "sum": _sum,
    "mean": _mean,
    "norm": _norm,
    "clamp": _clamp,
    "relu": _relu,
    "leaky_relu": _leaky_relu,
    "cat": _cat,
    "stack": _stack,
    "squeeze": _squeeze,
    "unsqueeze": lambda x, dim: x.unsqueeze(dim),
    **{n: _unary(n) for n in ("tanh", "sigmoid", "exp", "sin", "cos", "tan", "sqrt", "abs", "square")},
}
# exact on constants, so they may run on plain tensors
_STRUCTURAL = {"getitem", "cat", "stack", "squeeze", "unsqueeze", "neg", "abs", "relu", "clamp", "T"}

_FUNCTIONS: dict[Any, str] = {
    operator.add: "add", operator.sub: "sub", operator.mul: "mul", operator.truediv: "div",
    operator.neg: "neg", operator.pow: "pow", operator.matmul: "matmul", operator.getitem: "getitem",
    operator.abs: "abs",
    torch.add: "add", torch.sub: "sub", torch.subtract: "sub", torch.mul: "mul", torch.multiply: "mul",
    torch.div: "div", torch.divide: "div", torch.true_divide: "div", torch.neg: "neg", torch.rsub: "rsub",
    torch.pow: "pow", torch.matmul: "matmul", torch.sum: "sum", torch.mean: "mean", torch.norm: "norm",
    torch.linalg.norm: "norm", torch.linalg.vector_norm: "norm", torch.clamp: "clamp", torch.clip: "clamp",
    torch.relu: "relu", torch.tanh: "tanh", torch.sigmoid: "sigmoid", torch.exp: "exp", torch.sin: "sin",
    torch.cos: "cos", torch.tan: "tan", torch.sqrt: "sqrt", torch.abs: "abs", torch.square: "square",
    torch.cat: "cat", torch.concat: "cat", torch.concatenate: "cat", torch.stack: "stack",
    torch.squeeze: "squeeze", torch.unsqueeze: "unsqueeze",
    F.relu: "relu", F.leaky_relu: "leaky_relu", F.tanh: "tanh", F.sigmoid: "sigmoid", F.linear: "linear",
}
_METHODS: dict[str, str] = {
    "add": "add", "sub": "sub", "mul": "mul", "div": "div", "neg": "neg", "pow": "pow",
    "matmul": "matmul", "sum": "sum", "mean": "mean", "norm": "norm", "clamp": "clamp", "clip": "clamp",
    "relu": "relu", "tanh": "tanh", "sigmoid": "sigmoid", "exp": "exp", "sin": "sin", "cos": "cos",
    "tan": "tan", "sqrt": "sqrt", "abs": "abs", "square": "square", "squeeze": "squeeze",
    "unsqueeze": "unsqueeze", "__getitem__": "getitem",
}


def _module_op(m: nn.Module) -> Callable | None:
    if isinstance(m, nn.Linear):
        return lambda x: _linear(x, m.weight.detach(), None if m.bias is None else m.bias.detach())
    if isinstance(m, nn.Tanh):
        return lambda x: x.tanh()
    if isinstance(m, nn.ReLU):
        return lambda x: x.relu()
    if isinstance(m, nn.LeakyReLU):
        return lambda x: x.leaky_relu(float(m.negative_slope))
    if isinstance(m, nn.Sigmoid):
        return lambda x: x.sigmoid()
    if isinstance(m, nn.Hardtanh):
        return lambda x: x.clamp(float(m.min_val), float(m.max_val))
    if isinstance(m, nn.Identity):
        return lambda x: x
    return None


def _describe(node: fx.Node) -> str:
    target = node.target if isinstance(node.target, str) else getattr(node.target, "__name__", repr(node.target))
    return f"{node.op} {target!s} (node {node.name!r})"


class BoundGraph:
    """A module traced with torch.fx, callable on Intervals / Jets (and plain tensors as points)."""

    def __init__(self, module: nn.Module):
        self.module = module
        try:
            self.gm = fx.symbolic_trace(module)
        except Exception as e:  # data-dependent control flow and the like
            raise UnsupportedOperation(f"torch.fx cannot trace {type(module).__name__}: {e}") from e
        self._steps = [self._compile(node) for node in self.gm.graph.nodes]

    def _compile(self, node: fx.Node):
        if node.op in ("placeholder", "output"):
            return None
        if node.op == "get_attr":
            value = _fetch(self.gm, node.target)
            if isinstance(value, torch.Tensor):
                value = value.detach().to(DTYPE)
            return value
        if node.op == "call_module":
            sub = self.gm.get_submodule(node.target)
            fn = _module_op(sub)
            if fn is None:
                raise UnsupportedOperation(f"unsupported module {type(sub).__name__} at {_describe(node)}")
            return ("module", fn)
        if node.op == "call_function":
            if node.target is getattr and len(node.args) == 2 and node.args[1] in ("T", "mT"):
                return ("op", "T")
            name = _FUNCTIONS.get(node.target)
        else:  # call_method
            name = _METHODS.get(node.target)
        if name is None:
            raise UnsupportedOperation(f"unsupported operation {_describe(node)}")
        return ("op", name)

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
            kind, fn = step
            env[node.name] = self._run(kind, fn, args, kwargs, node)
        raise RuntimeError("graph has no output")

    @staticmethod
    def _run(kind: str, fn: Any, args: tuple, kwargs: dict, node: fx.Node) -> Any:
        if kind == "module":
            (x,) = args
            if not is_bound(x):
                x = Interval.point(torch.as_tensor(x, dtype=DTYPE))
            return fn(x)
        if fn == "T":
            x = args[0]
            if is_bound(x):
                raise UnsupportedOperation(f"transpose of a bounded value at {_describe(node)}")
            return x.mT if x.dim() > 2 or args[1] == "mT" else x.T
        # defaults that torch.fx records explicitly and that do not change the value
        kwargs = {k: v for k, v in kwargs.items() if not (k in ("out", "dtype", "inplace") and v in (None, False))}
        if not _any_bound(args, kwargs):
            if fn in _STRUCTURAL:
                return _torch_exact(fn, args, kwargs)
            args = _lift_first(args)
        try:
            return _OPS[fn](*args, **kwargs)
        except UnsupportedOperation:
            raise
        except TypeError as e:
            raise UnsupportedOperation(f"{_describe(node)} with these arguments: {e}") from e


def _torch_exact(fn: str, args: tuple, kwargs: dict) -> Any:
    if fn == "getitem":
        return args[0][args[1]]
    if fn == "cat":
        return torch.cat(*args, **kwargs)
    if fn == "stack":
        return torch.stack(*args, **kwargs)
    if fn == "clamp":
        return torch.clamp(*args, **kwargs)
    return getattr(torch, fn)(*args, **kwargs)


def _fetch(gm: fx.GraphModule, target: str) -> Any:
    obj: Any = gm
    for part in target.split("."):
        obj = getattr(obj, part)
    return obj
