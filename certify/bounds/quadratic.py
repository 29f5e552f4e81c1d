"""Quadratic Lyapunov candidates, recognised from the traced graph, and their closed forms.

:func:`quadratic_form` decides whether V(x) is exactly a quadratic form ``x^T S x`` of the state,
whatever module computes it (``x^T M x``, ``|L x|^2``, ``(x @ M * x).sum(-1)``, an einsum, a
diagonal ``x.pow(2) @ d``, ``nn.Linear`` then a square-sum, ``x - x0`` with a zero buffer, sums
and multiples of such terms, ...). It replays V's torch.fx graph on :class:`Poly` values:
polynomials of degree <= 2 in the input with **exact rational** coefficients (Python ints and
``fractions.Fraction``; every float64 is a dyadic rational and every float32 weight converts to
one exactly). Every operation the graph applies is executed exactly on the coefficients (linear
maps by constants, sums, products of two terms of total degree <= 2, indexing and reshaping of
the value's dimensions, ...); any other operation, a term of degree > 2, a nonzero constant or
linear part, or a form that differs between batch rows means "not quadratic" (None, no error).

Soundness of the recognition: the coefficients are exact, so S_true (the symmetric matrix with
V(x) = x^T S_true x for the real-arithmetic network the graph describes) is known exactly; the
only rounding is the final one to float64, ``S = fl(S_true)`` entry by entry, and ``err`` is an
upper bound of |S_true - S|_F >= |S_true - S|_2 computed in exact arithmetic (0 when S_true is
representable, e.g. the buffer P of our own quadratic modules). The input is replayed as a batch
of 2 and of 3 rows, each with its own variables: the form must be the same in every row and no
row may depend on another's variables (a module that mixes rows is not a per-state V).

The closed forms (:func:`proven_positive_definite`, :func:`quadratic_inner_level`,
:func:`quadratic_above_on_hyperplane`, :func:`quadratic_region_box`) take ``err`` and prove their
claims for every S_true with |S_true - S|_2 <= err (each docstring gives the argument).
"""

from __future__ import annotations

import builtins
import math
import operator
import weakref
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable

import numpy as np
import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from certify.bounds.graph import BoundGraph
from certify.bounds.intervals import Interval

#: parts larger than this many coefficients are not expanded (the form is then not recognised)
MAX_COEFFICIENTS = 2_000_000
#: batch sizes the graph is replayed at (each row with its own variables)
BATCHES = (2, 3)


class NotQuadratic(Exception):
    """The graph applies an operation that is not exact on polynomials of degree <= 2."""


@dataclass(frozen=True)
class QuadraticForm:
    """V(x) = x^T S_true x with S_true symmetric and |S_true - S|_2 <= err (S float64, symmetric)."""

    S: np.ndarray
    err: float


# ---- exact values ---------------------------------------------------------------------------------
def _exact(v: float) -> int | Fraction:
    """A finite float as an exact rational (int when integral)."""
    if not math.isfinite(v):
        raise NotQuadratic("a non-finite constant")
    return int(v) if float(v).is_integer() else Fraction(v)


def _rational_array(t: torch.Tensor) -> np.ndarray:
    """A tensor's values as an object array of exact rationals (float32 and float64 convert exactly)."""
    if t.dtype == torch.bool or t.is_complex():
        raise NotQuadratic(f"a {t.dtype} constant")
    flat = t.detach().to(torch.float64).reshape(-1).tolist() if t.is_floating_point() else t.reshape(-1).tolist()
    out = np.empty(len(flat), dtype=object)
    out[:] = [_exact(float(v)) if isinstance(v, float) else int(v) for v in flat]
    return out.reshape(tuple(t.shape))


def _nonzero(a: np.ndarray | None) -> bool:
    return a is not None and any(v != 0 for v in a.flat)


class Poly:
    """A tensor-valued polynomial of degree <= 2 in the variables x_1..x_v, exact coefficients.

    ``parts[k]`` is an object array of shape (v**k, *shape): the coefficients of the monomials of
    degree k (index p for x_p, p * v + q for x_p x_q) of every element. ``parts[0]`` is always
    present; parts 1 and 2 are absent when identically 0."""

    __slots__ = ("parts", "zero0")

    def __init__(self, parts: dict[int, np.ndarray]):
        for k, a in parts.items():
            if a.size > MAX_COEFFICIENTS:
                raise NotQuadratic("too many coefficients to expand")
        self.parts = {k: a for k, a in parts.items() if k == 0 or _nonzero(a)}
        self.zero0 = not _nonzero(self.parts[0])

    @property
    def shape(self) -> tuple:
        return tuple(self.parts[0].shape[1:])

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def map(self, fn: Callable[[np.ndarray], np.ndarray]) -> "Poly":
        """A linear map of the value, ``fn`` acting on arrays with one leading coefficient axis."""
        return Poly({k: fn(a) for k, a in self.parts.items()})

    @staticmethod
    def const(value: Any) -> "Poly":
        if isinstance(value, torch.Tensor):
            return Poly({0: _rational_array(value)[None]})
        if isinstance(value, bool) or not isinstance(value, (int, float, Fraction)):
            raise NotQuadratic(f"a constant of type {type(value).__name__}")
        a = np.empty((1,), dtype=object)
        a[0] = _exact(float(value)) if isinstance(value, float) else value
        return Poly({0: a})


class Norm2:
    """sqrt(sq) of a sum of squares (a 2-norm): only its square is polynomial."""

    __slots__ = ("sq",)

    def __init__(self, sq: Poly):
        self.sq = sq


def _poly(v: Any) -> Poly:
    if isinstance(v, Poly):
        return v
    if isinstance(v, Norm2):
        raise NotQuadratic("a 2-norm used other than squared")
    return Poly.const(v)


def _is_symbolic(v: Any) -> bool:
    if isinstance(v, (Poly, Norm2)):
        return True
    if isinstance(v, (list, tuple)):
        return any(_is_symbolic(u) for u in v)
    if isinstance(v, dict):
        return any(_is_symbolic(u) for u in v.values())
    return False


# ---- shapes ---------------------------------------------------------------------------------------
def _dim(d: int, ndim: int, extra: int = 0) -> int:
    """torch's dimension d of a value with ``ndim`` dims (``extra`` for new dims), as an array axis
    behind the leading coefficient axis."""
    if not isinstance(d, int):
        raise NotQuadratic("a non-integer dimension")
    size = ndim + extra
    if not -size <= d < max(size, 1):
        raise NotQuadratic("dimension out of range")
    return (d % max(size, 1)) + 1


def _dims(dim: Any, ndim: int) -> tuple:
    if dim is None:
        return tuple(range(1, ndim + 1))
    dims = dim if isinstance(dim, (tuple, list)) else (dim,)
    return tuple(_dim(d, ndim) for d in dims)


def _shape_arg(shape: tuple) -> tuple:
    if len(shape) == 1 and isinstance(shape[0], (tuple, list, torch.Size)):
        shape = tuple(shape[0])
    if not all(isinstance(s, int) for s in shape):
        raise NotQuadratic("a non-integer shape")
    return tuple(shape)


def _pad(a: np.ndarray, lead: int, ndim: int) -> np.ndarray:
    """Insert unit axes behind the ``lead`` leading axes so the value part has ``ndim`` dims."""
    value = a.shape[lead:]
    return a.reshape(a.shape[:lead] + (1,) * (ndim - len(value)) + value)


# ---- products -------------------------------------------------------------------------------------
def _multilinear(operands: list, op: Callable[..., np.ndarray]) -> Poly:
    """op applied to every combination of the operands' parts (op multilinear, its arrays each
    with its own leading axis, result axes (M_1, ..., M_r, *value)); total degree <= 2 only.
    A combination with an identically zero constant part contributes 0 and is skipped (the all-
    constant one is always formed: it gives the result's shape)."""
    polys = [_poly(p) for p in operands]
    out: dict[int, np.ndarray] = {}

    def rec(i: int, deg: int, arrays: list, zero: bool) -> None:
        if i == len(polys):
            if zero and deg > 0:
                return
            r = op(*arrays)
            lead = len(arrays)
            r = r.reshape((int(np.prod(r.shape[:lead])),) + r.shape[lead:])
            out[deg] = r if deg not in out else out[deg] + r
            return
        for k, a in polys[i].parts.items():
            if deg + k > 2:
                raise NotQuadratic("a term of degree above 2")
            rec(i + 1, deg + k, arrays + [a], zero or (k == 0 and polys[i].zero0))

    rec(0, 0, [], False)
    return Poly(out)


def _outer(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (Ma, *Ta), B (Mb, *Tb) as (Ma, 1, *Ta), (1, Mb, *Tb)."""
    return A.reshape((A.shape[0], 1) + A.shape[1:]), B.reshape((1, B.shape[0]) + B.shape[1:])


def _mul_arrays(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    A, B = _outer(A, B)
    nd = max(A.ndim, B.ndim) - 2
    return _pad(A, 2, nd) * _pad(B, 2, nd)


def _matmul_arrays(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """torch.matmul's semantics (1-D operands promoted, batch dims broadcast) behind two leading axes."""
    ta, tb = A.ndim - 1, B.ndim - 1
    if ta == 0 or tb == 0:
        raise NotQuadratic("matmul of a scalar")
    A, B = _outer(A, B)
    if ta == 1:
        A = A[:, :, None, :]
    if tb == 1:
        B = B[..., None]
    nd = max(A.ndim, B.ndim) - 2
    R = np.matmul(_pad(A, 2, nd), _pad(B, 2, nd))
    if tb == 1:
        R = R[..., 0]
    if ta == 1:
        R = R[..., 0] if tb == 1 else R[..., 0, :]
    return R


def _mul(a: Any, b: Any) -> Any:
    if a is b and isinstance(a, Norm2):
        return a.sq
    return _multilinear([a, b], _mul_arrays)


def _matmul(a: Any, b: Any) -> Poly:
    return _multilinear([a, b], _matmul_arrays)


def _einsum(equation: str, *operands: Any) -> Poly:
    if len(operands) == 1 and isinstance(operands[0], (list, tuple)):
        operands = tuple(operands[0])
    eq = equation.replace(" ", "")
    lhs, arrow, rhs = eq.partition("->")
    terms = lhs.split(",")
    if len(terms) != len(operands):
        raise NotQuadratic("einsum operand count")
    if not arrow:  # implicit output: ellipsis, then the letters seen once, in order
        if any(c.isupper() for c in lhs):
            raise NotQuadratic("implicit einsum output with upper-case letters")
        letters = lhs.replace(",", "").replace(".", "")
        rhs = ("..." if "..." in lhs else "") + "".join(sorted(c for c in set(letters) if letters.count(c) == 1))
    free = [c for c in "ABCDEFGHIJKLMNOPQRSTUVWXYZ" if c not in eq][: len(terms)]
    new = ",".join(f + t for f, t in zip(free, terms)) + "->" + "".join(free) + rhs
    return _multilinear(list(operands), lambda *arrays: np.einsum(new, *arrays, optimize=len(arrays) > 2))


def _div(a: Any, b: Any, rounding_mode: Any = None) -> Poly:
    if rounding_mode is not None:
        raise NotQuadratic("division with rounding")
    b = _poly(b)
    if 1 in b.parts or 2 in b.parts:
        raise NotQuadratic("division by a non-constant")
    c = b.parts[0]
    if any(v == 0 for v in c.flat):
        raise NotQuadratic("division by 0")
    inv = np.empty(c.shape, dtype=object)
    inv.flat[:] = [Fraction(1) / v for v in c.flat]
    return _mul(a, Poly({0: inv}))


def _rdiv(a: Any, b: Any) -> Poly:
    return _div(b, a)


def _pow(a: Any, k: Any) -> Any:
    if isinstance(k, torch.Tensor) and k.numel() == 1 and not k.is_floating_point():
        k = int(k)
    if isinstance(k, float) and k.is_integer():
        k = int(k)
    if not isinstance(k, int) or isinstance(k, bool) or k < 0:
        raise NotQuadratic(f"power {k!r}")
    if isinstance(a, Norm2) and k == 2:
        return a.sq
    if k == 0:  # x ** 0 = 1, with x's shape
        return _add(Poly.const(1), _mul(a, 0))
    out = a
    for _ in range(k - 1):
        out = _mul(out, a)
    return _poly(out)


def _add(a: Any, b: Any, alpha: Any = None) -> Poly:
    if alpha is not None:
        b = _mul(b, alpha)
    a, b = _poly(a), _poly(b)
    nd = max(a.ndim, b.ndim)
    shape = np.broadcast_shapes(a.shape, b.shape)
    out = {}
    for k in set(a.parts) | set(b.parts):
        terms = [np.broadcast_to(_pad(p.parts[k], 1, nd), p.parts[k].shape[:1] + shape) for p in (a, b) if k in p.parts]
        out[k] = terms[0] + terms[1] if len(terms) == 2 else np.array(terms[0])
    return Poly(out)


def _neg(a: Any) -> Poly:
    return _poly(a).map(operator.neg)


def _sub(a: Any, b: Any, alpha: Any = None) -> Poly:
    return _add(a, _neg(b), alpha)


def _rsub(a: Any, b: Any, alpha: Any = None) -> Poly:
    return _sub(b, a, alpha)


def _linear(x: Any, weight: Any, bias: Any = None) -> Poly:
    y = _matmul(x, _transpose(weight, -1, -2) if _poly(weight).ndim == 2 else weight)
    return y if bias is None else _add(y, bias)


def _norm(x: Any, p: Any = "fro", dim: Any = None, keepdim: bool = False, dtype: Any = None) -> Norm2:
    if p not in ("fro", 2, 2.0) or dtype is not None:
        raise NotQuadratic(f"norm with p={p!r}")
    return Norm2(_sum(_mul(x, x), dim, keepdim))


def _linalg_norm(x: Any, ord: Any = None, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> Norm2:
    vector = isinstance(dim, int) or (dim is None and _poly(x).ndim == 1)
    if not (ord is None or ord == "fro" or (vector and ord in (2, 2.0))):
        raise NotQuadratic(f"linalg.norm with ord={ord!r}")
    return _norm(x, 2, dim, keepdim, dtype)


def _vector_norm(x: Any, ord: Any = 2, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> Norm2:
    return _norm(x, ord, dim, keepdim, dtype)


def _square(x: Any) -> Any:
    return _pow(x, 2)


# ---- linear maps of the value's dimensions --------------------------------------------------------
def _no_cast(dtype: Any) -> None:
    if dtype not in (None, torch.float64):
        raise NotQuadratic(f"a cast to {dtype}")


def _sum(x: Any, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> Poly:
    _no_cast(dtype)
    x = _poly(x)
    axes = _dims(dim, x.ndim)
    return x.map(lambda a: np.sum(a, axis=axes, keepdims=keepdim) if axes else a.copy())


def _mean(x: Any, dim: Any = None, keepdim: bool = False, dtype: Any = None) -> Poly:
    _no_cast(dtype)
    x = _poly(x)
    count = int(np.prod([x.shape[d - 1] for d in _dims(dim, x.ndim)]))
    if count == 0:
        raise NotQuadratic("mean of nothing")
    return _mul(_sum(x, dim, keepdim), Fraction(1, count))


def _index(i: Any) -> Any:
    if i is None or i is Ellipsis or isinstance(i, slice):
        if isinstance(i, slice) and not all(isinstance(s, (int, type(None))) for s in (i.start, i.stop, i.step)):
            raise NotQuadratic("a slice with non-integer bounds")
        return i
    if isinstance(i, int) and not isinstance(i, bool):
        return i
    raise NotQuadratic("advanced indexing")


def _getitem(x: Any, idx: Any) -> Any:
    if not isinstance(x, Poly):
        if isinstance(x, (tuple, list, torch.Size)) and not _is_symbolic(idx):
            return x[idx]
        x = _poly(x)
    idx = tuple(_index(i) for i in (idx if isinstance(idx, tuple) else (idx,)))
    return x.map(lambda a: a[(slice(None),) + idx])


def _reshape(x: Any, *shape: Any) -> Poly:
    shape = _shape_arg(shape)
    return _poly(x).map(lambda a: a.reshape((a.shape[0],) + shape))


def _flatten(x: Any, start_dim: int = 0, end_dim: int = -1) -> Poly:
    x = _poly(x)
    if x.ndim == 0:
        return _reshape(x, 1)
    s, e = _dim(start_dim, x.ndim) - 1, _dim(end_dim, x.ndim) - 1
    shape = x.shape[:s] + (int(np.prod(x.shape[s:e + 1])),) + x.shape[e + 1:]
    return _reshape(x, shape)


def _unsqueeze(x: Any, dim: int) -> Poly:
    x = _poly(x)
    d = _dim(dim, x.ndim, extra=1)
    return x.map(lambda a: np.expand_dims(a, d))


def _squeeze(x: Any, dim: Any = None) -> Poly:
    x = _poly(x)
    axes = tuple(d for d in _dims(dim, x.ndim) if x.shape[d - 1] == 1)
    return x.map(lambda a: np.squeeze(a, axis=axes))


def _transpose(x: Any, d0: int, d1: int) -> Poly:
    x = _poly(x)
    a0, a1 = _dim(d0, x.ndim), _dim(d1, x.ndim)
    return x.map(lambda a: np.swapaxes(a, a0, a1))


def _permute(x: Any, *dims: Any) -> Poly:
    x = _poly(x)
    dims = _shape_arg(dims)
    return x.map(lambda a: np.transpose(a, (0,) + tuple(_dim(d, x.ndim) for d in dims)))


def _t(x: Any) -> Poly:
    x = _poly(x)
    return _transpose(x, 0, 1) if x.ndim == 2 else x


def _attr_T(x: Poly) -> Poly:
    return _permute(x, *reversed(range(x.ndim))) if x.ndim != 2 else _t(x)


def _expand(x: Any, *sizes: Any) -> Poly:
    x = _poly(x)
    sizes = _shape_arg(sizes)
    old = (1,) * (len(sizes) - x.ndim) + x.shape
    if len(old) != len(sizes):
        raise NotQuadratic("expand to fewer dimensions")
    target = tuple(o if s == -1 else s for o, s in zip(old, sizes))
    return x.map(lambda a: np.array(np.broadcast_to(_pad(a, 1, len(target)), (a.shape[0],) + target)))


def _expand_as(x: Any, other: Any) -> Poly:
    return _expand(x, *_poly(other).shape)


def _tri(fn: Callable) -> Callable:
    def rule(x: Any, diagonal: int = 0) -> Poly:
        x = _poly(x)
        if x.ndim < 2:
            raise NotQuadratic("tril/triu of a vector")
        return x.map(lambda a: fn(a, diagonal))

    return rule


def _join(np_join: Callable, extra: int) -> Callable:
    """cat (extra 0) or stack (extra 1) of a list of polynomials along dim."""

    def rule(parts: Any, dim: int = 0, axis: Any = None) -> Poly:
        polys = [_poly(p) for p in parts]
        if not polys:
            raise NotQuadratic("join of nothing")
        d = _dim(axis if axis is not None else dim, polys[0].ndim, extra)
        out = {}
        for k in {k for p in polys for k in p.parts}:
            m = next(p.parts[k].shape[0] for p in polys if k in p.parts)
            arrays = [p.parts[k] if k in p.parts else _zeros((m,) + p.shape) for p in polys]
            out[k] = np_join(arrays, axis=d)
        return Poly(out)

    return rule


def _zeros(shape: tuple) -> np.ndarray:
    a = np.empty(shape, dtype=object)
    a.fill(0)
    return a


def _identity(x: Any, *args: Any, **kwargs: Any) -> Poly:
    return _poly(x)


def _to(x: Any, *args: Any, **kwargs: Any) -> Poly:
    """.to(...): only to float64 or a device (a float32 cast would round; ``.to(tensor)`` takes a
    dtype this replay does not know)."""
    for a in (*args, *kwargs.values()):
        if isinstance(a, (Poly, Norm2)) or (isinstance(a, torch.dtype) and a != torch.float64):
            raise NotQuadratic(f".to({a!r})")
    return _poly(x)


def _like(value: int) -> Callable:
    def rule(x: Any, *args: Any, **kwargs: Any) -> Poly:
        a = np.empty((1,) + _poly(x).shape, dtype=object)
        a.fill(value)
        return Poly({0: a})

    return rule


def _size(x: Any, dim: Any = None) -> Any:
    shape = torch.Size(_poly(x).shape)
    return shape if dim is None else shape[dim]


# ---- the dispatch tables ---------------------------------------------------------------------------
_BOTH: dict[str, Callable] = {
    "add": _add, "sub": _sub, "subtract": _sub, "mul": _mul, "multiply": _mul, "div": _div, "divide": _div,
    "true_divide": _div, "neg": _neg, "negative": _neg, "pow": _pow, "square": _square, "matmul": _matmul,
    "mm": _matmul, "mv": _matmul, "bmm": _matmul, "dot": _matmul, "sum": _sum, "mean": _mean, "reshape": _reshape,
    "flatten": _flatten, "unsqueeze": _unsqueeze, "squeeze": _squeeze, "transpose": _transpose, "swapaxes": _transpose,
    "permute": _permute, "t": _t, "tril": _tri(np.tril), "triu": _tri(np.triu), "norm": _norm,
    "clone": _identity, "detach": _identity,
}
FUNCTIONS: dict[Any, Callable] = {getattr(torch, name): fn for name, fn in _BOTH.items()}
FUNCTIONS.update({
    operator.add: _add, operator.sub: _sub, operator.mul: _mul, operator.truediv: _div, operator.neg: _neg,
    operator.pos: _identity, operator.pow: _pow, operator.matmul: _matmul, operator.getitem: _getitem,
    torch.rsub: _rsub, torch.einsum: _einsum, torch.cat: _join(np.concatenate, 0), torch.concat: _join(np.concatenate, 0),
    torch.stack: _join(np.stack, 1), torch.zeros_like: _like(0), torch.ones_like: _like(1), F.linear: _linear,
    torch.linalg.norm: _linalg_norm, torch.linalg.vector_norm: _vector_norm,
})
METHODS: dict[str, Callable] = dict(_BOTH)
METHODS.update({
    "__getitem__": _getitem, "view": _reshape, "expand": _expand, "expand_as": _expand_as, "contiguous": _identity,
    "double": _identity, "to": _to, "size": _size, "view_as": lambda x, o: _reshape(x, _poly(o).shape),
    "reshape_as": lambda x, o: _reshape(x, _poly(o).shape), "__rtruediv__": _rdiv,
})
ATTRIBUTES: dict[str, Callable] = {"T": _attr_T, "mT": lambda x: _transpose(x, -1, -2), "shape": _size,
                                   "ndim": lambda x: _poly(x).ndim,
                                   # (the certifier evaluates V in float64 on the CPU: what x.dtype reads there)
                                   "dtype": lambda x: torch.float64, "device": lambda x: torch.device("cpu")}
#: functions that may run on plain (non-symbolic) values: shape arithmetic and exact constructors
PLAIN = {getattr(operator, n) for n in ("add", "sub", "mul", "floordiv", "neg", "getitem")} | {
    torch.zeros, torch.ones, torch.eye, builtins.len}


def _linear_module(m: nn.Module, x: Any) -> Poly:
    return _linear(x, Poly.const(m.weight), None if m.bias is None else Poly.const(m.bias))


def _flatten_module(m: nn.Module, x: Any) -> Poly:
    return _flatten(x, m.start_dim, m.end_dim)


MODULES: dict[type, Callable] = {nn.Linear: _linear_module, nn.Identity: lambda m, x: _poly(x), nn.Flatten: _flatten_module}


# ---- replaying the graph --------------------------------------------------------------------------
def _fetch(gm: fx.GraphModule, target: str) -> Any:
    obj: Any = gm
    for part in target.split("."):
        obj = getattr(obj, part)
    return obj


def _call(node: fx.Node, gm: fx.GraphModule, args: tuple, kwargs: dict) -> Any:
    """One node on Poly values (NotQuadratic when the operation is not exact on them)."""
    if node.op == "call_module":
        sub = gm.get_submodule(node.target)
        rule = MODULES.get(type(sub))
        if rule is None or kwargs or len(args) != 1:
            raise NotQuadratic(f"module {type(sub).__name__}")
        return rule(sub, *args)
    if node.op == "call_method":
        rule = METHODS.get(node.target)
    elif node.target is builtins.getattr:
        rule = ATTRIBUTES.get(args[1]) if isinstance(args[0], (Poly, Norm2)) and len(args) == 2 else None
        args = args[:1]
    elif not _is_symbolic((args, kwargs)) and node.target in PLAIN:
        value = node.target(*args, **kwargs)
        return Poly.const(value) if isinstance(value, torch.Tensor) else value
    else:
        rule = FUNCTIONS.get(node.target)
    if rule is None:
        raise NotQuadratic(f"operation {getattr(node.target, '__name__', node.target)}")
    try:
        return rule(*args, **kwargs)
    except (TypeError, ValueError, IndexError) as e:  # shapes numpy (hence torch) rejects
        raise NotQuadratic(f"{node.target!r}: {e}") from e


def _input(n: int, batch: int) -> Poly:
    """x of shape (batch, n), row b holding the variables b n .. b n + n - 1."""
    v = n * batch
    lin = _zeros((v, batch, n))
    for b in range(batch):
        for i in range(n):
            lin[b * n + i, b, i] = 1
    return Poly({0: _zeros((1, batch, n)), 1: lin})


def replay(gm: fx.GraphModule, n: int, batch: int) -> Poly:
    """The graph's output as a Poly for the input x (batch, n) (:func:`_input`)."""
    env: dict[str, Any] = {}
    first = True
    for node in gm.graph.nodes:
        if node.op == "placeholder":
            if first:
                env[node.name], first = _input(n, batch), False
            elif node.args:
                env[node.name] = node.args[0]
            else:
                raise NotQuadratic("a second input")
        elif node.op == "get_attr":
            value = _fetch(gm, node.target)
            env[node.name] = Poly.const(value) if isinstance(value, torch.Tensor) else value
        elif node.op == "output":
            return _poly(fx.node.map_arg(node.args[0], lambda a: env[a.name]))
        else:
            args = fx.node.map_arg(node.args, lambda a: env[a.name])
            kwargs = fx.node.map_arg(node.kwargs, lambda a: env[a.name])
            env[node.name] = _call(node, gm, args, kwargs)
    raise NotQuadratic("no output")


def _form(out: Poly, n: int, batch: int) -> np.ndarray:
    """S_true (exact, symmetric n x n) from the replayed output, or NotQuadratic."""
    if out.shape not in ((batch,), (batch, 1)):
        raise NotQuadratic(f"output of shape {out.shape}, not ({batch},) or ({batch}, 1)")
    if _nonzero(out.parts[0]) or 1 in out.parts:
        raise NotQuadratic("a nonzero constant or linear term")
    v = n * batch
    q = out.parts.get(2)
    q = _zeros((v, v, batch)) if q is None else q.reshape(v, v, batch)
    half = Fraction(1, 2)
    sym = (q + np.transpose(q, (1, 0, 2))) * half
    blocks = []
    for b in range(batch):
        rows = slice(b * n, (b + 1) * n)
        block = sym[rows, rows, b].copy()
        rest = sym[:, :, b].copy()
        rest[rows, rows] = 0
        if _nonzero(rest):
            raise NotQuadratic("a row's value depends on another row")
        blocks.append(block)
    if any(not np.array_equal(blocks[0], blk) for blk in blocks[1:]):
        raise NotQuadratic("the form differs between rows")
    return blocks[0]


def _rounded(S_true: np.ndarray) -> QuadraticForm:
    """S = fl(S_true) and err >= |S_true - S|_F, both from exact arithmetic."""
    S = np.vectorize(float, otypes=[np.float64])(S_true)  # int / Fraction -> float: correctly rounded
    sq = sum((Fraction(s) - Fraction(float(f))) ** 2 for s, f in zip(S_true.flat, S.flat))
    if sq == 0:
        return QuadraticForm(S=S, err=0.0)
    err = max(math.sqrt(float(sq)), 2.0**-500)
    while Fraction(err) ** 2 < sq:  # round the square root up
        err *= 1 + 2.0**-40
    return QuadraticForm(S=S, err=err)


def _graph_module(V: Any) -> fx.GraphModule | None:
    """The traced graph of V: a BoundGraph's own (as the bounds use it), else traced here."""
    if isinstance(V, BoundGraph):
        return V.gm
    if not isinstance(V, nn.Module):  # a ClosedLoop or TracedV: its traced V (None: no V)
        inner = getattr(V, "V", None)
        return inner.gm if isinstance(inner, BoundGraph) else None
    try:
        return BoundGraph(V).gm
    except Exception:  # not supported by the bounds: the plain torch.fx trace
        try:
            return fx.symbolic_trace(V)
        except Exception:
            return None


def _infer_n(V: Any) -> int | None:
    """The one input width n <= 64 at which the module V evaluates to shape (2,) or (2, 1); None if
    several or none do (then n must be given)."""
    module = getattr(V, "V_module", V)
    if not isinstance(module, nn.Module):
        return None
    dtype = next((t.dtype for t in [*module.parameters(), *module.buffers()] if t.is_floating_point()), torch.float32)
    found = []
    for n in range(1, 65):
        try:
            with torch.no_grad():
                out = module(torch.zeros(2, n, dtype=dtype))
        except Exception:
            continue
        if isinstance(out, torch.Tensor) and tuple(out.shape) in ((2,), (2, 1)):
            found.append(n)
    return found[0] if len(found) == 1 else None


_CACHE: "weakref.WeakKeyDictionary[Any, dict]" = weakref.WeakKeyDictionary()


def _fingerprint(gm: fx.GraphModule, n: int) -> tuple:
    """n and the current values of the graph's constants (a buffer changed in place is a new V)."""
    parts = [n]
    for node in gm.graph.nodes:
        if node.op == "get_attr":
            value = _fetch(gm, node.target)
            if isinstance(value, torch.Tensor):
                parts.append((node.target, str(value.dtype), tuple(value.shape), value.detach().cpu().numpy().tobytes()))
    return tuple(parts)


def form_of_graph(gm: fx.GraphModule, n: int) -> QuadraticForm | None:
    """S, err for V's graph at input width n (module docstring), or None when not a quadratic form."""
    memo = _CACHE.setdefault(gm, {})
    key = _fingerprint(gm, n)
    if key not in memo:
        try:
            forms = [_form(replay(gm, n, b), n, b) for b in BATCHES]
            if any(not np.array_equal(forms[0], f) for f in forms[1:]):
                raise NotQuadratic("the form depends on the batch size")
            memo[key] = _rounded(forms[0])
        except Exception as e:  # NotQuadratic, or anything the replay did not foresee: no closed forms (sound)
            memo[key] = None
            _WHY[gm] = str(e) if isinstance(e, NotQuadratic) else f"{type(e).__name__} in the exact replay: {e}"
    return memo[key]


#: why the last recognition of a graph found no quadratic form (for the progress log)
_WHY: "weakref.WeakKeyDictionary[fx.GraphModule, str]" = weakref.WeakKeyDictionary()


def why_not_quadratic(V: Any, n: int | None = None) -> str | None:
    """None when V is a quadratic form (:func:`quadratic_form`), else the reason, in a few words
    (the operation or the term that is not exact on quadratic polynomials)."""
    if n is None:
        n = getattr(V, "n_x", None) or _infer_n(V)
    gm = _graph_module(V)
    if n is None or gm is None:
        return "V could not be traced at one input width"
    if form_of_graph(gm, int(n)) is not None:
        return None
    return _WHY.get(gm, "not a quadratic form of the state")


def quadratic_form(V: Any, n: int | None = None) -> QuadraticForm | None:
    """V(x) = x^T S_true x, |S_true - S|_2 <= err, decided from V's traced graph; None otherwise.

    V is a module, a BoundGraph, or a :class:`~certify.bounds.closedloop.ClosedLoop` / ``TracedV``
    (their traced ``V`` is used). n is the state dimension (a ClosedLoop's own when not given;
    for a module, the one width it evaluates at)."""
    if n is None:
        n = getattr(V, "n_x", None) or _infer_n(V)
    gm = _graph_module(V)
    if n is None or gm is None:
        return None
    return form_of_graph(gm, int(n))


def quadratic_matrix(V: Any, n: int | None = None) -> np.ndarray | None:
    """S with V(x) = x^T S x **exactly** (err = 0), else None: a caller that passes S to a closed
    form without an err stays sound. :func:`quadratic_form` gives S with its err in general."""
    q = quadratic_form(V, n)
    return q.S if q is not None and q.err == 0 else None


# ---- closed forms (each sound for every S_true with |S_true - S|_2 <= err) -------------------------
def proven_positive_definite(M: np.ndarray, scale: float, err: float = 0.0) -> bool:
    """Every symmetric M_true with |M_true - M|_2 <= err is positive definite (M formed in float64
    from terms of Frobenius norm at most ``scale``).

    Forming M rounds each entry by at most a few eps times its terms, and the symmetric eigensolver
    is backward stable (the computed eigenvalues are exact for M + E, |E| <= p(n) eps |M|); a
    smallest computed eigenvalue above 1e3 n eps scale covers both. By Weyl's inequality
    lambda_min(M_true) >= lambda_min(M) - err, so err is added to the threshold."""
    M = 0.5 * (M + M.T)
    return float(np.linalg.eigvalsh(M).min()) > err + 1e3 * M.shape[0] * np.finfo(float).eps * scale


def quadratic_inner_level(S: np.ndarray, P: np.ndarray, c: float, err: float = 0.0) -> float | None:
    """The largest rho0 (to a relative 1e-6) with {x^T S_true x <= rho0} inside {x^T P x <= c}.

    The inclusion holds if c S_true - rho0 P is positive semidefinite (then x^T P x <=
    (c / rho0) x^T S_true x <= c). c S_true - rho0 P lies within c err of c S - rho0 P, so
    :func:`proven_positive_definite` with err c err proves it. rho0 = c / lambda_max((S - err I)^-1 P)
    shrunk by 1e-6 (S - err I <= S_true: the level that would be tight for the smallest S_true)."""
    S = 0.5 * (S + S.T)
    P = 0.5 * (P + P.T)
    try:
        L = np.linalg.cholesky(S - err * np.eye(S.shape[0]) if err else S)
    except np.linalg.LinAlgError:
        return None  # S not positive definite: V is not a Lyapunov candidate
    Linv = np.linalg.inv(L)
    lam = float(np.linalg.eigvalsh(Linv @ P @ Linv.T).max())
    if not lam > 0:
        return None
    rho0 = (1 - 1e-6) * c / lam
    scale = c * float(np.linalg.norm(S)) + rho0 * float(np.linalg.norm(P))
    return rho0 if proven_positive_definite(c * S - rho0 * P, scale, c * err) else None


def quadratic_above_on_hyperplane(S: np.ndarray, d: int, b: float, rho: float, err: float = 0.0) -> bool:
    """Proves x^T S_true x > rho wherever x_d = b (b != 0, rho >= 0): S_true - t e_d e_d^T is positive
    definite for t = rho (1 + 1e-9) / b^2 (it lies within err of S - t e_d e_d^T:
    :func:`proven_positive_definite` with err), so x^T S_true x > t x_d^2 = rho (1 + 1e-9) there
    (x != 0 as b != 0). False when not proven (then branch-and-bound decides)."""
    if b == 0 or not math.isfinite(rho) or rho < 0:
        return False
    S = 0.5 * (S + S.T)
    t = rho * (1 + 1e-9) / (b * b)
    M = S.copy()
    M[d, d] -= t
    return proven_positive_definite(M, float(np.linalg.norm(S)) + t, err)


def quadratic_region_box(S: np.ndarray, rho: float, domain: Interval, err: float = 0.0) -> Interval | None:
    """A box containing {x^T S_true x <= rho}, intersected with the domain: |x_i| <= h_i with
    h_i = sqrt(rho (S^-1)_ii), each face proven by :func:`quadratic_above_on_hyperplane` (with err;
    widened by 1% until proven). A proven face makes S_true positive definite, so the sublevel set
    is convex, holds 0 and meets neither x_i = h_i nor x_i = -h_i: it lies between them. None when
    not proven (then the whole domain is searched)."""
    try:
        Sinv = np.linalg.inv(0.5 * (S + S.T))
    except np.linalg.LinAlgError:
        return None
    lo, hi = domain.lo.reshape(-1).clone(), domain.hi.reshape(-1).clone()
    for i in range(S.shape[0]):
        if not Sinv[i, i] > 0:
            return None
        h = math.sqrt(rho * Sinv[i, i]) * (1 + 1e-6)
        for _ in range(20):
            if quadratic_above_on_hyperplane(S, i, h, rho, err):
                break
            h *= 1.01
        else:
            return None
        lo[i], hi[i] = max(float(lo[i]), -h), min(float(hi[i]), h)
    return Interval(lo.unsqueeze(0) if domain.lo.dim() > 1 else lo, hi.unsqueeze(0) if domain.hi.dim() > 1 else hi)


# ---- affine nodes (for the proven core's ellipsoid-aware enclosures) -----------------------------
def affine_nodes(gm: fx.GraphModule, n: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The graph's nodes, up to its first operation the exact replay does not support, whose value
    is affine in the input x (n,): {node name: (A, b)} with value(x) = A x + b exactly, A (k, n) and
    b (k,) as Python rationals (object arrays), k the node's number of elements per row."""
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    env: dict[str, Any] = {}
    first = True
    for node in gm.graph.nodes:
        try:
            if node.op == "placeholder":
                if not first:
                    return out
                env[node.name], first = _input(n, 1), False
                continue
            if node.op == "get_attr":
                value = _fetch(gm, node.target)
                env[node.name] = Poly.const(value) if isinstance(value, torch.Tensor) else value
                continue
            if node.op == "output":
                return out
            args = fx.node.map_arg(node.args, lambda a: env[a.name])
            kwargs = fx.node.map_arg(node.kwargs, lambda a: env[a.name])
            value = _call(node, gm, args, kwargs)
        except (NotQuadratic, KeyError):
            return out
        env[node.name] = value
        if isinstance(value, Poly) and 2 not in value.parts and 1 in value.parts and value.shape[:1] == (1,):
            k = int(np.prod(value.shape[1:], dtype=np.int64)) if value.ndim > 1 else 1
            A = value.parts[1].reshape(n, k).T
            b = value.parts[0].reshape(k)
            out[node.name] = (A, b)
    return out


def ellipsoid_range(A: np.ndarray, b: np.ndarray, P: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Sound (lo, hi) of A x + b over {x^T P x <= c}: b_i -+ sqrt(c a_i^T P^-1 a_i), widened for
    the float64 rounding of A, b, P^-1 and the square root (relative 1e-6 plus an absolute floor)."""
    Af = np.vectorize(float, otypes=[np.float64])(A)
    bf = np.vectorize(float, otypes=[np.float64])(b)
    Pinv = np.linalg.inv(P)
    q = np.einsum("ij,jk,ik->i", Af, Pinv, Af)
    lam = float(np.linalg.eigvalsh(0.5 * (Pinv + Pinv.T))[-1])
    a_err = 4 * np.finfo(np.float64).eps * np.linalg.norm(Af, axis=1) * math.sqrt(max(c * lam, 0.0))  # |A - fl(A)| on E_c
    r = np.sqrt(np.maximum(c * q, 0.0)) * (1 + 1e-6) + a_err + 1e-12 * (1 + np.abs(bf)) + 1e-300
    return bf - r, bf + r
