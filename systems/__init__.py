"""Parametric plant families xdot = f(x, u; xi): ``systems.get(name)``.

Each built-in plant is one module in this package with a ``make() -> System`` function; adding a
plant means adding one module. A user's plant needs no change here: ``systems.register(name,
make)`` adds it at run time, and ``systems.get`` also takes a spec ``path/to/file.py:make`` or
``package.module:make`` (a zero-argument function returning a System). The dynamics evaluate on
batched torch tensors and CasADi symbols (see ``systems._backend``; further backends plug in with
:func:`register_backend`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import pathlib
import pkgutil
import sys
from functools import lru_cache
from typing import Callable

from adaptcert.plumbing import UsageError, first_line
from systems._backend import register as register_backend
from systems._base import CONVERGENCE_RADII, ParamSpace, Rollout, System, as_vector, plant

__all__ = ["get", "names", "register", "plant", "as_vector", "PlantError", "System", "ParamSpace", "Rollout", "CONVERGENCE_RADII",
           "register_backend"]

#: Plants added at run time with :func:`register`: name -> make (the only mutable state here).
_REGISTRY: dict[str, Callable[[], System]] = {}


class PlantError(UsageError):
    """A plant that cannot be found or built (reported to the user in one line)."""


def builtin_names() -> tuple[str, ...]:
    """Names of the plant families of this package (its public modules)."""
    return tuple(sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")))


def names() -> tuple[str, ...]:
    """Names of the available plant families: the built-in ones and those registered."""
    return tuple(sorted({*builtin_names(), *_REGISTRY}))


def register(name: str, make: Callable[[], System]) -> None:
    """Make ``systems.get(name)`` build the plant ``make()`` (replacing an earlier registration)."""
    if not isinstance(name, str) or not name or ":" in name or name != name.strip():
        raise PlantError(f"a plant name must be a non-empty string without ':' or surrounding spaces, got {name!r}")
    if name in builtin_names():
        raise PlantError(f"{name!r} is a built-in plant; register yours under another name")
    if not callable(make):
        raise PlantError(f"register({name!r}, make): make must be a zero-argument callable, got {type(make).__name__}")
    _REGISTRY[name] = make
    _by_name.cache_clear()


def get(name: str) -> System:
    """The plant called ``name``, or the one a spec ``FILE.py:FUNCTION`` / ``MODULE:FUNCTION`` builds.

    Raises PlantError (a ValueError) with a one-line reason when there is no such plant.
    """
    if not isinstance(name, str):
        raise PlantError(f"a plant is named by a string, got {type(name).__name__}")
    if ":" in name:
        return _from_spec(canonical_spec(name))
    return _by_name(name)


@lru_cache(maxsize=None)
def _by_name(name: str) -> System:
    """A built-in or registered plant, built once."""
    if name in _REGISTRY:
        return _built(_REGISTRY[name], f"registered plant {name!r}")
    if name not in builtin_names():
        raise PlantError(f"unknown system {name!r}; valid systems: {', '.join(names())} "
                         "(or a plant spec FILE.py:FUNCTION or MODULE:FUNCTION)")
    return importlib.import_module(f"systems.{name}").make()


def canonical_spec(spec: str) -> str:
    """``spec`` with a file path made absolute (the key of the cache and of checkpoints)."""
    target, _, func = spec.rpartition(":")
    if not target or not func:
        raise PlantError(f"a plant spec is FILE.py:FUNCTION or MODULE:FUNCTION, got {spec!r}")
    if _is_file_target(target):
        target = str(pathlib.Path(target).expanduser().resolve())
    return f"{target}:{func}"


def source_sha256(spec: str) -> str:
    """sha256 of the source file a plant spec ``FILE.py:FUNCTION`` / ``MODULE:FUNCTION`` names,
    found without executing it (a certificate records it; certify.check compares it); PlantError
    when there is no such file."""
    target = canonical_spec(spec).rpartition(":")[0]
    if _is_file_target(target):
        file = pathlib.Path(target)
    else:
        try:
            found = importlib.util.find_spec(target)
        except (ImportError, ValueError) as err:
            raise PlantError(f"plant module {target} cannot be found: {err}") from None
        if found is None or not found.origin or not pathlib.Path(found.origin).is_file():
            raise PlantError(f"plant module {target} has no source file")
        file = pathlib.Path(found.origin)
    if not file.is_file():
        raise PlantError(f"plant file not found: {file}")
    return hashlib.sha256(file.read_bytes()).hexdigest()


def _is_file_target(target: str) -> bool:
    return target.endswith(".py") or "/" in target or "\\" in target


@lru_cache(maxsize=None)
def _from_spec(spec: str) -> System:
    """The plant a canonical spec builds, with ``source`` set to the spec; built once."""
    target, _, func = spec.rpartition(":")
    module = _load_file(target) if _is_file_target(target) else _import(target)
    make = getattr(module, func, None)
    if make is None:
        raise PlantError(f"plant spec {spec}: {target} has no attribute {func!r}")
    if not callable(make):
        raise PlantError(f"plant spec {spec}: {func!r} is not callable (it is {type(make).__name__})")
    sysm = _built(make, f"plant spec {spec}")
    if sysm.name in names():
        raise PlantError(f"plant spec {spec} builds a plant named {sysm.name!r}, the name of a built-in or "
                         "registered plant; give it a name of its own")
    return dataclasses.replace(sysm, source=spec)


def _built(make: Callable[[], System], what: str) -> System:
    """make(), checked to be a System with a usable name."""
    try:
        sysm = make()
    except Exception as err:  # a user's code may raise anything: report it in one line
        raise PlantError(f"{what} raised while building: {type(err).__name__}: {first_line(err)}") from None
    if not isinstance(sysm, System):
        raise PlantError(f"{what} returned {type(sysm).__name__}, not a systems.System")
    if not isinstance(sysm.name, str) or not sysm.name or ":" in sysm.name:
        raise PlantError(f"{what} built a plant whose name {sysm.name!r} is not a non-empty string without ':'")
    return sysm


def _load_file(path: str):
    """Execute a plant file as a module of its own (a unique name per absolute path)."""
    file = pathlib.Path(path)
    if not file.is_file():
        raise PlantError(f"plant file not found: {path}")
    name = f"_adaptcert_plant_{hashlib.sha256(path.encode()).hexdigest()[:16]}"
    spec = importlib.util.spec_from_file_location(name, file)
    if spec is None or spec.loader is None:
        raise PlantError(f"cannot load plant file {path} (not a Python source file)")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses and pickling look their module up here
    try:
        spec.loader.exec_module(module)
    except Exception as err:
        del sys.modules[name]
        raise PlantError(f"cannot load plant file {path}: {type(err).__name__}: {first_line(err)}") from None
    return module


def _import(target: str):
    """Import a plant module by its dotted name."""
    try:
        return importlib.import_module(target)
    except Exception as err:
        raise PlantError(f"cannot import plant module {target!r}: {type(err).__name__}: {first_line(err)}") from None
