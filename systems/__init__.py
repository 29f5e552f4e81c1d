"""Parametric plant families xdot = f(x, u; xi): ``systems.get(name)``.

Each plant is one module in this package with a ``make() -> System`` function; adding a plant
means adding one module. The dynamics evaluate on batched torch tensors and CasADi symbols
(see ``systems._backend``; further backends plug in with :func:`register_backend`).
"""

from __future__ import annotations

import importlib
import pkgutil
from functools import lru_cache

from systems._backend import register as register_backend
from systems._base import CONVERGENCE_RADII, ParamSpace, Rollout, System

__all__ = ["get", "names", "System", "ParamSpace", "Rollout", "CONVERGENCE_RADII", "register_backend"]


def names() -> tuple[str, ...]:
    """Names of the available plant families (the public modules of this package)."""
    return tuple(sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")))


@lru_cache(maxsize=None)
def get(name: str) -> System:
    """The plant family called ``name``; ValueError listing the valid names otherwise."""
    valid = names()
    if name not in valid:
        raise ValueError(f"unknown system {name!r}; valid systems: {', '.join(valid)}")
    return importlib.import_module(f"systems.{name}").make()
