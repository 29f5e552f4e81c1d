"""Checkpoints: one file with V, D, pi, the system, xi, method, settings, seed and code version.

A plant from a spec (``systems.get("file.py:make")``) is recorded by name and by its absolute spec
(``system_source``), from which ``load`` rebuilds it; built-in plants are recorded by name alone.

The file is a ``torch.save`` of plain data (dicts, lists, strings, numbers, tensors) and is read
with ``torch.load(weights_only=True)``, so loading never unpickles arbitrary objects. Networks are
stored as (type name, constructor config, state dict) and rebuilt from ``train.nets.REGISTRY``.
Writes are atomic: a temporary file in the target folder, then a rename.
"""

from __future__ import annotations

import datetime
import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any

import torch

import systems
from adaptcert.plumbing import UsageError, atomic_write, code_version, sha256
from train.nets import REGISTRY

SCHEMA_VERSION = 1
KIND = "adaptcert-checkpoint"


#: keys a checkpoint file takes from the Checkpoint itself, never from its meta
OWN_KEYS = ("kind", "schema", "system", "system_source", "xi", "nets")


class CheckpointError(UsageError):
    """A checkpoint that cannot be used (reported to the user without a traceback)."""


def net_record(module: torch.nn.Module | None) -> dict | None:
    if module is None:
        return None
    return {"type": type(module).__name__, "config": module.config, "state": {k: v.detach().cpu() for k, v in module.state_dict().items()}}


def build_net(record: dict | None, what: str) -> torch.nn.Module | None:
    if record is None:
        return None
    try:
        cls = REGISTRY[record["type"]]
    except KeyError:
        raise CheckpointError(f"checkpoint network {what} has unknown type {record.get('type')!r}") from None
    try:
        module = cls(**record["config"])
        module.load_state_dict(record["state"], strict=True)
    except (TypeError, RuntimeError, ValueError, KeyError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"checkpoint network {what} does not match its declared shape: {first}") from None
    for name, tensor in module.state_dict().items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(f"checkpoint network {what} has non-finite values in {name}")
    return module.eval()


@dataclass
class Checkpoint:
    """A loaded checkpoint: ``V``, ``D`` (None for LQR), ``pi`` as torch modules, and identity."""

    V: torch.nn.Module
    D: torch.nn.Module | None
    pi: torch.nn.Module
    system: systems.System
    xi: torch.Tensor | None
    meta: dict[str, Any] = field(default_factory=dict)

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically (see module docstring)."""
        payload = {
            "kind": KIND,
            "schema": SCHEMA_VERSION,
            "system": self.system.name,
            **({"system_source": self.system.source} if self.system.source else {}),
            "xi": None if self.xi is None else [float(v) for v in self.xi],
            "nets": {"V": net_record(self.V), "D": net_record(self.D), "pi": net_record(self.pi)},
            **{k: v for k, v in self.meta.items() if k not in (*OWN_KEYS, "sha256")},
        }
        payload.setdefault("code_version", code_version())
        payload.setdefault("created", datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
        atomic_write(path, lambda tmp: torch.save(payload, tmp))


def plant_of(path: pathlib.Path, name: Any, source: Any) -> systems.System:
    """The checkpoint's plant: the built-in or registered one called ``name``, else the one its
    recorded ``source`` spec builds (which must still carry that name)."""
    if not isinstance(name, str) or not name:
        raise CheckpointError(f"{path}: checkpoint names no system")
    if name in systems.names() or not isinstance(source, str):
        try:
            return systems.get(name)
        except ValueError as err:
            raise CheckpointError(f"{path}: {err}") from None
    try:
        sysm = systems.get(source)
    except ValueError as err:
        raise CheckpointError(f"checkpoint's plant {name!r} came from {source}, which cannot be loaded: {err}") from None
    if sysm.name != name:
        raise CheckpointError(f"checkpoint's plant {name!r} came from {source}, which now builds a plant named {sysm.name!r}")
    return sysm


def load(path: str | os.PathLike, system: str | None = None) -> Checkpoint:
    """Read a checkpoint safely; CheckpointError with a one-line reason if it cannot be used.

    ``system``: if given, the checkpoint must belong to that plant family.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint is empty: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt or unsafe files
        # torch's weights-only unpickler reports both a refused object and plain garbage as a
        # "weights only" failure; only a GLOBAL (a class or function to import) is an object
        text = str(err)
        unsafe = "GLOBAL" in text or "Unsupported global" in text
        reason = "it holds objects that are not plain data (refused)" if unsafe else "it is corrupt or not a checkpoint"
        raise CheckpointError(f"cannot read checkpoint {path}: {reason}") from None
    if not isinstance(data, dict) or data.get("kind") != KIND:
        raise CheckpointError(f"{path} is not an adaptcert checkpoint")
    schema = data.get("schema")
    if not isinstance(schema, int) or schema > SCHEMA_VERSION:
        raise CheckpointError(f"{path} has checkpoint schema {schema!r}; this adaptcert reads up to {SCHEMA_VERSION} (upgrade adaptcert)")
    name = data.get("system")
    sysm = plant_of(path, name, data.get("system_source"))
    if system is not None and system != name:
        raise CheckpointError(f"{path} is a checkpoint for system {name!r}, not {system!r}")
    xi = data.get("xi")
    if xi is not None:
        if len(xi) != sysm.params.dim or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in xi):
            raise CheckpointError(f"{path}: xi must be {sysm.params.dim} finite numbers")
        xi = torch.tensor(xi, dtype=torch.float64)
    nets = data.get("nets") or {}
    V, D, pi = (build_net(nets.get(k), k) for k in ("V", "D", "pi"))
    if V is None or pi is None:
        raise CheckpointError(f"{path}: checkpoint lacks V or pi")
    meta = {k: v for k, v in data.items() if k not in ("nets",)}
    meta["sha256"] = sha256(path)
    return Checkpoint(V=V, D=D, pi=pi, system=sysm, xi=xi, meta=meta)
