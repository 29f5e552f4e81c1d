"""Sound bounds of networks over boxes: V, pi, D, grad V, and any module BoundGraph can trace.

``method="interval"`` is the natural interval extension; ``method="mean_value"`` intersects it
with the centred form F(c) + J(X)(X - c) from forward-mode interval AD (:mod:`certify.bounds.jets`);
``method="linear"`` bounds every node by affine functions of the box's input (:mod:`certify.bounds.linear`).
Boxes are :class:`~certify.bounds.intervals.Interval` objects of shape (B..., n): thousands of boxes in one
call. Modules may be given as ``nn.Module`` (traced on each call) or as a prebuilt
:class:`~certify.bounds.graph.BoundGraph` (traced once; use this in loops).
"""

from __future__ import annotations


from typing import Any
import torch
from torch import nn

from certify.bounds.graph import BoundGraph
from certify.bounds.intervals import Interval
from certify.bounds.jets import Jet, NotSmooth, mean_value
from certify.bounds.linear import Affine, affine_jet

METHODS = ("interval", "mean_value", "linear")


def graph(module: nn.Module | BoundGraph) -> BoundGraph:
    """The traced form of a module (idempotent)."""
    return module if isinstance(module, BoundGraph) else BoundGraph(module)


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")


def interval_bounds(module: nn.Module | BoundGraph, *boxes: Interval) -> Interval:
    """Natural interval extension: an enclosure of {module(x...) : x in boxes}."""
    return graph(module)(*boxes)


def jet_bounds(module: nn.Module | BoundGraph, *boxes: Interval, order: int = 1) -> Jet:
    """Value and derivatives (w.r.t. the concatenated inputs) enclosed over the boxes."""
    return graph(module)(*Jet.seed(list(boxes), order))


def bounds(module: nn.Module | BoundGraph, *boxes: Interval, method: str = "mean_value") -> Interval:
    """Enclosure of module(boxes): interval, or interval intersected with the mean-value form."""
    check_method(method)
    g = graph(module)
    if method == "interval":
        return g(*boxes)
    if method == "linear":
        return linear_bounds(g, *boxes)
    try:
        F = g(*Jet.seed(list(boxes), 1))
    except NotSmooth:  # e.g. a norm at 0: no derivative bound, the interval form stands
        return g(*boxes)
    centres = [b.mid for b in boxes]
    F_c = g(*[Interval.point(c) for c in centres])
    return mean_value(F, F_c, Interval.cat(list(boxes), -1), torch.cat(centres, -1))


def grad_bounds(V: nn.Module | BoundGraph, box: Interval, method: str = "interval") -> Interval:
    """Enclosure of grad V(x) over x in box, shape (B..., n) for scalar V (B...,).

    "mean_value" intersects with grad V(c) + H(X)(X - c) (second-order Jets); where V is not
    twice differentiable on a box (a kink inside) it falls back to the interval form. "linear"
    bounds grad V by affine functions of x (first-order jets with Affine parts, certify.bounds.linear).
    """
    check_method(method)
    g = graph(V)
    if method == "interval":
        return g(Jet.seed(box, 1)).grad
    if method == "linear":
        grad = g(affine_jet(box)).grad
        return grad if isinstance(grad, Interval) else grad.interval()
    try:
        J2 = g(Jet.seed(box, 2))
    except NotSmooth:
        return g(Jet.seed(box, 1)).grad
    c = box.mid
    grad_c = g(Jet.seed(Interval.point(c), 1)).grad
    return mean_value(Jet(J2.grad, J2.hess), grad_c, box, c)


def concrete(out: Any) -> Any:
    """Affine outputs as Intervals (in tuples and lists too); constants pass through."""
    if isinstance(out, Affine):
        return out.interval()
    if isinstance(out, Jet):
        return Jet(concrete(out.val), concrete(out.grad))
    if isinstance(out, (tuple, list)):
        return type(out)(concrete(o) for o in out)
    return out


def affine_bounds(fn: Any, *boxes: Interval) -> Any:
    """The Affine forms of fn (an nn.Module or a BoundGraph) over the boxes (B..., n_k), in the
    centred coordinates t of the boxes concatenated (:meth:`Affine.frame` of each box)."""
    return graph(fn)(*Affine.seed(list(boxes)))


def linear_bounds(fn: Any, *boxes: Any) -> Any:
    """An enclosure of {fn(x...) : x in boxes} by linear relaxations: an Interval per output.

    ``linear_bounds(fn, box)`` with an Interval box (B..., n), several boxes for several inputs
    (D(x, u)), or ``linear_bounds(fn, lo, hi)`` with two tensors. Sound in real arithmetic over
    each whole box (module docstring); never looser than the natural interval extension.
    """
    if len(boxes) == 2 and all(isinstance(b, torch.Tensor) for b in boxes):
        boxes = (Interval(torch.as_tensor(boxes[0], dtype=torch.float64), torch.as_tensor(boxes[1], dtype=torch.float64), check=True),)
    return concrete(affine_bounds(fn, *boxes))


__all__ = ["affine_bounds", "linear_bounds", "graph", "interval_bounds", "jet_bounds", "bounds", "grad_bounds", "METHODS"]
