"""Evaluate a torch module on bound objects: trace it once with torch.fx, interpret the graph.

:class:`BoundGraph` replays a module's forward pass with :class:`~certify.bounds.intervals.Interval`
or :class:`~certify.bounds.jets.Jet` inputs. Parameters and buffers are exact float64 constants (a float32
weight converts exactly); any arithmetic on constants alone (``self.phi(self.zero)``) runs on point
intervals, so its rounding is enclosed too. Only the operations whose registry entry is exact on
constants (``BoundOp.exact``: indexing, cat, stack, squeeze, neg, abs, relu, clamp...) run on
constants as plain torch.

Supported: exactly the operations of :data:`certify.bounds.ops.REGISTRY` (``REGISTRY.supported()`` lists
each with the torch functions, tensor methods and nn.Module classes that map to it), inside any
container that torch.fx traces through; the tracer dispatches through the registry only, and new
operations come in with :func:`certify.bounds.ops.register_op`. Anything else raises
:class:`UnsupportedOperation` naming it, when the graph is built.

Per-state independence (:func:`check_per_state_graph`): a V or pi is bounded state by state, so its
value for one state must not depend on the other states of a batch. It is decided on the graph, node
by node, from the shapes and values of two replays (batches of 5 and 8 states, the 5 among the 8 in
another order): no operation may reduce over, index into, move or merge the batch dimension (dim 0),
no value computed from the batch size (``x.shape[0]``, ``x.size(0)``) may enter anything but a size
argument (``torch.ones((x.shape[0], 1))``, ``z.reshape(x.shape[0], -1)``), and every node's row for a
state must be the same in both replays. A refusal names the operation and the user's line.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import re
import traceback
from typing import Any, Iterable

import torch
import torch.fx as fx
from torch import nn

from certify.bounds.intervals import DTYPE, Interval, IntervalError
from certify.bounds.ops import REGISTRY, BoundOp, Refusal, UnsupportedOperation, einsum_parse, is_bound, kind_of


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


@functools.lru_cache(maxsize=1)
def _library_files() -> frozenset[str]:
    """The plant interface's own files (systems._base, systems._backend): a plant's dynamics are
    called from them, so a refusal names the dynamics' line, not theirs."""
    out = set()
    for name in ("systems._base", "systems._backend"):
        spec = importlib.util.find_spec(name)
        if spec is not None and spec.origin:
            out.add(os.path.abspath(spec.origin))
    return frozenset(out)


def _is_library(file: str) -> bool:
    path = os.path.abspath(file)
    return path.startswith(_LIBRARY_DIRS) or path in _library_files() or file.startswith("<")


def user_location(frames: Iterable[tuple[str, int, str]]) -> tuple[str, str] | None:
    """(``file.py:LINE``, code) of the innermost frame outside torch, certify and the plant interface,
    among frames listed outermost first; None if there is none."""
    for file, line, code in reversed(list(frames)):
        if not _is_library(file):
            return f"{os.path.basename(file)}:{line}", (code or "").strip()
    return None


def _user_frame(frames: list[tuple[str, int, str]]) -> str:
    """``file.py:LINE: code`` of the innermost (file, line, code) outside torch and certify, or ''."""
    found = user_location(frames)
    return f"{found[0]}: {found[1]}" if found else ""


def called_user_location(err: BaseException) -> tuple[str, str] | None:
    """Where the user's own code (a plant's dynamics, a module's forward) raised ``err`` when the
    library called it: the innermost user frame of the traceback that lies below a library frame
    (the caller's own line, above every library frame, is not one); None otherwise."""
    frames = [(f.filename, f.lineno, f.line) for f in traceback.extract_tb(err.__traceback__)]
    first = next((i for i, (file, _, _) in enumerate(frames) if _is_library(file)), None)
    return None if first is None else user_location(frames[first:])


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


def fx_trace(module: nn.Module) -> fx.GraphModule:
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
            self.gm = fx_trace(module)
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
        except IntervalError as e:  # (division by an interval holding 0...): the same error, naming the node
            if " at call_" in str(e):
                raise
            err = type(e)(f"{e} at {_describe(node)}")
            err.__dict__.update(getattr(e, "__dict__", {}))
            raise err from e


def _fetch(gm: fx.GraphModule, target: str) -> Any:
    obj: Any = gm
    for part in target.split("."):
        obj = getattr(obj, part)
    return obj


# ---- per-state independence (module docstring) ------------------------------------------------------
#: batch sizes of the two replays, and where the first batch's states sit in the second
_N1, _N2 = 5, 8
_ROWS2 = (6, 3, 7, 4, 5)  # state i of the first batch is row _ROWS2[i] of the second
#: operations whose result may be a fact about a batched operand's shape (x.shape, x.size(0), x.dim())
_SHAPE_OPS = frozenset({"metadata", "size", "dim"})
_REDUCTIONS = frozenset({"sum", "mean", "amax", "norm", "linalg_norm"})


class _Recorder(fx.Interpreter):
    """Runs the graph on plain tensors, keeping every node's value."""

    def __init__(self, gm: fx.GraphModule):
        super().__init__(gm)
        self.values: dict[str, Any] = {}

    def run_node(self, n: fx.Node) -> Any:
        out = super().run_node(n)
        self.values[n.name] = out
        return out


def _op_name(gm: fx.GraphModule, node: fx.Node) -> str:
    """The registry entry of a node (its target's name when there is none)."""
    op = None
    if node.op == "call_module":
        found = REGISTRY.for_module(gm.get_submodule(node.target))
        op = None if found is None else found[0]
    elif node.op == "call_function":
        op = REGISTRY.for_function(node.target)
        if op is None and node.target is getattr and len(node.args) == 2:
            op = REGISTRY.for_attribute(node.args[1])
    elif node.op == "call_method":
        op = REGISTRY.for_method(node.target)
    return op.name if op is not None else str(getattr(node.target, "__name__", node.target))


class _Batch:
    """Classification of one value over the two replays: ``batched`` (a tensor whose dim 0 is the
    batch, of size N), ``const`` (no part of it depends on the batch), ``shape`` (a number or size
    that holds the batch size), or ``bad`` (the batch moved, merged or split; ``why`` says how)."""

    def __init__(self, v1: Any, v2: Any):
        self.kind, self.why, self.ndim = "const", "", None
        if isinstance(v1, torch.Tensor) and isinstance(v2, torch.Tensor):
            s1, s2 = tuple(v1.shape), tuple(v2.shape)
            self.ndim = len(s1)
            if len(s1) != len(s2):
                self.kind, self.why = "bad", f"its number of dimensions depends on the batch ({s1} vs {s2})"
                return
            moved = [d for d in range(len(s1)) if s1[d] != s2[d]]
            if moved == [0] and s1[0] == _N1 and s2[0] == _N2:
                self.kind = "batched"
            elif moved:
                self.kind = "bad"
                self.why = (f"it moves, merges or splits the batch dimension (dim 0): shape {s1} for {_N1} states, "
                            f"{s2} for {_N2}")
        elif isinstance(v1, (list, tuple)) and isinstance(v2, (list, tuple)) and len(v1) == len(v2) and \
                any(isinstance(a, torch.Tensor) for a in v1):
            parts = [_Batch(a, b) for a, b in zip(v1, v2)]
            bad = [p for p in parts if p.kind == "bad"]
            if bad:
                self.kind, self.why = "bad", bad[0].why
            elif any(p.kind == "batched" for p in parts):
                self.kind = "batched"
        elif not _same(v1, v2):
            self.kind = "shape"


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a == b)
    except Exception:
        return False


def _node_values(args: Any, rec1: _Recorder, rec2: _Recorder) -> list[tuple[Any, Any, fx.Node, _Batch]]:
    """(value 1, value 2, node, its class) of every node among args (nested in tuples, lists, slices, dicts)."""
    out: list = []

    def visit(n: fx.Node) -> fx.Node:
        v1, v2 = rec1.values.get(n.name), rec2.values.get(n.name)
        out.append((v1, v2, n, _Batch(v1, v2)))
        return n

    fx.node.map_arg(args, visit)
    return out


def _dim0_index(idx: Any, ndim: int) -> Any:
    """The element of an index that selects along dim 0 (Ellipsis when one covers dim 0)."""
    idx = idx if isinstance(idx, tuple) else (idx,)
    consuming = sum(1 for e in idx if e is not None and e is not Ellipsis)
    for e in idx:
        if e is None:
            continue
        if e is Ellipsis:
            if ndim - consuming >= 1:
                return Ellipsis
            continue
        return e
    return Ellipsis


def _refuse(what: str, node: fx.Node, why: str) -> UnsupportedOperation:
    return UnsupportedOperation(f"{what} mixes the states of a batch (its value for one state would depend on the "
                                f"others): {why} at {_describe(node)}")


def check_per_state_graph(gm: fx.GraphModule, states: torch.Tensor, what: str) -> None:
    """Refuse a graph whose value for one state may depend on the other states of its batch (module
    docstring). ``states`` (at least 8, float64) are states of the box; ``gm`` runs on float64 tensors."""
    states = states.to(DTYPE)
    if states.ndim != 2 or states.shape[0] < _N2:
        raise ValueError(f"check_per_state_graph needs at least {_N2} states (N, n), got {tuple(states.shape)}")
    x1 = states[:_N1]
    x2 = torch.empty(_N2, states.shape[1], dtype=DTYPE)
    x2[list(_ROWS2)] = x1
    x2[[i for i in range(_N2) if i not in _ROWS2]] = states[_N1:_N2]
    recs = []
    for x in (x1, x2):
        rec = _Recorder(gm)
        try:
            with torch.no_grad():
                rec.run(x)
        except Exception as e:
            node = next((n for n in gm.graph.nodes if n.op != "placeholder" and n.name not in rec.values), None)
            where = f" at {_describe(node)}" if node is not None else ""
            raise UnsupportedOperation(f"{what} cannot be evaluated on a batch of {x.shape[0]} states: "
                                       f"{type(e).__name__}: {e}"[:400] + where) from e
        recs.append(rec)
    rec1, rec2 = recs
    rows = torch.tensor(_ROWS2)
    for node in gm.graph.nodes:
        if node.op not in ("call_function", "call_method", "call_module"):
            continue
        name = _op_name(gm, node)
        out = _Batch(rec1.values[node.name], rec2.values[node.name])
        ins = _node_values((node.args, node.kwargs), rec1, rec2)
        batched = [i for i in ins if i[3].kind == "batched"]
        _check_node(gm, node, name, out, ins, batched, what, rec1, rec2)
        if out.kind == "bad":
            raise _refuse(what, node, out.why)
        if batched and name not in _SHAPE_OPS and out.kind in ("const", "shape"):
            why = {"getitem": "it indexes the batch dimension (dim 0)"}.get(
                name, "it reduces over the batch dimension (dim 0)" if name in _REDUCTIONS else
                "its result is one value for the whole batch")
            raise _refuse(what, node, why)
        scale = max([_magnitude(v) for v1, v2, _, _ in ins for v in (v1, v2)], default=0.0)
        _check_rows(node, rec1.values[node.name], rec2.values[node.name], rows, what, scale)


def _check_node(gm, node, name, out, ins, batched, what, rec1, rec2) -> None:
    """The operation-specific rules: where the batch size may go, indexing, squeeze, contractions."""
    # a value holding the batch size: only as a size argument, or indexed out of a size
    for pos, arg in enumerate(node.args):
        for v1, v2, n, b in _node_values(arg, rec1, rec2):
            if b.kind != "shape":
                continue
            size_arg = (name == "getitem" and pos == 0 and isinstance(v1, tuple)) or \
                (name == "reshape" and pos >= 1) or (name in ("zeros", "ones")) or (name == "full" and pos == 0)
            if not size_arg:
                raise _refuse(what, node, "it computes with the batch size (a value of x.shape[0], x.size(0) or len(x)); "
                                          "only a size argument may hold it, as in torch.ones((x.shape[0], 1))")
    for key, arg in node.kwargs.items():
        for v1, v2, n, b in _node_values(arg, rec1, rec2):
            if b.kind == "shape" and not (key == "size" and name in ("zeros", "ones", "full")) and \
                    not (key == "shape" and name == "reshape"):
                raise _refuse(what, node, "it computes with the batch size (a value of x.shape[0], x.size(0) or len(x)); "
                                          "only a size argument may hold it")
    if not batched:
        return
    args = node.args
    first = _Batch(rec1.values.get(args[0].name), rec2.values.get(args[0].name)) \
        if args and isinstance(args[0], fx.Node) else None
    if name == "getitem" and first is not None and first.kind == "batched":
        for v1, v2, n, b in _node_values(args[1], rec1, rec2):
            if b.kind == "batched":
                raise _refuse(what, node, "it indexes with a value computed from the states")
        e = _dim0_index(fx.node.map_arg(args[1], lambda n: rec1.values[n.name]), first.ndim)
        if not (e is Ellipsis or (isinstance(e, slice) and e == slice(None))):
            raise _refuse(what, node, "it indexes the batch dimension (dim 0); index the state's components "
                                      "instead, as in x[:, 0] or x[..., 1:]")
    elif name == "squeeze" and first is not None and first.kind == "batched":
        dim = args[1] if len(args) > 1 else node.kwargs.get("dim")
        if isinstance(dim, int) and dim % first.ndim == 0:
            raise _refuse(what, node, "it squeezes the batch dimension (dim 0): a batch of one state would lose it")
    elif name == "einsum":
        eq = args[0] if args and isinstance(args[0], str) else None
        operands = list(args[1:])
        if len(operands) == 1 and isinstance(operands[0], (list, tuple)):
            operands = list(operands[0])
        vals = [(rec1.values[o.name], rec2.values[o.name]) if isinstance(o, fx.Node) else (o, o) for o in operands]
        kinds = [_Batch(a, b) for a, b in vals]
        try:
            subs, res = einsum_parse(eq.replace(" ", ""), [torch.as_tensor(a).ndim for a, _ in vals])
        except Exception:
            raise _refuse(what, node, "its einsum equation cannot be checked for the batch dimension") from None
        letters = {sub[0] for sub, k in zip(subs, kinds) if k.kind == "batched"}
        others = "".join(sub for sub, k in zip(subs, kinds) if k.kind != "batched")
        if len(letters) != 1 or not res or res[0] not in letters or res[0] in others:
            raise _refuse(what, node, f"einsum {eq!r} contracts or moves the batch dimension (dim 0 of every batched "
                                      "operand must be one letter, the output's first)")
    elif name == "matmul" and len(args) >= 2:
        a, b = (_Batch(rec1.values[o.name], rec2.values[o.name]) if isinstance(o, fx.Node) else _Batch(o, o)
                for o in args[:2])
        if b.kind == "batched" and not (a.kind == "batched" and a.ndim == b.ndim and a.ndim >= 3):
            raise _refuse(what, node, "it multiplies by a matrix made of the states (a contraction over the batch)")
        if a.kind == "batched" and a.ndim < 2:
            raise _refuse(what, node, "it contracts the batch dimension of a 1-D batched value")
    elif name == "linear" and node.op == "call_function":
        if any(_Batch(rec1.values[o.name], rec2.values[o.name]).kind == "batched"
               for o in list(args[1:]) + list(node.kwargs.values()) if isinstance(o, fx.Node)):
            raise _refuse(what, node, "its weight or bias is made of the states")


def _magnitude(v: Any) -> float:
    """The largest finite |entry| of a float tensor (or of the tensors of a list), else 0."""
    if isinstance(v, (list, tuple)):
        return max([_magnitude(a) for a in v], default=0.0)
    if isinstance(v, torch.Tensor) and v.is_floating_point() and v.numel():
        a = v.detach().abs()
        a = a[torch.isfinite(a)]
        return float(a.max()) if a.numel() else 0.0
    return 0.0


def _check_rows(node: fx.Node, v1: Any, v2: Any, rows: torch.Tensor, what: str, scale: float) -> None:
    """Each state's row of a batched value is the same in both replays, and a constant value is the same,
    up to rounding: the summation order of a matrix product may depend on the batch size, so the
    tolerance is relative to the magnitudes of the node's operands (``scale``) and result."""
    pairs = list(zip(v1, v2)) if isinstance(v1, (list, tuple)) and isinstance(v2, (list, tuple)) else [(v1, v2)]
    for a, b in pairs:
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)) or not a.is_floating_point():
            continue
        k = _Batch(a, b).kind
        if k == "batched":
            b = b[rows]
        elif not (k == "const" and a.shape == b.shape):
            continue
        tol = 1e-9 * (max(scale, _magnitude(a), _magnitude(b)) + 1e-290)
        if not torch.allclose(b, a, rtol=1e-9, atol=tol, equal_nan=True):
            raise _refuse(what, node, "its value for a state changes with the other states of the batch")
