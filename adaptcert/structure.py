"""Settings to plain data and back, losslessly: :func:`unstructure` (a settings dataclass to the
JSON-ready dict a certificate or a run record stores) and :func:`structure` (that dict back to the
dataclass, nested settings rebuilt from the field's type, an optional nested setting included).

``structure(cls, unstructure(s)) == s`` for every settings dataclass of the project
(tests/cli/test_settings_roundtrip.py). A key the dataclass does not have is refused (a ValueError
naming it), unless ``ignore_unknown``; a missing key takes the field's default.
"""

from __future__ import annotations

import dataclasses
import enum
import types
import typing
from typing import Any


def unstructure(obj: Any) -> Any:
    """A settings dataclass (or a value inside one) as plain data: dataclasses to dicts, tuples to
    lists, enums to their values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: unstructure(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (list, tuple)):
        return [unstructure(v) for v in obj]
    if isinstance(obj, dict):
        return {k: unstructure(v) for k, v in obj.items()}
    return obj


def _options(tp: Any) -> tuple:
    """The members of a union type (``X | None``, ``Optional[X]``), else (tp,)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return typing.get_args(tp)
    return (tp,)


def _value(tp: Any, v: Any, where: str, ignore_unknown: bool) -> Any:
    if v is None:
        return None
    for opt in _options(tp):
        if dataclasses.is_dataclass(opt) and isinstance(v, dict):
            return structure(opt, v, where, ignore_unknown)
    for opt in _options(tp):
        origin = typing.get_origin(opt) or opt
        if isinstance(origin, type) and issubclass(origin, enum.Enum):
            return origin(v)
        if origin is tuple and isinstance(v, list):
            args = typing.get_args(opt)
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(_value(args[0], x, where, ignore_unknown) for x in v)
            if args and len(args) == len(v):
                return tuple(_value(a, x, where, ignore_unknown) for a, x in zip(args, v))
            return tuple(v)
        if origin is float and isinstance(v, int) and not isinstance(v, bool):
            return float(v)
    return tuple(v) if isinstance(v, list) else v


def structure(cls: type, data: dict, where: str = "settings", ignore_unknown: bool = False) -> Any:
    """The dataclass ``cls`` from its :func:`unstructure`d dict (``where`` names it in errors)."""
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a table of settings, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown and not ignore_unknown:
        raise ValueError(f"{where}: unknown setting {unknown[0]!r} (known: {', '.join(sorted(names))})")
    values = {k: _value(hints[k], v, f"{where}.{k}", ignore_unknown) for k, v in data.items() if k in names}
    return cls(**values)
