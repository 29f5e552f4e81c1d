"""The bound backend of ``systems``: plant dynamics evaluated on Intervals and Jets.

Registered with ``systems.register_backend`` when ``certify`` is imported, so the one definition
of each plant's dynamics, ``system.f(box_x, box_u, xi)``, returns an enclosure of
``{f(x, u; xi) : x in box_x, u in box_u, xi in xi}``. Any of x, u, xi may be a plain tensor or
number: it enters as a point interval, so that even arithmetic on xi alone (``m * L**2``) is
rounded outward.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch

import systems
from certify.intervals import DTYPE, Interval
from certify.jets import Jet


def _bound(v: Any) -> bool:
    return isinstance(v, (Interval, Jet))


def _fn(name: str):
    def f(a: Any) -> Any:
        return getattr(a if _bound(a) else Interval.point(a), name)()

    f.__name__ = name
    return staticmethod(f)


class BoundOps:
    """Backend ops for Interval / Jet values (the last dimension holds the components)."""

    name = "bounds"
    sin = _fn("sin")
    cos = _fn("cos")
    tan = _fn("tan")

    @staticmethod
    def unstack(v: Any) -> list[Any]:
        if not _bound(v):
            v = Interval.point(torch.as_tensor(v, dtype=DTYPE))
        return v.unbind(-1)

    @staticmethod
    def stack(parts: Sequence[Any]) -> Any:
        if any(isinstance(p, Jet) for p in parts):
            return Jet.stack(parts, -1)
        return Interval.stack(parts, -1)


OPS = BoundOps()
systems.register_backend(_bound, OPS)
