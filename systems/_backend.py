"""Backend shim: the few functions plant dynamics need, for each kind of number they run on.

A plant's dynamics are written once, as ``dynamics(x, u, xi, ops) -> list of components``, where
``x``, ``u`` and ``xi`` arrive as lists of components (``ops.unstack``) and the result is joined
with ``ops.stack``. Arithmetic (``+ - * / **``) is the operands' own; only the elementary
functions and the (un)stacking differ per backend:

- ``torch``: batched tensors of any leading shape; components broadcast against each other, so
  ``x`` of shape (N, M, n) and ``xi`` of shape (N, 1, p) evaluate N tasks x M states in one call.
- ``casadi``: SX / MX / DM column vectors, for optimisation and exact Jacobians.

The elementary functions are the names in :data:`ELEMENTARY`, defined here once: each backend
takes the function of that name from its library (``torch.sin``, ``casadi.sin``), and a plant may
call ``ops.<name>`` for exactly these names. A third backend (sound bound objects, for
verification) plugs in with :func:`register`: give a predicate that recognises its values and an
ops object with the same methods.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

import casadi as ca
import torch


#: The elementary functions a plant's dynamics may call as ``ops.<name>(a)``.
ELEMENTARY: tuple[str, ...] = ("sin", "cos", "tan")


class Ops(Protocol):
    """What a backend provides to the dynamics: ``name``, (un)stacking, and each ELEMENTARY function."""

    name: str

    def unstack(self, v: Any) -> list[Any]: ...

    def stack(self, parts: Sequence[Any]) -> Any: ...


def with_elementary(lookup: Callable[[str], Callable[[Any], Any]]) -> Callable[[type], type]:
    """Class decorator: give an ops class ``name = staticmethod(lookup(name))`` for each ELEMENTARY name."""

    def decorate(cls: type) -> type:
        for fn_name in ELEMENTARY:
            setattr(cls, fn_name, staticmethod(lookup(fn_name)))
        return cls

    return decorate


@with_elementary(lambda fn_name: getattr(torch, fn_name))
class TorchOps:
    """Batched torch tensors; the last dimension holds the components."""

    name = "torch"

    @staticmethod
    def unstack(v: torch.Tensor) -> list[torch.Tensor]:
        return list(v.unbind(-1))

    @staticmethod
    def stack(parts: Sequence[Any]) -> torch.Tensor:
        ref = next(p for p in parts if isinstance(p, torch.Tensor))
        tensors = [torch.as_tensor(p, dtype=ref.dtype, device=ref.device) for p in parts]
        return torch.stack(torch.broadcast_tensors(*tensors), dim=-1)


_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


@with_elementary(lambda fn_name: getattr(ca, fn_name))
class CasadiOps:
    """CasADi column vectors (SX, MX or DM); plain numbers and arrays act as constants."""

    name = "casadi"

    @staticmethod
    def unstack(v: Any) -> list[Any]:
        if isinstance(v, _CASADI_TYPES):
            return [v[i] for i in range(v.numel())]
        if isinstance(v, torch.Tensor):
            return [float(a) for a in v.detach().cpu().reshape(-1)]
        return [float(a) if not isinstance(a, _CASADI_TYPES) else a for a in _flatten(v)]

    @staticmethod
    def stack(parts: Sequence[Any]) -> Any:
        return ca.vertcat(*parts)


def _flatten(v: Any) -> list[Any]:
    try:
        import numpy as np

        if isinstance(v, np.ndarray):
            return list(v.reshape(-1))
    except ImportError:  # pragma: no cover - numpy is a dependency
        pass
    return list(v)


_REGISTRY: list[tuple[Callable[[Any], bool], Ops]] = [
    (lambda v: isinstance(v, torch.Tensor), TorchOps()),
    (lambda v: isinstance(v, _CASADI_TYPES), CasadiOps()),
]


def register(predicate: Callable[[Any], bool], ops: Ops) -> None:
    """Add a backend: ``predicate(x)`` says whether a state value belongs to it.

    Later registrations are tried first, so a backend may refine an existing one.
    """
    _REGISTRY.insert(0, (predicate, ops))


def ops_for(x: Any) -> Ops:
    """The backend that evaluates dynamics on state values like ``x``."""
    for predicate, ops in _REGISTRY:
        if predicate(x):
            return ops
    raise TypeError(
        f"no dynamics backend for values of type {type(x).__name__}; "
        "use a torch tensor, a CasADi SX/MX/DM, or register a backend with systems.register_backend"
    )
