"""Checkpoints: one file with V, D, pi, the system, xi, method, settings, seed and code version.

A plant from a spec (``systems.get("file.py:make")``) is recorded by name and by its absolute spec
(``system_source``), from which ``load`` rebuilds it; built-in plants are recorded by name alone.

The file is a ``torch.save`` of plain data (dicts, lists, strings, numbers, tensors) and is read
with ``torch.load(weights_only=True)``, so loading never unpickles arbitrary objects. Networks are
stored as (type name, constructor config, state dict) and rebuilt from ``train.nets.REGISTRY``.
Writes are atomic: a temporary file in the target folder, then a rename.

A checkpoint may carry its certificate (``meta["certificate"]``, :func:`attach_certificate`): the
certificate's JSON as a string, its proof arrays as tensors, and the :func:`model_sha256` of the
V, pi, system and xi it was computed for, so a reader can tell a stale certificate (one of other
networks) from the checkpoint's own (:func:`embedded_certificate`). Checkpoints without one load
as before.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import os
import pathlib
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

import systems
from adaptcert.plumbing import UsageError, atomic_write, code_version, sha256
from train.nets import REGISTRY

SCHEMA_VERSION = 1
KIND = "adaptcert-checkpoint"
#: the embedded certificate record (meta["certificate"]) and the newest version of it this code reads
EMBEDDED_KIND = "adaptcert-embedded-certificate"
EMBEDDED_SCHEMA = 1


#: keys a checkpoint file takes from the Checkpoint itself, never from its meta
OWN_KEYS = ("kind", "schema", "system", "system_source", "xi", "nets")


class CheckpointError(UsageError):
    """A checkpoint that cannot be used (reported to the user without a traceback)."""


class StaleCertificate(CheckpointError):
    """An embedded certificate computed for other networks than the checkpoint's."""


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
    if ":" in name:  # (a plant's name has no ':'; a spec here would run code the checkpoint chose)
        raise CheckpointError(f"{path}: its system {name!r} is not a plant name (a spec belongs in system_source)")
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


def load(path: str | os.PathLike, system: str | None = None,
         plant: Callable[[Any, Any], systems.System | None] | None = None) -> Checkpoint:
    """Read a checkpoint safely; CheckpointError with a one-line reason if it cannot be used.

    ``system``: if given, the checkpoint must belong to that plant family. ``plant``: called with the
    recorded (system, system_source) before any plant is built, it returns the plant to use instead
    (its name must be the checkpoint's) or None for the usual one: certify.check runs no plant code the
    checkpoint points at, only the plant code its user names.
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
    chosen = None if plant is None else plant(name, data.get("system_source"))
    if chosen is not None:
        if chosen.name != name:
            raise CheckpointError(f"{path} is a checkpoint for system {name!r}, not {chosen.name!r}")
        sysm = chosen
    else:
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


def _feed(h: "hashlib._Hash", tag: str, value: Any) -> None:
    """Feed a record (tensors as dtype, shape and bytes; dicts in sorted key order) into the hash h."""
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        h.update(f"{tag}:{t.dtype}:{tuple(t.shape)}:".encode())
        h.update(t.numpy().tobytes())
    elif isinstance(value, dict):
        for k in sorted(value):
            _feed(h, f"{tag}.{k}", value[k])
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _feed(h, f"{tag}[{i}]", v)
    else:
        h.update(f"{tag}={value!r};".encode())


def model_sha256(ckpt: Checkpoint) -> str:
    """sha256 of what a certificate is about: the system's name, xi, and V's and pi's type, config
    and parameters (names, dtypes, shapes and bytes, in sorted order); D, the history and the
    settings do not enter (a certificate never relies on them)."""
    h = hashlib.sha256()
    _feed(h, "system", ckpt.system.name)
    _feed(h, "xi", None if ckpt.xi is None else [float(v) for v in ckpt.xi])
    for name, module in (("V", ckpt.V), ("pi", ckpt.pi)):
        _feed(h, name, net_record(module))
    return h.hexdigest()


def net_sha256(module: torch.nn.Module, tag: str = "V") -> str:
    """sha256 of one network's type, config and parameters (as :func:`model_sha256` feeds them)."""
    h = hashlib.sha256()
    _feed(h, tag, net_record(module))
    return h.hexdigest()


def attach_certificate(ckpt: Checkpoint, document: dict, proof: dict | None = None) -> None:
    """Embed a certificate document (and its proof arrays, numpy or tensors) in ``ckpt.meta``,
    bound to the checkpoint's networks by :func:`model_sha256`."""
    ckpt.meta["certificate"] = {
        "kind": EMBEDDED_KIND, "schema": EMBEDDED_SCHEMA, "model_sha256": model_sha256(ckpt),
        "document": json.dumps(document, allow_nan=False),
        "proof": {k: torch.as_tensor(v) for k, v in (proof or {}).items()},
    }


def embedded_certificate(ckpt: Checkpoint) -> tuple[dict, dict]:
    """The embedded certificate of a checkpoint as (JSON document, proof arrays as numpy);
    CheckpointError when there is none, it is malformed, or it is stale (its model_sha256 is not
    that of the checkpoint's V, pi, system and xi)."""
    rec = ckpt.meta.get("certificate")
    if rec is None:
        raise CheckpointError("the checkpoint carries no certificate (train.adapt --certify writes one)")
    if not isinstance(rec, dict) or rec.get("kind") != EMBEDDED_KIND:
        raise CheckpointError("the checkpoint's embedded certificate is malformed")
    schema = rec.get("schema")
    if not isinstance(schema, int) or schema > EMBEDDED_SCHEMA:
        raise CheckpointError(f"embedded certificate schema {schema!r}; this adaptcert reads up to {EMBEDDED_SCHEMA}")
    if rec.get("model_sha256") != model_sha256(ckpt):
        raise StaleCertificate("the embedded certificate is stale: it was computed for other networks than the "
                              "checkpoint's V and pi (model sha256 differs); refused")
    try:
        document = json.loads(rec["document"])
    except (KeyError, TypeError, ValueError):
        raise CheckpointError("the checkpoint's embedded certificate is not valid JSON") from None
    proof = rec.get("proof") or {}
    if not isinstance(proof, dict) or not all(isinstance(v, torch.Tensor) for v in proof.values()):
        raise CheckpointError("the checkpoint's embedded proof arrays are malformed")
    return document, {k: v.numpy() for k, v in proof.items()}
