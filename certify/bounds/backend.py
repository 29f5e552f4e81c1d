"""The bound backend of ``systems``: plant dynamics evaluated on Intervals and Jets.

Registered with ``systems.register_backend`` when ``certify`` is imported, so the one definition
of each plant's dynamics, ``system.f(box_x, box_u, xi)``, returns an enclosure of
``{f(x, u; xi) : x in box_x, u in box_u, xi in xi}``. Any of x, u, xi may be a plain tensor or
number: it enters as a point interval, so that even arithmetic on xi alone (``m * L**2``) is
rounded outward.

The elementary functions are those of ``systems._backend.ELEMENTARY``, each bounded by the
:mod:`certify.bounds.ops` registry entry of the same name (an ImportError names any that lacks one).
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

import systems
from certify.bounds.intervals import DTYPE, Interval
from certify.bounds.ops import REGISTRY, BoundOp, kind_of
from certify.bounds.ops import is_bound as _bound
from systems._backend import with_elementary


def _registered(name: str) -> BoundOp:
    if name not in REGISTRY:
        raise ImportError(f"plant elementary function {name!r} (systems._backend.ELEMENTARY) has no "
                          "bound operation in certify.bounds.ops.REGISTRY")
    return REGISTRY[name]


def _fn(name: str):
    """The registry's rule for ``name`` on a bound value (a constant enters as a point interval)."""
    op = _registered(name)

    def f(a: Any) -> Any:
        a = a if _bound(a) else Interval.point(a)
        return op.rule(kind_of((a,)))(a)

    f.__name__ = name
    return f


@with_elementary(_fn)
class BoundOps:
    """Backend ops for Interval / Jet values (the last dimension holds the components)."""

    name = "bounds"

    @staticmethod
    def unstack(v: Any) -> list[Any]:
        if not _bound(v):
            v = Interval.point(torch.as_tensor(v, dtype=DTYPE))
        return v.unbind(-1)

    @staticmethod
    def stack(parts: Sequence[Any]) -> Any:
        return REGISTRY["stack"].apply(list(parts), -1)


OPS = BoundOps()
systems.register_backend(_bound, OPS)
